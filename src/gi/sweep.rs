//! The far field by directions shared by every receiver: for each direction
//! ω of a fixed set (the pixel centres of a coarse world-aligned cube, the
//! same on every frame), one sweep of the fibre volume (`volume.rs`) gives
//! the hair's optical depth and radiance from any point to the grid's edge
//! along ω; each receiver reads them at `x + start · ω`, where its near
//! field ends (after Ren et al. 2010's per-direction optical depth, and
//! Sillion 1995's clusters as volumes).
//!
//! A sweep runs slice by slice across the grid along ω's dominant axis,
//! from where the rays leave the grid back to where they enter. A voxel's
//! ray crosses the next slice (towards the exit) at a fixed offset within
//! it, so each voxel takes that slice's values, interpolated bilinearly
//! with the same four weights for the whole slice, and adds its own step:
//!
//! ```text
//! T(v) = e^{−d} · T(up),           d = ½ (σ(v) + σ(up)) · Δ     (Δ = h / |ω_a|)
//! L(v) = (1 − e^{−d}) · J̄ + e^{−d} · L(up),   J̄ the extinction-weighted mean radiance
//! ```
//!
//! Interpolating transmittances (not optical depths) keeps the mean of the
//! transmittances over the footprint the interpolation blurs, which grows
//! along the sweep: an exponential of mean optical depths there over-occludes
//! clumped hair as wide cones do (on the example groom at a voxel of one
//! near radius, hair bias +0.029 with optical depths, +0.025 with
//! transmittances; most of what is left is the hand-off, [`handoff_depth`]).
//! Only two slices are held per sweep; the lookups are served as the sweep
//! passes them.
//!
//! Each direction's sweep depends on nothing but the volume and the lookup
//! points, so the far field is the same whatever the thread count.

use super::microbuffer::CubeLayout;
use super::volume::{axis_order, has_avx2, quadric, FibreVolume, Occupied};
use glam::Vec3;
use rayon::prelude::*;

/// The largest share of its mean radiance a strand sends one way (lit from
/// one direction and seen from it: `Side::share`'s quadratic at 1).
const MAX_SHARE: f32 = 2.45;

/// Lateral padding of the slice buffers (zeros: nothing beyond the grid).
const PAD: usize = 2;

/// Directions swept together: their results are scattered into the
/// receiver-major arrays a batch at a time, which bounds the memory.
const BATCH: usize = 16;

/// The far field of every receiver: per receiver and direction (receiver
/// major, `n_dirs` directions each), the transmittance of the far hair, and
/// per receiver and colour direction (`n_color_dirs` each) the radiance it
/// sends back.
#[derive(Clone, Debug, Default)]
pub struct FarField {
    pub n_dirs: usize,
    /// `t[r · n_dirs + k]`: transmittance from receiver r's start point to
    /// the grid's edge along direction k.
    pub t: Vec<f32>,
    /// Directions of the radiance: the transmittance's, or a coarser set
    /// of their own ([`far_field`]).
    pub n_color_dirs: usize,
    /// The same for the radiance of the far hair (empty without colour).
    pub l: Vec<Vec3>,
    /// With colour directions of their own, the far hair's opacity
    /// `1 − T` along them (as `l`; empty otherwise): the radiance a pixel
    /// shows is the mean radiance `l / (1 − T)` of the colour directions
    /// around it times the opacity of its own transmittance, so that the
    /// coarse directions carry the hair's colour, not where it is
    /// ([`FarTaps::radiance`]).
    pub a: Vec<f32>,
}

impl FarField {
    /// Nothing along any direction for `n` receivers: transmittance 1,
    /// radiance 0 (with colour), opacity 0 along `color_dirs` when those are
    /// a set of their own (already filtered to that).
    pub fn open(n: usize, dirs: &CubeLayout, color_dirs: Option<&CubeLayout>, want_color: bool) -> FarField {
        let (k_total, kc_total) = (dirs.n_pixels(), color_dirs.map_or(dirs.n_pixels(), |c| c.n_pixels()));
        FarField {
            n_dirs: k_total,
            t: vec![1.0; n * k_total],
            n_color_dirs: kc_total,
            l: if want_color { vec![Vec3::ZERO; n * kc_total] } else { Vec::new() },
            a: if color_dirs.is_some() { vec![0.0; n * kc_total] } else { Vec::new() },
        }
    }

    /// Receiver `r`'s transmittances, one per direction.
    #[inline]
    pub fn t_of(&self, r: usize) -> &[f32] {
        &self.t[r * self.n_dirs..(r + 1) * self.n_dirs]
    }

    /// Receiver `r`'s far radiance, one per colour direction (empty without
    /// colour).
    #[inline]
    pub fn l_of(&self, r: usize) -> &[Vec3] {
        if self.l.is_empty() {
            &[]
        } else {
            &self.l[r * self.n_color_dirs..(r + 1) * self.n_color_dirs]
        }
    }

    /// Receiver `r`'s far opacity along the colour directions (empty unless
    /// they are a set of their own).
    #[inline]
    pub fn a_of(&self, r: usize) -> &[f32] {
        if self.a.is_empty() {
            &[]
        } else {
            &self.a[r * self.n_color_dirs..(r + 1) * self.n_color_dirs]
        }
    }
}

/// The far field of the receivers at `x`, along every direction of
/// `dirs`, each read from `x + start · ω`; the radiance (`want_color`)
/// along `color_dirs`' directions when given, else along `dirs`'. The
/// radiance is smooth where the transmittance is not (it is the lit hair's
/// colour, averaged), and a sweep that carries it costs about twice one
/// that carries the transmittance alone: with a coarser `color_dirs`,
/// `dirs` are swept for the transmittance alone and `color_dirs` for the
/// radiance (and its own transmittance, used for it only).
pub fn far_field(vol: &FibreVolume, dirs: &CubeLayout, color_dirs: Option<&CubeLayout>, x: &[Vec3], start: f32, want_color: bool) -> FarField {
    let color_dirs = color_dirs.filter(|c| want_color && c.res != dirs.res);
    let (k_total, kc_total) = (dirs.n_pixels(), color_dirs.map_or(dirs.n_pixels(), |c| c.n_pixels()));
    let n = x.len();
    let mut out = FarField::open(n, dirs, color_dirs, want_color);
    if n == 0 || vol.grid.is_empty() {
        return out;
    }
    let together = want_color && color_dirs.is_none();
    // The lookups in space order: those served from one slice then read
    // its neighbouring voxels in turn (from cache). Each is its receiver's
    // alone, so the order changes nothing but the time.
    let order = crate::spatial::morton_order(x);
    let sweep = |w: Vec3, color: bool| sweep_with(vol, w, x, &order, start, color, true);
    for k0 in (0..k_total).step_by(BATCH) {
        let k1 = (k0 + BATCH).min(k_total);
        let batch: Vec<Sweep> = (k0..k1).into_par_iter().map(|k| sweep(dirs.dir[k], together)).collect();
        scatter(&mut out.t, k_total, k0, &batch, |s, r| s.t[r]);
        if together {
            scatter(&mut out.l, k_total, k0, &batch, |s, r| s.l[r]);
        }
    }
    if let Some(cd) = color_dirs {
        for k0 in (0..kc_total).step_by(BATCH) {
            let k1 = (k0 + BATCH).min(kc_total);
            let batch: Vec<Sweep> = (k0..k1).into_par_iter().map(|k| sweep(cd.dir[k], true)).collect();
            scatter(&mut out.l, kc_total, k0, &batch, |s, r| s.l[r]);
            scatter(&mut out.a, kc_total, k0, &batch, |s, r| 1.0 - s.t[r]);
        }
    }
    out
}

