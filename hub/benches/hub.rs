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

use std::io::Write;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use edge::config::{ZenohMode, ZenohSection};
use edge::keys::VehicleKeys;
use edge::spool::{SpoolConfig, Spooler};
use edge::upload::{AckRequest, AckSink, SharedView, UploadService, UploadView, apply_ack};
use gridmap::recording::RecordingReader;
use hub::catalogue::{CATALOGUE_DIR, Catalogue, SegmentRecord};
use hub::ingest::{Ingest, IngestConfig};
use hub::labels::{LabelConfig, Labeller};
use hub::store::{PartVerdict, Store};
use rr_proto::foxglove::CompressedImage;

fn noise(n: usize, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect()
}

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

fn section(listen: Vec<String>, connect: Vec<String>) -> ZenohSection {
    ZenohSection {
        mode: ZenohMode::Peer,
        connect,
        listen,
        multicast_scouting: false,
        config_file: None,
    }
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
    let (mut spool, _) = Spooler::open(config).unwrap();
    let t0 = 1_800_000_000_000_000_000u64;
    let payload = noise(1_000_000, 3);
    for i in 0..total_mb as u64 {
        let mut data = payload.clone();
        data[..8].copy_from_slice(&i.to_le_bytes());
        let t = t0 + i * 100_000_000;
        let image = CompressedImage {
            timestamp: Some(rr_proto::timestamp_from_nanos(t)),
            frame_id: "cam".into(),
            data,
            format: "jpeg".into(),
        };
        spool.write("/camera/front/image", t, &image).unwrap();
    }
    spool.finalise_open().unwrap();
    let total_bytes: u64 = spool.pending().map(|s| s.manifest.size_bytes).sum();
    let segments = spool.pending().count();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let secs = runtime.block_on(async {
        let spool = Arc::new(Mutex::new(spool));
        let view: SharedView = Arc::new(Mutex::new(UploadView::of(&spool.lock().unwrap())));
        let ack: AckSink = {
            let (spool, view) = (spool.clone(), view.clone());
            Arc::new(move |req: AckRequest| {
                let mut spool = spool.lock().unwrap();
                let outcome = apply_ack(&mut spool, &req.segment_id, &req.sha256);
                *view.lock().unwrap() = UploadView::of(&spool);
                let _ = req.reply.send(outcome);
                true
            })
        };
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let hub_session = zenoh::open(
            edge::transport::zenoh_config(&section(vec![endpoint.clone()], vec![])).unwrap(),
        )
        .await
        .unwrap();
        let vehicle_session =
            zenoh::open(edge::transport::zenoh_config(&section(vec![], vec![endpoint])).unwrap())
                .await
                .unwrap();
        let keys = VehicleKeys::new("bench-car");
        let upload = UploadService::start(&vehicle_session, &keys, "bench-car", view, ack)
            .await
            .unwrap();
        let (store, _) = Store::open(&data).unwrap();
        let store = Arc::new(store);
        let catalogue = Arc::new(Catalogue::open(data.join(CATALOGUE_DIR)).unwrap());
        let config = IngestConfig {
            hub_id: "bench-hub".into(),
            poll_interval_ms: 50,
            ..IngestConfig::default()
        };
        let ingest = Ingest::new(hub_session.clone(), store.clone(), config)
            .unwrap()
            .with_catalogue(catalogue.clone());
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let runner = {
            let ingest = ingest.clone();
            tokio::spawn(async move { ingest.run(stop_rx).await })
        };
        let started = Instant::now();
        let _alive = vehicle_session
            .liveliness()
            .declare_token(keys.alive())
            .await
            .unwrap();
        while spool.lock().unwrap().pending().next().is_some() {
            assert!(
                started.elapsed() < Duration::from_secs(600),
                "ingest did not finish in 10 min"
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let secs = started.elapsed().as_secs_f64();
        assert_eq!(ingest.stats().bytes_fetched, total_bytes);
        assert_eq!(catalogue.totals().unwrap().segments, segments);
        stop_tx.send(true).unwrap();
        let _ = runner.await;
        drop(upload);
        vehicle_session.close().await.unwrap();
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
    let sensors = dir.join("label-drive.mcap");
    rr_tests::record_small_drive(&sensors, 5, seconds).unwrap();
    let maps = dir.join("label-xracer.mcap");
    xracer::recording::run_recording(
        &sensors,
        &maps,
        xracer::XRacerConfig::cpu(),
        "cpu",
        "bench-car",
        |_| {},
    )
    .unwrap();
    let mut all = Vec::new();
    for p in [&sensors, &maps] {
        let r = RecordingReader::open(p).unwrap();
        all.extend(r.messages().map(Result::unwrap));
    }
    all.sort_by_key(|m| m.log_time_ns);
    let config = SpoolConfig {
        max_segment_duration_ns: 60_000_000_000,
        ..SpoolConfig::new(dir.join("label-spool"), "bench-car", "l1")
    };
    let (mut spool, _) = Spooler::open(config).unwrap();
    for m in &all {
        spool
            .write_raw(&m.topic, &m.schema_name, m.log_time_ns, &m.data)
            .unwrap();
    }
    spool.finalise_open().unwrap();
    let data = dir.join("hub-labels");
    let (store, _) = Store::open(&data).unwrap();
    let store = Arc::new(store);
    let catalogue = Arc::new(Catalogue::open(data.join(CATALOGUE_DIR)).unwrap());
    let mut segments = 0;
    for s in spool.pending() {
        let m = &s.manifest;
        let bytes = std::fs::read(&s.path).unwrap();
        let mut part = store
            .open_part("bench-car", &m.segment_id, m.size_bytes)
            .unwrap();
        part.append(&bytes).unwrap();
        drop(part);
        assert!(matches!(
            store.store_part("bench-car", m).unwrap(),
            PartVerdict::Stored(_)
        ));
        catalogue
            .record_segment(&SegmentRecord::from_manifest(m, 0))
            .unwrap();
        segments += 1;
    }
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
    let reader = RecordingReader::open(&drive).unwrap();
    let msgs: Vec<_> = reader
        .messages()
        .map(Result::unwrap)
        .filter(|m| !m.topic.starts_with("/truth/"))
        .collect();
    let first = msgs.iter().map(|m| m.log_time_ns).min().unwrap();
    let last = msgs.iter().map(|m| m.log_time_ns).max().unwrap();
    let span_s = (last - first) as f64 * 1e-9 + 0.1;
    let (mut spool, _) =
        Spooler::open(SpoolConfig::new(dir.join("paper-spool"), "p", "p1")).unwrap();
    for m in &msgs {
        spool
            .write_raw(&m.topic, &m.schema_name, m.log_time_ns, &m.data)
            .unwrap();
    }
    spool.finalise_open().unwrap();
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
