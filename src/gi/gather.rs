//! The per-receiver gather: traverse the octree, rasterise clusters and discs
//! into the micro-buffer, composite, and integrate against the cosine.

use super::microbuffer::CubeLayout;
use super::octree::Octree;
use super::sh;
use super::Falloff;
use glam::Vec3;

/// Smallest splat footprint, pixels across.
const MIN_FOOTPRINT: f32 = 1.5;
/// Width of a splat's soft edge, pixels.
const RAMP: f32 = 2.0;

/// Everything a gather needs besides the tree and the receiver.
pub struct GatherCfg<'a> {
    pub layout: &'a CubeLayout,
    /// No clusters: every disc is rasterised on its own.
    pub exact: bool,
    pub max_solid_angle: f32,
    pub bias: f32,
    /// `f32::INFINITY` when unlimited.
    pub max_distance: f32,
    pub falloff: Falloff,
    pub falloff_power: f32,
    /// Cosine of the cone half-angle about the receiver normal.
    pub cos_cone: f32,
    pub clamp: bool,
    pub sort_bleeding: bool,
    /// Radiance per micro-buffer pixel of the dome lights, if any.
    pub env: Option<&'a [Vec3]>,
    pub want_color: bool,
    pub want_bent: bool,
}

/// What one gather returns.
#[derive(Clone, Copy, Debug, Default)]
pub struct GatherOut {
    pub ao: f32,
    /// Surfel radiosity through the micro-buffer (colour bleeding), / π.
    pub indirect: Vec3,
    /// Dome radiance through the unoccluded directions, / π.
    pub environment: Vec3,
    pub bent: Vec3,
    pub n_clusters: u32,
    pub n_discs_raster: u32,
    pub n_discs_splat: u32,
    /// Nodes skipped by occlusion culling.
    pub n_culled: u32,
}

/// A pixel is taken as fully covered by fragments once their coverage sums
/// to this (a margin over 1 for the rounding of a different summation order).
const FULL: f32 = 1.0 + 1e-4;

/// A partial-coverage fragment in one pixel.
#[derive(Clone, Copy)]
struct Frag {
    pix: u32,
    depth: f32,
    cov: f32,
    col: Vec3,
}

/// Per-thread buffers, cleared after each receiver.
pub struct Scratch {
    w: Vec<f32>,
    odepth: Vec<f32>,
    ocol: Vec<Vec3>,
    ofall: Vec<f32>,
    otouched: Vec<u32>,
    frags: Vec<Frag>,
    sorted: Vec<Frag>,
    counts: Vec<u32>,
    stack: Vec<u32>,
    hits: Vec<(u32, f32)>,
    pcov: Vec<f32>,
    pcol: Vec<Vec3>,
    pmark: Vec<bool>,
    ptouched: Vec<u32>,
    /// Occlusion culling, per pixel: running sum of fragment coverage, the
    /// largest depth among those fragments (-1: none yet), and the depth
    /// beyond which nothing shows through (infinite: not known to be full).
    rcov: Vec<f32>,
    rdep: Vec<f32>,
    full: Vec<f32>,
    ctouched: Vec<u32>,
    n_full: u32,
    /// Culling on for this gather; `track_frags`: also from summed fragments
    /// (with sorted compositing), not only from ray-cast hits.
    track_rays: bool,
    track_frags: bool,
}

impl Scratch {
    pub fn new(layout: &CubeLayout) -> Scratch {
        let n = layout.n_pixels();
        Scratch {
            w: vec![0.0; n],
            odepth: vec![f32::INFINITY; n],
            ocol: vec![Vec3::ZERO; n],
            ofall: vec![0.0; n],
            otouched: Vec::new(),
            frags: Vec::new(),
            sorted: Vec::new(),
            counts: vec![0; n],
            stack: Vec::new(),
            hits: Vec::new(),
            pcov: vec![0.0; n],
            pcol: vec![Vec3::ZERO; n],
            pmark: vec![false; n],
            ptouched: Vec::new(),
            rcov: vec![0.0; n],
            rdep: vec![-1.0; n],
            full: vec![f32::INFINITY; n],
            ctouched: Vec::new(),
            n_full: 0,
            track_rays: false,
            track_frags: false,
        }
    }
}

