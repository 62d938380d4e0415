//! Pushing a `paper`-preset model (about 100 MB of weights) from a real `rr-hub serve` to five
//! `rr-edge fetch-model` processes at once on localhost, against a plain copy of the same bytes
//! into five directories (issue 9). Results go to BENCHMARKS.md.
//!
//! The processes it starts are the release binaries in `target/release`, which `cargo bench`
//! does not build (it builds only this bench); build them first:
//!
//! ```text
//! cargo build --release -p rr-hub -p rr-edge -p rr-model-registry -p rr-training-jobs --bins
//! cargo bench -p rr-tests --bench model_push
//! ```
//!
//! Set-up, once: `rr-train init --preset paper` writes an untrained artifact at the paper's
//! sizes (the weights' values do not change what moving them costs); `rr-registry begin` and
//! `register` make it v1 of a fresh registry in the hub's data directory; `rr-hub serve
//! --no-flywheel` (a process: the ingest, the rollout controller and the model queryables, no
//! labelling or training) serves it.
//!
//! Then `RR_BENCH_RUNS` times (default 3), alternating:
//! - copy: `std::fs::copy` of every file of the artifact into five fresh directories, each file
//!   and each directory fsynced (and the same without the fsyncs);
//! - push: five `rr-edge fetch-model --version v1` processes started together, each with its own
//!   slot directory and the hub's public key as `[model] trusted_key`, timed from the first
//!   spawn until the last has exited 0 with `production` -> `slots/a`: process start, Zenoh
//!   session, signed manifest, 1 MiB chunk queries, fsync, sha256 of every file, the move into
//!   the slot, the load check on the CPU and the switch.
//!
//! Each edge's progress lines are timestamped as they arrive, which splits its time into
//! phases. Reported: medians over the runs (and over the edges for per-edge figures).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use model_registry::{ARTIFACT_MANIFEST_FILE, VersionManifest, VersionRecord, WEIGHTS_FILE};
use sha2::{Digest, Sha256};

/// Edge agents the model is pushed to at once.
const EDGES: usize = 5;
/// The command that builds what the bench starts.
const BUILD: &str =
    "cargo build --release -p rr-hub -p rr-edge -p rr-model-registry -p rr-training-jobs --bins";
/// The binaries the bench starts.
const BINARIES: [&str; 4] = ["rr-hub", "rr-edge", "rr-registry", "rr-train"];

/// `target/release`, holding every binary the bench starts; exits naming [`BUILD`] otherwise.
fn release_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("the bench's own path");
    // target/release/deps/model_push-<hash> -> target/release
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .unwrap_or_default();
    let missing: Vec<&str> = BINARIES
        .into_iter()
        .filter(|b| !dir.join(b).is_file())
        .collect();
    if dir.file_name() != Some("release".as_ref()) || !missing.is_empty() {
        eprintln!(
            "model_push: needs release builds of {} in {} (missing: {}); run `{BUILD}` first, \
             then `cargo bench -p rr-tests --bench model_push`",
            BINARIES.join(", "),
            dir.display(),
            if missing.is_empty() {
                "not a release build".to_string()
            } else {
                missing.join(", ")
            }
        );
        std::process::exit(2);
    }
    dir
}

/// Runs a short command to completion; its stdout, or a panic with its stderr.
fn run(cmd: &mut Command) -> String {
    let shown = format!("{cmd:?}");
    let out = cmd
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("{shown}: {e}"));
    assert!(
        out.status.success(),
        "{shown} exited with {}:\n{}\n(an unknown subcommand or flag means stale binaries: run `{BUILD}`)",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A running `rr-hub serve`, killed when dropped so that a failed run never leaves it behind.
struct Hub {
    child: Child,
    lines: mpsc::Receiver<String>,
    log: Vec<String>,
}

impl Hub {
    fn start(bin: &Path, data: &Path, endpoint: &str) -> Self {
        let mut child = Command::new(bin)
            .args(["serve", "--data"])
            .arg(data)
            .args([
                "--listen",
                endpoint,
                "--hub-id",
                "bench-hub",
                "--no-flywheel",
            ])
            .env("RUST_LOG", "info,zenoh=warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start rr-hub serve");
        let stderr = child.stderr.take().expect("rr-hub's stderr");
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        Hub {
            child,
            lines,
            log: Vec::new(),
        }
    }

    /// Waits for a log line containing `pattern`; panics with the log at `timeout` or on exit.
    fn wait_for(&mut self, pattern: &str, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    let found = line.contains(pattern);
                    self.log.push(line);
                    if found {
                        return;
                    }
                }
                Err(e) => panic!(
                    "rr-hub never logged {pattern:?} ({e:?}; exit: {:?}); its log:\n{}",
                    self.child.try_wait(),
                    self.log.join("\n")
                ),
            }
        }
    }

    /// SIGINT, then up to 20 s for it to exit.
    fn stop(mut self) {
        let _ = Command::new("kill")
            .args(["-INT", &self.child.id().to_string()])
            .status();
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        eprintln!("rr-hub did not stop within 20 s of SIGINT; killed");
    }
}

