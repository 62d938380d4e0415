//! The hub's catalogue: an index in `sled` of what the fleet has delivered: vehicles, drives
//! (recordings), segments with their time ranges, distance driven and ecoregion tags, the
//! hindsight labels made per segment and the dataset snapshots cut from them.
//!
//! The catalogue is an index, not the truth: the content-addressed store (`segments/`, the blobs
//! and the manifests beside them) and the dataset store (`datasets/`) are. [`Catalogue::reindex`]
//! rebuilds every record from them (`rr-hub reindex`). The ingest records a segment here and
//! flushes before it acknowledges the segment to the vehicle, so an acknowledged segment is
//! always in the catalogue, even after a crash.
//!
//! Trees, all values JSON:
//!
//! | tree | key | value |
//! |---|---|---|
//! | `segments` | `<vehicle>/<segment_id>` | [`SegmentRecord`] |
//! | `vehicles` | `<vehicle>` | [`VehicleRecord`] (totals over its segments) |
//! | `drives` | `<vehicle>/<drive_id>` | [`DriveRecord`] (totals over the drive's segments) |
//! | `labels` | `<vehicle>/<segment_id>` | [`LabelRecord`] (the segment's labelled samples) |
//! | `snapshots` | `<cut_unix_ms, 20 digits>/<id>` | [`SnapshotRecord`] |
//!
//! Other services of the hub (the job queue) keep their own trees in the same database
//! ([`Catalogue::db`]).

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::path::{Path, PathBuf};

use hindsight::dataset::snapshot::{self as dsnap, RecordingEntry, Split};
use rr_proto::roadrunner::v1::SegmentManifest;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use sled::Transactional;
use sled::transaction::{ConflictableTransactionError, TransactionError};

use crate::store::{Store, StoreError};

/// Directory name of the catalogue database inside the hub's data directory.
pub const CATALOGUE_DIR: &str = "catalogue.sled";

/// Errors of the catalogue.
#[derive(Debug, thiserror::Error)]
pub enum CatalogueError {
    /// sled failed (I/O, corruption).
    #[error(
        "catalogue database `{}`: {source}; if it is damaged, stop the hub and run `rr-hub reindex`",
        .path.display()
    )]
    Db {
        /// The database directory.
        path: PathBuf,
        /// sled's error.
        source: sled::Error,
    },
    /// A stored value does not decode.
    #[error(
        "catalogue record `{key}` in tree `{tree}` does not decode ({detail}); run `rr-hub reindex`"
    )]
    Corrupt {
        /// The tree.
        tree: &'static str,
        /// The key.
        key: String,
        /// The decoder's message.
        detail: String,
    },
    /// The store, read by a reindex, failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The dataset store, read by a reindex, failed.
    #[error("dataset store `{}`: {detail}", .path.display())]
    Datasets {
        /// The dataset store.
        path: PathBuf,
        /// What failed.
        detail: String,
    },
}

/// One stored segment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentRecord {
    /// The vehicle.
    pub vehicle: String,
    /// The segment.
    pub segment_id: String,
    /// The drive it belongs to.
    pub drive_id: String,
    /// Per-vehicle segment number.
    pub sequence: u64,
    /// sha256 of its bytes (the blob's name).
    pub sha256: String,
    /// Size, bytes.
    pub bytes: u64,
    /// Log time of its first message, ns since the Unix epoch.
    pub start_unix_ns: u64,
    /// Log time of its last message, ns since the Unix epoch.
    pub end_unix_ns: u64,
    /// Distance driven inside it, metres.
    pub distance_m: f64,
    /// The manifest's tags.
    pub tags: Vec<String>,
    /// The `ecoregion=` tag, if any.
    pub ecoregion: Option<String>,
    /// The `world=` tag (a simulated drive's `<ecoregion>:<seed>`), if any.
    pub world: Option<String>,
    /// Messages the vehicle knowingly dropped inside the segment (its gap records).
    pub dropped_messages: u64,
    /// When the hub stored it, ms since the Unix epoch.
    pub received_unix_ms: u64,
    /// The vehicle offered it as holding a marked clip (a shadow-mode disagreement), so it was
    /// fetched before the vehicle's other segments. Absent in records written before marks.
    #[serde(default)]
    pub marked: bool,
}

