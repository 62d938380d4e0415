//! `rr-recording`: inspect, salvage and demonstrate RoadRunner Fleet MCAP recordings.
//!
//! - `rr-recording info FILE` prints channels, counts, time range and chunking (falling back to
//!   crash recovery when the file has no summary).
//! - `rr-recording recover FILE --out OUT` rewrites every complete chunk of a damaged recording
//!   into a new, complete one and reports what was lost.
//! - `rr-recording demo --out DIR` records a drive over synthetic analytic terrain, reads it back
//!   through the time index, moves the last map into the robot-centric frame, renders PNGs and
//!   salvages a copy cut as a crash would cut it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use gridmap::image::{Colormap, write_layer_png};
use gridmap::recording::{
    ReadFilter, RecordedMessage, RecordingReader, RecordingWriter, WriterOptions,
};
use gridmap::{
    GridGeometry, GridMap, Interpolation, LayerEncoding, LayerKind, MapFrame, PlanarPose,
};
use indicatif::{ProgressBar, ProgressStyle};
use rr_proto::foxglove::packed_element_field::NumericType;
use rr_proto::foxglove::{PackedElementField, PointCloud, Pose, Quaternion, Vector3};
use rr_proto::roadrunner::v1 as pb;
use rr_proto::timestamp_from_nanos;

#[derive(Parser)]
#[command(
    name = "rr-recording",
    version,
    about = "Inspect, salvage and demonstrate MCAP recordings"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print a recording's channels, message counts, time range and chunks.
    Info {
        /// The recording.
        file: PathBuf,
    },
    /// Copy every complete chunk of a damaged recording into a new complete recording.
    Recover {
        /// The damaged recording.
        file: PathBuf,
        /// Where to write the salvaged recording (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
    /// Record a synthetic drive, read it back, resample, render PNGs and salvage a cut copy.
    Demo {
        /// Output directory (created if missing).
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
        /// Number of 10 Hz frames to record.
        #[arg(long, default_value_t = 60)]
        frames: u32,
    },
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(
                |_| // The CLI reports recovery itself; the library's own warning would repeat it.
                tracing_subscriber::EnvFilter::new("info,gridmap::recording=error"),
            ),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Info { file } => info(&file),
        Command::Recover { file, out } => recover(&file, &out),
        Command::Demo { out, frames } => demo(&out, frames),
    }
}

fn open_any(file: &Path) -> Result<RecordingReader> {
    let reader = RecordingReader::open_or_recover(file)
        .with_context(|| format!("cannot read recording {}", file.display()))?;
    if let Some(report) = reader.recovery_report() {
        eprintln!(
            "warning: {} has no usable summary; {report}",
            file.display()
        );
    }
    Ok(reader)
}

fn fmt_time(ns: u64) -> String {
    format!("{}.{:09}", ns / 1_000_000_000, ns % 1_000_000_000)
}

fn info(file: &Path) -> Result<()> {
    let reader = open_any(file)?;
    print_info(&reader);
    Ok(())
}

fn print_info(reader: &RecordingReader) {
    let info = reader.info();
    println!("recording  {}", info.path.display());
    println!("size       {:.2} MB", info.file_bytes as f64 / 1e6);
    println!("messages   {}", info.message_count);
    println!("chunks     {}", info.chunk_count);
    if let Some(range) = info.time_range {
        println!(
            "time       {} .. {} ({:.3} s)",
            fmt_time(range.start_ns),
            fmt_time(range.end_ns),
            (range.end_ns - range.start_ns) as f64 / 1e9
        );
    }
    println!("\n| topic | type | messages |");
    println!("|---|---|---:|");
    for c in &info.channels {
        println!("| {} | {} | {} |", c.topic, c.schema_name, c.message_count);
    }
}

fn recover(file: &Path, out: &Path) -> Result<()> {
    if out.exists() {
        bail!("{} already exists; choose another --out", out.display());
    }
    let (reader, report) = RecordingReader::recover(file)
        .with_context(|| format!("cannot salvage {}", file.display()))?;
    println!("{report}");
    let mut writer = RecordingWriter::create(out, WriterOptions::default())
        .with_context(|| format!("cannot create {}", out.display()))?;
    for msg in reader.messages() {
        let msg = msg.with_context(|| format!("reading {}", file.display()))?;
        writer
            .write_raw(
                &msg.topic,
                &msg.schema_name,
                msg.log_time_ns,
                msg.publish_time_ns,
                &msg.data,
            )
            .with_context(|| format!("writing {}", out.display()))?;
    }
    let summary = writer
        .finish()
        .with_context(|| format!("finishing {}", out.display()))?;
    println!(
        "wrote {} messages to {} ({:.2} MB)",
        summary.message_count,
        summary.path.display(),
        summary.file_bytes as f64 / 1e6
    );
    Ok(())
}

