//! Time of the filter at its defaults on a synthetic clumped groom, and its
//! error against the exact filter (see `docs/experiments/filter.md`, "Speed").
//!
//! ```text
//! cargo run --release --example filter_speed [n_points] [repeats] [--exact] [--points FILE] [--eval-spacing S] [--digest]
//! ```
//! `n_points` (default 1,000,000): size of the seeded groom (hairs of 250
//! points, 20 hairs per clump, as `filter_sweep`); `repeats` (default 3): timed
//! runs of the defaults, the fastest is reported; `--exact`: also run
//! `FilterParams::exact()` and print the normal-angle error (mean, p95, p99, max,
//! over the rows both keep), the share of rows whose interior decision differs
//! (thinning off for that comparison) and the kept-count difference;
//! `--points FILE`: filter the points of FILE instead of the synthetic groom
//! (little-endian: the point count as u64, then positions as 3 × f32, width
//! f32, area f32, curve u32 and u f32, each a whole column in turn; e.g. a
//! bake's `--no-filter` output points dumped with numpy; the curve column is
//! replaced by the row index, as for the synthetic groom); `--eval-spacing S`:
//! `FilterParams::eval_spacing` of the timed runs (default: the default);
//! `--digest`: print a hash of the output's bits (to check that a change to
//! the filter leaves them as they were).

use hairgi::filter::synthetic::{clumped_groom, Groom};
use hairgi::filter::{filter, FilterOutput, FilterParams};
use hairgi::normals::{normal, DEGENERATE_NORMAL};
use hairgi::types::HairPoints;
use glam::Vec3;
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let with_exact = args.iter().any(|a| a == "--exact");
    let value_of = |flag: &str| args.iter().position(|a| a == flag).map(|i| args.get(i + 1).unwrap_or_else(|| panic!("{flag} needs a value")).clone());
    let file = value_of("--points");
    let eval_spacing: Option<f32> = value_of("--eval-spacing").map(|s| s.parse().expect("--eval-spacing"));
    let numbers: Vec<&String> = args
        .iter()
        .enumerate()
        .filter(|(i, a)| !a.starts_with("--") && (*i == 0 || !matches!(args[i - 1].as_str(), "--points" | "--eval-spacing")))
        .map(|(_, a)| a)
        .collect();
    let n_points: usize = numbers.first().map_or(1_000_000, |a| a.parse().expect("n_points"));
    let repeats: usize = numbers.get(1).map_or(3, |a| a.parse().expect("repeats"));
    let groom = Groom::default();
    let n_hairs = n_points / groom.points_per_hair;
    let groom = Groom {
        n_hairs,
        n_clumps: (n_hairs / 20).max(1),
        ..groom
    };
    let mut points = match &file {
        Some(f) => read_points(f),
        None => clumped_groom(&groom),
    };
    // Row identity for the comparison against the exact run.
    points.curve = (0..points.len() as u32).collect();
    println!(
        "groom: {} points, {} rayon threads",
        points.len(),
        rayon::current_num_threads()
    );
    let run = |params: &FilterParams| -> (FilterOutput, f64) {
        let input = points.clone();
        let (start, cpu) = (Instant::now(), cpu_seconds());
        let out = filter(input, params).expect("filter");
        let t = start.elapsed().as_secs_f64();
        if let (Some(a), Some(b)) = (cpu, cpu_seconds()) {
            println!("  run: {t:.3} s wall, {:.2} s CPU (all threads)", b - a);
        }
        (out, t)
    };
    let defaults = FilterParams {
        eval_spacing: eval_spacing.unwrap_or(FilterParams::default().eval_spacing),
        ..FilterParams::default()
    };
    let mut best = f64::INFINITY;
    let mut out = None;
    for _ in 0..repeats.max(1) {
        let (o, t) = run(&defaults);
        best = best.min(t);
        out = Some(o);
    }
    let out = out.expect("one run");
    if args.iter().any(|a| a == "--digest") {
        println!("output digest {:016x}", digest(&out));
    }
    let s = &out.stats;
    println!(
        "defaults: {best:.3} s ({:.0} points/s), R = {:.4}, evaluated {}, {:.1} neighbours/evaluated point, \
         kept {} ({} interior, {} thinned)",
        s.n_in as f64 / best,
        s.radius,
        s.n_evaluated,
        s.mean_neighbours,
        s.n_out,
        s.n_interior,
        s.n_thinned
    );
    if !with_exact {
        return;
    }
    // Thinning off: keep/drop is then the interior decision alone, row by row.
    let untinned = FilterParams {
        thin_spacing: 0.0,
        ..defaults.clone()
    };
    let (fast, t_fast) = run(&untinned);
    let (exact, t_exact) = run(&untinned.exact());
    let (exact_thinned, _) = run(&defaults.exact());
    println!(
        "thinning off: defaults {t_fast:.3} s, exact {t_exact:.3} s ({:.0} points/s), ratio {:.1}",
        exact.stats.n_in as f64 / t_exact,
        t_exact / t_fast
    );
    let mut exact_field = vec![None; points.len()];
    for (row, v) in exact.points.curve.iter().zip(&exact.field) {
        exact_field[*row as usize] = Some(*v);
    }
    let mut kept = vec![false; points.len()];
    let mut angles = Vec::new();
    for (row, v) in fast.points.curve.iter().zip(&fast.field) {
        kept[*row as usize] = true;
        if let Some(e) = exact_field[*row as usize] {
            let a = normal(e).unwrap_or(DEGENERATE_NORMAL);
            let b = normal(*v).unwrap_or(DEGENERATE_NORMAL);
            angles.push(a.dot(b).clamp(-1.0, 1.0).acos().to_degrees() as f64);
        }
    }
    angles.sort_by(f64::total_cmp);
    let mean = angles.iter().sum::<f64>() / angles.len().max(1) as f64;
    let p95 = angles.get(angles.len() * 95 / 100).copied().unwrap_or(0.0);
    let p99 = angles.get(angles.len() * 99 / 100).copied().unwrap_or(0.0);
    let max = angles.last().copied().unwrap_or(0.0);
    let changed = kept
        .iter()
        .zip(&exact_field)
        .filter(|(k, e)| **k != e.is_some())
        .count();
    println!(
        "vs exact: normal angle mean {mean:.2}° p95 {p95:.2}° p99 {p99:.2}° max {max:.2}° ({} rows); interior decision \
         differs for {:.2}% of rows ({changed}); kept (thinning off) {} vs {}; kept (defaults) {} vs {} ({:+.2}%)",
        angles.len(),
        100.0 * changed as f64 / points.len() as f64,
        fast.stats.n_out,
        exact.stats.n_out,
        out.stats.n_out,
        exact_thinned.stats.n_out,
        100.0 * (out.stats.n_out as f64 - exact_thinned.stats.n_out as f64)
            / exact_thinned.stats.n_out.max(1) as f64
    );
}

