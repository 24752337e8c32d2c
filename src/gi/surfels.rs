//! Surfels from triangle meshes.

use super::Surfels;
use crate::types::TriMesh;
use glam::Vec3;

/// Default grey albedo for mesh vertices without one.
pub const DEFAULT_ALBEDO: Vec3 = Vec3::splat(0.18);

/// See [`super::mesh_surfels`].
pub fn mesh_surfels(meshes: &[TriMesh], spacing: f32) -> (Surfels, Vec<(u32, u32)>) {
    let mut s = Surfels::default();
    let mut origin = Vec::new();
    for (i_mesh, m) in meshes.iter().enumerate() {
        for (i_tri, tri) in m.triangles.iter().enumerate() {
            let idx = tri.map(|v| v as usize);
            if idx.iter().any(|&v| v >= m.positions.len()) {
                continue;
            }
            let [a, b, c] = idx.map(|v| m.positions[v]);
            let cross = (b - a).cross(c - a);
            let area = 0.5 * cross.length();
            if !(area > 0.0) || !area.is_finite() {
                continue;
            }
            let normal = cross.normalize();
            let albedo_of = |v: usize| m.vertex_albedo.get(v).copied().unwrap_or(DEFAULT_ALBEDO);
            let [ca, cb, cc] = idx.map(albedo_of);
            // Split into k² similar sub-triangles of area ≤ spacing²
            // (k = 1 when spacing is not positive).
            let k = if spacing > 0.0 && spacing.is_finite() {
                ((area.sqrt() / spacing).ceil() as usize).clamp(1, 1 << 12)
            } else {
                1
            };
            let sub_area = area / (k * k) as f32;
            let kf = k as f32;
            // Upward sub-triangles (i, j), (i+1, j), (i, j+1) and downward
            // (i+1, j), (i+1, j+1), (i, j+1), in barycentric steps of 1/k.
            let mut emit = |u: f32, v: f32| {
                let w = 1.0 - u - v;
                s.push(a * w + b * u + c * v, normal, sub_area, ca * w + cb * u + cc * v, false);
                origin.push((i_mesh as u32, i_tri as u32));
            };
            for i in 0..k {
                for j in 0..k - i {
                    let (fi, fj) = (i as f32, j as f32);
                    emit((fi + 1.0 / 3.0) / kf, (fj + 1.0 / 3.0) / kf);
                    if i + j + 1 < k {
                        emit((fi + 2.0 / 3.0) / kf, (fj + 2.0 / 3.0) / kf);
                    }
                }
            }
        }
    }
    (s, origin)
}

/// Surfel spacing derived from the meshes: the square root of the mean
/// triangle area (about one surfel per triangle); 0 without triangles.
pub fn derived_spacing(meshes: &[TriMesh]) -> f32 {
    let (mut total, mut count) = (0.0f64, 0usize);
    for m in meshes {
        for t in &m.triangles {
            let [a, b, c] = t.map(|v| m.positions.get(v as usize).copied().unwrap_or(Vec3::ZERO));
            let area = 0.5 * (b - a).cross(c - a).length() as f64;
            if area > 0.0 && area.is_finite() {
                total += area;
                count += 1;
            }
        }
    }
    if count == 0 {
        0.0
    } else {
        ((total / count as f64).sqrt()) as f32
    }
}

/// Neighbours searched for a point of another strand.
const SPACING_NEIGHBOURS: usize = 32;

/// Per point, the distance to the nearest point that belongs to another
/// strand (`strand[i]` differs), among its [`SPACING_NEIGHBOURS`] nearest;
/// infinite when none is (a lone strand, or strands far apart next to the
/// spacing along them). Non-finite points get infinity.
///
/// The answer is that of the plain search (the k nearest from the
/// kd-tree, sorted by (distance², index), the first of another strand), found
/// without listing the k nearest: a search in growing shells of grid cells
/// (without the cells beyond the nearest point of another strand so far)
/// finds the nearest point of another strand, squared distance `m`, and
/// counts the points nearer than `m` and those at `m` exactly. Fewer than k
/// nearer and at most k up to `m`: every point up to `m` is among the k
/// nearest, and the answer is `√m`; k or more nearer: infinity. Only when
/// the k-th distance is `m` itself, so that the tree's choice among the
/// points tied there decides, does the point go to the tree.
pub fn other_strand_spacing(p: &[Vec3], strand: &[u64]) -> Vec<f32> {
    use rayon::prelude::*;
    let grid = StrandGrid::new(p, strand);
    let tree = std::sync::OnceLock::new();
    let by_tree = |i: usize| spacing_from_tree(tree.get_or_init(|| crate::spatial::PointIndex::new(p)), p, strand, i);
    let found: Vec<(u32, f32)> = grid
        .pts
        .par_chunks(1024)
        .flat_map_iter(|chunk| {
            let mut seen = Vec::new();
            chunk
                .iter()
                .map(|gp| (gp.row, grid.spacing(gp, &mut seen).unwrap_or_else(|| by_tree(gp.row as usize))))
                .collect::<Vec<_>>()
        })
        .collect();
    let mut out = vec![f32::INFINITY; p.len()];
    for (row, d) in found {
        out[row as usize] = d;
    }
    out
}

