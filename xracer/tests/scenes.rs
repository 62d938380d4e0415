//! X-Racer on constructed scenes scanned by the simulator's VLP-32C rig: each scene's elevation
//! and risk are what the crate docs' formulas predict.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3};
use sim::camera::SegmentationNoise;
use sim::camera::{CameraRenderer, CameraRigConfig, RenderConfig};
use sim::lidar::{DustConfig, LidarModel, LidarRig, SweepTime};
use sim::scene::{
    Hit, Material, OrientedBox, Plane, Ray, Scene, SemanticClass, Sphere, VerticalCylinder,
};
use xracer::{XRacer, XRacerConfig, XRacerMaps};

const EPOCH_NS: u64 = 1_700_000_000_000_000_000;

#[derive(Clone, Copy)]
enum Shape {
    Plane(Plane),
    Box(OrientedBox),
    Cylinder(VerticalCylinder),
    Sphere(Sphere),
}

struct TestScene {
    shapes: Vec<(Shape, SemanticClass)>,
}

impl Scene for TestScene {
    fn cast(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        let mut best: Option<(f64, Vector3<f64>, SemanticClass)> = None;
        for (s, class) in &self.shapes {
            let hit = match s {
                Shape::Plane(p) => p.intersect(ray, t_min, t_max),
                Shape::Box(b) => b.intersect(ray, t_min, t_max),
                Shape::Cylinder(c) => c.intersect(ray, t_min, t_max),
                Shape::Sphere(s) => s.intersect(ray, t_min, t_max),
            };
            if let Some((t, n)) = hit
                && best.is_none_or(|b| t < b.0)
            {
                best = Some((t, n, *class));
            }
        }
        best.map(|(t, normal, class)| Hit {
            t,
            point: ray.at(t),
            normal,
            material: Material {
                class,
                albedo: [0.4, 0.35, 0.3],
                reflectivity: 0.4,
                texture: 0.0,
            },
        })
    }

    fn sun_direction(&self) -> Vector3<f64> {
        Vector3::new(0.3, 0.2, 0.9).normalize()
    }

    fn sky_radiance(&self, _dir: &Vector3<f64>) -> [f32; 3] {
        [0.6, 0.7, 0.9]
    }
}

fn ground() -> (Shape, SemanticClass) {
    (
        Shape::Plane(Plane {
            normal: Vector3::z(),
            offset: 0.0,
        }),
        SemanticClass::Ground,
    )
}

fn aabb(min: [f64; 3], max: [f64; 3], class: SemanticClass) -> (Shape, SemanticClass) {
    let c = Vector3::new(
        0.5 * (min[0] + max[0]),
        0.5 * (min[1] + max[1]),
        0.5 * (min[2] + max[2]),
    );
    let h = Vector3::new(
        0.5 * (max[0] - min[0]),
        0.5 * (max[1] - min[1]),
        0.5 * (max[2] - min[2]),
    );
    (
        Shape::Box(OrientedBox {
            pose: Isometry3::from_parts(Translation3::from(c), UnitQuaternion::identity()),
            half_extents: h,
        }),
        class,
    )
}

/// How a test drives the rig.
struct Drive {
    /// Vehicle speed along +x, m/s.
    speed: f64,
    /// Range noise of the LiDARs, metres.
    range_noise_m: f64,
    /// Airborne dust.
    dust: bool,
    /// Render semantic cameras too.
    cameras: bool,
    /// Sweeps.
    sweeps: u64,
}

impl Default for Drive {
    /// Creeping forward at 2 m/s for a second: the rings sweep over the ground ahead, as they
    /// do on a driving vehicle, instead of leaving the gaps of a single standing scan.
    fn default() -> Self {
        Self {
            speed: 2.0,
            range_noise_m: 0.0,
            dust: false,
            cameras: false,
            sweeps: 10,
        }
    }
}

