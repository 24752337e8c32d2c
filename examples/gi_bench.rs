//! GI benchmark: a clumpy hair-like cloud over a ground plane.
//!
//! ```text
//! cargo run --release --example gi_bench -- [n_surfels (1000000)] [n_receivers (250000)] [n_exact (2000)]
//! /usr/bin/time -v target/release/examples/gi_bench 1000000 250000 2000
//! ```
//! Prints the timings, receivers per second, and the AO and colour error of
//! `approx` against `exact` on an evenly strided subset of the receivers.

use glam::{Mat3, Vec3};
use hairgi::gi::{direct_lighting, gi, GiMode, GiParams, Receivers};
use hairgi::rng::SplitMix64 as Rng;
use hairgi::types::{Light, LightKind, NoProgress, Progress};
use std::time::Instant;

#[path = "common/scene.rs"]
mod common;
use common::scene;

/// Prints every tenth of the way, with the elapsed time.
struct Tenths(Instant, std::sync::atomic::AtomicUsize);
impl Progress for Tenths {
    fn update(&self, stage: &str, done: usize, total: usize) {
        let tenth = done * 10 / total.max(1);
        if self.1.fetch_max(tenth, std::sync::atomic::Ordering::Relaxed) < tenth {
            eprintln!("  {stage}: {done}/{total} after {:.1}s", self.0.elapsed().as_secs_f64());
        }
    }
}

fn main() {
    let args: Vec<usize> = std::env::args().skip(1).map(|a| a.parse().expect("numbers: n_surfels n_receivers n_exact")).collect();
    let n_surfels = args.first().copied().unwrap_or(1_000_000);
    let n_receivers = args.get(1).copied().unwrap_or(250_000);
    let n_exact = args.get(2).copied().unwrap_or(2000);
    let params = GiParams::default();

    let t = Instant::now();
    let mut s = scene(n_surfels);
    println!("scene: {} surfels in {:.2}s", s.len(), t.elapsed().as_secs_f64());

    let lights = vec![
        Light { name: "/Sun".into(), kind: LightKind::Distant { direction: Vec3::new(0.4, 0.3, -1.0).normalize(), angle_deg: 0.0 }, color: Vec3::splat(3.0) },
        Light { name: "/Sky".into(), kind: LightKind::Dome { texture: None, local_from_dome: Mat3::IDENTITY }, color: Vec3::new(0.3, 0.4, 0.6) },
    ];
    // Direct lighting from the sun only (one shadow ray per surfel); the dome
    // reaches the receivers through the gather's unoccluded directions.
    let t = Instant::now();
    direct_lighting(&mut s, &lights[..1], &params);
    let direct_s = t.elapsed().as_secs_f64();
    println!("direct lighting (sun, 1 shadow ray/surfel): {direct_s:.2}s");

    // Receivers: 80% hair points (evenly strided), 20% ground points.
    let n_plane = n_surfels / 5;
    let n_hair_r = n_receivers * 4 / 5;
    let mut r = Receivers::default();
    let hair = n_plane..s.len();
    let stride = (hair.len() / n_hair_r.max(1)).max(1);
    for i in hair.step_by(stride).take(n_hair_r) {
        r.p.push(s.p[i]);
        r.n.push(s.n[i]);
    }
    let mut rng = Rng::new(7);
    while r.p.len() < n_receivers {
        r.p.push(Vec3::new(rng.next_f32() * 8.0 - 4.0, rng.next_f32() * 8.0 - 4.0, 0.0));
        r.n.push(Vec3::Z);
    }

    let out = gi(&s, &r, &lights, &params, &Tenths(Instant::now(), 0.into()));
    let st = &out.stats;
    println!(
        "gi approx: {} receivers, build {:.2}s, gather {:.2}s, {:.0} receivers/s, {} nodes, depth {}, per receiver: {:.1} clusters, {:.1} discs ray-cast, {:.1} discs splatted, {:.1} nodes culled",
        r.p.len(),
        st.build_seconds,
        st.gather_seconds,
        r.p.len() as f64 / st.gather_seconds,
        st.n_nodes,
        st.octree_depth,
        st.mean_clusters,
        st.mean_discs_raster,
        st.mean_discs_splat,
        st.mean_culled
    );
    let mean_ao = out.ao.iter().map(|&a| a as f64).sum::<f64>() / out.ao.len() as f64;
    println!("mean AO {mean_ao:.4}");

    // Exact on an evenly strided subset.
    let step = (r.p.len() / n_exact.max(1)).max(1);
    let idx: Vec<usize> = (0..r.p.len()).step_by(step).take(n_exact).collect();
    let sub = Receivers { p: idx.iter().map(|&i| r.p[i]).collect(), n: idx.iter().map(|&i| r.n[i]).collect(), ..Default::default() };
    let ex = gi(&s, &sub, &lights, &GiParams { mode: GiMode::Exact, ..params.clone() }, &NoProgress);
    let ind_a = out.indirect.as_ref().unwrap();
    let ind_e = ex.indirect.as_ref().unwrap();
    let (mut ae, mut amax, mut ce, mut cmean) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for (k, &i) in idx.iter().enumerate() {
        let d = (out.ao[i] - ex.ao[k]).abs() as f64;
        ae += d;
        amax = amax.max(d);
        ce += (ind_a[i] - ind_e[k]).abs().max_element() as f64;
        cmean += ind_e[k].max_element() as f64;
    }
    let n = idx.len() as f64;
    println!(
        "exact on {} receivers: {:.2}s ({:.1} receivers/s); AO mean abs error {:.4}, max {:.4}; indirect mean abs error {:.4} (mean exact indirect max channel {:.4})",
        idx.len(),
        ex.stats.gather_seconds,
        n / ex.stats.gather_seconds,
        ae / n,
        amax,
        ce / n,
        cmean / n
    );
}
