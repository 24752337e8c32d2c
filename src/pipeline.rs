//! One frame through every stage, with the report of what each did.
//!
//! The bridge calls [`plan`] once, at the reference frame, then [`run_frame`]
//! for every frame; each frame is computed on its own (a farm can split a shot by
//! frames), and only the plan, fixed at the reference frame, is shared.

use std::time::Instant;

use glam::Vec3;
use serde::{Deserialize, Serialize};

use crate::bake::{self, BakeParams, BakePlan};
use crate::bvh::TriangleBvh;
use crate::curves::{self, CurveSet};
use crate::fade::{self, FadeParams};
use crate::filter::{self, FilterParams};
use crate::gi::{self, GiParams, Receivers};
use crate::mesh;
use crate::normals;
use crate::transfer::{self, TransferParams};
use crate::report::{stats_json, FrameReport, HairPrimSummary, SkippedPrim, MAX_LISTED};
use crate::types::{Frame, HairCurves, HairPoints, Progress, TriMesh, Warning};

/// Mesh albedo when a mesh has neither a bound `diffuseColor` nor a `displayColor`.
pub const DEFAULT_MESH_ALBEDO: Vec3 = Vec3::splat(0.5);

/// Which optional stages run. Each is also skipped, with a reason in the report,
/// when the frame does not need it.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Stages {
    /// Filter and normals (true).
    pub filter: bool,
    /// Fade near collision meshes (true).
    pub fade: bool,
    /// Ambient occlusion and colour bleeding (true).
    pub gi: bool,
    /// `ao` / `indirect` interpolated onto every CV of the hair prims (true).
    pub transfer: bool,
}

impl Default for Stages {
    fn default() -> Self {
        Self { filter: true, fade: true, gi: true, transfer: true }
    }
}

/// Every parameter of a run, as one JSON object.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    pub stages: Stages,
    pub bake: BakeParams,
    pub filter: FilterParams,
    pub fade: FadeParams,
    pub gi: GiParams,
    pub transfer: TransferParams,
}

impl Params {
    /// Parses the JSON the bridge passes; unknown keys and values out of range
    /// are an error (the message names the parameter).
    pub fn from_json(text: &str) -> Result<Self, String> {
        let text = if text.trim().is_empty() { "{}" } else { text };
        let params: Self = serde_json::from_str(text).map_err(|e| e.to_string())?;
        params.validate()?;
        Ok(params)
    }

    /// Checks every value against its documented range.
    pub fn validate(&self) -> Result<(), String> {
        let b = &self.bake;
        check(b.curve_fraction > 0.0 && b.curve_fraction <= 1.0, "bake.curve_fraction", b.curve_fraction, "in (0, 1]")?;
        check(b.pixels_per_point.is_finite() && b.pixels_per_point > 0.0, "bake.pixels_per_point", b.pixels_per_point, "> 0")?;
        if let Some(s) = b.spacing {
            check(s.is_finite() && s > 0.0, "bake.spacing", s, "> 0")?;
        }
        check(b.default_width.is_finite() && b.default_width >= 0.0, "bake.default_width", b.default_width, ">= 0")?;
        check(b.default_color.is_finite() && b.default_color.min_element() >= 0.0, "bake.default_color", b.default_color, "finite and >= 0")?;
        if let Some(d) = self.fade.distance {
            check(d.is_finite() && d > 0.0, "fade.distance", d, "> 0")?;
        }
        check((0.0..1.0).contains(&self.fade.min_weight), "fade.min_weight", self.fade.min_weight, "in [0, 1)")?;
        self.filter.validate().map_err(|e| format!("filter: {e}"))?;
        let g = &self.gi;
        check(g.max_solid_angle.is_finite() && g.max_solid_angle > 0.0, "gi.max_solid_angle", g.max_solid_angle, "> 0")?;
        check((1..=256).contains(&g.resolution), "gi.resolution", g.resolution, "in [1, 256]")?;
        check(g.bias.is_finite() && g.bias >= 0.0, "gi.bias", g.bias, ">= 0")?;
        if let Some(d) = g.max_distance {
            check(d.is_finite() && d > 0.0, "gi.max_distance", d, "> 0")?;
        }
        check(g.falloff_power.is_finite() && g.falloff_power >= 0.0, "gi.falloff_power", g.falloff_power, ">= 0")?;
        check(g.cone_angle > 0.0 && g.cone_angle <= 90.0, "gi.cone_angle", g.cone_angle, "in (0, 90] degrees")?;
        check(g.bounces >= 1 && g.bounces <= 16, "gi.bounces", g.bounces, "in [1, 16]")?;
        if let Some(s) = g.mesh_spacing {
            check(s.is_finite() && s > 0.0, "gi.mesh_spacing", s, "> 0")?;
        }
        check(g.light_samples >= 1, "gi.light_samples", g.light_samples, ">= 1")?;
        check((1..=64).contains(&g.far_resolution), "gi.far_resolution", g.far_resolution, "in [1, 64]")?;
        check((1..=64).contains(&g.far_color_resolution), "gi.far_color_resolution", g.far_color_resolution, "in [1, 64]")?;
        check(g.far_voxel.is_finite() && g.far_voxel > 0.0, "gi.far_voxel", g.far_voxel, "> 0")?;
        check(g.far_max_voxels >= 1000, "gi.far_max_voxels", g.far_max_voxels, ">= 1000")?;
        check(g.mesh_max_solid_angle.is_finite() && g.mesh_max_solid_angle > 0.0, "gi.mesh_max_solid_angle", g.mesh_max_solid_angle, "> 0")?;
        self.transfer.validate()?;
        Ok(())
    }
}

fn check(ok: bool, name: &str, value: impl std::fmt::Debug, range: &str) -> Result<(), String> {
    if ok {
        Ok(())
    } else {
        Err(format!("{name} = {value:?} is out of range: expected {range}"))
    }
}

/// What a frame gives back: the hair rows and each mesh's per-vertex results.
#[derive(Debug, Default)]
pub struct FrameResult {
    /// Hair points after every stage that ran; `prim` indexes `Frame::hair`.
    pub points: HairPoints,
    /// Per hair row: ambient occlusion, 0 = open, 1 = fully occluded.
    pub ao: Option<Vec<f32>>,
    /// Per hair row: one-bounce indirect diffuse (linear RGB).
    pub indirect: Option<Vec<Vec3>>,
    /// Per hair row: DomeLight radiance through unoccluded directions
    /// (irradiance / π), only with a DomeLight; not part of `indirect`.
    pub environment: Option<Vec<Vec3>>,
    /// Per hair row: the unoccluded (bent normal) direction.
    pub bent_normal: Option<Vec<Vec3>>,
    /// Per mesh of `Frame::meshes`, in order.
    pub meshes: Vec<MeshResult>,
    /// Per hair prim used (index into `Frame::hair`, as `hair_names`): `ao` and
    /// `indirect` at each of its CVs, in the order of its `points` (the
    /// transfer stage); empty when that stage did not run.
    pub cvs: Vec<(u32, transfer::CvValues)>,
    /// Names of the hair prims that were used (`Frame::hair` order); a prim that
    /// had to be skipped is absent.
    pub hair_names: Vec<(u32, String)>,
    pub report: FrameReport,
}

