//! The octree traversal of one gather: which nodes are skipped (below the
//! horizon, beyond `max_distance`, hidden behind full pixels), which are
//! splatted as one cluster, and which leaves' surfels go to the splats.

use super::buffer::{GatherCfg, GatherOut, Pixels};
use super::far::FarLayer;
use super::microbuffer::CubeLayout;
use super::octree::Octree;
use super::sh;
use super::splat::{cap_radius, raster_disc, splat, splat_strand, Blob, StrandPiece};
use glam::Vec3;

/// Traverses `tree` for the receiver at `x` (already moved by the bias) with
/// unit normal `n` (`omni`: no normal), compositing into `px`. Strand
/// surfels whose centre lies within `r_near` of `x` are left out (the near
/// field stands for them), and a node holding strands that reaches into that
/// ball is not a cluster.
///
/// In `approx` mode with `clamp`, children are visited nearest first (by
/// distance to their bounds' centre; ties in octant order, so deterministic)
/// and a node about to be opened (not taken as a cluster) is *culled* when
/// every pixel its fragments could reach is already full (open fraction ≤
/// `OPEN_EPS`) with everything that filled it nearer than the node.
#[allow(clippy::too_many_arguments)]
pub fn traverse(tree: &Octree, cfg: &GatherCfg, x: Vec3, n: Vec3, omni: bool, r_near: f32, px: &mut Pixels, far: &mut FarLayer, stack: &mut Vec<u32>, hits: &mut Vec<(u32, f32)>, out: &mut GatherOut) {
    let l = cfg.layout;
    // Discs wider than about two pixels are ray-cast, smaller ones splatted.
    let pixel_angle = 2.0 / l.res as f32;
    // `px.track` was set by the gather, before the near strands.
    let cull = cfg.culls();
    // Fragments land in pixels whose centre lies within the node's reach
    // cone widened by a splat's minimum radius and ramp (< 2 pixels; the
    // margin is 3 of the widest pixels).
    let cull_margin = 3.0 * pixel_angle + 1e-3;

    stack.clear();
    stack.push(0);
    while let Some(ni) = stack.pop() {
        let node = &tree.nodes[ni as usize];
        let half = (node.bmax - node.bmin) * 0.5;
        let centre = (node.bmax + node.bmin) * 0.5;
        if !omni && (centre - x).dot(n) + half.dot(n.abs()) <= 0.0 {
            continue; // wholly below the receiver's horizon
        }
        let gap = (node.bmin - x).max(x - node.bmax).max(Vec3::ZERO).length();
        if gap > cfg.max_distance || gap >= cfg.mesh_reach {
            continue; // beyond it the meshes are the maps' (`meshmap.rs`)
        }
        let v = node.centroid - x;
        let dist2 = v.length_squared();
        let dist = dist2.sqrt();
        // A cluster of discs covers at most its bounding sphere's silhouette:
        // in dense hair the summed area of overlapping discs overstates it.
        let silhouette = std::f32::consts::PI * node.radius * node.radius;
        let clear_of_near = r_near <= 0.0 || tree.strands[ni as usize].area <= 0.0 || gap > r_near;
        // A cluster of mesh discs straddling the maps' reach is opened: the
        // discs are the traversal's or the maps' by their centres.
        let within_reach = cfg.mesh_reach == f32::INFINITY || (node.bmax - x).abs().max((node.bmin - x).abs()).length() < cfg.mesh_reach;
        if !cfg.exact && clear_of_near && within_reach && dist > node.radius && node.area.min(silhouette) < cfg.max_solid_angle * dist2 {
            if dist > cfg.max_distance {
                continue;
            }
            splat_cluster(tree, cfg, px, far, hits, ni as usize, x, n, omni, v, dist, silhouette, out);
            continue;
        }
        // Only a node about to be opened is tested for being hidden: the test
        // costs about what splatting a cluster does.
        if cull && px.n_full > 0 && gap > 0.0 && hidden(cfg, px, node.reach, centre - x, gap, cull_margin) {
            out.n_culled += 1;
            continue;
        }
        if node.n_children > 0 {
            if cull {
                // Nearest child on top of the stack (ties: octant order).
                let mut ch = [(0.0f32, 0u32); 8];
                let m = node.n_children as usize;
                for (j, c) in (node.first_child..node.first_child + node.n_children).enumerate() {
                    let cn = &tree.nodes[c as usize];
                    let key = ((cn.bmin + cn.bmax) * 0.5 - x).length_squared();
                    let mut k = j;
                    while k > 0 && ch[k - 1].0 > key {
                        ch[k] = ch[k - 1];
                        k -= 1;
                    }
                    ch[k] = (key, c);
                }
                for j in (0..m).rev() {
                    stack.push(ch[j].1);
                }
            } else {
                for c in node.first_child..node.first_child + node.n_children {
                    stack.push(c);
                }
            }
            continue;
        }
        for k in node.start as usize..node.end as usize {
            if r_near > 0.0 && tree.length[k] > 0.0 && (tree.p[k] - x).length_squared() < r_near * r_near {
                continue;
            }
            if (tree.p[k] - x).length_squared() >= cfg.mesh_reach * cfg.mesh_reach {
                continue;
            }
            leaf_surfel(tree, cfg, px, hits, k, x, n, omni, pixel_angle, out);
        }
    }
}

