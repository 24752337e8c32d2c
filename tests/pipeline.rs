//! Cross-stage tests: the fade stage against GI (the seed's "overly dark
//! occlusion at the root of the hair"), what a scene does not need is skipped,
//! and the whole pipeline gives the same bytes on 1 and 2 threads.

use glam::{DVec3, Vec3};
use hairgi::bvh::TriangleBvh;
use hairgi::fade::{self, FadeParams};
use hairgi::gi::{self, GiParams, Receivers, Surfels};
use hairgi::pipeline::{self, Params};
use hairgi::types::{
    CurveBasis, CurveType, CurveWrap, Frame, HairCurves, HairPoints, Interpolation, Light, LightKind, Mesh,
    NoProgress, Primvar,
};

/// A square grid mesh in the plane y = `y`, facing +Y, `n` quads a side.
fn plane(y: f32, half: f32, n: usize) -> Mesh {
    let mut points = Vec::new();
    for j in 0..=n {
        for i in 0..=n {
            let x = -half + 2.0 * half * i as f32 / n as f32;
            let z = -half + 2.0 * half * j as f32 / n as f32;
            points.push(Vec3::new(x, y, z));
        }
    }
    let mut idx = Vec::new();
    for j in 0..n {
        for i in 0..n {
            let a = (j * (n + 1) + i) as i32;
            let b = a + 1;
            let c = a + (n + 1) as i32 + 1;
            let d = a + (n + 1) as i32;
            // Counter-clockwise seen from +Y.
            idx.extend_from_slice(&[a, d, c, b]);
        }
    }
    Mesh {
        name: "/Ground".into(),
        points,
        face_vertex_counts: vec![4; n * n],
        face_vertex_indices: idx,
        hole_indices: vec![],
        albedo: None,
        collide: true,
    }
}

/// A clump of vertical strands with roots at height `y0`, as hair points with
/// normals +Y (so the ground is at every root's horizon).
fn clump_points(y0: f32) -> HairPoints {
    let mut pts = HairPoints::default();
    let (n_strands, n_along, length, width) = (64, 40, 2.0f32, 0.02f32);
    for s in 0..n_strands {
        let a = s as f32 * 2.399_963; // golden angle: an even disc of roots
        let r = 0.25 * ((s as f32 + 0.5) / n_strands as f32).sqrt();
        for k in 0..n_along {
            let u = (k as f32 + 0.5) / n_along as f32;
            pts.p.push(Vec3::new(r * a.cos(), y0 + u * length, r * a.sin()));
            pts.width.push(width);
            pts.area.push(width * length / n_along as f32 * 4.0);
            pts.color.push(Vec3::splat(0.3));
            pts.prim.push(0);
            pts.curve.push(s as u32);
            pts.u.push(u);
            pts.normal.push(Vec3::Y);
        }
    }
    pts
}

struct Shaded {
    root_ao: f32,
    ground_ao_under_roots: f32,
}

fn shade(y0: f32, with_fade: bool, distance: f32) -> Shaded {
    let tri = hairgi::mesh::triangulate(&plane(0.0, 3.0, 60), Vec3::splat(0.5)).unwrap().0;
    let mut pts = clump_points(y0);
    if with_fade {
        let bvh = TriangleBvh::build(&[&tri]);
        fade::fade(&mut pts, &bvh, &FadeParams { distance: Some(distance), ..Default::default() });
    }
    let params = GiParams::default();
    let (mut surfels, _) = gi::mesh_surfels(std::slice::from_ref(&tri), params.mesh_spacing_for(std::slice::from_ref(&tri)));
    for i in 0..pts.len() {
        let w = pts.fade.get(i).copied().unwrap_or(1.0);
        surfels.push(pts.p[i], pts.normal[i], pts.area[i] * w, pts.color[i], true);
    }
    let roots: Vec<usize> = (0..pts.len()).filter(|&i| pts.u[i] < 0.2).collect();
    let ground: Vec<usize> = (0..tri.positions.len())
        .filter(|&v| {
            let p = tri.positions[v];
            (p.x * p.x + p.z * p.z).sqrt() < 0.25
        })
        .collect();
    let mut receivers = Receivers::default();
    for &i in &roots {
        receivers.p.push(pts.p[i]);
        receivers.n.push(Vec3::Y);
    }
    for &v in &ground {
        receivers.p.push(tri.positions[v]);
        receivers.n.push(Vec3::Y);
    }
    let out = gi::gi(&surfels as &Surfels, &receivers, &[], &params, &NoProgress);
    let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len() as f32;
    Shaded { root_ao: mean(&out.ao[..roots.len()]), ground_ao_under_roots: mean(&out.ao[roots.len()..]) }
}

