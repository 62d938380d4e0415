//! The training loop (paper Section III-E): weighted MSE per layer on the valid cells,
//! L = L_trav + L_elev, AdamW with a one-cycle schedule, the frozen trunk's features computed
//! once per sample, checkpoints that a resumed job continues from exactly, and a stop with a
//! clear error (the last good checkpoint kept) when the loss turns NaN or explodes.

use std::path::{Path, PathBuf};
use std::time::Instant;

use hindsight::dataset::snapshot::{Snapshot, Split};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use roadrunner::artifact::{
    ArtifactError, CameraCalibration, CurvePoint, ModelManifest, TrainingRecord, WEIGHTS_FILE,
    file_sha256, read_manifest, write_artifact,
};
use roadrunner::bev_pool::BevPoolPlan;
use roadrunner::config::{Ablation, ModelConfig};
use roadrunner::efficientnet::TrunkFeatures;
use roadrunner::model::{ImageInput, NetInput, PlanCache, RoadRunnerNet};
use roadrunner::pointpillars::points_in_grid;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tch::{Device, Tensor};

use crate::data::{DataError, LoadOptions, LoadedSample, SampleSet, TargetOptions, weighted_mse};
use crate::optim::{AdamW, AdamWConfig, OneCycle};
use crate::validate::{ValidationError, validate};

/// Why training stopped without an artifact.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Bad options.
    #[error("training options: {0}")]
    Options(String),
    /// The dataset could not be read.
    #[error(transparent)]
    Data(#[from] DataError),
    /// The snapshot could not be opened.
    #[error(transparent)]
    Dataset(#[from] hindsight::dataset::DatasetError),
    /// The network failed.
    #[error(transparent)]
    Model(#[from] roadrunner::model::ModelError),
    /// Configuration refused.
    #[error(transparent)]
    Config(#[from] roadrunner::config::ConfigError),
    /// The artifact could not be written.
    #[error(transparent)]
    Artifact(#[from] roadrunner::artifact::ArtifactError),
    /// Validation failed.
    #[error(transparent)]
    Validation(#[from] ValidationError),
    /// The loss became NaN or exploded.
    #[error(
        "training diverged at step {step}: loss {loss} (running mean {running:.4}); the last good checkpoint is kept in {checkpoint}; lower --lr or check the dataset"
    )]
    Diverged {
        /// The step.
        step: u64,
        /// The offending loss.
        loss: f64,
        /// The running mean before it.
        running: f64,
        /// Checkpoint directory.
        checkpoint: String,
    },
    /// The job stopped at `stop_after`, leaving a checkpoint to resume from.
    #[error(
        "training stopped after step {step} as asked; checkpoint in {checkpoint}; run the same command again to resume"
    )]
    Interrupted {
        /// The last step taken.
        step: u64,
        /// Checkpoint directory.
        checkpoint: String,
    },
    /// A checkpoint could not be written or read.
    #[error("checkpoint {path}: {problem}")]
    Checkpoint {
        /// The path.
        path: PathBuf,
        /// What went wrong and what to do.
        problem: String,
    },
    /// The on-disk sample store could not be written or read.
    #[error("sample store {path}: {problem}")]
    SampleStore {
        /// The path.
        path: PathBuf,
        /// What went wrong and what to do.
        problem: String,
    },
    /// libtorch reported an error.
    #[error("training: libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Everything a training job is told.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainOptions {
    /// Model preset (`cpu` or `paper`).
    pub preset: String,
    /// Ablation name ([`Ablation::NAMES`]).
    pub ablation: String,
    /// Optimiser steps (paper: 16,000).
    pub steps: u64,
    /// Samples per step (paper: 6).
    pub batch_size: usize,
    /// Peak learning rate (paper: 1e-3).
    pub max_lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Seed of initialisation and sample order.
    pub seed: u64,
    /// Use at most this many training samples (evenly spaced).
    pub max_train_samples: Option<usize>,
    /// Score at most this many validation samples after training (0: none).
    pub max_val_samples: Option<usize>,
    /// Write a checkpoint every this many steps.
    pub checkpoint_every: u64,
    /// Curve points every this many steps.
    pub log_every: u64,
    /// Divergence: a loss above this multiple of the running mean (or not finite) stops.
    pub divergence_factor: f64,
    /// Trunk weights (project format).
    pub trunk_weights: PathBuf,
    /// Directory for cached trunk features (`None`: in memory only).
    pub feature_cache: Option<PathBuf>,
    /// Hold the prepared training samples in a scratch directory made under this one (removed
    /// when the job ends) and read each batch back from it, instead of holding them in memory:
    /// about 1.4 MB per sample at the `cpu` preset, so 25 drives' 12,000 samples are the most
    /// a 24 GB machine holds in memory. `None`: in memory. The weights are the same either way.
    #[serde(default)]
    pub sample_store: Option<PathBuf>,
    /// Show a progress bar.
    pub progress: bool,
    /// Stop after this step with a checkpoint ([`TrainError::Interrupted`]), as a preempted job
    /// would; the same command without it resumes.
    pub stop_after: Option<u64>,
    /// Start from this artifact's weights instead of a fresh initialisation (a model of the
    /// same config and trunk, e.g. production, trained further on a grown snapshot).
    #[serde(default)]
    pub init_from: Option<PathBuf>,
}

impl TrainOptions {
    /// Defaults for `preset`: the paper's recipe with fewer steps.
    pub fn new(preset: &str, trunk_weights: PathBuf) -> Self {
        TrainOptions {
            preset: preset.into(),
            ablation: "full".into(),
            steps: 1000,
            batch_size: 6,
            max_lr: 1e-3,
            weight_decay: 0.01,
            seed: 0,
            max_train_samples: None,
            max_val_samples: None,
            checkpoint_every: 100,
            log_every: 10,
            divergence_factor: 50.0,
            trunk_weights,
            feature_cache: None,
            sample_store: None,
            progress: false,
            stop_after: None,
            init_from: None,
        }
    }

    fn validate(&self) -> Result<(), TrainError> {
        let bad = |m: String| Err(TrainError::Options(m));
        if self.steps == 0 {
            return bad("steps must be at least 1".into());
        }
        if self.batch_size == 0 {
            return bad("batch size must be at least 1".into());
        }
        if !(self.max_lr > 0.0 && self.max_lr.is_finite()) {
            return bad(format!("learning rate {} must be positive", self.max_lr));
        }
        if self.divergence_factor.is_nan() || self.divergence_factor <= 1.0 {
            return bad("divergence factor must exceed 1".into());
        }
        if self.checkpoint_every == 0 || self.log_every == 0 {
            return bad("checkpoint and log intervals must be at least 1".into());
        }
        Ok(())
    }

    /// The fields a resumed job must share with the interrupted one.
    fn resume_key(&self, snapshot: &str) -> String {
        format!(
            "{snapshot}|{}|{}|{}|{}|{}|{}|{}|{:?}",
            self.preset,
            self.ablation,
            self.steps,
            self.batch_size,
            self.max_lr,
            self.weight_decay,
            self.seed,
            self.max_train_samples
        )
    }
}

/// One training sample ready for the network: trunk features (or images when the trunk
/// trains), its splat plan, points, prior and targets, all on the training device.
struct Prepared {
    images: PreparedImages,
    plan: BevPoolPlan,
    points: Tensor,
    prior: Tensor,
    elevation: Tensor,
    traversability: Tensor,
    elevation_weight: Tensor,
    traversability_weight: Tensor,
}

enum PreparedImages {
    None,
    Images(Tensor),
    Features(Tensor, Tensor),
}

/// Checkpoint progress next to the tensors.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Progress {
    key: String,
    step: u64,
    curve: Vec<CurvePoint>,
    running: Option<f64>,
    elapsed_s: f64,
}

