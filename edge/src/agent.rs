//! The agent's run loop: sensor input (a replayed recording or Zenoh subscriptions), validation
//! with counted rejections, the perception thread (X-Racer), the spool thread and the publishers.
//!
//! Threads and why: the input never waits on the disk (the spool has its own thread and queue)
//! nor on the network (publishers drop on congestion); perception has its own thread so a slow
//! map update delays neither input nor spooling. A replay applies backpressure (it waits for
//! the slowest consumer, so nothing is dropped); live input never blocks Zenoh's threads and
//! counts what it has to drop.

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gridmap::recording::{RecordedMessage, RecordingReader};
use prost::{Message, Name};
use rr_proto::foxglove;
use rr_proto::roadrunner::v1 as pb;
use xracer::{XRacer, XRacerConfig};
use zenoh::Wait;

use crate::config::EdgeConfig;
use crate::frames::{AssembledFrame, AssemblyStats, FrameAssembler};
use crate::rollout::{AssignmentStats, Follower, FollowerCounters};
use crate::shadow::{
    CandidateFrame, Disagreement, FramePeriod, ModelFrame, Reference, ShadowBudget, ShadowDecision,
    ShadowReporter, ShadowSettings, ShadowStats,
};
use crate::spool::{OpenReport, SpoolError, SpoolStats, Spooler};
use crate::transport::{MapPublishers, Transport, TransportError};
use crate::upload::{AckRequest, AckSink, SharedView, UploadService, UploadView};
use roadrunner::model::StageTimes;
use roadrunner::predictor::Predictor;

/// Topic under which the agent spools X-Racer's maps (as `rr-xracer run` records them).
pub const XRACER_MAP_TOPIC: &str = xracer::recording::MAP_TOPIC;

/// Topic under which the agent spools the production model's maps.
pub const ROADRUNNER_MAP_TOPIC: &str = "/roadrunner/map";

/// Layers of the compact maps on `.../map`.
pub const COMPACT_LAYERS: [&str; 2] = ["elevation", "traversability"];

/// Errors that stop the agent (everything else is counted and reported while it keeps running).
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The spool cannot be opened.
    #[error(transparent)]
    Spool(#[from] SpoolError),
    /// The transport cannot be opened.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The replayed recording cannot be read.
    #[error("cannot replay `{path}`: {message}")]
    Replay {
        /// The recording.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// X-Racer refused its configuration.
    #[error("X-Racer: {0}")]
    XRacer(String),
    /// A thread of the agent died.
    #[error("the agent's {0} thread panicked")]
    Thread(&'static str),
}

/// How fast a replay runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ReplaySpeed {
    /// As fast as the agent can take it.
    Max,
    /// This many times real time (1.0: real time).
    Factor(f64),
}

impl std::str::FromStr for ReplaySpeed {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "max" => Ok(Self::Max),
            "realtime" => Ok(Self::Factor(1.0)),
            other => match other.parse::<f64>() {
                Ok(f) if f.is_finite() && f > 0.0 => Ok(Self::Factor(f)),
                _ => Err(format!(
                    "`{other}`: use `max`, `realtime` or a factor above 0 such as 2.0"
                )),
            },
        }
    }
}

/// Where sensor data comes from for one run.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// A recording, replayed.
    Replay {
        /// The recording.
        path: PathBuf,
        /// How fast.
        speed: ReplaySpeed,
    },
    /// The vehicle's sensor topics over Zenoh, until the agent is stopped.
    Zenoh,
    /// No sensor input: the agent only serves the spool to the hub (a parked vehicle).
    Idle,
}

/// Why messages were rejected or dropped, by reason; shared by the threads.
#[derive(Debug, Default)]
pub struct Counters {
    /// Messages received.
    pub received: AtomicU64,
    /// Rejections and drops by reason.
    reasons: Mutex<BTreeMap<String, u64>>,
    /// X-Racer maps published.
    pub maps_published: AtomicU64,
    /// Publications that failed (network).
    pub publish_errors: AtomicU64,
    /// RoadRunner maps made.
    pub roadrunner_maps: AtomicU64,
    /// Frame-to-publish latencies of the RoadRunner maps, ms (the newest 100,000).
    latencies_ms: Mutex<VecDeque<f32>>,
}

impl Counters {
    /// Counts one rejection or drop under `reason`; the first of each reason is logged.
    pub fn reject(&self, reason: &str, detail: &str) {
        let mut r = self
            .reasons
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let n = r.entry(reason.to_string()).or_insert(0);
        *n += 1;
        if *n == 1 || n.is_power_of_two() {
            tracing::warn!(reason, count = *n, "rejected: {detail}");
        }
    }

    fn record_latency(&self, ms: f32) {
        let mut l = self
            .latencies_ms
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if l.len() >= 100_000 {
            l.pop_front();
        }
        l.push_back(ms);
    }

    /// The frame-to-publish latencies recorded so far, ms.
    pub fn latencies_ms(&self) -> Vec<f32> {
        self.latencies_ms
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .iter()
            .copied()
            .collect()
    }

    /// The counts by reason.
    pub fn reasons(&self) -> BTreeMap<String, u64> {
        self.reasons
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }
}

/// What a run did, printed by `rr-edge run` at the end.
#[derive(Debug, Clone, Default)]
pub struct RunReport {
    /// What opening the spool found and repaired.
    pub spool_open: OpenReport,
    /// Messages received.
    pub received: u64,
    /// Rejections and drops by reason.
    pub rejected: BTreeMap<String, u64>,
    /// X-Racer maps made.
    pub xracer_maps: u64,
    /// Maps published.
    pub maps_published: u64,
    /// Failed publications.
    pub publish_errors: u64,
    /// The spool's counters at the end.
    pub spool: SpoolStats,
    /// Segment chunks served to the hub.
    pub upload_chunks: u64,
    /// Bytes served to the hub.
    pub upload_bytes: u64,
    /// Acknowledgements recorded.
    pub upload_acks: u64,
    /// Finalised segments still unacknowledged at the end.
    pub upload_pending: u64,
    /// The production model at the end of the run (version and weights sha256), if one ran.
    pub model: Option<(String, String)>,
    /// The candidate shadowed at the end of the run, if any.
    pub candidate: Option<String>,
    /// Model switches made while running (production and candidate), in order.
    pub switches: Vec<ModelSwitch>,
    /// Shadow mode's counters.
    pub shadow: ShadowStats,
    /// The assignment follower's counters (zero when it did not run).
    pub assignments: AssignmentStats,
    /// RoadRunner maps made.
    pub roadrunner_maps: u64,
    /// What the frame assembler did.
    pub frames: AssemblyStats,
    /// Frame-to-publish latency of the RoadRunner maps, ms: 50th and 99th percentile.
    pub latency_p50_ms: f64,
    /// See `latency_p50_ms`.
    pub latency_p99_ms: f64,
    /// Mean network time per stage, ms.
    pub stage_ms: StageTimes,
    /// X-Racer's input counters.
    pub xracer_stats: xracer::InputStats,
    /// Wall time of the run, seconds.
    pub wall_s: f64,
}

enum SpoolCommand {
    Message(RecordedMessage),
    /// Messages the input had to drop before they reached the spool queue.
    Dropped {
        start_ns: u64,
        end_ns: u64,
        count: u64,
    },
    /// The hub's acknowledgement of a segment.
    Ack(AckRequest),
    /// A shadow disagreement's clip, in the spool's log time: its segments go to the hub first.
    MarkClip {
        start_ns: u64,
        end_ns: u64,
        reason: String,
    },
    /// Finalise the open segment now (the input ended), so the hub can take it.
    Finalise(tokio::sync::oneshot::Sender<()>),
}

/// Fan-out of validated messages to the spool and perception threads.
struct Dispatcher {
    spool_tx: SyncSender<SpoolCommand>,
    perception_tx: SyncSender<RecordedMessage>,
    /// The RoadRunner thread's queue, when a model runs.
    roadrunner_tx: Option<SyncSender<(RecordedMessage, Instant)>>,
    counters: Arc<Counters>,
    max_bytes: u64,
    exclude: Vec<String>,
    /// Spool queue overflow not yet reported to the spool: (first, last, count).
    spool_overflow: Mutex<Option<(u64, u64, u64)>>,
    /// The configured sensors' topics and when each last delivered a message.
    last_seen: Arc<LastSeen>,
}

/// The configured sensors' topics, each with when it last delivered a message.
type LastSeen = Mutex<Vec<(String, Option<Instant>)>>;

