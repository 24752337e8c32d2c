//! Every hair curve as a camera-facing ribbon of its width, composited by coverage.
//!
//! 1. **Tessellate** (one rayon task per curve, order kept): each segment of a
//!    curve is cut into pieces at most [`RIBBON_PIECE_PX`] long on screen (at
//!    most [`MAX_PIECES_PER_SEGMENT`]; linear curves are not cut), and at each
//!    cut the curve's position, width and the per-CV `ao` / `indirect` are
//!    evaluated with the curve's basis ([`CurveSet::vertex_f32`]), as a
//!    renderer interpolates a vertex primvar. A sample behind the eye or past
//!    the far plane breaks the ribbon there.
//! 2. **Sort** the pieces front to back by their mean depth (ties by their
//!    order in the input: a total order, so the result does not depend on the
//!    sort's threads) and bin them into [`TILE_PX`]-pixel tiles in that order.
//! 3. **Draw** (one rayon task per tile): a pixel centre between a piece's
//!    two ends (where the curve goes on, the mitre that bisects the joint;
//!    where it starts or ends, the square cut: so consecutive pieces neither
//!    draw a pixel twice on the inside of a bend nor leave a wedge out on the
//!    outside, which a ribbon wider than its pieces showed as tick marks
//!    along its edges) is covered by `clamp(r + 1/2 − d, 0, 1) · min(1, 2 r_w)`, where
//!    `d` is its distance to the piece, `r_w` the ribbon's half width in pixels
//!    there and `r = max(r_w, 1/2)`: a ribbon is drawn at least one pixel wide,
//!    and one thinner than a pixel is that much more transparent, so its
//!    coverage summed across it is its width in pixels and many thin hairs
//!    build up a soft mass. Each piece is composited *under* the ones in front
//!    of it (premultiplied: coverage, `ao`, `indirect`; the same picture as
//!    drawing back to front *over*), where it is in front of the opaque layer
//!    (meshes and hair points) drawn before, and *over* what the pixel holds
//!    where it is nearer than all of that (the sort is by the pieces' mean
//!    depth: of two ribbons side by side at about one depth, the one behind
//!    showed in tick marks along the other's edge); a pixel whose ribbon coverage has
//!    reached [`OPAQUE`] takes no more pieces (dense hair is drawn only as
//!    deep as it shows). Each pixel sees the pieces in the same order whatever
//!    the thread count: deterministic.
//!
//! Cost: `cargo test --release -p hairgi --lib -- --ignored preview_timing --nocapture`
//! (30,000 B-spline curves × 32 CVs, 960 × 540): 1.3–1.7 CPU s with the PNG,
//! measured on the 2-core development machine under a load average of 11.

use glam::{Vec2, Vec3};
use rayon::prelude::*;

use super::{in_front, pixels_per_unit, Buffers, PreviewError};
use crate::curves::CurveSet;
use crate::types::{Camera, CurveType};

/// Longest piece of a ribbon on screen, pixels: a cubic segment longer than
/// this is cut into pieces (at most [`MAX_PIECES_PER_SEGMENT`]).
pub const RIBBON_PIECE_PX: f32 = 8.0;

/// At most this many pieces per curve segment.
pub const MAX_PIECES_PER_SEGMENT: usize = 16;

/// Ribbon coverage from which a pixel takes no more pieces (what lies behind
/// would change it by less than 1/4 of an 8-bit level).
pub const OPAQUE: f32 = 0.999;

/// Side of the square tiles the ribbons are drawn in, pixels (one rayon task each).
pub const TILE_PX: usize = 32;

/// One hair prim's curves with the transfer stage's per-CV results.
#[derive(Clone, Debug)]
pub struct StrandPrim {
    /// The validated curves, local space; invalid curves are not drawn.
    pub curves: CurveSet,
    /// Per CV, in the prim's `points` order: 0 = open, 1 = fully occluded.
    pub ao: Vec<f32>,
    /// Per CV, linear RGB; `None` when the frame has none.
    pub indirect: Option<Vec<Vec3>>,
    /// Diameter used when the prim has no usable widths (the bake's `default_width`).
    pub default_width: f32,
}

impl StrandPrim {
    /// Number of CVs, valid curves or not.
    fn n_cvs(&self) -> usize {
        let n = self.curves.n_curves();
        if n == 0 { 0 } else { self.curves.first_cv(n - 1) + self.curves.cvs(n - 1).len() }
    }
}

/// Counts of what the ribbons drawing did ([`super::render_with_strands`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RibbonStats {
    /// Valid curves tessellated.
    pub curves: usize,
    /// Ribbon pieces that reach the image.
    pub pieces: usize,
}

/// A ribbon sample on screen.
#[derive(Clone, Copy, Debug)]
struct RibbonVertex {
    xy: Vec2,
    /// NDC depth (the z-buffer's).
    depth: f32,
    /// The EXR `Z`: clip `w` (perspective) or NDC depth (orthographic).
    z: f32,
    /// Half the ribbon's width, pixels.
    half_width: f32,
    ao: f32,
    indirect: Vec3,
    /// A piece joins the previous sample to this one.
    joined: bool,
}

