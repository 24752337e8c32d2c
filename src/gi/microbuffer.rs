//! The micro-buffer: a world-aligned raster cube of `res × res` pixels per face
//! around a receiver (Christensen 2008 §5). Each pixel knows its direction and
//! solid angle; the receiver weights them by the cosine to its normal.

use glam::Vec3;

/// cos and sin of 16 angles evenly spaced around the circle.
const CIRCLE_16: [(f32, f32); 16] = [
    (1.0, 0.0),
    (0.923_879_5, 0.382_683_43),
    (0.707_106_77, 0.707_106_77),
    (0.382_683_43, 0.923_879_5),
    (0.0, 1.0),
    (-0.382_683_43, 0.923_879_5),
    (-0.707_106_77, 0.707_106_77),
    (-0.923_879_5, 0.382_683_43),
    (-1.0, 0.0),
    (-0.923_879_5, -0.382_683_43),
    (-0.707_106_77, -0.707_106_77),
    (-0.382_683_43, -0.923_879_5),
    (0.0, -1.0),
    (0.382_683_43, -0.923_879_5),
    (0.707_106_77, -0.707_106_77),
    (0.923_879_5, -0.382_683_43),
];

/// The geometry of the raster cube, shared by all receivers.
pub struct CubeLayout {
    pub res: usize,
    /// Unit direction through each pixel centre; pixel index
    /// `face * res² + row * res + col`.
    pub dir: Vec<Vec3>,
    /// Solid angle of each pixel, steradians (they sum to 4π).
    pub domega: Vec<f32>,
}

/// Axis and sign of each face, and the two axes spanning it.
#[inline]
fn face_axes(face: usize) -> (usize, f32, usize, usize) {
    let k = face / 2;
    let s = if face.is_multiple_of(2) { 1.0 } else { -1.0 };
    (k, s, (k + 1) % 3, (k + 2) % 3)
}

impl CubeLayout {
    pub fn new(res: usize) -> CubeLayout {
        let res = res.max(1);
        let mut dir = Vec::with_capacity(6 * res * res);
        let mut domega = Vec::with_capacity(6 * res * res);
        let h = 2.0 / res as f32;
        for face in 0..6 {
            let (k, s, a, b) = face_axes(face);
            for row in 0..res {
                for col in 0..res {
                    let u = -1.0 + (col as f32 + 0.5) * h;
                    let v = -1.0 + (row as f32 + 0.5) * h;
                    let mut d = [0.0f32; 3];
                    d[k] = s;
                    d[a] = u;
                    d[b] = v;
                    let d = Vec3::from_array(d);
                    dir.push(d.normalize());
                    // Exact solid angle of the pixel's rectangle on the face plane.
                    let f = |u: f64, v: f64| (u * v / (1.0 + u * u + v * v).sqrt()).atan();
                    let (u0, v0) = ((u - 0.5 * h) as f64, (v - 0.5 * h) as f64);
                    let (u1, v1) = ((u + 0.5 * h) as f64, (v + 0.5 * h) as f64);
                    domega.push((f(u1, v1) - f(u0, v1) - f(u1, v0) + f(u0, v0)) as f32);
                }
            }
        }
        CubeLayout { res, dir, domega }
    }

    pub fn n_pixels(&self) -> usize {
        self.dir.len()
    }

    /// Face and face coordinates (u, v in [-1, 1]) of a non-zero direction.
    #[inline]
    pub fn face_uv(d: Vec3) -> (usize, f32, f32) {
        let ad = d.abs();
        let k = if ad.x >= ad.y && ad.x >= ad.z { 0 } else if ad.y >= ad.z { 1 } else { 2 };
        let dk = d[k];
        let face = 2 * k + (dk < 0.0) as usize;
        let inv = 1.0 / dk.abs();
        (face, d[(k + 1) % 3] * inv, d[(k + 2) % 3] * inv)
    }

    /// Coordinates (u, v) of direction `d` in the plane of `face`, if `d`
    /// points to that plane's side (they may lie beyond ±1: off the face).
    #[inline]
    pub fn face_uv_on(face: usize, d: Vec3) -> Option<(f32, f32)> {
        let (k, s, a, b) = face_axes(face);
        let dk = d[k] * s;
        (dk > 1e-6).then(|| (d[a] / dk, d[b] / dk))
    }

    /// The face across the edge u = ±1 (`across_u`) or v = ±1 of `face`
    /// (`positive`: the +1 edge).
    #[inline]
    pub fn neighbour_face(face: usize, across_u: bool, positive: bool) -> usize {
        let (_, _, a, b) = face_axes(face);
        2 * if across_u { a } else { b } + (!positive) as usize
    }

    /// Pixel containing direction `d`.
    #[inline]
    pub fn pixel_of(&self, d: Vec3) -> usize {
        let (face, u, v) = Self::face_uv(d);
        let r = self.res;
        let col = (((u + 1.0) * 0.5 * r as f32) as usize).min(r - 1);
        let row = (((v + 1.0) * 0.5 * r as f32) as usize).min(r - 1);
        face * r * r + row * r + col
    }

