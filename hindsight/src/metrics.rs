//! The paper's map metrics (Section IV-B/C), shared by training, evaluation, the hub's validation
//! gate and the edge's shadow mode, so that every place reports the same numbers.
//!
//! - Traversability: MSE = Σ(p − t)² / N and the reliability-weighted WMSE = Σ C·(p − t)² / N
//!   (paper Eq. for WMSE: normalised by the cell count N, not by ΣC; [`ErrorSums`] also offers the
//!   ΣC-normalised mean). Hazard detection: a cell is a hazard when its risk reaches the fatal risk
//!   value, in prediction and target alike; precision, recall and F1 of the predicted hazards.
//! - Elevation: MAE = Σ|p − t| / N and WMAE = Σ C·|p − t| / N, also split into observed and
//!   unobserved cells by a mask.
//! - Each in total and per distance band (1 m by default) from the vehicle, which is the map
//!   centre of a robot-centric map; per-cell error maps averaged over all samples.
//!
//! A cell counts when its validity mask (if given) is true and both prediction and target are
//! finite (NaN = unknown). Cells whose target is valid but whose prediction is unknown are counted
//! apart ([`MetricsReport`]'s `missing_prediction`), never as zero error. Weights that are not
//! finite and positive count as 0. Every mean over no cell is `None` (`null` in JSON), never 0
//! and never a panic. Sums are pooled over all cells of all samples (micro-averages).

use gridmap::GridGeometry;
use serde::{Deserialize, Serialize};

/// Errors of the metric accumulation.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MetricsError {
    /// An input slice does not hold one value per cell.
    #[error("{what} has {got} values but the {rows}x{cols} grid needs {expected}")]
    LengthMismatch {
        /// Which input.
        what: &'static str,
        /// Rows of the grid.
        rows: usize,
        /// Columns of the grid.
        cols: usize,
        /// Cells of the grid.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// A configuration value is out of range, or two accumulators differ in their layout.
    #[error("invalid metrics setting: {0}")]
    Config(String),
}

/// Sums behind a mean error (absolute or squared), plain and weighted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ErrorSums {
    /// Cells counted (N).
    pub count: u64,
    /// Σ error.
    pub sum: f64,
    /// Σ weight · error.
    pub weighted_sum: f64,
    /// Σ weight.
    pub weight_sum: f64,
}

impl ErrorSums {
    #[inline]
    fn add(&mut self, err: f64, weight: f64) {
        self.count += 1;
        self.sum += err;
        self.weighted_sum += weight * err;
        self.weight_sum += weight;
    }

    /// Adds another set of sums.
    pub fn merge(&mut self, other: &ErrorSums) {
        self.count += other.count;
        self.sum += other.sum;
        self.weighted_sum += other.weighted_sum;
        self.weight_sum += other.weight_sum;
    }

    /// Σ error / N (MSE or MAE); `None` over no cell.
    pub fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }

    /// Σ weight · error / N, the paper's WMSE / WMAE; `None` over no cell.
    pub fn weighted_mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.weighted_sum / self.count as f64)
    }

    /// Σ weight · error / Σ weight; `None` when the weights sum to 0.
    pub fn weight_normalised_mean(&self) -> Option<f64> {
        (self.weight_sum > 0.0).then(|| self.weighted_sum / self.weight_sum)
    }
}

/// Confusion counts of hazard detection at the fatal risk value.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct HazardCounts {
    /// Hazard predicted and present.
    pub true_positive: u64,
    /// Hazard predicted, not present.
    pub false_positive: u64,
    /// Hazard present, not predicted.
    pub false_negative: u64,
    /// Neither.
    pub true_negative: u64,
}

impl HazardCounts {
    #[inline]
    fn add(&mut self, predicted: bool, actual: bool) {
        match (predicted, actual) {
            (true, true) => self.true_positive += 1,
            (true, false) => self.false_positive += 1,
            (false, true) => self.false_negative += 1,
            (false, false) => self.true_negative += 1,
        }
    }

    /// Adds other counts.
    pub fn merge(&mut self, other: &HazardCounts) {
        self.true_positive += other.true_positive;
        self.false_positive += other.false_positive;
        self.false_negative += other.false_negative;
        self.true_negative += other.true_negative;
    }

    /// TP / (TP + FP); `None` when nothing was predicted a hazard.
    pub fn precision(&self) -> Option<f64> {
        let d = self.true_positive + self.false_positive;
        (d > 0).then(|| self.true_positive as f64 / d as f64)
    }

    /// TP / (TP + FN); `None` when no hazard was present.
    pub fn recall(&self) -> Option<f64> {
        let d = self.true_positive + self.false_negative;
        (d > 0).then(|| self.true_positive as f64 / d as f64)
    }

    /// 2·TP / (2·TP + FP + FN), the harmonic mean of precision and recall where both exist and 0
    /// where hazards were present or predicted but never matched; `None` when there were none
    /// in either.
    pub fn f1(&self) -> Option<f64> {
        let d = 2 * self.true_positive + self.false_positive + self.false_negative;
        (d > 0).then(|| 2.0 * self.true_positive as f64 / d as f64)
    }
}

