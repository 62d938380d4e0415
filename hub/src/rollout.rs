//! The rollout controller (issue 9): validated model versions go to the vehicles group by group,
//! run there in shadow mode beside production, and are promoted or stopped by the evidence of
//! the vehicles' shadow reports; after a promotion a regression watch rolls the group back.
//!
//! The vehicle groups are registry alias groups. Per stage group `G` (in the order of
//! `[rollout] stages`): `G/production` is what its vehicles publish and `G/candidate` what they
//! shadow. The controller publishes each stage's signed [`ModelAssignment`] on
//! `hub/assignments/<G>`, takes each vehicle's `ShadowReport` into the evidence of its group's
//! candidate (and production), and moves the aliases:
//!
//! 1. **Start.** A version the gate validated becomes `stages[0]/candidate` (`auto_start`), or
//!    an operator starts it at a stage ([`RolloutController::start`]).
//! 2. **Shadow.** Reports from vehicles of `G` whose candidate is `G/candidate` add up, weighted
//!    by distance, in a persisted evidence record (a sled tree of the catalogue's database).
//!    Once the candidate's measured distance reaches `min_distance_m` the record is frozen and
//!    judged by [`shadow_gate`]: pass promotes (`G/production` = V, `G/candidate` removed, then
//!    the next stage's candidate = V), or waits for an operator when `auto_promote` is off;
//!    fail stops the rollout (`G/candidate` removed). Every move has actor [`ROLLOUT_ACTOR`]
//!    and the numbers in its reason.
//! 3. **Watch.** After a promotion, the production side of `G`'s reports adds up in a second
//!    record; at `watch_distance_m` it is frozen and compared with the version's own shadow-phase
//!    MSE (or, promoted without shadow evidence, the previous production's measured MSE): more
//!    than `regression_tolerance` worse rolls `G/production` back to the audit entry's `from`
//!    and removes the version as a candidate everywhere.
//!
//! Nothing is kept only in memory: each decision is derived from the registry's aliases, its
//! audit log and the persisted evidence (each record is keyed by the audit entry that began its
//! phase), so a hub killed at any point resumes where it was, and no decision is taken twice.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use model_registry::registry::{CANDIDATE_ALIAS, PRODUCTION_ALIAS};
use model_registry::{
    AliasEntry, AuditAction, AuditEntry, ModelAssignment, Registry, RegistryError, SignedDocument,
    Status, VersionId,
};
use rr_proto::roadrunner::v1::{ModelAgreement, ShadowReport, VehicleStatus};
use serde::{Deserialize, Serialize};

/// The audit actor of the controller's own alias moves.
pub const ROLLOUT_ACTOR: &str = "rollout";
/// The sled tree (in the catalogue's database) holding the evidence records.
pub const EVIDENCE_TREE: &str = "rollout_evidence";
/// Every rollback's audit reason starts with this, so a rollback is never watched or widened.
pub const ROLLBACK_PREFIX: &str = "rollback: ";
/// A report window longer than this is implausible (windows are about 10 m or 10 s) and ignored.
pub const MAX_REPORT_DISTANCE_M: f64 = 1000.0;

/// `[rollout]` in `hub.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RolloutConfig {
    /// Vehicle groups in rollout order; the last is the fleet-wide group (`training.group`).
    pub stages: Vec<String>,
    /// A version the gate validates becomes the first stage's candidate.
    pub auto_start: bool,
    /// Promote when a stage's evidence passes (off: the stage awaits an operator's promote).
    pub auto_promote: bool,
    /// Shadow driving with a measured candidate MSE a stage needs before it is judged, m.
    pub min_distance_m: f64,
    /// The candidate's traversability MSE vs X-Racer may be at most production's x (1 + this).
    pub mse_tolerance: f64,
    /// The candidate's hazard F1 per band may be at most this much below production's.
    pub f1_tolerance: f64,
    /// With no production in the group, the candidate's MSE vs X-Racer must be at most this.
    pub max_mse_vs_xracer: f64,
    /// Production driving after a promotion over which the regression watch judges, m.
    pub watch_distance_m: f64,
    /// Roll back when the new production's MSE exceeds its baseline by more than this fraction.
    pub regression_tolerance: f64,
    /// How often each stage's assignment is published, s.
    pub assignment_period_s: f64,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        Self {
            stages: vec!["canary".into(), "default".into()],
            auto_start: true,
            auto_promote: true,
            min_distance_m: 200.0,
            mse_tolerance: 0.05,
            f1_tolerance: 0.02,
            max_mse_vs_xracer: 0.05,
            watch_distance_m: 200.0,
            regression_tolerance: 0.2,
            assignment_period_s: 2.0,
        }
    }
}

impl RolloutConfig {
    /// Checks the settings; the message names the field and what to set.
    pub fn validate(&self) -> Result<(), String> {
        if self.stages.is_empty() {
            return Err("rollout.stages is empty: list the vehicle groups in rollout order, e.g. [\"canary\", \"default\"]".into());
        }
        let mut seen = BTreeSet::new();
        for s in &self.stages {
            if !model_registry::registry::is_valid_name(s) {
                return Err(format!(
                    "rollout.stages: `{s}` must be 1-64 characters of [a-z0-9_-]"
                ));
            }
            if !seen.insert(s) {
                return Err(format!("rollout.stages lists `{s}` twice"));
            }
        }
        let non_negative = [
            ("min_distance_m", self.min_distance_m),
            ("mse_tolerance", self.mse_tolerance),
            ("f1_tolerance", self.f1_tolerance),
            ("max_mse_vs_xracer", self.max_mse_vs_xracer),
            ("watch_distance_m", self.watch_distance_m),
            ("regression_tolerance", self.regression_tolerance),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!(
                    "rollout.{name} = {v} must be a non-negative number"
                ));
            }
        }
        if !(self.assignment_period_s.is_finite()
            && (0.05..=3600.0).contains(&self.assignment_period_s))
        {
            return Err(format!(
                "rollout.assignment_period_s = {} must be between 0.05 and 3600 s",
                self.assignment_period_s
            ));
        }
        Ok(())
    }

    /// The fleet-wide group: the last stage.
    pub fn last_stage(&self) -> &str {
        self.stages.last().map_or("default", String::as_str)
    }

    /// The position of `group` among the stages.
    pub fn stage_index(&self, group: &str) -> Option<usize> {
        self.stages.iter().position(|s| s == group)
    }
}

/// Errors of the controller; each says what to do.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    /// The registry failed or refused.
    #[error("model registry: {0}")]
    Registry(#[from] RegistryError),
    /// The evidence tree failed.
    #[error("rollout evidence (sled tree {EVIDENCE_TREE}): {0}")]
    Db(#[from] sled::Error),
    /// An evidence record cannot be decoded.
    #[error(
        "rollout evidence record {key} is corrupt: {problem}; delete it (the stage gathers its evidence again)"
    )]
    Corrupt {
        /// The record's key.
        key: String,
        /// What is wrong.
        problem: String,
    },
    /// An operator's request cannot be carried out.
    #[error("{0}")]
    Refused(String),
}

// ---------------------------------------------------------------------------------------------
// Evidence.

/// One hazard band's distance-weighted F1.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BandAggregate {
    /// Inner radius, m.
    pub min_distance_m: f64,
    /// Outer radius, m.
    pub max_distance_m: f64,
    /// Sum of F1 x distance over the reports that measured the band.
    pub f1_distance: f64,
    /// Distance of those reports, m.
    pub distance_m: f64,
    /// Cells compared.
    pub cells: u64,
}

impl BandAggregate {
    /// The distance-weighted mean F1.
    pub fn f1(&self) -> Option<f64> {
        (self.distance_m > 0.0).then(|| self.f1_distance / self.distance_m)
    }
}

/// One model's agreement with X-Racer summed over reports, weighted by each report's distance.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AgreementAggregate {
    /// Distance of the reports with a measured traversability MSE, m.
    pub distance_m: f64,
    /// Sum of MSE x distance.
    pub mse_distance: f64,
    /// Sum of elevation MAE x distance.
    pub elevation_mae_distance: f64,
    /// Reliable cells compared.
    pub reliable_cells: u64,
    /// Sum of mean latency x distance.
    pub latency_ms_distance: f64,
    /// Per band, keyed `"<min>-<max>"` in metres.
    pub bands: BTreeMap<String, BandAggregate>,
}

/// Whether a report's agreement carries a traversability MSE that can be counted.
pub fn is_measured(a: &ModelAgreement) -> bool {
    a.reliable_cells > 0 && a.traversability_mse.is_finite() && a.traversability_mse >= 0.0
}

fn band_key(min: f64, max: f64) -> String {
    format!("{min:.1}-{max:.1}")
}

impl AgreementAggregate {
    /// Adds one report's agreement over `distance_m` (a measured one: [`is_measured`]).
    pub fn add(&mut self, a: &ModelAgreement, distance_m: f64) {
        self.distance_m += distance_m;
        self.mse_distance += a.traversability_mse * distance_m;
        if a.elevation_mae_m.is_finite() {
            self.elevation_mae_distance += a.elevation_mae_m * distance_m;
        }
        if a.latency_ms_mean.is_finite() {
            self.latency_ms_distance += a.latency_ms_mean * distance_m;
        }
        self.reliable_cells += a.reliable_cells;
        for b in &a.hazard_bands {
            if b.cells == 0 || !b.f1.is_finite() || !b.min_distance_m.is_finite() {
                continue;
            }
            let agg = self
                .bands
                .entry(band_key(b.min_distance_m, b.max_distance_m))
                .or_insert_with(|| BandAggregate {
                    min_distance_m: b.min_distance_m,
                    max_distance_m: b.max_distance_m,
                    ..BandAggregate::default()
                });
            agg.f1_distance += b.f1 * distance_m;
            agg.distance_m += distance_m;
            agg.cells += b.cells;
        }
    }

