//! X-Racer reference stack: the geometry-first traversability pipeline of the RoadRunner paper
//! (Frey et al., Section III-B), which RoadRunner learns from and is compared against.
//!
//! # Pipeline (one [`XRacer::add_point_cloud`] per LiDAR sweep, one [`XRacer::maps`] per output)
//!
//! 1. **Point filtering** ([`PointFilter`]): a point is dropped and counted when it is not
//!    finite, closer than `min_range_m` or beyond `max_range_m` (range = distance to the sensor);
//!    when it lies inside the vehicle's body mask (axis-aligned boxes in the base frame, grown by
//!    `body_margin_m`); or when it is dust: intensity below `dust_max_intensity` *and* range
//!    below `dust_max_range_m` (airborne dust returns weakly and only near the vehicle; a far
//!    weak return is a grazing surface, not dust).
//! 2. **Deskewing and semantics**: each point is moved into the odometry frame with the pose at
//!    its own firing time (`cloud stamp + point time`, interpolated in the odometry history),
//!    then projected into every camera through its calibration and extrinsics with the vehicle
//!    pose at that *image's* exposure time, so ego-motion between the two instants is accounted
//!    for; the label comes from the most central camera that sees it (the pixel with the largest
//!    `z / |p|` in the optical frame). Without cameras the stack runs geometry-only and warns.
//! 3. **Mapping** ([`VoxelMap`]): a vehicle-centred ring buffer of columns of `resolution_m`
//!    voxels (`size_m x size_m x height_m`), addressed by world cell so that rolling with the
//!    vehicle moves no data. Each voxel holds a decayed hit weight `w`, the decayed sum of hit
//!    heights and decayed per-class votes; evidence halves every `decay_half_life_s`:
//!    `w(t) = Σ_hits 2^(−(t − t_hit)/T½)`. Its occupancy probability is `p = 1 − exp(−w)` (a
//!    Poisson evidence model), occupied when `w ≥ occupied_weight`. Free space is not ray-traced:
//!    decay clears what is no longer seen (moving actors leave a short trail).
//! 4. **Elevation**: per column, the mean hit height of the lowest occupied voxel, where voxels
//!    more than `canopy_clearance_m` (2.5 m) above the ground reference `z_ref` (the lowest such
//!    surface within `reference_radius_m`) are canopy and ignored, so the vehicle may drive
//!    underneath. **Ground beneath vegetation** ([`fill::ground_under_vegetation`]): tall grass
//!    stops nearly every beam in its upper part, so where at least `vegetation_share` of the
//!    surface voxel's labelled hits carry a `vegetation_classes` label, the elevation is
//!    re-estimated: bridged linearly from the vegetation-free surfaces around the patch (up to
//!    `vegetation_bridge_m`, never above the observed surface), and farther inside the patch
//!    taken as the surface minus `vegetation_depth_m`. Obstacle evidence (step 5) stays
//!    relative to the observed surface. Per-column surfaces are cached between maps (a column's
//!    lowest occupied voxel only changes when points land in it or it decays below
//!    `occupied_weight`), so the extraction walks only the columns that changed.
//! 5. **Obstacles**: occupied voxels between `obstacle_height_m` above the surface and the canopy
//!    clearance are obstacle evidence: hard probability `Σ_c p_c·hard(c) + p_unlabelled·u` and
//!    soft `Σ_c p_c·soft(c)` (per-voxel class fractions `p_c`; `u = unlabelled_hard`, 1 by
//!    default, so unlabelled geometry is a hard obstacle), maximised over the column together
//!    with the surface voxel's own class (a bush or a rock top is the surface there). `hard(c)`
//!    and `soft(c)` are the simulator's [`sim::world::class_obstacle_probabilities`], the same
//!    ones the truth layer uses.
//! 6. **Reliability**: `1 − exp(−n / reliability_points)` with `n` the decayed number of hits in
//!    the column below the clearance (also output as `observation_count`).
//! 7. **Risk**: unknown cells within `fill_distance_m` of observed ones are filled by linear
//!    bridges between observed cells along the grid axes, or the nearest observed cell where
//!    there is no bridge ([`fill::fill_gaps`]; pure nearest-neighbour filling turned the gaps
//!    between LiDAR rings on a slope into terraces that read as steps), then
//!    [`gridmap::risk::compute`] gives slope, curvature, roughness, steps, semantic risk and the
//!    CVaR wheel risk (its least-squares plane fit over `normal_radius_m` is the smoothing); a
//!    cell is a hazard when the wheel risk reaches `fatal_risk`. This is exactly the definition
//!    the simulator's `/truth/map` uses, so the difference between the two is perception error.
//! 8. **Output** ([`XRacerMaps`]): layers `elevation` (odometry-frame height), `reliability`,
//!    `traversability` (wheel risk, 0 safe … 1 untraversable), `observation_count` and `hazard`,
//!    vehicle-centred and yaw-fixed (axes of the odometry frame), cell edges on the voxel grid.
//!
//! An external X-Racer-like stack plugs in by publishing the same `roadrunner.v1.MapSet`;
//! [`XRacerMaps::from_map_set`] validates such a message into the same type.

