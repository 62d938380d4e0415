//! Multi-process end-to-end tests live in `tests/`; this library holds what they share.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// The workspace's `.venv/bin/python` (made by `make test` / `make setup`).
pub fn venv_python() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python")
}

/// A binary of another workspace crate, built by the same `cargo test --workspace` run (cargo
/// builds a package's binaries for its integration tests and puts them next to this test's
/// `deps/` folder). Fails with what to run when it is not there.
pub fn workspace_binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    // target/<profile>/deps/<test> -> target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .unwrap_or_default();
    let bin = dir.join(name);
    assert!(
        bin.is_file(),
        "{} does not exist: run `cargo test --workspace` (or `make test`), which builds it",
        bin.display()
    );
    bin
}

/// The open segment of an edge spool (`<spool>/segments/<id>.mcap.tmp-*`, the recording
/// writer's temporary name until the segment is finished), if one is open.
pub fn open_spool_segment(spool: &Path) -> Option<PathBuf> {
    std::fs::read_dir(spool.join("segments"))
        .ok()?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| p.to_string_lossy().contains(".mcap.tmp-"))
}

/// A TCP port on 127.0.0.1 that was free a moment ago.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap_or(0)
}

/// A Zenoh session listening on a free localhost port (multicast scouting off, so tests never
/// meet each other), and its endpoint for the processes under test to connect to.
pub fn listening_session() -> (zenoh::Session, String) {
    use zenoh::Wait;
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut config = zenoh::Config::default();
    let listen = format!("[\"{endpoint}\"]");
    for (key, value) in [
        ("listen/endpoints", listen.as_str()),
        ("scouting/multicast/enabled", "false"),
    ] {
        if let Err(e) = config.insert_json5(key, value) {
            panic!("zenoh configuration {key} = {value}: {e}");
        }
    }
    match zenoh::open(config).wait() {
        Ok(s) => (s, endpoint),
        Err(e) => panic!("cannot open a Zenoh session listening on {endpoint}: {e}"),
    }
}

/// Every message published on `key` while the returned subscriber lives, decoded as `M`
/// (payloads that do not decode are left out; the tests compare counts and contents).
pub fn collect<M: prost::Message + Default + Send + 'static>(
    session: &zenoh::Session,
    key: &str,
) -> (zenoh::pubsub::Subscriber<()>, Arc<Mutex<Vec<M>>>) {
    use zenoh::Wait;
    let got: Arc<Mutex<Vec<M>>> = Arc::default();
    let sink = got.clone();
    let sub = session
        .declare_subscriber(key.to_string())
        .callback(move |s| {
            if let Ok(m) = M::decode(s.payload().to_bytes().as_ref()) {
                sink.lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .push(m);
            }
        })
        .wait();
    match sub {
        Ok(sub) => (sub, got),
        Err(e) => panic!("cannot subscribe to {key}: {e}"),
    }
}

/// Records a short simulated drive (the `cpu` preset with 64 x 48 camera images, which keeps it
/// to seconds) in oak savanna world `seed`.
pub fn record_small_drive(path: &Path, seed: u64, seconds: f64) -> Result<(), String> {
    record_drive(
        path,
        seed,
        seconds,
        &["camera.width=64", "camera.height=48"],
    )
}

/// Records a simulated drive at the `cpu` preset as it is (cameras at the `cpu` model's input
/// size, so the network trains on it) in oak savanna world `seed`, with `overrides` applied.
pub fn record_drive(
    path: &Path,
    seed: u64,
    seconds: f64,
    overrides: &[&str],
) -> Result<(), String> {
    let mut config = sim::record::SimConfig::preset("cpu").map_err(|e| e.to_string())?;
    for o in overrides {
        config.apply_override(o).map_err(|e| e.to_string())?;
    }
    sim::record::Drive {
        world: sim::world::WorldId::new(sim::world::Ecoregion::OakSavanna, seed),
        route: sim::world::RouteKind::Trail,
        duration_s: seconds,
        config,
    }
    .record(path, |_| {})
    .map(|_| ())
    .map_err(|e| e.to_string())
}

/// Distance the drive's `/odom` covers, metres (first to last message).
pub fn odometry_span_m(drive: &Path) -> Result<f64, String> {
    use gridmap::recording::{ReadFilter, RecordingReader};
    let r = RecordingReader::open(drive).map_err(|e| format!("{}: {e}", drive.display()))?;
    let mut first = None;
    let mut last = None;
    for m in r.read(&ReadFilter::new().topic("/odom")) {
        let d = m
            .and_then(|m| m.decode::<rr_proto::roadrunner::v1::Odometry>())
            .map_err(|e| format!("{}: /odom: {e}", drive.display()))?
            .distance_travelled_m;
        first.get_or_insert(d);
        last = Some(d);
    }
    match (first, last) {
        (Some(a), Some(b)) => Ok(b - a),
        _ => Err(format!("{}: no /odom messages", drive.display())),
    }
}

