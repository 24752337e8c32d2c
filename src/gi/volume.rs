//! The fibre volume: the whole hair as a grid of anisotropic extinction and
//! radiance, the far field's representation (`docs/gi.md`, "Far hair as a
//! fibre volume").
//!
//! Every strand piece of the near field (`NearHair`: every valid curve, not
//! only the baked fraction) is splatted trilinearly by its centre into a
//! uniform grid: per voxel the projected area per volume of the strands,
//! `A = Σ wᵢ·ℓᵢ / V` (width × length, so the area they show to a ray across
//! them), and their orientation tensor `M = Σ wᵢ·ℓᵢ·tᵢtᵢᵀ / V`. A ray along
//! unit ω then meets the extinction
//!
//! ```text
//! σ(ω) = κ·√(A·(A − ωᵀMω))      (= κ·A·√(1 − ωᵀTω), T = M / A)
//! ```
//!
//! exact for strands that share a direction (σ = A·sinθ) and, with κ
//! calibrated per voxel so that σ's mean over the sphere is Cauchy's π/4·A,
//! within a few per cent for any mixture (the octree's `StrandSum` does the
//! same for a cluster). The hair's outgoing radiance `J` per voxel is the
//! area-weighted mean radiosity of the lit hair surfels splatted the same way.
//!
//! The occupied voxels are also listed three times, slice by slice along
//! each axis, so that a sweep along any axis reads only the voxels that hold
//! hair, contiguously (`sweep.rs`); the grid is mostly empty.

use super::NearHair;
use glam::Vec3;
use rayon::prelude::*;

/// A uniform grid of cubic voxels: voxel `(i, j, k)` has its centre at
/// `origin + (i, j, k) · h`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VoxelGrid {
    /// Centre of voxel (0, 0, 0), local space.
    pub origin: Vec3,
    /// Voxel edge, scene units.
    pub h: f32,
    /// Voxels per axis.
    pub n: [usize; 3],
}

impl VoxelGrid {
    /// The grid of voxels of edge `h` whose centres cover `[lo, hi]` with
    /// `pad` voxels more on every side. `None` for an empty or non-finite box,
    /// a non-positive `h`, or more than `max_voxels` voxels.
    pub fn around(lo: Vec3, hi: Vec3, h: f32, pad: usize, max_voxels: usize) -> Option<VoxelGrid> {
        if !(lo.is_finite() && hi.is_finite() && h > 0.0 && h.is_finite()) || lo.cmpgt(hi).any() {
            return None;
        }
        let mut n = [0usize; 3];
        for a in 0..3 {
            let span = ((hi[a] - lo[a]) / h).ceil() as usize;
            n[a] = span + 1 + 2 * pad;
        }
        let total = n[0].checked_mul(n[1])?.checked_mul(n[2])?;
        if total > max_voxels {
            return None;
        }
        let origin = lo - Vec3::splat(pad as f32 * h);
        Some(VoxelGrid { origin, h, n })
    }

    pub fn len(&self) -> usize {
        self.n[0] * self.n[1] * self.n[2]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Index of voxel (i, j, k), x fastest.
    #[cfg(test)]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.n[0] * (j + self.n[1] * k)
    }

    /// Continuous voxel coordinates of `p` (voxel centres at integers).
    #[inline]
    pub fn coords(&self, p: Vec3) -> Vec3 {
        (p - self.origin) / self.h
    }

    /// The voxel edge that keeps a box of `lo..hi` (padded by `pad`) within
    /// `max_voxels`, at least `h`.
    pub fn edge_within(lo: Vec3, hi: Vec3, h: f32, pad: usize, max_voxels: usize) -> f32 {
        let mut h = h;
        for _ in 0..64 {
            let n: f64 = (0..3).map(|a| ((hi[a] - lo[a]) / h).ceil() as f64 + 1.0 + 2.0 * pad as f64).product();
            if n <= max_voxels as f64 {
                return h;
            }
            h *= ((n / max_voxels as f64).cbrt() as f32).max(1.01);
        }
        h
    }
}

/// What a ray meets in one voxel, packed for the sweeps: σ(ω)² = `a2 −
/// ωᵀ·m·ω` (κ folded in), and the hair's radiance.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(C)]
pub struct VoxelRecord {
    /// κ²·A².
    pub a2: f32,
    /// κ²·A·M: xx, yy, zz, and twice xy, xz, yz (so that ωᵀMω is a dot product
    /// with ω's six products).
    pub m: [f32; 6],
    /// Outgoing radiance of the hair in the voxel, linear RGB: seen from
    /// unit `v`, `radiance · max(0, 1 + side · v)` (`Surfels::side`).
    pub radiance: [f32; 3],
    pub side: super::Side,
}

