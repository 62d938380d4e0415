//! The hub against the vehicle side as the edge agent runs it: a real `edge::spool::Spooler`
//! behind `edge::upload::UploadService`, in-process.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use hub::ingest::{Ingest, IngestConfig};
use hub::store::Store;

use common::{RunningIngest, Vehicle, hub_session, local_endpoint, spool_small_segments};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_hub_empties_a_real_spool_through_the_edges_upload_service() {
    let spool_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    // Segments rotate at 600 kB of messages: 30 images of 100 kB make five of them.
    let spool = spool_small_segments(spool_dir.path(), "veh-e", 30, 0);
    let offered: Vec<(String, String)> = spool
        .pending()
        .map(|s| (s.manifest.segment_id.clone(), s.manifest.sha256.clone()))
        .collect();
    assert!(offered.len() >= 4, "{offered:?}");

    let endpoint = local_endpoint();
    let hub_session = hub_session(&endpoint).await;
    let vehicle = Vehicle::start(spool, "veh-e", &endpoint).await;

    let (store, _) = Store::open(data.path()).unwrap();
    let store = Arc::new(store);
    let config = IngestConfig {
        hub_id: "hub-e".into(),
        poll_interval_ms: 100,
        ..IngestConfig::default()
    };
    let ingest = Ingest::new(hub_session.clone(), store.clone(), config).unwrap();
    let runner = RunningIngest::spawn(&ingest);

    let start = Instant::now();
    while !vehicle.pending().is_empty() {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the spool still has unacknowledged segments after 30 s: {:?}",
            ingest.stats()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let stored: Vec<(String, String)> = store
        .list()
        .unwrap()
        .into_iter()
        .map(|l| (l.segment_id, l.sha256))
        .collect();
    assert_eq!(stored, offered);
    assert!(store.verify().unwrap().is_ok());
    let stats = ingest.stats();
    assert_eq!(stats.segments_stored, offered.len() as u64);
    assert_eq!(stats.acks_sent, offered.len() as u64);
    let (_, served, _) = vehicle.served();
    assert_eq!(served, stats.bytes_fetched);
    let on_disk: u64 = vehicle.manifests().iter().map(|m| m.size_bytes).sum();
    assert_eq!(
        stats.bytes_fetched, on_disk,
        "every byte fetched exactly once"
    );

    runner.stop().await;
    vehicle.stop().await;
    hub_session.close().await.unwrap();
}