impl SegmentRecord {
    /// The record of a segment from its manifest.
    pub fn from_manifest(m: &SegmentManifest, received_unix_ms: u64) -> Self {
        let tag = |name: &str| {
            m.tags
                .iter()
                .find_map(|t| t.strip_prefix(name)?.strip_prefix('='))
                .map(str::to_string)
        };
        let ns = |t: &Option<rr_proto::Timestamp>| {
            t.as_ref()
                .and_then(rr_proto::timestamp_to_nanos)
                .unwrap_or(0)
        };
        Self {
            vehicle: m.vehicle_id.clone(),
            segment_id: m.segment_id.clone(),
            drive_id: m.drive_id.clone(),
            sequence: m.sequence,
            sha256: m.sha256.clone(),
            bytes: m.size_bytes,
            start_unix_ns: ns(&m.start_time),
            end_unix_ns: ns(&m.end_time),
            distance_m: if m.distance_m.is_finite() {
                m.distance_m.max(0.0)
            } else {
                0.0
            },
            tags: m.tags.clone(),
            ecoregion: tag("ecoregion"),
            world: tag("world"),
            dropped_messages: m.gaps.iter().map(|g| g.dropped_messages).sum(),
            received_unix_ms,
            marked: false,
        }
    }
}

/// Totals of one vehicle.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VehicleRecord {
    /// The vehicle.
    pub vehicle: String,
    /// Segments stored.
    pub segments: u64,
    /// Their bytes.
    pub bytes: u64,
    /// Distance driven in them, metres.
    pub distance_m: f64,
    /// Its drives.
    pub drives: u64,
    /// Ecoregions it drove in.
    pub ecoregions: BTreeSet<String>,
    /// First segment stored, ms since the Unix epoch.
    pub first_received_unix_ms: u64,
    /// Last segment stored, ms since the Unix epoch.
    pub last_received_unix_ms: u64,
}

/// Totals of one drive (recording session) of a vehicle.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DriveRecord {
    /// The vehicle.
    pub vehicle: String,
    /// The drive.
    pub drive_id: String,
    /// Segments stored.
    pub segments: u64,
    /// Their bytes.
    pub bytes: u64,
    /// Distance driven, metres.
    pub distance_m: f64,
    /// Earliest log time, ns since the Unix epoch.
    pub start_unix_ns: u64,
    /// Latest log time, ns since the Unix epoch.
    pub end_unix_ns: u64,
    /// Ecoregions of its segments.
    pub ecoregions: BTreeSet<String>,
    /// Its simulated world, if tagged.
    pub world: Option<String>,
    /// Last segment stored, ms since the Unix epoch.
    pub last_received_unix_ms: u64,
}

/// The hindsight labels of one segment: its samples in the dataset store.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelRecord {
    /// The vehicle.
    pub vehicle: String,
    /// The segment whose camera frames became the samples.
    pub segment_id: String,
    /// Its drive.
    pub drive_id: String,
    /// Segments whose maps were the context (past and future) of the labels, in order.
    pub context: Vec<String>,
    /// Whether the drive's end cut the future window (labelled after the drive went idle).
    pub truncated_future: bool,
    /// Distance driven in the segment, metres.
    pub distance_m: f64,
    /// The recording entry (shards and samples) for snapshot assembly.
    pub entry: RecordingEntry,
    /// Why the segment gave no samples, when labelling it failed (it is not tried again).
    pub problem: Option<String>,
    /// When, ms since the Unix epoch.
    pub labelled_unix_ms: u64,
}

