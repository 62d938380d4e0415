//! Snapshots: an immutable manifest naming the shards of every recording, the splits and the
//! loss weights, identified by the SHA-256 of its own canonical JSON. Two builds of the same
//! recordings with the same settings give the same id; adding a recording gives a new snapshot
//! whose unchanged recordings point at the very same shard files.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::shard::{SampleData, Shard, ShardInfo};
use super::weights::LossWeights;
use super::{DatasetError, FORMAT, sha256_hex};

/// A dataset split.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Training (the first 80 % of each training trajectory).
    Train,
    /// Validation (the last 20 %).
    Val,
    /// Held-out test worlds.
    Test,
}

impl Split {
    /// Every split.
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// The split's name.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

impl FromStr for Split {
    type Err = DatasetError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "train" => Ok(Split::Train),
            "val" | "validation" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            other => Err(DatasetError::Config(format!(
                "unknown split `{other}`; splits are train, val, test"
            ))),
        }
    }
}

/// Where one sample lies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SampleRef {
    /// Sample time, ns.
    pub stamp_ns: u64,
    /// Index into the recording's shards.
    pub shard: usize,
    /// Index inside the shard.
    pub index: usize,
    /// Whether the sample has the simulator's truth.
    pub has_truth: bool,
}

/// One recording's samples (shared between every snapshot that contains the recording).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingEntry {
    /// File name of the sensor recording (informational).
    pub name: String,
    /// SHA-256 of the sensor recording's bytes followed by the maps recording's, if separate.
    pub content_sha256: String,
    /// The simulator world (`<ecoregion>:<seed>`), when recorded.
    pub world: Option<String>,
    /// Camera frames considered (after the 0.2 m travel rule).
    pub candidates: u64,
    /// Candidates without a sample, by reason.
    pub skipped: BTreeMap<String, u64>,
    /// The shards, in time order.
    pub shards: Vec<ShardInfo>,
    /// The samples, in time order.
    pub samples: Vec<SampleRef>,
}

/// Which samples of a recording belong to which split (half-open index ranges into its
/// samples).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecordingSplit {
    /// Training samples.
    pub train: (usize, usize),
    /// Validation samples.
    pub val: (usize, usize),
    /// Test samples.
    pub test: (usize, usize),
}

impl RecordingSplit {
    /// The range of a split.
    pub fn range(&self, split: Split) -> (usize, usize) {
        match split {
            Split::Train => self.train,
            Split::Val => self.val,
            Split::Test => self.test,
        }
    }
}

/// The settings a snapshot was built with (part of its identity).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BuildSettings {
    /// Sensor / X-Racer preset (`cpu` or `paper`).
    pub preset: String,
    /// Minimum travel between samples, metres.
    pub min_travel_m: f64,
    /// Label window before the sample, s.
    pub window_past_s: f64,
    /// Label window after the sample, s.
    pub window_future_s: f64,
    /// Traversability confidence threshold of Algorithm 1.
    pub confidence_threshold: f32,
    /// Label grid rows.
    pub rows: usize,
    /// Label grid columns.
    pub cols: usize,
    /// Label cell size, metres.
    pub resolution_m: f64,
    /// Samples per shard.
    pub shard_samples: usize,
    /// Histogram bins of the loss weights.
    pub weight_bins: usize,
    /// Only frames with a simulator truth map were sampled.
    pub truth_only: bool,
    /// The labels were made with the transient-obstacle filter (`HindsightConfig`'s
    /// `transient_filter`). Left out of the JSON when off, so that the ids of snapshots built
    /// without it stay what they were, and read as off from manifests that predate it.
    #[serde(default, skip_serializing_if = "is_false")]
    pub transient_filter: bool,
}

/// Serde helper: leaves a false flag out of a manifest.
fn is_false(v: &bool) -> bool {
    !*v
}

/// A snapshot's manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`FORMAT`].
    pub format: String,
    /// Build settings.
    pub settings: BuildSettings,
    /// The split rule (`trajectory`, or `world` with the held-out worlds).
    pub split_rule: String,
    /// Held-out test worlds (split rule `world`).
    pub test_worlds: Vec<String>,
    /// The snapshot this one extends, if any.
    pub parent: Option<String>,
    /// The recordings, in the order given.
    pub recordings: Vec<RecordingEntry>,
    /// Per recording, its samples' splits.
    pub splits: Vec<RecordingSplit>,
    /// Loss weights over the training split (paper Section III-E).
    pub loss_weights: LossWeights,
}

impl Manifest {
    /// The content hash that names the snapshot: SHA-256 of the manifest's canonical JSON
    /// (fields in declaration order, maps sorted).
    pub fn id(&self) -> Result<String, DatasetError> {
        let bytes = serde_json::to_vec(self)
            .map_err(|e| DatasetError::Config(format!("manifest does not serialise: {e}")))?;
        Ok(sha256_hex(&bytes))
    }

    /// Samples in a split.
    pub fn count(&self, split: Split) -> usize {
        self.splits
            .iter()
            .map(|s| {
                let (a, b) = s.range(split);
                b - a
            })
            .sum()
    }

    /// Distinct shards referenced.
    pub fn shard_hashes(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self
            .recordings
            .iter()
            .flat_map(|r| r.shards.iter().map(|s| s.hash.as_str()))
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }
}

fn snapshots_dir(root: &Path) -> PathBuf {
    root.join("snapshots")
}

