//! Dataset samples (`hindsight/DATASET.md`) as network input frames and loss targets (paper
//! Section III-E), and the weighted loss itself.
//!
//! - [`frame_from_sample`]: a sample's JPEGs, calibration, points and prior as a [`Frame`].
//! - [`targets_from_sample`]: the `hindsight/*` labels with their histogram weights.
//! - [`stack_targets`], [`weighted_mse`]: the targets as tensors, the per-layer loss.
//! - [`check_sample`]: whether a sample fits the model config, with what to do when not.
//! - [`SampleSet`]: a split of a snapshot decoded into memory.

use gridmap::GridError;
use hindsight::dataset::shard::{CameraSample, SampleData, Shard};
use hindsight::dataset::snapshot::{Snapshot, Split};
use hindsight::dataset::{DatasetError, LossWeights, WeightHistogram};
use roadrunner::config::ModelConfig;
use roadrunner::frame::{CameraInput, Frame, JpegError, RgbImage};
use tch::{Device, Tensor};

/// The label layers the targets come from (paper Algorithm 1's output).
pub const LABEL_ELEVATION: &str = "hindsight/elevation";
/// The traversability label layer.
pub const LABEL_TRAVERSABILITY: &str = "hindsight/traversability";
/// The label's reliability layer (the window's maximum reliability, paper Algorithm 1).
pub const LABEL_RELIABILITY: &str = "hindsight/reliability";
/// The normalised prior-elevation input layer (paper Section III-D).
pub const PRIOR_ELEVATION: &str = "prior/elevation";

/// Why a sample could not become network input or training targets.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// Reading the snapshot or a shard failed.
    #[error("dataset: {0}")]
    Dataset(#[from] DatasetError),
    /// A camera's JPEG does not decode.
    #[error(
        "sample {stamp_ns}: camera `{camera}`: the JPEG does not decode ({source}); the shard holds a damaged image: rebuild the snapshot from the drive's recording"
    )]
    Jpeg {
        /// Sample time, ns.
        stamp_ns: u64,
        /// Camera name.
        camera: String,
        /// What the decoder reported.
        #[source]
        source: jpeg_decoder::Error,
    },
    /// A camera's JPEG decodes, but not to an image the network takes.
    #[error("sample {stamp_ns}: camera `{camera}`: {reason}")]
    Image {
        /// Sample time, ns.
        stamp_ns: u64,
        /// Camera name.
        camera: String,
        /// What is wrong, and what to do.
        reason: String,
    },
    /// A sample lacks a map layer.
    #[error(
        "sample {stamp_ns}: {source}; the shard is not an rr-dataset/1 sample: rebuild the snapshot"
    )]
    Layer {
        /// Sample time, ns.
        stamp_ns: u64,
        /// The map's complaint (names the layer and the layers present).
        #[source]
        source: GridError,
    },
    /// A sample is inconsistent in itself (camera names against camera images, label sizes).
    #[error("sample {stamp_ns}: {reason}")]
    Sample {
        /// Sample time, ns.
        stamp_ns: u64,
        /// What is wrong, and what to do.
        reason: String,
    },
    /// A sample (or snapshot) does not fit the model config.
    #[error("sample {stamp_ns} does not fit the model config `{preset}`: {reason}")]
    Mismatch {
        /// Sample time, ns (0 for a whole snapshot).
        stamp_ns: u64,
        /// The model config's preset name.
        preset: String,
        /// What differs, and what to do.
        reason: String,
    },
    /// The snapshot's loss-weight histograms cannot weight a label.
    #[error(
        "loss weights ({layer}): {reason}; the snapshot manifest is damaged or from another build: rebuild the snapshot"
    )]
    Weights {
        /// Which histogram.
        layer: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// Target options out of range.
    #[error("target options: {0}")]
    Options(String),
    /// A snapshot's manifest does not hold what was asked.
    #[error("snapshot {snapshot}: {reason}")]
    Snapshot {
        /// Snapshot id.
        snapshot: String,
        /// What is wrong, and what to do.
        reason: String,
    },
    /// Tensors of different shapes, or targets of different grids.
    #[error("{0}")]
    Shape(String),
    /// One sample of a snapshot failed; says where it lies.
    #[error(
        "snapshot {snapshot}, recording `{recording}` (#{recording_index}), sample {index}: {source}"
    )]
    InSample {
        /// Snapshot id.
        snapshot: String,
        /// Recording file name.
        recording: String,
        /// Index of the recording in the manifest.
        recording_index: usize,
        /// Index of the sample in its recording.
        index: usize,
        /// What failed.
        #[source]
        source: Box<DataError>,
    },
    /// libtorch reported an error.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

