//! Executors: what runs one attempt of a training job for the [`crate::scheduler`].
//!
//! One interface, [`Executor`], two implementations:
//!
//! - [`LocalExecutor`] (the default) runs `rr-train fit` as a child process of the hub, its
//!   stdout and stderr appended to the job's `log.txt`;
//! - [`KubernetesExecutor`] submits the same `rr-train fit` as a Kubernetes `batch/v1` Job
//!   rendered from `deploy/kubernetes/train-job.yaml`, polls it, copies its pod's log into the
//!   same `log.txt`, and deletes it on cancel (see `deploy/kubernetes/README.md`).
//!
//! Both run the same command line ([`rr_train_args`]) and report an attempt's end as an
//! [`Outcome`]; the scheduler decides from the outcome, the log and the artifact directory
//! whether the job succeeded, is retried or failed.

pub mod kubernetes;
pub mod local;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::scheduler::{JobId, JobSpec};

pub use kubernetes::{KubernetesConfig, KubernetesExecutor};
pub use local::LocalExecutor;

/// Where an executor keeps one running attempt; stored in the job record so a restarted hub
/// can ask the executor about it again ([`Executor::reattach`]).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExecutorRef {
    /// The [`Executor::name`] of the executor that started the attempt.
    pub executor: String,
    /// The attempt's handle there: the child's pid (local) or the Job's name (Kubernetes).
    pub handle: String,
    /// The job's log file.
    pub log: PathBuf,
    /// Byte offset in `log` where this attempt's own output (the trainer's) begins.
    pub log_start: u64,
}

/// How an attempt ended, as the executor saw it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Outcome {
    /// The trainer exited with this status code (0: it says it succeeded).
    Exited {
        /// The exit code.
        code: i32,
    },
    /// The trainer was killed by this signal (a crash, the OOM killer, an operator's kill -9).
    Signalled {
        /// The signal number.
        signal: i32,
    },
    /// The executor lost the attempt or could not run it (no exit status exists).
    Lost {
        /// What happened, for the job record.
        reason: String,
    },
}

impl Outcome {
    /// True for a trainer that exited with status 0.
    pub fn exited_cleanly(&self) -> bool {
        matches!(self, Outcome::Exited { code: 0 })
    }
}

/// One attempt to start: the job, its spec, and where its artifact and log go (on the hub).
#[derive(Debug, Clone, Copy)]
pub struct AttemptRun<'a> {
    /// The job.
    pub job: &'a JobId,
    /// The attempt's number, from 1.
    pub attempt: u32,
    /// What to train.
    pub spec: &'a JobSpec,
    /// The artifact directory (`<jobs_dir>/<id>/artifact`; its `checkpoint/` makes a rerun
    /// resume).
    pub artifact_dir: &'a Path,
    /// The job's log (`<jobs_dir>/<id>/log.txt`), appended to by every attempt.
    pub log: &'a Path,
}

/// Why an executor could not start, poll or stop an attempt.
#[derive(Debug, thiserror::Error)]
pub enum ExecutorError {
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
    /// The `rr-train` binary is not where the local executor was told to find it.
    #[error(
        "rr-train not found at {}; build it (`cargo build -p rr-training-jobs --bins`, or install it beside rr-hub) or configure its path",
        path.display()
    )]
    MissingTrainer {
        /// Where it was looked for.
        path: PathBuf,
    },
    /// A path cannot be passed on (not UTF-8, or outside the volume the pod mounts).
    #[error("path {}: {problem}", path.display())]
    Path {
        /// The path.
        path: PathBuf,
        /// What is wrong and what to do.
        problem: String,
    },
    /// The Kubernetes API answered with an error status.
    #[error("Kubernetes API {method} {url}: HTTP {status}: {message}{hint}")]
    Api {
        /// The request's method.
        method: &'static str,
        /// The request's URL.
        url: String,
        /// The HTTP status.
        status: u16,
        /// The API's message (its `Status.message`, else the body's start).
        message: String,
        /// What to do about this status, when known.
        hint: &'static str,
    },
    /// The Kubernetes API could not be reached or its answer not read.
    #[error("Kubernetes API {method} {url}: {problem}")]
    Transport {
        /// The request's method.
        method: &'static str,
        /// The request's URL.
        url: String,
        /// What failed.
        problem: String,
    },
    /// The Job template could not be read or rendered.
    #[error("Job template {}: {problem}", path.display())]
    Template {
        /// The template file.
        path: PathBuf,
        /// What is wrong and what to do.
        problem: String,
    },
    /// The executor's configuration is unusable.
    #[error("executor configuration: {0}")]
    Config(String),
}

impl ExecutorError {
    pub(crate) fn io(action: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.to_path_buf();
        move |source| ExecutorError::Io {
            action,
            path,
            source,
        }
    }
}

/// Runs attempts of training jobs. Implementations keep whatever they need to find an attempt
/// again in its [`ExecutorRef`], and must be safe to call from the scheduler's tick thread and
/// the operator's threads at once.
pub trait Executor: Send + Sync {
    /// A short name recorded with every attempt (`local`, `kubernetes`).
    fn name(&self) -> &str;

