//! A uniform cell grid over the filter's normalised positions.
//!
//! [`CellGrid`] sorts a set of points (compact indices into the filter's
//! position array, which fits in [−1, 1]³) into cubic cells of one side,
//! keeping only the non-empty cells. Cells are ordered by (x, y, z) cell
//! coordinate, so the cells of one (x, y) *column* with consecutive z are
//! consecutive, and so are their points: a ball query is one contiguous run of
//! points per column it crosses ([`CellGrid::ball_runs`]). Within a cell,
//! points keep ascending index order. Every order here depends on the
//! positions and the cell side only, never on threads.

use glam::{DVec3, Vec3};
use rayon::prelude::*;
use std::ops::Range;

/// At most this many (x, y) columns (dense column table, 4 bytes each): a
/// smaller cell side is raised to fit. Only speed depends on the side.
const MAX_COLUMNS: f64 = (1u64 << 22) as f64;

/// Half-width of the normalised frame (positions lie in [−1, 1]³), with a
/// margin for f32 rounding at the edges.
const FRAME: f64 = 1.0 + 1e-6;

pub(crate) struct CellGrid {
    /// Cell side, normalised units.
    side: f64,
    inv_side: f64,
    /// Cells per axis (the same on all three).
    n_axis: i64,
    /// Cells of column `x · n_axis + y` are `column_start[col]..column_start[col + 1]`.
    column_start: Vec<u32>,
    /// z coordinate of each cell (ascending within a column).
    cell_z: Vec<u32>,
    /// (x, y) column of each cell.
    cell_column: Vec<u32>,
    /// Points of cell `c` are `items[cell_start[c]..cell_start[c + 1]]`.
    cell_start: Vec<u32>,
    /// Compact indices, cell by cell, ascending within a cell.
    pub items: Vec<u32>,
    /// Positions of `items`, in the same order.
    pub pos: Vec<Vec3>,
}

impl CellGrid {
    /// Sorts `points` (compact indices into `xs`, whose entries are finite and
    /// in [−1, 1]³) into cells of side at least `side` (normalised units).
    pub(crate) fn new(xs: &[Vec3], points: &[u32], side: f64) -> Self {
        let side = side.max(2.0 * FRAME / MAX_COLUMNS.sqrt()).min(4.0 * FRAME);
        let inv_side = 1.0 / side;
        let n_axis = (2.0 * FRAME * inv_side).ceil() as i64 + 1;
        // Counting sort by (x, y) column (stable: ascending index within a
        // column), then each column sorted by (z, index).
        let coords: Vec<(u32, u32)> = points
            .par_iter()
            .map(|&i| {
                let [x, y, z] = cell_coords(xs[i as usize], inv_side, n_axis);
                ((x * n_axis + y) as u32, z as u32)
            })
            .collect();
        let n_columns = (n_axis * n_axis) as usize;
        let mut point_start = vec![0u32; n_columns + 1];
        for &(col, _) in &coords {
            point_start[col as usize + 1] += 1;
        }
        for c in 0..n_columns {
            point_start[c + 1] += point_start[c];
        }
        let mut keyed = vec![(0u32, 0u32); points.len()];
        {
            let mut next = point_start.clone();
            for (&(col, z), &i) in coords.iter().zip(points) {
                let slot = &mut next[col as usize];
                keyed[*slot as usize] = (z, i);
                *slot += 1;
            }
        }
        drop(coords);
        let busy: Vec<usize> = (0..n_columns)
            .filter(|&c| point_start[c + 1] - point_start[c] > 1)
            .collect();
        {
            // Disjoint column slices, sorted in parallel.
            let mut slices: Vec<&mut [(u32, u32)]> = Vec::with_capacity(busy.len());
            let mut rest: &mut [(u32, u32)] = &mut keyed;
            let mut offset = 0usize;
            for &c in &busy {
                let (a, b) = (point_start[c] as usize, point_start[c + 1] as usize);
                let (_, tail) = rest.split_at_mut(a - offset);
                let (column, tail) = tail.split_at_mut(b - a);
                slices.push(column);
                rest = tail;
                offset = b;
            }
            slices.par_iter_mut().for_each(|column| column.sort_unstable());
        }
        let mut column_start = vec![0u32; n_columns + 1];
        let mut cell_z = Vec::new();
        let mut cell_column = Vec::new();
        let mut cell_start = Vec::new();
        for col in 0..n_columns {
            let (a, b) = (point_start[col] as usize, point_start[col + 1] as usize);
            let mut last = u32::MAX;
            for (k, &(z, _)) in keyed[a..b].iter().enumerate() {
                if z != last {
                    column_start[col + 1] += 1;
                    cell_z.push(z);
                    cell_column.push(col as u32);
                    cell_start.push((a + k) as u32);
                    last = z;
                }
            }
            column_start[col + 1] += column_start[col];
        }
        cell_start.push(keyed.len() as u32);
        let items: Vec<u32> = keyed.iter().map(|&(_, i)| i).collect();
        let pos = items.iter().map(|&i| xs[i as usize]).collect();
        Self {
            side,
            inv_side,
            n_axis,
            column_start,
            cell_z,
            cell_column,
            cell_start,
            items,
            pos,
        }
    }

