//! Fault tests of the rollout as separate processes on localhost (issue 9): a real `rr-hub
//! serve` (its rollout controller, assignments and model queryables; no flywheel) and
//! `rr-edge run` agents that follow its signed assignments.
//!
//! - an agent killed (`kill -9`) while it downloads a `paper`-sized model resumes the download
//!   from its part file when it starts again, verifies it and runs it;
//! - a model whose stored weights were damaged on the hub is refused by every agent, each
//!   keeping its production model and reporting the refusal on its status;
//! - a hub killed during a rollout stage (while the canary's shadow evidence accumulates, and
//!   again right after the promotion) resumes the stage from the aliases, the audit log and the
//!   stored evidence: nothing is started twice, nothing is lost, the vehicle is not re-sent
//!   anything it already has.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod rig;

use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use rig::{
    Hub, fleet, follower_log, production_of, registry_args, run_json, run_ok,
    set_traversability_bias, stage_of, start_follower, start_hub, vehicle_of, wait_alias,
    wait_production,
};
use rr_tests::{free_port, record_drive, sha256_hex, signal};
use serde_json::Value;

/// A hub with a registry and a signing key, no flywheel, and its rollout settings.
struct Fleet {
    dir: tempfile::TempDir,
    hub_toml: PathBuf,
    endpoint: String,
    registry: String,
    key_file: String,
    /// The hub's public key, which the vehicles trust.
    trusted: String,
}

impl Fleet {
    /// Two stages, canary then default, judged over `min_distance_m` of shadow driving, started
    /// by the test's operator (no automatic start of a validated version); the
    /// gate's tolerances admit two untrained models (they test what the rollout does, not
    /// what a good model is); no regression watch within the test's distances.
    fn new(min_distance_m: f64) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let key_file = d.join("hub-signing.key");
        let key = model_registry::signing::load_or_create_signing_key(&key_file).unwrap();
        let trusted = model_registry::signing::public_key_hex(&key);
        let data = d.join("hub");
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let hub_toml = d.join("hub.toml");
        std::fs::write(
            &hub_toml,
            format!(
                "data_dir = \"{}\"\n[zenoh]\nlisten = [\"{endpoint}\"]\n\
                 [ingest]\nhub_id = \"hub-faults\"\n\
                 [registry]\nkey_file = \"{}\"\n\
                 [rollout]\nstages = [\"canary\", \"default\"]\nauto_start = false\nmin_distance_m = {min_distance_m}\n\
                 max_mse_vs_xracer = 1.0\nmse_tolerance = 1.0\nf1_tolerance = 1.0\n\
                 watch_distance_m = 100000.0\nregression_tolerance = 1.0\n\
                 assignment_period_s = 1.0\n",
                data.display(),
                key_file.display()
            ),
        )
        .unwrap();
        // The hub makes its data directory (the registry lives in it), then the test
        // registers versions with `rr-registry` while no hub holds the registry open.
        let mut hub = start_hub(&hub_toml, &["--no-flywheel"]);
        assert!(
            hub.wait_for(
                &["rollout: publishing assignments"],
                Duration::from_secs(60)
            )
            .is_some(),
            "the hub did not start; log:\n{}",
            hub.text()
        );
        hub.stop();
        Fleet {
            registry: data.join("registry").to_str().unwrap().to_string(),
            key_file: key_file.to_str().unwrap().to_string(),
            dir,
            hub_toml,
            endpoint,
            trusted,
        }
    }

    fn path(&self, p: &str) -> PathBuf {
        self.dir.path().join(p)
    }

    fn registry(&self, rest: &[&str]) -> Vec<u8> {
        run_ok(
            "rr-registry",
            &registry_args(&self.registry, &self.key_file, rest),
        )
    }

    /// An untrained `preset` artifact in `<dir>/<name>`.
    fn init_artifact(&self, preset: &str, name: &str) -> PathBuf {
        let out = self.path(name);
        run_ok(
            "rr-train",
            &["init", "--preset", preset, "--out", out.to_str().unwrap()],
        );
        out
    }

    /// Registers `artifact` as the next version (gated as validated when `validated`).
    fn register(&self, artifact: &Path, validated: bool) -> String {
        let v = String::from_utf8(self.registry(&[
            "begin",
            "--snapshot",
            "none",
            "--code-version",
            "rollout-faults",
        ]))
        .unwrap()
        .trim()
        .to_string();
        self.registry(&["register", &v, "--artifact", artifact.to_str().unwrap()]);
        if validated {
            let report = self.path(&format!("gate-{v}.json"));
            std::fs::write(&report, r#"{"test": "rollout_faults", "passed": true}"#).unwrap();
            self.registry(&[
                "gate",
                &v,
                "--report",
                report.to_str().unwrap(),
                "--validated",
                "--reason",
                "rollout fault test",
            ]);
        }
        v
    }

    fn start_hub(&self) -> Hub {
        let mut hub = start_hub(&self.hub_toml, &["--no-flywheel"]);
        assert!(
            hub.wait_for(
                &["rollout: publishing assignments"],
                Duration::from_secs(60)
            )
            .is_some(),
            "the hub did not start its rollout; log:\n{}",
            hub.text()
        );
        hub
    }

    /// `rr-fleet models promote <v> --group <g>` by the test's operator.
    fn promote(&self, version: &str, group: &str, force: bool) -> Value {
        let mut args = vec![
            "models",
            "promote",
            version,
            "--group",
            group,
            "--actor",
            "tester",
            "--reason",
            "rollout fault test",
        ];
        if force {
            args.push("--force");
        }
        fleet(&self.endpoint, &args)
    }

    fn follower(&self, vehicle: &str, group: &str, drive: &Path, run: &str, linger: u64) -> Child {
        start_follower(
            (self.dir.path(), &self.endpoint),
            (vehicle, group),
            drive,
            &self.trusted,
            (run, linger),
        )
    }

    /// The registry's audit log.
    fn audit(&self) -> Vec<Value> {
        let audit = run_json(
            "rr-registry",
            &registry_args(&self.registry, &self.key_file, &["audit", "--json"]),
        );
        audit.as_array().unwrap().clone()
    }
}

