//! Typed MCAP recordings of protobuf messages.
//!
//! [`RecordingWriter`] writes any message type compiled into `rr_proto` (`foxglove.*`,
//! `roadrunner.v1.*`) into a zstd-chunked, fully indexed MCAP file that Foxglove and the `mcap`
//! Python package open directly: one protobuf schema per message type (its minimal
//! `FileDescriptorSet`), one channel per topic. [`RecordingReader`] reads it back in log-time order,
//! by time range or by topic, decoding only the chunks a query needs, and salvages the complete
//! chunks of a file cut short by a crash ([`RecordingReader::recover`]).
//!
//! # Crash safety
//!
//! The writer works under a temporary name, `<name>.tmp-<pid>-<n>` in the target directory, and
//! renames it to the final name only in [`RecordingWriter::finish`], after flushing and fsyncing;
//! so a file under its final name is always complete. A writer dropped without `finish` never
//! publishes either: its temporary file stays behind like a crash leftover (the mcap crate's drop
//! usually still closes it with a summary, without fsync or rename), so one mechanism handles both:
//! the owner sweeps `*.tmp-*` files and salvages them with [`RecordingReader::recover`] or deletes
//! them. [`RecordingWriter::abort`] deletes the temporary file at once.
//!
//! Indexed reads trust chunk contents as the mcap crate's indexed reader does (no CRC check);
//! [`RecordingReader::recover`] verifies every chunk's CRC.
//!
//! # Reading strictly or salvaging
//!
//! [`RecordingReader::open`] accepts only complete files (footer and summary present) and fails
//! with [`RecordingError::Truncated`] or [`RecordingError::Corrupt`] otherwise. Falling back is an
//! explicit choice: [`RecordingReader::recover`] scans the data section linearly and keeps every
//! complete, CRC-valid chunk, and [`RecordingReader::open_or_recover`] tries `open` first.

use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::fmt;
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufReader, BufWriter, Read, Seek, SeekFrom};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use mcap::McapError;
use mcap::records::{ChunkIndex, MessageHeader, op};
use mcap::sans_io::{
    IndexedReadEvent, IndexedReader, IndexedReaderOptions, SummaryReadEvent, SummaryReader,
    SummaryReaderOptions,
};
use prost::{Message, Name};

/// Default target size of a chunk before compression, bytes.
pub const DEFAULT_CHUNK_SIZE: u64 = 4 * 1024 * 1024;

/// Schema and message encoding of every channel this module writes.
pub const PROTOBUF_ENCODING: &str = "protobuf";

/// Upper bound for any single record or decompressed chunk. Length fields come from the file, so
/// without a bound a corrupt one would make the reader allocate (and abort on) absurd buffers.
const MAX_RECORD_BYTES: u64 = 1 << 30;

/// Bytes of the footer record plus the end magic at the very end of a complete file.
const FOOTER_AND_MAGIC_BYTES: u64 = 1 + 8 + 20 + 8;

/// Opcode byte plus the u64 length that precede every record.
const RECORD_PREFIX_BYTES: u64 = 9;

/// Errors from writing and reading recordings.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// An operating-system I/O call failed.
    #[error("cannot {action} `{}`: {source}", .path.display())]
    Io {
        /// What was being done, e.g. "open recording".
        action: &'static str,
        /// The file or directory involved.
        path: PathBuf,
        /// The OS error.
        source: io::Error,
    },
    /// The path cannot name a recording.
    #[error("invalid recording path `{}`: {reason}", .path.display())]
    InvalidPath {
        /// The offending path.
        path: PathBuf,
        /// Why it is unusable.
        reason: &'static str,
    },
    /// The file is not an MCAP file at all.
    #[error(
        "`{}` is not an MCAP recording: {found}; an MCAP file starts with the 8 magic bytes \
         89 4D 43 41 50 30 0D 0A (\"\\x89MCAP0\\r\\n\"). Check that the path names a recording",
        .path.display()
    )]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// What the file contains instead.
        found: String,
    },
    /// The file starts like an MCAP file but its end (footer, summary) is missing.
    #[error(
        "`{}` is an incomplete MCAP recording: {detail}. It was cut short (e.g. by a crash) or is \
         still being written; RecordingReader::recover salvages its complete chunks",
        .path.display()
    )]
    Truncated {
        /// The file.
        path: PathBuf,
        /// What is missing.
        detail: String,
    },
    /// The file has a footer but its summary or index is unusable.
    #[error(
        "`{}` is a damaged MCAP recording: {detail}. RecordingReader::recover salvages the chunks \
         that are still intact",
        .path.display()
    )]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// The mcap crate reported an error.
    #[error("MCAP error on `{}`: {source}", .path.display())]
    Mcap {
        /// The file being written or read.
        path: PathBuf,
        /// The mcap crate's error.
        source: McapError,
    },
    /// A message was decoded as a type other than the one its channel's schema names.
    #[error(
        "topic `{topic}` carries `{found}` messages, not `{expected}`; decode it as `{found}` \
         (RecordedMessage::schema_name names the type)"
    )]
    SchemaMismatch {
        /// The message's topic.
        topic: String,
        /// The type the caller asked for.
        expected: String,
        /// The type the recording holds.
        found: String,
    },
    /// A message was decoded as protobuf but its channel uses another encoding.
    #[error("topic `{topic}` carries messages in encoding `{encoding}`, not protobuf")]
    NotProtobuf {
        /// The message's topic.
        topic: String,
        /// The channel's message encoding.
        encoding: String,
    },
    /// A topic was written with a second message type.
    #[error(
        "topic `{topic}` already carries `{existing}` in this recording and cannot also carry \
         `{requested}`; use one topic per message type"
    )]
    TopicTypeConflict {
        /// The topic.
        topic: String,
        /// The type first written to it.
        existing: String,
        /// The type of the rejected write.
        requested: String,
    },
    /// No rr-proto schema defines the message type of a write.
    #[error(
        "no rr-proto schema defines message type `{type_name}`; rr_proto::message_names() \
         lists the known types"
    )]
    UnknownMessageType {
        /// The full protobuf type name.
        type_name: String,
    },
    /// The embedded rr-proto descriptor set is unusable (a build defect).
    #[error("rr-proto schema lookup failed: {0}")]
    Proto(rr_proto::ProtoError),
    /// A message's bytes do not decode as its type.
    #[error(
        "cannot decode the `{type_name}` message on topic `{topic}` logged at {log_time_ns} ns: \
         {source}"
    )]
    Decode {
        /// The message's topic.
        topic: String,
        /// The type decoded.
        type_name: String,
        /// The message's log time.
        log_time_ns: u64,
        /// Prost's error.
        source: prost::DecodeError,
    },
    /// A message could not be encoded.
    #[error("cannot encode a `{type_name}` message: {source}")]
    Encode {
        /// The type encoded.
        type_name: String,
        /// Prost's error.
        source: prost::EncodeError,
    },
    /// A time range whose start lies after its end.
    #[error("invalid time range: start {start_ns} ns is after end {end_ns} ns")]
    InvalidRange {
        /// Inclusive start.
        start_ns: u64,
        /// Exclusive end.
        end_ns: u64,
    },
}

impl RecordingError {
    fn io(action: &'static str, path: &Path, source: io::Error) -> Self {
        Self::Io {
            action,
            path: path.to_path_buf(),
            source,
        }
    }

    fn mcap(action: &'static str, path: &Path, source: McapError) -> Self {
        match source {
            // An I/O failure is more useful with the action spelled out than wrapped as "MCAP error".
            McapError::Io(source) => Self::io(action, path, source),
            source => Self::Mcap {
                path: path.to_path_buf(),
                source,
            },
        }
    }
}

/// An inclusive span of log times, ns since the Unix epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TimeRange {
    /// Earliest log time.
    pub start_ns: u64,
    /// Latest log time.
    pub end_ns: u64,
}

impl TimeRange {
    fn extend(range: &mut Option<TimeRange>, t: u64) {
        *range = Some(match *range {
            None => TimeRange {
                start_ns: t,
                end_ns: t,
            },
            Some(r) => TimeRange {
                start_ns: r.start_ns.min(t),
                end_ns: r.end_ns.max(t),
            },
        });
    }
}

// ------------------------------------------------------------------------------------------------
// Writer
// ------------------------------------------------------------------------------------------------

/// Settings of a [`RecordingWriter`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriterOptions {
    /// Target chunk size before compression; a chunk closes once it grows past this. Smaller
    /// chunks make time-range reads finer and lose less in a crash, larger ones compress better.
    pub chunk_size: u64,
    /// zstd level; 0 picks zstd's own default (3). The default here is 1: on sensor data (float
    /// point clouds and grids, JPEG payloads) it compresses about twice as fast as level 3 for
    /// about 10 % more bytes, and a live recorder must keep up with its sensors first.
    pub compression_level: u32,
    /// zstd worker threads; 0 compresses on the writing thread, which keeps CPU use predictable
    /// next to real-time work.
    pub compression_threads: u32,
    /// MCAP header profile; empty for plain protobuf recordings.
    pub profile: String,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            chunk_size: DEFAULT_CHUNK_SIZE,
            compression_level: 1,
            compression_threads: 0,
            profile: String::new(),
        }
    }
}

/// Message count and type of one topic of a finished recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicSummary {
    /// Full protobuf type name of the topic's messages.
    pub schema_name: String,
    /// Messages written.
    pub message_count: u64,
}

/// What [`RecordingWriter::finish`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordingSummary {
    /// Final path of the recording.
    pub path: PathBuf,
    /// Messages written.
    pub message_count: u64,
    /// Per-topic counts, keyed by topic.
    pub topics: BTreeMap<String, TopicSummary>,
    /// Log-time span of the messages; `None` when no message was written.
    pub time_range: Option<TimeRange>,
    /// Size of the file, bytes.
    pub file_bytes: u64,
    /// Encoded message payload bytes written (before compression).
    pub message_bytes: u64,
    /// Number of chunks.
    pub chunk_count: u64,
}

struct TopicEntry {
    channel_id: u16,
    schema_name: String,
    next_sequence: u32,
}

/// Checks, before any work starts, that `out` can name a new recording: its directory exists.
/// Commands call this first so that a long run does not fail at its very end.
pub fn check_output_path(out: &Path) -> Result<(), RecordingError> {
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if !parent.is_dir() {
        return Err(RecordingError::InvalidPath {
            path: out.to_path_buf(),
            reason: "its directory does not exist; create it or choose another output path",
        });
    }
    Ok(())
}

/// Writes a typed MCAP recording under a temporary name and publishes it on [`Self::finish`].
pub struct RecordingWriter {
    mcap: Option<mcap::Writer<BufWriter<File>>>,
    temp_path: PathBuf,
    final_path: PathBuf,
    schemas: HashMap<String, u16>,
    topics: HashMap<String, TopicEntry>,
    scratch: Vec<u8>,
    message_count: u64,
    message_bytes: u64,
    closed: bool,
}

impl fmt::Debug for RecordingWriter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("RecordingWriter")
            .field("temp_path", &self.temp_path)
            .field("final_path", &self.final_path)
            .field("message_count", &self.message_count)
            .finish_non_exhaustive()
    }
}

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

