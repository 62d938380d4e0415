//! The validation gate (issue 8): a candidate model is scored on the held-out test split of a
//! dataset snapshot against the current production model and X-Racer, with the shared metrics of
//! [`hindsight::metrics`]; it is `validated` only if it beats X-Racer on the configured headline
//! metrics and regresses production on none of them beyond the configured tolerances.
//!
//! The hub never links the network into its gate: a model's maps come from `rr-train predict`
//! run as a child process, which writes a prediction set ([`hindsight::eval::predictions`]);
//! sets are cached under `<dataset root>/predictions/` by weights hash, snapshot and split, with
//! the file names `rr-eval --model` uses, so the two share one cache. All three sources are then
//! scored by one [`Evaluation`] on exactly the same samples.
//!
//! A headline value that is missing (nothing to measure) or not finite never passes a check; the
//! failed checks are named in [`GateReport::reason`]. Bad input (an unknown snapshot, an empty
//! split, an artifact that does not load) is a [`GateError`] that says what to do.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use gridmap::LayerKind;
use hindsight::dataset::DatasetError;
use hindsight::dataset::snapshot::{Snapshot, Split};
use hindsight::eval::{
    EvalConfig, EvalError, Evaluation, LAYER_ELEVATION, LAYER_TRAVERSABILITY, PredictionSet,
    REFERENCE_HINDSIGHT, SOURCE_TRUTH, SOURCE_XRACER, SourceReport, layer_name,
};
use hindsight::metrics::HazardCounts;
use serde::{Deserialize, Serialize};

use crate::fsutil;

/// Format tag of [`GateReport`] JSON.
pub const GATE_REPORT_FORMAT: &str = "rr-gate-report/1";
/// Source name of the candidate in the evaluation.
pub const SOURCE_CANDIDATE: &str = "candidate";
/// Source name of the production model in the evaluation.
pub const SOURCE_PRODUCTION: &str = "production";
/// The artifact's manifest (the `rr-model/1` layout of `roadrunner::artifact`).
const ARTIFACT_MANIFEST: &str = "manifest.json";
/// The artifact's weights, hashed into the manifest's `weights_sha256`.
const ARTIFACT_WEIGHTS: &str = "weights.safetensors";
/// How much of `rr-train`'s output a failure quotes.
const OUTPUT_TAIL_LINES: usize = 20;

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Why the gate could not produce a report.
#[derive(Debug, thiserror::Error)]
pub enum GateError {
    /// A setting is out of range or inconsistent.
    #[error("invalid gate setting: {0}")]
    Config(String),
    /// The snapshot cannot be opened.
    #[error("cannot open snapshot `{id}` under {}: {source}", root.display())]
    Snapshot {
        /// The dataset store.
        root: PathBuf,
        /// The id or prefix asked for.
        id: String,
        /// Cause (boxed: a dataset error is large and this one is rare).
        source: Box<DatasetError>,
    },
    /// The split to gate on holds no sample.
    #[error(
        "split `{split}` of snapshot {snapshot} has no sample (train {train}, val {val}, test \
         {test}); build the snapshot with held-out test worlds (`rr-dataset build --split world \
         --test-world <ecoregion>:<seed>`), or \
         set `fallback_split = \"val\"` in the gate's settings to gate on validation data"
    )]
    EmptySplit {
        /// The snapshot id.
        snapshot: String,
        /// The split asked for (and, when configured, its fallback).
        split: String,
        /// Training samples.
        train: usize,
        /// Validation samples.
        val: usize,
        /// Test samples.
        test: usize,
    },
    /// A model artifact is missing, unreadable or damaged.
    #[error("{role} artifact {}: {problem}", dir.display())]
    Artifact {
        /// Which model.
        role: ModelRole,
        /// The artifact directory.
        dir: PathBuf,
        /// What is wrong, and what to do.
        problem: String,
    },
    /// The `rr-train` binary that makes prediction sets is not there.
    #[error(
        "rr-train not found at {}: build it with `cargo build --release -p rr-training-jobs \
         --bins` next to rr-hub, or set the gate's `rr_train` path",
        path.display()
    )]
    RrTrainMissing {
        /// Where it was looked for.
        path: PathBuf,
    },
    /// `rr-train predict` failed, so the model's maps could not be made.
    #[error(
        "`{} predict` failed for the {role} artifact {} ({status}); its output ends:\n{output_tail}",
        exe.display(),
        artifact.display()
    )]
    Predict {
        /// Which model.
        role: ModelRole,
        /// The artifact directory.
        artifact: PathBuf,
        /// The binary run.
        exe: PathBuf,
        /// How it ended (exit status, or the time limit).
        status: String,
        /// The last lines of its stderr and stdout.
        output_tail: String,
    },
    /// A prediction set does not fit the snapshot it was made for.
    #[error("prediction set {}: {problem}", path.display())]
    PredictionSet {
        /// The file.
        path: PathBuf,
        /// What is wrong, and what to do.
        problem: String,
    },
    /// A sample of the snapshot could not be read.
    #[error("snapshot {snapshot}: reading a sample of split `{split}`: {source}")]
    Sample {
        /// The snapshot id.
        snapshot: String,
        /// The split.
        split: String,
        /// Cause (boxed: a dataset error is large and this one is rare).
        source: Box<DatasetError>,
    },
    /// The evaluation rejected a sample.
    #[error("scoring snapshot {snapshot} split `{split}`: {source}")]
    Eval {
        /// The snapshot id.
        snapshot: String,
        /// The split.
        split: String,
        /// Cause (boxed, as the dataset errors).
        source: Box<EvalError>,
    },
    /// No sample had both the reference and X-Racer's map, so nothing could be compared.
    #[error(
        "none of the {considered} samples of snapshot {snapshot} split `{split}` could be scored \
         ({no_reference} without the `{reference}` reference, {no_xracer} without X-Racer's map); \
         gate on a snapshot whose samples have both"
    )]
    NothingScored {
        /// The snapshot id.
        snapshot: String,
        /// The split.
        split: String,
        /// The reference source.
        reference: String,
        /// Samples looked at.
        considered: usize,
        /// Of those, without the reference.
        no_reference: usize,
        /// Of those, without X-Racer.
        no_xracer: usize,
    },
    /// A file operation failed.
    #[error("cannot {action} {}: {source}", path.display())]
    Io {
        /// What was being done.
        action: &'static str,
        /// The path.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
}

impl From<fsutil::IoFailure> for GateError {
    fn from(f: fsutil::IoFailure) -> Self {
        GateError::Io {
            action: f.action,
            path: f.path,
            source: f.source,
        }
    }
}

/// Which of the two models an artifact is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelRole {
    /// The model being gated.
    Candidate,
    /// The model in production now.
    Production,
}

impl std::fmt::Display for ModelRole {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ModelRole::Candidate => "candidate",
            ModelRole::Production => "production",
        })
    }
}

/// A headline metric of the gate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeadlineMetric {
    /// Traversability MSE over the scored cells (lower is better).
    TraversabilityMse,
    /// Elevation MAE over the scored cells, metres (lower is better).
    ElevationMae,
    /// Hazard F1 over the configured distance range (higher is better).
    HazardF1,
}

impl HeadlineMetric {
    /// Every headline metric, in report order.
    pub const ALL: [HeadlineMetric; 3] = [
        HeadlineMetric::TraversabilityMse,
        HeadlineMetric::ElevationMae,
        HeadlineMetric::HazardF1,
    ];

    /// Whether a larger value is better.
    pub fn higher_is_better(self) -> bool {
        matches!(self, HeadlineMetric::HazardF1)
    }

    /// The metric's name for people (the hazard range is the configured one).
    pub fn label(self, range: &HazardRange) -> String {
        match self {
            HeadlineMetric::TraversabilityMse => "traversability MSE".into(),
            HeadlineMetric::ElevationMae => "elevation MAE".into(),
            HeadlineMetric::HazardF1 => format!("hazard F1 {}", range.label()),
        }
    }
}

/// The distance range whose 1 m bands are pooled into the hazard F1 headline.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HazardRange {
    /// Inner edge, metres from the vehicle: bands starting at or beyond it count.
    pub from_m: f64,
    /// Outer edge, metres; `None` for the edge of the map.
    pub to_m: Option<f64>,
}

impl HazardRange {
    /// "≥ 25 m" or "25–30 m".
    pub fn label(&self) -> String {
        match self.to_m {
            None => format!("≥ {} m", self.from_m),
            Some(to) => format!("{}–{to} m", self.from_m),
        }
    }

    fn contains_band(&self, from_m: f64, to_m: f64) -> bool {
        // Band edges are whole multiples of the band width; the slack absorbs their rounding.
        let eps = 1e-9;
        from_m >= self.from_m - eps && self.to_m.is_none_or(|to| to_m <= to + eps)
    }
}

