//! The evaluation report (paper Section IV): map sources scored against a reference over many
//! samples, as the paper's Tables II and III and Figures 8–10, in Markdown, PNG and JSON.
//!
//! Input: one robot-centric [`GridMap`] per sample on the label grid, with layers named
//! `<source>/<layer>`, layer ∈ {`elevation`, `traversability`, `reliability`}. The reference
//! (`hindsight`, the paper's pseudo ground truth, or `truth`, the simulator's) gives the targets;
//! every other listed source (`xracer`, `truth`, `model:<name>`) is scored with the shared
//! [`crate::metrics`], so the report, the hub's gate and training read the same formulas.
//!
//! Which cells count (decisions the paper leaves open, kept in [`EvalConfig`]):
//!
//! - **Elevation** is scored where the reference elevation is known (hindsight: NaN where no
//!   map of the window measured the cell), weighted by the reference reliability for WMAE.
//! - **Traversability** is scored where the reference reliability is at least
//!   [`EvalConfig::traversability_min_reliability`] and the value is known. Algorithm 1 sets a
//!   hindsight label's traversability to 0 ("traversable") where no measurement passed the
//!   fusion's confidence threshold; those zeros are defaults, not observations, and scoring them
//!   would reward any map that predicts "safe" where nobody looked. The default threshold is the
//!   fusion's own ([`crate::HindsightConfig::paper`]'s `confidence_threshold`, 0.5): the label's
//!   reliability is the window's maximum, so a cell at or above it had at least one measurement
//!   that the fusion accepted. Set 0.0 to score every known cell as the paper's equations read
//!   literally. A reference without a reliability layer (`truth`) is scored wherever it is known,
//!   with weight 1 (WMSE = MSE, WMAE = MAE).
//! - **X-Racer** is scored "with nearest-neighbour filling" (Section IV-B): its unknown cells
//!   are filled from the nearest known cell before scoring ([`gridmap::filter::inpaint_nearest`]),
//!   for the sources in [`EvalConfig::nearest_fill`].
//! - **Observed / unobserved** (Fig. 10): a cell is observed where the raw, unfilled X-Racer
//!   map ([`EvalConfig::observed_source`]) has an elevation, the same mask for every source. A
//!   sample without that source adds to the totals only and is counted in
//!   [`EvalReport::samples_without_observed_mask`].
//!
//! A sample without any reference layer is skipped (counted, not an error); a sample without any
//! layer of a scored source is skipped for that source. A source or reference with some but not
//! all of its required layers, or a sample on another grid, is an [`EvalError`].

mod markdown;
pub mod plot;
pub mod predictions;
mod report;

#[cfg(test)]
mod tests;

use std::path::{Path, PathBuf};

use gridmap::{GridMap, MapFrame};
use serde::{Deserialize, Serialize};

use crate::metrics::{
    CellErrorMap, DistanceBins, ElevationInput, MetricsAccumulator, MetricsConfig, MetricsError,
    TraversabilityInput, pool_bands,
};

pub use markdown::Figure;
pub use predictions::{
    PREDICTIONS_FORMAT, PredictionMeta, PredictionSet, PredictionSetError, RawTensor,
    write_prediction_set,
};
pub use report::{EvalReport, SkipCounts, SourceReport};

/// The paper's reference: the hindsight labels.
pub const REFERENCE_HINDSIGHT: &str = "hindsight";
/// The simulator's ground truth (only in some samples).
pub const SOURCE_TRUTH: &str = "truth";
/// X-Racer's online map at the sample time.
pub const SOURCE_XRACER: &str = "xracer";
/// Layer suffix of elevations (heights relative to the sample frame).
pub const LAYER_ELEVATION: &str = "elevation";
/// Layer suffix of traversability risk (0 safe .. 1 untraversable).
pub const LAYER_TRAVERSABILITY: &str = "traversability";
/// Layer suffix of reliability (0 none .. 1).
pub const LAYER_RELIABILITY: &str = "reliability";

