//! Validation and evaluation of one `BasisCurves` prim.
//!
//! [`validate`] turns an authored [`HairCurves`] into a [`CurveSet`]: the data
//! it owns, which curves are usable, and evaluators for position, tangent,
//! width and colour along each curve.
//!
//! # What is fatal and what is not
//!
//! A prim is rejected ([`CurvesError`]) only when its curves cannot be located
//! at all: `curveVertexCounts` (negative entries taken as 0) summing to
//! something other than `points.len()`, or more curves / CVs than the `u32`
//! indices of [`crate::types::HairPoints`] can name. Everything else is a
//! [`Warning`]: a curve with a bad count or a non-finite CV is marked invalid
//! (the others stay usable); a wrongly sized `widths` / `displayColor` is
//! ignored as a whole; wrongly sized or duplicated curve ids fall back to the
//! curve index.
//!
//! # Topology rules (computed here, never asked of USD)
//!
//! `vstep` is 3 for Bézier, 1 for B-spline and Catmull-Rom (1 for linear). A
//! curve of `n` CVs is valid when:
//!
//! | type   | wrap                  | valid when                  | segments        |
//! |--------|-----------------------|-----------------------------|-----------------|
//! | linear | nonperiodic, pinned   | `n >= 2`                    | `n - 1`         |
//! | linear | periodic              | `n >= 3`                    | `n`             |
//! | cubic  | nonperiodic           | `n >= 4`, `(n-4) % vstep == 0` | `(n-4)/vstep + 1` |
//! | cubic  | periodic              | `n >= 3`, `n % vstep == 0`  | `n / vstep`     |
//! | cubic  | pinned, bspline/catmullRom | `n >= 2`               | `n - 1`         |
//! | cubic  | pinned, bezier        | as nonperiodic bezier       | as nonperiodic  |
//!
//! The schema's validity table writes `> 2` / `> 3` for linear curves, but its
//! own example table (and the conformance manifest) treats 2 (nonperiodic) and
//! 3 (periodic) CVs as valid, so the bounds above are inclusive. The schema
//! gives no minimum for periodic cubic curves; 3 is the least that closes a loop.
//!
//! Primvar sizes: constant 1, uniform = number of curves, vertex = number of
//! CVs. Varying data differ between conventions ([`SizeConvention`]): the
//! schema doc (segments + 1 per nonperiodic/pinned curve, segments per periodic
//! curve) and usd-core 26.11's `ComputeVaryingDataSize` (which treats pinned as
//! nonperiodic, `(n-4)/vstep + 2`, and gives linear periodic curves `n + 1`).
//! Both sizes are accepted; see [`varying_count`]. For sizing only, a curve
//! with a count `<= 0` holds no varying values and a too-short curve counts as
//! zero segments.
//!
//! # Evaluation
//!
//! The parameter `u ∈ [0, 1]` runs over the whole curve, uniform in segment
//! parameter: segment `k` of `n` covers `[k/n, (k+1)/n]`. Segment `k` uses CVs
//! `k*vstep .. k*vstep+3` (cubic) or `k, k+1` (linear), relative to the curve.
//!
//! - *Periodic*: CV indices wrap modulo the CV count, so the last segment
//!   returns to the first CV and `position(i, 0) == position(i, 1)`.
//! - *Pinned* B-spline / Catmull-Rom: phantom CVs `P[-1] = 2·P[0] − P[1]` and
//!   `P[n] = 2·P[n−1] − P[n−2]` are added, so the curve starts at `P[0]` and
//!   ends at `P[n−1]`; segment `k` uses `P[k−1] .. P[k+2]`.
//!   Pinned Bézier is nonperiodic Bézier, pinned linear is nonperiodic linear
//!   (the schema: pinning "only affects" B-spline and Catmull-Rom).
//!
//! Vertex primvars are interpolated with the curve's basis, phantom values
//! included (as Hydra); varying primvars linearly between the segment ends
//! (values at `u = j / (m − 1)` for `m` values per curve, or `u = j / m`
//! wrapping for periodic doc-sized data); uniform ones are constant per curve.
//! Interpolated widths and colours are clamped at 0 (Catmull-Rom and phantom
//! points can overshoot).

use std::collections::HashMap;
use std::fmt;
use std::ops::{Add, Mul, Sub};

use glam::Vec3;

use crate::types::{CurveBasis, CurveType, CurveWrap, HairCurves, Interpolation, Primvar, Warning};

/// Name of the attribute holding the per-curve CV counts.
const ATTR_COUNTS: &str = "curveVertexCounts";
const ATTR_POINTS: &str = "points";
const ATTR_WIDTHS: &str = "widths";
const ATTR_COLOR: &str = "primvars:displayColor";
const ATTR_IDS: &str = "curve ids";

/// A prim whose curves cannot be located at all.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CurvesError {
    /// The CV counts (negative entries taken as 0) do not add up to the
    /// number of points.
    CountSumMismatch {
        prim: String,
        attribute: &'static str,
        /// Sum of `max(count, 0)` over `curveVertexCounts`.
        found: u64,
        /// `points.len()`.
        expected: u64,
    },
    /// More curves or CVs than a `u32` index can name.
    TooLarge {
        prim: String,
        attribute: &'static str,
        found: u64,
        limit: u64,
    },
}

impl CurvesError {
    /// The attribute at fault.
    pub fn attribute(&self) -> Option<&str> {
        match self {
            Self::CountSumMismatch { attribute, .. } | Self::TooLarge { attribute, .. } => Some(attribute),
        }
    }
}

impl fmt::Display for CurvesError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::CountSumMismatch { prim, attribute, found, expected } => write!(
                f,
                "prim {prim}: {attribute} sums to {found} CVs (negative counts taken as 0) \
                 but points holds {expected}; expected the sum to equal the number of points"
            ),
            Self::TooLarge { prim, attribute, found, limit } => write!(
                f,
                "prim {prim}: {attribute} has {found} entries; at most {limit} are supported"
            ),
        }
    }
}

impl std::error::Error for CurvesError {}

/// Which rule sized a varying primvar (they differ; see the module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SizeConvention {
    /// The `UsdGeomBasisCurves` schema doc tables.
    SchemaDoc,
    /// `UsdGeomBasisCurves.ComputeVaryingDataSize` in usd-core 26.11.
    Usd2611,
}

/// CV increment between consecutive segments of a cubic basis (1 for linear).
pub fn vstep(curve_type: CurveType, basis: CurveBasis) -> usize {
    match (curve_type, basis) {
        (CurveType::Linear, _) => 1,
        (CurveType::Cubic, CurveBasis::Bezier) => 3,
        (CurveType::Cubic, CurveBasis::Bspline | CurveBasis::CatmullRom) => 1,
    }
}

/// `true` when pinning adds phantom end points (cubic B-spline / Catmull-Rom).
fn has_phantoms(curve_type: CurveType, basis: CurveBasis, wrap: CurveWrap) -> bool {
    curve_type == CurveType::Cubic && wrap == CurveWrap::Pinned && basis != CurveBasis::Bezier
}

/// Why a curve with `n_cvs` CVs is unusable, or `None` when it is valid.
pub fn count_problem(
    curve_type: CurveType,
    basis: CurveBasis,
    wrap: CurveWrap,
    n_cvs: i64,
) -> Option<String> {
    if n_cvs <= 0 {
        return Some(format!("count {n_cvs}: a curve needs a positive number of CVs"));
    }
    let step = vstep(curve_type, basis) as i64;
    let periodic = wrap == CurveWrap::Periodic;
    let label = label(curve_type, basis, wrap);
    match curve_type {
        CurveType::Linear => {
            let min = if periodic { 3 } else { 2 };
            (n_cvs < min).then(|| format!("{n_cvs} CVs: {label} needs at least {min}"))
        }
        CurveType::Cubic if has_phantoms(curve_type, basis, wrap) => {
            (n_cvs < 2).then(|| format!("{n_cvs} CVs: {label} needs at least 2"))
        }
        CurveType::Cubic if periodic => {
            if n_cvs < 3 {
                Some(format!("{n_cvs} CVs: {label} needs at least 3"))
            } else if n_cvs % step != 0 {
                Some(format!("{n_cvs} CVs: {label} needs a multiple of {step} (vstep)"))
            } else {
                None
            }
        }
        CurveType::Cubic => {
            if n_cvs < 4 {
                Some(format!("{n_cvs} CVs: {label} needs at least 4"))
            } else if (n_cvs - 4) % step != 0 {
                Some(format!("{n_cvs} CVs: {label} needs 4 + {step}·k CVs (vstep {step})"))
            } else {
                None
            }
        }
    }
}

fn label(curve_type: CurveType, basis: CurveBasis, wrap: CurveWrap) -> String {
    let wrap = match wrap {
        CurveWrap::Nonperiodic => "nonperiodic",
        CurveWrap::Periodic => "periodic",
        CurveWrap::Pinned => "pinned",
    };
    match curve_type {
        CurveType::Linear => format!("linear {wrap}"),
        CurveType::Cubic => {
            let basis = match basis {
                CurveBasis::Bezier => "bezier",
                CurveBasis::Bspline => "bspline",
                CurveBasis::CatmullRom => "catmullRom",
            };
            format!("cubic {basis} {wrap}")
        }
    }
}

/// Segments of a curve with `n_cvs` CVs; 0 for an invalid count.
pub fn segment_count(curve_type: CurveType, basis: CurveBasis, wrap: CurveWrap, n_cvs: i64) -> usize {
    if count_problem(curve_type, basis, wrap, n_cvs).is_some() {
        return 0;
    }
    segments_for_sizing(curve_type, basis, wrap, n_cvs)
}

