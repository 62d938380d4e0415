//! build.rs embeds libtorch's directory as an rpath: this test executable starts and runs
//! libtorch with LD_LIBRARY_PATH unset.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::process::Command;

const CHILD: &str = "RR_RPATH_CHILD";

#[test]
fn child_runs_libtorch() {
    // Runs for real only inside the child process the test below starts.
    if std::env::var_os(CHILD).is_none() {
        return;
    }
    let t = tch::Tensor::from_slice(&[1.0f32, 2.0, 3.0]).sum(tch::Kind::Float);
    assert_eq!(t.double_value(&[]), 6.0);
}

#[test]
fn starts_without_ld_library_path() {
    let exe = std::env::current_exe().unwrap();
    let out = Command::new(&exe)
        .args(["--exact", "child_runs_libtorch", "--nocapture"])
        .env(CHILD, "1")
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "test binary failed without LD_LIBRARY_PATH:\n{text}"
    );
    assert!(text.contains("1 passed"), "{text}");
}
