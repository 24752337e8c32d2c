//! Triangulation of `Mesh` prims into [`TriMesh`]es for the fade and GI stages.
//!
//! [`triangulate`] turns any USD polygon mesh into counter-clockwise triangles
//! (USD's default `rightHanded` orientation), with area-weighted vertex normals
//! and a per-vertex albedo. Bad input is handled face by face and counted in
//! [`MeshStats`]; only topology that cannot be read at all is an error.
//!
//! What happens to each face:
//! - a negative count: the face is skipped and consumes no indices;
//! - fewer than 3 vertices (after repeated consecutive indices are merged): skipped;
//! - listed in `holeIndices`: skipped;
//! - touching a NaN or infinite point: skipped;
//! - a triangle: kept unless degenerate ([`DEGENERATE_SIN`]);
//! - a convex polygon (in its best-fit plane): fan from its first vertex;
//!   for the GI ([`triangulate_for_gi`]), one of [`POKE_MIN_CORNERS`] or more
//!   corners is split round a vertex added at its centre instead (a fan's
//!   long thin triangles all meet at the first vertex, and the surfels cut
//!   from them crowd round it, so a vertex's AO would come from them and not
//!   from the surface around it);
//! - a concave polygon: ear clipping in its best-fit plane, or the fan when ear
//!   clipping fails (a self-intersecting polygon);
//! - triangles of zero area are dropped from every face; a face left with no
//!   triangle is counted as degenerate.

// `!(a > b)` is used on purpose where a NaN must take the "yes" branch.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::fmt;

use glam::{Vec2, Vec3};
use serde::Serialize;

use crate::types::{Interpolation, Mesh, TriMesh, Warning};

/// A triangle is degenerate when `|e1 × e2| <= DEGENERATE_SIN * longest_edge²`,
/// i.e. the sine of its smallest angle is at most this (about 8 f32 ulps): its
/// normal is then rounding noise and its area is nil at f32 precision.
pub const DEGENERATE_SIN: f32 = 1e-6;

/// A polygon counts as convex when every turn is at least `-CONVEX_TURN_TOL`
/// (a cross product of unit edge directions, i.e. a sine), so that nearly
/// straight runs of vertices do not send it to ear clipping.
const CONVEX_TURN_TOL: f32 = 1e-5;

/// Convex polygons of this many corners or more are split round their centre
/// by [`triangulate_for_gi`] (a pentagon's fan has at most three triangles at
/// its first vertex, the angles there still wide).
pub const POKE_MIN_CORNERS: usize = 5;

/// Why `triangulate` cannot read a mesh at all.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum MeshError {
    /// `faceVertexCounts` (negative counts taken as 0) do not sum to the length
    /// of `faceVertexIndices`.
    CountSumMismatch {
        prim: String,
        /// Sum of the non-negative `faceVertexCounts`.
        sum: i64,
        /// `faceVertexIndices.len()`.
        n_indices: usize,
    },
    /// An entry of `faceVertexIndices` outside `0..points.len()`.
    IndexOutOfRange {
        prim: String,
        /// Position of the entry in `faceVertexIndices`.
        position: usize,
        index: i32,
        n_points: usize,
    },
}

impl MeshError {
    /// The prim path the error is about.
    pub fn prim(&self) -> &str {
        match self {
            Self::CountSumMismatch { prim, .. } | Self::IndexOutOfRange { prim, .. } => prim,
        }
    }

    /// The attribute at fault.
    pub fn attribute(&self) -> &'static str {
        match self {
            Self::CountSumMismatch { .. } => "faceVertexCounts",
            Self::IndexOutOfRange { .. } => "faceVertexIndices",
        }
    }
}

impl fmt::Display for MeshError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::CountSumMismatch { prim, sum, n_indices } => write!(
                f,
                "mesh {prim}: faceVertexCounts sum to {sum} (negative counts taken as 0) \
                 but faceVertexIndices has {n_indices} entries; they must be equal"
            ),
            Self::IndexOutOfRange { prim, position, index, n_points } => write!(
                f,
                "mesh {prim}: faceVertexIndices[{position}] = {index} is out of range; \
                 points has {n_points} entries, so indices must be in 0..{n_points}"
            ),
        }
    }
}

impl std::error::Error for MeshError {}

/// Faces skipped by `triangulate`, by reason. Each face is counted once, under
/// the first reason that applies, in this order.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct FacesSkipped {
    /// `faceVertexCounts` entry below zero.
    pub negative_count: usize,
    /// Listed in `holeIndices`.
    pub hole: usize,
    /// Fewer than 3 distinct consecutive vertices.
    pub too_few_vertices: usize,
    /// Uses a NaN or infinite point.
    pub non_finite_point: usize,
    /// Every triangle of the face had zero area.
    pub degenerate: usize,
}

/// What `triangulate` did with one mesh.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct MeshStats {
    /// Entries of `faceVertexCounts`.
    pub faces_in: usize,
    /// Faces that gave at least one triangle; `faces_in` is this plus every
    /// count in `faces_skipped`.
    pub faces_triangulated: usize,
    /// Triangles in the `TriMesh`.
    pub triangles_out: usize,
    pub faces_skipped: FacesSkipped,
    /// Zero-area triangles dropped from faces that kept other triangles, plus
    /// all triangles of faces counted in `faces_skipped.degenerate`.
    pub degenerate_triangles: usize,
    /// Polygons with more than 3 vertices split as a fan (convex).
    pub polygons_fan: usize,
    /// Of `polygons_fan`, those of [`POKE_MIN_CORNERS`] or more corners that
    /// [`triangulate_for_gi`] split round a vertex at their centre (0 from
    /// [`triangulate`]).
    pub polygons_poked: usize,
    /// Concave polygons split by ear clipping.
    pub polygons_ear_clipped: usize,
    /// Concave polygons where ear clipping failed and the fan was used.
    pub polygons_ear_clip_failed: usize,
    /// Points that are NaN or infinite.
    pub non_finite_points: usize,
}

