//! The hub's flywheel as separate processes on localhost: two `rr-edge` agents replay simulated
//! drives and upload their spools to one `rr-hub serve`, which ingests them, labels every
//! segment, cuts a snapshot (one drive's world held out as the test split), trains a small
//! model with `rr-train` (a few steps), gates it against X-Racer on the test split and
//! registers it, signed. Then the stopped hub's catalogue, registry and job log are read back
//! with `rr-hub catalogue`, `rr-registry` and the files, and checked against the vehicles'
//! spools.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use gridmap::recording::{ReadFilter, RecordingReader};
use prost::Message;
use rr_proto::roadrunner::v1::{Odometry, SegmentManifest};
use rr_tests::{free_port, record_drive, workspace_binary};
use serde_json::Value;

const TRAIN_SEED: u64 = 31;
const TEST_SEED: u64 = 32;
const SECONDS: f64 = 16.0;

/// Distance the drive's odometry covers, metres.
fn odometry_span_m(drive: &Path) -> f64 {
    let r = RecordingReader::open(drive).unwrap();
    let d: Vec<f64> = r
        .read(&ReadFilter::new().topic("/odom"))
        .map(|m| {
            m.unwrap()
                .decode::<Odometry>()
                .unwrap()
                .distance_travelled_m
        })
        .collect();
    d.last().unwrap() - d.first().unwrap()
}

fn edge_config(dir: &Path, vehicle: &str, endpoint: &str, world: &str) -> PathBuf {
    let cfg = dir.join(format!("{vehicle}.toml"));
    std::fs::write(
        &cfg,
        format!(
            "[vehicle]\nid = \"{vehicle}\"\n[zenoh]\nconnect = [\"{endpoint}\"]\n\
             [spool]\ndir = \"{}\"\nsegment_seconds = 6.0\nflush_seconds = 0.5\n\
             tags = [\"ecoregion=oak_savanna\", \"world={world}\"]\n[model]\nslot_dir = \"{}\"\n",
            dir.join(format!("spool-{vehicle}")).display(),
            dir.join(format!("models-{vehicle}")).display()
        ),
    )
    .unwrap();
    cfg
}

