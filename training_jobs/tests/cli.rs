//! `rr-train` as processes: fit, predict, then `rr-eval --model` and `--predictions` scoring the
//! artifact next to X-Racer; bad arguments get an error that says what to do.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

fn rr_train() -> Command {
    Command::new(env!("CARGO_BIN_EXE_rr-train"))
}

/// `rr-eval` is a binary of the hindsight package, built into the same directory by
/// `cargo test --workspace` (`make test`).
fn rr_eval() -> PathBuf {
    let p = Path::new(env!("CARGO_BIN_EXE_rr-train")).with_file_name("rr-eval");
    assert!(
        p.is_file(),
        "{} missing: run the workspace tests (make test) or `cargo build -p rr-hindsight --bins` with the same profile",
        p.display()
    );
    p
}

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{cmd:?} failed:\n{text}");
    text
}

#[test]
fn fit_predict_and_score_an_artifact() {
    let d = common::dataset("cli-tests");
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join("model");
    let root = d.root.to_str().unwrap();
    let out = run(rr_train()
        .args([
            "fit",
            "--root",
            root,
            "--snapshot",
            &d.id[..12],
            "--steps",
            "3",
            "--batch-size",
            "2",
            "--max-train-samples",
            "4",
            "--max-val-samples",
            "3",
            "--device",
            "cpu",
            "--out",
        ])
        .arg(&model));
    assert!(out.contains("validation (3 samples"), "{out}");
    assert!(out.contains("| full |") && out.contains("X-Racer"), "{out}");
    // The artifact through rr-eval: the prediction set is made once and cached.
    let md = tmp.path().join("cmp.md");
    let eval = |extra: &[&str]| {
        let mut c = Command::new(rr_eval());
        c.args([
            "--root",
            root,
            "--snapshot",
            &d.id,
            "--split",
            "val",
            "--json",
        ])
        .args(extra)
        .args(["--sources", "xracer", "--compare-md"])
        .arg(&md);
        run(&mut c)
    };
    let json = eval(&["--model", model.to_str().unwrap()]);
    let v: serde_json::Value = serde_json::from_str(&json[json.find('{').unwrap()..]).unwrap();
    let names: Vec<&str> = v["sources"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["source"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["xracer", "roadrunner"]);
    let rr = &v["sources"][1]["metrics"];
    assert!(rr["elevation"]["mae"].as_f64().unwrap().is_finite());
    assert!(rr["traversability"]["mse"].as_f64().unwrap() >= 0.0);
    let cached: Vec<_> = std::fs::read_dir(d.root.join("predictions"))
        .unwrap()
        .collect();
    assert_eq!(cached.len(), 1);
    // The same set, named, through --predictions.
    let set = tmp.path().join("val.safetensors");
    run(rr_train()
        .args(["predict", "--artifact"])
        .arg(&model)
        .args([
            "--root",
            root,
            "--snapshot",
            &d.id,
            "--split",
            "val",
            "--device",
            "cpu",
            "--out",
        ])
        .arg(&set));
    let json2 = eval(&["--predictions", &format!("tiny={}", set.display())]);
    let v2: serde_json::Value = serde_json::from_str(&json2[json2.find('{').unwrap()..]).unwrap();
    assert_eq!(v2["sources"][1]["source"], "tiny");
    assert_eq!(
        v2["sources"][1]["metrics"]["elevation"]["mae"],
        v["sources"][1]["metrics"]["elevation"]["mae"]
    );
    // A set made for another split is refused, naming the split.
    let out = Command::new(rr_eval())
        .args([
            "--root",
            root,
            "--snapshot",
            &d.id,
            "--split",
            "train",
            "--json",
        ])
        .args(["--predictions", set.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("split val") && err.contains("rr-train predict"),
        "{err}"
    );
}

#[test]
fn bad_arguments_say_what_to_do() {
    let d = common::dataset("cli-tests");
    let tmp = tempfile::tempdir().unwrap();
    let fail = |args: &[&str]| {
        let out = rr_train().args(args).output().unwrap();
        assert!(!out.status.success(), "{args:?} succeeded");
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let root = d.root.to_str().unwrap();
    let out = tmp.path().join("m");
    let out = out.to_str().unwrap();
    let e = fail(&[
        "fit",
        "--root",
        root,
        "--snapshot",
        &d.id,
        "--ablation",
        "no-camera",
        "--out",
        out,
    ]);
    assert!(e.contains("lidar-only"), "{e}");
    let e = fail(&[
        "fit",
        "--root",
        root,
        "--snapshot",
        &d.id,
        "--preset",
        "paper",
        "--steps",
        "1",
        "--out",
        out,
    ]);
    assert!(e.contains("--preset cpu"), "{e}");
    let e = fail(&["fit", "--root", root, "--snapshot", "ffff", "--out", out]);
    assert!(e.contains("ffff"), "{e}");
    let e = fail(&[
        "fit",
        "--root",
        root,
        "--snapshot",
        &d.id,
        "--trunk-weights",
        "/nonexistent.safetensors",
        "--out",
        out,
    ]);
    assert!(e.contains("make setup"), "{e}");
    let e = fail(&[
        "predict",
        "--artifact",
        "/nonexistent",
        "--root",
        root,
        "--snapshot",
        &d.id,
        "--out",
        out,
    ]);
    assert!(e.contains("manifest.json"), "{e}");
}
