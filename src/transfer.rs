//! Results on the hair itself: `ao` and `indirect` at every CV of every curve,
//! interpolated from the baked point cloud.
//!
//! Most hair shaders cannot look a point cloud up, but every renderer reads
//! primvars. [`transfer`] gives each control point of a hair prim a value
//! scattered from the cloud points near it, so the results can be written as
//! vertex primvars on the hair `BasisCurves` prim itself.
//!
//! # The kernel
//!
//! For a CV at `x`, the `k` nearest cloud points `p_1 .. p_k` (sorted by
//! (distance, index)) are found (see "Finding the neighbours");
//! `h = |x − p_k|`, the distance to the k-th. Each neighbour gets the compact
//! weight `c_i = (1 − (d_i/h)²)²` (Wendland-like: 1 at the CV, 0 at `h`). The
//! value is `Σ w_i v_i / Σ w_i` with
//!
//! - [`Kernel::Shepard`] (default): `w_i = c_i / d_i²`, the localised inverse
//!   distance weighting of Franke and Nielson (modified Shepard). It
//!   *interpolates*: a CV on a cloud point gets that point's value, and near a
//!   point the value tends to it.
//! - [`Kernel::Smooth`]: `w_i = c_i`. It *approximates*: it averages over the
//!   neighbourhood, smoothing the GI's per-point noise, and never reproduces a
//!   single point exactly.
//!
//! Both reproduce a constant field exactly (the weights are normalised) and a
//! linear one approximately. Because the k-th neighbour has weight 0, a point
//! entering or leaving the neighbour set as the CV moves does so with zero
//! weight: the result is continuous in the CV's position (up to ties at the
//! k-th distance).
//!
//! Degenerate cases: when the nearest neighbour is at distance 0, the CV gets
//! the mean of the coincident points (the limit of the Shepard weights; for
//! one point, its value). When every weight is 0 (all `k` neighbours at
//! the same distance `h`, including `k = 1`), the CV gets the nearest point's value
//! (the first in (distance, index) order). Sums are taken in f64 in neighbour
//! order, so the result does not depend on the thread count.
//!
//! # Which cloud points
//!
//! With [`TransferParams::same_prim`] (default), a CV looks only at the cloud
//! points of its own hair prim (two grooms that touch do not bleed into each
//! other); a prim without any cloud point of its own (all of them filtered or
//! faded away) falls back to the whole cloud, and is counted.
//!
//! # CVs deep inside the hair
//!
//! Only a fraction of the curves is baked and the filter drops interior
//! points, so a CV deep inside the hair volume has no cloud point near it: its
//! `k` nearest are surface points, and it gets their (interpolated) value. This
//! is the honest interpolation of what was computed; it under-estimates the
//! occlusion of deep CVs (the surface is more open than the inside), which the
//! report quantifies with the distance from each CV to its nearest cloud point
//! ([`TransferStats`]) and `docs/transfer.md` measures against ray-traced ground
//! truth.
//!
//! # Finding the neighbours
//!
//! The CVs of a curve are visited in order (one rayon task per curve). The
//! first finite CV of a run is searched in a kd-tree (kiddo's
//! `ImmutableKdTree`, as [`crate::spatial`]); each next CV's `k` nearest lie
//! within the farthest of the previous CV's `k` neighbours from it, so it
//! is searched within that distance (first within a tighter guess, the
//! previous CV's own `k`-th distance a little enlarged, which gives the
//! same `k` when it holds `k` points), in a grid of cells of about the cloud's
//! own `k`-th-neighbour distance, a row of cells along x being one range of
//! points (rows beyond the current `k`-th distance are skipped), held one
//! array per axis and compared four points at a time. The
//! neighbours are the same as the tree's ([`Queries::Independent`]); among
//! points tied at the `k`-th distance the grid keeps the lowest rows.
//! Results do not depend on the thread count: each curve is one sequence.
//!
//! # Along the curve
//!
//! [`Queries::AlongCurve`] queries only some CVs of a curve and interpolates
//! the others linearly in arc length between the two queried CVs around
//! them. The rule comes from the data: the local length scale at a queried CV
//! is the larger of its distance to the nearest cloud point and the cloud's
//! spacing (median distance from a cloud point to its nearest other one); a
//! stretch of curve between two queried CVs is interpolated when its arc
//! length is at most a fraction of the length scale at both ends, else the
//! middle CV is queried and the two halves are tried again. A curve whose CV
//! step exceeds that (every curve of the example grooms) has every CV
//! queried, with the same result as [`Queries::EveryCv`]. It is not the
//! default: on a production groom the baked values vary from point to point
//! too fast for the interpolation (`docs/experiments/transfer.md`, "Along the curve").
//!
//! # Invalid curves
//!
//! CVs of curves that validation dropped still get a value where their
//! position is finite (it is interpolated like any other CV's, so a renderer
//! that draws them anyway sees a plausible value); a non-finite CV gets
//! `ao = 0` (open) and `indirect = 0`. Both are counted.

// `!(x > y)` comparisons are deliberate: they also reject NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use glam::Vec3;
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::SquaredEuclidean;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::num::NonZeroUsize;

use crate::spatial::{distance_sq, sort_by_distance};

/// The weighting of the `k` nearest cloud points (module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kernel {
    /// `(1 − (d/h)²)² / d²`: interpolating (modified Shepard).
    Shepard,
    /// `(1 − (d/h)²)²`: smoothing.
    Smooth,
}

/// Parameters of the transfer stage.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TransferParams {
    /// Cloud points per CV, in [1, 64] (8).
    pub k: usize,
    /// Weighting (shepard).
    pub kernel: Kernel,
    /// Only the cloud points of the CV's own hair prim (true).
    pub same_prim: bool,
    /// GI receivers on the curves themselves, as a multiple of the hair
    /// points (0: none, the default; the GI's cost grows with them, and a
    /// CV's value varies from one CV to the next, so that only a receiver at
    /// every CV, about 5 × the hair points on the example groom, holds the
    /// points' accuracy: `docs/transfer.md`): every valid curve gets receivers at
    /// its first and last CV and every `stride`-th between, the stride the
    /// smallest that keeps them within this many times the hair points; a
    /// CV of a valid curve then takes the values of its own curve's
    /// receivers (gathered on the curve at each CV's own point) interpolated
    /// along it ([`along_curves`]) and fitted so that the curve's basis reads
    /// them back there (`pipeline::fit_to_basis`), not the cloud's (which
    /// holds the hair's surface: the filter drops the points inside it), in
    /// [0, 16].
    pub curve_receivers: f32,
}

impl Default for TransferParams {
    fn default() -> Self {
        Self { k: 8, kernel: Kernel::Shepard, same_prim: true, curve_receivers: 0.0 }
    }
}

/// Upper bound of [`TransferParams::k`].
pub const MAX_K: usize = 64;

impl TransferParams {
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=MAX_K).contains(&self.k) {
            return Err(format!("transfer.k = {} is out of range: expected in [1, {MAX_K}]", self.k));
        }
        if !(0.0..=16.0).contains(&self.curve_receivers) {
            return Err(format!("transfer.curve_receivers = {} is out of range: expected in [0, 16]", self.curve_receivers));
        }
        Ok(())
    }
}

/// The values known at the cloud points.
pub struct Cloud<'a> {
    /// Positions, local space.
    pub p: &'a [Vec3],
    /// Ambient occlusion per point.
    pub ao: &'a [f32],
    /// Indirect diffuse per point, when computed.
    pub indirect: Option<&'a [Vec3]>,
}

/// One hair prim's CVs.
pub struct Cvs<'a> {
    /// Control points, local space, at this frame.
    pub p: &'a [Vec3],
    /// Per CV: does it belong to a curve that validation kept?
    pub valid: &'a [bool],
    /// CVs per curve, in order (`curveVertexCounts`; a negative count is 0).
    /// Values are interpolated along a curve, never across two. CVs beyond
    /// the counts' sum are taken as curves of one CV.
    pub curve_vertex_counts: &'a [i32],
}

/// Values at one prim's CVs, in CV order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CvValues {
    pub ao: Vec<f32>,
    pub indirect: Option<Vec<Vec3>>,
}