const CHECKPOINT_DIR: &str = "checkpoint";

impl Prepared {
    /// The same sample sharing its tensors.
    fn shallow_clone(&self) -> Prepared {
        Prepared {
            images: match &self.images {
                PreparedImages::None => PreparedImages::None,
                PreparedImages::Images(t) => PreparedImages::Images(t.shallow_clone()),
                PreparedImages::Features(a, b) => {
                    PreparedImages::Features(a.shallow_clone(), b.shallow_clone())
                }
            },
            plan: self.plan.shallow_clone(),
            points: self.points.shallow_clone(),
            prior: self.prior.shallow_clone(),
            elevation: self.elevation.shallow_clone(),
            traversability: self.traversability.shallow_clone(),
            elevation_weight: self.elevation_weight.shallow_clone(),
            traversability_weight: self.traversability_weight.shallow_clone(),
        }
    }

    /// Named CPU tensors for the sample store; the plan travels as its cell ranks.
    fn to_named(&self) -> Result<Vec<(&'static str, Tensor)>, TrainError> {
        let cpu = |t: &Tensor| t.f_to_device(Device::Cpu);
        let mut v = vec![
            (
                "plan_ranks",
                cpu(&self.plan.cell_ranks().map_err(model_err)?)?,
            ),
            ("points", cpu(&self.points)?),
            ("prior", cpu(&self.prior)?),
            ("elevation", cpu(&self.elevation)?),
            ("traversability", cpu(&self.traversability)?),
            ("elevation_weight", cpu(&self.elevation_weight)?),
            ("traversability_weight", cpu(&self.traversability_weight)?),
        ];
        match &self.images {
            PreparedImages::None => {}
            PreparedImages::Images(t) => v.push(("images", cpu(t)?)),
            PreparedImages::Features(a, b) => {
                v.push(("reduction_4", cpu(a)?));
                v.push(("reduction_5", cpu(b)?));
            }
        }
        Ok(v)
    }