/// Synthetic analytic terrain for the demo: rolling hills, a dirt road, a ditch and a few rocks.
/// (The procedural off-road simulator, `rr-sim`, replaces this from issue 3 on.)
fn terrain_height(x: f64, y: f64) -> f64 {
    let hills = 2.5 * (x * 0.021).sin() * (y * 0.017).cos() + 1.2 * ((x + 2.0 * y) * 0.043).sin();
    let ditch = -1.2 * (-((x - 60.0) * (x - 60.0)) / 4.0).exp();
    let rocks = [(35.0, 8.0), (48.0, -12.0), (90.0, 20.0), (120.0, 30.0)]
        .iter()
        .map(|&(rx, ry)| 0.8 * (-((x - rx).powi(2) + (y - ry).powi(2)) / 1.5).exp())
        .sum::<f64>();
    hills + ditch + rocks
}

/// The demo vehicle's path: a gentle S-curve at 6 m/s.
fn vehicle_pose(t: f64) -> PlanarPose {
    let x = 6.0 * t;
    let y = 15.0 * (t * 0.25).sin();
    let yaw = (15.0 * 0.25 * (t * 0.25).cos()).atan2(6.0);
    PlanarPose::new(x, y, terrain_height(x, y) + 0.8, yaw)
}

/// An X-Racer-like yaw-fixed map around the vehicle: elevation and slope risk known within the
/// sensor range, reliability falling with distance.
fn synthetic_map(pose: PlanarPose, t_ns: u64) -> Result<GridMap> {
    let geometry = GridGeometry::square(100.0, 0.2, pose, MapFrame::YawFixed)?;
    let mut map = GridMap::new(geometry, t_ns);
    let n = geometry.len();
    let (mut elevation, mut risk, mut reliability) =
        (vec![f32::NAN; n], vec![f32::NAN; n], vec![0.0f32; n]);
    let range = 35.0;
    for r in 0..geometry.rows() {
        for c in 0..geometry.cols() {
            let p = geometry.cell_center_world(r, c);
            let d = (p.x - pose.x).hypot(p.y - pose.y);
            // Occlusion-like holes: every ~7 m a sector behind a "rock" stays unobserved.
            let hole = ((p.x * 0.9).sin() * (p.y * 0.7).cos()) > 0.93;
            if d > range || hole {
                continue;
            }
            let i = geometry.index(r, c);
            let h = terrain_height(p.x, p.y);
            let e = 0.1;
            let gx = (terrain_height(p.x + e, p.y) - terrain_height(p.x - e, p.y)) / (2.0 * e);
            let gy = (terrain_height(p.x, p.y + e) - terrain_height(p.x, p.y - e)) / (2.0 * e);
            let slope = gx.hypot(gy).atan();
            elevation[i] = (h - pose.z) as f32;
            risk[i] = (slope / 30f64.to_radians()).clamp(0.0, 1.0) as f32;
            reliability[i] = (1.0 - d / range).clamp(0.0, 1.0) as f32;
        }
    }
    map.add_layer_data("elevation", LayerKind::Height, elevation)?;
    map.add_layer_data("traversability", LayerKind::Scalar, risk)?;
    map.add_layer_data("reliability", LayerKind::Scalar, reliability)?;
    Ok(map)
}

/// A 16-ring LiDAR-like scan of the terrain in the vehicle frame.
fn synthetic_scan(pose: PlanarPose, t_ns: u64) -> PointCloud {
    let mut data = Vec::new();
    let mut count = 0u32;
    for ring in 0..16 {
        let radius = 4.0 + ring as f64 * 2.0;
        for k in 0..900 {
            let a = k as f64 / 900.0 * std::f64::consts::TAU;
            let (lx, ly) = (radius * a.cos(), radius * a.sin());
            let world = pose.to_parent(nalgebra::Point2::new(lx, ly));
            let z = terrain_height(world.x, world.y) - pose.z;
            for v in [lx as f32, ly as f32, z as f32, (ring as f32) / 16.0] {
                data.extend_from_slice(&v.to_le_bytes());
            }
            count += 1;
        }
    }
    let field = |name: &str, offset: u32| PackedElementField {
        name: name.into(),
        offset,
        r#type: NumericType::Float32 as i32,
    };
    debug_assert_eq!(data.len(), count as usize * 16);
    PointCloud {
        timestamp: Some(timestamp_from_nanos(t_ns)),
        frame_id: "base".into(),
        pose: Some(Pose {
            position: Some(Vector3::default()),
            orientation: Some(Quaternion {
                w: 1.0,
                ..Default::default()
            }),
        }),
        point_stride: 16,
        fields: vec![
            field("x", 0),
            field("y", 4),
            field("z", 8),
            field("intensity", 12),
        ],
        data,
    }
}