    /// The distance-weighted traversability MSE vs X-Racer.
    pub fn mse(&self) -> Option<f64> {
        (self.distance_m > 0.0).then(|| self.mse_distance / self.distance_m)
    }

    /// The distance-weighted elevation MAE vs X-Racer, m.
    pub fn elevation_mae(&self) -> Option<f64> {
        (self.distance_m > 0.0).then(|| self.elevation_mae_distance / self.distance_m)
    }
}

/// Which phase an evidence record belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// The version is the group's candidate.
    Shadow,
    /// The version is the group's production (the regression watch).
    Production,
}

impl Phase {
    fn name(self) -> &'static str {
        match self {
            Phase::Shadow => "shadow",
            Phase::Production => "production",
        }
    }
}

/// What a group's vehicles reported about one version in one phase. The phase began with the
/// audit entry `since_seq` that made the version the group's candidate (or production), so a
/// later candidacy of the same version gathers its own evidence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evidence {
    /// The vehicle group.
    pub group: String,
    /// The phase.
    pub phase: Phase,
    /// The version judged.
    pub version: VersionId,
    /// The audit entry that began the phase.
    pub since_seq: u64,
    /// The group's production while the reports came (shadow phase).
    pub production_version: Option<VersionId>,
    /// Distance of the accepted reports, m.
    pub distance_m: f64,
    /// Accepted reports.
    pub reports: u64,
    /// The candidate side (shadow phase).
    pub candidate: AgreementAggregate,
    /// The production side: the group's production in the shadow phase, the version itself in
    /// the production phase.
    pub production: AgreementAggregate,
    /// Per vehicle, the end of the last accepted window (ns): a report not after it is a replay.
    pub last_window_end_ns: BTreeMap<String, u64>,
    /// When the judged side reached its distance and the record stopped taking reports, ms.
    pub frozen_unix_ms: Option<u64>,
}

impl Evidence {
    fn new(group: &str, phase: Phase, version: VersionId, since_seq: u64) -> Self {
        Self {
            group: group.into(),
            phase,
            version,
            since_seq,
            production_version: None,
            distance_m: 0.0,
            reports: 0,
            candidate: AgreementAggregate::default(),
            production: AgreementAggregate::default(),
            last_window_end_ns: BTreeMap::new(),
            frozen_unix_ms: None,
        }
    }

    /// The side the record judges: the candidate in the shadow phase, production after.
    pub fn judged(&self) -> &AgreementAggregate {
        match self.phase {
            Phase::Shadow => &self.candidate,
            Phase::Production => &self.production,
        }
    }

    fn key(&self) -> String {
        evidence_key(&self.group, self.phase, self.version, self.since_seq)
    }
}

fn evidence_key(group: &str, phase: Phase, version: VersionId, since_seq: u64) -> String {
    format!("{group}/{}/{:020}/{since_seq:020}", phase.name(), version.0)
}

/// One shadow report's window, as the evidence records it.
struct WindowReport<'a> {
    vehicle: &'a str,
    window_end: u64,
    distance_m: f64,
}

/// The shadow gate's verdict on a stage's evidence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GateVerdict {
    /// Whether the candidate may be promoted.
    pub passed: bool,
    /// Why, with the numbers.
    pub reason: String,
}

/// Judges a shadow-phase record: the candidate's distance-weighted traversability MSE vs
/// X-Racer is at most production's x (1 + `mse_tolerance`) when production was measured on the
/// same reports (otherwise at most `max_mse_vs_xracer`), and in every hazard band both measured
/// the candidate's F1 is at most `f1_tolerance` below production's. `None` until the candidate's
/// measured distance reaches `min_distance_m`.
pub fn shadow_gate(e: &Evidence, config: &RolloutConfig) -> Option<GateVerdict> {
    let c = &e.candidate;
    if c.distance_m < config.min_distance_m {
        return None;
    }
    let cand_mse = c.mse()?;
    let mut failures = Vec::new();
    let mut checks = Vec::new();
    match e.production.mse() {
        Some(prod_mse) => {
            let limit = prod_mse * (1.0 + config.mse_tolerance);
            let text = format!(
                "traversability MSE vs X-Racer {cand_mse:.5} vs production {}'s {prod_mse:.5} (limit {limit:.5} = x{:.3})",
                e.production_version
                    .map_or_else(|| "?".into(), |p| p.to_string()),
                1.0 + config.mse_tolerance
            );
            if cand_mse <= limit {
                checks.push(text);
            } else {
                failures.push(text);
            }
        }
        None => {
            let text = format!(
                "traversability MSE vs X-Racer {cand_mse:.5} (limit {:.5}, no production measured)",
                config.max_mse_vs_xracer
            );
            if cand_mse <= config.max_mse_vs_xracer {
                checks.push(text);
            } else {
                failures.push(text);
            }
        }
    }
    for (key, band) in &c.bands {
        let (Some(cf1), Some(pf1)) = (
            band.f1(),
            e.production.bands.get(key).and_then(BandAggregate::f1),
        ) else {
            continue;
        };
        let text = format!(
            "hazard F1 {:.0}-{:.0} m {cf1:.3} vs production {pf1:.3} (at most {:.3} lower)",
            band.min_distance_m, band.max_distance_m, config.f1_tolerance
        );
        if cf1 >= pf1 - config.f1_tolerance {
            checks.push(text);
        } else {
            failures.push(text);
        }
    }
    let over = format!(
        "{} over {:.0} m of shadow driving ({} reports)",
        e.version, c.distance_m, e.reports
    );
    Some(if failures.is_empty() {
        GateVerdict {
            passed: true,
            reason: format!("{over} passed: {}", checks.join("; ")),
        }
    } else {
        GateVerdict {
            passed: false,
            reason: format!("{over} failed: {}", failures.join("; ")),
        }
    })
}

/// What the regression watch compares a new production with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Baseline {
    /// The MSE vs X-Racer the production must not exceed by more than the tolerance.
    pub mse: f64,
    /// Where it comes from, in words.
    pub source: String,
    /// True when `mse` is the absolute `max_mse_vs_xracer` (nothing was measured before).
    pub absolute: bool,
}

/// The regression watch's arithmetic: `Some(reason)` when `measured` (the new production's
/// MSE vs X-Racer over the watch distance) exceeds the baseline by more than
/// `regression_tolerance` (relative; an absolute baseline is a plain limit).
pub fn regression(
    version: VersionId,
    measured: f64,
    distance_m: f64,
    baseline: &Baseline,
    config: &RolloutConfig,
) -> Option<String> {
    let limit = if baseline.absolute {
        baseline.mse
    } else {
        baseline.mse * (1.0 + config.regression_tolerance)
    };
    (measured > limit).then(|| {
        let by = if baseline.mse > 0.0 {
            format!(" (+{:.0}%)", (measured / baseline.mse - 1.0) * 100.0)
        } else {
            String::new()
        };
        format!(
            "{version}'s traversability MSE vs X-Racer {measured:.5} over {distance_m:.0} m of production driving exceeds {}'s {:.5}{by}, limit {limit:.5}",
            baseline.source, baseline.mse
        )
    })
}

// ---------------------------------------------------------------------------------------------
// State.

/// Where a stage stands, derived from the aliases, the audit log and the evidence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageState {
    /// The vehicle group.
    pub group: String,
    /// Its position in the rollout order.
    pub index: usize,
    /// `G/production`.
    pub production: Option<VersionId>,
    /// `G/candidate`.
    pub candidate: Option<VersionId>,
    /// The latest audit entry that moved or removed one of the group's aliases.
    pub audit_seq: u64,
    /// `idle`, `shadow` (gathering), `awaiting_approval` (passed, auto_promote off),
    /// `watch` (production under the regression watch), `watch_passed`.
    pub phase: String,
    /// The candidate's evidence.
    pub shadow: Option<EvidenceSummary>,
    /// The production's evidence (the regression watch).
    pub watch: Option<EvidenceSummary>,
}

/// An evidence record in numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvidenceSummary {
    /// The version judged.
    pub version: VersionId,
    /// The audit entry that began the phase.
    pub since_seq: u64,
    /// Accepted reports.
    pub reports: u64,
    /// Distance with a measured MSE of the judged side, m.
    pub distance_m: f64,
    /// Distance the phase needs, m.
    pub required_distance_m: f64,
    /// Candidate MSE vs X-Racer (shadow).
    pub candidate_mse: Option<f64>,
    /// Production MSE vs X-Racer.
    pub production_mse: Option<f64>,
    /// The gate's verdict once the distance is reached (shadow).
    pub verdict: Option<GateVerdict>,
    /// The baseline (watch).
    pub baseline: Option<Baseline>,
}

/// What happened to a report.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReportOutcome {
    /// The shadow evidence it went into (`group/version`), or why not.
    pub shadow: Result<String, String>,
    /// The watch evidence it went into, or why not.
    pub production: Result<String, String>,
}

impl ReportOutcome {
    fn ignored(why: String) -> Self {
        Self {
            shadow: Err(why.clone()),
            production: Err(why),
        }
    }
}

/// What one round of the controller did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StepActions {
    /// One line per alias move, with the reason.
    pub moves: Vec<String>,
}

/// The last thing heard from a vehicle.
#[derive(Debug, Clone, Default)]
struct VehicleSeen {
    status: Option<(VehicleStatus, u64)>,
    report: Option<(ShadowReport, u64)>,
}