/// How much worse than production the candidate may be on each headline metric.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Tolerances {
    /// Traversability MSE may be at most this fraction above production's (0.05: 5 % worse).
    pub traversability_mse_relative: f64,
    /// Elevation MAE may be at most this fraction above production's.
    pub elevation_mae_relative: f64,
    /// Hazard F1 may be at most this much below production's (absolute, F1 units).
    pub hazard_f1_absolute: f64,
}

impl Default for Tolerances {
    fn default() -> Self {
        Self {
            traversability_mse_relative: 0.05,
            elevation_mae_relative: 0.05,
            hazard_f1_absolute: 0.02,
        }
    }
}

/// Settings of the gate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GateConfig {
    /// The split scored: the held-out test worlds.
    pub split: Split,
    /// The split scored when `split` is empty; `None` (the default) makes an empty split an error.
    pub fallback_split: Option<Split>,
    /// Score at most this many samples, evenly spaced over the split (`None`: all).
    pub max_samples: Option<usize>,
    /// The reference: `hindsight` (the dataset's labels) or `truth` (simulator drives only).
    pub reference: String,
    /// The distance range of the hazard F1 headline (default: 25 m and beyond, the issue 6
    /// target "higher hazard F1 than X-Racer beyond 25 m").
    pub hazard_range: HazardRange,
    /// Headline metrics on which the candidate must be strictly better than X-Racer.
    pub beat_xracer_on: Vec<HeadlineMetric>,
    /// How far the candidate may fall short of X-Racer on `beat_xracer_on` and still pass, as a
    /// fraction of X-Racer's value (0, the default: it must be strictly better). Only for runs
    /// whose models cannot be trained to beat X-Racer in the time they have (`make demo`, the
    /// end-to-end tests); the report still shows both numbers.
    pub xracer_margin: f64,
    /// Allowed regressions against production.
    pub tolerances: Tolerances,
    /// Largest fraction of labelled cells the candidate may leave unknown (NaN); such cells are
    /// not scored, so without this a model could improve its numbers by predicting less.
    pub max_missing_fraction: f64,
    /// The `rr-train` binary (default: beside the running executable).
    pub rr_train: Option<PathBuf>,
    /// `rr-train predict --device`: `cpu`, `cuda` or `auto`.
    pub device: String,
    /// Longest a `rr-train predict` run may take, seconds, before it is killed.
    pub predict_timeout_s: u64,
    /// libtorch threads of `rr-train predict` (`OMP_NUM_THREADS`; `None`: libtorch's default,
    /// one per core). On a busy host a lower count is much faster: OpenMP threads that
    /// outnumber the free cores spin waiting for each other (measured on the 2-core
    /// development VM under other load: 40 samples in 4.3 s with 1 thread, 47 s with 2).
    pub predict_threads: Option<usize>,
    /// Where prediction sets are cached (default: `<dataset root>/predictions`, shared with
    /// `rr-eval --model`).
    pub predictions_dir: Option<PathBuf>,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self {
            split: Split::Test,
            fallback_split: None,
            max_samples: None,
            reference: REFERENCE_HINDSIGHT.to_string(),
            hazard_range: HazardRange {
                from_m: 25.0,
                to_m: None,
            },
            beat_xracer_on: vec![
                HeadlineMetric::TraversabilityMse,
                HeadlineMetric::ElevationMae,
            ],
            xracer_margin: 0.0,
            tolerances: Tolerances::default(),
            max_missing_fraction: 0.01,
            rr_train: None,
            device: "auto".to_string(),
            predict_timeout_s: 3600,
            predict_threads: None,
            predictions_dir: None,
        }
    }
}

impl GateConfig {
    /// Checks every value; the error names the field.
    pub fn validate(&self) -> Result<(), GateError> {
        let bad = |m: String| Err(GateError::Config(m));
        for (name, split) in [
            ("split", Some(self.split)),
            ("fallback_split", self.fallback_split),
        ] {
            if split == Some(Split::Train) {
                return bad(format!(
                    "{name} = \"train\": a model is never gated on the data it was trained on; \
                     use \"test\" or \"val\""
                ));
            }
        }
        if self.fallback_split == Some(self.split) {
            return bad(format!(
                "fallback_split is the split itself (\"{}\"); leave it out",
                self.split.name()
            ));
        }
        if self.max_samples == Some(0) {
            return bad("max_samples = 0 would score nothing; leave it out to score all".into());
        }
        if self.reference != REFERENCE_HINDSIGHT && self.reference != SOURCE_TRUTH {
            return bad(format!(
                "reference `{}`: a dataset's references are `{REFERENCE_HINDSIGHT}` and \
                 `{SOURCE_TRUTH}`",
                self.reference
            ));
        }
        let r = &self.hazard_range;
        if !(r.from_m.is_finite() && r.from_m >= 0.0) {
            return bad(format!(
                "hazard_range.from_m = {} must be finite and non-negative",
                r.from_m
            ));
        }
        if let Some(to) = r.to_m
            && !(to.is_finite() && to > r.from_m)
        {
            return bad(format!(
                "hazard_range.to_m = {to} must be finite and beyond from_m = {}",
                r.from_m
            ));
        }
        if self.beat_xracer_on.is_empty() {
            return bad(
                "beat_xracer_on is empty: a candidate must beat X-Racer on at least one headline \
                 metric (traversability_mse, elevation_mae, hazard_f1)"
                    .into(),
            );
        }
        for (i, m) in self.beat_xracer_on.iter().enumerate() {
            if self.beat_xracer_on[..i].contains(m) {
                return bad(format!("beat_xracer_on lists {m:?} twice"));
            }
        }
        if !(self.xracer_margin.is_finite() && self.xracer_margin >= 0.0) {
            return bad(format!(
                "xracer_margin = {} must be finite and non-negative (0: strictly beat X-Racer)",
                self.xracer_margin
            ));
        }
        let t = &self.tolerances;
        for (name, v) in [
            (
                "tolerances.traversability_mse_relative",
                t.traversability_mse_relative,
            ),
            (
                "tolerances.elevation_mae_relative",
                t.elevation_mae_relative,
            ),
            ("tolerances.hazard_f1_absolute", t.hazard_f1_absolute),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("{name} = {v} must be finite and non-negative"));
            }
        }
        if !(self.max_missing_fraction.is_finite()
            && (0.0..=1.0).contains(&self.max_missing_fraction))
        {
            return bad(format!(
                "max_missing_fraction = {} must lie in [0, 1]",
                self.max_missing_fraction
            ));
        }
        if !["cpu", "cuda", "auto"].contains(&self.device.as_str()) {
            return bad(format!(
                "device `{}`: rr-train takes cpu, cuda or auto",
                self.device
            ));
        }
        if self.predict_timeout_s == 0 {
            return bad("predict_timeout_s must be positive".into());
        }
        if self.predict_threads == Some(0) {
            return bad("predict_threads = 0; leave it out for libtorch's default".into());
        }
        Ok(())
    }
}

/// One source's headline numbers on the gated samples.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeadlineMetrics {
    /// Traversability MSE (`None` when no cell was scored).
    pub traversability_mse: Option<f64>,
    /// Elevation MAE, metres.
    pub elevation_mae: Option<f64>,
    /// Hazard F1 over [`GateConfig::hazard_range`] (`None` when neither labels nor predictions
    /// hold a hazard there).
    pub hazard_f1: Option<f64>,
    /// Hazard precision over the same range.
    pub hazard_precision: Option<f64>,
    /// Hazard recall over the same range.
    pub hazard_recall: Option<f64>,
    /// The confusion counts behind the hazard numbers.
    pub hazard_counts: HazardCounts,
    /// Traversability cells scored.
    pub traversability_cells: u64,
    /// Elevation cells scored.
    pub elevation_cells: u64,
    /// Labelled traversability cells the source left unknown.
    pub missing_traversability: u64,
    /// Labelled elevation cells the source left unknown.
    pub missing_elevation: u64,
}

impl HeadlineMetrics {
    /// The headline numbers of an evaluated source, the hazard F1 pooled from its 1 m bands in
    /// `range` (counts added, never averages averaged).
    pub fn from_source(report: &SourceReport, range: &HazardRange) -> Self {
        let mut hazard = HazardCounts::default();
        for band in &report.band_sums {
            if range.contains_band(band.from_m, band.to_m) {
                hazard.merge(&band.hazard);
            }
        }
        let m = &report.metrics;
        Self {
            traversability_mse: m.traversability.mse,
            elevation_mae: m.elevation.mae,
            hazard_f1: hazard.f1(),
            hazard_precision: hazard.precision(),
            hazard_recall: hazard.recall(),
            hazard_counts: hazard,
            traversability_cells: m.traversability.cells,
            elevation_cells: m.elevation.cells,
            missing_traversability: m.missing_traversability_prediction,
            missing_elevation: m.missing_elevation_prediction,
        }
    }

