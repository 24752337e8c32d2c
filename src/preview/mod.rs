//! A preview image of the baked result, for judging it without a viewer.
//!
//! A small rasterizer, deterministic on any number of threads: from a
//! [`Camera`], it draws the opaque layer, single-threaded: the meshes as
//! z-buffered triangles with their per-vertex `ao` / `indirect` interpolated
//! (perspective-correct), and the hair points as discs (at least the pixel
//! under the point), depth-tested against the meshes and one another; then,
//! over it, every hair curve as a camera-facing ribbon of its width shaded by
//! its per-CV values, composited by coverage ([`ribbons`] module,
//! [`render_with_strands`], in parallel tiles); all over a neutral background.
//! Everything is in the frame's local space.
//!
//! A hair point's disc is, with [`HairLayer::area`], the disc the GI stage
//! gives it (radius `sqrt(area / π)`) facing its [`HairLayer::normal`] (so seen
//! as an ellipse; facing the camera where the normal is missing), together with
//! the screen-aligned disc of its width: the union of the two, so the diameter
//! is `max(width, 2 sqrt(area / π))` where the surfel faces the camera. Without
//! `area`, only the screen-aligned disc of the projected width.
//!
//! Two encodings of the same buffers ([`Buffers`]):
//! - [`encode_png`]: the picture for a lighter, 8-bit sRGB: the left panel is
//!   `1 - ao` in grey (open = white), the right panel the indirect diffuse
//!   (linear RGB times a scale, see [`PngOptions`]); one panel when the scene has
//!   no indirect. Background [`BACKGROUND_SRGB`], a slate no grey pixel can equal.
//! - [`encode_exr`]: the data, one panel, float32 channels `ao`, `indirect.R/G/B`
//!   (when computed), `R/G/B` = `1 - ao` (AO shading), `A` = coverage (0 on the
//!   background, where every other channel is 0), `Z` = depth (distance along the
//!   view axis for a perspective camera, NDC depth for an orthographic one;
//!   +inf on the background), `hair` = 1 where a hair point is in front.
//!
//! Without a camera, [`fallback_camera_framing`] frames what is drawn (the
//! hair and the meshes) from the front, from [`FALLBACK_ELEVATION_DEG`] above,
//! orthographically, filling the image but for [`FALLBACK_MARGIN`]
//! ([`fallback_camera`] frames a box the same way).

// `!(x > y)` comparisons are deliberate: they also reject NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::io::Cursor;

use glam::{Mat4, Vec2, Vec3, Vec4};

use crate::types::Camera;

pub mod ribbons;

pub use ribbons::{RibbonStats, StrandPrim, MAX_PIECES_PER_SEGMENT, OPAQUE, RIBBON_PIECE_PX, TILE_PX};

/// Background of the PNG, sRGB 8-bit: a dark slate, never equal to a grey AO pixel.
pub const BACKGROUND_SRGB: [u8; 3] = [46, 50, 58];

/// Elevation of the fallback camera above the horizon, degrees: enough that a
/// ground plane under the hair is seen, not edge-on.
pub const FALLBACK_ELEVATION_DEG: f32 = 30.0;

/// Margin around what is framed by the fallback camera (fraction of its half size).
pub const FALLBACK_MARGIN: f32 = 0.05;

/// Below this `w` a clip-space point is behind the eye (and clipped).
const NEAR_W: f32 = 1e-6;

/// The hair points to draw, one column per attribute.
#[derive(Clone, Debug, Default)]
pub struct HairLayer {
    /// Positions, local space.
    pub p: Vec<Vec3>,
    /// Diameters, scene units.
    pub width: Vec<f32>,
    /// Ambient occlusion, 0 = open, 1 = fully occluded.
    pub ao: Vec<f32>,
    /// Indirect diffuse, linear RGB; `None` when the frame has none.
    pub indirect: Option<Vec<Vec3>>,
    /// Area each point stands for, scene units squared: `Some` draws the GI's
    /// disc (radius `sqrt(area / π)`) with the width disc; `None`, the width disc only.
    pub area: Option<Vec<f32>>,
    /// Unit normals the surfel discs face (a zero or non-finite one faces the
    /// camera); `None`: every disc faces the camera. Used only with `area`.
    pub normal: Option<Vec<Vec3>>,
}

/// A triangulated mesh with its per-vertex results.
#[derive(Clone, Debug, Default)]
pub struct ShadedMesh {
    /// Vertices, local space.
    pub positions: Vec<Vec3>,
    pub triangles: Vec<[u32; 3]>,
    /// Per vertex, 0 = open, 1 = fully occluded.
    pub ao: Vec<f32>,
    /// Per vertex, linear RGB; `None` when the frame has none.
    pub indirect: Option<Vec<Vec3>>,
}

/// What is in front at a pixel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cover {
    Background,
    Mesh,
    Hair,
}

/// The rendered buffers, row-major, top row first: the opaque layer (meshes
/// and hair points: `cover`, `ao`, `indirect`, `depth`, `z`) and over it the
/// ribbons of the hair curves (`strand_*`, premultiplied by their coverage).
/// [`Buffers::composite`] gives what a pixel shows.
#[derive(Clone, Debug)]
pub struct Buffers {
    pub width: usize,
    pub height: usize,
    /// What is in front in the opaque layer.
    pub cover: Vec<Cover>,
    /// 0 on the background.
    pub ao: Vec<f32>,
    /// Zero on the background and everywhere when there is no indirect.
    pub indirect: Vec<Vec3>,
    /// Whether any drawn geometry carried indirect.
    pub has_indirect: bool,
    /// Depth as stored in the z-buffer (NDC z), +inf on the background.
    pub depth: Vec<f32>,
    /// Depth for the EXR `Z` channel: clip `w` (perspective) or NDC z (orthographic).
    pub z: Vec<f32>,
    /// Coverage of the hair ribbons in front of the opaque layer, in [0, 1].
    pub strand_alpha: Vec<f32>,
    /// Their ao, premultiplied by their coverage.
    pub strand_ao: Vec<f32>,
    /// Their indirect, premultiplied by their coverage.
    pub strand_indirect: Vec<Vec3>,
    /// The nearest ribbon's `Z` (as [`Buffers::z`]), +inf where none.
    pub strand_z: Vec<f32>,
}

/// What a pixel shows: the ribbons composited over the opaque layer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Composite {
    /// Coverage, in [0, 1]: 0 on the background, 1 where a mesh or hair point is.
    pub alpha: f32,
    /// ao premultiplied by `alpha` (the drawn hair and meshes' ao, mixed by coverage).
    pub ao: f32,
    /// indirect premultiplied by `alpha`.
    pub indirect: Vec3,
    /// Coverage by hair (ribbons, and hair points in the opaque layer).
    pub hair: f32,
    /// Nearest depth drawn (`Z`), +inf on the background.
    pub z: f32,
}

impl Composite {
    /// ao of what covers the pixel (`ao / alpha`), 0 on the background.
    pub fn ao_value(&self) -> f32 {
        if self.alpha > 0.0 { self.ao / self.alpha } else { 0.0 }
    }

    /// indirect of what covers the pixel (`indirect / alpha`), 0 on the background.
    pub fn indirect_value(&self) -> Vec3 {
        if self.alpha > 0.0 { self.indirect / self.alpha } else { Vec3::ZERO }
    }
}

impl Buffers {
    fn new(width: usize, height: usize) -> Self {
        let n = width * height;
        Self {
            width,
            height,
            cover: vec![Cover::Background; n],
            ao: vec![0.0; n],
            indirect: vec![Vec3::ZERO; n],
            has_indirect: false,
            depth: vec![f32::INFINITY; n],
            z: vec![f32::INFINITY; n],
            strand_alpha: vec![0.0; n],
            strand_ao: vec![0.0; n],
            strand_indirect: vec![Vec3::ZERO; n],
            strand_z: vec![f32::INFINITY; n],
        }
    }

