//! What the hub's integration tests and its benchmark share: real segments and free ports; a
//! vehicle as the edge agent runs it, over Zenoh; and a simulated drive with X-Racer's maps,
//! spooled, then stored and catalogued as the ingest does.
//!
//! Every test binary (and `benches/hub.rs`, through `#[path]`) uses a part of it.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use edge::config::{ZenohMode, ZenohSection};
use edge::keys::VehicleKeys;
use edge::spool::{SpoolConfig, Spooler};
use edge::upload::{AckRequest, AckSink, SharedView, UploadService, UploadView, apply_ack};
use gridmap::recording::{RecordedMessage, RecordingReader, RecordingWriter, WriterOptions};
use hub::catalogue::{CATALOGUE_DIR, Catalogue, SegmentRecord};
use hub::ingest::{Ingest, IngestError, IngestStats};
use hub::store::{PartVerdict, Store};
use rr_proto::foxglove::CompressedImage;
use rr_proto::roadrunner::v1::SegmentManifest;
use sha2::{Digest, Sha256};
use zenoh::Session;
use zenoh::liveliness::LivelinessToken;

/// Log time of the first message of every segment, ns since the Unix epoch.
pub const T0: u64 = 1_700_000_000_000_000_000;
const MS: u64 = 1_000_000;
/// The topic the test segments carry their camera images on.
const CAMERA: &str = "/camera/front/image";

/// A localhost TCP port nobody listens on (bound, read, released).
pub fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

/// Incompressible bytes, so a segment's size follows its payload.
pub fn noise(n: usize, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(6_364_136_223_846_793_005) | 1;
    (0..n)
        .map(|_| {
            x = x
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (x >> 56) as u8
        })
        .collect()
}

/// sha256 of `bytes`, lowercase hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// A camera image stamped `t` (ns since the Unix epoch) holding `data`.
fn camera_image(t: u64, data: Vec<u8>) -> CompressedImage {
    CompressedImage {
        timestamp: Some(rr_proto::timestamp_from_nanos(t)),
        frame_id: "cam".into(),
        data,
        format: "jpeg".into(),
    }
}

/// A real segment `<vehicle>-d1-<seq>` of `images` incompressible 100 kB images 100 ms apart
/// (written by gridmap's recording writer, as the spool writes them) and its manifest.
pub fn make_segment(
    dir: &Path,
    vehicle: &str,
    seq: u64,
    images: u64,
) -> (SegmentManifest, PathBuf) {
    let id = format!("{vehicle}-d1-{seq:08}");
    let path = dir.join(format!("{id}.mcap"));
    let mut w = RecordingWriter::create(&path, WriterOptions::default()).unwrap();
    for i in 0..images {
        let t = T0 + (seq * 1000 + i * 100) * MS;
        let image = camera_image(t, noise(100_000, seq * 1000 + i));
        w.write(CAMERA, t, &image).unwrap();
    }
    let summary = w.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let range = summary.time_range.unwrap();
    let m = SegmentManifest {
        vehicle_id: vehicle.into(),
        segment_id: id,
        sequence: seq,
        start_time: Some(rr_proto::timestamp_from_nanos(range.start_ns)),
        end_time: Some(rr_proto::timestamp_from_nanos(range.end_ns)),
        distance_m: 10.0 * seq as f64,
        size_bytes: bytes.len() as u64,
        sha256: sha256_hex(&bytes),
        drive_id: "d1".into(),
        ..SegmentManifest::default()
    };
    (m, path)
}

// ---------------------------------------------------------------------------------------------
// The vehicle side over Zenoh.

/// A Zenoh peer on localhost with multicast scouting off, so tests never meet each other.
pub fn peer_section(listen: Vec<String>, connect: Vec<String>) -> ZenohSection {
    ZenohSection {
        mode: ZenohMode::Peer,
        connect,
        listen,
        multicast_scouting: false,
        config_file: None,
    }
}

/// A Zenoh session opened as the edge opens its own, from `section`.
pub async fn open_session(section: &ZenohSection) -> Session {
    let config = edge::transport::zenoh_config(section).unwrap();
    zenoh::open(config).await.unwrap()
}

/// The hub's side of the link: a session listening on `endpoint`.
pub async fn hub_session(endpoint: &str) -> Session {
    open_session(&peer_section(vec![endpoint.to_string()], vec![])).await
}

/// A vehicle's side of the link: a session connected to the hub at `endpoint`.
pub async fn vehicle_session(endpoint: &str) -> Session {
    open_session(&peer_section(vec![], vec![endpoint.to_string()])).await
}

/// A Zenoh endpoint on a free localhost port.
pub fn local_endpoint() -> String {
    format!("tcp/127.0.0.1:{}", free_port())
}

