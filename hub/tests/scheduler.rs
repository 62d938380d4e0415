//! The retraining scheduler with the real `rr-train` (a job that succeeds, one that diverges,
//! one whose child is killed, a restart with a job running, deduplication) and the Kubernetes
//! executor against a fake Kubernetes API server on 127.0.0.1.
//!
//! `rr-train` must be built beside `rr-hub` first: `cargo build -p rr-training-jobs --bins`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use hub::executor::{Executor, KubernetesConfig, KubernetesExecutor, LocalExecutor, Outcome};
use hub::scheduler::{
    AttemptEnd, JobEvent, JobId, JobRecord, JobSpec, JobStatus, Scheduler, SchedulerConfig, Trigger,
};
use serde_json::{Value, json};

// ---------------------------------------------------------------------------------------------
// The real rr-train on a small snapshot.

/// `rr-train`, built into the same directory as `rr-hub`.
fn rr_train() -> PathBuf {
    let p = Path::new(env!("CARGO_BIN_EXE_rr-hub")).with_file_name("rr-train");
    assert!(
        p.is_file(),
        "{} is missing: build it first with `cargo build -p rr-training-jobs --bins` (the same profile as these tests), then rerun",
        p.display()
    );
    p
}

/// The small snapshot of the training job's own tests (a 4 s `cpu` drive), shared rather than
/// copied: one per test binary, rebuilt in a fixed directory on every run.
#[path = "../../training_jobs/tests/common/mod.rs"]
mod training_data;

struct Dataset {
    root: PathBuf,
    id: String,
    feature_cache: PathBuf,
}

fn dataset() -> &'static Dataset {
    static DATASET: OnceLock<Dataset> = OnceLock::new();
    DATASET.get_or_init(|| {
        let d = training_data::dataset("hub-scheduler");
        Dataset {
            root: d.root.clone(),
            id: d.id.clone(),
            feature_cache: Path::new(env!("CARGO_TARGET_TMPDIR")).join("hub-scheduler-features"),
        }
    })
}

/// A cheap job on the test snapshot: `steps` steps of 2 samples drawn from 4, one thread.
fn spec(steps: u64, trigger: Trigger) -> JobSpec {
    let d = dataset();
    let mut s = JobSpec::new(d.root.clone(), &d.id, trigger);
    s.steps = steps;
    s.batch_size = 2;
    s.max_train_samples = Some(4);
    s.max_val_samples = 0;
    s.threads = Some(1);
    s.device = Some("cpu".into());
    s.feature_cache = Some(d.feature_cache.clone());
    s
}

fn operator() -> Trigger {
    Trigger::Operator {
        actor: "test".into(),
        reason: "scheduler test".into(),
    }
}

fn config(max_attempts: u32) -> SchedulerConfig {
    SchedulerConfig {
        max_attempts,
        max_concurrent: 1,
        retry_backoff: Duration::ZERO,
        poll_error_limit: 3,
    }
}

/// Opens through the registry's opener, which waits for a just-dropped handle's lock (sled
/// releases it from its flusher thread, after the drop returns).
fn open_db(dir: &Path) -> sled::Db {
    model_registry::sled_open::open_after_crash(&dir.join("db"))
        .unwrap()
        .0
}

fn local(db: &sled::Db, dir: &Path, cfg: SchedulerConfig) -> Scheduler {
    let exec: Arc<dyn Executor> = Arc::new(LocalExecutor::new(rr_train()).unwrap());
    Scheduler::open(db, dir.join("jobs"), exec, cfg).unwrap()
}

