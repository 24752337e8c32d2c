//! The field's pair loop in AVX vector registers (x86-64).
//!
//! [`sum_runs_avx2`] is `FieldContext::sum_runs` (the portable lane loop,
//! `sum_run` per run, skipping groups of four pairs all beyond R) written
//! with the 4-lane f64 intrinsics: lane l of every register is lane l of
//! that loop, and each lane goes through the same IEEE operations in the
//! same order (no fused multiply-add), so the sums have the same bits
//! (tested against the portable loop). The portable loop left the square
//! root, the division and the masks to the compiler, which did them one
//! lane at a time; and each run's lanes are added up here four sums at a
//! time (a 4 × 4 transpose), in the portable loop's order.

use super::field::LANES;
use glam::{DVec3, Vec3};
use std::arch::x86_64::*;
use std::ops::Range;

/// The body of [`sum_runs_avx2`] and [`sum_runs_avx512`] (a macro, not a
/// function or a closure: each must be compiled for its own instruction set).
macro_rules! sum_runs_body { ($pos:ident, $runs:ident, $x:ident, $inv_rn:ident, $inv_rn_sq:ident) => {{
    let (pos, runs, x, inv_rn, inv_rn_sq): (&[Vec3], &[Range<usize>], DVec3, f64, f64) = ($pos, $runs, $x, $inv_rn, $inv_rn_sq);
    // SAFETY (the whole body): the CPU has the instruction set (the
    // caller's contract); stores go to arrays of the right size.
    unsafe {
        let zero = _mm256_setzero_pd();
        let one = _mm256_set1_pd(1.0);
        let v_inv_rn = _mm256_set1_pd(inv_rn);
        let v_inv_rn_sq = _mm256_set1_pd(inv_rn_sq);
        let (px, py, pz) = (_mm256_set1_pd(x.x), _mm256_set1_pd(x.y), _mm256_set1_pd(x.z));
        let all_lanes = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
        // The sums over all runs, four to a register (the 20th unused).
        let mut sums = [zero; 5];
        let mut count = _mm256_setzero_si256();
        for run in runs {
            let run = &pos[run.clone()];
            // Per lane, as `sum_run`'s `acc`: V (3), W, M (6), ∂V/∂p (6), ∂W/∂p (3).
            let mut a = [zero; 20];
            let chunks = run.chunks_exact(LANES);
            let tail = chunks.remainder();
            macro_rules! group { ($q:expr, $lanes:expr) => {{
                let q: &[Vec3; LANES] = $q;
                let lanes: __m256d = $lanes;
                // Relative to p and in f64: exact differences of f32 positions.
                let dx = _mm256_sub_pd(px, _mm256_cvtps_pd(_mm_set_ps(q[3].x, q[2].x, q[1].x, q[0].x)));
                let dy = _mm256_sub_pd(py, _mm256_cvtps_pd(_mm_set_ps(q[3].y, q[2].y, q[1].y, q[0].y)));
                let dz = _mm256_sub_pd(pz, _mm256_cvtps_pd(_mm_set_ps(q[3].z, q[2].z, q[1].z, q[0].z)));
                let len_sq = _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(dx, dx), _mm256_mul_pd(dy, dy)), _mm256_mul_pd(dz, dz));
                let r_sq = _mm256_mul_pd(len_sq, v_inv_rn_sq);
                let inside = _mm256_and_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(r_sq, one), lanes);
                // Four pairs beyond R would add only zeros (see `sum_lanes`).
                if _mm256_movemask_pd(inside) != 0 {
                    count = _mm256_sub_epi64(count, _mm256_castpd_si256(inside));
                    // Coincident (r = 0): w = 0, no direction.
                    let on = _mm256_and_pd(inside, _mm256_cmp_pd::<_CMP_GT_OQ>(len_sq, zero));
                    let mask = _mm256_and_pd(on, one);
                    let t = _mm256_mul_pd(_mm256_sub_pd(one, r_sq), mask);
                    let inv_len = _mm256_div_pd(mask, _mm256_sqrt_pd(_mm256_blendv_pd(one, len_sq, on)));
                    let t2_r = _mm256_mul_pd(_mm256_mul_pd(t, t), v_inv_rn);
                    let wm = _mm256_mul_pd(t2_r, inv_len);
                    macro_rules! add { ($k:expr, $v:expr) => { a[$k] = _mm256_add_pd(a[$k], $v) }; }
                    add!(0, _mm256_mul_pd(dx, t2_r));
                    add!(1, _mm256_mul_pd(dy, t2_r));
                    add!(2, _mm256_mul_pd(dz, t2_r));
                    add!(3, _mm256_mul_pd(len_sq, wm));
                    let (wx, wy) = (_mm256_mul_pd(wm, dx), _mm256_mul_pd(wm, dy));
                    add!(4, _mm256_mul_pd(wx, dx));
                    add!(5, _mm256_mul_pd(wy, dy));
                    add!(6, _mm256_mul_pd(_mm256_mul_pd(wm, dz), dz));
                    add!(7, _mm256_mul_pd(wx, dy));
                    add!(8, _mm256_mul_pd(wx, dz));
                    add!(9, _mm256_mul_pd(wy, dz));
                    if GRADIENTS {
                        let b = _mm256_mul_pd(_mm256_mul_pd(_mm256_mul_pd(_mm256_set1_pd(4.0), t), v_inv_rn_sq), v_inv_rn);
                        let (bx, by) = (_mm256_mul_pd(b, dx), _mm256_mul_pd(b, dy));
                        add!(10, _mm256_sub_pd(t2_r, _mm256_mul_pd(bx, dx)));
                        add!(11, _mm256_sub_pd(t2_r, _mm256_mul_pd(by, dy)));
                        add!(12, _mm256_sub_pd(t2_r, _mm256_mul_pd(_mm256_mul_pd(b, dz), dz)));
                        a[13] = _mm256_sub_pd(a[13], _mm256_mul_pd(bx, dy));
                        a[14] = _mm256_sub_pd(a[14], _mm256_mul_pd(bx, dz));
                        a[15] = _mm256_sub_pd(a[15], _mm256_mul_pd(by, dz));
                        let five_r_sq = _mm256_mul_pd(_mm256_set1_pd(5.0), r_sq);
                        let g = _mm256_mul_pd(_mm256_mul_pd(_mm256_mul_pd(t, _mm256_sub_pd(one, five_r_sq)), v_inv_rn), inv_len);
                        add!(16, _mm256_mul_pd(dx, g));
                        add!(17, _mm256_mul_pd(dy, g));
                        add!(18, _mm256_mul_pd(dz, g));
                    }
                }
            }}; }
            for chunk in chunks {
                group!(chunk.try_into().expect("a chunk of LANES"), all_lanes);
            }
            if !tail.is_empty() {
                let mut q = [Vec3::ZERO; LANES];
                q[..tail.len()].copy_from_slice(tail);
                let used = _mm256_cmpgt_epi64(_mm256_set1_epi64x(tail.len() as i64), _mm256_set_epi64x(3, 2, 1, 0));
                group!(&q, _mm256_castsi256_pd(used));
            }
            // The run's sums, four at a time: lane 0 + lane 1 + lane 2 +
            // lane 3 from 0, as `sum_run`'s fold, then into the totals.
            for (k, total) in sums.iter_mut().enumerate().take(if GRADIENTS { 5 } else { 3 }) {
                let [r0, r1, r2, r3] = [a[4 * k], a[4 * k + 1], a[4 * k + 2], a[4 * k + 3]];
                let (lo01, hi01) = (_mm256_unpacklo_pd(r0, r1), _mm256_unpackhi_pd(r0, r1));
                let (lo23, hi23) = (_mm256_unpacklo_pd(r2, r3), _mm256_unpackhi_pd(r2, r3));
                let lane0 = _mm256_permute2f128_pd::<0x20>(lo01, lo23);
                let lane1 = _mm256_permute2f128_pd::<0x20>(hi01, hi23);
                let lane2 = _mm256_permute2f128_pd::<0x31>(lo01, lo23);
                let lane3 = _mm256_permute2f128_pd::<0x31>(hi01, hi23);
                let run_sum = _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(_mm256_add_pd(zero, lane0), lane1), lane2), lane3);
                *total = _mm256_add_pd(*total, run_sum);
            }
        }
        let mut out = [0.0f64; 20];
        for (k, total) in sums.iter().enumerate() {
            _mm256_storeu_pd(out[4 * k..].as_mut_ptr(), *total);
        }
        let mut c = [0i64; LANES];
        _mm256_storeu_si256(c.as_mut_ptr().cast(), count);
        (out, c.iter().sum::<i64>() as u32)
    }
}}; }

