//! Point-cloud filtering: drop the points inside the hair volume, thin the rest.
//!
//! Section 3 of the *Tangled* hair-GI poster. Every point q pushes every point p
//! within a radius R away from itself, with a strength that dies off smoothly
//! at R. The pushes are summed per point:
//!
//! ```text
//! V(p) = Σ_{q ≠ p, |p−q| < R}  w(|p−q| / R) · (p − q) / |p − q|,     W(p) = Σ w(|p−q| / R)
//! ```
//!
//! Inside the hair volume the pushes cancel (|V| ≪ W); on the visible surface,
//! or at an internal density change, they add up and V points away from the
//! hair mass. Points with |V| / W < `interior_threshold` are *interior* and are
//! dropped before GI. The survivors are then thinned: a point closer than
//! `thin_spacing · R` to an already kept point is merged into it, its area
//! moved to the survivor. The normalised field V / W of each survivor becomes
//! its normal ([`crate::normals`]).
//!
//! ## The falloff
//!
//! w(r) = r (1 − r²)² for r = |p − q| / R < 1, 0 beyond ([`falloff`]). It is
//! the slope of the Wyvills' "soft object" kernel K(r) = (1 − r²)³ (Wyvill,
//! McPheeters & Wyvill 1986; [`soft_object`]), the compact member of the blob
//! family Blinn (1982) started with exponentials. So V = −(R/6) ∇ Σ K: the
//! pushes add up to the outward gradient of a smooth density, and V points
//! along the normal of Blinn's blobby surface through p. Chosen over using
//! K itself as the push strength because:
//! - the push vector (p − q)/R · (1 − r²)² is smooth in p, also at q (K as a
//!   strength pushes with full force from an infinitesimal distance, in a
//!   direction that flips as p passes q). V is then a true low-pass filter of
//!   the points, which the `eval_spacing` interpolation relies on, and the
//!   nearest neighbours along a strand, which say nothing about the volume,
//!   weigh least (a first version with K as the strength, plain averaging
//!   for the interpolation and ~150 neighbours had interpolated normals off
//!   by 30°–70° on average on a clumped groom);
//! - it vanishes at R with zero slope (points entering or leaving the
//!   neighbourhood between frames change V continuously: no flicker);
//! - a coincident point pushes with w(0) = 0: no direction, no NaN;
//! - noise: in a uniform random cloud of N neighbours the rms |V| / W is
//!   ≈ 1.28 / √N, against 1.71 / √N with K as the strength.
//!
//! ## Strands and sheets are never interior
//!
//! |V| ≈ 0 also holds on a lone straight strand or a single layer of hair,
//! which are visible features, not insides. So a point is interior only if its
//! neighbourhood is also a *volume*: the smallest eigenvalue of the weighted
//! second moment of the neighbour directions, Σ w u uᵀ / Σ w (1/3 each for
//! neighbours all around, 0 for a line or a plane), must reach
//! `volume_threshold`. This is our addition to the poster's method.
//!
//! ## Area
//!
//! Thinned points hand their `area` to their survivor (total area kept, up to
//! f32 rounding of each survivor's sum, done in f64). The area of *interior*
//! points is dropped, not moved: the poster discards them, the kept layer
//! (about R/2 deep at a flat surface) already occludes nearly fully, and piling
//! a volume's area onto its surface points would make each surface disc many
//! times larger than the spacing between them, blurring exactly the detail the
//! filter keeps and over-darkening contact regions. [`FilterStats`] reports the
//! dropped area (`area_interior`).
//!
//! ## Speed-ups (poster: "we do not need to compute the vector on every single
//! point … consider a fraction of points at each distance")
//!
//! - `eval_spacing` (fraction of R, 0 = exact): V is computed only on a subset
//!   of points at least `eval_spacing · R` apart (greedy, `filter/grid.rs`), and
//!   interpolated for the others from the evaluated points within
//!   `1.5 · eval_spacing · R`, weighted by the (1 − r²)³ kernel (every point
//!   has an evaluated point closer than `eval_spacing · R`, so the weights never
//!   all vanish). Each evaluated point also sums the field's derivatives
//!   (∂V/∂p, ∂W/∂p, in closed form), and contributes its first-order Taylor
//!   estimate at the target, not its bare value: the error is then second
//!   order in the spacing (a plain weighted average of values was off by 6° at
//!   spacing R/4, against 1° for this; `docs/filter.md`). The second moment M
//!   is averaged plainly.
//! - `neighbour_fraction` (1 = exact): neighbours are grouped into
//!   [`N_SHELLS`] distance shells (equal steps in r²); in each shell a pair
//!   (p, q) is used when a seeded hash of the two row indices falls below the
//!   fraction, and the shell's sum is scaled by (neighbours in shell) / (used in
//!   shell), so the expected sum is unchanged and each shell's weight is kept.
//!   A shell where no pair was drawn is summed in full.
//!
//! ## Numerics
//!
//! Positions are recentred on the bounding-box centre and divided by the
//! box's largest half-extent, in f64, before anything else: a groom 1e5 units
//! from the origin, or scaled by 1e-4, is filtered like the same groom at the
//! origin at unit scale (exactly, for offsets that f32 represents exactly; see
//! the tests for the tolerances of a scale change). Each V is summed in f64,
//! relative to p (differences of f32 positions are exact in f64), so a symmetric
//! neighbourhood cancels to |V| / W < [`SYMMETRIC_TOLERANCE`].
//!
//! ## Determinism
//!
//! Parallel work is `par_iter().map().collect()` (or writes each owned by
//! one task); every sum is taken by one thread in the cell grid's order
//! (columns, cells, then ascending index) and, in the pair loop, in
//! four separate partial sums added in a fixed order; the greedy
//! evaluation subset and the thinning decide their survivors in row order
//! (a merged point then finds its survivor in parallel, the same one);
//! random choices come from a seeded hash of row indices. The output does
//! not depend on the number of threads, nor on whether the pair loop uses
//! AVX2 or AVX-512 (`filter/lanes_x86.rs`).
//!
//! ## Speed
//!
//! Each evaluated point sums ~1000 neighbours; the kernel's support is the
//! neighbourhood itself, so grouping far points into tree nodes (Barnes–Hut)
//! saves little: a node must be under ~R/8 for its moments to stand for its
//! points, and such a cell holds 2–3 hair points at the default R. The
//! speed comes instead from the evaluation subset, a cell grid whose ball
//! query is one contiguous run of points per column, a branch-free pair loop
//! in four lanes that skips groups of pairs all beyond R (in AVX registers
//! where the CPU has them), and greedy merges whose sequential part stops
//! at the first survivor in reach (`docs/filter.md`, "Speed" and "At
//! production size").

// `!(x > y)` comparisons are deliberate: they also reject NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

mod grid;
#[cfg(target_arch = "x86_64")]
mod lanes_x86;

use crate::spatial::distance_sq;
use crate::types::HairPoints;
use glam::{DVec3, Vec3};
use grid::CellGrid;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::fmt;
#[cfg(test)]
use std::collections::HashMap;
#[cfg(test)]
use std::hash::{BuildHasherDefault, Hasher};
use std::ops::Range;

/// Neighbour count the default radius aims at: the median distance to the
/// 1024th nearest neighbour. The poster averages "amongst thousands of
/// points"; with ~1000 the interior test's noise on |V| / W in a uniform random
/// cloud (≈ 1.28 / √N) is 0.04, far under the default `interior_threshold`,
/// and the field is smooth enough for the `eval_spacing` speed-up (with ~130
/// neighbours the field follows single strands and the speed-ups do not pay;
/// see `docs/filter.md`).
pub const DEFAULT_RADIUS_NEIGHBOURS: usize = 1024;

/// The default radius is at least this many median hair widths: features
/// thinner than a few strands are not features.
pub const DEFAULT_RADIUS_MIN_WIDTHS: f64 = 10.0;

/// Points sampled (evenly by row) to estimate the default radius.
const DEFAULT_RADIUS_SAMPLES: usize = 2048;

/// Of those, points whose distance is found first, to start the others'
/// searches from [`DEFAULT_RADIUS_REACH`] times their median.
const DEFAULT_RADIUS_PROBES: usize = 64;

/// See [`DEFAULT_RADIUS_PROBES`]: covers all but a few of the sample points
/// on the grooms of `docs/filter.md` (the rest search again from twice as far).
const DEFAULT_RADIUS_REACH: f64 = 1.25;

/// Pairs summed side by side in the field's inner loop (separate sums).
const LANES: usize = 4;

/// Instruction set of the field's inner loop.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Simd {
    /// The build's baseline (SSE2 on x86-64).
    Baseline,
    /// AVX2, detected at run time.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    Avx2,
    /// AVX2 with AVX-512F and AVX-512VL (the same 4-lane instructions, 32
    /// registers), detected at run time.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    Avx512,
}

fn simd_level() -> Simd {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512vl") {
            return Simd::Avx512;
        }
        return Simd::Avx2;
    }
    Simd::Baseline
}

/// A cloud is sparse when fewer than this fraction of the sampled
/// neighbourhoods are volumes at the default R: a lone strand, a few curves,
/// a sheet or a bundle thinner than R. Groups of strands far apart pass it
/// (5 to 40 hairs in as many directions have 14–44% volumes, the test scene
/// of 600 curves 32%); their coverage ([`SPARSE_COVERAGE`]) catches them.
pub const SPARSE_VOLUME_FRACTION: f64 = 0.1;

/// Coverage band of the sparse-cloud rule. The coverage
/// ([`FilterStats::coverage`]) is the median over the sampled points of the
/// hair `area` within the 1024-neighbour radius R₁₀₂₄ divided by π R₁₀₂₄²:
/// up to a constant, the hair's optical depth at the scale of R (the bake's
/// `area` stands for the unbaked curves too, so it hardly depends on
/// `curve_fraction` or on the point spacing). At or above the upper bound the
/// cloud is a hair volume and the filter is the poster's; at or below the
/// lower bound its strands are isolated at the scale of R (sparse: nothing
/// interior, thinning at half the bake's spacing); in between, the interior
/// threshold and the thinning distance move continuously from one to the
/// other, so that a groom near the band does not flip between frames.
/// Measured (`docs/filter.md`, "Small inputs and sparse clouds"): 0.12–0.57
/// for the example grooms and the 600-curve test scene at every curve
/// fraction and point spacing tried, at most 0.053 for grooms of 30 to 300
/// curves and for a 5,000-curve fur ball.
pub const SPARSE_COVERAGE: (f64, f64) = (0.06, 0.1);

/// A sparse cloud is thinned at this fraction of the bake's spacing: only
/// points closer than half the spacing merge (see [`FilterParams::radius`]).
pub const SPARSE_THIN_FRACTION: f64 = 0.5;

/// Cells per R of the field's grid: the ball query then scans about twice
/// the ball's volume in (2R·3 + 1)² columns.
const FIELD_CELLS_PER_RADIUS: f64 = 3.0;

/// Distance shells of the `neighbour_fraction` speed-up (equal steps in r²).
pub const N_SHELLS: usize = 8;

/// |V| / W of a point whose neighbourhood is point-symmetric: at most this
/// (f64 sums of exact differences, rounded once to f32).
pub const SYMMETRIC_TOLERANCE: f64 = 1e-6;

/// Queries reach at most this far in normalised units (the cloud fits in
/// [−1, 1]³, diagonal 2√3 ≈ 3.46): a larger R finds every point anyway.
const QUERY_RADIUS_CAP: f64 = 4.0;

/// Interpolation reach of the `eval_spacing` speed-up, in eval spacings.
const INTERPOLATION_REACH: f64 = 1.5;

/// Mean neighbour count below which the stats carry a noise warning.
const FEW_NEIGHBOURS: f64 = 20.0;

/// Parameters of [`filter`]. All optional in JSON (`#[serde(default)]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FilterParams {
    /// Radius R of each point's field, scene units: the smallest hair feature
    /// to keep (poster, figure 3: smaller R keeps more detail). `None`
    /// (default): the larger of the median distance to the 1024th nearest
    /// neighbour ([`DEFAULT_RADIUS_NEIGHBOURS`]) and 10 median hair widths
    /// ([`DEFAULT_RADIUS_MIN_WIDTHS`]); 1 scene unit for a cloud of one point
    /// without width. On the synthetic groom of `docs/filter.md` (4000 hairs
    /// of 250 points on a head of radius 10, clumps of radius 1) this gives
    /// R ≈ 0.8 (~1300 neighbours), just under a clump's radius; set R smaller
    /// to keep finer detail.
    ///
    /// With the default R, a *sparse* cloud keeps its points: when the hair
    /// is optically thin at R (its [`FilterStats::coverage`] at most the lower
    /// bound of [`SPARSE_COVERAGE`]: a few curves, a groom of strands far
    /// apart) or nearly all the sampled neighbourhoods fail the volume test
    /// (`volume_threshold`; under [`SPARSE_VOLUME_FRACTION`] pass: a lone
    /// strand, a sheet), no point is interior (the strands hide nothing) and
    /// thinning merges only points closer than [`SPARSE_THIN_FRACTION`] (0.5)
    /// × the bake's spacing, the median `length` (the bake's piece length),
    /// else the median nearest-neighbour distance (when that is less than
    /// `thin_spacing` · R; [`FilterStats::sparse_thin_cap`]). R itself, and so
    /// the field and the normals, stay as for a volume. Within the coverage
    /// band the interior threshold falls linearly and the thinning distance
    /// geometrically by [`FilterStats::sparse_weight`]. (Before, a cloud of at
    /// most 1024 points got the median distance to its farthest point as R
    /// and a lone strand thinned to 14 of its 475 points.) None of this when
    /// R is set.
    /// Must be finite and > 0. A radius larger than the cloud is allowed but
    /// makes every point a neighbour of every other: cost grows as n², and
    /// the stats carry a warning; `thin_spacing` and `eval_spacing` are then
    /// fractions of the cloud's largest extent instead of R.
    pub radius: Option<f32>,
    /// |V| / W below which a point is interior (dimensionless, in [0, 1];
    /// default 0.3). At a flat surface of a uniform volume |V| / W ≈ 0.5,
    /// falling to 0 about R deep; random noise deep inside is ≈ 1.28 / √N
    /// for N neighbours (0.04 for 1000, 0.11 for 128). 0 keeps every point.
    pub interior_threshold: f32,
    /// Smallest eigenvalue of the neighbour directions' second moment (in
    /// [0, 1/3]; default 0.1) that a neighbourhood needs to count as a volume.
    /// Below it (a strand, a sheet, a slab thinner than about R/2) no point is
    /// interior. 0: the poster's plain |V| test.
    pub volume_threshold: f32,
    /// Kept points closer than `thin_spacing · R` to an already kept point
    /// (row order) are merged into it, area moved (fraction of R, ≥ 0;
    /// default 0.1; 0: no thinning).
    pub thin_spacing: f32,
    /// Evaluate V only on points at least `eval_spacing · R` apart and
    /// interpolate the rest (fraction of R, in [0, 1]; 0 = exact; default 0.25,
    /// chosen from the sweep in `docs/filter.md`).
    pub eval_spacing: f32,
    /// Fraction of the neighbours summed per distance shell, reweighted
    /// (in (0, 1]; 1 = exact; default 1: on the sweep in `docs/filter.md` it
    /// cost accuracy without saving time, as the neighbour search, which finds
    /// every neighbour anyway, dominates).
    pub neighbour_fraction: f32,
    /// Seed of the neighbour-sampling hash. Keep it fixed across frames.
    pub seed: u64,
}

impl Default for FilterParams {
    fn default() -> Self {
        Self {
            radius: None,
            interior_threshold: 0.3,
            volume_threshold: 0.1,
            thin_spacing: 0.1,
            eval_spacing: 0.25,
            neighbour_fraction: 1.0,
            seed: 0,
        }
    }
}

impl FilterParams {
    /// The parameters with both speed-ups off.
    pub fn exact(&self) -> Self {
        Self {
            eval_spacing: 0.0,
            neighbour_fraction: 1.0,
            ..self.clone()
        }
    }
}