impl VoxelRecord {
    /// Extinction along unit `w`, 1 / scene units, from `w`'s products
    /// ([`quadric`]).
    #[inline]
    pub fn sigma(&self, q: &[f32; 6]) -> f32 {
        let m = &self.m;
        let dmd = m[0] * q[0] + m[1] * q[1] + m[2] * q[2] + m[3] * q[3] + m[4] * q[4] + m[5] * q[5];
        (self.a2 - dmd).max(0.0).sqrt()
    }
}

/// The six products of `w` a record's quadric takes: x², y², z², xy, xz, yz.
#[inline]
pub fn quadric(w: Vec3) -> [f32; 6] {
    [w.x * w.x, w.y * w.y, w.z * w.z, w.x * w.y, w.x * w.z, w.y * w.z]
}

/// The hair as a fibre volume; see the module doc.
#[derive(Clone, Debug)]
pub struct FibreVolume {
    pub grid: VoxelGrid,
    /// The occupied voxels by slices of each axis: `by_axis[a]`'s slices
    /// are along axis `a`, with positions in the slice's plane row-major
    /// over `(a + 2) % 3` (rows) and `(a + 1) % 3` (columns).
    pub by_axis: [Occupied; 3],
    /// Voxels holding strands.
    pub n_occupied: usize,
    /// Voxels holding strands but no lit hair surfel of their own (their
    /// radiance is that of the smallest block about them that has one,
    /// [`RadianceGrid::voxel`]).
    pub n_unlit: usize,
}

/// The strands' sums in one voxel, before packing.
#[derive(Clone, Copy, Debug, Default)]
struct Sums {
    a: f32,
    m: [f32; 6],
}

/// Trilinear weights of the 8 voxels around continuous coordinates `c`:
/// the base voxel (lower corner) and the fractions.
#[inline]
fn base_and_frac(c: Vec3) -> ([i64; 3], Vec3) {
    let f = c.floor();
    ([f.x as i64, f.y as i64, f.z as i64], c - f)
}

impl FibreVolume {
    /// Splats every usable piece of `near` (strand area and orientation)
    /// into `grid`, and takes each voxel's radiance from `radiance` (on the
    /// same grid; `None`: no colour, every voxel unlit and black).
    /// Deterministic whatever the thread count: each plane of voxels sums
    /// its pieces in their input order.
    pub fn build(grid: VoxelGrid, near: &NearHair, radiance: Option<&RadianceGrid>) -> FibreVolume {
        let inv_v = 1.0 / (grid.h * grid.h * grid.h);
        let n = grid.n;
        // Pieces and surfels bucketed by the z of their base voxel (stable).
        let bucket = |c: Vec3| -> Option<usize> {
            let (b, _) = base_and_frac(c);
            (b[2] >= -1 && b[2] < n[2] as i64).then(|| (b[2] + 1) as usize)
        };
        let strands: Vec<u32> = (0..near.len() as u32)
            .filter(|&j| {
                near.length[j as usize] > 0.0
                    && near.area[j as usize] > 0.0
                    && near.p[j as usize].is_finite()
            })
            .collect();
        let by_plane = |items: &[u32], pos: &dyn Fn(u32) -> Vec3| -> Vec<Vec<u32>> {
            let mut planes: Vec<Vec<u32>> = vec![Vec::new(); n[2] + 1];
            for &j in items {
                if let Some(b) = bucket(grid.coords(pos(j))) {
                    planes[b].push(j);
                }
            }
            planes
        };
        let strand_planes = by_plane(&strands, &|j| near.p[j as usize]);
        let plane_len = n[0] * n[1];
        let mut sums = vec![Sums::default(); grid.len()];
        // Each voxel plane k takes the items whose base is k − 1 or k.
        sums.par_chunks_mut(plane_len)
            .enumerate()
            .for_each(|(k, plane)| {
                for b in [k, k + 1] {
                    for &j in &strand_planes[b] {
                        let j = j as usize;
                        let (base, f) = base_and_frac(grid.coords(near.p[j]));
                        let wz = if base[2] == k as i64 { 1.0 - f.z } else { f.z };
                        let t = near.tangent[j];
                        let a = near.area[j] * inv_v * wz;
                        let m = [
                            a * t.x * t.x,
                            a * t.y * t.y,
                            a * t.z * t.z,
                            a * t.x * t.y,
                            a * t.x * t.z,
                            a * t.y * t.z,
                        ];
                        splat_plane(plane, n, base, f, |s, w| {
                            s.a += a * w;
                            for (sq, mq) in s.m.iter_mut().zip(&m) {
                                *sq += mq * w;
                            }
                        });
                    }
                }
            });
        let dirs = super::octree::calibration_dirs();
        // The voxels that hold strands (a few percent of the grid), in the
        // grid's order, and their records: nothing dense past the sums.
        let held: Vec<u32> = (0..sums.len() as u32).into_par_iter().filter(|&i| sums[i as usize].a > 0.0).collect();
        let packed: Vec<(VoxelRecord, bool)> = held
            .par_iter()
            .map(|&idx| {
                let (idx, s) = (idx as usize, &sums[idx as usize]);
                let mut rec = VoxelRecord {
                    a2: s.a * s.a,
                    ..Default::default()
                };
                let m = [
                    s.m[0],
                    s.m[1],
                    s.m[2],
                    2.0 * s.m[3],
                    2.0 * s.m[4],
                    2.0 * s.m[5],
                ];
                rec.m = [
                    s.a * m[0],
                    s.a * m[1],
                    s.a * m[2],
                    s.a * m[3],
                    s.a * m[4],
                    s.a * m[5],
                ];
                // κ: the mean of σ over the sphere is π/4 · A.
                let mean =
                    dirs.iter().map(|&d| rec.sigma(&quadric(d))).sum::<f32>() / dirs.len() as f32;
                if mean > 0.0 {
                    let k2 = (std::f32::consts::FRAC_PI_4 * s.a / mean).powi(2);
                    rec.a2 *= k2;
                    for q in rec.m.iter_mut() {
                        *q *= k2;
                    }
                }
                let lit = radiance.and_then(|g| g.voxel(idx));
                let (r, side) = lit.unwrap_or((radiance.map_or(Vec3::ZERO, |g| g.mean), super::Side::default()));
                rec.radiance = r.to_array();
                rec.side = side;
                (rec, !radiance.is_some_and(|g| g.has_own(idx)))
            })
            .collect();
        drop(sums);
        let n_occupied = held.len();
        let n_unlit = packed.iter().filter(|x| x.1).count();
        let records: Vec<VoxelRecord> = packed.into_iter().map(|x| x.0).collect();
        let by_axis = [
            occupied_along(&grid, &held, &records, 0),
            occupied_along(&grid, &held, &records, 1),
            occupied_along(&grid, &held, &records, 2),
        ];
        FibreVolume {
            grid,
            by_axis,
            n_occupied,
            n_unlit,
        }
    }

