//! The validation gate with the real `rr-train predict` on a small simulated snapshot: an
//! untrained model is rejected against X-Racer with the failed checks named and real numbers,
//! the same artifact as candidate and production passes the production checks at ratio 1.0,
//! prediction sets are cached, and bad input is a clear error.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use hindsight::dataset::snapshot::Split;
use hindsight::dataset::{BuildConfig, DriveInput, SplitRule, build_snapshot};
use hub::gate::{Gate, GateConfig, GateError, HeadlineMetric, ModelRole};

/// `rr-train`, built beside `rr-hub` by `cargo build -p rr-training-jobs --bins` with the same
/// profile (cargo builds only this package's binaries for its tests).
fn rr_train() -> PathBuf {
    let p = Path::new(env!("CARGO_BIN_EXE_rr-hub")).with_file_name("rr-train");
    assert!(
        p.is_file(),
        "{} missing: the gate runs the real rr-train; build it with \
         `cargo build -p rr-training-jobs --bins` (same profile as these tests)",
        p.display()
    );
    p
}

/// A dataset store with two snapshots of one short drive: `test_id` holds it as the held-out
/// test world, `trajectory_id` splits it 80/20 into train and val (no test split); and an
/// untrained model for its 64 x 48 images.
struct Fixture {
    root: PathBuf,
    test_id: String,
    trajectory_id: String,
    untrained: PathBuf,
    dir: PathBuf,
}

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        // Rebuilt on every run in one fixed directory, so runs never pile up copies.
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("gate-tests");
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let (sensors, maps) = common::drive_with_maps(&dir, 31, 4.0, "test-vehicle");
        let root = dir.join("store");
        let input = DriveInput {
            sensors,
            maps: Some(maps),
        };
        let mut config = BuildConfig::preset("cpu").unwrap();
        config.shard_samples = 8;
        let trajectory_id = build_snapshot(
            &root,
            std::slice::from_ref(&input),
            None,
            &config,
            |_, _| {},
        )
        .unwrap()
        .id;
        // The world the drive was recorded in, as the dataset names it, is the held-out one.
        let world = hindsight::dataset::Snapshot::open(&root, &trajectory_id)
            .unwrap()
            .manifest()
            .recordings[0]
            .world
            .clone()
            .unwrap();
        config.split = SplitRule::World {
            test_worlds: vec![world],
        };
        // The drive's samples are cached from the first build and shared.
        let test_id = build_snapshot(&root, &[input], None, &config, |_, _| {})
            .unwrap()
            .id;
        let untrained = dir.join("untrained");
        // The cpu model on 64 x 48 images, with narrow channels: what the gate checks does not
        // depend on the untrained model's width, and a narrow one predicts faster.
        let cfg = common::narrow_cpu_model();
        roadrunner::artifact::write_untrained_artifact(&untrained, &cfg, None).unwrap();
        Fixture {
            root,
            test_id,
            trajectory_id,
            untrained,
            dir,
        }
    })
}

fn gate(config: GateConfig) -> Gate {
    Gate::new(GateConfig {
        rr_train: Some(rr_train()),
        device: "cpu".into(),
        // One libtorch thread: the test host is shared, and threads beyond its free cores
        // spin (see GateConfig::predict_threads).
        predict_threads: Some(1),
        ..config
    })
    .unwrap()
}

