//! The operator queries a running hub answers over Zenoh (`rr-fleet`, `rr-hub train|jobs`): a
//! JSON request in the query's payload, a JSON reply, or an error reply whose message says what
//! to do. Keys are `hub/ops/<noun>[/<verb>]`:
//!
//! | key | request | reply |
//! |---|---|---|
//! | `hub/ops/status` | none | [`StatusReply`] |
//! | `hub/ops/models` | none | `[`[`ModelRow`]`]` |
//! | `hub/ops/models/show` | [`ShowRequest`] | [`ModelShow`] |
//! | `hub/ops/models/promote` | [`PromoteRequest`] | [`MoveReply`] |
//! | `hub/ops/models/rollback` | [`RollbackRequest`] | [`MoveReply`] |
//! | `hub/ops/rollout` | [`RolloutRequest`] | [`MoveReply`] |
//! | `hub/ops/datasets` | none | `[`[`crate::catalogue::SnapshotRecord`]`]` |
//! | `hub/ops/jobs` | none | `[`[`crate::scheduler::JobRecord`]`]` |
//! | `hub/ops/jobs/logs` | [`JobLogsRequest`] | [`JobLogsReply`] |
//! | `hub/ops/train` | [`crate::flywheel::TrainRequest`] | [`crate::flywheel::TrainReply`] |
//!
//! Every request that moves an alias names its actor and reason, which land in the registry's
//! audit log.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use model_registry::{AliasEntry, Registry, VersionId, VersionManifest, VersionRecord};
use serde::{Deserialize, Serialize};
use zenoh::Session;
use zenoh::query::Queryable;

use crate::catalogue::Catalogue;
use crate::flywheel::{Flywheel, JOBS_KEY, TRAIN_KEY, TrainRequest};
use crate::rollout::{Evidence, Phase, RolloutController, StageState, VehicleView};

/// The fleet's status.
pub const STATUS_KEY: &str = "hub/ops/status";
/// The model versions.
pub const MODELS_KEY: &str = "hub/ops/models";
/// One model version in full.
pub const MODELS_SHOW_KEY: &str = "hub/ops/models/show";
/// An operator's promotion.
pub const MODELS_PROMOTE_KEY: &str = "hub/ops/models/promote";
/// An operator's rollback.
pub const MODELS_ROLLBACK_KEY: &str = "hub/ops/models/rollback";
/// An operator's start of a rollout.
pub const ROLLOUT_KEY: &str = "hub/ops/rollout";
/// The dataset snapshots.
pub const DATASETS_KEY: &str = "hub/ops/datasets";
/// One training job's log.
pub const JOB_LOGS_KEY: &str = "hub/ops/jobs/logs";

/// Bytes of a job log returned by default (its end).
pub const DEFAULT_LOG_TAIL_BYTES: u64 = 64 * 1024;

/// `hub/ops/status`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusReply {
    /// Every vehicle online or heard from since the hub started.
    pub vehicles: Vec<VehicleView>,
    /// Every rollout stage.
    pub stages: Vec<StageState>,
    /// The key the hub signs with (what the edges trust).
    pub key_id: String,
}

/// One row of `hub/ops/models`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelRow {
    /// The version (`v3`).
    pub version: String,
    /// Its status name.
    pub status: String,
    /// Why it failed or was rejected.
    pub reason: Option<String>,
    /// The snapshot it was trained on.
    pub dataset_snapshot: String,
    /// Its lineage parent.
    pub parent: Option<String>,
    /// Its weights' sha256.
    pub weights_sha256: Option<String>,
    /// The aliases pointing at it (`canary/production`).
    pub aliases: Vec<String>,
    /// When it was begun, ms since the Unix epoch.
    pub created_unix_ms: u64,
}

/// `hub/ops/models/show`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShowRequest {
    /// The version (`v3` or `3`).
    pub version: String,
}

