//! Model artifacts: a directory with the weights (`weights.safetensors`, every variable of the
//! network, trunk included, float32) and `manifest.json` (config, training facts, the weights'
//! SHA-256). Loading checks the hash before a single tensor is used, then that every tensor
//! matches the network the manifest's config builds.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tch::Device;

use crate::config::ModelConfig;
use crate::model::{ModelError, ParameterCounts, RoadRunnerNet};

/// The manifest's format tag.
pub const ARTIFACT_FORMAT: &str = "rr-model/1";
/// The weights file inside an artifact directory.
pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// The manifest file inside an artifact directory.
pub const MANIFEST_FILE: &str = "manifest.json";

/// Why an artifact could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    /// A file could not be read or written.
    #[error("artifact {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// The manifest is not valid JSON of the expected shape or format.
    #[error("artifact {path}: manifest is invalid: {problem}")]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// The weights' hash differs from the manifest's.
    #[error(
        "artifact {path}: weights hash {actual} does not match the manifest's {expected}; the file is damaged or belongs to another model: fetch the artifact again"
    )]
    HashMismatch {
        /// The weights file.
        path: PathBuf,
        /// Hash in the manifest.
        expected: String,
        /// Hash of the file.
        actual: String,
    },
    /// The network could not be built or the weights do not fit it.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// libtorch could not read or write the weights.
    #[error("artifact {path}: libtorch: {source}")]
    Torch {
        /// The file.
        path: PathBuf,
        /// The error.
        source: tch::TchError,
    },
}

/// The calibration of one camera the model was trained with (for the predictor's check).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraCalibration {
    /// Frame id.
    pub name: String,
    /// Intrinsics K, row-major, for the model's image size.
    pub intrinsics: [[f64; 3]; 3],
    /// The optical frame in the base frame of a training sample (nominal: roll and pitch of
    /// that sample included).
    pub camera_to_base: [[f64; 4]; 4],
}

/// One point of the training curve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Optimiser step (1-based).
    pub step: u64,
    /// Learning rate at the step.
    pub lr: f64,
    /// L = L_trav + L_elev (paper Section III-E), mean over the logging interval.
    pub loss: f64,
    /// Traversability weighted MSE.
    pub loss_traversability: f64,
    /// Elevation weighted MSE (m²).
    pub loss_elevation: f64,
}

/// What the training job records about a model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingRecord {
    /// The dataset snapshot trained on.
    pub dataset_snapshot: String,
    /// Training samples used.
    pub train_samples: usize,
    /// Validation samples scored.
    pub val_samples: usize,
    /// Ablation name (`full`, `lidar-only`, …).
    pub ablation: String,
    /// Optimiser steps.
    pub steps: u64,
    /// Samples per step.
    pub batch_size: usize,
    /// Peak learning rate of the one-cycle schedule.
    pub max_lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Seed of every random choice.
    pub seed: u64,
    /// Training wall time, seconds.
    pub duration_s: f64,
    /// The training curve.
    pub curve: Vec<CurvePoint>,
    /// Validation metrics (JSON from `hindsight::eval`), if scored.
    pub validation: Option<serde_json::Value>,
    /// The weights' SHA-256 of the artifact training started from (`None`: a fresh
    /// initialisation, as in the paper).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<String>,
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelManifest {
    /// [`ARTIFACT_FORMAT`].
    pub format: String,
    /// SHA-256 of `weights.safetensors` (hex); also the model's content id.
    pub weights_sha256: String,
    /// Size of the weights file, bytes.
    pub weights_bytes: u64,
    /// The network's configuration.
    pub config: ModelConfig,
    /// Learnable parameters per component.
    pub parameters: ParameterCounts,
    /// SHA-256 of the trunk weights the network started from (`none` for random).
    pub trunk_weights_sha256: String,
    /// The cameras' calibration in training.
    pub calibration: Vec<CameraCalibration>,
    /// The code that trained it (crate version and git commit when known).
    pub code_version: String,
    /// Seconds since the Unix epoch at writing.
    pub created_unix_s: u64,
    /// Training facts.
    pub training: TrainingRecord,
}

