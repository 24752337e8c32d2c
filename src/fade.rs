//! Fade: hair points fade away as they approach a collision surface.
//!
//! *Tangled*'s hair GI (section 4): "the hair pointcloud fades away as it
//! approaches any other surface. This prevents overly dark occlusion at the
//! root of the hair and makes interpenetration problems less obvious."
//!
//! Each hair point gets the distance `d` to the nearest collision triangle
//! ([`TriangleBvh`]); a point inside a closed collision mesh counts as `d = 0`.
//! Its weight is `falloff(d / D)` for a fade distance `D`
//! ([`FadeParams::distance`]), 0 on the surface and 1 from `D` out. Points whose
//! weight is at most [`FadeParams::min_weight`] leave the cloud; the others
//! keep their weight in [`HairPoints::fade`] for the GI stage to scale their
//! occluding area and colour by.

use glam::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::bvh::TriangleBvh;
use crate::types::{HairPoints, Warning};

/// The default fade distance is this many mean hair widths (diameters).
///
/// A groom ~20 units across with widths 0.01–0.05 gets `D` = 0.2–1.0: the first
/// few percent of the hair's length off the scalp, the layer whose occlusion
/// the paper calls "overly dark", while the mid-lengths and ends are untouched.
pub const DEFAULT_WIDTH_MULTIPLE: f32 = 20.0;

/// Without usable widths, the default fade distance is this fraction of the
/// diagonal of the points' bounding box (0.35 for a 20 × 20 × 20 groom, in line
/// with [`DEFAULT_WIDTH_MULTIPLE`] for typical widths).
pub const DEFAULT_BBOX_FRACTION: f32 = 0.01;

/// Default [`FadeParams::min_weight`]: such a point adds at most a thousandth
/// of its occlusion, and with smoothstep it lies within 1.8% of `D` of the
/// surface, i.e. it is touching it up to the groom's modelling accuracy (and,
/// at the low end, f32 rounding of the distance: a point authored on a tilted
/// surface is ~1e-7 units off it).
pub const DEFAULT_MIN_WEIGHT: f32 = 1e-3;

/// The shape of the fade between the surface (`x = d / D = 0`) and `D` (`x = 1`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "camelCase")]
pub enum Falloff {
    /// `3x² − 2x³`: flat at both ends. At `D` the weight meets 1 with no kink,
    /// so the AO shows no contour line where the fade begins; at the surface
    /// it rises slowly, so the points nearest the skin (the cause of the dark
    /// roots) contribute least.
    #[default]
    Smoothstep,
    /// `6x⁵ − 15x⁴ + 10x³`: flat up to the second derivative; a thinner fade
    /// near the surface and a sharper middle.
    Smootherstep,
    /// `x`: kinks at both ends, visible as a band in smooth AO gradients.
    Linear,
}

impl Falloff {
    /// The weight at `x = d / D`, clamped to [0, 1]; NaN gives 0. Monotone
    /// non-decreasing, 0 at 0 and exactly 1 from 1 on.
    pub fn eval(self, x: f32) -> f32 {
        // Not `clamp`, which keeps NaN: max/min map NaN to 0 here.
        #[allow(clippy::manual_clamp)]
        let x = x.max(0.0).min(1.0);
        // The polynomials are point-symmetric about (0.5, 0.5); evaluating the
        // upper half as 1 - f(1 - x) keeps f32 rounding from making them dip
        // near 1.
        let half = |x: f32| match self {
            Self::Smoothstep => x * x * (3.0 - 2.0 * x),
            Self::Smootherstep => x * x * x * (x * (6.0 * x - 15.0) + 10.0),
            Self::Linear => x,
        };
        if x <= 0.5 {
            half(x)
        } else {
            1.0 - half(1.0 - x)
        }
    }
}

/// Knobs of the fade stage.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FadeParams {
    /// Fade distance `D`, scene units: points this far or farther from every
    /// collision surface keep weight 1. Must be finite and > 0.
    /// `None`: [`DEFAULT_WIDTH_MULTIPLE`] × the mean hair width, or without
    /// usable widths [`DEFAULT_BBOX_FRACTION`] × the points' bounding-box
    /// diagonal. Default `None`.
    pub distance: Option<f32>,
    /// The weight's shape between the surface and `D`. Default
    /// [`Falloff::Smoothstep`].
    pub falloff: Falloff,
    /// Points with weight at most this leave the cloud, in [0, 1). Default
    /// [`DEFAULT_MIN_WEIGHT`]. 0 keeps every point not on or inside a surface,
    /// however faint.
    pub min_weight: f32,
}

