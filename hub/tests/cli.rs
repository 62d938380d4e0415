//! The rr-hub command line: `ls` and `verify` on a store, `serve`'s errors and graceful stop.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use hub::store::{PartVerdict, Store};
use rr_proto::roadrunner::v1::SegmentManifest;

use common::{free_port, make_segment};

const BIN: &str = env!("CARGO_BIN_EXE_rr-hub");

fn rr_hub(args: &[&str]) -> std::process::Output {
    Command::new(BIN).args(args).output().unwrap()
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// A store holding segments 1 and 2 of veh-1, stored through the library as the ingest does.
fn store_two_segments(data: &Path, src: &Path) -> Vec<SegmentManifest> {
    let (store, _) = Store::open(data).unwrap();
    (1..=2)
        .map(|seq| {
            let (m, path) = make_segment(src, "veh-1", seq, 3);
            let mut part = store
                .open_part("veh-1", &m.segment_id, m.size_bytes)
                .unwrap();
            part.append(&std::fs::read(path).unwrap()).unwrap();
            drop(part);
            assert!(matches!(
                store.store_part("veh-1", &m).unwrap(),
                PartVerdict::Stored(_)
            ));
            m
        })
        .collect()
}

#[test]
fn ls_and_verify_report_the_store_and_name_a_bad_blob() {
    let src = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    let manifests = store_two_segments(data.path(), src.path());
    let d = data.path().to_str().unwrap();

    let out = rr_hub(&["ls", "--data", d, "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let list: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let list = list.as_array().unwrap();
    assert_eq!(list.len(), 2);
    for (entry, m) in list.iter().zip(&manifests) {
        assert_eq!(entry["vehicle"], "veh-1");
        assert_eq!(entry["segment_id"], m.segment_id.as_str());
        assert_eq!(entry["sha256"], m.sha256.as_str());
        assert_eq!(entry["bytes"], m.size_bytes);
        assert_eq!(entry["distance_m"], m.distance_m);
        assert_eq!(
            entry["start_unix_ns"].as_u64(),
            rr_proto::timestamp_to_nanos(m.start_time.as_ref().unwrap())
        );
        assert!(entry["end_unix_ns"].as_u64() > entry["start_unix_ns"].as_u64());
        assert!(entry["problem"].is_null());
    }
    let out = rr_hub(&["ls", "--data", d]);
    let table = text(&out.stdout);
    assert!(out.status.success(), "{}", text(&out.stderr));
    // Segment 1 starts 1 s after T0 = 2023-11-14T22:13:20Z.
    assert!(table.contains("2023-11-14T22:13:21.000Z"), "{table}");
    assert!(
        table.contains(&manifests[1].sha256) && table.contains("2 segments"),
        "{table}"
    );

    let out = rr_hub(&["verify", "--data", d]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(
        text(&out.stdout).contains("verified 2 blobs"),
        "{}",
        text(&out.stdout)
    );

    // One flipped byte in a blob: verify fails and names it.
    let store = Store::open_read_only(data.path()).unwrap();
    let blob = store.blob_path(&manifests[0].sha256).unwrap();
    let mut bytes = std::fs::read(&blob).unwrap();
    bytes[1000] ^= 0x01;
    let mut perms = std::fs::metadata(&blob).unwrap().permissions();
    #[allow(clippy::permissions_set_readonly_false)]
    perms.set_readonly(false);
    std::fs::set_permissions(&blob, perms).unwrap();
    std::fs::write(&blob, &bytes).unwrap();
    let out = rr_hub(&["verify", "--data", d]);
    assert!(!out.status.success());
    let blob_name = blob.display().to_string();
    assert!(
        text(&out.stdout).contains(&format!("BAD {blob_name}")),
        "{}",
        text(&out.stdout)
    );
    assert!(
        text(&out.stderr).contains(&blob_name),
        "{}",
        text(&out.stderr)
    );

    let empty = tempfile::tempdir().unwrap();
    let out = rr_hub(&["ls", "--data", empty.path().to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("store.json"),
        "{}",
        text(&out.stderr)
    );
}

#[test]
fn serve_stops_gracefully_on_sigterm_and_rejects_bad_flags() {
    let data = tempfile::tempdir().unwrap();
    let d = data.path().to_str().unwrap();
    let out = rr_hub(&["serve", "--data", d, "--vehicle", "veh/1"]);
    assert!(!out.status.success());
    assert!(text(&out.stderr).contains("veh/1"), "{}", text(&out.stderr));

    let listen = format!("tcp/127.0.0.1:{}", free_port());
    let mut child = Command::new(BIN)
        .args([
            "serve",
            "--data",
            d,
            "--listen",
            &listen,
            "--poll-ms",
            "200",
            "--no-flywheel",
        ])
        .args(["--vehicle", "veh-1", "--hub-id", "hub-cli"])
        .env("RUST_LOG", "info,zenoh=warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut log = Vec::new();
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) => {
                let up = line.contains("following vehicles");
                log.push(line);
                if up {
                    break;
                }
            }
            Err(_) => {
                let _ = child.kill();
                panic!("rr-hub serve did not come up in 20 s:\n{}", log.join("\n"));
            }
        }
    }

    // A second hub on the same directory is refused while the first runs.
    let other = format!("tcp/127.0.0.1:{}", free_port());
    let out = rr_hub(&["serve", "--data", d, "--listen", &other]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("in use"),
        "{}",
        text(&out.stderr)
    );

    let pid = child.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    let deadline = Instant::now() + Duration::from_secs(15);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("rr-hub serve did not stop within 15 s of SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let stdout = std::io::read_to_string(child.stdout.take().unwrap()).unwrap();
    assert!(status.success(), "{status}: {stdout}\n{}", log.join("\n"));
    assert!(stdout.contains("rr-hub: 0 segments stored"), "{stdout}");
    assert!(data.path().join("store.json").is_file());
}