/// What the stage did, for the report.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct TransferStats {
    pub k: usize,
    pub kernel: Option<Kernel>,
    pub cloud_points: usize,
    pub cvs: usize,
    /// CVs that had a k-NN query of their own; the other finite CVs were
    /// interpolated along their curve between two queried ones.
    pub queried: usize,
    /// The cloud's spacing (median distance from a cloud point to its nearest
    /// other one; the median over prims), the floor of the step rule's length
    /// scale.
    pub cloud_spacing_median: f32,
    /// CVs of curves that validation dropped (interpolated where finite).
    pub invalid_curve_cvs: usize,
    /// CVs with a non-finite position: ao 0, indirect 0.
    pub non_finite_cvs: usize,
    /// Queried CVs that sat on a cloud point (distance 0).
    pub coincident: usize,
    /// Queried CVs whose weights were all 0 (took the nearest point's value).
    pub degenerate: usize,
    /// Prims without cloud points of their own that used the whole cloud.
    pub prims_using_whole_cloud: usize,
    /// Distance from a CV to its nearest cloud point, scene units: median, 90th
    /// percentile and maximum over the queried CVs (how deep inside the hair the
    /// CVs are relative to the filtered cloud).
    pub nearest_distance_median: f32,
    pub nearest_distance_p90: f32,
    pub nearest_distance_max: f32,
}

/// Which CVs get a k-NN query of their own (module doc, "Along the curve").
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Queries {
    /// Every finite CV, each with an unbounded kd-tree search: the reference.
    Independent,
    /// Every finite CV, the search bounded by the neighbours of the CV before
    /// it on its curve and run on a cell grid: the same neighbours as
    /// [`Queries::Independent`] (up to ties at the k-th distance), found
    /// faster. What [`transfer`] does.
    EveryCv,
    /// The CVs the step rule picks along each curve, with this step fraction
    /// (see [`STEP_FRACTION`]); the others are interpolated linearly in arc
    /// length between the two queried CVs around them.
    AlongCurve(f64),
}

/// A step fraction for [`Queries::AlongCurve`]: two queried CVs of a curve at
/// most this times the local length scale apart (at both of them) have the
/// CVs between them interpolated. At 0.5 a 400-CV production groom still has
/// 98 % of its CVs queried, and the other 2 % are off by up to 0.5 in ao
/// (`docs/experiments/transfer.md`, "Along the curve"): the default stays [`Queries::EveryCv`].
pub const STEP_FRACTION: f64 = 0.5;

/// Cloud points (at most) whose nearest neighbour gives the cloud's spacing.
const SPACING_SAMPLES: usize = 4096;

/// Leaf bucket size of the k-NN tree (kiddo's default, as `spatial`).
const BUCKET: usize = 32;

/// k-NN search over some rows of the cloud.
struct Searcher {
    tree: ImmutableKdTree<f32, u32, 3, BUCKET>,
    /// Cloud row of each tree item (ascending).
    rows: Vec<u32>,
    /// The same points in a cell grid, for bounded searches.
    grid: Grid,
    /// The cloud's spacing: median distance from a point to its nearest other
    /// point, over every `⌈n / SPACING_SAMPLES⌉`-th point.
    spacing: f32,
}

impl Searcher {
    /// Over the finite points among `rows` (ascending); `None` when there is none.
    fn new(p: &[Vec3], rows: impl Iterator<Item = u32>, k: usize) -> Option<Self> {
        let rows: Vec<u32> = rows.filter(|&r| p[r as usize].is_finite()).collect();
        if rows.is_empty() {
            return None;
        }
        let coords: Vec<[f32; 3]> = rows.iter().map(|&r| p[r as usize].to_array()).collect();
        let tree = ImmutableKdTree::new_from_slice(&coords);
        // From a sample of the points: the distance to the nearest other point
        // (the spacing) and to the k-th other point (the grid's cell size).
        let (mut spacing, mut reach) = (0.0, 0.0);
        if rows.len() >= 2 {
            let n = NonZeroUsize::new((k + 1).min(rows.len())).expect("at least 2");
            let stride = rows.len().div_ceil(SPACING_SAMPLES);
            let (mut near, mut far): (Vec<f32>, Vec<f32>) = coords
                .iter()
                .step_by(stride)
                // The first is the point itself (or one on it).
                .map(|c| {
                    let f = tree.nearest_n::<SquaredEuclidean>(c, n);
                    (f[1].distance.sqrt(), f[f.len() - 1].distance.sqrt())
                })
                .unzip();
            let mid = near.len() / 2;
            spacing = *near.select_nth_unstable_by(mid, f32::total_cmp).1;
            reach = *far.select_nth_unstable_by(mid, f32::total_cmp).1;
        }
        let grid = Grid::new(p, &rows, reach);
        Some(Self { tree, rows, grid, spacing })
    }

    /// The `k` nearest to `x` (fewer if the tree holds fewer) as (cloud row,
    /// d²), sorted by (d², row), into `out`. `prev`: the neighbours of a
    /// query nearby; when it holds `k` points, the search is bounded by the
    /// farthest of them from `x` (there are at least `k` points within that
    /// distance, so the `k` nearest are the same) and runs on the grid.
    fn nearest(&self, p: &[Vec3], x: Vec3, k: usize, prev: &[(u32, f32)], out: &mut Vec<(u32, f32)>) {
        if prev.len() >= k {
            let m = prev.iter().map(|&(r, _)| distance_sq(x, p[r as usize])).fold(0.0f32, f32::max);
            // A little over, so that rounding cannot leave one of them out.
            let bound = m * (1.0 + 1e-5) + f32::MIN_POSITIVE;
            // First within a tighter guess, the previous CV's own k-th
            // distance a little enlarged: when it holds k points they are
            // the k nearest all the same; else the sure bound.
            let guess = prev[k - 1].1 * GUESS_SQ;
            if guess > 0.0 && guess < bound && self.grid.nearest(x, k, guess, out) {
                return;
            }
            if self.grid.nearest(x, k, bound, out) {
                return;
            }
        }
        let n = NonZeroUsize::new(k).expect("k validated >= 1");
        out.clear();
        out.extend(self.tree.nearest_n::<SquaredEuclidean>(&x.to_array(), n).into_iter().map(|nn| (self.rows[nn.item as usize], nn.distance)));
        sort_by_distance(out);
    }
}

/// The first, guessed bound of a CV's search: the previous CV's squared
/// distance to its k-th neighbour times this (a distance 1.14 times as
/// far). On the 30,000 x 400 groom it cuts the CPU time by 6 % (1.0: more
/// time, most guesses too small; 1.75: almost none of the gain).
const GUESS_SQ: f32 = 1.3;

/// Cells a bounded grid search visits at most; a wider one goes to the tree.
const MAX_GRID_CELLS: usize = 512;

/// Grid cells per point at most (the cell size grows to keep to it).
const CELLS_PER_POINT: usize = 4;

/// Lanes of the distance scan (one SSE register of f32).
const LANES: usize = 4;

/// The points in a uniform grid of cubic cells, sorted by cell (x fastest)
/// and, within a cell, by row: a row of cells along x is one range of points.
struct Grid {
    origin: Vec3,
    /// 1 / cell size.
    inv: f32,
    dims: [usize; 3],
    /// Per cell, where its points start; one past the end last.
    start: Vec<u32>,
    /// Point coordinates, one array per axis, in cell order, followed by
    /// `LANES - 1` infinite ones so that a scan may read whole lanes past
    /// the end of a range.
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    /// Their cloud rows.
    rows: Vec<u32>,
}

impl Grid {
    /// Over `rows` (finite) of `p`, cells of about `cell` (enlarged to keep
    /// the cell count within [`CELLS_PER_POINT`] per point).
    fn new(p: &[Vec3], rows: &[u32], cell: f32) -> Self {
        let max_cells = (CELLS_PER_POINT * rows.len()).max(1) as f64;
        let first = |ext: Vec3| if cell > 0.0 && cell.is_finite() { cell as f64 } else { ext.max_element() as f64 };
        let cells = crate::spatial::CellLayout::new(p, rows, first, max_cells);
        let axis = |a: usize| -> Vec<f32> {
            cells.rows.iter().map(|&r| p[r as usize][a]).chain(std::iter::repeat_n(f32::INFINITY, LANES - 1)).collect()
        };
        let (xs, ys, zs) = (axis(0), axis(1), axis(2));
        let crate::spatial::CellLayout { origin, inv, dims, start, rows, .. } = cells;
        Self { origin, inv, dims, start, xs, ys, zs, rows }
    }