/// Scans `scene` with the three-LiDAR rig (and optionally the cameras) and returns X-Racer's
/// maps after the last sweep, with the stack for its statistics.
fn run(scene: &TestScene, drive: &Drive, config: XRacerConfig) -> (XRacerMaps, XRacer) {
    let mut model = LidarModel::cpu();
    model.azimuth_step_deg = 0.4;
    model.range_noise_m = drive.range_noise_m;
    model.dropout_probability = 0.0;
    model.far_dropout_probability = 0.0;
    let mut rig = LidarRig::with_model(model, 3);
    if !drive.dust {
        rig.env.dust = DustConfig::none();
    }
    let pose_at = |t: f64| Isometry3::translation(drive.speed * t, 0.0, 0.0);
    let mut xr = XRacer::new(config).unwrap();
    for tf in rig.frame_transforms(EPOCH_NS) {
        xr.add_static_transform(&tf).unwrap();
    }
    let mut renderer = drive.cameras.then(|| {
        let rig = CameraRigConfig::cpu().build();
        let config = RenderConfig {
            segmentation: SegmentationNoise::none(),
            shadows: false,
            ..RenderConfig::default()
        };
        CameraRenderer::new(rig, config)
    });
    if let Some(r) = &renderer {
        for tf in r.rig.frame_transforms(EPOCH_NS) {
            xr.add_static_transform(&tf).unwrap();
        }
        for cal in r.rig.calibrations(EPOCH_NS) {
            xr.add_camera_calibration(&cal).unwrap();
        }
    }
    let stamp = |t: f64| EPOCH_NS + (t * 1e9).round() as u64;
    let period = 0.1;
    let end = drive.sweeps as f64 * period;
    // Odometry at 100 Hz over the whole drive (the stack keeps 3 s).
    for k in 0..=((end + 0.2) * 100.0) as u64 {
        let t = k as f64 * 0.01;
        xr.add_odometry(stamp(t), pose_at(t)).unwrap();
    }
    for k in 0..drive.sweeps {
        let t0 = k as f64 * period;
        if let Some(r) = &mut renderer {
            for frame in r.render(scene, &pose_at(t0), k, stamp(t0)) {
                xr.add_semantic_image(&frame.labels_png().unwrap()).unwrap();
            }
        }
        let time = SweepTime {
            start_s: t0,
            stamp_ns: stamp(t0),
            index: k,
        };
        for scan in rig.scan(scene, &pose_at, time) {
            xr.add_point_cloud(&scan.to_point_cloud()).unwrap();
        }
    }
    let maps = xr.maps(stamp(end)).unwrap();
    (maps, xr)
}

/// Layer value at an odometry-frame point.
fn at(maps: &XRacerMaps, layer: &str, x: f64, y: f64) -> f32 {
    maps.map
        .value_at_world(layer, Point2::new(x, y))
        .unwrap()
        .unwrap_or(f32::NAN)
}

/// Every known value of `layer` at the cells whose centres lie in the box.
fn values_in(maps: &XRacerMaps, layer: &str, x: (f64, f64), y: (f64, f64)) -> Vec<f32> {
    let g = *maps.map.geometry();
    let data = maps.map.layer(layer).unwrap();
    let mut out = Vec::new();
    for r in 0..g.rows() {
        for c in 0..g.cols() {
            let p = g.cell_center_world(r, c);
            if p.x >= x.0 && p.x <= x.1 && p.y >= y.0 && p.y <= y.1 {
                let v = data[g.index(r, c)];
                if !v.is_nan() {
                    out.push(v);
                }
            }
        }
    }
    out
}

/// Like [`values_in`], only cells with LiDAR hits of their own (not filled).
fn observed_in(maps: &XRacerMaps, layer: &str, x: (f64, f64), y: (f64, f64)) -> Vec<f32> {
    let g = *maps.map.geometry();
    let data = maps.map.layer(layer).unwrap();
    let count = maps.map.layer("observation_count").unwrap();
    let mut out = Vec::new();
    for r in 0..g.rows() {
        for c in 0..g.cols() {
            let p = g.cell_center_world(r, c);
            let i = g.index(r, c);
            if p.x >= x.0 && p.x <= x.1 && p.y >= y.0 && p.y <= y.1 && count[i] > 0.0 {
                out.push(data[i]);
            }
        }
    }
    out
}

fn max(v: &[f32]) -> f32 {
    v.iter().copied().fold(f32::NEG_INFINITY, f32::max)
}

fn min(v: &[f32]) -> f32 {
    v.iter().copied().fold(f32::INFINITY, f32::min)
}

fn cpu() -> XRacerConfig {
    let mut c = XRacerConfig::cpu();
    c.resolution_m = 0.2;
    c.size_m = 40.0;
    c.fill_distance_m = 0.6;
    c
}