// Issue 4: "a strand lying on a mesh gets no darker at its root than a strand
// 2 fade distances away would from the same neighbours".
#[test]
fn fade_keeps_roots_on_a_mesh_no_darker_than_roots_away_from_it() {
    let d = 0.3;
    let touching = shade(0.0, true, d);
    let away = shade(2.0 * d, true, d);
    assert!(touching.root_ao <= away.root_ao + 0.01, "roots on the mesh {} vs away {}", touching.root_ao, away.root_ao);
    // The skin under the roots is what goes black without fade (seed, section 4).
    let unfaded = shade(0.0, false, d);
    assert!(
        touching.ground_ao_under_roots < unfaded.ground_ao_under_roots - 0.2,
        "skin under the roots: faded {} vs unfaded {}",
        touching.ground_ao_under_roots,
        unfaded.ground_ao_under_roots
    );
    assert!(touching.root_ao < unfaded.root_ao, "faded {} vs unfaded {}", touching.root_ao, unfaded.root_ao);
}

/// A small frame: a tuft of B-spline curves over a ground mesh, a camera-less
/// scene with optional lights.
fn frame(lights: Vec<Light>, with_mesh: bool) -> Frame {
    let mut points = Vec::new();
    let mut counts = Vec::new();
    let mut widths = Vec::new();
    for s in 0..200 {
        let a = s as f32 * 2.399_963;
        let r = 0.6 * ((s as f32 + 0.5) / 200.0).sqrt();
        let root = Vec3::new(r * a.cos(), 0.02, r * a.sin());
        for k in 0..8 {
            let t = k as f32 / 7.0;
            points.push(root + Vec3::new(0.3 * t * t * a.cos(), 1.5 * t, 0.3 * t * t * a.sin()));
            widths.push(0.02 * (1.0 - 0.7 * t));
        }
        counts.push(8);
    }
    let hair = HairCurves {
        name: "/Tuft".into(),
        curve_type: CurveType::Cubic,
        basis: CurveBasis::Bspline,
        wrap: CurveWrap::Nonperiodic,
        curve_vertex_counts: counts,
        points,
        widths: Some(Primvar { values: widths, interpolation: Interpolation::Vertex }),
        display_color: None,
        curve_ids: None,
    };
    Frame {
        time: 1.0,
        origin: DVec3::ZERO,
        hair: vec![hair],
        meshes: if with_mesh { vec![plane(0.0, 2.0, 20)] } else { vec![] },
        camera: None,
        lights,
    }
}

fn sun() -> Light {
    Light { name: "/Sun".into(), kind: LightKind::Distant { direction: Vec3::new(0.3, -1.0, 0.2).normalize(), angle_deg: 0.0 }, color: Vec3::ONE }
}

fn run(frame: &Frame) -> pipeline::FrameResult {
    let params = Params { bake: hairgi::bake::BakeParams { curve_fraction: 0.5, ..Default::default() }, ..Default::default() };
    let (plan, _) = pipeline::plan(frame, &params);
    pipeline::run_frame(frame, &plan, &params, &NoProgress)
}