/// One version in full.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelShow {
    /// The record as stored (signed manifest and gate report included).
    pub record: VersionRecord,
    /// The manifest's contents (files, metrics, lineage).
    pub manifest: Option<VersionManifest>,
    /// The gate report's contents.
    pub gate_report: Option<serde_json::Value>,
    /// The aliases pointing at it.
    pub aliases: Vec<AliasEntry>,
    /// Its rollout evidence, per stage and phase.
    pub evidence: Vec<Evidence>,
}

/// `hub/ops/models/promote`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PromoteRequest {
    /// The version.
    pub version: String,
    /// The stage group.
    pub group: String,
    /// Admit a version that is not validated.
    #[serde(default)]
    pub force: bool,
    /// Who.
    pub actor: String,
    /// Why.
    pub reason: String,
}

/// `hub/ops/models/rollback`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RollbackRequest {
    /// The stage group.
    pub group: String,
    /// Who.
    pub actor: String,
    /// Why.
    pub reason: String,
}

/// `hub/ops/rollout`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutRequest {
    /// The validated version.
    pub version: String,
    /// The stage it starts at.
    pub group: String,
    /// Who.
    pub actor: String,
    /// Why.
    pub reason: String,
}

/// What an alias-moving request did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MoveReply {
    /// One line per alias move.
    pub moves: Vec<String>,
    /// The stages afterwards.
    pub stages: Vec<StageState>,
}

/// `hub/ops/jobs/logs`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobLogsRequest {
    /// The job (`job-000001`).
    pub job: String,
    /// Bytes from the end (default [`DEFAULT_LOG_TAIL_BYTES`]).
    #[serde(default)]
    pub tail_bytes: Option<u64>,
}

/// A job's log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobLogsReply {
    /// The job.
    pub job: String,
    /// The log's path on the hub.
    pub path: PathBuf,
    /// Its length, bytes.
    pub bytes: u64,
    /// Its last `tail_bytes` (lossy UTF-8).
    pub text: String,
}

/// What the operator queries answer from.
pub struct Ops {
    /// The registry.
    pub registry: Arc<Registry>,
    /// The catalogue.
    pub catalogue: Arc<Catalogue>,
    /// The rollout controller.
    pub rollout: Arc<RolloutController>,
    /// The flywheel (`None` under `--no-flywheel`: no jobs, no training).
    pub flywheel: Option<Arc<Flywheel>>,
    /// The hub's data directory (job logs).
    pub data_dir: PathBuf,
}

/// Errors of the operator side.
#[derive(Debug, thiserror::Error)]
pub enum OpsError {
    /// Zenoh refused.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// No hub answered.
    #[error(
        "no hub answered {key} within {timeout_s} s; is `rr-hub serve` running and reachable (--connect, --zenoh-config)?"
    )]
    NoAnswer {
        /// The key asked.
        key: String,
        /// The timeout, s.
        timeout_s: u64,
    },
    /// The hub refused the request.
    #[error("the hub refused: {0}")]
    Refused(String),
}

fn parse_version(v: &str) -> Result<VersionId, String> {
    v.parse::<VersionId>()
        .map_err(|e| format!("`{v}` is no model version ({e}); versions look like v3"))
}

fn json<T: Serialize>(v: &T) -> Result<Vec<u8>, String> {
    serde_json::to_vec(v).map_err(|e| format!("cannot encode the reply: {e}"))
}

fn request<T: serde::de::DeserializeOwned>(payload: &[u8], what: &str) -> Result<T, String> {
    serde_json::from_slice(payload).map_err(|e| format!("the request is not a {what} in JSON: {e}"))
}

impl Ops {
    fn flywheel(&self) -> Result<&Flywheel, String> {
        self.flywheel.as_deref().ok_or_else(|| {
            "this hub runs without its flywheel (rr-hub serve --no-flywheel): no training jobs"
                .to_string()
        })
    }

    /// `hub/ops/status`.
    pub fn status(&self, online: &BTreeSet<String>) -> Result<StatusReply, String> {
        Ok(StatusReply {
            vehicles: self.rollout.vehicles(online),
            stages: self.rollout.stages().map_err(|e| e.to_string())?,
            key_id: self.registry.key_id().to_string(),
        })
    }