    /// The `k` nearest to `x` among the points within `bound_sq` (squared),
    /// as (row, d²) sorted by (d², row) into `best`, ties at the k-th
    /// distance going to the lower rows; `false` (and `best` unspecified)
    /// when the bound spans more than [`MAX_GRID_CELLS`] cells or holds
    /// fewer than `k` points.
    fn nearest(&self, x: Vec3, k: usize, bound_sq: f32, best: &mut Vec<(u32, f32)>) -> bool {
        // Cell coordinates, with a margin (in cells) far above the rounding of
        // a point's own cell, so that no point within the bound is missed.
        const MARGIN: f32 = 1e-3;
        let c = ((x - self.origin) * self.inv).to_array();
        let rc = bound_sq.sqrt() * self.inv + MARGIN;
        let mut span = [(0usize, 0usize); 3];
        for a in 0..3 {
            let (lo, hi) = (c[a] - rc, c[a] + rc);
            if !(hi >= 0.0) || !(lo < self.dims[a] as f32) {
                // Cannot happen with k points within the bound, but rounding
                // in a degenerate grid must not give a wrong answer.
                return false;
            }
            span[a] = ((lo.max(0.0) as usize).min(self.dims[a] - 1), (hi as usize).min(self.dims[a] - 1));
        }
        let cells: usize = span.iter().map(|&(a, b)| b - a + 1).product();
        if cells > MAX_GRID_CELLS {
            return false;
        }
        // Squared distance, in cells², from the query to each cell slab along y and z.
        let gap2 = |a: usize, i: usize| {
            let g = ((i as f32 - c[a]).max(c[a] - (i + 1) as f32) - MARGIN).max(0.0);
            g * g
        };
        let cell2 = 1.0 / (self.inv * self.inv);
        // The best k so far, sorted by (d², row); a point enters when it
        // beats the last. The result is the k smallest in (d², row) among the
        // points within the bound, whatever the order they are scanned in.
        best.clear();
        let mut worst = bound_sq;
        let (nx, ny) = (self.dims[0], self.dims[1]);
        for cz in span[2].0..=span[2].1 {
            let gz = gap2(2, cz);
            for cy in span[1].0..=span[1].1 {
                // A row of cells along x is one range of points; skip it when
                // its slab is beyond the current k-th distance.
                if (gz + gap2(1, cy)) * cell2 > worst {
                    continue;
                }
                let base = (cz * ny + cy) * nx;
                let (from, to) = (self.start[base + span[0].0] as usize, self.start[base + span[0].1 + 1] as usize);
                self.scan(x, from, to, k, best, &mut worst);
            }
        }
        if best.len() < k {
            sort_best(best);
        }
        // Fewer than k (or all) found means the bound did not hold: the tree decides.
        best.len() == k.min(self.rows.len())
    }

    /// Offers the points `from..to` to `best` (module doc of [`Grid::nearest`]):
    /// those within `worst` (squared), `worst` shrinking to the k-th once
    /// there are `k`. Distances as `spatial::distance_sq` and kiddo compute
    /// them (f32, `dx² + dy²` then `+ dz²`), `LANES` points at a time.
    #[inline]
    fn scan(&self, x: Vec3, from: usize, to: usize, k: usize, best: &mut Vec<(u32, f32)>, worst: &mut f32) {
        if from >= to {
            return;
        }
        // The axis arrays hold `rows.len() + LANES - 1` values (`Grid::new`),
        // so whole lanes up to `to <= rows.len()` stay within them.
        assert!(to <= self.rows.len());
        let rows = &self.rows[..];
        #[inline(always)]
        fn offer(rows: &[u32], i: usize, mut hits: u32, d2: [f32; LANES], k: usize, best: &mut Vec<(u32, f32)>, worst: &mut f32) {
            while hits != 0 {
                let l = hits.trailing_zeros() as usize;
                hits &= hits - 1;
                let d = d2[l];
                // `worst` may have shrunk since the lanes were compared.
                if d <= *worst {
                    let e = (rows[i + l], d);
                    if best.len() + 1 < k {
                        // The first k - 1 in scan order, sorted when the k-th comes.
                        best.push(e);
                        continue;
                    }
                    if best.len() < k {
                        best.push(e);
                        sort_best(best);
                    } else {
                        insert_best(best, k, e);
                    }
                    *worst = best[k - 1].1;
                }
            }
        }
        // Whole groups of lanes, then the last one, masked to `to`.
        let last = from + (to - from - 1) / LANES * LANES;
        let mut i = from;
        while i < last {
            let (d2, hits) = self.lanes_within(i, x, *worst);
            offer(rows, i, hits, d2, k, best, worst);
            i += LANES;
        }
        let (d2, hits) = self.lanes_within(last, x, *worst);
        offer(rows, last, hits & ((1u32 << (to - last)) - 1), d2, k, best, worst);
    }

    /// Squared distances from `x` to the points `i..i + LANES` and the mask
    /// of those `<= worst`; `i + LANES <= rows.len() + LANES - 1`.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn lanes_within(&self, i: usize, x: Vec3, worst: f32) -> ([f32; LANES], u32) {
        use std::arch::x86_64::*;
        debug_assert!(i + LANES <= self.xs.len() && self.xs.len() == self.ys.len() && self.ys.len() == self.zs.len());
        // SAFETY: SSE2 is part of x86_64. The loads read `i..i + LANES` of
        // each axis array, which `Grid::new` makes `LANES - 1` longer than
        // `rows`, and `Grid::scan` only asks for `i < rows.len()`.
        unsafe {
            let dx = _mm_sub_ps(_mm_loadu_ps(self.xs.as_ptr().add(i)), _mm_set1_ps(x.x));
            let dy = _mm_sub_ps(_mm_loadu_ps(self.ys.as_ptr().add(i)), _mm_set1_ps(x.y));
            let dz = _mm_sub_ps(_mm_loadu_ps(self.zs.as_ptr().add(i)), _mm_set1_ps(x.z));
            let d2 = _mm_add_ps(_mm_add_ps(_mm_mul_ps(dx, dx), _mm_mul_ps(dy, dy)), _mm_mul_ps(dz, dz));
            let hits = _mm_movemask_ps(_mm_cmple_ps(d2, _mm_set1_ps(worst))) as u32;
            let mut out = [0.0f32; LANES];
            _mm_storeu_ps(out.as_mut_ptr(), d2);
            (out, hits)
        }
    }

    /// [`Self::lanes_within_scalar`] where there is no SSE2.
    #[cfg(not(target_arch = "x86_64"))]
    #[inline(always)]
    fn lanes_within(&self, i: usize, x: Vec3, worst: f32) -> ([f32; LANES], u32) {
        self.lanes_within_scalar(i, x, worst)
    }

    /// The same arithmetic lane by lane, without SIMD (tested against the
    /// SSE2 version, so that both give the same bits).
    #[cfg(any(test, not(target_arch = "x86_64")))]
    #[inline(always)]
    fn lanes_within_scalar(&self, i: usize, x: Vec3, worst: f32) -> ([f32; LANES], u32) {
        let mut out = [0.0f32; LANES];
        let mut hits = 0u32;
        for (l, d_sq) in out.iter_mut().enumerate() {
            let (dx, dy, dz) = (self.xs[i + l] - x.x, self.ys[i + l] - x.y, self.zs[i + l] - x.z);
            *d_sq = dx * dx + dy * dy + dz * dz;
            hits |= u32::from(*d_sq <= worst) << l;
        }
        (out, hits)
    }
}

/// (d², row) order, that of the neighbour lists.
#[inline(always)]
fn less(a: (u32, f32), b: (u32, f32)) -> bool {
    a.1 < b.1 || (a.1 == b.1 && a.0 < b.0)
}

/// Sorts a short list by (d², row) (insertion sort).
#[inline]
fn sort_best(best: &mut [(u32, f32)]) {
    for i in 1..best.len() {
        let e = best[i];
        let mut at = i;
        while at > 0 && less(e, best[at - 1]) {
            best[at] = best[at - 1];
            at -= 1;
        }
        best[at] = e;
    }
}

/// Inserts `e` into `best` (sorted by (d², row), at most `k` long) when it
/// belongs among the `k` smallest.
#[inline]
fn insert_best(best: &mut Vec<(u32, f32)>, k: usize, e: (u32, f32)) {
    let mut at = best.len();
    if at == k {
        if !less(e, best[k - 1]) {
            return;
        }
        at -= 1;
    } else {
        best.push(e);
    }
    let b = best.as_mut_slice();
    while at > 0 && less(e, b[at - 1]) {
        b[at] = b[at - 1];
        at -= 1;
    }
    b[at] = e;
}