/// The distance band of every cell of a robot-centric grid: band `k` holds cells whose centre
/// lies at `[k·w, (k+1)·w)` metres from the map centre (the vehicle).
#[derive(Debug, Clone, PartialEq)]
pub struct DistanceBins {
    rows: usize,
    cols: usize,
    bin_width_m: f64,
    bins: usize,
    cell_bin: Vec<u32>,
}

impl DistanceBins {
    /// Bands for a `rows x cols` grid of `resolution_m` cells.
    pub fn new(
        rows: usize,
        cols: usize,
        resolution_m: f64,
        bin_width_m: f64,
    ) -> Result<Self, MetricsError> {
        if !(resolution_m.is_finite() && resolution_m > 0.0) {
            return Err(MetricsError::Config(format!(
                "resolution {resolution_m} m must be finite and positive"
            )));
        }
        if !(bin_width_m.is_finite() && bin_width_m > 0.0) {
            return Err(MetricsError::Config(format!(
                "bin width {bin_width_m} m must be finite and positive"
            )));
        }
        let mut cell_bin = Vec::with_capacity(rows * cols);
        for r in 0..rows {
            let y = (r as f64 + 0.5 - rows as f64 * 0.5) * resolution_m;
            for c in 0..cols {
                let x = (c as f64 + 0.5 - cols as f64 * 0.5) * resolution_m;
                cell_bin.push((x.hypot(y) / bin_width_m).floor() as u32);
            }
        }
        let bins = cell_bin.iter().max().map_or(0, |&b| b as usize + 1);
        Ok(Self {
            rows,
            cols,
            bin_width_m,
            bins,
            cell_bin,
        })
    }

    /// Bands for a grid geometry.
    pub fn for_geometry(geometry: &GridGeometry, bin_width_m: f64) -> Result<Self, MetricsError> {
        Self::new(
            geometry.rows(),
            geometry.cols(),
            geometry.resolution(),
            bin_width_m,
        )
    }

    /// Number of bands.
    pub fn len(&self) -> usize {
        self.bins
    }

    /// Whether the grid has no cell.
    pub fn is_empty(&self) -> bool {
        self.bins == 0
    }

    /// Cells per grid.
    pub fn cells(&self) -> usize {
        self.cell_bin.len()
    }

    /// Band of a cell (row-major index).
    pub fn bin_of(&self, cell: usize) -> usize {
        self.cell_bin[cell] as usize
    }

    /// Distance range `[lo, hi)` of a band, metres.
    pub fn range_m(&self, bin: usize) -> (f64, f64) {
        (
            bin as f64 * self.bin_width_m,
            (bin + 1) as f64 * self.bin_width_m,
        )
    }

    fn check(&self, what: &'static str, len: usize) -> Result<(), MetricsError> {
        if len == self.cell_bin.len() {
            Ok(())
        } else {
            Err(MetricsError::LengthMismatch {
                what,
                rows: self.rows,
                cols: self.cols,
                expected: self.cell_bin.len(),
                got: len,
            })
        }
    }
}

/// A per-cell mean error over many samples (the paper's Fig. 8 error maps).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellErrorMap {
    /// Rows of the grid.
    pub rows: usize,
    /// Columns of the grid.
    pub cols: usize,
    /// Σ error per cell, row-major.
    pub sum: Vec<f64>,
    /// Samples counted per cell.
    pub count: Vec<u64>,
}

impl CellErrorMap {
    fn new(rows: usize, cols: usize) -> Self {
        Self {
            rows,
            cols,
            sum: vec![0.0; rows * cols],
            count: vec![0; rows * cols],
        }
    }

    /// Mean error per cell, row-major; NaN where no sample counted.
    pub fn mean_map(&self) -> Vec<f32> {
        self.sum
            .iter()
            .zip(&self.count)
            .map(|(&s, &n)| {
                if n > 0 {
                    (s / n as f64) as f32
                } else {
                    f32::NAN
                }
            })
            .collect()
    }

    fn merge(&mut self, other: &CellErrorMap) {
        for (a, b) in self.sum.iter_mut().zip(&other.sum) {
            *a += b;
        }
        for (a, b) in self.count.iter_mut().zip(&other.count) {
            *a += b;
        }
    }
}

/// Settings of the metrics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MetricsConfig {
    /// The fatal risk value: a cell is a hazard when its traversability risk reaches it
    /// (X-Racer's own threshold, paper Section IV-C).
    pub fatal_risk: f32,
    /// Width of a distance band, metres (the paper's 1 m bins, Fig. 9).
    pub bin_width_m: f64,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        Self {
            fatal_risk: gridmap::risk::RiskConfig::default().fatal_risk as f32,
            bin_width_m: 1.0,
        }
    }
}

/// One sample's traversability prediction and target.
#[derive(Debug, Clone, Copy)]
pub struct TraversabilityInput<'a> {
    /// Predicted risk per cell.
    pub prediction: &'a [f32],
    /// Target risk per cell.
    pub target: &'a [f32],
    /// Target reliability per cell: the weights of WMSE (`None`: all 1).
    pub reliability: Option<&'a [f32]>,
    /// Cells to evaluate (`None`: all).
    pub valid: Option<&'a [bool]>,
}

