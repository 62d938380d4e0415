//! The vehicle's spool: everything the hub needs for labels and retraining, written into MCAP
//! segments that survive crashes, rotate by size and time, and are evicted only once the hub has
//! acknowledged them.
//!
//! # Layout of the spool directory
//!
//! ```text
//! <dir>/segments/<segment_id>.mcap           a finalised segment (zstd-chunked, indexed MCAP)
//! <dir>/segments/<segment_id>.manifest.pb    its SegmentManifest (protobuf); written after the
//!                                            .mcap is in place: a segment counts once this exists
//! <dir>/segments/<segment_id>.mcap.tmp-*     the open segment (gridmap's writer's temporary name)
//! <dir>/acked/<segment_id>                   the hub acknowledged the segment: it may be evicted
//! <dir>/state.json                           next sequence number and gaps not yet in a manifest
//! <dir>/clips.json                           clips marked for upload first (see below)
//! ```
//!
//! # Crash safety
//!
//! A segment is written under a temporary name and renamed after fsync ([`RecordingWriter`]);
//! its manifest is written to a temporary file, fsynced and renamed after that, so a manifest
//! always describes a complete file. The open segment's chunks go to the operating system every
//! [`SpoolConfig::flush_interval_ns`] of log time, so a `kill -9` costs at most that much.
//! [`Spooler::open`] finishes what a crash left: a temporary segment is salvaged up to its last
//! complete chunk ([`RecordingReader::recover`]) into a finalised segment tagged `recovered`, a
//! segment without a manifest gets one, and stray temporary manifests are deleted.
//!
//! # Quota and gaps
//!
//! The spool never holds more than [`SpoolConfig::quota_bytes`]: finalised segments at their file
//! size plus the open segment at its uncompressed message bytes (an upper bound). To make room it
//! evicts acknowledged segments, oldest first, and nothing else. When the quota is full of
//! unacknowledged data, or the directory cannot be written, messages are dropped and the span is
//! recorded as a [`SpoolGap`]: it goes into the manifest of the next segment that is finalised and
//! onto that segment's [`GAP_TOPIC`], and it is kept in `state.json` until then, so neither a
//! restart nor the eventual upload hides it.
//!
//! # Marked clips
//!
//! [`Spooler::mark_clip`] records a span of log time worth uploading before the rest (a shadow
//! disagreement); a finalised segment whose time range overlaps one is [`SegmentEntry::marked`],
//! and the upload index offers it first. The clips live in `clips.json` (rewritten atomically on
//! every mark), not in the manifests: a clip reaches into the future, so it can mark a segment
//! that is finalised long after, and it can mark one finalised long before, whose manifest must
//! not change. A clip that ends before the oldest segment still on disk can mark nothing any more
//! and is dropped, which keeps the file as small as the spool's backlog.

use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};

use gridmap::recording::{
    RecordingError, RecordingReader, RecordingSummary, RecordingWriter, WriterOptions,
};
use prost::{Message, Name};
use rr_proto::roadrunner::v1::{Odometry, SegmentManifest, SpoolGap, TopicCount};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Topic on which a segment carries the gaps recorded before it ([`SpoolGap`] messages).
pub const GAP_TOPIC: &str = "/spool/gap";

/// Tag of a segment salvaged from a crashed writer.
pub const RECOVERED_TAG: &str = "recovered";

const SEGMENT_EXT: &str = "mcap";
const MANIFEST_SUFFIX: &str = ".manifest.pb";
const STATE_FILE: &str = "state.json";
const CLIPS_FILE: &str = "clips.json";
/// Most clips kept; beyond it the oldest go (a clip is at least a few seconds, so this is hours
/// of continuous disagreement, far more than a spool's backlog).
const MAX_CLIPS: usize = 4096;
/// Most latched messages kept (a drive has a handful of static transforms).
const MAX_LATCHED: usize = 256;

/// Errors of the spool.
#[derive(Debug, thiserror::Error)]
pub enum SpoolError {
    /// A file operation failed.
    #[error("spool: cannot {action} `{path}`: {source}")]
    Io {
        /// What was being done.
        action: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        source: io::Error,
    },
    /// Writing or reading a segment failed.
    #[error("spool: {0}")]
    Recording(#[from] RecordingError),
    /// A file in the spool is not what its name says.
    #[error("spool: `{path}` is damaged: {detail}; move it out of the spool directory")]
    Damaged {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// The configuration cannot work.
    #[error("spool: invalid configuration: {0}")]
    Config(String),
    /// Another process has the spool open.
    #[error("spool: `{0}` is in use by another process (an rr-edge still running?); stop it first")]
    Locked(PathBuf),
    /// A segment id that the spool does not hold.
    #[error("spool: no finalised segment `{0}`")]
    UnknownSegment(String),
    /// A clip whose end is before its start.
    #[error("spool: clip {start_ns}..{end_ns} ns ends before it starts; give the start first")]
    InvalidClip {
        /// The start given, ns.
        start_ns: u64,
        /// The end given, ns.
        end_ns: u64,
    },
}

impl SpoolError {
    fn io(action: &'static str, path: &Path, source: io::Error) -> Self {
        Self::Io {
            action,
            path: path.to_path_buf(),
            source,
        }
    }
}

/// What a segment file may hold beyond its messages' bytes when compression gains nothing:
/// header, schemas, channels, chunk headers and indexes, the summary. The open segment counts
/// against the quota at this upper bound, so the finalised file can never push the spool over.
const SEGMENT_OVERHEAD_BYTES: u64 = 64 << 10;
/// Per message: the record header and its message-index entry (about 40 bytes in MCAP).
const MESSAGE_OVERHEAD_BYTES: u64 = 64;

/// Settings of a [`Spooler`].
#[derive(Debug, Clone, PartialEq)]
pub struct SpoolConfig {
    /// The spool directory (created if missing).
    pub dir: PathBuf,
    /// Vehicle id written into every manifest.
    pub vehicle_id: String,
    /// Drive (recording session) id written into every manifest.
    pub drive_id: String,
    /// A segment is finalised once its uncompressed message bytes reach this.
    pub max_segment_bytes: u64,
    /// A segment is finalised once it spans this much log time, ns.
    pub max_segment_duration_ns: u64,
    /// Most bytes the spool may hold on disk.
    pub quota_bytes: u64,
    /// Target MCAP chunk size (uncompressed), bytes.
    pub chunk_bytes: u64,
    /// The open chunk goes to the OS at least this often in log time, ns: what a crash can cost.
    pub flush_interval_ns: u64,
    /// zstd level of the chunks.
    pub compression_level: u32,
    /// Tags copied into every manifest, e.g. `ecoregion=oak_savanna`.
    pub tags: Vec<String>,
    /// Topics published once per drive (static transforms): every message seen on them is
    /// written again at the start of each later segment, so a segment is usable on its own.
    pub latched_topics: Vec<String>,
}

impl SpoolConfig {
    /// A configuration with the defaults of `deploy/edge.toml`: 256 MiB or 60 s segments, 4 MiB
    /// chunks flushed every second, a 20 GiB quota.
    pub fn new(dir: impl Into<PathBuf>, vehicle_id: &str, drive_id: &str) -> Self {
        Self {
            dir: dir.into(),
            vehicle_id: vehicle_id.to_string(),
            drive_id: drive_id.to_string(),
            max_segment_bytes: 256 << 20,
            max_segment_duration_ns: 60_000_000_000,
            quota_bytes: 20 << 30,
            chunk_bytes: 4 << 20,
            flush_interval_ns: 1_000_000_000,
            compression_level: 1,
            tags: Vec::new(),
            latched_topics: vec!["/tf_static".to_string()],
        }
    }

    fn validate(&self) -> Result<(), SpoolError> {
        let id_ok = crate::keys::valid_id;
        if !id_ok(&self.vehicle_id) {
            return Err(SpoolError::Config(format!(
                "vehicle id `{}` must be 1-64 characters of [A-Za-z0-9_-]",
                self.vehicle_id
            )));
        }
        if !id_ok(&self.drive_id) {
            return Err(SpoolError::Config(format!(
                "drive id `{}` must be 1-64 characters of [A-Za-z0-9_-]",
                self.drive_id
            )));
        }
        if self.max_segment_bytes == 0 || self.max_segment_duration_ns == 0 {
            return Err(SpoolError::Config(
                "segment size and duration limits must be above 0".into(),
            ));
        }
        if self.chunk_bytes == 0 || self.flush_interval_ns == 0 {
            return Err(SpoolError::Config(
                "chunk size and flush interval must be above 0".into(),
            ));
        }
        if self.quota_bytes < self.max_segment_bytes {
            return Err(SpoolError::Config(format!(
                "the quota ({} bytes) must hold at least one segment ({} bytes)",
                self.quota_bytes, self.max_segment_bytes
            )));
        }
        Ok(())
    }
}

/// A finalised segment as the spool lists it.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentEntry {
    /// Its manifest.
    pub manifest: SegmentManifest,
    /// Path of the `.mcap` file.
    pub path: PathBuf,
    /// Whether the hub acknowledged it.
    pub acked: bool,
    /// Whether its time range overlaps a clip marked with [`Spooler::mark_clip`]: the upload
    /// offers it before the others.
    pub marked: bool,
}

/// A span of log time marked for upload first, as `clips.json` keeps it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MarkedClip {
    /// First instant of the clip, ns of log time.
    pub start_ns: u64,
    /// Last instant of the clip, ns of log time.
    pub end_ns: u64,
    /// Why it was marked (e.g. the disagreement event's reason).
    pub reason: String,
}

