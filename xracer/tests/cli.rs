//! `rr-xracer` end to end on a short simulated drive, and its errors on bad input.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output};

use gridmap::recording::RecordingReader;
use rr_proto::roadrunner::v1 as pb;
use sim::record::{Drive, SimConfig};
use sim::world::{Ecoregion, RouteKind, WorldId};

fn rr_xracer(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rr-xracer"))
        .args(args)
        .output()
        .expect("rr-xracer runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn record(path: &Path, seconds: f64) {
    let mut config = SimConfig::preset("cpu").unwrap();
    for o in [
        "camera.width=88",
        "camera.height=64",
        "lidar.azimuth_step_deg=1.2",
    ] {
        config.apply_override(o).unwrap();
    }
    Drive {
        world: WorldId::new(Ecoregion::OakSavanna, 9002),
        route: RouteKind::Trail,
        duration_s: seconds,
        config,
    }
    .record(path, |_| {})
    .unwrap();
}

#[test]
fn run_and_report_over_a_simulated_drive() {
    let dir = tempfile::tempdir().unwrap();
    let drive = dir.path().join("drive.mcap");
    record(&drive, 2.0);
    let out = dir.path().join("xracer.mcap");
    let run = rr_xracer(&[
        "run",
        drive.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", stderr(&run));
    let reader = RecordingReader::open(&out).unwrap();
    // 20 sweeps at 10 Hz -> one map per sweep.
    assert_eq!(reader.info().topic_counts()["/xracer/map"], 20);
    let mut last_seq = 0;
    for m in reader.messages() {
        let msg: pb::MapSet = m.unwrap().decode().unwrap();
        let maps = xracer::XRacerMaps::from_map_set(&msg).unwrap();
        assert!(msg.sequence > last_seq);
        last_seq = msg.sequence;
        assert_eq!(maps.map.geometry().rows(), 128);
        let known = maps
            .map
            .layer("traversability")
            .unwrap()
            .iter()
            .filter(|v| !v.is_nan())
            .count();
        assert!(known > 128 * 128 / 2, "most of the map is known: {known}");
    }
    let meta = &reader.info().metadata[0];
    assert_eq!(meta.name, "rr-xracer");
    assert_eq!(meta.entries["maps"], "20");

    let report = rr_xracer(&["report", "--drive", drive.to_str().unwrap()]);
    assert!(report.status.success(), "{}", stderr(&report));
    let table = String::from_utf8_lossy(&report.stdout);
    assert!(
        table.contains("| 0–5 m |") && table.contains("**< 15 m**"),
        "{table}"
    );
    assert!(table.contains("oak-savanna:9002"), "{table}");
}

#[test]
fn bad_input_fails_clearly_without_output() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let out_s = out.to_str().unwrap();
    let not_mcap = dir.path().join("notes.txt");
    std::fs::write(&not_mcap, "not a recording").unwrap();
    let missing = dir.path().join("missing.mcap");
    let no_dir = dir.path().join("nope").join("out.mcap");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["run", missing.to_str().unwrap(), "--out", out_s],
            "does not exist",
        ),
        (
            vec!["run", not_mcap.to_str().unwrap(), "--out", out_s],
            "notes.txt",
        ),
        (
            vec![
                "run",
                not_mcap.to_str().unwrap(),
                "--out",
                out_s,
                "--preset",
                "gpu",
            ],
            "unknown X-Racer preset `gpu`",
        ),
        (
            vec![
                "run",
                not_mcap.to_str().unwrap(),
                "--out",
                no_dir.to_str().unwrap(),
            ],
            "does not exist",
        ),
        (
            vec!["report", "--drive", missing.to_str().unwrap()],
            "does not exist",
        ),
    ];
    for (args, expected) in cases {
        let o = rr_xracer(&args);
        assert!(!o.status.success(), "{args:?} should fail");
        let err = stderr(&o);
        assert!(
            err.contains(expected),
            "{args:?}: expected `{expected}` in: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
        assert!(!out.exists(), "{args:?} left an output file");
    }
}
