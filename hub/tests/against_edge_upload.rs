//! The hub against the vehicle side as the edge agent runs it: a real `edge::spool::Spooler`
//! behind `edge::upload::UploadService`, in-process.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use edge::config::{ZenohMode, ZenohSection};
use edge::keys::VehicleKeys;
use edge::spool::{SpoolConfig, Spooler};
use edge::upload::{AckRequest, AckSink, SharedView, UploadService, UploadView, apply_ack};
use hub::ingest::{Ingest, IngestConfig};
use hub::store::Store;
use rr_proto::foxglove::CompressedImage;

use common::{T0, free_port, noise};

fn section(listen: Vec<String>, connect: Vec<String>) -> ZenohSection {
    ZenohSection {
        mode: ZenohMode::Peer,
        connect,
        listen,
        multicast_scouting: false,
        config_file: None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_hub_empties_a_real_spool_through_the_edges_upload_service() {
    let spool_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    // Segments rotate at 600 kB of messages: 30 images of 100 kB make five of them.
    let config = SpoolConfig {
        max_segment_bytes: 600_000,
        quota_bytes: 1 << 30,
        ..SpoolConfig::new(spool_dir.path(), "veh-e", "d1")
    };
    let (mut spool, _) = Spooler::open(config).unwrap();
    for i in 0..30u64 {
        let t = T0 + i * 100_000_000;
        let image = CompressedImage {
            timestamp: Some(rr_proto::timestamp_from_nanos(t)),
            frame_id: "cam".into(),
            data: noise(100_000, i),
            format: "jpeg".into(),
        };
        spool.write("/camera/front/image", t, &image).unwrap();
    }
    spool.finalise_open().unwrap();
    let offered: Vec<(String, String)> = spool
        .pending()
        .map(|s| (s.manifest.segment_id.clone(), s.manifest.sha256.clone()))
        .collect();
    assert!(offered.len() >= 4, "{offered:?}");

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

    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let hub_session = zenoh::open(
        edge::transport::zenoh_config(&section(vec![endpoint.clone()], vec![])).unwrap(),
    )
    .await
    .unwrap();
    let vehicle_session =
        zenoh::open(edge::transport::zenoh_config(&section(vec![], vec![endpoint])).unwrap())
            .await
            .unwrap();
    let keys = VehicleKeys::new("veh-e");
    let upload = UploadService::start(&vehicle_session, &keys, "veh-e", view, ack)
        .await
        .unwrap();
    let _alive = vehicle_session
        .liveliness()
        .declare_token(keys.alive())
        .await
        .unwrap();

    let (store, _) = Store::open(data.path()).unwrap();
    let store = Arc::new(store);
    let config = IngestConfig {
        hub_id: "hub-e".into(),
        poll_interval_ms: 100,
        ..IngestConfig::default()
    };
    let ingest = Ingest::new(hub_session.clone(), store.clone(), config).unwrap();
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let runner = {
        let ingest = ingest.clone();
        tokio::spawn(async move { ingest.run(stop_rx).await })
    };

    let start = Instant::now();
    while spool.lock().unwrap().pending().next().is_some() {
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
    let served = upload
        .counters
        .bytes_served
        .load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(served, stats.bytes_fetched);
    let on_disk: u64 = spool
        .lock()
        .unwrap()
        .segments()
        .map(|s| s.manifest.size_bytes)
        .sum();
    assert_eq!(
        stats.bytes_fetched, on_disk,
        "every byte fetched exactly once"
    );

    stop_tx.send(true).unwrap();
    tokio::time::timeout(Duration::from_secs(10), runner)
        .await
        .expect("the ingest stops within 10 s")
        .unwrap()
        .unwrap();
    drop(upload);
    vehicle_session.close().await.unwrap();
    hub_session.close().await.unwrap();
}
