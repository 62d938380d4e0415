//! Hub benchmarks (`make bench`), so that the number of vehicles one hub keeps up with can be
//! stated from numbers measured in one run on one machine:
//!
//! 1. The disk's sequential write speed (1 MiB writes, fsync at the end) in the hub's data
//!    directory, against the ingest's throughput: a vehicle's real `Spooler` and
//!    `UploadService` serve segments of incompressible bytes over Zenoh on localhost, and the
//!    hub's `Ingest` pulls, verifies (sha256, MCAP), stores (fsync, rename), catalogues (sled
//!    flush) and acknowledges them. Both sides run in this process on the same cores.
//! 2. Labelled samples per second from raw segments: a simulated `cpu` drive with X-Racer's
//!    maps, spooled into segments, stored and catalogued, then labelled per segment by the
//!    hub's `Labeller` (merge the context, Algorithm 1, shards). Against the samples one
//!    vehicle produces per second of driving.
//! 3. The data rate of one vehicle: the `paper` preset's sensor data spooled as the edge does
//!    (zstd MCAP), in segment bytes per second of driving.
//!
//! `RR_BENCH_INGEST_MB` sets the ingest volume (default 512 MB).
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../tests/common/mod.rs"]
mod common;

use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use edge::spool::SpoolConfig;
use hub::ingest::{Ingest, IngestConfig};
use hub::labels::{LabelConfig, Labeller};

use common::{
    RunningIngest, Vehicle, hub_session, ingest_pending, local_endpoint, merged_messages, noise,
    open_store_and_catalogue, spool_images, spool_messages, spooled_drive,
};

/// Sequential write speed of the disk under `dir`, MB/s.
fn disk_write_mb_s(dir: &Path, bytes: usize) -> f64 {
    let path = dir.join("disk-probe.bin");
    let block = noise(1 << 20, 7);
    let started = Instant::now();
    let mut f = std::fs::File::create(&path).unwrap();
    for _ in 0..bytes / block.len() {
        f.write_all(&block).unwrap();
    }
    f.sync_all().unwrap();
    let secs = started.elapsed().as_secs_f64();
    std::fs::remove_file(&path).unwrap();
    bytes as f64 / secs / 1e6
}