impl RecordingWriter {
    /// Starts a recording that will appear at `path` once [`Self::finish`] succeeds; an existing
    /// file there is replaced atomically at that moment.
    pub fn create(path: impl AsRef<Path>, options: WriterOptions) -> Result<Self, RecordingError> {
        let final_path = path.as_ref().to_path_buf();
        let file_name = final_path
            .file_name()
            .ok_or_else(|| RecordingError::InvalidPath {
                path: final_path.clone(),
                reason: "it does not end in a file name",
            })?
            .to_os_string();
        let dir = parent_dir(&final_path);
        if !dir.is_dir() {
            return Err(RecordingError::io(
                "write a recording into directory",
                &dir,
                io::Error::new(io::ErrorKind::NotFound, "no such directory"),
            ));
        }
        let (file, temp_path) = create_temp_file(&dir, &file_name)?;
        let library = concat!("rr-gridmap/", env!("CARGO_PKG_VERSION"));
        let created = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(options.chunk_size))
            .compression_level(options.compression_level)
            .compression_threads(options.compression_threads)
            .profile(options.profile)
            .library(format!("{library} {}", mcap::LIBRARY_IDENTIFIER))
            .create(BufWriter::with_capacity(1 << 20, file));
        let mcap = match created {
            Ok(w) => w,
            Err(e) => {
                // Nothing useful is in the file yet, so do not leave a leftover to sweep.
                let _ = fs::remove_file(&temp_path);
                return Err(RecordingError::mcap(
                    "write the recording header to",
                    &temp_path,
                    e,
                ));
            }
        };
        tracing::debug!(temp = %temp_path.display(), "started recording");
        Ok(Self {
            mcap: Some(mcap),
            temp_path,
            final_path,
            schemas: HashMap::new(),
            topics: HashMap::new(),
            scratch: Vec::new(),
            message_count: 0,
            message_bytes: 0,
            closed: false,
        })
    }

    /// The name the recording is written under until [`Self::finish`].
    pub fn temp_path(&self) -> &Path {
        &self.temp_path
    }

    /// The name the recording gets on [`Self::finish`].
    pub fn final_path(&self) -> &Path {
        &self.final_path
    }

    /// Messages written so far.
    pub fn message_count(&self) -> u64 {
        self.message_count
    }

    /// Encoded message bytes written so far (before compression).
    pub fn message_bytes(&self) -> u64 {
        self.message_bytes
    }

    /// Appends `msg` to `topic` at `log_time_ns` (ns since the Unix epoch; also the publish time).
    pub fn write<M: Message + Name>(
        &mut self,
        topic: &str,
        log_time_ns: u64,
        msg: &M,
    ) -> Result<(), RecordingError> {
        let type_name = M::full_name();
        let mut buf = std::mem::take(&mut self.scratch);
        buf.clear();
        let result = match msg.encode(&mut buf) {
            Ok(()) => self.write_raw(topic, &type_name, log_time_ns, log_time_ns, &buf),
            Err(source) => Err(RecordingError::Encode { type_name, source }),
        };
        self.scratch = buf;
        result
    }

    /// Writes a named metadata record of string pairs (e.g. the simulator's world, seed and
    /// preset); readers list it in [`RecordingInfo::metadata`]. Closes the current chunk.
    pub fn write_metadata(
        &mut self,
        name: &str,
        entries: &BTreeMap<String, String>,
    ) -> Result<(), RecordingError> {
        let temp_path = &self.temp_path;
        let mcap = self.mcap.as_mut().ok_or_else(|| closed_error(temp_path))?;
        mcap.write_metadata(&mcap::records::Metadata {
            name: name.to_string(),
            metadata: entries.clone(),
        })
        .map_err(|e| RecordingError::mcap("write metadata to", temp_path, e))
    }

    /// Appends an already-encoded protobuf message of type `schema_name` (a full type name that
    /// rr-proto defines, e.g. `foxglove.Grid`) to `topic`.
    pub fn write_raw(
        &mut self,
        topic: &str,
        schema_name: &str,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        let (channel_id, sequence) = self.channel_for(topic, schema_name)?;
        let header = MessageHeader {
            channel_id,
            sequence,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        let temp_path = &self.temp_path;
        let mcap = self.mcap.as_mut().ok_or_else(|| closed_error(temp_path))?;
        mcap.write_to_known_channel(&header, data)
            .map_err(|e| RecordingError::mcap("write a message to", temp_path, e))?;
        self.message_count += 1;
        self.message_bytes += data.len() as u64;
        Ok(())
    }

    /// Channel id and next sequence number of `topic`, registering schema and channel on first use.
    fn channel_for(
        &mut self,
        topic: &str,
        schema_name: &str,
    ) -> Result<(u16, u32), RecordingError> {
        if let Some(entry) = self.topics.get_mut(topic) {
            if entry.schema_name != schema_name {
                return Err(RecordingError::TopicTypeConflict {
                    topic: topic.to_string(),
                    existing: entry.schema_name.clone(),
                    requested: schema_name.to_string(),
                });
            }
            let sequence = entry.next_sequence;
            entry.next_sequence = sequence.wrapping_add(1);
            return Ok((entry.channel_id, sequence));
        }
        let schema_id = self.schema_for(schema_name)?;
        let temp_path = &self.temp_path;
        let mcap = self.mcap.as_mut().ok_or_else(|| closed_error(temp_path))?;
        let channel_id = mcap
            .add_channel(schema_id, topic, PROTOBUF_ENCODING, &BTreeMap::new())
            .map_err(|e| RecordingError::mcap("add a channel to", temp_path, e))?;
        self.topics.insert(
            topic.to_string(),
            TopicEntry {
                channel_id,
                schema_name: schema_name.to_string(),
                next_sequence: 1,
            },
        );
        Ok((channel_id, 0))
    }

    fn schema_for(&mut self, schema_name: &str) -> Result<u16, RecordingError> {
        if let Some(&id) = self.schemas.get(schema_name) {
            return Ok(id);
        }
        let descriptor = rr_proto::descriptor_set_for(schema_name).map_err(|e| match e {
            rr_proto::ProtoError::UnknownMessage(type_name) => {
                RecordingError::UnknownMessageType { type_name }
            }
            other => RecordingError::Proto(other),
        })?;
        let temp_path = &self.temp_path;
        let mcap = self.mcap.as_mut().ok_or_else(|| closed_error(temp_path))?;
        let id = mcap
            .add_schema(schema_name, PROTOBUF_ENCODING, &descriptor)
            .map_err(|e| RecordingError::mcap("add a schema to", temp_path, e))?;
        self.schemas.insert(schema_name.to_string(), id);
        Ok(id)
    }

    /// Closes the open chunk and hands everything written so far to the operating system, so a
    /// process killed after this loses none of it ([`RecordingReader::recover`] salvages it);
    /// not an fsync: a power cut can still lose it. A spooler calls this periodically to bound
    /// what a crash can cost.
    pub fn flush_chunk(&mut self) -> Result<(), RecordingError> {
        let temp_path = &self.temp_path;
        let mcap = self.mcap.as_mut().ok_or_else(|| closed_error(temp_path))?;
        mcap.flush()
            .map_err(|e| RecordingError::mcap("flush a chunk of", temp_path, e))
    }

    /// Writes summary and footer, flushes and fsyncs, renames the file to its final name and
    /// fsyncs the directory. On error the temporary file stays for inspection or recovery.
    pub fn finish(mut self) -> Result<RecordingSummary, RecordingError> {
        self.closed = true;
        let temp_path = self.temp_path.clone();
        let mut mcap = self.mcap.take().ok_or_else(|| closed_error(&temp_path))?;
        let summary = mcap
            .finish()
            .map_err(|e| RecordingError::mcap("write the summary of", &temp_path, e))?;
        let file = mcap
            .into_inner()
            .into_inner()
            .map_err(|e| RecordingError::io("flush", &temp_path, e.into_error()))?;
        file.sync_all()
            .map_err(|e| RecordingError::io("fsync", &temp_path, e))?;
        let file_bytes = file
            .metadata()
            .map_err(|e| RecordingError::io("stat", &temp_path, e))?
            .len();
        drop(file);
        fs::rename(&temp_path, &self.final_path).map_err(|e| {
            RecordingError::io("rename the finished temporary file to", &self.final_path, e)
        })?;
        sync_dir(&parent_dir(&self.final_path))?;

        let stats = summary.stats.unwrap_or_default();
        let mut topics = BTreeMap::new();
        for (topic, entry) in &self.topics {
            topics.insert(
                topic.clone(),
                TopicSummary {
                    schema_name: entry.schema_name.clone(),
                    message_count: stats
                        .channel_message_counts
                        .get(&entry.channel_id)
                        .copied()
                        .unwrap_or(0),
                },
            );
        }
        let time_range = (stats.message_count > 0).then_some(TimeRange {
            start_ns: stats.message_start_time,
            end_ns: stats.message_end_time,
        });
        tracing::debug!(
            path = %self.final_path.display(),
            messages = stats.message_count,
            bytes = file_bytes,
            "finished recording"
        );
        Ok(RecordingSummary {
            path: self.final_path.clone(),
            message_count: stats.message_count,
            topics,
            time_range,
            file_bytes,
            message_bytes: self.message_bytes,
            chunk_count: u64::from(stats.chunk_count),
        })
    }

    /// Discards the recording: closes and deletes the temporary file.
    pub fn abort(mut self) -> Result<(), RecordingError> {
        self.closed = true;
        if let Some(mcap) = self.mcap.take() {
            // into_inner skips writing a summary that is about to be deleted anyway.
            drop(mcap.into_inner());
        }
        fs::remove_file(&self.temp_path)
            .map_err(|e| RecordingError::io("delete", &self.temp_path, e))
    }
}

impl Drop for RecordingWriter {
    fn drop(&mut self) {
        if !self.closed {
            tracing::warn!(
                temp = %self.temp_path.display(),
                target = %self.final_path.display(),
                "recording dropped without finish(); its temporary file stays behind"
            );
        }
    }
}

fn closed_error(path: &Path) -> RecordingError {
    RecordingError::mcap("write to", path, McapError::AttemptedWriteAfterFailure)
}

fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

fn create_temp_file(
    dir: &Path,
    file_name: &std::ffi::OsStr,
) -> Result<(File, PathBuf), RecordingError> {
    let pid = std::process::id();
    loop {
        let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let mut name = file_name.to_os_string();
        name.push(format!(".tmp-{pid}-{n}"));
        let temp = dir.join(name);
        match OpenOptions::new().write(true).create_new(true).open(&temp) {
            Ok(file) => return Ok((file, temp)),
            // A leftover of an earlier process with the same pid; take the next number.
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
            Err(e) => {
                return Err(RecordingError::io(
                    "create the temporary recording file",
                    &temp,
                    e,
                ));
            }
        }
    }
}

#[cfg(unix)]
fn sync_dir(dir: &Path) -> Result<(), RecordingError> {
    // The rename is durable only once the directory entry itself reaches the disk.
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| RecordingError::io("fsync directory", dir, e))
}

#[cfg(not(unix))]
fn sync_dir(_dir: &Path) -> Result<(), RecordingError> {
    // Directories cannot be opened as files here; the platform orders renames itself.
    Ok(())
}

// ------------------------------------------------------------------------------------------------
// Reader: public types
// ------------------------------------------------------------------------------------------------

/// One channel (topic) of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// MCAP channel id.
    pub id: u16,
    /// Topic name.
    pub topic: String,
    /// Schema (full protobuf type) name; empty when the channel has no schema.
    pub schema_name: String,
    /// Message encoding, `protobuf` for files this module writes.
    pub message_encoding: String,
    /// Messages on the channel.
    pub message_count: u64,
}

/// One schema of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaInfo {
    /// MCAP schema id.
    pub id: u16,
    /// Schema name, the full protobuf type name.
    pub name: String,
    /// Schema encoding, `protobuf` for files this module writes.
    pub encoding: String,
    /// Schema data: a serialized `FileDescriptorSet` for protobuf.
    pub data: Vec<u8>,
}

/// Contents overview of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordingInfo {
    /// The file.
    pub path: PathBuf,
    /// Size of the file, bytes.
    pub file_bytes: u64,
    /// Messages readable through the index (for a recovered file: in intact chunks).
    pub message_count: u64,
    /// Chunks readable through the index.
    pub chunk_count: u64,
    /// Log-time span of the messages; `None` without messages.
    pub time_range: Option<TimeRange>,
    /// Channels, sorted by topic then id.
    pub channels: Vec<ChannelInfo>,
    /// Schemas, sorted by name then id.
    pub schemas: Vec<SchemaInfo>,
    /// Metadata records in file order; empty for a recovered file.
    pub metadata: Vec<MetadataRecord>,
}

/// A named set of string pairs stored in a recording (e.g. the simulator's world and preset).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MetadataRecord {
    /// Record name, e.g. `rr-sim`.
    pub name: String,
    /// The pairs.
    pub entries: BTreeMap<String, String>,
}

impl RecordingInfo {
    /// The first channel with this topic.
    pub fn channel(&self, topic: &str) -> Option<&ChannelInfo> {
        self.channels.iter().find(|c| c.topic == topic)
    }

    /// The pairs of the first metadata record called `name` (empty when there is none).
    pub fn metadata_entries(&self, name: &str) -> BTreeMap<String, String> {
        self.metadata
            .iter()
            .find(|m| m.name == name)
            .map(|m| m.entries.clone())
            .unwrap_or_default()
    }

    /// Messages per topic (channels sharing a topic are summed).
    pub fn topic_counts(&self) -> BTreeMap<String, u64> {
        let mut out = BTreeMap::new();
        for c in &self.channels {
            *out.entry(c.topic.clone()).or_insert(0) += c.message_count;
        }
        out
    }
}

/// Placement and contents of one chunk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChunkInfo {
    /// File offset of the chunk record's opcode byte.
    pub offset: u64,
    /// Length of the whole chunk record, bytes (opcode and length prefix included).
    pub length: u64,
    /// Earliest log time in the chunk.
    pub message_start_ns: u64,
    /// Latest log time in the chunk.
    pub message_end_ns: u64,
    /// Compression, `zstd` or empty for none.
    pub compression: String,
    /// Compressed size of the chunk's records, bytes.
    pub compressed_bytes: u64,
    /// Uncompressed size of the chunk's records, bytes.
    pub uncompressed_bytes: u64,
    /// Messages in the chunk, when known (always after recovery; the summary does not say).
    pub message_count: Option<u64>,
}

impl ChunkInfo {
    /// File offset just past the chunk record.
    pub fn end_offset(&self) -> u64 {
        self.offset.saturating_add(self.length)
    }
}

/// Which messages [`RecordingReader::read`] yields.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReadFilter {
    start_ns: Option<u64>,
    end_ns: Option<u64>,
    topics: Option<BTreeSet<String>>,
}

