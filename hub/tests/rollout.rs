//! The rollout controller end to end, in-process: a real registry with two small `cpu`
//! versions, `hub::rollout::run` on the hub's Zenoh session, and a second session playing the
//! vehicles (VehicleStatus with their group, synthetic ShadowReports) and reading the signed
//! assignments. v1 is rolled out canary -> default on shadow evidence; the controller is
//! stopped and reopened over the same data mid-stage and resumes without a second promotion;
//! a forced v2 whose production reports regress is rolled back to v1, with the audit entries
//! checked.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use hub::catalogue::{CATALOGUE_DIR, Catalogue};
use hub::rollout::{Phase, ROLLBACK_PREFIX, ROLLOUT_ACTOR, RolloutConfig, RolloutController};
use model_registry::{AuditAction, AuditEntry, Lineage, ModelAssignment, Registry, VersionId};
use prost::Message;
use rr_proto::roadrunner::v1::{HazardBandAgreement, ModelAgreement, ShadowReport, VehicleStatus};

fn register(reg: &Registry, artifact: &Path, validated: bool) -> VersionId {
    let v = reg
        .begin(Lineage {
            dataset_snapshot: "none".into(),
            parent: None,
            training_config: serde_json::Value::Null,
            code_version: "test".into(),
        })
        .unwrap();
    reg.register(v, artifact).unwrap();
    if validated {
        reg.attach_gate_report(v, serde_json::json!({"test": true}), true, "passed")
            .unwrap();
    }
    v
}

fn config() -> RolloutConfig {
    RolloutConfig {
        min_distance_m: 50.0,
        watch_distance_m: 50.0,
        assignment_period_s: 0.2,
        ..RolloutConfig::default()
    }
}

fn agreement(v: VersionId, mse: f64) -> ModelAgreement {
    ModelAgreement {
        model_version: v.to_string(),
        traversability_mse: mse,
        elevation_mae_m: 0.1,
        reliable_cells: 400,
        hazard_bands: vec![HazardBandAgreement {
            min_distance_m: 0.0,
            max_distance_m: 10.0,
            precision: 0.9,
            recall: 0.9,
            f1: 0.9,
            cells: 40,
        }],
        latency_ms_mean: 30.0,
    }
}

/// The hub's side: the controller over `data`'s registry and catalogue, running on `session`.
struct Hub {
    controller: Arc<RolloutController>,
    stop: tokio::sync::watch::Sender<bool>,
    task: tokio::task::JoinHandle<Result<(), hub::rollout::RolloutError>>,
}

fn open_controller(data: &Path) -> Arc<RolloutController> {
    let registry = Arc::new(Registry::open_with_key_file(&data.join("registry")).unwrap());
    let catalogue = Catalogue::open(data.join(CATALOGUE_DIR)).unwrap();
    Arc::new(RolloutController::open(registry, catalogue.db(), config()).unwrap())
}

impl Hub {
    fn start(session: &zenoh::Session, data: &Path) -> Self {
        let controller = open_controller(data);
        let (stop, rx) = tokio::sync::watch::channel(false);
        let task = tokio::spawn(hub::rollout::run(session.clone(), controller.clone(), rx));
        Self {
            controller,
            stop,
            task,
        }
    }

    async fn stop(self) {
        self.stop.send(true).unwrap();
        tokio::time::timeout(Duration::from_secs(5), self.task)
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        // The last handle: the registry and the catalogue close with it.
        assert_eq!(Arc::strong_count(&self.controller), 1);
    }
}

/// The fleet's side: vehicles publishing status and reports, and the assignments they see.
struct Fleet {
    session: zenoh::Session,
    seen: Arc<Mutex<BTreeMap<String, ModelAssignment>>>,
    _sub: zenoh::pubsub::Subscriber<()>,
    clock_s: Mutex<u64>,
}

