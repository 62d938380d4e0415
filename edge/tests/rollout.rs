//! The running agent follows signed model assignments and shadows the candidate (issue 9),
//! in-process: the test plays the hub on a Zenoh peer (signed assignments on
//! `hub/assignments/canary`, signed manifests and chunked files of exported model artifacts on
//! `hub/models/...`), `edge::agent::run` replays a short simulated drive at half speed with
//! a narrow `cpu` model.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ed25519_dalek::SigningKey;
use edge::agent::{Input, ModelRole, ReplaySpeed, RunOptions};
use edge::config::EdgeConfig;
use gridmap::recording::{ReadFilter, RecordingReader};
use model_registry::{
    ArtifactFile, Lineage, ModelAssignment, SignedManifest, VersionId, VersionManifest, signing,
};
use prost::Message;
use roadrunner::config::ModelConfig;
use rr_proto::roadrunner::v1::{MapSet, ShadowReport, VehicleStatus, map_source};
use sha2::{Digest, Sha256};

const GROUP: &str = "canary";
const VEHICLE: &str = "veh-ro";

/// A `cpu` model narrowed to a few channels for the 64 x 48 images of `record_small_drive`,
/// so that both models run on a 2-core machine within a frame period (untrained weights: the
/// test is about what runs where, not the maps' quality).
fn narrow_model() -> ModelConfig {
    let mut cfg = ModelConfig::cpu();
    cfg.image_width = 64;
    cfg.image_height = 48;
    cfg.lss_up_channels = 16;
    cfg.image_channels = 8;
    cfg.pillars.pfn_channels = 8;
    cfg.pillars.block_channels = [8, 16, 16];
    cfg.pillars.block_layers = [1, 1, 1];
    cfg.pillars.up_channels = 8;
    cfg.decoder.channels = [8, 16, 16];
    cfg.decoder.up_channels = [16, 8];
    cfg
}

fn sha256_hex(bytes: &[u8]) -> String {
    signing::hex(&Sha256::digest(bytes))
}

/// The signed manifest the registry would hand out for the artifact in `dir` as `version`.
fn signed_manifest(key: &SigningKey, version: u64, dir: &Path) -> SignedManifest {
    let file = |name: &str| {
        let bytes = std::fs::read(dir.join(name)).unwrap();
        ArtifactFile {
            name: name.into(),
            sha256: sha256_hex(&bytes),
            bytes: bytes.len() as u64,
        }
    };
    let weights = file(model_registry::WEIGHTS_FILE);
    let manifest = VersionManifest {
        format: model_registry::manifest::VERSION_MANIFEST_FORMAT.into(),
        version: VersionId(version),
        created_unix_s: 1,
        lineage: Lineage {
            dataset_snapshot: "none".into(),
            parent: None,
            training_config: serde_json::Value::Null,
            code_version: "test".into(),
        },
        weights_sha256: weights.sha256.clone(),
        files: vec![weights, file(model_registry::ARTIFACT_MANIFEST_FILE)],
        metrics: serde_json::Value::Null,
        key_id: signing::public_key_hex(key),
    };
    signing::sign_document(key, &manifest).unwrap()
}

fn assignment(
    key: &SigningKey,
    production: u64,
    candidate: Option<u64>,
    audit_seq: u64,
) -> Vec<u8> {
    let a = ModelAssignment {
        format: model_registry::ASSIGNMENT_FORMAT.into(),
        group: GROUP.into(),
        production: Some(VersionId(production)),
        candidate: candidate.map(VersionId),
        audit_seq,
        issued_unix_ms: 1,
        key_id: signing::public_key_hex(key),
    };
    serde_json::to_vec(&signing::sign_document(key, &a).unwrap()).unwrap()
}

/// The hub's side: model queryables over exported artifacts, the group's assignment.
struct TestHub {
    session: zenoh::Session,
    /// Every manifest key asked for, in order.
    manifest_queries: Arc<Mutex<Vec<String>>>,
    assignment: Arc<Mutex<Vec<u8>>>,
    _queryables: Vec<zenoh::query::Queryable<()>>,
}

