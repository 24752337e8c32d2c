//! Shadow rays through the octree, laid out for them.
//!
//! [`ShadowTree`] holds what a shadow ray reads of an [`Octree`] and nothing
//! else: per inner node the bounds of its (up to 8, contiguous) children side
//! by side, one array per coordinate, so that one pass tests them all; per
//! surfel one packed record (position, normal or tangent, and the numbers its
//! intersection needs, computed once). The octree's nodes (64 bytes, one
//! fetch per node tested) and its per-surfel columns (seven arrays) made a
//! shadow ray at production size mostly a wait on memory.
//!
//! A ray visits the same nodes in the same order as a traversal that tests
//! each node when it is popped (children pushed in index order), and sums the
//! same optical depths in the same order: the transmittance is the same to
//! the bit (tested against [`Octree::transmittance`]).

use super::octree::{shadow_depth, Octree, OPAQUE_DEPTH};
use glam::Vec3;

/// Children an octree node has at most.
const KIDS: usize = 8;

/// The bounds of one inner node's children, coordinate by coordinate. Unused
/// lanes hold lo = +∞, hi = −∞, which the slab test lets every ray into
/// (near −∞, far +∞): the traversal looks at the first `n` lanes only.
/// Aligned to cache lines, so that a prefetch of its lines covers it.
#[derive(Clone, Copy, Debug)]
#[repr(align(64))]
struct ChildBounds {
    lo: [[f32; KIDS]; 3],
    hi: [[f32; KIDS]; 3],
    /// Each child as a [`NodeRef`].
    kids: [u32; KIDS],
    /// Children in use (lanes `0..n`).
    n: u32,
}

/// A node, from its parent: an inner node is the index of its
/// [`ChildBounds`]; a leaf is [`LEAF`] | the index of its first
/// [`LeafBlock`] (its blocks are consecutive, the last one marked). The
/// parent holds what the traversal reads next, so a node's own record is
/// never fetched just to learn what it is.
type NodeRef = u32;

/// The bit of a [`NodeRef`] that makes it a leaf.
const LEAF: u32 = 1 << 31;

/// Up to [`LANES`] surfels of one leaf as a shadow ray sees them, one array
/// per number. Unused lanes are discs of radius² −1, which nothing hits.
#[derive(Clone, Copy, Debug)]
#[repr(align(64))]
struct LeafBlock {
    p: [[f32; LANES]; 3],
    /// Strand: its unit tangent; disc: its unit normal.
    axis: [[f32; LANES]; 3],
    /// Half the strand piece's length, or 0 for a disc.
    half_length: [f32; LANES],
    /// Strand: its bundle radius squared (the capsule's); disc: its radius squared.
    size_sq: [f32; LANES],
    /// Strand: the optical depth a ray through its capsule picks up.
    depth: [f32; LANES],
    /// Lane l is surfel `first + l` (octree order).
    first: u32,
    /// Which lanes are strands, which discs (bit l for lane l).
    strands: u8,
    discs: u8,
    /// The leaf's last block.
    last: bool,
}

/// Surfels a [`LeafBlock`] holds.
const LANES: usize = 8;

/// What shadow rays read of an [`Octree`]; see the module documentation.
pub struct ShadowTree {
    /// The root, `None` for an empty tree.
    root: Option<NodeRef>,
    bounds: Vec<ChildBounds>,
    blocks: Vec<LeafBlock>,
    /// The root's bounds (the only node not tested as somebody's child).
    root_lo: Vec3,
    root_hi: Vec3,
}

