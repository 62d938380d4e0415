//! The hub's data flywheel after the ingest: labels and snapshots ([`crate::labels`]), a
//! training job per new snapshot ([`crate::scheduler`]), a model version per job in the
//! registry ([`model_registry`]), and the gate's verdict on each trained candidate
//! ([`crate::gate`]).
//!
//! One thread runs [`Flywheel::step`] about once a second. Every step is idempotent and every
//! hand-over is recorded before the next begins, so a hub killed at any point picks up where it
//! was ([`Flywheel::reconcile`] at start):
//!
//! 1. A snapshot is cut and recorded in the catalogue.
//! 2. A version is begun in the registry (`training`, lineage: snapshot, parent = the group's
//!    production version, training config, code version), then a job is queued whose spec names
//!    the version. A crash between the two leaves a `training` version without a job: reconcile
//!    queues its job. A snapshot whose job exists is never trained again.
//! 3. The job succeeds: the artifact is registered (content-addressed, signed), then gated
//!    against X-Racer and the group's production model on the snapshot's test split; the report
//!    is stored with the version and makes it `validated` or `rejected`. A validated version
//!    goes to the rollout controller ([`crate::rollout`]), which starts it at the first stage
//!    (`rollout.auto_start`; its own step also starts a validated version it missed, so a crash
//!    here loses nothing). The group compared against (`training.group`) is the last stage, the
//!    fleet-wide model, which is also every new version's lineage parent. A crash after
//!    the job finished leaves a `training` (or `registered`) version with a succeeded job:
//!    reconcile registers (or gates) it.
//! 4. The job fails for good (crash, NaN, exhausted retries): the version is `failed` with the
//!    job's error.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use model_registry::{Lineage, Registry, Status, VersionId};
use serde::{Deserialize, Serialize};

use crate::catalogue::{Catalogue, SnapshotRecord};
use crate::gate::{Gate, GateReport};
use crate::labels::Labeller;
use crate::scheduler::{JobEvent, JobId, JobRecord, JobSpec, JobStatus, Scheduler, Trigger};

/// The hub's queryable for an operator's training request (payload [`TrainRequest`] as JSON,
/// reply [`TrainReply`] as JSON, or an error reply saying why not).
pub const TRAIN_KEY: &str = "hub/ops/train";

/// An operator's request to train now.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainRequest {
    /// The snapshot (default: the newest).
    pub snapshot: Option<String>,
    /// Who asks.
    pub actor: String,
    /// Why.
    pub reason: String,
}

/// The hub's answer to a [`TrainRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReply {
    /// The queued job.
    pub job: String,
    /// The registry version it will produce.
    pub version: String,
    /// The snapshot it trains on.
    pub snapshot: String,
}

/// The hub's queryable listing the training jobs (reply: a JSON array of
/// [`crate::scheduler::JobRecord`], newest last), for operators while the hub runs.
pub const JOBS_KEY: &str = "hub/ops/jobs";

/// The actor the flywheel's registry changes are recorded under.
pub const FLYWHEEL_ACTOR: &str = "rr-hub";

/// Settings of the training jobs the flywheel queues (`[training]` in `hub.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainingConfig {
    /// Queue a job for every new snapshot (off: only when an operator asks).
    pub on_snapshot: bool,
    /// Model preset: `cpu` or `paper`.
    pub preset: String,
    /// Optimiser steps.
    pub steps: u64,
    /// Samples per step.
    pub batch_size: usize,
    /// Seed.
    pub seed: u64,
    /// Validation samples scored after training (0: none).
    pub max_val_samples: usize,
    /// Train on at most this many samples.
    pub max_train_samples: Option<usize>,
    /// Peak learning rate (default rr-train's).
    pub max_lr: Option<f64>,
    /// libtorch threads per job.
    pub threads: Option<i32>,
    /// Checkpoint interval, steps.
    pub checkpoint_every: Option<u64>,
    /// Failed attempts before a job fails for good.
    pub max_attempts: u32,
    /// Jobs running at once.
    pub max_concurrent: usize,
    /// Wait before the first retry, seconds (doubled per further failure).
    pub retry_backoff_s: f64,
    /// The fleet-wide model group (the last rollout stage): its `production` is the gate's
    /// baseline and the lineage parent of each new version.
    pub group: String,
}

