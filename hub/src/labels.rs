//! Hindsight labels made incrementally as segments arrive, and dataset snapshots cut from them.
//!
//! A segment's camera frames become samples once the labels of Algorithm 1 (paper Section
//! III-C) can see far enough: its labels fuse X-Racer's maps from `past` before to `future`
//! after each frame (30 s each), which lie in the neighbouring segments of the same drive. So
//! the labeller works per *unit*: segment `k` with every segment of its drive that overlaps
//! `[start_k − past, end_k + future]` as context. A unit is ready when the drive's stored
//! segments reach `end_k + future` without a missing sequence number in between, or when the
//! drive has been idle (no new segment) for `drive_idle_s`, in which case the drive's end cuts
//! the future window as it does for any drive's last 30 s.
//!
//! A unit is labelled by merging the messages of its context into one temporary MCAP under
//! `<data>/labels/work/` (deterministic bytes, so a relabelling is a cache hit in the dataset
//! store), running the dataset builder on it with only segment `k`'s frames as samples
//! ([`hindsight::dataset::label_drive`]), recording the entry in the catalogue and deleting the
//! temporary file. Labelling never changes a stored segment.
//!
//! When at least `snapshot_every_km` of newly labelled driving has arrived since the last
//! snapshot, a new immutable snapshot of every labelled segment is cut
//! ([`hindsight::dataset::assemble_snapshot`]) with the last one as its parent; its shards are
//! shared, so a cut writes only the manifest.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use gridmap::recording::{RecordingReader, RecordingWriter, WriterOptions};
use hindsight::dataset::{
    BuildConfig, DatasetError, DriveInput, SplitRule, assemble_snapshot, label_drive,
};
use serde::{Deserialize, Serialize};

use crate::catalogue::{Catalogue, CatalogueError, LabelRecord, SegmentRecord, SnapshotRecord};
use crate::store::{Store, StoreError};

/// Settings of the labeller and the snapshot cutting (`[labels]` in `hub.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelConfig {
    /// Label grid preset: `cpu` (128 x 128 at 0.4 m) or `paper` (500 x 500 at 0.2 m).
    #[serde(default = "default_preset")]
    pub preset: String,
    /// A drive with no new segment for this long is complete: its last segments are labelled
    /// with the future window cut at the drive's end, seconds.
    #[serde(default = "default_idle")]
    pub drive_idle_s: f64,
    /// A snapshot is cut once this much newly labelled driving has arrived, kilometres.
    #[serde(default = "default_snapshot_km")]
    pub snapshot_every_km: f64,
    /// Held-out worlds (`<ecoregion>:<seed>`, from a segment's `world=` tag): their drives are
    /// the test split that the gate scores on.
    #[serde(default)]
    pub test_worlds: Vec<String>,
    /// Minimum travel between samples, metres (paper: 0.2).
    #[serde(default = "default_min_travel")]
    pub min_travel_m: f64,
    /// Samples per shard.
    #[serde(default = "default_shard_samples")]
    pub shard_samples: usize,
}

fn default_preset() -> String {
    "cpu".into()
}
fn default_idle() -> f64 {
    120.0
}
fn default_snapshot_km() -> f64 {
    1.0
}
fn default_min_travel() -> f64 {
    0.2
}
fn default_shard_samples() -> usize {
    32
}

impl Default for LabelConfig {
    fn default() -> Self {
        Self {
            preset: default_preset(),
            drive_idle_s: default_idle(),
            snapshot_every_km: default_snapshot_km(),
            test_worlds: Vec::new(),
            min_travel_m: default_min_travel(),
            shard_samples: default_shard_samples(),
        }
    }
}

impl LabelConfig {
    /// The dataset builder's settings for these labels.
    pub fn build_config(&self) -> Result<BuildConfig, LabelError> {
        let bad = |m: String| Err(LabelError::Config(m));
        if !(self.drive_idle_s.is_finite() && self.drive_idle_s >= 0.0) {
            return bad(format!(
                "labels.drive_idle_s = {} must be a non-negative number of seconds",
                self.drive_idle_s
            ));
        }
        if !(self.snapshot_every_km.is_finite() && self.snapshot_every_km >= 0.0) {
            return bad(format!(
                "labels.snapshot_every_km = {} must be a non-negative number",
                self.snapshot_every_km
            ));
        }
        let mut c = BuildConfig::preset(&self.preset)
            .map_err(|e| LabelError::Config(format!("labels.preset: {e}")))?;
        c.min_travel_m = self.min_travel_m;
        c.shard_samples = self.shard_samples;
        c.validate()
            .map_err(|e| LabelError::Config(format!("labels: {e}")))?;
        Ok(c)
    }
}

