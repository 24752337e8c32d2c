//! The field's pair loop in AVX vector registers (x86-64).
//!
//! [`sum_run`] is `FieldContext::sum_run`'s lane loop written with the
//! 4-lane f64 intrinsics: lane l of every register is lane l of that loop,
//! and each lane goes through the same IEEE operations in the same order
//! (no fused multiply-add), so the sums have the same bits (tested against
//! the portable loop). The portable loop leaves the square root, the
//! division and the masks to the compiler, which did them one lane at a time.

use super::LANES;
use glam::{DVec3, Vec3};
use std::arch::x86_64::*;

/// The body of [`sum_run`] and [`sum_run_avx512`] (a macro: each is
/// compiled for its own instruction set).
macro_rules! sum_run_body { ($acc:ident, $n:ident, $x:ident, $run:ident, $inv_rn:ident, $inv_rn_sq:ident) => {{
    let (acc, n, x, run, inv_rn, inv_rn_sq) = ($acc, $n, $x, $run, $inv_rn, $inv_rn_sq);
    // SAFETY (the whole body): AVX2 is there (the caller's contract); loads
    // and stores go through arrays of the right size.
    unsafe {
        let zero = _mm256_setzero_pd();
        let one = _mm256_set1_pd(1.0);
        let v_inv_rn = _mm256_set1_pd(inv_rn);
        let v_inv_rn_sq = _mm256_set1_pd(inv_rn_sq);
        let (px, py, pz) = (_mm256_set1_pd(x.x), _mm256_set1_pd(x.y), _mm256_set1_pd(x.z));
        let mut a = [zero; 19];
        let mut count = _mm256_setzero_si256();
        let all_lanes = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
        let chunks = run.chunks_exact(LANES);
        let tail = chunks.remainder();
        // A macro, not a closure: the body must be compiled for AVX2 too.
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
            if !SKIP || _mm256_movemask_pd(inside) != 0 {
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
            let used = _mm256_castsi256_pd(_mm256_cmpgt_epi64(_mm256_set1_epi64x(tail.len() as i64), _mm256_set_epi64x(3, 2, 1, 0)));
            group!(&q, used);
        }
        let used = if GRADIENTS { 19 } else { 10 };
        for (out, v) in acc.iter_mut().zip(&a).take(used) {
            _mm256_storeu_pd(out.as_mut_ptr(), *v);
        }
        let mut c = [0i64; LANES];
        _mm256_storeu_si256(c.as_mut_ptr().cast(), count);
        for (n, c) in n.iter_mut().zip(c) {
            *n += c as u32;
        }
    }
}}; }

/// Writes into `acc` the per-lane sums of one run: V (3), W, M (6), then
/// with `GRADIENTS` ∂V/∂p (6) and ∂W/∂p (3), as `FieldContext::sum_run`'s
/// lane loop; and adds to `n` per lane the points within R (`inv_rn_sq` =
/// 1 / R²).
///
/// # Safety
/// The CPU must have AVX2.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn sum_run<const GRADIENTS: bool, const SKIP: bool>(
    acc: &mut [[f64; LANES]; 19],
    n: &mut [u32; LANES],
    x: DVec3,
    run: &[Vec3],
    inv_rn: f64,
    inv_rn_sq: f64,
) {
    sum_run_body!(acc, n, x, run, inv_rn, inv_rn_sq)
}

/// [`sum_run`] compiled for AVX-512 as well: the same instructions on the
/// 256-bit registers, but 32 of them rather than 16, so that the 19 sums and
/// the temporaries stay in registers.
///
/// # Safety
/// The CPU must have AVX2, AVX-512F and AVX-512VL.
#[target_feature(enable = "avx2,avx512f,avx512vl")]
pub(super) unsafe fn sum_run_avx512<const GRADIENTS: bool, const SKIP: bool>(
    acc: &mut [[f64; LANES]; 19],
    n: &mut [u32; LANES],
    x: DVec3,
    run: &[Vec3],
    inv_rn: f64,
    inv_rn_sq: f64,
) {
    sum_run_body!(acc, n, x, run, inv_rn, inv_rn_sq)
}