fn layer<'a>(sample: &'a SampleData, name: &str) -> Result<&'a [f32], DataError> {
    sample.maps.layer(name).map_err(|source| DataError::Layer {
        stamp_ns: sample.stamp_ns,
        source,
    })
}

fn mat3(m: &[f32; 9]) -> [[f64; 3]; 3] {
    std::array::from_fn(|r| std::array::from_fn(|c| f64::from(m[r * 3 + c])))
}

fn mat4(m: &[f32; 16]) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| f64::from(m[r * 4 + c])))
}

/// Decodes one camera's JPEG into interleaved RGB8, checking it against the size the sample
/// records (before decoding, so a damaged header cannot make the decoder allocate a huge image).
fn decode_camera(stamp_ns: u64, name: &str, cam: &CameraSample) -> Result<RgbImage, DataError> {
    RgbImage::from_jpeg(&cam.jpeg, Some(cam.size)).map_err(|e| match e {
        JpegError::Decode(source) => DataError::Jpeg {
            stamp_ns,
            camera: name.to_string(),
            source,
        },
        JpegError::Unsupported(reason) => DataError::Image {
            stamp_ns,
            camera: name.to_string(),
            reason: format!(
                "{reason}; rebuild the snapshot (or record the cameras as 8-bit RGB JPEGs)"
            ),
        },
    })
}

/// A name for every camera image: the names come from the shard header, the images from its
/// tensors, and a mismatch means the two disagree.
fn check_camera_count(sample: &SampleData, camera_names: &[String]) -> Result<(), DataError> {
    if camera_names.len() == sample.cameras.len() {
        return Ok(());
    }
    Err(DataError::Sample {
        stamp_ns: sample.stamp_ns,
        reason: format!(
            "{} camera images but {} camera names ({}); the shard is inconsistent: rebuild the snapshot",
            sample.cameras.len(),
            camera_names.len(),
            camera_names.join(", ")
        ),
    })
}

/// Decodes a sample into the network's input frame: the JPEGs as RGB8 images named by
/// `camera_names` (the shard's camera order), intrinsics and camera poses as `f64`, the points
/// (already in the sample frame, which is the gravity-aligned base frame) and the normalised
/// prior elevation with unknown cells NaN.
pub fn frame_from_sample(sample: &SampleData, camera_names: &[String]) -> Result<Frame, DataError> {
    check_camera_count(sample, camera_names)?;
    let cameras = camera_names
        .iter()
        .zip(&sample.cameras)
        .map(|(name, cam)| {
            Ok(CameraInput {
                name: name.clone(),
                image: Some(decode_camera(sample.stamp_ns, name, cam)?),
                intrinsics: mat3(&cam.intrinsics),
                // The sample frame is the gravity-aligned base frame at the sample time, and the
                // stored pose is already the one at the image's own time: what the network wants.
                camera_to_base: mat4(&cam.camera_to_sample),
            })
        })
        .collect::<Result<Vec<_>, DataError>>()?;
    // Unknown cells stay NaN: the network fills them from the nearest known cell
    // (`roadrunner::model::dense_prior`, paper Section III-D).
    let prior = layer(sample, PRIOR_ELEVATION)?.to_vec();
    Ok(Frame {
        stamp_ns: sample.stamp_ns,
        cameras,
        points: sample.points.clone(),
        prior_elevation: Some(prior),
    })
}

