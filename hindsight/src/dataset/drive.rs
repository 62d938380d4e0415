//! One drive as the dataset builder reads it: the sensor recording (as `rr-sim` writes it or the
//! edge spools it) and, when they are not in it, X-Racer's maps from a second recording.
//!
//! Everything is read through `gridmap::recording`: the odometry and the static transforms once
//! (a few kilobytes per second of drive), everything else by time range around each sample, so
//! memory stays bounded independent of the drive's length.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use gridmap::recording::{ReadFilter, RecordedMessage, RecordingReader};
use gridmap::{GridMap, PlanarPose};
use nalgebra::Isometry3;
use rr_proto::foxglove;
use rr_proto::roadrunner::v1 as pb;
use xracer::XRacerMaps;
use xracer::input::{DecodedCloud, PinholeCamera, decode_point_cloud, isometry_from_parts};

use super::DatasetError;

/// Topic of X-Racer's maps (as `rr-xracer run` and the edge write them).
pub const XRACER_TOPIC: &str = "/xracer/map";
/// Topic of the simulator's truth maps.
pub const TRUTH_TOPIC: &str = "/truth/map";
/// Topic of the simulator's odometry-to-world transform.
pub const ODOM_IN_WORLD_TOPIC: &str = "/truth/odom_in_world";
/// How far before a sample the newest LiDAR sweep and X-Racer map may be, ns (one 10 Hz period
/// plus slack).
pub const SENSOR_LOOKBACK_NS: u64 = 150_000_000;
/// How far a camera image or truth map may be from the sample time, ns.
pub const STAMP_TOLERANCE_NS: u64 = 5_000_000;

/// One camera image of a sample.
#[derive(Debug, Clone)]
pub struct CameraFrame {
    /// Camera (optical frame) name.
    pub name: String,
    /// Capture time, ns.
    pub stamp_ns: u64,
    /// The compressed image as recorded (JPEG).
    pub jpeg: Vec<u8>,
    /// Intrinsics.
    pub intrinsics: PinholeCamera,
    /// Camera optical frame in `base`.
    pub base_camera: Isometry3<f64>,
}

/// The sensor data around one sample time.
#[derive(Debug, Clone, Default)]
pub struct SensorFrame {
    /// One image per camera, in camera-name order.
    pub cameras: Vec<CameraFrame>,
    /// The newest sweep of each LiDAR that started at or before the sample time, in LiDAR-name
    /// order.
    pub clouds: Vec<DecodedCloud>,
    /// X-Racer's newest map at or before the sample time.
    pub xracer: Option<XRacerMaps>,
    /// The simulator's truth map at the sample time (within 5 ms), yaw-fixed in `world`.
    pub truth: Option<GridMap>,
}

/// An opened drive.
pub struct Drive {
    sensors_path: PathBuf,
    maps_path: PathBuf,
    sensors: RecordingReader,
    maps: Option<RecordingReader>,
    odometry: Vec<(u64, Isometry3<f64>)>,
    odom_in_world: Vec<(u64, Isometry3<f64>)>,
    extrinsics: BTreeMap<String, Isometry3<f64>>,
    cameras: Vec<String>,
    lidars: Vec<String>,
    metadata: BTreeMap<String, String>,
    rejected_odometry: u64,
}

fn rec_err(path: &Path) -> impl Fn(gridmap::recording::RecordingError) -> DatasetError + '_ {
    move |source| DatasetError::Recording {
        path: path.to_path_buf(),
        source,
    }
}

