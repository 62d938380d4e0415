//! The flywheel's bad outcomes on the real services (sled catalogue and job queue, the local
//! `rr-train` executor, the signed registry, the gate): a training job that diverges to NaN
//! fails its version with the job's error and the hub goes on; after a restart the failed version
//! is still failed, and the next job trains, registers and is gated.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use hub::catalogue::{CATALOGUE_DIR, Catalogue};
use hub::config::{ExecutorSection, HubConfig};
use hub::flywheel::{Flywheel, StepReport};
use hub::scheduler::Trigger;
use hub::store::Store;
use model_registry::{Status, VersionId};

/// The small snapshot of the training job's own tests (a 4 s `cpu` drive).
#[path = "../../training_jobs/tests/common/mod.rs"]
mod training_data;

fn rr_train() -> PathBuf {
    let p = Path::new(env!("CARGO_BIN_EXE_rr-hub")).with_file_name("rr-train");
    assert!(
        p.is_file(),
        "{} is missing: build it first with `cargo build -p rr-training-jobs --bins`",
        p.display()
    );
    p
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}

fn config(data: &Path, max_lr: Option<f64>) -> HubConfig {
    let mut c = HubConfig::new(data);
    c.training.steps = 4;
    c.training.batch_size = 2;
    c.training.threads = Some(1);
    c.training.max_train_samples = Some(4);
    c.training.max_attempts = 1;
    c.training.retry_backoff_s = 0.0;
    c.training.max_lr = max_lr;
    c.executor = ExecutorSection::Local {
        rr_train: Some(rr_train()),
    };
    // The training data's snapshot has no test split: the gate scores its validation split.
    c.gate.fallback_split = Some(hindsight::dataset::Split::Val);
    c.gate.max_samples = Some(8);
    c.gate.predict_threads = Some(1);
    c.gate.rr_train = Some(rr_train());
    c
}

fn open(c: &HubConfig) -> Flywheel {
    let (store, _) = Store::open(&c.data_dir).unwrap();
    let catalogue = Arc::new(Catalogue::open(c.data_dir.join(CATALOGUE_DIR)).unwrap());
    let f = Flywheel::open(c, Arc::new(store), catalogue).unwrap();
    f.reconcile().unwrap();
    f
}

/// Steps until `done` holds for a step's report, at most `secs`.
fn step_until(f: &Flywheel, secs: u64, done: impl Fn(&StepReport) -> bool) -> StepReport {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let r = f.step(0).unwrap();
        if done(&r) {
            return r;
        }
        assert!(Instant::now() < deadline, "nothing happened in {secs} s");
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn a_diverging_job_fails_its_version_and_the_next_one_is_registered_and_gated() {
    let d = training_data::dataset("hub-flywheel-failures");
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("hub");
    // The store is created first (it refuses a non-empty directory that is not a store), then
    // the snapshot is put where the hub's labeller would have cut it.
    drop(Store::open(&data).unwrap());
    copy_dir(&d.root, &data.join("datasets"));
    let operator = || Trigger::Operator {
        actor: "tester".into(),
        reason: "bad input test".into(),
    };

    // A learning rate of 1e30 makes rr-train's loss NaN within a step or two.
    let c = config(&data, Some(1e30));
    let f = open(&c);
    let mut r = StepReport::default();
    let (_, v1) = f.train(&d.id, operator(), &mut r).unwrap().unwrap();
    assert_eq!(v1, VersionId(1));
    assert!(matches!(
        f.registry().get(v1).unwrap().status,
        Status::Training
    ));
    let failed = step_until(&f, 180, |r| !r.failed.is_empty());
    assert_eq!(failed.failed[0].0, v1);
    let Status::Failed { reason } = f.registry().get(v1).unwrap().status else {
        panic!("v1 is not failed");
    };
    assert!(
        reason.contains("job-000001") && (reason.contains("NaN") || reason.contains("diverg")),
        "{reason}"
    );
    // The hub goes on: the queue and registry still answer, nothing is registered for v1.
    assert!(f.registry().get(v1).unwrap().manifest.is_none());
    assert_eq!(f.scheduler().list().unwrap().len(), 1);
    drop(f);

    // After a restart with sane settings: v1 stays failed, v2 trains, registers and is gated.
    let c = config(&data, None);
    let f = open(&c);
    assert!(matches!(
        f.registry().get(v1).unwrap().status,
        Status::Failed { .. }
    ));
    let mut r = StepReport::default();
    let (job, v2) = f.train(&d.id, operator(), &mut r).unwrap().unwrap();
    assert_eq!((job.as_str(), v2), ("job-000002", VersionId(2)));
    let gated = step_until(&f, 300, |r| !r.gated.is_empty() || !r.failed.is_empty());
    assert!(gated.failed.is_empty(), "{:?}", gated.failed);
    assert_eq!(gated.registered, vec![v2]);
    let (v, validated, reason) = &gated.gated[0];
    assert_eq!(*v, v2);
    let rec = f.registry().get(v2).unwrap();
    assert!(rec.manifest.is_some() && rec.gate_report.is_some());
    match rec.status {
        Status::Validated => assert!(*validated),
        Status::Rejected { .. } => assert!(!*validated && reason.contains("X-Racer"), "{reason}"),
        other => panic!("v2 is {other:?}"),
    }
    assert!(f.registry().verify().unwrap().problems.is_empty());
}