/// One sample's elevation prediction and target.
#[derive(Debug, Clone, Copy)]
pub struct ElevationInput<'a> {
    /// Predicted elevation per cell.
    pub prediction: &'a [f32],
    /// Target elevation per cell.
    pub target: &'a [f32],
    /// Target reliability per cell: the weights of WMAE (`None`: all 1).
    pub reliability: Option<&'a [f32]>,
    /// Cells to evaluate (`None`: all).
    pub valid: Option<&'a [bool]>,
    /// Cells with a LiDAR measurement (paper Fig. 10's observed / unobserved split; `None`: no
    /// split).
    pub observed: Option<&'a [bool]>,
}

/// Traversability numbers over a set of cells.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TraversabilitySummary {
    /// Cells counted.
    pub cells: u64,
    /// Mean squared error.
    pub mse: Option<f64>,
    /// Reliability-weighted mean squared error (Σ C·e² / N).
    pub wmse: Option<f64>,
    /// Hazard-detection precision.
    pub hazard_precision: Option<f64>,
    /// Hazard-detection recall.
    pub hazard_recall: Option<f64>,
    /// Hazard-detection F1.
    pub hazard_f1: Option<f64>,
    /// The confusion counts behind them.
    pub hazard_counts: HazardCounts,
}

impl TraversabilitySummary {
    fn of(e: &ErrorSums, h: &HazardCounts) -> Self {
        Self {
            cells: e.count,
            mse: e.mean(),
            wmse: e.weighted_mean(),
            hazard_precision: h.precision(),
            hazard_recall: h.recall(),
            hazard_f1: h.f1(),
            hazard_counts: *h,
        }
    }
}

/// Elevation numbers over a set of cells.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ElevationSummary {
    /// Cells counted.
    pub cells: u64,
    /// Mean absolute error, metres.
    pub mae: Option<f64>,
    /// Reliability-weighted mean absolute error (Σ C·|e| / N), metres.
    pub wmae: Option<f64>,
}

impl ElevationSummary {
    fn of(e: &ErrorSums) -> Self {
        Self {
            cells: e.count,
            mae: e.mean(),
            wmae: e.weighted_mean(),
        }
    }
}

/// One distance band's numbers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DistanceBand {
    /// Inner edge, metres.
    pub from_m: f64,
    /// Outer edge, metres.
    pub to_m: f64,
    /// Traversability in the band.
    pub traversability: TraversabilitySummary,
    /// Elevation in the band.
    pub elevation: ElevationSummary,
    /// Elevation over the band's observed cells.
    pub elevation_observed: ElevationSummary,
    /// Elevation over the band's unobserved cells.
    pub elevation_unobserved: ElevationSummary,
}

/// Everything one map source scored on a split, ready for JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsReport {
    /// Samples with traversability added.
    pub traversability_samples: u64,
    /// Samples with elevation added.
    pub elevation_samples: u64,
    /// The settings.
    pub config: MetricsConfig,
    /// Traversability over all cells.
    pub traversability: TraversabilitySummary,
    /// Elevation over all cells.
    pub elevation: ElevationSummary,
    /// Elevation over observed cells.
    pub elevation_observed: ElevationSummary,
    /// Elevation over unobserved cells.
    pub elevation_unobserved: ElevationSummary,
    /// Cells with a valid target but an unknown traversability prediction (not scored).
    pub missing_traversability_prediction: u64,
    /// Cells with a valid target but an unknown elevation prediction (not scored).
    pub missing_elevation_prediction: u64,
    /// Per distance band, from the vehicle outwards.
    pub bands: Vec<DistanceBand>,
}

/// Accumulates the metrics of many samples of one map source (pooled over all cells).
#[derive(Debug, Clone)]
pub struct MetricsAccumulator {
    config: MetricsConfig,
    bins: DistanceBins,
    trav_samples: u64,
    elev_samples: u64,
    trav: Vec<ErrorSums>,
    hazard: Vec<HazardCounts>,
    elev: Vec<ErrorSums>,
    elev_observed: Vec<ErrorSums>,
    elev_unobserved: Vec<ErrorSums>,
    missing_trav: u64,
    missing_elev: u64,
    trav_cells: CellErrorMap,
    elev_cells: CellErrorMap,
}

/// Whether a cell is scored, and the weight it carries.
#[inline]
fn cell_weight(i: usize, p: f32, t: f32, valid: Option<&[bool]>, w: Option<&[f32]>) -> Scored {
    if valid.is_some_and(|v| !v[i]) || !t.is_finite() {
        return Scored::No;
    }
    if !p.is_finite() {
        return Scored::MissingPrediction;
    }
    let w = w.map_or(1.0, |w| {
        let w = w[i];
        if w.is_finite() && w > 0.0 {
            w as f64
        } else {
            0.0
        }
    });
    Scored::Yes(w)
}

enum Scored {
    No,
    MissingPrediction,
    Yes(f64),
}

