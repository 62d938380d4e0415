#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Crash safety of the real `rr-registry` binary: registrations, gate reports and alias moves
//! are killed with SIGKILL after a random delay, then the registry is verified and listed.
//! Every command that exited 0 must be visible; a killed one must have left either no trace
//! or a complete result; nothing half-written may be visible.

use std::collections::{BTreeMap, BTreeSet};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use sha2::{Digest, Sha256};

const BIN: &str = env!("CARGO_BIN_EXE_rr-registry");
const ITERATIONS: usize = 40;
const WEIGHTS_BYTES: usize = 3 << 20;
const SNAPSHOT: &str = "snap-crash";
const ALLOWED_STATES: [&str; 5] = ["training", "failed", "registered", "validated", "rejected"];
const ALIASES: [(&str, &str); 3] = [
    ("canary", "production"),
    ("canary", "candidate"),
    ("fleet", "production"),
];

/// SplitMix64: the test's only randomness, seeded so a failure can be replayed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes an artifact directory with `WEIGHTS_BYTES` random bytes of weights; returns the
/// directory and the weights' sha256.
fn write_artifact(root: &Path, name: &str, rng: &mut Rng) -> (PathBuf, String) {
    let dir = root.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    let mut weights = Vec::with_capacity(WEIGHTS_BYTES);
    while weights.len() < WEIGHTS_BYTES {
        weights.extend_from_slice(&rng.next().to_le_bytes());
    }
    let sha = hex(&Sha256::digest(&weights));
    std::fs::write(dir.join("weights.safetensors"), &weights).unwrap();
    let manifest = serde_json::json!({
        "format": "rr-model/1",
        "weights_sha256": sha,
        "weights_bytes": WEIGHTS_BYTES,
        "code_version": "crash-test",
        "training": {"dataset_snapshot": SNAPSHOT, "validation": {"artifact": name}},
    });
    std::fs::write(dir.join("manifest.json"), manifest.to_string()).unwrap();
    (dir, sha)
}

fn registry(dir: &Path) -> Command {
    let mut cmd = Command::new(BIN);
    cmd.arg("--dir").arg(dir);
    cmd
}

/// Runs a command to completion (it must succeed); returns its wall time in milliseconds.
fn timed_ok(dir: &Path, args: &[String]) -> u64 {
    let started = Instant::now();
    run_ok(dir, &args.iter().map(String::as_str).collect::<Vec<_>>());
    started.elapsed().as_millis() as u64
}

