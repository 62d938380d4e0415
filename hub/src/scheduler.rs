//! The retraining scheduler: one persisted queue of training jobs, each run by an
//! [`Executor`] (the local `rr-train` child by default, or a Kubernetes Job), with retries,
//! progress and a log per job.
//!
//! # Jobs and their states
//!
//! A job is submitted when a dataset snapshot is cut ([`Trigger::Snapshot`]) or when an operator
//! asks ([`Trigger::Operator`]) and gets an id `job-000001`, `job-000002`, ... from a counter in
//! the database. Its [`JobStatus`] is `Queued` → `Running` → `Succeeded` | `Failed`, or
//! `Cancelled`. Every attempt is kept in the record ([`AttemptRecord`]: start, end, exit code or
//! signal, the error line of its log).
//!
//! # What the integrator calls
//!
//! [`Scheduler::tick`] from one thread every second or so: it polls the running attempts,
//! records their progress (parsed from the `training progress step=.. steps=.. loss=..` lines
//! `rr-train` writes to its log), ends them, and starts queued jobs while fewer than
//! [`SchedulerConfig::max_concurrent`] run. Its [`JobEvent`]s say what changed (a `Succeeded`
//! names the artifact to register). [`Scheduler::submit`], [`Scheduler::cancel`],
//! [`Scheduler::list`], [`Scheduler::get`] and [`Scheduler::log_path`] may be called from any
//! thread; [`Scheduler::shutdown`] when the hub stops.
//!
//! # Retries
//!
//! An attempt fails when `rr-train` exits non-zero (a NaN or exploding loss is such an exit,
//! with the divergence in its log), is killed by a signal, is lost by its executor, cannot be
//! started, or exits 0 without a complete artifact (`weights.safetensors` and `manifest.json`).
//! A failed attempt is retried after [`SchedulerConfig::retry_backoff`] (doubling per failure,
//! at most an hour) in the same directory, so `rr-train` resumes from the checkpoint in
//! `<jobs_dir>/<id>/artifact/checkpoint`; after [`SchedulerConfig::max_attempts`] failed
//! attempts the job is `Failed` with the last attempt's error. A divergence is retried like a
//! crash (it resumes from the last good checkpoint, and a divergence that repeats fails the job
//! with its message).
//!
//! # Restarts
//!
//! Records are written to the sled trees `jobs` (id → JSON [`JobRecord`]) and `jobs_meta` (the
//! id counter) and flushed before the call that changed them returns. When [`Scheduler::open`]
//! finds a job recorded `Running`, it asks the executor ([`Executor::reattach`]): a Kubernetes
//! Job is followed again; a local child of the dead hub cannot be (its exit status is lost), so
//! the executor kills it if it still runs, the attempt is recorded as interrupted and the job is
//! requeued. **An interrupted attempt does not count against `max_attempts`**: the job did not
//! fail, the hub stopped; the rerun resumes from the checkpoint. (A job that itself brings the
//! hub down would rerun at every restart; its log shows it, and an operator cancels it.)
//!
//! # Deduplication
//!
//! A snapshot-triggered submission for a snapshot that already has a queued, running or
//! succeeded snapshot-triggered job returns that job's id, so a hub that restarts and sees the
//! same snapshot again never trains it twice. Operator-triggered jobs are never deduplicated;
//! a snapshot whose job failed or was cancelled can be submitted again.
//!
//! # Files
//!
//! ```text
//! <jobs_dir>/<id>/log.txt              every attempt's output, each after a `== rr-hub` line
//! <jobs_dir>/<id>/artifact/            rr-train's --out: checkpoint/ while it runs,
//!                                      weights.safetensors + manifest.json when done
//! ```

use std::collections::HashMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::executor::{AttemptRun, Executor, ExecutorError, ExecutorRef, Outcome};
use crate::fsutil::{append_line, ensure_dir, now_unix_ms, sync_dir};

/// The sled tree of job records.
pub const JOBS_TREE: &str = "jobs";
/// The sled tree of the scheduler's own counters.
pub const META_TREE: &str = "jobs_meta";
const NEXT_ID_KEY: &[u8] = b"next_job_number";
/// At most this much of the end of an attempt's log is read for its progress and error.
const LOG_TAIL_BYTES: u64 = 4 << 20;
/// The longest wait between retries.
const MAX_BACKOFF: Duration = Duration::from_secs(3600);

/// A job's id, `job-000001` style.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct JobId(String);

impl JobId {
    /// The id of the `n`-th job.
    pub fn from_number(n: u64) -> Self {
        JobId(format!("job-{n:06}"))
    }

    /// Parses `job-<digits>`.
    pub fn parse(s: &str) -> Result<Self, SchedulerError> {
        match s.strip_prefix("job-") {
            Some(d) if !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()) => {
                Ok(JobId(s.to_string()))
            }
            _ => Err(SchedulerError::BadId { id: s.to_string() }),
        }
    }

    /// The id as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The job's number (the order of submission).
    pub fn number(&self) -> u64 {
        self.0
            .strip_prefix("job-")
            .and_then(|d| d.parse().ok())
            .unwrap_or(0)
    }
}

impl std::fmt::Display for JobId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// Why a job was submitted.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Trigger {
    /// A new dataset snapshot was cut.
    Snapshot {
        /// The snapshot's id (the same as the spec's `snapshot`).
        id: String,
    },
    /// An operator asked.
    Operator {
        /// Who asked.
        actor: String,
        /// Why.
        reason: String,
    },
}

