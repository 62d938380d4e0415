//! `rr-sim`: record simulated off-road drives, list ecoregions and presets, and render worlds and
//! sensor galleries as PNGs.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Point2;
use sim::record::{Drive, PRESETS, SimConfig};
use sim::world::{Ecoregion, RouteKind, World, WorldId, render_top_down};

#[derive(Parser)]
#[command(
    name = "rr-sim",
    version,
    about = "The RoadRunner Fleet off-road simulator"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum RouteArg {
    /// Follow the trail network.
    Trail,
    /// Drive off-trail around obstacles.
    CrossCountry,
}

impl From<RouteArg> for RouteKind {
    fn from(r: RouteArg) -> Self {
        match r {
            RouteArg::Trail => RouteKind::Trail,
            RouteArg::CrossCountry => RouteKind::CrossCountry,
        }
    }
}

#[derive(clap::Args)]
struct DriveArgs {
    /// World as `<ecoregion>:<seed>`, e.g. `oak-savanna:7`.
    #[arg(long)]
    world: String,
    /// Route kind.
    #[arg(long, value_enum, default_value = "trail")]
    route: RouteArg,
    /// Drive length, e.g. `60s`, `2m`, `1.5` (seconds).
    #[arg(long, default_value = "60s", allow_hyphen_values = true)]
    duration: String,
    /// Sensor preset: `cpu` or `paper`.
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// Override a preset field, `key=value` (repeatable); `rr-sim list` shows the keys.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
}

#[derive(Subcommand)]
enum Command {
    /// Record a drive into an MCAP file.
    Record {
        #[command(flatten)]
        drive: DriveArgs,
        /// Output recording (written under a temporary name, renamed when complete).
        #[arg(long)]
        out: PathBuf,
    },
    /// List ecoregions, presets and override keys.
    List,
    /// Render a top-down PNG of a world with the drive's route on it.
    Map {
        #[command(flatten)]
        drive: DriveArgs,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
        /// Side of the rendered square, metres.
        #[arg(long, default_value_t = 600.0)]
        size: f64,
        /// Metres per pixel.
        #[arg(long, default_value_t = 0.5)]
        resolution: f64,
    },
    /// Write PNGs of the four cameras, their labels and the LiDAR sweeps at one instant.
    Gallery {
        #[command(flatten)]
        drive: DriveArgs,
        /// Instant to render, seconds after the start (e.g. `5s`).
        #[arg(long, default_value = "5s")]
        at: String,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
    },
}

/// Parses `60s`, `2m`, `1h`, `250ms` or a bare number of seconds.
fn parse_duration(text: &str) -> Result<f64> {
    let t = text.trim();
    let (num, scale) = if let Some(v) = t.strip_suffix("ms") {
        (v, 1e-3)
    } else if let Some(v) = t.strip_suffix('s') {
        (v, 1.0)
    } else if let Some(v) = t.strip_suffix('m') {
        (v, 60.0)
    } else if let Some(v) = t.strip_suffix('h') {
        (v, 3600.0)
    } else {
        (t, 1.0)
    };
    let value: f64 = num
        .trim()
        .parse()
        .with_context(|| format!("`{text}` is not a duration (try 60s, 2m or 1.5)"))?;
    if !(value.is_finite() && value > 0.0) {
        bail!("duration `{text}` must be positive");
    }
    Ok(value * scale)
}

fn drive_from(args: &DriveArgs) -> Result<Drive> {
    let world: WorldId = args.world.parse().context("--world")?;
    let duration_s = parse_duration(&args.duration).context("--duration")?;
    let mut config = SimConfig::preset(&args.preset).context("--preset")?;
    for o in &args.overrides {
        config.apply_override(o).context("--set")?;
    }
    Ok(Drive {
        world,
        route: args.route.into(),
        duration_s,
        config,
    })
}

fn check_writable_parent(out: &Path) -> Result<()> {
    Ok(gridmap::recording::check_output_path(out)?)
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
        Command::List => {
            println!("ecoregions:");
            for e in Ecoregion::ALL {
                println!("  {:<14} {}", e.name(), e.description());
            }
            println!("presets: {}", PRESETS.join(", "));
            println!("override keys (--set key=value):");
            for k in SimConfig::OVERRIDE_KEYS {
                println!("  {k}");
            }
            Ok(())
        }
        Command::Record { drive, out } => {
            let drive = drive_from(&drive)?;
            check_writable_parent(&out)?;
            let bar = ProgressBar::new((drive.duration_s * 10.0).round() as u64).with_style(
                ProgressStyle::with_template(
                    "simulating {bar:40} {msg} [{elapsed_precise}, eta {eta}]",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            let started = Instant::now();
            let summary = drive
                .record(&out, |t| {
                    bar.set_position((t * 10.0).round() as u64);
                    bar.set_message(format!("{t:.1} / {:.1} s", drive.duration_s));
                })
                .with_context(|| format!("recording {}", out.display()))?;
            bar.finish_and_clear();
            let wall = started.elapsed().as_secs_f64();
            let r = &summary.recording;
            println!(
                "recorded {} ({:.1} s simulated in {wall:.1} s wall, {:.2}x real time): {} \
                 messages, {} camera frames, {} LiDAR sweeps, {:.0} m driven, {:.1} MB",
                r.path.display(),
                drive.duration_s,
                drive.duration_s / wall,
                r.message_count,
                summary.camera_frames,
                summary.lidar_sweeps,
                summary.distance_m,
                r.file_bytes as f64 / 1e6
            );
            Ok(())
        }
        Command::Map {
            drive,
            out,
            size,
            resolution,
        } => {
            let drive = drive_from(&drive)?;
            check_writable_parent(&out)?;
            let (_, trajectory) = drive.plan().context("planning the route")?;
            let route: Vec<Point2<f64>> = trajectory
                .samples()
                .iter()
                .step_by(10)
                .map(|s| Point2::new(s.truth.translation.x, s.truth.translation.y))
                .collect();
            let (lo, hi) = route.iter().fold(
                (
                    Point2::new(f64::MAX, f64::MAX),
                    Point2::new(f64::MIN, f64::MIN),
                ),
                |(lo, hi), p| {
                    (
                        Point2::new(lo.x.min(p.x), lo.y.min(p.y)),
                        Point2::new(hi.x.max(p.x), hi.y.max(p.y)),
                    )
                },
            );
            let center = Point2::new(0.5 * (lo.x + hi.x), 0.5 * (lo.y + hi.y));
            let world = World::new(drive.world);
            render_top_down(&world, center, size, resolution, &route, &out)
                .with_context(|| format!("rendering {}", out.display()))?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Gallery { drive, at, out } => {
            let drive = drive_from(&drive)?;
            let at_s = parse_duration(&at).context("--at")?;
            let files = sim::gallery::write_gallery(&drive, at_s, &out)
                .with_context(|| format!("writing the gallery to {}", out.display()))?;
            for f in files {
                println!("wrote {}", f.display());
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_parse() {
        assert_eq!(parse_duration("60s").unwrap(), 60.0);
        assert_eq!(parse_duration("2m").unwrap(), 120.0);
        assert_eq!(parse_duration("1.5").unwrap(), 1.5);
        assert_eq!(parse_duration("250ms").unwrap(), 0.25);
        assert!(parse_duration("-5s").is_err());
        assert!(parse_duration("soon").is_err());
    }
}
