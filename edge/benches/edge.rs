//! Edge agent benchmarks (`make bench`):
//!
//! 1. The spooler's sustained write rate on one core against the sensor data rate of the
//!    `paper` preset (four 512 x 384 cameras at 10 Hz, three VLP-32C LiDARs, odometry), both
//!    measured in this run: the target is at least 3x.
//! 2. The latency from a camera frame arriving to the RoadRunner map being published, p50 and
//!    p99, at the `cpu` preset with X-Racer running alongside: the agent replays a simulated
//!    `cpu` drive in real time with an untrained `cpu` model (the Lite0 trunk when converted;
//!    the weights' values do not change the time).
//!
//!    The same drive again with a shadow candidate (a copy of the model): production's latency
//!    with and without shadow, and how many frames the candidate got.
//!
//! `RR_BENCH_SECONDS` sets the latency drive's length (default 20 s).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use edge::agent::{self, Input, ReplaySpeed, RunOptions};
use edge::config::EdgeConfig;
use edge::spool::{SpoolConfig, Spooler};
use gridmap::recording::RecordingReader;
use roadrunner::config::ModelConfig;

fn record(path: &std::path::Path, preset: &str, seconds: f64) {
    let config = sim::record::SimConfig::preset(preset).unwrap();
    sim::record::Drive {
        world: sim::world::WorldId::new(sim::world::Ecoregion::OakSavanna, 3),
        route: sim::world::RouteKind::Trail,
        duration_s: seconds,
        config,
    }
    .record(path, |_| {})
    .unwrap();
}