/// Ticks every 100 ms until `done` holds for the job (or panics with its log after `limit`).
fn tick_until(
    s: &Scheduler,
    id: &JobId,
    limit: Duration,
    events: &mut Vec<JobEvent>,
    done: impl Fn(&JobRecord) -> bool,
) -> JobRecord {
    let until = Instant::now() + limit;
    loop {
        events.extend(s.tick().unwrap());
        let rec = s.get(id).unwrap().unwrap();
        if done(&rec) {
            return rec;
        }
        if Instant::now() > until {
            let log = std::fs::read_to_string(s.log_path(id)).unwrap_or_default();
            panic!("job {id} did not get there in {limit:?}: {rec:#?}\nlog:\n{log}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn running_pid(rec: &JobRecord) -> i32 {
    match &rec.status {
        JobStatus::Running { executor_ref, .. } => executor_ref.handle.parse().unwrap(),
        other => panic!("not running: {other:?}"),
    }
}

fn checkpointed(s: &Scheduler, id: &JobId) -> bool {
    s.artifact_dir(id)
        .join("checkpoint/progress.json")
        .is_file()
}

/// Whether `pid` is a live (not zombie) process.
fn alive(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| s.rsplit_once(") ").and_then(|(_, r)| r.chars().next()))
        .is_some_and(|state| state != 'Z' && state != 'X')
}

#[test]
fn a_job_succeeds_with_its_progress_recorded() {
    let tmp = tempfile::tempdir().unwrap();
    let db = open_db(tmp.path());
    let s = local(&db, tmp.path(), config(3));
    let id = s.submit(spec(4, operator())).unwrap();
    assert_eq!(id.as_str(), "job-000001");
    let mut events = Vec::new();
    let rec = tick_until(&s, &id, Duration::from_secs(150), &mut events, |r| {
        r.status.is_finished()
    });
    let JobStatus::Succeeded { artifact_dir, .. } = &rec.status else {
        panic!("{rec:#?}");
    };
    assert_eq!(artifact_dir, &s.artifact_dir(&id));
    let manifest: Value =
        serde_json::from_slice(&std::fs::read(artifact_dir.join("manifest.json")).unwrap())
            .unwrap();
    assert_eq!(manifest["training"]["steps"], 4);
    assert_eq!(
        manifest["training"]["dataset_snapshot"],
        dataset().id.as_str()
    );
    assert!(artifact_dir.join("weights.safetensors").is_file());
    // Progress: the last line, 4 of 4 steps, with a finite loss, reached through Progress events.
    let p = rec.progress.clone().unwrap();
    assert_eq!((p.step, p.steps), (4, 4));
    assert!(
        p.loss.unwrap().is_finite() && p.loss.unwrap() > 0.0,
        "{p:?}"
    );
    assert!(p.samples_per_s.unwrap() > 0.0);
    let progress_events: Vec<u64> = events
        .iter()
        .filter_map(|e| match e {
            JobEvent::Progress { progress, .. } => Some(progress.step),
            _ => None,
        })
        .collect();
    assert_eq!(progress_events.last(), Some(&4), "{events:?}");
    assert!(matches!(
        events.first(),
        Some(JobEvent::Started { attempt: 1, .. })
    ));
    assert!(matches!(events.last(), Some(JobEvent::Succeeded { .. })));
    let log = std::fs::read_to_string(s.log_path(&id)).unwrap();
    assert_eq!(rec.attempts.len(), 1, "{rec:#?}\nlog:\n{log}");
    assert_eq!(rec.attempts[0].outcome, Some(Outcome::Exited { code: 0 }));
    assert_eq!(rec.attempts[0].end, Some(AttemptEnd::Finished));
    assert!(log.contains("training progress step=4 steps=4"), "{log}");
    assert!(log.contains("succeeded, artifact"), "{log}");
    // A finished job cannot be cancelled.
    let e = s.cancel(&id).unwrap_err().to_string();
    assert!(e.contains("succeeded already"), "{e}");
}

#[test]
fn a_diverging_job_fails_after_max_attempts_with_the_nan_error() {
    let tmp = tempfile::tempdir().unwrap();
    let db = open_db(tmp.path());
    let s = local(&db, tmp.path(), config(2));
    let mut sp = spec(6, operator());
    // AdamW moves every weight by about the learning rate per step: at 1e30 the second
    // forward pass overflows and rr-train stops on the non-finite loss.
    sp.max_lr = Some(1e30);
    let id = s.submit(sp).unwrap();
    let mut events = Vec::new();
    let rec = tick_until(&s, &id, Duration::from_secs(150), &mut events, |r| {
        r.status.is_finished()
    });
    let JobStatus::Failed {
        attempts, error, ..
    } = &rec.status
    else {
        panic!("{rec:#?}");
    };
    assert_eq!(*attempts, 2);
    assert!(error.contains("training diverged at step"), "{error}");
    assert!(error.contains("loss NaN"), "{error}");
    assert!(error.contains("exited with code 1"), "{error}");
    assert_eq!(rec.attempts.len(), 2);
    for a in &rec.attempts {
        assert_eq!(a.outcome, Some(Outcome::Exited { code: 1 }));
        assert!(a.error.as_ref().unwrap().contains("diverged"));
    }
    let retries = events
        .iter()
        .filter(|e| matches!(e, JobEvent::Retrying { attempt: 1, .. }))
        .count();
    assert_eq!(retries, 1, "{events:?}");
    assert!(matches!(
        events.last(),
        Some(JobEvent::Failed { attempts: 2, .. })
    ));
    // No artifact was written.
    assert!(!s.artifact_dir(&id).join("weights.safetensors").exists());
}

#[test]
fn a_killed_child_is_retried_and_the_retry_resumes_from_its_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let db = open_db(tmp.path());
    let s = local(&db, tmp.path(), config(3));
    let mut sp = spec(24, operator());
    sp.checkpoint_every = Some(2);
    let id = s.submit(sp).unwrap();
    let mut events = Vec::new();
    let rec = tick_until(&s, &id, Duration::from_secs(120), &mut events, |r| {
        r.progress.as_ref().is_some_and(|p| p.step >= 3) && checkpointed(&s, &id)
    });
    let pid = running_pid(&rec);
    let pid_t = rustix::process::Pid::from_raw(pid).unwrap();
    rustix::process::kill_process(pid_t, rustix::process::Signal::KILL).unwrap();
    let rec = tick_until(&s, &id, Duration::from_secs(150), &mut events, |r| {
        r.status.is_finished()
    });
    assert!(
        matches!(rec.status, JobStatus::Succeeded { .. }),
        "{rec:#?}"
    );
    assert_eq!(rec.attempts.len(), 2);
    let first = &rec.attempts[0];
    assert_eq!(first.outcome, Some(Outcome::Signalled { signal: 9 }));
    assert!(
        first.error.as_ref().unwrap().contains("signal 9"),
        "{first:?}"
    );
    let resumed = rec.attempts[1].resumed_from_step.unwrap();
    assert!(resumed >= 2 && resumed % 2 == 0, "{rec:#?}");
    assert!(
        events
            .iter()
            .any(|e| matches!(e, JobEvent::Retrying { attempt: 1, .. }))
    );
    let manifest: Value =
        serde_json::from_slice(&std::fs::read(s.artifact_dir(&id).join("manifest.json")).unwrap())
            .unwrap();
    assert_eq!(manifest["training"]["steps"], 24);
    // The resumed run's progress lines continue from the checkpoint, not from 1.
    let log = std::fs::read_to_string(s.log_path(&id)).unwrap();
    let second = &log[log.rfind("attempt 2 (local)").unwrap()..];
    assert!(!second.contains("training progress step=1 "), "{second}");
    assert!(second.contains("resuming from checkpoint"), "{second}");
}

#[test]
fn the_queue_survives_a_restart_and_a_running_job_is_requeued_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, pid) = {
        let db = open_db(tmp.path());
        let s = local(&db, tmp.path(), config(1));
        let mut sp = spec(16, operator());
        sp.checkpoint_every = Some(2);
        let a = s.submit(sp).unwrap();
        let b = s
            .submit(spec(
                4,
                Trigger::Snapshot {
                    id: dataset().id.clone(),
                },
            ))
            .unwrap();
        let mut events = Vec::new();
        let rec = tick_until(&s, &a, Duration::from_secs(120), &mut events, |r| {
            r.progress.as_ref().is_some_and(|p| p.step >= 3) && checkpointed(&s, &a)
        });
        // The hub "dies": the scheduler and its executor go away without a shutdown, and the
        // child keeps running.
        (a, b, running_pid(&rec))
    };
    assert!(alive(pid), "the orphaned rr-train should still run");
    let db = open_db(tmp.path());
    let s = local(&db, tmp.path(), config(1));
    // Reopening killed the orphan and requeued its job, without counting the attempt.
    assert!(!alive(pid), "the orphaned rr-train {pid} was not stopped");
    let rec = s.get(&a).unwrap().unwrap();
    assert_eq!(rec.status, JobStatus::Queued, "{rec:#?}");
    assert_eq!(rec.attempts.len(), 1);
    assert_eq!(rec.attempts[0].end, Some(AttemptEnd::Interrupted));
    assert!(
        rec.attempts[0]
            .error
            .as_ref()
            .unwrap()
            .contains("hub stopped")
    );
    assert_eq!(rec.counted_attempts(), 0);
    // The rest of the queue is there, in order, and the id counter goes on.
    let list = s.list().unwrap();
    assert_eq!(
        list.iter().map(|r| r.id.as_str()).collect::<Vec<_>>(),
        ["job-000001", "job-000002"]
    );
    assert_eq!(list[1].status, JobStatus::Queued);
    // A restart seeing the same snapshot again does not queue it twice.
    assert_eq!(
        s.submit(spec(
            4,
            Trigger::Snapshot {
                id: dataset().id.clone()
            }
        ))
        .unwrap(),
        b
    );
    let c = s.submit(spec(4, operator())).unwrap();
    assert_eq!(c.as_str(), "job-000003");
    s.cancel(&b).unwrap();
    s.cancel(&c).unwrap();
    // With max_attempts 1 the interrupted attempt left the job its one counted attempt.
    let mut events = Vec::new();
    let rec = tick_until(&s, &a, Duration::from_secs(150), &mut events, |r| {
        r.status.is_finished()
    });
    assert!(
        matches!(rec.status, JobStatus::Succeeded { .. }),
        "{rec:#?}"
    );
    assert_eq!(rec.attempts.len(), 2);
    assert!(rec.attempts[1].resumed_from_step.unwrap() >= 2, "{rec:#?}");
}

