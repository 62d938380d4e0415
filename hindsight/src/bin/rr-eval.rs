//! `rr-eval`: score map sources (X-Racer, the hindsight labels, the simulator's truth, later
//! RoadRunner models) against a reference on a dataset split, as the paper's Tables II and III
//! and Figures 8–10: a Markdown report with PNG plots, or the same numbers as JSON.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Parser;
use gridmap::LayerKind;
use hindsight::dataset::snapshot::{Snapshot, Split};
use hindsight::eval::{EvalConfig, Evaluation, PredictionSet, SampleOutcome};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Parser)]
#[command(
    name = "rr-eval",
    version,
    about = "Evaluate map sources on a dataset split (paper Section IV)"
)]
struct Cli {
    /// The dataset store.
    #[arg(long)]
    root: PathBuf,
    /// Snapshot id or unique prefix.
    #[arg(long)]
    snapshot: String,
    /// Split: train, val or test.
    #[arg(long, default_value = "val")]
    split: String,
    /// The reference: `hindsight` (the paper's pseudo ground truth) or `truth` (the simulator's).
    #[arg(long, default_value = "hindsight")]
    reference: String,
    /// Sources to score, comma-separated (`xracer`, `hindsight`, `truth`); default: every
    /// source of the dataset except the reference.
    #[arg(long, value_delimiter = ',')]
    sources: Vec<String>,
    /// Sources whose unknown cells are filled from the nearest known cell before scoring
    /// (the paper scores X-Racer so); `none` for no filling.
    #[arg(long, value_delimiter = ',', default_value = "xracer")]
    fill: Vec<String>,
    /// Width of the distance bands of the report's band table, metres.
    #[arg(long, default_value_t = 5.0)]
    band_m: f64,
    /// Cells scored: `all`, or `ahead` (only the half-plane in front of the vehicle, x > 0 in the
    /// robot-centric frame: what the planner looks at).
    #[arg(long, default_value = "all")]
    region: String,
    /// Also write a compact Markdown table, one row per band, the sources side by side
    /// (elevation MAE, traversability MSE, hazard F1).
    #[arg(long)]
    compare_md: Option<PathBuf>,
    /// Write report.md, report.json and the plots into this directory.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the numbers as JSON on stdout (one object per source: totals and per-band values).
    #[arg(long)]
    json: bool,
    /// A prediction set (`rr-train predict`) scored as one more source, `NAME=FILE` or `FILE`
    /// (named `roadrunner`); repeatable.
    #[arg(long)]
    predictions: Vec<String>,
    /// A model artifact scored as one more source, `NAME=DIR` or `DIR` (named `roadrunner`):
    /// its prediction set for this snapshot and split is made with `rr-train predict` (found
    /// next to this binary, else on PATH) and cached under `<root>/predictions/`; repeatable.
    #[arg(long)]
    model: Vec<String>,
}

/// `NAME=VALUE` or `VALUE` with the default name.
fn named(arg: &str) -> (String, String) {
    match arg.split_once('=') {
        Some((n, v)) if !n.is_empty() && !n.contains('/') => (n.to_string(), v.to_string()),
        _ => ("roadrunner".to_string(), arg.to_string()),
    }
}

/// The prediction set of a model artifact on a snapshot split, made by `rr-train predict`
/// unless cached (the cache key is the model's weights hash, the snapshot and the split).
fn model_predictions(
    artifact: &Path,
    root: &Path,
    snap: &Snapshot,
    split: Split,
) -> Result<PathBuf> {
    let mpath = artifact.join("manifest.json");
    let bytes = std::fs::read(&mpath)
        .with_context(|| format!("reading the model manifest {}", mpath.display()))?;
    let manifest: serde_json::Value = serde_json::from_slice(&bytes)
        .with_context(|| format!("{} is not a model manifest", mpath.display()))?;
    let Some(sha) = manifest["weights_sha256"].as_str() else {
        bail!(
            "{} has no weights_sha256; is it a model artifact?",
            mpath.display()
        );
    };
    let out = root
        .join("predictions")
        .join(hindsight::eval::predictions::cache_file_name(
            sha,
            &hindsight::eval::predictions::manifest_sha256(&bytes),
            snap.id(),
            split.name(),
        ));
    if out.is_file() {
        return Ok(out);
    }
    let sibling = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(|d| d.join("rr-train")))
        .filter(|p| p.is_file());
    let exe = sibling.unwrap_or_else(|| PathBuf::from("rr-train"));
    let status = std::process::Command::new(&exe)
        .args(["predict", "--artifact"])
        .arg(artifact)
        .arg("--root")
        .arg(root)
        .args(["--snapshot", snap.id(), "--split", split.name(), "--out"])
        .arg(&out)
        .status()
        .with_context(|| {
            format!(
                "running {} (build it with `cargo build --release -p rr-training-jobs`)",
                exe.display()
            )
        })?;
    if !status.success() {
        bail!(
            "{} predict failed ({status}) for the model {}",
            exe.display(),
            artifact.display()
        );
    }
    Ok(out)
}

