//! Accuracy of X-Racer against the simulator's privileged truth, per distance band.
//!
//! For every X-Racer map whose stamp matches a `/truth/map` (within 5 ms), each X-Racer cell is
//! moved into the world frame with `/truth/odom_in_world` at that stamp (the odometry drift is
//! the simulator's, so this is exact) and compared with the truth cell it falls in:
//! elevation absolute error (X-Racer cells with an elevation), traversability squared error
//! (cells where both are known) and the hazard confusion (`risk ≥ fatal_risk` on both sides;
//! an unknown X-Racer cell counts as "no hazard", so unobserved hazards lower the recall).

use std::collections::BTreeMap;
use std::path::Path;

use gridmap::GridMap;
use gridmap::recording::RecordingReader;
use nalgebra::{Isometry3, Point2, Point3};
use rr_proto::foxglove;
use rr_proto::roadrunner::v1 as pb;

use crate::recording::{RunError, RunSummary, run_over};
use crate::{XRacerConfig, XRacerError, input};

/// Width of the distance bands, metres.
pub const BAND_M: f64 = 5.0;

/// Sums for one distance band.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BandStats {
    /// Cells of the X-Racer grid inside the truth map.
    pub cells: u64,
    /// Cells with an X-Racer elevation.
    pub elevation_cells: u64,
    /// Σ |elevation error|, metres.
    pub elevation_abs_sum: f64,
    /// Cells where both traversabilities are known.
    pub traversability_cells: u64,
    /// Σ (traversability error)².
    pub traversability_sq_sum: f64,
    /// Truth hazards X-Racer also marks.
    pub true_positives: u64,
    /// X-Racer hazards the truth does not have.
    pub false_positives: u64,
    /// Truth hazards X-Racer misses (unknown counts as a miss).
    pub false_negatives: u64,
}

impl BandStats {
    fn add(&mut self, o: &BandStats) {
        self.cells += o.cells;
        self.elevation_cells += o.elevation_cells;
        self.elevation_abs_sum += o.elevation_abs_sum;
        self.traversability_cells += o.traversability_cells;
        self.traversability_sq_sum += o.traversability_sq_sum;
        self.true_positives += o.true_positives;
        self.false_positives += o.false_positives;
        self.false_negatives += o.false_negatives;
    }

    /// Elevation mean absolute error, metres.
    pub fn elevation_mae(&self) -> f64 {
        self.elevation_abs_sum / self.elevation_cells.max(1) as f64
    }

    /// Traversability mean squared error.
    pub fn traversability_mse(&self) -> f64 {
        self.traversability_sq_sum / self.traversability_cells.max(1) as f64
    }

    /// Fraction of cells X-Racer has an elevation for.
    pub fn coverage(&self) -> f64 {
        self.elevation_cells as f64 / self.cells.max(1) as f64
    }

    /// Hazard recall (NaN without truth hazards).
    pub fn recall(&self) -> f64 {
        let d = self.true_positives + self.false_negatives;
        if d == 0 {
            f64::NAN
        } else {
            self.true_positives as f64 / d as f64
        }
    }

    /// Hazard precision (NaN without X-Racer hazards).
    pub fn precision(&self) -> f64 {
        let d = self.true_positives + self.false_positives;
        if d == 0 {
            f64::NAN
        } else {
            self.true_positives as f64 / d as f64
        }
    }
}

/// The accuracy report of one drive.
#[derive(Debug, Clone, Default)]
pub struct AccuracyReport {
    /// The drive.
    pub drive: String,
    /// The drive's `rr-sim` metadata (world, preset, …).
    pub sim_metadata: BTreeMap<String, String>,
    /// X-Racer preset.
    pub preset: String,
    /// Maps compared.
    pub maps_compared: u64,
    /// Per band `[k·5 m, (k+1)·5 m)`.
    pub bands: Vec<BandStats>,
    /// The X-Racer run.
    pub run: RunSummary,
    /// Within 15 m: X-Racer false hazards by the truth class of the cell.
    pub false_hazards_by_class: BTreeMap<String, u64>,
    /// Within 15 m: missed truth hazards by the truth class of the cell.
    pub missed_hazards_by_class: BTreeMap<String, u64>,
    /// Within 15 m: elevation errors by the truth class of the cell.
    pub elevation_by_class: BTreeMap<String, ElevationError>,
}

/// Sums of elevation errors (X-Racer − truth) over a set of cells.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ElevationError {
    /// Cells compared.
    pub cells: u64,
    /// Σ |error|, metres.
    pub abs_sum: f64,
    /// Σ error, metres (positive: X-Racer above the true ground).
    pub sum: f64,
}

impl ElevationError {
    /// Mean absolute error, metres (NaN without cells).
    pub fn mae(&self) -> f64 {
        if self.cells == 0 {
            f64::NAN
        } else {
            self.abs_sum / self.cells as f64
        }
    }