/// Writes a batch of directions' answers (directions `k0..`, one `B` each,
/// `get(b, r)` receiver r's) into the receiver major `out` of `stride`
/// directions a receiver: the sweeps' and the meshes' maps'.
pub(super) fn scatter<B: Sync, T: Copy + Send>(out: &mut [T], stride: usize, k0: usize, batch: &[B], get: impl Fn(&B, usize) -> T + Sync) {
    out.par_chunks_mut(stride).enumerate().for_each(|(r, row)| {
        for (j, s) in batch.iter().enumerate() {
            row[k0 + j] = get(s, r);
        }
    });
}

/// For each pixel of the micro-buffer, the four far directions around its
/// centre on its face and their bilinear weights (clamped at the face's
/// edges): how a receiver's far field, one value per direction, becomes one
/// per pixel. With as many directions as pixels, each pixel takes its own.
#[derive(Clone, Debug)]
pub struct FarTaps {
    pub idx: Vec<[u32; 4]>,
    pub w: Vec<[f32; 4]>,
    /// The same onto the colour directions (`FarField::n_color_dirs`).
    pub color_idx: Vec<[u32; 4]>,
    pub color_w: Vec<[f32; 4]>,
}

impl FarTaps {
    /// Taps of `layout`'s pixels onto `far`'s directions for the
    /// transmittance and onto `color`'s for the radiance (`far` itself when
    /// the radiance rides along the transmittance's sweeps).
    pub fn with_color(layout: &CubeLayout, far: &CubeLayout, color: &CubeLayout) -> FarTaps {
        let (idx, w) = taps_onto(layout, far);
        let (color_idx, color_w) = taps_onto(layout, color);
        FarTaps { idx, w, color_idx, color_w }
    }

    /// Pixel `p`'s value of per-direction `t`.
    #[inline]
    pub fn at(&self, p: usize, t: &[f32]) -> f32 {
        let (i, w) = (&self.idx[p], &self.w[p]);
        t[i[0] as usize] * w[0] + t[i[1] as usize] * w[1] + t[i[2] as usize] * w[2] + t[i[3] as usize] * w[3]
    }

    /// Pixel `p`'s value of per-colour-direction `l`.
    #[inline]
    pub fn at3(&self, p: usize, l: &[Vec3]) -> Vec3 {
        let (i, w) = (&self.color_idx[p], &self.color_w[p]);
        l[i[0] as usize] * w[0] + l[i[1] as usize] * w[1] + l[i[2] as usize] * w[2] + l[i[3] as usize] * w[3]
    }

    /// Pixel `p`'s far radiance, whose transmittance there is `t`: `l`
    /// itself when it has the transmittance's directions (`a` empty), else
    /// the mean radiance of the colour directions around the pixel,
    /// `Σ w·l / Σ w·a`, times the pixel's own opacity `1 − t`.
    #[inline]
    pub fn radiance(&self, p: usize, t: f32, l: &[Vec3], a: &[f32]) -> Vec3 {
        if a.is_empty() {
            return self.at3(p, l);
        }
        let (i, w) = (&self.color_idx[p], &self.color_w[p]);
        let opacity = a[i[0] as usize] * w[0] + a[i[1] as usize] * w[1] + a[i[2] as usize] * w[2] + a[i[3] as usize] * w[3];
        if opacity > 1e-6 {
            self.at3(p, l) * ((1.0 - t).max(0.0) / opacity)
        } else {
            Vec3::ZERO
        }
    }
}

impl FarTaps {
    /// Pixel `p`'s covered fraction of the meshes beyond the near radius,
    /// from their per-direction uncovered fractions `t`
    /// (`meshmap::mesh_far`), where a negative `t` marks a direction whose
    /// ray meets a disc within the radius first: those are left out and the
    /// others' weights renormalised, so that the near layer's surfaces (sharp
    /// in the micro-buffer) neither thin the coverage beyond them nor
    /// spread as coverage past their own edges.
    #[inline]
    pub fn mesh_cover(&self, p: usize, t: &[f32]) -> f32 {
        let (i, w) = (&self.idx[p], &self.w[p]);
        let (mut c, mut sum) = (0.0, 0.0);
        for j in 0..4 {
            let tj = t[i[j] as usize];
            if tj >= 0.0 {
                c += w[j] * (1.0 - tj);
                sum += w[j];
            }
        }
        if sum > 0.0 {
            c / sum
        } else {
            0.0
        }
    }

    /// Pixel `p`'s radiance of the meshes beyond the near radius, premultiplied
    /// by its coverage `cover`: the transmittance directions' own colour
    /// (`a` empty; `t` marks the left-out ones as in
    /// [`FarTaps::mesh_cover`]) or the colour directions' mean radiance,
    /// `Σ w·l / Σ w·a` over those not left out (a negative `a`), times
    /// `cover`.
    #[inline]
    pub fn mesh_radiance(&self, p: usize, cover: f32, t: &[f32], l: &[Vec3], a: &[f32]) -> Vec3 {
        let (i, w) = if a.is_empty() { (&self.idx[p], &self.w[p]) } else { (&self.color_idx[p], &self.color_w[p]) };
        let (mut col, mut sum) = (Vec3::ZERO, 0.0);
        for j in 0..4 {
            let k = i[j] as usize;
            let covered = if a.is_empty() { if t[k] >= 0.0 { 1.0 - t[k] } else { -1.0 } } else { a[k] };
            if covered >= 0.0 {
                col += l[k] * w[j];
                sum += covered * w[j];
            }
        }
        if sum > 1e-6 {
            col * (cover / sum)
        } else {
            Vec3::ZERO
        }
    }
}

