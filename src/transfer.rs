//! Results on the hair itself: `ao` and `indirect` at every CV of every curve,
//! interpolated from the baked point cloud.
//!
//! Most hair shaders cannot look a point cloud up, but every renderer reads
//! primvars. [`transfer`] gives each control point of a hair prim a value
//! scattered from the cloud points near it, so the results can be written as
//! vertex primvars on the hair `BasisCurves` prim itself.
//!
//! # The kernel
//!
//! For a CV at `x`, the `k` nearest cloud points `p_1 .. p_k` (sorted by
//! (distance, index)) are found with the kd-tree of [`crate::spatial`];
//! `h = |x − p_k|`, the distance to the k-th. Each neighbour gets the compact
//! weight `c_i = (1 − (d_i/h)²)²` (Wendland-like: 1 at the CV, 0 at `h`). The
//! value is `Σ w_i v_i / Σ w_i` with
//!
//! - [`Kernel::Shepard`] (default): `w_i = c_i / d_i²`, the localised inverse
//!   distance weighting of Franke and Nielson (modified Shepard). It
//!   *interpolates*: a CV on a cloud point gets that point's value, and near a
//!   point the value tends to it.
//! - [`Kernel::Smooth`]: `w_i = c_i`. It *approximates*: it averages over the
//!   neighbourhood, smoothing the GI's per-point noise, and never reproduces a
//!   single point exactly.
//!
//! Both reproduce a constant field exactly (the weights are normalised) and a
//! linear one approximately. Because the k-th neighbour has weight 0, a point
//! entering or leaving the neighbour set as the CV moves does so with zero
//! weight: the result is continuous in the CV's position (up to ties at the
//! k-th distance).
//!
//! Degenerate cases: when the nearest neighbour is at distance 0, the CV gets
//! the mean of the coincident points (the limit of the Shepard weights; for
//! one point, its value). When every weight is 0 (all `k` neighbours at
//! the same distance `h`, including `k = 1`), the CV gets the nearest point's value
//! (the first in (distance, index) order). Sums are taken in f64 in neighbour
//! order, so the result does not depend on the thread count.
//!
//! # Which cloud points
//!
//! With [`TransferParams::same_prim`] (default), a CV looks only at the cloud
//! points of its own hair prim (two grooms that touch do not bleed into each
//! other); a prim without any cloud point of its own (all of them filtered or
//! faded away) falls back to the whole cloud, and is counted.
//!
//! # CVs deep inside the hair
//!
//! Only a fraction of the curves is baked and the filter drops interior
//! points, so a CV deep inside the hair volume has no cloud point near it: its
//! `k` nearest are surface points, and it gets their (interpolated) value. This
//! is the honest interpolation of what was computed; it under-estimates the
//! occlusion of deep CVs (the surface is more open than the inside), which the
//! report quantifies with the distance from each CV to its nearest cloud point
//! ([`TransferStats`]) and `docs/transfer.md` measures against ray-traced ground
//! truth.
//!
//! # Invalid curves
//!
//! CVs of curves that validation dropped still get a value where their
//! position is finite (it is interpolated like any other CV's, so a renderer
//! that draws them anyway sees a plausible value); a non-finite CV gets
//! `ao = 0` (open) and `indirect = 0`. Both are counted.

use glam::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::spatial::PointIndex;

/// The weighting of the `k` nearest cloud points (module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kernel {
    /// `(1 − (d/h)²)² / d²`: interpolating (modified Shepard).
    Shepard,
    /// `(1 − (d/h)²)²`: smoothing.
    Smooth,
}

/// Parameters of the transfer stage.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TransferParams {
    /// Cloud points per CV, in [1, 64] (8).
    pub k: usize,
    /// Weighting (shepard).
    pub kernel: Kernel,
    /// Only the cloud points of the CV's own hair prim (true).
    pub same_prim: bool,
}

impl Default for TransferParams {
    fn default() -> Self {
        Self { k: 8, kernel: Kernel::Shepard, same_prim: true }
    }
}

/// Upper bound of [`TransferParams::k`].
pub const MAX_K: usize = 64;

impl TransferParams {
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=MAX_K).contains(&self.k) {
            return Err(format!("transfer.k = {} is out of range: expected in [1, {MAX_K}]", self.k));
        }
        Ok(())
    }
}

/// The values known at the cloud points.
pub struct Cloud<'a> {
    /// Positions, local space.
    pub p: &'a [Vec3],
    /// Ambient occlusion per point.
    pub ao: &'a [f32],
    /// Indirect diffuse per point, when computed.
    pub indirect: Option<&'a [Vec3]>,
}

