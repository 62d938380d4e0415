//! Model distribution end to end, in-process: a real registry served by
//! `hub::distribution::serve_models` on one Zenoh session, `edge::models::ModelFetcher` on
//! another, over localhost TCP. Real, loadable model artifacts (`write_untrained_artifact`).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use edge::config::{ZenohMode, ZenohSection};
use edge::models::{FetchOptions, ModelError, ModelFetcher, Progress, Slot};
use hub::distribution::{ModelService, serve_models};
use model_registry::{Lineage, Registry, VersionId};
use roadrunner::config::ModelConfig;
use sha2::{Digest, Sha256};

const MIB: u64 = 1 << 20;

fn section(listen: Vec<String>, connect: Vec<String>) -> ZenohSection {
    ZenohSection {
        mode: ZenohMode::Peer,
        connect,
        listen,
        multicast_scouting: false,
        config_file: None,
    }
}

/// A hub session listening on a free port and an edge session connected to it.
async fn sessions() -> (zenoh::Session, zenoh::Session) {
    let endpoint = format!("tcp/127.0.0.1:{}", rr_tests::free_port());
    let hub = zenoh::open(
        edge::transport::zenoh_config(&section(vec![endpoint.clone()], vec![])).unwrap(),
    )
    .await
    .unwrap();
    let vehicle =
        zenoh::open(edge::transport::zenoh_config(&section(vec![], vec![endpoint])).unwrap())
            .await
            .unwrap();
    // Let the peers find each other before the first query.
    tokio::time::sleep(Duration::from_millis(300)).await;
    (hub, vehicle)
}

/// The artifacts the tests register, written once: the `cpu` model, a narrow model (another
/// config) and a `cpu` manifest carrying the narrow model's weights (hash-consistent, so the
/// registry takes it, but the weights do not fit the network the manifest describes).
struct Artifacts {
    _dir: tempfile::TempDir,
    cpu: PathBuf,
    narrow: PathBuf,
    misfit: PathBuf,
}

fn artifacts() -> &'static Artifacts {
    static A: OnceLock<Artifacts> = OnceLock::new();
    A.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let cpu = dir.path().join("cpu");
        roadrunner::artifact::write_untrained_artifact(&cpu, &ModelConfig::cpu(), None).unwrap();
        let cfg = common::narrow_cpu_model();
        let narrow = dir.path().join("narrow");
        let narrow_manifest =
            roadrunner::artifact::write_untrained_artifact(&narrow, &cfg, None).unwrap();
        let misfit = dir.path().join("misfit");
        std::fs::create_dir_all(&misfit).unwrap();
        std::fs::copy(
            narrow.join("weights.safetensors"),
            misfit.join("weights.safetensors"),
        )
        .unwrap();
        let mut m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(cpu.join("manifest.json")).unwrap()).unwrap();
        m["weights_sha256"] = narrow_manifest.weights_sha256.clone().into();
        m["weights_bytes"] = narrow_manifest.weights_bytes.into();
        std::fs::write(
            misfit.join("manifest.json"),
            serde_json::to_vec(&m).unwrap(),
        )
        .unwrap();
        Artifacts {
            _dir: dir,
            cpu,
            narrow,
            misfit,
        }
    })
}

fn register(reg: &Registry, artifact: &Path) -> VersionId {
    let v = reg
        .begin(Lineage {
            dataset_snapshot: "none".into(),
            parent: None,
            training_config: serde_json::Value::Null,
            code_version: "test".into(),
        })
        .unwrap();
    reg.register(v, artifact).unwrap();
    v
}

fn sha256_of(path: &Path) -> String {
    model_registry::signing::hex(&Sha256::digest(std::fs::read(path).unwrap()))
}

fn fetcher(session: &zenoh::Session, key: &str, slot_dir: &Path) -> ModelFetcher {
    ModelFetcher::new(session.clone(), key, slot_dir).with_options(FetchOptions {
        query_timeout: Duration::from_secs(5),
        attempts: 3,
        backoff: Duration::from_millis(50),
        ..FetchOptions::default()
    })
}