/// Errors of the labeller.
#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    /// The settings cannot work.
    #[error("label configuration: {0}")]
    Config(String),
    /// The catalogue failed.
    #[error(transparent)]
    Catalogue(#[from] CatalogueError),
    /// The segment store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Writing the merged unit recording failed.
    #[error("merging the context of segment `{segment}` into `{}`: {detail}", .path.display())]
    Merge {
        /// The segment being labelled.
        segment: String,
        /// The unit file.
        path: PathBuf,
        /// What failed.
        detail: String,
    },
    /// The dataset store failed (not the segment's data: that is recorded as the label's
    /// problem).
    #[error("dataset store `{}`: {source}", .root.display())]
    Datasets {
        /// The dataset store.
        root: PathBuf,
        /// The builder's error.
        source: Box<DatasetError>,
    },
}

/// A segment whose labels can be made now.
#[derive(Debug, Clone, PartialEq)]
pub struct Unit {
    /// The segment whose frames become samples.
    pub segment: SegmentRecord,
    /// Its context, in sequence order (the segment itself included).
    pub context: Vec<SegmentRecord>,
    /// Whether the drive's end cuts the future window.
    pub truncated_future: bool,
}

/// What one [`Labeller::step`] did.
#[derive(Debug, Clone, Default)]
pub struct StepReport {
    /// Segments labelled now.
    pub labelled: Vec<LabelRecord>,
    /// The snapshot cut now, if any.
    pub snapshot: Option<SnapshotRecord>,
}

/// The hub's labeller: units in, label records and snapshots out.
pub struct Labeller {
    store: Arc<Store>,
    catalogue: Arc<Catalogue>,
    datasets: PathBuf,
    work: PathBuf,
    config: LabelConfig,
    build: BuildConfig,
}

impl Labeller {
    /// A labeller over the hub's store and catalogue, writing into the dataset store `datasets`
    /// and merging units under `work`.
    pub fn new(
        store: Arc<Store>,
        catalogue: Arc<Catalogue>,
        datasets: PathBuf,
        work: PathBuf,
        config: LabelConfig,
    ) -> Result<Self, LabelError> {
        let build = config.build_config()?;
        Ok(Self {
            store,
            catalogue,
            datasets,
            work,
            config,
            build,
        })
    }

    /// The dataset store.
    pub fn datasets(&self) -> &Path {
        &self.datasets
    }

    /// The units ready at `now_unix_ms`, oldest first.
    pub fn ready_units(&self, now_unix_ms: u64) -> Result<Vec<Unit>, LabelError> {
        let past = self.build.hindsight.past_ns;
        let future = self.build.hindsight.future_ns;
        let idle_ms = (self.config.drive_idle_s * 1000.0) as u64;
        let mut drives: BTreeMap<(String, String), Vec<SegmentRecord>> = BTreeMap::new();
        for s in self.catalogue.segments()? {
            drives
                .entry((s.vehicle.clone(), s.drive_id.clone()))
                .or_default()
                .push(s);
        }
        let mut units = Vec::new();
        for segs in drives.values_mut() {
            segs.sort_by_key(|s| (s.sequence, s.start_unix_ns));
            let last_received = segs.iter().map(|s| s.received_unix_ms).max().unwrap_or(0);
            let idle = now_unix_ms.saturating_sub(last_received) >= idle_ms;
            for (i, seg) in segs.iter().enumerate() {
                if self
                    .catalogue
                    .label(&seg.vehicle, &seg.segment_id)?
                    .is_some()
                {
                    continue;
                }
                // The future is complete when contiguous successors reach end + future.
                let want = seg.end_unix_ns.saturating_add(future);
                let mut reach = seg.end_unix_ns;
                for (expected, next) in (seg.sequence..).zip(&segs[i..]) {
                    if next.sequence != expected {
                        break;
                    }
                    reach = reach.max(next.end_unix_ns);
                }
                let complete = reach >= want;
                if !(complete || idle) {
                    continue;
                }
                let lo = seg.start_unix_ns.saturating_sub(past);
                let context: Vec<SegmentRecord> = segs
                    .iter()
                    .filter(|s| s.end_unix_ns >= lo && s.start_unix_ns <= want)
                    .cloned()
                    .collect();
                units.push(Unit {
                    segment: seg.clone(),
                    context,
                    truncated_future: !complete,
                });
            }
        }
        units.sort_by_key(|u| u.segment.received_unix_ms);
        Ok(units)
    }

