//! Time of the direct lighting (`gi::direct_lighting`: shadow rays through the
//! octree), on the synthetic scene of `gi_bench` or on a frame's surfels.
//!
//! ```text
//! cargo run --release --example direct_bench -- [N_SURFELS (1000000)] [--load DIR] [--repeats N] [--save FILE | --compare FILE]
//! ```
//! The synthetic scene (`examples/common/scene.rs`: clumps of strands over a
//! ground plane, every surfel facing somewhere) is lit as the example groom
//! is: a distant key light of angle 1° and a constant dome, 16 shadow rays
//! each at the defaults. `--load DIR` reads the surfels and lights of one
//! frame instead, as little-endian files without a header: `p.f32`, `n.f32`, `albedo.f32`, `tangent.f32` (x y z per
//! surfel), `area.f32`, `length.f32`, `spread.f32` (one per surfel),
//! `two_sided.u8`, and `lights.txt`: one light a line, `distant DX DY DZ
//! ANGLE_DEG R G B` or `dome R G B` followed by the 9 numbers of its
//! `local_from_dome` matrix (columns). Prints the wall and CPU seconds of each
//! run on the current rayon pool (`RAYON_NUM_THREADS`), the fastest last, and
//! the shadow rays a second. `--save FILE` writes the bits of every surfel's
//! radiosity; `--compare FILE` counts the surfels whose bits differ from such
//! a file (written by another build) and exits with an error when any does.

use glam::{Mat3, Vec3};
use hairgi::gi::{direct_lighting, GiParams, Surfels};
use hairgi::types::{Light, LightKind};
use std::time::Instant;

#[path = "common/scene.rs"]
mod common;

fn floats(dir: &str, name: &str) -> Vec<f32> {
    let b = std::fs::read(format!("{dir}/{name}")).unwrap_or_else(|e| panic!("{dir}/{name}: {e}"));
    b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect()
}

fn vec3s(dir: &str, name: &str) -> Vec<Vec3> {
    floats(dir, name).chunks_exact(3).map(Vec3::from_slice).collect()
}

fn load(dir: &str) -> (Surfels, Vec<Light>) {
    let s = Surfels {
        p: vec3s(dir, "p.f32"),
        n: vec3s(dir, "n.f32"),
        area: floats(dir, "area.f32"),
        albedo: vec3s(dir, "albedo.f32"),
        radiosity: Vec::new(),
        side: Vec::new(),
        two_sided: std::fs::read(format!("{dir}/two_sided.u8")).expect("two_sided.u8").iter().map(|&b| b != 0).collect(),
        tangent: vec3s(dir, "tangent.f32"),
        length: floats(dir, "length.f32"),
        spread: floats(dir, "spread.f32"),
    };
    let text = std::fs::read_to_string(format!("{dir}/lights.txt")).expect("lights.txt");
    let lights = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|line| {
            let mut words = line.split_whitespace();
            let kind = words.next().expect("a light kind");
            let x: Vec<f32> = words.map(|w| w.parse().unwrap_or_else(|_| panic!("lights.txt: {line}"))).collect();
            match kind {
                "distant" => Light {
                    name: "/Distant".into(),
                    kind: LightKind::Distant { direction: Vec3::new(x[0], x[1], x[2]), angle_deg: x[3] },
                    color: Vec3::new(x[4], x[5], x[6]),
                },
                "dome" => Light {
                    name: "/Dome".into(),
                    kind: LightKind::Dome { texture: None, local_from_dome: Mat3::from_cols_slice(&x[3..12]) },
                    color: Vec3::new(x[0], x[1], x[2]),
                },
                _ => panic!("lights.txt: unknown light {kind}"),
            }
        })
        .collect();
    (s, lights)
}

/// CPU seconds of this process (all threads), from /proc.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value_of = |flag: &str| args.iter().position(|a| a == flag).map(|i| args.get(i + 1).unwrap_or_else(|| panic!("{flag} needs a value")).clone());
    let repeats: usize = value_of("--repeats").map_or(1, |r| r.parse().expect("--repeats N"));
    let (mut s, lights, dir) = match value_of("--load") {
        Some(dir) => {
            let (s, lights) = load(&dir);
            (s, lights, dir)
        }
        None => {
            let n: usize = args.first().filter(|a| !a.starts_with("--")).map_or(1_000_000, |a| a.parse().expect("N_SURFELS"));
            let lights = vec![
                Light { name: "/Key".into(), kind: LightKind::Distant { direction: Vec3::new(0.4, 0.3, -1.0).normalize(), angle_deg: 1.0 }, color: Vec3::new(3.0, 2.64, 2.16) },
                Light { name: "/Dome".into(), kind: LightKind::Dome { texture: None, local_from_dome: Mat3::IDENTITY }, color: Vec3::new(0.36, 0.4, 0.5) },
            ];
            (common::scene(n), lights, format!("synthetic scene of {n} surfels"))
        }
    };
    let params = GiParams::default();
    let lit = s.n.iter().zip(&s.p).filter(|(n, p)| n.normalize_or_zero() != Vec3::ZERO && p.is_finite()).count();
    let rays_per_light: usize = lights
        .iter()
        .map(|l| match l.kind {
            LightKind::Distant { angle_deg, .. } if angle_deg <= 0.0 => 1,
            _ => params.light_samples.max(1) as usize,
        })
        .sum();
    println!("{}: {} surfels, {} lit, {} lights, at most {} shadow rays each, {} rayon threads", dir, s.len(), lit, lights.len(), rays_per_light, rayon::current_num_threads());
    for _ in 0..repeats {
        let (t0, c0) = (Instant::now(), cpu_seconds());
        direct_lighting(&mut s, &lights, &params);
        let wall = t0.elapsed().as_secs_f64();
        let cpu = c0.zip(cpu_seconds()).map_or(f64::NAN, |(a, b)| b - a);
        println!("  run: {wall:.3} s wall, {cpu:.2} s CPU, {:.2} M shadow rays/s at most", (lit * rays_per_light) as f64 / wall / 1e6);
    }
    let bits: Vec<u8> = s.radiosity.iter().flat_map(|v| v.to_array()).flat_map(|f| f.to_le_bytes()).collect();
    if let Some(file) = value_of("--save") {
        std::fs::write(&file, &bits).unwrap_or_else(|e| panic!("{file}: {e}"));
    }
    if let Some(file) = value_of("--compare") {
        let reference = std::fs::read(&file).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(reference.len(), bits.len(), "{file}: another surfel count");
        let differ = bits.chunks_exact(12).zip(reference.chunks_exact(12)).filter(|(a, b)| a != b).count();
        println!("  {differ} of {} surfels differ from {file} in some bit", s.len());
        if differ > 0 {
            std::process::exit(1);
        }
    }
}
