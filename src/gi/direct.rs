//! Direct lighting of the surfels, with shadow rays through the octree
//! against all discs.

use super::env::{dome_from_local, dome_radiance};
use super::octree::Octree;
use super::shadow::ShadowTree;
use super::{GiParams, Surfels};
use crate::types::{Light, LightKind};
use glam::{Mat3, Vec3};
use rayon::prelude::*;
use std::f32::consts::PI;

/// The golden angle, radians: successive samples of a Vogel spiral.
const GOLDEN_ANGLE: f32 = 2.399_963_2;

/// A per-surfel rotation in [0, 2π) from a hash of its index, so that the
/// deterministic sample patterns of neighbours do not line up.
fn hashed_angle(i: usize) -> f32 {
    let mut h = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    h ^= h >> 31;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 29;
    (h >> 40) as f32 / (1u64 << 24) as f32 * std::f32::consts::TAU
}

/// `n_samples` unit directions uniform in solid angle within the cone of
/// half-angle with cosine `cos_max` about `axis`.
fn cone_samples(axis: Vec3, cos_max: f32, n_samples: usize, rot: f32, mut f: impl FnMut(Vec3)) {
    let t1 = axis.any_orthonormal_vector();
    let t2 = axis.cross(t1);
    for j in 0..n_samples {
        let u = (j as f32 + 0.5) / n_samples as f32;
        let cos_t = 1.0 - u * (1.0 - cos_max);
        let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
        let phi = rot + j as f32 * GOLDEN_ANGLE;
        f((axis * cos_t + (t1 * phi.cos() + t2 * phi.sin()) * sin_t).normalize());
    }
}

/// `n_samples` cosine-distributed unit directions about `n`.
fn cosine_samples(n: Vec3, n_samples: usize, rot: f32, mut f: impl FnMut(Vec3)) {
    let t1 = n.any_orthonormal_vector();
    let t2 = n.cross(t1);
    for j in 0..n_samples {
        let u = (j as f32 + 0.5) / n_samples as f32;
        let r = u.sqrt();
        let phi = rot + j as f32 * GOLDEN_ANGLE;
        let z = (1.0 - u).max(0.0).sqrt();
        f((n * z + (t1 * phi.cos() + t2 * phi.sin()) * r).normalize());
    }
}

/// How a lit surfel takes light: a disc by the cosine to its normal; a strand
/// piece as a round Lambertian fibre, by the mean of the cosine over its
/// circumference (what it reflects averaged over the directions it is seen
/// from), `sin θ / π` for light at θ to the strand.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Facing {
    Disc(Vec3),
    /// `normal` (the filter normal, or zero) only moves the shadow rays'
    /// origin off the hair's surface.
    Strand {
        tangent: Vec3,
        normal: Vec3,
    },
}

impl Facing {
    fn normal(self) -> Vec3 {
        match self {
            Facing::Disc(n) => n,
            Facing::Strand { normal, .. } => normal,
        }
    }

    /// The irradiance factor for light arriving from direction `d` (unit).
    fn cos(self, d: Vec3) -> f32 {
        match self {
            Facing::Disc(n) => n.dot(d),
            Facing::Strand { tangent, .. } => {
                tangent.cross(d).length() * std::f32::consts::FRAC_1_PI
            }
        }
    }

    /// For a strand, the unit direction across it towards `d` (`d` less its
    /// part along the strand); `None` for a disc or along the strand.
    fn across(self, d: Vec3) -> Option<Vec3> {
        match self {
            Facing::Disc(_) => None,
            Facing::Strand { tangent, .. } => (d - tangent * tangent.dot(d)).try_normalize(),
        }
    }

