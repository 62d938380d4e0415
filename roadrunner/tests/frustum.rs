//! The lift geometry against FACTS.md's test vector and a hand-computed projection.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use roadrunner::frustum::{CameraGeometry, FrustumConfig, FrustumError, frustum_in_base};

#[test]
fn facts_test_vector() {
    // 128 x 352 image, /16, depth [4, 45) step 1 → D = 41, frustum 41 x 8 x 22: 7,216 points.
    let cfg = FrustumConfig {
        image_height: 128,
        image_width: 352,
        downsample: 16,
        depth_min: 4.0,
        depth_max: 45.0,
        depth_step: 1.0,
    };
    assert_eq!(cfg.depth_bins(), 41);
    assert_eq!(cfg.feature_size(), (8, 22));
    assert_eq!(cfg.points_per_camera(), 7_216);
    let f = cfg.frustum().unwrap();
    assert_eq!(f.size(), [41, 8, 22, 3]);
    // The last feature pixel sits on the last image pixel (351, 127), at the last depth 44 m.
    let last = Vec::<f64>::try_from(f.get(40).get(7).get(21)).unwrap();
    assert_eq!(last, [351.0 * 44.0, 127.0 * 44.0, 44.0]);
    let first = Vec::<f64>::try_from(f.get(0).get(0).get(0)).unwrap();
    assert_eq!(first, [0.0, 0.0, 4.0]);
}

#[test]
fn paper_setting() {
    // Section III-E: 24 x 32 features, 4 cameras, N_D = 230 (4 m to 50 m every 0.2 m). The paper
    // (and FACTS.md after it) gives the product as 353,280, but 24 · 32 · 4 · 230 = 706,560;
    // 353,280 would be N_D = 115 (0.4 m spacing) or two cameras.
    let cfg = FrustumConfig::paper();
    assert_eq!(cfg.depth_bins(), 230);
    assert_eq!(cfg.feature_size(), (24, 32));
    assert_eq!(cfg.points_per_camera(), 176_640);
    assert_eq!(4 * cfg.points_per_camera(), 706_560);
}

#[test]
fn lifts_through_intrinsics_and_extrinsics() {
    let cfg = FrustumConfig {
        image_height: 64,
        image_width: 96,
        downsample: 16,
        depth_min: 2.0,
        depth_max: 4.0,
        depth_step: 1.0,
    };
    // Forward-looking camera: optical z → base x, optical x → base −y, optical y → base −z.
    let cam = CameraGeometry {
        intrinsics: [[100.0, 0.0, 47.5], [0.0, 90.0, 31.5], [0.0, 0.0, 1.0]],
        rotation: [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]],
        translation: [1.0, 0.0, 1.5],
    };
    let f = cfg.frustum().unwrap();
    let p = frustum_in_base(&f, &cam).unwrap();
    assert_eq!(p.size(), [2, 4, 6, 3]);
    // Feature pixel (row 3, col 5) = image (u, v) = (95, 63) at depth 3 m.
    let got = Vec::<f64>::try_from(p.get(1).get(3).get(5)).unwrap();
    let (xn, yn) = ((95.0 - 47.5) / 100.0, (63.0 - 31.5) / 90.0);
    let want = [1.0 + 3.0, -(xn * 3.0), 1.5 - yn * 3.0];
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() < 1e-12, "{got:?} vs {want:?}");
    }
    let singular = CameraGeometry {
        intrinsics: [[0.0; 3]; 3],
        ..cam
    };
    assert!(matches!(
        frustum_in_base(&f, &singular),
        Err(FrustumError::Singular(_))
    ));
    let empty = FrustumConfig {
        depth_max: 2.0,
        ..cfg
    };
    assert!(matches!(empty.frustum(), Err(FrustumError::Config(_))));
}