/// Interpolates one query point from its sorted neighbours `(index, d²)`.
fn interpolate(found: &[(u32, f32)], kernel: Kernel, ao: &[f32], indirect: Option<&[Vec3]>) -> (f32, Vec3, bool, bool) {
    let value = |i: u32| (ao[i as usize] as f64, indirect.map_or(glam::DVec3::ZERO, |v| v[i as usize].as_dvec3()));
    let (i0, d0) = found[0];
    if d0 == 0.0 {
        // On a cloud point: the mean of the coincident ones.
        let (mut sa, mut si, mut n) = (0.0f64, glam::DVec3::ZERO, 0usize);
        for &(i, d) in found.iter().take_while(|&&(_, d)| d == 0.0) {
            debug_assert_eq!(d, 0.0);
            let (a, c) = value(i);
            sa += a;
            si += c;
            n += 1;
        }
        let n = n as f64;
        return ((sa / n) as f32, (si / n).as_vec3(), true, false);
    }
    let h2 = found[found.len() - 1].1 as f64;
    let (mut sw, mut sa, mut si) = (0.0f64, 0.0f64, glam::DVec3::ZERO);
    for &(i, d2) in found {
        let d2 = d2 as f64;
        let t = 1.0 - d2 / h2;
        if t <= 0.0 {
            continue;
        }
        let c = t * t;
        let w = match kernel {
            Kernel::Shepard => c / d2,
            Kernel::Smooth => c,
        };
        let (a, col) = value(i);
        sw += w;
        sa += w * a;
        si += w * col;
    }
    if !(sw > 0.0) || !sw.is_finite() {
        let (a, c) = value(i0);
        return (a as f32, c.as_vec3(), false, true);
    }
    ((sa / sw) as f32, (si / sw).as_vec3(), false, false)
}

/// The result of one CV's own query.
struct Probe {
    ao: f32,
    indirect: Vec3,
    /// Distance to the nearest cloud point.
    nearest: f32,
    /// Its neighbours, to bound the next query.
    found: Vec<(u32, f32)>,
}

/// What one curve's CVs did, summed over curves for [`TransferStats`].
#[derive(Clone, Copy, Default)]
struct Counts {
    queried: usize,
    coincident: usize,
    degenerate: usize,
    non_finite: usize,
}

impl std::ops::Add for Counts {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        Self {
            queried: self.queried + o.queried,
            coincident: self.coincident + o.coincident,
            degenerate: self.degenerate + o.degenerate,
            non_finite: self.non_finite + o.non_finite,
        }
    }
}

/// One curve's outputs: ao, indirect (empty without indirect), and the
/// nearest-point distance of each queried CV (NaN for the others).
struct CurveOut<'o> {
    ao: &'o mut [f32],
    indirect: &'o mut [Vec3],
    nearest: &'o mut [f32],
}

impl CurveOut<'_> {
    fn set(&mut self, j: usize, q: &Probe) {
        self.ao[j] = q.ao;
        if !self.indirect.is_empty() {
            self.indirect[j] = q.indirect;
        }
        self.nearest[j] = q.nearest;
    }
}

/// One prim's search and the parameters, shared by its curves.
struct PrimJob<'a> {
    cloud: &'a Cloud<'a>,
    searcher: &'a Searcher,
    params: &'a TransferParams,
    queries: Queries,
}

impl PrimJob<'_> {
    /// One CV's own query into `found` (a buffer reused from CV to CV):
    /// its ao, indirect and distance to the nearest cloud point.
    fn probe_into(&self, x: Vec3, prev: &[(u32, f32)], found: &mut Vec<(u32, f32)>, counts: &mut Counts) -> (f32, Vec3, f32) {
        let prev = if self.queries == Queries::Independent { &[][..] } else { prev };
        self.searcher.nearest(self.cloud.p, x, self.params.k, prev, found);
        let (ao, indirect, coincident, degenerate) = interpolate(found, self.params.kernel, self.cloud.ao, self.cloud.indirect);
        counts.queried += 1;
        counts.coincident += usize::from(coincident);
        counts.degenerate += usize::from(degenerate);
        (ao, indirect, found[0].1.sqrt())
    }

    fn probe(&self, x: Vec3, prev: &[(u32, f32)], counts: &mut Counts) -> Probe {
        let mut found = Vec::with_capacity(self.params.k);
        let (ao, indirect, nearest) = self.probe_into(x, prev, &mut found, counts);
        Probe { ao, indirect, nearest, found }
    }

    /// The local length scale at a queried CV: the larger of its distance to
    /// the nearest cloud point and the cloud's spacing.
    fn scale(&self, q: &Probe) -> f64 {
        (q.nearest as f64).max(self.searcher.spacing as f64)
    }

    /// Every CV of one curve.
    fn curve(&self, p: &[Vec3], out: CurveOut<'_>) -> Counts {
        let mut counts = Counts::default();
        let mut i = 0;
        while i < p.len() {
            if !p[i].is_finite() {
                out.ao[i] = 0.0;
                if !out.indirect.is_empty() {
                    out.indirect[i] = Vec3::ZERO;
                }
                out.nearest[i] = f32::NAN;
                counts.non_finite += 1;
                i += 1;
                continue;
            }
            // A run of finite CVs: nothing is interpolated across a non-finite one.
            let e = p[i..].iter().position(|x| !x.is_finite()).map_or(p.len(), |n| i + n);
            let ind_run = if out.indirect.is_empty() { &mut [][..] } else { &mut out.indirect[i..e] };
            let run = CurveOut { ao: &mut out.ao[i..e], indirect: ind_run, nearest: &mut out.nearest[i..e] };
            self.run(&p[i..e], run, &mut counts);
            i = e;
        }
        counts
    }

    /// A run of finite CVs.
    fn run(&self, p: &[Vec3], mut out: CurveOut<'_>, counts: &mut Counts) {
        let Queries::AlongCurve(fraction) = self.queries else {
            // Two buffers for the neighbours, the previous CV's and this one's.
            let (mut prev, mut found) = (Vec::with_capacity(self.params.k), Vec::with_capacity(self.params.k));
            for (j, &x) in p.iter().enumerate() {
                let (ao, indirect, nearest) = self.probe_into(x, &prev, &mut found, counts);
                out.ao[j] = ao;
                if !out.indirect.is_empty() {
                    out.indirect[j] = indirect;
                }
                out.nearest[j] = nearest;
                std::mem::swap(&mut prev, &mut found);
            }
            return;
        };
        // Arc length along the CV polygon.
        let mut arc = Vec::with_capacity(p.len());
        let mut s = 0.0f64;
        arc.push(0.0);
        for w in p.windows(2) {
            s += (w[1] - w[0]).as_dvec3().length();
            arc.push(s);
        }
        let mut a = 0;
        let mut qa = self.probe(p[0], &[], counts);
        out.set(0, &qa);
        while a + 1 < p.len() {
            // The farthest CV within the step allowed at `a` (at least the next one).
            let reach = arc[a] + fraction * self.scale(&qa);
            let mut b = a + 1;
            while b + 1 < p.len() && arc[b + 1] <= reach {
                b += 1;
            }
            let qb = self.probe(p[b], &qa.found, counts);
            out.set(b, &qb);
            self.fill(p, &arc, fraction, a, &qa, b, &qb, &mut out, counts);
            a = b;
            qa = qb;
        }
    }

    /// The CVs strictly between the queried `a` and `b`: interpolated when
    /// the step rule allows it at both ends, else split at the middle CV.
    #[allow(clippy::too_many_arguments)]
    fn fill(&self, p: &[Vec3], arc: &[f64], fraction: f64, a: usize, qa: &Probe, b: usize, qb: &Probe, out: &mut CurveOut<'_>, counts: &mut Counts) {
        if b - a < 2 {
            return;
        }
        let len = arc[b] - arc[a];
        if len <= fraction * self.scale(qa).min(self.scale(qb)) {
            for j in a + 1..b {
                let t = if len > 0.0 { (arc[j] - arc[a]) / len } else { 0.0 };
                out.ao[j] = (qa.ao as f64 + (qb.ao as f64 - qa.ao as f64) * t) as f32;
                if !out.indirect.is_empty() {
                    let (ia, ib) = (qa.indirect.as_dvec3(), qb.indirect.as_dvec3());
                    out.indirect[j] = (ia + (ib - ia) * t).as_vec3();
                }
                out.nearest[j] = f32::NAN;
            }
            return;
        }
        let m = (a + b) / 2;
        let qm = self.probe(p[m], &qa.found, counts);
        out.set(m, &qm);
        self.fill(p, arc, fraction, a, qa, m, &qm, out, counts);
        self.fill(p, arc, fraction, m, &qm, b, qb, out, counts);
    }
}