/// What to train: the `rr-train fit` settings of a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobSpec {
    /// The dataset store (`rr-train --root`), an absolute path.
    pub dataset_root: PathBuf,
    /// The snapshot id (`--snapshot`).
    pub snapshot: String,
    /// The model preset (`--preset`: `cpu` or `paper`).
    pub preset: String,
    /// Optimiser steps (`--steps`).
    pub steps: u64,
    /// Samples per step (`--batch-size`).
    pub batch_size: usize,
    /// Seed (`--seed`).
    pub seed: u64,
    /// Validation samples scored after training (`--max-val-samples`; 0: none).
    pub max_val_samples: usize,
    /// Train on at most this many samples (`--max-train-samples`).
    #[serde(default)]
    pub max_train_samples: Option<usize>,
    /// Peak learning rate (rr-train's `--lr`; default rr-train's).
    #[serde(default)]
    pub max_lr: Option<f64>,
    /// libtorch threads (`--threads`).
    #[serde(default)]
    pub threads: Option<i32>,
    /// The frozen trunk's feature cache shared between jobs (`--feature-cache`).
    #[serde(default)]
    pub feature_cache: Option<PathBuf>,
    /// Checkpoint interval in steps (`--checkpoint-every`; default rr-train's).
    #[serde(default)]
    pub checkpoint_every: Option<u64>,
    /// `--device` (`cpu`, `cuda`, `auto`; default rr-train's).
    #[serde(default)]
    pub device: Option<String>,
    /// Why the job exists.
    pub trigger: Trigger,
    /// Opaque to the scheduler: the model registry's version id, filled in by the integrator.
    #[serde(default)]
    pub version: Option<String>,
}

impl JobSpec {
    /// A spec with rr-train's defaults (`cpu` preset, 1,000 steps of 6 samples, seed 0, no
    /// validation).
    pub fn new(dataset_root: PathBuf, snapshot: &str, trigger: Trigger) -> Self {
        JobSpec {
            dataset_root,
            snapshot: snapshot.into(),
            preset: "cpu".into(),
            steps: 1000,
            batch_size: 6,
            seed: 0,
            max_val_samples: 0,
            max_train_samples: None,
            max_lr: None,
            threads: None,
            feature_cache: None,
            checkpoint_every: None,
            device: None,
            trigger,
            version: None,
        }
    }

    /// Checks the spec before it is queued.
    pub fn validate(&self) -> Result<(), SchedulerError> {
        let bad = |m: String| Err(SchedulerError::InvalidSpec(m));
        let word = |s: &str| {
            !s.is_empty()
                && s.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
        };
        if !word(&self.snapshot) {
            return bad(format!(
                "snapshot id `{}` must be a non-empty id (letters, digits, - and _)",
                self.snapshot
            ));
        }
        if !word(&self.preset) {
            return bad(format!("preset `{}` is not a preset name", self.preset));
        }
        if !self.dataset_root.is_absolute() {
            return bad(format!(
                "dataset root {} must be an absolute path",
                self.dataset_root.display()
            ));
        }
        if let Some(c) = &self.feature_cache
            && !c.is_absolute()
        {
            return bad(format!(
                "feature cache {} must be an absolute path",
                c.display()
            ));
        }
        if self.steps == 0 || self.batch_size == 0 {
            return bad("steps and batch size must be at least 1".into());
        }
        if let Some(lr) = self.max_lr
            && !(lr.is_finite() && lr > 0.0)
        {
            return bad(format!("learning rate {lr} must be a positive number"));
        }
        if self.threads.is_some_and(|t| t < 1) || self.checkpoint_every == Some(0) {
            return bad("threads and checkpoint interval must be at least 1".into());
        }
        if let Some(d) = &self.device
            && !matches!(d.as_str(), "cpu" | "cuda" | "auto")
        {
            return bad(format!("device `{d}` must be cpu, cuda or auto"));
        }
        if let Trigger::Snapshot { id } = &self.trigger
            && id != &self.snapshot
        {
            return bad(format!(
                "the trigger names snapshot {id} but the spec trains snapshot {}",
                self.snapshot
            ));
        }
        Ok(())
    }
}

/// Where a job is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum JobStatus {
    /// Waiting for a free slot (or for its retry time, [`JobRecord::retry_at_unix_ms`]).
    Queued,
    /// An attempt runs.
    Running {
        /// The attempt's number, from 1.
        attempt: u32,
        /// When it started.
        started_unix_ms: u64,
        /// Where its executor keeps it.
        executor_ref: ExecutorRef,
    },
    /// The artifact is complete and durable.
    Succeeded {
        /// `<jobs_dir>/<id>/artifact`.
        artifact_dir: PathBuf,
        /// When.
        finished_unix_ms: u64,
    },
    /// Every attempt failed.
    Failed {
        /// The attempts that counted.
        attempts: u32,
        /// The last attempt's error.
        error: String,
        /// When.
        finished_unix_ms: u64,
    },
    /// An operator cancelled it.
    Cancelled {
        /// When.
        finished_unix_ms: u64,
    },
}

impl JobStatus {
    /// The state's name (`queued`, `running`, ...).
    pub fn name(&self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running { .. } => "running",
            JobStatus::Succeeded { .. } => "succeeded",
            JobStatus::Failed { .. } => "failed",
            JobStatus::Cancelled { .. } => "cancelled",
        }
    }

    /// True for succeeded, failed and cancelled jobs.
    pub fn is_finished(&self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded { .. } | JobStatus::Failed { .. } | JobStatus::Cancelled { .. }
        )
    }
}

/// How an attempt ended, beyond the executor's [`Outcome`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttemptEnd {
    /// It ran to an outcome (which may be a failure).
    Finished,
    /// The executor could not start it.
    StartFailed,
    /// The hub stopped while it ran and could not follow it after the restart (not counted).
    Interrupted,
    /// An operator cancelled the job (not counted).
    Cancelled,
}

