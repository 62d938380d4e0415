//! The segment puller: follows the vehicles online through their liveliness tokens and, for
//! each accepted one, fetches the finalised segments its spool offers, stores them through
//! [`Store`] and acknowledges each only once it is durable.
//!
//! # Tasks
//!
//! [`Ingest::run`] owns one task per online vehicle. A task polls the vehicle's index every
//! [`IngestConfig::poll_interval_ms`] (and at once when the vehicle appears) and works through
//! its pending segments in the vehicle's order (segments holding a clip the vehicle marked,
//! such as a shadow-mode disagreement, first; then oldest first), one at a time: the vehicle's
//! uplink is the bottleneck, so parallel transfers from one vehicle would only interleave. A
//! marked segment's catalogue record says so ([`SegmentRecord::marked`]). When the vehicle's token goes,
//! its task stops at the next network wait; a half-fetched `.part` stays and the next task for
//! that vehicle (after the previous one has ended, never beside it) resumes it.
//!
//! Network failures (timeouts, no reply) are retried with exponential backoff; a vehicle's
//! error reply is not (it says the request is wrong). A problem that repeats every poll is
//! logged once, until it changes or clears.

use std::collections::{HashMap, HashSet};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use edge::keys::{MAX_UPLOAD_CHUNK_BYTES, UPLOAD_CHUNK_BYTES, VehicleKeys, all_alive, valid_id};
use prost::Message;
use rr_proto::roadrunner::v1::{SegmentAck, SegmentIndex, SegmentManifest};
use serde::{Deserialize, Serialize};
use tokio::sync::watch;

use crate::catalogue::{Catalogue, SegmentRecord};
use tokio::task::JoinHandle;
use zenoh::Session;
use zenoh::query::ConsolidationMode;
use zenoh::sample::{Sample, SampleKind};

use crate::manifest::{DEFAULT_MAX_SEGMENT_BYTES, ManifestError};
use crate::store::{IngestRecord, PartVerdict, RefusedVehicle, Store, StoreError};

/// How long [`Ingest::run`] waits for the vehicle tasks after a stop before returning anyway
/// (a stop mid-commit is crash-safe; waiting only keeps the logs complete).
const SHUTDOWN_GRACE: Duration = Duration::from_secs(30);

/// Settings of the ingest (the `[ingest]` section of `hub.toml`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// Name of this hub in every acknowledgement.
    pub hub_id: String,
    /// Vehicles whose segments are pulled; empty accepts every vehicle.
    pub accept: Vec<String>,
    /// How often each online vehicle's index is queried, ms.
    pub poll_interval_ms: u64,
    /// How long one query waits for its reply, ms.
    pub query_timeout_ms: u64,
    /// Bytes asked for per chunk (at most the vehicle's 4 MiB limit).
    pub chunk_bytes: u64,
    /// Largest segment accepted, bytes.
    pub max_segment_bytes: u64,
    /// Attempts per query before the poll round gives up.
    pub query_attempts: u32,
    /// Wait before the first retry, ms; it doubles with each retry.
    pub retry_backoff_ms: u64,
    /// Longest wait between retries, ms.
    pub retry_backoff_max_ms: u64,
}

impl Default for IngestConfig {
    fn default() -> Self {
        Self {
            hub_id: "rr-hub".into(),
            accept: Vec::new(),
            poll_interval_ms: 1000,
            query_timeout_ms: 10_000,
            chunk_bytes: UPLOAD_CHUNK_BYTES,
            max_segment_bytes: DEFAULT_MAX_SEGMENT_BYTES,
            query_attempts: 4,
            retry_backoff_ms: 250,
            retry_backoff_max_ms: 5000,
        }
    }
}