/// The name of a source's layer in a sample map, `<source>/<layer>`.
pub fn layer_name(source: &str, layer: &str) -> String {
    format!("{source}/{layer}")
}

/// Errors of the evaluation and its report.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A setting is out of range or inconsistent.
    #[error("invalid evaluation setting: {0}")]
    Config(String),
    /// A sample has some of a source's layers but not a required one.
    #[error(
        "sample #{sample} (stamp {stamp_ns} ns) has layers of `{source_name}` but no `{layer}`; \
         every scored source and the reference need `<source>/elevation` and \
         `<source>/traversability` (map layers: [{available}])"
    )]
    MissingLayer {
        /// Index of the sample in the order added (0-based).
        sample: u64,
        /// The sample map's timestamp.
        stamp_ns: u64,
        /// The source whose layer is missing.
        source_name: String,
        /// The missing layer's full name.
        layer: String,
        /// The layers the map has, comma-separated.
        available: String,
    },
    /// A sample is not on the grid of the first sample, or not robot-centric.
    #[error(
        "sample #{sample} (stamp {stamp_ns} ns): {reason}; every sample must be a robot-centric \
         map on the same label grid"
    )]
    Geometry {
        /// Index of the sample in the order added (0-based).
        sample: u64,
        /// The sample map's timestamp.
        stamp_ns: u64,
        /// What differs.
        reason: String,
    },
    /// The metrics rejected an input (a bug: the layers of one map always match in length).
    #[error("metrics of `{source_name}`: {source}")]
    Metrics {
        /// The source being scored.
        source_name: String,
        /// Cause.
        source: MetricsError,
    },
    /// Creating a directory or writing a file failed.
    #[error("cannot write {path}: {source}")]
    Io {
        /// Destination.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Drawing or encoding a plot failed.
    #[error("cannot draw plot {figure}: {reason}")]
    Plot {
        /// Which plot.
        figure: String,
        /// Cause.
        reason: String,
    },
    /// Encoding or decoding the JSON report failed.
    #[error("JSON report: {0}")]
    Json(#[from] serde_json::Error),
}

/// Settings of an evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalConfig {
    /// The source that gives the targets (`hindsight` as the paper, or `truth`).
    pub reference: String,
    /// The sources to score, in report order.
    pub sources: Vec<String>,
    /// Fatal risk and the base (1 m) distance band width.
    pub metrics: MetricsConfig,
    /// Width of the distance bands in the report's band table and the JSON's `bands`, metres; a
    /// whole multiple of `metrics.bin_width_m` (default 5 m: 0–5, 5–10, …).
    pub report_band_width_m: f64,
    /// Traversability is scored where the reference reliability is at least this (see the
    /// module documentation; 0.0 scores every known cell).
    pub traversability_min_reliability: f32,
    /// Sources whose unknown cells are filled from the nearest known cell before scoring.
    pub nearest_fill: Vec<String>,
    /// The source whose raw elevation defines the observed cells.
    pub observed_source: String,
}

impl EvalConfig {
    /// The paper's setting: scoring `sources` against `reference`, X-Racer filled, 5 m bands.
    pub fn new(reference: impl Into<String>, sources: Vec<String>) -> Self {
        Self {
            reference: reference.into(),
            sources,
            metrics: MetricsConfig::default(),
            report_band_width_m: 5.0,
            traversability_min_reliability: crate::HindsightConfig::paper().confidence_threshold,
            nearest_fill: vec![SOURCE_XRACER.to_string()],
            observed_source: SOURCE_XRACER.to_string(),
        }
    }

