//! Choose curves and sample points on them: the hair point cloud.
//!
//! As on *Tangled* (poster §3): bake "10 to 20% of the final render hair
//! curves", chosen "randomly (but consistently across frames)", and on each
//! "approximately 1 point for every 3 pixels on screen".
//!
//! Two steps:
//!
//! - [`plan`], once, at the reference frame: which curves, and at which curve
//!   parameters `u`. The choice is a seeded hash of (seed, prim name, curve
//!   identity), so it is the same on every frame, every run and any thread
//!   count. The `u`s are spaced evenly in screen length through the camera.
//! - [`bake`], at any frame: evaluates the planned `(curve, u)` pairs on that
//!   frame's curves, so the points slide with the hair and never pop.
//!
//! # Point density
//!
//! Each chosen curve is cut into [`SUBSTEPS_PER_SEGMENT`] chords per segment
//! (re-cut finer, [`CHORDS_PER_SAMPLE`] chords per sample, where a segment
//! holds many samples).
//! A chord whose both ends are in front of the camera and inside the guard
//! band (the image enlarged by [`GUARD_BAND`] of its size on every side)
//! counts `pixel length / pixels_per_point` samples; any other chord (behind
//! the camera, far off-screen, or no camera at all) counts
//! `world length / spacing`. The curve gets `n = max(1, round(total))` points
//! (at most [`MAX_POINTS_PER_CURVE`]) at the centres of `n` pieces of equal
//! count, i.e. of equal screen arc length where the curve is on screen. The
//! guard band keeps a curve passing just beside the camera (where projected
//! lengths explode) from receiving millions of points.
//!
//! # Area
//!
//! Each point stands for the hair area of the piece of curve around it:
//!
//! `area = width(u) × arc_length(piece at this frame) / (n_chosen / n_valid)`
//!
//! where the piece of point `j` runs from the midpoint (in `u`) with its
//! previous point to the midpoint with its next one (from 0 before the first
//! and to 1 after the last), so a curve's pieces cover it exactly once, and
//! `n_chosen / n_valid` is the fraction of the prim's valid curves chosen at
//! the reference frame (forced curve included). Dividing by it makes the
//! decimated cloud occlude as much as the full hair: summed over a prim,
//! the areas estimate `Σ width × length` over all its valid curves. Arc
//! lengths are measured at the baked frame, so stretched hair occludes more.
//!
//! # Degenerate curves
//!
//! A chosen curve of zero length (all CVs equal up to f32 rounding,
//! [`COINCIDENT_CVS_REL`]) at the reference frame gets one point at `u = ½`;
//! at a baked frame where its length is zero (or not finite) it has no area to stand for, so its points are skipped and counted
//! in [`BakeStats::curves_degenerate`]. No NaN or infinity reaches the output:
//! any row with a non-finite value is dropped and counted
//! ([`BakeStats::points_non_finite`]).

use std::collections::HashMap;

use glam::{Vec2, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::curves::CurveSet;
use crate::rng::{splitmix64, unit_f64};
use crate::types::{Camera, HairPoints, Warning};

/// Chords per curve segment when measuring screen length in [`plan`].
pub const SUBSTEPS_PER_SEGMENT: usize = 16;
/// Chords per curve segment (or part of one) when measuring the arc length a
/// point stands for in [`bake`].
pub const ARC_SUBSTEPS: usize = 8;
/// Guard band around the image, as a fraction of its size on each side:
/// projected points farther out are measured in world space.
pub const GUARD_BAND: f32 = 0.5;
/// Chords per expected sample when a segment is re-cut (see [`plan`]).
pub const CHORDS_PER_SAMPLE: f64 = 4.0;
/// Upper bound of chords per segment after re-cutting.
pub const MAX_SUBSTEPS_PER_SEGMENT: usize = 4096;
/// Upper bound of points on one curve (a safety net for tiny spacings).
pub const MAX_POINTS_PER_CURVE: usize = 100_000;
/// Width in pixels of the virtual image that frames the whole hair when the
/// world spacing is derived (see [`BakeParams::spacing`]).
pub const VIRTUAL_IMAGE_PX: f32 = 1920.0;

/// Knobs of the bake. All have defaults; JSON may give any subset.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BakeParams {
    /// Fraction of each prim's valid curves to bake, in [0, 1]. Default 0.15
    /// (the poster bakes 10–20 %). At least one curve per prim with a valid
    /// curve is always baked.
    pub curve_fraction: f32,
    /// Screen distance between consecutive points along a curve, in pixels
    /// (> 0). Default 3.0 (the poster's "1 point for every 3 pixels").
    pub pixels_per_point: f32,
    /// World distance between consecutive points, in scene units (> 0), used
    /// where there is no screen length: no camera, or the part of a curve
    /// behind the camera or outside the guard band. `None` (the default):
    /// `pixels_per_point × d / 1920`, with `d` the diagonal of the bounding
    /// box of all valid CVs of all prims at the reference frame, i.e. the
    /// density of a 1920-pixel-wide image framing the whole hair.
    pub spacing: Option<f32>,
    /// Seed of the curve choice. Default 0. Changing it chooses other curves.
    pub seed: u64,
    /// Hair diameter, scene units (>= 0), for prims without usable widths.
    /// Default 0.01: about 100 µm in a centimetre scene (the usual unit of
    /// character grooms), a typical rendered hair width.
    pub default_width: f32,
    /// Hair albedo, linear RGB (each in [0, 1]), for prims without a usable
    /// `displayColor`. Default 0.18 grey: a neutral mid reflectance that
    /// invents no hue for the colour bleeding.
    pub default_color: Vec3,
}

impl Default for BakeParams {
    fn default() -> Self {
        Self {
            curve_fraction: 0.15,
            pixels_per_point: 3.0,
            spacing: None,
            seed: 0,
            default_width: 0.01,
            default_color: Vec3::splat(0.18),
        }
    }
}

