//! The `rr-edge` command line refuses bad input with a clear message and a failing status.
//! (Also makes `cargo test` build the binary that the multi-process tests in `tests/` run.)
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

fn rr_edge(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_rr-edge"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

#[test]
fn bad_configuration_and_arguments_fail_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, err) = rr_edge(&["run", "--config", "/nonexistent/edge.toml"]);
    assert!(!ok);
    assert!(err.contains("/nonexistent/edge.toml"), "{err}");

    let cfg = dir.path().join("edge.toml");
    std::fs::write(
        &cfg,
        format!(
            "[vehicle]\nid = \"veh-1\"\n[spool]\ndir = \"{}\"\nquota_gib = -1\n[model]\nslot_dir = \"{}\"\n",
            dir.path().join("spool").display(),
            dir.path().join("models").display()
        ),
    )
    .unwrap();
    let (ok, err) = rr_edge(&["run", "--config", cfg.to_str().unwrap()]);
    assert!(!ok);
    assert!(err.contains("spool.quota_gib"), "{err}");

    let (ok, err) = rr_edge(&["run", "--config", cfg.to_str().unwrap(), "--speed", "fast"]);
    assert!(!ok);
    assert!(err.contains("`fast`"), "{err}");
}