/// What [`filter`] returns.
#[derive(Clone, Debug, PartialEq)]
pub struct FilterOutput {
    /// The kept rows, in input order, every column kept; `area` includes the
    /// area of the points thinned into each row, `own_area` does not.
    pub points: HairPoints,
    /// Normalised field V / W per kept row (dimensionless, length in [0, 1];
    /// zero for a point without neighbours). Its direction is the normal.
    pub field: Vec<Vec3>,
    /// The rows dropped as interior or thinned, in input order, each with its
    /// own area: not receivers (the poster drops them before the GI), but
    /// their hair still occludes, where it is (the scalp under the hair,
    /// inner density changes, a receiver's near neighbours).
    pub occluders: HairPoints,
    pub stats: FilterStats,
}

/// Counts and areas of one [`filter`] run (areas summed in f64).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct FilterStats {
    /// R used, scene units.
    pub radius: f32,
    /// R was derived from the cloud (`FilterParams::radius` was `None`).
    pub radius_is_default: bool,
    /// Kept points closer than this to an already kept point were merged,
    /// scene units: `thin_spacing` · R, or less for a sparse cloud.
    pub thin_distance: f32,
    /// The thinning distance was lowered towards half the bake's spacing
    /// because the cloud is sparse (see [`FilterParams::radius`]).
    pub sparse_thin_cap: bool,
    /// How sparse the cloud was found, t in [0, 1]: 0 for a hair volume (or
    /// a radius set by the user), 1 for a sparse cloud, in between within the
    /// [`SPARSE_COVERAGE`] band. The interior threshold is
    /// `interior_threshold` · (1 − t), the thinning distance
    /// (`thin_spacing` · R)^(1 − t) · (half the bake's spacing)^t.
    pub sparse_weight: f64,
    /// Median over the sampled points of the hair area within the
    /// 1024-neighbour radius R₁₀₂₄ divided by π R₁₀₂₄², dimensionless: the
    /// sparse-cloud rule's measure ([`SPARSE_COVERAGE`]). `None` with a radius
    /// set by the user or a cloud of one point.
    pub coverage: Option<f64>,
    pub n_in: usize,
    /// Rows dropped because their position was NaN or infinite.
    pub n_non_finite: usize,
    /// Rows dropped as inside the hair volume.
    pub n_interior: usize,
    /// Rows merged into a nearby kept row.
    pub n_thinned: usize,
    pub n_out: usize,
    /// Points where V was computed (the rest were interpolated).
    pub n_evaluated: usize,
    /// Mean neighbour count (within R, self excluded) over the evaluated points.
    pub mean_neighbours: f64,
    pub area_in: f64,
    pub area_non_finite: f64,
    pub area_interior: f64,
    /// = area_in − area_non_finite − area_interior, up to f32 rounding.
    pub area_out: f64,
    /// Cost or quality warnings (huge radius, few neighbours).
    pub warnings: Vec<String>,
}

#[derive(Clone, Debug, PartialEq)]
pub enum FilterError {
    /// `radius` was zero, negative, NaN or infinite.
    InvalidRadius(f32),
    /// Another parameter out of its range.
    InvalidParam {
        name: &'static str,
        value: f32,
        expected: &'static str,
    },
    /// A column's length differs from the number of points.
    ColumnLength {
        column: &'static str,
        found: usize,
        expected: usize,
    },
    /// An `area` that is negative or not finite.
    InvalidArea { row: usize, value: f32 },
}

impl fmt::Display for FilterError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::InvalidRadius(r) => write!(
                f,
                "invalid filter radius {r}: it must be a finite number of scene units > 0 \
                 (or unset, for the default derived from the cloud)"
            ),
            Self::InvalidParam { name, value, expected } => {
                write!(f, "invalid filter parameter {name} = {value}: expected {expected}")
            }
            Self::ColumnLength { column, found, expected } => write!(
                f,
                "hair point column `{column}` has {found} values, expected {expected} (one per point)"
            ),
            Self::InvalidArea { row, value } => {
                write!(f, "hair point {row} has area {value}: expected a finite value >= 0")
            }
        }
    }
}

impl std::error::Error for FilterError {}

/// The push strength w(r) = r (1 − r²)² for r < 1, else 0, of a squared
/// relative distance `r_sq` = r² = |p − q|² / R²: the slope of the soft-object
/// kernel [`soft_object`] (up to the constant 6 / R).
#[inline]
pub fn falloff(r_sq: f64) -> f64 {
    if r_sq < 1.0 {
        let t = 1.0 - r_sq;
        r_sq.sqrt() * t * t
    } else {
        0.0
    }
}

/// The Wyvills' soft-object kernel K(r) = (1 − r²)³ for r < 1, else 0, of a
/// squared relative distance `r_sq` = r². Also the interpolation kernel of the
/// `eval_spacing` speed-up.
#[inline]
pub fn soft_object(r_sq: f64) -> f64 {
    if r_sq < 1.0 {
        let t = 1.0 - r_sq;
        t * t * t
    } else {
        0.0
    }
}

/// Drops interior points, thins the rest, and returns each kept point's field.
///
/// See the [module documentation](self) for the method. Rows with a
/// non-finite position are dropped (and counted). The output does not depend
/// on the rayon thread count.
///
/// # Errors
/// [`FilterError`] for an invalid parameter, a column whose length is not the
/// point count (empty optional columns are fine), or a negative or non-finite
/// area.
///
/// ```
/// use glam::Vec3;
/// use hairgi::filter::{filter, FilterParams};
/// use hairgi::types::HairPoints;
/// // A lone strand of 50 points: a line, not a volume, so nothing is interior.
/// let n = 50;
/// let points = HairPoints {
///     p: (0..n).map(|i| Vec3::new(i as f32 * 0.1, 0.0, 0.0)).collect(),
///     width: vec![0.01; n],
///     area: vec![0.001; n],
///     ..Default::default()
/// };
/// let params = FilterParams { radius: Some(1.0), thin_spacing: 0.0, ..Default::default() };
/// let out = filter(points, &params).unwrap();
/// assert_eq!(out.stats.n_out, 50);
/// assert!(out.field[0].x < -0.9); // the first point is pushed outwards along the strand
/// ```
pub fn filter(mut points: HairPoints, params: &FilterParams) -> Result<FilterOutput, FilterError> {
    validate(&points, params)?;
    let n_in = points.len();
    let mut stats = FilterStats {
        n_in,
        ..Default::default()
    };
    stats.area_in = points
        .area
        .iter()
        .map(|&a| a as f64)
        .fold(0.0, |t, a| t + a);

    // Compact, normalised positions of the finite rows.
    let rows: Vec<u32> = (0..n_in as u32)
        .filter(|&i| points.p[i as usize].is_finite())
        .collect();
    stats.n_non_finite = n_in - rows.len();
    let finite: Vec<bool> = points.p.iter().map(|p| p.is_finite()).collect();
    stats.area_non_finite = points
        .area
        .iter()
        .zip(&finite)
        .filter(|(_, &f)| !f)
        .map(|(&a, _)| a as f64)
        .fold(0.0, |t, a| t + a);
    let frame = NormalisedFrame::of(rows.iter().map(|&i| points.p[i as usize]));
    let xs: Vec<Vec3> = rows
        .iter()
        .map(|&i| frame.to_unit(points.p[i as usize]))
        .collect();
    // Thinning distance for a sparse cloud, scene units.
    let mut sparse_thin = None;
    let radius = match params.radius {
        Some(r) => r as f64,
        None => {
            stats.radius_is_default = true;
            let d = default_radius(&points, &rows, &xs, frame.scale, params);
            stats.sparse_weight = d.sparse_weight;
            stats.coverage = d.coverage;
            sparse_thin = d.thin_distance;
            d.radius
        }
    };
    stats.radius = radius as f32;
    let rn = radius / frame.scale; // R in normalised units
    let diagonal = frame.diagonal();
    if radius > diagonal && xs.len() > 1 {
        stats.warnings.push(format!(
            "filter radius {radius} exceeds the cloud's bounding-box diagonal {diagonal}: every point \
             is a neighbour of every other, cost grows as n² ({} points)",
            xs.len()
        ));
    }

    // Spacings are fractions of R, but of at most the cloud's largest extent
    // (2 in normalised units): with a huge R the field still varies across
    // the cloud, and one evaluated point would otherwise stand for all.
    let spacing_unit = rn.min(2.0);
    let mut thin_distance = params.thin_spacing as f64 * spacing_unit;
    if let Some(d) = sparse_thin.map(|d| d / frame.scale).filter(|&d| d < thin_distance) {
        thin_distance = d;
        stats.sparse_thin_cap = true;
    }
    stats.thin_distance = (thin_distance * frame.scale) as f32;
    let eval_spacing = params.eval_spacing as f64 * spacing_unit;
    let use_subset = params.eval_spacing > 0.0 && xs.len() > 1;
    // Every point has its survivor closer than the spacing, so within
    // the 27 cells of side `reach` around it.
    let reach = INTERPOLATION_REACH * eval_spacing;

    let all: Vec<u32> = (0..xs.len() as u32).collect();
    let query_radius = rn.min(QUERY_RADIUS_CAP) * (1.0 + 1e-5);
    let field_grid = || CellGrid::new(&xs, &all, query_radius / FIELD_CELLS_PER_RADIUS);
    // The evaluation subset (a sequential merge) is chosen while the grids
    // of the field and of the interpolation's targets are built beside it.
    let (evaluated, (grid, targets)) = if use_subset {
        rayon::join(
            || evaluation_subset(&xs, &all, eval_spacing),
            || rayon::join(field_grid, || Some(CellGrid::new(&xs, &all, reach))),
        )
    } else {
        (Vec::new(), (field_grid(), None))
    };
    let mut ctx = FieldContext {
        xs: &xs,
        rows: &rows,
        grid: &grid,
        inv_rn: 1.0 / rn,
        inv_rn_sq: 1.0 / (rn * rn),
        gradients: false,
        query_radius,
        fraction: params.neighbour_fraction as f64,
        seed: params.seed,
    };
    // A sparse cloud hides nothing (see `FilterParams::radius`).
    let interior_threshold = params.interior_threshold as f64 * (1.0 - stats.sparse_weight);
    let volume_threshold = params.volume_threshold as f64;
    let decide = |s: &Sample| {
        (
            s.is_interior(interior_threshold, volume_threshold),
            s.normalised_field(),
        )
    };

    // The field: exact on the evaluated subset, interpolated elsewhere.
    // Per compact point: (interior, V / W).
    let decided: Vec<(bool, Vec3)> = if let Some(targets) = targets {
        ctx.gradients = true;
        let ctx = &ctx;
        let evaluated_samples: Vec<Sample> = evaluated
            .par_iter()
            .map_init(Vec::new, |buf, &c| ctx.field_at(c, buf))
            .collect();
        stats.n_evaluated = evaluated.len();
        stats.mean_neighbours = mean_neighbours(&evaluated_samples);
        let mut slot = vec![u32::MAX; xs.len()];
        for (k, &c) in evaluated.iter().enumerate() {
            slot[c as usize] = k as u32;
        }
        let inv_reach_sq = 1.0 / (reach * reach);
        let sources = CellGrid::new(&xs, &evaluated, reach);
        // Per item of `targets`, in parallel; each thread keeps the evaluated
        // points around the cell of its last item (items come cell by cell).
        let by_item: Vec<(bool, Vec3)> = (0..targets.items.len())
            .into_par_iter()
            .map_init(
                || (0usize, Vec::<(DVec3, u32)>::new()),
                |(cell, near), item| {
                    let c = targets.items[item];
                    let k = slot[c as usize];
                    if k != u32::MAX {
                        return decide(&evaluated_samples[k as usize]);
                    }
                    if near.is_empty() || !targets.cell_items(*cell).contains(&item) {
                        let item_cell = targets.cell_of_item(item);
                        *cell = item_cell;
                        near.clear();
                        sources.for_each_neighbour_cell(targets.cell_coords_of(item_cell), 1, |n| {
                            for k in sources.cell_items(n) {
                                near.push((sources.pos[k].as_dvec3(), slot[sources.items[k] as usize]));
                            }
                        });
                    }
                    let x = targets.pos[item].as_dvec3();
                    let mut sum = Sample::default();
                    let mut total = 0.0;
                    for &(p, k) in near.iter() {
                        let dx = x - p;
                        let kernel = soft_object(dx.length_squared() * inv_reach_sq);
                        if kernel > 0.0 {
                            sum.add_extrapolated(&evaluated_samples[k as usize], dx, kernel);
                            total += kernel;
                        }
                    }
                    if total > 0.0 {
                        sum.scale(1.0 / total);
                        sum.w = sum.w.max(0.0);
                        decide(&sum)
                    } else {
                        // Cannot happen for a greedy cover (an evaluated point is
                        // always closer than the spacing); evaluate to be safe.
                        let mut inner = Vec::new();
                        decide(&ctx.field_at(c, &mut inner))
                    }
                },
            )
            .collect();
        let mut decided = vec![(false, Vec3::ZERO); xs.len()];
        for (&c, d) in targets.items.iter().zip(by_item) {
            decided[c as usize] = d;
        }
        decided
    } else {
        let samples: Vec<Sample> = (0..xs.len() as u32)
            .into_par_iter()
            .map_init(Vec::new, |buf, c| ctx.field_at(c, buf))
            .collect();
        stats.n_evaluated = samples.len();
        stats.mean_neighbours = mean_neighbours(&samples);
        samples.par_iter().map(decide).collect()
    };
    drop(grid);
    if stats.n_evaluated > 0 && stats.mean_neighbours < FEW_NEIGHBOURS {
        stats.warnings.push(format!(
            "only {:.1} neighbours per point within the filter radius {radius}: the interior test \
             is noisy; a larger radius averages more points",
            stats.mean_neighbours
        ));
    }

    // Interior points.
    stats.n_interior = decided.iter().filter(|d| d.0).count();
    stats.area_interior = decided
        .iter()
        .zip(&rows)
        .filter(|(d, _)| d.0)
        .map(|(_, &r)| points.area[r as usize] as f64)
        .fold(0.0, |t, a| t + a);

    // Thinning of the surface points, area moved to the survivors.
    let surface: Vec<u32> = (0..xs.len() as u32)
        .filter(|&c| !decided[c as usize].0)
        .collect();
    let survivor = if params.thin_spacing > 0.0 {
        let mut survivor = all;
        let merged = greedy_merge(&xs, &surface, thin_distance);
        for (&c, &m) in surface.iter().zip(&merged) {
            survivor[c as usize] = m;
        }
        survivor
    } else {
        all
    };
    let mut area_sum = vec![0.0f64; xs.len()];
    for &c in &surface {
        area_sum[survivor[c as usize] as usize] += points.area[rows[c as usize] as usize] as f64;
    }
    let mut dropped = vec![false; n_in];
    for (c, d) in decided.iter().enumerate() {
        dropped[rows[c] as usize] = d.0;
    }
    let mut keep = vec![false; n_in];
    let mut field = Vec::new();
    points.own_area = points.area.clone();
    for &c in &surface {
        let row = rows[c as usize] as usize;
        if survivor[c as usize] == c {
            keep[row] = true;
            points.area[row] = area_sum[c as usize] as f32;
            field.push(decided[c as usize].1);
        } else {
            dropped[row] = true;
        }
    }
    // `points.area` was overwritten for survivors only; dropped rows keep theirs.
    let (mut occluders, kept) = rayon::join(|| points.select_rows(&dropped), || points.select_rows(&keep));
    occluders.normal.clear();
    occluders.own_area.clear();
    stats.n_out = field.len();
    stats.n_thinned = surface.len() - stats.n_out;
    points = kept;
    stats.area_out = points
        .area
        .iter()
        .map(|&a| a as f64)
        .fold(0.0, |t, a| t + a);
    Ok(FilterOutput {
        points,
        field,
        occluders,
        stats,
    })
}