fn odometry(pose: PlanarPose, t_ns: u64, distance: f64) -> pb::Odometry {
    let (s, c) = (0.5 * pose.yaw).sin_cos();
    pb::Odometry {
        timestamp: Some(timestamp_from_nanos(t_ns)),
        frame_id: "odom".into(),
        child_frame_id: "base".into(),
        pose: Some(Pose {
            position: Some(Vector3 {
                x: pose.x,
                y: pose.y,
                z: pose.z,
            }),
            orientation: Some(Quaternion {
                x: 0.0,
                y: 0.0,
                z: s,
                w: c,
            }),
        }),
        linear_velocity: Some(Vector3 {
            x: 6.0,
            ..Default::default()
        }),
        angular_velocity: None,
        distance_travelled_m: distance,
        pose_covariance: Vec::new(),
    }
}

const T0_NS: u64 = 1_765_000_000_000_000_000;
const FRAME_NS: u64 = 100_000_000;

fn demo(out: &Path, frames: u32) -> Result<()> {
    if frames < 2 {
        bail!("--frames must be at least 2 (got {frames})");
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let path = out.join("demo_drive.mcap");
    let started = Instant::now();

    // 1. Record: odometry and LiDAR at 10 Hz, compact X-Racer-like map sets at 10 Hz, a full
    //    foxglove.Grid once a second for viewing in Foxglove.
    let options = WriterOptions {
        chunk_size: 2 * 1024 * 1024,
        ..WriterOptions::default()
    };
    let mut writer = RecordingWriter::create(&path, options)
        .with_context(|| format!("cannot create {}", path.display()))?;
    let bar = ProgressBar::new(frames as u64).with_style(
        ProgressStyle::with_template("recording {bar:40} {pos}/{len} frames {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut distance = 0.0;
    let mut last = vehicle_pose(0.0);
    for k in 0..frames {
        let t = k as f64 * 0.1;
        let t_ns = T0_NS + k as u64 * FRAME_NS;
        let pose = vehicle_pose(t);
        distance += (pose.x - last.x).hypot(pose.y - last.y);
        last = pose;
        writer.write("/odom", t_ns, &odometry(pose, t_ns, distance))?;
        writer.write("/lidar/points", t_ns, &synthetic_scan(pose, t_ns))?;
        let map = synthetic_map(pose, t_ns)?;
        let source = pb::map_source::Kind::Xracer(pb::XRacerSource {
            stack: "demo-analytic-terrain".into(),
            version: env!("CARGO_PKG_VERSION").into(),
        });
        let msg = map.to_map_set(
            "odom",
            "demo-vehicle",
            source,
            k as u64,
            |name| match name {
                "elevation" => LayerEncoding::ELEVATION_CM_I16,
                _ => LayerEncoding::TRAVERSABILITY_U8,
            },
        );
        writer.write("/xracer/map", t_ns, &msg)?;
        if k % 10 == 0 {
            writer.write("/xracer/grid", t_ns, &map.to_grid("odom"))?;
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let summary = writer
        .finish()
        .with_context(|| format!("cannot finish {}", path.display()))?;
    println!(
        "recorded {} messages, {:.1} m driven, {:.1} MB of messages into {:.1} MB ({:.2}x) in {:.1} s",
        summary.message_count,
        distance,
        summary.message_bytes as f64 / 1e6,
        summary.file_bytes as f64 / 1e6,
        summary.message_bytes as f64 / summary.file_bytes.max(1) as f64,
        started.elapsed().as_secs_f64()
    );

    // 2. Read back through the summary index.
    let reader = RecordingReader::open(&path)?;
    print_info(&reader);
    let mid = T0_NS + (frames as u64 / 2) * FRAME_NS;
    reader.reset_read_stats();
    let window: Vec<RecordedMessage> = reader
        .read(
            &ReadFilter::new()
                .time_range(mid, mid + 10 * FRAME_NS)
                .topic("/xracer/map"),
        )
        .collect::<Result<_, _>>()?;
    let stats = reader.read_stats();
    println!(
        "\ntime-range read of 1 s: {} map sets, decoding {} of {} chunks",
        window.len(),
        stats.chunks_decoded,
        reader.info().chunk_count
    );

    // 3. The last map: compact encoding decoded, moved into the robot-centric frame, filled and
    //    filtered, rendered.
    let last_msg = window
        .last()
        .context("time-range read returned no map set")?
        .decode::<pb::MapSet>()?;
    let decoded = GridMap::from_map_set(&last_msg)?;
    // The map set's sequence number is its frame index: regenerate that frame exactly to measure
    // what the compact encoding cost.
    let frame_pose = vehicle_pose(last_msg.sequence as f64 * 0.1);
    let exact = synthetic_map(frame_pose, decoded.timestamp_ns())?;
    let worst = decoded
        .layer("elevation")?
        .iter()
        .zip(exact.layer("elevation")?)
        .filter(|(a, b)| a.is_finite() && b.is_finite())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    println!(
        "compact map set: {} bytes on the wire vs {} as f32; worst elevation error {:.4} m",
        rr_proto::prost::Message::encoded_len(&last_msg),
        4 * 3 * decoded.geometry().len(),
        worst
    );
    let robot_frame = GridGeometry::new(500, 500, 0.2, frame_pose, MapFrame::RobotCentric)?;
    let mut robot = decoded.resample(&robot_frame, Interpolation::Bilinear);
    let rows = robot.geometry().rows();
    let cols = robot.geometry().cols();
    let range = gridmap::image::value_range(exact.layer("elevation")?);
    let png = |name: &str| out.join(name);
    write_layer_png(
        &png("xracer_elevation_yaw_fixed.png"),
        decoded.layer("elevation")?,
        rows,
        cols,
        range,
        Colormap::Terrain,
    )?;
    write_layer_png(
        &png("elevation_robot_centric.png"),
        robot.layer("elevation")?,
        rows,
        cols,
        range,
        Colormap::Terrain,
    )?;
    let filled = robot.inpaint_nearest("elevation", None)?;
    robot.median_filter_5x5("traversability")?;
    write_layer_png(
        &png("elevation_robot_centric_inpainted.png"),
        robot.layer("elevation")?,
        rows,
        cols,
        range,
        Colormap::Terrain,
    )?;
    write_layer_png(
        &png("traversability_robot_centric_median.png"),
        robot.layer("traversability")?,
        rows,
        cols,
        Some((0.0, 1.0)),
        Colormap::Risk,
    )?;
    println!(
        "robot-centric map at yaw {:.1} deg: inpainted {filled} unknown cells; PNGs in {}",
        frame_pose.yaw.to_degrees(),
        out.display()
    );

    // 4. A crash: cut a copy at 60 % of its bytes and salvage it.
    let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let cut = bytes.len() * 6 / 10;
    let crashed = out.join("demo_drive_crashed.mcap");
    std::fs::write(&crashed, &bytes[..cut])
        .with_context(|| format!("cannot write {}", crashed.display()))?;
    let expected: u64 = reader
        .chunks()
        .filter(|c| c.end_offset() <= cut as u64)
        .count() as u64;
    match RecordingReader::open(&crashed) {
        Ok(_) => bail!("a recording cut at byte {cut} opened as if complete"),
        Err(e) => println!("\nopening the cut copy fails as it should: {e}"),
    }
    let (salvaged, report) = RecordingReader::recover(&crashed)?;
    println!("{report}");
    let recovered = salvaged.messages().filter(|m| m.is_ok()).count();
    println!(
        "salvaged {recovered} messages from {} complete chunks (the intact file has {expected} \
         chunks wholly before the cut)",
        report.chunks_recovered
    );
    if report.chunks_recovered != expected {
        bail!(
            "recovery kept {} chunks but {expected} were complete",
            report.chunks_recovered
        );
    }
    let salvaged_path = out.join("demo_drive_salvaged.mcap");
    let _ = std::fs::remove_file(&salvaged_path);
    recover(&crashed, &salvaged_path)?;
    println!(
        "\ndemo finished in {:.1} s; open {} in Foxglove to browse /xracer/grid, /lidar/points, /odom",
        started.elapsed().as_secs_f64(),
        path.display()
    );
    Ok(())
}
