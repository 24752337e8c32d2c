//! The first and last steps of a gather: the receiver's cosine weights over
//! the micro-buffer, and the composited pixels integrated against them.

use super::buffer::{FarSample, GatherCfg, GatherOut, Pixels};
use super::far::FarLayer;
use glam::Vec3;

/// What the weights give before any occluder: their sum, and the dome light
/// and mean direction over the whole cone (unoccluded).
#[derive(Clone, Copy, Debug, Default)]
pub struct Open {
    pub wsum: f32,
    pub env: Vec3,
    pub dir: Vec3,
}

/// Fills `px.w` with `cos θ · dω` inside the cone about unit `n` (`omni`:
/// `dω` everywhere) and returns their sum, with the unoccluded dome radiance
/// and direction.
pub fn weights(cfg: &GatherCfg, n: Vec3, omni: bool, px: &mut Pixels) -> Open {
    let l = cfg.layout;
    let mut open = Open::default();
    for k in 0..l.n_pixels() {
        let c = if omni { 1.0 } else { n.dot(l.dir[k]) };
        let w = if omni {
            l.domega[k]
        } else if c > 0.0 && c >= cfg.cos_cone {
            c * l.domega[k]
        } else {
            0.0
        };
        px.w[k] = w;
        if w > 0.0 {
            open.wsum += w;
            if let Some(env) = cfg.env {
                open.env += env[k] * w;
            }
            if cfg.want_bent {
                open.dir += l.dir[k] * w;
            }
        }
    }
    open
}

/// AO, colour bleeding, environment and bent normal from the composited
/// pixels, the near layer (`px`) in front of the far one (`far`, resolved),
/// and behind both the far hair (`hair`, when it is a volume), but for the
/// surfaces farther than `px.behind_from`, which lie behind the far hair
/// (for the colour; the AO does not depend on the order); `out`'s counters
/// are kept.
#[allow(clippy::too_many_arguments)]
pub fn integrate(cfg: &GatherCfg, px: &Pixels, far: &FarLayer, hair: Option<FarSample>, open: &Open, n: Vec3, omni: bool, out: &mut GatherOut) {
    let any_far = far.used;
    let volume = cfg.far.zip(hair);
    let l = cfg.layout;
    let mut occ = 0.0f32;
    let mut col = Vec3::ZERO;
    let mut env_blocked = Vec3::ZERO;
    let mut dir_blocked = Vec3::ZERO;
    let mut pixel = |p: usize| {
        let w = px.w[p];
        if !(w > 0.0) {
            return;
        }
        let (mut o, mut c) = px.resolve(p);
        // Surfaces behind the far hair: their colour and what they close.
        let (mut c_behind, mut closed_behind) = (px.behind[p], px.closed_behind[p]);
        if any_far {
            let f = &far.fine;
            let (cover, depth, fcol, opacity) = (f.cover[p], f.depth[p], f.col[p], f.opacity[p]);
            if opacity > 0.0 {
                if cfg.clamp {
                    // Coverage adds up across the layers (a surface whose
                    // tiles fall partly near, partly far still covers its
                    // pixel once); transmittances multiply. The far layers
                    // take the colour of what they add.
                    let open = (1.0 - (px.cover[p] + cover).min(1.0)) * px.trans[p] * (-depth).exp();
                    let occ = 1.0 - open;
                    let share = (occ - o).max(0.0) / opacity;
                    c += (fcol - f.col_behind[p]) * share;
                    c_behind += f.col_behind[p] * share;
                    closed_behind += f.opacity_behind[p] * share;
                    o = occ;
                } else {
                    o += cover + depth;
                    c += fcol;
                }
            }
        }
        if let Some((taps, h)) = volume {
            if let Some(m) = h.mesh {
                // The meshes beyond the near radius (the maps'): surfaces
                // behind the far hair, as the traversal's beyond it are. The
                // directions whose ray meets a disc within the radius first
                // are the near layer's and left out of the interpolation
                // (`FarTaps::mesh_cover`); the coverage adds up with the near
                // layer's (a surface whose discs fall partly within the
                // radius, partly beyond, covers its pixel once).
                let cover = taps.mesh_cover(p, m.t);
                if cover > 0.0 {
                    let col = if m.l.is_empty() { Vec3::ZERO } else { taps.mesh_radiance(p, cover, m.t, m.l, m.a) };
                    if cfg.clamp {
                        let (near_cover, near_trans) = if any_far {
                            (px.cover[p] + far.fine.cover[p], px.trans[p] * (-far.fine.depth[p]).exp())
                        } else {
                            (px.cover[p], px.trans[p])
                        };
                        let occ = 1.0 - (1.0 - (near_cover + cover).min(1.0)) * near_trans;
                        let closed = (occ - o).max(0.0);
                        c_behind += col * (closed / cover);
                        closed_behind += closed;
                        o = occ;
                    } else {
                        o += cover;
                        c_behind += col;
                    }
                }
            }
            // The far hair behind everything nearer: it lets its
            // transmittance of what is still open through, and shows its
            // radiance there.
            let t = taps.at(p, h.t);
            if cfg.clamp {
                // ... and in front of the surfaces behind it, which show
                // through it (their colour by its transmittance, its
                // radiance over what they close too).
                let open = (1.0 - o).max(0.0);
                o = 1.0 - open * t;
                c += c_behind * t;
                if !h.l.is_empty() {
                    c += taps.radiance(p, t, h.l, h.a) * (open + closed_behind);
                }
            } else {
                o += 1.0 - t;
                if !h.l.is_empty() {
                    c += taps.radiance(p, t, h.l, h.a);
                }
            }
        }
        if volume.is_none() {
            c += c_behind;
        }
        occ += w * o;
        col += c * w;
        let o1 = o.min(1.0);
        if let Some(env) = cfg.env {
            env_blocked += env[p] * (w * o1);
        }
        if cfg.want_bent {
            dir_blocked += l.dir[p] * (w * o1);
        }
    };
    if any_far || volume.is_some() {
        (0..l.n_pixels()).for_each(&mut pixel);
    } else {
        px.touched.iter().for_each(|&p| pixel(p as usize));
    }
    let wsum = open.wsum;
    out.ao = (occ / wsum).clamp(0.0, 1.0);
    if cfg.want_color {
        out.indirect = col / wsum;
    }
    if cfg.env.is_some() {
        out.environment = (open.env - env_blocked).max(Vec3::ZERO) / wsum;
    }
    if cfg.want_bent {
        out.bent = (open.dir - dir_blocked).try_normalize().unwrap_or(if omni { Vec3::ZERO } else { n });
    }
}