impl Drop for Hub {
    fn drop(&mut self) {
        rr_tests::kill_if_running(&mut self.child);
    }
}

/// The registered version, made from a fresh `paper` artifact; returns (artifact dir, manifest,
/// the hub's public key).
fn register_paper_model(
    bin: &Path,
    dir: &Path,
    registry: &Path,
) -> (PathBuf, VersionManifest, String) {
    let artifact = dir.join("paper-artifact");
    let started = Instant::now();
    print!(
        "{}",
        run(Command::new(bin.join("rr-train"))
            .args(["init", "--preset", "paper", "--out"])
            .arg(&artifact))
    );
    eprintln!(
        "artifact written in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    let registry_cmd = || {
        let mut c = Command::new(bin.join("rr-registry"));
        c.arg("--dir").arg(registry);
        c
    };
    let version = run(registry_cmd().args([
        "begin",
        "--snapshot",
        "none",
        "--code-version",
        "model_push bench",
    ]))
    .trim()
    .to_string();
    assert_eq!(version, "v1", "a fresh registry's first version");
    print!(
        "{}",
        run(registry_cmd()
            .args(["register", &version, "--artifact"])
            .arg(&artifact))
    );
    let record: VersionRecord =
        serde_json::from_str(&run(registry_cmd().args(["show", &version, "--json"])))
            .expect("rr-registry show --json is a version record");
    let manifest = record
        .manifest_contents()
        .expect("the registered manifest parses")
        .expect("a registered version has a manifest");
    let key = record.manifest.expect("signed manifest").public_key_hex;
    (artifact, manifest, key)
}

/// When an edge reached each step, from its start.
#[derive(Debug, Clone, Copy)]
struct EdgeTimes {
    /// The signed manifest verified (process start, Zenoh session, one query).
    manifest: Duration,
    /// The last chunk of the weights written.
    fetched: Duration,
    /// The weights' part fsynced, re-read and its sha256 matched.
    verified: Duration,
    /// The model loaded from the new slot (the other files, the move, the load check).
    loaded: Duration,
    /// The process exited 0 (switch, state file, session closed).
    done: Duration,
}

/// Starts `EDGES` fetches at once and waits for all; (wall time to the last exit, each edge).
fn push(
    bin: &Path,
    dir: &Path,
    endpoint: &str,
    key: &str,
    manifest: &VersionManifest,
) -> (Duration, Vec<EdgeTimes>) {
    let weights_bytes = manifest
        .file(WEIGHTS_FILE)
        .expect("weights in the manifest")
        .bytes;
    std::fs::create_dir_all(dir).unwrap();
    let configs: Vec<(PathBuf, PathBuf)> = (0..EDGES)
        .map(|i| {
            let slot_dir = dir.join(format!("edge-{i}/models"));
            let config = dir.join(format!("edge-{i}.toml"));
            std::fs::write(
                &config,
                format!(
                    "[vehicle]\nid = \"bench-edge-{i}\"\n[zenoh]\nconnect = [\"{endpoint}\"]\n\
                     [spool]\ndir = \"{}\"\n[model]\nslot_dir = \"{}\"\ntrusted_key = \"{key}\"\n\
                     device = \"cpu\"\n",
                    dir.join(format!("edge-{i}/spool")).display(),
                    slot_dir.display()
                ),
            )
            .unwrap();
            (config, slot_dir)
        })
        .collect();
    let started = Instant::now();
    let edges: Vec<_> = configs
        .iter()
        .enumerate()
        .map(|(i, (config, _))| {
            let mut child = Command::new(bin.join("rr-edge"))
                .args(["fetch-model", "--config"])
                .arg(config)
                .args([
                    "--version",
                    &manifest.version.to_string(),
                    "--timeout-s",
                    "600",
                ])
                .env("RUST_LOG", "warn")
                .stdin(Stdio::null())
                .stdout(Stdio::piped())
                .stderr(File::create(dir.join(format!("edge-{i}.stderr"))).unwrap())
                .spawn()
                .expect("start rr-edge fetch-model");
            let stdout = child.stdout.take().expect("rr-edge's stdout");
            std::thread::spawn(move || -> (ExitStatus, Vec<(Duration, String)>, Duration) {
                let lines = BufReader::new(stdout)
                    .lines()
                    .map_while(Result::ok)
                    .map(|l| (started.elapsed(), l))
                    .collect();
                let status = child.wait().expect("wait for rr-edge");
                (status, lines, started.elapsed())
            })
        })
        .collect();
    let mut times = Vec::new();
    for (i, edge) in edges.into_iter().enumerate() {
        let (status, lines, done) = edge.join().expect("the edge's reader thread");
        let text = || {
            let stderr =
                std::fs::read_to_string(dir.join(format!("edge-{i}.stderr"))).unwrap_or_default();
            let stdout: Vec<&str> = lines.iter().map(|(_, l)| l.as_str()).collect();
            format!("stdout:\n{}\nstderr:\n{stderr}", stdout.join("\n"))
        };
        assert!(
            status.success(),
            "edge {i}: rr-edge fetch-model exited with {status}\n{}",
            text()
        );
        let at = |pred: &dyn Fn(&str) -> bool, what: &str| {
            lines
                .iter()
                .find(|(_, l)| pred(l))
                .map(|(t, _)| *t)
                .unwrap_or_else(|| panic!("edge {i}: no line {what}\n{}", text()))
        };
        let last_chunk = format!("{WEIGHTS_FILE}: {weights_bytes} of {weights_bytes} bytes");
        let verified = format!("{WEIGHTS_FILE}: size and sha256 match");
        times.push(EdgeTimes {
            manifest: at(
                &|l| l.contains("manifest signed by the trusted hub key"),
                "verifying the manifest",
            ),
            fetched: at(&|l| l == last_chunk, &last_chunk),
            verified: at(&|l| l.starts_with(&verified), &verified),
            loaded: at(&|l| l.starts_with("loaded from slot"), "loaded from slot"),
            done,
        });
    }
    let wall = started.elapsed();
    for (i, (_, slot_dir)) in configs.iter().enumerate() {
        check_installed(slot_dir, manifest, i == 0);
    }
    (wall, times)
}

