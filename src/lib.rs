//! # hairgi: point-based ambient occlusion and colour bleeding for hair
//!
//! The core of hairgi, pure Rust: no Python, no USD. It works on plain arrays
//! ([`types`]) handed to it by the bridge (`usd_bridge/`), one frame at a time.
//!
//! A frame goes through the pipeline stage by stage ([`pipeline::run_frame`]):
//!
//! 1. [`curves`]: validate each `BasisCurves` prim and evaluate its curves
//!    (linear / cubic Bézier, B-spline, Catmull-Rom; nonperiodic, periodic, pinned).
//! 2. [`bake`]: choose a fraction of the curves by a seeded hash of their
//!    identity (the same curves on every frame) and sample about one point per
//!    few pixels of screen length, at parameters fixed at a reference frame.
//! 3. [`filter`]: every point repels its neighbours with a field that dies off
//!    at a radius R; points where the field cancels are inside the hair volume
//!    and are dropped; redundant points are thinned, their area kept.
//! 4. [`normals`]: the summed field becomes each kept point's normal.
//! 5. [`fade`]: hair points fade away as they approach a collision mesh.
//! 6. [`gi`]: point-based ambient occlusion and one-bounce colour bleeding over
//!    hair and mesh surfels together (octree, cluster approximation, micro-buffer).
//! 7. [`transfer`]: `ao` and `indirect` interpolated from the cloud onto every
//!    CV of every hair curve, for shaders that read primvars only.
//!
//! Supporting modules: [`mesh`] (triangulation), [`bvh`] (triangle distance and
//! ray queries), [`spatial`] (the kd-tree over points), [`report`] (per-stage
//! timings and counts, serialised with serde_json), [`preview`] (an image of
//! the result from the scene camera), [`rng`] (the SplitMix64 hash and seeded
//! stream).

pub mod bake;
pub mod bvh;
pub mod curves;
pub mod fade;
pub mod filter;
pub mod gi;
pub mod io;
pub mod mesh;
pub mod normals;
pub mod pipeline;
pub mod preview;
pub mod report;
pub mod rng;
pub mod spatial;
pub mod transfer;
pub mod types;