    /// Pixel `i` as shown: the ribbons over the opaque layer.
    pub fn composite(&self, i: usize) -> Composite {
        let a = self.strand_alpha[i];
        let keep = 1.0 - a;
        let base = if self.cover[i] == Cover::Background { 0.0 } else { keep };
        let hair_base = if self.cover[i] == Cover::Hair { keep } else { 0.0 };
        Composite {
            alpha: a + base,
            ao: self.strand_ao[i] + base * self.ao[i],
            indirect: self.strand_indirect[i] + self.indirect[i] * base,
            hair: a + hair_base,
            z: if a > 0.0 { self.strand_z[i].min(self.z[i]) } else { self.z[i] },
        }
    }

    /// Pixels where anything was drawn (coverage > 0).
    pub fn covered(&self) -> usize {
        (0..self.cover.len()).filter(|&i| self.cover[i] != Cover::Background || self.strand_alpha[i] > 0.0).count()
    }

    /// Pixels where hair covers anything (a hair point in front, or a ribbon's coverage > 0).
    pub fn hair_covered(&self) -> usize {
        (0..self.cover.len()).filter(|&i| self.cover[i] == Cover::Hair || self.strand_alpha[i] > 0.0).count()
    }

    fn write(&mut self, i: usize, depth: f32, z: f32, cover: Cover, ao: f32, indirect: Vec3) {
        self.depth[i] = depth;
        self.z[i] = z;
        self.cover[i] = cover;
        self.ao[i] = ao;
        self.indirect[i] = indirect;
    }
}

/// Why a preview cannot be drawn.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PreviewError {
    /// A column's length differs from the positions'.
    Length { what: String, expected: usize, found: usize },
    /// A triangle names a vertex that does not exist.
    Index { mesh: usize, vertex: u32, n_vertices: usize },
    /// The image size is zero or absurd.
    Size { width: u32, height: u32 },
    /// Encoding failed (should not happen for a valid buffer).
    Encode(String),
}

impl std::fmt::Display for PreviewError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Length { what, expected, found } => write!(f, "{what}: {found} values, expected {expected}"),
            Self::Index { mesh, vertex, n_vertices } => {
                write!(f, "mesh {mesh}: triangle vertex {vertex} out of range ({n_vertices} vertices)")
            }
            Self::Size { width, height } => write!(f, "image size {width} x {height}: expected 1..=16384 on each side"),
            Self::Encode(e) => write!(f, "encoding the image: {e}"),
        }
    }
}

impl std::error::Error for PreviewError {}

fn check_len(what: impl Into<String>, expected: usize, found: usize) -> Result<(), PreviewError> {
    if expected == found {
        Ok(())
    } else {
        Err(PreviewError::Length { what: what.into(), expected, found })
    }
}

/// The same view with the image scaled to `width` pixels across (height keeps
/// the camera's aspect, at least 1).
pub fn resized(camera: &Camera, width: u32) -> Camera {
    let [w, h] = camera.resolution;
    let height = ((width as f64) * (h.max(1) as f64) / (w.max(1) as f64)).round().max(1.0) as u32;
    Camera { name: camera.name.clone(), clip_from_local: camera.clip_from_local, resolution: [width, height] }
}

/// Which way is up in the scene (USD's `upAxis`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UpAxis {
    Y,
    Z,
}

/// The camera used when the scene has none: orthographic, looking at the
/// centre of `frame_lo..frame_hi` (the hair's bounding box) from the front
/// (from +Z with Y up, from -Y with Z up) and [`FALLBACK_ELEVATION_DEG`] above,
/// framing that box with a [`FALLBACK_MARGIN`] margin; near and far enclose
/// `scene_lo..scene_hi` (everything drawn). An empty frame box (lo > hi) falls
/// back to the scene box; both empty gives a unit box at the origin.
pub fn fallback_camera(frame_lo: Vec3, frame_hi: Vec3, scene_lo: Vec3, scene_hi: Vec3, up: UpAxis, resolution: [u32; 2]) -> Camera {
    let valid = |lo: Vec3, hi: Vec3| lo.is_finite() && hi.is_finite() && lo.cmple(hi).all();
    let (lo, hi) = if valid(frame_lo, frame_hi) {
        (frame_lo, frame_hi)
    } else if valid(scene_lo, scene_hi) {
        (scene_lo, scene_hi)
    } else {
        (Vec3::splat(-0.5), Vec3::splat(0.5))
    };
    let (slo, shi) = if valid(scene_lo, scene_hi) { (scene_lo.min(lo), scene_hi.max(hi)) } else { (lo, hi) };
    let centre = (lo + hi) * 0.5;
    let e = FALLBACK_ELEVATION_DEG.to_radians();
    // `forward`: from the eye into the scene.
    let (forward, world_up) = match up {
        UpAxis::Y => (Vec3::new(0.0, -e.sin(), -e.cos()), Vec3::Y),
        UpAxis::Z => (Vec3::new(0.0, e.cos(), -e.sin()), Vec3::Z),
    };
    let right = forward.cross(world_up).normalize();
    let cam_up = right.cross(forward);
    let corners = |lo: Vec3, hi: Vec3| {
        (0..8).map(move |k| Vec3::new(if k & 1 == 0 { lo.x } else { hi.x }, if k & 2 == 0 { lo.y } else { hi.y }, if k & 4 == 0 { lo.z } else { hi.z }))
    };
    let (mut half_w, mut half_h) = (0.0f32, 0.0f32);
    for c in corners(lo, hi) {
        half_w = half_w.max(right.dot(c - centre).abs());
        half_h = half_h.max(cam_up.dot(c - centre).abs());
    }
    let size = half_w.max(half_h).max(1e-6);
    half_w = half_w.max(size * 1e-3) * (1.0 + FALLBACK_MARGIN);
    half_h = half_h.max(size * 1e-3) * (1.0 + FALLBACK_MARGIN);
    let aspect = resolution[0].max(1) as f32 / resolution[1].max(1) as f32;
    if half_w / half_h < aspect {
        half_w = half_h * aspect;
    } else {
        half_h = half_w / aspect;
    }
    let (mut near, mut far) = (f32::INFINITY, f32::NEG_INFINITY);
    for c in corners(slo, shi) {
        let d = forward.dot(c - centre);
        near = near.min(d);
        far = far.max(d);
    }
    let pad = (far - near).abs().max(size) * 0.01;
    near -= pad;
    far += pad;
    // Rows of clip_from_local: x = right·(p - c) / half_w, y = up·(p - c) / half_h,
    // z = 2 (forward·(p - c) - near) / (far - near) - 1, w = 1.
    let row = |axis: Vec3, scale: f32, offset: f32| Vec4::new(axis.x * scale, axis.y * scale, axis.z * scale, -axis.dot(centre) * scale + offset);
    let zs = 2.0 / (far - near);
    let rows = [row(right, 1.0 / half_w, 0.0), row(cam_up, 1.0 / half_h, 0.0), row(forward, zs, -near * zs - 1.0), Vec4::W];
    let clip_from_local = Mat4::from_cols(rows[0], rows[1], rows[2], rows[3]).transpose();
    Camera { name: "(fallback: orthographic, front)".to_string(), clip_from_local, resolution }
}

