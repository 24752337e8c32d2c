//! Closed-form scenes, approx against exact, determinism.

use super::*;
use crate::rng::SplitMix64 as Rng;
use crate::types::{EnvMap, LightKind, NoProgress};
use glam::Mat3;
use std::f32::consts::PI;


/// A square grid of one-sided discs in the plane z = `z`, normal `n`, `k × k`
/// discs of spacing `h` centred on the z axis; disc area `overlap · h²`.
fn plane(z: f32, h: f32, k: usize, n: Vec3, overlap: f32, albedo: Vec3) -> Surfels {
    let mut s = Surfels::default();
    let off = 0.5 * (k as f32 - 1.0) * h;
    for i in 0..k {
        for j in 0..k {
            s.push(Vec3::new(i as f32 * h - off, j as f32 * h - off, z), n, overlap * h * h, albedo, false);
        }
    }
    s
}

/// Discs of spacing `h` filling the disc of radius `a` at height `z`, facing -Z.
fn tiled_disc(a: f32, z: f32, h: f32) -> Surfels {
    let mut s = Surfels::default();
    let k = (2.0 * a / h).ceil() as i32 + 1;
    for i in -k..=k {
        for j in -k..=k {
            let (x, y) = (i as f32 * h, j as f32 * h);
            if x * x + y * y <= a * a {
                s.push(Vec3::new(x, y, z), -Vec3::Z, h * h, Vec3::ONE, false);
            }
        }
    }
    // Rescale the areas so that their sum is exactly πa².
    let total: f32 = s.area.iter().sum();
    let f = PI * a * a / total;
    s.area.iter_mut().for_each(|x| *x *= f);
    s
}

fn one(p: Vec3, n: Vec3) -> Receivers {
    Receivers { p: vec![p], n: vec![n], ..Default::default() }
}

fn exact(res: u32) -> GiParams {
    GiParams { mode: GiMode::Exact, resolution: res, ..GiParams::default() }
}

fn ao1(s: &Surfels, p: Vec3, n: Vec3, params: &GiParams) -> f32 {
    gi(s, &one(p, n), &[], params, &NoProgress).ao[0]
}

#[test]
fn disc_on_axis_matches_closed_form() {
    for (a, h) in [(0.5f32, 1.0f32), (1.0, 1.0), (2.0, 1.0), (1.0, 3.0)] {
        let want = a * a / (a * a + h * h);
        // One disc, exact mode, fine micro-buffer: within 0.01. Two-sided, as
        // a lone hair disc: one-sided surfels are tiles of a surface and are
        // intersected with a wider radius (`octree::TILE_RADIUS_SCALE`).
        let mut s = Surfels::default();
        s.push(Vec3::new(0.0, 0.0, h), -Vec3::Z, PI * a * a, Vec3::ONE, true);
        let got = ao1(&s, Vec3::ZERO, Vec3::Z, &exact(64));
        eprintln!("disc a {a} h {h}: want {want:.4}, exact single {got:.4}");
        assert!((got - want).abs() < 0.01, "a {a} h {h}: exact single disc {got}, want {want}");
        // The same disc tiled into small surfels: exact within 0.02, approx within 0.04.
        let t = tiled_disc(a, h, a / 12.0);
        let got_e = ao1(&t, Vec3::ZERO, Vec3::Z, &exact(32));
        let got_a = ao1(&t, Vec3::ZERO, Vec3::Z, &GiParams::default());
        eprintln!("tiled a {a} h {h}: want {want:.4}, exact {got_e:.4}, approx {got_a:.4} ({} surfels)", t.len());
        assert!((got_e - want).abs() < 0.02, "a {a} h {h}: exact tiled {got_e}, want {want}");
        assert!((got_a - want).abs() < 0.04, "a {a} h {h}: approx tiled {got_a}, want {want}");
    }
}

#[test]
fn infinite_plane_facing_and_edge_on() {
    // 200 × 200 discs of spacing 0.1: a 20 × 20 plane, receiver 0.5 above.
    let s = plane(0.0, 0.1, 200, Vec3::Z, 1.6, Vec3::ONE);
    let p = Vec3::new(0.0, 0.0, 0.5);
    // Finite size: a disc of radius 10 at height 0.5 already gives 0.9975.
    for params in [GiParams::default(), exact(16)] {
        let facing = ao1(&s, p, -Vec3::Z, &params);
        assert!(facing > 0.97 && facing <= 1.0, "{:?} facing: {facing}", params.mode);
        let edge = ao1(&s, p, Vec3::X, &params);
        assert!((edge - 0.5).abs() < 0.04, "{:?} edge-on: {edge}", params.mode);
        let away = ao1(&s, p, Vec3::Z, &params);
        assert!(away < 1e-6, "{:?} facing away: {away}", params.mode);
    }
}

#[test]
fn inside_closed_sphere_is_fully_occluded() {
    // Fibonacci sphere of radius 1, inward normals, 4000 discs of 1.5× the area share.
    let n_pts = 4000;
    for two_sided in [false, true] {
        let mut s = Surfels::default();
        for i in 0..n_pts {
            let z = 1.0 - 2.0 * (i as f32 + 0.5) / n_pts as f32;
            let r = (1.0 - z * z).sqrt();
            let phi = i as f32 * 2.399_963_2;
            let p = Vec3::new(r * phi.cos(), r * phi.sin(), z);
            s.push(p, -p, 1.5 * 4.0 * PI / n_pts as f32, Vec3::ONE, two_sided);
        }
        for params in [GiParams::default(), exact(16)] {
            for (p, n) in [(Vec3::ZERO, Vec3::Z), (Vec3::new(0.3, -0.2, 0.4), Vec3::new(1.0, 1.0, 0.0)), (Vec3::new(0.0, 0.0, -0.7), -Vec3::Z)] {
                let got = ao1(&s, p, n, &params);
                assert!(got > 0.97, "two-sided {two_sided} {:?} at {p}: {got}", params.mode);
            }
        }
    }
}

#[test]
fn lone_receiver_sees_nothing() {
    let empty = Surfels::default();
    assert_eq!(ao1(&empty, Vec3::ZERO, Vec3::Z, &GiParams::default()), 0.0);
    // A plane wholly below the horizon of a receiver looking up, and a
    // one-sided disc seen from behind, do not occlude.
    let s = plane(-1.0, 0.2, 20, Vec3::Z, 1.0, Vec3::ONE);
    assert_eq!(ao1(&s, Vec3::ZERO, Vec3::Z, &GiParams::default()), 0.0);
    let mut back = Surfels::default();
    back.push(Vec3::Z, Vec3::Z, PI, Vec3::ONE, false);
    assert_eq!(ao1(&back, Vec3::ZERO, Vec3::Z, &exact(16)), 0.0);
    back.two_sided[0] = true;
    assert!(ao1(&back, Vec3::ZERO, Vec3::Z, &exact(16)) > 0.4);
}

#[test]
fn receiver_is_not_occluded_by_its_own_surfel() {
    // Receivers on a flat plane of surfels, looking up: nothing above.
    let s = plane(0.0, 0.1, 40, Vec3::Z, 1.6, Vec3::ONE);
    let r = Receivers { p: s.p[..200].to_vec(), n: vec![Vec3::Z; 200], ..Default::default() };
    for params in [GiParams::default(), exact(16)] {
        let out = gi(&s, &r, &[], &params, &NoProgress);
        assert!(out.ao.iter().all(|&a| a < 1e-6), "{:?}: max {}", params.mode, out.ao.iter().cloned().fold(0.0, f32::max));
    }
}

