//! Hindsight labels and the shared map metrics of RoadRunner Fleet.
//!
//! - [`fusion`]: paper Section III-C, Algorithm 1: X-Racer's online maps from the past and the
//!   future of a drive fused into one robot-centric label map per sample, streaming, with
//!   pre-fused blocks on the drive's common lattice ([`HindsightFusion`]).
//! - [`metrics`]: paper Section IV: traversability MSE/WMSE, elevation MAE/WMAE, hazard-detection
//!   precision/recall/F1, in total and per distance band, and per-cell error maps; used alike by
//!   training, evaluation, the hub's gate and the edge's shadow mode.
//! - [`eval`]: the evaluation report: map sources scored against a reference over many samples,
//!   as Markdown tables (paper Tables II, III), PNG plots (Figs. 8–10) and JSON.
//! - [`dataset`]: recordings turned into content-addressed dataset snapshots (`rr-dataset`).
//!
//! See `README.md` beside this crate for the fusion design, its memory bound and the metric
//! definitions.

mod cut;
pub mod dataset;
pub mod eval;
pub mod fusion;
pub mod lattice;
pub mod metrics;
mod patch;

pub use eval::{EvalConfig, EvalError, EvalReport, Evaluation, SampleOutcome, SourceReport};
pub use fusion::{
    FusionStats, HindsightConfig, HindsightError, HindsightFusion, HindsightLabel, LabelOutcome,
    SampleRequest, SkipReason, naive_label,
};
pub use lattice::{CellRect, Lattice};
