//! `rr-edge`: the RoadRunner Fleet vehicle agent.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use edge::agent::{self, Input, ReplaySpeed};
use edge::config::{EdgeConfig, SensorSource};
use edge::spool::Spooler;

#[derive(Parser)]
#[command(
    name = "rr-edge",
    version,
    about = "The RoadRunner Fleet vehicle agent"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Runs the agent: perception, publishing, spooling.
    Run {
        /// The configuration file (see deploy/edge.toml).
        #[arg(long)]
        config: PathBuf,
        /// Replays this recording instead of subscribing to the sensor topics.
        #[arg(long)]
        replay: Option<PathBuf>,
        /// Replay speed: `max`, `realtime` or a factor such as 2.0.
        #[arg(long, default_value = "realtime")]
        speed: ReplaySpeed,
        /// Drive id for the spool's segments (default: the start time, UTC).
        #[arg(long)]
        drive_id: Option<String>,
        /// X-Racer preset: `cpu` or `paper`.
        #[arg(long, default_value = "cpu")]
        xracer_preset: String,
        /// The production model's artifact directory (default: `<model.slot_dir>/production`);
        /// pins production, so the hub's assignments are not followed.
        #[arg(long)]
        model: Option<PathBuf>,
        /// A candidate model's artifact directory to run in shadow mode from the start (an
        /// assignment from the hub replaces it).
        #[arg(long)]
        candidate: Option<PathBuf>,
        /// After a replay ends, keep serving the spool to the hub until every segment is
        /// acknowledged or this many seconds pass.
        #[arg(long, default_value_t = 0.0)]
        linger_s: f64,
    },
    /// Serves the spool to the hub without sensor input (a parked vehicle) until every segment
    /// is acknowledged; fails if some are not within the timeout.
    Upload {
        /// The configuration file.
        #[arg(long)]
        config: PathBuf,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 600.0)]
        timeout_s: f64,
    },
    /// Fetches a model version from the hub, verifies its signature and hashes, installs it
    /// into the inactive slot and switches production once it loads.
    FetchModel {
        /// The configuration file (`[model] slot_dir` and `trusted_key`, `[zenoh]`).
        #[arg(long)]
        config: PathBuf,
        /// The registry version, e.g. v7.
        #[arg(long)]
        version: model_registry::VersionId,
        /// Give up after this many seconds (a later call resumes the download).
        #[arg(long, default_value_t = 600.0)]
        timeout_s: f64,
    },
    /// Lists the spool's segments.
    Spool {
        /// The configuration file.
        #[arg(long)]
        config: PathBuf,
    },
}

fn main() -> Result<()> {
    edge::transport::init_logging();
    let cli = Cli::parse();
    match cli.command {
        Command::Run {
            config,
            replay,
            speed,
            drive_id,
            xracer_preset,
            model,
            candidate,
            linger_s,
        } => run(
            config,
            replay.map(|p| (p, speed)),
            drive_id,
            &xracer_preset,
            (model, candidate),
            linger_s,
        ),
        Command::Upload { config, timeout_s } => upload(config, timeout_s),
        Command::FetchModel {
            config,
            version,
            timeout_s,
        } => fetch_model(config, version, timeout_s),
        Command::Spool { config } => list_spool(config),
    }
}

fn fetch_model(
    config_path: PathBuf,
    version: model_registry::VersionId,
    timeout_s: f64,
) -> Result<()> {
    use edge::models::{FetchOptions, ModelFetcher, Progress};
    let config = EdgeConfig::load(&config_path)?;
    let timeout = seconds("--timeout-s", timeout_s)?;
    let key = edge::models::trusted_key(&config.model)
        .with_context(|| format!("{}: cannot verify models", config_path.display()))?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("start the async runtime")?;
    let slot_dir = config.model.slot_dir.clone();
    let installed = runtime.block_on(async {
        let session = edge::transport::open_session(&config.zenoh)
            .await
            .with_context(|| format!("{}: [zenoh]", config_path.display()))?;
        let fetcher =
            ModelFetcher::new(session.clone(), &key, &slot_dir).with_options(FetchOptions {
                device: config.model.device.clone(),
                cameras: config.sensors.cameras.clone(),
                ..FetchOptions::default()
            });
        let mut last_tenth = u64::MAX;
        let fetch = fetcher.fetch_and_install(version, |p: &Progress| match p {
            Progress::Verified {
                version,
                files,
                bytes,
            } => println!(
                "{version}: manifest signed by the trusted hub key; {files} files, {bytes} bytes"
            ),
            Progress::FileStart { name, from, bytes } if *from > 0 => {
                println!("{name}: resuming at {from} of {bytes} bytes");
            }
            Progress::Chunk {
                name, done, bytes, ..
            } => {
                let tenth = done * 10 / (*bytes).max(1);
                if tenth != last_tenth {
                    last_tenth = tenth;
                    println!("{name}: {done} of {bytes} bytes");
                }
            }
            Progress::FileVerified { name } => {
                println!("{name}: size and sha256 match the manifest")
            }
            Progress::Loaded { slot } => {
                println!("loaded from slot {}: switching production", slot.name());
            }
            Progress::FileStart { .. } => {}
        });
        let outcome = tokio::time::timeout(timeout, fetch).await;
        if let Err(e) = session.close().await {
            tracing::warn!("closing the Zenoh session: {e}");
        }
        match outcome {
            Ok(r) => r.map_err(anyhow::Error::from),
            Err(_) => Err(anyhow::anyhow!(
                "not done within {timeout_s} s; run it again to resume the download"
            )),
        }
    });
    let installed = installed.with_context(|| format!("rr-edge fetch-model {version}"))?;
    if installed.already_installed {
        println!(
            "{version} is already in production (slot {}); nothing changed",
            installed.slot.name()
        );
    } else {
        println!(
            "installed {version} in slot {} ({}), production -> {}; fetched {} bytes in {} chunks ({} resumed); previous: {}",
            installed.slot.name(),
            installed.dir.display(),
            installed.slot.link_target().display(),
            installed.bytes_fetched,
            installed.chunks,
            installed.bytes_resumed,
            installed
                .previous
                .as_ref()
                .map_or("none".to_string(), |p| format!(
                    "{} in slot {}",
                    p.version,
                    p.slot.name()
                ))
        );
    }
    Ok(())
}

