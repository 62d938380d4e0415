//! A simulator recording opens in the independent Python MCAP reader: every message decodes
//! from the schemas stored in the file, and the topics, counts and metadata match.

use std::path::Path;
use std::process::Command;

use serde_json::Value;
use sim::record::{Drive, SimConfig};
use sim::world::{Ecoregion, RouteKind, WorldId};

#[test]
fn python_reader_decodes_every_simulated_message() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("drive.mcap");
    let mut config = SimConfig::preset("cpu").unwrap();
    for o in [
        "camera.width=64",
        "camera.height=48",
        "lidar.azimuth_step_deg=3",
    ] {
        config.apply_override(o).unwrap();
    }
    let drive = Drive {
        world: WorldId::new(Ecoregion::DesertCanyon, 11),
        route: RouteKind::Trail,
        duration_s: 1.0,
        config,
    };
    drive.record(&file, |_| {}).unwrap();
    let reader = gridmap::recording::RecordingReader::open(&file).unwrap();
    let counts = reader.info().topic_counts();

    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    assert!(
        python.exists(),
        "{} does not exist: run `make test`, which creates .venv with the Python MCAP reader",
        python.display()
    );
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/read_mcap.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg("--summary")
        .arg(&file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "read_mcap.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let topics = v["topics"].as_object().unwrap();
    assert_eq!(topics.len(), counts.len());
    for (topic, n) in &counts {
        assert_eq!(topics[topic]["count"].as_u64(), Some(*n), "{topic}");
    }
    let front = &topics["/camera/camera_front/image"];
    assert_eq!(front["format"], "jpeg");
    assert_eq!(front["frame_id"], "camera_front");
    assert!(front["bytes"].as_u64().unwrap() > 200);
    assert_eq!(topics["/camera/camera_front/semantic"]["format"], "png");
    let calib = &topics["/camera/camera_front/calibration"];
    assert_eq!(calib["width"], 64);
    assert_eq!(calib["K"].as_array().unwrap().len(), 9);
    let cloud = &topics["/lidar/lidar_front/points"];
    let fields: Vec<&str> = cloud["fields"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_str().unwrap())
        .collect();
    assert_eq!(fields, ["x", "y", "z", "intensity", "ring", "time"]);
    assert!(cloud["points"].as_u64().unwrap() > 100);
    assert_eq!(topics["/truth/map"]["schema"], "roadrunner.v1.MapSet");
    let meta = &v["metadata"][0];
    assert_eq!(meta["name"], "rr-sim");
    assert_eq!(meta["entries"]["world"], "desert-canyon:11");
    assert_eq!(meta["entries"]["preset"], "cpu");
}
