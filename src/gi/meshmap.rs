//! The meshes beyond the near radius along the far field's shared
//! directions (`gi.far_meshes = maps`), as the far hair is: per direction ω
//! one orthographic map of the mesh discs that face against ω (a ray along
//! ω meets their front), each texel listing the discs whose outline along
//! ω overlaps it; every receiver casts its ray along ω against the discs of
//! its texel and takes the first whose centre lies beyond the near radius
//! (the ones within it are the gather's, in the micro-buffer): opaque or
//! open, and that disc's radiosity, per direction, onto the micro-buffer's
//! pixels by the far hair's taps (`FarTaps`). The ray is exact: the texel
//! (about the discs' size, [`TEXEL_OF_DISC`]) only finds the candidates.
//! (Columns through texel centres read bilinearly blurred the meshes by a
//! texel sideways, which at the near radius is an angle: on the fur groom
//! the hair's AO came out 0.004 low at a quarter of a near radius.) Each
//! direction depends only on the discs and the receivers, so the result is
//! the same on any thread count.

use super::microbuffer::CubeLayout;
use super::octree::Octree;
use super::sweep::{scatter, FarField};
use glam::Vec3;
use rayon::prelude::*;

/// A map's texel edge, in mean disc radii: a texel then lists a few discs
/// per surface over it.
pub const TEXEL_OF_DISC: f32 = 1.5;

/// Most texels of one map (a memory bound: each costs 4 bytes and its
/// crossings 8 bytes each); larger meshes get larger texels.
pub const MAX_TEXELS: usize = 1 << 21;

/// How far below a receiver's horizon (the sine of the angle) its maps are
/// read: a pixel's four taps are at most about 26° from it (6 a face side).
pub const BELOW_HORIZON: f32 = 0.6;

/// Directions built at once (each map is dropped once read).
const BATCH: usize = 16;

/// The one-sided discs of `tree` (its mesh surfels), as a map sees them.
#[derive(Clone, Copy)]
pub struct MeshDiscs<'a> {
    pub p: &'a [Vec3],
    pub n: &'a [Vec3],
    /// The radius for exact intersection (the tiling's, `TILE_RADIUS_SCALE`).
    pub radius: &'a [f32],
    pub radiosity: &'a [Vec3],
    pub two_sided: &'a [bool],
}