#[derive(Debug, Default)]
pub struct MeshResult {
    pub name: String,
    pub ao: Option<Vec<f32>>,
    pub indirect: Option<Vec<Vec3>>,
    pub environment: Option<Vec<Vec3>>,
}

/// Validates the hair prims of a frame (moved in: the curve sets take their
/// arrays without a copy); prims that cannot be used are reported. `source`:
/// each set's index in the frame's hair list.
fn validate_hair(hair: Vec<HairCurves>, report: &mut FrameReport) -> (Vec<CurveSet>, Vec<u32>) {
    let mut sets = Vec::new();
    let mut source = Vec::new();
    for (i, hair) in hair.into_iter().enumerate() {
        let name = hair.name.clone();
        match curves::validate(hair) {
            Ok((set, warnings)) => {
                report.warnings.extend(warnings);
                report.hair_prims.push(HairPrimSummary {
                    prim: name,
                    curves: set.n_curves(),
                    valid_curves: set.n_valid(),
                    cvs: set.points().len(),
                    invalid_curves: (0..set.n_curves()).filter(|&i| !set.is_valid(i)).take(MAX_LISTED).collect(),
                });
                sets.push(set);
                source.push(i as u32);
            }
            Err(e) => report.skipped_prims.push(SkippedPrim {
                prim: name,
                attribute: e.attribute().map(str::to_string),
                message: format!("{e}; prim skipped"),
            }),
        }
    }
    (sets, source)
}

/// Chooses the curves and their sample parameters at the reference frame.
pub fn plan(frame: &Frame, params: &Params) -> (BakePlan, FrameReport) {
    plan_hair(frame, frame.hair.clone(), params)
}

/// [`plan`] on a frame given by value: its hair goes to validation without a
/// copy (at 12M CVs, 190 MB less at once).
pub fn plan_owned(mut frame: Frame, params: &Params) -> (BakePlan, FrameReport) {
    let hair = std::mem::take(&mut frame.hair);
    plan_hair(&frame, hair, params)
}

/// [`plan`] with the frame's hair apart (`frame.hair` is not read).
fn plan_hair(frame: &Frame, hair: Vec<HairCurves>, params: &Params) -> (BakePlan, FrameReport) {
    let mut report = FrameReport::default();
    let (sets, _) = validate_hair(hair, &mut report);
    let n_curves: usize = sets.iter().map(|s| s.n_curves()).sum();
    let plan = report.time(
        "plan",
        n_curves,
        || bake::plan(&sets, frame.camera.as_ref(), &params.bake),
        |p| (p.n_points(), None),
    );
    report.warnings.extend(plan.warnings.iter().cloned());
    if frame.camera.is_none() {
        report.skip("camera", format!("no camera: points are spaced {} scene units apart in world space (bake.spacing)", plan.spacing));
    }
    (plan, report)
}

/// Runs every stage on one frame.
pub fn run_frame(frame: &Frame, plan: &BakePlan, params: &Params, progress: &dyn Progress) -> FrameResult {
    run_frame_hair(frame, frame.hair.clone(), plan, params, progress)
}

/// [`run_frame`] on a frame given by value: its hair goes to validation
/// without a copy (at 12M CVs, 190 MB less at once). The same result.
pub fn run_frame_owned(mut frame: Frame, plan: &BakePlan, params: &Params, progress: &dyn Progress) -> FrameResult {
    let hair = std::mem::take(&mut frame.hair);
    run_frame_hair(&frame, hair, plan, params, progress)
}

/// [`run_frame`] with the frame's hair apart (`frame.hair` is not read: the
/// curve sets hold the hair from validation on).
fn run_frame_hair(frame: &Frame, hair: Vec<HairCurves>, plan: &BakePlan, params: &Params, progress: &dyn Progress) -> FrameResult {
    let mut report = FrameReport::default();
    let (sets, source) = validate_hair(hair, &mut report);
    let mut points = run_bake(&sets, &source, plan, params, progress, &mut report);
    let hair_names = source.iter().zip(&sets).map(|(&i, set)| (i, set.name().to_string())).collect();
    let (mut dropped, have_normals) = run_filter(&mut points, params, progress, &mut report);
    // Meshes: triangulated once, used by fade (colliders) and GI (occluders, receivers).
    let (tris, tri_source) = triangulate_meshes(frame, &mut report);
    run_fade(&mut points, &mut dropped, &tris, params, progress, &mut report);

    let mut result = FrameResult { hair_names, ..Default::default() };
    let mut curve_values = None;
    result.meshes = tri_source
        .iter()
        .map(|&i| MeshResult { name: frame.meshes[i].name.clone(), ..Default::default() })
        .collect();
    if !params.stages.gi {
        report.skip("gi", "turned off (stages.gi = false)");
    } else if !have_normals && !points.is_empty() {
        report.skip("gi", "needs the hair normals of the filter stage (stages.filter = false)");
    } else if points.is_empty() && tris.is_empty() {
        report.skip("gi", "nothing to shade: no hair points and no meshes");
    } else {
        curve_values = run_gi(&points, &dropped, &sets, &source, &tris, &tri_source, frame, params, progress, &mut report, &mut result);
    }
    if frame.lights.is_empty() && params.stages.gi {
        report.skip("colour bleeding", "no lights in the scene: ao only, no indirect primvar");
    }
    if !params.stages.transfer {
        report.skip("transfer", "turned off (stages.transfer = false)");
    } else if result.ao.is_none() {
        report.skip("transfer", "needs the ao of the GI stage, which did not run");
    } else if points.is_empty() {
        report.skip("transfer", "no hair points to interpolate from");
    } else {
        progress.begin("transfer", report.hair_prims.iter().map(|h| h.cvs).sum());
        let n_stages = report.stages.len();
        run_transfer(&points, &sets, &source, curve_values.as_ref(), params, &mut report, &mut result);
        if report.stages.len() > n_stages {
            ended(progress, &report);
        }
    }
    let prefilter = report.seconds_of(&["filter", "normals"]);
    let gi_seconds = report.seconds_of(&["gi"]);
    if prefilter > 0.0 && gi_seconds > 0.0 {
        report.prefilter_over_gi = Some(prefilter / gi_seconds);
    }
    result.points = points;
    result.report = report;
    result
}

/// The bake stage: the planned points of every validated curve set, their
/// `prim` mapped back to the frame's hair list.
fn run_bake(sets: &[CurveSet], source: &[u32], plan: &BakePlan, params: &Params, progress: &dyn Progress, report: &mut FrameReport) -> HairPoints {
    let n_cvs: usize = report.hair_prims.iter().map(|s| s.cvs).sum();
    progress.begin("bake", n_cvs);
    let (mut points, bake_warnings) = report.time(
        "bake",
        n_cvs,
        || {
            let (points, stats, warnings) = bake::bake_with_progress(sets, plan, &params.bake, progress);
            ((points, warnings), stats)
        },
        |((p, _), stats)| (p.len(), stats_json(stats)),
    ).0;
    ended(progress, report);
    report.warnings.extend(bake_warnings);
    // `prim` indexes the validated sets; map it back to the frame's hair list.
    for prim in points.prim.iter_mut() {
        *prim = source[*prim as usize];
    }
    points
}