impl ReadFilter {
    /// Every message.
    pub fn new() -> Self {
        Self::default()
    }

    /// Only messages logged at or after `start_ns`.
    pub fn starting_at(mut self, start_ns: u64) -> Self {
        self.start_ns = Some(start_ns);
        self
    }

    /// Only messages logged strictly before `end_ns`.
    pub fn ending_before(mut self, end_ns: u64) -> Self {
        self.end_ns = Some(end_ns);
        self
    }

    /// Only messages with `start_ns <= log_time < end_ns`.
    pub fn time_range(self, start_ns: u64, end_ns: u64) -> Self {
        self.starting_at(start_ns).ending_before(end_ns)
    }

    /// Also accept `topic` (without any topic call, all topics pass).
    pub fn topic(mut self, topic: &str) -> Self {
        self.topics
            .get_or_insert_with(BTreeSet::new)
            .insert(topic.to_string());
        self
    }

    /// Also accept each of `topics`.
    pub fn topics<'t>(mut self, topics: impl IntoIterator<Item = &'t str>) -> Self {
        let set = self.topics.get_or_insert_with(BTreeSet::new);
        set.extend(topics.into_iter().map(str::to_string));
        self
    }
}

/// Decode work done by a reader's iterators so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReadStats {
    /// Chunks read from disk and decompressed.
    pub chunks_decoded: u64,
    /// Compressed chunk bytes read from disk.
    pub chunk_bytes_read: u64,
}

/// One message read from a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordedMessage {
    /// Topic.
    pub topic: Arc<str>,
    /// Schema (full protobuf type) name of the topic.
    pub schema_name: Arc<str>,
    /// Message encoding of the topic.
    pub message_encoding: Arc<str>,
    /// Log time, ns since the Unix epoch.
    pub log_time_ns: u64,
    /// Publish time, ns since the Unix epoch.
    pub publish_time_ns: u64,
    /// Per-channel sequence number.
    pub sequence: u32,
    /// Encoded message bytes.
    pub data: Vec<u8>,
}

impl RecordedMessage {
    /// Decodes the message as `M`, which must be the type its schema names.
    pub fn decode<M: Message + Name + Default>(&self) -> Result<M, RecordingError> {
        let expected = M::full_name();
        if *self.message_encoding != *PROTOBUF_ENCODING {
            return Err(RecordingError::NotProtobuf {
                topic: self.topic.to_string(),
                encoding: self.message_encoding.to_string(),
            });
        }
        if *self.schema_name != *expected {
            return Err(RecordingError::SchemaMismatch {
                topic: self.topic.to_string(),
                expected,
                found: self.schema_name.to_string(),
            });
        }
        M::decode(self.data.as_slice()).map_err(|source| RecordingError::Decode {
            topic: self.topic.to_string(),
            type_name: expected,
            log_time_ns: self.log_time_ns,
            source,
        })
    }
}

/// Why [`RecordingReader::recover`] stopped scanning.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StopReason {
    /// It reached the end of the data section: nothing was cut.
    DataEnd,
    /// The file is empty.
    Empty,
    /// The file ends inside the 8-byte magic.
    InsideMagic {
        /// Bytes present.
        bytes: u64,
    },
    /// The file ends between two records, before the end of the data section.
    EndOfFile {
        /// Where it ends.
        offset: u64,
    },
    /// The file ends inside a record's 9-byte opcode and length prefix.
    TruncatedPrefix {
        /// Offset of the record.
        offset: u64,
        /// Prefix bytes present.
        available: u64,
    },
    /// The file ends inside a record.
    TruncatedRecord {
        /// Offset of the record.
        offset: u64,
        /// The record's opcode.
        opcode: u8,
        /// Length the record declares (after its prefix).
        length: u64,
        /// Bytes present after its prefix.
        available: u64,
    },
    /// A record outside a chunk is malformed, so the records after it cannot be trusted.
    Corrupt {
        /// Offset of the record.
        offset: u64,
        /// What is wrong.
        detail: String,
    },
    /// Reading the file failed.
    Io {
        /// Offset of the failed read.
        offset: u64,
        /// The OS error, rendered.
        error: String,
    },
}

impl fmt::Display for StopReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::DataEnd => write!(f, "the data section is complete"),
            Self::Empty => write!(f, "the file is empty (the writer stopped before any byte)"),
            Self::InsideMagic { bytes } => {
                write!(f, "the file ends after {bytes} of the 8 magic bytes")
            }
            Self::EndOfFile { offset } => write!(
                f,
                "the file ends at byte {offset}, between two records, without the summary and \
                 footer that finish() writes"
            ),
            Self::TruncatedPrefix { offset, available } => write!(
                f,
                "the file ends {available} bytes into the 9-byte prefix of the record at byte \
                 {offset}"
            ),
            Self::TruncatedRecord {
                offset,
                opcode,
                length,
                available,
            } => write!(
                f,
                "the file ends inside the {} record at byte {offset}: it declares {length} bytes \
                 but only {available} follow",
                opcode_name(*opcode)
            ),
            Self::Corrupt { offset, detail } => {
                write!(f, "the record at byte {offset} is malformed: {detail}")
            }
            Self::Io { offset, error } => write!(f, "reading at byte {offset} failed: {error}"),
        }
    }
}

/// A complete chunk that failed validation during recovery and was skipped.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DamagedChunk {
    /// File offset of the chunk record.
    pub offset: u64,
    /// Length of the chunk record, bytes.
    pub length: u64,
    /// What is wrong with it.
    pub detail: String,
}

/// Outcome of [`RecordingReader::recover`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecoveryReport {
    /// The file.
    pub path: PathBuf,
    /// Size of the file, bytes.
    pub file_bytes: u64,
    /// Complete, valid chunks kept.
    pub chunks_recovered: u64,
    /// Messages in the kept chunks.
    pub messages_recovered: u64,
    /// File offset just past the last intact record of the data section.
    pub valid_data_end: u64,
    /// Data-section bytes that could not be used: the cut-off tail plus damaged chunks.
    pub bytes_lost: u64,
    /// Complete chunks that failed validation and were skipped.
    pub damaged_chunks: Vec<DamagedChunk>,
    /// Messages stored outside chunks, which recovery does not keep (this writer never makes them).
    pub unchunked_messages: u64,
    /// Why the scan stopped.
    pub stop: StopReason,
}

impl RecoveryReport {
    /// True when the data section was complete and nothing was skipped.
    pub fn is_lossless(&self) -> bool {
        self.stop == StopReason::DataEnd
            && self.damaged_chunks.is_empty()
            && self.unchunked_messages == 0
    }
}

impl fmt::Display for RecoveryReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "recovered {} messages in {} chunks from `{}`; valid data ends at byte {} of {} \
             ({} bytes lost): {}",
            self.messages_recovered,
            self.chunks_recovered,
            self.path.display(),
            self.valid_data_end,
            self.file_bytes,
            self.bytes_lost,
            self.stop
        )?;
        if !self.damaged_chunks.is_empty() {
            write!(f, "; skipped {} damaged chunks", self.damaged_chunks.len())?;
            if let Some(first) = self.damaged_chunks.first() {
                write!(f, " (first at byte {}: {})", first.offset, first.detail)?;
            }
        }
        if self.unchunked_messages > 0 {
            write!(
                f,
                "; ignored {} messages stored outside chunks",
                self.unchunked_messages
            )?;
        }
        Ok(())
    }
}

// ------------------------------------------------------------------------------------------------
// Reader
// ------------------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
struct ChannelMeta {
    topic: Arc<str>,
    schema_name: Arc<str>,
    message_encoding: Arc<str>,
}

#[derive(Debug, Clone)]
struct ChunkEntry {
    info: ChunkInfo,
    index: ChunkIndex,
    /// Channels with messages in the chunk; `None` when the file does not say.
    channels: Option<BTreeSet<u16>>,
}

/// Reads a recording through its summary index, or what [`Self::recover`] salvaged of one.
#[derive(Debug)]
pub struct RecordingReader {
    path: PathBuf,
    file: File,
    file_len: u64,
    info: RecordingInfo,
    chunks: Vec<ChunkEntry>,
    channels: HashMap<u16, ChannelMeta>,
    recovery: Option<RecoveryReport>,
    chunks_decoded: AtomicU64,
    chunk_bytes_read: AtomicU64,
}

impl RecordingReader {
    /// Opens a complete recording; fails with [`RecordingError::NotMcap`] for other files and with
    /// [`RecordingError::Truncated`] / [`RecordingError::Corrupt`] when footer or summary are
    /// missing or unusable (see [`Self::recover`]).
    pub fn open(path: impl AsRef<Path>) -> Result<Self, RecordingError> {
        let path = path.as_ref().to_path_buf();
        let (file, file_len) = open_file(&path)?;
        check_magic(&file, &path, file_len)?;
        let summary_start = check_footer(&file, &path, file_len)?;
        check_summary_framing(&file, &path, summary_start, file_len)?;
        let summary = read_summary(&file, &path, file_len)?;
        Self::from_summary(path, file, file_len, summary)
    }

    /// Salvages a recording whose end is missing or damaged (also works on complete ones): scans
    /// the data section from the start and keeps every complete chunk that decompresses and
    /// passes its CRC. Fails only when the file cannot be read or is not MCAP at all; an empty
    /// file or one cut inside the magic gives an empty reader, since a crash can leave those.
    pub fn recover(path: impl AsRef<Path>) -> Result<(Self, RecoveryReport), RecordingError> {
        let path = path.as_ref().to_path_buf();
        let (file, file_len) = open_file(&path)?;
        let scan = scan_data_section(&file, &path, file_len)?;
        let report = scan.report.clone();
        if !report.is_lossless() {
            tracing::warn!("{report}");
        }
        let reader = Self::from_scan(path, file, file_len, scan);
        Ok((reader, report))
    }

    /// [`Self::open`], falling back to [`Self::recover`] when the file is truncated or damaged;
    /// [`Self::recovery_report`] tells which happened.
    pub fn open_or_recover(path: impl AsRef<Path>) -> Result<Self, RecordingError> {
        let path = path.as_ref();
        match Self::open(path) {
            Err(RecordingError::Truncated { .. } | RecordingError::Corrupt { .. }) => {
                Self::recover(path).map(|(reader, _)| reader)
            }
            other => other,
        }
    }

    /// The file this reader reads.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Channels, schemas, counts and time range.
    pub fn info(&self) -> &RecordingInfo {
        &self.info
    }

    /// The recovery report when this reader came from [`Self::recover`].
    pub fn recovery_report(&self) -> Option<&RecoveryReport> {
        self.recovery.as_ref()
    }

    /// The readable chunks in file order.
    pub fn chunks(&self) -> impl ExactSizeIterator<Item = &ChunkInfo> {
        self.chunks.iter().map(|c| &c.info)
    }

    /// Decode work done by this reader's iterators so far.
    pub fn read_stats(&self) -> ReadStats {
        ReadStats {
            chunks_decoded: self.chunks_decoded.load(Ordering::Relaxed),
            chunk_bytes_read: self.chunk_bytes_read.load(Ordering::Relaxed),
        }
    }

    /// Zeroes [`Self::read_stats`].
    pub fn reset_read_stats(&self) {
        self.chunks_decoded.store(0, Ordering::Relaxed);
        self.chunk_bytes_read.store(0, Ordering::Relaxed);
    }