/// `rr-edge run` (the binary at `binary`) with `config`, replaying `drive` at `speed`
/// (`realtime` or a factor) as `drive_id` with the `cpu` X-Racer, then serving its spool for
/// `linger_s`; logs at info without terminal colours. The caller sets stdout and stderr.
pub fn edge_replay(
    binary: &Path,
    config: &Path,
    drive: &Path,
    (speed, drive_id, linger_s): (&str, &str, &str),
) -> std::process::Command {
    let mut c = std::process::Command::new(binary);
    c.args(["run", "--config"])
        .arg(config)
        .arg("--replay")
        .arg(drive)
        .args(["--speed", speed, "--drive-id", drive_id])
        .args(["--xracer-preset", "cpu", "--linger-s", linger_s])
        .env("RUST_LOG", "info,zenoh=warn")
        .env("NO_COLOR", "1");
    c
}

/// Sets every output bias of the traversability head of the artifact in `artifact` to `value`
/// and updates the weights' sha256 in its `manifest.json`, so the artifact stays consistent (and
/// loads); only its predictions move (each cell's logit by the change of the bias).
pub fn set_traversability_bias(artifact: &Path, value: f32) -> Result<(), String> {
    edit_traversability_head(artifact, None, value)
}

/// Makes the traversability head of the artifact in `artifact` predict sigmoid(`logit`) in
/// every cell whatever its input: the head's weights become 0 and its bias `logit`. A bias alone
/// does not do that for an untrained network, whose head inputs are large and random (its logits
/// spread over tens), so a bias of +20 left most cells of some draws far below the hazard
/// threshold.
pub fn set_traversability_constant(artifact: &Path, logit: f32) -> Result<(), String> {
    edit_traversability_head(artifact, Some(0.0), logit)
}

/// Fills the traversability head's weight tensor with `weight` (when given) and its bias with
/// `bias`, then records the new weights' sha256 in the manifest.
fn edit_traversability_head(artifact: &Path, weight: Option<f32>, bias: f32) -> Result<(), String> {
    let weights = artifact.join("weights.safetensors");
    let mut bytes = std::fs::read(&weights).map_err(|e| format!("{}: {e}", weights.display()))?;
    let bad = |what: &str| format!("{}: {what}", weights.display());
    let header_len = bytes
        .get(..8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(u64::from_le_bytes)
        .ok_or_else(|| bad("shorter than a safetensors header"))? as usize;
    let header: serde_json::Value = bytes
        .get(8..8 + header_len)
        .and_then(|h| serde_json::from_slice(h).ok())
        .ok_or_else(|| bad("its header is not JSON"))?;
    let tensors = header
        .as_object()
        .ok_or_else(|| bad("its header is not a JSON object"))?;
    let mut edits = vec![("head.bias", bias)];
    if let Some(w) = weight {
        edits.push(("head.weight", w));
    }
    let base = 8 + header_len;
    for (suffix, value) in edits {
        let (name, info) = tensors
            .iter()
            .find(|(k, _)| k.contains("traversability") && k.ends_with(suffix))
            .ok_or_else(|| bad(&format!("no traversability {suffix}")))?;
        if info["dtype"] != "F32" {
            return Err(bad(&format!("{name} is {}, not F32", info["dtype"])));
        }
        let offset = |i: usize| info["data_offsets"][i].as_u64().map(|o| o as usize);
        let (Some(start), Some(end)) = (offset(0), offset(1)) else {
            return Err(bad(&format!("{name} has no data_offsets")));
        };
        let data = bytes
            .get_mut(base + start..base + end)
            .ok_or_else(|| bad(&format!("{name}'s data lies outside the file")))?;
        for chunk in data.chunks_mut(4) {
            chunk.copy_from_slice(&value.to_le_bytes());
        }
    }
    std::fs::write(&weights, &bytes).map_err(|e| bad(&e.to_string()))?;
    let manifest_path = artifact.join("manifest.json");
    let mut manifest: serde_json::Value = std::fs::read(&manifest_path)
        .ok()
        .and_then(|m| serde_json::from_slice(&m).ok())
        .ok_or_else(|| format!("{}: not a JSON manifest", manifest_path.display()))?;
    manifest["weights_sha256"] = serde_json::Value::String(sha256_hex(&bytes));
    let text = serde_json::to_vec_pretty(&manifest).map_err(|e| e.to_string())?;
    std::fs::write(&manifest_path, text).map_err(|e| format!("{}: {e}", manifest_path.display()))
}

/// The sha256 of `bytes` in hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Sends `sig` (as `kill` takes it: `-STOP`, `-CONT`, `-TERM`) to `child`; panics when `kill`
/// fails, since a test that cannot signal its process cannot go on.
pub fn signal(child: &std::process::Child, sig: &str) {
    let ok = std::process::Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .is_ok_and(|s| s.success());
    assert!(ok, "kill {sig} {} failed", child.id());
}

/// Kills `child` (SIGKILL) and reaps it if it still runs: what a process handle does when
/// dropped, so that a failed test or an interrupted demo leaves no process holding ports and disk.
pub fn kill_if_running(child: &mut std::process::Child) {
    if let Ok(None) = child.try_wait() {
        let _ = child.kill();
        let _ = child.wait();
    }
}
