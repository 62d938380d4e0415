//! `rr-dataset`: turn drives (sensor recordings plus X-Racer maps) into versioned, content-hashed
//! dataset snapshots, and inspect them.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use hindsight::dataset::snapshot::{self, Split};
use hindsight::dataset::{BuildConfig, DriveInput, Snapshot, SplitRule, build_snapshot};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Parser)]
#[command(name = "rr-dataset", version, about = "RoadRunner dataset snapshots")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Build a snapshot from drives (each a sensor recording, with its X-Racer maps in it or in
    /// a second recording given by --xracer).
    Build {
        /// The dataset store (created if missing).
        #[arg(long)]
        root: PathBuf,
        /// A sensor recording (rr-sim output or an edge spool); repeat for several drives.
        #[arg(long = "drive", required = true)]
        drives: Vec<PathBuf>,
        /// The X-Racer maps of each drive (`rr-xracer run` output), in the order of --drive;
        /// leave out when the drives hold /xracer/map themselves.
        #[arg(long = "xracer")]
        xracer: Vec<PathBuf>,
        /// Add the drives to this snapshot's (its recordings and shards are shared).
        #[arg(long)]
        base: Option<String>,
        /// Preset of the label grid: `cpu` (128 x 128 at 0.4 m) or `paper` (500 x 500 at 0.2 m).
        #[arg(long, default_value = "cpu")]
        preset: String,
        /// Split rule: `trajectory` (first 80 % train, last 20 % val per drive) or `world`
        /// (drives of the --test-world worlds are the test split).
        #[arg(long, default_value = "trajectory")]
        split: String,
        /// A held-out test world (`<ecoregion>:<seed>`), with --split world; repeatable.
        #[arg(long = "test-world")]
        test_worlds: Vec<String>,
        /// Minimum travel between samples, metres.
        #[arg(long, default_value_t = 0.2)]
        min_travel_m: f64,
        /// Samples per shard.
        #[arg(long, default_value_t = 32)]
        shard_samples: usize,
        /// Histogram bins of the loss weights.
        #[arg(long, default_value_t = 20)]
        weight_bins: usize,
        /// Only camera frames with a simulator truth map become samples (an evaluation set
        /// against the truth; the truth is recorded at `truth.rate_hz`).
        #[arg(long)]
        truth_only: bool,
        /// Label with the transient-obstacle filter: cells seen free both before and after an
        /// obstacle first appeared are not labelled as obstacles (moving vehicles leave no
        /// ghosts; see hindsight/README.md, "Transient obstacles").
        #[arg(long)]
        transient_filter: bool,
    },
    /// List the snapshots of a store.
    List {
        /// The dataset store.
        #[arg(long)]
        root: PathBuf,
    },
    /// Show a snapshot: recordings, splits, loss weights (`--json`: the manifest).
    Show {
        /// The dataset store.
        #[arg(long)]
        root: PathBuf,
        /// Snapshot id or unique prefix.
        id: String,
        /// Print the manifest as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Check every shard of a snapshot against its content hash.
    Verify {
        /// The dataset store.
        #[arg(long)]
        root: PathBuf,
        /// Snapshot id or unique prefix.
        id: String,
    },
}