    /// The record of voxel (i, j, k) (the empty record where no strand is).
    #[cfg(test)]
    pub fn record(&self, i: usize, j: usize, k: usize) -> VoxelRecord {
        // Axis 2's slices are z planes, rows along y, columns along x.
        let (at, rec) = self.by_axis[2].slice(k);
        let q = (j * self.grid.n[0] + i) as u32;
        at.binary_search(&q).map_or(VoxelRecord::default(), |e| rec[e])
    }

    /// Extinction along unit `w` at voxel (i, j, k).
    #[cfg(test)]
    pub fn sigma_at(&self, i: usize, j: usize, k: usize, w: Vec3) -> f32 {
        self.record(i, j, k).sigma(&quadric(w))
    }
}

/// The lit hair surfels a [`RadianceGrid`] is made of, one entry each
/// (`side` may be empty: lit the same all round).
#[derive(Clone, Copy, Debug)]
pub struct LitHair<'a> {
    pub p: &'a [Vec3],
    pub area: &'a [f32],
    pub radiosity: &'a [Vec3],
    pub side: &'a [super::Side],
}

/// The hair's outgoing radiance on a grid: the lit hair surfels splatted
/// trilinearly as Σ area · radiosity, Σ area and Σ area · grey(radiosity) ·
/// side (its moments), so that a voxel's radiance is the area-weighted mean
/// of theirs and its side the radiance-weighted mean of their sides. What the fibre volume
/// takes per voxel, and the near field's pieces (which have no radiance of
/// their own) read at their centres.
#[derive(Clone, Debug)]
pub struct RadianceGrid {
    pub grid: VoxelGrid,
    /// Per level (0 the grid's voxels, each next one 2 × 2 × 2 of the one
    /// below summed), per voxel: Σ a·r (RGB), Σ a, Σ a·grey(r)·side (its
    /// `d`, then its `dd`).
    levels: Vec<(Vec<[f32; SUMS]>, [usize; 3])>,
    /// The area-weighted mean radiance of all the lit hair, where no level
    /// has any.
    pub mean: Vec3,
}