/// Triangulates one mesh prim.
///
/// Returns the triangles (counter-clockwise, as USD's `rightHanded`),
/// area-weighted unit vertex normals (zero for unused vertices), per-vertex
/// albedo, what was done, and warnings about the input. `default_albedo` is
/// used where the `albedo` primvar is absent or unusable, and for vertices no
/// kept face uses.
///
/// Albedo by interpolation: `constant` (1 value) everywhere; `uniform` (1 per
/// face) averaged over the kept faces around each vertex; `vertex`/`varying`
/// (1 per point) as is; `faceVarying` (1 per face-vertex) averaged over the
/// kept face corners at each vertex. A primvar of the wrong size or with a
/// non-finite value gives a warning and `default_albedo`; values outside
/// [0, 1] (no surface reflects more light than it receives) are clamped to it,
/// with a warning.
///
/// # Errors
/// [`MeshError::CountSumMismatch`] when the counts do not match the indices,
/// [`MeshError::IndexOutOfRange`] for an index outside `points`.
///
/// ```
/// use glam::Vec3;
/// use hairgi::types::Mesh;
/// let quad = Mesh {
///     name: "/quad".into(),
///     points: vec![Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::Y],
///     face_vertex_counts: vec![4],
///     face_vertex_indices: vec![0, 1, 2, 3],
///     hole_indices: vec![],
///     albedo: None,
///     collide: true,
/// };
/// let (tri, stats, warnings) = hairgi::mesh::triangulate(&quad, Vec3::splat(0.18)).unwrap();
/// assert_eq!(tri.triangles, vec![[0, 1, 2], [0, 2, 3]]);
/// assert_eq!(stats.triangles_out, 2);
/// assert!(warnings.is_empty());
/// assert!((tri.vertex_normals[0] - Vec3::Z).length() < 1e-6);
/// ```
pub fn triangulate(
    mesh: &Mesh,
    default_albedo: Vec3,
) -> Result<(TriMesh, MeshStats, Vec<Warning>), MeshError> {
    triangulate_inner(mesh, default_albedo, false)
}

/// [`triangulate`] for the GI: convex polygons of [`POKE_MIN_CORNERS`] or
/// more corners are split into one triangle per edge round a vertex added at
/// their centre (the mean of their corners, inside a convex polygon), not as
/// a fan. The surface and the vertex normals are those of [`triangulate`];
/// `positions[..mesh.points.len()]` are the mesh's points (the results per
/// vertex are theirs) and the added centres follow, one per such polygon,
/// with the polygon's normal and the mean albedo of its corners.
///
/// A fan's triangles all meet at the polygon's first vertex: the GI cuts each
/// triangle into similar pieces, so the pieces of every long thin triangle of
/// a 32-gon crowd round that vertex, and the vertex (a receiver there) is
/// occluded by them as by a wall (AO 0.75 where the surface gives 0.27).
/// Round the centre, each corner has two triangles with wide angles at it.
///
/// # Errors
/// As [`triangulate`].
pub fn triangulate_for_gi(
    mesh: &Mesh,
    default_albedo: Vec3,
) -> Result<(TriMesh, MeshStats, Vec<Warning>), MeshError> {
    triangulate_inner(mesh, default_albedo, true)
}