    /// Item range of cell `c`.
    pub(crate) fn cell_items(&self, c: usize) -> Range<usize> {
        self.cell_start[c] as usize..self.cell_start[c + 1] as usize
    }

    /// Cell holding item `item` (an index into `items`).
    pub(crate) fn cell_of_item(&self, item: usize) -> usize {
        self.cell_start.partition_point(|&s| s as usize <= item) - 1
    }

    /// Cell coordinates of cell `c`.
    pub(crate) fn cell_coords_of(&self, c: usize) -> [i64; 3] {
        let col = self.cell_column[c] as i64;
        [col / self.n_axis, col % self.n_axis, self.cell_z[c] as i64]
    }

    /// Cells of column (x, y) with z in `z_lo..=z_hi` (clamped to the grid).
    #[inline(always)]
    fn column_cells(&self, x: i64, y: i64, z_lo: i64, z_hi: i64) -> Range<usize> {
        if x < 0 || y < 0 || x >= self.n_axis || y >= self.n_axis || z_hi < z_lo {
            return 0..0;
        }
        let col = (x * self.n_axis + y) as usize;
        let (a, b) = (self.column_start[col] as usize, self.column_start[col + 1] as usize);
        if a == b {
            return 0..0;
        }
        let zs = &self.cell_z[a..b];
        let lo = a + zs.partition_point(|&z| (z as i64) < z_lo);
        let hi = a + zs.partition_point(|&z| (z as i64) <= z_hi);
        lo..hi
    }

    /// Calls `f` with each cell whose coordinates are within `reach` cells of
    /// `centre` on every axis (the 27 cells around for `reach` = 1), in
    /// (x, y, z) order.
    pub(crate) fn for_each_neighbour_cell(&self, centre: [i64; 3], reach: i64, mut f: impl FnMut(usize)) {
        for x in centre[0] - reach..=centre[0] + reach {
            for y in centre[1] - reach..=centre[1] + reach {
                for c in self.column_cells(x, y, centre[2] - reach, centre[2] + reach) {
                    f(c);
                }
            }
        }
    }

