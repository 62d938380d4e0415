//! Write throughput of [`RecordingWriter`] next to the disk's raw write speed.
//!
//! `cargo bench -p rr-gridmap --bench recording` writes about 256 MB of sensor-like messages
//! (point clouds, JPEG-sized images, BEV grids) three times through the writer, zstd and
//! `finish()` (fsync) included, then the same number of bytes three times with plain
//! `File::write_all` + `sync_all` into the same directory, and prints the medians as a markdown
//! table. `RR_BENCH_QUICK=1` shrinks the data tenfold for a smoke run; `RR_BENCH_ZSTD_LEVEL` and
//! `RR_BENCH_ZSTD_THREADS` override the writer's defaults to compare settings.

use std::error::Error;
use std::fs::File;
use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use gridmap::recording::{RecordingWriter, WriterOptions};
use prost::Message;
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rr_proto::foxglove::packed_element_field::NumericType;
use rr_proto::foxglove::{
    CompressedImage, Grid, PackedElementField, PointCloud, Pose, Quaternion, Vector2, Vector3,
};
use rr_proto::timestamp_from_nanos;

/// One row of the result table.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchRow {
    /// What was measured.
    pub benchmark: String,
    /// The measured value.
    pub value: f64,
    /// Unit of `value`.
    pub unit: &'static str,
    /// How it was measured.
    pub notes: String,
}

/// Renders rows as a markdown table with a header.
pub fn markdown_table(rows: &[BenchRow]) -> String {
    let mut out = String::from("| benchmark | value | unit | notes |\n|---|---|---|---|\n");
    for r in rows {
        out.push_str(&format!(
            "| {} | {:.2} | {} | {} |\n",
            r.benchmark, r.value, r.unit, r.notes
        ));
    }
    out
}

const REPEATS: usize = 3;
const FULL_INPUT_BYTES: u64 = 256_000_000;
const MB: f64 = 1e6;

/// Runs the recording-write benchmark (`quick` shrinks the data tenfold) and returns its rows.
pub fn recording_write_benchmark(quick: bool) -> Result<Vec<BenchRow>, Box<dyn Error>> {
    let target_bytes = if quick {
        FULL_INPUT_BYTES / 10
    } else {
        FULL_INPUT_BYTES
    };
    let messages = sensor_messages(target_bytes);
    let input_bytes: u64 = messages.iter().map(|m| m.encoded_len() as u64).sum();
    let dir = match option_env!("CARGO_TARGET_TMPDIR") {
        Some(d) => tempfile::tempdir_in(d)?,
        None => tempfile::tempdir()?,
    };
    let mut options = WriterOptions::default();
    if let Some(level) = env_u32("RR_BENCH_ZSTD_LEVEL")? {
        options.compression_level = level;
    }
    if let Some(threads) = env_u32("RR_BENCH_ZSTD_THREADS")? {
        options.compression_threads = threads;
    }

    let mut record_times = Vec::new();
    let mut file_bytes = 0;
    for rep in 0..REPEATS {
        let path = dir.path().join(format!("bench-{rep}.mcap"));
        let (elapsed, bytes) = time_recording(&path, &options, &messages)?;
        record_times.push(elapsed);
        file_bytes = bytes;
        std::fs::remove_file(&path)?;
    }
    let mut raw_times = Vec::new();
    for rep in 0..REPEATS {
        let path = dir.path().join(format!("raw-{rep}.bin"));
        raw_times.push(time_raw_write(&path, input_bytes)?);
        std::fs::remove_file(&path)?;
    }

    let record_mbps = input_bytes as f64 / MB / median(&record_times).as_secs_f64();
    let raw_mbps = input_bytes as f64 / MB / median(&raw_times).as_secs_f64();
    let ratio = file_bytes as f64 / input_bytes as f64;
    let size_note = format!(
        "{:.0} MB input, {} messages (point clouds, JPEG-sized images, grids), median of {REPEATS}",
        input_bytes as f64 / MB,
        messages.len()
    );
    Ok(vec![
        BenchRow {
            benchmark: "recording write".into(),
            value: record_mbps,
            unit: "MB/s",
            notes: format!(
                "uncompressed message bytes / time incl. zstd, finish() and fsync; {}; {size_note}",
                describe(&options)
            ),
        },
        BenchRow {
            benchmark: "recording compression".into(),
            value: ratio,
            unit: "file/input",
            notes: format!(
                "file bytes / uncompressed message bytes ({file_bytes} / {input_bytes})"
            ),
        },
        BenchRow {
            benchmark: "raw disk write".into(),
            value: raw_mbps,
            unit: "MB/s",
            notes: format!(
                "File::write_all (1 MiB blocks) + sync_all of the same byte count, same directory; \
                 median of {REPEATS}"
            ),
        },
        BenchRow {
            benchmark: "recording / raw disk".into(),
            value: record_mbps / raw_mbps,
            unit: "ratio",
            notes: "recording write MB/s over raw disk write MB/s".into(),
        },
    ])
}