/// One attempt of a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AttemptRecord {
    /// Its number, from 1.
    pub number: u32,
    /// The executor's name.
    pub executor: String,
    /// Where the executor kept it (`None` when it could not be started).
    pub executor_ref: Option<ExecutorRef>,
    /// When it started.
    pub started_unix_ms: u64,
    /// When it ended (`None` while it runs).
    pub ended_unix_ms: Option<u64>,
    /// How it ended.
    pub end: Option<AttemptEnd>,
    /// The exit code, signal, or loss the executor reported.
    pub outcome: Option<Outcome>,
    /// Why it failed: the error line of its log, or what the executor said.
    pub error: Option<String>,
    /// The checkpoint step it resumed from (its log's `resuming from checkpoint`).
    pub resumed_from_step: Option<u64>,
}

impl AttemptRecord {
    /// Whether the attempt counts against `max_attempts` (a failure of the job itself).
    pub fn counts(&self) -> bool {
        matches!(
            self.end,
            Some(AttemptEnd::Finished | AttemptEnd::StartFailed)
        )
    }
}

/// The last progress line seen in a job's log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Steps done.
    pub step: u64,
    /// Steps in all.
    pub steps: u64,
    /// The mean loss of the last logged window.
    pub loss: Option<f64>,
    /// Training throughput of the attempt.
    pub samples_per_s: Option<f64>,
}

/// A job as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    /// Its id.
    pub id: JobId,
    /// What it trains.
    pub spec: JobSpec,
    /// Where it is.
    pub status: JobStatus,
    /// Every attempt, oldest first.
    pub attempts: Vec<AttemptRecord>,
    /// The last progress seen.
    pub progress: Option<Progress>,
    /// When it was submitted.
    pub submitted_unix_ms: u64,
    /// A queued retry waits until then.
    pub retry_at_unix_ms: Option<u64>,
}

impl JobRecord {
    /// The attempts that count against `max_attempts`.
    pub fn counted_attempts(&self) -> u32 {
        self.attempts.iter().filter(|a| a.counts()).count() as u32
    }
}

/// What a [`Scheduler::tick`] changed.
#[derive(Debug, Clone, PartialEq)]
pub enum JobEvent {
    /// An attempt started.
    Started {
        /// The job.
        id: JobId,
        /// The attempt's number.
        attempt: u32,
        /// Where its executor keeps it.
        executor_ref: ExecutorRef,
    },
    /// New progress was parsed from the log.
    Progress {
        /// The job.
        id: JobId,
        /// The progress.
        progress: Progress,
    },
    /// The job's artifact is complete and durable: register it.
    Succeeded {
        /// The job.
        id: JobId,
        /// The artifact directory.
        artifact_dir: PathBuf,
    },
    /// An attempt failed; the job is queued again.
    Retrying {
        /// The job.
        id: JobId,
        /// The attempt that failed.
        attempt: u32,
        /// Why.
        error: String,
        /// When the next attempt may start.
        retry_at_unix_ms: u64,
    },
    /// The job failed for good.
    Failed {
        /// The job.
        id: JobId,
        /// The attempts that counted.
        attempts: u32,
        /// The last attempt's error.
        error: String,
    },
}

/// Settings of the scheduler.
#[derive(Debug, Clone, PartialEq)]
pub struct SchedulerConfig {
    /// Failed attempts before a job is `Failed` (interrupted ones do not count).
    pub max_attempts: u32,
    /// Attempts running at once.
    pub max_concurrent: usize,
    /// Wait before the first retry; doubled for each further failure, at most an hour.
    pub retry_backoff: Duration,
    /// Consecutive failed polls of a running attempt (an unreachable API server) before the
    /// attempt is given up as lost.
    pub poll_error_limit: u32,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        SchedulerConfig {
            max_attempts: 3,
            max_concurrent: 1,
            retry_backoff: Duration::from_secs(30),
            poll_error_limit: 5,
        }
    }
}

/// Why a scheduler call failed.
#[derive(Debug, thiserror::Error)]
pub enum SchedulerError {
    /// The database failed.
    #[error("job database: {what}: {source}")]
    Db {
        /// What was being done.
        what: String,
        /// sled's error.
        source: sled::Error,
    },
    /// A stored record does not parse.
    #[error("job record {key}: {problem}; the record was written by an incompatible rr-hub")]
    Corrupt {
        /// The record's key.
        key: String,
        /// The parse error.
        problem: String,
    },
    /// No such job.
    #[error("no job {id}; `list` shows the jobs")]
    UnknownJob {
        /// The id asked for.
        id: String,
    },
    /// Not a job id.
    #[error("`{id}` is not a job id (job-<number>, e.g. job-000001)")]
    BadId {
        /// The text given.
        id: String,
    },
    /// The job has finished; only queued and running jobs can be cancelled.
    #[error("job {id} is {status} already; only queued and running jobs can be cancelled")]
    Finished {
        /// The job.
        id: JobId,
        /// Its state.
        status: &'static str,
    },
    /// The spec was refused.
    #[error("training job spec: {0}")]
    InvalidSpec(String),
    /// The configuration was refused.
    #[error("scheduler configuration: {0}")]
    Config(String),
    /// A file operation failed.
    #[error("{action} {}: {source}", path.display())]
    Io {
        /// What was being done.
        action: &'static str,
        /// On which path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The executor failed (cancelling a running job).
    #[error("job {id}: executor {executor}: {source}")]
    Executor {
        /// The job.
        id: JobId,
        /// The executor's name.
        executor: String,
        /// Its error (boxed: it is large and rare).
        source: Box<ExecutorError>,
    },
}

impl From<crate::fsutil::IoFailure> for SchedulerError {
    fn from(e: crate::fsutil::IoFailure) -> Self {
        SchedulerError::Io {
            action: e.action,
            path: e.path,
            source: e.source,
        }
    }
}

fn db_err(what: String) -> impl FnOnce(sled::Error) -> SchedulerError {
    move |source| SchedulerError::Db { what, source }
}

/// The queue (see the module documentation).
pub struct Scheduler {
    db: sled::Db,
    jobs: sled::Tree,
    meta: sled::Tree,
    jobs_dir: PathBuf,
    executor: Arc<dyn Executor>,
    config: SchedulerConfig,
    /// Serialises every read-modify-write of the records; holds the poll error counts.
    state: Mutex<HashMap<JobId, u32>>,
}

impl std::fmt::Debug for Scheduler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Scheduler")
            .field("jobs_dir", &self.jobs_dir)
            .field("executor", &self.executor.name())
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

impl Scheduler {
    /// Opens the queue in `db` (its trees `jobs` and `jobs_meta`), with job directories under
    /// `jobs_dir`, and deals with the attempts a stopped hub left running (see the module
    /// documentation).
    pub fn open(
        db: &sled::Db,
        jobs_dir: PathBuf,
        executor: Arc<dyn Executor>,
        config: SchedulerConfig,
    ) -> Result<Self, SchedulerError> {
        if config.max_attempts == 0 || config.max_concurrent == 0 || config.poll_error_limit == 0 {
            return Err(SchedulerError::Config(format!(
                "max_attempts, max_concurrent and poll_error_limit must be at least 1 (got {config:?})"
            )));
        }
        ensure_dir(&jobs_dir)?;
        let s = Scheduler {
            jobs: db
                .open_tree(JOBS_TREE)
                .map_err(db_err("open tree jobs".into()))?,
            meta: db
                .open_tree(META_TREE)
                .map_err(db_err("open tree jobs_meta".into()))?,
            db: db.clone(),
            jobs_dir,
            executor,
            config,
            state: Mutex::default(),
        };
        s.recover()?;
        Ok(s)
    }

