//! Plain data passed between the stages.
//!
//! Units and spaces, once for the whole crate:
//! - Lengths are scene units. Positions are in the frame's *local* space: world
//!   space minus [`Frame::origin`] (subtracted in f64 by the bridge, so that a
//!   scene far from the world origin keeps full f32 precision in the core).
//! - Widths are diameters, as USD's `widths` ("the diameter of the points, in
//!   object space"), converted to world scale by the bridge.
//! - Colours are linear RGB, not sRGB.
//! - Matrices use glam's column-vector convention: `p_clip = clip_from_local * p`.

use glam::{DVec3, Mat4, Vec2, Vec3};
use serde::{Deserialize, Serialize};

/// How a primvar's values map onto a prim, with USD's names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "camelCase")]
pub enum Interpolation {
    Constant,
    Uniform,
    Varying,
    Vertex,
    FaceVarying,
}

impl Interpolation {
    /// Parses USD's token. Unknown tokens give `None`.
    pub fn from_token(token: &str) -> Option<Self> {
        Some(match token {
            "constant" => Self::Constant,
            "uniform" => Self::Uniform,
            "varying" => Self::Varying,
            "vertex" => Self::Vertex,
            "faceVarying" => Self::FaceVarying,
            _ => return None,
        })
    }

    pub fn token(self) -> &'static str {
        match self {
            Self::Constant => "constant",
            Self::Uniform => "uniform",
            Self::Varying => "varying",
            Self::Vertex => "vertex",
            Self::FaceVarying => "faceVarying",
        }
    }
}

/// Values with their interpolation, as authored (not yet validated).
#[derive(Clone, Debug, PartialEq)]
pub struct Primvar<T> {
    pub values: Vec<T>,
    pub interpolation: Interpolation,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "camelCase")]
pub enum CurveType {
    Linear,
    Cubic,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "camelCase")]
pub enum CurveBasis {
    Bezier,
    Bspline,
    CatmullRom,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "camelCase")]
pub enum CurveWrap {
    Nonperiodic,
    Periodic,
    Pinned,
}

/// One `BasisCurves` prim at one time, as authored, in local space.
///
/// Nothing here is validated: `curves::validate` decides which curves are
/// usable and why the others are not.
#[derive(Clone, Debug)]
pub struct HairCurves {
    /// Prim path; for messages and output naming only.
    pub name: String,
    pub curve_type: CurveType,
    /// Ignored for linear curves.
    pub basis: CurveBasis,
    pub wrap: CurveWrap,
    /// `curveVertexCounts` as authored (may hold zero or negative counts).
    pub curve_vertex_counts: Vec<i32>,
    /// Control points, local space.
    pub points: Vec<Vec3>,
    /// Hair diameters in scene units (world scale); `None` when not authored.
    pub widths: Option<Primvar<f32>>,
    /// `primvars:displayColor`, linear RGB; `None` when not authored.
    pub display_color: Option<Primvar<Vec3>>,
    /// A stable per-curve identity (an authored uniform integer primvar such as
    /// `primvars:id`), one per curve; `None` when the prim has none.
    pub curve_ids: Option<Vec<i64>>,
}

/// One `Mesh` prim at one time, as authored, in local space.
#[derive(Clone, Debug)]
pub struct Mesh {
    /// Prim path; for messages and output naming only.
    pub name: String,
    pub points: Vec<Vec3>,
    pub face_vertex_counts: Vec<i32>,
    pub face_vertex_indices: Vec<i32>,
    /// Indices of faces that are holes (`holeIndices`).
    pub hole_indices: Vec<i32>,
    /// Diffuse albedo (bound UsdPreviewSurface `diffuseColor`, else
    /// `displayColor`), linear RGB; `None`: the GI default grey.
    pub albedo: Option<Primvar<Vec3>>,
    /// A collision mesh: a fade target for the hair.
    pub collide: bool,
}

/// A triangulated mesh: what the fade and GI stages use.
#[derive(Clone, Debug, Default)]
pub struct TriMesh {
    /// Prim path; for messages and output naming only.
    pub name: String,
    /// Vertices, local space; index-aligned with the input mesh's points
    /// (`mesh::triangulate_for_gi` appends the centres of the large convex
    /// polygons it splits after them: they occlude, they receive nothing).
    pub positions: Vec<Vec3>,
    /// Triangles with non-zero area, counter-clockwise as USD's default
    /// `rightHanded` orientation.
    pub triangles: Vec<[u32; 3]>,
    /// Area-weighted vertex normals, unit length (zero for a vertex that no
    /// triangle uses).
    pub vertex_normals: Vec<Vec3>,
    /// Per-vertex diffuse albedo, linear RGB.
    pub vertex_albedo: Vec<Vec3>,
    /// A collision mesh: a fade target for the hair.
    pub collide: bool,
}