    /// Starts one attempt; returns once it is submitted (never waits for it to finish).
    fn start(&self, run: &AttemptRun<'_>) -> Result<ExecutorRef, ExecutorError>;

    /// Whether the attempt has ended (and how); `Ok(None)` while it runs. May append the
    /// attempt's new output to its log.
    fn poll(&self, attempt: &ExecutorRef) -> Result<Option<Outcome>, ExecutorError>;

    /// Stops the attempt and releases what it holds; an attempt already gone is not an error.
    fn kill(&self, attempt: &ExecutorRef) -> Result<(), ExecutorError>;

    /// After a hub restart: whether this executor can still follow `attempt` with
    /// [`Executor::poll`]. When it cannot, it must make sure the attempt no longer runs (so a
    /// rerun never shares its output directory with it) and return false.
    fn reattach(&self, attempt: &ExecutorRef) -> bool;

    /// Whether an attempt keeps running, and can be followed again, when the hub stops (a
    /// Kubernetes Job does; a child process does not).
    fn outlives_hub(&self) -> bool {
        false
    }
}

/// `rr-train`'s command line (without the program) for `spec`, with the dataset store, the
/// feature cache and the output directory as the trainer will see them: `map` turns a hub path
/// into the trainer's (the identity for the local executor, the volume's mount for Kubernetes).
pub fn rr_train_args(
    spec: &JobSpec,
    out: &Path,
    map: &dyn Fn(&Path) -> Result<String, ExecutorError>,
) -> Result<Vec<String>, ExecutorError> {
    let mut a: Vec<String> = vec!["fit".into(), "--root".into(), map(&spec.dataset_root)?];
    let mut push = |k: &str, v: String| {
        a.push(k.into());
        a.push(v);
    };
    push("--snapshot", spec.snapshot.clone());
    push("--preset", spec.preset.clone());
    push("--steps", spec.steps.to_string());
    push("--batch-size", spec.batch_size.to_string());
    push("--seed", spec.seed.to_string());
    push("--max-val-samples", spec.max_val_samples.to_string());
    if let Some(n) = spec.max_train_samples {
        push("--max-train-samples", n.to_string());
    }
    if let Some(lr) = spec.max_lr {
        // rr-train's peak learning rate of the one-cycle schedule is `--lr`.
        push("--lr", format!("{lr:e}"));
    }
    if let Some(t) = spec.threads {
        push("--threads", t.to_string());
    }
    if let Some(n) = spec.checkpoint_every {
        push("--checkpoint-every", n.to_string());
    }
    if let Some(d) = &spec.device {
        push("--device", d.clone());
    }
    if let Some(c) = &spec.feature_cache {
        let c = map(c)?;
        push("--feature-cache", c);
    }
    let out = map(out)?;
    push("--out", out);
    Ok(a)
}

/// A path as UTF-8 text, or a clear error (a command line and a JSON manifest need text).
pub(crate) fn utf8(path: &Path) -> Result<String, ExecutorError> {
    path.to_str()
        .map(str::to_string)
        .ok_or_else(|| ExecutorError::Path {
            path: path.to_path_buf(),
            problem: "is not valid UTF-8; use a UTF-8 path for datasets and the jobs directory"
                .into(),
        })
}

/// Opens an attempt's log for appending, writes its header line, and returns the file and the
/// offset where the attempt's own output begins.
pub(crate) fn open_log_with_header(
    log: &std::path::Path,
    header: &str,
) -> Result<(std::fs::File, u64), ExecutorError> {
    use std::io::Write;
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .map_err(ExecutorError::io("open the job log", log))?;
    file.write_all(header.as_bytes())
        .and_then(|()| file.flush())
        .map_err(ExecutorError::io("write the job log", log))?;
    let start = file
        .metadata()
        .map_err(ExecutorError::io("read the size of the job log", log))?
        .len();
    Ok((file, start))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::scheduler::Trigger;

    #[test]
    fn the_command_line_carries_every_setting_of_the_spec() {
        let mut spec = JobSpec::new(
            "/data/datasets".into(),
            "abc123",
            Trigger::Snapshot {
                id: "abc123".into(),
            },
        );
        spec.steps = 40;
        spec.batch_size = 2;
        spec.seed = 7;
        spec.max_val_samples = 3;
        spec.max_lr = Some(1e30);
        spec.threads = Some(2);
        spec.checkpoint_every = Some(5);
        spec.feature_cache = Some("/data/cache".into());
        let args =
            rr_train_args(&spec, Path::new("/jobs/job-000001/artifact"), &|p| utf8(p)).unwrap();
        assert_eq!(
            args.join(" "),
            "fit --root /data/datasets --snapshot abc123 --preset cpu --steps 40 --batch-size 2 \
             --seed 7 --max-val-samples 3 --lr 1e30 --threads 2 --checkpoint-every 5 \
             --feature-cache /data/cache --out /jobs/job-000001/artifact"
        );
        // The learning rate round-trips through its text exactly.
        spec.max_lr = Some(3.0e-4);
        let args = rr_train_args(&spec, Path::new("/o"), &|p| utf8(p)).unwrap();
        let lr = &args[args.iter().position(|a| a == "--lr").unwrap() + 1];
        assert_eq!(lr.parse::<f64>().unwrap(), 3.0e-4);
    }

    #[test]
    fn only_a_clean_exit_counts_as_clean() {
        assert!(Outcome::Exited { code: 0 }.exited_cleanly());
        assert!(!Outcome::Exited { code: 1 }.exited_cleanly());
        assert!(!Outcome::Signalled { signal: 9 }.exited_cleanly());
        assert!(
            !Outcome::Lost {
                reason: "gone".into()
            }
            .exited_cleanly()
        );
    }
}