impl IngestConfig {
    /// Checks every field; the error names the field and its allowed range.
    pub fn validate(&self) -> Result<(), IngestError> {
        let bad = |msg: String| Err(IngestError::Config(msg));
        if self.hub_id.is_empty()
            || self.hub_id.len() > 128
            || self.hub_id.chars().any(char::is_control)
        {
            return bad(format!(
                "hub_id `{}` must be 1-128 printable characters",
                self.hub_id.escape_debug()
            ));
        }
        if let Some(v) = self.accept.iter().find(|v| !valid_id(v)) {
            return bad(format!(
                "accepted vehicle `{v}` is not a vehicle id (1-64 characters of [A-Za-z0-9_-])"
            ));
        }
        if self.poll_interval_ms == 0 || self.query_timeout_ms == 0 {
            return bad("poll_interval_ms and query_timeout_ms must be above 0".into());
        }
        if self.chunk_bytes == 0 || self.chunk_bytes > MAX_UPLOAD_CHUNK_BYTES {
            return bad(format!(
                "chunk_bytes = {} must be 1..={MAX_UPLOAD_CHUNK_BYTES} (the vehicles' limit)",
                self.chunk_bytes
            ));
        }
        if self.max_segment_bytes == 0 {
            return bad("max_segment_bytes must be above 0".into());
        }
        if self.query_attempts == 0 {
            return bad("query_attempts must be at least 1".into());
        }
        Ok(())
    }

    /// Whether segments of `vehicle` are pulled.
    pub fn accepts(&self, vehicle: &str) -> bool {
        self.accept.is_empty() || self.accept.iter().any(|v| v == vehicle)
    }
}

/// Errors of the ingest.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// The configuration cannot work.
    #[error("ingest configuration: {0}")]
    Config(String),
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Zenoh refused an operation.
    #[error("zenoh: cannot {action}: {message}")]
    Zenoh {
        /// What was being done.
        action: String,
        /// Zenoh's message.
        message: String,
    },
    /// A query got no usable reply, retries included.
    #[error(
        "no reply to `{key}` after {attempts} attempts ({failure}); is the vehicle's upload \
         service running and reachable?"
    )]
    Query {
        /// The selector.
        key: String,
        /// Attempts made.
        attempts: u32,
        /// The last failure.
        failure: String,
    },
    /// The vehicle answered with an error reply.
    #[error("the vehicle refused `{key}`: {message}")]
    Refused {
        /// The selector.
        key: String,
        /// The vehicle's message.
        message: String,
    },
    /// A reply that breaks the upload protocol.
    #[error("`{key}`: {detail}; the vehicle does not follow the upload protocol (hub/README.md)")]
    Protocol {
        /// The selector.
        key: String,
        /// What is wrong.
        detail: String,
    },
    /// The vehicle offered a manifest the hub rejects.
    #[error("vehicle `{vehicle}` offers an unusable manifest, not fetched: {source}")]
    Manifest {
        /// The vehicle.
        vehicle: String,
        /// What is wrong.
        source: ManifestError,
    },
    /// The segment failed its checks and sits in quarantine.
    #[error(
        "segment `{segment_id}` from `{vehicle}` is quarantined at `{}` (the reason is beside it) \
         and not acknowledged; delete the quarantined file to fetch it again",
        .path.display()
    )]
    Quarantined {
        /// The vehicle.
        vehicle: String,
        /// The segment.
        segment_id: String,
        /// The quarantined file.
        path: PathBuf,
    },
    /// The catalogue could not record a stored segment; it is not acknowledged (the vehicle
    /// offers it again and the hub records it then, without fetching it again).
    #[error("catalogue: {0}; the segment is stored but not acknowledged yet")]
    Catalogue(String),
    /// The ingest (or the vehicle's task) was told to stop.
    #[error("stopped")]
    Stopped,
    /// A blocking store task panicked or was cancelled.
    #[error("a store task failed: {0}")]
    Task(String),
}

impl IngestError {
    /// Whether the vehicle is likely unreachable, so the rest of its poll round would fail too.
    fn is_transport(&self) -> bool {
        matches!(self, Self::Query { .. } | Self::Zenoh { .. })
    }
}

fn zerr(action: impl Into<String>) -> impl FnOnce(zenoh::Error) -> IngestError {
    let action = action.into();
    move |e| IngestError::Zenoh {
        action,
        message: e.to_string(),
    }
}