/// The schema's segment formula for any count, clamped at 0 (sizing only).
fn segments_for_sizing(curve_type: CurveType, basis: CurveBasis, wrap: CurveWrap, n: i64) -> usize {
    let step = vstep(curve_type, basis) as i64;
    let segs = match (curve_type, wrap) {
        (CurveType::Linear, CurveWrap::Periodic) => n,
        (CurveType::Linear, _) => n - 1,
        (CurveType::Cubic, CurveWrap::Periodic) => n.max(0) / step,
        (CurveType::Cubic, CurveWrap::Pinned) if basis != CurveBasis::Bezier => n - 1,
        (CurveType::Cubic, _) => {
            if n >= 4 {
                (n - 4) / step + 1
            } else {
                0
            }
        }
    };
    segs.max(0) as usize
}

/// Varying values for one curve of `n_cvs` CVs under `convention`.
///
/// `None` where usd-core 26.11 has no meaningful answer: its size arithmetic
/// underflows (`size_t`) for cubic nonperiodic / pinned counts below 4 and
/// for negative counts.
pub fn varying_count(
    curve_type: CurveType,
    basis: CurveBasis,
    wrap: CurveWrap,
    n_cvs: i64,
    convention: SizeConvention,
) -> Option<usize> {
    let periodic = wrap == CurveWrap::Periodic;
    match convention {
        SizeConvention::SchemaDoc => {
            if n_cvs <= 0 {
                return Some(0);
            }
            let segs = segments_for_sizing(curve_type, basis, wrap, n_cvs);
            Some(if periodic { segs } else { segs + 1 })
        }
        SizeConvention::Usd2611 => {
            if n_cvs < 0 {
                return None;
            }
            let n = n_cvs as usize;
            match curve_type {
                CurveType::Linear => Some(if periodic { n + 1 } else { n }),
                CurveType::Cubic => {
                    let step = vstep(curve_type, basis);
                    if periodic {
                        Some(n / step)
                    } else if n >= 4 {
                        Some((n - 4) / step + 2)
                    } else {
                        None
                    }
                }
            }
        }
    }
}

/// Total varying size of a prim under `convention` (`None`: undefined there).
pub fn varying_size(
    curve_type: CurveType,
    basis: CurveBasis,
    wrap: CurveWrap,
    counts: &[i32],
    convention: SizeConvention,
) -> Option<usize> {
    counts
        .iter()
        .map(|&n| varying_count(curve_type, basis, wrap, n as i64, convention))
        .sum()
}

/// Uniform size of a prim: one value per curve.
pub fn uniform_size(counts: &[i32]) -> usize {
    counts.len()
}

/// Vertex size of a prim: one value per CV (negative counts hold none).
pub fn vertex_size(counts: &[i32]) -> usize {
    counts.iter().map(|&n| n.max(0) as usize).sum()
}

/// A validated primvar, stored by interpolation.
#[derive(Clone, Debug)]
enum Values<T> {
    Constant(T),
    Uniform(Vec<T>),
    /// `starts[i]..starts[i+1]` are curve `i`'s values; `wraps`: periodic
    /// doc-sized data, whose last value interpolates back to the first.
    Varying { values: Vec<T>, starts: Vec<usize>, wraps: bool },
    Vertex(Vec<T>),
}

impl<T> Values<T> {
    fn interpolation(&self) -> Interpolation {
        match self {
            Self::Constant(_) => Interpolation::Constant,
            Self::Uniform(_) => Interpolation::Uniform,
            Self::Varying { .. } => Interpolation::Varying,
            Self::Vertex(_) => Interpolation::Vertex,
        }
    }
}

/// Jacobi steps of [`CurveSet::fit_vertex_f32`] for a B-spline: each at
/// least halves the interpolation's error at the CVs' own points (the step's
/// factor is 1 − 1.5 · (4 + 2 cos θ) / 6 ∈ [−½, ½] per wavelength θ;
/// alternating and smooth values are the slowest), so six leave under 2 %
/// of it.
pub const FIT_ITERATIONS: usize = 6;

/// Values that the bases can blend: `f32` and `Vec3`.
trait Blend: Copy + Add<Output = Self> + Sub<Output = Self> + Mul<f32, Output = Self> {}
impl<T: Copy + Add<Output = T> + Sub<Output = T> + Mul<f32, Output = T>> Blend for T {}

/// One validated `BasisCurves` prim: its data, which curves are usable, and
/// evaluators along each curve.
#[derive(Clone, Debug)]
pub struct CurveSet {
    name: String,
    curve_type: CurveType,
    basis: CurveBasis,
    wrap: CurveWrap,
    points: Vec<Vec3>,
    /// `starts[i]..starts[i+1]` are curve `i`'s CVs (`n_curves + 1` entries).
    starts: Vec<usize>,
    /// Segment count per curve; 0 for an invalid curve.
    n_segments: Vec<u32>,
    valid: Vec<bool>,
    n_valid: usize,
    widths: Option<Values<f32>>,
    colors: Option<Values<Vec3>>,
    /// Authored ids (as u64 bit patterns), one per curve, all distinct.
    ids: Option<Vec<u64>>,
    /// Identity → curve index, for authored ids.
    id_lookup: HashMap<u64, usize>,
}

/// Validates one prim: decides which curves are usable and why the others
/// are not, and checks each primvar's size against its interpolation.
///
/// # Errors
///
/// [`CurvesError`] when the curves cannot be located: `curveVertexCounts`
/// (negative entries taken as 0) summing to other than `points.len()`, or more
/// than `u32::MAX` curves or points.
///
/// ```
/// use glam::Vec3;
/// use hairgi::types::*;
/// let hair = HairCurves {
///     name: "/Hair".into(),
///     curve_type: CurveType::Linear,
///     basis: CurveBasis::Bezier,
///     wrap: CurveWrap::Nonperiodic,
///     curve_vertex_counts: vec![2],
///     points: vec![Vec3::ZERO, Vec3::X],
///     widths: None,
///     display_color: None,
///     curve_ids: None,
/// };
/// let (set, warnings) = hairgi::curves::validate(hair).unwrap();
/// assert!(warnings.is_empty());
/// assert_eq!(set.position(0, 0.5), Vec3::new(0.5, 0.0, 0.0));
/// ```
pub fn validate(hair: HairCurves) -> Result<(CurveSet, Vec<Warning>), CurvesError> {
    let HairCurves {
        name,
        curve_type,
        basis,
        wrap,
        curve_vertex_counts: counts,
        points,
        widths,
        display_color,
        curve_ids,
    } = hair;
    let limit = u32::MAX as u64;
    if counts.len() as u64 > limit {
        return Err(CurvesError::TooLarge {
            prim: name,
            attribute: ATTR_COUNTS,
            found: counts.len() as u64,
            limit,
        });
    }
    if points.len() as u64 > limit {
        return Err(CurvesError::TooLarge { prim: name, attribute: ATTR_POINTS, found: points.len() as u64, limit });
    }
    let sum: u64 = counts.iter().map(|&n| n.max(0) as u64).sum();
    if sum != points.len() as u64 {
        return Err(CurvesError::CountSumMismatch {
            prim: name,
            attribute: ATTR_COUNTS,
            found: sum,
            expected: points.len() as u64,
        });
    }

    let mut warnings = Vec::new();
    let warn = |warnings: &mut Vec<Warning>, attribute: &str, curve: Option<usize>, message: String| {
        warnings.push(Warning {
            prim: name.clone(),
            attribute: Some(attribute.to_string()),
            curve,
            message,
        });
    };

    let n_curves = counts.len();
    let mut starts = Vec::with_capacity(n_curves + 1);
    let mut n_segments = Vec::with_capacity(n_curves);
    let mut valid = Vec::with_capacity(n_curves);
    let mut start = 0usize;
    for (i, &n) in counts.iter().enumerate() {
        starts.push(start);
        let n_cvs = n.max(0) as usize;
        let cvs = &points[start..start + n_cvs];
        start += n_cvs;
        if let Some(problem) = count_problem(curve_type, basis, wrap, n as i64) {
            warn(&mut warnings, ATTR_COUNTS, Some(i), format!("{problem}; curve skipped"));
            valid.push(false);
            n_segments.push(0);
            continue;
        }
        if let Some(j) = cvs.iter().position(|p| !p.is_finite()) {
            warn(
                &mut warnings,
                ATTR_POINTS,
                Some(i),
                format!("CV {j} of the curve is not finite ({}); curve skipped", cvs[j]),
            );
            valid.push(false);
            n_segments.push(0);
            continue;
        }
        valid.push(true);
        n_segments.push(segment_count(curve_type, basis, wrap, n as i64) as u32);
    }
    starts.push(start);
    let n_valid = valid.iter().filter(|&&v| v).count();

    let sizes = Sizes { curve_type, basis, wrap, counts: &counts, n_points: points.len() };
    let widths = widths.and_then(|pv| match check_primvar(&sizes, pv, |w: &f32| w.is_finite() && *w >= 0.0) {
        Ok(values) => Some(values),
        Err(msg) => {
            warn(&mut warnings, ATTR_WIDTHS, None, format!("{msg}; widths ignored (the bake's default width is used)"));
            None
        }
    });
    let colors = display_color.and_then(|pv| match check_primvar(&sizes, pv, |c: &Vec3| c.is_finite()) {
        Ok(values) => Some(values),
        Err(msg) => {
            warn(&mut warnings, ATTR_COLOR, None, format!("{msg}; displayColor ignored (the bake's default colour is used)"));
            None
        }
    });

    let mut id_lookup = HashMap::new();
    let ids = curve_ids.and_then(|ids| {
        if ids.len() != n_curves {
            warn(
                &mut warnings,
                ATTR_IDS,
                None,
                format!("{} ids for {n_curves} curves; curve indices used as identities instead", ids.len()),
            );
            return None;
        }
        let ids: Vec<u64> = ids.iter().map(|&id| id as u64).collect();
        for (i, &id) in ids.iter().enumerate() {
            if let Some(first) = id_lookup.insert(id, i) {
                warn(
                    &mut warnings,
                    ATTR_IDS,
                    Some(i),
                    format!(
                        "id {} is also the id of curve {first}; curve indices used as identities instead",
                        id as i64
                    ),
                );
                id_lookup.clear();
                return None;
            }
        }
        Some(ids)
    });

    Ok((
        CurveSet {
            name,
            curve_type,
            basis,
            wrap,
            points,
            starts,
            n_segments,
            valid,
            n_valid,
            widths,
            colors,
            ids,
            id_lookup,
        },
        warnings,
    ))
}