impl MarkedClip {
    /// Whether the clip overlaps the closed range `[start_ns, end_ns]`.
    pub fn overlaps(&self, start_ns: u64, end_ns: u64) -> bool {
        self.start_ns <= end_ns && start_ns <= self.end_ns
    }
}

/// The content of `clips.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct ClipsFile {
    clips: Vec<MarkedClip>,
}

/// What [`Spooler::open`] found and repaired.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OpenReport {
    /// Finalised segments present.
    pub segments: usize,
    /// Of those, acknowledged.
    pub acked: usize,
    /// Temporary segments salvaged into finalised ones: (segment id, messages kept, bytes lost).
    pub recovered: Vec<(String, u64, u64)>,
    /// Temporary segments with nothing to salvage, deleted.
    pub discarded_empty: usize,
    /// Segments that had no manifest and got one.
    pub manifests_rebuilt: usize,
    /// Gaps carried over from the previous run, not yet in a manifest.
    pub pending_gaps: usize,
}

/// What happened to one message given to [`Spooler::write_raw`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WriteOutcome {
    /// It is in the open segment.
    Written,
    /// It was dropped and counted in the open gap (quota full of unacknowledged data).
    Dropped,
}

/// Counters of a running spool, for the agent's status.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SpoolStats {
    /// Messages written.
    pub messages_written: u64,
    /// Messages dropped into gaps.
    pub messages_dropped: u64,
    /// Segments finalised by this process.
    pub segments_finalised: u64,
    /// Segments evicted by this process.
    pub segments_evicted: u64,
    /// Write errors (unwritable directory, full disk).
    pub write_errors: u64,
    /// Bytes the spool holds now (finalised files plus the open segment's upper bound).
    pub used_bytes: u64,
    /// Bytes in finalised segments the hub has not acknowledged.
    pub pending_bytes: u64,
    /// Finalised segments the hub has not acknowledged.
    pub pending_segments: u64,
    /// Clips marked for upload first by this process.
    pub clips_marked: u64,
    /// Of the unacknowledged segments, those holding a marked clip.
    pub pending_marked: u64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct GapRecord {
    start_ns: u64,
    end_ns: u64,
    reason: String,
    dropped_messages: u64,
}