    /// The facing of surfel `i`: a strand when it has a tangent; none (not
    /// lit) without a normal: the rows the filter dropped inside the hair
    /// occlude but are not lit (lighting them too moved the example groom's
    /// `indirect` by 1–3 points of relative MAE, for four times the direct
    /// light's time).
    fn of(s: &Surfels, i: usize) -> Option<Facing> {
        let n = s.n[i].normalize_or_zero();
        if n == Vec3::ZERO {
            return None;
        }
        match s.tangent.get(i).copied().filter(|t| *t != Vec3::ZERO) {
            Some(t) => Some(Facing::Strand { tangent: t, normal: n }),
            None => Some(Facing::Disc(n)),
        }
    }
}

/// Irradiance at one point from all lights, with shadows (for a strand, the
/// mean over its circumference).
#[allow(clippy::too_many_arguments)]
fn irradiance(
    tree: &ShadowTree,
    lights: &[Light],
    domes: &[Mat3],
    p: Vec3,
    facing: Facing,
    skip: u32,
    params: &GiParams,
    rot: f32,
    stack: &mut Vec<u32>,
) -> Lit {
    let n = facing.normal();
    let o = p + n * params.bias;
    let ns = params.light_samples.max(1) as usize;
    let mut lit = Lit::default();
    // Σ c·T and the moments of the directions across the strand, weighted
    // by c·T, over one light's samples.
    let sample = |d: Vec3, far: f32, acc: &mut f32, across: &mut Side, stack: &mut Vec<u32>| {
        let c = facing.cos(d);
        if c > 0.0 {
            let v = c * tree.transmittance(o, d, 0.0, far, skip, stack);
            *acc += v;
            if let Some(l) = facing.across(d) {
                across.add_scaled(&Side::of_direction(l, 1.0), v);
            }
        }
    };
    for (light, dome_inv) in lights.iter().zip(domes) {
        let (mut acc, mut across) = (0.0f32, Side::default());
        match &light.kind {
            LightKind::Distant {
                direction,
                angle_deg,
            } => {
                let l = -direction.normalize_or_zero();
                if l == Vec3::ZERO {
                    continue;
                }
                let half = 0.5 * angle_deg.to_radians();
                if half <= 0.0 {
                    sample(l, f32::INFINITY, &mut acc, &mut across, stack);
                } else {
                    cone_samples(l, half.min(0.5 * PI).cos(), ns, rot, |d| {
                        sample(d, f32::INFINITY, &mut acc, &mut across, stack)
                    });
                    acc /= ns as f32;
                    across = across.scaled(1.0 / ns as f32);
                }
                lit.add(light.color, acc, across);
            }
            LightKind::Sphere { position, radius } => {
                let to = *position - o;
                let dist = to.length();
                let r = radius.max(0.0);
                if dist <= r {
                    // Inside the light: lit from the whole hemisphere.
                    lit.add(light.color, PI, Side::default());
                    continue;
                }
                let axis = to / dist;
                let cos_max = (1.0 - (r / dist).powi(2)).max(0.0).sqrt();
                let omega = 2.0 * PI * (1.0 - cos_max);
                if r == 0.0 {
                    continue; // a point has no radiance to integrate
                }
                cone_samples(axis, cos_max, ns, rot, |d| {
                    sample(d, dist - r, &mut acc, &mut across, stack)
                });
                let k = omega / ns as f32;
                lit.add(light.color, acc * k, across.scaled(k));
            }
            LightKind::Dome { .. } => match facing {
                Facing::Disc(n) => {
                    let mut e = Vec3::ZERO;
                    cosine_samples(n, ns, rot, |d| {
                        e += dome_radiance(light, dome_inv, d)
                            * tree.transmittance(o, d, 0.0, f32::INFINITY, skip, stack);
                    });
                    lit.e += e * (PI / ns as f32);
                }
                Facing::Strand { tangent, .. } => {
                    // The whole sphere, uniform in solid angle, weighted by
                    // the strand's mean cosine.
                    let k = 4.0 * PI / ns as f32;
                    cone_samples(tangent.any_orthonormal_vector(), -1.0, ns, rot, |d| {
                        let (mut acc, mut across) = (0.0f32, Side::default());
                        sample(d, f32::INFINITY, &mut acc, &mut across, stack);
                        lit.add(dome_radiance(light, dome_inv, d), acc * k, across.scaled(k));
                    });
                }
            },
        }
    }
    lit
}

