//! RoadRunner latency (`make bench`): one frame end to end (frame → maps) with the per-stage
//! breakdown, at the `cpu` preset and the `paper` preset on CPU, and on CUDA when present; and
//! the time of one training step at the `cpu` preset (batch 6, trunk features cached).
//!
//! `RR_BENCH_RUNS` sets the runs per configuration (default 30 for `cpu`, a third of that for
//! `paper`). Uses the converted Lite0 weights when present (their values do not change the
//! time).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;

use roadrunner::config::ModelConfig;
use roadrunner::efficientnet::default_weights_path;
use roadrunner::model::{ImageInput, RoadRunnerNet, StageTimes};
use roadrunner::synthetic;
use tch::{Device, Kind, Tensor};

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    let i = ((v.len() as f64 - 1.0) * p).round() as usize;
    v[i.min(v.len() - 1)]
}

fn bench(cfg: &ModelConfig, device: Device, runs: usize, points: usize) {
    let w = default_weights_path();
    let weights = w.is_file().then_some(w.as_path());
    let net = RoadRunnerNet::new(cfg, weights, device).unwrap();
    let frames: Vec<_> = (0..4).map(|s| synthetic::frame(cfg, points, s)).collect();
    let mut totals = Vec::new();
    let mut stages: Vec<StageTimes> = Vec::new();
    for i in 0..runs + 3 {
        let f = &frames[i % frames.len()];
        let t0 = Instant::now();
        let (input, _) = net.prepare(std::slice::from_ref(f)).unwrap();
        let prep = t0.elapsed().as_secs_f64() * 1e3;
        let (out, mut t) = net.predict(&input).unwrap();
        let _ =
            Vec::<f32>::try_from(&out.traversability.to_device(Device::Cpu).reshape([-1])).unwrap();
        let total = t0.elapsed().as_secs_f64() * 1e3;
        t.prepare_ms = prep;
        if i >= 3 {
            totals.push(total);
            stages.push(t);
        }
    }
    let med = |f: &dyn Fn(&StageTimes) -> f64| {
        let mut v: Vec<f64> = stages.iter().map(f).collect();
        pct(&mut v, 0.5)
    };
    let p50 = pct(&mut totals.clone(), 0.5);
    let p99 = pct(&mut totals.clone(), 0.99);
    println!(
        "| {} | {:?} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
        cfg.preset,
        device,
        runs,
        p50,
        p99,
        med(&|t| t.prepare_ms),
        med(&|t| t.trunk_ms),
        med(&|t| t.lift_ms),
        med(&|t| t.splat_ms),
        med(&|t| t.lidar_ms),
        med(&|t| t.decoders_ms),
        med(&|t| t.median_ms),
        totals.iter().sum::<f64>() / totals.len() as f64,
    );
}

fn train_step(cfg: &ModelConfig, runs: usize, batch: usize) -> (f64, f64) {
    let net = RoadRunnerNet::new(cfg, None, Device::Cpu).unwrap();
    let frames: Vec<_> = (0..batch as u64)
        .map(|s| synthetic::frame(cfg, 30_000, s))
        .collect();
    let (mut input, _) = net.prepare(&frames).unwrap();
    if let Some(ImageInput::Images(img)) = &input.images {
        input.images = Some(ImageInput::Features(net.trunk_features(img).unwrap()));
    }
    let vars: Vec<Tensor> = net.var_store().trainable_variables();
    let mut times = Vec::new();
    let mut fwd = Vec::new();
    for i in 0..runs + 2 {
        let t0 = Instant::now();
        let (out, _) = net.forward_t(&input, true).unwrap();
        let loss = out.elevation.square().mean(Kind::Float) + out.traversability.mean(Kind::Float);
        let tf = t0.elapsed().as_secs_f64() * 1e3;
        for v in &vars {
            let mut g = v.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        loss.backward();
        if i >= 2 {
            times.push(t0.elapsed().as_secs_f64() * 1e3);
            fwd.push(tf);
        }
    }
    (pct(&mut fwd, 0.5), pct(&mut times, 0.5))
}

fn main() {
    let runs: usize = std::env::var("RR_BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(30);
    println!(
        "RoadRunner latency, one frame (4 images, 30,000 LiDAR points, prior), ms; libtorch threads {}",
        tch::get_num_threads()
    );
    println!();
    println!(
        "| preset | device | runs | p50 | p99 | prepare | trunk | lift | splat | pointpillars | decoders | median | mean |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    bench(&ModelConfig::cpu(), Device::Cpu, runs, 30_000);
    bench(
        &ModelConfig::paper(),
        Device::Cpu,
        (runs / 3).max(3),
        36_766,
    );
    if tch::Cuda::is_available() {
        bench(&ModelConfig::cpu(), Device::Cuda(0), runs, 30_000);
        bench(&ModelConfig::paper(), Device::Cuda(0), runs, 36_766);
    }
    println!();
    let (f, s) = train_step(&ModelConfig::cpu(), (runs / 3).max(3), 6);
    println!(
        "training step, cpu preset, batch 6, trunk features cached: forward {f:.0} ms, forward + backward {s:.0} ms (median)"
    );
}