#[test]
fn an_untrained_model_is_rejected_against_xracer_and_matches_itself_as_production() {
    let f = fixture();
    let g = gate(GateConfig::default());
    let report = g
        .evaluate(&f.root, &f.test_id[..12], &f.untrained, None)
        .unwrap();
    eprintln!("{}", report.to_markdown());
    assert!(!report.validated, "{}", report.reason);
    assert_eq!(report.snapshot, f.test_id);
    assert_eq!(report.split, Split::Test);
    assert_eq!(report.production_sha256, None);
    assert!(report.samples > 0);
    assert_eq!(
        report.samples + report.samples_without_reference + report.samples_without_xracer,
        report.samples_in_split
    );
    let manifest = roadrunner::artifact::read_manifest(&f.untrained).unwrap();
    assert_eq!(report.candidate_sha256, manifest.weights_sha256);

    // Real numbers for both sources, on the same samples.
    let cand = report.source("candidate").unwrap().headline;
    let xr = report.source("xracer").unwrap().headline;
    assert!(report.source("xracer").unwrap().filled_nearest);
    for v in [
        cand.traversability_mse,
        cand.elevation_mae,
        xr.traversability_mse,
        xr.elevation_mae,
    ] {
        assert!(v.is_some_and(|x| x.is_finite() && x > 0.0), "{v:?}");
    }
    assert_eq!(cand.traversability_cells, xr.traversability_cells);
    assert_eq!(cand.missing_traversability, 0);

    // Only the X-Racer and coverage checks; the untrained model loses on traversability.
    assert_eq!(report.checks.len(), 3);
    assert!(
        report
            .checks
            .iter()
            .all(|c| c.reference_name != "production")
    );
    let trav = report.check("traversability MSE vs X-Racer").unwrap();
    assert!(!trav.passed);
    assert_eq!(trav.candidate, cand.traversability_mse);
    assert_eq!(trav.reference, xr.traversability_mse);
    assert!(trav.ratio.unwrap() > 1.0, "{trav:?}");
    assert!(
        report.reason.starts_with("rejected: failed "),
        "{}",
        report.reason
    );
    for c in report.checks.iter().filter(|c| !c.passed) {
        assert!(report.reason.contains(&c.name), "{}", report.reason);
    }
    assert!(report.reason.contains("no production model"));
    let md = report.to_markdown();
    assert!(md.contains("REJECTED") && md.contains("traversability MSE vs X-Racer"));

    // The prediction set is cached under the name rr-eval uses.
    let cached = f
        .root
        .join("predictions")
        .join(hindsight::eval::predictions::cache_file_name(
            &manifest.weights_sha256,
            &hindsight::eval::predictions::manifest_sha256(
                &std::fs::read(f.untrained.join("manifest.json")).unwrap(),
            ),
            &f.test_id,
            "test",
        ));
    let made = std::fs::metadata(&cached).unwrap().modified().unwrap();

    // The same artifact as production: every production check passes at exactly 1.0.
    let again = g
        .evaluate(&f.root, &f.test_id, &f.untrained, Some(&f.untrained))
        .unwrap();
    assert_eq!(
        std::fs::metadata(&cached).unwrap().modified().unwrap(),
        made,
        "the cached prediction set was made again"
    );
    assert_eq!(
        again.production_sha256.as_deref(),
        Some(&*manifest.weights_sha256)
    );
    let prod_checks: Vec<_> = again
        .checks
        .iter()
        .filter(|c| c.reference_name == "production")
        .collect();
    assert_eq!(prod_checks.len(), 3);
    for c in &prod_checks {
        assert!(c.passed, "{c:?}");
        assert_eq!(c.candidate, c.reference, "{c:?}");
        if c.metric != Some(HeadlineMetric::HazardF1) || c.reference != Some(0.0) {
            assert_eq!(c.ratio, Some(1.0), "{c:?}");
        }
    }
    // Still rejected, by X-Racer alone, with the same numbers as before.
    assert!(!again.validated);
    assert_eq!(again.source("candidate").unwrap().headline, cand);
    assert_eq!(again.source("production").unwrap().headline, cand);
    assert!(!again.reason.contains("vs production"), "{}", again.reason);
    assert!(!again.reason.contains("no production model"));

    // The report survives JSON, as the registry stores it.
    let back = hub::gate::GateReport::from_json(&again.to_json().unwrap()).unwrap();
    assert_eq!(back.checks, again.checks);
    assert_eq!(back.validated, again.validated);
}