fn triangulate_inner(
    mesh: &Mesh,
    default_albedo: Vec3,
    poke: bool,
) -> Result<(TriMesh, MeshStats, Vec<Warning>), MeshError> {
    let n_points = mesh.points.len();
    let sum: i64 = mesh.face_vertex_counts.iter().map(|&c| c.max(0) as i64).sum();
    if sum != mesh.face_vertex_indices.len() as i64 {
        return Err(MeshError::CountSumMismatch {
            prim: mesh.name.clone(),
            sum,
            n_indices: mesh.face_vertex_indices.len(),
        });
    }
    if let Some((position, &index)) = mesh
        .face_vertex_indices
        .iter()
        .enumerate()
        .find(|(_, &i)| i < 0 || i as usize >= n_points)
    {
        return Err(MeshError::IndexOutOfRange {
            prim: mesh.name.clone(),
            position,
            index,
            n_points,
        });
    }

    let mut warnings = Vec::new();
    let n_faces = mesh.face_vertex_counts.len();
    let mut stats = MeshStats { faces_in: n_faces, ..Default::default() };

    let finite: Vec<bool> = mesh.points.iter().map(|p| p.is_finite()).collect();
    stats.non_finite_points = finite.iter().filter(|&&f| !f).count();
    if stats.non_finite_points > 0 {
        warnings.push(Warning {
            prim: mesh.name.clone(),
            attribute: Some("points".into()),
            curve: None,
            message: format!(
                "{} of {} points are NaN or infinite; faces using them were skipped",
                stats.non_finite_points, n_points
            ),
        });
    }

    let mut is_hole = vec![false; n_faces];
    let mut bad_holes = 0usize;
    for &h in &mesh.hole_indices {
        match usize::try_from(h) {
            Ok(h) if h < n_faces => is_hole[h] = true,
            _ => bad_holes += 1,
        }
    }
    if bad_holes > 0 {
        warnings.push(Warning {
            prim: mesh.name.clone(),
            attribute: Some("holeIndices".into()),
            curve: None,
            message: format!(
                "{bad_holes} hole indices are outside 0..{n_faces} (the face count); ignored"
            ),
        });
    }

    let mut triangles: Vec<[u32; 3]> = Vec::new();
    // Per kept face: its index and the range of its corners in
    // face_vertex_indices, for the albedo.
    let mut kept_faces: Vec<(usize, usize, usize)> = Vec::new();
    let mut ear = EarClipper::default();
    let mut start = 0usize;
    let mut lp: Vec<u32> = Vec::new();
    // Convex polygons to split round their centre: corners, kept triangles.
    let mut poked: Vec<(Vec<u32>, std::ops::Range<usize>)> = Vec::new();
    for (i_face, &count) in mesh.face_vertex_counts.iter().enumerate() {
        if count < 0 {
            stats.faces_skipped.negative_count += 1;
            continue;
        }
        let corners = start..start + count as usize;
        start = corners.end;
        if is_hole[i_face] {
            stats.faces_skipped.hole += 1;
            continue;
        }
        // The loop with repeated consecutive indices merged (cyclically).
        lp.clear();
        for &i in &mesh.face_vertex_indices[corners.clone()] {
            if lp.last() != Some(&(i as u32)) {
                lp.push(i as u32);
            }
        }
        while lp.len() > 1 && lp.first() == lp.last() {
            lp.pop();
        }
        if lp.len() < 3 {
            stats.faces_skipped.too_few_vertices += 1;
            continue;
        }
        if lp.iter().any(|&i| !finite[i as usize]) {
            stats.faces_skipped.non_finite_point += 1;
            continue;
        }
        let before = triangles.len();
        let mut candidates = Vec::new();
        let mut poke_this = false;
        if lp.len() == 3 {
            candidates.push([lp[0], lp[1], lp[2]]);
        } else {
            match ear.triangulate(&mesh.points, &lp, &mut candidates) {
                Split::Fan => {
                    stats.polygons_fan += 1;
                    poke_this = poke && lp.len() >= POKE_MIN_CORNERS;
                }
                Split::EarClipped => stats.polygons_ear_clipped += 1,
                Split::EarClipFailed => stats.polygons_ear_clip_failed += 1,
            }
        }
        for t in candidates {
            if is_degenerate(&mesh.points, t) {
                stats.degenerate_triangles += 1;
            } else {
                triangles.push(t);
            }
        }
        if triangles.len() == before {
            stats.faces_skipped.degenerate += 1;
        } else {
            kept_faces.push((i_face, corners.start, corners.end));
            if poke_this {
                poked.push((lp.clone(), before..triangles.len()));
            }
        }
    }
    stats.triangles_out = triangles.len();
    stats.faces_triangulated = kept_faces.len();
    let skipped = &stats.faces_skipped;
    let n_skipped = skipped.negative_count
        + skipped.hole
        + skipped.too_few_vertices
        + skipped.non_finite_point
        + skipped.degenerate;
    if n_skipped > skipped.hole {
        warnings.push(Warning {
            prim: mesh.name.clone(),
            attribute: Some("faceVertexCounts".into()),
            curve: None,
            message: format!(
                "{} of {n_faces} faces skipped: {} negative counts, {} with fewer than 3 \
                 vertices, {} touching non-finite points, {} of zero area",
                n_skipped - skipped.hole,
                skipped.negative_count,
                skipped.too_few_vertices,
                skipped.non_finite_point,
                skipped.degenerate
            ),
        });
    }
    if stats.polygons_ear_clip_failed > 0 {
        warnings.push(Warning {
            prim: mesh.name.clone(),
            attribute: Some("faceVertexIndices".into()),
            curve: None,
            message: format!(
                "{} concave polygons could not be ear clipped (self-intersecting?); \
                 split as a fan instead",
                stats.polygons_ear_clip_failed
            ),
        });
    }

    let mut vertex_normals = vec![Vec3::ZERO; n_points];
    for &[a, b, c] in &triangles {
        let (pa, pb, pc) = (mesh.points[a as usize], mesh.points[b as usize], mesh.points[c as usize]);
        // |cross| is twice the area: the sum is area-weighted.
        let n = (pb - pa).cross(pc - pa);
        for v in [a, b, c] {
            vertex_normals[v as usize] += n;
        }
    }
    for n in &mut vertex_normals {
        *n = n.normalize_or_zero();
    }

    let vertex_albedo = vertex_albedo(mesh, &kept_faces, default_albedo, &mut warnings);

    let mut tri = TriMesh {
        name: mesh.name.clone(),
        positions: mesh.points.clone(),
        triangles,
        vertex_normals,
        vertex_albedo,
        collide: mesh.collide,
    };
    if !poked.is_empty() {
        stats.polygons_poked = poke_round_centres(&mut tri, &poked);
        stats.triangles_out = tri.triangles.len();
    }
    Ok((tri, stats, warnings))
}

/// Replaces the fan triangles of each polygon in `polygons` (its corners in
/// order, the range of its triangles in `tri.triangles`, ranges in order and
/// apart) by one triangle per edge round a vertex appended at the mean of its
/// corners. Returns how many polygons were split so (a polygon whose centre
/// triangles would all be degenerate keeps its fan).
fn poke_round_centres(tri: &mut TriMesh, polygons: &[(Vec<u32>, std::ops::Range<usize>)]) -> usize {
    let old = std::mem::take(&mut tri.triangles);
    let mut out = Vec::with_capacity(old.len() + 2 * polygons.len());
    let mut next = 0usize;
    let mut n_poked = 0usize;
    let mut ring: Vec<[u32; 3]> = Vec::new();
    for (corners, range) in polygons {
        out.extend_from_slice(&old[next..range.start]);
        next = range.end;
        let n = corners.len();
        let centre = corners.iter().map(|&i| tri.positions[i as usize]).sum::<Vec3>() / n as f32;
        let c = tri.positions.len() as u32;
        tri.positions.push(centre);
        ring.clear();
        for k in 0..n {
            ring.push([corners[k], corners[(k + 1) % n], c]);
        }
        ring.retain(|&t| !is_degenerate(&tri.positions, t));
        if ring.is_empty() || !centre.is_finite() {
            tri.positions.pop();
            out.extend_from_slice(&old[range.clone()]);
            continue;
        }
        let normal = ring
            .iter()
            .map(|&[a, b, c]| {
                let [a, b, c] = [a, b, c].map(|v| tri.positions[v as usize]);
                (b - a).cross(c - a)
            })
            .sum::<Vec3>()
            .normalize_or_zero();
        let albedo = corners.iter().map(|&i| tri.vertex_albedo[i as usize]).sum::<Vec3>() / n as f32;
        tri.vertex_normals.push(normal);
        tri.vertex_albedo.push(albedo);
        out.extend_from_slice(&ring);
        n_poked += 1;
    }
    out.extend_from_slice(&old[next..]);
    tri.triangles = out;
    n_poked
}