    /// The inverse of [`Prepared::to_named`], onto `device`.
    fn from_named(
        named: Vec<(String, Tensor)>,
        rows: i64,
        cols: i64,
        device: Device,
    ) -> Result<Prepared, String> {
        let mut map: std::collections::HashMap<String, Tensor> = named.into_iter().collect();
        let mut take = |k: &str| -> Result<Option<Tensor>, String> {
            map.remove(k)
                .map(|t| t.f_to_device(device).map_err(|e| e.to_string()))
                .transpose()
        };
        let mut need = |k: &str| -> Result<Tensor, String> {
            take(k)?.ok_or_else(|| format!("no tensor {k}"))
        };
        let ranks = need("plan_ranks")?;
        let plan = BevPoolPlan::from_ranks(&ranks, rows, cols).map_err(|e| e.to_string())?;
        let (points, prior) = (need("points")?, need("prior")?);
        let (elevation, traversability) = (need("elevation")?, need("traversability")?);
        let elevation_weight = need("elevation_weight")?;
        let traversability_weight = need("traversability_weight")?;
        let images = match (take("images")?, take("reduction_4")?, take("reduction_5")?) {
            (None, None, None) => PreparedImages::None,
            (Some(t), None, None) => PreparedImages::Images(t),
            (None, Some(a), Some(b)) => PreparedImages::Features(a, b),
            _ => return Err("inconsistent image tensors".into()),
        };
        Ok(Prepared {
            images,
            plan,
            points,
            prior,
            elevation,
            traversability,
            elevation_weight,
            traversability_weight,
        })
    }
}

fn model_err(e: roadrunner::bev_pool::PoolError) -> TrainError {
    TrainError::Model(roadrunner::model::ModelError::Lift(e.into()))
}

/// Where a job holds its prepared training samples for the length of the run.
enum SampleStore {
    /// All in memory (the default).
    Memory(Vec<Prepared>),
    /// One safetensors file per sample in a scratch directory the job owns (removed on drop,
    /// whether the job finishes or fails), read back per batch: training sets larger than memory.
    Disk {
        dir: tempfile::TempDir,
        len: usize,
        rows: i64,
        cols: i64,
        device: Device,
        bytes: u64,
    },
}

impl SampleStore {
    fn new(parent: Option<&Path>, cfg: &ModelConfig, device: Device) -> Result<Self, TrainError> {
        let Some(parent) = parent else {
            return Ok(SampleStore::Memory(Vec::new()));
        };
        let err = |e: std::io::Error| TrainError::SampleStore {
            path: parent.to_path_buf(),
            problem: format!("{e}; give --sample-store a writable directory"),
        };
        std::fs::create_dir_all(parent).map_err(err)?;
        let dir = tempfile::Builder::new()
            .prefix("rr-train-samples-")
            .tempdir_in(parent)
            .map_err(err)?;
        Ok(SampleStore::Disk {
            dir,
            len: 0,
            rows: cfg.grid_rows,
            cols: cfg.grid_cols,
            device,
            bytes: 0,
        })
    }

    fn sample_path(dir: &Path, i: usize) -> PathBuf {
        dir.join(format!("sample-{i:07}.safetensors"))
    }

    fn push(&mut self, p: Prepared) -> Result<(), TrainError> {
        match self {
            SampleStore::Memory(v) => v.push(p),
            SampleStore::Disk {
                dir, len, bytes, ..
            } => {
                let path = Self::sample_path(dir.path(), *len);
                p.to_named()
                    .and_then(|named| Ok(Tensor::write_safetensors(&named, &path)?))
                    .map_err(|e| TrainError::SampleStore {
                        path: path.clone(),
                        problem: format!("writing a sample: {e}; is the disk full?"),
                    })?;
                *bytes += std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
                *len += 1;
            }
        }
        Ok(())
    }

    fn len(&self) -> usize {
        match self {
            SampleStore::Memory(v) => v.len(),
            SampleStore::Disk { len, .. } => *len,
        }
    }

    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn describe(&self) -> String {
        match self {
            SampleStore::Memory(_) => "memory".into(),
            SampleStore::Disk {
                dir, bytes, len, ..
            } => format!(
                "{} ({:.1} MB per sample)",
                dir.path().display(),
                *bytes as f64 / (*len).max(1) as f64 / 1e6
            ),
        }
    }

    /// The samples at `idx`, in that order.
    fn pick(&self, idx: &[usize]) -> Result<Vec<Prepared>, TrainError> {
        idx.iter()
            .map(|&i| match self {
                SampleStore::Memory(v) => v
                    .get(i)
                    .map(Prepared::shallow_clone)
                    .ok_or_else(|| TrainError::Options(format!("no training sample {i}"))),
                SampleStore::Disk {
                    dir,
                    rows,
                    cols,
                    device,
                    ..
                } => {
                    let path = Self::sample_path(dir.path(), i);
                    Tensor::read_safetensors(&path)
                        .map_err(|e| e.to_string())
                        .and_then(|named| Prepared::from_named(named, *rows, *cols, *device))
                        .map_err(|problem| TrainError::SampleStore {
                            path,
                            problem: format!(
                                "reading a sample back: {problem}; the job's scratch \
                                 directory must not be touched while it runs"
                            ),
                        })
                }
            })
            .collect()
    }
}