/// Checks the per-CV columns against the curves.
pub(super) fn check(strands: &[StrandPrim]) -> Result<(), PreviewError> {
    for s in strands {
        let n = s.n_cvs();
        super::check_len(format!("{} ao", s.curves.name()), n, s.ao.len())?;
        if let Some(ind) = &s.indirect {
            super::check_len(format!("{} indirect", s.curves.name()), n, ind.len())?;
        }
    }
    Ok(())
}

fn tessellate(camera: &Camera, prim: &StrandPrim, i: usize, size: Vec2, ortho: bool) -> Vec<RibbonVertex> {
    let set = &prim.curves;
    if !set.is_valid(i) {
        return Vec::new();
    }
    let n = set.segment_count(i);
    let (start, m) = (set.first_cv(i), set.cvs(i).len());
    let ao = &prim.ao[start..start + m];
    let indirect = prim.indirect.as_ref().map(|v| &v[start..start + m]);
    let mut out = Vec::with_capacity(2 * n + 1);
    let mut joined = false;
    let mut emit = |u: f32, out: &mut Vec<RibbonVertex>| {
        let clip = camera.clip_from_local * set.position(i, u).extend(1.0);
        if !clip.is_finite() || !in_front(clip) || clip.z > clip.w {
            joined = false;
            return;
        }
        let inv_w = 1.0 / clip.w;
        let (nx, ny, nz) = (clip.x * inv_w, clip.y * inv_w, clip.z * inv_w);
        let half_width = 0.5 * set.width(i, u).unwrap_or(prim.default_width) * pixels_per_unit(camera, clip.w);
        out.push(RibbonVertex {
            xy: Vec2::new((nx * 0.5 + 0.5) * size.x, (0.5 - ny * 0.5) * size.y),
            depth: nz,
            z: if ortho { nz } else { clip.w },
            half_width: if half_width.is_finite() { half_width.max(0.0) } else { 0.0 },
            ao: set.vertex_f32(i, ao, u),
            indirect: indirect.map_or(Vec3::ZERO, |v| set.vertex_vec3(i, v, u)),
            joined,
        });
        joined = true;
    };
    let nf = n as f32;
    for k in 0..n {
        let pieces = match set.curve_type() {
            CurveType::Linear => 1,
            CurveType::Cubic => {
                let at = |t: f32| camera.project(set.position(i, (k as f32 + t) / nf));
                match (at(0.0), at(0.5), at(1.0)) {
                    (Some(a), Some(b), Some(c)) => {
                        let len = a.distance(b) + b.distance(c);
                        if len.is_finite() { ((len / RIBBON_PIECE_PX).ceil() as usize).clamp(1, MAX_PIECES_PER_SEGMENT) } else { 1 }
                    }
                    _ => 1,
                }
            }
        };
        for j in 0..pieces {
            emit((k as f32 + j as f32 / pieces as f32) / nf, &mut out);
        }
    }
    emit(1.0, &mut out);
    out
}

/// What one tile accumulates, premultiplied, `TILE_PX`² pixels.
struct TileAccum {
    /// Pixels of the tile whose coverage reached [`OPAQUE`].
    opaque: usize,
    alpha: Vec<f32>,
    ao: Vec<f32>,
    indirect: Vec<Vec3>,
    z: Vec<f32>,
    /// Depth (NDC) of the nearest piece drawn into each pixel.
    front: Vec<f32>,
}

