//! `kill -9` of the hub at random points of its work (seeded: `RR_CRASH_SEED`), with two
//! vehicles uploading: during the segment ingest, during labelling, while a training job runs,
//! and right after a version is registered (while it is gated). After every kill, before the
//! restart, what is on disk must be whole: `rr-hub verify` and `rr-registry verify` pass, every
//! segment a vehicle holds an acknowledgement for is in the catalogue, and every registry
//! version has a legal status. After the last restart the flywheel must finish: every segment
//! ingested exactly once, one snapshot, one version, registered and gated.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod rig;

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use rig::{Hub, Rig, finish_with_verdict, run_json, run_ok};

/// SplitMix64: the kill delays, reproducible from the printed seed.
struct Delays(u64);

impl Delays {
    fn next_ms(&mut self, max_ms: u64) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        (z ^ (z >> 31)) % (max_ms + 1)
    }
}

/// What must hold after a kill, before the restart.
fn check_whole(rig: &Rig, moment: &str) {
    let data = rig.data.to_str().unwrap();
    run_ok("rr-hub", &["verify", "--data", data]);
    let cat = run_json("rr-hub", &["catalogue", "--json", "--data", data]);
    let catalogued: BTreeSet<(String, u64)> = cat["drives"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| {
            (
                d["vehicle"].as_str().unwrap().to_string(),
                d["segments"].as_u64().unwrap(),
            )
        })
        .collect();
    for (v, _, _) in &rig.vehicles {
        let acked = rig.spool_segments(v).iter().filter(|(_, a)| *a).count() as u64;
        let in_catalogue = catalogued
            .iter()
            .find(|(cv, _)| cv == v)
            .map_or(0, |(_, n)| *n);
        assert!(
            in_catalogue >= acked,
            "after the kill {moment}: {v} holds {acked} acknowledged segments, the catalogue {in_catalogue}"
        );
    }
    let reg = rig.data.join("registry");
    if reg.join("registry.sled").exists() {
        let reg = reg.to_str().unwrap();
        run_ok("rr-registry", &["--dir", reg, "verify"]);
        let list = run_json("rr-registry", &["--dir", reg, "list", "--json"]);
        for v in list.as_array().unwrap() {
            let s = v["status"]["state"].as_str().unwrap();
            assert!(
                ["training", "failed", "registered", "validated", "rejected"].contains(&s),
                "after the kill {moment}: {v}"
            );
            if s != "training" && s != "failed" {
                assert!(
                    v["weights_sha256"].is_string(),
                    "after the kill {moment}: {v}"
                );
            }
        }
    }
}

fn kill_at(rig: &Rig, hub: Hub, moment: &str, delay_ms: u64) -> Hub {
    std::thread::sleep(Duration::from_millis(delay_ms));
    eprintln!("kill -9 of the hub {moment} (+{delay_ms} ms)");
    hub.kill9();
    check_whole(rig, moment);
    rig.start_hub()
}

#[test]
fn kill_9_of_the_hub_during_ingest_labels_training_and_registration_loses_nothing() {
    let seed: u64 = std::env::var("RR_CRASH_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20261218);
    eprintln!("RR_CRASH_SEED={seed}");
    let mut delays = Delays(seed);
    // 20 steps: the job runs long enough (about a second a step) to be killed mid-way.
    let rig = Rig::new(16.0, 20);
    let mut hub = rig.start_hub();
    let edges = rig.start_edges(300);
    let started = Instant::now();
    let wait = |hub: &mut Hub, what: &[&str], secs: u64| {
        if hub.wait_for(what, Duration::from_secs(secs)).is_none() {
            panic!("no {what:?} within {secs} s; hub log:\n{}", hub.text());
        }
    };

    // 1. During the ingest: after the first stored segment, while the next ones arrive.
    wait(&mut hub, &["stored segment"], 60);
    let d = delays.next_ms(3000);
    hub = kill_at(&rig, hub, "during the ingest", d);
    // 2. During labelling.
    wait(&mut hub, &["labels: labelled segment"], 120);
    let d = delays.next_ms(1500);
    hub = kill_at(&rig, hub, "during labelling", d);
    // 3. While the training job runs (the local child is killed with the hub's restart).
    wait(&mut hub, &["flywheel: training started"], 240);
    let d = delays.next_ms(4000);
    hub = kill_at(&rig, hub, "while training", d);
    // 4. Right after the version is registered, while the gate runs.
    wait(&mut hub, &["flywheel: registered"], 300);
    let d = delays.next_ms(500);
    hub = kill_at(&rig, hub, "after registration", d);

    finish_with_verdict(hub, edges, Duration::from_secs(300));
    eprintln!("done in {:.0} s", started.elapsed().as_secs_f64());
    check_whole(&rig, "at the end");

    // Every segment of both vehicles arrived exactly once and is acknowledged.
    let ingest_log = std::fs::read_to_string(rig.data.join("ingest.jsonl")).unwrap();
    let mut seen = BTreeSet::new();
    for line in ingest_log.lines().filter(|l| !l.trim().is_empty()) {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let id = v["segment_id"].as_str().unwrap().to_string();
        assert!(seen.insert(id.clone()), "{id} ingested twice");
    }
    let data = rig.data.to_str().unwrap();
    let cat = run_json("rr-hub", &["catalogue", "--json", "--data", data]);
    let mut total = 0;
    for (v, _, _) in &rig.vehicles {
        let segments = rig.spool_segments(v);
        assert!(
            segments.iter().all(|(_, acked)| *acked),
            "{v}: unacknowledged segments"
        );
        for (m, _) in &segments {
            assert!(
                seen.contains(&m.segment_id),
                "{} not ingested",
                m.segment_id
            );
        }
        total += segments.len();
    }
    assert_eq!(seen.len(), total);
    assert_eq!(cat["totals"]["segments"].as_u64().unwrap() as usize, total);
    assert_eq!(cat["snapshots"].as_array().unwrap().len(), 1, "{cat}");
    // One version, trained on the snapshot (its job resumed after the kill), registered once.
    let reg = rig.data.join("registry");
    let reg = reg.to_str().unwrap();
    let list = run_json("rr-registry", &["--dir", reg, "list", "--json"]);
    let versions = list.as_array().unwrap();
    assert_eq!(versions.len(), 1, "{list}");
    let state = versions[0]["status"]["state"].as_str().unwrap();
    assert!(state == "validated" || state == "rejected", "{list}");
    assert_eq!(
        versions[0]["dataset_snapshot"], cat["snapshots"][0]["id"],
        "{list}"
    );
    let audit = run_json("rr-registry", &["--dir", reg, "audit", "--json"]);
    let registered = audit
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| {
            e["action"]
                .as_str()
                .is_some_and(|a| a.contains("registered"))
        })
        .count();
    assert_eq!(registered, 1, "{audit}");
    let job_log = std::fs::read_to_string(rig.data.join("jobs/job-000001/log.txt")).unwrap();
    assert!(
        job_log.matches("(local) at unix ms").count() >= 2,
        "the job ran again after the kill:\n{job_log}"
    );
}