#[test]
fn a_trainer_left_on_the_job_directory_is_stopped_before_an_attempt_starts() {
    // A hub that died between starting rr-train and recording it leaves a trainer no record
    // names; the next attempt must not share the directory with it.
    let tmp = tempfile::tempdir().unwrap();
    let db = open_db(tmp.path());
    let s = local(&db, tmp.path(), config(3));
    let d = dataset();
    let id = JobId::from_number(1);
    std::fs::create_dir_all(s.job_dir(&id)).unwrap();
    let mut stray = std::process::Command::new(rr_train())
        .args(["fit", "--root"])
        .arg(&d.root)
        .args([
            "--snapshot",
            &d.id,
            "--steps",
            "1000",
            "--device",
            "cpu",
            "--out",
        ])
        .arg(s.artifact_dir(&id))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    assert_eq!(s.submit(spec(4, operator())).unwrap(), id);
    let events = s.tick().unwrap();
    assert!(
        matches!(events[..], [JobEvent::Started { .. }]),
        "{events:?}"
    );
    let status = stray.wait().unwrap();
    assert_eq!(
        std::os::unix::process::ExitStatusExt::signal(&status),
        Some(9)
    );
    s.cancel(&id).unwrap();
}

#[test]
fn snapshot_triggers_are_deduplicated_and_records_are_checked() {
    let tmp = tempfile::tempdir().unwrap();
    let db = open_db(tmp.path());
    let s = local(&db, tmp.path(), config(3));
    let root = tmp.path().join("datasets");
    let snap = |id: &str| {
        let mut sp = JobSpec::new(root.clone(), id, Trigger::Snapshot { id: id.into() });
        sp.steps = 10;
        sp
    };
    let a = s.submit(snap("aaaa")).unwrap();
    assert_eq!(s.submit(snap("aaaa")).unwrap(), a);
    let b = s.submit(snap("bbbb")).unwrap();
    assert_ne!(a, b);
    // An operator may always ask again.
    let mut op = snap("aaaa");
    op.trigger = operator();
    let c = s.submit(op).unwrap();
    assert_ne!(c, a);
    // Once the snapshot's job is cancelled (or failed), the snapshot may be queued again.
    s.cancel(&a).unwrap();
    let e = s.cancel(&a).unwrap_err().to_string();
    assert!(e.contains("cancelled already"), "{e}");
    let d = s.submit(snap("aaaa")).unwrap();
    assert_eq!(d.as_str(), "job-000004");
    let e = s.cancel(&JobId::from_number(99)).unwrap_err().to_string();
    assert!(e.contains("no job job-000099"), "{e}");
    // A bad spec is refused before anything is stored.
    let mut bad = snap("cccc");
    bad.trigger = Trigger::Snapshot { id: "dddd".into() };
    assert!(s.submit(bad).is_err());
    assert_eq!(s.list().unwrap().len(), 4);
    // A record that does not parse is named, and does not stop the others from running.
    db.open_tree("jobs")
        .unwrap()
        .insert("job-000050", &b"{not json"[..])
        .unwrap();
    let e = s.list().unwrap_err().to_string();
    assert!(e.contains("job-000050"), "{e}");
    assert!(s.tick().is_ok());
    for id in [&b, &c, &d] {
        let _ = s.cancel(id);
    }
    for r in db.open_tree("jobs").unwrap().iter() {
        let (k, _) = r.unwrap();
        if k.as_ref() != b"job-000050" {
            let rec: JobRecord =
                serde_json::from_slice(&db.open_tree("jobs").unwrap().get(&k).unwrap().unwrap())
                    .unwrap();
            assert!(rec.status.is_finished(), "{rec:?}");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The Kubernetes executor against a fake API server.

/// One request the fake API server received.
#[derive(Debug, Clone)]
struct Request {
    method: String,
    target: String,
    headers: HashMap<String, String>,
    body: Vec<u8>,
}

/// What the fake API answers (the tests change it between ticks).
struct ApiState {
    /// Answers to job creation, in order (the last one repeats); 201 stores the Job.
    create: Vec<(u16, String)>,
    /// The Jobs created, by name.
    jobs: HashMap<String, Value>,
    /// `status` of every Job.
    job_status: Value,
    /// Status code of `GET .../jobs/{name}` (200 serves the Job).
    get_job: u16,
    /// The pod's `status`.
    pod_status: Value,
    /// The pod's log.
    log: String,
}

struct FakeApi {
    url: String,
    requests: Arc<Mutex<Vec<Request>>>,
    state: Arc<Mutex<ApiState>>,
    stop: Arc<AtomicBool>,
    addr: std::net::SocketAddr,
}

impl FakeApi {
    fn start() -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let requests: Arc<Mutex<Vec<Request>>> = Arc::default();
        let state = Arc::new(Mutex::new(ApiState {
            create: vec![(201, String::new())],
            jobs: HashMap::new(),
            job_status: json!({"active": 1}),
            get_job: 200,
            pod_status: json!({"phase": "Pending"}),
            log: String::new(),
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let (r, st, sp) = (requests.clone(), state.clone(), stop.clone());
        std::thread::spawn(move || {
            for conn in listener.incoming() {
                if sp.load(Ordering::SeqCst) {
                    break;
                }
                if let Ok(c) = conn {
                    serve(c, &r, &st);
                }
            }
        });
        FakeApi {
            url: format!("http://{addr}"),
            requests,
            state,
            stop,
            addr,
        }
    }

    fn requests(&self) -> Vec<Request> {
        self.requests.lock().unwrap().clone()
    }

    fn set(&self, f: impl FnOnce(&mut ApiState)) {
        f(&mut self.state.lock().unwrap());
    }
}

impl Drop for FakeApi {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        let _ = TcpStream::connect(self.addr);
    }
}

fn serve(mut c: TcpStream, log: &Mutex<Vec<Request>>, state: &Mutex<ApiState>) {
    c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut reader = BufReader::new(c.try_clone().unwrap());
    let mut line = String::new();
    if reader.read_line(&mut line).unwrap_or(0) == 0 {
        return;
    }
    let mut parts = line.split_whitespace();
    let method = parts.next().unwrap_or("").to_string();
    let target = parts.next().unwrap_or("").to_string();
    let mut headers = HashMap::new();
    loop {
        let mut h = String::new();
        if reader.read_line(&mut h).unwrap_or(0) == 0 || h == "\r\n" {
            break;
        }
        if let Some((k, v)) = h.split_once(':') {
            headers.insert(k.trim().to_ascii_lowercase(), v.trim().to_string());
        }
    }
    let n: usize = headers
        .get("content-length")
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let mut body = vec![0; n];
    reader.read_exact(&mut body).unwrap();
    log.lock().unwrap().push(Request {
        method: method.clone(),
        target: target.clone(),
        headers,
        body: body.clone(),
    });
    let (path, query) = target.split_once('?').unwrap_or((&target, ""));
    let mut st = state.lock().unwrap();
    let jobs = "/apis/batch/v1/namespaces/fleet/jobs";
    let pods = "/api/v1/namespaces/fleet/pods";
    let not_found = (
        404,
        json!({"kind": "Status", "message": "not found"}).to_string(),
    );
    let (code, text) = match (method.as_str(), path) {
        ("POST", p) if p == jobs => {
            let (code, text) = if st.create.len() > 1 {
                st.create.remove(0)
            } else {
                st.create[0].clone()
            };
            if code == 201 {
                let job: Value = serde_json::from_slice(&body).unwrap();
                let name = job["metadata"]["name"].as_str().unwrap().to_string();
                st.jobs.insert(name, job.clone());
                (201, job.to_string())
            } else {
                (code, text)
            }
        }
        ("GET", p) if p.starts_with(jobs) => {
            let name = &p[jobs.len() + 1..];
            match st.jobs.get(name) {
                Some(_) if st.get_job != 200 => {
                    (st.get_job, "{\"message\":\"etcd timeout\"}".into())
                }
                Some(job) => {
                    let mut job = job.clone();
                    job["status"] = st.job_status.clone();
                    (200, job.to_string())
                }
                None => not_found,
            }
        }
        ("DELETE", p) if p.starts_with(jobs) => {
            assert_eq!(query, "propagationPolicy=Background");
            match st.jobs.remove(&p[jobs.len() + 1..]) {
                Some(_) => (
                    200,
                    json!({"kind": "Status", "status": "Success"}).to_string(),
                ),
                None => not_found,
            }
        }
        ("GET", p) if p == pods => {
            let name = query
                .strip_prefix("labelSelector=job-name%3D")
                .unwrap_or("");
            let items: Vec<Value> = st
                .jobs
                .contains_key(name)
                .then(|| {
                    json!({
                        "metadata": {"name": format!("{name}-x7k2p"), "creationTimestamp": "2026-12-18T00:00:00Z"},
                        "status": st.pod_status.clone(),
                    })
                })
                .into_iter()
                .collect();
            (200, json!({"items": items}).to_string())
        }
        ("GET", p) if p.starts_with(pods) && p.ends_with("/log") => (200, st.log.clone()),
        _ => not_found,
    };
    drop(st);
    let reason = if code < 300 { "OK" } else { "Error" };
    let _ = write!(
        c,
        "HTTP/1.1 {code} {reason}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{text}",
        text.len()
    );
    let _ = c.flush();
}

/// A scheduler with the Kubernetes executor on the fake API; the "volume" is `tmp`, which the
/// pod mounts at /data.
fn kube(api: &FakeApi, tmp: &Path, cfg: SchedulerConfig) -> (sled::Db, Scheduler) {
    let token = tmp.join("token");
    std::fs::write(&token, "secret-token\n").unwrap();
    let exec = KubernetesExecutor::new(KubernetesConfig {
        api_server: api.url.clone(),
        namespace: "fleet".into(),
        token_file: token,
        ca_file: None,
        image: "registry.example/rr-train:0.1.0".into(),
        template: Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/kubernetes/train-job.yaml"),
        data_claim: "rr-data".into(),
        hub_data_dir: tmp.to_path_buf(),
        pod_data_dir: "/data".into(),
        cpu: "2".into(),
        memory: "8Gi".into(),
        request_timeout: Duration::from_secs(5),
    })
    .unwrap();
    let db = open_db(tmp);
    let s = Scheduler::open(&db, tmp.join("jobs"), Arc::new(exec), cfg).unwrap();
    (db, s)
}

fn kube_spec(tmp: &Path, snapshot: &str) -> JobSpec {
    let mut s = JobSpec::new(
        tmp.join("datasets"),
        snapshot,
        Trigger::Snapshot {
            id: snapshot.into(),
        },
    );
    s.steps = 8;
    s.batch_size = 2;
    s.feature_cache = Some(tmp.join("cache"));
    s
}

#[test]
fn kubernetes_executor_submits_a_job_follows_it_and_copies_its_log() {
    let api = FakeApi::start();
    let tmp = tempfile::tempdir().unwrap();
    let (_db, s) = kube(&api, tmp.path(), config(3));
    let id = s.submit(kube_spec(tmp.path(), "abc123")).unwrap();
    let events = s.tick().unwrap();
    assert!(
        matches!(&events[..], [JobEvent::Started { attempt: 1, executor_ref, .. }] if executor_ref.handle == "rr-train-job-000001-a1"),
        "{events:?}"
    );
    let reqs = api.requests();
    let post = reqs.iter().find(|r| r.method == "POST").unwrap();
    assert_eq!(post.target, "/apis/batch/v1/namespaces/fleet/jobs");
    assert_eq!(post.headers["authorization"], "Bearer secret-token");
    assert_eq!(post.headers["content-type"], "application/json");
    let job: Value = serde_json::from_slice(&post.body).unwrap();
    assert_eq!(job["apiVersion"], "batch/v1");
    assert_eq!(job["kind"], "Job");
    assert_eq!(job["metadata"]["name"], "rr-train-job-000001-a1");
    assert_eq!(job["metadata"]["namespace"], "fleet");
    assert_eq!(
        job["metadata"]["labels"]["app.kubernetes.io/name"],
        "rr-train"
    );
    assert_eq!(
        job["metadata"]["labels"]["roadrunner.fleet/job-id"],
        "job-000001"
    );
    assert_eq!(
        job["spec"]["template"]["metadata"]["labels"]["roadrunner.fleet/job-id"],
        "job-000001"
    );
    assert_eq!(job["spec"]["backoffLimit"], 0);
    assert!(job["spec"]["ttlSecondsAfterFinished"].as_u64().unwrap() > 0);
    let pod = &job["spec"]["template"]["spec"];
    assert_eq!(pod["restartPolicy"], "Never");
    let c = &pod["containers"][0];
    assert_eq!(c["image"], "registry.example/rr-train:0.1.0");
    assert_eq!(c["command"], json!(["rr-train"]));
    assert_eq!(
        c["args"],
        json!([
            "fit",
            "--root",
            "/data/datasets",
            "--snapshot",
            "abc123",
            "--preset",
            "cpu",
            "--steps",
            "8",
            "--batch-size",
            "2",
            "--seed",
            "0",
            "--max-val-samples",
            "0",
            "--feature-cache",
            "/data/cache",
            "--out",
            "/data/jobs/job-000001/artifact"
        ])
    );
    assert_eq!(c["resources"]["requests"]["memory"], "8Gi");
    assert_eq!(c["volumeMounts"][0]["mountPath"], "/data");
    assert_eq!(
        pod["volumes"][0]["persistentVolumeClaim"]["claimName"],
        "rr-data"
    );

    // Pending: nothing to copy yet, no progress.
    assert!(s.tick().unwrap().is_empty());
    // Running: the pod's log lands in log.txt and its progress is parsed.
    let line1 = "2026-12-18T00:00:03Z  INFO training_jobs::train: training progress step=3 steps=8 loss=0.4321 samples_per_s=5.0\n";
    api.set(|st| {
        st.pod_status = json!({"phase": "Running"});
        st.log = line1.into();
    });
    let events = s.tick().unwrap();
    assert!(
        matches!(&events[..], [JobEvent::Progress { progress, .. }] if progress.step == 3 && progress.steps == 8 && progress.loss == Some(0.4321)),
        "{events:?}"
    );
    // Done: the pod wrote the artifact on the shared volume; the Job succeeded.
    let art = s.artifact_dir(&id);
    std::fs::create_dir_all(&art).unwrap();
    std::fs::write(art.join("weights.safetensors"), b"weights").unwrap();
    std::fs::write(art.join("manifest.json"), b"{\"format\":\"x\"}").unwrap();
    let line2 = "2026-12-18T00:00:09Z  INFO training_jobs::train: training progress step=8 steps=8 loss=0.2 samples_per_s=5.1\n";
    api.set(|st| {
        st.pod_status = json!({"phase": "Succeeded", "containerStatuses": [{"state": {"terminated": {"exitCode": 0}}}]});
        st.job_status = json!({"succeeded": 1, "conditions": [{"type": "Complete", "status": "True"}]});
        st.log = format!("{line1}{line2}");
    });
    let events = s.tick().unwrap();
    assert!(
        matches!(events.last(), Some(JobEvent::Succeeded { artifact_dir, .. }) if artifact_dir == &art),
        "{events:?}"
    );
    let rec = s.get(&id).unwrap().unwrap();
    assert_eq!(rec.progress.unwrap().step, 8);
    assert_eq!(rec.attempts[0].outcome, Some(Outcome::Exited { code: 0 }));
    // Each line of the pod's log is in log.txt once, after the attempt's header.
    let log = std::fs::read_to_string(s.log_path(&id)).unwrap();
    assert_eq!(log.matches("step=3 steps=8").count(), 1, "{log}");
    assert_eq!(log.matches("step=8 steps=8").count(), 1, "{log}");
    assert!(
        log.starts_with(
            "== rr-hub job-000001 attempt 1 (kubernetes Job fleet/rr-train-job-000001-a1)"
        ),
        "{log}"
    );
    // Every request carried the token; the pod's log was asked of the pod the label found.
    let reqs = api.requests();
    assert!(
        reqs.iter()
            .all(|r| r.headers["authorization"] == "Bearer secret-token")
    );
    assert!(reqs.iter().any(|r| r.target
        == "/api/v1/namespaces/fleet/pods?labelSelector=job-name%3Drr-train-job-000001-a1"));
    assert!(
        reqs.iter()
            .any(|r| r.target == "/api/v1/namespaces/fleet/pods/rr-train-job-000001-a1-x7k2p/log")
    );
}

#[test]
fn kubernetes_api_errors_and_failed_pods_are_recorded_clearly() {
    let api = FakeApi::start();
    let tmp = tempfile::tempdir().unwrap();
    let (_db, s) = kube(&api, tmp.path(), config(2));
    // 403 (no RBAC), then 500: two attempts that could not start, then Failed.
    api.set(|st| {
        st.create = vec![
            (403, json!({"kind": "Status", "message": "jobs.batch is forbidden: User \"system:serviceaccount:fleet:rr-hub\" cannot create resource \"jobs\" in API group \"batch\" in the namespace \"fleet\""}).to_string()),
            (500, "{\"message\":\"etcdserver: request timed out\"}".into()),
            (201, String::new()),
        ];
    });
    let a = s.submit(kube_spec(tmp.path(), "aaaa")).unwrap();
    let e1 = s.tick().unwrap();
    let Some(JobEvent::Retrying { error, .. }) = e1.first() else {
        panic!("{e1:?}");
    };
    assert!(
        error.contains("HTTP 403") && error.contains("cannot create resource"),
        "{error}"
    );
    assert!(error.contains("deploy/kubernetes/rbac.yaml"), "{error}");
    let e2 = s.tick().unwrap();
    assert!(
        matches!(e2.first(), Some(JobEvent::Failed { attempts: 2, .. })),
        "{e2:?}"
    );
    let rec = s.get(&a).unwrap().unwrap();
    let JobStatus::Failed { error, .. } = &rec.status else {
        panic!("{rec:?}");
    };
    assert!(
        error.contains("HTTP 500: etcdserver: request timed out"),
        "{error}"
    );
    assert!(
        rec.attempts
            .iter()
            .all(|t| t.end == Some(AttemptEnd::StartFailed))
    );

    // A pod that exits 1 with rr-train's divergence error: the error comes from its log.
    let b = s.submit(kube_spec(tmp.path(), "bbbb")).unwrap();
    assert!(matches!(s.tick().unwrap()[..], [JobEvent::Started { .. }]));
    api.set(|st| {
        st.pod_status = json!({"phase": "Failed", "containerStatuses": [{"state": {"terminated": {"exitCode": 1, "reason": "Error"}}}]});
        st.job_status = json!({"failed": 1, "conditions": [{"type": "Failed", "status": "True", "reason": "BackoffLimitExceeded"}]});
        st.log = "Error: training on snapshot bbbb\n\nCaused by:\n    training diverged at step 3: loss NaN (running mean 0.5000); the last good checkpoint is kept in /data/jobs/job-000002/artifact/checkpoint; lower --lr or check the dataset\n".into();
    });
    // With no backoff the retry starts in the same tick, as a new Job named for its attempt.
    let ev = s.tick().unwrap();
    let [
        JobEvent::Retrying { error, .. },
        JobEvent::Started {
            attempt: 2,
            executor_ref,
            ..
        },
    ] = &ev[..]
    else {
        panic!("{ev:?}");
    };
    assert!(
        error.contains("training diverged at step 3: loss NaN"),
        "{error}"
    );
    assert!(error.contains("exited with code 1"), "{error}");
    assert_eq!(executor_ref.handle, "rr-train-job-000002-a2");
    api.set(|st| {
        st.pod_status = json!({"phase": "Running"});
        st.job_status = json!({"active": 1});
        st.log = String::new();
    });
    assert!(s.tick().unwrap().is_empty());
    // Cancel deletes the Job, with its pods, in the background.
    s.cancel(&b).unwrap();
    let del: Vec<Request> = api
        .requests()
        .into_iter()
        .filter(|r| r.method == "DELETE")
        .collect();
    assert_eq!(del.len(), 1);
    assert_eq!(
        del[0].target,
        "/apis/batch/v1/namespaces/fleet/jobs/rr-train-job-000002-a2?propagationPolicy=Background"
    );
    assert!(matches!(
        s.get(&b).unwrap().unwrap().status,
        JobStatus::Cancelled { .. }
    ));

    // An API that keeps failing while a Job runs: given up after poll_error_limit polls.
    let c = s.submit(kube_spec(tmp.path(), "cccc")).unwrap();
    assert!(matches!(s.tick().unwrap()[..], [JobEvent::Started { .. }]));
    api.set(|st| st.get_job = 500);
    assert!(s.tick().unwrap().is_empty());
    assert!(s.tick().unwrap().is_empty());
    let ev = s.tick().unwrap();
    let [
        JobEvent::Retrying { error, .. },
        JobEvent::Started { attempt: 2, .. },
    ] = &ev[..]
    else {
        panic!("{ev:?}");
    };
    assert!(
        error.contains("3 polls failed") && error.contains("HTTP 500"),
        "{error}"
    );
    // A Job deleted behind the hub's back is a lost attempt, said so.
    api.set(|st| {
        st.get_job = 200;
        st.jobs.clear();
    });
    let ev = s.tick().unwrap();
    let Some(JobEvent::Failed { error, .. }) = ev.first() else {
        panic!("{ev:?}");
    };
    assert!(error.contains("no longer exists"), "{error}");
    let rec = s.get(&c).unwrap().unwrap();
    assert_eq!(rec.counted_attempts(), 2);
}

#[test]
fn kubernetes_jobs_are_followed_again_after_a_restart() {
    let api = FakeApi::start();
    let tmp = tempfile::tempdir().unwrap();
    let id = {
        let (_db, s) = kube(&api, tmp.path(), config(3));
        let id = s.submit(kube_spec(tmp.path(), "abc123")).unwrap();
        assert!(matches!(s.tick().unwrap()[..], [JobEvent::Started { .. }]));
        // A clean stop leaves a Kubernetes Job running.
        s.shutdown().unwrap();
        assert!(matches!(
            s.get(&id).unwrap().unwrap().status,
            JobStatus::Running { .. }
        ));
        id
    };
    let (_db, s) = kube(&api, tmp.path(), config(3));
    let rec = s.get(&id).unwrap().unwrap();
    assert!(
        matches!(rec.status, JobStatus::Running { attempt: 1, .. }),
        "{rec:?}"
    );
    assert_eq!(rec.attempts.len(), 1);
    // Its end is seen by the new scheduler.
    api.set(|st| {
        st.job_status = json!({"failed": 1});
        st.pod_status = json!({"phase": "Failed", "containerStatuses": [{"state": {"terminated": {"exitCode": 137, "reason": "OOMKilled"}}}]});
    });
    let ev = s.tick().unwrap();
    let Some(JobEvent::Retrying { error, .. }) = ev.first() else {
        panic!("{ev:?}");
    };
    assert!(
        error.contains("OOMKilled") && error.contains("memory"),
        "{error}"
    );
    // Not one Job was submitted twice.
    let posts = api.requests().iter().filter(|r| r.method == "POST").count();
    assert_eq!(posts, 2, "the first attempt and the retry");
}