/// Draws every valid curve of `strands` over what `buf` holds (see the module doc).
pub(super) fn draw(buf: &mut Buffers, camera: &Camera, strands: &[StrandPrim], ortho: bool) -> RibbonStats {
    let size = Vec2::new(buf.width as f32, buf.height as f32);
    let jobs: Vec<(usize, usize)> = strands.iter().enumerate().flat_map(|(k, s)| (0..s.curves.n_curves()).map(move |i| (k, i))).collect();
    let per_curve: Vec<Vec<RibbonVertex>> = jobs.par_iter().map(|&(k, i)| tessellate(camera, &strands[k], i, size, ortho)).collect();
    let curves = jobs.iter().filter(|&&(k, i)| strands[k].curves.is_valid(i)).count();
    let verts: Vec<RibbonVertex> = per_curve.into_iter().flatten().collect();
    // A piece is (mean depth, index of its second vertex); only those that can reach the image.
    let mut pieces: Vec<(f32, usize)> = (1..verts.len())
        .into_par_iter()
        .filter_map(|b| {
            let (va, vb) = (&verts[b - 1], &verts[b]);
            if !vb.joined {
                return None;
            }
            let reach = va.half_width.max(vb.half_width).max(0.5) + 0.5;
            let (lo, hi) = (va.xy.min(vb.xy) - reach, va.xy.max(vb.xy) + reach);
            let on_screen = hi.x >= 0.0 && hi.y >= 0.0 && lo.x <= size.x && lo.y <= size.y;
            let depth = 0.5 * (va.depth + vb.depth);
            (on_screen && depth.is_finite()).then_some((depth, b))
        })
        .collect();
    pieces.par_sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    // The pieces' ends and joints in drawing order, so that the tiles read
    // them in sequence.
    let sorted: Vec<Piece> = pieces.par_iter().map(|&(_, b)| Piece::of(&verts, b)).collect();
    drop(verts);
    let (tiles_x, tiles_y) = (buf.width.div_ceil(TILE_PX), buf.height.div_ceil(TILE_PX));
    let mut bins: Vec<Vec<u32>> = vec![Vec::new(); tiles_x * tiles_y];
    let tile_of = |v: f32, n: usize| ((v.max(0.0) as usize) / TILE_PX).min(n - 1);
    for (k, piece) in sorted.iter().enumerate() {
        let (lo, hi) = piece.bounds();
        for ty in tile_of(lo.y, tiles_y)..=tile_of(hi.y, tiles_y) {
            for tx in tile_of(lo.x, tiles_x)..=tile_of(hi.x, tiles_x) {
                bins[ty * tiles_x + tx].push(k as u32);
            }
        }
    }
    let (width, height) = (buf.width, buf.height);
    let base_depth = &buf.depth;
    let tiles: Vec<TileAccum> = bins
        .par_iter()
        .enumerate()
        .map(|(t, list)| {
            let (x0, y0) = ((t % tiles_x) * TILE_PX, (t / tiles_x) * TILE_PX);
            let (x_end, y_end) = ((x0 + TILE_PX).min(width), (y0 + TILE_PX).min(height));
            let n = TILE_PX * TILE_PX;
            let mut acc = TileAccum { opaque: 0, alpha: vec![0.0; n], ao: vec![0.0; n], indirect: vec![Vec3::ZERO; n], z: vec![f32::INFINITY; n], front: vec![f32::INFINITY; n] };
            let n_pixels = (x_end - x0) * (y_end - y0);
            for &k in list {
                // Every pixel of the tile is opaque: no later piece can change it.
                if acc.opaque == n_pixels {
                    break;
                }
                raster_piece(&mut acc, &sorted[k as usize], (x0, y0, x_end, y_end), base_depth, width);
            }
            acc
        })
        .collect();
    for (t, acc) in tiles.iter().enumerate() {
        let (x0, y0) = ((t % tiles_x) * TILE_PX, (t / tiles_x) * TILE_PX);
        for y in y0..(y0 + TILE_PX).min(height) {
            for x in x0..(x0 + TILE_PX).min(width) {
                let (i, j) = (y * width + x, (y - y0) * TILE_PX + (x - x0));
                buf.strand_alpha[i] = acc.alpha[j];
                buf.strand_ao[i] = acc.ao[j];
                buf.strand_indirect[i] = acc.indirect[j];
                buf.strand_z[i] = acc.z[j];
            }
        }
    }
    RibbonStats { curves, pieces: pieces.len() }
}

/// One piece of a ribbon, from sample `a` to `b`, with the joints to its
/// neighbours on the curve: the unit normal of the line that bisects the
/// joint (the mitre), pointing along the curve; `None` where the ribbon
/// starts or ends (cut square) or bends by more than a right angle.
#[derive(Clone, Copy, Debug)]
struct Piece {
    a: RibbonVertex,
    b: RibbonVertex,
    mitre_a: Option<Vec2>,
    mitre_b: Option<Vec2>,
}

impl Piece {
    /// The piece joining `verts[b - 1]` to `verts[b]` (which is `joined`).
    fn of(verts: &[RibbonVertex], b: usize) -> Piece {
        let (a, v) = (verts[b - 1], verts[b]);
        let dir = |p: &RibbonVertex, q: &RibbonVertex| (q.xy - p.xy).try_normalize();
        let d = dir(&a, &v);
        let mitre = |o: Option<Vec2>| match (o, d) {
            (Some(o), Some(d)) if o.dot(d) > 0.0 => (o + d).try_normalize(),
            _ => None,
        };
        let before = (b >= 2 && a.joined).then(|| dir(&verts[b - 2], &a)).flatten();
        let after = (b + 1 < verts.len() && verts[b + 1].joined).then(|| dir(&v, &verts[b + 1])).flatten();
        Piece { a, b: v, mitre_a: mitre(before), mitre_b: mitre(after) }
    }

    /// A pixel centre farther than this from the piece's line is not covered.
    fn reach(&self) -> f32 {
        self.a.half_width.max(self.b.half_width).max(0.5) + 0.5
    }

