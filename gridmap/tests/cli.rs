//! The `rr-recording` binary end to end: clear errors on bad input, info, recover and the demo.

// Test helpers outside #[test] functions: a failure to spawn the binary is a test failure.
#![allow(clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output};

fn rr_recording(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rr-recording"))
        .args(args)
        .output()
        .expect("rr-recording runs")
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn path_str(p: &Path) -> &str {
    p.to_str().expect("temp paths are UTF-8")
}

#[test]
fn info_on_a_file_that_is_not_mcap_fails_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("notes.mcap");
    std::fs::write(&file, "these are not the bytes you are looking for\n").unwrap();
    let out = rr_recording(&["info", path_str(&file)]);
    assert!(!out.status.success());
    let msg = text(&out);
    assert!(msg.contains("not an MCAP"), "{msg}");
    assert!(msg.contains("notes.mcap"), "{msg}");
    assert!(!msg.contains("panicked"), "{msg}");

    let missing = dir.path().join("missing.mcap");
    let out = rr_recording(&["info", path_str(&missing)]);
    assert!(!out.status.success());
    assert!(text(&out).contains("missing.mcap"), "{}", text(&out));
}

#[test]
fn demo_records_reads_back_and_salvages() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("demo");
    let out = rr_recording(&["demo", "--frames", "12", "--out", path_str(&out_dir)]);
    let log = text(&out);
    assert!(out.status.success(), "{log}");
    assert!(log.contains("recorded 38 messages"), "{log}");
    for png in [
        "xracer_elevation_yaw_fixed.png",
        "elevation_robot_centric.png",
        "elevation_robot_centric_inpainted.png",
        "traversability_robot_centric_median.png",
    ] {
        let meta = std::fs::metadata(out_dir.join(png)).unwrap();
        assert!(meta.len() > 1000, "{png} is {} bytes", meta.len());
    }

    // info on the intact file lists every topic; on the cut copy it warns and still answers.
    let drive = out_dir.join("demo_drive.mcap");
    let info = rr_recording(&["info", path_str(&drive)]);
    let listing = text(&info);
    assert!(info.status.success(), "{listing}");
    assert!(
        listing.contains("| /xracer/map | roadrunner.v1.MapSet | 12 |"),
        "{listing}"
    );
    assert!(
        listing.contains("| /xracer/grid | foxglove.Grid | 2 |"),
        "{listing}"
    );
    let crashed = out_dir.join("demo_drive_crashed.mcap");
    let info = rr_recording(&["info", path_str(&crashed)]);
    assert!(info.status.success(), "{}", text(&info));
    assert!(text(&info).contains("no usable summary"), "{}", text(&info));

    // recover refuses to overwrite, then writes a complete file that opens strictly.
    let salvaged = out_dir.join("demo_drive_salvaged.mcap");
    let again = rr_recording(&["recover", path_str(&crashed), "--out", path_str(&salvaged)]);
    assert!(!again.status.success());
    assert!(text(&again).contains("already exists"), "{}", text(&again));
    let reader = gridmap::recording::RecordingReader::open(&salvaged).unwrap();
    let (_, report) = gridmap::recording::RecordingReader::recover(&crashed).unwrap();
    assert_eq!(reader.info().message_count, report.messages_recovered);
    assert!(report.messages_recovered > 0 && report.messages_recovered < 38);
}
