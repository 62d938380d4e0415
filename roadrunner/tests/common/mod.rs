//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::Command;

/// The workspace root.
pub fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The project venv's Python (`$RR_PYTHON`, which the Makefile exports, else `.venv/bin/python`).
pub fn python() -> PathBuf {
    match std::env::var_os("RR_PYTHON") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => workspace().join(".venv/bin/python"),
    }
}

/// Runs the PyTorch reference forward with `args`, panicking with its stderr on failure.
pub fn run_reference(args: &[&str]) {
    let script = workspace().join("roadrunner/tests/python/efficientnet_reference.py");
    let py = python();
    let out = Command::new(&py)
        .arg(&script)
        .args(args)
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "cannot run {} ({e}); run scripts/setup-python first",
                py.display()
            )
        });
    assert!(
        out.status.success(),
        "reference script failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Reads named tensors from a safetensors file.
pub fn read(path: &std::path::Path) -> std::collections::HashMap<String, tch::Tensor> {
    tch::Tensor::read_safetensors(path)
        .expect("readable safetensors")
        .into_iter()
        .collect()
}

/// Largest absolute difference of two tensors.
pub fn max_abs_diff(a: &tch::Tensor, b: &tch::Tensor) -> f64 {
    assert_eq!(a.size(), b.size(), "shapes differ");
    (a - b).abs().max().double_value(&[])
}
