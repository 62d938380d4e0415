//! The hub's segment store: verified spool segments, content-addressed by sha256, written so that
//! a crash at any instant leaves either no trace of a segment or a complete, verified one.
//!
//! # Layout of the data directory
//!
//! ```text
//! <dir>/store.json                                  {"format":"rr-hub-store","version":1}
//! <dir>/lock                                        held (flock) by the one writing rr-hub
//! <dir>/blobs/sha256/<ab>/<sha256>.mcap             a verified segment, named by its hash
//!                                                   (<ab> = its first two hex digits), read-only
//! <dir>/blobs/sha256/<ab>/<sha256>.manifest.pb      the SegmentManifest (protobuf) of the
//!                                                   segment that first brought these bytes
//! <dir>/segments/<vehicle>/<segment_id>             "<sha256>\n": this segment is stored; the
//!                                                   hub acknowledges only what has this record
//! <dir>/staging/<vehicle>/<segment_id>.part         bytes fetched so far (a transfer resumes
//!                                                   from its length)
//! <dir>/quarantine/<vehicle>/<segment_id>.<unix_ms>.mcap        a segment that failed its checks
//! <dir>/quarantine/<vehicle>/<segment_id>.<unix_ms>.reason.txt  why, and what to do
//! <dir>/ingest.jsonl       one line per stored segment id (IngestRecord)
//! <dir>/quarantine.jsonl   one line per quarantined file (QuarantineEntry)
//! <dir>/refused.jsonl      one line per refused vehicle and hub run (RefusedVehicle)
//! *.tmp-<pid>-<n>          a temporary file; deleted by Store::open
//! ```
//!
//! `segments/` is the truth: a catalogue is rebuilt by reading every record, the blob it names
//! and the manifest beside the blob. The `.jsonl` logs are for people and tests; a line lost in
//! a crash is restored by [`Store::open`] from `segments/`.
//!
//! # Order of a commit, and what a crash at each step leaves
//!
//! 1. The `.part` is complete, fsynced, hashed and opened as MCAP: before this nothing of the
//!    segment is outside `staging/`; a restart resumes or re-checks the part.
//! 2. The part is renamed to its blob (atomic; a blob under its final name is therefore always
//!    complete and verified) and the directories are fsynced. A crash here leaves a blob
//!    without a record: [`Store::record_existing`] finishes it when the vehicle offers the
//!    segment again (it does, since it was not acknowledged), without fetching it again.
//! 3. The manifest is written beside the blob (temporary file, fsync, rename).
//! 4. The record `segments/<vehicle>/<segment_id>` is written the same way: the segment is
//!    stored.
//! 5. The line is appended to `ingest.jsonl` (fsynced); after a crash before it,
//!    [`Store::open`] appends it. Only then does the ingest acknowledge the segment.
//!
//! Bytes are never stored twice: a blob that exists is never written again, whichever vehicle
//! or segment brings the same bytes.

use std::collections::HashSet;
use std::fs::{self, File, OpenOptions};
use std::io::{self, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use edge::keys::valid_id;
use gridmap::recording::RecordingReader;
use prost::Message;
use rr_proto::roadrunner::v1::SegmentManifest;
use serde::{Deserialize, Serialize};

use crate::fsutil::{self, IoFailure, TEMP_MARK};
use crate::manifest::{ManifestError, is_sha256_hex};

/// Name of the layout file in the data directory.
pub const LAYOUT_FILE: &str = "store.json";
/// The `format` field of the layout file.
pub const LAYOUT_FORMAT: &str = "rr-hub-store";
/// The layout version this build reads and writes.
pub const LAYOUT_VERSION: u32 = 1;
/// Log of stored segments.
pub const INGEST_LOG: &str = "ingest.jsonl";
/// Log of quarantined segments.
pub const QUARANTINE_LOG: &str = "quarantine.jsonl";
/// Log of refused vehicles.
pub const REFUSED_LOG: &str = "refused.jsonl";

const BLOB_EXT: &str = "mcap";
const MANIFEST_SUFFIX: &str = ".manifest.pb";
const PART_SUFFIX: &str = ".part";
const REASON_SUFFIX: &str = ".reason.txt";

/// Errors of the store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// A file operation failed.
    #[error("hub store: cannot {action} `{}`: {source}", .path.display())]
    Io {
        /// What was being done.
        action: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        source: io::Error,
    },
    /// Another process writes this data directory.
    #[error(
        "hub store: `{}` is in use by another rr-hub serve; stop it first or give another --data \
         directory",
        .0.display()
    )]
    Locked(PathBuf),
    /// The directory is not a hub store (or one of another layout version).
    #[error("hub store: `{}` is not a hub data directory: {detail}", .path.display())]
    NotAStore {
        /// The directory.
        path: PathBuf,
        /// What is wrong and what to do.
        detail: String,
    },
    /// A file in the store is not what its name says.
    #[error(
        "hub store: `{}` is damaged: {detail}; run `rr-hub verify` and move the file out of the \
         data directory",
        .path.display()
    )]
    Damaged {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// A vehicle or segment id that cannot name a file.
    #[error("hub store: `{0}` is not a valid id (1-64 characters of [A-Za-z0-9_-])")]
    InvalidId(String),
    /// A sha256 that is not 64 lowercase hex digits.
    #[error("hub store: `{0}` is not a sha256 (64 lowercase hex digits)")]
    InvalidSha256(String),
    /// The manifest is unusable.
    #[error("hub store: {0}")]
    Manifest(#[from] ManifestError),
    /// A segment id already stored with other bytes.
    #[error(
        "hub store: segment `{segment_id}` of vehicle `{vehicle}` is stored with sha256 \
         {stored}, but is now offered with sha256 {offered}; a segment id must never be reused \
         (was the vehicle's spool wiped?): the hub will not acknowledge it"
    )]
    Conflict {
        /// The vehicle.
        vehicle: String,
        /// The segment.
        segment_id: String,
        /// The hash on record.
        stored: String,
        /// The hash offered now.
        offered: String,
    },
    /// The store was opened read-only.
    #[error("hub store: opened read-only (rr-hub ls / verify), cannot {0}")]
    ReadOnly(&'static str),
}

impl From<IoFailure> for StoreError {
    fn from(f: IoFailure) -> Self {
        Self::Io {
            action: f.action,
            path: f.path,
            source: f.source,
        }
    }
}

/// One line of `ingest.jsonl`: a segment id stored.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct IngestRecord {
    /// The vehicle.
    pub vehicle: String,
    /// The segment.
    pub segment_id: String,
    /// sha256 of its bytes, the name of its blob.
    pub sha256: String,
    /// Its size.
    pub bytes: u64,
    /// True when another segment had brought these bytes already, so none were stored now.
    pub duplicate: bool,
    /// When the record was made, ms since the Unix epoch.
    pub received_unix_ms: u64,
}

/// One line of `quarantine.jsonl`: a fetched segment that failed its checks.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct QuarantineEntry {
    /// The vehicle.
    pub vehicle: String,
    /// The segment.
    pub segment_id: String,
    /// sha256 the manifest promised.
    pub expected_sha256: String,
    /// sha256 of the bytes received.
    pub found_sha256: String,
    /// Size the manifest promised.
    pub expected_bytes: u64,
    /// Bytes received.
    pub found_bytes: u64,
    /// What is wrong.
    pub reason: String,
    /// The quarantined file.
    pub path: PathBuf,
    /// When, ms since the Unix epoch.
    pub quarantined_unix_ms: u64,
}

/// One line of `refused.jsonl`: a vehicle not in the accepted list came online.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RefusedVehicle {
    /// The vehicle.
    pub vehicle: String,
    /// Its liveliness key.
    pub key: String,
    /// Why it was refused.
    pub reason: String,
    /// When, ms since the Unix epoch.
    pub seen_unix_ms: u64,
}

