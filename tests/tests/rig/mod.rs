//! The hub-and-two-vehicles rig of the flywheel tests: simulated drives, `rr-edge` agents
//! replaying them, a `rr-hub serve` with a `hub.toml`, and readers of what they leave on disk.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use prost::Message;
use rr_proto::roadrunner::v1::SegmentManifest;
use rr_tests::{edge_replay, free_port, record_drive, workspace_binary};
use serde_json::Value;

/// World seed of the training vehicle's drive.
pub const TRAIN_SEED: u64 = 31;
/// World seed of the held-out (test) vehicle's drive.
pub const TEST_SEED: u64 = 32;

/// Two recorded drives, a hub configuration, and the endpoint they meet on.
pub struct Rig {
    /// Everything lives here.
    pub dir: tempfile::TempDir,
    /// The hub's data directory.
    pub data: PathBuf,
    /// The hub's configuration.
    pub hub_toml: PathBuf,
    /// The hub's Zenoh endpoint.
    pub endpoint: String,
    /// (vehicle, drive recording, world) of the two vehicles.
    pub vehicles: Vec<(String, PathBuf, String)>,
}

/// Distance the drive's odometry covers, metres.
pub fn odometry_span_m(drive: &Path) -> f64 {
    rr_tests::odometry_span_m(drive).unwrap()
}

impl Rig {
    /// Records the two drives (`seconds` each, `cpu` preset) and writes `hub.toml`: one
    /// snapshot of both drives, the test vehicle's world held out, `steps` training steps.
    pub fn new(seconds: f64, steps: u64) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let mut vehicles = Vec::new();
        for (v, seed) in [("car-a", TRAIN_SEED), ("car-b", TEST_SEED)] {
            let drive = d.join(format!("{v}.mcap"));
            record_drive(&drive, seed, seconds, &[]).unwrap();
            vehicles.push((v.to_string(), drive, format!("oak-savanna:{seed}")));
        }
        let (a, b) = (
            odometry_span_m(&vehicles[0].1),
            odometry_span_m(&vehicles[1].1),
        );
        assert!(a > 20.0 && b > 20.0, "drives of {a:.1} m and {b:.1} m");
        // One snapshot of both drives: the threshold lies between one drive and both.
        let snapshot_km = (a.max(b) + 0.5 * a.min(b)) / 1000.0;
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let data = d.join("hub");
        let hub_toml = d.join("hub.toml");
        std::fs::write(
            &hub_toml,
            format!(
                r#"data_dir = "{data}"
[zenoh]
listen = ["{endpoint}"]
[ingest]
hub_id = "hub-flywheel"
poll_interval_ms = 200
accept = ["car-a", "car-b"]
[labels]
drive_idle_s = 10.0
snapshot_every_km = {snapshot_km}
test_worlds = ["{test_world}"]
shard_samples = 16
[training]
steps = {steps}
batch_size = 2
max_val_samples = 0
threads = 1
checkpoint_every = 2
max_attempts = 2
retry_backoff_s = 1.0
[gate]
max_samples = 24
predict_threads = 1
"#,
                data = data.display(),
                test_world = vehicles[1].2,
            ),
        )
        .unwrap();
        Self {
            dir,
            data,
            hub_toml,
            endpoint,
            vehicles,
        }
    }

    /// A path in the rig's directory.
    pub fn path(&self, p: &str) -> PathBuf {
        self.dir.path().join(p)
    }

    /// Starts both vehicles' agents: replay in real time, then keep serving the spool.
    pub fn start_edges(&self, linger_s: u64) -> Vec<Child> {
        self.vehicles
            .iter()
            .map(|(v, drive, world)| {
                let cfg = self.path(&format!("{v}.toml"));
                std::fs::write(
                    &cfg,
                    format!(
                        "[vehicle]\nid = \"{v}\"\n[zenoh]\nconnect = [\"{}\"]\n\
                         [spool]\ndir = \"{}\"\nsegment_seconds = 6.0\nflush_seconds = 0.5\n\
                         tags = [\"ecoregion=oak_savanna\", \"world={world}\"]\n\
                         [model]\nslot_dir = \"{}\"\n",
                        self.endpoint,
                        self.spool(v).display(),
                        self.path(&format!("models-{v}")).display()
                    ),
                )
                .unwrap();
                edge_replay(
                    &workspace_binary("rr-edge"),
                    &cfg,
                    drive,
                    ("realtime", &format!("drive-{v}"), &linger_s.to_string()),
                )
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap()
            })
            .collect()
    }

    /// A vehicle's spool directory.
    pub fn spool(&self, vehicle: &str) -> PathBuf {
        self.path(&format!("spool-{vehicle}"))
    }

    /// A vehicle's finalised segments: (manifest, acknowledged by the hub).
    pub fn spool_segments(&self, vehicle: &str) -> Vec<(SegmentManifest, bool)> {
        let spool = self.spool(vehicle);
        let mut out = Vec::new();
        let Ok(entries) = std::fs::read_dir(spool.join("segments")) else {
            return out;
        };
        for e in entries {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            if let Some(id) = name.strip_suffix(".manifest.pb") {
                let Ok(bytes) = std::fs::read(&p) else {
                    continue;
                };
                let m = SegmentManifest::decode(bytes.as_slice()).unwrap();
                out.push((m, spool.join("acked").join(id).exists()));
            }
        }
        out
    }

    /// Starts `rr-hub serve` on the rig's configuration.
    pub fn start_hub(&self) -> Hub {
        start_hub(&self.hub_toml, &[])
    }
}