impl Default for FadeParams {
    fn default() -> Self {
        Self { distance: None, falloff: Falloff::Smoothstep, min_weight: DEFAULT_MIN_WEIGHT }
    }
}

/// Where the fade distance came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "camelCase")]
pub enum DistanceSource {
    /// [`FadeParams::distance`].
    Explicit,
    /// [`DEFAULT_WIDTH_MULTIPLE`] × the mean width.
    MeanWidth,
    /// [`DEFAULT_BBOX_FRACTION`] × the bounding-box diagonal.
    BoundingBox,
    /// Nothing to derive a distance from (no widths, all points at one
    /// place): `D = 0`, only points on or inside a surface fade.
    Degenerate,
}

/// What the fade stage did.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FadeStats {
    /// The fade distance `D` used, scene units.
    pub distance: f32,
    pub distance_source: DistanceSource,
    pub points_in: usize,
    /// Points kept in the cloud.
    pub points_out: usize,
    /// Points whose weight was at most `min_weight`: removed.
    pub faded_fully: usize,
    /// Kept points with weight below 1.
    pub faded_partially: usize,
    /// Mean weight of the kept points; `None` when none are kept.
    pub mean_weight: Option<f32>,
    /// Points inside a closed collision mesh (all faded fully).
    pub points_inside: usize,
    /// Points with a NaN or infinite position: left at weight 1.
    pub non_finite_points: usize,
    pub warnings: Vec<Warning>,
}

/// Fades `points` near the collision surfaces in `colliders` and drops the
/// fully faded ones; fills `points.fade` (overwriting any previous weights).
///
/// With no colliders every point keeps weight 1. Parallel over points; the
/// result does not depend on the thread count.
///
/// ```
/// use glam::Vec3;
/// use hairgi::{bvh::TriangleBvh, fade::{fade, FadeParams}, types::{HairPoints, TriMesh}};
/// let floor = TriMesh {
///     positions: vec![Vec3::new(-9.0, 0.0, -9.0), Vec3::new(9.0, 0.0, -9.0), Vec3::new(0.0, 0.0, 9.0)],
///     triangles: vec![[0, 2, 1]],
///     collide: true,
///     ..Default::default()
/// };
/// let mut points = HairPoints {
///     p: vec![Vec3::ZERO, Vec3::new(0.0, 0.5, 0.0), Vec3::new(0.0, 2.0, 0.0)],
///     ..Default::default()
/// };
/// let params = FadeParams { distance: Some(1.0), ..Default::default() };
/// let stats = fade(&mut points, &TriangleBvh::build(&[&floor]), &params);
/// assert_eq!(stats.faded_fully, 1); // the point on the floor left
/// assert_eq!(points.fade, vec![0.5, 1.0]); // smoothstep(0.5), untouched
/// ```
pub fn fade(points: &mut HairPoints, colliders: &TriangleBvh, params: &FadeParams) -> FadeStats {
    fade_with_progress(points, colliders, params, &crate::types::NoProgress)
}