fn is_degenerate(points: &[Vec3], [a, b, c]: [u32; 3]) -> bool {
    if a == b || b == c || a == c {
        return true;
    }
    let (pa, pb, pc) = (points[a as usize], points[b as usize], points[c as usize]);
    let (e0, e1, e2) = (pb - pa, pc - pb, pa - pc);
    let longest_sq = e0.length_squared().max(e1.length_squared()).max(e2.length_squared());
    let twice_area = e0.cross(-e2).length();
    !(twice_area > DEGENERATE_SIN * longest_sq)
}

fn vertex_albedo(
    mesh: &Mesh,
    kept_faces: &[(usize, usize, usize)],
    default_albedo: Vec3,
    warnings: &mut Vec<Warning>,
) -> Vec<Vec3> {
    let n_points = mesh.points.len();
    let Some(primvar) = &mesh.albedo else {
        return vec![default_albedo; n_points];
    };
    let expected = match primvar.interpolation {
        Interpolation::Constant => 1,
        Interpolation::Uniform => mesh.face_vertex_counts.len(),
        Interpolation::Vertex | Interpolation::Varying => n_points,
        Interpolation::FaceVarying => mesh.face_vertex_indices.len(),
    };
    let found = primvar.values.len();
    let problem = if found != expected {
        Some(format!(
            "{} albedo has {found} values, expected {expected}",
            primvar.interpolation.token()
        ))
    } else {
        let bad = primvar.values.iter().position(|v| !v.is_finite());
        bad.map(|i| format!("albedo value {i} is not finite ({:?})", primvar.values[i]))
    };
    if let Some(problem) = problem {
        warnings.push(Warning {
            prim: mesh.name.clone(),
            attribute: Some("albedo".into()),
            curve: None,
            message: format!("{problem}; using the default albedo {default_albedo:?}"),
        });
        return vec![default_albedo; n_points];
    }
    let clamped: Vec<Vec3> = primvar.values.iter().map(|v| v.clamp(Vec3::ZERO, Vec3::ONE)).collect();
    if let Some(i) = primvar.values.iter().zip(&clamped).position(|(a, b)| a != b) {
        warnings.push(Warning {
            prim: mesh.name.clone(),
            attribute: Some("albedo".into()),
            curve: None,
            message: format!("albedo value {i} ({:?}) is outside [0, 1]; values clamped to [0, 1]", primvar.values[i]),
        });
    }
    let values = &clamped;
    let averaged = |per_corner: &dyn Fn(usize, usize) -> Vec3| {
        let mut sum = vec![Vec3::ZERO; n_points];
        let mut count = vec![0u32; n_points];
        for &(i_face, start, end) in kept_faces {
            for corner in start..end {
                let v = mesh.face_vertex_indices[corner] as usize;
                sum[v] += per_corner(i_face, corner);
                count[v] += 1;
            }
        }
        sum.iter()
            .zip(&count)
            .map(|(&s, &n)| if n == 0 { default_albedo } else { s / n as f32 })
            .collect()
    };
    match primvar.interpolation {
        Interpolation::Constant => vec![values[0]; n_points],
        Interpolation::Vertex | Interpolation::Varying => clamped.clone(),
        Interpolation::Uniform => averaged(&|i_face, _| values[i_face]),
        Interpolation::FaceVarying => averaged(&|_, corner| values[corner]),
    }
}

enum Split {
    Fan,
    EarClipped,
    EarClipFailed,
}

/// Splits polygons of more than 3 vertices; keeps its buffers between faces.
#[derive(Default)]
struct EarClipper {
    uv: Vec<Vec2>,
    remaining: Vec<usize>,
}

