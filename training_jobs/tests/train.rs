//! The training job on a real small dataset (a 4 s simulated drive, X-Racer, hindsight labels):
//! a tiny model overfits a handful of samples, an interrupted job resumes to the very same
//! weights, a diverging job stops with its last good checkpoint, and artifacts refuse to load
//! when damaged or mismatched.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use hindsight::dataset::snapshot::{Snapshot, Split};
use roadrunner::artifact::{ArtifactError, MANIFEST_FILE, WEIGHTS_FILE, read_manifest};
use roadrunner::efficientnet::default_weights_path;
use roadrunner::predictor::{PredictError, Predictor};
use tch::Device;
use training_jobs::data::{camera_names, frame_from_sample};
use training_jobs::train::{TrainError, TrainOptions, train};

mod common;

fn dataset() -> &'static common::Dataset {
    common::dataset("train-tests")
}

fn options(steps: u64) -> TrainOptions {
    let mut o = TrainOptions::new("cpu", default_weights_path());
    o.steps = steps;
    o.batch_size = 2;
    o.max_train_samples = Some(4);
    o.max_val_samples = Some(0);
    o.checkpoint_every = 1000;
    o.log_every = 1;
    o.seed = 7;
    o
}

#[test]
fn a_tiny_model_overfits_a_handful_of_samples() {
    let d = dataset();
    let out = tempfile::tempdir().unwrap();
    let mut o = options(60);
    o.max_lr = 3e-3;
    let outcome = train(&d.root, &d.id, out.path(), &o, Device::Cpu).unwrap();
    let curve = &outcome.manifest.training.curve;
    assert_eq!(curve.len(), 60);
    // The first steps' mean loss against the last steps': memorising 4 samples must cut it
    // by well over half (one-cycle's low final learning rate makes the tail stable).
    let head: f64 = curve[..5].iter().map(|c| c.loss).sum::<f64>() / 5.0;
    let tail: f64 = curve[55..].iter().map(|c| c.loss).sum::<f64>() / 5.0;
    println!("loss {head:.4} -> {tail:.4}");
    assert!(tail < 0.4 * head, "loss {head} -> {tail}");
    assert!(curve.iter().all(|c| c.loss.is_finite() && c.lr > 0.0));
    // The artifact records what the issue asks of it and loads back.
    let m = read_manifest(out.path()).unwrap();
    assert_eq!(m.training.dataset_snapshot, d.id);
    assert_eq!(m.config.preset, "cpu");
    assert_eq!(m.calibration.len(), 4);
    assert!(m.code_version.contains("rr-training-jobs"));
    assert!(!out.path().join("checkpoint").exists());
    Predictor::load(out.path(), Device::Cpu).unwrap();
}

#[test]
fn an_interrupted_job_resumes_to_the_same_weights() {
    let d = dataset();
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let o = options(6);
    let whole = train(&d.root, &d.id, a.path(), &o, Device::Cpu).unwrap();
    let mut first = o.clone();
    first.stop_after = Some(3);
    match train(&d.root, &d.id, b.path(), &first, Device::Cpu) {
        Err(TrainError::Interrupted { step: 3, .. }) => {}
        other => panic!("expected an interruption at step 3, got {other:?}"),
    }
    assert!(b.path().join("checkpoint/progress.json").is_file());
    let resumed = train(&d.root, &d.id, b.path(), &o, Device::Cpu).unwrap();
    assert_eq!(resumed.resumed_from, 3);
    let (wa, wb) = (&whole.manifest, &resumed.manifest);
    assert_eq!(wa.training.curve.len(), wb.training.curve.len());
    for (x, y) in wa.training.curve.iter().zip(&wb.training.curve) {
        assert_eq!(x.loss, y.loss, "step {}", x.step);
    }
    assert_eq!(wa.weights_sha256, wb.weights_sha256);
    // Another job's options against that checkpoint are refused, not mixed in.
    let c = tempfile::tempdir().unwrap();
    train(&d.root, &d.id, c.path(), &first, Device::Cpu).unwrap_err();
    let mut other = o.clone();
    other.seed = 8;
    let err = train(&d.root, &d.id, c.path(), &other, Device::Cpu).unwrap_err();
    assert!(err.to_string().contains("another job"), "{err}");
}

