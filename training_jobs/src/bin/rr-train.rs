//! `rr-train`: trains the RoadRunner network on a dataset snapshot (paper Section III-E) and
//! writes a model artifact; predicts a split with an artifact for `rr-eval`; trains and scores
//! the ablations of the paper's Table IV; writes an untrained artifact at a preset's sizes
//! (`init`, for benchmarks).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use hindsight::dataset::snapshot::{Snapshot, Split};
use hindsight::eval::EvalReport;
use roadrunner::artifact::load_artifact;
use roadrunner::config::Ablation;
use tch::Device;
use training_jobs::train::{TrainOptions, train};
use training_jobs::validate::{SOURCE_ROADRUNNER, validate, write_predictions};

#[derive(Parser)]
#[command(
    name = "rr-train",
    version,
    about = "Train, predict and ablate the RoadRunner network"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train one model; resumes from `<out>/checkpoint` when an interrupted job left one.
    Fit {
        #[command(flatten)]
        common: FitArgs,
        /// Ablation: full, lidar-only, camera-only, no-weighting, not-frozen, common-decoder.
        #[arg(long, default_value = "full")]
        ablation: String,
        /// Start from this artifact's weights (same preset and network) instead of a fresh
        /// initialisation: training a model further, e.g. on a grown snapshot.
        #[arg(long, value_name = "ARTIFACT")]
        init: Option<PathBuf>,
        /// The artifact directory.
        #[arg(long)]
        out: PathBuf,
    },
    /// Write an artifact's predictions for a split as a prediction set (`rr-eval --predictions`).
    Predict {
        /// The artifact directory.
        #[arg(long)]
        artifact: PathBuf,
        /// The dataset store.
        #[arg(long)]
        root: PathBuf,
        /// Snapshot id or unique prefix.
        #[arg(long)]
        snapshot: String,
        /// Split: train, val or test.
        #[arg(long, default_value = "test")]
        split: String,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
        /// cpu, cuda or auto.
        #[arg(long, default_value = "auto")]
        device: String,
    },
    /// Train every ablation of Table IV and score each on a split, side by side.
    Ablations {
        #[command(flatten)]
        common: FitArgs,
        /// Ablations to run (default: all).
        #[arg(long, value_delimiter = ',')]
        only: Vec<String>,
        /// Split to score on.
        #[arg(long, default_value = "test")]
        split: String,
        /// Score at most this many samples of the split (evenly spaced; default: all).
        #[arg(long)]
        max_eval_samples: Option<usize>,
        /// Directory for the artifacts and `ablations.md`.
        #[arg(long)]
        out: PathBuf,
    },
    /// Write the artifact of an untrained network (random heads) at a preset's sizes, for
    /// benchmarks and tests of what moves or runs a model, whose cost does not depend on the
    /// weights' values.
    Init {
        /// Model preset: cpu or paper.
        #[arg(long)]
        preset: String,
        /// Trunk weights (default: none, the trunk is random too).
        #[arg(long)]
        trunk_weights: Option<PathBuf>,
        /// The artifact directory (created; must be empty or missing).
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Args, Clone)]
struct FitArgs {
    /// The dataset store.
    #[arg(long)]
    root: PathBuf,
    /// Snapshot id or unique prefix.
    #[arg(long)]
    snapshot: String,
    /// Model preset: cpu or paper.
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// Optimiser steps.
    #[arg(long, default_value_t = 1000)]
    steps: u64,
    /// Samples per step.
    #[arg(long, default_value_t = 6)]
    batch_size: usize,
    /// Peak learning rate of the one-cycle schedule.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// AdamW weight decay.
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Train on at most this many samples (evenly spaced).
    #[arg(long)]
    max_train_samples: Option<usize>,
    /// Score at most this many validation samples after training (0: skip).
    #[arg(long)]
    max_val_samples: Option<usize>,
    /// Checkpoint interval, steps.
    #[arg(long, default_value_t = 100)]
    checkpoint_every: u64,
    /// Trunk weights (default: the converted EfficientNet-Lite0 of the set-up).
    #[arg(long)]
    trunk_weights: Option<PathBuf>,
    /// Directory caching the frozen trunk's features between jobs.
    #[arg(long)]
    feature_cache: Option<PathBuf>,
    /// Hold the prepared training samples in a scratch directory under this one instead of in
    /// memory (about 1.4 MB per sample at the cpu preset; for sets larger than memory).
    #[arg(long)]
    sample_store: Option<PathBuf>,
    /// cpu, cuda or auto.
    #[arg(long, default_value = "auto")]
    device: String,
    /// libtorch intra-op threads (default: libtorch's choice).
    #[arg(long)]
    threads: Option<i32>,
}

