//! Grid-map benchmarks: resampling, filters and message conversion on the paper's 500 x 500 grid.
//!
//! Run with `make bench` (or `cargo bench -p rr-gridmap --bench gridmap`); prints a markdown
//! table. `RR_BENCH_QUICK=1` runs fewer iterations for a smoke run. Single-threaded: every number
//! is one core's work, except the `risk::compute` row on all threads (rayon's global pool), which
//! is wall-clock time on every core of the machine.

use std::hint::black_box;
use std::time::{Duration, Instant};

use gridmap::{GridGeometry, GridMap, Interpolation, LayerKind, MapFrame, PlanarPose};

struct Stats {
    median: Duration,
    p10: Duration,
    p90: Duration,
    iters: usize,
}

fn measure(iters: usize, mut f: impl FnMut()) -> Stats {
    for _ in 0..iters.div_ceil(10).max(2) {
        f();
    }
    let mut t: Vec<Duration> = (0..iters)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed()
        })
        .collect();
    t.sort();
    Stats {
        median: t[t.len() / 2],
        p10: t[t.len() / 10],
        p90: t[(t.len() * 9) / 10],
        iters,
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// A 500 x 500 four-layer map with smooth terrain and a few unknown patches.
fn paper_map() -> GridMap {
    let g = GridGeometry::square(
        100.0,
        0.2,
        PlanarPose::new(250.0, -80.0, 12.0, 0.0),
        MapFrame::YawFixed,
    )
    .unwrap_or_else(|e| panic!("bench geometry: {e}"));
    let mut m = GridMap::new(g, 0);
    let n = g.len();
    let cols = g.cols();
    let terrain = |i: usize| {
        let (r, c) = ((i / cols) as f32, (i % cols) as f32);
        (r * 0.031).sin() * 2.0 + (c * 0.017).cos() * 3.0 + ((r + c) * 0.2).sin() * 0.1
    };
    let unknown = |i: usize| (i / cols) % 97 < 9 && (i % cols) % 83 < 11;
    let layer = |f: &dyn Fn(usize) -> f32| -> Vec<f32> {
        (0..n)
            .map(|i| if unknown(i) { f32::NAN } else { f(i) })
            .collect()
    };
    let layers: [(&str, LayerKind, Vec<f32>); 4] = [
        ("elevation", LayerKind::Height, layer(&terrain)),
        (
            "traversability",
            LayerKind::Scalar,
            layer(&|i| (terrain(i) * 0.1).abs().min(1.0)),
        ),
        (
            "reliability",
            LayerKind::Scalar,
            layer(&|i| (i % 7) as f32 / 7.0),
        ),
        (
            "observations",
            LayerKind::Scalar,
            layer(&|i| (i % 13) as f32),
        ),
    ];
    for (name, kind, data) in layers {
        m.add_layer_data(name, kind, data)
            .unwrap_or_else(|e| panic!("bench layer: {e}"));
    }
    m
}

fn main() {
    let quick = std::env::var_os("RR_BENCH_QUICK").is_some();
    let iters = if quick { 10 } else { 100 };
    let map = paper_map();
    // The robot-centric frame of a vehicle 3.7 m away heading 37 degrees: the resampling every
    // X-Racer map goes through on its way to a RoadRunner sample.
    let rotated = map
        .geometry()
        .with_center(PlanarPose::new(253.1, -78.0, 12.4, 37f64.to_radians()))
        .and_then(|g| {
            GridGeometry::new(
                g.rows(),
                g.cols(),
                g.resolution(),
                g.center(),
                MapFrame::RobotCentric,
            )
        })
        .unwrap_or_else(|e| panic!("bench geometry: {e}"));

    let mut rows: Vec<(String, Stats, String)> = Vec::new();
    rows.push((
        "resample 500x500x4 into rotated frame, nearest".into(),
        measure(iters, || {
            black_box(map.resample(black_box(&rotated), Interpolation::Nearest));
        }),
        "target < 5 ms on one core".into(),
    ));
    rows.push((
        "resample 500x500x4 into rotated frame, bilinear".into(),
        measure(iters, || {
            black_box(map.resample(black_box(&rotated), Interpolation::Bilinear));
        }),
        "target < 5 ms on one core".into(),
    ));
    let mut reused = map.resample(&rotated, Interpolation::Nearest);
    rows.push((
        "resample_into (buffers reused), nearest".into(),
        measure(iters, || {
            black_box(map.resample_into(&mut reused, Interpolation::Nearest));
        }),
        "steady state of a fusion loop".into(),
    ));
    rows.push((
        "resample_into (buffers reused), bilinear".into(),
        measure(iters, || {
            black_box(map.resample_into(&mut reused, Interpolation::Bilinear));
        }),
        "steady state of a fusion loop".into(),
    ));
    let elevation = map.layer("elevation").unwrap_or_default().to_vec();
    rows.push((
        "median 5x5, 500x500 layer".into(),
        measure(iters / 2, || {
            black_box(gridmap::filter::median_5x5(black_box(&elevation), 500, 500));
        }),
        "the paper's output filter".into(),
    ));
    rows.push((
        "nearest-neighbour inpainting, 500x500 layer".into(),
        measure(iters, || {
            let mut d = elevation.clone();
            black_box(gridmap::filter::inpaint_nearest(&mut d, 500, 500, None));
        }),
        format!(
            "{} unknown cells",
            elevation.iter().filter(|v| v.is_nan()).count()
        ),
    ));
    rows.push((
        "to foxglove.Grid + encode, 500x500x4".into(),
        measure(iters, || {
            black_box(prost::Message::encode_to_vec(&map.to_grid("odom")));
        }),
        "4 MB message".into(),
    ));
    let semantic = map.layer("reliability").unwrap_or_default().to_vec();
    let cfg = gridmap::risk::RiskConfig::default();
    let risk = || {
        black_box(gridmap::risk::compute(
            black_box(&elevation),
            500,
            500,
            0.2,
            Some(&semantic),
            None,
            &cfg,
        ))
        .ok();
    };
    let one_thread = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap_or_else(|e| panic!("rayon pool: {e}"));
    rows.push((
        "risk::compute 500x500, one thread".into(),
        measure(iters / 2, || one_thread.install(risk)),
        "every risk layer + CVaR wheel risk".into(),
    ));
    rows.push((
        "risk::compute 500x500, all threads".into(),
        measure(iters / 2, risk),
        format!(
            "{} rayon threads; target < 20 ms on 2 cores",
            rayon::current_num_threads()
        ),
    ));
    let grid = map.to_grid("odom");
    rows.push((
        "foxglove.Grid to GridMap, 500x500x4".into(),
        measure(iters, || {
            black_box(GridMap::from_grid(black_box(&grid), MapFrame::YawFixed).ok());
        }),
        String::new(),
    ));

    println!(
        "\n### gridmap (one thread unless the row says otherwise{})\n",
        if quick { ", quick" } else { "" }
    );
    println!("| benchmark | median ms | p10 ms | p90 ms | iters | notes |");
    println!("|---|---:|---:|---:|---:|---|");
    for (name, s, note) in &rows {
        println!(
            "| {name} | {:.2} | {:.2} | {:.2} | {} | {note} |",
            ms(s.median),
            ms(s.p10),
            ms(s.p90),
            s.iters
        );
    }
    let nearest = ms(rows[0].1.median);
    let bilinear = ms(rows[1].1.median);
    println!(
        "\nratio bilinear / nearest resample: {:.2}",
        bilinear / nearest
    );
}
