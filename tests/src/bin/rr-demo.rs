//! `make demo`: the whole flywheel on localhost, every component its own process.
//!
//! Three simulated vehicles (`rr-sim` drives replayed by `rr-edge` agents) drive, spool and
//! upload to `rr-hub serve`, which is also the Zenoh router. The hub ingests, labels, cuts a
//! dataset snapshot, trains a model with `rr-train`, gates and registers it signed, and rolls
//! it out: the canary vehicle runs it in shadow mode against X-Racer and reports, the hub
//! promotes it in the canary group on that evidence, widens to the default group, whose two
//! vehicles shadow it until it is promoted there too, and every vehicle ends up publishing the
//! new version's maps. Progress is printed as it goes, a summary table at the end (also written
//! to `<out>/summary.md`).
//!
//! Run it through `make demo` (which builds the release binaries it starts, beside this one).

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Parser;
use serde_json::Value;

/// The whole RoadRunner Fleet flywheel on localhost.
#[derive(Parser)]
#[command(name = "rr-demo", version)]
struct Cli {
    /// Output directory (emptied first): drives, hub data, vehicle spools and models, logs,
    /// `summary.md`.
    #[arg(long, default_value = "out/flywheel")]
    out: PathBuf,
    /// Seconds of each vehicle's first (uploaded) drive.
    #[arg(long, default_value_t = 24.0)]
    drive_s: f64,
    /// Seconds of each vehicle's second drive, on which the new model is shadowed and promoted.
    #[arg(long, default_value_t = 36.0)]
    shadow_drive_s: f64,
    /// Training steps of the hub's `rr-train` job.
    #[arg(long, default_value_t = 40)]
    train_steps: u64,
    /// Give up when the whole run takes longer than this, s.
    #[arg(long, default_value_t = 900)]
    timeout_s: u64,
}

/// (vehicle, rollout group, world seed of the first drive, of the second).
const VEHICLES: [(&str, &str, u64, u64); 3] = [
    ("car-1", "canary", 201, 301),
    ("car-2", "default", 202, 302),
    ("car-3", "default", 203, 303),
];
/// The world whose drive is the dataset's test split (the gate scores the model on it).
const TEST_VEHICLE: usize = 2;

fn main() {
    if let Err(e) = run(&Cli::parse()) {
        eprintln!("rr-demo: {e:#}");
        std::process::exit(1);
    }
}

/// A process the demo started; killed if the demo stops early.
struct Proc {
    name: String,
    child: Child,
}

impl Drop for Proc {
    fn drop(&mut self) {
        rr_tests::kill_if_running(&mut self.child);
    }
}

