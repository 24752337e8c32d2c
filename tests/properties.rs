//! Property tests of the core stages through the public API: random point
//! clouds, meshes, surfels and curve sets, degenerate ones included
//! (coincident, collinear, coplanar and duplicated points, tiny and huge
//! scales, far from the origin, very few points).
//!
//! Every stage must give finite values in their documented ranges: unit
//! normals ([`normals::DEGENERATE_NORMAL`] where the field has no direction),
//! fade weights in [0, 1], ambient occlusion in [0, 1], colour bleeding and
//! environment finite and >= 0; and the same bits on 1 and 2 rayon threads.
//!
//! Case counts are kept small (GI ones especially) so that the file runs in
//! well under a minute in `--release`; `PROPTEST_CASES=n` runs n cases of each.

use glam::{Mat3, Vec3};
use hairgi::bake::BakeParams;
use hairgi::bvh::TriangleBvh;
use hairgi::fade::{self, FadeParams};
use hairgi::filter::{self, FilterParams};
use hairgi::gi::{self, GiMode, GiParams, Receivers, Surfels};
use hairgi::normals::{self, DEGENERATE_FIELD_LENGTH, DEGENERATE_NORMAL};
use hairgi::pipeline::{self, Params};
use hairgi::types::{
    CurveBasis, CurveType, CurveWrap, EnvMap, Frame, HairCurves, HairPoints, Interpolation, Light, LightKind, Mesh,
    NoProgress, Primvar, TriMesh,
};
use proptest::prelude::*;

// ---------------------------------------------------------------------------
// Helpers

/// `n` cases, or `PROPTEST_CASES` when set (for longer hunts).
fn cases(n: u32) -> ProptestConfig {
    ProptestConfig::with_cases(std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(n))
}