/// An optional numeric override from the environment, for trying other writer settings.
fn env_u32(name: &str) -> Result<Option<u32>, Box<dyn Error>> {
    match std::env::var(name) {
        Ok(v) => {
            Ok(Some(v.parse().map_err(|e| {
                format!("{name}={v:?} is not a number: {e}")
            })?))
        }
        Err(_) => Ok(None),
    }
}

fn describe(options: &WriterOptions) -> String {
    format!(
        "{} MiB chunks, zstd level {}, {} zstd threads",
        options.chunk_size >> 20,
        if options.compression_level == 0 {
            3
        } else {
            options.compression_level
        },
        options.compression_threads
    )
}

fn median(times: &[Duration]) -> Duration {
    let mut sorted = times.to_vec();
    sorted.sort();
    sorted[sorted.len() / 2]
}

/// One sensor message ready to write.
enum Sensor {
    Cloud(PointCloud),
    Image(CompressedImage),
    Grid(Grid),
}

struct Prepared {
    topic: &'static str,
    log_time_ns: u64,
    msg: Sensor,
}

impl Prepared {
    fn encoded_len(&self) -> usize {
        match &self.msg {
            Sensor::Cloud(m) => m.encoded_len(),
            Sensor::Image(m) => m.encoded_len(),
            Sensor::Grid(m) => m.encoded_len(),
        }
    }
}

/// Frames of one point cloud, two JPEG-sized images and one BEV grid until `target_bytes`.
fn sensor_messages(target_bytes: u64) -> Vec<Prepared> {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut out = Vec::new();
    let mut total = 0u64;
    let t0 = 1_765_000_000_000_000_000u64;
    let mut frame = 0u64;
    while total < target_bytes {
        let t = t0 + frame * 100_000_000;
        let batch = [
            ("/lidar/points", t, Sensor::Cloud(point_cloud(&mut rng, t))),
            (
                "/camera/front",
                t + 1_000_000,
                Sensor::Image(image(&mut rng, t)),
            ),
            (
                "/camera/rear",
                t + 2_000_000,
                Sensor::Image(image(&mut rng, t)),
            ),
            (
                "/map/grid",
                t + 3_000_000,
                Sensor::Grid(grid(&mut rng, t, frame)),
            ),
        ];
        for (topic, log_time_ns, msg) in batch {
            let m = Prepared {
                topic,
                log_time_ns,
                msg,
            };
            total += m.encoded_len() as u64;
            out.push(m);
        }
        frame += 1;
    }
    out
}

fn float_fields(names: &[&str]) -> Vec<PackedElementField> {
    names
        .iter()
        .enumerate()
        .map(|(k, name)| PackedElementField {
            name: (*name).into(),
            offset: 4 * k as u32,
            r#type: NumericType::Float32 as i32,
        })
        .collect()
}

fn identity_pose() -> Option<Pose> {
    Some(Pose {
        position: Some(Vector3 {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        }),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    })
}