/// The sensor message types the agent knows how to check, and the check.
fn check_message(schema: &str, data: &[u8]) -> Result<(), String> {
    let r = match schema {
        s if s == foxglove::PointCloud::full_name() => {
            foxglove::PointCloud::decode(data).map(|c| {
                let stride = c.point_stride as usize;
                if stride == 0 || c.data.len() % stride != 0 {
                    Err(format!(
                        "point cloud of {} bytes with point stride {stride}",
                        c.data.len()
                    ))
                } else {
                    Ok(())
                }
            })
        }
        s if s == foxglove::CompressedImage::full_name() => {
            foxglove::CompressedImage::decode(data).map(|img| {
                let format = img.format.to_ascii_lowercase();
                if format.contains("jpeg") || format.contains("jpg") {
                    // The headers only (cheap): a body that does not decode is caught, and
                    // counted, when the frame is assembled.
                    let mut d = jpeg_decoder::Decoder::new(img.data.as_slice());
                    d.read_info().map_err(|e| {
                        format!(
                            "image `{}` ({} bytes, format `{}`) is not a decodable JPEG: {e}",
                            img.frame_id,
                            img.data.len(),
                            img.format
                        )
                    })
                } else if format.contains("png") && !img.data.starts_with(b"\x89PNG\r\n\x1a\n") {
                    Err(format!(
                        "image `{}` ({} bytes) says PNG but has no PNG signature",
                        img.frame_id,
                        img.data.len()
                    ))
                } else {
                    Ok(())
                }
            })
        }
        s if s == foxglove::CameraCalibration::full_name() => {
            foxglove::CameraCalibration::decode(data).map(|_| Ok(()))
        }
        s if s == foxglove::FrameTransform::full_name() => {
            foxglove::FrameTransform::decode(data).map(|_| Ok(()))
        }
        s if s == pb::Odometry::full_name() => pb::Odometry::decode(data).map(|_| Ok(())),
        s if s == pb::MapSet::full_name() => pb::MapSet::decode(data).map(|_| Ok(())),
        other => {
            return if rr_proto::descriptor_set_for(other).is_ok() {
                Ok(())
            } else {
                Err(format!("unknown message type `{other}`"))
            };
        }
    };
    match r {
        Ok(inner) => inner,
        Err(e) => Err(format!("malformed {schema}: {e}")),
    }
}

impl Dispatcher {
    /// Checks `msg` and hands it on; `block` waits for room (replay), otherwise a full queue
    /// drops the message and counts it (live input).
    fn dispatch(&self, msg: RecordedMessage, block: bool) -> bool {
        self.counters.received.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut seen) = self.last_seen.lock()
            && let Some(e) = seen.iter_mut().find(|(t, _)| *t == *msg.topic)
        {
            e.1 = Some(Instant::now());
        }
        if msg.data.len() as u64 > self.max_bytes {
            self.counters.reject(
                "oversize",
                &format!(
                    "{} bytes on `{}`, more than sensors.max_message_bytes = {}",
                    msg.data.len(),
                    msg.topic,
                    self.max_bytes
                ),
            );
            return true;
        }
        if let Err(e) = check_message(&msg.schema_name, &msg.data) {
            let reason = if e.starts_with("unknown") {
                "unknown_type"
            } else {
                "malformed"
            };
            self.counters
                .reject(reason, &format!("on `{}`: {e}", msg.topic));
            return true;
        }
        let spool = !self
            .exclude
            .iter()
            .any(|p| msg.topic.starts_with(p.as_str()));
        let for_perception = msg.topic.starts_with("/lidar/")
            || msg.topic.starts_with("/camera/")
            || &*msg.topic == "/odom"
            || &*msg.topic == "/tf_static"
            || &*msg.topic == XRACER_MAP_TOPIC;
        let t = msg.log_time_ns;
        if for_perception {
            if spool && !self.send_spool(SpoolCommand::Message(msg.clone()), t, block) {
                return false;
            }
            if let Some(rr) = &self.roadrunner_tx {
                let item = (msg.clone(), Instant::now());
                if block {
                    if rr.send(item).is_err() {
                        return false;
                    }
                } else if let Err(TrySendError::Full((m, _))) = rr.try_send(item) {
                    self.counters.reject(
                        "roadrunner_backlog",
                        &format!("the network is behind; `{}` skipped", m.topic),
                    );
                }
            }
            if block {
                if self.perception_tx.send(msg).is_err() {
                    return false;
                }
            } else if let Err(TrySendError::Full(m)) = self.perception_tx.try_send(msg) {
                self.counters.reject(
                    "perception_backlog",
                    &format!("perception is behind; `{}` skipped", m.topic),
                );
            }
        } else if spool && !self.send_spool(SpoolCommand::Message(msg), t, block) {
            return false;
        }
        true
    }

    fn send_spool(&self, cmd: SpoolCommand, t: u64, block: bool) -> bool {
        if block {
            return self.spool_tx.send(cmd).is_ok();
        }
        let mut overflow = self
            .spool_overflow
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some((start_ns, end_ns, count)) = *overflow {
            match self.spool_tx.try_send(SpoolCommand::Dropped {
                start_ns,
                end_ns,
                count,
            }) {
                Ok(()) => *overflow = None,
                Err(TrySendError::Full(_)) => {
                    *overflow = Some((start_ns, t, count + 1));
                    return true;
                }
                Err(TrySendError::Disconnected(_)) => return false,
            }
        }
        match self.spool_tx.try_send(cmd) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) => {
                self.counters.reject(
                    "spool_backlog",
                    "the spool is behind; message recorded as a gap",
                );
                *overflow = Some(overflow.map_or((t, t, 1), |(s, _, n)| (s, t, n + 1)));
                true
            }
            Err(TrySendError::Disconnected(_)) => false,
        }
    }
}

/// The spool thread: writes everything it receives, says loudly when the disk fails and keeps
/// going (the spool records the gap).
fn spool_thread(
    mut spool: Spooler,
    rx: Receiver<SpoolCommand>,
    stats: Arc<Mutex<SpoolStats>>,
    view: SharedView,
) -> SpoolStats {
    let mut errors = 0u64;
    let shape = |s: &SpoolStats| (s.segments_finalised, s.segments_evicted, s.pending_segments);
    let mut last_shape = None;
    let refresh = |spool: &Spooler, last: &mut Option<(u64, u64, u64)>, force: bool| {
        let now = shape(&spool.stats());
        if force || *last != Some(now) {
            *last = Some(now);
            if let Ok(mut v) = view.lock() {
                *v = UploadView::of(spool);
            }
        }
    };
    refresh(&spool, &mut last_shape, true);
    for cmd in rx {
        let result = match cmd {
            SpoolCommand::Ack(req) => {
                let r = crate::upload::apply_ack(&mut spool, &req.segment_id, &req.sha256);
                refresh(&spool, &mut last_shape, true);
                let _ = req.reply.send(r);
                Ok(())
            }
            SpoolCommand::Finalise(done) => {
                let r = spool.finalise_open().map(|_| ());
                refresh(&spool, &mut last_shape, true);
                let _ = done.send(());
                r
            }
            SpoolCommand::MarkClip {
                start_ns,
                end_ns,
                reason,
            } => {
                // Marking changes the order, not the shape the refresh below watches.
                let r = spool.mark_clip(start_ns, end_ns, &reason);
                refresh(&spool, &mut last_shape, true);
                r
            }
            SpoolCommand::Message(m) => spool
                .write_raw(&m.topic, &m.schema_name, m.log_time_ns, &m.data)
                .map(|_| ()),
            SpoolCommand::Dropped {
                start_ns,
                end_ns,
                count,
            } => {
                spool.record_gap(start_ns, end_ns, count, "the spool queue was full");
                Ok(())
            }
        };
        if let Err(e) = result {
            errors += 1;
            if errors == 1 || errors.is_power_of_two() {
                tracing::error!(errors, "SPOOL WRITE FAILED, data is being lost: {e}");
            }
        }
        if let Ok(mut s) = stats.lock() {
            *s = spool.stats();
        }
        refresh(&spool, &mut last_shape, false);
    }
    if let Err(e) = spool.finalise_open() {
        tracing::error!("spool: the last segment could not be finalised: {e}");
    }
    spool.stats()
}

/// The compact form of an X-Racer map set: what a planner needs, elevation (cm, i16) and
/// traversability (u8), 3 bytes a cell (48 KiB at the cpu preset: one Zenoh message without
/// fragmentation). The spool keeps every layer.
fn compact_map_set(set: &pb::MapSet) -> pb::MapSet {
    pb::MapSet {
        layers: set
            .layers
            .iter()
            .filter(|l| COMPACT_LAYERS.contains(&l.name.as_str()))
            .cloned()
            .collect(),
        ..set.clone()
    }
}

