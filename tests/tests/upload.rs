//! The segment upload as separate processes on localhost (`rr-edge` and `rr-hub`): `kill -9`
//! of either side mid-upload, a hub that is away for a whole drive, and a spool quota full of
//! unacknowledged data. In every case each segment must arrive exactly once, intact, and be
//! acknowledged; what could not be kept must be on record as a gap.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use prost::Message;
use rr_proto::roadrunner::v1::SegmentManifest;
use rr_tests::{free_port, open_spool_segment, workspace_binary};
use serde_json::Value;

struct Rig {
    dir: tempfile::TempDir,
    endpoint: String,
}

impl Rig {
    fn new() -> Self {
        Self {
            dir: tempfile::tempdir().unwrap(),
            endpoint: format!("tcp/127.0.0.1:{}", free_port()),
        }
    }

    fn path(&self, p: &str) -> PathBuf {
        self.dir.path().join(p)
    }

    fn edge_config(&self, vehicle: &str, quota_gib: f64, segment_mib: f64) -> PathBuf {
        let cfg = self.path(&format!("{vehicle}.toml"));
        std::fs::write(
            &cfg,
            format!(
                "[vehicle]\nid = \"{vehicle}\"\n[zenoh]\nconnect = [\"{}\"]\n\
                 [spool]\ndir = \"{}\"\nquota_gib = {quota_gib}\nsegment_mib = {segment_mib}\n\
                 segment_seconds = 1.0\nflush_seconds = 0.25\n[model]\nslot_dir = \"{}\"\n",
                self.endpoint,
                self.path(&format!("spool-{vehicle}")).display(),
                self.path("models").display()
            ),
        )
        .unwrap();
        cfg
    }

    fn hub(&self, vehicles: &[&str]) -> Child {
        let mut c = Command::new(workspace_binary("rr-hub"));
        c.args(["serve", "--data"]).arg(self.path("hub")).args([
            "--listen",
            &self.endpoint,
            "--poll-ms",
            "200",
            // The ingest alone: these tests are about the upload, not the labels.
            "--no-flywheel",
        ]);
        for v in vehicles {
            c.args(["--vehicle", v]);
        }
        c.stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap()
    }

    fn hub_ls(&self) -> Vec<Value> {
        let out = Command::new(workspace_binary("rr-hub"))
            .args(["ls", "--json", "--data"])
            .arg(self.path("hub"))
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", text(&out));
        serde_json::from_slice::<Value>(&out.stdout)
            .unwrap()
            .as_array()
            .unwrap()
            .clone()
    }

    fn hub_verify(&self) {
        let out = Command::new(workspace_binary("rr-hub"))
            .args(["verify", "--data"])
            .arg(self.path("hub"))
            .output()
            .unwrap();
        assert!(out.status.success(), "rr-hub verify: {}", text(&out));
    }

    /// Lines of the hub's ingest log, by segment id.
    fn ingest_log(&self) -> BTreeMap<String, usize> {
        let mut counts = BTreeMap::new();
        let log = std::fs::read_to_string(self.path("hub/ingest.jsonl")).unwrap_or_default();
        for line in log.lines().filter(|l| !l.trim().is_empty()) {
            let v: Value = serde_json::from_str(line).unwrap();
            *counts
                .entry(v["segment_id"].as_str().unwrap().to_string())
                .or_insert(0) += 1;
        }
        counts
    }
}