impl ShadowTree {
    pub fn new(tree: &Octree) -> ShadowTree {
        let (lo, hi) = tight_bounds(tree);
        // Every leaf's blocks, then every inner node's bounds (by node index).
        let mut blocks = Vec::new();
        let mut refs: Vec<NodeRef> = vec![0; tree.nodes.len()];
        for (ni, node) in tree.nodes.iter().enumerate() {
            if node.n_children == 0 {
                assert!(blocks.len() < LEAF as usize, "blocks are indexed in 31 bits");
                refs[ni] = LEAF | blocks.len() as u32;
                for first in (node.start..node.end).step_by(LANES) {
                    blocks.push(LeafBlock::new(tree, first..node.end.min(first + LANES as u32)));
                }
                if let Some(b) = blocks.last_mut() {
                    b.last = true;
                }
            }
        }
        let inner: Vec<usize> = (0..tree.nodes.len()).filter(|&ni| tree.nodes[ni].n_children > 0).collect();
        for (b, &ni) in inner.iter().enumerate() {
            refs[ni] = b as u32;
        }
        let bounds = inner
            .iter()
            .map(|&ni| {
                let node = &tree.nodes[ni];
                let n = node.n_children as usize;
                assert!(n <= KIDS, "an octree node has at most 8 children");
                let mut cb = ChildBounds { lo: [[f32::INFINITY; KIDS]; 3], hi: [[f32::NEG_INFINITY; KIDS]; 3], kids: [0; KIDS], n: n as u32 };
                for l in 0..n {
                    let c = node.first_child as usize + l;
                    for a in 0..3 {
                        cb.lo[a][l] = lo[c][a];
                        cb.hi[a][l] = hi[c][a];
                    }
                    cb.kids[l] = refs[c];
                }
                cb
            })
            .collect();
        let (root_lo, root_hi) = (lo.first().copied().unwrap_or(Vec3::ZERO), hi.first().copied().unwrap_or(Vec3::ZERO));
        ShadowTree { root: refs.first().copied(), bounds, blocks, root_lo, root_hi }
    }

    /// Transmittance along the ray `o + t d` (unit `d`), `t_min < t < t_max`,
    /// skipping surfel `skip` (octree order): 0 when a disc is hit (discs
    /// block from both sides), else the product of `exp(−τ)` over the strand
    /// bundles it crosses (0 once τ passes [`OPAQUE_DEPTH`]). A strand piece
    /// is a capsule of its bundle radius. `stack` is scratch space.
    pub fn transmittance(&self, o: Vec3, d: Vec3, t_min: f32, t_max: f32, skip: u32, stack: &mut Vec<NodeRef>) -> f32 {
        let Some(root) = self.root else {
            return 1.0;
        };
        let inv = Vec3::ONE / d;
        let enters = |lo: Vec3, hi: Vec3| {
            let t0 = (lo - o) * inv;
            let t1 = (hi - o) * inv;
            let tn = t0.min(t1).max_element().max(t_min);
            let tf = t0.max(t1).min_element().min(t_max);
            tn <= tf
        };
        if !enters(self.root_lo, self.root_hi) {
            return 1.0;
        }
        let mut tau = 0.0f32;
        stack.clear();
        stack.push(root);
        while let Some(node) = stack.pop() {
            if node & LEAF != 0 {
                for block in &self.blocks[(node & !LEAF) as usize..] {
                    let (blocked, mut strands) = block.crossed(o, d, t_min, t_max, skip);
                    if blocked {
                        return 0.0;
                    }
                    // In lane order, as the surfels' order; depths are
                    // positive (the octree holds surfels of positive finite
                    // area and length only), so past the threshold within
                    // the block means past it at the block's end.
                    while strands != 0 {
                        tau += block.depth[strands.trailing_zeros() as usize];
                        strands &= strands - 1;
                    }
                    if tau > OPAQUE_DEPTH {
                        return 0.0;
                    }
                    if block.last {
                        break;
                    }
                }
            } else {
                let b = &self.bounds[node as usize];
                let hits = Self::children_entered(b, o, inv, t_min, t_max);
                for (l, &kid) in b.kids.iter().enumerate().take(b.n as usize) {
                    if hits & (1 << l) != 0 {
                        self.prefetch(kid);
                        stack.push(kid);
                    }
                }
            }
        }
        (-tau).exp()
    }