/// A camera reduced to what the bake needs: projection to pixels.
#[derive(Clone, Debug)]
pub struct Camera {
    /// Prim path; for messages only.
    pub name: String,
    /// Local space to clip space (OpenGL-style clip, w > 0 in front).
    pub clip_from_local: Mat4,
    /// Image size in pixels, width and height.
    pub resolution: [u32; 2],
}

impl Camera {
    /// Pixel position of a local-space point, `None` behind the camera.
    ///
    /// Pixel (0, 0) is the top-left corner; x grows right, y grows down.
    // `!(w > …)` also rejects a NaN w.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    pub fn project(&self, p: Vec3) -> Option<Vec2> {
        let clip = self.clip_from_local * p.extend(1.0);
        if !(clip.w > 1e-12) {
            return None;
        }
        let ndc = Vec2::new(clip.x, clip.y) / clip.w;
        let [w, h] = self.resolution;
        Some(Vec2::new(
            (ndc.x * 0.5 + 0.5) * w as f32,
            (0.5 - ndc.y * 0.5) * h as f32,
        ))
    }
}

/// A lat-long environment texture (equirectangular), linear RGB.
#[derive(Clone, Debug)]
pub struct EnvMap {
    pub width: usize,
    pub height: usize,
    /// Row-major, top row first.
    pub texels: Vec<Vec3>,
}

#[derive(Clone, Debug)]
pub enum LightKind {
    /// Light from a direction: `direction` is the unit vector the light
    /// travels along (from the light towards the scene).
    Distant { direction: Vec3, angle_deg: f32 },
    Sphere { position: Vec3, radius: f32 },
    /// Light from all around; `texture` absent means a constant colour.
    /// `local_from_dome` orients the lat-long texture.
    Dome {
        texture: Option<EnvMap>,
        local_from_dome: glam::Mat3,
    },
}

/// A UsdLux light. `color` already holds `color * intensity * 2^exposure`.
#[derive(Clone, Debug)]
pub struct Light {
    /// Prim path; for messages only.
    pub name: String,
    pub kind: LightKind,
    pub color: Vec3,
}

/// Everything the core reads for one time code.
#[derive(Clone, Debug)]
pub struct Frame {
    /// The USD time code.
    pub time: f64,
    /// World position of the local origin: world = local + origin.
    pub origin: DVec3,
    pub hair: Vec<HairCurves>,
    pub meshes: Vec<Mesh>,
    pub camera: Option<Camera>,
    pub lights: Vec<Light>,
}

/// The hair point cloud: one column per attribute, all the same length.
///
/// Made by the bake stage; the filter stage drops rows, the normals stage fills
/// `normal`, the fade stage fills `fade`. A row's identity is
/// (`prim`, `curve`, `u`), numbered by `id`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HairPoints {
    /// Positions, local space.
    pub p: Vec<Vec3>,
    /// Hair diameter at the point, scene units.
    pub width: Vec<f32>,
    /// Occluding area the point stands for, scene units squared (see `bake`).
    pub area: Vec<f32>,
    /// Hair albedo, linear RGB.
    pub color: Vec<Vec3>,
    /// Index into `Frame::hair`.
    pub prim: Vec<u32>,
    /// Curve index within the prim.
    pub curve: Vec<u32>,
    /// Curve parameter in [0, 1] over the whole curve.
    pub u: Vec<f32>,
    /// Unit strand direction at the point (the curve's derivative, normalised;
    /// zero where it vanishes), local space. The GI occludes with the strand
    /// piece it describes: projected area `area · √(1 − (d·tangent)²)`.
    /// Empty for clouds made without one (they then occlude as discs).
    pub tangent: Vec<Vec3>,
    /// Arc length of the piece of curve the point stands for at this frame,
    /// scene units (the piece between the midpoints to its neighbours).
    /// Empty with `tangent`.
    pub length: Vec<f32>,
    /// The area of the point's own piece when the filter has thinned others
    /// into it (`area` then holds the sum); empty until the filter runs.
    pub own_area: Vec<f32>,
    /// Unit normals; empty until the normals stage runs.
    pub normal: Vec<Vec3>,
    /// Fade weight in [0, 1] (1: untouched); empty until the fade stage runs.
    pub fade: Vec<f32>,
    /// The sample's number within its prim's plan (`bake::PrimPlan::first_ids`):
    /// the same (curve identity, `u`) has the same id on every frame. Empty for
    /// clouds made without a plan.
    pub id: Vec<u64>,
}

impl HairPoints {
    pub fn len(&self) -> usize {
        self.p.len()
    }

    pub fn is_empty(&self) -> bool {
        self.p.is_empty()
    }