/// The filter and normals stages: `points` becomes the kept rows with their
/// normals. Returns the rows the filter dropped (interior, thinned), which
/// occlude in the GI when `gi.occlude_dropped` (the kept rows occlude with
/// their own area), and whether the points have normals.
fn run_filter(points: &mut HairPoints, params: &Params, progress: &dyn Progress, report: &mut FrameReport) -> (HairPoints, bool) {
    let mut dropped = HairPoints::default();
    if !params.stages.filter {
        report.skip("filter", "turned off (stages.filter = false)");
        report.skip("normals", "needs the field of the filter stage");
        return (dropped, false);
    }
    if points.is_empty() {
        report.skip("filter", "no hair points");
        report.skip("normals", "no hair points");
        return (dropped, false);
    }
    let n_in = points.len();
    let taken = std::mem::take(points);
    progress.begin("filter", n_in);
    let result = report.time("filter", n_in, || filter::filter(taken, &params.filter), |r| match r {
        Ok(out) => (out.points.len(), stats_json(&out.stats)),
        Err(_) => (0, None),
    });
    ended(progress, report);
    match result {
        Ok(out) => {
            *points = out.points;
            if params.gi.occlude_dropped {
                // The GI takes the thinned area with the rows it came from.
                dropped = out.occluders;
            }
            // The degenerate count goes to the report; the normals to the points.
            let (normals, _) = report.time("normals", points.len(), || normals::normals(&out.field), |(n, d)| {
                (n.len(), Some(serde_json::json!({ "degenerate": d })))
            });
            points.normal = normals;
            (dropped, true)
        }
        Err(e) => {
            report.warnings.push(Warning {
                prim: String::new(),
                attribute: None,
                curve: None,
                message: format!("filter: {e}; the frame has no hair points"),
            });
            report.skip("normals", "the filter stage failed");
            (dropped, false)
        }
    }
}

/// The triangulate stage: every mesh of the frame that triangulates, and
/// its index in the frame's mesh list; the others are reported as skipped.
fn triangulate_meshes(frame: &Frame, report: &mut FrameReport) -> (Vec<TriMesh>, Vec<usize>) {
    let mut tris: Vec<TriMesh> = Vec::new();
    let mut tri_source: Vec<usize> = Vec::new();
    if frame.meshes.is_empty() {
        return (tris, tri_source);
    }
    let t0 = Instant::now();
    let n_faces: usize = frame.meshes.iter().map(|m| m.face_vertex_counts.len()).sum();
    let mut stats = Vec::new();
    for (i, m) in frame.meshes.iter().enumerate() {
        // Large convex polygons split round their centre (an added vertex
        // after the mesh's points; results are the mesh's points' only).
        match mesh::triangulate_for_gi(m, DEFAULT_MESH_ALBEDO) {
            Ok((t, s, warnings)) => {
                report.warnings.extend(warnings);
                stats.push(s);
                tris.push(t);
                tri_source.push(i);
            }
            Err(e) => report.skipped_prims.push(SkippedPrim {
                prim: m.name.clone(),
                attribute: Some(e.attribute().to_string()),
                message: format!("{e}; mesh skipped"),
            }),
        }
    }
    let n_tris = tris.iter().map(|t| t.triangles.len()).sum();
    report.record("triangulate", t0, n_faces, n_tris, stats_json(&stats));
    (tris, tri_source)
}

/// The fade stage: the hair points, and the dropped occluders at the same
/// distance, fade towards the collision meshes.
fn run_fade(points: &mut HairPoints, dropped: &mut HairPoints, tris: &[TriMesh], params: &Params, progress: &dyn Progress, report: &mut FrameReport) {
    let colliders: Vec<&TriMesh> = tris.iter().filter(|t| t.collide && !t.triangles.is_empty()).collect();
    if !params.stages.fade {
        report.skip("fade", "turned off (stages.fade = false)");
        return;
    }
    if colliders.is_empty() {
        report.skip("fade", "no collision meshes in the scene: nothing to fade towards");
        return;
    }
    if points.is_empty() {
        report.skip("fade", "no hair points");
        return;
    }
    let t0 = Instant::now();
    let n_in = points.len();
    progress.begin("fade", n_in);
    let bvh = TriangleBvh::build(&colliders);
    let stats = fade::fade_with_progress(points, &bvh, &params.fade, progress);
    report.warnings.extend(stats.warnings.iter().cloned());
    let mut json = stats_json(&stats);
    if !dropped.is_empty() {
        // The dropped occluders fade with the same distance (their own
        // warnings would repeat the surface's).
        let same = FadeParams { distance: Some(stats.distance), ..params.fade.clone() };
        let n = dropped.len();
        let inner = fade::fade(dropped, &bvh, &same);
        if let Some(serde_json::Value::Object(m)) = json.as_mut() {
            m.insert("dropped_occluders".into(), serde_json::json!({ "n_in": n, "n_out": inner.points_out, "mean_weight": inner.mean_weight }));
        }
    }
    report.record("fade", t0, n_in, points.len(), json);
    ended(progress, report);
}

/// Tells `progress` that the stage `report` recorded last has ended.
fn ended(progress: &dyn Progress, report: &FrameReport) {
    if let Some(s) = report.stages.last() {
        progress.end(&s.stage, s.n_in, s.n_out, s.seconds);
    }
}