fn seconds(name: &str, s: f64) -> Result<std::time::Duration> {
    anyhow::ensure!(
        s.is_finite() && (0.0..=1e7).contains(&s),
        "{name} {s}: give a number of seconds between 0 and 10^7"
    );
    Ok(std::time::Duration::from_secs_f64(s))
}

fn run(
    config_path: PathBuf,
    replay: Option<(PathBuf, ReplaySpeed)>,
    drive_id: Option<String>,
    preset: &str,
    (model, candidate): (Option<PathBuf>, Option<PathBuf>),
    linger_s: f64,
) -> Result<()> {
    let config = EdgeConfig::load(&config_path)?;
    let linger = seconds("--linger-s", linger_s)?;
    for (flag, dir) in [("--model", &model), ("--candidate", &candidate)] {
        if let Some(m) = dir {
            anyhow::ensure!(
                m.is_dir(),
                "{flag} {}: no such directory; give a model artifact written by rr-train",
                m.display()
            );
        }
    }
    let input = match (replay, config.sensors.source) {
        (Some((path, speed)), _) => {
            anyhow::ensure!(
                path.is_file(),
                "--replay {}: no such file; give a recording made by rr-sim record",
                path.display()
            );
            Input::Replay { path, speed }
        }
        (None, SensorSource::Zenoh) => Input::Zenoh,
        (None, SensorSource::Replay) => anyhow::bail!(
            "{}: sensors.source = \"replay\" needs --replay FILE",
            config_path.display()
        ),
    };
    let drive = drive_id.unwrap_or_else(|| {
        let s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        format!("d{s}")
    });
    anyhow::ensure!(
        edge::keys::valid_id(&drive),
        "--drive-id `{drive}`: use 1-64 characters of [A-Za-z0-9_-]"
    );
    let xracer_config = xracer::XRacerConfig::preset(preset)
        .with_context(|| format!("--xracer-preset {preset}"))?;
    let options = agent::RunOptions {
        drive_id: drive,
        xracer: xracer_config,
        model_dir: model,
        candidate_dir: candidate,
        linger,
    };
    let report = run_agent(config, input, options)?;
    print_report(&report);
    Ok(())
}

fn upload(config_path: PathBuf, timeout_s: f64) -> Result<()> {
    let config = EdgeConfig::load(&config_path)?;
    let options = agent::RunOptions {
        drive_id: "upload".into(),
        xracer: xracer::XRacerConfig::preset("cpu").context("X-Racer's cpu preset")?,
        model_dir: None,
        candidate_dir: None,
        linger: seconds("--timeout-s", timeout_s)?.max(std::time::Duration::from_millis(1)),
    };
    let report = run_agent(config, Input::Idle, options)?;
    println!(
        "upload: {} chunks, {} bytes served, {} segments acknowledged, {} pending",
        report.upload_chunks, report.upload_bytes, report.upload_acks, report.upload_pending
    );
    anyhow::ensure!(
        report.upload_pending == 0,
        "{} segment(s) were not acknowledged within {timeout_s} s: is the hub reachable ({})?",
        report.upload_pending,
        config_path.display()
    );
    Ok(())
}

fn run_agent(
    config: EdgeConfig,
    input: Input,
    options: agent::RunOptions,
) -> Result<agent::RunReport> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("start the async runtime")?;
    let stop = Arc::new(AtomicBool::new(false));
    let signals = {
        let _in_runtime = runtime.enter();
        edge::transport::TerminationSignal::install().context("catch SIGINT and SIGTERM")?
    };
    let report = runtime.block_on(async {
        let s = stop.clone();
        tokio::spawn(async move {
            signals.recv().await;
            tracing::info!("stopping: finishing the open segment");
            s.store(true, Ordering::Relaxed);
        });
        agent::run(config, input, options, stop).await
    })?;
    Ok(report)
}

