//! Time and error of the transfer stage's three ways of querying the CVs
//! (`transfer::Queries`), in one run, on a dumped frame (`docs/experiments/transfer.md`,
//! "The search, step by step").
//!
//! ```text
//! python benches/transfer_dump.py BAKED.usdc DIR
//! cargo run --release --example transfer_bench -- DIR [--curves N] [--fractions 0.25,0.5,1]
//! ```
//! `DIR` holds the dump (cloud points with their ao / indirect, the CVs and
//! curve counts of every hair prim); `--curves N` keeps the first `N` curves
//! of each prim. Runs the reference (`Independent`: every CV, unbounded
//! search), `EveryCv` (every CV, bounded by the previous CV's neighbours) and
//! `AlongCurve` at each step fraction, on the current rayon pool
//! (`RAYON_NUM_THREADS`), and prints for each: wall and CPU seconds, the CPU
//! ratio to the reference (steadier than wall time on a loaded machine), the share of CVs queried, the CVs whose ao differs from the
//! reference by any bit, and the max and p99 absolute difference of ao and of
//! indirect (largest channel) against the reference.
//!
//! `TRANSFER_BENCH_ONLY=independent|every|along` runs that one way only (along:
//! at the first of `--fractions`), for a profiler: the instructions per CV
//! are the difference of two such runs under `valgrind --tool=callgrind` at
//! two `--curves` counts, divided by the CVs between them. With
//! `TRANSFER_BENCH_SAVE=FILE` that run writes the bits of every CV's ao and
//! indirect to `FILE`; with `TRANSFER_BENCH_COMPARE=FILE` it counts the CVs
//! whose bits differ from such a file (written by another build, e.g. main's)
//! and exits with an error when any does.

use glam::Vec3;
use hairgi::transfer::{transfer_with, Cloud, CvValues, Cvs, Queries, TransferParams, TransferStats, STEP_FRACTION};
use std::time::Instant;

fn read_le<T>(path: &str, conv: fn([u8; 4]) -> T) -> Option<Vec<T>> {
    let b = std::fs::read(path).ok()?;
    Some(b.chunks_exact(4).map(|c| conv([c[0], c[1], c[2], c[3]])).collect())
}