#[inline]
fn falloff_weight(cfg: &GatherCfg, d: f32) -> f32 {
    match cfg.falloff {
        Falloff::None => 1.0,
        Falloff::Exponential => (-cfg.falloff_power * d).exp(),
        Falloff::Polynomial => {
            if cfg.max_distance.is_finite() {
                (1.0 - d / cfg.max_distance).max(0.0).powf(cfg.falloff_power)
            } else {
                1.0
            }
        }
    }
}

/// Appends a fragment and, with culling, updates the pixel's running coverage.
#[inline]
fn push_frag(s: &mut Scratch, pix: u32, depth: f32, cov: f32, col: Vec3) {
    s.frags.push(Frag { pix, depth, cov, col });
    if s.track_frags {
        let p = pix as usize;
        if s.rdep[p] < 0.0 {
            s.ctouched.push(pix);
        }
        s.rdep[p] = s.rdep[p].max(depth);
        s.rcov[p] += cov;
        if s.rcov[p] >= FULL && s.rdep[p] < s.full[p] {
            if s.full[p] == f32::INFINITY {
                s.n_full += 1;
            }
            s.full[p] = s.rdep[p];
        }
    }
}

/// Adds a blob of solid angle `omega` around unit direction `dir` as
/// fragments: a disc of angular radius α (ω = 2π(1 - cos α)), at least
/// [`MIN_FOOTPRINT`] pixels wide, with edges ramped over one pixel, its
/// coverage scaled so that the covered solid angle is exactly `omega`.
///
/// The ramp and the minimum width matter: binning sub-pixel discs by their
/// centre alone makes the count per pixel fluctuate, and clamping then loses
/// coverage (about 15% on a finely tiled disc).
fn splat(cfg: &GatherCfg, s: &mut Scratch, dir: Vec3, omega: f32, depth: f32, col: Vec3, fall: f32) {
    let l = cfg.layout;
    let p0 = l.pixel_of(dir);
    let d0 = l.domega[p0];
    let pa = d0.sqrt(); // angular size of a pixel here
    let cos_a = (1.0 - omega / std::f32::consts::TAU).max(-1.0);
    let alpha = cos_a.acos().max(0.5 * MIN_FOOTPRINT * pa);
    s.hits.clear();
    let mut sum = 0.0;
    {
        let hits = &mut s.hits;
        l.for_candidates(dir, alpha + RAMP * pa, |p| {
            // Chord length ≈ angle for the small angles that matter here.
            let ang = (l.dir[p] - dir).length();
            let ramp = ((alpha - ang) / (RAMP * pa) + 0.5).clamp(0.0, 1.0);
            if ramp > 0.0 {
                hits.push((p as u32, ramp));
                sum += ramp * l.domega[p];
            }
        });
    }
    if !(sum > 0.0) {
        if s.w[p0] > 0.0 {
            push_frag(s, p0 as u32, depth, fall * omega / d0, col);
        }
        return;
    }
    let scale = fall * omega / sum;
    for k in 0..s.hits.len() {
        let (p, ramp) = s.hits[k];
        if s.w[p as usize] > 0.0 {
            push_frag(s, p, depth, ramp * scale, col);
        }
    }
}

/// Ray-casts every candidate pixel against one disc: exact visibility.
fn raster_disc(cfg: &GatherCfg, s: &mut Scratch, x: Vec3, c: Vec3, n: Vec3, r: f32, axis: Vec3, half_angle: f32, col: Vec3) {
    let l = cfg.layout;
    let vn = (c - x).dot(n);
    let r2 = r * r;
    l.for_candidates(axis, half_angle, |p| {
        if s.w[p] <= 0.0 {
            return;
        }
        let d = l.dir[p];
        let denom = d.dot(n);
        if denom.abs() < 1e-12 {
            return;
        }
        let t = vn / denom;
        if !(t > 0.0) || t > cfg.max_distance || t >= s.odepth[p] {
            return;
        }
        if (x + d * t - c).length_squared() <= r2 {
            if s.odepth[p] == f32::INFINITY {
                s.otouched.push(p as u32);
            }
            s.odepth[p] = t;
            s.ocol[p] = col;
            s.ofall[p] = falloff_weight(cfg, t);
            // A ray-cast hit hides everything behind it.
            if s.track_rays && t < s.full[p] {
                if s.full[p] == f32::INFINITY {
                    s.n_full += 1;
                }
                s.full[p] = t;
            }
        }
    });
}