    /// `hub/ops/models`.
    pub fn models(&self) -> Result<Vec<ModelRow>, String> {
        let aliases = self.registry.aliases().map_err(|e| e.to_string())?;
        let records = self.registry.list().map_err(|e| e.to_string())?;
        Ok(records
            .iter()
            .map(|r| {
                let reason = match &r.status {
                    model_registry::Status::Failed { reason }
                    | model_registry::Status::Rejected { reason } => Some(reason.clone()),
                    _ => None,
                };
                ModelRow {
                    version: r.id.to_string(),
                    status: r.status.name().into(),
                    reason,
                    dataset_snapshot: r.lineage.dataset_snapshot.clone(),
                    parent: r.lineage.parent.map(|p| p.to_string()),
                    weights_sha256: r
                        .manifest_contents()
                        .ok()
                        .flatten()
                        .map(|m| m.weights_sha256),
                    aliases: aliases
                        .iter()
                        .filter(|a| a.version == r.id)
                        .map(|a| format!("{}/{}", a.group, a.alias))
                        .collect(),
                    created_unix_ms: r.created_unix_ms,
                }
            })
            .collect())
    }

    /// `hub/ops/models/show`.
    pub fn show(&self, req: &ShowRequest) -> Result<ModelShow, String> {
        let v = parse_version(&req.version)?;
        let record = self.registry.get(v).map_err(|e| match e {
            model_registry::RegistryError::NoSuchVersion(_) => {
                format!("there is no model version {v}: `rr-fleet models list` shows them")
            }
            e => e.to_string(),
        })?;
        let manifest = record.manifest_contents().map_err(|e| e.to_string())?;
        let gate_report = record
            .gate_report
            .as_ref()
            .and_then(|g| serde_json::from_str(&g.manifest_json).ok());
        let aliases = self
            .registry
            .aliases()
            .map_err(|e| e.to_string())?
            .into_iter()
            .filter(|a| a.version == v)
            .collect();
        let mut evidence = Vec::new();
        for g in &self.rollout.config().stages {
            for phase in [Phase::Shadow, Phase::Production] {
                evidence.extend(
                    self.rollout
                        .evidence_of(g, phase, v)
                        .map_err(|e| e.to_string())?,
                );
            }
        }
        Ok(ModelShow {
            record,
            manifest,
            gate_report,
            aliases,
            evidence,
        })
    }

    fn moved(&self, moves: Vec<String>) -> Result<MoveReply, String> {
        // Carry the derived follow-ups (widening) out at once, so the reply shows them.
        let mut moves = moves;
        moves.extend(self.rollout.step().map_err(|e| e.to_string())?.moves);
        Ok(MoveReply {
            moves,
            stages: self.rollout.stages().map_err(|e| e.to_string())?,
        })
    }

    /// `hub/ops/models/promote`.
    pub fn promote(&self, req: &PromoteRequest) -> Result<MoveReply, String> {
        let v = parse_version(&req.version)?;
        let a = self
            .rollout
            .promote(v, &req.group, req.force, &req.actor, &req.reason)
            .map_err(|e| e.to_string())?;
        tracing::info!(actor = %req.actor, group = %req.group, version = %v, force = req.force, "operator promoted {v} in {}: {}", req.group, req.reason);
        self.moved(a.moves)
    }

    /// `hub/ops/models/rollback`.
    pub fn rollback(&self, req: &RollbackRequest) -> Result<MoveReply, String> {
        let a = self
            .rollout
            .rollback(&req.group, &req.actor, &req.reason)
            .map_err(|e| e.to_string())?;
        tracing::info!(actor = %req.actor, group = %req.group, "operator rolled back {}: {}", req.group, req.reason);
        self.moved(a.moves)
    }

