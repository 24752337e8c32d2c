//! Splats: occluders into micro-buffer pixels.
//!
//! - [`splat`]: a blob of given solid angle around a direction (clusters, small
//!   discs, strand sub-pieces), with soft edges;
//! - [`raster_disc`]: a near disc ray-cast through every candidate pixel
//!   (exact visibility);
//! - [`splat_strand`]: a strand piece, cut into sub-pieces no longer than a
//!   pixel, each splatted with its own distance and projected area;
//! - [`raster_strand`]: a near strand wider than three pixels, ray-cast
//!   as an opaque capsule (exact visibility, as for wide discs).

use super::buffer::{GatherCfg, GatherOut, Kind, Pixels};
use super::microbuffer::CubeLayout;
use glam::Vec3;

/// Smallest splat footprint, pixels across.
pub const MIN_FOOTPRINT: f32 = 1.5;
/// Width of a splat's soft edge, pixels.
pub const RAMP: f32 = 2.0;
/// A blob narrower than this many pixels (angular radius) is splatted
/// bilinearly into the 2 × 2 pixels around its direction: a tent two pixels
/// wide, continuous in the direction, so that the count per pixel of many
/// small blobs does not fluctuate. A strand's sub-piece that narrow goes
/// into the one pixel its direction falls in: its sub-pieces are a pixel
/// long each, so together they box-filter the strand along its length,
/// with a quarter of the pixel updates (the AO's error the same or lower;
/// docs/error-vs-time.md, 0.11).
pub const BILINEAR_BELOW: f32 = 0.5;

/// A strand piece is cut into at most this many sub-pieces.
pub const MAX_STRAND_PIECES: usize = 16;

/// One splat's amounts: opaque coverage (`omega_cover` steradians of it, in
/// colour `col_cover`) and hair (`omega_depth` steradians of projected strand
/// area, in colour `col_depth`), spread over the same footprint.
#[derive(Clone, Copy, Debug, Default)]
pub struct Blob {
    pub omega_cover: f32,
    pub col_cover: Vec3,
    pub omega_depth: f32,
    pub col_depth: Vec3,
    /// The footprint is at least this angular radius (radians): the
    /// silhouette a cluster of hair spreads its optical depth over.
    pub min_radius: f32,
    /// The hair channel is one strand piece (`Kind::Piece`), not a cluster
    /// of strands (`Kind::Depth`).
    pub piece: bool,
}

impl Blob {
    #[inline]
    fn hair_kind(&self) -> Kind {
        if self.piece {
            Kind::Piece
        } else {
            Kind::Depth
        }
    }
}

/// Adds a blob around unit direction `dir` at `depth`, weighted by `fall`.
/// The footprint is a disc of angular radius α, from the larger of the solid
/// angle (ω = 2π(1 − cos α)) and `blob.min_radius`, at least
/// [`MIN_FOOTPRINT`] pixels wide, with edges ramped over [`RAMP`] pixels; the
/// amounts are scaled so that each channel covers exactly its solid angle
/// (coverage fraction or optical depth × pixel solid angle, summed).
///
/// The ramp and the minimum width matter: binning sub-pixel discs by their
/// centre alone makes the count per pixel fluctuate, and clamping then loses
/// coverage (about 15% on a finely tiled disc). A strand's sub-piece below
/// [`BILINEAR_BELOW`] does go to the one pixel of its direction: its amount
/// there is below π/4 (no clamp) and pieces composite as a product of
/// transmittances, which binning does not bias.
pub fn splat(cfg: &GatherCfg, px: &mut Pixels, hits: &mut Vec<(u32, f32)>, dir: Vec3, blob: &Blob, depth: f32, fall: f32) {
    footprint(cfg, hits, dir, blob, fall, |p, k| {
        if px.w[p] > 0.0 {
            if blob.omega_cover > 0.0 {
                px.add(p, depth, blob.omega_cover * k, Kind::Coverage, blob.col_cover);
            }
            if blob.omega_depth > 0.0 {
                px.add(p, depth, blob.omega_depth * k, blob.hair_kind(), blob.col_depth);
            }
        }
    });
}

/// The pixels a blob around unit `dir` covers and, for each, the factor k
/// such that its amount there is `ω · k` for either channel (so that the
/// amounts × pixel solid angles sum to ω · `fall`): [`splat`]'s footprint,
/// handed to `sink` pixel by pixel.
pub fn footprint(cfg: &GatherCfg, hits: &mut Vec<(u32, f32)>, dir: Vec3, blob: &Blob, fall: f32, sink: impl FnMut(usize, f32)) {
    footprint_in(cfg, hits, dir, blob, fall, sink, false)
}