    /// Asks for the cache lines of what `node` will read first (a hint: no
    /// effect on any result).
    #[inline(always)]
    fn prefetch(&self, node: NodeRef) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            let (p, bytes): (*const i8, usize) = if node & LEAF != 0 {
                (self.blocks.as_ptr().wrapping_add((node & !LEAF) as usize).cast(), std::mem::size_of::<LeafBlock>())
            } else {
                (self.bounds.as_ptr().wrapping_add(node as usize).cast(), std::mem::size_of::<ChildBounds>())
            };
            // SAFETY: a prefetch never faults, whatever the address.
            unsafe {
                for offset in (0..bytes).step_by(64) {
                    _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(offset));
                }
            }
        }
    }

    /// Bit l set when the ray enters child l's box: the slab test of
    /// [`Octree::transmittance`], child by child (the same operations, so
    /// the same answers, NaN and signed zeros included). Four children at a
    /// time with SSE made no difference: the time goes to fetching the
    /// nodes.
    #[inline]
    fn children_entered(b: &ChildBounds, o: Vec3, inv: Vec3, t_min: f32, t_max: f32) -> u32 {
        let (o, inv) = (o.to_array(), inv.to_array());
        let mut tn = [t_min; KIDS];
        let mut tf = [t_max; KIDS];
        // max_element / min_element of glam's Vec3: x against (y against z).
        let mut near = [[0.0f32; KIDS]; 3];
        let mut far = [[0.0f32; KIDS]; 3];
        for a in 0..3 {
            for l in 0..KIDS {
                let t0 = (b.lo[a][l] - o[a]) * inv[a];
                let t1 = (b.hi[a][l] - o[a]) * inv[a];
                near[a][l] = t0.min(t1);
                far[a][l] = t0.max(t1);
            }
        }
        let mut mask = 0u32;
        for l in 0..KIDS {
            tn[l] = near[0][l].max(near[1][l].max(near[2][l])).max(tn[l]);
            tf[l] = far[0][l].min(far[1][l].min(far[2][l])).min(tf[l]);
            mask |= ((tn[l] <= tf[l]) as u32) << l;
        }
        mask
    }
}

impl LeafBlock {
    fn new(tree: &Octree, surfels: std::ops::Range<u32>) -> LeafBlock {
        let mut b = LeafBlock {
            p: [[0.0; LANES]; 3],
            axis: [[0.0; LANES]; 3],
            half_length: [0.0; LANES],
            size_sq: [-1.0; LANES],
            depth: [0.0; LANES],
            first: surfels.start,
            strands: 0,
            discs: 0,
            last: false,
        };
        for (l, k) in surfels.map(|k| k as usize).enumerate() {
            let strand = tree.length[k] > 0.0;
            let axis = if strand { tree.tangent[k] } else { tree.n[k] };
            for a in 0..3 {
                b.p[a][l] = tree.p[k][a];
                b.axis[a][l] = axis[a];
            }
            if strand {
                b.half_length[l] = 0.5 * tree.length[k];
                b.size_sq[l] = tree.rho[k] * tree.rho[k];
                b.depth[l] = shadow_depth(tree.area[k], tree.rho[k], tree.length[k]);
                b.strands |= 1 << l;
            } else {
                b.size_sq[l] = tree.radius[k] * tree.radius[k];
                b.discs |= 1 << l;
            }
        }
        b
    }

