//! `rr-hub`: the RoadRunner Fleet hub: the segment ingest, the flywheel (labels, snapshots,
//! training, registry, gate) and the store's tools.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use hub::catalogue::{CATALOGUE_DIR, Catalogue};
use hub::config::{DEFAULT_LISTEN, HubConfig};
use hub::flywheel::Flywheel;
use hub::ingest::{Ingest, IngestConfig};
use hub::rollout::RolloutController;
use hub::store::{SegmentListing, Store};

#[derive(Parser)]
#[command(
    name = "rr-hub",
    version,
    about = "The RoadRunner Fleet hub: ingests the vehicles' spools, labels, trains, gates and registers models"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Runs the hub until SIGINT or SIGTERM: the segment ingest, and the flywheel (labels,
    /// snapshots, training, registry, gate) beside it.
    Serve {
        /// The hub's configuration (deploy/hub.toml lists every field); the flags below
        /// override it.
        #[arg(long)]
        config: Option<PathBuf>,
        /// The data directory (created if missing; see hub/README.md for its layout).
        #[arg(long, required_unless_present = "config")]
        data: Option<PathBuf>,
        /// Zenoh endpoint to listen on; repeat for several (default tcp/127.0.0.1:7447). Edge
        /// agents connect here.
        #[arg(long)]
        listen: Vec<String>,
        /// Zenoh endpoint to connect to (a router or another peer); repeat for several.
        #[arg(long)]
        connect: Vec<String>,
        /// Accept only this vehicle; repeat for several. Without it every vehicle is accepted.
        #[arg(long = "vehicle", value_name = "ID")]
        vehicles: Vec<String>,
        /// This hub's name in acknowledgements (default: rr-hub@<hostname>).
        #[arg(long)]
        hub_id: Option<String>,
        /// How often each online vehicle's spool index is queried, ms.
        #[arg(long)]
        poll_ms: Option<u64>,
        /// A full Zenoh JSON5 configuration (TLS, authentication) replacing --listen/--connect.
        #[arg(long)]
        zenoh_config: Option<PathBuf>,
        /// No flywheel: no labels, training or gate (the ingest, the rollout controller, model
        /// distribution and the operator queries still run).
        #[arg(long)]
        no_flywheel: bool,
    },
    /// Lists the stored segments.
    Ls {
        /// The data directory.
        #[arg(long)]
        data: PathBuf,
        /// One JSON array instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Re-hashes every stored segment; exits non-zero naming any that is bad.
    Verify {
        /// The data directory.
        #[arg(long)]
        data: PathBuf,
    },
    /// Rebuilds the catalogue from the segment store and the dataset store (the hub must be
    /// stopped).
    Reindex {
        /// The data directory.
        #[arg(long)]
        data: PathBuf,
    },
    /// Shows the catalogue: vehicles, drives, snapshots and totals (the hub must be stopped;
    /// a running hub answers `rr-fleet`).
    Catalogue {
        /// The data directory.
        #[arg(long)]
        data: PathBuf,
        /// JSON instead of tables.
        #[arg(long)]
        json: bool,
    },
    /// Lists a running hub's training jobs (status, attempts, progress, the log's path).
    Jobs {
        /// The hub's Zenoh endpoint.
        #[arg(long, default_value = DEFAULT_LISTEN)]
        connect: String,
        /// JSON (the job records) instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Asks a running hub to train now (on the newest snapshot unless --snapshot is given).
    Train {
        /// The hub's Zenoh endpoint.
        #[arg(long, default_value = DEFAULT_LISTEN)]
        connect: String,
        /// The snapshot (default: the newest).
        #[arg(long)]
        snapshot: Option<String>,
        /// Who asks (recorded with the job and the version).
        #[arg(long)]
        actor: String,
        /// Why.
        #[arg(long)]
        reason: String,
    },
}

fn main() -> Result<()> {
    edge::transport::init_logging();
    match Cli::parse().command {
        Command::Serve {
            config,
            data,
            listen,
            connect,
            vehicles,
            hub_id,
            poll_ms,
            zenoh_config,
            no_flywheel,
        } => {
            let mut c = match (&config, &data) {
                (Some(path), _) => {
                    HubConfig::load(path).with_context(|| format!("--config {}", path.display()))?
                }
                (None, Some(d)) => HubConfig::new(d.clone()),
                (None, None) => anyhow::bail!("give --config FILE or --data DIR"),
            };
            if let Some(d) = data {
                c.data_dir = d;
            }
            if !listen.is_empty() {
                c.zenoh.listen = listen;
            }
            if !connect.is_empty() {
                c.zenoh.connect = connect;
            }
            if zenoh_config.is_some() {
                c.zenoh.config_file = zenoh_config;
            }
            if !vehicles.is_empty() {
                c.ingest.accept = vehicles;
            }
            if let Some(h) = hub_id {
                c.ingest.hub_id = h;
            } else if c.ingest.hub_id.is_empty()
                || c.ingest.hub_id == IngestConfig::default().hub_id
            {
                c.ingest.hub_id = default_hub_id();
            }
            if let Some(p) = poll_ms {
                c.ingest.poll_interval_ms = p;
            }
            if no_flywheel {
                c.flywheel = false;
            }
            serve(c)
        }
        Command::Ls { data, json } => ls(&data, json),
        Command::Verify { data } => verify(&data),
        Command::Reindex { data } => reindex(&data),
        Command::Catalogue { data, json } => catalogue(&data, json),
        Command::Jobs { connect, json } => jobs(&connect, json),
        Command::Train {
            connect,
            snapshot,
            actor,
            reason,
        } => train(&connect, snapshot, &actor, &reason),
    }
}

fn default_hub_id() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_default();
    if host.is_empty() {
        "rr-hub".into()
    } else {
        format!("rr-hub@{host}")
    }
}

fn serve(config: HubConfig) -> Result<()> {
    config.validate().context("rr-hub serve")?;
    let zenoh_config = config.zenoh_config().context("rr-hub serve")?;
    // Multi-thread: zenoh's blocking calls panic inside a current-thread runtime.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("start the async runtime")?;
    // Before any work: a stop asked for while the store opens is a clean stop too.
    let signals = {
        let _in_runtime = runtime.enter();
        edge::transport::TerminationSignal::install().context("catch SIGINT and SIGTERM")?
    };
    let (store, report) = Store::open(&config.data_dir)
        .with_context(|| format!("--data {}", config.data_dir.display()))?;
    tracing::info!(
        data = %config.data_dir.display(),
        temp_files_removed = report.temp_files_removed,
        torn_log_bytes = report.torn_log_bytes,
        ingest_lines_restored = report.ingest_lines_restored,
        stale_parts_removed = report.stale_parts_removed,
        parts_to_resume = report.parts.len(),
        blobs_without_manifest = report.blobs_without_manifest,
        "store open"
    );
    for (vehicle, segment, bytes) in &report.parts {
        tracing::info!(%vehicle, %segment, bytes, "part waiting to be resumed");
    }
    let store = Arc::new(store);
    let catalogue = Arc::new(
        Catalogue::open(config.data_dir.join(CATALOGUE_DIR)).context("open the catalogue")?,
    );
    let registry = Arc::new(hub::flywheel::open_registry(&config).context("rr-hub serve")?);
    let rollout = Arc::new(
        RolloutController::open(registry.clone(), catalogue.db(), config.rollout.clone())
            .context("rr-hub serve: the rollout controller")?,
    );
    let flywheel = if config.flywheel {
        let f = Flywheel::open_with_registry(
            &config,
            store.clone(),
            catalogue.clone(),
            registry.clone(),
        )
        .context("rr-hub serve")?
        .with_rollout(rollout.clone());
        tracing::info!(executor = f.scheduler().executor_name(), "flywheel ready");
        Some(Arc::new(f))
    } else {
        None
    };
    let ops = Arc::new(hub::ops::Ops {
        registry: registry.clone(),
        catalogue: catalogue.clone(),
        rollout: rollout.clone(),
        flywheel: flywheel.clone(),
        data_dir: config.data_dir.clone(),
    });
    let stop = Arc::new(AtomicBool::new(false));
    let flywheel_thread = flywheel.clone().map(|f| {
        let stop = stop.clone();
        std::thread::Builder::new()
            .name("flywheel".into())
            .spawn(move || run_flywheel(&f, &stop))
    });
    let flywheel_thread = match flywheel_thread {
        Some(t) => Some(t.context("start the flywheel thread")?),
        None => None,
    };
    let result = runtime.block_on(async {
        let session = zenoh::open(zenoh_config).await.map_err(|e| {
            anyhow::anyhow!(
                "cannot open the Zenoh session (listen {:?}, connect {:?}): {e}; is the port in \
                 use by another process?",
                config.zenoh.listen,
                config.zenoh.connect
            )
        })?;
        tracing::info!(
            listen = ?config.zenoh.listen,
            connect = ?config.zenoh.connect,
            zid = %session.zid(),
            "rr-hub serving"
        );
        let _ops = hub::ops::serve(&session, ops).await?;
        let _models = hub::distribution::serve_models(&session, registry.clone()).await?;
        let (rollout_stop_tx, rollout_stop) = tokio::sync::watch::channel(false);
        let rollout_task = tokio::spawn(hub::rollout::run(
            session.clone(),
            rollout.clone(),
            rollout_stop,
        ));
        let ingest = Ingest::new(session.clone(), store, config.ingest.clone())?
            .with_catalogue(catalogue.clone());
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            signals.recv().await;
            tracing::info!("stopping: finishing the current steps");
            let _ = stop_tx.send(true);
        });
        let stats = ingest.run(stop_rx).await?;
        let _ = rollout_stop_tx.send(true);
        match tokio::time::timeout(Duration::from_secs(5), rollout_task).await {
            Ok(Ok(Err(e))) => tracing::error!("the rollout controller stopped: {e}"),
            Ok(Err(e)) => tracing::error!("the rollout controller failed: {e}"),
            Err(_) => tracing::warn!("the rollout controller did not stop within 5 s"),
            Ok(Ok(Ok(()))) => {}
        }
        if let Err(e) = session.close().await {
            tracing::warn!("closing the Zenoh session: {e}");
        }
        anyhow::Ok(stats)
    });
    stop.store(true, Ordering::Relaxed);
    if let Some(t) = flywheel_thread {
        // A step may be mid-way through a gate or a unit's labels (minutes): wait a little,
        // then stop without it. Every hand-over is durable, so the next start resumes.
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while !t.is_finished() && std::time::Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(50));
        }
        if t.is_finished() {
            let _ = t.join();
        } else {
            tracing::warn!(
                "the flywheel is mid-step (labels or a gate); stopping without waiting, the next start resumes it"
            );
        }
    }
    if let Some(f) = &flywheel
        && let Err(e) = f.scheduler().shutdown()
    {
        tracing::warn!("stopping the training jobs: {e}");
    }
    let stats = result?;
    let totals = catalogue.totals().unwrap_or_default();
    println!(
        "rr-hub: {} segments stored ({} bytes fetched), {} already held, {} acks sent ({} \
         refused), {} quarantined, {} manifests rejected, {} vehicles refused, {} store I/O errors; catalogue: {} \
         vehicles, {} segments, {:.2} km, {} labelled samples, {} snapshots",
        stats.segments_stored,
        stats.bytes_fetched,
        stats.segments_already_held,
        stats.acks_sent,
        stats.acks_refused,
        stats.quarantined,
        stats.manifests_rejected,
        stats.vehicles_refused,
        stats.store_io_errors,
        totals.vehicles,
        totals.segments,
        totals.distance_m / 1000.0,
        totals.labelled_samples,
        totals.snapshots
    );
    Ok(())
}

