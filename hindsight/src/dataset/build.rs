//! `rr-dataset build`: drives in, one snapshot out.
//!
//! Per drive (paper Section IV-A): a sample per camera frame once the vehicle has moved 0.2 m;
//! its label from the streaming Algorithm 1 ([`HindsightFusion`]); its inputs read back from the
//! recording by time range when the label is ready (the label needs the next 30 s of maps, so a
//! sample is assembled about 30 s after its time and nothing else is held). Samples go into
//! shards of a few dozen, each written once under its content hash.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use gridmap::{GridMap, Interpolation, LayerKind};
use nalgebra::Isometry3;
use serde::Serialize;
use xracer::{PointFilter, XRacerConfig, XRacerMaps};

use super::drive::{Drive, SensorFrame, gravity_aligned};
use super::shard::{self, CameraSample, MAP_LAYERS, SampleData, ShardInfo, matrix_f32};
use super::snapshot::{
    self, BuildSettings, Manifest, RecordingEntry, RecordingSplit, SampleRef, Snapshot,
};
use super::weights::LossWeights;
use super::{DatasetError, FORMAT, normalise_elevation, sha256_hex};
use crate::{HindsightConfig, HindsightError, HindsightFusion, LabelOutcome, SampleRequest};

/// Revision of how a drive becomes samples, part of the drive cache key so that drives built by
/// an earlier builder are rebuilt, not shared. 2: unknown prior-elevation cells are NaN, not 0.
const BUILD_REVISION: u32 = 2;

/// How samples are split.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SplitRule {
    /// Per trajectory: the first 80 % of each drive's samples train, the last 20 % validate
    /// (paper Section IV-A).
    Trajectory,
    /// Per world: drives in the held-out worlds are the test split; the others are split per
    /// trajectory.
    World {
        /// Held-out worlds (`<ecoregion>:<seed>`).
        test_worlds: Vec<String>,
    },
}

/// One drive to add.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DriveInput {
    /// The sensor recording.
    pub sensors: PathBuf,
    /// The recording holding `/xracer/map`, when it is not the sensor recording itself.
    pub maps: Option<PathBuf>,
}

/// Settings of a build.
#[derive(Debug, Clone)]
pub struct BuildConfig {
    /// Preset name (`cpu` or `paper`): the label grid and X-Racer's point filter.
    pub preset: String,
    /// The hindsight label settings.
    pub hindsight: HindsightConfig,
    /// X-Racer's settings, for the self-return and dust filter of the merged cloud.
    pub xracer: XRacerConfig,
    /// Minimum travel between samples, metres (paper: 0.2).
    pub min_travel_m: f64,
    /// Samples per shard.
    pub shard_samples: usize,
    /// Histogram bins of the loss weights.
    pub weight_bins: usize,
    /// Fraction of each training trajectory that trains (paper: 0.8).
    pub train_fraction: f64,
    /// Only camera frames with a simulator truth map become samples (evaluation sets).
    pub truth_only: bool,
    /// The split rule.
    pub split: SplitRule,
}

impl BuildConfig {
    /// The settings of a preset: `cpu` (128 x 128 labels at 0.4 m, X-Racer's cpu grid) or
    /// `paper` (500 x 500 at 0.2 m).
    pub fn preset(name: &str) -> Result<Self, DatasetError> {
        let hindsight = match name {
            "cpu" => HindsightConfig::cpu(),
            "paper" => HindsightConfig::paper(),
            other => {
                return Err(DatasetError::Config(format!(
                    "unknown preset `{other}`; presets are cpu, paper"
                )));
            }
        };
        let xracer = XRacerConfig::preset(name)
            .map_err(|e| DatasetError::Config(format!("X-Racer preset `{name}`: {e}")))?;
        Ok(Self {
            preset: name.to_string(),
            hindsight,
            xracer,
            min_travel_m: 0.2,
            shard_samples: 32,
            weight_bins: 20,
            train_fraction: 0.8,
            truth_only: false,
            split: SplitRule::Trajectory,
        })
    }