    /// Whether the ray `o + t d`, `t_min < t < t_max`, hits one of the
    /// block's discs, and else the lanes whose strand capsule it crosses
    /// (bit l for lane l). Surfel `skip` (octree order) is left out. The
    /// arithmetic of `ray_capsule` and of the disc test in
    /// [`Octree::transmittance`], four lanes at a time (SSE, part of x86-64):
    /// the same operations in the same order, so the same answers as
    /// [`Self::crossed_lanes`], lane by lane (tested).
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn crossed(&self, o: Vec3, d: Vec3, t_min: f32, t_max: f32, skip: u32) -> (bool, u32) {
        use std::arch::x86_64::*;
        let skip_bit = if skip.wrapping_sub(self.first) < LANES as u32 { 1u32 << (skip - self.first) } else { 0 };
        let mut strands = 0u32;
        let mut discs = 0u32;
        // SAFETY: SSE is part of x86_64; every load reads lanes j..j + 4 of
        // an array of LANES = 8, j ∈ {0, 4}.
        unsafe {
            let select = |m: __m128, a: __m128, b: __m128| _mm_or_ps(_mm_and_ps(m, a), _mm_andnot_ps(m, b));
            let (ox, oy, oz) = (_mm_set1_ps(o.x), _mm_set1_ps(o.y), _mm_set1_ps(o.z));
            let (dx, dy, dz) = (_mm_set1_ps(d.x), _mm_set1_ps(d.y), _mm_set1_ps(d.z));
            let (lo_t, hi_t) = (_mm_set1_ps(t_min), _mm_set1_ps(t_max));
            for j in [0, 4] {
                let load = |a: &[f32; LANES]| _mm_loadu_ps(a.as_ptr().add(j));
                let (px, py, pz) = (load(&self.p[0]), load(&self.p[1]), load(&self.p[2]));
                let (ax, ay, az) = (load(&self.axis[0]), load(&self.axis[1]), load(&self.axis[2]));
                let size_sq = load(&self.size_sq);
                let dot = |x: __m128, y: __m128, z: __m128, u: __m128, v: __m128, w: __m128| _mm_add_ps(_mm_add_ps(_mm_mul_ps(x, u), _mm_mul_ps(y, v)), _mm_mul_ps(z, w));
                if self.strands >> j & 0xf != 0 {
                    let h = load(&self.half_length);
                    let (wx, wy, wz) = (_mm_sub_ps(ox, px), _mm_sub_ps(oy, py), _mm_sub_ps(oz, pz));
                    let b = dot(dx, dy, dz, ax, ay, az);
                    let dd = dot(dx, dy, dz, wx, wy, wz);
                    let e = dot(ax, ay, az, wx, wy, wz);
                    let den = _mm_sub_ps(_mm_set1_ps(1.0), _mm_mul_ps(b, b));
                    let u = select(_mm_cmpgt_ps(den, _mm_set1_ps(1e-8)), _mm_div_ps(_mm_sub_ps(e, _mm_mul_ps(b, dd)), den), e);
                    let neg_h = _mm_xor_ps(h, _mm_set1_ps(-0.0));
                    let u = select(_mm_cmplt_ps(u, neg_h), neg_h, u);
                    let u = select(_mm_cmpgt_ps(u, h), h, u);
                    let (qx, qy, qz) = (_mm_add_ps(px, _mm_mul_ps(ax, u)), _mm_add_ps(py, _mm_mul_ps(ay, u)), _mm_add_ps(pz, _mm_mul_ps(az, u)));
                    let s = dot(_mm_sub_ps(qx, ox), _mm_sub_ps(qy, oy), _mm_sub_ps(qz, oz), dx, dy, dz);
                    let rx = _mm_sub_ps(_mm_add_ps(ox, _mm_mul_ps(dx, s)), qx);
                    let ry = _mm_sub_ps(_mm_add_ps(oy, _mm_mul_ps(dy, s)), qy);
                    let rz = _mm_sub_ps(_mm_add_ps(oz, _mm_mul_ps(dz, s)), qz);
                    let dist2 = dot(rx, ry, rz, rx, ry, rz);
                    let hit = _mm_and_ps(_mm_cmple_ps(dist2, size_sq), _mm_and_ps(_mm_cmpgt_ps(s, lo_t), _mm_cmplt_ps(s, hi_t)));
                    strands |= (_mm_movemask_ps(hit) as u32) << j;
                }
                if self.discs >> j & 0xf != 0 {
                    let denom = dot(dx, dy, dz, ax, ay, az);
                    let t = _mm_div_ps(dot(_mm_sub_ps(px, ox), _mm_sub_ps(py, oy), _mm_sub_ps(pz, oz), ax, ay, az), denom);
                    let hx = _mm_sub_ps(_mm_add_ps(ox, _mm_mul_ps(dx, t)), px);
                    let hy = _mm_sub_ps(_mm_add_ps(oy, _mm_mul_ps(dy, t)), py);
                    let hz = _mm_sub_ps(_mm_add_ps(oz, _mm_mul_ps(dz, t)), pz);
                    let r2 = dot(hx, hy, hz, hx, hy, hz);
                    let abs = _mm_andnot_ps(_mm_set1_ps(-0.0), denom);
                    let facing = _mm_cmpnlt_ps(abs, _mm_set1_ps(1e-12));
                    let hit = _mm_and_ps(_mm_and_ps(facing, _mm_cmple_ps(r2, size_sq)), _mm_and_ps(_mm_cmpgt_ps(t, lo_t), _mm_cmplt_ps(t, hi_t)));
                    discs |= (_mm_movemask_ps(hit) as u32) << j;
                }
            }
        }
        (discs & self.discs as u32 & !skip_bit != 0, strands & self.strands as u32 & !skip_bit)
    }