impl FilterParams {
    /// Checks every parameter against its documented range.
    ///
    /// # Errors
    /// [`FilterError::InvalidRadius`] or [`FilterError::InvalidParam`], naming the parameter.
    pub fn validate(&self) -> Result<(), FilterError> {
        if let Some(r) = self.radius {
            if !(r.is_finite() && r > 0.0) {
                return Err(FilterError::InvalidRadius(r));
            }
        }
        let unit = |t: f32| (0.0..=1.0).contains(&t);
        let ranges: [(&'static str, f32, bool, &'static str); 5] = [
            ("interior_threshold", self.interior_threshold, unit(self.interior_threshold), "a value in [0, 1]"),
            (
                "volume_threshold",
                self.volume_threshold,
                unit(self.volume_threshold),
                "a value in [0, 1] (above 1/3 no neighbourhood is a volume)",
            ),
            ("thin_spacing", self.thin_spacing, self.thin_spacing.is_finite() && self.thin_spacing >= 0.0, "a finite fraction of R >= 0"),
            (
                "eval_spacing",
                self.eval_spacing,
                unit(self.eval_spacing),
                "a fraction of R in [0, 1] (0 = exact; beyond R the interpolation has nothing to follow)",
            ),
            (
                "neighbour_fraction",
                self.neighbour_fraction,
                self.neighbour_fraction > 0.0 && self.neighbour_fraction <= 1.0,
                "a fraction in (0, 1] (1 = exact)",
            ),
        ];
        match ranges.into_iter().find(|&(_, _, ok, _)| !ok) {
            Some((name, value, _, expected)) => Err(FilterError::InvalidParam { name, value, expected }),
            None => Ok(()),
        }
    }
}

fn validate(points: &HairPoints, params: &FilterParams) -> Result<(), FilterError> {
    params.validate()?;
    let n = points.len();
    let columns: [(&'static str, usize, bool); 8] = [
        ("width", points.width.len(), true),
        ("area", points.area.len(), false),
        ("color", points.color.len(), true),
        ("prim", points.prim.len(), true),
        ("curve", points.curve.len(), true),
        ("u", points.u.len(), true),
        ("normal", points.normal.len(), true),
        ("fade", points.fade.len(), true),
    ];
    for (column, found, may_be_empty) in columns {
        if found != n && !(may_be_empty && found == 0) {
            return Err(FilterError::ColumnLength {
                column,
                found,
                expected: n,
            });
        }
    }
    if let Some((row, &value)) = points
        .area
        .iter()
        .enumerate()
        .find(|(_, a)| !(a.is_finite() && **a >= 0.0))
    {
        return Err(FilterError::InvalidArea { row, value });
    }
    Ok(())
}

/// Local positions recentred on the bounding-box centre and divided by the
/// largest half-extent (f64), so the cloud fits in [−1, 1]³.
struct NormalisedFrame {
    centre: DVec3,
    /// Largest half-extent, scene units (1 for a cloud of coincident points).
    scale: f64,
    half_extent: DVec3,
}

impl NormalisedFrame {
    fn of(points: impl Iterator<Item = Vec3>) -> Self {
        let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
        for p in points {
            lo = lo.min(p.as_dvec3());
            hi = hi.max(p.as_dvec3());
        }
        if !(lo.x <= hi.x) {
            return Self {
                centre: DVec3::ZERO,
                scale: 1.0,
                half_extent: DVec3::ZERO,
            };
        }
        let centre = (lo + hi) * 0.5;
        let half_extent = (hi - lo) * 0.5;
        let scale = half_extent.max_element();
        let scale = if scale > 0.0 { scale } else { 1.0 };
        Self {
            centre,
            scale,
            half_extent,
        }
    }

    fn to_unit(&self, p: Vec3) -> Vec3 {
        ((p.as_dvec3() - self.centre) / self.scale).as_vec3()
    }

    /// Bounding-box diagonal, scene units.
    fn diagonal(&self) -> f64 {
        2.0 * self.half_extent.length()
    }
}

/// The default R and what the sparse-cloud rule made of it.
struct DefaultRadius {
    /// Scene units.
    radius: f64,
    /// [`FilterStats::sparse_weight`].
    sparse_weight: f64,
    /// [`FilterStats::coverage`].
    coverage: Option<f64>,
    /// The sparse-cloud thinning distance (scene units), if the cloud is at
    /// all sparse and `thin_spacing` > 0.
    thin_distance: Option<f64>,
}

/// R from the cloud: see [`FilterParams::radius`].
fn default_radius(
    points: &HairPoints,
    rows: &[u32],
    xs: &[Vec3],
    scale: f64,
    params: &FilterParams,
) -> DefaultRadius {
    let stride = xs.len().div_ceil(DEFAULT_RADIUS_SAMPLES).max(1);
    let k = DEFAULT_RADIUS_NEIGHBOURS.min(xs.len().saturating_sub(1));
    let sample: Vec<u32> = (0..xs.len() as u32).step_by(stride).collect();
    let mut sparse_weight = 0.0;
    let mut coverage = None;
    let spacing = if k > 0 {
        let (mut d, grid) = kth_neighbour_distances(xs, &sample, k);
        let rn = median(&mut d);
        if rn > 0.0 {
            let area = |c: u32| points.area[rows[c as usize] as usize];
            let c = median_coverage(xs, &sample, &grid, rn, rn * scale, area);
            coverage = Some(c);
            sparse_weight = coverage_weight(c);
            if sparse_weight < 1.0 && is_sparse(xs, &sample, &grid, rn, params.volume_threshold as f64) {
                sparse_weight = 1.0;
            }
        }
        rn * scale
    } else {
        0.0
    };
    let median_of = |column: &[f32]| {
        let mut v: Vec<f64> = rows
            .iter()
            .step_by(stride)
            .filter_map(|&r| column.get(r as usize))
            .filter(|w| w.is_finite() && **w > 0.0)
            .map(|&w| w as f64)
            .collect();
        (!v.is_empty()).then(|| median(&mut v))
    };
    let width_floor = median_of(&points.width).map_or(0.0, |w| DEFAULT_RADIUS_MIN_WIDTHS * w);
    let r = spacing.max(width_floor);
    let r = if r > 0.0 && r.is_finite() { r } else { 1.0 };
    let mut thin_distance = None;
    if sparse_weight > 0.0 && params.thin_spacing > 0.0 {
        // The bake's spacing: the pieces' arc length, else the distance to
        // the nearest other point.
        let bake_spacing = median_of(&points.length).unwrap_or_else(|| {
            let grid = CellGrid::new(xs, &(0..xs.len() as u32).collect::<Vec<_>>(), 2.0 / 64.0);
            let mut buf = Vec::new();
            let mut d: Vec<f64> = sample
                .iter()
                .map(|&c| kth_distance(&grid, xs[c as usize], 1, 1e-3, &mut buf))
                .collect();
            median(&mut d) * scale
        });
        let sparse = SPARSE_THIN_FRACTION * bake_spacing;
        let volume = params.thin_spacing as f64 * r;
        if sparse > 0.0 && sparse < volume {
            // Geometric: the weight moves the distance by equal factors.
            thin_distance = Some(if sparse_weight >= 1.0 { sparse } else { volume * (sparse / volume).powf(sparse_weight) });
        }
    }
    DefaultRadius { radius: r, sparse_weight, coverage, thin_distance }
}

/// The sparse weight of a coverage: 1 at or below the lower bound of
/// [`SPARSE_COVERAGE`], 0 at or above the upper one, linear in log coverage
/// between them.
fn coverage_weight(coverage: f64) -> f64 {
    let (lo, hi) = SPARSE_COVERAGE;
    if !(coverage > lo) {
        1.0
    } else if coverage >= hi {
        0.0
    } else {
        (hi / coverage).ln() / (hi / lo).ln()
    }
}

/// Median over `sample` of the area (scene units², `area` of a compact
/// index) of the points within `rn` (normalised units; the point itself
/// included) divided by π `r`² (`r` = `rn` in scene units). Each point's sum
/// is taken in the grid's order, in f64.
fn median_coverage(
    xs: &[Vec3],
    sample: &[u32],
    grid: &CellGrid,
    rn: f64,
    r: f64,
    area: impl Fn(u32) -> f32 + Sync,
) -> f64 {
    let ball_sq = rn * rn;
    let disc = std::f64::consts::PI * r * r;
    let mut c: Vec<f64> = sample
        .par_iter()
        .map(|&c| {
            let x = xs[c as usize];
            let mut sum = 0.0f64;
            grid.ball_runs(x.as_dvec3(), rn.min(QUERY_RADIUS_CAP) * (1.0 + 1e-5), |run| {
                for (&q, &i) in grid.pos[run.clone()].iter().zip(&grid.items[run]) {
                    if (distance_sq(q, x) as f64) <= ball_sq {
                        sum += area(i) as f64;
                    }
                }
            });
            sum / disc
        })
        .collect();
    median(&mut c)
}

/// A cloud is sparse when nearly all sample points' neighbourhoods within
/// `rn` (normalised units) fail the volume test of the interior decision:
/// lines or sheets (a lone strand, a few curves), under
/// [`SPARSE_VOLUME_FRACTION`] of them volumes.
fn is_sparse(xs: &[Vec3], sample: &[u32], grid: &CellGrid, rn: f64, volume_threshold: f64) -> bool {
    let ctx = FieldContext {
        xs,
        rows: &[],
        grid,
        inv_rn: 1.0 / rn,
        inv_rn_sq: 1.0 / (rn * rn),
        gradients: false,
        query_radius: rn.min(QUERY_RADIUS_CAP) * (1.0 + 1e-5),
        fraction: 1.0,
        seed: 0,
    };
    let simd = simd_level();
    let n_volume = sample
        .par_iter()
        .map_init(Vec::new, |runs, &c| {
            let s = ctx.all_pushes(xs[c as usize].as_dvec3(), simd, runs);
            (smallest_direction_eigenvalue(&s.m) >= volume_threshold) as usize
        })
        .sum::<usize>();
    (n_volume as f64) < SPARSE_VOLUME_FRACTION * sample.len() as f64
}

/// Distance (normalised units) from each point of `sample` to its `k`-th
/// nearest other point: the (k + 1)-th smallest f32 squared distance, the
/// point itself included (the value a kd-tree's k-nearest query gives).
///
/// By grid ball queries ([`kth_distance`]): first for at most
/// [`DEFAULT_RADIUS_PROBES`] of the samples, from the radius holding k + 1
/// points if they filled the bounding box evenly, on a coarse grid; then for
/// all, from [`DEFAULT_RADIUS_REACH`] times the probes' median, on a grid of
/// a third of that side. Each answer is exact whatever the starting radius.
fn kth_neighbour_distances(xs: &[Vec3], sample: &[u32], k: usize) -> (Vec<f64>, CellGrid) {
    let all: Vec<u32> = (0..xs.len() as u32).collect();
    let even = (3.0 * (k + 1) as f64 * 8.0 / (4.0 * std::f64::consts::PI * xs.len() as f64)).cbrt();
    let coarse = CellGrid::new(xs, &all, even / 2.0);
    let probes: Vec<u32> = sample
        .iter()
        .copied()
        .step_by(sample.len().div_ceil(DEFAULT_RADIUS_PROBES).max(1))
        .collect();
    let mut probe_d: Vec<f64> = probes
        .par_iter()
        .map_init(Vec::new, |buf, &c| kth_distance(&coarse, xs[c as usize], k, even, buf))
        .collect();
    let reach = median(&mut probe_d) * DEFAULT_RADIUS_REACH;
    if !(reach > 0.0) {
        // Over half the probes have k + 1 coincident points.
        return (sample.iter().map(|_| 0.0).collect(), coarse);
    }
    drop(coarse);
    let grid = CellGrid::new(xs, &all, reach / 3.0);
    let d = sample
        .par_iter()
        .map_init(Vec::new, |buf, &c| kth_distance(&grid, xs[c as usize], k, reach, buf))
        .collect();
    (d, grid)
}

/// The (k + 1)-th smallest f32 squared distance from `x` to the points of
/// `grid` (at least k + 1 of them), square-rooted: a ball query of `radius`,
/// doubled until the answer is inside the ball (so that every closer point
/// was found). `buf` is scratch space.
fn kth_distance(grid: &CellGrid, x: Vec3, k: usize, radius: f64, buf: &mut Vec<u32>) -> f64 {
    let mut radius = radius.clamp(1e-30, QUERY_RADIUS_CAP);
    loop {
        let ball_sq = (radius * radius) as f32;
        buf.clear();
        grid.ball_runs(x.as_dvec3(), radius, |run| {
            // Non-negative floats order as their bits.
            buf.extend(
                grid.pos[run]
                    .iter()
                    .map(|&q| distance_sq(q, x))
                    .filter(|&d_sq| d_sq <= ball_sq)
                    .map(f32::to_bits),
            );
        });
        let everything = radius >= QUERY_RADIUS_CAP;
        if buf.len() > k {
            let (_, &mut bits, _) = buf.select_nth_unstable(k);
            let d_sq = f32::from_bits(bits);
            // Inside the ball despite f32 rounding.
            if everything || d_sq <= (radius * radius * (1.0 - 1e-5)) as f32 {
                return (d_sq as f64).sqrt();
            }
        } else if everything {
            debug_assert!(false, "fewer than k + 1 points in the grid");
            return 0.0;
        }
        radius = (radius * 2.0).min(QUERY_RADIUS_CAP);
    }
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_unstable_by(f64::total_cmp);
    values[values.len() / 2]
}

fn mean_neighbours(samples: &[Sample]) -> f64 {
    if samples.is_empty() {
        return 0.0;
    }
    samples.iter().map(|s| s.n_neighbours as f64).sum::<f64>() / samples.len() as f64
}

/// The field sums at one point (all linear in the neighbours, so they can be
/// interpolated).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Sample {
    /// V = Σ w u.
    v: DVec3,
    /// W = Σ w.
    w: f64,
    /// Σ w u uᵀ: xx, yy, zz, xy, xz, yz.
    m: [f64; 6],
    /// ∂V/∂p (symmetric: V is a gradient), xx, yy, zz, xy, xz, yz, per
    /// normalised unit; only with `FieldContext::gradients`.
    jv: [f64; 6],
    /// ∂W/∂p; only with `FieldContext::gradients`.
    gw: DVec3,
    /// Neighbours within R (self excluded); 0 for an interpolated sample.
    n_neighbours: u32,
}

impl Sample {
    /// The sample of the sums V (3), W, M (6), ∂V/∂p (6), ∂W/∂p (3) in that
    /// order (then one unused), and the neighbour count.
    #[cfg(target_arch = "x86_64")]
    fn of_sums((sums, n_neighbours): ([f64; 20], u32)) -> Sample {
        let array = |from: usize| -> [f64; 6] { sums[from..from + 6].try_into().expect("six sums") };
        Sample {
            v: DVec3::new(sums[0], sums[1], sums[2]),
            w: sums[3],
            m: array(4),
            jv: array(10),
            gw: DVec3::new(sums[16], sums[17], sums[18]),
            n_neighbours,
        }
    }

    fn add_scaled(&mut self, other: &Sample, k: f64) {
        self.v += other.v * k;
        self.w += other.w * k;
        self.gw += other.gw * k;
        for (a, b) in self.m.iter_mut().zip(other.m) {
            *a += b * k;
        }
        for (a, b) in self.jv.iter_mut().zip(other.jv) {
            *a += b * k;
        }
    }

    fn scale(&mut self, k: f64) {
        self.v *= k;
        self.w *= k;
        self.gw *= k;
        for a in self.m.iter_mut().chain(self.jv.iter_mut()) {
            *a *= k;
        }
    }

    /// Adds `k` times the first-order Taylor estimate of `other`'s V and W
    /// at an offset `dx` (normalised units) from its point; M unchanged.
    #[inline]
    fn add_extrapolated(&mut self, other: &Sample, dx: DVec3, k: f64) {
        let j = &other.jv;
        let jdx = DVec3::new(
            j[0] * dx.x + j[3] * dx.y + j[4] * dx.z,
            j[3] * dx.x + j[1] * dx.y + j[5] * dx.z,
            j[4] * dx.x + j[5] * dx.y + j[2] * dx.z,
        );
        self.v += (other.v + jdx) * k;
        self.w += (other.w + other.gw.dot(dx)) * k;
        for (a, b) in self.m.iter_mut().zip(other.m) {
            *a += b * k;
        }
    }

