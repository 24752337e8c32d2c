//! The field: the pushes summed at a point, exactly or interpolated.
//!
//! [`Field::evaluate`] sums V, W and the directions' second moment M (and,
//! for the `eval_spacing` speed-up, the derivatives of V and W) at every
//! point, or at the evaluation subset only ([`super::merge`]); the pair
//! loop is [`FieldContext::sum_run`] (`lanes_x86.rs` in AVX registers).
//! [`Field::interpolate`] then gives every other point the kernel-weighted
//! first-order Taylor estimates of the evaluated points around it. See the
//! [filter's documentation](super) for the method.

#[cfg(target_arch = "x86_64")]
use super::lanes_x86;
use super::grid::CellGrid;
use super::merge::evaluation_subset;
use super::radius::Scales;
use super::{Cloud, FilterParams, FilterStats};
use glam::{DVec3, Vec3};
use rayon::prelude::*;
use std::ops::Range;

/// Pairs summed side by side in the field's inner loop (separate sums).
pub(super) const LANES: usize = 4;

/// Instruction set of the field's inner loop.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Simd {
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

pub(super) fn simd_level() -> Simd {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512vl") {
            return Simd::Avx512;
        }
        return Simd::Avx2;
    }
    Simd::Baseline
}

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
pub(super) const QUERY_RADIUS_CAP: f64 = 4.0;

/// Interpolation reach of the `eval_spacing` speed-up, in eval spacings.
pub(super) const INTERPOLATION_REACH: f64 = 1.5;

/// Mean neighbour count below which the stats carry a noise warning.
const FEW_NEIGHBOURS: f64 = 20.0;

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

/// What the field step leaves for the interpolation: the sums at the
/// evaluated points and the grids they were found in.
pub(super) struct Field {
    /// Every compact point, in cells of side R / [`FIELD_CELLS_PER_RADIUS`].
    grid: CellGrid,
    /// With the `eval_spacing` speed-up: the evaluated points and the grid
    /// of the interpolation's targets.
    subset: Option<Subset>,
    /// The sums per evaluated point (in the order of `Subset::evaluated`),
    /// or per compact point without the speed-up.
    samples: Vec<Sample>,
}

/// The evaluation subset and the interpolation's targets.
struct Subset {
    /// Compact indices, in row order, at least `eval_spacing` · R apart.
    evaluated: Vec<u32>,
    /// Every compact point, in cells of the interpolation's reach.
    targets: CellGrid,
}

impl Field {
    /// The field step: the sums at every point, or at the evaluation subset
    /// (with their derivatives) when `scales.use_subset`. Sets the stats'
    /// evaluated count and mean neighbour count, and warns when that is low.
    pub(super) fn evaluate(cloud: &Cloud, scales: &Scales, params: &FilterParams, stats: &mut FilterStats) -> Field {
        let xs = &cloud.xs[..];
        let all: Vec<u32> = (0..xs.len() as u32).collect();
        let field_grid = || CellGrid::new(xs, &all, scales.query_radius / FIELD_CELLS_PER_RADIUS);
        // The evaluation subset (a sequential merge) is chosen while the grids
        // of the field and of the interpolation's targets are built beside it.
        let (evaluated, (grid, targets)) = if scales.use_subset {
            rayon::join(
                || evaluation_subset(xs, &all, scales.eval_spacing),
                || rayon::join(field_grid, || Some(CellGrid::new(xs, &all, scales.reach))),
            )
        } else {
            (Vec::new(), (field_grid(), None))
        };
        let ctx = context(cloud, &grid, scales, params, targets.is_some());
        let samples: Vec<Sample> = if targets.is_some() {
            evaluated
                .par_iter()
                .map_init(Vec::new, |buf, &c| ctx.field_at(c, buf))
                .collect()
        } else {
            (0..xs.len() as u32)
                .into_par_iter()
                .map_init(Vec::new, |buf, c| ctx.field_at(c, buf))
                .collect()
        };
        stats.n_evaluated = samples.len();
        stats.mean_neighbours = mean_neighbours(&samples);
        if stats.n_evaluated > 0 && stats.mean_neighbours < FEW_NEIGHBOURS {
            stats.warnings.push(format!(
                "only {:.1} neighbours per point within the filter radius {}: the interior test \
                 is noisy; a larger radius averages more points",
                stats.mean_neighbours, scales.radius
            ));
        }
        let subset = targets.map(|targets| Subset { evaluated, targets });
        Field { grid, subset, samples }
    }

