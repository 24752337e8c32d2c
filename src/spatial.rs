//! The kd-tree over points: radius and k-nearest queries in a deterministic order.
//!
//! [`PointIndex`] wraps kiddo's [`ImmutableKdTree`] (balanced, built once) over a
//! slice of local-space points and answers with the points' indices *in that
//! slice*. Points with a non-finite coordinate (NaN or ±inf) are never inserted:
//! a NaN compares false with everything and would corrupt the tree's splits.
//! They are counted ([`PointIndex::n_non_finite`]) and no query ever returns them.
//!
//! Distances are squared Euclidean, in f32, as kiddo's [`SquaredEuclidean`];
//! radii are passed squared (`radius_sq`), as kiddo does.

// `!(x > y)` comparisons are deliberate: they also reject NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use glam::Vec3;
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::SquaredEuclidean;
use std::num::NonZeroUsize;

/// Leaf bucket size of the tree (kiddo's default).
const BUCKET: usize = 32;

/// A kd-tree over a slice of points, answering with indices into that slice.
pub struct PointIndex {
    /// `None` when no finite point was given (kiddo needs at least one item).
    tree: Option<ImmutableKdTree<f32, u32, 3, BUCKET>>,
    /// Index in the caller's slice of each tree item.
    source_index: Vec<u32>,
    n_non_finite: usize,
}

impl PointIndex {
    /// Builds the tree over the finite points of `points`.
    ///
    /// # Panics
    /// If `points` has more than `u32::MAX` entries.
    pub fn new(points: &[Vec3]) -> Self {
        assert!(
            points.len() <= u32::MAX as usize,
            "PointIndex holds at most u32::MAX points"
        );
        let mut coords = Vec::with_capacity(points.len());
        let mut source_index = Vec::with_capacity(points.len());
        for (i, p) in points.iter().enumerate() {
            if p.is_finite() {
                coords.push(p.to_array());
                source_index.push(i as u32);
            }
        }
        let n_non_finite = points.len() - coords.len();
        let tree = (!coords.is_empty()).then(|| ImmutableKdTree::new_from_slice(&coords));
        Self {
            tree,
            source_index,
            n_non_finite,
        }
    }

    /// Number of points in the tree (the finite ones).
    pub fn len(&self) -> usize {
        self.source_index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.source_index.is_empty()
    }

    /// Number of points left out because a coordinate was NaN or infinite.
    pub fn n_non_finite(&self) -> usize {
        self.n_non_finite
    }

    /// Appends to `out` every point with squared distance to `query` at most
    /// `radius_sq`, as (index, distance²), in the tree's traversal order.
    ///
    /// The order depends only on the tree and the query (it is not
    /// thread-dependent), so it is deterministic; it is not sorted. A
    /// non-finite `query` finds nothing.
    pub fn within_unsorted_into(&self, query: Vec3, radius_sq: f32, out: &mut Vec<(u32, f32)>) {
        let Some(tree) = &self.tree else { return };
        if !query.is_finite() || !(radius_sq >= 0.0) {
            return;
        }
        let found = tree.within_unsorted::<SquaredEuclidean>(&query.to_array(), radius_sq);
        out.extend(
            found
                .into_iter()
                .map(|nn| (self.source_index[nn.item as usize], nn.distance)),
        );
    }

    /// Every point with squared distance to `query` at most `radius_sq`, as
    /// (index, distance²), sorted by (distance², index).
    pub fn within(&self, query: Vec3, radius_sq: f32) -> Vec<(u32, f32)> {
        let mut out = Vec::new();
        self.within_unsorted_into(query, radius_sq, &mut out);
        sort_by_distance(&mut out);
        out
    }

    /// The `n` points nearest to `query` (fewer if the tree holds fewer), as
    /// (index, distance²), sorted by (distance², index). Among points tied at
    /// the n-th distance, which ones are returned is up to the tree (but
    /// deterministic).
    pub fn nearest_n(&self, query: Vec3, n: usize) -> Vec<(u32, f32)> {
        let (Some(tree), Some(n)) = (&self.tree, NonZeroUsize::new(n)) else {
            return Vec::new();
        };
        if !query.is_finite() {
            return Vec::new();
        }
        let mut out: Vec<(u32, f32)> = tree
            .nearest_n::<SquaredEuclidean>(&query.to_array(), n)
            .into_iter()
            .map(|nn| (self.source_index[nn.item as usize], nn.distance))
            .collect();
        sort_by_distance(&mut out);
        out
    }
}


/// Rows of points in a uniform grid of cubic cells over their bounds, sorted
/// by cell (x fastest) and, within a cell, by row (so a row of cells along x
/// is one range of rows): the layout the transfer's k-NN and the bundle
/// spacing's search scan.
pub struct CellLayout {
    /// The low corner of the bounds (zero without rows).
    pub origin: Vec3,
    /// Cell size and its inverse.
    pub size: f64,
    pub inv: f32,
    pub dims: [usize; 3],
    /// Per cell, where its rows start in `rows`; one past the end last.
    pub start: Vec<u32>,
    /// The rows, in cell order.
    pub rows: Vec<u32>,
}