    /// V / W, of length at most 1 (an extrapolated W may fall short of |V|);
    /// zero without neighbours.
    fn normalised_field(&self) -> Vec3 {
        if self.w > 0.0 {
            let f = self.v / self.w;
            let len = f.length();
            (if len > 1.0 { f / len } else { f }).as_vec3()
        } else {
            Vec3::ZERO
        }
    }

    fn is_interior(&self, interior_threshold: f64, volume_threshold: f64) -> bool {
        self.w > 0.0
            && self.v.length() < interior_threshold * self.w
            && smallest_direction_eigenvalue(&self.m) >= volume_threshold
    }
}

/// Smallest eigenvalue of the symmetric matrix `m` (xx, yy, zz, xy, xz, yz)
/// divided by its trace: 1/3 for directions all around, 0 for a line or plane;
/// 0 for a zero matrix. Closed form (Smith 1961).
fn smallest_direction_eigenvalue(m: &[f64; 6]) -> f64 {
    let trace = m[0] + m[1] + m[2];
    if !(trace > 0.0) {
        return 0.0;
    }
    let [a, b, c, d, e, f] = m.map(|x| x / trace);
    let off = d * d + e * e + f * f;
    let q = 1.0 / 3.0;
    if off == 0.0 {
        return a.min(b).min(c).max(0.0);
    }
    let p2 = (a - q).powi(2) + (b - q).powi(2) + (c - q).powi(2) + 2.0 * off;
    let p = (p2 / 6.0).sqrt();
    let (ba, bb, bc, bd, be, bf) = ((a - q) / p, (b - q) / p, (c - q) / p, d / p, e / p, f / p);
    let det = ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be);
    let phi = (det / 2.0).clamp(-1.0, 1.0).acos() / 3.0;
    (q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos()).max(0.0)
}

/// What the per-point field evaluation reads.
struct FieldContext<'a> {
    /// Normalised positions (compact: finite rows only).
    xs: &'a [Vec3],
    /// Input row of each compact point (the stable identity for hashing).
    rows: &'a [u32],
    /// Every compact point, in cells of side R / [`FIELD_CELLS_PER_RADIUS`].
    grid: &'a CellGrid,
    /// 1 / R and 1 / R² in normalised units.
    inv_rn: f64,
    inv_rn_sq: f64,
    /// Also sum the field's derivatives (for interpolation).
    gradients: bool,
    /// Reach of the neighbour search, normalised units (R, capped).
    query_radius: f64,
    fraction: f64,
    seed: u64,
}

impl FieldContext<'_> {
    /// The field sums at compact point `c`; `buf` is scratch space.
    fn field_at(&self, c: u32, buf: &mut Vec<Range<usize>>) -> Sample {
        let x = self.xs[c as usize].as_dvec3();
        if self.fraction >= 1.0 {
            let mut s = self.all_pushes(x, simd_level(), buf);
            // The point itself was counted (r = 0) and pushed nothing.
            s.n_neighbours -= 1;
            return s;
        }
        self.grid.ball_runs_into(x, self.query_radius, buf);
        // The neighbours other than `c` within R, each with its distance shell.
        let neighbours = || {
            buf.iter().flat_map(|run| self.grid.items[run.clone()].iter().copied()).filter(move |&j| j != c).filter_map(move |j| {
                let r_sq = (self.xs[j as usize].as_dvec3() - x).length_squared() * self.inv_rn_sq;
                (r_sq < 1.0).then(|| (j, ((r_sq * N_SHELLS as f64) as usize).min(N_SHELLS - 1)))
            })
        };
        // One pass: count neighbours per shell, sum the drawn pairs per shell.
        let row_c = (self.rows[c as usize] as u64) << 32;
        let mut n_shell = [0u32; N_SHELLS];
        let mut n_drawn = [0u32; N_SHELLS];
        let mut shells = [Sample::default(); N_SHELLS];
        for (j, shell) in neighbours() {
            n_shell[shell] += 1;
            if unit_hash(self.seed, row_c | self.rows[j as usize] as u64) < self.fraction {
                n_drawn[shell] += 1;
                self.push(&mut shells[shell], x, j);
            }
        }
        // A shell where no pair was drawn is summed in full (rare: a second pass).
        if (0..N_SHELLS).any(|k| n_drawn[k] == 0 && n_shell[k] > 0) {
            for (j, shell) in neighbours() {
                if n_drawn[shell] == 0 {
                    self.push(&mut shells[shell], x, j);
                }
            }
        }
        let mut s = Sample::default();
        for (k, shell) in shells.iter().enumerate() {
            let used = if n_drawn[k] == 0 {
                n_shell[k]
            } else {
                n_drawn[k]
            };
            if used > 0 {
                s.add_scaled(shell, n_shell[k] as f64 / used as f64);
            }
        }
        s.n_neighbours = n_shell.iter().sum();
        s
    }

    /// The pushes of every point within R on the point at `x`, counting
    /// them; with `simd` = [`Simd::Avx2`] compiled for AVX2. Both give the same
    /// bits: the same IEEE operations in the same order (no fused
    /// multiply-add), four lanes per instruction instead of two (tested).
    fn all_pushes(&self, x: DVec3, simd: Simd, runs: &mut Vec<Range<usize>>) -> Sample {
        self.grid.ball_runs_into(x, self.query_radius, runs);
        match simd {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Simd::Avx2` comes from `simd_level`, which checked the CPU.
            Simd::Avx2 => unsafe { self.sum_runs_avx2(x, runs) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Simd::Avx512` comes from `simd_level`, which checked the CPU.
            Simd::Avx512 => unsafe { self.sum_runs_avx512(x, runs) },
            _ => self.sum_runs(x, runs),
        }
    }

    /// [`lanes_x86::sum_runs_avx2`]'s sums as a sample.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[cfg(target_arch = "x86_64")]
    unsafe fn sum_runs_avx2(&self, x: DVec3, runs: &[Range<usize>]) -> Sample {
        let (pos, inv_rn, inv_rn_sq) = (&self.grid.pos[..], self.inv_rn, self.inv_rn_sq);
        // SAFETY: the caller's contract.
        Sample::of_sums(unsafe {
            if self.gradients {
                lanes_x86::sum_runs_avx2::<true>(pos, runs, x, inv_rn, inv_rn_sq)
            } else {
                lanes_x86::sum_runs_avx2::<false>(pos, runs, x, inv_rn, inv_rn_sq)
            }
        })
    }

    /// [`lanes_x86::sum_runs_avx512`]'s sums as a sample.
    ///
    /// # Safety
    /// The CPU must have AVX2, AVX-512F and AVX-512VL.
    #[cfg(target_arch = "x86_64")]
    unsafe fn sum_runs_avx512(&self, x: DVec3, runs: &[Range<usize>]) -> Sample {
        let (pos, inv_rn, inv_rn_sq) = (&self.grid.pos[..], self.inv_rn, self.inv_rn_sq);
        // SAFETY: the caller's contract.
        Sample::of_sums(unsafe {
            if self.gradients {
                lanes_x86::sum_runs_avx512::<true>(pos, runs, x, inv_rn, inv_rn_sq)
            } else {
                lanes_x86::sum_runs_avx512::<false>(pos, runs, x, inv_rn, inv_rn_sq)
            }
        })
    }

    #[inline(always)]
    fn sum_runs(&self, x: DVec3, runs: &[Range<usize>]) -> Sample {
        let mut s = Sample::default();
        for run in runs {
            let run = &self.grid.pos[run.clone()];
            if self.gradients {
                self.sum_run::<true, true>(&mut s, x, run);
            } else {
                self.sum_run::<false, true>(&mut s, x, run);
            }
        }
        s
    }

    /// [`Self::all_pushes`] (baseline instructions) without skipping the
    /// groups of pairs all beyond R: the reference for that skip.
    #[cfg(test)]
    fn all_pushes_unskipped(&self, x: DVec3, runs: &mut Vec<Range<usize>>) -> Sample {
        self.grid.ball_runs_into(x, self.query_radius, runs);
        let mut s = Sample::default();
        for run in runs.iter() {
            let run = &self.grid.pos[run.clone()];
            if self.gradients {
                self.sum_run::<true, false>(&mut s, x, run);
            } else {
                self.sum_run::<false, false>(&mut s, x, run);
            }
        }
        s
    }

    /// Adds the pushes of the points at `run` on the point at `x`, counting
    /// those within R (the point itself included, if in the run).
    ///
    /// This is the per-pair cost of the whole filter. The pairs go [`LANES`]
    /// at a time into separate per-lane sums (added in a fixed order at the
    /// end, so the result depends on the run only), and the body is
    /// branch-free: a pair beyond R, or coincident with x, gets a zero
    /// weight. Both let the compiler use vector instructions (see
    /// `filter/lanes_x86.rs` for the same loop in AVX registers).
    #[inline(always)]
    fn sum_run<const GRADIENTS: bool, const SKIP: bool>(&self, s: &mut Sample, x: DVec3, run: &[Vec3]) {
        // Sums per lane: V (3), W, M (6), ∂V/∂p (6), ∂W/∂p (3).
        let mut acc = [[0.0f64; LANES]; 19];
        let mut n = [0u32; LANES];
        let chunks = run.chunks_exact(LANES);
        let tail = chunks.remainder();
        for chunk in chunks {
            let q: &[Vec3; LANES] = chunk.try_into().expect("a chunk of LANES");
            self.sum_lanes::<GRADIENTS, SKIP>(&mut acc, &mut n, x, q, LANES);
        }
        if !tail.is_empty() {
            let mut q = [Vec3::ZERO; LANES];
            q[..tail.len()].copy_from_slice(tail);
            self.sum_lanes::<GRADIENTS, SKIP>(&mut acc, &mut n, x, &q, tail.len());
        }
        let total = |k: usize| acc[k].iter().fold(0.0, |t, a| t + a);
        s.v += DVec3::new(total(0), total(1), total(2));
        s.w += total(3);
        for i in 0..6 {
            s.m[i] += total(4 + i);
        }
        if GRADIENTS {
            for i in 0..6 {
                s.jv[i] += total(10 + i);
            }
            s.gw += DVec3::new(total(16), total(17), total(18));
        }
        s.n_neighbours += n.iter().sum::<u32>();
    }

    /// One step of [`Self::sum_run`]: the first `used` of `q` into lanes.
    #[inline(always)]
    fn sum_lanes<const GRADIENTS: bool, const SKIP: bool>(
        &self,
        acc: &mut [[f64; LANES]; 19],
        n: &mut [u32; LANES],
        x: DVec3,
        q: &[Vec3; LANES],
        used: usize,
    ) {
        let (inv_rn, inv_rn_sq) = (self.inv_rn, self.inv_rn_sq);
        // Relative to p and in f64: exact differences of f32 positions.
        let mut d = [[0.0f64; LANES]; 3];
        for l in 0..LANES {
            d[0][l] = x.x - q[l].x as f64;
            d[1][l] = x.y - q[l].y as f64;
            d[2][l] = x.z - q[l].z as f64;
        }
        let mut t = [0.0f64; LANES];
        let mut inv_len = [0.0f64; LANES];
        let mut len_sq = [0.0f64; LANES];
        let mut r_sq = [0.0f64; LANES];
        let mut any_inside = false;
        for l in 0..LANES {
            len_sq[l] = d[0][l] * d[0][l] + d[1][l] * d[1][l] + d[2][l] * d[2][l];
            r_sq[l] = len_sq[l] * inv_rn_sq;
            any_inside |= r_sq[l] < 1.0 && l < used;
        }
        // Four pairs beyond R would add only zeros (+0 to sums that are never
        // −0): skipping them leaves every bit as it was.
        if SKIP && !any_inside {
            return;
        }
        for l in 0..LANES {
            let inside = r_sq[l] < 1.0 && l < used;
            n[l] += inside as u32;
            // Coincident (r = 0): w = 0, no direction.
            let on = inside && len_sq[l] > 0.0;
            let mask = if on { 1.0 } else { 0.0 };
            t[l] = (1.0 - r_sq[l]) * mask;
            // Unconditional (vectorisable) square root and division.
            inv_len[l] = mask / (if on { len_sq[l] } else { 1.0 }).sqrt();
        }
        for l in 0..LANES {
            // w = r (1 − r²)²; w u = d (1 − r²)² / R; w u uᵀ = d dᵀ (1 − r²)² / (R |d|).
            let t2_r = t[l] * t[l] * inv_rn;
            let wm = t2_r * inv_len[l];
            let (dx, dy, dz) = (d[0][l], d[1][l], d[2][l]);
            acc[0][l] += dx * t2_r;
            acc[1][l] += dy * t2_r;
            acc[2][l] += dz * t2_r;
            acc[3][l] += len_sq[l] * wm;
            acc[4][l] += wm * dx * dx;
            acc[5][l] += wm * dy * dy;
            acc[6][l] += wm * dz * dz;
            acc[7][l] += wm * dx * dy;
            acc[8][l] += wm * dx * dz;
            acc[9][l] += wm * dy * dz;
            if GRADIENTS {
                // push = d/R (1 − r²)²: ∂/∂p = [(1 − r²)² I − 4 (1 − r²) d dᵀ / R²] / R.
                let b = 4.0 * t[l] * inv_rn_sq * inv_rn;
                acc[10][l] += t2_r - b * dx * dx;
                acc[11][l] += t2_r - b * dy * dy;
                acc[12][l] += t2_r - b * dz * dz;
                acc[13][l] -= b * dx * dy;
                acc[14][l] -= b * dx * dz;
                acc[15][l] -= b * dy * dz;
                // w = r (1 − r²)²: ∂w/∂p = (1 − r²)(1 − 5r²) u / R.
                let g = t[l] * (1.0 - 5.0 * r_sq[l]) * inv_rn * inv_len[l];
                acc[16][l] += dx * g;
                acc[17][l] += dy * g;
                acc[18][l] += dz * g;
            }
        }
    }

    /// Adds the push of compact point `j` on the point at `x` (counted if
    /// within R).
    #[inline]
    fn push(&self, s: &mut Sample, x: DVec3, j: u32) {
        let q = [self.xs[j as usize]];
        if self.gradients {
            self.sum_run::<true, true>(s, x, &q);
        } else {
            self.sum_run::<false, true>(s, x, &q);
        }
    }
}

/// Greedy merge in the order of `order` (compact indices): each point joins
/// the nearest survivor closer than `spacing` (ties: the lower index), or
/// becomes a survivor. Returns each listed point's survivor.
///
/// In two steps with the same result: [`greedy_cover_with`] decides, in
/// order and sequentially (each decision depends on the ones before it),
/// which points survive, stopping at the first survivor closer than the
/// spacing; then every merged point finds, in parallel, its nearest survivor
/// among those before it in the order — the candidates it had when its turn
/// came.
///
/// The survivors are kept in cells of side `spacing`, so a point's
/// candidates are in the 27 cells around its own. The cells are a dense
/// grid over the points' bounds ([`DenseCells`]) when that holds at most a
/// few cells per point, else the points' own cells, sorted, with each one's
/// neighbours found once before the loop ([`SortedCells`]). The survivors'
/// positions are stored in the cells' lists. The one-pass loop over hashed
/// cells (`greedy_merge_in_one_pass`, the reference) gives the same result
/// (tested).
fn greedy_merge(xs: &[Vec3], order: &[u32], spacing: f64) -> Vec<u32> {
    let keys = merge_keys(xs, order, spacing);
    match DenseCells::new(&keys) {
        Some(cells) => greedy_merge_with(xs, order, &keys, spacing, cells),
        None => greedy_merge_with(xs, order, &keys, spacing, SortedCells::new(&keys)),
    }
}