/// Starts `rr-hub serve --config <hub_toml> <extra>`, its log read as it goes.
pub fn start_hub(hub_toml: &Path, extra: &[&str]) -> Hub {
    let mut child = Command::new(workspace_binary("rr-hub"))
        .args(["serve", "--config"])
        .arg(hub_toml)
        .args(extra)
        .env("RUST_LOG", "info,zenoh=warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (tx, rx) = mpsc::channel();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    Hub {
        child,
        rx,
        log: Vec::new(),
    }
}

/// A running `rr-hub serve` and its log.
pub struct Hub {
    /// The process.
    pub child: Child,
    rx: mpsc::Receiver<String>,
    /// Every line it wrote so far.
    pub log: Vec<String>,
}

/// A hub left running by a failed assertion would keep its data directory's disk space (its
/// files are deleted with the test's directory but held open) and its port: a `Hub` is always
/// killed when dropped.
impl Drop for Hub {
    fn drop(&mut self) {
        rr_tests::kill_if_running(&mut self.child);
    }
}

impl Hub {
    /// Waits for a log line containing any of `patterns`; returns it, or None at `timeout`.
    pub fn wait_for(&mut self, patterns: &[&str], timeout: Duration) -> Option<String> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return None;
            }
            match self.rx.recv_timeout(left) {
                Ok(line) => {
                    self.log.push(line.clone());
                    if patterns.iter().any(|p| line.contains(p)) {
                        return Some(line);
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) => return None,
                Err(mpsc::RecvTimeoutError::Disconnected) => return None,
            }
        }
    }

    /// `kill -9`.
    pub fn kill9(mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    /// SIGINT, and the exit status must be success.
    pub fn stop(mut self) {
        rr_tests::signal(&self.child, "-INT");
        let status = self.child.wait().unwrap();
        // The rest of its output, up to the pipe's close, for the message below.
        let _ = self.wait_for(&[], Duration::from_secs(5));
        assert!(
            status.success(),
            "rr-hub exited with {status}; its log:\n{}",
            self.text()
        );
    }

    /// The log so far, for failure messages.
    pub fn text(&self) -> String {
        self.log.join("\n")
    }
}

