//! The hub's side of the upload protocol against an in-process vehicle: a second Zenoh session
//! with the liveliness token and the three spool queryables, serving real MCAP segments (as a
//! scripted vehicle, and as the edge's own spool and upload service for marked clips).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use edge::keys::VehicleKeys;
use hub::catalogue::{CATALOGUE_DIR, Catalogue};
use hub::ingest::{Ingest, IngestConfig};
use hub::store::Store;
use prost::Message;
use rr_proto::roadrunner::v1::{SegmentAck, SegmentIndex, SegmentManifest};
use zenoh::Session;

use common::{
    RunningIngest, Vehicle, hub_session, local_endpoint, make_segment, spool_small_segments,
    vehicle_session,
};

const DEADLINE: Duration = Duration::from_secs(30);

/// What the in-process vehicle serves and saw.
#[derive(Default)]
struct VehicleState {
    /// Pending segments, oldest first: manifest and file.
    pending: Vec<(SegmentManifest, PathBuf)>,
    /// Chunk requests: (segment id, offset, length).
    requests: Vec<(String, u64, u64)>,
    /// Acknowledgements received.
    acks: Vec<SegmentAck>,
    index_queries: u64,
    /// Refuse every acknowledgement (a spool that cannot write its marker).
    refuse_acks: bool,
    /// Chunk queries from this offset on get no reply (a link that died); held here.
    stall_from: Option<u64>,
    stalled: Vec<zenoh::query::Query>,
}

/// The three spool queryables of `vehicle`, served from `state` as edge/src/upload.rs does.
async fn serve_vehicle(session: &Session, vehicle: &str, state: Arc<Mutex<VehicleState>>) {
    let keys = VehicleKeys::new(vehicle);
    let index_q = session.declare_queryable(keys.spool_index()).await.unwrap();
    let segment_q = session
        .declare_queryable(keys.spool_segment("*"))
        .await
        .unwrap();
    let ack_q = session
        .declare_queryable(keys.spool_ack("*"))
        .await
        .unwrap();
    let (s, v) = (state.clone(), vehicle.to_string());
    tokio::spawn(async move {
        while let Ok(q) = index_q.recv_async().await {
            let index = {
                let mut st = s.lock().unwrap();
                st.index_queries += 1;
                SegmentIndex {
                    vehicle_id: v.clone(),
                    pending: st.pending.iter().map(|(m, _)| m.clone()).collect(),
                    acked_on_disk: st.acks.len() as u64,
                    open_gaps: vec![],
                    marked: vec![],
                }
            };
            q.reply(q.key_expr().clone(), index.encode_to_vec())
                .await
                .unwrap();
        }
    });
    let s = state.clone();
    tokio::spawn(async move {
        while let Ok(q) = segment_q.recv_async().await {
            let id = q
                .key_expr()
                .as_str()
                .rsplit('/')
                .next()
                .unwrap()
                .to_string();
            let p = q.parameters();
            let offset: u64 = p.get("offset").unwrap().parse().unwrap();
            let length: u64 = p.get("length").unwrap().parse().unwrap();
            let file = {
                let mut st = s.lock().unwrap();
                st.requests.push((id.clone(), offset, length));
                if st.stall_from.is_some_and(|from| offset >= from) {
                    st.stalled.push(q);
                    continue;
                }
                st.pending
                    .iter()
                    .find(|(m, _)| m.segment_id == id)
                    .map(|(_, f)| f.clone())
            };
            let Some(file) = file else {
                q.reply_err(format!("no pending segment `{id}`"))
                    .await
                    .unwrap();
                continue;
            };
            assert!(length <= edge::keys::MAX_UPLOAD_CHUNK_BYTES);
            let bytes = std::fs::read(file).unwrap();
            let start = (offset as usize).min(bytes.len());
            let end = (start + length as usize).min(bytes.len());
            q.reply(q.key_expr().clone(), bytes[start..end].to_vec())
                .await
                .unwrap();
        }
    });
    tokio::spawn(async move {
        while let Ok(q) = ack_q.recv_async().await {
            let ack = SegmentAck::decode(q.payload().unwrap().to_bytes().as_ref()).unwrap();
            let outcome = {
                let mut st = state.lock().unwrap();
                st.acks.push(ack.clone());
                let found = st
                    .pending
                    .iter()
                    .position(|(m, _)| m.segment_id == ack.segment_id);
                match found {
                    _ if st.refuse_acks => Err("the spool is closed".to_string()),
                    Some(i) if st.pending[i].0.sha256 == ack.sha256 => {
                        st.pending.remove(i);
                        Ok(())
                    }
                    Some(_) => Err("sha256 disagrees".to_string()),
                    None => Err("unknown segment".to_string()),
                }
            };
            match outcome {
                Ok(()) => q.reply(q.key_expr().clone(), Vec::<u8>::new()).await,
                Err(e) => q.reply_err(e).await,
            }
            .unwrap();
        }
    });
}

async fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(
            start.elapsed() < DEADLINE,
            "timed out after {DEADLINE:?} waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The hub's log, shown when a test fails (or with --nocapture).
fn show_logs() {
    let _ = tracing_subscriber::fmt()
        .with_test_writer()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .try_init();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_hub_stores_each_segment_once_resumes_quarantines_and_refuses() {
    show_logs();
    let vehicle_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    // 1.2-2.2 MB segments: two or three 1 MiB chunks each.
    let seg1 = make_segment(vehicle_dir.path(), "veh-t", 1, 12);
    let seg2 = make_segment(vehicle_dir.path(), "veh-t", 2, 22);
    let (bad_m, bad_file) = make_segment(vehicle_dir.path(), "veh-t", 3, 5);
    let bad = (
        SegmentManifest {
            sha256: "0".repeat(64),
            ..bad_m
        },
        bad_file,
    );
    let seg4 = make_segment(vehicle_dir.path(), "veh-t", 4, 15);
    let refused_seg = make_segment(vehicle_dir.path(), "veh-x", 1, 3);
    let good = [&seg1, &seg2, &seg4];

    // A transfer of seg2 cut off halfway by an earlier hub (kill -9, lost link).
    let half = seg2.0.size_bytes / 2;
    {
        let (store, _) = Store::open(data.path()).unwrap();
        let mut part = store
            .open_part("veh-t", &seg2.0.segment_id, seg2.0.size_bytes)
            .unwrap();
        part.append(&std::fs::read(&seg2.1).unwrap()[..half as usize])
            .unwrap();
    }

    let endpoint = local_endpoint();
    let hub_session = hub_session(&endpoint).await;
    let vehicle_session = vehicle_session(&endpoint).await;

    let state = Arc::new(Mutex::new(VehicleState {
        pending: vec![seg1.clone(), seg2.clone(), bad.clone(), seg4.clone()],
        ..VehicleState::default()
    }));
    serve_vehicle(&vehicle_session, "veh-t", state.clone()).await;
    let refused_state = Arc::new(Mutex::new(VehicleState {
        pending: vec![refused_seg.clone()],
        ..VehicleState::default()
    }));
    serve_vehicle(&vehicle_session, "veh-x", refused_state.clone()).await;
    // Declared before the hub follows liveliness: the subscriber's history must report it.
    let alive = vehicle_session
        .liveliness()
        .declare_token(VehicleKeys::new("veh-t").alive())
        .await
        .unwrap();

    let (store, report) = Store::open(data.path()).unwrap();
    assert_eq!(report.parts.len(), 1);
    let store = Arc::new(store);
    let config = IngestConfig {
        hub_id: "hub-test".into(),
        accept: vec!["veh-t".into()],
        poll_interval_ms: 100,
        query_timeout_ms: 3000,
        retry_backoff_ms: 50,
        ..IngestConfig::default()
    };
    let ingest = Ingest::new(hub_session.clone(), store.clone(), config).unwrap();
    let runner = RunningIngest::spawn(&ingest);
    // Appears while the hub runs.
    let refused_alive = vehicle_session
        .liveliness()
        .declare_token(VehicleKeys::new("veh-x").alive())
        .await
        .unwrap();

    wait_until("three acks and a quarantine", || {
        let st = state.lock().unwrap();
        st.acks.len() >= 3 && ingest.stats().quarantined == 1
    })
    .await;
    wait_until("the refused vehicle's record", || {
        store.refused_log().map(|l| l.len()).unwrap_or(0) == 1
    })
    .await;
    // A few more polls: nothing may be fetched or acknowledged twice.
    tokio::time::sleep(Duration::from_millis(400)).await;

    {
        let st = state.lock().unwrap();
        let acked: Vec<(&str, &str, &str, bool)> = st
            .acks
            .iter()
            .map(|a| {
                (
                    a.segment_id.as_str(),
                    a.sha256.as_str(),
                    a.hub_id.as_str(),
                    a.duplicate,
                )
            })
            .collect();
        let expected: Vec<(&str, &str, &str, bool)> = good
            .iter()
            .map(|(m, _)| (m.segment_id.as_str(), m.sha256.as_str(), "hub-test", false))
            .collect();
        assert_eq!(acked, expected);
        assert_eq!(st.pending.len(), 1, "only the bad segment stays pending");

        let mut requested: HashMap<&str, (u64, u64)> = HashMap::new();
        for (id, offset, length) in &st.requests {
            assert!(*length <= edge::keys::UPLOAD_CHUNK_BYTES, "{length}");
            let e = requested.entry(id.as_str()).or_insert((u64::MAX, 0));
            e.0 = e.0.min(*offset);
            e.1 += length;
        }
        let size = |s: &(SegmentManifest, PathBuf)| s.0.size_bytes;
        assert_eq!(requested[seg1.0.segment_id.as_str()], (0, size(&seg1)));
        assert_eq!(requested[seg4.0.segment_id.as_str()], (0, size(&seg4)));
        // The resumed transfer asked only for the second half.
        assert_eq!(
            requested[seg2.0.segment_id.as_str()],
            (half, size(&seg2) - half)
        );
        // The bad segment: fetched, fetched once more after the mismatch, then quarantined and
        // never fetched again.
        assert_eq!(requested[bad.0.segment_id.as_str()], (0, 2 * size(&bad)));
    }

    let listed = store.list().unwrap();
    let listed: Vec<(&str, &str, Option<u64>)> = listed
        .iter()
        .map(|l| (l.segment_id.as_str(), l.sha256.as_str(), l.bytes))
        .collect();
    let expected: Vec<(&str, &str, Option<u64>)> = good
        .iter()
        .map(|(m, _)| (m.segment_id.as_str(), m.sha256.as_str(), Some(m.size_bytes)))
        .collect();
    assert_eq!(listed, expected);
    let log = store.ingest_log().unwrap();
    assert_eq!(log.len(), 3, "{log:?}");
    assert!(log.iter().all(|r| !r.duplicate));
    let v = store.verify().unwrap();
    assert!(v.is_ok() && v.blobs == 3 && v.records == 3, "{v:?}");
    let q = store.quarantine_log().unwrap();
    assert_eq!(q.len(), 1);
    assert_eq!(q[0].segment_id, bad.0.segment_id);
    assert_eq!(q[0].found_bytes, bad.0.size_bytes);
    assert!(
        store
            .quarantined("veh-t", &bad.0.segment_id)
            .unwrap()
            .is_some()
    );

    // The refused vehicle: recorded once, not one request to its queryables.
    let refused = store.refused_log().unwrap();
    assert_eq!(refused[0].vehicle, "veh-x");
    assert_eq!(refused[0].key, "fleet/veh-x/alive");
    {
        let st = refused_state.lock().unwrap();
        assert_eq!(
            (st.index_queries, st.requests.len(), st.acks.len()),
            (0, 0, 0)
        );
    }

    // The vehicle lost its ack of seg1 (offers it again): acknowledged as a duplicate, not a
    // byte fetched.
    let requests_before = state.lock().unwrap().requests.len();
    state.lock().unwrap().pending.insert(0, seg1.clone());
    wait_until("the duplicate ack", || {
        state.lock().unwrap().acks.len() == 4
    })
    .await;
    {
        let st = state.lock().unwrap();
        let last = st.acks.last().unwrap();
        assert_eq!(last.segment_id, seg1.0.segment_id);
        assert_eq!(last.sha256, seg1.0.sha256);
        assert!(last.duplicate);
        assert_eq!(st.requests.len(), requests_before);
    }
    assert_eq!(store.ingest_log().unwrap().len(), 3);

    // A vehicle that refuses acks keeps the segment pending; the hub acknowledges it again on
    // a later poll, still without fetching.
    {
        let mut st = state.lock().unwrap();
        st.refuse_acks = true;
        st.pending.insert(0, seg4.clone());
    }
    wait_until("a refused ack", || ingest.stats().acks_refused >= 2).await;
    state.lock().unwrap().refuse_acks = false;
    wait_until("the ack after the refusals", || {
        state.lock().unwrap().pending.len() == 1
    })
    .await;
    assert_eq!(state.lock().unwrap().requests.len(), requests_before);
    assert!(state.lock().unwrap().acks.last().unwrap().duplicate);

    // The vehicle goes offline: its task stops polling.
    drop(alive);
    wait_until("the vehicle to go offline", || {
        ingest.stats().vehicles_online == 0
    })
    .await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let polls = state.lock().unwrap().index_queries;
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(state.lock().unwrap().index_queries, polls);

    let stats = ingest.stats();
    assert_eq!(stats.segments_stored, 3);
    assert_eq!(stats.acks_sent, 5);
    assert_eq!(stats.quarantined, 1);
    assert_eq!(stats.vehicles_refused, 1);
    assert_eq!(
        stats.bytes_fetched,
        size_sum(&[&seg1, &seg4]) + (seg2.0.size_bytes - half) + 2 * bad.0.size_bytes
    );

    let final_stats = runner.stop().await;
    assert_eq!(final_stats.segments_stored, 3);
    drop(refused_alive);
    vehicle_session.close().await.unwrap();
    hub_session.close().await.unwrap();
}

fn size_sum(segments: &[&(SegmentManifest, PathBuf)]) -> u64 {
    segments.iter().map(|s| s.0.size_bytes).sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_transfer_cut_off_when_the_vehicle_leaves_resumes_when_it_returns() {
    show_logs();
    let vehicle_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    // 2.5 MB: three chunks; the link dies before the second.
    let seg = make_segment(vehicle_dir.path(), "veh-t", 7, 25);
    let chunk = edge::keys::UPLOAD_CHUNK_BYTES;
    let endpoint = local_endpoint();
    let hub_session = hub_session(&endpoint).await;
    let vehicle_session = vehicle_session(&endpoint).await;
    let state = Arc::new(Mutex::new(VehicleState {
        pending: vec![seg.clone()],
        stall_from: Some(chunk),
        ..VehicleState::default()
    }));
    serve_vehicle(&vehicle_session, "veh-t", state.clone()).await;

    let (store, _) = Store::open(data.path()).unwrap();
    let store = Arc::new(store);
    let config = IngestConfig {
        hub_id: "hub-test".into(),
        poll_interval_ms: 100,
        query_timeout_ms: 20_000,
        ..IngestConfig::default()
    };
    let ingest = Ingest::new(hub_session.clone(), store.clone(), config).unwrap();
    let runner = RunningIngest::spawn(&ingest);
    let token_key = VehicleKeys::new("veh-t").alive();
    let alive = vehicle_session
        .liveliness()
        .declare_token(&token_key)
        .await
        .unwrap();
    wait_until("the stalled second chunk", || {
        !state.lock().unwrap().stalled.is_empty()
    })
    .await;
    let started = Instant::now();
    drop(alive);
    wait_until("the vehicle's task to stop", || {
        ingest.stats().vehicles_online == 0
    })
    .await;
    // Well before the 20 s query timeout: the token's removal, not a timeout, stopped it.
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "{:?}",
        started.elapsed()
    );
    let part = store.part_path("veh-t", &seg.0.segment_id).unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(std::fs::metadata(&part).unwrap().len(), chunk);

    // The vehicle returns with a working link.
    {
        let mut st = state.lock().unwrap();
        st.stall_from = None;
        st.stalled.clear();
    }
    let _alive = vehicle_session
        .liveliness()
        .declare_token(&token_key)
        .await
        .unwrap();
    wait_until("the ack", || !state.lock().unwrap().acks.is_empty()).await;
    {
        let st = state.lock().unwrap();
        let offsets: Vec<u64> = st.requests.iter().map(|r| r.1).collect();
        assert_eq!(offsets, [0, chunk, chunk, 2 * chunk]);
        assert_eq!(st.acks[0].sha256, seg.0.sha256);
        assert!(!st.acks[0].duplicate);
    }
    assert_eq!(ingest.stats().bytes_fetched, seg.0.size_bytes);
    assert!(!part.exists());
    assert!(store.verify().unwrap().is_ok());
    runner.stop().await;
    vehicle_session.close().await.unwrap();
    hub_session.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_segment_holding_a_marked_clip_is_stored_first_and_catalogued_as_marked() {
    show_logs();
    let vehicle_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    // The edge's own spool: 20 images of 100 kB, 5 to a 600 kB segment.
    let mut spool = spool_small_segments(vehicle_dir.path(), "veh-m", 20, 1);
    let segments: Vec<SegmentManifest> = spool.segments().map(|s| s.manifest.clone()).collect();
    assert_eq!(segments.len(), 4);
    let ids: Vec<&str> = segments.iter().map(|m| m.segment_id.as_str()).collect();
    // A disagreement's clip inside the third segment, as the agent's spool thread marks it.
    let start = rr_proto::timestamp_to_nanos(segments[2].start_time.as_ref().unwrap()).unwrap();
    spool
        .mark_clip(
            start + 50_000_000,
            start + 150_000_000,
            "hazard cells differ",
        )
        .unwrap();

    let endpoint = local_endpoint();
    let hub_session = hub_session(&endpoint).await;
    let (store, _) = Store::open(data.path()).unwrap();
    let store = Arc::new(store);
    let catalogue = Arc::new(Catalogue::open(data.path().join(CATALOGUE_DIR)).unwrap());
    let config = IngestConfig {
        hub_id: "hub-test".into(),
        poll_interval_ms: 100,
        query_timeout_ms: 3000,
        ..IngestConfig::default()
    };
    let ingest = Ingest::new(hub_session.clone(), store.clone(), config)
        .unwrap()
        .with_catalogue(catalogue.clone());
    let runner = RunningIngest::spawn(&ingest);
    let vehicle = Vehicle::start(spool, "veh-m", &endpoint).await;
    wait_until("every segment acknowledged", || {
        vehicle.pending().is_empty()
    })
    .await;

    // Stored in the vehicle's order: the marked segment, then the rest oldest first.
    let arrived: Vec<String> = store
        .ingest_log()
        .unwrap()
        .into_iter()
        .map(|r| r.segment_id)
        .collect();
    assert_eq!(arrived, [ids[2], ids[0], ids[1], ids[3]]);
    let (_, bytes, acks) = vehicle.served();
    assert_eq!(acks, 4);
    assert_eq!(bytes, segments.iter().map(|m| m.size_bytes).sum::<u64>());
    let marked = |c: &Catalogue| -> Vec<(String, bool)> {
        c.segments()
            .unwrap()
            .into_iter()
            .map(|r| (r.segment_id, r.marked))
            .collect()
    };
    let expected: Vec<(String, bool)> = ids
        .iter()
        .enumerate()
        .map(|(k, id)| (id.to_string(), k == 2))
        .collect();
    assert_eq!(marked(&catalogue), expected);
    runner.stop().await;
    vehicle.stop().await;
    hub_session.close().await.unwrap();

    // A reindex from the store keeps the mark (the stores do not hold it, the catalogue does).
    let report = catalogue.reindex(&store, None).unwrap();
    assert_eq!(report.segments, 4);
    assert_eq!(marked(&catalogue), expected);
}