    fn validate(&self) -> Result<(), EvalError> {
        let bad_name = |n: &str| n.is_empty() || n.contains('/');
        if bad_name(&self.reference) {
            return Err(EvalError::Config(format!(
                "reference name `{}` must be non-empty and without `/`",
                self.reference
            )));
        }
        for (i, s) in self.sources.iter().enumerate() {
            if bad_name(s) {
                return Err(EvalError::Config(format!(
                    "source name `{s}` must be non-empty and without `/`"
                )));
            }
            if *s == self.reference {
                return Err(EvalError::Config(format!(
                    "`{s}` is the reference; it cannot also be scored against itself"
                )));
            }
            if self.sources[..i].contains(s) {
                return Err(EvalError::Config(format!("source `{s}` is listed twice")));
            }
        }
        if !self.traversability_min_reliability.is_finite() {
            return Err(EvalError::Config(format!(
                "traversability_min_reliability {} must be finite",
                self.traversability_min_reliability
            )));
        }
        // Validates both widths and that one is a whole multiple of the other.
        pool_bands(&[], self.metrics.bin_width_m, self.report_band_width_m)
            .map_err(|e| EvalError::Config(e.to_string()))?;
        Ok(())
    }
}

/// What [`Evaluation::add_sample`] did with a sample.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SampleOutcome {
    /// Scored; the listed sources were absent from the sample and skipped for it.
    Scored {
        /// Sources without any layer in the sample.
        absent_sources: Vec<String>,
    },
    /// Not scored at all.
    Skipped {
        /// Why, for people.
        reason: String,
    },
}

/// The label grid all samples share.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Grid {
    rows: usize,
    cols: usize,
    resolution: f64,
}

#[derive(Debug, Clone)]
struct SourceState {
    name: String,
    acc: MetricsAccumulator,
    scored: u64,
    absent: u64,
}

/// Scores map sources against a reference over many samples.
#[derive(Debug, Clone)]
pub struct Evaluation {
    config: EvalConfig,
    grid: Option<Grid>,
    sources: Vec<SourceState>,
    samples_added: u64,
    samples_scored: u64,
    skipped_no_reference: u64,
    samples_without_observed: u64,
}

/// The files [`Evaluation::write_report`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct WrittenReport {
    /// The Markdown report.
    pub markdown: PathBuf,
    /// The same numbers as JSON ([`EvalReport::to_json`]).
    pub json: PathBuf,
    /// The plots, next to the Markdown.
    pub plots: Vec<PathBuf>,
}

/// File name of the Markdown report in [`Evaluation::write_report`]'s directory.
pub const REPORT_MARKDOWN: &str = "report.md";
/// File name of the JSON report.
pub const REPORT_JSON: &str = "report.json";

/// Borrowed, checked layers of one source in one sample.
struct SourceLayers<'a> {
    elevation: &'a [f32],
    traversability: &'a [f32],
    reliability: Option<&'a [f32]>,
}

impl Evaluation {
    /// An empty evaluation.
    pub fn new(config: EvalConfig) -> Result<Self, EvalError> {
        config.validate()?;
        let sources = config
            .sources
            .iter()
            .map(|name| {
                Ok(SourceState {
                    name: name.clone(),
                    acc: empty_accumulator(&config, name, None)?,
                    scored: 0,
                    absent: 0,
                })
            })
            .collect::<Result<_, EvalError>>()?;
        Ok(Self {
            config,
            grid: None,
            sources,
            samples_added: 0,
            samples_scored: 0,
            skipped_no_reference: 0,
            samples_without_observed: 0,
        })
    }

    /// The settings.
    pub fn config(&self) -> &EvalConfig {
        &self.config
    }

    /// Cell size of the label grid, metres (`None` before the first sample).
    pub fn resolution_m(&self) -> Option<f64> {
        self.grid.map(|g| g.resolution)
    }