/// Production links to slots/a, the state names the version and every file has its signed size
/// (and, when `hash`, its signed sha256: the edge checked it, the bench checks the edge).
fn check_installed(slot_dir: &Path, manifest: &VersionManifest, hash: bool) {
    assert_eq!(
        std::fs::read_link(slot_dir.join("production")).unwrap(),
        Path::new("slots/a"),
        "{}",
        slot_dir.display()
    );
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(slot_dir.join("slots/state.json")).unwrap()).unwrap();
    assert_eq!(
        state["active"]["version"],
        serde_json::to_value(manifest.version).unwrap()
    );
    assert_eq!(state["active"]["weights_sha256"], manifest.weights_sha256);
    for f in &manifest.files {
        let path = slot_dir.join("production").join(&f.name);
        assert_eq!(
            std::fs::metadata(&path).unwrap().len(),
            f.bytes,
            "{}",
            path.display()
        );
        if hash {
            assert_eq!(sha256_file(&path), f.sha256, "{}", path.display());
        }
    }
}

fn sha256_file(path: &Path) -> String {
    let mut f = File::open(path).unwrap();
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).unwrap();
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    model_registry::signing::hex(&hasher.finalize())
}

/// `std::fs::copy` of `files` into `EDGES` fresh directories under `dir`; with `fsync`, every
/// copied file and then its directory is fsynced, as an install must.
fn copy(files: &[PathBuf], dir: &Path, fsync: bool) -> Duration {
    let started = Instant::now();
    for i in 0..EDGES {
        let dest = dir.join(format!("copy-{i}"));
        std::fs::create_dir_all(&dest).unwrap();
        for f in files {
            let to = dest.join(f.file_name().unwrap());
            std::fs::copy(f, &to).unwrap();
            if fsync {
                File::open(&to).unwrap().sync_all().unwrap();
            }
        }
        if fsync {
            File::open(&dest).unwrap().sync_all().unwrap();
        }
    }
    let secs = started.elapsed();
    for i in 0..EDGES {
        let dest = dir.join(format!("copy-{i}"));
        for f in files {
            assert_eq!(
                std::fs::metadata(dest.join(f.file_name().unwrap()))
                    .unwrap()
                    .len(),
                std::fs::metadata(f).unwrap().len()
            );
        }
    }
    secs
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    let n = xs.len();
    if n % 2 == 1 {
        xs[n / 2]
    } else {
        (xs[n / 2 - 1] + xs[n / 2]) / 2.0
    }
}