/// Whether every pixel a node's fragments could reach (the cone of its
/// `reach` ball about the centre, at offset `cv` from the receiver, widened by
/// `margin`) is full in front of `gap`.
fn hidden(cfg: &GatherCfg, px: &Pixels, reach: f32, cv: Vec3, gap: f32, margin: f32) -> bool {
    let l = cfg.layout;
    let cd = cv.length();
    if cd <= reach {
        return false;
    }
    let axis = cv / cd;
    // Cheap early out: the pixel on the axis (always inside the tested cone)
    // not full in front of the node.
    let pc = l.pixel_of(axis);
    if px.w[pc] > 0.0 && !(px.full[pc] < gap) {
        return false;
    }
    let theta = (reach / cd).asin() + margin;
    let cos_t = theta.min(std::f32::consts::PI).cos();
    let (w, dirs, full) = (&px.w, &l.dir, &px.full);
    l.all_candidates(axis, theta, |p| w[p] <= 0.0 || dirs[p].dot(axis) < cos_t || full[p] < gap)
}

/// One node as a cluster: its discs' projected area and power from the
/// harmonics, splatted at the node's centroid direction; its strands'
/// projected area from their orientation tensor, splatted at their own
/// centroid and spread over their silhouette.
#[allow(clippy::too_many_arguments)]
fn splat_cluster(tree: &Octree, cfg: &GatherCfg, px: &mut Pixels, far: &mut FarLayer, hits: &mut Vec<(u32, f32)>, ni: usize, x: Vec3, n: Vec3, omni: bool, v: Vec3, dist: f32, silhouette: f32, out: &mut GatherOut) {
    // As for splatted discs: a centre below the horizon would leak.
    let above = |dir: Vec3| omni || dir.dot(n) > 0.0;
    let dir = v / dist;
    if above(dir) {
        let y = sh::basis(-dir);
        let a_disc = sh::eval(&tree.sh_area[ni], &y);
        if a_disc > 0.0 {
            let col_cover = if cfg.want_color { (sh::eval3(&tree.sh_power[ni], &y) / a_disc).max(Vec3::ZERO) } else { Vec3::ZERO };
            let blob = Blob { omega_cover: a_disc.min(silhouette) / (dist * dist), col_cover, ..Default::default() };
            out.n_clusters += 1;
            splat_layered(cfg, px, far, hits, dir, &blob, dist, cfg.falloff_weight(dist));
        }
    }
    let st = &tree.strands[ni];
    if st.area > 0.0 {
        let vh = st.centroid - x;
        let dh = vh.length();
        if !(dh > 0.0) {
            return;
        }
        let dir = vh / dh;
        let a_strand = st.projected_area(dir);
        if above(dir) && a_strand > 0.0 && dh <= cfg.max_distance {
            let blob = Blob {
                omega_depth: a_strand / (dh * dh),
                col_depth: st.radiance(),
                min_radius: (st.spread_radius() / dh).min(1.0).asin(),
                ..Default::default()
            };
            out.n_clusters += 1;
            splat_layered(cfg, px, far, hits, dir, &blob, dh, cfg.falloff_weight(dh));
        }
    }
}