/// [`other_strand_spacing`] from the kd-tree's k nearest of every point:
/// the reference the grid search is tested against.
#[cfg(test)]
pub(crate) fn other_strand_spacing_kd(p: &[Vec3], strand: &[u64]) -> Vec<f32> {
    use rayon::prelude::*;
    let index = crate::spatial::PointIndex::new(p);
    (0..p.len()).into_par_iter().map(|i| spacing_from_tree(&index, p, strand, i)).collect()
}

fn spacing_from_tree(index: &crate::spatial::PointIndex, p: &[Vec3], strand: &[u64], i: usize) -> f32 {
    index
        .nearest_n(p[i], SPACING_NEIGHBOURS)
        .into_iter()
        .find(|&(j, _)| strand[j as usize] != strand[i])
        .map_or(f32::INFINITY, |(_, d2)| d2.sqrt())
}

/// Grid cells per finite point at most (on the 30,000 x 400 groom's 824k
/// points: 4 took 0.29 s, 1 and 8 took 0.43-0.5 s, 0.25 took 0.63 s).
const SPACING_CELLS_PER_POINT: f64 = 4.0;

/// One point of a [`StrandGrid`].
#[derive(Clone, Copy)]
struct StrandPoint {
    p: [f32; 3],
    row: u32,
    strand: u64,
}

/// The finite points in a uniform grid of cubic cells, sorted by cell (x
/// fastest) and, within a cell, by row.
struct StrandGrid {
    origin: Vec3,
    /// Cell size and its inverse.
    size: f32,
    inv: f32,
    dims: [usize; 3],
    /// Per cell, where its points start; one past the end last.
    start: Vec<u32>,
    pts: Vec<StrandPoint>,
}

impl StrandGrid {
    fn new(p: &[Vec3], strand: &[u64]) -> Self {
        use rayon::prelude::*;
        let rows: Vec<u32> = (0..p.len() as u32).filter(|&i| p[i as usize].is_finite()).collect();
        let max_cells = (SPACING_CELLS_PER_POINT * rows.len() as f64).max(1.0);
        // The cube root of the volume per point, grown until the cells are few enough.
        let cells = crate::spatial::CellLayout::new(
            p,
            &rows,
            |ext| (ext.x as f64 * ext.y as f64 * ext.z as f64 / max_cells).cbrt().max(ext.max_element() as f64 / 4096.0),
            max_cells,
        );
        let pts = cells.rows.par_iter().map(|&r| StrandPoint { p: p[r as usize].to_array(), row: r, strand: strand[r as usize] }).collect();
        let crate::spatial::CellLayout { origin, size, inv, dims, start, .. } = cells;
        Self { origin, size: size as f32, inv, dims, start, pts }
    }