    /// The value of one headline metric.
    pub fn value(&self, metric: HeadlineMetric) -> Option<f64> {
        match metric {
            HeadlineMetric::TraversabilityMse => self.traversability_mse,
            HeadlineMetric::ElevationMae => self.elevation_mae,
            HeadlineMetric::HazardF1 => self.hazard_f1,
        }
    }

    /// The largest fraction of labelled cells (traversability or elevation) left unknown;
    /// `None` when nothing was labelled.
    pub fn missing_fraction(&self) -> Option<f64> {
        let frac = |missing: u64, scored: u64| {
            let total = missing + scored;
            (total > 0).then(|| missing as f64 / total as f64)
        };
        match (
            frac(self.missing_traversability, self.traversability_cells),
            frac(self.missing_elevation, self.elevation_cells),
        ) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        }
    }
}

/// One source's numbers in the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceMetrics {
    /// `candidate`, `production` or `xracer`.
    pub source: String,
    /// The model's weights SHA-256 (models only).
    pub weights_sha256: Option<String>,
    /// Whether unknown cells were filled from the nearest known one (X-Racer, as the paper).
    pub filled_nearest: bool,
    /// The headline numbers.
    pub headline: HeadlineMetrics,
}

/// One comparison the gate made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Check {
    /// For people, e.g. `traversability MSE vs X-Racer`.
    pub name: String,
    /// The metric compared (`None` for the coverage check).
    pub metric: Option<HeadlineMetric>,
    /// The candidate's value (`null` in JSON when unmeasured or not finite).
    pub candidate: Option<f64>,
    /// What it is compared with: `xracer`, `production`, or `limit` for a fixed bound.
    pub reference_name: String,
    /// The compared source's value.
    pub reference: Option<f64>,
    /// The bound the candidate had to meet.
    pub limit: Option<f64>,
    /// How the candidate must compare with `limit`: `<`, `<=`, `>` or `>=`.
    pub comparison: String,
    /// candidate / reference, when both are finite and the reference is not 0.
    pub ratio: Option<f64>,
    /// Whether the check passed.
    pub passed: bool,
    /// Why a check could not pass on its numbers (unmeasured or not finite); `None` otherwise.
    pub note: Option<String>,
}

/// The checks and the verdict made from headline numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    /// Every check, X-Racer's first.
    pub checks: Vec<Check>,
    /// All checks passed.
    pub validated: bool,
    /// One line for people, naming the failed checks.
    pub reason: String,
}

/// How a candidate value must relate to its bound.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Bound {
    Below,
    AtMost,
    Above,
    AtLeast,
}

impl Bound {
    fn symbol(self) -> &'static str {
        match self {
            Bound::Below => "<",
            Bound::AtMost => "<=",
            Bound::Above => ">",
            Bound::AtLeast => ">=",
        }
    }

    fn holds(self, value: f64, limit: f64) -> bool {
        match self {
            Bound::Below => value < limit,
            Bound::AtMost => value <= limit,
            Bound::Above => value > limit,
            Bound::AtLeast => value >= limit,
        }
    }
}

/// A value that can be compared: present and finite.
fn usable(v: Option<f64>) -> Option<f64> {
    v.filter(|x| x.is_finite())
}

/// Why a value cannot be compared, for [`Check::note`].
fn unusable_note(what: &str, v: Option<f64>) -> Option<String> {
    match v {
        None => Some(format!("{what} not measured on the gated samples")),
        Some(x) if !x.is_finite() => Some(format!("{what} is {x}, not a number one can compare")),
        Some(_) => None,
    }
}

struct CheckSpec<'a> {
    name: String,
    metric: Option<HeadlineMetric>,
    candidate: Option<f64>,
    reference_name: &'a str,
    reference: Option<f64>,
    limit: Option<f64>,
    bound: Bound,
}

fn make_check(spec: CheckSpec<'_>) -> Check {
    let cand = usable(spec.candidate);
    let reference = usable(spec.reference);
    let limit = usable(spec.limit);
    let note = unusable_note("the candidate's value", spec.candidate)
        .or_else(|| {
            (spec.reference_name != "limit")
                .then(|| unusable_note(&format!("{}'s value", spec.reference_name), spec.reference))
                .flatten()
        })
        .or_else(|| unusable_note("the limit", spec.limit));
    let passed = match (cand, limit) {
        (Some(c), Some(l)) => note.is_none() && spec.bound.holds(c, l),
        _ => false,
    };
    let ratio = match (cand, reference) {
        (Some(c), Some(r)) if r != 0.0 => Some(c / r),
        _ => None,
    };
    Check {
        name: spec.name,
        metric: spec.metric,
        candidate: spec.candidate,
        reference_name: spec.reference_name.to_string(),
        reference: spec.reference,
        limit: spec.limit,
        comparison: spec.bound.symbol().to_string(),
        ratio,
        passed,
        note,
    }
}

/// Decides from headline numbers: the candidate must be strictly better than X-Racer on every
/// metric of [`GateConfig::beat_xracer_on`], leave at most [`GateConfig::max_missing_fraction`]
/// of the labelled cells unknown, and (when there is a production model) stay within
/// [`GateConfig::tolerances`] of production on every headline metric.
pub fn decide(
    config: &GateConfig,
    candidate: &HeadlineMetrics,
    xracer: &HeadlineMetrics,
    production: Option<&HeadlineMetrics>,
) -> Decision {
    let range = &config.hazard_range;
    let mut checks = Vec::new();
    let margin = config.xracer_margin;
    for &metric in &config.beat_xracer_on {
        let xr = xracer.value(metric);
        let (limit, bound) = match (metric.higher_is_better(), margin > 0.0) {
            (true, false) => (xr, Bound::Above),
            (false, false) => (xr, Bound::Below),
            (true, true) => (xr.map(|v| v * (1.0 - margin)), Bound::AtLeast),
            (false, true) => (xr.map(|v| v * (1.0 + margin)), Bound::AtMost),
        };
        checks.push(make_check(CheckSpec {
            name: if margin > 0.0 {
                format!(
                    "{} vs X-Racer (within a margin of {margin})",
                    metric.label(range)
                )
            } else {
                format!("{} vs X-Racer", metric.label(range))
            },
            metric: Some(metric),
            candidate: candidate.value(metric),
            reference_name: SOURCE_XRACER,
            reference: xr,
            limit,
            bound,
        }));
    }
    checks.push(make_check(CheckSpec {
        name: "prediction coverage (fraction of labelled cells left unknown)".into(),
        metric: None,
        candidate: candidate.missing_fraction(),
        reference_name: "limit",
        reference: None,
        limit: Some(config.max_missing_fraction),
        bound: Bound::AtMost,
    }));
    if let Some(prod) = production {
        let t = &config.tolerances;
        for metric in HeadlineMetric::ALL {
            let p = prod.value(metric);
            let (limit, bound) = match metric {
                HeadlineMetric::TraversabilityMse => (
                    p.map(|v| v * (1.0 + t.traversability_mse_relative)),
                    Bound::AtMost,
                ),
                HeadlineMetric::ElevationMae => (
                    p.map(|v| v * (1.0 + t.elevation_mae_relative)),
                    Bound::AtMost,
                ),
                HeadlineMetric::HazardF1 => (p.map(|v| v - t.hazard_f1_absolute), Bound::AtLeast),
            };
            let mut check = make_check(CheckSpec {
                name: format!("{} vs production", metric.label(range)),
                metric: Some(metric),
                candidate: candidate.value(metric),
                reference_name: SOURCE_PRODUCTION,
                reference: p,
                limit,
                bound,
            });
            // A split without hazards in the range leaves F1 undefined for both models: there
            // is nothing to regress on, so the check does not apply (it never passes when only
            // one of the two is unmeasured).
            if metric == HeadlineMetric::HazardF1
                && candidate.value(metric).is_none()
                && p.is_none()
            {
                check.passed = true;
                check.note = Some(
                    "not applicable: no hazards in the range on this split for either model".into(),
                );
            }
            checks.push(check);
        }
    }
    let validated = checks.iter().all(|c| c.passed);
    let reason = summarise(&checks, validated, production.is_some());
    Decision {
        checks,
        validated,
        reason,
    }
}

fn fmt_value(v: Option<f64>) -> String {
    match v {
        None => "unmeasured".into(),
        Some(x) if !x.is_finite() => format!("{x}"),
        Some(x) => format!("{x:.4}"),
    }
}

