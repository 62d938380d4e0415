#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The PointPillars LiDAR encoder (paper Section III-D): shapes at the presets and on odd grids,
//! the decorated features against hand-computed values, dropped points, permutation invariance,
//! gradients, locality and the parameter count of the paper preset.
#![allow(missing_docs)]

mod common;

use roadrunner::bev_pool::BevGrid;
use roadrunner::config::{ModelConfig, PillarsConfig};
use roadrunner::pointpillars::{
    PillarsError, PointPillars, decorate, decorate_batch, points_in_grid,
};
use tch::{Device, Kind, Tensor, nn};

fn floats(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(t.to_kind(Kind::Double).reshape([-1])).unwrap()
}

fn ints(t: &Tensor) -> Vec<i64> {
    Vec::<i64>::try_from(t.reshape([-1])).unwrap()
}

/// Uniform points over the grid's footprint and 10 % beyond (so some fall outside), heights
/// -2 m to 3 m, intensity 0–255, N x 4 f32.
fn uniform_points(n: i64, grid: &BevGrid) -> Tensor {
    let opts = (Kind::Float, Device::Cpu);
    let half_x = grid.cols as f64 * grid.resolution / 2.0 * 1.1;
    let half_y = grid.rows as f64 * grid.resolution / 2.0 * 1.1;
    let x = Tensor::rand([n, 1], opts) * (2.0 * half_x) - half_x;
    let y = Tensor::rand([n, 1], opts) * (2.0 * half_y) - half_y;
    let z = Tensor::rand([n, 1], opts) * 5.0 - 2.0;
    let i = Tensor::rand([n, 1], opts) * 255.0;
    Tensor::cat(&[x, y, z, i], 1)
}

/// A spinning-LiDAR-like scan: denser near the sensor (range 2 m + 38 m · u²), ground at about
/// -1.5 m with some clutter above it.
fn scan_points(n: i64) -> Tensor {
    let opts = (Kind::Float, Device::Cpu);
    let u = Tensor::rand([n, 1], opts);
    let r = &u * &u * 38.0 + 2.0;
    let a = Tensor::rand([n, 1], opts) * (2.0 * std::f64::consts::PI);
    let x = &r * a.cos();
    let y = &r * a.sin();
    let z = Tensor::randn([n, 1], opts) * 0.5 - 1.5;
    let i = Tensor::rand([n, 1], opts) * 255.0;
    Tensor::cat(&[x, y, z, i], 1)
}

fn cpu() -> (PillarsConfig, BevGrid) {
    let c = ModelConfig::cpu();
    (c.pillars.clone(), c.grid())
}

fn build(cfg: &PillarsConfig, grid: BevGrid) -> (nn::VarStore, PointPillars) {
    let vs = nn::VarStore::new(Device::Cpu);
    let pp = PointPillars::new(&vs.root(), cfg, grid);
    (vs, pp)
}

fn eval(pp: &PointPillars, points: &[Tensor]) -> Tensor {
    tch::no_grad(|| pp.forward_t(points, false).unwrap())
}

/// Sets the batch-norm statistics to something other than their initial 0 / 1, so eval mode is
/// not accidentally the identity.
fn perturb_statistics(vs: &nn::VarStore) {
    tch::no_grad(|| {
        for (name, mut t) in vs.variables() {
            if name.ends_with(".running_mean") {
                t.copy_(&(Tensor::randn_like(&t) * 0.1));
            } else if name.ends_with(".running_var") {
                t.copy_(&(Tensor::rand_like(&t) + 0.5));
            }
        }
    });
}