#[test]
fn flat_plane_gives_zero_risk_and_exact_elevation() {
    let scene = TestScene {
        shapes: vec![ground()],
    };
    let (maps, xr) = run(&scene, &Drive::default(), cpu());
    let elev = values_in(&maps, "elevation", (-15.0, 15.0), (-15.0, 15.0));
    let risk = values_in(&maps, "traversability", (-15.0, 15.0), (-15.0, 15.0));
    assert!(
        elev.len() > 15_000,
        "most of the 30 m square is observed: {}",
        elev.len()
    );
    assert!(
        max(&elev).abs() < 1e-4 && min(&elev).abs() < 1e-4,
        "{} {}",
        min(&elev),
        max(&elev)
    );
    // Zero up to float rounding in the plane fits.
    assert!(max(&risk) < 1e-4, "{}", max(&risk));
    assert_eq!(
        max(&values_in(&maps, "hazard", (-15.0, 15.0), (-15.0, 15.0))),
        0.0
    );
    assert!(xr.stats().self_points > 0, "the rig sees its own roof");
    // With the real 3 cm range noise the plane stays flat within 2 cm and safe.
    let (noisy, _) = run(
        &scene,
        &Drive {
            range_noise_m: 0.03,
            ..Drive::default()
        },
        cpu(),
    );
    let elev = values_in(&noisy, "elevation", (-10.0, 10.0), (-10.0, 10.0));
    let mae = elev.iter().map(|v| v.abs()).sum::<f32>() / elev.len() as f32;
    assert!(mae < 0.02, "noisy plane elevation MAE {mae}");
    assert_eq!(
        max(&values_in(&noisy, "hazard", (-10.0, 10.0), (-10.0, 10.0))),
        0.0
    );
}

#[test]
fn half_metre_step_is_a_hazard_at_its_edge_only() {
    let scene = TestScene {
        shapes: vec![
            ground(),
            aabb([8.0, -10.0, -1.0], [30.0, 10.0, 0.5], SemanticClass::Rock),
        ],
    };
    let (maps, _) = run(&scene, &Drive::default(), cpu());
    // Elevation: 0 before the step, 0.5 on top.
    let before = observed_in(&maps, "elevation", (3.0, 7.4), (-3.0, 3.0));
    let top = observed_in(&maps, "elevation", (8.4, 12.0), (-3.0, 3.0));
    assert!(
        max(&before).abs() < 1e-4 && min(&before).abs() < 1e-4,
        "{before:?}"
    );
    assert!(
        !top.is_empty() && top.iter().all(|v| (v - 0.5).abs() < 1e-4),
        "{top:?}"
    );
    // Step risk 0.5 m / 0.3 m critical -> 1: the edge is a hazard along its whole width.
    for y in [-2.0, -1.0, 0.0, 1.0, 2.0] {
        let edge = values_in(&maps, "hazard", (7.5, 8.5), (y - 0.1, y + 0.1));
        assert_eq!(max(&edge), 1.0, "edge at y = {y}");
    }
    // Beyond the step window (0.4 m) plus the wheel footprint (0.25 m) the risk is zero again.
    // Before it, past the filled ramp and the windows, the risk is zero.
    assert!(max(&values_in(&maps, "traversability", (3.0, 6.5), (-3.0, 3.0))) < 1e-4);
    // On top, once past the first ring and the windows, zero again.
    assert!(
        max(&values_in(
            &maps,
            "traversability",
            (10.0, 12.0),
            (-3.0, 3.0)
        )) < 1e-4
    );
}