/// The result of a job.
#[derive(Debug)]
pub struct TrainOutcome {
    /// The artifact's manifest.
    pub manifest: ModelManifest,
    /// The artifact directory.
    pub artifact: PathBuf,
    /// Step the job resumed from (0 for a fresh job).
    pub resumed_from: u64,
}

/// Runs a training job on `snapshot_id` in `root`, writing the artifact to `out`
/// (`out/checkpoint` holds the checkpoint while it runs).
pub fn train(
    root: &Path,
    snapshot_id: &str,
    out: &Path,
    opts: &TrainOptions,
    device: Device,
) -> Result<TrainOutcome, TrainError> {
    opts.validate()?;
    let snapshot = Snapshot::open(root, snapshot_id)?;
    let mut cfg = ModelConfig::preset(&opts.preset)?;
    cfg.ablation = Ablation::named(&opts.ablation)?;
    cfg.validate()?;
    // The preset's sizes are part of the key: a checkpoint written by a build with another
    // architecture under the same preset name must not be resumed into this one.
    let arch = serde_json::to_vec(&cfg).map_err(|e| TrainError::Options(format!("config: {e}")))?;
    let arch: String = Sha256::digest(&arch)[..6]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    let mut key = format!("{}|{arch}", opts.resume_key(snapshot.id()));
    let mut net =
        RoadRunnerNet::new_seeded(&cfg, Some(&opts.trunk_weights), device, opts.seed as i64)?;
    let (trunk_sha, _) = file_sha256(&opts.trunk_weights)?;
    let init_from = match &opts.init_from {
        Some(dir) => {
            let sha = warm_start(&mut net, &cfg, &trunk_sha, dir)?;
            tracing::info!(artifact = %dir.display(), weights = %sha, "starting from the artifact's weights");
            key.push_str(&format!("|init {sha}"));
            Some(sha)
        }
        None => None,
    };

    let targets =
        TargetOptions::from_config(&cfg, snapshot.manifest().settings.confidence_threshold);
    // Each sample is decoded and reduced to what training reads in one pass, so only the
    // compact form is ever held (the decoded split of 30 drives would not fit in memory).
    let bar = progress_bar(opts.progress, 0, "features");
    let mut calibration = Vec::new();
    let mut plan_cache = PlanCache::default();
    let mut prepared = SampleStore::new(opts.sample_store.as_deref(), &cfg, device)?;
    SampleSet::for_each(
        &snapshot,
        Split::Train,
        &cfg,
        &LoadOptions {
            targets,
            max_samples: opts.max_train_samples,
        },
        |s, total| {
            if prepared.is_empty() {
                calibration = s
                    .frame
                    .cameras
                    .iter()
                    .map(|c| CameraCalibration {
                        name: c.name.clone(),
                        intrinsics: c.intrinsics,
                        camera_to_base: c.camera_to_base,
                    })
                    .collect();
            }
            prepared.push(prepare_sample(&net, &s, &trunk_sha, opts, &mut plan_cache)?)?;
            bar.set_length(total as u64);
            bar.inc(1);
            Ok::<(), TrainError>(())
        },
    )?;
    bar.finish_and_clear();
    if prepared.is_empty() {
        return Err(TrainError::Options(format!(
            "snapshot {} has no training samples; build a dataset with more drives",
            snapshot.id()
        )));
    }
    tracing::info!(
        samples = prepared.len(),
        splat_plans = plan_cache.built,
        store = prepared.describe(),
        "training samples prepared"
    );

    // Parameters: the trainable store, plus the trunk when it is not frozen.
    let mut params: Vec<(String, Tensor)> = net
        .var_store()
        .variables()
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .collect();
    if !cfg.ablation.frozen_trunk {
        params.extend(
            net.trunk()
                .var_store()
                .variables()
                .into_iter()
                .filter(|(k, t)| {
                    t.requires_grad() && !k.ends_with("running_mean") && !k.ends_with("running_var")
                })
                .map(|(k, t)| (format!("trunk.{k}"), t)),
        );
    }
    params.sort_by(|a, b| a.0.cmp(&b.0));
    let mut opt = AdamW::new(
        params,
        AdamWConfig {
            weight_decay: opts.weight_decay,
            ..Default::default()
        },
    );
    let schedule = OneCycle::new(opts.max_lr, opts.steps);

    let ckpt = out.join(CHECKPOINT_DIR);
    let mut progress = Progress {
        key: key.clone(),
        step: 0,
        curve: Vec::new(),
        running: None,
        elapsed_s: 0.0,
    };
    if let Some(p) = load_checkpoint(&ckpt, &key, &mut net, &mut opt)? {
        tracing::info!(step = p.step, "resuming from checkpoint");
        progress = p;
    }
    let resumed_from = progress.step;

    let n = prepared.len();
    let bar = if opts.progress {
        let b = ProgressBar::new(opts.steps);
        b.set_style(
            ProgressStyle::with_template(
                "{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} steps {per_sec} {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b.set_prefix("train");
        b.set_position(progress.step);
        b
    } else {
        ProgressBar::hidden()
    };
    let started = Instant::now();
    let base_elapsed = progress.elapsed_s;
    let mut window = (0.0, 0.0, 0.0, 0u64);
    while progress.step < opts.steps {
        let step = progress.step;
        let batch = batch_indices(n, opts.batch_size, opts.seed, step);
        let input = batch_input(&prepared.pick(&batch)?)?;
        let (out_maps, _) = net.forward_t(&input.0, true)?;
        let lt = weighted_mse(
            &out_maps.traversability,
            &input.1.traversability,
            &input.1.traversability_weight,
        )?;
        let le = weighted_mse(
            &out_maps.elevation,
            &input.1.elevation,
            &input.1.elevation_weight,
        )?;
        let loss = &lt + &le;
        let lv = loss.double_value(&[]);
        let running = progress.running;
        let exploded = match running {
            Some(r) => step >= 5 && lv > opts.divergence_factor * r.max(1e-6),
            None => false,
        };
        if !lv.is_finite() || exploded {
            bar.abandon();
            return Err(TrainError::Diverged {
                step: step + 1,
                loss: lv,
                running: running.unwrap_or(f64::NAN),
                checkpoint: ckpt.display().to_string(),
            });
        }
        opt.zero_grad();
        loss.backward();
        let lr = schedule.lr(step);
        opt.step(lr);
        progress.step += 1;
        progress.running = Some(match running {
            Some(r) => 0.9 * r + 0.1 * lv,
            None => lv,
        });
        window.0 += lv;
        window.1 += lt.double_value(&[]);
        window.2 += le.double_value(&[]);
        window.3 += 1;
        if progress.step % opts.log_every == 0 || progress.step == opts.steps {
            let k = window.3.max(1) as f64;
            progress.curve.push(CurvePoint {
                step: progress.step,
                lr,
                loss: window.0 / k,
                loss_traversability: window.1 / k,
                loss_elevation: window.2 / k,
            });
            bar.set_message(format!(
                "loss {:.4} (trav {:.4}, elev {:.4}) lr {lr:.2e}",
                window.0 / k,
                window.1 / k,
                window.2 / k
            ));
            // Without a terminal the bar draws nothing, so a job's log (rr-hub's scheduler
            // reads these fields) gets the same progress as plain lines.
            if opts.progress && bar.is_hidden() {
                let taken = progress.step - resumed_from;
                tracing::info!(
                    step = progress.step,
                    steps = opts.steps,
                    loss = window.0 / k,
                    samples_per_s = (taken as f64 * opts.batch_size as f64)
                        / started.elapsed().as_secs_f64().max(1e-9),
                    "training progress"
                );
            }
            window = (0.0, 0.0, 0.0, 0);
        }
        bar.set_position(progress.step);
        let stop =
            opts.stop_after.is_some_and(|s| progress.step >= s) && progress.step < opts.steps;
        if (progress.step % opts.checkpoint_every == 0 && progress.step < opts.steps) || stop {
            progress.elapsed_s = base_elapsed + started.elapsed().as_secs_f64();
            save_checkpoint(&ckpt, &net, &opt, &progress)?;
        }
        if stop {
            bar.abandon();
            return Err(TrainError::Interrupted {
                step: progress.step,
                checkpoint: ckpt.display().to_string(),
            });
        }
    }
    bar.finish();
    let duration_s = base_elapsed + started.elapsed().as_secs_f64();
    drop(prepared);

    let val_cap = opts.max_val_samples.unwrap_or(usize::MAX);
    let (validation, val_samples) = if val_cap > 0 && snapshot.manifest().count(Split::Val) > 0 {
        let (report, n) = validate(&net, &snapshot, Split::Val, Some(val_cap), opts.progress)?;
        (
            Some(serde_json::to_value(&report).map_err(|e| TrainError::Options(e.to_string()))?),
            n,
        )
    } else {
        (None, 0)
    };

    let manifest = ModelManifest {
        format: String::new(),
        weights_sha256: String::new(),
        weights_bytes: 0,
        config: cfg.clone(),
        parameters: net.parameter_counts(),
        trunk_weights_sha256: trunk_sha,
        calibration,
        code_version: code_version(),
        created_unix_s: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0),
        training: TrainingRecord {
            dataset_snapshot: snapshot.id().to_string(),
            train_samples: n,
            val_samples,
            ablation: opts.ablation.clone(),
            steps: opts.steps,
            batch_size: opts.batch_size,
            max_lr: opts.max_lr,
            weight_decay: opts.weight_decay,
            seed: opts.seed,
            duration_s,
            curve: progress.curve.clone(),
            validation,
            init_from,
        },
    };
    let manifest = write_artifact(out, &net, manifest)?;
    // The artifact is complete; the checkpoint has served its purpose.
    let _ = std::fs::remove_dir_all(&ckpt);
    Ok(TrainOutcome {
        manifest,
        artifact: out.to_path_buf(),
        resumed_from,
    })
}

/// Loads the weights of the artifact in `dir` into `net` (built from `cfg` with the trunk whose
/// hash is `trunk_sha`) after checking its hash, config and trunk; returns the weights' hash.
fn warm_start(
    net: &mut RoadRunnerNet,
    cfg: &ModelConfig,
    trunk_sha: &str,
    dir: &Path,
) -> Result<String, TrainError> {
    let manifest = read_manifest(dir)?;
    let refuse = |problem: String| {
        Err(TrainError::Options(format!(
            "--init {}: {problem}",
            dir.display()
        )))
    };
    // The loss weighting and the trunk's freezing shape training, not the network: a model
    // trained one way may be trained further the other.
    let shape = |c: &ModelConfig| {
        let mut c = c.clone();
        c.ablation.loss_weighting = true;
        c.ablation.frozen_trunk = true;
        c
    };
    if shape(&manifest.config) != shape(cfg) {
        return refuse(format!(
            "the artifact's network (preset {:?}, ablation {:?}) differs from this job's (preset {:?}); start from an artifact of the same preset and network ablation, or from scratch",
            manifest.config.preset, manifest.training.ablation, cfg.preset
        ));
    }
    if manifest.trunk_weights_sha256 != trunk_sha {
        return refuse(format!(
            "the artifact was trained on trunk weights {}, this job uses {trunk_sha}; pass the same --trunk-weights",
            manifest.trunk_weights_sha256
        ));
    }
    let weights = dir.join(WEIGHTS_FILE);
    let (sha, _) = file_sha256(&weights)?;
    if sha != manifest.weights_sha256 {
        return Err(ArtifactError::HashMismatch {
            path: weights,
            expected: manifest.weights_sha256,
            actual: sha,
        }
        .into());
    }
    let tensors = Tensor::read_safetensors(&weights).map_err(|source| ArtifactError::Torch {
        path: weights.clone(),
        source,
    })?;
    net.load_variables(tensors, &weights.display().to_string())?;
    Ok(sha)
}

/// A bar of `len` samples (hidden when `show` is false).
fn progress_bar(show: bool, len: u64, prefix: &'static str) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template("{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} samples")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b.set_prefix(prefix);
    b
}

/// The crate version and, when the build knew it, the git commit.
pub fn code_version() -> String {
    let commit = option_env!("RR_GIT_COMMIT").unwrap_or("unknown");
    format!("rr-training-jobs {} ({commit})", env!("CARGO_PKG_VERSION"))
}

/// The samples of step `step`: positions `step·B .. (step+1)·B` of a sequence of epochs, each a
/// permutation seeded by (seed, epoch), so any step's batch is known without replaying the
/// ones before it (what an exact resume needs).
pub fn batch_indices(n: usize, batch: usize, seed: u64, step: u64) -> Vec<usize> {
    let mut out = Vec::with_capacity(batch);
    let mut cached: Option<(u64, Vec<usize>)> = None;
    for k in 0..batch as u64 {
        let pos = step * batch as u64 + k;
        let epoch = pos / n as u64;
        let within = (pos % n as u64) as usize;
        if cached.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let mut perm: Vec<usize> = (0..n).collect();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
                seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ epoch,
            );
            perm.shuffle(&mut rng);
            cached = Some((epoch, perm));
        }
        if let Some((_, perm)) = &cached {
            out.push(perm[within]);
        }
    }
    out
}