    /// The screen box every pixel it covers lies in: a mitred end reaches at
    /// most `reach` past its sample along the piece (the joint bends by less
    /// than a right angle), so within twice `reach` of it.
    fn bounds(&self) -> (Vec2, Vec2) {
        let reach = self.reach() * if self.mitre_a.is_some() || self.mitre_b.is_some() { 2.0 } else { 1.0 };
        (self.a.xy.min(self.b.xy) - reach, self.a.xy.max(self.b.xy) + reach)
    }
}

/// Composites one piece over the tile (see the module doc). Row by row, only
/// the pixels whose centre can be covered are visited: on a row, both the
/// projection parameter `t` and the signed distance across the piece are
/// linear in x, so each gives an interval.
fn raster_piece(acc: &mut TileAccum, piece: &Piece, tile: (usize, usize, usize, usize), base_depth: &[f32], width: usize) {
    let (a, b) = (&piece.a, &piece.b);
    let (x0, y0, x_end, y_end) = tile;
    let reach = piece.reach();
    let (lo, hi) = piece.bounds();
    let py0 = (lo.y.floor().max(0.0) as usize).max(y0);
    let py1 = (hi.y.ceil().max(0.0) as usize).min(y_end);
    let bx0 = (lo.x.floor().max(0.0) as usize).max(x0);
    let bx1 = (hi.x.ceil().max(0.0) as usize).min(x_end);
    if py0 >= py1 || bx0 >= bx1 {
        return;
    }
    let d = b.xy - a.xy;
    let len_sq = d.length_squared();
    let degenerate = !(len_sq > 1e-12);
    let (inv_len_sq, inv_len) = if degenerate { (0.0, 0.0) } else { (1.0 / len_sq, 1.0 / len_sq.sqrt()) };
    // How far past its ends (in t) a mitred end can reach.
    let (ext_a, ext_b) = (if piece.mitre_a.is_some() { reach * inv_len } else { 0.0 }, if piece.mitre_b.is_some() { reach * inv_len } else { 0.0 });
    for y in py0..py1 {
        let py = y as f32 + 0.5;
        // x interval of the row where -ext_a <= t < 1 + ext_b and |distance across| < reach, one pixel wider for safety.
        let (mut xa, mut xb) = (bx0 as f32, bx1 as f32);
        if !degenerate {
            let mut clamp_to = |c0: f32, c1: f32, lo_v: f32, hi_v: f32| {
                // c0 + c1 * px in [lo_v, hi_v]
                if c1.abs() > 1e-12 {
                    let (u, v) = ((lo_v - c0) / c1, (hi_v - c0) / c1);
                    xa = xa.max(u.min(v) - 0.5 - 1.0);
                    xb = xb.min(u.max(v) - 0.5 + 2.0);
                } else if c0 < lo_v || c0 > hi_v {
                    xb = xa;
                }
            };
            // t(px) = ((px - ax) dx + (py - ay) dy) / L²
            clamp_to(((py - a.xy.y) * d.y - a.xy.x * d.x) * inv_len_sq, d.x * inv_len_sq, -ext_a, 1.0 + ext_b);
            // s(px) = ((px - ax) dy - (py - ay) dx) / L
            clamp_to((-a.xy.x * d.y - (py - a.xy.y) * d.x) * inv_len, d.y * inv_len, -reach, reach);
        }
        if !(xb > xa) {
            continue;
        }
        let px0 = (xa.max(bx0 as f32) as usize).max(bx0);
        let px1 = (xb.ceil().max(0.0) as usize).min(bx1);
        for x in px0..px1 {
            let j = (y - y0) * TILE_PX + (x - x0);
            let p = Vec2::new(x as f32 + 0.5, py);
            let (t, dist) = if !degenerate {
                let t = (p - a.xy).dot(d) * inv_len_sq;
                // A pixel belongs to the piece between its two ends: the
                // mitre of a joint (so that the pieces of a bend tile it, no
                // pixel drawn twice on the inside nor left out on the
                // outside), else the square cut through the sample.
                let after_a = match piece.mitre_a {
                    Some(m) => (p - a.xy).dot(m) >= 0.0,
                    None => t >= 0.0,
                };
                let before_b = match piece.mitre_b {
                    Some(m) => (p - b.xy).dot(m) < 0.0,
                    None => t < 1.0,
                };
                if !(after_a && before_b) {
                    continue;
                }
                (t.clamp(0.0, 1.0), (p - (a.xy + d * t)).length())
            } else {
                (0.0, p.distance(a.xy))
            };
            let r_w = a.half_width + (b.half_width - a.half_width) * t;
            let cover = (r_w.max(0.5) + 0.5 - dist).min(1.0);
            let alpha = cover * (2.0 * r_w).min(1.0);
            if !(alpha > 0.0) {
                continue;
            }
            let depth = a.depth + (b.depth - a.depth) * t;
            if !(depth < base_depth[y * width + x]) {
                continue;
            }
            let (ao, indirect) = (a.ao + (b.ao - a.ao) * t, a.indirect + (b.indirect - a.indirect) * t);
            if depth < acc.front[j] {
                // In front of everything the pixel holds (the pieces are
                // sorted by their mean depth, so two ribbons side by side at
                // about one depth arrive in alternating order piece by
                // piece: drawn under, the one behind showed through in tick
                // marks along the other's edge): over it.
                let was_opaque = acc.alpha[j] >= OPAQUE;
                let keep = 1.0 - alpha;
                acc.alpha[j] = alpha + keep * acc.alpha[j];
                acc.ao[j] = alpha * ao + keep * acc.ao[j];
                acc.indirect[j] = indirect * alpha + acc.indirect[j] * keep;
                acc.front[j] = depth;
                if !was_opaque && acc.alpha[j] >= OPAQUE {
                    acc.opaque += 1;
                }
            } else {
                if acc.alpha[j] >= OPAQUE {
                    continue;
                }
                // Front to back: this piece shows through what is in front of it.
                let w = alpha * (1.0 - acc.alpha[j]);
                acc.alpha[j] += w;
                if acc.alpha[j] >= OPAQUE {
                    acc.opaque += 1;
                }
                acc.ao[j] += w * ao;
                acc.indirect[j] += indirect * w;
            }
            acc.z[j] = acc.z[j].min(a.z + (b.z - a.z) * t);
        }
    }
}

