//! The octree over all surfels: per node the total area, the area-weighted
//! centroid, bounds of the surfels it holds, order-2 spherical harmonics of
//! its discs' projected area and emitted power (Christensen 2008 §4), and the
//! strand moments of its hair ([`StrandSum`]: area, orientation tensor, power).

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

/// The strand surfels below a node, summed: what a cluster of hair shows.
///
/// The projected area of strands seen along unit d is Σ Aᵢ·sinθᵢ, sinθᵢ =
/// √(1 − (d·tᵢ)²). The node keeps a = Σ Aᵢ and the orientation tensor
/// M = Σ Aᵢ tᵢtᵢᵀ, so Σ Aᵢ sin²θᵢ = a − dᵀMd exactly, and estimates the sum
/// as κ·√(a · (a − dᵀMd)). Without κ that is exact when the strands share a
/// direction and 4% over for isotropic hair (Cauchy–Schwarz: √(2/3) against
/// π/4); κ (`kappa`) makes its mean over all directions equal Cauchy's π/4 · a
/// for every node, so it is ≈ 1 for aligned hair and corrects the rest.
#[derive(Clone, Copy, Debug, Default)]
pub struct StrandSum {
    pub area: f32,
    /// xx, yy, zz, xy, xz, yz of Σ A t tᵀ.
    pub m: [f32; 6],
    /// Σ A · radiosity.
    pub power: Vec3,
    /// Area-weighted centroid of the strands.
    pub centroid: Vec3,
    /// Σ A · |p − centroid|²: their spread about it.
    pub m2: f32,
    /// Scale of the √ estimate (see the type's doc); set by [`StrandSum::merge`].
    pub kappa: f32,
}

impl StrandSum {
    #[inline]
    /// Adds a strand's area, orientation and power (not its position: see
    /// [`StrandSum::merge`]).
    pub fn add_strand(&mut self, a: f32, t: Vec3, radiosity: Vec3) {
        self.area += a;
        self.m[0] += a * t.x * t.x;
        self.m[1] += a * t.y * t.y;
        self.m[2] += a * t.z * t.z;
        self.m[3] += a * t.x * t.y;
        self.m[4] += a * t.x * t.z;
        self.m[5] += a * t.y * t.z;
        self.power += radiosity * a;
    }

    #[inline]
    pub fn add(&mut self, o: &StrandSum) {
        self.area += o.area;
        for j in 0..6 {
            self.m[j] += o.m[j];
        }
        self.power += o.power;
    }

    /// Sums `parts` (each with its centroid and spread) into one, the spread
    /// about the common centroid by the parallel-axis rule (no cancellation
    /// far from the origin).
    pub fn merge(parts: impl Iterator<Item = StrandSum> + Clone) -> StrandSum {
        let mut out = StrandSum::default();
        let mut wp = Vec3::ZERO;
        for q in parts.clone() {
            out.add(&q);
            wp += q.centroid * q.area;
        }
        if out.area > 0.0 {
            out.centroid = wp / out.area;
            out.m2 = parts.map(|q| q.m2 + q.area * (q.centroid - out.centroid).length_squared()).sum();
        }
        out.calibrate();
        out
    }

    /// Radius of the ball of uniform density with the strands' spread about
    /// their centroid (E|p − c|² = 3/5 R²): the silhouette a cluster of hair
    /// spreads its optical depth over.
    #[inline]
    pub fn spread_radius(&self) -> f32 {
        if self.area > 0.0 {
            (self.m2 / self.area * (5.0 / 3.0)).max(0.0).sqrt()
        } else {
            0.0
        }
    }

    /// Estimated projected area of the strands seen along unit `d`.
    #[inline]
    pub fn projected_area(&self, d: Vec3) -> f32 {
        let m = &self.m;
        let dmd = m[0] * d.x * d.x + m[1] * d.y * d.y + m[2] * d.z * d.z + 2.0 * (m[3] * d.x * d.y + m[4] * d.x * d.z + m[5] * d.y * d.z);
        self.kappa * (self.area * (self.area - dmd).max(0.0)).sqrt()
    }

    /// κ such that the estimate's mean over the sphere is π/4 · area.
    fn calibrate(&mut self) {
        self.kappa = 1.0;
        if !(self.area > 0.0) {
            return;
        }
        let dirs = calibration_dirs();
        let mean = dirs.iter().map(|&d| self.projected_area(d)).sum::<f32>() / dirs.len() as f32;
        if mean > 0.0 {
            self.kappa = std::f32::consts::FRAC_PI_4 * self.area / mean;
        }
    }