    /// Calls `f` with runs of items (ranges into `items` / `pos`) that hold
    /// every point within `radius` of `x` (and some farther ones), one run per
    /// (x, y) column the ball crosses, in (x, y) order.
    #[inline(always)]
    pub(crate) fn ball_runs(&self, x: DVec3, radius: f64, mut f: impl FnMut(Range<usize>)) {
        let to_cell = |v: f64| floor_i64((v + FRAME) * self.inv_side);
        let (x_lo, x_hi) = (to_cell(x.x - radius).max(0), to_cell(x.x + radius).min(self.n_axis - 1));
        let (y_lo, y_hi) = (to_cell(x.y - radius).max(0), to_cell(x.y + radius).min(self.n_axis - 1));
        let radius_sq = radius * radius;
        for cx in x_lo..=x_hi {
            // Distance from x to the column's slab, per axis.
            let gap = |v: f64, c: i64| {
                let lo = c as f64 * self.side - FRAME;
                (lo - v).max(v - (lo + self.side)).max(0.0)
            };
            let gx = gap(x.x, cx);
            for cy in y_lo..=y_hi {
                let gy = gap(x.y, cy);
                let rest = radius_sq - gx * gx - gy * gy;
                if rest < 0.0 {
                    continue;
                }
                let dz = rest.sqrt();
                let cells = self.column_cells(cx, cy, to_cell(x.z - dz), to_cell(x.z + dz));
                if !cells.is_empty() {
                    f(self.cell_start[cells.start] as usize..self.cell_start[cells.end] as usize);
                }
            }
        }
    }

    /// [`CellGrid::ball_runs`] into `out` (cleared first).
    pub(crate) fn ball_runs_into(&self, x: DVec3, radius: f64, out: &mut Vec<Range<usize>>) {
        out.clear();
        self.ball_runs(x, radius, |run| out.push(run));
    }
}

fn cell_coords(x: Vec3, inv_side: f64, n_axis: i64) -> [i64; 3] {
    let c = (x.as_dvec3() + FRAME) * inv_side;
    let clamp = |v: f64| floor_i64(v).clamp(0, n_axis - 1);
    [clamp(c.x), clamp(c.y), clamp(c.z)]
}

/// `v.floor() as i64`, inline: the baseline x86-64 build has no rounding
/// instruction and calls the C library for `floor`, once per coordinate of
/// every point of every grid and merge.
#[inline(always)]
pub(crate) fn floor_i64(v: f64) -> i64 {
    let t = v as i64; // towards zero, saturating; 0 for NaN
    t.saturating_sub(((t as f64) > v) as i64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spatial::tests::random_points;

    #[test]
    fn floor_i64_is_floor() {
        let mut values = vec![0.0, -0.0, 0.5, -0.5, 1.0, -1.0, 2.5, -2.5, 1e-300, -1e-300, 1e18, -1e18, 9.3e18, -9.3e18, 1e30, -1e30];
        values.extend([f64::NAN, f64::INFINITY, f64::NEG_INFINITY, f64::MAX, f64::MIN, i64::MAX as f64, i64::MIN as f64]);
        // Neighbours of integers (one unit in the last place either way).
        for v in [1.0f64, -1.0, 3.0, -3.0, 4503599627370496.0, -4503599627370496.0] {
            values.extend([f64::from_bits(v.to_bits() + 1), f64::from_bits(v.to_bits() - 1)]);
        }
        let mut rng = crate::rng::SplitMix64::new(3);
        values.extend((0..10_000).map(|_| ((rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 1e3));
        for v in values {
            assert_eq!(floor_i64(v), v.floor() as i64, "{v:e}");
        }
    }

    #[test]
    fn ball_runs_hold_every_point_within_the_radius_once() {
        let xs = random_points(3000, 4);
        let all: Vec<u32> = (0..xs.len() as u32).collect();
        for side in [0.03, 0.1, 0.4, 3.0] {
            let grid = CellGrid::new(&xs, &all, side);
            for (k, q) in random_points(20, 8).into_iter().enumerate() {
                let radius = 0.05 + 0.02 * k as f64;
                let mut found = Vec::new();
                grid.ball_runs(q.as_dvec3(), radius, |run| {
                    found.extend(grid.items[run].iter().copied());
                });
                let n_found = found.len();
                found.sort_unstable();
                found.dedup();
                assert_eq!(found.len(), n_found, "an item in two runs");
                for (i, x) in xs.iter().enumerate() {
                    if (x.as_dvec3() - q.as_dvec3()).length() <= radius {
                        assert!(found.binary_search(&(i as u32)).is_ok(), "side {side}: point {i} missed");
                    }
                }
            }
        }
    }

}