impl BakeParams {
    /// Replaces out-of-range values by usable ones, saying so.
    fn sanitized(&self) -> (Self, Vec<Warning>) {
        let defaults = Self::default();
        let mut p = self.clone();
        let mut warnings = Vec::new();
        let mut warn = |field: &str, message: String| {
            warnings.push(Warning {
                prim: String::new(),
                attribute: Some(format!("bake.{field}")),
                curve: None,
                message,
            });
        };
        if !(0.0..=1.0).contains(&p.curve_fraction) {
            let clamped = if p.curve_fraction > 1.0 { 1.0 } else { 0.0 };
            warn("curve_fraction", format!("{} is outside [0, 1]; {clamped} used", p.curve_fraction));
            p.curve_fraction = clamped;
        }
        if !(p.pixels_per_point.is_finite() && p.pixels_per_point > 0.0) {
            warn("pixels_per_point", format!("{} is not > 0; {} used", p.pixels_per_point, defaults.pixels_per_point));
            p.pixels_per_point = defaults.pixels_per_point;
        }
        if let Some(s) = p.spacing {
            if !(s.is_finite() && s > 0.0) {
                warn("spacing", format!("{s} is not > 0; derived from the hair instead"));
                p.spacing = None;
            }
        }
        if !(p.default_width.is_finite() && p.default_width >= 0.0) {
            warn("default_width", format!("{} is not >= 0; {} used", p.default_width, defaults.default_width));
            p.default_width = defaults.default_width;
        }
        if !p.default_color.is_finite() {
            warn("default_color", format!("{} is not finite; {} used", p.default_color, defaults.default_color));
            p.default_color = defaults.default_color;
        }
        p.default_color = p.default_color.max(Vec3::ZERO);
        (p, warnings)
    }
}

/// 64-bit FNV-1a of a byte string.
fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xCBF2_9CE4_8422_2325, |h, &b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3))
}

/// The stable selection hash of a curve: splitmix64 over (seed, FNV-1a of
/// the prim name, curve identity). Independent of the platform, the run and
/// the thread count.
pub fn selection_hash(seed: u64, prim: &str, identity: u64) -> u64 {
    let h = splitmix64(seed);
    let h = splitmix64(h ^ fnv1a64(prim.as_bytes()));
    splitmix64(h ^ identity)
}

/// The selection hash mapped to [0, 1) (top 53 bits, [`unit_f64`]).
pub fn selection_value(seed: u64, prim: &str, identity: u64) -> f64 {
    unit_f64(selection_hash(seed, prim, identity))
}

/// One chosen curve and where its points go.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannedCurve {
    /// [`CurveSet::identity`] of the curve.
    pub identity: u64,
    /// Curve parameters of its points, ascending, in (0, 1).
    pub u: Vec<f32>,
}

/// The plan of one prim.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PrimPlan {
    /// Prim path; how [`bake`] finds the prim at other frames.
    pub name: String,
    /// Curves of the prim at the reference frame, valid or not.
    pub n_curves: usize,
    /// Valid curves at the reference frame.
    pub n_valid: usize,
    /// The curve chosen because the hash chose none: the valid curve with the
    /// smallest selection hash (the first the hash would take as
    /// `curve_fraction` grows).
    pub forced: Option<u64>,
    /// Chosen curves of zero length at the reference frame (one point each).
    pub degenerate: usize,
    /// Chosen curves whose point count hit [`MAX_POINTS_PER_CURVE`].
    pub capped: usize,
    /// Chosen curves, by ascending curve index at the reference frame.
    pub curves: Vec<PlannedCurve>,
}

impl PrimPlan {
    /// The ids of the prim's samples: the first id of each planned curve.
    ///
    /// Samples are numbered 0, 1, … in plan order (planned curves by
    /// ascending curve index at the reference frame, then ascending `u`), so
    /// sample `j` of `curves[k]` has id `first_ids()[k] + j`. The plan is fixed
    /// at the reference frame, so an id names the same (curve identity, `u`)
    /// on every frame and in every run with that plan.
    pub fn first_ids(&self) -> Vec<u64> {
        let mut next = 0u64;
        self.curves
            .iter()
            .map(|c| {
                let first = next;
                next += c.u.len() as u64;
                first
            })
            .collect()
    }

    /// `n_chosen / n_valid` at the reference frame (0 for no valid curve).
    pub fn chosen_fraction(&self) -> f64 {
        if self.n_valid == 0 {
            0.0
        } else {
            self.curves.len() as f64 / self.n_valid as f64
        }
    }
}

/// Which curves to bake and at which `u`, fixed at the reference frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BakePlan {
    /// One per input prim, in input order.
    pub prims: Vec<PrimPlan>,
    /// The world spacing used, scene units (given or derived).
    pub spacing: f32,
    /// The camera used, if any (its name).
    pub camera: Option<String>,
    /// Parameters that were out of range and what was used instead.
    pub warnings: Vec<Warning>,
}

impl BakePlan {
    /// Points the plan places per frame (before filtering).
    pub fn n_points(&self) -> usize {
        self.prims.iter().flat_map(|p| p.curves.iter()).map(|c| c.u.len()).sum()
    }
}

/// Counts of one [`bake`] call.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct BakeStats {
    /// Prims at this frame.
    pub prims: usize,
    /// Prims at this frame that the plan does not know (not baked).
    pub prims_not_in_plan: usize,
    /// Planned prims absent at this frame.
    pub prims_missing: usize,
    /// Curves at this frame over all prims, valid or not.
    pub curves_total: usize,
    /// Valid curves at this frame.
    pub curves_valid: usize,
    /// Curves the plan chose.
    pub curves_chosen: usize,
    /// Chosen curves that produced points.
    pub curves_baked: usize,
    /// Chosen curves absent or invalid at this frame (their prim absent included).
    pub curves_missing: usize,
    /// Chosen curves of zero (or non-finite) length at this frame: skipped.
    pub curves_degenerate: usize,
    /// Rows written.
    pub points_out: usize,
    /// Rows dropped because a value was not finite.
    pub points_non_finite: usize,
    /// Baked prims without usable widths (default width used).
    pub prims_default_width: usize,
    /// Baked prims without usable displayColor (default colour used).
    pub prims_default_color: usize,
}

/// World spacing: the given one, or derived from the hair's bounding box.
fn world_spacing(sets: &[CurveSet], params: &BakeParams) -> f32 {
    if let Some(s) = params.spacing {
        return s;
    }
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for set in sets {
        for i in (0..set.n_curves()).filter(|&i| set.is_valid(i)) {
            for &p in set.cvs(i) {
                lo = lo.min(p);
                hi = hi.max(p);
            }
        }
    }
    let diagonal = (hi - lo).length();
    let s = params.pixels_per_point * diagonal / VIRTUAL_IMAGE_PX;
    // No valid CV, or all at one place: every curve is degenerate and the
    // spacing is never used for a non-zero length.
    if s.is_finite() && s > 0.0 {
        s
    } else {
        1.0
    }
}

/// Pixel position if in front of the camera and inside the guard band.
fn project_guarded(camera: &Camera, p: Vec3) -> Option<Vec2> {
    let q = camera.project(p)?;
    let [w, h] = camera.resolution;
    let (w, h) = (w as f32, h as f32);
    let inside = q.x >= -GUARD_BAND * w
        && q.x <= (1.0 + GUARD_BAND) * w
        && q.y >= -GUARD_BAND * h
        && q.y <= (1.0 + GUARD_BAND) * h;
    inside.then_some(q)
}

