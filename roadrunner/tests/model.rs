//! The whole network: parameter counts at the paper preset, shapes and ranges at the cpu
//! preset, the residual elevation head, the splat on a real frame's plan against scatter-add,
//! and bad input (missing camera, wrong image size, unknown camera, wrong prior).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use roadrunner::bev_pool::scatter_add_reference;
use roadrunner::config::{Ablation, ModelConfig};
use roadrunner::frustum::CameraGeometry;
use roadrunner::lift::frame_plan;
use roadrunner::model::{ImageInput, ModelError, RoadRunnerNet};
use roadrunner::synthetic;
use tch::{Device, Kind, Tensor};

fn max_abs(t: &Tensor) -> f64 {
    t.abs().max().double_value(&[])
}

#[test]
fn paper_preset_parameter_counts_are_near_the_papers() {
    let net = RoadRunnerNet::new(&ModelConfig::paper(), None, Device::Cpu).unwrap();
    let c = net.parameter_counts();
    println!("{c:?}");
    // Lite0 stem + blocks (roadrunner/README.md).
    assert_eq!(c.trunk, 2_958_848);
    // LSS: up block 432 → 512 (3x3, no bias, + BN) and 512 → 512, then the 1x1 depth head
    // 512 → 230 + 328 with bias: 1,990,656 + 1,024 + 2,359,296 + 1,024 + 286,254.
    assert_eq!(c.lift_splat, 4_638_254);
    // PointPillars (tests/pointpillars.rs has the breakdown).
    assert_eq!(c.pointpillars, 4_358_016);
    // Paper: 4.6 M LSS, 4.4 M PointPillars, 9.8 M decoders (Section III-E).
    let near = |v: i64, paper: f64| ((v as f64 / 1e6) - paper).abs() / paper < 0.08;
    assert!(near(c.lift_splat, 4.6) && near(c.pointpillars, 4.4));
    assert!(near(c.decoders, 9.8), "decoders {}", c.decoders);
}

#[test]
fn cpu_forward_has_the_grid_shape_and_starts_from_the_prior() {
    let cfg = ModelConfig::cpu();
    let net = RoadRunnerNet::new(&cfg, None, Device::Cpu).unwrap();
    let frames = [
        synthetic::frame(&cfg, 20_000, 1),
        synthetic::frame(&cfg, 5_000, 2),
    ];
    let (input, flags) = net.prepare(&frames).unwrap();
    assert!(flags.iter().all(|f| f.missing_cameras.is_empty()));
    let (out, times) = net.forward_t(&input, false).unwrap();
    assert_eq!(out.elevation.size(), [2, 1, 128, 128]);
    assert_eq!(out.traversability.size(), [2, 1, 128, 128]);
    let t = &out.traversability;
    assert!(t.min().double_value(&[]) >= 0.0 && t.max().double_value(&[]) <= 1.0);
    // The elevation head starts at zero, so the first prediction is the prior itself:
    // -1.6 m · 0.05 normalised, back to -1.6 m.
    assert!(max_abs(&(&out.elevation + 1.6)) < 1e-5);
    assert!(times.trunk_ms > 0.0 && times.decoders_ms > 0.0);
    // Predict applies the median filter; on a constant prior it changes nothing.
    let (p, _) = net.predict(&input).unwrap();
    assert!(max_abs(&(&p.elevation + 1.6)) < 1e-5);
}

