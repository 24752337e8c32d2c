//! A bounding volume hierarchy over the triangles of one or more [`TriMesh`]es:
//! closest points, inside tests and rays.
//!
//! Each mesh gets its own tree (binned SAH, built deterministically, meshes in
//! parallel); a query visits the meshes in order and prunes whole meshes by
//! their bounds. Keeping the trees apart lets [`TriangleBvh::is_inside`] ask
//! every closed mesh separately: a hair point inside the body is inside even
//! when a shirt (an open mesh) is nearer.
//!
//! ## Inside test
//! A mesh is *closed* when, after welding vertices at bit-identical positions,
//! every edge is shared by exactly two triangles that use it in opposite
//! directions (a closed, consistently oriented 2-manifold). Only closed meshes
//! have an inside; an open mesh (a ground plane, a shirt) never contains a point.
//!
//! For a closed mesh the test is the sign of `(p - q) · n`, where `q` is the
//! closest point on the mesh and `n` the *angle-weighted pseudo-normal* of the
//! feature `q` lies on (Bærentzen and Aanæs 2005, "Signed distance computation
//! using the angle weighted pseudonormal"): the face normal inside a face, the
//! sum of the two face normals on an edge, the sum of incident face normals
//! weighted by their angle at the vertex on a vertex. With exact closest points
//! the sign is correct everywhere, including near edges and vertices where
//! the face normal of whichever triangle was found first can lie. A mesh
//! whose signed volume is negative (wound inside out, e.g. authored
//! `leftHanded`) has its test flipped, so orientation does not matter.
//!
//! Points within rounding distance of the surface can be classed either way;
//! callers that care (the fade stage) treat them as distance 0 anyway.

// `!(a < b)` is used on purpose where a NaN must take the "no" branch.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use glam::Vec3;
use rayon::prelude::*;

use crate::types::TriMesh;

/// Most triangles in a leaf.
const MAX_LEAF: usize = 4;
/// SAH bins per axis.
const N_BINS: usize = 16;
/// Deepest a tree gets (a deeper subtree becomes one leaf); bounds the
/// traversal stacks. Binned SAH on real meshes stays far shallower.
const MAX_DEPTH: usize = 64;

/// The closest point of the collision surfaces to a query point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClosestHit {
    /// Euclidean distance from the query point to `point`, scene units.
    pub distance: f32,
    /// The closest point, on triangle `triangle` of mesh `mesh`.
    pub point: Vec3,
    /// Index of the mesh in the slice given to [`TriangleBvh::build`] (or
    /// [`TriangleBvh::colliders`]).
    pub mesh: usize,
    /// Index into that mesh's `triangles`.
    pub triangle: usize,
}

/// A ray's first hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayHit {
    /// Ray parameter: the hit is at `origin + t * dir` (units of `dir`).
    pub t: f32,
    pub mesh: usize,
    pub triangle: usize,
    /// Weights of the triangle's three vertices at the hit, summing to 1.
    pub barycentrics: Vec3,
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct Aabb {
    min: Vec3,
    max: Vec3,
}

impl Aabb {
    const EMPTY: Self = Self { min: Vec3::splat(f32::INFINITY), max: Vec3::splat(f32::NEG_INFINITY) };

    fn grow(&mut self, p: Vec3) {
        self.min = self.min.min(p);
        self.max = self.max.max(p);
    }

    fn union(self, o: Self) -> Self {
        Self { min: self.min.min(o.min), max: self.max.max(o.max) }
    }

    fn half_area(&self) -> f32 {
        let d = (self.max - self.min).max(Vec3::ZERO);
        d.x * d.y + d.y * d.z + d.z * d.x
    }

    fn distance_sq(&self, p: Vec3) -> f32 {
        let d = (self.min - p).max(p - self.max).max(Vec3::ZERO);
        d.length_squared()
    }

    fn contains(&self, p: Vec3) -> bool {
        p.cmpge(self.min).all() && p.cmple(self.max).all()
    }

    /// Entry parameter of the ray into the box if it enters before `t_max`.
    fn ray_entry(&self, origin: Vec3, inv_dir: Vec3, t_max: f32) -> Option<f32> {
        let t0 = (self.min - origin) * inv_dir;
        let t1 = (self.max - origin) * inv_dir;
        // min/max ignore the NaN of 0 * inf (ray in a slab's plane).
        let t_near = t0.min(t1).max_element().max(0.0);
        let t_far = t0.max(t1).min_element().min(t_max);
        (t_near <= t_far).then_some(t_near)
    }
}

/// Inner node: `count == 0`, children at `index + 1` and `first`.
/// Leaf: triangles `first..first + count` of the tree's order.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Node {
    bounds: Aabb,
    first: u32,
    count: u32,
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct Tri {
    a: Vec3,
    b: Vec3,
    c: Vec3,
}

/// Where on a triangle a closest point lies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Feature {
    /// Vertex 0, 1 or 2.
    Vertex(u8),
    /// Edge 0 (v0 v1), 1 (v1 v2) or 2 (v2 v0).
    Edge(u8),
    Face,
}

/// Pseudo-normals of a closed mesh, in tree order.
#[derive(Clone, Debug, PartialEq)]
struct PseudoNormals {
    face: Vec<Vec3>,
    edge: Vec<[Vec3; 3]>,
    vertex: Vec<[Vec3; 3]>,
    /// The mesh is wound inside out (negative signed volume).
    flip: bool,
}