/// Relative tolerance under which a curve's CVs count as one point: their
/// bounding-box diagonal at most this times their largest coordinate
/// magnitude, i.e. equal up to a few f32 roundings.
pub const COINCIDENT_CVS_REL: f32 = 4.0 * f32::EPSILON;

/// `true` when all CVs of curve `i` are one point (up to f32 rounding): the
/// curve has zero length whatever its basis. Evaluated lengths of such a
/// curve are rounding noise, so they are not trusted.
fn is_point_curve(set: &CurveSet, i: usize) -> bool {
    let cvs = set.cvs(i);
    let (mut lo, mut hi) = (cvs[0], cvs[0]);
    for &p in cvs {
        lo = lo.min(p);
        hi = hi.max(p);
    }
    let scale = lo.abs().max(hi.abs()).max_element();
    (hi - lo).length() <= COINCIDENT_CVS_REL * scale
}

/// Chord ends `(u, count so far)` of one segment, `n_chords` chords.
/// `prev` is the position and guarded projection at the segment start.
#[allow(clippy::too_many_arguments)]
fn measure_segment(
    set: &CurveSet,
    i: usize,
    k: usize,
    n_chords: usize,
    prev: (Vec3, Option<Vec2>),
    camera: Option<&Camera>,
    pixels_per_point: f32,
    spacing: f32,
    out: &mut Vec<(f32, f64)>,
) -> (Vec3, Option<Vec2>) {
    let n_segs = set.segment_count(i) as f64;
    let (mut prev_p, mut prev_q) = prev;
    let mut total = 0.0f64;
    let mut eval = set.positions(i);
    for c in 1..=n_chords {
        let u = ((k as f64 + c as f64 / n_chords as f64) / n_segs) as f32;
        let p = eval.at(u);
        let q = camera.and_then(|cam| project_guarded(cam, p));
        let count = match (prev_q, q) {
            (Some(a), Some(b)) => a.distance(b) / pixels_per_point,
            _ => p.distance(prev_p) / spacing,
        };
        if count.is_finite() {
            total += count as f64;
        }
        out.push((u, total));
        prev_p = p;
        prev_q = q;
    }
    (prev_p, prev_q)
}

/// Sample parameters of one curve: equal "sample count" pieces (see module doc).
/// Returns the `u`s, whether the curve is degenerate, whether it was capped.
fn sample_curve(
    set: &CurveSet,
    i: usize,
    camera: Option<&Camera>,
    pixels_per_point: f32,
    spacing: f32,
) -> (Vec<f32>, bool, bool) {
    if is_point_curve(set, i) {
        return (vec![0.5], true, false);
    }
    let n_segs = set.segment_count(i);
    // Chord ends along the whole curve: parameter and cumulative count.
    let mut grid: Vec<(f32, f64)> = Vec::with_capacity(n_segs * SUBSTEPS_PER_SEGMENT + 1);
    grid.push((0.0, 0.0));
    let p0 = set.position(i, 0.0);
    let mut prev = (p0, camera.and_then(|c| project_guarded(c, p0)));
    let mut total = 0.0f64;
    let mut chords = Vec::with_capacity(SUBSTEPS_PER_SEGMENT);
    for k in 0..n_segs {
        chords.clear();
        let end = measure_segment(set, i, k, SUBSTEPS_PER_SEGMENT, prev, camera, pixels_per_point, spacing, &mut chords);
        // A segment holding many samples is re-cut so that each chord holds
        // at most 1/CHORDS_PER_SAMPLE of a sample: within a chord the count is
        // taken as linear in u, which perspective makes only approximately so.
        let seg_count = chords.last().map_or(0.0, |c| c.1);
        let wanted = (seg_count * CHORDS_PER_SAMPLE).ceil();
        let end = if wanted > SUBSTEPS_PER_SEGMENT as f64 {
            chords.clear();
            let n = (wanted as usize).min(MAX_SUBSTEPS_PER_SEGMENT);
            measure_segment(set, i, k, n, prev, camera, pixels_per_point, spacing, &mut chords)
        } else {
            end
        };
        grid.extend(chords.iter().map(|&(u, c)| (u, total + c)));
        total += chords.last().map_or(0.0, |c| c.1);
        prev = end;
    }
    if !(total > 0.0 && total.is_finite()) {
        return (vec![0.5], true, false);
    }
    let wanted = total.round().max(1.0);
    let capped = wanted > MAX_POINTS_PER_CURVE as f64;
    let n = if capped { MAX_POINTS_PER_CURVE } else { wanted as usize };
    let mut us = Vec::with_capacity(n);
    let mut c = 0usize; // chord grid[c]..grid[c+1] holds the current target
    for j in 0..n {
        let target = (j as f64 + 0.5) / n as f64 * total;
        while c + 2 < grid.len() && grid[c + 1].1 <= target {
            c += 1;
        }
        let ((ua, a), (ub, b)) = (grid[c], grid[c + 1]);
        let frac = if b > a { ((target - a) / (b - a)).clamp(0.0, 1.0) } else { 0.5 };
        us.push((ua as f64 + frac * (ub - ua) as f64) as f32);
    }
    (us, false, capped)
}