/// CPU seconds of this process so far (user + system, all threads), from
/// /proc/self/stat; `None` where that is not readable.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn vec3s(v: Vec<f32>) -> Vec<Vec3> {
    v.chunks_exact(3).map(|c| Vec3::new(c[0], c[1], c[2])).collect()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = args.first().expect("usage: transfer_bench DIR [--curves N] [--fractions a,b,..]").clone();
    let opt = |name: &str| args.iter().position(|a| a == name).map(|i| args[i + 1].clone());
    let max_curves: usize = opt("--curves").map_or(usize::MAX, |v| v.parse().expect("--curves N"));
    let fractions: Vec<f64> = opt("--fractions").map_or(vec![STEP_FRACTION], |v| v.split(',').map(|f| f.parse().expect("--fractions")).collect());
    let f = |name: &str| format!("{dir}/{name}");
    let need = |name: &str| -> String {
        let p = f(name);
        assert!(std::path::Path::new(&p).exists(), "{p}: missing (write it with benches/transfer_dump.py)");
        p
    };
    let cloud_p = vec3s(read_le(&need("cloud_p.f32"), f32::from_le_bytes).unwrap());
    let cloud_ao = read_le(&need("cloud_ao.f32"), f32::from_le_bytes).unwrap();
    let cloud_ind = read_le(&f("cloud_ind.f32"), f32::from_le_bytes).map(vec3s);
    let cloud_prim = read_le(&need("cloud_prim.u32"), u32::from_le_bytes).unwrap();
    let cvs_p = vec3s(read_le(&need("cvs_p.f32"), f32::from_le_bytes).unwrap());
    let counts = read_le(&need("cvs_counts.i32"), i32::from_le_bytes).unwrap();
    let prim_table = read_le(&need("cvs_prims.u32"), u32::from_le_bytes).unwrap();
    // Per prim: (number, its CVs, its counts), the first `max_curves` curves.
    let (mut cv0, mut c0) = (0usize, 0usize);
    let mut prims_data = Vec::new();
    for pc in prim_table.chunks_exact(2) {
        let (num, n_curves) = (pc[0], pc[1] as usize);
        let cnt = &counts[c0..c0 + n_curves];
        let n_cvs: usize = cnt.iter().map(|&c| c.max(0) as usize).sum();
        let keep = n_curves.min(max_curves);
        let kept_cvs: usize = cnt[..keep].iter().map(|&c| c.max(0) as usize).sum();
        prims_data.push((num, &cvs_p[cv0..cv0 + kept_cvs], &cnt[..keep]));
        cv0 += n_cvs;
        c0 += n_curves;
    }
    let valid: Vec<Vec<bool>> = prims_data.iter().map(|(_, p, _)| vec![true; p.len()]).collect();
    let prims: Vec<(u32, Cvs<'_>)> = prims_data
        .iter()
        .zip(&valid)
        .map(|(&(num, p, cnt), v)| (num, Cvs { p, valid: v, curve_vertex_counts: cnt }))
        .collect();
    let n_cvs: usize = prims.iter().map(|(_, c)| c.p.len()).sum();
    let n_curves: usize = prims.iter().map(|(_, c)| c.curve_vertex_counts.len()).sum();
    let cloud = Cloud { p: &cloud_p, ao: &cloud_ao, indirect: cloud_ind.as_deref() };
    let params = TransferParams::default();
    println!(
        "{dir}: {} cloud points, {n_curves} curves, {n_cvs} CVs, indirect {}, {} rayon threads, load average {}",
        cloud_p.len(),
        if cloud_ind.is_some() { "yes" } else { "no" },
        rayon::current_num_threads(),
        std::fs::read_to_string("/proc/loadavg").map_or("?".into(), |l| l.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
    );
    let go = |q: Queries| -> (Vec<CvValues>, TransferStats, f64, f64) {
        let (t0, c0) = (Instant::now(), cpu_seconds());
        let (v, s) = transfer_with(&cloud, &cloud_prim, &prims, &params, q).expect("a cloud");
        let cpu = c0.zip(cpu_seconds()).map_or(f64::NAN, |(a, b)| b - a);
        (v, s, t0.elapsed().as_secs_f64(), cpu)
    };
    if let Ok(only) = std::env::var("TRANSFER_BENCH_ONLY") {
        // One run of one way, for a profiler: `independent`, `every`, or the
        // first of --fractions along the curve.
        let q = match only.as_str() {
            "independent" => Queries::Independent,
            "every" => Queries::EveryCv,
            _ => Queries::AlongCurve(fractions[0]),
        };
        let (v, s, t, c) = go(q);
        println!("{q:?}: {t:.3} s, {c:.2} CPU s, {} queried", s.queried);
        // Every CV's ao bits, then its indirect bits (when present), prim after prim.
        let mut bits: Vec<u8> = Vec::new();
        for pv in &v {
            bits.extend(pv.ao.iter().flat_map(|a| a.to_bits().to_le_bytes()));
            for c in pv.indirect.iter().flatten() {
                bits.extend(c.to_array().iter().flat_map(|x| x.to_bits().to_le_bytes()));
            }
        }
        bits.extend(format!("{s:?}").into_bytes());
        if let Ok(path) = std::env::var("TRANSFER_BENCH_SAVE") {
            std::fs::write(&path, &bits).unwrap_or_else(|e| panic!("{path}: {e}"));
            println!("wrote {path}");
        }
        if let Ok(path) = std::env::var("TRANSFER_BENCH_COMPARE") {
            let other = std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
            let differ = bits.chunks(4).zip(other.chunks(4)).filter(|(a, b)| a != b).count();
            println!("against {path}: {differ} words differ, lengths {} and {}", bits.len(), other.len());
            if differ != 0 || bits.len() != other.len() {
                std::process::exit(1);
            }
        }
        return;
    }
    let (reference, rs, rt, rc) = go(Queries::Independent);
    println!(
        "cloud spacing {:.4}, CV-to-cloud distance median {:.4} p90 {:.4} max {:.4}",
        rs.cloud_spacing_median, rs.nearest_distance_median, rs.nearest_distance_p90, rs.nearest_distance_max
    );
    println!("| queries | seconds | CPU seconds | CPU / reference | CVs queried | ao differs | ao max | ao p99 | indirect max | indirect p99 |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let row = |name: String, v: &[CvValues], s: &TransferStats, t: f64, c: f64| {
        let mut dao = Vec::with_capacity(n_cvs);
        let mut dind = Vec::new();
        let mut differ = 0usize;
        for (a, b) in v.iter().zip(&reference) {
            for (x, y) in a.ao.iter().zip(&b.ao) {
                differ += usize::from(x.to_bits() != y.to_bits());
                dao.push((x - y).abs());
            }
            if let (Some(ia), Some(ib)) = (&a.indirect, &b.indirect) {
                dind.extend(ia.iter().zip(ib).map(|(x, y)| (*x - *y).abs().max_element()));
            }
        }
        let stat = |d: &mut Vec<f32>| -> String {
            if d.is_empty() {
                return "–".into();
            }
            d.sort_unstable_by(f32::total_cmp);
            let p99 = d[((d.len() - 1) as f64 * 0.99).round() as usize];
            format!("{:.4} | {:.4}", d[d.len() - 1], p99)
        };
        println!(
            "| {name} | {t:.3} | {c:.2} | {:.2} | {:.1} % | {differ} | {} | {} |",
            c / rc,
            100.0 * s.queried as f64 / n_cvs as f64,
            stat(&mut dao),
            stat(&mut dind)
        );
    };
    row("Independent (reference)".into(), &reference, &rs, rt, rc);
    let (v, s, t, c) = go(Queries::EveryCv);
    row("EveryCv".into(), &v, &s, t, c);
    for &fr in &fractions {
        let (v, s, t, c) = go(Queries::AlongCurve(fr));
        row(format!("AlongCurve({fr})"), &v, &s, t, c);
    }
}