    /// Mean signed error, metres (NaN without cells).
    pub fn bias(&self) -> f64 {
        if self.cells == 0 {
            f64::NAN
        } else {
            self.sum / self.cells as f64
        }
    }
}

impl AccuracyReport {
    /// Sums of every band nearer than `metres`.
    pub fn within(&self, metres: f64) -> BandStats {
        let mut s = BandStats::default();
        for (k, b) in self.bands.iter().enumerate() {
            if (k as f64 + 1.0) * BAND_M <= metres + 1e-9 {
                s.add(b);
            }
        }
        s
    }

    /// The report as a Markdown table with a header naming the drive.
    pub fn to_markdown(&self) -> String {
        let m = &self.sim_metadata;
        let get = |k: &str| m.get(k).cloned().unwrap_or_else(|| "?".into());
        let mut out = format!(
            "Drive: world `{}`, route `{}`, {} s, sim preset `{}`; X-Racer preset `{}`; {} maps compared \
             with `/truth/map`.\n\n",
            get("world"),
            get("route"),
            get("duration_s"),
            get("preset"),
            self.preset,
            self.maps_compared
        );
        out.push_str(
            "| distance | coverage | elevation MAE (m) | traversability MSE | hazard recall | hazard precision | truth hazards |\n",
        );
        out.push_str("|---|---:|---:|---:|---:|---:|---:|\n");
        let fmt = |v: f64, digits: usize| {
            if v.is_nan() {
                "–".to_string()
            } else {
                format!("{v:.digits$}")
            }
        };
        let row = |label: String, b: &BandStats| {
            format!(
                "| {label} | {} | {} | {} | {} | {} | {} |\n",
                fmt(b.coverage(), 2),
                fmt(b.elevation_mae(), 3),
                fmt(b.traversability_mse(), 4),
                fmt(b.recall(), 3),
                fmt(b.precision(), 3),
                b.true_positives + b.false_negatives
            )
        };
        for (k, b) in self.bands.iter().enumerate() {
            if b.cells == 0 {
                continue;
            }
            let lo = k as f64 * BAND_M;
            out.push_str(&row(format!("{lo:.0}–{:.0} m", lo + BAND_M), b));
        }
        out.push_str(&row("**< 15 m**".into(), &self.within(15.0)));
        let list = |m: &BTreeMap<String, u64>| {
            let mut v: Vec<_> = m.iter().collect();
            v.sort_by(|a, b| b.1.cmp(a.1));
            v.iter()
                .map(|(k, n)| format!("{k} {n}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        out.push_str(&format!(
            "\nWithin 15 m, false hazards by true class: {}; missed hazards by true class: {}.\n",
            list(&self.false_hazards_by_class),
            list(&self.missed_hazards_by_class)
        ));
        let near = self.within(15.0);
        let mut classes: Vec<_> = self.elevation_by_class.iter().collect();
        classes.sort_by(|a, b| b.1.abs_sum.total_cmp(&a.1.abs_sum));
        out.push_str(
            "\nWithin 15 m, elevation error by true class (share of the MAE; bias > 0: above the true ground):\n\n\
             | class | cells | MAE (m) | bias (m) | share of MAE |\n|---|---:|---:|---:|---:|\n",
        );
        for (name, e) in classes {
            out.push_str(&format!(
                "| {name} | {} | {} | {} | {} |\n",
                e.cells,
                fmt(e.mae(), 3),
                fmt(e.bias(), 3),
                fmt(e.abs_sum / near.elevation_abs_sum.max(1e-12), 2)
            ));
        }
        out
    }
}

/// Truth maps and odometry-to-world transforms of a recording.
struct Truth {
    maps: BTreeMap<u64, GridMap>,
    odom_in_world: Vec<(u64, Isometry3<f64>)>,
    metadata: BTreeMap<String, String>,
}

fn load_truth(drive: &Path) -> Result<Truth, RunError> {
    let reader = RecordingReader::open_or_recover(drive)?;
    let metadata = reader.info().metadata_entries("rr-sim");
    let filter =
        gridmap::recording::ReadFilter::new().topics(["/truth/map", "/truth/odom_in_world"]);
    let mut maps = BTreeMap::new();
    let mut odom_in_world = Vec::new();
    for m in reader.read(&filter) {
        let m = m?;
        if &*m.topic == "/truth/map" {
            let msg: pb::MapSet = m.decode()?;
            let map = GridMap::from_map_set(&msg).map_err(XRacerError::from)?;
            // Keyed by log time: recordings of rr-sim before 0.1's truth-stamp fix left the
            // map's own timestamp at 0, and the log time is the capture time either way.
            maps.insert(m.log_time_ns, map);
        } else {
            let tf: foxglove::FrameTransform = m.decode()?;
            let iso = input::isometry_from_parts(
                tf.translation.as_ref(),
                tf.rotation.as_ref(),
                "/truth/odom_in_world",
            )?;
            odom_in_world.push((m.log_time_ns, iso));
        }
    }
    if maps.is_empty() || odom_in_world.is_empty() {
        return Err(RunError::XRacer(XRacerError::Invalid {
            what: drive.display().to_string(),
            reason: "no /truth/map or /truth/odom_in_world: record the drive with rr-sim (truth.rate_hz > 0)".into(),
        }));
    }
    Ok(Truth {
        maps,
        odom_in_world,
        metadata,
    })
}

/// Runs X-Racer with `config` over `drive` and compares it with the drive's truth.
pub fn accuracy(
    drive: &Path,
    config: XRacerConfig,
    preset: &str,
    progress: impl FnMut(f64),
) -> Result<AccuracyReport, RunError> {
    let truth = load_truth(drive)?;
    let fatal = config.risk.fatal_risk as f32;
    let mut bands: Vec<BandStats> = Vec::new();
    let mut compared = 0u64;
    let mut false_by_class: BTreeMap<String, u64> = BTreeMap::new();
    let mut missed_by_class: BTreeMap<String, u64> = BTreeMap::new();
    let mut elevation_by_class: BTreeMap<String, ElevationError> = BTreeMap::new();
    let run = run_over(
        drive,
        config,
        10.0,
        |maps| {
            let stamp = maps.map.timestamp_ns();
            let Some((_, truth_map)) = truth
                .maps
                .range(stamp.saturating_sub(5_000_000)..=stamp + 5_000_000)
                .next()
            else {
                return Ok(());
            };
            let i = truth.odom_in_world.partition_point(|(t, _)| *t < stamp);
            let Some((_, t_wo)) = truth
                .odom_in_world
                .get(i.min(truth.odom_in_world.len() - 1))
            else {
                return Ok(());
            };
            compared += 1;
            let g = *maps.map.geometry();
            let (Ok(elev), Ok(trav)) = (
                maps.map.layer("elevation"),
                maps.map.layer("traversability"),
            ) else {
                return Ok(());
            };
            let tg = *truth_map.geometry();
            let z0 = tg.center().z;
            let (Ok(t_elev), Ok(t_risk), Ok(t_class)) = (
                truth_map.layer("elevation"),
                truth_map.layer("risk"),
                truth_map.layer("class"),
            ) else {
                return Ok(());
            };
            let v = maps.vehicle;
            for r in 0..g.rows() {
                for c in 0..g.cols() {
                    let p = g.cell_center_world(r, c);
                    let k = g.index(r, c);
                    let z = elev[k];
                    let pw =
                        t_wo * Point3::new(p.x, p.y, if z.is_nan() { 0.0 } else { f64::from(z) });
                    let Some((tr, tc)) = tg.world_to_cell(Point2::new(pw.x, pw.y)) else {
                        continue;
                    };
                    let tk = tg.index(tr, tc);
                    let band = ((p.x - v.x).hypot(p.y - v.y) / BAND_M) as usize;
                    if bands.len() <= band {
                        bands.resize(band + 1, BandStats::default());
                    }
                    let b = &mut bands[band];
                    b.cells += 1;
                    let near = (band as f64 + 1.0) * BAND_M <= 15.0;
                    let class_name = || {
                        sim::scene::SemanticClass::from_label(t_class[tk] as u8)
                            .map_or("unknown", |c| c.name())
                            .to_string()
                    };
                    let te = t_elev[tk];
                    if !z.is_nan() && !te.is_nan() {
                        let err = pw.z - (f64::from(te) + z0);
                        b.elevation_cells += 1;
                        b.elevation_abs_sum += err.abs();
                        if near {
                            let e = elevation_by_class.entry(class_name()).or_default();
                            e.cells += 1;
                            e.abs_sum += err.abs();
                            e.sum += err;
                        }
                    }
                    let (x, t) = (trav[k], t_risk[tk]);
                    if !x.is_nan() && !t.is_nan() {
                        b.traversability_cells += 1;
                        b.traversability_sq_sum += f64::from(x - t).powi(2);
                    }
                    let truth_hazard = !t.is_nan() && t >= fatal;
                    let xr_hazard = !x.is_nan() && x >= fatal;
                    match (truth_hazard, xr_hazard) {
                        (true, true) => b.true_positives += 1,
                        (false, true) => {
                            b.false_positives += 1;
                            if near {
                                *false_by_class.entry(class_name()).or_default() += 1;
                            }
                        }
                        (true, false) => {
                            b.false_negatives += 1;
                            if near {
                                *missed_by_class.entry(class_name()).or_default() += 1;
                            }
                        }
                        (false, false) => {}
                    }
                }
            }
            Ok(())
        },
        progress,
    )?;
    Ok(AccuracyReport {
        drive: drive.display().to_string(),
        sim_metadata: truth.metadata,
        preset: preset.to_string(),
        maps_compared: compared,
        bands,
        run,
        false_hazards_by_class: false_by_class,
        missed_hazards_by_class: missed_by_class,
        elevation_by_class,
    })
}