    /// What goes into the snapshot's identity.
    pub fn settings(&self) -> BuildSettings {
        let h = &self.hindsight;
        BuildSettings {
            preset: self.preset.clone(),
            min_travel_m: self.min_travel_m,
            window_past_s: h.past_ns as f64 / 1e9,
            window_future_s: h.future_ns as f64 / 1e9,
            confidence_threshold: h.confidence_threshold,
            rows: h.output_rows,
            cols: h.output_cols,
            resolution_m: h.output_resolution_m,
            shard_samples: self.shard_samples,
            weight_bins: self.weight_bins,
            truth_only: self.truth_only,
            transient_filter: h.transient_filter,
        }
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<(), DatasetError> {
        self.hindsight.validate()?;
        if !(self.min_travel_m.is_finite() && self.min_travel_m >= 0.0) {
            return Err(DatasetError::Config(format!(
                "min_travel_m = {} must be finite and non-negative",
                self.min_travel_m
            )));
        }
        if self.shard_samples == 0 || self.weight_bins == 0 {
            return Err(DatasetError::Config(
                "shard_samples and weight_bins must be positive".into(),
            ));
        }
        if !(self.train_fraction > 0.0 && self.train_fraction <= 1.0) {
            return Err(DatasetError::Config(format!(
                "train_fraction = {} must lie in (0, 1]",
                self.train_fraction
            )));
        }
        Ok(())
    }
}

/// What a build did.
#[derive(Debug, Clone, Serialize)]
pub struct BuildReport {
    /// The snapshot id.
    pub id: String,
    /// Samples per split.
    pub samples: BTreeMap<&'static str, usize>,
    /// Candidates without a sample, by reason, over all drives.
    pub skipped: BTreeMap<String, u64>,
    /// Drives built now.
    pub built_recordings: usize,
    /// Drives taken from the cache or the base snapshot (their shards shared).
    pub shared_recordings: usize,
    /// Shards written now.
    pub new_shards: usize,
    /// Shards shared with earlier snapshots.
    pub shared_shards: usize,
}

/// SHA-256 of a file, streamed.
pub fn file_sha256(path: &Path) -> Result<String, DatasetError> {
    use sha2::Digest;
    let mut f = std::fs::File::open(path).map_err(DatasetError::io(path))?;
    let mut h = sha2::Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(DatasetError::io(path))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(super::hex(&h.finalize()))
}

/// One drive labelled into the store: its recording entry and how it got there.
#[derive(Debug, Clone)]
pub struct LabelledDrive {
    /// The drive's samples and shards, ready for [`assemble_snapshot`].
    pub entry: RecordingEntry,
    /// True when the entry came from the store's cache (an identical drive was labelled before).
    pub cached: bool,
    /// Shards written now.
    pub new_shards: usize,
    /// Shards that were in the store already.
    pub shared_shards: usize,
}

/// The content identity of a drive input: the sensor recording's SHA-256, combined with the
/// maps recording's when they are separate.
pub fn drive_content_sha256(d: &DriveInput) -> Result<String, DatasetError> {
    let mut content = file_sha256(&d.sensors)?;
    if let Some(m) = &d.maps {
        content = sha256_hex(format!("{content}{}", file_sha256(m)?).as_bytes());
    }
    Ok(content)
}

/// Labels one drive into the store at `root` (hindsight labels, inputs, shards) and caches its
/// entry, or takes the cached entry of an identical earlier labelling. With `samples_between =
/// Some((start, end))` only camera frames with `start <= t < end` become samples while the whole
/// recording still feeds the labels: the hub labels one spool segment at a time with its
/// neighbours as the past and future context of Algorithm 1. `name` replaces the entry's
/// informational name (default: the sensor file's name).
pub fn label_drive(
    root: &Path,
    d: &DriveInput,
    samples_between: Option<(u64, u64)>,
    name: Option<&str>,
    config: &BuildConfig,
    progress: impl FnMut(f64),
) -> Result<LabelledDrive, DatasetError> {
    config.validate()?;
    let content = drive_content_sha256(d)?;
    label_drive_with_content(root, d, content, samples_between, name, config, progress)
}

fn label_drive_with_content(
    root: &Path,
    d: &DriveInput,
    content: String,
    samples_between: Option<(u64, u64)>,
    name: Option<&str>,
    config: &BuildConfig,
    mut progress: impl FnMut(f64),
) -> Result<LabelledDrive, DatasetError> {
    if let Some((a, b)) = samples_between
        && a >= b
    {
        return Err(DatasetError::Config(format!(
            "sample window [{a}, {b}) ns is empty; its start must lie before its end"
        )));
    }
    let settings_json = serde_json::to_string(&config.settings())
        .map_err(|e| DatasetError::Config(format!("settings do not serialise: {e}")))?;
    // A windowed labelling is another entry than the whole drive's; whole drives keep the keys
    // of earlier builds so their caches stay valid.
    let window = samples_between.map_or_else(String::new, |(a, b)| format!("\nsamples {a}..{b}"));
    let key = sha256_hex(
        format!("{FORMAT}\n{BUILD_REVISION}\n{settings_json}\n{content}{window}").as_bytes(),
    );
    if let Some(mut entry) = snapshot::cached_entry(root, &key) {
        tracing::info!(drive = %d.sensors.display(), "unchanged since an earlier build: shards shared");
        progress(1.0);
        if let Some(n) = name {
            entry.name = n.to_string();
        }
        let shared_shards = entry.shards.len();
        return Ok(LabelledDrive {
            entry,
            cached: true,
            new_shards: 0,
            shared_shards,
        });
    }
    let drive = Drive::open(&d.sensors, d.maps.as_deref())?;
    let mut entry = build_recording(&drive, config, root, samples_between, progress)?;
    entry.content_sha256 = content;
    if let Some(n) = name {
        entry.name = n.to_string();
    }
    let new_shards = entry.shards.iter().filter(|s| !s.reused).count();
    let shared_shards = entry.shards.len() - new_shards;
    snapshot::store_entry(root, &key, &entry)?;
    Ok(LabelledDrive {
        entry,
        cached: false,
        new_shards,
        shared_shards,
    })
}

/// Builds a snapshot in the store at `root` from `drives`, on top of the recordings of the
/// snapshot `base` (if any), and returns its report. `progress(drive, fraction)` is called as
/// each drive is worked through.
pub fn build_snapshot(
    root: &Path,
    drives: &[DriveInput],
    base: Option<&str>,
    config: &BuildConfig,
    mut progress: impl FnMut(usize, f64),
) -> Result<BuildReport, DatasetError> {
    config.validate()?;
    let settings = config.settings();
    let mut recordings: Vec<RecordingEntry> = Vec::new();
    let mut parent = None;
    let mut shared_recordings = 0;
    if let Some(b) = base {
        let snap = Snapshot::open(root, b)?;
        if snap.manifest().settings != settings {
            return Err(DatasetError::Config(format!(
                "base snapshot {} was built with other settings ({:?}); build with the same preset and options, or without --base",
                snap.id(),
                snap.manifest().settings
            )));
        }
        parent = Some(snap.id().to_string());
        shared_recordings += snap.manifest().recordings.len();
        recordings.extend(snap.manifest().recordings.iter().cloned());
    }
    let (mut new_shards, mut shared_shards, mut built) = (0, 0, 0);
    for (i, d) in drives.iter().enumerate() {
        let content = drive_content_sha256(d)?;
        if recordings.iter().any(|r| r.content_sha256 == content) {
            tracing::warn!(drive = %d.sensors.display(), "drive given twice (same content); added once");
            continue;
        }
        let labelled =
            label_drive_with_content(root, d, content, None, None, config, |f| progress(i, f))?;
        if labelled.cached {
            shared_recordings += 1;
        } else {
            built += 1;
        }
        new_shards += labelled.new_shards;
        shared_shards += labelled.shared_shards;
        recordings.push(labelled.entry);
    }
    let manifest = assemble_snapshot(root, recordings, parent, config)?;
    let id = manifest.id()?;
    let mut skipped = BTreeMap::new();
    for r in &manifest.recordings {
        for (k, v) in &r.skipped {
            *skipped.entry(k.clone()).or_default() += v;
        }
    }
    Ok(BuildReport {
        samples: snapshot::Split::ALL
            .iter()
            .map(|s| (s.name(), manifest.count(*s)))
            .collect(),
        id,
        skipped,
        built_recordings: built,
        shared_recordings,
        new_shards,
        shared_shards,
    })
}

/// Stores a snapshot of labelled `recordings` (from [`label_drive`]; their shards must be in
/// the store) under `parent`: splits by the config's rule, loss weights over the training split
/// (paper Section III-E), the immutable manifest. Returns the stored manifest; its id is
/// [`Manifest::id`]. The same recordings and settings always give the same id.
pub fn assemble_snapshot(
    root: &Path,
    recordings: Vec<RecordingEntry>,
    parent: Option<String>,
    config: &BuildConfig,
) -> Result<Manifest, DatasetError> {
    config.validate()?;
    let settings = config.settings();
    if recordings.iter().all(|r| r.samples.is_empty()) {
        let skipped: BTreeMap<String, u64> = recordings
            .iter()
            .flat_map(|r| r.skipped.clone())
            .fold(BTreeMap::new(), |mut m, (k, v)| {
                *m.entry(k).or_default() += v;
                m
            });
        return Err(DatasetError::Config(format!(
            "no sample in any drive (skipped: {skipped:?}); drives must be at least a few seconds long with X-Racer maps throughout"
        )));
    }
    let (split_rule, test_worlds) = match &config.split {
        SplitRule::Trajectory => ("trajectory".to_string(), Vec::new()),
        SplitRule::World { test_worlds } => ("world".to_string(), test_worlds.clone()),
    };
    if let SplitRule::World { test_worlds } = &config.split {
        for w in test_worlds {
            if !recordings
                .iter()
                .any(|r| r.world.as_deref() == Some(w.as_str()))
            {
                return Err(DatasetError::Config(format!(
                    "test world `{w}` is not the world of any drive (drives: {})",
                    recordings
                        .iter()
                        .map(|r| format!("{} = {}", r.name, r.world.as_deref().unwrap_or("?")))
                        .collect::<Vec<_>>()
                        .join(", ")
                )));
            }
        }
    }
    let splits: Vec<RecordingSplit> = recordings
        .iter()
        .map(|r| split_of(r, &config.split, config.train_fraction))
        .collect();
    let mut manifest = Manifest {
        format: FORMAT.into(),
        settings,
        split_rule,
        test_worlds,
        parent,
        recordings,
        splits,
        loss_weights: LossWeights::new(config.weight_bins)?,
    };
    manifest.loss_weights = loss_weights(root, &manifest, config.weight_bins)?;
    snapshot::store(root, &manifest)?;
    Ok(manifest)
}

fn split_of(r: &RecordingEntry, rule: &SplitRule, train_fraction: f64) -> RecordingSplit {
    let n = r.samples.len();
    if let SplitRule::World { test_worlds } = rule
        && r.world.as_ref().is_some_and(|w| test_worlds.contains(w))
    {
        return RecordingSplit {
            train: (0, 0),
            val: (0, 0),
            test: (0, n),
        };
    }
    let k = ((n as f64) * train_fraction).round() as usize;
    RecordingSplit {
        train: (0, k.min(n)),
        val: (k.min(n), n),
        test: (n, n),
    }
}

/// The loss-weight histograms over the training split's labels.
fn loss_weights(root: &Path, m: &Manifest, bins: usize) -> Result<LossWeights, DatasetError> {
    let mut w = LossWeights::new(bins)?;
    // A manifest not yet stored cannot be opened as a Snapshot; read its shards directly.
    let mut current: Option<(String, shard::Shard)> = None;
    for (rec, split) in m.recordings.iter().zip(&m.splits) {
        let (a, b) = split.train;
        for s in &rec.samples[a..b] {
            let Some(info) = rec.shards.get(s.shard) else {
                return Err(DatasetError::Config(format!(
                    "recording {} refers to a missing shard",
                    rec.name
                )));
            };
            if current.as_ref().is_none_or(|(h, _)| *h != info.hash) {
                current = Some((info.hash.clone(), shard::Shard::open(root, &info.hash)?));
            }
            if let Some((_, sh)) = &current {
                let sample = sh.sample(s.index)?;
                let e = sample.maps.layer("hindsight/elevation").map_err(grid_err)?;
                let t = sample
                    .maps
                    .layer("hindsight/traversability")
                    .map_err(grid_err)?;
                let r = sample
                    .maps
                    .layer("hindsight/reliability")
                    .map_err(grid_err)?;
                w.add_label(e, t, r, m.settings.confidence_threshold);
            }
        }
    }
    w.finish();
    Ok(w)
}

fn grid_err(e: gridmap::GridError) -> DatasetError {
    DatasetError::Config(format!("sample maps: {e}"))
}

/// Skip reasons of the sample assembly (besides the fusion's own).
mod skip {
    pub const NO_ONLINE_MAP: &str = "no_online_map";
    pub const MISSING_CAMERA: &str = "missing_camera";
    pub const NO_POINTS: &str = "no_points";
    pub const NO_POSE: &str = "no_pose";
}

struct Assembler<'a> {
    drive: &'a Drive,
    config: &'a BuildConfig,
    root: &'a Path,
    filter: PointFilter,
    prev_online: Option<XRacerMaps>,
    pending: Vec<SampleData>,
    shards: Vec<ShardInfo>,
    refs: Vec<SampleRef>,
    skipped: BTreeMap<String, u64>,
}

