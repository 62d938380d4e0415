//! The local executor: each attempt is `rr-train fit ...` as a child process of the hub, with
//! `RUST_LOG=info`, its stdout and stderr appended to the job's `log.txt`.
//!
//! The child runs in its own process group, so a Ctrl-C meant for the hub's terminal does not
//! kill the training too; [`crate::scheduler::Scheduler::shutdown`] stops the children of a
//! hub that stops cleanly. A child outlives a hub that dies (`kill -9`, power aside): it is
//! reparented and keeps writing to its output directory, and the restarted hub cannot get its
//! exit status. [`Executor::reattach`] therefore finds such an orphan by its pid and its
//! command line (the job's directory is in its `--out`), kills it, and answers false, so the
//! scheduler requeues the job and the rerun resumes from the checkpoint alone in its directory.

use std::collections::HashMap;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, PoisonError};
use std::time::{Duration, Instant};

use super::{AttemptRun, Executor, ExecutorError, ExecutorRef, Outcome, rr_train_args, utf8};

/// The name recorded with attempts this executor starts.
pub const LOCAL: &str = "local";

/// Runs attempts as `rr-train` child processes (see the module documentation).
#[derive(Debug)]
pub struct LocalExecutor {
    rr_train: PathBuf,
    children: Mutex<HashMap<String, Child>>,
}

impl LocalExecutor {
    /// An executor running the `rr-train` at `rr_train`; refuses a path that is no file.
    pub fn new(rr_train: PathBuf) -> Result<Self, ExecutorError> {
        if !rr_train.is_file() {
            return Err(ExecutorError::MissingTrainer { path: rr_train });
        }
        Ok(LocalExecutor {
            rr_train,
            children: Mutex::default(),
        })
    }

    /// The default: the `rr-train` installed next to the running executable (`rr-hub`).
    pub fn beside_current_exe() -> Result<Self, ExecutorError> {
        let exe = std::env::current_exe().map_err(|e| {
            ExecutorError::Config(format!(
                "cannot find the running executable to look for rr-train beside it ({e}); configure rr-train's path"
            ))
        })?;
        Self::new(exe.with_file_name("rr-train"))
    }

    /// The `rr-train` this executor runs.
    pub fn rr_train(&self) -> &Path {
        &self.rr_train
    }

    fn children(&self) -> std::sync::MutexGuard<'_, HashMap<String, Child>> {
        self.children.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

impl Executor for LocalExecutor {
    fn name(&self) -> &str {
        LOCAL
    }

    fn start(&self, run: &AttemptRun<'_>) -> Result<ExecutorRef, ExecutorError> {
        if !self.rr_train.is_file() {
            return Err(ExecutorError::MissingTrainer {
                path: self.rr_train.clone(),
            });
        }
        let args = rr_train_args(run.spec, run.artifact_dir, &|p| utf8(p))?;
        if let Some(job_dir) = run.log.parent() {
            kill_strays(job_dir);
        }
        let header = format!(
            "== rr-hub {} attempt {} (local) at unix ms {}: {} {}\n",
            run.job,
            run.attempt,
            crate::fsutil::now_unix_ms(),
            self.rr_train.display(),
            args.join(" ")
        );
        let (log, log_start) = super::open_log_with_header(run.log, &header)?;
        let stdout = log
            .try_clone()
            .map_err(ExecutorError::io("share the job log", run.log))?;
        let child = Command::new(&self.rr_train)
            .args(&args)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(stdout)
            .stderr(log)
            .process_group(0)
            .spawn()
            .map_err(ExecutorError::io("start", &self.rr_train))?;
        let handle = child.id().to_string();
        tracing::info!(job = %run.job, attempt = run.attempt, pid = child.id(), "started rr-train");
        self.children().insert(handle.clone(), child);
        Ok(ExecutorRef {
            executor: LOCAL.into(),
            handle,
            log: run.log.to_path_buf(),
            log_start,
        })
    }

    fn poll(&self, attempt: &ExecutorRef) -> Result<Option<Outcome>, ExecutorError> {
        let mut children = self.children();
        let Some(child) = children.get_mut(&attempt.handle) else {
            return Ok(Some(Outcome::Lost {
                reason: format!(
                    "process {} was not started by this hub process, so its exit status is unknown",
                    attempt.handle
                ),
            }));
        };
        let status = child
            .try_wait()
            .map_err(ExecutorError::io("wait for rr-train", &self.rr_train))?;
        let Some(status) = status else {
            return Ok(None);
        };
        children.remove(&attempt.handle);
        Ok(Some(match (status.code(), status.signal()) {
            (Some(code), _) => Outcome::Exited { code },
            (None, Some(signal)) => Outcome::Signalled { signal },
            (None, None) => Outcome::Lost {
                reason: format!("rr-train ended with status {status} (neither code nor signal)"),
            },
        }))
    }