    /// [`Self::crossed_lanes`] where there is no SSE.
    #[cfg(not(target_arch = "x86_64"))]
    #[inline(always)]
    fn crossed(&self, o: Vec3, d: Vec3, t_min: f32, t_max: f32, skip: u32) -> (bool, u32) {
        self.crossed_lanes(o, d, t_min, t_max, skip)
    }

    /// [`Self::crossed`], one lane at a time: the path without SSE, and the
    /// reference for the SSE one.
    #[cfg_attr(target_arch = "x86_64", cfg(test))]
    #[inline(always)]
    fn crossed_lanes(&self, o: Vec3, d: Vec3, t_min: f32, t_max: f32, skip: u32) -> (bool, u32) {
        let skip_lane = skip.wrapping_sub(self.first);
        let (o, d) = (o.to_array(), d.to_array());
        let mut strands = 0u32;
        let mut blocked = false;
        for l in 0..LANES {
            let c = [self.p[0][l], self.p[1][l], self.p[2][l]];
            let a = [self.axis[0][l], self.axis[1][l], self.axis[2][l]];
            if l as u32 == skip_lane {
                continue;
            }
            if (self.strands >> l) & 1 != 0 {
                let h = self.half_length[l];
                let w = [o[0] - c[0], o[1] - c[1], o[2] - c[2]];
                let b = d[0] * a[0] + d[1] * a[1] + d[2] * a[2];
                let dd = d[0] * w[0] + d[1] * w[1] + d[2] * w[2];
                let e = a[0] * w[0] + a[1] * w[1] + a[2] * w[2];
                let den = 1.0 - b * b;
                let u = clamp(if den > 1e-8 { (e - b * dd) / den } else { e }, -h, h);
                let q = [c[0] + a[0] * u, c[1] + a[1] * u, c[2] + a[2] * u];
                let s = (q[0] - o[0]) * d[0] + (q[1] - o[1]) * d[1] + (q[2] - o[2]) * d[2];
                let r = [o[0] + d[0] * s - q[0], o[1] + d[1] * s - q[1], o[2] + d[2] * s - q[2]];
                let dist2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
                if dist2 <= self.size_sq[l] && s > t_min && s < t_max {
                    strands |= 1 << l;
                }
            } else if (self.discs >> l) & 1 != 0 {
                let denom = d[0] * a[0] + d[1] * a[1] + d[2] * a[2];
                let t = ((c[0] - o[0]) * a[0] + (c[1] - o[1]) * a[1] + (c[2] - o[2]) * a[2]) / denom;
                let hit = [o[0] + d[0] * t - c[0], o[1] + d[1] * t - c[1], o[2] + d[2] * t - c[2]];
                let r2 = hit[0] * hit[0] + hit[1] * hit[1] + hit[2] * hit[2];
                blocked |= !(denom.abs() < 1e-12) && t > t_min && t < t_max && r2 <= self.size_sq[l];
            }
        }
        (blocked, strands)
    }
}

/// `f32::clamp` without its check that `lo <= hi` (here `hi` ≥ 0 = −`lo`):
/// the same comparisons in the same order.
#[cfg_attr(target_arch = "x86_64", cfg(test))]
#[inline(always)]
fn clamp(x: f32, lo: f32, hi: f32) -> f32 {
    let x = if x < lo { lo } else { x };
    if x > hi { hi } else { x }
}