/// One sample's trunk features (from the feature cache when there), splat plan (shared by
/// consecutive samples of one calibration through `plan_cache`), the LiDAR points the pillar
/// encoder keeps and the targets as tensors.
fn prepare_sample(
    net: &RoadRunnerNet,
    s: &LoadedSample,
    trunk_sha: &str,
    opts: &TrainOptions,
    plan_cache: &mut PlanCache,
) -> Result<Prepared, TrainError> {
    let cfg = net.config();
    let device = net.device();
    let (rows, cols) = (cfg.grid_rows, cfg.grid_cols);
    let (input, _) = net.prepare_cached(std::slice::from_ref(&s.frame), plan_cache)?;
    let NetInput {
        images,
        mut plans,
        mut points,
        prior,
        ..
    } = input;
    let images = match images {
        None => PreparedImages::None,
        Some(ImageInput::Features(f)) => PreparedImages::Features(f.reduction_4, f.reduction_5),
        Some(ImageInput::Images(img)) if !cfg.ablation.frozen_trunk => PreparedImages::Images(img),
        Some(ImageInput::Images(img)) => {
            let f = cached_features(net, &img, trunk_sha, opts.feature_cache.as_deref())?;
            PreparedImages::Features(f.reduction_4, f.reduction_5)
        }
    };
    // About half of a merged scan lies outside the grid; the encoder would drop it every step.
    let points = points_in_grid(&points.remove(0), &cfg.grid())
        .map_err(roadrunner::model::ModelError::from)?;
    let t = &s.targets;
    let grid = |v: &[f32]| -> Result<Tensor, TrainError> {
        Ok(Tensor::f_from_slice(v)?
            .f_view([1, 1, rows, cols])?
            .f_to_device(device)?)
    };
    Ok(Prepared {
        images,
        plan: plans.remove(0),
        points,
        prior,
        elevation: grid(&t.elevation)?,
        traversability: grid(&t.traversability)?,
        elevation_weight: grid(&t.elevation_weight)?,
        traversability_weight: grid(&t.traversability_weight)?,
    })
}

