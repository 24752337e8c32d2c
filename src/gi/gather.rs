//! The per-receiver gather, a pipeline of four steps: weights → traverse
//! (which splats and composites each fragment as it arrives) → integrate.
//! The types the steps share are in `buffer.rs`.

use super::buffer::Pixels;
pub use super::buffer::{GatherCfg, GatherOut};
use super::integrate::{integrate, weights};
use super::microbuffer::CubeLayout;
use super::octree::Octree;
use super::traverse::traverse;
use glam::Vec3;

/// Per-thread buffers, cleared after each receiver.
pub struct Scratch {
    px: Pixels,
    stack: Vec<u32>,
    hits: Vec<(u32, f32)>,
}

impl Scratch {
    pub fn new(layout: &CubeLayout) -> Scratch {
        Scratch { px: Pixels::new(layout), stack: Vec::new(), hits: Vec::new() }
    }
}

/// Gathers occlusion (and colour) at receiver `p` with normal `n`.
///
/// `n` is normalised here; a zero normal means "all directions, uniform
/// weight" (a point with no normal).
pub fn gather(tree: &Octree, cfg: &GatherCfg, p: Vec3, n: Vec3, s: &mut Scratch) -> GatherOut {
    let n = n.normalize_or_zero();
    let omni = n == Vec3::ZERO;
    let x = p + n * cfg.bias;
    let mut out = GatherOut::default();
    let open = weights(cfg, n, omni, &mut s.px);
    if !(open.wsum > 0.0) || tree.nodes.is_empty() {
        out.bent = if cfg.want_bent { n } else { Vec3::ZERO };
        if open.wsum > 0.0 {
            out.environment = open.env / open.wsum;
        }
        return out;
    }
    s.px.clamp = cfg.clamp;
    s.px.sort = cfg.sort_bleeding;
    traverse(tree, cfg, x, n, omni, &mut s.px, &mut s.stack, &mut s.hits, &mut out);
    integrate(cfg, &s.px, &open, n, omni, &mut out);
    s.px.reset();
    out
}