struct Sizes<'a> {
    curve_type: CurveType,
    basis: CurveBasis,
    wrap: CurveWrap,
    counts: &'a [i32],
    n_points: usize,
}

/// Checks a primvar's size against its interpolation; `Err` says what is wrong.
fn check_primvar<T: Copy + fmt::Debug>(
    sizes: &Sizes,
    pv: Primvar<T>,
    ok: impl Fn(&T) -> bool,
) -> Result<Values<T>, String> {
    let Primvar { values, interpolation } = pv;
    let len = values.len();
    let token = interpolation.token();
    if let Some(j) = values.iter().position(|v| !ok(v)) {
        return Err(format!("value {j} ({:?}) is not finite or is negative", values[j]));
    }
    let mismatch = |expected: String| format!("{token} interpolation needs {expected} values, found {len}");
    match interpolation {
        Interpolation::Constant => {
            if len == 1 {
                Ok(Values::Constant(values[0]))
            } else {
                Err(mismatch("1".into()))
            }
        }
        Interpolation::Uniform => {
            let n = uniform_size(sizes.counts);
            if len == n {
                Ok(Values::Uniform(values))
            } else {
                Err(mismatch(format!("{n} (one per curve)")))
            }
        }
        Interpolation::Vertex => {
            if len == sizes.n_points {
                Ok(Values::Vertex(values))
            } else {
                Err(mismatch(format!("{} (one per CV)", sizes.n_points)))
            }
        }
        Interpolation::Varying => {
            let (ct, b, w) = (sizes.curve_type, sizes.basis, sizes.wrap);
            let doc = varying_size(ct, b, w, sizes.counts, SizeConvention::SchemaDoc);
            let usd = varying_size(ct, b, w, sizes.counts, SizeConvention::Usd2611);
            let convention = if doc == Some(len) {
                SizeConvention::SchemaDoc
            } else if usd == Some(len) {
                SizeConvention::Usd2611
            } else {
                let doc = doc.map_or("undefined".to_string(), |n| n.to_string());
                let usd = usd.map_or("undefined".to_string(), |n| n.to_string());
                return Err(mismatch(format!("{doc} (schema doc) or {usd} (usd-core 26.11)")));
            };
            let mut starts = Vec::with_capacity(sizes.counts.len() + 1);
            let mut start = 0;
            for &n in sizes.counts {
                starts.push(start);
                start += varying_count(ct, b, w, n as i64, convention).unwrap_or(0);
            }
            starts.push(start);
            debug_assert_eq!(start, len);
            let wraps = w == CurveWrap::Periodic && convention == SizeConvention::SchemaDoc;
            Ok(Values::Varying { values, starts, wraps })
        }
        Interpolation::FaceVarying => Err(format!("{token} interpolation is not defined for curves")),
    }
}