fn main() {
    let bin = release_dir();
    let runs: usize = std::env::var("RR_BENCH_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&n| n > 0)
        .unwrap_or(3);
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("hub");
    let endpoint = format!("tcp/127.0.0.1:{}", rr_tests::free_port());
    // The hub makes its data directory (it refuses one it did not make), then stops so that
    // rr-registry can open the registry inside it (one process at a time).
    let mut hub = Hub::start(&bin.join("rr-hub"), &data, &endpoint);
    hub.wait_for("rr-hub serving", Duration::from_secs(120));
    hub.stop();
    let (artifact, manifest, key) = register_paper_model(&bin, tmp.path(), &data.join("registry"));
    let weights_bytes = manifest.file(WEIGHTS_FILE).unwrap().bytes;
    let bytes: u64 = manifest.files.iter().map(|f| f.bytes).sum();
    let files: Vec<PathBuf> = manifest
        .files
        .iter()
        .map(|f| artifact.join(&f.name))
        .collect();
    assert!(files.iter().any(|f| f.ends_with(ARTIFACT_MANIFEST_FILE)));
    println!(
        "paper artifact: {} files, {bytes} bytes ({WEIGHTS_FILE}: {weights_bytes} bytes), sha256 {}",
        files.len(),
        manifest.weights_sha256
    );
    // The hub reads its blobs and the copy its artifact: both from the page cache, written just now.
    let mut hub = Hub::start(&bin.join("rr-hub"), &data, &endpoint);
    hub.wait_for(
        "serving model versions under hub/models/",
        Duration::from_secs(120),
    );
    println!(
        "rr-hub serve --no-flywheel (a process; it serves the models without the flywheel) on \
         {endpoint}; {EDGES} rr-edge fetch-model processes at once; {runs} runs"
    );

    let mut push_s = Vec::new();
    let mut per_edge = Vec::new();
    let mut phases: [Vec<f64>; 5] = Default::default();
    let mut copy_s = Vec::new();
    let mut copy_nosync_s = Vec::new();
    for run in 0..runs {
        let run_dir = tmp.path().join(format!("run-{run}"));
        std::fs::create_dir_all(&run_dir).unwrap();
        let c = copy(&files, &run_dir.join("fsync"), true).as_secs_f64();
        let c_nosync = copy(&files, &run_dir.join("no-fsync"), false).as_secs_f64();
        let (wall, times) = push(&bin, &run_dir.join("push"), &endpoint, &key, &manifest);
        let wall = wall.as_secs_f64();
        println!(
            "run {}: push {wall:.2} s (edges done at {}), copy {c:.2} s with fsync, {c_nosync:.2} s without",
            run + 1,
            times
                .iter()
                .map(|t| format!("{:.2}", t.done.as_secs_f64()))
                .collect::<Vec<_>>()
                .join(", ")
        );
        for t in &times {
            per_edge.push(bytes as f64 / t.done.as_secs_f64() / 1e6);
            let steps = [
                Duration::ZERO,
                t.manifest,
                t.fetched,
                t.verified,
                t.loaded,
                t.done,
            ];
            for (k, w) in steps.windows(2).enumerate() {
                phases[k].push((w[1].saturating_sub(w[0])).as_secs_f64());
            }
        }
        push_s.push(wall);
        copy_s.push(c);
        copy_nosync_s.push(c_nosync);
        std::fs::remove_dir_all(&run_dir).unwrap();
    }
    hub.stop();

    let push_med = median(push_s.clone());
    let copy_med = median(copy_s.clone());
    println!();
    println!(
        "| bytes per edge | edges | push s | per-edge MB/s | aggregate MB/s | copy s (fsync) | copy s (no fsync) | push / copy |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|");
    println!(
        "| {bytes} | {EDGES} | {push_med:.2} | {:.1} | {:.1} | {copy_med:.2} | {:.2} | {:.1} |",
        median(per_edge),
        EDGES as f64 * bytes as f64 / push_med / 1e6,
        median(copy_nosync_s.clone()),
        push_med / copy_med
    );
    println!();
    println!(
        "Medians of {runs} runs (per-edge: of {} edge fetches). Per run: push {:?} s, copy (fsync) {:?} s, copy (no fsync) {:?} s.",
        runs * EDGES,
        push_s
            .iter()
            .map(|s| (s * 100.0).round() / 100.0)
            .collect::<Vec<_>>(),
        copy_s
            .iter()
            .map(|s| (s * 100.0).round() / 100.0)
            .collect::<Vec<_>>(),
        copy_nosync_s
            .iter()
            .map(|s| (s * 100.0).round() / 100.0)
            .collect::<Vec<_>>()
    );
    println!();
    println!("Where an edge's time goes (median over every edge of every run, s):");
    println!();
    println!(
        "| start to manifest verified | weights' chunks | fsync + sha256 of the weights | move into the slot + load check | switch + exit | total |"
    );
    println!("|---:|---:|---:|---:|---:|---:|");
    let total: Vec<f64> = (0..phases[0].len())
        .map(|i| phases.iter().map(|p| p[i]).sum())
        .collect();
    println!(
        "| {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
        median(phases[0].clone()),
        median(phases[1].clone()),
        median(phases[2].clone()),
        median(phases[3].clone()),
        median(phases[4].clone()),
        median(total)
    );
}