/// [`footprint`]; `generic`: find the pixels by the cube's general cone
/// search, not by face windows (the reference the windows are tested
/// against).
fn footprint_in(cfg: &GatherCfg, hits: &mut Vec<(u32, f32)>, dir: Vec3, blob: &Blob, fall: f32, mut sink: impl FnMut(usize, f32), generic: bool) {
    let l = cfg.layout;
    let (face, u, v) = CubeLayout::face_uv(dir);
    let res = l.res;
    let h = 2.0 / res as f32;
    let col0 = (((u + 1.0) / h) as usize).min(res - 1);
    let row0 = (((v + 1.0) / h) as usize).min(res - 1);
    let p0 = face * res * res + row0 * res + col0;
    let d0 = l.domega[p0];
    let pa = d0.sqrt(); // angular size of a pixel here
    let omega = blob.omega_cover.max(blob.omega_depth);
    let alpha_blob = cap_radius(omega).max(blob.min_radius);
    if alpha_blob <= BILINEAR_BELOW * pa {
        if blob.piece {
            sink(p0, fall / d0);
            return;
        }
        for (p, w) in bilinear_taps(res, face, u, v) {
            if w > 0.0 {
                sink(p, fall * w / l.domega[p]);
            }
        }
        return;
    }
    let alpha = alpha_blob.max(0.5 * MIN_FOOTPRINT * pa);
    let reach = alpha + 0.5 * RAMP * pa; // the ramp reaches 0 there
    hits.clear();
    let mut sum = 0.0;
    // The ramp is 1 within α − pa and 0 beyond α + pa (chord length ≈ angle
    // for the small angles that matter here): a square root only between.
    let (inner, outer) = ((alpha - 0.5 * RAMP * pa).max(0.0), alpha + 0.5 * RAMP * pa);
    let (inner2, outer2) = (inner * inner, outer * outer);
    let mut visit = |p: usize, hits: &mut Vec<(u32, f32)>| {
        let ang2 = (l.dir[p] - dir).length_squared();
        if ang2 >= outer2 {
            return;
        }
        let ramp = if ang2 <= inner2 { 1.0 } else { ((alpha - ang2.sqrt()) / (RAMP * pa) + 0.5).clamp(0.0, 1.0) };
        if ramp > 0.0 {
            hits.push((p as u32, ramp));
            sum += ramp * l.domega[p];
        }
    };
    if reach < 0.5 && !generic {
        // A box of face pixels holds the footprint, clipped to the face;
        // where it crosses an edge, the neighbour face's own box holds the
        // rest (at a corner, the two neighbours').
        let last = res as i32 - 1;
        // The cone's rim towards ±u and ±v of the face (the box of these
        // four and the axis, padded by a pixel, holds the rim's projection).
        // (Only where the footprint crosses an edge of its face.)
        let rim_points = || {
            let fk = face / 2;
            let (ea, eb) = (Vec3::AXES[(fk + 1) % 3], Vec3::AXES[(fk + 2) % 3]);
            let t = reach.tan();
            let rim = |e: Vec3| {
                let tangent = (e - dir * e.dot(dir)).normalize_or_zero();
                [dir + tangent * t, dir - tangent * t]
            };
            let ([p0, p1], [p2, p3]) = (rim(ea), rim(eb));
            [dir, p0, p1, p2, p3]
        };
        // The box of face `f`'s pixels about the rim's projection, padded
        // by a pixel: (first column, last column, first row, last row).
        let window = |f: usize, rim: &[Vec3; 5]| -> (i32, i32, i32, i32) {
            let (mut ulo, mut uhi, mut vlo, mut vhi) = (f32::INFINITY, f32::NEG_INFINITY, f32::INFINITY, f32::NEG_INFINITY);
            for &q in rim {
                match CubeLayout::face_uv_on(f, q) {
                    Some((qu, qv)) => {
                        ulo = ulo.min(qu);
                        uhi = uhi.max(qu);
                        vlo = vlo.min(qv);
                        vhi = vhi.max(qv);
                    }
                    // Behind the face's plane: the box is unbounded that way.
                    None => (ulo, uhi, vlo, vhi) = (-2.0, 2.0, -2.0, 2.0),
                }
            }
            (floor_i((ulo + 1.0) / h) - 1, floor_i((uhi + 1.0) / h) + 1, floor_i((vlo + 1.0) / h) - 1, floor_i((vhi + 1.0) / h) + 1)
        };
        let mut scan = |f: usize, (c0, c1, r0, r1): (i32, i32, i32, i32), hits: &mut Vec<(u32, f32)>| {
            let base = f * res * res;
            for row in r0.max(0)..=r1.min(last) {
                for col in c0.max(0)..=c1.min(last) {
                    visit(base + row as usize * res + col as usize, hits);
                }
            }
        };
        // The footprint's own face: the box about (u, v) that holds every
        // direction within the chord `reach` of `dir` (the angle
        // θ = 2·asin(reach/2)): gnomonic coordinates move by at most
        // tan θ·(1 + r²)/(1 − r·tan θ) for an angle θ from a point at
        // r = |(u, v)| (outwards along r, where they stretch most), a box
        // less than half the padded one of the rim points. The neighbour
        // faces, where it crosses an edge, take the rim points' box.
        // (reach < 0.5 and r ≤ √2: the denominator is above 0.2.)
        // tan θ = tan(2φ) with sin φ = reach/2: 2s·√(1 − s²)/(1 − 2s²)
        // (s < 1/4), no libm call.
        let s = 0.5 * reach;
        let tan = 2.0 * s * (1.0 - s * s).sqrt() / (1.0 - 2.0 * s * s);
        let r2 = u * u + v * v;
        let rho = tan * (1.0 + r2) / (1.0 - r2.sqrt() * tan) * (1.0 + 1e-4) + 1e-6;
        let px_lo = |x: f32| -floor_i(-((x - rho + 1.0) / h - 0.5));
        let px_hi = |x: f32| floor_i((x + rho + 1.0) / h - 0.5);
        scan(face, (px_lo(u), px_hi(u), px_lo(v), px_hi(v)), hits);
        let (ulo, uhi, vlo, vhi) = (u - rho < -1.0, u + rho > 1.0, v - rho < -1.0, v + rho > 1.0);
        if ulo || uhi || vlo || vhi {
            let rim = rim_points();
            for (crossed, across_u, positive) in [(ulo, true, false), (uhi, true, true), (vlo, false, false), (vhi, false, true)] {
                if crossed {
                    let f = CubeLayout::neighbour_face(face, across_u, positive);
                    scan(f, window(f, &rim), hits);
                }
            }
        }
    } else {
        l.for_candidates(dir, reach, |p| visit(p, hits));
    }
    if !(sum > 0.0) {
        hits.clear();
        hits.push((p0 as u32, 1.0));
        sum = d0;
    }
    let k = fall / sum;
    for &(p, ramp) in hits.iter() {
        sink(p as usize, ramp * k);
    }
}

