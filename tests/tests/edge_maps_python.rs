//! A client outside the project receives the edge agent's maps: `rr-edge` replays a simulated
//! drive and publishes X-Racer's maps over Zenoh; a Python process with the `eclipse-zenoh`
//! package subscribes, decodes them from the project's FileDescriptorSet alone, and its numbers
//! must equal the maps the agent spooled.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use gridmap::recording::{ReadFilter, RecordingReader};
use rr_proto::roadrunner::v1::MapSet;
use rr_tests::{free_port, venv_python, workspace_binary};
use serde_json::Value;

#[test]
fn a_python_zenoh_subscriber_decodes_the_published_maps() {
    let dir = tempfile::tempdir().unwrap();
    let drive_path = dir.path().join("drive.mcap");
    rr_tests::record_small_drive(&drive_path, 5, 3.0).unwrap();

    let fds = dir.path().join("mapset.fds");
    std::fs::write(
        &fds,
        rr_proto::descriptor_set_for("roadrunner.v1.MapSet").unwrap(),
    )
    .unwrap();
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("python/subscribe_map.py");
    let python = venv_python();
    assert!(
        python.exists(),
        "{} missing: run `make test`, which installs eclipse-zenoh into .venv",
        python.display()
    );
    let mut sub = Command::new(&python)
        .arg(&script)
        .args(["--listen", &endpoint, "--key", "fleet/veh-1/xracer/map"])
        .arg("--descriptors")
        .arg(&fds)
        .args(["--count", "3", "--timeout", "120"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(sub.stdout.take().unwrap()).lines();
    assert_eq!(lines.next().unwrap().unwrap(), "ready");

    let spool = dir.path().join("spool");
    let cfg = dir.path().join("edge.toml");
    std::fs::write(
        &cfg,
        format!(
            "[vehicle]\nid = \"veh-1\"\n[zenoh]\nconnect = [\"{endpoint}\"]\n\
             [spool]\ndir = \"{}\"\nquota_gib = 1.0\nsegment_mib = 64.0\n\
             [model]\nslot_dir = \"{}\"\n",
            spool.display(),
            dir.path().join("models").display()
        ),
    )
    .unwrap();
    let started = Instant::now();
    let edge = Command::new(workspace_binary("rr-edge"))
        .args(["run", "--config"])
        .arg(&cfg)
        .arg("--replay")
        .arg(&drive_path)
        .args(["--speed", "realtime", "--drive-id", "sim5"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&edge.stdout);
    assert!(
        edge.status.success(),
        "rr-edge failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&edge.stderr)
    );
    assert!(stdout.contains("rejected: none"), "{stdout}");
    // A real-time replay of 3 s takes about that long.
    assert!(started.elapsed() >= Duration::from_millis(2500));

    let mut got: Vec<Value> = Vec::new();
    for line in lines.by_ref().take(3) {
        got.push(serde_json::from_str(&line.unwrap()).unwrap());
    }
    assert!(sub.wait().unwrap().success());
    assert_eq!(got.len(), 3);

    // The agent spooled every map it published; find Python's maps there by sequence.
    let segments: Vec<_> = std::fs::read_dir(spool.join("segments"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    assert!(!segments.is_empty());
    let mut spooled = std::collections::HashMap::new();
    for seg in &segments {
        let reader = RecordingReader::open(seg).unwrap();
        for m in reader.read(&ReadFilter::new().topic("/xracer/map")) {
            let set: MapSet = m.unwrap().decode().unwrap();
            spooled.insert(set.sequence, set);
        }
    }
    for v in &got {
        assert_eq!(v["key"], "fleet/veh-1/xracer/map");
        assert_eq!(v["encoding"], "application/protobuf;roadrunner.v1.MapSet");
        assert_eq!(v["vehicle_id"], "veh-1");
        let seq = v["sequence"].as_u64().unwrap();
        let set = spooled
            .get(&seq)
            .unwrap_or_else(|| panic!("map {seq} was published but not spooled"));
        let map = gridmap::GridMap::from_map_set(set).unwrap();
        assert_eq!(v["rows"].as_u64(), Some(u64::from(set.rows)));
        assert_eq!(v["cols"].as_u64(), Some(u64::from(set.cols)));
        let layers = v["layers"].as_object().unwrap();
        assert_eq!(
            layers.len(),
            2,
            "compact maps carry elevation and traversability: {v}"
        );
        assert_eq!(
            layers["traversability"]["encoding"],
            "LAYER_ENCODING_UINT8_SCALED"
        );
        assert_eq!(
            layers["elevation"]["encoding"],
            "LAYER_ENCODING_INT16_SCALED"
        );
        // The compact map is small enough for one Zenoh message (no fragmentation).
        assert!(v["bytes"].as_u64().unwrap() < 64 * 1024, "{v}");
        for name in ["traversability", "elevation"] {
            let values = map.layer(name).unwrap();
            let known: Vec<f64> = values
                .iter()
                .filter(|x| !x.is_nan())
                .map(|&x| f64::from(x))
                .collect();
            assert!(
                known.len() > 1000,
                "{name}: only {} known cells",
                known.len()
            );
            assert_eq!(
                layers[name]["known"].as_u64(),
                Some(known.len() as u64),
                "{name}"
            );
            let sum: f64 = known.iter().sum();
            let py = layers[name]["sum"].as_f64().unwrap();
            assert!(
                (py - sum).abs() <= 1e-3 * sum.abs().max(1.0),
                "{name}: Python sum {py}, Rust sum {sum}"
            );
        }
    }
}