    /// Scores one sample. On an error nothing is counted and the evaluation is unchanged.
    pub fn add_sample(&mut self, map: &GridMap) -> Result<SampleOutcome, EvalError> {
        let sample = self.samples_added;
        let stamp_ns = map.timestamp_ns();
        let grid = self.check_geometry(map, sample, stamp_ns)?;
        let reference = self.config.reference.clone();
        let Some(target) = source_layers(map, &reference, sample)? else {
            self.lock_grid(grid)?;
            self.samples_added += 1;
            self.skipped_no_reference += 1;
            return Ok(SampleOutcome::Skipped {
                reason: format!("no `{reference}/*` layer: the reference is absent"),
            });
        };
        // Check every source before touching any accumulator, so an error leaves no trace.
        let mut predictions = Vec::with_capacity(self.sources.len());
        for s in &self.sources {
            predictions.push(source_layers(map, &s.name, sample)?);
        }
        self.lock_grid(grid)?;

        let observed: Option<Vec<bool>> = map
            .layer(&layer_name(&self.config.observed_source, LAYER_ELEVATION))
            .ok()
            .map(|e| e.iter().map(|v| v.is_finite()).collect());
        let trav_valid: Option<Vec<bool>> = target.reliability.map(|r| {
            let min = self.config.traversability_min_reliability;
            r.iter().map(|&c| c >= min).collect()
        });

        let mut absent_sources = Vec::new();
        for (state, layers) in self.sources.iter_mut().zip(&predictions) {
            let Some(layers) = layers else {
                state.absent += 1;
                absent_sources.push(state.name.clone());
                continue;
            };
            let fill = self.config.nearest_fill.contains(&state.name);
            let filled = |data: &[f32]| {
                let mut v = data.to_vec();
                gridmap::filter::inpaint_nearest(&mut v, grid.rows, grid.cols, None);
                v
            };
            let (trav, elev) = if fill {
                (
                    std::borrow::Cow::Owned(filled(layers.traversability)),
                    std::borrow::Cow::Owned(filled(layers.elevation)),
                )
            } else {
                (
                    std::borrow::Cow::Borrowed(layers.traversability),
                    std::borrow::Cow::Borrowed(layers.elevation),
                )
            };
            let metrics_err = |source| EvalError::Metrics {
                source_name: state.name.clone(),
                source,
            };
            state
                .acc
                .add_traversability(TraversabilityInput {
                    prediction: &trav,
                    target: target.traversability,
                    reliability: target.reliability,
                    valid: trav_valid.as_deref(),
                })
                .map_err(metrics_err)?;
            state
                .acc
                .add_elevation(ElevationInput {
                    prediction: &elev,
                    target: target.elevation,
                    reliability: target.reliability,
                    valid: None,
                    observed: observed.as_deref(),
                })
                .map_err(metrics_err)?;
            state.scored += 1;
        }
        self.samples_added += 1;
        self.samples_scored += 1;
        if observed.is_none() {
            self.samples_without_observed += 1;
        }
        Ok(SampleOutcome::Scored { absent_sources })
    }

    fn check_geometry(&self, map: &GridMap, sample: u64, stamp_ns: u64) -> Result<Grid, EvalError> {
        let g = map.geometry();
        let err = |reason: String| EvalError::Geometry {
            sample,
            stamp_ns,
            reason,
        };
        if g.frame() != MapFrame::RobotCentric {
            return Err(err(format!(
                "the map is {:?}, not robot-centric",
                g.frame()
            )));
        }
        let grid = Grid {
            rows: g.rows(),
            cols: g.cols(),
            resolution: g.resolution(),
        };
        if let Some(first) = self.grid {
            let same_res = (first.resolution - grid.resolution).abs() <= 1e-9 * first.resolution;
            if first.rows != grid.rows || first.cols != grid.cols || !same_res {
                return Err(err(format!(
                    "grid {}x{} at {} m differs from the first sample's {}x{} at {} m",
                    grid.rows, grid.cols, grid.resolution, first.rows, first.cols, first.resolution
                )));
            }
        }
        Ok(grid)
    }

    /// Fixes the grid at the first sample and lays the accumulators out on it.
    fn lock_grid(&mut self, grid: Grid) -> Result<(), EvalError> {
        if self.grid.is_some() {
            return Ok(());
        }
        for s in &mut self.sources {
            s.acc = empty_accumulator(&self.config, &s.name, Some(grid))?;
        }
        self.grid = Some(grid);
        Ok(())
    }