    fn kill(&self, attempt: &ExecutorRef) -> Result<(), ExecutorError> {
        let child = self.children().remove(&attempt.handle);
        match child {
            Some(mut child) => {
                // An already exited child makes kill fail; waiting reaps it either way.
                let _ = child.kill();
                child
                    .wait()
                    .map_err(ExecutorError::io("wait for rr-train", &self.rr_train))?;
            }
            None => {
                kill_orphan(attempt);
            }
        }
        Ok(())
    }

    fn reattach(&self, attempt: &ExecutorRef) -> bool {
        if self.children().contains_key(&attempt.handle) {
            return true;
        }
        kill_orphan(attempt);
        false
    }
}

/// Kills the attempt's process if it still runs as an orphan: the pid must still be an
/// `rr-train` whose command line names the job's directory (a reused pid is left alone).
/// Returns whether it killed one.
fn kill_orphan(attempt: &ExecutorRef) -> bool {
    let Ok(raw) = attempt.handle.parse::<i32>() else {
        return false;
    };
    let Some(job_dir) = attempt.log.parent().and_then(Path::to_str) else {
        return false;
    };
    is_trainer_of(raw, job_dir) && kill_and_wait(raw, job_dir)
}

/// Kills every `rr-train` still running on `job_dir`: one whose start a hub could not record
/// before it died must not share the directory with the attempt about to start. Returns how
/// many it killed.
fn kill_strays(job_dir: &Path) -> usize {
    let (Some(dir), Ok(entries)) = (job_dir.to_str(), std::fs::read_dir("/proc")) else {
        return 0;
    };
    entries
        .flatten()
        .filter_map(|e| e.file_name().to_str().and_then(|n| n.parse::<i32>().ok()))
        .filter(|pid| is_trainer_of(*pid, dir) && kill_and_wait(*pid, dir))
        .count()
}

fn kill_and_wait(raw: i32, job_dir: &str) -> bool {
    let Some(pid) = rustix::process::Pid::from_raw(raw) else {
        return false;
    };
    if let Err(e) = rustix::process::kill_process(pid, rustix::process::Signal::KILL) {
        tracing::warn!(pid = raw, error = %e, "cannot kill the orphaned rr-train");
        return false;
    }
    tracing::warn!(
        pid = raw,
        job_dir,
        "killed an rr-train left running by an earlier hub"
    );
    // Wait (bounded) until it is gone (a zombie at most), so the rerun never overlaps it; its
    // command line vanishes before its threads have all exited, so the state is what counts.
    let deadline = Instant::now() + Duration::from_secs(10);
    while is_running(raw) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    true
}

/// Whether `pid` exists and is not a zombie.
fn is_running(pid: i32) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    // The state follows the parenthesised command name, which may itself hold ") ".
    let state = stat
        .rsplit_once(") ")
        .and_then(|(_, rest)| rest.chars().next());
    !matches!(state, Some('Z' | 'X') | None)
}

/// Whether `pid` is a live (not zombie) `rr-train` whose arguments mention `job_dir`.
fn is_trainer_of(pid: i32, job_dir: &str) -> bool {
    if !is_running(pid) {
        return false;
    }
    let Ok(cmdline) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
        return false;
    };
    let mut args = cmdline
        .split(|b| *b == 0)
        .map(|a| String::from_utf8_lossy(a).into_owned());
    let is_rr_train = args
        .next()
        .is_some_and(|a0| Path::new(&a0).file_name().is_some_and(|n| n == "rr-train"));
    let inside = format!("{job_dir}/");
    is_rr_train && args.any(|a| a.starts_with(&inside))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_trainer_is_refused_with_how_to_build_it() {
        let e = LocalExecutor::new("/nonexistent/rr-train".into()).unwrap_err();
        let text = e.to_string();
        assert!(text.contains("/nonexistent/rr-train"), "{text}");
        assert!(
            text.contains("cargo build -p rr-training-jobs --bins"),
            "{text}"
        );
    }

    #[test]
    fn a_process_that_is_no_trainer_of_the_job_is_never_killed() {
        // This test process is alive but is not rr-train: it must not count as the orphan.
        let me = std::process::id() as i32;
        assert!(!is_trainer_of(me, "/"));
        let r = ExecutorRef {
            executor: LOCAL.into(),
            handle: me.to_string(),
            log: "/tmp/job-000001/log.txt".into(),
            log_start: 0,
        };
        assert!(!kill_orphan(&r));
        // A pid that cannot exist.
        assert!(!is_trainer_of(i32::MAX, "/"));
    }
}
