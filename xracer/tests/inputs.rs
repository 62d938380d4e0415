//! Bad input gets a clear, counted rejection and never a panic; external X-Racer-like maps are
//! validated into the same type.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::{Isometry3, Vector3};
use rr_proto::roadrunner::v1 as pb;
use sim::lidar::{DustConfig, LidarRig, SweepTime};
use sim::scene::{Hit, Material, Plane, Ray, Scene, SemanticClass};
use xracer::{XRacer, XRacerConfig, XRacerError, XRacerMaps};

const EPOCH_NS: u64 = 1_700_000_000_000_000_000;

struct Flat;

impl Scene for Flat {
    fn cast(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        let (t, normal) = Plane {
            normal: Vector3::z(),
            offset: 0.0,
        }
        .intersect(ray, t_min, t_max)?;
        Some(Hit {
            t,
            point: ray.at(t),
            normal,
            material: Material {
                class: SemanticClass::Ground,
                albedo: [0.4; 3],
                reflectivity: 0.4,
                texture: 0.0,
            },
        })
    }
    fn sun_direction(&self) -> Vector3<f64> {
        Vector3::z()
    }
    fn sky_radiance(&self, _dir: &Vector3<f64>) -> [f32; 3] {
        [0.5; 3]
    }
}

fn setup() -> (XRacer, LidarRig) {
    let mut rig = LidarRig::cpu(1);
    rig.env.dust = DustConfig::none();
    let mut xr = XRacer::new(XRacerConfig::cpu()).unwrap();
    for tf in rig.frame_transforms(EPOCH_NS) {
        xr.add_static_transform(&tf).unwrap();
    }
    for k in 0..100u64 {
        xr.add_odometry(EPOCH_NS + k * 10_000_000, Isometry3::identity())
            .unwrap();
    }
    (xr, rig)
}

fn sweep(rig: &LidarRig, index: u64) -> Vec<rr_proto::foxglove::PointCloud> {
    let t = index as f64 * 0.1;
    rig.scan(
        &Flat,
        &|_| Isometry3::identity(),
        SweepTime {
            start_s: t,
            stamp_ns: EPOCH_NS + index * 100_000_000,
            index,
        },
    )
    .iter()
    .map(|s| s.to_point_cloud())
    .collect()
}

#[test]
fn out_of_order_and_duplicate_stamps_are_counted_rejections() {
    let (mut xr, rig) = setup();
    let first = sweep(&rig, 3);
    for c in &first {
        xr.add_point_cloud(c).unwrap();
    }
    let integrated = xr.stats().integrated_points;
    // The same sweep again (duplicate) and an older one (out of order).
    let e = xr.add_point_cloud(&first[0]).unwrap_err();
    assert!(matches!(e, XRacerError::OutOfOrder { .. }), "{e}");
    assert!(e.to_string().contains("out of order or duplicate"), "{e}");
    let older = sweep(&rig, 1);
    assert!(xr.add_point_cloud(&older[1]).is_err());
    // Odometry going back in time.
    assert!(xr.add_odometry(EPOCH_NS, Isometry3::identity()).is_err());
    let s = xr.stats();
    assert_eq!(s.out_of_order, 3);
    assert_eq!(
        s.integrated_points, integrated,
        "rejected clouds add nothing"
    );
    assert_eq!(s.clouds, 3);
}

#[test]
fn clouds_that_do_not_match_their_layout_are_rejected_and_counted() {
    let (mut xr, rig) = setup();
    let mut clouds = sweep(&rig, 2);
    // Truncated data: not a whole number of points.
    let n = clouds[0].data.len();
    clouds[0].data.truncate(n - 5);
    let e = xr.add_point_cloud(&clouds[0]).unwrap_err();
    assert!(
        e.to_string().contains("lidar_front") && e.to_string().contains("stride"),
        "{e}"
    );
    // A field declared past the stride.
    clouds[1].fields[2].offset = 30;
    assert!(matches!(
        xr.add_point_cloud(&clouds[1]),
        Err(XRacerError::BadPointCloud { .. })
    ));
    // NaN points inside a valid cloud are dropped and counted, the rest integrated.
    let mut c = clouds[2].clone();
    for b in &mut c.data[0..4] {
        *b = 0xff;
    }
    xr.add_point_cloud(&c).unwrap();
    let s = xr.stats();
    assert_eq!(s.bad_clouds, 2);
    assert_eq!(s.invalid_points, 1);
    assert!(s.integrated_points > 1000);
}