/// Per node, the bounds of what a ray can hit below it: each strand piece's
/// capsule (its segment's box grown by the bundle radius) and each disc
/// (its centre ± radius · √(1 − n_a²) along axis a), not the cube of the
/// surfel's extent the octree's own bounds use (a long strand piece or a
/// tilted disc fills a small part of that cube). Grown by a margin far above
/// rounding (rays start and end inside the scene), and never past the
/// octree's cube, so every point a ray hits on a surfel lies inside its
/// node's bounds: the same surfels are hit.
fn tight_bounds(tree: &Octree) -> (Vec<Vec3>, Vec<Vec3>) {
    let n = tree.nodes.len();
    let mut lo = vec![Vec3::splat(f32::INFINITY); n];
    let mut hi = vec![Vec3::splat(f32::NEG_INFINITY); n];
    // Rounding in a ray's tests grows with the distances it spans, which
    // the scene's extent bounds: the margin is 32 ε of the largest
    // coordinate of the whole tree's bounds, and 1e-4 of the surfel's size.
    let scale = tree.nodes.first().map_or(0.0, |r| r.bmin.abs().max(r.bmax.abs()).max_element());
    let rounding = 32.0 * f32::EPSILON * scale;
    // Children have larger indices than their parent.
    for ni in (0..n).rev() {
        let node = &tree.nodes[ni];
        let (mut l, mut h) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        if node.n_children == 0 {
            debug_assert!(node.start < node.end, "the octree has no empty leaf");
            for k in node.start as usize..node.end as usize {
                let p = tree.p[k];
                let cube = Vec3::splat(tree.radius[k]);
                let slack = Vec3::splat(1e-4 * tree.radius[k] + rounding);
                let extent = if tree.length[k] > 0.0 {
                    tree.tangent[k].abs() * (0.5 * tree.length[k]) + Vec3::splat(tree.rho[k])
                } else {
                    let nk = tree.n[k];
                    (Vec3::ONE - nk * nk).max(Vec3::ZERO).powf(0.5) * tree.radius[k]
                };
                let e = (extent + slack).min(cube);
                l = l.min(p - e);
                h = h.max(p + e);
            }
        } else {
            for c in node.first_child as usize..(node.first_child + node.n_children) as usize {
                l = l.min(lo[c]);
                h = h.max(hi[c]);
            }
        }
        lo[ni] = l;
        hi[ni] = h;
    }
    (lo, hi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gi::Surfels;
    use crate::rng::SplitMix64 as Rng;

    /// Clumps of strands (pieces of several lengths and widths), a tiled
    /// floor of one-sided discs, two-sided discs at random tilts, and a few
    /// surfels stacked on one point (a leaf of more than 8).
    fn scene(rng: &mut Rng) -> Surfels {
        let mut s = Surfels::default();
        for i in 0..30 {
            for j in 0..30 {
                s.push(Vec3::new(i as f32 * 0.1 - 1.5, j as f32 * 0.1 - 1.5, 0.0), Vec3::Z, 0.01, Vec3::splat(0.5), false);
            }
        }
        for _ in 0..12 {
            let root = Vec3::new(rng.next_f32() * 2.0 - 1.0, rng.next_f32() * 2.0 - 1.0, 0.2 + rng.next_f32());
            for _ in 0..20 {
                let mut p = root + rng.unit_vector() * 0.1;
                let mut dir = rng.unit_vector();
                let step = 0.01 + 0.05 * rng.next_f32();
                for _ in 0..30 {
                    dir = (dir + rng.unit_vector() * 0.3).normalize();
                    s.push_strand(p, Vec3::ZERO, dir, step, step * (0.002 + 0.02 * rng.next_f32()), Vec3::ONE, 0.0);
                    p += dir * step;
                }
            }
        }
        for _ in 0..200 {
            let p = Vec3::new(rng.next_f32() * 3.0 - 1.5, rng.next_f32() * 3.0 - 1.5, rng.next_f32() * 1.5);
            s.push(p, rng.unit_vector(), 0.002 + 0.01 * rng.next_f32(), Vec3::ONE, true);
        }
        for k in 0..20 {
            s.push(Vec3::new(0.3, 0.3, 0.6), if k % 2 == 0 { Vec3::X } else { Vec3::Y }, 0.004, Vec3::ONE, true);
        }
        // An axis-aligned strand piece and a disc facing an axis: zero
        // components of the tangent and normal.
        s.push_strand(Vec3::new(-0.2, 0.1, 0.4), Vec3::ZERO, Vec3::Z, 0.2, 0.004, Vec3::ONE, 0.0);
        s.push(Vec3::new(0.1, -0.2, 0.5), Vec3::X, 0.003, Vec3::ONE, true);
        s
    }

    #[test]
    fn transmittance_is_the_octrees_to_the_bit() {
        let mut rng = Rng::new(11);
        let s = scene(&mut rng);
        let tree = Octree::build(&s);
        let shadow = ShadowTree::new(&tree);
        let (mut stack, mut stack2) = (Vec::new(), Vec::new());
        let (mut blocked, mut partial, mut clear) = (0, 0, 0);
        for i in 0..20_000 {
            // From just off a surfel (skipped: it would be hit) or from
            // anywhere; along an axis now and then (slab tests with infinite
            // inverses).
            let k = (rng.next_u64() % tree.p.len() as u64) as u32;
            let (o, skip) = if i % 3 == 0 { (Vec3::new(rng.next_f32() * 4.0 - 2.0, rng.next_f32() * 4.0 - 2.0, rng.next_f32() * 2.0), u32::MAX) } else { (tree.p[k as usize] + rng.unit_vector() * 0.002, k) };
            let d = match i % 50 {
                0 => Vec3::Z,
                1 => -Vec3::X,
                2 => Vec3::new(0.0, 1.0, 1.0).normalize(),
                _ => rng.unit_vector(),
            };
            let t_max = if i % 4 == 0 { 0.1 + rng.next_f32() } else { f32::INFINITY };
            let t_min = if i % 7 == 0 { 0.01 } else { 0.0 };
            let want = tree.transmittance(o, d, t_min, t_max, skip, &mut stack);
            let got = shadow.transmittance(o, d, t_min, t_max, skip, &mut stack2);
            assert_eq!(got.to_bits(), want.to_bits(), "ray {i}: from {o} along {d}, skip {skip}");
            match want {
                0.0 => blocked += 1,
                1.0 => clear += 1,
                _ => partial += 1,
            }
        }
        // Both kinds of answer were checked. (A strand's capsule is its
        // bundle, which blocks its strands' projected width: opaque at the
        // bundle radius every piece has, so nothing is partly let through.)
        assert!(blocked > 1000 && clear > 1000 && partial == 0, "{blocked} blocked, {partial} partial, {clear} clear");
    }

    /// Far from the origin and across long distances (rays 50 units long
    /// past surfels of radius 0.003–0.05), aimed at surfels: the tight
    /// bounds' margin holds where rounding is largest.
    #[test]
    fn transmittance_is_the_octrees_far_out_and_far_across() {
        let mut rng = Rng::new(23);
        let near = scene(&mut rng);
        let offset = Vec3::new(300.0, -200.0, 100.0);
        let mut s = Surfels::default();
        for shift in [Vec3::ZERO, Vec3::new(50.0, 10.0, -5.0)] {
            let mut part = near.clone();
            part.p.iter_mut().for_each(|p| *p += offset + shift);
            s.extend(&part);
        }
        let tree = Octree::build(&s);
        let shadow = ShadowTree::new(&tree);
        let (mut stack, mut stack2) = (Vec::new(), Vec::new());
        let (mut hit, mut n) = (0, 0);
        let half = tree.p.len() / 2;
        for i in 0..20_000 {
            // From a surfel of one copy at one of the other, or at a point
            // just off it (grazing its capsule or rim).
            let (from, to) = if i % 2 == 0 { (0, half) } else { (half, 0) };
            let k = from + (rng.next_u64() % half as u64) as usize;
            let j = to + (rng.next_u64() % half as u64) as usize;
            let o = tree.p[k] + rng.unit_vector() * 0.002;
            let aim = tree.p[j] + rng.unit_vector() * (tree.radius[j] * rng.next_f32());
            let d = (aim - o).normalize();
            let want = tree.transmittance(o, d, 0.0, f32::INFINITY, k as u32, &mut stack);
            let got = shadow.transmittance(o, d, 0.0, f32::INFINITY, k as u32, &mut stack2);
            assert_eq!(got.to_bits(), want.to_bits(), "ray {i}: from {o} along {d}");
            hit += (want < 1.0) as u32;
            n += 1;
        }
        assert!(hit > n / 4, "{hit} of {n} rays met something");
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn four_lanes_at_a_time_are_the_lanes_one_by_one() {
        let mut rng = Rng::new(5);
        let s = scene(&mut rng);
        let tree = Octree::build(&s);
        let shadow = ShadowTree::new(&tree);
        let (mut hits, mut blocks) = (0, 0);
        for i in 0..200_000 {
            let block = &shadow.blocks[i % shadow.blocks.len()];
            // Aimed at one of the block's surfels, or random.
            let l = (rng.next_u64() % LANES as u64) as usize;
            let target = Vec3::new(block.p[0][l], block.p[1][l], block.p[2][l]);
            let o = target + rng.unit_vector() * (0.01 + rng.next_f32());
            let d = if i % 2 == 0 { (target + rng.unit_vector() * 0.01 - o).normalize() } else { rng.unit_vector() };
            let d = if i % 97 == 0 { Vec3::new(block.axis[0][l], block.axis[1][l], block.axis[2][l]) } else { d };
            let skip = if i % 5 == 0 { block.first + l as u32 } else { u32::MAX };
            let t_max = if i % 3 == 0 { rng.next_f32() } else { f32::INFINITY };
            let want = block.crossed_lanes(o, d, 0.0, t_max, skip);
            assert_eq!(block.crossed(o, d, 0.0, t_max, skip), want, "block {i}, from {o} along {d}");
            hits += want.1.count_ones();
            blocks += want.0 as u32;
        }
        assert!(hits > 10_000 && blocks > 1_000, "{hits} strand hits, {blocks} blocked");
    }

    #[test]
    fn tight_bounds_hold_every_surfel_and_fit_in_the_octrees() {
        let mut rng = Rng::new(3);
        let s = scene(&mut rng);
        let tree = Octree::build(&s);
        let (lo, hi) = tight_bounds(&tree);
        let mut smaller = 0.0f64;
        for (ni, node) in tree.nodes.iter().enumerate() {
            assert!(lo[ni].cmpge(node.bmin).all() && hi[ni].cmple(node.bmax).all(), "node {ni}");
            smaller += ((hi[ni] - lo[ni]).element_product() / (node.bmax - node.bmin).element_product()) as f64;
            for k in node.start as usize..node.end as usize {
                // The segment's ends, or the disc's rim in the two
                // directions of its plane along an axis.
                let pts: Vec<Vec3> = if tree.length[k] > 0.0 {
                    let h = 0.5 * tree.length[k] * tree.tangent[k];
                    vec![tree.p[k] - h, tree.p[k] + h]
                } else {
                    let nk = tree.n[k];
                    [Vec3::X, Vec3::Y, Vec3::Z].iter().filter_map(|&a| (a - nk * nk.dot(a)).try_normalize()).flat_map(|u| [tree.p[k] + u * tree.radius[k], tree.p[k] - u * tree.radius[k]]).collect()
                };
                for q in pts {
                    assert!(q.cmpge(lo[ni]).all() && q.cmple(hi[ni]).all(), "surfel {k} of node {ni}: {q} outside {} .. {}", lo[ni], hi[ni]);
                }
            }
        }
        // And they are tighter on the whole: a mean volume ratio below 1/2.
        assert!(smaller / (tree.nodes.len() as f64) < 0.5, "{}", smaller / tree.nodes.len() as f64);
    }
}