    fn recover(&self) -> Result<(), SchedulerError> {
        let _guard = self.lock();
        let mut changed = false;
        for rec in self.records()? {
            let mut rec = match rec {
                Ok(r) => r,
                Err(e) => {
                    tracing::error!(error = %e, "skipping a job record");
                    continue;
                }
            };
            let JobStatus::Running { executor_ref, .. } = &rec.status else {
                continue;
            };
            if executor_ref.executor == self.executor.name() && self.executor.reattach(executor_ref)
            {
                tracing::info!(job = %rec.id, handle = executor_ref.handle, "following the running attempt again");
                continue;
            }
            let why = format!(
                "the hub stopped while this attempt ran, and executor {} cannot follow an attempt of executor {} ({}) after a restart; requeued, the rerun resumes from its checkpoint",
                self.executor.name(),
                executor_ref.executor,
                executor_ref.handle
            );
            tracing::warn!(job = %rec.id, "{why}");
            self.requeue_interrupted(&mut rec, why)?;
            changed = true;
        }
        if changed {
            self.flush()?;
        }
        Ok(())
    }

    /// The directory of a job's log and artifact.
    pub fn job_dir(&self, id: &JobId) -> PathBuf {
        self.jobs_dir.join(id.as_str())
    }

    /// The job's log (every attempt's output).
    pub fn log_path(&self, id: &JobId) -> PathBuf {
        self.job_dir(id).join("log.txt")
    }

    /// The job's artifact directory (`rr-train --out`).
    pub fn artifact_dir(&self, id: &JobId) -> PathBuf {
        self.job_dir(id).join("artifact")
    }

    /// The settings.
    pub fn config(&self) -> &SchedulerConfig {
        &self.config
    }

    /// The executor's name.
    pub fn executor_name(&self) -> &str {
        self.executor.name()
    }

    /// Queues a job; durable when this returns. A snapshot-triggered spec for a snapshot that
    /// already has a queued, running or succeeded snapshot-triggered job returns that job's id.
    pub fn submit(&self, spec: JobSpec) -> Result<JobId, SchedulerError> {
        spec.validate()?;
        let _guard = self.lock();
        if let Trigger::Snapshot { id: snapshot } = &spec.trigger {
            for rec in self.records()?.into_iter().flatten() {
                let same = matches!(&rec.spec.trigger, Trigger::Snapshot { id } if id == snapshot);
                let live = matches!(
                    rec.status,
                    JobStatus::Queued | JobStatus::Running { .. } | JobStatus::Succeeded { .. }
                );
                if same && live {
                    tracing::info!(job = %rec.id, snapshot, status = rec.status.name(), "snapshot already has a training job; not queued again");
                    return Ok(rec.id);
                }
            }
        }
        let n = self
            .meta
            .update_and_fetch(NEXT_ID_KEY, |old| {
                let last = old
                    .and_then(|b| <[u8; 8]>::try_from(b).ok())
                    .map_or(0, u64::from_be_bytes);
                Some((last + 1).to_be_bytes().to_vec())
            })
            .map_err(db_err("advance the job counter".into()))?
            .and_then(|b| <[u8; 8]>::try_from(b.as_ref()).ok())
            .map_or(1, u64::from_be_bytes);
        let id = JobId::from_number(n);
        let rec = JobRecord {
            id: id.clone(),
            spec,
            status: JobStatus::Queued,
            attempts: Vec::new(),
            progress: None,
            submitted_unix_ms: now_unix_ms(),
            retry_at_unix_ms: None,
        };
        self.put(&rec)?;
        self.flush()?;
        tracing::info!(job = %id, snapshot = rec.spec.snapshot, trigger = ?rec.spec.trigger, "queued a training job");
        Ok(id)
    }

    /// Cancels a queued or running job (a running attempt is killed first).
    pub fn cancel(&self, id: &JobId) -> Result<(), SchedulerError> {
        let _guard = self.lock();
        let mut rec = self
            .get_locked(id)?
            .ok_or_else(|| SchedulerError::UnknownJob { id: id.to_string() })?;
        match &rec.status {
            JobStatus::Queued => {}
            JobStatus::Running { executor_ref, .. } => {
                self.executor
                    .kill(executor_ref)
                    .map_err(|source| SchedulerError::Executor {
                        id: id.clone(),
                        executor: self.executor.name().into(),
                        source: Box::new(source),
                    })?;
                self.end_attempt(
                    &mut rec,
                    AttemptEnd::Cancelled,
                    None,
                    Some("cancelled by an operator".into()),
                );
            }
            other => {
                return Err(SchedulerError::Finished {
                    id: id.clone(),
                    status: other.name(),
                });
            }
        }
        rec.status = JobStatus::Cancelled {
            finished_unix_ms: now_unix_ms(),
        };
        rec.retry_at_unix_ms = None;
        self.put(&rec)?;
        self.flush()?;
        let _ = append_line(&self.log_path(id), &format!("== rr-hub {id}: cancelled"));
        tracing::info!(job = %id, "cancelled");
        Ok(())
    }