#[test]
fn cpu_preset_output_shape_and_sample_independence() {
    tch::manual_seed(1);
    let (cfg, grid) = cpu();
    assert_eq!((grid.rows, grid.cols), (128, 128));
    let (vs, pp) = build(&cfg, grid);
    perturb_statistics(&vs);
    assert_eq!(pp.out_channels(), 48);
    let a = uniform_points(3000, &grid);
    let empty = Tensor::zeros([0, 4], (Kind::Float, Device::Cpu));
    let out = eval(&pp, &[a.shallow_clone(), empty.shallow_clone()]);
    assert_eq!(out.size(), [2, 48, 128, 128]);
    // In eval mode a sample's output does not depend on the others in its batch.
    let alone_a = eval(&pp, std::slice::from_ref(&a));
    let alone_e = eval(&pp, std::slice::from_ref(&empty));
    assert!(common::max_abs_diff(&out.narrow(0, 0, 1), &alone_a) < 1e-5);
    assert!(common::max_abs_diff(&out.narrow(0, 1, 1), &alone_e) < 1e-5);
    // With no input at all the map far from the borders (beyond the zero padding's reach) is
    // periodic with the backbone's total stride, 8 cells: the stride-4 and stride-2 transposed
    // convolutions give every position within their kernel its own weights.
    let inner = |r: i64, c: i64| alone_e.narrow(2, r, 16).narrow(3, c, 16);
    assert!(common::max_abs_diff(&inner(52, 52), &inner(60, 52)) < 1e-5);
    assert!(common::max_abs_diff(&inner(52, 52), &inner(52, 60)) < 1e-5);
    // Points do show: the two samples differ.
    assert!(common::max_abs_diff(&alone_a, &alone_e) > 1e-3);
}

#[test]
fn odd_grids_give_the_grid_size() {
    tch::manual_seed(2);
    let (cfg, _) = cpu();
    for (rows, cols) in [(50, 38), (37, 21)] {
        let grid = BevGrid {
            rows,
            cols,
            resolution: 0.5,
            z_min: -3.0,
            z_max: 5.0,
        };
        let (_vs, pp) = build(&cfg, grid);
        let batch = [
            uniform_points(400, &grid),
            Tensor::zeros([0, 4], (Kind::Float, Device::Cpu)),
            uniform_points(37, &grid),
        ];
        for train in [false, true] {
            let out = pp.forward_t(&batch, train).unwrap();
            assert_eq!(
                out.size(),
                [3, 48, rows, cols],
                "{rows} x {cols}, train {train}"
            );
            assert!(out.isfinite().all().int64_value(&[]) == 1);
        }
    }
}

#[test]
fn points_in_grid_drop_only_what_the_encoder_drops() {
    tch::manual_seed(5);
    let (cfg, grid) = cpu();
    let (vs, pp) = build(&cfg, grid);
    perturb_statistics(&vs);
    // Half of a uniform cloud over 1.5x the footprint lies outside; add heights above the band
    // and a NaN intensity.
    let pts = uniform_points(4000, &grid) * Tensor::from_slice(&[1.4f32, 1.4, 1.0, 1.0]);
    let _ = pts.narrow(0, 0, 10).narrow(1, 2, 1).fill_(30.0);
    let _ = pts.narrow(0, 10, 1).narrow(1, 3, 1).fill_(f64::NAN);
    let kept = points_in_grid(&pts, &grid).unwrap();
    let n = kept.size()[0];
    assert!((1000..3000).contains(&n), "kept {n} of 4000");
    assert_eq!(kept.kind(), Kind::Float);
    let full = decorate(&pts, &grid, 255.0).unwrap();
    let part = decorate(&kept, &grid, 255.0).unwrap();
    assert_eq!(full.point_count(), n);
    assert_eq!(floats(full.features()), floats(part.features()));
    assert_eq!(ints(full.cells()), ints(part.cells()));
    assert_eq!(ints(full.lengths()), ints(part.lengths()));
    // So the encoder's output is the same to the bit.
    let a = eval(&pp, &[pts]);
    let b = eval(&pp, &[kept]);
    assert_eq!(common::max_abs_diff(&a, &b), 0.0);
}