    /// Labels one unit and records it in the catalogue. A segment whose data cannot give
    /// samples (no X-Racer maps, no odometry, …) is recorded with its problem and no samples,
    /// so it is not tried again; only a failure of the hub's own stores is an error.
    pub fn label(&self, unit: &Unit) -> Result<LabelRecord, LabelError> {
        let seg = &unit.segment;
        let name = format!("{}/{}", seg.vehicle, seg.segment_id);
        std::fs::create_dir_all(&self.work).map_err(|e| LabelError::Merge {
            segment: name.clone(),
            path: self.work.clone(),
            detail: e.to_string(),
        })?;
        let path = self
            .work
            .join(format!("{}__{}.mcap", seg.vehicle, seg.segment_id));
        let past = self.build.hindsight.past_ns;
        let future = self.build.hindsight.future_ns;
        let range = (
            seg.start_unix_ns.saturating_sub(past),
            seg.end_unix_ns.saturating_add(future).saturating_add(1),
        );
        let merged = self.merge(unit, &path, range);
        let outcome = match merged {
            Ok(()) => {
                let input = DriveInput {
                    sensors: path.clone(),
                    maps: None,
                };
                let window = Some((seg.start_unix_ns, seg.end_unix_ns.saturating_add(1)));
                label_drive(
                    &self.datasets,
                    &input,
                    window,
                    Some(&name),
                    &self.build,
                    |_| {},
                )
            }
            Err(e) => {
                let _ = std::fs::remove_file(&path);
                return Err(e);
            }
        };
        let _ = std::fs::remove_file(&path);
        let (entry, problem) = match outcome {
            Ok(l) => (l.entry, None),
            Err(e @ (DatasetError::Input { .. } | DatasetError::Recording { .. })) => {
                tracing::warn!(segment = %name, "labels: segment gives no samples: {e}");
                (empty_entry(&name, seg), Some(e.to_string()))
            }
            Err(source) => {
                return Err(LabelError::Datasets {
                    root: self.datasets.clone(),
                    source: Box::new(source),
                });
            }
        };
        let record = LabelRecord {
            vehicle: seg.vehicle.clone(),
            segment_id: seg.segment_id.clone(),
            drive_id: seg.drive_id.clone(),
            context: unit.context.iter().map(|s| s.segment_id.clone()).collect(),
            truncated_future: unit.truncated_future,
            distance_m: seg.distance_m,
            entry,
            problem,
            labelled_unix_ms: now_unix_ms(),
        };
        self.catalogue.record_label(&record)?;
        tracing::info!(
            segment = %name,
            samples = record.entry.samples.len(),
            context = record.context.len(),
            truncated_future = record.truncated_future,
            "labels: labelled segment {name} ({} samples)",
            record.entry.samples.len()
        );
        Ok(record)
    }

    /// The unit's context messages within `range` (all of the segment itself), in order, as
    /// one recording at `path`.
    fn merge(&self, unit: &Unit, path: &Path, range: (u64, u64)) -> Result<(), LabelError> {
        let seg = &unit.segment;
        let merge_err = |detail: String| LabelError::Merge {
            segment: seg.segment_id.clone(),
            path: path.to_path_buf(),
            detail,
        };
        let mut writer = RecordingWriter::create(path, WriterOptions::default())
            .map_err(|e| merge_err(e.to_string()))?;
        if let Some(world) = &seg.world {
            // The dataset builder reads a drive's world from the simulator's metadata; the
            // vehicle carries it as a tag, and the split by held-out world needs it.
            let entries = BTreeMap::from([("world".to_string(), world.clone())]);
            writer
                .write_metadata("rr-sim", &entries)
                .map_err(|e| merge_err(e.to_string()))?;
        }
        let mut last_time = 0u64;
        for part in &unit.context {
            let blob = self.store.blob_path(&part.sha256)?;
            let reader = RecordingReader::open(&blob).map_err(|e| merge_err(e.to_string()))?;
            let messages = if part.segment_id == seg.segment_id {
                reader.messages()
            } else {
                reader.messages_in_range(range.0, range.1)
            };
            for m in messages {
                let m = m.map_err(|e| merge_err(format!("{}: {e}", part.segment_id)))?;
                if m.log_time_ns < last_time && &*m.topic != "/tf_static" {
                    continue;
                }
                last_time = last_time.max(m.log_time_ns);
                writer
                    .write_raw(
                        &m.topic,
                        &m.schema_name,
                        m.log_time_ns,
                        m.publish_time_ns,
                        &m.data,
                    )
                    .map_err(|e| merge_err(e.to_string()))?;
            }
        }
        writer.finish().map_err(|e| merge_err(e.to_string()))?;
        Ok(())
    }