/// Counters of an ingest since it started.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct IngestStats {
    /// Accepted vehicles online now.
    pub vehicles_online: u64,
    /// Distinct vehicles refused (not in the accepted list).
    pub vehicles_refused: u64,
    /// Segments fetched and stored.
    pub segments_stored: u64,
    /// Segments recorded without fetching, because their bytes were held already.
    pub segments_already_held: u64,
    /// Segment bytes received.
    pub bytes_fetched: u64,
    /// Acknowledgements the vehicles accepted.
    pub acks_sent: u64,
    /// Acknowledgements the vehicles refused.
    pub acks_refused: u64,
    /// Segments quarantined.
    pub quarantined: u64,
    /// Manifests rejected (counted once per segment and problem).
    pub manifests_rejected: u64,
    /// Segments newly recorded in the catalogue.
    pub segments_catalogued: u64,
    /// Segments left unstored and unacknowledged by a failed file operation of the store (a
    /// full disk, an I/O error), counted once per segment and problem like its log line; each
    /// is tried again at the next poll. In memory on purpose: a record on the full disk would
    /// fail the same way, and the vehicle keeps the segment until it is acknowledged.
    pub store_io_errors: u64,
}

#[derive(Debug, Default)]
struct Counters {
    vehicles_online: AtomicU64,
    vehicles_refused: AtomicU64,
    segments_stored: AtomicU64,
    segments_already_held: AtomicU64,
    bytes_fetched: AtomicU64,
    acks_sent: AtomicU64,
    acks_refused: AtomicU64,
    quarantined: AtomicU64,
    manifests_rejected: AtomicU64,
    segments_catalogued: AtomicU64,
    store_io_errors: AtomicU64,
}

fn bump(c: &AtomicU64, n: u64) {
    c.fetch_add(n, Ordering::Relaxed);
}

impl Counters {
    fn snapshot(&self) -> IngestStats {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        IngestStats {
            vehicles_online: g(&self.vehicles_online),
            vehicles_refused: g(&self.vehicles_refused),
            segments_stored: g(&self.segments_stored),
            segments_already_held: g(&self.segments_already_held),
            bytes_fetched: g(&self.bytes_fetched),
            acks_sent: g(&self.acks_sent),
            acks_refused: g(&self.acks_refused),
            quarantined: g(&self.quarantined),
            manifests_rejected: g(&self.manifests_rejected),
            segments_catalogued: g(&self.segments_catalogued),
            store_io_errors: g(&self.store_io_errors),
        }
    }
}

/// The ingest of one hub: a Zenoh session, a store and the settings. Cheap to clone (shared).
#[derive(Debug, Clone)]
pub struct Ingest {
    session: Session,
    store: Arc<Store>,
    config: Arc<IngestConfig>,
    counters: Arc<Counters>,
    catalogue: Option<Arc<Catalogue>>,
}

struct VehicleTask {
    stop: watch::Sender<bool>,
    handle: JoinHandle<()>,
    stopping: bool,
}

impl Ingest {
    /// An ingest over an open session and a store opened for writing.
    pub fn new(
        session: Session,
        store: Arc<Store>,
        config: IngestConfig,
    ) -> Result<Self, IngestError> {
        config.validate()?;
        Ok(Self {
            session,
            store,
            config: Arc::new(config),
            counters: Arc::new(Counters::default()),
            catalogue: None,
        })
    }

    /// Records every stored segment in `catalogue` (flushed) before acknowledging it, so an
    /// acknowledged segment is always catalogued.
    pub fn with_catalogue(mut self, catalogue: Arc<Catalogue>) -> Self {
        self.catalogue = Some(catalogue);
        self
    }

    /// The counters so far.
    pub fn stats(&self) -> IngestStats {
        self.counters.snapshot()
    }

    /// The settings.
    pub fn config(&self) -> &IngestConfig {
        &self.config
    }