/// The camera used when the scene has none, framed on `points` (everything
/// drawn: hair CVs and mesh vertices; non-finite ones ignored): orthographic,
/// from the front (from +Z with Y up, from -Y with Z up) and
/// [`FALLBACK_ELEVATION_DEG`] above, centred on the points' extent across the
/// view, which fills the image along its tighter axis but for a
/// [`FALLBACK_MARGIN`]; near and far enclose every point. No finite point:
/// a unit box at the origin.
pub fn fallback_camera_framing(points: &[Vec3], up: UpAxis, resolution: [u32; 2]) -> Camera {
    let e = FALLBACK_ELEVATION_DEG.to_radians();
    let (forward, world_up) = match up {
        UpAxis::Y => (Vec3::new(0.0, -e.sin(), -e.cos()), Vec3::Y),
        UpAxis::Z => (Vec3::new(0.0, e.cos(), -e.sin()), Vec3::Z),
    };
    let right = forward.cross(world_up).normalize();
    let cam_up = right.cross(forward);
    let (mut lo, mut hi) = (Vec3::INFINITY, Vec3::NEG_INFINITY);
    for p in points.iter().filter(|p| p.is_finite()) {
        let v = Vec3::new(right.dot(*p), cam_up.dot(*p), forward.dot(*p));
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.cmple(hi).all() {
        (lo, hi) = (Vec3::splat(-0.5), Vec3::splat(0.5));
    }
    let mid = (lo + hi) * 0.5;
    let centre = right * mid.x + cam_up * mid.y + forward * mid.z;
    let size = (hi - lo).max_element().max(1e-6);
    let mut half_w = (0.5 * (hi.x - lo.x)).max(size * 1e-3) * (1.0 + FALLBACK_MARGIN);
    let mut half_h = (0.5 * (hi.y - lo.y)).max(size * 1e-3) * (1.0 + FALLBACK_MARGIN);
    let aspect = resolution[0].max(1) as f32 / resolution[1].max(1) as f32;
    if half_w / half_h < aspect {
        half_w = half_h * aspect;
    } else {
        half_h = half_w / aspect;
    }
    let pad = size * 0.01;
    let (near, far) = (lo.z - mid.z - pad, hi.z - mid.z + pad);
    let row = |axis: Vec3, scale: f32, offset: f32| Vec4::new(axis.x * scale, axis.y * scale, axis.z * scale, -axis.dot(centre) * scale + offset);
    let zs = 2.0 / (far - near);
    let rows = [row(right, 1.0 / half_w, 0.0), row(cam_up, 1.0 / half_h, 0.0), row(forward, zs, -near * zs - 1.0), Vec4::W];
    let clip_from_local = Mat4::from_cols(rows[0], rows[1], rows[2], rows[3]).transpose();
    Camera { name: "(fallback: orthographic, front)".to_string(), clip_from_local, resolution }
}

/// A vertex in clip space with the values it carries.
#[derive(Clone, Copy, Debug)]
struct ClipVertex {
    clip: Vec4,
    ao: f32,
    indirect: Vec3,
}

impl ClipVertex {
    fn lerp(a: &Self, b: &Self, t: f32) -> Self {
        Self { clip: a.clip.lerp(b.clip, t), ao: a.ao + (b.ao - a.ao) * t, indirect: a.indirect.lerp(b.indirect, t) }
    }
}

/// Whether a clip-space point is inside the near plane (`z >= -w`) and in front of the eye.
fn in_front(c: Vec4) -> bool {
    c.z + c.w >= 0.0 && c.w >= NEAR_W
}

/// Sutherland–Hodgman against the near plane, then against w > 0.
fn clip_near(poly: &[ClipVertex]) -> Vec<ClipVertex> {
    let near = clip_plane(poly, |c| c.z + c.w);
    clip_plane(&near, |c| c.w - NEAR_W)
}

/// Keeps the part of a convex polygon where `distance >= 0` (a linear function of clip space).
fn clip_plane(poly: &[ClipVertex], distance: impl Fn(Vec4) -> f32) -> Vec<ClipVertex> {
    let mut out = Vec::with_capacity(poly.len() + 1);
    for i in 0..poly.len() {
        let a = &poly[i];
        let b = &poly[(i + 1) % poly.len()];
        let (da, db) = (distance(a.clip), distance(b.clip));
        if da >= 0.0 {
            out.push(*a);
        }
        if (da >= 0.0) != (db >= 0.0) {
            out.push(ClipVertex::lerp(a, b, da / (da - db)));
        }
    }
    out
}

/// A vertex in screen space: pixel position, NDC depth, 1/w, values over w.
#[derive(Clone, Copy, Debug)]
struct ScreenVertex {
    xy: Vec2,
    depth: f32,
    inv_w: f32,
    ao_w: f32,
    indirect_w: Vec3,
}

fn to_screen(v: &ClipVertex, size: Vec2) -> ScreenVertex {
    let inv_w = 1.0 / v.clip.w;
    let ndc = v.clip.truncate() * inv_w;
    ScreenVertex {
        xy: Vec2::new((ndc.x * 0.5 + 0.5) * size.x, (0.5 - ndc.y * 0.5) * size.y),
        depth: ndc.z,
        inv_w,
        ao_w: v.ao * inv_w,
        indirect_w: v.indirect * inv_w,
    }
}

fn edge(a: Vec2, b: Vec2, p: Vec2) -> f32 {
    (b.x - a.x) * (p.y - a.y) - (b.y - a.y) * (p.x - a.x)
}

/// Whether the camera is orthographic (w does not depend on position).
fn is_orthographic(camera: &Camera) -> bool {
    camera.clip_from_local.row(3).truncate().length_squared() == 0.0
}

fn raster_triangle(buf: &mut Buffers, v: [ScreenVertex; 3], ortho: bool) {
    let area = edge(v[0].xy, v[1].xy, v[2].xy);
    if !(area.abs() > 0.0) || !area.is_finite() {
        return;
    }
    let lo = v[0].xy.min(v[1].xy).min(v[2].xy);
    let hi = v[0].xy.max(v[1].xy).max(v[2].xy);
    let x0 = (lo.x - 0.5).ceil().max(0.0) as usize;
    let y0 = (lo.y - 0.5).ceil().max(0.0) as usize;
    let x1 = ((hi.x - 0.5).floor() as i64).min(buf.width as i64 - 1);
    let y1 = ((hi.y - 0.5).floor() as i64).min(buf.height as i64 - 1);
    if x1 < x0 as i64 || y1 < y0 as i64 {
        return;
    }
    let inv_area = 1.0 / area;
    for y in y0..=y1 as usize {
        for x in x0..=x1 as usize {
            let p = Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
            let b0 = edge(v[1].xy, v[2].xy, p) * inv_area;
            let b1 = edge(v[2].xy, v[0].xy, p) * inv_area;
            let b2 = edge(v[0].xy, v[1].xy, p) * inv_area;
            if b0 < 0.0 || b1 < 0.0 || b2 < 0.0 {
                continue;
            }
            let depth = b0 * v[0].depth + b1 * v[1].depth + b2 * v[2].depth;
            let i = y * buf.width + x;
            if !(depth < buf.depth[i]) {
                continue;
            }
            let inv_w = b0 * v[0].inv_w + b1 * v[1].inv_w + b2 * v[2].inv_w;
            let w = 1.0 / inv_w;
            let ao = (b0 * v[0].ao_w + b1 * v[1].ao_w + b2 * v[2].ao_w) * w;
            let ind = (v[0].indirect_w * b0 + v[1].indirect_w * b1 + v[2].indirect_w * b2) * w;
            buf.write(i, depth, if ortho { depth } else { w }, Cover::Mesh, ao, ind);
        }
    }
}

/// Pixels per scene unit of a length across the view at clip `w`.
fn pixels_per_unit(camera: &Camera, w: f32) -> f32 {
    let row0 = camera.clip_from_local.row(0).truncate();
    0.5 * camera.resolution[0] as f32 * row0.length() / w
}

/// A surfel disc seen through the camera: the ellipse `centre + a U + b V`,
/// `a² + b² <= 1` (the projection's Jacobian at the centre applied to two
/// orthogonal radii of the disc), with the NDC depth and `Z` varying along it.
#[derive(Clone, Copy, Debug)]
struct ScreenEllipse {
    u: Vec2,
    v: Vec2,
    /// 1 / det[U V].
    inv_det: f32,
    depth_uv: Vec2,
    z_uv: Vec2,
}

impl ScreenEllipse {
    /// `(a, b)` of a pixel offset from the centre.
    fn coords(&self, d: Vec2) -> Vec2 {
        Vec2::new(d.x * self.v.y - d.y * self.v.x, self.u.x * d.y - self.u.y * d.x) * self.inv_det
    }

    /// Half extents of the ellipse's bounding box, pixels.
    fn half_extent(&self) -> Vec2 {
        Vec2::new(self.u.x.hypot(self.v.x), self.u.y.hypot(self.v.y))
    }
}

/// The ellipse of a disc of `radius` at `p` facing `normal`; `Some(None)` when
/// it is seen edge-on (it covers no area), `None` when the disc crosses the
/// near or far plane (drawn facing the camera instead).
fn surfel_ellipse(camera: &Camera, p: Vec3, normal: Vec3, radius: f32, size: Vec2, ortho: bool) -> Option<Option<ScreenEllipse>> {
    let (a, b) = normal.any_orthonormal_pair();
    let project = |q: Vec3| -> Option<(Vec2, f32, f32)> {
        let clip = camera.clip_from_local * q.extend(1.0);
        if !in_front(clip) || !clip.is_finite() || clip.z > clip.w {
            return None;
        }
        let s = to_screen(&ClipVertex { clip, ao: 0.0, indirect: Vec3::ZERO }, size);
        Some((s.xy, s.depth, if ortho { s.depth } else { clip.w }))
    };
    let half = |axis: Vec3| -> Option<(Vec2, f32, f32)> {
        let (p0, d0, z0) = project(p - axis * radius)?;
        let (p1, d1, z1) = project(p + axis * radius)?;
        Some(((p1 - p0) * 0.5, (d1 - d0) * 0.5, (z1 - z0) * 0.5))
    };
    let (u, du, zu) = half(a)?;
    let (v, dv, zv) = half(b)?;
    let det = u.x * v.y - u.y * v.x;
    // Thinner than 1e-3 px² of area: edge-on.
    if !(det.abs() > 1e-3) || !det.is_finite() {
        return Some(None);
    }
    Some(Some(ScreenEllipse { u, v, inv_det: 1.0 / det, depth_uv: Vec2::new(du, dv), z_uv: Vec2::new(zu, zv) }))
}

/// One hair point's disc: see the module doc.
#[allow(clippy::too_many_arguments)]
fn raster_disc(buf: &mut Buffers, camera: &Camera, p: Vec3, width: f32, surfel: Option<(f32, Vec3)>, ao: f32, indirect: Vec3, ortho: bool) {
    let clip = camera.clip_from_local * p.extend(1.0);
    if !in_front(clip) || !clip.is_finite() {
        return;
    }
    let size = Vec2::new(buf.width as f32, buf.height as f32);
    let sv = to_screen(&ClipVertex { clip, ao, indirect }, size);
    let ppu = pixels_per_unit(camera, clip.w);
    let radius = 0.5 * width.max(0.0) * ppu;
    let mut r = if radius.is_finite() { radius } else { 0.0 };
    // The surfel: an ellipse when it has a normal, else a screen-aligned disc of its radius.
    let mut ellipse = None;
    if let Some((surfel_radius, normal)) = surfel {
        if surfel_radius > 0.0 && surfel_radius.is_finite() {
            let facing = normal.is_finite() && normal.length_squared() > 0.0;
            match facing.then(|| surfel_ellipse(camera, p, normal.normalize(), surfel_radius, size, ortho)).flatten() {
                Some(e) => ellipse = e,
                None => {
                    let s = surfel_radius * ppu;
                    if s.is_finite() {
                        r = r.max(s);
                    }
                }
            }
        }
    }
    let c = sv.xy;
    let mut half = Vec2::splat(r);
    if let Some(e) = &ellipse {
        half = half.max(e.half_extent());
    }
    // The pixel under the centre is always covered (at least 1 px), then every pixel centre within the discs.
    let cx = c.x.floor();
    let cy = c.y.floor();
    let x0 = (c.x - half.x - 0.5).ceil().min(cx).max(0.0) as i64;
    let y0 = (c.y - half.y - 0.5).ceil().min(cy).max(0.0) as i64;
    let x1 = ((c.x + half.x - 0.5).floor().max(cx) as i64).min(buf.width as i64 - 1);
    let y1 = ((c.y + half.y - 0.5).floor().max(cy) as i64).min(buf.height as i64 - 1);
    let z = if ortho { sv.depth } else { clip.w };
    for y in y0..=y1 {
        for x in x0..=x1 {
            let centre = Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
            let d = centre - c;
            // Inside the ellipse: its depth there; else inside the width disc (or under the centre): the centre's.
            let (depth, zz) = match ellipse.map(|e| (e, e.coords(d))) {
                Some((e, ab)) if ab.length_squared() <= 1.0 => (sv.depth + e.depth_uv.dot(ab), z + e.z_uv.dot(ab)),
                _ => {
                    let under = x as f32 == cx && y as f32 == cy;
                    if !under && d.length_squared() > r * r {
                        continue;
                    }
                    (sv.depth, z)
                }
            };
            let i = y as usize * buf.width + x as usize;
            if depth < buf.depth[i] {
                buf.write(i, depth, zz, Cover::Hair, ao, indirect);
            }
        }
    }
}

/// Draws the meshes, then the hair points, into buffers of the camera's resolution.
///
/// # Errors
/// Columns of different lengths, a triangle index out of range, an image size
/// of zero or more than 16384 on a side.
pub fn render(camera: &Camera, hair: &HairLayer, meshes: &[ShadedMesh]) -> Result<Buffers, PreviewError> {
    render_with_strands(camera, hair, &[], meshes).map(|(buf, _)| buf)
}

/// Draws the meshes and the hair points (the opaque layer), then every curve
/// of `strands` as a ribbon over them ([`ribbons`](self) module doc: coverage,
/// back to front, deterministic on any number of rayon threads).
///
/// # Errors
/// As [`render`]; a per-CV column whose length is not the prim's CV count.
pub fn render_with_strands(camera: &Camera, hair: &HairLayer, strands: &[StrandPrim], meshes: &[ShadedMesh]) -> Result<(Buffers, RibbonStats), PreviewError> {
    ribbons::check(strands)?;
    let [w, h] = camera.resolution;
    if w == 0 || h == 0 || w > 16384 || h > 16384 {
        return Err(PreviewError::Size { width: w, height: h });
    }
    let n = hair.p.len();
    check_len("hair widths", n, hair.width.len())?;
    check_len("hair ao", n, hair.ao.len())?;
    if let Some(ind) = &hair.indirect {
        check_len("hair indirect", n, ind.len())?;
    }
    if let Some(area) = &hair.area {
        check_len("hair area", n, area.len())?;
    }
    if let Some(normal) = &hair.normal {
        check_len("hair normals", n, normal.len())?;
    }
    for (k, m) in meshes.iter().enumerate() {
        check_len(format!("mesh {k} ao"), m.positions.len(), m.ao.len())?;
        if let Some(ind) = &m.indirect {
            check_len(format!("mesh {k} indirect"), m.positions.len(), ind.len())?;
        }
        if let Some(&vertex) = m.triangles.iter().flatten().find(|&&i| i as usize >= m.positions.len()) {
            return Err(PreviewError::Index { mesh: k, vertex, n_vertices: m.positions.len() });
        }
    }
    let mut buf = Buffers::new(w as usize, h as usize);
    buf.has_indirect = hair.indirect.is_some() || meshes.iter().any(|m| m.indirect.is_some());
    let ortho = is_orthographic(camera);
    let size = Vec2::new(w as f32, h as f32);
    for m in meshes {
        for t in &m.triangles {
            let poly: Vec<ClipVertex> = t
                .iter()
                .map(|&i| {
                    let i = i as usize;
                    ClipVertex {
                        clip: camera.clip_from_local * m.positions[i].extend(1.0),
                        ao: m.ao[i],
                        indirect: m.indirect.as_ref().map_or(Vec3::ZERO, |v| v[i]),
                    }
                })
                .collect();
            if poly.iter().any(|v| !v.clip.is_finite()) {
                continue;
            }
            let poly = clip_near(&poly);
            if poly.len() < 3 {
                continue;
            }
            let s: Vec<ScreenVertex> = poly.iter().map(|v| to_screen(v, size)).collect();
            for k in 1..s.len() - 1 {
                raster_triangle(&mut buf, [s[0], s[k], s[k + 1]], ortho);
            }
        }
    }
    for i in 0..n {
        let ind = hair.indirect.as_ref().map_or(Vec3::ZERO, |v| v[i]);
        let surfel = hair.area.as_ref().map(|a| {
            ((a[i].max(0.0) / std::f32::consts::PI).sqrt(), hair.normal.as_ref().map_or(Vec3::ZERO, |nrm| nrm[i]))
        });
        raster_disc(&mut buf, camera, hair.p[i], hair.width[i], surfel, hair.ao[i], ind, ortho);
    }
    buf.has_indirect |= strands.iter().any(|s| s.indirect.is_some());
    let stats = if strands.is_empty() { RibbonStats::default() } else { ribbons::draw(&mut buf, camera, strands, ortho) };
    Ok((buf, stats))
}

/// sRGB 8-bit to linear.
pub fn srgb8_to_linear(v: u8) -> f32 {
    let s = v as f32 / 255.0;
    if s <= 0.040_45 { s / 12.92 } else { ((s + 0.055) / 1.055).powf(2.4) }
}

/// [`BACKGROUND_SRGB`] in linear light (what partly covered pixels are mixed with).
pub fn background_linear() -> Vec3 {
    Vec3::new(srgb8_to_linear(BACKGROUND_SRGB[0]), srgb8_to_linear(BACKGROUND_SRGB[1]), srgb8_to_linear(BACKGROUND_SRGB[2]))
}

/// Linear to sRGB, 8 bit, clamped to [0, 1] (NaN gives 0).
pub fn srgb8(linear: f32) -> u8 {
    let c = if linear > 0.0 { linear.min(1.0) } else { 0.0 };
    let s = if c <= 0.003_130_8 { 12.92 * c } else { 1.055 * c.powf(1.0 / 2.4) - 0.055 };
    (s * 255.0 + 0.5).floor() as u8
}

/// How [`encode_png`] maps the indirect panel.
#[derive(Clone, Copy, Debug, Default)]
pub struct PngOptions {
    /// Indirect is shown as `indirect * scale`; `None`: [`auto_indirect_scale`].
    pub indirect_scale: Option<f32>,
}

/// The scale that maps the 99th percentile of the brightest channel of the
/// covered pixels' indirect to 1 (1 when there is none or it is all zero).
pub fn auto_indirect_scale(buf: &Buffers) -> f32 {
    let mut v: Vec<f32> = (0..buf.cover.len())
        .map(|i| buf.composite(i))
        .filter(|c| c.alpha > 0.0)
        .map(|c| c.indirect_value().max_element())
        .filter(|x| x.is_finite())
        .collect();
    if v.is_empty() {
        return 1.0;
    }
    v.sort_by(f32::total_cmp);
    let p = v[((v.len() - 1) as f64 * 0.99).round() as usize];
    if p > 0.0 { 1.0 / p } else { 1.0 }
}

/// The PNG picture (see the module doc) and the indirect scale used.
///
/// # Errors
/// Only if the encoder fails.
pub fn encode_png(buf: &Buffers, options: PngOptions) -> Result<(Vec<u8>, f32), PreviewError> {
    let scale = options.indirect_scale.unwrap_or_else(|| auto_indirect_scale(buf));
    let panels = if buf.has_indirect { 2 } else { 1 };
    let out_w = buf.width * panels;
    let mut rgb = vec![0u8; out_w * buf.height * 3];
    for y in 0..buf.height {
        for x in 0..buf.width {
            let i = y * buf.width + x;
            let c = buf.composite(i);
            for panel in 0..panels {
                let o = (y * out_w + panel * buf.width + x) * 3;
                // In linear light: what is drawn (premultiplied) over the background.
                let keep = 1.0 - c.alpha;
                let px = if c.alpha <= 0.0 {
                    BACKGROUND_SRGB
                } else if panel == 0 {
                    let grey = c.alpha - c.ao;
                    if keep <= 0.0 {
                        [srgb8(grey); 3]
                    } else {
                        let bg = background_linear();
                        [srgb8(grey + keep * bg.x), srgb8(grey + keep * bg.y), srgb8(grey + keep * bg.z)]
                    }
                } else {
                    let v = c.indirect * scale + background_linear() * keep.max(0.0);
                    [srgb8(v.x), srgb8(v.y), srgb8(v.z)]
                };
                rgb[o..o + 3].copy_from_slice(&px);
            }
        }
    }
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, out_w as u32, buf.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
        // Sub filter with zlib's best level: about 30% smaller than the default fast mode on these pictures.
        enc.set_filter(png::FilterType::Sub);
        enc.set_adaptive_filter(png::AdaptiveFilterType::NonAdaptive);
        enc.set_compression(png::Compression::Best);
        let mut writer = enc.write_header().map_err(|e| PreviewError::Encode(e.to_string()))?;
        writer.write_image_data(&rgb).map_err(|e| PreviewError::Encode(e.to_string()))?;
        writer.finish().map_err(|e| PreviewError::Encode(e.to_string()))?;
    }
    Ok((bytes, scale))
}