/// What [`irradiance`] gathers: the irradiance, and for a strand the
/// moments of the directions across it the light came from, weighted by
/// the grey of what each gave.
#[derive(Clone, Copy, Debug, Default)]
struct Lit {
    e: Vec3,
    across: Side,
}

impl Lit {
    /// Light of `colour` with factor `k` (Σ cos·T, solid angle folded in)
    /// and the moments summed with the same weights.
    fn add(&mut self, colour: Vec3, k: f32, across: Side) {
        self.e += colour * k;
        self.across.add_scaled(&across, grey(colour));
    }

    /// The strand's [`Surfels::side`]: the moments over the total weight.
    fn side(&self) -> Side {
        let g = grey(self.e);
        if g > 0.0 && self.across.is_finite() {
            self.across.scaled(1.0 / g)
        } else {
            Side::default()
        }
    }
}

/// Which way a strand is lit, about its axis: the first and second moments
/// of the directions across it the light came from, each weighted by what
/// it gives (grey) over the total: `d = Σ wᵢ·ℓᵢ / Σ wᵢ` and
/// `dd = Σ wᵢ·ℓᵢℓᵢᵀ / Σ wᵢ` (xx, yy, zz, xy, xz, yz), ℓᵢ the unit direction
/// across the strand towards the light. Linear in the light, so the side of
/// many strands (a voxel, a bundle) is their radiance-weighted mean. Zero:
/// not known, the same all round.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Side {
    pub d: Vec3,
    pub dd: [f32; 6],
}

/// The radiance of a round Lambertian strand lit from one direction across
/// it, seen from across it at angle α from the light, over its mean:
/// `((π − α) cos α + sin α) · π / 4`, as its least-squares quadratic in
/// `c = cos α` (within 0.02): `A0 + A1·c + A2·c²` (`A1 = π² / 8`, its
/// first harmonic).
const A0: f32 = 0.780_69;
const A1: f32 = 1.233_7;
const A2: f32 = 0.433_8;

impl Side {
    /// The share of its mean radiance (`Surfels::radiosity`) the strand
    /// sends to a viewer across it in unit direction `v` (perpendicular to
    /// the strand): `Σ wᵢ·f(ℓᵢ·v) / Σ wᵢ` with `f` the one-light quadratic,
    /// exactly, from the two moments; the part of the light without a
    /// direction (`1 − trace dd`) the same all round. At least 0.
    #[inline]
    pub fn share(&self, v: Vec3) -> f32 {
        let q = &self.dd;
        let tr = q[0] + q[1] + q[2];
        let vv = q[0] * v.x * v.x
            + q[1] * v.y * v.y
            + q[2] * v.z * v.z
            + 2.0 * (q[3] * v.x * v.y + q[4] * v.x * v.z + q[5] * v.y * v.z);
        (1.0 - tr * (1.0 - A0) + A1 * self.d.dot(v) + A2 * vv).max(0.0)
    }

    /// `self + other · k`.
    #[inline]
    pub fn add_scaled(&mut self, other: &Side, k: f32) {
        self.d += other.d * k;
        for (a, b) in self.dd.iter_mut().zip(other.dd) {
            *a += b * k;
        }
    }

    /// `self · k`.
    #[inline]
    pub fn scaled(&self, k: f32) -> Side {
        let mut s = Side::default();
        s.add_scaled(self, k);
        s
    }