    /// [`other_strand_spacing`] of grid point `q`; `None` when the points tied
    /// at the k-th distance decide it (the tree's choice). `seen`: scratch.
    fn spacing(&self, q: &StrandPoint, seen: &mut Vec<f32>) -> Option<f32> {
        // Cells of margin, far above the rounding of a point's own cell.
        const MARGIN: f32 = 1e-3;
        let k = SPACING_NEIGHBOURS;
        let x = Vec3::from_array(q.p);
        let c = ((x - self.origin) * self.inv).to_array();
        let home = [0, 1, 2].map(|a| (c[a].max(0.0) as usize).min(self.dims[a] - 1));
        seen.clear();
        let mut m = f32::INFINITY;
        let (nx, ny) = (self.dims[0], self.dims[1]);
        let visit = |cz: usize, cy: usize, x0: usize, x1: usize, seen: &mut Vec<f32>, m: &mut f32| {
            let base = (cz * ny + cy) * nx;
            let (from, to) = (self.start[base + x0] as usize, self.start[base + x1 + 1] as usize);
            for gp in &self.pts[from..to] {
                // As `spatial::distance_sq` and kiddo compute it.
                let (dx, dy, dz) = (gp.p[0] - q.p[0], gp.p[1] - q.p[1], gp.p[2] - q.p[2]);
                let d2 = dx * dx + dy * dy + dz * dz;
                // Only points up to the nearest other strand so far count
                // (it only comes nearer).
                if d2 <= *m {
                    seen.push(d2);
                    if gp.strand != q.strand && d2 < *m {
                        *m = d2;
                    }
                }
            }
        };
        // Squared distance, world units, from the query to cell slab `i` along
        // axis `a`, less a margin far above the rounding of its own cell.
        let cell2 = self.size * self.size;
        let gap2 = |a: usize, i: usize| {
            let g = ((i as f32 - c[a]).max(c[a] - (i + 1) as f32) - MARGIN).max(0.0);
            g * g * cell2
        };
        for r in 0usize.. {
            // The shell of cells at Chebyshev distance r from the home cell,
            // without the cells wholly beyond the nearest other strand so far.
            let span = [0, 1, 2].map(|a| (home[a].saturating_sub(r), (home[a] + r).min(self.dims[a] - 1)));
            for cz in span[2].0..=span[2].1 {
                let gz = gap2(2, cz);
                if gz > m {
                    continue;
                }
                for cy in span[1].0..=span[1].1 {
                    let gzy = gz + gap2(1, cy);
                    if gzy > m {
                        continue;
                    }
                    let on_face = cz.abs_diff(home[2]) == r || cy.abs_diff(home[1]) == r;
                    if on_face {
                        let (mut x0, mut x1) = span[0];
                        while x0 <= x1 && gzy + gap2(0, x0) > m {
                            x0 += 1;
                        }
                        while x1 > x0 && gzy + gap2(0, x1) > m {
                            x1 -= 1;
                        }
                        if x0 <= x1 {
                            visit(cz, cy, x0, x1, seen, &mut m);
                        }
                    } else {
                        if home[0] >= r && gzy + gap2(0, home[0] - r) <= m {
                            visit(cz, cy, home[0] - r, home[0] - r, seen, &mut m);
                        }
                        if r > 0 && home[0] + r < self.dims[0] && gzy + gap2(0, home[0] + r) <= m {
                            visit(cz, cy, home[0] + r, home[0] + r, seen, &mut m);
                        }
                    }
                }
            }
            let all = (0..3).all(|a| home[a] <= r && home[a] + r + 1 >= self.dims[a]);
            // Every point with d² below `safe` has been seen.
            let safe = if all {
                f32::INFINITY
            } else {
                let g = ((r as f32 - MARGIN) * self.size).max(0.0);
                g * g
            };
            if m < safe {
                let below = seen.iter().filter(|&&d| d < m).count();
                let at = seen.iter().filter(|&&d| d == m).count();
                return if below >= k {
                    Some(f32::INFINITY)
                } else if below + at <= k {
                    Some(m.sqrt())
                } else {
                    None
                };
            }
            if all || seen.iter().filter(|&&d| d < safe).count() >= k {
                // Every point nearer than `safe` is of this strand, and k of them.
                return Some(f32::INFINITY);
            }
        }
        unreachable!("the shells cover the grid")
    }
}

/// Radius of the bundle a decimated strand stands for, from the spacing to
/// the nearest other decimated strand: the baked strands cut a cross-section
/// into cells of area 1/λ, and the mean nearest-neighbour distance of points
/// of density λ in the plane is 1/(2√λ), so the cell's radius √(1/(πλ)) is
/// 2/√π times that spacing.
pub fn bundle_radius_from_spacing(spacing: f32) -> f32 {
    if spacing.is_finite() && spacing > 0.0 {
        2.0 / std::f32::consts::PI.sqrt() * spacing
    } else {
        0.0
    }
}