impl MetricsAccumulator {
    /// An empty accumulator for maps laid out as `bins` describes.
    pub fn new(config: MetricsConfig, bins: DistanceBins) -> Result<Self, MetricsError> {
        if !config.fatal_risk.is_finite() {
            return Err(MetricsError::Config(format!(
                "fatal risk {} must be finite",
                config.fatal_risk
            )));
        }
        let n = bins.len();
        Ok(Self {
            config,
            trav_samples: 0,
            elev_samples: 0,
            trav: vec![ErrorSums::default(); n],
            hazard: vec![HazardCounts::default(); n],
            elev: vec![ErrorSums::default(); n],
            elev_observed: vec![ErrorSums::default(); n],
            elev_unobserved: vec![ErrorSums::default(); n],
            missing_trav: 0,
            missing_elev: 0,
            trav_cells: CellErrorMap::new(bins.rows, bins.cols),
            elev_cells: CellErrorMap::new(bins.rows, bins.cols),
            bins,
        })
    }

    /// The distance bands.
    pub fn bins(&self) -> &DistanceBins {
        &self.bins
    }

    /// Adds one sample's traversability.
    pub fn add_traversability(&mut self, x: TraversabilityInput<'_>) -> Result<(), MetricsError> {
        let b = &self.bins;
        b.check("traversability prediction", x.prediction.len())?;
        b.check("traversability target", x.target.len())?;
        if let Some(w) = x.reliability {
            b.check("traversability reliability", w.len())?;
        }
        if let Some(v) = x.valid {
            b.check("traversability mask", v.len())?;
        }
        let fatal = self.config.fatal_risk;
        for (i, (&p, &t)) in x.prediction.iter().zip(x.target).enumerate() {
            match cell_weight(i, p, t, x.valid, x.reliability) {
                Scored::No => {}
                Scored::MissingPrediction => self.missing_trav += 1,
                Scored::Yes(w) => {
                    let e = f64::from(p) - f64::from(t);
                    let e2 = e * e;
                    let k = b.bin_of(i);
                    self.trav[k].add(e2, w);
                    self.hazard[k].add(p >= fatal, t >= fatal);
                    self.trav_cells.sum[i] += e2;
                    self.trav_cells.count[i] += 1;
                }
            }
        }
        self.trav_samples += 1;
        Ok(())
    }

    /// Adds one sample's elevation.
    pub fn add_elevation(&mut self, x: ElevationInput<'_>) -> Result<(), MetricsError> {
        let b = &self.bins;
        b.check("elevation prediction", x.prediction.len())?;
        b.check("elevation target", x.target.len())?;
        if let Some(w) = x.reliability {
            b.check("elevation reliability", w.len())?;
        }
        if let Some(v) = x.valid {
            b.check("elevation mask", v.len())?;
        }
        if let Some(o) = x.observed {
            b.check("elevation observed mask", o.len())?;
        }
        for (i, (&p, &t)) in x.prediction.iter().zip(x.target).enumerate() {
            match cell_weight(i, p, t, x.valid, x.reliability) {
                Scored::No => {}
                Scored::MissingPrediction => self.missing_elev += 1,
                Scored::Yes(w) => {
                    let e = (f64::from(p) - f64::from(t)).abs();
                    let k = b.bin_of(i);
                    self.elev[k].add(e, w);
                    match x.observed.map(|o| o[i]) {
                        Some(true) => self.elev_observed[k].add(e, w),
                        Some(false) => self.elev_unobserved[k].add(e, w),
                        None => {}
                    }
                    self.elev_cells.sum[i] += e;
                    self.elev_cells.count[i] += 1;
                }
            }
        }
        self.elev_samples += 1;
        Ok(())
    }

    /// Adds another accumulator's samples (e.g. from another thread); layouts must match.
    pub fn merge(&mut self, other: &MetricsAccumulator) -> Result<(), MetricsError> {
        if self.bins != other.bins || self.config != other.config {
            return Err(MetricsError::Config(
                "accumulators differ in grid, bands or fatal risk".into(),
            ));
        }
        for (a, b) in [
            (&mut self.trav, &other.trav),
            (&mut self.elev, &other.elev),
            (&mut self.elev_observed, &other.elev_observed),
            (&mut self.elev_unobserved, &other.elev_unobserved),
        ] {
            for (x, y) in a.iter_mut().zip(b) {
                x.merge(y);
            }
        }
        for (x, y) in self.hazard.iter_mut().zip(&other.hazard) {
            x.merge(y);
        }
        self.trav_samples += other.trav_samples;
        self.elev_samples += other.elev_samples;
        self.missing_trav += other.missing_trav;
        self.missing_elev += other.missing_elev;
        self.trav_cells.merge(&other.trav_cells);
        self.elev_cells.merge(&other.elev_cells);
        Ok(())
    }

    /// Per-cell traversability squared error summed over the samples.
    pub fn traversability_error_map(&self) -> &CellErrorMap {
        &self.trav_cells
    }

    /// Per-cell elevation absolute error summed over the samples.
    pub fn elevation_error_map(&self) -> &CellErrorMap {
        &self.elev_cells
    }