fn spool_rate(dir: &std::path::Path) {
    let drive = dir.join("paper.mcap");
    let t0 = Instant::now();
    record(&drive, "paper", 2.0);
    eprintln!(
        "recorded 2 s of the paper preset in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    let reader = RecordingReader::open(&drive).unwrap();
    let msgs: Vec<_> = reader
        .messages()
        .map(Result::unwrap)
        .filter(|m| !m.topic.starts_with("/truth/"))
        .collect();
    let (first, last) = (
        msgs.iter().map(|m| m.log_time_ns).min().unwrap(),
        msgs.iter().map(|m| m.log_time_ns).max().unwrap(),
    );
    // The sensors' rate: bytes over the span they cover, one period added (the last message
    // opens a period of its own).
    let span_s = (last - first) as f64 * 1e-9 + 0.1;
    let bytes: usize = msgs.iter().map(|m| m.data.len()).sum();
    let sensor_mb_s = bytes as f64 / span_s / 1e6;

    let mut cfg = SpoolConfig::new(dir.join("spool"), "bench", "b1");
    cfg.quota_bytes = 64 << 30;
    let (mut spool, _) = Spooler::open(cfg).unwrap();
    let target = Duration::from_secs(6);
    let started = Instant::now();
    let mut written = 0u64;
    let mut round = 0u64;
    let span_ns = last - first + 100_000_000;
    while started.elapsed() < target {
        for m in &msgs {
            let t = m.log_time_ns + round * span_ns;
            spool
                .write_raw(&m.topic, &m.schema_name, t, &m.data)
                .unwrap();
            written += m.data.len() as u64;
        }
        round += 1;
    }
    spool.finalise_open().unwrap();
    let secs = started.elapsed().as_secs_f64();
    let spool_mb_s = written as f64 / secs / 1e6;
    let stats = spool.stats();
    println!("## Spooler sustained write rate (one thread) vs the paper preset's sensor data rate");
    println!();
    println!(
        "| sensor data, paper preset | spooler writes | ratio | target | segments | on disk |"
    );
    println!("|---:|---:|---:|---:|---:|---:|");
    println!(
        "| {sensor_mb_s:.1} MB/s ({} messages in {span_s:.1} s) | {spool_mb_s:.1} MB/s ({:.2} GB in {secs:.1} s) | {:.2}x | ≥ 3x | {} | {:.2} GB (zstd) |",
        msgs.len(),
        written as f64 / 1e9,
        spool_mb_s / sensor_mb_s,
        stats.segments_finalised,
        stats.used_bytes as f64 / 1e9
    );
    println!();
}

fn latency(dir: &std::path::Path) {
    let seconds: f64 = std::env::var("RR_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20.0);
    let drive = dir.join("cpu.mcap");
    record(&drive, "cpu", seconds);
    let model = dir.join("models/production");
    let w = roadrunner::efficientnet::default_weights_path();
    let trunk = w.is_file().then_some(w.as_path());
    let manifest =
        roadrunner::artifact::write_untrained_artifact(&model, &ModelConfig::cpu(), trunk).unwrap();
    let toml = format!(
        "[vehicle]\nid = \"bench\"\n[zenoh]\nconnect = []\n[sensors]\nsource = \"replay\"\n\
         [spool]\ndir = \"{}\"\nquota_gib = 4.0\nsegment_mib = 64.0\n[model]\nslot_dir = \"{}\"\n",
        dir.join("spool-latency").display(),
        dir.join("models").display()
    );
    let config = EdgeConfig::parse(&toml, &dir.join("edge.toml")).unwrap();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let run = |candidate: Option<std::path::PathBuf>, spool: &str| {
        let mut config = config.clone();
        config.spool.dir = dir.join(spool);
        runtime
            .block_on(agent::run(
                config,
                Input::Replay {
                    path: drive.clone(),
                    speed: ReplaySpeed::Factor(1.0),
                },
                RunOptions {
                    drive_id: "bench".into(),
                    xracer: xracer::XRacerConfig::preset("cpu").unwrap(),
                    model_dir: None,
                    candidate_dir: candidate,
                    linger: Duration::ZERO,
                },
                Arc::new(AtomicBool::new(false)),
            ))
            .unwrap()
    };
    let report = run(None, "spool-latency");
    // The same drive with a shadow candidate (a copy of the model): what shadow costs
    // production.
    let shadowed = run(Some(model.clone()), "spool-shadow");
    let s = &report.stage_ms;
    let f = &report.frames;
    println!(
        "## Camera frame to RoadRunner map published, cpu preset, X-Racer alongside ({seconds:.0} s drive replayed in real time)"
    );
    println!();
    println!(
        "| p50 ms | p99 ms | network mean ms (prepare / trunk / lift / splat / lidar / decoders / median) | maps | frames skipped | X-Racer maps | trunk |"
    );
    println!("|---:|---:|---|---:|---:|---:|---|");
    println!(
        "| {:.1} | {:.1} | {:.1} ({:.1} / {:.1} / {:.1} / {:.1} / {:.1} / {:.1} / {:.1}) | {} | {} of {} | {} | {} |",
        report.latency_p50_ms,
        report.latency_p99_ms,
        s.total_ms(),
        s.prepare_ms,
        s.trunk_ms,
        s.lift_ms,
        s.splat_ms,
        s.lidar_ms,
        s.decoders_ms,
        s.median_ms,
        report.roadrunner_maps,
        f.skipped,
        f.frames + f.skipped,
        report.xracer_maps,
        if trunk.is_some() {
            "Lite0 (converted)"
        } else {
            "random"
        }
    );
    println!();
    let sh = &shadowed.shadow;
    println!(
        "## Production with a shadow candidate on the same drive (`[shadow] max_load = 0.5`, `max_delay_ms = 0`)"
    );
    println!();
    println!(
        "| p50 ms | p99 ms | maps | frames shadowed | skipped for a newer frame | skipped for the budget | inference production / candidate ms |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---|");
    println!(
        "| {:.1} (without: {:.1}) | {:.1} (without: {:.1}) | {} | {} of {} | {} | {} | {:.1} / {:.1} |",
        shadowed.latency_p50_ms,
        report.latency_p50_ms,
        shadowed.latency_p99_ms,
        report.latency_p99_ms,
        shadowed.roadrunner_maps,
        sh.frames_shadowed,
        sh.frames_total,
        sh.skipped_newer_frame,
        sh.skipped_budget,
        sh.production_ms_mean,
        sh.candidate_ms_mean
    );
    println!();
    println!(
        "model {} ({}), rejected: {:?}",
        manifest.weights_sha256.get(..12).unwrap_or(""),
        manifest.config.preset,
        report.rejected
    );
}

fn main() {
    // `cargo bench` passes `--bench`; nothing to filter.
    let dir = tempfile::tempdir().unwrap();
    spool_rate(dir.path());
    latency(dir.path());
}
