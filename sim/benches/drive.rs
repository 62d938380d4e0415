//! Whole-simulator throughput: simulated seconds per wall second for a recorded drive, at the
//! `cpu` preset (target: at least 1.0 on the 2-core machine) and the `paper` preset (reported).
//!
//! Run with `make bench`; `RR_BENCH_QUICK=1` simulates shorter drives.

use std::time::Instant;

use sim::record::{Drive, SimConfig};
use sim::world::{Ecoregion, RouteKind, WorldId};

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
    println!("| preset | simulated s | wall s | sim s / wall s | messages | MB | notes |");
    println!("|---|---:|---:|---:|---:|---:|---|");
    for (preset, secs, note) in [
        ("cpu", cpu_s, "target >= 1.0"),
        ("paper", paper_s, "reported"),
    ] {
        let (wall, messages, mb) = run(preset, secs);
        println!(
            "| {preset} | {secs:.1} | {wall:.2} | {:.2} | {messages} | {mb:.1} | {note} |",
            secs / wall
        );
    }
}
