//! The agent runs the RoadRunner production model on a replayed drive: frames assembled from
//! the live stream, maps published on `fleet/<v>/roadrunner/map` with the model's version and
//! spooled under `/roadrunner/map`, the prediction fed back as the next prior.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use gridmap::recording::{ReadFilter, RecordingReader};
use prost::Message;
use roadrunner::artifact::{ModelManifest, write_untrained_artifact};
use roadrunner::config::ModelConfig;
use rr_proto::roadrunner::v1::{MapSet, map_source};

/// An untrained `cpu` model for the 64 x 48 images of `record_small_drive` (random trunk: the
/// test is about the plumbing, not the maps' quality).
fn write_model(dir: &Path) -> ModelManifest {
    let mut cfg = ModelConfig::cpu();
    cfg.image_width = 64;
    cfg.image_height = 48;
    write_untrained_artifact(dir, &cfg, None).unwrap()
}

#[test]
fn the_production_model_maps_every_camera_frame_and_the_maps_carry_its_version() {
    let dir = tempfile::tempdir().unwrap();
    let drive = dir.path().join("drive.mcap");
    rr_tests::record_small_drive(&drive, 11, 4.0).unwrap();
    let model_dir = dir.path().join("models/production");
    let manifest = write_model(&model_dir);

    let (session, endpoint) = rr_tests::listening_session();
    let (_sub, received) = rr_tests::collect::<MapSet>(&session, "fleet/veh-rr/roadrunner/map");

    let spool = dir.path().join("spool");
    let cfg = dir.path().join("edge.toml");
    std::fs::write(
        &cfg,
        format!(
            "[vehicle]\nid = \"veh-rr\"\n[zenoh]\nconnect = [\"{endpoint}\"]\n\
             [spool]\ndir = \"{}\"\nquota_gib = 1.0\nsegment_mib = 64.0\n\
             [model]\nslot_dir = \"{}\"\n",
            spool.display(),
            dir.path().join("models").display()
        ),
    )
    .unwrap();
    // The model comes from the configuration's production slot (no --model).
    let out = Command::new(env!("CARGO_BIN_EXE_rr-edge"))
        .args(["run", "--config"])
        .arg(&cfg)
        .arg("--replay")
        .arg(&drive)
        .args(["--speed", "realtime", "--drive-id", "rr1"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "rr-edge failed:\n{stdout}\n{stderr}");
    assert!(stdout.contains("rejected: none"), "{stdout}\n{stderr}");
    let version = format!("sha-{}", &manifest.weights_sha256[..12]);
    assert!(stdout.contains(&format!("model {version}")), "{stdout}");

    // Every map the agent made is in the spool, with the model that made it.
    let mut spooled = Vec::new();
    for e in std::fs::read_dir(spool.join("segments")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "mcap") {
            let r = RecordingReader::open(&p).unwrap();
            for m in r.read(&ReadFilter::new().topic("/roadrunner/map")) {
                spooled.push(MapSet::decode(m.unwrap().data.as_slice()).unwrap());
            }
        }
    }
    let maps_line = stdout
        .lines()
        .find(|l| l.starts_with("roadrunner: model"))
        .unwrap();
    let made: usize = maps_line
        .split(", ")
        .find_map(|p| p.split_once(" maps;").and_then(|(n, _)| n.parse().ok()))
        .unwrap_or_else(|| panic!("no map count in `{maps_line}`"));
    assert_eq!(spooled.len(), made, "{maps_line}");
    // Cameras at 10 Hz for 4 s: every synced set of images becomes a due frame; the network
    // runs the newest and the rest are skipped (on a busy 2-core machine, most of them), but
    // they are all accounted for.
    let skipped: usize = maps_line
        .split(", ")
        .find_map(|p| p.strip_suffix(" skipped").and_then(|n| n.parse().ok()))
        .unwrap_or_else(|| panic!("no skipped count in `{maps_line}`"));
    assert!(made >= 5, "{maps_line}");
    assert!(made + skipped >= 30, "{maps_line}");
    println!("{stdout}");
    for (i, m) in spooled.iter().enumerate() {
        let Some(map_source::Kind::Roadrunner(src)) =
            m.source.as_ref().and_then(|s| s.kind.clone())
        else {
            panic!("map {i} has source {:?}", m.source);
        };
        assert_eq!(src.model_version, version);
        assert_eq!(src.artifact_sha256, manifest.weights_sha256);
        assert!(!src.shadow);
        assert_eq!((m.rows, m.cols), (128, 128));
        let map = gridmap::GridMap::from_map_set(m).unwrap();
        let trav = map.layer("traversability").unwrap();
        assert!(trav.iter().all(|v| (0.0..=1.0).contains(v)), "map {i}");
        assert!(
            map.layer("elevation")
                .unwrap()
                .iter()
                .all(|v| v.is_finite())
        );
    }
    // Stamps strictly increase and follow the vehicle (the grid is placed at the odometry).
    for w in spooled.windows(2) {
        let t = |m: &MapSet| rr_proto::timestamp_to_nanos(m.timestamp.as_ref().unwrap()).unwrap();
        assert!(t(&w[1]) > t(&w[0]));
    }
    let first = spooled.first().unwrap().center.unwrap();
    let last = spooled.last().unwrap().center.unwrap();
    assert!(
        (last.x - first.x).hypot(last.y - first.y) > 2.0,
        "the map centre did not move: {first:?} -> {last:?}"
    );

    // And a subscriber outside the agent got them over Zenoh.
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    while received.lock().unwrap().is_empty() && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    let got = received.lock().unwrap();
    assert!(!got.is_empty(), "no map on fleet/veh-rr/roadrunner/map");
    assert!(got.len() <= made);
    assert_eq!(got[0].vehicle_id, "veh-rr");
    assert_eq!(got[0].layers.len(), 2);
}