    /// The interpolation step: `decide` applied to each compact point's
    /// sums, in compact order. An evaluated point has its own; any other
    /// point the average of the first-order Taylor estimates of the
    /// evaluated points within the interpolation's reach, weighted by the
    /// (1 − r²)³ kernel ([`soft_object`]); M is averaged plainly.
    pub(super) fn interpolate<T: Copy + Default + Send>(
        &self,
        cloud: &Cloud,
        scales: &Scales,
        params: &FilterParams,
        decide: impl Fn(&Sample) -> T + Send + Sync,
    ) -> Vec<T> {
        let Some(Subset { evaluated, targets }) = &self.subset else {
            return self.samples.par_iter().map(decide).collect();
        };
        let xs = &cloud.xs[..];
        let ctx = &context(cloud, &self.grid, scales, params, true);
        let evaluated_samples = &self.samples;
        let reach = scales.reach;
        let mut slot = vec![u32::MAX; xs.len()];
        for (k, &c) in evaluated.iter().enumerate() {
            slot[c as usize] = k as u32;
        }
        let inv_reach_sq = 1.0 / (reach * reach);
        let sources = CellGrid::new(xs, evaluated, reach);
        // Per item of `targets`, in parallel; each thread keeps the evaluated
        // points around the cell of its last item (items come cell by cell).
        let by_item: Vec<T> = (0..targets.items.len())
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
        let mut decided = vec![T::default(); xs.len()];
        for (&c, d) in targets.items.iter().zip(by_item) {
            decided[c as usize] = d;
        }
        decided
    }
}

/// The field's reader at R (`scales.rn`), over `grid`.
fn context<'a>(cloud: &'a Cloud, grid: &'a CellGrid, scales: &Scales, params: &FilterParams, gradients: bool) -> FieldContext<'a> {
    FieldContext {
        xs: &cloud.xs,
        rows: &cloud.rows,
        grid,
        inv_rn: 1.0 / scales.rn,
        inv_rn_sq: 1.0 / (scales.rn * scales.rn),
        gradients,
        query_radius: scales.query_radius,
        fraction: params.neighbour_fraction as f64,
        seed: params.seed,
    }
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
pub(super) struct Sample {
    /// V = Σ w u.
    v: DVec3,
    /// W = Σ w.
    w: f64,
    /// Σ w u uᵀ: xx, yy, zz, xy, xz, yz.
    pub(super) m: [f64; 6],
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
    pub(super) fn normalised_field(&self) -> Vec3 {
        if self.w > 0.0 {
            let f = self.v / self.w;
            let len = f.length();
            (if len > 1.0 { f / len } else { f }).as_vec3()
        } else {
            Vec3::ZERO
        }
    }

    pub(super) fn is_interior(&self, interior_threshold: f64, volume_threshold: f64) -> bool {
        self.w > 0.0
            && self.v.length() < interior_threshold * self.w
            && smallest_direction_eigenvalue(&self.m) >= volume_threshold
    }
}

/// Smallest eigenvalue of the symmetric matrix `m` (xx, yy, zz, xy, xz, yz)
/// divided by its trace: 1/3 for directions all around, 0 for a line or plane;
/// 0 for a zero matrix. Closed form (Smith 1961).
pub(super) fn smallest_direction_eigenvalue(m: &[f64; 6]) -> f64 {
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
pub(super) struct FieldContext<'a> {
    /// Normalised positions (compact: finite rows only).
    pub(super) xs: &'a [Vec3],
    /// Input row of each compact point (the stable identity for hashing).
    pub(super) rows: &'a [u32],
    /// Every compact point, in cells of side R / [`FIELD_CELLS_PER_RADIUS`].
    pub(super) grid: &'a CellGrid,
    /// 1 / R and 1 / R² in normalised units.
    pub(super) inv_rn: f64,
    pub(super) inv_rn_sq: f64,
    /// Also sum the field's derivatives (for interpolation).
    pub(super) gradients: bool,
    /// Reach of the neighbour search, normalised units (R, capped).
    pub(super) query_radius: f64,
    pub(super) fraction: f64,
    pub(super) seed: u64,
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
    pub(super) fn all_pushes(&self, x: DVec3, simd: Simd, runs: &mut Vec<Range<usize>>) -> Sample {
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

/// A uniform number in [0, 1) from the seed and a pair of row indices packed
/// as `row_p << 32 | row_q` (splitmix64).
#[inline]
fn unit_hash(seed: u64, pair: u64) -> f64 {
    let h = crate::rng::splitmix64(pair ^ seed.wrapping_mul(0xD1B5_4A32_D192_ED03));
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::filter;
    use crate::filter::testing::{angle_deg, ball, cloud, exact};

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
}
