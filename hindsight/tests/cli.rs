//! `rr-dataset` and `rr-eval` on bad input: a clear message, a failing exit status, no snapshot.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;

use sim::record::{Drive, SimConfig};
use sim::world::RouteKind;

fn run(bin: &str, args: &[&str]) -> (bool, String) {
    let out = Command::new(bin).args(args).output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

fn dataset(args: &[&str]) -> (bool, String) {
    run(env!("CARGO_BIN_EXE_rr-dataset"), args)
}

fn eval(args: &[&str]) -> (bool, String) {
    run(env!("CARGO_BIN_EXE_rr-eval"), args)
}

fn no_snapshot(root: &Path) -> bool {
    !root.join("snapshots").exists()
        || std::fs::read_dir(root.join("snapshots")).unwrap().count() == 0
}

#[test]
fn bad_input_is_refused_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    let r = root.to_str().unwrap();

    let (ok, text) = dataset(&["build", "--root", r, "--drive", "/nonexistent/drive.mcap"]);
    assert!(!ok && text.contains("does not exist"), "{text}");

    // A drive recorded without X-Racer maps.
    let drive = dir.path().join("drive.mcap");
    Drive {
        world: "desert-canyon:3".parse().unwrap(),
        route: RouteKind::Trail,
        duration_s: 1.0,
        config: SimConfig::preset("cpu").unwrap(),
    }
    .record(&drive, |_| {})
    .unwrap();
    let d = drive.to_str().unwrap();
    let (ok, text) = dataset(&["build", "--root", r, "--drive", d]);
    assert!(!ok, "{text}");
    assert!(
        text.contains("/xracer/map") && text.contains("rr-xracer run"),
        "{text}"
    );
    assert!(no_snapshot(&root));

    let (ok, text) = dataset(&[
        "build", "--root", r, "--drive", d, "--xracer", d, "--xracer", d,
    ]);
    assert!(!ok && text.contains("one --xracer per --drive"), "{text}");
    let (ok, text) = dataset(&["build", "--root", r, "--drive", d, "--split", "world"]);
    assert!(!ok && text.contains("--test-world"), "{text}");
    let (ok, text) = dataset(&["build", "--root", r, "--drive", d, "--preset", "huge"]);
    assert!(!ok && text.contains("unknown preset"), "{text}");
    let (ok, text) = dataset(&["show", "--root", r, "abc"]);
    assert!(!ok && text.contains("no snapshot `abc`"), "{text}");

    let (ok, text) = eval(&["--root", r, "--snapshot", "abc", "--json"]);
    assert!(!ok && text.contains("no snapshot `abc`"), "{text}");
    let (ok, text) = eval(&["--root", r, "--snapshot", "abc"]);
    assert!(!ok && text.contains("--out"), "{text}");
    let (ok, text) = eval(&[
        "--root",
        r,
        "--snapshot",
        "abc",
        "--json",
        "--sources",
        "lidar",
    ]);
    assert!(!ok && text.contains("unknown source `lidar`"), "{text}");
    let (ok, text) = eval(&["--root", r, "--snapshot", "abc", "--json", "--split", "dev"]);
    assert!(!ok && text.contains("unknown split `dev`"), "{text}");
}
