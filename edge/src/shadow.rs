//! Shadow mode (issue 9): the candidate model runs on the same frames as production, and both
//! are compared with X-Racer online. This module is the pure part: the comparison numbers, the
//! policy that skips shadow frames before production could be delayed, disagreement events and
//! the report windows. The agent's RoadRunner thread (`agent`) drives it.
//!
//! - **Reference:** the newest X-Racer map within [`ShadowSettings::reference_max_age_ns`] of
//!   the frame, resampled onto the prediction's grid ([`Reference::on_grid`]); its reliable
//!   cells (reliability at least [`ShadowSettings::min_reliability`], traversability known) are
//!   scored with the project's shared metrics (`hindsight::metrics`): traversability MSE,
//!   elevation MAE, hazard precision / recall / F1 per distance band at the project's fatal risk.
//! - **Budget ([`ShadowBudget`]):** the candidate runs on a frame only when no newer frame is
//!   already due for production, none is expected before the candidate would finish (its recent
//!   inference time against the time left until the next frame, from the frames' measured
//!   period, [`FramePeriod`]), and its recent cost fits `max_load` of the wall time (a token
//!   bucket: credit accrues at `max_load` seconds per second, up to one second's worth, and each
//!   candidate inference spends its duration). Shadow thus takes the slack production leaves
//!   and is skipped, not run late, when there is none; `[shadow] max_delay_ms` lets it hold
//!   the next frame back by that much (default 0).
//! - **Events ([`EventDetector`]):** a frame where candidate and production disagree strongly
//!   (hazard cells differing, or traversability MSE between them) marks a clip of ±`clip_s`.
//! - **Windows ([`ShadowReporter`]):** a `roadrunner.v1.ShadowReport` every `report_every_m`
//!   metres driven or `report_every_s` seconds of sensor time, whichever comes first.

use gridmap::resample::Interpolation;
use gridmap::{GridGeometry, GridMap, LayerKind};
use hindsight::metrics::{
    DistanceBins, ElevationInput, MetricsAccumulator, MetricsConfig, MetricsError,
    TraversabilityInput,
};
use rr_proto::roadrunner::v1 as pb;

use crate::config::ShadowSection;

/// Spool topic of the shadow reports (the report marks its events' clips for the hub).
pub const SHADOW_REPORT_TOPIC: &str = "/shadow/report";

/// Width of the metrics' own distance bands, metres; reports pool them into `band_m`.
const BASE_BAND_M: f64 = 1.0;

/// The shadow settings as the agent uses them.
#[derive(Debug, Clone, PartialEq)]
pub struct ShadowSettings {
    /// Share of the wall time the candidate may take (0: never shadow).
    pub max_load: f64,
    /// How long a candidate inference may hold back the next frame, s.
    pub max_delay_s: f64,
    /// Window length by distance, metres.
    pub report_every_m: f64,
    /// Window length by sensor time, ns.
    pub report_every_ns: u64,
    /// Reference cells need at least this X-Racer reliability.
    pub min_reliability: f32,
    /// Largest distance in time between a frame and its X-Racer reference, ns.
    pub reference_max_age_ns: u64,
    /// Width of a hazard band, metres.
    pub band_m: f64,
    /// The project's fatal risk value (a cell is a hazard at or above it).
    pub fatal_risk: f32,
    /// Event threshold on the share of differing hazard cells.
    pub event_hazard_share: f64,
    /// Fewest hazard cells (either model) for the share to count.
    pub event_min_hazard_cells: u64,
    /// Event threshold on the traversability MSE between the models.
    pub event_traversability_mse: f64,
    /// Half the length of an event's clip, ns.
    pub clip_ns: u64,
}

impl ShadowSettings {
    /// The settings of `[shadow]`, with the hazard threshold the rest of the project uses.
    pub fn from_section(s: &ShadowSection) -> Self {
        let ns = |secs: f64| (secs * 1e9) as u64;
        Self {
            max_load: s.max_load,
            max_delay_s: s.max_delay_ms / 1e3,
            report_every_m: s.report_every_m,
            report_every_ns: ns(s.report_every_s),
            min_reliability: s.min_reliability as f32,
            reference_max_age_ns: ns(s.reference_max_age_s),
            band_m: s.band_m,
            fatal_risk: MetricsConfig::default().fatal_risk,
            event_hazard_share: s.event_hazard_share,
            event_min_hazard_cells: s.event_min_hazard_cells,
            event_traversability_mse: s.event_traversability_mse,
            clip_ns: ns(s.clip_s),
        }
    }
}

impl Default for ShadowSettings {
    fn default() -> Self {
        Self::from_section(&ShadowSection::default())
    }
}

/// X-Racer's map on a prediction's grid: what one frame is scored against.
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    /// X-Racer's traversability (wheel risk) per cell, NaN unknown.
    pub traversability: Vec<f32>,
    /// X-Racer's elevation relative to the grid's centre height, NaN unknown.
    pub elevation: Vec<f32>,
    /// The cells scored: reliability at least the threshold and traversability known.
    pub reliable: Vec<bool>,
}

