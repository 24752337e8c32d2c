//! Filter stage: exact vs the default speed-ups, by cloud size and radius;
//! the defaults on 1M and 1.3M points.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use hairgi::filter::synthetic::{clumped_groom, Groom};
use hairgi::filter::{filter, FilterParams};

fn bench_filter(c: &mut Criterion) {
    let mut group = c.benchmark_group("filter");
    group.sample_size(10);
    for n_points in [25_000usize, 100_000] {
        let groom = Groom::default();
        let n_hairs = n_points / groom.points_per_hair;
        let points = clumped_groom(&Groom {
            n_hairs,
            n_clumps: (n_hairs / 20).max(1),
            ..groom
        });
        for radius in [0.25f32, 0.5] {
            for (mode, params) in [
                (
                    "exact",
                    FilterParams {
                        radius: Some(radius),
                        ..FilterParams::default().exact()
                    },
                ),
                (
                    "default",
                    FilterParams {
                        radius: Some(radius),
                        ..FilterParams::default()
                    },
                ),
            ] {
                let id = BenchmarkId::new(mode, format!("n{n_points}_r{radius}"));
                group.bench_with_input(id, &params, |b, params| {
                    b.iter(|| filter(points.clone(), params).unwrap())
                });
            }
        }
    }
    // The speed target (`docs/experiments/filter.md`, "Speed"): 1M and 1.3M points at
    // the defaults (default R included), 2 threads.
    for n_points in [1_000_000usize, 1_300_000] {
        let groom = Groom::default();
        let n_hairs = n_points / groom.points_per_hair;
        let points = clumped_groom(&Groom {
            n_hairs,
            n_clumps: (n_hairs / 20).max(1),
            ..groom
        });
        let id = BenchmarkId::new("default", format!("n{n_points}_default_radius"));
        group.bench_with_input(id, &FilterParams::default(), |b, params| {
            b.iter(|| filter(points.clone(), params).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, bench_filter);
criterion_main!(benches);