impl<'a> MeshDiscs<'a> {
    pub fn of(tree: &'a Octree) -> MeshDiscs<'a> {
        MeshDiscs { p: &tree.p, n: &tree.n, radius: &tree.radius, radiosity: &tree.radiosity, two_sided: &tree.two_sided }
    }

    fn len(&self) -> usize {
        self.p.len()
    }

    /// Whether disc `k` is a mesh disc a ray along `w` can meet (its front).
    #[inline]
    fn faces_against(&self, k: usize, w: Vec3) -> bool {
        !self.two_sided[k] && self.radius[k] > 0.0 && self.n[k].dot(w) < -1e-6 && self.p[k].is_finite()
    }
}

/// One direction's map: a grid of texels over the plane ⟂ `w`, each
/// listing the discs whose outline along `w` overlaps it (in disc order).
struct Map {
    w: Vec3,
    e1: Vec3,
    e2: Vec3,
    /// Texel (0, 0)'s lower corner in (e1, e2).
    origin: (f32, f32),
    texel: f32,
    nx: usize,
    ny: usize,
    /// `start[t]..start[t + 1]`: texel t's discs in `cand`.
    start: Vec<u32>,
    cand: Vec<Candidate>,
}

/// A disc as a ray along the map's direction meets it: the line through
/// the point at (u, v) in (e1, e2) meets the disc's plane at
/// `du·e1 + dv·e2 − k·(du·n₁ + dv·n₂)·w` from its centre ((du, dv) from the
/// centre's (u, v); `k = 1/(w·n)`, `nᵢ = n·eᵢ`), at depth
/// `c·w − k·(du·n₁ + dv·n₂)`: inside where
/// `du² + dv² + k²(du·n₁ + dv·n₂)² ≤ r²`.
#[derive(Clone, Copy, Debug)]
struct Candidate {
    u: f32,
    v: f32,
    depth: f32,
    n1: f32,
    n2: f32,
    k: f32,
    r2: f32,
    centre: Vec3,
    disc: u32,
}

impl Candidate {
    /// The depth at which the line through (u, v) crosses the disc.
    #[inline]
    fn crossing(&self, u: f32, v: f32) -> Option<f32> {
        let (du, dv) = (u - self.u, v - self.v);
        let t = self.k * (du * self.n1 + dv * self.n2);
        (du * du + dv * dv + t * t <= self.r2).then_some(self.depth - t)
    }
}

impl Map {
    fn build(discs: &MeshDiscs, w: Vec3, texel: f32) -> Map {
        let e1 = w.any_orthonormal_vector();
        let e2 = w.cross(e1);
        let front: Vec<u32> = (0..discs.len() as u32).filter(|&k| discs.faces_against(k as usize, w)).collect();
        // Each disc's box in (e1, e2): its extent along an axis e is
        // r·√(1 − (n·e)²).
        let extent = |k: usize, e: Vec3| discs.radius[k] * (1.0 - discs.n[k].dot(e).powi(2)).max(0.0).sqrt();
        let (mut lo, mut hi) = ((f32::INFINITY, f32::INFINITY), (f32::NEG_INFINITY, f32::NEG_INFINITY));
        for &k in &front {
            let k = k as usize;
            let (u, v) = (discs.p[k].dot(e1), discs.p[k].dot(e2));
            let (a, b) = (extent(k, e1), extent(k, e2));
            lo = (lo.0.min(u - a), lo.1.min(v - b));
            hi = (hi.0.max(u + a), hi.1.max(v + b));
        }
        let mut map = Map { w, e1, e2, origin: lo, texel, nx: 0, ny: 0, start: vec![0], cand: Vec::new() };
        if front.is_empty() || !(hi.0 >= lo.0 && hi.1 >= lo.1) {
            return map;
        }
        let mut texel = texel;
        let cells = |t: f32| (((hi.0 - lo.0) / t).floor() as usize + 1, ((hi.1 - lo.1) / t).floor() as usize + 1);
        while cells(texel).0 * cells(texel).1 > MAX_TEXELS {
            texel *= 1.25;
        }
        (map.nx, map.ny) = cells(texel);
        map.texel = texel;
        // Every (texel, disc) whose box overlaps, then by texel (a counting
        // sort: within a texel in disc order).
        let cell = |x: f32, o: f32, n: usize| (((x - o) / texel).floor().max(0.0) as usize).min(n - 1);
        let mut found: Vec<(u32, u32)> = Vec::with_capacity(4 * front.len());
        for (f, &k) in front.iter().enumerate() {
            let kk = k as usize;
            let (u, v) = (discs.p[kk].dot(e1), discs.p[kk].dot(e2));
            let (a, b) = (extent(kk, e1), extent(kk, e2));
            for j in cell(v - b, lo.1, map.ny)..=cell(v + b, lo.1, map.ny) {
                for i in cell(u - a, lo.0, map.nx)..=cell(u + a, lo.0, map.nx) {
                    found.push(((j * map.nx + i) as u32, f as u32));
                }
            }
        }
        let mut count = vec![0u32; map.nx * map.ny + 1];
        for &(t, _) in &found {
            count[t as usize + 1] += 1;
        }
        for t in 0..map.nx * map.ny {
            count[t + 1] += count[t];
        }
        let of = |k: u32| {
            let kk = k as usize;
            let (c, n) = (discs.p[kk], discs.n[kk]);
            Candidate { u: c.dot(e1), v: c.dot(e2), depth: c.dot(w), n1: n.dot(e1), n2: n.dot(e2), k: 1.0 / w.dot(n), r2: discs.radius[kk] * discs.radius[kk], centre: c, disc: k }
        };
        let mut fill = count.clone();
        let blank = Candidate { u: 0.0, v: 0.0, depth: 0.0, n1: 0.0, n2: 0.0, k: 0.0, r2: -1.0, centre: Vec3::ZERO, disc: 0 };
        let mut cand = vec![blank; found.len()];
        for &(t, f) in &found {
            let at = fill[t as usize] as usize;
            cand[at] = of(front[f as usize]);
            fill[t as usize] += 1;
        }
        (map.start, map.cand) = (count, cand);
        map
    }