/// The angular radius of a spherical cap of solid angle `omega`
/// (ω = 2π(1 − cos α)): 2·asin(√(ω/4π)), by its series below 0.5 sr
/// (relative error under 2e-4), else exactly.
#[inline]
pub fn cap_radius(omega: f32) -> f32 {
    if omega < 0.5 {
        (omega / std::f32::consts::PI).max(0.0).sqrt() * (1.0 + omega / (24.0 * std::f32::consts::PI))
    } else {
        (1.0 - omega / std::f32::consts::TAU).max(-1.0).acos()
    }
}

/// ⌊x⌋ for |x| well inside i32 (no libm call).
#[inline]
fn floor_i(x: f32) -> i32 {
    let i = x as i32;
    i - (x < i as f32) as i32
}

/// The four pixels (index in a cube of `res²` pixels a face) around face
/// coordinates (`u`, `v`) of `face` and their bilinear weights (summing to
/// 1); an index off the face is clamped to its edge.
#[inline]
pub fn bilinear_taps(res: usize, face: usize, u: f32, v: f32) -> [(usize, f32); 4] {
    let x = (u + 1.0) * 0.5 * res as f32 - 0.5;
    let y = (v + 1.0) * 0.5 * res as f32 - 0.5;
    let (i0, j0) = (floor_i(x) as i64, floor_i(y) as i64);
    let (fx, fy) = (x - i0 as f32, y - j0 as f32);
    let last = res as i64 - 1;
    let base = face * res * res;
    let at = |di: i64, dj: i64| base + (j0 + dj).clamp(0, last) as usize * res + (i0 + di).clamp(0, last) as usize;
    [(at(0, 0), (1.0 - fx) * (1.0 - fy)), (at(1, 0), fx * (1.0 - fy)), (at(0, 1), (1.0 - fx) * fy), (at(1, 1), fx * fy)]
}

/// Ray-casts every candidate pixel of the cone (`axis`, `half_angle`) from
/// `x` against the disc (`c`, `n`, radius `r`): each pixel whose central ray
/// hits it is covered, in colour `col`.
#[allow(clippy::too_many_arguments)]
pub fn raster_disc(cfg: &GatherCfg, px: &mut Pixels, x: Vec3, c: Vec3, n: Vec3, r: f32, axis: Vec3, half_angle: f32, col: Vec3) {
    let l = cfg.layout;
    let vn = (c - x).dot(n);
    let r2 = r * r;
    l.for_candidates(axis, half_angle, |p| {
        if px.w[p] <= 0.0 {
            return;
        }
        let d = l.dir[p];
        let denom = d.dot(n);
        if denom.abs() < 1e-12 {
            return;
        }
        let t = vn / denom;
        if !(t > 0.0) || t > cfg.max_distance {
            return;
        }
        if (x + d * t - c).length_squared() <= r2 {
            px.add(p, t, cfg.falloff_weight(t), Kind::Coverage, col);
        }
    });
}