/// Gathers occlusion (and colour) at receiver `p` with normal `n`.
///
/// `n` is normalised here; a zero normal means "all directions, uniform
/// weight" (a point with no normal).
pub fn gather(tree: &Octree, cfg: &GatherCfg, p: Vec3, n: Vec3, s: &mut Scratch) -> GatherOut {
    let l = cfg.layout;
    let n = n.normalize_or_zero();
    let omni = n == Vec3::ZERO;
    let x = p + n * cfg.bias;
    let mut out = GatherOut::default();

    // Cosine weights over the cone.
    let mut wsum = 0.0f32;
    let mut env_all = Vec3::ZERO;
    let mut dir_all = Vec3::ZERO;
    for k in 0..l.n_pixels() {
        let c = if omni { 1.0 } else { n.dot(l.dir[k]) };
        let w = if omni {
            l.domega[k]
        } else if c > 0.0 && c >= cfg.cos_cone {
            c * l.domega[k]
        } else {
            0.0
        };
        s.w[k] = w;
        if w > 0.0 {
            wsum += w;
            if let Some(env) = cfg.env {
                env_all += env[k] * w;
            }
            if cfg.want_bent {
                dir_all += l.dir[k] * w;
            }
        }
    }
    if !(wsum > 0.0) || tree.nodes.is_empty() {
        out.ao = 0.0;
        out.bent = if cfg.want_bent { n } else { Vec3::ZERO };
        if wsum > 0.0 {
            out.environment = env_all / wsum;
        }
        return out;
    }

    // Discs wider than about two pixels are ray-cast, smaller ones splatted.
    let pixel_angle = 2.0 / l.res as f32;

    // Occlusion culling (approx mode, clamped coverage): traverse near to far
    // and skip a node when every pixel its fragments could reach is already
    // fully covered by fragments or ray-cast hits nearer than the node. The
    // composite would give such a node's fragments zero weight, so culling
    // changes results only by rounding. Fragments land in pixels whose centre
    // lies within the node's reach cone widened by a splat's minimum radius
    // and ramp (< 2 pixels; the margin is 3 of the widest pixels).
    let cull = cfg.clamp && !cfg.exact;
    s.track_rays = cull;
    s.track_frags = cull && cfg.sort_bleeding;
    let cull_margin = 3.0 * pixel_angle + 1e-3;

    s.stack.clear();
    s.stack.push(0);
    while let Some(ni) = s.stack.pop() {
        let node = &tree.nodes[ni as usize];
        let half = (node.bmax - node.bmin) * 0.5;
        let centre = (node.bmax + node.bmin) * 0.5;
        if !omni && (centre - x).dot(n) + half.dot(n.abs()) <= 0.0 {
            continue; // wholly below the receiver's horizon
        }
        if cfg.max_distance.is_finite() || (cull && s.n_full > 0) {
            let gap = (node.bmin - x).max(x - node.bmax).max(Vec3::ZERO).length();
            if gap > cfg.max_distance {
                continue;
            }
            if cull && s.n_full > 0 && gap > 0.0 {
                let cv = centre - x;
                let cd = cv.length();
                let mut cull_fail = false;
                if cd > node.reach {
                    let axis = cv / cd;
                    // Cheap early out: the pixel on the axis (always inside
                    // the tested cone) not full in front of the node.
                    let pc = l.pixel_of(axis);
                    if s.w[pc] > 0.0 && !(s.full[pc] < gap) {
                        cull_fail = true;
                    }
                    let theta = (node.reach / cd).asin() + cull_margin;
                    let cos_t = theta.min(std::f32::consts::PI).cos();
                    let (w, dirs, full) = (&s.w, &l.dir, &s.full);
                    let hidden = !cull_fail && l.all_candidates(axis, theta, |p| w[p] <= 0.0 || dirs[p].dot(axis) < cos_t || full[p] < gap);
                    if hidden {
                        out.n_culled += 1;
                        continue;
                    }
                }
            }
        }
        let v = node.centroid - x;
        let dist2 = v.length_squared();
        let dist = dist2.sqrt();
        // A cluster covers at most its bounding sphere's silhouette: in dense
        // hair the summed area of overlapping discs overstates it.
        let silhouette = std::f32::consts::PI * node.radius * node.radius;
        if !cfg.exact && dist > node.radius && node.area.min(silhouette) < cfg.max_solid_angle * dist2 {
            if dist > cfg.max_distance {
                continue;
            }
            // One cluster: its projected area and power towards the receiver.
            let dir = v / dist;
            // As for splatted discs: a centroid below the horizon would leak.
            if !omni && dir.dot(n) <= 0.0 {
                continue;
            }
            let y = sh::basis(-dir);
            let a_proj = sh::eval(&tree.sh_area[ni as usize], &y);
            if a_proj > 0.0 {
                let col = if cfg.want_color {
                    (sh::eval3(&tree.sh_power[ni as usize], &y) / a_proj).max(Vec3::ZERO)
                } else {
                    Vec3::ZERO
                };
                out.n_clusters += 1;
                splat(cfg, s, dir, a_proj.min(silhouette) / dist2, dist, col, falloff_weight(cfg, dist));
            }
            continue;
        }
        if node.n_children > 0 {
            if cull {
                // Nearest child on top of the stack (ties: octant order).
                let mut ch = [(0.0f32, 0u32); 8];
                let m = node.n_children as usize;
                for (j, c) in (node.first_child..node.first_child + node.n_children).enumerate() {
                    let cn = &tree.nodes[c as usize];
                    let key = ((cn.bmin + cn.bmax) * 0.5 - x).length_squared();
                    let mut k = j;
                    while k > 0 && ch[k - 1].0 > key {
                        ch[k] = ch[k - 1];
                        k -= 1;
                    }
                    ch[k] = (key, c);
                }
                for j in (0..m).rev() {
                    s.stack.push(ch[j].1);
                }
            } else {
                for c in node.first_child..node.first_child + node.n_children {
                    s.stack.push(c);
                }
            }
            continue;
        }
        for k in node.start as usize..node.end as usize {
            let c = tree.p[k];
            let r = tree.radius[k];
            let nk = tree.n[k];
            let v = c - x;
            let dist = v.length();
            if !(dist > 1e-12) || dist - r > cfg.max_distance {
                continue;
            }
            let dir = v / dist;
            let facing = -dir.dot(nk); // > 0: the receiver sees the disc's front
            if !tree.two_sided[k] && facing <= 0.0 {
                continue;
            }
            let half_angle = if dist > r { (r / dist).asin() } else { std::f32::consts::PI };
            let col = tree.radiosity[k];
            if half_angle > pixel_angle {
                out.n_discs_raster += 1;
                raster_disc(cfg, s, x, c, nk, r, dir, half_angle, col);
            } else {
                // A splat is blurred over a pixel or two: one centred below the
                // horizon (a coplanar neighbour) would leak above it.
                if dist > cfg.max_distance || (!omni && dir.dot(n) <= 0.0) {
                    continue;
                }
                out.n_discs_splat += 1;
                let omega = tree.area[k] * facing.abs() / (dist * dist);
                splat(cfg, s, dir, omega, dist, col, falloff_weight(cfg, dist));
            }
        }
    }

    // Reset the culling state (before `composite` clears `otouched`).
    for &p in &s.ctouched {
        let p = p as usize;
        s.rcov[p] = 0.0;
        s.rdep[p] = -1.0;
        s.full[p] = f32::INFINITY;
    }
    for &p in &s.otouched {
        s.full[p as usize] = f32::INFINITY;
    }
    s.ctouched.clear();
    s.n_full = 0;

    composite(cfg, s);

    // Integrate.
    let mut occ = 0.0f32;
    let mut col = Vec3::ZERO;
    let mut env_blocked = Vec3::ZERO;
    let mut dir_blocked = Vec3::ZERO;
    for &p in &s.ptouched {
        let p = p as usize;
        let w = s.w[p];
        let cov = s.pcov[p];
        occ += w * cov;
        col += s.pcol[p] * w;
        let cov1 = cov.min(1.0);
        if let Some(env) = cfg.env {
            env_blocked += env[p] * (w * cov1);
        }
        if cfg.want_bent {
            dir_blocked += l.dir[p] * (w * cov1);
        }
        s.pcov[p] = 0.0;
        s.pcol[p] = Vec3::ZERO;
        s.pmark[p] = false;
    }
    s.ptouched.clear();
    out.ao = (occ / wsum).clamp(0.0, 1.0);
    if cfg.want_color {
        out.indirect = col / wsum;
    }
    if cfg.env.is_some() {
        out.environment = (env_all - env_blocked).max(Vec3::ZERO) / wsum;
    }
    if cfg.want_bent {
        out.bent = (dir_all - dir_blocked).try_normalize().unwrap_or(if omni { Vec3::ZERO } else { n });
    }
    out
}