/// A clumpy hair-like cloud: strands of two-sided discs in a few clumps over a
/// one-sided ground plane.
fn clumpy_cloud(n_strands: usize, per_strand: usize, seed: u64) -> Surfels {
    let mut rng = Rng::new(seed);
    let mut s = plane(0.0, 0.25, 24, Vec3::Z, 1.6, Vec3::splat(0.5));
    let clumps: Vec<Vec3> = (0..6).map(|_| Vec3::new(rng.next_f32() * 4.0 - 2.0, rng.next_f32() * 4.0 - 2.0, 0.3)).collect();
    for i in 0..n_strands {
        let c = clumps[i % clumps.len()];
        let mut p = c + Vec3::new(rng.next_f32() - 0.5, rng.next_f32() - 0.5, rng.next_f32() * 0.2) * 0.6;
        let mut dir = (Vec3::Z + rng.unit_vector() * 0.3).normalize();
        for _ in 0..per_strand {
            let n = (p - c - Vec3::Z * (p.z - c.z)).normalize_or_zero();
            let n = if n == Vec3::ZERO { Vec3::X } else { n };
            s.push(p, n, 0.0025, Vec3::new(0.6, 0.4, 0.2), true);
            dir = (dir + rng.unit_vector() * 0.15).normalize();
            p += dir * 0.04;
        }
    }
    s
}

#[test]
fn approx_tracks_exact_on_a_clumpy_cloud() {
    let s = clumpy_cloud(400, 25, 7);
    // 2000 receivers: hair points (with their normals) and ground points.
    let mut rng = Rng::new(11);
    let mut r = Receivers::default();
    for k in 0..1500 {
        let i = 576 + (k * 6) % (s.len() - 576);
        r.p.push(s.p[i]);
        r.n.push(s.n[i]);
    }
    for _ in 0..500 {
        r.p.push(Vec3::new(rng.next_f32() * 5.0 - 2.5, rng.next_f32() * 5.0 - 2.5, 0.0));
        r.n.push(Vec3::Z);
    }
    let a = gi(&s, &r, &[], &GiParams::default(), &NoProgress);
    let e = gi(&s, &r, &[], &exact(16), &NoProgress);
    let mae: f64 = a.ao.iter().zip(&e.ao).map(|(x, y)| (x - y).abs() as f64).sum::<f64>() / r.p.len() as f64;
    let mean: f64 = e.ao.iter().map(|&x| x as f64).sum::<f64>() / r.p.len() as f64;
    eprintln!("approx vs exact: {} receivers, {} surfels, mean exact AO {mean:.3}, mean abs error {mae:.4}", r.p.len(), s.len());
    assert!(mean > 0.1, "the scene should occlude: mean exact AO {mean}");
    assert!(mae < 0.02, "mean abs error {mae}");
}

#[test]
fn colour_bleeding_from_a_lit_red_plane() {
    // A red plane lit straight down by a distant light of irradiance 2.
    let albedo = Vec3::new(0.8, 0.1, 0.1);
    let mut s = plane(0.0, 0.1, 200, Vec3::Z, 1.6, albedo);
    let sun = Light { name: "/Sun".into(), kind: LightKind::Distant { direction: -Vec3::Z, angle_deg: 0.0 }, color: Vec3::splat(2.0) };
    direct_lighting(&mut s, std::slice::from_ref(&sun), &GiParams::default());
    let want_rad = albedo * 2.0 / PI;
    assert!(s.radiosity.iter().all(|r| (*r - want_rad).abs().max_element() < 1e-5), "radiosity {:?}, want {want_rad}", s.radiosity[0]);
    // A receiver 0.5 above, facing the plane: indirect = radiosity × occlusion.
    let out = gi(&s, &one(Vec3::new(0.0, 0.0, 0.5), -Vec3::Z), &[sun], &GiParams::default(), &NoProgress);
    let ind = out.indirect.unwrap()[0];
    let want = want_rad * out.ao[0];
    let rel = ((ind - want).length() / want.length()) as f64;
    eprintln!("colour bleeding: indirect {ind}, radiosity × ao {want}, relative error {rel:.4}");
    assert!(rel < 0.02, "indirect {ind}, want {want}");
    assert!(out.ao[0] > 0.97);
}

#[test]
fn shadows_from_an_occluder() {
    // A plane with an opaque two-sided square 1 above its middle; sun from above.
    let mut s = plane(0.0, 0.1, 40, Vec3::Z, 1.6, Vec3::ONE);
    let n_ground = s.len();
    let roof = plane(1.0, 0.05, 20, Vec3::Z, 1.6, Vec3::ONE);
    s.extend(&roof);
    let sun = Light { name: "/Sun".into(), kind: LightKind::Distant { direction: -Vec3::Z, angle_deg: 0.0 }, color: Vec3::ONE };
    direct_lighting(&mut s, &[sun], &GiParams::default());
    for i in 0..n_ground {
        let p = s.p[i];
        let under = p.x.abs() < 0.4 && p.y.abs() < 0.4;
        let open = p.x.abs() > 0.6 || p.y.abs() > 0.6;
        if under {
            assert_eq!(s.radiosity[i], Vec3::ZERO, "ground surfel {i} at {p} should be in shadow");
        } else if open {
            assert!((s.radiosity[i].x - 1.0 / PI).abs() < 1e-5, "ground surfel {i} at {p} should be lit");
        }
    }
    // The roof itself is lit (it does not shadow itself).
    assert!((s.radiosity[n_ground].x - 1.0 / PI).abs() < 1e-5);
}

#[test]
fn a_layer_of_strands_side_by_side_shadows_as_the_strands_do() {
    // Strands of width 0.01 lying side by side along x, 1 above the middle
    // of a plane, as decimated pieces: each stands for 5 of them (area
    // 5 · 0.01 · length, its bundle 0.05 wide) at a spacing of 0.05, so the
    // pieces together cover the square as the strands do, without gaps.
    let mut s = plane(0.0, 0.1, 40, Vec3::Z, 1.6, Vec3::ONE);
    let n_ground = s.len();
    let (w, k, len) = (0.01f32, 5.0f32, 0.1f32);
    for i in 0..16 {
        for j in 0..8 {
            // (A quarter spacing off the ground grid: no ground point right under two bundles' seam.)
            let p = Vec3::new(-0.4 + (j as f32 + 0.5) * len, -0.4 + (i as f32 + 0.75) * k * w, 1.0);
            s.push_strand(p, Vec3::Z, Vec3::X, len, k * w * len, Vec3::ONE, 0.0);
        }
    }
    let sun = Light { name: "/Sun".into(), kind: LightKind::Distant { direction: -Vec3::Z, angle_deg: 0.0 }, color: Vec3::ONE };
    direct_lighting(&mut s, &[sun], &GiParams::default());
    let under: Vec<usize> = (0..n_ground).filter(|&i| s.p[i].x.abs() < 0.3 && s.p[i].y.abs() < 0.3).collect();
    assert!(under.len() > 20);
    // Side-by-side strands that touch let nothing through (a bundle as a
    // random medium of optical depth 1 let e^{−1} = 37 % through).
    for &i in &under {
        assert_eq!(s.radiosity[i], Vec3::ZERO, "ground surfel {i} at {} under the strands is lit", s.p[i]);
    }
    let open = (0..n_ground).find(|&i| s.p[i].x.abs() > 0.6).expect("a surfel beside the layer");
    assert!((s.radiosity[open].x - 1.0 / PI).abs() < 1e-5);
}