    /// `hub/ops/rollout`.
    pub fn start_rollout(&self, req: &RolloutRequest) -> Result<MoveReply, String> {
        let v = parse_version(&req.version)?;
        let a = self
            .rollout
            .start(v, &req.group, &req.actor, &req.reason)
            .map_err(|e| e.to_string())?;
        tracing::info!(actor = %req.actor, group = %req.group, version = %v, "operator started the rollout of {v} at {}: {}", req.group, req.reason);
        self.moved(a.moves)
    }

    /// `hub/ops/jobs/logs`.
    pub fn job_logs(&self, req: &JobLogsRequest) -> Result<JobLogsReply, String> {
        if !edge::keys::valid_id(&req.job) {
            return Err(format!(
                "`{}` is no job id (like job-000001): `rr-fleet jobs list` shows them",
                req.job
            ));
        }
        let path = self.data_dir.join("jobs").join(&req.job).join("log.txt");
        let bytes = std::fs::read(&path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                format!(
                    "job {} has no log (no such job, or it never started): `rr-fleet jobs list` shows the jobs",
                    req.job
                )
            } else {
                format!("cannot read {}: {e}", path.display())
            }
        })?;
        let tail = req.tail_bytes.unwrap_or(DEFAULT_LOG_TAIL_BYTES) as usize;
        let start = bytes.len().saturating_sub(tail);
        Ok(JobLogsReply {
            job: req.job.clone(),
            path,
            bytes: bytes.len() as u64,
            text: String::from_utf8_lossy(&bytes[start..]).into_owned(),
        })
    }

    /// Answers `key` with `payload` (`online`: the vehicles whose liveliness token is present,
    /// for the status).
    pub fn answer(
        &self,
        key: &str,
        payload: &[u8],
        online: &BTreeSet<String>,
    ) -> Result<Vec<u8>, String> {
        match key {
            STATUS_KEY => json(&self.status(online)?),
            MODELS_KEY => json(&self.models()?),
            MODELS_SHOW_KEY => json(&self.show(&request(payload, "ShowRequest")?)?),
            MODELS_PROMOTE_KEY => json(&self.promote(&request(payload, "PromoteRequest")?)?),
            MODELS_ROLLBACK_KEY => json(&self.rollback(&request(payload, "RollbackRequest")?)?),
            ROLLOUT_KEY => json(&self.start_rollout(&request(payload, "RolloutRequest")?)?),
            DATASETS_KEY => json(&self.catalogue.snapshots().map_err(|e| e.to_string())?),
            JOBS_KEY => json(
                &self
                    .flywheel()?
                    .scheduler()
                    .list()
                    .map_err(|e| e.to_string())?,
            ),
            JOB_LOGS_KEY => json(&self.job_logs(&request(payload, "JobLogsRequest")?)?),
            TRAIN_KEY => {
                let req: TrainRequest = request(payload, "TrainRequest")?;
                let reply = self.flywheel()?.operator_train(&req)?;
                tracing::info!(actor = %req.actor, reason = %req.reason, job = %reply.job, version = %reply.version, "operator asked to train");
                json(&reply)
            }
            other => Err(format!("no operator query {other}")),
        }
    }
}

/// Every operator key.
pub const ALL_KEYS: [&str; 10] = [
    STATUS_KEY,
    MODELS_KEY,
    MODELS_SHOW_KEY,
    MODELS_PROMOTE_KEY,
    MODELS_ROLLBACK_KEY,
    ROLLOUT_KEY,
    DATASETS_KEY,
    JOBS_KEY,
    JOB_LOGS_KEY,
    TRAIN_KEY,
];

/// The operator queryables; they answer until dropped.
pub struct OpsService {
    _queryables: Vec<Queryable<()>>,
}

/// The vehicles whose liveliness token is present (`fleet/*/alive`), asked of the network.
pub async fn online_vehicles(session: &Session) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let Ok(replies) = session
        .liveliness()
        .get(edge::keys::all_alive())
        .timeout(Duration::from_secs(2))
        .await
    else {
        return out;
    };
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result()
            && let Some(v) = edge::keys::vehicle_of_key(sample.key_expr().as_str())
        {
            out.insert(v.to_string());
        }
    }
    out
}