/// One hair prim's CVs.
pub struct Cvs<'a> {
    /// Control points, local space, at this frame.
    pub p: &'a [Vec3],
    /// Per CV: does it belong to a curve that validation kept?
    pub valid: &'a [bool],
}

/// Values at one prim's CVs, in CV order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CvValues {
    pub ao: Vec<f32>,
    pub indirect: Option<Vec<Vec3>>,
}

/// What the stage did, for the report.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct TransferStats {
    pub k: usize,
    pub kernel: Option<Kernel>,
    pub cloud_points: usize,
    pub cvs: usize,
    /// CVs of curves that validation dropped (interpolated where finite).
    pub invalid_curve_cvs: usize,
    /// CVs with a non-finite position: ao 0, indirect 0.
    pub non_finite_cvs: usize,
    /// CVs that sat on a cloud point (distance 0).
    pub coincident: usize,
    /// CVs whose weights were all 0 (took the nearest point's value).
    pub degenerate: usize,
    /// Prims without cloud points of their own that used the whole cloud.
    pub prims_using_whole_cloud: usize,
    /// Distance from a CV to its nearest cloud point, scene units: median, 90th
    /// percentile and maximum over the finite CVs (how deep inside the hair the
    /// CVs are relative to the filtered cloud).
    pub nearest_distance_median: f32,
    pub nearest_distance_p90: f32,
    pub nearest_distance_max: f32,
}

/// The result at one CV, plus what happened there.
struct CvOut {
    ao: f32,
    indirect: Vec3,
    nearest: f32,
    coincident: bool,
    degenerate: bool,
    finite: bool,
}

/// Interpolates one query point from its sorted neighbours `(index, d²)`.
fn interpolate(found: &[(u32, f32)], kernel: Kernel, ao: &[f32], indirect: Option<&[Vec3]>) -> (f32, Vec3, bool, bool) {
    let value = |i: u32| (ao[i as usize] as f64, indirect.map_or(glam::DVec3::ZERO, |v| v[i as usize].as_dvec3()));
    let (i0, d0) = found[0];
    if d0 == 0.0 {
        // On a cloud point: the mean of the coincident ones.
        let (mut sa, mut si, mut n) = (0.0f64, glam::DVec3::ZERO, 0usize);
        for &(i, d) in found.iter().take_while(|&&(_, d)| d == 0.0) {
            debug_assert_eq!(d, 0.0);
            let (a, c) = value(i);
            sa += a;
            si += c;
            n += 1;
        }
        let n = n as f64;
        return ((sa / n) as f32, (si / n).as_vec3(), true, false);
    }
    let h2 = found[found.len() - 1].1 as f64;
    let (mut sw, mut sa, mut si) = (0.0f64, 0.0f64, glam::DVec3::ZERO);
    for &(i, d2) in found {
        let d2 = d2 as f64;
        let t = 1.0 - d2 / h2;
        if t <= 0.0 {
            continue;
        }
        let c = t * t;
        let w = match kernel {
            Kernel::Shepard => c / d2,
            Kernel::Smooth => c,
        };
        let (a, col) = value(i);
        sw += w;
        sa += w * a;
        si += w * col;
    }
    if !(sw > 0.0) || !sw.is_finite() {
        let (a, c) = value(i0);
        return (a as f32, c.as_vec3(), false, true);
    }
    ((sa / sw) as f32, (si / sw).as_vec3(), false, false)
}