    /// Every message in log-time order.
    pub fn messages(&self) -> Messages<'_> {
        self.read(&ReadFilter::new())
    }

    /// Messages with `start_ns <= log_time < end_ns` in log-time order, decoding only the chunks
    /// whose time span overlaps the range.
    pub fn messages_in_range(&self, start_ns: u64, end_ns: u64) -> Messages<'_> {
        self.read(&ReadFilter::new().time_range(start_ns, end_ns))
    }

    /// Messages that pass `filter`, in log-time order, decoding only the chunks that can hold any.
    pub fn read(&self, filter: &ReadFilter) -> Messages<'_> {
        if let (Some(start_ns), Some(end_ns)) = (filter.start_ns, filter.end_ns) {
            if start_ns > end_ns {
                return Messages::failed(self, RecordingError::InvalidRange { start_ns, end_ns });
            }
        }
        let channel_filter: Option<HashSet<u16>> = filter.topics.as_ref().map(|topics| {
            self.channels
                .iter()
                .filter(|(_, c)| topics.contains(&*c.topic))
                .map(|(&id, _)| id)
                .collect()
        });
        // An empty id set must short-circuit: the indexed reader treats "no ids" as "all topics".
        if channel_filter.as_ref().is_some_and(HashSet::is_empty) {
            return Messages::empty(self);
        }
        let start = filter.start_ns.unwrap_or(0);
        let selected: Vec<ChunkIndex> = self
            .chunks
            .iter()
            .filter(|c| {
                c.info.message_end_ns >= start
                    && filter
                        .end_ns
                        .is_none_or(|end| c.info.message_start_ns < end)
            })
            .filter(|c| match (&channel_filter, &c.channels) {
                (Some(wanted), Some(present)) => present.iter().any(|id| wanted.contains(id)),
                _ => true,
            })
            .map(|c| c.index.clone())
            .collect();
        if selected.is_empty() {
            return Messages::empty(self);
        }
        let summary = mcap::Summary {
            chunk_indexes: selected,
            ..Default::default()
        };
        let mut options =
            IndexedReaderOptions::new().with_record_length_limit(MAX_RECORD_BYTES as usize);
        if let Some(start_ns) = filter.start_ns {
            options = options.starting_at(start_ns);
        }
        if let Some(end_ns) = filter.end_ns {
            options = options.ending_before(end_ns);
        }
        match IndexedReader::new_with_options(&summary, options) {
            Ok(inner) => Messages {
                reader: self,
                inner: Some(inner),
                channel_filter,
                pending_error: None,
                buf: Vec::new(),
            },
            Err(e) => Messages::failed(self, RecordingError::mcap("index", &self.path, e)),
        }
    }

    fn from_summary(
        path: PathBuf,
        file: File,
        file_len: u64,
        summary: mcap::Summary,
    ) -> Result<Self, RecordingError> {
        let corrupt = |detail: String| RecordingError::Corrupt {
            path: path.clone(),
            detail,
        };
        let mut chunks = Vec::with_capacity(summary.chunk_indexes.len());
        for index in summary.chunk_indexes {
            let data_offset = index
                .compressed_data_offset()
                .map_err(|e| corrupt(format!("chunk index: {e}")))?;
            let fits = index
                .chunk_start_offset
                .checked_add(index.chunk_length)
                .is_some_and(|end| end <= file_len)
                && data_offset
                    .checked_add(index.compressed_size)
                    .is_some_and(|end| end <= file_len);
            if !fits {
                return Err(corrupt(format!(
                    "the index places a chunk at bytes {}..+{} of a {file_len}-byte file",
                    index.chunk_start_offset, index.chunk_length
                )));
            }
            if index.uncompressed_size > MAX_RECORD_BYTES
                || index.message_start_time > index.message_end_time
            {
                return Err(corrupt(format!(
                    "the index of the chunk at byte {} declares {} uncompressed bytes and log \
                     times {}..{}",
                    index.chunk_start_offset,
                    index.uncompressed_size,
                    index.message_start_time,
                    index.message_end_time
                )));
            }
            let channels = (!index.message_index_offsets.is_empty())
                .then(|| index.message_index_offsets.keys().copied().collect());
            chunks.push(ChunkEntry {
                info: ChunkInfo {
                    offset: index.chunk_start_offset,
                    length: index.chunk_length,
                    message_start_ns: index.message_start_time,
                    message_end_ns: index.message_end_time,
                    compression: index.compression.clone(),
                    compressed_bytes: index.compressed_size,
                    uncompressed_bytes: index.uncompressed_size,
                    message_count: None,
                },
                index,
                channels,
            });
        }
        chunks.sort_by_key(|c| c.info.offset);

        let mut schemas: Vec<SchemaInfo> = summary
            .schemas
            .values()
            .map(|s| SchemaInfo {
                id: s.id,
                name: s.name.clone(),
                encoding: s.encoding.clone(),
                data: s.data.to_vec(),
            })
            .collect();
        schemas.sort_by(|a, b| (&a.name, a.id).cmp(&(&b.name, b.id)));

        let stats = summary.stats;
        let (channels, channel_infos) = index_channels(summary.channels.iter().map(|(&id, c)| {
            let schema_name = c
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default();
            let count = stats
                .as_ref()
                .and_then(|s| s.channel_message_counts.get(&id).copied())
                .unwrap_or(0);
            (
                id,
                c.topic.as_str(),
                schema_name,
                c.message_encoding.as_str(),
                count,
            )
        }));

        let (message_count, time_range) = match &stats {
            Some(s) => (
                s.message_count,
                (s.message_count > 0).then_some(TimeRange {
                    start_ns: s.message_start_time,
                    end_ns: s.message_end_time,
                }),
            ),
            None => (0, None),
        };
        let metadata = read_metadata(&file, &path, file_len, &summary.metadata_indexes)?;
        let info = RecordingInfo {
            path: path.clone(),
            file_bytes: file_len,
            message_count,
            chunk_count: chunks.len() as u64,
            time_range,
            channels: channel_infos,
            schemas,
            metadata,
        };
        let mut reader = Self {
            path,
            file,
            file_len,
            info,
            chunks,
            channels,
            recovery: None,
            chunks_decoded: AtomicU64::new(0),
            chunk_bytes_read: AtomicU64::new(0),
        };
        if stats.is_none() {
            // Other writers may omit the statistics record; count by reading once instead.
            reader.count_by_reading()?;
        }
        Ok(reader)
    }

    fn count_by_reading(&mut self) -> Result<(), RecordingError> {
        let mut counts: HashMap<Arc<str>, u64> = HashMap::new();
        let mut total = 0;
        let mut range = None;
        for msg in self.messages() {
            let msg = msg?;
            *counts.entry(msg.topic.clone()).or_insert(0) += 1;
            total += 1;
            TimeRange::extend(&mut range, msg.log_time_ns);
        }
        for c in &mut self.info.channels {
            c.message_count = counts.get(c.topic.as_str()).copied().unwrap_or(0);
        }
        self.info.message_count = total;
        self.info.time_range = range;
        self.reset_read_stats();
        Ok(())
    }

    fn from_scan(path: PathBuf, file: File, file_len: u64, scan: Scan) -> Self {
        let (channels, channel_infos) = index_channels(scan.channels.iter().map(|(&id, c)| {
            let schema_name = scan
                .schemas
                .get(&c.schema_id)
                .map(|s| s.name.clone())
                .unwrap_or_default();
            let count = scan.channel_counts.get(&id).copied().unwrap_or(0);
            (
                id,
                c.topic.as_str(),
                schema_name,
                c.message_encoding.as_str(),
                count,
            )
        }));
        let mut schemas: Vec<SchemaInfo> = scan.schemas.into_values().collect();
        schemas.sort_by(|a, b| (&a.name, a.id).cmp(&(&b.name, b.id)));
        let info = RecordingInfo {
            path: path.clone(),
            file_bytes: file_len,
            message_count: scan.report.messages_recovered,
            chunk_count: scan.chunks.len() as u64,
            time_range: scan.time_range,
            channels: channel_infos,
            schemas,
            metadata: Vec::new(),
        };
        Self {
            path,
            file,
            file_len,
            info,
            chunks: scan.chunks,
            channels,
            recovery: Some(scan.report),
            chunks_decoded: AtomicU64::new(0),
            chunk_bytes_read: AtomicU64::new(0),
        }
    }
}

/// Iterator over the messages of a [`RecordingReader`] query.
pub struct Messages<'a> {
    reader: &'a RecordingReader,
    inner: Option<IndexedReader>,
    channel_filter: Option<HashSet<u16>>,
    pending_error: Option<RecordingError>,
    buf: Vec<u8>,
}

impl fmt::Debug for Messages<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Messages")
            .field("path", &self.reader.path)
            .field("finished", &self.inner.is_none())
            .finish_non_exhaustive()
    }
}

impl<'a> Messages<'a> {
    fn empty(reader: &'a RecordingReader) -> Self {
        Self {
            reader,
            inner: None,
            channel_filter: None,
            pending_error: None,
            buf: Vec::new(),
        }
    }

    fn failed(reader: &'a RecordingReader, error: RecordingError) -> Self {
        Self {
            pending_error: Some(error),
            ..Self::empty(reader)
        }
    }

    fn fail(&mut self, error: RecordingError) -> Option<Result<RecordedMessage, RecordingError>> {
        self.inner = None;
        Some(Err(error))
    }

    fn load_chunk(&mut self, offset: u64, length: usize) -> Result<(), RecordingError> {
        let reader = self.reader;
        let in_file = offset
            .checked_add(length as u64)
            .is_some_and(|end| end <= reader.file_len);
        if !in_file {
            return Err(RecordingError::Corrupt {
                path: reader.path.clone(),
                detail: format!(
                    "a chunk at bytes {offset}..+{length} lies beyond the end of the file"
                ),
            });
        }
        self.buf.resize(length, 0);
        read_exact_at(&reader.file, &mut self.buf, offset)
            .map_err(|e| RecordingError::io("read a chunk of", &reader.path, e))?;
        let inner = self
            .inner
            .as_mut()
            .ok_or_else(|| closed_error(&reader.path))?;
        inner
            .insert_chunk_record_data(offset, &self.buf)
            .map_err(|e| RecordingError::mcap("decode a chunk of", &reader.path, e))?;
        reader.chunks_decoded.fetch_add(1, Ordering::Relaxed);
        reader
            .chunk_bytes_read
            .fetch_add(length as u64, Ordering::Relaxed);
        Ok(())
    }
}

impl Iterator for Messages<'_> {
    type Item = Result<RecordedMessage, RecordingError>;

    fn next(&mut self) -> Option<Self::Item> {
        if let Some(error) = self.pending_error.take() {
            return self.fail(error);
        }
        loop {
            let inner = self.inner.as_mut()?;
            let (offset, length) = match inner.next_event() {
                None => {
                    self.inner = None;
                    return None;
                }
                Some(Err(e)) => {
                    let error = RecordingError::mcap("read", &self.reader.path, e);
                    return self.fail(error);
                }
                Some(Ok(IndexedReadEvent::ReadChunkRequest { offset, length })) => (offset, length),
                Some(Ok(IndexedReadEvent::Message { header, data })) => {
                    if self
                        .channel_filter
                        .as_ref()
                        .is_some_and(|ids| !ids.contains(&header.channel_id))
                    {
                        continue;
                    }
                    let Some(channel) = self.reader.channels.get(&header.channel_id) else {
                        let error = RecordingError::Corrupt {
                            path: self.reader.path.clone(),
                            detail: format!(
                                "a message logged at {} ns is on channel {}, which the file \
                                 never defines",
                                header.log_time, header.channel_id
                            ),
                        };
                        return self.fail(error);
                    };
                    return Some(Ok(RecordedMessage {
                        topic: channel.topic.clone(),
                        schema_name: channel.schema_name.clone(),
                        message_encoding: channel.message_encoding.clone(),
                        log_time_ns: header.log_time,
                        publish_time_ns: header.publish_time,
                        sequence: header.sequence,
                        data: data.to_vec(),
                    }));
                }
            };
            if let Err(error) = self.load_chunk(offset, length) {
                return self.fail(error);
            }
        }
    }
}

impl std::iter::FusedIterator for Messages<'_> {}

// ------------------------------------------------------------------------------------------------
// Reader: file access and summary
// ------------------------------------------------------------------------------------------------

fn open_file(path: &Path) -> Result<(File, u64), RecordingError> {
    let file = File::open(path).map_err(|e| RecordingError::io("open recording", path, e))?;
    let meta = file
        .metadata()
        .map_err(|e| RecordingError::io("stat recording", path, e))?;
    if meta.is_dir() {
        return Err(RecordingError::InvalidPath {
            path: path.to_path_buf(),
            reason: "it is a directory",
        });
    }
    Ok((file, meta.len()))
}

#[cfg(unix)]
/// Builds the reader's channel lookup and the sorted public channel list from
/// `(id, topic, schema name, message encoding, message count)` rows.
fn index_channels<'c>(
    rows: impl Iterator<Item = (u16, &'c str, String, &'c str, u64)>,
) -> (HashMap<u16, ChannelMeta>, Vec<ChannelInfo>) {
    let mut channels = HashMap::new();
    let mut infos = Vec::new();
    for (id, topic, schema_name, encoding, message_count) in rows {
        channels.insert(
            id,
            ChannelMeta {
                topic: Arc::from(topic),
                schema_name: Arc::from(schema_name.as_str()),
                message_encoding: Arc::from(encoding),
            },
        );
        infos.push(ChannelInfo {
            id,
            topic: topic.to_string(),
            schema_name,
            message_encoding: encoding.to_string(),
            message_count,
        });
    }
    infos.sort_by(|a, b| (&a.topic, a.id).cmp(&(&b.topic, b.id)));
    (channels, infos)
}

/// Reads the metadata records the summary indexes, checking every offset against the file.
fn read_metadata(
    file: &File,
    path: &Path,
    file_len: u64,
    indexes: &[mcap::records::MetadataIndex],
) -> Result<Vec<MetadataRecord>, RecordingError> {
    let corrupt = |detail: String| RecordingError::Corrupt {
        path: path.to_path_buf(),
        detail,
    };
    let mut out = Vec::with_capacity(indexes.len());
    for index in indexes {
        let fits = index.length >= 9
            && index.length <= MAX_RECORD_BYTES
            && index
                .offset
                .checked_add(index.length)
                .is_some_and(|end| end <= file_len);
        if !fits {
            return Err(corrupt(format!(
                "the metadata index `{}` points at bytes {}..+{} of a {file_len}-byte file",
                index.name, index.offset, index.length
            )));
        }
        let mut buf = vec![0u8; index.length as usize];
        read_exact_at(file, &mut buf, index.offset).map_err(|source| RecordingError::Io {
            action: "read metadata from",
            path: path.to_path_buf(),
            source,
        })?;
        if buf[0] != op::METADATA {
            return Err(corrupt(format!(
                "the metadata index `{}` points at a record with opcode {:#04x}",
                index.name, buf[0]
            )));
        }
        match mcap::parse_record(op::METADATA, &buf[9..]) {
            Ok(mcap::records::Record::Metadata(m)) => out.push(MetadataRecord {
                name: m.name,
                entries: m.metadata,
            }),
            Ok(_) | Err(_) => {
                return Err(corrupt(format!(
                    "the metadata record `{}` at byte {} does not parse",
                    index.name, index.offset
                )));
            }
        }
    }
    Ok(out)
}