    /// Every job, oldest first.
    pub fn list(&self) -> Result<Vec<JobRecord>, SchedulerError> {
        let mut out = Vec::new();
        for r in self.records()? {
            out.push(r?);
        }
        out.sort_by_key(|r| r.id.number());
        Ok(out)
    }

    /// One job.
    pub fn get(&self, id: &JobId) -> Result<Option<JobRecord>, SchedulerError> {
        self.get_locked(id)
    }

    /// Polls the running attempts, ends or retries those that ended, records progress, and
    /// starts queued jobs while fewer than `max_concurrent` run. A job whose record cannot be
    /// read is logged and skipped; only a database failure is an error.
    pub fn tick(&self) -> Result<Vec<JobEvent>, SchedulerError> {
        let mut poll_errors = self.lock();
        let mut events = Vec::new();
        let mut changed = false;
        let mut records: Vec<JobRecord> = Vec::new();
        for r in self.records()? {
            match r {
                Ok(r) => records.push(r),
                Err(e) => tracing::error!(error = %e, "skipping a job record"),
            }
        }
        records.sort_by_key(|r| r.id.number());
        let mut running = 0;
        for rec in records.iter_mut() {
            let JobStatus::Running { executor_ref, .. } = &rec.status else {
                continue;
            };
            let r = executor_ref.clone();
            let mut dirty = false;
            let outcome = if r.executor != self.executor.name() {
                Some(Outcome::Lost {
                    reason: format!(
                        "attempt of executor {} but this hub runs executor {}",
                        r.executor,
                        self.executor.name()
                    ),
                })
            } else {
                match self.executor.poll(&r) {
                    Ok(o) => {
                        poll_errors.remove(&rec.id);
                        o
                    }
                    Err(e) => {
                        let n = poll_errors.entry(rec.id.clone()).or_insert(0);
                        *n += 1;
                        tracing::warn!(job = %rec.id, failures = *n, error = %e, "cannot poll the running attempt");
                        if *n >= self.config.poll_error_limit {
                            poll_errors.remove(&rec.id);
                            if let Err(k) = self.executor.kill(&r) {
                                tracing::warn!(job = %rec.id, error = %k, "cannot stop the attempt given up");
                            }
                            Some(Outcome::Lost {
                                reason: format!(
                                    "the executor could not follow the attempt ({} polls failed in a row): {e}",
                                    self.config.poll_error_limit
                                ),
                            })
                        } else {
                            None
                        }
                    }
                }
            };
            let tail = read_tail(&r.log, r.log_start);
            let parsed = LogSummary::parse(&tail);
            if let Some(p) = &parsed.progress
                && rec.progress.as_ref() != Some(p)
            {
                rec.progress = Some(p.clone());
                events.push(JobEvent::Progress {
                    id: rec.id.clone(),
                    progress: p.clone(),
                });
                dirty = true;
            }
            if let Some(a) = rec.attempts.last_mut()
                && a.resumed_from_step.is_none()
                && parsed.resumed_from.is_some()
            {
                a.resumed_from_step = parsed.resumed_from;
                dirty = true;
            }
            match outcome {
                None => running += 1,
                Some(outcome) => {
                    events.push(self.finish(rec, outcome, &parsed));
                    dirty = true;
                }
            }
            if dirty {
                self.put(rec)?;
                changed = true;
            }
        }
        let now = now_unix_ms();
        for rec in records.iter_mut() {
            if running >= self.config.max_concurrent {
                break;
            }
            let due = rec.retry_at_unix_ms.is_none_or(|t| t <= now);
            if rec.status != JobStatus::Queued || !due {
                continue;
            }
            let ev = self.start(rec);
            if matches!(ev, JobEvent::Started { .. }) {
                running += 1;
            }
            events.push(ev);
            self.put(rec)?;
            changed = true;
        }
        if changed {
            self.flush()?;
        }
        Ok(events)
    }

    /// For a hub that stops: kills the running attempts of an executor that cannot follow them
    /// after a restart (the local one) and requeues their jobs, as a restart would; attempts of
    /// one that can (Kubernetes) keep running.
    pub fn shutdown(&self) -> Result<(), SchedulerError> {
        let _guard = self.lock();
        let mut changed = false;
        for mut rec in self.records()?.into_iter().flatten() {
            let JobStatus::Running { executor_ref, .. } = &rec.status else {
                continue;
            };
            if self.executor.outlives_hub() {
                continue;
            }
            if let Err(e) = self.executor.kill(executor_ref) {
                tracing::warn!(job = %rec.id, error = %e, "cannot stop the attempt");
            }
            let why =
                "the hub stopped; requeued, the rerun resumes from its checkpoint".to_string();
            self.requeue_interrupted(&mut rec, why)?;
            changed = true;
        }
        if changed {
            self.flush()?;
        }
        Ok(())
    }

    /// Ends the running attempt of `rec` as interrupted (not counted against `max_attempts`),
    /// queues the job again, notes it in the job's log and stores the record.
    fn requeue_interrupted(&self, rec: &mut JobRecord, why: String) -> Result<(), SchedulerError> {
        self.end_attempt(rec, AttemptEnd::Interrupted, None, Some(why.clone()));
        rec.status = JobStatus::Queued;
        rec.retry_at_unix_ms = None;
        let _ = append_line(
            &self.log_path(&rec.id),
            &format!("== rr-hub {}: {why}", rec.id),
        );
        self.put(rec)
    }

