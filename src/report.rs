//! Per-frame report: what each stage took, in time and points, and what was
//! skipped and why. Serialised with serde_json by the bridge into the run
//! report (`schemas/report.schema.json`).

use std::time::Instant;

use serde::Serialize;

use crate::types::Warning;

/// One stage on one frame.
#[derive(Clone, Debug, Serialize)]
pub struct StageReport {
    pub stage: String,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Points (or surfels, receivers) going in.
    pub n_in: usize,
    /// Points going out.
    pub n_out: usize,
    /// The stage's own statistics.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stats: Option<serde_json::Value>,
}

/// A stage that did not run, and why.
#[derive(Clone, Debug, Serialize)]
pub struct SkippedStage {
    pub stage: String,
    pub reason: String,
}

/// A prim left out of the frame because it could not be used safely.
#[derive(Clone, Debug, Serialize)]
pub struct SkippedPrim {
    pub prim: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub attribute: Option<String>,
    pub message: String,
}

/// What was read of one hair prim on one frame.
#[derive(Clone, Debug, Serialize)]
pub struct HairPrimSummary {
    pub prim: String,
    /// Curves authored (`curveVertexCounts` entries).
    pub curves: usize,
    /// Curves that passed validation.
    pub valid_curves: usize,
    /// Control points authored.
    pub cvs: usize,
    /// Indices of the invalid curves (the first [`MAX_LISTED`]; `curves - valid_curves` counts them all).
    pub invalid_curves: Vec<usize>,
}

/// How many items a report lists by index before it only counts them.
pub const MAX_LISTED: usize = 1000;

#[derive(Clone, Debug, Default, Serialize)]
pub struct FrameReport {
    pub stages: Vec<StageReport>,
    /// The hair prims read, in order; a prim that had to be skipped is absent.
    pub hair_prims: Vec<HairPrimSummary>,
    pub skipped_stages: Vec<SkippedStage>,
    pub skipped_prims: Vec<SkippedPrim>,
    pub warnings: Vec<Warning>,
    /// Seconds of filter + normals over seconds of GI: the seed's "prefiltering
    /// accounts on average for 5% of the total time used for the global
    /// illumination computation itself". `None` when either did not run.
    pub prefilter_over_gi: Option<f64>,
}

impl FrameReport {
    /// Runs `f`, recording its time and counts under `stage`.
    pub fn time<T>(
        &mut self,
        stage: &str,
        n_in: usize,
        f: impl FnOnce() -> T,
        count: impl FnOnce(&T) -> (usize, Option<serde_json::Value>),
    ) -> T {
        let t0 = Instant::now();
        let out = f();
        let seconds = t0.elapsed().as_secs_f64();
        let (n_out, stats) = count(&out);
        self.stages.push(StageReport { stage: stage.to_string(), seconds, n_in, n_out, stats });
        out
    }

    /// Records a stage timed by the caller from `t0`.
    pub fn record(&mut self, stage: &str, t0: Instant, n_in: usize, n_out: usize, stats: Option<serde_json::Value>) {
        let seconds = t0.elapsed().as_secs_f64();
        self.stages.push(StageReport { stage: stage.to_string(), seconds, n_in, n_out, stats });
    }

    pub fn skip(&mut self, stage: &str, reason: impl Into<String>) {
        self.skipped_stages.push(SkippedStage { stage: stage.to_string(), reason: reason.into() });
    }

    /// Seconds spent in the named stages.
    pub fn seconds_of(&self, stages: &[&str]) -> f64 {
        self.stages.iter().filter(|s| stages.contains(&s.stage.as_str())).map(|s| s.seconds).sum()
    }
}

/// Serialises a stage's statistics for the report.
pub fn stats_json<T: Serialize>(stats: &T) -> Option<serde_json::Value> {
    serde_json::to_value(stats).ok()
}