/// The training targets of one sample on the model grid (row-major, rows along +y).
#[derive(Debug, Clone, PartialEq)]
pub struct Targets {
    /// Label elevation, metres relative to the sample frame; 0 where unlabelled.
    pub elevation: Vec<f32>,
    /// Label traversability (risk) in [0, 1]; 0 where unlabelled.
    pub traversability: Vec<f32>,
    /// Loss weight per cell of the elevation; 0 where the cell has no label.
    pub elevation_weight: Vec<f32>,
    /// Loss weight per cell of the traversability; 0 where the cell has no label.
    pub traversability_weight: Vec<f32>,
    /// Grid rows.
    pub rows: usize,
    /// Grid columns.
    pub cols: usize,
}

impl Targets {
    /// Cells with an elevation label (weight > 0).
    pub fn elevation_cells(&self) -> usize {
        self.elevation_weight.iter().filter(|w| **w > 0.0).count()
    }

    /// Cells with a traversability label (weight > 0).
    pub fn traversability_cells(&self) -> usize {
        self.traversability_weight
            .iter()
            .filter(|w| **w > 0.0)
            .count()
    }
}

/// How targets are weighted.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetOptions {
    /// Histogram loss weights (paper Section III-E); off: every labelled cell weighs 1 (Table
    /// IV's "no loss weighting").
    pub weighting: bool,
    /// Elevation normalisation factor used to bin the elevation label; must be the one the
    /// snapshot's histogram was made with (`hindsight::dataset::ELEVATION_SCALE`, 0.05).
    pub elevation_scale: f64,
    /// A traversability label supervises only where its reliability is at least this: below
    /// Algorithm 1's confidence threshold no measurement was accepted and the label holds the
    /// fusion's default (traversable, 0), not an observation. Use the snapshot's
    /// `confidence_threshold`.
    pub traversability_min_reliability: f32,
}

impl Default for TargetOptions {
    fn default() -> Self {
        TargetOptions {
            weighting: true,
            // The paper's factor, as `ModelConfig::elevation_scale` and the dataset's histogram.
            elevation_scale: 0.05,
            traversability_min_reliability: hindsight::HindsightConfig::paper()
                .confidence_threshold,
        }
    }
}

impl TargetOptions {
    /// The options a model config asks for (its loss-weighting ablation switch and scale) on a
    /// snapshot whose labels were fused with `confidence_threshold`.
    pub fn from_config(cfg: &ModelConfig, confidence_threshold: f32) -> Self {
        TargetOptions {
            weighting: cfg.ablation.loss_weighting,
            elevation_scale: cfg.elevation_scale,
            traversability_min_reliability: confidence_threshold,
        }
    }
}

/// Checks that a histogram can weight values: without this a manifest with no bins would make
/// `bin_of` index out of range.
fn check_histogram(layer: &'static str, h: &WeightHistogram) -> Result<(), DataError> {
    let bad = |reason: String| Err(DataError::Weights { layer, reason });
    if h.weights.is_empty() || h.weights.len() != h.counts.len() {
        return bad(format!(
            "{} weights for {} bins",
            h.weights.len(),
            h.counts.len()
        ));
    }
    if !(h.min.is_finite() && h.max.is_finite() && h.max > h.min) {
        return bad(format!("range [{}, {}]", h.min, h.max));
    }
    if let Some(w) = h.weights.iter().find(|w| !(w.is_finite() && **w > 0.0)) {
        return bad(format!("weight {w}; weights must be finite and positive"));
    }
    Ok(())
}

fn histogram_weight(h: &WeightHistogram, v: f64) -> f32 {
    // `check_histogram` has run and `v` is finite, so a bin exists; 1 is the neutral fallback.
    h.bin_of(v)
        .and_then(|b| h.weights.get(b))
        .map_or(1.0, |w| *w as f32)
}

