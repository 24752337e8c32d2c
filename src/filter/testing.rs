//! Fixtures shared by the filter's tests.

use super::synthetic::{clumped_groom, Groom, Rng};
use super::FilterParams;
use crate::types::HairPoints;
use glam::Vec3;

/// Area of each test point: a power of two, so sums of a few thousand are exact in f32.
pub(super) const AREA: f32 = 1.0 / 1024.0;

/// Points of width 0.01 and area [`AREA`], `curve` = row (the identity the
/// tests follow through the filter).
pub(super) fn cloud(ps: Vec<Vec3>) -> HairPoints {
    let n = ps.len();
    HairPoints {
        p: ps,
        width: vec![0.01; n],
        area: vec![AREA; n],
        curve: (0..n as u32).collect(),
        ..Default::default()
    }
}

/// The defaults at `radius`, both speed-ups off.
pub(super) fn exact(radius: f32) -> FilterParams {
    FilterParams {
        radius: Some(radius),
        ..FilterParams::default().exact()
    }
}

/// `n` seeded points uniform in a ball of `radius` about the origin.
pub(super) fn ball(n: usize, radius: f32, seed: u64) -> Vec<Vec3> {
    let mut rng = Rng::new(seed);
    (0..n).map(|_| rng.in_ball() * radius).collect()
}

/// Angle between two directions, degrees.
pub(super) fn angle_deg(a: Vec3, b: Vec3) -> f32 {
    a.normalize()
        .dot(b.normalize())
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

/// 12,000 points: 400 hairs of 30 points in 20 clumps on a head of radius 3.
pub(super) fn small_groom() -> HairPoints {
    clumped_groom(&Groom {
        n_hairs: 400,
        points_per_hair: 30,
        n_clumps: 20,
        head_radius: 3.0,
        hair_length: 4.0,
        clump_radius: 0.5,
        ..Groom::default()
    })
}