/// A 32-ring spinning-lidar sweep: smooth ranges plus noise, so it compresses only a little.
fn point_cloud(rng: &mut ChaCha8Rng, t: u64) -> PointCloud {
    let (rings, columns) = (32, 1024);
    let mut data = Vec::with_capacity(rings * columns * 16);
    for ring in 0..rings {
        let elevation = (ring as f32 - 16.0) * 0.02;
        for col in 0..columns {
            let azimuth = col as f32 / columns as f32 * std::f32::consts::TAU;
            let range = 12.0 + 4.0 * (azimuth * 3.0).sin() + rng.random_range(-0.05..0.05);
            let point = [
                range * azimuth.cos(),
                range * azimuth.sin(),
                range * elevation,
                rng.random_range(0.0f32..255.0).round(),
            ];
            for v in point {
                data.extend_from_slice(&v.to_le_bytes());
            }
        }
    }
    PointCloud {
        timestamp: Some(timestamp_from_nanos(t)),
        frame_id: "lidar".into(),
        pose: identity_pose(),
        point_stride: 16,
        fields: float_fields(&["x", "y", "z", "intensity"]),
        data,
    }
}

/// Entropy-coded image data is close to random, so these barely compress.
fn image(rng: &mut ChaCha8Rng, t: u64) -> CompressedImage {
    let mut data = vec![0u8; rng.random_range(150_000..250_000)];
    rng.fill_bytes(&mut data);
    CompressedImage {
        timestamp: Some(timestamp_from_nanos(t)),
        frame_id: "camera".into(),
        data,
        format: "jpeg".into(),
    }
}

/// A 256 x 256 BEV grid with a smooth elevation and a coarsely quantised traversability layer.
fn grid(rng: &mut ChaCha8Rng, t: u64, frame: u64) -> Grid {
    let n = 256usize;
    let phase = frame as f32 * 0.1;
    let mut data = Vec::with_capacity(n * n * 8);
    for row in 0..n {
        for col in 0..n {
            let (x, y) = (col as f32 * 0.2, row as f32 * 0.2);
            let elevation = (x * 0.3 + phase).sin() * 0.5 + (y * 0.2).cos() * 0.3;
            let traversability = if rng.random_bool(0.02) {
                f32::NAN
            } else {
                (elevation.abs() * 4.0).round() / 4.0
            };
            data.extend_from_slice(&elevation.to_le_bytes());
            data.extend_from_slice(&traversability.to_le_bytes());
        }
    }
    Grid {
        timestamp: Some(timestamp_from_nanos(t)),
        frame_id: "odom".into(),
        pose: identity_pose(),
        column_count: n as u32,
        cell_size: Some(Vector2 { x: 0.2, y: 0.2 }),
        row_stride: (n * 8) as u32,
        cell_stride: 8,
        fields: float_fields(&["elevation", "traversability"]),
        data,
    }
}

fn time_recording(
    path: &Path,
    options: &WriterOptions,
    messages: &[Prepared],
) -> Result<(Duration, u64), Box<dyn Error>> {
    let start = Instant::now();
    let mut writer = RecordingWriter::create(path, options.clone())?;
    for m in messages {
        match &m.msg {
            Sensor::Cloud(msg) => writer.write(m.topic, m.log_time_ns, msg)?,
            Sensor::Image(msg) => writer.write(m.topic, m.log_time_ns, msg)?,
            Sensor::Grid(msg) => writer.write(m.topic, m.log_time_ns, msg)?,
        }
    }
    let summary = writer.finish()?;
    debug_assert_eq!(
        summary.message_bytes,
        messages.iter().map(|m| m.encoded_len() as u64).sum::<u64>()
    );
    Ok((start.elapsed(), summary.file_bytes))
}

fn time_raw_write(path: &Path, bytes: u64) -> Result<Duration, Box<dyn Error>> {
    let mut block = vec![0u8; 1 << 20];
    ChaCha8Rng::seed_from_u64(5).fill_bytes(&mut block);
    let start = Instant::now();
    let mut file = File::create(path)?;
    let mut left = bytes;
    while left > 0 {
        let n = left.min(block.len() as u64) as usize;
        file.write_all(&block[..n])?;
        left -= n as u64;
    }
    file.sync_all()?;
    Ok(start.elapsed())
}

fn main() -> Result<(), Box<dyn Error>> {
    let quick = std::env::var("RR_BENCH_QUICK").is_ok_and(|v| v == "1");
    let rows = recording_write_benchmark(quick)?;
    print!("{}", markdown_table(&rows));
    Ok(())
}