impl Proc {
    /// SIGINT, then wait (a hub flushes and exits 0).
    fn interrupt(mut self) -> Result<()> {
        let pid = self.child.id().to_string();
        let _ = Command::new("kill").args(["-INT", &pid]).status();
        let deadline = Instant::now() + Duration::from_secs(60);
        while Instant::now() < deadline {
            if let Some(status) = self.child.try_wait()? {
                if !status.success() {
                    bail!("{} exited with {status}", self.name);
                }
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        bail!("{} did not stop within 60 s of SIGINT", self.name)
    }
}

struct Demo {
    out: PathBuf,
    bin: PathBuf,
    endpoint: String,
    started: Instant,
    deadline: Instant,
}

impl Demo {
    fn say(&self, what: &str) {
        println!("[{:>6.1} s] {what}", self.started.elapsed().as_secs_f64());
    }

    fn binary(&self, name: &str) -> PathBuf {
        self.bin.join(name)
    }

    /// Runs a workspace binary to completion; returns stdout.
    fn run(&self, name: &str, args: &[&str]) -> Result<Vec<u8>> {
        let out = Command::new(self.binary(name))
            .args(args)
            .output()
            .with_context(|| format!("starting {name}"))?;
        if !out.status.success() {
            bail!(
                "{name} {}: {}{}",
                args.join(" "),
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        Ok(out.stdout)
    }

    fn fleet(&self, args: &[&str]) -> Result<Value> {
        let mut all = args.to_vec();
        all.extend(["--connect", &self.endpoint, "--json", "--timeout-s", "10"]);
        let out = self.run("rr-fleet", &all)?;
        serde_json::from_slice(&out).with_context(|| format!("rr-fleet {} output", args.join(" ")))
    }

    fn check_time(&self, what: &str) -> Result<()> {
        if Instant::now() > self.deadline {
            bail!(
                "the demo ran out of time while {what} (see the logs in {})",
                self.out.display()
            );
        }
        Ok(())
    }
}

fn run(cli: &Cli) -> Result<()> {
    let started = Instant::now();
    let bin = std::env::current_exe()
        .context("locating rr-demo")?
        .parent()
        .map(Path::to_path_buf)
        .context("rr-demo has no directory")?;
    for b in ["rr-hub", "rr-edge", "rr-train", "rr-registry", "rr-fleet"] {
        if !bin.join(b).is_file() {
            bail!(
                "{} is missing: build the demo with `make demo` (cargo build --release --bins)",
                bin.join(b).display()
            );
        }
    }
    if cli.out.exists() {
        std::fs::remove_dir_all(&cli.out)
            .with_context(|| format!("emptying {}", cli.out.display()))?;
    }
    std::fs::create_dir_all(cli.out.join("logs"))
        .with_context(|| format!("creating {}", cli.out.display()))?;
    let out = std::fs::canonicalize(&cli.out)?;
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .context("finding a free port")?;
    let demo = Demo {
        out: out.clone(),
        bin,
        endpoint: format!("tcp/127.0.0.1:{port}"),
        started,
        deadline: started + Duration::from_secs(cli.timeout_s),
    };

    // Drives.
    demo.say(&format!(
        "recording {} simulated drives (oak savanna, cpu sensor preset)",
        VEHICLES.len() * 2
    ));
    let mut first = Vec::new();
    let mut second = Vec::new();
    let mut first_m = BTreeMap::new();
    for (v, _, s1, s2) in VEHICLES {
        let d1 = out.join(format!("drive-{v}-1.mcap"));
        let d2 = out.join(format!("drive-{v}-2.mcap"));
        rr_tests::record_drive(&d1, s1, cli.drive_s, &[]).map_err(anyhow::Error::msg)?;
        demo.say(&format!("  {}", d1.display()));
        rr_tests::record_drive(&d2, s2, cli.shadow_drive_s, &[]).map_err(anyhow::Error::msg)?;
        demo.say(&format!("  {}", d2.display()));
        first_m.insert(
            v,
            rr_tests::odometry_span_m(&d1).map_err(anyhow::Error::msg)?,
        );
        first.push(d1);
        second.push(d2);
    }
    let total_m: f64 = first_m.values().sum();

    // The hub: signing key, Zenoh router, hub.toml.
    let key_file = out.join("hub-signing.key");
    let key = model_registry::signing::load_or_create_signing_key(&key_file)?;
    let trusted = model_registry::signing::public_key_hex(&key);
    let zenoh_json5 = out.join("zenoh-hub.json5");
    std::fs::write(
        &zenoh_json5,
        format!(
            "{{ mode: \"router\", listen: {{ endpoints: [\"{}\"] }}, \
             scouting: {{ multicast: {{ enabled: false }} }} }}\n",
            demo.endpoint
        ),
    )?;
    let data = out.join("hub");
    let test_world = format!("oak-savanna:{}", VEHICLES[TEST_VEHICLE].2);
    let hub_toml = out.join("hub.toml");
    std::fs::write(
        &hub_toml,
        format!(
            r#"# The demo's hub: deploy/hub.toml's defaults except for what a 15-minute run needs.
data_dir = "{data}"
[zenoh]
config_file = "{zenoh}"
[ingest]
hub_id = "hub-demo"
poll_interval_ms = 200
accept = ["car-1", "car-2", "car-3"]
[labels]
drive_idle_s = 8.0
# One snapshot once 90 % of the first drives is labelled (so the test world is in it).
snapshot_every_km = {snapshot_km}
test_worlds = ["{test_world}"]
shard_samples = 16
[training]
steps = {steps}
batch_size = 2
max_val_samples = 0
checkpoint_every = 20
max_attempts = 2
retry_backoff_s = 1.0
[gate]
max_samples = 24
# A {steps}-step model does not beat X-Racer (roadrunner/README.md has the trained results):
# the demo's gate lets it be up to 11x X-Racer's error; the summary shows the numbers.
xracer_margin = 10.0
[registry]
key_file = "{key}"
[rollout]
stages = ["canary", "default"]
min_distance_m = 10.0
max_mse_vs_xracer = 0.5
mse_tolerance = 0.5
f1_tolerance = 0.5
watch_distance_m = 10.0
regression_tolerance = 1.0
assignment_period_s = 1.0
"#,
            data = data.display(),
            zenoh = zenoh_json5.display(),
            snapshot_km = 0.9 * total_m / 1000.0,
            steps = cli.train_steps,
            key = key_file.display(),
        ),
    )?;
    demo.say(&format!(
        "starting rr-hub serve (Zenoh router on {}); hub key {}…",
        demo.endpoint,
        &trusted[..16]
    ));
    let (hub, hub_log) = start_hub(&demo, &hub_toml)?;

    // Phase 1: drive and upload.
    demo.say(&format!(
        "phase 1: {} vehicles drive {:.0} s each ({:.0} m in all) and upload their spools",
        VEHICLES.len(),
        cli.drive_s,
        total_m
    ));
    let mut edges = Vec::new();
    for (i, (v, group, s1, _)) in VEHICLES.iter().enumerate() {
        edges.push(start_edge(
            &demo, v, group, *s1, &first[i], None, "1", true,
        )?);
    }
    let verdict = follow_hub(
        &demo,
        &hub_log,
        &["VALIDATED", "REJECTED", "FAILED"],
        "training and gating",
    )?;
    if !verdict.contains("VALIDATED") {
        bail!("the gate did not validate the model: {verdict}");
    }
    drop(edges);

    // Phase 2: shadow, promote, widen, promote.
    demo.say("phase 2: the vehicles drive again, trusting the hub's key; v1 is rolled out canary → default");
    let mut edges = Vec::new();
    for (i, (v, group, _, s2)) in VEHICLES.iter().enumerate() {
        edges.push(start_edge(
            &demo,
            v,
            group,
            *s2,
            &second[i],
            Some(&trusted),
            "2",
            false,
        )?);
    }
    let mut last_line = String::new();
    loop {
        demo.check_time("rolling v1 out")?;
        drain_hub(&demo, &hub_log);
        let status = demo.fleet(&["status"])?;
        let line = stages_line(&status);
        if line != last_line {
            demo.say(&format!("rollout: {line}"));
            last_line = line;
        }
        let on_v1 = status["vehicles"]
            .as_array()
            .map(|vs| vs.iter().filter(|v| v["production_model"] == "v1").count())
            .unwrap_or(0);
        let promoted = status["stages"]
            .as_array()
            .map(|ss| ss.iter().all(|s| s["production"] == 1))
            .unwrap_or(false);
        if promoted && on_v1 == VEHICLES.len() {
            demo.say("every stage promoted v1 and every vehicle publishes v1's maps");
            break;
        }
        std::thread::sleep(Duration::from_secs(1));
    }
    let status = demo.fleet(&["status"])?;
    let models = demo.fleet(&["models", "list"])?;
    let show = demo.fleet(&["models", "show", "v1"])?;
    let datasets = demo.fleet(&["datasets", "list"])?;
    drop(edges);
    hub.interrupt()?;
    let catalogue: Value = serde_json::from_slice(&demo.run(
        "rr-hub",
        &["catalogue", "--json", "--data", &data.display().to_string()],
    )?)?;
    let reg = data.join("registry").display().to_string();
    let audit: Value = serde_json::from_slice(&demo.run(
        "rr-registry",
        &[
            "--dir",
            &reg,
            "--key",
            &key_file.display().to_string(),
            "audit",
            "--json",
        ],
    )?)?;
    let summary = summary(
        &status, &models, &show, &datasets, &catalogue, &audit, started,
    );
    println!("\n{summary}");
    std::fs::write(out.join("summary.md"), &summary)?;
    println!("(written to {})", out.join("summary.md").display());
    Ok(())
}

fn start_hub(demo: &Demo, hub_toml: &Path) -> Result<(Proc, mpsc::Receiver<String>)> {
    let log_path = demo.out.join("logs/rr-hub.log");
    let mut log = std::fs::File::create(&log_path)?;
    let mut child = Command::new(demo.binary("rr-hub"))
        .args(["serve", "--config"])
        .arg(hub_toml)
        .env("RUST_LOG", "info,zenoh=warn")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .context("starting rr-hub")?;
    let stderr = child.stderr.take().context("rr-hub's stderr")?;
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = writeln!(log, "{line}");
            let _ = tx.send(line);
        }
    });
    Ok((
        Proc {
            name: "rr-hub".into(),
            child,
        },
        rx,
    ))
}

#[allow(clippy::too_many_arguments)]
fn start_edge(
    demo: &Demo,
    vehicle: &str,
    group: &str,
    seed: u64,
    drive: &Path,
    trusted_key: Option<&str>,
    run: &str,
    upload: bool,
) -> Result<Proc> {
    let cfg = demo.out.join(format!("{vehicle}-{run}.toml"));
    let trusted = trusted_key
        .map(|k| format!("trusted_key = \"{k}\"\n"))
        .unwrap_or_default();
    // The second drives are not spooled: one snapshot and one training run keep the demo
    // inside 15 minutes on two cores (a real fleet uploads every drive).
    let exclude = if upload {
        ""
    } else {
        "spool_exclude_prefixes = [\"/\"]\n"
    };
    // Shadow may hold a frame back 300 ms (`[shadow] max_delay_ms`, 0 in deploy/edge.toml): on
    // two cores shared by three agents, their X-Racers and the hub, production leaves less
    // than one candidate inference of slack, and the rollout needs shadow evidence.
    std::fs::write(
        &cfg,
        format!(
            "[vehicle]\nid = \"{vehicle}\"\ngroup = \"{group}\"\n\
             [zenoh]\nconnect = [\"{}\"]\n\
             [sensors]\n{exclude}\
             [spool]\ndir = \"{}\"\nsegment_seconds = 6.0\nflush_seconds = 0.5\n\
             tags = [\"ecoregion=oak_savanna\", \"world=oak-savanna:{seed}\"]\n\
             [model]\nslot_dir = \"{}\"\n{trusted}\
             [shadow]\nreport_every_m = 4.0\nreport_every_s = 4.0\nmax_load = 1.0\nmax_delay_ms = 300.0\n",
            demo.endpoint,
            demo.out.join(format!("spool-{vehicle}-{run}")).display(),
            demo.out.join(format!("models-{vehicle}")).display(),
        ),
    )?;
    let log = std::fs::File::create(demo.out.join(format!("logs/{vehicle}-{run}.log")))?;
    let speed = if upload { "realtime" } else { "0.5" };
    let linger = if upload { "300" } else { "0" };
    let child = rr_tests::edge_replay(
        &demo.binary("rr-edge"),
        &cfg,
        drive,
        (speed, &format!("drive-{vehicle}-{run}"), linger),
    )
    .stdout(Stdio::null())
    .stderr(Stdio::from(log))
    .spawn()
    .with_context(|| format!("starting rr-edge for {vehicle}"))?;
    Ok(Proc {
        name: format!("rr-edge {vehicle}"),
        child,
    })
}

/// Whether a hub log line is worth showing as progress.
fn interesting(line: &str) -> Option<String> {
    let keep = [
        "ingest: vehicle online",
        "flywheel:",
        "rollout:",
        "labels:",
        "snapshot",
    ];
    if line.contains("assignment of") || !keep.iter().any(|k| line.contains(k)) {
        return None;
    }
    // Drop the timestamp and level tracing puts first.
    let text = line
        .split_once(": ")
        .map(|(_, rest)| rest)
        .unwrap_or(line)
        .trim();
    Some(text.chars().take(160).collect())
}

fn drain_hub(demo: &Demo, rx: &mpsc::Receiver<String>) {
    while let Ok(line) = rx.try_recv() {
        if let Some(t) = interesting(&line) {
            demo.say(&format!("hub: {t}"));
        }
    }
}

/// Shows the hub's progress until a line contains one of `patterns`; returns it.
fn follow_hub(
    demo: &Demo,
    rx: &mpsc::Receiver<String>,
    patterns: &[&str],
    what: &str,
) -> Result<String> {
    loop {
        demo.check_time(what)?;
        match rx.recv_timeout(Duration::from_secs(1)) {
            Ok(line) => {
                if let Some(t) = interesting(&line) {
                    demo.say(&format!("hub: {t}"));
                }
                if patterns.iter().any(|p| line.contains(p)) {
                    return Ok(line);
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                bail!(
                    "rr-hub stopped while {what} (log: {}/logs/rr-hub.log)",
                    demo.out.display()
                )
            }
        }
    }
}

fn stages_line(status: &Value) -> String {
    let version = |v: &Value| v.as_u64().map_or("-".to_string(), |n| format!("v{n}"));
    let stages = status["stages"]
        .as_array()
        .map(|ss| {
            ss.iter()
                .map(|s| {
                    let shadow_m = s["shadow"]["distance_m"].as_f64().unwrap_or(0.0);
                    format!(
                        "{} production {} candidate {} ({}, {:.0} m shadowed)",
                        s["group"].as_str().unwrap_or("?"),
                        version(&s["production"]),
                        version(&s["candidate"]),
                        s["phase"].as_str().unwrap_or("?"),
                        shadow_m
                    )
                })
                .collect::<Vec<_>>()
                .join("; ")
        })
        .unwrap_or_default();
    let vehicles = status["vehicles"]
        .as_array()
        .map(|vs| {
            vs.iter()
                .map(|v| {
                    format!(
                        "{}={}{}",
                        v["vehicle"].as_str().unwrap_or("?"),
                        v["production_model"]
                            .as_str()
                            .filter(|s| !s.is_empty())
                            .unwrap_or("xracer-only"),
                        v["candidate_model"]
                            .as_str()
                            .filter(|s| !s.is_empty())
                            .map(|c| format!("+shadow {c}"))
                            .unwrap_or_default()
                    )
                })
                .collect::<Vec<_>>()
                .join(", ")
        })
        .unwrap_or_default();
    format!("{stages} | {vehicles}")
}

fn num(v: &Value, digits: usize) -> String {
    v.as_f64()
        .map_or("-".to_string(), |x| format!("{x:.digits$}"))
}

fn summary(
    status: &Value,
    models: &Value,
    show: &Value,
    datasets: &Value,
    catalogue: &Value,
    audit: &Value,
    started: Instant,
) -> String {
    let mut s = String::new();
    let mut line = |t: String| {
        s.push_str(&t);
        s.push('\n');
    };
    line(format!(
        "# RoadRunner Fleet demo: the flywheel in {:.1} min\n",
        started.elapsed().as_secs_f64() / 60.0
    ));
    line("## Vehicles\n".into());
    line(
        "| vehicle | group | km ingested | segments | production model | last shadow report |"
            .into(),
    );
    line("|---|---|---:|---:|---|---|".into());
    let ingested: BTreeMap<String, (f64, u64)> = catalogue["vehicles"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|v| {
            (
                v["vehicle"].as_str().unwrap_or("?").to_string(),
                (
                    v["distance_m"].as_f64().unwrap_or(0.0),
                    v["segments"].as_u64().unwrap_or(0),
                ),
            )
        })
        .collect();
    for v in status["vehicles"].as_array().into_iter().flatten() {
        let id = v["vehicle"].as_str().unwrap_or("?");
        let (m, segs) = ingested.get(id).copied().unwrap_or((0.0, 0));
        let report = &v["last_shadow_report"];
        line(format!(
            "| {id} | {} | {:.3} | {segs} | {} | {} |",
            v["group"].as_str().unwrap_or("-"),
            m / 1000.0,
            v["production_model"].as_str().unwrap_or("-"),
            if report.is_null() {
                "-".to_string()
            } else {
                format!("{} m", num(&report["distance_m"], 1))
            }
        ));
    }
    line(String::new());
    line("## Dataset snapshots\n".into());
    line("| snapshot | train | val | test | km |".into());
    line("|---|---:|---:|---:|---:|".into());
    for d in datasets.as_array().into_iter().flatten() {
        line(format!(
            "| {} | {} | {} | {} | {} |",
            d["id"].as_str().unwrap_or("?"),
            d["samples"]["train"],
            d["samples"]["val"],
            d["samples"]["test"],
            num(&(d["distance_m"].as_f64().map(|m| m / 1000.0).into()), 3),
        ));
    }
    line(String::new());
    line("## Model versions (gate on the snapshot's test split; shadow on the vehicles)\n".into());
    line("| version | status | aliases | gate: traversability MSE (model / X-Racer) | gate: elevation MAE m (model / X-Racer) |".into());
    line("|---|---|---|---|---|".into());
    // The gate's checks of v1 (the version the demo rolls out): candidate vs X-Racer.
    let checks = show["gate_report"]["report"]["checks"].clone();
    for m in models.as_array().into_iter().flatten() {
        let is_v1 = m["version"] == "v1";
        let metric = |name: &str| {
            let check = checks
                .as_array()
                .into_iter()
                .flatten()
                .find(|c| c["metric"] == name);
            match check {
                Some(c) if is_v1 => {
                    format!("{} / {}", num(&c["candidate"], 4), num(&c["reference"], 4))
                }
                _ => "-".to_string(),
            }
        };
        line(format!(
            "| {} | {} | {} | {} | {} |",
            m["version"].as_str().unwrap_or("?"),
            m["status"].as_str().unwrap_or("?"),
            m["aliases"]
                .as_array()
                .map(|a| a
                    .iter()
                    .filter_map(Value::as_str)
                    .collect::<Vec<_>>()
                    .join(", "))
                .unwrap_or_default(),
            metric("traversability_mse"),
            metric("elevation_mae"),
        ));
    }
    line(String::new());
    line("Shadow evidence of v1 (MSE vs X-Racer's reliable cells, distance-weighted):\n".into());
    line("| stage | phase | distance m | v1 MSE | previous production MSE |".into());
    line("|---|---|---:|---:|---:|".into());
    // Distance-weighted means from the evidence's sums (hub::rollout::AgreementAggregate).
    let mse = |a: &Value| -> Value {
        match (a["mse_distance"].as_f64(), a["distance_m"].as_f64()) {
            (Some(sum), Some(d)) if d > 0.0 => Value::from(sum / d),
            _ => Value::Null,
        }
    };
    for e in show["evidence"].as_array().into_iter().flatten() {
        let phase = e["phase"].as_str().unwrap_or("?");
        // In the shadow phase v1 is the candidate; in the production phase (the regression
        // watch) it is production.
        let (v1, other) = if phase == "shadow" {
            (mse(&e["candidate"]), mse(&e["production"]))
        } else {
            (mse(&e["production"]), Value::Null)
        };
        line(format!(
            "| {} | {phase} | {} | {} | {} |",
            e["group"].as_str().unwrap_or("?"),
            num(&e["distance_m"], 1),
            num(&v1, 4),
            num(&other, 4),
        ));
    }
    line(String::new());
    line("## Promotion decisions (audit log)\n".into());
    line("| # | actor | change | reason |".into());
    line("|---:|---|---|---|".into());
    for e in audit.as_array().into_iter().flatten() {
        let action = e["action"].as_str().unwrap_or("");
        if !action.starts_with("alias") && !action.starts_with("gate") {
            continue;
        }
        let v = |x: &Value| x.as_u64().map_or("none".to_string(), |n| format!("v{n}"));
        let change = if action.starts_with("alias") {
            format!(
                "{}/{}: {} → {}",
                e["group"].as_str().unwrap_or("?"),
                e["alias"].as_str().unwrap_or("?"),
                v(&e["from"]),
                v(&e["to"])
            )
        } else {
            format!("{} {}", action, v(&e["version"]))
        };
        line(format!(
            "| {} | {} | {change} | {} |",
            e["seq"],
            e["actor"].as_str().unwrap_or("?"),
            e["reason"].as_str().unwrap_or("").replace('|', "/")
        ));
    }
    s
}