/// For each pixel of `layout`, the four directions of `far` around its
/// centre on its face and their bilinear weights (clamped at the face's
/// edges).
fn taps_onto(layout: &CubeLayout, far: &CubeLayout) -> (Vec<[u32; 4]>, Vec<[f32; 4]>) {
    let (res, rf) = (layout.res, far.res);
    let mut idx = Vec::with_capacity(layout.n_pixels());
    let mut wts = Vec::with_capacity(layout.n_pixels());
    // Far column (or row) coordinate of a pixel's, and the two taps.
    let taps = |i: usize| -> (usize, usize, f32) {
        let u = (i as f32 + 0.5) / res as f32; // in (0, 1) across the face
        let c = (u * rf as f32 - 0.5).clamp(0.0, (rf - 1) as f32);
        let c0 = (c.floor() as usize).min(rf - 1);
        let c1 = (c0 + 1).min(rf - 1);
        (c0, c1, if c1 == c0 { 0.0 } else { c - c0 as f32 })
    };
    for face in 0..6 {
        for row in 0..res {
            let (r0, r1, wr) = taps(row);
            for col in 0..res {
                let (c0, c1, wc) = taps(col);
                let at = |r: usize, c: usize| (face * rf * rf + r * rf + c) as u32;
                idx.push([at(r0, c0), at(r0, c1), at(r1, c0), at(r1, c1)]);
                wts.push([(1.0 - wr) * (1.0 - wc), (1.0 - wr) * wc, wr * (1.0 - wc), wr * wc]);
            }
        }
    }
    (idx, wts)
}

/// One direction's answers, per lookup point: transmittance and radiance.
struct Sweep {
    t: Vec<f32>,
    l: Vec<Vec3>,
}

/// A lookup waiting for its slice: receiver, fraction of a step to the
/// upstream slice, lateral coordinates (row axis, column axis) in voxels.
#[derive(Clone, Copy)]
struct Lookup {
    r: u32,
    f: f32,
    cm: f32,
    cf: f32,
}

/// The channels of one slice, padded by [`PAD`] on every side (nothing
/// there: transmittance 1, no extinction, no radiance), with what is needed
/// to skip the rows where nothing is: which rows hold anything but those
/// defaults, and where the slice's own voxels were written.
struct Slice {
    t: Vec<f32>,
    l: [Vec<f32>; 3],
    sig: Vec<f32>,
    sj: [Vec<f32>; 3],
    /// Per padded row: anything but the defaults in `t` or `l`.
    live: Vec<bool>,
    /// Padded positions of the occupied voxels written into `sig` and `sj`.
    written: Vec<u32>,
    /// σ of the slice's occupied voxels, in their order (scratch).
    sigmas: Vec<f32>,
}

impl Slice {
    /// A slice of `ph` padded rows of `pw`, at the defaults; the radiance's
    /// channels (`l`, `sj`) empty unless `color`.
    fn new(pw: usize, ph: usize, color: bool) -> Slice {
        let len = pw * ph;
        let channel = |v: f32| if color { vec![v; len] } else { Vec::new() };
        Slice {
            t: vec![1.0; len],
            l: [channel(0.0), channel(0.0), channel(0.0)],
            sig: vec![0.0; len],
            sj: [channel(0.0), channel(0.0), channel(0.0)],
            live: vec![false; ph],
            written: Vec::new(),
            sigmas: Vec::new(),
        }
    }

    /// Whether the slice carries the radiance.
    #[inline]
    fn color(&self) -> bool {
        !self.l[0].is_empty()
    }

    /// Zeroes `sig` and `sj` where the last [`Slice::load`] wrote them.
    fn clear_written(&mut self) {
        let color = self.color();
        for &p in &self.written {
            let p = p as usize;
            self.sig[p] = 0.0;
            if color {
                for ch in 0..3 {
                    self.sj[ch][p] = 0.0;
                }
            }
        }
        self.written.clear();
    }

    /// Clears what the previous slice wrote into `sig` and `sj`, then writes
    /// the extinction along the sweep (`q`, [`quadric`]) and the premultiplied
    /// radiance of slice `i`'s occupied voxels; marks the rows they are in.
    #[allow(clippy::too_many_arguments)]
    fn load(
        &mut self,
        occ: &Occupied,
        i: usize,
        w: Vec3,
        q: &[f32; 6],
        nf: usize,
        pw: usize,
        rows: &mut [bool],
    ) {
        let want_color = self.color();
        self.clear_written();
        let (at, recs) = occ.slice(i);
        let mut sigmas = std::mem::take(&mut self.sigmas);
        occ.sigmas(i, q, &mut sigmas);
        // The entries are in row-major order: the row moves on, never back
        // (no division per voxel).
        let mut rm = 0usize;
        for ((&q_at, rec), &sig) in at.iter().zip(recs).zip(&sigmas) {
            let q_at = q_at as usize;
            while q_at >= (rm + 1) * nf {
                rm += 1;
            }
            let p = (rm + PAD) * pw + (q_at - rm * nf) + PAD;
            self.sig[p] = sig;
            if want_color {
                // Seen from −w (towards the receivers): the lit side's share
                // (`Side::share`) by the view across the strands; across
                // strands of one direction t, |w − (w·t)t| = σ(w) / (κA), so
                // −w·κA/σ is the unit view across them (for a mixture the
                // same ratio, at most 4).
                let k = if sig > 0.0 {
                    let across = (rec.a2.sqrt() / sig).min(4.0);
                    sig * rec.side.share(-w * across).min(MAX_SHARE)
                } else {
                    0.0
                };
                for ch in 0..3 {
                    self.sj[ch][p] = k * rec.radiance[ch];
                }
            }
            self.written.push(p as u32);
            rows[rm + PAD] = true;
        }
        self.sigmas = sigmas;
    }

    /// Puts padded row `pr` back to the defaults if it held anything.
    fn clear_row(&mut self, pr: usize, pw: usize) {
        if std::mem::take(&mut self.live[pr]) {
            let r = pr * pw..(pr + 1) * pw;
            self.t[r.clone()].fill(1.0);
            if self.color() {
                for ch in 0..3 {
                    self.l[ch][r.clone()].fill(0.0);
                }
            }
        }
    }
}