    /// Mean outgoing radiance of the strands (area-weighted).
    #[inline]
    pub fn radiance(&self) -> Vec3 {
        if self.area > 0.0 {
            self.power / self.area
        } else {
            Vec3::ZERO
        }
    }
}

/// Directions over which [`StrandSum::calibrate`] averages: a Fibonacci
/// sphere (its mean of √(1 − (d·t)²) is π/4 within 0.15% for any t).
const N_CALIBRATION: usize = 128;

pub(super) fn calibration_dirs() -> &'static [Vec3] {
    static DIRS: std::sync::OnceLock<Vec<Vec3>> = std::sync::OnceLock::new();
    DIRS.get_or_init(|| {
        (0..N_CALIBRATION)
            .map(|i| {
                let z = 1.0 - (2.0 * i as f32 + 1.0) / N_CALIBRATION as f32;
                let r = (1.0 - z * z).max(0.0).sqrt();
                let phi = i as f32 * 2.399_963_2;
                Vec3::new(r * phi.cos(), r * phi.sin(), z)
            })
            .collect()
    })
}

/// Half-width of the bundle a strand surfel stands for: half its effective
/// width `area / length` (the strands it represents side by side), at most
/// half its length. Shadow rays see the piece as a capsule of this radius;
/// gathers soften its distance by it (a receiver inside the bundle sees it as
/// a volume, not as a singular line).
#[inline]
pub fn bundle_radius(area: f32, length: f32) -> f32 {
    if length > 0.0 {
        0.5 * (area / length).min(length)
    } else {
        0.0
    }
}

/// Surfels reordered so that every node covers a contiguous range.
pub struct Octree {
    pub nodes: Vec<Node>,
    /// Harmonics of the discs only; strands are in `strands`.
    pub sh_area: Vec<[f32; N_COEFFS]>,
    pub sh_power: Vec<[Vec3; N_COEFFS]>,
    pub strands: Vec<StrandSum>,
    pub p: Vec<Vec3>,
    pub n: Vec<Vec3>,
    /// Unit strand direction; zero for a disc.
    pub tangent: Vec<Vec3>,
    /// Strand piece length; 0 for a disc.
    pub length: Vec<f32>,
    /// [`bundle_radius`] of a strand; 0 for a disc.
    pub rho: Vec<f32>,
    /// Bundle spread radius of a strand (`Surfels::spread`); 0 for a disc.
    pub spread: Vec<f32>,
    /// Extent about the centre: for a disc the radius for exact intersection
    /// (see [`TILE_RADIUS_SCALE`]); for a strand half its length plus its
    /// bundle radius.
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

/// Optical depth past which a shadow ray counts as blocked (transmittance
/// below 1e-4).
pub(super) const OPAQUE_DEPTH: f32 = 9.210_34;

/// The optical depth a shadow ray picks up through a strand piece's capsule
/// (its bundle radius `rho` about a segment of `length`, standing for
/// strands of projected width `area / length`): the capsule blocks that
/// width over its own, `fill = area / (2ρ · length)`, as strands side by
/// side do, `1 − e^{−τ} = fill` (opaque from a fill of 1). Before 0.9 it was
/// `τ = fill`, a random medium inside each bundle, which blocks only
/// `1 − e^{−fill}` of it (63 % at a fill of 1): on the example groom the
/// hair's shadowed undersides came out 1.6 × too bright, and the skin under
/// the hair, which sees them, 23 % too bright in `indirect` (4 % now;
/// `docs/gi.md`, "The hair's colour"). At the [`bundle_radius`] every piece
/// has, the fill is 1: shadow rays see strand pieces as opaque capsules.
#[inline]
pub(super) fn shadow_depth(area: f32, rho: f32, length: f32) -> f32 {
    let fill = area / (2.0 * rho * length);
    if fill > 0.0 {
        -(1.0 - fill).max(1e-5).ln()
    } else {
        0.0
    }
}

/// Where the ray `o + t d` (unit `d`) passes closest to the segment
/// `c ± h t` (unit `t`), if it comes within `rho` of it: the ray parameter
/// at the closest approach.
#[cfg(test)]
#[inline]
pub fn ray_capsule(o: Vec3, d: Vec3, c: Vec3, t: Vec3, h: f32, rho: f32) -> Option<f32> {
    // Closest points of two lines o + s d and c + u t, u clamped to [-h, h].
    let w = o - c;
    let b = d.dot(t);
    let (dd, e) = (d.dot(w), t.dot(w));
    let den = 1.0 - b * b;
    let u = if den > 1e-8 { ((e - b * dd) / den).clamp(-h, h) } else { e.clamp(-h, h) };
    let q = c + t * u;
    let s = (q - o).dot(d);
    let dist2 = (o + d * s - q).length_squared();
    (dist2 <= rho * rho).then_some(s)
}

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
        let tangent: Vec<Vec3> = idx.iter().map(|&i| s.tangent.get(i as usize).copied().unwrap_or(Vec3::ZERO)).collect();
        let length: Vec<f32> = idx
            .iter()
            .zip(&tangent)
            .map(|(&i, t)| if *t == Vec3::ZERO { 0.0 } else { s.length[i as usize] })
            .collect();
        let rho: Vec<f32> = area.iter().zip(&length).map(|(&a, &l)| bundle_radius(a, l)).collect();
        let spread: Vec<f32> = idx.iter().zip(&length).map(|(&i, &l)| if l > 0.0 { s.spread[i as usize] } else { 0.0 }).collect();
        let radius = (0..area.len())
            .map(|k| {
                if length[k] > 0.0 {
                    0.5 * length[k] + rho[k]
                } else {
                    disc_radius(area[k]) * if two_sided[k] { 1.0 } else { TILE_RADIUS_SCALE }
                }
            })
            .collect();
        let mut tree = Octree {
            sh_area: vec![[0.0; N_COEFFS]; nodes.len()],
            sh_power: vec![[Vec3::ZERO; N_COEFFS]; nodes.len()],
            strands: vec![StrandSum::default(); nodes.len()],
            nodes,
            p,
            n,
            tangent,
            length,
            rho,
            spread,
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
            let st;
            if node.n_children == 0 {
                for k in node.start as usize..node.end as usize {
                    let r = self.radius[k];
                    bmin = bmin.min(self.p[k] - Vec3::splat(r));
                    bmax = bmax.max(self.p[k] + Vec3::splat(r));
                    area += self.area[k];
                    wp += self.p[k] * self.area[k];
                    if self.length[k] > 0.0 {
                        continue;
                    }
                    let c = sh::projected_area(self.n[k], self.area[k], self.two_sided[k]);
                    for j in 0..N_COEFFS {
                        sa[j] += c[j];
                        sp[j] += self.radiosity[k] * c[j];
                    }
                }
                let strand = |k: usize| {
                    let mut q = StrandSum { centroid: self.p[k], kappa: 1.0, ..Default::default() };
                    q.add_strand(self.area[k], self.tangent[k], self.radiosity[k]);
                    q
                };
                let len = &self.length;
                st = StrandSum::merge((node.start as usize..node.end as usize).filter(|&k| len[k] > 0.0).map(strand));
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
                let kids = node.first_child as usize..(node.first_child + node.n_children) as usize;
                st = StrandSum::merge(kids.map(|c| self.strands[c]));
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
            self.strands[ni] = st;
        }
    }