#[cfg(test)]
mod tests {
    use glam::{Mat4, Vec4};

    use super::super::{encode_png, render_with_strands, srgb8, Cover, HairLayer, PngOptions, ShadedMesh, BACKGROUND_SRGB};
    use super::*;
    use crate::rng::SplitMix64;
    use crate::types::{CurveBasis, CurveWrap, HairCurves, Interpolation, Primvar};

    /// Orthographic: local (x, y) in [0, size] are pixels (y down), NDC z = -z / 100.
    fn ortho(size: u32) -> Camera {
        let s = size as f32;
        let rows = [Vec4::new(2.0 / s, 0.0, 0.0, -1.0), Vec4::new(0.0, -2.0 / s, 0.0, 1.0), Vec4::new(0.0, 0.0, -0.01, 0.0), Vec4::W];
        Camera { name: "test".into(), clip_from_local: Mat4::from_cols(rows[0], rows[1], rows[2], rows[3]).transpose(), resolution: [size, size] }
    }

    fn prim(curve_type: CurveType, basis: CurveBasis, counts: Vec<i32>, points: Vec<Vec3>, width: f32, ao: Vec<f32>) -> StrandPrim {
        let hair = HairCurves {
            name: "/Hair".into(),
            curve_type,
            basis,
            wrap: CurveWrap::Nonperiodic,
            curve_vertex_counts: counts,
            points,
            widths: Some(Primvar { values: vec![width], interpolation: Interpolation::Constant }),
            display_color: None,
            curve_ids: None,
        };
        let (curves, _) = crate::curves::validate(hair).unwrap();
        StrandPrim { curves, ao, indirect: None, default_width: 0.01 }
    }

    /// `n` vertical B-spline curves of 8 CVs hanging over x in [8, 56], y from 8 to 56, slightly wavy.
    fn groom(n: usize, width: f32, ao: impl Fn(usize, usize) -> f32) -> StrandPrim {
        let mut rng = SplitMix64::new(7);
        let (mut pts, mut values) = (Vec::new(), Vec::new());
        for c in 0..n {
            let x = 8.0 + 48.0 * rng.next_f32();
            let z = rng.next_f32();
            for k in 0..8 {
                let y = 8.0 + 48.0 * k as f32 / 7.0;
                pts.push(Vec3::new(x + 1.5 * (k as f32 + c as f32).sin(), y, z));
                values.push(ao(c, k));
            }
        }
        prim(CurveType::Cubic, CurveBasis::Bspline, vec![8; n], pts, width, values)
    }

    fn png_pixels(buf: &Buffers) -> Vec<[u8; 3]> {
        let (bytes, _) = encode_png(buf, PngOptions { indirect_scale: Some(1.0) }).unwrap();
        let mut reader = png::Decoder::new(std::io::Cursor::new(&bytes)).read_info().unwrap();
        let mut data = vec![0; reader.output_buffer_size()];
        reader.next_frame(&mut data).unwrap();
        data.chunks(3).map(|c| [c[0], c[1], c[2]]).collect()
    }