#[test]
fn a_scene_without_lights_gets_no_colour_bleeding_and_says_so() {
    let r = run(&frame(vec![], true));
    assert!(r.ao.is_some());
    assert!(r.indirect.is_none());
    assert!(r.meshes[0].indirect.is_none() && r.meshes[0].ao.is_some());
    assert!(r.report.skipped_stages.iter().any(|s| s.stage == "colour bleeding" && s.reason.contains("no lights")));
    let with_light = run(&frame(vec![sun()], true));
    let ind = with_light.indirect.expect("lights give colour bleeding");
    assert_eq!(ind.len(), with_light.points.len());
    assert!(ind.iter().all(|c| c.is_finite() && c.min_element() >= 0.0));
    assert!(ind.iter().any(|c| c.max_element() > 0.0));
}

#[test]
fn a_scene_without_meshes_skips_fade_and_says_so() {
    let r = run(&frame(vec![], false));
    assert!(r.points.fade.is_empty());
    assert!(r.report.skipped_stages.iter().any(|s| s.stage == "fade" && s.reason.contains("no collision meshes")));
    assert!(r.report.stages.iter().all(|s| s.stage != "fade"));
    let with_mesh = run(&frame(vec![], true));
    assert_eq!(with_mesh.points.fade.len(), with_mesh.points.len());
}

#[test]
fn every_stage_reports_time_and_counts() {
    let r = run(&frame(vec![sun()], true));
    let names: Vec<&str> = r.report.stages.iter().map(|s| s.stage.as_str()).collect();
    for stage in ["bake", "filter", "normals", "triangulate", "fade", "surfels", "direct", "gi"] {
        assert!(names.contains(&stage), "{stage} missing from {names:?}");
    }
    let filter = r.report.stages.iter().find(|s| s.stage == "filter").unwrap();
    assert!(filter.n_out < filter.n_in, "the filter drops interior points");
    assert!(r.report.prefilter_over_gi.is_some());
    let ao = r.ao.unwrap();
    assert!(ao.iter().all(|a| (0.0..=1.0).contains(a)));
}

#[test]
fn the_pipeline_gives_the_same_result_on_one_and_two_threads() {
    let f = frame(vec![sun()], true);
    let on = |n: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap();
        pool.install(|| run(&f))
    };
    let (a, b) = (on(1), on(2));
    assert_eq!(a.points, b.points);
    assert_eq!(a.ao, b.ao);
    assert_eq!(a.indirect, b.indirect);
    // The transfer stage: values on every CV.
    assert!(!a.cvs.is_empty() && a.cvs.iter().all(|(_, v)| !v.ao.is_empty()));
    assert_eq!(a.cvs, b.cvs);
    assert_eq!(a.meshes.len(), b.meshes.len());
    for (ma, mb) in a.meshes.iter().zip(&b.meshes) {
        assert_eq!(ma.ao, mb.ao);
        assert_eq!(ma.indirect, mb.indirect);
    }
}