/// The trunk features of one sample's images, from the cache directory when present: the key
/// is the SHA-256 of the trunk weights and the image tensor's bytes, so a cache entry can never
/// be read for other weights or other images.
fn cached_features(
    net: &RoadRunnerNet,
    images: &Tensor,
    trunk_sha: &str,
    cache: Option<&Path>,
) -> Result<TrunkFeatures, TrainError> {
    let Some(dir) = cache else {
        return Ok(net.trunk_features(images)?);
    };
    let cpu = images.f_to_device(Device::Cpu)?.f_contiguous()?;
    let bytes = Vec::<f32>::try_from(&cpu.f_reshape([-1])?)?;
    let mut h = Sha256::new();
    h.update(trunk_sha.as_bytes());
    h.update(format!("{:?}", cpu.size()).as_bytes());
    for v in &bytes {
        h.update(v.to_le_bytes());
    }
    let key: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    let path = dir.join(format!("{key}.safetensors"));
    if let Ok(t) = Tensor::read_safetensors(&path) {
        let get = |n: &str| {
            t.iter()
                .find(|(k, _)| k == n)
                .map(|(_, v)| v.shallow_clone())
        };
        if let (Some(r4), Some(r5)) = (get("reduction_4"), get("reduction_5")) {
            return Ok(TrunkFeatures {
                reduction_4: r4.f_to_device(net.device())?,
                reduction_5: r5.f_to_device(net.device())?,
            });
        }
        tracing::warn!(path = %path.display(), "feature cache entry incomplete; recomputing");
    }
    let f = net.trunk_features(images)?;
    let io = |e: std::io::Error| TrainError::Checkpoint {
        path: dir.to_path_buf(),
        problem: format!("feature cache: {e}"),
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    publish_cache_entry(&path, |tmp| {
        Ok(Tensor::write_safetensors(
            &[
                ("reduction_4", f.reduction_4.f_to_device(Device::Cpu)?),
                ("reduction_5", f.reduction_5.f_to_device(Device::Cpu)?),
            ],
            tmp,
        )?)
    })?;
    Ok(f)
}

/// Writes a feature cache entry through `write` into a temporary file beside `path`, then
/// renames it into place, so readers only ever see complete entries.
fn publish_cache_entry(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), TrainError>,
) -> Result<(), TrainError> {
    // Jobs sharing one cache may compute the same entry at once: each writes its own temporary
    // file, so a rename never moves (or misses) another job's half-written one.
    static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = WRITES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.{}.{n}.tmp", std::process::id()));
    let io = |e: std::io::Error| TrainError::Checkpoint {
        path: path.to_path_buf(),
        problem: format!("feature cache: {e}"),
    };
    let written = write(&tmp).and_then(|()| std::fs::rename(&tmp, path).map_err(io));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

struct BatchTargets {
    elevation: Tensor,
    traversability: Tensor,
    elevation_weight: Tensor,
    traversability_weight: Tensor,
}

fn batch_input(pick: &[Prepared]) -> Result<(NetInput, BatchTargets), TrainError> {
    let cat = |f: &dyn Fn(&Prepared) -> &Tensor| -> Result<Tensor, TrainError> {
        let v: Vec<&Tensor> = pick.iter().map(f).collect();
        Ok(Tensor::f_cat(&v, 0)?)
    };
    let images = match pick.first().map(|p| &p.images) {
        Some(PreparedImages::Features(..)) => {
            let (mut a, mut b) = (Vec::new(), Vec::new());
            for p in pick {
                if let PreparedImages::Features(r4, r5) = &p.images {
                    a.push(r4);
                    b.push(r5);
                }
            }
            Some(ImageInput::Features(TrunkFeatures {
                reduction_4: Tensor::f_cat(&a, 0)?,
                reduction_5: Tensor::f_cat(&b, 0)?,
            }))
        }
        Some(PreparedImages::Images(_)) => {
            let v: Vec<&Tensor> = pick
                .iter()
                .filter_map(|p| match &p.images {
                    PreparedImages::Images(t) => Some(t),
                    _ => None,
                })
                .collect();
            Some(ImageInput::Images(Tensor::f_cat(&v, 0)?))
        }
        _ => None,
    };
    Ok((
        NetInput {
            batch: pick.len() as i64,
            images,
            plans: pick.iter().map(|p| p.plan.shallow_clone()).collect(),
            points: pick.iter().map(|p| p.points.shallow_clone()).collect(),
            prior: cat(&|p| &p.prior)?,
        },
        BatchTargets {
            elevation: cat(&|p| &p.elevation)?,
            traversability: cat(&|p| &p.traversability)?,
            elevation_weight: cat(&|p| &p.elevation_weight)?,
            traversability_weight: cat(&|p| &p.traversability_weight)?,
        },
    ))
}

fn save_checkpoint(
    dir: &Path,
    net: &RoadRunnerNet,
    opt: &AdamW,
    progress: &Progress,
) -> Result<(), TrainError> {
    let err = |problem: String| TrainError::Checkpoint {
        path: dir.to_path_buf(),
        problem,
    };
    std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
    let mut tensors: Vec<(String, Tensor)> = net
        .named_variables()
        .into_iter()
        .map(|(k, t)| (format!("net.{k}"), t.detach().to_device(Device::Cpu)))
        .collect();
    tensors.extend(
        opt.state()
            .into_iter()
            .map(|(k, t)| (k, t.detach().to_device(Device::Cpu))),
    );
    let named: Vec<(&str, Tensor)> = tensors
        .iter()
        .map(|(k, t)| (k.as_str(), t.shallow_clone()))
        .collect();
    // Tensors first, progress last, each through a rename: a crash mid-write leaves the
    // previous checkpoint whole (the progress file names the step its tensors belong to).
    let tmp = dir.join(".state.safetensors.tmp");
    Tensor::write_safetensors(&named, &tmp)?;
    let json = serde_json::to_vec_pretty(progress).map_err(|e| err(e.to_string()))?;
    let ptmp = dir.join(".progress.json.tmp");
    std::fs::write(&ptmp, json).map_err(|e| err(e.to_string()))?;
    std::fs::rename(&tmp, dir.join("state.safetensors")).map_err(|e| err(e.to_string()))?;
    std::fs::rename(&ptmp, dir.join("progress.json")).map_err(|e| err(e.to_string()))?;
    Ok(())
}

fn load_checkpoint(
    dir: &Path,
    key: &str,
    net: &mut RoadRunnerNet,
    opt: &mut AdamW,
) -> Result<Option<Progress>, TrainError> {
    let ppath = dir.join("progress.json");
    let Ok(bytes) = std::fs::read(&ppath) else {
        return Ok(None);
    };
    let err = |problem: String| TrainError::Checkpoint {
        path: dir.to_path_buf(),
        problem,
    };
    let progress: Progress = serde_json::from_slice(&bytes).map_err(|e| {
        err(format!(
            "progress.json is invalid ({e}); delete the checkpoint directory to start over"
        ))
    })?;
    if progress.key != key {
        return Err(err(format!(
            "the checkpoint belongs to another job ({}); use another --out or delete it",
            progress.key
        )));
    }
    let tensors = Tensor::read_safetensors(dir.join("state.safetensors")).map_err(|e| {
        err(format!(
            "state.safetensors unreadable ({e}); delete the checkpoint to start over"
        ))
    })?;
    let (net_t, opt_t): (Vec<_>, Vec<_>) = tensors
        .into_iter()
        .partition(|(k, _)| k.starts_with("net."));
    let net_t = net_t
        .into_iter()
        .map(|(k, t)| (k.trim_start_matches("net.").to_string(), t))
        .collect();
    net.load_variables(net_t, &dir.display().to_string())?;
    opt.load_state(&opt_t).map_err(err)?;
    if opt.steps() != progress.step {
        return Err(err(format!(
            "optimiser state is at step {}, progress at {}; delete the checkpoint to start over",
            opt.steps(),
            progress.step
        )));
    }
    Ok(Some(progress))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn a_cache_entry_written_while_another_job_writes_it_too_is_published_by_both() {
        // The second job writes and publishes the same entry while the first is between its
        // write and its rename (two rr-train processes did so in the hub's scheduler tests).
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("abc.safetensors");
        publish_cache_entry(&path, |tmp| {
            std::fs::write(tmp, b"first").unwrap();
            publish_cache_entry(&path, |tmp2| {
                assert_ne!(tmp, tmp2);
                std::fs::write(tmp2, b"second").unwrap();
                Ok(())
            })
        })
        .unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"first");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("abc.safetensors")]);
    }

    #[test]
    fn a_failed_cache_write_leaves_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("abc.safetensors");
        let e = publish_cache_entry(&path, |tmp| {
            std::fs::write(tmp, b"half").unwrap();
            Err(TrainError::Checkpoint {
                path: tmp.to_path_buf(),
                problem: "disk full".into(),
            })
        })
        .unwrap_err();
        assert!(e.to_string().contains("disk full"), "{e}");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
