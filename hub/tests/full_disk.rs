//! Bad input: a full disk. The hub's write of one segment's part fails with ENOSPC from the
//! kernel (the part is a symlink to `/dev/full`, which the store opens like any part); the hub
//! logs it once, acknowledges nothing it did not store, keeps ingesting the other segments and
//! vehicles, and stores that segment exactly once when space returns. The vehicles are real
//! `edge::spool::Spooler`s behind the edge's own `edge::upload::UploadService`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeSet;
use std::io::Write;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use hub::catalogue::Catalogue;
use hub::ingest::{Ingest, IngestConfig};
use hub::store::Store;
use rr_proto::roadrunner::v1::SegmentManifest;

use common::{
    RunningIngest, Vehicle, hub_session, local_endpoint, open_store_and_catalogue,
    spool_small_segments,
};

const DEADLINE: Duration = Duration::from_secs(20);
const POLL_MS: u64 = 100;

/// Everything the hub logs, as text (the test's own subscriber).
#[derive(Clone, Default)]
struct LogSink(Arc<Mutex<Vec<u8>>>);

impl Write for LogSink {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(bytes);
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl LogSink {
    fn lines_with(&self, needle: &str) -> Vec<String> {
        String::from_utf8_lossy(&self.0.lock().unwrap())
            .lines()
            .filter(|l| l.contains(needle))
            .map(str::to_string)
            .collect()
    }
}

async fn wait_until(what: &str, ingest: &Ingest, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(
            start.elapsed() < DEADLINE,
            "{what}: not after {DEADLINE:?}; counters {:?}",
            ingest.stats()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn stored(store: &Store) -> BTreeSet<(String, String, String)> {
    store
        .list()
        .unwrap()
        .into_iter()
        .map(|l| {
            assert_eq!(l.problem, None, "{}", l.segment_id);
            (l.vehicle, l.segment_id, l.sha256)
        })
        .collect()
}

fn catalogued(catalogue: &Catalogue) -> BTreeSet<(String, String)> {
    catalogue
        .segments()
        .unwrap()
        .into_iter()
        .map(|r| (r.vehicle, r.segment_id))
        .collect()
}

fn key(v: &str, m: &SegmentManifest) -> (String, String, String) {
    (v.to_string(), m.segment_id.clone(), m.sha256.clone())
}

#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_leaves_its_segment_unacknowledged_and_the_hub_serving() {
    let log = LogSink::default();
    let sink = log.clone();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new("info,zenoh=warn"))
        .with_ansi(false)
        .with_writer(move || sink.clone())
        .try_init()
        .unwrap();
    assert!(
        std::fs::metadata("/dev/full").is_ok_and(|m| !m.is_file()),
        "this test needs Linux's /dev/full (every write to it fails with ENOSPC)"
    );

    let spools = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    let endpoint = local_endpoint();
    let hub_session = hub_session(&endpoint).await;
    // The vehicles as the edge agent runs them: 100 kB images, segments rotate at 600 kB.
    let spool_a = spool_small_segments(&spools.path().join("a"), "veh-a", 10, 0);
    let a = Vehicle::start(spool_a, "veh-a", &endpoint).await;
    let spool_b = spool_small_segments(&spools.path().join("b"), "veh-b", 5, 1000);
    let b = Vehicle::start(spool_b, "veh-b", &endpoint).await;
    let (seg_a, seg_b) = (a.manifests(), b.manifests());
    assert_eq!((seg_a.len(), seg_b.len()), (2, 1), "{seg_a:?} {seg_b:?}");
    let (full, a2, b1) = (&seg_a[0], &seg_a[1], &seg_b[0]);

    let (store, catalogue) = open_store_and_catalogue(data.path());
    // The oldest segment of veh-a is the one the disk has no room for: its part is where the
    // store writes it, and every write there fails in the kernel with ENOSPC.
    let part = store.part_path("veh-a", &full.segment_id).unwrap();
    std::fs::create_dir_all(part.parent().unwrap()).unwrap();
    std::os::unix::fs::symlink("/dev/full", &part).unwrap();

    let config = IngestConfig {
        hub_id: "hub-full".into(),
        poll_interval_ms: POLL_MS,
        ..IngestConfig::default()
    };
    let ingest = Ingest::new(hub_session.clone(), store.clone(), config)
        .unwrap()
        .with_catalogue(catalogue.clone());
    let runner = RunningIngest::spawn(&ingest);

    // 1. While the disk is full: the other segment of veh-a (offered after the one that fails)
    // and veh-b's are stored and acknowledged.
    wait_until("a2 and b1 acknowledged", &ingest, || {
        a.pending() == std::slice::from_ref(&full.segment_id) && b.pending().is_empty()
    })
    .await;
    let (_, served_before, _) = a.served();
    // Several more polls: each tries the full segment again.
    tokio::time::sleep(Duration::from_millis(8 * POLL_MS)).await;
    assert!(!runner.is_finished(), "the ingest keeps running");

    let enospc = log.lines_with("No space left on device");
    assert_eq!(enospc.len(), 1, "logged once, not every poll: {enospc:#?}");
    let line = &enospc[0];
    for needle in [
        "ERROR",
        "veh-a",
        &format!("segment {}", full.segment_id),
        &format!("cannot write `{}`", part.display()),
        "(os error 28)",
        "not stored and not acknowledged",
        "free space on the hub's data disk",
    ] {
        assert!(line.contains(needle), "`{needle}` missing from: {line}");
    }

    assert_eq!(a.pending(), std::slice::from_ref(&full.segment_id));
    assert!(
        a.spool
            .lock()
            .unwrap()
            .segments()
            .any(|s| s.manifest.segment_id == full.segment_id && !s.acked),
        "the vehicle still holds the segment, unacknowledged"
    );
    let (_, served_a, acks_a) = a.served();
    assert_eq!(acks_a, 1, "veh-a's spool recorded only a2's ack");
    assert_eq!(b.served().2, 1);
    // Each try fetched the whole segment (one chunk) and could write none of it.
    let tries = (served_a - a2.size_bytes) / full.size_bytes;
    assert_eq!(
        served_a,
        a2.size_bytes + tries * full.size_bytes,
        "veh-a served a2 once and the full segment whole on each try"
    );
    assert!(
        served_a > served_before && tries >= 2,
        "the segment is tried again every poll: {tries} tries, {served_before} then {served_a} bytes"
    );
    assert!(
        std::fs::symlink_metadata(&part)
            .unwrap()
            .file_type()
            .is_symlink(),
        "the hub does not replace a part it cannot write"
    );

    let held = BTreeSet::from([key("veh-a", a2), key("veh-b", b1)]);
    assert_eq!(stored(&store), held);
    assert!(!store.has_blob(&full.sha256).unwrap());
    assert_eq!(store.lookup("veh-a", &full.segment_id).unwrap(), None);
    let report = store.verify().unwrap();
    assert!(report.is_ok(), "{:?}", report.bad);
    assert_eq!((report.blobs, report.records), (2, 2));
    assert_eq!(report.bytes, a2.size_bytes + b1.size_bytes);
    let ingested: BTreeSet<(String, String, String)> = store
        .ingest_log()
        .unwrap()
        .into_iter()
        .map(|r| (r.vehicle, r.segment_id, r.sha256))
        .collect();
    assert_eq!(ingested, held);
    assert_eq!(
        catalogued(&catalogue),
        BTreeSet::from([
            ("veh-a".to_string(), a2.segment_id.clone()),
            ("veh-b".to_string(), b1.segment_id.clone()),
        ])
    );
    assert_eq!(catalogue.segment("veh-a", &full.segment_id).unwrap(), None);
    let stats = ingest.stats();
    assert_eq!(stats.store_io_errors, 1, "{stats:?}");
    assert_eq!(stats.segments_stored, 2, "{stats:?}");
    assert_eq!(stats.segments_catalogued, 2, "{stats:?}");
    assert_eq!(stats.acks_sent, 2, "{stats:?}");
    assert_eq!(stats.quarantined, 0, "{stats:?}");
    assert_eq!(stats.vehicles_online, 2, "{stats:?}");
    // Bytes the disk refused are not counted as fetched.
    assert_eq!(stats.bytes_fetched, a2.size_bytes + b1.size_bytes);

    // 2. Space returns: the same segment is fetched again, stored and acknowledged once.
    std::fs::remove_file(&part).unwrap();
    wait_until("the full segment acknowledged", &ingest, || {
        a.pending().is_empty()
    })
    .await;
    // More polls: nothing is acknowledged twice.
    tokio::time::sleep(Duration::from_millis(5 * POLL_MS)).await;

    let all = BTreeSet::from([key("veh-a", full), key("veh-a", a2), key("veh-b", b1)]);
    assert_eq!(stored(&store), all);
    let report = store.verify().unwrap();
    assert!(report.is_ok(), "{:?}", report.bad);
    assert_eq!((report.blobs, report.records), (3, 3));
    assert_eq!(
        report.bytes,
        full.size_bytes + a2.size_bytes + b1.size_bytes
    );
    let log_of_full: Vec<_> = store
        .ingest_log()
        .unwrap()
        .into_iter()
        .filter(|r| r.segment_id == full.segment_id)
        .collect();
    assert_eq!(log_of_full.len(), 1, "{log_of_full:?}");
    assert_eq!(log_of_full[0].sha256, full.sha256);
    assert_eq!(log_of_full[0].bytes, full.size_bytes);
    assert!(!log_of_full[0].duplicate);
    assert_eq!(store.ingest_log().unwrap().len(), 3);
    let record = catalogue
        .segment("veh-a", &full.segment_id)
        .unwrap()
        .expect("catalogued");
    assert_eq!(record.bytes, full.size_bytes);
    assert_eq!(catalogued(&catalogue).len(), 3);
    assert!(!part.exists(), "the part became the blob");
    assert!(
        a.spool.lock().unwrap().segments().all(|s| s.acked),
        "veh-a's spool holds every segment acknowledged"
    );
    assert_eq!(
        a.served().2,
        2,
        "veh-a recorded two acks: each segment once"
    );
    assert_eq!(b.served().2, 1);
    let stored_lines = log.lines_with(&format!("stored segment {} from veh-a", full.segment_id));
    assert_eq!(stored_lines.len(), 1, "{stored_lines:#?}");

    let stats = ingest.stats();
    assert_eq!(stats.segments_stored, 3, "{stats:?}");
    assert_eq!(stats.segments_catalogued, 3, "{stats:?}");
    assert_eq!(stats.acks_sent, 3, "{stats:?}");
    assert_eq!(stats.acks_refused, 0, "{stats:?}");
    assert_eq!(stats.store_io_errors, 1, "{stats:?}");
    assert_eq!(stats.quarantined, 0, "{stats:?}");
    assert_eq!(
        stats.bytes_fetched,
        full.size_bytes + a2.size_bytes + b1.size_bytes,
        "every stored byte was written into a part once"
    );
    assert_eq!(log.lines_with("No space left on device").len(), 1);

    runner.stop().await;
    for v in [a, b] {
        v.stop().await;
    }
    hub_session.close().await.unwrap();
}