/// A bilinear sample's place in a padded slice (rows of `w`) at padded
/// position (pm, pf): its first voxel and weights, the same for every
/// channel read there.
#[derive(Clone, Copy)]
struct Tap {
    i: usize,
    w: usize,
    wm: f32,
    wf: f32,
}

impl Tap {
    /// (pm, pf) at least 0, as every lookup's is (a lookup lies in the box
    /// and its upstream point within a voxel of it, inside the padding):
    /// the floor is the truncation, no libm call.
    #[inline]
    fn new(w: usize, pm: f32, pf: f32) -> Tap {
        debug_assert!(pm >= 0.0 && pf >= 0.0);
        let (m0, f0) = (pm as usize, pf as usize);
        Tap { i: m0 * w + f0, w, wm: pm - m0 as f32, wf: pf - f0 as f32 }
    }

    /// The sample of channel `c`.
    #[inline]
    fn of(&self, c: &[f32]) -> f32 {
        let (i, w, wm, wf) = (self.i, self.w, self.wm, self.wf);
        let a = c[i] * (1.0 - wf) + c[i + 1] * wf;
        let b = c[i + w] * (1.0 - wf) + c[i + w + 1] * wf;
        a * (1.0 - wm) + b * wm
    }
}

/// The extinction-weighted mean radiance of a step from its two ends'
/// extinctions and premultiplied radiances.
#[inline]
fn mean_radiance(s0: f32, s1: f32, j0: f32, j1: f32) -> f32 {
    let s = s0 + s1;
    if s > 0.0 {
        (j0 + j1) / s
    } else {
        0.0
    }
}

/// The four bilinear weights of the fixed upstream offset, and the
/// interpolation of one row of a padded channel: `out[c]` from the
/// channel's row `u0..` and the one below it.
#[derive(Clone, Copy)]
struct Lerp4 {
    w: [f32; 4],
    pw: usize,
}

impl Lerp4 {
    #[inline]
    fn row(&self, c: &[f32], u0: usize, out: &mut [f32]) {
        let n = out.len();
        let (a, b) = (&c[u0..u0 + n + 1], &c[u0 + self.pw..u0 + self.pw + n + 1]);
        let [w00, w01, w10, w11] = self.w;
        for j in 0..n {
            out[j] = a[j] * w00 + a[j + 1] * w01 + b[j] * w10 + b[j + 1] * w11;
        }
    }
}

/// Scratch rows of one sweep.
struct Rows {
    sig_u: Vec<f32>,
    e: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
}

/// `e^{−d}` for `d ≥ 0`, in plain arithmetic the compiler can put in
/// vector registers (a call to `exp` cannot be): `2^{−d·log₂e}` as an
/// exponent set in the bits times a degree-6 Taylor polynomial of `2^f` on
/// `|f| ≤ ½`; relative error below 2·10⁻⁷·(1 + d) (the rounding of `d·log₂e`
/// in f32), exactly 1 at 0, flushed to 0 below 2⁻¹²⁶ (`d` beyond 87).
#[inline(always)]
fn exp_neg(d: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2²³: adding it rounds to an integer
    let y = (-d * std::f32::consts::LOG2_E).max(-126.0);
    let r = y + ROUND;
    let n = r - ROUND;
    // n's integer from the rounded sum's bits (ROUND's unit in the last
    // place is 1): no saturating float-to-integer conversion, whose
    // clamping was most of the cost of the loops that call this.
    let k = (r.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let f = y - n;
    let ln2 = std::f32::consts::LN_2;
    let (c2, c3, c4, c5, c6) = (ln2 * ln2 / 2.0, ln2 * ln2 * ln2 / 6.0, ln2.powi(4) / 24.0, ln2.powi(5) / 120.0, ln2.powi(6) / 720.0);
    let p = 1.0 + f * (ln2 + f * (c2 + f * (c3 + f * (c4 + f * (c5 + f * c6)))));
    let scale = f32::from_bits(((k + 127) as u32) << 23);
    if y <= -126.0 {
        0.0
    } else {
        p * scale
    }
}

/// One row of the step (the module doc's recurrence) from the upstream
/// slice `up`, whose row `u0..` lies behind `cur`'s row `p0..`; compiled
/// for the CPU's vector unit where it has AVX2 ([`step_row`]).
#[inline(always)]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)] // index loops: what the compiler vectorises
fn step_row_body(cur: &mut Slice, up: &Slice, lerp: Lerp4, p0: usize, u0: usize, delta: f32, want_color: bool, clear: bool, s: &mut Rows) {
    let n = s.e.len();
    if clear {
        // Nothing to extinguish (`clear`: the row and its upstream rows hold
        // no extinction): transmittance and radiance move on unchanged.
        lerp.row(&up.t, u0, &mut cur.t[p0..p0 + n]);
        if want_color {
            for ch in 0..3 {
                lerp.row(&up.l[ch], u0, &mut cur.l[ch][p0..p0 + n]);
            }
        }
        return;
    }
    // Extinction upstream, the step's optical depth and its transmittance.
    lerp.row(&up.sig, u0, &mut s.sig_u);
    lerp.row(&up.t, u0, &mut s.a);
    {
        let (sig_h, sig_u, e, a) = (&cur.sig[p0..p0 + n], &s.sig_u[..n], &mut s.e[..n], &s.a[..n]);
        let t = &mut cur.t[p0..p0 + n];
        for j in 0..n {
            e[j] = exp_neg(0.5 * (sig_h[j] + sig_u[j]) * delta);
            t[j] = a[j] * e[j];
        }
    }
    let sig_h = &cur.sig[p0..p0 + n];
    if want_color {
        for ch in 0..3 {
            lerp.row(&up.sj[ch], u0, &mut s.a);
            lerp.row(&up.l[ch], u0, &mut s.b);
            let (sj_h, l) = (&cur.sj[ch][p0..p0 + n], &mut cur.l[ch][p0..p0 + n]);
            for j in 0..n {
                let e = s.e[j];
                l[j] = (1.0 - e) * mean_radiance(sig_h[j], s.sig_u[j], sj_h[j], s.a[j]) + e * s.b[j];
            }
        }
    }
}

/// [`step_row_body`] compiled with AVX2 (8 lanes; no fused multiply-add,
/// so every lane does the portable build's operations in its order and
/// the results have the same bits).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn step_row_avx2(cur: &mut Slice, up: &Slice, lerp: Lerp4, p0: usize, u0: usize, delta: f32, want_color: bool, clear: bool, s: &mut Rows) {
    step_row_body(cur, up, lerp, p0, u0, delta, want_color, clear, s)
}

