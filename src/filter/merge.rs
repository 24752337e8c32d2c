//! The greedy merges: the evaluation subset of the field and the thinning.
//!
//! Both walk points in a fixed order and keep a point unless an earlier
//! survivor is closer than a spacing (poster: "consider a fraction of
//! points"; `FilterParams::eval_spacing`, `FilterParams::thin_spacing`). The
//! decision is sequential by nature; everything around it is not:
//! [`greedy_cover_with`] decides the survivors, stopping at the first one
//! in reach, and [`greedy_merge_with`] then finds each merged point's
//! nearest survivor in parallel. The survivors live in cells of the
//! spacing's side: [`DenseCells`] (a grid over the bounds) or
//! [`SortedCells`] (the points' own cells, sorted) when the dense grid
//! would be too large.

use super::grid;
use glam::Vec3;
use rayon::prelude::*;
#[cfg(test)]
use std::collections::HashMap;
#[cfg(test)]
use std::hash::{BuildHasherDefault, Hasher};

/// Greedy merge in the order of `order` (compact indices): each point joins
/// the nearest survivor closer than `spacing` (ties: the lower index), or
/// becomes a survivor. Returns each listed point's survivor.
///
/// In two steps with the same result: [`greedy_cover_with`] decides, in
/// order and sequentially (each decision depends on the ones before it),
/// which points survive, stopping at the first survivor closer than the
/// spacing; then every merged point finds, in parallel, its nearest survivor
/// among those before it in the order — the candidates it had when its turn
/// came.
///
/// The survivors are kept in cells of side `spacing`, so a point's
/// candidates are in the 27 cells around its own. The cells are a dense
/// grid over the points' bounds ([`DenseCells`]) when that holds at most a
/// few cells per point, else the points' own cells, sorted, with each one's
/// neighbours found once before the loop ([`SortedCells`]). The survivors'
/// positions are stored in the cells' lists. The one-pass loop over hashed
/// cells (`greedy_merge_in_one_pass`, the reference) gives the same result
/// (tested).
pub(super) fn greedy_merge(xs: &[Vec3], order: &[u32], spacing: f64) -> Vec<u32> {
    let keys = merge_keys(xs, order, spacing);
    match DenseCells::new(&keys) {
        Some(cells) => greedy_merge_with(xs, order, &keys, spacing, cells),
        None => greedy_merge_with(xs, order, &keys, spacing, SortedCells::new(&keys)),
    }
}

/// The points the field is evaluated at: a greedy subset of `points` at
/// least `spacing` apart, in their order (see `FilterParams::eval_spacing`).
pub(super) fn evaluation_subset(xs: &[Vec3], points: &[u32], spacing: f64) -> Vec<u32> {
    points
        .iter()
        .zip(greedy_cover(xs, points, spacing))
        .filter_map(|(&c, survives)| survives.then_some(c))
        .collect()
}

/// The survivors of [`greedy_merge`] only: per listed point, whether it
/// survives.
fn greedy_cover(xs: &[Vec3], order: &[u32], spacing: f64) -> Vec<bool> {
    let keys = merge_keys(xs, order, spacing);
    match DenseCells::new(&keys) {
        Some(mut cells) => greedy_cover_with(xs, order, &keys, spacing, &mut cells),
        None => greedy_cover_with(xs, order, &keys, spacing, &mut SortedCells::new(&keys)),
    }
}

/// The merge cell of each listed point.
fn merge_keys(xs: &[Vec3], order: &[u32], spacing: f64) -> Vec<[i64; 3]> {
    let inv_cell = 1.0 / spacing;
    order.par_iter().map(|&c| merge_cell(xs[c as usize], inv_cell)).collect()
}

/// The cell of side `1 / inv_cell` that holds `x`.
#[inline]
fn merge_cell(x: Vec3, inv_cell: f64) -> [i64; 3] {
    let c = x.as_dvec3() * inv_cell;
    [grid::floor_i64(c.x), grid::floor_i64(c.y), grid::floor_i64(c.z)]
}

