//! Fault tests of the edge agent's spool, as separate processes: `kill -9` while it spools, then
//! a restart must find every finished segment intact and salvage the open one to its last
//! complete chunk, with nothing duplicated and nothing out of order.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use gridmap::recording::{RecordedMessage, RecordingReader};
use prost::Message;
use rr_proto::roadrunner::v1::SegmentManifest;
use rr_tests::{open_spool_segment, signal, workspace_binary};
use sha2::{Digest, Sha256};

fn write_config(dir: &Path) -> PathBuf {
    let cfg = dir.join("edge.toml");
    std::fs::write(
        &cfg,
        format!(
            "[vehicle]\nid = \"veh-9\"\n[zenoh]\nconnect = []\n\
             [spool]\ndir = \"{}\"\nquota_gib = 1.0\nsegment_mib = 64.0\nsegment_seconds = 1.0\n\
             flush_seconds = 0.25\n[model]\nslot_dir = \"{}\"\n",
            dir.join("spool").display(),
            dir.join("models").display()
        ),
    )
    .unwrap();
    cfg
}

fn sha256(path: &Path) -> String {
    let bytes = std::fs::read(path).unwrap();
    Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// How many segments the spool has finalised.
fn finished_count(spool: &Path) -> usize {
    std::fs::read_dir(spool.join("segments")).map_or(0, |d| {
        d.filter_map(Result::ok)
            .filter(|e| e.file_name().to_string_lossy().ends_with(".manifest.pb"))
            .count()
    })
}

/// Finalised segments by sequence: (manifest, messages).
fn segments(spool: &Path) -> BTreeMap<u64, (SegmentManifest, Vec<RecordedMessage>)> {
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(spool.join("segments")).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        let Some(id) = name.strip_suffix(".manifest.pb") else {
            continue;
        };
        let manifest = SegmentManifest::decode(std::fs::read(&p).unwrap().as_slice()).unwrap();
        let mcap = spool.join("segments").join(format!("{id}.mcap"));
        assert_eq!(manifest.sha256, sha256(&mcap), "{id}: hash");
        assert_eq!(manifest.size_bytes, std::fs::metadata(&mcap).unwrap().len());
        let reader = RecordingReader::open(&mcap).unwrap();
        let msgs: Vec<RecordedMessage> = reader.messages().map(Result::unwrap).collect();
        out.insert(manifest.sequence, (manifest, msgs));
    }
    out
}

#[test]
fn kill_9_while_spooling_loses_only_the_unflushed_tail() {
    let dir = tempfile::tempdir().unwrap();
    let drive = dir.path().join("drive.mcap");
    rr_tests::record_small_drive(&drive, 6, 6.0).unwrap();
    let cfg = write_config(dir.path());
    let spool = dir.path().join("spool");
    let bin = workspace_binary("rr-edge");

    let mut child = Command::new(&bin)
        .args(["run", "--config"])
        .arg(&cfg)
        .arg("--replay")
        .arg(&drive)
        .args(["--speed", "realtime", "--drive-id", "crash"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once two segments are finished and the open one holds a complete chunk: frozen
    // (SIGSTOP) at that moment, so the kill lands where the salvage has something to keep. (A
    // fixed delay failed on a loaded machine: the open segment was younger than one flush.)
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        std::thread::sleep(Duration::from_millis(50));
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the agent exited ({status}) before the kill");
        }
        assert!(
            Instant::now() < deadline,
            "no second segment with a flushed open one within 60 s"
        );
        let open = open_spool_segment(&spool);
        if finished_count(&spool) < 2 || open.is_none() {
            continue;
        }
        signal(&child, "-STOP");
        let flushed = open.is_some_and(|p| {
            RecordingReader::recover(&p).is_ok_and(|(_, r)| r.messages_recovered > 0)
        });
        if flushed {
            break;
        }
        signal(&child, "-CONT");
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    let before = segments(&spool);
    assert!(before.len() >= 2, "finished segments: {}", before.len());
    let temps: Vec<_> = std::fs::read_dir(spool.join("segments"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .contains(".mcap.tmp-")
        })
        .collect();
    assert_eq!(temps.len(), 1, "the open segment is left behind");

    // The restart (here the listing, which opens the spool the same way) salvages it.
    let out = Command::new(&bin)
        .args(["spool", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("salvaged"), "{text}");
    let after = segments(&spool);
    assert_eq!(after.len(), before.len() + 1);
    for (seq, (m, msgs)) in &before {
        assert_eq!(&after[seq].0, m, "finished segment {seq} unchanged");
        assert_eq!(after[seq].1.len(), msgs.len());
    }
    let (recovered, _) = after.values().last().unwrap();
    assert!(recovered.tags.iter().any(|t| t == "recovered"));

    // Together the segments hold a prefix of the drive, each message once, in order.
    // (Later segments begin with the drive's static transforms again, the spool's latching.)
    let sensor: Vec<RecordedMessage> = after
        .values()
        .enumerate()
        .flat_map(|(k, (_, msgs))| {
            msgs.iter()
                .filter(move |m| k == 0 || &*m.topic != "/tf_static")
                .cloned()
        })
        .filter(|m| &*m.topic != "/xracer/map")
        .collect();
    let original: Vec<RecordedMessage> = RecordingReader::open(&drive)
        .unwrap()
        .messages()
        .map(Result::unwrap)
        .collect();
    assert!(
        sensor.len() < original.len(),
        "the kill came before the end"
    );
    for (i, (got, want)) in sensor.iter().zip(&original).enumerate() {
        assert_eq!(
            (&*got.topic, got.log_time_ns, &got.data),
            (&*want.topic, want.log_time_ns, &want.data),
            "message {i}"
        );
    }
    // 3.5 s of real time replays about 3.5 s of the drive; with flushes every 0.25 s at most
    // about that (plus start-up) is lost.
    let first = original[0].log_time_ns;
    let kept_s = (sensor.last().unwrap().log_time_ns - first) as f64 * 1e-9;
    assert!(kept_s > 2.0, "only {kept_s:.2} s of the drive survived");

    // A second restart changes nothing and a new run numbers on.
    let again = Command::new(&bin)
        .args(["spool", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(!String::from_utf8_lossy(&again.stdout).contains("salvaged"));
    assert_eq!(segments(&spool).len(), after.len());
}