    /// The one direction `l` (unit, across the strand) with weight `w`.
    #[inline]
    fn of_direction(l: Vec3, w: f32) -> Side {
        Side {
            d: l * w,
            dd: [
                l.x * l.x * w,
                l.y * l.y * w,
                l.z * l.z * w,
                l.x * l.y * w,
                l.x * l.z * w,
                l.y * l.z * w,
            ],
        }
    }

    pub fn is_finite(&self) -> bool {
        self.d.is_finite() && self.dd.iter().all(|x| x.is_finite())
    }
}

/// The mean of the three channels.
pub(crate) fn grey(c: Vec3) -> f32 {
    (c.x + c.y + c.z) / 3.0
}

/// See [`super::direct_lighting`].
pub fn direct_lighting(surfels: &mut Surfels, lights: &[Light], params: &GiParams) {
    let n_surfels = surfels.p.len();
    surfels.radiosity.clear();
    surfels.radiosity.resize(n_surfels, Vec3::ZERO);
    surfels.side.clear();
    surfels.side.resize(n_surfels, Side::default());
    if lights.is_empty() || n_surfels == 0 {
        return;
    }
    let octree = Octree::build(surfels);
    let tree = ShadowTree::new(&octree);
    let mut octree_index = vec![u32::MAX; n_surfels];
    for (k, &i) in octree.order.iter().enumerate() {
        octree_index[i as usize] = k as u32;
    }
    let domes: Vec<Mat3> = lights
        .iter()
        .map(|l| match &l.kind {
            LightKind::Dome { local_from_dome, .. } => dome_from_local(local_from_dome),
            _ => Mat3::IDENTITY,
        })
        .collect();
    // Surfels in octree order (those outside the tree last): neighbours in
    // turn, so that their rays find the same nodes and surfels in cache.
    // Each surfel's value depends on it alone, not on this order.
    let visit: Vec<u32> = octree.order.iter().copied().chain((0..n_surfels as u32).filter(|&i| octree_index[i as usize] == u32::MAX)).collect();
    // Only the shadow tree is needed from here on.
    drop(octree);
    let s: &Surfels = surfels;
    let lit: Vec<(Vec3, Side)> = visit
        .par_iter()
        .map_init(Vec::new, |stack, &i| {
            let i = i as usize;
            let Some(facing) = Facing::of(s, i).filter(|_| s.p[i].is_finite()) else {
                return (Vec3::ZERO, Side::default());
            };
            let lit = irradiance(
                &tree,
                lights,
                &domes,
                s.p[i],
                facing,
                octree_index[i],
                params,
                hashed_angle(i),
                stack,
            );
            (s.albedo[i] * lit.e / PI, lit.side())
        })
        .collect();
    let mut radiosity = vec![Vec3::ZERO; n_surfels];
    let mut side = vec![Side::default(); n_surfels];
    for (&i, (v, sd)) in visit.iter().zip(lit) {
        radiosity[i as usize] = v;
        side[i as usize] = sd;
    }
    surfels.radiosity = radiosity;
    surfels.side = side;
}

/// Irradiance at arbitrary points (used by tests and by callers that want the
/// direct light at receivers): same lights, shadows and samples as the surfels.
pub fn irradiance_at(surfels: &Surfels, lights: &[Light], params: &GiParams, p: &[Vec3], n: &[Vec3]) -> Vec<Vec3> {
    let tree = ShadowTree::new(&Octree::build(surfels));
    let domes: Vec<Mat3> = lights
        .iter()
        .map(|l| match &l.kind {
            LightKind::Dome { local_from_dome, .. } => dome_from_local(local_from_dome),
            _ => Mat3::IDENTITY,
        })
        .collect();
    (0..p.len())
        .into_par_iter()
        .map_init(Vec::new, |stack, i| {
            irradiance(
                &tree,
                lights,
                &domes,
                p[i],
                Facing::Disc(n[i].normalize_or_zero()),
                u32::MAX,
                params,
                hashed_angle(i),
                stack,
            )
            .e
        })
        .collect()
}