// Basis weights for one cubic segment at t ∈ [0, 1], and their derivatives.
fn cubic_weights(basis: CurveBasis, t: f32) -> [f32; 4] {
    let (t2, t3) = (t * t, t * t * t);
    let s = 1.0 - t;
    match basis {
        CurveBasis::Bezier => [s * s * s, 3.0 * s * s * t, 3.0 * s * t2, t3],
        CurveBasis::Bspline => [
            s * s * s / 6.0,
            (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
            (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
            t3 / 6.0,
        ],
        CurveBasis::CatmullRom => [
            0.5 * (-t3 + 2.0 * t2 - t),
            0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
            0.5 * (-3.0 * t3 + 4.0 * t2 + t),
            0.5 * (t3 - t2),
        ],
    }
}

fn cubic_weight_derivs(basis: CurveBasis, t: f32) -> [f32; 4] {
    let t2 = t * t;
    let s = 1.0 - t;
    match basis {
        CurveBasis::Bezier => [-3.0 * s * s, 3.0 * s * (s - 2.0 * t), 3.0 * t * (2.0 * s - t), 3.0 * t2],
        CurveBasis::Bspline => [-0.5 * s * s, 1.5 * t2 - 2.0 * t, -1.5 * t2 + t + 0.5, 0.5 * t2],
        CurveBasis::CatmullRom => [
            0.5 * (-3.0 * t2 + 4.0 * t - 1.0),
            0.5 * (9.0 * t2 - 10.0 * t),
            0.5 * (-9.0 * t2 + 8.0 * t + 1.0),
            0.5 * (3.0 * t2 - 2.0 * t),
        ],
    }
}

impl CurveSet {
    /// Prim path.
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn curve_type(&self) -> CurveType {
        self.curve_type
    }

    /// As authored (unused for linear curves).
    pub fn basis(&self) -> CurveBasis {
        self.basis
    }

    pub fn wrap(&self) -> CurveWrap {
        self.wrap
    }

    /// Number of curves, valid or not.
    pub fn n_curves(&self) -> usize {
        self.valid.len()
    }

    pub fn is_valid(&self, i: usize) -> bool {
        self.valid[i]
    }

    pub fn n_valid(&self) -> usize {
        self.n_valid
    }

    /// Every CV of the prim as authored, in `points` order (curve `i`'s are `cvs(i)`).
    pub fn points(&self) -> &[Vec3] {
        &self.points
    }

    /// Curve `i`'s CVs as authored (empty for a count `<= 0`).
    pub fn cvs(&self, i: usize) -> &[Vec3] {
        &self.points[self.starts[i]..self.starts[i + 1]]
    }

    /// Index in the prim's `points` of curve `i`'s first CV: curve `i`'s
    /// vertex primvar values are `values[first_cv(i)..][..cvs(i).len()]`.
    pub fn first_cv(&self, i: usize) -> usize {
        self.starts[i]
    }

    /// A vertex-interpolated scalar on curve `i` at `u`, blended from `values`
    /// (one per CV of the curve) with the curve's basis, as positions are
    /// (phantom end points included): what a renderer does with a vertex primvar.
    ///
    /// # Panics
    /// If curve `i` is invalid or out of range, or `values` is not one per CV.
    pub fn vertex_f32(&self, i: usize, values: &[f32], u: f32) -> f32 {
        self.check(i);
        assert_eq!(values.len(), self.cvs(i).len(), "curve {i} of {}: one value per CV", self.name);
        self.eval_basis(i, values, u)
    }

    /// The curve parameter of CV `j`'s own point on curve `i`: where the
    /// curve passes through it (linear, Catmull-Rom; a Bézier segment's
    /// ends), or where its weight peaks (B-spline; a Bézier segment's inner
    /// CVs at a third and two thirds of it), clamped to the curve's ends.
    ///
    /// # Panics
    /// If curve `i` is invalid or out of range.
    pub fn cv_parameter(&self, i: usize, j: usize) -> f32 {
        self.check(i);
        let (n, segs) = (self.cvs(i).len(), self.n_segments[i] as f32);
        let s = match self.curve_type {
            CurveType::Linear => j as f32,
            CurveType::Cubic if has_phantoms(self.curve_type, self.basis, self.wrap) => j as f32,
            CurveType::Cubic if self.basis == CurveBasis::Bezier => j as f32 / 3.0,
            // Segment k blends CVs k … k + 3 and peaks on (passes) k + 1 at its start.
            CurveType::Cubic if self.wrap == CurveWrap::Periodic => ((j + n - 1) % n) as f32,
            CurveType::Cubic => j as f32 - 1.0,
        };
        s.clamp(0.0, segs) / segs
    }

    /// Per-CV values of curve `i` whose vertex interpolation
    /// ([`vertex_f32`](Self::vertex_f32): what a renderer reads along the
    /// curve) is `targets[j]` at each CV's own point
    /// ([`cv_parameter`](Self::cv_parameter)), written into `out`. Curves
    /// through their CVs (linear, Catmull-Rom) take the targets; a B-spline
    /// blends its CVs (a sixth, two thirds, a sixth at a CV's own point), so
    /// its values are solved for by [`FIT_ITERATIONS`] Jacobi steps (each
    /// at least halves what is left); the two end CVs of a
    /// nonperiodic, unpinned B-spline, which no point of the curve is near,
    /// take their neighbours'. Bézier curves take the targets (their inner
    /// CVs' weights do not dominate, so the steps would not converge).
    ///
    /// # Panics
    /// If curve `i` is invalid or out of range, or `targets` or `out` is not
    /// one value per CV.
    pub fn fit_vertex_f32(&self, i: usize, targets: &[f32], out: &mut [f32]) {
        self.fit_vertex(i, targets, out)
    }

    /// [`fit_vertex_f32`](Self::fit_vertex_f32) for a colour or vector.
    ///
    /// # Panics
    /// As [`fit_vertex_f32`](Self::fit_vertex_f32).
    pub fn fit_vertex_vec3(&self, i: usize, targets: &[Vec3], out: &mut [Vec3]) {
        self.fit_vertex(i, targets, out)
    }

    fn fit_vertex<T: Blend>(&self, i: usize, targets: &[T], out: &mut [T]) {
        let n = self.cvs(i).len();
        assert!(targets.len() == n && out.len() == n, "curve {i} of {}: one value per CV", self.name);
        out.copy_from_slice(targets);
        if self.curve_type != CurveType::Cubic || self.basis != CurveBasis::Bspline {
            return;
        }
        let u: Vec<f32> = (0..n).map(|j| self.cv_parameter(i, j)).collect();
        // A CV's own weight at its own point (away from the ends): 2/3.
        let inv_diag = 1.5;
        let open_ends = self.wrap == CurveWrap::Nonperiodic;
        let mut residual = vec![targets[0] * 0.0; n];
        for _ in 0..FIT_ITERATIONS {
            for j in 0..n {
                residual[j] = targets[j] - self.eval_basis(i, out, u[j]);
            }
            for j in 0..n {
                out[j] = out[j] + residual[j] * inv_diag;
            }
            if open_ends && n >= 4 {
                out[0] = out[1];
                out[n - 1] = out[n - 2];
            }
        }
    }

    /// [`vertex_f32`](Self::vertex_f32) for a colour or vector.
    ///
    /// # Panics
    /// As [`vertex_f32`](Self::vertex_f32).
    pub fn vertex_vec3(&self, i: usize, values: &[Vec3], u: f32) -> Vec3 {
        self.check(i);
        assert_eq!(values.len(), self.cvs(i).len(), "curve {i} of {}: one value per CV", self.name);
        self.eval_basis(i, values, u)
    }

    /// Segments of curve `i`; 0 for an invalid curve.
    pub fn segment_count(&self, i: usize) -> usize {
        self.n_segments[i] as usize
    }

    /// The identity of curve `i` across frames: its authored id (the i64's
    /// bits) when the prim has usable ids, else its index.
    pub fn identity(&self, i: usize) -> u64 {
        match &self.ids {
            Some(ids) => ids[i],
            None => i as u64,
        }
    }

    /// `true` when identities come from authored ids.
    pub fn has_authored_ids(&self) -> bool {
        self.ids.is_some()
    }

    /// The curve whose [`identity`](Self::identity) is `identity`, if any.
    pub fn curve_index(&self, identity: u64) -> Option<usize> {
        match &self.ids {
            Some(_) => self.id_lookup.get(&identity).copied(),
            None => (identity < self.n_curves() as u64).then_some(identity as usize),
        }
    }

    /// How the usable widths are interpolated; `None`: no usable widths.
    pub fn widths_interpolation(&self) -> Option<Interpolation> {
        self.widths.as_ref().map(Values::interpolation)
    }

    /// How the usable colours are interpolated; `None`: no usable colours.
    pub fn color_interpolation(&self) -> Option<Interpolation> {
        self.colors.as_ref().map(Values::interpolation)
    }

    /// Segment index and local parameter for `u` on curve `i`.
    fn locate(&self, i: usize, u: f32) -> (usize, f32) {
        let n = self.n_segments[i] as usize;
        let s = u.clamp(0.0, 1.0) * n as f32;
        let k = (s as usize).min(n - 1);
        (k, s - k as f32)
    }

    /// The 4 (cubic) or 2 (linear) values of segment `k` of curve `i`, read
    /// from `values` (one per CV of the curve), phantoms included.
    fn segment_values<T: Blend>(&self, values: &[T], k: usize) -> [T; 4] {
        let n = values.len();
        match self.curve_type {
            CurveType::Linear => {
                let b = if self.wrap == CurveWrap::Periodic { (k + 1) % n } else { k + 1 };
                [values[k], values[b], values[b], values[b]]
            }
            CurveType::Cubic => {
                if has_phantoms(self.curve_type, self.basis, self.wrap) {
                    let at = |j: isize| -> T {
                        if j < 0 {
                            values[0] * 2.0 - values[1]
                        } else if j as usize >= n {
                            values[n - 1] * 2.0 - values[n - 2]
                        } else {
                            values[j as usize]
                        }
                    };
                    let k = k as isize;
                    [at(k - 1), at(k), at(k + 1), at(k + 2)]
                } else {
                    let base = k * vstep(self.curve_type, self.basis);
                    // Periodic indices wrap; nonperiodic ones are in range.
                    std::array::from_fn(|j| values[(base + j) % n])
                }
            }
        }
    }

    /// Blends `values` (one per CV of curve `i`) with the curve's basis at `u`.
    fn eval_basis<T: Blend>(&self, i: usize, values: &[T], u: f32) -> T {
        let (k, t) = self.locate(i, u);
        self.blend(&self.segment_values(values, k), t)
    }

    /// One segment's values blended at local parameter `t`.
    #[inline]
    fn blend<T: Blend>(&self, v: &[T; 4], t: f32) -> T {
        match self.curve_type {
            CurveType::Linear => v[0] * (1.0 - t) + v[1] * t,
            CurveType::Cubic => {
                let w = cubic_weights(self.basis, t);
                v[0] * w[0] + v[1] * w[1] + v[2] * w[2] + v[3] * w[3]
            }
        }
    }

    /// An evaluator of [`position`](Self::position) along curve `i` that keeps
    /// the last segment's control values between calls: the same bits, with
    /// the segment's values looked up once per segment when the parameters
    /// come in order.
    ///
    /// # Panics
    /// If curve `i` is invalid or out of range.
    pub fn positions(&self, i: usize) -> CurvePositions<'_> {
        self.check(i);
        CurvePositions { set: self, i, cvs: self.cvs(i), k: usize::MAX, v: [Vec3::ZERO; 4] }
    }

    fn check(&self, i: usize) {
        assert!(self.valid[i], "curve {i} of {} is invalid and cannot be evaluated", self.name);
    }

    /// Position on curve `i` at `u ∈ [0, 1]` (clamped), local space.
    ///
    /// # Panics
    /// If curve `i` is invalid (see [`is_valid`](Self::is_valid)) or out of range.
    pub fn position(&self, i: usize, u: f32) -> Vec3 {
        self.check(i);
        self.eval_basis(i, self.cvs(i), u)
    }

    /// Derivative of [`position`](Self::position) with respect to `u`.
    ///
    /// # Panics
    /// If curve `i` is invalid or out of range.
    pub fn tangent(&self, i: usize, u: f32) -> Vec3 {
        self.check(i);
        let (k, t) = self.locate(i, u);
        let v = self.segment_values(self.cvs(i), k);
        let d_dt = match self.curve_type {
            CurveType::Linear => v[1] - v[0],
            CurveType::Cubic => {
                let w = cubic_weight_derivs(self.basis, t);
                v[0] * w[0] + v[1] * w[1] + v[2] * w[2] + v[3] * w[3]
            }
        };
        d_dt * self.n_segments[i] as f32
    }

    /// Evaluates a validated primvar on curve `i` at `u`.
    fn eval_values<T: Blend>(&self, values: &Values<T>, i: usize, u: f32) -> T {
        match values {
            Values::Constant(v) => *v,
            Values::Uniform(v) => v[i],
            Values::Vertex(v) => self.eval_basis(i, &v[self.starts[i]..self.starts[i + 1]], u),
            Values::Varying { values, starts, wraps } => {
                let v = &values[starts[i]..starts[i + 1]];
                let m = v.len();
                match m {
                    0 => unreachable!("valid curves have at least one varying value"),
                    1 => v[0],
                    _ => {
                        let pieces = if *wraps { m } else { m - 1 };
                        let s = u.clamp(0.0, 1.0) * pieces as f32;
                        let k = (s as usize).min(pieces - 1);
                        let t = s - k as f32;
                        v[k] * (1.0 - t) + v[(k + 1) % m] * t
                    }
                }
            }
        }
    }

    /// Hair diameter on curve `i` at `u`, scene units, `>= 0`; `None` when
    /// the prim has no usable widths.
    ///
    /// # Panics
    /// If curve `i` is invalid or out of range.
    pub fn width(&self, i: usize, u: f32) -> Option<f32> {
        self.check(i);
        let widths = self.widths.as_ref()?;
        Some(self.eval_values(widths, i, u).max(0.0))
    }

    /// `displayColor` on curve `i` at `u`, linear RGB, `>= 0`; `None` when
    /// the prim has no usable colours.
    ///
    /// # Panics
    /// If curve `i` is invalid or out of range.
    pub fn color(&self, i: usize, u: f32) -> Option<Vec3> {
        self.check(i);
        let colors = self.colors.as_ref()?;
        Some(self.eval_values(colors, i, u).max(Vec3::ZERO))
    }
}

/// [`CurveSet::positions`]: positions along one curve.
pub struct CurvePositions<'a> {
    set: &'a CurveSet,
    i: usize,
    cvs: &'a [Vec3],
    /// The segment whose values `v` holds (`usize::MAX`: none yet).
    k: usize,
    v: [Vec3; 4],
}