impl Reference {
    /// `xracer` (yaw-fixed, absolute heights) resampled onto `geometry` (the prediction's
    /// robot-centric grid at the frame's pose; heights become relative to its centre, as the
    /// prediction's are). A map without a `reliability` layer counts as reliable where known.
    pub fn on_grid(
        xracer: &GridMap,
        geometry: &GridGeometry,
        min_reliability: f32,
    ) -> Result<Self, String> {
        for layer in ["elevation", "traversability"] {
            if !xracer.has_layer(layer) {
                return Err(format!("the X-Racer map has no `{layer}` layer"));
            }
        }
        let mut out = GridMap::new(*geometry, xracer.timestamp_ns());
        for (name, kind) in [
            ("elevation", LayerKind::Height),
            ("traversability", LayerKind::Scalar),
            ("reliability", LayerKind::Scalar),
        ] {
            out.add_layer(name, kind, f32::NAN)
                .map_err(|e| e.to_string())?;
        }
        xracer.resample_into(&mut out, Interpolation::Nearest);
        let has_reliability = xracer.has_layer("reliability");
        let take = |name: &str| {
            out.layer(name)
                .map(<[f32]>::to_vec)
                .map_err(|e| e.to_string())
        };
        let traversability = take("traversability")?;
        let elevation = take("elevation")?;
        let reliability = take("reliability")?;
        let reliable = traversability
            .iter()
            .zip(&reliability)
            .map(|(t, r)| t.is_finite() && (!has_reliability || *r >= min_reliability))
            .collect();
        Ok(Self {
            traversability,
            elevation,
            reliable,
        })
    }
}

/// One model's agreement with X-Racer over a report window.
#[derive(Debug, Clone)]
pub struct Agreement {
    version: String,
    rows: usize,
    cols: usize,
    acc: MetricsAccumulator,
    band_m: f64,
    latency_ms_sum: f64,
    latency_n: u64,
}

impl Agreement {
    /// An empty window for model `version` predicting on a `rows x cols` grid of
    /// `resolution_m`.
    pub fn new(
        version: &str,
        rows: usize,
        cols: usize,
        resolution_m: f64,
        settings: &ShadowSettings,
    ) -> Result<Self, MetricsError> {
        let bins = DistanceBins::new(rows, cols, resolution_m, BASE_BAND_M)?;
        let acc = MetricsAccumulator::new(
            MetricsConfig {
                fatal_risk: settings.fatal_risk,
                bin_width_m: BASE_BAND_M,
            },
            bins,
        )?;
        Ok(Self {
            version: version.to_string(),
            rows,
            cols,
            acc,
            band_m: settings.band_m,
            latency_ms_sum: 0.0,
            latency_n: 0,
        })
    }

    /// The model's version.
    pub fn version(&self) -> &str {
        &self.version
    }

    /// Whether this window scores maps of `version` on a `rows x cols` grid.
    pub fn fits(&self, version: &str, rows: usize, cols: usize) -> bool {
        self.version == version && self.rows == rows && self.cols == cols
    }

    /// Scores one prediction (traversability risk and elevation per cell, on the grid the
    /// reference was resampled onto) on the reference's reliable cells.
    pub fn add(
        &mut self,
        traversability: &[f32],
        elevation: &[f32],
        reference: &Reference,
    ) -> Result<(), MetricsError> {
        self.acc.add_traversability(TraversabilityInput {
            prediction: traversability,
            target: &reference.traversability,
            reliability: None,
            valid: Some(&reference.reliable),
        })?;
        self.acc.add_elevation(ElevationInput {
            prediction: elevation,
            target: &reference.elevation,
            reliability: None,
            valid: Some(&reference.reliable),
            observed: None,
        })
    }

    /// Counts one inference of `ms` milliseconds.
    pub fn add_latency(&mut self, ms: f64) {
        self.latency_ms_sum += ms;
        self.latency_n += 1;
    }

    /// The window's numbers; NaN where a number is undefined (no reliable cell, no hazard
    /// predicted or present in a band, no inference timed).
    pub fn to_proto(&self) -> pb::ModelAgreement {
        let r = self.acc.report();
        let or_nan = |v: Option<f64>| v.unwrap_or(f64::NAN);
        let hazard_bands = self
            .acc
            .pooled_bands(self.band_m)
            .unwrap_or_default()
            .iter()
            .map(|b| pb::HazardBandAgreement {
                min_distance_m: b.from_m,
                max_distance_m: b.to_m,
                precision: or_nan(b.traversability.hazard_precision),
                recall: or_nan(b.traversability.hazard_recall),
                f1: or_nan(b.traversability.hazard_f1),
                cells: b.traversability.cells,
            })
            .collect();
        pb::ModelAgreement {
            model_version: self.version.clone(),
            traversability_mse: or_nan(r.traversability.mse),
            elevation_mae_m: or_nan(r.elevation.mae),
            reliable_cells: r.traversability.cells,
            hazard_bands,
            latency_ms_mean: if self.latency_n > 0 {
                self.latency_ms_sum / self.latency_n as f64
            } else {
                f64::NAN
            },
        }
    }
}

/// How candidate and production differ on one frame (cells both know, same grid).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Disagreement {
    /// Cells where both maps are known.
    pub cells: u64,
    /// Cells either model calls a hazard.
    pub hazard_either: u64,
    /// Cells exactly one model calls a hazard.
    pub hazard_differ: u64,
    /// Mean squared traversability difference; `None` over no cell.
    pub traversability_mse: Option<f64>,
}

impl Disagreement {
    /// Compares `production` and `candidate` traversability cell by cell at `fatal_risk`.
    pub fn between(production: &[f32], candidate: &[f32], fatal_risk: f32) -> Self {
        let mut d = Disagreement::default();
        let mut sq = 0.0f64;
        for (&p, &c) in production.iter().zip(candidate) {
            if !(p.is_finite() && c.is_finite()) {
                continue;
            }
            d.cells += 1;
            let e = f64::from(p) - f64::from(c);
            sq += e * e;
            let (hp, hc) = (p >= fatal_risk, c >= fatal_risk);
            if hp || hc {
                d.hazard_either += 1;
            }
            if hp != hc {
                d.hazard_differ += 1;
            }
        }
        d.traversability_mse = (d.cells > 0).then(|| sq / d.cells as f64);
        d
    }

    /// Share of the cells either model calls a hazard on which they differ; `None` when
    /// neither sees one.
    pub fn hazard_share(&self) -> Option<f64> {
        (self.hazard_either > 0).then(|| self.hazard_differ as f64 / self.hazard_either as f64)
    }
}