#[test]
fn bad_parameters_are_refused_by_name() {
    for (json, name) in [
        (r#"{"bake": {"curve_fraction": 0}}"#, "bake.curve_fraction"),
        (r#"{"filter": {"radius": -1}}"#, "radius"),
        (r#"{"gi": {"cone_angle": 120}}"#, "gi.cone_angle"),
        (r#"{"fade": {"distance": -2}}"#, "fade.distance"),
        (r#"{"gi": {"nope": 1}}"#, "nope"),
        (r#"{"transfer": {"k": 0}}"#, "transfer.k"),
    ] {
        let e = Params::from_json(json).unwrap_err();
        assert!(e.contains(name), "{json}: {e}");
    }
    assert!(Params::from_json("{}").is_ok());
}


/// The by-value entry points (what the bridge calls: no copy of the hair for
/// validation) give what the borrowing ones give, on a frame with an invalid
/// curve among valid ones (the transfer's per-CV validity comes from the sets).
#[test]
fn owned_frames_give_the_same_result() {
    let mut f = frame(vec![sun()], true);
    f.hair[0].points[3 * 8 + 2] = Vec3::NAN; // curve 3 is dropped by validation
    let params = Params { bake: hairgi::bake::BakeParams { curve_fraction: 0.5, ..Default::default() }, ..Default::default() };
    let (plan, plan_report) = pipeline::plan(&f, &params);
    let (plan_owned, plan_report_owned) = pipeline::plan_owned(f.clone(), &params);
    assert_eq!(plan, plan_owned);
    assert_eq!(plan_report.hair_prims.len(), plan_report_owned.hair_prims.len());
    let a = pipeline::run_frame(&f, &plan, &params, &NoProgress);
    let b = pipeline::run_frame_owned(f.clone(), &plan_owned, &params, &NoProgress);
    assert_eq!(a.points, b.points);
    assert_eq!(a.ao, b.ao);
    assert_eq!(a.indirect, b.indirect);
    assert!(!a.cvs.is_empty());
    assert_eq!(a.cvs, b.cvs);
    assert_eq!(a.hair_names, b.hair_names);
    assert_eq!(a.report.hair_prims[0].cvs, f.hair[0].points.len());
    assert_eq!(b.report.hair_prims[0].cvs, f.hair[0].points.len());
    assert_eq!(a.report.hair_prims[0].invalid_curves, vec![3]);
    assert_eq!(b.report.hair_prims[0].invalid_curves, vec![3]);
}

#[test]
fn curve_receivers_give_each_cv_its_own_gather_deep_in_the_hair() {
    // The tuft on its ground: the filter keeps the points at the hair's
    // surface, so the cloud's transfer gives a root CV inside the tuft the
    // surface's values; with receivers at every CV (a ratio large enough
    // for a stride of 1) the roots, deep in the tuft and on the ground, are
    // much more occluded than the tips and than the cloud made them.
    let frame = frame(vec![sun()], true);
    let bake = hairgi::bake::BakeParams { curve_fraction: 0.5, ..Default::default() };
    let at = |ratio: f32| {
        let params = Params { bake: bake.clone(), transfer: hairgi::transfer::TransferParams { curve_receivers: ratio, ..Default::default() }, ..Default::default() };
        let (plan, _) = pipeline::plan(&frame, &params);
        let r = pipeline::run_frame(&frame, &plan, &params, &NoProgress);
        let stats = r.report.stages.iter().find(|s| s.stage == "transfer").and_then(|s| s.stats.clone()).expect("transfer stats");
        (r.cvs[0].1.ao.clone(), r.cvs[0].1.indirect.clone().expect("indirect"), stats)
    };
    let (cloud, _, stats0) = at(0.0);
    let (own, own_ind, stats) = at(16.0);
    assert!(stats0.get("curve_receivers").is_none());
    assert_eq!(stats["curve_receivers"]["stride"], 1, "{stats}");
    assert_eq!(stats["curve_receivers"]["receivers"], 1600, "{stats}");
    assert!(own.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)));
    assert!(own_ind.iter().all(|v| v.is_finite() && v.min_element() >= 0.0));
    // What a renderer reads at the roots (at the ground, inside the tuft)
    // against the tips (outside it): the CVs' values blended by the basis.
    let (set, _) = hairgi::curves::validate(frame.hair[0].clone()).expect("a valid tuft");
    let read = |v: &[f32], u: f32| (0..200).map(|c| set.vertex_f32(c, &v[8 * c..8 * c + 8], u) as f64).sum::<f64>() / 200.0;
    let (root_own, tip_own, root_cloud) = (read(&own, 0.0), read(&own, 1.0), read(&cloud, 0.0));
    assert!(root_own > tip_own + 0.1, "root {root_own} tip {tip_own}");
    // (Measured: 0.888 against 0.851; the CVs themselves, 0.942 against 0.896.)
    assert!(root_own > root_cloud + 0.025, "with receivers at the roots {root_own}, from the cloud {root_cloud}");
}