impl Default for TrainingConfig {
    fn default() -> Self {
        Self {
            on_snapshot: true,
            preset: "cpu".into(),
            steps: 1000,
            batch_size: 6,
            seed: 0,
            max_val_samples: 0,
            max_train_samples: None,
            max_lr: None,
            threads: None,
            checkpoint_every: None,
            max_attempts: 3,
            max_concurrent: 1,
            retry_backoff_s: 30.0,
            group: "default".into(),
        }
    }
}

impl TrainingConfig {
    /// The job spec for `snapshot` in the dataset store `datasets`.
    pub fn spec(&self, datasets: &Path, snapshot: &str, trigger: Trigger) -> JobSpec {
        let mut spec = JobSpec::new(datasets.to_path_buf(), snapshot, trigger);
        spec.preset = self.preset.clone();
        spec.steps = self.steps;
        spec.batch_size = self.batch_size;
        spec.seed = self.seed;
        spec.max_val_samples = self.max_val_samples;
        spec.max_train_samples = self.max_train_samples;
        spec.max_lr = self.max_lr;
        spec.threads = self.threads;
        spec.checkpoint_every = self.checkpoint_every;
        spec.feature_cache = Some(datasets.join("feature-cache"));
        spec
    }
}

/// Errors of the flywheel (each names the step that failed; the step is retried next round).
/// The sources are boxed: they are large and rare.
#[derive(Debug, thiserror::Error)]
pub enum FlywheelError {
    /// Labels or snapshots failed.
    #[error("labels: {0}")]
    Labels(Box<crate::labels::LabelError>),
    /// The job queue failed.
    #[error("scheduler: {0}")]
    Scheduler(Box<crate::scheduler::SchedulerError>),
    /// The model registry failed.
    #[error("model registry: {0}")]
    Registry(Box<model_registry::RegistryError>),
    /// The catalogue failed.
    #[error(transparent)]
    Catalogue(Box<crate::catalogue::CatalogueError>),
    /// A job names no valid registry version.
    #[error("job {job}: {detail}")]
    Job {
        /// The job.
        job: String,
        /// What is wrong.
        detail: String,
    },
}

macro_rules! boxed_from {
    ($($source:ty => $variant:ident),* $(,)?) => {$(
        impl From<$source> for FlywheelError {
            fn from(e: $source) -> Self {
                Self::$variant(Box::new(e))
            }
        }
    )*};
}

boxed_from! {
    crate::labels::LabelError => Labels,
    crate::scheduler::SchedulerError => Scheduler,
    model_registry::RegistryError => Registry,
    crate::catalogue::CatalogueError => Catalogue,
}

/// What one step did, for logs and tests.
#[derive(Debug, Clone, Default)]
pub struct StepReport {
    /// Segments labelled.
    pub labelled: usize,
    /// Snapshot cut.
    pub snapshot: Option<SnapshotRecord>,
    /// Jobs queued (with their versions).
    pub queued: Vec<(JobId, VersionId)>,
    /// Versions registered.
    pub registered: Vec<VersionId>,
    /// Gate verdicts.
    pub gated: Vec<(VersionId, bool, String)>,
    /// Versions failed.
    pub failed: Vec<(VersionId, String)>,
}

/// The flywheel's services.
pub struct Flywheel {
    catalogue: Arc<Catalogue>,
    labeller: Labeller,
    scheduler: Scheduler,
    registry: Arc<Registry>,
    gate: Gate,
    training: TrainingConfig,
    exports: PathBuf,
    rollout: Option<Arc<crate::rollout::RolloutController>>,
}

impl Flywheel {
    /// The flywheel over the hub's services; `exports` is where registry versions are written
    /// back as artifact directories for the gate.
    pub fn new(
        catalogue: Arc<Catalogue>,
        labeller: Labeller,
        scheduler: Scheduler,
        registry: Arc<Registry>,
        gate: Gate,
        training: TrainingConfig,
        exports: PathBuf,
    ) -> Self {
        Self {
            catalogue,
            labeller,
            scheduler,
            registry,
            gate,
            training,
            exports,
            rollout: None,
        }
    }

    /// Hands each validated version to `rollout` (without it, a validated version is only
    /// logged).
    pub fn with_rollout(mut self, rollout: Arc<crate::rollout::RolloutController>) -> Self {
        self.rollout = Some(rollout);
        self
    }