impl EarClipper {
    /// Appends the triangles of polygon `lp` (indices into `points`, all
    /// finite, at least 4) to `out`.
    fn triangulate(&mut self, points: &[Vec3], lp: &[u32], out: &mut Vec<[u32; 3]>) -> Split {
        let n = lp.len();
        let fan = |out: &mut Vec<[u32; 3]>| {
            for k in 1..n - 1 {
                out.push([lp[0], lp[k], lp[k + 1]]);
            }
        };
        // Best-fit plane by Newell's method; its normal follows the winding, so
        // the projected polygon is counter-clockwise.
        let centroid = lp.iter().map(|&i| points[i as usize]).sum::<Vec3>() / n as f32;
        let mut normal = Vec3::ZERO;
        for k in 0..n {
            let a = points[lp[k] as usize] - centroid;
            let b = points[lp[(k + 1) % n] as usize] - centroid;
            normal += a.cross(b);
        }
        let Some(normal) = normal.try_normalize() else {
            // Zero projected area: every triangle will be degenerate anyway.
            fan(out);
            return Split::Fan;
        };
        let u_axis = normal.any_orthonormal_vector();
        let v_axis = normal.cross(u_axis);
        self.uv.clear();
        self.uv.extend(lp.iter().map(|&i| {
            let d = points[i as usize] - centroid;
            Vec2::new(d.dot(u_axis), d.dot(v_axis))
        }));
        let uv = &self.uv;
        let convex = (0..n).all(|k| {
            let a = uv[(k + n - 1) % n];
            let b = uv[k];
            let c = uv[(k + 1) % n];
            let turn = (b - a).normalize_or_zero().perp_dot((c - b).normalize_or_zero());
            turn >= -CONVEX_TURN_TOL
        }) && winds_once(uv);
        if convex {
            fan(out);
            return Split::Fan;
        }

        self.remaining.clear();
        self.remaining.extend(0..n);
        let first_out = out.len();
        let mut cursor = 0usize;
        let mut misses = 0usize;
        while self.remaining.len() > 3 {
            let m = self.remaining.len();
            let ia = self.remaining[(cursor + m - 1) % m];
            let ib = self.remaining[cursor % m];
            let ic = self.remaining[(cursor + 1) % m];
            if is_ear(uv, &self.remaining, ia, ib, ic) {
                out.push([lp[ia], lp[ib], lp[ic]]);
                self.remaining.remove(cursor % m);
                misses = 0;
                // Stay at the same position: the next vertex moved here.
                cursor %= m - 1;
            } else {
                misses += 1;
                if misses > m {
                    out.truncate(first_out);
                    fan(out);
                    return Split::EarClipFailed;
                }
                cursor = (cursor + 1) % m;
            }
        }
        let r = &self.remaining;
        out.push([lp[r[0]], lp[r[1]], lp[r[2]]]);
        Split::EarClipped
    }
}

/// Whether a 2D polygon's exterior angles sum to one full turn (a star
/// pentagram has all left turns but winds twice).
fn winds_once(uv: &[Vec2]) -> bool {
    let n = uv.len();
    let mut total = 0.0f32;
    for k in 0..n {
        let d0 = uv[k] - uv[(k + n - 1) % n];
        let d1 = uv[(k + 1) % n] - uv[k];
        total += d0.perp_dot(d1).atan2(d0.dot(d1));
    }
    (total - std::f32::consts::TAU).abs() < 0.1
}

