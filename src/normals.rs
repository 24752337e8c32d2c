//! Normals from the filter's field: each kept point's normal is its field
//! direction (section 4 of the *Tangled* poster: "we use the vectors computed in
//! the previous step as normals associated with the hair points").
//!
//! The input is the *normalised* field of [`crate::filter::FilterOutput::field`]:
//! V(p) / Σw, the weighted mean push direction, whose length lies in [0, 1]
//! (0: the pushes cancel, 1: every neighbour lies exactly on one side along one
//! line). Because it is dimensionless, a single tolerance
//! ([`DEGENERATE_FIELD_LENGTH`]) tells "no direction" for any scene scale.
//!
//! ## The degenerate case
//!
//! A field shorter than [`DEGENERATE_FIELD_LENGTH`] has no usable direction. It
//! gets [`DEGENERATE_NORMAL`] (+Y) and is counted. This happens to:
//! - an isolated point (no neighbour within R): its field is exactly zero;
//! - the inner points of a single straight, evenly sampled strand: the pushes
//!   from either side cancel, so V is zero up to rounding, *not* a perpendicular
//!   of the strand (a line has no preferred perpendicular). The strand's two end
//!   points do have a field, along the strand and outwards, and get that.
//!   (The filter keeps such points: a line is not a volume, so they are never
//!   "interior"; see `filter::FilterParams::volume_threshold`.)
//! - a point whose neighbours are all coincident with it.

// `!(x > y)` comparisons are deliberate: they also reject NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use glam::Vec3;

/// Field length (normalised field, dimensionless) below which a point has no
/// direction. The normalised field of a straight strand of f32 points cancels
/// to ~1e-6; the smallest length with a meaningful direction is ~1e-2.
pub const DEGENERATE_FIELD_LENGTH: f32 = 1e-4;

/// The normal a degenerate point gets: +Y, the up axis of a Y-up USD stage, so
/// that an isolated point or strand faces the sky rather than the ground in AO.
pub const DEGENERATE_NORMAL: Vec3 = Vec3::Y;

/// Unit normals from the normalised field, and the number of degenerate points.
///
/// `normal[i]` is `field[i] / |field[i]|`, unit length (within f32 rounding),
/// or [`DEGENERATE_NORMAL`] when `|field[i]| < DEGENERATE_FIELD_LENGTH` or the
/// field is not finite. Never NaN.
///
/// ```
/// use glam::Vec3;
/// let (n, n_degenerate) = hairgi::normals::normals(&[Vec3::new(0.0, 0.0, 0.5), Vec3::ZERO]);
/// assert_eq!(n, vec![Vec3::Z, hairgi::normals::DEGENERATE_NORMAL]);
/// assert_eq!(n_degenerate, 1);
/// ```
pub fn normals(field: &[Vec3]) -> (Vec<Vec3>, usize) {
    let mut n_degenerate = 0;
    let out = field
        .iter()
        .map(|&v| match normal(v) {
            Some(n) => n,
            None => {
                n_degenerate += 1;
                DEGENERATE_NORMAL
            }
        })
        .collect();
    (out, n_degenerate)
}

/// The unit direction of one field value, `None` when degenerate.
pub fn normal(v: Vec3) -> Option<Vec3> {
    if !v.is_finite() {
        return None;
    }
    // Length in f64: a tiny field's squared length must not underflow.
    let length = v.as_dvec3().length();
    if !(length >= DEGENERATE_FIELD_LENGTH as f64) {
        return None;
    }
    Some((v.as_dvec3() / length).as_vec3())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_length_and_direction() {
        let field = [
            Vec3::new(3.0, 4.0, 0.0) * 0.1,
            Vec3::new(-1e-3, 0.0, 0.0),
            Vec3::new(0.2, -0.2, 0.2),
        ];
        let (n, n_degenerate) = normals(&field);
        assert_eq!(n_degenerate, 0);
        for (n, v) in n.iter().zip(field) {
            assert!((n.length() - 1.0).abs() < 1e-6);
            assert!(n.dot(v.normalize()) > 1.0 - 1e-6);
        }
    }

    #[test]
    fn degenerate_gets_fallback_never_nan() {
        let field = [
            Vec3::ZERO,
            Vec3::splat(1e-6),
            Vec3::new(f32::NAN, 1.0, 0.0),
            Vec3::new(f32::INFINITY, 0.0, 0.0),
            Vec3::splat(f32::MIN_POSITIVE),
        ];
        let (n, n_degenerate) = normals(&field);
        assert_eq!(n_degenerate, field.len());
        assert!(n.iter().all(|&n| n == DEGENERATE_NORMAL));
    }

    #[test]
    fn threshold_is_the_boundary() {
        assert!(normal(Vec3::X * DEGENERATE_FIELD_LENGTH * 1.01).is_some());
        assert!(normal(Vec3::X * DEGENERATE_FIELD_LENGTH * 0.99).is_none());
    }
}