impl CellLayout {
    /// Over `rows` (finite points) of `p`: cells of `first_size(extent)`,
    /// grown by a quarter at a time until there are at most `max_cells`.
    pub fn new(p: &[Vec3], rows: &[u32], first_size: impl FnOnce(Vec3) -> f64, max_cells: f64) -> CellLayout {
        use rayon::prelude::*;
        let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        for &r in rows {
            lo = lo.min(p[r as usize]);
            hi = hi.max(p[r as usize]);
        }
        if rows.is_empty() {
            (lo, hi) = (Vec3::ZERO, Vec3::ZERO);
        }
        let ext = (hi - lo).max(Vec3::splat(f32::MIN_POSITIVE));
        let count = |s: f64| ext.to_array().map(|e| ((e as f64 / s).floor() as usize).saturating_add(1));
        let mut size = first_size(ext);
        while count(size).iter().map(|&d| d as f64).product::<f64>() > max_cells {
            size *= 1.25;
        }
        let dims = count(size);
        let inv = (1.0 / size) as f32;
        let n_cells = dims[0] * dims[1] * dims[2];
        let cell_of = |x: Vec3| {
            let c = ((x - lo) * inv).to_array();
            let at = |a: usize| (c[a].max(0.0) as usize).min(dims[a] - 1);
            (at(2) * dims[1] + at(1)) * dims[0] + at(0)
        };
        // (cell, row) pairs are distinct: any sort gives the same order.
        let mut keyed: Vec<(u32, u32)> = rows.par_iter().map(|&r| (cell_of(p[r as usize]) as u32, r)).collect();
        keyed.par_sort_unstable();
        let mut start = vec![0u32; n_cells + 1];
        for &(c, _) in &keyed {
            start[c as usize + 1] += 1;
        }
        for c in 0..n_cells {
            start[c + 1] += start[c];
        }
        CellLayout { origin: lo, size, inv, dims, start, rows: keyed.into_iter().map(|(_, r)| r).collect() }
    }
}
/// Sorts (index, distance²) pairs by (distance², index).
pub fn sort_by_distance(found: &mut [(u32, f32)]) {
    found.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
}

/// Squared distance computed as kiddo does (f32, axes in order).
#[inline]
pub fn distance_sq(a: Vec3, b: Vec3) -> f32 {
    let d = a - b;
    d.x * d.x + d.y * d.y + d.z * d.z
}