    #[test]
    fn a_groom_of_uniform_ao_shows_its_grey_within_one_level() {
        let cam = ortho(64);
        for ao in [0.0f32, 0.3, 0.75] {
            // 2000 thin hairs (0.3 px wide) over a ground of the same ao, and a patch of background above it.
            let strands = [groom(2000, 0.3, |_, _| ao)];
            let ground = ShadedMesh {
                positions: vec![Vec3::new(0.0, 32.0, -1.0), Vec3::new(64.0, 32.0, -1.0), Vec3::new(64.0, 64.0, -1.0), Vec3::new(0.0, 64.0, -1.0)],
                triangles: vec![[0, 1, 2], [0, 2, 3]],
                ao: vec![ao; 4],
                indirect: None,
            };
            let (buf, stats) = render_with_strands(&cam, &HairLayer::default(), &strands, &[ground]).unwrap();
            assert_eq!(stats.curves, 2000);
            let px = png_pixels(&buf);
            let grey = srgb8(1.0 - ao) as i32;
            let near = |p: [u8; 3]| p.iter().all(|&c| (c as i32 - grey).abs() <= 1);
            // Over the ground: hair and ground are the same grey, so every pixel is it.
            let over_ground: Vec<usize> = (32 * 64..64 * 64).collect();
            assert!(over_ground.iter().all(|&i| near(px[i])), "ao {ao}");
            // Over the background: where the hair covers the pixel fully, the grey; partly, a mix with the slate.
            let top: Vec<usize> = (18 * 64..30 * 64).filter(|i| (12..52).contains(&(i % 64))).collect();
            let full: Vec<usize> = top.iter().copied().filter(|&i| buf.composite(i).alpha > 0.999).collect();
            assert!(full.len() > top.len() / 2, "{} of {}", full.len(), top.len());
            assert!(full.iter().all(|&i| near(px[i])), "ao {ao}");
            assert!(top.iter().all(|&i| px[i] != BACKGROUND_SRGB));
        }
    }

    #[test]
    fn a_thin_hair_is_at_least_a_pixel_wide_and_covers_its_width() {
        let cam = ortho(40);
        for width in [0.1f32, 0.4, 1.0, 3.0] {
            // A horizontal linear hair across the image at y = 20.3.
            let strands = [prim(CurveType::Linear, CurveBasis::Bezier, vec![2], vec![Vec3::new(-5.0, 20.3, 0.0), Vec3::new(45.0, 20.3, 0.0)], width, vec![0.5, 0.5])];
            let (buf, _) = render_with_strands(&cam, &HairLayer::default(), &strands, &[]).unwrap();
            for x in [3usize, 17, 30] {
                let column: f32 = (0..40).map(|y| buf.strand_alpha[y * 40 + x]).sum();
                // Summed across the hair, its coverage is its width in pixels.
                assert!((column - width).abs() < 0.02 * width.max(1.0), "width {width}: {column}");
                // Drawn on at least one pixel, and nowhere fully opaque when thinner than a pixel.
                assert!(buf.strand_alpha[20 * 40 + x] > 0.0);
                let max = (0..40).map(|y| buf.strand_alpha[y * 40 + x]).fold(0.0f32, f32::max);
                assert!(max <= width.min(1.0) + 1e-6, "{max}");
            }
            assert_eq!(buf.cover.iter().filter(|c| **c != Cover::Background).count(), 0);
        }
    }

    #[test]
    fn a_wide_ribbon_bent_at_its_joints_has_no_gaps_and_no_doubled_pixels() {
        let cam = ortho(96);
        // A linear hair 16 px wide zigzagging by 53° at each of its CVs, ao 0.5.
        let pts: Vec<Vec3> = (0..5).map(|k| Vec3::new(8.0 + 20.0 * k as f32, if k % 2 == 0 { 40.0 } else { 50.0 }, 0.0)).collect();
        let strands = [prim(CurveType::Linear, CurveBasis::Bezier, vec![5], pts.clone(), 16.0, vec![0.5; 5])];
        let (buf, _) = render_with_strands(&cam, &HairLayer::default(), &strands, &[]).unwrap();
        // The ribbon the mitred pieces make: a pixel belongs to the piece
        // between the bisectors of its joints and is covered by its distance
        // to that piece's line (anti-aliased over a pixel).
        let xy: Vec<Vec2> = pts.iter().map(|p| p.truncate()).collect();
        let dirs: Vec<Vec2> = xy.windows(2).map(|w| (w[1] - w[0]).normalize()).collect();
        let coverage = |p: Vec2| {
            let k = (0..dirs.len())
                .find(|&k| (k == 0 || (p - xy[k]).dot(dirs[k - 1] + dirs[k]) >= 0.0) && (k + 1 == dirs.len() || (p - xy[k + 1]).dot(dirs[k] + dirs[k + 1]) < 0.0))
                .unwrap();
            let d = (p - xy[k]).perp_dot(dirs[k]).abs();
            (8.5 - d).clamp(0.0, 1.0)
        };
        let (mut inside, mut wrong) = (0, Vec::new());
        for y in 0..96 {
            for x in 13..84 {
                // (away from the square-cut ends)
                let (p, i) = (Vec2::new(x as f32 + 0.5, y as f32 + 0.5), y * 96 + x);
                let want = coverage(p);
                inside += (want == 1.0) as usize;
                if (buf.strand_alpha[i] - want).abs() > 0.02 {
                    wrong.push((x, y, buf.strand_alpha[i], want));
                }
            }
        }
        assert!(inside > 1000, "{inside}");
        // Square cuts at the joints left a wedge out on the outside of every
        // bend and drew the inside's edge pixels twice.
        assert!(wrong.is_empty(), "{} pixels off: {:?}", wrong.len(), &wrong[..wrong.len().min(8)]);
    }