#[test]
fn decorated_features_match_hand_computation() {
    // 4 x 4 cells of 1 m centred on the origin: column = floor(x + 2), row = floor(y + 2).
    let grid = BevGrid {
        rows: 4,
        cols: 4,
        resolution: 1.0,
        z_min: -5.0,
        z_max: 5.0,
    };
    let nan = f64::NAN;
    #[rustfmt::skip]
    let pts = [
        0.25, 0.5, 1.0, 51.0,   // 0: cell (row 2, col 2), rank 10
        -1.5, -1.75, 0.0, 0.0,  // 1: cell (0, 0), rank 0, alone
        0.75, 0.25, 2.0, 102.0, // 2: rank 10
        9.0, 0.0, 0.0, 10.0,    // 3: outside the grid
        0.8, 0.9, -0.5, 255.0,  // 4: rank 10
        0.1, 0.1, 7.0, 5.0,     // 5: above the height band
        nan, 0.1, 0.1, 5.0,     // 6: NaN coordinate
        0.1, 0.1, 0.1, nan,     // 7: NaN intensity
        0.1, 0.1, 5.0, 5.0,     // 8: z = z_max, exclusive
    ];
    let points = Tensor::from_slice(&pts).view([9, 4]);
    let p = decorate(&points, &grid, 255.0).unwrap();
    assert_eq!(p.point_count(), 4);
    assert_eq!(p.pillar_count(), 2);
    assert_eq!(ints(p.order()), [1, 0, 2, 4]);
    assert_eq!(ints(p.pillar()), [0, 1, 1, 1]);
    assert_eq!(ints(p.lengths()), [1, 3]);
    assert_eq!(ints(p.cells()), [0, 10]);
    // Pillar 10: mean x = (0.25 + 0.75 + 0.8) / 3 = 0.6, mean y = (0.5 + 0.25 + 0.9) / 3 = 0.55,
    // mean z = (1 + 2 - 0.5) / 3 = 5/6; centre x = (2 + 0.5 - 2) · 1 = 0.5, centre y = 0.5.
    // Pillar 0: a single point, so the mean offsets are 0; centre (0 + 0.5 - 2) = -1.5.
    let mz = 2.5 / 3.0;
    #[rustfmt::skip]
    let want = [
        -1.5, -1.75, 0.0, 0.0, 0.0, 0.0, 0.0, -1.5 + 1.5, -1.75 + 1.5,
        0.25, 0.5, 1.0, 0.2, 0.25 - 0.6, 0.5 - 0.55, 1.0 - mz, 0.25 - 0.5, 0.5 - 0.5,
        0.75, 0.25, 2.0, 0.4, 0.75 - 0.6, 0.25 - 0.55, 2.0 - mz, 0.75 - 0.5, 0.25 - 0.5,
        0.8, 0.9, -0.5, 1.0, 0.8 - 0.6, 0.9 - 0.55, -0.5 - mz, 0.8 - 0.5, 0.9 - 0.5,
    ];
    assert_eq!(p.features().size(), [4, 9]);
    let got = floats(p.features());
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!(
            (g - w).abs() < 1e-12,
            "feature {} of point {}: {g} vs {w}",
            i % 9,
            i / 9
        );
    }

    // In a batch the second sample's pillars are offset by one grid (16 cells) and its points
    // by the first sample's 9.
    let b = decorate_batch(
        &[points.shallow_clone(), points.shallow_clone()],
        &grid,
        255.0,
    )
    .unwrap();
    assert_eq!(ints(b.cells()), [0, 10, 16, 26]);
    assert_eq!(ints(b.order()), [1, 0, 2, 4, 10, 9, 11, 13]);
    assert_eq!(ints(b.pillar()), [0, 1, 1, 1, 2, 3, 3, 3]);
    let got2 = floats(&b.features().narrow(0, 4, 4));
    assert_eq!(got2, got);
}