#[test]
fn lifted_depth_is_a_distribution_and_the_splat_equals_scatter_add() {
    let cfg = ModelConfig::cpu();
    let net = RoadRunnerNet::new(&cfg, None, Device::Cpu).unwrap();
    let frame = synthetic::frame(&cfg, 100, 3);
    let (input, _) = net.prepare(std::slice::from_ref(&frame)).unwrap();
    let Some(ImageInput::Images(img)) = &input.images else {
        panic!("images expected")
    };
    let feats = net.trunk_features(img).unwrap();
    let encoder = roadrunner::lift::CameraEncoder::new(
        &tch::nn::VarStore::new(Device::Cpu).root(),
        cfg.lss_up_channels,
        cfg.frustum().depth_bins(),
        cfg.image_channels,
    );
    let lifted = encoder
        .lift(&feats.reduction_4, &feats.reduction_5, 1, false)
        .unwrap();
    assert_eq!(lifted.features.size(), [1, 4 * 64 * 8 * 11, 32]);
    let sums = lifted
        .depth
        .sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
    assert!(max_abs(&(sums - 1.0)) < 1e-5);
    // The frame's plan against a plain scatter-add of the same ranks, values and gradients.
    let fr = cfg.frustum().frustum().unwrap();
    let geoms: Vec<Option<CameraGeometry>> = frame
        .cameras
        .iter()
        .map(|c| {
            let m = c.camera_to_base;
            Some(CameraGeometry {
                intrinsics: c.intrinsics,
                rotation: [
                    [m[0][0], m[0][1], m[0][2]],
                    [m[1][0], m[1][1], m[1][2]],
                    [m[2][0], m[2][1], m[2][2]],
                ],
                translation: [m[0][3], m[1][3], m[2][3]],
            })
        })
        .collect();
    let grid = cfg.grid();
    let plan = frame_plan(&fr, &geoms, &grid).unwrap();
    let pts: Vec<Tensor> = geoms
        .iter()
        .map(|g| {
            roadrunner::frustum::frustum_in_base(&fr, g.as_ref().unwrap())
                .unwrap()
                .reshape([-1, 3])
        })
        .collect();
    let ranks = grid.cell_ranks(&Tensor::cat(&pts, 0)).unwrap();
    // Most of the frustum lands in the 51 m grid (the far bins past its corners do not).
    let kept = plan.kept_points() as f64 / plan.points() as f64;
    assert!(kept > 0.5 && kept < 1.0, "kept {kept}");
    let x = lifted.features.detach().set_requires_grad(true);
    let a = plan.pool(&x).unwrap();
    let b = scatter_add_reference(&x, &ranks, grid.rows, grid.cols).unwrap();
    assert!(max_abs(&(&a - &b)) < 1e-5);
    let w = Tensor::randn(a.size(), (Kind::Float, Device::Cpu));
    let ga = Tensor::run_backward(&[(&a * &w).sum(Kind::Float)], &[&x], true, false);
    let gb = Tensor::run_backward(&[(&b * &w).sum(Kind::Float)], &[&x], false, false);
    assert!(max_abs(&(&ga[0] - &gb[0])) < 1e-5);
}

#[test]
fn a_missing_camera_is_flagged_and_the_rest_still_predicts() {
    let cfg = ModelConfig::cpu();
    let net = RoadRunnerNet::new(&cfg, None, Device::Cpu).unwrap();
    let full = synthetic::frame(&cfg, 10_000, 4);
    let mut partial = full.clone();
    partial.cameras[3].image = None;
    let (input, flags) = net.prepare(std::slice::from_ref(&partial)).unwrap();
    assert_eq!(flags[0].missing_cameras, vec![cfg.cameras[3].clone()]);
    let (input_full, _) = net.prepare(std::slice::from_ref(&full)).unwrap();
    // The rear camera's frustum points are gone from the plan (a quarter of the kept points).
    let (a, b) = (
        input.plans[0].kept_points(),
        input_full.plans[0].kept_points(),
    );
    assert!((b - a) as f64 / b as f64 > 0.2 && a > 0, "{a} vs {b}");
    let (out, _) = net.predict(&input).unwrap();
    assert!(out.traversability.isfinite().all().int64_value(&[]) == 1);
    // A camera missing from the frame altogether is treated the same way.
    let mut absent = full.clone();
    absent.cameras.remove(0);
    let (_, flags) = net.prepare(std::slice::from_ref(&absent)).unwrap();
    assert_eq!(flags[0].missing_cameras, vec![cfg.cameras[0].clone()]);
}