/// Coarser levels of a [`RadianceGrid`] at most: a voxel without a lit
/// surfel takes the radiance of the smallest block about it that has one
/// (blocks of 2, 4, … voxels a side), not the whole hair's: a third of the
/// example groom's voxels hold strands of curves that were not baked, and
/// the whole hair's mean there made what the skin sees of the hair (the
/// dark strands next to it) too bright.
const RADIANCE_LEVELS: usize = 8;

/// The sums per voxel of a [`RadianceGrid`].
const SUMS: usize = 13;

impl RadianceGrid {
    /// Splats `lit` into `grid`. Deterministic whatever the thread count:
    /// each plane of voxels sums its surfels in their input order.
    pub fn build(grid: VoxelGrid, lit: LitHair) -> RadianceGrid {
        let n = grid.n;
        let LitHair {
            p: sp,
            area: sa,
            radiosity: sr,
            side,
        } = lit;
        let rows: Vec<u32> = (0..sp.len().min(sa.len()).min(sr.len()) as u32)
            .filter(|&j| {
                sa[j as usize] > 0.0 && sp[j as usize].is_finite() && sr[j as usize].is_finite()
            })
            .collect();
        let (mut total_power, mut total_area) = (Vec3::ZERO, 0.0f64);
        for &j in &rows {
            total_power += sr[j as usize] * sa[j as usize];
            total_area += sa[j as usize] as f64;
        }
        let mean = if total_area > 0.0 {
            (total_power / total_area as f32).max(Vec3::ZERO)
        } else {
            Vec3::ZERO
        };
        // Surfels bucketed by the z of their base voxel; each plane k takes
        // the surfels whose base is k − 1 or k.
        let mut planes: Vec<Vec<u32>> = vec![Vec::new(); n[2] + 1];
        for &j in &rows {
            let (b, _) = base_and_frac(grid.coords(sp[j as usize]));
            if b[2] >= -1 && b[2] < n[2] as i64 {
                planes[(b[2] + 1) as usize].push(j);
            }
        }
        let mut sums = vec![[0.0f32; SUMS]; grid.len()];
        if !grid.is_empty() {
            sums.par_chunks_mut(n[0] * n[1])
                .enumerate()
                .for_each(|(k, plane)| {
                    for b in [k, k + 1] {
                        for &j in &planes[b] {
                            let j = j as usize;
                            let (base, f) = base_and_frac(grid.coords(sp[j]));
                            let a = sa[j] * if base[2] == k as i64 { 1.0 - f.z } else { f.z };
                            let r = sr[j] * a;
                            let sd = side
                                .get(j)
                                .copied()
                                .filter(|v| v.is_finite())
                                .unwrap_or_default()
                                .scaled(super::direct::grey(r));
                            let q = sd.dd;
                            let item = [
                                r.x, r.y, r.z, a, sd.d.x, sd.d.y, sd.d.z, q[0], q[1], q[2], q[3],
                                q[4], q[5],
                            ];
                            splat_plane(plane, n, base, f, |s, w| {
                                for (q, v) in s.iter_mut().zip(item) {
                                    *q += v * w;
                                }
                            });
                        }
                    }
                });
        }
        let mut levels = vec![(sums, n)];
        while levels.len() < RADIANCE_LEVELS {
            let (fine, fnn) = levels.last().expect("level 0");
            if fnn.iter().all(|&x| x <= 1) {
                break;
            }
            let cn = fnn.map(|x| x.div_ceil(2));
            let coarse: Vec<[f32; SUMS]> = (0..cn[0] * cn[1] * cn[2])
                .into_par_iter()
                .map(|ci| {
                    let (i, j, k) = (ci % cn[0], (ci / cn[0]) % cn[1], ci / (cn[0] * cn[1]));
                    let mut acc = [0.0f32; SUMS];
                    for dk in 0..2 {
                        for dj in 0..2 {
                            for di in 0..2 {
                                let (x, y, z) = (2 * i + di, 2 * j + dj, 2 * k + dk);
                                if x < fnn[0] && y < fnn[1] && z < fnn[2] {
                                    for (q, v) in
                                        acc.iter_mut().zip(fine[x + fnn[0] * (y + fnn[1] * z)])
                                    {
                                        *q += v;
                                    }
                                }
                            }
                        }
                    }
                    acc
                })
                .collect();
            levels.push((coarse, cn));
        }
        RadianceGrid { grid, levels, mean }
    }

    /// Radiance and side from summed `s`, `None` where no lit area is.
    #[inline]
    fn resolve(s: [f32; SUMS]) -> Option<(Vec3, super::Side)> {
        if !(s[3] > 0.0) {
            return None;
        }
        let power = Vec3::new(s[0], s[1], s[2]);
        let g = super::direct::grey(power);
        let side = if g > 0.0 {
            super::Side {
                d: Vec3::new(s[4], s[5], s[6]),
                dd: [s[7], s[8], s[9], s[10], s[11], s[12]],
            }
            .scaled(1.0 / g)
        } else {
            super::Side::default()
        };
        Some(((power / s[3]).max(Vec3::ZERO), side))
    }