fn read_exact_at(file: &File, buf: &mut [u8], offset: u64) -> io::Result<()> {
    // Positional reads leave the shared file cursor alone, so several iterators (or threads)
    // can read one reader at once.
    std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
}

#[cfg(not(unix))]
fn read_exact_at(file: &File, buf: &mut [u8], offset: u64) -> io::Result<()> {
    let mut f = file;
    f.seek(SeekFrom::Start(offset))?;
    f.read_exact(buf)
}

/// Reads up to `buf.len()` bytes at `offset`, fewer only at the end of the file.
fn read_prefix_at(file: &File, buf: &mut [u8], offset: u64) -> io::Result<usize> {
    let mut f = file;
    f.seek(SeekFrom::Start(offset))?;
    let mut filled = 0;
    while filled < buf.len() {
        match f.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

fn check_magic(file: &File, path: &Path, file_len: u64) -> Result<(), RecordingError> {
    let mut head = [0u8; 64];
    let n = read_prefix_at(file, &mut head, 0)
        .map_err(|e| RecordingError::io("read the start of", path, e))?;
    let head = &head[..n];
    let magic_len = head.len().min(mcap::MAGIC.len());
    if head[..magic_len] == mcap::MAGIC[..magic_len] && n > 0 {
        if n < mcap::MAGIC.len() {
            return Err(RecordingError::Truncated {
                path: path.to_path_buf(),
                detail: format!("the file holds only {n} of the 8 magic bytes"),
            });
        }
        return Ok(());
    }
    Err(RecordingError::NotMcap {
        path: path.to_path_buf(),
        found: describe_foreign_start(head, file_len),
    })
}

fn describe_foreign_start(head: &[u8], file_len: u64) -> String {
    if file_len == 0 {
        return "the file is empty (0 bytes)".to_string();
    }
    let known: [(&[u8], &str); 5] = [
        (b"#ROSBAG", "a ROS 1 bag; convert it with `mcap convert`"),
        (
            b"SQLite format 3\0",
            "an SQLite database (a ROS 2 .db3 bag?); convert it with `mcap convert`",
        ),
        (b"\x89PNG", "a PNG image"),
        (b"\xff\xd8\xff", "a JPEG image"),
        (b"PK\x03\x04", "a zip archive"),
    ];
    for (prefix, what) in known {
        if head.starts_with(prefix) {
            return format!("it is {what}");
        }
    }
    let shown = &head[..head.len().min(16)];
    let printable = shown
        .iter()
        .all(|&b| b.is_ascii_graphic() || b.is_ascii_whitespace());
    if printable {
        format!(
            "it is {file_len} bytes starting with the text {:?}",
            String::from_utf8_lossy(shown)
        )
    } else {
        let hex: Vec<String> = shown.iter().map(|b| format!("{b:02X}")).collect();
        format!(
            "it is {file_len} bytes starting with bytes {}",
            hex.join(" ")
        )
    }
}

/// Checks the fixed-size footer and end magic, so that a cut file gets a precise message instead of
/// whatever the summary parser trips over; returns the summary's start offset.
fn check_footer(file: &File, path: &Path, file_len: u64) -> Result<u64, RecordingError> {
    let truncated = |detail: String| RecordingError::Truncated {
        path: path.to_path_buf(),
        detail,
    };
    let corrupt = |detail: String| RecordingError::Corrupt {
        path: path.to_path_buf(),
        detail,
    };
    let min_len = mcap::MAGIC.len() as u64 + FOOTER_AND_MAGIC_BYTES;
    if file_len < min_len {
        return Err(truncated(format!(
            "it is {file_len} bytes, shorter than the {min_len} bytes of magic, footer and end magic"
        )));
    }
    let footer_start = file_len - FOOTER_AND_MAGIC_BYTES;
    let mut tail = [0u8; FOOTER_AND_MAGIC_BYTES as usize];
    read_exact_at(file, &mut tail, footer_start)
        .map_err(|e| RecordingError::io("read the footer of", path, e))?;
    let (footer, end_magic) = tail.split_at(tail.len() - mcap::MAGIC.len());
    if end_magic != mcap::MAGIC {
        return Err(truncated(
            "it does not end with the MCAP end magic, so the footer and summary are missing"
                .to_string(),
        ));
    }
    let mut r = ByteReader::new(footer);
    let footer_fields = (|| Ok::<_, String>((r.u8()?, r.u64()?, r.u64()?)))();
    let (opcode, length, summary_start) = footer_fields.map_err(corrupt)?;
    if opcode != op::FOOTER || length != 20 {
        return Err(corrupt(
            "the end magic is not preceded by a footer record".to_string(),
        ));
    }
    if summary_start == 0 {
        return Err(corrupt(
            "its footer records no summary section, so it has no index (the writer disabled it)"
                .to_string(),
        ));
    }
    if summary_start < mcap::MAGIC.len() as u64 || summary_start > footer_start {
        return Err(corrupt(format!(
            "its footer places the summary at byte {summary_start}, outside the file's \
             {}..{footer_start} range",
            mcap::MAGIC.len()
        )));
    }
    Ok(summary_start)
}

/// Walks the record prefixes between the summary start and the footer. The summary parser would
/// treat a chunk record there as real chunk data, and its chunk code is where the mcap crate can
/// panic on crafted lengths; a summary never holds chunks, so refusing them up front keeps the
/// parser on its safe paths.
fn check_summary_framing(
    file: &File,
    path: &Path,
    summary_start: u64,
    file_len: u64,
) -> Result<(), RecordingError> {
    let footer_start = file_len - FOOTER_AND_MAGIC_BYTES;
    let corrupt = |detail: String| RecordingError::Corrupt {
        path: path.to_path_buf(),
        detail,
    };
    let mut input = BufReader::with_capacity(64 * 1024, file);
    input
        .seek(SeekFrom::Start(summary_start))
        .map_err(|e| RecordingError::io("read the summary of", path, e))?;
    let mut pos = summary_start;
    while pos < footer_start {
        if footer_start - pos < RECORD_PREFIX_BYTES {
            return Err(corrupt(format!(
                "a summary record at byte {pos} runs into the footer"
            )));
        }
        let mut prefix = [0u8; RECORD_PREFIX_BYTES as usize];
        input
            .read_exact(&mut prefix)
            .map_err(|e| RecordingError::io("read the summary of", path, e))?;
        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&prefix[1..]);
        let length = u64::from_le_bytes(len_bytes);
        if matches!(prefix[0], op::CHUNK | op::MESSAGE | op::FOOTER) {
            return Err(corrupt(format!(
                "its summary section holds a {} record at byte {pos}",
                opcode_name(prefix[0])
            )));
        }
        if length > footer_start - pos - RECORD_PREFIX_BYTES {
            return Err(corrupt(format!(
                "the {} record at byte {pos} of the summary declares {length} bytes, past the footer",
                opcode_name(prefix[0])
            )));
        }
        input
            .seek_relative(length as i64)
            .map_err(|e| RecordingError::io("read the summary of", path, e))?;
        pos += RECORD_PREFIX_BYTES + length;
    }
    Ok(())
}

fn read_summary(file: &File, path: &Path, file_len: u64) -> Result<mcap::Summary, RecordingError> {
    let corrupt = |detail: String| RecordingError::Corrupt {
        path: path.to_path_buf(),
        detail,
    };
    // Last resort behind check_summary_framing: the mcap crate's linear record parser, which the
    // summary reader uses, hits an integer-overflow panic on crafted lengths (an uncompressed
    // "chunk" whose records overrun it, mcap 0.26 linear_reader.rs). Should some other malformed
    // summary reach a panic, a damaged file must still give an error rather than bring the process
    // down; nothing of the half-built summary is used after one.
    let outcome = catch_unwind(AssertUnwindSafe(
        || -> Result<Option<mcap::Summary>, McapError> {
            let mut f = file;
            let options = SummaryReaderOptions::default()
                .with_file_size(file_len)
                .with_record_length_limit(MAX_RECORD_BYTES as usize);
            let mut reader = SummaryReader::new_with_options(options);
            while let Some(event) = reader.next_event() {
                match event? {
                    SummaryReadEvent::ReadRequest(n) => {
                        let got = f.read(reader.insert(n))?;
                        reader.notify_read(got);
                    }
                    SummaryReadEvent::SeekRequest(to) => {
                        let pos = f.seek(to)?;
                        reader.notify_seeked(pos);
                    }
                }
            }
            Ok(reader.finish())
        },
    ));
    match outcome {
        Ok(Ok(Some(summary))) => Ok(summary),
        // check_footer already refused a zero summary start.
        Ok(Ok(None)) => Err(corrupt("its summary section is missing".to_string())),
        Ok(Err(McapError::Io(e))) => Err(RecordingError::io("read the summary of", path, e)),
        Ok(Err(e)) => Err(corrupt(format!("its summary section is unreadable: {e}"))),
        Err(_) => Err(corrupt(
            "its summary section is malformed (the MCAP parser rejected it)".to_string(),
        )),
    }
}

// ------------------------------------------------------------------------------------------------
// Recovery: linear scan of the data section
// ------------------------------------------------------------------------------------------------

#[derive(Debug, Clone, PartialEq, Eq)]
struct ChannelRecord {
    schema_id: u16,
    topic: String,
    message_encoding: String,
}

struct Scan {
    chunks: Vec<ChunkEntry>,
    schemas: BTreeMap<u16, SchemaInfo>,
    channels: BTreeMap<u16, ChannelRecord>,
    channel_counts: HashMap<u16, u64>,
    time_range: Option<TimeRange>,
    report: RecoveryReport,
}

/// Walks the data section record by record with its own bounds-checked framing (no mcap parser),
/// so that any byte sequence gives a report rather than a panic or a huge allocation.
fn scan_data_section(file: &File, path: &Path, file_len: u64) -> Result<Scan, RecordingError> {
    let mut head = [0u8; 8];
    let n = read_prefix_at(file, &mut head, 0)
        .map_err(|e| RecordingError::io("read the start of", path, e))?;
    if head[..n] != mcap::MAGIC[..n] {
        let mut longer = [0u8; 64];
        let m = read_prefix_at(file, &mut longer, 0)
            .map_err(|e| RecordingError::io("read the start of", path, e))?;
        return Err(RecordingError::NotMcap {
            path: path.to_path_buf(),
            found: describe_foreign_start(&longer[..m], file_len),
        });
    }
    let mut scan = Scan {
        chunks: Vec::new(),
        schemas: BTreeMap::new(),
        channels: BTreeMap::new(),
        channel_counts: HashMap::new(),
        time_range: None,
        report: RecoveryReport {
            path: path.to_path_buf(),
            file_bytes: file_len,
            chunks_recovered: 0,
            messages_recovered: 0,
            valid_data_end: 0,
            bytes_lost: file_len,
            damaged_chunks: Vec::new(),
            unchunked_messages: 0,
            stop: StopReason::Empty,
        },
    };
    if file_len == 0 {
        return Ok(scan);
    }
    if (n as u64) < mcap::MAGIC.len() as u64 {
        scan.report.stop = StopReason::InsideMagic { bytes: n as u64 };
        return Ok(scan);
    }

    let mut input = BufReader::with_capacity(1 << 20, file);
    let magic_len = mcap::MAGIC.len() as u64;
    let mut pos = magic_len;
    let mut valid_end = magic_len;
    let mut body = Vec::new();
    let io_stop = |offset: u64, e: io::Error| StopReason::Io {
        offset,
        error: e.to_string(),
    };
    if let Err(e) = input.seek(SeekFrom::Start(pos)) {
        scan.report.stop = io_stop(pos, e);
        return Ok(finish_scan(scan, valid_end, file_len));
    }
    let stop = loop {
        let remaining = file_len - pos;
        if remaining == 0 {
            break StopReason::EndOfFile { offset: pos };
        }
        if remaining < RECORD_PREFIX_BYTES {
            break StopReason::TruncatedPrefix {
                offset: pos,
                available: remaining,
            };
        }
        let mut prefix = [0u8; RECORD_PREFIX_BYTES as usize];
        if let Err(e) = input.read_exact(&mut prefix) {
            break io_stop(pos, e);
        }
        let opcode = prefix[0];
        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&prefix[1..]);
        let length = u64::from_le_bytes(len_bytes);
        let available = remaining - RECORD_PREFIX_BYTES;
        if length > available {
            break StopReason::TruncatedRecord {
                offset: pos,
                opcode,
                length,
                available,
            };
        }
        let record_end = pos + RECORD_PREFIX_BYTES + length;
        let needs_body = matches!(opcode, op::CHUNK | op::SCHEMA | op::CHANNEL);
        if needs_body && length > MAX_RECORD_BYTES {
            if opcode == op::CHUNK {
                scan.report.damaged_chunks.push(DamagedChunk {
                    offset: pos,
                    length: RECORD_PREFIX_BYTES + length,
                    detail: format!(
                        "it declares {length} bytes, more than the {MAX_RECORD_BYTES}-byte limit"
                    ),
                });
                if let Err(e) = input.seek_relative(length as i64) {
                    break io_stop(pos, e);
                }
                pos = record_end;
                valid_end = pos;
                continue;
            }
            break StopReason::Corrupt {
                offset: pos,
                detail: format!("the {} record declares {length} bytes", opcode_name(opcode)),
            };
        }
        if needs_body {
            body.resize(length as usize, 0);
            if let Err(e) = input.read_exact(&mut body) {
                break io_stop(pos, e);
            }
        } else if let Err(e) = input.seek_relative(length as i64) {
            break io_stop(pos, e);
        }
        match opcode {
            op::CHUNK => match decode_chunk(&body, &scan) {
                Ok(decoded) => commit_chunk(&mut scan, decoded, pos, RECORD_PREFIX_BYTES + length),
                Err(detail) => scan.report.damaged_chunks.push(DamagedChunk {
                    offset: pos,
                    length: RECORD_PREFIX_BYTES + length,
                    detail,
                }),
            },
            op::SCHEMA | op::CHANNEL => {
                let mut pending = PendingDefinitions::default();
                let parsed = if opcode == op::SCHEMA {
                    pending.add_schema(&body, &scan)
                } else {
                    pending.add_channel(&body, &scan)
                };
                if let Err(detail) = parsed {
                    break StopReason::Corrupt {
                        offset: pos,
                        detail,
                    };
                }
                pending.commit(&mut scan);
            }
            op::MESSAGE => scan.report.unchunked_messages += 1,
            op::DATA_END | op::FOOTER => {
                valid_end = record_end;
                break StopReason::DataEnd;
            }
            _ => {}
        }
        pos = record_end;
        valid_end = pos;
    };
    scan.report.stop = stop;
    Ok(finish_scan(scan, valid_end, file_len))
}