    /// Calls `f(pixel)` for every pixel whose centre may lie within the cone of
    /// unit axis `axis` and half-angle `half_angle` (radians). Conservative:
    /// callers test the pixel direction themselves.
    pub fn for_candidates(&self, axis: Vec3, half_angle: f32, mut f: impl FnMut(usize)) {
        self.all_candidates(axis, half_angle, |p| {
            f(p);
            true
        });
    }

    /// As [`CubeLayout::for_candidates`], stopping at the first pixel for
    /// which `f` returns false; returns whether `f` held for all.
    pub fn all_candidates(&self, axis: Vec3, half_angle: f32, mut f: impl FnMut(usize) -> bool) -> bool {
        let r = self.res;
        if half_angle >= 0.5 * std::f32::consts::PI {
            for p in 0..self.n_pixels() {
                if !f(p) {
                    return false;
                }
            }
            return true;
        }
        // A face's pyramid reaches at most acos(1/√3) from its axis.
        const FACE_REACH: f32 = 0.955_316_6;
        // Beyond this angle from the face axis the outline is not projected.
        const PROJECT_LIMIT: f32 = 1.3;
        let (sin_a, cos_a) = half_angle.sin_cos();
        // Angles compared through cosines: cos(x + α) = cos x cos α - sin x sin α.
        let reach = FACE_REACH + half_angle + 1e-3;
        let cos_reach = if reach >= std::f32::consts::PI { -1.0 } else { reach.cos() };
        let proj = PROJECT_LIMIT - half_angle;
        let cos_proj = if proj <= 0.0 { 2.0 } else { proj.cos() };
        // Two unit vectors perpendicular to the axis.
        let t1 = axis.any_orthonormal_vector();
        let t2 = axis.cross(t1);
        for face in 0..6 {
            let (k, s, a, b) = face_axes(face);
            let along = axis[k] * s;
            if along < cos_reach {
                continue;
            }
            let (mut c0, mut c1, mut r0, mut r1) = (0usize, r - 1, 0usize, r - 1);
            // Bound by projecting boundary samples when the whole cone is in
            // front of the face plane with a margin.
            if along > cos_proj {
                let (mut ulo, mut uhi, mut vlo, mut vhi) = (f32::INFINITY, f32::NEG_INFINITY, f32::INFINITY, f32::NEG_INFINITY);
                for &(c, sn) in CIRCLE_16.iter() {
                    let d = axis * cos_a + (t1 * c + t2 * sn) * sin_a;
                    let dk = d[k] * s;
                    let (u, v) = (d[a] / dk, d[b] / dk);
                    ulo = ulo.min(u);
                    uhi = uhi.max(u);
                    vlo = vlo.min(v);
                    vhi = vhi.max(v);
                }
                // 16 samples of a convex outline underestimate its box by
                // at most 1/cos(π/16) - 1 ≈ 2%; pad by 5% and one pixel.
                let (du, dv) = ((uhi - ulo) * 0.05, (vhi - vlo) * 0.05);
                let h = 2.0 / r as f32;
                let to_px = |x: f32| ((x + 1.0) / h).floor();
                let clamp_px = |x: f32| x.clamp(0.0, (r - 1) as f32) as usize;
                let (fc0, fc1) = (to_px(ulo - du) - 1.0, to_px(uhi + du) + 1.0);
                let (fr0, fr1) = (to_px(vlo - dv) - 1.0, to_px(vhi + dv) + 1.0);
                if fc1 < 0.0 || fr1 < 0.0 || fc0 > (r - 1) as f32 || fr0 > (r - 1) as f32 {
                    continue;
                }
                c0 = clamp_px(fc0);
                c1 = clamp_px(fc1);
                r0 = clamp_px(fr0);
                r1 = clamp_px(fr1);
            }
            for row in r0..=r1 {
                for col in c0..=c1 {
                    if !f(face * r * r + row * r + col) {
                        return false;
                    }
                }
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solid_angles_sum_to_four_pi() {
        for res in [1, 4, 16] {
            let l = CubeLayout::new(res);
            let s: f64 = l.domega.iter().map(|&x| x as f64).sum();
            assert!((s - 4.0 * std::f64::consts::PI).abs() < 1e-4, "res {res}: {s}");
        }
    }

    #[test]
    fn pixel_of_inverts_pixel_directions() {
        let l = CubeLayout::new(8);
        for p in 0..l.n_pixels() {
            assert_eq!(l.pixel_of(l.dir[p]), p);
        }
    }

    #[test]
    fn cone_candidates_cover_all_pixels_inside() {
        let l = CubeLayout::new(16);
        for (axis, ang) in [(Vec3::new(1.0, 1.0, 1.0), 0.3), (Vec3::new(0.1, -1.0, 0.4), 0.05), (Vec3::new(0.0, 0.0, 1.0), 1.2)] {
            let axis = axis.normalize();
            let mut cand = vec![false; l.n_pixels()];
            l.for_candidates(axis, ang, |p| cand[p] = true);
            for (p, (d, &c)) in l.dir.iter().zip(&cand).enumerate() {
                if d.dot(axis) >= ang.cos() {
                    assert!(c, "pixel {p} missed for axis {axis} angle {ang}");
                }
            }
        }
    }
}