/// Ingest throughput of `total_mb` of segments over Zenoh on localhost, MB/s and segments.
fn ingest_mb_s(dir: &Path, total_mb: usize) -> (f64, usize) {
    let spool_dir = dir.join("vehicle-spool");
    let data = dir.join("hub-ingest");
    // 32 MiB segments of 1 MB incompressible "images", 10 per second of log time.
    let config = SpoolConfig {
        max_segment_bytes: 32 << 20,
        max_segment_duration_ns: 3_600_000_000_000,
        quota_bytes: 64 << 30,
        ..SpoolConfig::new(&spool_dir, "bench-car", "b1")
    };
    let payload = noise(1_000_000, 3);
    let spool = spool_images(config, 1_800_000_000_000_000_000, total_mb as u64, |i| {
        let mut data = payload.clone();
        data[..8].copy_from_slice(&i.to_le_bytes());
        data
    });
    let total_bytes: u64 = spool.pending().map(|s| s.manifest.size_bytes).sum();
    let segments = spool.pending().count();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let secs = runtime.block_on(async {
        let endpoint = local_endpoint();
        let hub_session = hub_session(&endpoint).await;
        // Online only once the ingest runs, so that the clock starts with the vehicle.
        let mut vehicle = Vehicle::serve(spool, "bench-car", &endpoint).await;
        let (store, catalogue) = open_store_and_catalogue(&data);
        let config = IngestConfig {
            hub_id: "bench-hub".into(),
            poll_interval_ms: 50,
            ..IngestConfig::default()
        };
        let ingest = Ingest::new(hub_session.clone(), store.clone(), config)
            .unwrap()
            .with_catalogue(catalogue.clone());
        let runner = RunningIngest::spawn(&ingest);
        let started = Instant::now();
        vehicle.go_online().await;
        while !vehicle.pending().is_empty() {
            assert!(
                started.elapsed() < Duration::from_secs(600),
                "ingest did not finish in 10 min"
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let secs = started.elapsed().as_secs_f64();
        assert_eq!(ingest.stats().bytes_fetched, total_bytes);
        assert_eq!(catalogue.totals().unwrap().segments, segments);
        runner.stop().await;
        vehicle.stop().await;
        hub_session.close().await.unwrap();
        secs
    });
    (total_bytes as f64 / secs / 1e6, segments)
}

struct LabelRate {
    samples: usize,
    drive_s: f64,
    label_s: f64,
    segments: usize,
}

/// Labels a simulated `cpu` drive of `seconds` from its raw segments.
fn label_rate(dir: &Path, seconds: f64) -> LabelRate {
    let drive = dir.join("label-drive");
    std::fs::create_dir_all(&drive).unwrap();
    let config = SpoolConfig {
        max_segment_duration_ns: 60_000_000_000,
        ..SpoolConfig::new(dir.join("label-spool"), "bench-car", "l1")
    };
    let (spool, _) = spooled_drive(&drive, 5, seconds, config);
    let data = dir.join("hub-labels");
    let (store, catalogue) = open_store_and_catalogue(&data);
    let segments = ingest_pending(&spool, &store, &catalogue, 0);
    let labeller = Labeller::new(
        store,
        catalogue,
        data.join("datasets"),
        data.join("labels/work"),
        LabelConfig {
            drive_idle_s: 0.0,
            ..LabelConfig::default()
        },
    )
    .unwrap();
    let started = Instant::now();
    let report = labeller.step(1).unwrap();
    let label_s = started.elapsed().as_secs_f64();
    LabelRate {
        samples: report.labelled.iter().map(|l| l.entry.samples.len()).sum(),
        drive_s: seconds,
        label_s,
        segments,
    }
}

/// Segment bytes one vehicle spools per second of driving at the `paper` preset.
fn vehicle_mb_s(dir: &Path) -> f64 {
    let drive = dir.join("paper.mcap");
    sim::record::Drive {
        world: sim::world::WorldId::new(sim::world::Ecoregion::OakSavanna, 3),
        route: sim::world::RouteKind::Trail,
        duration_s: 2.0,
        config: sim::record::SimConfig::preset("paper").unwrap(),
    }
    .record(&drive, |_| {})
    .unwrap();
    let mut msgs = merged_messages(&[&drive]);
    msgs.retain(|m| !m.topic.starts_with("/truth/"));
    let first = msgs.iter().map(|m| m.log_time_ns).min().unwrap();
    let last = msgs.iter().map(|m| m.log_time_ns).max().unwrap();
    let span_s = (last - first) as f64 * 1e-9 + 0.1;
    let spool = spool_messages(SpoolConfig::new(dir.join("paper-spool"), "p", "p1"), &msgs);
    let bytes: u64 = spool.pending().map(|s| s.manifest.size_bytes).sum();
    bytes as f64 / span_s / 1e6
}

fn main() {
    let dir = tempfile::tempdir_in(std::env::temp_dir()).unwrap();
    let total_mb: usize = std::env::var("RR_BENCH_INGEST_MB")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(512);
    let disk_before = disk_write_mb_s(dir.path(), 512 << 20);
    let (ingest, segments) = ingest_mb_s(dir.path(), total_mb);
    let disk_after = disk_write_mb_s(dir.path(), 512 << 20);
    let disk = (disk_before + disk_after) / 2.0;
    let vehicle = vehicle_mb_s(dir.path());
    let labels = label_rate(dir.path(), 90.0);
    let samples_per_s = labels.samples as f64 / labels.label_s;
    let produced_per_s = labels.samples as f64 / labels.drive_s;

    println!("## Hub ingest throughput vs the disk's write speed (same run)");
    println!();
    println!("| disk write (before, after) | ingest over Zenoh | ratio | segments |");
    println!("|---:|---:|---:|---:|");
    println!(
        "| {disk:.0} MB/s ({disk_before:.0}, {disk_after:.0}) | {ingest:.0} MB/s ({total_mb} MB) | {:.2} | {segments} × 32 MiB |",
        ingest / disk
    );
    println!();
    println!("## Labelled samples per second from raw segments (cpu preset labels, 128 x 128)");
    println!();
    println!(
        "| drive | segments | samples | labelling | labelled samples/s | one vehicle produces |"
    );
    println!("|---:|---:|---:|---:|---:|---:|");
    println!(
        "| {:.0} s | {} | {} | {:.1} s | {samples_per_s:.1} /s | {produced_per_s:.1} /s |",
        labels.drive_s, labels.segments, labels.samples, labels.label_s
    );
    println!();
    println!("## Vehicles one hub keeps up with (driving continuously, paper-preset sensors)");
    println!();
    println!("| one vehicle's spool | by ingest | by labelling (cpu preset) |");
    println!("|---:|---:|---:|");
    println!(
        "| {vehicle:.1} MB/s | {:.1} vehicles | {:.1} vehicles |",
        ingest / vehicle,
        samples_per_s / produced_per_s
    );
}