    /// The job queue.
    pub fn scheduler(&self) -> &Scheduler {
        &self.scheduler
    }

    /// The model registry.
    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    /// The model registry, shared (for services that outlive a borrow, such as the model
    /// distribution's queryables).
    pub fn shared_registry(&self) -> Arc<Registry> {
        self.registry.clone()
    }

    /// The catalogue.
    pub fn catalogue(&self) -> &Catalogue {
        &self.catalogue
    }

    /// Finishes what a stopped hub left between two hand-overs (see the module documentation).
    pub fn reconcile(&self) -> Result<StepReport, FlywheelError> {
        let mut report = StepReport::default();
        let jobs = self.scheduler.list()?;
        for v in self.registry.list()? {
            let job = jobs
                .iter()
                .find(|j| j.spec.version.as_deref() == Some(v.id.to_string().as_str()));
            match (&v.status, job) {
                (Status::Training, None) => {
                    // Begun, but the hub stopped before the job was queued.
                    let trigger = Trigger::Snapshot {
                        id: v.lineage.dataset_snapshot.clone(),
                    };
                    let id = self.queue(v.id, &v.lineage.dataset_snapshot, trigger)?;
                    tracing::info!(version = %v.id, job = %id, "flywheel: queued the job of a version begun before a restart");
                    report.queued.push((id, v.id));
                }
                (Status::Training, Some(j)) => match &j.status {
                    JobStatus::Succeeded { artifact_dir, .. } => {
                        self.finish(v.id, &j.id, artifact_dir.clone(), &mut report)?;
                    }
                    JobStatus::Failed { error, .. } => {
                        self.fail(v.id, &j.id, error, &mut report)?;
                    }
                    JobStatus::Cancelled { .. } => {
                        self.fail(v.id, &j.id, "cancelled by an operator", &mut report)?;
                    }
                    _ => {}
                },
                (Status::Registered, Some(j)) => {
                    self.gate_version(v.id, &j.spec.snapshot, &mut report)?;
                }
                _ => {}
            }
        }
        Ok(report)
    }

    /// One round: label, cut, queue, advance the jobs, register, gate.
    pub fn step(&self, now_unix_ms: u64) -> Result<StepReport, FlywheelError> {
        let labels = self.labeller.step(now_unix_ms)?;
        let mut report = StepReport {
            labelled: labels.labelled.len(),
            snapshot: labels.snapshot.clone(),
            ..StepReport::default()
        };
        if self.training.on_snapshot
            && let Some(s) = &labels.snapshot
        {
            self.train(&s.id, Trigger::Snapshot { id: s.id.clone() }, &mut report)?;
        }
        for event in self.scheduler.tick()? {
            match event {
                JobEvent::Succeeded { id, artifact_dir } => {
                    let version = self.version_of(&id)?;
                    self.finish(version, &id, artifact_dir, &mut report)?;
                }
                JobEvent::Failed { id, error, .. } => {
                    let version = self.version_of(&id)?;
                    self.fail(version, &id, &error, &mut report)?;
                }
                JobEvent::Retrying {
                    id, attempt, error, ..
                } => {
                    tracing::warn!(job = %id, attempt, "flywheel: training attempt failed ({error}); it will be retried");
                }
                JobEvent::Started { id, attempt, .. } => {
                    tracing::info!(job = %id, attempt, "flywheel: training started");
                }
                JobEvent::Progress { id, progress } => {
                    tracing::info!(
                        job = %id,
                        step = progress.step,
                        steps = progress.steps,
                        loss = progress.loss,
                        "flywheel: training {id}: step {}/{}{}",
                        progress.step,
                        progress.steps,
                        progress.loss.map(|l| format!(", loss {l:.4}")).unwrap_or_default()
                    );
                }
            }
        }
        Ok(report)
    }