/// Turns strong disagreements into events, one per clip: no new event starts before the last
/// clip has ended, so a long disagreement is one clip, not one per frame.
#[derive(Debug, Clone)]
pub struct EventDetector {
    settings: ShadowSettings,
    quiet_until_ns: Option<u64>,
}

impl EventDetector {
    /// A detector with `settings`' thresholds and clip length.
    pub fn new(settings: &ShadowSettings) -> Self {
        Self {
            settings: settings.clone(),
            quiet_until_ns: None,
        }
    }

    /// The event of the frame at `t_ns`, if `d` crosses a threshold and no clip is open.
    pub fn check(&mut self, t_ns: u64, d: &Disagreement) -> Option<pb::DisagreementEvent> {
        let s = &self.settings;
        let share = d
            .hazard_share()
            .filter(|_| d.hazard_either >= s.event_min_hazard_cells);
        let (score, reason) = match (share, d.traversability_mse) {
            (Some(share), _) if share >= s.event_hazard_share => (
                share,
                format!(
                    "hazard disagreement: {} of {} hazard cells differ ({:.0} %, threshold {:.0} %)",
                    d.hazard_differ,
                    d.hazard_either,
                    share * 100.0,
                    s.event_hazard_share * 100.0
                ),
            ),
            (_, Some(mse)) if mse >= s.event_traversability_mse => (
                mse,
                format!(
                    "traversability disagreement: MSE {mse:.4} between candidate and production over {} cells (threshold {})",
                    d.cells, s.event_traversability_mse
                ),
            ),
            _ => return None,
        };
        if self.quiet_until_ns.is_some_and(|q| t_ns < q) {
            return None;
        }
        let clip_end = t_ns.saturating_add(s.clip_ns);
        self.quiet_until_ns = Some(clip_end);
        Some(pb::DisagreementEvent {
            time: Some(rr_proto::timestamp_from_nanos(t_ns)),
            score,
            clip_start: Some(rr_proto::timestamp_from_nanos(
                t_ns.saturating_sub(s.clip_ns),
            )),
            clip_end: Some(rr_proto::timestamp_from_nanos(clip_end)),
            reason,
        })
    }
}

/// What the budget says about running the candidate on a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShadowDecision {
    /// Run it.
    Run,
    /// A newer frame is already due, or would be before the candidate finished: production
    /// comes first.
    NewerFrameDue,
    /// The recent shadow cost used up the budget.
    OverBudget,
    /// `max_load` is 0.
    Disabled,
}

/// The token bucket that bounds the candidate's share of the wall time, and the slack check
/// that keeps it from delaying the next frame (see the module doc).
#[derive(Debug, Clone)]
pub struct ShadowBudget {
    max_load: f64,
    credit_s: f64,
    cap_s: f64,
    last_s: Option<f64>,
    /// Recent candidate inference time (exponential mean), s.
    cost_s: Option<f64>,
    /// How long the candidate may hold back the next frame, s.
    max_delay_s: f64,
}

impl ShadowBudget {
    /// A budget of `max_load` of the wall time, starting with a full bucket, that never holds
    /// the next frame back.
    pub fn new(max_load: f64) -> Self {
        Self::with_delay(max_load, 0.0)
    }

    /// A budget of `max_load` of the wall time that may hold the next frame back by up to
    /// `max_delay_s` (the slack production leaves is often less than one candidate inference
    /// on a CPU).
    pub fn with_delay(max_load: f64, max_delay_s: f64) -> Self {
        let max_load = if max_load.is_finite() {
            max_load.clamp(0.0, 1.0)
        } else {
            0.0
        };
        Self {
            max_load,
            credit_s: max_load,
            cap_s: max_load,
            last_s: None,
            cost_s: None,
            max_delay_s: if max_delay_s.is_finite() {
                max_delay_s.max(0.0)
            } else {
                0.0
            },
        }
    }

    /// Whether to run the candidate on the frame finished at `now_s` (seconds on any
    /// monotonic clock), given whether a newer frame is already due and how long until the next
    /// one is expected (`None`: not known yet).
    pub fn decide(
        &mut self,
        now_s: f64,
        newer_frame_due: bool,
        next_frame_in_s: Option<f64>,
    ) -> ShadowDecision {
        if let Some(last) = self.last_s {
            let dt = (now_s - last).max(0.0);
            self.credit_s = (self.credit_s + self.max_load * dt).min(self.cap_s);
        }
        self.last_s = Some(now_s);
        let late = matches!(
            (self.cost_s, next_frame_in_s),
            (Some(cost), Some(left)) if cost > left + self.max_delay_s
        );
        if self.max_load <= 0.0 {
            ShadowDecision::Disabled
        } else if newer_frame_due || late {
            ShadowDecision::NewerFrameDue
        } else if self.credit_s < 0.0 {
            ShadowDecision::OverBudget
        } else {
            ShadowDecision::Run
        }
    }

    /// Spends `cost_s` seconds of candidate inference.
    pub fn spent(&mut self, cost_s: f64) {
        if cost_s.is_finite() && cost_s > 0.0 {
            self.credit_s -= cost_s;
            // A quick mean: the cost changes with the machine's load, which is what matters.
            self.cost_s = Some(self.cost_s.map_or(cost_s, |c| 0.7 * c + 0.3 * cost_s));
        }
    }

    /// The credit left, seconds (negative: in debt).
    pub fn credit_s(&self) -> f64 {
        self.credit_s
    }
}

/// The period of the frames becoming due, from the last [`FramePeriod::WINDOW`] intervals:
/// their minimum, since an interval can only be stretched (a late image, a pause), never
/// shortened below the cameras' period.
#[derive(Debug, Clone, Default)]
pub struct FramePeriod {
    last_s: Option<f64>,
    intervals: std::collections::VecDeque<f64>,
}