impl Fleet {
    async fn new(session: zenoh::Session, trusted: String) -> Self {
        let seen: Arc<Mutex<BTreeMap<String, ModelAssignment>>> = Arc::default();
        let s = seen.clone();
        let sub = session
            .declare_subscriber("hub/assignments/*")
            .callback(move |sample| {
                let doc: model_registry::SignedDocument =
                    serde_json::from_slice(&sample.payload().to_bytes()).unwrap();
                let a = model_registry::signing::verify_assignment(&doc, &trusted).unwrap();
                assert_eq!(
                    sample.key_expr().as_str(),
                    format!("hub/assignments/{}", a.group)
                );
                let mut seen = s.lock().unwrap();
                if let Some(old) = seen.get(&a.group) {
                    assert!(a.audit_seq >= old.audit_seq, "audit_seq went back");
                }
                seen.insert(a.group.clone(), a);
            })
            .await
            .unwrap();
        Self {
            session,
            seen,
            _sub: sub,
            clock_s: Mutex::new(1000),
        }
    }

    async fn status(&self, vehicle: &str, group: &str) {
        let s = VehicleStatus {
            vehicle_id: vehicle.into(),
            group: group.into(),
            ..VehicleStatus::default()
        };
        self.session
            .put(format!("fleet/{vehicle}/status"), s.encode_to_vec())
            .await
            .unwrap();
    }

    /// `n` reports of `each_m` metres from `vehicle`, 10 s windows one after the other.
    async fn reports(
        &self,
        vehicle: &str,
        n: usize,
        each_m: f64,
        candidate: Option<ModelAgreement>,
        production: Option<ModelAgreement>,
    ) {
        for _ in 0..n {
            let end = {
                let mut c = self.clock_s.lock().unwrap();
                *c += 10;
                *c
            };
            let r = ShadowReport {
                vehicle_id: vehicle.into(),
                window_start: Some(rr_proto::timestamp_from_nanos((end - 10) * 1_000_000_000)),
                window_end: Some(rr_proto::timestamp_from_nanos(end * 1_000_000_000)),
                distance_m: each_m,
                frames_total: 100,
                frames_shadowed: 90,
                frames_skipped: 10,
                candidate: candidate.clone(),
                production: production.clone(),
                events: Vec::new(),
            };
            self.session
                .put(format!("fleet/{vehicle}/shadow/report"), r.encode_to_vec())
                .await
                .unwrap();
        }
    }

    fn assignment(&self, group: &str) -> Option<ModelAssignment> {
        self.seen.lock().unwrap().get(group).cloned()
    }