/// The flywheel's thread: a step about once a second until `stop`. A failed step is logged
/// and tried again; nothing it does is lost by a failure (see `hub::flywheel`).
fn run_flywheel(f: &Flywheel, stop: &AtomicBool) {
    let mut reconciled = false;
    let mut last_error = String::new();
    while !stop.load(Ordering::Relaxed) {
        if !reconciled {
            match f.reconcile() {
                Ok(r) => {
                    reconciled = true;
                    tracing::info!(
                        queued = r.queued.len(),
                        registered = r.registered.len(),
                        gated = r.gated.len(),
                        failed = r.failed.len(),
                        "flywheel: reconciled what the last run left"
                    );
                }
                Err(e) => {
                    let msg = format!("reconciling what the last run left: {e}");
                    if msg != last_error {
                        tracing::error!("flywheel: {msg}; trying again");
                        last_error = msg;
                    }
                }
            }
        }
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as u64);
        if reconciled {
            match f.step(now) {
                Ok(_) => last_error.clear(),
                Err(e) => {
                    let msg = e.to_string();
                    if msg != last_error {
                        tracing::error!("flywheel: {msg}; trying again");
                        last_error = msg;
                    }
                }
            }
        }
        for _ in 0..10 {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

/// One query to a running hub at `connect`: the reply's bytes, or the hub's error message.
fn ask_hub(connect: &str, key: &str, payload: Option<Vec<u8>>) -> Result<Vec<u8>> {
    let config = hub::ops::client_config(&[connect.to_string()], None).context("--connect")?;
    hub::ops::ask_blocking(config, key, payload, Duration::from_secs(30))
        .with_context(|| format!("asking the hub at {connect}"))
}

fn jobs(connect: &str, json: bool) -> Result<()> {
    let bytes = ask_hub(connect, hub::flywheel::JOBS_KEY, None)?;
    let jobs: Vec<hub::scheduler::JobRecord> =
        serde_json::from_slice(&bytes).context("the hub's job list")?;
    if json {
        println!("{}", serde_json::to_string_pretty(&jobs)?);
        return Ok(());
    }
    println!("| job | status | snapshot | version | attempts | progress | trigger |");
    println!("|---|---|---|---|---:|---|---|");
    for j in &jobs {
        let progress = j.progress.as_ref().map_or_else(
            || "-".to_string(),
            |p| {
                format!(
                    "{}/{}{}",
                    p.step,
                    p.steps,
                    p.loss.map(|l| format!(" loss {l:.4}")).unwrap_or_default()
                )
            },
        );
        let trigger = match &j.spec.trigger {
            hub::scheduler::Trigger::Snapshot { .. } => "snapshot".to_string(),
            hub::scheduler::Trigger::Operator { actor, reason } => format!("{actor}: {reason}"),
        };
        println!(
            "| {} | {} | {} | {} | {} | {progress} | {trigger} |",
            j.id,
            j.status.name(),
            &j.spec.snapshot[..12.min(j.spec.snapshot.len())],
            j.spec.version.as_deref().unwrap_or("-"),
            j.attempts.len(),
        );
    }
    println!("{} jobs; logs: <data>/jobs/<job>/log.txt", jobs.len());
    Ok(())
}

fn reindex(data: &std::path::Path) -> Result<()> {
    let (store, _) = Store::open(data)
        .with_context(|| format!("--data {} (is the hub running?)", data.display()))?;
    let catalogue = Catalogue::open(data.join(CATALOGUE_DIR)).with_context(|| {
        format!(
            "open the catalogue in {} (is the hub running?)",
            data.display()
        )
    })?;
    let report = catalogue.reindex(&store, Some(&data.join("datasets")))?;
    for p in &report.problems {
        println!("problem: {p}");
    }
    println!(
        "reindexed {} segments of {} vehicles in {} drives, {} snapshots, {} labelled segments; {} problems",
        report.segments,
        report.vehicles,
        report.drives,
        report.snapshots,
        report.labels,
        report.problems.len()
    );
    Ok(())
}

fn catalogue(data: &std::path::Path, json: bool) -> Result<()> {
    let c = Catalogue::open(data.join(CATALOGUE_DIR)).with_context(|| {
        format!(
            "open the catalogue in {} (a running hub holds it: stop it, or ask it with rr-fleet)",
            data.display()
        )
    })?;
    let vehicles = c.vehicles()?;
    let drives = c.drives()?;
    let snapshots = c.snapshots()?;
    let totals = c.totals()?;
    if json {
        let v = serde_json::json!({
            "vehicles": vehicles, "drives": drives, "snapshots": snapshots, "totals": totals,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("| vehicle | segments | drives | km | MB | ecoregions |");
    println!("|---|---:|---:|---:|---:|---|");
    for v in &vehicles {
        println!(
            "| {} | {} | {} | {:.2} | {:.1} | {} |",
            v.vehicle,
            v.segments,
            v.drives,
            v.distance_m / 1000.0,
            v.bytes as f64 / 1e6,
            v.ecoregions.iter().cloned().collect::<Vec<_>>().join(", ")
        );
    }
    println!();
    println!("| vehicle | drive | segments | start (UTC) | end (UTC) | km | world |");
    println!("|---|---|---:|---|---|---:|---|");
    for d in &drives {
        println!(
            "| {} | {} | {} | {} | {} | {:.2} | {} |",
            d.vehicle,
            d.drive_id,
            d.segments,
            utc(d.start_unix_ns),
            utc(d.end_unix_ns),
            d.distance_m / 1000.0,
            d.world.as_deref().unwrap_or("-")
        );
    }
    println!();
    print!("{}", hub::catalogue::snapshot_table(&snapshots));
    println!();
    println!(
        "{} vehicles, {} drives, {} segments, {:.2} km, {:.1} MB; {} segments labelled ({} samples); {} snapshots",
        totals.vehicles,
        totals.drives,
        totals.segments,
        totals.distance_m / 1000.0,
        totals.bytes as f64 / 1e6,
        totals.labelled_segments,
        totals.labelled_samples,
        totals.snapshots
    );
    Ok(())
}

fn train(connect: &str, snapshot: Option<String>, actor: &str, reason: &str) -> Result<()> {
    let req = hub::flywheel::TrainRequest {
        snapshot,
        actor: actor.to_string(),
        reason: reason.to_string(),
    };
    let bytes = ask_hub(
        connect,
        hub::flywheel::TRAIN_KEY,
        Some(serde_json::to_vec(&req)?),
    )?;
    let r: hub::flywheel::TrainReply = serde_json::from_slice(&bytes).context("the hub's reply")?;
    println!(
        "queued {} for {} on snapshot {}",
        r.job, r.version, r.snapshot
    );
    Ok(())
}

fn ls(data: &std::path::Path, json: bool) -> Result<()> {
    let store =
        Store::open_read_only(data).with_context(|| format!("--data {}", data.display()))?;
    let list = store.list()?;
    if json {
        println!("{}", serde_json::to_string_pretty(&list)?);
        return Ok(());
    }
    println!(
        "{:<12} {:<32} {:<64} {:>12} {:<24} {:<24} {:>10}",
        "vehicle", "segment", "sha256", "bytes", "start (UTC)", "end (UTC)", "distance_m"
    );
    for s in &list {
        print_listing(s);
    }
    println!("{} segments", list.len());
    Ok(())
}

fn print_listing(s: &SegmentListing) {
    let opt = |v: Option<String>| v.unwrap_or_else(|| "-".into());
    println!(
        "{:<12} {:<32} {:<64} {:>12} {:<24} {:<24} {:>10}{}",
        s.vehicle,
        s.segment_id,
        s.sha256,
        opt(s.bytes.map(|b| b.to_string())),
        opt(s.start_unix_ns.map(utc)),
        opt(s.end_unix_ns.map(utc)),
        opt(s.distance_m.map(|d| format!("{d:.1}"))),
        s.problem
            .as_ref()
            .map(|p| format!("  PROBLEM: {p}"))
            .unwrap_or_default()
    );
}

/// `YYYY-MM-DDTHH:MM:SS.mmmZ` of ns since the Unix epoch (UTC).
fn utc(ns: u64) -> String {
    let t = std::time::UNIX_EPOCH + Duration::from_nanos(ns);
    humantime::format_rfc3339_millis(t).to_string()
}

fn verify(data: &std::path::Path) -> Result<()> {
    let store =
        Store::open_read_only(data).with_context(|| format!("--data {}", data.display()))?;
    let report = store.verify()?;
    for (path, why) in &report.warnings {
        println!("warning: {}: {why}", path.display());
    }
    for (path, why) in &report.bad {
        println!("BAD {}: {why}", path.display());
    }
    println!(
        "verified {} blobs ({} bytes) and {} segment records: {} bad, {} warnings",
        report.blobs,
        report.bytes,
        report.records,
        report.bad.len(),
        report.warnings.len()
    );
    if !report.is_ok() {
        let names: Vec<String> = report
            .bad
            .iter()
            .map(|(p, _)| p.display().to_string())
            .collect();
        anyhow::bail!(
            "{} bad files in {}: {}; move them out of the store and let the vehicles offer \
             their segments again",
            names.len(),
            data.display(),
            names.join(", ")
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_formats_known_instants() {
        assert_eq!(utc(0), "1970-01-01T00:00:00.000Z");
        assert_eq!(utc(1_700_000_000_123_000_000), "2023-11-14T22:13:20.123Z");
        assert_eq!(utc(951_782_400_000_000_000), "2000-02-29T00:00:00.000Z");
    }
}