impl GapRecord {
    fn to_proto(&self) -> SpoolGap {
        SpoolGap {
            start: Some(rr_proto::timestamp_from_nanos(self.start_ns)),
            end: Some(rr_proto::timestamp_from_nanos(self.end_ns)),
            reason: self.reason.clone(),
            dropped_messages: self.dropped_messages,
        }
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct SpoolState {
    next_sequence: u64,
    /// Closed gaps waiting for the next manifest.
    pending_gaps: Vec<GapRecord>,
    /// The gap still open when the state was saved.
    open_gap: Option<GapRecord>,
}

/// Statistics of the open segment, for its manifest.
#[derive(Debug, Default)]
struct OpenStats {
    start_ns: Option<u64>,
    end_ns: u64,
    message_bytes: u64,
    /// Messages in the segment.
    messages: u64,
    last_flush_ns: u64,
    bytes_since_flush: u64,
    odometry: Option<(f64, f64)>,
    /// Gaps this segment carries (already written onto its gap topic).
    gaps: Vec<GapRecord>,
}

struct OpenSegment {
    writer: RecordingWriter,
    segment_id: String,
    sequence: u64,
    stats: OpenStats,
}

/// Writes the spool; one per agent process (the directory is not shared).
pub struct Spooler {
    config: SpoolConfig,
    segments_dir: PathBuf,
    acked_dir: PathBuf,
    state: SpoolState,
    /// Finalised segments by sequence number.
    finalised: BTreeMap<u64, SegmentEntry>,
    /// Clips marked for upload first, as in `clips.json`, oldest first.
    clips: Vec<MarkedClip>,
    open: Option<OpenSegment>,
    /// Cumulative odometry distance at the end of the last finalised segment, so the next one
    /// counts the stretch between its first odometry message and the previous one's last.
    last_odometry_m: Option<f64>,
    /// Log time at which the open gap was last saved.
    last_gap_save_ns: u64,
    /// Messages of the latched topics so far: (topic, schema, data).
    latched: Vec<(String, String, Vec<u8>)>,
    stats: SpoolStats,
    /// Held while the spool is open: repair must never touch a live writer's files.
    _lock: SpoolLock,
}

impl std::fmt::Debug for Spooler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Spooler")
            .field("dir", &self.config.dir)
            .field("segments", &self.finalised.len())
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl Spooler {
    /// Opens (creating if needed) the spool in `config.dir` and repairs what a crash left.
    pub fn open(config: SpoolConfig) -> Result<(Self, OpenReport), SpoolError> {
        config.validate()?;
        let segments_dir = config.dir.join("segments");
        let acked_dir = config.dir.join("acked");
        for d in [&config.dir, &segments_dir, &acked_dir] {
            fs::create_dir_all(d).map_err(|e| SpoolError::io("create directory", d, e))?;
        }
        let lock = SpoolLock::acquire(&config.dir)?;
        let state = load_state(&config.dir.join(STATE_FILE))?;
        let clips = load_clips(&config.dir.join(CLIPS_FILE))?;
        let mut spool = Self {
            config,
            segments_dir,
            acked_dir,
            state,
            finalised: BTreeMap::new(),
            clips,
            open: None,
            last_odometry_m: None,
            last_gap_save_ns: 0,
            latched: Vec::new(),
            stats: SpoolStats::default(),
            _lock: lock,
        };
        let mut report = OpenReport::default();
        if let Some(mut gap) = spool.state.open_gap.take() {
            gap.reason = format!("{} (then the agent stopped)", gap.reason);
            spool.state.pending_gaps.push(gap);
        }
        spool.repair(&mut report)?;
        if spool.prune_clips() {
            spool.save_clips()?;
        }
        report.segments = spool.finalised.len();
        report.acked = spool.finalised.values().filter(|s| s.acked).count();
        report.pending_gaps = spool.state.pending_gaps.len();
        spool.save_state()?;
        spool.refresh_stats();
        Ok((spool, report))
    }

    /// The configuration.
    pub fn config(&self) -> &SpoolConfig {
        &self.config
    }

    /// Counters and usage.
    pub fn stats(&self) -> SpoolStats {
        self.stats
    }

    /// Finalised segments, oldest first.
    pub fn segments(&self) -> impl Iterator<Item = &SegmentEntry> {
        self.finalised.values()
    }

    /// Finalised segments the hub has not acknowledged, oldest first: the upload queue.
    pub fn pending(&self) -> impl Iterator<Item = &SegmentEntry> {
        self.finalised.values().filter(|s| !s.acked)
    }

    /// Clips marked for upload first that can still mark a segment, oldest first.
    pub fn clips(&self) -> &[MarkedClip] {
        &self.clips
    }

    /// Marks `[start_ns, end_ns]` of log time for upload first: every finalised segment that
    /// overlaps it is [`SegmentEntry::marked`] now, the open one and later ones when they are
    /// finalised. Durable when it returns (`clips.json` is rewritten atomically); a clip that
    /// can mark nothing any more (it ends before every segment on disk) is not kept.
    pub fn mark_clip(
        &mut self,
        start_ns: u64,
        end_ns: u64,
        reason: &str,
    ) -> Result<(), SpoolError> {
        if end_ns < start_ns {
            return Err(SpoolError::InvalidClip { start_ns, end_ns });
        }
        let clip = MarkedClip {
            start_ns,
            end_ns,
            reason: reason.to_string(),
        };
        let mut clips = self.clips.clone();
        if !clips.contains(&clip) {
            clips.push(clip.clone());
        }
        let oldest = self.oldest_start_ns();
        let mut kept = clips.clone();
        retain_live_clips(&mut kept, oldest);
        write_atomically(&self.config.dir.join(CLIPS_FILE), &clips_json(&kept)?)?;
        // Only once the file holds it: a mark the caller saw succeed survives a crash.
        self.clips = kept;
        let mut newly = Vec::new();
        for s in self.finalised.values_mut() {
            if !s.marked && segment_overlaps(&s.manifest, &clip) {
                s.marked = true;
                newly.push(s.manifest.segment_id.clone());
            }
        }
        self.stats.clips_marked += 1;
        self.refresh_stats();
        tracing::info!(
            start_ns,
            end_ns,
            reason,
            segments = ?newly,
            "spool: clip marked for upload first"
        );
        Ok(())
    }

    /// Start of the oldest segment still on disk (finalised or open); `None` for an empty spool.
    fn oldest_start_ns(&self) -> Option<u64> {
        let finalised = self
            .finalised
            .values()
            .filter_map(|s| s.manifest.start_time.as_ref())
            .filter_map(rr_proto::timestamp_to_nanos);
        let open = self.open.as_ref().and_then(|o| o.stats.start_ns);
        finalised.chain(open).min()
    }

    /// Drops the clips that can mark nothing any more; true when any went.
    fn prune_clips(&mut self) -> bool {
        let before = self.clips.len();
        let oldest = self.oldest_start_ns();
        retain_live_clips(&mut self.clips, oldest);
        self.clips.len() != before
    }

    fn save_clips(&self) -> Result<(), SpoolError> {
        write_atomically(&self.config.dir.join(CLIPS_FILE), &clips_json(&self.clips)?)
    }

    /// Whether `manifest`'s time range overlaps a marked clip.
    fn is_marked(&self, manifest: &SegmentManifest) -> bool {
        self.clips.iter().any(|c| segment_overlaps(manifest, c))
    }

    /// Appends a message; see [`Self::write_raw`].
    pub fn write<M: Message + Name>(
        &mut self,
        topic: &str,
        log_time_ns: u64,
        msg: &M,
    ) -> Result<WriteOutcome, SpoolError> {
        self.write_raw(topic, &M::full_name(), log_time_ns, &msg.encode_to_vec())
    }

    /// Appends an encoded protobuf message of type `schema_name`. Rotates the segment when it is
    /// full, evicts acknowledged segments when the quota requires it, and drops the message into
    /// a recorded gap when the quota is full of unacknowledged data. An error (the directory
    /// became unwritable, the disk is full) also opens a gap; the next call tries again with a
    /// fresh segment.
    pub fn write_raw(
        &mut self,
        topic: &str,
        schema_name: &str,
        log_time_ns: u64,
        data: &[u8],
    ) -> Result<WriteOutcome, SpoolError> {
        let result = self.try_write(topic, schema_name, log_time_ns, data);
        match result {
            Ok(WriteOutcome::Dropped) => {
                self.note_drop(log_time_ns, "quota full of unacknowledged segments");
                Ok(WriteOutcome::Dropped)
            }
            Ok(WriteOutcome::Written) => Ok(WriteOutcome::Written),
            Err(e) => {
                self.stats.write_errors += 1;
                // The writer may be half-broken: let it go (its temporary file stays and is
                // salvaged by the next open) and start afresh on the next message.
                drop(self.open.take());
                self.note_drop(log_time_ns, &format!("spool write failed: {e}"));
                Err(e)
            }
        }
    }

    fn try_write(
        &mut self,
        topic: &str,
        schema_name: &str,
        log_time_ns: u64,
        data: &[u8],
    ) -> Result<WriteOutcome, SpoolError> {
        if let Some(open) = &self.open {
            let s = &open.stats;
            let span = s.start_ns.map_or(0, |t0| log_time_ns.saturating_sub(t0));
            if s.message_bytes + data.len() as u64 > self.config.max_segment_bytes
                || span >= self.config.max_segment_duration_ns
            {
                self.finalise_open()?;
            }
        }
        let need = data.len() as u64
            + MESSAGE_OVERHEAD_BYTES
            + if self.open.is_none() {
                SEGMENT_OVERHEAD_BYTES
            } else {
                0
            };
        if !self.make_room(need)? {
            // A full open segment still counts at its uncompressed upper bound; finalising it
            // replaces that by its real size and may be enough.
            if self.open.is_some() {
                self.finalise_open()?;
                if !self.make_room(need + SEGMENT_OVERHEAD_BYTES)? {
                    return Ok(WriteOutcome::Dropped);
                }
            } else {
                return Ok(WriteOutcome::Dropped);
            }
        }
        let is_latched_copy = self.config.latched_topics.iter().any(|t| t == topic)
            && self
                .latched
                .iter()
                .any(|(t, _, d)| t == topic && d.as_slice() == data);
        if self.open.is_none() {
            self.start_segment(log_time_ns)?;
            self.write_latched(log_time_ns)?;
            if is_latched_copy {
                // write_latched has just written this very message.
                self.stats.messages_written += 1;
                return Ok(WriteOutcome::Written);
            }
        }
        if let Some(gap) = self.state.open_gap.take() {
            self.state.pending_gaps.push(gap);
        }
        self.move_pending_gaps_into_open()?;
        let Some(open) = self.open.as_mut() else {
            return Err(SpoolError::Config(
                "no open segment after starting one".into(),
            ));
        };
        open.writer
            .write_raw(topic, schema_name, log_time_ns, log_time_ns, data)?;
        if !is_latched_copy
            && self.latched.len() < MAX_LATCHED
            && self.config.latched_topics.iter().any(|t| t == topic)
        {
            self.latched
                .push((topic.to_string(), schema_name.to_string(), data.to_vec()));
        }
        let s = &mut open.stats;
        s.start_ns = Some(s.start_ns.map_or(log_time_ns, |t| t.min(log_time_ns)));
        s.end_ns = s.end_ns.max(log_time_ns);
        s.message_bytes += data.len() as u64;
        s.messages += 1;
        s.bytes_since_flush += data.len() as u64;
        if schema_name == Odometry::full_name() {
            if let Ok(odom) = Odometry::decode(data) {
                let d = odom.distance_travelled_m;
                if d.is_finite() {
                    let (lo, hi) = s.odometry.unwrap_or((self.last_odometry_m.unwrap_or(d), d));
                    s.odometry = Some((lo.min(d), hi.max(d)));
                }
            }
        }
        if s.bytes_since_flush >= self.config.chunk_bytes
            || log_time_ns.saturating_sub(s.last_flush_ns) >= self.config.flush_interval_ns
        {
            open.writer.flush_chunk()?;
            s.bytes_since_flush = 0;
            s.last_flush_ns = log_time_ns;
        }
        self.stats.messages_written += 1;
        self.stats.used_bytes += data.len() as u64;
        Ok(WriteOutcome::Written)
    }

    /// Records messages lost before they reached the spool (e.g. the agent's spool queue was
    /// full) as a closed gap; it goes into the next finalised segment like any other.
    pub fn record_gap(&mut self, start_ns: u64, end_ns: u64, dropped: u64, reason: &str) {
        self.stats.messages_dropped += dropped;
        self.state.pending_gaps.push(GapRecord {
            start_ns,
            end_ns,
            reason: reason.to_string(),
            dropped_messages: dropped,
        });
        if let Err(e) = self.save_state() {
            tracing::warn!("spool: gap kept in memory only: {e}");
        }
    }

    fn note_drop(&mut self, log_time_ns: u64, reason: &str) {
        self.stats.messages_dropped += 1;
        let newly_opened = match &mut self.state.open_gap {
            Some(gap) if gap.reason == reason => {
                gap.start_ns = gap.start_ns.min(log_time_ns);
                gap.end_ns = gap.end_ns.max(log_time_ns);
                gap.dropped_messages += 1;
                false
            }
            _ => {
                if let Some(old) = self.state.open_gap.take() {
                    self.state.pending_gaps.push(old);
                }
                self.state.open_gap = Some(GapRecord {
                    start_ns: log_time_ns,
                    end_ns: log_time_ns,
                    reason: reason.to_string(),
                    dropped_messages: 1,
                });
                true
            }
        };
        if newly_opened {
            tracing::warn!(reason, "spool: dropping messages; the gap is recorded");
        }
        // Saved when it opens and then once a second of log time: a crash loses at most the
        // last second of the count. Saving may fail for the same reason the write did; the gap
        // then lives in memory and is saved by the next successful write.
        if newly_opened || log_time_ns.saturating_sub(self.last_gap_save_ns) >= 1_000_000_000 {
            self.last_gap_save_ns = log_time_ns;
            let _ = self.save_state();
        }
    }

    /// Writes gaps waiting in the state onto the open segment's gap topic, so the segment that
    /// follows a gap carries it in its data as well as in its manifest.
    fn move_pending_gaps_into_open(&mut self) -> Result<(), SpoolError> {
        if self.state.pending_gaps.is_empty() {
            return Ok(());
        }
        let Some(open) = self.open.as_mut() else {
            return Ok(());
        };
        let gaps = std::mem::take(&mut self.state.pending_gaps);
        for gap in &gaps {
            let stamp = gap.end_ns;
            open.writer.write_raw(
                GAP_TOPIC,
                &SpoolGap::full_name(),
                stamp,
                stamp,
                &gap.to_proto().encode_to_vec(),
            )?;
        }
        open.stats.gaps.extend(gaps);
        // The gaps now live in the open segment's temporary file, but its last chunk may not
        // survive a crash: they stay in the state file too until the segment is finalised.
        let carried = open_gaps(open);
        self.save_state_with(&carried)
    }

    /// Repeats the latched messages at the head of a new segment, stamped with its first
    /// message's time so that the segment's time range stays its own.
    fn write_latched(&mut self, log_time_ns: u64) -> Result<(), SpoolError> {
        let Some(open) = self.open.as_mut() else {
            return Ok(());
        };
        for (topic, schema, data) in &self.latched {
            open.writer
                .write_raw(topic, schema, log_time_ns, log_time_ns, data)?;
            open.stats.message_bytes += data.len() as u64;
            open.stats.messages += 1;
        }
        Ok(())
    }

    fn start_segment(&mut self, log_time_ns: u64) -> Result<(), SpoolError> {
        let sequence = self.state.next_sequence;
        let segment_id = segment_id(&self.config, sequence);
        let path = self.segment_path(&segment_id);
        let writer = RecordingWriter::create(&path, self.writer_options())?;
        self.state.next_sequence = sequence + 1;
        self.save_state()?;
        tracing::debug!(segment = %segment_id, "spool: segment opened");
        self.open = Some(OpenSegment {
            writer,
            segment_id,
            sequence,
            stats: OpenStats {
                last_flush_ns: log_time_ns,
                ..OpenStats::default()
            },
        });
        Ok(())
    }

    /// Finalises the open segment now (the agent calls this on shutdown); no-op without one.
    pub fn finalise_open(&mut self) -> Result<Option<SegmentManifest>, SpoolError> {
        let Some(open) = self.open.take() else {
            // Nothing open, but a gap may be: its count is saved once a second while it grows,
            // so save it now or the last second's drops would be missing from the record.
            if self.state.open_gap.is_some() {
                self.save_state()?;
            }
            return Ok(None);
        };
        let OpenSegment {
            writer,
            segment_id,
            sequence,
            stats,
        } = open;
        let summary = writer.finish()?;
        let distance = stats.odometry.map_or(0.0, |(lo, hi)| hi - lo);
        if let Some((_, hi)) = stats.odometry {
            self.last_odometry_m = Some(hi);
        }
        let manifest = self.write_manifest(
            &segment_id,
            sequence,
            &summary,
            distance,
            stats.gaps.iter().map(GapRecord::to_proto).collect(),
            Vec::new(),
        )?;
        self.save_state()?;
        self.stats.segments_finalised += 1;
        tracing::info!(
            segment = %segment_id,
            bytes = summary.file_bytes,
            messages = summary.message_count,
            "spool: segment finalised"
        );
        self.refresh_stats();
        Ok(Some(manifest))
    }

    fn write_manifest(
        &mut self,
        segment_id: &str,
        sequence: u64,
        summary: &RecordingSummary,
        distance_m: f64,
        gaps: Vec<SpoolGap>,
        extra_tags: Vec<String>,
    ) -> Result<SegmentManifest, SpoolError> {
        let sha256 = file_sha256(&summary.path)?;
        let (start, end) = summary
            .time_range
            .map_or((0, 0), |r| (r.start_ns, r.end_ns));
        let mut tags = self.config.tags.clone();
        tags.extend(extra_tags);
        let manifest = SegmentManifest {
            vehicle_id: self.config.vehicle_id.clone(),
            segment_id: segment_id.to_string(),
            sequence,
            start_time: Some(rr_proto::timestamp_from_nanos(start)),
            end_time: Some(rr_proto::timestamp_from_nanos(end)),
            distance_m,
            size_bytes: summary.file_bytes,
            sha256,
            topics: summary
                .topics
                .iter()
                .map(|(topic, t)| TopicCount {
                    topic: topic.clone(),
                    schema_name: t.schema_name.clone(),
                    message_count: t.message_count,
                })
                .collect(),
            tags,
            gaps,
            drive_id: self.config.drive_id.clone(),
            created: Some(rr_proto::timestamp_from_nanos(now_ns())),
        };
        let path = self.manifest_path(segment_id);
        write_atomically(&path, &manifest.encode_to_vec())?;
        let marked = self.is_marked(&manifest);
        self.finalised.insert(
            sequence,
            SegmentEntry {
                manifest: manifest.clone(),
                path: summary.path.clone(),
                acked: false,
                marked,
            },
        );
        Ok(manifest)
    }

    /// Gaps recorded but not yet written into any finalised manifest (closed ones, then the open
    /// one), for the upload index: the hub learns of a gap before its segment is finalised.
    pub fn unreported_gaps(&self) -> Vec<SpoolGap> {
        let carried = self.open.as_ref().map(open_gaps).unwrap_or_default();
        carried
            .iter()
            .chain(&self.state.pending_gaps)
            .chain(&self.state.open_gap)
            .map(GapRecord::to_proto)
            .collect()
    }

    /// Records the hub's acknowledgement of a segment (durably: the marker is fsynced), which
    /// makes it evictable. Acknowledging twice is fine.
    pub fn ack(&mut self, segment_id: &str) -> Result<(), SpoolError> {
        let Some(entry) = self
            .finalised
            .values_mut()
            .find(|s| s.manifest.segment_id == segment_id)
        else {
            return Err(SpoolError::UnknownSegment(segment_id.to_string()));
        };
        if entry.acked {
            return Ok(());
        }
        let marker = self.acked_dir.join(segment_id);
        let file = File::create(&marker).map_err(|e| SpoolError::io("create", &marker, e))?;
        file.sync_all()
            .map_err(|e| SpoolError::io("fsync", &marker, e))?;
        sync_dir(&self.acked_dir)?;
        entry.acked = true;
        self.refresh_stats();
        Ok(())
    }

    /// Evicts acknowledged segments, oldest first, until `need` more bytes fit in the quota;
    /// false when they do not fit even with every acknowledged segment gone.
    fn make_room(&mut self, need: u64) -> Result<bool, SpoolError> {
        loop {
            let used = self.used_bytes();
            if used + need <= self.config.quota_bytes {
                return Ok(true);
            }
            let Some((&seq, _)) = self.finalised.iter().find(|(_, s)| s.acked) else {
                return Ok(false);
            };
            self.evict(seq)?;
        }
    }

    fn evict(&mut self, sequence: u64) -> Result<(), SpoolError> {
        let Some(entry) = self.finalised.remove(&sequence) else {
            return Ok(());
        };
        let id = &entry.manifest.segment_id;
        // Data first, marker last: a crash in between leaves a manifest or marker without data,
        // which the next open cleans up; never an unacknowledged-looking evicted segment.
        remove_if_exists(&entry.path)?;
        remove_if_exists(&self.manifest_path(id))?;
        remove_if_exists(&self.acked_dir.join(id))?;
        sync_dir(&self.segments_dir)?;
        self.stats.segments_evicted += 1;
        tracing::info!(segment = %id, "spool: acknowledged segment evicted for quota");
        // The clips only it held can go; failing to say so costs a few bytes, never a mark.
        if self.prune_clips()
            && let Err(e) = self.save_clips()
        {
            tracing::warn!("spool: clips.json keeps clips of evicted segments: {e}");
        }
        self.refresh_stats();
        Ok(())
    }

    fn used_bytes(&self) -> u64 {
        let done: u64 = self.finalised.values().map(|s| s.manifest.size_bytes).sum();
        done + self.open.as_ref().map_or(0, |o| {
            o.stats.message_bytes
                + o.stats.messages * MESSAGE_OVERHEAD_BYTES
                + SEGMENT_OVERHEAD_BYTES
        })
    }

    fn refresh_stats(&mut self) {
        self.stats.used_bytes = self.used_bytes();
        let (count, bytes) = self
            .pending()
            .fold((0, 0), |(n, b), s| (n + 1, b + s.manifest.size_bytes));
        self.stats.pending_segments = count;
        self.stats.pending_bytes = bytes;
        self.stats.pending_marked = self.pending().filter(|s| s.marked).count() as u64;
    }

    fn writer_options(&self) -> WriterOptions {
        WriterOptions {
            chunk_size: self.config.chunk_bytes,
            compression_level: self.config.compression_level,
            ..WriterOptions::default()
        }
    }

    fn segment_path(&self, segment_id: &str) -> PathBuf {
        self.segments_dir
            .join(format!("{segment_id}.{SEGMENT_EXT}"))
    }

    fn manifest_path(&self, segment_id: &str) -> PathBuf {
        self.segments_dir
            .join(format!("{segment_id}{MANIFEST_SUFFIX}"))
    }

    fn save_state(&self) -> Result<(), SpoolError> {
        let carried = self.open.as_ref().map(open_gaps).unwrap_or_default();
        self.save_state_with(&carried)
    }

    /// Saves the state; `carried` are gaps already written into the open segment, kept in the
    /// file too so that a crash that loses the open segment's last chunk cannot lose them.
    fn save_state_with(&self, carried: &[GapRecord]) -> Result<(), SpoolError> {
        let mut state = self.state.clone();
        state.pending_gaps.splice(0..0, carried.iter().cloned());
        let json = serde_json::to_vec_pretty(&state).map_err(|e| SpoolError::Damaged {
            path: self.config.dir.join(STATE_FILE),
            detail: format!("state does not serialise: {e}"),
        })?;
        write_atomically(&self.config.dir.join(STATE_FILE), &json)
    }

    /// Finishes what a crash left in the segments directory and loads the finalised segments.
    fn repair(&mut self, report: &mut OpenReport) -> Result<(), SpoolError> {
        let mut temps = Vec::new();
        let mut mcaps = Vec::new();
        let mut manifests = Vec::new();
        let entries = fs::read_dir(&self.segments_dir)
            .map_err(|e| SpoolError::io("list", &self.segments_dir, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| SpoolError::io("list", &self.segments_dir, e))?;
            let path = entry.path();
            let Some(name) = path
                .file_name()
                .and_then(|n| n.to_str())
                .map(str::to_string)
            else {
                continue;
            };
            if name.contains(".mcap.tmp-") {
                temps.push((name, path));
            } else if name.contains(".manifest.pb.tmp-") {
                remove_if_exists(&path)?;
            } else if let Some(id) = name.strip_suffix(MANIFEST_SUFFIX) {
                manifests.push((id.to_string(), path));
            } else if let Some(id) = name.strip_suffix(".mcap") {
                mcaps.push((id.to_string(), path));
            }
        }
        let manifest_ids: std::collections::HashSet<&str> =
            manifests.iter().map(|(id, _)| id.as_str()).collect();
        let mcap_ids: std::collections::HashSet<&str> =
            mcaps.iter().map(|(id, _)| id.as_str()).collect();
        let mut max_seq = None::<u64>;
        // Segments whose manifest is missing: the crash came between the two renames.
        for (id, path) in &mcaps {
            if manifest_ids.contains(id.as_str()) {
                continue;
            }
            let sequence = parse_sequence(id).ok_or_else(|| SpoolError::Damaged {
                path: path.clone(),
                detail: "its name has no sequence number".into(),
            })?;
            let reader = RecordingReader::open(path)?;
            let (summary, distance, gaps) = summarise(&reader, path)?;
            self.write_manifest(id, sequence, &summary, distance, gaps, Vec::new())?;
            report.manifests_rebuilt += 1;
            max_seq = max_seq.max(Some(sequence));
        }
        for (id, path) in &manifests {
            if !mcap_ids.contains(id.as_str()) {
                // An eviction stopped half-way; the data is gone, so is the segment.
                remove_if_exists(path)?;
                remove_if_exists(&self.acked_dir.join(id))?;
                continue;
            }
            let bytes = fs::read(path).map_err(|e| SpoolError::io("read", path, e))?;
            let manifest =
                SegmentManifest::decode(bytes.as_slice()).map_err(|e| SpoolError::Damaged {
                    path: path.clone(),
                    detail: format!("not a SegmentManifest: {e}"),
                })?;
            let acked = self.acked_dir.join(id).exists();
            let marked = self.is_marked(&manifest);
            max_seq = max_seq.max(Some(manifest.sequence));
            self.finalised.insert(
                manifest.sequence,
                SegmentEntry {
                    path: self.segment_path(id),
                    manifest,
                    acked,
                    marked,
                },
            );
        }
        // The open segments of a crashed run: salvage what is complete.
        temps.sort();
        for (name, path) in temps {
            let Some(id) = name.split(".mcap.tmp-").next().map(str::to_string) else {
                continue;
            };
            let final_path = self.segment_path(&id);
            if final_path.exists() {
                // Finalised already (renamed copy present): the temporary file is stale.
                remove_if_exists(&path)?;
                continue;
            }
            let sequence = parse_sequence(&id).ok_or_else(|| SpoolError::Damaged {
                path: path.clone(),
                detail: "its name has no sequence number".into(),
            })?;
            let (reader, recovery) = RecordingReader::recover(&path)?;
            if recovery.messages_recovered == 0 {
                remove_if_exists(&path)?;
                report.discarded_empty += 1;
                max_seq = max_seq.max(Some(sequence));
                continue;
            }
            let mut writer = RecordingWriter::create(&final_path, self.writer_options())?;
            for msg in reader.messages() {
                let msg = msg?;
                writer.write_raw(
                    &msg.topic,
                    &msg.schema_name,
                    msg.log_time_ns,
                    msg.publish_time_ns,
                    &msg.data,
                )?;
            }
            writer.finish()?;
            let reader = RecordingReader::open(&final_path)?;
            let (summary, distance, gaps) = summarise(&reader, &final_path)?;
            // Gaps the salvaged data carries are in the manifest now; drop them from the state.
            self.state
                .pending_gaps
                .retain(|g| !gaps.iter().any(|p| same_gap(g, p)));
            self.write_manifest(
                &id,
                sequence,
                &summary,
                distance,
                gaps,
                vec![RECOVERED_TAG.to_string()],
            )?;
            remove_if_exists(&path)?;
            tracing::warn!(
                segment = %id,
                messages = recovery.messages_recovered,
                bytes_lost = recovery.bytes_lost,
                "spool: salvaged the segment open at the last crash"
            );
            report
                .recovered
                .push((id, recovery.messages_recovered, recovery.bytes_lost));
            max_seq = max_seq.max(Some(sequence));
        }
        // Stray acknowledgement markers of segments no longer here.
        let markers = fs::read_dir(&self.acked_dir)
            .map_err(|e| SpoolError::io("list", &self.acked_dir, e))?;
        for marker in markers {
            let marker = marker.map_err(|e| SpoolError::io("list", &self.acked_dir, e))?;
            let name = marker.file_name().to_string_lossy().to_string();
            if !self
                .finalised
                .values()
                .any(|s| s.manifest.segment_id == name)
            {
                remove_if_exists(&marker.path())?;
            }
        }
        if let Some(m) = max_seq {
            self.state.next_sequence = self.state.next_sequence.max(m + 1);
        }
        sync_dir(&self.segments_dir)?;
        Ok(())
    }
}

/// `<dir>/lock`, holding the owner's pid. A lock whose process is gone (a `kill -9`) is stale
/// and taken over; `create_new` makes the take-over race-free.
#[derive(Debug)]
struct SpoolLock {
    path: PathBuf,
}

impl SpoolLock {
    fn acquire(dir: &Path) -> Result<Self, SpoolError> {
        let path = dir.join("lock");
        let me = std::process::id();
        for _ in 0..2 {
            match OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(mut f) => {
                    f.write_all(me.to_string().as_bytes())
                        .and_then(|()| f.sync_all())
                        .map_err(|e| SpoolError::io("write", &path, e))?;
                    return Ok(Self { path });
                }
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {
                    let owner = fs::read_to_string(&path)
                        .ok()
                        .and_then(|s| s.trim().parse::<u32>().ok());
                    let alive = owner.is_some_and(|pid| {
                        pid == me || Path::new(&format!("/proc/{pid}")).exists()
                    });
                    if alive {
                        return Err(SpoolError::Locked(dir.to_path_buf()));
                    }
                    tracing::warn!(
                        owner = ?owner,
                        "spool: taking over the lock of a process that is gone"
                    );
                    remove_if_exists(&path)?;
                }
                Err(e) => return Err(SpoolError::io("create", &path, e)),
            }
        }
        Err(SpoolError::Locked(dir.to_path_buf()))
    }
}

impl Drop for SpoolLock {
    fn drop(&mut self) {
        let _ = fs::remove_file(&self.path);
    }
}

fn open_gaps(open: &OpenSegment) -> Vec<GapRecord> {
    open.stats.gaps.clone()
}

fn same_gap(a: &GapRecord, b: &SpoolGap) -> bool {
    let start = b.start.as_ref().and_then(rr_proto::timestamp_to_nanos);
    let end = b.end.as_ref().and_then(rr_proto::timestamp_to_nanos);
    start == Some(a.start_ns) && end == Some(a.end_ns) && a.reason == b.reason
}

/// Summary, distance and gaps of a complete segment, read back from the file.
fn summarise(
    reader: &RecordingReader,
    path: &Path,
) -> Result<(RecordingSummary, f64, Vec<SpoolGap>), SpoolError> {
    let mut topics: BTreeMap<String, gridmap::recording::TopicSummary> = BTreeMap::new();
    let mut range: Option<(u64, u64)> = None;
    let mut odo: Option<(f64, f64)> = None;
    let mut gaps = Vec::new();
    let mut count = 0u64;
    let mut bytes = 0u64;
    for msg in reader.messages() {
        let msg = msg?;
        count += 1;
        bytes += msg.data.len() as u64;
        let t = msg.log_time_ns;
        range = Some(range.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
        let entry = topics.entry(msg.topic.to_string()).or_insert_with(|| {
            gridmap::recording::TopicSummary {
                schema_name: msg.schema_name.to_string(),
                message_count: 0,
            }
        });
        entry.message_count += 1;
        if *msg.schema_name == *Odometry::full_name() {
            if let Ok(o) = msg.decode::<Odometry>() {
                let d = o.distance_travelled_m;
                if d.is_finite() {
                    odo = Some(odo.map_or((d, d), |(lo, hi)| (lo.min(d), hi.max(d))));
                }
            }
        } else if *msg.topic == *GAP_TOPIC {
            if let Ok(g) = msg.decode::<SpoolGap>() {
                gaps.push(g);
            }
        }
    }
    let file_bytes = fs::metadata(path)
        .map_err(|e| SpoolError::io("stat", path, e))?
        .len();
    let summary = RecordingSummary {
        path: path.to_path_buf(),
        message_count: count,
        topics,
        time_range: range
            .map(|(start_ns, end_ns)| gridmap::recording::TimeRange { start_ns, end_ns }),
        file_bytes,
        message_bytes: bytes,
        chunk_count: reader.chunks().len() as u64,
    };
    Ok((summary, odo.map_or(0.0, |(lo, hi)| hi - lo), gaps))
}

/// `<vehicle>-<drive>-<sequence, 8 digits>`.
fn segment_id(config: &SpoolConfig, sequence: u64) -> String {
    format!("{}-{}-{sequence:08}", config.vehicle_id, config.drive_id)
}

fn parse_sequence(segment_id: &str) -> Option<u64> {
    segment_id.rsplit('-').next()?.parse().ok()
}

fn load_state(path: &Path) -> Result<SpoolState, SpoolError> {
    match fs::read(path) {
        Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| SpoolError::Damaged {
            path: path.to_path_buf(),
            detail: format!("not the spool's state JSON: {e}"),
        }),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(SpoolState::default()),
        Err(e) => Err(SpoolError::io("read", path, e)),
    }
}

fn load_clips(path: &Path) -> Result<Vec<MarkedClip>, SpoolError> {
    match fs::read(path) {
        Ok(bytes) => serde_json::from_slice::<ClipsFile>(&bytes)
            .map(|f| f.clips)
            .map_err(|e| SpoolError::Damaged {
                path: path.to_path_buf(),
                detail: format!("not the spool's marked clips JSON: {e}"),
            }),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(SpoolError::io("read", path, e)),
    }
}

fn clips_json(clips: &[MarkedClip]) -> Result<Vec<u8>, SpoolError> {
    let file = ClipsFile {
        clips: clips.to_vec(),
    };
    serde_json::to_vec_pretty(&file).map_err(|e| SpoolError::Damaged {
        path: PathBuf::from(CLIPS_FILE),
        detail: format!("the marked clips do not serialise: {e}"),
    })
}

/// Keeps the clips that can still mark a segment: those ending at or after `oldest_start_ns`
/// (all of them for an empty spool: the next segment may start inside one), at most
/// [`MAX_CLIPS`] of them, the newest.
fn retain_live_clips(clips: &mut Vec<MarkedClip>, oldest_start_ns: Option<u64>) {
    if let Some(oldest) = oldest_start_ns {
        clips.retain(|c| c.end_ns >= oldest);
    }
    if clips.len() > MAX_CLIPS {
        clips.drain(..clips.len() - MAX_CLIPS);
    }
}

fn segment_overlaps(m: &SegmentManifest, clip: &MarkedClip) -> bool {
    let ns = |t: &Option<rr_proto::Timestamp>| t.as_ref().and_then(rr_proto::timestamp_to_nanos);
    match (ns(&m.start_time), ns(&m.end_time)) {
        (Some(start), Some(end)) => clip.overlaps(start, end),
        _ => false,
    }
}

/// sha256 of a file, lowercase hex.
pub fn file_sha256(path: &Path) -> Result<String, SpoolError> {
    let mut file = File::open(path).map_err(|e| SpoolError::io("open", path, e))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = file
            .read(&mut buf)
            .map_err(|e| SpoolError::io("read", path, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hex(&hasher.finalize()))
}

fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    bytes.iter().fold(String::with_capacity(64), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

/// Writes `bytes` to `path` through a temporary file, fsync and rename, then fsyncs the
/// directory: readers see the old content or the new, never a mix.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), SpoolError> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".tmp-{}", std::process::id()));
    let tmp = dir.join(name);
    let result = (|| {
        let mut f = OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .open(&tmp)
            .map_err(|e| SpoolError::io("create", &tmp, e))?;
        f.write_all(bytes)
            .map_err(|e| SpoolError::io("write", &tmp, e))?;
        f.sync_all().map_err(|e| SpoolError::io("fsync", &tmp, e))?;
        fs::rename(&tmp, path).map_err(|e| SpoolError::io("rename into place", path, e))?;
        sync_dir(dir)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

fn remove_if_exists(path: &Path) -> Result<(), SpoolError> {
    match fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(SpoolError::io("delete", path, e)),
    }
}

fn sync_dir(dir: &Path) -> Result<(), SpoolError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| SpoolError::io("fsync directory", dir, e))
}

fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use rr_proto::foxglove::CompressedImage;

    const MS: u64 = 1_000_000;
    const T0: u64 = 1_700_000_000_000_000_000;

    /// Incompressible payload of `n` bytes, so file sizes track message sizes.
    fn noise(n: usize, seed: u64) -> Vec<u8> {
        let mut x = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        (0..n)
            .map(|_| {
                x = x
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                (x >> 56) as u8
            })
            .collect()
    }

    fn image(i: u64, n: usize) -> CompressedImage {
        CompressedImage {
            timestamp: Some(rr_proto::timestamp_from_nanos(T0 + i * 100 * MS)),
            frame_id: "cam".into(),
            data: noise(n, i),
            format: "jpeg".into(),
        }
    }

    fn odom(distance: f64) -> Odometry {
        Odometry {
            distance_travelled_m: distance,
            ..Odometry::default()
        }
    }

    impl Spooler {
        /// What `kill -9` leaves: the open writer's buffered bytes are lost (no destructor
        /// runs), the lock goes with the process.
        fn crash(mut self) {
            if let Some(open) = self.open.take() {
                std::mem::forget(open);
            }
        }
    }

    fn config(dir: &Path) -> SpoolConfig {
        SpoolConfig {
            max_segment_bytes: 100_000,
            max_segment_duration_ns: 10_000 * MS,
            quota_bytes: 1 << 30,
            chunk_bytes: 20_000,
            flush_interval_ns: 1_000 * MS,
            ..SpoolConfig::new(dir, "veh-1", "drive-a")
        }
    }

    fn messages_in(path: &Path) -> Vec<gridmap::recording::RecordedMessage> {
        RecordingReader::open(path)
            .unwrap()
            .messages()
            .map(Result::unwrap)
            .collect()
    }

    #[test]
    fn rotates_by_size_and_time_with_exact_manifests() {
        let dir = tempfile::tempdir().unwrap();
        let (mut spool, report) = Spooler::open(config(dir.path())).unwrap();
        assert_eq!(report, OpenReport::default());
        let tf = rr_proto::foxglove::FrameTransform {
            parent_frame_id: "base".into(),
            child_frame_id: "lidar".into(),
            ..Default::default()
        };
        spool.write("/tf_static", T0, &tf).unwrap();
        // 10 messages of 10 kB per segment by size; 100 ms apart.
        for i in 0..35u64 {
            let t = T0 + i * 100 * MS;
            assert_eq!(
                spool.write("/camera", t, &image(i, 9_900)).unwrap(),
                WriteOutcome::Written
            );
            spool.write("/odom", t, &odom(i as f64 * 2.0)).unwrap();
        }
        spool.finalise_open().unwrap();
        let segs: Vec<_> = spool.segments().cloned().collect();
        assert_eq!(segs.len(), 4, "35 images of ~10 kB in 100 kB segments");
        let mut images = 0;
        let mut distance = 0.0;
        for (k, s) in segs.iter().enumerate() {
            let m = &s.manifest;
            assert_eq!(m.sequence, k as u64);
            assert_eq!(m.segment_id, format!("veh-1-drive-a-{k:08}"));
            assert_eq!(m.sha256, file_sha256(&s.path).unwrap());
            assert_eq!(m.size_bytes, fs::metadata(&s.path).unwrap().len());
            let msgs = messages_in(&s.path);
            let count = msgs.iter().filter(|m| &*m.topic == "/camera").count() as u64;
            let listed = m.topics.iter().find(|t| t.topic == "/camera").unwrap();
            assert_eq!(listed.message_count, count);
            assert_eq!(listed.schema_name, "foxglove.CompressedImage");
            images += count;
            distance += m.distance_m;
            let start = rr_proto::timestamp_to_nanos(m.start_time.as_ref().unwrap()).unwrap();
            assert_eq!(start, msgs[0].log_time_ns);
            // Every segment starts with the static transform, at its own start time.
            assert_eq!(&*msgs[0].topic, "/tf_static");
            let t = msgs[0]
                .decode::<rr_proto::foxglove::FrameTransform>()
                .unwrap();
            assert_eq!(t, tf);
            let tf_count = msgs.iter().filter(|m| &*m.topic == "/tf_static").count();
            assert_eq!(tf_count, 1, "segment {k}");
        }
        assert_eq!(images, 35);
        // Consecutive segments share the odometry stretch between them: nothing is lost.
        assert!((distance - 68.0).abs() < 1e-9, "distance {distance}");

        // By time: one small message every 3 s with a 10 s limit -> 4 per segment.
        let dir = tempfile::tempdir().unwrap();
        let (mut spool, _) = Spooler::open(config(dir.path())).unwrap();
        for i in 0..10u64 {
            spool
                .write("/odom", T0 + i * 3_000 * MS, &odom(i as f64))
                .unwrap();
        }
        spool.finalise_open().unwrap();
        let counts: Vec<u64> = spool
            .segments()
            .map(|s| s.manifest.topics[0].message_count)
            .collect();
        assert_eq!(counts, vec![4, 4, 2]);
    }

    #[test]
    fn quota_evicts_only_acknowledged_segments_and_records_the_gap() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = SpoolConfig {
            quota_bytes: 350_000,
            ..config(dir.path())
        };
        let (mut spool, _) = Spooler::open(cfg).unwrap();
        let mut i = 0u64;
        let mut dropped = 0;
        let mut first_drop = None;
        // ~3 segments fit; write until messages are dropped for 20 messages.
        while dropped < 20 {
            let t = T0 + i * 100 * MS;
            match spool.write("/camera", t, &image(i, 9_900)).unwrap() {
                WriteOutcome::Written => assert!(first_drop.is_none(), "writes resumed"),
                WriteOutcome::Dropped => {
                    dropped += 1;
                    first_drop.get_or_insert(t);
                }
            }
            i += 1;
            assert!(i < 200);
        }
        let stats = spool.stats();
        assert_eq!(stats.messages_dropped, 20);
        assert!(stats.used_bytes <= 350_000, "used {}", stats.used_bytes);
        let ids: Vec<String> = spool
            .segments()
            .map(|s| s.manifest.segment_id.clone())
            .collect();
        // Two full segments and the open one, finalised when the quota ran out (its real size
        // is below the bound it counted at: uncompressed bytes plus the container's overhead).
        assert_eq!(ids.len(), 3);
        // Nothing acknowledged: nothing evicted.
        assert_eq!(stats.segments_evicted, 0);
        // The hub acknowledges the oldest; the next write evicts exactly it and resumes.
        spool.ack(&ids[0]).unwrap();
        let t_resume = T0 + i * 100 * MS;
        assert_eq!(
            spool.write("/camera", t_resume, &image(i, 9_900)).unwrap(),
            WriteOutcome::Written
        );
        assert_eq!(spool.stats().segments_evicted, 1);
        let left: Vec<String> = spool
            .segments()
            .map(|s| s.manifest.segment_id.clone())
            .collect();
        assert_eq!(left, ids[1..].to_vec());
        assert!(
            !dir.path()
                .join("segments")
                .join(format!("{}.mcap", ids[0]))
                .exists()
        );
        let manifest = spool.finalise_open().unwrap().unwrap();
        assert_eq!(manifest.gaps.len(), 1);
        let gap = &manifest.gaps[0];
        assert_eq!(gap.dropped_messages, 20);
        assert_eq!(
            rr_proto::timestamp_to_nanos(gap.start.as_ref().unwrap()),
            first_drop
        );
        assert_eq!(
            rr_proto::timestamp_to_nanos(gap.end.as_ref().unwrap()),
            Some(t_resume - 100 * MS)
        );
        assert!(gap.reason.contains("quota"), "{}", gap.reason);
        // The gap is in the data too.
        let path = dir
            .path()
            .join("segments")
            .join(format!("{}.mcap", manifest.segment_id));
        let gaps: Vec<_> = messages_in(&path)
            .into_iter()
            .filter(|m| &*m.topic == GAP_TOPIC)
            .map(|m| m.decode::<SpoolGap>().unwrap())
            .collect();
        assert_eq!(gaps, manifest.gaps);
        // Acknowledging an unknown segment is an error naming it.
        let err = spool.ack("veh-1-drive-a-99999999").unwrap_err();
        assert!(err.to_string().contains("99999999"));
    }