/// [`fade`], telling `progress` the points done (`"fade"`, after every [`FADE_CHUNK`] points).
pub fn fade_with_progress(points: &mut HairPoints, colliders: &TriangleBvh, params: &FadeParams, progress: &dyn crate::types::Progress) -> FadeStats {
    let mut warnings = Vec::new();
    let (distance, distance_source) = fade_distance(points, params, &mut warnings);
    let mut min_weight = params.min_weight;
    if !(0.0..1.0).contains(&min_weight) {
        warnings.push(Warning {
            prim: String::new(),
            attribute: Some("min_weight".into()),
            curve: None,
            message: format!(
                "min_weight {min_weight} is outside [0, 1); using {DEFAULT_MIN_WEIGHT}"
            ),
        });
        min_weight = DEFAULT_MIN_WEIGHT;
    }

    let any_closed = colliders.any_closed();
    // Queries run in Morton order, so that neighbouring queries walk the same
    // BVH nodes (a large speed-up when the points come shuffled); each result
    // depends on its point only, so the order changes nothing else.
    let order = if colliders.is_empty() { Vec::new() } else { crate::spatial::morton_order(&points.p) };
    let done = std::sync::atomic::AtomicUsize::new(0);
    let total = order.len();
    let query = Query { colliders, any_closed, distance, falloff: params.falloff };
    // Chunks of the Morton order, each walked in order with the last fully
    // searched point as its anchor (see `Query::coherent`); each result
    // depends on its point only, so neither the chunks nor the thread count
    // change anything.
    let in_order: Vec<(f32, bool)> = order
        .par_chunks(FADE_CHUNK)
        .flat_map_iter(|chunk| {
            let mut anchor = None;
            let mut scratch = Vec::new();
            let out: Vec<(f32, bool)> = chunk.iter().map(|&i| query.coherent(points.p[i as usize], &mut anchor, &mut scratch)).collect();
            let d = done.fetch_add(chunk.len(), std::sync::atomic::Ordering::Relaxed) + chunk.len();
            progress.update("fade", d, total);
            out
        })
        .collect();
    // (weight, inside) per point, in the cloud's order.
    let mut per_point = vec![(1.0f32, false); points.len()];
    for (&i, &r) in order.iter().zip(&in_order) {
        per_point[i as usize] = r;
    }

    let points_in = points.len();
    let non_finite_points = points.p.iter().filter(|p| !p.is_finite()).count();
    if non_finite_points > 0 {
        warnings.push(Warning {
            prim: String::new(),
            attribute: Some("p".into()),
            curve: None,
            message: format!("{non_finite_points} hair points are NaN or infinite; left at weight 1"),
        });
    }
    let keep: Vec<bool> = per_point.iter().map(|&(w, _)| w > min_weight).collect();
    let points_inside = per_point.iter().filter(|&&(_, inside)| inside).count();
    let mut weight_sum = 0.0f64;
    let mut faded_partially = 0;
    for (&(w, _), &k) in per_point.iter().zip(&keep) {
        if k {
            weight_sum += w as f64;
            faded_partially += usize::from(w < 1.0);
        }
    }
    points.fade = per_point.iter().map(|&(w, _)| w).collect();
    points.retain_rows(&keep);
    let points_out = points.len();
    if points_in > 0 && points_out == 0 && points_inside < points_in {
        // Legitimate only when the hair really lies on the meshes; a derived
        // distance larger than the groom (huge widths) does this silently.
        warnings.push(Warning {
            prim: String::new(),
            attribute: Some("distance".into()),
            curve: None,
            message: format!(
                "every hair point faded out ({} inside a mesh, the rest within the fade distance {distance} ({distance_source:?})); set fade.distance if that is not meant",
                points_inside
            ),
        });
    }

    FadeStats {
        distance,
        distance_source,
        points_in,
        points_out,
        faded_fully: points_in - points_out,
        faded_partially,
        mean_weight: (points_out > 0).then(|| (weight_sum / points_out as f64) as f32),
        points_inside,
        non_finite_points,
        warnings,
    }
}

/// Points per chunk of the Morton order walked by one thread with one anchor.
const FADE_CHUNK: usize = 4096;

/// The fade's per-point question: (weight, inside a closed mesh).
struct Query<'a> {
    colliders: &'a TriangleBvh,
    any_closed: bool,
    /// `D`.
    distance: f32,
    falloff: Falloff,
}

/// A point searched in full, whose per-mesh distances bound those of the
/// points near it: the point, and per mesh (distance, inside).
struct Anchor {
    p: Vec3,
    per_mesh: Vec<(f32, bool)>,
}