/// One row of the step, on the best vector unit the CPU has.
#[allow(clippy::too_many_arguments)]
fn step_row(avx2: bool, cur: &mut Slice, up: &Slice, lerp: Lerp4, p0: usize, u0: usize, delta: f32, want_color: bool, clear: bool, s: &mut Rows) {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: the CPU has AVX2 (`has_avx2`).
        return unsafe { step_row_avx2(cur, up, lerp, p0, u0, delta, want_color, clear, s) };
    }
    let _ = avx2;
    step_row_body(cur, up, lerp, p0, u0, delta, want_color, clear, s)
}

/// The optical depth the volume's blur moves across a lookup's start point,
/// to first order: the splat (a tent of half-width `h` on each axis) and the
/// linear steps (`delta` along the ray) blur the extinction along the ray
/// with variance `v = (h² + delta²) / 6`, which carries `−½·v·σ′` of optical
/// depth across the start towards where the extinction falls. Where the
/// far field starts on the near field's edge that is strand area counted
/// twice (the extinction falls away from the receiver: positive) or not at
/// all (it rises: negative); subtracting it removes the near field's
/// hand-off bias to first order. `σ′` from the extinctions where the ray
/// crosses the slices on either side of the start, `delta` apart.
#[inline]
fn handoff_depth(sig_before: f32, sig_after: f32, h: f32, delta: f32) -> f32 {
    let v = (h * h + delta * delta) / 6.0;
    -0.5 * v * (sig_after - sig_before) / delta
}

/// Sweeps the volume along unit `w` and answers every lookup `x[r] +
/// start·w`, taking them in the order `order` (of `0..x.len()`); with
/// [`handoff_depth`]'s correction or without (`handoff`: off only in the
/// test that measures what it corrects).
fn sweep_with(vol: &FibreVolume, w: Vec3, x: &[Vec3], order: &[u32], start: f32, want_color: bool, handoff: bool) -> Sweep {
    let g = &vol.grid;
    let aw = w.abs();
    let a = if aw.x >= aw.y && aw.x >= aw.z { 0 } else if aw.y >= aw.z { 1 } else { 2 };
    let (_, am, af) = axis_order(a);
    let (na, nm, nf) = (g.n[a], g.n[am], g.n[af]);
    let s = if w[a] >= 0.0 { 1i64 } else { -1 };
    let inv = 1.0 / w[a].abs();
    // Offsets (voxels) of the ray within the next slice towards the exit.
    let (om, of) = (w[am] * inv, w[af] * inv);
    let delta = g.h * inv;
    let q = quadric(w);
    let occ = &vol.by_axis[a];
    let (pw, ph) = (nf + 2 * PAD, nm + 2 * PAD);

    // Lookups into the slice they are served from.
    let mut buckets: Vec<Vec<Lookup>> = vec![Vec::new(); na];
    let mut res = Sweep { t: vec![1.0; x.len()], l: if want_color { vec![Vec3::ZERO; x.len()] } else { Vec::new() } };
    let hi = Vec3::new((g.n[0] - 1) as f32, (g.n[1] - 1) as f32, (g.n[2] - 1) as f32);
    let mut waiting = 0usize;
    for &r in order {
        let Some(c) = enter(g.coords(x[r as usize] + w * start), w, hi) else { continue };
        let u = c[a];
        // The slice served from and the fraction of a step to its upstream one.
        // (u ≥ 0, in the box: its floor is its truncation, no libm call.)
        let (i, f) = if s > 0 {
            let i = (u as i64).clamp(0, na as i64 - 1);
            (i, (i + 1) as f32 - u)
        } else {
            let below = u as i64;
            let i = (below + ((below as f32) < u) as i64).clamp(0, na as i64 - 1);
            (i, u - (i - 1) as f32)
        };
        buckets[i as usize].push(Lookup { r, f: f.clamp(0.0, 1.0), cm: c[am], cf: c[af] });
        waiting += 1;
    }

    let (mut cur, mut up) = (Slice::new(pw, ph, want_color), Slice::new(pw, ph, want_color));
    // Integer and fractional parts of the upstream offset.
    let (bm, bf) = (om.floor(), of.floor());
    let (wm, wf) = (om - bm, of - bf);
    let (bm, bf) = (bm as isize, bf as isize);
    let lerp = Lerp4 { w: [(1.0 - wm) * (1.0 - wf), (1.0 - wm) * wf, wm * (1.0 - wf), wm * wf], pw };
    let mut scratch = Rows { sig_u: vec![0.0; nf], e: vec![0.0; nf], a: vec![0.0; nf], b: vec![0.0; nf] };
    let mut occupied_rows = vec![false; ph];
    // The upstream slice's occupied rows (its `sig` and `sj` are zero
    // elsewhere).
    let mut up_rows = vec![false; ph];
    let avx2 = has_avx2();
    let order: Box<dyn Iterator<Item = usize>> = if s > 0 { Box::new((0..na).rev()) } else { Box::new(0..na) };
    for i in order {
        if waiting == 0 {
            break; // every lookup served: the rest of the sweep is not read
        }
        std::mem::swap(&mut occupied_rows, &mut up_rows);
        occupied_rows.fill(false);
        cur.load(occ, i, w, &q, nf, pw, &mut occupied_rows);
        for rm in 0..nm {
            let pr = rm + PAD;
            let ur = (pr as isize + bm) as usize;
            // A row is computed only when it holds hair or sees some upstream.
            if !(occupied_rows[pr] || up.live[ur] || up.live[ur + 1]) {
                cur.clear_row(pr, pw);
                continue;
            }
            cur.live[pr] = true;
            let u0 = ur * pw + (PAD as isize + bf) as usize;
            // No extinction in the row nor upstream of it: the step moves
            // what comes from upstream on unchanged (`e^{−0} = 1` exactly,
            // and no radiance of its own: the same bits as the full step).
            let clear = !(occupied_rows[pr] || up_rows[ur] || up_rows[ur + 1]);
            step_row(avx2, &mut cur, &up, lerp, pr * pw + PAD, u0, delta, want_color, clear, &mut scratch);
        }
        // Lookups between this slice and the upstream one.
        for lk in &buckets[i] {
            let pad = PAD as f32;
            let (um, uf) = (lk.cm + om * lk.f + pad, lk.cf + of * lk.f + pad);
            let (dm, df) = (lk.cm - om * (1.0 - lk.f) + pad, lk.cf - of * (1.0 - lk.f) + pad);
            let (tu, td) = (Tap::new(pw, um, uf), Tap::new(pw, dm, df));
            let sig_u = tu.of(&up.sig);
            let sig_c = td.of(&cur.sig);
            let sig_y = sig_c * lk.f + sig_u * (1.0 - lk.f);
            let d = 0.5 * (sig_y + sig_u) * lk.f * delta;
            let r = lk.r as usize;
            let e = exp_neg(d);
            let t = tu.of(&up.t) * e;
            res.t[r] = if handoff { (t * handoff_depth(sig_c, sig_u, g.h, delta).exp()).min(1.0) } else { t };
            if want_color {
                let mut l = [0.0f32; 3];
                for (ch, lc) in l.iter_mut().enumerate() {
                    let sj_u = tu.of(&up.sj[ch]);
                    let sj_y = td.of(&cur.sj[ch]) * lk.f + sj_u * (1.0 - lk.f);
                    *lc = (1.0 - e) * mean_radiance(sig_y, sig_u, sj_y, sj_u) + e * tu.of(&up.l[ch]);
                }
                res.l[r] = Vec3::from_array(l);
            }
        }
        waiting -= buckets[i].len();
        std::mem::swap(&mut cur, &mut up);
    }
    res
}