fn production_version(slot_dir: &Path) -> String {
    edge::agent::load_model(&slot_dir.join("production"), "cpu")
        .unwrap()
        .version
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_version_is_fetched_verified_installed_and_an_interrupted_fetch_resumes() {
    let a = artifacts();
    let tmp = tempfile::tempdir().unwrap();
    let reg = Arc::new(Registry::open_with_key_file(&tmp.path().join("registry")).unwrap());
    let v1 = register(&reg, &a.cpu);
    let v2 = register(&reg, &a.narrow);
    let key = reg.key_id().to_string();
    let (hub, vehicle) = sessions().await;
    let service: ModelService = serve_models(&hub, reg.clone()).await.unwrap();
    let slot_dir = tmp.path().join("models");
    let f = fetcher(&vehicle, &key, &slot_dir);

    // A whole fetch: the installed files are the registry's, production loads as v1.
    let mut events = Vec::new();
    let installed = f
        .fetch_and_install(v1, |p: &Progress| events.push(p.clone()))
        .await
        .unwrap();
    let manifest = reg.verified_manifest(v1).unwrap();
    let total: u64 = manifest.files.iter().map(|f| f.bytes).sum();
    let weights = manifest.file("weights.safetensors").unwrap();
    assert!(weights.bytes > 4 * MIB, "{} bytes", weights.bytes);
    assert_eq!(installed.version, v1);
    assert_eq!(installed.slot, Slot::A);
    assert_eq!(installed.bytes_fetched, total);
    assert_eq!(installed.bytes_resumed, 0);
    let chunks = |bytes: u64| bytes.div_ceil(MIB);
    let expected_chunks: u64 = manifest.files.iter().map(|f| chunks(f.bytes)).sum();
    assert_eq!(installed.chunks, expected_chunks);
    assert_eq!(
        service.counters.chunks_served.load(Ordering::Relaxed),
        expected_chunks
    );
    for file in &manifest.files {
        assert_eq!(
            sha256_of(&slot_dir.join("production").join(&file.name)),
            file.sha256,
            "{}",
            file.name
        );
    }
    assert_eq!(installed.weights_sha256, manifest.weights_sha256);
    assert_eq!(production_version(&slot_dir), "v1");
    assert_eq!(
        std::fs::read_link(slot_dir.join("production")).unwrap(),
        PathBuf::from("slots/a")
    );
    assert!(
        events
            .iter()
            .any(|e| matches!(e, Progress::Loaded { slot: Slot::A }))
    );
    assert!(!slot_dir.join("staging/v1").exists());

    // The same version again: nothing fetched, nothing switched.
    let again = f.fetch_and_install(v1, |_: &Progress| {}).await.unwrap();
    assert!(again.already_installed);
    assert_eq!(again.chunks, 0);

    // v2, interrupted after a few chunks (the task is dropped, as a killed agent stops).
    let served_before = service.counters.chunks_served.load(Ordering::Relaxed);
    let (tx, mut rx) = tokio::sync::watch::channel(0u64);
    let task = {
        let f = f.clone();
        tokio::spawn(async move {
            f.fetch_and_install(v2, move |p: &Progress| {
                if let Progress::Chunk { chunks, .. } = p {
                    let _ = tx.send(*chunks);
                }
            })
            .await
        })
    };
    rx.wait_for(|n| *n >= 2).await.unwrap();
    task.abort();
    let _ = task.await;
    let m2 = reg.verified_manifest(v2).unwrap();
    let w2 = m2.file("weights.safetensors").unwrap();
    assert!(w2.bytes > 3 * MIB, "{} bytes", w2.bytes);
    let part = slot_dir.join("staging/v2/weights.safetensors.part");
    let kept = std::fs::metadata(&part).unwrap().len();
    assert!(kept >= 2 * MIB && kept < w2.bytes, "{kept} of {}", w2.bytes);
    assert_eq!(kept % MIB, 0, "whole chunks only");
    assert_eq!(
        production_version(&slot_dir),
        "v1",
        "an interrupted fetch switches nothing"
    );

    let served_mid = service.counters.chunks_served.load(Ordering::Relaxed);
    let bytes_mid = service.counters.bytes_served.load(Ordering::Relaxed);
    let resumed = f.fetch_and_install(v2, |_: &Progress| {}).await.unwrap();
    let total2: u64 = m2.files.iter().map(|f| f.bytes).sum();
    let remaining_chunks = chunks(w2.bytes - kept)
        + m2.files
            .iter()
            .filter(|f| f.name != "weights.safetensors")
            .map(|f| chunks(f.bytes))
            .sum::<u64>();
    assert_eq!(resumed.bytes_resumed, kept);
    assert_eq!(resumed.bytes_fetched, total2 - kept);
    assert_eq!(resumed.chunks, remaining_chunks);
    assert_eq!(
        service.counters.chunks_served.load(Ordering::Relaxed) - served_mid,
        remaining_chunks,
        "only the missing chunks are queried"
    );
    assert_eq!(
        service.counters.bytes_served.load(Ordering::Relaxed) - bytes_mid,
        total2 - kept
    );
    assert!(served_mid - served_before >= 2);
    assert_eq!(resumed.slot, Slot::B);
    let previous = resumed.previous.unwrap();
    assert_eq!((previous.slot, previous.version), (Slot::A, v1));
    assert_eq!(production_version(&slot_dir), "v2");
    assert_eq!(
        sha256_of(&slot_dir.join("production/weights.safetensors")),
        w2.sha256
    );
    let state = edge::models::read_state(&slot_dir).unwrap().unwrap();
    assert_eq!((state.active.slot, state.active.version), (Slot::B, v2));
    assert_eq!(state.previous.map(|p| p.version), Some(v1));
    // The previous slot is still intact for a rollback.
    assert_eq!(
        sha256_of(&slot_dir.join("slots/a/weights.safetensors")),
        weights.sha256
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tampered_foreign_unsigned_unloadable_and_missing_models_are_refused_and_production_stays()
{
    let a = artifacts();
    let tmp = tempfile::tempdir().unwrap();
    let reg = Arc::new(Registry::open_with_key_file(&tmp.path().join("registry")).unwrap());
    let good = register(&reg, &a.cpu);
    let misfit = register(&reg, &a.misfit);
    let failed = reg
        .begin(Lineage {
            dataset_snapshot: "none".into(),
            parent: None,
            training_config: serde_json::Value::Null,
            code_version: "test".into(),
        })
        .unwrap();
    reg.fail(failed, "diverged").unwrap();
    let key = reg.key_id().to_string();
    let (hub, vehicle) = sessions().await;
    let _service = serve_models(&hub, reg.clone()).await.unwrap();
    let slot_dir = tmp.path().join("models");
    let f = fetcher(&vehicle, &key, &slot_dir);
    // A model installed by hand as a plain directory: it becomes slot a, the fetched one b.
    let legacy = slot_dir.join("production");
    std::fs::create_dir_all(&legacy).unwrap();
    for name in ["weights.safetensors", "manifest.json"] {
        std::fs::copy(a.narrow.join(name), legacy.join(name)).unwrap();
    }
    let legacy_sha = sha256_of(&legacy.join("weights.safetensors"));
    let installed = f.fetch_and_install(good, |_: &Progress| {}).await.unwrap();
    assert_eq!(installed.slot, Slot::B);
    assert_eq!(
        installed.previous, None,
        "a hand-installed model names no version"
    );
    let link = || std::fs::read_link(slot_dir.join("production")).unwrap();
    assert_eq!(link(), PathBuf::from("slots/b"));
    assert_eq!(
        sha256_of(&slot_dir.join("slots/a/weights.safetensors")),
        legacy_sha
    );

    // Verified bytes whose weights do not fit the network: refused at the load check.
    let e = f
        .fetch_and_install(misfit, |_: &Progress| {})
        .await
        .unwrap_err();
    assert!(
        matches!(e, ModelError::Load { version, .. } if version == misfit),
        "{e}"
    );
    assert_eq!(link(), PathBuf::from("slots/b"));
    assert_eq!(production_version(&slot_dir), "v1");
    // The inactive slot it was meant for is untouched, and nothing is left half-installed.
    assert_eq!(
        sha256_of(&slot_dir.join("slots/a/weights.safetensors")),
        legacy_sha
    );
    assert!(!slot_dir.join("slots/.tmp-a").exists());
    assert!(!slot_dir.join(format!("staging/{misfit}")).exists());

    // A flipped byte in a stored blob: the sha256 check refuses it and names the file.
    let tampered = register(&reg, &a.narrow);
    let blob = reg.artifact_path(tampered).unwrap();
    let mut perms = std::fs::metadata(&blob).unwrap().permissions();
    #[allow(clippy::permissions_set_readonly_false)]
    perms.set_readonly(false);
    std::fs::set_permissions(&blob, perms).unwrap();
    let mut bytes = std::fs::read(&blob).unwrap();
    let at = bytes.len() / 2;
    bytes[at] ^= 0x40;
    std::fs::write(&blob, &bytes).unwrap();
    let e = f
        .fetch_and_install(tampered, |_: &Progress| {})
        .await
        .unwrap_err();
    match &e {
        ModelError::FileMismatch { name, .. } => assert_eq!(name, "weights.safetensors"),
        other => panic!("expected a sha256 mismatch, got {other}"),
    }
    assert!(e.to_string().contains("weights.safetensors"), "{e}");
    assert!(
        !slot_dir
            .join(format!("staging/{tampered}/weights.safetensors.part"))
            .exists()
    );
    assert_eq!(link(), PathBuf::from("slots/b"));
    assert_eq!(production_version(&slot_dir), "v1");

    // Signed by another hub's key.
    let other_key = model_registry::signing::public_key_hex(
        &model_registry::signing::load_or_create_signing_key(&tmp.path().join("other.key"))
            .unwrap(),
    );
    let e = fetcher(&vehicle, &other_key, &slot_dir)
        .fetch_and_install(good, |_: &Progress| {})
        .await
        .unwrap_err();
    assert!(matches!(e, ModelError::ForeignKey { .. }), "{e}");

    // No artifact, no version: the hub's error reply, said as it is.
    let e = f
        .fetch_and_install(failed, |_: &Progress| {})
        .await
        .unwrap_err();
    assert!(
        matches!(&e, ModelError::Refused { message, .. } if message.contains("no artifact")),
        "{e}"
    );
    let e = f
        .fetch_and_install(VersionId(99), |_: &Progress| {})
        .await
        .unwrap_err();
    assert!(
        matches!(&e, ModelError::Refused { message, .. } if message.contains("does not exist")),
        "{e}"
    );
    assert_eq!(production_version(&slot_dir), "v1");

    // An unsigned manifest (the signature stripped) from a hub that serves it.
    let (fake_hub, fake_vehicle) = sessions().await;
    let mut stripped = reg.get(good).unwrap().manifest.unwrap();
    stripped.signature_hex.clear();
    let body = serde_json::to_vec(&stripped).unwrap();
    let _fake = fake_hub
        .declare_queryable(edge::models::manifest_key(good))
        .callback(move |q| {
            let body = body.clone();
            tokio::spawn(async move {
                q.reply(q.key_expr().clone(), body).await.unwrap();
            });
        })
        .await
        .unwrap();
    let e = fetcher(&fake_vehicle, &key, &slot_dir)
        .fetch_and_install(good, |_: &Progress| {})
        .await
        .unwrap_err();
    assert!(matches!(e, ModelError::Unsigned { .. }), "{e}");
    assert_eq!(link(), PathBuf::from("slots/b"));
    assert_eq!(production_version(&slot_dir), "v1");
}
