//! `rr-hub`: the RoadRunner Fleet hub (today its segment ingest and the store's tools).

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use hub::config::{DEFAULT_LISTEN, HubConfig};
use hub::ingest::Ingest;
use hub::store::{SegmentListing, Store};

#[derive(Parser)]
#[command(
    name = "rr-hub",
    version,
    about = "The RoadRunner Fleet hub: pulls spool segments from the vehicles into a verified store"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Runs the segment ingest until SIGINT or SIGTERM.
    Serve {
        /// The data directory (created if missing; see hub/README.md for its layout).
        #[arg(long)]
        data: PathBuf,
        /// Zenoh endpoint to listen on; repeat for several. Edge agents connect here.
        #[arg(long, default_value = DEFAULT_LISTEN)]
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
        #[arg(long, default_value_t = 1000)]
        poll_ms: u64,
        /// A full Zenoh JSON5 configuration (TLS, authentication) replacing --listen/--connect.
        #[arg(long)]
        zenoh_config: Option<PathBuf>,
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
}

fn main() -> Result<()> {
    edge::transport::init_logging();
    match Cli::parse().command {
        Command::Serve {
            data,
            listen,
            connect,
            vehicles,
            hub_id,
            poll_ms,
            zenoh_config,
        } => {
            let mut config = HubConfig::new(data);
            config.zenoh.listen = listen;
            config.zenoh.connect = connect;
            config.zenoh.config_file = zenoh_config;
            config.ingest.accept = vehicles;
            config.ingest.hub_id = hub_id.unwrap_or_else(default_hub_id);
            config.ingest.poll_interval_ms = poll_ms;
            serve(config)
        }
        Command::Ls { data, json } => ls(&data, json),
        Command::Verify { data } => verify(&data),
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
    // Multi-thread: zenoh's blocking calls panic inside a current-thread runtime.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("start the async runtime")?;
    let stats = runtime.block_on(async {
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
        let ingest = Ingest::new(session.clone(), store, config.ingest.clone())?;
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            edge::transport::termination_signal().await;
            tracing::info!("stopping: finishing the current steps");
            let _ = stop_tx.send(true);
        });
        let stats = ingest.run(stop_rx).await?;
        if let Err(e) = session.close().await {
            tracing::warn!("closing the Zenoh session: {e}");
        }
        anyhow::Ok(stats)
    })?;
    println!(
        "rr-hub: {} segments stored ({} bytes fetched), {} already held, {} acks sent ({} \
         refused), {} quarantined, {} manifests rejected, {} vehicles refused",
        stats.segments_stored,
        stats.bytes_fetched,
        stats.segments_already_held,
        stats.acks_sent,
        stats.acks_refused,
        stats.quarantined,
        stats.manifests_rejected,
        stats.vehicles_refused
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

/// `YYYY-MM-DDTHH:MM:SS.mmmZ` of ns since the Unix epoch (civil-from-days, proleptic Gregorian).
fn utc(ns: u64) -> String {
    let secs = ns / 1_000_000_000;
    let ms = (ns % 1_000_000_000) / 1_000_000;
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{ms:03}Z",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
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
