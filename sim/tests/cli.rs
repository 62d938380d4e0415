//! `rr-sim` end to end: bad input gets a clear error and leaves no output file.

// Test helpers outside #[test] functions: a failure to spawn the binary is a test failure.
#![allow(clippy::expect_used)]

use std::process::{Command, Output};

fn rr_sim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rr-sim"))
        .args(args)
        .output()
        .expect("rr-sim runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn bad_input_fails_clearly_without_output() {
    let dir = tempfile::tempdir().expect("temp dir");
    let out = dir.path().join("drive.mcap");
    let out_s = out.to_str().expect("utf-8 temp path");
    let cases: [(&[&str], &str); 5] = [
        (&["--world", "moon:1"], "unknown ecoregion `moon`"),
        (&["--world", "oak-savanna:x"], "bad seed"),
        (
            &["--world", "oak-savanna:1", "--preset", "gpu"],
            "unknown preset `gpu`",
        ),
        (
            &["--world", "oak-savanna:1", "--duration", "-5s"],
            "must be positive",
        ),
        (
            &["--world", "oak-savanna:1", "--set", "camera.width=0"],
            "camera.width",
        ),
    ];
    for (args, expected) in cases {
        let mut full = vec!["record", "--out", out_s];
        full.extend_from_slice(args);
        let o = rr_sim(&full);
        assert!(!o.status.success(), "{args:?} succeeded");
        let msg = stderr(&o);
        assert!(msg.contains(expected), "{args:?}: {msg}");
        assert!(!msg.contains("panicked"), "{msg}");
        assert!(!out.exists(), "{args:?} left {out_s}");
    }
    let unwritable = dir.path().join("missing/dir/drive.mcap");
    let o = rr_sim(&[
        "record",
        "--world",
        "oak-savanna:1",
        "--duration",
        "1s",
        "--out",
        unwritable.to_str().expect("utf-8 temp path"),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("does not exist"), "{}", stderr(&o));
    assert_eq!(std::fs::read_dir(dir.path()).expect("read dir").count(), 0);
}

#[test]
fn list_names_every_ecoregion_and_preset() {
    let o = rr_sim(&["list"]);
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    for name in [
        "oak-savanna",
        "desert-canyon",
        "pine-forest",
        "cpu, paper",
        "camera.width",
    ] {
        assert!(text.contains(name), "{name} missing from:\n{text}");
    }
}