/// One strand piece seen from `x`.
#[derive(Clone, Copy, Debug)]
pub struct StrandPiece {
    pub centre: Vec3,
    /// Unit.
    pub tangent: Vec3,
    pub length: f32,
    pub area: f32,
    /// Bundle radius: the distance to every sub-piece is softened by it,
    /// d² → d² + ρ².
    pub rho: f32,
    /// The sub-pieces' footprints are at least this wide (radius, scene
    /// units): the bundle the piece stands for.
    pub spread: f32,
    pub col: Vec3,
}

/// Splats a strand piece as optical depth: cut into sub-pieces of at most
/// about one pixel of angular length (at most [`MAX_STRAND_PIECES`]), each
/// with solid angle `area/m · √(1 − (d·t)²) / (d² + ρ²)` about its own
/// direction d. Sub-pieces below the horizon of normal `n` (unless `omni`)
/// or beyond `max_distance` are skipped. The projected area is exact for every
/// direction in the limit of fine sub-pieces and ρ → 0: zero along the
/// tangent, `area` across it.
#[allow(clippy::too_many_arguments)]
pub fn splat_strand(cfg: &GatherCfg, px: &mut Pixels, hits: &mut Vec<(u32, f32)>, x: Vec3, n: Vec3, omni: bool, s: &StrandPiece, out: &mut GatherOut) {
    let v = s.centre - x;
    let dist = v.length();
    let pixel_angle = 2.0 / cfg.layout.res as f32;
    let near = dist.max(s.rho).max(1e-30);
    let m = ((s.length / (near * pixel_angle)).ceil() as usize).clamp(1, MAX_STRAND_PIECES);
    let area = s.area / m as f32;
    let rho2 = s.rho * s.rho;
    out.n_strands += 1;
    for j in 0..m {
        let off = ((j as f32 + 0.5) / m as f32 - 0.5) * s.length;
        let q = v + s.tangent * off;
        let d2 = q.length_squared();
        if !(d2 > 1e-24) {
            continue;
        }
        let d = d2.sqrt();
        let dir = q / d;
        if (!omni && dir.dot(n) <= 0.0) || d > cfg.max_distance {
            continue;
        }
        let c = dir.dot(s.tangent);
        let omega = area * (1.0 - c * c).max(0.0).sqrt() / (d2 + rho2);
        let blob = Blob { omega_depth: omega, col_depth: s.col, min_radius: if s.spread > 0.0 { (s.spread / d).min(1.0).asin() } else { 0.0 }, piece: true, ..Default::default() };
        splat(cfg, px, hits, dir, &blob, d, cfg.falloff_weight(d));
    }
}

/// A near strand is ray-cast where its angular radius is above this many
/// pixels (wider than 3 pixels). Measured (10,000-curve groom, GI less the
/// sweep, one run each way: never ray-cast 13.5 s; 1.5 pixels +10 %; 1 pixel
/// +23 %; 2 pixels +5 %) against the error it takes out (head groom hair MAE
/// never 0.0202, 2 pixels 0.0176, 1 pixel 0.0174; 400 locks, hair bias
/// 2 pixels −0.006 / −0.008, 1.5 pixels +0.0005 / −0.0010, 1 pixel +0.003 /
/// +0.002).
pub const WIDE_STRAND_PIXELS: f32 = 1.5;


/// Whether a single strand of radius `r` whose axis passes `dist` from the
/// receiver is wide enough to be ray-cast ([`raster_strand`]) rather than
/// splatted as optical depth: its angular radius above
/// [`WIDE_STRAND_PIXELS`] pixels (`pixel_angle`, a face pixel's width at the
/// face centre).
#[inline]
pub fn strand_is_wide(r: f32, dist: f32, pixel_angle: f32) -> bool {
    r > WIDE_STRAND_PIXELS * pixel_angle * dist
}