#[test]
fn sphere_and_dome_irradiance_match_closed_forms() {
    let empty = Surfels::default();
    let params = GiParams { light_samples: 64, ..GiParams::default() };
    // Sphere light of radiance 3, radius 0.5, at distance 4, facing it: E = L π sin²α.
    let sphere = Light { name: "/S".into(), kind: LightKind::Sphere { position: Vec3::new(0.0, 0.0, 4.0), radius: 0.5 }, color: Vec3::splat(3.0) };
    let e = irradiance_at(&empty, &[sphere], &params, &[Vec3::ZERO], &[Vec3::Z])[0];
    let want = 3.0 * PI * (0.5f32 / 4.0).powi(2);
    assert!((e.x - want).abs() < 0.01 * want, "sphere: {e} want {want}");
    // Constant dome of radiance 0.7: E = π L.
    let dome = Light { name: "/D".into(), kind: LightKind::Dome { texture: None, local_from_dome: Mat3::IDENTITY }, color: Vec3::splat(0.7) };
    let e = irradiance_at(&empty, std::slice::from_ref(&dome), &params, &[Vec3::ZERO], &[Vec3::Y])[0];
    assert!((e.x - 0.7 * PI).abs() < 1e-4, "dome: {e}");
    // gi: an open receiver under a constant dome sees its radiance in
    // `environment` and no colour bleeding; with a plane filling most of its
    // view, environment = L·(1 − AO) and the plane's (zero) radiosity gives
    // no indirect light.
    let out = gi(&empty, &one(Vec3::ZERO, Vec3::Z), std::slice::from_ref(&dome), &GiParams::default(), &NoProgress);
    assert!((out.environment.unwrap()[0] - Vec3::splat(0.7)).abs().max_element() < 1e-5);
    assert_eq!(out.indirect.unwrap()[0], Vec3::ZERO);
    let s = plane(0.0, 0.1, 200, Vec3::Z, 1.6, Vec3::ONE);
    let out = gi(&s, &one(Vec3::new(0.0, 0.0, 0.5), -Vec3::Z), &[dome], &GiParams::default(), &NoProgress);
    let env = out.environment.unwrap()[0];
    assert!((env.x - 0.7 * (1.0 - out.ao[0])).abs() < 1e-4, "environment {env} ao {}", out.ao[0]);
    assert!(out.indirect.unwrap()[0].max_element() < 1e-6);
    // No dome: no environment.
    let sun = Light { name: "/Sun".into(), kind: LightKind::Distant { direction: -Vec3::Z, angle_deg: 0.0 }, color: Vec3::ONE };
    assert!(gi(&s, &one(Vec3::new(0.0, 0.0, 0.5), -Vec3::Z), &[sun], &GiParams::default(), &NoProgress).environment.is_none());
}

#[test]
fn latlong_dome_is_oriented() {
    // Upper half bright (1), lower half dark: a receiver looking up (+Y) sees ≈1.
    let (w, h) = (64, 32);
    let texels = (0..w * h).map(|i| if i / w < h / 2 { Vec3::ONE } else { Vec3::ZERO }).collect();
    let env = EnvMap { width: w, height: h, texels };
    let mk = |m: Mat3| Light { name: "/D".into(), kind: LightKind::Dome { texture: Some(env.clone()), local_from_dome: m }, color: Vec3::ONE };
    let empty = Surfels::default();
    let up = gi(&empty, &one(Vec3::ZERO, Vec3::Y), &[mk(Mat3::IDENTITY)], &GiParams::default(), &NoProgress).environment.unwrap()[0];
    let down = gi(&empty, &one(Vec3::ZERO, -Vec3::Y), &[mk(Mat3::IDENTITY)], &GiParams::default(), &NoProgress).environment.unwrap()[0];
    assert!(up.x > 0.98 && down.x < 0.02, "up {up} down {down}");
    // Dome rotated so that its +Y is local +Z (a Z-up stage).
    let z_up = Mat3::from_rotation_x(PI / 2.0);
    let up_z = gi(&empty, &one(Vec3::ZERO, Vec3::Z), &[mk(z_up)], &GiParams::default(), &NoProgress).environment.unwrap()[0];
    assert!(up_z.x > 0.98, "rotated: {up_z}");
}

#[test]
fn second_bounce_adds_light() {
    // Two facing lit planes: more bounces, more indirect light.
    let mut s = plane(0.0, 0.1, 30, Vec3::Z, 1.6, Vec3::splat(0.8));
    s.extend(&plane(1.0, 0.1, 30, -Vec3::Z, 1.6, Vec3::splat(0.8)));
    s.radiosity.iter_mut().for_each(|r| *r = Vec3::splat(1.0));
    let light = [Light { name: "/Sun".into(), kind: LightKind::Distant { direction: -Vec3::Z, angle_deg: 0.0 }, color: Vec3::ONE }];
    let r = one(Vec3::new(0.0, 0.0, 0.5), Vec3::Z);
    let b1 = gi(&s, &r, &light, &GiParams::default(), &NoProgress).indirect.unwrap()[0];
    let b2 = gi(&s, &r, &light, &GiParams { bounces: 2, ..GiParams::default() }, &NoProgress).indirect.unwrap()[0];
    // One bounce: radiosity 1 over ≈ the covered fraction (≈0.9); the second
    // adds albedo 0.8 × what a point of one plane sees of the other (≈0.6 on
    // average) × the covered fraction: ≈0.45, and at most 0.8.
    assert!(b1.x > 0.8 && b1.x <= 1.0, "one bounce {b1}");
    assert!(b2.x > b1.x + 0.3 && b2.x < b1.x + 0.8, "two bounces {b2} vs {b1}");
}

#[test]
fn max_distance_and_falloff() {
    let mut s = Surfels::default();
    s.push(Vec3::new(0.0, 0.0, 2.0), -Vec3::Z, PI, Vec3::ONE, true);
    let base = exact(32);
    let full = ao1(&s, Vec3::ZERO, Vec3::Z, &base);
    assert!((full - 0.2).abs() < 0.01);
    assert_eq!(ao1(&s, Vec3::ZERO, Vec3::Z, &GiParams { max_distance: Some(1.5), ..base.clone() }), 0.0);
    let poly = ao1(&s, Vec3::ZERO, Vec3::Z, &GiParams { max_distance: Some(4.0), falloff: Falloff::Polynomial, ..base.clone() });
    // Hits at distance ≈ 2 … 2.24 weigh (1 - d/4) ≈ 0.5 … 0.44.
    assert!(poly > 0.4 * full && poly < 0.5 * full, "polynomial {poly} vs {full}");
    let expo = ao1(&s, Vec3::ZERO, Vec3::Z, &GiParams { falloff: Falloff::Exponential, falloff_power: 0.5, ..base.clone() });
    assert!(expo > 0.32 * full && expo < 0.37 * full, "exponential {expo} vs {full}");
}

#[test]
fn cone_angle_narrows_the_gather() {
    // A disc of half-angle 45° on the axis: a 30° cone is fully covered.
    let mut s = Surfels::default();
    s.push(Vec3::Z, -Vec3::Z, PI, Vec3::ONE, true);
    let got = ao1(&s, Vec3::ZERO, Vec3::Z, &GiParams { cone_angle: 30.0, ..exact(32) });
    assert!(got > 0.99, "{got}");
}

#[test]
fn clamp_off_over_darkens_dense_hair() {
    let s = clumpy_cloud(300, 25, 3);
    let r = Receivers { p: s.p[600..1600].to_vec(), n: s.n[600..1600].to_vec(), ..Default::default() };
    let on = gi(&s, &r, &[], &GiParams::default(), &NoProgress);
    let off = gi(&s, &r, &[], &GiParams { clamp: false, ..GiParams::default() }, &NoProgress);
    let m = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    assert!(m(&off.ao) > m(&on.ao) + 0.02, "clamp off {} on {}", m(&off.ao), m(&on.ao));
}