/// The training targets of a sample from its `hindsight/*` label layers (paper Section III-E):
/// a cell is valid for a layer when its label is finite (for traversability also its label
/// reliability at least `traversability_min_reliability`); its weight is the snapshot histogram's
/// weight of the label's bin (elevation binned by `clip(scale · e, −1, 1)`), or 1 with weighting
/// off. Invalid cells get target 0 and weight 0, so the output holds no NaN.
pub fn targets_from_sample(
    sample: &SampleData,
    weights: &LossWeights,
    options: &TargetOptions,
) -> Result<Targets, DataError> {
    if !(options.elevation_scale.is_finite() && options.elevation_scale > 0.0) {
        return Err(DataError::Options(format!(
            "elevation_scale {} must be finite and positive (the paper's is 0.05)",
            options.elevation_scale
        )));
    }
    if options.weighting {
        check_histogram("elevation", &weights.elevation)?;
        check_histogram("traversability", &weights.traversability)?;
    }
    let g = sample.maps.geometry();
    let (rows, cols) = (g.rows(), g.cols());
    let elevation = layer(sample, LABEL_ELEVATION)?;
    let traversability = layer(sample, LABEL_TRAVERSABILITY)?;
    let reliability = layer(sample, LABEL_RELIABILITY)?;
    let cells = rows * cols;
    let n = cells
        .min(elevation.len())
        .min(traversability.len())
        .min(reliability.len());
    if n != cells {
        return Err(DataError::Sample {
            stamp_ns: sample.stamp_ns,
            reason: format!(
                "label layers hold {}, {} and {} values, the {rows} x {cols} grid needs {cells}; rebuild the snapshot",
                elevation.len(),
                traversability.len(),
                reliability.len()
            ),
        });
    }
    let mut t = Targets {
        elevation: vec![0.0; cells],
        traversability: vec![0.0; cells],
        elevation_weight: vec![0.0; cells],
        traversability_weight: vec![0.0; cells],
        rows,
        cols,
    };
    for i in 0..cells {
        let e = elevation[i];
        if e.is_finite() {
            t.elevation[i] = e;
            t.elevation_weight[i] = if options.weighting {
                // The histogram is over the normalised elevation (paper Section III-D), computed
                // in f32 exactly as the dataset builder did, so a label on a bin edge falls in
                // the bin it was counted in.
                let normalised = (e * options.elevation_scale as f32).clamp(-1.0, 1.0);
                histogram_weight(&weights.elevation, f64::from(normalised))
            } else {
                1.0
            };
        }
        let r = traversability[i];
        // NaN reliability compares false: no supervision.
        if r.is_finite() && reliability[i] >= options.traversability_min_reliability {
            t.traversability[i] = r;
            t.traversability_weight[i] = if options.weighting {
                histogram_weight(&weights.traversability, f64::from(r))
            } else {
                1.0
            };
        }
    }
    Ok(t)
}

/// A batch of targets as float tensors `B x 1 x rows x cols`.
#[derive(Debug)]
pub struct TargetBatch {
    /// Label elevation, metres.
    pub elevation: Tensor,
    /// Label traversability.
    pub traversability: Tensor,
    /// Elevation loss weights (0: no label).
    pub elevation_weight: Tensor,
    /// Traversability loss weights (0: no label).
    pub traversability_weight: Tensor,
}

/// Stacks targets into `B x 1 x rows x cols` float tensors on `device`; every target must be on
/// the same grid.
pub fn stack_targets(targets: &[&Targets], device: Device) -> Result<TargetBatch, DataError> {
    let Some(first) = targets.first() else {
        return Err(DataError::Shape(
            "stack_targets: no targets to stack; give at least one sample per batch".into(),
        ));
    };
    let (rows, cols) = (first.rows, first.cols);
    let cells = rows * cols;
    for (i, t) in targets.iter().enumerate() {
        let lens = [
            t.elevation.len(),
            t.traversability.len(),
            t.elevation_weight.len(),
            t.traversability_weight.len(),
        ];
        if (t.rows, t.cols) != (rows, cols) || lens.iter().any(|&l| l != cells) {
            return Err(DataError::Shape(format!(
                "stack_targets: target {i} is {} x {} with layers of {lens:?} values, target 0 is {rows} x {cols} ({cells} values); a batch needs samples of one grid",
                t.rows, t.cols
            )));
        }
    }
    let shape = [targets.len() as i64, 1, rows as i64, cols as i64];
    let stack = |get: fn(&Targets) -> &[f32]| -> Result<Tensor, DataError> {
        let mut all = Vec::with_capacity(cells * targets.len());
        for t in targets {
            all.extend_from_slice(get(t));
        }
        Ok(Tensor::f_from_slice(&all)?
            .f_view(shape)?
            .f_to_device(device)?)
    };
    Ok(TargetBatch {
        elevation: stack(|t| &t.elevation)?,
        traversability: stack(|t| &t.traversability)?,
        elevation_weight: stack(|t| &t.elevation_weight)?,
        traversability_weight: stack(|t| &t.traversability_weight)?,
    })
}