/// Whether the corner (a, b, c) of the remaining polygon is an ear: convex,
/// and no other remaining vertex inside or on it.
fn is_ear(uv: &[Vec2], remaining: &[usize], ia: usize, ib: usize, ic: usize) -> bool {
    let (a, b, c) = (uv[ia], uv[ib], uv[ic]);
    let area2 = (b - a).perp_dot(c - a);
    if !(area2 > 0.0) {
        return false;
    }
    remaining.iter().all(|&j| {
        if j == ia || j == ib || j == ic {
            return true;
        }
        let p = uv[j];
        // Vertices at the same position as a corner (a polygon touching
        // itself) do not block the ear.
        if p == a || p == b || p == c {
            return true;
        }
        let d0 = (b - a).perp_dot(p - a);
        let d1 = (c - b).perp_dot(p - b);
        let d2 = (a - c).perp_dot(p - c);
        !(d0 >= 0.0 && d1 >= 0.0 && d2 >= 0.0)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::types::Primvar;

    fn mesh(points: Vec<Vec3>, counts: Vec<i32>, indices: Vec<i32>) -> Mesh {
        Mesh {
            name: "/m".into(),
            points,
            face_vertex_counts: counts,
            face_vertex_indices: indices,
            hole_indices: vec![],
            albedo: None,
            collide: true,
        }
    }

    fn grey() -> Vec3 {
        Vec3::splat(0.18)
    }

    fn area(m: &TriMesh) -> f32 {
        m.triangles
            .iter()
            .map(|&[a, b, c]| {
                let p = |i: u32| m.positions[i as usize];
                0.5 * (p(b) - p(a)).cross(p(c) - p(a)).length()
            })
            .sum()
    }

    /// Every triangle's normal points along `n` (same winding as the polygon).
    fn all_facing(m: &TriMesh, n: Vec3) -> bool {
        m.triangles.iter().all(|&[a, b, c]| {
            let p = |i: u32| m.positions[i as usize];
            (p(b) - p(a)).cross(p(c) - p(a)).dot(n) > 0.0
        })
    }

    fn unit_cube() -> Mesh {
        let points = (0..8)
            .map(|i| Vec3::new((i & 1) as f32, ((i >> 1) & 1) as f32, ((i >> 2) & 1) as f32))
            .collect();
        // Outward, counter-clockwise seen from outside.
        let faces = [
            [0, 2, 3, 1],
            [4, 5, 7, 6],
            [0, 1, 5, 4],
            [2, 6, 7, 3],
            [0, 4, 6, 2],
            [1, 3, 7, 5],
        ];
        mesh(points, vec![4; 6], faces.iter().flatten().copied().collect())
    }

    #[test]
    fn count_sum_mismatch_is_an_error_naming_the_prim() {
        let m = mesh(vec![Vec3::ZERO, Vec3::X, Vec3::Y], vec![3, 1], vec![0, 1, 2]);
        let err = triangulate(&m, grey()).unwrap_err();
        assert_eq!(err, MeshError::CountSumMismatch { prim: "/m".into(), sum: 4, n_indices: 3 });
        assert_eq!(err.attribute(), "faceVertexCounts");
        let text = err.to_string();
        assert!(text.contains("/m") && text.contains('4') && text.contains('3'), "{text}");
    }

    #[test]
    fn index_out_of_range_is_an_error() {
        let m = mesh(vec![Vec3::ZERO, Vec3::X, Vec3::Y], vec![3], vec![0, 1, 3]);
        let err = triangulate(&m, grey()).unwrap_err();
        assert_eq!(
            err,
            MeshError::IndexOutOfRange { prim: "/m".into(), position: 2, index: 3, n_points: 3 }
        );
        let m = mesh(vec![Vec3::ZERO, Vec3::X, Vec3::Y], vec![3], vec![0, -1, 2]);
        assert!(matches!(triangulate(&m, grey()), Err(MeshError::IndexOutOfRange { index: -1, .. })));
    }

    #[test]
    fn cube_triangulates_with_outward_normals() {
        let (t, stats, warnings) = triangulate(&unit_cube(), grey()).unwrap();
        assert_eq!(t.triangles.len(), 12);
        assert_eq!(stats.faces_in, 6);
        assert_eq!(stats.triangles_out, 12);
        assert_eq!(stats.polygons_fan, 6);
        assert!(warnings.is_empty());
        assert!((area(&t) - 6.0).abs() < 1e-5);
        let center = Vec3::splat(0.5);
        for (p, n) in t.positions.iter().zip(&t.vertex_normals) {
            assert!((n.length() - 1.0).abs() < 1e-5);
            // Corner normals point away from the centre, into the corner's
            // octant (not exactly along the diagonal: a corner meets one or two
            // triangles of each face, so the three face normals weigh 1:1:2 or 1:2:2).
            let away = *p - center;
            assert!(n.dot(away.normalize()) > 0.8, "{n:?} vs {away:?}");
            assert!((0..3).all(|k| n[k] * away[k] > 0.0), "{n:?} vs {away:?}");
        }
    }

    #[test]
    fn bad_faces_are_counted_not_fatal() {
        let points = vec![
            Vec3::ZERO,
            Vec3::X,
            Vec3::Y,
            Vec3::new(2.0, 0.0, 0.0), // collinear with 0 and 1
            Vec3::new(f32::NAN, 0.0, 0.0),
            Vec3::new(5.0, 5.0, 5.0), // unused
        ];
        let m = Mesh {
            hole_indices: vec![1, 99],
            ..mesh(
                points,
                vec![3, 3, 2, -4, 3, 3, 3],
                vec![
                    0, 1, 2, // kept
                    0, 2, 1, // hole
                    0, 1, // too few
                    // negative count consumes nothing
                    0, 1, 3, // zero area
                    0, 0, 1, // repeated index: too few after merging
                    0, 1, 4, // NaN point
                ],
            )
        };
        let (t, stats, warnings) = triangulate(&m, grey()).unwrap();
        assert_eq!(t.triangles, vec![[0, 1, 2]]);
        assert_eq!(
            stats.faces_skipped,
            FacesSkipped {
                negative_count: 1,
                hole: 1,
                too_few_vertices: 2,
                non_finite_point: 1,
                degenerate: 1
            }
        );
        assert_eq!(stats.degenerate_triangles, 1);
        assert_eq!(stats.non_finite_points, 1);
        assert_eq!(t.vertex_normals[5], Vec3::ZERO);
        assert_eq!(t.vertex_normals[4], Vec3::ZERO);
        let attrs: Vec<_> = warnings.iter().filter_map(|w| w.attribute.clone()).collect();
        assert!(attrs.contains(&"points".to_string()));
        assert!(attrs.contains(&"holeIndices".to_string()));
        assert!(attrs.contains(&"faceVertexCounts".to_string()));
    }

    #[test]
    fn concave_polygon_is_ear_clipped() {
        // An L shape in a tilted plane, counter-clockwise about +z before tilting.
        let l = [(0., 0.), (2., 0.), (2., 1.), (1., 1.), (1., 2.), (0., 2.)];
        let tilt = glam::Quat::from_rotation_x(0.7) * glam::Quat::from_rotation_y(0.3);
        let points: Vec<Vec3> = l.iter().map(|&(x, y)| tilt * Vec3::new(x, y, 0.0)).collect();
        // Start the loop at the reflex vertex, where a fan would be wrong.
        let m = mesh(points, vec![6], vec![3, 4, 5, 0, 1, 2]);
        let (t, stats, _) = triangulate(&m, grey()).unwrap();
        assert_eq!(stats.polygons_ear_clipped, 1);
        assert_eq!(t.triangles.len(), 4);
        assert!((area(&t) - 3.0).abs() < 1e-5, "area {}", area(&t));
        assert!(all_facing(&t, tilt * Vec3::Z));
    }

    #[test]
    fn star_is_ear_clipped_with_its_exact_area() {
        // 10 points, alternating radii 2 and 1: concave at every inner vertex.
        let n = 10;
        let (outer, inner) = (2.0f32, 1.0f32);
        let points: Vec<Vec3> = (0..2 * n)
            .map(|k| {
                let a = k as f32 / (2 * n) as f32 * std::f32::consts::TAU;
                let r = if k % 2 == 0 { outer } else { inner };
                Vec3::new(r * a.cos(), 0.5, r * a.sin())
            })
            .collect();
        // Counter-clockwise about +z in (x, z) is clockwise about +y: the
        // polygon faces -y.
        let m = mesh(points, vec![2 * n], (0..2 * n).collect());
        let (t, stats, warnings) = triangulate(&m, grey()).unwrap();
        assert_eq!(stats.polygons_ear_clipped, 1);
        assert!(warnings.is_empty());
        assert_eq!(t.triangles.len(), 2 * n as usize - 2);
        let expected = n as f32 * outer * inner * (std::f32::consts::PI / n as f32).sin();
        assert!((area(&t) - expected).abs() < 1e-4, "{} vs {expected}", area(&t));
        assert!(all_facing(&t, -Vec3::Y));
    }

    #[test]
    fn convex_ngon_is_a_fan_and_self_intersecting_falls_back() {
        let n = 12;
        let points: Vec<Vec3> = (0..n)
            .map(|k| {
                let a = k as f32 / n as f32 * std::f32::consts::TAU;
                Vec3::new(a.cos(), a.sin(), 0.0)
            })
            .collect();
        let m = mesh(points.clone(), vec![n], (0..n).collect());
        let (t, stats, _) = triangulate(&m, grey()).unwrap();
        assert_eq!((stats.polygons_fan, t.triangles.len()), (1, 10));
        let expected = 0.5 * n as f32 * (std::f32::consts::TAU / n as f32).sin();
        assert!((area(&t) - expected).abs() < 1e-5);
        // A bow tie (self-intersecting): whatever split it gets, it must not
        // panic, and each input polygon is counted once.
        let bow = vec![Vec3::ZERO, Vec3::new(1.0, 1.0, 0.0), Vec3::X, Vec3::Y];
        let (t, stats, _) = triangulate(&mesh(bow, vec![4], vec![0, 1, 2, 3]), grey()).unwrap();
        assert_eq!(
            stats.polygons_fan + stats.polygons_ear_clipped + stats.polygons_ear_clip_failed,
            1
        );
        assert!(t.triangles.iter().flatten().all(|&i| i < 4));
    }

    #[test]
    fn albedo_by_interpolation() {
        let base = || {
            mesh(
                vec![Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::Y, Vec3::new(2.0, 0.0, 0.0)],
                vec![3, 3],
                vec![0, 1, 2, 1, 4, 2],
            )
        };
        let (r, g) = (Vec3::X, Vec3::Y);
        let with = |values: Vec<Vec3>, interpolation| Mesh {
            albedo: Some(Primvar { values, interpolation }),
            ..base()
        };
        let albedo = |m: Mesh| triangulate(&m, grey()).unwrap();

        let (t, _, w) = albedo(with(vec![r], Interpolation::Constant));
        assert!(w.is_empty());
        assert_eq!(t.vertex_albedo, vec![r; 5]);

        let (t, _, _) = albedo(with(vec![r, g], Interpolation::Uniform));
        assert_eq!(t.vertex_albedo[0], r);
        assert_eq!(t.vertex_albedo[1], (r + g) / 2.0);
        assert_eq!(t.vertex_albedo[3], grey(), "unused vertex gets the default");
        assert_eq!(t.vertex_albedo[4], g);

        let vals = vec![r, g, Vec3::Z, r, g];
        let (t, _, _) = albedo(with(vals.clone(), Interpolation::Vertex));
        assert_eq!(t.vertex_albedo, vals);

        let fv = vec![r, r, r, g, g, Vec3::Z];
        let (t, _, _) = albedo(with(fv, Interpolation::FaceVarying));
        assert_eq!(t.vertex_albedo[1], (r + g) / 2.0);
        assert_eq!(t.vertex_albedo[2], (r + Vec3::Z) / 2.0);

        let (t, _, w) = albedo(with(vec![r; 4], Interpolation::Vertex));
        assert_eq!(t.vertex_albedo, vec![grey(); 5]);
        assert_eq!(w.len(), 1);
        assert!(w[0].message.contains("found") || w[0].message.contains("4 values"), "{}", w[0].message);
        assert_eq!(w[0].attribute.as_deref(), Some("albedo"));

        // Found by tests/fuzz_usd.py: a diffuseColor of 1e30 made the bounce
        // overflow to inf in the GI. Outside [0, 1] is clamped, with a warning.
        let (t, _, w) = albedo(with(vec![Vec3::new(1e30, -2.0, 0.5)], Interpolation::Constant));
        assert_eq!(t.vertex_albedo, vec![Vec3::new(1.0, 0.0, 0.5); 5]);
        assert_eq!(w.len(), 1);
        assert!(w[0].message.contains("outside [0, 1]"), "{}", w[0].message);
    }

    mod properties {
        use super::*;
        use proptest::prelude::*;

        fn point() -> impl Strategy<Value = Vec3> {
            prop_oneof![
                8 => (-3i8..=3, -3i8..=3, -3i8..=3).prop_map(|(x, y, z)| Vec3::new(x as f32, y as f32, z as f32)),
                8 => (-3.0f32..3.0, -3.0f32..3.0, -3.0f32..3.0).prop_map(|(x, y, z)| Vec3::new(x, y, z)),
                1 => Just(Vec3::new(f32::NAN, 0.0, 0.0)),
                1 => Just(Vec3::new(0.0, f32::INFINITY, 0.0)),
            ]
        }

        proptest! {
            /// Whatever the faces, triangulation either fails with a typed
            /// error or gives valid, non-degenerate triangles and consistent counts.
            #[test]
            fn any_topology_is_handled(
                points in proptest::collection::vec(point(), 0..12),
                counts in proptest::collection::vec(-2i32..8, 0..8),
                seed in any::<u64>(),
                holes in proptest::collection::vec(-1i32..9, 0..3),
                corrupt in 0u8..4,
            ) {
                let n_points = points.len().max(1) as u64;
                let n_indices: i32 = counts.iter().map(|c| (*c).max(0)).sum();
                let mut rng = crate::bvh::tests::Rng(seed);
                let mut indices: Vec<i32> =
                    (0..n_indices).map(|_| (rng.next_u64() % n_points) as i32).collect();
                match corrupt {
                    0 => indices.push(0),
                    1 if !indices.is_empty() => indices[0] = n_points as i32,
                    _ => {}
                }
                let m = Mesh { hole_indices: holes, ..mesh(points.clone(), counts.clone(), indices.clone()) };
                match triangulate(&m, grey()) {
                    Err(MeshError::CountSumMismatch { sum, n_indices, .. }) => {
                        prop_assert_ne!(sum, n_indices as i64);
                    }
                    Err(MeshError::IndexOutOfRange { index, n_points, .. }) => {
                        prop_assert!(index < 0 || index as usize >= n_points);
                    }
                    Ok((t, stats, _)) => {
                        let s = &stats.faces_skipped;
                        prop_assert_eq!(
                            stats.faces_in,
                            stats.faces_triangulated + s.negative_count + s.hole
                                + s.too_few_vertices + s.non_finite_point + s.degenerate
                        );
                        prop_assert_eq!(stats.triangles_out, t.triangles.len());
                        prop_assert_eq!(t.vertex_normals.len(), points.len());
                        prop_assert_eq!(t.vertex_albedo.len(), points.len());
                        for &tri in &t.triangles {
                            prop_assert!(tri.iter().all(|&i| (i as usize) < points.len()));
                            prop_assert!(tri.iter().all(|&i| points[i as usize].is_finite()));
                            prop_assert!(!is_degenerate(&points, tri));
                        }
                        for n in &t.vertex_normals {
                            let l = n.length();
                            prop_assert!(l == 0.0 || (l - 1.0).abs() < 1e-4);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn large_convex_polygons_are_split_round_their_centre_for_the_gi() {
        // A 32-gon in z = 1 and a quad beside it.
        let n: i32 = 32;
        let mut points: Vec<Vec3> = (0..n).map(|k| {
            let a = std::f32::consts::TAU * k as f32 / n as f32;
            Vec3::new(a.cos(), a.sin(), 1.0)
        }).collect();
        points.extend([Vec3::new(2.0, 0.0, 1.0), Vec3::new(3.0, 0.0, 1.0), Vec3::new(3.0, 1.0, 1.0), Vec3::new(2.0, 1.0, 1.0)]);
        let mut indices: Vec<i32> = (0..n).collect();
        indices.extend([32, 33, 34, 35]);
        let m = mesh(points.clone(), vec![n, 4], indices);
        let (fan, fan_stats, _) = triangulate(&m, grey()).unwrap();
        let (gi, gi_stats, warnings) = triangulate_for_gi(&m, grey()).unwrap();
        assert!(warnings.is_empty());
        assert_eq!((fan.triangles.len(), fan_stats.polygons_poked), (30 + 2, 0));
        assert_eq!((gi.triangles.len(), gi_stats.polygons_poked, gi_stats.triangles_out), (32 + 2, 1, 34));
        // The mesh's points first, as they were, then the centre.
        assert_eq!(gi.positions.len(), points.len() + 1);
        assert_eq!(&gi.positions[..points.len()], &points[..]);
        assert!((gi.positions[points.len()] - Vec3::new(0.0, 0.0, 1.0)).length() < 1e-5);
        assert_eq!(&gi.vertex_normals[..points.len()], &fan.vertex_normals[..]);
        assert!((gi.vertex_normals[points.len()] - Vec3::Z).length() < 1e-6);
        assert_eq!(gi.vertex_albedo.len(), gi.positions.len());
        // The same surface, facing the same way.
        assert!((area(&gi) - area(&fan)).abs() < 1e-5 * area(&fan));
        assert!(all_facing(&gi, Vec3::Z));
        // The quad is split as before.
        assert_eq!(&gi.triangles[gi.triangles.len() - 2..], &fan.triangles[fan.triangles.len() - 2..]);
        // Every corner of the 32-gon is in two triangles (the fan: its first in 30).
        let uses = |t: &TriMesh, v: u32| t.triangles.iter().filter(|tri| tri.contains(&v)).count();
        assert_eq!(uses(&fan, 0), 30);
        assert!((0..n as u32).all(|v| uses(&gi, v) == 2));
        // The smallest angle at a corner of the 32-gon: about 84 degrees, not 5.6.
        let corner_angle = |t: &TriMesh| {
            t.triangles.iter().filter(|tri| tri.iter().all(|&v| v < n as u32 || v == 36)).flat_map(|tri| {
                (0..3).filter(|&i| tri[i] < n as u32).map(move |i| (tri[i], tri[(i + 1) % 3], tri[(i + 2) % 3]))
            }).map(|(a, b, c)| {
                let (a, b, c) = (t.positions[a as usize], t.positions[b as usize], t.positions[c as usize]);
                (b - a).angle_between(c - a).to_degrees()
            }).fold(f32::INFINITY, f32::min)
        };
        assert!(corner_angle(&fan) < 6.0 && corner_angle(&gi) > 80.0, "{} {}", corner_angle(&fan), corner_angle(&gi));
        // Pentagons are split so too; concave polygons are not.
        let penta: Vec<Vec3> = (0..5).map(|k| {
            let a = std::f32::consts::TAU * k as f32 / 5.0;
            Vec3::new(a.cos(), a.sin(), 0.0)
        }).collect();
        let (t, st, _) = triangulate_for_gi(&mesh(penta, vec![5], (0..5).collect()), grey()).unwrap();
        assert_eq!((t.triangles.len(), st.polygons_poked), (5, 1));
        let star: Vec<Vec3> = (0..10).map(|k| {
            let a = std::f32::consts::TAU * k as f32 / 10.0;
            let r = if k % 2 == 0 { 2.0 } else { 1.0 };
            Vec3::new(r * a.cos(), r * a.sin(), 0.0)
        }).collect();
        let (t, st, _) = triangulate_for_gi(&mesh(star, vec![10], (0..10).collect()), grey()).unwrap();
        assert_eq!((t.triangles.len(), st.polygons_poked, t.positions.len()), (8, 0, 10));
    }

    #[test]
    fn stats_serialize() {
        let (_, stats, _) = triangulate(&unit_cube(), grey()).unwrap();
        let json = serde_json::to_value(&stats).unwrap();
        assert_eq!(json["triangles_out"], 12);
        assert_eq!(json["faces_skipped"]["hole"], 0);
    }
}