/// The closest approach of the ray `s·d` (s ≥ 0, `d` unit) to the segment
/// `a + u·t` (u ∈ [0, `len`], `t` unit), both relative to the ray's origin:
/// `(s, distance)`.
#[inline]
pub fn ray_segment(d: Vec3, a: Vec3, t: Vec3, len: f32) -> (f32, f32) {
    let b = d.dot(t);
    let (da, ta) = (d.dot(a), t.dot(a));
    let denom = 1.0 - b * b;
    // Unclamped closest points (parallel: the segment's start), then the
    // segment's clamp, then the ray's, then the segment's again.
    let s0 = if denom > 1e-6 { (da - b * ta) / denom } else { da };
    let u0 = (s0 * b - ta).clamp(0.0, len);
    let s = (u0 * b + da).max(0.0);
    let u = (s * b - ta).clamp(0.0, len);
    (s, (d * s - a - t * u).length())
}

/// The neighbours of a strand piece along its strand: the unit tangents of
/// the pieces joined to its start and to its end (`None`: the strand ends
/// there, rounded).
#[derive(Clone, Copy, Debug, Default)]
pub struct Joints {
    pub prev: Option<Vec3>,
    pub next: Option<Vec3>,
}

/// Ray-casts a single strand piece as an opaque tube of radius `r` about its
/// axis: every candidate pixel whose central ray passes within `r` of the
/// axis is covered (as [`Kind::Piece`], so that pieces of other strands
/// behind it add up as pieces do), the fraction ramped over a pixel's width
/// at the hit's distance so that the edge is anti-aliased; the distance of
/// closest approach is the fragment's depth. Where the strand goes on
/// (`joints`), the tube ends at the plane that bisects the joint (mitred),
/// so that consecutive pieces tile the strand without overlapping (capsules
/// doubled the edge pixels at every joint: +0.04 of AO on thick locks) or
/// leaving gaps at bends; where it ends, the end is rounded, as a round
/// curve's is. A receiver inside the tube does not see it (a ray leaving a
/// strand it starts in is not occluded, as in the ray-traced truth). A pixel
/// belongs to the piece its ray's closest approach to the piece's line falls
/// in (between the mitres): where the tube is much wider than its pieces are
/// long and the strand bends, a ray through the tube can approach each
/// piece's line closest outside that piece, and is missed; the near field's
/// pieces are half the near radius long, at least as long as their strand is
/// wide. Returns whether anything was splatted.
pub fn raster_strand(cfg: &GatherCfg, px: &mut Pixels, x: Vec3, s: &StrandPiece, r: f32, joints: Joints) -> bool {
    raster_strand_in(cfg, px, x, s, r, joints, Search::Fewer)
}

/// How [`raster_strand`] looks for a piece's pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Search {
    /// Whichever of the two below visits fewer pixels.
    Fewer,
    /// The stretches' cones (what `Fewer` does where they visit fewer).
    #[cfg(test)]
    Cones,
    /// Every pixel, against the band.
    Band,
    /// Every pixel (the reference the two are tested against).
    #[cfg(test)]
    Every,
}