impl Query<'_> {
    /// The weight and inside flag of `p`, searched in full.
    fn plain(&self, p: Vec3) -> (f32, bool) {
        let colliders = self.colliders;
        let distance = self.distance;
        if colliders.is_empty() || !p.is_finite() {
            return (1.0, false);
        }
        let (d, inside) = if self.any_closed {
            let (hit, inside) = colliders.closest_point_and_inside(p);
            (hit.map_or(f32::INFINITY, |h| h.distance), inside)
        } else {
            // No inside to find: only distances under D matter (D = 0:
            // only contact, which a bound of 0 would exclude).
            let hit = if distance > 0.0 {
                colliders.closest_point_within(p, distance)
            } else {
                colliders.closest_point(p)
            };
            (hit.map_or(f32::INFINITY, |h| h.distance), false)
        };
        let weight = if inside {
            0.0
        } else if distance > 0.0 {
            self.falloff.eval(d / distance)
        } else if d > 0.0 {
            1.0
        } else {
            0.0
        };
        (weight, inside)
    }

    /// [`plain`](Self::plain)'s answer, found with little or no search when
    /// `p` is well off every surface and near `anchor`, the last point
    /// searched in full (`scratch`: its per-mesh answers, reused).
    ///
    /// A point `r` from the anchor is at least `d_k - r` from mesh `k`, where
    /// `d_k` is the anchor's distance to it. When that is at least `D` (with a
    /// margin far above f32 rounding) for every mesh, `plain` gives weight 1
    /// outside every closed mesh and 0 inside one; and since the segment from
    /// the anchor to `p` meets no surface, `p` is inside mesh `k` exactly when
    /// the anchor is. Failing that, a search bounded by `D` that finds
    /// nothing near `p` does the same when the two empty balls overlap. Both
    /// points are then well off every surface, where the pseudo-normal test
    /// classes them correctly (only points within rounding distance of a
    /// surface can be classed either way), so the answer is `plain`'s, bit
    /// for bit. Otherwise `p` is searched in full and becomes the anchor.
    fn coherent(&self, p: Vec3, anchor: &mut Option<Anchor>, scratch: &mut Vec<(f32, bool)>) -> (f32, bool) {
        if self.colliders.is_empty() || !p.is_finite() {
            return (1.0, false);
        }
        let need = self.distance * (1.0 + ANCHOR_MARGIN);
        if let Some(a) = anchor.as_ref() {
            let r = a.p.distance(p);
            let scale = a.p.abs().max_element().max(p.abs().max_element());
            let slack = r * ANCHOR_REL_EPS + scale * ANCHOR_REL_EPS;
            if r.is_finite() && a.per_mesh.iter().all(|&(d, _)| d - r - slack > need + slack) {
                let inside = a.per_mesh.iter().any(|&(_, inside)| inside);
                return (if inside { 0.0 } else { 1.0 }, inside);
            }
            // Nothing within `need + slack` of `p` either: the two empty
            // balls overlap (`r` short of the sum of their radii), so the
            // anchor and `p` are on the same side of every surface, and the
            // anchor is no nearer than D / 2 to any (classed correctly); `p` is then
            // at least D off every surface, as above.
            if r.is_finite()
                && a.per_mesh.iter().all(|&(d, _)| d > 0.5 * need + 100.0 * slack && r + slack < d + need)
                && self.colliders.closest_point_within(p, need + 2.0 * slack).is_none()
            {
                let inside = a.per_mesh.iter().any(|&(_, inside)| inside);
                return (if inside { 0.0 } else { 1.0 }, inside);
            }
        }
        let answer = self.plain(p);
        self.colliders.per_mesh_distance_and_inside(p, scratch);
        match anchor {
            Some(a) => {
                a.p = p;
                a.per_mesh.clone_from(scratch);
            }
            None => *anchor = Some(Anchor { p, per_mesh: scratch.clone() }),
        }
        answer
    }
}

/// Relative margin on `D` for [`Query::coherent`]'s shortcut.
const ANCHOR_MARGIN: f32 = 0.01;
/// Relative rounding allowance, of the coordinates' size, for the same.
const ANCHOR_REL_EPS: f32 = 1e-5;