/// What is wrong with a fetched segment.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Defect {
    /// The file is not as long as the manifest says.
    #[error("{found} bytes received, the manifest says {expected}")]
    Size {
        /// Size in the manifest.
        expected: u64,
        /// Size received.
        found: u64,
    },
    /// The bytes do not hash to the manifest's sha256.
    #[error("sha256 of the bytes received is {found}, the manifest says {expected}")]
    Sha256 {
        /// Hash in the manifest.
        expected: String,
        /// Hash of the bytes.
        found: String,
    },
    /// The bytes match the manifest but are no complete MCAP file.
    #[error("the bytes match the manifest but are not a readable MCAP recording: {0}")]
    NotMcap(String),
}

impl Defect {
    /// Whether fetching again may cure it: a torn `.part` left by a crash, or a transfer that
    /// went wrong, gives wrong bytes; a bad file on the vehicle stays bad.
    pub fn may_be_transfer_error(&self) -> bool {
        matches!(self, Self::Size { .. } | Self::Sha256 { .. })
    }
}

/// What [`Store::store_part`] did with a complete `.part`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PartVerdict {
    /// Verified and stored.
    Stored(IngestRecord),
    /// Failed a check; the part is still in `staging/`.
    Defective(Defect),
}

/// What [`Store::open`] found and repaired.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct OpenReport {
    /// Temporary files of a crashed writer, deleted.
    pub temp_files_removed: usize,
    /// Bytes of half-written log lines cut off.
    pub torn_log_bytes: u64,
    /// `ingest.jsonl` lines restored from `segments/`.
    pub ingest_lines_restored: usize,
    /// `.part` files of segments already stored, deleted.
    pub stale_parts_removed: usize,
    /// `.part` files waiting to be resumed: (vehicle, segment id, bytes).
    pub parts: Vec<(String, String, u64)>,
    /// Blobs without a manifest (a crash between steps 2 and 3), finished when offered again.
    pub blobs_without_manifest: usize,
}

/// A segment being fetched into `staging/`.
#[derive(Debug)]
pub struct Part {
    path: PathBuf,
    file: File,
    len: u64,
}

impl Part {
    /// Bytes in the part.
    pub fn len(&self) -> u64 {
        self.len
    }

    /// Whether the part holds no bytes yet.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends the next bytes of the segment.
    pub fn append(&mut self, bytes: &[u8]) -> Result<(), StoreError> {
        // No fsync per chunk: a process crash loses nothing written, and what a power loss
        // tears is caught by the hash and fetched again.
        self.file
            .write_all(bytes)
            .map_err(fsutil::ctx("write", &self.path))?;
        self.len += bytes.len() as u64;
        Ok(())
    }
}

/// A stored segment as [`Store::list`] reports it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentListing {
    /// The vehicle.
    pub vehicle: String,
    /// The segment.
    pub segment_id: String,
    /// sha256, the blob's name.
    pub sha256: String,
    /// Size of the blob; `None` when it is missing.
    pub bytes: Option<u64>,
    /// Log time of the first message, ns since the Unix epoch (from the manifest).
    pub start_unix_ns: Option<u64>,
    /// Log time of the last message, ns since the Unix epoch (from the manifest).
    pub end_unix_ns: Option<u64>,
    /// Distance driven inside the segment, metres (from the manifest).
    pub distance_m: Option<f64>,
    /// The drive (from the manifest).
    pub drive_id: Option<String>,
    /// What is wrong with the entry, if anything (`rr-hub verify` tells more).
    pub problem: Option<String>,
}

/// What [`Store::verify`] checked and found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct VerifyReport {
    /// Blobs re-hashed.
    pub blobs: usize,
    /// Bytes re-hashed.
    pub bytes: u64,
    /// Segment records checked.
    pub records: usize,
    /// Files that are wrong: path and what is wrong.
    pub bad: Vec<(PathBuf, String)>,
    /// Files that are incomplete but harmless (a crash between commit steps): path and why.
    pub warnings: Vec<(PathBuf, String)>,
}

impl VerifyReport {
    /// Whether nothing is wrong.
    pub fn is_ok(&self) -> bool {
        self.bad.is_empty()
    }
}

#[derive(Serialize, Deserialize)]
struct Layout {
    format: String,
    version: u32,
}

/// The content-addressed segment store of one data directory.
#[derive(Debug)]
pub struct Store {
    root: PathBuf,
    writable: bool,
    // Serialises log appends of concurrent vehicle tasks, so lines never interleave.
    log_lock: Mutex<()>,
    _lock: Option<File>,
}

fn check_id(id: &str) -> Result<(), StoreError> {
    if valid_id(id) {
        Ok(())
    } else {
        Err(StoreError::InvalidId(id.to_string()))
    }
}

fn check_sha(sha: &str) -> Result<(), StoreError> {
    if is_sha256_hex(sha) {
        Ok(())
    } else {
        Err(StoreError::InvalidSha256(sha.to_string()))
    }
}