/// Optical depth, in every direction, of the strands around a receiver that
/// its own hair point stands for: the point's `area` is `width × length` of
/// its own strand plus that of k − 1 others, spread over a bundle of radius
/// `radius` (a cylinder about the strand). From its axis a ray leaves the
/// cylinder after ρ / sin θ, through a projected area per volume of
/// (area − width·length)·sin θ / (π ρ² · length): τ = (area − width·length)
/// / (π ρ · length), the same in every direction. 0 without a bundle.
pub fn self_bundle_depth(area: f32, width: f32, length: f32, radius: f32) -> f32 {
    if !(radius > 0.0 && radius.is_finite() && length > 0.0 && length.is_finite()) {
        return 0.0;
    }
    let others = (area - width.max(0.0) * length).max(0.0);
    let tau = others / (std::f32::consts::PI * radius * length);
    if tau.is_finite() {
        tau
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Strands as random walks of `per` points, `step` apart on average.
    fn strands(n: usize, per: usize, step: f32, seed: u64) -> (Vec<Vec3>, Vec<u64>) {
        let mut rng = crate::rng::SplitMix64::new(seed);
        let mut r = |lo: f32, hi: f32| lo + (hi - lo) * rng.next_f32();
        let (mut p, mut key) = (Vec::new(), Vec::new());
        for s in 0..n {
            let mut x = Vec3::new(r(-1.0, 1.0), r(-1.0, 1.0), r(-1.0, 1.0));
            for _ in 0..per {
                x += Vec3::new(r(-step, step), r(-step, step), r(0.0, step));
                p.push(x);
                key.push(s as u64 * 7 + 3);
            }
        }
        (p, key)
    }

    fn same_bits(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    #[test]
    fn other_strand_spacing_matches_the_tree_bit_for_bit() {
        for (n, per, step, seed) in [(300, 40, 0.01, 1), (40, 200, 0.002, 2), (2000, 3, 0.05, 3), (1, 50, 0.01, 4), (3, 10, 1.0, 5)] {
            let (mut p, key) = strands(n, per, step, seed);
            if n > 1 && per > 12 {
                p[7] = Vec3::NAN;
                p[11] = p[12 + per]; // a point of another strand at distance 0
            }
            let got = other_strand_spacing(&p, &key);
            let want = other_strand_spacing_kd(&p, &key);
            assert!(same_bits(&got, &want), "{n} strands of {per}");
            assert!(got.iter().any(|d| d.is_finite()) || n == 1);
        }
        assert!(other_strand_spacing(&[], &[]).is_empty());
        assert_eq!(other_strand_spacing(&[Vec3::NAN], &[0]), vec![f32::INFINITY]);
    }

    #[test]
    fn other_strand_spacing_ties_on_a_lattice_match_the_tree() {
        // Integer lattice points, strands along x: every distance is tied
        // many times over, also at the k-th, where the tree decides.
        let mut p = Vec::new();
        let mut key = Vec::new();
        for z in 0..6 {
            for y in 0..7 {
                for x in 0..9 {
                    p.push(Vec3::new(x as f32, y as f32, z as f32 * 0.5));
                    key.push((z * 7 + y) as u64 / 2);
                }
            }
        }
        let got = other_strand_spacing(&p, &key);
        assert!(same_bits(&got, &other_strand_spacing_kd(&p, &key)));
        assert!(got.iter().all(|d| d.is_finite()));
    }

    #[test]
    fn surfels_keep_area_and_albedo() {
        let m = TriMesh {
            name: "/Quad".into(),
            positions: vec![Vec3::ZERO, Vec3::X * 2.0, Vec3::new(2.0, 2.0, 0.0), Vec3::Y * 2.0],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            vertex_normals: vec![Vec3::Z; 4],
            vertex_albedo: vec![Vec3::new(1.0, 0.0, 0.0); 4],
            collide: false,
        };
        let (s, origin) = mesh_surfels(&[m], 0.25);
        let total: f32 = s.area.iter().sum();
        assert!((total - 4.0).abs() < 1e-4, "total area {total}");
        // Each triangle has area 2, k = ceil(√2 / 0.25) = 6 → 36 surfels.
        assert_eq!(s.p.len(), 72);
        assert_eq!(origin.iter().filter(|o| o.1 == 1).count(), 36);
        assert!(s.n.iter().all(|n| (*n - Vec3::Z).length() < 1e-6));
        assert!(s.albedo.iter().all(|c| (*c - Vec3::X).length() < 1e-6));
        // Centres inside the quad, centroid at its centre.
        let mean = s.p.iter().copied().sum::<Vec3>() / s.p.len() as f32;
        assert!((mean - Vec3::new(1.0, 1.0, 0.0)).length() < 1e-4);
        assert!(s.p.iter().all(|p| p.x > 0.0 && p.x < 2.0 && p.y > 0.0 && p.y < 2.0));
    }
}
