//! The per-receiver gather, a pipeline of steps: weights → near field →
//! traverse (which splats and composites each fragment as it arrives, the
//! wide clusters into the far layer) → resolve the far layer → integrate.
//! The types the steps share are in `buffer.rs`.

use super::buffer::Pixels;
pub use super::buffer::{FarSample, GatherCfg, GatherOut, MeshSample, Near, Own};
use super::far::FarLayer;
use super::integrate::{integrate, weights};
use super::microbuffer::CubeLayout;
use super::octree::Octree;
use super::splat::{raster_strand, ray_segment, splat_strand, strand_is_wide, Joints, StrandPiece};
use super::traverse::traverse;
use super::NearHair;
use glam::Vec3;

/// Per-thread buffers, cleared after each receiver.
pub struct Scratch {
    px: Pixels,
    far: FarLayer,
    stack: Vec<u32>,
    hits: Vec<(u32, f32)>,
    found: Vec<(u32, f32)>,
    /// The strands whose tube holds the receiver (`splat_near`).
    inside: Vec<u64>,
}

impl Scratch {
    pub fn new(layout: &CubeLayout) -> Scratch {
        Scratch { px: Pixels::new(layout), far: FarLayer::new(layout), stack: Vec::new(), hits: Vec::new(), found: Vec::new(), inside: Vec::new() }
    }
}

/// Gathers occlusion (and colour) at receiver `p` with normal `n`.
///
/// `n` is normalised here; a zero normal means "all directions, uniform
/// weight" (a point with no normal).
pub fn gather(tree: &Octree, cfg: &GatherCfg, p: Vec3, n: Vec3, own: Own, far: Option<FarSample>, s: &mut Scratch) -> GatherOut {
    let n = n.normalize_or_zero();
    let omni = n == Vec3::ZERO;
    let x = p + n * cfg.bias;
    let mut out = GatherOut::default();
    let open = weights(cfg, n, omni, &mut s.px);
    if !(open.wsum > 0.0) || (tree.nodes.is_empty() && far.is_none() && cfg.near.is_none()) {
        out.bent = if cfg.want_bent { n } else { Vec3::ZERO };
        if open.wsum > 0.0 {
            out.environment = open.env / open.wsum;
        }
        return out;
    }
    s.px.clamp = cfg.clamp;
    s.px.sort = cfg.sort_bleeding;
    // Fullness is tracked (for the traversal's occlusion culling) from the
    // first fragment on, the near strands' too: set here, per receiver, not
    // left to the traversal, or the first receiver of a scratch would be
    // gathered without it and the result would depend on which receivers
    // shared its scratch (rayon's work stealing).
    s.px.track = cfg.culls();
    let r_near = cfg.near_radius();
    // Where the far hair is a volume (composited after everything in the
    // micro-buffer), a surface beyond the near field lies behind it.
    s.px.behind_from = if cfg.far.is_some() && far.is_some() && cfg.clamp && cfg.sort_bleeding { r_near } else { f32::INFINITY };
    // Near strands first: they are the nearest (and hide what is behind).
    if let (Some(near), true) = (cfg.near, r_near > 0.0) {
        splat_near(cfg, &near, x, n, omni, own, s, &mut out);
    }
    if !tree.nodes.is_empty() {
        traverse(tree, cfg, x, n, omni, r_near, &mut s.px, &mut s.far, &mut s.stack, &mut s.hits, &mut out);
    }
    s.far.resolve();
    integrate(cfg, &s.px, &s.far, far, &open, n, omni, &mut out);
    s.px.reset();
    s.far.clear();
    out
}