#[test]
fn dropped_points_do_not_change_the_output() {
    tch::manual_seed(3);
    let (cfg, _) = cpu();
    let grid = BevGrid {
        rows: 48,
        cols: 40,
        resolution: 0.5,
        z_min: -3.0,
        z_max: 5.0,
    };
    let (vs, pp) = build(&cfg, grid);
    perturb_statistics(&vs);
    let good = uniform_points(2000, &grid);
    let nan = f32::NAN;
    let inf = f32::INFINITY;
    // Edges are exclusive above: x = cols · res / 2 = 10 is column 40, y = 12 is row 48.
    #[rustfmt::skip]
    let bad = Tensor::from_slice(&[
        100.0f32, 0.0, 0.0, 10.0,
        -10.01, 0.0, 0.0, 10.0,
        10.0, 0.0, 0.0, 10.0,
        0.0, 12.0, 0.0, 10.0,
        0.0, -30.0, 0.0, 10.0,
        1.0, 1.0, 5.0, 10.0,
        1.0, 1.0, -3.5, 10.0,
        1.0, 1.0, 25.0, 10.0,
        nan, 1.0, 0.0, 10.0,
        1.0, nan, 0.0, 10.0,
        1.0, 1.0, nan, 10.0,
        1.0, 1.0, 0.0, nan,
        1.0, 1.0, 0.0, inf,
        inf, 1.0, 0.0, 10.0,
    ])
    .view([14, 4]);
    // Interleaved, keeping the good points' relative order (so every reduction sees the same
    // values in the same order and the result is bit-identical).
    let mixed = Tensor::cat(
        &[
            bad.narrow(0, 0, 5),
            good.narrow(0, 0, 700),
            bad.narrow(0, 5, 5),
            good.narrow(0, 700, 1300),
            bad.narrow(0, 10, 4),
        ],
        0,
    );
    let empty = Tensor::zeros([0, 4], (Kind::Float, Device::Cpu));
    let clean = eval(&pp, &[good.shallow_clone(), empty]);
    let dirty = eval(&pp, &[mixed, bad.shallow_clone()]);
    assert_eq!(common::max_abs_diff(&clean, &dirty), 0.0);
    assert_eq!(decorate(&bad, &grid, 255.0).unwrap().point_count(), 0);
}

#[test]
fn shuffling_points_changes_nothing() {
    tch::manual_seed(4);
    let (cfg, grid) = cpu();
    // Dense enough that many pillars hold several points.
    let small = BevGrid {
        rows: 64,
        cols: 64,
        ..grid
    };
    let (vs, pp_small) = build(&cfg, small);
    perturb_statistics(&vs);
    let points = uniform_points(20_000, &small);
    let perm = Tensor::randperm(20_000, (Kind::Int64, Device::Cpu));
    let shuffled = points.index_select(0, &perm);
    let a = eval(&pp_small, std::slice::from_ref(&points));
    let b = eval(&pp_small, std::slice::from_ref(&shuffled));
    let d = common::max_abs_diff(&a, &b);
    assert!(d < 1e-5, "max |diff| {d}");
    assert!(a.abs().max().double_value(&[]) > 1e-2);
}

#[test]
fn gradients_reach_every_weight_in_training() {
    tch::manual_seed(5);
    let (cfg, _) = cpu();
    let grid = BevGrid {
        rows: 40,
        cols: 36,
        resolution: 0.5,
        z_min: -3.0,
        z_max: 5.0,
    };
    let (vs, pp) = build(&cfg, grid);
    let batch = [uniform_points(1500, &grid), uniform_points(900, &grid)];
    let out = pp.forward_t(&batch, true).unwrap();
    (&out * Tensor::randn_like(&out))
        .sum(Kind::Float)
        .backward();
    let mut weights = 0;
    for (name, t) in vs.variables() {
        if !name.ends_with(".weight") || name.ends_with("bn.weight") {
            continue;
        }
        weights += 1;
        let g = t.grad();
        assert!(g.defined(), "{name} has no gradient");
        let s = g.abs().sum(Kind::Double).double_value(&[]);
        assert!(s > 0.0 && s.is_finite(), "{name}: |grad| sum {s}");
    }
    // PFN linear + every 3x3 conv + the three upsampling branches.
    let convs: i64 = cfg.block_layers.iter().sum();
    assert_eq!(weights, 1 + convs + 3);
    // Training mode moved the batch-norm statistics away from 0 / 1.
    let rm = vs.variables()["pfn.bn.running_mean"]
        .abs()
        .sum(Kind::Double);
    assert!(rm.double_value(&[]) > 0.0);
}