/// Runs a command to completion; it must succeed.
fn run_ok(dir: &Path, args: &[&str]) -> String {
    let out = registry(dir).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "rr-registry {args:?} failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn run_json(dir: &Path, args: &[&str]) -> serde_json::Value {
    serde_json::from_str(&run_ok(dir, args)).unwrap()
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Outcome {
    /// Exited 0 before the kill arrived.
    Completed,
    /// Killed by SIGKILL.
    Killed,
}

/// Starts a command, sends SIGKILL after `delay`, and says whether it had completed.
fn run_killed(dir: &Path, args: &[&str], delay: Duration) -> Outcome {
    let mut child = registry(dir)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(delay);
    // Fails only when the child was already reaped, which wait_with_output below has not done.
    let _ = child.kill();
    let out: Output = child.wait_with_output().unwrap();
    if out.status.success() {
        Outcome::Completed
    } else if out.status.signal() == Some(9) {
        Outcome::Killed
    } else {
        panic!(
            "rr-registry {args:?} failed by itself ({:?}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// What the test knows must be in the registry.
#[derive(Default)]
struct Model {
    /// Every version begun, with the weights sha256 of the artifact meant for it.
    intended: BTreeMap<u64, (PathBuf, String)>,
    /// Versions whose registration completed (or a killed one found complete).
    registered: BTreeSet<u64>,
    /// Registrations completed (exit 0).
    completed_registrations: usize,
    /// Registrations killed that turned out complete.
    killed_landed: usize,
    /// Registrations killed that left no trace.
    killed_vanished: usize,
    /// Versions the gate decided: `true` validated.
    gated: BTreeMap<u64, bool>,
    /// Alias targets.
    aliases: BTreeMap<String, u64>,
    /// Alias moves recorded (completed, or killed and found done).
    alias_moves: usize,
    /// Killed registrations that left no record but orphan blobs (killed between storing the
    /// blobs and the record, or an earlier try's).
    killed_with_orphans: usize,
    /// Killed commands of each kind: (register, gate, alias).
    kills: [usize; 3],
    /// Completed commands of each kind.
    completions: [usize; 3],
}

struct Listed {
    state: String,
    weights_sha256: Option<String>,
}

fn list(dir: &Path) -> BTreeMap<u64, Listed> {
    let rows = run_json(dir, &["list", "--json"]);
    rows.as_array()
        .unwrap()
        .iter()
        .map(|row| {
            (
                row["id"].as_u64().unwrap(),
                Listed {
                    state: row["status"]["state"].as_str().unwrap().to_string(),
                    weights_sha256: row["weights_sha256"].as_str().map(str::to_string),
                },
            )
        })
        .collect()
}

fn blob_path(dir: &Path, sha: &str) -> PathBuf {
    dir.join("blobs/sha256").join(&sha[..2]).join(sha)
}

/// Verifies the registry and checks it against the model; returns the number of orphan blobs
/// `verify` reported (bytes a killed registration stored before its record).
fn check(dir: &Path, model: &Model, iteration: usize) -> usize {
    let verify = registry(dir).arg("verify").output().unwrap();
    assert!(
        verify.status.success(),
        "iteration {iteration}: verify failed:\n{}{}",
        String::from_utf8_lossy(&verify.stdout),
        String::from_utf8_lossy(&verify.stderr)
    );
    let orphans = String::from_utf8_lossy(&verify.stdout)
        .lines()
        .filter(|l| l.starts_with("info ") && l.contains("orphan blob"))
        .count();
    // Opening the registry (verify did) removed whatever a killed copy left in tmp/.
    assert_eq!(std::fs::read_dir(dir.join("tmp")).unwrap().count(), 0);

    let listed = list(dir);
    assert_eq!(
        listed.keys().copied().collect::<Vec<_>>(),
        model.intended.keys().copied().collect::<Vec<_>>(),
        "iteration {iteration}: versions"
    );
    let mut with_artifact = 0;
    for (id, row) in &listed {
        assert!(
            ALLOWED_STATES.contains(&row.state.as_str()),
            "v{id}: {}",
            row.state
        );
        let has_artifact = ["registered", "validated", "rejected"].contains(&row.state.as_str());
        assert_eq!(
            has_artifact,
            model.registered.contains(id),
            "iteration {iteration}: v{id} is {} but the model says registered = {}",
            row.state,
            model.registered.contains(id)
        );
        if has_artifact {
            with_artifact += 1;
            // Its weights are the artifact meant for it, stored whole.
            let sha = row.weights_sha256.as_deref().unwrap();
            assert_eq!(sha, model.intended[id].1, "v{id} weights");
            let blob = blob_path(dir, sha);
            let bytes = std::fs::read(&blob).unwrap();
            assert_eq!(bytes.len(), WEIGHTS_BYTES, "{}", blob.display());
            assert_eq!(hex(&Sha256::digest(&bytes)), sha);
        } else {
            assert_eq!(
                row.weights_sha256, None,
                "v{id} has weights but is {}",
                row.state
            );
        }
        let expected_state = match model.gated.get(id) {
            Some(true) => Some("validated"),
            Some(false) => Some("rejected"),
            None if model.registered.contains(id) => Some("registered"),
            None => Some("training"),
        };
        assert_eq!(Some(row.state.as_str()), expected_state, "v{id}");
    }
    assert_eq!(
        with_artifact,
        model.completed_registrations + model.killed_landed,
        "iteration {iteration}: versions with an artifact"
    );
    assert!(model.killed_landed <= model.kills[0]);

    let aliases = run_json(dir, &["alias", "list", "--json"]);
    let listed_aliases: BTreeMap<String, u64> = aliases
        .as_array()
        .unwrap()
        .iter()
        .map(|a| {
            (
                format!(
                    "{}/{}",
                    a["group"].as_str().unwrap(),
                    a["alias"].as_str().unwrap()
                ),
                a["version"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        listed_aliases, model.aliases,
        "iteration {iteration}: aliases"
    );
    for target in listed_aliases.values() {
        assert_eq!(listed[target].state, "validated");
    }

    let audit = run_json(dir, &["audit", "--json"]);
    let audit = audit.as_array().unwrap();
    let seqs: Vec<u64> = audit.iter().map(|e| e["seq"].as_u64().unwrap()).collect();
    assert_eq!(seqs, (1..=audit.len() as u64).collect::<Vec<_>>());
    let count = |action: &str| audit.iter().filter(|e| e["action"] == action).count();
    assert_eq!(count("version_begun"), model.intended.len());
    assert_eq!(count("version_registered"), with_artifact);
    assert_eq!(
        count("gate_validated") + count("gate_rejected"),
        model.gated.len()
    );
    assert_eq!(count("alias_moved"), model.alias_moves);
    orphans
}

/// The registry under test, what the test knows of it, and the seeded schedule.
struct Harness {
    dir: PathBuf,
    artifacts: PathBuf,
    gate_report: PathBuf,
    rng: Rng,
    model: Model,
    /// A version whose killed registration left no trace: registered again, same artifact.
    retry: Option<u64>,
}

impl Harness {
    /// The version to register next: the one a kill left in training, or a new one.
    fn next_to_register(&mut self) -> u64 {
        if let Some(id) = self.retry.take() {
            return id;
        }
        let out = run_ok(
            &self.dir,
            &[
                "begin",
                "--snapshot",
                SNAPSHOT,
                "--code-version",
                "crash-test",
            ],
        );
        let id: u64 = out.trim().trim_start_matches('v').parse().unwrap();
        let artifact = write_artifact(&self.artifacts, &format!("a{id}"), &mut self.rng);
        self.model.intended.insert(id, artifact);
        id
    }

    fn register_args(&self, id: u64) -> Vec<String> {
        let artifact = self.model.intended[&id].0.to_str().unwrap().to_string();
        vec![
            "register".into(),
            format!("v{id}"),
            "--artifact".into(),
            artifact,
        ]
    }

    /// Registers a version to completion (set-up for the gate and alias steps).
    fn register_ok(&mut self) -> u64 {
        let id = self.next_to_register();
        let args = self.register_args(id);
        run_ok(
            &self.dir,
            &args.iter().map(String::as_str).collect::<Vec<_>>(),
        );
        self.model.completed_registrations += 1;
        self.model.registered.insert(id);
        id
    }

    fn pending_gate(&self) -> Vec<u64> {
        let m = &self.model;
        m.registered
            .iter()
            .copied()
            .filter(|id| !m.gated.contains_key(id))
            .collect()
    }

    fn validated(&self) -> Vec<u64> {
        let m = &self.model;
        m.gated
            .iter()
            .filter(|(_, v)| **v)
            .map(|(id, _)| *id)
            .collect()
    }

    fn pick(&mut self, from: &[u64]) -> u64 {
        from[self.rng.below(from.len() as u64) as usize]
    }

    fn gate_args(&self, id: u64, validated: bool) -> Vec<String> {
        let verdict = if validated {
            "--validated"
        } else {
            "--rejected"
        };
        [
            "gate",
            &format!("v{id}"),
            "--report",
            self.gate_report.to_str().unwrap(),
            verdict,
            "--reason",
            "crash test",
        ]
        .map(String::from)
        .to_vec()
    }

    /// Kills a registration; returns true when it left no trace (the version is still
    /// training).
    fn killed_register(&mut self, delay: Duration) -> bool {
        let id = self.next_to_register();
        let args = self.register_args(id);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        match run_killed(&self.dir, &args, delay) {
            Outcome::Completed => {
                self.model.completions[0] += 1;
                self.model.completed_registrations += 1;
                self.model.registered.insert(id);
                false
            }
            Outcome::Killed => {
                self.model.kills[0] += 1;
                match list(&self.dir)[&id].state.as_str() {
                    "registered" => {
                        self.model.killed_landed += 1;
                        self.model.registered.insert(id);
                        false
                    }
                    "training" => {
                        self.model.killed_vanished += 1;
                        self.retry = Some(id);
                        true
                    }
                    other => panic!("v{id} is {other} after a killed registration"),
                }
            }
        }
    }

    /// Kills a gate report on a registered version (registering one first if none waits).
    fn killed_gate(&mut self, delay: Duration) {
        let mut pending = self.pending_gate();
        if pending.is_empty() {
            pending.push(self.register_ok());
        }
        let id = self.pick(&pending);
        let validated = self.rng.below(3) != 0;
        let args = self.gate_args(id, validated);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        match run_killed(&self.dir, &args, delay) {
            Outcome::Completed => {
                self.model.completions[1] += 1;
                self.model.gated.insert(id, validated);
            }
            Outcome::Killed => {
                self.model.kills[1] += 1;
                // The status and the signed report are one transaction: either both or none.
                let state = list(&self.dir)[&id].state.clone();
                if state != "registered" {
                    self.model.gated.insert(id, validated);
                }
            }
        }
    }

    /// Kills an alias move onto a validated version (validating one first if there is none).
    fn killed_alias(&mut self, delay: Duration, iteration: usize) {
        let mut validated = self.validated();
        if validated.is_empty() {
            let mut pending = self.pending_gate();
            if pending.is_empty() {
                pending.push(self.register_ok());
            }
            let id = pending[0];
            let args = self.gate_args(id, true);
            run_ok(
                &self.dir,
                &args.iter().map(String::as_str).collect::<Vec<_>>(),
            );
            self.model.gated.insert(id, true);
            validated.push(id);
        }
        let target = self.pick(&validated);
        let (group, alias) = ALIASES[self.rng.below(ALIASES.len() as u64) as usize];
        let key = format!("{group}/{alias}");
        let version = format!("v{target}");
        let reason = format!("crash test iteration {iteration}");
        let args = [
            "alias", "set", group, alias, &version, "--actor", "tester", "--reason", &reason,
        ];
        let before = self.model.aliases.get(&key).copied();
        match run_killed(&self.dir, &args, delay) {
            Outcome::Completed => {
                self.model.completions[2] += 1;
                self.model.aliases.insert(key, target);
                self.model.alias_moves += 1;
            }
            Outcome::Killed => {
                self.model.kills[2] += 1;
                // Either the move happened, with its audit entry, or nothing did.
                let moves = run_json(&self.dir, &["audit", "--json"])
                    .as_array()
                    .unwrap()
                    .iter()
                    .filter(|e| e["action"] == "alias_moved")
                    .count();
                let now = run_json(&self.dir, &["alias", "list", "--json"])
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|a| a["group"] == group && a["alias"] == alias)
                    .map(|a| a["version"].as_u64().unwrap());
                if moves == self.model.alias_moves + 1 {
                    assert_eq!(now, Some(target), "the move was audited but not applied");
                    self.model.aliases.insert(key, target);
                    self.model.alias_moves += 1;
                } else {
                    assert_eq!(
                        moves, self.model.alias_moves,
                        "alias moves in the audit log"
                    );
                    assert_eq!(now, before, "the move was applied but not audited");
                }
            }
        }
    }
}

#[test]
fn killed_commands_leave_a_complete_registry() {
    let started = Instant::now();
    let tmp = tempfile::tempdir().unwrap();
    let mut h = Harness {
        dir: tmp.path().join("registry"),
        artifacts: tmp.path().join("artifacts"),
        gate_report: tmp.path().join("gate.json"),
        rng: Rng(0x5eed_0008),
        model: Model::default(),
        retry: None,
    };
    std::fs::write(&h.gate_report, r#"{"traversability_mse_ratio": 0.8}"#).unwrap();
    // Registrations (the slowest of three), a gate report and an alias move run to completion
    // and timed: each kind's
    // kill delays cover its whole run (registrations 0-50 ms, stretched on a slower machine;
    // the shorter gate and alias commands 0 to 1.2 times their time), so kills land anywhere
    // from process start to after the commit.
    let mut register_ms = 0;
    for _ in 0..3 {
        let id = h.next_to_register();
        let args = h.register_args(id);
        register_ms = register_ms.max(timed_ok(&h.dir, &args));
        h.model.completed_registrations += 1;
        h.model.registered.insert(id);
    }
    let id = 1;
    let gate_ms = timed_ok(&h.dir, &h.gate_args(id, true));
    h.model.gated.insert(id, true);
    let alias_args = [
        "alias",
        "set",
        "canary",
        "production",
        "v1",
        "--actor",
        "tester",
    ];
    let mut alias_args: Vec<String> = alias_args.map(String::from).to_vec();
    alias_args.extend(["--reason".into(), "calibration".into()]);
    let alias_ms = timed_ok(&h.dir, &alias_args);
    h.model.aliases.insert("canary/production".into(), 1);
    h.model.alias_moves += 1;
    let max_delay_ms = [
        (register_ms * 6 / 5).clamp(50, 200),
        (gate_ms * 6 / 5).clamp(5, 50),
        (alias_ms * 6 / 5).clamp(5, 50),
    ];
    check(&h.dir, &h.model, 0);

    for iteration in 0..ITERATIONS {
        let roll = h.rng.below(100);
        let kind = match roll {
            0..20 => 2,
            20..40 => 1,
            _ => 0,
        };
        let delay = Duration::from_millis(h.rng.below(max_delay_ms[kind] + 1));
        let mut vanished = false;
        match kind {
            2 => h.killed_alias(delay, iteration),
            1 => h.killed_gate(delay),
            _ => vanished = h.killed_register(delay),
        }
        let orphans = check(&h.dir, &h.model, iteration);
        if vanished && orphans > 0 {
            h.model.killed_with_orphans += 1;
        }
    }
    // A registration killed without a trace completes when run again.
    if h.retry.is_some() {
        h.register_ok();
        check(&h.dir, &h.model, ITERATIONS);
    }
    let m = &h.model;
    eprintln!(
        "{ITERATIONS} iterations in {:.1} s (register, gate, alias take {register_ms}, {gate_ms}, \
         {alias_ms} ms; kills after 0-{max_delay_ms:?} ms): register completed {} killed {} (landed {}, vanished {}; orphan \
         blobs seen after {}); gate completed {} killed {}; alias completed {} killed {}; {} \
         versions registered",
        started.elapsed().as_secs_f64(),
        m.completions[0],
        m.kills[0],
        m.killed_landed,
        m.killed_vanished,
        m.killed_with_orphans,
        m.completions[1],
        m.kills[1],
        m.completions[2],
        m.kills[2],
        m.registered.len(),
    );
    // The seeded schedule killed registrations as well as letting them finish.
    assert!(m.kills[0] > 0, "no registration was killed");
}
