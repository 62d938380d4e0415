//! Hindsight label throughput: synthetic X-Racer-like yaw-fixed maps (500 x 500 at 0.2 m,
//! 10 Hz, elevation/reliability/traversability with unknown holes) along a curving drive at
//! 4 m/s, one sample per map, the paper's 60 s window and 100 m x 100 m labels. Target on the
//! 2-core machine: at least 20 labelled samples per second, memory flat in the drive length.
//! Prints samples per second (fusion time only; making the synthetic maps is timed apart), the
//! blocks' held bytes and the process's peak RSS after a short and after a long drive.
//!
//! Run with `cargo bench -p rr-hindsight --bench fusion`; `RR_BENCH_QUICK=1` drives less.

use std::time::Instant;

use gridmap::{GridGeometry, GridMap, LayerKind, MapFrame, PlanarPose};
use hindsight::{HindsightConfig, HindsightFusion, LabelOutcome, SampleRequest};

const EPOCH_NS: u64 = 1_767_225_600_000_000_000;
const RES: f64 = 0.2;
const CELLS: usize = 500;

/// Resident memory of the process, MiB (Linux): (current, peak).
fn rss_mib() -> (f64, f64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
            .map_or(f64::NAN, |kib| kib / 1024.0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

fn hash(a: i64, b: i64, c: u64) -> u32 {
    let mut z = (a as u64)
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((b as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9))
        .wrapping_add(c.wrapping_mul(0x94D0_49BB_1331_11EB));
    z ^= z >> 31;
    z = z.wrapping_mul(0xD6E8_FEB8_6659_FD93);
    (z >> 32) as u32
}

/// Smooth terrain profile, tabulated along each axis so that making a map stays cheap.
struct Terrain {
    along_x: Vec<f32>,
    along_y: Vec<f32>,
}

impl Terrain {
    fn new() -> Self {
        let n = 1 << 14;
        let f = |k: usize, a: f64, b: f64| {
            let x = k as f64 * RES;
            (2.0 * (x / a).sin() + 0.7 * (x / b).cos()) as f32
        };
        Self {
            along_x: (0..n).map(|k| f(k, 37.0, 11.0)).collect(),
            along_y: (0..n).map(|k| f(k, 53.0, 7.0)).collect(),
        }
    }

    /// One X-Racer-like map at the vehicle pose: reliability falls with distance, far and
    /// shadowed cells are unknown, rocks are risky patches.
    fn map(&self, stamp_ns: u64, seq: u64, vehicle: PlanarPose) -> GridMap {
        let (vx, vy) = (
            (vehicle.x / RES).floor() as i64,
            (vehicle.y / RES).floor() as i64,
        );
        let center = PlanarPose::new(vx as f64 * RES, vy as f64 * RES, 0.0, 0.0);
        let g = GridGeometry::new(CELLS, CELLS, RES, center, MapFrame::YawFixed)
            .unwrap_or_else(|e| panic!("geometry: {e}"));
        let n = CELLS * CELLS;
        let (mut e, mut r, mut t) = (
            Vec::with_capacity(n),
            Vec::with_capacity(n),
            Vec::with_capacity(n),
        );
        let mask = self.along_x.len() as i64 - 1;
        let half = (CELLS / 2) as i64;
        for row in 0..CELLS as i64 {
            let lr = vy - half + row;
            let dy = (row - half) as f32 * RES as f32;
            for col in 0..CELLS as i64 {
                let lc = vx - half + col;
                let dx = (col - half) as f32 * RES as f32;
                let d = (dx * dx + dy * dy).sqrt();
                let h = hash(lc >> 2, lr >> 2, seq / 5);
                if d > 50.0 || (d > 15.0 && h % 5 == 0) {
                    e.push(f32::NAN);
                    r.push(0.0);
                    t.push(f32::NAN);
                    continue;
                }
                let rock = hash(lc >> 3, lr >> 3, 0) % 40 == 0;
                let z = self.along_x[(lc & mask) as usize] + self.along_y[(lr & mask) as usize];
                e.push(z + if rock { 0.6 } else { 0.0 } + (h % 16) as f32 * 0.005);
                r.push((1.0 - d / 55.0) * (0.6 + 0.4 * ((h >> 8) % 8) as f32 / 7.0));
                t.push(if rock {
                    0.9
                } else {
                    ((h >> 12) % 20) as f32 * 0.01
                });
            }
        }
        let mut m = GridMap::new(g, stamp_ns);
        for (name, kind, data) in [
            ("elevation", LayerKind::Height, e),
            ("reliability", LayerKind::Scalar, r),
            ("traversability", LayerKind::Scalar, t),
        ] {
            m.add_layer_data(name, kind, data)
                .unwrap_or_else(|err| panic!("layer: {err}"));
        }
        m
    }
}

struct DriveResult {
    labels: u64,
    steady_s: f64,
    steady_labels: u64,
    fusion_s: f64,
    make_s: f64,
    live_mib: f64,
    peak_live_mib: f64,
    blocks: usize,
    /// (drive time s, current RSS MiB, blocks' held MiB) every 50 s of drive.
    checkpoints: Vec<(f64, f64, f64)>,
}

fn drive(terrain: &Terrain, seconds: f64) -> DriveResult {
    let mut fusion =
        HindsightFusion::new(HindsightConfig::paper()).unwrap_or_else(|e| panic!("config: {e}"));
    let maps = (seconds * 10.0) as u64;
    let (mut x, mut y, mut yaw) = (0.0f64, 0.0f64, 0.0f64);
    let speed = 4.0;
    let (mut fusion_s, mut make_s) = (0.0, 0.0);
    let mut labels = 0u64;
    // From the first label on, every map closes one sample's window: the steady state.
    let (mut steady_s, mut steady_labels) = (0.0, 0u64);
    let mut checkpoints = Vec::new();
    for k in 0..maps {
        let t = k as f64 * 0.1;
        // A winding drive: the yaw rate swings between about ±0.25 rad/s.
        yaw += 0.1 * 0.25 * (t / 9.0).sin();
        x += 0.1 * speed * yaw.cos();
        y += 0.1 * speed * yaw.sin();
        let pose = PlanarPose::new(x, y, 0.0, yaw);
        let stamp = EPOCH_NS + k * 100_000_000;
        let started = Instant::now();
        let map = terrain.map(stamp, k, pose);
        make_s += started.elapsed().as_secs_f64();
        let started = Instant::now();
        fusion
            .request(SampleRequest {
                stamp_ns: stamp,
                pose,
            })
            .unwrap_or_else(|e| panic!("request: {e}"));
        fusion
            .push_map(&map, pose)
            .unwrap_or_else(|e| panic!("push: {e}"));
        while let Some(outcome) = fusion.pop() {
            match outcome {
                LabelOutcome::Labelled(_) => labels += 1,
                LabelOutcome::Skipped { reason, .. } => panic!("skipped: {reason:?}"),
            }
        }
        let dt = started.elapsed().as_secs_f64();
        fusion_s += dt;
        if labels > 0 {
            steady_s += dt;
            steady_labels = labels;
        }
        if k > 0 && k % 500 == 0 {
            let held = fusion.stats().live_bytes as f64 / (1 << 20) as f64;
            checkpoints.push((t, rss_mib().0, held));
        }
    }
    let s = fusion.stats();
    DriveResult {
        labels,
        steady_s,
        steady_labels,
        fusion_s,
        make_s,
        live_mib: s.live_bytes as f64 / (1 << 20) as f64,
        peak_live_mib: s.peak_live_bytes as f64 / (1 << 20) as f64,
        blocks: s.live_blocks,
        checkpoints,
    }
}

fn main() {
    let quick = std::env::var("RR_BENCH_QUICK").is_ok_and(|v| v == "1");
    let (short, long) = if quick { (75.0, 110.0) } else { (150.0, 400.0) };
    println!(
        "hindsight fusion: {CELLS}x{CELLS} maps at {RES} m, 10 Hz, 60 s window, 500x500 labels, \
         {} rayon threads{}",
        rayon::current_num_threads(),
        if quick { " (quick)" } else { "" }
    );
    let terrain = Terrain::new();
    for seconds in [short, long] {
        let r = drive(&terrain, seconds);
        let (rss, peak) = rss_mib();
        println!(
            "drive {seconds:>4.0} s: {} labels in {:.1} s fusion = {:.1} samples/s overall, \
             {:.1} samples/s steady ({:.1} ms each; map making {:.1} s apart) | blocks hold {:.0} MiB now, {:.0} MiB peak, \
             {} blocks | RSS {:.0} MiB, peak {:.0} MiB",
            r.labels,
            r.fusion_s,
            r.labels as f64 / r.fusion_s,
            r.steady_labels as f64 / r.steady_s,
            1e3 * r.steady_s / r.steady_labels as f64,
            r.make_s,
            r.live_mib,
            r.peak_live_mib,
            r.blocks,
            rss,
            peak
        );
        let line: Vec<String> = r
            .checkpoints
            .iter()
            .map(|(t, rss, held)| format!("{t:.0} s: RSS {rss:.0} / held {held:.0}"))
            .collect();
        println!("    memory along the drive (MiB): {}", line.join(", "));
    }
}