#[test]
fn bad_input_is_a_clear_error() {
    let f = fixture();
    let g = gate(GateConfig::default());

    let err = g
        .evaluate(&f.root, "ffffffffffff", &f.untrained, None)
        .unwrap_err();
    assert!(matches!(err, GateError::Snapshot { .. }), "{err}");
    assert!(err.to_string().contains("rr-dataset list"), "{err}");

    // A snapshot without a test split, and then with the fallback configured.
    let err = g
        .evaluate(&f.root, &f.trajectory_id, &f.untrained, None)
        .unwrap_err();
    let GateError::EmptySplit {
        train, val, test, ..
    } = &err
    else {
        panic!("expected EmptySplit, got {err}");
    };
    assert!(*train > 0 && *val > 0 && *test == 0, "{err}");
    assert!(err.to_string().contains("fallback_split"), "{err}");
    let fallback = gate(GateConfig {
        fallback_split: Some(Split::Val),
        max_samples: Some(3),
        ..GateConfig::default()
    });
    let report = fallback
        .evaluate(&f.root, &f.trajectory_id, &f.untrained, None)
        .unwrap();
    assert_eq!(report.split, Split::Val);
    assert!(report.split_note.as_deref().unwrap().contains("fallback"));
    assert_eq!(report.samples_in_split, *val);
    assert_eq!(report.samples_not_selected, val - 3);
    assert!(report.samples <= 3 && report.samples > 0);

    // Weights changed after the manifest was written.
    let tampered = f.dir.join("tampered");
    copy_artifact(&f.untrained, &tampered);
    std::fs::write(tampered.join("weights.safetensors"), b"not the weights").unwrap();
    let err = g
        .evaluate(&f.root, &f.test_id, &tampered, None)
        .unwrap_err();
    assert!(
        matches!(
            err,
            GateError::Artifact {
                role: ModelRole::Candidate,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("hashes to"), "{err}");

    // Weights that match their manifest but do not load: rr-train itself fails.
    let junk = f.dir.join("junk");
    copy_artifact(&f.untrained, &junk);
    let bytes = b"these bytes are no safetensors file";
    std::fs::write(junk.join("weights.safetensors"), bytes).unwrap();
    let mut manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(junk.join("manifest.json")).unwrap()).unwrap();
    manifest["weights_sha256"] = common::sha256_hex(bytes).into();
    std::fs::write(junk.join("manifest.json"), manifest.to_string()).unwrap();
    let err = g
        .evaluate(&f.root, &f.test_id, &f.untrained, Some(&junk))
        .unwrap_err();
    let GateError::Predict {
        role, output_tail, ..
    } = &err
    else {
        panic!("expected Predict, got {err}");
    };
    assert_eq!(*role, ModelRole::Production);
    assert!(output_tail.contains("loading the artifact"), "{err}");
    // Nothing half-made is left in the cache.
    let leftovers: Vec<_> = std::fs::read_dir(f.root.join("predictions"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    // A missing production artifact, and a missing rr-train.
    let err = g
        .evaluate(&f.root, &f.test_id, &f.untrained, Some(&f.dir.join("nope")))
        .unwrap_err();
    assert!(
        matches!(
            err,
            GateError::Artifact {
                role: ModelRole::Production,
                ..
            }
        ),
        "{err}"
    );
    let no_train = Gate::new(GateConfig {
        rr_train: Some(f.dir.join("no-rr-train")),
        predictions_dir: Some(f.dir.join("empty-cache")),
        ..GateConfig::default()
    })
    .unwrap();
    let err = no_train
        .evaluate(&f.root, &f.test_id, &f.untrained, None)
        .unwrap_err();
    assert!(matches!(err, GateError::RrTrainMissing { .. }), "{err}");
    assert!(err.to_string().contains("cargo build"), "{err}");
}

fn copy_artifact(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for name in ["manifest.json", "weights.safetensors"] {
        std::fs::copy(from.join(name), to.join(name)).unwrap();
    }
}
