//! A model's maps over a dataset split: scored with the shared metrics (`hindsight::eval`, the
//! paper's Section IV measures) or written as a prediction set that `rr-eval` reads as a map
//! source next to X-Racer and the labels.

use std::path::Path;

use gridmap::LayerKind;
use hindsight::dataset::shard::SampleData;
use hindsight::dataset::snapshot::{Snapshot, Split};
use hindsight::eval::{EvalConfig, EvalReport, Evaluation};
use indicatif::{ProgressBar, ProgressStyle};
use roadrunner::model::RoadRunnerNet;
use tch::{Device, Kind, Tensor};

use crate::data::{DataError, camera_names, frame_from_sample};

/// The source name a model's layers get in evaluations.
pub const SOURCE_ROADRUNNER: &str = "roadrunner";

/// Why scoring or predicting failed.
#[derive(Debug, thiserror::Error)]
pub enum ValidationError {
    /// A sample could not be read or converted.
    #[error(transparent)]
    Data(#[from] DataError),
    /// The dataset failed.
    #[error(transparent)]
    Dataset(#[from] hindsight::dataset::DatasetError),
    /// The network failed.
    #[error(transparent)]
    Model(#[from] roadrunner::model::ModelError),
    /// The evaluation failed.
    #[error(transparent)]
    Eval(#[from] hindsight::eval::EvalError),
    /// The prediction set could not be written.
    #[error(transparent)]
    PredictionSet(#[from] hindsight::eval::PredictionSetError),
    /// A map layer could not be added.
    #[error("prediction layer: {0}")]
    Grid(#[from] gridmap::GridError),
    /// The split has no samples.
    #[error("snapshot {snapshot}: split {split} has no samples")]
    Empty {
        /// Snapshot id.
        snapshot: String,
        /// Split name.
        split: String,
    },
    /// libtorch reported an error.
    #[error("prediction: libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Predicted maps of one sample, on the sample's grid.
#[derive(Debug, Clone)]
pub struct SamplePrediction {
    /// The sample's time.
    pub stamp_ns: u64,
    /// Elevation, metres.
    pub elevation: Vec<f32>,
    /// Traversability in [0, 1].
    pub traversability: Vec<f32>,
    /// Cameras without an image.
    pub missing_cameras: Vec<String>,
}

/// Runs the network (inference mode, median filter on) over up to `cap` evenly spaced samples of
/// `split`, calling `each` with every sample and its prediction.
pub fn for_each_prediction(
    net: &RoadRunnerNet,
    snapshot: &Snapshot,
    split: Split,
    cap: Option<usize>,
    progress: bool,
    mut each: impl FnMut(&SampleData, &SamplePrediction) -> Result<(), ValidationError>,
) -> Result<usize, ValidationError> {
    let total = snapshot.manifest().count(split);
    if total == 0 {
        return Err(ValidationError::Empty {
            snapshot: snapshot.id().to_string(),
            split: split.name().to_string(),
        });
    }
    let keep = keep_mask(total, cap);
    let n_keep = keep.iter().filter(|k| **k).count();
    let bar = if progress {
        let b = ProgressBar::new(n_keep as u64);
        b.set_style(
            ProgressStyle::with_template(
                "{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} samples {per_sec}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b.set_prefix(format!("predict {}", split.name()));
        b
    } else {
        ProgressBar::hidden()
    };
    // Shards store the cameras in their own order (the recording's sorted topic names), so the
    // names come from each recording's shard header, never from the model's list.
    let refs = snapshot.refs(split);
    let mut names: Vec<Option<Vec<String>>> = vec![None; snapshot.manifest().recordings.len()];
    let mut done = 0;
    for (i, sample) in snapshot.samples(split).enumerate() {
        if !keep.get(i).copied().unwrap_or(false) {
            continue;
        }
        let sample = sample?;
        let recording = refs.get(i).map(|(r, _)| *r).unwrap_or(0);
        if names.get(recording).is_some_and(|n| n.is_none()) {
            names[recording] = Some(camera_names(snapshot, recording)?.unwrap_or_default());
        }
        let cameras = names
            .get(recording)
            .and_then(|n| n.clone())
            .unwrap_or_default();
        let frame = frame_from_sample(&sample, &cameras)?;
        let (input, mut flags) = net.prepare(std::slice::from_ref(&frame))?;
        let (out, _) = net.predict(&input)?;
        let pred = SamplePrediction {
            stamp_ns: sample.stamp_ns,
            elevation: to_vec(&out.elevation)?,
            traversability: to_vec(&out.traversability)?,
            missing_cameras: flags.pop().map(|f| f.missing_cameras).unwrap_or_default(),
        };
        each(&sample, &pred)?;
        done += 1;
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(done)
}

fn keep_mask(total: usize, cap: Option<usize>) -> Vec<bool> {
    let cap = cap.unwrap_or(total).min(total);
    let mut keep = vec![false; total];
    if cap == 0 {
        return keep;
    }
    for k in 0..cap {
        // Evenly spaced, the first and (for cap > 1) the last included.
        let i = if cap == 1 {
            0
        } else {
            k * (total - 1) / (cap - 1)
        };
        keep[i] = true;
    }
    keep
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>, ValidationError> {
    let flat = t
        .f_to_device(Device::Cpu)?
        .f_to_kind(Kind::Float)?
        .f_reshape([-1])?;
    Ok(Vec::<f32>::try_from(&flat)?)
}

/// The sample's evaluation maps with the prediction added as `roadrunner/*`.
pub fn with_prediction(
    sample: &SampleData,
    pred: &SamplePrediction,
    source: &str,
) -> Result<gridmap::GridMap, ValidationError> {
    let mut map = sample.evaluation_maps();
    map.add_layer_data(
        &format!("{source}/elevation"),
        LayerKind::Height,
        pred.elevation.clone(),
    )?;
    map.add_layer_data(
        &format!("{source}/traversability"),
        LayerKind::Scalar,
        pred.traversability.clone(),
    )?;
    Ok(map)
}

/// Scores the network against the hindsight labels on `split`, next to X-Racer (nearest
/// filled, as the paper scores it). Returns the report and the samples scored.
pub fn validate(
    net: &RoadRunnerNet,
    snapshot: &Snapshot,
    split: Split,
    cap: Option<usize>,
    progress: bool,
) -> Result<(EvalReport, usize), ValidationError> {
    let config = EvalConfig::new(
        "hindsight",
        vec![SOURCE_ROADRUNNER.to_string(), "xracer".to_string()],
    );
    let mut eval = Evaluation::new(config)?;
    let n = for_each_prediction(net, snapshot, split, cap, progress, |s, p| {
        eval.add_sample(&with_prediction(s, p, SOURCE_ROADRUNNER)?)?;
        Ok(())
    })?;
    Ok((eval.report(), n))
}

/// Writes a prediction set: one safetensors file with `stamp_ns` [K] (I64), `elevation` and
/// `traversability` [K, H, W] (F32), and metadata naming the artifact (weights SHA-256), the
/// snapshot and the split, so that `rr-eval` can refuse a set made for other data.
pub fn write_predictions(
    net: &RoadRunnerNet,
    model_sha256: &str,
    snapshot: &Snapshot,
    split: Split,
    out: &Path,
    progress: bool,
) -> Result<usize, ValidationError> {
    let mut stamps = Vec::new();
    let mut elev = Vec::new();
    let mut trav = Vec::new();
    let n = for_each_prediction(net, snapshot, split, None, progress, |s, p| {
        stamps.push(s.stamp_ns as i64);
        elev.extend_from_slice(&p.elevation);
        trav.extend_from_slice(&p.traversability);
        Ok(())
    })?;
    let (h, w) = (net.config().grid_rows, net.config().grid_cols);
    let k = stamps.len() as i64;
    let meta = serde_json::json!({
        "format": hindsight::eval::PREDICTIONS_FORMAT,
        "model_sha256": model_sha256,
        "snapshot": snapshot.id(),
        "split": split.name(),
        "rows": h,
        "cols": w,
    });
    let tensors = [
        ("stamp_ns", Tensor::from_slice(&stamps)),
        ("elevation", Tensor::from_slice(&elev).view([k, h, w])),
        ("traversability", Tensor::from_slice(&trav).view([k, h, w])),
    ];
    hindsight::eval::write_prediction_set(out, &meta, &tensors_to_raw(&tensors)?)?;
    Ok(n)
}

fn tensors_to_raw(
    tensors: &[(&str, Tensor)],
) -> Result<Vec<(String, hindsight::eval::RawTensor)>, ValidationError> {
    let mut out = Vec::new();
    for (name, t) in tensors {
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        let raw = match t.kind() {
            Kind::Int64 => hindsight::eval::RawTensor::I64 {
                shape,
                data: Vec::<i64>::try_from(&t.reshape([-1]))?,
            },
            _ => hindsight::eval::RawTensor::F32 {
                shape,
                data: Vec::<f32>::try_from(&t.to_kind(Kind::Float).reshape([-1]))?,
            },
        };
        out.push((name.to_string(), raw));
    }
    Ok(out)
}