fn print_report(report: &agent::RunReport) {
    println!(
        "rr-edge: {} messages in {:.1} s; {} X-Racer maps, {} published ({} failed)",
        report.received,
        report.wall_s,
        report.xracer_maps,
        report.maps_published,
        report.publish_errors
    );
    let s = &report.spool;
    println!(
        "spool: {} messages written, {} dropped into gaps, {} segments finalised, {} pending ({} bytes), {} write errors",
        s.messages_written,
        s.messages_dropped,
        s.segments_finalised,
        s.pending_segments,
        s.pending_bytes,
        s.write_errors
    );
    if !report.spool_open.recovered.is_empty() {
        for (id, kept, lost) in &report.spool_open.recovered {
            println!("spool: salvaged {id}: {kept} messages kept, {lost} bytes lost");
        }
    }
    if report.rejected.is_empty() {
        println!("rejected: none");
    } else {
        for (reason, n) in &report.rejected {
            println!("rejected: {reason}: {n}");
        }
    }
    match &report.model {
        Some((version, sha)) => {
            let f = &report.frames;
            let st = &report.stage_ms;
            println!(
                "roadrunner: model {version} ({}), {} maps; frames {} assembled, {} skipped, {} incomplete, {} held pose, {} bad images",
                &sha[..sha.len().min(12)],
                report.roadrunner_maps,
                f.frames,
                f.skipped,
                f.incomplete,
                f.held_pose,
                f.bad_images
            );
            println!(
                "roadrunner: frame to publish p50 {:.1} ms, p99 {:.1} ms; network {:.1} ms (prepare {:.1}, trunk {:.1}, lift {:.1}, splat {:.1}, lidar {:.1}, decoders {:.1}, median {:.1})",
                report.latency_p50_ms,
                report.latency_p99_ms,
                st.total_ms(),
                st.prepare_ms,
                st.trunk_ms,
                st.lift_ms,
                st.splat_ms,
                st.lidar_ms,
                st.decoders_ms,
                st.median_ms
            );
        }
        None => println!("roadrunner: no production model"),
    }
    let sh = &report.shadow;
    if report.candidate.is_some() || sh.frames_shadowed > 0 || sh.reports > 0 {
        println!(
            "shadow: candidate {}; {} frames, {} shadowed, {} skipped for a newer frame, {} skipped for the budget; {} reports, {} disagreement events; inference production {:.1} ms, candidate {:.1} ms",
            report.candidate.as_deref().unwrap_or("none at the end"),
            sh.frames_total,
            sh.frames_shadowed,
            sh.skipped_newer_frame,
            sh.skipped_budget,
            sh.reports,
            sh.events,
            sh.production_ms_mean,
            sh.candidate_ms_mean
        );
    }
    for sw in &report.switches {
        println!(
            "switch: {:?} {} -> {} after {} maps",
            sw.role,
            sw.from.as_deref().unwrap_or("none"),
            sw.to.as_deref().unwrap_or("none"),
            sw.after_maps
        );
    }
    let a = &report.assignments;
    if a.received > 0 {
        println!(
            "assignments: {} received, {} applied, {} refused, {} install failures",
            a.received, a.applied, a.refused, a.install_failures
        );
    }
    println!(
        "upload: {} chunks, {} bytes served, {} segments acknowledged, {} pending",
        report.upload_chunks, report.upload_bytes, report.upload_acks, report.upload_pending
    );
}

fn list_spool(config_path: PathBuf) -> Result<()> {
    let config = EdgeConfig::load(&config_path)?;
    let (spool, report) = Spooler::open(config.spool_config("list"))
        .with_context(|| format!("open the spool of {}", config_path.display()))?;
    for (id, kept, lost) in &report.recovered {
        println!("salvaged {id} (open at the last stop): {kept} messages kept, {lost} bytes lost");
    }
    println!("| segment | start | s | MiB | distance m | acked | gaps | tags |");
    println!("|---|---|---:|---:|---:|---|---:|---|");
    for s in spool.segments() {
        let m = &s.manifest;
        let t = |ts: &Option<rr_proto::Timestamp>| {
            ts.as_ref()
                .and_then(rr_proto::timestamp_to_nanos)
                .unwrap_or(0)
        };
        println!(
            "| {} | {} | {:.1} | {:.2} | {:.1} | {} | {} | {} |",
            m.segment_id,
            t(&m.start_time),
            t(&m.end_time).saturating_sub(t(&m.start_time)) as f64 * 1e-9,
            m.size_bytes as f64 / 1_048_576.0,
            m.distance_m,
            if s.acked { "yes" } else { "no" },
            m.gaps.len(),
            m.tags.join(",")
        );
    }
    println!(
        "{} segments, {} acknowledged",
        report.segments, report.acked
    );
    Ok(())
}