/// A vehicle's log (written without terminal colours).
fn log_of(vehicle: &str, run: &str) -> String {
    std::fs::read_to_string(follower_log(vehicle, run)).unwrap_or_default()
}

/// The integer after `name=` in a tracing line.
fn field(line: &str, name: &str) -> u64 {
    let marker = format!("{name}=");
    let rest = &line[line
        .find(&marker)
        .unwrap_or_else(|| panic!("no {marker} in {line}"))
        + marker.len()..];
    rest.split(|c: char| !c.is_ascii_digit())
        .next()
        .unwrap()
        .parse()
        .unwrap_or_else(|e| panic!("{marker} in {line}: {e}"))
}

#[test]
fn an_edge_killed_while_downloading_a_model_resumes_the_download_and_verifies_it() {
    let f = Fleet::new(1000.0);
    let artifact = f.init_artifact("paper", "paper-artifact");
    let weights = std::fs::read(artifact.join("weights.safetensors")).unwrap();
    let total = weights.len() as u64;
    assert!(
        total > 50_000_000,
        "a paper model has {total} bytes of weights"
    );
    let v1 = f.register(&artifact, false);
    let hub = f.start_hub();
    // Forced: an untrained model is not validated; the operator rolls it out anyway.
    f.promote(&v1, "default", true);
    let drive = f.path("drive.mcap");
    record_drive(&drive, 51, 12.0, &[]).unwrap();

    let slots = f.path("models-car-a");
    let part = slots.join(format!("staging/{v1}/weights.safetensors.part"));
    let mut edge = f.follower("car-a", "default", &drive, "download-1", 120);
    // Freeze the agent as soon as its download has begun, then kill it: a `kill -9` in the
    // middle of the weights, not before or after them.
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        if std::fs::metadata(&part).is_ok_and(|m| m.len() > 0) {
            signal(&edge, "-STOP");
            break;
        }
        if let Some(status) = edge.try_wait().unwrap() {
            panic!(
                "the agent exited ({status}) before downloading; log:\n{}",
                log_of("car-a", "download-1")
            );
        }
        assert!(
            Instant::now() < deadline,
            "no download within 120 s; agent log:\n{}\nhub log:\n{}",
            log_of("car-a", "download-1"),
            hub.text()
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    edge.kill().unwrap();
    edge.wait().unwrap();
    let left = std::fs::metadata(&part).unwrap().len();
    assert!(
        left > 0 && left < total,
        "the part holds {left} of {total} bytes: the kill did not land mid-download"
    );
    assert!(
        std::fs::symlink_metadata(slots.join("production")).is_err(),
        "nothing is in production before the download completes"
    );

    let mut edge = f.follower("car-a", "default", &drive, "download-2", 120);
    let ok = wait_production(&f.endpoint, "car-a", &v1, Duration::from_secs(240));
    let log = log_of("car-a", "download-2");
    let _ = edge.kill();
    let _ = edge.wait();
    assert!(
        ok,
        "car-a never ran {v1} after the restart; log:\n{log}\nhub log:\n{}",
        hub.text()
    );
    let installed = log
        .lines()
        .find(|l| l.contains("rollout: production fetched and installed"))
        .unwrap_or_else(|| panic!("no install in the log:\n{log}"));
    // The second run took the part as it was and fetched only the rest.
    assert_eq!(field(installed, "resumed"), left, "{installed}");
    let fetched = field(installed, "bytes");
    let manifest_bytes = std::fs::metadata(artifact.join("manifest.json"))
        .unwrap()
        .len();
    assert!(
        fetched >= total - left && fetched <= total - left + manifest_bytes,
        "fetched {fetched} bytes after resuming at {left} of {total}: {installed}"
    );
    // What runs is byte for byte the registered weights, and the staging area is gone.
    let production = std::fs::canonicalize(slots.join("production")).unwrap();
    assert_eq!(
        sha256_hex(&std::fs::read(production.join("weights.safetensors")).unwrap()),
        sha256_hex(&weights)
    );
    assert!(!slots.join(format!("staging/{v1}")).exists());
    hub.stop();
}

#[test]
fn a_model_damaged_on_the_hub_is_refused_by_every_edge_and_production_stays() {
    let f = Fleet::new(1000.0);
    let good = f.init_artifact("cpu", "v1-artifact");
    let bad = f.init_artifact("cpu", "v2-artifact");
    set_traversability_bias(&bad, 2.0);
    let v1 = f.register(&good, false);
    let v2 = f.register(&bad, false);
    let hub = f.start_hub();
    f.promote(&v1, "default", true);
    let drive = f.path("drive.mcap");
    record_drive(&drive, 52, 30.0, &[]).unwrap();
    let vehicles = ["car-a", "car-b", "car-c"];
    let mut edges: Vec<Child> = vehicles
        .iter()
        .map(|v| f.follower(v, "default", &drive, "damaged", 120))
        .collect();
    for v in vehicles {
        assert!(
            wait_production(&f.endpoint, v, &v1, Duration::from_secs(180)),
            "{v} never ran {v1}; log:\n{}\nhub log:\n{}",
            log_of(v, "damaged"),
            hub.text()
        );
    }

    // One byte of v2's stored weights flipped on the hub, after it was signed.
    let sha = sha256_hex(&std::fs::read(bad.join("weights.safetensors")).unwrap());
    let blob = Path::new(&f.registry)
        .join(model_registry::registry::BLOBS_DIR)
        .join(&sha[..2])
        .join(&sha);
    let mut bytes = std::fs::read(&blob)
        .unwrap_or_else(|e| panic!("{}: {e} (the registry's blob layout)", blob.display()));
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x01;
    let mut perms = std::fs::metadata(&blob).unwrap().permissions();
    #[allow(clippy::permissions_set_readonly_false)]
    perms.set_readonly(false);
    std::fs::set_permissions(&blob, perms).unwrap();
    std::fs::write(&blob, &bytes).unwrap();
    f.promote(&v2, "default", true);

    // Every vehicle fetches v2, finds the weights' sha256 is not the signed one, discards them
    // and reports the refusal on its status, while it keeps running v1.
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut refused = Vec::new();
    for v in vehicles {
        let seen = loop {
            let log = log_of(v, "damaged");
            let line = log
                .lines()
                .find(|l| {
                    l.contains("model_refused")
                        && l.contains(&format!("{v2}/weights.safetensors"))
                        && l.contains("the signed manifest says")
                })
                .map(String::from);
            let warned = vehicle_of(&f.endpoint, v).is_some_and(|s| {
                s["warnings"].as_array().is_some_and(|w| {
                    w.iter()
                        .any(|w| w.as_str().is_some_and(|w| w.starts_with("model_refused")))
                })
            });
            if let (Some(line), true) = (line, warned) {
                break line;
            }
            assert!(
                Instant::now() < deadline,
                "{v} did not refuse the damaged {v2} within 120 s; log:\n{log}\nhub log:\n{}",
                hub.text()
            );
            std::thread::sleep(Duration::from_millis(500));
        };
        refused.push(seen);
    }
    // Given the time of another retry each: still v1 everywhere, v2 in no slot.
    std::thread::sleep(Duration::from_secs(3));
    for v in vehicles {
        assert_eq!(
            production_of(&f.endpoint, v).as_deref(),
            Some(v1.as_str()),
            "{v}"
        );
        let slots = f.path(&format!("models-{v}"));
        let production = std::fs::canonicalize(slots.join("production")).unwrap();
        assert_eq!(
            sha256_hex(&std::fs::read(production.join("weights.safetensors")).unwrap()),
            sha256_hex(&std::fs::read(good.join("weights.safetensors")).unwrap()),
            "{v}"
        );
        for slot in ["a", "b"] {
            let version = std::fs::read_to_string(slots.join("slots").join(slot).join("version"))
                .unwrap_or_default();
            assert_ne!(
                version.trim(),
                v2,
                "{v} installed the damaged model in slot {slot}"
            );
        }
    }
    for e in &mut edges {
        let _ = e.kill();
        let _ = e.wait();
    }
    eprintln!("refusals:\n{}", refused.join("\n"));
    hub.stop();
}

#[test]
fn a_hub_killed_during_a_rollout_stage_resumes_it_from_the_audit_log() {
    let min_distance_m = 14.0;
    let f = Fleet::new(min_distance_m);
    let a1 = f.init_artifact("cpu", "v1-artifact");
    // v1's weights with a nudged head (`init` draws new random weights each time): predictions
    // barely apart, so v2 passes the gate against v1 on the same frames.
    let a2 = f.path("v2-artifact");
    std::fs::create_dir_all(&a2).unwrap();
    for file in ["weights.safetensors", "manifest.json"] {
        std::fs::copy(a1.join(file), a2.join(file)).unwrap();
    }
    set_traversability_bias(&a2, 0.05);
    let v1 = f.register(&a1, true);
    let v2 = f.register(&a2, true);
    let drive = f.path("drive.mcap");
    record_drive(&drive, 53, 50.0, &[]).unwrap();
    let span = rr_tests::odometry_span_m(&drive).unwrap();
    assert!(
        span > 2.5 * min_distance_m,
        "the drive covers {span:.1} m, too little to judge {min_distance_m} m twice over"
    );
    let ep = f.endpoint.clone();
    let mut hub = f.start_hub();
    f.promote(&v1, "default", false);
    f.promote(&v1, "canary", false);
    fleet(
        &ep,
        &[
            "rollout",
            &v2,
            "--canary",
            "canary",
            "--actor",
            "tester",
            "--reason",
            "rollout fault test",
        ],
    );
    let n2: u64 = v2[1..].parse().unwrap();
    wait_alias(
        &mut hub,
        &ep,
        ("canary", "candidate", n2),
        Duration::from_secs(10),
    );
    let mut edge = f.follower("car-a", "canary", &drive, "restart", 60);

    // 1. Killed while the canary's evidence accumulates (some reports in, not enough).
    let deadline = Instant::now() + Duration::from_secs(240);
    let before = loop {
        let stage = stage_of(&fleet(&ep, &["status"]), "canary").unwrap();
        let d = stage["shadow"]["distance_m"].as_f64().unwrap_or(0.0);
        if d >= 3.0 && d < min_distance_m * 0.75 {
            break stage;
        }
        assert!(
            d < min_distance_m * 0.75,
            "the evidence grew past {d:.1} m between two polls; status {stage}"
        );
        assert!(
            Instant::now() < deadline,
            "no shadow evidence within 240 s: {stage}\nvehicle log:\n{}\nhub log:\n{}",
            log_of("car-a", "restart"),
            hub.text()
        );
        let _ = hub.wait_for(&["\u{0}"], Duration::from_millis(300));
    };
    eprintln!("kill -9 of the hub while the canary shadows: {before}");
    hub.kill9();
    let mut hub = f.start_hub();
    let after = stage_of(&fleet(&ep, &["status"]), "canary").unwrap();
    assert_eq!(after["candidate"], n2, "{after}");
    assert_eq!(after["phase"], "shadow", "{after}");
    // The same stage (its audit entry), with every report it had counted.
    assert_eq!(
        after["shadow"]["since_seq"], before["shadow"]["since_seq"],
        "{after}"
    );
    assert!(
        after["shadow"]["distance_m"].as_f64().unwrap()
            >= before["shadow"]["distance_m"].as_f64().unwrap(),
        "{before} -> {after}"
    );
    assert!(
        after["shadow"]["reports"].as_u64().unwrap()
            >= before["shadow"]["reports"].as_u64().unwrap(),
        "{before} -> {after}"
    );

    // 2. Killed right after the promotion: production moved, the widening may be pending.
    if hub
        .wait_for(&["rollout: promoted in canary"], Duration::from_secs(240))
        .is_none()
    {
        panic!(
            "v2 was not promoted in canary; vehicle log:\n{}\nhub log:\n{}",
            log_of("car-a", "restart"),
            hub.text()
        );
    }
    eprintln!("kill -9 of the hub right after the promotion");
    hub.kill9();
    let mut hub = f.start_hub();
    wait_alias(
        &mut hub,
        &ep,
        ("canary", "production", n2),
        Duration::from_secs(20),
    );
    wait_alias(
        &mut hub,
        &ep,
        ("default", "candidate", n2),
        Duration::from_secs(20),
    );
    let canary = stage_of(&fleet(&ep, &["status"]), "canary").unwrap();
    assert!(canary["candidate"].is_null(), "{canary}");
    assert!(
        wait_production(&ep, "car-a", &v2, Duration::from_secs(60)),
        "car-a never switched to {v2}; log:\n{}",
        log_of("car-a", "restart")
    );
    let _ = edge.kill();
    let _ = edge.wait();
    hub.stop();

    // Each move exactly once, in order, by whom it should be.
    let audit = f.audit();
    let moves: Vec<(String, String, u64, String)> = audit
        .iter()
        .filter(|e| e["action"] == "alias_moved")
        .map(|e| {
            (
                e["group"].as_str().unwrap_or("").to_string(),
                e["alias"].as_str().unwrap_or("").to_string(),
                e["to"].as_u64().unwrap_or(0),
                e["actor"].as_str().unwrap_or("").to_string(),
            )
        })
        .collect();
    let of = |g: &str, a: &str, to: u64| -> Vec<String> {
        moves
            .iter()
            .filter(|m| m.0 == g && m.1 == a && m.2 == to)
            .map(|m| m.3.clone())
            .collect()
    };
    assert_eq!(of("canary", "candidate", n2), ["tester"], "{audit:?}");
    assert_eq!(of("canary", "production", n2), ["rollout"], "{audit:?}");
    assert_eq!(of("default", "candidate", n2), ["rollout"], "{audit:?}");
    // The promotion was judged on at least the configured distance, counting what was
    // measured before the first kill.
    let promoted = audit
        .iter()
        .find(|e| {
            e["action"] == "alias_moved"
                && e["group"] == "canary"
                && e["to"] == n2
                && e["alias"] == "production"
        })
        .unwrap();
    assert!(
        promoted["reason"]
            .as_str()
            .unwrap()
            .starts_with("promoted in canary"),
        "{promoted}"
    );
    // The vehicle was assigned the candidate once: the restarted hub re-published the same
    // assignment (same audit entry), which the agent recognised.
    let log = log_of("car-a", "restart");
    assert_eq!(
        log.matches("rollout: candidate installed").count(),
        1,
        "the candidate was installed more than once:\n{log}"
    );
    f.registry(&["verify"]);
}