    /// Starts the next attempt of a queued job; the record is updated in place.
    fn start(&self, rec: &mut JobRecord) -> JobEvent {
        let number = rec.attempts.len() as u32 + 1;
        let dir = self.job_dir(&rec.id);
        let artifact = self.artifact_dir(&rec.id);
        let log = self.log_path(&rec.id);
        let started = now_unix_ms();
        let result = ensure_dir(&dir)
            .map_err(|e| ExecutorError::Io {
                action: e.action,
                path: e.path,
                source: e.source,
            })
            .and_then(|()| {
                self.executor.start(&AttemptRun {
                    job: &rec.id,
                    attempt: number,
                    spec: &rec.spec,
                    artifact_dir: &artifact,
                    log: &log,
                })
            });
        rec.retry_at_unix_ms = None;
        match result {
            Ok(r) => {
                rec.attempts.push(AttemptRecord {
                    number,
                    executor: self.executor.name().into(),
                    executor_ref: Some(r.clone()),
                    started_unix_ms: started,
                    ended_unix_ms: None,
                    end: None,
                    outcome: None,
                    error: None,
                    resumed_from_step: None,
                });
                rec.status = JobStatus::Running {
                    attempt: number,
                    started_unix_ms: started,
                    executor_ref: r.clone(),
                };
                tracing::info!(job = %rec.id, attempt = number, executor = self.executor.name(), "attempt started");
                JobEvent::Started {
                    id: rec.id.clone(),
                    attempt: number,
                    executor_ref: r,
                }
            }
            Err(e) => {
                let error = format!("could not start: {e}");
                rec.attempts.push(AttemptRecord {
                    number,
                    executor: self.executor.name().into(),
                    executor_ref: None,
                    started_unix_ms: started,
                    ended_unix_ms: Some(started),
                    end: Some(AttemptEnd::StartFailed),
                    outcome: None,
                    error: Some(error.clone()),
                    resumed_from_step: None,
                });
                self.failed_attempt(rec, number, error)
            }
        }
    }

    /// Ends the running attempt with `outcome`: succeeded, retried or failed.
    fn finish(&self, rec: &mut JobRecord, outcome: Outcome, log: &LogSummary) -> JobEvent {
        let number = match rec.status {
            JobStatus::Running { attempt, .. } => attempt,
            _ => rec.attempts.len() as u32,
        };
        let artifact = self.artifact_dir(&rec.id);
        let problem = if outcome.exited_cleanly() {
            make_artifact_durable(&artifact).err()
        } else {
            Some(failure_text(&outcome, log))
        };
        self.end_attempt(rec, AttemptEnd::Finished, Some(outcome), problem.clone());
        match problem {
            None => {
                rec.status = JobStatus::Succeeded {
                    artifact_dir: artifact.clone(),
                    finished_unix_ms: now_unix_ms(),
                };
                rec.retry_at_unix_ms = None;
                let _ = append_line(
                    &self.log_path(&rec.id),
                    &format!(
                        "== rr-hub {} attempt {number}: succeeded, artifact {}",
                        rec.id,
                        artifact.display()
                    ),
                );
                tracing::info!(job = %rec.id, attempt = number, artifact = %artifact.display(), "training job succeeded");
                JobEvent::Succeeded {
                    id: rec.id.clone(),
                    artifact_dir: artifact,
                }
            }
            Some(error) => self.failed_attempt(rec, number, error),
        }
    }

    /// After attempt `number` failed with `error`: queue a retry, or fail the job.
    fn failed_attempt(&self, rec: &mut JobRecord, number: u32, error: String) -> JobEvent {
        let counted = rec.counted_attempts();
        let log = self.log_path(&rec.id);
        if counted >= self.config.max_attempts {
            rec.status = JobStatus::Failed {
                attempts: counted,
                error: error.clone(),
                finished_unix_ms: now_unix_ms(),
            };
            rec.retry_at_unix_ms = None;
            let _ = append_line(
                &log,
                &format!(
                    "== rr-hub {} attempt {number} failed, no attempts left: {error}",
                    rec.id
                ),
            );
            tracing::error!(job = %rec.id, attempts = counted, error, "training job failed");
            JobEvent::Failed {
                id: rec.id.clone(),
                attempts: counted,
                error,
            }
        } else {
            let doublings = counted.saturating_sub(1).min(20);
            let wait = self
                .config
                .retry_backoff
                .saturating_mul(1 << doublings)
                .min(MAX_BACKOFF);
            let at = now_unix_ms().saturating_add(wait.as_millis() as u64);
            rec.status = JobStatus::Queued;
            rec.retry_at_unix_ms = Some(at);
            let _ = append_line(
                &log,
                &format!(
                    "== rr-hub {} attempt {number} failed ({error}); retrying in {:.0} s",
                    rec.id,
                    wait.as_secs_f64()
                ),
            );
            tracing::warn!(job = %rec.id, attempt = number, error, retry_in_s = wait.as_secs_f64(), "training attempt failed; retrying");
            JobEvent::Retrying {
                id: rec.id.clone(),
                attempt: number,
                error,
                retry_at_unix_ms: at,
            }
        }
    }