impl Drive {
    /// Opens a drive: `sensors` holds cameras, LiDARs, odometry and static transforms; `maps`
    /// holds `/xracer/map` when the sensor recording does not. A recording cut by a crash is
    /// recovered up to its last complete chunk.
    pub fn open(sensors: &Path, maps: Option<&Path>) -> Result<Self, DatasetError> {
        let reader = RecordingReader::open_or_recover(sensors).map_err(rec_err(sensors))?;
        let maps_reader = match maps {
            Some(p) => Some(RecordingReader::open_or_recover(p).map_err(rec_err(p))?),
            None => None,
        };
        let counts = reader.info().topic_counts();
        let input = |reason: String| DatasetError::Input {
            path: sensors.to_path_buf(),
            reason,
        };
        let maps_path = maps.unwrap_or(sensors).to_path_buf();
        let map_count = match &maps_reader {
            Some(m) => m.info().topic_counts().get(XRACER_TOPIC).copied(),
            None => counts.get(XRACER_TOPIC).copied(),
        };
        if map_count.unwrap_or(0) == 0 {
            return Err(DatasetError::Input {
                path: maps_path,
                reason: format!(
                    "no {XRACER_TOPIC} messages: hindsight labels are made from X-Racer's maps; run `rr-xracer run {} --out xracer.mcap` and pass it with --xracer",
                    sensors.display()
                ),
            });
        }
        let topic_names = |prefix: &str, suffix: &str| -> Vec<String> {
            counts
                .keys()
                .filter_map(|t| t.strip_prefix(prefix)?.strip_suffix(suffix))
                .filter(|n| !n.is_empty() && !n.contains('/'))
                .map(str::to_string)
                .collect()
        };
        let cameras = topic_names("/camera/", "/image");
        let lidars = topic_names("/lidar/", "/points");
        if cameras.is_empty() {
            return Err(input(
                "no /camera/<name>/image topic: a sample needs the camera images".into(),
            ));
        }
        if lidars.is_empty() {
            return Err(input(
                "no /lidar/<name>/points topic: a sample needs the LiDAR scans".into(),
            ));
        }
        for cam in &cameras {
            if !counts.contains_key(&format!("/camera/{cam}/calibration")) {
                return Err(input(format!(
                    "camera `{cam}` has images but no /camera/{cam}/calibration"
                )));
            }
        }
        if !counts.contains_key("/odom") {
            return Err(input(
                "no /odom topic: samples are placed by the vehicle's odometry".into(),
            ));
        }
        let mut odometry: Vec<(u64, Isometry3<f64>)> = Vec::new();
        let mut odom_in_world = Vec::new();
        let mut extrinsics = BTreeMap::new();
        let mut rejected_odometry = 0u64;
        let filter = ReadFilter::new().topics(["/odom", "/tf_static", ODOM_IN_WORLD_TOPIC]);
        for m in reader.read(&filter) {
            let m = m.map_err(rec_err(sensors))?;
            match &*m.topic {
                "/odom" => {
                    let msg: pb::Odometry = m.decode().map_err(rec_err(sensors))?;
                    let stamp = msg
                        .timestamp
                        .as_ref()
                        .and_then(rr_proto::timestamp_to_nanos);
                    let pose = msg.pose.unwrap_or_default();
                    let iso = isometry_from_parts(
                        pose.position.as_ref(),
                        pose.orientation.as_ref(),
                        "odometry",
                    );
                    match (stamp, iso) {
                        (Some(t), Ok(iso)) if odometry.last().is_none_or(|(l, _)| t > *l) => {
                            odometry.push((t, iso));
                        }
                        _ => rejected_odometry += 1,
                    }
                }
                "/tf_static" => {
                    let tf: foxglove::FrameTransform = m.decode().map_err(rec_err(sensors))?;
                    let iso = isometry_from_parts(
                        tf.translation.as_ref(),
                        tf.rotation.as_ref(),
                        &format!("static transform base -> {}", tf.child_frame_id),
                    )
                    .map_err(|e| input(e.to_string()))?;
                    if tf.parent_frame_id == xracer::BASE_FRAME {
                        extrinsics.insert(tf.child_frame_id, iso);
                    }
                }
                _ => {
                    let tf: foxglove::FrameTransform = m.decode().map_err(rec_err(sensors))?;
                    if let Ok(iso) = isometry_from_parts(
                        tf.translation.as_ref(),
                        tf.rotation.as_ref(),
                        ODOM_IN_WORLD_TOPIC,
                    ) {
                        odom_in_world.push((m.log_time_ns, iso));
                    }
                }
            }
        }
        if odometry.len() < 2 {
            return Err(input(format!(
                "{} usable odometry poses (of {} messages): need at least two",
                odometry.len(),
                counts.get("/odom").copied().unwrap_or(0)
            )));
        }
        let metadata = reader.info().metadata_entries("rr-sim");
        Ok(Self {
            sensors_path: sensors.to_path_buf(),
            maps_path,
            sensors: reader,
            maps: maps_reader,
            odometry,
            odom_in_world,
            extrinsics,
            cameras,
            lidars,
            metadata,
            rejected_odometry,
        })
    }