/// Runs `f` on a fresh pool of `n` rayon threads.
fn on_threads<T: Send>(n: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap().install(f)
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn bits3(v: &[Vec3]) -> Vec<[u32; 3]> {
    v.iter().map(|x| x.to_array().map(f32::to_bits)).collect()
}

/// Every column of a point cloud, as bits (vector columns flattened).
fn point_bits(p: &HairPoints) -> Vec<Vec<u32>> {
    let flat = |v: &[Vec3]| bits3(v).concat();
    vec![flat(&p.p), bits(&p.width), bits(&p.area), flat(&p.color), p.prim.clone(), p.curve.clone(), bits(&p.u), flat(&p.normal), bits(&p.fade)]
}

fn is_unit(n: Vec3) -> bool {
    n.is_finite() && (n.length() - 1.0).abs() < 1e-5
}

fn in_unit_interval(x: f32) -> bool {
    (0.0..=1.0).contains(&x)
}

fn non_negative_finite(c: Vec3) -> bool {
    c.is_finite() && c.min_element() >= 0.0
}

// ---------------------------------------------------------------------------
// Strategies

/// How a random cloud is made degenerate.
#[derive(Clone, Copy, Debug)]
enum Shape {
    /// As drawn: uniform in a cube.
    Cube,
    /// On one line through the origin.
    Collinear,
    /// In one plane.
    Coplanar,
    /// Every point at the first point.
    Coincident,
    /// Every point drawn twice (exact duplicates).
    Duplicated,
    /// Snapped to four cluster centres, with a 1e-6 relative jitter.
    Clustered,
}

fn shape() -> impl Strategy<Value = Shape> {
    prop_oneof![
        3 => Just(Shape::Cube),
        1 => Just(Shape::Collinear),
        1 => Just(Shape::Coplanar),
        1 => Just(Shape::Coincident),
        1 => Just(Shape::Duplicated),
        1 => Just(Shape::Clustered),
    ]
}

/// A cloud in a box of half-size `scale` centred on `offset`.
#[derive(Clone, Debug)]
struct Cloud {
    p: Vec<Vec3>,
    scale: f32,
    shape: Shape,
}

fn v3(range: std::ops::RangeInclusive<f32>) -> impl Strategy<Value = Vec3> + Clone {
    (range.clone(), range.clone(), range).prop_map(|(x, y, z)| Vec3::new(x, y, z))
}

/// Scales 1e-4 to 1e4 and, now and then, far from the origin.
fn placement() -> impl Strategy<Value = (f32, Vec3)> {
    (-4i32..=4, prop_oneof![3 => Just(Vec3::ZERO), 1 => v3(-1.0..=1.0).prop_map(|v| v * 1e3)])
        .prop_map(|(e, off)| {
            let scale = 10f32.powi(e);
            (scale, off * scale)
        })
}

fn cloud(max_points: usize) -> impl Strategy<Value = Cloud> {
    (prop::collection::vec(v3(-1.0..=1.0), 1..=max_points), shape(), placement(), v3(-1.0..=1.0)).prop_map(
        |(raw, shape, (scale, offset), axis)| {
            let axis = axis.try_normalize().unwrap_or(Vec3::X);
            let p: Vec<Vec3> = match shape {
                Shape::Cube => raw,
                Shape::Collinear => raw.iter().map(|v| axis * v.x).collect(),
                Shape::Coplanar => raw.iter().map(|v| v - axis * v.dot(axis)).collect(),
                Shape::Coincident => vec![raw[0]; raw.len()],
                Shape::Duplicated => raw.iter().flat_map(|&v| [v, v]).collect(),
                Shape::Clustered => {
                    let centres = [Vec3::new(0.5, 0.5, 0.5), Vec3::new(-0.5, 0.2, 0.1), Vec3::new(0.1, -0.6, 0.3), Vec3::ZERO];
                    raw.iter().enumerate().map(|(i, v)| centres[i % 4] + *v * 1e-6).collect()
                }
            };
            Cloud { p: p.into_iter().map(|v| v * scale + offset).collect(), scale, shape }
        },
    )
}

/// Hair points on a cloud: widths and areas at the cloud's scale (some zero),
/// and, now and then, a NaN or infinite position (the filter drops those).
fn hair_points() -> impl Strategy<Value = (HairPoints, f32, Shape)> {
    (cloud(150), any::<u64>(), prop::bool::weighted(0.15)).prop_map(|(c, seed, poison)| {
        let mut r = hairgi::rng::SplitMix64::new(seed);
        let n = c.p.len();
        let mut p = c.p;
        if poison && n > 1 {
            p[n / 2] = Vec3::new(f32::NAN, 0.0, 0.0);
            p[n - 1] = Vec3::splat(f32::INFINITY);
        }
        let width: Vec<f32> = (0..n).map(|_| if r.next_f32() < 0.1 { 0.0 } else { 0.01 * c.scale * r.next_f32() }).collect();
        let area: Vec<f32> = width.iter().map(|w| w * 0.1 * c.scale).collect();
        let points = HairPoints {
            p,
            width,
            area,
            color: (0..n).map(|_| Vec3::new(r.next_f32(), r.next_f32(), r.next_f32())).collect(),
            prim: vec![0; n],
            curve: (0..n as u32).collect(),
            u: vec![0.5; n],
            ..Default::default()
        };
        (points, c.scale, c.shape)
    })
}

fn filter_params() -> impl Strategy<Value = FilterParams> {
    (
        prop_oneof![Just(None), (-2i32..=1, 1.0f32..10.0).prop_map(|(e, m)| Some(m * 10f32.powi(e)))],
        0.0f32..=1.0,
        0.0f32..=0.34,
        prop_oneof![Just(0.0f32), 0.0f32..=0.5],
        prop_oneof![Just(0.0f32), Just(0.25f32), 0.0f32..=1.0],
        prop_oneof![Just(1.0f32), 0.05f32..=1.0],
        any::<u64>(),
    )
        .prop_map(|(radius, interior_threshold, volume_threshold, thin_spacing, eval_spacing, neighbour_fraction, seed)| {
            // `radius` is drawn relative to the cloud's scale; see the caller.
            FilterParams { radius, interior_threshold, volume_threshold, thin_spacing, eval_spacing, neighbour_fraction, seed }
        })
}

/// A triangle mesh for fade and GI: a closed box, a ground quad grid, or a
/// soup of random (often degenerate) triangles and quads.
fn mesh(scale: f32) -> impl Strategy<Value = Mesh> {
    let soup = (prop::collection::vec(v3(-1.5..=1.5), 3..24), prop::collection::vec((any::<u32>(), any::<u32>(), any::<u32>(), any::<u32>(), any::<bool>()), 1..16))
        .prop_map(move |(pts, faces)| {
            let n = pts.len() as u32;
            let mut counts = Vec::new();
            let mut idx = Vec::new();
            for (a, b, c, d, quad) in faces {
                counts.push(if quad { 4 } else { 3 });
                idx.extend([a % n, b % n, c % n].map(|i| i as i32));
                if quad {
                    idx.push((d % n) as i32);
                }
            }
            Mesh {
                name: "/Soup".into(),
                points: pts.into_iter().map(|p| p * scale).collect(),
                face_vertex_counts: counts,
                face_vertex_indices: idx,
                hole_indices: vec![],
                albedo: None,
                collide: true,
            }
        });
    let boxed = (v3(0.1..=1.5), v3(-0.5..=0.5)).prop_map(move |(half, centre)| cuboid(half * scale, centre * scale));
    let ground = (-1.0f32..=1.0, 1usize..6).prop_map(move |(y, n)| grid(y * scale, 2.0 * scale, n));
    prop_oneof![soup, boxed, ground]
}

/// A closed axis-aligned box, faces outwards (counter-clockwise seen from outside).
fn cuboid(half: Vec3, centre: Vec3) -> Mesh {
    let points: Vec<Vec3> = (0..8)
        .map(|i| centre + half * Vec3::new(if i & 1 == 0 { -1.0 } else { 1.0 }, if i & 2 == 0 { -1.0 } else { 1.0 }, if i & 4 == 0 { -1.0 } else { 1.0 }))
        .collect();
    let faces = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
    Mesh {
        name: "/Box".into(),
        points,
        face_vertex_counts: vec![4; 6],
        face_vertex_indices: faces.iter().flatten().copied().collect(),
        hole_indices: vec![],
        albedo: None,
        collide: true,
    }
}

/// A square grid in the plane y = `y`, facing +Y, `n` quads a side.
fn grid(y: f32, half: f32, n: usize) -> Mesh {
    let mut points = Vec::new();
    for j in 0..=n {
        for i in 0..=n {
            points.push(Vec3::new(-half + 2.0 * half * i as f32 / n as f32, y, -half + 2.0 * half * j as f32 / n as f32));
        }
    }
    let mut idx = Vec::new();
    for j in 0..n {
        for i in 0..n {
            let a = (j * (n + 1) + i) as i32;
            idx.extend_from_slice(&[a, a + (n + 1) as i32, a + (n + 1) as i32 + 1, a + 1]);
        }
    }
    Mesh {
        name: "/Ground".into(),
        points,
        face_vertex_counts: vec![4; n * n],
        face_vertex_indices: idx,
        hole_indices: vec![],
        albedo: Some(Primvar { values: vec![Vec3::new(0.8, 0.3, 0.1)], interpolation: Interpolation::Constant }),
        collide: true,
    }
}

fn triangulated(m: &Mesh) -> TriMesh {
    hairgi::mesh::triangulate(m, Vec3::splat(0.5)).expect("generated meshes index their own points").0
}

/// Lights at the scene's scale: none, a sun (sharp or soft), a sphere light,
/// a constant or textured dome.
fn lights(scale: f32) -> impl Strategy<Value = Vec<Light>> {
    let colour = || v3(0.0..=4.0);
    let dir = v3(-1.0..=1.0).prop_map(|d| d.try_normalize().unwrap_or(-Vec3::Y));
    let sun = (dir, prop_oneof![Just(0.0f32), 0.0f32..=10.0], colour())
        .prop_map(|(direction, angle_deg, color)| Light { name: "/Sun".into(), kind: LightKind::Distant { direction, angle_deg }, color });
    let sphere = (v3(-3.0..=3.0), 0.0f32..=0.5, colour()).prop_map(move |(p, r, color)| Light {
        name: "/Bulb".into(),
        kind: LightKind::Sphere { position: p * scale, radius: r * scale },
        color,
    });
    let dome = (colour(), prop::option::of(prop::collection::vec(v3(0.0..=2.0), 8))).prop_map(|(color, tex)| Light {
        name: "/Dome".into(),
        kind: LightKind::Dome { texture: tex.map(|texels| EnvMap { width: 4, height: 2, texels }), local_from_dome: Mat3::from_rotation_y(0.7) },
        color,
    });
    prop_oneof![
        1 => Just(vec![]),
        2 => sun.prop_map(|l| vec![l]),
        1 => sphere.prop_map(|l| vec![l]),
        1 => dome.prop_map(|l| vec![l]),
    ]
}

fn gi_params(scale: f32) -> impl Strategy<Value = GiParams> {
    (
        (prop_oneof![3 => Just(GiMode::Approx), 1 => Just(GiMode::Exact)], 0.005f32..=0.5, 1u32..=12, prop_oneof![Just(0.0f32), Just(1e-3f32)]),
        (prop::option::of(0.1f32..=4.0), prop_oneof![Just(gi::Falloff::None), Just(gi::Falloff::Exponential), Just(gi::Falloff::Polynomial)], 0.0f32..=3.0),
        (1.0f32..=90.0, any::<bool>(), any::<bool>(), 1u32..=3, any::<bool>(), 1u32..=6),
        (any::<bool>(), any::<bool>(), any::<bool>()),
        (any::<bool>(), 1u32..=8, 0.25f32..=2.0, 1u32..=8, any::<bool>()),
    )
        .prop_map(move |((mode, max_solid_angle, resolution, bias), (max_distance, falloff, falloff_power), (cone_angle, clamp, sort_bleeding, bounces, bent_normals, light_samples), (discs, occlude_dropped, near_field), (volume, far_resolution, far_voxel, far_color_resolution, maps))| GiParams {
            mode,
            max_solid_angle,
            resolution,
            bias: bias * scale,
            max_distance: max_distance.map(|d| d * scale),
            falloff,
            // A rate (1/scene units) for the exponential, an exponent otherwise.
            falloff_power: if falloff == gi::Falloff::Exponential { falloff_power / scale } else { falloff_power },
            cone_angle,
            clamp,
            sort_bleeding,
            bounces,
            bent_normals,
            mesh_spacing: None,
            light_samples,
            hair: if discs { gi::HairModel::Discs } else { gi::HairModel::Strands },
            occlude_dropped,
            near_field,
            far: if volume { gi::FarModel::Volume } else { gi::FarModel::Clusters },
            far_resolution,
            far_color_resolution,
            far_voxel,
            far_max_voxels: 1 << 20,
            mesh_max_solid_angle: 2.0 * max_solid_angle,
            far_meshes: if maps { gi::FarMeshes::Maps } else { gi::FarMeshes::Clusters },
        })
}

// ---------------------------------------------------------------------------
// Normals

/// An f32 that is often one of the edge cases.
fn special() -> impl Strategy<Value = f32> {
    prop_oneof![
        Just(f32::NAN),
        Just(f32::INFINITY),
        Just(f32::NEG_INFINITY),
        Just(f32::MAX),
        Just(-f32::MAX),
        Just(f32::MIN_POSITIVE),
        Just(1e-45f32),
        Just(0.0f32),
        Just(-0.0f32),
        -1.0f32..=1.0,
    ]
}

proptest! {
    #![proptest_config(cases(256))]

    /// Any field value, NaN, infinite, subnormal or huge, gives a unit normal:
    /// its direction, or DEGENERATE_NORMAL (counted) when it has none.
    #[test]
    fn normals_are_unit_for_any_field(field in prop::collection::vec(
        prop_oneof![
            (any::<u32>(), any::<u32>(), any::<u32>()).prop_map(|(x, y, z)| Vec3::new(f32::from_bits(x), f32::from_bits(y), f32::from_bits(z))),
            (v3(-1.0..=1.0), -40i32..=38).prop_map(|(v, e)| v * 10f32.powi(e)),
            (special(), special(), special()).prop_map(|(x, y, z)| Vec3::new(x, y, z)),
        ],
        0..64,
    )) {
        let (n, n_degenerate) = normals::normals(&field);
        prop_assert_eq!(n.len(), field.len());
        let mut expected_degenerate = 0;
        for (&v, &n) in field.iter().zip(&n) {
            prop_assert!(is_unit(n), "field {v:?} gave normal {n:?}");
            let length = v.as_dvec3().length();
            if v.is_finite() && length >= DEGENERATE_FIELD_LENGTH as f64 {
                let cos = n.as_dvec3().dot(v.as_dvec3()) / length;
                prop_assert!(cos > 1.0 - 1e-6, "field {v:?} gave normal {n:?} (cos {cos})");
            } else {
                prop_assert_eq!(n, DEGENERATE_NORMAL);
                expected_degenerate += 1;
            }
        }
        prop_assert_eq!(n_degenerate, expected_degenerate);
    }
}

// ---------------------------------------------------------------------------
// Filter and normals

proptest! {
    #![proptest_config(cases(64))]

    /// The filter on any cloud: kept rows in order with consistent columns,
    /// a finite field of length <= 1, unit normals, the area accounted for,
    /// and the same bits on 1 and 2 threads.
    #[test]
    fn filter_gives_unit_normals_and_the_same_bits_on_any_thread_count(
        (points, scale, shape) in hair_points(),
        params in filter_params(),
    ) {
        let params = FilterParams { radius: params.radius.map(|r| r * scale), ..params };
        let run = |threads| {
            let points = points.clone();
            on_threads(threads, || filter::filter(points, &params))
        };
        let out = run(1).map_err(|e| TestCaseError::fail(format!("{shape:?}: {e}")))?;
        let n = out.points.len();
        prop_assert_eq!(out.field.len(), n);
        prop_assert_eq!(out.stats.n_out, n);
        prop_assert_eq!(out.stats.n_in, points.len());
        prop_assert_eq!(out.stats.n_out + out.stats.n_thinned + out.stats.n_interior + out.stats.n_non_finite, points.len());
        for col in [out.points.width.len(), out.points.area.len(), out.points.color.len(), out.points.prim.len(), out.points.curve.len(), out.points.u.len()] {
            prop_assert_eq!(col, n);
        }
        // Kept rows are input rows, in input order (`curve` holds the row index).
        prop_assert!(out.points.curve.windows(2).all(|w| w[0] < w[1]));
        for (k, &row) in out.points.curve.iter().enumerate() {
            prop_assert_eq!(out.points.p[k].to_array().map(f32::to_bits), points.p[row as usize].to_array().map(f32::to_bits));
            prop_assert!(out.points.p[k].is_finite());
            prop_assert!(out.points.area[k].is_finite() && out.points.area[k] >= 0.0);
        }
        if n > 0 {
            prop_assert!(out.stats.radius.is_finite() && out.stats.radius > 0.0, "radius {}", out.stats.radius);
        }
        for (k, f) in out.field.iter().enumerate() {
            prop_assert!(f.is_finite() && f.length() <= 1.0 + 1e-5, "{shape:?} scale {scale}: field {f:?} at kept row {k}");
        }
        let expected_area = out.stats.area_in - out.stats.area_non_finite - out.stats.area_interior;
        prop_assert!(
            (out.stats.area_out - expected_area).abs() <= 1e-5 * out.stats.area_in.max(f64::MIN_POSITIVE),
            "area out {} vs in − dropped {}", out.stats.area_out, expected_area
        );
        let (normal, n_degenerate) = normals::normals(&out.field);
        prop_assert!(n_degenerate <= n);
        for (k, nk) in normal.iter().enumerate() {
            prop_assert!(is_unit(*nk), "{shape:?} scale {scale}: normal {nk:?} from field {:?}", out.field[k]);
        }

        let again = run(2).unwrap();
        prop_assert_eq!(point_bits(&again.points), point_bits(&out.points));
        prop_assert_eq!(bits3(&again.field), bits3(&out.field));
        prop_assert_eq!(format!("{:?}", again.stats), format!("{:?}", out.stats));
    }
}

// ---------------------------------------------------------------------------
// Fade

proptest! {
    #![proptest_config(cases(256))]

    /// The falloff of any x, NaN and infinities included, is in [0, 1], and
    /// it never decreases.
    #[test]
    fn fade_falloff_is_in_unit_interval_and_monotone(
        x in any::<u32>().prop_map(f32::from_bits),
        y in prop_oneof![any::<u32>().prop_map(f32::from_bits), -0.5f32..=1.5],
    ) {
        for f in [fade::Falloff::Smoothstep, fade::Falloff::Smootherstep, fade::Falloff::Linear] {
            let (a, b) = (f.eval(x), f.eval(y));
            prop_assert!(in_unit_interval(a) && in_unit_interval(b), "{f:?}: eval({x}) = {a}, eval({y}) = {b}");
            if x <= y {
                prop_assert!(a <= b, "{f:?} decreases: eval({x}) = {a} > eval({y}) = {b}");
            }
        }
    }
}

proptest! {
    #![proptest_config(cases(64))]

    /// Fade near any mesh: weights in (min_weight, 1] on the kept rows,
    /// counts that add up, and the same bits on 1 and 2 threads.
    #[test]
    fn fade_weights_are_in_unit_interval_and_the_same_on_any_thread_count(
        ((points, scale, shape), m) in hair_points().prop_flat_map(|(p, s, sh)| (Just((p, s, sh)), mesh(s))),
        distance in prop_oneof![Just(None), (-3i32..=1, 1.0f32..10.0).prop_map(|(e, m)| Some(m * 10f32.powi(e)))],
        falloff in prop_oneof![Just(fade::Falloff::Smoothstep), Just(fade::Falloff::Smootherstep), Just(fade::Falloff::Linear)],
        min_weight in prop_oneof![Just(0.0f32), Just(fade::DEFAULT_MIN_WEIGHT), 0.0f32..0.999],
    ) {
        let tri = triangulated(&m);
        let params = FadeParams { distance: distance.map(|d| d * scale), falloff, min_weight };
        let run = |threads| {
            let mut p = points.clone();
            let stats = on_threads(threads, || fade::fade(&mut p, &TriangleBvh::build(&[&tri]), &params));
            (p, stats)
        };
        let (out, stats) = run(1);
        prop_assert_eq!(out.fade.len(), out.len());
        prop_assert_eq!(out.len(), stats.points_out);
        prop_assert_eq!(stats.points_in, points.len());
        prop_assert_eq!(stats.faded_fully + stats.points_out, stats.points_in);
        prop_assert!(stats.points_inside <= stats.faded_fully);
        for col in [out.width.len(), out.area.len(), out.color.len(), out.prim.len(), out.curve.len(), out.u.len()] {
            prop_assert_eq!(col, out.len());
        }
        prop_assert!(stats.distance.is_finite() && stats.distance >= 0.0, "fade distance {}", stats.distance);
        for &w in &out.fade {
            prop_assert!(in_unit_interval(w) && w > min_weight, "{shape:?} scale {scale}: weight {w} (min_weight {min_weight})");
        }
        if let Some(mean) = stats.mean_weight {
            prop_assert!(in_unit_interval(mean));
        }
        if tri.triangles.is_empty() {
            prop_assert!(out.fade.iter().all(|&w| w == 1.0), "no collider, yet faded");
        }

        let (again, stats_again) = run(2);
        prop_assert_eq!(point_bits(&again), point_bits(&out));
        prop_assert_eq!(format!("{stats_again:?}"), format!("{stats:?}"));
    }
}

// ---------------------------------------------------------------------------
// GI

#[derive(Debug, Clone)]
struct GiScene {
    surfels: Surfels,
    receivers: Receivers,
    lights: Vec<Light>,
    params: GiParams,
    scale: f32,
}

fn gi_scene() -> impl Strategy<Value = GiScene> {
    (cloud(100), any::<u64>(), 1usize..=24)
        .prop_flat_map(|(c, seed, n_receivers)| {
            let scale = c.scale;
            (Just((c, seed, n_receivers)), lights(scale), gi_params(scale), prop::option::of(mesh(scale)))
        })
        .prop_map(|((c, seed, n_receivers), lights, params, m)| {
            let mut r = hairgi::rng::SplitMix64::new(seed);
            let scale = c.scale;
            let mut surfels = Surfels::default();
            for &p in &c.p {
                // Hair-like two-sided discs mostly; some zero-area ones.
                let area = if r.next_f32() < 0.1 { 0.0 } else { (0.05 * scale * r.next_f32()).powi(2) * 3.0 };
                let albedo = Vec3::new(r.next_f32(), r.next_f32(), r.next_f32());
                surfels.push(p, r.unit_vector(), area, albedo, r.next_f32() < 0.8);
            }
            let mut receivers = Receivers::default();
            if let Some(m) = &m {
                let tri = triangulated(m);
                let (ms, _) = gi::mesh_surfels(std::slice::from_ref(&tri), GiParams::default().mesh_spacing_for(std::slice::from_ref(&tri)));
                surfels.extend(&ms);
                // Mesh vertices receive with their normals (zero on unused vertices).
                receivers.p.extend_from_slice(&tri.positions);
                receivers.n.extend_from_slice(&tri.vertex_normals);
            }
            for k in 0..n_receivers {
                match k % 3 {
                    // On a surfel, with its normal: must not occlude itself into NaN.
                    0 => {
                        let i = (r.next_u64() % surfels.len() as u64) as usize;
                        receivers.p.push(surfels.p[i]);
                        receivers.n.push(surfels.n[i]);
                    }
                    // Anywhere, looking anywhere.
                    1 => {
                        receivers.p.push(c.p[k % c.p.len()] + r.unit_vector() * scale * r.next_f32());
                        receivers.n.push(r.unit_vector());
                    }
                    // Omnidirectional (documented zero normal).
                    _ => {
                        receivers.p.push(c.p[k % c.p.len()]);
                        receivers.n.push(Vec3::ZERO);
                    }
                }
            }
            GiScene { surfels, receivers, lights, params, scale }
        })
}

struct GiRun {
    radiosity: Vec<Vec3>,
    out: gi::GiOutput,
}

fn run_gi(scene: &GiScene, threads: usize) -> GiRun {
    on_threads(threads, || {
        let mut surfels = scene.surfels.clone();
        gi::direct_lighting(&mut surfels, &scene.lights, &scene.params);
        let out = gi::gi(&surfels, &scene.receivers, &scene.lights, &scene.params, &NoProgress);
        GiRun { radiosity: surfels.radiosity, out }
    })
}

proptest! {
    #![proptest_config(cases(32))]

    /// Direct light and GI on any surfels: radiosity, colour bleeding and
    /// environment finite and >= 0, AO in [0, 1], bent normals unit (or the
    /// receiver's normal), and the same bits on 1 and 2 threads.
    #[test]
    fn gi_ao_is_in_unit_interval_indirect_finite_non_negative_and_thread_independent(scene in gi_scene()) {
        let GiRun { radiosity, out } = run_gi(&scene, 1);
        let nr = scene.receivers.p.len();
        let scale = scene.scale;
        for (i, c) in radiosity.iter().enumerate() {
            prop_assert!(non_negative_finite(*c), "scale {scale}: radiosity {c:?} at surfel {i}");
        }
        prop_assert_eq!(out.ao.len(), nr);
        for (i, &a) in out.ao.iter().enumerate() {
            prop_assert!(in_unit_interval(a), "scale {scale}: ao {a} at receiver {i} ({:?}, n {:?})", scene.receivers.p[i], scene.receivers.n[i]);
        }
        prop_assert_eq!(out.indirect.is_some(), !scene.lights.is_empty());
        if let Some(ind) = &out.indirect {
            prop_assert_eq!(ind.len(), nr);
            for (i, c) in ind.iter().enumerate() {
                prop_assert!(non_negative_finite(*c), "scale {scale}: indirect {c:?} at receiver {i}");
            }
        }
        let has_dome = scene.lights.iter().any(|l| matches!(l.kind, LightKind::Dome { .. }));
        prop_assert_eq!(out.environment.is_some(), has_dome);
        if let Some(env) = &out.environment {
            prop_assert_eq!(env.len(), nr);
            for (i, c) in env.iter().enumerate() {
                prop_assert!(non_negative_finite(*c), "scale {scale}: environment {c:?} at receiver {i}");
            }
        }
        prop_assert_eq!(out.bent_normal.is_some(), scene.params.bent_normals);
        if let Some(bent) = &out.bent_normal {
            for (i, b) in bent.iter().enumerate() {
                prop_assert!(is_unit(*b) || *b == scene.receivers.n[i], "bent normal {b:?} at receiver {i} (n {:?})", scene.receivers.n[i]);
            }
        }

        let again = run_gi(&scene, 2);
        prop_assert_eq!(bits3(&again.radiosity), bits3(&radiosity));
        prop_assert_eq!(bits(&again.out.ao), bits(&out.ao));
        prop_assert_eq!(again.out.indirect.as_deref().map(bits3), out.indirect.as_deref().map(bits3));
        prop_assert_eq!(again.out.environment.as_deref().map(bits3), out.environment.as_deref().map(bits3));
        prop_assert_eq!(again.out.bent_normal.as_deref().map(bits3), out.bent_normal.as_deref().map(bits3));
    }
}

// ---------------------------------------------------------------------------
// The whole pipeline on random curves

/// One random `BasisCurves` prim at the given scale: any type, basis and
/// wrap; counts that may be too small for the basis (invalid curves);
/// strands that wander, lie on a line or collapse to a point; widths absent,
/// constant or per vertex (some zero).
fn hair_prim(name: &'static str, scale: f32) -> impl Strategy<Value = HairCurves> {
    (
        prop_oneof![Just(CurveType::Linear), Just(CurveType::Cubic)],
        prop_oneof![Just(CurveBasis::Bezier), Just(CurveBasis::Bspline), Just(CurveBasis::CatmullRom)],
        prop_oneof![3 => Just(CurveWrap::Nonperiodic), 1 => Just(CurveWrap::Periodic), 1 => Just(CurveWrap::Pinned)],
        prop::collection::vec((0i32..=9, shape(), v3(-1.0..=1.0), v3(-1.0..=1.0)), 1..=16),
        0u8..3,
        any::<u64>(),
    )
        .prop_map(move |(curve_type, basis, wrap, curves, widths_kind, seed)| {
            let mut r = hairgi::rng::SplitMix64::new(seed);
            let mut counts = Vec::new();
            let mut points = Vec::new();
            for (count, shape, root, dir) in curves {
                counts.push(count);
                let dir = dir.try_normalize().unwrap_or(Vec3::Y);
                let mut p = root;
                for k in 0..count.max(0) {
                    let q = match shape {
                        Shape::Coincident => root,
                        Shape::Collinear => root + dir * (k as f32 * 0.2),
                        Shape::Duplicated => root + dir * ((k / 2) as f32 * 0.2),
                        _ => {
                            p += (dir + r.unit_vector() * 0.5) * 0.2;
                            p
                        }
                    };
                    points.push(q * scale);
                }
            }
            let n_points = points.len();
            let widths = match widths_kind {
                0 => None,
                1 => Some(Primvar { values: vec![0.01 * scale], interpolation: Interpolation::Constant }),
                _ => Some(Primvar {
                    values: (0..n_points).map(|_| if r.next_f32() < 0.2 { 0.0 } else { 0.02 * scale * r.next_f32() }).collect(),
                    interpolation: Interpolation::Vertex,
                }),
            };
            HairCurves {
                name: name.into(),
                curve_type,
                basis,
                wrap,
                curve_vertex_counts: counts,
                points,
                widths,
                display_color: None,
                curve_ids: None,
            }
        })
}

#[derive(Debug, Clone)]
struct PipelineCase {
    frame: Frame,
    params: Params,
}

fn pipeline_case() -> impl Strategy<Value = PipelineCase> {
    placement()
        .prop_flat_map(|(scale, _)| {
            (
                Just(scale),
                prop::collection::vec(hair_prim("/Hair", scale), 1..=2),
                prop::option::of(mesh(scale)),
                lights(scale),
                0.2f32..=1.0,
                0.01f32..=0.1,
                prop::option::of((v3(-4.0..=4.0), 10.0f32..=120.0, 1.0f32..=20.0)),
            )
        })
        .prop_map(|(scale, mut hair, mesh, lights, curve_fraction, spacing, camera)| {
            for (i, h) in hair.iter_mut().enumerate() {
                h.name = format!("/Hair{i}");
            }
            let mut params = Params {
                bake: BakeParams { curve_fraction, spacing: Some(spacing * scale), ..Default::default() },
                gi: GiParams { resolution: 6, ..Default::default() },
                ..Default::default()
            };
            // A perspective camera anywhere, the hair's centre in view or not
            // (possibly from inside the hair: curves cross the near plane).
            let camera = camera.map(|(eye, fov_deg, pixels_per_point)| {
                params.bake.pixels_per_point = pixels_per_point;
                let eye = eye * scale;
                let up = if eye.cross(Vec3::Y).length_squared() > 1e-6 * scale * scale { Vec3::Y } else { Vec3::X };
                let view = glam::Mat4::look_at_rh(eye, Vec3::ZERO, up);
                let projection = glam::Mat4::perspective_rh_gl(fov_deg.to_radians(), 16.0 / 9.0, 1e-3 * scale, 1e3 * scale);
                hairgi::types::Camera { name: "/Cam".into(), clip_from_local: projection * view, resolution: [320, 180] }
            });
            let frame = Frame { time: 1.0, origin: glam::DVec3::ZERO, hair, meshes: mesh.into_iter().collect(), camera, lights };
            PipelineCase { frame, params }
        })
}

proptest! {
    #![proptest_config(cases(24))]

    /// plan + run_frame on any curves: unit normals on every row, fade in
    /// [0, 1], AO in [0, 1], colour bleeding finite and >= 0 (hair and mesh
    /// vertices), and the same bits on 1 and 2 threads.
    #[test]
    fn pipeline_outputs_are_in_range_and_the_same_on_any_thread_count(case in pipeline_case()) {
        let run = |threads| {
            on_threads(threads, || {
                let (plan, _) = pipeline::plan(&case.frame, &case.params);
                pipeline::run_frame(&case.frame, &plan, &case.params, &NoProgress)
            })
        };
        let r = run(1);
        let pts = &r.points;
        let n = pts.len();
        for col in [pts.width.len(), pts.area.len(), pts.color.len(), pts.prim.len(), pts.curve.len(), pts.u.len()] {
            prop_assert_eq!(col, n);
        }
        prop_assert!(pts.p.iter().all(|p| p.is_finite()));
        prop_assert!(pts.area.iter().all(|a| a.is_finite() && *a >= 0.0));
        prop_assert!(pts.u.iter().all(|&u| in_unit_interval(u)));
        if n > 0 {
            prop_assert_eq!(pts.normal.len(), n, "normals stage ran: {:?}", r.report.skipped_stages);
        }
        for (i, nv) in pts.normal.iter().enumerate() {
            prop_assert!(is_unit(*nv), "normal {nv:?} at hair row {i}");
        }
        prop_assert!(pts.fade.is_empty() || pts.fade.len() == n);
        prop_assert!(pts.fade.iter().all(|&w| in_unit_interval(w)), "fade {:?}", pts.fade);
        if let Some(ao) = &r.ao {
            prop_assert_eq!(ao.len(), n);
            prop_assert!(ao.iter().all(|&a| in_unit_interval(a)), "hair ao {ao:?}");
        }
        for c in r.indirect.iter().flatten().chain(r.environment.iter().flatten()) {
            prop_assert!(non_negative_finite(*c), "hair indirect/environment {c:?}");
        }
        for m in &r.meshes {
            prop_assert!(m.ao.iter().flatten().all(|&a| in_unit_interval(a)), "{} ao {:?}", m.name, m.ao);
            for c in m.indirect.iter().flatten().chain(m.environment.iter().flatten()) {
                prop_assert!(non_negative_finite(*c), "{} indirect/environment {c:?}", m.name);
            }
        }

        let again = run(2);
        prop_assert_eq!(point_bits(&again.points), point_bits(&r.points));
        prop_assert_eq!(again.ao.as_deref().map(bits), r.ao.as_deref().map(bits));
        prop_assert_eq!(again.indirect.as_deref().map(bits3), r.indirect.as_deref().map(bits3));
        prop_assert_eq!(again.environment.as_deref().map(bits3), r.environment.as_deref().map(bits3));
        prop_assert_eq!(again.meshes.len(), r.meshes.len());
        for (a, b) in again.meshes.iter().zip(&r.meshes) {
            prop_assert_eq!(a.ao.as_deref().map(bits), b.ao.as_deref().map(bits));
            prop_assert_eq!(a.indirect.as_deref().map(bits3), b.indirect.as_deref().map(bits3));
            prop_assert_eq!(a.environment.as_deref().map(bits3), b.environment.as_deref().map(bits3));
        }
        prop_assert_eq!(format!("{:?}", again.report.warnings), format!("{:?}", r.report.warnings));
        prop_assert_eq!(format!("{:?}", again.report.skipped_prims), format!("{:?}", r.report.skipped_prims));
    }
}