pub mod config;
pub mod fill;
pub mod input;
pub mod recording;
pub mod report;
pub mod voxel;

use std::collections::HashMap;
use std::time::Instant;

use gridmap::{GridGeometry, GridMap, LayerEncoding, LayerKind, MapFrame, PlanarPose};
use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;
use rr_proto::foxglove;
use rr_proto::roadrunner::v1 as pb;
use sim::scene::SemanticClass;

pub use config::{BodyMaskBox, XRacerConfig};
pub use input::{DecodedCloud, LabelImage, PinholeCamera, PoseHistory, decode_point_cloud};
pub use voxel::VoxelMap;

use voxel::{ExtractParams, MapPoint, UNLABELLED};

/// Frame of the odometry poses and of the output maps.
pub const ODOM_FRAME: &str = "odom";
/// The vehicle body frame.
pub const BASE_FRAME: &str = "base";
/// Names of the output layers.
pub const LAYERS: [&str; 5] = [
    "elevation",
    "reliability",
    "traversability",
    "observation_count",
    "hazard",
];

/// Errors and rejections of the X-Racer stack.
#[derive(Debug, thiserror::Error)]
pub enum XRacerError {
    /// A configuration value is out of range.
    #[error("invalid X-Racer configuration: {0}")]
    Config(String),
    /// A timestamp is not after the previous one of the same stream.
    #[error(
        "{what}: timestamp {stamp_ns} ns is not after the previous {last_ns} ns (out of order or duplicate); message dropped"
    )]
    OutOfOrder {
        /// The stream.
        what: String,
        /// Rejected stamp.
        stamp_ns: u64,
        /// Previous stamp of the stream.
        last_ns: u64,
    },
    /// A point cloud whose layout does not match its declaration.
    #[error("point cloud from `{frame}` rejected: {reason}")]
    BadPointCloud {
        /// Sensor frame.
        frame: String,
        /// What is wrong.
        reason: String,
    },
    /// Some other invalid input message.
    #[error("{what} rejected: {reason}")]
    Invalid {
        /// The message.
        what: String,
        /// What is wrong.
        reason: String,
    },
    /// A cloud's sensor has no `base` → sensor transform yet.
    #[error("no static transform base -> `{0}` yet; publish /tf_static before the sensor data")]
    NoExtrinsics(String),
    /// No odometry covers the time asked for.
    #[error("no odometry pose at {0} ns (odometry must cover every sensor timestamp)")]
    NoPose(u64),
    /// A map could not be built or converted.
    #[error(transparent)]
    Grid(#[from] gridmap::GridError),
    /// The risk computation failed.
    #[error(transparent)]
    Risk(#[from] gridmap::risk::RiskError),
}

/// Per-reason counts of what the stack dropped, for the operator and the tests.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct InputStats {
    /// Point clouds integrated.
    pub clouds: u64,
    /// Clouds integrated without any camera label.
    pub geometry_only_clouds: u64,
    /// Points received in integrated clouds.
    pub points_in: u64,
    /// Points dropped: NaN, infinite, too near or too far.
    pub invalid_points: u64,
    /// Points dropped inside the body mask.
    pub self_points: u64,
    /// Points dropped by the dust rule.
    pub dust_points: u64,
    /// Points outside the map volume.
    pub outside_points: u64,
    /// Points that reached the voxel map.
    pub integrated_points: u64,
    /// Points that got a camera label.
    pub labelled_points: u64,
    /// Messages rejected for out-of-order or duplicate timestamps.
    pub out_of_order: u64,
    /// Point clouds rejected for a bad layout.
    pub bad_clouds: u64,
    /// Other rejected messages (bad calibration, image, transform, missing pose).
    pub other_rejections: u64,
}