/// What the operator status shows of one vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VehicleView {
    /// The vehicle.
    pub vehicle: String,
    /// Its liveliness token is present.
    pub online: bool,
    /// Its rollout group (from its status).
    pub group: Option<String>,
    /// The production model it runs.
    pub production_model: Option<String>,
    /// The candidate it shadows.
    pub candidate_model: Option<String>,
    /// Spool segments not yet acknowledged.
    pub spool_segments_pending: Option<u64>,
    /// Spool bytes not yet acknowledged.
    pub spool_bytes_pending: Option<u64>,
    /// Distance since the agent started, m.
    pub distance_m: Option<f64>,
    /// Age of the last status, s.
    pub status_age_s: Option<f64>,
    /// The last shadow report.
    pub last_shadow_report: Option<ReportSummary>,
    /// The warnings of its last status (`model_refused: 2`, spool gaps, silent sensors).
    #[serde(default)]
    pub warnings: Vec<String>,
}

/// A shadow report in a line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportSummary {
    /// End of the window, ms since the Unix epoch.
    pub window_end_unix_ms: Option<u64>,
    /// Distance, m.
    pub distance_m: f64,
    /// Candidate version and MSE vs X-Racer, when the window measured one.
    pub candidate: Option<(String, f64)>,
    /// Production version and MSE vs X-Racer, when the window measured one.
    pub production: Option<(String, f64)>,
    /// Frames shadowed and skipped.
    pub frames_shadowed: u64,
    /// Frames skipped for shadow.
    pub frames_skipped: u64,
    /// Disagreement events.
    pub events: usize,
}

impl ReportSummary {
    fn of(r: &ShadowReport) -> Self {
        // A window without a measured MSE reports NaN, which JSON cannot carry (serde_json
        // writes null, and the operator's reader would refuse the whole status).
        let side = |a: &Option<ModelAgreement>| {
            a.as_ref()
                .filter(|a| a.traversability_mse.is_finite())
                .map(|a| (a.model_version.clone(), a.traversability_mse))
        };
        Self {
            window_end_unix_ms: r
                .window_end
                .as_ref()
                .and_then(rr_proto::timestamp_to_nanos)
                .map(|ns| ns / 1_000_000),
            distance_m: r.distance_m,
            candidate: side(&r.candidate),
            production: side(&r.production),
            frames_shadowed: r.frames_shadowed,
            frames_skipped: r.frames_skipped,
            events: r.events.len(),
        }
    }
}

fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}

/// A report side's version and agreement, when it carries a measured MSE.
fn measured_side(a: &Option<ModelAgreement>) -> Option<(VersionId, &ModelAgreement)> {
    a.as_ref()
        .filter(|a| is_measured(a))
        .and_then(|a| a.model_version.parse::<VersionId>().ok().map(|v| (v, a)))
}

fn is_rollback(e: &AuditEntry) -> bool {
    e.reason.starts_with(ROLLBACK_PREFIX)
}

/// The group's two rollout aliases with the audit entries that set them.
struct GroupAliases {
    production: Option<AliasEntry>,
    candidate: Option<AliasEntry>,
}

/// The rollout controller of one hub (see the module documentation). `Send + Sync`: the
/// flywheel thread, the Zenoh callbacks and the operator queries share it; decisions are taken
/// under one lock.
pub struct RolloutController {
    registry: Arc<Registry>,
    evidence: sled::Tree,
    config: RolloutConfig,
    decide: Mutex<()>,
    seen: Mutex<BTreeMap<String, VehicleSeen>>,
    awaiting_logged: Mutex<BTreeSet<String>>,
}