/// SHA-256 of a file, hex.
pub fn file_sha256(path: &Path) -> Result<(String, u64), ArtifactError> {
    use std::io::Read;
    let io = |source| ArtifactError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut f = std::fs::File::open(path).map_err(io)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut n_total = 0u64;
    loop {
        let n = f.read(&mut buf).map_err(io)?;
        if n == 0 {
            break;
        }
        n_total += n as u64;
        h.update(&buf[..n]);
    }
    Ok((hex(&h.finalize()), n_total))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes `net`'s weights and `manifest` (whose hash fields are filled in here) into `dir`,
/// each file through a temporary name and a rename, so a crash never leaves a half-written
/// artifact that looks whole. Returns the completed manifest.
pub fn write_artifact(
    dir: &Path,
    net: &RoadRunnerNet,
    mut manifest: ModelManifest,
) -> Result<ModelManifest, ArtifactError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ArtifactError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let weights = dir.join(WEIGHTS_FILE);
    let tmp = dir.join(format!(".{WEIGHTS_FILE}.tmp"));
    let vars = net.named_variables();
    let named: Vec<(&str, tch::Tensor)> = vars
        .iter()
        .map(|(k, t)| (k.as_str(), t.detach().to_device(Device::Cpu)))
        .collect();
    tch::Tensor::write_safetensors(&named, &tmp).map_err(|source| ArtifactError::Torch {
        path: tmp.clone(),
        source,
    })?;
    std::fs::rename(&tmp, &weights).map_err(io(&weights))?;
    let (sha, bytes) = file_sha256(&weights)?;
    manifest.format = ARTIFACT_FORMAT.into();
    manifest.weights_sha256 = sha;
    manifest.weights_bytes = bytes;
    manifest.parameters = net.parameter_counts();
    manifest.config = net.config().clone();
    let json = serde_json::to_vec_pretty(&manifest).map_err(|e| ArtifactError::Manifest {
        path: dir.join(MANIFEST_FILE),
        problem: e.to_string(),
    })?;
    let mpath = dir.join(MANIFEST_FILE);
    let mtmp = dir.join(format!(".{MANIFEST_FILE}.tmp"));
    std::fs::write(&mtmp, json).map_err(io(&mtmp))?;
    std::fs::rename(&mtmp, &mpath).map_err(io(&mpath))?;
    Ok(manifest)
}

/// Writes the artifact of a network that was never trained (random heads; the trunk from
/// `trunk_weights` when given): for tests and benchmarks of what runs a model (the edge agent,
/// the hub's rollout), whose timing and plumbing do not depend on the weights' values.
pub fn write_untrained_artifact(
    dir: &Path,
    cfg: &ModelConfig,
    trunk_weights: Option<&Path>,
) -> Result<ModelManifest, ArtifactError> {
    let net = RoadRunnerNet::new(cfg, trunk_weights, Device::Cpu)?;
    let trunk_weights_sha256 = match trunk_weights {
        Some(p) => file_sha256(p)?.0,
        None => "none".into(),
    };
    let manifest = ModelManifest {
        format: String::new(),
        weights_sha256: String::new(),
        weights_bytes: 0,
        config: cfg.clone(),
        parameters: net.parameter_counts(),
        trunk_weights_sha256,
        calibration: Vec::new(),
        code_version: format!("{} (untrained)", env!("CARGO_PKG_VERSION")),
        created_unix_s: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
        training: TrainingRecord {
            dataset_snapshot: "none".into(),
            train_samples: 0,
            val_samples: 0,
            ablation: "untrained".into(),
            steps: 0,
            batch_size: 0,
            max_lr: 0.0,
            weight_decay: 0.0,
            seed: 0,
            duration_s: 0.0,
            curve: Vec::new(),
            validation: None,
            init_from: None,
        },
    };
    write_artifact(dir, &net, manifest)
}

/// Reads and checks `dir/manifest.json`.
pub fn read_manifest(dir: &Path) -> Result<ModelManifest, ArtifactError> {
    let path = dir.join(MANIFEST_FILE);
    let bytes = std::fs::read(&path).map_err(|source| ArtifactError::Io {
        path: path.clone(),
        source,
    })?;
    let m: ModelManifest = serde_json::from_slice(&bytes).map_err(|e| ArtifactError::Manifest {
        path: path.clone(),
        problem: e.to_string(),
    })?;
    if m.format != ARTIFACT_FORMAT {
        return Err(ArtifactError::Manifest {
            path,
            problem: format!(
                "format {:?}, this build reads {ARTIFACT_FORMAT:?}",
                m.format
            ),
        });
    }
    Ok(m)
}

/// Loads an artifact onto `device`: manifest, weights hash check, then the network with
/// exactly the manifest's config and every tensor checked by name and shape.
pub fn load_artifact(
    dir: &Path,
    device: Device,
) -> Result<(RoadRunnerNet, ModelManifest), ArtifactError> {
    let manifest = read_manifest(dir)?;
    let weights = dir.join(WEIGHTS_FILE);
    let (sha, _) = file_sha256(&weights)?;
    if sha != manifest.weights_sha256 {
        return Err(ArtifactError::HashMismatch {
            path: weights,
            expected: manifest.weights_sha256.clone(),
            actual: sha,
        });
    }
    let mut net = RoadRunnerNet::new(&manifest.config, None, device)?;
    let tensors =
        tch::Tensor::read_safetensors(&weights).map_err(|source| ArtifactError::Torch {
            path: weights.clone(),
            source,
        })?;
    net.load_variables(tensors, &weights.display().to_string())?;
    Ok((net, manifest))
}