#[test]
fn bent_normal_leans_away_from_a_wall() {
    // A wall at x = 0.3 (facing -X), receiver looking up.
    let mut s = Surfels::default();
    for i in 0..40 {
        for j in 0..40 {
            s.push(Vec3::new(0.3, i as f32 * 0.05 - 1.0, j as f32 * 0.05 - 1.0), -Vec3::X, 0.004, Vec3::ONE, false);
        }
    }
    let out = gi(&s, &one(Vec3::ZERO, Vec3::Z), &[], &GiParams { bent_normals: true, ..GiParams::default() }, &NoProgress);
    let b = out.bent_normal.unwrap()[0];
    assert!((b.length() - 1.0).abs() < 1e-4 && b.x < -0.2 && b.z > 0.5, "bent normal {b}");
}

#[test]
fn deterministic_across_thread_counts() {
    let mut s = clumpy_cloud(100, 15, 5);
    let lights = [
        Light { name: "/Sun".into(), kind: LightKind::Distant { direction: Vec3::new(0.3, 0.2, -1.0).normalize(), angle_deg: 2.0 }, color: Vec3::ONE },
        Light { name: "/Dome".into(), kind: LightKind::Dome { texture: None, local_from_dome: Mat3::IDENTITY }, color: Vec3::splat(0.3) },
    ];
    let r = Receivers { p: s.p.iter().step_by(3).copied().collect(), n: s.n.iter().step_by(3).copied().collect(), ..Default::default() };
    let params = GiParams { bent_normals: true, bounces: 2, ..GiParams::default() };
    let run = |n: usize, s: &mut Surfels| {
        rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap().install(|| {
            direct_lighting(s, &lights, &params);
            let out = gi(s, &r, &lights, &params, &NoProgress);
            (s.radiosity.clone(), out.ao, out.indirect.unwrap(), out.bent_normal.unwrap(), out.environment.unwrap())
        })
    };
    let a = run(1, &mut s);
    let b = run(2, &mut s);
    assert!(a.0 == b.0 && a.1 == b.1 && a.2 == b.2 && a.3 == b.3 && a.4 == b.4);
    assert!(a.2.iter().any(|c| c.x > 0.0));
}

#[test]
fn ao_in_unit_interval_and_finite() {
    let mut rng = Rng::new(99);
    for trial in 0..4 {
        let mut s = Surfels::default();
        for _ in 0..3000 {
            let p = Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()) * 2.0;
            s.push(p, rng.unit_vector(), 0.003 + 0.01 * rng.next_f32(), Vec3::ONE, rng.next_f32() < 0.5);
        }
        // Some degenerate surfels: zero area, coincident points.
        s.push(Vec3::ONE, Vec3::Z, 0.0, Vec3::ONE, true);
        for _ in 0..20 {
            s.push(Vec3::splat(0.5), Vec3::X, 0.01, Vec3::ONE, true);
        }
        s.radiosity.iter_mut().for_each(|r| *r = Vec3::splat(0.5));
        let r = Receivers { p: (0..300).map(|_| Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()) * 2.4 - Vec3::splat(0.2)).collect(), n: (0..300).map(|i| if i % 7 == 0 { Vec3::ZERO } else { rng.unit_vector() }).collect(), ..Default::default() };
        let params = GiParams { clamp: trial % 2 == 0, sort_bleeding: trial < 2, mode: if trial == 3 { GiMode::Exact } else { GiMode::Approx }, ..GiParams::default() };
        let light = [Light { name: "/Sun".into(), kind: LightKind::Distant { direction: -Vec3::Z, angle_deg: 0.0 }, color: Vec3::ONE }];
        let out = gi(&s, &r, &light, &params, &NoProgress);
        assert!(out.ao.iter().all(|a| (0.0..=1.0).contains(a)), "trial {trial}");
        assert!(out.indirect.unwrap().iter().all(|c| c.is_finite() && c.min_element() >= 0.0), "trial {trial}");
        assert!(out.ao.iter().any(|&a| a > 0.2), "trial {trial}: the cloud should occlude");
    }
}

#[test]
fn params_json_roundtrip_and_unknown_fields() {
    let p = GiParams { mode: GiMode::Exact, max_distance: Some(3.0), falloff: Falloff::Polynomial, ..GiParams::default() };
    let j = serde_json::to_string(&p).unwrap();
    assert!(j.contains("\"mode\":\"exact\"") && j.contains("\"falloff\":\"polynomial\""), "{j}");
    let back: GiParams = serde_json::from_str(&j).unwrap();
    assert_eq!(back, p);
    let d: GiParams = serde_json::from_str("{}").unwrap();
    assert_eq!(d, GiParams::default());
    assert!(serde_json::from_str::<GiParams>("{\"maxsolidangle\": 0.1}").is_err());
}


/// One strand piece seen from a receiver at the origin looking up: the AO of
/// a small piece is its solid angle `area · sin(θ_t) / d²` times the cosine
/// to the normal of the pixel it lands in (a piece that small lands in one),
/// over π — zero when the receiver looks along the strand.
#[test]
fn strand_piece_projected_area_is_exact_for_every_direction() {
    let h = 2.0f32;
    let (length, area) = (0.02f32, 4e-4f32); // ρ = 0.5 · min(area/length, length) = 0.01
    for (centre, tangent) in [
        (Vec3::new(0.0, 0.0, h), Vec3::X),
        (Vec3::new(0.0, 0.0, h), Vec3::new(1.0, 0.0, 1.0).normalize()),
        (Vec3::new(0.0, 0.0, h), Vec3::new(0.2, 0.5, 1.0).normalize()),
        (Vec3::new(1.0, 0.5, h), Vec3::Y),
        (Vec3::new(-1.5, 0.0, 1.0), Vec3::new(0.3, 0.9, -0.2).normalize()),
    ] {
        let mut s = Surfels::default();
        s.push_strand(centre, Vec3::Z, tangent, length, area, Vec3::ONE, 0.0);
        let d = centre.normalize();
        let rho = 0.01f32;
        let sin_t = (1.0 - d.dot(tangent).powi(2)).max(0.0).sqrt();
        for res in [16, 32] {
            let layout = CubeLayout::new(res);
            let pixel = layout.dir[layout.pixel_of(d)];
            let want = area * sin_t / (centre.length_squared() + rho * rho) * pixel.dot(Vec3::Z) / PI;
            let got = ao1(&s, Vec3::ZERO, Vec3::Z, &exact(res as u32));
            assert!((got - want).abs() <= 0.005 * want, "res {res} centre {centre} tangent {tangent}: {got} vs {want}");
        }
    }
    // Along the tangent: nothing, exactly, in exact and approx mode.
    let mut s = Surfels::default();
    for k in 0..50 {
        s.push_strand(Vec3::new(0.0, 0.0, 1.0 + 0.02 * k as f32), Vec3::X, Vec3::Z, 0.02, 0.01, Vec3::ONE, 0.0);
    }
    assert_eq!(ao1(&s, Vec3::ZERO, Vec3::Z, &exact(16)), 0.0);
    assert_eq!(ao1(&s, Vec3::ZERO, Vec3::Z, &GiParams::default()), 0.0);
}