impl Store {
    /// Opens (creating if needed) the data directory `root` for writing: takes its lock,
    /// deletes temporary files, cuts torn log lines, restores log lines lost in a crash and
    /// deletes parts of segments already stored.
    pub fn open(root: impl AsRef<Path>) -> Result<(Self, OpenReport), StoreError> {
        let root = root.as_ref().to_path_buf();
        fsutil::ensure_dir(&root)?;
        if !root.join(LAYOUT_FILE).exists() {
            // Before the lock file exists: a refused directory is left as it was.
            Self::refuse_foreign(&root)?;
        }
        let lock_path = root.join("lock");
        let lock = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&lock_path)
            .map_err(fsutil::ctx("open the lock file", &lock_path))?;
        match lock.try_lock() {
            Ok(()) => {}
            Err(fs::TryLockError::WouldBlock) => return Err(StoreError::Locked(root)),
            Err(fs::TryLockError::Error(e)) => {
                return Err(fsutil::ctx("lock", &lock_path)(e).into());
            }
        }
        Self::check_or_write_layout(&root)?;
        let store = Self {
            root,
            writable: true,
            log_lock: Mutex::new(()),
            _lock: Some(lock),
        };
        for dir in [store.blobs_dir(), store.segments_dir(), store.staging_dir()] {
            fsutil::ensure_dir(&dir)?;
        }
        fsutil::ensure_dir(&store.quarantine_dir())?;
        let report = store.repair()?;
        Ok((store, report))
    }

    /// Opens an existing data directory for reading only (`rr-hub ls`, `verify`): no lock, no
    /// repair, so it works beside a running `rr-hub serve`.
    pub fn open_read_only(root: impl AsRef<Path>) -> Result<Self, StoreError> {
        let root = root.as_ref().to_path_buf();
        let layout = root.join(LAYOUT_FILE);
        if !layout.is_file() {
            return Err(StoreError::NotAStore {
                path: root,
                detail: format!(
                    "it has no {LAYOUT_FILE}; give the --data directory of an rr-hub serve"
                ),
            });
        }
        Self::check_or_write_layout(&root)?;
        Ok(Self {
            root,
            writable: false,
            log_lock: Mutex::new(()),
            _lock: None,
        })
    }

    /// A hub must not scatter its directories into a directory that holds other data.
    fn refuse_foreign(root: &Path) -> Result<(), StoreError> {
        let foreign: Vec<String> = fsutil::list_dir(root)?
            .into_iter()
            .map(|(name, _)| name)
            .filter(|n| n != "lock" && !n.contains(TEMP_MARK))
            .collect();
        if foreign.is_empty() {
            return Ok(());
        }
        Err(StoreError::NotAStore {
            path: root.to_path_buf(),
            detail: format!(
                "it is not empty ({}) and has no {LAYOUT_FILE}; give an empty or new directory",
                foreign.join(", ")
            ),
        })
    }

    fn check_or_write_layout(root: &Path) -> Result<(), StoreError> {
        let path = root.join(LAYOUT_FILE);
        match fs::read(&path) {
            Ok(bytes) => {
                let layout: Layout =
                    serde_json::from_slice(&bytes).map_err(|e| StoreError::NotAStore {
                        path: root.to_path_buf(),
                        detail: format!("{LAYOUT_FILE} is not the hub's layout file: {e}"),
                    })?;
                if layout.format != LAYOUT_FORMAT || layout.version != LAYOUT_VERSION {
                    return Err(StoreError::NotAStore {
                        path: root.to_path_buf(),
                        detail: format!(
                            "{LAYOUT_FILE} says format `{}` version {}, this rr-hub reads `{}` \
                             version {}; use the rr-hub that wrote it",
                            layout.format, layout.version, LAYOUT_FORMAT, LAYOUT_VERSION
                        ),
                    });
                }
                Ok(())
            }
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                Self::refuse_foreign(root)?;
                let layout = Layout {
                    format: LAYOUT_FORMAT.into(),
                    version: LAYOUT_VERSION,
                };
                let json = serde_json::to_vec(&layout).unwrap_or_default();
                fsutil::write_atomically(&path, &json)?;
                Ok(())
            }
            Err(e) => Err(fsutil::ctx("read", &path)(e).into()),
        }
    }

    /// The data directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    fn blobs_dir(&self) -> PathBuf {
        self.root.join("blobs").join("sha256")
    }

    fn segments_dir(&self) -> PathBuf {
        self.root.join("segments")
    }

    fn staging_dir(&self) -> PathBuf {
        self.root.join("staging")
    }

    fn quarantine_dir(&self) -> PathBuf {
        self.root.join("quarantine")
    }

    fn log(&self, name: &str) -> PathBuf {
        self.root.join(name)
    }

    fn writable(&self, what: &'static str) -> Result<(), StoreError> {
        if self.writable {
            Ok(())
        } else {
            Err(StoreError::ReadOnly(what))
        }
    }

    /// Path of the blob with this sha256.
    pub fn blob_path(&self, sha256: &str) -> Result<PathBuf, StoreError> {
        check_sha(sha256)?;
        Ok(self
            .blobs_dir()
            .join(&sha256[..2])
            .join(format!("{sha256}.{BLOB_EXT}")))
    }

    /// Path of the manifest beside the blob with this sha256.
    pub fn blob_manifest_path(&self, sha256: &str) -> Result<PathBuf, StoreError> {
        check_sha(sha256)?;
        Ok(self
            .blobs_dir()
            .join(&sha256[..2])
            .join(format!("{sha256}{MANIFEST_SUFFIX}")))
    }

    /// Path of the record of a segment.
    pub fn record_path(&self, vehicle: &str, segment_id: &str) -> Result<PathBuf, StoreError> {
        check_id(vehicle)?;
        check_id(segment_id)?;
        Ok(self.segments_dir().join(vehicle).join(segment_id))
    }

    /// Path of the `.part` of a segment being fetched.
    pub fn part_path(&self, vehicle: &str, segment_id: &str) -> Result<PathBuf, StoreError> {
        check_id(vehicle)?;
        check_id(segment_id)?;
        Ok(self
            .staging_dir()
            .join(vehicle)
            .join(format!("{segment_id}{PART_SUFFIX}")))
    }

    /// Whether a blob with this sha256 is stored.
    pub fn has_blob(&self, sha256: &str) -> Result<bool, StoreError> {
        Ok(self.blob_path(sha256)?.is_file())
    }

    /// The sha256 a segment is stored with, or `None` when it is not stored.
    pub fn lookup(&self, vehicle: &str, segment_id: &str) -> Result<Option<String>, StoreError> {
        let path = self.record_path(vehicle, segment_id)?;
        let text = match fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(fsutil::ctx("read", &path)(e).into()),
        };
        let sha = text.trim();
        if !is_sha256_hex(sha) {
            return Err(StoreError::Damaged {
                path,
                detail: format!("a segment record holds `{sha}`, not a sha256"),
            });
        }
        Ok(Some(sha.to_string()))
    }

    /// The quarantined file of a segment, if it was quarantined: the hub does not fetch such a
    /// segment again until the file is deleted.
    pub fn quarantined(
        &self,
        vehicle: &str,
        segment_id: &str,
    ) -> Result<Option<PathBuf>, StoreError> {
        check_id(vehicle)?;
        check_id(segment_id)?;
        // Ids have no `.`, so `<segment_id>.` prefixes only this segment's files.
        let prefix = format!("{segment_id}.");
        let found = fsutil::list_dir(&self.quarantine_dir().join(vehicle))?
            .into_iter()
            .find(|(name, _)| {
                name.starts_with(&prefix)
                    && name.ends_with(&format!(".{BLOB_EXT}"))
                    && !name.contains(TEMP_MARK)
            })
            .map(|(_, path)| path);
        Ok(found)
    }

    /// Opens the `.part` of a segment of `size` bytes, creating it empty or keeping what an
    /// earlier transfer left (a part longer than `size` cannot be a prefix and starts over).
    pub fn open_part(
        &self,
        vehicle: &str,
        segment_id: &str,
        size: u64,
    ) -> Result<Part, StoreError> {
        self.writable("fetch a segment")?;
        let path = self.part_path(vehicle, segment_id)?;
        fsutil::ensure_dir(fsutil::parent(&path))?;
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(fsutil::ctx("open", &path))?;
        let mut len = file.metadata().map_err(fsutil::ctx("stat", &path))?.len();
        if len > size {
            tracing::warn!(
                part = %path.display(),
                bytes = len,
                size,
                "part is longer than its segment; starting the transfer over"
            );
            file.set_len(0).map_err(fsutil::ctx("truncate", &path))?;
            len = 0;
        }
        file.seek(SeekFrom::Start(len))
            .map_err(fsutil::ctx("seek", &path))?;
        Ok(Part { path, file, len })
    }

    /// Deletes the `.part` of a segment (to fetch it again from the start).
    pub fn discard_part(&self, vehicle: &str, segment_id: &str) -> Result<(), StoreError> {
        self.writable("discard a part")?;
        let path = self.part_path(vehicle, segment_id)?;
        if fsutil::remove_if_exists(&path)? {
            fsutil::sync_dir(fsutil::parent(&path))?;
        }
        Ok(())
    }

    /// Verifies the complete `.part` of the segment `m` of `vehicle` (size, sha256, MCAP with
    /// summary) and, when it passes, commits it (see the module documentation for the order).
    /// A defective part stays where it is for [`Self::discard_part`] or
    /// [`Self::quarantine_part`].
    pub fn store_part(
        &self,
        vehicle: &str,
        m: &SegmentManifest,
    ) -> Result<PartVerdict, StoreError> {
        self.writable("store a segment")?;
        crate::manifest::validate(m, vehicle, u64::MAX)?;
        let part = self.part_path(vehicle, &m.segment_id)?;
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(&part)
            .map_err(fsutil::ctx("open", &part))?;
        file.sync_all().map_err(fsutil::ctx("fsync", &part))?;
        drop(file);
        let (sha, len) = fsutil::hash_file(&part)?;
        if len != m.size_bytes {
            return Ok(PartVerdict::Defective(Defect::Size {
                expected: m.size_bytes,
                found: len,
            }));
        }
        if sha != m.sha256 {
            return Ok(PartVerdict::Defective(Defect::Sha256 {
                expected: m.sha256.clone(),
                found: sha,
            }));
        }
        if let Err(e) = RecordingReader::open(&part) {
            return Ok(PartVerdict::Defective(Defect::NotMcap(e.to_string())));
        }
        if self.lookup(vehicle, &m.segment_id)?.is_some() {
            // Recorded already (the segment was offered twice): keep the blob, drop the part;
            // finish_record reports a conflict if the record names other bytes.
            fsutil::remove_if_exists(&part)?;
            return self.finish_record(vehicle, m).map(PartVerdict::Stored);
        }
        let blob = self.blob_path(&sha)?;
        let blob_dir = fsutil::parent(&blob).to_path_buf();
        fsutil::ensure_dir(&blob_dir)?;
        if blob.is_file() {
            // The same bytes are stored already (another segment brought them): never twice.
            fsutil::remove_if_exists(&part)?;
        } else {
            fs::rename(&part, &blob).map_err(fsutil::ctx("move the verified part to", &blob))?;
            // After the rename: a crash before it must leave a part that a restart can open
            // for writing.
            set_read_only(&blob)?;
            fsutil::sync_dir(&blob_dir)?;
        }
        fsutil::sync_dir(fsutil::parent(&part))?;
        self.finish_record(vehicle, m).map(PartVerdict::Stored)
    }

    /// Records the segment `m` of `vehicle` whose bytes are stored already (a blob with its
    /// sha256 exists), without fetching anything.
    pub fn record_existing(
        &self,
        vehicle: &str,
        m: &SegmentManifest,
    ) -> Result<IngestRecord, StoreError> {
        self.writable("record a segment")?;
        crate::manifest::validate(m, vehicle, u64::MAX)?;
        let blob = self.blob_path(&m.sha256)?;
        let len = fs::metadata(&blob)
            .map_err(fsutil::ctx("stat", &blob))?
            .len();
        if len != m.size_bytes {
            return Err(StoreError::Damaged {
                path: blob,
                detail: format!(
                    "the blob has {len} bytes but segment `{}` with its sha256 has {}",
                    m.segment_id, m.size_bytes
                ),
            });
        }
        self.finish_record(vehicle, m)
    }

    /// Steps 3-5 of a commit: the manifest beside the blob, the record, the log line.
    fn finish_record(
        &self,
        vehicle: &str,
        m: &SegmentManifest,
    ) -> Result<IngestRecord, StoreError> {
        let record_path = self.record_path(vehicle, &m.segment_id)?;
        if let Some(stored) = self.lookup(vehicle, &m.segment_id)? {
            if stored != m.sha256 {
                return Err(StoreError::Conflict {
                    vehicle: vehicle.into(),
                    segment_id: m.segment_id.clone(),
                    stored,
                    offered: m.sha256.clone(),
                });
            }
            // Already recorded and logged: nothing new.
            return Ok(IngestRecord {
                vehicle: vehicle.into(),
                segment_id: m.segment_id.clone(),
                sha256: m.sha256.clone(),
                bytes: m.size_bytes,
                duplicate: true,
                received_unix_ms: fsutil::now_unix_ms(),
            });
        }
        let duplicate_of_other = self.first_brought_by_other(vehicle, m)?;
        fsutil::ensure_dir(fsutil::parent(&record_path))?;
        fsutil::write_atomically(&record_path, format!("{}\n", m.sha256).as_bytes())?;
        let record = IngestRecord {
            vehicle: vehicle.into(),
            segment_id: m.segment_id.clone(),
            sha256: m.sha256.clone(),
            bytes: m.size_bytes,
            duplicate: duplicate_of_other,
            received_unix_ms: fsutil::now_unix_ms(),
        };
        self.append_log(INGEST_LOG, &record)?;
        Ok(record)
    }

    /// Writes the manifest beside the blob when it has none yet, and tells whether the blob's
    /// manifest belongs to another segment (these bytes were stored for that one).
    fn first_brought_by_other(
        &self,
        vehicle: &str,
        m: &SegmentManifest,
    ) -> Result<bool, StoreError> {
        let path = self.blob_manifest_path(&m.sha256)?;
        match self.read_manifest(&path)? {
            Some(first) => Ok(!(first.vehicle_id == vehicle && first.segment_id == m.segment_id)),
            None => {
                fsutil::write_atomically(&path, &m.encode_to_vec())?;
                Ok(false)
            }
        }
    }

    fn read_manifest(&self, path: &Path) -> Result<Option<SegmentManifest>, StoreError> {
        match fs::read(path) {
            Ok(bytes) => SegmentManifest::decode(bytes.as_slice())
                .map(Some)
                .map_err(|e| StoreError::Damaged {
                    path: path.to_path_buf(),
                    detail: format!("not a SegmentManifest: {e}"),
                }),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(fsutil::ctx("read", path)(e).into()),
        }
    }

    /// Moves the `.part` of segment `m` into `quarantine/` with a `.reason.txt` beside it and a
    /// line in `quarantine.jsonl`. The segment is not fetched again while the file is there.
    pub fn quarantine_part(
        &self,
        vehicle: &str,
        m: &SegmentManifest,
        defect: &Defect,
    ) -> Result<QuarantineEntry, StoreError> {
        self.writable("quarantine a segment")?;
        let part = self.part_path(vehicle, &m.segment_id)?;
        let (found_sha, found_len) = fsutil::hash_file(&part)?;
        let dir = self.quarantine_dir().join(vehicle);
        fsutil::ensure_dir(&dir)?;
        let mut ms = fsutil::now_unix_ms();
        let dest = loop {
            let dest = dir.join(format!("{}.{ms}.{BLOB_EXT}", m.segment_id));
            if !dest.exists() {
                break dest;
            }
            ms += 1;
        };
        fs::rename(&part, &dest).map_err(fsutil::ctx("move the part to", &dest))?;
        fsutil::sync_dir(&dir)?;
        fsutil::sync_dir(fsutil::parent(&part))?;
        let reason = format!(
            "segment {id} from vehicle {vehicle} was quarantined at {ms} ms since the Unix epoch\n\
             reason: {defect}\n\
             manifest: size_bytes {size}, sha256 {sha}, sequence {seq}, drive {drive}\n\
             received: {found_len} bytes, sha256 {found_sha}\n\
             The hub did not acknowledge the segment, so the vehicle keeps it. Delete this \
             quarantined .mcap (and this file) to make the hub fetch it again.\n",
            id = m.segment_id,
            size = m.size_bytes,
            sha = m.sha256,
            seq = m.sequence,
            drive = m.drive_id,
        );
        let reason_path = dir.join(format!("{}.{ms}{REASON_SUFFIX}", m.segment_id));
        fsutil::write_atomically(&reason_path, reason.as_bytes())?;
        let entry = QuarantineEntry {
            vehicle: vehicle.into(),
            segment_id: m.segment_id.clone(),
            expected_sha256: m.sha256.clone(),
            found_sha256: found_sha,
            expected_bytes: m.size_bytes,
            found_bytes: found_len,
            reason: defect.to_string(),
            path: dest,
            quarantined_unix_ms: ms,
        };
        self.append_log(QUARANTINE_LOG, &entry)?;
        Ok(entry)
    }

    /// Appends a line to `refused.jsonl`.
    pub fn record_refused(&self, refused: &RefusedVehicle) -> Result<(), StoreError> {
        self.writable("record a refused vehicle")?;
        self.append_log(REFUSED_LOG, refused)
    }

    fn append_log(&self, name: &str, value: &impl Serialize) -> Result<(), StoreError> {
        let line = serde_json::to_string(value).unwrap_or_default();
        let _guard = self
            .log_lock
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        fsutil::append_line(&self.log(name), &line)?;
        Ok(())
    }

    /// Every segment record: (vehicle, segment id, record path), sorted.
    fn records(&self) -> Result<Vec<(String, String, PathBuf)>, StoreError> {
        let mut out = Vec::new();
        for (vehicle, vdir) in fsutil::list_dir(&self.segments_dir())? {
            if !valid_id(&vehicle) || !vdir.is_dir() {
                continue;
            }
            for (id, path) in fsutil::list_dir(&vdir)? {
                if valid_id(&id) {
                    out.push((vehicle.clone(), id, path));
                }
            }
        }
        Ok(out)
    }

    /// Every blob: (sha256 from the name, path); names that are no blob's are listed as `None`.
    fn blobs(&self) -> Result<Vec<(Option<String>, PathBuf)>, StoreError> {
        let mut out = Vec::new();
        for (prefix, pdir) in fsutil::list_dir(&self.blobs_dir())? {
            if !pdir.is_dir() {
                out.push((None, pdir));
                continue;
            }
            for (name, path) in fsutil::list_dir(&pdir)? {
                if name.ends_with(MANIFEST_SUFFIX) {
                    continue;
                }
                let sha = name
                    .strip_suffix(&format!(".{BLOB_EXT}"))
                    .filter(|s| is_sha256_hex(s) && s.starts_with(&prefix))
                    .map(str::to_string);
                out.push((sha, path));
            }
        }
        Ok(out)
    }

    fn repair(&self) -> Result<OpenReport, StoreError> {
        let mut report = OpenReport::default();
        // Temporary files: only ever half of an atomic write, never data anyone needs.
        let mut dirs = vec![self.root.clone()];
        for top in [self.blobs_dir(), self.segments_dir(), self.quarantine_dir()] {
            for (_, sub) in fsutil::list_dir(&top)? {
                if sub.is_dir() {
                    dirs.push(sub);
                }
            }
        }
        for dir in dirs {
            let mut removed = false;
            for (name, path) in fsutil::list_dir(&dir)? {
                if name.contains(TEMP_MARK) && path.is_file() {
                    tracing::info!(file = %path.display(), "deleting a crashed writer's temporary file");
                    removed |= fsutil::remove_if_exists(&path)?;
                    report.temp_files_removed += 1;
                }
            }
            if removed {
                fsutil::sync_dir(&dir)?;
            }
        }
        for log in [INGEST_LOG, QUARANTINE_LOG, REFUSED_LOG] {
            report.torn_log_bytes += fsutil::truncate_torn_tail(&self.log(log))?;
        }
        // Log lines lost between a record and its append (step 4 to 5).
        let logged = self.logged_segments()?;
        for (vehicle, id, path) in self.records()? {
            if logged.contains(&(vehicle.clone(), id.clone())) {
                continue;
            }
            let Some(sha) = self.lookup(&vehicle, &id)? else {
                continue;
            };
            let blob = self.blob_path(&sha)?;
            let bytes = fs::metadata(&blob).map(|m| m.len()).unwrap_or(0);
            let first = self.read_manifest(&self.blob_manifest_path(&sha)?)?;
            let duplicate = first.is_some_and(|f| !(f.vehicle_id == vehicle && f.segment_id == id));
            let received_unix_ms = fs::metadata(&path)
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or_else(fsutil::now_unix_ms, |d| d.as_millis() as u64);
            self.append_log(
                INGEST_LOG,
                &IngestRecord {
                    vehicle,
                    segment_id: id,
                    sha256: sha,
                    bytes,
                    duplicate,
                    received_unix_ms,
                },
            )?;
            report.ingest_lines_restored += 1;
        }
        for (vehicle, vdir) in fsutil::list_dir(&self.staging_dir())? {
            if !vdir.is_dir() {
                continue;
            }
            for (name, path) in fsutil::list_dir(&vdir)? {
                let Some(id) = name.strip_suffix(PART_SUFFIX) else {
                    continue;
                };
                if !valid_id(&vehicle) || !valid_id(id) {
                    continue;
                }
                if self.lookup(&vehicle, id)?.is_some() {
                    fsutil::remove_if_exists(&path)?;
                    fsutil::sync_dir(&vdir)?;
                    report.stale_parts_removed += 1;
                } else {
                    let len = fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
                    report.parts.push((vehicle.clone(), id.to_string(), len));
                }
            }
        }
        for (sha, _) in self.blobs()? {
            if let Some(sha) = sha
                && !self.blob_manifest_path(&sha)?.is_file()
            {
                report.blobs_without_manifest += 1;
            }
        }
        Ok(report)
    }

    /// (vehicle, segment id) of every line of `ingest.jsonl`.
    fn logged_segments(&self) -> Result<HashSet<(String, String)>, StoreError> {
        let path = self.log(INGEST_LOG);
        let text = match fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(HashSet::new()),
            Err(e) => return Err(fsutil::ctx("read", &path)(e).into()),
        };
        let mut out = HashSet::new();
        for (i, line) in text.lines().enumerate() {
            let r: IngestRecord = serde_json::from_str(line).map_err(|e| StoreError::Damaged {
                path: path.clone(),
                detail: format!("line {} is not an ingest record: {e}", i + 1),
            })?;
            out.insert((r.vehicle, r.segment_id));
        }
        Ok(out)
    }

    /// The records of `ingest.jsonl`, in order.
    pub fn ingest_log(&self) -> Result<Vec<IngestRecord>, StoreError> {
        read_jsonl(&self.log(INGEST_LOG))
    }

    /// The entries of `quarantine.jsonl`, in order.
    pub fn quarantine_log(&self) -> Result<Vec<QuarantineEntry>, StoreError> {
        read_jsonl(&self.log(QUARANTINE_LOG))
    }

    /// The entries of `refused.jsonl`, in order.
    pub fn refused_log(&self) -> Result<Vec<RefusedVehicle>, StoreError> {
        read_jsonl(&self.log(REFUSED_LOG))
    }

    /// The stored segments' `(vehicle, segment id)`, sorted.
    pub fn segment_ids(&self) -> Result<Vec<(String, String)>, StoreError> {
        Ok(self
            .records()?
            .into_iter()
            .map(|(vehicle, id, _)| (vehicle, id))
            .collect())
    }

    /// A stored segment's sha256 and manifest, as the catalogue is rebuilt from them. The
    /// manifest is the one beside the blob; when another segment brought the same bytes first,
    /// its vehicle and segment id are replaced by this segment's. `None` when the segment is not
    /// stored.
    pub fn segment_manifest(
        &self,
        vehicle: &str,
        segment_id: &str,
    ) -> Result<Option<(String, SegmentManifest)>, StoreError> {
        let Some(sha) = self.lookup(vehicle, segment_id)? else {
            return Ok(None);
        };
        let path = self.blob_manifest_path(&sha)?;
        let Some(mut m) = self.read_manifest(&path)? else {
            return Err(StoreError::Damaged {
                path,
                detail: format!(
                    "segment `{segment_id}` of `{vehicle}` names blob {sha}, which has no manifest; run `rr-hub verify`"
                ),
            });
        };
        m.vehicle_id = vehicle.to_string();
        m.segment_id = segment_id.to_string();
        Ok(Some((sha, m)))
    }

    /// Every stored segment, by vehicle and segment id.
    pub fn list(&self) -> Result<Vec<SegmentListing>, StoreError> {
        let mut out = Vec::new();
        for (vehicle, segment_id, _) in self.records()? {
            let mut entry = SegmentListing {
                vehicle: vehicle.clone(),
                segment_id: segment_id.clone(),
                sha256: String::new(),
                bytes: None,
                start_unix_ns: None,
                end_unix_ns: None,
                distance_m: None,
                drive_id: None,
                problem: None,
            };
            let sha = match self.lookup(&vehicle, &segment_id) {
                Ok(Some(sha)) => sha,
                Ok(None) => continue,
                Err(e) => {
                    entry.problem = Some(e.to_string());
                    out.push(entry);
                    continue;
                }
            };
            entry.sha256 = sha.clone();
            match fs::metadata(self.blob_path(&sha)?) {
                Ok(meta) => entry.bytes = Some(meta.len()),
                Err(e) => entry.problem = Some(format!("blob missing: {e}")),
            }
            match self.read_manifest(&self.blob_manifest_path(&sha)?) {
                Ok(Some(m)) => {
                    entry.start_unix_ns =
                        m.start_time.as_ref().and_then(rr_proto::timestamp_to_nanos);
                    entry.end_unix_ns = m.end_time.as_ref().and_then(rr_proto::timestamp_to_nanos);
                    entry.distance_m = Some(m.distance_m);
                    entry.drive_id = Some(m.drive_id);
                }
                Ok(None) => {
                    entry
                        .problem
                        .get_or_insert_with(|| "manifest missing".into());
                }
                Err(e) => {
                    entry.problem.get_or_insert_with(|| e.to_string());
                }
            }
            out.push(entry);
        }
        Ok(out)
    }

    /// Re-hashes every blob against its name and its manifest, opens it as MCAP, and checks
    /// that every record names a stored blob.
    pub fn verify(&self) -> Result<VerifyReport, StoreError> {
        let mut report = VerifyReport::default();
        for (sha, path) in self.blobs()? {
            let Some(sha) = sha else {
                let name = path.file_name().unwrap_or_default().to_string_lossy();
                if name.contains(TEMP_MARK) {
                    report.warnings.push((
                        path,
                        "temporary file (the next rr-hub serve deletes it)".into(),
                    ));
                } else {
                    report.bad.push((
                        path,
                        "not named <sha256>.mcap inside the directory of its first two hex \
                         digits"
                            .into(),
                    ));
                }
                continue;
            };
            report.blobs += 1;
            let (found, len) = match fsutil::hash_file(&path) {
                Ok(x) => x,
                Err(e) => {
                    report.bad.push((path, StoreError::from(e).to_string()));
                    continue;
                }
            };
            report.bytes += len;
            if found != sha {
                report
                    .bad
                    .push((path, format!("its bytes hash to {found}, not to its name")));
                continue;
            }
            match self.read_manifest(&self.blob_manifest_path(&sha)?) {
                Ok(Some(m)) if m.sha256 != sha => report.bad.push((
                    path.clone(),
                    format!("its manifest says sha256 {}", m.sha256),
                )),
                Ok(Some(m)) if m.size_bytes != len => report.bad.push((
                    path.clone(),
                    format!("it has {len} bytes, its manifest says {}", m.size_bytes),
                )),
                Ok(Some(_)) => {}
                Ok(None) => report.warnings.push((
                    path.clone(),
                    "no manifest yet (a crash before it was written); finished when the \
                     vehicle offers the segment again"
                        .into(),
                )),
                Err(e) => report.bad.push((path.clone(), e.to_string())),
            }
            if let Err(e) = RecordingReader::open(&path) {
                report.bad.push((path, format!("not a readable MCAP: {e}")));
            }
        }
        for (vehicle, id, path) in self.records()? {
            report.records += 1;
            match self.lookup(&vehicle, &id) {
                Ok(Some(sha)) => {
                    if !self.has_blob(&sha)? {
                        report
                            .bad
                            .push((path, format!("names blob {sha}, which is not stored")));
                    }
                }
                Ok(None) => {}
                Err(e) => report.bad.push((path, e.to_string())),
            }
        }
        Ok(report)
    }
}