    /// A copy of the rows where `keep[i]` is true, in order.
    pub fn select_rows(&self, keep: &[bool]) -> HairPoints {
        debug_assert_eq!(keep.len(), self.len());
        // Column by column, without copying the rows left out first.
        fn pick<T: Copy>(v: &[T], keep: &[bool]) -> Vec<T> {
            v.iter().zip(keep).filter(|(_, &k)| k).map(|(x, _)| *x).collect()
        }
        let HairPoints { p, width, area, color, prim, curve, u, tangent, length, own_area, normal, fade, id } = self;
        HairPoints {
            p: pick(p, keep),
            width: pick(width, keep),
            area: pick(area, keep),
            color: pick(color, keep),
            prim: pick(prim, keep),
            curve: pick(curve, keep),
            u: pick(u, keep),
            tangent: pick(tangent, keep),
            length: pick(length, keep),
            own_area: pick(own_area, keep),
            normal: pick(normal, keep),
            fade: pick(fade, keep),
            id: pick(id, keep),
        }
    }

    /// Moves `other`'s rows after these, column by column (callers append
    /// points made the same way, so their columns are filled alike).
    pub fn append(&mut self, other: HairPoints) {
        let HairPoints { p, width, area, color, prim, curve, u, tangent, length, own_area, normal, fade, id } = other;
        self.p.extend(p);
        self.width.extend(width);
        self.area.extend(area);
        self.color.extend(color);
        self.prim.extend(prim);
        self.curve.extend(curve);
        self.u.extend(u);
        self.tangent.extend(tangent);
        self.length.extend(length);
        self.own_area.extend(own_area);
        self.normal.extend(normal);
        self.fade.extend(fade);
        self.id.extend(id);
    }

    /// Keeps the rows where `keep[i]` is true, in order, in every column.
    pub fn retain_rows(&mut self, keep: &[bool]) {
        debug_assert_eq!(keep.len(), self.len());
        fn filter<T: Copy>(v: &mut Vec<T>, keep: &[bool]) {
            if v.is_empty() {
                return;
            }
            let mut i = 0;
            v.retain(|_| {
                let k = keep[i];
                i += 1;
                k
            });
        }
        filter(&mut self.p, keep);
        filter(&mut self.width, keep);
        filter(&mut self.area, keep);
        filter(&mut self.color, keep);
        filter(&mut self.prim, keep);
        filter(&mut self.curve, keep);
        filter(&mut self.u, keep);
        filter(&mut self.tangent, keep);
        filter(&mut self.length, keep);
        filter(&mut self.own_area, keep);
        filter(&mut self.normal, keep);
        filter(&mut self.fade, keep);
        filter(&mut self.id, keep);
    }
}

/// A warning about the input: what was wrong, where, and what was done.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Warning {
    /// Prim path the warning is about ("" for the stage as a whole).
    pub prim: String,
    /// Attribute name, if one is at fault.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub attribute: Option<String>,
    /// Curve index within the prim, if one curve is at fault.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub curve: Option<usize>,
    /// What was found and what was done about it.
    pub message: String,
}

/// Receives progress from long stages. Called from worker threads, coarsely
/// (at most a few hundred times per stage).
///
/// `pipeline::run_frame` calls `begin` and `end` round every stage it runs, so
/// a display can show which stage is running and for how long even when the
/// stage itself reports nothing in between; stages that can count their work
/// call `update` in between (`done` of `total` items).
pub trait Progress: Sync {
    fn update(&self, stage: &str, done: usize, total: usize);
    /// A stage starts, on `total` items (points, CVs, receivers: its `n_in`).
    fn begin(&self, _stage: &str, _total: usize) {}
    /// The stage ended: `n_in` items in, `n_out` out, in `seconds` (as in the report).
    fn end(&self, _stage: &str, _n_in: usize, _n_out: usize, _seconds: f64) {}
}

/// Progress that goes nowhere.
pub struct NoProgress;

impl Progress for NoProgress {
    fn update(&self, _stage: &str, _done: usize, _total: usize) {}
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn select_rows_is_a_copy_with_the_other_rows_removed() {
        let n = 7;
        let points = HairPoints {
            p: (0..n).map(|i| Vec3::splat(i as f32)).collect(),
            width: (0..n).map(|i| i as f32 * 0.1).collect(),
            area: (0..n).map(|i| i as f32 * 0.01).collect(),
            curve: (0..n as u32).collect(),
            u: (0..n).map(|i| i as f32 / n as f32).collect(),
            id: (0..n as u64).map(|i| i << 40).collect(),
            ..Default::default()
        };
        let keep = [true, false, false, true, true, false, true];
        let mut expected = points.clone();
        expected.retain_rows(&keep);
        let selected = points.select_rows(&keep);
        assert_eq!(selected, expected);
        assert_eq!(selected.curve, vec![0, 3, 4, 6]);
        assert!(selected.color.is_empty() && selected.normal.is_empty());
    }
}
