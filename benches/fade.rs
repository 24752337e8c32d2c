//! Fade stage: 1M hair points against a 100k-triangle closed mesh (a torus
//! about the size of a head and shoulders, ~22 units across), the points in a
//! shell from just inside the surface to well past the fade distance.
//!
//! `cargo bench --bench fade`; prints points/s for one timed run, then
//! criterion's measurement (throughput in points).

use std::f32::consts::TAU;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use glam::Vec3;
use hairgi::bvh::TriangleBvh;
use hairgi::fade::{fade, FadeParams};
use hairgi::types::{HairPoints, TriMesh};

const N_POINTS: usize = 1_000_000;
const N_U: u32 = 250;
const N_V: u32 = 200; // 2 * 250 * 200 = 100k triangles
const MAJOR: f32 = 8.0;
const MINOR: f32 = 3.0;
const WIDTH: f32 = 0.025; // default D = 20 * 0.025 = 0.5

fn torus() -> TriMesh {
    let mut positions = Vec::new();
    for i in 0..N_U {
        let a = i as f32 / N_U as f32 * TAU;
        for j in 0..N_V {
            let b = j as f32 / N_V as f32 * TAU;
            let r = MAJOR + MINOR * b.cos();
            positions.push(Vec3::new(r * a.cos(), r * a.sin(), MINOR * b.sin()));
        }
    }
    let id = |i: u32, j: u32| (i % N_U) * N_V + (j % N_V);
    let mut triangles = Vec::new();
    for i in 0..N_U {
        for j in 0..N_V {
            triangles.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            triangles.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    let n = positions.len();
    TriMesh {
        name: "/body".into(),
        positions,
        triangles,
        vertex_normals: vec![Vec3::ZERO; n],
        vertex_albedo: vec![Vec3::splat(0.18); n],
        collide: true,
    }
}

/// SplitMix64 of the index, mapped to [0, 1).
fn hash01(i: u64) -> f32 {
    let mut z = i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
}

fn points() -> HairPoints {
    let p: Vec<Vec3> = (0..N_POINTS as u64)
        .map(|i| {
            let a = hash01(3 * i) * TAU;
            let b = hash01(3 * i + 1) * TAU;
            // From 0.2 inside the surface to 1.3 outside (D = 0.5).
            let r = MINOR + (hash01(3 * i + 2) * 1.5 - 0.2);
            let ring = MAJOR + r * b.cos();
            Vec3::new(ring * a.cos(), ring * a.sin(), r * b.sin())
        })
        .collect();
    let n = p.len();
    HairPoints {
        p,
        width: vec![WIDTH; n],
        area: vec![WIDTH * 0.1; n],
        color: vec![Vec3::new(0.5, 0.3, 0.1); n],
        prim: vec![0; n],
        curve: (0..n as u32).collect(),
        u: vec![0.5; n],
        normal: vec![Vec3::Z; n],
        ..Default::default()
    }
}

fn bench(c: &mut Criterion) {
    let mesh = torus();
    let cloud = points();

    let t = Instant::now();
    let bvh = TriangleBvh::build(&[&mesh]);
    let build_s = t.elapsed().as_secs_f64();
    let mut once = cloud.clone();
    let t = Instant::now();
    let stats = fade(&mut once, &bvh, &FadeParams::default());
    let fade_s = t.elapsed().as_secs_f64();
    println!(
        "fade: {} triangles (BVH build {:.1} ms), {} points in {:.3} s = {:.2} M points/s \
         on {} threads; D = {}, out {}, fully {}, partially {}, inside {}",
        bvh.n_triangles(),
        build_s * 1e3,
        N_POINTS,
        fade_s,
        N_POINTS as f64 / fade_s / 1e6,
        rayon::current_num_threads(),
        stats.distance,
        stats.points_out,
        stats.faded_fully,
        stats.faded_partially,
        stats.points_inside,
    );

    let mut group = c.benchmark_group("fade");
    group.sample_size(10);
    group.throughput(Throughput::Elements(N_POINTS as u64));
    group.bench_function("1M_points_100k_triangles", |b| {
        b.iter_batched(
            || cloud.clone(),
            |mut pts| fade(&mut pts, &bvh, &FadeParams::default()),
            BatchSize::LargeInput,
        )
    });
    group.bench_function("bvh_build_100k_triangles", |b| b.iter(|| TriangleBvh::build(&[&mesh])));
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