/// Declares every key of [`ALL_KEYS`] on `session`, answered by `ops` on blocking threads.
/// Must be called inside a Tokio runtime.
pub async fn serve(session: &Session, ops: Arc<Ops>) -> Result<OpsService, OpsError> {
    let mut queryables = Vec::new();
    let handle = tokio::runtime::Handle::current();
    for key in ALL_KEYS {
        let (ops, handle, session2) = (ops.clone(), handle.clone(), session.clone());
        let q = session
            .declare_queryable(key)
            .callback(move |query| {
                let (ops, session) = (ops.clone(), session2.clone());
                let payload = query
                    .payload()
                    .map(|p| p.to_bytes().to_vec())
                    .unwrap_or_default();
                handle.spawn(async move {
                    let online = if key == STATUS_KEY {
                        online_vehicles(&session).await
                    } else {
                        BTreeSet::new()
                    };
                    let result =
                        tokio::task::spawn_blocking(move || ops.answer(key, &payload, &online))
                            .await
                            .unwrap_or_else(|e| Err(format!("the request failed: {e}")));
                    let sent = match result {
                        Ok(bytes) => query.reply(key, bytes).await,
                        Err(msg) => query.reply_err(msg).await,
                    };
                    if let Err(e) = sent {
                        tracing::warn!("cannot answer a query on {key}: {e}");
                    }
                });
            })
            .await
            .map_err(|e| OpsError::Zenoh(format!("declare the queryable {key}: {e}")))?;
        queryables.push(q);
    }
    tracing::info!("answering operator queries under hub/ops/");
    Ok(OpsService {
        _queryables: queryables,
    })
}

/// The Zenoh configuration of an operator tool: `zenoh_config` (a full JSON5 file) when given,
/// else a client connecting to `connect`.
pub fn client_config(
    connect: &[String],
    zenoh_config: Option<&Path>,
) -> Result<zenoh::Config, OpsError> {
    let section = edge::config::ZenohSection {
        mode: edge::config::ZenohMode::Client,
        connect: connect.to_vec(),
        listen: Vec::new(),
        multicast_scouting: false,
        config_file: zenoh_config.map(Path::to_path_buf),
    };
    edge::transport::zenoh_config(&section).map_err(|e| OpsError::Zenoh(e.to_string()))
}

/// One query to a running hub: the reply's bytes, or the hub's error message.
pub async fn ask(
    session: &Session,
    key: &str,
    payload: Option<Vec<u8>>,
    timeout: Duration,
) -> Result<Vec<u8>, OpsError> {
    let mut get = session.get(key).timeout(timeout);
    if let Some(p) = payload {
        get = get.payload(p);
    }
    let replies = get
        .await
        .map_err(|e| OpsError::Zenoh(format!("query {key}: {e}")))?;
    let reply = replies.recv_async().await.map_err(|_| OpsError::NoAnswer {
        key: key.into(),
        timeout_s: timeout.as_secs(),
    })?;
    match reply.result() {
        Ok(sample) => Ok(sample.payload().to_bytes().to_vec()),
        Err(e) => Err(OpsError::Refused(
            String::from_utf8_lossy(&e.payload().to_bytes()).into_owned(),
        )),
    }
}

/// [`ask`] on a session of its own (opened with `config`, closed after), on a runtime of its
/// own: for command-line tools.
pub fn ask_blocking(
    config: zenoh::Config,
    key: &str,
    payload: Option<Vec<u8>>,
    timeout: Duration,
) -> Result<Vec<u8>, OpsError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| OpsError::Zenoh(format!("start the async runtime: {e}")))?;
    runtime.block_on(async {
        let session = zenoh::open(config)
            .await
            .map_err(|e| OpsError::Zenoh(format!("cannot reach the hub: {e}")))?;
        let out = ask(&session, key, payload, timeout).await;
        let _ = session.close().await;
        out
    })
}