/// Waits for the hub's gate verdict on its first version and stops the agents; the verdict must
/// not be a failed training. Kills the hub and panics with its log when no verdict comes within
/// `timeout`.
pub fn wait_for_verdict(hub: &mut Hub, edges: &mut [Child], timeout: Duration) -> String {
    let verdict = hub.wait_for(&["VALIDATED", "REJECTED", "FAILED"], timeout);
    for e in edges.iter_mut() {
        let _ = e.kill();
        let _ = e.wait();
    }
    let Some(verdict) = verdict else {
        let log = hub.text();
        let _ = hub.child.kill();
        panic!("no gate verdict within {timeout:?}; hub log:\n{log}");
    };
    assert!(
        !verdict.contains("FAILED"),
        "training failed: {verdict}\n{}",
        hub.text()
    );
    verdict
}

/// [`wait_for_verdict`], then the hub is stopped with SIGINT.
pub fn finish_with_verdict(mut hub: Hub, mut edges: Vec<Child>, timeout: Duration) -> String {
    let verdict = wait_for_verdict(&mut hub, &mut edges, timeout);
    hub.stop();
    verdict
}

/// Runs a workspace binary; it must exit 0. Returns its stdout.
pub fn run_ok(bin: &str, args: &[&str]) -> Vec<u8> {
    let out = Command::new(workspace_binary(bin))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{bin} {args:?}: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

/// Runs a workspace binary and parses its stdout as JSON; it must succeed.
pub fn run_json(bin: &str, args: &[&str]) -> Value {
    serde_json::from_slice(&run_ok(bin, args)).unwrap()
}

// ---------------------------------------------------------------------------------------------
// The rollout: operators, vehicles that follow the hub's assignments, artifacts.

/// `rr-fleet <args> --connect <endpoint> --json`, parsed; it must succeed.
pub fn fleet(endpoint: &str, args: &[&str]) -> Value {
    let mut all = args.to_vec();
    all.extend(["--connect", endpoint, "--json"]);
    let out = run_ok("rr-fleet", &all);
    serde_json::from_slice(&out).unwrap_or_else(|e| {
        panic!(
            "rr-fleet {args:?} printed no JSON ({e}): {}",
            String::from_utf8_lossy(&out)
        )
    })
}

/// The stage of `group` in `rr-fleet status --json`.
pub fn stage_of(status: &Value, group: &str) -> Option<Value> {
    status["stages"]
        .as_array()?
        .iter()
        .find(|s| s["group"] == group)
        .cloned()
}

/// Where `group`/`alias` points, from the rollout stages `rr-fleet status` shows, or None.
pub fn alias_of(endpoint: &str, group: &str, alias: &str) -> Option<u64> {
    stage_of(&fleet(endpoint, &["status"]), group).and_then(|s| s[alias].as_u64())
}

/// Polls until `group`/`alias` is `version`; panics with the status and the hub's log at
/// `timeout`.
pub fn wait_alias(
    hub: &mut Hub,
    endpoint: &str,
    (group, alias, version): (&str, &str, u64),
    timeout: Duration,
) {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if alias_of(endpoint, group, alias) == Some(version) {
            return;
        }
        // Drains the hub's log as it goes, so the failure message has it.
        let _ = hub.wait_for(&["\u{0}"], Duration::from_millis(500));
    }
    let status = Command::new(workspace_binary("rr-fleet"))
        .args(["status", "--json", "--connect", endpoint])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).to_string())
        .unwrap_or_default();
    panic!(
        "{group}/{alias} did not become v{version} within {timeout:?}; status: {status}\nhub log:\n{}",
        hub.text()
    );
}

/// What a vehicle reports in `rr-fleet status`, if it has reported.
pub fn vehicle_of(endpoint: &str, vehicle: &str) -> Option<Value> {
    fleet(endpoint, &["status"])["vehicles"]
        .as_array()?
        .iter()
        .find(|v| v["vehicle"] == vehicle)
        .cloned()
}

/// The production model a vehicle reports in `rr-fleet status`.
pub fn production_of(endpoint: &str, vehicle: &str) -> Option<String> {
    vehicle_of(endpoint, vehicle).and_then(|v| v["production_model"].as_str().map(String::from))
}