#[test]
fn a_job_holding_its_samples_on_disk_trains_to_the_same_weights() {
    let d = dataset();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let store = tempfile::tempdir().unwrap();
    let o = options(4);
    let in_memory = train(&d.root, &d.id, a.path(), &o, Device::Cpu).unwrap();
    let mut on_disk = o.clone();
    on_disk.sample_store = Some(store.path().join("scratch"));
    let from_disk = train(&d.root, &d.id, b.path(), &on_disk, Device::Cpu).unwrap();
    let (ma, mb) = (&in_memory.manifest, &from_disk.manifest);
    for (x, y) in ma.training.curve.iter().zip(&mb.training.curve) {
        assert_eq!(x.loss, y.loss, "step {}", x.step);
    }
    assert_eq!(ma.weights_sha256, mb.weights_sha256);
    // The job's scratch directory is gone once it ends; the directory it was made in stays.
    let left: Vec<_> = std::fs::read_dir(store.path().join("scratch"))
        .unwrap()
        .collect();
    assert!(left.is_empty(), "{left:?}");
    // A store that cannot be made is refused up front, naming the path.
    let file = store.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let mut bad = o.clone();
    bad.sample_store = Some(file.clone());
    let c = tempfile::tempdir().unwrap();
    let err = train(&d.root, &d.id, c.path(), &bad, Device::Cpu).unwrap_err();
    assert!(matches!(err, TrainError::SampleStore { .. }), "{err:?}");
    assert!(err.to_string().contains("a-file"), "{err}");
}