fn text(out: &Output) -> String {
    format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn edge_run(cfg: &Path, drive: &Path, drive_id: &str, linger_s: f64) -> Command {
    let mut c = Command::new(workspace_binary("rr-edge"));
    c.args(["run", "--config"])
        .arg(cfg)
        .arg("--replay")
        .arg(drive)
        .args(["--speed", "realtime", "--drive-id", drive_id])
        .args(["--linger-s", &linger_s.to_string()]);
    c
}

fn edge_upload(cfg: &Path) -> Output {
    Command::new(workspace_binary("rr-edge"))
        .args(["upload", "--timeout-s", "120", "--config"])
        .arg(cfg)
        .output()
        .unwrap()
}

/// The vehicle's finalised segments: id -> (manifest, acknowledged); none before the agent has
/// made its spool.
fn spool_segments(spool: &Path) -> BTreeMap<String, (SegmentManifest, bool)> {
    let mut out = BTreeMap::new();
    let Ok(dir) = std::fs::read_dir(spool.join("segments")) else {
        return out;
    };
    for e in dir {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        let Some(id) = name.strip_suffix(".manifest.pb") else {
            continue;
        };
        let m = SegmentManifest::decode(std::fs::read(&p).unwrap().as_slice()).unwrap();
        let acked = spool.join("acked").join(id).exists();
        out.insert(id.to_string(), (m, acked));
    }
    out
}

fn wait_for(what: &str, timeout: Duration, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !done() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn kill(mut c: Child) {
    c.kill().unwrap(); // SIGKILL
    c.wait().unwrap();
}

/// Every segment the vehicle holds is in the hub exactly once with the vehicle's hash, the
/// vehicle has the hub's acknowledgement for each, and the hub's store verifies; with `exact`,
/// the hub holds nothing else (no segment was evicted on the vehicle).
fn assert_all_arrived_once(
    rig: &Rig,
    spool: &Path,
    exact: bool,
) -> BTreeMap<String, (SegmentManifest, bool)> {
    let segs = spool_segments(spool);
    assert!(!segs.is_empty());
    let listed = rig.hub_ls();
    let mut hub: BTreeMap<String, String> = BTreeMap::new();
    for v in &listed {
        let id = v["segment_id"].as_str().unwrap().to_string();
        let sha = v["sha256"].as_str().unwrap().to_string();
        assert!(v["problem"].is_null(), "{v}");
        assert!(hub.insert(id.clone(), sha).is_none(), "{id} listed twice");
    }
    for (id, (m, acked)) in &segs {
        assert_eq!(hub.get(id), Some(&m.sha256), "segment {id} in the hub");
        assert!(acked, "segment {id} not acknowledged on the vehicle");
    }
    if exact {
        assert_eq!(
            hub.keys().collect::<BTreeSet<_>>(),
            segs.keys().collect::<BTreeSet<_>>()
        );
    }
    for (id, n) in rig.ingest_log() {
        assert_eq!(n, 1, "{id} ingested {n} times");
    }
    rig.hub_verify();
    segs
}

#[test]
fn kill_9_of_the_agent_and_of_the_hub_mid_upload_loses_and_duplicates_nothing() {
    let rig = Rig::new();
    let drive = rig.path("drive.mcap");
    rr_tests::record_small_drive(&drive, 21, 6.0).unwrap();
    let cfg = rig.edge_config("veh-u", 1.0, 64.0);
    let spool = rig.path("spool-veh-u");

    let hub = rig.hub(&["veh-u"]);
    let edge = edge_run(&cfg, &drive, "k9", 0.0)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // The hub takes segments while the vehicle drives; it dies once some are in.
    wait_for("a first stored segment", Duration::from_secs(60), || {
        !rig.ingest_log().is_empty()
    });
    kill(hub);
    let hub = rig.hub(&["veh-u"]);
    std::thread::sleep(Duration::from_millis(1500));
    kill(edge);
    // Finalised segments at the kill (a kill between a segment's rename and its manifest
    // leaves it without one; the restart writes it).
    let before = spool_segments(&spool);
    let finalised_files = std::fs::read_dir(spool.join("segments"))
        .unwrap()
        .filter(|e| {
            let n = e
                .as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .to_string();
            n.ends_with(".mcap")
        })
        .count();
    assert!(
        before.len() >= 2,
        "segments before the kill: {}",
        before.len()
    );

    // The restarted agent salvages its open segment and serves the rest.
    let out = edge_upload(&cfg);
    assert!(out.status.success(), "rr-edge upload: {}", text(&out));
    let t = text(&out);
    assert!(t.contains("0 pending"), "{t}");
    let segs = assert_all_arrived_once(&rig, &spool, true);
    let recovered: Vec<_> = segs
        .values()
        .filter(|(m, _)| m.tags.iter().any(|t| t == "recovered"))
        .collect();
    // The segment open at the kill is salvaged (unless the kill fell before its first flush).
    assert!(t.contains("salvaged") || recovered.is_empty(), "{t}");
    assert_eq!(segs.len(), finalised_files + recovered.len(), "{t}");
    assert!(recovered.len() <= 1);
    for (id, (m, _)) in &before {
        assert_eq!(
            &segs[id].0, m,
            "finished segment {id} unchanged by the restart"
        );
    }
    // A second upload run finds nothing to do and moves no byte.
    let out = edge_upload(&cfg);
    assert!(out.status.success(), "{}", text(&out));
    assert!(text(&out).contains("0 chunks"), "{}", text(&out));
    kill(hub);
}

#[test]
fn a_hub_away_for_a_whole_drive_gets_everything_when_it_returns() {
    let rig = Rig::new();
    let drive = rig.path("drive.mcap");
    rr_tests::record_small_drive(&drive, 22, 4.0).unwrap();
    let cfg = rig.edge_config("veh-a", 1.0, 64.0);
    let spool = rig.path("spool-veh-a");

    // No hub: the agent drives, spools, and waits for one.
    let edge = edge_run(&cfg, &drive, "away", 180.0)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The 4 s drive in 1 s segments is over once no segment has been open for a second (during
    // it one always is, but for a moment between two); not a fixed delay, which a loaded
    // machine can outrun.
    let mut closed_since: Option<Instant> = None;
    wait_for("the end of the drive", Duration::from_secs(60), || {
        if open_spool_segment(&spool).is_some() || spool_segments(&spool).len() < 3 {
            closed_since = None;
            return false;
        }
        closed_since.get_or_insert_with(Instant::now).elapsed() > Duration::from_secs(1)
    });
    let held = spool_segments(&spool);
    assert!(held.len() >= 3, "segments after the drive: {}", held.len());
    assert!(held.values().all(|(_, acked)| !acked));
    assert!(!rig.path("hub").exists());

    let hub = rig.hub(&["veh-a"]);
    let out = edge.wait_with_output().unwrap();
    assert!(out.status.success(), "rr-edge: {}", text(&out));
    assert!(text(&out).contains("0 pending"), "{}", text(&out));
    let segs = assert_all_arrived_once(&rig, &spool, true);
    assert!(segs.len() >= held.len());
    kill(hub);
}

#[test]
fn a_full_quota_is_an_explicit_gap_that_reaches_the_hub() {
    let rig = Rig::new();
    let drive = rig.path("drive.mcap");
    rr_tests::record_small_drive(&drive, 23, 6.0).unwrap();
    // 12 MiB of spool, 4 MiB segments: the drive needs several times that.
    let cfg = rig.edge_config("veh-q", 12.0 / 1024.0, 4.0);
    let spool = rig.path("spool-veh-q");

    let out = edge_run(&cfg, &drive, "full", 0.0).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let t = text(&out);
    let dropped: u64 = t
        .lines()
        .find_map(|l| {
            l.strip_prefix("spool: ")?
                .split(", ")
                .find_map(|p| p.strip_suffix(" dropped into gaps")?.parse().ok())
        })
        .unwrap_or_else(|| panic!("no spool line in {t}"));
    assert!(dropped > 100, "{t}");
    let used: u64 = spool_segments(&spool)
        .values()
        .map(|(m, _)| m.size_bytes)
        .sum();
    assert!(used <= 12 << 20, "{used} bytes in a 12 MiB quota");
    // The gap is on record before any segment carries it.
    let state = std::fs::read_to_string(spool.join("state.json")).unwrap();
    assert!(state.contains("quota"), "{state}");

    // The hub returns and takes everything; acknowledged segments make room again.
    let hub = rig.hub(&["veh-q"]);
    let out = edge_upload(&cfg);
    assert!(out.status.success(), "{}", text(&out));
    // The next drive's first segment carries the gap, and so the hub learns of it.
    let drive2 = rig.path("drive2.mcap");
    rr_tests::record_small_drive(&drive2, 24, 2.0).unwrap();
    let out = edge_run(&cfg, &drive2, "next", 120.0).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    assert_all_arrived_once(&rig, &spool, false);
    // Among everything the hub holds, the manifests with gaps: the next drive's first segment.
    let mut with_gap = Vec::new();
    for v in rig.hub_ls() {
        let sha = v["sha256"].as_str().unwrap();
        let stored = rig
            .path("hub/blobs/sha256")
            .join(&sha[..2])
            .join(format!("{sha}.manifest.pb"));
        let m = SegmentManifest::decode(std::fs::read(&stored).unwrap().as_slice()).unwrap();
        if !m.gaps.is_empty() {
            with_gap.push(m);
        }
    }
    // Each stretch the quota could not take is in the manifest of the segment after it (a
    // segment finalised early frees the difference between its bound and its real size, so
    // the first drive has several); the last one waited in state.json for the next drive.
    assert!(!with_gap.is_empty(), "no manifest in the hub carries a gap");
    assert!(
        with_gap.iter().any(|m| m.drive_id == "next"),
        "the gap still open at the end of the first drive reaches the hub with the next one"
    );
    let gaps: Vec<_> = with_gap.iter().flat_map(|m| m.gaps.iter()).collect();
    assert!(gaps.iter().all(|g| g.reason.contains("quota")), "{gaps:?}");
    let recorded: u64 = gaps.iter().map(|g| g.dropped_messages).sum();
    assert_eq!(
        recorded, dropped,
        "every dropped message is in the gap record"
    );
    kill(hub);
}