#[derive(Clone, Debug, PartialEq)]
struct MeshTree {
    mesh: usize,
    bounds: Aabb,
    nodes: Vec<Node>,
    tris: Vec<Tri>,
    /// Triangle index in the input mesh, in tree order.
    tri_ids: Vec<u32>,
    closed: Option<PseudoNormals>,
}

/// A triangle BVH over collision meshes. See the module doc.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriangleBvh {
    trees: Vec<MeshTree>,
}

impl TriangleBvh {
    /// Builds over every triangle of `meshes`; hits name meshes by their
    /// position in `meshes`. Triangles with a non-finite vertex are left out.
    pub fn build(meshes: &[&TriMesh]) -> Self {
        Self::build_indexed(meshes.iter().copied().enumerate().collect())
    }

    /// Builds over the meshes with `collide` set; hits name meshes by their
    /// position in `meshes` (all of them, not only the colliders).
    pub fn colliders(meshes: &[TriMesh]) -> Self {
        Self::build_indexed(meshes.iter().enumerate().filter(|(_, m)| m.collide).collect())
    }

    fn build_indexed(meshes: Vec<(usize, &TriMesh)>) -> Self {
        let trees: Vec<MeshTree> = meshes
            .into_par_iter()
            .filter_map(|(i, m)| MeshTree::build(i, m))
            .collect();
        Self { trees }
    }

    /// No triangles at all.
    pub fn is_empty(&self) -> bool {
        self.trees.is_empty()
    }

    pub fn n_triangles(&self) -> usize {
        self.trees.iter().map(|t| t.tris.len()).sum()
    }

    /// Whether any mesh is closed, so that [`is_inside`](Self::is_inside) can
    /// be true anywhere.
    pub fn any_closed(&self) -> bool {
        self.trees.iter().any(|t| t.closed.is_some())
    }

    /// Whether mesh `mesh` (caller's index) is closed and so has an inside;
    /// `false` also for a mesh not in the BVH.
    pub fn is_closed(&self, mesh: usize) -> bool {
        self.trees.iter().any(|t| t.mesh == mesh && t.closed.is_some())
    }

    /// The closest point on any triangle; `None` only when the BVH is empty.
    ///
    /// Exact point–triangle distance (Ericson, *Real-Time Collision
    /// Detection*, 5.1.5). Among triangles at the same distance, the first in
    /// mesh order then tree order wins, so the answer is deterministic.
    pub fn closest_point(&self, p: Vec3) -> Option<ClosestHit> {
        self.closest_point_within(p, f32::INFINITY)
    }

    /// As [`closest_point`](Self::closest_point), but `None` when nothing is
    /// within `max_distance` (a bound that lets the search prune early).
    pub fn closest_point_within(&self, p: Vec3, max_distance: f32) -> Option<ClosestHit> {
        let mut best_sq = max_distance * max_distance;
        let mut best = None;
        for tree in &self.trees {
            if let Some((d_sq, hit, _)) = tree.closest(p, best_sq) {
                best_sq = d_sq;
                best = Some(hit);
            }
        }
        best
    }

    /// Whether `p` is inside any closed mesh (see the module doc). Open meshes
    /// contain nothing.
    pub fn is_inside(&self, p: Vec3) -> bool {
        self.trees.iter().any(|t| t.contains(p, None))
    }

    /// The closest point and whether `p` is inside a closed mesh, sharing the
    /// closest-point search between the two.
    pub fn closest_point_and_inside(&self, p: Vec3) -> (Option<ClosestHit>, bool) {
        let mut best_sq = f32::INFINITY;
        let mut best: Option<(usize, ClosestHit, Feature, usize)> = None;
        for (k, tree) in self.trees.iter().enumerate() {
            if let Some((d_sq, hit, (feature, slot))) = tree.closest(p, best_sq) {
                best_sq = d_sq;
                best = Some((k, hit, feature, slot));
            }
        }
        let inside = self.trees.iter().enumerate().any(|(k, tree)| match best {
            Some((kb, hit, feature, slot)) if kb == k => {
                tree.contains(p, Some((hit.point, feature, slot)))
            }
            _ => tree.contains(p, None),
        });
        (best.map(|b| b.1), inside)
    }

    /// Per mesh of the BVH (in its order), the distance from `p` to that
    /// mesh's closest point and whether `p` is inside that mesh (always
    /// `false` for an open mesh), into `out` (cleared first).
    ///
    /// Each mesh is searched on its own, without the bound a nearer mesh
    /// gives: the distances are lower bounds for every point near `p` (a
    /// point `r` from `p` is at least `distance - r` from that mesh), which
    /// is what the fade's coherent queries need.
    pub fn per_mesh_distance_and_inside(&self, p: Vec3, out: &mut Vec<(f32, bool)>) {
        out.clear();
        out.extend(self.trees.iter().map(|tree| match tree.closest(p, f32::INFINITY) {
            Some((_, hit, (feature, slot))) => (hit.distance, tree.contains(p, Some((hit.point, feature, slot)))),
            None => (f32::INFINITY, false),
        }));
    }

    /// The first hit of the ray `origin + t * dir` with `0 < t <= t_max`,
    /// either side of a triangle (Möller–Trumbore). `dir` need not be unit.
    pub fn intersect_ray(&self, origin: Vec3, dir: Vec3, t_max: f32) -> Option<RayHit> {
        let mut t_best = t_max;
        let mut best = None;
        for tree in &self.trees {
            if let Some(hit) = tree.ray(origin, dir, t_best, false) {
                t_best = hit.t;
                best = Some(hit);
            }
        }
        best
    }

    /// Whether anything is hit with `0 < t <= t_max` (a shadow ray); stops at
    /// the first hit found.
    pub fn occluded(&self, origin: Vec3, dir: Vec3, t_max: f32) -> bool {
        self.trees.iter().any(|t| t.ray(origin, dir, t_max, true).is_some())
    }
}