#[test]
fn bad_frames_are_refused_with_what_to_do() {
    let cfg = ModelConfig::cpu();
    let net = RoadRunnerNet::new(&cfg, None, Device::Cpu).unwrap();
    let good = synthetic::frame(&cfg, 1_000, 5);
    let msg = |f: &roadrunner::Frame| match net.prepare(std::slice::from_ref(f)) {
        Err(e @ ModelError::Frame { .. }) => e.to_string(),
        Err(e) => panic!("unexpected error kind {e}"),
        Ok(_) => panic!("accepted a bad frame"),
    };
    let mut f = good.clone();
    if let Some(img) = f.cameras[1].image.as_mut() {
        img.width = 512;
        img.height = 384;
        img.data = vec![0; 512 * 384 * 3];
    }
    let m = msg(&f);
    assert!(m.contains("512 x 384") && m.contains("176 x 128"), "{m}");
    let mut f = good.clone();
    f.cameras[2].name = "camera_roof".into();
    assert!(msg(&f).contains("camera_roof"));
    let mut f = good.clone();
    f.prior_elevation = Some(vec![0.0; 100]);
    assert!(msg(&f).contains("prior elevation has 100 cells"));
    let mut f = good.clone();
    f.cameras[0].intrinsics[0][0] = f64::NAN;
    assert!(msg(&f).contains("not finite"));
    // Unknown (NaN) prior cells take their nearest known cell's value (paper Section III-D)
    // rather than poisoning the decoder; a prior with no known cell is all 0.
    let mut f = good.clone();
    let cols = ModelConfig::cpu().grid_cols as usize;
    if let Some(p) = f.prior_elevation.as_mut() {
        p.fill(f32::NAN);
        p[0] = 0.25;
        p[cols * 10 + 100] = -0.5;
        p[cols * 11 + 100] = f32::INFINITY;
    }
    let (input, _) = net.prepare(std::slice::from_ref(&f)).unwrap();
    assert_eq!(input.prior.isnan().sum(Kind::Int64).int64_value(&[]), 0);
    let at = |r: i64, c: i64| input.prior.double_value(&[0, 0, r, c]);
    assert_eq!(at(0, 0), 0.25);
    assert_eq!(at(0, 3), 0.25);
    assert_eq!(at(10, 100), -0.5);
    assert_eq!(
        at(11, 100),
        -0.5,
        "an infinite cell is unknown, filled from its neighbour"
    );
    assert_eq!(at(12, 98), -0.5);
    assert_eq!(at(127, 127), -0.5);
    if let Some(p) = f.prior_elevation.as_mut() {
        p.fill(f32::NAN);
    }
    let (input, _) = net.prepare(std::slice::from_ref(&f)).unwrap();
    assert_eq!(input.prior.abs().sum(Kind::Double).double_value(&[]), 0.0);
}

#[test]
fn ablations_change_the_network() {
    let mut cfg = ModelConfig::cpu();
    let full = RoadRunnerNet::new(&cfg, None, Device::Cpu)
        .unwrap()
        .parameter_counts();
    cfg.ablation = Ablation::named("lidar-only").unwrap();
    let lidar = RoadRunnerNet::new(&cfg, None, Device::Cpu).unwrap();
    assert_eq!(lidar.parameter_counts().lift_splat, 0);
    // Without the camera branch the frame's images are not even needed.
    let mut f = synthetic::frame(&cfg, 3_000, 6);
    for c in &mut f.cameras {
        c.image = None;
    }
    let (input, _) = lidar.prepare(std::slice::from_ref(&f)).unwrap();
    let (out, _) = lidar.predict(&input).unwrap();
    assert_eq!(out.elevation.size(), [1, 1, 128, 128]);
    cfg.ablation = Ablation::named("camera-only").unwrap();
    let cam = RoadRunnerNet::new(&cfg, None, Device::Cpu).unwrap();
    assert_eq!(cam.parameter_counts().pointpillars, 0);
    let mut none = synthetic::frame(&cfg, 3_000, 6);
    for c in &mut none.cameras {
        c.image = None;
    }
    assert!(cam.prepare(std::slice::from_ref(&none)).is_err());
    cfg.ablation = Ablation::named("common-decoder").unwrap();
    let common = RoadRunnerNet::new(&cfg, None, Device::Cpu)
        .unwrap()
        .parameter_counts();
    assert!(common.decoders < full.decoders && common.decoders > full.decoders / 3);
}

#[test]
fn the_splat_plan_is_reused_while_the_calibration_stays() {
    let cfg = ModelConfig::cpu();
    let net = RoadRunnerNet::new(&cfg, None, Device::Cpu).unwrap();
    let mut cache = roadrunner::model::PlanCache::default();
    let a = synthetic::frame(&cfg, 1_000, 7);
    let b = synthetic::frame(&cfg, 2_000, 8);
    let (first, _) = net
        .prepare_cached(std::slice::from_ref(&a), &mut cache)
        .unwrap();
    let (again, _) = net
        .prepare_cached(std::slice::from_ref(&b), &mut cache)
        .unwrap();
    assert_eq!(cache.built, 1);
    assert_eq!(first.plans[0].order(), again.plans[0].order());
    // The vehicle pitches by a hair: a new calibration, a new plan.
    let mut c = a.clone();
    c.cameras[1].camera_to_base[2][3] += 0.01;
    let (moved, _) = net
        .prepare_cached(std::slice::from_ref(&c), &mut cache)
        .unwrap();
    assert_eq!(cache.built, 2);
    let (fresh, _) = net.prepare(std::slice::from_ref(&c)).unwrap();
    assert_eq!(moved.plans[0].cells(), fresh.plans[0].cells());
}