    /// Runs until `stop` turns true (or its sender is dropped): follows liveliness and runs one
    /// task per accepted online vehicle. Returns the counters.
    pub async fn run(&self, mut stop: watch::Receiver<bool>) -> Result<IngestStats, IngestError> {
        let key = all_alive();
        // History: tokens declared before the hub started are reported like new ones.
        let subscriber = self
            .session
            .liveliness()
            .declare_subscriber(&key)
            .history(true)
            .await
            .map_err(zerr(format!("subscribe to the liveliness tokens `{key}`")))?;
        tracing::info!(
            key = %key,
            accept = ?self.config.accept,
            hub_id = %self.config.hub_id,
            "ingest: following vehicles"
        );
        let mut tasks: HashMap<String, VehicleTask> = HashMap::new();
        let mut refused: HashSet<String> = HashSet::new();
        loop {
            if *stop.borrow() {
                break;
            }
            tokio::select! {
                changed = stop.changed() => {
                    if changed.is_err() {
                        break;
                    }
                }
                sample = subscriber.recv_async() => match sample {
                    Ok(sample) => self.on_liveliness(&sample, &mut tasks, &mut refused),
                    Err(e) => {
                        tracing::warn!("ingest: the liveliness subscriber ended ({e}); stopping");
                        break;
                    }
                },
            }
            tasks.retain(|_, t| !(t.stopping && t.handle.is_finished()));
            let online = tasks.values().filter(|t| !t.stopping).count() as u64;
            self.counters
                .vehicles_online
                .store(online, Ordering::Relaxed);
        }
        for t in tasks.values() {
            let _ = t.stop.send(true);
        }
        let deadline = tokio::time::Instant::now() + SHUTDOWN_GRACE;
        for (vehicle, t) in tasks {
            if tokio::time::timeout_at(deadline, t.handle).await.is_err() {
                tracing::warn!(%vehicle, "ingest: the vehicle's task did not stop in time");
            }
        }
        self.counters.vehicles_online.store(0, Ordering::Relaxed);
        if let Err(e) = subscriber.undeclare().await {
            tracing::debug!("ingest: undeclaring the liveliness subscriber: {e}");
        }
        Ok(self.stats())
    }

    fn on_liveliness(
        &self,
        sample: &Sample,
        tasks: &mut HashMap<String, VehicleTask>,
        refused: &mut HashSet<String>,
    ) {
        let key = sample.key_expr().as_str();
        let Some(vehicle) = edge::keys::vehicle_of_key(key) else {
            tracing::warn!(%key, "ingest: a liveliness token that names no valid vehicle; ignored");
            return;
        };
        match sample.kind() {
            SampleKind::Put => {
                if !self.config.accepts(vehicle) {
                    if refused.insert(vehicle.to_string()) {
                        self.refuse(vehicle, key);
                    }
                    return;
                }
                if tasks.get(vehicle).is_some_and(|t| !t.stopping) {
                    return;
                }
                // A task that is still winding down must end before its successor touches the
                // same .part files.
                let previous = tasks.remove(vehicle).map(|t| t.handle);
                let (stop_tx, stop_rx) = watch::channel(false);
                let worker = Worker {
                    session: self.session.clone(),
                    store: self.store.clone(),
                    config: self.config.clone(),
                    counters: self.counters.clone(),
                    catalogue: self.catalogue.clone(),
                    keys: VehicleKeys::new(vehicle),
                    vehicle: vehicle.to_string(),
                    stop: stop_rx,
                    quiet: HashMap::new(),
                };
                tracing::info!(%vehicle, "ingest: vehicle online");
                let handle = tokio::spawn(worker.run(previous));
                tasks.insert(
                    vehicle.to_string(),
                    VehicleTask {
                        stop: stop_tx,
                        handle,
                        stopping: false,
                    },
                );
            }
            SampleKind::Delete => {
                if let Some(t) = tasks.get_mut(vehicle)
                    && !t.stopping
                {
                    tracing::info!(%vehicle, "ingest: vehicle offline; stopping its transfers");
                    let _ = t.stop.send(true);
                    t.stopping = true;
                }
            }
        }
    }

    fn refuse(&self, vehicle: &str, key: &str) {
        let reason = format!(
            "not in the accepted vehicles ({}); add --vehicle {vehicle} to pull its segments",
            self.config.accept.join(", ")
        );
        tracing::error!(
            %vehicle,
            %key,
            "ingest: REFUSED vehicle `{vehicle}`: {reason}; its segments are not pulled"
        );
        bump(&self.counters.vehicles_refused, 1);
        let entry = RefusedVehicle {
            vehicle: vehicle.to_string(),
            key: key.to_string(),
            reason,
            seen_unix_ms: crate::fsutil::now_unix_ms(),
        };
        if let Err(e) = self.store.record_refused(&entry) {
            tracing::error!("ingest: cannot record the refused vehicle: {e}");
        }
    }
}