fn summarise(checks: &[Check], validated: bool, has_production: bool) -> String {
    let scope = if has_production {
        ""
    } else {
        " (no production model: only the X-Racer and coverage checks apply)"
    };
    if validated {
        let beaten: Vec<String> = checks
            .iter()
            .filter(|c| c.reference_name == SOURCE_XRACER)
            .map(|c| {
                format!(
                    "{} ({} {} {})",
                    c.name.trim_end_matches(" vs X-Racer"),
                    fmt_value(c.candidate),
                    c.comparison,
                    // Strictly beating X-Racer: its value is the limit; with a margin, the
                    // limit is what the candidate was held to.
                    fmt_value(c.limit)
                )
            })
            .collect();
        let prod = if has_production {
            "; within tolerance of production on every headline metric"
        } else {
            ""
        };
        return format!(
            "validated: beats X-Racer on {}{prod}{scope}",
            beaten.join(", ")
        );
    }
    let failed: Vec<String> = checks
        .iter()
        .filter(|c| !c.passed)
        .map(|c| {
            let why = c.note.clone().unwrap_or_else(|| {
                format!(
                    "{}, needs {} {}",
                    fmt_value(c.candidate),
                    c.comparison,
                    fmt_value(c.limit)
                )
            });
            format!("{} ({why})", c.name)
        })
        .collect();
    format!("rejected: failed {}{scope}", failed.join("; "))
}

/// What the gate found; stored with the model version.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GateReport {
    /// [`GATE_REPORT_FORMAT`].
    pub format: String,
    /// The candidate's weights SHA-256.
    pub candidate_sha256: String,
    /// The candidate's artifact directory.
    pub candidate_artifact: PathBuf,
    /// The production model's weights SHA-256 (`None`: first model).
    pub production_sha256: Option<String>,
    /// The production model's artifact directory.
    pub production_artifact: Option<PathBuf>,
    /// The snapshot id.
    pub snapshot: String,
    /// The split scored.
    pub split: Split,
    /// Set when the configured split was empty and the fallback was scored.
    pub split_note: Option<String>,
    /// The reference source.
    pub reference: String,
    /// Samples scored (the same for every source).
    pub samples: usize,
    /// Samples in the split.
    pub samples_in_split: usize,
    /// Samples of the split left out by [`GateConfig::max_samples`].
    pub samples_not_selected: usize,
    /// Selected samples without the reference.
    pub samples_without_reference: usize,
    /// Selected samples without X-Racer's map (left out for every source, so all three are
    /// scored on the same samples).
    pub samples_without_xracer: usize,
    /// Per source (candidate, production if any, X-Racer) the headline numbers.
    pub sources: Vec<SourceMetrics>,
    /// Every comparison made.
    pub checks: Vec<Check>,
    /// Whether the candidate passed every check.
    pub validated: bool,
    /// One line for people, naming the failed checks.
    pub reason: String,
    /// The settings the verdict was made with.
    pub config: GateConfig,
    /// When the gate finished, milliseconds since the Unix epoch.
    pub finished_unix_ms: u64,
    /// Wall time of the gate (predictions included), seconds.
    pub duration_s: f64,
}

impl GateReport {
    /// The report as pretty-printed JSON.
    pub fn to_json(&self) -> Result<String, serde_json::Error> {
        serde_json::to_string_pretty(self)
    }

    /// Reads a report written by [`GateReport::to_json`].
    pub fn from_json(json: &str) -> Result<Self, serde_json::Error> {
        serde_json::from_str(json)
    }

    /// The numbers of a source (`candidate`, `production`, `xracer`).
    pub fn source(&self, name: &str) -> Option<&SourceMetrics> {
        self.sources.iter().find(|s| s.source == name)
    }

    /// The check with this name.
    pub fn check(&self, name: &str) -> Option<&Check> {
        self.checks.iter().find(|c| c.name == name)
    }

    /// The report for people: verdict, data, the sources' numbers and every check.
    pub fn to_markdown(&self) -> String {
        let short = |s: &str| s.chars().take(12).collect::<String>();
        let range = &self.config.hazard_range;
        let mut md = String::new();
        let verdict = if self.validated {
            "VALIDATED"
        } else {
            "REJECTED"
        };
        let _ = writeln!(
            md,
            "# Validation gate: candidate `{}`: {verdict}\n\n{}\n",
            short(&self.candidate_sha256),
            self.reason
        );
        let _ = writeln!(
            md,
            "Snapshot `{}`, split `{}`: {} samples scored against `{}` ({} in the split, {} not \
             selected, {} without the reference, {} without X-Racer); {:.1} s.",
            short(&self.snapshot),
            self.split.name(),
            self.samples,
            self.reference,
            self.samples_in_split,
            self.samples_not_selected,
            self.samples_without_reference,
            self.samples_without_xracer,
            self.duration_s
        );
        if let Some(note) = &self.split_note {
            let _ = writeln!(md, "\n{note}");
        }
        match &self.production_sha256 {
            Some(p) => {
                let _ = writeln!(md, "\nProduction model: `{}`.\n", short(p));
            }
            None => {
                let _ = writeln!(
                    md,
                    "\nNo production model (first model): only the X-Racer and coverage checks \
                     apply.\n"
                );
            }
        }
        let _ = writeln!(
            md,
            "| source | traversability MSE | elevation MAE (m) | hazard F1 {} | hazard P / R {} \
             | unknown cells |\n|---|---:|---:|---:|---:|---:|",
            range.label(),
            range.label()
        );
        for s in &self.sources {
            let h = &s.headline;
            let name = match &s.weights_sha256 {
                Some(sha) => format!("{} `{}`", s.source, short(sha)),
                None if s.filled_nearest => format!("{} (filled)", s.source),
                None => s.source.clone(),
            };
            let _ = writeln!(
                md,
                "| {name} | {} | {} | {} | {} / {} | {} |",
                fmt_value(h.traversability_mse),
                fmt_value(h.elevation_mae),
                fmt_value(h.hazard_f1),
                fmt_value(h.hazard_precision),
                fmt_value(h.hazard_recall),
                h.missing_fraction()
                    .map_or_else(|| "–".to_string(), |f| format!("{:.2} %", 100.0 * f)),
            );
        }
        let _ = writeln!(
            md,
            "\n| check | candidate | reference | limit | ratio | result |\n|---|---:|---:|---:|---:|---|"
        );
        for c in &self.checks {
            let reference = if c.reference_name == "limit" {
                "–".to_string()
            } else {
                format!("{} {}", c.reference_name, fmt_value(c.reference))
            };
            let result = match (&c.note, c.passed) {
                (_, true) => "pass".to_string(),
                (Some(n), false) => format!("**FAIL**: {n}"),
                (None, false) => "**FAIL**".to_string(),
            };
            let _ = writeln!(
                md,
                "| {} | {} | {reference} | {} {} | {} | {result} |",
                c.name,
                fmt_value(c.candidate),
                c.comparison,
                fmt_value(c.limit),
                c.ratio
                    .map_or_else(|| "–".to_string(), |r| format!("{r:.3}")),
            );
        }
        md
    }
}

/// A model artifact, checked: its weights hash to its manifest's `weights_sha256`.
struct Artifact {
    dir: PathBuf,
    sha256: String,
    /// SHA-256 of the manifest's bytes: part of the prediction cache's key.
    manifest_sha256: String,
}

fn read_artifact(dir: &Path, role: ModelRole) -> Result<Artifact, GateError> {
    let bad = |problem: String| GateError::Artifact {
        role,
        dir: dir.to_path_buf(),
        problem,
    };
    let mpath = dir.join(ARTIFACT_MANIFEST);
    let bytes = std::fs::read(&mpath).map_err(|e| {
        bad(format!(
            "cannot read {}: {e}; is this a model artifact directory (rr-train fit --out)?",
            mpath.display()
        ))
    })?;
    let manifest: serde_json::Value = serde_json::from_slice(&bytes)
        .map_err(|e| bad(format!("{} is not JSON: {e}", mpath.display())))?;
    let sha = manifest
        .get("weights_sha256")
        .and_then(|v| v.as_str())
        .filter(|s| s.len() == 64 && s.bytes().all(|b| b.is_ascii_hexdigit()))
        .ok_or_else(|| {
            bad(format!(
                "{} has no 64-digit `weights_sha256`; is it a model artifact?",
                mpath.display()
            ))
        })?
        .to_ascii_lowercase();
    let wpath = dir.join(ARTIFACT_WEIGHTS);
    // Hashed here too, not only by rr-train: a cached prediction set skips rr-train, and the
    // report must not vouch for weights that changed since the manifest was written.
    let (actual, _) = fsutil::hash_file(&wpath).map_err(|f| {
        bad(format!(
            "cannot {} {}: {}",
            f.action,
            f.path.display(),
            f.source
        ))
    })?;
    if actual != sha {
        return Err(bad(format!(
            "{} hashes to {actual}, but the manifest says {sha}: the weights were changed or \
             damaged after the artifact was written; re-export the model",
            wpath.display()
        )));
    }
    Ok(Artifact {
        dir: dir.to_path_buf(),
        sha256: sha,
        manifest_sha256: hindsight::eval::predictions::manifest_sha256(&bytes),
    })
}

