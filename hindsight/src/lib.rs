//! Hindsight labels and the shared map metrics of RoadRunner Fleet.
//!
//! - [`fusion`]: paper Section III-C, Algorithm 1: X-Racer's online maps from the past and the
//!   future of a drive fused into one robot-centric label map per sample, streaming, with
//!   pre-fused blocks on the drive's common lattice ([`HindsightFusion`]).
//! - [`metrics`]: paper Section IV: traversability MSE/WMSE, elevation MAE/WMAE, hazard-detection
//!   precision/recall/F1, in total and per distance band, and per-cell error maps; used alike by
//!   training, evaluation, the hub's gate and the edge's shadow mode.
//!
//! See `README.md` beside this crate for the fusion design, its memory bound and the metric
//! definitions.

mod cut;
pub mod fusion;
pub mod lattice;
pub mod metrics;
mod patch;

pub use fusion::{
    FusionStats, HindsightConfig, HindsightError, HindsightFusion, HindsightLabel, LabelOutcome,
    SampleRequest, SkipReason, naive_label,
};
pub use lattice::{CellRect, Lattice};