/// Turns fragments and ray-cast hits into per-pixel coverage and colour
/// (`pcov`, `pcol`, listed in `ptouched`), and resets the hit buffers.
fn composite(cfg: &GatherCfg, s: &mut Scratch) {
    let Scratch { frags, sorted, counts, odepth, ocol, ofall, otouched, pcov, pcol, ptouched, pmark, .. } = s;
    let mut add_touched = |p: usize, ptouched: &mut Vec<u32>| {
        if !pmark[p] {
            pmark[p] = true;
            ptouched.push(p as u32);
        }
    };
    if !cfg.clamp {
        // Overlapping occluders simply add up (fast, can over-darken).
        for f in frags.iter() {
            add_touched(f.pix as usize, ptouched);
            pcov[f.pix as usize] += f.cov;
            pcol[f.pix as usize] += f.col * f.cov;
        }
        for &p in otouched.iter() {
            let p = p as usize;
            add_touched(p, ptouched);
            pcov[p] += ofall[p];
            pcol[p] += ocol[p] * ofall[p];
        }
    } else if cfg.sort_bleeding {
        // Front to back per pixel; coverage adds up to 1, nearer hides farther.
        // Counting sort by pixel (stable), then insertion sort by depth within
        // each pixel's few fragments.
        counts.iter_mut().for_each(|c| *c = 0);
        for f in frags.iter() {
            counts[f.pix as usize] += 1;
        }
        let mut acc = 0u32;
        for c in counts.iter_mut() {
            let n = *c;
            *c = acc;
            acc += n;
        }
        sorted.clear();
        sorted.resize(frags.len(), Frag { pix: 0, depth: 0.0, cov: 0.0, col: Vec3::ZERO });
        for f in frags.iter() {
            let c = &mut counts[f.pix as usize];
            sorted[*c as usize] = *f;
            *c += 1;
        }
        std::mem::swap(frags, sorted);
        let mut i = 0;
        while i < frags.len() {
            let p = frags[i].pix;
            let mut j = i + 1;
            while j < frags.len() && frags[j].pix == p {
                let f = frags[j];
                let mut k = j;
                while k > i && frags[k - 1].depth > f.depth {
                    frags[k] = frags[k - 1];
                    k -= 1;
                }
                frags[k] = f;
                j += 1;
            }
            i = j;
        }
        let mut i = 0;
        while i < frags.len() {
            let p = frags[i].pix as usize;
            let mut cov = 0.0f32;
            let mut col = Vec3::ZERO;
            while i < frags.len() && frags[i].pix as usize == p {
                let f = frags[i];
                i += 1;
                if f.depth >= odepth[p] || cov >= 1.0 {
                    continue;
                }
                let c = f.cov.min(1.0 - cov);
                cov += c;
                col += f.col * c;
            }
            if odepth[p] < f32::INFINITY {
                let c = ofall[p].min(1.0 - cov).max(0.0);
                cov += c;
                col += ocol[p] * c;
                odepth[p] = -1.0; // done; reset below
            }
            add_touched(p, ptouched);
            pcov[p] = cov;
            pcol[p] = col;
        }
        for &p in otouched.iter() {
            let p = p as usize;
            if odepth[p] >= 0.0 {
                add_touched(p, ptouched);
                pcov[p] = ofall[p];
                pcol[p] = ocol[p] * ofall[p];
            }
        }
    } else {
        // Clamped but unsorted: the colours of the fragments in front of the
        // nearest ray-cast hit are averaged by coverage.
        for f in frags.iter() {
            let p = f.pix as usize;
            if f.depth >= odepth[p] {
                continue;
            }
            add_touched(p, ptouched);
            pcov[p] += f.cov;
            pcol[p] += f.col * f.cov;
        }
        for &p in ptouched.iter() {
            let p = p as usize;
            let sum = pcov[p];
            if sum > 1.0 {
                pcol[p] *= 1.0 / sum;
                pcov[p] = 1.0;
            }
        }
        for &p in otouched.iter() {
            let p = p as usize;
            add_touched(p, ptouched);
            let c = ofall[p].min(1.0 - pcov[p]).max(0.0);
            pcov[p] += c;
            pcol[p] += ocol[p] * c;
        }
    }
    for &p in otouched.iter() {
        odepth[p as usize] = f32::INFINITY;
    }
    otouched.clear();
    frags.clear();
}