#[test]
fn slopes_give_risk_in_proportion_to_their_angle() {
    for (deg, expect_hazard) in [(15.0f64, false), (30.0, true)] {
        let a = deg.to_radians();
        // z = tan(a) (x - 6) beyond x = 6, flat before: the upper of two planes.
        let slope = Plane {
            normal: Vector3::new(-a.sin(), 0.0, a.cos()),
            offset: -6.0 * a.sin(),
        };
        let scene = TestScene {
            shapes: vec![ground(), (Shape::Plane(slope), SemanticClass::Ground)],
        };
        let mut config = cpu();
        config.component_layers = true;
        let (maps, _) = run(&scene, &Drive::default(), config);
        // Within a cell the slope rises tan(a) x 0.2 m; the lowest voxel's mean lies within half
        // of that of the cell centre's height.
        let tol = a.tan() * 0.1 + 0.005;
        for x in [8.0, 9.0, 10.0] {
            let e = at(&maps, "elevation", x + 0.1, 0.1);
            let truth = a.tan() * (x + 0.1 - 6.0);
            assert!(
                (f64::from(e) - truth).abs() < tol,
                "{deg}° at x = {x}: {e} vs {truth}"
            );
        }
        // The slope risk is angle / 30° everywhere on the plane (the filled gaps between rings
        // are linear, so the fitted planes see the true slope).
        let slope = values_in(&maps, "risk_slope", (7.5, 10.0), (-2.0, 2.0));
        let expected = (deg / 30.0) as f32;
        assert!(slope.len() > 100);
        let mean = slope.iter().sum::<f32>() / slope.len() as f32;
        assert!(
            (mean - expected).abs() < 0.02,
            "{deg}°: mean slope risk {mean}, expected {expected}"
        );
        assert!(
            slope.iter().all(|r| (r - expected).abs() < 0.12),
            "{deg}°: {slope:?}"
        );
        // A ring's hits lie where it crosses a cell, not at the cell centre: up to
        // tan(a) x 0.1 m of height error, which the roughness and step risks see (about 0.1
        // each at 15°). The wheel risk is therefore at least the slope risk and below the
        // fatal 0.7 at 15°; at 30° the slope alone is fatal.
        let risk = values_in(&maps, "traversability", (7.5, 10.0), (-2.0, 2.0));
        let mean = risk.iter().sum::<f32>() / risk.len() as f32;
        assert!(
            mean >= expected - 0.02 && mean < expected + 0.25,
            "{deg}°: mean risk {mean}"
        );
        let hazard = max(&values_in(&maps, "hazard", (7.5, 10.0), (-2.0, 2.0)));
        assert_eq!(hazard == 1.0, expect_hazard, "{deg}°");
    }
}

#[test]
fn ditch_shows_its_bottom_and_both_edges_are_hazards() {
    // A 3 m wide, 1 m deep trench from x = 5 to x = 8.
    let scene = TestScene {
        shapes: vec![
            aabb(
                [-60.0, -30.0, -5.0],
                [5.0, 30.0, 0.0],
                SemanticClass::Ground,
            ),
            aabb([8.0, -30.0, -5.0], [60.0, 30.0, 0.0], SemanticClass::Ground),
            (
                Shape::Plane(Plane {
                    normal: Vector3::z(),
                    offset: -1.0,
                }),
                SemanticClass::Ground,
            ),
        ],
    };
    let (maps, _) = run(&scene, &Drive::default(), cpu());
    // From 2.2 m up the bottom is visible from x = 5 + 5 / 2.2 (the near edge occludes the rest).
    let bottom = observed_in(&maps, "elevation", (7.4, 7.8), (-2.0, 2.0));
    assert!(!bottom.is_empty());
    assert!(bottom.iter().all(|v| (v + 1.0).abs() < 1e-3), "{bottom:?}");
    // The far edge drops 1 m: a negative step of 1 m (critical 0.3 m) is fatal.
    assert_eq!(
        max(&values_in(&maps, "hazard", (7.6, 8.6), (-1.0, 1.0))),
        1.0
    );
    // Occluded cells are unknown or hazardous, never safe ground at 0 m inside the trench.
    let inside = values_in(&maps, "elevation", (5.8, 7.0), (-2.0, 2.0));
    assert!(inside.iter().all(|v| *v < -0.5 || v.is_nan()), "{inside:?}");
    assert!(max(&values_in(&maps, "traversability", (1.0, 4.0), (-2.0, 2.0))) < 1e-4);
    // Past the far edge's windows and the filled ramp up to the next ring, safe again.
    let far = values_in(&maps, "traversability", (10.5, 14.0), (-2.0, 2.0));
    assert!(far.len() > 20 && max(&far) < 1e-4, "{far:?}");
}