    /// Queues training on `snapshot` (an operator's request, or a new snapshot's): begins a
    /// version and queues its job. A snapshot that has a job already gets no second one.
    pub fn train(
        &self,
        snapshot: &str,
        trigger: Trigger,
        report: &mut StepReport,
    ) -> Result<Option<(JobId, VersionId)>, FlywheelError> {
        if matches!(trigger, Trigger::Snapshot { .. })
            && let Some(j) = self.scheduler.list()?.into_iter().find(|j| {
                j.spec.snapshot == snapshot && !matches!(j.status, JobStatus::Cancelled { .. })
            })
        {
            tracing::info!(job = %j.id, %snapshot, "flywheel: snapshot {snapshot} has job {} already", j.id);
            return Ok(None);
        }
        let parent = self.registry.alias(&self.training.group, "production")?;
        let spec = self
            .training
            .spec(self.labeller.datasets(), snapshot, trigger.clone());
        let lineage = Lineage {
            dataset_snapshot: snapshot.to_string(),
            parent,
            training_config: serde_json::to_value(&spec).unwrap_or(serde_json::Value::Null),
            code_version: code_version(),
        };
        let version = self.registry.begin(lineage)?;
        let id = self.queue(version, snapshot, trigger)?;
        tracing::info!(%version, job = %id, %snapshot, "flywheel: training {version} on snapshot {snapshot} as job {id}");
        report.queued.push((id.clone(), version));
        Ok(Some((id, version)))
    }

    /// Handles an operator's [`TrainRequest`]: checks it, picks the snapshot, queues the job.
    pub fn operator_train(&self, req: &TrainRequest) -> Result<TrainReply, String> {
        if req.actor.trim().is_empty() || req.reason.trim().is_empty() {
            return Err("a training request needs an actor and a reason".into());
        }
        let snapshot = match &req.snapshot {
            Some(s) => {
                let known = self.catalogue.snapshots().map_err(|e| e.to_string())?;
                match known.iter().find(|k| k.id.starts_with(s.as_str())) {
                    Some(k) => k.id.clone(),
                    None => {
                        return Err(format!(
                            "no snapshot `{s}` in this hub's catalogue ({} snapshots; `rr-hub catalogue` lists them)",
                            known.len()
                        ));
                    }
                }
            }
            None => match self
                .catalogue
                .latest_snapshot()
                .map_err(|e| e.to_string())?
            {
                Some(s) => s.id,
                None => return Err("the hub has cut no snapshot yet; nothing to train on".into()),
            },
        };
        let trigger = Trigger::Operator {
            actor: req.actor.clone(),
            reason: req.reason.clone(),
        };
        let mut report = StepReport::default();
        match self.train(&snapshot, trigger, &mut report) {
            Ok(Some((job, version))) => Ok(TrainReply {
                job: job.to_string(),
                version: version.to_string(),
                snapshot,
            }),
            Ok(None) => Err(format!("snapshot {snapshot} is being trained already")),
            Err(e) => Err(e.to_string()),
        }
    }

    fn queue(
        &self,
        version: VersionId,
        snapshot: &str,
        trigger: Trigger,
    ) -> Result<JobId, FlywheelError> {
        let mut spec = self
            .training
            .spec(self.labeller.datasets(), snapshot, trigger);
        spec.version = Some(version.to_string());
        Ok(self.scheduler.submit(spec)?)
    }

    fn version_of(&self, job: &JobId) -> Result<VersionId, FlywheelError> {
        let record: Option<JobRecord> = self.scheduler.get(job)?;
        let bad = |detail: String| FlywheelError::Job {
            job: job.to_string(),
            detail,
        };
        let r = record.ok_or_else(|| bad("not in the queue".into()))?;
        let v = r
            .spec
            .version
            .ok_or_else(|| bad("names no registry version".into()))?;
        v.parse::<VersionId>()
            .map_err(|e| bad(format!("version `{v}`: {e}")))
    }

    fn finish(
        &self,
        version: VersionId,
        job: &JobId,
        artifact: PathBuf,
        report: &mut StepReport,
    ) -> Result<(), FlywheelError> {
        match self.registry.register(version, &artifact) {
            Ok(m) => {
                tracing::info!(%version, job = %job, weights = %m.weights_sha256, "flywheel: registered {version}");
                report.registered.push(version);
            }
            Err(e) => {
                // The artifact itself is bad (the job said it succeeded): the version fails
                // with the reason, the hub goes on.
                let reason = format!("job {job}'s artifact was refused: {e}");
                self.fail(version, job, &reason, report)?;
                return Ok(());
            }
        }
        let snapshot = self.registry.get(version)?.lineage.dataset_snapshot;
        self.gate_version(version, &snapshot, report)
    }