    /// Transmittance along the ray `o + t d` (unit `d`), `t_min < t < t_max`,
    /// skipping surfel `skip` (octree order): 0 when a disc is hit (discs
    /// block from both sides), else the product of `exp(−τ)` over the strand
    /// bundles it crosses. A strand piece is a capsule of its
    /// [`bundle_radius`] ρ about its segment, and a ray through it meets the
    /// optical depth [`shadow_depth`] (its strands' projected area over its
    /// silhouette's, blocked as side by side strands block). Stops early once the transmittance is below 1e-4.
    ///
    /// The reference for [`super::shadow::ShadowTree::transmittance`], which
    /// shadow rays use: the same answer to the bit (tested), from the nodes
    /// themselves, each tested when popped.
    #[cfg(test)]
    pub fn transmittance(&self, o: Vec3, d: Vec3, t_min: f32, t_max: f32, skip: u32, stack: &mut Vec<u32>) -> f32 {
        if self.nodes.is_empty() {
            return 1.0;
        }
        let inv = Vec3::ONE / d;
        let mut tau = 0.0f32;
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
                    if self.length[k] > 0.0 {
                        if let Some(t) = ray_capsule(o, d, self.p[k], self.tangent[k], 0.5 * self.length[k], self.rho[k]) {
                            if t > t_min && t < t_max {
                                tau += shadow_depth(self.area[k], self.rho[k], self.length[k]);
                                if tau > OPAQUE_DEPTH {
                                    return 0.0;
                                }
                            }
                        }
                        continue;
                    }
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
                        return 0.0;
                    }
                }
            } else {
                for c in node.first_child..node.first_child + node.n_children {
                    stack.push(c);
                }
            }
        }
        (-tau).exp()
    }
}