impl FramePeriod {
    /// Intervals kept.
    pub const WINDOW: usize = 16;
    /// Intervals longer than this are gaps in the input, not its period, s.
    pub const MAX_PERIOD_S: f64 = 2.0;

    /// A frame became due at `at_s` (seconds on any monotonic clock).
    pub fn note(&mut self, at_s: f64) {
        if let Some(last) = self.last_s {
            let dt = at_s - last;
            if dt > 0.0 && dt <= Self::MAX_PERIOD_S {
                if self.intervals.len() == Self::WINDOW {
                    self.intervals.pop_front();
                }
                self.intervals.push_back(dt);
            }
        }
        self.last_s = Some(at_s);
    }

    /// The period, s, once two frames have been due.
    pub fn period_s(&self) -> Option<f64> {
        self.intervals.iter().copied().reduce(f64::min)
    }

    /// Seconds from `now_s` until the frame after the one due at `due_s` is expected.
    pub fn next_in_s(&self, due_s: f64, now_s: f64) -> Option<f64> {
        self.period_s().map(|p| due_s + p - now_s)
    }
}

/// Counters of shadow mode over a whole run.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ShadowStats {
    /// Frames a model ran on.
    pub frames_total: u64,
    /// Frames the candidate ran on.
    pub frames_shadowed: u64,
    /// Frames with a candidate that it skipped because a newer frame was due.
    pub skipped_newer_frame: u64,
    /// Frames with a candidate that it skipped for its budget.
    pub skipped_budget: u64,
    /// Reports published.
    pub reports: u64,
    /// Disagreement events.
    pub events: u64,
    /// Mean candidate inference time, ms (0 without one).
    pub candidate_ms_mean: f64,
    /// Mean production inference time, ms (0 without one).
    pub production_ms_mean: f64,
}

/// One report window in the making.
#[derive(Debug, Clone)]
struct Window {
    start_ns: Option<u64>,
    end_ns: u64,
    start_odometer_m: Option<f64>,
    frames_total: u64,
    frames_shadowed: u64,
    frames_skipped: u64,
    production: Option<Agreement>,
    candidate: Option<Agreement>,
    events: Vec<pb::DisagreementEvent>,
}

impl Window {
    fn starting(start_ns: Option<u64>, odometer_m: Option<f64>) -> Self {
        Self {
            start_ns,
            end_ns: start_ns.unwrap_or(0),
            start_odometer_m: odometer_m,
            frames_total: 0,
            frames_shadowed: 0,
            frames_skipped: 0,
            production: None,
            candidate: None,
            events: Vec::new(),
        }
    }
}

/// A model's output on one frame, for the reporter.
#[derive(Debug, Clone, Copy)]
pub struct ModelFrame<'a> {
    /// The model's version.
    pub version: &'a str,
    /// Grid rows.
    pub rows: usize,
    /// Grid columns.
    pub cols: usize,
    /// Cell size, metres.
    pub resolution_m: f64,
    /// Predicted traversability risk per cell.
    pub traversability: &'a [f32],
    /// Predicted elevation per cell (relative to the grid centre).
    pub elevation: &'a [f32],
    /// Inference time, ms.
    pub latency_ms: f64,
    /// X-Racer on this model's grid, when a reference of the frame's time exists.
    pub reference: Option<&'a Reference>,
}

impl<'a> ModelFrame<'a> {
    /// The model and its grid.
    pub fn id(&self) -> ModelId<'a> {
        ModelId {
            version: self.version,
            rows: self.rows,
            cols: self.cols,
            resolution_m: self.resolution_m,
        }
    }
}

/// A model and its grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelId<'a> {
    /// The model's version.
    pub version: &'a str,
    /// Grid rows.
    pub rows: usize,
    /// Grid columns.
    pub cols: usize,
    /// Cell size, metres.
    pub resolution_m: f64,
}