/// Why one query attempt failed.
#[derive(Debug)]
enum Failure {
    Stopped,
    NoReply,
    Timeout,
    Refused(String),
    Zenoh(String),
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Stopped => write!(f, "stopped"),
            Self::NoReply => write!(f, "no queryable answered"),
            Self::Timeout => write!(f, "timed out"),
            Self::Refused(m) => write!(f, "error reply: {m}"),
            Self::Zenoh(m) => write!(f, "zenoh: {m}"),
        }
    }
}

/// The task of one vehicle.
struct Worker {
    session: Session,
    store: Arc<Store>,
    config: Arc<IngestConfig>,
    counters: Arc<Counters>,
    catalogue: Option<Arc<Catalogue>>,
    keys: VehicleKeys,
    vehicle: String,
    stop: watch::Receiver<bool>,
    // The last problem logged per subject (a segment id, or "poll"), so a problem that
    // repeats every poll is logged once.
    quiet: HashMap<String, String>,
}

impl Worker {
    async fn run(mut self, previous: Option<JoinHandle<()>>) {
        if let Some(previous) = previous {
            let _ = previous.await;
        }
        loop {
            match self.poll().await {
                Ok(()) => {
                    self.quiet.remove("poll");
                }
                Err(IngestError::Stopped) => break,
                Err(e) => self.note("poll", &e),
            }
            if self
                .sleep(Duration::from_millis(self.config.poll_interval_ms))
                .await
                .is_err()
            {
                break;
            }
        }
        tracing::debug!(vehicle = %self.vehicle, "ingest: vehicle task ended");
    }

    /// Logs `e` unless it is what was logged last for `subject`.
    fn note(&mut self, subject: &str, e: &IngestError) {
        let msg = e.to_string();
        if self.quiet.get(subject) == Some(&msg) {
            tracing::debug!(vehicle = %self.vehicle, "{msg}");
            return;
        }
        if let IngestError::Manifest { .. } = e {
            bump(&self.counters.manifests_rejected, 1);
        }
        match e {
            IngestError::Store(StoreError::Io { source, .. }) => {
                bump(&self.counters.store_io_errors, 1);
                let hint = match source.kind() {
                    std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded => {
                        "free space on the hub's data disk; "
                    }
                    _ => "",
                };
                tracing::error!(
                    vehicle = %self.vehicle,
                    "ingest: {subject} from {} is not stored and not acknowledged: {msg}; \
                     {hint}it is tried again at the next poll (the vehicle keeps it)",
                    self.vehicle
                );
            }
            IngestError::Manifest { .. }
            | IngestError::Quarantined { .. }
            | IngestError::Store(_)
            | IngestError::Catalogue(_)
            | IngestError::Task(_) => tracing::error!(vehicle = %self.vehicle, "ingest: {msg}"),
            _ => tracing::warn!(vehicle = %self.vehicle, "ingest: {msg}"),
        }
        self.quiet.insert(subject.to_string(), msg);
    }

    async fn sleep(&self, d: Duration) -> Result<(), IngestError> {
        let mut stop = self.stop.clone();
        tokio::select! {
            () = tokio::time::sleep(d) => Ok(()),
            _ = stop.wait_for(|s| *s) => Err(IngestError::Stopped),
        }
    }

