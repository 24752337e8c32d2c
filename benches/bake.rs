//! Validate, plan and bake on a synthetic groom: one prim of 10,000 cubic
//! B-spline curves × 100 CVs, seen by a 1920 × 1080 camera.

use std::time::Instant;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use glam::{Mat4, Vec3};
use hairgi::bake::{bake, plan, BakeParams};
use hairgi::curves::validate;
use hairgi::types::{Camera, CurveBasis, CurveType, CurveWrap, HairCurves, Interpolation, Primvar};

const N_CURVES: usize = 10_000;
const N_CVS: usize = 100;

/// 100 × 100 roots 0.2 apart on the xz plane; each curve hangs 10 units
/// down (−y) with a wave; vertex widths taper from root to tip.
fn groom(phase: f32) -> HairCurves {
    let mut points = Vec::with_capacity(N_CURVES * N_CVS);
    let mut widths = Vec::with_capacity(N_CURVES * N_CVS);
    for c in 0..N_CURVES {
        let root = Vec3::new((c % 100) as f32 * 0.2 - 10.0, 5.0, (c / 100) as f32 * 0.2 - 10.0);
        for k in 0..N_CVS {
            let s = k as f32 * 0.1;
            let wave = (s * 1.7 + c as f32 * 0.37 + phase).sin() * 0.3;
            points.push(root + Vec3::new(wave, -s, (s * 1.1 + phase).cos() * 0.2));
            widths.push(0.02 * (1.0 - k as f32 / N_CVS as f32) + 0.002);
        }
    }
    HairCurves {
        name: "/Groom/hair".into(),
        curve_type: CurveType::Cubic,
        basis: CurveBasis::Bspline,
        wrap: CurveWrap::Nonperiodic,
        curve_vertex_counts: vec![N_CVS as i32; N_CURVES],
        points,
        widths: Some(Primvar { values: widths, interpolation: Interpolation::Vertex }),
        display_color: Some(Primvar { values: vec![Vec3::new(0.4, 0.25, 0.1)], interpolation: Interpolation::Constant }),
        curve_ids: None,
    }
}

fn camera() -> Camera {
    let view = Mat4::look_at_rh(Vec3::new(0.0, 0.0, 40.0), Vec3::ZERO, Vec3::Y);
    let proj = Mat4::perspective_rh_gl(40f32.to_radians(), 16.0 / 9.0, 0.1, 1000.0);
    Camera { name: "/cam".into(), clip_from_local: proj * view, resolution: [1920, 1080] }
}

fn benches(c: &mut Criterion) {
    let hair0 = groom(0.0);
    let hair1 = groom(0.5);
    let cam = camera();
    let params = BakeParams::default();
    let set0 = validate(hair0.clone()).unwrap().0;
    let set1 = validate(hair1).unwrap().0;
    let sets0 = [set0];
    let sets1 = [set1];
    let the_plan = plan(&sets0, Some(&cam), &params);
    let (points, stats, _) = bake(&sets1, &the_plan, &params);
    println!(
        "groom: {N_CURVES} curves x {N_CVS} CVs; chosen {} curves, {} points",
        stats.curves_chosen,
        points.len()
    );
    // One direct timing of each stage, for a points/s figure.
    let t = Instant::now();
    let _ = validate(hair0.clone()).unwrap();
    let t_validate = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let p = plan(&sets0, Some(&cam), &params);
    let t_plan = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let (pts, _, _) = bake(&sets1, &p, &params);
    let t_bake = t.elapsed().as_secs_f64();
    println!(
        "single run: validate {:.1} ms, plan {:.1} ms, bake {:.1} ms; bake {:.2} M points/s, plan {:.2} M points/s",
        t_validate * 1e3,
        t_plan * 1e3,
        t_bake * 1e3,
        pts.len() as f64 / t_bake / 1e6,
        pts.len() as f64 / t_plan / 1e6
    );

    let mut g = c.benchmark_group("bake");
    g.sample_size(10);
    g.throughput(Throughput::Elements((N_CURVES * N_CVS) as u64));
    g.bench_function("validate_10k_x_100", |b| {
        b.iter_batched(|| hair0.clone(), |h| validate(h).unwrap(), BatchSize::LargeInput)
    });
    g.throughput(Throughput::Elements(points.len() as u64));
    g.bench_function("plan_10k_x_100", |b| b.iter(|| plan(&sets0, Some(&cam), &params)));
    g.bench_function("bake_10k_x_100", |b| b.iter(|| bake(&sets1, &the_plan, &params)));
    g.finish();
}

criterion_group!(bake_benches, benches);
criterion_main!(bake_benches);