/// Encoded maps for both publishers of a stack.
fn publish_maps(
    pubs: &MapPublishers,
    map_set: &pb::MapSet,
    grid: impl FnOnce() -> Vec<u8>,
    counters: &Counters,
) {
    if let Some(p) = &pubs.compact {
        match p.put(map_set.encode_to_vec()).wait() {
            Ok(()) => {
                counters.maps_published.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                counters.publish_errors.fetch_add(1, Ordering::Relaxed);
                tracing::debug!("publish failed: {e}");
            }
        }
    }
    if let Some(p) = &pubs.grid {
        if p.put(grid()).wait().is_err() {
            counters.publish_errors.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Hands X-Racer's newest map to the RoadRunner thread (shadow mode's reference).
fn share_latest(latest: &LatestXRacer, map: gridmap::GridMap) {
    if let Ok(mut l) = latest.lock() {
        *l = Some(Arc::new(map));
    }
}

struct PerceptionOutput {
    maps: u64,
    stats: xracer::InputStats,
}

/// The perception thread: X-Racer over the sensor stream, a map per complete LiDAR sweep at up
/// to 10 Hz, published and spooled.
fn perception_thread(
    xr: Option<XRacer>,
    rx: Receiver<RecordedMessage>,
    transport: Arc<Transport>,
    spool_tx: SyncSender<SpoolCommand>,
    (vehicle_id, layout_lidars): (String, usize),
    counters: Arc<Counters>,
    latest: LatestXRacer,
) -> PerceptionOutput {
    let Some(mut xr) = xr else {
        return external_xracer(rx, &transport, &counters, &latest);
    };
    let period_ns = 100_000_000u64;
    let mut last_map: Option<u64> = None;
    let mut pending: Option<(u64, usize)> = None;
    let mut lidars: std::collections::BTreeSet<String> = Default::default();
    let mut maps = 0u64;
    // A map is spooled at the log time of the input that completed it: the spool's clock is the
    // input's (arrival time when live, the recording's when replayed), whatever the sensors'
    // own stamps say, so segments rotate and span time consistently.
    let emit = |xr: &mut XRacer, stamp: u64, log_ns: u64, maps: &mut u64| match xr.maps(stamp) {
        Ok(m) => {
            *maps += 1;
            let set = m.to_map_set(&vehicle_id, "rr-edge");
            publish_maps(
                &transport.xracer,
                &compact_map_set(&set),
                || m.map.to_grid(xracer::ODOM_FRAME).encode_to_vec(),
                &counters,
            );
            let msg = RecordedMessage {
                topic: XRACER_MAP_TOPIC.into(),
                schema_name: pb::MapSet::full_name().into(),
                message_encoding: gridmap::recording::PROTOBUF_ENCODING.into(),
                log_time_ns: log_ns,
                publish_time_ns: log_ns,
                sequence: 0,
                data: set.encode_to_vec(),
            };
            let _ = spool_tx.try_send(SpoolCommand::Message(msg));
            share_latest(&latest, m.map);
        }
        Err(e) => tracing::debug!("no X-Racer map at {stamp}: {e}"),
    };
    for m in rx {
        if &*m.topic == XRACER_MAP_TOPIC {
            // Our own X-Racer runs; a map from elsewhere is spooled as it came, not republished.
            continue;
        }
        let is_cloud = m.topic.starts_with("/lidar/");
        if is_cloud {
            lidars.insert(m.topic.to_string());
        }
        match xracer::recording::feed(&mut xr, &m) {
            Ok(Some(stamp)) => {
                let count = match pending {
                    Some((p, n)) if p == stamp => n + 1,
                    Some((p, _)) => {
                        // A later sweep began before the earlier one was complete.
                        if last_map.is_none_or(|l| p >= l + period_ns * 9 / 10) {
                            emit(&mut xr, p, m.log_time_ns, &mut maps);
                            last_map = Some(p);
                        }
                        1
                    }
                    None => 1,
                };
                pending = Some((stamp, count));
                // A sweep is complete when every LiDAR of the layout (or, without one, every
                // LiDAR seen so far) has delivered it.
                let expected = if layout_lidars > 0 {
                    layout_lidars
                } else {
                    lidars.len()
                };
                if count >= expected {
                    if last_map.is_none_or(|l| stamp >= l + period_ns * 9 / 10) {
                        emit(&mut xr, stamp, m.log_time_ns, &mut maps);
                        last_map = Some(stamp);
                    }
                    pending = None;
                }
            }
            Ok(None) => {}
            Err(e) => counters.reject("malformed", &format!("on `{}`: {e}", m.topic)),
        }
    }
    PerceptionOutput {
        maps,
        stats: xr.stats().clone(),
    }
}

/// The production model as the agent runs it.
pub struct ProductionModel {
    /// The loaded network.
    pub predictor: Predictor,
    /// Its version: the registry's when the slot names one, else the weights' short hash.
    pub version: String,
}

impl std::fmt::Debug for ProductionModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ProductionModel")
            .field("version", &self.version)
            .finish_non_exhaustive()
    }
}

/// The production slot of a model slot directory: `<slot_dir>/production`, a model artifact
/// directory (or a link to one of the A/B slots).
pub fn production_slot(slot_dir: &std::path::Path) -> PathBuf {
    slot_dir.join("production")
}

/// Loads the model in `dir` (its hash verified) on the configured device; the version comes
/// from a `version` file beside the weights when the registry wrote one.
pub fn load_model(dir: &std::path::Path, device: &str) -> Result<ProductionModel, String> {
    let device = match device {
        "cuda" if tch::Cuda::is_available() => tch::Device::Cuda(0),
        "cuda" => {
            tracing::warn!("model.device = \"cuda\" but no CUDA device is visible: using the CPU");
            tch::Device::Cpu
        }
        _ => tch::Device::Cpu,
    };
    let predictor = Predictor::load(dir, device).map_err(|e| e.to_string())?;
    let version = std::fs::read_to_string(dir.join("version"))
        .ok()
        .map(|v| v.trim().to_string())
        .filter(|v| crate::keys::valid_id(v))
        .unwrap_or_else(|| {
            let sha = &predictor.manifest().weights_sha256;
            format!("sha-{}", &sha[..sha.len().min(12)])
        });
    Ok(ProductionModel { predictor, version })
}

struct RoadRunnerOutput {
    frames: AssemblyStats,
    stage_sum: StageTimes,
    predicted: u64,
    shadow: ShadowStats,
}

/// A model for the RoadRunner thread, swapped in between frames.
pub(crate) enum ModelUpdate {
    /// Run this model as production from the next frame on.
    Production(Box<ProductionModel>),
    /// Shadow this candidate from the next frame on (`None`: stop shadowing).
    Candidate(Option<Box<ProductionModel>>),
}

/// Which model a switch concerns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelRole {
    /// The model whose maps are published.
    Production,
    /// The model run in shadow mode.
    Candidate,
}

/// A model switch the RoadRunner thread made while running.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSwitch {
    /// Production or candidate.
    pub role: ModelRole,
    /// The version before (`None`: none ran).
    pub from: Option<String>,
    /// The version after (`None`: none runs).
    pub to: Option<String>,
    /// RoadRunner maps made before the switch.
    pub after_maps: u64,
}

/// What the RoadRunner thread runs now, shared with the status task and the run report.
#[derive(Debug, Clone, Default)]
struct LiveModels {
    /// Production's version and weights sha256.
    production: Option<(String, String)>,
    /// The candidate's version.
    candidate: Option<String>,
    /// The newest shadow report.
    last_report: Option<pb::ShadowReport>,
    /// Switches made so far.
    switches: Vec<ModelSwitch>,
}

type SharedLive = Arc<Mutex<LiveModels>>;

/// The newest X-Racer map, from the perception thread to the RoadRunner thread.
type LatestXRacer = Arc<Mutex<Option<Arc<gridmap::GridMap>>>>;

/// Loads `dir` as [`load_model`] does and checks that the vehicle has the model's cameras
/// (`cameras`, empty: no check).
pub fn load_checked(
    dir: &std::path::Path,
    device: &str,
    cameras: &[String],
) -> Result<ProductionModel, String> {
    let m = load_model(dir, device)?;
    let missing: Vec<&String> = m
        .predictor
        .manifest()
        .config
        .cameras
        .iter()
        .filter(|c| !cameras.is_empty() && !cameras.contains(c))
        .collect();
    if missing.is_empty() {
        Ok(m)
    } else {
        Err(format!(
            "the model needs camera(s) {missing:?}, which sensors.cameras ({cameras:?}) does not have"
        ))
    }
}

/// What the RoadRunner thread works with.
struct RoadRunnerContext {
    xracer_config: XRacerConfig,
    rx: Receiver<(RecordedMessage, Instant)>,
    updates: Receiver<ModelUpdate>,
    transport: Arc<Transport>,
    spool_tx: SyncSender<SpoolCommand>,
    vehicle_id: String,
    counters: Arc<Counters>,
    live: SharedLive,
    latest_xracer: LatestXRacer,
    shadow: ShadowSettings,
}

/// The production model with the source its maps carry.
struct Running {
    model: ProductionModel,
    source: pb::map_source::Kind,
}

/// The shadow candidate with its own prior (its previous prediction).
struct Candidate {
    model: ProductionModel,
    prior: Option<gridmap::GridMap>,
}

/// What an assembler is built for: cameras (sorted), rows, columns, resolution and elevation
/// scale of the model it feeds.
type AssemblerKey = (Vec<String>, usize, usize, u64, u32);

fn assembler_key(m: &ProductionModel) -> AssemblerKey {
    let c = &m.predictor.manifest().config;
    let mut cameras = c.cameras.clone();
    cameras.sort();
    (
        cameras,
        c.grid_rows.max(1) as usize,
        c.grid_cols.max(1) as usize,
        c.resolution_m.to_bits(),
        (c.elevation_scale as f32).to_bits(),
    )
}