#[test]
fn unknown_sensors_and_missing_poses_are_rejected() {
    let (mut xr, rig) = setup();
    let mut c = sweep(&rig, 1).remove(0);
    c.frame_id = "lidar_roof".into();
    let e = xr.add_point_cloud(&c).unwrap_err();
    assert!(
        e.to_string().contains("lidar_roof") && e.to_string().contains("/tf_static"),
        "{e}"
    );
    // A sweep long after the last odometry (1 s) has no pose.
    let late = sweep(&rig, 30).remove(0);
    assert!(matches!(
        xr.add_point_cloud(&late),
        Err(XRacerError::NoPose(_))
    ));
    // A semantic image of an uncalibrated camera.
    let img = rr_proto::foxglove::CompressedImage {
        timestamp: Some(rr_proto::timestamp_from_nanos(EPOCH_NS)),
        frame_id: "camera_front".into(),
        data: vec![1, 2, 3],
        format: "png".into(),
    };
    assert!(xr.add_semantic_image(&img).is_err());
    assert_eq!(xr.stats().other_rejections, 3);
    // Without any camera the stack runs geometry-only.
    for c in sweep(&rig, 2) {
        xr.add_point_cloud(&c).unwrap();
    }
    assert_eq!(xr.stats().geometry_only_clouds, 3);
    assert_eq!(xr.stats().labelled_points, 0);
}

#[test]
fn map_sets_round_trip_and_external_maps_are_validated() {
    let (mut xr, rig) = setup();
    for c in sweep(&rig, 2) {
        xr.add_point_cloud(&c).unwrap();
    }
    let maps = xr.maps(EPOCH_NS + 300_000_000).unwrap();
    let msg = maps.to_map_set("truck-7", "rr-xracer");
    let back = XRacerMaps::from_map_set(&msg).unwrap();
    for layer in xracer::LAYERS {
        assert!(back.map.has_layer(layer), "{layer}");
    }
    // Quantised on the wire: elevation to 1 cm, traversability to 1/254.
    let (a, b) = (
        maps.map.layer("elevation").unwrap(),
        back.map.layer("elevation").unwrap(),
    );
    for (x, y) in a.iter().zip(b) {
        assert!(x.is_nan() == y.is_nan() && (x.is_nan() || (x - y).abs() <= 0.006));
    }
    // An external stack with only elevation and traversability is accepted.
    let mut external = msg.clone();
    external
        .layers
        .retain(|l| l.name == "elevation" || l.name == "traversability");
    external.source = Some(pb::MapSource {
        kind: Some(pb::map_source::Kind::Xracer(pb::XRacerSource {
            stack: "acme-geometric".into(),
            version: "3.1".into(),
        })),
    });
    let ext = XRacerMaps::from_map_set(&external).unwrap();
    assert!(ext.map.has_layer("reliability"));
    // Rejected: no traversability, robot-centric frame, not an X-Racer source.
    let mut bad = external.clone();
    bad.layers.retain(|l| l.name != "traversability");
    let e = XRacerMaps::from_map_set(&bad).unwrap_err();
    assert!(e.to_string().contains("no `traversability` layer"), "{e}");
    let mut bad = external.clone();
    bad.frame_kind = pb::MapFrameKind::RobotCentric as i32;
    assert!(
        XRacerMaps::from_map_set(&bad)
            .unwrap_err()
            .to_string()
            .contains("yaw-fixed")
    );
    let mut bad = external;
    bad.source = Some(pb::MapSource {
        kind: Some(pb::map_source::Kind::SimTruth(pb::SimTruthSource {
            world: "x:1".into(),
        })),
    });
    assert!(XRacerMaps::from_map_set(&bad).is_err());
}