fn raster_strand_in(cfg: &GatherCfg, px: &mut Pixels, x: Vec3, s: &StrandPiece, r: f32, joints: Joints, search: Search) -> bool {
    let l = cfg.layout;
    let half = 0.5 * s.length;
    let t = s.tangent;
    let a = s.centre - x - t * half; // start, relative to the receiver
    let b = a + t * s.length;
    let mitre = |o: Option<Vec3>| o.filter(|o| o.dot(t) > 0.0).map(|o| (o + t).normalize());
    let (m0, m1) = (mitre(joints.prev), mitre(joints.next));
    let within = |q: Vec3| m0.is_none_or(|m| (q - a).dot(m) >= 0.0) && m1.is_none_or(|m| (q - b).dot(m) < 0.0);
    let axis_dist = ray_segment(Vec3::ZERO, a, t, s.length).1;
    if within(Vec3::ZERO) && axis_dist <= r {
        return false;
    }
    // A piece close to the receiver fills much of the sphere. Its pixels
    // are looked for in one of two ways, whichever visits fewer: in
    // stretches of it no longer than about its width and its distance (each
    // stretch's cone small; each pixel composited once, by the first
    // stretch whose cone holds it), or, where those cones together would
    // visit more than the whole sphere, once over every pixel against the
    // band about the plane of the receiver and the piece's axis that holds
    // every pixel it covers. Either finds the same pixels, each with its
    // coverage from the whole piece (so the same bits).
    let m = ((s.length / (2.0 * r).min(axis_dist).max(s.length / MAX_STRETCHES as f32)).ceil() as usize).clamp(1, MAX_STRETCHES);
    let stretch = s.length / m as f32;
    let pixel = 2.0 / l.res as f32;
    let n_pixels = l.n_pixels();
    let mut cones = [(Vec3::ZERO, 0.0f32); MAX_STRETCHES];
    let mut visits = 0.0;
    for (i, cone) in cones.iter_mut().enumerate().take(m) {
        let v = a + t * ((i as f32 + 0.5) * stretch);
        let dist = v.length();
        // A stretch's tube lies within half its length and r of its centre;
        // a mitred end reaches at most r further along (a joint is mitred
        // only where it bends by less than a right angle; a sharper one is
        // rounded on both sides).
        let reach = 0.5 * stretch + r + if i == 0 || i + 1 == m { r } else { 0.0 };
        let half_angle = if dist > reach { (reach / dist).asin() + pixel } else { std::f32::consts::PI };
        *cone = (v / dist, half_angle);
        visits += CONE_VISITS_MIN + n_pixels as f32 * (1.0 - half_angle.cos());
    }
    let mut any = false;
    let mut cover = |px: &mut Pixels, p: usize, d: Vec3| {
        let Some((depth, miss)) = tube_hit(d, a, t, s.length, m0.is_some(), m1.is_some()) else { return };
        if !(depth > 0.0 && depth <= cfg.max_distance && within(d * depth)) {
            return;
        }
        let frac = ((r - miss) / (depth * l.domega[p].sqrt()) + 0.5).clamp(0.0, 1.0);
        if frac > 0.0 {
            any = true;
            px.add(p, depth, frac * cfg.falloff_weight(depth), Kind::Piece, s.col);
        }
    };
    #[cfg(test)]
    if search == Search::Every {
        for p in 0..n_pixels {
            if px.w[p] > 0.0 {
                cover(px, p, l.dir[p]);
            }
        }
        return any;
    }
    if search == Search::Band || (search == Search::Fewer && visits > n_pixels as f32) {
        let band = strand_band(a, t, r, pixel);
        for p in 0..n_pixels {
            let d = l.dir[p];
            if px.w[p] > 0.0 && band.holds(d) {
                cover(px, p, d);
            }
        }
        return any;
    }
    if px.stamp_now == u32::MAX {
        px.stamp.fill(0);
        px.stamp_now = 0;
    }
    px.stamp_now += 1;
    let stamp = px.stamp_now;
    for &(axis, half_angle) in &cones[..m] {
        let cos_half = half_angle.cos();
        l.for_candidates(axis, half_angle, |p| {
            let d = l.dir[p];
            if px.w[p] <= 0.0 || px.stamp[p] == stamp || d.dot(axis) < cos_half {
                return;
            }
            px.stamp[p] = stamp;
            cover(px, p, d);
        });
    }
    any
}

/// What a stretch's cone costs in [`raster_strand`]'s estimate beyond the
/// pixels it holds, in pixel visits (the box of face pixels about a small
/// cone, padded by a pixel, is at least 3 × 3).
const CONE_VISITS_MIN: f32 = 9.0;

/// The band of directions about the plane through the receiver (the
/// origin) and a tube's axis `a + u·t` (`t` unit) that holds every
/// direction whose ray [`raster_strand`] gives a coverage above 0: the ray's
/// closest approach to the axis `miss < r + ½·depth·√Ω` (√Ω ≤ `pixel`)
/// is at least `depth·|d·n|` from the plane, and its depth at least
/// `(D − r)/(1 + ½·pixel)` for the axis' line at distance D, so
/// `|d·n| < r·(1 + ½·pixel)/(D − r) + ½·pixel`; every direction where the
/// line passes within `r` of the receiver.
#[derive(Clone, Copy, Debug)]
struct StrandBand {
    normal: Vec3,
    sin: f32,
}

impl StrandBand {
    #[inline]
    fn holds(&self, d: Vec3) -> bool {
        d.dot(self.normal).abs() <= self.sin
    }
}

fn strand_band(a: Vec3, t: Vec3, r: f32, pixel: f32) -> StrandBand {
    let c = a.cross(t);
    let line = c.length();
    if !(line > r) {
        return StrandBand { normal: Vec3::ZERO, sin: f32::INFINITY };
    }
    let sin = r * (1.0 + 0.5 * pixel) / (line - r) + 0.5 * pixel;
    // A margin for rounding in the ray-cast itself.
    StrandBand { normal: c / line, sin: sin * (1.0 + 1e-4) + 1e-5 }
}

/// At most this many stretches of a ray-cast piece ([`raster_strand`]).
pub const MAX_STRETCHES: usize = 64;