impl TestHub {
    async fn start(
        endpoint: &str,
        models: BTreeMap<u64, (SignedManifest, PathBuf)>,
        assignment: Vec<u8>,
    ) -> Self {
        let mut config = zenoh::Config::default();
        config
            .insert_json5("listen/endpoints", &format!("[\"{endpoint}\"]"))
            .unwrap();
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        let session = zenoh::open(config).await.unwrap();
        let models = Arc::new(models);
        let manifest_queries: Arc<Mutex<Vec<String>>> = Arc::default();
        let assignment = Arc::new(Mutex::new(assignment));
        let handle = tokio::runtime::Handle::current();
        let version_of = |key: &str| -> Option<u64> {
            key.strip_prefix("hub/models/v")?
                .split('/')
                .next()?
                .parse()
                .ok()
        };
        let manifests = {
            let (models, queries, handle) =
                (models.clone(), manifest_queries.clone(), handle.clone());
            session
                .declare_queryable("hub/models/*/manifest")
                .callback(move |q| {
                    let key = q.key_expr().as_str().to_string();
                    queries.lock().unwrap().push(key.clone());
                    let doc = version_of(&key)
                        .and_then(|v| models.get(&v))
                        .map(|(m, _)| m.clone());
                    handle.spawn(async move {
                        match doc {
                            Some(d) => {
                                q.reply(q.key_expr().clone(), serde_json::to_vec(&d).unwrap())
                                    .await
                            }
                            None => q.reply_err(format!("no version behind {key}")).await,
                        }
                        .unwrap();
                    });
                })
                .await
                .unwrap()
        };
        let files = {
            let (models, handle) = (models.clone(), handle.clone());
            session
                .declare_queryable("hub/models/*/file/*")
                .callback(move |q| {
                    let key = q.key_expr().as_str().to_string();
                    let name = key.rsplit('/').next().unwrap().to_string();
                    let params = q.parameters();
                    let range = (
                        params.get("offset").map(str::to_string),
                        params.get("length").map(str::to_string),
                    );
                    let bytes = version_of(&key)
                        .and_then(|v| models.get(&v))
                        .ok_or_else(|| format!("no version behind {key}"))
                        .and_then(|(_, dir)| {
                            let all = std::fs::read(dir.join(&name)).map_err(|e| e.to_string())?;
                            let (o, l) = edge::upload::chunk_range(
                                range.0.as_deref(),
                                range.1.as_deref(),
                                all.len() as u64,
                            )?;
                            Ok(all[o as usize..(o + l) as usize].to_vec())
                        });
                    handle.spawn(async move {
                        match bytes {
                            Ok(b) => q.reply(q.key_expr().clone(), b).await,
                            Err(e) => q.reply_err(e).await,
                        }
                        .unwrap();
                    });
                })
                .await
                .unwrap()
        };
        let current = {
            let (assignment, handle) = (assignment.clone(), handle);
            session
                .declare_queryable(edge::keys::assignment_key(GROUP))
                .callback(move |q| {
                    let a = assignment.lock().unwrap().clone();
                    handle.spawn(async move {
                        q.reply(q.key_expr().clone(), a).await.unwrap();
                    });
                })
                .await
                .unwrap()
        };
        Self {
            session,
            manifest_queries,
            assignment,
            _queryables: vec![manifests, files, current],
        }
    }

    /// Puts `payload` on the group's assignment key (and answers it to later queries).
    async fn assign(&self, payload: Vec<u8>) {
        *self.assignment.lock().unwrap() = payload.clone();
        self.session
            .put(edge::keys::assignment_key(GROUP), payload)
            .await
            .unwrap();
    }

    /// Puts `payload` once without making it the answer to queries (a rogue's message).
    async fn inject(&self, payload: Vec<u8>) {
        self.session
            .put(edge::keys::assignment_key(GROUP), payload)
            .await
            .unwrap();
    }
}

fn collect<M: Message + Default + Send + 'static>(
    session: &zenoh::Session,
    key: String,
) -> (zenoh::pubsub::Subscriber<()>, Arc<Mutex<Vec<M>>>) {
    use zenoh::Wait;
    let got: Arc<Mutex<Vec<M>>> = Arc::default();
    let sink = got.clone();
    let sub = session
        .declare_subscriber(key)
        .callback(move |s| {
            if let Ok(m) = M::decode(s.payload().to_bytes().as_ref()) {
                sink.lock().unwrap().push(m);
            }
        })
        .wait()
        .unwrap();
    (sub, got)
}