/// Continuous voxel coordinates `c` moved along `w` to where the ray enters
/// the box of voxel centres `[0, hi]` (`c` itself when inside); `None` when
/// the ray misses the box.
fn enter(c: Vec3, w: Vec3, hi: Vec3) -> Option<Vec3> {
    if c.cmpge(Vec3::ZERO).all() && c.cmple(hi).all() {
        return Some(c); // inside (most lookups): what the slabs below give
    }
    let (mut t0, mut t1) = (0.0f32, f32::INFINITY);
    for a in 0..3 {
        if w[a].abs() < 1e-12 {
            if c[a] < 0.0 || c[a] > hi[a] {
                return None;
            }
            continue;
        }
        let (ta, tb) = ((0.0 - c[a]) / w[a], (hi[a] - c[a]) / w[a]);
        t0 = t0.max(ta.min(tb));
        t1 = t1.min(ta.max(tb));
    }
    if !(t0 <= t1) {
        return None;
    }
    let e = c + w * t0;
    Some(e.clamp(Vec3::ZERO, hi))
}

#[cfg(test)]
mod tests {
    use super::super::volume::{LitHair, RadianceGrid, VoxelGrid};
    use super::super::NearHair;
    use super::*;

    /// A slab of random straight fibres (isotropic in the slab's plane or
    /// in all directions), its volume built at `h`.
    fn slab(n: usize, along_x: bool, h: f32, seed: u64) -> (FibreVolume, f32) {
        let mut rng = crate::rng::SplitMix64::new(seed);
        let mut near = NearHair { radius: h, ..Default::default() };
        let (size, thick) = (8.0f32, 2.0f32);
        let (len, width) = (0.1f32, 0.01f32);
        for i in 0..n {
            let p = Vec3::new(rng.next_f32() * size, rng.next_f32() * size, rng.next_f32() * thick);
            let t = if along_x { Vec3::X } else { rng.unit_vector() };
            near.push(p, t, len, width * len, i as u64);
        }
        let grid = VoxelGrid::around(Vec3::ZERO, Vec3::new(size, size, thick), h, 2, 1 << 24).unwrap();
        let a_perp = n as f32 * width * len / (size * size * thick);
        (FibreVolume::build(grid, &near, None), a_perp)
    }

