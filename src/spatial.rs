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

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A seeded test cloud in [-1, 1)³ (`crate::rng`).
    pub(crate) fn random_points(n: usize, seed: u64) -> Vec<Vec3> {
        let mut rng = crate::rng::SplitMix64::new(seed);
        let mut next = || rng.next_f32() * 2.0 - 1.0;
        (0..n).map(|_| Vec3::new(next(), next(), next())).collect()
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