/// Indices of `p` sorted along a Z-order (Morton) curve over their bounding
/// box, ties by index; non-finite points last.
pub fn morton_order(p: &[Vec3]) -> Vec<u32> {
    use rayon::prelude::*;
    let (lo, hi) = p
        .iter()
        .filter(|p| p.is_finite())
        .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), &p| (lo.min(p), hi.max(p)));
    const BITS: u32 = 21;
    let scale = ((1u32 << BITS) - 1) as f32 / (hi - lo).max_element().max(f32::MIN_POSITIVE);
    /// Spreads the low 21 bits of `x` to every third bit.
    fn spread(x: u64) -> u64 {
        let mut x = x & 0x1f_ffff;
        x = (x | x << 32) & 0x1f_0000_0000_ffff;
        x = (x | x << 16) & 0x1f_0000_ff00_00ff;
        x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
        x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
        (x | x << 2) & 0x1249_2492_4924_9249
    }
    let mut keyed: Vec<(u64, u32)> = p
        .par_iter()
        .enumerate()
        .map(|(i, &q)| {
            if !q.is_finite() {
                return (u64::MAX, i as u32);
            }
            let c = ((q - lo) * scale).as_uvec3();
            let code = spread(c.x as u64) | spread(c.y as u64) << 1 | spread(c.z as u64) << 2;
            (code, i as u32)
        })
        .collect();
    keyed.par_sort_unstable();
    keyed.into_iter().map(|(_, i)| i).collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A seeded test cloud in [-1, 1)³ (`crate::rng`).
    pub(crate) fn random_points(n: usize, seed: u64) -> Vec<Vec3> {
        let mut rng = crate::rng::SplitMix64::new(seed);
        let mut next = || rng.next_f32() * 2.0 - 1.0;
        (0..n).map(|_| Vec3::new(next(), next(), next())).collect()
    }

    #[test]
    fn cell_layout_sorts_rows_by_cell_then_row() {
        let p = random_points(3000, 11);
        let rows: Vec<u32> = (0..p.len() as u32).step_by(2).collect();
        for (first, max_cells) in [(0.05, 1e9), (0.05, 600.0), (10.0, 1e9)] {
            let c = CellLayout::new(&p, &rows, |_| first, max_cells);
            let n_cells = c.dims.iter().product::<usize>();
            assert!(n_cells as f64 <= max_cells && c.start.len() == n_cells + 1 && c.start[n_cells] as usize == rows.len());
            let mut sorted = c.rows.clone();
            sorted.sort_unstable();
            assert_eq!(sorted, rows, "every row once");
            for cell in 0..n_cells {
                let here = &c.rows[c.start[cell] as usize..c.start[cell + 1] as usize];
                assert!(here.windows(2).all(|w| w[0] < w[1]), "rows ascend within a cell");
                let coords = [cell % c.dims[0], cell / c.dims[0] % c.dims[1], cell / (c.dims[0] * c.dims[1])];
                for &r in here {
                    let q = ((p[r as usize] - c.origin) * c.inv).to_array();
                    for a in 0..3 {
                        assert_eq!((q[a].max(0.0) as usize).min(c.dims[a] - 1), coords[a], "row {r} in its cell");
                    }
                }
            }
        }
        let empty = CellLayout::new(&p, &[], |_| 1.0, 8.0);
        assert!(empty.rows.is_empty() && empty.origin == Vec3::ZERO);
    }

    fn linear_within(points: &[Vec3], q: Vec3, radius_sq: f32) -> Vec<(u32, f32)> {
        let mut out: Vec<(u32, f32)> = points
            .iter()
            .enumerate()
            .filter(|(_, p)| p.is_finite())
            .map(|(i, &p)| (i as u32, distance_sq(p, q)))
            .filter(|&(_, d)| d <= radius_sq)
            .collect();
        sort_by_distance(&mut out);
        out
    }

    #[test]
    fn within_matches_linear_search() {
        let points = random_points(400, 7);
        let index = PointIndex::new(&points);
        assert_eq!(index.len(), 400);
        for (k, q) in random_points(50, 99).into_iter().enumerate() {
            let radius_sq = 0.02 + 0.3 * (k as f32 / 50.0);
            let got = index.within(q, radius_sq);
            let want = linear_within(&points, q, radius_sq);
            assert_eq!(got, want, "query {k} at {q}");
        }
    }

    #[test]
    fn nearest_n_matches_linear_search() {
        let points = random_points(300, 3);
        let index = PointIndex::new(&points);
        for q in random_points(30, 11) {
            for n in [1, 5, 40] {
                let got = index.nearest_n(q, n);
                let mut all = linear_within(&points, q, f32::INFINITY);
                all.truncate(n);
                assert_eq!(got, all, "n = {n} at {q}");
            }
        }
        assert_eq!(index.nearest_n(Vec3::ZERO, 1000).len(), 300);
    }

    #[test]
    fn non_finite_points_are_never_inserted() {
        let mut points = random_points(200, 5);
        points[3] = Vec3::new(f32::NAN, 0.0, 0.0);
        points[50] = Vec3::new(0.0, f32::INFINITY, 0.0);
        points[199] = Vec3::splat(f32::NEG_INFINITY);
        let index = PointIndex::new(&points);
        assert_eq!(index.len(), 197);
        assert_eq!(index.n_non_finite(), 3);
        let everything = index.within(Vec3::ZERO, f32::INFINITY);
        assert_eq!(everything.len(), 197);
        assert!(everything
            .iter()
            .all(|&(i, d)| i != 3 && i != 50 && i != 199 && d.is_finite()));
        assert_eq!(
            everything,
            linear_within(&points, Vec3::ZERO, f32::INFINITY)
        );
        // A non-finite query finds nothing rather than garbage.
        assert!(index.within(Vec3::NAN, 1.0).is_empty());
    }

    #[test]
    fn empty_and_all_non_finite() {
        let index = PointIndex::new(&[]);
        assert!(index.is_empty());
        assert!(index.within(Vec3::ZERO, 1.0).is_empty());
        assert!(index.nearest_n(Vec3::ZERO, 3).is_empty());
        let index = PointIndex::new(&[Vec3::NAN, Vec3::INFINITY]);
        assert_eq!((index.len(), index.n_non_finite()), (0, 2));
        assert!(index.within(Vec3::ZERO, f32::INFINITY).is_empty());
    }

    #[test]
    fn many_coincident_points() {
        // More coincident points than a leaf bucket holds.
        let mut points = vec![Vec3::new(0.5, 0.5, 0.5); 1000];
        points.extend(random_points(100, 1));
        let index = PointIndex::new(&points);
        let found = index.within(Vec3::new(0.5, 0.5, 0.5), 0.0);
        assert!(found.len() >= 1000);
        assert!(found[..1000]
            .iter()
            .enumerate()
            .all(|(k, &(i, d))| i == k as u32 && d == 0.0));
    }
}