/// The non-NaN values of `parts` at ranks `round((n - 1) q)` in
/// `f32::total_cmp` order (as `select_nth_unstable_by` on all of them would
/// give), for each `q` in [0, 1]; `None` when there is none. In parallel: a
/// histogram of the values' top 16 bits (in an order-preserving encoding)
/// finds the bin of each rank, and only that bin's values are selected from.
fn ranks<const N: usize>(parts: &[Vec<f32>], qs: [f64; N]) -> Option<[f32; N]> {
    const SHIFT: u32 = 16;
    const BINS: usize = 1 << (32 - SHIFT);
    const CHUNK: usize = 1 << 18;
    // `total_cmp` order as unsigned order.
    let key = |v: f32| {
        let b = v.to_bits();
        if b >> 31 == 1 { !b } else { b | 0x8000_0000 }
    };
    let chunks = || parts.par_iter().flat_map(|p| p.par_chunks(CHUNK));
    let hist = chunks()
        .fold(
            || vec![0u64; BINS],
            |mut h, c| {
                for &v in c.iter().filter(|v| !v.is_nan()) {
                    h[(key(v) >> SHIFT) as usize] += 1;
                }
                h
            },
        )
        .reduce(
            || vec![0u64; BINS],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                a
            },
        );
    let n: u64 = hist.iter().sum();
    if n == 0 {
        return None;
    }
    // Each rank's bin and its rank within the bin.
    let at = qs.map(|q| {
        let r = ((n - 1) as f64 * q).round() as u64;
        let (mut bin, mut before) = (0usize, 0u64);
        while before + hist[bin] <= r {
            before += hist[bin];
            bin += 1;
        }
        (bin, (r - before) as usize)
    });
    let mut bins: Vec<usize> = at.iter().map(|&(b, _)| b).collect();
    bins.sort_unstable();
    bins.dedup();
    // The values of those bins, in one pass (in any order: a selection does not depend on it).
    let mut inside = chunks()
        .fold(
            || vec![Vec::new(); bins.len()],
            |mut acc: Vec<Vec<f32>>, c| {
                for &v in c.iter().filter(|v| !v.is_nan()) {
                    if let Some(j) = bins.iter().position(|&b| b == (key(v) >> SHIFT) as usize) {
                        acc[j].push(v);
                    }
                }
                acc
            },
        )
        .reduce(
            || vec![Vec::new(); bins.len()],
            |mut a, b| {
                a.iter_mut().zip(b).for_each(|(x, y)| x.extend(y));
                a
            },
        );
    Some(at.map(|(bin, r)| {
        let j = bins.iter().position(|&b| b == bin).expect("a bin of the ranks");
        *inside[j].select_nth_unstable_by(r, f32::total_cmp).1
    }))
}

/// The CVs of a curve the GI gathers at ([`TransferParams::curve_receivers`]):
/// the first, the last and every `stride`-th between (none for a curve
/// without CVs).
pub fn receiver_cvs(n_cvs: usize, stride: usize) -> impl Iterator<Item = usize> {
    let stride = stride.max(1);
    (0..n_cvs).filter(move |&j| j % stride == 0 || j + 1 == n_cvs)
}