impl InputStats {
    /// Adds every count of `o`.
    pub fn add(&mut self, o: &InputStats) {
        self.clouds += o.clouds;
        self.geometry_only_clouds += o.geometry_only_clouds;
        self.points_in += o.points_in;
        self.invalid_points += o.invalid_points;
        self.self_points += o.self_points;
        self.dust_points += o.dust_points;
        self.outside_points += o.outside_points;
        self.integrated_points += o.integrated_points;
        self.labelled_points += o.labelled_points;
        self.out_of_order += o.out_of_order;
        self.bad_clouds += o.bad_clouds;
        self.other_rejections += o.other_rejections;
    }
}

/// Where the time of the last update went, milliseconds: the clouds integrated since the
/// previous map (decoding, filtering, deskewing, labelling, voxel updates) and the map itself.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct UpdateTimings {
    /// Decoding, filtering, deskewing and labelling the points.
    pub points_ms: f64,
    /// Voxel map updates.
    pub integrate_ms: f64,
    /// Column extraction (and pruning, once a second).
    pub extract_ms: f64,
    /// Gap filling.
    pub fill_ms: f64,
    /// Risk layers.
    pub risk_ms: f64,
}

/// The point filter of step 1.
#[derive(Debug, Clone)]
pub struct PointFilter {
    config: XRacerConfig,
}

/// Why the filter dropped a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dropped {
    /// Not finite, too near or too far.
    Invalid,
    /// Inside the body mask.
    SelfReturn,
    /// Weak and near: dust.
    Dust,
}

impl PointFilter {
    /// A filter with the configuration's thresholds and body mask.
    pub fn new(config: &XRacerConfig) -> Self {
        Self {
            config: config.clone(),
        }
    }

    /// Classifies a point given in the sensor frame and, transformed, in the base frame.
    pub fn check(
        &self,
        sensor: &Point3<f32>,
        base: &Point3<f64>,
        intensity: f32,
    ) -> Result<(), Dropped> {
        let c = &self.config;
        if !(sensor.x.is_finite() && sensor.y.is_finite() && sensor.z.is_finite()) {
            return Err(Dropped::Invalid);
        }
        let range = f64::from(sensor.coords.norm());
        if range < c.min_range_m || range > c.max_range_m {
            return Err(Dropped::Invalid);
        }
        let m = c.body_margin_m;
        if c.body_mask
            .iter()
            .any(|b| (0..3).all(|k| base[k] >= b.min[k] - m && base[k] <= b.max[k] + m))
        {
            return Err(Dropped::SelfReturn);
        }
        if intensity.is_finite() && intensity < c.dust_max_intensity && range < c.dust_max_range_m {
            return Err(Dropped::Dust);
        }
        Ok(())
    }

    /// The points of `cloud` that pass the filter, motion-compensated into a target frame:
    /// each point goes through `pose_at(t)` (sensor base at `t` in the target frame) at its own
    /// firing time, rounded to 1 ms so consecutive points share one pose lookup. `x, y, z,
    /// intensity` are appended to `out`. The dataset builder and the edge agent both assemble
    /// the network's merged scan with this.
    pub fn compensated_points(
        &self,
        cloud: &input::DecodedCloud,
        extrinsic: &Isometry3<f64>,
        mut pose_at: impl FnMut(u64) -> Isometry3<f64>,
        out: &mut Vec<[f32; 4]>,
    ) {
        let mut cached: Option<(u64, Isometry3<f64>)> = None;
        for p in &cloud.points {
            let base = extrinsic * p.position.cast::<f64>();
            if self.check(&p.position, &base, p.intensity).is_err() {
                continue;
            }
            let dt = if p.time.is_finite() && p.time >= 0.0 {
                (f64::from(p.time) * 1e3).round() as u64 * 1_000_000
            } else {
                0
            };
            let tp = cloud.stamp_ns + dt;
            let pose = match cached {
                Some((tc, pose)) if tc == tp => pose,
                _ => {
                    let pose = pose_at(tp);
                    cached = Some((tp, pose));
                    pose
                }
            };
            let q = pose * base;
            out.push([q.x as f32, q.y as f32, q.z as f32, p.intensity]);
        }
    }
}

/// A camera the semantics step can use: intrinsics, `base` → optical transform and its latest
/// label image.
#[derive(Debug, Clone)]
struct SemanticCamera {
    intrinsics: PinholeCamera,
    labels: Option<LabelImage>,
}