    /// Whether voxel `idx` has lit surfels of its own.
    pub fn has_own(&self, idx: usize) -> bool {
        self.levels.first().and_then(|(sums, _)| sums.get(idx)).is_some_and(|s| s[3] > 0.0)
    }

    /// Voxel `idx`'s radiance and side (`grid.index` order), from its own
    /// lit surfels, else from the smallest block about it that has some;
    /// `None` where no level has any.
    pub fn voxel(&self, idx: usize) -> Option<(Vec3, super::Side)> {
        let n = self.grid.n;
        let (mut i, mut j, mut k) = (idx % n[0], (idx / n[0]) % n[1], idx / (n[0] * n[1]));
        for (sums, ln) in &self.levels {
            if let Some(v) = sums
                .get(i + ln[0] * (j + ln[1] * k))
                .and_then(|&s| Self::resolve(s))
            {
                return Some(v);
            }
            (i, j, k) = (i / 2, j / 2, k / 2);
        }
        None
    }

    /// Radiance and side at `p`: the trilinear interpolation of the sums,
    /// resolved, at the finest level that has lit surfels about `p`; the
    /// mean (and no side) where none has.
    pub fn at(&self, p: Vec3) -> (Vec3, super::Side) {
        if !p.is_finite() || self.grid.is_empty() {
            return (self.mean, super::Side::default());
        }
        let c0 = self.grid.coords(p);
        for (level, (sums, n)) in self.levels.iter().enumerate() {
            // Level L's voxel i is centred on the finest coordinate 2^L·i + (2^L − 1)/2.
            let scale = (1u32 << level) as f32;
            let c = (c0 - Vec3::splat(0.5 * (scale - 1.0))) / scale;
            let (base, f) = base_and_frac(c);
            let mut acc = [0.0f32; SUMS];
            for (dz, wz) in [(0i64, 1.0 - f.z), (1, f.z)] {
                for (dy, wy) in [(0i64, 1.0 - f.y), (1, f.y)] {
                    for (dx, wx) in [(0i64, 1.0 - f.x), (1, f.x)] {
                        let (x, y, z) = (base[0] + dx, base[1] + dy, base[2] + dz);
                        if x < 0
                            || y < 0
                            || z < 0
                            || x >= n[0] as i64
                            || y >= n[1] as i64
                            || z >= n[2] as i64
                        {
                            continue;
                        }
                        let w = wx * wy * wz;
                        for (q, v) in acc
                            .iter_mut()
                            .zip(sums[x as usize + n[0] * (y as usize + n[1] * z as usize)])
                        {
                            *q += v * w;
                        }
                    }
                }
            }
            if let Some(v) = Self::resolve(acc) {
                return v;
            }
        }
        (self.mean, super::Side::default())
    }
}

/// Adds `f(sums, weight)` to the 4 voxels of `plane` (one z plane, x fastest)
/// of the bilinear footprint in x and y of base `base` and fractions `f`.
#[inline]
fn splat_plane<T>(
    plane: &mut [T],
    n: [usize; 3],
    base: [i64; 3],
    f: Vec3,
    mut add: impl FnMut(&mut T, f32),
) {
    for (dy, wy) in [(0i64, 1.0 - f.y), (1, f.y)] {
        let y = base[1] + dy;
        if y < 0 || y >= n[1] as i64 {
            continue;
        }
        for (dx, wx) in [(0i64, 1.0 - f.x), (1, f.x)] {
            let x = base[0] + dx;
            if x < 0 || x >= n[0] as i64 {
                continue;
            }
            add(&mut plane[x as usize + n[0] * y as usize], wx * wy);
        }
    }
}

/// The axis order of `by_axis[a]`: (slowest, middle, fastest).
#[inline]
pub fn axis_order(a: usize) -> (usize, usize, usize) {
    (a, (a + 2) % 3, (a + 1) % 3)
}

/// The occupied voxels of a grid, slice by slice along one axis.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Occupied {
    /// Slice `i`'s entries are `start[i]..start[i + 1]`.
    pub start: Vec<u32>,
    /// Each entry's position in its slice's plane: `row · columns + column`.
    pub at: Vec<u32>,
    pub rec: Vec<VoxelRecord>,
    /// Each entry's quadric (its record's `a2` and `m`) by columns, what a
    /// sweep that carries the transmittance alone reads: σ for a whole
    /// slice in vector registers ([`Occupied::sigmas`]).
    pub a2: Vec<f32>,
    pub m: [Vec<f32>; 6],
}