/// The messages an assembler needs once (extrinsics, calibrations), kept so that one built
/// later (a model arrived, or one with another grid) starts with them.
#[derive(Default)]
struct StaticInputs {
    tf_static: Vec<RecordedMessage>,
    calibrations: BTreeMap<String, RecordedMessage>,
}

impl StaticInputs {
    /// Most `/tf_static` messages kept (a vehicle has a handful of sensors).
    const MAX_TF: usize = 256;

    fn note(&mut self, m: &RecordedMessage) {
        if &*m.topic == "/tf_static" {
            if self.tf_static.len() < Self::MAX_TF
                && !self.tf_static.iter().any(|t| t.data == m.data)
            {
                self.tf_static.push(m.clone());
            }
        } else if m.topic.starts_with("/camera/") && m.topic.ends_with("/calibration") {
            self.calibrations.insert(m.topic.to_string(), m.clone());
        }
    }
}

/// The RoadRunner thread's state between messages.
struct RoadRunnerState {
    production: Option<Running>,
    candidate: Option<Candidate>,
    asm: Option<(AssemblerKey, FrameAssembler)>,
    statics: StaticInputs,
    /// Counters of assemblers replaced by a rebuild.
    frames_before: AssemblyStats,
    /// When the due frame became due (its newest image reached the agent).
    due_since: Option<Instant>,
    now_log: u64,
    ended: bool,
    reporter: ShadowReporter,
    /// Disagreement clips the spool queue had no room for yet, oldest first.
    clips_to_mark: VecDeque<SpoolCommand>,
    budget: ShadowBudget,
    /// When frames become due, for the time left before the next one.
    frame_period: FramePeriod,
    clock: Instant,
    stage_sum: StageTimes,
    predicted: u64,
}

fn add_stats(a: &mut AssemblyStats, b: &AssemblyStats) {
    a.frames += b.frames;
    a.skipped += b.skipped;
    a.held_pose += b.held_pose;
    a.incomplete += b.incomplete;
    a.bad_images += b.bad_images;
}

impl RoadRunnerState {
    fn new(ctx: &RoadRunnerContext) -> Self {
        Self {
            production: None,
            candidate: None,
            asm: None,
            statics: StaticInputs::default(),
            frames_before: AssemblyStats::default(),
            due_since: None,
            now_log: 0,
            ended: false,
            reporter: ShadowReporter::new(&ctx.vehicle_id, &ctx.shadow),
            clips_to_mark: VecDeque::new(),
            budget: ShadowBudget::with_delay(ctx.shadow.max_load, ctx.shadow.max_delay_s),
            frame_period: FramePeriod::default(),
            clock: Instant::now(),
            stage_sum: StageTimes::default(),
            predicted: 0,
        }
    }

    /// The model frames are assembled for: production, else the candidate.
    fn primary(&self) -> Option<&ProductionModel> {
        self.production
            .as_ref()
            .map(|p| &p.model)
            .or(self.candidate.as_ref().map(|c| &c.model))
    }

    /// Builds the assembler for the primary model when there is none or it was built for
    /// another layout, seeded with the static inputs seen so far.
    fn ensure_assembler(&mut self, ctx: &RoadRunnerContext) {
        if self.primary().is_none() {
            if let Some((_, old)) = self.asm.take() {
                add_stats(&mut self.frames_before, &old.stats());
            }
            return;
        }
        let Some(model) = self.primary() else {
            return;
        };
        let key = assembler_key(model);
        if self.asm.as_ref().is_some_and(|(k, _)| *k == key) {
            return;
        }
        let cfg = model.predictor.manifest().config.clone();
        let mut asm = FrameAssembler::new(
            &cfg.cameras,
            cfg.grid_rows.max(1) as usize,
            cfg.grid_cols.max(1) as usize,
            cfg.resolution_m,
            cfg.elevation_scale as f32,
            &ctx.xracer_config,
        );
        for m in self
            .statics
            .tf_static
            .iter()
            .chain(self.statics.calibrations.values())
        {
            let _ = asm.feed(m);
        }
        if let Some((_, old)) = self.asm.replace((key, asm)) {
            add_stats(&mut self.frames_before, &old.stats());
        }
        self.due_since = None;
    }

    fn feed(&mut self, ctx: &RoadRunnerContext, m: &RecordedMessage, arrived: Instant) {
        self.now_log = m.log_time_ns;
        self.statics.note(m);
        if &*m.topic == "/odom"
            && let Ok(o) = pb::Odometry::decode(m.data.as_slice())
        {
            self.reporter.note_odometer(o.distance_travelled_m);
        }
        let Some((_, asm)) = self.asm.as_mut() else {
            return;
        };
        let was_due = asm.due_stamp();
        if let Err(e) = asm.feed(m) {
            ctx.counters.reject(
                "malformed",
                &format!("on `{}` (RoadRunner input): {e}", m.topic),
            );
        }
        if asm.due_stamp() != was_due {
            self.due_since = Some(arrived);
            self.frame_period
                .note(arrived.saturating_duration_since(self.clock).as_secs_f64());
        }
    }