fn map_version(m: &MapSet) -> (String, bool) {
    match m.source.as_ref().and_then(|s| s.kind.clone()) {
        Some(map_source::Kind::Roadrunner(src)) => (src.model_version, src.shadow),
        other => panic!("a RoadRunner map with source {other:?}"),
    }
}

async fn wait_for(what: &str, timeout: Duration, mut done: impl FnMut() -> bool) {
    let until = Instant::now() + timeout;
    while !done() {
        assert!(Instant::now() < until, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_agent_follows_signed_assignments_shadows_the_candidate_and_switches_production_live() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let drive = dir.join("drive.mcap");
    rr_tests::record_small_drive(&drive, 21, 10.0).unwrap();
    let exported = dir.join("exported");
    let artifact = exported.join("narrow");
    roadrunner::artifact::write_untrained_artifact(&artifact, &narrow_model(), None).unwrap();

    let hub_key = SigningKey::from_bytes(&[7; 32]);
    let rogue_key = SigningKey::from_bytes(&[9; 32]);
    let models: BTreeMap<u64, (SignedManifest, PathBuf)> = [1, 2, 3]
        .into_iter()
        .map(|v| {
            (
                v,
                (signed_manifest(&hub_key, v, &artifact), artifact.clone()),
            )
        })
        .collect();
    // v1 runs from the start: installed by hand as a plain production directory.
    let slot_dir = dir.join("models");
    let production = slot_dir.join("production");
    std::fs::create_dir_all(&production).unwrap();
    for f in model_registry::ARTIFACT_FILES {
        std::fs::copy(artifact.join(f), production.join(f)).unwrap();
    }
    std::fs::write(production.join("version"), "v1\n").unwrap();

    let endpoint = format!("tcp/127.0.0.1:{}", rr_tests::free_port());
    let hub = TestHub::start(&endpoint, models, assignment(&hub_key, 1, Some(2), 5)).await;
    let (_maps_sub, maps) =
        collect::<MapSet>(&hub.session, format!("fleet/{VEHICLE}/roadrunner/map"));
    let (_reports_sub, reports) = collect::<ShadowReport>(
        &hub.session,
        edge::keys::VehicleKeys::new(VEHICLE).shadow_report(),
    );
    let (_status_sub, statuses) =
        collect::<VehicleStatus>(&hub.session, format!("fleet/{VEHICLE}/status"));

    let spool = dir.join("spool");
    let config = EdgeConfig::parse(
        &format!(
            "[vehicle]\nid = \"{VEHICLE}\"\ngroup = \"{GROUP}\"\n[zenoh]\nconnect = [\"{endpoint}\"]\n\
             [spool]\ndir = \"{}\"\nquota_gib = 1.0\nsegment_mib = 64.0\n\
             [model]\nslot_dir = \"{}\"\ntrusted_key = \"{}\"\n\
             [shadow]\nreport_every_s = 2.0\nreport_every_m = 1000.0\nmax_delay_ms = 300.0\n",
            spool.display(),
            slot_dir.display(),
            signing::public_key_hex(&hub_key)
        ),
        Path::new("edge.toml"),
    )
    .unwrap();
    let agent = tokio::spawn(edge::agent::run(
        config,
        Input::Replay {
            path: drive,
            // Half speed: on a busy 2-core machine production alone can take longer than the
            // cameras' 100 ms, and shadow is skipped whenever a newer frame is due.
            speed: ReplaySpeed::Factor(0.5),
        },
        RunOptions {
            drive_id: "ro1".into(),
            xracer: xracer::XRacerConfig::preset("cpu").unwrap(),
            model_dir: None,
            candidate_dir: None,
            linger: Duration::ZERO,
        },
        Arc::new(AtomicBool::new(false)),
    ));

    // A rogue signs a newer assignment with its own key: refused, nothing fetched for it.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    hub.inject(assignment(&rogue_key, 9, None, 100)).await;

    // The start-up query got v2 as the candidate: reports come with it shadowing.
    wait_for(
        "a shadow report with the candidate",
        Duration::from_secs(20),
        || {
            reports.lock().unwrap().iter().any(|r| {
                r.frames_shadowed > 0
                    && r.candidate
                        .as_ref()
                        .is_some_and(|c| c.model_version == "v2")
            })
        },
    )
    .await;
    let maps_before_switch = maps.lock().unwrap().len();
    assert!(maps_before_switch > 0);
    // Production moves to v3 mid-drive; then an old assignment is replayed.
    hub.assign(assignment(&hub_key, 3, Some(2), 6)).await;
    wait_for("maps from v3", Duration::from_secs(20), || {
        maps.lock()
            .unwrap()
            .iter()
            .any(|m| map_version(m).0 == "v3")
    })
    .await;
    hub.inject(assignment(&hub_key, 1, None, 4)).await;

    let report = agent.await.unwrap().unwrap();
    println!("{report:#?}");

    // Refused: the rogue's (foreign key) and the replayed one (stale); v9 was never asked for.
    assert!(report.assignments.refused >= 2, "{:?}", report.assignments);
    assert!(
        report
            .rejected
            .get("assignment_refused")
            .copied()
            .unwrap_or(0)
            >= 2,
        "{:?}",
        report.rejected
    );
    assert!(
        !report.rejected.contains_key("model_refused"),
        "{:?}",
        report.rejected
    );
    let queried = hub.manifest_queries.lock().unwrap().clone();
    assert!(!queried.iter().any(|k| k.contains("/v9/")), "{queried:?}");
    assert!(
        queried.iter().any(|k| k == "hub/models/v3/manifest"),
        "{queried:?}"
    );
    assert!(!slot_dir.join("staging/v9").exists());

    // Production maps carry production's version only, v1 until the switch and v3 after it.
    let maps = maps.lock().unwrap().clone();
    let versions: Vec<String> = maps
        .iter()
        .map(|m| {
            let (v, shadow) = map_version(m);
            assert!(!shadow);
            v
        })
        .collect();
    let first_v3 = versions.iter().position(|v| v == "v3").unwrap();
    assert!(
        first_v3 >= maps_before_switch,
        "{first_v3} < {maps_before_switch}"
    );
    assert!(
        versions[..first_v3].iter().all(|v| v == "v1"),
        "{versions:?}"
    );
    assert!(
        versions[first_v3..].iter().all(|v| v == "v3"),
        "{versions:?}"
    );
    let switch = report
        .switches
        .iter()
        .find(|s| s.role == ModelRole::Production)
        .unwrap();
    assert_eq!(
        (switch.from.as_deref(), switch.to.as_deref()),
        (Some("v1"), Some("v3"))
    );
    assert!(
        report
            .switches
            .iter()
            .any(|s| s.role == ModelRole::Candidate
                && s.from.is_none()
                && s.to.as_deref() == Some("v2"))
    );
    assert_eq!(report.model.as_ref().map(|m| m.0.as_str()), Some("v3"));
    assert_eq!(report.candidate.as_deref(), Some("v2"));

    // Shadow reports: the candidate shadowed frames, production's numbers are production's.
    let reports = reports.lock().unwrap().clone();
    assert!(report.shadow.frames_shadowed > 0, "{:?}", report.shadow);
    assert!(report.shadow.candidate_ms_mean > 0.0);
    let shadowed: u64 = reports.iter().map(|r| r.frames_shadowed).sum();
    assert!(shadowed > 0 && shadowed <= report.shadow.frames_shadowed);
    for r in &reports {
        assert_eq!(r.vehicle_id, VEHICLE);
        if let Some(c) = &r.candidate {
            // With a candidate installed, every frame is shadowed or skipped.
            assert_eq!(
                r.frames_total,
                r.frames_shadowed + r.frames_skipped,
                "{r:?}"
            );
            assert_eq!(c.model_version, "v2");
            if r.frames_shadowed > 0 {
                assert!(c.latency_ms_mean > 0.0, "{c:?}");
            } else {
                assert_eq!(c.reliable_cells, 0);
                assert!(c.latency_ms_mean.is_nan());
            }
        } else {
            assert_eq!((r.frames_shadowed, r.frames_skipped), (0, 0), "{r:?}");
        }
        let p = r.production.as_ref().unwrap();
        assert!(p.model_version == "v1" || p.model_version == "v3", "{p:?}");
    }
    assert!(
        reports
            .iter()
            .any(|r| r.production.as_ref().unwrap().model_version == "v3" && r.candidate.is_some())
    );
    // Scored against X-Racer: some reliable cells were compared.
    assert!(
        reports
            .iter()
            .filter_map(|r| r.candidate.as_ref())
            .any(|c| c.reliable_cells > 0 && c.traversability_mse.is_finite())
    );

    // The status says what runs.
    let statuses = statuses.lock().unwrap().clone();
    assert!(
        statuses
            .iter()
            .any(|s| s.production_model == "v3" && s.candidate_model == "v2" && s.group == GROUP),
        "{:?}",
        statuses
            .iter()
            .map(|s| (&s.production_model, &s.candidate_model))
            .collect::<Vec<_>>()
    );

    // On disk: v3 in production, the candidate reinstalled beside it, the assignment recorded.
    let state = edge::models::read_state(&slot_dir).unwrap().unwrap();
    assert_eq!(state.active.version, VersionId(3));
    assert_eq!(state.candidate.map(|c| c.version), Some(VersionId(2)));
    assert_eq!(
        edge::models::find_version(&slot_dir, VersionId(2)).map(|s| s.slot),
        Some(state.active.slot.other())
    );
    let applied = edge::rollout::read_applied(&slot_dir).unwrap().unwrap();
    assert_eq!((applied.group.as_str(), applied.audit_seq), (GROUP, 6));

    // Every report is in the spool, for the hub.
    let mut spooled = 0u64;
    for e in std::fs::read_dir(spool.join("segments")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "mcap") {
            let r = RecordingReader::open(&p).unwrap();
            for m in r.read(&ReadFilter::new().topic(edge::shadow::SHADOW_REPORT_TOPIC)) {
                ShadowReport::decode(m.unwrap().data.as_slice()).unwrap();
                spooled += 1;
            }
        }
    }
    assert_eq!(spooled, report.shadow.reports);
    assert!(reports.len() as u64 <= spooled);
}

/// Runs the agent offline (no hub) on `drive` with `spool` and the given production model and
/// candidate (artifact directories); segments of 1 s, reports every 2 s.
async fn run_offline(
    dir: &Path,
    drive: &Path,
    (drive_id, production, candidate): (&str, &Path, Option<&Path>),
) -> edge::agent::RunReport {
    let config = EdgeConfig::parse(
        &format!(
            "[vehicle]\nid = \"{VEHICLE}\"\ngroup = \"{GROUP}\"\n[zenoh]\nconnect = []\n\
             [spool]\ndir = \"{}\"\nsegment_seconds = 1.0\nflush_seconds = 0.25\n\
             [model]\nslot_dir = \"{}\"\n\
             [shadow]\nreport_every_s = 2.0\nreport_every_m = 1000.0\nclip_s = 0.3\nmax_load = 1.0\nmax_delay_ms = 300.0\n",
            dir.join("spool").display(),
            dir.join("models").display(),
        ),
        Path::new("edge.toml"),
    )
    .unwrap();
    edge::agent::run(
        config,
        Input::Replay {
            path: drive.to_path_buf(),
            speed: ReplaySpeed::Factor(0.5),
        },
        RunOptions {
            drive_id: drive_id.into(),
            xracer: xracer::XRacerConfig::preset("cpu").unwrap(),
            model_dir: Some(production.to_path_buf()),
            candidate_dir: candidate.map(Path::to_path_buf),
            linger: Duration::ZERO,
        },
        Arc::new(AtomicBool::new(false)),
    )
    .await
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_disagreeing_candidate_marks_clips_whose_segments_lead_the_upload() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let production = dir.join("production-artifact");
    roadrunner::artifact::write_untrained_artifact(&production, &narrow_model(), None).unwrap();
    // Both traversability heads made constant: production risk sigmoid(−20) ≈ 0 in every cell,
    // the candidate (the same network otherwise) sigmoid(20) ≈ 1, so every shadowed frame
    // disagrees in every cell. An untrained head cannot be relied on for either side: its
    // logits spread over tens, and draws in CI left the candidate (with a +20 bias alone)
    // below the hazard threshold, or production above it, on every frame.
    rr_tests::set_traversability_constant(&production, -20.0).unwrap();
    let candidate = dir.join("candidate-artifact");
    std::fs::create_dir_all(&candidate).unwrap();
    for f in model_registry::ARTIFACT_FILES {
        std::fs::copy(production.join(f), candidate.join(f)).unwrap();
    }
    rr_tests::set_traversability_constant(&candidate, 20.0).unwrap();

    // 1. A drive with production alone: nothing to mark; its segments stay unuploaded.
    let first = dir.join("first.mcap");
    rr_tests::record_small_drive(&first, 24, 10.0).unwrap();
    let r1 = run_offline(dir, &first, ("clips-1", &production, None)).await;
    assert_eq!(r1.shadow.events, 0, "{:?}", r1.shadow);
    assert_eq!(r1.spool.clips_marked, 0);
    // 2. A later, shorter drive with the disagreeing candidate in shadow. (Replayed drives keep
    // their recorded times, which start at the same instant, so this drive's clips also lie over
    // the first drive's first seconds; its later seconds stay unmarked.)
    let second = dir.join("second.mcap");
    rr_tests::record_small_drive(&second, 25, 4.0).unwrap();
    let r2 = run_offline(dir, &second, ("clips-2", &production, Some(&candidate))).await;
    assert!(r2.shadow.frames_shadowed > 0, "{:?}", r2.shadow);
    assert!(r2.shadow.events > 0, "{:?}", r2.shadow);
    // Every event's clip reached the spool.
    assert_eq!(r2.spool.clips_marked, r2.shadow.events, "{:?}", r2.spool);

    let (spool, _) = edge::spool::Spooler::open(edge::spool::SpoolConfig::new(
        dir.join("spool"),
        VEHICLE,
        "check",
    ))
    .unwrap();
    assert_eq!(spool.clips().len() as u64, r2.shadow.events);
    let pending = edge::upload::UploadView::of(&spool).pending;
    let from = |e: &edge::spool::SegmentEntry, drive: &str| e.manifest.segment_id.contains(drive);
    // Marked exactly where a clip lies over the segment's time range.
    for e in &pending {
        let (start, end) = (
            rr_proto::timestamp_to_nanos(e.manifest.start_time.as_ref().unwrap()).unwrap(),
            rr_proto::timestamp_to_nanos(e.manifest.end_time.as_ref().unwrap()).unwrap(),
        );
        let overlaps = spool.clips().iter().any(|c| c.overlaps(start, end));
        assert_eq!(e.marked, overlaps, "{}", e.manifest.segment_id);
    }
    let marked = pending.iter().filter(|e| e.marked).count();
    assert!(
        pending.iter().any(|e| e.marked && from(e, "clips-2")),
        "{pending:?}"
    );
    assert!(
        pending.iter().any(|e| !e.marked && from(e, "clips-1")),
        "{pending:?}"
    );
    // The marked ones are offered first...
    assert!(pending[..marked].iter().all(|e| e.marked), "{pending:?}");
    assert!(pending[marked..].iter().all(|e| !e.marked));
    // ...ahead of the first drive's unmarked segments, which oldest-first would send before
    // any of the second drive's.
    let oldest_first: Vec<&str> = spool
        .pending()
        .map(|e| e.manifest.segment_id.as_str())
        .collect();
    let position = |id: &str| oldest_first.iter().position(|x| *x == id).unwrap();
    let first_unmarked = pending[marked..]
        .iter()
        .map(|e| position(&e.manifest.segment_id))
        .min()
        .unwrap();
    assert!(
        pending[..marked]
            .iter()
            .any(|e| position(&e.manifest.segment_id) > first_unmarked),
        "{oldest_first:?}"
    );
}
