//! The per-receiver gather, a pipeline of steps: weights → near field →
//! traverse (which splats and composites each fragment as it arrives, the
//! wide clusters into the far layer) → resolve the far layer → integrate.
//! The types the steps share are in `buffer.rs`.

use super::buffer::Pixels;
use super::far::FarLayer;
pub use super::buffer::{FarSample, GatherCfg, GatherOut, Near, Own};
use super::splat::{splat_strand, StrandPiece};
use super::integrate::{integrate, weights};
use super::microbuffer::CubeLayout;
use super::octree::Octree;
use super::traverse::traverse;
use glam::Vec3;

/// Per-thread buffers, cleared after each receiver.
pub struct Scratch {
    px: Pixels,
    far: FarLayer,
    stack: Vec<u32>,
    hits: Vec<(u32, f32)>,
    found: Vec<(u32, f32)>,
}

impl Scratch {
    pub fn new(layout: &CubeLayout) -> Scratch {
        Scratch { px: Pixels::new(layout), far: FarLayer::new(layout), stack: Vec::new(), hits: Vec::new(), found: Vec::new() }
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
/// but those of the receiver's own strand, nearest first.
#[allow(clippy::too_many_arguments)]
fn splat_near(cfg: &GatherCfg, near: &Near, x: Vec3, n: Vec3, omni: bool, own: Own, s: &mut Scratch, out: &mut GatherOut) {
    let h = near.hair;
    let r = h.radius;
    s.found.clear();
    near.index.within_unsorted_into(x, r * r, &mut s.found);
    crate::spatial::sort_by_distance(&mut s.found);
    for k in 0..s.found.len() {
        let j = s.found[k].0 as usize;
        if h.strand[j] == own.strand || h.length[j] <= 0.0 {
            continue;
        }
        let piece = StrandPiece {
            centre: h.p[j],
            tangent: h.tangent[j],
            length: h.length[j],
            area: h.area[j],
            rho: super::octree::bundle_radius(h.area[j], h.length[j]),
            spread: 0.0,
            col: own.radiosity,
        };
        splat_strand(cfg, &mut s.px, &mut s.hits, x, n, omni, &piece, out);
        out.n_near += 1;
    }
}