    /// Labelled driving not yet in any snapshot, metres.
    pub fn unsnapshotted_m(&self) -> Result<f64, LabelError> {
        let labelled: f64 = self
            .catalogue
            .labels()?
            .iter()
            .filter(|l| !l.entry.samples.is_empty())
            .map(|l| l.distance_m)
            .sum();
        let in_last = self
            .catalogue
            .latest_snapshot()?
            .map_or(0.0, |s| s.distance_m);
        Ok((labelled - in_last).max(0.0))
    }

    /// Cuts a snapshot of every labelled segment when `force` or when enough new driving has
    /// been labelled since the last one. `None` when there is nothing to cut.
    pub fn cut_snapshot(&self, force: bool) -> Result<Option<SnapshotRecord>, LabelError> {
        let new_m = self.unsnapshotted_m()?;
        if new_m <= 0.0 || (!force && new_m < self.config.snapshot_every_km * 1000.0) {
            return Ok(None);
        }
        let mut labels: Vec<LabelRecord> = self
            .catalogue
            .labels()?
            .into_iter()
            .filter(|l| !l.entry.samples.is_empty())
            .collect();
        let order: BTreeMap<(String, String), (u64, u64)> = self
            .catalogue
            .segments()?
            .into_iter()
            .map(|s| ((s.vehicle, s.segment_id), (s.sequence, s.start_unix_ns)))
            .collect();
        labels.sort_by_key(|l| {
            (
                l.vehicle.clone(),
                l.drive_id.clone(),
                order
                    .get(&(l.vehicle.clone(), l.segment_id.clone()))
                    .copied(),
            )
        });
        let distance: f64 = labels.iter().map(|l| l.distance_m).sum();
        let present: Vec<String> = self
            .config
            .test_worlds
            .iter()
            .filter(|w| {
                labels
                    .iter()
                    .any(|l| l.entry.world.as_deref() == Some(w.as_str()))
            })
            .cloned()
            .collect();
        for w in &self.config.test_worlds {
            if !present.contains(w) {
                tracing::warn!(
                    world = %w,
                    "labels: no labelled drive of test world {w} yet; this snapshot has no test samples from it"
                );
            }
        }
        let mut build = self.build.clone();
        build.split = if present.is_empty() {
            SplitRule::Trajectory
        } else {
            SplitRule::World {
                test_worlds: present,
            }
        };
        let parent = self.catalogue.latest_snapshot()?;
        let entries = labels.into_iter().map(|l| l.entry).collect();
        let manifest = assemble_snapshot(
            &self.datasets,
            entries,
            parent.as_ref().map(|p| p.id.clone()),
            &build,
        )
        .map_err(|source| LabelError::Datasets {
            root: self.datasets.clone(),
            source: Box::new(source),
        })?;
        let id = manifest.id().map_err(|source| LabelError::Datasets {
            root: self.datasets.clone(),
            source: Box::new(source),
        })?;
        let record = SnapshotRecord {
            id: id.clone(),
            parent: parent.as_ref().map(|p| p.id.clone()),
            cut_unix_ms: now_unix_ms(),
            segments: manifest.recordings.len(),
            distance_m: distance,
            new_distance_m: distance - parent.as_ref().map_or(0.0, |p| p.distance_m),
            samples: hindsight::dataset::Split::ALL
                .iter()
                .map(|s| (s.name().to_string(), manifest.count(*s)))
                .collect(),
        };
        self.catalogue.record_snapshot(&record)?;
        tracing::info!(
            snapshot = %id,
            segments = record.segments,
            km = record.distance_m / 1000.0,
            samples = ?record.samples,
            "labels: cut snapshot {id}"
        );
        Ok(Some(record))
    }