    async fn wait_assignment(
        &self,
        group: &str,
        production: Option<VersionId>,
        candidate: Option<VersionId>,
    ) -> ModelAssignment {
        let deadline = Instant::now() + Duration::from_secs(15);
        loop {
            if let Some(a) = self.assignment(group)
                && (a.production, a.candidate) == (production, candidate)
            {
                return a;
            }
            assert!(
                Instant::now() < deadline,
                "{group}: expected production {production:?} candidate {candidate:?}, last seen {:?}",
                self.assignment(group)
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

/// Publishes `vehicle`'s status (as an agent does, repeatedly) until the controller knows its
/// group.
async fn wait_group(fleet: &Fleet, c: &RolloutController, vehicle: &str, group: &str) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while c.group_of(vehicle).as_deref() != Some(group) {
        assert!(Instant::now() < deadline, "no status from {vehicle}");
        fleet.status(vehicle, group).await;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn alias_entries(reg: &Registry, group: &str, alias: &str) -> Vec<AuditEntry> {
    reg.audit(0)
        .unwrap()
        .into_iter()
        .filter(|e| e.group.as_deref() == Some(group) && e.alias.as_deref() == Some(alias))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shadow_evidence_promotes_group_by_group_a_restart_resumes_and_a_regression_rolls_back() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("hub");
    let key_id = {
        let reg = Registry::open_with_key_file(&data.join("registry")).unwrap();
        let narrow = tmp.path().join("narrow");
        roadrunner::artifact::write_untrained_artifact(&narrow, &common::narrow_cpu_model(), None)
            .unwrap();
        let mut other = common::narrow_cpu_model();
        other.decoder.channels = [8, 8, 16];
        let bad = tmp.path().join("bad");
        roadrunner::artifact::write_untrained_artifact(&bad, &other, None).unwrap();
        assert_eq!(register(&reg, &narrow, true), VersionId(1));
        // v2 never passed the gate: only a forced promotion puts it anywhere.
        assert_eq!(register(&reg, &bad, false), VersionId(2));
        reg.key_id().to_string()
    };
    let (v1, v2) = (VersionId(1), VersionId(2));
    let endpoint = common::local_endpoint();
    let hub_session = common::hub_session(&endpoint).await;
    let fleet = Fleet::new(common::vehicle_session(&endpoint).await, key_id.clone()).await;
    tokio::time::sleep(Duration::from_millis(300)).await;

    // auto_start: v1 (validated, never aliased) becomes canary's candidate.
    let h = Hub::start(&hub_session, &data);
    let a = fleet.wait_assignment("canary", None, Some(v1)).await;
    assert!(a.audit_seq > 0);
    assert_eq!(a.key_id, key_id);
    fleet.wait_assignment("default", None, None).await;
    // The queryable answers an agent that starts later, signed.
    let replies = fleet
        .session
        .get("hub/assignments/canary")
        .timeout(Duration::from_secs(5))
        .await
        .unwrap();
    let reply = replies.recv_async().await.unwrap();
    let doc: model_registry::SignedDocument =
        serde_json::from_slice(&reply.result().unwrap().payload().to_bytes()).unwrap();
    let queried = model_registry::signing::verify_assignment(&doc, &key_id).unwrap();
    assert_eq!(
        (queried.candidate, queried.audit_seq),
        (Some(v1), a.audit_seq)
    );

    wait_group(&fleet, &h.controller, "car-c", "canary").await;
    wait_group(&fleet, &h.controller, "car-d", "default").await;
    // A default vehicle's reports about v1 do not count for canary (default has no candidate),
    // and neither do reports about another candidate.
    fleet
        .reports("car-d", 3, 20.0, Some(agreement(v1, 0.001)), None)
        .await;
    fleet
        .reports("car-c", 3, 20.0, Some(agreement(v2, 0.001)), None)
        .await;
    // 4 x 12 m = 48 m < 50 m: still shadowing.
    fleet
        .reports("car-c", 4, 12.0, Some(agreement(v1, 0.010)), None)
        .await;
    tokio::time::sleep(Duration::from_millis(800)).await;
    let s = &h.controller.stages().unwrap()[0];
    assert_eq!(s.phase, "shadow");
    let ev = s.shadow.as_ref().unwrap();
    assert_eq!(ev.reports, 4);
    assert!((ev.distance_m - 48.0).abs() < 1e-9, "{}", ev.distance_m);
    assert!(
        h.controller
            .evidence_of("default", Phase::Shadow, v1)
            .unwrap()
            .is_empty()
    );

    // One more 12 m window: 60 m at MSE 0.01 <= 0.05 (no production yet): promoted, widened.
    fleet
        .reports("car-c", 1, 12.0, Some(agreement(v1, 0.010)), None)
        .await;
    fleet.wait_assignment("canary", Some(v1), None).await;
    fleet.wait_assignment("default", None, Some(v1)).await;
    let reg = h.controller.registry();
    let promoted = alias_entries(reg, "canary", "production");
    assert_eq!(promoted.len(), 1);
    assert_eq!(promoted[0].actor, ROLLOUT_ACTOR);
    assert_eq!((promoted[0].from, promoted[0].to), (None, Some(v1)));
    assert!(
        promoted[0].reason.contains("60 m") && promoted[0].reason.contains("0.01000"),
        "{}",
        promoted[0].reason
    );

    // Canary's production is watched: 60 m at 0.011 (its shadow phase: 0.010; limit 0.012).
    fleet
        .reports("car-c", 5, 12.0, None, Some(agreement(v1, 0.011)))
        .await;
    // Default shadows v1 for 30 m, then the controller is stopped and reopened.
    fleet
        .reports("car-d", 3, 10.0, Some(agreement(v1, 0.012)), None)
        .await;
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let e = h
            .controller
            .evidence_of("default", Phase::Shadow, v1)
            .unwrap();
        let w = h
            .controller
            .evidence_of("canary", Phase::Production, v1)
            .unwrap();
        if e.first().is_some_and(|e| e.reports == 3) && w.first().is_some_and(|w| w.reports == 5) {
            break;
        }
        assert!(Instant::now() < deadline, "{e:?} {w:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let seq_before = fleet.assignment("default").unwrap().audit_seq;
    h.stop().await;

    let h = Hub::start(&hub_session, &data);
    wait_group(&fleet, &h.controller, "car-c", "canary").await;
    wait_group(&fleet, &h.controller, "car-d", "default").await;
    let stages = h.controller.stages().unwrap();
    let kept = stages[1].shadow.as_ref().unwrap();
    assert_eq!((kept.version, kept.reports), (v1, 3));
    assert!((kept.distance_m - 30.0).abs() < 1e-9);
    assert_eq!(stages[0].phase, "watch_passed");
    assert_eq!(stages[0].production, Some(v1));
    // Nothing moved on the restart.
    tokio::time::sleep(Duration::from_millis(600)).await;
    assert_eq!(fleet.assignment("default").unwrap().audit_seq, seq_before);
    // 30 m + 30 m: default promotes v1, once.
    fleet
        .reports("car-d", 3, 10.0, Some(agreement(v1, 0.012)), None)
        .await;
    fleet.wait_assignment("default", Some(v1), None).await;
    tokio::time::sleep(Duration::from_millis(600)).await;
    let reg = h.controller.registry();
    assert_eq!(alias_entries(reg, "default", "production").len(), 1);
    assert_eq!(alias_entries(reg, "canary", "production").len(), 1);

    // An operator forces the bad v2 into canary (no shadow evidence); widened to default's
    // shadow as forced.
    h.controller
        .promote(v2, "canary", true, "alice@ops", "hotfix for the fog issue")
        .unwrap();
    fleet.wait_assignment("canary", Some(v2), None).await;
    fleet.wait_assignment("default", Some(v1), Some(v2)).await;
    let forced = alias_entries(reg, "canary", "production").pop().unwrap();
    assert_eq!(forced.actor, "alice@ops");
    assert!(forced.forced);
    assert_eq!((forced.from, forced.to), (Some(v1), Some(v2)));

    // Its production reports regress: 0.030 vs v1's measured 0.011 in canary (limit 0.0132).
    fleet
        .reports("car-c", 5, 12.0, None, Some(agreement(v2, 0.030)))
        .await;
    fleet.wait_assignment("canary", Some(v1), None).await;
    fleet.wait_assignment("default", Some(v1), None).await;
    let rollback = alias_entries(reg, "canary", "production").pop().unwrap();
    assert_eq!(rollback.actor, ROLLOUT_ACTOR);
    assert_eq!(rollback.action, AuditAction::AliasMoved);
    assert_eq!((rollback.from, rollback.to), (Some(v2), Some(v1)));
    assert!(
        rollback.reason.starts_with(ROLLBACK_PREFIX),
        "{}",
        rollback.reason
    );
    assert!(
        rollback.reason.contains("0.03000")
            && rollback.reason.contains("0.01100")
            && rollback.reason.contains("previous production v1"),
        "{}",
        rollback.reason
    );
    let stopped = alias_entries(reg, "default", "candidate").pop().unwrap();
    assert_eq!(stopped.action, AuditAction::AliasRemoved);
    assert_eq!(stopped.from, Some(v2));
    assert!(
        stopped.reason.contains("rolled back in canary"),
        "{}",
        stopped.reason
    );
    // The rollback is final: nothing moves again.
    let seq = reg.audit(0).unwrap().len();
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert_eq!(h.controller.registry().audit(0).unwrap().len(), seq);
    assert!(h.controller.registry().verify().unwrap().is_ok());
    h.stop().await;
    hub_session.close().await.unwrap();
}