impl MeshTree {
    fn build(mesh: usize, m: &TriMesh) -> Option<Self> {
        let all: Vec<(u32, Tri)> = m
            .triangles
            .iter()
            .enumerate()
            .filter_map(|(i, &[a, b, c])| {
                let get = |v: u32| m.positions.get(v as usize).copied();
                let tri = Tri { a: get(a)?, b: get(b)?, c: get(c)? };
                (tri.a.is_finite() && tri.b.is_finite() && tri.c.is_finite()).then_some((i as u32, tri))
            })
            .collect();
        if all.is_empty() {
            return None;
        }
        let tri_bounds: Vec<Aabb> = all
            .par_iter()
            .map(|(_, t)| {
                let mut b = Aabb::EMPTY;
                b.grow(t.a);
                b.grow(t.b);
                b.grow(t.c);
                b
            })
            .collect();
        let centroids: Vec<Vec3> = tri_bounds.iter().map(|b| (b.min + b.max) * 0.5).collect();
        let mut order: Vec<u32> = (0..all.len() as u32).collect();
        let nodes = build_tree(&mut order, 0, &tri_bounds, &centroids, 0);
        let tris: Vec<Tri> = order.iter().map(|&k| all[k as usize].1).collect();
        let tri_ids: Vec<u32> = order.iter().map(|&k| all[k as usize].0).collect();
        let closed = pseudo_normals(m, &tri_ids);
        Some(Self { mesh, bounds: nodes[0].bounds, nodes, tris, tri_ids, closed })
    }

    /// Closest point strictly nearer than `sqrt(bound_sq)`: squared distance,
    /// hit, and the feature and tree slot of the triangle.
    fn closest(&self, p: Vec3, bound_sq: f32) -> Option<(f32, ClosestHit, (Feature, usize))> {
        if !(self.bounds.distance_sq(p) < bound_sq) {
            return None;
        }
        let mut best_sq = bound_sq;
        let mut best: Option<(Vec3, Feature, usize)> = None;
        let mut stack = [(0u32, 0f32); MAX_DEPTH * 2];
        let mut top = 1usize;
        while top > 0 {
            top -= 1;
            let (i, d_sq) = stack[top];
            if !(d_sq < best_sq) {
                continue;
            }
            let node = self.nodes[i as usize];
            if node.count > 0 {
                for slot in node.first as usize..(node.first + node.count) as usize {
                    let t = &self.tris[slot];
                    let (q, feature) = closest_on_triangle(p, t.a, t.b, t.c);
                    let d = (q - p).length_squared();
                    if d < best_sq {
                        best_sq = d;
                        best = Some((q, feature, slot));
                    }
                }
            } else {
                let (l, r) = (i + 1, node.first);
                let dl = self.nodes[l as usize].bounds.distance_sq(p);
                let dr = self.nodes[r as usize].bounds.distance_sq(p);
                // Push the farther first so the nearer is searched first.
                let (near, far) = if dl <= dr { ((l, dl), (r, dr)) } else { ((r, dr), (l, dl)) };
                if far.1 < best_sq {
                    stack[top] = far;
                    top += 1;
                }
                if near.1 < best_sq {
                    stack[top] = near;
                    top += 1;
                }
            }
        }
        best.map(|(q, feature, slot)| {
            (
                best_sq,
                ClosestHit {
                    distance: best_sq.sqrt(),
                    point: q,
                    mesh: self.mesh,
                    triangle: self.tri_ids[slot] as usize,
                },
                (feature, slot),
            )
        })
    }

    /// Whether `p` is inside this (closed) mesh, given its closest point on
    /// this mesh if already known.
    fn contains(&self, p: Vec3, known: Option<(Vec3, Feature, usize)>) -> bool {
        let Some(pn) = &self.closed else { return false };
        if !self.bounds.contains(p) {
            return false;
        }
        let Some((q, feature, slot)) =
            known.or_else(|| self.closest(p, f32::INFINITY).map(|(_, h, (f, s))| (h.point, f, s)))
        else {
            return false;
        };
        let n = match feature {
            Feature::Face => pn.face[slot],
            Feature::Edge(e) => pn.edge[slot][e as usize],
            Feature::Vertex(v) => pn.vertex[slot][v as usize],
        };
        let s = (p - q).dot(n);
        if pn.flip {
            s > 0.0
        } else {
            s < 0.0
        }
    }

    fn ray(&self, origin: Vec3, dir: Vec3, t_max: f32, any: bool) -> Option<RayHit> {
        let inv_dir = dir.recip();
        self.bounds.ray_entry(origin, inv_dir, t_max)?;
        let mut t_best = t_max;
        let mut best: Option<(f32, f32, f32, usize)> = None;
        let mut stack = [(0u32, 0f32); MAX_DEPTH * 2];
        let mut top = 1usize;
        while top > 0 {
            top -= 1;
            let (i, t_entry) = stack[top];
            if t_entry > t_best {
                continue;
            }
            let node = self.nodes[i as usize];
            if node.count > 0 {
                for slot in node.first as usize..(node.first + node.count) as usize {
                    let t = &self.tris[slot];
                    if let Some((th, u, v)) = ray_triangle(origin, dir, t.a, t.b, t.c) {
                        if th <= t_best {
                            t_best = th;
                            best = Some((th, u, v, slot));
                            if any {
                                break;
                            }
                        }
                    }
                }
                if any && best.is_some() {
                    break;
                }
            } else {
                let (l, r) = (i + 1, node.first);
                let el = self.nodes[l as usize].bounds.ray_entry(origin, inv_dir, t_best);
                let er = self.nodes[r as usize].bounds.ray_entry(origin, inv_dir, t_best);
                match (el, er) {
                    (Some(tl), Some(tr)) => {
                        let (near, far) = if tl <= tr { ((l, tl), (r, tr)) } else { ((r, tr), (l, tl)) };
                        stack[top] = far;
                        stack[top + 1] = near;
                        top += 2;
                    }
                    (Some(tl), None) => {
                        stack[top] = (l, tl);
                        top += 1;
                    }
                    (None, Some(tr)) => {
                        stack[top] = (r, tr);
                        top += 1;
                    }
                    (None, None) => {}
                }
            }
        }
        best.map(|(t, u, v, slot)| RayHit {
            t,
            mesh: self.mesh,
            triangle: self.tri_ids[slot] as usize,
            barycentrics: Vec3::new(1.0 - u - v, u, v),
        })
    }
}