/// The EXR layers (see the module doc), ZIP-compressed float32.
///
/// # Errors
/// Only if the encoder fails.
pub fn encode_exr(buf: &Buffers) -> Result<Vec<u8>, PreviewError> {
    use exr::prelude::*;
    let n = buf.width * buf.height;
    let px: Vec<Composite> = (0..n).map(|i| buf.composite(i)).collect();
    let chan = |name: &str, f: &dyn Fn(&Composite) -> f32| AnyChannel::new(name, FlatSamples::F32(px.iter().map(f).collect()));
    // R/G/B premultiplied by A (OpenEXR's convention); ao and indirect are the values (not premultiplied).
    let shade = |c: &Composite| c.alpha - c.ao;
    let mut list = vec![
        chan("A", &|c| c.alpha),
        chan("R", &shade),
        chan("G", &shade),
        chan("B", &shade),
        chan("Z", &|c| c.z),
        chan("ao", &|c| c.ao_value()),
        chan("hair", &|c| c.hair),
    ];
    if buf.has_indirect {
        list.push(chan("indirect.R", &|c| c.indirect_value().x));
        list.push(chan("indirect.G", &|c| c.indirect_value().y));
        list.push(chan("indirect.B", &|c| c.indirect_value().z));
    }
    let layer = Layer::new(
        (buf.width, buf.height),
        LayerAttributes::named("hairgi-preview"),
        Encoding::SMALL_LOSSLESS,
        AnyChannels::sort(SmallVec::from_vec(list)),
    );
    let mut cursor = Cursor::new(Vec::new());
    Image::from_layer(layer).write().to_buffered(&mut cursor).map_err(|e| PreviewError::Encode(e.to_string()))?;
    Ok(cursor.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Orthographic camera: local (x, y) in [0, size] are pixel coordinates (y down);
    /// NDC z = -local z, so a larger local z is nearer the eye.
    fn ortho(size: u32) -> Camera {
        let s = size as f32;
        // ndc.x = 2x/s - 1, ndc.y = 1 - 2y/s (so local y grows down like pixels), ndc.z = -z.
        let rows = [Vec4::new(2.0 / s, 0.0, 0.0, -1.0), Vec4::new(0.0, -2.0 / s, 0.0, 1.0), Vec4::new(0.0, 0.0, -1.0, 0.0), Vec4::W];
        Camera { name: "test".into(), clip_from_local: Mat4::from_cols(rows[0], rows[1], rows[2], rows[3]).transpose(), resolution: [size, size] }
    }

    /// [`ortho`] with NDC z = -local z / 100, so discs tilted out of the image plane stay between near and far.
    fn ortho_deep(size: u32) -> Camera {
        let mut cam = ortho(size);
        cam.clip_from_local = Mat4::from_scale(Vec3::new(1.0, 1.0, 0.01)) * cam.clip_from_local;
        cam
    }

    fn tri(a: Vec3, b: Vec3, c: Vec3, ao: [f32; 3]) -> ShadedMesh {
        ShadedMesh { positions: vec![a, b, c], triangles: vec![[0, 1, 2]], ao: ao.to_vec(), indirect: None }
    }

    #[test]
    fn a_triangle_covers_the_pixel_centres_inside_it() {
        let cam = ortho(10);
        // Lower-left half of the square [0,10]^2 below the diagonal x = y (pixel y down).
        let m = tri(Vec3::new(0.0, 0.0, 0.0), Vec3::new(10.0, 10.0, 0.0), Vec3::new(0.0, 10.0, 0.0), [0.5; 3]);
        let buf = render(&cam, &HairLayer::default(), &[m]).unwrap();
        for y in 0..10 {
            for x in 0..10 {
                // Pixel centre (x+.5, y+.5) is inside (or on the edge) when x <= y.
                let inside = x <= y;
                assert_eq!(buf.cover[y * 10 + x] == Cover::Mesh, inside, "pixel ({x}, {y})");
            }
        }
        assert_eq!(buf.covered(), 55);
        assert!(buf.ao.iter().zip(&buf.cover).all(|(a, c)| (*c == Cover::Mesh) == (*a == 0.5)));
    }

    #[test]
    fn the_nearer_triangle_wins_whatever_the_order() {
        let cam = ortho(8);
        let quad = |z: f32, ao: f32| ShadedMesh {
            positions: vec![Vec3::new(0.0, 0.0, z), Vec3::new(8.0, 0.0, z), Vec3::new(8.0, 8.0, z), Vec3::new(0.0, 8.0, z)],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            ao: vec![ao; 4],
            indirect: None,
        };
        for order in [[0.5, -0.5], [-0.5, 0.5]] {
            let meshes: Vec<ShadedMesh> = order.iter().map(|&z| quad(z, if z > 0.0 { 0.25 } else { 0.75 })).collect();
            let buf = render(&cam, &HairLayer::default(), &meshes).unwrap();
            assert_eq!(buf.covered(), 64);
            // Local z = 0.5 is nearer (clip z = -0.5): its ao (0.25) is everywhere.
            assert!(buf.ao.iter().all(|&a| a == 0.25), "order {order:?}");
        }
    }

    #[test]
    fn values_are_interpolated_across_a_triangle() {
        let cam = ortho(100);
        let m = tri(Vec3::new(0.0, 0.0, 0.0), Vec3::new(100.0, 0.0, 0.0), Vec3::new(0.0, 100.0, 0.0), [0.0, 1.0, 0.0]);
        let buf = render(&cam, &HairLayer::default(), &[m]).unwrap();
        // ao = x / 100 at pixel centre x + 0.5.
        for x in [0usize, 10, 50, 90] {
            let a = buf.ao[5 * 100 + x];
            assert!((a - (x as f32 + 0.5) / 100.0).abs() < 1e-4, "x {x}: {a}");
        }
    }

    #[test]
    fn perspective_interpolation_is_perspective_correct() {
        // A plane receding from the eye: at the screen midpoint between its near and far
        // edges, the value is not the midpoint of the vertex values.
        let proj = Mat4::perspective_rh_gl(90f32.to_radians(), 1.0, 0.1, 100.0);
        let cam = Camera { name: "p".into(), clip_from_local: proj, resolution: [64, 64] };
        let y = -1.0;
        let m = ShadedMesh {
            positions: vec![Vec3::new(-50.0, y, -1.0), Vec3::new(50.0, y, -1.0), Vec3::new(50.0, y, -11.0), Vec3::new(-50.0, y, -11.0)],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            ao: vec![0.0, 0.0, 1.0, 1.0],
            indirect: None,
        };
        let buf = render(&cam, &HairLayer::default(), &[m]).unwrap();
        // Pixel row whose centre sees the plane at depth d: ndc.y = y / d (d > 0), pixel = (0.5 - ndc.y / 2) * 64.
        let row = 40usize;
        let ndc_y = 1.0 - 2.0 * (row as f32 + 0.5) / 64.0;
        let d = y / ndc_y; // distance in front of the eye
        let expected = (d - 1.0) / 10.0;
        let got = buf.ao[row * 64 + 32];
        assert_eq!(buf.cover[row * 64 + 32], Cover::Mesh);
        assert!((got - expected).abs() < 0.01, "ao {got}, expected {expected} at depth {d}");
        assert!((buf.z[row * 64 + 32] - d).abs() < 0.01 * d);
    }

    #[test]
    fn triangles_crossing_the_near_plane_are_clipped_not_dropped() {
        let proj = Mat4::perspective_rh_gl(90f32.to_radians(), 1.0, 0.5, 100.0);
        let cam = Camera { name: "p".into(), clip_from_local: proj, resolution: [32, 32] };
        // A floor from behind the eye (z = +5) to far in front (z = -20).
        let m = ShadedMesh {
            positions: vec![Vec3::new(-30.0, -1.0, 5.0), Vec3::new(30.0, -1.0, 5.0), Vec3::new(30.0, -1.0, -20.0), Vec3::new(-30.0, -1.0, -20.0)],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            ao: vec![0.3; 4],
            indirect: None,
        };
        let buf = render(&cam, &HairLayer::default(), &[m]).unwrap();
        // The lower half of the image sees the floor, the upper half does not.
        let bottom = (16..32).flat_map(|y| (0..32).map(move |x| y * 32 + x)).filter(|&i| buf.cover[i] == Cover::Mesh).count();
        let top = (0..16).flat_map(|y| (0..32).map(move |x| y * 32 + x)).filter(|&i| buf.cover[i] == Cover::Mesh).count();
        assert_eq!(top, 0);
        assert!(bottom > 16 * 32 * 9 / 10, "{bottom}");
    }

    #[test]
    fn a_disc_covers_its_projected_width_and_at_least_one_pixel() {
        let cam = ortho(40);
        // Diameter 10 px: pixel centres within 5 px of (20, 20).
        let hair = HairLayer { p: vec![Vec3::new(20.0, 20.0, 0.0)], width: vec![10.0], ao: vec![0.4], indirect: None, ..Default::default() };
        let buf = render(&cam, &hair, &[]).unwrap();
        let expected = (0..40 * 40)
            .filter(|i| Vec2::new((i % 40) as f32 + 0.5, (i / 40) as f32 + 0.5).distance_squared(Vec2::splat(20.0)) <= 25.0)
            .count();
        assert_eq!(buf.covered(), expected);
        assert!((76..=82).contains(&expected), "{expected}");
        assert!(buf.cover.iter().all(|c| *c != Cover::Mesh));
        // A far thinner hair still covers the pixel under it, only that one.
        let hair = HairLayer { p: vec![Vec3::new(7.3, 9.9, 0.0)], width: vec![0.01], ao: vec![0.4], indirect: None, ..Default::default() };
        let buf = render(&cam, &hair, &[]).unwrap();
        assert_eq!(buf.covered(), 1);
        assert_eq!(buf.cover[9 * 40 + 7], Cover::Hair);
        assert_eq!(buf.ao[9 * 40 + 7], 0.4);
    }

    #[test]
    fn a_surfel_disc_is_the_gi_disc_facing_its_normal() {
        let cam = ortho_deep(60);
        let pi = std::f32::consts::PI;
        let inside = |f: &dyn Fn(Vec2) -> bool| (0..60 * 60).filter(|i| f(Vec2::new((i % 60) as f32 + 0.5, (i / 60) as f32 + 0.5))).count();
        let c = Vec2::splat(30.0);
        // Radius 10 (area 100π) facing the camera (local +z is towards the eye), width 1: a 10 px disc.
        let one = |normal: Option<Vec<Vec3>>, width: f32| HairLayer {
            p: vec![Vec3::new(30.0, 30.0, 0.0)],
            width: vec![width],
            ao: vec![0.3],
            indirect: None,
            area: Some(vec![100.0 * pi]),
            normal,
        };
        let facing = render(&cam, &one(Some(vec![Vec3::Z]), 1.0), &[]).unwrap();
        assert_eq!(facing.hair_covered(), inside(&|q| q.distance_squared(c) <= 100.0));
        assert!(facing.ao.iter().zip(&facing.cover).all(|(a, k)| (*k == Cover::Hair) == (*a == 0.3)));
        // Without normals it faces the camera: the same disc.
        assert_eq!(render(&cam, &one(None, 1.0), &[]).unwrap().cover, facing.cover);
        // Tilted 60° about the x axis: an ellipse, half as tall (semi-axes 10 and 5 px).
        let t = 60f32.to_radians();
        let tilted = render(&cam, &one(Some(vec![Vec3::new(0.0, t.sin(), t.cos())]), 1.0), &[]).unwrap();
        let ellipse = |q: Vec2| ((q.x - 30.0) / 10.0).powi(2) + ((q.y - 30.0) / 5.0).powi(2) <= 1.0;
        let expected = inside(&ellipse);
        let hits = (0..60 * 60).filter(|&i| tilted.cover[i] == Cover::Hair).collect::<Vec<_>>();
        let agree = hits.iter().filter(|&&i| ellipse(Vec2::new((i % 60) as f32 + 0.5, (i / 60) as f32 + 0.5))).count();
        assert!(hits.len().abs_diff(expected) <= 2 && agree + 2 >= expected, "{} {expected} {agree}", hits.len());
        // Its depth tilts with it: the far edge (+y in local, up the image) is deeper than the near one.
        assert!(tilted.depth[26 * 60 + 30] != tilted.depth[34 * 60 + 30]);
        // Edge-on: only the width disc (diameter 4 px) is left.
        let edge = render(&cam, &one(Some(vec![Vec3::Y]), 4.0), &[]).unwrap();
        assert_eq!(edge.hair_covered(), inside(&|q| q.distance_squared(c) <= 4.0));
        // A width wider than the surfel wins: diameter max(width, 2 sqrt(area / π)).
        let wide = render(&cam, &one(Some(vec![Vec3::Z]), 30.0), &[]).unwrap();
        assert_eq!(wide.hair_covered(), inside(&|q| q.distance_squared(c) <= 225.0));
        // A zero area: the width disc as without area.
        let mut none = one(Some(vec![Vec3::Z]), 4.0);
        none.area = Some(vec![0.0]);
        assert_eq!(render(&cam, &none, &[]).unwrap().hair_covered(), edge.hair_covered());
        // Tilted out past the far plane (of the shallow camera): drawn facing the camera, not lost.
        let clipped = render(&ortho(60), &one(Some(vec![Vec3::new(0.0, t.sin(), t.cos())]), 1.0), &[]).unwrap();
        assert_eq!(clipped.hair_covered(), facing.hair_covered());
    }

    #[test]
    fn a_tilted_surfel_is_depth_tested_across_its_extent() {
        // A disc tilted 45° through a mesh plane at z = 0: half of it is in front, half hidden.
        let cam = ortho_deep(40);
        let m = ShadedMesh {
            positions: vec![Vec3::new(0.0, 0.0, 0.0), Vec3::new(40.0, 0.0, 0.0), Vec3::new(40.0, 40.0, 0.0), Vec3::new(0.0, 40.0, 0.0)],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            ao: vec![0.1; 4],
            indirect: None,
        };
        let n = Vec3::new(0.0, 1.0, 1.0).normalize();
        let hair = HairLayer {
            p: vec![Vec3::new(20.0, 20.0, 0.01)],
            width: vec![0.1],
            ao: vec![0.9],
            indirect: None,
            area: Some(vec![std::f32::consts::PI * 100.0]),
            normal: Some(vec![n]),
        };
        let buf = render(&cam, &hair, &[m]).unwrap();
        // n = (0, 1, 1)/√2: local z = -(y - 20) on the disc, so pixel rows above the centre (y < 20) are nearer.
        assert_eq!(buf.cover[15 * 40 + 20], Cover::Hair);
        assert_eq!(buf.cover[25 * 40 + 20], Cover::Mesh);
        let hair_px = buf.hair_covered();
        assert!((100..=130).contains(&hair_px), "{hair_px}");
    }

    #[test]
    fn a_disc_shrinks_with_distance_in_perspective() {
        let proj = Mat4::perspective_rh_gl(60f32.to_radians(), 1.0, 0.1, 100.0);
        let cam = Camera { name: "p".into(), clip_from_local: proj, resolution: [200, 200] };
        let count = |z: f32| {
            let hair = HairLayer { p: vec![Vec3::new(0.0, 0.0, z)], width: vec![0.5], ao: vec![0.0], indirect: None, ..Default::default() };
            render(&cam, &hair, &[]).unwrap().covered() as f32
        };
        // Diameter in px = 0.5 * 100 / tan(30°) / d: area ∝ 1/d².
        let (near, far) = (count(-2.0), count(-4.0));
        let d_px = 0.5 * 100.0 / 30f32.to_radians().tan() / 2.0;
        assert!((near - std::f32::consts::PI * d_px * d_px / 4.0).abs() < 0.1 * near, "{near} vs {d_px} px");
        assert!((near / far - 4.0).abs() < 0.5, "{near} {far}");
    }

    #[test]
    fn hair_behind_a_mesh_is_hidden_and_in_front_is_drawn() {
        let cam = ortho(20);
        let m = ShadedMesh {
            positions: vec![Vec3::new(0.0, 0.0, 0.0), Vec3::new(20.0, 0.0, 0.0), Vec3::new(20.0, 20.0, 0.0), Vec3::new(0.0, 20.0, 0.0)],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            ao: vec![0.1; 4],
            indirect: None,
        };
        let hair = HairLayer {
            p: vec![Vec3::new(5.0, 5.0, -0.5), Vec3::new(15.0, 15.0, 0.5)],
            width: vec![4.0, 4.0],
            ao: vec![0.9, 0.8],
            indirect: None,
            ..Default::default()
        };
        let buf = render(&cam, &hair, &[m]).unwrap();
        assert_eq!(buf.cover[5 * 20 + 5], Cover::Mesh);
        assert_eq!(buf.ao[5 * 20 + 5], 0.1);
        assert_eq!(buf.cover[15 * 20 + 15], Cover::Hair);
        assert_eq!(buf.ao[15 * 20 + 15], 0.8);
    }

    #[test]
    fn bad_columns_and_indices_are_errors() {
        let cam = ortho(4);
        let hair = HairLayer { p: vec![Vec3::ZERO], width: vec![], ao: vec![0.0], indirect: None, ..Default::default() };
        assert!(matches!(render(&cam, &hair, &[]), Err(PreviewError::Length { .. })));
        let mut m = tri(Vec3::ZERO, Vec3::X, Vec3::Y, [0.0; 3]);
        m.triangles[0][2] = 3;
        assert!(matches!(render(&cam, &HairLayer::default(), &[m]), Err(PreviewError::Index { vertex: 3, .. })));
        let cam0 = Camera { resolution: [0, 4], ..ortho(4) };
        assert!(matches!(render(&cam0, &HairLayer::default(), &[]), Err(PreviewError::Size { .. })));
    }

    #[test]
    fn the_fallback_camera_frames_the_hair_box() {
        for up in [UpAxis::Y, UpAxis::Z] {
            let (lo, hi) = (Vec3::new(-1.0, 2.0, -3.0), Vec3::new(4.0, 6.0, 1.0));
            let cam = fallback_camera(lo, hi, lo - 10.0, hi + 10.0, up, [300, 200]);
            let mut min = Vec2::splat(f32::INFINITY);
            let mut max = Vec2::splat(f32::NEG_INFINITY);
            for k in 0..8 {
                let c = Vec3::new(if k & 1 == 0 { lo.x } else { hi.x }, if k & 2 == 0 { lo.y } else { hi.y }, if k & 4 == 0 { lo.z } else { hi.z });
                let px = cam.project(c).unwrap();
                min = min.min(px);
                max = max.max(px);
                let clip = cam.clip_from_local * c.extend(1.0);
                assert!(clip.z > -1.0 && clip.z < 1.0);
            }
            assert!(min.cmpge(Vec2::ZERO).all() && max.cmple(Vec2::new(300.0, 200.0)).all(), "{up:?} {min} {max}");
            // Framed, not lost in the middle: one axis fills (1 - margin) of the image.
            let fill = ((max.x - min.x) / 300.0).max((max.y - min.y) / 200.0);
            assert!(fill > 0.85, "{up:?} fill {fill}");
            // Up is up: the top of the box (higher along the up axis) is nearer the top of the image.
            let top = if up == UpAxis::Y { Vec3::new(1.5, 6.0, -1.0) } else { Vec3::new(1.5, 4.0, 1.0) };
            let bottom = if up == UpAxis::Y { Vec3::new(1.5, 2.0, -1.0) } else { Vec3::new(1.5, 4.0, -3.0) };
            assert!(cam.project(top).unwrap().y < cam.project(bottom).unwrap().y);
            // Seen from the front: for Y up, +Z is nearer the eye than -Z.
            let near = cam.clip_from_local * if up == UpAxis::Y { Vec4::new(1.5, 4.0, 1.0, 1.0) } else { Vec4::new(1.5, -3.0, 0.0, 1.0) };
            let far = cam.clip_from_local * if up == UpAxis::Y { Vec4::new(1.5, 4.0, -3.0, 1.0) } else { Vec4::new(1.5, 6.0, 0.0, 1.0) };
            assert!(near.z < far.z, "{up:?}");
        }
    }

    #[test]
    fn png_has_an_ao_panel_and_an_indirect_panel() {
        let cam = ortho(6);
        let mut m = tri(Vec3::new(0.0, 0.0, 0.0), Vec3::new(6.0, 0.0, 0.0), Vec3::new(0.0, 6.0, 0.0), [0.5; 3]);
        m.indirect = Some(vec![Vec3::new(0.2, 0.1, 0.0); 3]);
        let buf = render(&cam, &HairLayer::default(), &[m]).unwrap();
        let (bytes, scale) = encode_png(&buf, PngOptions::default()).unwrap();
        assert!((scale - 5.0).abs() < 1e-4, "{scale}");
        let dec = png::Decoder::new(Cursor::new(&bytes));
        let mut reader = dec.read_info().unwrap();
        let mut data = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut data).unwrap();
        assert_eq!((info.width, info.height), (12, 6));
        let px = |x: usize, y: usize| [data[(y * 12 + x) * 3], data[(y * 12 + x) * 3 + 1], data[(y * 12 + x) * 3 + 2]];
        assert_eq!(px(0, 0), [srgb8(0.5); 3]);
        assert_eq!(px(6, 0), [255, srgb8(0.5), 0]);
        assert_eq!(px(5, 5), BACKGROUND_SRGB);
        assert_eq!(px(11, 5), BACKGROUND_SRGB);
        // Without indirect: one panel.
        let buf = render(&cam, &HairLayer::default(), &[tri(Vec3::ZERO, Vec3::X, Vec3::Y, [0.0; 3])]).unwrap();
        let (bytes, _) = encode_png(&buf, PngOptions { indirect_scale: Some(1.0) }).unwrap();
        let info = png::Decoder::new(Cursor::new(&bytes)).read_info().unwrap().info().clone();
        assert_eq!((info.width, info.height), (6, 6));
    }

    #[test]
    fn exr_holds_the_values() {
        use exr::prelude::*;
        let cam = ortho(4);
        let mut m = tri(Vec3::new(0.0, 0.0, 0.2), Vec3::new(4.0, 0.0, 0.2), Vec3::new(0.0, 4.0, 0.2), [0.25; 3]);
        m.indirect = Some(vec![Vec3::new(0.1, 0.2, 0.3); 3]);
        let buf = render(&cam, &HairLayer::default(), &[m]).unwrap();
        let bytes = encode_exr(&buf).unwrap();
        let image = read().no_deep_data().largest_resolution_level().all_channels().first_valid_layer().all_attributes()
            .from_buffered(Cursor::new(bytes)).unwrap();
        let layer = &image.layer_data;
        assert_eq!(layer.size, Vec2(4, 4));
        let get = |name: &str, x: usize, y: usize| {
            let c = layer.channel_data.list.iter().find(|c| c.name == *name).unwrap_or_else(|| panic!("{name}"));
            c.sample_data.value_by_flat_index(y * 4 + x).to_f32()
        };
        assert_eq!(get("ao", 0, 0), 0.25);
        assert_eq!(get("R", 0, 0), 0.75);
        assert_eq!(get("A", 0, 0), 1.0);
        assert_eq!(get("A", 3, 3), 0.0);
        assert_eq!(get("indirect.B", 1, 1), 0.3);
        assert_eq!(get("hair", 1, 1), 0.0);
        assert!((get("Z", 0, 0) + 0.2).abs() < 1e-6);
        assert_eq!(get("Z", 3, 3), f32::INFINITY);
    }

    #[test]
    fn rendering_is_deterministic() {
        let cam = resized(&fallback_camera(Vec3::splat(-1.0), Vec3::splat(1.0), Vec3::splat(-2.0), Vec3::splat(2.0), UpAxis::Y, [64, 48]), 64);
        let hair = HairLayer {
            p: (0..500).map(|i| Vec3::new((i as f32 * 0.37).sin(), (i as f32 * 0.11).cos(), (i as f32 * 0.07).sin())).collect(),
            width: vec![0.05; 500],
            ao: (0..500).map(|i| (i % 7) as f32 / 7.0).collect(),
            indirect: Some(vec![Vec3::splat(0.1); 500]),
            ..Default::default()
        };
        let a = encode_png(&render(&cam, &hair, &[]).unwrap(), PngOptions::default()).unwrap();
        let b = encode_png(&render(&cam, &hair, &[]).unwrap(), PngOptions::default()).unwrap();
        assert_eq!(a, b);
        assert_eq!(cam.resolution, [64, 48]);
    }
}