/// Chooses curves and places points on them, at the reference frame.
///
/// `sets` are the frame's prims, in frame order; `camera` the render camera
/// (`None`: world spacing everywhere). See the module doc for the density rule.
///
/// ```
/// use glam::Vec3;
/// use hairgi::{bake, curves, types::*};
/// let hair = HairCurves {
///     name: "/Hair".into(),
///     curve_type: CurveType::Linear,
///     basis: CurveBasis::Bezier,
///     wrap: CurveWrap::Nonperiodic,
///     curve_vertex_counts: vec![2],
///     points: vec![Vec3::ZERO, Vec3::new(10.0, 0.0, 0.0)],
///     widths: None,
///     display_color: None,
///     curve_ids: None,
/// };
/// let (set, _) = curves::validate(hair).unwrap();
/// let params = bake::BakeParams { spacing: Some(0.5), ..Default::default() };
/// let plan = bake::plan(&[set], None, &params);
/// // The prim's only curve is baked (forced if the hash did not choose it),
/// // with a point every 0.5 units.
/// assert_eq!(plan.prims[0].curves[0].u.len(), 20);
/// ```
pub fn plan(sets: &[CurveSet], camera: Option<&Camera>, params: &BakeParams) -> BakePlan {
    let (params, warnings) = params.sanitized();
    let spacing = world_spacing(sets, &params);
    let fraction = params.curve_fraction as f64;
    let prims = sets
        .iter()
        .map(|set| {
            let name = set.name();
            // Valid curves whose hash maps below the fraction; and the one
            // with the smallest hash, forced in if none is chosen.
            let mut chosen: Vec<usize> = Vec::new();
            let mut best: Option<(u64, usize)> = None;
            for i in (0..set.n_curves()).filter(|&i| set.is_valid(i)) {
                let h = selection_hash(params.seed, name, set.identity(i));
                if unit_f64(h) < fraction {
                    chosen.push(i);
                }
                if best.is_none_or(|(bh, _)| h < bh) {
                    best = Some((h, i));
                }
            }
            let mut forced = None;
            if chosen.is_empty() {
                if let Some((_, i)) = best {
                    chosen.push(i);
                    forced = Some(set.identity(i));
                }
            }
            let sampled: Vec<(PlannedCurve, bool, bool)> = chosen
                .par_iter()
                .map(|&i| {
                    let (u, degenerate, capped) = sample_curve(set, i, camera, params.pixels_per_point, spacing);
                    (PlannedCurve { identity: set.identity(i), u }, degenerate, capped)
                })
                .collect();
            PrimPlan {
                name: name.to_string(),
                n_curves: set.n_curves(),
                n_valid: set.n_valid(),
                forced,
                degenerate: sampled.iter().filter(|s| s.1).count(),
                capped: sampled.iter().filter(|s| s.2).count(),
                curves: sampled.into_iter().map(|s| s.0).collect(),
            }
        })
        .collect();
    BakePlan { prims, spacing, camera: camera.map(|c| c.name.clone()), warnings }
}

/// Arc length of curve `i` between parameters `a <= b`, by chords.
pub(crate) fn arc_length(set: &CurveSet, i: usize, a: f32, b: f32) -> f64 {
    let n_segs = set.segment_count(i) as f32;
    let mut length = 0.0f64;
    let mut x = a;
    let mut eval = set.positions(i);
    while x < b {
        // Next segment boundary after x (or b).
        let next = (((x * n_segs).floor() + 1.0) / n_segs).min(b);
        let next = if next > x { next } else { b };
        let mut p = eval.at(x);
        for s in 1..=ARC_SUBSTEPS {
            let q = eval.at(x + (next - x) * s as f32 / ARC_SUBSTEPS as f32);
            length += p.distance(q) as f64;
            p = q;
        }
        x = next;
    }
    length
}

/// What one planned curve gave at this frame: its rows and how many were
/// dropped as non-finite; `None`: degenerate (zero length), skipped.
type CurveOut = Option<(HairPoints, usize)>;

/// One job of [`bake`]: a planned curve found at this frame.
struct Job<'a> {
    prim: usize,
    curve: usize,
    u: &'a [f32],
    fraction: f64,
    /// Id of the curve's first sample ([`PrimPlan::first_ids`]).
    first_id: u64,
}

/// Evaluates the plan at one frame: a point per planned `(curve, u)`.
///
/// Prims are found by name, curves by identity. Output rows are ordered by
/// prim (frame order), then curve index, then `u`, for any thread count.
/// `normal` and `fade` are left empty.
pub fn bake(sets: &[CurveSet], plan: &BakePlan, params: &BakeParams) -> (HairPoints, BakeStats, Vec<Warning>) {
    bake_with_progress(sets, plan, params, &crate::types::NoProgress)
}

/// [`bake`], telling `progress` the curves baked (`"bake"`, about a hundred updates).
pub fn bake_with_progress(
    sets: &[CurveSet],
    plan: &BakePlan,
    params: &BakeParams,
    progress: &dyn crate::types::Progress,
) -> (HairPoints, BakeStats, Vec<Warning>) {
    let (params, mut warnings) = params.sanitized();
    let mut stats = BakeStats { prims: sets.len(), ..Default::default() };
    let mut plan_by_name: HashMap<&str, &PrimPlan> = HashMap::new();
    for p in &plan.prims {
        plan_by_name.entry(p.name.as_str()).or_insert(p);
    }
    stats.curves_chosen = plan.prims.iter().map(|p| p.curves.len()).sum();
    let mut present: HashMap<&str, usize> = HashMap::new();
    let mut jobs: Vec<Job> = Vec::new();
    for (si, set) in sets.iter().enumerate() {
        stats.curves_total += set.n_curves();
        stats.curves_valid += set.n_valid();
        if present.insert(set.name(), si).is_some() {
            warnings.push(Warning {
                prim: set.name().to_string(),
                attribute: None,
                curve: None,
                message: "a second prim of this name at this frame; only the first is baked".into(),
            });
            continue;
        }
        let Some(pp) = plan_by_name.get(set.name()) else {
            stats.prims_not_in_plan += 1;
            warnings.push(Warning {
                prim: set.name().to_string(),
                attribute: None,
                curve: None,
                message: "prim not in the bake plan (absent at the reference frame); not baked".into(),
            });
            continue;
        };
        let fraction = pp.chosen_fraction();
        let mut found: Vec<(usize, &[f32], u64)> = Vec::with_capacity(pp.curves.len());
        let mut missing: Vec<u64> = Vec::new();
        for (c, first_id) in pp.curves.iter().zip(pp.first_ids()) {
            match set.curve_index(c.identity) {
                Some(i) if set.is_valid(i) => found.push((i, c.u.as_slice(), first_id)),
                _ => missing.push(c.identity),
            }
        }
        if !missing.is_empty() {
            stats.curves_missing += missing.len();
            let shown: Vec<String> = missing.iter().take(10).map(|id| id.to_string()).collect();
            warnings.push(Warning {
                prim: set.name().to_string(),
                attribute: None,
                curve: None,
                message: format!(
                    "{} planned curve(s) missing or invalid at this frame (identities {}{}); their points are skipped",
                    missing.len(),
                    shown.join(", "),
                    if missing.len() > shown.len() { ", …" } else { "" }
                ),
            });
        }
        if !found.is_empty() {
            if set.widths_interpolation().is_none() {
                stats.prims_default_width += 1;
            }
            if set.color_interpolation().is_none() {
                stats.prims_default_color += 1;
            }
        }
        found.sort_by_key(|&(i, _, _)| i);
        jobs.extend(found.into_iter().map(|(curve, u, first_id)| Job { prim: si, curve, u, fraction, first_id }));
    }
    for pp in &plan.prims {
        if !present.contains_key(pp.name.as_str()) {
            stats.prims_missing += 1;
            stats.curves_missing += pp.curves.len();
            warnings.push(Warning {
                prim: pp.name.clone(),
                attribute: None,
                curve: None,
                message: format!("planned prim absent at this frame; its {} curve(s) are skipped", pp.curves.len()),
            });
        }
    }

    let done = std::sync::atomic::AtomicUsize::new(0);
    let step = (jobs.len() / 100).max(1);
    let outs: Vec<CurveOut> = jobs
        .par_iter()
        .map(|job| {
            let out = bake_curve(&sets[job.prim], job, &params);
            let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            if d.is_multiple_of(step) || d == jobs.len() {
                progress.update("bake", d, jobs.len());
            }
            out
        })
        .collect();

    let mut points = HairPoints::default();
    for (out, job) in outs.into_iter().zip(&jobs) {
        match out {
            None => {
                stats.curves_degenerate += 1;
                if stats.curves_degenerate <= crate::report::MAX_LISTED {
                    warnings.push(Warning {
                        prim: sets[job.prim].name().to_string(),
                        attribute: Some("points".into()),
                        curve: Some(job.curve),
                        message: "curve of zero length at this frame (its CVs coincide): no points baked".into(),
                    });
                }
            }
            Some((p, dropped)) => {
                stats.points_non_finite += dropped;
                if p.is_empty() {
                    continue;
                }
                stats.curves_baked += 1;
                points.append(p);
            }
        }
    }
    stats.points_out = points.len();
    (points, stats, warnings)
}