fn finish_scan(mut scan: Scan, valid_end: u64, file_len: u64) -> Scan {
    let damaged: u64 = scan.report.damaged_chunks.iter().map(|d| d.length).sum();
    let tail = if scan.report.stop == StopReason::DataEnd {
        0
    } else {
        file_len - valid_end
    };
    scan.report.valid_data_end = valid_end;
    scan.report.bytes_lost = tail + damaged;
    scan
}

/// Schema and channel records of one chunk (or one top-level record), applied only if all of it
/// is valid.
#[derive(Default)]
struct PendingDefinitions {
    schemas: BTreeMap<u16, SchemaInfo>,
    channels: BTreeMap<u16, ChannelRecord>,
}

impl PendingDefinitions {
    fn schema_known(&self, id: u16, scan: &Scan) -> bool {
        self.schemas.contains_key(&id) || scan.schemas.contains_key(&id)
    }

    fn channel_known(&self, id: u16, scan: &Scan) -> bool {
        self.channels.contains_key(&id) || scan.channels.contains_key(&id)
    }

    fn add_schema(&mut self, body: &[u8], scan: &Scan) -> Result<(), String> {
        let mut r = ByteReader::new(body);
        let id = r.u16()?;
        let name = r.string()?;
        let encoding = r.string()?;
        let data_len = r.u32()?;
        let data = r.take(u64::from(data_len))?.to_vec();
        if id == 0 {
            return Err(format!("schema `{name}` has the reserved id 0"));
        }
        let schema = SchemaInfo {
            id,
            name,
            encoding,
            data,
        };
        let existing = self.schemas.get(&id).or_else(|| scan.schemas.get(&id));
        match existing {
            Some(old) if *old != schema => Err(format!(
                "schema id {id} is defined twice, as `{}` and as `{}`",
                old.name, schema.name
            )),
            Some(_) => Ok(()),
            None => {
                self.schemas.insert(id, schema);
                Ok(())
            }
        }
    }

    fn add_channel(&mut self, body: &[u8], scan: &Scan) -> Result<(), String> {
        let mut r = ByteReader::new(body);
        let id = r.u16()?;
        let schema_id = r.u16()?;
        let topic = r.string()?;
        let message_encoding = r.string()?;
        // The metadata map that follows is not needed to read messages.
        if schema_id != 0 && !self.schema_known(schema_id, scan) {
            return Err(format!(
                "channel `{topic}` refers to schema id {schema_id}, which no intact record defines"
            ));
        }
        let channel = ChannelRecord {
            schema_id,
            topic,
            message_encoding,
        };
        let existing = self.channels.get(&id).or_else(|| scan.channels.get(&id));
        match existing {
            Some(old) if *old != channel => Err(format!(
                "channel id {id} is defined twice, as `{}` and as `{}`",
                old.topic, channel.topic
            )),
            Some(_) => Ok(()),
            None => {
                self.channels.insert(id, channel);
                Ok(())
            }
        }
    }

    fn commit(self, scan: &mut Scan) {
        scan.schemas.extend(self.schemas);
        scan.channels.extend(self.channels);
    }
}

struct DecodedChunk {
    definitions: PendingDefinitions,
    message_counts: BTreeMap<u16, u64>,
    message_count: u64,
    time_range: Option<TimeRange>,
    compression: String,
    compressed_size: u64,
    uncompressed_size: u64,
}

/// Decompresses and validates one chunk record body without touching the scan state.
fn decode_chunk(body: &[u8], scan: &Scan) -> Result<DecodedChunk, String> {
    let mut r = ByteReader::new(body);
    let _declared_start = r.u64()?;
    let _declared_end = r.u64()?;
    let uncompressed_size = r.u64()?;
    let crc = r.u32()?;
    let compression = r.string()?;
    let compressed_size = r.u64()?;
    let data = r.take(compressed_size)?;
    if uncompressed_size > MAX_RECORD_BYTES {
        return Err(format!(
            "it declares {uncompressed_size} uncompressed bytes, more than the \
             {MAX_RECORD_BYTES}-byte limit"
        ));
    }
    let records: Cow<'_, [u8]> = match compression.as_str() {
        "" => Cow::Borrowed(data),
        "zstd" => Cow::Owned(decompress_zstd(data, uncompressed_size)?),
        other => return Err(format!("it uses unsupported compression `{other}`")),
    };
    if records.len() as u64 != uncompressed_size {
        return Err(format!(
            "it holds {} bytes of records, not the declared {uncompressed_size}",
            records.len()
        ));
    }
    // A CRC of 0 means the writer did not compute one.
    if crc != 0 {
        let actual = crc32fast::hash(&records);
        if actual != crc {
            return Err(format!(
                "its CRC is {actual:08X}, not the recorded {crc:08X}"
            ));
        }
    }

    let mut decoded = DecodedChunk {
        definitions: PendingDefinitions::default(),
        message_counts: BTreeMap::new(),
        message_count: 0,
        time_range: None,
        compression,
        compressed_size,
        uncompressed_size,
    };
    let mut r = ByteReader::new(&records);
    while !r.is_empty() {
        let opcode = r.u8()?;
        let length = r.u64()?;
        let record = r.take(length)?;
        match opcode {
            op::MESSAGE => {
                let mut m = ByteReader::new(record);
                let channel_id = m.u16()?;
                let _sequence = m.u32()?;
                let log_time = m.u64()?;
                let _publish_time = m.u64()?;
                if !decoded.definitions.channel_known(channel_id, scan) {
                    return Err(format!(
                        "a message logged at {log_time} ns is on channel {channel_id}, which no \
                         intact record defines"
                    ));
                }
                *decoded.message_counts.entry(channel_id).or_insert(0) += 1;
                decoded.message_count += 1;
                TimeRange::extend(&mut decoded.time_range, log_time);
            }
            op::SCHEMA => decoded.definitions.add_schema(record, scan)?,
            op::CHANNEL => decoded.definitions.add_channel(record, scan)?,
            _ => {}
        }
    }
    Ok(decoded)
}

fn decompress_zstd(data: &[u8], uncompressed_size: u64) -> Result<Vec<u8>, String> {
    let decoder = zstd::stream::read::Decoder::with_buffer(data)
        .map_err(|e| format!("its zstd stream cannot start: {e}"))?;
    // Grow with the real output rather than trusting the declared size for the allocation.
    let mut out = Vec::with_capacity(uncompressed_size.min(64 << 20) as usize);
    decoder
        .take(uncompressed_size.saturating_add(1))
        .read_to_end(&mut out)
        .map_err(|e| format!("its zstd data does not decompress: {e}"))?;
    Ok(out)
}

fn commit_chunk(scan: &mut Scan, decoded: DecodedChunk, offset: u64, length: u64) {
    decoded.definitions.commit(scan);
    scan.report.chunks_recovered += 1;
    scan.report.messages_recovered += decoded.message_count;
    for (&id, &n) in &decoded.message_counts {
        *scan.channel_counts.entry(id).or_insert(0) += n;
    }
    // A chunk with only definitions has nothing to read later.
    let Some(range) = decoded.time_range else {
        return;
    };
    TimeRange::extend(&mut scan.time_range, range.start_ns);
    TimeRange::extend(&mut scan.time_range, range.end_ns);
    let index = ChunkIndex {
        message_start_time: range.start_ns,
        message_end_time: range.end_ns,
        chunk_start_offset: offset,
        chunk_length: length,
        message_index_offsets: BTreeMap::new(),
        message_index_length: 0,
        compression: decoded.compression.clone(),
        compressed_size: decoded.compressed_size,
        uncompressed_size: decoded.uncompressed_size,
    };
    scan.chunks.push(ChunkEntry {
        info: ChunkInfo {
            offset,
            length,
            message_start_ns: range.start_ns,
            message_end_ns: range.end_ns,
            compression: decoded.compression,
            compressed_bytes: decoded.compressed_size,
            uncompressed_bytes: decoded.uncompressed_size,
            message_count: Some(decoded.message_count),
        },
        index,
        channels: Some(decoded.message_counts.keys().copied().collect()),
    });
}

fn opcode_name(opcode: u8) -> &'static str {
    match opcode {
        op::HEADER => "header",
        op::FOOTER => "footer",
        op::SCHEMA => "schema",
        op::CHANNEL => "channel",
        op::MESSAGE => "message",
        op::CHUNK => "chunk",
        op::MESSAGE_INDEX => "message index",
        op::CHUNK_INDEX => "chunk index",
        op::ATTACHMENT => "attachment",
        op::ATTACHMENT_INDEX => "attachment index",
        op::STATISTICS => "statistics",
        op::METADATA => "metadata",
        op::METADATA_INDEX => "metadata index",
        op::SUMMARY_OFFSET => "summary offset",
        op::DATA_END => "data end",
        _ => "unknown",
    }
}

/// Little-endian field reader over an untrusted byte slice; every read is bounds-checked.
struct ByteReader<'a> {
    data: &'a [u8],
}

impl<'a> ByteReader<'a> {
    fn new(data: &'a [u8]) -> Self {
        Self { data }
    }

    fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    fn take(&mut self, n: u64) -> Result<&'a [u8], String> {
        let available = self.data.len();
        match usize::try_from(n) {
            Ok(n) if n <= available => {
                let (head, rest) = self.data.split_at(n);
                self.data = rest;
                Ok(head)
            }
            _ => Err(format!(
                "a field declares {n} bytes but only {available} remain in the record"
            )),
        }
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N as u64)?);
        Ok(out)
    }

    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.array::<1>()?[0])
    }

    fn u16(&mut self) -> Result<u16, String> {
        Ok(u16::from_le_bytes(self.array()?))
    }

    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    fn string(&mut self) -> Result<String, String> {
        let len = self.u32()?;
        let bytes = self.take(u64::from(len))?;
        String::from_utf8(bytes.to_vec()).map_err(|_| "a string field is not UTF-8".to_string())
    }
}

#[cfg(test)]
mod metadata_tests {
    use super::*;