/// The fade distance `D` and where it came from; an unusable explicit
/// distance gives a warning and the default.
fn fade_distance(
    points: &HairPoints,
    params: &FadeParams,
    warnings: &mut Vec<Warning>,
) -> (f32, DistanceSource) {
    if let Some(d) = params.distance {
        if d.is_finite() && d > 0.0 {
            return (d, DistanceSource::Explicit);
        }
        warnings.push(Warning {
            prim: String::new(),
            attribute: Some("distance".into()),
            curve: None,
            message: format!("fade distance {d} is not a positive finite number; using the default"),
        });
    }
    // Sequential f64 sums: the same answer on any thread count.
    let (sum, n) = points
        .width
        .iter()
        .filter(|w| w.is_finite() && **w > 0.0)
        .fold((0.0f64, 0usize), |(s, n), &w| (s + w as f64, n + 1));
    if n > 0 {
        let d = DEFAULT_WIDTH_MULTIPLE * (sum / n as f64) as f32;
        if d.is_finite() && d > 0.0 {
            return (d, DistanceSource::MeanWidth);
        }
    }
    let (lo, hi) = points
        .p
        .iter()
        .filter(|p| p.is_finite())
        .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), &p| (lo.min(p), hi.max(p)));
    let diagonal = (hi - lo).length();
    let d = DEFAULT_BBOX_FRACTION * diagonal;
    if d.is_finite() && d > 0.0 {
        (d, DistanceSource::BoundingBox)
    } else {
        (0.0, DistanceSource::Degenerate)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bvh::tests::{cube, torus, Rng};
    use crate::types::TriMesh;

    /// The plane z = 0 as two triangles, ±half wide: an open mesh.
    fn plane(half: f32) -> TriMesh {
        TriMesh {
            name: "/ground".into(),
            positions: vec![
                Vec3::new(-half, -half, 0.0),
                Vec3::new(half, -half, 0.0),
                Vec3::new(half, half, 0.0),
                Vec3::new(-half, half, 0.0),
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            vertex_normals: vec![Vec3::Z; 4],
            vertex_albedo: vec![Vec3::splat(0.18); 4],
            collide: true,
        }
    }

    /// A cloud with every column filled, row i tagged by `curve = i`.
    fn cloud(p: Vec<Vec3>) -> HairPoints {
        let n = p.len();
        HairPoints {
            width: vec![0.02; n],
            area: vec![0.1; n],
            color: vec![Vec3::ONE; n],
            prim: vec![0; n],
            curve: (0..n as u32).collect(),
            u: vec![0.5; n],
            normal: vec![Vec3::Z; n],
            tangent: vec![Vec3::X; n],
            length: vec![0.1; n],
            own_area: vec![],
            fade: vec![],
            id: vec![],
            p,
        }
    }

    /// Random walks (the coherent case) and scattered points, through
    /// closed and open meshes, on, near, inside and far from them.
    fn walk_points(rng: &mut Rng, n: usize) -> Vec<Vec3> {
        let mut p = Vec::with_capacity(n);
        let mut x = rng.vec3(-4.0, 4.0);
        for k in 0..n {
            if k % 500 == 0 {
                x = rng.vec3(-4.0, 4.0);
            }
            let step = [0.002, 0.02, 0.2][k % 3];
            x += rng.vec3(-step, step);
            p.push(if k % 97 == 0 { rng.vec3(-6.0, 6.0) } else { x });
        }
        // Exactly on a face and on a vertex of the cube below.
        p.push(Vec3::new(0.25, 0.1, 1.0));
        p.push(Vec3::new(1.0, 1.0, 1.0));
        p.push(Vec3::NAN);
        p
    }

    #[test]
    fn coherent_queries_match_plain_bit_for_bit() {
        let meshes = [
            torus(2.0, 0.6, 24, 12, Vec3::new(0.5, 0.0, 0.0)),
            cube(Vec3::new(-1.0, -1.0, -1.0), Vec3::new(1.0, 1.0, 1.0)),
            plane(3.0),
        ];
        let mut rng = Rng(0xfade);
        let points = walk_points(&mut rng, 20_000);
        for (set, d) in [(&[0, 1, 2][..], 0.3), (&[0, 1][..], 0.05), (&[2][..], 0.3), (&[2][..], 0.0), (&[0, 2][..], 0.0), (&[1][..], 1.5)] {
            let chosen: Vec<&TriMesh> = set.iter().map(|&k| &meshes[k]).collect();
            let bvh = TriangleBvh::build(&chosen);
            for falloff in [Falloff::Smoothstep, Falloff::Smootherstep, Falloff::Linear] {
                let q = Query { colliders: &bvh, any_closed: bvh.any_closed(), distance: d, falloff };
                let (mut anchor, mut scratch) = (None, Vec::new());
                let mut shortcuts = 0;
                for &p in &points {
                    let before = anchor.as_ref().map(|a: &Anchor| a.p);
                    let got = q.coherent(p, &mut anchor, &mut scratch);
                    let want = q.plain(p);
                    assert_eq!((got.0.to_bits(), got.1), (want.0.to_bits(), want.1), "meshes {set:?}, D {d}, point {p}");
                    shortcuts += usize::from(p.is_finite() && before.is_some() && anchor.as_ref().map(|a| a.p) == before);
                }
                // The shortcut is taken (the test checks it, not only the search).
                assert!(shortcuts > points.len() / 4, "{shortcuts} shortcuts of {}", points.len());
            }
        }
    }

    fn explicit(d: f32) -> FadeParams {
        FadeParams { distance: Some(d), ..Default::default() }
    }

    #[test]
    fn falloffs_are_monotone_from_0_to_1() {
        for f in [Falloff::Smoothstep, Falloff::Smootherstep, Falloff::Linear] {
            assert_eq!(f.eval(0.0), 0.0);
            assert_eq!(f.eval(1.0), 1.0);
            assert_eq!(f.eval(7.0), 1.0);
            assert_eq!(f.eval(-1.0), 0.0);
            assert_eq!(f.eval(f32::NAN), 0.0);
            let mut prev = 0.0;
            for k in 1..=1000 {
                let w = f.eval(k as f32 / 1000.0);
                // Strictly increasing until f32 rounds it to 1.
                assert!(w > prev || w == 1.0, "{f:?} not increasing at {k}");
                prev = w;
            }
        }
        assert_eq!(Falloff::Smoothstep.eval(0.5), 0.5);
    }

    #[test]
    fn on_surface_is_0_far_is_1_and_monotone_between() {
        let ground = plane(10.0);
        let bvh = TriangleBvh::build(&[&ground]);
        let d = 0.5;
        // Heights from the surface to twice D, and below the (open) plane.
        let heights: Vec<f32> = (0..=40).map(|k| k as f32 * d / 20.0).collect();
        let mut p: Vec<Vec3> = heights.iter().map(|&h| Vec3::new(1.0, 2.0, h)).collect();
        p.extend(heights.iter().map(|&h| Vec3::new(-3.0, 1.0, -h)));
        let mut points = cloud(p);
        let stats = fade(&mut points, &bvh, &explicit(d));
        // The two points exactly on the plane left; nothing is inside an open mesh.
        assert_eq!(stats.faded_fully, 2);
        assert_eq!(stats.points_inside, 0);
        assert_eq!(points.len(), 80);
        assert_eq!(points.fade.len(), 80);
        for side in [&points.fade[..40], &points.fade[40..]] {
            for k in 0..40 {
                let h = heights[k + 1];
                assert!((side[k] - Falloff::Smoothstep.eval(h / d)).abs() < 1e-6);
                if h >= d {
                    assert_eq!(side[k], 1.0);
                } else {
                    assert!(k + 1 == 40 || side[k] < side[k + 1], "not increasing at {k}");
                }
            }
        }
        // Rows stay aligned: curve tags of the kept rows, in order.
        let expected: Vec<u32> = (1..41).chain(42..82).collect();
        assert_eq!(points.curve, expected);
        assert_eq!(stats.faded_partially, 2 * 19);
    }

    #[test]
    fn inside_a_closed_box_is_0() {
        let b = cube(Vec3::splat(-2.0), Vec3::splat(2.0));
        let bvh = TriangleBvh::build(&[&b]);
        let p = vec![
            Vec3::ZERO,                 // deep inside: 2 units from every wall, D = 0.5
            Vec3::new(1.9, 0.0, 0.0),   // just inside a wall
            Vec3::new(1.95, 1.95, 1.95), // just inside a corner
            Vec3::new(2.1, 0.0, 0.0),   // just outside
            Vec3::new(3.0, 3.0, 3.0),   // far outside
        ];
        let mut points = cloud(p);
        let stats = fade(&mut points, &bvh, &explicit(0.5));
        assert_eq!(stats.points_inside, 3);
        assert_eq!(stats.faded_fully, 3);
        assert_eq!(points.curve, vec![3, 4]);
        assert!((points.fade[0] - Falloff::Smoothstep.eval(0.2)).abs() < 1e-5);
        assert_eq!(points.fade[1], 1.0);
    }

    #[test]
    fn triangulated_usd_cube_fades_and_drops_inside_points() {
        // A USD-style cube: 6 quads, counter-clockwise seen from outside.
        let points = (0..8)
            .map(|i| Vec3::new((i & 1) as f32, ((i >> 1) & 1) as f32, ((i >> 2) & 1) as f32) * 4.0)
            .collect();
        let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let usd = crate::types::Mesh {
            name: "/body".into(),
            points,
            face_vertex_counts: vec![4; 6],
            face_vertex_indices: quads.iter().flatten().copied().collect(),
            hole_indices: vec![],
            albedo: None,
            collide: true,
        };
        let (tri, _, _) = crate::mesh::triangulate(&usd, Vec3::splat(0.18)).unwrap();
        let bvh = TriangleBvh::colliders(&[tri]);
        assert!(bvh.is_closed(0));
        let mut points = cloud(vec![
            Vec3::splat(2.0),           // centre: 2 from every wall
            Vec3::new(2.0, 2.0, 4.1),   // 0.1 above the top
            Vec3::new(2.0, 2.0, 3.9),   // 0.1 below the top, inside
            Vec3::new(2.0, 2.0, 5.0),   // far above
        ]);
        let stats = fade(&mut points, &bvh, &explicit(0.4));
        assert_eq!(stats.points_inside, 2);
        assert_eq!(points.curve, vec![1, 3]);
        assert!((points.fade[0] - Falloff::Smoothstep.eval(0.25)).abs() < 1e-5);
        assert_eq!(points.fade[1], 1.0);
    }

    #[test]
    fn no_colliders_leaves_points_untouched() {
        let mut rng = Rng(2);
        let p: Vec<Vec3> = (0..100).map(|_| rng.vec3(-1.0, 1.0)).collect();
        let mut points = cloud(p);
        let before = points.clone();
        let stats = fade(&mut points, &TriangleBvh::build(&[]), &FadeParams::default());
        assert_eq!(points.fade, vec![1.0; 100]);
        points.fade.clear();
        assert_eq!(points, before);
        assert_eq!((stats.points_out, stats.faded_partially, stats.mean_weight), (100, 0, Some(1.0)));
    }

    #[test]
    fn deterministic_on_1_and_2_threads_and_no_nan() {
        let mut rng = Rng(9);
        let t = torus(3.0, 1.0, 40, 20, Vec3::ZERO);
        let ground = plane(6.0);
        let mut p: Vec<Vec3> = (0..20_000).map(|_| rng.vec3(-5.0, 5.0)).collect();
        // Points exactly on vertices and edges, and a NaN.
        p.extend(t.positions.iter().take(50).copied());
        p.extend(t.positions.windows(2).take(50).map(|w| (w[0] + w[1]) * 0.5));
        p.push(Vec3::new(f32::NAN, 0.0, 0.0));
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let bvh = TriangleBvh::build(&[&t, &ground]);
                let mut points = cloud(p.clone());
                let stats = fade(&mut points, &bvh, &FadeParams::default());
                (points, serde_json::to_string(&stats).unwrap())
            })
        };
        let (one, stats_one) = run(1);
        let (two, stats_two) = run(2);
        // Compare bits: the NaN point is not equal to itself.
        let bits = |h: &HairPoints| -> (Vec<[u32; 3]>, Vec<u32>, Vec<u32>) {
            (
                h.p.iter().map(|p| p.to_array().map(f32::to_bits)).collect(),
                h.fade.iter().map(|w| w.to_bits()).collect(),
                h.curve.clone(),
            )
        };
        assert!(bits(&one) == bits(&two), "1 and 2 threads differ");
        assert_eq!(stats_one, stats_two);
        assert!(one.fade.iter().all(|w| w.is_finite() && *w > DEFAULT_MIN_WEIGHT && *w <= 1.0));
        let stats: serde_json::Value = serde_json::from_str(&stats_one).unwrap();
        assert_eq!(stats["non_finite_points"], 1);
        assert_eq!(stats["distance_source"], "meanWidth");
        assert!(stats["points_inside"].as_u64().unwrap() > 1000);
        assert!(stats["faded_partially"].as_u64().unwrap() > 100);
    }

    #[test]
    fn morton_order_is_a_permutation_that_groups_neighbours() {
        let mut rng = Rng(4);
        let mut p: Vec<Vec3> = (0..1000).map(|_| rng.vec3(0.0, 1.0)).collect();
        p[10] = Vec3::NAN;
        // Bounds exactly [0, 1]³, so the octants split at 0.5.
        p[0] = Vec3::ZERO;
        p[1] = Vec3::ONE;
        let order = crate::spatial::morton_order(&p);
        let mut sorted = order.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..1000).collect::<Vec<u32>>());
        assert_eq!(*order.last().unwrap(), 10);
        // The first and second octants come first and second.
        let octant = |q: Vec3| (q.x >= 0.5) as u32 | ((q.y >= 0.5) as u32) << 1 | ((q.z >= 0.5) as u32) << 2;
        let octants: Vec<u32> = order[..999].iter().map(|&i| octant(p[i as usize])).collect();
        assert!(octants.windows(2).all(|w| w[0] <= w[1]));
    }

    #[test]
    fn default_distance_comes_from_widths_then_bounds() {
        let mut w = Vec::new();
        let mut points = cloud(vec![Vec3::ZERO, Vec3::new(20.0, 0.0, 0.0)]);
        points.width = vec![0.01, 0.03];
        let (d, source) = fade_distance(&points, &FadeParams::default(), &mut w);
        assert_eq!(source, DistanceSource::MeanWidth);
        assert!((d - 20.0 * 0.02).abs() < 1e-6, "{d}");
        points.width.clear();
        let (d, source) = fade_distance(&points, &FadeParams::default(), &mut w);
        assert_eq!(source, DistanceSource::BoundingBox);
        assert!((d - 0.01 * 20.0).abs() < 1e-6, "{d}");
        let mut single = cloud(vec![Vec3::ONE]);
        single.width.clear();
        assert_eq!(fade_distance(&single, &FadeParams::default(), &mut w).1, DistanceSource::Degenerate);
        assert!(w.is_empty());
        assert_eq!(fade_distance(&points, &explicit(-1.0), &mut w).1, DistanceSource::BoundingBox);
        assert_eq!(w.len(), 1);
        assert_eq!(w[0].attribute.as_deref(), Some("distance"));
    }

    #[test]
    fn degenerate_distance_fades_only_contact() {
        let ground = plane(5.0);
        let bvh = TriangleBvh::build(&[&ground]);
        // Inside a face, where the distance to the plane z = 0 is exact.
        let mut points = cloud(vec![Vec3::new(1.0, 2.0, 0.0); 2]);
        points.width.clear();
        let stats = fade(&mut points, &bvh, &FadeParams::default());
        assert_eq!((stats.distance_source, stats.points_out), (DistanceSource::Degenerate, 0));
        let mut points = cloud(vec![Vec3::new(1.0, 2.0, 1e-3); 2]);
        points.width.clear();
        let stats = fade(&mut points, &bvh, &FadeParams::default());
        assert_eq!((stats.points_out, points.fade.clone()), (2, vec![1.0, 1.0]));
    }

    #[test]
    fn min_weight_drops_faint_points() {
        let ground = plane(5.0);
        let bvh = TriangleBvh::build(&[&ground]);
        let d = 1.0;
        let mut points = cloud((1..=10).map(|k| Vec3::new(0.0, 0.0, k as f32 * 0.1)).collect());
        let params = FadeParams { min_weight: Falloff::Smoothstep.eval(0.35), ..explicit(d) };
        let stats = fade(&mut points, &bvh, &params);
        assert_eq!(stats.faded_fully, 3);
        assert!(points.fade.iter().all(|&w| w > params.min_weight));
        let bad = FadeParams { min_weight: 1.0, ..explicit(d) };
        let stats = fade(&mut cloud(vec![Vec3::Z]), &bvh, &bad);
        assert_eq!(stats.warnings.len(), 1);
    }

    #[test]
    fn all_faded_is_a_warning() {
        let ground = plane(5.0);
        let bvh = TriangleBvh::build(&[&ground]);
        let mut points = cloud((1..=10).map(|k| Vec3::new(0.0, 0.0, k as f32 * 0.1)).collect());
        let stats = fade(&mut points, &bvh, &explicit(0.5));
        assert!(stats.points_out > 0 && stats.warnings.is_empty());
        // Huge widths make the derived distance far larger than the groom.
        let mut points = cloud((1..=10).map(|k| Vec3::new(0.0, 0.0, k as f32 * 0.1)).collect());
        points.width = vec![1000.0; points.len()];
        let stats = fade(&mut points, &bvh, &FadeParams::default());
        assert_eq!(stats.points_out, 0);
        assert_eq!(stats.warnings.len(), 1);
        assert!(stats.warnings[0].message.contains("every hair point faded out"));
    }

    #[test]
    fn params_serde() {
        let p: FadeParams = serde_json::from_str("{}").unwrap();
        assert_eq!((p.distance, p.falloff, p.min_weight), (None, Falloff::Smoothstep, DEFAULT_MIN_WEIGHT));
        let p: FadeParams = serde_json::from_str(r#"{"distance": 0.3, "falloff": "linear"}"#).unwrap();
        assert_eq!((p.distance, p.falloff), (Some(0.3), Falloff::Linear));
        assert!(serde_json::from_str::<FadeParams>(r#"{"distanse": 0.3}"#).is_err());
    }
}