/// The closest approach `(s, distance)` of the ray `s·d` to a piece's axis
/// `a + u·t`: to the axis' infinite line where a joint goes on at that end
/// (the mitre plane bounds it), to its end point where the strand ends (the
/// rounded end); `None` for a ray parallel to the axis.
#[inline]
fn tube_hit(d: Vec3, a: Vec3, t: Vec3, len: f32, open_start: bool, open_end: bool) -> Option<(f32, f32)> {
    let bt = d.dot(t);
    let denom = 1.0 - bt * bt;
    if denom <= 1e-6 {
        return None;
    }
    let (da, ta) = (d.dot(a), t.dot(a));
    let s = (da - bt * ta) / denom;
    let u = s * bt - ta;
    if (u < 0.0 && !open_start) || (u > len && !open_end) {
        return Some(ray_segment(d, a, t, len));
    }
    Some((s, (d * s - a - t * u).length()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_segment_finds_the_closest_approach() {
        // A segment along x at height 1 above the ray along z, from x = −1 to 1.
        let (s, d) = ray_segment(Vec3::Z, Vec3::new(-1.0, 1.0, 3.0), Vec3::X, 2.0);
        assert!((s - 3.0).abs() < 1e-6 && (d - 1.0).abs() < 1e-6, "{s} {d}");
        // The segment ends before the ray's line: its end is the closest point.
        let (s, d) = ray_segment(Vec3::Z, Vec3::new(1.0, 0.0, 2.0), Vec3::X, 2.0);
        assert!((s - 2.0).abs() < 1e-6 && (d - 1.0).abs() < 1e-6, "{s} {d}");
        // Behind the origin: the origin is the ray's closest point.
        let (s, d) = ray_segment(Vec3::Z, Vec3::new(-1.0, 0.0, -2.0), Vec3::X, 2.0);
        assert!(s == 0.0 && (d - 2.0).abs() < 1e-6, "{s} {d}");
        // Parallel to the ray, beside it.
        let (_, d) = ray_segment(Vec3::Z, Vec3::new(0.5, 0.0, 1.0), Vec3::Z, 2.0);
        assert!((d - 0.5).abs() < 1e-6, "{d}");
        // Brute force on random cases.
        let mut rng = crate::rng::SplitMix64::new(5);
        for _ in 0..500 {
            let d = rng.unit_vector();
            let t = rng.unit_vector();
            let a = rng.unit_vector() * 3.0 * rng.next_f32();
            let len = 0.1 + 2.0 * rng.next_f32();
            let (_, got) = ray_segment(d, a, t, len);
            let mut best = f32::INFINITY;
            for i in 0..=400 {
                let q = a + t * (len * i as f32 / 400.0);
                let s = q.dot(d).max(0.0);
                best = best.min((d * s - q).length());
            }
            assert!(got <= best + 1e-4 && got >= best - 0.01 * len, "{got} vs {best}");
        }
    }

    #[test]
    fn cap_radius_inverts_the_cap_solid_angle() {
        for k in 0..200 {
            let alpha = 0.0005 + k as f32 * 0.015;
            let omega = 4.0 * std::f32::consts::PI * (0.5 * alpha).sin().powi(2); // = 2π(1 − cos α), without the cancellation
            let got = cap_radius(omega);
            assert!((got - alpha).abs() <= 2e-4 * alpha + 1e-6, "α {alpha}: {got}");
        }
        assert_eq!(cap_radius(0.0), 0.0);
    }

    #[test]
    fn face_windows_find_the_pixels_the_cone_search_finds() {
        use super::super::{gather_cfg, GiParams};
        let layout = CubeLayout::new(12);
        let cfg = gather_cfg(&GiParams::default(), &layout, None, false, None);
        let mut rng = crate::rng::SplitMix64::new(11);
        let mut hits = Vec::new();
        let (mut crossing, mut n) = (0, 0);
        for _ in 0..4000 {
            let dir = rng.unit_vector();
            // Solid angles from a pixel's to a wide cluster's (α up to ~0.3,
            // so that the footprint's reach stays under the windows' 0.5).
            let omega = 0.002 + 0.3 * rng.next_f32().powi(2);
            let blob = Blob { omega_cover: omega, ..Default::default() };
            let mut a: Vec<(usize, f32)> = Vec::new();
            let mut b: Vec<(usize, f32)> = Vec::new();
            footprint_in(&cfg, &mut hits, dir, &blob, 1.0, |p, k| a.push((p, k)), false);
            footprint_in(&cfg, &mut hits, dir, &blob, 1.0, |p, k| b.push((p, k)), true);
            a.sort_by_key(|x| x.0);
            b.sort_by_key(|x| x.0);
            assert_eq!(a.len(), b.len(), "dir {dir} ω {omega}: {a:?} vs {b:?}");
            for (x, y) in a.iter().zip(&b) {
                assert_eq!(x.0, y.0);
                assert!((x.1 - y.1).abs() <= 1e-5 * y.1.abs(), "{x:?} vs {y:?}");
            }
            let faces: std::collections::BTreeSet<usize> = a.iter().map(|x| x.0 / 144).collect();
            crossing += (faces.len() > 1) as usize;
            n += 1;
        }
        // The test meant something: many footprints span two or three faces.
        assert!(crossing > n / 10, "{crossing} of {n}");
    }

    #[test]
    fn floor_i_is_floor() {
        for x in [-2.5f32, -2.0, -1e-3, 0.0, 1e-3, 0.999, 1.0, 7.5] {
            assert_eq!(floor_i(x), x.floor() as i32, "{x}");
        }
    }

    /// A micro-buffer open all round, every pixel weighted, clamped and
    /// sorted.
    fn open_pixels(layout: &CubeLayout) -> Pixels {
        let mut px = Pixels::new(layout);
        (px.clamp, px.sort) = (true, true);
        px.w.fill(1.0);
        px
    }

    #[test]
    fn the_band_and_the_cones_find_every_pixel_a_wide_strand_covers() {
        use super::super::{gather_cfg, GiParams};
        let layout = CubeLayout::new(12);
        let cfg = gather_cfg(&GiParams::default(), &layout, None, false, None);
        let blank = || open_pixels(&layout);
        let mut rng = crate::rng::SplitMix64::new(17);
        let (mut n, mut close) = (0, 0);
        for _ in 0..400 {
            // Pieces from grazing the receiver to well away, wide and thin,
            // ended or joined at either end.
            let r = 0.02 + 0.3 * rng.next_f32();
            let tangent = rng.unit_vector();
            let length = 0.1 + 2.0 * rng.next_f32();
            let centre = rng.unit_vector() * (r * (0.5 + 6.0 * rng.next_f32()));
            let piece = StrandPiece { centre, tangent, length, area: 0.0, rho: 0.0, spread: 0.0, col: Vec3::new(0.2, 0.5, 0.9) };
            let bend = |on: bool, rng: &mut crate::rng::SplitMix64| on.then(|| (tangent + rng.unit_vector() * 0.4).normalize());
            let joints = Joints { prev: bend(rng.next_f32() < 0.5, &mut rng), next: bend(rng.next_f32() < 0.5, &mut rng) };
            let run = |search: Search| {
                let mut px = blank();
                let any = raster_strand_in(&cfg, &mut px, Vec3::ZERO, &piece, r, joints, search);
                let pixels: Vec<(u32, u32, [u32; 3])> = (0..layout.n_pixels()).map(|p| (px.open(p).to_bits(), px.max_depth[p].to_bits(), px.col[p].to_array().map(f32::to_bits))).collect();
                (any, pixels)
            };
            let every = run(Search::Every);
            assert_eq!(run(Search::Cones), every, "cones: r {r} centre {centre} tangent {tangent} length {length}");
            assert_eq!(run(Search::Band), every, "band: r {r} centre {centre} tangent {tangent} length {length}");
            n += every.0 as usize;
            close += (ray_segment(Vec3::ZERO, centre - tangent * (0.5 * length), tangent, length).1 < 2.0 * r) as usize;
        }
        // The cases meant something: most cover pixels, many from close by.
        assert!(n > 300 && close > 50, "{n} covering, {close} close");
    }

    #[test]
    fn mitred_pieces_tile_a_strand_as_one_piece_does() {
        use super::super::{gather_cfg, GiParams};
        let layout = CubeLayout::new(12);
        let cfg = gather_cfg(&GiParams::default(), &layout, None, false, None);
        let blank = || open_pixels(&layout);
        let r = 0.3;
        let whole = StrandPiece { centre: Vec3::new(1.0, 0.2, 0.0), tangent: Vec3::Z, length: 12.0, area: 0.0, rho: 0.0, spread: 0.0, col: Vec3::ZERO };
        let mut one = blank();
        raster_strand(&cfg, &mut one, Vec3::ZERO, &whole, r, Joints::default());
        // The same strand in 48 pieces, joined (mitred) or as capsules.
        let tiled = |mitred: bool| {
            let mut px = blank();
            let n = 48;
            for k in 0..n {
                let z = -6.0 + 0.25 * (k as f32 + 0.5);
                let piece = StrandPiece { centre: Vec3::new(1.0, 0.2, z), length: 0.25, ..whole };
                let j = Joints { prev: (mitred && k > 0).then_some(Vec3::Z), next: (mitred && k + 1 < n).then_some(Vec3::Z) };
                raster_strand(&cfg, &mut px, Vec3::ZERO, &piece, r, j);
            }
            (0..layout.n_pixels()).map(|p| (px.open(p) - one.open(p)).abs()).fold(0.0f32, f32::max)
        };
        assert!(tiled(true) < 1e-4, "mitred pieces differ from the whole strand by {}", tiled(true));
        // Capsules double the edge pixels at the joints.
        assert!(tiled(false) > 0.05, "capsules should overlap at the joints: {}", tiled(false));
    }
}