    /// Feeds everything queued; notes when the input has ended.
    fn drain(&mut self, ctx: &RoadRunnerContext) {
        loop {
            match ctx.rx.try_recv() {
                Ok((m, arrived)) => self.feed(ctx, &m, arrived),
                Err(std::sync::mpsc::TryRecvError::Empty) => return,
                Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                    self.ended = true;
                    return;
                }
            }
        }
    }

    fn take_ready(&mut self, ctx: &RoadRunnerContext) -> Option<AssembledFrame> {
        let now_log = self.now_log;
        let (_, asm) = self.asm.as_mut()?;
        let bad_before = asm.stats().bad_images;
        let ready = asm.take_ready(now_log);
        let bad = asm.stats().bad_images - bad_before;
        if bad > 0 {
            ctx.counters.reject(
                "undecodable_image",
                &format!("{bad} camera image(s) of the frame at {now_log} ns do not decode; the frame runs without them"),
            );
        }
        ready
    }

    fn live(ctx: &RoadRunnerContext) -> std::sync::MutexGuard<'_, LiveModels> {
        ctx.live
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn set_production(&mut self, ctx: &RoadRunnerContext, model: ProductionModel) {
        let source = pb::map_source::Kind::Roadrunner(pb::ModelSource {
            model_version: model.version.clone(),
            artifact_sha256: model.predictor.manifest().weights_sha256.clone(),
            shadow: false,
        });
        Self::live(ctx).production = Some((
            model.version.clone(),
            model.predictor.manifest().weights_sha256.clone(),
        ));
        self.production = Some(Running { model, source });
    }

    /// Takes `model` as the candidate if its cameras are the frames' (it runs on the frames
    /// assembled for production); otherwise refuses it, counted.
    fn set_candidate(&mut self, ctx: &RoadRunnerContext, model: Option<ProductionModel>) {
        let model = model.filter(|m| match &self.production {
            Some(p) if assembler_key(&p.model).0 != assembler_key(m).0 => {
                ctx.counters.reject(
                    "shadow_refused",
                    &format!(
                        "candidate {} needs cameras {:?}, production {} runs on {:?}; not shadowed",
                        m.version,
                        m.predictor.manifest().config.cameras,
                        p.model.version,
                        p.model.predictor.manifest().config.cameras
                    ),
                );
                false
            }
            _ => true,
        });
        Self::live(ctx).candidate = model.as_ref().map(|m| m.version.clone());
        self.candidate = model.map(|model| Candidate { model, prior: None });
    }

    fn record_switch(
        &self,
        ctx: &RoadRunnerContext,
        role: ModelRole,
        from: Option<String>,
        to: Option<String>,
    ) {
        if from == to {
            return;
        }
        tracing::info!(
            ?role,
            ?from,
            ?to,
            "roadrunner: model switched between frames"
        );
        Self::live(ctx).switches.push(ModelSwitch {
            role,
            from,
            to,
            after_maps: ctx.counters.roadrunner_maps.load(Ordering::Relaxed),
        });
    }

    /// Swaps in what the follower loaded. The open report window is closed first: a report
    /// describes one production and one candidate.
    fn apply_updates(&mut self, ctx: &RoadRunnerContext) {
        while let Ok(update) = ctx.updates.try_recv() {
            if let Some(r) = self.reporter.close(0) {
                self.publish_report(ctx, r);
            }
            match update {
                ModelUpdate::Production(model) => {
                    let from = self.production.as_ref().map(|p| p.model.version.clone());
                    let to = Some(model.version.clone());
                    self.set_production(ctx, *model);
                    self.record_switch(ctx, ModelRole::Production, from, to);
                    // The running candidate must still fit the new production's frames.
                    if let Some(c) = self.candidate.take() {
                        let from = Some(c.model.version.clone());
                        self.set_candidate(ctx, Some(c.model));
                        let to = self.candidate.as_ref().map(|c| c.model.version.clone());
                        self.record_switch(ctx, ModelRole::Candidate, from, to);
                    }
                }
                ModelUpdate::Candidate(model) => {
                    let from = self.candidate.as_ref().map(|c| c.model.version.clone());
                    self.set_candidate(ctx, model.map(|m| *m));
                    let to = self.candidate.as_ref().map(|c| c.model.version.clone());
                    self.record_switch(ctx, ModelRole::Candidate, from, to);
                }
            }
            self.ensure_assembler(ctx);
        }
    }

    fn publish_report(&mut self, ctx: &RoadRunnerContext, report: pb::ShadowReport) {
        let bytes = report.encode_to_vec();
        let put = ctx
            .transport
            .session
            .put(ctx.transport.keys.shadow_report(), bytes.clone())
            .encoding(crate::transport::protobuf_encoding(
                pb::ShadowReport::full_name().as_str(),
            ))
            .wait();
        if let Err(e) = put {
            ctx.counters.publish_errors.fetch_add(1, Ordering::Relaxed);
            tracing::debug!("shadow report not published: {e}");
        }
        // Spooled at the input's clock, so the hub gets the report (and its events' clips)
        // with the segment that holds them.
        let msg = RecordedMessage {
            topic: crate::shadow::SHADOW_REPORT_TOPIC.into(),
            schema_name: pb::ShadowReport::full_name().into(),
            message_encoding: gridmap::recording::PROTOBUF_ENCODING.into(),
            log_time_ns: self.now_log,
            publish_time_ns: self.now_log,
            sequence: 0,
            data: bytes,
        };
        let _ = ctx.spool_tx.try_send(SpoolCommand::Message(msg));
        Self::live(ctx).last_report = Some(report);
    }

    /// One frame: production first (published), then the candidate if the budget allows, then
    /// both scored against X-Racer and the report window advanced.
    fn process(&mut self, ctx: &RoadRunnerContext, mut frame: AssembledFrame) {
        let stamp = frame.frame.stamp_ns;
        let pose = frame.pose;
        let arrived = self.due_since.take().unwrap_or_else(Instant::now);
        let mut production_map: Option<(gridmap::GridMap, f64)> = None;
        if let (Some(p), Some((_, asm))) = (&self.production, self.asm.as_mut()) {
            let t0 = Instant::now();
            match p.model.predictor.predict(&frame.frame) {
                Ok(pred) => {
                    let ms = t0.elapsed().as_secs_f64() * 1e3;
                    let t = &pred.times;
                    let s = &mut self.stage_sum;
                    s.prepare_ms += t.prepare_ms;
                    s.trunk_ms += t.trunk_ms;
                    s.lift_ms += t.lift_ms;
                    s.splat_ms += t.splat_ms;
                    s.lidar_ms += t.lidar_ms;
                    s.decoders_ms += t.decoders_ms;
                    s.median_ms += t.median_ms;
                    self.predicted += 1;
                    match asm.prediction_map(pose, stamp, pred.elevation, pred.traversability) {
                        Ok(map) => {
                            publish_production(ctx, &map, &p.source, self.predicted, self.now_log);
                            ctx.counters
                                .record_latency(arrived.elapsed().as_secs_f32() * 1e3);
                            production_map = Some((map, ms));
                        }
                        Err(e) => ctx.counters.reject("roadrunner_frame", &e),
                    }
                }
                Err(e) => ctx
                    .counters
                    .reject("roadrunner_frame", &format!("frame {stamp}: {e}")),
            }
        }
        // Shadow only once production's map is out, and only if no newer frame is due already
        // or before the candidate would be done with this one.
        let mut candidate_map: Option<(gridmap::GridMap, f64)> = None;
        let candidate_installed = self.candidate.is_some();
        if candidate_installed {
            self.drain(ctx);
            let newer_due = self
                .asm
                .as_ref()
                .is_some_and(|(_, a)| a.due_stamp().is_some());
            let now_s = self.clock.elapsed().as_secs_f64();
            let due_s = arrived.saturating_duration_since(self.clock).as_secs_f64();
            let next_in = self.frame_period.next_in_s(due_s, now_s);
            let decision = self.budget.decide(now_s, newer_due, next_in);
            if decision == ShadowDecision::Run {
                candidate_map = self.run_candidate(ctx, &mut frame);
            } else {
                self.reporter.skipped(decision);
            }
        }
        self.score(ctx, stamp, production_map, candidate_map);
        if let Some(r) = self.reporter.take_due(stamp) {
            self.publish_report(ctx, r);
        }
    }

    /// The candidate on `frame`, with its own prior; its map stays inside the agent.
    fn run_candidate(
        &mut self,
        ctx: &RoadRunnerContext,
        frame: &mut AssembledFrame,
    ) -> Option<(gridmap::GridMap, f64)> {
        let c = self.candidate.as_mut()?;
        let cfg = &c.model.predictor.manifest().config;
        let geometry = gridmap::GridGeometry::new(
            cfg.grid_rows.max(1) as usize,
            cfg.grid_cols.max(1) as usize,
            cfg.resolution_m,
            frame.pose,
            gridmap::MapFrame::RobotCentric,
        )
        .ok()?;
        let stamp = frame.frame.stamp_ns;
        frame.frame.prior_elevation = c.prior.as_ref().and_then(|m| {
            crate::shadow::prior_from(m, &geometry, stamp, cfg.elevation_scale as f32)
        });
        let t0 = Instant::now();
        let result = c.model.predictor.predict(&frame.frame);
        let cost = t0.elapsed();
        self.budget.spent(cost.as_secs_f64());
        let pred = match result {
            Ok(p) => p,
            Err(e) => {
                ctx.counters.reject(
                    "shadow_frame",
                    &format!("candidate {} on frame {stamp}: {e}", c.model.version),
                );
                return None;
            }
        };
        let mut map = gridmap::GridMap::new(geometry, stamp);
        let layers = map
            .add_layer_data("elevation", gridmap::LayerKind::Height, pred.elevation)
            .and_then(|()| {
                map.add_layer_data(
                    "traversability",
                    gridmap::LayerKind::Scalar,
                    pred.traversability,
                )
            });
        if let Err(e) = layers {
            ctx.counters.reject(
                "shadow_frame",
                &format!("candidate {} on frame {stamp}: {e}", c.model.version),
            );
            return None;
        }
        c.prior = Some(map.clone());
        Some((map, cost.as_secs_f64() * 1e3))
    }

    /// Both models against the newest X-Racer map of the frame's time, and against each other.
    fn score(
        &mut self,
        ctx: &RoadRunnerContext,
        stamp: u64,
        production: Option<(gridmap::GridMap, f64)>,
        candidate: Option<(gridmap::GridMap, f64)>,
    ) {
        if production.is_none() && candidate.is_none() {
            return;
        }
        let max_age = ctx.shadow.reference_max_age_ns;
        let xracer = ctx
            .latest_xracer
            .lock()
            .ok()
            .and_then(|l| l.clone())
            .filter(|x| x.timestamp_ns().abs_diff(stamp) <= max_age);
        let min_rel = ctx.shadow.min_reliability;
        let reference = |g: &gridmap::GridGeometry| {
            xracer
                .as_ref()
                .and_then(|x| Reference::on_grid(x, g, min_rel).ok())
        };
        let p_ref = production
            .as_ref()
            .and_then(|(m, _)| reference(m.geometry()));
        let c_ref = match (&candidate, &production) {
            (Some((c, _)), Some((p, _))) if c.geometry() == p.geometry() => p_ref.clone(),
            (Some((c, _)), _) => reference(c.geometry()),
            _ => None,
        };
        let versions = (
            self.production.as_ref().map(|p| p.model.version.clone()),
            self.candidate.as_ref().map(|c| c.model.version.clone()),
        );
        let p = production
            .as_ref()
            .zip(versions.0.as_deref())
            .and_then(|(x, v)| model_frame(x, v, p_ref.as_ref()));
        let c = candidate
            .as_ref()
            .zip(versions.1.as_deref())
            .and_then(|(x, v)| model_frame(x, v, c_ref.as_ref()));
        let candidate_frame = match c {
            Some(f) => CandidateFrame::Ran(f),
            None => match (&self.candidate, versions.1.as_deref()) {
                (Some(cm), Some(version)) => {
                    let cfg = &cm.model.predictor.manifest().config;
                    CandidateFrame::Skipped(crate::shadow::ModelId {
                        version,
                        rows: cfg.grid_rows.max(1) as usize,
                        cols: cfg.grid_cols.max(1) as usize,
                        resolution_m: cfg.resolution_m,
                    })
                }
                _ => CandidateFrame::None,
            },
        };
        if let Err(e) = self.reporter.frame(stamp, p, candidate_frame) {
            ctx.counters.reject("shadow_score", &e.to_string());
        }
        if let (Some((pm, _)), Some((cm, _))) = (&production, &candidate) {
            let fatal = ctx.shadow.fatal_risk;
            let d = match (pm.layer("traversability"), cm.layer("traversability")) {
                (Ok(pt), Ok(ct)) if pm.geometry() == cm.geometry() => {
                    Some(Disagreement::between(pt, ct, fatal))
                }
                (Ok(pt), _) => {
                    let moved =
                        cm.resample(pm.geometry(), gridmap::resample::Interpolation::Nearest);
                    moved
                        .layer("traversability")
                        .ok()
                        .map(|ct| Disagreement::between(pt, ct, fatal))
                }
                _ => None,
            };
            if let Some(d) = d
                && let Some(e) = self.reporter.disagreement(stamp, &d)
            {
                tracing::info!(
                    score = e.score,
                    "shadow: disagreement event at {stamp} ns: {}",
                    e.reason
                );
                self.queue_clip(stamp, &e);
            }
        }
        self.hand_off_clips(ctx, false);
    }

    /// Queues the clip of event `e` (of the frame stamped `stamp`) for the spool. The event's
    /// clip is in sensor time and segments are in log time (arrival time with Zenoh input), so
    /// the clip moves by their difference at this frame.
    fn queue_clip(&mut self, stamp: u64, e: &pb::DisagreementEvent) {
        let ns =
            |t: &Option<rr_proto::Timestamp>| t.as_ref().and_then(rr_proto::timestamp_to_nanos);
        let (Some(start), Some(end)) = (ns(&e.clip_start), ns(&e.clip_end)) else {
            return;
        };
        let shift = i128::from(self.now_log) - i128::from(stamp);
        let to_log = |t: u64| u64::try_from((i128::from(t) + shift).max(0)).unwrap_or(u64::MAX);
        self.clips_to_mark.push_back(SpoolCommand::MarkClip {
            start_ns: to_log(start),
            end_ns: to_log(end),
            reason: e.reason.clone(),
        });
    }

    /// Sends the queued clips to the spool thread. A full queue keeps them for the next frame
    /// rather than delaying production; `block` (the thread is ending) waits instead.
    fn hand_off_clips(&mut self, ctx: &RoadRunnerContext, block: bool) {
        while let Some(cmd) = self.clips_to_mark.pop_front() {
            let sent = if block {
                ctx.spool_tx.send(cmd).map_err(|_| ())
            } else {
                match ctx.spool_tx.try_send(cmd) {
                    Ok(()) => Ok(()),
                    Err(TrySendError::Full(cmd)) => {
                        self.clips_to_mark.push_front(cmd);
                        return;
                    }
                    Err(TrySendError::Disconnected(_)) => Err(()),
                }
            };
            if sent.is_err() {
                tracing::warn!(
                    left = self.clips_to_mark.len() + 1,
                    "shadow: the spool is closed; disagreement clips not marked"
                );
                self.clips_to_mark.clear();
                return;
            }
        }
    }

    fn output(&self) -> RoadRunnerOutput {
        let mut frames = self.frames_before;
        if let Some((_, asm)) = &self.asm {
            add_stats(&mut frames, &asm.stats());
        }
        RoadRunnerOutput {
            frames,
            stage_sum: self.stage_sum.clone(),
            predicted: self.predicted,
            shadow: self.reporter.stats(),
        }
    }
}