fn device(name: &str) -> Result<Device> {
    Ok(match name {
        "cpu" => Device::Cpu,
        "cuda" => {
            if !tch::Cuda::is_available() {
                bail!("--device cuda: no CUDA device is available; use --device cpu");
            }
            Device::Cuda(0)
        }
        "auto" => Device::cuda_if_available(),
        other => bail!("unknown device `{other}`; use cpu, cuda or auto"),
    })
}

fn options(a: &FitArgs, ablation: &str) -> TrainOptions {
    let weights = a
        .trunk_weights
        .clone()
        .unwrap_or_else(roadrunner::efficientnet::default_weights_path);
    let mut o = TrainOptions::new(&a.preset, weights);
    o.ablation = ablation.to_string();
    o.steps = a.steps;
    o.batch_size = a.batch_size;
    o.max_lr = a.lr;
    o.weight_decay = a.weight_decay;
    o.seed = a.seed;
    o.max_train_samples = a.max_train_samples;
    o.max_val_samples = a.max_val_samples;
    o.checkpoint_every = a.checkpoint_every;
    o.feature_cache = a.feature_cache.clone();
    o.sample_store = a.sample_store.clone();
    o.log_every = (a.steps / 50).clamp(1, 50);
    o.progress = true;
    o
}

fn fit(
    a: &FitArgs,
    ablation: &str,
    init: Option<&Path>,
    out: &Path,
) -> Result<roadrunner::ModelManifest> {
    if let Some(t) = a.threads {
        tch::set_num_threads(t);
    }
    let dev = device(&a.device)?;
    let mut opts = options(a, ablation);
    opts.init_from = init.map(Path::to_path_buf);
    if !opts.trunk_weights.is_file() {
        bail!(
            "trunk weights {} not found; run `make setup` (scripts/convert-efficientnet-weights) or pass --trunk-weights",
            opts.trunk_weights.display()
        );
    }
    let outcome = train(&a.root, &a.snapshot, out, &opts, dev)
        .with_context(|| format!("training on snapshot {}", a.snapshot))?;
    let m = &outcome.manifest;
    if outcome.resumed_from > 0 {
        eprintln!("resumed from step {}", outcome.resumed_from);
    }
    let last = m.training.curve.last();
    println!("artifact {}", outcome.artifact.display());
    println!("model {}", m.weights_sha256);
    println!(
        "trained {} steps on {} samples in {:.0} s; final loss {}",
        m.training.steps,
        m.training.train_samples,
        m.training.duration_s,
        last.map_or("–".into(), |c| format!("{:.4}", c.loss))
    );
    if let Some(v) = &m.training.validation {
        let report: EvalReport = serde_json::from_value(v.clone())?;
        println!(
            "validation ({} samples, against the hindsight labels):",
            m.training.val_samples
        );
        print!("{}", table(&[(ablation.to_string(), report)]));
    }
    Ok(m.clone())
}