/// One dataset snapshot the hub cut.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SnapshotRecord {
    /// The snapshot id (content hash).
    pub id: String,
    /// The snapshot it grew from.
    pub parent: Option<String>,
    /// When, ms since the Unix epoch.
    pub cut_unix_ms: u64,
    /// Labelled segments in it.
    pub segments: usize,
    /// Distance of those segments, metres.
    pub distance_m: f64,
    /// Distance added since the parent, metres.
    pub new_distance_m: f64,
    /// Samples per split.
    pub samples: BTreeMap<String, usize>,
}

/// Fleet totals.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Totals {
    /// Vehicles that delivered segments.
    pub vehicles: usize,
    /// Drives.
    pub drives: usize,
    /// Segments.
    pub segments: usize,
    /// Bytes.
    pub bytes: u64,
    /// Distance, metres.
    pub distance_m: f64,
    /// Segments labelled.
    pub labelled_segments: usize,
    /// Labelled samples.
    pub labelled_samples: usize,
    /// Snapshots cut.
    pub snapshots: usize,
}

/// What a reindex rebuilt.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ReindexReport {
    /// Segment records rebuilt.
    pub segments: usize,
    /// Vehicles.
    pub vehicles: usize,
    /// Drives.
    pub drives: usize,
    /// Snapshot records rebuilt from the dataset store.
    pub snapshots: usize,
    /// Label records rebuilt from the snapshots' recordings.
    pub labels: usize,
    /// Segments that could not be indexed, with the reason (`rr-hub verify` tells more).
    pub problems: Vec<String>,
}

/// The catalogue database.
#[derive(Debug, Clone)]
pub struct Catalogue {
    path: PathBuf,
    db: sled::Db,
    segments: sled::Tree,
    vehicles: sled::Tree,
    drives: sled::Tree,
    labels: sled::Tree,
    snapshots: sled::Tree,
}

fn key(a: &str, b: &str) -> String {
    format!("{a}/{b}")
}

/// The snapshots as a Markdown table (header, one row each), as `rr-hub catalogue` and
/// `rr-fleet datasets list` print them.
pub fn snapshot_table(snapshots: &[SnapshotRecord]) -> String {
    let mut out = String::from(
        "| snapshot | parent | segments | km (new) | train | val | test |\n|---|---|---:|---:|---:|---:|---:|\n",
    );
    for s in snapshots {
        let n = |k: &str| s.samples.get(k).copied().unwrap_or(0);
        out.push_str(&format!(
            "| {} | {} | {} | {:.2} ({:+.2}) | {} | {} | {} |\n",
            &s.id[..12.min(s.id.len())],
            s.parent.as_deref().map_or("-", |p| &p[..12.min(p.len())]),
            s.segments,
            s.distance_m / 1000.0,
            s.new_distance_m / 1000.0,
            n("train"),
            n("val"),
            n("test")
        ));
    }
    out
}

