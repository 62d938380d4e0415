//! Whole-simulator throughput: simulated seconds per wall second for a recorded drive, at the
//! `cpu` preset (target: at least 1.0 on the 2-core machine) and the `paper` preset (reported).
//!
//! Run with `make bench`; `RR_BENCH_QUICK=1` simulates shorter drives.
//!
//! The machine is a shared VM whose host takes CPU time away ("steal", up to a third of it in
//! busy hours), so each run also reports the steal share from `/proc/stat` and the throughput
//! per second of CPU the VM actually had: compare runs by that column, and trust the raw column
//! only when steal is near zero.

use std::time::Instant;

use sim::record::{Drive, SimConfig};
use sim::world::{Ecoregion, RouteKind, WorldId};

/// `(steal, total)` jiffies over all CPUs since boot, or `None` where `/proc/stat` is missing.
fn cpu_jiffies() -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let line = stat.lines().next()?;
    let fields: Vec<u64> = line
        .split_whitespace()
        .skip(1)
        .filter_map(|v| v.parse().ok())
        .collect();
    // user nice system idle iowait irq softirq steal (guest time is already inside user).
    let total = fields.iter().take(8).sum();
    Some((*fields.get(7)?, total))
}

fn run(preset: &str, seconds: f64) -> (f64, u64, f64) {
    let config = SimConfig::preset(preset).unwrap_or_else(|e| panic!("preset: {e}"));
    let drive = Drive {
        world: WorldId::new(Ecoregion::OakSavanna, 7),
        route: RouteKind::Trail,
        duration_s: seconds,
        config,
    };
    let dir = std::env::temp_dir().join(format!("rr-sim-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("bench dir: {e}"));
    let out = dir.join(format!("{preset}.mcap"));
    let start = Instant::now();
    let summary = drive
        .record(&out, |_| {})
        .unwrap_or_else(|e| panic!("record: {e}"));
    let wall = start.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);
    (
        wall,
        summary.recording.message_count,
        summary.recording.file_bytes as f64 / 1e6,
    )
}

fn main() {
    let quick = std::env::var_os("RR_BENCH_QUICK").is_some();
    let (cpu_s, paper_s) = if quick { (2.0, 0.5) } else { (10.0, 2.0) };
    println!("\n### rr-sim drive throughput (oak-savanna:7, trail)\n");
    println!(
        "| preset | simulated s | wall s | steal % | sim s / wall s | sim s / available s | messages | MB | notes |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---|");
    for (preset, secs, note) in [
        ("cpu", cpu_s, "target >= 1.0"),
        ("paper", paper_s, "reported"),
    ] {
        let before = cpu_jiffies();
        let (wall, messages, mb) = run(preset, secs);
        let steal = match (before, cpu_jiffies()) {
            (Some((s0, t0)), Some((s1, t1))) if t1 > t0 => (s1 - s0) as f64 / (t1 - t0) as f64,
            _ => 0.0,
        };
        println!(
            "| {preset} | {secs:.1} | {wall:.2} | {:.0} | {:.2} | {:.2} | {messages} | {mb:.1} | {note} |",
            steal * 100.0,
            secs / wall,
            secs / (wall * (1.0 - steal).max(1e-3))
        );
    }
}