    async fn query_once(&self, selector: &str, payload: Option<&[u8]>) -> Result<Vec<u8>, Failure> {
        let timeout = Duration::from_millis(self.config.query_timeout_ms);
        let mut get = self
            .session
            .get(selector)
            // One replier; None hands over its reply at once instead of at the query's end.
            .consolidation(ConsolidationMode::None)
            .timeout(timeout);
        if let Some(p) = payload {
            get = get.payload(p.to_vec());
        }
        let mut stop = self.stop.clone();
        let work = async {
            let replies = get.await.map_err(|e| Failure::Zenoh(e.to_string()))?;
            // Zenoh ends the query itself at `timeout`; the margin only guards against that
            // never happening.
            match tokio::time::timeout(timeout + Duration::from_secs(1), replies.recv_async()).await
            {
                Err(_) => Err(Failure::Timeout),
                Ok(Err(_)) => Err(Failure::NoReply),
                Ok(Ok(reply)) => match reply.result() {
                    Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
                    Err(err) => {
                        let text = err.payload().try_to_string().map_or_else(
                            |_| format!("{} bytes that are not UTF-8", err.payload().len()),
                            |s| s.into_owned(),
                        );
                        // Zenoh's own timeout arrives as this error reply (a vehicle's
                        // messages say more than one word, and a retry would be harmless).
                        if text == "Timeout" {
                            Err(Failure::Timeout)
                        } else {
                            Err(Failure::Refused(text))
                        }
                    }
                },
            }
        };
        tokio::select! {
            r = work => r,
            _ = stop.wait_for(|s| *s) => Err(Failure::Stopped),
        }
    }

    /// A query with retries and backoff for network failures.
    async fn query(&self, selector: &str, payload: Option<&[u8]>) -> Result<Vec<u8>, IngestError> {
        let attempts = self.config.query_attempts;
        let mut delay = Duration::from_millis(self.config.retry_backoff_ms);
        let max_delay = Duration::from_millis(self.config.retry_backoff_max_ms);
        let mut attempt = 1;
        loop {
            match self.query_once(selector, payload).await {
                Ok(bytes) => return Ok(bytes),
                Err(Failure::Stopped) => return Err(IngestError::Stopped),
                Err(Failure::Refused(message)) => {
                    return Err(IngestError::Refused {
                        key: selector.to_string(),
                        message,
                    });
                }
                Err(f) if attempt >= attempts => {
                    return Err(IngestError::Query {
                        key: selector.to_string(),
                        attempts,
                        failure: f.to_string(),
                    });
                }
                Err(f) => {
                    tracing::debug!(
                        vehicle = %self.vehicle,
                        %selector,
                        attempt,
                        "ingest: {f}; retrying in {delay:?}"
                    );
                    self.sleep(delay).await?;
                    delay = (delay * 2).min(max_delay);
                    attempt += 1;
                }
            }
        }
    }

    async fn poll(&mut self) -> Result<(), IngestError> {
        let key = self.keys.spool_index();
        let bytes = self.query(&key, None).await?;
        let index = SegmentIndex::decode(bytes.as_slice()).map_err(|e| IngestError::Protocol {
            key: key.clone(),
            detail: format!("the reply is not a roadrunner.v1.SegmentIndex ({e})"),
        })?;
        if index.vehicle_id != self.vehicle {
            return Err(IngestError::Protocol {
                key,
                detail: format!("the index is of vehicle `{}`", index.vehicle_id),
            });
        }
        tracing::debug!(
            vehicle = %self.vehicle,
            pending = index.pending.len(),
            marked = index.marked.len(),
            acked_on_disk = index.acked_on_disk,
            "ingest: index"
        );
        let marked: HashSet<&str> = index.marked.iter().map(String::as_str).collect();
        for m in &index.pending {
            let subject = format!("segment {}", m.segment_id);
            match self
                .segment(m, marked.contains(m.segment_id.as_str()))
                .await
            {
                Ok(()) => {
                    self.quiet.remove(&subject);
                }
                Err(IngestError::Stopped) => return Err(IngestError::Stopped),
                Err(e) if e.is_transport() => return Err(e),
                Err(e) => self.note(&subject, &e),
            }
        }
        // Forget problems of segments the vehicle no longer offers.
        let offered: HashSet<String> = index
            .pending
            .iter()
            .map(|m| format!("segment {}", m.segment_id))
            .collect();
        self.quiet
            .retain(|subject, _| subject == "poll" || offered.contains(subject));
        Ok(())
    }

    async fn blocking<T: Send + 'static>(
        &self,
        f: impl FnOnce(&Store) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, IngestError> {
        let store = self.store.clone();
        // Hashing and fsync take long for large segments; they must not hold a runtime worker.
        tokio::task::spawn_blocking(move || f(&store))
            .await
            .map_err(|e| IngestError::Task(e.to_string()))?
            .map_err(IngestError::from)
    }