/// Learnable parameters: the trainable variables (batch-norm running statistics are not).
fn trainable(cfg: &PillarsConfig, grid: BevGrid) -> (i64, i64) {
    let (vs, _pp) = build(cfg, grid);
    let n: i64 = vs
        .trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum();
    let by_name: i64 = vs
        .variables()
        .iter()
        .filter(|(k, _)| !k.ends_with(".running_mean") && !k.ends_with(".running_var"))
        .map(|(_, t)| t.numel() as i64)
        .sum();
    (n, by_name)
}

#[test]
fn parameter_counts_at_the_presets() {
    // Paper preset (pfn 64, blocks [64, 128, 256], layers [4, 6, 6], up 32); a BN layer of c
    // channels has 2c learnable values:
    //   PFN      9·64 + 2·64                                        =       704
    //   block0   4·(64·64·9) + 4·2·64       = 147456 + 512          =   147 968
    //   block1   64·128·9 + 5·(128·128·9) + 6·2·128
    //            = 73728 + 737280 + 1536                            =   812 544
    //   block2   128·256·9 + 5·(256·256·9) + 6·2·256
    //            = 294912 + 2949120 + 3072                          = 3 247 104
    //   up0      64·32·1·1 + 2·32           = 2048 + 64             =     2 112
    //   up1      128·32·2·2 + 2·32          = 16384 + 64            =    16 448
    //   up2      256·32·4·4 + 2·32          = 131072 + 64           =   131 136
    //   total                                                       = 4 358 016
    // against the paper's "4.4 M PointPillars" (Section III-D).
    let paper = ModelConfig::paper();
    assert_eq!(
        trainable(&paper.pillars, paper.grid()),
        (4_358_016, 4_358_016)
    );
    // CPU preset (pfn 32, blocks [32, 64, 96], layers [2, 3, 3], up 16):
    //   PFN      9·32 + 64                                          =       352
    //   block0   2·(32·32·9) + 2·64         = 18432 + 128           =    18 560
    //   block1   32·64·9 + 2·(64·64·9) + 3·128 = 18432 + 73728 + 384 =    92 544
    //   block2   64·96·9 + 2·(96·96·9) + 3·192 = 55296 + 165888 + 576 =  221 760
    //   up0      32·16 + 32 = 544; up1  64·16·4 + 32 = 4128; up2  96·16·16 + 32 = 24 608
    //   total                                                       =   362 496
    let c = ModelConfig::cpu();
    assert_eq!(trainable(&c.pillars, c.grid()), (362_496, 362_496));
    // The count does not depend on the grid (the encoder is fully convolutional).
    let odd = BevGrid {
        rows: 50,
        cols: 38,
        ..c.grid()
    };
    assert_eq!(trainable(&c.pillars, odd).0, 362_496);
}

#[test]
fn moving_a_pillar_changes_only_its_neighbourhood() {
    tch::manual_seed(6);
    let (cfg, grid) = cpu();
    let (vs, pp) = build(&cfg, grid);
    perturb_statistics(&vs);
    // Cell (row, col) centre in metres: ((col + 0.5 - 64) · 0.4, (row + 0.5 - 64) · 0.4).
    let at = |row: f32, col: f32| {
        Tensor::from_slice(&[
            (col + 0.5 - 64.0) * 0.4,
            (row + 0.5 - 64.0) * 0.4,
            0.3,
            180.0,
        ])
        .view([1, 4])
    };
    // Background clutter in the lower-left quadrant only (rows and cols 0..40 → −25.6..−9.6 m).
    let bg = Tensor::rand([500, 4], (Kind::Float, Device::Cpu))
        * Tensor::from_slice(&[16.0f32, 16.0, 2.0, 255.0])
        + Tensor::from_slice(&[-25.6f32, -25.6, -1.0, 0.0]);
    let before = Tensor::cat(&[bg.shallow_clone(), at(60.0, 20.0)], 0);
    let after = Tensor::cat(&[bg, at(110.0, 110.0)], 0);
    let a = eval(&pp, &[before]);
    let b = eval(&pp, &[after]);
    let diff = (&a - &b).abs().amax([0, 1].as_slice(), false); // rows x cols
    let window =
        |r: i64, c: i64, h: i64| diff.narrow(0, r - h, 2 * h + 1).narrow(1, c - h, 2 * h + 1);
    let near_old = window(60, 20, 2).max().double_value(&[]);
    let near_new = window(110, 110, 2).max().double_value(&[]);
    assert!(near_old > 1e-3, "old location changed by {near_old}");
    assert!(near_new > 1e-3, "new location changed by {near_new}");
    // Beyond the receptive field (about 45 cells at this preset) nothing changes: (10, 110) is
    // 90 cells from the old place and 100 from the new one.
    let far = window(10, 110, 8).max().double_value(&[]);
    assert!(far < 1e-6, "far region changed by {far}");
}