impl Catalogue {
    /// Opens (or creates) the catalogue at `path` (a directory, by convention
    /// `<data>/catalogue.sled`). sled holds a lock: one process at a time.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, CatalogueError> {
        let path = path.as_ref().to_path_buf();
        let (db, _) = model_registry::sled_open::open_after_crash(&path).map_err(|source| {
            CatalogueError::Db {
                path: path.clone(),
                source,
            }
        })?;
        let tree = |name: &str| {
            db.open_tree(name).map_err(|source| CatalogueError::Db {
                path: path.clone(),
                source,
            })
        };
        Ok(Self {
            segments: tree("segments")?,
            vehicles: tree("vehicles")?,
            drives: tree("drives")?,
            labels: tree("labels")?,
            snapshots: tree("snapshots")?,
            db,
            path,
        })
    }

    /// The database, for the hub's other services' trees.
    pub fn db(&self) -> &sled::Db {
        &self.db
    }

    fn db_err(&self) -> impl Fn(sled::Error) -> CatalogueError + '_ {
        move |source| CatalogueError::Db {
            path: self.path.clone(),
            source,
        }
    }

    /// Writes everything to disk; returns when it is durable.
    pub fn flush(&self) -> Result<(), CatalogueError> {
        self.db.flush().map(|_| ()).map_err(self.db_err())
    }

    /// Records a stored segment and updates its vehicle's and drive's totals in one
    /// transaction, then flushes. Returns false (changing nothing) when the segment is recorded
    /// already, so a duplicate upload is never counted twice.
    pub fn record_segment(&self, record: &SegmentRecord) -> Result<bool, CatalogueError> {
        let k = key(&record.vehicle, &record.segment_id);
        let dk = key(&record.vehicle, &record.drive_id);
        let value = to_json(record);
        let result = (&self.segments, &self.vehicles, &self.drives).transaction(|(s, v, d)| {
            if let Some(old) = s.get(k.as_bytes())? {
                // Offered again (its acknowledgement was lost) after the vehicle marked a clip
                // in it: keep the mark, count nothing twice.
                if record.marked
                    && let Ok(mut old) = decode::<SegmentRecord>("segments", &k, &old)
                    && !old.marked
                {
                    old.marked = true;
                    s.insert(k.as_bytes(), to_json(&old))?;
                }
                return Ok(false);
            }
            s.insert(k.as_bytes(), value.as_slice())?;
            let mut drive: DriveRecord = match d.get(dk.as_bytes())? {
                Some(b) => {
                    decode("drives", &dk, &b).map_err(ConflictableTransactionError::Abort)?
                }
                None => DriveRecord {
                    vehicle: record.vehicle.clone(),
                    drive_id: record.drive_id.clone(),
                    start_unix_ns: record.start_unix_ns,
                    ..DriveRecord::default()
                },
            };
            let new_drive = drive.segments == 0;
            drive.segments += 1;
            drive.bytes += record.bytes;
            drive.distance_m += record.distance_m;
            drive.start_unix_ns = drive.start_unix_ns.min(record.start_unix_ns);
            drive.end_unix_ns = drive.end_unix_ns.max(record.end_unix_ns);
            drive.ecoregions.extend(record.ecoregion.clone());
            if drive.world.is_none() {
                drive.world = record.world.clone();
            }
            drive.last_received_unix_ms = drive.last_received_unix_ms.max(record.received_unix_ms);
            d.insert(dk.as_bytes(), to_json(&drive))?;
            let mut vehicle: VehicleRecord = match v.get(record.vehicle.as_bytes())? {
                Some(b) => decode("vehicles", &record.vehicle, &b)
                    .map_err(ConflictableTransactionError::Abort)?,
                None => VehicleRecord {
                    vehicle: record.vehicle.clone(),
                    first_received_unix_ms: record.received_unix_ms,
                    ..VehicleRecord::default()
                },
            };
            vehicle.segments += 1;
            vehicle.bytes += record.bytes;
            vehicle.distance_m += record.distance_m;
            vehicle.drives += u64::from(new_drive);
            vehicle.ecoregions.extend(record.ecoregion.clone());
            vehicle.first_received_unix_ms =
                vehicle.first_received_unix_ms.min(record.received_unix_ms);
            vehicle.last_received_unix_ms =
                vehicle.last_received_unix_ms.max(record.received_unix_ms);
            v.insert(record.vehicle.as_bytes(), to_json(&vehicle))?;
            Ok(true)
        });
        let added = self.tx_result(result)?;
        self.flush()?;
        Ok(added)
    }

    fn tx_result<T>(
        &self,
        r: Result<T, TransactionError<CatalogueError>>,
    ) -> Result<T, CatalogueError> {
        match r {
            Ok(v) => Ok(v),
            Err(TransactionError::Abort(e)) => Err(e),
            Err(TransactionError::Storage(e)) => Err(self.db_err()(e)),
        }
    }

    /// A segment's record.
    pub fn segment(
        &self,
        vehicle: &str,
        segment_id: &str,
    ) -> Result<Option<SegmentRecord>, CatalogueError> {
        let k = key(vehicle, segment_id);
        match self.segments.get(k.as_bytes()).map_err(self.db_err())? {
            Some(b) => decode("segments", &k, &b).map(Some),
            None => Ok(None),
        }
    }

    /// Every segment, by vehicle and segment id.
    pub fn segments(&self) -> Result<Vec<SegmentRecord>, CatalogueError> {
        self.all(&self.segments, "segments")
    }

    /// A drive's segments in sequence order.
    pub fn drive_segments(
        &self,
        vehicle: &str,
        drive_id: &str,
    ) -> Result<Vec<SegmentRecord>, CatalogueError> {
        let mut out: Vec<SegmentRecord> = self
            .segments()?
            .into_iter()
            .filter(|s| s.vehicle == vehicle && s.drive_id == drive_id)
            .collect();
        out.sort_by_key(|s| (s.sequence, s.start_unix_ns));
        Ok(out)
    }

    /// Every vehicle's totals.
    pub fn vehicles(&self) -> Result<Vec<VehicleRecord>, CatalogueError> {
        self.all(&self.vehicles, "vehicles")
    }

    /// Every drive's totals.
    pub fn drives(&self) -> Result<Vec<DriveRecord>, CatalogueError> {
        self.all(&self.drives, "drives")
    }

    /// Records a segment's labels (replacing an earlier record of it) and flushes.
    pub fn record_label(&self, label: &LabelRecord) -> Result<(), CatalogueError> {
        let k = key(&label.vehicle, &label.segment_id);
        self.labels
            .insert(k.as_bytes(), to_json(label))
            .map_err(self.db_err())?;
        self.flush()
    }

    /// A segment's labels.
    pub fn label(
        &self,
        vehicle: &str,
        segment_id: &str,
    ) -> Result<Option<LabelRecord>, CatalogueError> {
        let k = key(vehicle, segment_id);
        match self.labels.get(k.as_bytes()).map_err(self.db_err())? {
            Some(b) => decode("labels", &k, &b).map(Some),
            None => Ok(None),
        }
    }

    /// Every segment's labels, by vehicle and segment id.
    pub fn labels(&self) -> Result<Vec<LabelRecord>, CatalogueError> {
        self.all(&self.labels, "labels")
    }

    /// Records a cut snapshot and flushes.
    pub fn record_snapshot(&self, snap: &SnapshotRecord) -> Result<(), CatalogueError> {
        let k = format!("{:020}/{}", snap.cut_unix_ms, snap.id);
        self.snapshots
            .insert(k.as_bytes(), to_json(snap))
            .map_err(self.db_err())?;
        self.flush()
    }

    /// Every snapshot, oldest first.
    pub fn snapshots(&self) -> Result<Vec<SnapshotRecord>, CatalogueError> {
        self.all(&self.snapshots, "snapshots")
    }

    /// The newest snapshot.
    pub fn latest_snapshot(&self) -> Result<Option<SnapshotRecord>, CatalogueError> {
        match self.snapshots.last().map_err(self.db_err())? {
            Some((k, v)) => decode("snapshots", &String::from_utf8_lossy(&k), &v).map(Some),
            None => Ok(None),
        }
    }

    /// Fleet totals.
    pub fn totals(&self) -> Result<Totals, CatalogueError> {
        let vehicles = self.vehicles()?;
        let labels = self.labels()?;
        Ok(Totals {
            vehicles: vehicles.len(),
            drives: self.drives.len(),
            segments: vehicles.iter().map(|v| v.segments as usize).sum(),
            bytes: vehicles.iter().map(|v| v.bytes).sum(),
            distance_m: vehicles.iter().map(|v| v.distance_m).sum(),
            labelled_segments: labels.len(),
            labelled_samples: labels.iter().map(|l| l.entry.samples.len()).sum(),
            snapshots: self.snapshots.len(),
        })
    }

    fn all<T: DeserializeOwned>(
        &self,
        tree: &sled::Tree,
        name: &'static str,
    ) -> Result<Vec<T>, CatalogueError> {
        let mut out = Vec::new();
        for item in tree.iter() {
            let (k, v) = item.map_err(self.db_err())?;
            out.push(decode(name, &String::from_utf8_lossy(&k), &v)?);
        }
        Ok(out)
    }

    /// Rebuilds every record from the segment store and the dataset store (`datasets`, when
    /// given): segments, vehicles and drives from the stored segments' records and manifests;
    /// snapshots from the dataset store's manifests; labels from the recordings of those
    /// snapshots that name a stored segment (`<vehicle>/<segment_id>`). Labels of segments in no
    /// snapshot are made again by the labeller (from the dataset store's cache, without
    /// relabelling). Other trees in the database are left alone.
    pub fn reindex(
        &self,
        store: &Store,
        datasets: Option<&Path>,
    ) -> Result<ReindexReport, CatalogueError> {
        // Marks come from the vehicles' indexes, not from the stores: keep the ones recorded.
        let marked: HashSet<Vec<u8>> = self
            .segments
            .iter()
            .filter_map(Result::ok)
            .filter(|(_, v)| serde_json::from_slice::<SegmentRecord>(v).is_ok_and(|r| r.marked))
            .map(|(k, _)| k.to_vec())
            .collect();
        for t in [
            &self.segments,
            &self.vehicles,
            &self.drives,
            &self.labels,
            &self.snapshots,
        ] {
            t.clear().map_err(self.db_err())?;
        }
        let received: HashMap<(String, String), u64> = store
            .ingest_log()?
            .into_iter()
            .map(|r| ((r.vehicle, r.segment_id), r.received_unix_ms))
            .collect();
        let mut report = ReindexReport::default();
        for (vehicle, id) in store.segment_ids()? {
            match store.segment_manifest(&vehicle, &id) {
                Ok(Some((sha, m))) => {
                    let at = received
                        .get(&(vehicle.clone(), id.clone()))
                        .copied()
                        .unwrap_or(0);
                    let mut record = SegmentRecord::from_manifest(&m, at);
                    record.sha256 = sha;
                    record.marked = marked.contains(key(&vehicle, &id).as_bytes());
                    if self.record_segment(&record)? {
                        report.segments += 1;
                    }
                }
                Ok(None) => {}
                Err(e) => report.problems.push(format!("{vehicle}/{id}: {e}")),
            }
        }
        report.vehicles = self.vehicles.len();
        report.drives = self.drives.len();
        if let Some(root) = datasets.filter(|r| r.is_dir()) {
            self.reindex_snapshots(root, &mut report)?;
        }
        self.flush()?;
        Ok(report)
    }

    fn reindex_snapshots(
        &self,
        root: &Path,
        report: &mut ReindexReport,
    ) -> Result<(), CatalogueError> {
        let ds = |detail: String| CatalogueError::Datasets {
            path: root.to_path_buf(),
            detail,
        };
        let mut snaps = Vec::new();
        for id in dsnap::list(root).map_err(|e| ds(e.to_string()))? {
            let snap = dsnap::Snapshot::open(root, &id).map_err(|e| ds(e.to_string()))?;
            let file = root.join("snapshots").join(format!("{id}.json"));
            let cut = std::fs::metadata(&file)
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_millis() as u64);
            snaps.push((cut, snap));
        }
        snaps.sort_by_key(|(cut, _)| *cut);
        let mut previous_distance = BTreeMap::<String, f64>::new();
        for (cut, snap) in &snaps {
            let m = snap.manifest();
            let mut distance = 0.0;
            let mut segments = 0;
            for rec in &m.recordings {
                let Some((vehicle, segment_id)) = rec.name.split_once('/') else {
                    continue;
                };
                let Some(seg) = self.segment(vehicle, segment_id)? else {
                    continue;
                };
                distance += seg.distance_m;
                segments += 1;
                if self.label(vehicle, segment_id)?.is_none() {
                    self.labels
                        .insert(
                            key(vehicle, segment_id).as_bytes(),
                            to_json(&LabelRecord {
                                vehicle: vehicle.to_string(),
                                segment_id: segment_id.to_string(),
                                drive_id: seg.drive_id.clone(),
                                context: Vec::new(),
                                truncated_future: false,
                                distance_m: seg.distance_m,
                                entry: rec.clone(),
                                problem: None,
                                labelled_unix_ms: *cut,
                            }),
                        )
                        .map_err(self.db_err())?;
                    report.labels += 1;
                }
            }
            let parent_distance = m
                .parent
                .as_ref()
                .and_then(|p| previous_distance.get(p))
                .copied()
                .unwrap_or(0.0);
            previous_distance.insert(snap.id().to_string(), distance);
            self.record_snapshot(&SnapshotRecord {
                id: snap.id().to_string(),
                parent: m.parent.clone(),
                cut_unix_ms: *cut,
                segments,
                distance_m: distance,
                new_distance_m: distance - parent_distance,
                samples: Split::ALL
                    .iter()
                    .map(|s| (s.name().to_string(), m.count(*s)))
                    .collect(),
            })?;
            report.snapshots += 1;
        }
        Ok(())
    }
}

