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
//!   spacing R/4, against 1° for this; `docs/experiments/filter.md`). The second moment M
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
//! at the first survivor in reach (`docs/experiments/filter.md`, "Speed" and "At
//! production size").
//!
//! ## Layout
//!
//! [`filter`] runs the steps in order, each a function of this module or
//! of one beside it: `prepare` (finite rows, normalised positions) →
//! `radius.rs` (R, the sparse-cloud rule, the spacings) → `field.rs` (the
//! sums at the evaluated points) → `field.rs` again (the interpolation to
//! every other point, each point's sums decided by `Decision::of`) →
//! `cull` (the interior points counted) → `thin` (`merge.rs`: the
//! greedy merge of the surface points) → `split_rows` (kept and dropped
//! rows, area moved) → `count_output`. The interpolation comes before the
//! cull because the interior test of a point that was not evaluated reads
//! its interpolated sums. `grid.rs` is the cell grid of the neighbour
//! searches, `lanes_x86.rs` the pair loop in AVX registers.

// `!(x > y)` comparisons are deliberate: they also reject NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

mod field;
mod grid;
#[cfg(target_arch = "x86_64")]
mod lanes_x86;
mod merge;
mod radius;
pub mod synthetic;
#[cfg(test)]
mod testing;

pub use field::{falloff, soft_object, N_SHELLS, SYMMETRIC_TOLERANCE};
pub use radius::{
    DEFAULT_RADIUS_MIN_WIDTHS, DEFAULT_RADIUS_NEIGHBOURS, SPARSE_COVERAGE, SPARSE_THIN_FRACTION, SPARSE_VOLUME_FRACTION,
};

use crate::types::HairPoints;
use field::{Field, Sample};
use glam::{DVec3, Vec3};
use radius::Scales;
use serde::{Deserialize, Serialize};
use std::fmt;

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
    /// chosen from the sweep in `docs/experiments/filter.md`).
    pub eval_spacing: f32,
    /// Fraction of the neighbours summed per distance shell, reweighted
    /// (in (0, 1]; 1 = exact; default 1: on the sweep in `docs/experiments/filter.md` it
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
pub fn filter(points: HairPoints, params: &FilterParams) -> Result<FilterOutput, FilterError> {
    validate(&points, params)?;
    let mut stats = FilterStats::default();
    let cloud = prepare(&points, &mut stats);
    let scales = radius::scales(&points, &cloud, params, &mut stats);
    // The field's grids and sums are dropped once every point is decided.
    let decided = {
        let field = Field::evaluate(&cloud, &scales, params, &mut stats);
        field.interpolate(&cloud, &scales, params, |s| Decision::of(s, &scales, params))
    };
    cull(&points, &cloud, &decided, &mut stats);
    let thinning = thin(&cloud, &decided, &scales, params);
    let (kept, field, occluders) = split_rows(points, &cloud, &decided, &thinning);
    count_output(&mut stats, &kept, &field, &thinning);
    Ok(FilterOutput {
        points: kept,
        field,
        occluders,
        stats,
    })
}

/// The finite rows of the input, their positions normalised (see "Numerics"
/// in the [module documentation](self)).
struct Cloud {
    /// Input row of each compact point (finite rows, in input order).
    rows: Vec<u32>,
    /// Normalised position of each compact point, in [−1, 1]³.
    xs: Vec<Vec3>,
    frame: NormalisedFrame,
}

/// The first step: counts and areas in, the finite rows and their
/// normalised positions.
fn prepare(points: &HairPoints, stats: &mut FilterStats) -> Cloud {
    let n_in = points.len();
    stats.n_in = n_in;
    stats.area_in = points
        .area
        .iter()
        .map(|&a| a as f64)
        .fold(0.0, |t, a| t + a);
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
    Cloud { rows, xs, frame }
}

/// What the field says about one compact point.
#[derive(Clone, Copy, Debug, Default)]
struct Decision {
    /// Inside the hair volume (`FilterParams::interior_threshold`,
    /// `volume_threshold`): dropped before the GI.
    interior: bool,
    /// V / W, of length at most 1: the normal's direction.
    field: Vec3,
}