/// FNV-1a over the bits of the output arrays the filter computes (kept
/// points' positions, areas and own areas, the field, the occluders'
/// positions and areas; the other columns are copied rows, checked by
/// `HairPoints::select_rows`'s test and by comparing bakes): two runs give
/// the same digest when those are bit for bit the same.
fn digest(out: &FilterOutput) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut eat = |bits: u32| {
        for b in bits.to_le_bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    let kept = &out.points;
    let occ = &out.occluders;
    for p in kept.p.iter().chain(&occ.p).chain(&out.field) {
        p.to_array().iter().for_each(|v| eat(v.to_bits()));
    }
    for a in kept.area.iter().chain(&kept.own_area).chain(&occ.area) {
        eat(a.to_bits());
    }
    for c in kept.curve.iter().chain(&occ.curve) {
        eat(*c);
    }
    h
}

/// The points of a `--points` file (see the module documentation).
fn read_points(path: &str) -> HairPoints {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("count")) as usize;
    assert_eq!(bytes.len(), 8 + n * 28, "{path}: size for {n} points");
    let words: Vec<u32> = bytes[8..].chunks_exact(4).map(|b| u32::from_le_bytes(b.try_into().expect("word"))).collect();
    let (p, rest) = words.split_at(3 * n);
    let (width, rest) = rest.split_at(n);
    let (area, rest) = rest.split_at(n);
    let (curve, u) = rest.split_at(n);
    let f = |w: &[u32]| w.iter().map(|&b| f32::from_bits(b)).collect::<Vec<f32>>();
    HairPoints {
        p: f(p).chunks_exact(3).map(|c| Vec3::new(c[0], c[1], c[2])).collect(),
        width: f(width),
        area: f(area),
        curve: curve.to_vec(),
        u: f(u),
        ..Default::default()
    }
}

/// User + system CPU time of this process (all threads), seconds, from
/// `/proc/self/stat` (Linux; 10 ms ticks). On a shared machine it varies less
/// than wall time.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}