/// A survivor of a greedy merge, as its cell lists it.
#[derive(Clone, Copy)]
struct Survivor {
    x: Vec3,
    /// Compact index.
    c: u32,
    /// Position in the merge's order.
    at: u32,
}

/// Survivors by cell, for [`greedy_merge`].
trait MergeCells: Sync {
    /// Adds survivor `s`, in cell `key`. Survivors are added in the order of
    /// the merge.
    fn insert(&mut self, key: [i64; 3], s: Survivor);
    /// Calls `f` with the survivors of the 27 cells around `key`, the cell of
    /// the point at position `at` of the order, its own cell first and then
    /// in any order, until `f` returns true; whether it did.
    fn find(&self, at: usize, key: [i64; 3], f: impl FnMut(&Survivor) -> bool) -> bool;
}

/// Step one of [`greedy_merge`]: per listed point, whether it survives (no
/// survivor before it in the order closer than `spacing`). Leaves the
/// survivors in `cells`.
fn greedy_cover_with(xs: &[Vec3], order: &[u32], keys: &[[i64; 3]], spacing: f64, cells: &mut impl MergeCells) -> Vec<bool> {
    let spacing_sq = spacing * spacing;
    let mut survives = Vec::with_capacity(order.len());
    for (at, (&c, &key)) in order.iter().zip(keys).enumerate() {
        let x = xs[c as usize].as_dvec3();
        let covered = cells.find(at, key, |s| (s.x.as_dvec3() - x).length_squared() < spacing_sq);
        if !covered {
            cells.insert(key, Survivor { x: xs[c as usize], c, at: at as u32 });
        }
        survives.push(!covered);
    }
    survives
}

/// Both steps of [`greedy_merge`] with the given (empty) cells.
fn greedy_merge_with(xs: &[Vec3], order: &[u32], keys: &[[i64; 3]], spacing: f64, mut cells: impl MergeCells) -> Vec<u32> {
    let survives = greedy_cover_with(xs, order, keys, spacing, &mut cells);
    let spacing_sq = spacing * spacing;
    let cells = &cells;
    (0..order.len())
        .into_par_iter()
        .map(|at| {
            let c = order[at];
            if survives[at] {
                return c;
            }
            let x = xs[c as usize].as_dvec3();
            let mut best: Option<(f64, u32)> = None;
            cells.find(at, keys[at], |s| {
                if (s.at as usize) < at {
                    let d_sq = (s.x.as_dvec3() - x).length_squared();
                    if d_sq < spacing_sq && best.is_none_or(|b| (d_sq, s.c) < b) {
                        best = Some((d_sq, s.c));
                    }
                }
                false
            });
            best.expect("a merged point has a survivor before it within the spacing").1
        })
        .collect()
}

/// The reference for [`greedy_merge`]: one sequential pass, each point
/// finding its nearest survivor among hashed cells looked up 27 times.
#[cfg(test)]
fn greedy_merge_in_one_pass(xs: &[Vec3], order: &[u32], spacing: f64) -> Vec<u32> {
    let inv_cell = 1.0 / spacing;
    let spacing_sq = spacing * spacing;
    let mut cells: HashMap<[i64; 3], Vec<u32>, BuildHasherDefault<CellHasher>> = HashMap::default();
    let mut survivor = Vec::with_capacity(order.len());
    for &c in order {
        let key = merge_cell(xs[c as usize], inv_cell);
        let x = xs[c as usize].as_dvec3();
        let mut best: Option<(f64, u32)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let near = [key[0].saturating_add(dx), key[1].saturating_add(dy), key[2].saturating_add(dz)];
                    for &s in cells.get(&near).into_iter().flatten() {
                        let d_sq = (xs[s as usize].as_dvec3() - x).length_squared();
                        if d_sq < spacing_sq && best.is_none_or(|b| (d_sq, s) < b) {
                            best = Some((d_sq, s));
                        }
                    }
                }
            }
        }
        match best {
            Some((_, s)) => survivor.push(s),
            None => {
                cells.entry(key).or_default().push(c);
                survivor.push(c);
            }
        }
    }
    survivor
}