    /// The numbers, in total and per band.
    pub fn report(&self) -> MetricsReport {
        let total = |v: &[ErrorSums]| {
            let mut s = ErrorSums::default();
            v.iter().for_each(|x| s.merge(x));
            s
        };
        let mut hazard = HazardCounts::default();
        self.hazard.iter().for_each(|h| hazard.merge(h));
        let bands = (0..self.bins.len())
            .map(|k| {
                let (from_m, to_m) = self.bins.range_m(k);
                DistanceBand {
                    from_m,
                    to_m,
                    traversability: TraversabilitySummary::of(&self.trav[k], &self.hazard[k]),
                    elevation: ElevationSummary::of(&self.elev[k]),
                    elevation_observed: ElevationSummary::of(&self.elev_observed[k]),
                    elevation_unobserved: ElevationSummary::of(&self.elev_unobserved[k]),
                }
            })
            .collect();
        MetricsReport {
            traversability_samples: self.trav_samples,
            elevation_samples: self.elev_samples,
            config: self.config,
            traversability: TraversabilitySummary::of(&total(&self.trav), &hazard),
            elevation: ElevationSummary::of(&total(&self.elev)),
            elevation_observed: ElevationSummary::of(&total(&self.elev_observed)),
            elevation_unobserved: ElevationSummary::of(&total(&self.elev_unobserved)),
            missing_traversability_prediction: self.missing_trav,
            missing_elevation_prediction: self.missing_elev,
            bands,
        }
    }
}

/// The raw sums behind one distance band's numbers, so that bands can be pooled into wider ones
/// (or merged across runs) by adding counts, never by averaging averages.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct BandSums {
    /// Inner edge, metres.
    pub from_m: f64,
    /// Outer edge, metres.
    pub to_m: f64,
    /// Traversability squared-error sums.
    pub traversability: ErrorSums,
    /// Hazard confusion counts.
    pub hazard: HazardCounts,
    /// Elevation absolute-error sums.
    pub elevation: ErrorSums,
    /// Elevation sums over observed cells.
    pub elevation_observed: ErrorSums,
    /// Elevation sums over unobserved cells.
    pub elevation_unobserved: ErrorSums,
}

impl BandSums {
    /// Adds another band's sums; the edges widen to cover both.
    pub fn merge(&mut self, other: &BandSums) {
        self.from_m = self.from_m.min(other.from_m);
        self.to_m = self.to_m.max(other.to_m);
        self.traversability.merge(&other.traversability);
        self.hazard.merge(&other.hazard);
        self.elevation.merge(&other.elevation);
        self.elevation_observed.merge(&other.elevation_observed);
        self.elevation_unobserved.merge(&other.elevation_unobserved);
    }

    /// The band's numbers, as [`MetricsReport`]'s bands give them.
    pub fn summary(&self) -> DistanceBand {
        DistanceBand {
            from_m: self.from_m,
            to_m: self.to_m,
            traversability: TraversabilitySummary::of(&self.traversability, &self.hazard),
            elevation: ElevationSummary::of(&self.elevation),
            elevation_observed: ElevationSummary::of(&self.elevation_observed),
            elevation_unobserved: ElevationSummary::of(&self.elevation_unobserved),
        }
    }
}

/// Pools consecutive bands of width `base_width_m` into bands of `width_m` (a whole multiple of
/// it, e.g. 1 m bands into 5 m: 0–5, 5–10, …) by adding their sums. The last band may hold fewer
/// base bands; its edges are still the nominal `[k·w, (k+1)·w)`.
pub fn pool_bands(
    bands: &[BandSums],
    base_width_m: f64,
    width_m: f64,
) -> Result<Vec<BandSums>, MetricsError> {
    if !(base_width_m.is_finite() && base_width_m > 0.0 && width_m.is_finite() && width_m > 0.0) {
        return Err(MetricsError::Config(format!(
            "band widths {base_width_m} m and {width_m} m must be finite and positive"
        )));
    }
    let ratio = width_m / base_width_m;
    let group = ratio.round();
    // Pooling partial base bands would need the cells, which the sums no longer have.
    if group < 1.0 || (ratio - group).abs() > 1e-9 * ratio.max(1.0) {
        return Err(MetricsError::Config(format!(
            "band width {width_m} m is not a whole multiple of the {base_width_m} m bands; \
             choose a multiple such as {}",
            base_width_m * ratio.ceil().max(1.0)
        )));
    }
    let group = group as usize;
    Ok(bands
        .chunks(group)
        .enumerate()
        .map(|(k, chunk)| {
            let mut pooled = BandSums {
                from_m: k as f64 * width_m,
                to_m: (k + 1) as f64 * width_m,
                ..BandSums::default()
            };
            for b in chunk {
                pooled.traversability.merge(&b.traversability);
                pooled.hazard.merge(&b.hazard);
                pooled.elevation.merge(&b.elevation);
                pooled.elevation_observed.merge(&b.elevation_observed);
                pooled.elevation_unobserved.merge(&b.elevation_unobserved);
            }
            pooled
        })
        .collect())
}

impl MetricsAccumulator {
    /// The raw sums of every distance band, from the vehicle outwards.
    pub fn band_sums(&self) -> Vec<BandSums> {
        (0..self.bins.len())
            .map(|k| {
                let (from_m, to_m) = self.bins.range_m(k);
                BandSums {
                    from_m,
                    to_m,
                    traversability: self.trav[k],
                    hazard: self.hazard[k],
                    elevation: self.elev[k],
                    elevation_observed: self.elev_observed[k],
                    elevation_unobserved: self.elev_unobserved[k],
                }
            })
            .collect()
    }