/// The candidate on one frame.
#[derive(Debug, Clone, Copy)]
pub enum CandidateFrame<'a> {
    /// No candidate is installed.
    None,
    /// A candidate is installed but skipped the frame (it is still named in the report).
    Skipped(ModelId<'a>),
    /// The candidate ran on the frame.
    Ran(ModelFrame<'a>),
}

/// Report windows: counts frames, scores the models against X-Racer, collects events, and
/// closes a window every `report_every_m` metres or `report_every_s` seconds.
#[derive(Debug, Clone)]
pub struct ShadowReporter {
    vehicle_id: String,
    settings: ShadowSettings,
    window: Window,
    odometer_m: Option<f64>,
    detector: EventDetector,
    stats: ShadowStats,
    production_ms: (f64, u64),
    candidate_ms: (f64, u64),
}

impl ShadowReporter {
    /// A reporter for `vehicle_id`.
    pub fn new(vehicle_id: &str, settings: &ShadowSettings) -> Self {
        Self {
            vehicle_id: vehicle_id.to_string(),
            settings: settings.clone(),
            window: Window::starting(None, None),
            odometer_m: None,
            detector: EventDetector::new(settings),
            stats: ShadowStats::default(),
            production_ms: (0.0, 0),
            candidate_ms: (0.0, 0),
        }
    }

    /// The settings.
    pub fn settings(&self) -> &ShadowSettings {
        &self.settings
    }

    /// The vehicle's odometer (`/odom`'s `distance_travelled_m`).
    pub fn note_odometer(&mut self, distance_m: f64) {
        if !distance_m.is_finite() {
            return;
        }
        self.odometer_m = Some(distance_m);
        if self.window.start_odometer_m.is_none() {
            self.window.start_odometer_m = Some(distance_m);
        }
    }

    /// Metres driven in the open window.
    pub fn window_distance_m(&self) -> f64 {
        match (self.window.start_odometer_m, self.odometer_m) {
            (Some(a), Some(b)) => (b - a).max(0.0),
            _ => 0.0,
        }
    }

    /// Counts one frame at `stamp_ns` with production's output (if one runs) and the
    /// candidate's. A report names the candidate whenever one is installed, even in a window
    /// where it skipped every frame (its numbers then NaN, `reliable_cells` 0). While a candidate is installed production is scored only on the frames the
    /// candidate also ran on (both on the same frames), on every frame otherwise.
    pub fn frame(
        &mut self,
        stamp_ns: u64,
        production: Option<ModelFrame<'_>>,
        candidate: CandidateFrame<'_>,
    ) -> Result<(), MetricsError> {
        let w = &mut self.window;
        if w.start_ns.is_none() {
            w.start_ns = Some(stamp_ns);
        }
        w.end_ns = w.end_ns.max(stamp_ns);
        w.frames_total += 1;
        self.stats.frames_total += 1;
        let score_production = match &candidate {
            CandidateFrame::Ran(_) => {
                w.frames_shadowed += 1;
                self.stats.frames_shadowed += 1;
                true
            }
            CandidateFrame::Skipped(id) => {
                w.frames_skipped += 1;
                slot_for(&mut w.candidate, id, &self.settings)?;
                false
            }
            CandidateFrame::None => true,
        };
        if let Some(p) = &production {
            self.production_ms.0 += p.latency_ms;
            self.production_ms.1 += 1;
            let a = slot_for(&mut w.production, &p.id(), &self.settings)?;
            a.add_latency(p.latency_ms);
            if score_production && let Some(r) = p.reference {
                a.add(p.traversability, p.elevation, r)?;
            }
        }
        if let CandidateFrame::Ran(c) = &candidate {
            self.candidate_ms.0 += c.latency_ms;
            self.candidate_ms.1 += 1;
            let a = slot_for(&mut w.candidate, &c.id(), &self.settings)?;
            a.add_latency(c.latency_ms);
            if let Some(r) = c.reference {
                a.add(c.traversability, c.elevation, r)?;
            }
        }
        Ok(())
    }

    /// Checks the disagreement of the frame at `t_ns`; an event goes into the window (and is
    /// returned).
    pub fn disagreement(&mut self, t_ns: u64, d: &Disagreement) -> Option<pb::DisagreementEvent> {
        let e = self.detector.check(t_ns, d)?;
        self.window.events.push(e.clone());
        self.stats.events += 1;
        Some(e)
    }

    /// Counts a candidate skip by its reason (the window counts it in [`Self::frame`]).
    pub fn skipped(&mut self, why: ShadowDecision) {
        match why {
            ShadowDecision::NewerFrameDue => self.stats.skipped_newer_frame += 1,
            ShadowDecision::OverBudget => self.stats.skipped_budget += 1,
            ShadowDecision::Run | ShadowDecision::Disabled => {}
        }
    }

    /// Whether the open window is complete at sensor time `now_ns`.
    pub fn is_due(&self, now_ns: u64) -> bool {
        let Some(start) = self.window.start_ns else {
            return false;
        };
        self.window.frames_total > 0
            && (now_ns.saturating_sub(start) >= self.settings.report_every_ns
                || self.window_distance_m() >= self.settings.report_every_m)
    }

    /// The open window's report if it is due at `now_ns`; the next window starts where it ends.
    pub fn take_due(&mut self, now_ns: u64) -> Option<pb::ShadowReport> {
        if self.is_due(now_ns) {
            self.close(now_ns)
        } else {
            None
        }
    }

    /// Closes the open window now (a model switch, the end of the input): its report, or
    /// `None` when it holds no frame.
    pub fn close(&mut self, now_ns: u64) -> Option<pb::ShadowReport> {
        if self.window.frames_total == 0 {
            return None;
        }
        let end = self.window.end_ns.max(now_ns);
        let w = std::mem::replace(
            &mut self.window,
            Window::starting(Some(end), self.odometer_m),
        );
        let ts = rr_proto::timestamp_from_nanos;
        let distance_m = match (w.start_odometer_m, self.odometer_m) {
            (Some(a), Some(b)) => (b - a).max(0.0),
            _ => 0.0,
        };
        self.stats.reports += 1;
        Some(pb::ShadowReport {
            vehicle_id: self.vehicle_id.clone(),
            window_start: w.start_ns.map(ts),
            window_end: Some(ts(end)),
            distance_m,
            frames_total: w.frames_total,
            frames_shadowed: w.frames_shadowed,
            frames_skipped: w.frames_skipped,
            candidate: w.candidate.as_ref().map(Agreement::to_proto),
            production: w.production.as_ref().map(Agreement::to_proto),
            events: w.events,
        })
    }

    /// The counters so far.
    pub fn stats(&self) -> ShadowStats {
        let mean = |(s, n): (f64, u64)| if n > 0 { s / n as f64 } else { 0.0 };
        ShadowStats {
            production_ms_mean: mean(self.production_ms),
            candidate_ms_mean: mean(self.candidate_ms),
            ..self.stats
        }
    }
}

/// The window's agreement of model `f`, made (or remade, after a switch the caller did not
/// close the window for) to fit it.
fn slot_for<'a>(
    slot: &'a mut Option<Agreement>,
    f: &ModelId<'_>,
    settings: &ShadowSettings,
) -> Result<&'a mut Agreement, MetricsError> {
    if !slot
        .as_ref()
        .is_some_and(|a| a.fits(f.version, f.rows, f.cols))
    {
        *slot = Some(Agreement::new(
            f.version,
            f.rows,
            f.cols,
            f.resolution_m,
            settings,
        )?);
    }
    slot.as_mut()
        .ok_or_else(|| MetricsError::Config("no agreement window".into()))
}