    #[test]
    fn of_two_ribbons_side_by_side_the_nearer_shows_along_its_whole_length() {
        let cam = ortho(64);
        // Two wide vertical ribbons overlapping by 6 px: A (ao 0) flat at
        // z = 0, B (ao 1) zigzagging in depth between ±0.1 from CV to CV, so
        // that every piece of B has A's mean depth and is nearer than A over
        // half its length (the pieces are sorted by their mean depth: drawn
        // in that order alone, A hid B there, in tick marks piece by piece).
        let a: Vec<Vec3> = (0..9).map(|k| Vec3::new(26.0, 4.0 + 7.0 * k as f32, 0.0)).collect();
        let zb = |k: usize| if k.is_multiple_of(2) { 0.1 } else { -0.1 };
        let b: Vec<Vec3> = (0..9).map(|k| Vec3::new(36.0, 4.0 + 7.0 * k as f32, zb(k))).collect();
        let strands = [
            prim(CurveType::Linear, CurveBasis::Bezier, vec![9], a, 16.0, vec![0.0; 9]),
            prim(CurveType::Linear, CurveBasis::Bezier, vec![9], b, 16.0, vec![1.0; 9]),
        ];
        let (buf, _) = render_with_strands(&cam, &HairLayer::default(), &strands, &[]).unwrap();
        // In the overlap (x in 29..33), the nearer one's ao (larger z is
        // nearer to the ortho camera).
        let (mut checked, mut wrong) = (0, 0);
        for y in 6..58 {
            let f = (y as f32 + 0.5 - 4.0) / 7.0;
            let k = f.floor() as usize;
            let z = zb(k) + (zb(k + 1) - zb(k)) * (f - k as f32);
            if z.abs() < 0.03 {
                continue; // where they cross
            }
            let want = if z > 0.0 { 1.0 } else { 0.0 };
            for x in 29..33 {
                checked += 1;
                wrong += ((buf.composite(y * 64 + x).ao_value() - want).abs() > 0.02) as usize;
            }
        }
        assert!(checked > 100, "{checked}");
        assert_eq!(wrong, 0, "of {checked} pixels of the overlap, these show the ribbon behind");
    }

    #[test]
    fn the_grey_follows_the_ao_along_the_curve() {
        let cam = ortho(64);
        // A wide B-spline hair from x = 4 to 60, ao 0 at the root to 1 at the tip, interpolated with the basis.
        let pts: Vec<Vec3> = (0..8).map(|k| Vec3::new(4.0 + 8.0 * k as f32, 32.0, 0.0)).collect();
        let ao: Vec<f32> = (0..8).map(|k| k as f32 / 7.0).collect();
        let strands = [prim(CurveType::Cubic, CurveBasis::Bspline, vec![8], pts, 6.0, ao)];
        let (buf, _) = render_with_strands(&cam, &HairLayer::default(), &strands, &[]).unwrap();
        // The (unpinned) B-spline runs from x = 12 to 52; a B-spline reproduces a linear function, so the
        // ao the basis gives at a pixel centre is (x - 4) / 56 there.
        let shown: Vec<f32> = (13..51).map(|x| buf.composite(32 * 64 + x).ao_value()).collect();
        assert!(shown.windows(2).all(|w| w[1] > w[0]), "{shown:?}");
        for (k, v) in shown.iter().enumerate() {
            let x = 13.5 + k as f32;
            assert!((v - (x - 4.0) / 56.0).abs() < 0.01, "x {x}: {v}");
        }
        // Beyond the curve's ends nothing is drawn.
        assert_eq!(buf.strand_alpha[32 * 64 + 8], 0.0);
        assert_eq!(buf.strand_alpha[32 * 64 + 56], 0.0);
    }

    #[test]
    fn ribbons_behind_a_mesh_are_hidden_and_in_front_are_drawn() {
        let cam = ortho(32);
        let wall = ShadedMesh {
            positions: vec![Vec3::new(16.0, 0.0, 0.0), Vec3::new(32.0, 0.0, 0.0), Vec3::new(32.0, 32.0, 0.0), Vec3::new(16.0, 32.0, 0.0)],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            ao: vec![0.1; 4],
            indirect: None,
        };
        let hair = |z: f32| prim(CurveType::Linear, CurveBasis::Bezier, vec![2], vec![Vec3::new(0.0, 10.2, z), Vec3::new(32.0, 10.2, z)], 2.0, vec![0.9, 0.9]);
        let (behind, _) = render_with_strands(&cam, &HairLayer::default(), &[hair(-0.5)], std::slice::from_ref(&wall)).unwrap();
        let (front, _) = render_with_strands(&cam, &HairLayer::default(), &[hair(0.5)], &[wall]).unwrap();
        let i_left = 10 * 32 + 8;
        let i_right = 10 * 32 + 24;
        assert!((behind.composite(i_left).ao_value() - 0.9).abs() < 1e-5);
        assert_eq!(behind.strand_alpha[i_right], 0.0);
        assert!((behind.composite(i_right).ao_value() - 0.1).abs() < 1e-6);
        assert!((front.composite(i_right).ao_value() - 0.9).abs() < 1e-5);
    }