/// The points the field is evaluated at: a greedy subset of `points` at
/// least `spacing` apart, in their order (see `FilterParams::eval_spacing`).
fn evaluation_subset(xs: &[Vec3], points: &[u32], spacing: f64) -> Vec<u32> {
    points
        .iter()
        .zip(greedy_cover(xs, points, spacing))
        .filter_map(|(&c, survives)| survives.then_some(c))
        .collect()
}

/// The survivors of [`greedy_merge`] only: per listed point, whether it
/// survives.
fn greedy_cover(xs: &[Vec3], order: &[u32], spacing: f64) -> Vec<bool> {
    let keys = merge_keys(xs, order, spacing);
    match DenseCells::new(&keys) {
        Some(mut cells) => greedy_cover_with(xs, order, &keys, spacing, &mut cells),
        None => greedy_cover_with(xs, order, &keys, spacing, &mut SortedCells::new(&keys)),
    }
}

/// The merge cell of each listed point.
fn merge_keys(xs: &[Vec3], order: &[u32], spacing: f64) -> Vec<[i64; 3]> {
    let inv_cell = 1.0 / spacing;
    order.par_iter().map(|&c| merge_cell(xs[c as usize], inv_cell)).collect()
}

/// The cell of side `1 / inv_cell` that holds `x`.
#[inline]
fn merge_cell(x: Vec3, inv_cell: f64) -> [i64; 3] {
    let c = x.as_dvec3() * inv_cell;
    [grid::floor_i64(c.x), grid::floor_i64(c.y), grid::floor_i64(c.z)]
}

/// A survivor of a greedy merge, as its cell lists it.
#[derive(Clone, Copy)]
struct Survivor {
    x: Vec3,
    /// Compact index.
    c: u32,
    /// Position in the merge's order.
    at: u32,
}

/// Survivors by cell, for [`greedy_merge`].
trait MergeCells: Sync {
    /// Adds survivor `s`, in cell `key`. Survivors are added in the order of
    /// the merge.
    fn insert(&mut self, key: [i64; 3], s: Survivor);
    /// Calls `f` with the survivors of the 27 cells around `key`, the cell of
    /// the point at position `at` of the order, its own cell first and then
    /// in any order, until `f` returns true; whether it did.
    fn find(&self, at: usize, key: [i64; 3], f: impl FnMut(&Survivor) -> bool) -> bool;
}

/// Step one of [`greedy_merge`]: per listed point, whether it survives (no
/// survivor before it in the order closer than `spacing`). Leaves the
/// survivors in `cells`.
fn greedy_cover_with(xs: &[Vec3], order: &[u32], keys: &[[i64; 3]], spacing: f64, cells: &mut impl MergeCells) -> Vec<bool> {
    let spacing_sq = spacing * spacing;
    let mut survives = Vec::with_capacity(order.len());
    for (at, (&c, &key)) in order.iter().zip(keys).enumerate() {
        let x = xs[c as usize].as_dvec3();
        let covered = cells.find(at, key, |s| (s.x.as_dvec3() - x).length_squared() < spacing_sq);
        if !covered {
            cells.insert(key, Survivor { x: xs[c as usize], c, at: at as u32 });
        }
        survives.push(!covered);
    }
    survives
}

/// Both steps of [`greedy_merge`] with the given (empty) cells.
fn greedy_merge_with(xs: &[Vec3], order: &[u32], keys: &[[i64; 3]], spacing: f64, mut cells: impl MergeCells) -> Vec<u32> {
    let survives = greedy_cover_with(xs, order, keys, spacing, &mut cells);
    let spacing_sq = spacing * spacing;
    let cells = &cells;
    (0..order.len())
        .into_par_iter()
        .map(|at| {
            let c = order[at];
            if survives[at] {
                return c;
            }
            let x = xs[c as usize].as_dvec3();
            let mut best: Option<(f64, u32)> = None;
            cells.find(at, keys[at], |s| {
                if (s.at as usize) < at {
                    let d_sq = (s.x.as_dvec3() - x).length_squared();
                    if d_sq < spacing_sq && best.map_or(true, |b| (d_sq, s.c) < b) {
                        best = Some((d_sq, s.c));
                    }
                }
                false
            });
            best.expect("a merged point has a survivor before it within the spacing").1
        })
        .collect()
}

/// The reference for [`greedy_merge`]: one sequential pass, each point
/// finding its nearest survivor among hashed cells looked up 27 times.
#[cfg(test)]
fn greedy_merge_in_one_pass(xs: &[Vec3], order: &[u32], spacing: f64) -> Vec<u32> {
    let inv_cell = 1.0 / spacing;
    let spacing_sq = spacing * spacing;
    let mut cells: HashMap<[i64; 3], Vec<u32>, BuildHasherDefault<CellHasher>> = HashMap::default();
    let mut survivor = Vec::with_capacity(order.len());
    for &c in order {
        let key = merge_cell(xs[c as usize], inv_cell);
        let x = xs[c as usize].as_dvec3();
        let mut best: Option<(f64, u32)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let near = [key[0].saturating_add(dx), key[1].saturating_add(dy), key[2].saturating_add(dz)];
                    for &s in cells.get(&near).into_iter().flatten() {
                        let d_sq = (xs[s as usize].as_dvec3() - x).length_squared();
                        if d_sq < spacing_sq && best.map_or(true, |b| (d_sq, s) < b) {
                            best = Some((d_sq, s));
                        }
                    }
                }
            }
        }
        match best {
            Some((_, s)) => survivor.push(s),
            None => {
                cells.entry(key).or_default().push(c);
                survivor.push(c);
            }
        }
    }
    survivor
}

/// Cells' lists of survivors: per cell the head of a list, per survivor (in
/// the order inserted) the next of its cell.
struct SurvivorLists {
    head: Vec<u32>,
    next: Vec<(u32, Survivor)>,
}

impl SurvivorLists {
    fn new(n_cells: usize) -> Self {
        SurvivorLists { head: vec![u32::MAX; n_cells], next: Vec::new() }
    }

    #[inline]
    fn insert(&mut self, cell: usize, s: Survivor) {
        self.next.push((self.head[cell], s));
        self.head[cell] = (self.next.len() - 1) as u32;
    }

    /// [`MergeCells::find`] over the list of one cell.
    #[inline]
    fn find(&self, cell: usize, f: &mut impl FnMut(&Survivor) -> bool) -> bool {
        let mut i = self.head[cell];
        while i != u32::MAX {
            let (next, ref s) = self.next[i as usize];
            if f(s) {
                return true;
            }
            i = next;
        }
        false
    }
}

/// A dense grid of cells over the listed points' bounds, one border cell all
/// round (so the 27 cells around any listed point are in it).
struct DenseCells {
    lo: [i64; 3],
    /// Index strides of x and y (z is 1).
    stride: [usize; 2],
    lists: SurvivorLists,
}

impl DenseCells {
    /// `None` when the grid would hold more than 4 cells per point (and
    /// 2¹⁶ besides): a far outlier or a spacing tiny against the bounds.
    fn new(keys: &[[i64; 3]]) -> Option<DenseCells> {
        let limit = 4 * keys.len() + (1 << 16);
        let mut lo = [0i64; 3];
        let mut hi = [0i64; 3];
        if let Some(first) = keys.first() {
            (lo, hi) = (*first, *first);
        }
        for k in keys {
            for a in 0..3 {
                lo[a] = lo[a].min(k[a]);
                hi[a] = hi[a].max(k[a]);
            }
        }
        let mut n = 1usize;
        let mut dims = [0usize; 3];
        for a in 0..3 {
            let d = usize::try_from(hi[a].checked_sub(lo[a])?.checked_add(3)?).ok()?;
            dims[a] = d;
            n = n.checked_mul(d).filter(|&n| n <= limit)?;
        }
        Some(DenseCells {
            lo: [lo[0] - 1, lo[1] - 1, lo[2] - 1],
            stride: [dims[1] * dims[2], dims[2]],
            lists: SurvivorLists::new(n),
        })
    }

    #[inline]
    fn index(&self, key: [i64; 3]) -> usize {
        (key[0] - self.lo[0]) as usize * self.stride[0] + (key[1] - self.lo[1]) as usize * self.stride[1] + (key[2] - self.lo[2]) as usize
    }
}

impl MergeCells for DenseCells {
    fn insert(&mut self, key: [i64; 3], s: Survivor) {
        let i = self.index(key);
        self.lists.insert(i, s);
    }
    #[inline]
    fn find(&self, _at: usize, key: [i64; 3], mut f: impl FnMut(&Survivor) -> bool) -> bool {
        let centre = self.index(key);
        if self.lists.find(centre, &mut f) {
            return true;
        }
        let [sx, sy] = self.stride;
        for base in [centre - sx, centre, centre + sx] {
            for row in [base - sy, base, base + sy] {
                for cell in row - 1..=row + 1 {
                    if cell != centre && self.lists.find(cell, &mut f) {
                        return true;
                    }
                }
            }
        }
        false
    }
}

/// The listed points' cells, sorted (x, then y, then z). A cell's 27
/// neighbours lie in 9 rows of constant (x, y), each a run of at most 3
/// consecutive cells: `rows` holds, per cell and row, where that run starts
/// (low 30 bits) and its length (high 2).
struct SortedCells {
    rows: Vec<[u32; 9]>,
    /// Per listed point (in `order`), its cell.
    slot: Vec<u32>,
    lists: SurvivorLists,
}

impl SortedCells {
    fn new(point_keys: &[[i64; 3]]) -> SortedCells {
        assert!(point_keys.len() < 1 << 30, "cells are indexed in 30 bits");
        let sorted = key_order(point_keys);
        let mut keys: Vec<[i64; 3]> = Vec::new();
        let mut slot = vec![0u32; point_keys.len()];
        for i in sorted {
            let k = point_keys[i as usize];
            if keys.last() != Some(&k) {
                keys.push(k);
            }
            slot[i as usize] = (keys.len() - 1) as u32;
        }
        // Per row offset, a merge of the sorted cells against themselves
        // shifted by it (a shift keeps the order), in blocks of cells in
        // parallel (each block's merge starts from a binary search).
        let mut rows = vec![[0u32; 9]; keys.len()];
        const BLOCK: usize = 4096;
        rows.par_chunks_mut(BLOCK).zip(keys.par_chunks(BLOCK)).for_each(|(rows, block)| {
            for (r, (dx, dy)) in (-1..=1i64).flat_map(|dx| (-1..=1i64).map(move |dy| (dx, dy))).enumerate() {
                let row_start = |k: &[i64; 3]| [k[0].saturating_add(dx), k[1].saturating_add(dy), k[2].saturating_sub(1)];
                let mut j = keys.partition_point(|c| *c < row_start(&block[0]));
                for (row, k) in rows.iter_mut().zip(block) {
                    let first = row_start(k);
                    while j < keys.len() && keys[j] < first {
                        j += 1;
                    }
                    let last = [first[0], first[1], k[2].saturating_add(1)];
                    let mut e = j;
                    while e < keys.len() && keys[e] <= last {
                        e += 1;
                    }
                    row[r] = j as u32 | ((e - j) as u32) << 30;
                }
            }
        });
        let n = keys.len();
        SortedCells { rows, slot, lists: SurvivorLists::new(n) }
    }
}

/// The indices of `keys` in the order of their keys (equal keys in any
/// order): sorted by one u64 when each axis spans fewer than 2²¹ cells (the
/// same order), else by the keys themselves.
fn key_order(keys: &[[i64; 3]]) -> Vec<u32> {
    const BITS: u32 = 21;
    let bounds = keys.par_iter().fold(
        || ([i64::MAX; 3], [i64::MIN; 3]),
        |(lo, hi), k| (std::array::from_fn(|a| lo[a].min(k[a])), std::array::from_fn(|a| hi[a].max(k[a]))),
    );
    let (lo, hi) = bounds.reduce(
        || ([i64::MAX; 3], [i64::MIN; 3]),
        |(lo, hi), (l, h)| (std::array::from_fn(|a| lo[a].min(l[a])), std::array::from_fn(|a| hi[a].max(h[a]))),
    );
    let fits = (0..3).all(|a| hi[a].checked_sub(lo[a]).is_some_and(|span| span < 1 << BITS));
    if keys.is_empty() || !fits {
        let mut sorted: Vec<([i64; 3], u32)> = keys.iter().zip(0u32..).map(|(&k, i)| (k, i)).collect();
        sorted.par_sort_unstable();
        return sorted.into_iter().map(|(_, i)| i).collect();
    }
    let mut sorted: Vec<(u64, u32)> = keys
        .par_iter()
        .zip(0..keys.len() as u32)
        .map(|(k, i)| {
            let at = |a: usize| (k[a] - lo[a]) as u64;
            ((at(0) << (2 * BITS)) | (at(1) << BITS) | at(2), i)
        })
        .collect();
    sorted.par_sort_unstable();
    sorted.into_iter().map(|(_, i)| i).collect()
}

impl MergeCells for SortedCells {
    fn insert(&mut self, _key: [i64; 3], s: Survivor) {
        let i = self.slot[s.at as usize] as usize;
        self.lists.insert(i, s);
    }
    #[inline]
    fn find(&self, at: usize, _key: [i64; 3], mut f: impl FnMut(&Survivor) -> bool) -> bool {
        let cell = self.slot[at] as usize;
        if self.lists.find(cell, &mut f) {
            return true;
        }
        for &row in &self.rows[cell] {
            let start = (row & (u32::MAX >> 2)) as usize;
            for other in start..start + (row >> 30) as usize {
                if other != cell && self.lists.find(other, &mut f) {
                    return true;
                }
            }
        }
        false
    }
}

/// A fast hasher for integer grid cells (multiply-rotate; no DoS concern here).
#[cfg(test)]
#[derive(Default)]
struct CellHasher(u64);

#[cfg(test)]
impl Hasher for CellHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }
    fn write_usize(&mut self, i: usize) {
        self.write_u64(i as u64);
    }
    fn write_i64(&mut self, i: i64) {
        self.write_u64(i as u64);
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(21) ^ i).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