/// Interpolates the hair points' ao / indirect onto every CV of every hair prim.
fn run_transfer(
    points: &HairPoints,
    sets: &[CurveSet],
    source: &[u32],
    curve_values: Option<&CurveValues>,
    params: &Params,
    report: &mut FrameReport,
    result: &mut FrameResult,
) {
    let t0 = Instant::now();
    let ao = result.ao.as_deref().expect("checked by the caller");
    let cloud = transfer::Cloud { p: &points.p, ao, indirect: result.indirect.as_deref() };
    // Per CV: does its curve pass validation? (`cvs(c)`: the count, negative as 0.)
    let valid: Vec<Vec<bool>> = sets
        .iter()
        .map(|set| {
            let mut v = Vec::with_capacity(set.points().len());
            for c in 0..set.n_curves() {
                v.extend(std::iter::repeat_n(set.is_valid(c), set.cvs(c).len()));
            }
            v
        })
        .collect();
    // CVs per curve as the set holds them (a negative count as 0).
    let counts: Vec<Vec<i32>> = sets.iter().map(|set| (0..set.n_curves()).map(|c| set.cvs(c).len() as i32).collect()).collect();
    let prims: Vec<(u32, transfer::Cvs<'_>)> = source
        .iter()
        .zip(sets)
        .zip(&valid)
        .zip(&counts)
        .map(|(((&i, set), v), n)| (i, transfer::Cvs { p: set.points(), valid: v, curve_vertex_counts: n }))
        .collect();
    let n_in: usize = prims.iter().map(|(_, c)| c.p.len()).sum();
    if let Some((mut values, stats)) = transfer::transfer(&cloud, &points.prim, &prims, &params.transfer) {
        let n_out = values.iter().map(|v| v.ao.len()).sum();
        // The valid curves' CVs from their own receivers, where the GI had some.
        let mut extra = serde_json::Map::new();
        if let Some(cv) = curve_values {
            for (k, v) in values.iter_mut().enumerate() {
                let first = |c: usize| sets[k].first_cv(c);
                transfer::along_curves(v, &first, &cv.samples[k]);
                fit_to_basis(&sets[k], v, &cv.samples[k]);
            }
            extra.insert("curve_receivers".into(), serde_json::json!({ "receivers": cv.n, "stride": cv.stride }));
        }
        result.cvs = source.iter().copied().zip(values).collect();
        let mut stats = stats_json(&stats);
        if let Some(serde_json::Value::Object(m)) = stats.as_mut() {
            m.extend(extra);
        }
        report.record("transfer", t0, n_in, n_out, stats);
    } else {
        report.skip("transfer", "no hair point with a finite position to interpolate from");
    }
}

/// The curve receivers gathered on each curve at its CVs' own points
/// ([`CurveSet::cv_parameter`]); a renderer reads a CV's value blended with
/// its neighbours' by the curve's basis ([`CurveSet::vertex_f32`]), so the
/// values along each curve that has receivers are solved for to read back
/// as gathered there ([`CurveSet::fit_vertex_f32`]).
fn fit_to_basis(set: &CurveSet, values: &mut transfer::CvValues, samples: &[transfer::CurveSample]) {
    let mut k = 0;
    while k < samples.len() {
        let c = samples[k].0 as usize;
        k += samples[k..].iter().take_while(|s| s.0 as usize == c).count();
        let range = set.first_cv(c)..set.first_cv(c) + set.cvs(c).len();
        if let Some(ao) = values.ao.get_mut(range.clone()) {
            let targets = ao.to_vec();
            set.fit_vertex_f32(c, &targets, ao);
            // The contract's range (a fit may overshoot between strong changes).
            ao.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
        }
        if let Some(ind) = values.indirect.as_mut().and_then(|v| v.get_mut(range)) {
            let targets = ind.to_vec();
            set.fit_vertex_vec3(c, &targets, ind);
            ind.iter_mut().for_each(|v| *v = v.max(Vec3::ZERO));
        }
    }
}

/// Every valid curve of every hair prim cut into pieces of at most half the
/// near radius (evenly in u, at most [`MAX_NEAR_PIECES`] a curve), each a
/// strand piece of the curve's width: the GI's near field.
///
/// In two parallel passes over the curves and without copies: the pieces
/// per curve from its arc length, then each curve's pieces written into its
/// own range of the columns (the vector columns written once, never
/// initialised before). A piece that is not usable (zero length, a
/// non-finite end, no positive width) is left out; the ranges are closed up
/// after (serially) only when there was one.
fn near_hair(sets: &[CurveSet], source: &[u32], radius: f32, default_width: f32) -> gi::NearHair {
    use rayon::prelude::*;
    let piece = 0.5 * radius;
    let jobs: Vec<(usize, usize)> = sets.iter().enumerate().flat_map(|(si, set)| (0..set.n_curves()).filter(move |&i| set.is_valid(i)).map(move |i| (si, i))).collect();
    let pieces: Vec<usize> = jobs
        .par_iter()
        .map(|&(si, i)| {
            let arc = bake::arc_length(&sets[si], i, 0.0, 1.0) as f32;
            if arc.is_finite() && arc > 0.0 { ((arc / piece).ceil() as usize).clamp(1, MAX_NEAR_PIECES) } else { 0 }
        })
        .collect();
    let total: usize = pieces.iter().sum();
    // The float and key columns zeroed by the allocator; the vector ones
    // left uninitialised, every curve writing each value of its range.
    let (mut p, mut tangent): (Vec<Vec3>, Vec<Vec3>) = (Vec::with_capacity(total), Vec::with_capacity(total));
    let (mut length, mut area, mut strand) = (vec![0.0f32; total], vec![0.0f32; total], vec![0u64; total]);
    // Each curve's range of every column.
    let mut ranges = Vec::with_capacity(jobs.len());
    {
        let (mut rp, mut rt) = (&mut p.spare_capacity_mut()[..total], &mut tangent.spare_capacity_mut()[..total]);
        let (mut rl, mut ra, mut rs) = (&mut length[..], &mut area[..], &mut strand[..]);
        for &n in &pieces {
            let (hp, tp) = std::mem::take(&mut rp).split_at_mut(n);
            let (ht, tt) = std::mem::take(&mut rt).split_at_mut(n);
            let (hl, tl) = std::mem::take(&mut rl).split_at_mut(n);
            let (ha, ta) = std::mem::take(&mut ra).split_at_mut(n);
            let (hs, ts) = std::mem::take(&mut rs).split_at_mut(n);
            ranges.push((hp, ht, hl, ha, hs));
            (rp, rt, rl, ra, rs) = (tp, tt, tl, ta, ts);
        }
    }
    // Per curve, the usable pieces, written at the start of its range.
    let kept: Vec<usize> = ranges
        .into_par_iter()
        .zip(&jobs)
        .map(|((op, ot, ol, oa, os), &(si, i))| {
            let set = &sets[si];
            let key = strand_key(source[si], i as u32);
            let n = op.len();
            let mut m = 0;
            let mut eval = set.positions(i);
            let mut a = eval.at(0.0);
            for j in 0..n {
                let u1 = (j + 1) as f32 / n as f32;
                let b = eval.at(u1);
                let d = b - a;
                let len = d.length();
                let w = set.width(i, (j as f32 + 0.5) / n as f32).unwrap_or(default_width);
                if len > 0.0 && len.is_finite() && w.is_finite() && w > 0.0 && a.is_finite() && b.is_finite() {
                    let (t, l) = gi::NearHair::piece(d / len, len);
                    op[m].write((a + b) * 0.5);
                    ot[m].write(t);
                    (ol[m], oa[m], os[m]) = (l, w * len, key);
                    m += 1;
                }
                a = b;
            }
            // The range's rest (left out below) initialised all the same.
            for j in m..n {
                op[j].write(Vec3::ZERO);
                ot[j].write(Vec3::ZERO);
            }
            m
        })
        .collect();
    // SAFETY: the ranges tile `0..total` of both columns' capacity (they are
    // split from it above, one per curve, with the lengths summed into
    // `total`), and every curve wrote each value of its range.
    unsafe {
        p.set_len(total);
        tangent.set_len(total);
    }
    let mut near = gi::NearHair { p, tangent, length, area, strand, radius };
    if kept.iter().sum::<usize>() < total {
        close_gaps(&mut near, &pieces, &kept);
    }
    near
}

/// Closes the gaps the unusable pieces left, in curve order: curve `k` has
/// `pieces[k]` slots, of which the first `kept[k]` hold its pieces.
fn close_gaps(near: &mut gi::NearHair, pieces: &[usize], kept: &[usize]) {
    let (mut from, mut to) = (0usize, 0usize);
    for (&n, &m) in pieces.iter().zip(kept) {
        if from != to {
            near.p.copy_within(from..from + m, to);
            near.tangent.copy_within(from..from + m, to);
            near.length.copy_within(from..from + m, to);
            near.area.copy_within(from..from + m, to);
            near.strand.copy_within(from..from + m, to);
        }
        from += n;
        to += m;
    }
    near.p.truncate(to);
    near.tangent.truncate(to);
    near.length.truncate(to);
    near.area.truncate(to);
    near.strand.truncate(to);
}

/// The identity of a strand across the GI's inputs: (hair prim, curve).
fn strand_key(prim: u32, curve: u32) -> u64 {
    ((prim as u64) << 32) | curve as u64
}

/// The area row `i` occludes with in the GI: its own piece when the dropped
/// rows occlude on their own (`gi.occlude_dropped`), else everything thinned
/// into it; × its fade.
fn gi_area(points: &HairPoints, i: usize, own_area: bool) -> f32 {
    let area = if own_area { points.own_area.get(i).copied().unwrap_or(points.area[i]) } else { points.area[i] };
    area * points.fade.get(i).copied().unwrap_or(1.0)
}

/// The GI's near-field radius, in median bundle radii of the baked strands.
/// Chosen on the example groom (2: hair MAE 0.028, scalp 0.043; 4: 0.023,
/// 0.029, at the same GI time), checked on the long and fur grooms
/// (docs/verify.md).
const NEAR_RADIUS_BUNDLES: f32 = 4.0;

/// Most near-field pieces for one curve.
const MAX_NEAR_PIECES: usize = 4096;

/// Appends hair rows as surfels: strand pieces (tangent, piece length) when
/// `strands` and the rows have them, else two-sided discs facing the filter
/// normal, with [`gi_area`]. Rows without a normal (dropped points) get a zero
/// normal, so direct light reaches them from no side: they occlude, deep in
/// the hair, and do not bleed colour.
fn push_hair_surfels(surfels: &mut gi::Surfels, points: &HairPoints, strands: bool, own_area: bool, bundle: &[f32]) {
    for i in 0..points.len() {
        let n = points.normal.get(i).copied().unwrap_or(Vec3::ZERO);
        let area = gi_area(points, i, own_area);
        match (strands, points.tangent.get(i), points.length.get(i)) {
            (true, Some(&t), Some(&l)) => surfels.push_strand(points.p[i], n, t, l, area, points.color[i], bundle.get(i).copied().unwrap_or(0.0)),
            _ => surfels.push(points.p[i], n, area, points.color[i], true),
        }
    }
}

/// Most surfels the meshes of one frame are split into: 2M, about 1 GB with
/// the octree and the direct light's shadow tree (4M measured at 2 GB peak
/// and 80 s on 2 cores), twice the triangles of a large set mesh at the
/// derived spacing (about one surfel per triangle). A spacing that asks for
/// more (a huge triangle and a small `gi.mesh_spacing`: 2·10⁹ surfels for a
/// 16 cm ground at 1 µm) is enlarged until the count fits, with a warning.
pub const MAX_MESH_SURFELS: u64 = 2_000_000;

/// What [`capped_mesh_spacing`] found when the spacing asked for too many surfels.
#[derive(Clone, Debug, PartialEq)]
pub struct MeshSurfelCap {
    /// Surfels the asked spacing would have made, in all.
    pub asked_surfels: u64,
    /// The mesh that would have had the most, and its count.
    pub worst_mesh: usize,
    pub worst_surfels: u64,
    /// Surfels at the spacing used.
    pub used_surfels: u64,
    pub worst_name: String,
}

impl MeshSurfelCap {
    fn warning(&self, asked: f32, used: f32) -> Warning {
        Warning {
            prim: self.worst_name.clone(),
            attribute: None,
            curve: None,
            message: format!(
                "gi.mesh_spacing {asked} asks for {} mesh surfels ({} of them on this mesh), more than the {MAX_MESH_SURFELS} a frame \
                 holds: spacing {used} used ({} surfels); give a larger --mesh-spacing, or split the large faces",
                self.asked_surfels, self.worst_surfels, self.used_surfels
            ),
        }
    }
}

/// How many surfels [`gi::mesh_surfels`] makes of each mesh at `spacing`
/// (its own rule: a triangle of area A is split into k² pieces,
/// k = ⌈√A / spacing⌉ clamped to 1..=4096; degenerate triangles none),
/// counted without making them. The test `mesh_surfel_count_is_that_of_gi`
/// holds it to the GI's.
pub fn mesh_surfel_counts(tris: &[TriMesh], spacing: f32) -> Vec<u64> {
    tris.iter()
        .map(|m| {
            m.triangles
                .iter()
                .map(|tri| {
                    let idx = tri.map(|v| v as usize);
                    if idx.iter().any(|&v| v >= m.positions.len()) {
                        return 0;
                    }
                    let [a, b, c] = idx.map(|v| m.positions[v]);
                    let area = 0.5 * (b - a).cross(c - a).length();
                    if area.is_nan() || area <= 0.0 || !area.is_finite() {
                        return 0;
                    }
                    let k = if spacing > 0.0 && spacing.is_finite() {
                        ((area.sqrt() / spacing).ceil() as u64).clamp(1, 1 << 12)
                    } else {
                        1
                    };
                    // Upward k(k+1)/2 and downward k(k-1)/2 sub-triangles.
                    k * k
                })
                .sum()
        })
        .collect()
}

/// The mesh spacing to use: `asked`, or, when it would make more than
/// [`MAX_MESH_SURFELS`], the smallest spacing found (in steps of 1%) that
/// makes no more, with what was asked.
pub fn capped_mesh_spacing(tris: &[TriMesh], asked: f32) -> (f32, Option<MeshSurfelCap>) {
    let counts = mesh_surfel_counts(tris, asked);
    let total: u64 = counts.iter().sum();
    if total <= MAX_MESH_SURFELS {
        return (asked, None);
    }
    let (worst_mesh, &worst_surfels) = counts.iter().enumerate().max_by_key(|(_, &c)| c).expect("total > 0");
    // The count falls as the spacing grows (about as 1 / spacing²): jump by
    // that ratio, then creep up by 1% until it fits.
    let mut spacing = if asked > 0.0 && asked.is_finite() { asked } else { f32::MIN_POSITIVE };
    let mut n = total;
    for _ in 0..10_000 {
        if n <= MAX_MESH_SURFELS {
            break;
        }
        let ratio = ((n as f64 / MAX_MESH_SURFELS as f64).sqrt() as f32).clamp(1.01, 1e6);
        spacing *= if ratio > 1.5 { ratio * 0.9 } else { 1.01 };
        n = mesh_surfel_counts(tris, spacing).iter().sum();
    }
    let cap = MeshSurfelCap { asked_surfels: total, worst_mesh, worst_surfels, used_surfels: n, worst_name: tris[worst_mesh].name.clone() };
    (spacing, Some(cap))
}

/// Builds the surfel cloud (hair, dropped occluders, meshes) and the
/// receivers (hair rows and mesh vertices), runs GI and splits its output
/// back onto them: the surfels, direct light, near field and GI stages.
#[allow(clippy::too_many_arguments)]
fn run_gi(
    points: &HairPoints,
    dropped: &HairPoints,
    sets: &[CurveSet],
    source: &[u32],
    tris: &[TriMesh],
    source_mesh: &[usize],
    frame: &Frame,
    params: &Params,
    progress: &dyn Progress,
    report: &mut FrameReport,
    result: &mut FrameResult,
) -> Option<CurveValues> {
    let HairSurfels { mut surfels, n_mesh_surfels, bundle } = hair_surfels(points, dropped, tris, params, progress, report);
    if !frame.lights.is_empty() {
        let t0 = Instant::now();
        progress.begin("direct", surfels.p.len());
        gi::direct_lighting(&mut surfels, &frame.lights, &params.gi);
        report.record("direct", t0, surfels.p.len(), surfels.p.len(), None);
        ended(progress, report);
    }
    let strands = params.gi.hair == gi::HairModel::Strands;
    let near = if strands && params.gi.near_field && !points.tangent.is_empty() {
        near_field(sets, source, &bundle, params, progress, report)
    } else {
        None
    };
    // Each mesh's own points receive; the centres `mesh::triangulate_for_gi`
    // added after them only occlude.
    let n_own: Vec<usize> = tris.iter().zip(source_mesh).map(|(t, &i)| frame.meshes[i].points.len().min(t.positions.len())).collect();
    let on_curves = (params.stages.transfer && params.transfer.curve_receivers > 0.0).then(|| curve_receivers(points, sets, source, params.transfer.curve_receivers)).flatten();
    let (receivers, offsets) = gi_receivers(points, &surfels, n_mesh_surfels, near.is_some(), &bundle, on_curves.as_ref(), tris, &n_own, params);
    let t0 = Instant::now();
    progress.begin("gi", receivers.p.len());
    let out = gi::gi_near(&surfels, near.as_ref(), &receivers, &frame.lights, &params.gi, progress);
    report.record("gi", t0, receivers.p.len(), out.ao.len(), stats_json(&out.stats));
    ended(progress, report);
    split_gi_output(&out, points.len(), &n_own, &offsets, result);
    on_curves.map(|c| c.values(&out, points.len(), sets.len()))
}

/// GI receivers on the hair's valid curves (`transfer.curve_receivers`): for
/// CVs of each curve ([`transfer::receiver_cvs`]), on the curve at each
/// one's own point ([`CurveSet::cv_parameter`]), about the normal of the
/// nearest hair point (as the ground truth scores a curve point), on its own
/// strand (the near field leaves it out).
struct CurveReceivers {
    p: Vec<Vec3>,
    n: Vec<Vec3>,
    strand: Vec<u64>,
    /// Per receiver: its set, curve and CV.
    at: Vec<(u32, u32, u32)>,
    stride: usize,
}

/// What the GI gave the curve receivers, per set: (curve, CV, ao, indirect),
/// in curve and CV order.
struct CurveValues {
    samples: Vec<Vec<transfer::CurveSample>>,
    n: usize,
    stride: usize,
}

impl CurveReceivers {
    /// Their values from the GI's output (they follow the `n_hair` hair rows).
    fn values(&self, out: &gi::GiOutput, n_hair: usize, n_sets: usize) -> CurveValues {
        let mut samples = vec![Vec::new(); n_sets];
        for (k, &(set, c, j)) in self.at.iter().enumerate() {
            let r = n_hair + k;
            samples[set as usize].push((c, j, out.ao[r], out.indirect.as_ref().map(|v| v[r])));
        }
        CurveValues { samples, n: self.at.len(), stride: self.stride }
    }
}

/// The curve receivers of `sets` at the stride that keeps them within
/// `ratio` times the hair points; `None` without hair points (no normal to
/// take) or valid curves.
fn curve_receivers(points: &HairPoints, sets: &[CurveSet], source: &[u32], ratio: f32) -> Option<CurveReceivers> {
    let finite: Vec<u32> = (0..points.len() as u32).filter(|&i| points.p[i as usize].is_finite() && points.normal.get(i as usize).is_some_and(|n| n.is_finite())).collect();
    if finite.is_empty() {
        return None;
    }
    let per_curve: Vec<usize> = sets.iter().flat_map(|set| (0..set.n_curves()).filter(|&c| set.is_valid(c)).map(move |c| set.cvs(c).len())).collect();
    if per_curve.is_empty() {
        return None;
    }
    let stride = transfer::receiver_stride(&per_curve, ratio as f64 * points.len() as f64);
    let mut rc = CurveReceivers { p: Vec::new(), n: Vec::new(), strand: Vec::new(), at: Vec::new(), stride };
    for (si, set) in sets.iter().enumerate() {
        for c in (0..set.n_curves()).filter(|&c| set.is_valid(c)) {
            let cvs = set.cvs(c);
            for j in transfer::receiver_cvs(cvs.len(), stride) {
                // On the curve, where CV j counts most (what a renderer reads there).
                let at = set.position(c, set.cv_parameter(c, j));
                if at.is_finite() {
                    rc.p.push(at);
                    rc.strand.push(strand_key(source[si], c as u32));
                    rc.at.push((si as u32, c as u32, j as u32));
                }
            }
        }
    }
    use rayon::prelude::*;
    let fp: Vec<Vec3> = finite.iter().map(|&i| points.p[i as usize]).collect();
    let index = crate::spatial::PointIndex::new(&fp);
    rc.n = rc.p.par_iter().map(|&q| index.nearest_n(q, 1).first().map_or(Vec3::ZERO, |&(i, _)| points.normal[finite[i as usize] as usize])).collect();
    Some(rc)
}

/// The surfel cloud before direct light: mesh surfels first, then the hair
/// rows, then the dropped occluders.
struct HairSurfels {
    surfels: gi::Surfels,
    n_mesh_surfels: usize,
    /// Bundle radius per hair row then per dropped row (strand model only).
    bundle: Vec<f32>,
}

/// The surfels stage: the meshes' surfels, and every hair row (kept and
/// dropped) as a strand piece with its bundle radius, or as a disc.
fn hair_surfels(points: &HairPoints, dropped: &HairPoints, tris: &[TriMesh], params: &Params, progress: &dyn Progress, report: &mut FrameReport) -> HairSurfels {
    let t0 = Instant::now();
    progress.begin("surfels", points.len() + dropped.len() + tris.len());
    let asked = params.gi.mesh_spacing_for(tris);
    let (spacing, capped) = capped_mesh_spacing(tris, asked);
    if let Some(c) = &capped {
        report.warnings.push(c.warning(asked, spacing));
    }
    let (mut surfels, _origin) = gi::mesh_surfels(tris, spacing);
    let n_mesh_surfels = surfels.p.len();
    let n_hair = points.len();
    let strands = params.gi.hair == gi::HairModel::Strands;
    // Bundle radii: from the spacing of the baked strands (surface and
    // interior alike), each decimated point standing for the strands of its cell.
    let bundle: Vec<f32> = if strands {
        let all_p: Vec<Vec3> = points.p.iter().chain(&dropped.p).copied().collect();
        let keys = |h: &HairPoints| (0..h.len()).map(|i| strand_key(h.prim[i], h.curve[i])).collect::<Vec<_>>();
        let all_key: Vec<u64> = [keys(points), keys(dropped)].concat();
        gi::other_strand_spacing(&all_p, &all_key).into_iter().map(gi::bundle_radius_from_spacing).collect()
    } else {
        Vec::new()
    };
    push_hair_surfels(&mut surfels, points, strands, params.gi.occlude_dropped, bundle.get(..n_hair).unwrap_or(&[]));
    push_hair_surfels(&mut surfels, dropped, strands, false, bundle.get(n_hair..).unwrap_or(&[]));
    report.record("surfels", t0, n_hair + dropped.len() + tris.len(), surfels.p.len(), Some(serde_json::json!({
        "mesh_surfels": n_mesh_surfels, "hair_surfels": n_hair, "dropped_occluders": dropped.len(),
        "mesh_spacing": spacing, "mesh_spacing_asked": asked, "mesh_surfels_capped": capped.is_some(), "hair_model": params.gi.hair,
    })));
    ended(progress, report);
    HairSurfels { surfels, n_mesh_surfels, bundle }
}

/// The near field stage: every valid curve cut into pieces ([`near_hair`])
/// at [`NEAR_RADIUS_BUNDLES`] median bundle radii; `None` without a bundle
/// radius.
fn near_field(sets: &[CurveSet], source: &[u32], bundle: &[f32], params: &Params, progress: &dyn Progress, report: &mut FrameReport) -> Option<gi::NearHair> {
    let t0 = Instant::now();
    progress.begin("near field", sets.iter().map(|s| s.n_valid()).sum());
    let mut radii: Vec<f32> = bundle.iter().copied().filter(|r| *r > 0.0 && r.is_finite()).collect();
    radii.sort_by(f32::total_cmp);
    let radius = NEAR_RADIUS_BUNDLES * radii.get(radii.len() / 2).copied().unwrap_or(0.0);
    let near = (radius > 0.0).then(|| near_hair(sets, source, radius, params.bake.default_width));
    let n_pieces = near.as_ref().map_or(0, |h| h.len());
    report.record("near field", t0, sets.iter().map(|s| s.n_valid()).sum(), n_pieces, Some(serde_json::json!({ "radius": radius })));
    ended(progress, report);
    near
}

/// The GI's receivers: the hair rows (with their strand and own radiosity
/// for the near field, or their own bundle's depth without it), then every
/// mesh's vertices; and where each mesh's vertices start.
#[allow(clippy::too_many_arguments)]
fn gi_receivers(
    points: &HairPoints,
    surfels: &gi::Surfels,
    n_mesh_surfels: usize,
    with_near: bool,
    bundle: &[f32],
    on_curves: Option<&CurveReceivers>,
    tris: &[TriMesh],
    n_own: &[usize],
    params: &Params,
) -> (Receivers, Vec<usize>) {
    let n_hair = points.len();
    let strands = params.gi.hair == gi::HairModel::Strands;
    let mut receivers = Receivers { p: points.p.clone(), n: points.normal.clone(), ..Default::default() };
    let own_radiosity = || surfels.radiosity[n_mesh_surfels..n_mesh_surfels + n_hair].to_vec();
    if with_near {
        receivers.strand = (0..n_hair).map(|i| strand_key(points.prim[i], points.curve[i])).collect();
        receivers.self_radiosity = own_radiosity();
    } else if strands && !points.tangent.is_empty() {
        receivers.self_depth = (0..n_hair)
            .map(|i| {
                let fade = points.fade.get(i).copied().unwrap_or(1.0);
                gi::self_bundle_depth(gi_area(points, i, params.gi.occlude_dropped), points.width[i] * fade, points.length[i], bundle[i])
            })
            .collect();
        receivers.self_radiosity = own_radiosity();
    }
    // The curve receivers after the hair rows (on their own strand; their
    // near pieces show the hair's radiance, not an own radiosity).
    if let Some(c) = on_curves {
        if with_near {
            receivers.strand.extend_from_slice(&c.strand);
        }
        receivers.p.extend_from_slice(&c.p);
        receivers.n.extend_from_slice(&c.n);
    }
    let mut offsets = Vec::with_capacity(tris.len());
    for (t, &n) in tris.iter().zip(n_own) {
        offsets.push(receivers.p.len());
        receivers.p.extend_from_slice(&t.positions[..n]);
        receivers.n.extend_from_slice(&t.vertex_normals[..n]);
    }
    (receivers, offsets)
}

/// The GI's output split back onto the hair rows (the first `n_hair`
/// receivers) and the meshes (from `offsets`).
fn split_gi_output(out: &gi::GiOutput, n_hair: usize, n_own: &[usize], offsets: &[usize], result: &mut FrameResult) {
    let split = |v: &[f32], a: usize, b: usize| v[a..b].to_vec();
    result.ao = Some(split(&out.ao, 0, n_hair));
    if let Some(ind) = &out.indirect {
        result.indirect = Some(ind[..n_hair].to_vec());
    }
    if let Some(env) = &out.environment {
        result.environment = Some(env[..n_hair].to_vec());
    }
    if let Some(bent) = &out.bent_normal {
        result.bent_normal = Some(bent[..n_hair].to_vec());
    }
    for k in 0..n_own.len() {
        let (a, b) = (offsets[k], offsets[k] + n_own[k]);
        result.meshes[k].ao = Some(split(&out.ao, a, b));
        result.meshes[k].indirect = out.indirect.as_ref().map(|ind| ind[a..b].to_vec());
        result.meshes[k].environment = out.environment.as_ref().map(|env| env[a..b].to_vec());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::types::{CurveBasis, CurveType, CurveWrap, HairCurves, Interpolation, Mesh, Primvar};

    fn tri_mesh(name: &str, positions: Vec<Vec3>, triangles: Vec<[u32; 3]>) -> TriMesh {
        TriMesh { name: name.into(), positions, triangles, ..Default::default() }
    }

    #[test]
    fn mesh_surfel_count_is_that_of_gi() {
        let big = tri_mesh("/Big", vec![Vec3::ZERO, Vec3::new(10.0, 0.0, 0.0), Vec3::new(0.0, 3.0, 0.0)], vec![[0, 1, 2]]);
        let many = tri_mesh(
            "/Many",
            vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::new(1.0, 1.0, 0.0), Vec3::new(5.0, 5.0, 5.0)],
            vec![[0, 1, 2], [1, 3, 2], [0, 0, 1], [0, 1, 9], [0, 1, 4]],
        );
        let meshes = [big, many];
        for spacing in [0.0, 0.05, 0.3, 1.0, 7.0, f32::NAN] {
            let counts = mesh_surfel_counts(&meshes, spacing);
            let (surfels, origin) = gi::mesh_surfels(&meshes, spacing);
            assert_eq!(counts.iter().sum::<u64>(), surfels.p.len() as u64, "spacing {spacing}");
            let on_first = origin.iter().filter(|(m, _)| *m == 0).count() as u64;
            assert_eq!(counts[0], on_first, "spacing {spacing}");
        }
    }

    #[test]
    fn huge_triangle_and_small_spacing_are_capped_with_a_warning() {
        // 10 km on a side at 1 mm: 5e13 surfels asked; the GI's own per-triangle
        // clamp (4096²) alone would still make 16.7M per triangle, unbounded in all.
        let tris: Vec<TriMesh> = (0..4)
            .map(|i| {
                let o = Vec3::new(0.0, 0.0, i as f32);
                tri_mesh(&format!("/Huge{i}"), vec![o, o + Vec3::new(1e4, 0.0, 0.0), o + Vec3::new(0.0, 1e4, 0.0)], vec![[0, 1, 2]])
            })
            .collect();
        let (spacing, cap) = capped_mesh_spacing(&tris, 1e-3);
        let cap = cap.expect("capped");
        assert_eq!(cap.asked_surfels, 4 * (1u64 << 24));
        assert!(cap.used_surfels <= MAX_MESH_SURFELS && cap.used_surfels > MAX_MESH_SURFELS / 2, "{cap:?}");
        assert_eq!(mesh_surfel_counts(&tris, spacing).iter().sum::<u64>(), cap.used_surfels);
        assert!(spacing > 1.0, "{spacing}");
        let w = cap.warning(1e-3, spacing);
        assert!(w.prim.starts_with("/Huge") && w.message.contains("mesh_spacing") && w.message.contains("16777216"), "{}", w.message);
        // Under the cap, the spacing is kept and nothing is said.
        assert_eq!(capped_mesh_spacing(&tris, 100.0), (100.0, None));
    }

    #[test]
    fn run_frame_warns_when_it_caps_the_mesh_surfels() {
        let mesh = Mesh {
            name: "/Huge".into(),
            points: vec![Vec3::new(-1e3, 0.0, -1e3), Vec3::new(1e3, 0.0, -1e3), Vec3::new(1e3, 0.0, 1e3), Vec3::new(-1e3, 0.0, 1e3)],
            face_vertex_counts: vec![4],
            face_vertex_indices: vec![0, 3, 2, 1],
            hole_indices: vec![],
            albedo: None,
            collide: false,
        };
        let frame = Frame { time: 1.0, origin: glam::DVec3::ZERO, hair: vec![], meshes: vec![mesh], camera: None, lights: vec![] };
        let mut params = Params::default();
        params.gi.mesh_spacing = Some(0.01);
        let (bake_plan, _) = plan(&frame, &params);
        let r = run_frame(&frame, &bake_plan, &params, &crate::types::NoProgress);
        let warned: Vec<_> = r.report.warnings.iter().filter(|w| w.prim == "/Huge" && w.message.contains("mesh surfels")).collect();
        assert_eq!(warned.len(), 1, "{:?}", r.report.warnings);
        assert_eq!(r.meshes[0].ao.as_ref().map(|a| a.len()), Some(4));
    }

    /// The near field piece by piece, in curve order, one curve after the
    /// other: what [`near_hair`] must give.
    /// Also the pieces planned, the unusable ones with them.
    fn near_hair_one_by_one(sets: &[CurveSet], source: &[u32], radius: f32, default_width: f32) -> (gi::NearHair, usize) {
        let piece = 0.5 * radius;
        let mut near = gi::NearHair { radius, ..Default::default() };
        let mut planned = 0;
        for (si, set) in sets.iter().enumerate() {
            for i in (0..set.n_curves()).filter(|&i| set.is_valid(i)) {
                let arc = bake::arc_length(set, i, 0.0, 1.0) as f32;
                let n = if arc.is_finite() && arc > 0.0 { ((arc / piece).ceil() as usize).clamp(1, MAX_NEAR_PIECES) } else { 0 };
                planned += n;
                for j in 0..n {
                    let (a, b) = (set.position(i, j as f32 / n as f32), set.position(i, (j + 1) as f32 / n as f32));
                    let (d, w) = (b - a, set.width(i, (j as f32 + 0.5) / n as f32).unwrap_or(default_width));
                    let len = d.length();
                    if len > 0.0 && len.is_finite() && w.is_finite() && w > 0.0 && a.is_finite() && b.is_finite() {
                        near.push((a + b) * 0.5, d / len, len, w * len, strand_key(source[si], i as u32));
                    }
                }
            }
        }
        (near, planned)
    }

    /// `still`: curve 1 stands still over its first 5 CVs (zero-length pieces).
    fn groom(seed: u64, widths: Option<Vec<f32>>, n_curves: usize, cvs: usize, still: bool) -> CurveSet {
        let mut r = crate::rng::SplitMix64::new(seed);
        let mut points = Vec::new();
        for c in 0..n_curves {
            let root = Vec3::new(r.next_f32(), 0.0, r.next_f32());
            for k in 0..cvs {
                let jitter = Vec3::new(0.01 * r.next_f32(), 0.0, 0.01 * r.next_f32());
                if still && c == 1 {
                    points.push(root + Vec3::Y * 0.05 * (k as f32 - 4.0).max(0.0));
                } else {
                    points.push(root + jitter + Vec3::Y * 0.05 * k as f32);
                }
            }
        }
        let widths = widths.map(|values| Primvar { values, interpolation: Interpolation::Vertex });
        let hair = HairCurves {
            name: "/World/hair".into(),
            curve_type: CurveType::Linear,
            basis: CurveBasis::Bezier,
            wrap: CurveWrap::Nonperiodic,
            curve_vertex_counts: vec![cvs as i32; n_curves],
            points,
            widths,
            display_color: None,
            curve_ids: None,
        };
        curves::validate(hair).expect("a valid groom").0
    }

    #[test]
    fn near_hair_is_the_pieces_one_by_one() {
        let (n_curves, cvs) = (40, 12);
        // Widths with a stretch of zero on curve 3: those pieces are left out.
        let mut w = vec![0.002f32; n_curves * cvs];
        w[3 * cvs + 2..3 * cvs + 7].fill(0.0);
        let sets = [groom(3, Some(w), n_curves, cvs, true), groom(4, None, 7, 30, true)];
        let source = [5, 9];
        let (want, planned) = near_hair_one_by_one(&sets, &source, 0.03, 0.001);
        // Some pieces left out (zero length, zero width), in more than one curve.
        assert!(want.len() > 1000 && want.len() + 10 < planned && want.length.iter().all(|&l| l > 0.0), "{} of {planned}", want.len());
        let kept = |c: u32| want.strand.iter().filter(|&&s| s == strand_key(5, c)).count();
        assert!(kept(1) < kept(0) && kept(3) < kept(0) && kept(1) > 0 && kept(3) > 0, "{} {} {}", kept(0), kept(1), kept(3));
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let got = pool.install(|| near_hair(&sets, &source, 0.03, 0.001));
            let bits = |v: &[Vec3]| v.iter().map(|x| x.to_array().map(f32::to_bits)).collect::<Vec<_>>();
            let fbits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got.p), bits(&want.p), "{threads} threads");
            assert_eq!(bits(&got.tangent), bits(&want.tangent));
            assert_eq!(fbits(&got.length), fbits(&want.length));
            assert_eq!(fbits(&got.area), fbits(&want.area));
            assert_eq!(got.strand, want.strand);
            assert_eq!(got.radius, want.radius);
        }
        // Without the left-out pieces (no gaps to close), the same.
        let sets = [groom(6, None, 20, 12, false)];
        let (want, planned) = near_hair_one_by_one(&sets, &[0], 0.03, 0.001);
        assert_eq!(want.len(), planned);
        assert_eq!(near_hair(&sets, &[0], 0.03, 0.001), want);
    }
}
