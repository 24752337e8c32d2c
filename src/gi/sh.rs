//! Real spherical harmonics of order 2 (9 coefficients), as Christensen 2008 §4
//! uses for the projected area and the emitted power of an octree node.

use glam::Vec3;

/// Number of coefficients for bands 0, 1, 2.
pub const N_COEFFS: usize = 9;

/// The 9 real SH basis functions at unit direction `d`.
#[inline]
pub fn basis(d: Vec3) -> [f32; N_COEFFS] {
    let (x, y, z) = (d.x, d.y, d.z);
    [
        0.282_094_8,
        0.488_602_5 * y,
        0.488_602_5 * z,
        0.488_602_5 * x,
        1.092_548_4 * x * y,
        1.092_548_4 * y * z,
        0.315_391_57 * (3.0 * z * z - 1.0),
        1.092_548_4 * x * z,
        0.546_274_2 * (x * x - y * y),
    ]
}

/// Band of coefficient `i`.
const BAND: [usize; N_COEFFS] = [0, 1, 1, 1, 2, 2, 2, 2, 2];

/// Funk–Hecke factors of the clamped cosine `max(0, n·d)`: π, 2π/3, π/4.
const ONE_SIDED: [f32; 3] = [std::f32::consts::PI, 2.0 * std::f32::consts::PI / 3.0, std::f32::consts::PI / 4.0];
/// Funk–Hecke factors of `|n·d|`: 2π, 0, π/2.
const TWO_SIDED: [f32; 3] = [2.0 * std::f32::consts::PI, 0.0, std::f32::consts::PI / 2.0];

/// SH coefficients of `area · max(0, n·d)` (one-sided) or `area · |n·d|`
/// (two-sided): the projected area of a disc of normal `n` seen from direction `d`.
#[inline]
pub fn projected_area(n: Vec3, area: f32, two_sided: bool) -> [f32; N_COEFFS] {
    let y = basis(n);
    let lambda = if two_sided { &TWO_SIDED } else { &ONE_SIDED };
    let mut c = [0.0; N_COEFFS];
    for i in 0..N_COEFFS {
        c[i] = area * lambda[BAND[i]] * y[i];
    }
    c
}

/// Evaluates coefficients `c` at direction `d`.
#[inline]
pub fn eval(c: &[f32; N_COEFFS], y: &[f32; N_COEFFS]) -> f32 {
    let mut s = 0.0;
    for i in 0..N_COEFFS {
        s += c[i] * y[i];
    }
    s
}

/// Evaluates colour coefficients `c` at the basis values `y`.
#[inline]
pub fn eval3(c: &[Vec3; N_COEFFS], y: &[f32; N_COEFFS]) -> Vec3 {
    let mut s = Vec3::ZERO;
    for i in 0..N_COEFFS {
        s += c[i] * y[i];
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clamped_cosine_is_reproduced_roughly() {
        // Order-2 SH of max(0, cos) is exact at cos = 1 within 10% and ≈0 far behind.
        let n = Vec3::new(0.3, -0.5, 0.8).normalize();
        let c = projected_area(n, 2.0, false);
        let front = eval(&c, &basis(n));
        let back = eval(&c, &basis(-n));
        assert!((front - 2.0).abs() < 0.2, "front {front}");
        assert!(back.abs() < 0.2, "back {back}");
        let c2 = projected_area(n, 2.0, true);
        assert!((eval(&c2, &basis(-n)) - eval(&c2, &basis(n))).abs() < 1e-5);
    }
}
