//! The octree over all surfels: per node the total area, the area-weighted
//! centroid, bounds of the discs it holds, and order-2 spherical harmonics of
//! its projected area and emitted power (Christensen 2008 §4).

use super::sh::{self, N_COEFFS};
use super::Surfels;
use glam::Vec3;

/// A node holds at most this many surfels before it is split.
pub const LEAF_SIZE: usize = 8;
/// Depth at which splitting stops whatever the count (coincident points).
const MAX_DEPTH: u32 = 24;

#[derive(Clone, Debug)]
pub struct Node {
    /// Bounds of the discs (centre ± radius) below this node.
    pub bmin: Vec3,
    pub bmax: Vec3,
    /// Area-weighted mean position of the surfels below.
    pub centroid: Vec3,
    /// Total disc area below, scene units squared.
    pub area: f32,
    /// Half the diagonal of the bounds.
    pub radius: f32,
    /// Radius of a ball about the centre of the bounds that holds every
    /// ball whose cone a gather may rasterise for this subtree: each disc's
    /// (centre, radius) and each node's (centroid, `radius`) — a cluster's
    /// splat is never wider than its bounding sphere's silhouette seen from
    /// the centroid. Occlusion culling tests this cone.
    pub reach: f32,
    /// Index of the first child; children are contiguous.
    pub first_child: u32,
    /// 0 for a leaf.
    pub n_children: u32,
    /// Range of surfels (in octree order) below this node.
    pub start: u32,
    pub end: u32,
}

/// Surfels reordered so that every node covers a contiguous range.
pub struct Octree {
    pub nodes: Vec<Node>,
    pub sh_area: Vec<[f32; N_COEFFS]>,
    pub sh_power: Vec<[Vec3; N_COEFFS]>,
    pub p: Vec<Vec3>,
    pub n: Vec<Vec3>,
    /// Radius for exact intersection: see [`TILE_RADIUS_SCALE`].
    pub radius: Vec<f32>,
    pub area: Vec<f32>,
    pub radiosity: Vec<Vec3>,
    pub two_sided: Vec<bool>,
    /// `order[k]`: index in the input `Surfels` of the k-th surfel here.
    pub order: Vec<u32>,
    pub depth: u32,
}

/// One-sided (mesh) surfels tile a surface, and round discs of the tiles'
/// area leave gaps between them (about 9% of a square tiling). Where a disc
/// is intersected exactly (ray-cast pixels, shadow rays) a one-sided surfel's
/// radius is scaled by √(π/2), so that it circumscribes a square of its area;
/// its area in the cluster harmonics and splats stays the true area.
pub const TILE_RADIUS_SCALE: f32 = 1.253_314_1;

/// Disc radius of a surfel of area `area`.
#[inline]
pub fn disc_radius(area: f32) -> f32 {
    (area.max(0.0) / std::f32::consts::PI).sqrt()
}