/// Polls until `vehicle` reports `version` in production; false at `timeout`.
pub fn wait_production(endpoint: &str, vehicle: &str, version: &str, timeout: Duration) -> bool {
    let deadline = Instant::now() + timeout;
    loop {
        if production_of(endpoint, vehicle).as_deref() == Some(version) {
            return true;
        }
        if Instant::now() > deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

/// The log of a vehicle started by [`start_follower`] (outside the test's directory, so that it
/// outlives a failed test).
pub fn follower_log(vehicle: &str, run: &str) -> PathBuf {
    std::env::temp_dir().join(format!("rr-rollout-test-{vehicle}-{run}.log"))
}

/// An `rr-edge run` that follows the hub's assignments for `group`, trusting `trusted_key`:
/// replays `drive` at half speed, then lingers `linger_s`; nothing spooled (so the hub cuts no
/// snapshot while the rollout is checked); shadow reports every 3 m or 3 s. Shadow may hold a
/// frame back 300 ms (`[shadow] max_delay_ms`; 0 on a vehicle): on two cores shared by agents,
/// X-Racer and the hub, production leaves less than one candidate inference of slack even at
/// half speed, and the rollout needs shadow evidence. Its model slots are
/// `<dir>/models-<vehicle>` whatever the run, its log [`follower_log`].
pub fn start_follower(
    (dir, endpoint): (&Path, &str),
    (vehicle, group): (&str, &str),
    drive: &Path,
    trusted_key: &str,
    (run, linger_s): (&str, u64),
) -> Child {
    let cfg = dir.join(format!("{vehicle}-{run}.toml"));
    std::fs::write(
        &cfg,
        format!(
            "[vehicle]\nid = \"{vehicle}\"\ngroup = \"{group}\"\n[zenoh]\nconnect = [\"{endpoint}\"]\n\
             [sensors]\nspool_exclude_prefixes = [\"/\"]\n\
             [spool]\ndir = \"{}\"\n\
             [model]\nslot_dir = \"{}\"\ntrusted_key = \"{trusted_key}\"\n\
             [shadow]\nreport_every_m = 3.0\nreport_every_s = 3.0\nmax_load = 1.0\nmax_delay_ms = 300.0\n",
            dir.join(format!("spool-{vehicle}-{run}")).display(),
            dir.join(format!("models-{vehicle}")).display()
        ),
    )
    .unwrap();
    edge_replay(
        &workspace_binary("rr-edge"),
        &cfg,
        drive,
        (
            "0.5",
            &format!("drive-{vehicle}-{run}"),
            &linger_s.to_string(),
        ),
    )
    .stdout(Stdio::null())
    .stderr(Stdio::from(
        std::fs::File::create(follower_log(vehicle, run)).unwrap(),
    ))
    .spawn()
    .unwrap()
}

/// Waits for every child to exit, killing those still running at `timeout`.
pub fn wait_exit(children: &mut [Child], timeout: Duration) {
    let deadline = Instant::now() + timeout;
    for c in children.iter_mut() {
        loop {
            if c.try_wait().unwrap().is_some() {
                break;
            }
            if Instant::now() > deadline {
                let _ = c.kill();
                let _ = c.wait();
                break;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

/// `--dir <reg> --key <key> <rest>` of `rr-registry`.
pub fn registry_args<'a>(reg: &'a str, key: &'a str, rest: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec!["--dir", reg, "--key", key];
    v.extend_from_slice(rest);
    v
}

/// See [`rr_tests::set_traversability_bias`]; panics with its error.
pub fn set_traversability_bias(artifact: &Path, value: f32) {
    rr_tests::set_traversability_bias(artifact, value).unwrap();
}

/// See [`rr_tests::set_traversability_constant`]; panics with its error.
pub fn set_traversability_constant(artifact: &Path, logit: f32) {
    rr_tests::set_traversability_constant(artifact, logit).unwrap();
}
