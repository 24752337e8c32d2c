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

/// Irradiance at one point from all lights, with shadows.
#[allow(clippy::too_many_arguments)]
fn irradiance(tree: &ShadowTree, lights: &[Light], domes: &[Mat3], p: Vec3, n: Vec3, skip: u32, params: &GiParams, rot: f32, stack: &mut Vec<u32>) -> Vec3 {
    let o = p + n * params.bias;
    let ns = params.light_samples.max(1) as usize;
    let mut e = Vec3::ZERO;
    for (light, dome_inv) in lights.iter().zip(domes) {
        match &light.kind {
            LightKind::Distant { direction, angle_deg } => {
                let l = -direction.normalize_or_zero();
                if l == Vec3::ZERO {
                    continue;
                }
                let half = 0.5 * angle_deg.to_radians();
                if half <= 0.0 {
                    let c = n.dot(l);
                    if c > 0.0 {
                        e += light.color * (c * tree.transmittance(o, l, 0.0, f32::INFINITY, skip, stack));
                    }
                } else {
                    let mut acc = 0.0;
                    cone_samples(l, half.min(0.5 * PI).cos(), ns, rot, |d| {
                        let c = n.dot(d);
                        if c > 0.0 {
                            acc += c * tree.transmittance(o, d, 0.0, f32::INFINITY, skip, stack);
                        }
                    });
                    e += light.color * (acc / ns as f32);
                }
            }
            LightKind::Sphere { position, radius } => {
                let to = *position - o;
                let dist = to.length();
                let r = radius.max(0.0);
                if dist <= r {
                    // Inside the light: lit from the whole hemisphere.
                    e += light.color * PI;
                    continue;
                }
                let axis = to / dist;
                let cos_max = (1.0 - (r / dist).powi(2)).max(0.0).sqrt();
                let omega = 2.0 * PI * (1.0 - cos_max);
                if r == 0.0 {
                    continue; // a point has no radiance to integrate
                }
                let mut acc = 0.0;
                cone_samples(axis, cos_max, ns, rot, |d| {
                    let c = n.dot(d);
                    if c > 0.0 {
                        acc += c * tree.transmittance(o, d, 0.0, dist - r, skip, stack);
                    }
                });
                e += light.color * (omega * acc / ns as f32);
            }
            LightKind::Dome { .. } => {
                let mut acc = Vec3::ZERO;
                cosine_samples(n, ns, rot, |d| {
                    acc += dome_radiance(light, dome_inv, d) * tree.transmittance(o, d, 0.0, f32::INFINITY, skip, stack);
                });
                e += acc * (PI / ns as f32);
            }
        }
    }
    e
}

/// See [`super::direct_lighting`].
pub fn direct_lighting(surfels: &mut Surfels, lights: &[Light], params: &GiParams) {
    let n_surfels = surfels.p.len();
    surfels.radiosity.clear();
    surfels.radiosity.resize(n_surfels, Vec3::ZERO);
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
    let lit: Vec<Vec3> = visit
        .par_iter()
        .map_init(Vec::new, |stack, &i| {
            let i = i as usize;
            let n = s.n[i].normalize_or_zero();
            if n == Vec3::ZERO || !s.p[i].is_finite() {
                return Vec3::ZERO;
            }
            let e = irradiance(&tree, lights, &domes, s.p[i], n, octree_index[i], params, hashed_angle(i), stack);
            s.albedo[i] * e / PI
        })
        .collect();
    let mut radiosity = vec![Vec3::ZERO; n_surfels];
    for (&i, v) in visit.iter().zip(lit) {
        radiosity[i as usize] = v;
    }
    surfels.radiosity = radiosity;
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
        .map_init(Vec::new, |stack, i| irradiance(&tree, lights, &domes, p[i], n[i].normalize_or_zero(), u32::MAX, params, hashed_angle(i), stack))
        .collect()
}