    /// The numbers per band of `width_m` (a whole multiple of the accumulator's band width),
    /// pooled from the sums of the narrower bands.
    pub fn pooled_bands(&self, width_m: f64) -> Result<Vec<DistanceBand>, MetricsError> {
        Ok(
            pool_bands(&self.band_sums(), self.bins.bin_width_m, width_m)?
                .iter()
                .map(BandSums::summary)
                .collect(),
        )
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    const NAN: f32 = f32::NAN;

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() < 1e-6)
    }

    /// A 2 x 3 grid at 1 m: cell centres at x ∈ {-1, 0, 1}, y ∈ {-0.5, 0.5}; the middle column
    /// lies 0.5 m from the centre (band 0), the others 1.118 m (band 1).
    fn acc(fatal: f32) -> MetricsAccumulator {
        let bins = DistanceBins::new(2, 3, 1.0, 1.0).unwrap();
        assert_eq!(
            (0..6).map(|i| bins.bin_of(i)).collect::<Vec<_>>(),
            vec![1, 0, 1, 1, 0, 1]
        );
        MetricsAccumulator::new(
            MetricsConfig {
                fatal_risk: fatal,
                bin_width_m: 1.0,
            },
            bins,
        )
        .unwrap()
    }

    #[test]
    fn traversability_matches_direct_computation() {
        let mut a = acc(0.7);
        let pred = [0.1, 0.8, 0.5, NAN, 0.9, 0.2];
        let target = [0.0, 0.9, 0.75, 0.3, 0.6, NAN];
        let rel = [1.0, 0.5, NAN, 1.0, 0.25, 1.0];
        a.add_traversability(TraversabilityInput {
            prediction: &pred,
            target: &target,
            reliability: Some(&rel),
            valid: None,
        })
        .unwrap();
        let r = a.report();
        let t = r.traversability;
        // Scored: cells 0, 1, 2, 4 (3 has no prediction, 5 no target).
        let e2 = [0.01, 0.01, 0.0625, 0.09];
        let w = [1.0, 0.5, 0.0, 0.25];
        assert_eq!(t.cells, 4);
        assert!(close(t.mse, e2.iter().sum::<f64>() / 4.0), "{t:?}");
        let we: f64 = e2.iter().zip(w).map(|(e, w)| e * w).sum();
        assert!(close(t.wmse, we / 4.0), "{t:?}");
        // Hazards (≥ 0.7): predicted 1, 4; present 1, 2.
        assert_eq!(
            t.hazard_counts,
            HazardCounts {
                true_positive: 1,
                false_positive: 1,
                false_negative: 1,
                true_negative: 1
            }
        );
        assert!(close(t.hazard_precision, 0.5) && close(t.hazard_recall, 0.5));
        assert!(close(t.hazard_f1, 0.5));
        assert_eq!(r.missing_traversability_prediction, 1);
        // Band 0: cells 1 and 4; band 1: cells 0 and 2.
        assert!(close(r.bands[0].traversability.mse, (0.01 + 0.09) / 2.0));
        assert!(close(r.bands[1].traversability.mse, (0.01 + 0.0625) / 2.0));
        assert_eq!(r.bands[0].traversability.hazard_counts.false_positive, 1);
        assert_eq!(r.bands[1].traversability.hazard_recall, Some(0.0));
        assert_eq!(r.bands[1].traversability.hazard_precision, None);
        assert!(close(r.bands[1].traversability.hazard_f1, 0.0));
        assert_eq!((r.bands[0].from_m, r.bands[0].to_m), (0.0, 1.0));
        // Per-cell error map of one sample: its squared errors, NaN where unscored.
        let m = a.traversability_error_map().mean_map();
        assert!((m[2] - 0.0625).abs() < 1e-6 && m[3].is_nan() && m[5].is_nan());
    }

    #[test]
    fn elevation_matches_direct_computation_with_observed_split() {
        let mut a = acc(0.7);
        let pred = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let target = [1.5, 2.0, 2.0, NAN, 4.0, 7.0];
        let rel = [0.5, 1.0, 1.0, 1.0, -3.0, 0.2];
        let valid = [true, true, true, true, true, false];
        let observed = [true, false, true, true, false, true];
        a.add_elevation(ElevationInput {
            prediction: &pred,
            target: &target,
            reliability: Some(&rel),
            valid: Some(&valid),
            observed: Some(&observed),
        })
        .unwrap();
        let r = a.report();
        // Scored: 0 (|e| .5, w .5), 1 (0, 1), 2 (1, 1), 4 (1, w 0: negative weight).
        assert_eq!(r.elevation.cells, 4);
        assert!(close(r.elevation.mae, 2.5 / 4.0));
        assert!(close(r.elevation.wmae, (0.25 + 0.0 + 1.0 + 0.0) / 4.0));
        // Observed 0 and 2; unobserved 1 and 4.
        assert!(close(r.elevation_observed.mae, 1.5 / 2.0));
        assert!(close(r.elevation_unobserved.mae, 1.0 / 2.0));
        assert_eq!(r.elevation_observed.cells + r.elevation_unobserved.cells, 4);
        // Band 1 (cells 0, 2): observed only.
        assert!(close(r.bands[1].elevation.mae, 1.5 / 2.0));
        assert_eq!(r.bands[1].elevation_unobserved.mae, None);
        assert_eq!(r.missing_elevation_prediction, 0);
        // Two samples average per cell.
        a.add_elevation(ElevationInput {
            prediction: &[0.0; 6],
            target: &target,
            reliability: None,
            valid: None,
            observed: None,
        })
        .unwrap();
        let m = a.elevation_error_map().mean_map();
        assert!((m[0] - (0.5 + 1.5) / 2.0).abs() < 1e-6);
        assert!((m[5] - 7.0).abs() < 1e-6); // Only the second sample counted cell 5.
        assert_eq!(a.report().elevation_samples, 2);
    }

    #[test]
    fn empty_and_all_invalid_give_none_not_zero() {
        let mut a = acc(0.7);
        let r = a.report();
        assert_eq!(r.traversability.cells, 0);
        assert_eq!(r.traversability.mse, None);
        assert_eq!(r.traversability.hazard_f1, None);
        assert_eq!(r.elevation.mae, None);
        let v = [0.5f32; 6];
        a.add_traversability(TraversabilityInput {
            prediction: &v,
            target: &v,
            reliability: None,
            valid: Some(&[false; 6]),
        })
        .unwrap();
        a.add_elevation(ElevationInput {
            prediction: &v,
            target: &[NAN; 6],
            reliability: None,
            valid: None,
            observed: Some(&[true; 6]),
        })
        .unwrap();
        let r = a.report();
        assert_eq!((r.traversability_samples, r.elevation_samples), (1, 1));
        for s in [r.traversability]
            .iter()
            .chain(r.bands.iter().map(|b| &b.traversability))
        {
            assert_eq!((s.cells, s.mse, s.wmse), (0, None, None));
            assert_eq!(
                (s.hazard_precision, s.hazard_recall, s.hazard_f1),
                (None, None, None)
            );
        }
        assert_eq!(
            (r.elevation_observed.cells, r.elevation_observed.mae),
            (0, None)
        );
        assert!(
            a.traversability_error_map()
                .mean_map()
                .iter()
                .all(|x| x.is_nan())
        );
        // Zero weights everywhere: the ΣC-normalised mean is undefined, the paper's WMSE is 0.
        let mut b = acc(0.7);
        b.add_traversability(TraversabilityInput {
            prediction: &[0.1; 6],
            target: &[0.3; 6],
            reliability: Some(&[0.0; 6]),
            valid: None,
        })
        .unwrap();
        let r = b.report();
        assert_eq!(r.traversability.wmse, Some(0.0));
        assert_eq!(b.trav.iter().map(|s| s.weight_sum).sum::<f64>(), 0.0);
        let mut sums = ErrorSums::default();
        b.trav.iter().for_each(|s| sums.merge(s));
        assert_eq!(sums.weight_normalised_mean(), None);
        // A grid without cells and empty inputs.
        let bins = DistanceBins::new(0, 0, 0.2, 1.0).unwrap();
        assert!(bins.is_empty());
        let mut e = MetricsAccumulator::new(MetricsConfig::default(), bins).unwrap();
        e.add_traversability(TraversabilityInput {
            prediction: &[],
            target: &[],
            reliability: None,
            valid: None,
        })
        .unwrap();
        let r = e.report();
        assert!(r.bands.is_empty() && r.traversability.mse.is_none());
        // JSON: undefined means are null.
        let json = serde_json::to_value(&r).unwrap();
        assert!(json["traversability"]["mse"].is_null());
        let back: MetricsReport = serde_json::from_value(json).unwrap();
        assert_eq!(back, r);
    }

    #[test]
    fn hazard_edge_cases() {
        let none = HazardCounts::default();
        assert_eq!(
            (none.precision(), none.recall(), none.f1()),
            (None, None, None)
        );
        // Hazards present, none predicted: recall 0, precision undefined, F1 0.
        let missed = HazardCounts {
            false_negative: 3,
            true_negative: 5,
            ..none
        };
        assert_eq!(
            (missed.precision(), missed.recall(), missed.f1()),
            (None, Some(0.0), Some(0.0))
        );
        let c = HazardCounts {
            true_positive: 3,
            false_positive: 1,
            false_negative: 2,
            true_negative: 0,
        };
        let (p, r) = (0.75, 0.6);
        assert!(close(c.f1(), 2.0 * p * r / (p + r)));
        // The threshold counts as a hazard (risk ≥ fatal).
        let mut a = acc(0.5);
        a.add_traversability(TraversabilityInput {
            prediction: &[0.5; 6],
            target: &[0.5; 6],
            reliability: None,
            valid: None,
        })
        .unwrap();
        assert_eq!(a.report().traversability.hazard_counts.true_positive, 6);
    }

    #[test]
    fn bad_lengths_and_settings_are_errors() {
        let mut a = acc(0.7);
        let e = a
            .add_traversability(TraversabilityInput {
                prediction: &[0.0; 5],
                target: &[0.0; 6],
                reliability: None,
                valid: None,
            })
            .unwrap_err();
        assert!(matches!(
            e,
            MetricsError::LengthMismatch {
                expected: 6,
                got: 5,
                ..
            }
        ));
        let e = a
            .add_elevation(ElevationInput {
                prediction: &[0.0; 6],
                target: &[0.0; 6],
                reliability: None,
                valid: None,
                observed: Some(&[true; 7]),
            })
            .unwrap_err();
        assert!(matches!(e, MetricsError::LengthMismatch { got: 7, .. }));
        assert_eq!(a.report().traversability_samples, 0);
        assert!(DistanceBins::new(2, 2, 0.0, 1.0).is_err());
        assert!(DistanceBins::new(2, 2, 0.2, f64::NAN).is_err());
        let bins = DistanceBins::new(2, 2, 0.2, 1.0).unwrap();
        let cfg = MetricsConfig {
            fatal_risk: f32::NAN,
            bin_width_m: 1.0,
        };
        assert!(MetricsAccumulator::new(cfg, bins.clone()).is_err());
        let other = MetricsAccumulator::new(MetricsConfig::default(), bins).unwrap();
        assert!(a.merge(&other).is_err());
    }

    #[test]
    fn merging_equals_accumulating_together() {
        let inputs: Vec<[f32; 6]> = vec![
            [0.1, 0.9, 0.3, 0.8, NAN, 0.0],
            [0.7, 0.2, 0.95, 0.1, 0.5, 0.75],
            [0.0, 0.0, 1.0, 1.0, 0.3, 0.6],
        ];
        let target = [0.2, 0.8, 0.9, 0.1, 0.4, 0.7];
        let mut all = acc(0.7);
        let mut parts = [acc(0.7), acc(0.7)];
        for (k, p) in inputs.iter().enumerate() {
            let x = TraversabilityInput {
                prediction: p,
                target: &target,
                reliability: Some(&target),
                valid: None,
            };
            all.add_traversability(x).unwrap();
            parts[k % 2].add_traversability(x).unwrap();
        }
        let [mut a, b] = parts;
        a.merge(&b).unwrap();
        let (x, y) = (a.report(), all.report());
        assert_eq!(
            x.traversability.hazard_counts,
            y.traversability.hazard_counts
        );
        assert!(close(x.traversability.mse, y.traversability.mse.unwrap()));
        assert!(close(x.traversability.wmse, y.traversability.wmse.unwrap()));
        assert_eq!(x.traversability_samples, 3);
        assert_eq!(
            a.traversability_error_map().count,
            all.traversability_error_map().count
        );
    }

    #[test]
    fn pooled_bands_equal_wider_bands_computed_directly() {
        // A 6 x 6 grid at 1 m: distances up to 3.5 m, bands 0..3 at 1 m, 0..1 at 2 m.
        let cfg = |w| MetricsConfig {
            fatal_risk: 0.5,
            bin_width_m: w,
        };
        let mut narrow =
            MetricsAccumulator::new(cfg(1.0), DistanceBins::new(6, 6, 1.0, 1.0).unwrap()).unwrap();
        let mut wide =
            MetricsAccumulator::new(cfg(2.0), DistanceBins::new(6, 6, 1.0, 2.0).unwrap()).unwrap();
        let pred: Vec<f32> = (0..36).map(|i| (i % 7) as f32 / 6.0).collect();
        let target: Vec<f32> = (0..36).map(|i| (i % 5) as f32 / 4.0).collect();
        let observed: Vec<bool> = (0..36).map(|i| i % 3 == 0).collect();
        for a in [&mut narrow, &mut wide] {
            a.add_traversability(TraversabilityInput {
                prediction: &pred,
                target: &target,
                reliability: Some(&target),
                valid: None,
            })
            .unwrap();
            a.add_elevation(ElevationInput {
                prediction: &pred,
                target: &target,
                reliability: None,
                valid: None,
                observed: Some(&observed),
            })
            .unwrap();
        }
        let pooled = narrow.pooled_bands(2.0).unwrap();
        let direct = wide.report().bands;
        assert_eq!(pooled.len(), direct.len());
        for (p, d) in pooled.iter().zip(&direct) {
            assert_eq!((p.from_m, p.to_m), (d.from_m, d.to_m));
            assert_eq!(
                p.traversability.hazard_counts,
                d.traversability.hazard_counts
            );
            assert_eq!(p.traversability.cells, d.traversability.cells);
            assert!(close(p.traversability.mse, d.traversability.mse.unwrap()));
            assert!(close(p.traversability.wmse, d.traversability.wmse.unwrap()));
            assert!(close(
                p.elevation_observed.mae,
                d.elevation_observed.mae.unwrap()
            ));
            assert!(close(
                p.elevation_unobserved.wmae,
                d.elevation_unobserved.wmae.unwrap()
            ));
        }
        // Pooling by the base width is the identity; a non-multiple is an error.
        let same = narrow.pooled_bands(1.0).unwrap();
        assert_eq!(same, narrow.report().bands);
        assert!(narrow.pooled_bands(1.5).is_err());
        assert!(narrow.pooled_bands(0.0).is_err());
    }
}