fn read_jsonl<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Vec<T>, StoreError> {
    let text = match fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(fsutil::ctx("read", path)(e).into()),
    };
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| StoreError::Damaged {
                path: path.to_path_buf(),
                detail: format!("line {}: {e}", i + 1),
            })
        })
        .collect()
}

#[cfg(unix)]
fn set_read_only(path: &Path) -> Result<(), StoreError> {
    use std::os::unix::fs::PermissionsExt;
    // A stored blob is immutable; read-only makes an accidental write fail loudly.
    fs::set_permissions(path, fs::Permissions::from_mode(0o444))
        .map_err(|e| fsutil::ctx("make read-only", path)(e).into())
}

#[cfg(not(unix))]
fn set_read_only(_path: &Path) -> Result<(), StoreError> {
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use gridmap::recording::{RecordingWriter, WriterOptions};
    use rr_proto::foxglove::CompressedImage;
    use rr_proto::roadrunner::v1::Odometry;

    const T0: u64 = 1_700_000_000_000_000_000;
    const MS: u64 = 1_000_000;

    /// Incompressible bytes, so a segment's size follows its payload.
    fn noise(n: usize, seed: u64) -> Vec<u8> {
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

    /// A real segment as the spool writes it (images and odometry, 10 messages 100 ms apart,
    /// odometry from 0 to 9 m) and its manifest.
    fn segment(dir: &Path, vehicle: &str, id: &str, seed: u64) -> (Vec<u8>, SegmentManifest) {
        let path = dir.join(format!("{id}.mcap"));
        let options = WriterOptions {
            chunk_size: 16 << 10,
            ..WriterOptions::default()
        };
        let mut w = RecordingWriter::create(&path, options).unwrap();
        for i in 0..10u64 {
            let t = T0 + i * 100 * MS;
            let image = CompressedImage {
                timestamp: Some(rr_proto::timestamp_from_nanos(t)),
                frame_id: "cam".into(),
                data: noise(8_000, seed * 100 + i),
                format: "jpeg".into(),
            };
            w.write("/camera/front/image", t, &image).unwrap();
            let odom = Odometry {
                distance_travelled_m: i as f64,
                ..Odometry::default()
            };
            w.write("/odom", t, &odom).unwrap();
        }
        w.finish().unwrap();
        let bytes = fs::read(&path).unwrap();
        let (sha, len) = fsutil::hash_file(&path).unwrap();
        let m = SegmentManifest {
            vehicle_id: vehicle.into(),
            segment_id: id.into(),
            sequence: seed,
            start_time: Some(rr_proto::timestamp_from_nanos(T0)),
            end_time: Some(rr_proto::timestamp_from_nanos(T0 + 900 * MS)),
            distance_m: 9.0,
            size_bytes: len,
            sha256: sha,
            drive_id: "d1".into(),
            ..SegmentManifest::default()
        };
        (bytes, m)
    }

    fn put_part(store: &Store, vehicle: &str, m: &SegmentManifest, bytes: &[u8]) {
        let mut part = store
            .open_part(vehicle, &m.segment_id, m.size_bytes)
            .unwrap();
        assert!(part.is_empty());
        part.append(bytes).unwrap();
        assert_eq!(part.len(), bytes.len() as u64);
    }

    fn stored(verdict: PartVerdict) -> IngestRecord {
        match verdict {
            PartVerdict::Stored(r) => r,
            PartVerdict::Defective(d) => panic!("expected stored, got {d}"),
        }
    }

    fn defect(verdict: PartVerdict) -> Defect {
        match verdict {
            PartVerdict::Defective(d) => d,
            PartVerdict::Stored(r) => panic!("expected a defect, got {r:?}"),
        }
    }

    fn blob_files(store: &Store) -> usize {
        store.blobs().unwrap().len()
    }

    #[test]
    fn a_good_segment_is_stored_under_its_hash_and_verifies() {
        let src = tempfile::tempdir().unwrap();
        let data = tempfile::tempdir().unwrap();
        let (store, report) = Store::open(data.path()).unwrap();
        assert_eq!(report, OpenReport::default());
        let (bytes, m) = segment(src.path(), "veh-1", "veh-1-d1-00000001", 1);
        assert!(bytes.len() > 80_000, "{}", bytes.len());
        put_part(&store, "veh-1", &m, &bytes);
        let record = stored(store.store_part("veh-1", &m).unwrap());
        assert_eq!(record.sha256, m.sha256);
        assert_eq!(record.bytes, bytes.len() as u64);
        assert!(!record.duplicate);

        let blob = data
            .path()
            .join("blobs/sha256")
            .join(&m.sha256[..2])
            .join(format!("{}.mcap", m.sha256));
        assert_eq!(store.blob_path(&m.sha256).unwrap(), blob);
        assert_eq!(fs::read(&blob).unwrap(), bytes);
        assert!(fs::metadata(&blob).unwrap().permissions().readonly());
        let beside = SegmentManifest::decode(
            fs::read(store.blob_manifest_path(&m.sha256).unwrap())
                .unwrap()
                .as_slice(),
        )
        .unwrap();
        assert_eq!(beside, m);
        assert_eq!(
            fs::read_to_string(data.path().join("segments/veh-1/veh-1-d1-00000001")).unwrap(),
            format!("{}\n", m.sha256)
        );
        assert!(!store.part_path("veh-1", &m.segment_id).unwrap().exists());
        assert_eq!(
            store.lookup("veh-1", &m.segment_id).unwrap(),
            Some(m.sha256.clone())
        );
        assert_eq!(store.ingest_log().unwrap(), vec![record]);

        let v = store.verify().unwrap();
        assert!(v.is_ok(), "{v:?}");
        assert_eq!((v.blobs, v.bytes, v.records), (1, bytes.len() as u64, 1));
        assert!(v.warnings.is_empty(), "{v:?}");
        let list = store.list().unwrap();
        assert_eq!(list.len(), 1);
        let l = &list[0];
        assert_eq!(
            (l.vehicle.as_str(), l.segment_id.as_str()),
            ("veh-1", "veh-1-d1-00000001")
        );
        assert_eq!(l.bytes, Some(bytes.len() as u64));
        assert_eq!(l.start_unix_ns, Some(T0));
        assert_eq!(l.end_unix_ns, Some(T0 + 900 * MS));
        assert_eq!(l.distance_m, Some(9.0));
        assert_eq!(l.problem, None);

        // ls and verify work beside the writer, without its lock.
        drop(store);
        let ro = Store::open_read_only(data.path()).unwrap();
        assert_eq!(ro.list().unwrap(), list);
        assert!(matches!(
            ro.open_part("veh-1", "x", 1),
            Err(StoreError::ReadOnly(_))
        ));
    }

    #[test]
    fn the_same_bytes_are_stored_once() {
        let src = tempfile::tempdir().unwrap();
        let data = tempfile::tempdir().unwrap();
        let (store, _) = Store::open(data.path()).unwrap();
        let (bytes, a) = segment(src.path(), "veh-1", "seg-a", 1);
        put_part(&store, "veh-1", &a, &bytes);
        assert!(!stored(store.store_part("veh-1", &a).unwrap()).duplicate);

        // The same segment offered and fetched again: nothing new, no second log line.
        put_part(&store, "veh-1", &a, &bytes);
        assert!(stored(store.store_part("veh-1", &a).unwrap()).duplicate);
        assert!(!store.part_path("veh-1", "seg-a").unwrap().exists());

        // Another vehicle's segment with the same bytes: a record, no second blob.
        let b = SegmentManifest {
            vehicle_id: "veh-2".into(),
            segment_id: "seg-b".into(),
            ..a.clone()
        };
        put_part(&store, "veh-2", &b, &bytes);
        assert!(stored(store.store_part("veh-2", &b).unwrap()).duplicate);
        // ...and one recorded without fetching at all.
        let c = SegmentManifest {
            segment_id: "seg-c".into(),
            ..b.clone()
        };
        assert!(store.has_blob(&c.sha256).unwrap());
        assert!(store.record_existing("veh-2", &c).unwrap().duplicate);

        assert_eq!(blob_files(&store), 1);
        let log = store.ingest_log().unwrap();
        let ids: Vec<(&str, bool)> = log
            .iter()
            .map(|r| (r.segment_id.as_str(), r.duplicate))
            .collect();
        assert_eq!(ids, [("seg-a", false), ("seg-b", true), ("seg-c", true)]);
        assert_eq!(store.list().unwrap().len(), 3);
        assert!(store.verify().unwrap().is_ok());

        // A segment id offered again with other bytes is a conflict, never overwritten.
        let (other_bytes, other) = segment(src.path(), "veh-1", "seg-a", 2);
        assert!(store.record_existing("veh-1", &other).is_err());
        put_part(&store, "veh-1", &other, &other_bytes);
        let e = store.store_part("veh-1", &other).unwrap_err();
        assert!(matches!(e, StoreError::Conflict { .. }), "{e}");
        assert_eq!(store.lookup("veh-1", "seg-a").unwrap(), Some(a.sha256));
    }

    #[test]
    fn a_hash_mismatch_is_quarantined_with_its_reason() {
        let src = tempfile::tempdir().unwrap();
        let data = tempfile::tempdir().unwrap();
        let (store, _) = Store::open(data.path()).unwrap();
        let (mut bytes, m) = segment(src.path(), "veh-1", "seg-1", 1);
        bytes[5_000] ^= 0xff;
        put_part(&store, "veh-1", &m, &bytes);
        let d = defect(store.store_part("veh-1", &m).unwrap());
        assert!(matches!(d, Defect::Sha256 { .. }), "{d}");
        assert!(d.may_be_transfer_error());
        // A defective part stays in staging until the caller decides.
        assert!(store.part_path("veh-1", "seg-1").unwrap().is_file());
        assert_eq!(store.quarantined("veh-1", "seg-1").unwrap(), None);

        let q = store.quarantine_part("veh-1", &m, &d).unwrap();
        assert_eq!(q.expected_sha256, m.sha256);
        assert_ne!(q.found_sha256, m.sha256);
        assert_eq!(q.found_bytes, bytes.len() as u64);
        let name = q.path.file_name().unwrap().to_string_lossy().into_owned();
        assert_eq!(name, format!("seg-1.{}.mcap", q.quarantined_unix_ms));
        assert_eq!(
            q.path.parent().unwrap(),
            data.path().join("quarantine/veh-1")
        );
        assert_eq!(fs::read(&q.path).unwrap(), bytes);
        let reason = fs::read_to_string(data.path().join(format!(
            "quarantine/veh-1/seg-1.{}.reason.txt",
            q.quarantined_unix_ms
        )))
        .unwrap();
        assert!(
            reason.contains(&m.sha256) && reason.contains(&q.found_sha256),
            "{reason}"
        );
        assert!(reason.contains("Delete this quarantined"), "{reason}");
        assert_eq!(store.quarantine_log().unwrap(), vec![q.clone()]);
        assert_eq!(store.quarantined("veh-1", "seg-1").unwrap(), Some(q.path));
        assert_eq!(store.lookup("veh-1", "seg-1").unwrap(), None);
        assert_eq!(blob_files(&store), 0);
        assert!(!store.part_path("veh-1", "seg-1").unwrap().exists());
    }

    #[test]
    fn truncated_and_non_mcap_files_are_quarantined() {
        let src = tempfile::tempdir().unwrap();
        let data = tempfile::tempdir().unwrap();
        let (store, _) = Store::open(data.path()).unwrap();
        let (bytes, good) = segment(src.path(), "veh-1", "seg-t", 1);

        // The vehicle served fewer bytes than its manifest promised.
        put_part(&store, "veh-1", &good, &bytes[..1000]);
        let d = defect(store.store_part("veh-1", &good).unwrap());
        assert_eq!(
            d,
            Defect::Size {
                expected: bytes.len() as u64,
                found: 1000
            }
        );
        store.discard_part("veh-1", "seg-t").unwrap();

        // The manifest describes a truncated file exactly: the hash matches, the MCAP check
        // does not (its footer and summary are missing).
        let cut = &bytes[..bytes.len() / 2];
        let cut_path = src.path().join("cut.mcap");
        fs::write(&cut_path, cut).unwrap();
        let (sha, len) = fsutil::hash_file(&cut_path).unwrap();
        let truncated = SegmentManifest {
            sha256: sha,
            size_bytes: len,
            ..good.clone()
        };
        put_part(&store, "veh-1", &truncated, cut);
        let d = defect(store.store_part("veh-1", &truncated).unwrap());
        assert!(
            matches!(&d, Defect::NotMcap(why) if why.contains("incomplete")),
            "{d}"
        );
        assert!(!d.may_be_transfer_error());
        let q = store.quarantine_part("veh-1", &truncated, &d).unwrap();
        assert!(q.reason.contains("not a readable MCAP"), "{}", q.reason);

        // Bytes that are no MCAP at all.
        let text = b"this is not a recording at all\n".repeat(10);
        let text_path = src.path().join("t.txt");
        fs::write(&text_path, &text).unwrap();
        let (sha, len) = fsutil::hash_file(&text_path).unwrap();
        let junk = SegmentManifest {
            segment_id: "seg-j".into(),
            sha256: sha,
            size_bytes: len,
            ..good
        };
        put_part(&store, "veh-1", &junk, &text);
        let d = defect(store.store_part("veh-1", &junk).unwrap());
        assert!(
            matches!(&d, Defect::NotMcap(why) if why.contains("not an MCAP")),
            "{d}"
        );
        store.quarantine_part("veh-1", &junk, &d).unwrap();

        assert_eq!(store.quarantine_log().unwrap().len(), 2);
        assert!(store.quarantined("veh-1", "seg-t").unwrap().is_some());
        assert!(store.quarantined("veh-1", "seg-j").unwrap().is_some());
        assert_eq!(blob_files(&store), 0);
        assert!(store.list().unwrap().is_empty());
    }

    #[test]
    fn a_leftover_part_is_resumed_after_a_restart() {
        let src = tempfile::tempdir().unwrap();
        let data = tempfile::tempdir().unwrap();
        let (bytes, m) = segment(src.path(), "veh-1", "seg-r", 1);
        let half = bytes.len() / 2;
        {
            let (store, _) = Store::open(data.path()).unwrap();
            let mut part = store.open_part("veh-1", "seg-r", m.size_bytes).unwrap();
            part.append(&bytes[..half]).unwrap();
            // A kill -9 here: nothing but the part is left.
        }
        let (store, report) = Store::open(data.path()).unwrap();
        assert_eq!(
            report.parts,
            vec![("veh-1".to_string(), "seg-r".to_string(), half as u64)]
        );
        let mut part = store.open_part("veh-1", "seg-r", m.size_bytes).unwrap();
        assert_eq!(part.len(), half as u64);
        part.append(&bytes[half..]).unwrap();
        drop(part);
        let record = stored(store.store_part("veh-1", &m).unwrap());
        assert_eq!(record.bytes, bytes.len() as u64);
        assert_eq!(
            fs::read(store.blob_path(&m.sha256).unwrap()).unwrap(),
            bytes
        );

        // A part longer than its segment cannot be a prefix: it starts over.
        let other = SegmentManifest {
            segment_id: "seg-long".into(),
            size_bytes: 10,
            ..m
        };
        put_part(&store, "veh-1", &other, &bytes[..100]);
        assert_eq!(store.open_part("veh-1", "seg-long", 10).unwrap().len(), 0);
    }

    #[test]
    fn open_cleans_up_after_a_crash() {
        let src = tempfile::tempdir().unwrap();
        let data = tempfile::tempdir().unwrap();
        let (bytes, m) = segment(src.path(), "veh-1", "seg-1", 1);
        let (bytes2, m2) = segment(src.path(), "veh-1", "seg-2", 2);
        {
            let (store, _) = Store::open(data.path()).unwrap();
            put_part(&store, "veh-1", &m, &bytes);
            stored(store.store_part("veh-1", &m).unwrap());
        }
        let shard = data.path().join("blobs/sha256").join(&m.sha256[..2]);
        // What a crash inside write_atomically leaves, in each kind of directory.
        let temps = [
            shard.join(format!("{}.manifest.pb.tmp-999-0", m.sha256)),
            data.path().join("segments/veh-1/seg-9.tmp-999-1"),
            data.path().join("store.json.tmp-999-2"),
        ];
        for t in &temps {
            fs::write(t, b"half").unwrap();
        }
        // A crash after the record, before its log line, and one in the middle of the next.
        let torn = b"{\"vehicle\":\"veh-1\",\"seg";
        fs::write(data.path().join(INGEST_LOG), torn).unwrap();
        // A crash after the blob's rename (step 2): the blob has no manifest and no record.
        fs::create_dir_all(store_shard(data.path(), &m2.sha256)).unwrap();
        fs::write(
            store_shard(data.path(), &m2.sha256).join(format!("{}.mcap", m2.sha256)),
            &bytes2,
        )
        .unwrap();
        // A part of a segment that is stored already.
        fs::create_dir_all(data.path().join("staging/veh-1")).unwrap();
        fs::write(data.path().join("staging/veh-1/seg-1.part"), &bytes[..10]).unwrap();

        let (store, report) = Store::open(data.path()).unwrap();
        assert_eq!(report.temp_files_removed, 3);
        for t in &temps {
            assert!(!t.exists(), "{}", t.display());
        }
        assert_eq!(report.torn_log_bytes, torn.len() as u64);
        assert_eq!(report.ingest_lines_restored, 1);
        assert_eq!(report.stale_parts_removed, 1);
        assert_eq!(report.blobs_without_manifest, 1);
        let log = store.ingest_log().unwrap();
        assert_eq!(log.len(), 1);
        assert_eq!(
            (log[0].segment_id.as_str(), log[0].duplicate),
            ("seg-1", false)
        );
        assert_eq!(log[0].bytes, bytes.len() as u64);

        let v = store.verify().unwrap();
        assert!(v.is_ok(), "{v:?}");
        assert_eq!(v.warnings.len(), 1, "{v:?}");
        // The vehicle offers seg-2 again (it was never acknowledged): recorded, not fetched.
        let r = store.record_existing("veh-1", &m2).unwrap();
        assert!(!r.duplicate);
        let v = store.verify().unwrap();
        assert!(v.is_ok() && v.warnings.is_empty(), "{v:?}");
        assert_eq!(store.list().unwrap().len(), 2);
    }

    fn store_shard(root: &Path, sha: &str) -> PathBuf {
        root.join("blobs/sha256").join(&sha[..2])
    }

    #[test]
    fn verify_names_a_damaged_blob_and_a_missing_one() {
        let src = tempfile::tempdir().unwrap();
        let data = tempfile::tempdir().unwrap();
        let (store, _) = Store::open(data.path()).unwrap();
        let (bytes, m) = segment(src.path(), "veh-1", "seg-1", 1);
        put_part(&store, "veh-1", &m, &bytes);
        stored(store.store_part("veh-1", &m).unwrap());
        let blob = store.blob_path(&m.sha256).unwrap();
        let mut damaged = bytes.clone();
        damaged[100] ^= 1;
        fs::set_permissions(&blob, fs::Permissions::from_mode(0o644)).unwrap();
        fs::write(&blob, &damaged).unwrap();
        let v = store.verify().unwrap();
        assert_eq!(v.bad.len(), 1, "{v:?}");
        assert_eq!(v.bad[0].0, blob);
        assert!(v.bad[0].1.contains("hash to"), "{v:?}");

        fs::remove_file(&blob).unwrap();
        let v = store.verify().unwrap();
        assert_eq!(v.bad.len(), 1, "{v:?}");
        assert!(v.bad[0].1.contains("not stored"), "{v:?}");
        assert!(store.list().unwrap()[0].problem.is_some());
    }

    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn one_writer_per_directory_and_no_foreign_directories() {
        let data = tempfile::tempdir().unwrap();
        let (store, _) = Store::open(data.path()).unwrap();
        let e = Store::open(data.path()).unwrap_err();
        assert!(matches!(e, StoreError::Locked(_)), "{e}");
        drop(store);
        Store::open(data.path()).unwrap();

        let foreign = tempfile::tempdir().unwrap();
        fs::write(foreign.path().join("notes.txt"), b"x").unwrap();
        let e = Store::open(foreign.path()).unwrap_err().to_string();
        assert!(e.contains("notes.txt") && e.contains("store.json"), "{e}");
        assert_eq!(
            fsutil::list_dir(foreign.path()).unwrap().len(),
            1,
            "left as it was"
        );
        let e = Store::open_read_only(foreign.path())
            .unwrap_err()
            .to_string();
        assert!(e.contains("--data"), "{e}");

        fs::write(
            data.path().join(LAYOUT_FILE),
            br#"{"format":"rr-hub-store","version":9}"#,
        )
        .unwrap();
        let e = Store::open(data.path()).unwrap_err().to_string();
        assert!(e.contains("version 9"), "{e}");
    }

    #[test]
    fn ids_and_hashes_never_escape_the_store() {
        let data = tempfile::tempdir().unwrap();
        let (store, _) = Store::open(data.path()).unwrap();
        assert!(matches!(
            store.part_path("../x", "s"),
            Err(StoreError::InvalidId(_))
        ));
        assert!(matches!(
            store.record_path("v", "a/b"),
            Err(StoreError::InvalidId(_))
        ));
        assert!(matches!(
            store.blob_path("../../etc/passwd"),
            Err(StoreError::InvalidSha256(_))
        ));
    }
}