impl Assembler<'_> {
    fn skip(&mut self, reason: &str) {
        *self.skipped.entry(reason.to_string()).or_default() += 1;
    }

    fn handle(&mut self, outcome: LabelOutcome) -> Result<(), DatasetError> {
        let label = match outcome {
            LabelOutcome::Labelled(l) => l,
            LabelOutcome::Skipped { stamp_ns, reason } => {
                tracing::debug!(stamp_ns, ?reason, "sample skipped by the label fusion");
                self.skip(reason.kind());
                return Ok(());
            }
        };
        let frame = self.drive.sensor_frame(label.stamp_ns)?;
        match self.assemble(&label, frame)? {
            Ok(sample) => {
                let has_truth = sample.has_truth;
                self.refs.push(SampleRef {
                    stamp_ns: sample.stamp_ns,
                    shard: self.shards.len(),
                    index: self.pending.len(),
                    has_truth,
                });
                self.pending.push(sample);
                if self.pending.len() >= self.config.shard_samples {
                    self.flush()?;
                }
            }
            Err(reason) => self.skip(reason),
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<(), DatasetError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let bytes = shard::encode(&self.pending, self.drive.cameras())?;
        let info = shard::store(self.root, &bytes, self.pending.len())?;
        self.shards.push(info);
        self.pending.clear();
        Ok(())
    }

    /// One sample from its label and the sensor data at its time; `Err(reason)` skips it.
    fn assemble(
        &mut self,
        label: &crate::HindsightLabel,
        frame: SensorFrame,
    ) -> Result<Result<SampleData, &'static str>, DatasetError> {
        let t = label.stamp_ns;
        let Some(odom_base) = self.drive.pose_at(t) else {
            return Ok(Err(skip::NO_POSE));
        };
        let Some(online) = frame.xracer else {
            return Ok(Err(skip::NO_ONLINE_MAP));
        };
        let geometry = *label.map.geometry();
        let sample_frame: Isometry3<f64> = label.pose.to_isometry3();
        let to_sample = sample_frame.inverse();
        let mut maps = GridMap::new(geometry, t);
        let n = geometry.len();
        let copy = |maps: &mut GridMap, from: &GridMap, src: &str, dst: &str| {
            let data = from
                .layer(src)
                .map_or_else(|_| vec![f32::NAN; n], <[f32]>::to_vec);
            let kind = if dst.ends_with("/elevation") {
                LayerKind::Height
            } else {
                LayerKind::Scalar
            };
            maps.add_layer_data(dst, kind, data)
        };
        let online_here = online.map.resample(&geometry, Interpolation::Nearest);
        // The previous sample's X-Racer elevation stands in for the network's previous
        // prediction (paper Section III-D) when the dataset is made: it is what the vehicle knew
        // one frame earlier, moved to the current pose. Cells it did not know stay NaN (the
        // network fills them from the nearest known cell); without a previous map (first
        // sample, or more than a second since) every cell is unknown.
        let prior: Vec<f32> = match &self.prev_online {
            Some(p) if t.saturating_sub(p.map.timestamp_ns()) <= 1_000_000_000 => p
                .map
                .resample(&geometry, Interpolation::Nearest)
                .layer("elevation")
                .map_or_else(
                    |_| vec![f32::NAN; n],
                    |e| e.iter().map(|v| normalise_elevation(*v)).collect(),
                ),
            _ => vec![f32::NAN; n],
        };
        let truth = frame.truth.as_ref().and_then(|truth| {
            let odom_in_world = self.drive.odom_in_world_at(t)?;
            let world_pose = gravity_aligned(&(odom_in_world * odom_base));
            // The same cells as the label, placed in the world by the simulator's exact drift.
            let g = geometry.with_center(world_pose).ok()?;
            Some(truth.resample(&g, Interpolation::Nearest))
        });
        let build = (|| {
            for (src, dst) in [
                ("elevation", MAP_LAYERS[0]),
                ("traversability", MAP_LAYERS[1]),
                ("reliability", MAP_LAYERS[2]),
            ] {
                copy(&mut maps, &label.map, src, dst)?;
            }
            for (src, dst) in [
                ("elevation", MAP_LAYERS[3]),
                ("traversability", MAP_LAYERS[4]),
                ("reliability", MAP_LAYERS[5]),
            ] {
                copy(&mut maps, &online_here, src, dst)?;
            }
            maps.add_layer_data(MAP_LAYERS[6], LayerKind::Scalar, prior)?;
            let empty = GridMap::new(geometry, t);
            let tm = truth.as_ref().unwrap_or(&empty);
            copy(&mut maps, tm, "elevation", MAP_LAYERS[7])?;
            copy(&mut maps, tm, "risk", MAP_LAYERS[8])
        })();
        build.map_err(grid_err)?;
        let mut cameras = Vec::with_capacity(self.drive.cameras().len());
        for name in self.drive.cameras() {
            let Some(cam) = frame.cameras.iter().find(|c| &c.name == name) else {
                return Ok(Err(skip::MISSING_CAMERA));
            };
            let odom_cam_base = self.drive.pose_at(cam.stamp_ns).unwrap_or(odom_base);
            let k = &cam.intrinsics;
            cameras.push(CameraSample {
                jpeg: cam.jpeg.clone(),
                intrinsics: [
                    k.fx as f32,
                    0.0,
                    k.cx as f32,
                    0.0,
                    k.fy as f32,
                    k.cy as f32,
                    0.0,
                    0.0,
                    1.0,
                ],
                size: [k.width, k.height],
                camera_to_sample: matrix_f32(
                    &(to_sample * odom_cam_base * cam.base_camera).to_homogeneous(),
                ),
            });
        }
        let mut points = Vec::new();
        for cloud in &frame.clouds {
            let Some(extrinsic) = self.drive.extrinsic(&cloud.frame_id) else {
                continue;
            };
            // Motion compensation: each point through the pose at its own firing time, then
            // into the sample frame.
            let drive = &self.drive;
            self.filter.compensated_points(
                cloud,
                &extrinsic,
                |tp| to_sample * drive.pose_at(tp).unwrap_or(odom_base),
                &mut points,
            );
        }
        if points.is_empty() {
            return Ok(Err(skip::NO_POINTS));
        }
        self.prev_online = Some(online);
        Ok(Ok(SampleData {
            stamp_ns: t,
            pose: label.pose,
            maps,
            points,
            cameras,
            has_truth: truth.is_some(),
            truncated_window: label.truncated_past || label.truncated_future,
        }))
    }
}