/// Evenly spaced selection of `cap` of `total` items, the first and (for `cap > 1`) the last
/// included, the rule `rr-train --max-eval-samples` uses.
fn keep_mask(total: usize, cap: Option<usize>) -> Vec<bool> {
    let cap = cap.unwrap_or(total).min(total);
    let mut keep = vec![false; total];
    for k in 0..cap {
        let i = if cap == 1 {
            0
        } else {
            k * (total - 1) / (cap - 1)
        };
        keep[i] = true;
    }
    keep
}

/// The last `lines` lines of `text`.
fn tail(text: &str, lines: usize) -> String {
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

/// The validation gate.
#[derive(Debug, Clone)]
pub struct Gate {
    config: GateConfig,
}

impl Gate {
    /// A gate with checked settings.
    pub fn new(config: GateConfig) -> Result<Self, GateError> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The settings.
    pub fn config(&self) -> &GateConfig {
        &self.config
    }

    /// The `rr-train` binary the gate runs.
    pub fn rr_train(&self) -> Result<PathBuf, GateError> {
        match &self.config.rr_train {
            Some(p) => Ok(p.clone()),
            None => std::env::current_exe()
                .map(|exe| exe.with_file_name("rr-train"))
                .map_err(|source| GateError::Io {
                    action: "locate the running executable (to find rr-train beside it)",
                    path: PathBuf::from("/proc/self/exe"),
                    source,
                }),
        }
    }

    /// Gates `candidate` on snapshot `snapshot_id` of the dataset store `datasets_root` against
    /// X-Racer and, when given, the `production` artifact. Prediction sets are made with
    /// `rr-train predict` unless cached.
    pub fn evaluate(
        &self,
        datasets_root: &Path,
        snapshot_id: &str,
        candidate: &Path,
        production: Option<&Path>,
    ) -> Result<GateReport, GateError> {
        let started = Instant::now();
        let cfg = &self.config;
        let snap =
            Snapshot::open(datasets_root, snapshot_id).map_err(|source| GateError::Snapshot {
                root: datasets_root.to_path_buf(),
                id: snapshot_id.to_string(),
                source: Box::new(source),
            })?;
        let (split, split_note) = self.choose_split(&snap)?;
        let cand = read_artifact(candidate, ModelRole::Candidate)?;
        let prod = production
            .map(|p| read_artifact(p, ModelRole::Production))
            .transpose()?;

        let cache_dir = cfg
            .predictions_dir
            .clone()
            .unwrap_or_else(|| datasets_root.join("predictions"));
        let cand_set =
            self.prediction_set(&cand, ModelRole::Candidate, &snap, split, &cache_dir)?;
        let prod_set = match &prod {
            Some(p) => {
                Some(self.prediction_set(p, ModelRole::Production, &snap, split, &cache_dir)?)
            }
            None => None,
        };

        let mut sources = vec![SOURCE_CANDIDATE.to_string()];
        if prod.is_some() {
            sources.push(SOURCE_PRODUCTION.to_string());
        }
        sources.push(SOURCE_XRACER.to_string());
        let eval_err = |source| GateError::Eval {
            snapshot: snap.id().to_string(),
            split: split.name().to_string(),
            source: Box::new(source),
        };
        let mut eval =
            Evaluation::new(EvalConfig::new(cfg.reference.clone(), sources)).map_err(eval_err)?;
        let total = snap.refs(split).len();
        let keep = keep_mask(total, cfg.max_samples);
        let selected = keep.iter().filter(|k| **k).count();
        let reference_prefix = format!("{}/", cfg.reference);
        let xracer_layer = layer_name(SOURCE_XRACER, LAYER_ELEVATION);
        let (mut no_reference, mut no_xracer) = (0usize, 0usize);
        let mut models: Vec<(&str, &(PathBuf, PredictionSet))> =
            vec![(SOURCE_CANDIDATE, &cand_set)];
        if let Some(p) = &prod_set {
            models.push((SOURCE_PRODUCTION, p));
        }
        for (i, sample) in snap.samples(split).enumerate() {
            if !keep.get(i).copied().unwrap_or(false) {
                continue;
            }
            let sample = sample.map_err(|source| GateError::Sample {
                snapshot: snap.id().to_string(),
                split: split.name().to_string(),
                source: Box::new(source),
            })?;
            let mut maps = sample.evaluation_maps();
            if !maps.layer_names().any(|n| n.starts_with(&reference_prefix)) {
                no_reference += 1;
                continue;
            }
            // Every source is scored on the same samples, so a sample X-Racer did not map is
            // left out for the models too.
            if maps.layer(&xracer_layer).is_err() {
                no_xracer += 1;
                continue;
            }
            for (name, (path, set)) in &models {
                let bad = |problem: String| GateError::PredictionSet {
                    path: path.clone(),
                    problem,
                };
                let (elev, trav) = set.maps(sample.stamp_ns).ok_or_else(|| {
                    bad(format!(
                        "no prediction for the sample at {} ns; delete the file to have it made \
                         again",
                        sample.stamp_ns
                    ))
                })?;
                for (layer, kind, data) in [
                    (LAYER_ELEVATION, LayerKind::Height, elev),
                    (LAYER_TRAVERSABILITY, LayerKind::Scalar, trav),
                ] {
                    maps.add_layer_data(&layer_name(name, layer), kind, data.to_vec())
                        .map_err(|e| {
                            bad(format!(
                                "does not fit the snapshot's grid ({e}); delete the file to have \
                                 it made again"
                            ))
                        })?;
                }
            }
            eval.add_sample(&maps).map_err(eval_err)?;
        }
        let report = eval.report();
        let scored = report.samples_scored as usize;
        if scored == 0 {
            return Err(GateError::NothingScored {
                snapshot: snap.id().to_string(),
                split: split.name().to_string(),
                reference: cfg.reference.clone(),
                considered: selected,
                no_reference,
                no_xracer,
            });
        }
        let headline = |name: &str| {
            report.source(name).map(|s| {
                (
                    s.filled_nearest,
                    HeadlineMetrics::from_source(s, &cfg.hazard_range),
                )
            })
        };
        let missing = |name: &str| {
            GateError::Config(format!(
                "the evaluation has no source `{name}` (a bug: it was configured)"
            ))
        };
        let (cand_fill, cand_h) =
            headline(SOURCE_CANDIDATE).ok_or_else(|| missing(SOURCE_CANDIDATE))?;
        let (xr_fill, xr_h) = headline(SOURCE_XRACER).ok_or_else(|| missing(SOURCE_XRACER))?;
        let prod_h = match &prod {
            Some(_) => Some(headline(SOURCE_PRODUCTION).ok_or_else(|| missing(SOURCE_PRODUCTION))?),
            None => None,
        };
        let decision = decide(cfg, &cand_h, &xr_h, prod_h.as_ref().map(|(_, h)| h));
        let mut source_metrics = vec![SourceMetrics {
            source: SOURCE_CANDIDATE.into(),
            weights_sha256: Some(cand.sha256.clone()),
            filled_nearest: cand_fill,
            headline: cand_h,
        }];
        if let (Some(p), Some((fill, h))) = (&prod, prod_h) {
            source_metrics.push(SourceMetrics {
                source: SOURCE_PRODUCTION.into(),
                weights_sha256: Some(p.sha256.clone()),
                filled_nearest: fill,
                headline: h,
            });
        }
        source_metrics.push(SourceMetrics {
            source: SOURCE_XRACER.into(),
            weights_sha256: None,
            filled_nearest: xr_fill,
            headline: xr_h,
        });
        tracing::info!(
            "gate: candidate {} on snapshot {} split {} ({scored} samples): {}",
            &cand.sha256[..12],
            &snap.id()[..snap.id().len().min(12)],
            split.name(),
            decision.reason
        );
        Ok(GateReport {
            format: GATE_REPORT_FORMAT.into(),
            candidate_sha256: cand.sha256,
            candidate_artifact: cand.dir,
            production_sha256: prod.as_ref().map(|p| p.sha256.clone()),
            production_artifact: prod.map(|p| p.dir),
            snapshot: snap.id().to_string(),
            split,
            split_note,
            reference: cfg.reference.clone(),
            samples: scored,
            samples_in_split: total,
            samples_not_selected: total - selected,
            samples_without_reference: no_reference,
            samples_without_xracer: no_xracer,
            sources: source_metrics,
            checks: decision.checks,
            validated: decision.validated,
            reason: decision.reason,
            config: cfg.clone(),
            finished_unix_ms: fsutil::now_unix_ms(),
            duration_s: started.elapsed().as_secs_f64(),
        })
    }

    /// The configured split, or its fallback when it is empty and one is configured.
    fn choose_split(&self, snap: &Snapshot) -> Result<(Split, Option<String>), GateError> {
        let count = |s: Split| snap.manifest().count(s);
        let split = self.config.split;
        if count(split) > 0 {
            return Ok((split, None));
        }
        if let Some(fb) = self.config.fallback_split
            && count(fb) > 0
        {
            tracing::warn!(
                "gate: split `{}` of snapshot {} is empty; scoring the fallback split `{}`",
                split.name(),
                snap.id(),
                fb.name()
            );
            let note = format!(
                "Split `{}` of this snapshot is empty: scored on the configured fallback `{}` \
                 instead.",
                split.name(),
                fb.name()
            );
            return Ok((fb, Some(note)));
        }
        let name = match self.config.fallback_split {
            Some(fb) => format!("{}` (and fallback `{}", split.name(), fb.name()),
            None => split.name().to_string(),
        };
        Err(GateError::EmptySplit {
            snapshot: snap.id().to_string(),
            split: name,
            train: count(Split::Train),
            val: count(Split::Val),
            test: count(Split::Test),
        })
    }

    /// The artifact's prediction set for `split` of `snap`, from the cache when a valid one is
    /// there, else made with `rr-train predict` and cached.
    fn prediction_set(
        &self,
        artifact: &Artifact,
        role: ModelRole,
        snap: &Snapshot,
        split: Split,
        cache_dir: &Path,
    ) -> Result<(PathBuf, PredictionSet), GateError> {
        let name = hindsight::eval::predictions::cache_file_name(
            &artifact.sha256,
            &artifact.manifest_sha256,
            snap.id(),
            split.name(),
        );
        let path = cache_dir.join(&name);
        if path.is_file() {
            match open_matching(&path, &artifact.sha256, snap.id(), split) {
                Ok(set) => return Ok((path, set)),
                // A damaged or foreign file is replaced, never trusted.
                Err(problem) => tracing::warn!("gate: remaking the cached {problem}"),
            }
        }
        self.run_predict(artifact, role, snap, split, &path)?;
        let set = open_matching(&path, &artifact.sha256, snap.id(), split).map_err(|problem| {
            GateError::PredictionSet {
                path: path.clone(),
                problem: format!("made by rr-train just now, but {problem}"),
            }
        })?;
        Ok((path, set))
    }

    /// Runs `rr-train predict` into a private temporary file, then makes it durable under `out`.
    fn run_predict(
        &self,
        artifact: &Artifact,
        role: ModelRole,
        snap: &Snapshot,
        split: Split,
        out: &Path,
    ) -> Result<(), GateError> {
        let exe = self.rr_train()?;
        if !exe.is_file() {
            return Err(GateError::RrTrainMissing { path: exe });
        }
        let dir = fsutil::parent(out);
        fsutil::ensure_dir(dir)?;
        let stem = out
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        // rr-train writes `<out>.with_extension("tmp")` first, so the unique part must be in
        // the stem for concurrent gates not to share that file.
        let unique = format!("{stem}{}{}-{n}", fsutil::TEMP_MARK, std::process::id());
        let partial = dir.join(format!("{unique}.safetensors"));
        let log_path = dir.join(format!("{unique}.log"));
        let log = std::fs::File::create(&log_path).map_err(|source| GateError::Io {
            action: "create the rr-train log",
            path: log_path.clone(),
            source,
        })?;
        let log_err = log.try_clone().map_err(|source| GateError::Io {
            action: "duplicate the rr-train log handle",
            path: log_path.clone(),
            source,
        })?;
        tracing::info!(
            "gate: predicting split {} of snapshot {} with the {role} model {} ({})",
            split.name(),
            snap.id(),
            &artifact.sha256[..12],
            artifact.dir.display()
        );
        let started = Instant::now();
        let mut command = Command::new(&exe);
        if let Some(n) = self.config.predict_threads {
            command.env("OMP_NUM_THREADS", n.to_string());
        }
        let mut child = command
            .arg("predict")
            .arg("--artifact")
            .arg(&artifact.dir)
            .arg("--root")
            .arg(snap.root())
            .args(["--snapshot", snap.id(), "--split", split.name()])
            .args(["--device", &self.config.device])
            .arg("--out")
            .arg(&partial)
            // The error's tail is quoted in GateError::Predict: a backtrace would push the
            // message itself out of it.
            .env("RUST_BACKTRACE", "0")
            .env("RUST_LIB_BACKTRACE", "0")
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(log_err)
            .spawn()
            .map_err(|source| GateError::Io {
                action: "start",
                path: exe.clone(),
                source,
            })?;
        let limit = Duration::from_secs(self.config.predict_timeout_s);
        let status = loop {
            match child.try_wait() {
                Ok(Some(status)) => break Ok(status),
                Ok(None) if started.elapsed() > limit => {
                    // The child is ours; killing it is the only way to honour the limit.
                    let _ = child.kill();
                    let _ = child.wait();
                    break Err(format!(
                        "killed after the {} s limit (predict_timeout_s)",
                        self.config.predict_timeout_s
                    ));
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(100)),
                Err(source) => {
                    let _ = child.kill();
                    let _ = child.wait();
                    let _ = std::fs::remove_file(&log_path);
                    return Err(GateError::Io {
                        action: "wait for",
                        path: exe,
                        source,
                    });
                }
            }
        };
        let output = std::fs::read(&log_path)
            .map(|b| String::from_utf8_lossy(&b).into_owned())
            .unwrap_or_default();
        let _ = std::fs::remove_file(&log_path);
        let failure = match status {
            Ok(s) if s.success() => None,
            Ok(s) => Some(s.to_string()),
            Err(why) => Some(why),
        };
        if let Some(status) = failure {
            let _ = std::fs::remove_file(&partial);
            let _ = std::fs::remove_file(partial.with_extension("tmp"));
            return Err(GateError::Predict {
                role,
                artifact: artifact.dir.clone(),
                exe,
                status,
                output_tail: tail(&output, OUTPUT_TAIL_LINES),
            });
        }
        let sync = std::fs::File::open(&partial).and_then(|f| f.sync_all());
        if let Err(source) = sync {
            let _ = std::fs::remove_file(&partial);
            return Err(GateError::Io {
                action: "fsync the prediction set rr-train wrote",
                path: partial,
                source,
            });
        }
        std::fs::rename(&partial, out).map_err(|source| GateError::Io {
            action: "move the new prediction set into the cache",
            path: out.to_path_buf(),
            source,
        })?;
        fsutil::sync_dir(dir)?;
        tracing::info!(
            "gate: {} predictions in {:.1} s -> {}",
            role,
            started.elapsed().as_secs_f64(),
            out.display()
        );
        Ok(())
    }
}

/// Opens a prediction set and checks that it was made from these weights for this snapshot and
/// split; the error says what differs.
fn open_matching(
    path: &Path,
    sha256: &str,
    snapshot: &str,
    split: Split,
) -> Result<PredictionSet, String> {
    let set = PredictionSet::open(path).map_err(|e| e.to_string())?;
    let m = set.meta();
    if m.model_sha256 != sha256 || m.snapshot != snapshot || m.split != split.name() {
        return Err(format!(
            "prediction set {} was made for model {} on snapshot {} split {}, not model {sha256} \
             on snapshot {snapshot} split {}",
            path.display(),
            m.model_sha256,
            m.snapshot,
            m.split,
            split.name()
        ));
    }
    Ok(set)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use hindsight::metrics::BandSums;

    fn metrics(mse: f64, mae: f64, f1: Option<f64>) -> HeadlineMetrics {
        HeadlineMetrics {
            traversability_mse: Some(mse),
            elevation_mae: Some(mae),
            hazard_f1: f1,
            hazard_precision: None,
            hazard_recall: None,
            hazard_counts: HazardCounts::default(),
            traversability_cells: 1000,
            elevation_cells: 1000,
            missing_traversability: 0,
            missing_elevation: 0,
        }
    }

    fn failed(d: &Decision) -> Vec<&str> {
        d.checks
            .iter()
            .filter(|c| !c.passed)
            .map(|c| c.name.as_str())
            .collect()
    }

    #[test]
    fn beating_xracer_but_regressing_production_is_rejected_naming_the_metric() {
        let cfg = GateConfig::default();
        let xracer = metrics(0.050, 0.90, Some(0.70));
        let production = metrics(0.030, 0.60, Some(0.75));
        // 0.040 beats X-Racer's 0.050 but is 33 % above production's 0.030 (limit 0.0315).
        let candidate = metrics(0.040, 0.61, Some(0.74));
        let d = decide(&cfg, &candidate, &xracer, Some(&production));
        assert!(!d.validated);
        assert_eq!(failed(&d), vec!["traversability MSE vs production"]);
        let c = d
            .checks
            .iter()
            .find(|c| c.name == "traversability MSE vs production")
            .unwrap();
        assert!((c.limit.unwrap() - 0.0315).abs() < 1e-12);
        assert!((c.ratio.unwrap() - 0.040 / 0.030).abs() < 1e-12);
        assert_eq!(c.comparison, "<=");
        assert!(
            d.reason
                .starts_with("rejected: failed traversability MSE vs production")
        );
        assert!(d.reason.contains("0.0400, needs <= 0.0315"), "{}", d.reason);
        // Both X-Racer checks passed and say so.
        let xr: Vec<_> = d
            .checks
            .iter()
            .filter(|c| c.reference_name == "xracer")
            .collect();
        assert_eq!(xr.len(), 2);
        assert!(xr.iter().all(|c| c.passed));
    }

    #[test]
    fn hazard_f1_unmeasured_for_both_models_does_not_apply_but_for_one_it_fails() {
        let cfg = GateConfig::default();
        let xracer = metrics(0.050, 0.90, None);
        let production = metrics(0.030, 0.60, None);
        let candidate = metrics(0.029, 0.59, None);
        let d = decide(&cfg, &candidate, &xracer, Some(&production));
        assert!(d.validated, "{}", d.reason);
        let f1 = d
            .checks
            .iter()
            .find(|c| c.name.starts_with("hazard F1") && c.reference_name == "production")
            .unwrap();
        assert!(f1.passed);
        assert!(f1.note.as_deref().unwrap().contains("not applicable"));
        // Production measured, the candidate not: that is a failure, never a pass.
        let production = metrics(0.030, 0.60, Some(0.7));
        let d = decide(&cfg, &candidate, &xracer, Some(&production));
        assert!(!d.validated);
        assert_eq!(failed(&d).len(), 1, "{:?}", failed(&d));
        assert!(failed(&d)[0].starts_with("hazard F1"));
    }

    #[test]
    fn regressions_within_tolerance_are_validated() {
        let cfg = GateConfig::default();
        let xracer = metrics(0.050, 0.90, Some(0.70));
        let production = metrics(0.030, 0.60, Some(0.75));
        // 4 % worse MSE, 3 % worse MAE, F1 0.015 lower: all inside 5 % / 5 % / 0.02.
        let candidate = metrics(0.0312, 0.618, Some(0.735));
        let d = decide(&cfg, &candidate, &xracer, Some(&production));
        assert!(d.validated, "{}", d.reason);
        // 2 X-Racer checks, coverage, 3 production checks.
        assert_eq!(d.checks.len(), 6);
        assert!(
            d.reason
                .starts_with("validated: beats X-Racer on traversability MSE (0.0312 < 0.0500)")
        );
        assert!(d.reason.contains("within tolerance of production"));
        let f1 = d
            .checks
            .iter()
            .find(|c| c.name == "hazard F1 ≥ 25 m vs production")
            .unwrap();
        assert!((f1.limit.unwrap() - 0.73).abs() < 1e-12);
        assert_eq!(f1.comparison, ">=");
        // Just beyond the F1 tolerance fails on F1 alone.
        let worse = metrics(0.0312, 0.618, Some(0.725));
        let d = decide(&cfg, &worse, &xracer, Some(&production));
        assert_eq!(failed(&d), vec!["hazard F1 ≥ 25 m vs production"]);
    }

    #[test]
    fn a_nan_or_unmeasured_value_never_passes() {
        let cfg = GateConfig::default();
        let xracer = metrics(0.050, 0.90, Some(0.70));
        let production = metrics(0.030, 0.60, Some(0.75));
        let candidate = metrics(f64::NAN, 0.61, Some(0.76));
        let d = decide(&cfg, &candidate, &xracer, Some(&production));
        assert!(!d.validated);
        assert_eq!(
            failed(&d),
            vec![
                "traversability MSE vs X-Racer",
                "traversability MSE vs production"
            ]
        );
        let c = &d.checks[0];
        assert_eq!(c.ratio, None);
        assert!(c.note.as_deref().unwrap().contains("NaN"), "{:?}", c.note);
        assert!(d.reason.contains("NaN"), "{}", d.reason);
        // A NaN in the reference fails the check too, whatever the candidate's value.
        let d = decide(
            &cfg,
            &metrics(0.01, 0.5, Some(0.8)),
            &metrics(0.05, f64::NAN, Some(0.7)),
            None,
        );
        assert_eq!(failed(&d), vec!["elevation MAE vs X-Racer"]);
        // An unmeasured F1 of the candidate fails against production's measured one.
        let d = decide(&cfg, &metrics(0.03, 0.6, None), &xracer, Some(&production));
        assert_eq!(failed(&d), vec!["hazard F1 ≥ 25 m vs production"]);
        assert!(d.reason.contains("not measured"), "{}", d.reason);
        // Infinity is no better.
        let d = decide(
            &cfg,
            &metrics(0.03, f64::INFINITY, Some(0.8)),
            &xracer,
            None,
        );
        assert_eq!(failed(&d), vec!["elevation MAE vs X-Racer"]);
    }

    #[test]
    fn without_production_only_the_xracer_checks_apply() {
        let cfg = GateConfig::default();
        let xracer = metrics(0.050, 0.90, Some(0.70));
        let d = decide(&cfg, &metrics(0.04, 0.8, Some(0.1)), &xracer, None);
        // A poor F1 does not matter by default: F1 is not among beat_xracer_on.
        assert!(d.validated, "{}", d.reason);
        assert!(d.checks.iter().all(|c| c.reference_name != "production"));
        assert_eq!(d.checks.len(), 3);
        assert!(d.reason.contains("no production model"), "{}", d.reason);
        // Equal to X-Racer is not beating it.
        let d = decide(&cfg, &metrics(0.05, 0.8, Some(0.8)), &xracer, None);
        assert_eq!(failed(&d), vec!["traversability MSE vs X-Racer"]);
        assert!(d.reason.contains("0.0500, needs < 0.0500"), "{}", d.reason);
        // The F1 requirement is configurable.
        let cfg = GateConfig {
            beat_xracer_on: HeadlineMetric::ALL.to_vec(),
            ..GateConfig::default()
        };
        let d = decide(&cfg, &metrics(0.04, 0.8, Some(0.1)), &xracer, None);
        assert_eq!(failed(&d), vec!["hazard F1 ≥ 25 m vs X-Racer"]);
        assert_eq!(d.checks[2].comparison, ">");
    }

    #[test]
    fn a_margin_admits_a_candidate_within_it_of_xracer_and_no_further() {
        let cfg = GateConfig {
            beat_xracer_on: HeadlineMetric::ALL.to_vec(),
            xracer_margin: 1.0,
            ..GateConfig::default()
        };
        cfg.validate().unwrap();
        let xracer = metrics(0.050, 0.90, Some(0.70));
        // MSE up to 2x X-Racer's, MAE up to 2x, F1 down to 0 (1 - 1.0 of 0.70).
        let d = decide(&cfg, &metrics(0.099, 1.79, Some(0.0)), &xracer, None);
        assert!(d.validated, "{}", d.reason);
        let d = decide(&cfg, &metrics(0.101, 1.79, Some(0.2)), &xracer, None);
        assert_eq!(
            failed(&d),
            vec!["traversability MSE vs X-Racer (within a margin of 1)"]
        );
        assert_eq!(d.checks[0].limit, Some(0.1));
        for bad in [-0.1, f64::NAN, f64::INFINITY] {
            let cfg = GateConfig {
                xracer_margin: bad,
                ..GateConfig::default()
            };
            assert!(
                cfg.validate()
                    .unwrap_err()
                    .to_string()
                    .contains("xracer_margin")
            );
        }
    }

    #[test]
    fn a_candidate_that_leaves_cells_unknown_fails_coverage() {
        let cfg = GateConfig::default();
        let xracer = metrics(0.050, 0.90, Some(0.70));
        let mut sparse = metrics(0.01, 0.3, Some(0.9));
        // 50 of 1050 labelled cells unknown: 4.8 % > 1 %.
        sparse.missing_traversability = 50;
        let d = decide(&cfg, &sparse, &xracer, None);
        assert_eq!(
            failed(&d),
            vec!["prediction coverage (fraction of labelled cells left unknown)"]
        );
        let c = d.checks.iter().find(|c| !c.passed).unwrap();
        assert!((c.candidate.unwrap() - 50.0 / 1050.0).abs() < 1e-12);
        assert_eq!(c.limit, Some(0.01));
    }

    #[test]
    fn the_hazard_headline_pools_the_counts_of_the_bands_in_range() {
        let band = |from: f64, tp: u64, fp: u64, fn_: u64| BandSums {
            from_m: from,
            to_m: from + 1.0,
            hazard: HazardCounts {
                true_positive: tp,
                false_positive: fp,
                false_negative: fn_,
                true_negative: 100,
            },
            ..BandSums::default()
        };
        let mut report = SourceReport {
            source: "candidate".into(),
            filled_nearest: false,
            samples_scored: 1,
            skipped: Default::default(),
            metrics: hindsight::metrics::MetricsAccumulator::new(
                hindsight::metrics::MetricsConfig::default(),
                hindsight::metrics::DistanceBins::new(8, 8, 1.0, 1.0).unwrap(),
            )
            .unwrap()
            .report(),
            band_width_m: 5.0,
            bands: Vec::new(),
            band_sums: vec![
                band(23.0, 9, 0, 0),
                band(24.0, 9, 0, 0),
                band(25.0, 2, 1, 1),
                band(26.0, 4, 3, 1),
            ],
        };
        let h = HeadlineMetrics::from_source(&report, &GateConfig::default().hazard_range);
        // TP 6, FP 4, FN 2 from the 25 m and 26 m bands: F1 = 12 / 18.
        assert_eq!(h.hazard_counts.true_positive, 6);
        assert!((h.hazard_f1.unwrap() - 12.0 / 18.0).abs() < 1e-12);
        assert!((h.hazard_precision.unwrap() - 0.6).abs() < 1e-12);
        assert!((h.hazard_recall.unwrap() - 0.75).abs() < 1e-12);
        let only_25 = HazardRange {
            from_m: 25.0,
            to_m: Some(26.0),
        };
        let h = HeadlineMetrics::from_source(&report, &only_25);
        // TP 2, FP 1, FN 1: F1 = 4 / 6.
        assert!((h.hazard_f1.unwrap() - 4.0 / 6.0).abs() < 1e-12);
        // No hazard anywhere in range: unmeasured, not zero.
        report.band_sums.truncate(2);
        let h = HeadlineMetrics::from_source(&report, &GateConfig::default().hazard_range);
        assert_eq!(h.hazard_f1, None);
        // An empty accumulator has no MSE either.
        assert_eq!(h.traversability_mse, None);
    }

    #[test]
    fn settings_have_defaults_and_are_checked() {
        let cfg: GateConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(cfg, GateConfig::default());
        assert_eq!(cfg.split, Split::Test);
        assert_eq!(cfg.fallback_split, None);
        assert_eq!(cfg.hazard_range.from_m, 25.0);
        assert_eq!(cfg.tolerances.traversability_mse_relative, 0.05);
        assert_eq!(cfg.tolerances.hazard_f1_absolute, 0.02);
        cfg.validate().unwrap();
        let partial: GateConfig = serde_json::from_str(
            r#"{"fallback_split":"val","beat_xracer_on":["hazard_f1"],"tolerances":{"hazard_f1_absolute":0.05}}"#,
        )
        .unwrap();
        assert_eq!(partial.fallback_split, Some(Split::Val));
        assert_eq!(partial.beat_xracer_on, vec![HeadlineMetric::HazardF1]);
        assert_eq!(partial.tolerances.hazard_f1_absolute, 0.05);
        assert_eq!(partial.tolerances.elevation_mae_relative, 0.05);
        partial.validate().unwrap();
        assert!(serde_json::from_str::<GateConfig>(r#"{"splt":"val"}"#).is_err());

        let refused = |c: GateConfig, needle: &str| {
            let err = Gate::new(c).unwrap_err().to_string();
            assert!(err.contains(needle), "{err} should mention {needle}");
        };
        refused(
            GateConfig {
                split: Split::Train,
                ..GateConfig::default()
            },
            "never gated on the data it was trained on",
        );
        refused(
            GateConfig {
                beat_xracer_on: Vec::new(),
                ..GateConfig::default()
            },
            "beat_xracer_on is empty",
        );
        refused(
            GateConfig {
                tolerances: Tolerances {
                    elevation_mae_relative: f64::NAN,
                    ..Tolerances::default()
                },
                ..GateConfig::default()
            },
            "tolerances.elevation_mae_relative",
        );
        refused(
            GateConfig {
                hazard_range: HazardRange {
                    from_m: 25.0,
                    to_m: Some(20.0),
                },
                ..GateConfig::default()
            },
            "hazard_range.to_m",
        );
        refused(
            GateConfig {
                reference: "xracer".into(),
                ..GateConfig::default()
            },
            "reference `xracer`",
        );
        refused(
            GateConfig {
                predict_threads: Some(0),
                ..GateConfig::default()
            },
            "predict_threads",
        );
        refused(
            GateConfig {
                max_samples: Some(0),
                ..GateConfig::default()
            },
            "max_samples",
        );
        refused(
            GateConfig {
                fallback_split: Some(Split::Test),
                ..GateConfig::default()
            },
            "fallback_split",
        );
    }

    #[test]
    fn samples_are_selected_evenly() {
        assert_eq!(keep_mask(5, None), vec![true; 5]);
        assert_eq!(keep_mask(5, Some(9)), vec![true; 5]);
        assert_eq!(keep_mask(5, Some(3)), vec![true, false, true, false, true]);
        assert_eq!(keep_mask(4, Some(1)), vec![true, false, false, false]);
        assert_eq!(keep_mask(10, Some(4)).iter().filter(|k| **k).count(), 4);
        assert!(keep_mask(0, Some(3)).is_empty());
    }

    #[test]
    fn output_tails_keep_the_last_lines() {
        let text: String = (0..30).map(|i| format!("line {i}\n")).collect();
        let t = tail(&text, 3);
        assert_eq!(t, "line 27\nline 28\nline 29");
        assert_eq!(tail("one", 20), "one");
    }

    #[test]
    fn reports_round_trip_and_read_for_people() {
        let cfg = GateConfig::default();
        let xracer = metrics(0.050, 0.90, Some(0.70));
        let candidate = metrics(0.060, 0.95, Some(0.50));
        let d = decide(&cfg, &candidate, &xracer, None);
        let report = GateReport {
            format: GATE_REPORT_FORMAT.into(),
            candidate_sha256: "a".repeat(64),
            candidate_artifact: "/models/a".into(),
            production_sha256: None,
            production_artifact: None,
            snapshot: "b".repeat(64),
            split: Split::Test,
            split_note: None,
            reference: "hindsight".into(),
            samples: 12,
            samples_in_split: 12,
            samples_not_selected: 0,
            samples_without_reference: 0,
            samples_without_xracer: 0,
            sources: vec![
                SourceMetrics {
                    source: SOURCE_CANDIDATE.into(),
                    weights_sha256: Some("a".repeat(64)),
                    filled_nearest: false,
                    headline: candidate,
                },
                SourceMetrics {
                    source: SOURCE_XRACER.into(),
                    weights_sha256: None,
                    filled_nearest: true,
                    headline: xracer,
                },
            ],
            checks: d.checks,
            validated: d.validated,
            reason: d.reason,
            config: cfg,
            finished_unix_ms: 1,
            duration_s: 2.5,
        };
        let back = GateReport::from_json(&report.to_json().unwrap()).unwrap();
        assert_eq!(back, report);
        let md = report.to_markdown();
        assert!(
            md.starts_with("# Validation gate: candidate `aaaaaaaaaaaa`: REJECTED"),
            "{md}"
        );
        assert!(md.contains("No production model (first model)"), "{md}");
        assert!(
            md.contains("| candidate `aaaaaaaaaaaa` | 0.0600 | 0.9500 | 0.5000 |"),
            "{md}"
        );
        assert!(md.contains("| xracer (filled) | 0.0500 |"), "{md}");
        assert!(
            md.contains("| traversability MSE vs X-Racer | 0.0600 | xracer 0.0500 | < 0.0500 | 1.200 | **FAIL** |"),
            "{md}"
        );
        assert!(md.contains("| elevation MAE vs X-Racer |"), "{md}");
    }
}