/// Splats every near piece whose centre lies within the near radius of `x`,
/// but those of the receiver's own strand and of strands it is inside,
/// nearest first.
#[allow(clippy::too_many_arguments)]
fn splat_near(cfg: &GatherCfg, near: &Near, x: Vec3, n: Vec3, omni: bool, own: Own, s: &mut Scratch, out: &mut GatherOut) {
    let h = near.hair;
    let r = h.radius;
    let pixel_angle = 2.0 / cfg.layout.res as f32;
    s.found.clear();
    near.index.within_unsorted_into(x, r * r, &mut s.found);
    crate::spatial::sort_by_distance(&mut s.found);
    // A receiver inside a strand's tube sees none of that strand (its rays
    // leave it; as in the ray-traced truth).
    s.inside.clear();
    for &(j, d2) in &s.found {
        let j = j as usize;
        let (l, r) = (h.length[j], 0.5 * h.area[j] / h.length[j].max(f32::MIN_POSITIVE));
        if !(l > 0.0) || d2 > (0.5 * l + r) * (0.5 * l + r) {
            continue;
        }
        let start = h.p[j] - x - h.tangent[j] * (0.5 * l);
        if ray_segment(Vec3::ZERO, start, h.tangent[j], l).1 <= r && !s.inside.contains(&h.strand[j]) {
            s.inside.push(h.strand[j]);
        }
    }
    for k in 0..s.found.len() {
        let j = s.found[k].0 as usize;
        if h.strand[j] == own.strand || h.length[j] <= 0.0 || s.inside.contains(&h.strand[j]) {
            continue;
        }
        let piece = StrandPiece {
            centre: h.p[j],
            tangent: h.tangent[j],
            length: h.length[j],
            area: h.area[j],
            rho: super::octree::bundle_radius(h.area[j], h.length[j]),
            spread: 0.0,
            col: near.radiance.get(j).map_or(own.radiosity, |(l, side)| *l * lit_share(side, h.tangent[j], x - h.p[j])),
        };
        out.n_near += 1;
        // A near piece is one strand: where it is wider than three pixels
        // it is opaque over them, which optical depth spread over round
        // splats is not (a strand as wide as its spacing came out 0.06 too
        // open).
        let r = 0.5 * h.area[j] / h.length[j];
        let start = h.p[j] - x - h.tangent[j] * (0.5 * h.length[j]);
        let (_, axis_dist) = ray_segment(Vec3::ZERO, start, h.tangent[j], h.length[j]);
        if strand_is_wide(r, axis_dist, pixel_angle) {
            out.n_strands_raster += 1;
            raster_strand(cfg, &mut s.px, x, &piece, r, near_joints(near, j));
            continue;
        }
        splat_strand(cfg, &mut s.px, &mut s.hits, x, n, omni, &piece, out);
    }
}

/// The share of a strand's mean radiance it sends towards `to` (from the
/// strand to the viewer), by the view across the strand ([`super::Side`]).
#[inline]
pub(crate) fn lit_share(side: &super::Side, tangent: Vec3, to: Vec3) -> f32 {
    side.share((to - tangent * tangent.dot(to)).normalize_or_zero())
}

/// Near piece `j`'s joints, read where each strand's pieces are in order
/// (`Near::joints_from`).
fn near_joints(near: &Near, j: usize) -> Joints {
    match near.joints_from {
        Some((given, at)) => joints(given, at[j] as usize),
        None => joints(near.hair, j),
    }
}

/// The tangents of the pieces joined to piece `j`'s ends: the strand's
/// pieces are consecutive, in order, and joined where one's end is the
/// next's start (a piece left out for bad data breaks the joint).
fn joints(h: &NearHair, j: usize) -> Joints {
    let end = |k: usize| h.p[k] + h.tangent[k] * (0.5 * h.length[k]);
    let start = |k: usize| h.p[k] - h.tangent[k] * (0.5 * h.length[k]);
    let joined = |k0: usize, k1: usize| {
        h.strand[k0] == h.strand[k1] && h.length[k0] > 0.0 && h.length[k1] > 0.0 && (end(k0) - start(k1)).length() <= 1e-3 * h.length[k0].min(h.length[k1])
    };
    Joints {
        prev: (j > 0 && joined(j - 1, j)).then(|| h.tangent[j - 1]),
        next: (j + 1 < h.len() && joined(j, j + 1)).then(|| h.tangent[j + 1]),
    }
}