/// A model's map of a frame as the reporter takes it.
fn model_frame<'a>(
    (map, ms): &'a (gridmap::GridMap, f64),
    version: &'a str,
    reference: Option<&'a Reference>,
) -> Option<ModelFrame<'a>> {
    let g = map.geometry();
    Some(ModelFrame {
        version,
        rows: g.rows(),
        cols: g.cols(),
        resolution_m: g.resolution(),
        traversability: map.layer("traversability").ok()?,
        elevation: map.layer("elevation").ok()?,
        latency_ms: *ms,
        reference,
    })
}

/// Publishes and spools production's map of a frame.
fn publish_production(
    ctx: &RoadRunnerContext,
    map: &gridmap::GridMap,
    source: &pb::map_source::Kind,
    sequence: u64,
    now_log: u64,
) {
    let set = map.to_map_set(
        xracer::ODOM_FRAME,
        &ctx.vehicle_id,
        source.clone(),
        sequence,
        xracer::XRacerMaps::encoding,
    );
    publish_maps(
        &ctx.transport.roadrunner,
        &set,
        || map.to_grid(xracer::ODOM_FRAME).encode_to_vec(),
        &ctx.counters,
    );
    ctx.counters.roadrunner_maps.fetch_add(1, Ordering::Relaxed);
    let msg = RecordedMessage {
        topic: ROADRUNNER_MAP_TOPIC.into(),
        schema_name: pb::MapSet::full_name().into(),
        message_encoding: gridmap::recording::PROTOBUF_ENCODING.into(),
        // The input's clock (see the X-Racer maps in `perception_thread`).
        log_time_ns: now_log,
        publish_time_ns: now_log,
        sequence: 0,
        data: set.encode_to_vec(),
    };
    let _ = ctx.spool_tx.try_send(SpoolCommand::Message(msg));
}

/// The RoadRunner thread: frames from the sensor stream, production on the newest one (its
/// maps published and spooled with the model version, the prediction fed back as the next
/// prior), the candidate in shadow beside it, the models swapped between frames as the
/// follower delivers them.
fn roadrunner_thread(
    ctx: RoadRunnerContext,
    production: Option<ProductionModel>,
    candidate: Option<ProductionModel>,
) -> RoadRunnerOutput {
    let mut st = RoadRunnerState::new(&ctx);
    if let Some(p) = production {
        st.set_production(&ctx, p);
    }
    if candidate.is_some() {
        st.set_candidate(&ctx, candidate);
    }
    st.ensure_assembler(&ctx);
    loop {
        st.apply_updates(&ctx);
        match ctx.rx.recv_timeout(Duration::from_millis(50)) {
            Ok((m, arrived)) => st.feed(&ctx, &m, arrived),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => continue,
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        }
        // Everything that queued during the last prediction: only the newest frame runs.
        st.drain(&ctx);
        while let Some(frame) = st.take_ready(&ctx) {
            st.process(&ctx, frame);
        }
        if st.ended {
            break;
        }
    }
    if let Some(r) = st.reporter.close(0) {
        st.publish_report(&ctx, r);
    }
    st.hand_off_clips(&ctx, true);
    st.output()
}

/// How one run goes: the spool's drive id, X-Racer's configuration, the model, and how long to
/// keep serving the hub after the input ends.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Drive id for the spool's segments.
    pub drive_id: String,
    /// X-Racer's configuration.
    pub xracer: XRacerConfig,
    /// The production model's artifact directory; `None`: the configuration's production slot.
    /// A directory given here pins production: the agent does not follow assignments.
    pub model_dir: Option<PathBuf>,
    /// A candidate's artifact directory to shadow from the start (`rr-edge run --candidate`);
    /// an assignment replaces it.
    pub candidate_dir: Option<PathBuf>,
    /// After the input ends, keep serving the spool until the hub has acknowledged every
    /// segment or this long has passed (zero: stop at once).
    pub linger: Duration,
}

/// The perception thread with an external X-Racer (`[xracer] source = "external"`): its maps
/// arrive on the sensor topic `/xracer/map`, are checked as X-Racer maps and republished on the
/// vehicle's X-Racer keys (the dispatcher has already spooled them as they came).
fn external_xracer(
    rx: Receiver<RecordedMessage>,
    transport: &Transport,
    counters: &Counters,
    latest: &LatestXRacer,
) -> PerceptionOutput {
    let mut maps = 0u64;
    for m in rx {
        if &*m.topic != XRACER_MAP_TOPIC {
            continue;
        }
        let checked = pb::MapSet::decode(m.data.as_slice())
            .map_err(|e| e.to_string())
            .and_then(|set| {
                xracer::XRacerMaps::from_map_set(&set)
                    .map(|x| (set, x))
                    .map_err(|e| e.to_string())
            });
        let (set, x) = match checked {
            Ok(v) => v,
            Err(e) => {
                counters.reject(
                    "malformed",
                    &format!("on `{XRACER_MAP_TOPIC}` (external X-Racer): {e}"),
                );
                continue;
            }
        };
        maps += 1;
        publish_maps(
            &transport.xracer,
            &compact_map_set(&set),
            || x.map.to_grid(xracer::ODOM_FRAME).encode_to_vec(),
            counters,
        );
        share_latest(latest, x.map);
    }
    PerceptionOutput {
        maps,
        stats: xracer::InputStats::default(),
    }
}

/// Loads a model directory at start (production or a `--candidate`), off the async threads;
/// a model that does not load is counted under `reason` and the agent goes on without it.
async fn load_at_start(
    config: &EdgeConfig,
    dir: PathBuf,
    reason: &str,
    counters: &Counters,
) -> Result<Option<ProductionModel>, AgentError> {
    let d = dir.clone();
    let device = config.model.device.clone();
    let cameras = config.sensors.cameras.clone();
    match tokio::task::spawn_blocking(move || load_checked(&d, &device, &cameras)).await {
        Ok(Ok(m)) => {
            tracing::info!(version = %m.version, "model loaded from {}", dir.display());
            Ok(Some(m))
        }
        Ok(Err(e)) => {
            let what = if reason == "model_load" {
                "running X-Racer only"
            } else {
                "not shadowed"
            };
            counters.reject(reason, &format!("{}: {e}; {what}", dir.display()));
            Ok(None)
        }
        Err(_) => Err(AgentError::Thread("model load")),
    }
}