impl Octree {
    /// Builds the tree; single-threaded and deterministic. Surfels with a
    /// non-finite position or a non-positive area are left out.
    pub fn build(s: &Surfels) -> Octree {
        let mut idx: Vec<u32> = (0..s.p.len() as u32)
            .filter(|&i| {
                let i = i as usize;
                s.p[i].is_finite() && s.area[i] > 0.0 && s.area[i].is_finite()
            })
            .collect();
        let mut nodes: Vec<Node> = Vec::new();
        let mut depth_max = 0;
        if !idx.is_empty() {
            nodes.push(Node {
                bmin: Vec3::ZERO,
                bmax: Vec3::ZERO,
                centroid: Vec3::ZERO,
                area: 0.0,
                radius: 0.0,
                reach: 0.0,
                first_child: 0,
                n_children: 0,
                start: 0,
                end: idx.len() as u32,
            });
            let mut stack = vec![(0usize, 0u32)];
            let mut scratch: Vec<u32> = Vec::new();
            while let Some((ni, depth)) = stack.pop() {
                depth_max = depth_max.max(depth);
                let (start, end) = (nodes[ni].start as usize, nodes[ni].end as usize);
                if end - start <= LEAF_SIZE || depth >= MAX_DEPTH {
                    continue;
                }
                let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
                for &i in &idx[start..end] {
                    lo = lo.min(s.p[i as usize]);
                    hi = hi.max(s.p[i as usize]);
                }
                if (hi - lo).max_element() <= 0.0 {
                    continue; // all coincident
                }
                let mid = (lo + hi) * 0.5;
                let octant = |p: Vec3| -> usize {
                    (p.x > mid.x) as usize | (((p.y > mid.y) as usize) << 1) | (((p.z > mid.z) as usize) << 2)
                };
                let mut counts = [0usize; 8];
                for &i in &idx[start..end] {
                    counts[octant(s.p[i as usize])] += 1;
                }
                let mut offs = [0usize; 8];
                let mut acc = 0;
                for o in 0..8 {
                    offs[o] = acc;
                    acc += counts[o];
                }
                scratch.clear();
                scratch.resize(end - start, 0);
                let mut fill = offs;
                for &i in &idx[start..end] {
                    let o = octant(s.p[i as usize]);
                    scratch[fill[o]] = i;
                    fill[o] += 1;
                }
                idx[start..end].copy_from_slice(&scratch);
                let first = nodes.len();
                for o in 0..8 {
                    if counts[o] == 0 {
                        continue;
                    }
                    nodes.push(Node {
                        bmin: Vec3::ZERO,
                        bmax: Vec3::ZERO,
                        centroid: Vec3::ZERO,
                        area: 0.0,
                        radius: 0.0,
                        reach: 0.0,
                        first_child: 0,
                        n_children: 0,
                        start: (start + offs[o]) as u32,
                        end: (start + offs[o] + counts[o]) as u32,
                    });
                }
                nodes[ni].first_child = first as u32;
                nodes[ni].n_children = (nodes.len() - first) as u32;
                // Push in reverse so that children are processed in octant order.
                for c in (first..nodes.len()).rev() {
                    stack.push((c, depth + 1));
                }
            }
        }
        let gather = |v: &Vec<Vec3>| idx.iter().map(|&i| v[i as usize]).collect::<Vec<_>>();
        let p = gather(&s.p);
        let n: Vec<Vec3> = idx.iter().map(|&i| s.n[i as usize].normalize_or_zero()).collect();
        let radiosity = gather(&s.radiosity);
        let area: Vec<f32> = idx.iter().map(|&i| s.area[i as usize]).collect();
        let two_sided: Vec<bool> = idx.iter().map(|&i| s.two_sided[i as usize]).collect();
        let radius = area.iter().zip(&two_sided).map(|(&a, &two)| disc_radius(a) * if two { 1.0 } else { TILE_RADIUS_SCALE }).collect();
        let mut tree = Octree {
            sh_area: vec![[0.0; N_COEFFS]; nodes.len()],
            sh_power: vec![[Vec3::ZERO; N_COEFFS]; nodes.len()],
            nodes,
            p,
            n,
            radius,
            area,
            radiosity,
            two_sided,
            order: idx,
            depth: depth_max,
        };
        tree.aggregate();
        tree
    }

    /// Replaces the radiosity (given in input order) and recomputes the
    /// per-node power harmonics.
    pub fn set_radiosity(&mut self, radiosity_in_input_order: &[Vec3]) {
        for (k, &i) in self.order.iter().enumerate() {
            self.radiosity[k] = radiosity_in_input_order[i as usize];
        }
        self.aggregate();
    }