fn to_json<T: Serialize>(v: &T) -> Vec<u8> {
    // These records are plain data (strings, numbers, maps with string keys): serialising them
    // cannot fail.
    serde_json::to_vec(v).unwrap_or_default()
}

fn decode<T: DeserializeOwned>(
    tree: &'static str,
    key: &str,
    bytes: &[u8],
) -> Result<T, CatalogueError> {
    serde_json::from_slice(bytes).map_err(|e| CatalogueError::Corrupt {
        tree,
        key: key.to_string(),
        detail: e.to_string(),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn manifest(vehicle: &str, seq: u64, drive: &str, distance: f64) -> SegmentManifest {
        SegmentManifest {
            vehicle_id: vehicle.into(),
            segment_id: format!("{drive}-{seq:06}"),
            sequence: seq,
            start_time: Some(rr_proto::timestamp_from_nanos(seq * 60_000_000_000)),
            end_time: Some(rr_proto::timestamp_from_nanos(
                (seq + 1) * 60_000_000_000 - 1,
            )),
            distance_m: distance,
            size_bytes: 1000 + seq,
            sha256: format!("{seq:064x}"),
            tags: vec!["ecoregion=oak_savanna".into(), "world=oak-savanna:7".into()],
            drive_id: drive.into(),
            ..SegmentManifest::default()
        }
    }

    #[test]
    fn segments_roll_up_into_vehicles_and_drives_once() {
        let dir = tempfile::tempdir().unwrap();
        let cat = Catalogue::open(dir.path().join(CATALOGUE_DIR)).unwrap();
        let a = SegmentRecord::from_manifest(&manifest("car-1", 0, "d1", 100.0), 10);
        let b = SegmentRecord::from_manifest(&manifest("car-1", 1, "d1", 50.5), 20);
        let c = SegmentRecord::from_manifest(&manifest("car-1", 2, "d2", 7.0), 30);
        let d = SegmentRecord::from_manifest(&manifest("car-2", 0, "d9", 1.0), 40);
        assert_eq!(a.ecoregion.as_deref(), Some("oak_savanna"));
        assert_eq!(a.world.as_deref(), Some("oak-savanna:7"));
        for r in [&a, &b, &c, &d] {
            assert!(cat.record_segment(r).unwrap());
        }
        // A duplicate is not counted again.
        assert!(!cat.record_segment(&b).unwrap());
        let v = cat.vehicles().unwrap();
        assert_eq!(v.len(), 2);
        assert_eq!(v[0].vehicle, "car-1");
        assert_eq!(v[0].segments, 3);
        assert_eq!(v[0].drives, 2);
        assert!((v[0].distance_m - 157.5).abs() < 1e-9);
        assert_eq!(v[0].bytes, 1000 + 1001 + 1002);
        assert_eq!(
            (v[0].first_received_unix_ms, v[0].last_received_unix_ms),
            (10, 30)
        );
        let drives = cat.drives().unwrap();
        assert_eq!(drives.len(), 3);
        let d1 = &drives[0];
        assert_eq!((d1.drive_id.as_str(), d1.segments), ("d1", 2));
        assert_eq!(d1.start_unix_ns, 0);
        assert_eq!(d1.end_unix_ns, 120_000_000_000 - 1);
        let segs = cat.drive_segments("car-1", "d1").unwrap();
        assert_eq!(
            segs.iter().map(|s| s.sequence).collect::<Vec<_>>(),
            vec![0, 1]
        );
        let t = cat.totals().unwrap();
        assert_eq!((t.vehicles, t.drives, t.segments), (2, 3, 4));
        // Durable across reopen.
        drop(cat);
        let cat = Catalogue::open(dir.path().join(CATALOGUE_DIR)).unwrap();
        assert_eq!(cat.segments().unwrap().len(), 4);
        assert_eq!(cat.segment("car-2", "d9-000000").unwrap().unwrap(), d);
    }

    #[test]
    fn a_mark_is_kept_old_records_parse_unmarked_and_a_late_mark_counts_nothing_twice() {
        let dir = tempfile::tempdir().unwrap();
        let cat = Catalogue::open(dir.path().join(CATALOGUE_DIR)).unwrap();
        // A record written before marks existed has no `marked`: it reads as unmarked.
        let old = SegmentRecord::from_manifest(&manifest("car-1", 0, "d1", 10.0), 10);
        let mut json: serde_json::Value = serde_json::to_value(&old).unwrap();
        json.as_object_mut().unwrap().remove("marked");
        let parsed: SegmentRecord = serde_json::from_value(json).unwrap();
        assert!(!parsed.marked);
        assert_eq!(parsed, old);
        let marked = SegmentRecord {
            marked: true,
            ..SegmentRecord::from_manifest(&manifest("car-1", 1, "d1", 20.0), 20)
        };
        assert!(cat.record_segment(&old).unwrap());
        assert!(cat.record_segment(&marked).unwrap());
        assert!(cat.segment("car-1", "d1-000001").unwrap().unwrap().marked);
        // Offered again, marked this time (its ack was lost before the vehicle marked it).
        let again = SegmentRecord {
            marked: true,
            received_unix_ms: 99,
            ..old.clone()
        };
        assert!(!cat.record_segment(&again).unwrap());
        let now = cat.segment("car-1", "d1-000000").unwrap().unwrap();
        assert!(now.marked);
        assert_eq!(now.received_unix_ms, 10, "the first record otherwise");
        // An unmarked offer never clears a mark.
        assert!(!cat.record_segment(&old).unwrap());
        assert!(cat.segment("car-1", "d1-000000").unwrap().unwrap().marked);
        let v = cat.vehicles().unwrap();
        assert_eq!((v[0].segments, v[0].bytes), (2, 1000 + 1001));
    }

    #[test]
    fn a_corrupt_record_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let cat = Catalogue::open(dir.path().join(CATALOGUE_DIR)).unwrap();
        cat.segments
            .insert("car-1/x", b"not json".to_vec())
            .unwrap();
        let e = cat.segments().unwrap_err().to_string();
        assert!(e.contains("car-1/x") && e.contains("rr-hub reindex"), "{e}");
    }
}
