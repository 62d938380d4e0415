//! The evaluation's numbers: one [`SourceReport`] per scored source, as JSON for scripts and the
//! hub's gate, and the source of the Markdown tables, so both read the same values.

use serde::{Deserialize, Serialize};

use super::{EvalConfig, EvalError};
use crate::metrics::{BandSums, DistanceBand, MetricsReport};

/// Samples a source was not scored on, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SkipCounts {
    /// Samples without the reference (skipped for every source).
    pub no_reference: u64,
    /// Samples with the reference but without any layer of this source.
    pub source_absent: u64,
}

/// One source's numbers against the reference.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceReport {
    /// The source's name (layer prefix).
    pub source: String,
    /// Whether its unknown cells were filled from the nearest known one before scoring.
    pub filled_nearest: bool,
    /// Samples scored.
    pub samples_scored: u64,
    /// Samples not scored, by reason.
    pub skipped: SkipCounts,
    /// Totals and the base (1 m) bands.
    pub metrics: MetricsReport,
    /// Width of [`SourceReport::bands`], metres.
    pub band_width_m: f64,
    /// The report's distance bands (the Markdown band table), pooled from the base bands' sums.
    pub bands: Vec<DistanceBand>,
    /// The raw sums of the base bands, for pooling at another width or merging runs.
    pub band_sums: Vec<BandSums>,
}

/// Everything an evaluation scored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// The reference source.
    pub reference: String,
    /// The settings the numbers were made with.
    pub config: EvalConfig,
    /// Samples given.
    pub samples_added: u64,
    /// Samples with the reference.
    pub samples_scored: u64,
    /// Samples skipped because the reference was absent.
    pub samples_skipped_no_reference: u64,
    /// Scored samples without the observed-mask source: in the totals, not in the
    /// observed / unobserved split.
    pub samples_without_observed_mask: u64,
    /// Per source, in the configured order.
    pub sources: Vec<SourceReport>,
}

impl EvalReport {
    /// The report as pretty-printed JSON: one object per source under `sources`, with totals
    /// (`metrics`), base bands (`metrics.bands`) and the report's bands (`bands`).
    pub fn to_json(&self) -> Result<String, EvalError> {
        Ok(serde_json::to_string_pretty(self)?)
    }

    /// Reads a report written by [`EvalReport::to_json`].
    pub fn from_json(json: &str) -> Result<Self, EvalError> {
        Ok(serde_json::from_str(json)?)
    }

    /// The report of a named source.
    pub fn source(&self, name: &str) -> Option<&SourceReport> {
        self.sources.iter().find(|s| s.source == name)
    }
}
