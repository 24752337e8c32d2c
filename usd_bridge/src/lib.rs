//! `hairgi._core`: the pyo3 face of the core.
//!
//! The Python side (`hairgi.usd_io`) reads a frame into a dict of numpy arrays
//! (object-space points, a world-from-object matrix per prim). Here they are
//! checked, moved to the frame's local space in f64, handed to
//! `hairgi::pipeline`, and the results go back as numpy arrays in world space.
//! No USD here; no numerics beyond the space change.

mod progress;

use std::time::Instant;

use glam::{DMat3, DMat4, DVec3, Mat3, Vec3};
use numpy::{IntoPyArray, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use hairgi::bake::BakePlan;
use hairgi::pipeline::{self, Params};
use hairgi::types::{
    Camera, CurveBasis, CurveType, CurveWrap, Frame, HairCurves, Interpolation, Light, LightKind, Mesh,
    Primvar, Progress,
};

fn err(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

fn item<'py>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<Option<Bound<'py, PyAny>>> {
    Ok(d.get_item(key)?.filter(|v| !v.is_none()))
}

fn req<'py>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<Bound<'py, PyAny>> {
    item(d, key)?.ok_or_else(|| err(format!("frame dict: missing {key:?}")))
}

fn vec3s(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<[f32; 3]>> {
    let arr: PyReadonlyArray2<f32> = obj.extract().map_err(|_| err(format!("{what}: expected a float32 (N, 3) array")))?;
    let view = arr.as_array();
    if view.ncols() != 3 && view.nrows() != 0 {
        return Err(err(format!("{what}: expected (N, 3), got {:?}", view.shape())));
    }
    Ok(view.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect())
}

fn floats(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<f32>> {
    let arr: PyReadonlyArray1<f32> = obj.extract().map_err(|_| err(format!("{what}: expected a float32 array")))?;
    Ok(arr.as_array().to_vec())
}

fn mat4(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<DMat4> {
    let v: Vec<f64> = obj.extract().map_err(|_| err(format!("{what}: expected 16 floats")))?;
    let a: [f64; 16] = v.try_into().map_err(|_| err(format!("{what}: expected 16 floats")))?;
    // USD's row-major, row-vector matrices are glam's column-major, column-vector ones.
    Ok(DMat4::from_cols_array(&a))
}

fn interpolation(d: &Bound<'_, PyDict>, what: &str) -> PyResult<Interpolation> {
    let token: String = req(d, "interpolation")?.extract()?;
    Interpolation::from_token(&token).ok_or_else(|| err(format!("{what}: unknown interpolation {token:?}")))
}

/// Calls `f` with the rows of a float32 (N, 3) array as one flat slice of 3N
/// floats: the numpy buffer itself when it is C-contiguous (what the reader
/// hands over: a view of the Vt array), a copy only when it is not.
fn with_flat3<R>(obj: &Bound<'_, PyAny>, what: &str, f: impl FnOnce(&[f32]) -> R) -> PyResult<R> {
    let arr: PyReadonlyArray2<f32> = obj.extract().map_err(|_| err(format!("{what}: expected a float32 (N, 3) array")))?;
    let view = arr.as_array();
    if view.ncols() != 3 && view.nrows() != 0 {
        return Err(err(format!("{what}: expected (N, 3), got {:?}", view.shape())));
    }
    if view.nrows() == 0 {
        return Ok(f(&[]));
    }
    Ok(match arr.as_slice() {
        Ok(flat) => f(flat),
        Err(_) => f(&view.iter().copied().collect::<Vec<f32>>()),
    })
}

fn transform(m: &DMat4, p: &[f32]) -> DVec3 {
    m.transform_point3(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
}

/// Local-space points of a float32 (N, 3) array: world_from_object * p − origin,
/// in f64, straight from the numpy buffer.
fn local_points(obj: &Bound<'_, PyAny>, what: &str, world_from_object: &DMat4, origin: DVec3) -> PyResult<Vec<Vec3>> {
    with_flat3(obj, what, |flat| flat.chunks_exact(3).map(|p| (transform(world_from_object, p) - origin).as_vec3()).collect())
}

/// How object-space lengths (widths) scale into world space: the cube root of
/// the linear part's volume scale.
fn length_scale(m: &DMat4) -> f32 {
    let s = DMat3::from_mat4(*m).determinant().abs().cbrt();
    if s.is_finite() && s > 0.0 { s as f32 } else { 1.0 }
}

fn hair_from_py(d: &Bound<'_, PyDict>, origin: DVec3) -> PyResult<HairCurves> {
    let name: String = req(d, "name")?.extract()?;
    let curve_type = match req(d, "type")?.extract::<String>()?.as_str() {
        "linear" => CurveType::Linear,
        "cubic" => CurveType::Cubic,
        t => return Err(err(format!("{name}.type: {t:?}"))),
    };
    let basis = match req(d, "basis")?.extract::<String>()?.as_str() {
        "bezier" => CurveBasis::Bezier,
        "bspline" => CurveBasis::Bspline,
        "catmullRom" => CurveBasis::CatmullRom,
        b => return Err(err(format!("{name}.basis: {b:?}"))),
    };
    let wrap = match req(d, "wrap")?.extract::<String>()?.as_str() {
        "nonperiodic" => CurveWrap::Nonperiodic,
        "periodic" => CurveWrap::Periodic,
        "pinned" => CurveWrap::Pinned,
        w => return Err(err(format!("{name}.wrap: {w:?}"))),
    };
    let m = mat4(&req(d, "world_from_object")?, &name)?;
    let counts: PyReadonlyArray1<i32> = req(d, "curve_vertex_counts")?.extract()?;
    let points = local_points(&req(d, "points")?, &format!("{name}.points"), &m, origin)?;
    let scale = length_scale(&m);
    let widths = match item(d, "widths")? {
        Some(w) => {
            let w = w.downcast_into::<PyDict>()?;
            let values = floats(&req(&w, "values")?, &format!("{name}.widths"))?;
            Some(Primvar { values: values.into_iter().map(|x| x * scale).collect(), interpolation: interpolation(&w, &name)? })
        }
        None => None,
    };
    let display_color = match item(d, "display_color")? {
        Some(c) => {
            let c = c.downcast_into::<PyDict>()?;
            let values = vec3s(&req(&c, "values")?, &format!("{name}.primvars:displayColor"))?;
            Some(Primvar { values: values.into_iter().map(Vec3::from).collect(), interpolation: interpolation(&c, &name)? })
        }
        None => None,
    };
    let curve_ids = match item(d, "curve_ids")? {
        Some(ids) => Some(ids.extract::<PyReadonlyArray1<i64>>()?.as_array().to_vec()),
        None => None,
    };
    Ok(HairCurves {
        name,
        curve_type,
        basis,
        wrap,
        curve_vertex_counts: counts.as_array().to_vec(),
        points,
        widths,
        display_color,
        curve_ids,
    })
}

fn mesh_from_py(d: &Bound<'_, PyDict>, origin: DVec3) -> PyResult<Mesh> {
    let name: String = req(d, "name")?.extract()?;
    let m = mat4(&req(d, "world_from_object")?, &name)?;
    let points = local_points(&req(d, "points")?, &format!("{name}.points"), &m, origin)?;
    let ints = |key: &str| -> PyResult<Vec<i32>> {
        Ok(req(d, key)?.extract::<PyReadonlyArray1<i32>>()?.as_array().to_vec())
    };
    let albedo = match item(d, "albedo")? {
        Some(a) => {
            let a = a.downcast_into::<PyDict>()?;
            let values = vec3s(&req(&a, "values")?, &format!("{name} albedo"))?;
            Some(Primvar { values: values.into_iter().map(Vec3::from).collect(), interpolation: interpolation(&a, &name)? })
        }
        None => None,
    };
    Ok(Mesh {
        points,
        face_vertex_counts: ints("face_vertex_counts")?,
        face_vertex_indices: ints("face_vertex_indices")?,
        hole_indices: ints("hole_indices")?,
        albedo,
        collide: req(d, "collide")?.extract()?,
        name,
    })
}

fn camera_from_py(d: &Bound<'_, PyDict>, origin: DVec3) -> PyResult<Camera> {
    let name: String = req(d, "name")?.extract()?;
    let clip_from_world = mat4(&req(d, "clip_from_world")?, &name)?;
    let resolution: [u32; 2] = req(d, "resolution")?.extract()?;
    let world_from_local = DMat4::from_translation(origin);
    let m = clip_from_world * world_from_local;
    Ok(Camera { name, clip_from_local: m.as_mat4(), resolution })
}

fn light_from_py(d: &Bound<'_, PyDict>, origin: DVec3) -> PyResult<Light> {
    let name: String = req(d, "name")?.extract()?;
    let color: [f32; 3] = req(d, "color")?.extract()?;
    let kind = match req(d, "kind")?.extract::<String>()?.as_str() {
        "distant" => {
            let dir: [f32; 3] = req(d, "direction")?.extract()?;
            LightKind::Distant { direction: Vec3::from(dir).normalize_or_zero(), angle_deg: req(d, "angle")?.extract()? }
        }
        "sphere" => {
            let p: [f64; 3] = req(d, "position")?.extract()?;
            LightKind::Sphere { position: (DVec3::from(p) - origin).as_vec3(), radius: req(d, "radius")?.extract()? }
        }
        "dome" => {
            let rot: [f32; 9] = req(d, "local_from_dome")?.extract()?;
            // Rows of USD's matrix are the images of the axes: glam columns.
            let local_from_dome = Mat3::from_cols_array(&rot);
            // The texels, read once per run by `read_env_texture` (the reader
            // turns a texture that cannot be read into a warning).
            let texture = match item(d, "texture")? {
                Some(t) => {
                    let arr: numpy::PyReadonlyArray3<f32> =
                        t.extract().map_err(|_| err(format!("{name}: texture: expected a float32 (H, W, 3) array")))?;
                    let view = arr.as_array();
                    let (h, w, c) = view.dim();
                    if c != 3 || w == 0 || h == 0 {
                        return Err(err(format!("{name}: texture: expected (H, W, 3), got {:?}", view.shape())));
                    }
                    let texels = view.as_standard_layout().as_slice().unwrap_or(&[]).chunks_exact(3).map(|p| Vec3::new(p[0], p[1], p[2])).collect();
                    Some(hairgi::types::EnvMap { width: w, height: h, texels })
                }
                None => None,
            };
            LightKind::Dome { texture, local_from_dome }
        }
        k => return Err(err(format!("{name}: unknown light kind {k:?}"))),
    };
    Ok(Light { name, kind, color: Vec3::from(color) })
}

fn frame_from_py(d: &Bound<'_, PyDict>, origin: DVec3) -> PyResult<Frame> {
    let time = item(d, "time")?.map(|t| t.extract::<f64>()).transpose()?.unwrap_or(0.0);
    let list = |key: &str| -> PyResult<Vec<Bound<'_, PyDict>>> {
        let l = req(d, key)?.downcast_into::<PyList>()?;
        l.iter().map(|x| Ok(x.downcast_into::<PyDict>()?)).collect()
    };
    let hair = list("hair")?.iter().map(|h| hair_from_py(h, origin)).collect::<PyResult<_>>()?;
    let meshes = list("meshes")?.iter().map(|m| mesh_from_py(m, origin)).collect::<PyResult<_>>()?;
    let lights = list("lights")?.iter().map(|l| light_from_py(l, origin)).collect::<PyResult<_>>()?;
    let camera = match item(d, "camera")? {
        Some(c) => Some(camera_from_py(&c.downcast_into::<PyDict>()?, origin)?),
        None => None,
    };
    Ok(Frame { time, origin, hair, meshes, camera, lights })
}

/// The local origin: the centre of the hair's world bounding box at the
/// reference frame (else the meshes'), in f64, so that the core's f32 positions
/// are small numbers even for a scene far from the world origin.
///
/// Only hair the core can use counts: a curve with a NaN or infinite CV (which
/// validation drops) adds none of its CVs, and a prim whose counts do not add
/// up to its points (which validation rejects) adds nothing; else one far
/// finite CV of a dropped curve would move the origin away from every other
/// curve and round them all away in f32.
fn choose_origin(d: &Bound<'_, PyDict>) -> PyResult<DVec3> {
    let mut lo = DVec3::splat(f64::INFINITY);
    let mut hi = DVec3::splat(f64::NEG_INFINITY);
    for key in ["hair", "meshes"] {
        for prim in req(d, key)?.downcast_into::<PyList>()?.iter() {
            let prim = prim.downcast_into::<PyDict>()?;
            let m = mat4(&req(&prim, "world_from_object")?, "world_from_object")?;
            let counts: Option<Vec<i32>> = if key == "hair" {
                let counts: PyReadonlyArray1<i32> = req(&prim, "curve_vertex_counts")?.extract()?;
                Some(counts.as_array().to_vec())
            } else {
                None
            };
            let mut grow = |w: DVec3| {
                if w.is_finite() {
                    lo = lo.min(w);
                    hi = hi.max(w);
                }
            };
            // Point by point in world space, a curve at a time (no world-space copy of the prim).
            with_flat3(&req(&prim, "points")?, "points", |flat| match &counts {
                None => flat.chunks_exact(3).for_each(|p| grow(transform(&m, p))),
                Some(counts) => {
                    if counts.iter().map(|&c| c.max(0) as usize).sum::<usize>() * 3 != flat.len() {
                        return;
                    }
                    let mut rest = flat;
                    for &c in counts {
                        let (curve, tail) = rest.split_at(3 * c.max(0) as usize);
                        rest = tail;
                        if curve.chunks_exact(3).all(|p| transform(&m, p).is_finite()) {
                            curve.chunks_exact(3).for_each(|p| grow(transform(&m, p)));
                        }
                    }
                }
            })?;
        }
        if lo.x <= hi.x {
            return Ok((lo + hi) * 0.5);
        }
    }
    Ok(DVec3::ZERO)
}

fn numpy_vec3<'py>(py: Python<'py>, v: &[Vec3], origin: DVec3) -> PyResult<Bound<'py, PyAny>> {
    let flat: Vec<f32> = v
        .iter()
        .flat_map(|p| {
            let w = p.as_dvec3() + origin;
            [w.x as f32, w.y as f32, w.z as f32]
        })
        .collect();
    Ok(flat.into_pyarray(py).reshape([v.len(), 3])?.into_any())
}

fn numpy_dirs<'py>(py: Python<'py>, v: &[Vec3]) -> PyResult<Bound<'py, PyAny>> {
    numpy_vec3(py, v, DVec3::ZERO)
}

/// A run: parameters, the thread pool, and the plan fixed at the reference frame.
#[pyclass(module = "hairgi._core")]
struct Session {
    params: Params,
    pool: rayon::ThreadPool,
    /// The progress display (`progress` on), shared by the core's stages and the Python side's.
    display: Option<progress::Display>,
    plan: Option<(BakePlan, DVec3)>,
}

impl Session {
    fn progress(&self) -> &dyn Progress {
        match &self.display {
            Some(d) => d,
            None => &hairgi::types::NoProgress,
        }
    }

    /// The end of the read stage on the display: `read_seconds` in Python, then the hand-over.
    fn read_ended(&self, frame: &Frame, read_seconds: Option<f64>, convert_seconds: f64) {
        if let Some(t) = read_seconds {
            let n: usize = frame.hair.iter().map(|h| h.points.len()).sum();
            self.progress().end("read", n, n, t + convert_seconds);
        }
    }
}

#[pymethods]
impl Session {
    /// `Session(params_json, threads, progress)`; raises ValueError on bad parameters.
    #[new]
    fn new(params_json: &str, threads: usize, progress: bool) -> PyResult<Self> {
        let params = Params::from_json(params_json).map_err(err)?;
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().map_err(|e| err(e.to_string()))?;
        let display = progress.then(progress::Display::new);
        Ok(Session { params, pool, display, plan: None })
    }

    /// The progress display (a no-op without `progress`): the frame the next
    /// lines name (`frame 1 (1/4)`, `plan`), for the stages that follow.
    fn progress_frame(&self, frame: &str) {
        if let Some(d) = &self.display {
            d.set_frame(frame);
        }
    }

    /// The progress display: a stage of the Python side starts (`total` items, 0: not known).
    fn progress_begin(&self, stage: &str, total: usize) {
        self.progress().begin(stage, total);
    }

    /// The progress display: `done` of `total` items of the running stage.
    fn progress_update(&self, stage: &str, done: usize, total: usize) {
        self.progress().update(stage, done, total);
    }

    /// The progress display: a stage ended (one line that stays).
    fn progress_end(&self, stage: &str, n_in: usize, n_out: usize, seconds: f64) {
        self.progress().end(stage, n_in, n_out, seconds);
    }

    /// The progress display is over: its status line is blanked.
    fn progress_close(&self) {
        if let Some(d) = &self.display {
            d.close();
        }
    }

    /// The parameters in force, defaults filled in, as JSON.
    fn params_json(&self) -> String {
        serde_json::to_string(&self.params).unwrap_or_default()
    }

    /// Fixes the local origin and the bake plan at the reference frame. Returns the plan report
    /// (JSON; `convert_seconds`: the origin and the frame dict to the core's `Frame`).
    /// `read_seconds` (the Python side's read of `frame`): the display's read stage ends here.
    #[pyo3(signature = (frame, read_seconds=None))]
    fn plan(&mut self, py: Python<'_>, frame: &Bound<'_, PyDict>, read_seconds: Option<f64>) -> PyResult<String> {
        let t0 = Instant::now();
        let origin = choose_origin(frame)?;
        let frame = frame_from_py(frame, origin)?;
        let convert_seconds = t0.elapsed().as_secs_f64();
        self.read_ended(&frame, read_seconds, convert_seconds);
        let params = &self.params;
        let pool = &self.pool;
        let n_curves: usize = frame.hair.iter().map(|h| h.curve_vertex_counts.len()).sum();
        self.progress().begin("plan", n_curves);
        let (plan, report) = py.allow_threads(|| pool.install(|| pipeline::plan_owned(frame, params)));
        if let Some(s) = report.stages.iter().find(|s| s.stage == "plan") {
            self.progress().end("plan", s.n_in, s.n_out, s.seconds);
        }
        let mut value = serde_json::to_value(&report).map_err(|e| err(e.to_string()))?;
        value["origin"] = serde_json::json!([origin.x, origin.y, origin.z]);
        value["n_points"] = serde_json::json!(plan.n_points());
        value["convert_seconds"] = serde_json::json!(convert_seconds);
        self.plan = Some((plan, origin));
        Ok(value.to_string())
    }

    /// Runs every stage on one frame; returns `{"hair": [...], "meshes": [...], "report": json,
    /// "convert_seconds"}` (`convert_seconds`: the frame dict to the core's `Frame`, part of reading).
    /// `label` names the frame in errors; the display names it as `progress_frame` said.
    /// `read_seconds` (the Python side's read of `frame`): the display's read stage ends here.
    #[pyo3(signature = (frame, label, read_seconds=None))]
    fn run_frame<'py>(&self, py: Python<'py>, frame: &Bound<'py, PyDict>, label: &str, read_seconds: Option<f64>) -> PyResult<Bound<'py, PyDict>> {
        let _ = label;
        let (plan, origin) = self.plan.as_ref().ok_or_else(|| err("Session.plan must run before run_frame"))?;
        let origin = *origin;
        let t0 = Instant::now();
        let frame = frame_from_py(frame, origin)?;
        let convert_seconds = t0.elapsed().as_secs_f64();
        self.read_ended(&frame, read_seconds, convert_seconds);
        let params = &self.params;
        let pool = &self.pool;
        let progress = self.progress();
        let mut result = py.allow_threads(|| pool.install(|| pipeline::run_frame_owned(frame, plan, params, progress)));

        let out = PyDict::new(py);
        let hair = PyList::empty(py);
        let pts = &result.points;
        let n_prims = result.hair_names.iter().map(|(i, _)| *i as usize + 1).max().unwrap_or(0);
        let mut rows_of: Vec<Vec<usize>> = vec![Vec::new(); n_prims];
        for (r, &p) in pts.prim.iter().enumerate() {
            rows_of[p as usize].push(r);
        }
        for (i_prim, name) in &result.hair_names {
            let rows = &rows_of[*i_prim as usize];
            let d = PyDict::new(py);
            d.set_item("name", name)?;
            let pick3 = |v: &[Vec3]| -> Vec<Vec3> { rows.iter().map(|&r| v[r]).collect() };
            let pick = |v: &[f32]| -> Vec<f32> { rows.iter().map(|&r| v[r]).collect() };
            d.set_item("p", numpy_vec3(py, &pick3(&pts.p), origin)?)?;
            d.set_item("width", pick(&pts.width).into_pyarray(py))?;
            d.set_item("area", pick(&pts.area).into_pyarray(py))?;
            d.set_item("color", numpy_dirs(py, &pick3(&pts.color))?)?;
            d.set_item("curve", rows.iter().map(|&r| pts.curve[r] as i32).collect::<Vec<i32>>().into_pyarray(py))?;
            d.set_item("u", pick(&pts.u).into_pyarray(py))?;
            d.set_item("id", rows.iter().map(|&r| pts.id[r] as i64).collect::<Vec<i64>>().into_pyarray(py))?;
            if !pts.normal.is_empty() {
                d.set_item("normal", numpy_dirs(py, &pick3(&pts.normal))?)?;
            }
            if !pts.tangent.is_empty() {
                d.set_item("tangent", numpy_dirs(py, &pick3(&pts.tangent))?)?;
            }
            if !pts.fade.is_empty() {
                d.set_item("fade", pick(&pts.fade).into_pyarray(py))?;
            }
            if let Some(ao) = &result.ao {
                d.set_item("ao", pick(ao).into_pyarray(py))?;
            }
            if let Some(ind) = &result.indirect {
                d.set_item("indirect", numpy_dirs(py, &pick3(ind))?)?;
            }
            if let Some(env) = &result.environment {
                d.set_item("environment", numpy_dirs(py, &pick3(env))?)?;
            }
            if let Some(bent) = &result.bent_normal {
                d.set_item("bent_normal", numpy_dirs(py, &pick3(bent))?)?;
            }
            // The transfer stage: per CV of the hair prim, in `points` order.
            if let Some((_, cv)) = result.cvs.iter_mut().find(|(i, _)| i == i_prim) {
                d.set_item("cv_ao", std::mem::take(&mut cv.ao).into_pyarray(py))?; // moved: 48 MB at 12M CVs
                if let Some(ind) = cv.indirect.take() {
                    d.set_item("cv_indirect", numpy_dirs(py, &ind)?)?; // freed here, not with the result
                }
            }
            hair.append(d)?;
        }
        out.set_item("hair", hair)?;
        let meshes = PyList::empty(py);
        for m in &result.meshes {
            let d = PyDict::new(py);
            d.set_item("name", &m.name)?;
            if let Some(ao) = &m.ao {
                d.set_item("ao", ao.clone().into_pyarray(py))?;
            }
            if let Some(ind) = &m.indirect {
                d.set_item("indirect", numpy_dirs(py, ind)?)?;
            }
            if let Some(env) = &m.environment {
                d.set_item("environment", numpy_dirs(py, env)?)?;
            }
            meshes.append(d)?;
        }
        out.set_item("meshes", meshes)?;
        out.set_item("convert_seconds", convert_seconds)?;
        out.set_item("report", serde_json::to_string(&result.report).map_err(|e| err(e.to_string()))?)?;
        Ok(out)
    }
}

// ---- Preview image (`hairgi bake --preview`) -------------------------------

/// `render_preview(session, frame, result, format, width, up_axis, resolution, indirect_scale=None, discs="surfel", hair="curves")`:
/// draws the hair and meshes of `result` (what `Session.run_frame` returned
/// for `frame`) from the frame's camera, else from
/// `hairgi::preview::fallback_camera_framing` on the hair and meshes drawn
/// (`up_axis` "Y" or "Z", image aspect of `resolution`), `width` pixels across.
/// `format` is "png" or "exr". `hair`: "curves" draws every curve of the
/// frame's hair prims as a ribbon shaded by the transfer stage's per-CV
/// `cv_ao` / `cv_indirect` (a prim without them is not drawn); "points" draws
/// the hair rows, `discs`: "surfel" each as the disc of its `area` (facing its
/// `normal`) with its width disc, "width" as the disc of its width only.
/// Returns `{"bytes", "width", "height", "covered", "hair_pixels", "n_points",
/// "n_curves", "n_pieces", "n_triangles", "camera", "indirect_scale"}` (`n_points`:
/// hair points drawn, 0 for "curves"; `n_curves`, `n_pieces`: curves and ribbon
/// pieces drawn, 0 for "points").
#[pyfunction]
#[pyo3(signature = (session, frame, result, format, width, up_axis, resolution, indirect_scale=None, discs="surfel", hair="curves"))]
#[allow(clippy::too_many_arguments)]
fn render_preview<'py>(
    py: Python<'py>,
    session: PyRef<'_, Session>,
    frame: &Bound<'py, PyDict>,
    result: &Bound<'py, PyDict>,
    format: &str,
    width: u32,
    up_axis: &str,
    resolution: [u32; 2],
    indirect_scale: Option<f32>,
    discs: &str,
    hair: &str,
) -> PyResult<Bound<'py, PyDict>> {
    use hairgi::preview::{self, HairLayer, PngOptions, ShadedMesh, StrandPrim, UpAxis};
    if format != "png" && format != "exr" {
        return Err(err(format!("preview format {format:?}: expected \"png\" or \"exr\"")));
    }
    let curves_mode = match hair {
        "curves" => true,
        "points" => false,
        h => return Err(err(format!("preview hair {h:?}: expected \"curves\" or \"points\""))),
    };
    let surfels = match discs {
        "surfel" => true,
        "width" => false,
        d => return Err(err(format!("preview discs {d:?}: expected \"surfel\" or \"width\""))),
    };
    let (mut hair_area, mut hair_normal): (Vec<f32>, Vec<Vec3>) = (Vec::new(), Vec::new());
    let (_, origin) = session.plan.as_ref().ok_or_else(|| err("Session.plan must run before render_preview"))?;
    let origin = *origin;
    let frame = frame_from_py(frame, origin)?;
    let mut hair = HairLayer { indirect: None, ..Default::default() };
    let mut hair_indirect: Vec<Vec3> = Vec::new();
    let mut any_indirect = false;
    let mut strands: Vec<StrandPrim> = Vec::new();
    let mut cv_values = std::collections::HashMap::new();
    for h in req(result, "hair")?.downcast_into::<PyList>()?.iter() {
        let h = h.downcast_into::<PyDict>()?;
        let name: String = req(&h, "name")?.extract()?;
        if curves_mode {
            if let Some(ao) = item(&h, "cv_ao")? {
                let ao = floats(&ao, &format!("{name} cv_ao"))?;
                let ind = match item(&h, "cv_indirect")? {
                    Some(i) => Some(vec3s(&i, &format!("{name} cv_indirect"))?.into_iter().map(Vec3::from).collect::<Vec<_>>()),
                    None => None,
                };
                cv_values.insert(name, (ao, ind));
            }
            continue;
        }
        let p = vec3s(&req(&h, "p")?, &format!("{name} p"))?;
        let n = p.len();
        hair.p.extend(p.iter().map(|q| (DVec3::new(q[0] as f64, q[1] as f64, q[2] as f64) - origin).as_vec3()));
        hair.width.extend(floats(&req(&h, "width")?, &format!("{name} width"))?);
        if surfels {
            hair_area.extend(floats(&req(&h, "area")?, &format!("{name} area"))?);
            // No normals (filter off): zero, which the preview draws facing the camera.
            match item(&h, "normal")? {
                Some(nrm) => hair_normal.extend(vec3s(&nrm, &format!("{name} normal"))?.into_iter().map(Vec3::from)),
                None => hair_normal.extend(std::iter::repeat_n(Vec3::ZERO, n)),
            }
        }
        match item(&h, "ao")? {
            Some(ao) => hair.ao.extend(floats(&ao, &format!("{name} ao"))?),
            None if n == 0 => {}
            None => return Err(err(format!("{name}: no ao to preview (the GI stage did not run)"))),
        }
        match item(&h, "indirect")? {
            Some(ind) => {
                any_indirect = true;
                hair_indirect.extend(vec3s(&ind, &format!("{name} indirect"))?.into_iter().map(Vec3::from));
            }
            None => hair_indirect.extend(std::iter::repeat_n(Vec3::ZERO, n)),
        }
    }
    if any_indirect {
        hair.indirect = Some(hair_indirect);
    }
    if surfels {
        hair.area = Some(hair_area);
        hair.normal = Some(hair_normal);
    }
    let mut shading = std::collections::HashMap::new();
    for m in req(result, "meshes")?.downcast_into::<PyList>()?.iter() {
        let m = m.downcast_into::<PyDict>()?;
        let name: String = req(&m, "name")?.extract()?;
        if let Some(ao) = item(&m, "ao")? {
            let ao = floats(&ao, &format!("{name} ao"))?;
            let ind = match item(&m, "indirect")? {
                Some(i) => Some(vec3s(&i, &format!("{name} indirect"))?.into_iter().map(Vec3::from).collect::<Vec<_>>()),
                None => None,
            };
            shading.insert(name, (ao, ind));
        }
    }
    if curves_mode {
        for h in &frame.hair {
            let Some((ao, indirect)) = cv_values.remove(&h.name) else { continue };
            // Validation as in the bake (its warnings were reported there); a prim it rejects is not drawn.
            let Ok((curves, _)) = hairgi::curves::validate(h.clone()) else { continue };
            strands.push(StrandPrim { curves, ao, indirect, default_width: session.params.bake.default_width });
        }
    }
    let mut meshes = Vec::new();
    for m in &frame.meshes {
        let Some((ao, indirect)) = shading.remove(&m.name) else { continue };
        let Ok((tri, _, _)) = hairgi::mesh::triangulate(m, pipeline::DEFAULT_MESH_ALBEDO) else { continue };
        meshes.push(ShadedMesh { positions: tri.positions, triangles: tri.triangles, ao, indirect });
    }
    let camera = match &frame.camera {
        Some(c) => c.clone(),
        None => {
            let up = match up_axis {
                "Y" => UpAxis::Y,
                "Z" => UpAxis::Z,
                a => return Err(err(format!("up axis {a:?}: expected \"Y\" or \"Z\""))),
            };
            // Frame what is drawn: the hair (its points, or every CV of the curves drawn) and the meshes.
            let mut drawn: Vec<Vec3> = hair.p.clone();
            for s in &strands {
                for i in (0..s.curves.n_curves()).filter(|&i| s.curves.is_valid(i)) {
                    drawn.extend_from_slice(s.curves.cvs(i));
                }
            }
            drawn.extend(meshes.iter().flat_map(|m| m.positions.iter().copied()));
            preview::fallback_camera_framing(&drawn, up, resolution)
        }
    };
    let camera = preview::resized(&camera, width);
    let n_triangles: usize = meshes.iter().map(|m| m.triangles.len()).sum();
    let n_points = hair.p.len();
    let pool = &session.pool;
    let (bytes, scale, covered, hair_pixels, ribbons) = py
        .allow_threads(|| {
            pool.install(|| -> Result<_, preview::PreviewError> {
                let (buf, ribbons) = preview::render_with_strands(&camera, &hair, &strands, &meshes)?;
                let (covered, hair_pixels) = (buf.covered(), buf.hair_covered());
                match format {
                    "png" => {
                        let (bytes, scale) = preview::encode_png(&buf, PngOptions { indirect_scale })?;
                        Ok((bytes, Some(scale), covered, hair_pixels, ribbons))
                    }
                    _ => Ok((preview::encode_exr(&buf)?, None, covered, hair_pixels, ribbons)),
                }
            })
        })
        .map_err(|e| err(e.to_string()))?;
    let out = PyDict::new(py);
    out.set_item("bytes", pyo3::types::PyBytes::new(py, &bytes))?;
    out.set_item("width", camera.resolution[0])?;
    out.set_item("height", camera.resolution[1])?;
    out.set_item("covered", covered)?;
    out.set_item("hair_pixels", hair_pixels)?;
    out.set_item("n_points", n_points)?;
    out.set_item("n_curves", ribbons.curves)?;
    out.set_item("n_pieces", ribbons.pieces)?;
    out.set_item("n_triangles", n_triangles)?;
    out.set_item("camera", &camera.name)?;
    out.set_item("indirect_scale", scale)?;
    Ok(out)
}