    fn fail(
        &self,
        version: VersionId,
        job: &JobId,
        error: &str,
        report: &mut StepReport,
    ) -> Result<(), FlywheelError> {
        let reason = format!("training job {job} failed: {error}");
        self.registry.fail(version, &reason)?;
        tracing::error!(%version, job = %job, "flywheel: {version} FAILED: {error}");
        report.failed.push((version, reason));
        Ok(())
    }

    fn gate_version(
        &self,
        version: VersionId,
        snapshot: &str,
        report: &mut StepReport,
    ) -> Result<(), FlywheelError> {
        let candidate = self.export(version)?;
        let production = match self.registry.alias(&self.training.group, "production")? {
            Some(p) if p != version => Some(self.export(p)?),
            _ => None,
        };
        let verdict: Result<GateReport, _> = self.gate.evaluate(
            self.labeller.datasets(),
            snapshot,
            &candidate,
            production.as_deref(),
        );
        let (json, validated, reason) = match verdict {
            Ok(r) => (
                serde_json::to_value(&r).unwrap_or(serde_json::Value::Null),
                r.validated,
                r.reason.clone(),
            ),
            Err(e) => {
                // A gate that cannot score the candidate rejects it, with the reason kept.
                let reason = format!("the gate could not evaluate it: {e}");
                (serde_json::json!({ "error": reason }), false, reason)
            }
        };
        self.registry
            .attach_gate_report(version, json, validated, &reason)?;
        if validated {
            tracing::info!(%version, "flywheel: {version} VALIDATED: {reason}");
            if let Some(r) = &self.rollout {
                // A failure here is retried by the controller's own step (it starts a
                // validated version that no alias ever pointed at).
                match r.on_validated(version) {
                    Ok(Some(m)) => tracing::info!(%version, "flywheel: {m}"),
                    Ok(None) => {}
                    Err(e) => {
                        tracing::warn!(%version, "flywheel: handing {version} to the rollout: {e}; the rollout controller retries")
                    }
                }
            }
        } else {
            tracing::warn!(%version, "flywheel: {version} REJECTED: {reason}");
        }
        report.gated.push((version, validated, reason));
        Ok(())
    }

    /// The version's artifact directory for the gate: exported once (into a temporary
    /// directory renamed into place, so a crash never leaves half an export), then reused.
    fn export(&self, version: VersionId) -> Result<PathBuf, FlywheelError> {
        let dir = self.exports.join(version.to_string());
        if dir.is_dir() {
            return Ok(dir);
        }
        let tmp = self.exports.join(format!(".{version}.tmp"));
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| model_registry::RegistryError::Io { path, source }
        };
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        self.registry.export(version, &tmp)?;
        std::fs::rename(&tmp, &dir).map_err(io(&dir))?;
        Ok(dir)
    }
}