    /// Closes the last attempt's record.
    fn end_attempt(
        &self,
        rec: &mut JobRecord,
        end: AttemptEnd,
        outcome: Option<Outcome>,
        error: Option<String>,
    ) {
        if let Some(a) = rec.attempts.last_mut()
            && a.ended_unix_ms.is_none()
        {
            a.ended_unix_ms = Some(now_unix_ms());
            a.end = Some(end);
            a.outcome = outcome;
            a.error = error;
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<JobId, u32>> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn records(&self) -> Result<Vec<Result<JobRecord, SchedulerError>>, SchedulerError> {
        let mut out = Vec::new();
        for kv in self.jobs.iter() {
            let (k, v) = kv.map_err(db_err("read the job records".into()))?;
            out.push(decode(&k, &v));
        }
        Ok(out)
    }

    fn get_locked(&self, id: &JobId) -> Result<Option<JobRecord>, SchedulerError> {
        let v = self
            .jobs
            .get(id.as_str())
            .map_err(db_err(format!("read job {id}")))?;
        v.map(|v| decode(id.as_str().as_bytes(), &v)).transpose()
    }

    fn put(&self, rec: &JobRecord) -> Result<(), SchedulerError> {
        let bytes = serde_json::to_vec(rec).map_err(|e| SchedulerError::Corrupt {
            key: rec.id.to_string(),
            problem: format!("does not serialise: {e}"),
        })?;
        self.jobs
            .insert(rec.id.as_str(), bytes)
            .map_err(db_err(format!("write job {}", rec.id)))?;
        Ok(())
    }

    fn flush(&self) -> Result<(), SchedulerError> {
        self.db.flush().map_err(db_err("flush".into()))?;
        Ok(())
    }
}

fn decode(key: &[u8], value: &[u8]) -> Result<JobRecord, SchedulerError> {
    serde_json::from_slice(value).map_err(|e| SchedulerError::Corrupt {
        key: String::from_utf8_lossy(key).into_owned(),
        problem: e.to_string(),
    })
}

/// Why a failed attempt failed, for its record: the error of its log, with what the executor
/// saw.
fn failure_text(outcome: &Outcome, log: &LogSummary) -> String {
    let how = match outcome {
        Outcome::Exited { code } => format!("rr-train exited with code {code}"),
        Outcome::Signalled { signal } => {
            format!(
                "rr-train was killed by signal {signal}{}",
                signal_name(*signal)
            )
        }
        Outcome::Lost { reason } => reason.clone(),
    };
    match &log.error {
        Some(e) => format!("{e} ({how})"),
        None => how,
    }
}

fn signal_name(signal: i32) -> &'static str {
    match signal {
        6 => " (SIGABRT)",
        9 => " (SIGKILL: killed, e.g. by the OOM killer or an operator)",
        11 => " (SIGSEGV: crashed)",
        15 => " (SIGTERM)",
        _ => "",
    }
}

/// Checks that `dir` holds a complete artifact and makes it durable (files and directory
/// fsynced) before the job is recorded as succeeded; `Err` says what is missing.
fn make_artifact_durable(dir: &Path) -> Result<(), String> {
    for name in ["weights.safetensors", "manifest.json"] {
        let p = dir.join(name);
        let f = std::fs::File::open(&p).map_err(|e| {
            format!(
                "rr-train exited 0 but the artifact is incomplete: {} ({e})",
                p.display()
            )
        })?;
        let len = f.metadata().map(|m| m.len()).unwrap_or(0);
        if len == 0 {
            return Err(format!(
                "rr-train exited 0 but the artifact is incomplete: {} is empty",
                p.display()
            ));
        }
        if name == "manifest.json" {
            let mut text = Vec::new();
            (&f).read_to_end(&mut text)
                .map_err(|e| format!("read {}: {e}", p.display()))?;
            serde_json::from_slice::<serde_json::Value>(&text)
                .map_err(|e| format!("rr-train exited 0 but {} is not JSON ({e})", p.display()))?;
        }
        f.sync_all()
            .map_err(|e| format!("fsync {}: {e}", p.display()))?;
    }
    sync_dir(dir).map_err(|e| format!("fsync {}: {}", dir.display(), e.source))?;
    Ok(())
}

/// The end of an attempt's part of the log (from `start`, at most [`LOG_TAIL_BYTES`]).
fn read_tail(log: &Path, start: u64) -> String {
    let Ok(mut f) = std::fs::File::open(log) else {
        return String::new();
    };
    let len = f.metadata().map(|m| m.len()).unwrap_or(0);
    let from = start.max(len.saturating_sub(LOG_TAIL_BYTES));
    if f.seek(SeekFrom::Start(from)).is_err() {
        return String::new();
    }
    let mut bytes = Vec::new();
    let _ = f.read_to_end(&mut bytes);
    String::from_utf8_lossy(&bytes).into_owned()
}

/// What an attempt's log says: its last progress, the checkpoint it resumed from, its error.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LogSummary {
    /// The last `training progress` line.
    pub progress: Option<Progress>,
    /// The step of `resuming from checkpoint step=N`.
    pub resumed_from: Option<u64>,
    /// The error: the `Error:` line of an anyhow exit with its causes, else the last `ERROR`
    /// line or panic.
    pub error: Option<String>,
}

impl LogSummary {
    /// Parses a log (colour escapes are ignored).
    pub fn parse(text: &str) -> Self {
        let text = strip_ansi(text);
        let lines: Vec<&str> = text.lines().collect();
        let mut s = LogSummary::default();
        for line in &lines {
            if line.contains("training progress") {
                let f = fields(line);
                if let (Some(step), Some(steps)) = (
                    f.get("step").and_then(|v| v.parse().ok()),
                    f.get("steps").and_then(|v| v.parse().ok()),
                ) {
                    s.progress = Some(Progress {
                        step,
                        steps,
                        loss: f.get("loss").and_then(|v| v.parse().ok()),
                        samples_per_s: f.get("samples_per_s").and_then(|v| v.parse().ok()),
                    });
                }
            } else if line.contains("resuming from checkpoint") {
                s.resumed_from = fields(line).get("step").and_then(|v| v.parse().ok());
            }
        }
        s.error = error_of(&lines);
        s
    }
}

/// `key=value` pairs of a tracing line.
fn fields(line: &str) -> HashMap<&str, &str> {
    line.split_whitespace()
        .filter_map(|t| t.split_once('='))
        .collect()
}

fn error_of(lines: &[&str]) -> Option<String> {
    if let Some(at) = lines.iter().rposition(|l| l.starts_with("Error: ")) {
        let mut parts = vec![lines[at].trim_start_matches("Error: ").trim().to_string()];
        let mut rest = lines[at + 1..].iter().map(|l| l.trim());
        if rest.by_ref().find(|l| !l.is_empty()) == Some("Caused by:") {
            for l in rest {
                if l.is_empty() || l.starts_with("==") || l.starts_with("Stack backtrace") {
                    break;
                }
                // Several causes are numbered `0: ...`, `1: ...`.
                let l = match l.split_once(": ") {
                    Some((n, msg)) if n.bytes().all(|b| b.is_ascii_digit()) => msg,
                    _ => l,
                };
                parts.push(l.to_string());
            }
        }
        return Some(parts.join(": "));
    }
    if let Some(at) = lines.iter().rposition(|l| l.contains("panicked at")) {
        let mut e = lines[at].trim().to_string();
        if let Some(next) = lines
            .get(at + 1)
            .map(|l| l.trim())
            .filter(|l| !l.is_empty())
        {
            e = format!("{e} {next}");
        }
        return Some(e);
    }
    lines
        .iter()
        .rev()
        .find(|l| l.contains(" ERROR "))
        .map(|l| l.trim().to_string())
}

fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars().peekable();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' && chars.peek() == Some(&'[') {
            chars.next();
            for c in chars.by_ref() {
                if c.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    const DIVERGED: &str = "\
2026-12-18T00:00:01.000Z  INFO training_jobs::train: training progress step=1 steps=4 loss=0.8123 samples_per_s=2.5
2026-12-18T00:00:02.000Z  INFO training_jobs::train: training progress step=2 steps=4 loss=0.61 samples_per_s=2.7
Error: training on snapshot 6d9541e06869

Caused by:
    training diverged at step 3: loss NaN (running mean 0.7000); the last good checkpoint is kept in /j/artifact/checkpoint; lower --lr or check the dataset
";

    #[test]
    fn progress_and_error_are_read_from_the_log() {
        let s = LogSummary::parse(DIVERGED);
        assert_eq!(
            s.progress,
            Some(Progress {
                step: 2,
                steps: 4,
                loss: Some(0.61),
                samples_per_s: Some(2.7)
            })
        );
        assert_eq!(
            s.error.as_deref(),
            Some(
                "training on snapshot 6d9541e06869: training diverged at step 3: loss NaN (running mean 0.7000); the last good checkpoint is kept in /j/artifact/checkpoint; lower --lr or check the dataset"
            )
        );
        assert_eq!(s.resumed_from, None);
    }

    #[test]
    fn colour_escapes_numbered_causes_and_panics_are_understood() {
        let coloured = "\u{1b}[2m2026\u{1b}[0m \u{1b}[32m INFO\u{1b}[0m \u{1b}[2mtraining_jobs::train\u{1b}[0m\u{1b}[2m:\u{1b}[0m resuming from checkpoint \u{1b}[3mstep\u{1b}[0m\u{1b}[2m=\u{1b}[0m6\n";
        assert_eq!(LogSummary::parse(coloured).resumed_from, Some(6));
        let multi = "Error: a\n\nCaused by:\n    0: b\n    1: c\n";
        assert_eq!(LogSummary::parse(multi).error.as_deref(), Some("a: b: c"));
        let panic = "x\nthread 'main' panicked at src/x.rs:3:5:\nindex out of bounds\nnote: run with RUST_BACKTRACE=1\n";
        assert_eq!(
            LogSummary::parse(panic).error.as_deref(),
            Some("thread 'main' panicked at src/x.rs:3:5: index out of bounds")
        );
        assert_eq!(LogSummary::parse("all good\n").error, None);
    }

    #[test]
    fn failure_text_names_the_log_error_and_the_exit() {
        let s = LogSummary::parse(DIVERGED);
        let t = failure_text(&Outcome::Exited { code: 1 }, &s);
        assert!(
            t.contains("loss NaN") && t.ends_with("(rr-train exited with code 1)"),
            "{t}"
        );
        let t = failure_text(&Outcome::Signalled { signal: 9 }, &LogSummary::default());
        assert!(
            t.starts_with("rr-train was killed by signal 9 (SIGKILL"),
            "{t}"
        );
    }

    #[test]
    fn job_ids_parse_and_order_by_number() {
        let id = JobId::from_number(42);
        assert_eq!(id.as_str(), "job-000042");
        assert_eq!(id.number(), 42);
        assert_eq!(JobId::parse("job-000042").unwrap(), id);
        assert_eq!(JobId::from_number(1_234_567).number(), 1_234_567);
        for bad in ["job-", "job-12a", "42", "job-000042 "] {
            let e = JobId::parse(bad).unwrap_err().to_string();
            assert!(e.contains("job-000001"), "{e}");
        }
    }

    #[test]
    fn bad_specs_are_refused_with_the_reason() {
        let ok = JobSpec::new(
            "/data".into(),
            "abc",
            Trigger::Snapshot { id: "abc".into() },
        );
        ok.validate().unwrap();
        let check = |f: &dyn Fn(&mut JobSpec), want: &str| {
            let mut s = ok.clone();
            f(&mut s);
            let e = s.validate().unwrap_err().to_string();
            assert!(e.contains(want), "{e} lacks {want}");
        };
        check(&|s| s.snapshot = String::new(), "snapshot id");
        check(&|s| s.snapshot = "a b".into(), "snapshot id");
        check(&|s| s.dataset_root = "data".into(), "absolute");
        check(&|s| s.steps = 0, "at least 1");
        check(&|s| s.max_lr = Some(f64::NAN), "positive");
        check(&|s| s.max_lr = Some(-1.0), "positive");
        check(&|s| s.device = Some("tpu".into()), "cpu, cuda or auto");
        check(
            &|s| s.trigger = Trigger::Snapshot { id: "other".into() },
            "trigger names snapshot other",
        );
    }
}
