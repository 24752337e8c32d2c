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

use super::octree::{ray_capsule, Octree, OPAQUE_DEPTH};
use glam::Vec3;

/// Children an octree node has at most.
const KIDS: usize = 8;

/// The bounds of one inner node's children, coordinate by coordinate. Unused
/// lanes hold an empty box (lo = +∞, hi = −∞), which no ray enters.
#[derive(Clone, Copy, Debug)]
struct ChildBounds {
    lo: [[f32; KIDS]; 3],
    hi: [[f32; KIDS]; 3],
}

/// A node as a shadow ray sees it.
#[derive(Clone, Copy, Debug)]
struct ShadowNode {
    /// Inner node: its first child (children are contiguous) and the index
    /// of its [`ChildBounds`]. Leaf: its surfels `start..end` (octree order).
    first_child: u32,
    bounds: u32,
    start: u32,
    end: u32,
    n_children: u32,
}

/// One surfel as a shadow ray sees it.
#[derive(Clone, Copy, Debug)]
struct ShadowSurfel {
    p: Vec3,
    /// Strand: its unit tangent; disc: its unit normal.
    axis: Vec3,
    /// Strand piece length (> 0), or 0 for a disc.
    length: f32,
    /// Strand: its bundle radius (the capsule's); disc: its radius squared.
    size: f32,
    /// Strand: the optical depth a ray through its capsule picks up.
    depth: f32,
}

/// What shadow rays read of an [`Octree`]; see the module documentation.
pub struct ShadowTree {
    nodes: Vec<ShadowNode>,
    bounds: Vec<ChildBounds>,
    surfels: Vec<ShadowSurfel>,
    /// The root's bounds (the only node not tested as somebody's child).
    root_lo: Vec3,
    root_hi: Vec3,
}

impl ShadowTree {
    pub fn new(tree: &Octree) -> ShadowTree {
        let mut bounds = Vec::new();
        let nodes = tree
            .nodes
            .iter()
            .map(|node| {
                let n = node.n_children as usize;
                let mut b = u32::MAX;
                if n > 0 {
                    assert!(n <= KIDS, "an octree node has at most 8 children");
                    let mut cb = ChildBounds { lo: [[f32::INFINITY; KIDS]; 3], hi: [[f32::NEG_INFINITY; KIDS]; 3] };
                    for (l, child) in tree.nodes[node.first_child as usize..][..n].iter().enumerate() {
                        for a in 0..3 {
                            cb.lo[a][l] = child.bmin[a];
                            cb.hi[a][l] = child.bmax[a];
                        }
                    }
                    b = bounds.len() as u32;
                    bounds.push(cb);
                }
                ShadowNode { first_child: node.first_child, bounds: b, start: node.start, end: node.end, n_children: node.n_children }
            })
            .collect();
        let surfels = (0..tree.p.len())
            .map(|k| {
                if tree.length[k] > 0.0 {
                    ShadowSurfel {
                        p: tree.p[k],
                        axis: tree.tangent[k],
                        length: tree.length[k],
                        size: tree.rho[k],
                        depth: tree.area[k] / (2.0 * tree.rho[k] * tree.length[k]),
                    }
                } else {
                    ShadowSurfel { p: tree.p[k], axis: tree.n[k], length: 0.0, size: tree.radius[k] * tree.radius[k], depth: 0.0 }
                }
            })
            .collect();
        let (root_lo, root_hi) = tree.nodes.first().map_or((Vec3::ZERO, Vec3::ZERO), |r| (r.bmin, r.bmax));
        ShadowTree { nodes, bounds, surfels, root_lo, root_hi }
    }

    /// Transmittance along the ray `o + t d` (unit `d`), `t_min < t < t_max`,
    /// skipping surfel `skip` (octree order): 0 when a disc is hit (discs
    /// block from both sides), else the product of `exp(−τ)` over the strand
    /// bundles it crosses (0 once τ passes [`OPAQUE_DEPTH`]). A strand piece
    /// is a capsule of its bundle radius. `stack` is scratch space.
    pub fn transmittance(&self, o: Vec3, d: Vec3, t_min: f32, t_max: f32, skip: u32, stack: &mut Vec<u32>) -> f32 {
        if self.nodes.is_empty() {
            return 1.0;
        }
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
        stack.push(0);
        while let Some(ni) = stack.pop() {
            let node = &self.nodes[ni as usize];
            if node.n_children == 0 {
                for (k, s) in (node.start..node.end).zip(&self.surfels[node.start as usize..node.end as usize]) {
                    if k == skip {
                        continue;
                    }
                    if s.length > 0.0 {
                        if let Some(t) = ray_capsule(o, d, s.p, s.axis, 0.5 * s.length, s.size) {
                            if t > t_min && t < t_max {
                                tau += s.depth;
                                if tau > OPAQUE_DEPTH {
                                    return 0.0;
                                }
                            }
                        }
                        continue;
                    }
                    let denom = d.dot(s.axis);
                    if denom.abs() < 1e-12 {
                        continue;
                    }
                    let t = (s.p - o).dot(s.axis) / denom;
                    if t <= t_min || t >= t_max {
                        continue;
                    }
                    let hit = o + d * t;
                    if (hit - s.p).length_squared() <= s.size {
                        return 0.0;
                    }
                }
            } else {
                let hits = self.children_entered(&self.bounds[node.bounds as usize], o, inv, t_min, t_max);
                for l in 0..node.n_children {
                    if hits & (1 << l) != 0 {
                        stack.push(node.first_child + l);
                    }
                }
            }
        }
        (-tau).exp()
    }

    /// Bit l set when the ray enters child l's box: the slab test of
    /// [`Octree::transmittance`], lane by lane (the same operations, so the
    /// same answers, NaN and signed zeros included).
    #[inline]
    fn children_entered(&self, b: &ChildBounds, o: Vec3, inv: Vec3, t_min: f32, t_max: f32) -> u32 {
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