    /// Labels every ready unit, then cuts a snapshot if enough new driving arrived.
    pub fn step(&self, now_unix_ms: u64) -> Result<StepReport, LabelError> {
        let mut report = StepReport::default();
        for unit in self.ready_units(now_unix_ms)? {
            report.labelled.push(self.label(&unit)?);
        }
        report.snapshot = self.cut_snapshot(false)?;
        Ok(report)
    }
}

fn empty_entry(name: &str, seg: &SegmentRecord) -> hindsight::dataset::snapshot::RecordingEntry {
    hindsight::dataset::snapshot::RecordingEntry {
        name: name.to_string(),
        content_sha256: seg.sha256.clone(),
        world: seg.world.clone(),
        candidates: 0,
        skipped: BTreeMap::new(),
        shards: Vec::new(),
        samples: Vec::new(),
    }
}

fn now_unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn seg(seq: u64, received: u64) -> SegmentRecord {
        SegmentRecord {
            vehicle: "car-1".into(),
            segment_id: format!("d1-{seq:04}"),
            drive_id: "d1".into(),
            sequence: seq,
            sha256: format!("{seq:064x}"),
            bytes: 1,
            start_unix_ns: 1_000 * S + seq * 10 * S,
            end_unix_ns: 1_000 * S + (seq + 1) * 10 * S - 1,
            distance_m: 50.0,
            tags: Vec::new(),
            ecoregion: None,
            world: None,
            dropped_messages: 0,
            received_unix_ms: received,
            marked: false,
        }
    }

    fn labeller(dir: &Path) -> (Labeller, Arc<Catalogue>) {
        let (store, _) = Store::open(dir.join("hub")).unwrap();
        let cat = Arc::new(Catalogue::open(dir.join("hub/catalogue.sled")).unwrap());
        let l = Labeller::new(
            Arc::new(store),
            cat.clone(),
            dir.join("hub/datasets"),
            dir.join("hub/labels/work"),
            LabelConfig::default(),
        )
        .unwrap();
        (l, cat)
    }

    #[test]
    fn a_segment_is_ready_once_contiguous_successors_cover_its_future_window() {
        let dir = tempfile::tempdir().unwrap();
        let (l, cat) = labeller(dir.path());
        // 10 s segments 0, 1, 3, 4 (2 missing), received at t = 0.
        for s in [0, 1, 3, 4] {
            cat.record_segment(&seg(s, 0)).unwrap();
        }
        // Segment 0 needs 30 s of future: segments 1-3; 2 is missing, so nothing is ready.
        assert!(l.ready_units(1_000).unwrap().is_empty());
        cat.record_segment(&seg(2, 0)).unwrap();
        let ready = l.ready_units(1_000).unwrap();
        // 0 reaches 40 s through 1, 2, 3; 1 needs 50 s: reached by 4. 2 needs 60 s: not yet.
        let ids: Vec<u64> = ready.iter().map(|u| u.segment.sequence).collect();
        assert_eq!(ids, vec![0, 1]);
        assert!(ready.iter().all(|u| !u.truncated_future));
        // Segment 0's context: itself and the 30 s after it (no past before the drive).
        let ctx: Vec<u64> = ready[0].context.iter().map(|s| s.sequence).collect();
        assert_eq!(ctx, vec![0, 1, 2, 3]);
        let ctx: Vec<u64> = ready[1].context.iter().map(|s| s.sequence).collect();
        assert_eq!(ctx, vec![0, 1, 2, 3, 4]);
        // After the idle time every segment is ready, the last ones with a cut future.
        let idle = l.ready_units(120_000).unwrap();
        assert_eq!(idle.len(), 5);
        assert_eq!(
            idle.iter().filter(|u| u.truncated_future).count(),
            3,
            "segments 2, 3 and 4 lack 30 s of future"
        );
    }

    #[test]
    fn bad_settings_name_the_field() {
        let c = LabelConfig {
            drive_idle_s: -1.0,
            ..LabelConfig::default()
        };
        assert!(
            c.build_config()
                .unwrap_err()
                .to_string()
                .contains("drive_idle_s")
        );
        let c = LabelConfig {
            preset: "huge".into(),
            ..LabelConfig::default()
        };
        assert!(
            c.build_config()
                .unwrap_err()
                .to_string()
                .contains("labels.preset")
        );
    }
}