    /// The sensor recording's path.
    pub fn sensors_path(&self) -> &Path {
        &self.sensors_path
    }

    /// The path of the recording holding `/xracer/map`.
    pub fn maps_path(&self) -> &Path {
        &self.maps_path
    }

    /// Camera names, sorted.
    pub fn cameras(&self) -> &[String] {
        &self.cameras
    }

    /// LiDAR names, sorted.
    pub fn lidars(&self) -> &[String] {
        &self.lidars
    }

    /// The world (`<ecoregion>:<seed>`) from the simulator's metadata, if recorded.
    pub fn world(&self) -> Option<&str> {
        self.metadata.get("world").map(String::as_str)
    }

    /// Odometry messages dropped as unusable (bad stamp, out of order, bad pose).
    pub fn rejected_odometry(&self) -> u64 {
        self.rejected_odometry
    }

    /// First and last odometry stamps.
    pub fn time_span(&self) -> (u64, u64) {
        let first = self.odometry.first().map_or(0, |p| p.0);
        let last = self.odometry.last().map_or(0, |p| p.0);
        (first, last)
    }

    /// The odometry pose of `base` at `stamp_ns`, interpolated; `None` outside the odometry's
    /// span.
    pub fn pose_at(&self, stamp_ns: u64) -> Option<Isometry3<f64>> {
        interpolate(&self.odometry, stamp_ns)
    }

    /// The odometry frame in `world` at `stamp_ns` (simulator drives only).
    pub fn odom_in_world_at(&self, stamp_ns: u64) -> Option<Isometry3<f64>> {
        let i = self.odom_in_world.partition_point(|(t, _)| *t < stamp_ns);
        let near = |j: usize| {
            self.odom_in_world
                .get(j)
                .filter(|(t, _)| t.abs_diff(stamp_ns) <= 50_000_000)
        };
        near(i).or_else(|| near(i.wrapping_sub(1))).map(|(_, p)| *p)
    }

    /// Static transform of `frame` in `base`.
    pub fn extrinsic(&self, frame: &str) -> Option<Isometry3<f64>> {
        self.extrinsics.get(frame).copied()
    }

    /// Sample times: every image of the first camera (cameras are hardware-synchronised) once the
    /// vehicle has moved at least `min_travel_m` since the previous sample (paper Section IV-A:
    /// a sample every 0.2 m).
    ///
    /// With `truth_only`, only frames that have a `/truth/map` (within 5 ms) are candidates: an
    /// evaluation set against the simulator's truth, which is recorded at a lower rate.
    pub fn sample_times(
        &self,
        min_travel_m: f64,
        truth_only: bool,
    ) -> Result<Vec<u64>, DatasetError> {
        let topic = format!("/camera/{}/image", self.cameras[0]);
        let mut truth_stamps = Vec::new();
        if truth_only {
            for m in self.sensors.read(&ReadFilter::new().topic(TRUTH_TOPIC)) {
                truth_stamps.push(m.map_err(rec_err(&self.sensors_path))?.log_time_ns);
            }
            if truth_stamps.is_empty() {
                return Err(DatasetError::Input {
                    path: self.sensors_path.clone(),
                    reason: format!(
                        "no {TRUTH_TOPIC}: a truth-only set needs a simulator drive recorded with truth.rate_hz > 0"
                    ),
                });
            }
        }
        let mut times = Vec::new();
        let mut last: Option<Isometry3<f64>> = None;
        for m in self.sensors.read(&ReadFilter::new().topic(&topic)) {
            let m = m.map_err(rec_err(&self.sensors_path))?;
            if truth_only {
                let i = truth_stamps.partition_point(|t| *t < m.log_time_ns);
                let near = |j: usize| {
                    truth_stamps
                        .get(j)
                        .is_some_and(|t| t.abs_diff(m.log_time_ns) <= STAMP_TOLERANCE_NS)
                };
                if !(near(i) || near(i.wrapping_sub(1))) {
                    continue;
                }
            }
            let Some(pose) = self.pose_at(m.log_time_ns) else {
                continue;
            };
            let moved = last.is_none_or(|l| {
                (pose.translation.vector - l.translation.vector).norm() >= min_travel_m
            });
            if moved {
                times.push(m.log_time_ns);
                last = Some(pose);
            }
        }
        Ok(times)
    }