/// Writes an untrained `preset` artifact into `out`, which must be missing or empty so that an
/// existing artifact is never overwritten.
fn init(
    preset: &str,
    trunk_weights: Option<&Path>,
    out: &Path,
) -> Result<roadrunner::ModelManifest> {
    let cfg = roadrunner::config::ModelConfig::preset(preset)
        .with_context(|| format!("--preset {preset}: use cpu or paper"))?;
    match std::fs::read_dir(out) {
        Ok(mut entries) => {
            if entries.next().is_some() {
                bail!(
                    "--out {} is not empty; give a new directory (an existing artifact is never overwritten)",
                    out.display()
                );
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(e).with_context(|| format!("--out {}", out.display())),
    }
    if let Some(t) = trunk_weights
        && !t.is_file()
    {
        bail!("--trunk-weights {} not found", t.display());
    }
    roadrunner::artifact::write_untrained_artifact(out, &cfg, trunk_weights).with_context(|| {
        format!(
            "writing the untrained {preset} artifact to {}",
            out.display()
        )
    })
}

/// The paper's Table IV columns for the RoadRunner source of each report, X-Racer last.
fn table(rows: &[(String, EvalReport)]) -> String {
    let f = |v: Option<f64>, d: usize| v.map_or("–".to_string(), |x| format!("{x:.d$}"));
    let mut s = String::from(
        "| model | elevation MAE (m) | elevation WMAE (m) | traversability MSE | hazard precision | hazard recall | hazard F1 |\n|---|---|---|---|---|---|---|\n",
    );
    let mut xracer = None;
    for (name, r) in rows {
        for src in &r.sources {
            let m = &src.metrics;
            let line = format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                if src.source == SOURCE_ROADRUNNER {
                    name.as_str()
                } else {
                    "X-Racer (nearest filled)"
                },
                f(m.elevation.mae, 3),
                f(m.elevation.wmae, 3),
                f(m.traversability.mse, 4),
                f(m.traversability.hazard_precision, 3),
                f(m.traversability.hazard_recall, 3),
                f(m.traversability.hazard_f1, 3)
            );
            if src.source == SOURCE_ROADRUNNER {
                s.push_str(&line);
            } else if xracer.is_none() {
                xracer = Some(line);
            }
        }
    }
    if let Some(x) = xracer {
        s.push_str(&x);
    }
    s
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Plain text in a job's log file, so its progress lines parse as `key=value`.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match Cli::parse().command {
        Command::Fit {
            common,
            ablation,
            init,
            out,
        } => {
            Ablation::named(&ablation)?;
            fit(&common, &ablation, init.as_deref(), &out)?;
        }
        Command::Predict {
            artifact,
            root,
            snapshot,
            split,
            out,
            device: dev,
        } => {
            let split: Split = split.parse()?;
            let (net, manifest) = load_artifact(&artifact, device(&dev)?)
                .with_context(|| format!("loading the artifact {}", artifact.display()))?;
            let snap = Snapshot::open(&root, &snapshot)
                .with_context(|| format!("opening snapshot {snapshot}"))?;
            let n = write_predictions(&net, &manifest.weights_sha256, &snap, split, &out, true)
                .with_context(|| format!("predicting split {}", split.name()))?;
            println!("wrote {} predictions to {}", n, out.display());
        }
        Command::Ablations {
            common,
            only,
            split,
            max_eval_samples,
            out,
        } => {
            let split: Split = split.parse()?;
            let names: Vec<String> = if only.is_empty() {
                Ablation::NAMES.iter().map(|s| s.to_string()).collect()
            } else {
                only
            };
            for n in &names {
                Ablation::named(n)?;
            }
            let snap = Snapshot::open(&common.root, &common.snapshot)
                .with_context(|| format!("opening snapshot {}", common.snapshot))?;
            let mut rows = Vec::new();
            for name in &names {
                eprintln!("== ablation {name}");
                let dir = out.join(name);
                let mut a = common.clone();
                a.max_val_samples = Some(0);
                fit(&a, name, None, &dir)?;
                let (net, _) = load_artifact(&dir, device(&common.device)?)?;
                let (report, n) = validate(&net, &snap, split, max_eval_samples, true)?;
                eprintln!("scored {n} samples of split {}", split.name());
                rows.push((name.clone(), report));
            }
            let md = format!(
                "Snapshot `{}`, split `{}`{}, preset `{}`, {} steps, batch {}{}; scored against the hindsight labels (paper Table IV).\n\n{}",
                &snap.id()[..12],
                split.name(),
                max_eval_samples.map_or(String::new(), |n| format!(" ({n} evenly spaced samples)")),
                common.preset,
                common.steps,
                common.batch_size,
                common
                    .max_train_samples
                    .map_or(String::new(), |n| format!(", {n} training samples")),
                table(&rows)
            );
            std::fs::create_dir_all(&out)?;
            let path = out.join("ablations.md");
            std::fs::write(&path, &md).with_context(|| format!("writing {}", path.display()))?;
            print!("{md}");
        }
        Command::Init {
            preset,
            trunk_weights,
            out,
        } => {
            let m = init(&preset, trunk_weights.as_deref(), &out)?;
            println!("artifact {}", out.display());
            println!(
                "untrained {} model: weights {} bytes, sha256 {}",
                m.config.preset, m.weights_bytes, m.weights_sha256
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_writes_a_loadable_untrained_artifact_of_the_preset() {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("model");
        let m = init("cpu", None, &out).unwrap();
        assert_eq!(m.config, roadrunner::config::ModelConfig::cpu());
        assert_eq!(m.training.steps, 0);
        let weights = std::fs::metadata(out.join("weights.safetensors")).unwrap();
        assert_eq!(weights.len(), m.weights_bytes);
        assert!(m.weights_bytes > 1 << 20, "{} bytes", m.weights_bytes);
        let (_, loaded) = load_artifact(&out, Device::Cpu).unwrap();
        assert_eq!(loaded.weights_sha256, m.weights_sha256);
        assert_eq!(loaded.config.preset, "cpu");
    }

    #[test]
    fn init_refuses_an_unknown_preset_and_a_non_empty_directory() {
        let tmp = tempfile::tempdir().unwrap();
        let err = init("huge", None, &tmp.path().join("a")).unwrap_err();
        assert!(format!("{err:#}").contains("--preset huge"), "{err:#}");
        assert!(!tmp.path().join("a").exists());
        let used = tmp.path().join("used");
        std::fs::create_dir_all(&used).unwrap();
        std::fs::write(used.join("weights.safetensors"), b"keep me").unwrap();
        let err = init("cpu", None, &used).unwrap_err();
        assert!(format!("{err:#}").contains("not empty"), "{err:#}");
        assert_eq!(
            std::fs::read(used.join("weights.safetensors")).unwrap(),
            b"keep me"
        );
    }
}