/// The stride of [`receiver_cvs`] that keeps the receivers of curves of
/// `cvs_per_curve` CVs within `budget`: the smallest such, at least 1 (a
/// curve always has its two ends).
pub fn receiver_stride(cvs_per_curve: &[usize], budget: f64) -> usize {
    let count = |s: usize| -> f64 { cvs_per_curve.iter().map(|&n| if n == 0 { 0.0 } else { (n.div_ceil(s) + usize::from((n - 1) % s != 0)) as f64 }).sum() };
    let longest = cvs_per_curve.iter().copied().max().unwrap_or(1).max(1);
    // The count falls as the stride grows: bisect.
    let (mut lo, mut hi) = (1usize, longest);
    if count(lo) <= budget {
        return lo;
    }
    while lo + 1 < hi {
        let mid = (lo + hi) / 2;
        if count(mid) <= budget {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

/// A curve receiver's values: curve, CV, ao, indirect.
pub type CurveSample = (u32, u32, f32, Option<Vec3>);

/// Overwrites the values of the CVs of each curve that has receivers with
/// theirs interpolated linearly in CV index between the curve's receivers
/// (`samples`: curve, CV, ao, indirect; sorted by curve, then CV; a curve's
/// CVs outside its first and last receiver take the nearer one's). `first_cv`
/// gives each curve's first CV in `values`.
pub fn along_curves(values: &mut CvValues, first_cv: &dyn Fn(usize) -> usize, samples: &[CurveSample]) {
    let mut k = 0;
    while k < samples.len() {
        let c = samples[k].0;
        let end = k + samples[k..].iter().take_while(|s| s.0 == c).count();
        let run = &samples[k..end];
        let base = first_cv(c as usize);
        let last = run.last().expect("a run has a sample").1 as usize;
        for j in 0..=last {
            // The receivers on either side of CV j.
            let b = run.partition_point(|s| (s.1 as usize) < j).min(run.len() - 1);
            let a = if run[b].1 as usize == j || b == 0 { b } else { b - 1 };
            let (sa, sb) = (&run[a], &run[b]);
            let t = if sb.1 > sa.1 { (j as f32 - sa.1 as f32) / (sb.1 - sa.1) as f32 } else { 0.0 };
            let t = t.clamp(0.0, 1.0);
            if let Some(v) = values.ao.get_mut(base + j) {
                *v = sa.2 + (sb.2 - sa.2) * t;
            }
            if let (Some(ind), Some(ia), Some(ib)) = (values.indirect.as_mut(), sa.3, sb.3) {
                if let Some(v) = ind.get_mut(base + j) {
                    *v = ia + (ib - ia) * t;
                }
            }
        }
        k = end;
    }
}

/// `ao` (and `indirect`) at every CV of every prim, each CV with its own
/// query ([`Queries::EveryCv`]).
///
/// `cloud_prim[i]` names the prim of cloud point `i` with the same numbers as
/// `prims[j].0`. Prims come back in the order given. An empty cloud (no
/// finite point) gives `None`: there is nothing to interpolate from.
pub fn transfer(
    cloud: &Cloud<'_>,
    cloud_prim: &[u32],
    prims: &[(u32, Cvs<'_>)],
    params: &TransferParams,
) -> Option<(Vec<CvValues>, TransferStats)> {
    transfer_with(cloud, cloud_prim, prims, params, Queries::EveryCv)
}

/// [`transfer`] with the choice of which CVs are queried.
pub fn transfer_with(
    cloud: &Cloud<'_>,
    cloud_prim: &[u32],
    prims: &[(u32, Cvs<'_>)],
    params: &TransferParams,
    queries: Queries,
) -> Option<(Vec<CvValues>, TransferStats)> {
    assert_eq!(cloud.p.len(), cloud.ao.len(), "one ao per cloud point");
    assert_eq!(cloud.p.len(), cloud_prim.len(), "one prim per cloud point");
    if let Some(ind) = cloud.indirect {
        assert_eq!(ind.len(), cloud.p.len(), "one indirect per cloud point");
    }
    let n_finite = cloud.p.iter().filter(|p| p.is_finite()).count();
    if n_finite == 0 {
        return None;
    }
    let mut stats = TransferStats {
        k: params.k,
        kernel: Some(params.kernel),
        cloud_points: n_finite,
        ..Default::default()
    };
    // The whole cloud's search, built when a prim needs it.
    let whole = std::cell::OnceCell::new();
    let whole_search = || whole.get_or_init(|| Searcher::new(cloud.p, 0..cloud.p.len() as u32, params.k).expect("a finite point"));
    // Per prim, the nearest-point distance of each queried CV (NaN for the others).
    let mut nearest_parts: Vec<Vec<f32>> = Vec::with_capacity(prims.len());
    let mut counts = Counts::default();
    let mut spacings = Vec::new();
    let mut out = Vec::with_capacity(prims.len());
    for (prim, cvs) in prims {
        assert_eq!(cvs.p.len(), cvs.valid.len(), "one validity flag per CV");
        let n = cvs.p.len();
        // The prim's own points (rows ascend, so (distance, row) order is kept),
        // their tree built (one thread) while the outputs are allocated.
        let own_search = || params.same_prim.then(|| Searcher::new(cloud.p, (0..cloud_prim.len() as u32).filter(|&r| cloud_prim[r as usize] == *prim), params.k)).flatten();
        let outputs = || {
            // `ao` and `nearest` zeroed by the allocator (every value is
            // written by its curve below); `indirect` filled in parallel.
            let mut indirect = Vec::new();
            if cloud.indirect.is_some() {
                indirect.par_extend(rayon::iter::repeat_n(Vec3::ZERO, n));
            }
            (vec![0.0f32; n], indirect, vec![0.0f32; n])
        };
        let (own, (mut ao, mut indirect, mut nearest)) = rayon::join(own_search, outputs);
        if params.same_prim && own.is_none() {
            stats.prims_using_whole_cloud += 1;
        }
        let searcher = match &own {
            Some(s) => s,
            None => whole_search(),
        };
        spacings.push(searcher.spacing);
        let job = PrimJob { cloud, searcher, params, queries };
        // The curves, as disjoint pieces of the outputs. CVs beyond the
        // counts (which validation makes add up) are one curve each.
        let mut pieces = Vec::with_capacity(cvs.curve_vertex_counts.len());
        {
            let (mut ra, mut ri, mut rn) = (&mut ao[..], &mut indirect[..], &mut nearest[..]);
            let mut start = 0usize;
            let lens = cvs.curve_vertex_counts.iter().map(|&c| c.max(0) as usize).chain(std::iter::repeat(1));
            for len in lens {
                if start >= n {
                    break;
                }
                let len = len.min(n - start);
                if len == 0 {
                    continue;
                }
                let (ha, ta) = std::mem::take(&mut ra).split_at_mut(len);
                let (hn, tn) = std::mem::take(&mut rn).split_at_mut(len);
                let hi = if ri.is_empty() {
                    &mut [][..]
                } else {
                    let (hi, ti) = std::mem::take(&mut ri).split_at_mut(len);
                    ri = ti;
                    hi
                };
                (ra, rn) = (ta, tn);
                pieces.push((start, CurveOut { ao: ha, indirect: hi, nearest: hn }));
                start += len;
            }
        }
        let sum = pieces
            .into_par_iter()
            .map(|(start, piece)| {
                let len = piece.ao.len();
                job.curve(&cvs.p[start..start + len], piece)
            })
            .reduce(Counts::default, |a, b| a + b);
        counts = counts + sum;
        stats.cvs += n;
        stats.invalid_curve_cvs += cvs.valid.par_iter().filter(|v| !**v).count();
        nearest_parts.push(nearest);
        out.push(CvValues { ao, indirect: cloud.indirect.map(|_| indirect) });
    }
    stats.queried = counts.queried;
    stats.non_finite_cvs = counts.non_finite;
    stats.coincident = counts.coincident;
    stats.degenerate = counts.degenerate;
    if !spacings.is_empty() {
        let mid = spacings.len() / 2;
        stats.cloud_spacing_median = *spacings.select_nth_unstable_by(mid, f32::total_cmp).1;
    }
    if let Some([median, p90, max]) = ranks(&nearest_parts, [0.5, 0.9, 1.0]) {
        stats.nearest_distance_median = median;
        stats.nearest_distance_p90 = p90;
        stats.nearest_distance_max = max;
    }
    Some((out, stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spatial::tests::random_points;

    #[test]
    fn lane_scan_is_the_scalar_arithmetic_bit_for_bit() {
        // The SSE2 scan (on x86_64) against the lane-by-lane one, up to the
        // last point (whose lanes reach into the padding).
        let p = random_points(1001, 41);
        let rows: Vec<u32> = (0..p.len() as u32).collect();
        let grid = Grid::new(&p, &rows, 0.1);
        for (q, &x) in random_points(50, 42).iter().enumerate() {
            let worst = 0.05 * (q % 7) as f32;
            for i in 0..rows.len() {
                let (a, ma) = grid.lanes_within(i, x, worst);
                let (b, mb) = grid.lanes_within_scalar(i, x, worst);
                assert_eq!((a.map(f32::to_bits), ma), (b.map(f32::to_bits), mb), "point {i}, query {q}");
            }
        }
    }

    fn run(cloud_p: &[Vec3], ao: &[f32], ind: Option<&[Vec3]>, cvs: &[Vec3], params: &TransferParams) -> (CvValues, TransferStats) {
        let cloud = Cloud { p: cloud_p, ao, indirect: ind };
        let prim = vec![0u32; cloud_p.len()];
        let valid = vec![true; cvs.len()];
        // Scattered CVs: each its own curve.
        let counts = vec![1; cvs.len()];
        let (mut v, s) = transfer(&cloud, &prim, &[(0, Cvs { p: cvs, valid: &valid, curve_vertex_counts: &counts })], params).unwrap();
        (v.remove(0), s)
    }

    fn both_kernels() -> [TransferParams; 2] {
        [TransferParams::default(), TransferParams { kernel: Kernel::Smooth, ..Default::default() }]
    }

    #[test]
    fn constant_field_is_reproduced_exactly() {
        let cloud = random_points(500, 1);
        let ao = vec![0.375f32; cloud.len()];
        let ind = vec![Vec3::new(0.25, 0.5, 0.125); cloud.len()];
        let cvs = random_points(300, 2);
        for params in both_kernels() {
            let (v, _) = run(&cloud, &ao, Some(&ind), &cvs, &params);
            assert!(v.ao.iter().all(|&a| a == 0.375), "{:?}", params.kernel);
            assert!(v.indirect.unwrap().iter().all(|&c| c == Vec3::new(0.25, 0.5, 0.125)));
        }
    }

    #[test]
    fn linear_field_is_reproduced_approximately() {
        // A dense cloud in the unit cube; CVs well inside it.
        let cloud: Vec<Vec3> = random_points(20_000, 3);
        let f = |p: Vec3| 0.5 + 0.2 * p.x - 0.1 * p.y + 0.15 * p.z;
        let ao: Vec<f32> = cloud.iter().map(|&p| f(p)).collect();
        let cvs: Vec<Vec3> = random_points(500, 4).into_iter().map(|p| p * 0.8).collect();
        for params in both_kernels() {
            let (v, _) = run(&cloud, &ao, None, &cvs, &params);
            let err: Vec<f32> = cvs.iter().zip(&v.ao).map(|(&p, &a)| (a - f(p)).abs()).collect();
            let max = err.iter().cloned().fold(0.0, f32::max);
            let mean = err.iter().sum::<f32>() / err.len() as f32;
            // The field varies by about 0.45 over the cube; neighbour spacing is
            // about 0.07, so a kernel without linear precision is off by a
            // fraction of 0.45 x 0.07 / 2.
            assert!(max < 0.02 && mean < 0.005, "{:?}: max {max}, mean {mean}", params.kernel);
            // And it is not the constant: the nearest-neighbour-free mean would be far off.
            assert!(cvs.iter().zip(&v.ao).any(|(&p, &a)| (a - 0.5).abs() > 0.1 && (a - f(p)).abs() < 0.02));
        }
    }

    #[test]
    fn a_cv_on_a_cloud_point_gets_its_value() {
        let cloud = random_points(200, 5);
        let ao: Vec<f32> = (0..cloud.len()).map(|i| (i as f32 * 0.618).fract()).collect();
        let ind: Vec<Vec3> = ao.iter().map(|&a| Vec3::new(a, 1.0 - a, 0.5 * a)).collect();
        let cvs: Vec<Vec3> = cloud.iter().step_by(7).copied().collect();
        let (v, s) = run(&cloud, &ao, Some(&ind), &cvs, &TransferParams::default());
        let ind_out = v.indirect.unwrap();
        for (j, i) in (0..cloud.len()).step_by(7).enumerate() {
            assert_eq!(v.ao[j], ao[i]);
            assert_eq!(ind_out[j], ind[i]);
        }
        assert_eq!(s.coincident, cvs.len());
        // Shepard tends to the point's value next to it.
        let near: Vec<Vec3> = cvs.iter().map(|&p| p + Vec3::splat(1e-4)).collect();
        let (w, _) = run(&cloud, &ao, None, &near, &TransferParams::default());
        for (j, i) in (0..cloud.len()).step_by(7).enumerate() {
            assert!((w.ao[j] - ao[i]).abs() < 1e-3, "{} vs {}", w.ao[j], ao[i]);
        }
    }

    #[test]
    fn coincident_points_give_no_nan() {
        // Many cloud points at one place, with different values; CVs on, near and far from it.
        let mut cloud = vec![Vec3::new(0.1, 0.2, 0.3); 100];
        let mut ao: Vec<f32> = (0..100).map(|i| i as f32 / 99.0).collect();
        cloud.push(Vec3::new(0.9, 0.9, 0.9));
        ao.push(0.25);
        let cvs = vec![Vec3::new(0.1, 0.2, 0.3), Vec3::new(0.1, 0.2, 0.31), Vec3::new(-5.0, 3.0, 2.0), Vec3::new(0.9, 0.9, 0.9)];
        for params in [TransferParams::default(), TransferParams { k: 1, ..Default::default() }, TransferParams { kernel: Kernel::Smooth, k: 3, ..Default::default() }] {
            let (v, s) = run(&cloud, &ao, None, &cvs, &params);
            assert!(v.ao.iter().all(|a| a.is_finite() && (0.0..=1.0).contains(a)), "{params:?}: {:?}", v.ao);
            // Off the pile, the k nearest are all coincident at distance h: all
            // weights 0, so the nearest point's value.
            assert_eq!(s.degenerate, 2, "{s:?}");
            // One of the pile's values (which of the tied points the tree returns is its own choice).
            assert!(((v.ao[1] * 99.0).round() - v.ao[1] * 99.0).abs() < 1e-4, "{}", v.ao[1]);
            assert_eq!(v.ao[3], 0.25);
        }
        // On the pile, with k larger than the pile: the mean of the coincident points.
        let pile = vec![Vec3::new(0.1, 0.2, 0.3); 11];
        let pile_ao: Vec<f32> = (0..11).map(|i| i as f32 / 10.0).collect();
        let (v, s) = run(&pile, &pile_ao, None, &cvs[..1], &TransferParams { k: 64, ..Default::default() });
        assert!((v.ao[0] - 0.5).abs() < 1e-6, "{}", v.ao[0]);
        assert_eq!(s.coincident, 1);
    }

    #[test]
    fn non_finite_and_invalid_cvs_are_counted() {
        let cloud = random_points(50, 6);
        let ao = vec![0.5f32; 50];
        let cvs = vec![Vec3::ZERO, Vec3::new(f32::NAN, 0.0, 0.0), Vec3::new(0.1, 0.0, 0.0)];
        let valid = vec![true, false, false];
        let prim = vec![0u32; 50];
        let (v, s) = transfer(&Cloud { p: &cloud, ao: &ao, indirect: None }, &prim, &[(0, Cvs { p: &cvs, valid: &valid, curve_vertex_counts: &[3] })], &TransferParams::default()).unwrap();
        assert_eq!(v[0].ao, vec![0.5, 0.0, 0.5]);
        assert_eq!((s.invalid_curve_cvs, s.non_finite_cvs, s.cvs), (2, 1, 3));
        assert!(v[0].indirect.is_none());
    }

    #[test]
    fn same_prim_keeps_prims_apart_and_falls_back() {
        // Prim 0 at x = 0 with ao 0.1; prim 1 at x = 1 with ao 0.9; prim 2 has no points.
        let mut cloud = Vec::new();
        let mut ao = Vec::new();
        let mut prim = Vec::new();
        for (k, p) in random_points(200, 7).into_iter().enumerate() {
            let side = (k % 2) as u32;
            cloud.push(p * 0.1 + Vec3::X * side as f32);
            ao.push(if side == 0 { 0.1 } else { 0.9 });
            prim.push(side);
        }
        let x = [Vec3::new(0.95, 0.0, 0.0)];
        let valid = [true];
        let one = [1];
        let cv = || Cvs { p: &x, valid: &valid, curve_vertex_counts: &one };
        let prims = [(0, cv()), (1, cv()), (2, cv())];
        let c = Cloud { p: &cloud, ao: &ao, indirect: None };
        let (v, s) = transfer(&c, &prim, &prims, &TransferParams::default()).unwrap();
        assert!((v[0].ao[0] - 0.1).abs() < 1e-6);
        assert!((v[1].ao[0] - 0.9).abs() < 1e-6);
        assert!((v[2].ao[0] - 0.9).abs() < 1e-6, "whole cloud: prim 1's points are nearest");
        assert_eq!(s.prims_using_whole_cloud, 1);
        let (v, s) = transfer(&c, &prim, &prims, &TransferParams { same_prim: false, ..Default::default() }).unwrap();
        assert!((v[0].ao[0] - 0.9).abs() < 1e-6);
        assert_eq!(s.prims_using_whole_cloud, 0);
    }

    #[test]
    fn empty_cloud_gives_none() {
        let x = [Vec3::ZERO];
        let valid = [true];
        assert!(transfer(&Cloud { p: &[], ao: &[], indirect: None }, &[], &[(0, Cvs { p: &x, valid: &valid, curve_vertex_counts: &[1] })], &TransferParams::default()).is_none());
    }

    #[test]
    fn deterministic_across_thread_counts() {
        let cloud = random_points(5000, 8);
        let ao: Vec<f32> = cloud.iter().map(|p| (p.x * 3.0).sin() * 0.5 + 0.5).collect();
        let ind: Vec<Vec3> = cloud.iter().map(|p| p.abs()).collect();
        let cvs = random_points(20_000, 9);
        let go = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| run(&cloud, &ao, Some(&ind), &cvs, &TransferParams::default()))
        };
        let (a, sa) = go(1);
        let (b, sb) = go(2);
        assert_eq!(sa, sb);
        assert_eq!(a.ao.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), b.ao.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
        assert_eq!(a.indirect, b.indirect);
    }

    /// `n` curves of `m` CVs each, `step` apart, wandering smoothly through
    /// the cube [-0.8, 0.8]³ (seeded).
    fn wavy_curves(n: usize, m: usize, step: f32, seed: u64) -> (Vec<Vec3>, Vec<i32>) {
        let starts = random_points(n, seed);
        let phases = random_points(n, seed + 1);
        let mut p = Vec::with_capacity(n * m);
        for (s, ph) in starts.iter().zip(&phases) {
            let mut x = *s * 0.8;
            for j in 0..m {
                p.push(x);
                let t = j as f32 * step * 3.0;
                let dir = Vec3::new((t + ph.x * 3.0).sin(), (1.3 * t + ph.y * 3.0).cos(), 0.5 + 0.5 * ph.z).normalize();
                x = (x + dir * step).clamp(Vec3::splat(-0.8), Vec3::splat(0.8));
            }
        }
        (p, vec![m as i32; n])
    }

    fn run_curves(cloud_p: &[Vec3], ao: &[f32], ind: Option<&[Vec3]>, cvs: &[Vec3], counts: &[i32], q: Queries) -> (CvValues, TransferStats) {
        let cloud = Cloud { p: cloud_p, ao, indirect: ind };
        let prim = vec![0u32; cloud_p.len()];
        let valid = vec![true; cvs.len()];
        let prims = [(0, Cvs { p: cvs, valid: &valid, curve_vertex_counts: counts })];
        let (mut v, s) = transfer_with(&cloud, &prim, &prims, &TransferParams::default(), q).unwrap();
        (v.remove(0), s)
    }

    fn bits(v: &CvValues) -> (Vec<u32>, Vec<[u32; 3]>) {
        let ind = v.indirect.iter().flatten().map(|c| c.to_array().map(f32::to_bits)).collect();
        (v.ao.iter().map(|a| a.to_bits()).collect(), ind)
    }

    /// A rough field: smooth plus per-point noise, so that a wrong neighbour shows.
    fn rough_field(cloud: &[Vec3]) -> (Vec<f32>, Vec<Vec3>) {
        let ao: Vec<f32> = cloud.iter().enumerate().map(|(i, p)| 0.5 + 0.3 * (3.0 * p.x).sin() * p.y + 0.1 * ((i as f32 * 0.618).fract() - 0.5)).collect();
        let ind = cloud.iter().zip(&ao).map(|(p, &a)| Vec3::new(a, p.z.abs(), 1.0 - a)).collect();
        (ao, ind)
    }

    #[test]
    fn bounded_search_finds_the_same_neighbours() {
        // CVs 0.01 apart (much finer than the cloud) and 0.3 apart (much coarser):
        // both the grid path and the kd-tree fallbacks are exercised.
        let cloud = random_points(20_000, 12);
        let (ao, ind) = rough_field(&cloud);
        for (step, m) in [(0.01, 200), (0.3, 12)] {
            let (cvs, counts) = wavy_curves(60, m, step, 13);
            let (a, sa) = run_curves(&cloud, &ao, Some(&ind), &cvs, &counts, Queries::Independent);
            let (b, sb) = run_curves(&cloud, &ao, Some(&ind), &cvs, &counts, Queries::EveryCv);
            assert_eq!(bits(&a), bits(&b), "step {step}");
            assert_eq!(sa, sb);
            assert_eq!(sa.queried, cvs.len());
        }
        // Sparse and clustered clouds: a few points, and two far-apart clumps.
        let mut clumps: Vec<Vec3> = random_points(300, 14).into_iter().map(|p| p * 0.05 + Vec3::splat(0.5)).collect();
        clumps.extend(random_points(300, 15).into_iter().map(|p| p * 0.05 - Vec3::splat(0.5)));
        for cloud in [random_points(9, 16), clumps] {
            let (ao, ind) = rough_field(&cloud);
            let (cvs, counts) = wavy_curves(20, 80, 0.02, 17);
            let (a, _) = run_curves(&cloud, &ao, Some(&ind), &cvs, &counts, Queries::Independent);
            let (b, _) = run_curves(&cloud, &ao, Some(&ind), &cvs, &counts, Queries::EveryCv);
            assert_eq!(bits(&a), bits(&b), "{} points", cloud.len());
        }
    }

    #[test]
    fn along_curve_equals_every_cv_where_every_cv_is_queried() {
        // CV step 0.3, far coarser than half the cloud's spacing or the CVs'
        // distance to it: the rule queries every CV, and nothing changes.
        let cloud = random_points(20_000, 18);
        let (ao, ind) = rough_field(&cloud);
        let (cvs, counts) = wavy_curves(100, 6, 0.3, 19);
        let (a, sa) = run_curves(&cloud, &ao, Some(&ind), &cvs, &counts, Queries::EveryCv);
        let (b, sb) = run_curves(&cloud, &ao, Some(&ind), &cvs, &counts, Queries::AlongCurve(STEP_FRACTION));
        assert!(sa.cloud_spacing_median > 0.0 && sa.nearest_distance_max * STEP_FRACTION as f32 * 2.0 < 0.3, "{sa:?}");
        assert_eq!(sb.queried, cvs.len());
        assert_eq!(bits(&a), bits(&b));
        assert_eq!(sa, sb);
    }

    #[test]
    fn along_curve_interpolates_a_dense_curve_within_a_bound() {
        // A smooth field (no per-point noise) and curves with CVs 0.002 apart,
        // some 20 times finer than the cloud's spacing.
        let cloud = random_points(20_000, 20);
        let f = |p: Vec3| 0.5 + 0.3 * (2.0 * p.x).sin() * p.y;
        let ao: Vec<f32> = cloud.iter().map(|&p| f(p)).collect();
        let (cvs, counts) = wavy_curves(30, 400, 0.002, 21);
        let (a, sa) = run_curves(&cloud, &ao, None, &cvs, &counts, Queries::EveryCv);
        let (b, sb) = run_curves(&cloud, &ao, None, &cvs, &counts, Queries::AlongCurve(STEP_FRACTION));
        assert!(sa.cloud_spacing_median > 20.0 * 0.002, "{sa:?}");
        // Most CVs interpolated...
        assert!(sb.queried * 4 < cvs.len(), "{} of {} queried", sb.queried, cvs.len());
        // ...the queried ones exactly, the others within a small bound of the full query.
        let err: Vec<f32> = a.ao.iter().zip(&b.ao).map(|(x, y)| (x - y).abs()).collect();
        let max = err.iter().cloned().fold(0.0, f32::max);
        let mean = err.iter().sum::<f32>() / err.len() as f32;
        // Measured: 1,270 of 12,000 queried, max 0.010, mean 0.0003.
        assert!(max < 0.02 && mean < 0.001, "max {max}, mean {mean}");
        assert!(err.iter().filter(|&&e| e == 0.0).count() >= sb.queried);
        assert!(max > 0.0, "interpolated CVs differ a little from their own query");
    }

    #[test]
    fn curves_are_deterministic_across_thread_counts() {
        let cloud = random_points(5000, 22);
        let (ao, ind) = rough_field(&cloud);
        let (mut cvs, counts) = wavy_curves(200, 50, 0.01, 23);
        cvs[77] = Vec3::NAN;
        for q in [Queries::EveryCv, Queries::AlongCurve(STEP_FRACTION), Queries::AlongCurve(4.0)] {
            let go = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                pool.install(|| run_curves(&cloud, &ao, Some(&ind), &cvs, &counts, q))
            };
            let (a, sa) = go(1);
            let (b, sb) = go(2);
            assert_eq!(sa, sb, "{q:?}");
            assert_eq!(sa.non_finite_cvs, 1);
            assert_eq!(bits(&a), bits(&b), "{q:?}");
            assert_eq!(a.ao[77], 0.0);
        }
    }

    #[test]
    fn ranks_are_those_of_a_full_selection() {
        // Negative, zero, repeated and NaN values over several parts, one of them empty.
        let mut rng = crate::rng::SplitMix64::new(31);
        let mut parts: Vec<Vec<f32>> = Vec::new();
        for n in [0usize, 1, 700_000, 3] {
            parts.push((0..n).map(|i| match i % 7 { 0 => f32::NAN, 1 => 0.25, 2 => -rng.next_f32(), _ => rng.next_f32() * 3.0 }).collect());
        }
        let mut all: Vec<f32> = parts.iter().flatten().copied().filter(|v| !v.is_nan()).collect();
        let qs = [0.0, 0.1, 0.5, 0.9, 0.999, 1.0];
        let got = ranks(&parts, qs).unwrap();
        for (q, g) in qs.iter().zip(got) {
            let i = ((all.len() - 1) as f64 * q).round() as usize;
            assert_eq!(g.to_bits(), all.select_nth_unstable_by(i, f32::total_cmp).1.to_bits(), "q {q}");
        }
        assert!(ranks(&[vec![f32::NAN], vec![]], [0.5]).is_none());
    }

    #[test]
    fn k_is_validated() {
        assert!(TransferParams { k: 0, ..Default::default() }.validate().is_err());
        assert!(TransferParams { k: MAX_K + 1, ..Default::default() }.validate().is_err());
        assert!(TransferParams::default().validate().is_ok());
    }

    #[test]
    fn receivers_take_both_ends_and_every_stride_th_cv() {
        assert_eq!(receiver_cvs(10, 4).collect::<Vec<_>>(), vec![0, 4, 8, 9]);
        assert_eq!(receiver_cvs(9, 4).collect::<Vec<_>>(), vec![0, 4, 8]);
        assert_eq!(receiver_cvs(1, 4).collect::<Vec<_>>(), vec![0]);
        assert_eq!(receiver_cvs(0, 4).count(), 0);
        assert_eq!(receiver_cvs(5, 1).count(), 5);
        // The stride is the smallest that fits the budget.
        let curves = [24usize; 100];
        let count = |s: usize| curves.iter().map(|&n| receiver_cvs(n, s).count()).sum::<usize>() as f64;
        for budget in [2400.0, 1300.0, 600.0, 450.0, 10.0] {
            let s = receiver_stride(&curves, budget);
            assert!(count(s) <= budget || s == 24, "budget {budget}: stride {s} gives {}", count(s));
            assert!(s == 1 || count(s - 1) > budget, "budget {budget}: stride {s} is not the smallest");
        }
    }

    #[test]
    fn along_curves_interpolates_between_a_curves_own_receivers() {
        // Two curves of 5 and 3 CVs; the first has receivers at CVs 0, 2, 4,
        // the second none (its values stay the cloud's).
        let mut v = CvValues { ao: vec![9.0; 8], indirect: Some(vec![Vec3::splat(9.0); 8]) };
        let s = [(0u32, 0u32, 0.2f32, Some(Vec3::X)), (0, 2, 0.6, Some(Vec3::Y)), (0, 4, 1.0, Some(Vec3::Z))];
        along_curves(&mut v, &|c| [0usize, 5][c], &s);
        let want = [0.2, 0.4, 0.6, 0.8, 1.0, 9.0, 9.0, 9.0];
        for (j, (&a, &b)) in v.ao.iter().zip(&want).enumerate() {
            assert!((a - b).abs() < 1e-6, "cv {j}: {a}, want {b}");
        }
        let ind = v.indirect.unwrap();
        assert!((ind[1] - Vec3::new(0.5, 0.5, 0.0)).length() < 1e-6 && ind[4] == Vec3::Z && ind[6] == Vec3::splat(9.0));
    }

}