/// A spool with `config` holding `images` camera images 100 ms apart from `t0`, the `i`th of
/// them `data(i)`; its open segment is finalised, so every segment is pending upload.
pub fn spool_images(
    config: SpoolConfig,
    t0: u64,
    images: u64,
    mut data: impl FnMut(u64) -> Vec<u8>,
) -> Spooler {
    let (mut spool, _) = Spooler::open(config).unwrap();
    for i in 0..images {
        let t = t0 + i * 100 * MS;
        spool.write(CAMERA, t, &camera_image(t, data(i))).unwrap();
    }
    spool.finalise_open().unwrap();
    spool
}

/// Vehicle `vehicle`'s spool in `dir` (drive `d1`) of `images` incompressible 100 kB images
/// (seeds `seed`, `seed + 1`, ...) from [`T0`]; segments rotate at 600 kB of messages.
pub fn spool_small_segments(dir: &Path, vehicle: &str, images: u64, seed: u64) -> Spooler {
    let config = SpoolConfig {
        max_segment_bytes: 600_000,
        quota_bytes: 1 << 30,
        ..SpoolConfig::new(dir, vehicle, "d1")
    };
    spool_images(config, T0, images, |i| noise(100_000, seed + i))
}

/// A vehicle as the edge agent runs it: a real spool served by the edge's own
/// `UploadService`, which applies the hub's acknowledgements with `apply_ack`, on the vehicle's
/// own Zenoh session; online while it holds its liveliness token.
pub struct Vehicle {
    /// The spool, shared with the upload service's acknowledgement sink.
    pub spool: Arc<Mutex<Spooler>>,
    /// The edge's upload service serving the spool.
    pub upload: UploadService,
    /// The vehicle's Zenoh session.
    pub session: Session,
    keys: VehicleKeys,
    alive: Option<LivelinessToken>,
}

impl Vehicle {
    /// Serves `spool` as vehicle `id` on a session connected to `endpoint`; the hub does not see
    /// it online until [`Vehicle::go_online`].
    pub async fn serve(spool: Spooler, id: &str, endpoint: &str) -> Self {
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
        let session = vehicle_session(endpoint).await;
        let keys = VehicleKeys::new(id);
        let upload = UploadService::start(&session, &keys, id, view, ack)
            .await
            .unwrap();
        Self {
            spool,
            upload,
            session,
            keys,
            alive: None,
        }
    }

    /// Declares the vehicle's liveliness token: the hub sees it online.
    pub async fn go_online(&mut self) {
        let token = self
            .session
            .liveliness()
            .declare_token(self.keys.alive())
            .await
            .unwrap();
        self.alive = Some(token);
    }

    /// [`Vehicle::serve`], online at once.
    pub async fn start(spool: Spooler, id: &str, endpoint: &str) -> Self {
        let mut vehicle = Self::serve(spool, id, endpoint).await;
        vehicle.go_online().await;
        vehicle
    }

    /// The manifests of every segment in the spool, acknowledged or not, oldest first.
    pub fn manifests(&self) -> Vec<SegmentManifest> {
        let spool = self.spool.lock().unwrap();
        spool.segments().map(|s| s.manifest.clone()).collect()
    }

    /// The ids of the segments not yet acknowledged, oldest first.
    pub fn pending(&self) -> Vec<String> {
        let spool = self.spool.lock().unwrap();
        spool
            .pending()
            .map(|s| s.manifest.segment_id.clone())
            .collect()
    }

    /// The upload service's counters: (chunks served, bytes served, acknowledgements).
    pub fn served(&self) -> (u64, u64, u64) {
        let c = &self.upload.counters;
        (
            c.chunks_served.load(Ordering::Relaxed),
            c.bytes_served.load(Ordering::Relaxed),
            c.acks.load(Ordering::Relaxed),
        )
    }

    /// Stops serving, then closes the session.
    pub async fn stop(self) {
        let Self {
            upload,
            session,
            alive,
            ..
        } = self;
        drop(upload);
        session.close().await.unwrap();
        drop(alive);
    }
}

/// The hub's ingest running on a task of its own, as `rr-hub` runs it, until
/// [`RunningIngest::stop`].
pub struct RunningIngest {
    stop: tokio::sync::watch::Sender<bool>,
    task: tokio::task::JoinHandle<Result<IngestStats, IngestError>>,
}

impl RunningIngest {
    /// Runs (a handle to) `ingest` on a new task.
    pub fn spawn(ingest: &Ingest) -> Self {
        let (stop, stop_rx) = tokio::sync::watch::channel(false);
        let ingest = ingest.clone();
        let task = tokio::spawn(async move { ingest.run(stop_rx).await });
        Self { stop, task }
    }

    /// Whether the ingest's run has ended.
    pub fn is_finished(&self) -> bool {
        self.task.is_finished()
    }