#[test]
fn a_layout_without_the_models_cameras_refuses_the_model_and_a_silent_sensor_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let drive = dir.path().join("drive.mcap");
    rr_tests::record_small_drive(&drive, 12, 3.0).unwrap();
    write_model(&dir.path().join("models/production"));

    let (session, endpoint) = rr_tests::listening_session();
    let (_sub, statuses) = rr_tests::collect::<rr_proto::roadrunner::v1::VehicleStatus>(
        &session,
        "fleet/veh-l/status",
    );
    let cfg = dir.path().join("edge.toml");
    std::fs::write(
        &cfg,
        format!(
            "[vehicle]\nid = \"veh-l\"\n[zenoh]\nconnect = [\"{endpoint}\"]\n\
             [sensors]\nsource = \"replay\"\ncameras = [\"camera_front\"]\n\
             lidars = [\"lidar_front\", \"lidar_left\", \"lidar_right\", \"lidar_roof\"]\n\
             [spool]\ndir = \"{}\"\nquota_gib = 1.0\nsegment_mib = 64.0\n\
             [model]\nslot_dir = \"{}\"\n",
            dir.path().join("spool").display(),
            dir.path().join("models").display()
        ),
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_rr-edge"))
        .args(["run", "--config"])
        .arg(&cfg)
        .arg("--replay")
        .arg(&drive)
        .args(["--speed", "realtime"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    // The model needs four cameras the layout does not list: refused with the reason, and the
    // agent goes on with X-Racer.
    assert!(stdout.contains("rejected: model_load: 1"), "{stdout}");
    assert!(
        stdout.contains("roadrunner: no production model"),
        "{stdout}"
    );
    assert!(stderr.contains("camera_rear"), "{stderr}");
    assert!(!stdout.contains(" 0 X-Racer maps"), "{stdout}");
    // The LiDAR that never speaks is reported; the ones that do are not.
    let w: Vec<String> = statuses
        .lock()
        .unwrap()
        .iter()
        .flat_map(|s| s.warnings.clone())
        .collect();
    assert!(
        w.iter()
            .any(|x| x.starts_with("sensor silent: /lidar/lidar_roof/points")),
        "{w:?}"
    );
    assert!(
        !w.iter().any(|x| x.contains("/lidar/lidar_front/")),
        "{w:?}"
    );
}