/// Subtrees with more triangles than this are built with `rayon::join`.
const PARALLEL_BUILD_MIN: usize = 4096;

/// Builds the tree over `order` (whose first entry is at `offset` in the full
/// order), nodes in depth-first order with the root first. Large subtrees are
/// built in parallel into their own vectors and spliced; the result is the
/// same node for node as a sequential build.
fn build_tree(
    order: &mut [u32],
    offset: usize,
    tri_bounds: &[Aabb],
    centroids: &[Vec3],
    depth: usize,
) -> Vec<Node> {
    if order.len() <= PARALLEL_BUILD_MIN || depth + 1 >= MAX_DEPTH {
        let mut nodes = Vec::with_capacity(2 * order.len() / MAX_LEAF + 1);
        build_node(&mut nodes, order, offset, tri_bounds, centroids, depth);
        return nodes;
    }
    let bounds = order.iter().fold(Aabb::EMPTY, |b, &k| b.union(tri_bounds[k as usize]));
    let split = sah_split(order, tri_bounds, centroids).unwrap_or(order.len() / 2);
    let (left, right) = order.split_at_mut(split);
    let (l, r) = rayon::join(
        || build_tree(left, offset, tri_bounds, centroids, depth + 1),
        || build_tree(right, offset + split, tri_bounds, centroids, depth + 1),
    );
    let mut nodes = Vec::with_capacity(1 + l.len() + r.len());
    nodes.push(Node { bounds, first: (1 + l.len()) as u32, count: 0 });
    let shift = |nodes: &mut Vec<Node>, sub: Vec<Node>, by: u32| {
        nodes.extend(sub.into_iter().map(|mut n| {
            if n.count == 0 {
                n.first += by;
            }
            n
        }));
    };
    let l_len = l.len() as u32;
    shift(&mut nodes, l, 1);
    shift(&mut nodes, r, 1 + l_len);
    nodes
}

/// Builds the subtree over `order` into `nodes` and returns its node index.
fn build_node(
    nodes: &mut Vec<Node>,
    order: &mut [u32],
    offset: usize,
    tri_bounds: &[Aabb],
    centroids: &[Vec3],
    depth: usize,
) -> usize {
    let bounds = order.iter().fold(Aabb::EMPTY, |b, &k| b.union(tri_bounds[k as usize]));
    let index = nodes.len();
    nodes.push(Node { bounds, first: offset as u32, count: order.len() as u32 });
    if order.len() <= MAX_LEAF || depth + 1 >= MAX_DEPTH {
        return index;
    }
    // All centroids at one place: halve by position in the order, which is
    // deterministic.
    let split = sah_split(order, tri_bounds, centroids).unwrap_or(order.len() / 2);
    let (left, right) = order.split_at_mut(split);
    build_node(nodes, left, offset, tri_bounds, centroids, depth + 1);
    let r = build_node(nodes, right, offset + split, tri_bounds, centroids, depth + 1);
    nodes[index].first = r as u32;
    nodes[index].count = 0;
    index
}

/// Partitions `order` by the best binned-SAH plane; returns the size of the
/// left part, or `None` when the centroids cannot be told apart.
fn sah_split(order: &mut [u32], tri_bounds: &[Aabb], centroids: &[Vec3]) -> Option<usize> {
    let mut cb = Aabb::EMPTY;
    for &k in order.iter() {
        cb.grow(centroids[k as usize]);
    }
    let extent = cb.max - cb.min;
    let bin_of = |c: f32, axis: usize| -> usize {
        let x = (c - cb.min[axis]) / extent[axis] * N_BINS as f32;
        (x as usize).min(N_BINS - 1)
    };
    let mut best: Option<(f32, usize, usize)> = None; // cost, axis, bins on the left
    for axis in 0..3 {
        if !(extent[axis] > 0.0) {
            continue;
        }
        let mut bins = [(Aabb::EMPTY, 0usize); N_BINS];
        for &k in order.iter() {
            let b = &mut bins[bin_of(centroids[k as usize][axis], axis)];
            b.0 = b.0.union(tri_bounds[k as usize]);
            b.1 += 1;
        }
        // Sweep from the right, then from the left.
        let mut right_cost = [0f32; N_BINS];
        let (mut acc, mut n) = (Aabb::EMPTY, 0usize);
        for i in (1..N_BINS).rev() {
            acc = acc.union(bins[i].0);
            n += bins[i].1;
            right_cost[i] = if n == 0 { 0.0 } else { acc.half_area() * n as f32 };
        }
        let (mut acc, mut n) = (Aabb::EMPTY, 0usize);
        for i in 0..N_BINS - 1 {
            acc = acc.union(bins[i].0);
            n += bins[i].1;
            if n == 0 || n == order.len() {
                continue;
            }
            let cost = acc.half_area() * n as f32 + right_cost[i + 1];
            if best.is_none_or(|b| cost < b.0) {
                best = Some((cost, axis, i + 1));
            }
        }
    }
    let (_, axis, n_left_bins) = best?;
    // Stable partition keeps the build independent of anything but the input.
    let (mut left, mut right): (Vec<u32>, Vec<u32>) =
        order.iter().partition(|&&k| bin_of(centroids[k as usize][axis], axis) < n_left_bins);
    let split = left.len();
    left.append(&mut right);
    order.copy_from_slice(&left);
    Some(split)
}

