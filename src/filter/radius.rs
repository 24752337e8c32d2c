//! The radius R and the spacings derived from it.
//!
//! [`scales`] takes R as set, or derives it from the cloud
//! ([`FilterParams::radius`]): the median distance to the 1024th neighbour
//! over a sample of the points ([`DEFAULT_RADIUS_NEIGHBOURS`]), at least 10
//! median hair widths, and the sparse-cloud rule (the hair's coverage at
//! that R, [`SPARSE_COVERAGE`], and the share of volume neighbourhoods,
//! [`SPARSE_VOLUME_FRACTION`]), which lowers the interior threshold and the
//! thinning distance of a cloud whose strands hide nothing.

use super::field::{smallest_direction_eigenvalue, simd_level, FieldContext, INTERPOLATION_REACH, QUERY_RADIUS_CAP};
use super::grid::CellGrid;
use super::{Cloud, FilterParams, FilterStats};
use crate::spatial::distance_sq;
use crate::types::HairPoints;
use glam::Vec3;
use rayon::prelude::*;

/// Neighbour count the default radius aims at: the median distance to the
/// 1024th nearest neighbour. The poster averages "amongst thousands of
/// points"; with ~1000 the interior test's noise on |V| / W in a uniform random
/// cloud (≈ 1.28 / √N) is 0.04, far under the default `interior_threshold`,
/// and the field is smooth enough for the `eval_spacing` speed-up (with ~130
/// neighbours the field follows single strands and the speed-ups do not pay;
/// see `docs/experiments/filter.md`).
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
/// on the grooms of `docs/experiments/filter.md` (the rest search again from twice as far).
const DEFAULT_RADIUS_REACH: f64 = 1.25;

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

/// R and the distances derived from it, for one run of the filter.
pub(super) struct Scales {
    /// R, scene units.
    pub(super) radius: f64,
    /// R in normalised units.
    pub(super) rn: f64,
    /// Reach of the field's neighbour search, normalised units: R, capped at
    /// [`QUERY_RADIUS_CAP`], a little enlarged for rounding.
    pub(super) query_radius: f64,
    /// Points closer than this (normalised units) to a kept point are merged
    /// into it: `thin_spacing` · R, or less for a sparse cloud.
    pub(super) thin_distance: f64,
    /// Spacing of the evaluation subset, normalised units.
    pub(super) eval_spacing: f64,
    /// Whether the field is evaluated on a subset and interpolated.
    pub(super) use_subset: bool,
    /// Reach of the interpolation, normalised units: every point has its
    /// survivor closer than `eval_spacing`, so within the 27 cells of side
    /// `reach` around it.
    pub(super) reach: f64,
    /// |V| / W below which a point is interior: `interior_threshold`, lowered
    /// for a sparse cloud (which hides nothing, see `FilterParams::radius`).
    pub(super) interior_threshold: f64,
}

/// The radius step: R (as set, or the default from the cloud and the
/// sparse-cloud rule) and the spacings that are fractions of it. Fills the
/// stats' radius, sparse-cloud and thinning fields; warns when R exceeds
/// the cloud.
pub(super) fn scales(points: &HairPoints, cloud: &Cloud, params: &FilterParams, stats: &mut FilterStats) -> Scales {
    let (xs, frame) = (&cloud.xs[..], &cloud.frame);
    // Thinning distance for a sparse cloud, scene units.
    let mut sparse_thin = None;
    let radius = match params.radius {
        Some(r) => r as f64,
        None => {
            stats.radius_is_default = true;
            let d = default_radius(points, &cloud.rows, xs, frame.scale, params);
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
    Scales {
        radius,
        rn,
        query_radius: rn.min(QUERY_RADIUS_CAP) * (1.0 + 1e-5),
        thin_distance,
        eval_spacing,
        use_subset: params.eval_spacing > 0.0 && xs.len() > 1,
        reach: INTERPOLATION_REACH * eval_spacing,
        interior_threshold: params.interior_threshold as f64 * (1.0 - stats.sparse_weight),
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

#[cfg(test)]
mod tests {
    use super::super::NormalisedFrame;
    use super::*;
    use crate::filter::filter;
    use crate::filter::synthetic::{clumped_groom, Groom};
    use crate::filter::testing::small_groom;
    use crate::spatial::PointIndex;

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
}