/// Runs the agent until the input ends (replay) or `stop` is set; returns what it did.
pub async fn run(
    config: EdgeConfig,
    input: Input,
    options: RunOptions,
    stop: Arc<AtomicBool>,
) -> Result<RunReport, AgentError> {
    let started = Instant::now();
    let RunOptions {
        drive_id,
        xracer: xracer_config,
        model_dir,
        candidate_dir,
        linger,
    } = options;
    let (spool, spool_open) = Spooler::open(config.spool_config(&drive_id))?;
    if !spool_open.recovered.is_empty() {
        tracing::warn!(
            "spool: salvaged {} segment(s) open at the last stop",
            spool_open.recovered.len()
        );
    }
    let xr = match config.xracer.source {
        crate::config::XRacerSource::Internal => Some(
            XRacer::new(xracer_config.clone()).map_err(|e| AgentError::XRacer(e.to_string()))?,
        ),
        crate::config::XRacerSource::External => None,
    };
    let counters = Arc::new(Counters::default());
    let last_seen: Arc<LastSeen> = Arc::new(Mutex::new(
        config
            .sensors
            .cameras
            .iter()
            .map(|c| format!("/camera/{c}/image"))
            .chain(
                config
                    .sensors
                    .lidars
                    .iter()
                    .map(|l| format!("/lidar/{l}/points")),
            )
            .map(|t| (t, None))
            .collect(),
    ));
    // No model is no reason to stop: X-Racer still maps and the spool still records, and the
    // hub can install one. Loading happens before the transport so a slow load delays no map.
    let pinned = model_dir.is_some();
    let (model, candidate) = if input == Input::Idle {
        (None, None)
    } else {
        let dir = model_dir.unwrap_or_else(|| production_slot(&config.model.slot_dir));
        let model = if dir.exists() {
            load_at_start(&config, dir, "model_load", &counters).await?
        } else {
            tracing::warn!(
                "no production model at {}: running X-Racer only until one is installed",
                dir.display()
            );
            None
        };
        let candidate = match candidate_dir {
            Some(dir) => load_at_start(&config, dir, "shadow_refused", &counters).await?,
            None => None,
        };
        (model, candidate)
    };
    let follow_key = if input == Input::Idle {
        None
    } else if !config.model.follow_assignments {
        tracing::info!(
            "rollout: [model] follow_assignments = false: the hub's assignments are not followed"
        );
        None
    } else if pinned {
        tracing::info!(
            "rollout: production pinned by --model: the hub's assignments are not followed"
        );
        None
    } else {
        match crate::models::trusted_key(&config.model) {
            Ok(k) => Some(k),
            Err(crate::models::ModelError::NoTrustedKey) => {
                tracing::info!(
                    "rollout: [model] names no trusted_key: the hub's assignments are not followed (nothing could be verified)"
                );
                None
            }
            Err(e) => {
                tracing::warn!("rollout: {e}; the hub's assignments are not followed");
                None
            }
        }
    };
    let model_id = model.as_ref().map(|m| {
        (
            m.version.clone(),
            m.predictor.manifest().weights_sha256.clone(),
        )
    });
    let transport = Arc::new(Transport::open(&config).await?);
    let spool_stats = Arc::new(Mutex::new(spool.stats()));
    let quota_bytes = spool.config().quota_bytes;
    let (spool_tx, spool_rx) = sync_channel::<SpoolCommand>(1024);
    let (perc_tx, perc_rx) = sync_channel::<RecordedMessage>(64);
    let view: SharedView = Arc::new(Mutex::new(UploadView::of(&spool)));

    let spool_handle = {
        let stats = spool_stats.clone();
        let view = view.clone();
        std::thread::Builder::new()
            .name("spool".into())
            .spawn(move || spool_thread(spool, spool_rx, stats, view))
            .map_err(|_| AgentError::Thread("spool"))?
    };
    // The upload's acks reach the spool thread through this slot, emptied at shutdown so the
    // spool thread ends even if Zenoh keeps a queryable's callback alive a little longer.
    let ack_slot: Arc<Mutex<Option<SyncSender<SpoolCommand>>>> =
        Arc::new(Mutex::new(Some(spool_tx.clone())));
    let ack_sink: AckSink = {
        let slot = ack_slot.clone();
        Arc::new(move |req: AckRequest| {
            let guard = slot
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            let Some(tx) = guard.as_ref() else {
                return false;
            };
            match tx.try_send(SpoolCommand::Ack(req)) {
                Ok(()) => true,
                Err(TrySendError::Full(SpoolCommand::Ack(req))) => {
                    let _ = req
                        .reply
                        .send(Err("the spool is busy; retry the ack".into()));
                    true
                }
                Err(_) => false,
            }
        })
    };
    let upload = UploadService::start(
        &transport.session,
        &transport.keys,
        &config.vehicle.id,
        view.clone(),
        ack_sink,
    )
    .await?;
    let live: SharedLive = Arc::new(Mutex::new(LiveModels {
        production: model_id.clone(),
        ..LiveModels::default()
    }));
    let latest_xracer: LatestXRacer = Arc::default();
    let follower_counters = Arc::new(FollowerCounters::default());
    let (updates_tx, updates_rx) = std::sync::mpsc::channel::<ModelUpdate>();
    // The RoadRunner thread runs when a model does or one may arrive by assignment.
    let (rr_tx, rr_handle) = if model.is_some() || candidate.is_some() || follow_key.is_some() {
        let (tx, rx) = sync_channel::<(RecordedMessage, Instant)>(256);
        let ctx = RoadRunnerContext {
            xracer_config: xracer_config.clone(),
            rx,
            updates: updates_rx,
            transport: transport.clone(),
            spool_tx: spool_tx.clone(),
            vehicle_id: config.vehicle.id.clone(),
            counters: counters.clone(),
            live: live.clone(),
            latest_xracer: latest_xracer.clone(),
            shadow: ShadowSettings::from_section(&config.shadow),
        };
        let h = std::thread::Builder::new()
            .name("roadrunner".into())
            .spawn(move || roadrunner_thread(ctx, model, candidate))
            .map_err(|_| AgentError::Thread("roadrunner"))?;
        (Some(tx), Some(h))
    } else {
        (None, None)
    };
    let follower = follow_key.map(|trusted_key| {
        let f = Follower {
            session: transport.session.clone(),
            config: config.clone(),
            trusted_key,
            updates: updates_tx,
            counters: counters.clone(),
            stats: follower_counters.clone(),
            production: model_id
                .as_ref()
                .and_then(|(v, _)| v.parse::<model_registry::VersionId>().ok()),
        };
        tokio::spawn(f.run())
    });
    let perception_handle = {
        let transport = transport.clone();
        let spool_tx = spool_tx.clone();
        let counters = counters.clone();
        let ids = (config.vehicle.id.clone(), config.sensors.lidars.len());
        std::thread::Builder::new()
            .name("perception".into())
            .spawn(move || {
                perception_thread(
                    xr,
                    perc_rx,
                    transport,
                    spool_tx,
                    ids,
                    counters,
                    latest_xracer,
                )
            })
            .map_err(|_| AgentError::Thread("perception"))?
    };
    let dispatcher = Arc::new(Dispatcher {
        spool_tx,
        perception_tx: perc_tx,
        roadrunner_tx: rr_tx,
        counters: counters.clone(),
        max_bytes: config.sensors.max_message_bytes,
        exclude: config.sensors.spool_exclude_prefixes.clone(),
        spool_overflow: Mutex::new(None),
        last_seen: last_seen.clone(),
    });

    let status_task = {
        let transport = transport.clone();
        let counters = counters.clone();
        let stats = spool_stats.clone();
        let config = config.clone();
        let stop = stop.clone();
        let live = live.clone();
        let last_seen = last_seen.clone();
        let idle = input == Input::Idle;
        tokio::spawn(async move {
            let period = Duration::from_secs_f64(1.0 / config.publish.status_hz);
            let mut last_maps = 0u64;
            let mut last = Instant::now();
            while !stop.load(Ordering::Relaxed) {
                tokio::time::sleep(period).await;
                let s = stats.lock().map(|s| *s).unwrap_or_default();
                let maps = counters.maps_published.load(Ordering::Relaxed);
                let dt = last.elapsed().as_secs_f64().max(1e-3);
                let (production, candidate, last_report) = {
                    let l = live
                        .lock()
                        .unwrap_or_else(std::sync::PoisonError::into_inner);
                    (
                        l.production
                            .as_ref()
                            .map(|(v, _)| v.clone())
                            .unwrap_or_default(),
                        l.candidate.clone().unwrap_or_default(),
                        l.last_report.clone(),
                    )
                };
                let status =
                    pb::VehicleStatus {
                        vehicle_id: config.vehicle.id.clone(),
                        timestamp: Some(rr_proto::timestamp_from_nanos(now_ns())),
                        group: config.vehicle.group.clone(),
                        spool_segments_pending: s.pending_segments,
                        spool_bytes_pending: s.pending_bytes,
                        spool_quota_bytes: quota_bytes,
                        map_rate_hz: (maps - last_maps) as f64 / dt,
                        production_model: production,
                        candidate_model: candidate,
                        last_shadow_report: last_report,
                        warnings: counters
                            .reasons()
                            .iter()
                            .map(|(k, v)| format!("{k}: {v}"))
                            .chain((s.write_errors > 0).then(|| {
                                format!(
                                    "spool write errors: {} (data lost, gap recorded)",
                                    s.write_errors
                                )
                            }))
                            .chain((s.messages_dropped > 0).then(|| {
                                format!("spool gap: {} messages dropped", s.messages_dropped)
                            }))
                            .chain(silent_sensors(&last_seen, started, idle))
                            .collect(),
                        ..pb::VehicleStatus::default()
                    };
                last_maps = maps;
                last = Instant::now();
                let _ = transport.status.put(status.encode_to_vec()).await;
            }
        })
    };

    // Input.
    let input_was_idle = input == Input::Idle;
    match input {
        Input::Replay { path, speed } => {
            let d = dispatcher.clone();
            let stop = stop.clone();
            let replay = tokio::task::spawn_blocking(move || replay(&path, speed, &d, &stop));
            match replay.await {
                Ok(r) => r?,
                Err(_) => return Err(AgentError::Thread("replay")),
            }
        }
        Input::Zenoh => {
            let keys = transport.keys.clone();
            let d = dispatcher.clone();
            let counters = counters.clone();
            let sub = transport
                .session
                .declare_subscriber(keys.sensors_all())
                .callback(move |sample| {
                    let key = sample.key_expr().as_str();
                    let Some(topic) = keys.topic_of_sensor_key(key) else {
                        return;
                    };
                    let encoding = sample.encoding().to_string();
                    let Some(schema) = crate::transport::protobuf_schema(&encoding) else {
                        counters.reject(
                            "no_schema",
                            &format!(
                                "`{key}` has encoding `{encoding}`, not application/protobuf \
                                 with the message type as its schema"
                            ),
                        );
                        return;
                    };
                    // Log time is the arrival time, as an MCAP recorder stamps it.
                    let stamp = now_ns();
                    d.dispatch(
                        RecordedMessage {
                            topic: topic.into(),
                            schema_name: schema.into(),
                            message_encoding: gridmap::recording::PROTOBUF_ENCODING.into(),
                            log_time_ns: stamp,
                            publish_time_ns: stamp,
                            sequence: 0,
                            data: sample.payload().to_bytes().into_owned(),
                        },
                        false,
                    );
                })
                .await
                .map_err(|e| TransportError::Zenoh {
                    action: "subscribe to the sensor topics".into(),
                    message: e.to_string(),
                })?;
            while !stop.load(Ordering::Relaxed) {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            drop(sub);
        }
        Input::Idle => {}
    }
    let linger = if input_was_idle && linger.is_zero() {
        Duration::from_secs(600)
    } else {
        linger
    };
    // No model changes while the threads drain.
    if let Some(f) = &follower {
        f.abort();
    }
    // Drain: closing the dispatcher's senders ends perception and RoadRunner, whose last maps
    // still go to the spool; the spool thread lives on through the ack slot's sender.
    drop(dispatcher);
    let rr = match rr_handle {
        Some(h) => Some(
            tokio::task::spawn_blocking(move || h.join())
                .await
                .map_err(|_| AgentError::Thread("roadrunner"))?
                .map_err(|_| AgentError::Thread("roadrunner"))?,
        ),
        None => None,
    };
    let perception = tokio::task::spawn_blocking(move || perception_handle.join())
        .await
        .map_err(|_| AgentError::Thread("perception"))?
        .map_err(|_| AgentError::Thread("perception"))?;
    if !linger.is_zero() && !stop.load(Ordering::Relaxed) {
        // Nothing more will be written: finalise the open segment so the hub can take it, then
        // serve until it has acknowledged everything (or the linger ends, or a stop signal).
        let (tx, rx) = tokio::sync::oneshot::channel();
        let sent = ack_slot
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .as_ref()
            .is_some_and(|t| t.send(SpoolCommand::Finalise(tx)).is_ok());
        if sent {
            let _ = rx.await;
        }
        let until = Instant::now() + linger;
        let pending = || view.lock().map_or(0, |v| v.pending.len());
        tracing::info!(
            "input ended: serving {} spool segment(s) to the hub for up to {:.0} s",
            pending(),
            linger.as_secs_f64()
        );
        while pending() > 0 && Instant::now() < until && !stop.load(Ordering::Relaxed) {
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
    let upload_counters = upload.counters.clone();
    drop(upload);
    ack_slot
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .take();
    let spool_final = tokio::task::spawn_blocking(move || spool_handle.join())
        .await
        .map_err(|_| AgentError::Thread("spool"))?
        .map_err(|_| AgentError::Thread("spool"))?;
    stop.store(true, Ordering::Relaxed);
    status_task.abort();
    if let Ok(t) = Arc::try_unwrap(transport) {
        let _ = t.close().await;
    }
    let latencies = counters.latencies_ms();
    let live = live
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .clone();
    Ok(RunReport {
        spool_open,
        received: counters.received.load(Ordering::Relaxed),
        rejected: counters.reasons(),
        xracer_maps: perception.maps,
        maps_published: counters.maps_published.load(Ordering::Relaxed),
        publish_errors: counters.publish_errors.load(Ordering::Relaxed),
        spool: spool_final,
        upload_chunks: upload_counters.chunks_served.load(Ordering::Relaxed),
        upload_bytes: upload_counters.bytes_served.load(Ordering::Relaxed),
        upload_acks: upload_counters.acks.load(Ordering::Relaxed),
        upload_pending: spool_final.pending_segments,
        model: live.production,
        candidate: live.candidate,
        switches: live.switches,
        shadow: rr.as_ref().map(|r| r.shadow).unwrap_or_default(),
        assignments: follower_counters.snapshot(),
        roadrunner_maps: counters.roadrunner_maps.load(Ordering::Relaxed),
        frames: rr.as_ref().map(|r| r.frames).unwrap_or_default(),
        latency_p50_ms: percentile(&latencies, 0.50),
        latency_p99_ms: percentile(&latencies, 0.99),
        stage_ms: rr.as_ref().map(mean_stages).unwrap_or_default(),
        xracer_stats: perception.stats,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// Warnings for configured sensors that have been silent for over a second (or never spoke,
/// once the agent has run for a second); none for an agent without sensor input.
fn silent_sensors(last_seen: &LastSeen, started: Instant, idle: bool) -> Vec<String> {
    if idle {
        return Vec::new();
    }
    let Ok(seen) = last_seen.lock() else {
        return Vec::new();
    };
    seen.iter()
        .filter_map(|(topic, t)| {
            let age = t.unwrap_or(started).elapsed().as_secs_f64();
            (age > 1.0).then(|| format!("sensor silent: {topic} for {age:.1} s"))
        })
        .collect()
}

/// The `q` quantile (nearest rank) of `values`; 0 when empty.
pub fn percentile(values: &[f32], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(f32::total_cmp);
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    f64::from(v[rank - 1])
}

fn mean_stages(r: &RoadRunnerOutput) -> StageTimes {
    let n = r.predicted.max(1) as f64;
    let s = &r.stage_sum;
    StageTimes {
        prepare_ms: s.prepare_ms / n,
        trunk_ms: s.trunk_ms / n,
        lift_ms: s.lift_ms / n,
        splat_ms: s.splat_ms / n,
        lidar_ms: s.lidar_ms / n,
        decoders_ms: s.decoders_ms / n,
        median_ms: s.median_ms / n,
    }
}

/// Reads a recording in log-time order and dispatches it, paced by `speed`.
fn replay(
    path: &std::path::Path,
    speed: ReplaySpeed,
    d: &Dispatcher,
    stop: &AtomicBool,
) -> Result<(), AgentError> {
    let err = |message: String| AgentError::Replay {
        path: path.to_path_buf(),
        message,
    };
    let reader = RecordingReader::open_or_recover(path).map_err(|e| err(e.to_string()))?;
    let start = Instant::now();
    let mut first: Option<u64> = None;
    for m in reader.messages() {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                d.counters.reject("replay_damaged", &e.to_string());
                continue;
            }
        };
        if let ReplaySpeed::Factor(f) = speed {
            let t0 = *first.get_or_insert(m.log_time_ns);
            let due = Duration::from_secs_f64(m.log_time_ns.saturating_sub(t0) as f64 * 1e-9 / f);
            if let Some(wait) = due.checked_sub(start.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        if !d.dispatch(m, true) {
            break;
        }
    }
    Ok(())
}

fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}