fn check_input(path: &Path) -> Result<()> {
    if !path.is_file() {
        bail!(
            "input recording {} does not exist or is not a file",
            path.display()
        );
    }
    Ok(())
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Build {
            root,
            drives,
            xracer,
            base,
            preset,
            split,
            test_worlds,
            min_travel_m,
            shard_samples,
            weight_bins,
            truth_only,
            transient_filter,
        } => {
            if !xracer.is_empty() && xracer.len() != drives.len() {
                bail!(
                    "{} --drive but {} --xracer: give one --xracer per --drive, in the same order, or none",
                    drives.len(),
                    xracer.len()
                );
            }
            for p in drives.iter().chain(&xracer) {
                check_input(p)?;
            }
            let mut config = BuildConfig::preset(&preset)?;
            config.min_travel_m = min_travel_m;
            config.shard_samples = shard_samples;
            config.weight_bins = weight_bins;
            config.truth_only = truth_only;
            config.hindsight.transient_filter = transient_filter;
            config.split = match split.as_str() {
                "trajectory" => {
                    if !test_worlds.is_empty() {
                        bail!("--test-world needs --split world");
                    }
                    SplitRule::Trajectory
                }
                "world" => {
                    if test_worlds.is_empty() {
                        bail!("--split world needs at least one --test-world <ecoregion>:<seed>");
                    }
                    SplitRule::World { test_worlds }
                }
                other => bail!("unknown split rule `{other}`; use trajectory or world"),
            };
            std::fs::create_dir_all(&root)
                .with_context(|| format!("creating the dataset store {}", root.display()))?;
            let inputs: Vec<DriveInput> = drives
                .iter()
                .enumerate()
                .map(|(i, d)| DriveInput {
                    sensors: d.clone(),
                    maps: xracer.get(i).cloned(),
                })
                .collect();
            let bar = ProgressBar::new(1000).with_style(
                ProgressStyle::with_template(
                    "{msg} {bar:40} {percent}% [{elapsed_precise}, eta {eta}]",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            let n = inputs.len().max(1) as f64;
            let report = build_snapshot(&root, &inputs, base.as_deref(), &config, |i, f| {
                bar.set_message(format!("drive {}/{}", i + 1, inputs.len()));
                bar.set_position(((i as f64 + f) / n * 1000.0) as u64);
            })
            .context("building the dataset snapshot")?;
            bar.finish_and_clear();
            println!("snapshot {}", report.id);
            println!(
                "samples: train {}, val {}, test {}; drives built {}, shared {}; shards new {}, shared {}",
                report.samples.get("train").copied().unwrap_or(0),
                report.samples.get("val").copied().unwrap_or(0),
                report.samples.get("test").copied().unwrap_or(0),
                report.built_recordings,
                report.shared_recordings,
                report.new_shards,
                report.shared_shards
            );
            if !report.skipped.is_empty() {
                let s: Vec<String> = report
                    .skipped
                    .iter()
                    .map(|(k, v)| format!("{k} {v}"))
                    .collect();
                println!("skipped: {}", s.join(", "));
            }
            Ok(())
        }
        Command::List { root } => {
            for id in snapshot::list(&root)? {
                let s = Snapshot::open(&root, &id)?;
                let m = s.manifest();
                println!(
                    "{id}  {} drives, train {} / val {} / test {}, preset {}, split {}{}",
                    m.recordings.len(),
                    m.count(Split::Train),
                    m.count(Split::Val),
                    m.count(Split::Test),
                    m.settings.preset,
                    m.split_rule,
                    m.parent.as_ref().map_or_else(String::new, |p| format!(
                        ", extends {}",
                        &p[..12.min(p.len())]
                    ))
                );
            }
            Ok(())
        }
        Command::Show { root, id, json } => {
            let s = Snapshot::open(&root, &id)?;
            let m = s.manifest();
            if json {
                println!("{}", serde_json::to_string_pretty(m)?);
                return Ok(());
            }
            println!("snapshot {} ({})", s.id(), m.format);
            println!("settings: {:?}", m.settings);
            println!("split rule: {} {:?}", m.split_rule, m.test_worlds);
            for (r, sp) in m.recordings.iter().zip(&m.splits) {
                println!(
                    "  {} [{}] world {}: {} samples of {} candidates in {} shards; train {:?} val {:?} test {:?}; skipped {:?}",
                    r.name,
                    &r.content_sha256[..12.min(r.content_sha256.len())],
                    r.world.as_deref().unwrap_or("?"),
                    r.samples.len(),
                    r.candidates,
                    r.shards.len(),
                    sp.train,
                    sp.val,
                    sp.test,
                    r.skipped
                );
            }
            for (name, h) in [
                ("traversability", &m.loss_weights.traversability),
                ("elevation (normalised)", &m.loss_weights.elevation),
            ] {
                println!("loss weights, {name} over [{}, {}]:", h.min, h.max);
                let w: Vec<String> = h.weights.iter().map(|w| format!("{w:.2}")).collect();
                println!("  weights   {}", w.join(" "));
                let f: Vec<String> = h.frequency.iter().map(|f| format!("{f:.3}")).collect();
                println!("  frequency {}", f.join(" "));
            }
            Ok(())
        }
        Command::Verify { root, id } => {
            let s = Snapshot::open(&root, &id)?;
            let n = s.verify()?;
            println!(
                "snapshot {}: {n} shards, every one matches its hash",
                s.id()
            );
            Ok(())
        }
    }
}