    /// X-Racer's maps in time order; a map that does not decode is logged and counted by the
    /// caller through the `Err` item, never fatal.
    pub fn xracer_maps(
        &self,
    ) -> impl Iterator<Item = Result<Result<XRacerMaps, String>, DatasetError>> + '_ {
        let (reader, path) = match &self.maps {
            Some(r) => (r, &self.maps_path),
            None => (&self.sensors, &self.sensors_path),
        };
        reader
            .read(&ReadFilter::new().topic(XRACER_TOPIC))
            .map(move |m| {
                let m = m.map_err(rec_err(path))?;
                Ok(decode_xracer(&m))
            })
    }

    /// The sensor data around `stamp_ns`: the images taken at it, the newest sweep per LiDAR and
    /// X-Racer's newest map no more than 150 ms before it, the truth map at it.
    pub fn sensor_frame(&self, stamp_ns: u64) -> Result<SensorFrame, DatasetError> {
        let start = stamp_ns.saturating_sub(SENSOR_LOOKBACK_NS);
        let end = stamp_ns + STAMP_TOLERANCE_NS + 1;
        let mut topics: Vec<String> = Vec::new();
        for c in &self.cameras {
            topics.push(format!("/camera/{c}/image"));
            topics.push(format!("/camera/{c}/calibration"));
        }
        for l in &self.lidars {
            topics.push(format!("/lidar/{l}/points"));
        }
        topics.push(TRUTH_TOPIC.into());
        if self.maps.is_none() {
            topics.push(XRACER_TOPIC.into());
        }
        let filter = ReadFilter::new()
            .time_range(start, end)
            .topics(topics.iter().map(String::as_str));
        let mut images: BTreeMap<String, (u64, Vec<u8>)> = BTreeMap::new();
        let mut calibrations: BTreeMap<String, foxglove::CameraCalibration> = BTreeMap::new();
        let mut clouds: BTreeMap<String, (u64, foxglove::PointCloud)> = BTreeMap::new();
        let mut frame = SensorFrame::default();
        let path = &self.sensors_path;
        for m in self.sensors.read(&filter) {
            let m = m.map_err(rec_err(path))?;
            let t = m.log_time_ns;
            let topic = &*m.topic;
            if topic == TRUTH_TOPIC {
                if t.abs_diff(stamp_ns) <= STAMP_TOLERANCE_NS {
                    let msg: pb::MapSet = m.decode().map_err(rec_err(path))?;
                    match GridMap::from_map_set(&msg) {
                        Ok(map) => frame.truth = Some(map),
                        Err(e) => tracing::warn!(stamp_ns = t, "truth map skipped: {e}"),
                    }
                }
            } else if topic == XRACER_TOPIC {
                if t <= stamp_ns
                    && let Ok(maps) = decode_xracer(&m)
                {
                    frame.xracer = Some(maps);
                }
            } else if let Some(rest) = topic.strip_prefix("/camera/") {
                if t.abs_diff(stamp_ns) > STAMP_TOLERANCE_NS {
                    continue;
                }
                if let Some(name) = rest.strip_suffix("/image") {
                    let img: foxglove::CompressedImage = m.decode().map_err(rec_err(path))?;
                    images.insert(name.to_string(), (t, img.data));
                } else if let Some(name) = rest.strip_suffix("/calibration") {
                    let cal: foxglove::CameraCalibration = m.decode().map_err(rec_err(path))?;
                    calibrations.insert(name.to_string(), cal);
                }
            } else if let Some(name) = topic
                .strip_prefix("/lidar/")
                .and_then(|r| r.strip_suffix("/points"))
                && t <= stamp_ns + STAMP_TOLERANCE_NS
            {
                let cloud: foxglove::PointCloud = m.decode().map_err(rec_err(path))?;
                let cloud_stamp = cloud
                    .timestamp
                    .as_ref()
                    .and_then(rr_proto::timestamp_to_nanos)
                    .unwrap_or(t);
                if cloud_stamp <= stamp_ns {
                    clouds.insert(name.to_string(), (cloud_stamp, cloud));
                }
            }
        }
        if let Some(maps) = &self.maps {
            let f = ReadFilter::new()
                .time_range(start, stamp_ns + 1)
                .topic(XRACER_TOPIC);
            for m in maps.read(&f) {
                let m = m.map_err(rec_err(&self.maps_path))?;
                if let Ok(x) = decode_xracer(&m) {
                    frame.xracer = Some(x);
                }
            }
        }
        for (name, (t, jpeg)) in images {
            let Some(cal) = calibrations.get(&name) else {
                continue;
            };
            let Ok(intrinsics) = PinholeCamera::from_calibration(cal) else {
                continue;
            };
            let Some(base_camera) = self.extrinsic(&cal.frame_id) else {
                continue;
            };
            frame.cameras.push(CameraFrame {
                name,
                stamp_ns: t,
                jpeg,
                intrinsics,
                base_camera,
            });
        }
        for (name, (_, cloud)) in clouds {
            match decode_point_cloud(&cloud) {
                Ok(d) => frame.clouds.push(d),
                Err(e) => tracing::warn!(lidar = %name, "point cloud skipped: {e}"),
            }
        }
        Ok(frame)
    }
}