    /// Bottom-up sums; children always have larger indices than their parent.
    fn aggregate(&mut self) {
        for ni in (0..self.nodes.len()).rev() {
            let node = self.nodes[ni].clone();
            let mut bmin = Vec3::splat(f32::INFINITY);
            let mut bmax = Vec3::splat(f32::NEG_INFINITY);
            let mut area = 0.0f32;
            let mut wp = Vec3::ZERO;
            let mut sa = [0.0f32; N_COEFFS];
            let mut sp = [Vec3::ZERO; N_COEFFS];
            if node.n_children == 0 {
                for k in node.start as usize..node.end as usize {
                    let r = self.radius[k];
                    bmin = bmin.min(self.p[k] - Vec3::splat(r));
                    bmax = bmax.max(self.p[k] + Vec3::splat(r));
                    area += self.area[k];
                    wp += self.p[k] * self.area[k];
                    let c = sh::projected_area(self.n[k], self.area[k], self.two_sided[k]);
                    for j in 0..N_COEFFS {
                        sa[j] += c[j];
                        sp[j] += self.radiosity[k] * c[j];
                    }
                }
            } else {
                for c in node.first_child as usize..(node.first_child + node.n_children) as usize {
                    let ch = &self.nodes[c];
                    bmin = bmin.min(ch.bmin);
                    bmax = bmax.max(ch.bmax);
                    area += ch.area;
                    wp += ch.centroid * ch.area;
                    for j in 0..N_COEFFS {
                        sa[j] += self.sh_area[c][j];
                        sp[j] += self.sh_power[c][j];
                    }
                }
            }
            let centre = (bmin + bmax) * 0.5;
            let radius = 0.5 * (bmax - bmin).length();
            let centroid = if area > 0.0 { wp / area } else { centre };
            let mut reach = (centroid - centre).length() + radius;
            if node.n_children == 0 {
                for k in node.start as usize..node.end as usize {
                    reach = reach.max((self.p[k] - centre).length() + self.radius[k]);
                }
            } else {
                for c in node.first_child as usize..(node.first_child + node.n_children) as usize {
                    let ch = &self.nodes[c];
                    reach = reach.max(((ch.bmin + ch.bmax) * 0.5 - centre).length() + ch.reach);
                }
            }
            let n = &mut self.nodes[ni];
            n.bmin = bmin;
            n.bmax = bmax;
            n.area = area;
            n.centroid = centroid;
            n.radius = radius;
            // Rounding: a little slack.
            n.reach = reach * (1.0 + 1e-5);
            self.sh_area[ni] = sa;
            self.sh_power[ni] = sp;
        }
    }

    /// Any disc hit by the ray `o + t d`, `t_min < t < t_max`, other than the
    /// surfel `skip` (octree order). Discs block from both sides.
    pub fn occluded(&self, o: Vec3, d: Vec3, t_min: f32, t_max: f32, skip: u32, stack: &mut Vec<u32>) -> bool {
        if self.nodes.is_empty() {
            return false;
        }
        let inv = Vec3::ONE / d;
        stack.clear();
        stack.push(0);
        while let Some(ni) = stack.pop() {
            let node = &self.nodes[ni as usize];
            // Slab test.
            let t0 = (node.bmin - o) * inv;
            let t1 = (node.bmax - o) * inv;
            let tn = t0.min(t1).max_element().max(t_min);
            let tf = t0.max(t1).min_element().min(t_max);
            if !(tn <= tf) {
                continue;
            }
            if node.n_children == 0 {
                for k in node.start..node.end {
                    if k == skip {
                        continue;
                    }
                    let k = k as usize;
                    let nk = self.n[k];
                    let denom = d.dot(nk);
                    if denom.abs() < 1e-12 {
                        continue;
                    }
                    let t = (self.p[k] - o).dot(nk) / denom;
                    if t <= t_min || t >= t_max {
                        continue;
                    }
                    let hit = o + d * t;
                    if (hit - self.p[k]).length_squared() <= self.radius[k] * self.radius[k] {
                        return true;
                    }
                }
            } else {
                for c in node.first_child..node.first_child + node.n_children {
                    stack.push(c);
                }
            }
        }
        false
    }
}