    /// The numbers so far.
    pub fn report(&self) -> EvalReport {
        let sources = self
            .sources
            .iter()
            .map(|s| {
                let band_sums = s.acc.band_sums();
                let bands = pool_bands(
                    &band_sums,
                    self.config.metrics.bin_width_m,
                    self.config.report_band_width_m,
                )
                // Both widths were validated in `new`; an empty table is the safe fallback.
                .map(|b| b.iter().map(|x| x.summary()).collect())
                .unwrap_or_default();
                SourceReport {
                    source: s.name.clone(),
                    filled_nearest: self.config.nearest_fill.contains(&s.name),
                    samples_scored: s.scored,
                    skipped: SkipCounts {
                        no_reference: self.skipped_no_reference,
                        source_absent: s.absent,
                    },
                    metrics: s.acc.report(),
                    band_width_m: self.config.report_band_width_m,
                    bands,
                    band_sums,
                }
            })
            .collect();
        EvalReport {
            reference: self.config.reference.clone(),
            config: self.config.clone(),
            samples_added: self.samples_added,
            samples_scored: self.samples_scored,
            samples_skipped_no_reference: self.skipped_no_reference,
            samples_without_observed_mask: self.samples_without_observed,
            sources,
        }
    }

    /// Per-cell traversability squared error and elevation absolute error of a source, summed
    /// over its samples (Fig. 8); `None` for a source not configured.
    pub fn error_maps(&self, source: &str) -> Option<(&CellErrorMap, &CellErrorMap)> {
        self.sources.iter().find(|s| s.name == source).map(|s| {
            (
                s.acc.traversability_error_map(),
                s.acc.elevation_error_map(),
            )
        })
    }

    /// Writes `report.md`, `report.json` and the PNG plots into `dir` (created if needed).
    pub fn write_report(&self, dir: &Path) -> Result<WrittenReport, EvalError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| EvalError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let report = self.report();
        let mut figures = Vec::new();
        let mut plots = Vec::new();
        for plot::Rendered { file, caption, png } in plot::render_all(self, &report)? {
            let path = dir.join(file);
            std::fs::write(&path, png).map_err(io(&path))?;
            figures.push(Figure {
                file: file.to_string(),
                caption,
            });
            plots.push(path);
        }
        let markdown = dir.join(REPORT_MARKDOWN);
        std::fs::write(&markdown, report.to_markdown(&figures)).map_err(io(&markdown))?;
        let json = dir.join(REPORT_JSON);
        std::fs::write(&json, report.to_json()?).map_err(io(&json))?;
        Ok(WrittenReport {
            markdown,
            json,
            plots,
        })
    }
}

fn empty_accumulator(
    config: &EvalConfig,
    source: &str,
    grid: Option<Grid>,
) -> Result<MetricsAccumulator, EvalError> {
    let err = |source_err| EvalError::Metrics {
        source_name: source.to_string(),
        source: source_err,
    };
    // Before the first sample the accumulators have no cell; they are replaced at the first one.
    let (rows, cols, res) = grid.map_or((0, 0, 1.0), |g| (g.rows, g.cols, g.resolution));
    let bins = DistanceBins::new(rows, cols, res, config.metrics.bin_width_m).map_err(err)?;
    MetricsAccumulator::new(config.metrics, bins).map_err(err)
}

/// A source's layers in a sample: `None` when it has none at all; an error when it has some
/// but lacks elevation or traversability.
fn source_layers<'a>(
    map: &'a GridMap,
    source: &str,
    sample: u64,
) -> Result<Option<SourceLayers<'a>>, EvalError> {
    let prefix = format!("{source}/");
    if !map.layer_names().any(|n| n.starts_with(&prefix)) {
        return Ok(None);
    }
    let required = |layer: &str| {
        let name = layer_name(source, layer);
        map.layer(&name).map_err(|_| EvalError::MissingLayer {
            sample,
            stamp_ns: map.timestamp_ns(),
            source_name: source.to_string(),
            layer: name,
            available: map.layer_names().collect::<Vec<_>>().join(", "),
        })
    };
    Ok(Some(SourceLayers {
        elevation: required(LAYER_ELEVATION)?,
        traversability: required(LAYER_TRAVERSABILITY)?,
        reliability: map.layer(&layer_name(source, LAYER_RELIABILITY)).ok(),
    }))
}
