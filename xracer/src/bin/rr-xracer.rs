//! `rr-xracer`: run the X-Racer reference stack over a recorded drive, and measure it against
//! the simulator's truth.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use xracer::XRacerConfig;
use xracer::config::PRESETS;

#[derive(Parser)]
#[command(
    name = "rr-xracer",
    version,
    about = "X-Racer: geometric traversability mapping"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Map every LiDAR sweep of a recording; writes `/xracer/map` (roadrunner.v1.MapSet).
    Run {
        /// Input recording (rr-sim or a vehicle spool).
        input: PathBuf,
        /// Output recording (written under a temporary name, renamed when complete).
        #[arg(long)]
        out: PathBuf,
        /// X-Racer preset: `cpu` (51.2 m at 0.4 m) or `paper` (100 m at 0.2 m).
        #[arg(long, default_value = "cpu")]
        preset: String,
        /// Vehicle id written into each map.
        #[arg(long, default_value = "sim-vehicle")]
        vehicle_id: String,
    },
    /// Accuracy against the simulator's truth per 5 m band (Markdown table).
    Report {
        /// A drive recorded by rr-sim (needs `/truth/map`).
        #[arg(long)]
        drive: PathBuf,
        /// X-Racer preset.
        #[arg(long, default_value = "cpu")]
        preset: String,
        /// Also write the table to this file.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn config(preset: &str) -> Result<XRacerConfig> {
    if !PRESETS.contains(&preset) {
        bail!(
            "unknown X-Racer preset `{preset}`; valid presets are {}",
            PRESETS.join(", ")
        );
    }
    Ok(XRacerConfig::preset(preset)?)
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

fn check_writable_parent(out: &Path) -> Result<()> {
    Ok(gridmap::recording::check_output_path(out)?)
}

fn bar(what: &str) -> ProgressBar {
    ProgressBar::new(1000).with_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:40}} {{percent}}% [{{elapsed_precise}}, eta {{eta}}]"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    )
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
        Command::Run {
            input,
            out,
            preset,
            vehicle_id,
        } => {
            let cfg = config(&preset)?;
            check_input(&input)?;
            check_writable_parent(&out)?;
            let pb = bar("mapping");
            let summary =
                xracer::recording::run_recording(&input, &out, cfg, &preset, &vehicle_id, |f| {
                    pb.set_position((f * 1000.0) as u64)
                })
                .with_context(|| format!("running X-Racer over {}", input.display()))?;
            pb.finish_and_clear();
            let s = &summary.stats;
            println!(
                "wrote {}: {} maps from {} sweeps; points in {}, dropped {} invalid, {} self, {} dust, {} outside; {} labelled by a camera; update p50 {:.1} ms, p99 {:.1} ms; {} messages rejected",
                out.display(),
                summary.maps,
                s.clouds,
                s.points_in,
                s.invalid_points,
                s.self_points,
                s.dust_points,
                s.outside_points,
                s.labelled_points,
                summary.update_quantile_ms(0.5),
                summary.update_quantile_ms(0.99),
                s.out_of_order + s.bad_clouds + s.other_rejections
            );
            Ok(())
        }
        Command::Report { drive, preset, out } => {
            let cfg = config(&preset)?;
            check_input(&drive)?;
            if let Some(o) = &out {
                check_writable_parent(o)?;
            }
            let pb = bar("evaluating");
            let report = xracer::report::accuracy(&drive, cfg, &preset, |f| {
                pb.set_position((f * 1000.0) as u64)
            })
            .with_context(|| format!("evaluating X-Racer on {}", drive.display()))?;
            pb.finish_and_clear();
            if report.maps_compared == 0 {
                bail!(
                    "no X-Racer map matched a /truth/map stamp in {}",
                    drive.display()
                );
            }
            let table = report.to_markdown();
            print!("{table}");
            if let Some(o) = out {
                std::fs::write(&o, &table).with_context(|| format!("writing {}", o.display()))?;
            }
            Ok(())
        }
    }
}