    #[test]
    fn metadata_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("meta.mcap");
        let mut w = RecordingWriter::create(&path, WriterOptions::default()).unwrap();
        let entries: BTreeMap<String, String> = [("world", "oak-savanna:7"), ("preset", "cpu")]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        w.write_metadata("rr-sim", &entries).unwrap();
        w.write_raw("/t", "foxglove.Vector2", 5, 5, &[]).unwrap();
        w.finish().unwrap();
        let r = RecordingReader::open(&path).unwrap();
        assert_eq!(
            r.info().metadata,
            vec![MetadataRecord {
                name: "rr-sim".to_string(),
                entries
            }]
        );
        assert_eq!(r.info().message_count, 1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rr_proto::foxglove::{
        Grid, PackedElementField, PointCloud, Pose, Quaternion, Vector2, Vector3,
        packed_element_field::NumericType,
    };
    use rr_proto::roadrunner::v1::{
        LayerEncoding, LayerKind, MapFrameKind, MapLayer, MapSet, MapSource, ModelSource, Odometry,
        PlanarPose, map_source,
    };
    use rr_proto::timestamp_from_nanos;

    const T0: u64 = 1_765_000_000_000_000_000;

    fn floats_to_bytes(values: &[f32]) -> Vec<u8> {
        values.iter().flat_map(|v| v.to_le_bytes()).collect()
    }

    fn pose(x: f64, y: f64) -> Pose {
        Pose {
            position: Some(Vector3 { x, y, z: 0.25 }),
            orientation: Some(Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.38268343236508984,
                w: 0.9238795325112867,
            }),
        }
    }

    fn grid(i: u64) -> Grid {
        let values: Vec<f32> = (0..24).map(|k| k as f32 * 0.5 - i as f32).collect();
        Grid {
            timestamp: Some(timestamp_from_nanos(T0 + i)),
            frame_id: "odom".into(),
            pose: Some(pose(1.5, -2.0)),
            column_count: 4,
            cell_size: Some(Vector2 { x: 0.2, y: 0.2 }),
            row_stride: 32,
            cell_stride: 8,
            fields: vec![
                PackedElementField {
                    name: "elevation".into(),
                    offset: 0,
                    r#type: NumericType::Float32 as i32,
                },
                PackedElementField {
                    name: "traversability".into(),
                    offset: 4,
                    r#type: NumericType::Float32 as i32,
                },
            ],
            data: floats_to_bytes(&values),
        }
    }

    fn cloud(i: u64) -> PointCloud {
        let points: Vec<f32> = (0..40)
            .map(|k| (k as f32).sin() * 10.0 + i as f32)
            .collect();
        PointCloud {
            timestamp: Some(timestamp_from_nanos(T0 + i)),
            frame_id: "lidar".into(),
            pose: Some(pose(0.0, 0.0)),
            point_stride: 16,
            fields: ["x", "y", "z", "intensity"]
                .iter()
                .enumerate()
                .map(|(k, name)| PackedElementField {
                    name: (*name).into(),
                    offset: 4 * k as u32,
                    r#type: NumericType::Float32 as i32,
                })
                .collect(),
            data: floats_to_bytes(&points),
        }
    }

    fn map_set(i: u64) -> MapSet {
        MapSet {
            timestamp: Some(timestamp_from_nanos(T0 + i)),
            frame_id: "odom".into(),
            vehicle_id: "rr-07".into(),
            frame_kind: MapFrameKind::RobotCentric as i32,
            center: Some(PlanarPose {
                x: 12.5,
                y: -3.25,
                z: 0.5,
                yaw: 0.75,
            }),
            resolution: 0.2,
            rows: 2,
            cols: 3,
            layers: vec![MapLayer {
                name: "traversability".into(),
                encoding: LayerEncoding::Float32 as i32,
                scale: 1.0,
                offset: 0.0,
                data: floats_to_bytes(&[0.0, 0.25, 0.5, 0.75, 1.0, f32::NAN]),
                kind: LayerKind::Scalar as i32,
            }],
            source: Some(MapSource {
                kind: Some(map_source::Kind::Roadrunner(ModelSource {
                    model_version: "roadrunner-v7".into(),
                    artifact_sha256: "ab".repeat(32),
                    shadow: true,
                })),
            }),
            sequence: i,
        }
    }

    fn odometry(i: u64) -> Odometry {
        Odometry {
            timestamp: Some(timestamp_from_nanos(T0 + i)),
            frame_id: "odom".into(),
            child_frame_id: "base".into(),
            pose: Some(pose(i as f64, 2.0)),
            linear_velocity: Some(Vector3 {
                x: 3.5,
                y: 0.0,
                z: 0.0,
            }),
            angular_velocity: Some(Vector3 {
                x: 0.0,
                y: 0.0,
                z: -0.125,
            }),
            distance_travelled_m: 100.0 + i as f64,
            pose_covariance: (0..36).map(|k| k as f64 * 1e-3).collect(),
        }
    }

    fn small_chunks() -> WriterOptions {
        WriterOptions {
            chunk_size: 2048,
            ..WriterOptions::default()
        }
    }

    /// Writes `n` odometry messages 1 ms apart on `/odom`, in chunks of about 2 KiB.
    fn write_odometry(path: &Path, n: u64) -> RecordingSummary {
        let mut w = RecordingWriter::create(path, small_chunks()).unwrap();
        for i in 0..n {
            w.write("/odom", T0 + i * 1_000_000, &odometry(i)).unwrap();
        }
        w.finish().unwrap()
    }

    #[test]
    fn output_paths_need_an_existing_directory() {
        let dir = tempfile::tempdir().unwrap();
        assert!(check_output_path(&dir.path().join("a.mcap")).is_ok());
        assert!(check_output_path(Path::new("a.mcap")).is_ok());
        let e = check_output_path(&dir.path().join("missing/a.mcap")).unwrap_err();
        assert!(e.to_string().contains("does not exist"), "{e}");
    }

    #[test]
    fn round_trip_of_several_message_types() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("drive.mcap");
        let mut w = RecordingWriter::create(&path, WriterOptions::default()).unwrap();
        for i in 0..5u64 {
            let t = T0 + i * 100;
            w.write("/map/grid", t, &grid(i)).unwrap();
            w.write("/lidar/points", t + 10, &cloud(i)).unwrap();
            w.write("/map/set", t + 20, &map_set(i)).unwrap();
            w.write("/odom", t + 30, &odometry(i)).unwrap();
        }
        let summary = w.finish().unwrap();
        assert_eq!(summary.path, path);
        assert_eq!(summary.message_count, 20);
        assert_eq!(summary.topics.len(), 4);
        assert_eq!(
            summary.topics["/map/set"].schema_name,
            "roadrunner.v1.MapSet"
        );
        assert_eq!(summary.topics["/odom"].message_count, 5);
        assert_eq!(
            summary.time_range,
            Some(TimeRange {
                start_ns: T0,
                end_ns: T0 + 430
            })
        );
        assert_eq!(summary.file_bytes, fs::metadata(&path).unwrap().len());
        assert!(summary.message_bytes > 0 && summary.chunk_count >= 1);

