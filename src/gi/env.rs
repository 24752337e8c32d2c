//! Dome lights: lat-long lookups and their radiance per micro-buffer pixel.

use super::microbuffer::CubeLayout;
use crate::types::{EnvMap, Light, LightKind};
use glam::{Mat3, Vec3};
use std::f32::consts::{PI, TAU};

/// Radiance of a lat-long map in dome-space direction `d` (unit), nearest
/// texel. OpenEXR's convention, as UsdLux's DomeLight: +Y is the top row,
/// longitude 0 is +Z, longitude +π/2 is +X, and column 0 is longitude +π.
pub fn latlong_lookup(env: &EnvMap, d: Vec3) -> Vec3 {
    if env.width == 0 || env.height == 0 || env.texels.len() < env.width * env.height {
        return Vec3::ZERO;
    }
    let lon = d.x.atan2(d.z);
    let lat = d.y.clamp(-1.0, 1.0).asin();
    let col = (((PI - lon) / TAU) * env.width as f32).floor() as isize;
    let row = (((0.5 * PI - lat) / PI) * env.height as f32).floor() as isize;
    let col = col.clamp(0, env.width as isize - 1) as usize;
    let row = row.clamp(0, env.height as isize - 1) as usize;
    env.texels[row * env.width + col]
}

/// Dome-space direction of the centre of texel (row, col) and its solid angle.
fn texel_dir(env: &EnvMap, row: usize, col: usize) -> (Vec3, f32) {
    let lon = PI - (col as f32 + 0.5) / env.width as f32 * TAU;
    let lat_top = 0.5 * PI - row as f32 / env.height as f32 * PI;
    let lat_bot = 0.5 * PI - (row + 1) as f32 / env.height as f32 * PI;
    let lat = 0.5 * (lat_top + lat_bot);
    let d = Vec3::new(lat.cos() * lon.sin(), lat.sin(), lat.cos() * lon.cos());
    let omega = TAU / env.width as f32 * (lat_top.sin() - lat_bot.sin());
    (d, omega)
}

/// Inverse orientation of a dome; identity when `local_from_dome` is singular.
pub fn dome_from_local(local_from_dome: &Mat3) -> Mat3 {
    if local_from_dome.determinant().abs() > 1e-12 {
        local_from_dome.inverse()
    } else {
        Mat3::IDENTITY
    }
}

/// Radiance of one dome light in local direction `d` (unit).
pub fn dome_radiance(light: &Light, dome_from_local: &Mat3, d: Vec3) -> Vec3 {
    match &light.kind {
        LightKind::Dome { texture: Some(t), .. } => light.color * latlong_lookup(t, (*dome_from_local * d).normalize_or_zero()),
        LightKind::Dome { texture: None, .. } => light.color,
        _ => Vec3::ZERO,
    }
}

/// Summed radiance of all dome lights per micro-buffer pixel, each texel
/// averaged into the pixel its direction falls in (box filter); `None` when
/// there is no dome light.
pub fn env_per_pixel(lights: &[Light], layout: &CubeLayout) -> Option<Vec<Vec3>> {
    let mut any = false;
    let mut out = vec![Vec3::ZERO; layout.n_pixels()];
    for light in lights {
        let LightKind::Dome { texture, local_from_dome } = &light.kind else { continue };
        any = true;
        match texture {
            None => out.iter_mut().for_each(|o| *o += light.color),
            Some(t) => {
                let inv = dome_from_local(local_from_dome);
                let mut sum = vec![Vec3::ZERO; layout.n_pixels()];
                let mut wsum = vec![0.0f32; layout.n_pixels()];
                if t.width > 0 && t.height > 0 && t.texels.len() >= t.width * t.height {
                    for row in 0..t.height {
                        for col in 0..t.width {
                            let (d, omega) = texel_dir(t, row, col);
                            let dl = (*local_from_dome * d).normalize_or_zero();
                            if dl == Vec3::ZERO {
                                continue;
                            }
                            let p = layout.pixel_of(dl);
                            sum[p] += t.texels[row * t.width + col] * omega;
                            wsum[p] += omega;
                        }
                    }
                }
                for p in 0..layout.n_pixels() {
                    // Maps coarser than the micro-buffer leave pixels without
                    // texels: those take the texel at their centre.
                    let l = if wsum[p] > 0.0 { sum[p] / wsum[p] } else { latlong_lookup(t, (inv * layout.dir[p]).normalize_or_zero()) };
                    out[p] += light.color * l;
                }
            }
        }
    }
    any.then_some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latlong_convention_matches_openexr() {
        // 4×2 map; texel i holds the value i. Columns run from longitude +π to -π.
        let mut texels = vec![Vec3::ZERO; 8];
        for (i, t) in texels.iter_mut().enumerate() {
            *t = Vec3::splat(i as f32);
        }
        let env = EnvMap { width: 4, height: 2, texels };
        let d = Vec3::new((PI / 4.0).sin(), 0.2, (PI / 4.0).cos()).normalize();
        assert_eq!(latlong_lookup(&env, d), Vec3::splat(1.0)); // top row, column 1
        let d = Vec3::new(-(PI / 4.0).sin(), -0.2, (PI / 4.0).cos()).normalize();
        assert_eq!(latlong_lookup(&env, d), Vec3::splat(6.0)); // bottom row, column 2
        // +X is longitude +π/2: column 0 covers (π/2, π], column 1 (0, π/2].
        let d = Vec3::new(1.0, 0.3, -0.01).normalize();
        assert_eq!(latlong_lookup(&env, d), Vec3::splat(0.0));
    }

    #[test]
    fn texel_solid_angles_sum_to_four_pi() {
        let env = EnvMap { width: 16, height: 8, texels: vec![Vec3::ONE; 128] };
        let mut s = 0.0;
        for r in 0..8 {
            for c in 0..16 {
                s += texel_dir(&env, r, c).1;
            }
        }
        assert!((s - 4.0 * PI).abs() < 1e-4);
    }
}