impl Occupied {
    /// Slice `i`'s positions and records.
    #[inline]
    pub fn slice(&self, i: usize) -> (&[u32], &[VoxelRecord]) {
        let r = self.start[i] as usize..self.start[i + 1] as usize;
        (&self.at[r.clone()], &self.rec[r])
    }

    /// σ along the direction of products `q` ([`quadric`]) of every entry
    /// of slice `i`, into `out` (cleared first): the bits of
    /// [`VoxelRecord::sigma`], entry by entry.
    pub fn sigmas(&self, i: usize, q: &[f32; 6], out: &mut Vec<f32>) {
        let r = self.start[i] as usize..self.start[i + 1] as usize;
        out.clear();
        out.resize(r.len(), 0.0);
        let m: [&[f32]; 6] = std::array::from_fn(|k| &self.m[k][r.clone()]);
        sigmas_into(&self.a2[r.clone()], m, q, out);
    }
}

/// `out[j] = √max(0, a2[j] − Σ m[k][j]·q[k])` (the sum left to right, as
/// [`VoxelRecord::sigma`]), on the best vector unit the CPU has (the same
/// operations in every lane: the same bits).
fn sigmas_into(a2: &[f32], m: [&[f32]; 6], q: &[f32; 6], out: &mut [f32]) {
    #[inline(always)]
    #[allow(clippy::needless_range_loop)] // index loops: what the compiler vectorises
    fn body(a2: &[f32], m: [&[f32]; 6], q: &[f32; 6], out: &mut [f32]) {
        let n = out.len();
        let (a2, m0, m1, m2, m3, m4, m5) = (&a2[..n], &m[0][..n], &m[1][..n], &m[2][..n], &m[3][..n], &m[4][..n], &m[5][..n]);
        for j in 0..n {
            let dmd = m0[j] * q[0] + m1[j] * q[1] + m2[j] * q[2] + m3[j] * q[3] + m4[j] * q[4] + m5[j] * q[5];
            out[j] = (a2[j] - dmd).max(0.0).sqrt();
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        unsafe fn avx2(a2: &[f32], m: [&[f32]; 6], q: &[f32; 6], out: &mut [f32]) {
            body(a2, m, q, out)
        }
        if has_avx2() {
            // SAFETY: the CPU has AVX2.
            return unsafe { avx2(a2, m, q, out) };
        }
    }
    body(a2, m, q, out)
}

/// Whether the CPU has AVX2, for the volume's and the sweeps' vector loops
/// ([`sigmas_into`], `sweep::step_row`).
pub fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The voxels `held` (grid indices, x fastest, then y, z) with their
/// `records`, those whose record holds strands (`a2 > 0`), by slices along
/// axis `a`, rows along `(a + 2) % 3` and columns along `(a + 1) % 3`, each
/// slice in row-major order.
fn occupied_along(grid: &VoxelGrid, held: &[u32], records: &[VoxelRecord], a: usize) -> Occupied {
    let (s, m, f) = axis_order(a);
    let n = grid.n;
    let (ns, nf) = (n[s], n[f]);
    // Each entry's slice and position in it, as one key (unique: one per
    // voxel), in that order.
    let mut keyed: Vec<(u64, u32)> = held
        .par_iter()
        .zip(records)
        .enumerate()
        .filter(|(_, (_, r))| r.a2 > 0.0)
        .map(|(e, (&idx, _))| {
            let idx = idx as usize;
            let ijk = [idx % n[0], (idx / n[0]) % n[1], idx / (n[0] * n[1])];
            let at = ijk[m] * nf + ijk[f];
            (((ijk[s] as u64) << 32) | at as u64, e as u32)
        })
        .collect();
    keyed.par_sort_unstable_by_key(|&(k, _)| k);
    let mut out = Occupied { start: Vec::with_capacity(ns + 1), ..Default::default() };
    out.at = keyed.iter().map(|&(k, _)| k as u32).collect();
    out.rec = keyed.iter().map(|&(_, e)| records[e as usize]).collect();
    out.start.push(0);
    let mut e = 0;
    for slice in 0..ns as u64 {
        while e < keyed.len() && keyed[e].0 >> 32 == slice {
            e += 1;
        }
        out.start.push(e as u32);
    }
    out.a2 = out.rec.iter().map(|r| r.a2).collect();
    out.m = std::array::from_fn(|k| out.rec.iter().map(|r| r.m[k]).collect());
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn piece_cloud(pieces: &[(Vec3, Vec3, f32, f32)]) -> NearHair {
        let mut near = NearHair { radius: 1.0, ..Default::default() };
        for (i, &(p, t, l, a)) in pieces.iter().enumerate() {
            near.push(p, t, l, a, i as u64);
        }
        near
    }

    #[test]
    fn area_and_orientation_are_conserved() {
        // Pieces along x at random positions inside the grid: the voxels'
        // A sums to Σ area / V, and σ across them is A, along them 0.
        let mut rng = crate::rng::SplitMix64::new(3);
        let pieces: Vec<_> = (0..500).map(|_| (Vec3::new(rng.next_f32() * 4.0 + 1.0, rng.next_f32() * 4.0 + 1.0, rng.next_f32() * 4.0 + 1.0), Vec3::X, 0.1, 0.002)).collect();
        let near = piece_cloud(&pieces);
        let grid = VoxelGrid::around(Vec3::ZERO, Vec3::splat(6.0), 0.5, 1, 1 << 20).unwrap();
        let vol = FibreVolume::build(grid, &near, None);
        let v = grid.h.powi(3);
        let (mut across, mut along) = (0.0f64, 0.0f64);
        for k in 0..grid.n[2] {
            for j in 0..grid.n[1] {
                for i in 0..grid.n[0] {
                    across += vol.sigma_at(i, j, k, Vec3::Y) as f64 * v as f64;
                    along += vol.sigma_at(i, j, k, Vec3::X) as f64 * v as f64;
                }
            }
        }
        let total: f64 = pieces.iter().map(|p| p.3 as f64).sum();
        assert!((across - total).abs() < 1e-3 * total, "across {across} total {total}");
        assert!(along < 1e-3 * total, "along {along}");
        assert!(vol.n_occupied > 0 && vol.n_unlit == vol.n_occupied);
    }

    #[test]
    fn isotropic_strands_show_cauchys_mean() {
        // Many directions in one voxel: σ is π/4 · A in every direction.
        let mut rng = crate::rng::SplitMix64::new(5);
        let c = Vec3::splat(2.0);
        let pieces: Vec<_> = (0..4000)
            .map(|_| {
                let z = rng.next_f32() * 2.0 - 1.0;
                let phi = rng.next_f32() * std::f32::consts::TAU;
                let r = (1.0 - z * z).sqrt();
                (c, Vec3::new(r * phi.cos(), r * phi.sin(), z), 0.1, 0.001)
            })
            .collect();
        let near = piece_cloud(&pieces);
        let grid = VoxelGrid::around(Vec3::ZERO, Vec3::splat(4.0), 1.0, 0, 1 << 20).unwrap();
        let vol = FibreVolume::build(grid, &near, None);
        let a = 4.0 / grid.h.powi(3);
        for w in [Vec3::X, Vec3::Y, Vec3::Z, Vec3::ONE.normalize()] {
            let s = vol.sigma_at(2, 2, 2, w);
            assert!((s - std::f32::consts::FRAC_PI_4 * a).abs() < 0.03 * a, "σ({w}) = {s}, π/4·A = {}", std::f32::consts::FRAC_PI_4 * a);
        }
    }

    #[test]
    fn radiance_is_the_area_weighted_mean_and_unlit_voxels_take_their_blocks() {
        let near = piece_cloud(&[(Vec3::splat(1.0), Vec3::X, 0.1, 0.01), (Vec3::splat(5.0), Vec3::X, 0.1, 0.01)]);
        let grid = VoxelGrid::around(Vec3::ZERO, Vec3::splat(6.0), 1.0, 0, 1 << 20).unwrap();
        let p = [Vec3::splat(1.0), Vec3::splat(1.0)];
        let a = [1.0, 3.0];
        let r = [Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 1.0, 0.0)];
        let vol = FibreVolume::build(grid, &near, Some(&RadianceGrid::build(grid, LitHair { p: &p, area: &a, radiosity: &r, side: &[] })));
        let lit = vol.record(1, 1, 1).radiance;
        assert!((lit[0] - 0.25).abs() < 1e-6 && (lit[1] - 0.75).abs() < 1e-6 && lit[2] == 0.0, "{lit:?}");
        // The voxel at (5, 5, 5) has strands but no surfel: the smallest
        // block about it with one (here the whole grid's).
        assert_eq!(vol.record(5, 5, 5).radiance, lit);
        assert_eq!(vol.n_unlit, 1);
    }

    #[test]
    fn a_voxel_without_lit_surfels_takes_the_nearest_blocks_not_the_hairs_mean() {
        // Bright surfels in one corner, dark ones in the other: a voxel with
        // none of its own next to the dark ones is dark (the hair's mean would
        // be half way), and reads the dark ones' side.
        let grid = VoxelGrid::around(Vec3::ZERO, Vec3::splat(15.0), 1.0, 0, 1 << 20).unwrap();
        let p = [Vec3::splat(1.0), Vec3::splat(14.0)];
        let a = [1.0, 1.0];
        let r = [Vec3::splat(1.0), Vec3::splat(0.01)];
        let down = crate::gi::Side { d: -Vec3::Y, dd: [0.0, 1.0, 0.0, 0.0, 0.0, 0.0] };
        let rad = RadianceGrid::build(grid, LitHair { p: &p, area: &a, radiosity: &r, side: &[crate::gi::Side::default(), down] });
        let (l, side) = rad.at(Vec3::new(14.0, 14.0, 12.5));
        assert!((l - Vec3::splat(0.01)).abs().max_element() < 1e-6, "{l}");
        assert!((side.d - down.d).length() < 1e-5, "{side:?}");
        let idx = grid.index(14, 14, 12);
        assert!(!rad.has_own(idx));
        assert!((rad.voxel(idx).unwrap().0 - Vec3::splat(0.01)).abs().max_element() < 1e-6);
        // Next to the bright one: bright; the grid's mean is between.
        assert!(rad.at(Vec3::new(1.0, 1.0, 2.5)).0.x > 0.99);
        assert!((rad.mean.x - 0.505).abs() < 1e-5);
    }

    #[test]
    fn occupied_lists_agree_with_the_records() {
        let mut rng = crate::rng::SplitMix64::new(9);
        let pieces: Vec<_> = (0..300).map(|_| (Vec3::new(rng.next_f32() * 3.0, rng.next_f32() * 5.0, rng.next_f32() * 2.0), Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()), 0.1, 0.001)).collect();
        let near = piece_cloud(&pieces);
        let grid = VoxelGrid::around(Vec3::ZERO, Vec3::new(3.0, 5.0, 2.0), 0.4, 1, 1 << 20).unwrap();
        let vol = FibreVolume::build(grid, &near, None);
        let n = grid.n;
        let occupied = vol.n_occupied;
        assert!(occupied > 0 && occupied < grid.len());
        for a in 0..3 {
            let (s, m, f) = axis_order(a);
            let by = &vol.by_axis[a];
            assert_eq!(by.at.len(), occupied);
            for is in 0..n[s] {
                let (at, rec) = by.slice(is);
                assert!(at.windows(2).all(|w| w[0] < w[1]), "slice {is} of axis {a} in row-major order");
                for (&q, r) in at.iter().zip(rec) {
                    let mut ijk = [0usize; 3];
                    (ijk[s], ijk[m], ijk[f]) = (is, q as usize / n[f], q as usize % n[f]);
                    assert_eq!(*r, vol.record(ijk[0], ijk[1], ijk[2]));
                }
                // The columns' σ, a slice at a time in vector registers, has
                // each record's own bits, along any direction.
                let mut sig = Vec::new();
                for _ in 0..4 {
                    let q = quadric(rng.unit_vector());
                    by.sigmas(is, &q, &mut sig);
                    assert_eq!(sig.len(), rec.len());
                    assert!(sig.iter().zip(rec).all(|(&s, r)| s.to_bits() == r.sigma(&q).to_bits()), "slice {is} of axis {a}");
                }
            }
        }
    }

    #[test]
    fn build_is_the_same_on_any_thread_count() {
        let mut rng = crate::rng::SplitMix64::new(11);
        let pieces: Vec<_> = (0..5000).map(|_| (Vec3::new(rng.next_f32() * 3.0, rng.next_f32() * 3.0, rng.next_f32() * 3.0), Vec3::new(rng.next_f32() - 0.5, rng.next_f32() - 0.5, 1.0), 0.05, 0.0005)).collect();
        let near = piece_cloud(&pieces);
        let sp: Vec<Vec3> = near.p.iter().step_by(7).copied().collect();
        let sa = vec![0.01; sp.len()];
        let sr: Vec<Vec3> = (0..sp.len()).map(|i| Vec3::splat(i as f32 * 0.001)).collect();
        let grid = VoxelGrid::around(Vec3::ZERO, Vec3::splat(3.0), 0.2, 1, 1 << 20).unwrap();
        let run = |t: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap()
                .install(|| {
                    FibreVolume::build(
                        grid,
                        &near,
                        Some(&RadianceGrid::build(
                            grid,
                            LitHair {
                                p: &sp,
                                area: &sa,
                                radiosity: &sr,
                                side: &[],
                            },
                        )),
                    )
                })
        };
        let (a, b) = (run(1), run(3));
        assert!(a.by_axis.iter().zip(&b.by_axis).all(|(x, y)| x == y));
    }
}
