//! Synthetic clouds for tests, benchmarks and parameter sweeps.

use crate::rng::{splitmix64, SplitMix64};
use crate::types::HairPoints;
use glam::Vec3;

/// A seeded stream of uniform numbers in [0, 1): SplitMix64 with
/// increment 1 from the hashed seed (the values `splitmix64(splitmix64(seed) + k)`,
/// k = 1, 2, …).
pub struct Rng(SplitMix64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(SplitMix64::with_gamma(splitmix64(seed).wrapping_add(1), 1))
    }
    pub fn next_f32(&mut self) -> f32 {
        self.0.next_f32()
    }
    /// Uniform in the unit ball.
    pub fn in_ball(&mut self) -> Vec3 {
        loop {
            let v = Vec3::new(self.next_f32(), self.next_f32(), self.next_f32()) * 2.0 - 1.0;
            if v.length_squared() <= 1.0 {
                return v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    // The synthetic clouds of the tests and of `docs/filter.md` depend on
    // these values (computed independently from the splitmix64 definition).
    #[test]
    fn the_stream_is_pinned() {
        let mut r = super::Rng::new(1);
        let v: Vec<u32> = (0..3).map(|_| (r.next_f32() * (1u32 << 24) as f32) as u32).collect();
        assert_eq!(v, [8_836_861, 12_376_539, 11_617_309]);
    }
}

/// A clumped groom on a head.
#[derive(Clone, Debug)]
pub struct Groom {
    pub n_hairs: usize,
    pub points_per_hair: usize,
    pub n_clumps: usize,
    pub head_radius: f32,
    pub hair_length: f32,
    /// Clump radius at the root; clumps narrow to 30% at the tips.
    pub clump_radius: f32,
    /// Hair diameter.
    pub width: f32,
    pub seed: u64,
}

impl Default for Groom {
    /// 4000 hairs of 250 points (1,000,000 points) in 200 clumps, on a
    /// head of radius 10.
    fn default() -> Self {
        Self {
            n_hairs: 4000,
            points_per_hair: 250,
            n_clumps: 200,
            head_radius: 10.0,
            hair_length: 12.0,
            clump_radius: 1.0,
            width: 0.01,
            seed: 1,
        }
    }
}

/// Hairs grow from the upper part of a sphere, outwards then falling, in
/// clumps that follow a shared guide; each point jittered by 2% of the
/// clump radius. `area` = width × point spacing; `curve` = hair index.
pub fn clumped_groom(g: &Groom) -> HairPoints {
    let mut rng = Rng::new(g.seed);
    let clumps: Vec<Vec3> = (0..g.n_clumps)
        .map(|_| loop {
            let d = rng.in_ball();
            if d.y > -0.2 && d.length_squared() > 1e-4 {
                break d.normalize();
            }
        })
        .collect();
    let spacing = g.hair_length / (g.points_per_hair.max(2) - 1) as f32;
    let mut out = HairPoints::default();
    for i_hair in 0..g.n_hairs {
        let dir = clumps[i_hair % g.n_clumps];
        let offset = rng.in_ball() * g.clump_radius;
        for k in 0..g.points_per_hair {
            let s = k as f32 / (g.points_per_hair.max(2) - 1) as f32;
            let guide = dir * (g.head_radius + 0.5 * g.hair_length * s)
                - Vec3::Y * (0.5 * g.hair_length * s * s);
            let guide =
                guide.normalize() * guide.length().max(g.head_radius * (1.0 + 0.05 * s));
            let p = guide + offset * (1.0 - 0.7 * s) + rng.in_ball() * (0.02 * g.clump_radius);
            out.p.push(p);
            out.width.push(g.width);
            out.area.push(g.width * spacing);
            out.color.push(Vec3::splat(0.5));
            out.prim.push(0);
            out.curve.push(i_hair as u32);
            out.u.push(s);
        }
    }
    out
}