/// Closest point to `p` on triangle (a, b, c), and the feature it lies on
/// (Ericson, *Real-Time Collision Detection*, 5.1.5). Degenerate triangles
/// fall into the vertex or edge regions.
fn closest_on_triangle(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> (Vec3, Feature) {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(ap);
    let d2 = ac.dot(ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return (a, Feature::Vertex(0));
    }
    let bp = p - b;
    let d3 = ab.dot(bp);
    let d4 = ac.dot(bp);
    if d3 >= 0.0 && d4 <= d3 {
        return (b, Feature::Vertex(1));
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (a + v * ab, Feature::Edge(0));
    }
    let cp = p - c;
    let d5 = ab.dot(cp);
    let d6 = ac.dot(cp);
    if d6 >= 0.0 && d5 <= d6 {
        return (c, Feature::Vertex(2));
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (a + w * ac, Feature::Edge(2));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (b + w * (c - b), Feature::Edge(1));
    }
    // Inside the face: project onto the plane. This is more accurate than
    // rebuilding the point from barycentrics (Ericson's `a + ab v + ac w`),
    // and exact for a point lying on an axis-aligned plane.
    let n = ab.cross(ac);
    let q = p - n * (ap.dot(n) / n.length_squared());
    if q.is_finite() {
        (q, Feature::Face)
    } else {
        let denom = 1.0 / (va + vb + vc);
        (a + ab * (vb * denom) + ac * (vc * denom), Feature::Face)
    }
}

/// Möller–Trumbore, both sides: `(t, u, v)` with the hit at
/// `(1 - u - v) a + u b + v c`, for `t > 0`.
fn ray_triangle(origin: Vec3, dir: Vec3, a: Vec3, b: Vec3, c: Vec3) -> Option<(f32, f32, f32)> {
    let e1 = b - a;
    let e2 = c - a;
    let pv = dir.cross(e2);
    let det = e1.dot(pv);
    if det == 0.0 || !det.is_finite() {
        return None;
    }
    let inv = 1.0 / det;
    let tv = origin - a;
    let u = tv.dot(pv) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let qv = tv.cross(e1);
    let v = dir.dot(qv) * inv;
    if !(v >= 0.0 && u + v <= 1.0) {
        return None;
    }
    let t = e2.dot(qv) * inv;
    (t > 0.0).then_some((t, u, v))
}

/// Pseudo-normals in tree order if the mesh is closed (see the module doc).
fn pseudo_normals(m: &TriMesh, tri_ids: &[u32]) -> Option<PseudoNormals> {
    // Weld vertices at bit-identical positions, so split vertices (hard
    // edges, UV seams baked into points) do not open the mesh. Sorting, not
    // hashing: parallel, and the same ids on any thread count.
    let mut keyed: Vec<([u32; 3], u32)> = m
        .positions
        .par_iter()
        .enumerate()
        // + 0.0 turns -0.0 into 0.0, which compare equal but differ in bits.
        .map(|(i, p)| ((*p + Vec3::ZERO).to_array().map(f32::to_bits), i as u32))
        .collect();
    keyed.par_sort_unstable();
    let mut weld = vec![0u32; m.positions.len()];
    let mut n_welded = 0u32;
    for (k, &(key, i)) in keyed.iter().enumerate() {
        if k > 0 && keyed[k - 1].0 != key {
            n_welded += 1;
        }
        weld[i as usize] = n_welded;
    }
    let n_welded = n_welded as usize + 1;
    let tris: Vec<[u32; 3]> = tri_ids
        .iter()
        .map(|&t| m.triangles[t as usize].map(|v| weld[v as usize]))
        .collect();

    // Directed edges (from << 32 | to, slot): each once, and its reverse once.
    let edge_key = |from: u32, to: u32| (from as u64) << 32 | to as u64;
    let mut edges: Vec<(u64, u32)> = tris
        .par_iter()
        .enumerate()
        .flat_map_iter(|(slot, t)| {
            (0..3).map(move |e| (edge_key(t[e], t[(e + 1) % 3]), slot as u32))
        })
        .collect();
    edges.par_sort_unstable();
    if edges.windows(2).any(|w| w[0].0 == w[1].0) {
        return None;
    }
    let find = |key: u64| edges.binary_search_by_key(&key, |e| e.0).ok().map(|k| edges[k].1 as usize);
    let mut other_face = vec![[0usize; 3]; tris.len()];
    for (slot, t) in tris.iter().enumerate() {
        for e in 0..3 {
            other_face[slot][e] = find(edge_key(t[(e + 1) % 3], t[e]))?;
        }
    }

    let pos = |slot: usize| {
        let [a, b, c] = m.triangles[tri_ids[slot] as usize];
        [m.positions[a as usize], m.positions[b as usize], m.positions[c as usize]]
    };
    let face: Vec<Vec3> = (0..tris.len())
        .map(|s| {
            let [a, b, c] = pos(s);
            (b - a).cross(c - a).normalize_or_zero()
        })
        .collect();
    let mut vertex_sum = vec![Vec3::ZERO; n_welded];
    let mut signed_volume = 0.0f64;
    let origin = m.positions[m.triangles[tri_ids[0] as usize][0] as usize];
    for (s, t) in tris.iter().enumerate() {
        let p = pos(s);
        for k in 0..3 {
            let e0 = p[(k + 1) % 3] - p[k];
            let e1 = p[(k + 2) % 3] - p[k];
            let angle = e0.angle_between(e1);
            if angle.is_finite() {
                vertex_sum[t[k] as usize] += angle * face[s];
            }
        }
        let (a, b, c) = (p[0] - origin, p[1] - origin, p[2] - origin);
        signed_volume += a.dot(b.cross(c)) as f64;
    }
    let edge: Vec<[Vec3; 3]> = other_face
        .iter()
        .enumerate()
        .map(|(s, others)| others.map(|o| face[s] + face[o]))
        .collect();
    let vertex: Vec<[Vec3; 3]> = tris.iter().map(|t| t.map(|v| vertex_sum[v as usize])).collect();
    Some(PseudoNormals { face, edge, vertex, flip: signed_volume < 0.0 })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small seeded generator (SplitMix64) for test inputs.
    pub(crate) struct Rng(pub u64);

    impl Rng {
        pub fn next_u64(&mut self) -> u64 {
            let z = crate::rng::splitmix64(self.0);
            self.0 = self.0.wrapping_add(crate::rng::GOLDEN_GAMMA);
            z
        }
        /// Uniform in [lo, hi).
        pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
            lo + (hi - lo) * crate::rng::unit_f32(self.next_u64())
        }
        pub fn vec3(&mut self, lo: f32, hi: f32) -> Vec3 {
            Vec3::new(self.range(lo, hi), self.range(lo, hi), self.range(lo, hi))
        }
    }

    fn tri_mesh(name: &str, positions: Vec<Vec3>, triangles: Vec<[u32; 3]>) -> TriMesh {
        let n = positions.len();
        TriMesh {
            name: name.into(),
            positions,
            triangles,
            vertex_normals: vec![Vec3::ZERO; n],
            vertex_albedo: vec![Vec3::splat(0.18); n],
            collide: true,
        }
    }

    /// A closed torus about the z axis, outward facing.
    pub(crate) fn torus(major: f32, minor: f32, n_u: u32, n_v: u32, center: Vec3) -> TriMesh {
        let mut positions = Vec::new();
        for i in 0..n_u {
            let a = i as f32 / n_u as f32 * std::f32::consts::TAU;
            for j in 0..n_v {
                let b = j as f32 / n_v as f32 * std::f32::consts::TAU;
                let r = major + minor * b.cos();
                positions.push(center + Vec3::new(r * a.cos(), r * a.sin(), minor * b.sin()));
            }
        }
        let id = |i: u32, j: u32| (i % n_u) * n_v + (j % n_v);
        let mut triangles = Vec::new();
        for i in 0..n_u {
            for j in 0..n_v {
                let (p00, p10, p11, p01) = (id(i, j), id(i + 1, j), id(i + 1, j + 1), id(i, j + 1));
                triangles.push([p00, p10, p11]);
                triangles.push([p00, p11, p01]);
            }
        }
        tri_mesh("/torus", positions, triangles)
    }

    /// A closed axis-aligned box, outward facing.
    pub(crate) fn cube(min: Vec3, max: Vec3) -> TriMesh {
        let positions = (0..8)
            .map(|i| {
                Vec3::new(
                    if i & 1 == 0 { min.x } else { max.x },
                    if i & 2 == 0 { min.y } else { max.y },
                    if i & 4 == 0 { min.z } else { max.z },
                )
            })
            .collect();
        let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let triangles = quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        tri_mesh("/box", positions, triangles)
    }

    fn soup(rng: &mut Rng, n: usize) -> TriMesh {
        let mut positions = Vec::new();
        let mut triangles = Vec::new();
        for k in 0..n {
            let c = rng.vec3(-5.0, 5.0);
            for _ in 0..3 {
                positions.push(c + rng.vec3(-0.7, 0.7));
            }
            let b = 3 * k as u32;
            triangles.push([b, b + 1, b + 2]);
        }
        tri_mesh("/soup", positions, triangles)
    }

    fn all_tris(meshes: &[&TriMesh]) -> Vec<(usize, usize, [Vec3; 3])> {
        let mut v = Vec::new();
        for (i, m) in meshes.iter().enumerate() {
            for (t, tri) in m.triangles.iter().enumerate() {
                v.push((i, t, tri.map(|k| m.positions[k as usize])));
            }
        }
        v
    }

    /// Generalised winding number by summing solid angles (Van Oosterom and
    /// Strackee), brute force.
    fn winding_number(m: &TriMesh, p: Vec3) -> f32 {
        let mut total = 0.0f64;
        for &[a, b, c] in &m.triangles {
            let a = (m.positions[a as usize] - p).as_dvec3();
            let b = (m.positions[b as usize] - p).as_dvec3();
            let c = (m.positions[c as usize] - p).as_dvec3();
            let (la, lb, lc) = (a.length(), b.length(), c.length());
            let num = a.dot(b.cross(c));
            let den = la * lb * lc + a.dot(b) * lc + b.dot(c) * la + c.dot(a) * lb;
            total += 2.0 * num.atan2(den);
        }
        (total / (4.0 * std::f64::consts::PI)) as f32
    }

    #[test]
    fn closest_point_matches_brute_force() {
        let mut rng = Rng(1);
        let a = soup(&mut rng, 300);
        let b = torus(3.0, 1.0, 24, 12, Vec3::new(1.0, -2.0, 0.5));
        let meshes = [&a, &b];
        let bvh = TriangleBvh::build(&meshes);
        assert_eq!(bvh.n_triangles(), 300 + 24 * 12 * 2);
        let tris = all_tris(&meshes);
        for _ in 0..500 {
            let p = rng.vec3(-9.0, 9.0);
            let hit = bvh.closest_point(p).unwrap();
            let (mut d_best, mut i_best) = (f32::INFINITY, 0);
            for (i, (_, _, [x, y, z])) in tris.iter().enumerate() {
                let d = (closest_on_triangle(p, *x, *y, *z).0 - p).length();
                if d < d_best {
                    d_best = d;
                    i_best = i;
                }
            }
            assert!((hit.distance - d_best).abs() <= 1e-5 * (1.0 + d_best), "{} vs {d_best}", hit.distance);
            assert!(((hit.point - p).length() - hit.distance).abs() < 1e-4);
            // The hit names a triangle the point lies on.
            let (_, _, [x, y, z]) = tris
                .iter()
                .find(|(m, t, _)| *m == hit.mesh && *t == hit.triangle)
                .unwrap();
            assert!((closest_on_triangle(hit.point, *x, *y, *z).0 - hit.point).length() < 1e-4);
            if (hit.distance - d_best).abs() > 1e-6 {
                assert_eq!((hit.mesh, hit.triangle), (tris[i_best].0, tris[i_best].1));
            }
            // The bounded query agrees, and prunes below the answer.
            assert_eq!(bvh.closest_point_within(p, hit.distance * 1.001 + 1e-6), Some(hit));
            assert_eq!(bvh.closest_point_within(p, hit.distance * 0.999), None);
        }
    }

    #[test]
    fn closest_on_triangle_beats_dense_sampling() {
        let mut rng = Rng(7);
        for _ in 0..200 {
            let (a, b, c) = (rng.vec3(-1.0, 1.0), rng.vec3(-1.0, 1.0), rng.vec3(-1.0, 1.0));
            let p = rng.vec3(-2.0, 2.0);
            let (q, _) = closest_on_triangle(p, a, b, c);
            let d = (q - p).length();
            let n = 60;
            let mut sampled = f32::INFINITY;
            for i in 0..=n {
                for j in 0..=n - i {
                    let (u, v) = (i as f32 / n as f32, j as f32 / n as f32);
                    let s = a + u * (b - a) + v * (c - a);
                    sampled = sampled.min((s - p).length());
                }
            }
            assert!(d <= sampled + 1e-5, "{d} > sampled {sampled}");
            let longest = (b - a).length().max((c - a).length()).max((c - b).length());
            assert!(sampled - d <= longest / n as f32 + 1e-5);
        }
    }

    #[test]
    fn rays_match_brute_force() {
        let mut rng = Rng(3);
        let a = soup(&mut rng, 400);
        let b = cube(Vec3::splat(-1.0), Vec3::splat(1.5));
        let meshes = [&a, &b];
        let bvh = TriangleBvh::build(&meshes);
        let tris = all_tris(&meshes);
        let mut n_hits = 0;
        for k in 0..600 {
            let origin = rng.vec3(-8.0, 8.0);
            // Mostly towards the middle, where the box and most triangles are.
            let mut dir = if k % 3 == 0 { rng.vec3(-1.0, 1.0) } else { rng.vec3(-2.0, 2.0) - origin };
            if k % 10 == 0 {
                dir.y = 0.0; // zero components must work too
            }
            let t_max = rng.range(1.0, 30.0);
            let brute = tris
                .iter()
                .filter_map(|(m, t, [x, y, z])| {
                    ray_triangle(origin, dir, *x, *y, *z).filter(|h| h.0 <= t_max).map(|h| (h.0, *m, *t))
                })
                .min_by(|x, y| x.0.total_cmp(&y.0));
            let hit = bvh.intersect_ray(origin, dir, t_max);
            assert_eq!(bvh.occluded(origin, dir, t_max), brute.is_some());
            match (hit, brute) {
                (None, None) => {}
                (Some(h), Some((t, m, tri))) => {
                    n_hits += 1;
                    assert!((h.t - t).abs() <= 1e-5 * (1.0 + t));
                    if h.t != t {
                        assert_eq!((h.mesh, h.triangle), (m, tri));
                    }
                    let (_, _, [x, y, z]) =
                        tris.iter().find(|(mm, tt, _)| *mm == h.mesh && *tt == h.triangle).unwrap();
                    let at = h.barycentrics.x * *x + h.barycentrics.y * *y + h.barycentrics.z * *z;
                    assert!((at - (origin + h.t * dir)).length() < 1e-3);
                    assert!((h.barycentrics.element_sum() - 1.0).abs() < 1e-5);
                }
                other => panic!("bvh and brute force disagree: {other:?}"),
            }
        }
        assert!(n_hits > 200, "too few hits ({n_hits}) to test anything");
    }

    #[test]
    fn inside_matches_winding_number_on_closed_meshes() {
        let mut rng = Rng(11);
        let t = torus(3.0, 1.2, 32, 16, Vec3::ZERO);
        let mut flipped = t.clone();
        for tri in &mut flipped.triangles {
            tri.swap(1, 2);
        }
        for m in [&t, &flipped] {
            let bvh = TriangleBvh::build(&[m]);
            assert!(bvh.is_closed(0));
            let (mut n_in, mut n_out) = (0, 0);
            for _ in 0..3000 {
                let p = rng.vec3(-5.0, 5.0) * Vec3::new(1.0, 1.0, 0.4);
                let hit = bvh.closest_point(p).unwrap();
                if hit.distance < 1e-3 {
                    continue;
                }
                let expected = winding_number(m, p).abs() > 0.5;
                assert_eq!(bvh.is_inside(p), expected, "{p:?} at {}", hit.distance);
                assert_eq!(bvh.closest_point_and_inside(p), (Some(hit), expected));
                if expected {
                    n_in += 1;
                } else {
                    n_out += 1;
                }
            }
            assert!(n_in > 300 && n_out > 300, "{n_in} in, {n_out} out");
        }
    }

    #[test]
    fn inside_near_edges_and_vertices_of_a_box() {
        let b = cube(Vec3::ZERO, Vec3::ONE);
        let bvh = TriangleBvh::build(&[&b]);
        // Just inside and outside each corner and edge midpoint, where the
        // nearest face's own normal is ambiguous.
        for i in 0..27 {
            let g = Vec3::new((i % 3) as f32, ((i / 3) % 3) as f32, (i / 9) as f32) * 0.5;
            if g == Vec3::splat(0.5) {
                continue;
            }
            let out = (g - Vec3::splat(0.5)).normalize();
            assert!(bvh.is_inside(g - 1e-3 * out), "{g:?} inside");
            assert!(!bvh.is_inside(g + 1e-3 * out), "{g:?} outside");
        }
        assert!(bvh.is_inside(Vec3::splat(0.5)));
    }

    #[test]
    fn open_meshes_have_no_inside_and_pick_the_right_closed_one() {
        let plane = tri_mesh(
            "/plane",
            vec![Vec3::new(-5.0, -5.0, 0.0), Vec3::new(5.0, -5.0, 0.0), Vec3::new(5.0, 5.0, 0.0), Vec3::new(-5.0, 5.0, 0.0)],
            vec![[0, 1, 2], [0, 2, 3]],
        );
        // A box straddling the plane: a point inside the box but nearer the
        // plane is still inside.
        let b = cube(Vec3::new(-1.0, -1.0, -1.0), Vec3::new(1.0, 1.0, 3.0));
        let bvh = TriangleBvh::build(&[&plane, &b]);
        assert!(!bvh.is_closed(0) && bvh.is_closed(1) && bvh.any_closed());
        assert!(!TriangleBvh::build(&[&plane]).any_closed());
        let p = Vec3::new(0.0, 0.0, 0.1);
        let (hit, inside) = bvh.closest_point_and_inside(p);
        assert_eq!(hit.unwrap().mesh, 0);
        assert!(inside && bvh.is_inside(p));
        assert!(!bvh.is_inside(Vec3::new(3.0, 0.0, -0.1)), "below an open plane is not inside");
        let only_plane = TriangleBvh::build(&[&plane]);
        assert!(!only_plane.is_inside(Vec3::new(0.0, 0.0, -0.1)));
    }

    #[test]
    fn welded_split_vertices_still_close_the_mesh() {
        // The box with every triangle owning its vertices.
        let b = cube(Vec3::ZERO, Vec3::ONE);
        let mut positions = Vec::new();
        let mut triangles = Vec::new();
        for t in &b.triangles {
            let base = positions.len() as u32;
            positions.extend(t.iter().map(|&v| b.positions[v as usize]));
            triangles.push([base, base + 1, base + 2]);
        }
        let split = tri_mesh("/split", positions, triangles);
        let bvh = TriangleBvh::build(&[&split]);
        assert!(bvh.is_closed(0));
        assert!(bvh.is_inside(Vec3::splat(0.5)));
        // Remove one triangle: open.
        let mut open = b.clone();
        open.triangles.pop();
        assert!(!TriangleBvh::build(&[&open]).is_closed(0));
    }

    #[test]
    fn build_is_deterministic_and_colliders_keep_indices() {
        let mut rng = Rng(5);
        let a = soup(&mut rng, 3 * PARALLEL_BUILD_MIN);
        // The parallel build equals the sequential one node for node.
        let tree = &TriangleBvh::build(&[&a]).trees[0];
        let bounds: Vec<Aabb> = a
            .triangles
            .iter()
            .map(|t| t.iter().fold(Aabb::EMPTY, |mut b, &v| {
                b.grow(a.positions[v as usize]);
                b
            }))
            .collect();
        let centroids: Vec<Vec3> = bounds.iter().map(|b| (b.min + b.max) * 0.5).collect();
        let mut order: Vec<u32> = (0..a.triangles.len() as u32).collect();
        let mut sequential = Vec::new();
        build_node(&mut sequential, &mut order, 0, &bounds, &centroids, 0);
        assert_eq!(tree.nodes, sequential);
        assert_eq!(tree.tri_ids, order);
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let one = pool.install(|| TriangleBvh::build(&[&a, &a]));
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let two = pool.install(|| TriangleBvh::build(&[&a, &a]));
        assert_eq!(one, two);

        let mut not_collide = cube(Vec3::ZERO, Vec3::ONE);
        not_collide.collide = false;
        let collide = cube(Vec3::splat(10.0), Vec3::splat(11.0));
        let bvh = TriangleBvh::colliders(&[not_collide, collide]);
        assert_eq!(bvh.closest_point(Vec3::ZERO).unwrap().mesh, 1);
        assert!(TriangleBvh::build(&[]).closest_point(Vec3::ZERO).is_none());
        assert!(TriangleBvh::build(&[]).is_empty());
    }
}
