//! X-Racer update latency: three VLP-32C sweeps in (with camera labels), maps out, on a drive
//! through a simulated oak savanna at 8 m/s. Targets on the 2-core machine: the paper preset
//! (100 m x 100 m at 0.2 m, full 0.2° VLP-32C) at most 50 ms per update, the cpu preset at most
//! 15 ms. Prints p50/p99 over the updates after the warm-up and the peak memory.
//!
//! Run with `make bench` (or `cargo bench -p rr-xracer --bench update`); `RR_BENCH_QUICK=1` uses
//! fewer sweeps.

use std::time::Instant;

use nalgebra::{Isometry3, Point2, Translation3, UnitQuaternion, Vector3};
use sim::camera::{CameraRenderer, CameraRigConfig, RenderConfig};
use sim::lidar::{LidarRig, SweepTime};
use sim::world::{Ecoregion, World, WorldId};
use xracer::{XRacer, XRacerConfig};

const EPOCH_NS: u64 = 1_767_225_600_000_000_000;

/// Peak resident memory of the process, MiB (Linux).
fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

/// CPU time (user + system) of the process so far, seconds (Linux; clock ticks of 10 ms).
fn process_cpu_s() -> f64 {
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            // Fields after the parenthesised command name: utime and stime are the 12th and 13th.
            let rest = s.rsplit_once(')')?.1;
            let f: Vec<&str> = rest.split_whitespace().collect();
            Some((f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?) / 100.0)
        })
        .unwrap_or(f64::NAN)
}

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}

fn run(name: &str, rig: LidarRig, config: XRacerConfig, sweeps: u64, warmup: u64) {
    let world = World::new(WorldId::new(Ecoregion::OakSavanna, 7));
    let (start, heading) = world.nearest_trail_point(Point2::new(300.0, 200.0), 0.0);
    let speed = 8.0;
    let pose_at = |t: f64| {
        let p = start + Vector3::new(heading.cos(), heading.sin(), 0.0).xy() * speed * t;
        let z = world.true_ground_height(p.x, p.y);
        Isometry3::from_parts(
            Translation3::new(p.x, p.y, z),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), heading),
        )
    };
    let stamp = |t: f64| EPOCH_NS + (t * 1e9).round() as u64;
    let mut renderer = CameraRenderer::new(CameraRigConfig::cpu().build(), RenderConfig::default());
    let mut xr = XRacer::new(config).unwrap_or_else(|e| panic!("config: {e}"));
    for tf in rig
        .frame_transforms(EPOCH_NS)
        .into_iter()
        .chain(renderer.rig.frame_transforms(EPOCH_NS))
    {
        xr.add_static_transform(&tf)
            .unwrap_or_else(|e| panic!("tf: {e}"));
    }
    for cal in renderer.rig.calibrations(EPOCH_NS) {
        xr.add_camera_calibration(&cal)
            .unwrap_or_else(|e| panic!("calibration: {e}"));
    }
    // Inputs first (the simulator is not what is timed), then the updates.
    let mut inputs = Vec::new();
    for k in 0..sweeps {
        let t0 = k as f64 * 0.1;
        let labels: Vec<_> = renderer
            .render(&world, &pose_at(t0), k, stamp(t0))
            .iter()
            .map(|f| f.labels_png().unwrap_or_else(|e| panic!("png: {e}")))
            .collect();
        let time = SweepTime {
            start_s: t0,
            stamp_ns: stamp(t0),
            index: k,
        };
        let clouds: Vec<_> = rig
            .scan(&world, &pose_at, time)
            .iter()
            .map(|s| s.to_point_cloud())
            .collect();
        inputs.push((t0, labels, clouds));
    }
    let points: usize = inputs.last().map_or(0, |(_, _, c)| {
        c.iter()
            .map(|c| c.data.len() / c.point_stride as usize)
            .sum()
    });
    let mut next_odom = 0u64;
    let mut times = Vec::new();
    let mut parts = xracer::UpdateTimings::default();
    let mut cpu_s = 0.0;
    for (k, (t0, labels, clouds)) in inputs.iter().enumerate() {
        // Odometry at 100 Hz up to the end of this sweep, as a live vehicle would have it.
        while (next_odom as f64) * 0.01 <= t0 + 0.1 + 1e-9 {
            let t = next_odom as f64 * 0.01;
            xr.add_odometry(stamp(t), pose_at(t))
                .unwrap_or_else(|e| panic!("odometry: {e}"));
            next_odom += 1;
        }
        let started = Instant::now();
        let cpu0 = process_cpu_s();
        for img in labels {
            xr.add_semantic_image(img)
                .unwrap_or_else(|e| panic!("labels: {e}"));
        }
        for c in clouds {
            xr.add_point_cloud(c)
                .unwrap_or_else(|e| panic!("cloud: {e}"));
        }
        let maps = xr
            .maps(stamp(t0 + 0.1))
            .unwrap_or_else(|e| panic!("maps: {e}"));
        let ms = started.elapsed().as_secs_f64() * 1e3;
        let cpu = process_cpu_s() - cpu0;
        std::hint::black_box(&maps);
        if k as u64 >= warmup {
            times.push(ms);
            cpu_s += cpu;
            let t = xr.last_timings();
            parts.points_ms += t.points_ms;
            parts.integrate_ms += t.integrate_ms;
            parts.extract_ms += t.extract_ms;
            parts.fill_ms += t.fill_ms;
            parts.risk_ms += t.risk_ms;
        }
    }
    let g = xr.config();
    let n = times.len().max(1) as f64;
    let cores_busy = cpu_s / (times.iter().sum::<f64>() / 1e3);
    println!(
        "| {name} | {:.0} m at {} m ({} cells) | {points} | {} | {:.1} | {:.1} | {:.2} | {:.1} / {:.1} / {:.1} / {:.1} / {:.1} | {:.0} | {:.0} |",
        g.size_m,
        g.resolution_m,
        g.cells() * g.cells(),
        times.len(),
        quantile(&times, 0.5),
        quantile(&times, 0.99),
        cores_busy,
        parts.points_ms / n,
        parts.integrate_ms / n,
        parts.extract_ms / n,
        parts.fill_ms / n,
        parts.risk_ms / n,
        xr.voxel_map().heap_bytes() as f64 / (1024.0 * 1024.0),
        peak_rss_mib()
    );
}

fn main() {
    let quick = std::env::var_os("RR_BENCH_QUICK").is_some();
    let (sweeps, warmup) = if quick { (8, 3) } else { (40, 10) };
    println!(
        "\n### X-Racer update latency (oak-savanna:7 trail, 8 m/s, 3 LiDARs + 4 label images)\n"
    );
    println!(
        "| preset | map | points per update | updates | p50 ms | p99 ms | cores busy | mean ms: points / voxels / columns / fill / risk | voxel map MiB | peak RSS MiB |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---|---:|---:|");
    run("cpu", LidarRig::cpu(1), XRacerConfig::cpu(), sweeps, warmup);
    run(
        "paper",
        LidarRig::paper(1),
        XRacerConfig::paper(),
        sweeps,
        warmup,
    );
}