impl std::fmt::Debug for RolloutController {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RolloutController")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic elsewhere while holding the lock leaves plain data, still usable.
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl RolloutController {
    /// The controller over `registry`, keeping its evidence in the tree [`EVIDENCE_TREE`] of
    /// `db` (the catalogue's database).
    pub fn open(
        registry: Arc<Registry>,
        db: &sled::Db,
        config: RolloutConfig,
    ) -> Result<Self, RolloutError> {
        config.validate().map_err(RolloutError::Refused)?;
        let evidence = db.open_tree(EVIDENCE_TREE)?;
        Ok(Self {
            registry,
            evidence,
            config,
            decide: Mutex::new(()),
            seen: Mutex::new(BTreeMap::new()),
            awaiting_logged: Mutex::new(BTreeSet::new()),
        })
    }

    /// The settings.
    pub fn config(&self) -> &RolloutConfig {
        &self.config
    }

    /// The registry.
    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    fn group_aliases(&self, group: &str) -> Result<GroupAliases, RolloutError> {
        let mut out = GroupAliases {
            production: None,
            candidate: None,
        };
        for a in self.registry.aliases()? {
            if a.group != group {
                continue;
            }
            if a.alias == PRODUCTION_ALIAS {
                out.production = Some(a);
            } else if a.alias == CANDIDATE_ALIAS {
                out.candidate = Some(a);
            }
        }
        Ok(out)
    }

    fn load(&self, key: &str) -> Result<Option<Evidence>, RolloutError> {
        match self.evidence.get(key.as_bytes())? {
            None => Ok(None),
            Some(bytes) => {
                serde_json::from_slice(&bytes)
                    .map(Some)
                    .map_err(|e| RolloutError::Corrupt {
                        key: key.into(),
                        problem: e.to_string(),
                    })
            }
        }
    }

    fn store(&self, e: &Evidence) -> Result<(), RolloutError> {
        let bytes = serde_json::to_vec(e).map_err(|err| RolloutError::Corrupt {
            key: e.key(),
            problem: format!("cannot encode: {err}"),
        })?;
        self.evidence.insert(e.key().as_bytes(), bytes)?;
        self.evidence.flush()?;
        Ok(())
    }

    /// Every evidence record of `group` in `phase` about `version`, oldest phase first.
    pub fn evidence_of(
        &self,
        group: &str,
        phase: Phase,
        version: VersionId,
    ) -> Result<Vec<Evidence>, RolloutError> {
        let prefix = format!("{group}/{}/{:020}/", phase.name(), version.0);
        let mut out = Vec::new();
        for item in self.evidence.scan_prefix(prefix.as_bytes()) {
            let (k, v) = item?;
            let key = String::from_utf8_lossy(&k).into_owned();
            out.push(
                serde_json::from_slice(&v).map_err(|e| RolloutError::Corrupt {
                    key,
                    problem: e.to_string(),
                })?,
            );
        }
        Ok(out)
    }

    /// Every evidence record of `group` in `phase`.
    fn evidence_in(&self, group: &str, phase: Phase) -> Result<Vec<Evidence>, RolloutError> {
        let prefix = format!("{group}/{}/", phase.name());
        let mut out = Vec::new();
        for item in self.evidence.scan_prefix(prefix.as_bytes()) {
            let (k, v) = item?;
            let key = String::from_utf8_lossy(&k).into_owned();
            out.push(serde_json::from_slice::<Evidence>(&v).map_err(|e| {
                RolloutError::Corrupt {
                    key,
                    problem: e.to_string(),
                }
            })?);
        }
        Ok(out)
    }

    /// Records a vehicle's status (its group decides which evidence its reports go into).
    pub fn observe_status(&self, vehicle: &str, status: VehicleStatus) {
        lock(&self.seen).entry(vehicle.into()).or_default().status = Some((status, now_ms()));
    }

    /// The group a vehicle's last status named.
    pub fn group_of(&self, vehicle: &str) -> Option<String> {
        lock(&self.seen)
            .get(vehicle)
            .and_then(|s| s.status.as_ref())
            .map(|(s, _)| s.group.clone())
            .filter(|g| !g.is_empty())
    }

    /// Takes a shadow report published on `fleet/<vehicle>/shadow/report` into the evidence of
    /// the vehicle's group: the shadow record when its candidate is the group's candidate, the
    /// watch record when its production is the group's production. Reports from a vehicle of
    /// unknown group, from another vehicle than the key's, of an implausible distance, of a
    /// window not after the vehicle's last one, or about other versions are ignored (the outcome
    /// says why).
    pub fn take_report(
        &self,
        vehicle: &str,
        report: &ShadowReport,
    ) -> Result<ReportOutcome, RolloutError> {
        lock(&self.seen).entry(vehicle.into()).or_default().report =
            Some((report.clone(), now_ms()));
        if !report.vehicle_id.is_empty() && report.vehicle_id != vehicle {
            return Ok(ReportOutcome::ignored(format!(
                "the report names vehicle {} but came on {vehicle}'s key",
                report.vehicle_id
            )));
        }
        let Some(group) = self.group_of(vehicle) else {
            return Ok(ReportOutcome::ignored(format!(
                "no status with a group from {vehicle} yet"
            )));
        };
        if self.config.stage_index(&group).is_none() {
            return Ok(ReportOutcome::ignored(format!(
                "{vehicle}'s group {group} is not a rollout stage"
            )));
        }
        let d = report.distance_m;
        if !(d.is_finite() && d > 0.0 && d <= MAX_REPORT_DISTANCE_M) {
            return Ok(ReportOutcome::ignored(format!(
                "distance {d} m is not in (0, {MAX_REPORT_DISTANCE_M}]"
            )));
        }
        let window_end = report
            .window_end
            .as_ref()
            .and_then(rr_proto::timestamp_to_nanos)
            .unwrap_or(0);
        let _guard = lock(&self.decide);
        let aliases = self.group_aliases(&group)?;
        let production = aliases.production.as_ref().map(|a| a.version);
        let cand = measured_side(&report.candidate);
        let prod = measured_side(&report.production);
        let window = WindowReport {
            vehicle,
            window_end,
            distance_m: d,
        };

        let shadow = match (&aliases.candidate, cand) {
            (None, _) => Err(format!("{group} has no candidate")),
            (Some(_), None) => Err("the report has no measured candidate".into()),
            (Some(c), Some((v, _))) if v != c.version => Err(format!(
                "stale candidate {v}: {group}'s candidate is {}",
                c.version
            )),
            (Some(c), Some((_, agreement))) => self.record_window(
                &group,
                Phase::Shadow,
                (c.version, c.audit_seq),
                &window,
                |e| {
                    e.production_version = production;
                    e.candidate.add(agreement, d);
                    if let Some((pv, pa)) = prod
                        && Some(pv) == production
                    {
                        e.production.add(pa, d);
                    }
                    e.candidate.distance_m >= self.config.min_distance_m
                },
            )?,
        };
        let production_outcome = match (&aliases.production, prod) {
            (None, _) => Err(format!("{group} has no production")),
            (Some(_), None) => Err("the report has no measured production".into()),
            (Some(p), Some((v, _))) if v != p.version => Err(format!(
                "production {v} is not {group}'s production {}",
                p.version
            )),
            (Some(p), Some((_, agreement))) => self.record_window(
                &group,
                Phase::Production,
                (p.version, p.audit_seq),
                &window,
                |e| {
                    e.production_version = Some(p.version);
                    e.production.add(agreement, d);
                    e.production.distance_m >= self.config.watch_distance_m
                },
            )?,
        };
        Ok(ReportOutcome {
            shadow,
            production: production_outcome,
        })
    }

    /// Adds one report window to the evidence of (`group`, `phase`, version since audit
    /// entry): refused once the record has its distance, or when the window is not after the
    /// vehicle's last one (a replay); `add` folds the agreement in and says whether the record
    /// now has its distance (it is frozen then, so a verdict never changes after a restart).
    fn record_window(
        &self,
        group: &str,
        phase: Phase,
        (version, since_seq): (VersionId, u64),
        report: &WindowReport<'_>,
        add: impl FnOnce(&mut Evidence) -> bool,
    ) -> Result<Result<String, String>, RolloutError> {
        let key = evidence_key(group, phase, version, since_seq);
        let mut e = self
            .load(&key)?
            .unwrap_or_else(|| Evidence::new(group, phase, version, since_seq));
        if e.frozen_unix_ms.is_some() {
            return Ok(Err(format!("{key} has its distance already")));
        }
        if e.last_window_end_ns
            .get(report.vehicle)
            .is_some_and(|last| report.window_end <= *last)
        {
            return Ok(Err(format!(
                "a window of {} not after its last one",
                report.vehicle
            )));
        }
        let complete = add(&mut e);
        e.distance_m += report.distance_m;
        e.reports += 1;
        e.last_window_end_ns
            .insert(report.vehicle.into(), report.window_end);
        if complete {
            e.frozen_unix_ms = Some(now_ms());
        }
        self.store(&e)?;
        Ok(Ok(key))
    }

    fn audit_entry(&self, seq: u64) -> Result<Option<AuditEntry>, RolloutError> {
        Ok(self
            .registry
            .audit(seq)?
            .into_iter()
            .next()
            .filter(|e| e.seq == seq))
    }

    /// The baseline of the regression watch of `version`, promoted in `group` by `entry`.
    pub fn baseline(
        &self,
        group: &str,
        version: VersionId,
        entry: &AuditEntry,
    ) -> Result<Baseline, RolloutError> {
        // Its own shadow phase in this group, the latest one before the promotion.
        let own = self
            .evidence_of(group, Phase::Shadow, version)?
            .into_iter()
            .filter(|e| e.since_seq < entry.seq)
            .filter_map(|e| {
                e.candidate
                    .mse()
                    .map(|m| (e.since_seq, m, e.candidate.distance_m))
            })
            .max_by_key(|(seq, _, _)| *seq);
        if let Some((_, mse, d)) = own {
            return Ok(Baseline {
                mse,
                source: format!("its own shadow phase in {group} ({d:.0} m)"),
                absolute: false,
            });
        }
        if let Some(prev) = entry.from {
            let measured = self
                .evidence_of(group, Phase::Production, prev)?
                .into_iter()
                .filter(|e| e.since_seq < entry.seq)
                .filter_map(|e| {
                    e.production
                        .mse()
                        .map(|m| (e.since_seq, m, e.production.distance_m))
                })
                .max_by_key(|(seq, _, _)| *seq);
            let measured = match measured {
                Some(m) => Some(m),
                None => self
                    .evidence_in(group, Phase::Shadow)?
                    .into_iter()
                    .filter(|e| e.production_version == Some(prev) && e.since_seq < entry.seq)
                    .filter_map(|e| {
                        e.production
                            .mse()
                            .map(|m| (e.since_seq, m, e.production.distance_m))
                    })
                    .max_by_key(|(seq, _, _)| *seq),
            };
            if let Some((_, mse, d)) = measured {
                return Ok(Baseline {
                    mse,
                    source: format!("the previous production {prev} in {group} ({d:.0} m)"),
                    absolute: false,
                });
            }
        }
        Ok(Baseline {
            mse: self.config.max_mse_vs_xracer,
            source: "rollout.max_mse_vs_xracer (nothing measured before)".into(),
            absolute: true,
        })
    }

    /// Where every stage stands.
    pub fn stages(&self) -> Result<Vec<StageState>, RolloutError> {
        let mut out = Vec::new();
        for (index, group) in self.config.stages.iter().enumerate() {
            out.push(self.stage(group, index)?);
        }
        Ok(out)
    }

    fn stage(&self, group: &str, index: usize) -> Result<StageState, RolloutError> {
        let aliases = self.group_aliases(group)?;
        let mut phase = "idle".to_string();
        let shadow = match &aliases.candidate {
            Some(c) => {
                phase = "shadow".into();
                let key = evidence_key(group, Phase::Shadow, c.version, c.audit_seq);
                let e = self
                    .load(&key)?
                    .unwrap_or_else(|| Evidence::new(group, Phase::Shadow, c.version, c.audit_seq));
                let verdict = shadow_gate(&e, &self.config);
                if verdict.as_ref().is_some_and(|v| v.passed) && !self.config.auto_promote {
                    phase = "awaiting_approval".into();
                }
                Some(EvidenceSummary {
                    version: c.version,
                    since_seq: c.audit_seq,
                    reports: e.reports,
                    distance_m: e.candidate.distance_m,
                    required_distance_m: self.config.min_distance_m,
                    candidate_mse: e.candidate.mse(),
                    production_mse: e.production.mse(),
                    verdict,
                    baseline: None,
                })
            }
            None => None,
        };
        let watch = match &aliases.production {
            Some(p) => match self.audit_entry(p.audit_seq)? {
                Some(entry) if !is_rollback(&entry) => {
                    let key = evidence_key(group, Phase::Production, p.version, p.audit_seq);
                    let e = self.load(&key)?.unwrap_or_else(|| {
                        Evidence::new(group, Phase::Production, p.version, p.audit_seq)
                    });
                    if shadow.is_none() {
                        phase = if e.production.distance_m >= self.config.watch_distance_m {
                            "watch_passed".into()
                        } else {
                            "watch".into()
                        };
                    }
                    Some(EvidenceSummary {
                        version: p.version,
                        since_seq: p.audit_seq,
                        reports: e.reports,
                        distance_m: e.production.distance_m,
                        required_distance_m: self.config.watch_distance_m,
                        candidate_mse: None,
                        production_mse: e.production.mse(),
                        verdict: None,
                        baseline: Some(self.baseline(group, p.version, &entry)?),
                    })
                }
                _ => None,
            },
            None => None,
        };
        Ok(StageState {
            group: group.into(),
            index,
            production: aliases.production.map(|a| a.version),
            candidate: aliases.candidate.map(|a| a.version),
            audit_seq: self.registry.group_audit_seq(group)?,
            phase,
            shadow,
            watch,
        })
    }

    /// The flywheel's hand-over: `version` passed the gate. With `auto_start` it becomes the
    /// first stage's candidate (unless a rollout of it or of a newer version began already).
    pub fn on_validated(&self, version: VersionId) -> Result<Option<String>, RolloutError> {
        if !self.config.auto_start {
            tracing::info!(%version, "rollout: {version} validated; rollout.auto_start is off, start it with `rr-fleet rollout {version} --canary <group>`");
            return Ok(None);
        }
        let _guard = lock(&self.decide);
        self.auto_start()
    }

    /// Starts the newest validated version that no alias ever pointed at, if it is newer than
    /// every version that was ever aliased (so an old version is never started again).
    fn auto_start(&self) -> Result<Option<String>, RolloutError> {
        let newest = self
            .registry
            .list()?
            .into_iter()
            .filter(|r| r.status == Status::Validated)
            .map(|r| r.id)
            .max();
        let Some(v) = newest else { return Ok(None) };
        let aliased = self
            .registry
            .audit(0)?
            .into_iter()
            .filter(|e| e.action == AuditAction::AliasMoved)
            .filter_map(|e| e.to)
            .max();
        if aliased.is_some_and(|a| a >= v) {
            return Ok(None);
        }
        let first = &self.config.stages[0];
        let reason = format!(
            "rollout of {v} started at {first}: validated by the gate (rollout.auto_start)"
        );
        self.registry
            .set_alias(first, CANDIDATE_ALIAS, v, ROLLOUT_ACTOR, &reason, false)?;
        tracing::info!(version = %v, "rollout: {reason}");
        Ok(Some(format!("{first}/candidate = {v}: {reason}")))
    }

    /// One round: starts, judges, promotes, widens, stops and rolls back what the aliases, the
    /// audit log and the evidence call for. Idempotent: a second call with nothing new does
    /// nothing.
    pub fn step(&self) -> Result<StepActions, RolloutError> {
        let _guard = lock(&self.decide);
        let mut actions = StepActions::default();
        if self.config.auto_start
            && let Some(m) = self.auto_start()?
        {
            actions.moves.push(m);
        }
        let audit = self.registry.audit(0)?;
        let stages = self.config.stages.clone();
        for (i, group) in stages.iter().enumerate() {
            self.step_stage(i, group, &audit, &mut actions)?;
        }
        Ok(actions)
    }

    fn step_stage(
        &self,
        i: usize,
        group: &str,
        audit: &[AuditEntry],
        actions: &mut StepActions,
    ) -> Result<(), RolloutError> {
        let aliases = self.group_aliases(group)?;
        // A candidate rolled back anywhere since it became candidate: its rollout stopped.
        if let Some(c) = &aliases.candidate {
            if let Some(rb) = audit.iter().find(|e| {
                e.seq > c.audit_seq
                    && is_rollback(e)
                    && e.alias.as_deref() == Some(PRODUCTION_ALIAS)
                    && e.from == Some(c.version)
            }) {
                let reason = format!(
                    "rollout of {} stopped: rolled back in {} (audit #{})",
                    c.version,
                    rb.group.as_deref().unwrap_or("?"),
                    rb.seq
                );
                self.remove(group, CANDIDATE_ALIAS, &reason, actions)?;
                return Ok(());
            }
            if aliases.production.as_ref().map(|p| p.version) == Some(c.version) {
                let reason = format!("{} is {group}'s production already", c.version);
                self.remove(group, CANDIDATE_ALIAS, &reason, actions)?;
                return Ok(());
            }
            let key = evidence_key(group, Phase::Shadow, c.version, c.audit_seq);
            if let Some(e) = self.load(&key)?
                && let Some(verdict) = shadow_gate(&e, &self.config)
            {
                if !verdict.passed {
                    let reason = format!(
                        "rollout of {} stopped in {group}: {}",
                        c.version, verdict.reason
                    );
                    self.remove(group, CANDIDATE_ALIAS, &reason, actions)?;
                    return Ok(());
                }
                if !self.config.auto_promote {
                    if lock(&self.awaiting_logged).insert(key.clone()) {
                        tracing::warn!(group, version = %c.version, "rollout: {group} awaits an operator's approval of {}: {} (`rr-fleet models promote {} --group {group}`)", c.version, verdict.reason, c.version);
                    }
                    return Ok(());
                }
                let reason = format!("promoted in {group}: {}", verdict.reason);
                let forced = !matches!(self.registry.get(c.version)?.status, Status::Validated);
                self.registry.set_alias(
                    group,
                    PRODUCTION_ALIAS,
                    c.version,
                    ROLLOUT_ACTOR,
                    &reason,
                    forced,
                )?;
                tracing::info!(group, version = %c.version, "rollout: {reason}");
                actions
                    .moves
                    .push(format!("{group}/production = {}: {reason}", c.version));
                self.remove(
                    group,
                    CANDIDATE_ALIAS,
                    &format!("{} promoted to production", c.version),
                    actions,
                )?;
                // The widening follows below from the promotion's audit entry.
            }
        }
        let aliases = self.group_aliases(group)?;
        let Some(p) = &aliases.production else {
            return Ok(());
        };
        let Some(entry) = audit
            .iter()
            .find(|e| e.seq == p.audit_seq)
            .cloned()
            .or(self.audit_entry(p.audit_seq)?)
        else {
            return Ok(());
        };
        if is_rollback(&entry) {
            return Ok(());
        }
        // Widen: the next stage gets the version as its candidate, unless anything moved there
        // since the promotion (the widening was done, or an operator acted).
        if let Some(next) = self.config.stages.get(i + 1) {
            let touched = self.registry.group_audit_seq(next)? > entry.seq;
            let na = self.group_aliases(next)?;
            let there = na.production.as_ref().map(|a| a.version) == Some(p.version)
                || na.candidate.as_ref().map(|a| a.version) == Some(p.version);
            if !touched && !there {
                let reason = format!(
                    "rollout of {} widened to {next}: promoted in {group} (audit #{})",
                    p.version, entry.seq
                );
                self.registry.set_alias(
                    next,
                    CANDIDATE_ALIAS,
                    p.version,
                    ROLLOUT_ACTOR,
                    &reason,
                    entry.forced,
                )?;
                tracing::info!(group = %next, version = %p.version, "rollout: {reason}");
                actions
                    .moves
                    .push(format!("{next}/candidate = {}: {reason}", p.version));
            }
        }
        // The regression watch.
        let key = evidence_key(group, Phase::Production, p.version, p.audit_seq);
        let Some(e) = self.load(&key)? else {
            return Ok(());
        };
        if e.production.distance_m < self.config.watch_distance_m {
            return Ok(());
        }
        let Some(measured) = e.production.mse() else {
            return Ok(());
        };
        let baseline = self.baseline(group, p.version, &entry)?;
        if let Some(why) = regression(
            p.version,
            measured,
            e.production.distance_m,
            &baseline,
            &self.config,
        ) {
            self.roll_back(group, &entry, ROLLOUT_ACTOR, &why, actions)?;
        }
        Ok(())
    }

    fn remove(
        &self,
        group: &str,
        alias: &str,
        reason: &str,
        actions: &mut StepActions,
    ) -> Result<(), RolloutError> {
        if let Some(v) = self
            .registry
            .remove_alias(group, alias, ROLLOUT_ACTOR, reason)?
        {
            tracing::info!(group, version = %v, "rollout: {group}/{alias} {v} removed: {reason}");
            actions
                .moves
                .push(format!("{group}/{alias} {v} removed: {reason}"));
        }
        Ok(())
    }

    /// Moves `group/production` back to where `entry` (the move that set it) took it from, or
    /// removes it when there was none; then removes the version as candidate in every stage.
    fn roll_back(
        &self,
        group: &str,
        entry: &AuditEntry,
        actor: &str,
        why: &str,
        actions: &mut StepActions,
    ) -> Result<Option<VersionId>, RolloutError> {
        let Some(bad) = entry.to else {
            return Err(RolloutError::Refused(format!(
                "audit #{} moved no version to {group}/production",
                entry.seq
            )));
        };
        let reason = format!("{ROLLBACK_PREFIX}{why}");
        match entry.from {
            Some(prev) => {
                let forced = !matches!(self.registry.get(prev)?.status, Status::Validated);
                self.registry
                    .set_alias(group, PRODUCTION_ALIAS, prev, actor, &reason, forced)?;
                actions.moves.push(format!(
                    "{group}/production = {prev} (from {bad}): {reason}"
                ));
            }
            None => {
                self.registry
                    .remove_alias(group, PRODUCTION_ALIAS, actor, &reason)?;
                actions
                    .moves
                    .push(format!("{group}/production {bad} removed: {reason}"));
            }
        }
        tracing::warn!(group, version = %bad, "rollout: {reason}");
        for g in &self.config.stages {
            if self.registry.alias(g, CANDIDATE_ALIAS)? == Some(bad) {
                self.remove(
                    g,
                    CANDIDATE_ALIAS,
                    &format!("rollout of {bad} stopped: rolled back in {group}"),
                    actions,
                )?;
            }
        }
        Ok(entry.from)
    }

    fn check_stage(&self, group: &str) -> Result<usize, RolloutError> {
        self.config.stage_index(group).ok_or_else(|| {
            RolloutError::Refused(format!(
                "`{group}` is not a rollout stage (rollout.stages: {}); give one of them",
                self.config.stages.join(", ")
            ))
        })
    }

    fn check_request(actor: &str, reason: &str) -> Result<(), RolloutError> {
        if actor.trim().is_empty() || reason.trim().is_empty() {
            return Err(RolloutError::Refused(
                "the request needs an actor and a reason (--actor, --reason)".into(),
            ));
        }
        Ok(())
    }

    fn version_record(
        &self,
        version: VersionId,
    ) -> Result<model_registry::VersionRecord, RolloutError> {
        match self.registry.get(version) {
            Ok(r) => Ok(r),
            Err(RegistryError::NoSuchVersion(v)) => Err(RolloutError::Refused(format!(
                "there is no model version {v}: `rr-fleet models list` shows them"
            ))),
            Err(e) => Err(e.into()),
        }
    }

    /// An operator starts a rollout of validated `version` at stage `group` (its candidate).
    pub fn start(
        &self,
        version: VersionId,
        group: &str,
        actor: &str,
        reason: &str,
    ) -> Result<StepActions, RolloutError> {
        Self::check_request(actor, reason)?;
        self.check_stage(group)?;
        let record = self.version_record(version)?;
        if record.status != Status::Validated {
            return Err(RolloutError::Refused(format!(
                "{version} is {}, not validated: only a validated version is rolled out (`rr-fleet models promote {version} --group {group} --force` overrides for one group)",
                record.status
            )));
        }
        let _guard = lock(&self.decide);
        if self.registry.alias(group, PRODUCTION_ALIAS)? == Some(version) {
            return Err(RolloutError::Refused(format!(
                "{version} is {group}'s production already"
            )));
        }
        let why = format!("rollout of {version} started at {group}: {reason}");
        self.registry
            .set_alias(group, CANDIDATE_ALIAS, version, actor, &why, false)?;
        Ok(StepActions {
            moves: vec![format!("{group}/candidate = {version}: {why}")],
        })
    }

    /// An operator promotes `version` to `group`'s production (approval of a stage awaiting it,
    /// or an override: `force` admits a version that is not validated). The next step widens
    /// the rollout to the next stage and watches the group for a regression.
    pub fn promote(
        &self,
        version: VersionId,
        group: &str,
        force: bool,
        actor: &str,
        reason: &str,
    ) -> Result<StepActions, RolloutError> {
        Self::check_request(actor, reason)?;
        self.check_stage(group)?;
        let record = self.version_record(version)?;
        if !record.status.has_artifact() {
            return Err(RolloutError::Refused(format!(
                "{version} is {} and has no artifact: it cannot be promoted",
                record.status
            )));
        }
        if record.status != Status::Validated && !force {
            return Err(RolloutError::Refused(format!(
                "{version} is {}, not validated: give --force to promote it anyway (recorded as forced in the audit log)",
                record.status
            )));
        }
        let _guard = lock(&self.decide);
        let mut actions = StepActions::default();
        let why = format!("promoted in {group} by {actor}: {reason}");
        let previous =
            self.registry
                .set_alias(group, PRODUCTION_ALIAS, version, actor, &why, force)?;
        actions.moves.push(format!(
            "{group}/production = {version} (from {}): {why}",
            previous.map_or_else(|| "none".into(), |p| p.to_string())
        ));
        if self.registry.alias(group, CANDIDATE_ALIAS)? == Some(version)
            && let Some(v) = self.registry.remove_alias(
                group,
                CANDIDATE_ALIAS,
                actor,
                &format!("{version} promoted to production by {actor}"),
            )?
        {
            actions.moves.push(format!("{group}/candidate {v} removed"));
        }
        Ok(actions)
    }

    /// An operator rolls `group`'s production back to where its last move took it from.
    pub fn rollback(
        &self,
        group: &str,
        actor: &str,
        reason: &str,
    ) -> Result<StepActions, RolloutError> {
        Self::check_request(actor, reason)?;
        self.check_stage(group)?;
        let _guard = lock(&self.decide);
        let aliases = self.group_aliases(group)?;
        let Some(p) = aliases.production else {
            return Err(RolloutError::Refused(format!(
                "{group} has no production model; nothing to roll back"
            )));
        };
        let Some(entry) = self.audit_entry(p.audit_seq)? else {
            return Err(RolloutError::Refused(format!(
                "the audit entry #{} that set {group}/production is missing: `rr-registry verify`",
                p.audit_seq
            )));
        };
        let mut actions = StepActions::default();
        self.roll_back(
            group,
            &entry,
            actor,
            &format!("{} by {actor}: {reason}", p.version),
            &mut actions,
        )?;
        Ok(actions)
    }

    /// The group's current signed assignment.
    pub fn assignment(
        &self,
        group: &str,
    ) -> Result<(ModelAssignment, SignedDocument), RolloutError> {
        Ok(self.registry.signed_assignment(group)?)
    }

    /// What the operator status shows of each vehicle heard from (`online`: the vehicles whose
    /// liveliness token is present).
    pub fn vehicles(&self, online: &BTreeSet<String>) -> Vec<VehicleView> {
        let seen = lock(&self.seen);
        let now = now_ms();
        let mut names: BTreeSet<String> = seen.keys().cloned().collect();
        names.extend(online.iter().cloned());
        names
            .into_iter()
            .map(|v| {
                let s = seen.get(&v);
                let status = s.and_then(|s| s.status.as_ref());
                let non_empty = |x: &str| (!x.is_empty()).then(|| x.to_string());
                let report = s
                    .and_then(|s| s.report.as_ref().map(|(r, _)| r.clone()))
                    .or_else(|| status.and_then(|(st, _)| st.last_shadow_report.clone()));
                VehicleView {
                    online: online.contains(&v),
                    group: status.and_then(|(st, _)| non_empty(&st.group)),
                    production_model: status.and_then(|(st, _)| non_empty(&st.production_model)),
                    candidate_model: status.and_then(|(st, _)| non_empty(&st.candidate_model)),
                    spool_segments_pending: status.map(|(st, _)| st.spool_segments_pending),
                    spool_bytes_pending: status.map(|(st, _)| st.spool_bytes_pending),
                    distance_m: status.map(|(st, _)| st.distance_m),
                    status_age_s: status.map(|(_, t)| now.saturating_sub(*t) as f64 / 1000.0),
                    last_shadow_report: report.as_ref().map(ReportSummary::of),
                    warnings: status
                        .map(|(st, _)| st.warnings.clone())
                        .unwrap_or_default(),
                    vehicle: v,
                }
            })
            .collect()
    }
}

// ---------------------------------------------------------------------------------------------
// On Zenoh.

/// The controller's Zenoh side: the subscriptions, the assignment queryable and the publishing
/// loop. Runs until `stop` turns true.
pub async fn run(
    session: zenoh::Session,
    controller: Arc<RolloutController>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) -> Result<(), RolloutError> {
    use prost::Message;
    let zerr = |what: &str| {
        let what = what.to_string();
        move |e: zenoh::Error| RolloutError::Refused(format!("zenoh: {what}: {e}"))
    };
    let status_key = format!("{}/*/status", edge::keys::ROOT);
    let c = controller.clone();
    let _status = session
        .declare_subscriber(&status_key)
        .callback(move |sample| {
            let key = sample.key_expr().as_str();
            let Some(vehicle) = edge::keys::vehicle_of_key(key) else {
                return;
            };
            match VehicleStatus::decode(sample.payload().to_bytes().as_ref()) {
                Ok(s) => c.observe_status(vehicle, s),
                Err(e) => tracing::debug!("rollout: a status on {key} is no VehicleStatus: {e}"),
            }
        })
        .await
        .map_err(zerr("subscribe to the vehicles' status"))?;
    let (tx, mut rx) = tokio::sync::mpsc::channel::<(String, ShadowReport)>(1024);
    let _reports = session
        .declare_subscriber(edge::keys::all_shadow_reports())
        .callback(move |sample| {
            let key = sample.key_expr().as_str();
            let Some(vehicle) = edge::keys::vehicle_of_key(key) else {
                return;
            };
            match ShadowReport::decode(sample.payload().to_bytes().as_ref()) {
                Ok(r) => {
                    if tx.try_send((vehicle.to_string(), r)).is_err() {
                        tracing::warn!("rollout: shadow reports arrive faster than they are recorded; one from {vehicle} dropped");
                    }
                }
                Err(e) => tracing::warn!("rollout: a report on {key} is no ShadowReport: {e}"),
            }
        })
        .await
        .map_err(zerr("subscribe to the shadow reports"))?;
    let c = controller.clone();
    let handle = tokio::runtime::Handle::current();
    let _assignments = session
        .declare_queryable(format!("{}/*", edge::keys::ASSIGNMENTS_ROOT))
        .callback(move |query| {
            let c = c.clone();
            handle.spawn(async move {
                let key = query.key_expr().as_str().to_string();
                let group = key
                    .strip_prefix(edge::keys::ASSIGNMENTS_ROOT)
                    .and_then(|r| r.strip_prefix('/'))
                    .unwrap_or("")
                    .to_string();
                let groups: Vec<String> = if group.contains('*') {
                    c.config().stages.clone()
                } else {
                    vec![group]
                };
                for g in groups {
                    let c = c.clone();
                    let g2 = g.clone();
                    let doc = tokio::task::spawn_blocking(move || c.assignment(&g2)).await;
                    let sent = match doc {
                        Ok(Ok((_, doc))) => match serde_json::to_vec(&doc) {
                            Ok(bytes) => query.reply(edge::keys::assignment_key(&g), bytes).await,
                            Err(e) => query.reply_err(e.to_string()).await,
                        },
                        Ok(Err(e)) => query.reply_err(format!("assignment of `{g}`: {e}")).await,
                        Err(e) => query.reply_err(e.to_string()).await,
                    };
                    if let Err(e) = sent {
                        tracing::warn!("rollout: cannot answer {key}: {e}");
                    }
                }
            });
        })
        .await
        .map_err(zerr("declare the assignment queryable"))?;
    tracing::info!(
        stages = ?controller.config().stages,
        "rollout: publishing assignments under {}/",
        edge::keys::ASSIGNMENTS_ROOT
    );
    let period = Duration::from_secs_f64(controller.config().assignment_period_s);
    let tick = period.min(Duration::from_millis(500));
    let mut last: BTreeMap<
        String,
        (
            Option<VersionId>,
            Option<VersionId>,
            u64,
            std::time::Instant,
        ),
    > = BTreeMap::new();
    let mut last_error = String::new();
    loop {
        // Record the reports that came, then decide, then publish.
        while let Ok((vehicle, report)) = rx.try_recv() {
            let c = controller.clone();
            let v = vehicle.clone();
            match tokio::task::spawn_blocking(move || c.take_report(&v, &report)).await {
                Ok(Ok(outcome)) => tracing::debug!(%vehicle, ?outcome, "rollout: shadow report"),
                Ok(Err(e)) => tracing::error!(%vehicle, "rollout: recording a shadow report: {e}"),
                Err(e) => tracing::error!("rollout: {e}"),
            }
        }
        let c = controller.clone();
        match tokio::task::spawn_blocking(move || c.step()).await {
            Ok(Ok(_)) => last_error.clear(),
            Ok(Err(e)) => {
                let msg = e.to_string();
                if msg != last_error {
                    tracing::error!("rollout: {msg}; trying again");
                    last_error = msg;
                }
            }
            Err(e) => tracing::error!("rollout: {e}"),
        }
        for group in controller.config().stages.clone() {
            let c = controller.clone();
            let g = group.clone();
            let Ok(Ok((a, doc))) = tokio::task::spawn_blocking(move || c.assignment(&g)).await
            else {
                continue;
            };
            let state = (a.production, a.candidate, a.audit_seq);
            let due = match last.get(&group) {
                Some((p, c, s, at)) => (*p, *c, *s) != state || at.elapsed() >= period,
                None => true,
            };
            if !due {
                continue;
            }
            let Ok(bytes) = serde_json::to_vec(&doc) else {
                continue;
            };
            match session
                .put(edge::keys::assignment_key(&group), bytes)
                .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                .await
            {
                Ok(()) => {
                    if last
                        .get(&group)
                        .is_none_or(|(p, c, s, _)| (*p, *c, *s) != state)
                    {
                        tracing::info!(%group, production = ?a.production, candidate = ?a.candidate, audit_seq = a.audit_seq, "rollout: assignment of {group} published");
                    }
                    last.insert(
                        group,
                        (state.0, state.1, state.2, std::time::Instant::now()),
                    );
                }
                Err(e) => tracing::warn!(%group, "rollout: cannot publish the assignment: {e}"),
            }
        }
        tokio::select! {
            _ = tokio::time::sleep(tick) => {}
            _ = stop.changed() => {}
        }
        if *stop.borrow() {
            return Ok(());
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use rr_proto::roadrunner::v1::HazardBandAgreement;
    use sha2::{Digest, Sha256};

    use super::*;

    #[test]
    fn a_report_without_a_measured_mse_still_makes_a_status_an_operator_can_read() {
        let report = ShadowReport {
            vehicle_id: "car-a".into(),
            distance_m: 4.0,
            production: Some(ModelAgreement {
                model_version: "v1".into(),
                traversability_mse: f64::NAN,
                ..ModelAgreement::default()
            }),
            candidate: Some(ModelAgreement {
                model_version: "v2".into(),
                traversability_mse: 0.25,
                ..ModelAgreement::default()
            }),
            ..ShadowReport::default()
        };
        let summary = ReportSummary::of(&report);
        assert_eq!(summary.production, None);
        assert_eq!(summary.candidate, Some(("v2".to_string(), 0.25)));
        let json = serde_json::to_string(&summary).unwrap();
        let back: ReportSummary = serde_json::from_str(&json).unwrap();
        assert_eq!(back, summary);
    }

    /// A registered (and, when `validated`, validated) version with tiny fake weights: the
    /// registry checks only the hashes and the manifest's format here.
    fn version(reg: &Registry, root: &std::path::Path, n: u8, validated: bool) -> VersionId {
        let dir = root.join(format!("a{n}"));
        std::fs::create_dir_all(&dir).unwrap();
        let weights = vec![n; 64];
        std::fs::write(dir.join("weights.safetensors"), &weights).unwrap();
        let sha = model_registry::signing::hex(&Sha256::digest(&weights));
        let manifest = serde_json::json!({"format": "rr-model/1", "weights_sha256": sha});
        std::fs::write(dir.join("manifest.json"), manifest.to_string()).unwrap();
        let v = reg
            .begin(model_registry::Lineage {
                dataset_snapshot: "s".into(),
                parent: None,
                training_config: serde_json::Value::Null,
                code_version: "test".into(),
            })
            .unwrap();
        reg.register(v, &dir).unwrap();
        if validated {
            reg.attach_gate_report(v, serde_json::json!({}), true, "ok")
                .unwrap();
        }
        v
    }

    struct Rig {
        _tmp: tempfile::TempDir,
        db: sled::Db,
        registry: Arc<Registry>,
        root: std::path::PathBuf,
    }

    fn rig() -> Rig {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().to_path_buf();
        let registry = Arc::new(Registry::open_with_key_file(&root.join("reg")).unwrap());
        let db = sled::open(root.join("db")).unwrap();
        Rig {
            _tmp: tmp,
            db,
            registry,
            root,
        }
    }

    fn config() -> RolloutConfig {
        RolloutConfig {
            min_distance_m: 100.0,
            watch_distance_m: 100.0,
            ..RolloutConfig::default()
        }
    }

    fn agreement(v: VersionId, mse: f64, f1: f64) -> ModelAgreement {
        ModelAgreement {
            model_version: v.to_string(),
            traversability_mse: mse,
            elevation_mae_m: 0.1,
            reliable_cells: 500,
            hazard_bands: vec![HazardBandAgreement {
                min_distance_m: 0.0,
                max_distance_m: 10.0,
                precision: f1,
                recall: f1,
                f1,
                cells: 50,
            }],
            latency_ms_mean: 20.0,
        }
    }

    fn report(
        vehicle: &str,
        end_s: u64,
        d: f64,
        cand: Option<ModelAgreement>,
        prod: Option<ModelAgreement>,
    ) -> ShadowReport {
        ShadowReport {
            vehicle_id: vehicle.into(),
            window_start: Some(rr_proto::timestamp_from_nanos((end_s - 1) * 1_000_000_000)),
            window_end: Some(rr_proto::timestamp_from_nanos(end_s * 1_000_000_000)),
            distance_m: d,
            candidate: cand,
            production: prod,
            ..ShadowReport::default()
        }
    }

    fn status(group: &str) -> VehicleStatus {
        VehicleStatus {
            group: group.into(),
            ..VehicleStatus::default()
        }
    }

    #[test]
    fn the_gate_compares_with_production_or_the_absolute_limit() {
        let c = config();
        let mut e = Evidence::new("canary", Phase::Shadow, VersionId(2), 7);
        e.production_version = Some(VersionId(1));
        e.candidate
            .add(&agreement(VersionId(2), 0.0210, 0.80), 60.0);
        e.production
            .add(&agreement(VersionId(1), 0.0200, 0.81), 60.0);
        // 60 m < 100 m: no verdict yet.
        assert_eq!(shadow_gate(&e, &c), None);
        e.candidate
            .add(&agreement(VersionId(2), 0.0210, 0.80), 40.0);
        e.production
            .add(&agreement(VersionId(1), 0.0200, 0.81), 40.0);
        // 0.021 <= 0.020 x 1.05 = 0.021 and F1 0.80 >= 0.81 - 0.02: passes.
        let v = shadow_gate(&e, &c).unwrap();
        assert!(v.passed, "{}", v.reason);
        assert!(
            v.reason.contains("0.02100") && v.reason.contains("0.02000"),
            "{}",
            v.reason
        );
        // F1 0.78 < 0.81 - 0.02 fails even with the MSE inside.
        let mut f = Evidence::new("canary", Phase::Shadow, VersionId(2), 7);
        f.candidate
            .add(&agreement(VersionId(2), 0.0190, 0.78), 100.0);
        f.production
            .add(&agreement(VersionId(1), 0.0200, 0.81), 100.0);
        let v = shadow_gate(&f, &c).unwrap();
        assert!(
            !v.passed && v.reason.contains("hazard F1 0-10 m 0.780"),
            "{}",
            v.reason
        );
        // MSE 0.0211 > 0.021 fails.
        let mut g = Evidence::new("canary", Phase::Shadow, VersionId(2), 7);
        g.candidate
            .add(&agreement(VersionId(2), 0.0211, 0.9), 100.0);
        g.production
            .add(&agreement(VersionId(1), 0.0200, 0.8), 100.0);
        assert!(!shadow_gate(&g, &c).unwrap().passed);
        // No production measured: the absolute limit (0.05).
        let mut h = Evidence::new("canary", Phase::Shadow, VersionId(2), 7);
        h.candidate.add(&agreement(VersionId(2), 0.049, 0.5), 100.0);
        assert!(shadow_gate(&h, &c).unwrap().passed);
        h.candidate
            .add(&agreement(VersionId(2), 0.0611, 0.5), 100.0);
        // (0.049 + 0.0611) / 2 = 0.05505 > 0.05.
        let v = shadow_gate(&h, &c).unwrap();
        assert!(!v.passed && v.reason.contains("0.05505"), "{}", v.reason);
    }

    #[test]
    fn the_regression_watch_is_relative_to_its_baseline() {
        let c = config();
        let b = Baseline {
            mse: 0.02,
            source: "x".into(),
            absolute: false,
        };
        // Limit 0.02 x 1.2 = 0.024.
        assert_eq!(regression(VersionId(2), 0.0239, 100.0, &b, &c), None);
        let why = regression(VersionId(2), 0.030, 120.0, &b, &c).unwrap();
        assert!(
            why.contains("0.03000") && why.contains("+50%") && why.contains("0.02400"),
            "{why}"
        );
        let abs = Baseline {
            mse: 0.05,
            source: "limit".into(),
            absolute: true,
        };
        assert_eq!(regression(VersionId(2), 0.05, 100.0, &abs, &c), None);
        assert!(regression(VersionId(2), 0.0501, 100.0, &abs, &c).is_some());
    }

    #[test]
    fn evidence_is_distance_weighted_and_foreign_or_stale_reports_are_ignored() {
        let r = rig();
        let v1 = version(&r.registry, &r.root, 1, true);
        let v2 = version(&r.registry, &r.root, 2, true);
        let c = RolloutController::open(r.registry.clone(), &r.db, config()).unwrap();
        r.registry
            .set_alias("canary", "production", v1, "t", "t", false)
            .unwrap();
        c.start(v2, "canary", "alice", "try it").unwrap();
        let cand_seq = r.registry.group_audit_seq("canary").unwrap();
        c.observe_status("a", status("canary"));
        c.observe_status("b", status("default"));

        // 30 m at 0.01 and 10 m at 0.05: weighted 0.02 (the plain mean would be 0.03).
        let o = c
            .take_report(
                "a",
                &report(
                    "a",
                    1,
                    30.0,
                    Some(agreement(v2, 0.01, 0.9)),
                    Some(agreement(v1, 0.02, 0.9)),
                ),
            )
            .unwrap();
        assert!(o.shadow.is_ok() && o.production.is_ok(), "{o:?}");
        c.take_report(
            "a",
            &report(
                "a",
                2,
                10.0,
                Some(agreement(v2, 0.05, 0.5)),
                Some(agreement(v1, 0.02, 0.9)),
            ),
        )
        .unwrap();
        // Ignored: a vehicle of another group, a stale candidate, a replayed window, another
        // vehicle's id, a vehicle never heard from, a bad distance, an unmeasured candidate.
        let foreign = c
            .take_report(
                "b",
                &report("b", 3, 500.0, Some(agreement(v2, 0.9, 0.0)), None),
            )
            .unwrap();
        assert!(
            foreign.shadow.unwrap_err().contains("no candidate"),
            "default has none"
        );
        let stale = c
            .take_report(
                "a",
                &report("a", 4, 500.0, Some(agreement(v1, 0.9, 0.0)), None),
            )
            .unwrap();
        assert!(stale.shadow.unwrap_err().contains("stale candidate v1"));
        let replay = c
            .take_report(
                "a",
                &report("a", 2, 500.0, Some(agreement(v2, 0.9, 0.0)), None),
            )
            .unwrap();
        assert!(replay.shadow.unwrap_err().contains("not after"));
        let spoof = c
            .take_report(
                "a",
                &report("b", 9, 50.0, Some(agreement(v2, 0.9, 0.0)), None),
            )
            .unwrap();
        assert!(spoof.shadow.is_err());
        assert!(
            c.take_report(
                "z",
                &report("z", 9, 50.0, Some(agreement(v2, 0.9, 0.0)), None)
            )
            .unwrap()
            .shadow
            .is_err()
        );
        for d in [f64::NAN, -1.0, 0.0, 5000.0] {
            assert!(
                c.take_report(
                    "a",
                    &report("a", 20, d, Some(agreement(v2, 0.9, 0.0)), None)
                )
                .unwrap()
                .shadow
                .is_err()
            );
        }
        let mut unmeasured = agreement(v2, 0.9, 0.0);
        unmeasured.reliable_cells = 0;
        assert!(
            c.take_report("a", &report("a", 21, 50.0, Some(unmeasured), None))
                .unwrap()
                .shadow
                .is_err()
        );

        let e = c.evidence_of("canary", Phase::Shadow, v2).unwrap();
        assert_eq!(e.len(), 1);
        let e = &e[0];
        assert_eq!((e.since_seq, e.reports), (cand_seq, 2));
        assert!((e.candidate.distance_m - 40.0).abs() < 1e-9);
        assert!((e.candidate.mse().unwrap() - 0.02).abs() < 1e-12);
        assert!((e.production.mse().unwrap() - 0.02).abs() < 1e-12);
        let f1 = e.candidate.bands.values().next().unwrap().f1().unwrap();
        assert!((f1 - 0.8).abs() < 1e-12, "{f1}");
        assert_eq!(e.production_version, Some(v1));
        // The watch record of canary's production took the same two reports.
        let w = c.evidence_of("canary", Phase::Production, v1).unwrap();
        assert_eq!(w[0].reports, 2);
        assert!((w[0].production.distance_m - 40.0).abs() < 1e-9);
    }

    #[test]
    fn stage_state_follows_aliases_audit_and_evidence_and_survives_a_reopen() {
        let r = rig();
        let v1 = version(&r.registry, &r.root, 1, true);
        let cfg = config();
        let c = RolloutController::open(r.registry.clone(), &r.db, cfg.clone()).unwrap();
        // auto_start: the newest validated version, never aliased, starts at canary.
        let a = c.step().unwrap();
        assert_eq!(a.moves.len(), 1, "{a:?}");
        assert_eq!(r.registry.alias("canary", "candidate").unwrap(), Some(v1));
        assert!(c.step().unwrap().moves.is_empty(), "nothing twice");
        let s = c.stages().unwrap();
        assert_eq!(
            (s[0].phase.as_str(), s[1].phase.as_str()),
            ("shadow", "idle")
        );
        c.observe_status("a", status("canary"));
        c.take_report(
            "a",
            &report("a", 1, 60.0, Some(agreement(v1, 0.01, 0.9)), None),
        )
        .unwrap();
        drop(c);
        // Reopened: the evidence is kept; 60 m + 50 m passes the 100 m.
        let c = RolloutController::open(r.registry.clone(), &r.db, cfg).unwrap();
        c.observe_status("a", status("canary"));
        assert_eq!(
            c.stages().unwrap()[0].shadow.as_ref().unwrap().distance_m,
            60.0
        );
        c.take_report(
            "a",
            &report("a", 2, 50.0, Some(agreement(v1, 0.01, 0.9)), None),
        )
        .unwrap();
        let a = c.step().unwrap();
        assert_eq!(
            a.moves.len(),
            3,
            "promote, remove the candidate, widen: {a:?}"
        );
        assert_eq!(r.registry.alias("canary", "production").unwrap(), Some(v1));
        assert_eq!(r.registry.alias("canary", "candidate").unwrap(), None);
        assert_eq!(r.registry.alias("default", "candidate").unwrap(), Some(v1));
        let s = c.stages().unwrap();
        assert_eq!(
            (s[0].phase.as_str(), s[1].phase.as_str()),
            ("watch", "shadow")
        );
        let log = r.registry.audit(0).unwrap();
        let promote = log
            .iter()
            .find(|e| e.alias.as_deref() == Some("production"))
            .unwrap();
        assert_eq!(promote.actor, ROLLOUT_ACTOR);
        assert!(
            promote.reason.contains("0.01000") && promote.reason.contains("110 m"),
            "{}",
            promote.reason
        );
        assert!(c.step().unwrap().moves.is_empty());
        // A failing second stage stops the rollout there.
        c.observe_status("b", status("default"));
        c.take_report(
            "b",
            &report("b", 1, 120.0, Some(agreement(v1, 0.2, 0.9)), None),
        )
        .unwrap();
        let a = c.step().unwrap();
        assert_eq!(a.moves.len(), 1, "{a:?}");
        assert_eq!(r.registry.alias("default", "candidate").unwrap(), None);
        let stop = r.registry.audit(0).unwrap().pop().unwrap();
        assert_eq!(stop.action, AuditAction::AliasRemoved);
        assert!(
            stop.reason.contains("stopped in default") && stop.reason.contains("0.20000"),
            "{}",
            stop.reason
        );
        assert!(
            c.step().unwrap().moves.is_empty(),
            "the stopped rollout is not widened again"
        );
    }

    #[test]
    fn without_auto_promote_a_passing_stage_awaits_approval() {
        let r = rig();
        let v1 = version(&r.registry, &r.root, 1, true);
        let v2 = version(&r.registry, &r.root, 2, false);
        let cfg = RolloutConfig {
            auto_promote: false,
            auto_start: false,
            ..config()
        };
        let c = RolloutController::open(r.registry.clone(), &r.db, cfg).unwrap();
        assert!(c.step().unwrap().moves.is_empty(), "auto_start is off");
        c.start(v1, "canary", "alice", "go").unwrap();
        c.observe_status("a", status("canary"));
        c.take_report(
            "a",
            &report("a", 1, 150.0, Some(agreement(v1, 0.01, 0.9)), None),
        )
        .unwrap();
        assert!(c.step().unwrap().moves.is_empty());
        assert_eq!(c.stages().unwrap()[0].phase, "awaiting_approval");
        // Refusals say what to do.
        let e = c
            .start(v2, "canary", "alice", "go")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not validated"), "{e}");
        let e = c
            .promote(v2, "canary", false, "alice", "go")
            .unwrap_err()
            .to_string();
        assert!(e.contains("--force"), "{e}");
        let e = c
            .promote(v1, "nowhere", false, "alice", "go")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a rollout stage"), "{e}");
        let e = c
            .promote(VersionId(9), "canary", false, "alice", "go")
            .unwrap_err()
            .to_string();
        assert!(e.contains("no model version v9"), "{e}");
        let e = c.rollback("canary", "alice", "go").unwrap_err().to_string();
        assert!(e.contains("no production"), "{e}");
        assert!(c.promote(v1, "canary", false, "", "go").is_err());
        c.promote(v1, "canary", false, "alice", "looks good")
            .unwrap();
        assert_eq!(r.registry.alias("canary", "candidate").unwrap(), None);
        c.step().unwrap();
        assert_eq!(r.registry.alias("default", "candidate").unwrap(), Some(v1));
        // The operator's rollback of canary: back to nothing, v1's rollout stops in default.
        c.rollback("canary", "bob", "customer complaint").unwrap();
        assert_eq!(r.registry.alias("canary", "production").unwrap(), None);
        assert_eq!(r.registry.alias("default", "candidate").unwrap(), None);
        let log = r.registry.audit(0).unwrap();
        let rb = log
            .iter()
            .rev()
            .find(|e| e.alias.as_deref() == Some("production"))
            .unwrap();
        assert_eq!((rb.actor.as_str(), rb.from, rb.to), ("bob", Some(v1), None));
        assert!(rb.reason.starts_with(ROLLBACK_PREFIX) && rb.reason.contains("customer complaint"));
        assert!(c.step().unwrap().moves.is_empty());
    }
}