/// Cells' lists of survivors: per cell the head of a list, per survivor (in
/// the order inserted) the next of its cell.
struct SurvivorLists {
    head: Vec<u32>,
    next: Vec<(u32, Survivor)>,
}

impl SurvivorLists {
    fn new(n_cells: usize) -> Self {
        SurvivorLists { head: vec![u32::MAX; n_cells], next: Vec::new() }
    }

    #[inline]
    fn insert(&mut self, cell: usize, s: Survivor) {
        self.next.push((self.head[cell], s));
        self.head[cell] = (self.next.len() - 1) as u32;
    }

    /// [`MergeCells::find`] over the list of one cell.
    #[inline]
    fn find(&self, cell: usize, f: &mut impl FnMut(&Survivor) -> bool) -> bool {
        let mut i = self.head[cell];
        while i != u32::MAX {
            let (next, ref s) = self.next[i as usize];
            if f(s) {
                return true;
            }
            i = next;
        }
        false
    }
}

/// A dense grid of cells over the listed points' bounds, one border cell all
/// round (so the 27 cells around any listed point are in it).
struct DenseCells {
    lo: [i64; 3],
    /// Index strides of x and y (z is 1).
    stride: [usize; 2],
    lists: SurvivorLists,
}

impl DenseCells {
    /// `None` when the grid would hold more than 4 cells per point (and
    /// 2¹⁶ besides): a far outlier or a spacing tiny against the bounds.
    fn new(keys: &[[i64; 3]]) -> Option<DenseCells> {
        let limit = 4 * keys.len() + (1 << 16);
        let mut lo = [0i64; 3];
        let mut hi = [0i64; 3];
        if let Some(first) = keys.first() {
            (lo, hi) = (*first, *first);
        }
        for k in keys {
            for a in 0..3 {
                lo[a] = lo[a].min(k[a]);
                hi[a] = hi[a].max(k[a]);
            }
        }
        let mut n = 1usize;
        let mut dims = [0usize; 3];
        for a in 0..3 {
            let d = usize::try_from(hi[a].checked_sub(lo[a])?.checked_add(3)?).ok()?;
            dims[a] = d;
            n = n.checked_mul(d).filter(|&n| n <= limit)?;
        }
        Some(DenseCells {
            lo: [lo[0] - 1, lo[1] - 1, lo[2] - 1],
            stride: [dims[1] * dims[2], dims[2]],
            lists: SurvivorLists::new(n),
        })
    }

    #[inline]
    fn index(&self, key: [i64; 3]) -> usize {
        (key[0] - self.lo[0]) as usize * self.stride[0] + (key[1] - self.lo[1]) as usize * self.stride[1] + (key[2] - self.lo[2]) as usize
    }
}

impl MergeCells for DenseCells {
    fn insert(&mut self, key: [i64; 3], s: Survivor) {
        let i = self.index(key);
        self.lists.insert(i, s);
    }
    #[inline]
    fn find(&self, _at: usize, key: [i64; 3], mut f: impl FnMut(&Survivor) -> bool) -> bool {
        let centre = self.index(key);
        if self.lists.find(centre, &mut f) {
            return true;
        }
        let [sx, sy] = self.stride;
        for base in [centre - sx, centre, centre + sx] {
            for row in [base - sy, base, base + sy] {
                for cell in row - 1..=row + 1 {
                    if cell != centre && self.lists.find(cell, &mut f) {
                        return true;
                    }
                }
            }
        }
        false
    }
}

/// The listed points' cells, sorted (x, then y, then z). A cell's 27
/// neighbours lie in 9 rows of constant (x, y), each a run of at most 3
/// consecutive cells: `rows` holds, per cell and row, where that run starts
/// (low 30 bits) and its length (high 2).
struct SortedCells {
    rows: Vec<[u32; 9]>,
    /// Per listed point (in `order`), its cell.
    slot: Vec<u32>,
    lists: SurvivorLists,
}