#[test]
fn a_diverging_job_stops_and_keeps_its_last_good_checkpoint() {
    let d = dataset();
    let out = tempfile::tempdir().unwrap();
    let mut o = options(40);
    // Updates of ~1e30 per step overflow the activations to inf and the loss to NaN.
    o.max_lr = 1e30;
    o.checkpoint_every = 1;
    let err = train(&d.root, &d.id, out.path(), &o, Device::Cpu).unwrap_err();
    let TrainError::Diverged { step, loss, .. } = &err else {
        panic!("expected divergence, got {err}");
    };
    assert!(err.to_string().contains("lower --lr"), "{err}");
    println!("diverged at step {step}: loss {loss}");
    let progress: serde_json::Value = serde_json::from_slice(
        &std::fs::read(out.path().join("checkpoint/progress.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(progress["step"].as_u64().unwrap(), step - 1);
    assert!(
        progress["curve"]
            .as_array()
            .unwrap()
            .iter()
            .all(|c| c["loss"].as_f64().unwrap().is_finite())
    );
    assert!(!out.path().join(WEIGHTS_FILE).exists());
}

#[test]
fn artifacts_refuse_damage_and_mismatch() {
    let d = dataset();
    let out = tempfile::tempdir().unwrap();
    train(&d.root, &d.id, out.path(), &options(2), Device::Cpu).unwrap();
    let p = Predictor::load(out.path(), Device::Cpu).unwrap();
    let snap = Snapshot::open(&d.root, &d.id).unwrap();
    let sample = snap.samples(Split::Val).next().unwrap().unwrap();
    let names = camera_names(&snap, 0).unwrap().unwrap();
    let frame = frame_from_sample(&sample, &names).unwrap();
    let pred = p.predict(&frame).unwrap();
    assert_eq!((pred.rows, pred.cols), (128, 128));
    assert!(pred.traversability.iter().all(|v| (0.0..=1.0).contains(v)));
    assert!(pred.times.total_ms() > 0.0 && pred.times.trunk_ms > 0.0);
    // A missing camera image is flagged, the maps still come.
    let mut partial = frame.clone();
    partial.cameras[0].image = None;
    let pr = p.predict(&partial).unwrap();
    assert_eq!(pr.flags.missing_cameras, vec![names[0].clone()]);
    // Another lens: refused by the calibration check.
    let mut zoomed = frame.clone();
    zoomed.cameras[1].intrinsics[0][0] *= 1.2;
    match p.predict(&zoomed) {
        Err(e @ PredictError::Calibration { .. }) => assert!(e.to_string().contains("fx")),
        other => panic!("expected a calibration error, got {other:?}"),
    }
    // Swapped cameras: the optical axes differ by 180°.
    let mut swapped = frame.clone();
    let (l, r) = (
        swapped.cameras[0].name.clone(),
        swapped.cameras[2].name.clone(),
    );
    swapped.cameras[0].name = r;
    swapped.cameras[2].name = l;
    assert!(matches!(
        p.predict(&swapped),
        Err(PredictError::Calibration { .. })
    ));
    // One flipped byte in the weights: the hash check refuses it before any tensor is used.
    let weights = out.path().join(WEIGHTS_FILE);
    let mut bytes = std::fs::read(&weights).unwrap();
    let i = bytes.len() - 100;
    bytes[i] ^= 0x40;
    std::fs::write(&weights, &bytes).unwrap();
    match Predictor::load(out.path(), Device::Cpu) {
        Err(PredictError::Artifact(ArtifactError::HashMismatch { .. })) => {}
        other => panic!("expected a hash mismatch, got {other:?}"),
    }
    bytes[i] ^= 0x40;
    std::fs::write(&weights, &bytes).unwrap();
    // Weights that do not match the manifest's configuration.
    let mpath = out.path().join(MANIFEST_FILE);
    let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(&mpath).unwrap()).unwrap();
    m["config"]["image_channels"] = serde_json::json!(16);
    std::fs::write(&mpath, serde_json::to_vec(&m).unwrap()).unwrap();
    let err = Predictor::load(out.path(), Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("shape"), "{err}");
}

#[test]
fn a_job_started_from_an_artifact_continues_from_its_weights() {
    let d = dataset();
    let parent = tempfile::tempdir().unwrap();
    let mut o = options(30);
    o.max_lr = 3e-3;
    let p = train(&d.root, &d.id, parent.path(), &o, Device::Cpu).unwrap();
    let trained = p.manifest.training.curve.last().unwrap().loss;
    // One more step from the parent's weights against one from scratch, on the same batch:
    // the first loss (taken before the step's update) is the parent's, not a fresh network's.
    let first_loss = |init: Option<&std::path::Path>| {
        let out = tempfile::tempdir().unwrap();
        let mut o = options(1);
        o.init_from = init.map(|p| p.to_path_buf());
        let r = train(&d.root, &d.id, out.path(), &o, Device::Cpu).unwrap();
        (
            r.manifest.training.curve[0].loss,
            r.manifest.training.init_from,
        )
    };
    let (warm, init) = first_loss(Some(parent.path()));
    let (fresh, none) = first_loss(None);
    println!("parent's last loss {trained:.4}; first loss warm {warm:.4}, fresh {fresh:.4}");
    assert_eq!(init.as_deref(), Some(p.manifest.weights_sha256.as_str()));
    assert_eq!(none, None);
    assert!(warm < 0.6 * fresh, "warm {warm} vs fresh {fresh}");
    assert!(
        warm < 2.0 * trained,
        "warm {warm} vs the parent's {trained}"
    );

    // Another network (LiDAR only) is refused with what to do; so is a damaged parent.
    let other = tempfile::tempdir().unwrap();
    let mut lo = options(1);
    lo.ablation = "lidar-only".into();
    train(&d.root, &d.id, other.path(), &lo, Device::Cpu).unwrap();
    let mut o = options(1);
    o.init_from = Some(other.path().to_path_buf());
    let out = tempfile::tempdir().unwrap();
    let e = train(&d.root, &d.id, out.path(), &o, Device::Cpu).unwrap_err();
    assert!(matches!(e, TrainError::Options(_)), "{e:?}");
    assert!(
        e.to_string().contains("--init") && e.to_string().contains("lidar-only"),
        "{e}"
    );
    let weights = parent.path().join(WEIGHTS_FILE);
    let mut bytes = std::fs::read(&weights).unwrap();
    let i = bytes.len() - 10;
    bytes[i] ^= 0x01;
    std::fs::write(&weights, &bytes).unwrap();
    o.init_from = Some(parent.path().to_path_buf());
    let e = train(&d.root, &d.id, out.path(), &o, Device::Cpu).unwrap_err();
    assert!(
        matches!(e, TrainError::Artifact(ArtifactError::HashMismatch { .. })),
        "{e:?}"
    );
}