    /// What the ray from `x` along the map's direction meets first: nothing
    /// (`Open`), a disc whose centre lies within the near radius (`reach2`
    /// its square; `Near`: the gather's, in the micro-buffer) or one beyond
    /// it, with its radiosity.
    fn read(&self, discs: &MeshDiscs, x: Vec3, reach2: f32) -> Hit {
        if self.nx == 0 || !x.is_finite() {
            return Hit::Open;
        }
        let (u, v) = (x.dot(self.e1), x.dot(self.e2));
        let (fi, fj) = ((u - self.origin.0) / self.texel, (v - self.origin.1) / self.texel);
        if !(fi >= 0.0 && fj >= 0.0 && fi < self.nx as f32 && fj < self.ny as f32) {
            return Hit::Open;
        }
        let t = fj as usize * self.nx + fi as usize;
        let depth_x = x.dot(self.w);
        let mut best: Option<(f32, &Candidate)> = None;
        for c in &self.cand[self.start[t] as usize..self.start[t + 1] as usize] {
            if let Some(d) = c.crossing(u, v) {
                if d > depth_x && best.is_none_or(|(b, _)| d < b) {
                    best = Some((d, c));
                }
            }
        }
        match best {
            None => Hit::Open,
            Some((_, c)) if (c.centre - x).length_squared() < reach2 => Hit::Near,
            Some((_, c)) => Hit::Far(discs.radiosity[c.disc as usize]),
        }
    }
}

/// What a receiver's ray along a map's direction meets first.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Hit {
    Open,
    /// A disc within the near radius: the gather's.
    Near,
    /// A disc beyond it, and its radiosity.
    Far(Vec3),
}

impl Hit {
    /// The uncovered fraction, negative for `Near` (left out of the taps'
    /// interpolation, `FarTaps::mesh_cover`).
    fn t(self) -> f32 {
        match self {
            Hit::Open => 1.0,
            Hit::Near => -1.0,
            Hit::Far(_) => 0.0,
        }
    }
    /// As a coverage: 0 or 1, −1 for `Near`.
    fn a(self) -> f32 {
        match self {
            Hit::Open => 0.0,
            Hit::Near => -1.0,
            Hit::Far(_) => 1.0,
        }
    }
    fn col(self) -> Vec3 {
        match self {
            Hit::Far(l) => l,
            _ => Vec3::ZERO,
        }
    }
}