        let reader = RecordingReader::open(&path).unwrap();
        let info = reader.info();
        assert_eq!(info.message_count, 20);
        assert_eq!(info.time_range, summary.time_range);
        let names: Vec<&str> = info.schemas.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "foxglove.Grid",
                "foxglove.PointCloud",
                "roadrunner.v1.MapSet",
                "roadrunner.v1.Odometry"
            ]
        );
        for s in &info.schemas {
            assert_eq!(s.encoding, "protobuf");
            assert_eq!(s.data, rr_proto::descriptor_set_for(&s.name).unwrap());
        }
        let grid_channel = info.channel("/map/grid").unwrap();
        assert_eq!(grid_channel.schema_name, "foxglove.Grid");
        assert_eq!(grid_channel.message_encoding, "protobuf");
        assert_eq!(grid_channel.message_count, 5);
        assert_eq!(info.topic_counts().values().sum::<u64>(), 20);

        let messages: Vec<RecordedMessage> = reader.messages().map(Result::unwrap).collect();
        assert_eq!(messages.len(), 20);
        assert!(
            messages
                .windows(2)
                .all(|w| w[0].log_time_ns <= w[1].log_time_ns)
        );
        for (k, m) in messages.iter().enumerate() {
            let i = (k / 4) as u64;
            assert_eq!(m.publish_time_ns, m.log_time_ns);
            assert_eq!(m.sequence as u64, i);
            match &*m.topic {
                "/map/grid" => assert_eq!(m.decode::<Grid>().unwrap(), grid(i)),
                "/lidar/points" => assert_eq!(m.decode::<PointCloud>().unwrap(), cloud(i)),
                "/map/set" => {
                    // NaN != NaN, so compare the encoded bytes and a NaN-free field.
                    let decoded = m.decode::<MapSet>().unwrap();
                    assert_eq!(decoded.encode_to_vec(), map_set(i).encode_to_vec());
                    assert_eq!(decoded.source, map_set(i).source);
                    assert_eq!(decoded.center, map_set(i).center);
                }
                "/odom" => assert_eq!(m.decode::<Odometry>().unwrap(), odometry(i)),
                other => panic!("unexpected topic {other}"),
            }
        }
        assert!(reader.recovery_report().is_none());
    }

    #[test]
    fn raw_writes_keep_publish_time_and_count_sequences() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("raw.mcap");
        let mut w = RecordingWriter::create(&path, WriterOptions::default()).unwrap();
        let bytes = odometry(1).encode_to_vec();
        w.write_raw("/odom", "roadrunner.v1.Odometry", 50, 40, &bytes)
            .unwrap();
        w.write_raw("/odom", "roadrunner.v1.Odometry", 60, 55, &bytes)
            .unwrap();
        let err = w
            .write_raw("/x", "roadrunner.v1.Nope", 70, 70, &bytes)
            .unwrap_err();
        assert!(
            matches!(&err, RecordingError::UnknownMessageType { type_name } if type_name == "roadrunner.v1.Nope"),
            "{err}"
        );
        w.finish().unwrap();
        let reader = RecordingReader::open(&path).unwrap();
        let got: Vec<(u64, u64, u32)> = reader
            .messages()
            .map(|m| {
                let m = m.unwrap();
                assert_eq!(m.decode::<Odometry>().unwrap(), odometry(1));
                (m.log_time_ns, m.publish_time_ns, m.sequence)
            })
            .collect();
        assert_eq!(got, [(50, 40, 0), (60, 55, 1)]);
    }

    #[test]
    fn time_range_reads_decode_only_overlapping_chunks() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("odom.mcap");
        let n = 400;
        write_odometry(&path, n);
        let reader = RecordingReader::open(&path).unwrap();
        let total_chunks = reader.chunks().len() as u64;
        assert!(total_chunks >= 20, "only {total_chunks} chunks");

        let all: Vec<u64> = reader.messages().map(|m| m.unwrap().log_time_ns).collect();
        assert_eq!(all.len() as u64, n);
        let full = reader.read_stats();
        assert_eq!(full.chunks_decoded, total_chunks);
        reader.reset_read_stats();

        let (a, b) = (T0 + 100 * 1_000_000, T0 + 150 * 1_000_000);
        let got: Vec<RecordedMessage> =
            reader.messages_in_range(a, b).map(Result::unwrap).collect();
        let expected: Vec<u64> = (100..150).map(|i| T0 + i * 1_000_000).collect();
        assert_eq!(
            got.iter().map(|m| m.log_time_ns).collect::<Vec<_>>(),
            expected
        );
        for m in &got {
            let i = (m.log_time_ns - T0) / 1_000_000;
            assert_eq!(m.decode::<Odometry>().unwrap(), odometry(i));
        }
        let partial = reader.read_stats();
        assert!(
            partial.chunks_decoded < total_chunks / 3,
            "{partial:?} of {total_chunks} chunks"
        );
        assert!(partial.chunk_bytes_read < full.chunk_bytes_read / 3);

        // Range ends are inclusive at the start and exclusive at the end.
        assert_eq!(reader.messages_in_range(a, a + 1).count(), 1);
        assert_eq!(reader.messages_in_range(a, a).count(), 0);
        assert_eq!(reader.messages_in_range(0, T0).count(), 0);
        let err = reader.messages_in_range(b, a).next().unwrap().unwrap_err();
        assert!(matches!(err, RecordingError::InvalidRange { .. }), "{err}");
    }

    #[test]
    fn topic_filter_selects_topics_and_skips_their_chunks() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("topics.mcap");
        let mut w = RecordingWriter::create(&path, small_chunks()).unwrap();
        for i in 0..100u64 {
            w.write("/odom", T0 + i, &odometry(i)).unwrap();
        }
        for i in 0..10u64 {
            w.write("/map/set", T0 + 1000 + i, &map_set(i)).unwrap();
        }
        w.finish().unwrap();
        let reader = RecordingReader::open(&path).unwrap();
        let total = reader.chunks().len() as u64;
        let maps: Vec<RecordedMessage> = reader
            .read(&ReadFilter::new().topic("/map/set"))
            .map(Result::unwrap)
            .collect();
        assert_eq!(maps.len(), 10);
        assert!(maps.iter().all(|m| &*m.topic == "/map/set"));
        assert!(reader.read_stats().chunks_decoded < total);
        let both = reader.read(&ReadFilter::new().topics(["/map/set", "/odom"]));
        assert_eq!(both.count(), 110);
        assert_eq!(reader.read(&ReadFilter::new().topic("/nope")).count(), 0);
        let combined = ReadFilter::new()
            .topic("/odom")
            .time_range(T0 + 10, T0 + 20);
        assert_eq!(reader.read(&combined).count(), 10);
    }

    #[test]
    fn files_that_are_not_mcap_give_not_mcap() {
        let dir = tempfile::tempdir().unwrap();
        let empty = dir.path().join("empty.mcap");
        fs::write(&empty, b"").unwrap();
        let text = dir.path().join("notes.mcap");
        fs::write(&text, b"just some notes about the drive\n").unwrap();
        let random = dir.path().join("random.mcap");
        let bytes: Vec<u8> = (0..4096u32)
            .map(|k| (k.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        fs::write(&random, &bytes).unwrap();

        for (path, needle) in [
            (&empty, "empty"),
            (&text, "just some notes"),
            (&random, "starting with bytes"),
        ] {
            let err = RecordingReader::open(path).unwrap_err();
            let msg = err.to_string();
            assert!(matches!(err, RecordingError::NotMcap { .. }), "{msg}");
            assert!(msg.contains(needle), "{msg}");
            assert!(msg.contains(&*path.to_string_lossy()), "{msg}");
            assert!(msg.contains("89 4D 43 41 50 30 0D 0A"), "{msg}");
        }
        assert!(matches!(
            RecordingReader::recover(&text),
            Err(RecordingError::NotMcap { .. })
        ));
        assert!(matches!(
            RecordingReader::recover(&random),
            Err(RecordingError::NotMcap { .. })
        ));
        // A crash can leave an empty file, so recovery accepts it.
        let (reader, report) = RecordingReader::recover(&empty).unwrap();
        assert_eq!(report.stop, StopReason::Empty);
        assert_eq!(reader.messages().count(), 0);
    }

    #[test]
    fn decoding_as_the_wrong_type_is_a_schema_mismatch() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("grid.mcap");
        let mut w = RecordingWriter::create(&path, WriterOptions::default()).unwrap();
        w.write("/map/grid", T0, &grid(0)).unwrap();
        w.finish().unwrap();
        let reader = RecordingReader::open(&path).unwrap();
        let msg = reader.messages().next().unwrap().unwrap();
        let err = msg.decode::<PointCloud>().unwrap_err();
        match &err {
            RecordingError::SchemaMismatch {
                topic,
                expected,
                found,
            } => {
                assert_eq!(topic, "/map/grid");
                assert_eq!(expected, "foxglove.PointCloud");
                assert_eq!(found, "foxglove.Grid");
            }
            other => panic!("expected SchemaMismatch, got {other}"),
        }
        let mut garbled = msg.clone();
        garbled.data = vec![0xff; 7];
        assert!(matches!(
            garbled.decode::<Grid>(),
            Err(RecordingError::Decode { .. })
        ));
    }

    #[test]
    fn one_topic_cannot_carry_two_types() {
        let dir = tempfile::tempdir().unwrap();
        let mut w =
            RecordingWriter::create(dir.path().join("x.mcap"), WriterOptions::default()).unwrap();
        w.write("/a", T0, &grid(0)).unwrap();
        let err = w.write("/a", T0 + 1, &cloud(0)).unwrap_err();
        assert!(
            matches!(&err, RecordingError::TopicTypeConflict { topic, existing, requested }
                if topic == "/a" && existing == "foxglove.Grid" && requested == "foxglove.PointCloud"),
            "{err}"
        );
        // The writer stays usable after a rejected write.
        w.write("/a", T0 + 2, &grid(1)).unwrap();
        assert_eq!(w.finish().unwrap().message_count, 2);
    }

    #[test]
    fn writing_into_a_missing_directory_is_a_clear_io_error() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("no-such-dir");
        let err =
            RecordingWriter::create(missing.join("x.mcap"), WriterOptions::default()).unwrap_err();
        let msg = err.to_string();
        match &err {
            RecordingError::Io { path, source, .. } => {
                assert_eq!(path, &missing);
                assert_eq!(source.kind(), io::ErrorKind::NotFound);
            }
            other => panic!("expected Io, got {other}"),
        }
        assert!(
            msg.contains("no-such-dir") && msg.contains("directory"),
            "{msg}"
        );
        let err = RecordingReader::open(missing.join("x.mcap")).unwrap_err();
        assert!(matches!(err, RecordingError::Io { .. }), "{err}");
    }

    #[test]
    fn final_name_appears_only_after_finish() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("seg-0001.mcap");
        let mut w = RecordingWriter::create(&path, WriterOptions::default()).unwrap();
        let temp = w.temp_path().to_path_buf();
        assert_eq!(temp.parent(), Some(dir.path()));
        let temp_name = temp.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            temp_name.starts_with(&format!("seg-0001.mcap.tmp-{}-", std::process::id())),
            "{temp_name}"
        );
        w.write("/odom", T0, &odometry(0)).unwrap();
        assert!(temp.exists());
        assert!(!path.exists());
        w.finish().unwrap();
        assert!(path.exists());
        assert!(!temp.exists());
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);

        // Dropped without finish: the temporary file stays, the final name never appears.
        let dropped = dir.path().join("seg-0002.mcap");
        let mut w = RecordingWriter::create(&dropped, WriterOptions::default()).unwrap();
        let temp = w.temp_path().to_path_buf();
        w.write("/odom", T0, &odometry(0)).unwrap();
        drop(w);
        assert!(temp.exists());
        assert!(!dropped.exists());
        let (reader, _) = RecordingReader::recover(&temp).unwrap();
        assert_eq!(reader.messages().count(), 1);

        // Aborted: nothing stays.
        let aborted = dir.path().join("seg-0003.mcap");
        let mut w = RecordingWriter::create(&aborted, WriterOptions::default()).unwrap();
        let temp = w.temp_path().to_path_buf();
        w.write("/odom", T0, &odometry(0)).unwrap();
        w.abort().unwrap();
        assert!(!temp.exists() && !aborted.exists());
    }

    #[test]
    fn finish_replaces_an_existing_file_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.mcap");
        fs::write(&path, b"old").unwrap();
        let mut w = RecordingWriter::create(&path, WriterOptions::default()).unwrap();
        w.write("/odom", T0, &odometry(0)).unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"old");
        w.finish().unwrap();
        assert_eq!(RecordingReader::open(&path).unwrap().messages().count(), 1);
    }

    #[test]
    fn truncated_files_are_refused_by_open_and_salvaged_by_recover() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("full.mcap");
        write_odometry(&path, 200);
        let intact = RecordingReader::open(&path).unwrap();
        let chunks: Vec<ChunkInfo> = intact.chunks().cloned().collect();
        let bytes = fs::read(&path).unwrap();
        // Cut in the middle of the fifth chunk: the first four survive.
        let cut = (chunks[4].offset + chunks[4].length / 2) as usize;
        let cut_path = dir.path().join("cut.mcap");
        fs::write(&cut_path, &bytes[..cut]).unwrap();

        let err = RecordingReader::open(&cut_path).unwrap_err();
        assert!(matches!(err, RecordingError::Truncated { .. }), "{err}");
        assert!(err.to_string().contains("recover"), "{err}");

        let (reader, report) = RecordingReader::recover(&cut_path).unwrap();
        let expected: u64 = chunks[..4]
            .iter()
            .map(|c| {
                intact
                    .messages_in_range(c.message_start_ns, c.message_end_ns + 1)
                    .count() as u64
            })
            .sum();
        assert_eq!(report.chunks_recovered, 4);
        assert_eq!(report.messages_recovered, expected);
        assert_eq!(report.valid_data_end, chunks[4].offset);
        assert_eq!(report.bytes_lost, cut as u64 - chunks[4].offset);
        assert!(
            matches!(
                report.stop,
                StopReason::TruncatedRecord {
                    opcode: op::CHUNK,
                    ..
                }
            ),
            "{report}"
        );
        let text = report.to_string();
        assert!(
            text.contains("chunk record") && text.contains("bytes lost"),
            "{text}"
        );
        let got: Vec<RecordedMessage> = reader.messages().map(Result::unwrap).collect();
        assert_eq!(got.len() as u64, expected);
        for (i, m) in got.iter().enumerate() {
            assert_eq!(m.decode::<Odometry>().unwrap(), odometry(i as u64));
        }
        assert_eq!(reader.info().message_count, expected);
        assert_eq!(
            reader.info().channel("/odom").unwrap().message_count,
            expected
        );
        assert_eq!(reader.recovery_report(), Some(&report));
        // Time-range reads work on the recovered index too.
        let sub: Vec<u64> = reader
            .messages_in_range(T0 + 3_000_000, T0 + 5_000_000)
            .map(|m| m.unwrap().log_time_ns)
            .collect();
        assert_eq!(sub, [T0 + 3_000_000, T0 + 4_000_000]);

        let fallback = RecordingReader::open_or_recover(&cut_path).unwrap();
        assert_eq!(fallback.messages().count() as u64, expected);
        assert!(fallback.recovery_report().is_some());

        // Recovering the intact file loses nothing.
        let (whole, report) = RecordingReader::recover(&path).unwrap();
        assert!(report.is_lossless(), "{report}");
        assert_eq!(whole.messages().count(), 200);
        assert_eq!(report.chunks_recovered as usize, chunks.len());
    }

    #[test]
    fn a_damaged_chunk_is_skipped_and_reported() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("full.mcap");
        write_odometry(&path, 200);
        let chunks: Vec<ChunkInfo> = RecordingReader::open(&path)
            .unwrap()
            .chunks()
            .cloned()
            .collect();
        let mut bytes = fs::read(&path).unwrap();
        // Flip a byte inside the compressed data of the third chunk.
        let target = (chunks[2].offset + chunks[2].length - 10) as usize;
        bytes[target] ^= 0x5a;
        let bad = dir.path().join("bad.mcap");
        fs::write(&bad, &bytes).unwrap();
        let (reader, report) = RecordingReader::recover(&bad).unwrap();
        assert_eq!(report.damaged_chunks.len(), 1, "{report}");
        assert_eq!(report.damaged_chunks[0].offset, chunks[2].offset);
        assert_eq!(report.chunks_recovered as usize, chunks.len() - 1);
        assert_eq!(report.bytes_lost, chunks[2].length);
        assert_eq!(report.stop, StopReason::DataEnd);
        assert!(!report.is_lossless());
        let n = reader.messages().map(Result::unwrap).count() as u64;
        assert_eq!(n, report.messages_recovered);
        assert!(n < 200);
    }

    #[test]
    fn a_summary_that_trips_the_mcap_parser_is_corrupt_not_a_panic() {
        // An uncompressed "chunk" inside the summary whose inner record runs past the chunk's
        // end: the mcap crate's record parser underflows on it.
        let mut b = mcap::MAGIC.to_vec();
        b.push(op::HEADER);
        b.extend(8u64.to_le_bytes());
        b.extend([0u8; 8]);
        b.push(op::DATA_END);
        b.extend(4u64.to_le_bytes());
        b.extend([0u8; 4]);
        let summary_start = b.len() as u64;
        b.push(op::CHUNK);
        b.extend(49u64.to_le_bytes());
        b.extend([0u8; 16]); // start and end time
        b.extend(9u64.to_le_bytes()); // uncompressed size
        b.extend([0u8; 8]); // crc, empty compression string
        b.extend(9u64.to_le_bytes()); // compressed size
        b.push(op::MESSAGE);
        b.extend(14u64.to_le_bytes());
        b.push(op::FOOTER);
        b.extend(20u64.to_le_bytes());
        b.extend(summary_start.to_le_bytes());
        b.extend([0u8; 12]);
        b.extend(mcap::MAGIC);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("crafted.mcap");
        fs::write(&path, &b).unwrap();
        let err = RecordingReader::open(&path).unwrap_err();
        assert!(matches!(err, RecordingError::Corrupt { .. }), "{err}");
        let (reader, report) = RecordingReader::recover(&path).unwrap();
        assert_eq!(report.stop, StopReason::DataEnd);
        assert_eq!(reader.messages().count(), 0);
    }

    #[test]
    fn garbage_never_panics() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("full.mcap");
        write_odometry(&path, 60);
        let original = fs::read(&path).unwrap();
        let probe = dir.path().join("probe.mcap");
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for round in 0..300 {
            let mut bytes = original.clone();
            let flips = 1 + (next() % 8) as usize;
            for _ in 0..flips {
                let at = (next() % bytes.len() as u64) as usize;
                bytes[at] = next() as u8;
            }
            if round % 3 == 0 {
                // Overwrite a whole run with noise, lengths included.
                let at = (next() % bytes.len() as u64) as usize;
                let end = (at + 64).min(bytes.len());
                for b in &mut bytes[at..end] {
                    *b = next() as u8;
                }
            }
            fs::write(&probe, &bytes).unwrap();
            if let Ok(reader) = RecordingReader::open(&probe) {
                for m in reader.messages().take(1000) {
                    let _ = m.map(|m| m.decode::<Odometry>());
                }
            }
            if let Ok((reader, _)) = RecordingReader::recover(&probe) {
                for m in reader.messages().take(1000) {
                    let _ = m.map(|m| m.decode::<Odometry>());
                }
            }
        }
    }
}