#[test]
fn bad_input_is_a_typed_error() {
    let (cfg, _) = cpu();
    let grid = BevGrid {
        rows: 16,
        cols: 16,
        resolution: 0.5,
        z_min: -3.0,
        z_max: 5.0,
    };
    let (_vs, pp) = build(&cfg, grid);
    let ok = Tensor::zeros([3, 4], (Kind::Float, Device::Cpu));
    let cases = [
        Tensor::zeros([3, 3], (Kind::Float, Device::Cpu)),
        Tensor::zeros([3, 4], (Kind::Int64, Device::Cpu)),
        Tensor::zeros([12], (Kind::Float, Device::Cpu)),
    ];
    for bad in cases {
        let err = pp.forward_t(&[ok.shallow_clone(), bad], false).unwrap_err();
        assert!(
            matches!(err, PillarsError::Shape { sample: 1, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("points[1]"), "{err}");
    }
    assert!(matches!(
        pp.forward_t(&[], false),
        Err(PillarsError::EmptyBatch)
    ));
    let bad_grid = BevGrid {
        resolution: 0.0,
        ..grid
    };
    assert!(matches!(
        decorate(&ok, &bad_grid, 255.0),
        Err(PillarsError::Config(_))
    ));
    assert!(matches!(
        decorate(&ok, &grid, 0.0),
        Err(PillarsError::Config(_))
    ));
    if tch::Cuda::is_available() {
        let err = pp
            .forward_t(&[ok.to_device(Device::Cuda(0))], false)
            .unwrap_err();
        assert!(
            matches!(err, PillarsError::Device { sample: 0, .. }),
            "{err}"
        );
    }
}

/// Forward time of the cpu preset on a ~30,000-point scan (eval, no_grad). Run with
/// `cargo test -p rr-roadrunner --release --test pointpillars -- --ignored --nocapture`.
#[test]
#[ignore = "timing, prints only"]
fn cpu_preset_forward_timing() {
    tch::manual_seed(7);
    let (cfg, grid) = cpu();
    let (_vs, pp) = build(&cfg, grid);
    let scan = scan_points(30_000);
    let kept = decorate(&scan, &grid, 255.0).unwrap();
    println!(
        "threads {}, {} of 30000 points kept in {} pillars",
        tch::get_num_threads(),
        kept.point_count(),
        kept.pillar_count()
    );
    let _ = eval(&pp, std::slice::from_ref(&scan));
    let mut times = Vec::new();
    for _ in 0..7 {
        let t = std::time::Instant::now();
        let out = eval(&pp, std::slice::from_ref(&scan));
        times.push(t.elapsed().as_secs_f64() * 1e3);
        assert_eq!(out.size(), [1, 48, 128, 128]);
    }
    let t = std::time::Instant::now();
    let _ = tch::no_grad(|| decorate(&scan, &grid, 255.0).unwrap());
    let dec = t.elapsed().as_secs_f64() * 1e3;
    times.sort_by(f64::total_cmp);
    println!(
        "cpu preset forward (ms): min {:.1}, median {:.1}, max {:.1}; decorate alone {dec:.1}",
        times[0],
        times[times.len() / 2],
        times[times.len() - 1]
    );
}