fn bake_curve(set: &CurveSet, job: &Job, params: &BakeParams) -> CurveOut {
    let (i, us) = (job.curve, job.u);
    if is_point_curve(set, i) {
        return None;
    }
    let n = us.len();
    // Piece boundaries: 0, midpoints, 1.
    let mut bounds = Vec::with_capacity(n + 1);
    bounds.push(0.0f32);
    bounds.extend(us.windows(2).map(|w| 0.5 * (w[0] + w[1])));
    bounds.push(1.0);
    let lengths: Vec<f64> = bounds.windows(2).map(|b| arc_length(set, i, b[0], b[1])).collect();
    let total: f64 = lengths.iter().sum();
    if !(total > 0.0 && total.is_finite()) {
        return None;
    }
    let mut out = HairPoints::default();
    let mut dropped = 0;
    for (j, &u) in us.iter().enumerate() {
        let p = set.position(i, u);
        let width = set.width(i, u).unwrap_or(params.default_width);
        let color = set.color(i, u).unwrap_or(params.default_color);
        let area = (width as f64 * lengths[j] / job.fraction) as f32;
        let tangent = set.tangent(i, u).normalize_or_zero();
        let length = lengths[j] as f32;
        if !(p.is_finite() && width.is_finite() && area.is_finite() && color.is_finite() && u.is_finite() && length.is_finite()) {
            dropped += 1;
            continue;
        }
        out.p.push(p);
        out.width.push(width);
        out.area.push(area);
        out.color.push(color);
        out.prim.push(job.prim as u32);
        out.curve.push(i as u32);
        out.u.push(u);
        out.tangent.push(if tangent.is_finite() { tangent } else { Vec3::ZERO });
        out.length.push(length);
        out.id.push(job.first_id + j as u64);
    }
    Some((out, dropped))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::curves::validate;
    use crate::types::{CurveBasis, CurveType, CurveWrap, HairCurves, Interpolation, Primvar};
    use glam::Mat4;

    fn prim(name: &str, t: CurveType, b: CurveBasis, counts: Vec<i32>, points: Vec<Vec3>) -> HairCurves {
        HairCurves {
            name: name.into(),
            curve_type: t,
            basis: b,
            wrap: CurveWrap::Nonperiodic,
            curve_vertex_counts: counts,
            points,
            widths: None,
            display_color: None,
            curve_ids: None,
        }
    }

    /// `n` straight parallel linear curves of length `len` along +x, spaced in y.
    fn straight_lines(name: &str, n: usize, len: f32) -> HairCurves {
        let points = (0..n)
            .flat_map(|i| {
                let y = i as f32 * 0.1;
                [Vec3::new(0.0, y, 0.0), Vec3::new(len, y, 0.0)]
            })
            .collect();
        prim(name, CurveType::Linear, CurveBasis::Bezier, vec![2; n], points)
    }

    /// A wavy cubic B-spline prim; `phase` moves the CVs as animation would.
    fn wavy_prim(name: &str, n_curves: usize, n_cvs: usize, phase: f32) -> HairCurves {
        let mut points = Vec::with_capacity(n_curves * n_cvs);
        for c in 0..n_curves {
            let root = Vec3::new((c % 50) as f32 * 0.2, 0.0, (c / 50) as f32 * 0.2);
            for k in 0..n_cvs {
                let s = k as f32 * 0.1;
                points.push(root + Vec3::new((s * 3.0 + phase + c as f32).sin() * 0.2, -s, (s * 2.0 + phase).cos() * 0.1));
            }
        }
        let mut h = prim(name, CurveType::Cubic, CurveBasis::Bspline, vec![n_cvs as i32; n_curves], points);
        h.widths = Some(Primvar { values: vec![0.02; n_curves], interpolation: Interpolation::Uniform });
        h
    }

    fn camera() -> Camera {
        // At (0, 0, 10) looking down −z; 60° vertical field of view, 960 × 540.
        let view = Mat4::look_at_rh(Vec3::new(0.0, 0.0, 10.0), Vec3::ZERO, Vec3::Y);
        let proj = Mat4::perspective_rh_gl(60f32.to_radians(), 960.0 / 540.0, 0.1, 100.0);
        Camera { name: "/cam".into(), clip_from_local: proj * view, resolution: [960, 540] }
    }

    fn sets(hairs: Vec<HairCurves>) -> Vec<CurveSet> {
        hairs.into_iter().map(|h| validate(h).unwrap().0).collect()
    }

    fn assert_all_finite(pts: &HairPoints) {
        assert!(pts.p.iter().all(|p| p.is_finite()));
        assert!(pts.width.iter().all(|w| w.is_finite() && *w >= 0.0));
        assert!(pts.area.iter().all(|a| a.is_finite() && *a >= 0.0));
        assert!(pts.color.iter().all(|c| c.is_finite()));
        assert!(pts.u.iter().all(|u| (0.0..=1.0).contains(u)));
        assert!(pts.normal.is_empty() && pts.fade.is_empty());
        let n = pts.len();
        assert!([pts.width.len(), pts.area.len(), pts.color.len(), pts.prim.len(), pts.curve.len(), pts.u.len()]
            .iter()
            .all(|&l| l == n));
    }

    /// Every float compared by its bits.
    fn bits(pts: &HairPoints) -> Vec<u32> {
        let mut v = Vec::new();
        for p in &pts.p {
            v.extend([p.x.to_bits(), p.y.to_bits(), p.z.to_bits()]);
        }
        for c in &pts.color {
            v.extend([c.x.to_bits(), c.y.to_bits(), c.z.to_bits()]);
        }
        v.extend(pts.width.iter().map(|x| x.to_bits()));
        v.extend(pts.area.iter().map(|x| x.to_bits()));
        v.extend(pts.u.iter().map(|x| x.to_bits()));
        v.extend(&pts.prim);
        v.extend(&pts.curve);
        v
    }

    #[test]
    fn chosen_fraction_is_about_the_parameter() {
        let s = sets(vec![straight_lines("/groom/a", 10_000, 1.0)]);
        let params = BakeParams { spacing: Some(0.25), ..Default::default() };
        let plan = plan(&s, None, &params);
        let f = plan.prims[0].chosen_fraction();
        assert!((f - 0.15).abs() <= 0.02, "fraction {f}");
        assert_eq!(plan.prims[0].forced, None);
        // Other seeds choose other curves, at the same rate.
        let other = super::plan(&s, None, &BakeParams { seed: 7, ..params.clone() });
        assert!((other.prims[0].chosen_fraction() - 0.15).abs() <= 0.02);
        assert_ne!(other.prims[0].curves, plan.prims[0].curves);
    }

    #[test]
    fn selection_is_stable_across_frames_and_thread_counts() {
        let params = BakeParams::default();
        let frame0 = sets(vec![wavy_prim("/a", 400, 12, 0.0), wavy_prim("/b", 300, 8, 0.0)]);
        let frame1 = sets(vec![wavy_prim("/a", 400, 12, 0.8), wavy_prim("/b", 300, 8, 0.8)]);
        let cam = camera();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let plan0 = plan(&frame0, Some(&cam), &params);
                let plan1 = plan(&frame1, Some(&cam), &params);
                let (pts, stats, warnings) = bake(&frame1, &plan0, &params);
                (plan0, plan1, pts, stats, warnings)
            })
        };
        let (plan0, plan1, pts1, stats1, w1) = run(1);
        let (plan0b, _, pts2, stats2, _) = run(2);
        // Same curves at both frames (the u's differ: screen length changed).
        for (a, b) in plan0.prims.iter().zip(&plan1.prims) {
            let ids = |p: &PrimPlan| p.curves.iter().map(|c| c.identity).collect::<Vec<_>>();
            assert_eq!(ids(a), ids(b));
            assert!(!a.curves.is_empty());
        }
        assert_eq!(plan0, plan0b);
        assert!(w1.is_empty(), "{w1:?}");
        assert_eq!(stats1, stats2);
        assert_eq!(bits(&pts1), bits(&pts2));
        assert!(pts1.len() > 100);
        assert_all_finite(&pts1);
        // Ordered by prim, then curve, then u.
        for k in 1..pts1.len() {
            let a = (pts1.prim[k - 1], pts1.curve[k - 1], pts1.u[k - 1]);
            let b = (pts1.prim[k], pts1.curve[k], pts1.u[k]);
            assert!(a.0 < b.0 || (a.0 == b.0 && (a.1 < b.1 || (a.1 == b.1 && a.2 < b.2))), "{a:?} {b:?}");
        }
    }

    #[test]
    fn one_point_per_three_pixels_for_a_straight_curve() {
        // A straight line receding in depth: equal screen steps are unequal
        // world steps, so this checks the spacing is measured on screen.
        let a = Vec3::new(-3.0, -1.0, 2.0);
        let b = Vec3::new(3.0, 1.0, -6.0);
        let s = sets(vec![prim("/one", CurveType::Linear, CurveBasis::Bezier, vec![2], vec![a, b])]);
        let cam = camera();
        let (qa, qb) = (cam.project(a).unwrap(), cam.project(b).unwrap());
        let len_px = qa.distance(qb); // a straight line projects to a straight line
        let plan = plan(&s, Some(&cam), &BakeParams::default());
        let us = &plan.prims[0].curves[0].u;
        assert_eq!(us.len(), (len_px / 3.0).round() as usize, "len_px {len_px}");
        let step = len_px / us.len() as f32;
        let q: Vec<Vec2> = us.iter().map(|&u| cam.project(s[0].position(0, u)).unwrap()).collect();
        for w in q.windows(2) {
            assert!((w[0].distance(w[1]) - step).abs() < 0.02 * step, "{} vs {step}", w[0].distance(w[1]));
        }
        // Half a step from each end.
        assert!((q[0].distance(qa) - 0.5 * step).abs() < 0.02 * step);
        // World steps are unequal (perspective): the far end has longer ones.
        let p: Vec<Vec3> = us.iter().map(|&u| s[0].position(0, u)).collect();
        assert!(p[p.len() - 1].distance(p[p.len() - 2]) > 1.5 * p[1].distance(p[0]));
    }

    #[test]
    fn behind_the_camera_and_no_camera_use_world_spacing() {
        // Entirely behind the camera (z > 10), 10 units long.
        let s = sets(vec![prim(
            "/behind",
            CurveType::Linear,
            CurveBasis::Bezier,
            vec![2],
            vec![Vec3::new(0.0, 0.0, 12.0), Vec3::new(10.0, 0.0, 12.0)],
        )]);
        let params = BakeParams { spacing: Some(0.5), ..Default::default() };
        assert_eq!(plan(&s, Some(&camera()), &params).prims[0].curves[0].u.len(), 20);
        assert_eq!(plan(&s, None, &params).prims[0].curves[0].u.len(), 20);
        // Derived spacing: the bounding-box diagonal is 10, so 3 × 10 / 1920.
        let derived = plan(&s, None, &BakeParams::default());
        assert!((derived.spacing - 3.0 * 10.0 / 1920.0).abs() < 1e-6);
        assert_eq!(derived.prims[0].curves[0].u.len(), 640);
    }

    #[test]
    fn area_sums_to_width_times_length_over_fraction() {
        let mut h = straight_lines("/lines", 200, 4.0);
        h.widths = Some(Primvar { values: vec![0.05], interpolation: Interpolation::Constant });
        let s = sets(vec![h]);
        let params = BakeParams { spacing: Some(0.3), ..Default::default() };
        let plan = plan(&s, None, &params);
        let fraction = plan.prims[0].chosen_fraction();
        assert!(fraction > 0.0 && fraction < 1.0);
        let (pts, stats, _) = bake(&s, &plan, &params);
        assert_eq!(stats.curves_baked, plan.prims[0].curves.len());
        for c in 0..200u32 {
            let area: f64 = (0..pts.len()).filter(|&k| pts.curve[k] == c).map(|k| pts.area[k] as f64).sum();
            if area > 0.0 {
                let expect = 0.05 * 4.0 / fraction;
                assert!((area - expect).abs() < 1e-4 * expect, "curve {c}: {area} vs {expect}");
            }
        }
        // Over the prim: Σ width × length over all 200 curves.
        let total: f64 = pts.area.iter().map(|&a| a as f64).sum();
        assert!((total - 200.0 * 0.05 * 4.0).abs() < 1e-3 * total);
        // Stretch the hair at a later frame: the same points cover twice the area.
        let s2 = sets(vec![{
            let mut h = straight_lines("/lines", 200, 8.0);
            h.widths = Some(Primvar { values: vec![0.05], interpolation: Interpolation::Constant });
            h
        }]);
        let (pts2, _, _) = bake(&s2, &plan, &params);
        assert_eq!(pts2.len(), pts.len());
        let total2: f64 = pts2.area.iter().map(|&a| a as f64).sum();
        assert!((total2 - 2.0 * total).abs() < 1e-3 * total2);
    }

    #[test]
    fn nan_curve_is_dropped_and_never_baked() {
        let mut h = straight_lines("/nan", 3, 2.0);
        h.points[3].x = f32::NAN; // curve 1
        let (set, warnings) = validate(h).unwrap();
        assert_eq!(warnings.len(), 1);
        assert_eq!(warnings[0].curve, Some(1));
        let s = vec![set];
        let params = BakeParams { curve_fraction: 1.0, spacing: Some(0.5), ..Default::default() };
        let plan = plan(&s, None, &params);
        let ids: Vec<u64> = plan.prims[0].curves.iter().map(|c| c.identity).collect();
        assert_eq!(ids, vec![0, 2]);
        let (pts, stats, _) = bake(&s, &plan, &params);
        assert!(pts.curve.iter().all(|&c| c != 1));
        assert_eq!(stats.curves_baked, 2);
        assert_eq!(stats.points_out, 8);
        assert_all_finite(&pts);
    }

    #[test]
    fn single_curve_prim_gets_its_curve() {
        let s = sets(vec![straight_lines("/solo", 1, 1.0), straight_lines("/solo2", 1, 1.0)]);
        let params = BakeParams { curve_fraction: 0.0, ..Default::default() };
        let plan = plan(&s, None, &params);
        for p in &plan.prims {
            assert_eq!(p.curves.len(), 1);
            assert_eq!(p.forced, Some(0));
        }
        // A prim with several curves but none chosen by the hash: the one
        // with the smallest hash is forced.
        let s = sets(vec![straight_lines("/few", 5, 1.0)]);
        let plan = super::plan(&s, None, &params);
        let min = (0..5u64).min_by_key(|&i| selection_hash(0, "/few", i)).unwrap();
        assert_eq!(plan.prims[0].forced, Some(min));
        assert_eq!(plan.prims[0].curves[0].identity, min);
        // A prim with no valid curve gets none.
        let bad = prim("/bad", CurveType::Cubic, CurveBasis::Bezier, vec![3], vec![Vec3::ZERO; 3]);
        let plan = super::plan(&sets(vec![bad]), None, &params);
        assert!(plan.prims[0].curves.is_empty() && plan.prims[0].forced.is_none());
    }

    // The curve choice is part of the output contract: these values, computed
    // independently from the published splitmix64 and FNV-1a definitions,
    // must never change.
    #[test]
    fn selection_hash_values_are_pinned() {
        assert_eq!(selection_hash(0, "/few", 0), 12_523_197_162_883_609_277);
        assert_eq!(selection_hash(0, "/few", 4), 14_764_154_363_661_028_516);
        assert_eq!(selection_hash(7, "/World/Hair", 123_456_789), 7_270_774_304_454_408_178);
        assert_eq!(selection_hash(u64::MAX, "", 1 << 63), 11_040_685_275_189_672_761);
        assert_eq!(selection_value(0, "/few", 0), (12_523_197_162_883_609_277u64 >> 11) as f64 / (1u64 << 53) as f64);
    }

    #[test]
    fn missing_curves_and_prims_are_reported() {
        let mut h = straight_lines("/ids", 4, 1.0);
        h.curve_ids = Some(vec![10, 11, 12, 13]);
        let params = BakeParams { curve_fraction: 1.0, spacing: Some(0.25), ..Default::default() };
        let s0 = sets(vec![h.clone(), straight_lines("/gone", 2, 1.0)]);
        let plan = plan(&s0, None, &params);
        // Next frame: curve 11 is gone (ids shift), /gone is gone, /new appears.
        let mut h1 = straight_lines("/ids", 3, 1.0);
        h1.curve_ids = Some(vec![13, 10, 12]);
        let s1 = sets(vec![straight_lines("/new", 1, 1.0), h1]);
        let (pts, stats, warnings) = bake(&s1, &plan, &params);
        assert_eq!(stats.curves_missing, 1 + 2);
        assert_eq!(stats.prims_missing, 1);
        assert_eq!(stats.prims_not_in_plan, 1);
        assert_eq!(stats.curves_baked, 3);
        assert_eq!(warnings.len(), 3, "{warnings:?}");
        assert!(warnings.iter().any(|w| w.prim == "/ids" && w.message.contains("11")));
        // Rows follow this frame's curve order and prim index.
        assert!(pts.prim.iter().all(|&p| p == 1));
        assert!(pts.curve.windows(2).all(|w| w[0] <= w[1]));
        assert_eq!(pts.curve.first(), Some(&0));
    }

    #[test]
    fn sample_ids_name_the_same_curve_and_u_on_every_frame() {
        let mut h = straight_lines("/ids", 4, 1.0);
        h.curve_ids = Some(vec![10, 11, 12, 13]);
        let params = BakeParams { curve_fraction: 1.0, spacing: Some(0.25), ..Default::default() };
        let plan = plan(&sets(vec![h.clone()]), None, &params);
        let (p0, _, _) = bake(&sets(vec![h.clone()]), &plan, &params);
        // Ids are 0..n in plan order at the reference frame.
        assert_eq!(p0.id, (0..p0.len() as u64).collect::<Vec<_>>());
        let ident = |pts: &HairPoints, ids: &[i64], k: usize| (ids[pts.curve[k] as usize], pts.u[k].to_bits());
        let by_id0: HashMap<u64, (i64, u32)> = (0..p0.len()).map(|k| (p0.id[k], ident(&p0, &[10, 11, 12, 13], k))).collect();
        // Next frame: curve 11 is gone and the others are reordered; ids keep
        // naming the same (identity, u), and 11's ids are absent.
        let mut h1 = straight_lines("/ids", 3, 2.0);
        h1.curve_ids = Some(vec![13, 10, 12]);
        let (p1, _, _) = bake(&sets(vec![h1]), &plan, &params);
        assert_eq!(p1.id.len(), p1.len());
        assert!(!p1.is_empty());
        for k in 0..p1.len() {
            assert_eq!(by_id0[&p1.id[k]], ident(&p1, &[13, 10, 12], k), "row {k}");
        }
        let n11 = by_id0.values().filter(|v| v.0 == 11).count();
        assert_eq!(p1.len() + n11, p0.len());
    }

    #[test]
    fn degenerate_curves_are_skipped_without_nan() {
        let same = vec![Vec3::ONE; 4];
        let mut h = prim("/dot", CurveType::Cubic, CurveBasis::Bspline, vec![4, 4], [same.clone(), same].concat());
        h.points[4..].iter_mut().enumerate().for_each(|(k, p)| *p = Vec3::new(k as f32, 0.0, 0.0));
        let s = sets(vec![h]);
        let params = BakeParams { curve_fraction: 1.0, ..Default::default() };
        let plan = plan(&s, Some(&camera()), &params);
        assert_eq!(plan.prims[0].degenerate, 1);
        assert_eq!(plan.prims[0].curves[0].u, vec![0.5]);
        let (pts, stats, warnings) = bake(&s, &plan, &params);
        assert_eq!(stats.curves_degenerate, 1);
        assert_eq!(stats.curves_baked, 1);
        // The zero-length curve is named, like other skipped curves.
        let w: Vec<_> = warnings.iter().filter(|w| w.message.contains("zero length")).collect();
        assert_eq!(w.len(), 1, "{warnings:?}");
        assert_eq!((w[0].prim.as_str(), w[0].attribute.as_deref(), w[0].curve), ("/dot", Some("points"), Some(0)));
        assert!(pts.curve.iter().all(|&c| c == 1));
        assert_all_finite(&pts);
    }

    #[test]
    fn defaults_fill_missing_widths_and_colors() {
        let s = sets(vec![straight_lines("/plain", 1, 1.0)]);
        let params = BakeParams { spacing: Some(0.5), ..Default::default() };
        let (pts, stats, _) = bake(&s, &plan(&s, None, &params), &params);
        assert_eq!(pts.len(), 2);
        assert!(pts.width.iter().all(|&w| w == 0.01));
        assert!(pts.color.iter().all(|&c| c == Vec3::splat(0.18)));
        assert_eq!((stats.prims_default_width, stats.prims_default_color), (1, 1));
    }

    /// A valid CV count for the combination, the `k`-th one.
    fn valid_count(t: CurveType, b: CurveBasis, w: CurveWrap, k: i32) -> i32 {
        use CurveBasis::*;
        use CurveWrap::*;
        match (t, b, w) {
            (CurveType::Linear, _, Periodic) => 3 + k,
            (CurveType::Linear, _, _) => 2 + k,
            (CurveType::Cubic, Bezier, Periodic) => 3 * (k + 1),
            (CurveType::Cubic, _, Periodic) => 3 + k,
            (CurveType::Cubic, Bezier, _) => 4 + 3 * k,
            (CurveType::Cubic, _, Pinned) => 2 + k,
            (CurveType::Cubic, _, Nonperiodic) => 4 + k,
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        /// Any valid topology, wild coordinates (incl. repeated CVs), with or
        /// without a camera: every planned curve is valid and no output
        /// value is NaN or infinite.
        #[test]
        fn never_nan(
            combo in 0usize..12,
            ks in proptest::collection::vec(0i32..6, 1..6),
            coords in proptest::collection::vec(-1e4f32..1e4, 3 * 200),
            repeat in proptest::bool::ANY,
            with_camera in proptest::bool::ANY,
            widths in proptest::option::of(0.0f32..1.0),
        ) {
            let t = if combo < 3 { CurveType::Linear } else { CurveType::Cubic };
            let b = [CurveBasis::Bezier, CurveBasis::Bspline, CurveBasis::CatmullRom][combo % 3];
            let w = [CurveWrap::Nonperiodic, CurveWrap::Periodic, CurveWrap::Pinned][(combo / 3) % 3];
            let counts: Vec<i32> = ks.iter().map(|&k| valid_count(t, b, w, k)).collect();
            let n_points: usize = counts.iter().map(|&c| c as usize).sum();
            let points: Vec<Vec3> = (0..n_points)
                .map(|j| {
                    let j = if repeat && j % 2 == 1 { j - 1 } else { j };
                    Vec3::new(coords[3 * j], coords[3 * j + 1], coords[3 * j + 2])
                })
                .collect();
            let mut h = prim("/p", t, b, counts, points);
            h.wrap = w;
            h.widths = widths.map(|v| Primvar { values: vec![v; n_points], interpolation: Interpolation::Vertex });
            let (set, warnings) = validate(h).unwrap();
            proptest::prop_assert!(warnings.is_empty());
            let s = vec![set];
            let cam = camera();
            let params = BakeParams { curve_fraction: 1.0, ..Default::default() };
            let plan = plan(&s, with_camera.then_some(&cam), &params);
            let (pts, stats, _) = bake(&s, &plan, &params);
            assert_all_finite(&pts);
            proptest::prop_assert_eq!(stats.points_non_finite, 0);
            proptest::prop_assert_eq!(stats.curves_baked + stats.curves_degenerate, ks.len());
        }
    }

    #[test]
    fn params_serde_defaults_and_unknown_fields() {
        let p: BakeParams = serde_json::from_str(r#"{"seed": 3}"#).unwrap();
        assert_eq!(p.seed, 3);
        assert_eq!(p.curve_fraction, 0.15);
        assert_eq!(p.default_color, Vec3::splat(0.18));
        assert!(serde_json::from_str::<BakeParams>(r#"{"sed": 3}"#).is_err());
        let back: BakeParams = serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
        assert_eq!(back.pixels_per_point, 3.0);
        // Out-of-range values are replaced, with a warning in the plan.
        let bad = BakeParams { pixels_per_point: -1.0, curve_fraction: 2.0, ..Default::default() };
        let s = sets(vec![straight_lines("/x", 1, 1.0)]);
        let plan = plan(&s, None, &bad);
        assert_eq!(plan.warnings.len(), 2);
        assert!(serde_json::to_string(&plan).unwrap().contains("\"identity\":0"));
    }
}