/// One X-Racer output: the layers of [`LAYERS`] on a yaw-fixed grid around the vehicle.
#[derive(Debug, Clone)]
pub struct XRacerMaps {
    /// The layers.
    pub map: GridMap,
    /// Vehicle pose (odometry frame) the map was made for.
    pub vehicle: PlanarPose,
    /// Per-producer sequence number.
    pub sequence: u64,
}

impl XRacerMaps {
    /// Storage encoding per layer for the wire.
    pub fn encoding(layer: &str) -> LayerEncoding {
        match layer {
            "elevation" => LayerEncoding::ELEVATION_CM_I16,
            "traversability" | "reliability" => LayerEncoding::TRAVERSABILITY_U8,
            _ => LayerEncoding::Float32,
        }
    }

    /// The maps as a `roadrunner.v1.MapSet` from stack `stack`.
    pub fn to_map_set(&self, vehicle_id: &str, stack: &str) -> pb::MapSet {
        self.map.to_map_set(
            ODOM_FRAME,
            vehicle_id,
            pb::map_source::Kind::Xracer(pb::XRacerSource {
                stack: stack.to_string(),
                version: env!("CARGO_PKG_VERSION").to_string(),
            }),
            self.sequence,
            Self::encoding,
        )
    }

    /// Validates a map set from this or an external X-Racer-like stack: it must be yaw-fixed, come
    /// from an X-Racer source and hold `elevation` and `traversability` (the other layers are
    /// optional for external stacks; missing `reliability` counts as fully reliable where the
    /// traversability is known).
    pub fn from_map_set(msg: &pb::MapSet) -> Result<Self, XRacerError> {
        let bad = |reason: String| XRacerError::Invalid {
            what: format!("map set from `{}`", msg.vehicle_id),
            reason,
        };
        match msg.source.as_ref().and_then(|s| s.kind.as_ref()) {
            Some(pb::map_source::Kind::Xracer(_)) => {}
            other => {
                return Err(bad(format!(
                    "source is {other:?}, expected an X-Racer source"
                )));
            }
        }
        let mut map = GridMap::from_map_set(msg)?;
        if map.geometry().frame() != MapFrame::YawFixed {
            return Err(bad(
                "X-Racer maps are yaw-fixed (MAP_FRAME_KIND_YAW_FIXED)".into()
            ));
        }
        for required in ["elevation", "traversability"] {
            if !map.has_layer(required) {
                return Err(bad(format!(
                    "no `{required}` layer (layers: {})",
                    map.layer_names().collect::<Vec<_>>().join(", ")
                )));
            }
        }
        if map
            .layer("traversability")?
            .iter()
            .any(|v| !v.is_nan() && !(0.0..=1.0).contains(v))
        {
            return Err(bad("traversability values must lie in [0, 1]".into()));
        }
        if !map.has_layer("reliability") {
            let r: Vec<f32> = map
                .layer("traversability")?
                .iter()
                .map(|v| if v.is_nan() { 0.0 } else { 1.0 })
                .collect();
            map.add_layer_data("reliability", LayerKind::Scalar, r)?;
        }
        let c = map.geometry().center();
        Ok(Self {
            vehicle: c,
            sequence: msg.sequence,
            map,
        })
    }
}

/// The X-Racer stack: feed it transforms, odometry, calibrations, semantic images and point
/// clouds in time order, and ask it for maps.
#[derive(Debug)]
pub struct XRacer {
    config: XRacerConfig,
    filter: PointFilter,
    poses: PoseHistory,
    extrinsics: HashMap<String, Isometry3<f64>>,
    cameras: HashMap<String, SemanticCamera>,
    last_cloud: HashMap<String, u64>,
    map: VoxelMap,
    epoch_ns: Option<u64>,
    stats: InputStats,
    warned_geometry_only: bool,
    /// The ring part the next map prunes (see [`PRUNE_PARTS`]).
    prune_part: usize,
    pending: UpdateTimings,
    last_timings: UpdateTimings,
    sequence: u64,
    /// The risk layers' storage, reused from map to map.
    risk: gridmap::risk::RiskBuffers,
}