/// The meshes of `tree` beyond `start` of every receiver `x`, along `dirs`
/// (and, for the colour, along `color_dirs` when those are a set of their
/// own), in the far hair's form ([`FarField`]): per direction `t` 1 where
/// the ray meets no disc, 0 where it meets one beyond `start` first, −1
/// where one within it (the gather's; left out of the taps'
/// interpolation, `FarTaps::mesh_cover`); `l` the radiosity of the disc
/// beyond `start` it meets, else 0; `a` the same as a coverage (0 or 1, −1)
/// along the colour directions.
///
/// A receiver with a normal (`normals`, not zero) reads no direction more than
/// [`BELOW_HORIZON`] below its horizon (nothing there is weighted; the
/// taps of a pixel above it reach at most one direction's spacing below).
pub fn mesh_far(tree: &Octree, dirs: &CubeLayout, color_dirs: Option<&CubeLayout>, x: &[Vec3], normals: &[Vec3], start: f32, want_color: bool) -> FarField {
    let discs = MeshDiscs::of(tree);
    let color_dirs = color_dirs.filter(|c| want_color && c.res != dirs.res);
    let (k_total, kc_total) = (dirs.n_pixels(), color_dirs.map_or(dirs.n_pixels(), |c| c.n_pixels()));
    let n = x.len();
    let mut out = FarField::open(n, dirs, color_dirs, want_color);
    if n == 0 || discs.len() == 0 {
        return out;
    }
    let order = crate::spatial::morton_order(x);
    let mut rank = vec![0u32; order.len()];
    for (i, &r) in order.iter().enumerate() {
        rank[r as usize] = i as u32;
    }
    let sorted: Vec<(Vec3, Vec3)> = order.iter().map(|&r| (x[r as usize], normals[r as usize].normalize_or_zero())).collect();
    let (mut rsum, mut rn) = (0.0f64, 0usize);
    for k in 0..discs.len() {
        if !discs.two_sided[k] && discs.radius[k] > 0.0 && discs.radius[k].is_finite() {
            rsum += discs.radius[k] as f64;
            rn += 1;
        }
    }
    if rn == 0 {
        return out;
    }
    let texel = TEXEL_OF_DISC * (rsum / rn as f64) as f32;
    let reach2 = start * start;
    let read_all = |w: Vec3| -> Vec<Hit> {
        let map = Map::build(&discs, w, texel);
        // In the receivers' Morton order (`rank[r]`: receiver r's place in
        // it): neighbours read neighbouring texels, which stay in cache.
        sorted
            .iter()
            .map(|&(xr, nr)| if nr == Vec3::ZERO || nr.dot(w) >= -BELOW_HORIZON { map.read(&discs, xr, reach2) } else { Hit::Open })
            .collect()
    };
    let together = want_color && color_dirs.is_none();
    for k0 in (0..k_total).step_by(BATCH) {
        let k1 = (k0 + BATCH).min(k_total);
        let batch: Vec<Vec<Hit>> = (k0..k1).into_par_iter().map(|k| read_all(dirs.dir[k])).collect();
        scatter(&mut out.t, k_total, k0, &batch, |b, r| b[rank[r] as usize].t());
        if together {
            scatter(&mut out.l, k_total, k0, &batch, |b, r| b[rank[r] as usize].col());
        }
    }
    if let Some(cd) = color_dirs {
        for k0 in (0..kc_total).step_by(BATCH) {
            let k1 = (k0 + BATCH).min(kc_total);
            let batch: Vec<Vec<Hit>> = (k0..k1).into_par_iter().map(|k| read_all(cd.dir[k])).collect();
            scatter(&mut out.l, kc_total, k0, &batch, |b, r| b[rank[r] as usize].col());
            scatter(&mut out.a, kc_total, k0, &batch, |b, r| b[rank[r] as usize].a());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gi::Surfels;

    /// A square of `m × m` one-sided discs tiling `size × size` at height
    /// `z`, facing down (−z), radiosity `col`.
    fn ceiling(m: usize, size: f32, z: f32, col: Vec3) -> Surfels {
        let mut s = Surfels::default();
        let h = size / m as f32;
        for i in 0..m {
            for j in 0..m {
                let p = Vec3::new(-0.5 * size + (i as f32 + 0.5) * h, -0.5 * size + (j as f32 + 0.5) * h, z);
                s.push(p, -Vec3::Z, h * h, col, false);
                s.radiosity[i * m + j] = col;
            }
        }
        s
    }

    #[test]
    fn a_tiled_ceiling_covers_the_rays_that_meet_it_and_no_others() {
        let col = Vec3::new(0.3, 0.2, 0.1);
        let tree = Octree::build(&ceiling(60, 6.0, 2.0, col));
        let discs = MeshDiscs::of(&tree);
        let up = Vec3::new(0.1, 0.05, 1.0).normalize();
        let map = Map::build(&discs, up, 0.15);
        // Below the middle of the ceiling: its colour.
        assert_eq!(map.read(&discs, Vec3::ZERO, 0.0), Hit::Far(col));
        // Within the near radius: the gather's.
        assert_eq!(map.read(&discs, Vec3::ZERO, 3.0 * 3.0), Hit::Near);
        assert_eq!(map.read(&discs, Vec3::ZERO, 1.5 * 1.5), Hit::Far(col));
        // Above it, or beside it: nothing.
        assert_eq!(map.read(&discs, Vec3::new(0.0, 0.0, 2.5), 0.0), Hit::Open);
        assert_eq!(map.read(&discs, Vec3::new(5.0, 0.0, 0.0), 0.0), Hit::Open);
        // Looking down from below, the ceiling's back: nothing.
        let down = Map::build(&discs, -up, 0.15);
        assert_eq!(down.read(&discs, Vec3::new(0.0, 0.0, 3.0), 0.0), Hit::Open);
        // The edge: the ray meets the ceiling's plane at x = 3 from
        // x = 3 − 2·tan; a little inside it is covered, a little outside not
        // (the outermost discs reach 0.07 past the edge).
        let edge = 3.0 - 2.0 * up.x / up.z;
        assert_eq!(map.read(&discs, Vec3::new(edge - 0.02, 0.0, 0.0), 0.0), Hit::Far(col));
        assert_eq!(map.read(&discs, Vec3::new(edge + 0.1, 0.0, 0.0), 0.0), Hit::Open);
        // Every ray from below, against a brute-force test of every disc.
        let mut rng = crate::rng::SplitMix64::new(3);
        for _ in 0..2000 {
            let x = Vec3::new(8.0 * rng.next_f32() - 4.0, 8.0 * rng.next_f32() - 4.0, 1.5 * rng.next_f32());
            let brute = (0..tree.p.len()).any(|k| {
                let s = (tree.p[k] - x).dot(tree.n[k]) / up.dot(tree.n[k]);
                s > 0.0 && (x + up * s - tree.p[k]).length_squared() <= tree.radius[k] * tree.radius[k]
            });
            assert_eq!(map.read(&discs, x, 0.0) != Hit::Open, brute, "{x}");
        }
    }

    #[test]
    fn a_ray_that_meets_a_disc_within_the_radius_first_is_the_gathers_and_the_maps_do_not_depend_on_threads() {
        // A small ceiling (red) within the near radius of the receiver, a
        // wide one (green) beyond it.
        let mut s = ceiling(4, 1.0, 1.0, Vec3::X);
        let upper = ceiling(40, 12.0, 3.0, Vec3::Y);
        for i in 0..upper.len() {
            s.push(upper.p[i], upper.n[i], upper.area[i], upper.albedo[i], false);
            let last = s.len() - 1;
            s.radiosity[last] = Vec3::Y;
        }
        let tree = Octree::build(&s);
        let dirs = CubeLayout::new(4);
        let x = vec![Vec3::ZERO, Vec3::new(0.3, -0.2, 0.5)];
        let far = mesh_far(&tree, &dirs, None, &x, &[Vec3::ZERO; 2], 1.6, true);
        // Straight up the small ceiling is met first: the gather's.
        let up = dirs.pixel_of(Vec3::Z);
        assert_eq!(far.t_of(0)[up], -1.0);
        // At 45° the ray passes it and meets the wide one 4.2 away.
        let slant = dirs.pixel_of(dirs.dir[dirs.pixel_of(Vec3::new(1.0, 0.2, 1.0).normalize())]);
        let d = dirs.dir[slant];
        assert!(d.z > 0.5 && d.x / d.z > 0.5, "{d}");
        assert!(far.t_of(0)[slant] == 0.0 && (far.l_of(0)[slant] - Vec3::Y).length() < 1e-6);
        // Sideways and down: nothing.
        assert_eq!(far.t_of(0)[dirs.pixel_of(-Vec3::Z)], 1.0);
        // With a radius beyond both (the far corners are 9 away), nothing is
        // the maps'.
        let none = mesh_far(&tree, &dirs, None, &x, &[Vec3::ZERO; 2], 10.0, true);
        assert!(none.t_of(0).iter().all(|&t| t == 1.0 || t == -1.0) && none.t_of(0).contains(&-1.0));
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| mesh_far(&tree, &dirs, None, &x, &[Vec3::ZERO; 2], 1.6, true));
        assert!(one.t == far.t && one.l == far.l);
    }
}