impl Decision {
    fn of(s: &Sample, scales: &Scales, params: &FilterParams) -> Decision {
        Decision {
            interior: s.is_interior(scales.interior_threshold, params.volume_threshold as f64),
            field: s.normalised_field(),
        }
    }
}

/// The cull step: the interior points (decided per point with its field)
/// counted, and their area, which is dropped, not moved.
fn cull(points: &HairPoints, cloud: &Cloud, decided: &[Decision], stats: &mut FilterStats) {
    stats.n_interior = decided.iter().filter(|d| d.interior).count();
    stats.area_interior = decided
        .iter()
        .zip(&cloud.rows)
        .filter(|(d, _)| d.interior)
        .map(|(_, &r)| points.area[r as usize] as f64)
        .fold(0.0, |t, a| t + a);
}

/// The surface points and the survivor each was merged into.
struct Thinning {
    /// Compact indices of the points not interior, in order.
    surface: Vec<u32>,
    /// Per compact point, its survivor (itself if kept or interior).
    survivor: Vec<u32>,
}

/// The thin step: the surface points merged greedily, in row order, into
/// survivors at least the thinning distance apart (none with
/// `thin_spacing` 0).
fn thin(cloud: &Cloud, decided: &[Decision], scales: &Scales, params: &FilterParams) -> Thinning {
    let xs = &cloud.xs;
    let all: Vec<u32> = (0..xs.len() as u32).collect();
    let surface: Vec<u32> = (0..xs.len() as u32)
        .filter(|&c| !decided[c as usize].interior)
        .collect();
    let survivor = if params.thin_spacing > 0.0 {
        let mut survivor = all;
        let merged = merge::greedy_merge(xs, &surface, scales.thin_distance);
        for (&c, &m) in surface.iter().zip(&merged) {
            survivor[c as usize] = m;
        }
        survivor
    } else {
        all
    };
    Thinning { surface, survivor }
}

/// The kept rows (each survivor with the area of the points merged into
/// it; `own_area` its own), their fields, and the dropped rows (interior
/// and thinned, each with its own area), both in input order.
fn split_rows(mut points: HairPoints, cloud: &Cloud, decided: &[Decision], thinning: &Thinning) -> (HairPoints, Vec<Vec3>, HairPoints) {
    let (rows, n_in) = (&cloud.rows, points.len());
    let Thinning { surface, survivor } = thinning;
    let mut area_sum = vec![0.0f64; cloud.xs.len()];
    for &c in surface {
        area_sum[survivor[c as usize] as usize] += points.area[rows[c as usize] as usize] as f64;
    }
    let mut dropped = vec![false; n_in];
    for (c, d) in decided.iter().enumerate() {
        dropped[rows[c] as usize] = d.interior;
    }
    let mut keep = vec![false; n_in];
    let mut field = Vec::new();
    points.own_area = points.area.clone();
    for &c in surface {
        let row = rows[c as usize] as usize;
        if survivor[c as usize] == c {
            keep[row] = true;
            points.area[row] = area_sum[c as usize] as f32;
            field.push(decided[c as usize].field);
        } else {
            dropped[row] = true;
        }
    }
    // `points.area` was overwritten for survivors only; dropped rows keep theirs.
    let (mut occluders, kept) = rayon::join(|| points.select_rows(&dropped), || points.select_rows(&keep));
    occluders.normal.clear();
    occluders.own_area.clear();
    (kept, field, occluders)
}

/// The last step: counts and area out.
fn count_output(stats: &mut FilterStats, kept: &HairPoints, field: &[Vec3], thinning: &Thinning) {
    stats.n_out = field.len();
    stats.n_thinned = thinning.surface.len() - stats.n_out;
    stats.area_out = kept
        .area
        .iter()
        .map(|&a| a as f64)
        .fold(0.0, |t, a| t + a);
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

#[cfg(test)]
mod tests {
    use super::synthetic::Rng;
    use super::testing::{angle_deg, ball, cloud, exact, small_groom, AREA};
    use super::*;
    use crate::normals::{normals, DEGENERATE_FIELD_LENGTH};
    use crate::spatial::PointIndex;
    use std::collections::HashMap;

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
