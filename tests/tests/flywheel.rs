//! The hub's flywheel as separate processes on localhost: two `rr-edge` agents replay simulated
//! drives and upload their spools to one `rr-hub serve`, which ingests them, labels every
//! segment, cuts a snapshot (one drive's world held out as the test split), trains a small
//! model with `rr-train` (a few steps), gates it against X-Racer on the test split and
//! registers it, signed. Then the stopped hub's catalogue, registry and job log are read back
//! with `rr-hub catalogue`, `rr-registry` and the files, and checked against the vehicles'
//! spools.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod rig;

use std::time::Duration;

use rig::{Rig, run_json, run_ok, wait_for_verdict};
use serde_json::Value;

#[test]
fn two_vehicles_feed_the_hub_which_labels_cuts_trains_gates_and_registers() {
    let rig = Rig::new(16.0, 4);
    let mut hub = rig.start_hub();
    let mut edges = rig.start_edges(120);
    // The hub's log tells when the version is gated; the registry is read after the stop.
    wait_for_verdict(&mut hub, &mut edges, Duration::from_secs(600));

    // While the hub runs, an operator sees the job with its progress, and asks for training.
    let jobs = run_json("rr-hub", &["jobs", "--json", "--connect", &rig.endpoint]);
    let job = &jobs.as_array().unwrap()[0];
    assert_eq!(job["id"], "job-000001", "{jobs}");
    assert_eq!(job["status"]["state"], "succeeded", "{jobs}");
    assert_eq!(job["progress"]["step"], 4, "{jobs}");
    assert_eq!(job["progress"]["steps"], 4, "{jobs}");
    let out = std::process::Command::new(rr_tests::workspace_binary("rr-hub"))
        .args(["train", "--connect", &rig.endpoint])
        .args(["--actor", "tester", "--reason", "retrain on demand"])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{said}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(said.contains("job-000002") && said.contains("v2"), "{said}");
    hub.stop();
    let data = rig.data.to_str().unwrap();

    // The catalogue: both vehicles, every segment each spooled, one snapshot with a test split.
    let cat = run_json("rr-hub", &["catalogue", "--json", "--data", data]);
    let vehicles = cat["vehicles"].as_array().unwrap();
    assert_eq!(vehicles.len(), 2, "{cat}");
    for (v, _, _) in &rig.vehicles {
        let segments = rig.spool_segments(v);
        let rec = vehicles
            .iter()
            .find(|x| x["vehicle"] == v.as_str())
            .unwrap();
        assert_eq!(
            rec["segments"].as_u64().unwrap() as usize,
            segments.len(),
            "{v}"
        );
        let m: f64 = segments.iter().map(|(m, _)| m.distance_m).sum();
        assert!((rec["distance_m"].as_f64().unwrap() - m).abs() < 1e-6);
    }
    let snaps = cat["snapshots"].as_array().unwrap();
    assert_eq!(snaps.len(), 1, "{cat}");
    let snap = &snaps[0];
    let samples = |k: &str| snap["samples"][k].as_u64().unwrap();
    assert!(samples("train") > 50, "{snap}");
    assert!(samples("test") > 50, "{snap}");
    assert_eq!(
        cat["totals"]["labelled_samples"].as_u64().unwrap(),
        samples("train") + samples("val") + samples("test")
    );
    let snapshot_id = snap["id"].as_str().unwrap();

    // The registry: one version, trained on that snapshot, registered, signed, gated.
    let reg = rig.data.join("registry");
    let reg = reg.to_str().unwrap();
    let list = run_json("rr-registry", &["--dir", reg, "list", "--json"]);
    let versions = list.as_array().unwrap();
    // v1 from the snapshot; v2, the operator's, begun and queued (the stop requeued its job).
    assert_eq!(versions.len(), 2, "{list}");
    assert_eq!(versions[1]["status"]["state"], "training", "{list}");
    assert_eq!(versions[1]["dataset_snapshot"], snapshot_id, "{list}");
    let v = &versions[0];
    assert_eq!(v["dataset_snapshot"], snapshot_id);
    // The registered weights are the job's, content-addressed.
    let artifact: Value = serde_json::from_slice(
        &std::fs::read(rig.data.join("jobs/job-000001/artifact/manifest.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(v["weights_sha256"], artifact["weights_sha256"]);
    assert_eq!(artifact["training"]["steps"], 4);
    let status = v["status"].to_string();
    assert!(
        status.contains("validated") || status.contains("rejected"),
        "{v}"
    );
    run_ok("rr-registry", &["--dir", reg, "verify"]);
    // The gate scored the candidate and X-Racer on the test split with real numbers.
    let shown = run_json("rr-registry", &["--dir", reg, "show", "v1", "--json"]);
    let report: Value =
        serde_json::from_str(shown["gate_report"]["manifest_json"].as_str().unwrap()).unwrap();
    let text = report.to_string();
    assert!(text.contains("\"test\""), "{text}");
    assert_eq!(report["version"], 1, "{text}");
    let sources = report["report"]["sources"]
        .as_array()
        .unwrap_or_else(|| panic!("no sources in the gate report: {text}"));
    let names: Vec<&str> = sources
        .iter()
        .map(|s| s["source"].as_str().unwrap())
        .collect();
    assert!(names.contains(&"xracer") && names.len() == 2, "{names:?}");
    for s in sources {
        let mse = s["headline"]["traversability_mse"].as_f64().unwrap();
        let mae = s["headline"]["elevation_mae"].as_f64().unwrap();
        assert!(
            mse.is_finite() && mse > 0.0 && mae.is_finite() && mae > 0.0,
            "{s}"
        );
    }
    assert!(report["report"]["samples"].as_u64().unwrap() > 0, "{text}");
    assert_eq!(
        report["validated"].as_bool().unwrap(),
        status.contains("validated"),
        "{text}"
    );
    // The job ran rr-train as a child; its log is kept.
    let job_log = std::fs::read_to_string(rig.data.join("jobs/job-000001/log.txt")).unwrap();
    assert!(job_log.contains("training progress"), "{job_log}");
}