/// The weighted MSE of paper Section III-E for one layer:
/// `Σ w · (pred − target)² / max(|G|, 1)`, with `G` the valid cells (`w > 0`). The paper divides
/// by the number of valid cells, not by the sum of weights. Differentiable in `pred`; cells with
/// weight 0 contribute nothing, not even a NaN gradient where `pred` is NaN there.
pub fn weighted_mse(pred: &Tensor, target: &Tensor, weight: &Tensor) -> Result<Tensor, DataError> {
    let (ps, ts, ws) = (pred.size(), target.size(), weight.size());
    if ps != ts || ps != ws {
        return Err(DataError::Shape(format!(
            "weighted_mse: prediction {ps:?}, target {ts:?} and weight {ws:?} must have one shape"
        )));
    }
    let (kind, device) = (pred.kind(), pred.device());
    let target = target.f_detach()?.f_to_device(device)?.f_to_kind(kind)?;
    let weight = weight.f_detach()?.f_to_device(device)?.f_to_kind(kind)?;
    let valid = weight.f_gt(0.0)?;
    // Invalid cells take the target's value, so their residual and gradient are exactly 0.
    let pred = pred.f_where_self(&valid, &target)?;
    let sum = pred
        .f_sub(&target)?
        .f_square()?
        .f_mul(&weight)?
        .f_sum(kind)?;
    let count = valid.f_sum(kind)?.f_clamp_min(1.0)?;
    Ok(sum.f_div(&count)?)
}

/// The preset whose grid a sample's grid is, for the "what to do" of a mismatch.
fn preset_of_grid(rows: usize, cols: usize, resolution: f64) -> Option<&'static str> {
    ["cpu", "paper"].into_iter().find(|name| {
        ModelConfig::preset(name).is_ok_and(|c| {
            (c.grid_rows, c.grid_cols) == (rows as i64, cols as i64)
                && (c.resolution_m - resolution).abs() < 1e-9
        })
    })
}

/// Checks that a sample fits the model config: the same grid (rows, columns, cell size), every
/// camera of the config present by name and no other, and images of the config's size.
pub fn check_sample(
    sample: &SampleData,
    camera_names: &[String],
    cfg: &ModelConfig,
) -> Result<(), DataError> {
    let mismatch = |reason: String| DataError::Mismatch {
        stamp_ns: sample.stamp_ns,
        preset: cfg.preset.clone(),
        reason,
    };
    let g = sample.maps.geometry();
    let (rows, cols, res) = (g.rows(), g.cols(), g.resolution());
    if (rows as i64, cols as i64) != (cfg.grid_rows, cfg.grid_cols)
        || (res - cfg.resolution_m).abs() > 1e-9
    {
        let train_with = preset_of_grid(rows, cols, res)
            .map_or(String::new(), |p| format!(" or train with --preset {p}"));
        return Err(mismatch(format!(
            "the sample grid is {rows} x {cols} cells of {res} m, the model's {} x {} of {} m: build the dataset with --preset {}{train_with}",
            cfg.grid_rows, cfg.grid_cols, cfg.resolution_m, cfg.preset
        )));
    }
    check_camera_count(sample, camera_names)?;
    let have = camera_names.join(", ");
    let want = cfg.cameras.join(", ");
    if let Some(missing) = cfg.cameras.iter().find(|c| !camera_names.contains(c)) {
        return Err(mismatch(format!(
            "camera `{missing}` of the model is not in the sample (it has [{have}], the model takes [{want}]): record drives with the model's cameras, or train a model configured with the dataset's cameras"
        )));
    }
    if camera_names.len() != cfg.cameras.len() {
        return Err(mismatch(format!(
            "the sample has {} cameras [{have}], the model takes {} [{want}]: train a model configured with the dataset's cameras",
            camera_names.len(),
            cfg.cameras.len()
        )));
    }
    let want_size = [cfg.image_width, cfg.image_height];
    for (name, cam) in camera_names.iter().zip(&sample.cameras) {
        if cam.size.map(i64::from) != want_size {
            return Err(mismatch(format!(
                "camera `{name}` images are {} x {}, the model takes {} x {}: record the drives with the simulator's --preset {} or train with the preset the drives were recorded with",
                cam.size[0], cam.size[1], cfg.image_width, cfg.image_height, cfg.preset
            )));
        }
    }
    Ok(())
}

