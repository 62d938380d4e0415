//! `rr-fleet` as a process against `rr-hub serve --no-flywheel` as a process: status and
//! models list (tables and `--json`), a rollout start, an operator's promotion and rollback that
//! move the registry's aliases (checked in the registry after the hub stopped), and bad input
//! that fails with a message saying what to do.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::Path;
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

use model_registry::{Lineage, Registry, VersionId};

const HUB: &str = env!("CARGO_BIN_EXE_rr-hub");
const FLEET: &str = env!("CARGO_BIN_EXE_rr-fleet");

fn register(reg: &Registry, artifact: &Path, validated: bool) -> VersionId {
    let v = reg
        .begin(Lineage {
            dataset_snapshot: "none".into(),
            parent: None,
            training_config: serde_json::Value::Null,
            code_version: "test".into(),
        })
        .unwrap();
    reg.register(v, artifact).unwrap();
    if validated {
        reg.attach_gate_report(v, serde_json::json!({"test": true}), true, "passed")
            .unwrap();
    }
    v
}

/// The hub, killed when dropped so a failed assertion never leaves it running.
struct HubProcess(Child);

impl Drop for HubProcess {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn fleet(endpoint: &str, args: &[&str]) -> Output {
    Command::new(FLEET)
        .args(["--connect", endpoint, "--timeout-s", "10"])
        .args(args)
        .output()
        .unwrap()
}

fn ok(endpoint: &str, args: &[&str]) -> String {
    let out = fleet(endpoint, args);
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "rr-fleet {args:?} failed: {}{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn json(endpoint: &str, args: &[&str]) -> serde_json::Value {
    let mut a = args.to_vec();
    a.push("--json");
    serde_json::from_str(&ok(endpoint, &a)).unwrap()
}

fn refused(endpoint: &str, args: &[&str]) -> String {
    let out = fleet(endpoint, args);
    assert!(!out.status.success(), "rr-fleet {args:?} succeeded");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn rr_fleet_reads_status_and_models_and_moves_aliases_through_a_running_hub() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("hub");
    drop(hub::store::Store::open(&data).unwrap());
    {
        let reg = Registry::open_with_key_file(&data.join("registry")).unwrap();
        let a = tmp.path().join("a");
        roadrunner::artifact::write_untrained_artifact(&a, &common::narrow_cpu_model(), None)
            .unwrap();
        let mut other = common::narrow_cpu_model();
        other.decoder.channels = [8, 8, 16];
        let b = tmp.path().join("b");
        roadrunner::artifact::write_untrained_artifact(&b, &other, None).unwrap();
        assert_eq!(register(&reg, &a, true), VersionId(1));
        assert_eq!(register(&reg, &b, false), VersionId(2));
    }
    let config = tmp.path().join("hub.toml");
    // auto_start off: the operator starts the rollout.
    std::fs::write(
        &config,
        format!(
            "data_dir = {:?}\nflywheel = false\n[rollout]\nauto_start = false\nassignment_period_s = 0.5\n",
            data.display().to_string()
        ),
    )
    .unwrap();
    let endpoint = common::local_endpoint();
    let _hub = HubProcess(
        Command::new(HUB)
            .args(["serve", "--config", config.to_str().unwrap()])
            .args(["--listen", &endpoint])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    // Ready once it answers.
    let deadline = Instant::now() + Duration::from_secs(60);
    let status = loop {
        let out = fleet(&endpoint, &["status", "--json"]);
        if out.status.success() {
            break serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap();
        }
        assert!(Instant::now() < deadline, "the hub never answered");
        std::thread::sleep(Duration::from_millis(300));
    };
    assert_eq!(status["vehicles"].as_array().unwrap().len(), 0);
    let stages = status["stages"].as_array().unwrap();
    assert_eq!(stages.len(), 2);
    assert_eq!(stages[0]["group"], "canary");
    assert_eq!(stages[0]["phase"], "idle");
    assert_eq!(status["key_id"].as_str().unwrap().len(), 64);
    let table = ok(&endpoint, &["status"]);
    assert!(table.contains("| canary | - | - | idle |"), "{table}");

    let models = json(&endpoint, &["models", "list"]);
    let rows = models.as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(
        (rows[0]["version"].as_str(), rows[0]["status"].as_str()),
        (Some("v1"), Some("validated"))
    );
    assert_eq!(rows[1]["status"], "registered");
    assert!(ok(&endpoint, &["models", "list"]).contains("| v2 | registered |"));

    // Start v1 at canary; a second start of v2 (not validated) is refused with the way out.
    let r = json(
        &endpoint,
        &[
            "rollout",
            "v1",
            "--canary",
            "canary",
            "--actor",
            "alice",
            "--reason",
            "first rollout",
        ],
    );
    assert_eq!(r["stages"][0]["candidate"], 1);
    assert_eq!(r["stages"][0]["phase"], "shadow");
    let e = refused(
        &endpoint,
        &["rollout", "v2", "--canary", "canary", "--reason", "x"],
    );
    assert!(e.contains("not validated"), "{e}");

    // The operator approves v1 in canary: production v1, candidate gone, widened to default.
    let r = json(
        &endpoint,
        &[
            "models",
            "promote",
            "v1",
            "--group",
            "canary",
            "--actor",
            "alice",
            "--reason",
            "looks fine",
        ],
    );
    assert_eq!(r["stages"][0]["production"], 1);
    assert!(r["stages"][0]["candidate"].is_null());
    assert_eq!(r["stages"][1]["candidate"], 1, "{r}");
    // v2 without --force is refused; with it, it is canary's production.
    let e = refused(
        &endpoint,
        &[
            "models", "promote", "v2", "--group", "canary", "--reason", "x",
        ],
    );
    assert!(e.contains("--force"), "{e}");
    let out = ok(
        &endpoint,
        &[
            "models", "promote", "v2", "--group", "canary", "--force", "--actor", "bob",
            "--reason", "hotfix",
        ],
    );
    assert!(out.contains("canary/production = v2 (from v1)"), "{out}");
    let shown = json(&endpoint, &["models", "show", "v2"]);
    assert_eq!(shown["aliases"][0]["group"], "canary");
    assert_eq!(shown["record"]["status"]["state"], "registered");
    assert!(shown["manifest"]["weights_sha256"].as_str().unwrap().len() == 64);
    // Rollback: canary back to v1.
    let r = json(
        &endpoint,
        &[
            "models",
            "rollback",
            "--group",
            "canary",
            "--actor",
            "carol",
            "--reason",
            "fog regression",
        ],
    );
    assert_eq!(r["stages"][0]["production"], 1, "{r}");

    // Bad input says what to do.
    for (args, expected) in [
        (vec!["models", "show", "v9"], "no model version v9"),
        (vec!["models", "show", "nine"], "versions look like v3"),
        (
            vec![
                "models", "promote", "v1", "--group", "nowhere", "--reason", "x",
            ],
            "not a rollout stage",
        ),
        (
            vec!["models", "rollback", "--group", "default", "--reason", "x"],
            "no production model",
        ),
        (vec!["jobs", "list"], "--no-flywheel"),
        (vec!["jobs", "logs", "../etc"], "no job id"),
        (vec!["train", "--reason", "x"], "--no-flywheel"),
    ] {
        let e = refused(&endpoint, &args);
        assert!(e.contains(expected), "{args:?}: {e}");
    }
    assert_eq!(
        json(&endpoint, &["datasets", "list"])
            .as_array()
            .unwrap()
            .len(),
        0
    );
    // No hub there: a clear error, not a hang.
    let nobody = common::local_endpoint();
    let out = Command::new(FLEET)
        .args(["--connect", &nobody, "--timeout-s", "2", "models", "list"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("rr-hub serve") || e.contains("cannot reach"),
        "{e}"
    );
    drop(_hub);

    // Every move is in the registry's audit log with its actor.
    let reg = Registry::open_with_key_file(&data.join("registry")).unwrap();
    assert_eq!(
        reg.alias("canary", "production").unwrap(),
        Some(VersionId(1))
    );
    // The forced v2 was widened to default's shadow, and its rollout stopped with the rollback.
    assert_eq!(reg.alias("default", "candidate").unwrap(), None);
    let moves: Vec<(String, Option<VersionId>, Option<VersionId>, String)> = reg
        .audit(0)
        .unwrap()
        .into_iter()
        .filter(|e| e.group.is_some())
        .map(|e| {
            (
                e.actor,
                e.from,
                e.to,
                format!("{}/{}", e.group.unwrap(), e.alias.unwrap()),
            )
        })
        .collect();
    let v = |n| Some(VersionId(n));
    assert_eq!(
        moves,
        vec![
            ("alice".into(), None, v(1), "canary/candidate".into()),
            ("alice".into(), None, v(1), "canary/production".into()),
            ("alice".into(), v(1), None, "canary/candidate".into()),
            ("rollout".into(), None, v(1), "default/candidate".into()),
            ("bob".into(), v(1), v(2), "canary/production".into()),
            ("rollout".into(), v(1), v(2), "default/candidate".into()),
            ("carol".into(), v(2), v(1), "canary/production".into()),
            ("rollout".into(), v(2), None, "default/candidate".into()),
        ]
    );
}