impl XRacer {
    /// A stack with `config` (validated).
    pub fn new(config: XRacerConfig) -> Result<Self, XRacerError> {
        config.validate()?;
        let cells = config.cells();
        let pad = config.reference_radius_cells() + 2;
        let mut map = VoxelMap::new(
            config.resolution_m,
            cells + 2 * pad,
            config.decay_half_life_s,
        );
        map.set_extract_params(extract_params(&config));
        Ok(Self {
            filter: PointFilter::new(&config),
            poses: PoseHistory::new(config.pose_history_s, 0.15),
            extrinsics: HashMap::new(),
            cameras: HashMap::new(),
            last_cloud: HashMap::new(),
            map,
            epoch_ns: None,
            stats: InputStats::default(),
            warned_geometry_only: false,
            prune_part: 0,
            pending: UpdateTimings::default(),
            last_timings: UpdateTimings::default(),
            sequence: 0,
            risk: gridmap::risk::RiskBuffers::default(),
            config,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &XRacerConfig {
        &self.config
    }

    /// What was dropped so far, by reason.
    pub fn stats(&self) -> &InputStats {
        &self.stats
    }

    /// Where the time of the last [`XRacer::maps`] update went.
    pub fn last_timings(&self) -> UpdateTimings {
        self.last_timings
    }

    /// The voxel map.
    pub fn voxel_map(&self) -> &VoxelMap {
        &self.map
    }

    fn reject<T>(&mut self, e: XRacerError) -> Result<T, XRacerError> {
        match &e {
            XRacerError::OutOfOrder { .. } => self.stats.out_of_order += 1,
            XRacerError::BadPointCloud { .. } => self.stats.bad_clouds += 1,
            _ => self.stats.other_rejections += 1,
        }
        Err(e)
    }

    /// Registers a static `base` → sensor transform (from `/tf_static`).
    pub fn add_static_transform(
        &mut self,
        tf: &foxglove::FrameTransform,
    ) -> Result<(), XRacerError> {
        if tf.parent_frame_id != BASE_FRAME {
            return self.reject(XRacerError::Invalid {
                what: format!("static transform to `{}`", tf.child_frame_id),
                reason: format!(
                    "parent frame is `{}`; sensor extrinsics must be given relative to `{BASE_FRAME}`",
                    tf.parent_frame_id
                ),
            });
        }
        match input::isometry_from_parts(
            tf.translation.as_ref(),
            tf.rotation.as_ref(),
            &format!("static transform base -> {}", tf.child_frame_id),
        ) {
            Ok(iso) => {
                self.extrinsics.insert(tf.child_frame_id.clone(), iso);
                Ok(())
            }
            Err(e) => self.reject(e),
        }
    }

    /// Adds an odometry pose of `base` in the odometry frame.
    pub fn add_odometry(&mut self, stamp_ns: u64, pose: Isometry3<f64>) -> Result<(), XRacerError> {
        match self.poses.push(stamp_ns, pose) {
            Ok(()) => Ok(()),
            Err(e) => self.reject(e),
        }
    }

    /// Adds an odometry message (`roadrunner.v1.Odometry`).
    pub fn add_odometry_message(&mut self, msg: &pb::Odometry) -> Result<(), XRacerError> {
        let stamp = msg
            .timestamp
            .as_ref()
            .and_then(rr_proto::timestamp_to_nanos);
        let Some(stamp) = stamp else {
            return self.reject(XRacerError::Invalid {
                what: "odometry".into(),
                reason: "missing or out-of-range timestamp".into(),
            });
        };
        let pose = msg.pose.unwrap_or_default();
        match input::isometry_from_parts(
            pose.position.as_ref(),
            pose.orientation.as_ref(),
            "odometry",
        ) {
            Ok(iso) => self.add_odometry(stamp, iso),
            Err(e) => self.reject(e),
        }
    }

    /// Adds (or replaces) a camera's calibration; its `frame_id` names the optical frame.
    pub fn add_camera_calibration(
        &mut self,
        cal: &foxglove::CameraCalibration,
    ) -> Result<(), XRacerError> {
        match PinholeCamera::from_calibration(cal) {
            Ok(k) => {
                let cam = self
                    .cameras
                    .entry(cal.frame_id.clone())
                    .or_insert(SemanticCamera {
                        intrinsics: k,
                        labels: None,
                    });
                cam.intrinsics = k;
                Ok(())
            }
            Err(e) => self.reject(e),
        }
    }

    /// Adds a semantic label image (`CompressedImage`, 8-bit PNG of `SemanticClass` labels) of a
    /// calibrated camera.
    pub fn add_semantic_image(
        &mut self,
        img: &foxglove::CompressedImage,
    ) -> Result<(), XRacerError> {
        let labels = match LabelImage::from_compressed(img) {
            Ok(l) => l,
            Err(e) => return self.reject(e),
        };
        let Some(cam) = self.cameras.get_mut(&img.frame_id) else {
            return self.reject(XRacerError::Invalid {
                what: format!("semantic image `{}`", img.frame_id),
                reason: "no calibration for this camera yet".into(),
            });
        };
        if (labels.width, labels.height) != (cam.intrinsics.width, cam.intrinsics.height) {
            let reason = format!(
                "image is {}x{} but the calibration says {}x{}",
                labels.width, labels.height, cam.intrinsics.width, cam.intrinsics.height
            );
            return self.reject(XRacerError::Invalid {
                what: format!("semantic image `{}`", img.frame_id),
                reason,
            });
        }
        if let Some(prev) = &cam.labels
            && labels.stamp_ns <= prev.stamp_ns
        {
            let e = XRacerError::OutOfOrder {
                what: format!("semantic image `{}`", img.frame_id),
                stamp_ns: labels.stamp_ns,
                last_ns: prev.stamp_ns,
            };
            return self.reject(e);
        }
        cam.labels = Some(labels);
        Ok(())
    }

    /// Seconds since the first integrated cloud (the voxel clock).
    fn clock(&mut self, stamp_ns: u64) -> f32 {
        let epoch = *self.epoch_ns.get_or_insert(stamp_ns);
        (stamp_ns.saturating_sub(epoch) as f64 * 1e-9) as f32
    }

    /// Filters, deskews, labels and integrates one LiDAR sweep.
    pub fn add_point_cloud(&mut self, cloud: &foxglove::PointCloud) -> Result<(), XRacerError> {
        let started = Instant::now();
        let decoded = match decode_point_cloud(cloud) {
            Ok(d) => d,
            Err(e) => return self.reject(e),
        };
        self.pending.points_ms += ms(started);
        self.add_decoded_cloud(&decoded)
    }

    /// [`XRacer::add_point_cloud`] for an already decoded cloud.
    pub fn add_decoded_cloud(&mut self, cloud: &DecodedCloud) -> Result<(), XRacerError> {
        let started = Instant::now();
        if let Some(&last) = self.last_cloud.get(&cloud.frame_id)
            && cloud.stamp_ns <= last
        {
            let e = XRacerError::OutOfOrder {
                what: format!("point cloud `{}`", cloud.frame_id),
                stamp_ns: cloud.stamp_ns,
                last_ns: last,
            };
            return self.reject(e);
        }
        let Some(&extrinsic) = self.extrinsics.get(&cloud.frame_id) else {
            return self.reject(XRacerError::NoExtrinsics(cloud.frame_id.clone()));
        };
        let Some(vehicle) = self.poses.at(cloud.stamp_ns) else {
            return self.reject(XRacerError::NoPose(cloud.stamp_ns));
        };
        self.last_cloud
            .insert(cloud.frame_id.clone(), cloud.stamp_ns);
        // Cameras usable for labels: calibrated, with extrinsics, an image and a pose for it.
        let max_age = (self.config.max_label_age_s * 1e9) as u64;
        let cams: Vec<(PinholeCamera, Rigid, &LabelImage)> = self
            .cameras
            .iter()
            .filter_map(|(name, cam)| {
                let labels = cam.labels.as_ref()?;
                if labels.stamp_ns.abs_diff(cloud.stamp_ns) > max_age {
                    return None;
                }
                let base_cam = self.extrinsics.get(name)?;
                let odom_base = self.poses.at(labels.stamp_ns)?;
                Some((
                    cam.intrinsics,
                    Rigid::from((odom_base * base_cam).inverse()),
                    labels,
                ))
            })
            .collect();
        if cams.is_empty() {
            self.stats.geometry_only_clouds += 1;
            if !self.warned_geometry_only {
                self.warned_geometry_only = true;
                tracing::warn!(
                    cloud = %cloud.frame_id,
                    "no calibrated camera with a recent semantic image: running geometry-only (unlabelled obstacles count as hard)"
                );
            }
        }
        let res = self.config.resolution_m;
        let (cx, cy) = cell_of(vehicle.translation.x, vehicle.translation.y, res);
        let half = (self.map.side() / 2) as i32;
        let (z_lo, z_hi) = (
            vehicle.translation.z - 0.5 * self.config.height_m,
            vehicle.translation.z + 0.5 * self.config.height_m,
        );
        let filter = &self.filter;
        let poses = &self.poses;
        let stamp = cloud.stamp_ns;
        let sensor_base = Rigid::from(extrinsic);
        // Chunks in parallel, concatenated in order, so the result does not depend on threads.
        let chunks: Vec<(Vec<MapPoint>, InputStats)> = cloud
            .points
            .par_chunks(4096)
            .map(|chunk| {
                let mut points = Vec::with_capacity(chunk.len());
                let mut pose_cache: Option<(u64, Rigid)> = None;
                let mut st = InputStats::default();
                for p in chunk {
                    st.points_in += 1;
                    let base = sensor_base.apply(&p.position.cast::<f64>());
                    if let Err(d) = filter.check(&p.position, &base, p.intensity) {
                        match d {
                            Dropped::Invalid => st.invalid_points += 1,
                            Dropped::SelfReturn => st.self_points += 1,
                            Dropped::Dust => st.dust_points += 1,
                        }
                        continue;
                    }
                    // Deskew: the pose at the point's own firing time, to 1 ms.
                    let dt = if p.time.is_finite() && p.time >= 0.0 {
                        (f64::from(p.time) * 1e3).round() as u64 * 1_000_000
                    } else {
                        0
                    };
                    let t = stamp + dt;
                    let pose = match pose_cache {
                        Some((tc, pose)) if tc == t => pose,
                        _ => {
                            let pose = Rigid::from(poses.at(t).unwrap_or(vehicle));
                            pose_cache = Some((t, pose));
                            pose
                        }
                    };
                    let w = pose.apply(&base);
                    if w.z < z_lo || w.z > z_hi {
                        st.outside_points += 1;
                        continue;
                    }
                    let (ix, iy) = cell_of(w.x, w.y, res);
                    if (ix - cx).abs() >= half || (iy - cy).abs() >= half {
                        st.outside_points += 1;
                        continue;
                    }
                    let iz = (w.z / res).floor() as i32;
                    let mut label = UNLABELLED;
                    let mut best = 0.0;
                    for (k, odom_to_cam, img) in &cams {
                        // Most points lie behind most cameras: the depth alone rejects them.
                        if odom_to_cam.depth(&w) <= 0.05 {
                            continue;
                        }
                        let v = odom_to_cam.apply(&w).coords;
                        if let Some((u, vv)) = k.project(&v) {
                            let centrality = v.z / v.norm();
                            if centrality > best
                                && let Some(l) = img.at(u, vv)
                                && l != SemanticClass::Sky as u8
                            {
                                best = centrality;
                                label = l;
                            }
                        }
                    }
                    if label != UNLABELLED {
                        st.labelled_points += 1;
                    }
                    points.push(MapPoint {
                        ix,
                        iy,
                        iz,
                        dz: (w.z - f64::from(iz) * res) as f32,
                        label,
                    });
                }
                (points, st)
            })
            .collect();
        let mut points = Vec::with_capacity(cloud.points.len());
        let mut st = InputStats::default();
        for (p, s) in chunks {
            points.extend(p);
            st.add(&s);
        }
        st.integrated_points = points.len() as u64;
        st.clouds = 1;
        let t = self.clock(cloud.stamp_ns);
        self.pending.points_ms += ms(started);
        let started = Instant::now();
        self.map.integrate(&points, t);
        self.pending.integrate_ms += ms(started);
        self.stats.add(&st);
        Ok(())
    }

    /// The maps around the vehicle at `stamp_ns` (normally the newest cloud's stamp).
    pub fn maps(&mut self, stamp_ns: u64) -> Result<XRacerMaps, XRacerError> {
        let Some(vehicle) = self.poses.at(stamp_ns) else {
            return Err(XRacerError::NoPose(stamp_ns));
        };
        let t = self.clock(stamp_ns);
        let c = &self.config;
        let res = c.resolution_m;
        let cells = c.cells();
        let (vx, vy) = cell_of(vehicle.translation.x, vehicle.translation.y, res);
        let (ix0, iy0) = (vx - (cells / 2) as i32, vy - (cells / 2) as i32);
        let params = extract_params(c);
        let started = Instant::now();
        let layers = self.map.extract(ix0, iy0, cells, cells, t, &params);
        // Each map prunes one part of the ring, so every column is visited once per
        // PRUNE_PARTS maps (one second at 10 Hz), which bounds the memory just as well.
        self.map.prune_part(
            t,
            c.prune_weight as f32,
            vx,
            vy,
            self.prune_part,
            PRUNE_PARTS,
        );
        self.prune_part = (self.prune_part + 1) % PRUNE_PARTS;

        // Cell (0, 0) is world cell (ix0, iy0): the centre lies on a cell corner of the voxel
        // grid, so map cells and voxel columns coincide.
        let center = PlanarPose::new(f64::from(vx) * res, f64::from(vy) * res, 0.0, 0.0);
        let geometry = GridGeometry::new(cells, cells, res, center, MapFrame::YawFixed)?;
        let extract_ms = ms(started);
        let started = Instant::now();
        let mut filled = layers.elevation.clone();
        if c.ground_under_vegetation {
            fill::ground_under_vegetation(
                &mut filled,
                &layers.vegetation,
                cells,
                cells,
                &fill::VegetationGround {
                    share: c.vegetation_share as f32,
                    bridge_cells: (c.vegetation_bridge_m / res).round() as usize,
                    depth_m: c.vegetation_depth_m as f32,
                    smooth_cells: (c.vegetation_smooth_m / res).round() as usize,
                },
            );
        }
        let fill_cells = (c.fill_distance_m / res).round() as usize;
        fill::fill_gaps(&mut filled, cells, cells, fill_cells);
        let fill_ms = ms(started);
        let started = Instant::now();
        gridmap::risk::compute_into(
            &filled,
            cells,
            cells,
            res,
            (Some(&layers.hard), Some(&layers.soft)),
            &c.risk,
            &mut self.risk,
        )?;
        let wheel = self.risk.wheel();
        let risk_ms = ms(started);
        let hazard: Vec<f32> = wheel
            .iter()
            .map(|&r| {
                if r.is_nan() {
                    f32::NAN
                } else if f64::from(r) >= c.risk.fatal_risk {
                    1.0
                } else {
                    0.0
                }
            })
            .collect();
        let mut map = GridMap::new(geometry, stamp_ns);
        map.add_layer_data("elevation", LayerKind::Height, filled)?;
        map.add_layer_data("reliability", LayerKind::Scalar, layers.reliability)?;
        map.add_layer_data("traversability", LayerKind::Scalar, wheel.to_vec())?;
        if c.component_layers {
            self.risk.to_layers().add_to_map(&mut map, "risk")?;
        }
        map.add_layer_data("observation_count", LayerKind::Scalar, layers.count)?;
        map.add_layer_data("hazard", LayerKind::Scalar, hazard)?;
        self.sequence += 1;
        self.last_timings = UpdateTimings {
            extract_ms,
            fill_ms,
            risk_ms,
            ..std::mem::take(&mut self.pending)
        };
        Ok(XRacerMaps {
            map,
            vehicle: PlanarPose::gravity_aligned(&vehicle),
            sequence: self.sequence,
        })
    }
}

/// A rigid transform as a rotation matrix and a translation: applying it to the hundreds of
/// thousands of points of an update costs half of what the quaternion form does, and the depth
/// row alone is three multiply-adds.
#[derive(Debug, Clone, Copy)]
struct Rigid {
    r: nalgebra::Matrix3<f64>,
    t: Vector3<f64>,
}

impl From<Isometry3<f64>> for Rigid {
    fn from(iso: Isometry3<f64>) -> Self {
        Self {
            r: *iso.rotation.to_rotation_matrix().matrix(),
            t: iso.translation.vector,
        }
    }
}

impl Rigid {
    #[inline]
    fn apply(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.r * p.coords + self.t)
    }

    /// The transformed point's z.
    #[inline]
    fn depth(&self, p: &Point3<f64>) -> f64 {
        self.r[(2, 0)] * p.x + self.r[(2, 1)] * p.y + self.r[(2, 2)] * p.z + self.t.z
    }
}

/// The column extraction's parameters of a configuration.
fn extract_params(c: &XRacerConfig) -> ExtractParams {
    ExtractParams {
        occupied_weight: c.occupied_weight as f32,
        reference_radius_cells: c.reference_radius_cells(),
        canopy_clearance_m: c.canopy_clearance_m as f32,
        obstacle_height_m: c.obstacle_height_m as f32,
        unlabelled_hard: c.unlabelled_hard as f32,
        reliability_points: c.reliability_points as f32,
        vegetation_mask: c
            .vegetation_classes
            .iter()
            .fold(0, |m, &k| m | (1u32 << (k as u32).min(31))),
    }
}

/// Maps per full pass of the voxel map's pruning.
const PRUNE_PARTS: usize = 10;

/// Milliseconds since `t`.
fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// The world cell containing `(x, y)`.
#[inline]
fn cell_of(x: f64, y: f64, res: f64) -> (i32, i32) {
    ((x / res).floor() as i32, (y / res).floor() as i32)
}