/// The camera names of a recording's samples, in the order of `SampleData::cameras`: the
/// dataset records them in each shard's header (the builder sorts them by name, so this is not
/// the rig order of `ModelConfig::cameras`). `None` for a recording without shards.
pub fn camera_names(
    snapshot: &Snapshot,
    recording: usize,
) -> Result<Option<Vec<String>>, DataError> {
    let Some(rec) = snapshot.manifest().recordings.get(recording) else {
        return Err(DataError::Snapshot {
            snapshot: snapshot.id().to_string(),
            reason: format!(
                "recording {recording} asked, the snapshot has {}",
                snapshot.manifest().recordings.len()
            ),
        });
    };
    let Some(info) = rec.shards.first() else {
        return Ok(None);
    };
    let shard = Shard::open(snapshot.root(), &info.hash)?;
    Ok(Some(shard.header().cameras.clone()))
}

/// Where a loaded sample lies in its snapshot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleKey {
    /// Index of the recording in the manifest.
    pub recording: usize,
    /// Index of the sample in its recording's samples.
    pub index: usize,
    /// Sample time, ns.
    pub stamp_ns: u64,
}

/// One sample decoded for training.
#[derive(Debug, Clone)]
pub struct LoadedSample {
    /// Where it lies.
    pub key: SampleKey,
    /// The network input.
    pub frame: Frame,
    /// The loss targets.
    pub targets: Targets,
}

/// How a [`SampleSet`] is loaded.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LoadOptions {
    /// Target weighting.
    pub targets: TargetOptions,
    /// At most this many samples, evenly spaced over the split (`None`: all).
    pub max_samples: Option<usize>,
}

/// A split of a snapshot decoded into memory.
#[derive(Debug, Clone)]
pub struct SampleSet {
    split: Split,
    samples: Vec<LoadedSample>,
}

/// `m` of `n` indices, evenly spaced, the first one included.
fn evenly_spaced(n: usize, m: Option<usize>) -> Vec<usize> {
    match m {
        Some(m) if m < n => (0..m).map(|i| i * n / m).collect(),
        _ => (0..n).collect(),
    }
}

impl SampleSet {
    /// Loads `split` of a snapshot: every sample checked against `cfg` ([`check_sample`]) and
    /// decoded into its frame and targets, with the snapshot's loss weights. Camera names come
    /// from each shard's header (the dataset records them there, in the shard's camera order).
    pub fn load(
        snapshot: &Snapshot,
        split: Split,
        cfg: &ModelConfig,
        options: &LoadOptions,
    ) -> Result<Self, DataError> {
        Self::load_with_progress(snapshot, split, cfg, options, &mut |_, _| {})
    }