/// Errors of putting the hub's services together from its configuration.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// A setting cannot work.
    #[error("{0}")]
    Config(String),
    /// The executor cannot start.
    #[error("executor: {0}")]
    Executor(#[from] crate::executor::ExecutorError),
    /// The job queue cannot open.
    #[error("scheduler: {0}")]
    Scheduler(#[from] crate::scheduler::SchedulerError),
    /// The registry cannot open.
    #[error("model registry `{}`: {source}", .dir.display())]
    Registry {
        /// The registry directory.
        dir: PathBuf,
        /// What failed.
        source: model_registry::RegistryError,
    },
    /// The gate's settings are bad.
    #[error("gate: {0}")]
    Gate(#[from] crate::gate::GateError),
    /// The labeller's settings are bad.
    #[error("labels: {0}")]
    Labels(#[from] crate::labels::LabelError),
}

/// The training executor `[executor]` names.
pub fn executor(
    config: &crate::config::HubConfig,
) -> Result<Arc<dyn crate::executor::Executor>, OpenError> {
    use crate::config::ExecutorSection;
    use crate::executor::{KubernetesConfig, KubernetesExecutor, LocalExecutor};
    Ok(match &config.executor {
        ExecutorSection::Local { rr_train: Some(p) } => Arc::new(LocalExecutor::new(p.clone())?),
        ExecutorSection::Local { rr_train: None } => Arc::new(LocalExecutor::beside_current_exe()?),
        ExecutorSection::Kubernetes {
            api_server,
            namespace,
            token_file,
            ca_file,
            image,
            template,
            data_claim,
            pod_data_dir,
        } => {
            let mut k = match (api_server, namespace, token_file) {
                (Some(api), Some(ns), Some(token)) => KubernetesConfig {
                    api_server: api.clone(),
                    namespace: ns.clone(),
                    token_file: token.clone(),
                    ca_file: ca_file.clone(),
                    image: image.clone(),
                    template: template.clone(),
                    data_claim: data_claim.clone(),
                    hub_data_dir: config.data_dir.clone(),
                    pod_data_dir: config.data_dir.clone(),
                    cpu: "2".into(),
                    memory: "8Gi".into(),
                    request_timeout: std::time::Duration::from_secs(30),
                },
                (None, None, None) => KubernetesConfig::in_cluster(
                    image,
                    template.clone(),
                    data_claim,
                    config.data_dir.clone(),
                )?,
                _ => {
                    return Err(OpenError::Config(
                        "executor: give all of api_server, namespace and token_file, or none of them (in-cluster)".into(),
                    ));
                }
            };
            if let Some(p) = pod_data_dir {
                k.pod_data_dir = p.clone();
            }
            if ca_file.is_some() {
                k.ca_file = ca_file.clone();
            }
            Arc::new(KubernetesExecutor::new(k)?)
        }
    })
}

impl Flywheel {
    /// The flywheel of a hub with `config`, over its open store and catalogue: the labeller on
    /// `<data>/datasets`, the job queue in the catalogue's database with jobs under
    /// `<data>/jobs`, the registry at `<data>/registry`, the gate. Its thread calls
    /// [`Self::reconcile`] first (a gate can take minutes; the ingest must not wait for it).
    pub fn open(
        config: &crate::config::HubConfig,
        store: Arc<crate::store::Store>,
        catalogue: Arc<Catalogue>,
    ) -> Result<Self, OpenError> {
        Self::open_with_registry(config, store, catalogue, Arc::new(open_registry(config)?))
    }

    /// [`Self::open`] over a registry already open (the hub shares it with the rollout
    /// controller and the operator queries).
    pub fn open_with_registry(
        config: &crate::config::HubConfig,
        store: Arc<crate::store::Store>,
        catalogue: Arc<Catalogue>,
        registry: Arc<Registry>,
    ) -> Result<Self, OpenError> {
        let data = &config.data_dir;
        let labeller = Labeller::new(
            store,
            catalogue.clone(),
            config.datasets_dir(),
            data.join("labels").join("work"),
            config.labels.clone(),
        )?;
        let t = &config.training;
        let scheduler = Scheduler::open(
            catalogue.db(),
            data.join("jobs"),
            executor(config)?,
            crate::scheduler::SchedulerConfig {
                max_attempts: t.max_attempts,
                max_concurrent: t.max_concurrent,
                retry_backoff: std::time::Duration::from_secs_f64(t.retry_backoff_s),
                ..crate::scheduler::SchedulerConfig::default()
            },
        )?;
        let gate = Gate::new(config.gate.clone())?;
        let flywheel = Self::new(
            catalogue,
            labeller,
            scheduler,
            registry,
            gate,
            config.training.clone(),
            data.join("exports"),
        );
        Ok(flywheel)
    }
}

/// The hub's model registry at `<data>/registry`, signing with `[registry] key_file` or the
/// registry's own key file.
pub fn open_registry(config: &crate::config::HubConfig) -> Result<Registry, OpenError> {
    let dir = config.registry_dir();
    let reg_err = |source| OpenError::Registry {
        dir: dir.clone(),
        source,
    };
    match &config.registry.key_file {
        Some(k) => {
            let key = model_registry::signing::load_or_create_signing_key(k)
                .map_err(|e| reg_err(e.into()))?;
            Registry::open(&dir, key)
        }
        None => Registry::open_with_key_file(&dir),
    }
    .map_err(reg_err)
}

/// This hub's code version (crate version and, when built in a checkout, the git commit).
pub fn code_version() -> String {
    format!(
        "rr-hub {} ({})",
        env!("CARGO_PKG_VERSION"),
        option_env!("RR_GIT_COMMIT").unwrap_or("commit unknown")
    )
}