/// The field sums of the points of `runs` (ranges of `pos`) on the point
/// at `x`, as `FieldContext::sum_runs` adds them into a sample: V (3), W,
/// M (6), then with `GRADIENTS` ∂V/∂p (6) and ∂W/∂p (3), then one unused;
/// and the points within R (`inv_rn` = 1 / R, `inv_rn_sq` = 1 / R²).
///
/// # Safety
/// The CPU must have AVX2.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn sum_runs_avx2<const GRADIENTS: bool>(
    pos: &[Vec3],
    runs: &[Range<usize>],
    x: DVec3,
    inv_rn: f64,
    inv_rn_sq: f64,
) -> ([f64; 20], u32) {
    sum_runs_body!(pos, runs, x, inv_rn, inv_rn_sq)
}

/// [`sum_runs_avx2`] compiled for AVX-512 as well: the same instructions on
/// 256-bit registers, but 32 of them rather than 16, for the 19 sums and
/// the temporaries.
///
/// # Safety
/// The CPU must have AVX2, AVX-512F and AVX-512VL.
#[target_feature(enable = "avx2,avx512f,avx512vl")]
pub(super) unsafe fn sum_runs_avx512<const GRADIENTS: bool>(
    pos: &[Vec3],
    runs: &[Range<usize>],
    x: DVec3,
    inv_rn: f64,
    inv_rn_sq: f64,
) -> ([f64; 20], u32) {
    sum_runs_body!(pos, runs, x, inv_rn, inv_rn_sq)
}