/// `ao` (and `indirect`) at every CV of every prim.
///
/// `cloud_prim[i]` names the prim of cloud point `i` with the same numbers as
/// `prims[j].0`. Prims come back in the order given. An empty cloud gives
/// `None`: there is nothing to interpolate from.
pub fn transfer(
    cloud: &Cloud<'_>,
    cloud_prim: &[u32],
    prims: &[(u32, Cvs<'_>)],
    params: &TransferParams,
) -> Option<(Vec<CvValues>, TransferStats)> {
    assert_eq!(cloud.p.len(), cloud.ao.len(), "one ao per cloud point");
    assert_eq!(cloud.p.len(), cloud_prim.len(), "one prim per cloud point");
    if let Some(ind) = cloud.indirect {
        assert_eq!(ind.len(), cloud.p.len(), "one indirect per cloud point");
    }
    let whole = PointIndex::new(cloud.p);
    if whole.is_empty() {
        return None;
    }
    let mut stats = TransferStats {
        k: params.k,
        kernel: Some(params.kernel),
        cloud_points: whole.len(),
        ..Default::default()
    };
    let mut nearest_all = Vec::new();
    let mut out = Vec::with_capacity(prims.len());
    for (prim, cvs) in prims {
        assert_eq!(cvs.p.len(), cvs.valid.len(), "one validity flag per CV");
        // The prim's own points, with their indices into the cloud.
        let own: Option<(PointIndex, Vec<u32>)> = if params.same_prim {
            let rows: Vec<u32> = (0..cloud_prim.len() as u32).filter(|&r| cloud_prim[r as usize] == *prim).collect();
            let pts: Vec<Vec3> = rows.iter().map(|&r| cloud.p[r as usize]).collect();
            let index = PointIndex::new(&pts);
            if index.is_empty() {
                stats.prims_using_whole_cloud += 1;
                None
            } else {
                Some((index, rows))
            }
        } else {
            None
        };
        let results: Vec<CvOut> = cvs
            .p
            .par_iter()
            .map(|&x| {
                if !x.is_finite() {
                    return CvOut { ao: 0.0, indirect: Vec3::ZERO, nearest: f32::NAN, coincident: false, degenerate: false, finite: false };
                }
                let found = match &own {
                    Some((index, rows)) => {
                        let mut f = index.nearest_n(x, params.k);
                        // Back to cloud indices; the order (distance, local index)
                        // is the order of the cloud rows too (rows ascend).
                        for e in f.iter_mut() {
                            e.0 = rows[e.0 as usize];
                        }
                        f
                    }
                    None => whole.nearest_n(x, params.k),
                };
                let (ao, indirect, coincident, degenerate) = interpolate(&found, params.kernel, cloud.ao, cloud.indirect);
                CvOut { ao, indirect, nearest: found[0].1.sqrt(), coincident, degenerate, finite: true }
            })
            .collect();
        stats.cvs += results.len();
        stats.invalid_curve_cvs += cvs.valid.iter().filter(|v| !**v).count();
        for r in &results {
            stats.non_finite_cvs += usize::from(!r.finite);
            stats.coincident += usize::from(r.coincident);
            stats.degenerate += usize::from(r.degenerate);
            if r.finite {
                nearest_all.push(r.nearest);
            }
        }
        out.push(CvValues {
            ao: results.iter().map(|r| r.ao).collect(),
            indirect: cloud.indirect.map(|_| results.iter().map(|r| r.indirect).collect()),
        });
    }
    if !nearest_all.is_empty() {
        nearest_all.sort_unstable_by(f32::total_cmp);
        let at = |q: f64| nearest_all[((nearest_all.len() - 1) as f64 * q).round() as usize];
        stats.nearest_distance_median = at(0.5);
        stats.nearest_distance_p90 = at(0.9);
        stats.nearest_distance_max = at(1.0);
    }
    Some((out, stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spatial::tests::random_points;

    fn run(cloud_p: &[Vec3], ao: &[f32], ind: Option<&[Vec3]>, cvs: &[Vec3], params: &TransferParams) -> (CvValues, TransferStats) {
        let cloud = Cloud { p: cloud_p, ao, indirect: ind };
        let prim = vec![0u32; cloud_p.len()];
        let valid = vec![true; cvs.len()];
        let (mut v, s) = transfer(&cloud, &prim, &[(0, Cvs { p: cvs, valid: &valid })], params).unwrap();
        (v.remove(0), s)
    }

    fn both_kernels() -> [TransferParams; 2] {
        [TransferParams::default(), TransferParams { kernel: Kernel::Smooth, ..Default::default() }]
    }

    #[test]
    fn constant_field_is_reproduced_exactly() {
        let cloud = random_points(500, 1);
        let ao = vec![0.375f32; cloud.len()];
        let ind = vec![Vec3::new(0.25, 0.5, 0.125); cloud.len()];
        let cvs = random_points(300, 2);
        for params in both_kernels() {
            let (v, _) = run(&cloud, &ao, Some(&ind), &cvs, &params);
            assert!(v.ao.iter().all(|&a| a == 0.375), "{:?}", params.kernel);
            assert!(v.indirect.unwrap().iter().all(|&c| c == Vec3::new(0.25, 0.5, 0.125)));
        }
    }

    #[test]
    fn linear_field_is_reproduced_approximately() {
        // A dense cloud in the unit cube; CVs well inside it.
        let cloud: Vec<Vec3> = random_points(20_000, 3);
        let f = |p: Vec3| 0.5 + 0.2 * p.x - 0.1 * p.y + 0.15 * p.z;
        let ao: Vec<f32> = cloud.iter().map(|&p| f(p)).collect();
        let cvs: Vec<Vec3> = random_points(500, 4).into_iter().map(|p| p * 0.8).collect();
        for params in both_kernels() {
            let (v, _) = run(&cloud, &ao, None, &cvs, &params);
            let err: Vec<f32> = cvs.iter().zip(&v.ao).map(|(&p, &a)| (a - f(p)).abs()).collect();
            let max = err.iter().cloned().fold(0.0, f32::max);
            let mean = err.iter().sum::<f32>() / err.len() as f32;
            // The field varies by about 0.45 over the cube; neighbour spacing is
            // about 0.07, so a kernel without linear precision is off by a
            // fraction of 0.45 x 0.07 / 2.
            assert!(max < 0.02 && mean < 0.005, "{:?}: max {max}, mean {mean}", params.kernel);
            // And it is not the constant: the nearest-neighbour-free mean would be far off.
            assert!(cvs.iter().zip(&v.ao).any(|(&p, &a)| (a - 0.5).abs() > 0.1 && (a - f(p)).abs() < 0.02));
        }
    }

    #[test]
    fn a_cv_on_a_cloud_point_gets_its_value() {
        let cloud = random_points(200, 5);
        let ao: Vec<f32> = (0..cloud.len()).map(|i| (i as f32 * 0.618).fract()).collect();
        let ind: Vec<Vec3> = ao.iter().map(|&a| Vec3::new(a, 1.0 - a, 0.5 * a)).collect();
        let cvs: Vec<Vec3> = cloud.iter().step_by(7).copied().collect();
        let (v, s) = run(&cloud, &ao, Some(&ind), &cvs, &TransferParams::default());
        let ind_out = v.indirect.unwrap();
        for (j, i) in (0..cloud.len()).step_by(7).enumerate() {
            assert_eq!(v.ao[j], ao[i]);
            assert_eq!(ind_out[j], ind[i]);
        }
        assert_eq!(s.coincident, cvs.len());
        // Shepard tends to the point's value next to it.
        let near: Vec<Vec3> = cvs.iter().map(|&p| p + Vec3::splat(1e-4)).collect();
        let (w, _) = run(&cloud, &ao, None, &near, &TransferParams::default());
        for (j, i) in (0..cloud.len()).step_by(7).enumerate() {
            assert!((w.ao[j] - ao[i]).abs() < 1e-3, "{} vs {}", w.ao[j], ao[i]);
        }
    }

    #[test]
    fn coincident_points_give_no_nan() {
        // Many cloud points at one place, with different values; CVs on, near and far from it.
        let mut cloud = vec![Vec3::new(0.1, 0.2, 0.3); 100];
        let mut ao: Vec<f32> = (0..100).map(|i| i as f32 / 99.0).collect();
        cloud.push(Vec3::new(0.9, 0.9, 0.9));
        ao.push(0.25);
        let cvs = vec![Vec3::new(0.1, 0.2, 0.3), Vec3::new(0.1, 0.2, 0.31), Vec3::new(-5.0, 3.0, 2.0), Vec3::new(0.9, 0.9, 0.9)];
        for params in [TransferParams::default(), TransferParams { k: 1, ..Default::default() }, TransferParams { kernel: Kernel::Smooth, k: 3, ..Default::default() }] {
            let (v, s) = run(&cloud, &ao, None, &cvs, &params);
            assert!(v.ao.iter().all(|a| a.is_finite() && (0.0..=1.0).contains(a)), "{params:?}: {:?}", v.ao);
            // Off the pile, the k nearest are all coincident at distance h: all
            // weights 0, so the nearest point's value.
            assert_eq!(s.degenerate, 2, "{s:?}");
            // One of the pile's values (which of the tied points the tree returns is its own choice).
            assert!(((v.ao[1] * 99.0).round() - v.ao[1] * 99.0).abs() < 1e-4, "{}", v.ao[1]);
            assert_eq!(v.ao[3], 0.25);
        }
        // On the pile, with k larger than the pile: the mean of the coincident points.
        let pile = vec![Vec3::new(0.1, 0.2, 0.3); 11];
        let pile_ao: Vec<f32> = (0..11).map(|i| i as f32 / 10.0).collect();
        let (v, s) = run(&pile, &pile_ao, None, &cvs[..1], &TransferParams { k: 64, ..Default::default() });
        assert!((v.ao[0] - 0.5).abs() < 1e-6, "{}", v.ao[0]);
        assert_eq!(s.coincident, 1);
    }

    #[test]
    fn non_finite_and_invalid_cvs_are_counted() {
        let cloud = random_points(50, 6);
        let ao = vec![0.5f32; 50];
        let cvs = vec![Vec3::ZERO, Vec3::new(f32::NAN, 0.0, 0.0), Vec3::new(0.1, 0.0, 0.0)];
        let valid = vec![true, false, false];
        let prim = vec![0u32; 50];
        let (v, s) = transfer(&Cloud { p: &cloud, ao: &ao, indirect: None }, &prim, &[(0, Cvs { p: &cvs, valid: &valid })], &TransferParams::default()).unwrap();
        assert_eq!(v[0].ao, vec![0.5, 0.0, 0.5]);
        assert_eq!((s.invalid_curve_cvs, s.non_finite_cvs, s.cvs), (2, 1, 3));
        assert!(v[0].indirect.is_none());
    }

    #[test]
    fn same_prim_keeps_prims_apart_and_falls_back() {
        // Prim 0 at x = 0 with ao 0.1; prim 1 at x = 1 with ao 0.9; prim 2 has no points.
        let mut cloud = Vec::new();
        let mut ao = Vec::new();
        let mut prim = Vec::new();
        for (k, p) in random_points(200, 7).into_iter().enumerate() {
            let side = (k % 2) as u32;
            cloud.push(p * 0.1 + Vec3::X * side as f32);
            ao.push(if side == 0 { 0.1 } else { 0.9 });
            prim.push(side);
        }
        let x = [Vec3::new(0.95, 0.0, 0.0)];
        let valid = [true];
        let prims = [(0, Cvs { p: &x, valid: &valid }), (1, Cvs { p: &x, valid: &valid }), (2, Cvs { p: &x, valid: &valid })];
        let c = Cloud { p: &cloud, ao: &ao, indirect: None };
        let (v, s) = transfer(&c, &prim, &prims, &TransferParams::default()).unwrap();
        assert!((v[0].ao[0] - 0.1).abs() < 1e-6);
        assert!((v[1].ao[0] - 0.9).abs() < 1e-6);
        assert!((v[2].ao[0] - 0.9).abs() < 1e-6, "whole cloud: prim 1's points are nearest");
        assert_eq!(s.prims_using_whole_cloud, 1);
        let (v, s) = transfer(&c, &prim, &prims, &TransferParams { same_prim: false, ..Default::default() }).unwrap();
        assert!((v[0].ao[0] - 0.9).abs() < 1e-6);
        assert_eq!(s.prims_using_whole_cloud, 0);
    }

    #[test]
    fn empty_cloud_gives_none() {
        let x = [Vec3::ZERO];
        let valid = [true];
        assert!(transfer(&Cloud { p: &[], ao: &[], indirect: None }, &[], &[(0, Cvs { p: &x, valid: &valid })], &TransferParams::default()).is_none());
    }

    #[test]
    fn deterministic_across_thread_counts() {
        let cloud = random_points(5000, 8);
        let ao: Vec<f32> = cloud.iter().map(|p| (p.x * 3.0).sin() * 0.5 + 0.5).collect();
        let ind: Vec<Vec3> = cloud.iter().map(|p| p.abs()).collect();
        let cvs = random_points(20_000, 9);
        let go = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| run(&cloud, &ao, Some(&ind), &cvs, &TransferParams::default()))
        };
        let (a, sa) = go(1);
        let (b, sb) = go(2);
        assert_eq!(sa, sb);
        assert_eq!(a.ao.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), b.ao.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
        assert_eq!(a.indirect, b.indirect);
    }

    /// Time per million CVs (`cargo test --release -p hairgi --lib -- --ignored
    /// transfer_timing --nocapture`): 150 000 cloud points, 1 000 000 CVs in the
    /// same unit cube, one prim, default parameters.
    #[test]
    #[ignore]
    fn transfer_timing() {
        let cloud = random_points(150_000, 10);
        let ao: Vec<f32> = cloud.iter().map(|p| p.x * 0.5 + 0.5).collect();
        let ind: Vec<Vec3> = cloud.iter().map(|p| p.abs()).collect();
        let cvs = random_points(1_000_000, 11);
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let t0 = std::time::Instant::now();
            let (v, _) = pool.install(|| run(&cloud, &ao, Some(&ind), &cvs, &TransferParams::default()));
            println!("transfer: {} CVs from {} points, {threads} thread(s): {:.3} s", v.ao.len(), cloud.len(), t0.elapsed().as_secs_f64());
        }
    }

    #[test]
    fn k_is_validated() {
        assert!(TransferParams { k: 0, ..Default::default() }.validate().is_err());
        assert!(TransferParams { k: MAX_K + 1, ..Default::default() }.validate().is_err());
        assert!(TransferParams::default().validate().is_ok());
    }
}
