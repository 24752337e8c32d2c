//! Speed/accuracy sweep of the filter's two speed-ups on a synthetic clumped
//! groom (see `docs/experiments/filter.md`, "Sweep").
//!
//! ```text
//! cargo run --release --example filter_sweep [n_points] [radius]
//! ```
//! `n_points` (default 1,000,000): size of the seeded groom; `radius`
//! (default: the filter's default R). Prints a markdown table.

use hairgi::filter::synthetic::{clumped_groom, Groom};
use hairgi::filter::{filter, FilterOutput, FilterParams};
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n_points: usize = args
        .get(1)
        .map_or(1_000_000, |a| a.parse().expect("n_points"));
    let radius: Option<f32> = args.get(2).map(|a| a.parse().expect("radius"));
    let groom = Groom::default();
    let n_hairs = n_points / groom.points_per_hair;
    let groom = Groom {
        n_hairs,
        n_clumps: (n_hairs / 20).max(1),
        ..groom
    };
    let mut points = clumped_groom(&groom);
    // Row identity for matching rows across runs.
    points.curve = (0..points.len() as u32).collect();
    let threads = rayon::current_num_threads();
    println!(
        "groom: {} points ({} hairs × {}, {} clumps), {threads} rayon threads",
        points.len(),
        groom.n_hairs,
        groom.points_per_hair,
        groom.n_clumps
    );

    // Thinning off, so keep/drop is the interior decision alone, row by row.
    let base = FilterParams {
        radius,
        thin_spacing: 0.0,
        ..FilterParams::default()
    };
    let run = |params: &FilterParams| -> (FilterOutput, f64) {
        let start = Instant::now();
        let out = filter(points.clone(), params).expect("filter");
        (out, start.elapsed().as_secs_f64())
    };
    let (exact, t_exact) = run(&base.exact());
    let s = &exact.stats;
    println!(
        "exact: R = {:.4}, {:.1} neighbours/point, kept {} of {} ({} interior), {:.2} s, {:.0} points/s",
        s.radius, s.mean_neighbours, s.n_out, s.n_in, s.n_interior, t_exact, s.n_in as f64 / t_exact
    );
    for w in &s.warnings {
        println!("warning: {w}");
    }
    let mut exact_field = vec![None; points.len()];
    for (row, v) in exact.points.curve.iter().zip(&exact.field) {
        exact_field[*row as usize] = Some(*v);
    }

    println!();
    println!("| eval_spacing | neighbour_fraction | evaluated | time (s) | speed-up | mean angle (°) | p95 angle (°) | mean angle, \\|V\\|/W ≥ threshold (°) | p95 angle, same (°) | decisions changed |");
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    println!(
        "| 0 (exact) | 1 (exact) | {} | {:.2} | 1.0 | 0 | 0 | 0 | 0 | 0 |",
        s.n_evaluated, t_exact
    );
    for eval_spacing in [0.125f32, 0.25, 0.5, 1.0] {
        for neighbour_fraction in [1.0f32, 0.5, 0.25] {
            let params = FilterParams {
                eval_spacing,
                neighbour_fraction,
                ..base.clone()
            };
            let (out, t) = run(&params);
            let mut angles = Vec::new();
            let mut angles_defined = Vec::new();
            let mut kept = vec![false; points.len()];
            for (row, v) in out.points.curve.iter().zip(&out.field) {
                kept[*row as usize] = true;
                if let Some(e) = exact_field[*row as usize] {
                    let (a, b) = (hairgi::normals::normal(e), hairgi::normals::normal(*v));
                    let (a, b) = (
                        a.unwrap_or(hairgi::normals::DEGENERATE_NORMAL),
                        b.unwrap_or(hairgi::normals::DEGENERATE_NORMAL),
                    );
                    let angle = a.dot(b).clamp(-1.0, 1.0).acos().to_degrees();
                    angles.push(angle);
                    if e.length() >= base.interior_threshold {
                        angles_defined.push(angle);
                    }
                }
            }
            let changed = kept
                .iter()
                .zip(&exact_field)
                .filter(|(k, e)| **k != e.is_some())
                .count();
            angles.sort_by(f32::total_cmp);
            let mean = angles.iter().map(|&a| a as f64).sum::<f64>() / angles.len().max(1) as f64;
            let p95 = angles.get(angles.len() * 95 / 100).copied().unwrap_or(0.0);
            angles_defined.sort_by(f32::total_cmp);
            let mean_defined = angles_defined.iter().map(|&a| a as f64).sum::<f64>()
                / angles_defined.len().max(1) as f64;
            let p95_defined = angles_defined
                .get(angles_defined.len() * 95 / 100)
                .copied()
                .unwrap_or(0.0);
            println!(
                "| {eval_spacing} | {neighbour_fraction} | {} | {t:.2} | {:.1} | {mean:.2} | {p95:.2} | {mean_defined:.2} | {p95_defined:.2} | {:.2}% |",
                out.stats.n_evaluated,
                t_exact / t,
                100.0 * changed as f64 / points.len() as f64
            );
        }
    }
    // The defaults, thinning on, for the record.
    let (out, t) = run(&FilterParams {
        radius,
        ..FilterParams::default()
    });
    let s = &out.stats;
    println!();
    println!(
        "defaults (thin_spacing {}): {:.2} s, kept {} ({} interior, {} thinned), area {:.4} of {:.4}",
        FilterParams::default().thin_spacing, t, s.n_out, s.n_interior, s.n_thinned, s.area_out, s.area_in
    );
}