    /// Stores, catalogues and acknowledges one offered segment; `marked`: the vehicle says it
    /// holds a marked clip.
    async fn segment(&mut self, m: &SegmentManifest, marked: bool) -> Result<(), IngestError> {
        let vehicle = self.vehicle.clone();
        crate::manifest::validate(m, &vehicle, self.config.max_segment_bytes).map_err(
            |source| IngestError::Manifest {
                vehicle: vehicle.clone(),
                source,
            },
        )?;
        let id = m.segment_id.clone();
        if let Some(path) = self.store.quarantined(&vehicle, &id)? {
            return Err(IngestError::Quarantined {
                vehicle,
                segment_id: id,
                path,
            });
        }
        let fetched = match self.store.lookup(&vehicle, &id)? {
            Some(stored) if stored == m.sha256 => {
                if !self.store.has_blob(&stored)? {
                    return Err(StoreError::Damaged {
                        path: self.store.record_path(&vehicle, &id)?,
                        detail: format!("it names blob {stored}, which is missing"),
                    }
                    .into());
                }
                tracing::info!(%vehicle, segment = %id, "ingest: segment stored earlier; acknowledging it again");
                false
            }
            Some(stored) => {
                return Err(StoreError::Conflict {
                    vehicle,
                    segment_id: id,
                    stored,
                    offered: m.sha256.clone(),
                }
                .into());
            }
            None if self.store.has_blob(&m.sha256)? => {
                let owned = m.clone();
                let v = vehicle.clone();
                let record = self
                    .blocking(move |s| s.record_existing(&v, &owned))
                    .await?;
                bump(&self.counters.segments_already_held, 1);
                tracing::info!(
                    %vehicle,
                    segment = %id,
                    sha256 = %record.sha256,
                    "ingest: these bytes are stored already; recorded the segment without fetching it"
                );
                false
            }
            None => {
                self.fetch(m).await?;
                true
            }
        };
        self.catalogue(m, marked).await?;
        self.ack(m, !fetched).await
    }

    /// Records the stored segment `m` in the catalogue and flushes it (for a segment catalogued
    /// before, only a new mark is recorded).
    async fn catalogue(&self, m: &SegmentManifest, marked: bool) -> Result<(), IngestError> {
        let Some(catalogue) = self.catalogue.clone() else {
            return Ok(());
        };
        let mut record = SegmentRecord::from_manifest(m, crate::fsutil::now_unix_ms());
        record.vehicle = self.vehicle.clone();
        record.marked = marked;
        let added = tokio::task::spawn_blocking(move || catalogue.record_segment(&record))
            .await
            .map_err(|e| IngestError::Task(e.to_string()))?
            .map_err(|e| IngestError::Catalogue(e.to_string()))?;
        if added {
            bump(&self.counters.segments_catalogued, 1);
        }
        Ok(())
    }

