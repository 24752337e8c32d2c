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
pub fn other_strand_spacing(p: &[Vec3], strand: &[u64]) -> Vec<f32> {
    use rayon::prelude::*;
    let index = crate::spatial::PointIndex::new(p);
    (0..p.len())
        .into_par_iter()
        .map(|i| {
            index
                .nearest_n(p[i], SPACING_NEIGHBOURS)
                .into_iter()
                .find(|&(j, _)| strand[j as usize] != strand[i])
                .map_or(f32::INFINITY, |(_, d2)| d2.sqrt())
        })
        .collect()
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