fn decode_xracer(m: &RecordedMessage) -> Result<XRacerMaps, String> {
    let msg: pb::MapSet = m.decode().map_err(|e| e.to_string())?;
    XRacerMaps::from_map_set(&msg).map_err(|e| e.to_string())
}

/// Linear position / spherical rotation interpolation in a time-sorted pose list; `None`
/// outside its span.
pub fn interpolate(poses: &[(u64, Isometry3<f64>)], stamp_ns: u64) -> Option<Isometry3<f64>> {
    let (first, _) = *poses.first()?;
    let (last, last_pose) = *poses.last()?;
    if stamp_ns == last {
        return Some(last_pose);
    }
    if stamp_ns < first || stamp_ns > last {
        return None;
    }
    let i = poses.partition_point(|p| p.0 <= stamp_ns);
    let (t0, p0) = poses[i - 1];
    let (t1, p1) = poses[i];
    let w = (stamp_ns - t0) as f64 / (t1 - t0) as f64;
    Some(p0.lerp_slerp(&p1, w))
}

/// The gravity-aligned base frame of a pose (position and yaw; paper Section III-A).
pub fn gravity_aligned(pose: &Isometry3<f64>) -> PlanarPose {
    PlanarPose::gravity_aligned(pose)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn interpolation_is_linear_and_bounded() {
        let p = |x: f64| {
            Isometry3::from_parts(Translation3::new(x, 0.0, 0.0), UnitQuaternion::identity())
        };
        let poses = vec![(100, p(0.0)), (200, p(1.0)), (300, p(3.0))];
        assert_eq!(interpolate(&poses, 99), None);
        assert_eq!(interpolate(&poses, 301), None);
        let x = |t| interpolate(&poses, t).map(|i| i.translation.x);
        assert_eq!(x(100), Some(0.0));
        assert_eq!(x(150), Some(0.5));
        assert_eq!(x(250), Some(2.0));
        assert_eq!(x(300), Some(3.0));
    }
}