/// Cosine-weighted transmittance from `x` (looking up +Z) through the box
/// [−half, half]² × [z0, z0 + l] of extinction `sigma`: stratified over the
/// cosine-weighted hemisphere (μ² and φ uniform).
fn box_transmittance(x: Vec3, half: f32, z0: f32, l: f32, sigma: f64) -> f64 {
    let n = 400;
    let mut sum = 0.0f64;
    for i in 0..n {
        for j in 0..n {
            let mu = (((i as f64) + 0.5) / n as f64).sqrt();
            let phi = ((j as f64) + 0.5) / n as f64 * std::f64::consts::TAU;
            let s = (1.0 - mu * mu).sqrt();
            let d = [s * phi.cos(), s * phi.sin(), mu];
            let o = [x.x as f64, x.y as f64, x.z as f64];
            let (lo, hi) = ([-half as f64, -half as f64, z0 as f64], [half as f64, half as f64, (z0 + l) as f64]);
            let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
            for k in 0..3 {
                if d[k].abs() < 1e-12 {
                    if o[k] < lo[k] || o[k] > hi[k] {
                        t1 = -1.0;
                    }
                    continue;
                }
                let (a, b) = ((lo[k] - o[k]) / d[k], (hi[k] - o[k]) / d[k]);
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
            let path = (t1 - t0).max(0.0);
            sum += (-sigma * path).exp();
        }
    }
    sum / (n * n) as f64
}

/// A box of random, isotropically oriented thin strand pieces over a
/// receiver: the strands' projected area per volume is σ = (N · A · π/4) / V
/// (Cauchy), a ray through path s is blocked with probability 1 − exp(−σs)
/// (random cylinders), so AO = 1 − the cosine-weighted mean of exp(−σs).
/// The strands composite as transmittance, not as summed and clamped
/// coverage, in exact and approx mode.
#[test]
fn random_strand_slab_has_the_transmittance_of_random_cylinders() {
    let mut rng = Rng::new(11);
    let (half, z0, l) = (3.0f32, 0.5f32, 1.0f32);
    let volume = (2.0 * half) * (2.0 * half) * l;
    // Pieces as wide as long (area = length²), a tenth of the slab's thickness.
    let length = 0.1f32;
    let area = length * length;
    let receivers = Receivers { p: (0..5).map(|i| Vec3::new(0.3 * i as f32 - 0.6, 0.1 * i as f32, 0.0)).collect(), n: vec![Vec3::Z; 5], ..Default::default() };
    for sigma in [0.5f32, 1.0, 2.0] {
        let n = (sigma * volume / (area * PI / 4.0)).round() as usize;
        let mut s = Surfels::default();
        let mut r = Rng::new(rng.next_u64());
        for _ in 0..n {
            let p = Vec3::new((2.0 * r.next_f32() - 1.0) * half, (2.0 * r.next_f32() - 1.0) * half, z0 + r.next_f32() * l);
            let t = loop {
                let v = Vec3::new(2.0 * r.next_f32() - 1.0, 2.0 * r.next_f32() - 1.0, 2.0 * r.next_f32() - 1.0);
                if v.length_squared() <= 1.0 && v.length_squared() > 1e-4 {
                    break v.normalize();
                }
            };
            s.push_strand(p, Vec3::Z, t, length, area, Vec3::ONE, 0.0);
        }
        let want: Vec<f64> = receivers.p.iter().map(|&x| 1.0 - box_transmittance(x, half, z0, l, sigma as f64)).collect();
        for params in [exact(16), GiParams::default()] {
            let out = gi(&s, &receivers, &[], &params, &NoProgress);
            for (got, want) in out.ao.iter().zip(&want) {
                assert!((*got as f64 - want).abs() < 0.02, "σ {sigma} ({n} strands) mode {:?}: {got} vs {want}", params.mode);
            }
        }
    }
}

/// A decimated groom (one strand in five, with five times the area) against
/// the whole: with the near field (every strand within its radius), the
/// receivers' AO is close to that of the whole groom; without it, the
/// decimated strands stand far from the receivers' real neighbours.
#[test]
fn near_field_stands_in_for_the_decimated_neighbours() {
    let mut r = Rng::new(5);
    let (n_strands, n_along, length, width) = (400usize, 40usize, 2.0f32, 0.01f32);
    let piece = length / n_along as f32;
    let mut roots = Vec::new();
    for _ in 0..n_strands {
        roots.push(Vec3::new(r.next_f32() * 0.6 - 0.3, 0.0, r.next_f32() * 0.6 - 0.3));
    }
    let mut all = Surfels::default();
    let mut decimated = Surfels::default();
    let mut near = NearHair { radius: 0.1, ..Default::default() };
    for (s, root) in roots.iter().enumerate() {
        for k in 0..n_along {
            let p = *root + Vec3::Y * (piece * (k as f32 + 0.5));
            all.push_strand(p, Vec3::X, Vec3::Y, piece, width * piece, Vec3::ONE, 0.0);
            near.push(p, Vec3::Y, piece, width * piece, s as u64);
            if s % 5 == 0 {
                decimated.push_strand(p, Vec3::X, Vec3::Y, piece, 5.0 * width * piece, Vec3::ONE, 0.0);
            }
        }
    }
    // Receivers on the baked strands, looking sideways (+x) out of the middle.
    let mut receivers = Receivers::default();
    for s in (0..n_strands).step_by(5).take(20) {
        receivers.p.push(roots[s] + Vec3::Y * 1.0);
        receivers.n.push(Vec3::X);
        receivers.strand.push(s as u64);
    }
    let params = GiParams::default();
    let mean = |v: &[f32]| v.iter().map(|&a| a as f64).sum::<f64>() / v.len() as f64;
    // The whole groom, the receiver's own strand left out as the near field leaves it out.
    let whole: Vec<f32> = (0..receivers.p.len())
        .map(|i| {
            let own = receivers.strand[i] as usize;
            let mut s = Surfels::default();
            for k in 0..all.len() {
                if k / n_along != own {
                    s.push_strand(all.p[k], all.n[k], all.tangent[k], all.length[k], all.area[k], Vec3::ONE, 0.0);
                }
            }
            ao1(&s, receivers.p[i], receivers.n[i], &params)
        })
        .collect();
    // As the pipeline does: each decimated strand spread over its bundle.
    let keys: Vec<u64> = (0..decimated.len()).map(|k| (k / n_along) as u64).collect();
    let spacing = other_strand_spacing(&decimated.p, &keys);
    decimated.spread = spacing.into_iter().map(bundle_radius_from_spacing).collect();
    let with_near = gi_near(&decimated, Some(&near), &receivers, &[], &params, &NoProgress).ao;
    let without = gi(&decimated, &receivers, &[], &params, &NoProgress).ao;
    let err = |v: &[f32]| v.iter().zip(&whole).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / v.len() as f64;
    assert!(mean(&whole) > 0.1, "the scene should occlude: {}", mean(&whole));
    assert!(err(&with_near) < 0.02, "near field: {} against {} (without: {})", mean(&with_near), mean(&whole), mean(&without));
    assert!(err(&with_near) < 0.5 * err(&without), "near {} vs without {}", err(&with_near), err(&without));
}

#[test]
fn near_pieces_are_stored_as_strand_surfels() {
    // The near field's columns hold what `Surfels::push_strand` would: the
    // tangent normalised, no tangent or length for a degenerate piece.
    let cases = [
        (Vec3::new(0.0, 2.0, 0.0), 0.5),
        (Vec3::new(0.3, -0.4, 1.2), 0.01),
        (Vec3::ZERO, 0.5),
        (Vec3::X, 0.0),
        (Vec3::Y, -1.0),
        (Vec3::Z, f32::INFINITY),
        (Vec3::new(f32::NAN, 0.0, 0.0), 0.5),
    ];
    let mut s = Surfels::default();
    let mut near = NearHair::default();
    for (k, &(t, l)) in cases.iter().enumerate() {
        let p = Vec3::new(k as f32, 1.0, -2.0);
        s.push_strand(p, Vec3::ZERO, t, l, 0.25 * k as f32, Vec3::ZERO, 0.0);
        near.push(p, t, l, 0.25 * k as f32, 7 + k as u64);
    }
    let bits = |v: &[Vec3]| v.iter().map(|x| x.to_array().map(f32::to_bits)).collect::<Vec<_>>();
    assert_eq!(near.len(), cases.len());
    assert_eq!(bits(&near.p), bits(&s.p));
    assert_eq!(bits(&near.tangent), bits(&s.tangent));
    assert_eq!(near.length.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), s.length.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
    assert_eq!(near.area, s.area);
    assert_eq!(near.strand, (7..7 + cases.len() as u64).collect::<Vec<_>>());
    // The usable ones keep their length; the degenerate ones have none.
    assert_eq!(near.length.iter().filter(|&&l| l > 0.0).count(), 2);
}

/// A gather's result is a function of its receiver alone, not of what the
/// same scratch gathered before (rayon hands each job a fresh one, and which
/// receivers share one depends on the work stealing): the near strands of
/// the first receiver a scratch sees are composited as those of every later
/// one, their fullness tracked for the occlusion culling.
#[test]
fn gather_does_not_depend_on_the_scratch_history() {
    use super::gather::{gather, Near, Own, Scratch};
    let mut r = Rng::new(9);
    let (n_strands, n_along, length, width) = (600usize, 40usize, 2.0f32, 0.02f32);
    let piece = length / n_along as f32;
    let mut decimated = Surfels::default();
    let mut near = NearHair { radius: 0.1, ..Default::default() };
    let mut roots = Vec::new();
    for s in 0..n_strands {
        let root = Vec3::new(r.next_f32() * 0.5 - 0.25, 0.0, r.next_f32() * 0.5 - 0.25);
        roots.push(root);
        for k in 0..n_along {
            let p = root + Vec3::Y * (piece * (k as f32 + 0.5));
            near.push(p, Vec3::Y, piece, width * piece, s as u64);
            if s % 5 == 0 {
                decimated.push_strand(p, Vec3::X, Vec3::Y, piece, 5.0 * width * piece, Vec3::ONE, 0.0);
            }
        }
    }
    let params = GiParams::default();
    let layout = CubeLayout::new(params.resolution as usize);
    let tree = octree::Octree::build(&decimated);
    let index = crate::spatial::PointIndex::new(&near.p);
    let cfg = gather_cfg(&params, &layout, None, true, Some(Near { hair: &near, index: &index, radiance: &[], joints_from: None }));
    let receivers: Vec<(Vec3, Vec3, Own)> = (0..n_strands)
        .step_by(7)
        .map(|s| {
            let n = if s % 2 == 0 { Vec3::X } else { Vec3::new(0.3, 1.0, -0.2) };
            (roots[s] + Vec3::Y * (0.2 + 1.5 * (s as f32 / n_strands as f32)), n, Own { strand: s as u64, radiosity: Vec3::new(0.2, 0.1, 0.05) })
        })
        .collect();
    let key = |o: &GatherOut| (o.ao.to_bits(), o.indirect.to_array().map(f32::to_bits), o.n_clusters, o.n_culled, o.n_strands);
    let fresh: Vec<_> = receivers.iter().map(|&(p, n, own)| key(&gather(&tree, &cfg, p, n, own, None, &mut Scratch::new(&layout)))).collect();
    assert!(fresh.iter().any(|k| k.3 > 0), "the scene should cull");
    let mut s = Scratch::new(&layout);
    let forward: Vec<_> = receivers.iter().map(|&(p, n, own)| key(&gather(&tree, &cfg, p, n, own, None, &mut s))).collect();
    let mut backward: Vec<_> = receivers.iter().rev().map(|&(p, n, own)| key(&gather(&tree, &cfg, p, n, own, None, &mut s))).collect();
    backward.reverse();
    for i in 0..receivers.len() {
        assert_eq!(forward[i], fresh[i], "receiver {i}: a used scratch against a fresh one");
        assert_eq!(backward[i], fresh[i], "receiver {i}: in reverse order against a fresh scratch");
    }
}

/// Strands much wider than the volume's voxel are not fibres at its scale:
/// the far hair stays the clusters' (and says so), and a ground far from
/// the strands is shaded as the cluster gather shades it; thin strands go
/// to the volume.
#[test]
fn strands_wider_than_the_voxel_keep_the_cluster_far_field() {
    let build = |width: f32| {
        let mut s = Surfels::default();
        let mut near = NearHair { radius: 0.2, ..Default::default() };
        for c in 0..15 {
            let root = Vec3::new(0.2 * (c % 4) as f32, 0.0, 0.2 * (c / 4) as f32);
            for k in 0..20 {
                let p = root + Vec3::Y * (0.2 * k as f32 + 0.1);
                s.push_strand(p, Vec3::X, Vec3::Y, 0.2, width * 0.2, Vec3::ONE, 0.0);
                near.push(p, Vec3::Y, 0.2, width * 0.2, c as u64);
            }
        }
        (s, near)
    };
    // Ground receivers well away from the strands, looking up.
    let receivers = Receivers { p: (0..4).map(|i| Vec3::new(3.0 + i as f32, -1.0, 3.0)).collect(), n: vec![Vec3::Y; 4], ..Default::default() };
    let params = GiParams::default();
    let (s, near) = build(1000.0);
    let wide = gi_near(&s, Some(&near), &receivers, &[], &params, &NoProgress);
    assert_eq!(wide.stats.far.model, FarModel::Clusters);
    assert!(wide.stats.far.thick_fraction > 0.99, "{}", wide.stats.far.thick_fraction);
    let clusters = gi_near(&s, Some(&near), &receivers, &[], &GiParams { far: FarModel::Clusters, ..params.clone() }, &NoProgress);
    assert_eq!(wide.ao, clusters.ao);
    assert!(wide.ao.iter().all(|&a| a > 0.2), "{:?}", wide.ao);
    // The voxel is half the near radius, 0.1: strands half as wide are
    // thick, a tenth as wide are not.
    let (s, near) = build(0.05);
    let half = gi_near(&s, Some(&near), &receivers, &[], &params, &NoProgress);
    assert_eq!((half.stats.far.model, half.stats.far.thick_fraction), (FarModel::Clusters, 1.0));
    let (s, near) = build(0.01);
    assert_eq!(gi_near(&s, Some(&near), &receivers, &[], &params, &NoProgress).stats.far.model, FarModel::Volume);
    let (s, near) = build(0.001);
    let thin = gi_near(&s, Some(&near), &receivers, &[], &params, &NoProgress);
    assert_eq!(thin.stats.far.model, FarModel::Volume);
    assert_eq!(thin.stats.far.thick_fraction, 0.0);
    assert_eq!(thin.stats.far.fallback, None);
    assert!(wide.stats.far.fallback.as_deref().is_some_and(|w| w.contains("wider than a quarter of the voxel")), "{:?}", wide.stats.far.fallback);
    // A distance limit is the clusters' to honour (the sweeps run to the
    // grid's edge): the far hair beyond it is not seen.
    let limited = GiParams { max_distance: Some(0.5), ..params.clone() };
    let near_only = gi_near(&s, Some(&near), &receivers, &[], &limited, &NoProgress);
    assert_eq!(near_only.stats.far.model, FarModel::Clusters);
    assert!(near_only.stats.far.fallback.as_deref().is_some_and(|w| w.contains("max_distance")), "{:?}", near_only.stats.far.fallback);
    assert!(thin.ao.iter().all(|&a| a > 0.0), "{:?}", thin.ao);
    assert!(near_only.ao.iter().all(|&a| a == 0.0), "the ground is 1 from the strands: {:?}", near_only.ao);
}

/// A long straight opaque strand of radius r, its axis D from a receiver
/// whose normal points at it, occludes sin α = r / D of the cosine-weighted
/// hemisphere (the wedge |γ| < α about the axis, for every elevation). Cut
/// into near pieces, those wider than three pixels ray-cast as mitred
/// tubes (the rest, far along it, splatted), straight or bent across the
/// receiver's view; a receiver inside it does not see it.
#[test]
fn a_thick_near_strand_occludes_its_wedge() {
    let params = GiParams::default();
    let layout = CubeLayout::new(params.resolution as usize);
    let tree = octree::Octree::build(&Surfels::default());
    let (d, half_len) = (1.0f32, 60.0f32);
    // Pieces at least as long as the strand is wide, as the near field cuts
    // them (half the near radius, four or more bundle radii).
    for (r, pieces, zigzag) in [(0.45f32, 120usize, 0.0f32), (0.6, 100, 0.0), (0.6, 100, 0.2)] {
        let mut near = NearHair { radius: 1.5 * half_len, ..Default::default() };
        // Along z at x = d; `zigzag`: every piece tilted alternately by that
        // angle (radians) in the yz-plane, across the receiver's view, the
        // axis wobbling by ±step·tan(zigzag)/2 about y = 0.
        let step = 2.0 * half_len / pieces as f32;
        let mut a = Vec3::new(d, -0.5 * step * zigzag.tan(), -half_len);
        for k in 0..pieces {
            let tilt = if k % 2 == 0 { zigzag } else { -zigzag };
            let t = Vec3::new(0.0, tilt.sin(), tilt.cos());
            let l = step / tilt.cos();
            let b = a + t * l;
            near.push((a + b) * 0.5, t, l, 2.0 * r * l, 7);
            a = b;
        }
        let own = Own { strand: 0, radiosity: Vec3::ZERO };
        let ao_at = |near: &NearHair, x: Vec3| {
            let index = crate::spatial::PointIndex::new(&near.p);
            let cfg = gather_cfg(&params, &layout, None, false, Some(Near { hair: near, index: &index, radiance: &[], joints_from: None }));
            gather(&tree, &cfg, x, Vec3::X, own, None, &mut Scratch::new(&layout))
        };
        let out = ao_at(&near, Vec3::ZERO);
        assert!(out.n_strands_raster > 0, "the strand should be ray-cast");
        // The strand's finite length, the zigzag's wobble (0.12 across the
        // view at 1), the pixels and the far pieces splatted take under 0.015
        // from r/D.
        let want = r / d;
        assert!((out.ao - want).abs() < 0.015, "r {r} zigzag {zigzag}: AO {} against {want}", out.ao);
        // A receiver inside the strand does not see it.
        let inside = ao_at(&near, Vec3::new(d - 0.5 * r, 0.0, 0.0));
        assert!(inside.ao < 1e-6, "inside the strand: AO {}", inside.ao);
    }
}

#[test]
fn a_strand_reflects_as_a_round_lambertian_strand() {
    // One strand along x, nothing to shadow it. A sun at θ to it gives the
    // circumference's mean irradiance E₀·sin θ / π; a uniform dome of L all
    // round πL, as a flat surface under the sky gets.
    let albedo = Vec3::new(0.5, 0.4, 0.3);
    let lit = |light: Light, samples: u32| {
        let mut s = Surfels::default();
        s.push_strand(Vec3::ZERO, Vec3::Z, Vec3::X, 0.1, 0.001, albedo, 0.0);
        direct_lighting(&mut s, &[light], &GiParams { light_samples: samples, ..GiParams::default() });
        (s.radiosity[0], s.side[0])
    };
    let sun = |d: Vec3| Light { name: "/Sun".into(), kind: LightKind::Distant { direction: -d, angle_deg: 0.0 }, color: Vec3::ONE };
    for theta in [90.0f32, 30.0] {
        let t = theta.to_radians();
        let (r, side) = lit(sun(Vec3::new(t.cos(), t.sin(), 0.0)), 1);
        let want = albedo * (t.sin() / PI) / PI;
        assert!((r - want).abs().max_element() < 1e-6, "θ {theta}: {r}, want {want}");
        // Lit from +y across the strand: seen from there the lit side, from
        // below none of it; the one-light curve, within its 0.02.
        for (alpha, v) in [(0.0f32, Vec3::Y), (90.0, Vec3::Z), (180.0, -Vec3::Y), (60.0, Vec3::new(0.0, 0.5, 0.75f32.sqrt()))] {
            let a = alpha.to_radians();
            let exact = ((PI - a) * a.cos() + a.sin()) * PI / 4.0;
            let got = side.share(v);
            assert!((got - exact).abs() < 0.02, "θ {theta}, α {alpha}: share {got}, exact {exact}");
        }
    }
    let dome = Light { name: "/D".into(), kind: LightKind::Dome { texture: None, local_from_dome: Mat3::IDENTITY }, color: Vec3::ONE };
    let (r, side) = lit(dome, 4096);
    assert!((r - albedo).abs().max_element() < 0.01 * albedo.x, "dome: {r}, want {albedo}");
    // Lit the same all round: the same share from every side.
    for v in [Vec3::Y, -Vec3::Y, Vec3::Z, -Vec3::Z] {
        assert!((side.share(v) - 1.0).abs() < 0.02, "dome share {v}: {}", side.share(v));
    }
    // A strand without a side (not lit, or a disc) is the same all round.
    assert_eq!(Side::default().share(Vec3::Y), 1.0);
}

#[test]
fn the_side_of_many_lights_is_the_mean_of_their_curves() {
    // Two suns across the strand, one twice the other: the share seen from
    // any side is the weighted mean of the one-light shares.
    let mut s = Surfels::default();
    s.push_strand(Vec3::ZERO, Vec3::Z, Vec3::X, 0.1, 0.001, Vec3::ONE, 0.0);
    let (a, b) = (Vec3::Y, Vec3::new(0.0, -0.6, 0.8));
    let suns = [
        Light { name: "/A".into(), kind: LightKind::Distant { direction: -a, angle_deg: 0.0 }, color: Vec3::splat(2.0) },
        Light { name: "/B".into(), kind: LightKind::Distant { direction: -b, angle_deg: 0.0 }, color: Vec3::ONE },
    ];
    direct_lighting(&mut s, &suns, &GiParams::default());
    let one = |l: Vec3, v: Vec3| {
        let c = l.dot(v).clamp(-1.0, 1.0);
        let al = c.acos();
        ((PI - al) * c + al.sin()) * PI / 4.0
    };
    for k in 0..12 {
        let phi = k as f32 * PI / 6.0;
        let v = Vec3::new(0.0, phi.cos(), phi.sin());
        let want = (2.0 * one(a, v) + one(b, v)) / 3.0;
        let got = s.side[0].share(v);
        assert!((got - want).abs() < 0.02, "view {phi}: {got}, want {want}");
    }
}

#[test]
fn a_mesh_behind_the_far_hair_shows_through_it_in_colour() {
    // A receiver looking up at a red ceiling (radiosity set by hand) through
    // a slab of black hair far beyond its near field: the far hair (a
    // volume, composited after the micro-buffer) lies in front of the
    // ceiling, so the ceiling's colour reaches the receiver only through the
    // hair's transmittance; the AO does not depend on the order.
    let mut rng = Rng::new(17);
    let (width, piece) = (0.01f32, 0.1f32);
    let mut hair = Surfels::default();
    let mut near = NearHair { radius: 0.1, ..Default::default() };
    // Projected area 1.5 per unit area of the slab: e^−1.5 ≈ 0.22 across it.
    let n = (1.5 * 16.0 / (width * piece)) as usize;
    for i in 0..n {
        let p = Vec3::new(rng.next_f32() * 4.0 - 2.0, rng.next_f32() * 4.0 - 2.0, 1.0 + 0.4 * rng.next_f32());
        let a = rng.next_f32() * std::f32::consts::TAU;
        let t = Vec3::new(a.cos(), a.sin(), 0.0);
        hair.push_strand(p, Vec3::Z, t, piece, width * piece, Vec3::ONE, 0.0);
        near.push(p, t, piece, width * piece, i as u64);
    }
    let ceiling = plane(3.0, 0.1, 80, -Vec3::Z, 1.0, Vec3::ONE);
    let mut with_hair = ceiling.clone();
    with_hair.extend(&hair);
    let lit = |s: &mut Surfels| {
        s.radiosity = (0..s.len()).map(|i| if s.two_sided[i] { Vec3::ZERO } else { Vec3::X }).collect();
    };
    let mut bare = ceiling.clone();
    lit(&mut bare);
    lit(&mut with_hair);
    let receivers = Receivers { p: vec![Vec3::ZERO], n: vec![Vec3::Z], ..Default::default() };
    let sun = [Light { name: "/Sun".into(), kind: LightKind::Distant { direction: -Vec3::Z, angle_deg: 0.0 }, color: Vec3::ONE }];
    let params = GiParams::default();
    let open = gi_near(&bare, None, &receivers, &sun, &params, &NoProgress);
    let behind = gi_near(&with_hair, Some(&near), &receivers, &sun, &params, &NoProgress);
    assert_eq!(behind.stats.far.model, FarModel::Volume);
    let (c0, c1) = (open.indirect.as_ref().unwrap()[0].x, behind.indirect.as_ref().unwrap()[0].x);
    assert!(c0 > 0.3, "the bare ceiling's colour {c0}");
    // Through e^−1.5 at normal incidence, less at a slant: about a fifth.
    assert!(c1 < 0.4 * c0 && c1 > 0.05 * c0, "through the hair {c1}, bare {c0}");
    assert!(behind.ao[0] >= open.ao[0] - 1e-3, "ao {} against {}", behind.ao[0], open.ao[0]);
}

#[test]
fn near_strands_show_the_lit_hairs_radiance_to_any_receiver() {
    // A mesh receiver under strands within its near field: they show the
    // radiance of the lit hair about them (here 1, the same all round), not
    // the receiver's own radiosity (a mesh vertex has none: they were black).
    let mut rng = Rng::new(5);
    let mut hair = Surfels::default();
    let mut near = NearHair { radius: 0.5, ..Default::default() };
    for i in 0..400 {
        let p = Vec3::new(rng.next_f32() * 0.4 - 0.2, rng.next_f32() * 0.4 - 0.2, 0.1 + 0.1 * rng.next_f32());
        let a = rng.next_f32() * std::f32::consts::TAU;
        let t = Vec3::new(a.cos(), a.sin(), 0.0);
        hair.push_strand(p, Vec3::Z, t, 0.05, 0.002 * 0.05, Vec3::ONE, 0.0);
        near.push(p, t, 0.05, 0.002 * 0.05, i as u64);
    }
    hair.radiosity = vec![Vec3::ONE; hair.len()];
    let receivers = Receivers { p: vec![Vec3::ZERO], n: vec![Vec3::Z], ..Default::default() };
    let sun = [Light { name: "/Sun".into(), kind: LightKind::Distant { direction: -Vec3::Z, angle_deg: 0.0 }, color: Vec3::ONE }];
    let out = gi_near(&hair, Some(&near), &receivers, &sun, &GiParams::default(), &NoProgress);
    let (ao, ind) = (out.ao[0], out.indirect.unwrap()[0]);
    assert!(ao > 0.1, "ao {ao}");
    // Radiance 1 over the occluded part: indirect ≈ ao.
    assert!((ind.x - ao).abs() < 0.1 * ao, "indirect {ind}, ao {ao}");
}

#[test]
fn the_meshes_maps_see_a_lit_ceiling_as_its_closed_form() {
    // A lit square ceiling (radiosity by hand) over receivers looking up
    // from under its middle, its edge and beside it; a tuft of strands far
    // below them (so that the far hair is the volume, out of their view).
    // The ceiling is beyond every receiver's near radius: with the maps its
    // AO is the form factor of the square, and its colour the radiosity
    // times that.
    let mut rng = Rng::new(23);
    let mut hair = Surfels::default();
    let mut near = NearHair { radius: 0.3, ..Default::default() };
    for i in 0..300 {
        let p = Vec3::new(rng.next_f32() - 0.5, rng.next_f32() - 0.5, -4.0 - 0.3 * rng.next_f32());
        let a = rng.next_f32() * std::f32::consts::TAU;
        let t = Vec3::new(a.cos(), a.sin(), 0.0);
        hair.push_strand(p, Vec3::Z, t, 0.05, 0.002 * 0.05, Vec3::ONE, 0.0);
        near.push(p, t, 0.05, 0.002 * 0.05, i as u64);
    }
    let (h, half) = (1.5f32, 3.0f32);
    let mut s = plane(h, 0.1, 60, -Vec3::Z, 1.0, Vec3::ONE);
    s.extend(&hair);
    let col = Vec3::new(0.8, 0.4, 0.2);
    s.radiosity = (0..s.len()).map(|i| if s.two_sided[i] { Vec3::ZERO } else { col }).collect();
    let xs: Vec<f32> = (0..21).map(|i| -5.0 + 0.5 * i as f32).collect();
    let receivers = Receivers { p: xs.iter().map(|&x| Vec3::new(x, 0.4, 0.0)).collect(), n: vec![Vec3::Z; xs.len()], ..Default::default() };
    let sun = [Light { name: "/Sun".into(), kind: LightKind::Distant { direction: -Vec3::Z, angle_deg: 0.0 }, color: Vec3::ONE }];
    // With a shared direction per micro-buffer pixel (far_resolution =
    // resolution) every pixel reads its own ray: the closed form to the
    // pixels' sampling (a binary ray per pixel: off where the edge passes
    // overhead between pixel centres); at the default
    // 216 directions the edge is interpolated between directions 15–26°
    // apart. Either way the errors cancel along the row.
    let run = |far_resolution: u32| {
        let params = GiParams { far_meshes: super::FarMeshes::Maps, far_resolution, far_color_resolution: far_resolution, ..GiParams::default() };
        gi_near(&s, Some(&near), &receivers, &sun, &params, &NoProgress)
    };
    let (fine, shared) = (run(12), run(6));
    assert_eq!((fine.stats.far.model, fine.stats.far.meshes), (FarModel::Volume, super::FarMeshes::Maps));
    // The form factor of a rectangle with a corner above the point, odd in
    // each extent: the square is four of them.
    let corner = |a: f32, b: f32| {
        let (x, y) = (a / h, b / h);
        let (sx, sy) = ((1.0 + x * x).sqrt(), (1.0 + y * y).sqrt());
        (x / sx * (y / sx).atan() + y / sy * (x / sy).atan()) / std::f32::consts::TAU
    };
    let py = 0.4;
    let want: Vec<f32> = xs.iter().map(|&px| corner(half - px, half - py) + corner(half + px, half - py) + corner(half - px, half + py) + corner(half + px, half + py)).collect();
    // (Measured: worst 0.020, mean 0.007 per pixel; worst 0.039, mean 0.008
    // at 216 directions.)
    for (out, each, mean) in [(&fine, 0.03, 0.01), (&shared, 0.05, 0.012)] {
        let err: Vec<f32> = (0..xs.len()).map(|i| out.ao[i] - want[i]).collect();
        let worst = err.iter().fold(0.0f32, |m, e| m.max(e.abs()));
        let mae = err.iter().map(|e| e.abs()).sum::<f32>() / err.len() as f32;
        assert!(worst < each && mae < mean, "ao against the closed form: worst {worst}, mean {mae}: {err:?}");
        // The colour is the ceiling's radiosity over what it covers.
        let ind = out.indirect.as_ref().unwrap();
        for i in 0..xs.len() {
            assert!((ind[i] - col * out.ao[i]).length() < 0.01 * col.length() * out.ao[i] + 1e-4, "x = {}: indirect {}, ao {}", xs[i], ind[i], out.ao[i]);
        }
    }
    // Under the middle the ceiling covers most of the sky, beside it little.
    assert!(fine.ao[10] > 0.8 && fine.ao[0] < 0.15, "{:?}", fine.ao);
}