    #[test]
    fn a_crash_keeps_finished_segments_and_salvages_the_open_one_to_its_last_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = SpoolConfig {
            max_segment_bytes: 1_000_000,
            flush_interval_ns: 1_000 * MS,
            chunk_bytes: 1 << 30,
            ..config(dir.path())
        };
        let (mut spool, _) = Spooler::open(cfg.clone()).unwrap();
        for i in 0..25u64 {
            spool
                .write("/odom", T0 + i * 100 * MS, &odom(i as f64))
                .unwrap();
        }
        let first = spool.finalise_open().unwrap().unwrap();
        // The segment opens at message 25; a flush follows the first message 1 s after the last
        // flush, message 35: 25..=35 reach the OS, the rest is still in the buffer.
        for i in 25..42u64 {
            spool
                .write("/odom", T0 + i * 100 * MS, &odom(i as f64))
                .unwrap();
        }
        // kill -9: no destructor runs, buffered bytes are lost.
        spool.crash();
        let (spool, report) = Spooler::open(cfg.clone()).unwrap();
        assert_eq!(report.recovered.len(), 1, "{report:?}");
        let (id, kept, _) = &report.recovered[0];
        assert_eq!(id, "veh-1-drive-a-00000001");
        assert_eq!(*kept, 11, "messages 25..=35 were flushed");
        let segs: Vec<_> = spool.segments().cloned().collect();
        assert_eq!(segs.len(), 2);
        assert_eq!(segs[0].manifest, first, "finished segment untouched");
        let rec = &segs[1];
        assert!(rec.manifest.tags.iter().any(|t| t == RECOVERED_TAG));
        assert_eq!(rec.manifest.sha256, file_sha256(&rec.path).unwrap());
        let times: Vec<u64> = messages_in(&rec.path)
            .iter()
            .map(|m| m.log_time_ns)
            .collect();
        let want: Vec<u64> = (25..=35).map(|i| T0 + i * 100 * MS).collect();
        assert_eq!(times, want);
        assert!((rec.manifest.distance_m - 10.0).abs() < 1e-9);
        // No temporary file is left and numbering goes on without reuse.
        let leftovers = fs::read_dir(dir.path().join("segments"))
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .contains(".tmp-")
            })
            .count();
        assert_eq!(leftovers, 0);
        drop(spool);
        let (mut spool, report) = Spooler::open(cfg).unwrap();
        assert!(report.recovered.is_empty());
        spool
            .write("/odom", T0 + 50 * 100 * MS, &odom(50.0))
            .unwrap();
        let m = spool.finalise_open().unwrap().unwrap();
        assert_eq!(m.sequence, 2);
    }

    #[test]
    fn a_missing_manifest_is_rebuilt_and_a_half_eviction_cleaned_up() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = config(dir.path());
        let (mut spool, _) = Spooler::open(cfg.clone()).unwrap();
        for i in 0..25u64 {
            spool
                .write("/camera", T0 + i * 100 * MS, &image(i, 9_900))
                .unwrap();
        }
        spool.finalise_open().unwrap();
        let segs: Vec<_> = spool.segments().cloned().collect();
        assert_eq!(segs.len(), 3);
        spool.ack(&segs[0].manifest.segment_id).unwrap();
        drop(spool);
        let seg_dir = dir.path().join("segments");
        // Crash between the segment's rename and its manifest's.
        fs::remove_file(seg_dir.join(format!("{}.manifest.pb", segs[2].manifest.segment_id)))
            .unwrap();
        // Crash in the middle of evicting the acknowledged one: data gone, manifest left.
        fs::remove_file(&segs[0].path).unwrap();
        let (spool, report) = Spooler::open(cfg).unwrap();
        assert_eq!(report.manifests_rebuilt, 1);
        let now: Vec<_> = spool.segments().cloned().collect();
        assert_eq!(now.len(), 2);
        assert_eq!(now[0].manifest, segs[1].manifest);
        let rebuilt = &now[1].manifest;
        assert_eq!(rebuilt.sha256, segs[2].manifest.sha256);
        assert_eq!(rebuilt.topics, segs[2].manifest.topics);
        assert_eq!(rebuilt.start_time, segs[2].manifest.start_time);
        assert!(
            !dir.path()
                .join("acked")
                .join(&segs[0].manifest.segment_id)
                .exists()
        );
    }

    #[test]
    fn an_unwritable_spool_reports_errors_records_a_gap_and_recovers() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = config(dir.path());
        let (mut spool, _) = Spooler::open(cfg.clone()).unwrap();
        spool.write("/odom", T0, &odom(0.0)).unwrap();
        spool.finalise_open().unwrap();
        // The segments directory disappears and a file takes its place (root ignores
        // permission bits, so this is how a test makes it unwritable).
        let seg_dir = dir.path().join("segments");
        let moved = dir.path().join("moved");
        fs::rename(&seg_dir, &moved).unwrap();
        fs::write(&seg_dir, b"not a directory").unwrap();
        for i in 1..=5u64 {
            let err = spool
                .write("/odom", T0 + i * 100 * MS, &odom(i as f64))
                .unwrap_err();
            assert!(err.to_string().contains("segments"), "{err}");
        }
        assert_eq!(spool.stats().write_errors, 5);
        assert_eq!(spool.stats().messages_dropped, 5);
        fs::remove_file(&seg_dir).unwrap();
        fs::rename(&moved, &seg_dir).unwrap();
        assert_eq!(
            spool.write("/odom", T0 + 600 * MS, &odom(6.0)).unwrap(),
            WriteOutcome::Written
        );
        let m = spool.finalise_open().unwrap().unwrap();
        assert_eq!(m.gaps.len(), 1);
        assert_eq!(m.gaps[0].dropped_messages, 5);
        assert!(
            m.gaps[0].reason.contains("spool write failed"),
            "{}",
            m.gaps[0].reason
        );
    }

    #[test]
    fn a_gap_open_at_a_crash_survives_the_restart() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = SpoolConfig {
            quota_bytes: 150_000,
            ..config(dir.path())
        };
        let (mut spool, _) = Spooler::open(cfg.clone()).unwrap();
        let mut i = 0;
        while spool
            .write("/camera", T0 + i * 100 * MS, &image(i, 9_900))
            .unwrap()
            == WriteOutcome::Written
        {
            i += 1;
        }
        // 15 more drops over 1.5 s: the gap is saved when it opens and a second later.
        for k in 1..16 {
            spool
                .write("/camera", T0 + (i + k) * 100 * MS, &image(i, 9_900))
                .unwrap();
        }
        let ids: Vec<String> = spool
            .segments()
            .map(|s| s.manifest.segment_id.clone())
            .collect();
        spool.crash();
        let (mut spool, report) = Spooler::open(cfg).unwrap();
        assert_eq!(report.pending_gaps, 1);
        spool.ack(&ids[0]).unwrap();
        spool.write("/odom", T0 + 10_000 * MS, &odom(1.0)).unwrap();
        let m = spool.finalise_open().unwrap().unwrap();
        assert_eq!(m.gaps.len(), 1);
        assert_eq!(
            m.gaps[0].dropped_messages, 11,
            "the count as saved 1 s after the start"
        );
        assert!(m.gaps[0].reason.contains("the agent stopped"));
    }

    /// Segments A (0-1 s), B (1-2 s), C (2-3 s) after `T0`: `/odom` every 250 ms, 1 s each.
    fn three_segments(dir: &Path) -> (Spooler, Vec<String>) {
        let cfg = SpoolConfig {
            max_segment_duration_ns: 1_000 * MS,
            ..config(dir)
        };
        let (mut spool, _) = Spooler::open(cfg).unwrap();
        for k in 0..12u64 {
            spool
                .write("/odom", T0 + k * 250 * MS, &odom(k as f64))
                .unwrap();
        }
        spool.finalise_open().unwrap();
        let ids: Vec<String> = spool
            .segments()
            .map(|s| s.manifest.segment_id.clone())
            .collect();
        assert_eq!(ids.len(), 3);
        (spool, ids)
    }

    fn marked_ids(spool: &Spooler) -> Vec<String> {
        spool
            .segments()
            .filter(|s| s.marked)
            .map(|s| s.manifest.segment_id.clone())
            .collect()
    }

    fn clips_on_disk(dir: &Path) -> Vec<MarkedClip> {
        load_clips(&dir.join(CLIPS_FILE)).unwrap()
    }

    #[test]
    fn a_clip_marks_the_segments_it_overlaps_durably() {
        let dir = tempfile::tempdir().unwrap();
        let (mut spool, ids) = three_segments(dir.path());
        assert!(marked_ids(&spool).is_empty());
        spool
            .mark_clip(T0 + 1_200 * MS, T0 + 1_400 * MS, "hazard cells differ")
            .unwrap();
        assert_eq!(marked_ids(&spool), vec![ids[1].clone()]);
        assert_eq!(spool.stats().clips_marked, 1);
        assert_eq!(spool.stats().pending_marked, 1);
        let clip = MarkedClip {
            start_ns: T0 + 1_200 * MS,
            end_ns: T0 + 1_400 * MS,
            reason: "hazard cells differ".into(),
        };
        assert_eq!(clips_on_disk(dir.path()), vec![clip.clone()]);
        // `pending()` keeps its order for everyone else.
        let pending: Vec<String> = spool
            .pending()
            .map(|s| s.manifest.segment_id.clone())
            .collect();
        assert_eq!(pending, ids);
        // Marking the same clip again keeps one copy.
        spool
            .mark_clip(T0 + 1_200 * MS, T0 + 1_400 * MS, "hazard cells differ")
            .unwrap();
        assert_eq!(spool.clips(), std::slice::from_ref(&clip));
        // A clip touching A's last instant (750 ms) marks A as well: the ranges are closed.
        spool
            .mark_clip(T0 + 750 * MS, T0 + 800 * MS, "edge")
            .unwrap();
        assert_eq!(marked_ids(&spool), vec![ids[0].clone(), ids[1].clone()]);
        let cfg = spool.config().clone();
        drop(spool);
        let (spool, _) = Spooler::open(cfg.clone()).unwrap();
        assert_eq!(marked_ids(&spool), vec![ids[0].clone(), ids[1].clone()]);
        assert_eq!(spool.clips().len(), 2);
        assert_eq!(spool.stats().pending_marked, 2);
        // Also after a crash (the lock left behind, no destructor run).
        spool.crash();
        let (spool, _) = Spooler::open(cfg).unwrap();
        assert_eq!(marked_ids(&spool), vec![ids[0].clone(), ids[1].clone()]);
        // A clip that ends before it starts is refused, naming both ends.
        let mut spool = spool;
        let e = spool
            .mark_clip(T0 + 5, T0 + 4, "x")
            .unwrap_err()
            .to_string();
        assert!(e.contains(&format!("{}..{}", T0 + 5, T0 + 4)), "{e}");
        assert_eq!(spool.clips().len(), 2);
    }

    #[test]
    fn a_clip_reaching_into_the_open_segment_marks_it_when_it_is_finalised() {
        let dir = tempfile::tempdir().unwrap();
        let (mut spool, ids) = three_segments(dir.path());
        // Segment D opens at 3.0 s; the clip, 3.1-8 s, reaches past its end into E.
        spool.write("/odom", T0 + 3_000 * MS, &odom(12.0)).unwrap();
        spool
            .mark_clip(T0 + 3_100 * MS, T0 + 8_000 * MS, "traversability MSE")
            .unwrap();
        assert!(marked_ids(&spool).is_empty(), "D is still open");
        spool.write("/odom", T0 + 3_500 * MS, &odom(13.0)).unwrap();
        // 4.0 s rotates D (1 s span) and opens E; F (9-10 s) is after the clip.
        spool.write("/odom", T0 + 4_000 * MS, &odom(14.0)).unwrap();
        spool.write("/odom", T0 + 9_000 * MS, &odom(15.0)).unwrap();
        spool.finalise_open().unwrap();
        let all: Vec<(String, bool)> = spool
            .segments()
            .map(|s| (s.manifest.segment_id.clone(), s.marked))
            .collect();
        assert_eq!(all.len(), 6, "{all:?}");
        let marked: Vec<bool> = all.iter().map(|(_, m)| *m).collect();
        assert_eq!(marked, [false, false, false, true, true, false]);
        assert_eq!(all[0].0, ids[0]);
        // The crash of an open segment inside a clip: salvaged and marked.
        spool
            .mark_clip(T0 + 20_000 * MS, T0 + 30_000 * MS, "later")
            .unwrap();
        // One image above the chunk size: its chunk goes to the OS at once.
        spool
            .write("/camera", T0 + 21_000 * MS, &image(1, 25_000))
            .unwrap();
        let cfg = spool.config().clone();
        spool.crash();
        let (spool, report) = Spooler::open(cfg).unwrap();
        assert_eq!(report.recovered.len(), 1, "{report:?}");
        let last = spool.segments().last().unwrap();
        assert!(last.manifest.tags.iter().any(|t| t == RECOVERED_TAG));
        assert!(last.marked);
    }

    #[test]
    fn clips_that_can_mark_nothing_are_dropped_from_clips_json() {
        let dir = tempfile::tempdir().unwrap();
        let (mut spool, ids) = three_segments(dir.path());
        // Ends 1 ms before A starts: no segment on disk or to come can overlap it.
        spool
            .mark_clip(T0 - 3_000 * MS, T0 - MS, "before everything")
            .unwrap();
        assert!(clips_on_disk(dir.path()).is_empty());
        assert!(marked_ids(&spool).is_empty());
        // Counted all the same: the agent asked for it.
        assert_eq!(spool.stats().clips_marked, 1);
        spool
            .mark_clip(T0 + 100 * MS, T0 + 200 * MS, "in A")
            .unwrap();
        spool
            .mark_clip(T0 + 2_100 * MS, T0 + 2_200 * MS, "in C")
            .unwrap();
        assert_eq!(clips_on_disk(dir.path()).len(), 2);
        // A is acknowledged and evicted: its clip can mark nothing any more and goes; C's stays.
        spool.ack(&ids[0]).unwrap();
        spool.evict(0).unwrap();
        let left: Vec<String> = clips_on_disk(dir.path())
            .into_iter()
            .map(|c| c.reason)
            .collect();
        assert_eq!(left, ["in C"]);
        assert_eq!(marked_ids(&spool), vec![ids[2].clone()]);
        // An empty spool keeps every clip: the next segment may start inside one.
        let empty = tempfile::tempdir().unwrap();
        let (mut spool, _) = Spooler::open(config(empty.path())).unwrap();
        spool.mark_clip(T0, T0 + 10 * MS, "first").unwrap();
        assert_eq!(clips_on_disk(empty.path()).len(), 1);
        // A damaged clips.json stops the open with the file named.
        drop(spool);
        fs::write(empty.path().join(CLIPS_FILE), b"[oops").unwrap();
        let err = Spooler::open(config(empty.path())).unwrap_err().to_string();
        assert!(err.contains("clips.json"), "{err}");
    }

    #[test]
    fn bad_configuration_is_refused_with_the_reason() {
        let dir = tempfile::tempdir().unwrap();
        let bad_id = SpoolConfig::new(dir.path(), "veh/1", "d");
        assert!(
            Spooler::open(bad_id)
                .unwrap_err()
                .to_string()
                .contains("veh/1")
        );
        let small_quota = SpoolConfig {
            quota_bytes: 10,
            ..config(dir.path())
        };
        assert!(
            Spooler::open(small_quota)
                .unwrap_err()
                .to_string()
                .contains("quota")
        );
        let (held, _) = Spooler::open(config(dir.path())).unwrap();
        let e = Spooler::open(config(dir.path())).unwrap_err().to_string();
        assert!(e.contains("in use by another process"), "{e}");
        drop(held);
        fs::write(dir.path().join(STATE_FILE), b"{oops").unwrap();
        let err = Spooler::open(config(dir.path())).unwrap_err();
        assert!(err.to_string().contains("state.json"), "{err}");
    }
}