/// Builds one drive's samples into shards (only those in `samples_between`, when given).
pub fn build_recording(
    drive: &Drive,
    config: &BuildConfig,
    root: &Path,
    samples_between: Option<(u64, u64)>,
    mut progress: impl FnMut(f64),
) -> Result<RecordingEntry, DatasetError> {
    let mut times = drive.sample_times(config.min_travel_m, config.truth_only)?;
    if let Some((a, b)) = samples_between {
        times.retain(|t| (a..b).contains(t));
    }
    let mut fusion = HindsightFusion::new(config.hindsight.clone())?;
    for &t in &times {
        if let Some(pose) = drive.pose_at(t) {
            fusion.request(SampleRequest {
                stamp_ns: t,
                pose: gravity_aligned(&pose),
            })?;
        }
    }
    let mut asm = Assembler {
        drive,
        config,
        root,
        filter: PointFilter::new(&config.xracer),
        prev_online: None,
        pending: Vec::new(),
        shards: Vec::new(),
        refs: Vec::new(),
        skipped: BTreeMap::new(),
    };
    let (first, last) = drive.time_span();
    let span = (last.saturating_sub(first)).max(1) as f64;
    let mut undecodable = 0u64;
    for item in drive.xracer_maps() {
        match item? {
            Ok(maps) => {
                let stamp = maps.map.timestamp_ns();
                // A MapSet carries its grid centre, not the vehicle's heading (yaw-fixed maps
                // have yaw 0): the vehicle pose at the map's time comes from the drive's own
                // odometry, which is also what the pose-jump checks should see.
                let vehicle = drive
                    .pose_at(stamp)
                    .map_or(maps.vehicle, |p| gravity_aligned(&p));
                match fusion.push_map(&maps.map, vehicle) {
                    Ok(_) => {}
                    Err(HindsightError::Finished) => return Err(HindsightError::Finished.into()),
                    Err(e) => tracing::warn!(stamp_ns = stamp, "X-Racer map rejected: {e}"),
                }
                progress((stamp.saturating_sub(first) as f64 / span).clamp(0.0, 1.0));
            }
            Err(reason) => {
                undecodable += 1;
                tracing::warn!("X-Racer map skipped: {reason}");
            }
        }
        while let Some(o) = fusion.pop() {
            asm.handle(o)?;
        }
    }
    fusion.finish()?;
    while let Some(o) = fusion.pop() {
        asm.handle(o)?;
    }
    asm.flush()?;
    progress(1.0);
    let stats = fusion.stats();
    if undecodable > 0 {
        asm.skipped
            .insert("undecodable_maps (maps, not samples)".into(), undecodable);
    }
    for (k, v) in &stats.maps_rejected {
        asm.skipped
            .insert(format!("rejected_maps_{k} (maps, not samples)"), *v);
    }
    let name = drive
        .sensors_path()
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().to_string());
    Ok(RecordingEntry {
        name,
        content_sha256: String::new(),
        world: drive.world().map(str::to_string),
        candidates: times.len() as u64,
        skipped: asm.skipped,
        shards: asm.shards,
        samples: asm.refs,
    })
}