impl SortedCells {
    fn new(point_keys: &[[i64; 3]]) -> SortedCells {
        assert!(point_keys.len() < 1 << 30, "cells are indexed in 30 bits");
        let sorted = key_order(point_keys);
        let mut keys: Vec<[i64; 3]> = Vec::new();
        let mut slot = vec![0u32; point_keys.len()];
        for i in sorted {
            let k = point_keys[i as usize];
            if keys.last() != Some(&k) {
                keys.push(k);
            }
            slot[i as usize] = (keys.len() - 1) as u32;
        }
        // Per row offset, a merge of the sorted cells against themselves
        // shifted by it (a shift keeps the order), in blocks of cells in
        // parallel (each block's merge starts from a binary search).
        let mut rows = vec![[0u32; 9]; keys.len()];
        const BLOCK: usize = 4096;
        rows.par_chunks_mut(BLOCK).zip(keys.par_chunks(BLOCK)).for_each(|(rows, block)| {
            for (r, (dx, dy)) in (-1..=1i64).flat_map(|dx| (-1..=1i64).map(move |dy| (dx, dy))).enumerate() {
                let row_start = |k: &[i64; 3]| [k[0].saturating_add(dx), k[1].saturating_add(dy), k[2].saturating_sub(1)];
                let mut j = keys.partition_point(|c| *c < row_start(&block[0]));
                for (row, k) in rows.iter_mut().zip(block) {
                    let first = row_start(k);
                    while j < keys.len() && keys[j] < first {
                        j += 1;
                    }
                    let last = [first[0], first[1], k[2].saturating_add(1)];
                    let mut e = j;
                    while e < keys.len() && keys[e] <= last {
                        e += 1;
                    }
                    row[r] = j as u32 | ((e - j) as u32) << 30;
                }
            }
        });
        let n = keys.len();
        SortedCells { rows, slot, lists: SurvivorLists::new(n) }
    }
}

/// The indices of `keys` in the order of their keys (equal keys in any
/// order): sorted by one u64 when each axis spans fewer than 2²¹ cells (the
/// same order), else by the keys themselves.
fn key_order(keys: &[[i64; 3]]) -> Vec<u32> {
    const BITS: u32 = 21;
    let bounds = keys.par_iter().fold(
        || ([i64::MAX; 3], [i64::MIN; 3]),
        |(lo, hi), k| (std::array::from_fn(|a| lo[a].min(k[a])), std::array::from_fn(|a| hi[a].max(k[a]))),
    );
    let (lo, hi) = bounds.reduce(
        || ([i64::MAX; 3], [i64::MIN; 3]),
        |(lo, hi), (l, h)| (std::array::from_fn(|a| lo[a].min(l[a])), std::array::from_fn(|a| hi[a].max(h[a]))),
    );
    let fits = (0..3).all(|a| hi[a].checked_sub(lo[a]).is_some_and(|span| span < 1 << BITS));
    if keys.is_empty() || !fits {
        let mut sorted: Vec<([i64; 3], u32)> = keys.iter().zip(0u32..).map(|(&k, i)| (k, i)).collect();
        sorted.par_sort_unstable();
        return sorted.into_iter().map(|(_, i)| i).collect();
    }
    let mut sorted: Vec<(u64, u32)> = keys
        .par_iter()
        .zip(0..keys.len() as u32)
        .map(|(k, i)| {
            let at = |a: usize| (k[a] - lo[a]) as u64;
            ((at(0) << (2 * BITS)) | (at(1) << BITS) | at(2), i)
        })
        .collect();
    sorted.par_sort_unstable();
    sorted.into_iter().map(|(_, i)| i).collect()
}

impl MergeCells for SortedCells {
    fn insert(&mut self, _key: [i64; 3], s: Survivor) {
        let i = self.slot[s.at as usize] as usize;
        self.lists.insert(i, s);
    }
    #[inline]
    fn find(&self, at: usize, _key: [i64; 3], mut f: impl FnMut(&Survivor) -> bool) -> bool {
        let cell = self.slot[at] as usize;
        if self.lists.find(cell, &mut f) {
            return true;
        }
        for &row in &self.rows[cell] {
            let start = (row & (u32::MAX >> 2)) as usize;
            for other in start..start + (row >> 30) as usize {
                if other != cell && self.lists.find(other, &mut f) {
                    return true;
                }
            }
        }
        false
    }
}