impl CurvePositions<'_> {
    /// [`CurveSet::position`] at `u`, bit for bit.
    #[inline]
    pub fn at(&mut self, u: f32) -> Vec3 {
        let (k, t) = self.set.locate(self.i, u);
        if k != self.k {
            self.v = self.set.segment_values(self.cvs, k);
            self.k = k;
        }
        self.set.blend(&self.v, t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use CurveBasis::*;
    use CurveType::*;
    use CurveWrap::*;

    /// (name, type, basis, wrap, counts, varying length, expected size by the doc's rules, by usd-core 26.11's)
    type SizeCase<'a> = (&'a str, CurveType, CurveBasis, CurveWrap, &'a [i32], usize, Option<usize>);
    /// (type, basis, wrap, counts, segments per curve, varying values per curve)
    type CountRow<'a> = (CurveType, CurveBasis, CurveWrap, &'a [i32], &'a [usize], &'a [usize]);
    /// (name, type, basis, wrap, counts, invalid curve indices)
    type InvalidCase<'a> = (&'a str, CurveType, CurveBasis, CurveWrap, &'a [i32], &'a [usize]);

    const EPS: f32 = 1e-5;

    fn hair(t: CurveType, b: CurveBasis, w: CurveWrap, counts: Vec<i32>, points: Vec<Vec3>) -> HairCurves {
        HairCurves {
            name: "/World/hair".into(),
            curve_type: t,
            basis: b,
            wrap: w,
            curve_vertex_counts: counts,
            points,
            widths: None,
            display_color: None,
            curve_ids: None,
        }
    }

    /// A wiggly CV list that is not symmetric, so bugs in indexing show.
    fn wiggle(n: usize) -> Vec<Vec3> {
        (0..n)
            .map(|i| {
                let f = i as f32;
                Vec3::new(f, (f * 1.3).sin() * 2.0, (f * 0.7).cos() + 0.1 * f * f)
            })
            .collect()
    }

    fn set1(t: CurveType, b: CurveBasis, w: CurveWrap, pts: Vec<Vec3>) -> CurveSet {
        let n = pts.len() as i32;
        let (set, warnings) = validate(hair(t, b, w, vec![n], pts)).unwrap();
        assert!(warnings.is_empty(), "{warnings:?}");
        set
    }

    fn close(a: Vec3, b: Vec3) -> bool {
        (a - b).length() <= EPS * (1.0 + a.length().max(b.length()))
    }

    #[test]
    fn a_cvs_own_parameter_is_where_the_curve_passes_it() {
        // Through the CVs: linear and Catmull-Rom (its interior CVs; pinned:
        // all), a Bézier segment's ends; a pinned B-spline's ends.
        let pts = wiggle(10);
        let on = |set: &CurveSet, j: usize| close(set.position(0, set.cv_parameter(0, j)), set.cvs(0)[j]);
        let linear = set1(Linear, Bspline, Nonperiodic, pts.clone());
        assert!((0..10).all(|j| on(&linear, j)));
        let catmull = set1(Cubic, CatmullRom, Nonperiodic, pts.clone());
        assert!((1..9).all(|j| on(&catmull, j)));
        let catmull_pinned = set1(Cubic, CatmullRom, Pinned, pts.clone());
        assert!((0..10).all(|j| on(&catmull_pinned, j)));
        let bezier = set1(Cubic, Bezier, Nonperiodic, pts.clone());
        assert!([0, 3, 6, 9].iter().all(|&j| on(&bezier, j)));
        let bspline_pinned = set1(Cubic, Bspline, Pinned, pts.clone());
        assert!(on(&bspline_pinned, 0) && on(&bspline_pinned, 9));
        // A B-spline's interior CV: where its weight peaks, (c₋ + 4c + c₊) / 6.
        let bspline = set1(Cubic, Bspline, Nonperiodic, pts.clone());
        let peak = (pts[3] + pts[4] * 4.0 + pts[5]) / 6.0;
        assert!(close(bspline.position(0, bspline.cv_parameter(0, 4)), peak));
        let periodic = set1(Cubic, Bspline, Periodic, pts.clone());
        let wrapped = (pts[9] + pts[0] * 4.0 + pts[1]) / 6.0;
        assert!(close(periodic.position(0, periodic.cv_parameter(0, 0)), wrapped));
    }

    #[test]
    fn fitted_values_read_back_as_the_targets_along_a_b_spline() {
        // Targets that change fast along the curve (a renderer reading the
        // targets themselves as CV values blurs them by (1, 4, 1) / 6).
        let n = 16;
        let targets: Vec<f32> = (0..n).map(|j| 0.5 + 0.4 * (j as f32 * 1.9).sin()).collect();
        for wrap in [Nonperiodic, Pinned, Periodic] {
            let set = set1(Cubic, Bspline, wrap, wiggle(n));
            let mut fitted = vec![0.0; n];
            set.fit_vertex_f32(0, &targets, &mut fitted);
            // The unpinned ends have no point of the curve near them.
            let inner = if wrap == Nonperiodic { 2..n - 2 } else { 0..n };
            let read = |v: &[f32], j: usize| set.vertex_f32(0, v, set.cv_parameter(0, j));
            let worst = |v: &[f32]| inner.clone().map(|j| (read(v, j) - targets[j]).abs()).fold(0.0f32, f32::max);
            assert!(worst(&fitted) < 0.02, "{wrap:?}: fitted values read back {} off", worst(&fitted));
            assert!(worst(&targets) > 0.1, "{wrap:?}: the targets themselves read back {} off", worst(&targets));
            assert!(fitted.iter().all(|v| v.is_finite()));
        }
        // Through their CVs: the targets as they are.
        let set = set1(Cubic, CatmullRom, Nonperiodic, wiggle(n));
        let mut fitted = vec![0.0; n];
        set.fit_vertex_f32(0, &targets, &mut fitted);
        assert_eq!(fitted, targets);
    }

    // ---- size rules: cases from /work/shared/usd_conformance/manifest.json ----

    /// (file/prim, type, basis, wrap, counts, varying len, expected_doc, expected_usd2611)
    #[test]
    fn varying_sizes_match_manifest() {
        let cases: &[SizeCase] = &[
            // issue2775/pinnedBsplineVaryingWidths.usda /Bspline: doc 7, 26.11 5
            ("issue2775 /Bspline", Cubic, Bspline, Pinned, &[7], 7, Some(5)),
            // synthetic/missingCombos.usda /World/cubic_catmullRom_periodic_varyingWidths
            ("catmullRom_periodic_varyingWidths", Cubic, CatmullRom, Periodic, &[4, 6], 10, Some(10)),
            // synthetic/missingCombos.usda /World/cubic_bezier_periodic_varyingWidths
            ("bezier_periodic_varyingWidths", Cubic, Bezier, Periodic, &[6, 9], 5, Some(5)),
            // synthetic/missingCombos.usda /World/cubic_bspline_nonperiodic_varyingWidths
            ("bspline_nonperiodic_varyingWidths", Cubic, Bspline, Nonperiodic, &[5, 4, 6, 7], 14, Some(14)),
            // synthetic/missingCombos.usda /World/ribbon_bezier_varyingNormals
            ("ribbon_bezier_varyingNormals", Cubic, Bezier, Nonperiodic, &[7], 3, Some(3)),
            // usdGeomExamples/basisCurves.usda /Linear/Tubes/VaryingWidth
            ("/Linear/Tubes/VaryingWidth", Linear, Bezier, Nonperiodic, &[7], 7, Some(7)),
            // testUsdImagingGLCurves/moreCurves.usda /World/Bspline/Bspline_Tube_varying
            ("Bspline_Tube_varying", Cubic, Bspline, Nonperiodic, &[5], 3, Some(3)),
            // testUsdImagingGLCurves/moreCurves.usda /World/CatmullRom/CatmullRom_Tube_varying
            ("CatmullRom_Tube_varying", Cubic, CatmullRom, Nonperiodic, &[5], 3, Some(3)),
            // testUsdImagingGLCurves/moreCurves.usda /World/Lines/Lines_Tube
            ("Lines_Tube", Linear, Bezier, Nonperiodic, &[3], 3, Some(3)),
            // testUsdImagingGLBasicDrawing/BasisCurves1.usda /px_basisCurves1: 86 varying widths
            (
                "/px_basisCurves1",
                Cubic,
                Bezier,
                Nonperiodic,
                &[16, 10, 7, 13, 19, 19, 13, 19, 16, 16, 10, 13, 10, 10, 19, 16],
                86,
                Some(86),
            ),
        ];
        for &(what, t, b, w, counts, doc, usd) in cases {
            assert_eq!(varying_size(t, b, w, counts, SizeConvention::SchemaDoc), Some(doc), "{what} doc");
            assert_eq!(varying_size(t, b, w, counts, SizeConvention::Usd2611), usd, "{what} 26.11");
        }
    }

    #[test]
    fn schema_doc_example_table() {
        // The worked example in UsdGeomBasisCurves' class doc: segment and
        // varying counts per curve.
        let rows: &[CountRow] = &[
            (Linear, Bezier, Nonperiodic, &[2, 3, 2, 5], &[1, 2, 1, 4], &[2, 3, 2, 5]),
            (Cubic, Bezier, Nonperiodic, &[4, 7, 10, 4, 7], &[1, 2, 3, 1, 2], &[2, 3, 4, 2, 3]),
            (Cubic, Bspline, Nonperiodic, &[5, 4, 6, 7], &[2, 1, 3, 4], &[3, 2, 4, 5]),
            (Cubic, Bezier, Periodic, &[6, 9, 6], &[2, 3, 2], &[2, 3, 2]),
            (Linear, Bezier, Periodic, &[3, 7], &[3, 7], &[3, 7]),
        ];
        for &(t, b, w, counts, segs, vary) in rows {
            for (k, &n) in counts.iter().enumerate() {
                assert_eq!(segment_count(t, b, w, n as i64), segs[k], "{t:?} {b:?} {w:?} n={n}");
                assert_eq!(varying_count(t, b, w, n as i64, SizeConvention::SchemaDoc), Some(vary[k]));
            }
        }
        // 26.11 gives linear periodic curves one more varying value each.
        assert_eq!(varying_size(Linear, Bezier, Periodic, &[3, 7], SizeConvention::Usd2611), Some(12));
    }

    #[test]
    fn uniform_vertex_sizes_match_manifest() {
        // testUsdImagingGLCurves/pinnedCurves.usda /World/curve: counts [5,3,2,1],
        // 11 vertex widths, 4 uniform displayColor.
        assert_eq!(vertex_size(&[5, 3, 2, 1]), 11);
        assert_eq!(uniform_size(&[5, 3, 2, 1]), 4);
        // synthetic/missingCombos.usda /World/linear_na_periodic_vertexWidths: [3,7], 10 vertex
        assert_eq!(vertex_size(&[3, 7]), 10);
        // synthetic/invalidCurves.usda /World/widthsSizeMismatch: [4,4] needs 8 vertex widths
        assert_eq!(vertex_size(&[4, 4]), 8);
        // synthetic/invalidCurves.usda /World/negativeCount: [-2, 4] over 4 points
        assert_eq!(vertex_size(&[-2, 4]), 4);
    }

    #[test]
    fn invalid_curves_match_manifest() {
        // synthetic/invalidCurves.usda and others: invalidCurveIndices(docRules)
        let cases: &[InvalidCase] = &[
            ("bezierCountNotMultipleOfVstep", Cubic, Bezier, Nonperiodic, &[5], &[0]),
            ("cubicTooFewCVs", Cubic, Bspline, Nonperiodic, &[3], &[0]),
            ("bezierTooFewCVs", Cubic, Bezier, Nonperiodic, &[3], &[0]),
            ("pinnedOneCV", Cubic, Bspline, Pinned, &[1], &[0]),
            ("linearOneCV", Linear, Bezier, Nonperiodic, &[1], &[0]),
            ("periodicBezierBadCount", Cubic, Bezier, Periodic, &[7], &[0]),
            ("zeroCount", Cubic, Bspline, Nonperiodic, &[0, 4], &[0]),
            ("negativeCount", Linear, Bezier, Nonperiodic, &[-2, 4], &[0]),
            // testUsdImagingGLCurves/pinnedCurves.usda /World/curve
            ("pinnedCurves", Cubic, Bspline, Pinned, &[5, 3, 2, 1], &[3]),
            // testUsdImagingGLCurves/basicCurves.usda /World/BezierClosedBad
            ("BezierClosedBad", Cubic, Bezier, Periodic, &[4], &[0]),
            // testUsdGeomBasisCurves/basisCurves.usda /BezierCubic
            ("BezierCubic", Cubic, Bezier, Nonperiodic, &[5, 5], &[0, 1]),
            // testUsdGeomBasisCurves/basisCurves.usda: valid prims
            ("LinearPeriodic", Linear, Bezier, Periodic, &[3, 7], &[]),
            ("CubicPinnedCatmullRom", Cubic, CatmullRom, Pinned, &[2, 3, 4, 5], &[]),
            ("CubicPinnedBezier", Cubic, Bezier, Pinned, &[4, 7, 10, 4, 7], &[]),
            ("CubicPeriodicBspline", Cubic, Bspline, Periodic, &[6, 9, 6], &[]),
            // synthetic/missingCombos.usda /World/linear_na_pinned_vertexWidths
            ("linear_na_pinned", Linear, Bezier, Pinned, &[3, 5], &[]),
        ];
        for &(what, t, b, w, counts, invalid) in cases {
            let n_points = vertex_size(counts);
            let (set, warnings) = validate(hair(t, b, w, counts.to_vec(), wiggle(n_points))).unwrap();
            let bad: Vec<usize> = (0..set.n_curves()).filter(|&i| !set.is_valid(i)).collect();
            assert_eq!(bad, invalid, "{what}");
            let warned: Vec<usize> = warnings.iter().filter_map(|w| w.curve).collect();
            assert_eq!(warned, invalid, "{what}: {warnings:?}");
            assert!(warnings.iter().all(|w| w.attribute.as_deref() == Some(ATTR_COUNTS)));
            assert_eq!(set.n_valid(), counts.len() - invalid.len());
        }
    }

    #[test]
    fn sum_mismatch_names_prim_and_attribute() {
        // synthetic/invalidCurves.usda /World/pointsCountMismatch: [4,4] over 7 points
        let mut h = hair(Cubic, Bspline, Nonperiodic, vec![4, 4], wiggle(7));
        h.name = "/World/pointsCountMismatch".into();
        let err = validate(h).unwrap_err();
        assert_eq!(
            err,
            CurvesError::CountSumMismatch {
                prim: "/World/pointsCountMismatch".into(),
                attribute: "curveVertexCounts",
                found: 8,
                expected: 7,
            }
        );
        let text = err.to_string();
        assert!(text.contains("/World/pointsCountMismatch") && text.contains("curveVertexCounts"), "{text}");
        assert!(text.contains('8') && text.contains('7'));
    }

    #[test]
    fn nan_cv_makes_its_curve_invalid() {
        let mut pts = wiggle(8);
        pts[6].y = f32::NAN;
        let (set, warnings) = validate(hair(Cubic, Bspline, Nonperiodic, vec![4, 4], pts)).unwrap();
        assert!(set.is_valid(0));
        assert!(!set.is_valid(1));
        assert_eq!(warnings.len(), 1);
        assert_eq!(warnings[0].curve, Some(1));
        assert_eq!(warnings[0].attribute.as_deref(), Some("points"));
        let mut pts = wiggle(4);
        pts[0].x = f32::INFINITY;
        let (set, _) = validate(hair(Linear, Bezier, Nonperiodic, vec![4], pts)).unwrap();
        assert_eq!(set.n_valid(), 0);
    }

    // ---- evaluation: independent evidence per type / basis / wrap ----

    #[test]
    fn positions_evaluator_matches_position_bit_for_bit() {
        let mut rng = crate::rng::SplitMix64::new(17);
        for t in [Linear, Cubic] {
            for b in [Bezier, Bspline, CatmullRom] {
                for w in [Nonperiodic, Periodic, Pinned] {
                    for n in [4usize, 7, 10, 13] {
                        let Ok((set, _)) = validate(hair(t, b, w, vec![n as i32], wiggle(n))) else { continue };
                        if !set.is_valid(0) {
                            continue;
                        }
                        let mut us: Vec<f32> = (0..200).map(|j| j as f32 / 199.0).collect();
                        // Segment boundaries, out-of-range and out-of-order parameters.
                        let n_segs = set.segment_count(0);
                        us.extend((0..=n_segs).map(|k| k as f32 / n_segs as f32));
                        us.extend([-0.5, 1.5, 0.999_999, 1e-9]);
                        us.extend((0..100).map(|_| rng.next_f32()));
                        let mut eval = set.positions(0);
                        for &u in &us {
                            assert_eq!(eval.at(u).to_array().map(f32::to_bits), set.position(0, u).to_array().map(f32::to_bits), "{t:?} {b:?} {w:?} {n} at {u}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn linear_closed_form() {
        let pts = vec![Vec3::ZERO, Vec3::new(2.0, 0.0, 0.0), Vec3::new(2.0, 4.0, 0.0)];
        let s = set1(Linear, Bezier, Nonperiodic, pts.clone());
        assert_eq!(s.segment_count(0), 2);
        assert!(close(s.position(0, 0.0), pts[0]));
        assert!(close(s.position(0, 0.25), Vec3::new(1.0, 0.0, 0.0)));
        assert!(close(s.position(0, 0.5), pts[1]));
        assert!(close(s.position(0, 1.0), pts[2]));
        // du covers half the curve per segment: d/du = 2 × segment vector.
        assert!(close(s.tangent(0, 0.25), Vec3::new(4.0, 0.0, 0.0)));
        assert!(close(s.tangent(0, 0.75), Vec3::new(0.0, 8.0, 0.0)));
        // pinned linear is nonperiodic linear
        let p = set1(Linear, Bezier, Pinned, pts.clone());
        for u in [0.0, 0.3, 0.5, 0.9, 1.0] {
            assert_eq!(p.position(0, u), s.position(0, u));
        }
        // periodic linear: 3 segments, the last returns to the start
        let c = set1(Linear, Bezier, Periodic, pts.clone());
        assert_eq!(c.segment_count(0), 3);
        assert!(close(c.position(0, 1.0 / 3.0), pts[1]));
        assert!(close(c.position(0, 2.0 / 3.0), pts[2]));
        assert!(close(c.position(0, 5.0 / 6.0), Vec3::new(1.0, 2.0, 0.0)));
        assert!(close(c.position(0, 1.0), pts[0]));
    }

    #[test]
    fn bezier_closed_form_and_end_points() {
        // One segment (0,0,0) (1,2,0) (3,2,0) (4,0,0): B(½) = (P0 + 3P1 + 3P2 + P3)/8 = (2, 1.5, 0).
        let pts = vec![Vec3::ZERO, Vec3::new(1.0, 2.0, 0.0), Vec3::new(3.0, 2.0, 0.0), Vec3::new(4.0, 0.0, 0.0)];
        let s = set1(Cubic, Bezier, Nonperiodic, pts.clone());
        assert!(close(s.position(0, 0.0), pts[0]));
        assert!(close(s.position(0, 0.5), Vec3::new(2.0, 1.5, 0.0)));
        assert!(close(s.position(0, 1.0), pts[3]));
        // B'(0) = 3 (P1 − P0), B'(1) = 3 (P3 − P2)
        assert!(close(s.tangent(0, 0.0), Vec3::new(3.0, 6.0, 0.0)));
        assert!(close(s.tangent(0, 1.0), Vec3::new(3.0, -6.0, 0.0)));
        // Two segments: passes through P0, P3, P6 at u = 0, ½, 1; pinned is the same curve.
        let pts = wiggle(7);
        for wrap in [Nonperiodic, Pinned] {
            let s = set1(Cubic, Bezier, wrap, pts.clone());
            assert_eq!(s.segment_count(0), 2);
            assert!(close(s.position(0, 0.0), pts[0]));
            assert!(close(s.position(0, 0.5), pts[3]));
            assert!(close(s.position(0, 1.0), pts[6]));
        }
    }

    #[test]
    fn bspline_closed_form_and_convex_hull() {
        // Uniform B-spline: S(0) = (P0 + 4P1 + P2)/6, S(½) = (P0 + 23P1 + 23P2 + P3)/48.
        let pts = vec![Vec3::ZERO, Vec3::new(6.0, 0.0, 0.0), Vec3::new(6.0, 6.0, 0.0), Vec3::new(0.0, 6.0, 0.0)];
        let s = set1(Cubic, Bspline, Nonperiodic, pts.clone());
        assert!(close(s.position(0, 0.0), Vec3::new(5.0, 1.0, 0.0)));
        assert!(close(s.position(0, 0.5), Vec3::new(5.75, 3.0, 0.0)));
        assert!(close(s.position(0, 1.0), Vec3::new(5.0, 5.0, 0.0)));
        // Every point of segment k lies in the convex hull of CVs k..k+3: the
        // basis weights are non-negative and sum to 1, checked through
        // barycentric coordinates of a tetrahedron.
        let pts = vec![
            Vec3::ZERO,
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(0.0, 0.0, 1.0),
            Vec3::new(1.0, 1.0, 1.0),
        ];
        let s = set1(Cubic, Bspline, Nonperiodic, pts.clone());
        for j in 0..=20 {
            let u = j as f32 / 40.0; // segment 0 only
            let p = s.position(0, u);
            // barycentric in the tetrahedron P0..P3: (1 - x - y - z, x, y, z)
            let bary = [1.0 - p.x - p.y - p.z, p.x, p.y, p.z];
            assert!(bary.iter().all(|&b| b >= -EPS), "u={u} p={p} {bary:?}");
        }
    }

    #[test]
    fn catmull_rom_passes_through_interior_cvs() {
        let pts = wiggle(6);
        let s = set1(Cubic, CatmullRom, Nonperiodic, pts.clone());
        assert_eq!(s.segment_count(0), 3);
        for k in 0..=3 {
            assert!(close(s.position(0, k as f32 / 3.0), pts[k + 1]), "k={k}");
        }
        // Tangent at an interior CV: (P[k+1] − P[k−1]) / 2 per unit segment parameter.
        let expect = (pts[3] - pts[1]) * 0.5 * 3.0;
        assert!(close(s.tangent(0, 1.0 / 3.0), expect));
        // Closed form mid-segment: C(½) = (−P0 + 9P1 + 9P2 − P3)/16.
        let mid = (-pts[0] + pts[1] * 9.0 + pts[2] * 9.0 - pts[3]) / 16.0;
        assert!(close(s.position(0, 1.0 / 6.0), mid));
    }

    #[test]
    fn closed_forms_at_zero_half_one() {
        let p = [Vec3::new(0.0, 0.0, 0.0), Vec3::new(2.0, 4.0, 0.0), Vec3::new(6.0, 4.0, 2.0), Vec3::new(8.0, 0.0, 2.0)];
        // Catmull-Rom, one segment: C(0) = P1, C(½) = (−P0 + 9P1 + 9P2 − P3)/16, C(1) = P2.
        let s = set1(Cubic, CatmullRom, Nonperiodic, p.to_vec());
        assert!(close(s.position(0, 0.0), p[1]));
        assert!(close(s.position(0, 0.5), Vec3::new(4.0, 4.5, 1.0)));
        assert!(close(s.position(0, 1.0), p[2]));
        // Pinned B-spline, 3 CVs: 2 segments; u = ½ starts segment 1 (P0 P1 P2 phantom):
        // (P0 + 4P1 + P2)/6.
        let s = set1(Cubic, Bspline, Pinned, p[..3].to_vec());
        assert!(close(s.position(0, 0.0), p[0]));
        assert!(close(s.position(0, 0.5), (p[0] + p[1] * 4.0 + p[2]) / 6.0));
        assert!(close(s.position(0, 1.0), p[2]));
        // Pinned Catmull-Rom, 3 CVs: passes through P1 at u = ½.
        let s = set1(Cubic, CatmullRom, Pinned, p[..3].to_vec());
        assert!(close(s.position(0, 0.5), p[1]));
        // Periodic B-spline, 4 CVs: u = ½ starts segment 2 (P2 P3 P0 P1): (P2 + 4P3 + P0)/6.
        let s = set1(Cubic, Bspline, Periodic, p.to_vec());
        assert!(close(s.position(0, 0.5), (p[2] + p[3] * 4.0 + p[0]) / 6.0));
        assert!(close(s.position(0, 0.0), (p[0] + p[1] * 4.0 + p[2]) / 6.0));
        assert!(close(s.position(0, 1.0), s.position(0, 0.0)));
        // Periodic Catmull-Rom, 4 CVs: u = ½ is P3 (segment 2 runs P3 → P0).
        let s = set1(Cubic, CatmullRom, Periodic, p.to_vec());
        assert!(close(s.position(0, 0.0), p[1]));
        assert!(close(s.position(0, 0.5), p[3]));
        assert!(close(s.position(0, 1.0), p[1]));
    }

    #[test]
    fn pinned_curves_start_and_end_at_end_cvs() {
        for basis in [Bspline, CatmullRom] {
            for n in [2, 3, 4, 7] {
                let pts = wiggle(n);
                let s = set1(Cubic, basis, Pinned, pts.clone());
                assert_eq!(s.segment_count(0), n - 1);
                assert!(close(s.position(0, 0.0), pts[0]), "{basis:?} n={n}");
                assert!(close(s.position(0, 1.0), pts[n - 1]), "{basis:?} n={n}");
            }
        }
        // Pinned Catmull-Rom also passes through every CV, at u = k/(n−1).
        let pts = wiggle(5);
        let s = set1(Cubic, CatmullRom, Pinned, pts.clone());
        for (k, &p) in pts.iter().enumerate() {
            assert!(close(s.position(0, k as f32 / 4.0), p));
        }
        // Pinned 2-CV B-spline: the phantoms make a straight, uniformly
        // parameterised line from P0 to P1.
        let pts = vec![Vec3::ZERO, Vec3::new(3.0, 0.0, 0.0)];
        let s = set1(Cubic, Bspline, Pinned, pts);
        assert!(close(s.position(0, 0.5), Vec3::new(1.5, 0.0, 0.0)));
    }

    #[test]
    fn periodic_curves_close() {
        let cases = [(Bspline, 5), (Bspline, 3), (CatmullRom, 4), (CatmullRom, 6), (Bezier, 6), (Bezier, 3)];
        for (basis, n) in cases {
            let pts = wiggle(n);
            let s = set1(Cubic, basis, Periodic, pts.clone());
            assert_eq!(s.segment_count(0), n / vstep(Cubic, basis));
            assert!(close(s.position(0, 0.0), s.position(0, 1.0)), "{basis:?} n={n}");
            // continuous across every segment joint
            let segs = s.segment_count(0) as f32;
            for k in 1..s.segment_count(0) {
                let u = k as f32 / segs;
                let jump = (s.position(0, u - 1e-4) - s.position(0, u + 1e-4)).length();
                assert!(jump < 1e-2, "{basis:?} n={n} joint {k}: {jump}");
            }
        }
        // Periodic Bézier passes through P0, P3 and back to P0.
        let pts = wiggle(6);
        let s = set1(Cubic, Bezier, Periodic, pts.clone());
        assert!(close(s.position(0, 0.5), pts[3]));
        assert!(close(s.position(0, 1.0), pts[0]));
        // Periodic B-spline with 4 CVs at u=0: (P3 + 4P0 + P1)/6 (the wrap feeds P3).
        let pts = vec![Vec3::ZERO, Vec3::new(6.0, 0.0, 0.0), Vec3::new(6.0, 6.0, 0.0), Vec3::new(0.0, 6.0, 0.0)];
        let s = set1(Cubic, Bspline, Periodic, pts.clone());
        // segment 0 uses P0 P1 P2 P3: S(0) = (P0 + 4 P1 + P2)/6
        assert!(close(s.position(0, 0.0), Vec3::new(5.0, 1.0, 0.0)));
        // segment 3 uses P3 P0 P1 P2: starts at (P3 + 4P0 + P1)/6 = (1, 1, 0)
        assert!(close(s.position(0, 0.75), Vec3::new(1.0, 1.0, 0.0)));
    }

    #[test]
    fn tangent_matches_finite_difference() {
        let combos = [
            (Linear, Bezier, Nonperiodic, 5),
            (Cubic, Bezier, Nonperiodic, 7),
            (Cubic, Bspline, Nonperiodic, 6),
            (Cubic, CatmullRom, Nonperiodic, 6),
            (Cubic, Bspline, Periodic, 5),
            (Cubic, CatmullRom, Pinned, 5),
            (Cubic, Bspline, Pinned, 5),
        ];
        for (t, b, w, n) in combos {
            let s = set1(t, b, w, wiggle(n));
            for u in [0.1f32, 0.37, 0.62, 0.9] {
                let h = 1e-3;
                let fd = (s.position(0, u + h) - s.position(0, u - h)) / (2.0 * h);
                let tan = s.tangent(0, u);
                assert!((fd - tan).length() < 2e-2 * (1.0 + tan.length()), "{t:?} {b:?} {w:?} u={u} {fd} {tan}");
            }
        }
    }

    // ---- primvars ----

    fn with_widths(mut h: HairCurves, values: Vec<f32>, interpolation: Interpolation) -> HairCurves {
        h.widths = Some(Primvar { values, interpolation });
        h
    }

    #[test]
    fn widths_constant_and_uniform() {
        let h = hair(Cubic, Bspline, Nonperiodic, vec![4, 5], wiggle(9));
        let (s, w) = validate(with_widths(h.clone(), vec![0.25], Interpolation::Constant)).unwrap();
        assert!(w.is_empty());
        assert_eq!(s.width(1, 0.3), Some(0.25));
        let (s, w) = validate(with_widths(h.clone(), vec![0.1, 0.2], Interpolation::Uniform)).unwrap();
        assert!(w.is_empty());
        assert_eq!(s.width(0, 0.9), Some(0.1));
        assert_eq!(s.width(1, 0.0), Some(0.2));
        assert_eq!(s.widths_interpolation(), Some(Interpolation::Uniform));
    }

    #[test]
    fn widths_vertex_follow_the_basis() {
        // Bézier vertex widths [1, 2, 3, 4]: w(½) = (1 + 6 + 9 + 4)/8 = 2.5.
        let h = hair(Cubic, Bezier, Nonperiodic, vec![4], wiggle(4));
        let (s, _) = validate(with_widths(h, vec![1.0, 2.0, 3.0, 4.0], Interpolation::Vertex)).unwrap();
        assert!((s.width(0, 0.0).unwrap() - 1.0).abs() < EPS);
        assert!((s.width(0, 0.5).unwrap() - 2.5).abs() < EPS);
        assert!((s.width(0, 1.0).unwrap() - 4.0).abs() < EPS);
        // B-spline vertex widths [0, 6, 0, 0] at u = 0: (0 + 24 + 0)/6 = 4.
        let h = hair(Cubic, Bspline, Nonperiodic, vec![4], wiggle(4));
        let (s, _) = validate(with_widths(h, vec![0.0, 6.0, 0.0, 0.0], Interpolation::Vertex)).unwrap();
        assert!((s.width(0, 0.0).unwrap() - 4.0).abs() < EPS);
        // Pinned B-spline: ends take the end values.
        let h = hair(Cubic, Bspline, Pinned, vec![3], wiggle(3));
        let (s, _) = validate(with_widths(h, vec![1.0, 2.0, 5.0], Interpolation::Vertex)).unwrap();
        assert!((s.width(0, 0.0).unwrap() - 1.0).abs() < EPS);
        assert!((s.width(0, 1.0).unwrap() - 5.0).abs() < EPS);
        // Catmull-Rom overshoot is clamped at 0.
        let h = hair(Cubic, CatmullRom, Nonperiodic, vec![4], wiggle(4));
        let (s, _) = validate(with_widths(h, vec![10.0, 0.0, 0.0, 0.0], Interpolation::Vertex)).unwrap();
        assert!((0..=10).all(|j| s.width(0, j as f32 / 10.0).unwrap() >= 0.0));
    }

    #[test]
    fn widths_varying_linear_between_segment_ends() {
        // Bézier 7 CVs: 2 segments, 3 varying values at u = 0, ½, 1.
        let h = hair(Cubic, Bezier, Nonperiodic, vec![7], wiggle(7));
        let (s, w) = validate(with_widths(h, vec![1.0, 3.0, 2.0], Interpolation::Varying)).unwrap();
        assert!(w.is_empty());
        assert!((s.width(0, 0.25).unwrap() - 2.0).abs() < EPS);
        assert!((s.width(0, 0.5).unwrap() - 3.0).abs() < EPS);
        assert!((s.width(0, 0.75).unwrap() - 2.5).abs() < EPS);
        // Periodic Bézier (doc size = segments): last segment goes back to the first value.
        let h = hair(Cubic, Bezier, Periodic, vec![6], wiggle(6));
        let (s, w) = validate(with_widths(h, vec![1.0, 3.0], Interpolation::Varying)).unwrap();
        assert!(w.is_empty());
        assert!((s.width(0, 0.75).unwrap() - 2.0).abs() < EPS);
        assert!((s.width(0, 1.0).unwrap() - 1.0).abs() < EPS);
        // Second curve's values are found past the first's (offsets per curve).
        let h = hair(Cubic, Bspline, Nonperiodic, vec![5, 4], wiggle(9));
        let (s, w) = validate(with_widths(h, vec![1.0, 2.0, 3.0, 7.0, 9.0], Interpolation::Varying)).unwrap();
        assert!(w.is_empty());
        assert!((s.width(1, 0.5).unwrap() - 8.0).abs() < EPS);
    }

    #[test]
    fn pinned_varying_accepts_both_conventions() {
        // issue2775: pinned bspline, 7 CVs; 7 (schema doc) and 5 (usd-core 26.11) are both fine.
        let widths = vec![0.1, 0.2, 0.5, 0.8, 0.5, 0.2, 0.1];
        let h = hair(Cubic, Bspline, Pinned, vec![7], wiggle(7));
        let (s, w) = validate(with_widths(h.clone(), widths, Interpolation::Varying)).unwrap();
        assert!(w.is_empty());
        // doc size: one value per segment end, segment 3 of 6 ends at u = ½
        assert!((s.width(0, 0.5).unwrap() - 0.8).abs() < EPS);
        let (s, w) = validate(with_widths(h.clone(), vec![0.1, 0.3, 0.9, 0.3, 0.1], Interpolation::Varying)).unwrap();
        assert!(w.is_empty());
        assert!((s.width(0, 0.5).unwrap() - 0.9).abs() < EPS);
        let (s, w) = validate(with_widths(h, vec![0.1; 6], Interpolation::Varying)).unwrap();
        assert_eq!(s.width(0, 0.5), None);
        assert_eq!(w.len(), 1);
        assert!(w[0].message.contains("7 (schema doc) or 5 (usd-core 26.11)"), "{}", w[0].message);
        // Linear periodic: doc n, 26.11 n + 1.
        let h = hair(Linear, Bezier, Periodic, vec![4], wiggle(4));
        for len in [4, 5] {
            let (_, w) = validate(with_widths(h.clone(), vec![0.1; len], Interpolation::Varying)).unwrap();
            assert!(w.is_empty(), "len {len}: {w:?}");
        }
    }

    #[test]
    fn wrong_primvars_are_ignored_with_a_warning() {
        // synthetic/invalidCurves.usda /World/widthsSizeMismatch: 3 vertex widths for 8 CVs.
        let h = hair(Cubic, Bspline, Nonperiodic, vec![4, 4], wiggle(8));
        let (s, w) = validate(with_widths(h.clone(), vec![0.1; 3], Interpolation::Vertex)).unwrap();
        assert_eq!(s.width(0, 0.5), None);
        assert_eq!(w.len(), 1);
        assert_eq!(w[0].attribute.as_deref(), Some("widths"));
        assert!(w[0].message.contains("ignored") && w[0].message.contains('8') && w[0].message.contains('3'));
        // A NaN width: ignored too.
        let (s, w) = validate(with_widths(h.clone(), vec![0.1, f32::NAN], Interpolation::Uniform)).unwrap();
        assert_eq!(s.width(1, 0.5), None);
        assert_eq!(w.len(), 1);
        // faceVarying is not a curve interpolation.
        let (_, w) = validate(with_widths(h.clone(), vec![0.1; 8], Interpolation::FaceVarying)).unwrap();
        assert_eq!(w.len(), 1);
        // Wrong-size colour.
        let mut hc = h.clone();
        hc.display_color = Some(Primvar { values: vec![Vec3::ONE; 3], interpolation: Interpolation::Uniform });
        let (s, w) = validate(hc).unwrap();
        assert_eq!(s.color(0, 0.0), None);
        assert_eq!(w[0].attribute.as_deref(), Some("primvars:displayColor"));
        // Curve ids of the wrong length, and duplicates: fall back to the index.
        let mut hi = h.clone();
        hi.curve_ids = Some(vec![7]);
        let (s, w) = validate(hi).unwrap();
        assert_eq!(w.len(), 1);
        assert_eq!((s.identity(0), s.identity(1)), (0, 1));
        let mut hi = h.clone();
        hi.curve_ids = Some(vec![5, 5]);
        let (s, w) = validate(hi).unwrap();
        assert_eq!(w.len(), 1);
        assert!(!s.has_authored_ids());
        let mut hi = h;
        hi.curve_ids = Some(vec![40, -3]);
        let (s, w) = validate(hi).unwrap();
        assert!(w.is_empty());
        assert_eq!(s.identity(1), -3i64 as u64);
        assert_eq!(s.curve_index(40), Some(0));
        assert_eq!(s.curve_index(1), None);
    }

    #[test]
    fn colors_vertex_on_a_linear_curve() {
        // testUsdImagingGLBasisCurvesWithColor/curveWithVertexColor.usda: linear, vertex colour.
        let mut h = hair(Linear, Bezier, Nonperiodic, vec![4], wiggle(4));
        h.display_color = Some(Primvar {
            values: vec![Vec3::X, Vec3::Y, Vec3::Z, Vec3::ONE],
            interpolation: Interpolation::Vertex,
        });
        let (s, w) = validate(h).unwrap();
        assert!(w.is_empty());
        assert!(close(s.color(0, 1.0 / 6.0).unwrap(), Vec3::new(0.5, 0.5, 0.0)));
        assert!(close(s.color(0, 1.0).unwrap(), Vec3::ONE));
    }

    #[test]
    fn empty_prim_is_fine() {
        let (s, w) = validate(hair(Cubic, Bezier, Nonperiodic, vec![], vec![])).unwrap();
        assert!(w.is_empty());
        assert_eq!((s.n_curves(), s.n_valid()), (0, 0));
    }
}