fn edge(cfg: &Path, drive: &Path, drive_id: &str) -> Child {
    Command::new(workspace_binary("rr-edge"))
        .args(["run", "--config"])
        .arg(cfg)
        .arg("--replay")
        .arg(drive)
        .args(["--speed", "realtime", "--drive-id", drive_id])
        .args(["--xracer-preset", "cpu", "--linger-s", "120"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn spool_manifests(spool: &Path) -> Vec<SegmentManifest> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(spool.join("segments")).unwrap() {
        let p = e.unwrap().path();
        if p.to_string_lossy().ends_with(".manifest.pb") {
            out.push(SegmentManifest::decode(std::fs::read(&p).unwrap().as_slice()).unwrap());
        }
    }
    out
}

fn run_json(bin: &str, args: &[&str]) -> Value {
    let out = Command::new(workspace_binary(bin))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{bin} {args:?}: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn two_vehicles_feed_the_hub_which_labels_cuts_trains_gates_and_registers() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (train_drive, test_drive) = (d.join("train.mcap"), d.join("test.mcap"));
    record_drive(&train_drive, TRAIN_SEED, SECONDS, &[]).unwrap();
    record_drive(&test_drive, TEST_SEED, SECONDS, &[]).unwrap();
    let (a, b) = (odometry_span_m(&train_drive), odometry_span_m(&test_drive));
    assert!(a > 20.0 && b > 20.0, "drives of {a:.1} m and {b:.1} m");
    // One snapshot of both drives: the threshold lies between one drive and both.
    let snapshot_km = (a.max(b) + 0.5 * a.min(b)) / 1000.0;
    let test_world = format!("oak-savanna:{TEST_SEED}");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let data = d.join("hub");
    let hub_toml = d.join("hub.toml");
    std::fs::write(
        &hub_toml,
        format!(
            r#"data_dir = "{data}"
[zenoh]
listen = ["{endpoint}"]
[ingest]
hub_id = "hub-flywheel"
poll_interval_ms = 200
accept = ["car-a", "car-b"]
[labels]
drive_idle_s = 10.0
snapshot_every_km = {snapshot_km}
test_worlds = ["{test_world}"]
shard_samples = 16
[training]
steps = 4
batch_size = 2
max_val_samples = 0
threads = 1
max_attempts = 2
retry_backoff_s = 1.0
[gate]
max_samples = 24
predict_threads = 1
"#,
            data = data.display()
        ),
    )
    .unwrap();
    let mut hub = Command::new(workspace_binary("rr-hub"))
        .args(["serve", "--config"])
        .arg(&hub_toml)
        .env("RUST_LOG", "info,zenoh=warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (tx, rx) = mpsc::channel();
    let stderr = hub.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let cfg_a = edge_config(d, "car-a", &endpoint, &format!("oak-savanna:{TRAIN_SEED}"));
    let cfg_b = edge_config(d, "car-b", &endpoint, &test_world);
    let mut edges = [
        edge(&cfg_a, &train_drive, "drive-a"),
        edge(&cfg_b, &test_drive, "drive-b"),
    ];

    // The hub's log tells when the version is gated; the registry is read after the stop.
    let deadline = Instant::now() + Duration::from_secs(600);
    let mut log = Vec::new();
    let verdict = loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left.min(Duration::from_secs(5))) {
            Ok(line) => {
                let done = line.contains("VALIDATED") || line.contains("REJECTED");
                let failed = line.contains("FAILED");
                log.push(line.clone());
                if done || failed {
                    break line;
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) if Instant::now() < deadline => {}
            Err(_) => {
                let _ = hub.kill();
                for e in &mut edges {
                    let _ = e.kill();
                }
                panic!(
                    "no gate verdict within 10 min; hub log:\n{}",
                    log.join("\n")
                );
            }
        }
    };
    assert!(
        !verdict.contains("FAILED"),
        "training failed: {verdict}\n{}",
        log.join("\n")
    );
    for e in &mut edges {
        let _ = e.kill();
        let _ = e.wait();
    }
    assert!(
        Command::new("kill")
            .args(["-INT", &hub.id().to_string()])
            .status()
            .unwrap()
            .success()
    );
    let status = hub.wait().unwrap();
    assert!(status.success(), "rr-hub exited with {status}");

    // The catalogue: both vehicles, every segment each spooled, one snapshot with a test split.
    let cat = run_json(
        "rr-hub",
        &["catalogue", "--json", "--data", data.to_str().unwrap()],
    );
    let vehicles = cat["vehicles"].as_array().unwrap();
    assert_eq!(vehicles.len(), 2, "{cat}");
    for (v, spool) in [("car-a", "spool-car-a"), ("car-b", "spool-car-b")] {
        let manifests = spool_manifests(&d.join(spool));
        let rec = vehicles.iter().find(|x| x["vehicle"] == v).unwrap();
        assert_eq!(
            rec["segments"].as_u64().unwrap() as usize,
            manifests.len(),
            "{v}"
        );
        let km: f64 = manifests.iter().map(|m| m.distance_m).sum();
        assert!((rec["distance_m"].as_f64().unwrap() - km).abs() < 1e-6);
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
    let reg = data.join("registry");
    let reg = reg.to_str().unwrap();
    let list = run_json("rr-registry", &["--dir", reg, "list", "--json"]);
    let versions = list.as_array().unwrap();
    assert_eq!(versions.len(), 1, "{list}");
    let v = &versions[0];
    assert_eq!(v["dataset_snapshot"], snapshot_id);
    // The registered weights are the job's, content-addressed.
    let artifact: Value = serde_json::from_slice(
        &std::fs::read(data.join("jobs/job-000001/artifact/manifest.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(v["weights_sha256"], artifact["weights_sha256"]);
    assert_eq!(artifact["training"]["steps"], 4);
    let status = v["status"].to_string();
    assert!(
        status.contains("validated") || status.contains("rejected"),
        "{v}"
    );
    let verify = Command::new(workspace_binary("rr-registry"))
        .args(["--dir", reg, "verify"])
        .output()
        .unwrap();
    assert!(
        verify.status.success(),
        "{}",
        String::from_utf8_lossy(&verify.stdout)
    );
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
    let job_log = std::fs::read_to_string(data.join("jobs/job-000001/log.txt")).unwrap();
    assert!(job_log.contains("training progress"), "{job_log}");
}