/// A cluster's blob: a surface's coverage into the far layer at the level
/// where it is about a pixel wide (or into the micro-buffer when that is no
/// wider than one of its pixels); hair always into the micro-buffer: its
/// transmittance is not linear in how its optical depth is spread, and the
/// coarse levels' tents lightened the random-strand slab test by 0.02.
#[allow(clippy::too_many_arguments)]
fn splat_layered(cfg: &GatherCfg, px: &mut Pixels, far: &mut FarLayer, hits: &mut Vec<(u32, f32)>, dir: Vec3, blob: &Blob, depth: f32, fall: f32) {
    if blob.omega_depth > 0.0 {
        splat(cfg, px, hits, dir, blob, depth, fall);
        return;
    }
    let omega = blob.omega_cover.max(blob.omega_depth);
    let alpha = cap_radius(omega).max(blob.min_radius);
    let (face, u, v) = CubeLayout::face_uv(dir);
    // A pixel's angular size at this direction: face pixels shrink by
    // (1 + u² + v²)^(3/4) away from the face centre.
    let stretch = (1.0 + u * u + v * v).powf(0.75);
    let pixel = 2.0 / cfg.layout.res as f32 / stretch;
    match far.level_for(alpha, pixel) {
        Some(level) => far.splat(level, face, u, v, blob, fall, depth > px.behind_from),
        None => splat(cfg, px, hits, dir, blob, depth, fall),
    }
}

/// One surfel of a leaf: a strand piece, or a disc (ray-cast when wider than
/// two pixels, else splatted).
#[allow(clippy::too_many_arguments)]
fn leaf_surfel(tree: &Octree, cfg: &GatherCfg, px: &mut Pixels, hits: &mut Vec<(u32, f32)>, k: usize, x: Vec3, n: Vec3, omni: bool, pixel_angle: f32, out: &mut GatherOut) {
    let c = tree.p[k];
    let r = tree.radius[k];
    let v = c - x;
    let dist = v.length();
    if !(dist > 1e-12) || dist - r > cfg.max_distance {
        return;
    }
    if tree.length[k] > 0.0 {
        let piece = StrandPiece {
            centre: c,
            tangent: tree.tangent[k],
            length: tree.length[k],
            area: tree.area[k],
            rho: tree.rho[k],
            spread: tree.spread[k],
            col: tree.radiosity[k],
        };
        splat_strand(cfg, px, hits, x, n, omni, &piece, out);
        return;
    }
    let nk = tree.n[k];
    let dir = v / dist;
    let facing = -dir.dot(nk); // > 0: the receiver sees the disc's front
    if !tree.two_sided[k] && facing <= 0.0 {
        return;
    }
    let half_angle = if dist > r { (r / dist).asin() } else { std::f32::consts::PI };
    let col = tree.radiosity[k];
    if half_angle > pixel_angle {
        out.n_discs_raster += 1;
        raster_disc(cfg, px, x, c, nk, r, dir, half_angle, col);
    } else {
        // A splat is blurred over a pixel or two: one centred below the
        // horizon (a coplanar neighbour) would leak above it.
        if dist > cfg.max_distance || (!omni && dir.dot(n) <= 0.0) {
            return;
        }
        out.n_discs_splat += 1;
        let blob = Blob { omega_cover: tree.area[k] * facing.abs() / (dist * dist), col_cover: col, ..Default::default() };
        splat(cfg, px, hits, dir, &blob, dist, cfg.falloff_weight(dist));
    }
}