#[test]
fn trunk_is_a_hazard_and_the_canopy_above_is_not() {
    let trunk = VerticalCylinder {
        base: Point3::new(8.0, 0.0, 0.0),
        radius: 0.3,
        height: 6.0,
    };
    let canopy = Sphere {
        center: Point3::new(8.0, 0.0, 5.5),
        radius: 2.5,
    };
    let scene = TestScene {
        shapes: vec![
            ground(),
            (Shape::Cylinder(trunk), SemanticClass::TreeTrunk),
            (Shape::Sphere(canopy), SemanticClass::Canopy),
        ],
    };
    for cameras in [false, true] {
        let mut config = cpu();
        config.component_layers = true;
        let (maps, xr) = run(
            &scene,
            &Drive {
                cameras,
                ..Drive::default()
            },
            config,
        );
        // The trunk's front face is a hard obstacle: a hazard.
        assert_eq!(
            max(&values_in(&maps, "hazard", (7.5, 8.0), (-0.3, 0.3))),
            1.0,
            "cameras {cameras}"
        );
        // Under the canopy (bottom 3 m, above the 2.5 m clearance), beyond the reach of the
        // trunk and of its filled shadow through the risk windows (plane fit 0.4 m, curvature
        // differences 0.4 m, footprint 0.25 m), the ground is exact and safe.
        for (x, y) in [(8.0, 2.2), (8.0, -2.2), (5.8, 0.0)] {
            assert!(at(&maps, "elevation", x, y).abs() < 1e-4, "({x}, {y})");
            let r = at(&maps, "traversability", x, y);
            assert!(r < 1e-4, "({x}, {y}) cameras {cameras}: risk {r}");
        }
        if cameras {
            assert!(xr.stats().labelled_points > 1000, "{:?}", xr.stats());
            assert_eq!(xr.stats().geometry_only_clouds, 0);
        } else {
            assert_eq!(xr.stats().geometry_only_clouds, xr.stats().clouds);
        }
    }
}

#[test]
fn low_canopy_blocks_and_high_canopy_does_not() {
    for (bottom, blocked) in [(1.5f64, true), (3.2, false)] {
        let canopy = Sphere {
            center: Point3::new(9.0, 0.0, bottom + 2.0),
            radius: 2.0,
        };
        let scene = TestScene {
            shapes: vec![ground(), (Shape::Sphere(canopy), SemanticClass::Canopy)],
        };
        let (maps, _) = run(&scene, &Drive::default(), cpu());
        let hazard = max(&values_in(&maps, "hazard", (8.5, 9.5), (-0.5, 0.5)));
        assert_eq!(
            hazard == 1.0,
            blocked,
            "canopy bottom {bottom} m: hazard {hazard}"
        );
    }
}

#[test]
fn dust_and_self_returns_stay_out_of_the_map_and_motion_is_deskewed() {
    let scene = TestScene {
        shapes: vec![
            ground(),
            aabb([20.0, -10.0, -1.0], [40.0, 10.0, 0.5], SemanticClass::Rock),
        ],
    };
    let drive = Drive {
        speed: 15.0,
        dust: true,
        range_noise_m: 0.03,
        sweeps: 4,
        ..Drive::default()
    };
    let (maps, xr) = run(&scene, &drive, cpu());
    let s = xr.stats();
    assert!(s.dust_points > 50, "fast driving raises dust: {s:?}");
    assert!(s.self_points > 50, "{s:?}");
    // The vehicle ends at x = 6: nothing stands above the flat ground between -10 and 12.
    let hazard = values_in(&maps, "hazard", (-10.0, 12.0), (-8.0, 8.0));
    assert!(hazard.len() > 4000);
    assert_eq!(
        max(&hazard),
        0.0,
        "dust or the body left obstacles in the map"
    );
    let elev = values_in(&maps, "elevation", (-10.0, 12.0), (-8.0, 8.0));
    assert!(max(&elev) < 0.1, "{}", max(&elev));
    // At 15 m/s a sweep moves the vehicle 1.5 m: the step edge at x = 20 still lands within a
    // cell because every point is placed with the pose of its own firing time.
    let row: Vec<(f64, f32)> = (0..40)
        .map(|k| 18.0 + k as f64 * 0.1)
        .map(|x| (x, at(&maps, "elevation", x, 0.05)))
        .collect();
    let first_top = row
        .iter()
        .find(|(_, e)| (*e - 0.5).abs() < 0.05)
        .map(|(x, _)| *x);
    assert!(
        first_top.is_some_and(|x| (x - 20.0).abs() <= 0.3),
        "{row:?}"
    );
}