    #[test]
    fn ribbons_do_not_depend_on_the_thread_count() {
        let proj = Mat4::perspective_rh_gl(40f32.to_radians(), 1.5, 0.1, 100.0) * Mat4::from_translation(Vec3::new(-32.0, -32.0, -90.0));
        let cam = Camera { name: "p".into(), clip_from_local: proj, resolution: [96, 64] };
        let mut strands = vec![groom(300, 0.2, |c, k| ((c * 7 + k) % 11) as f32 / 10.0)];
        strands[0].indirect = Some((0..300 * 8).map(|i| Vec3::new((i % 5) as f32 * 0.1, 0.2, 0.3)).collect());
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let (buf, stats) = render_with_strands(&cam, &HairLayer::default(), &strands, &[]).unwrap();
                (encode_png(&buf, PngOptions::default()).unwrap(), buf.strand_alpha, stats)
            })
        };
        let one = run(1);
        assert!(one.2.pieces >= 300 * 5, "{:?}", one.2);
        for threads in [2, 3] {
            let other = run(threads);
            assert_eq!(one.0, other.0);
            assert_eq!(one.1.iter().map(|a| a.to_bits()).collect::<Vec<_>>(), other.1.iter().map(|a| a.to_bits()).collect::<Vec<_>>());
        }
    }

    #[test]
    fn a_column_of_the_wrong_length_is_an_error() {
        let mut s = groom(3, 0.5, |_, _| 0.2);
        s.ao.pop();
        assert!(matches!(render_with_strands(&ortho(8), &HairLayer::default(), &[s], &[]), Err(PreviewError::Length { .. })));
    }

    /// `cargo test --release -p hairgi --lib -- --ignored preview_timing --nocapture`:
    /// 30,000 B-spline curves × 32 CVs at 960 × 540, perspective, on 1 and 2 threads.
    #[test]
    #[ignore]
    fn preview_timing() {
        let mut rng = SplitMix64::new(11);
        let (n, m) = (30_000usize, 32usize);
        let (mut pts, mut ao) = (Vec::with_capacity(n * m), Vec::with_capacity(n * m));
        for _ in 0..n {
            // Roots on the upper half of a unit sphere, hanging down 1.5 units with a little wave.
            let (a, b) = (rng.next_f32() * std::f32::consts::TAU, rng.next_f32() * 1.4);
            let root = Vec3::new(b.sin() * a.cos(), b.cos(), b.sin() * a.sin());
            for k in 0..m {
                let s = k as f32 / (m - 1) as f32;
                pts.push(root * (1.0 + 0.2 * s) - Vec3::Y * 1.5 * s * s + Vec3::X * 0.05 * (9.0 * s + a).sin());
                ao.push(s * 0.8);
            }
        }
        let mut strands = vec![prim(CurveType::Cubic, CurveBasis::Bspline, vec![m as i32; n], pts, 0.004, ao)];
        strands[0].indirect = Some(vec![Vec3::new(0.1, 0.05, 0.02); n * m]);
        let proj = Mat4::perspective_rh_gl(35f32.to_radians(), 16.0 / 9.0, 0.1, 100.0) * Mat4::look_at_rh(Vec3::new(0.0, 0.0, 4.0), Vec3::new(0.0, -0.2, 0.0), Vec3::Y);
        let cam = Camera { name: "p".into(), clip_from_local: proj, resolution: [960, 540] };
        // CPU seconds of this process (user + system), from /proc (Linux; clock ticks of 1/100 s).
        let cpu = || -> f64 {
            let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
            let fields: Vec<&str> = stat.rsplit(')').next().unwrap_or("").split_whitespace().collect();
            let tick = |i: usize| fields.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
            (tick(11) + tick(12)) / 100.0
        };
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            for _ in 0..3 {
                let (t, c) = (std::time::Instant::now(), cpu());
                let (buf, stats) = pool.install(|| render_with_strands(&cam, &HairLayer::default(), &strands, &[]).unwrap());
                let t_render = t.elapsed().as_secs_f64();
                let (png, _) = encode_png(&buf, PngOptions::default()).unwrap();
                println!(
                    "{threads} thread(s): render {t_render:.2} s, with PNG {:.2} s wall, {:.2} CPU s; {} pieces, {} hair pixels, {} bytes",
                    t.elapsed().as_secs_f64(),
                    cpu() - c,
                    stats.pieces,
                    buf.hair_covered(),
                    png.len()
                );
            }
        }
    }
}