    async fn fetch(&mut self, m: &SegmentManifest) -> Result<IngestRecord, IngestError> {
        let vehicle = self.vehicle.clone();
        let id = m.segment_id.clone();
        let size = m.size_bytes;
        let mut fetched_again = false;
        loop {
            let mut part = self.store.open_part(&vehicle, &id, size)?;
            if !part.is_empty() {
                tracing::info!(
                    %vehicle,
                    segment = %id,
                    "ingest: resuming segment {id} at byte {} of {size}",
                    part.len()
                );
            }
            let resumed_at = part.len();
            let started = Instant::now();
            let mut received = 0u64;
            while part.len() < size {
                let offset = part.len();
                let want = self.config.chunk_bytes.min(size - offset);
                let selector = format!(
                    "{}?offset={offset};length={want}",
                    self.keys.spool_segment(&id)
                );
                let bytes = self.query(&selector, None).await?;
                let n = bytes.len() as u64;
                if n > want {
                    return Err(IngestError::Protocol {
                        key: selector,
                        detail: format!("{n} bytes for a request of {want}"),
                    });
                }
                part.append(&bytes)?;
                received += n;
                bump(&self.counters.bytes_fetched, n);
                if n < want {
                    // The vehicle's file ends here: the check below tells whether that is
                    // where the manifest says it ends.
                    break;
                }
            }
            drop(part);
            let elapsed = started.elapsed();
            let owned = m.clone();
            let v = vehicle.clone();
            let verdict = self.blocking(move |s| s.store_part(&v, &owned)).await?;
            match verdict {
                PartVerdict::Stored(record) => {
                    bump(&self.counters.segments_stored, 1);
                    let mbps = received as f64 / elapsed.as_secs_f64().max(1e-6) / 1e6;
                    tracing::info!(
                        %vehicle,
                        segment = %id,
                        sha256 = %record.sha256,
                        resumed_at,
                        "stored segment {id} from {vehicle} ({size} bytes, {mbps:.1} MB/s)"
                    );
                    return Ok(record);
                }
                PartVerdict::Defective(defect)
                    if defect.may_be_transfer_error() && !fetched_again =>
                {
                    tracing::warn!(
                        %vehicle,
                        segment = %id,
                        "ingest: segment {id} failed its check ({defect}); fetching it again from the start"
                    );
                    self.store.discard_part(&vehicle, &id)?;
                    fetched_again = true;
                }
                PartVerdict::Defective(defect) => {
                    let owned = m.clone();
                    let v = vehicle.clone();
                    let d = defect.clone();
                    let entry = self
                        .blocking(move |s| s.quarantine_part(&v, &owned, &d))
                        .await?;
                    bump(&self.counters.quarantined, 1);
                    tracing::error!(
                        %vehicle,
                        segment = %id,
                        path = %entry.path.display(),
                        "ingest: QUARANTINED segment {id} from {vehicle}: {defect}"
                    );
                    let e = IngestError::Quarantined {
                        vehicle,
                        segment_id: id.clone(),
                        path: entry.path,
                    };
                    // Logged just now in full; the poll loop need not repeat it.
                    self.quiet.insert(format!("segment {id}"), e.to_string());
                    return Err(e);
                }
            }
        }
    }

    async fn ack(&mut self, m: &SegmentManifest, duplicate: bool) -> Result<(), IngestError> {
        let ack = SegmentAck {
            segment_id: m.segment_id.clone(),
            sha256: m.sha256.clone(),
            hub_id: self.config.hub_id.clone(),
            duplicate,
        };
        let key = self.keys.spool_ack(&m.segment_id);
        let result = self.query(&key, Some(&ack.encode_to_vec())).await;
        if let Err(IngestError::Refused { .. }) = &result {
            bump(&self.counters.acks_refused, 1);
        }
        result?;
        bump(&self.counters.acks_sent, 1);
        tracing::info!(
            vehicle = %self.vehicle,
            segment = %m.segment_id,
            duplicate,
            "ingest: acknowledged"
        );
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn the_configuration_names_what_is_wrong() {
        let c = IngestConfig::default();
        c.validate().unwrap();
        assert_eq!(c.chunk_bytes, 1 << 20);
        assert!(c.accepts("anyone"));
        let only = IngestConfig {
            accept: vec!["veh-1".into()],
            ..c.clone()
        };
        assert!(only.accepts("veh-1") && !only.accepts("veh-2"));
        let big = IngestConfig {
            chunk_bytes: (4 << 20) + 1,
            ..c.clone()
        };
        let e = big.validate().unwrap_err().to_string();
        assert!(
            e.contains("chunk_bytes = 4194305") && e.contains("4194304"),
            "{e}"
        );
        let bad_vehicle = IngestConfig {
            accept: vec!["veh/1".into()],
            ..c.clone()
        };
        assert!(
            bad_vehicle
                .validate()
                .unwrap_err()
                .to_string()
                .contains("veh/1")
        );
        let parsed: IngestConfig =
            serde_json::from_str(r#"{"hub_id":"hub-a","poll_interval_ms":250}"#).unwrap();
        assert_eq!(parsed.hub_id, "hub-a");
        assert_eq!(parsed.poll_interval_ms, 250);
        assert_eq!(parsed.query_timeout_ms, 10_000);
        assert!(serde_json::from_str::<IngestConfig>(r#"{"poll_ms":1}"#).is_err());
    }
}