    /// Asks the ingest to stop, which it must do within 10 s and without an error; its final
    /// counters.
    pub async fn stop(self) -> IngestStats {
        self.stop.send(true).unwrap();
        tokio::time::timeout(Duration::from_secs(10), self.task)
            .await
            .expect("the ingest stops within 10 s")
            .unwrap()
            .unwrap()
    }
}

// ---------------------------------------------------------------------------------------------
// A simulated drive with X-Racer's maps, spooled, stored and catalogued.

/// A short simulated drive (`rr_tests::record_small_drive`: oak savanna world `seed`, 64 x 48
/// images) in `dir/drive.mcap`, and X-Racer's cpu-preset maps of it, as `vehicle` ran X-Racer,
/// in `dir/xracer.mcap`.
pub fn drive_with_maps(dir: &Path, seed: u64, seconds: f64, vehicle: &str) -> (PathBuf, PathBuf) {
    let (sensors, maps) = (dir.join("drive.mcap"), dir.join("xracer.mcap"));
    rr_tests::record_small_drive(&sensors, seed, seconds).unwrap();
    let config = xracer::XRacerConfig::cpu();
    xracer::recording::run_recording(&sensors, &maps, config, "cpu", vehicle, |_| {}).unwrap();
    (sensors, maps)
}

/// Every message of `recordings` in log-time order, as one vehicle's spool receives them.
pub fn merged_messages(recordings: &[&Path]) -> Vec<RecordedMessage> {
    let mut all = Vec::new();
    for p in recordings {
        let r = RecordingReader::open(p).unwrap();
        all.extend(r.messages().map(Result::unwrap));
    }
    all.sort_by_key(|m| m.log_time_ns);
    all
}

/// A [`drive_with_maps`] in `dir` (X-Racer run as `config`'s vehicle), its sensors and maps
/// merged in log-time order and spooled with `config`, the open segment finalised; and the
/// merged messages.
pub fn spooled_drive(
    dir: &Path,
    seed: u64,
    seconds: f64,
    config: SpoolConfig,
) -> (Spooler, Vec<RecordedMessage>) {
    let (sensors, maps) = drive_with_maps(dir, seed, seconds, &config.vehicle_id);
    let all = merged_messages(&[&sensors, &maps]);
    (spool_messages(config, &all), all)
}

/// A spool with `config` holding `messages` as recorded, the open segment finalised.
pub fn spool_messages(config: SpoolConfig, messages: &[RecordedMessage]) -> Spooler {
    let (mut spool, _) = Spooler::open(config).unwrap();
    for m in messages {
        spool
            .write_raw(&m.topic, &m.schema_name, m.log_time_ns, &m.data)
            .unwrap();
    }
    spool.finalise_open().unwrap();
    spool
}

/// The hub's segment store and catalogue in its data directory `data`.
pub fn open_store_and_catalogue(data: &Path) -> (Arc<Store>, Arc<Catalogue>) {
    let (store, _) = Store::open(data).unwrap();
    let catalogue = Catalogue::open(data.join(CATALOGUE_DIR)).unwrap();
    (Arc::new(store), Arc::new(catalogue))
}

/// Stores every pending segment of `spool` as the ingest does (open the part, append the
/// bytes, verify and commit: each must be stored), under the vehicle its manifest names, then
/// catalogues it as received at `received_ms` (each must be a new record). Returns how many.
pub fn ingest_pending(
    spool: &Spooler,
    store: &Store,
    catalogue: &Catalogue,
    received_ms: u64,
) -> usize {
    let mut n = 0;
    for s in spool.pending() {
        let m = &s.manifest;
        let bytes = std::fs::read(&s.path).unwrap();
        let mut part = store
            .open_part(&m.vehicle_id, &m.segment_id, m.size_bytes)
            .unwrap();
        part.append(&bytes).unwrap();
        drop(part);
        assert!(matches!(
            store.store_part(&m.vehicle_id, m).unwrap(),
            PartVerdict::Stored(_)
        ));
        assert!(
            catalogue
                .record_segment(&SegmentRecord::from_manifest(m, received_ms))
                .unwrap()
        );
        n += 1;
    }
    n
}

/// The `cpu` model on 64 x 48 images with narrow channels: a real, loadable network that
/// predicts fast, for tests whose checks do not depend on the model's width.
pub fn narrow_cpu_model() -> roadrunner::config::ModelConfig {
    let mut cfg = roadrunner::config::ModelConfig::cpu();
    cfg.image_width = 64;
    cfg.image_height = 48;
    cfg.lss_up_channels = 16;
    cfg.image_channels = 8;
    cfg.pillars.pfn_channels = 8;
    cfg.pillars.block_channels = [8, 16, 16];
    cfg.pillars.block_layers = [1, 1, 1];
    cfg.pillars.up_channels = 8;
    cfg.decoder.channels = [8, 16, 16];
    cfg.decoder.up_channels = [16, 8];
    cfg
}