/// Writes a manifest as `snapshots/<id>.json` (read-only once written; an existing snapshot with
/// the id is left as it is, since equal ids mean equal content). Returns the id.
pub fn store(root: &Path, manifest: &Manifest) -> Result<String, DatasetError> {
    let id = manifest.id()?;
    let dir = snapshots_dir(root);
    std::fs::create_dir_all(&dir).map_err(DatasetError::io(&dir))?;
    let path = dir.join(format!("{id}.json"));
    if path.is_file() {
        return Ok(id);
    }
    let json = serde_json::to_vec_pretty(manifest)
        .map_err(|e| DatasetError::Config(format!("manifest does not serialise: {e}")))?;
    super::write_durably(&path, &json, true)?;
    Ok(id)
}

/// The ids of every snapshot in a store, sorted.
pub fn list(root: &Path) -> Result<Vec<String>, DatasetError> {
    let dir = snapshots_dir(root);
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut ids = Vec::new();
    for e in std::fs::read_dir(&dir).map_err(DatasetError::io(&dir))? {
        let e = e.map_err(DatasetError::io(&dir))?;
        let name = e.file_name().to_string_lossy().to_string();
        if let Some(id) = name.strip_suffix(".json")
            && !id.starts_with('.')
        {
            ids.push(id.to_string());
        }
    }
    ids.sort();
    Ok(ids)
}

/// An opened snapshot.
pub struct Snapshot {
    root: PathBuf,
    id: String,
    manifest: Manifest,
}

impl Snapshot {
    /// Opens a snapshot by id or unique id prefix, and checks that the manifest still hashes to
    /// its id.
    pub fn open(root: &Path, id: &str) -> Result<Self, DatasetError> {
        let matches: Vec<String> = list(root)?
            .into_iter()
            .filter(|s| s.starts_with(id))
            .collect();
        let unknown = || DatasetError::UnknownSnapshot {
            root: root.to_path_buf(),
            id: id.to_string(),
        };
        let full = match matches.as_slice() {
            [one] => one.clone(),
            [] => return Err(unknown()),
            _ => {
                return Err(DatasetError::Config(format!(
                    "snapshot prefix `{id}` is ambiguous ({} matches); give more characters",
                    matches.len()
                )));
            }
        };
        let path = snapshots_dir(root).join(format!("{full}.json"));
        let bytes = std::fs::read(&path).map_err(DatasetError::io(&path))?;
        let manifest: Manifest = serde_json::from_slice(&bytes)
            .map_err(|e| DatasetError::format(&path, format!("not a snapshot manifest: {e}")))?;
        if manifest.format != FORMAT {
            return Err(DatasetError::format(
                &path,
                format!("format `{}`, this build reads `{FORMAT}`", manifest.format),
            ));
        }
        let actual = manifest.id()?;
        if actual != full {
            return Err(DatasetError::format(
                &path,
                format!("manifest hashes to {actual}: it was modified after it was written"),
            ));
        }
        Ok(Self {
            root: root.to_path_buf(),
            id: full,
            manifest,
        })
    }

    /// The snapshot id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The dataset store.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The sample references of a split, in recording and time order.
    pub fn refs(&self, split: Split) -> Vec<(usize, SampleRef)> {
        let mut out = Vec::new();
        for (r, (rec, s)) in self
            .manifest
            .recordings
            .iter()
            .zip(&self.manifest.splits)
            .enumerate()
        {
            let (a, b) = s.range(split);
            out.extend(
                rec.samples[a..b.min(rec.samples.len())]
                    .iter()
                    .map(|x| (r, *x)),
            );
        }
        out
    }

    /// The samples of a split, decoded one shard at a time (each shard checked against its
    /// hash when first read).
    pub fn samples(
        &self,
        split: Split,
    ) -> impl Iterator<Item = Result<SampleData, DatasetError>> + '_ {
        let refs = self.refs(split);
        let mut current: Option<(String, Shard)> = None;
        refs.into_iter().map(move |(r, s)| {
            let rec = &self.manifest.recordings[r];
            let info = rec.shards.get(s.shard).ok_or_else(|| {
                DatasetError::Config(format!(
                    "snapshot {}: recording {} refers to shard {} of {}",
                    self.id,
                    rec.name,
                    s.shard,
                    rec.shards.len()
                ))
            })?;
            if current.as_ref().is_none_or(|(h, _)| *h != info.hash) {
                current = Some((info.hash.clone(), Shard::open(&self.root, &info.hash)?));
            }
            match &current {
                Some((_, shard)) => shard.sample(s.index),
                None => Err(DatasetError::Config("shard not loaded".into())),
            }
        })
    }

    /// Checks every shard file against its hash; returns the shard count.
    pub fn verify(&self) -> Result<usize, DatasetError> {
        let hashes = self.manifest.shard_hashes();
        for h in &hashes {
            Shard::open(&self.root, h)?;
        }
        Ok(hashes.len())
    }
}

/// The per-recording cache: a recording already built with the same settings is not rebuilt,
/// its entry (and so its shards) is shared.
pub fn cache_path(root: &Path, key: &str) -> PathBuf {
    root.join("recordings").join(format!("{key}.json"))
}

/// Looks a recording up in the cache; an entry whose shards are no longer all present is
/// ignored (it will be rebuilt).
pub fn cached_entry(root: &Path, key: &str) -> Option<RecordingEntry> {
    let bytes = std::fs::read(cache_path(root, key)).ok()?;
    let entry: RecordingEntry = serde_json::from_slice(&bytes).ok()?;
    entry
        .shards
        .iter()
        .all(|s| super::shard::shard_path(root, &s.hash).is_file())
        .then_some(entry)
}

/// Stores a recording's entry in the cache.
pub fn store_entry(root: &Path, key: &str, entry: &RecordingEntry) -> Result<(), DatasetError> {
    let path = cache_path(root, key);
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(DatasetError::io(dir))?;
    }
    let json = serde_json::to_vec_pretty(entry)
        .map_err(|e| DatasetError::Config(format!("entry does not serialise: {e}")))?;
    super::write_durably(&path, &json, false)
}