/// A fast hasher for integer grid cells (multiply-rotate; no DoS concern here).
#[cfg(test)]
#[derive(Default)]
struct CellHasher(u64);

#[cfg(test)]
impl Hasher for CellHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }
    fn write_usize(&mut self, i: usize) {
        self.write_u64(i as u64);
    }
    fn write_i64(&mut self, i: i64) {
        self.write_u64(i as u64);
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(21) ^ i).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::synthetic::Rng;
    use crate::filter::testing::ball;
    use crate::spatial::distance_sq;

    #[test]
    fn greedy_merge_in_two_steps_is_the_one_pass_merge() {
        // Points along random strands (the bake's order), some in one far
        // corner, in a random order too; every survivor must be the one the
        // hashed cells give, and a survivor stands for itself.
        let mut rng = Rng::new(17);
        let mut xs = ball(4000, 1.0, 5);
        for _ in 0..40 {
            let mut x = rng.in_ball();
            let step = rng.in_ball() * 0.02;
            for _ in 0..50 {
                xs.push(x);
                x += step;
            }
        }
        xs.extend(ball(200, 0.05, 6).into_iter().map(|p| p + Vec3::splat(0.9)));
        let inorder: Vec<u32> = (0..xs.len() as u32).collect();
        let mut shuffled = inorder.clone();
        for i in (1..shuffled.len()).rev() {
            shuffled.swap(i, ((rng.next_f32() * (i + 1) as f32) as usize).min(i));
        }
        for order in [&inorder, &shuffled] {
            for spacing in [0.01, 0.05, 0.2, 3.0] {
                let inv = 1.0 / spacing;
                let keys: Vec<[i64; 3]> = order.iter().map(|&c| merge_cell(xs[c as usize], inv)).collect();
                let a = greedy_merge_with(&xs, order, &keys, spacing, SortedCells::new(&keys));
                match DenseCells::new(&keys) {
                    Some(dense) => assert_eq!(a, greedy_merge_with(&xs, order, &keys, spacing, dense), "spacing {spacing}"),
                    None => assert!(spacing <= 0.05, "a dense grid of cells {spacing} wide"),
                }
                let b = greedy_merge_in_one_pass(&xs, order, spacing);
                assert_eq!(a, b, "spacing {spacing}");
                let cover = greedy_cover(&xs, order, spacing);
                assert!(cover.iter().zip(order.iter().zip(&a)).all(|(&k, (c, s))| k == (c == s)), "spacing {spacing}");
                assert_eq!(a, greedy_merge(&xs, order, spacing));
                let survivors: Vec<u32> = order.iter().zip(&a).filter(|(c, s)| c == s).map(|(c, _)| *c).collect();
                assert!(survivors.len() < order.len() && (survivors.len() > 1) == (spacing < 1.0), "spacing {spacing}");
                for (&c, &s) in order.iter().zip(&a) {
                    assert!(s == c || distance_sq(xs[c as usize], xs[s as usize]) < (spacing * spacing) as f32 * 1.0001);
                }
            }
        }
        // Cells far apart (too many for a dense grid), and cells at the ends
        // of the i64 range.
        let far = vec![Vec3::ZERO, Vec3::splat(1e-3), Vec3::new(1.0, 0.0, 0.0)];
        let keys: Vec<[i64; 3]> = far.iter().map(|&x| merge_cell(x, 1e6)).collect();
        assert!(DenseCells::new(&keys).is_none());
        assert_eq!(greedy_merge(&far, &[0, 1, 2], 1e-6), vec![0, 1, 2]);
        assert_eq!(greedy_merge(&far, &[0, 1, 2], 1e-30), vec![0, 1, 2]);
        assert_eq!(greedy_merge(&far, &[0, 1, 2], 2e-3), vec![0, 0, 2]);
    }
}
