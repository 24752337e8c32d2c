//! The synthetic scene of the GI benchmarks (`gi_bench`, `direct_bench`).

use glam::Vec3;
use hairgi::gi::Surfels;
// SplitMix64: a deterministic scene whatever the platform.
use hairgi::rng::SplitMix64 as Rng;

/// 20% of the surfels tile a 20 × 20 ground plane; the rest are strands of 40
/// strand pieces (width 0.01, step 0.02), 50 strands per clump, clumps rooted
/// on a unit half-sphere "head" 1 above the ground and falling down.
pub fn scene(n_surfels: usize) -> Surfels {
    let mut rng = Rng::new(2010);
    let mut s = Surfels::default();
    let n_plane = n_surfels / 5;
    let k = (n_plane as f32).sqrt().floor() as usize;
    let h = 20.0 / k as f32;
    for i in 0..k {
        for j in 0..k {
            let p = Vec3::new(i as f32 * h - 10.0 + 0.5 * h, j as f32 * h - 10.0 + 0.5 * h, 0.0);
            s.push(p, Vec3::Z, h * h, Vec3::new(0.2, 0.5, 0.2), false);
        }
    }
    let per_strand = 40;
    let n_strands = (n_surfels - s.len()) / per_strand;
    let head = Vec3::new(0.0, 0.0, 2.0);
    let mut clump_root = Vec3::ZERO;
    let mut clump_dir = Vec3::ZERO;
    for i in 0..n_strands {
        if i % 50 == 0 {
            let mut d = rng.unit_vector();
            d.z = d.z.abs();
            clump_root = head + d;
            clump_dir = (d + Vec3::new(0.0, 0.0, -1.5)).normalize();
        }
        let mut p = clump_root + rng.unit_vector() * 0.06;
        let mut dir = clump_dir;
        let mut axis = clump_root;
        for _ in 0..per_strand {
            let out = (p - axis) - clump_dir * (p - axis).dot(clump_dir);
            let n = out.try_normalize().unwrap_or_else(|| clump_dir.any_orthonormal_vector());
            let next = (dir + rng.unit_vector() * 0.05).normalize();
            s.push_strand(p, n, dir, 0.02, 0.01 * 0.02, Vec3::new(0.55, 0.35, 0.15), 0.0);
            dir = next;
            p += dir * 0.02;
            axis += clump_dir * 0.02;
        }
    }
    s
}