/// `read_env_texture(path)`: a lat-long environment map (OpenEXR or Radiance
/// RGBE, `hairgi::io::read_latlong`) as a float32 (H, W, 3) array, top row
/// first; raises ValueError naming the file and the formats read.
#[pyfunction]
fn read_env_texture<'py>(py: Python<'py>, path: &str) -> PyResult<Bound<'py, PyAny>> {
    let map = py.allow_threads(|| hairgi::io::read_latlong(std::path::Path::new(path))).map_err(err)?;
    let flat: Vec<f32> = map.texels.iter().flat_map(|t| [t.x, t.y, t.z]).collect();
    Ok(flat.into_pyarray(py).reshape([map.height, map.width, 3])?.into_any())
}

/// The formats `read_env_texture` reads, as the warnings name them.
#[pyfunction]
fn env_texture_formats() -> &'static str {
    hairgi::io::ENV_FORMATS
}

#[pyfunction]
fn core_version() -> &'static str {
    env!("CARGO_PKG_VERSION")
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<Session>()?;
    m.add_function(wrap_pyfunction!(core_version, m)?)?;
    m.add_function(wrap_pyfunction!(render_preview, m)?)?;
    m.add_function(wrap_pyfunction!(read_env_texture, m)?)?;
    m.add_function(wrap_pyfunction!(env_texture_formats, m)?)?;
    Ok(())
}