    /// [`SampleSet::load`], calling `progress(done, total)` after each sample (for a progress
    /// bar: decoding thousands of samples takes minutes).
    pub fn load_with_progress(
        snapshot: &Snapshot,
        split: Split,
        cfg: &ModelConfig,
        options: &LoadOptions,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<Self, DataError> {
        let mut samples = Vec::new();
        Self::for_each(snapshot, split, cfg, options, |sample, total| {
            samples.push(sample);
            progress(samples.len(), total);
            Ok::<(), DataError>(())
        })?;
        tracing::debug!(
            snapshot = snapshot.id(),
            split = split.name(),
            samples = samples.len(),
            "loaded samples"
        );
        Ok(Self { split, samples })
    }

    /// Decodes `split` of a snapshot one sample at a time, as [`SampleSet::load`] does, and hands
    /// each to `visit` with the number of samples in all, holding none of them: what a trainer
    /// that keeps only a compact form of each sample needs (a whole decoded split of 30 drives
    /// is larger than this machine's memory). Returns the number of samples visited.
    pub fn for_each<E: From<DataError>>(
        snapshot: &Snapshot,
        split: Split,
        cfg: &ModelConfig,
        options: &LoadOptions,
        mut visit: impl FnMut(LoadedSample, usize) -> Result<(), E>,
    ) -> Result<usize, E> {
        let manifest = snapshot.manifest();
        let s = &manifest.settings;
        // A whole-snapshot mismatch is refused before any shard is read.
        if (s.rows as i64, s.cols as i64) != (cfg.grid_rows, cfg.grid_cols)
            || (s.resolution_m - cfg.resolution_m).abs() > 1e-9
        {
            return Err(E::from(DataError::Snapshot {
                snapshot: snapshot.id().to_string(),
                reason: format!(
                    "built with --preset {} ({} x {} cells of {} m), the model config `{}` has {} x {} of {} m: train with --preset {} or build the dataset with --preset {}",
                    s.preset,
                    s.rows,
                    s.cols,
                    s.resolution_m,
                    cfg.preset,
                    cfg.grid_rows,
                    cfg.grid_cols,
                    cfg.resolution_m,
                    s.preset,
                    cfg.preset
                ),
            }));
        }
        // The split's samples, in recording and time order (as `Snapshot::refs`), with their
        // index inside the recording for the key.
        let mut refs = Vec::new();
        for (r, (rec, sp)) in manifest.recordings.iter().zip(&manifest.splits).enumerate() {
            let (a, b) = sp.range(split);
            for index in a..b.min(rec.samples.len()) {
                refs.push((r, index, rec.samples[index]));
            }
        }
        let chosen = evenly_spaced(refs.len(), options.max_samples);
        let total = chosen.len();
        let mut visited = 0;
        let mut shard: Option<(String, Shard)> = None;
        for i in chosen {
            let (r, index, sref) = refs[i];
            let rec = &manifest.recordings[r];
            let at = |source: DataError| DataError::InSample {
                snapshot: snapshot.id().to_string(),
                recording: rec.name.clone(),
                recording_index: r,
                index,
                source: Box::new(source),
            };
            let Some(info) = rec.shards.get(sref.shard) else {
                return Err(E::from(at(DataError::Sample {
                    stamp_ns: sref.stamp_ns,
                    reason: format!(
                        "the manifest refers to shard {} of {}; the snapshot is damaged: rebuild it",
                        sref.shard,
                        rec.shards.len()
                    ),
                })));
            };
            // Consecutive samples share a shard: open (and hash-check) each one once.
            let open = match shard.take() {
                Some((hash, opened)) if hash == info.hash => (hash, opened),
                _ => (
                    info.hash.clone(),
                    Shard::open(snapshot.root(), &info.hash).map_err(|e| E::from(at(e.into())))?,
                ),
            };
            let current = &shard.insert(open).1;
            let sample = current
                .sample(sref.index)
                .map_err(|e| E::from(at(e.into())))?;
            let names = &current.header().cameras;
            let loaded = (|| {
                check_sample(&sample, names, cfg)?;
                Ok(LoadedSample {
                    key: SampleKey {
                        recording: r,
                        index,
                        stamp_ns: sample.stamp_ns,
                    },
                    frame: frame_from_sample(&sample, names)?,
                    targets: targets_from_sample(
                        &sample,
                        &manifest.loss_weights,
                        &options.targets,
                    )?,
                })
            })()
            .map_err(|e| E::from(at(e)))?;
            visited += 1;
            visit(loaded, total)?;
        }
        Ok(visited)
    }

    /// The split the samples come from.
    pub fn split(&self) -> Split {
        self.split
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether no sample is held.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Sample `i`.
    pub fn get(&self, i: usize) -> Option<&LoadedSample> {
        self.samples.get(i)
    }

    /// Every sample, in recording and time order.
    pub fn iter(&self) -> impl Iterator<Item = &LoadedSample> {
        self.samples.iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evenly_spaced_keeps_the_first_and_spreads_the_rest() {
        assert_eq!(evenly_spaced(10, Some(4)), vec![0, 2, 5, 7]);
        assert_eq!(evenly_spaced(3, Some(5)), vec![0, 1, 2]);
        assert_eq!(evenly_spaced(3, None), vec![0, 1, 2]);
        assert!(evenly_spaced(3, Some(0)).is_empty());
    }
}