const DATASET_SOURCES: [&str; 3] = ["xracer", "hindsight", "truth"];

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    if cli.out.is_none() && !cli.json {
        bail!("nothing to write: give --out DIR for the Markdown report, --json, or both");
    }
    let split: Split = cli.split.parse()?;
    if !DATASET_SOURCES.contains(&cli.reference.as_str()) {
        bail!(
            "unknown reference `{}`; a dataset holds {}",
            cli.reference,
            DATASET_SOURCES.join(", ")
        );
    }
    let mut predicted: Vec<(String, String)> = cli.predictions.iter().map(|p| named(p)).collect();
    let models: Vec<(String, String)> = cli.model.iter().map(|p| named(p)).collect();
    let mut sources: Vec<String> = if cli.sources.is_empty() {
        DATASET_SOURCES
            .iter()
            .filter(|s| **s != cli.reference)
            .map(|s| s.to_string())
            .collect()
    } else {
        cli.sources.clone()
    };
    for (name, _) in predicted.iter().chain(&models) {
        if !sources.contains(name) {
            sources.push(name.clone());
        }
    }
    let extra: Vec<&str> = predicted
        .iter()
        .chain(&models)
        .map(|(n, _)| n.as_str())
        .collect();
    for s in &sources {
        if !DATASET_SOURCES.contains(&s.as_str()) && !extra.contains(&s.as_str()) {
            bail!(
                "unknown source `{s}`; a dataset holds {}",
                DATASET_SOURCES.join(", ")
            );
        }
    }
    let ahead = match cli.region.as_str() {
        "all" => false,
        "ahead" => true,
        other => bail!("unknown region `{other}`; use all or ahead"),
    };
    let snap = Snapshot::open(&cli.root, &cli.snapshot)
        .with_context(|| format!("opening snapshot {}", cli.snapshot))?;
    let refs = snap.refs(split);
    if refs.is_empty() {
        bail!(
            "split `{}` of snapshot {} is empty (train {}, val {}, test {})",
            split.name(),
            snap.id(),
            snap.manifest().count(Split::Train),
            snap.manifest().count(Split::Val),
            snap.manifest().count(Split::Test)
        );
    }
    for (name, dir) in &models {
        let path = model_predictions(Path::new(dir), &cli.root, &snap, split)?;
        predicted.push((name.clone(), path.display().to_string()));
    }
    let mut sets = Vec::new();
    for (name, file) in &predicted {
        let set = PredictionSet::open(Path::new(file))?;
        let meta = set.meta();
        if meta.snapshot != snap.id() || meta.split != split.name() {
            bail!(
                "prediction set {file} was made for snapshot {} split {}, not {} split {}; make it with `rr-train predict --snapshot {} --split {}`",
                &meta.snapshot[..meta.snapshot.len().min(12)],
                meta.split,
                &snap.id()[..12],
                split.name(),
                &snap.id()[..12],
                split.name()
            );
        }
        sets.push((name.clone(), file.clone(), set));
    }
    let mut config = EvalConfig::new(cli.reference.clone(), sources);
    config.report_band_width_m = cli.band_m;
    config.nearest_fill = cli.fill.iter().filter(|s| *s != "none").cloned().collect();
    let mut eval = Evaluation::new(config)?;
    let bar = ProgressBar::new(refs.len() as u64).with_style(
        ProgressStyle::with_template(
            "evaluating {bar:40} {pos}/{len} [{elapsed_precise}, eta {eta}]",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut skipped = 0u64;
    for sample in snap.samples(split) {
        let sample = sample.context("reading a sample")?;
        let mut maps = sample.evaluation_maps();
        for (name, file, set) in &sets {
            let Some((e, t)) = set.maps(sample.stamp_ns) else {
                bail!(
                    "prediction set {file} has no sample at {} ns",
                    sample.stamp_ns
                );
            };
            maps.add_layer_data(&format!("{name}/elevation"), LayerKind::Height, e.to_vec())
                .with_context(|| {
                    format!("prediction set {file} does not fit the dataset's grid")
                })?;
            maps.add_layer_data(
                &format!("{name}/traversability"),
                LayerKind::Scalar,
                t.to_vec(),
            )
            .with_context(|| format!("prediction set {file} does not fit the dataset's grid"))?;
        }
        if ahead {
            mask_behind(&mut maps, &cli.reference);
        }
        let outcome = eval
            .add_sample(&maps)
            .with_context(|| format!("scoring the sample at {} ns", sample.stamp_ns))?;
        if matches!(outcome, SampleOutcome::Skipped { .. }) {
            skipped += 1;
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let report = eval.report();
    if skipped as usize == refs.len() {
        bail!(
            "none of the {} samples of split `{}` has the reference `{}`{}",
            refs.len(),
            split.name(),
            cli.reference,
            if cli.reference == "truth" {
                " (truth exists only in simulator drives recorded with truth.rate_hz > 0; build with --truth-only for an evaluation set)"
            } else {
                ""
            }
        );
    }
    if let Some(out) = &cli.out {
        std::fs::create_dir_all(out)
            .with_context(|| format!("creating the report directory {}", out.display()))?;
        let written = eval
            .write_report(out)
            .with_context(|| format!("writing the report into {}", out.display()))?;
        eprintln!(
            "wrote {} ({} plots) for snapshot {} split {}: {} samples scored, {skipped} without the reference",
            written.markdown.display(),
            written.plots.len(),
            &snap.id()[..12],
            split.name(),
            refs.len() as u64 - skipped
        );
    }
    if let Some(path) = &cli.compare_md {
        let md = compare_table(&report, &snap, split, ahead);
        std::fs::write(path, md).with_context(|| format!("writing {}", path.display()))?;
    }
    if cli.json {
        println!("{}", report.to_json()?);
    }
    Ok(())
}

/// Unscored behind the vehicle: the reference is made unknown where the cell centre has x ≤ 0.
fn mask_behind(maps: &mut gridmap::GridMap, reference: &str) {
    let g = *maps.geometry();
    let behind: Vec<bool> = (0..g.len())
        .map(|k| g.cell_center_local(k / g.cols(), k % g.cols()).x <= 0.0)
        .collect();
    let prefix = format!("{reference}/");
    for layer in maps.layers_iter_mut() {
        if layer.name().starts_with(&prefix) && !layer.name().ends_with("/reliability") {
            for (v, b) in layer.data_mut().iter_mut().zip(&behind) {
                if *b {
                    *v = f32::NAN;
                }
            }
        }
    }
}

fn fmt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "–".to_string(), |x| format!("{x:.digits$}"))
}

/// One row per distance band, the sources side by side.
fn compare_table(
    report: &hindsight::eval::EvalReport,
    snap: &Snapshot,
    split: Split,
    ahead: bool,
) -> String {
    use std::fmt::Write;
    let mut md = String::new();
    let names: Vec<String> = report
        .sources
        .iter()
        .map(|s| {
            if s.filled_nearest {
                format!("{} (filled)", s.source)
            } else {
                s.source.clone()
            }
        })
        .collect();
    let _ = writeln!(
        md,
        "Against `{}` on split `{}` of snapshot `{}` ({} samples{}); per {} m band of distance from the vehicle.\n",
        report.reference,
        split.name(),
        &snap.id()[..12],
        report.samples_scored,
        if ahead {
            ", cells ahead of the vehicle only"
        } else {
            ""
        },
        report.sources.first().map_or(5.0, |s| s.band_width_m)
    );
    let mut header = "| distance |".to_string();
    let mut rule = "|---|".to_string();
    for what in ["elevation MAE (m)", "traversability MSE", "hazard F1"] {
        for n in &names {
            let _ = write!(header, " {what}: {n} |");
            rule.push_str("---:|");
        }
    }
    let _ = writeln!(md, "{header}\n{rule}");
    let bands = report.sources.first().map_or(0, |s| s.bands.len());
    for b in 0..bands {
        let Some(first) = report.sources[0].bands.get(b) else {
            continue;
        };
        let mut row = format!("| {:.0}–{:.0} m |", first.from_m, first.to_m);
        for s in &report.sources {
            let _ = write!(
                row,
                " {} |",
                fmt(s.bands.get(b).and_then(|x| x.elevation.mae), 3)
            );
        }
        for s in &report.sources {
            let _ = write!(
                row,
                " {} |",
                fmt(s.bands.get(b).and_then(|x| x.traversability.mse), 4)
            );
        }
        for s in &report.sources {
            let _ = write!(
                row,
                " {} |",
                fmt(s.bands.get(b).and_then(|x| x.traversability.hazard_f1), 3)
            );
        }
        let _ = writeln!(md, "{row}");
    }
    let mut row = "| **all** |".to_string();
    for s in &report.sources {
        let _ = write!(row, " {} |", fmt(s.metrics.elevation.mae, 3));
    }
    for s in &report.sources {
        let _ = write!(row, " {} |", fmt(s.metrics.traversability.mse, 4));
    }
    for s in &report.sources {
        let _ = write!(row, " {} |", fmt(s.metrics.traversability.hazard_f1, 3));
    }
    let _ = writeln!(md, "{row}");
    md
}
