//! False hazards of the hindsight labels against the simulator's truth, in total and in a
//! corridor around the ego vehicle's own path (where a following vehicle drives): the measurement
//! behind the transient-obstacle filter (hindsight/README.md, "Transient obstacles"; paper
//! Section IV-E names moving obstacles as a failure case of the labels).
//!
//! ```text
//! cargo run --release -p rr-hindsight --example transient_ghosts -- \
//!     --root STORE --snapshot ID --drive drive.mcap --xracer xracer.mcap [--split test] \
//!     [--corridor-m 1.5]
//! ```
//!
//! A cell is a hazard when its traversability reaches the fatal risk (0.7) — in the label and
//! in the truth alike; cells without a finite truth are not scored. The truth holds the static
//! world only (no follower), so a hazard the label has and the truth has not is a false hazard.
//! "Behind" counts the corridor of the ego's path before the sample time, where the follower
//! has driven by then.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Parser;
use hindsight::dataset::Snapshot;
use hindsight::dataset::drive::{Drive, gravity_aligned};
use hindsight::dataset::snapshot::Split;

/// Command line of the example.
#[derive(Parser)]
struct Args {
    /// The dataset store.
    #[arg(long)]
    root: PathBuf,
    /// Snapshot id or unique prefix.
    #[arg(long)]
    snapshot: String,
    /// The sensor recording of the snapshot's drive (for the ego path).
    #[arg(long)]
    drive: PathBuf,
    /// Its X-Racer maps (`rr-xracer run` output), when not in the drive itself.
    #[arg(long)]
    xracer: Option<PathBuf>,
    /// Split to score: train, val or test.
    #[arg(long, default_value = "test")]
    split: String,
    /// Half width of the corridor around the ego path, metres.
    #[arg(long, default_value_t = 1.5)]
    corridor_m: f64,
    /// Label layer to score.
    #[arg(long, default_value = "hindsight/traversability")]
    layer: String,
}

/// Hazard counts of one region.
#[derive(Default, Debug, Clone, Copy)]
struct Counts {
    scored: u64,
    tp: u64,
    fp: u64,
    fn_: u64,
}

impl Counts {
    fn add(&mut self, label: bool, truth: bool) {
        self.scored += 1;
        match (label, truth) {
            (true, true) => self.tp += 1,
            (true, false) => self.fp += 1,
            (false, true) => self.fn_ += 1,
            (false, false) => {}
        }
    }

    fn ratio(a: u64, b: u64) -> String {
        if b == 0 {
            "–".into()
        } else {
            format!("{:.3}", a as f64 / b as f64)
        }
    }
}

/// A path point: odometry x, y (metres) and its time (ns).
type PathPoint = (f64, f64, u64);

/// The ego path as points on a hash grid of cell size `cell` m, with their times.
struct PathIndex {
    cell: f64,
    buckets: HashMap<(i64, i64), Vec<PathPoint>>,
}

impl PathIndex {
    fn key(&self, x: f64, y: f64) -> (i64, i64) {
        (
            (x / self.cell).floor() as i64,
            (y / self.cell).floor() as i64,
        )
    }

    /// Whether `(x, y)` lies within `r` of the path; `before`: only path points up to then.
    fn near(&self, x: f64, y: f64, r: f64, before: Option<u64>) -> bool {
        let (kx, ky) = self.key(x, y);
        for dx in -1..=1 {
            for dy in -1..=1 {
                let Some(points) = self.buckets.get(&(kx + dx, ky + dy)) else {
                    continue;
                };
                for &(px, py, t) in points {
                    if before.is_some_and(|b| t > b) {
                        continue;
                    }
                    if (px - x).hypot(py - y) <= r {
                        return true;
                    }
                }
            }
        }
        false
    }
}

fn split_of(name: &str) -> Result<Split> {
    Ok(match name {
        "train" => Split::Train,
        "val" => Split::Val,
        "test" => Split::Test,
        other => bail!("unknown split `{other}` (train, val or test)"),
    })
}

fn main() -> Result<()> {
    let args = Args::parse();
    if !(args.corridor_m.is_finite() && args.corridor_m > 0.0) {
        bail!(
            "--corridor-m {} must be finite and positive",
            args.corridor_m
        );
    }
    let snap = Snapshot::open(&args.root, &args.snapshot)?;
    let drive = Drive::open(&args.drive, args.xracer.as_deref())
        .with_context(|| format!("opening {}", args.drive.display()))?;
    // The ego path every 0.1 s (at most ~0.5 m apart at the simulator's speeds).
    let (t0, t1) = drive.time_span();
    let mut index = PathIndex {
        cell: args.corridor_m.max(0.5),
        buckets: HashMap::new(),
    };
    let mut t = t0;
    while t <= t1 {
        if let Some(p) = drive.pose_at(t) {
            let p = gravity_aligned(&p);
            let k = index.key(p.x, p.y);
            index.buckets.entry(k).or_default().push((p.x, p.y, t));
        }
        t += 100_000_000;
    }
    let fatal = gridmap::risk::RiskConfig::default().fatal_risk as f32;
    let (mut all, mut corridor, mut behind) =
        (Counts::default(), Counts::default(), Counts::default());
    let mut samples = 0;
    for sample in snap.samples(split_of(&args.split)?) {
        let sample = sample?;
        if !sample.has_truth {
            continue;
        }
        samples += 1;
        let maps = &sample.maps;
        let label = maps
            .layer(&args.layer)
            .with_context(|| format!("sample {}: no `{}`", sample.stamp_ns, args.layer))?;
        let truth = maps
            .layer("truth/traversability")
            .with_context(|| format!("sample {}: no truth", sample.stamp_ns))?;
        let g = maps.geometry();
        for r in 0..g.rows() {
            for c in 0..g.cols() {
                let i = r * g.cols() + c;
                let (l, tr) = (label[i], truth[i]);
                if !(l.is_finite() && tr.is_finite()) {
                    continue;
                }
                let (lh, th) = (l >= fatal, tr >= fatal);
                all.add(lh, th);
                let p = sample.pose.to_parent(g.cell_center_local(r, c));
                let (x, y) = (p.x, p.y);
                if index.near(x, y, args.corridor_m, None) {
                    corridor.add(lh, th);
                    if index.near(x, y, args.corridor_m, Some(sample.stamp_ns)) {
                        behind.add(lh, th);
                    }
                }
            }
        }
    }
    println!(
        "snapshot {} split {} layer {}: {samples} samples, corridor ±{} m",
        snap.id(),
        args.split,
        args.layer,
        args.corridor_m
    );
    println!("| region | cells | label hazards | false hazards | missed | precision | recall |");
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for (name, k) in [
        ("all", all),
        ("ego-path corridor", corridor),
        ("corridor behind", behind),
    ] {
        println!(
            "| {name} | {} | {} | {} | {} | {} | {} |",
            k.scored,
            k.tp + k.fp,
            k.fp,
            k.fn_,
            Counts::ratio(k.tp, k.tp + k.fp),
            Counts::ratio(k.tp, k.tp + k.fn_)
        );
    }
    Ok(())
}