    #[test]
    fn exp_neg_is_the_exponential_within_its_bound() {
        assert_eq!(exp_neg(0.0), 1.0);
        assert_eq!(exp_neg(88.0), 0.0);
        assert_eq!(exp_neg(f32::INFINITY), 0.0);
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            let d = i as f32 * 4.3e-4; // 0 … 86
            let want = (-(d as f64)).exp();
            let rel = ((exp_neg(d) as f64 - want) / want).abs();
            worst = worst.max(rel / (1.0 + d as f64));
        }
        assert!(worst < 2e-7, "relative error over 1 + d: {worst}");
    }

    #[test]
    fn a_row_has_the_same_bits_on_either_vector_unit() {
        let (pw, ph, nf) = (20usize, 6usize, 16usize);
        let mut rng = crate::rng::SplitMix64::new(8);
        let mut up = Slice::new(pw, ph, true);
        let [l0, l1, l2] = &mut up.l;
        let [j0, j1, j2] = &mut up.sj;
        for c in [&mut up.t, &mut up.sig, l0, l1, l2, j0, j1, j2] {
            c.iter_mut().for_each(|v| *v = rng.next_f32());
        }
        let rows = || Rows { sig_u: vec![0.0; nf], e: vec![0.0; nf], a: vec![0.0; nf], b: vec![0.0; nf] };
        let lerp = Lerp4 { w: [0.1, 0.2, 0.3, 0.4], pw };
        let run = |avx2: bool, s: &mut Rows| {
            let mut cur = Slice::new(pw, ph, true);
            cur.sig.iter_mut().enumerate().for_each(|(i, v)| *v = (i % 7) as f32 * 0.3);
            cur.sj[1].iter_mut().enumerate().for_each(|(i, v)| *v = (i % 5) as f32 * 0.1);
            step_row(avx2, &mut cur, &up, lerp, 2 * pw + 2, pw + 1, 0.7, true, false, s);
            (cur.t, cur.l)
        };
        let portable = run(false, &mut rows());
        assert!(portable.0[2 * pw + 2..2 * pw + 2 + nf].iter().all(|&t| t > 0.0 && t < 1.0));
        assert_eq!(portable, run(has_avx2(), &mut rows()));
    }

    #[test]
    fn a_row_without_extinction_moves_on_with_the_full_steps_bits() {
        let (pw, ph, nf) = (20usize, 6usize, 16usize);
        let mut rng = crate::rng::SplitMix64::new(11);
        let mut up = Slice::new(pw, ph, true);
        let [l0, l1, l2] = &mut up.l;
        for c in [&mut up.t, l0, l1, l2] {
            c.iter_mut().for_each(|v| *v = rng.next_f32());
        }
        let lerp = Lerp4 { w: [0.1, 0.2, 0.3, 0.4], pw };
        let run = |clear: bool| {
            let mut cur = Slice::new(pw, ph, true);
            let mut s = Rows { sig_u: vec![0.0; nf], e: vec![0.0; nf], a: vec![0.0; nf], b: vec![0.0; nf] };
            step_row(has_avx2(), &mut cur, &up, lerp, 2 * pw + 2, pw + 1, 0.7, true, clear, &mut s);
            (cur.t, cur.l)
        };
        let (full, clear) = (run(false), run(true));
        assert!(full.0[2 * pw + 2..2 * pw + 2 + nf].iter().all(|&t| t > 0.0 && t < 1.0));
        assert_eq!(full, clear);
    }

    #[test]
    fn a_slab_transmits_exp_of_its_optical_depth() {
        // Isotropic fibres: σ = π/4 · A in every direction; from below the
        // slab, up through it at angle θ: exp(−σ · thickness / cos θ) (the
        // mean optical depth over a grid of points below the slab's middle).
        let (vol, a) = slab(40_000, false, 0.25, 1);
        let sigma = std::f32::consts::FRAC_PI_4 * a;
        let dirs = CubeLayout::new(4);
        let x: Vec<Vec3> = (0..64).map(|i| Vec3::new(3.0 + 2.0 * (i % 8) as f32 / 7.0, 3.0 + 2.0 * (i / 8) as f32 / 7.0, -1.0)).collect();
        let far = far_field(&vol, &dirs, None, &x, 0.0, false);
        let mut checked = 0;
        for k in 0..dirs.n_pixels() {
            let w = dirs.dir[k];
            if w.z < 0.7 {
                continue;
            }
            let expect = sigma * 2.0 / w.z;
            let got = (0..x.len()).map(|r| -far.t_of(r)[k].ln()).sum::<f32>() / x.len() as f32;
            assert!((got - expect).abs() < 0.04 * expect, "dir {w}: τ {got} against {expect}");
            checked += 1;
        }
        assert!(checked >= 4);
        // Away from the slab: nothing.
        for k in 0..dirs.n_pixels() {
            if dirs.dir[k].z < -0.2 {
                assert!((0..x.len()).all(|r| far.t_of(r)[k] == 1.0));
            }
        }
    }

    #[test]
    fn the_handoff_correction_takes_out_what_the_blur_moves_across_the_start() {
        // Fibres whose density falls linearly with height, ρ ∝ 1 − z/L on
        // [0, L], in voxels of h = 1: from z₀ straight up, the optical depth
        // left is σ₀·(L − z₀)² / 2L. The blurred volume counts about
        // ½·v·|σ′| = σ₀ / 36 more (v = (h² + h²)/6, σ′ = −σ₀/L, L = 6), which
        // the correction takes out.
        let mut rng = crate::rng::SplitMix64::new(12);
        let (size, l, h) = (8.0f32, 6.0f32, 1.0f32);
        let mut near = NearHair { radius: h, ..Default::default() };
        let (len, area) = (0.1f32, 0.001f32);
        let n = 300_000;
        while near.len() < n {
            let z = rng.next_f32() * l;
            if rng.next_f32() < 1.0 - z / l {
                let p = Vec3::new(rng.next_f32() * size, rng.next_f32() * size, z);
                near.push(p, rng.unit_vector(), len, area, near.len() as u64);
            }
        }
        let grid = VoxelGrid::around(Vec3::ZERO, Vec3::new(size, size, l), h, 2, 1 << 24).unwrap();
        let vol = FibreVolume::build(grid, &near, None);
        // σ₀ at z = 0: the density's mean over the slab is half of it.
        let sigma0 = std::f32::consts::FRAC_PI_4 * (n as f32 * area) / (size * size * l) * 2.0;
        let z0 = 3.0;
        let x: Vec<Vec3> = (0..256).map(|i| Vec3::new(2.0 + 4.0 * (i % 16) as f32 / 15.0, 2.0 + 4.0 * (i / 16) as f32 / 15.0, z0)).collect();
        let want = sigma0 * (l - z0) * (l - z0) / (2.0 * l);
        let tau = |handoff: bool| {
            let order: Vec<u32> = (0..x.len() as u32).collect();
            let s = sweep_with(&vol, Vec3::Z, &x, &order, 0.0, false, handoff);
            s.t.iter().map(|&t| -t.ln()).sum::<f32>() / x.len() as f32
        };
        let (with, without) = (tau(true), tau(false));
        let moved = sigma0 / 36.0;
        assert!((without - want - moved).abs() < 0.3 * moved, "uncorrected τ {without}: want {want} + {moved}");
        assert!((with - want).abs() < 0.3 * moved, "corrected τ {with} against {want}");
    }

    #[test]
    fn aligned_fibres_hide_across_and_not_along() {
        let (vol, a) = slab(20_000, true, 0.25, 2);
        // From the slab's middle plane: along x the fibres show no area; in y
        // they show all of it, through 4 units of slab to its edge (the mean
        // optical depth over a row of points, each column holding about 40
        // pieces).
        let dirs = CubeLayout::new(1);
        let x: Vec<Vec3> = (0..64).map(|i| Vec3::new(1.0 + 6.0 * (i % 8) as f32 / 7.0, 4.0, 0.5 + (i / 8) as f32 / 7.0)).collect();
        let far = far_field(&vol, &dirs, None, &x, 0.0, false);
        let (px, py) = (dirs.pixel_of(Vec3::X), dirs.pixel_of(Vec3::Y));
        let mean_tau = |k: usize| (0..x.len()).map(|r| -far.t_of(r)[k].ln()).sum::<f32>() / x.len() as f32;
        assert!(mean_tau(px) < 0.01, "along the fibres: τ {}", mean_tau(px));
        let expect = a * 4.0;
        assert!((mean_tau(py) - expect).abs() < 0.04 * expect, "across: τ {} against {expect}", mean_tau(py));
    }

    #[test]
    fn radiance_of_a_thick_uniform_slab_is_its_own() {
        // A lit slab much thicker than its mean free path sends back its own
        // radiance; its far side none; transmittance ~0 through it.
        let mut rng = crate::rng::SplitMix64::new(4);
        let mut near = NearHair { radius: 0.25, ..Default::default() };
        let (mut sp, mut sa, mut sr) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..60_000 {
            let p = Vec3::new(rng.next_f32() * 8.0, rng.next_f32() * 8.0, rng.next_f32() * 2.0);
            near.push(p, rng.unit_vector(), 0.1, 0.02, i);
            sp.push(p);
            sa.push(1.0);
            sr.push(Vec3::new(0.5, 0.25, 0.125));
        }
        let grid = VoxelGrid::around(Vec3::ZERO, Vec3::new(8.0, 8.0, 2.0), 0.25, 2, 1 << 24).unwrap();
        let vol = FibreVolume::build(grid, &near, Some(&RadianceGrid::build(grid, LitHair { p: &sp, area: &sa, radiosity: &sr, side: &[] })));
        let dirs = CubeLayout::new(2);
        let x = vec![Vec3::new(4.0, 4.0, -0.5)];
        let far = far_field(&vol, &dirs, None, &x, 0.0, true);
        let k = dirs.pixel_of(Vec3::new(0.1, 0.1, 1.0));
        assert!(far.t_of(0)[k] < 1e-3, "opaque slab lets {} through", far.t_of(0)[k]);
        let l = far.l_of(0)[k];
        assert!((l - Vec3::new(0.5, 0.25, 0.125)).abs().max_element() < 0.02, "radiance {l}");
        let down = dirs.pixel_of(-Vec3::Z);
        assert_eq!(far.l_of(0)[down], Vec3::ZERO);
    }

    #[test]
    fn coarse_colour_directions_carry_the_colour_and_the_fine_ones_where_it_is() {
        // A lit opaque patch seen from below: one colour direction a face
        // (the patch fills it), the transmittance on 216 directions.
        let mut rng = crate::rng::SplitMix64::new(9);
        let mut near = NearHair { radius: 0.25, ..Default::default() };
        let (mut sp, mut sa, mut sr) = (Vec::new(), Vec::new(), Vec::new());
        let own = Vec3::new(0.5, 0.25, 0.125);
        for i in 0..30_000 {
            let p = Vec3::new(3.0 + rng.next_f32() * 2.0, 3.0 + rng.next_f32() * 2.0, rng.next_f32() * 2.0);
            near.push(p, rng.unit_vector(), 0.1, 0.02, i);
            sp.push(p);
            sa.push(1.0);
            sr.push(own);
        }
        let grid = VoxelGrid::around(Vec3::ZERO, Vec3::new(8.0, 8.0, 2.0), 0.25, 2, 1 << 24).unwrap();
        let vol = FibreVolume::build(grid, &near, Some(&RadianceGrid::build(grid, LitHair { p: &sp, area: &sa, radiosity: &sr, side: &[] })));
        let (dirs, coarse, layout) = (CubeLayout::new(6), CubeLayout::new(1), CubeLayout::new(12));
        let x = vec![Vec3::new(4.0, 4.0, -2.0)];
        let far = far_field(&vol, &dirs, Some(&coarse), &x, 0.0, true);
        let exact = far_field(&vol, &dirs, None, &x, 0.0, true);
        assert_eq!((far.n_color_dirs, far.l.len(), far.a.len()), (6, 6, 6));
        assert_eq!(far.t, exact.t, "the transmittance is swept the same either way");
        let taps = FarTaps::with_color(&layout, &dirs, &coarse);
        let (mut open, mut hidden, mut naive_open) = (0, 0, 0.0f32);
        for p in (0..layout.n_pixels()).filter(|&p| layout.dir[p].z > 0.5) {
            let t = taps.at(p, far.t_of(0));
            let l = taps.radiance(p, t, far.l_of(0), far.a_of(0));
            let exact_l = FarTaps::with_color(&layout, &dirs, &dirs).at3(p, exact.l_of(0));
            if t > 0.999 {
                // Nothing that way: no radiance, though the coarse direction
                // that covers the pixel sees the patch.
                assert!(l.max_element() < 1e-3, "pixel {p}: {l} through t = {t}");
                naive_open = naive_open.max(taps.at3(p, far.l_of(0)).max_element());
                open += 1;
            } else if t < 0.05 {
                assert!((l - own).abs().max_element() < 0.03, "pixel {p}: {l}");
                hidden += 1;
            }
            // Everywhere the colour of the exact mode, within the patch's
            // edge blur.
            assert!((l - exact_l).abs().max_element() < 0.15, "pixel {p}: {l} against {exact_l}");
        }
        assert!(open > 10 && hidden > 4, "{open} open, {hidden} hidden pixels");
        assert!(naive_open > 0.2, "interpolating the radiance itself would light the open pixels ({naive_open})");
    }

    #[test]
    fn a_start_point_beyond_the_grid_misses_it() {
        let (vol, _) = slab(2000, false, 0.5, 3);
        let dirs = CubeLayout::new(1);
        let x = vec![Vec3::new(50.0, 4.0, 1.0)];
        let far = far_field(&vol, &dirs, None, &x, 0.0, true);
        for k in 0..dirs.n_pixels() {
            if dirs.dir[k].x > 0.0 {
                assert_eq!(far.t_of(0)[k], 1.0);
            }
        }
        // Looking back at the slab from outside it, something is seen.
        let back = dirs.pixel_of(-Vec3::X);
        assert!(far.t_of(0)[back] < 1.0);
    }

    #[test]
    fn taps_interpolate_within_a_face_and_are_the_identity_at_equal_resolution() {
        let (l, f) = (CubeLayout::new(12), CubeLayout::new(6));
        let taps = FarTaps::with_color(&l, &f, &f);
        for p in 0..l.n_pixels() {
            let w = taps.w[p];
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
            // The taps lie on the pixel's face, and their weighted direction
            // points near the pixel's.
            let d: Vec3 = (0..4).map(|j| f.dir[taps.idx[p][j] as usize] * w[j]).sum();
            assert_eq!(taps.idx[p][0] as usize / 36, p / 144);
            assert!(d.normalize().dot(l.dir[p]) > 0.97, "pixel {p}");
        }
        let same = FarTaps::with_color(&l, &l, &l);
        let t: Vec<f32> = (0..l.n_pixels()).map(|p| p as f32).collect();
        assert!((0..l.n_pixels()).all(|p| same.at(p, &t) == p as f32));
    }

    #[test]
    fn the_far_field_is_the_same_on_any_thread_count() {
        let (vol, _) = slab(5000, false, 0.3, 5);
        let dirs = CubeLayout::new(3);
        let mut rng = crate::rng::SplitMix64::new(6);
        let x: Vec<Vec3> = (0..200).map(|_| Vec3::new(rng.next_f32() * 9.0 - 0.5, rng.next_f32() * 9.0 - 0.5, rng.next_f32() * 3.0 - 0.5)).collect();
        let run = |t: usize| rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap().install(|| (far_field(&vol, &dirs, None, &x, 0.2, true), far_field(&vol, &dirs, Some(&CubeLayout::new(2)), &x, 0.2, true)));
        let ((a, ac), (b, bc)) = (run(1), run(2));
        assert_eq!(a.t, b.t);
        assert_eq!(a.l, b.l);
        assert_eq!((&ac.t, &ac.l, &ac.a), (&bc.t, &bc.l, &bc.a));
    }
}