/// A uniform number in [0, 1) from the seed and a pair of row indices packed
/// as `row_p << 32 | row_q` (splitmix64).
#[inline]
fn unit_hash(seed: u64, pair: u64) -> f64 {
    let h = crate::rng::splitmix64(pair ^ seed.wrapping_mul(0xD1B5_4A32_D192_ED03));
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Synthetic clouds for tests, benchmarks and parameter sweeps.
pub mod synthetic {
    use crate::rng::{splitmix64, SplitMix64};
    use crate::types::HairPoints;
    use glam::Vec3;

    /// A seeded stream of uniform numbers in [0, 1): SplitMix64 with
    /// increment 1 from the hashed seed (the values `splitmix64(splitmix64(seed) + k)`,
    /// k = 1, 2, …).
    pub struct Rng(SplitMix64);

    impl Rng {
        pub fn new(seed: u64) -> Self {
            Self(SplitMix64::with_gamma(splitmix64(seed).wrapping_add(1), 1))
        }
        pub fn next_f32(&mut self) -> f32 {
            self.0.next_f32()
        }
        /// Uniform in the unit ball.
        pub fn in_ball(&mut self) -> Vec3 {
            loop {
                let v = Vec3::new(self.next_f32(), self.next_f32(), self.next_f32()) * 2.0 - 1.0;
                if v.length_squared() <= 1.0 {
                    return v;
                }
            }
        }
    }

    #[cfg(test)]
    mod tests {
        // The synthetic clouds of the tests and of `docs/filter.md` depend on
        // these values (computed independently from the splitmix64 definition).
        #[test]
        fn the_stream_is_pinned() {
            let mut r = super::Rng::new(1);
            let v: Vec<u32> = (0..3).map(|_| (r.next_f32() * (1u32 << 24) as f32) as u32).collect();
            assert_eq!(v, [8_836_861, 12_376_539, 11_617_309]);
        }
    }

    /// A clumped groom on a head.
    #[derive(Clone, Debug)]
    pub struct Groom {
        pub n_hairs: usize,
        pub points_per_hair: usize,
        pub n_clumps: usize,
        pub head_radius: f32,
        pub hair_length: f32,
        /// Clump radius at the root; clumps narrow to 30% at the tips.
        pub clump_radius: f32,
        /// Hair diameter.
        pub width: f32,
        pub seed: u64,
    }

    impl Default for Groom {
        /// 4000 hairs of 250 points (1,000,000 points) in 200 clumps, on a
        /// head of radius 10.
        fn default() -> Self {
            Self {
                n_hairs: 4000,
                points_per_hair: 250,
                n_clumps: 200,
                head_radius: 10.0,
                hair_length: 12.0,
                clump_radius: 1.0,
                width: 0.01,
                seed: 1,
            }
        }
    }

    /// Hairs grow from the upper part of a sphere, outwards then falling, in
    /// clumps that follow a shared guide; each point jittered by 2% of the
    /// clump radius. `area` = width × point spacing; `curve` = hair index.
    pub fn clumped_groom(g: &Groom) -> HairPoints {
        let mut rng = Rng::new(g.seed);
        let clumps: Vec<Vec3> = (0..g.n_clumps)
            .map(|_| loop {
                let d = rng.in_ball();
                if d.y > -0.2 && d.length_squared() > 1e-4 {
                    break d.normalize();
                }
            })
            .collect();
        let spacing = g.hair_length / (g.points_per_hair.max(2) - 1) as f32;
        let mut out = HairPoints::default();
        for i_hair in 0..g.n_hairs {
            let dir = clumps[i_hair % g.n_clumps];
            let offset = rng.in_ball() * g.clump_radius;
            for k in 0..g.points_per_hair {
                let s = k as f32 / (g.points_per_hair.max(2) - 1) as f32;
                let guide = dir * (g.head_radius + 0.5 * g.hair_length * s)
                    - Vec3::Y * (0.5 * g.hair_length * s * s);
                let guide =
                    guide.normalize() * guide.length().max(g.head_radius * (1.0 + 0.05 * s));
                let p = guide + offset * (1.0 - 0.7 * s) + rng.in_ball() * (0.02 * g.clump_radius);
                out.p.push(p);
                out.width.push(g.width);
                out.area.push(g.width * spacing);
                out.color.push(Vec3::splat(0.5));
                out.prim.push(0);
                out.curve.push(i_hair as u32);
                out.u.push(s);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::synthetic::{clumped_groom, Groom, Rng};
    use super::*;
    use crate::normals::{normals, DEGENERATE_FIELD_LENGTH};
    use crate::spatial::PointIndex;

    /// Area of each test point: a power of two, so sums of a few thousand are exact in f32.
    const AREA: f32 = 1.0 / 1024.0;

    fn cloud(ps: Vec<Vec3>) -> HairPoints {
        let n = ps.len();
        HairPoints {
            p: ps,
            width: vec![0.01; n],
            area: vec![AREA; n],
            curve: (0..n as u32).collect(),
            ..Default::default()
        }
    }

    fn exact(radius: f32) -> FilterParams {
        FilterParams {
            radius: Some(radius),
            ..FilterParams::default().exact()
        }
    }

    fn ball(n: usize, radius: f32, seed: u64) -> Vec<Vec3> {
        let mut rng = Rng::new(seed);
        (0..n).map(|_| rng.in_ball() * radius).collect()
    }

    #[test]
    fn greedy_merge_in_two_steps_is_the_one_pass_merge() {
        // Points along random strands (the bake's order), some in one far
        // corner, in a random order too; every survivor must be the one the
        // hashed cells give, and a survivor stands for itself.
        let mut rng = Rng::new(17);
        let mut xs = ball(4000, 1.0, 5);
        for _ in 0..40 {
            let mut x = rng.in_ball();
            let step = rng.in_ball() * 0.02;
            for _ in 0..50 {
                xs.push(x);
                x += step;
            }
        }
        xs.extend(ball(200, 0.05, 6).into_iter().map(|p| p + Vec3::splat(0.9)));
        let inorder: Vec<u32> = (0..xs.len() as u32).collect();
        let mut shuffled = inorder.clone();
        for i in (1..shuffled.len()).rev() {
            shuffled.swap(i, ((rng.next_f32() * (i + 1) as f32) as usize).min(i));
        }
        for order in [&inorder, &shuffled] {
            for spacing in [0.01, 0.05, 0.2, 3.0] {
                let inv = 1.0 / spacing;
                let keys: Vec<[i64; 3]> = order.iter().map(|&c| merge_cell(xs[c as usize], inv)).collect();
                let a = greedy_merge_with(&xs, order, &keys, spacing, SortedCells::new(&keys));
                match DenseCells::new(&keys) {
                    Some(dense) => assert_eq!(a, greedy_merge_with(&xs, order, &keys, spacing, dense), "spacing {spacing}"),
                    None => assert!(spacing <= 0.05, "a dense grid of cells {spacing} wide"),
                }
                let b = greedy_merge_in_one_pass(&xs, order, spacing);
                assert_eq!(a, b, "spacing {spacing}");
                let cover = greedy_cover(&xs, order, spacing);
                assert!(cover.iter().zip(order.iter().zip(&a)).all(|(&k, (c, s))| k == (c == s)), "spacing {spacing}");
                assert_eq!(a, greedy_merge(&xs, order, spacing));
                let survivors: Vec<u32> = order.iter().zip(&a).filter(|(c, s)| c == s).map(|(c, _)| *c).collect();
                assert!(survivors.len() < order.len() && (survivors.len() > 1) == (spacing < 1.0), "spacing {spacing}");
                for (&c, &s) in order.iter().zip(&a) {
                    assert!(s == c || distance_sq(xs[c as usize], xs[s as usize]) < (spacing * spacing) as f32 * 1.0001);
                }
            }
        }
        // Cells far apart (too many for a dense grid), and cells at the ends
        // of the i64 range.
        let far = vec![Vec3::ZERO, Vec3::splat(1e-3), Vec3::new(1.0, 0.0, 0.0)];
        let keys: Vec<[i64; 3]> = far.iter().map(|&x| merge_cell(x, 1e6)).collect();
        assert!(DenseCells::new(&keys).is_none());
        assert_eq!(greedy_merge(&far, &[0, 1, 2], 1e-6), vec![0, 1, 2]);
        assert_eq!(greedy_merge(&far, &[0, 1, 2], 1e-30), vec![0, 1, 2]);
        assert_eq!(greedy_merge(&far, &[0, 1, 2], 2e-3), vec![0, 0, 2]);
    }

    fn angle_deg(a: Vec3, b: Vec3) -> f32 {
        a.normalize()
            .dot(b.normalize())
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    }

    /// 12,000 points: 400 hairs of 30 points in 20 clumps on a head of radius 3.
    fn small_groom() -> HairPoints {
        clumped_groom(&Groom {
            n_hairs: 400,
            points_per_hair: 30,
            n_clumps: 20,
            head_radius: 3.0,
            hair_length: 4.0,
            clump_radius: 0.5,
            ..Groom::default()
        })
    }

    #[test]
    fn falloff_is_smooth_and_compact() {
        assert_eq!(falloff(0.0), 0.0);
        assert_eq!(falloff(1.0), 0.0);
        assert_eq!(falloff(4.0), 0.0);
        // Peak at r² = 1/5; value and slope vanish at R: w ≈ ε² for r² = 1 − ε.
        let peak = falloff(0.2);
        assert!(falloff(0.19) < peak && falloff(0.21) < peak);
        assert!(falloff(1.0 - 1e-3) < 1.1e-6);
        assert_eq!(soft_object(0.0), 1.0);
        assert_eq!(soft_object(1.0), 0.0);
        // w is the slope of the soft-object kernel: −dK/dr = 6 r (1 − r²)².
        let (r, h) = (0.6f64, 1e-6);
        let slope = (soft_object((r - h).powi(2)) - soft_object((r + h).powi(2))) / (2.0 * h);
        assert!((slope - 6.0 * falloff(r * r)).abs() < 1e-6);
    }

    #[test]
    fn eigenvalue_of_line_plane_and_sphere() {
        let iso = [1.0, 1.0, 1.0, 0.0, 0.0, 0.0];
        assert!((smallest_direction_eigenvalue(&iso) - 1.0 / 3.0).abs() < 1e-12);
        // A line along (1, 1, 0)/√2: u uᵀ.
        let line = [0.5, 0.5, 0.0, 0.5, 0.0, 0.0];
        assert!(smallest_direction_eigenvalue(&line).abs() < 1e-9);
        // A plane through x and (0, 1, 1)/√2.
        let plane = [1.0, 0.5, 0.5, 0.0, 0.0, 0.5];
        assert!(smallest_direction_eigenvalue(&plane).abs() < 1e-9);
        // diag(1, 2, 3) rotated 90° about z: eigenvalues 1/6, 1/3, 1/2.
        let m = [2.0, 1.0, 3.0, 0.0, 0.0, 0.0];
        assert!((smallest_direction_eigenvalue(&m) - 1.0 / 6.0).abs() < 1e-12);
        let r = [1.5, 1.5, 3.0, -0.5, 0.0, 0.0]; // diag(1, 2) rotated 45° in xy, 3 in z
        assert!((smallest_direction_eigenvalue(&r) - 1.0 / 6.0).abs() < 1e-9);
        assert_eq!(smallest_direction_eigenvalue(&[0.0; 6]), 0.0);
    }

    #[test]
    fn invalid_radius_is_an_error() {
        for r in [0.0, -1.0, f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let err = filter(cloud(ball(10, 1.0, 1)), &exact(r)).unwrap_err();
            assert!(matches!(err, FilterError::InvalidRadius(_)), "{r}: {err:?}");
            assert!(err.to_string().contains("invalid filter radius"));
        }
    }

    #[test]
    fn invalid_params_and_columns_are_errors() {
        let bad = [
            FilterParams {
                neighbour_fraction: 0.0,
                ..Default::default()
            },
            FilterParams {
                neighbour_fraction: 1.5,
                ..Default::default()
            },
            FilterParams {
                eval_spacing: -0.1,
                ..Default::default()
            },
            FilterParams {
                eval_spacing: 1.5,
                ..Default::default()
            },
            FilterParams {
                thin_spacing: f32::NAN,
                ..Default::default()
            },
            FilterParams {
                interior_threshold: 2.0,
                ..Default::default()
            },
        ];
        for p in bad {
            assert!(matches!(
                filter(cloud(ball(10, 1.0, 1)), &p),
                Err(FilterError::InvalidParam { .. })
            ));
        }
        let mut points = cloud(ball(10, 1.0, 1));
        points.area.pop();
        let err = filter(points, &FilterParams::default()).unwrap_err();
        assert_eq!(
            err,
            FilterError::ColumnLength {
                column: "area",
                found: 9,
                expected: 10
            }
        );
        let mut points = cloud(ball(10, 1.0, 1));
        points.area[4] = -1.0;
        assert_eq!(
            filter(points, &FilterParams::default()).unwrap_err(),
            FilterError::InvalidArea {
                row: 4,
                value: -1.0
            }
        );
    }

    #[test]
    fn params_from_json() {
        let p: FilterParams = serde_json::from_str(r#"{"radius": 0.5, "seed": 3}"#).unwrap();
        assert_eq!(
            p,
            FilterParams {
                radius: Some(0.5),
                seed: 3,
                ..Default::default()
            }
        );
        assert!(serde_json::from_str::<FilterParams>(r#"{"radious": 0.5}"#).is_err());
        let p: FilterParams = serde_json::from_str("{}").unwrap();
        assert_eq!(p, FilterParams::default());
    }

    #[test]
    fn stats_serialise_for_the_report() {
        let out = filter(cloud(ball(500, 1.0, 13)), &FilterParams::default()).unwrap();
        let json = serde_json::to_value(&out.stats).unwrap();
        for key in [
            "radius",
            "n_in",
            "n_interior",
            "n_thinned",
            "n_out",
            "n_evaluated",
            "area_in",
            "area_out",
        ] {
            assert!(json.get(key).is_some(), "missing {key}");
        }
        assert_eq!(json["n_in"], 500);
        let s = &out.stats;
        assert_eq!(
            s.n_in,
            s.n_non_finite + s.n_interior + s.n_thinned + s.n_out
        );
    }

    #[test]
    fn empty_cloud() {
        let out = filter(HairPoints::default(), &FilterParams::default()).unwrap();
        // Areas are +0, not the -0 of an empty f64 `sum()`, in the JSON report.
        assert!(out.stats.area_in.is_sign_positive() && out.stats.area_out.is_sign_positive());
        assert_eq!((out.stats.n_out, out.field.len()), (0, 0));
    }

    #[test]
    fn isolated_point_is_kept_with_no_direction() {
        let out = filter(
            cloud(vec![Vec3::new(3.0, 4.0, 5.0)]),
            &FilterParams::default(),
        )
        .unwrap();
        assert_eq!(out.stats.n_out, 1);
        assert_eq!(out.field, vec![Vec3::ZERO]);
        assert!((out.stats.radius - 0.1).abs() < 1e-6); // 10 widths of 0.01
        let (n, n_degenerate) = normals(&out.field);
        assert_eq!((n[0], n_degenerate), (crate::normals::DEGENERATE_NORMAL, 1));

        // A point far from a ball of points is isolated too.
        let mut ps = ball(2000, 1.0, 2);
        ps.push(Vec3::new(10.0, 0.0, 0.0));
        let out = filter(cloud(ps), &exact(0.5)).unwrap();
        assert_eq!(*out.points.curve.last().unwrap(), 2000);
        assert_eq!(*out.field.last().unwrap(), Vec3::ZERO);
    }

    #[test]
    fn coincident_points_never_nan() {
        // 500 coincident points inside a ball of points, and 500 more on their own.
        let mut ps = vec![Vec3::new(1.0, 2.0, 3.0); 500];
        ps.extend(
            ball(2000, 0.6, 4)
                .into_iter()
                .map(|p| p + Vec3::new(1.0, 2.0, 3.0)),
        );
        ps.extend(vec![Vec3::new(5.0, 2.0, 3.0); 500]);
        for eval_spacing in [0.0, 0.25] {
            let params = FilterParams {
                radius: Some(0.5),
                eval_spacing,
                ..Default::default()
            };
            let out = filter(cloud(ps.clone()), &params).unwrap();
            assert!(out.field.iter().all(|v| v.is_finite()));
            // The lone coincident points have no direction and no volume: kept,
            // merged into one survivor (row 2500) that carries their area.
            let k = out
                .points
                .curve
                .iter()
                .position(|&c| c == 2500)
                .expect("row 2500 kept");
            assert_eq!(out.points.area[k], 500.0 * AREA);
            assert_eq!(out.field[k], Vec3::ZERO);
            assert!(!out.points.curve.contains(&2501));
        }

        // Only coincident points: weight without direction, not a volume: all kept.
        let out = filter(
            cloud(vec![Vec3::ONE; 3]),
            &FilterParams {
                thin_spacing: 0.0,
                ..exact(1.0)
            },
        )
        .unwrap();
        assert_eq!(out.stats.n_out, 3);
        assert!(out.field.iter().all(|&v| v == Vec3::ZERO));
    }

    #[test]
    fn symmetric_neighbourhood_cancels() {
        // 4000 point pairs mirrored through the centre, all within one R.
        let half = ball(4000, 1.0, 5);
        let mut ps = vec![Vec3::ZERO];
        for p in &half {
            ps.push(*p);
            ps.push(-*p);
        }
        let params = FilterParams {
            interior_threshold: 0.0,
            thin_spacing: 0.0,
            ..exact(2.0)
        };
        let out = filter(cloud(ps), &params).unwrap();
        assert_eq!(out.points.curve[0], 0);
        assert!(
            (out.field[0].length() as f64) < SYMMETRIC_TOLERANCE,
            "{}",
            out.field[0].length()
        );
        assert!(out.stats.mean_neighbours > 7000.0);
    }

    #[test]
    fn thousands_in_one_radius_huge_radius() {
        let ps = ball(3000, 1.0, 6);
        for r in [10.0, 1e30] {
            let out = filter(
                cloud(ps.clone()),
                &FilterParams {
                    radius: Some(r),
                    ..Default::default()
                },
            )
            .unwrap();
            assert!(
                out.stats
                    .warnings
                    .iter()
                    .any(|w| w.contains("bounding-box diagonal")),
                "{r}"
            );
            assert!(out.field.iter().all(|v| v.is_finite()));
            // Every point sees (almost) every other with w ≈ 1: each pushes away from the centroid,
            // |V| / W ≈ |p| · 3/4 for a uniform ball, so the core is interior and the rim kept.
            assert!(out.stats.n_interior > 0 && out.stats.n_out > 0);
            for (p, v) in out.points.p.iter().zip(&out.field) {
                if p.length() > 0.8 {
                    assert!(angle_deg(*p, *v) < 20.0);
                }
            }
        }
    }

    #[test]
    fn single_strand_is_kept_and_its_inner_points_are_degenerate() {
        let ps: Vec<Vec3> = (0..100)
            .map(|i| Vec3::new(0.3, i as f32 * 0.05 - 2.0, 0.7))
            .collect();
        let params = FilterParams {
            thin_spacing: 0.0,
            ..exact(0.5)
        };
        let out = filter(cloud(ps), &params).unwrap();
        assert_eq!(out.stats.n_out, 100, "a strand is a line, not a volume");
        let (n, n_degenerate) = normals(&out.field);
        // Points more than R from both ends see a symmetric neighbourhood.
        // Point i has min(i, 9) neighbours on either side (spacing R/10).
        assert_eq!(n_degenerate, 100 - 2 * 9);
        for i in 9..=90 {
            assert!(out.field[i].length() < DEGENERATE_FIELD_LENGTH);
        }
        assert!(n[0].dot(-Vec3::Y) > 0.999 && n[99].dot(Vec3::Y) > 0.999);
        // With the plain |V| test (volume_threshold 0) the strand's inside is dropped.
        let plain = FilterParams {
            volume_threshold: 0.0,
            ..params
        };
        let ps: Vec<Vec3> = (0..100)
            .map(|i| Vec3::new(0.3, i as f32 * 0.05 - 2.0, 0.7))
            .collect();
        assert!(filter(cloud(ps), &plain).unwrap().stats.n_out < 40);
    }

    #[test]
    fn uniform_ball_keeps_a_shell_with_outward_normals() {
        // ~400 neighbours per point within R = 1.5.
        let (radius, r) = (4.0, 1.5);
        let points = ball(8000, radius, 7);
        let n_deep = points.iter().filter(|p| p.length() < radius - r).count();
        let out = filter(cloud(points), &exact(r)).unwrap();
        let s = &out.stats;
        let mut angle_sum = 0.0;
        let mut n_kept_deep = 0;
        for (p, v) in out.points.p.iter().zip(&out.field) {
            n_kept_deep += (p.length() < radius - r) as usize;
            angle_sum += angle_deg(*p, *v);
        }
        // Noise (|V| / W ≈ 0.06 rms with 400 neighbours) could let a few deep points through.
        assert!(
            n_kept_deep * 100 < n_deep,
            "{n_kept_deep} of {n_deep} points deeper than R kept"
        );
        assert!(
            n_kept_deep * 50 < out.points.len(),
            "{n_kept_deep} of {} kept are deeper than R",
            out.points.len()
        );
        let mean = angle_sum / out.points.len() as f32;
        // Measured: 8.8°, no point deeper than R kept.
        assert!(mean < 10.0, "mean angle to the outward normal {mean}°");
        // The area of the interior points is dropped, not moved; the rest is kept exactly.
        assert!(s.area_interior > 0.0);
        assert_eq!(s.area_out, s.area_in - s.area_interior);

        // With the default speed-ups the shell and its normals hold too.
        let params = FilterParams {
            radius: Some(r),
            ..FilterParams::default()
        };
        let fast = filter(cloud(ball(8000, radius, 7)), &params).unwrap();
        assert!(fast.stats.n_evaluated * 3 < 8000, "{:?}", fast.stats);
        let n_fast_deep = fast
            .points
            .p
            .iter()
            .filter(|p| p.length() < radius - r)
            .count();
        let mean_fast = fast
            .points
            .p
            .iter()
            .zip(&fast.field)
            .map(|(p, v)| angle_deg(*p, *v))
            .sum::<f32>()
            / fast.points.len() as f32;
        assert!(
            n_fast_deep * 50 < fast.points.len() && mean_fast < 10.0,
            "{n_fast_deep} deep, {mean_fast}°"
        );
    }

    #[test]
    fn uniform_slab_keeps_its_faces() {
        let mut rng = Rng::new(8);
        // ~280 neighbours per point within R = 1.5.
        let ps: Vec<Vec3> = (0..12000)
            .map(|_| {
                (Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()) * 2.0 - 1.0)
                    * Vec3::new(5.0, 5.0, 3.0)
            })
            .collect();
        let out = filter(cloud(ps), &exact(1.5)).unwrap();
        let mut angles = Vec::new();
        let mut n_deep = 0;
        for (p, v) in out.points.p.iter().zip(&out.field) {
            if p.x.abs() < 3.5 && p.y.abs() < 3.5 {
                n_deep += (p.z.abs() < 3.0 - 1.5) as usize;
                angles.push(angle_deg(Vec3::Z * p.z.signum(), *v));
            }
        }
        let mean = angles.iter().sum::<f32>() / angles.len() as f32;
        // Measured: 10.6° over 598 points, none deeper than R.
        assert!(
            angles.len() > 300 && mean < 12.0,
            "{} points, mean angle {mean}°",
            angles.len()
        );
        assert!(
            n_deep * 50 < angles.len(),
            "{n_deep} of {} kept are deeper than R",
            angles.len()
        );
    }

    #[test]
    fn thinning_moves_area_exactly() {
        let points = cloud(ball(3000, 2.0, 9));
        let params = FilterParams {
            thin_spacing: 0.3,
            ..exact(1.0)
        };
        let out = filter(points.clone(), &params).unwrap();
        let s = &out.stats;
        assert!(s.n_thinned > 100, "{s:?}");
        assert_eq!(s.n_in, s.n_interior + s.n_thinned + s.n_out);
        assert_eq!(s.area_out, s.area_in - s.area_interior);
        assert_eq!(s.area_out, (s.n_thinned + s.n_out) as f64 * AREA as f64);
        // Survivors are at least thin_spacing · R apart.
        let index = PointIndex::new(&out.points.p);
        for p in &out.points.p {
            assert_eq!(index.within(*p, 0.3 * 0.3 * 0.999).len(), 1);
        }
        // Without thinning, the same points are kept or dropped.
        let unthinned = filter(
            points,
            &FilterParams {
                thin_spacing: 0.0,
                ..params
            },
        )
        .unwrap();
        assert_eq!(unthinned.stats.n_out, s.n_out + s.n_thinned);
    }

    #[test]
    fn offset_and_scale_give_the_same_result() {
        // Coordinates on a 1/64 grid: exact in f32 at 1e5 + x too.
        let ps: Vec<Vec3> = small_groom()
            .p
            .iter()
            .map(|p| (*p * 64.0).round() / 64.0)
            .collect();
        let params = FilterParams {
            radius: Some(0.5),
            ..Default::default()
        };
        let base = filter(cloud(ps.clone()), &params).unwrap();
        assert!(base.stats.n_interior > 0 && base.stats.n_out > 0);

        let offset = Vec3::splat(1e5);
        let shifted = filter(cloud(ps.iter().map(|p| *p + offset).collect()), &params).unwrap();
        assert_eq!(shifted.points.curve, base.points.curve);
        assert_eq!(shifted.field, base.field);
        assert_eq!(shifted.points.area, base.points.area);

        // Scaled: the greedy choices (evaluation subset, thinning) can flip on
        // rounding, a point moving across a grid cell's boundary changes the
        // order they are made in, so compare exact runs without thinning
        // for the keep/drop decisions and the field, and the thinned counts
        // apart.
        let scale = 1e-4;
        let thinned = |params: &FilterParams, scale: f32| {
            let scaled_params = FilterParams {
                radius: Some(0.5 * scale),
                ..params.clone()
            };
            filter(cloud(ps.iter().map(|p| *p * scale).collect()), &scaled_params)
                .unwrap()
                .stats
        };
        let (a, b) = (thinned(&params.exact(), 1.0), thinned(&params.exact(), scale));
        assert_eq!(a.n_interior + a.n_thinned + a.n_out, b.n_interior + b.n_thinned + b.n_out);
        assert!(a.n_out.abs_diff(b.n_out) * 1000 <= a.n_out, "kept {} vs {}", a.n_out, b.n_out);
        let params = FilterParams {
            thin_spacing: 0.0,
            ..params.exact()
        };
        let base = filter(cloud(ps.clone()), &params).unwrap();
        let scaled_params = FilterParams {
            radius: Some(0.5 * scale),
            ..params
        };
        let scaled = filter(
            cloud(ps.iter().map(|p| *p * scale).collect()),
            &scaled_params,
        )
        .unwrap();
        // Decisions may differ only for points within rounding of a threshold.
        let base_rows: std::collections::HashSet<u32> = base.points.curve.iter().copied().collect();
        let same = scaled
            .points
            .curve
            .iter()
            .filter(|c| base_rows.contains(c))
            .count();
        let differ = base.points.len() + scaled.points.len() - 2 * same;
        assert!(
            differ * 1000 <= base.points.len(),
            "{differ} of {} decisions differ",
            base.points.len()
        );
        let base_field: HashMap<u32, Vec3> = base
            .points
            .curve
            .iter()
            .copied()
            .zip(base.field.iter().copied())
            .collect();
        for (c, v) in scaled.points.curve.iter().zip(&scaled.field) {
            if let Some(b) = base_field.get(c) {
                assert!((*v - *b).length() < 1e-4, "row {c}: {v} vs {b}");
            }
        }
    }

    #[test]
    fn non_finite_rows_are_dropped_and_change_nothing_else() {
        let base_points = cloud(ball(2000, 2.0, 10));
        let mut points = base_points.clone();
        for (k, bad) in [
            Vec3::NAN,
            Vec3::new(0.0, f32::INFINITY, 0.0),
            Vec3::splat(f32::NEG_INFINITY),
        ]
        .into_iter()
        .enumerate()
        {
            points.p.insert(k * 500, bad);
            points.width.insert(k * 500, 0.01);
            points.area.insert(k * 500, 0.5);
            points.curve.insert(k * 500, u32::MAX);
        }
        for params in [
            exact(1.0),
            FilterParams {
                radius: None,
                ..FilterParams::default().exact()
            },
        ] {
            let with_nan = filter(points.clone(), &params).unwrap();
            let base = filter(base_points.clone(), &params).unwrap();
            assert_eq!(with_nan.stats.n_non_finite, 3);
            assert_eq!(with_nan.stats.area_non_finite, 1.5);
            assert_eq!(with_nan.points.curve, base.points.curve);
            assert_eq!(with_nan.field, base.field);
            assert!(with_nan.points.p.iter().all(|p| p.is_finite()));
        }
    }

    /// A block of hair clumps side by side: 8 × 6 bundles of radius 0.25,
    /// centres 0.6 apart, 16 straight strands each along x, 4 long, points
    /// 0.05 apart (61,440 points).
    fn clump_block() -> Vec<Vec3> {
        let mut rng = Rng::new(12);
        let mut ps = Vec::new();
        for iy in 0..8 {
            for iz in 0..6 {
                let centre = Vec3::new(0.0, iy as f32 * 0.6, iz as f32 * 0.6);
                for _ in 0..16 {
                    let o = rng.in_ball() * Vec3::new(0.0, 0.25, 0.25);
                    let phase = rng.next_f32() * 0.05;
                    ps.extend((0..80).map(|k| centre + o + Vec3::X * (k as f32 * 0.05 + phase)));
                }
            }
        }
        ps
    }

    #[test]
    fn smaller_radius_keeps_more_of_a_clumped_groom() {
        // Figure 3 of the poster: a radius smaller than a clump keeps the grooves
        // between clumps; a larger one sees one mass and keeps its outside only.
        let ps = clump_block();
        let mut kept = Vec::new();
        for r in [0.2, 0.6] {
            let params = FilterParams {
                radius: Some(r),
                thin_spacing: 0.0,
                ..FilterParams::default()
            };
            let out = filter(cloud(ps.clone()), &params).unwrap();
            kept.push(out);
        }
        let n: Vec<usize> = kept.iter().map(|o| o.stats.n_out).collect();
        assert!(n[0] > n[1] * 3 / 2, "{n:?}");
        // The clump surfaces facing an inner groove (y = 2.1, between clump
        // centres y = 1.8 and 2.4; z and x away from the block's faces and the
        // strand ends) are kept with the small radius only.
        let in_groove =
            |p: &Vec3| (p.y - 2.1).abs() < 0.15 && p.z > 1.0 && p.z < 2.0 && p.x > 1.0 && p.x < 3.0;
        let grooves: Vec<usize> = kept
            .iter()
            .map(|o| o.points.p.iter().filter(|p| in_groove(p)).count())
            .collect();
        assert!(
            grooves[0] > 50 && grooves[0] > 4 * grooves[1],
            "{grooves:?}, kept {n:?}"
        );
    }

    #[test]
    fn default_radius_on_a_groom() {
        let out = filter(small_groom(), &FilterParams::default()).unwrap();
        let s = &out.stats;
        assert!(s.radius_is_default);
        assert!(s.radius > 0.1 && s.radius < 2.0, "{s:?}");
        assert!(s.n_interior > 0 && s.n_out > 0, "{s:?}");
    }

    /// `n` bake-like points along an arc of radius 2 (spacing 0.02, `length`
    /// and `tangent` filled, as the bake does), in the plane z = `z`, turned
    /// by `angle` about z.
    fn arc_strand(n: usize, z: f32, angle: f32, curve: u32) -> HairPoints {
        let spacing = 0.02f32;
        let (sin, cos) = angle.sin_cos();
        let mut h = HairPoints::default();
        for i in 0..n {
            let t = i as f32 * spacing / 2.0;
            let (x, y) = (2.0 * t.cos(), 2.0 * t.sin());
            h.p.push(Vec3::new(cos * x - sin * y, sin * x + cos * y, z));
            h.tangent.push(Vec3::new(-(cos * t.sin() + sin * t.cos()), cos * t.cos() - sin * t.sin(), 0.0));
            h.length.push(spacing);
            h.width.push(0.005);
            h.area.push(0.005 * spacing);
            h.curve.push(curve);
            h.u.push(i as f32 / (n - 1) as f32);
        }
        h
    }

    fn concat(parts: Vec<HairPoints>) -> HairPoints {
        let mut all = HairPoints::default();
        for h in parts {
            all.append(h);
        }
        all
    }

    #[test]
    fn a_lone_strand_keeps_its_points_at_the_defaults() {
        let out = filter(arc_strand(475, 0.0, 0.0, 0), &FilterParams::default()).unwrap();
        let s = &out.stats;
        assert!(s.radius_is_default && s.sparse_thin_cap && s.sparse_weight == 1.0, "{s:?}");
        // R is the 1024-neighbour one (the median distance to the farthest
        // point); thinning merges only points closer than half the bake's
        // spacing.
        assert!(s.radius > 1.0, "{s:?}");
        assert!((s.thin_distance - 0.01).abs() < 1e-6, "{s:?}");
        assert_eq!(s.n_interior, 0);
        assert!(s.n_out * 10 >= 475 * 9, "{s:?}");
        // The user's R is taken as given (the old behaviour at this R).
        let set = filter(arc_strand(475, 0.0, 0.0, 0), &FilterParams { radius: Some(2.0), ..Default::default() }).unwrap();
        assert!(!set.stats.sparse_thin_cap && set.stats.n_out < 100, "{:?}", set.stats);
        assert!((set.stats.thin_distance - 0.2).abs() < 1e-6, "{:?}", set.stats);
    }

    #[test]
    fn a_few_curves_keep_their_points_at_the_defaults() {
        let curves: Vec<HairPoints> = (0..5)
            .map(|k| arc_strand(300, 0.05 * k as f32, 0.3 * k as f32, k))
            .collect();
        let out = filter(concat(curves), &FilterParams::default()).unwrap();
        let s = &out.stats;
        assert!(s.sparse_thin_cap, "{s:?}");
        assert!(s.n_out * 10 >= 1500 * 9, "{s:?}");
    }

    #[test]
    fn strands_without_length_use_the_nearest_neighbour_spacing() {
        // Without a `length` column the bake's spacing is the median
        // nearest-neighbour distance (0.02 along the arcs).
        let mut curves = concat((0..3).map(|k| arc_strand(400, 0.05 * k as f32, 0.3 * k as f32, k)).collect());
        curves.length.clear();
        curves.tangent.clear();
        let out = filter(curves, &FilterParams::default()).unwrap();
        let s = &out.stats;
        assert!(s.sparse_thin_cap && (s.thin_distance - 0.01).abs() < 1e-4, "{s:?}");
        assert!(s.n_out * 10 >= s.n_in * 9, "{s:?}");
    }

    #[test]
    fn a_groom_of_separate_strands_is_sparse_by_its_coverage() {
        // 40 hairs in 40 directions: 44% of the sampled neighbourhoods are
        // volumes at the 1024-neighbour radius (the volume-fraction rule
        // passes it, as the 600-curve test scene's 32%), but the hair covers
        // under 1% of a disc of that radius.
        let groom = clumped_groom(&Groom {
            n_hairs: 40,
            n_clumps: 40,
            ..Groom::default()
        });
        let frame = NormalisedFrame::of(groom.p.iter().copied());
        let xs: Vec<Vec3> = groom.p.iter().map(|&p| frame.to_unit(p)).collect();
        let sample: Vec<u32> = (0..xs.len() as u32).step_by(xs.len().div_ceil(DEFAULT_RADIUS_SAMPLES)).collect();
        let (mut d, grid) = kth_neighbour_distances(&xs, &sample, DEFAULT_RADIUS_NEIGHBOURS);
        assert!(!is_sparse(&xs, &sample, &grid, median(&mut d), 0.1));
        let out = filter(groom, &FilterParams::default()).unwrap();
        let s = &out.stats;
        assert!(s.coverage.unwrap() < SPARSE_COVERAGE.0, "{s:?}");
        assert!(s.sparse_thin_cap && s.sparse_weight == 1.0, "{s:?}");
        assert_eq!(s.n_interior, 0);
        assert!(s.n_out * 10 >= s.n_in * 9, "{s:?}");
        // R set by the user: no sparse rule, no coverage.
        let set = filter(
            clumped_groom(&Groom { n_hairs: 40, n_clumps: 40, ..Groom::default() }),
            &FilterParams { radius: Some(s.radius * 20.0), ..Default::default() },
        )
        .unwrap();
        assert!(!set.stats.sparse_thin_cap && set.stats.sparse_weight == 0.0 && set.stats.coverage.is_none());
        assert!(set.stats.n_out * 2 < s.n_in, "{:?}", set.stats);
    }

    /// `n` points 0.02 apart along a straight strand up from (x, 0, z), with
    /// `length` and `tangent` as the bake fills them.
    fn straight_strand(n: usize, x: f32, z: f32, curve: u32) -> HairPoints {
        let spacing = 0.02f32;
        let mut h = HairPoints::default();
        for i in 0..n {
            h.p.push(Vec3::new(x, i as f32 * spacing, z));
            h.tangent.push(Vec3::Y);
            h.length.push(spacing);
            h.width.push(0.002);
            h.area.push(0.002 * spacing);
            h.curve.push(curve);
            h.u.push(i as f32 / (n - 1) as f32);
        }
        h
    }

    #[test]
    fn a_few_close_strands_are_not_made_interior_by_the_cap() {
        // Four parallel strands 4 spacings apart (2 × 2): lines at R₁₀₂₄.
        // (R capped at 5 spacings, as a first version of the sparse rule had
        // it, made them a volume where |V| ≈ 0 by symmetry and dropped 97%
        // of such a bundle as interior.)
        let strands = (0..4).map(|k| straight_strand(300, 0.08 * (k % 2) as f32, 0.08 * (k / 2) as f32, k)).collect();
        let out = filter(concat(strands), &FilterParams::default()).unwrap();
        let s = &out.stats;
        assert!(s.sparse_thin_cap && s.sparse_weight == 1.0 && (s.thin_distance - 0.01).abs() < 1e-6, "{s:?}");
        assert_eq!(s.n_interior, 0, "{s:?}");
        assert!(s.n_out * 10 >= s.n_in * 9, "{s:?}");
    }

    #[test]
    fn a_groom_in_the_coverage_band_gets_a_radius_in_between() {
        // The same groom with its area scaled so that its coverage is the
        // band's geometric middle: sparse weight 1/2, the same R, the
        // thinning distance halfway (in log) between the volume's and the
        // sparse cloud's, fewer interior points than as a volume.
        let groom = small_groom();
        let dense = filter(groom.clone(), &FilterParams::default()).unwrap().stats;
        let target = (SPARSE_COVERAGE.0 * SPARSE_COVERAGE.1).sqrt();
        let k = (target / dense.coverage.unwrap()) as f32;
        let mut thin = groom.clone();
        thin.area.iter_mut().for_each(|a| *a *= k);
        let mid = filter(thin.clone(), &FilterParams::default()).unwrap().stats;
        assert!((mid.sparse_weight - 0.5).abs() < 1e-3, "{mid:?}");
        assert!(mid.sparse_thin_cap && mid.thin_distance < 0.8 * dense.thin_distance, "{mid:?} {dense:?}");
        thin.area.iter_mut().for_each(|a| *a *= 0.5);
        let sparse = filter(thin, &FilterParams::default()).unwrap().stats;
        assert!(sparse.sparse_weight == 1.0 && sparse.thin_distance < 0.8 * mid.thin_distance, "{sparse:?}");
        assert!(dense.radius == mid.radius && mid.radius == sparse.radius);
        let geometric = (dense.thin_distance as f64 * sparse.thin_distance as f64).sqrt();
        assert!((mid.thin_distance as f64 / geometric - 1.0).abs() < 0.01, "{mid:?} {geometric}");
        assert!(sparse.n_interior == 0 && mid.n_interior < dense.n_interior, "{sparse:?} {mid:?} {dense:?}");
    }

    #[test]
    fn the_coverage_weight_is_continuous_and_monotone() {
        let (lo, hi) = SPARSE_COVERAGE;
        assert_eq!(coverage_weight(0.0), 1.0);
        assert_eq!(coverage_weight(lo), 1.0);
        assert_eq!(coverage_weight(hi), 0.0);
        assert_eq!(coverage_weight(1.0), 0.0);
        assert_eq!(coverage_weight(f64::NAN), 1.0);
        let mut last = 1.0;
        for i in 0..=1000 {
            let c = lo + (hi - lo) * i as f64 / 1000.0;
            let t = coverage_weight(c);
            assert!(t <= last && last - t < 2e-3, "{c} {t} {last}");
            last = t;
        }
        assert!((coverage_weight((lo * hi).sqrt()) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn a_dense_groom_keeps_the_neighbour_count_radius() {
        // The default R of a dense groom is the median 1024th-neighbour
        // distance over every `stride`-th point, as a kd-tree finds it.
        let groom = small_groom();
        let out = filter(groom.clone(), &FilterParams::default()).unwrap();
        assert!(!out.stats.sparse_thin_cap && out.stats.sparse_weight == 0.0, "{:?}", out.stats);
        assert!(out.stats.coverage.unwrap() > SPARSE_COVERAGE.1, "{:?}", out.stats);
        let frame = NormalisedFrame::of(groom.p.iter().copied());
        let xs: Vec<Vec3> = groom.p.iter().map(|&p| frame.to_unit(p)).collect();
        let index = PointIndex::new(&xs);
        let stride = xs.len().div_ceil(DEFAULT_RADIUS_SAMPLES);
        let mut d: Vec<f64> = (0..xs.len())
            .step_by(stride)
            .map(|c| (index.nearest_n(xs[c], DEFAULT_RADIUS_NEIGHBOURS + 1).last().unwrap().1 as f64).sqrt())
            .collect();
        let want = (median(&mut d) * frame.scale) as f32;
        assert_eq!(out.stats.radius, want);
    }

    #[test]
    fn thread_count_does_not_change_the_output() {
        let groom = small_groom();
        // An explicit radius (~200 neighbours) keeps the debug-build test short.
        let radius = Some(0.3);
        let run = |threads: usize, params: &FilterParams| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| filter(groom.clone(), params).unwrap())
        };
        let fast = FilterParams {
            radius,
            neighbour_fraction: 0.5,
            ..FilterParams::default()
        };
        for params in [fast.clone(), fast.exact()] {
            let one = run(1, &params);
            let two = run(2, &params);
            assert!(one.stats.n_out > 0);
            assert_eq!(one, two);
        }
    }

    /// The field over every neighbour (no sampling) at radius `rn`, queried
    /// within `query_radius`.
    fn exact_field<'a>(xs: &'a [Vec3], rows: &'a [u32], grid: &'a CellGrid, rn: f64, gradients: bool, query_radius: f64) -> FieldContext<'a> {
        FieldContext { xs, rows, grid, inv_rn: 1.0 / rn, inv_rn_sq: 1.0 / (rn * rn), gradients, query_radius, fraction: 1.0, seed: 0 }
    }

    /// Every instruction set of the pair loop this CPU has.
    fn simd_levels() -> Vec<Simd> {
        let best = simd_level();
        let mut levels = vec![Simd::Baseline];
        if best == Simd::Avx512 {
            levels.push(Simd::Avx2);
        }
        if best != Simd::Baseline {
            levels.push(best);
        }
        levels
    }

    #[test]
    fn vector_and_baseline_field_sums_are_identical() {
        // On a CPU without AVX2 every call takes the baseline path.
        let xs = crate::spatial::tests::random_points(3000, 21);
        let rows: Vec<u32> = (0..xs.len() as u32).collect();
        let rn = 0.5;
        let grid = CellGrid::new(&xs, &rows, rn / FIELD_CELLS_PER_RADIUS);
        for gradients in [false, true] {
            let ctx = exact_field(&xs, &rows, &grid, rn, gradients, rn);
            let mut runs = Vec::new();
            for x in xs.iter().step_by(7) {
                let a = ctx.all_pushes(x.as_dvec3(), Simd::Baseline, &mut runs);
                assert!(a.n_neighbours > 20);
                for simd in simd_levels() {
                    let b = ctx.all_pushes(x.as_dvec3(), simd, &mut runs);
                    assert_eq!(format!("{a:?}"), format!("{b:?}"), "{simd:?}");
                }
            }
        }
    }

    #[test]
    fn skipping_pairs_beyond_the_radius_changes_no_bit() {
        // A query radius far above R: most groups of four pairs in a run are
        // all beyond R and skipped.
        let xs = crate::spatial::tests::random_points(4000, 23);
        let rows: Vec<u32> = (0..xs.len() as u32).collect();
        let rn = 0.3;
        let grid = CellGrid::new(&xs, &rows, rn / FIELD_CELLS_PER_RADIUS);
        for (gradients, reach) in [(false, 1.0), (true, 1.0), (true, 3.0)] {
            let ctx = exact_field(&xs, &rows, &grid, rn, gradients, rn * reach);
            let mut runs = Vec::new();
            for x in xs.iter().step_by(5) {
                let a = ctx.all_pushes_unskipped(x.as_dvec3(), &mut runs);
                for simd in simd_levels() {
                    let b = ctx.all_pushes(x.as_dvec3(), simd, &mut runs);
                    assert!(a.n_neighbours > 5, "{a:?}");
                    assert_eq!(format!("{a:?}"), format!("{b:?}"));
                }
            }
        }
    }

    #[test]
    fn speed_ups_off_are_exact() {
        let groom = small_groom();
        let params = FilterParams {
            radius: Some(0.5),
            ..FilterParams::default()
        };
        let exact = filter(groom.clone(), &params.exact()).unwrap();
        assert_eq!(exact.stats.n_evaluated, groom.len());
        // An eval spacing below every point distance evaluates every point: the
        // interpolation path must hand back the exact samples.
        let tiny = FilterParams {
            eval_spacing: 1e-7,
            ..params.exact()
        };
        let out = filter(groom.clone(), &tiny).unwrap();
        assert_eq!(out.stats.n_evaluated, groom.len());
        assert_eq!(
            (out.points, out.field),
            (exact.points.clone(), exact.field.clone())
        );
        // With the speed-ups on, fewer points are evaluated and normals stay close.
        let fast = filter(groom, &params).unwrap();
        assert!(
            fast.stats.n_evaluated * 3 < exact.stats.n_evaluated,
            "{:?}",
            fast.stats
        );
        let exact_field: HashMap<(u32, u32), Vec3> = exact
            .points
            .curve
            .iter()
            .zip(&exact.points.u)
            .map(|(c, u)| (*c, u.to_bits()))
            .zip(exact.field.iter().copied())
            .collect();
        let mut angles = Vec::new();
        for ((c, u), v) in fast
            .points
            .curve
            .iter()
            .zip(&fast.points.u)
            .zip(&fast.field)
        {
            if let Some(e) = exact_field.get(&(*c, u.to_bits())) {
                angles.push(angle_deg(*e, *v));
            }
        }
        let mean = angles.iter().sum::<f32>() / angles.len() as f32;
        assert!(mean < 5.0, "mean normal angle {mean}°");
    }

    #[test]
    fn neighbour_sampling_is_unbiased_in_weight() {
        // Per-shell reweighting keeps W close to the exact W.
        let points = cloud(ball(6000, 2.0, 11));
        let base = FilterParams {
            interior_threshold: 0.0,
            thin_spacing: 0.0,
            ..exact(1.0)
        };
        let e = filter(points.clone(), &base).unwrap();
        let h = filter(
            points,
            &FilterParams {
                neighbour_fraction: 0.5,
                ..base
            },
        )
        .unwrap();
        assert_eq!(e.stats.n_out, h.stats.n_out);
        let mean_len = |f: &[Vec3]| f.iter().map(|v| v.length()).sum::<f32>() / f.len() as f32;
        assert!((mean_len(&e.field) - mean_len(&h.field)).abs() < 0.05);
        // Where the exact field has a direction, the sampled one keeps it.
        let angles: Vec<f32> = e
            .field
            .iter()
            .zip(&h.field)
            .filter(|(a, _)| a.length() > 0.2)
            .map(|(a, b)| angle_deg(*a, *b))
            .collect();
        let mean_angle = angles.iter().sum::<f32>() / angles.len() as f32;
        assert!(
            angles.len() > 500 && mean_angle < 10.0,
            "{} points, {mean_angle}°",
            angles.len()
        );
        assert_ne!(e.field, h.field);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        #[test]
        fn random_clouds_never_give_nan_normals(
            coords in proptest::collection::vec((-3i32..3, -3i32..3, -3i32..3, 0u8..4), 1..80),
            radius in 0.05f32..5.0,
            eval_spacing in proptest::prop_oneof![proptest::strategy::Just(0.0f32), 0.1f32..1.0],
            neighbour_fraction in 0.1f32..=1.0,
            thin_spacing in 0.0f32..0.5,
        ) {
            // Small integer lattice with repeats: coincident and collinear points are common.
            let ps: Vec<Vec3> = coords.iter().map(|&(x, y, z, s)| Vec3::new(x as f32, y as f32, z as f32) * (0.25 * s as f32 + 0.1)).collect();
            let params = FilterParams { radius: Some(radius), eval_spacing, neighbour_fraction, thin_spacing, ..Default::default() };
            let out = filter(cloud(ps), &params).unwrap();
            let (n, _) = normals(&out.field);
            proptest::prop_assert_eq!(n.len(), out.points.len());
            for n in n {
                proptest::prop_assert!(n.is_finite() && (n.length() - 1.0).abs() < 1e-5);
            }
            proptest::prop_assert!(out.field.iter().all(|v| v.is_finite() && v.length() <= 1.0 + 1e-5));
        }
    }
}