/// The candidate's prior: its own previous prediction, by the rule of production's
/// ([`crate::frames::prior_from`]).
pub use crate::frames::prior_from;

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use gridmap::{MapFrame, PlanarPose};

    const N: usize = 10;

    fn settings() -> ShadowSettings {
        ShadowSettings {
            fatal_risk: 0.5,
            band_m: 2.0,
            ..ShadowSettings::default()
        }
    }

    fn geometry(pose: PlanarPose) -> GridGeometry {
        GridGeometry::new(N, N, 1.0, pose, MapFrame::RobotCentric).unwrap()
    }

    /// A yaw-fixed X-Racer map around the origin, heights absolute: a hazard in the middle
    /// column and the cell right of it, everything else 0.1; reliability 1, except row 0 (0.2).
    fn xracer_map() -> GridMap {
        let g = GridGeometry::new(
            N,
            N,
            1.0,
            PlanarPose::new(0.0, 0.0, 0.0, 0.0),
            MapFrame::YawFixed,
        )
        .unwrap();
        let mut m = GridMap::new(g, 1_000);
        let trav: Vec<f32> = (0..N * N)
            .map(|i| if i % N == 5 || i % N == 6 { 0.9 } else { 0.1 })
            .collect();
        let elev: Vec<f32> = (0..N * N).map(|i| 2.0 + (i % N) as f32 * 0.1).collect();
        let rel: Vec<f32> = (0..N * N).map(|i| if i < N { 0.2 } else { 1.0 }).collect();
        m.add_layer_data("traversability", LayerKind::Scalar, trav)
            .unwrap();
        m.add_layer_data("elevation", LayerKind::Height, elev)
            .unwrap();
        m.add_layer_data("reliability", LayerKind::Scalar, rel)
            .unwrap();
        m
    }

    fn frame<'a>(version: &'a str, t: &'a [f32], e: &'a [f32], r: &'a Reference) -> ModelFrame<'a> {
        ModelFrame {
            version,
            rows: N,
            cols: N,
            resolution_m: 1.0,
            traversability: t,
            elevation: e,
            latency_ms: 20.0,
            reference: Some(r),
        }
    }

    #[test]
    fn a_candidate_equal_to_xracer_scores_mse_0_and_f1_1_and_one_flipped_cell_counts_once() {
        let s = settings();
        // The vehicle 2 m up: heights become relative to it.
        let g = geometry(PlanarPose::new(0.0, 0.0, 2.0, 0.0));
        let r = Reference::on_grid(&xracer_map(), &g, 0.5).unwrap();
        assert_eq!(r.reliable.iter().filter(|x| **x).count(), 90);
        assert!(
            (r.elevation[N + 3] - 0.3).abs() < 1e-5,
            "{}",
            r.elevation[N + 3]
        );
        let exact = Agreement::new("v2", N, N, 1.0, &s).map(|mut a| {
            a.add(&r.traversability, &r.elevation, &r).unwrap();
            a.add_latency(30.0);
            a.add_latency(10.0);
            a.to_proto()
        });
        let p = exact.unwrap();
        assert_eq!(p.model_version, "v2");
        assert_eq!(p.reliable_cells, 90);
        assert_eq!(p.traversability_mse, 0.0);
        assert_eq!(p.elevation_mae_m, 0.0);
        assert_eq!(p.latency_ms_mean, 20.0);
        let scored: u64 = p.hazard_bands.iter().map(|b| b.cells).sum();
        assert_eq!(scored, 90);
        for b in &p.hazard_bands {
            if b.f1.is_finite() {
                assert_eq!((b.precision, b.recall, b.f1), (1.0, 1.0, 1.0), "{b:?}");
            }
        }
        // Flip one reliable hazard cell (row 5, column 5: 0.5 m from the centre, band 0-2 m) to
        // safe: one false negative more, in that band only; MSE grows by 0.8² / 90.
        let mut flipped = r.traversability.clone();
        let cell = 5 * N + 5;
        assert!(r.reliable[cell] && flipped[cell] >= 0.5);
        flipped[cell] = 0.1;
        let mut a = Agreement::new("v2", N, N, 1.0, &s).unwrap();
        a.add(&flipped, &r.elevation, &r).unwrap();
        let q = a.to_proto();
        assert!(
            (q.traversability_mse - 0.64 / 90.0).abs() < 1e-6,
            "{}",
            q.traversability_mse
        );
        let b0 = &q.hazard_bands[0];
        assert_eq!((b0.min_distance_m, b0.max_distance_m), (0.0, 2.0));
        let b0_exact = &p.hazard_bands[0];
        assert_eq!(b0.cells, b0_exact.cells);
        // Band 0 (under 2 m) loses one of its hazards to a false negative.
        let hz_in_band0 = (0..N * N)
            .filter(|&i| {
                let (row, col) = (i / N, i % N);
                let (x, y) = (col as f64 - 4.5, row as f64 - 4.5);
                r.reliable[i] && x.hypot(y) < 2.0 && r.traversability[i] >= 0.5
            })
            .count() as f64;
        assert_eq!(b0.recall, (hz_in_band0 - 1.0) / hz_in_band0);
        assert_eq!(b0.precision, 1.0);
        // The other bands are unchanged (compared as text: an undefined F1 is NaN).
        for (x, y) in q.hazard_bands.iter().zip(&p.hazard_bands).skip(1) {
            assert_eq!(format!("{x:?}"), format!("{y:?}"));
        }
        assert!(
            Agreement::new("v", N, N, 1.0, &s)
                .unwrap()
                .to_proto()
                .traversability_mse
                .is_nan()
        );
    }

    #[test]
    fn disagreement_counts_cells_and_an_event_opens_one_clip() {
        let p = [0.9, 0.9, 0.1, 0.1, f32::NAN];
        let c = [0.9, 0.1, 0.9, 0.1, 0.9];
        let d = Disagreement::between(&p, &c, 0.5);
        assert_eq!((d.cells, d.hazard_either, d.hazard_differ), (4, 3, 2));
        assert!((d.traversability_mse.unwrap() - 0.32).abs() < 1e-6);
        assert!((d.hazard_share().unwrap() - 2.0 / 3.0).abs() < 1e-12);
        let same = Disagreement::between(&p, &p, 0.5);
        assert_eq!(
            (same.hazard_differ, same.traversability_mse),
            (0, Some(0.0))
        );

        let s = ShadowSettings {
            event_min_hazard_cells: 3,
            event_hazard_share: 0.5,
            event_traversability_mse: 1.0,
            clip_ns: 5_000_000_000,
            ..settings()
        };
        let mut det = EventDetector::new(&s);
        let t = 100_000_000_000u64;
        let e = det.check(t, &d).unwrap();
        assert!((e.score - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(
            rr_proto::timestamp_to_nanos(e.clip_start.as_ref().unwrap()),
            Some(t - 5_000_000_000)
        );
        assert_eq!(
            rr_proto::timestamp_to_nanos(e.clip_end.as_ref().unwrap()),
            Some(t + 5_000_000_000)
        );
        assert!(e.reason.contains("2 of 3"), "{}", e.reason);
        // Inside the clip: no second event; after it, one.
        assert!(det.check(t + 4_000_000_000, &d).is_none());
        assert!(det.check(t + 5_000_000_000, &d).is_some());
        // Too few hazard cells for the share; the MSE threshold decides.
        let strict = ShadowSettings {
            event_min_hazard_cells: 4,
            event_traversability_mse: 0.3,
            ..s.clone()
        };
        let e = EventDetector::new(&strict).check(t, &d).unwrap();
        assert!(
            (e.score - 0.32).abs() < 1e-6 && e.reason.contains("MSE"),
            "{e:?}"
        );
        let never = ShadowSettings {
            event_traversability_mse: 0.33,
            ..strict
        };
        assert!(EventDetector::new(&never).check(t, &d).is_none());
    }

    #[test]
    fn the_candidate_is_skipped_when_it_would_still_run_as_the_next_frame_comes() {
        let mut b = ShadowBudget::new(1.0);
        // No cost measured yet: the first run is how it is learnt.
        assert_eq!(b.decide(0.0, false, Some(0.01)), ShadowDecision::Run);
        b.spent(0.08);
        // 80 ms of candidate, 10 ms left before the next frame: skipped, not run late.
        assert_eq!(
            b.decide(0.1, false, Some(0.01)),
            ShadowDecision::NewerFrameDue
        );
        // 110 ms left (half-speed replay): it fits.
        assert_eq!(b.decide(0.2, false, Some(0.11)), ShadowDecision::Run);
        // The mean follows the load: four quick 20 ms runs bring 80 ms down to 34.
        for _ in 0..4 {
            b.spent(0.02);
        }
        assert_eq!(b.decide(0.3, false, Some(0.04)), ShadowDecision::Run);
        // No period known yet: only the budget and a due frame decide.
        assert_eq!(b.decide(0.4, false, None), ShadowDecision::Run);
        // Allowed to hold the next frame back 50 ms: 80 ms of candidate fit 40 ms of slack.
        let mut d = ShadowBudget::with_delay(1.0, 0.05);
        d.spent(0.08);
        assert_eq!(d.decide(0.1, false, Some(0.04)), ShadowDecision::Run);
        assert_eq!(
            d.decide(0.2, false, Some(0.02)),
            ShadowDecision::NewerFrameDue
        );
    }

    #[test]
    fn the_frame_period_is_the_shortest_recent_interval_and_gaps_are_ignored() {
        let mut p = FramePeriod::default();
        assert_eq!(p.period_s(), None);
        p.note(10.0);
        assert_eq!(p.period_s(), None);
        // 10 Hz with one late frame and a 5 s pause.
        for t in [10.1, 10.2, 10.35, 10.4, 15.4, 15.5] {
            p.note(t);
        }
        let period = p.period_s().unwrap();
        assert!((period - 0.05).abs() < 1e-9, "{period}");
        let mut q = FramePeriod::default();
        for i in 0..40 {
            q.note(f64::from(i) * 0.1);
        }
        let period = q.period_s().unwrap();
        assert!((period - 0.1).abs() < 1e-9, "{period}");
        // The frame due at 3.9 s, now 3.95 s: the next one in 50 ms.
        let left = q.next_in_s(3.9, 3.95).unwrap();
        assert!((left - 0.05).abs() < 1e-9, "{left}");
        assert_eq!(q.intervals.len(), FramePeriod::WINDOW);
    }

    #[test]
    fn the_budget_skips_for_a_newer_frame_first_and_bounds_the_shadow_share() {
        let mut b = ShadowBudget::new(0.5);
        // A full bucket (0.5 s) runs the first frame; a newer frame due always skips.
        assert_eq!(b.decide(0.0, true, None), ShadowDecision::NewerFrameDue);
        assert_eq!(b.decide(0.0, false, None), ShadowDecision::Run);
        b.spent(0.8125);
        assert_eq!(b.credit_s(), -0.3125);
        // Earning 0.0625 s per 125 ms frame: in debt for 4 more frames, then it runs again.
        let mut t = 0.0;
        let mut skipped = 0;
        loop {
            t += 0.125;
            match b.decide(t, false, None) {
                ShadowDecision::OverBudget => skipped += 1,
                ShadowDecision::Run => break,
                d => panic!("{d:?}"),
            }
        }
        assert_eq!(skipped, 4);
        // Over a long run at 60 ms per inference and 100 ms frames, the share stays at 0.5.
        let mut b = ShadowBudget::new(0.5);
        let (mut ran, mut spent) = (0u32, 0.0);
        for i in 0..1000 {
            if b.decide(f64::from(i) * 0.1, false, None) == ShadowDecision::Run {
                ran += 1;
                b.spent(0.06);
                spent += 0.06;
            }
        }
        let share = spent / 100.0;
        assert!((0.49..=0.51).contains(&share), "{share} ({ran} runs)");
        assert_eq!(
            ShadowBudget::new(0.0).decide(1.0, false, None),
            ShadowDecision::Disabled
        );
        // An idle hour does not bank more than one second's worth.
        let mut b = ShadowBudget::new(0.2);
        b.decide(0.0, false, None);
        b.decide(3600.0, false, None);
        assert!((b.credit_s() - 0.2).abs() < 1e-12);
    }

    #[test]
    fn windows_close_by_distance_or_time_and_count_frames() {
        let s = ShadowSettings {
            report_every_m: 10.0,
            report_every_ns: 10_000_000_000,
            ..settings()
        };
        let g = geometry(PlanarPose::new(0.0, 0.0, 0.0, 0.0));
        let r = Reference::on_grid(&xracer_map(), &g, 0.5).unwrap();
        let mut rep = ShadowReporter::new("veh-1", &s);
        let t0 = 1_000_000_000_000u64;
        rep.note_odometer(100.0);
        // 0.5 m per 100 ms frame: 10 m after 20 frames (2 s), well before 10 s.
        let mut report = None;
        for i in 0..40u64 {
            let t = t0 + i * 100_000_000;
            rep.note_odometer(100.0 + 0.5 * i as f64);
            let cand = if i % 2 == 0 {
                CandidateFrame::Ran(frame("v3", &r.traversability, &r.elevation, &r))
            } else {
                CandidateFrame::Skipped(ModelId {
                    version: "v3",
                    rows: N,
                    cols: N,
                    resolution_m: 1.0,
                })
            };
            rep.frame(
                t,
                Some(frame("v2", &r.traversability, &r.elevation, &r)),
                cand,
            )
            .unwrap();
            if let Some(x) = rep.take_due(t) {
                report = Some((i, x));
                break;
            }
        }
        let (i, x) = report.unwrap();
        assert_eq!(i, 20);
        assert_eq!(x.vehicle_id, "veh-1");
        assert_eq!(x.distance_m, 10.0);
        assert_eq!(
            (x.frames_total, x.frames_shadowed, x.frames_skipped),
            (21, 11, 10)
        );
        let (c, p) = (x.candidate.unwrap(), x.production.unwrap());
        assert_eq!(
            (c.model_version.as_str(), p.model_version.as_str()),
            ("v3", "v2")
        );
        // Production is scored on the 11 frames the candidate ran on: the same cells.
        assert_eq!((c.reliable_cells, p.reliable_cells), (11 * 90, 11 * 90));
        assert_eq!(p.latency_ms_mean, 20.0);
        let ts = |t: &Option<rr_proto::Timestamp>| {
            rr_proto::timestamp_to_nanos(t.as_ref().unwrap()).unwrap()
        };
        assert_eq!(ts(&x.window_start), t0);
        assert_eq!(ts(&x.window_end), t0 + 20 * 100_000_000);

        // Standing still: the next window closes after 10 s, and starts where the last ended.
        let t1 = t0 + 20 * 100_000_000;
        let mut closed = None;
        for k in 1..=200u64 {
            let t = t1 + k * 100_000_000;
            rep.frame(
                t,
                Some(frame("v2", &r.traversability, &r.elevation, &r)),
                CandidateFrame::None,
            )
            .unwrap();
            if let Some(x) = rep.take_due(t) {
                closed = Some((k, x));
                break;
            }
        }
        let (k, x) = closed.unwrap();
        assert_eq!(k, 100);
        assert_eq!(ts(&x.window_start), t1);
        assert_eq!(
            (x.frames_total, x.frames_shadowed, x.frames_skipped),
            (100, 0, 0)
        );
        assert_eq!(x.distance_m, 0.0);
        assert!(x.candidate.is_none());
        // Without a candidate production is scored on every frame.
        assert_eq!(x.production.unwrap().reliable_cells, 100 * 90);
        // A window with no frame has no report; a partial one is closed on demand.
        assert!(rep.close(t1 + 200 * 100_000_000).is_none());
        rep.frame(
            t1 + 201 * 100_000_000,
            None,
            CandidateFrame::Ran(frame("v3", &r.traversability, &r.elevation, &r)),
        )
        .unwrap();
        let x = rep.close(t1 + 202 * 100_000_000).unwrap();
        assert!(x.production.is_none() && x.candidate.is_some());
        let st = rep.stats();
        assert_eq!(
            (st.frames_total, st.frames_shadowed, st.reports),
            (122, 12, 3)
        );
    }

    #[test]
    fn the_candidate_prior_is_its_previous_prediction_moved_and_normalised() {
        let g0 = geometry(PlanarPose::new(0.0, 0.0, 1.0, 0.0));
        let mut prev = GridMap::new(g0, 1_000_000_000);
        prev.add_layer_data("elevation", LayerKind::Height, vec![0.5; N * N])
            .unwrap();
        // 2 m forward and 0.5 m up: 0.5 m above the old centre is 0 above the new one; the two
        // columns ahead are unknown.
        let g1 = geometry(PlanarPose::new(2.0, 0.0, 1.5, 0.0));
        let p = prior_from(&prev, &g1, 1_100_000_000, 0.05).unwrap();
        assert_eq!(p.iter().filter(|v| v.is_nan()).count(), 2 * N);
        assert!(p.iter().filter(|v| !v.is_nan()).all(|v| v.abs() < 1e-6));
        let g2 = geometry(PlanarPose::new(0.0, 0.0, 0.0, 0.0));
        let p = prior_from(&prev, &g2, 1_100_000_000, 0.05).unwrap();
        assert!(p.iter().all(|v| (v - 0.075).abs() < 1e-6));
        assert!(prior_from(&prev, &g2, 2_100_000_000, 0.05).is_none());
    }
}
