//! Network frames from the live sensor stream: the edge's counterpart of the dataset builder's
//! sample assembly (`hindsight::dataset::build`), so that the model sees on the vehicle what it
//! saw in training.
//!
//! A frame is due when every camera the model knows has an image within 5 ms of the others.
//! It is assembled once the odometry covers its time (or 100 ms of later input show that it
//! will not): the sample frame is the gravity-aligned base frame at the frame time (paper
//! Section III-A); each camera's optical frame is placed through the pose at its own capture
//! time; each LiDAR point is motion-compensated through the pose at its firing time (to 1 ms);
//! the prior elevation is the previous prediction moved to the current pose (Section III-D).
//! Only the newest due frame is kept: when the network is slower than the cameras, older
//! frames are skipped (and counted), never queued.

use std::collections::{BTreeMap, VecDeque};

use gridmap::recording::RecordedMessage;
use gridmap::resample::Interpolation;
use gridmap::{GridGeometry, GridMap, LayerKind, MapFrame, PlanarPose};
use nalgebra::Isometry3;
use prost::Message;
use roadrunner::frame::{CameraInput, Frame, RgbImage};
use rr_proto::foxglove;
use rr_proto::roadrunner::v1 as pb;
use xracer::input::{DecodedCloud, PinholeCamera, decode_point_cloud, isometry_from_parts};
use xracer::{PointFilter, XRacerConfig};

/// How far apart the images of one frame may be, ns.
pub const CAMERA_SYNC_NS: u64 = 5_000_000;
/// How long a due frame waits for odometry past its time (in later input), ns.
pub const ODOMETRY_WAIT_NS: u64 = 100_000_000;
/// Odometry kept, ns: the oldest point of a sweep is one sweep period before the frame.
const POSE_HISTORY_NS: u64 = 3_000_000_000;
/// A previous prediction older than this is no prior, ns (the dataset's rule for its prior).
const PRIOR_MAX_AGE_NS: u64 = 1_000_000_000;

/// A frame ready for the network, with what the map needs to be placed.
#[derive(Debug, Clone)]
pub struct AssembledFrame {
    /// The network input.
    pub frame: Frame,
    /// The sample frame (gravity-aligned base at the frame time) in the odometry frame.
    pub pose: PlanarPose,
    /// Input log time of the newest image of the frame, ns (latency is measured from it).
    pub arrival_log_ns: u64,
}

/// Counters of the assembler.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AssemblyStats {
    /// Frames assembled.
    pub frames: u64,
    /// Due frames replaced by a newer one before they were taken.
    pub skipped: u64,
    /// Frames assembled with the odometry held (no pose after the frame time arrived).
    pub held_pose: u64,
    /// Frames dropped for lack of any pose or any point.
    pub incomplete: u64,
    /// Images that did not decode.
    pub bad_images: u64,
}

/// The previous prediction, for the next frame's prior.
#[derive(Debug, Clone)]
struct PriorMap {
    map: GridMap,
}

/// Assembles network frames from sensor messages in arrival order.
pub struct FrameAssembler {
    cameras: Vec<String>,
    rows: usize,
    cols: usize,
    resolution_m: f64,
    elevation_scale: f32,
    filter: PointFilter,
    extrinsics: BTreeMap<String, Isometry3<f64>>,
    calibrations: BTreeMap<String, (PinholeCamera, String)>,
    poses: VecDeque<(u64, Isometry3<f64>)>,
    /// Newest image per camera: (stamp, log time, JPEG).
    images: BTreeMap<String, (u64, u64, Vec<u8>)>,
    /// Two newest sweeps per LiDAR (a sweep stamped after the frame must not be used).
    clouds: BTreeMap<String, VecDeque<DecodedCloud>>,
    /// The due frame: (frame time, log time of its newest image).
    due: Option<(u64, u64)>,
    last_frame_ns: Option<u64>,
    prior: Option<PriorMap>,
    stats: AssemblyStats,
}

impl std::fmt::Debug for FrameAssembler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameAssembler")
            .field("cameras", &self.cameras)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

fn stamp_or(ts: Option<&rr_proto::Timestamp>, fallback: u64) -> u64 {
    ts.and_then(rr_proto::timestamp_to_nanos)
        .unwrap_or(fallback)
}

impl FrameAssembler {
    /// An assembler for a model with `cameras` on a `rows x cols` grid of `resolution_m`,
    /// filtering points as X-Racer's configuration does (the dataset builder's filter).
    pub fn new(
        cameras: &[String],
        rows: usize,
        cols: usize,
        resolution_m: f64,
        elevation_scale: f32,
        xracer: &XRacerConfig,
    ) -> Self {
        Self {
            cameras: cameras.to_vec(),
            rows,
            cols,
            resolution_m,
            elevation_scale,
            filter: PointFilter::new(xracer),
            extrinsics: BTreeMap::new(),
            calibrations: BTreeMap::new(),
            poses: VecDeque::new(),
            images: BTreeMap::new(),
            clouds: BTreeMap::new(),
            due: None,
            last_frame_ns: None,
            prior: None,
            stats: AssemblyStats::default(),
        }
    }

    /// Time of the frame waiting for odometry or for the network, if any.
    pub fn due_stamp(&self) -> Option<u64> {
        self.due.map(|(t, _)| t)
    }

    /// The counters.
    pub fn stats(&self) -> AssemblyStats {
        self.stats
    }

    /// Takes one message; `Err` names what was wrong with it (the caller counts it).
    pub fn feed(&mut self, m: &RecordedMessage) -> Result<(), String> {
        let topic = &*m.topic;
        let t = m.log_time_ns;
        if topic == "/odom" {
            let msg = pb::Odometry::decode(m.data.as_slice()).map_err(|e| e.to_string())?;
            let pose = msg.pose.unwrap_or_default();
            let iso = isometry_from_parts(
                pose.position.as_ref(),
                pose.orientation.as_ref(),
                "odometry",
            )
            .map_err(|e| e.to_string())?;
            let stamp = stamp_or(msg.timestamp.as_ref(), t);
            if self.poses.back().is_some_and(|(l, _)| stamp <= *l) {
                return Err(format!(
                    "odometry at {stamp} ns is not after the previous pose"
                ));
            }
            self.poses.push_back((stamp, iso));
            while self
                .poses
                .front()
                .is_some_and(|(f, _)| stamp - f > POSE_HISTORY_NS)
            {
                self.poses.pop_front();
            }
        } else if topic == "/tf_static" {
            let tf =
                foxglove::FrameTransform::decode(m.data.as_slice()).map_err(|e| e.to_string())?;
            if tf.parent_frame_id == xracer::BASE_FRAME {
                let iso = isometry_from_parts(
                    tf.translation.as_ref(),
                    tf.rotation.as_ref(),
                    &format!("static transform base -> {}", tf.child_frame_id),
                )
                .map_err(|e| e.to_string())?;
                self.extrinsics.insert(tf.child_frame_id, iso);
            }
        } else if let Some(rest) = topic.strip_prefix("/camera/") {
            if let Some(name) = rest.strip_suffix("/calibration") {
                let cal = foxglove::CameraCalibration::decode(m.data.as_slice())
                    .map_err(|e| e.to_string())?;
                let k = PinholeCamera::from_calibration(&cal).map_err(|e| e.to_string())?;
                self.calibrations
                    .insert(name.to_string(), (k, cal.frame_id.clone()));
            } else if let Some(name) = rest.strip_suffix("/image") {
                if !self.cameras.iter().any(|c| c == name) {
                    return Ok(());
                }
                let img = foxglove::CompressedImage::decode(m.data.as_slice())
                    .map_err(|e| e.to_string())?;
                let stamp = stamp_or(img.timestamp.as_ref(), t);
                self.images.insert(name.to_string(), (stamp, t, img.data));
                self.check_due(stamp, t);
            }
        } else if topic.starts_with("/lidar/") && topic.ends_with("/points") {
            let cloud =
                foxglove::PointCloud::decode(m.data.as_slice()).map_err(|e| e.to_string())?;
            let mut d = decode_point_cloud(&cloud).map_err(|e| e.to_string())?;
            d.stamp_ns = stamp_or(cloud.timestamp.as_ref(), t);
            let q = self.clouds.entry(topic.to_string()).or_default();
            q.push_back(d);
            while q.len() > 2 {
                q.pop_front();
            }
        }
        Ok(())
    }

    /// A frame is due when every camera has an image within [`CAMERA_SYNC_NS`] of `stamp`.
    fn check_due(&mut self, stamp: u64, log_ns: u64) {
        let synced = self.cameras.iter().all(|c| {
            self.images
                .get(c)
                .is_some_and(|(s, _, _)| s.abs_diff(stamp) <= CAMERA_SYNC_NS)
        });
        if !synced || self.last_frame_ns.is_some_and(|l| stamp <= l) {
            return;
        }
        let frame_t = self
            .cameras
            .iter()
            .filter_map(|c| self.images.get(c).map(|(s, _, _)| *s))
            .max()
            .unwrap_or(stamp);
        if let Some((old, _)) = self.due
            && old != frame_t
        {
            self.stats.skipped += 1;
        }
        self.due = Some((frame_t, log_ns));
    }

    /// The due frame, once the odometry covers it (or `now_log_ns` is [`ODOMETRY_WAIT_NS`] past
    /// it); `None` otherwise. A taken frame is no longer due.
    pub fn take_ready(&mut self, now_log_ns: u64) -> Option<AssembledFrame> {
        let (t, arrival) = self.due?;
        let covered = self.poses.back().is_some_and(|(l, _)| *l >= t);
        if !covered && now_log_ns < arrival + ODOMETRY_WAIT_NS {
            return None;
        }
        self.due = None;
        self.last_frame_ns = Some(t);
        if !covered && !self.poses.is_empty() {
            self.stats.held_pose += 1;
        }
        match self.assemble(t, arrival) {
            Some(f) => {
                self.stats.frames += 1;
                Some(f)
            }
            None => {
                self.stats.incomplete += 1;
                None
            }
        }
    }

    /// The pose at `t`: interpolated inside the history, the newest one after it (held), the
    /// oldest one before it.
    fn pose_at(&self, t: u64) -> Option<Isometry3<f64>> {
        let (first, first_pose) = *self.poses.front()?;
        let (last, last_pose) = *self.poses.back()?;
        if t >= last {
            return Some(last_pose);
        }
        if t <= first {
            return Some(first_pose);
        }
        let i = self.poses.partition_point(|p| p.0 <= t);
        let (t0, p0) = self.poses[i - 1];
        let (t1, p1) = self.poses[i];
        let w = (t - t0) as f64 / (t1 - t0) as f64;
        Some(p0.lerp_slerp(&p1, w))
    }

    fn geometry(&self, center: PlanarPose) -> Option<GridGeometry> {
        GridGeometry::new(
            self.rows,
            self.cols,
            self.resolution_m,
            center,
            MapFrame::RobotCentric,
        )
        .ok()
    }

    fn assemble(&mut self, t: u64, arrival_log_ns: u64) -> Option<AssembledFrame> {
        let odom_base = self.pose_at(t)?;
        let pose = PlanarPose::gravity_aligned(&odom_base);
        let to_sample = pose.to_isometry3().inverse();
        let mut cameras = Vec::with_capacity(self.cameras.len());
        for name in &self.cameras {
            let (Some((stamp, _, jpeg)), Some((k, frame_id))) =
                (self.images.get(name), self.calibrations.get(name))
            else {
                continue;
            };
            let Some(base_camera) = self.extrinsics.get(frame_id) else {
                continue;
            };
            let image = match RgbImage::from_jpeg(jpeg, Some([k.width, k.height])) {
                Ok(img) => Some(img),
                Err(e) => {
                    self.stats.bad_images += 1;
                    tracing::debug!(camera = %name, "image skipped: {e}");
                    None
                }
            };
            let cam_pose = self.pose_at(*stamp).unwrap_or(odom_base);
            let m = (to_sample * cam_pose * base_camera).to_homogeneous();
            cameras.push(CameraInput {
                name: name.clone(),
                image,
                intrinsics: [[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]],
                camera_to_base: std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)])),
            });
        }
        let mut points = Vec::new();
        for sweeps in self.clouds.values() {
            let Some(cloud) = sweeps
                .iter()
                .rev()
                .find(|c| c.stamp_ns <= t + CAMERA_SYNC_NS)
            else {
                continue;
            };
            let Some(extrinsic) = self.extrinsics.get(&cloud.frame_id) else {
                continue;
            };
            let poses = &*self;
            self.filter.compensated_points(
                cloud,
                extrinsic,
                |tp| to_sample * poses.pose_at(tp).unwrap_or(odom_base),
                &mut points,
            );
        }
        if points.is_empty() || cameras.is_empty() {
            return None;
        }
        let prior = self.prior_at(pose, t);
        Some(AssembledFrame {
            frame: Frame {
                stamp_ns: t,
                cameras,
                points,
                prior_elevation: prior,
            },
            pose,
            arrival_log_ns,
        })
    }

    /// The previous prediction's elevation on the grid at `pose`, normalised, unknown NaN.
    fn prior_at(&self, pose: PlanarPose, t: u64) -> Option<Vec<f32>> {
        let prev = self.prior.as_ref()?;
        prior_from(&prev.map, &self.geometry(pose)?, t, self.elevation_scale)
    }

    /// A prediction on the grid at `pose` as a map (`elevation` metres relative to the pose,
    /// `traversability` risk), remembered as the next frame's prior.
    pub fn prediction_map(
        &mut self,
        pose: PlanarPose,
        stamp_ns: u64,
        elevation: Vec<f32>,
        traversability: Vec<f32>,
    ) -> Result<GridMap, String> {
        let g = self
            .geometry(pose)
            .ok_or_else(|| format!("no map geometry at pose {pose:?}"))?;
        let mut map = GridMap::new(g, stamp_ns);
        map.add_layer_data("elevation", LayerKind::Height, elevation)
            .map_err(|e| e.to_string())?;
        map.add_layer_data("traversability", LayerKind::Scalar, traversability)
            .map_err(|e| e.to_string())?;
        self.prior = Some(PriorMap { map: map.clone() });
        Ok(map)
    }
}

/// A previous prediction as the prior of the frame at `stamp_ns` (Section III-D): moved onto
/// `geometry` (absolute heights kept by the resample), normalised by the model's elevation
/// scale, unknown cells NaN; none when the prediction is over a second old. Production's prior
/// (the assembler) and the shadow candidate's (its own predictions) follow this one rule.
pub fn prior_from(
    previous: &GridMap,
    geometry: &GridGeometry,
    stamp_ns: u64,
    elevation_scale: f32,
) -> Option<Vec<f32>> {
    if stamp_ns.saturating_sub(previous.timestamp_ns()) > PRIOR_MAX_AGE_NS {
        return None;
    }
    let moved = previous.resample(geometry, Interpolation::Nearest);
    let e = moved.layer("elevation").ok()?;
    Some(
        e.iter()
            .map(|v| (v * elevation_scale).clamp(-1.0, 1.0))
            .collect(),
    )
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn assembler() -> FrameAssembler {
        let xr = XRacerConfig::preset("cpu").unwrap();
        FrameAssembler::new(&["camera_front".to_string()], 16, 16, 1.0, 0.05, &xr)
    }

    #[test]
    fn the_prior_is_the_last_prediction_moved_to_the_new_pose() {
        let mut a = assembler();
        let t0 = 1_000_000_000;
        let p0 = PlanarPose::new(10.0, 5.0, 2.0, 0.0);
        a.prediction_map(p0, t0, vec![1.0; 256], vec![0.1; 256])
            .unwrap();
        // 4 m forward and 0.5 m up: the prior keeps the absolute height (1 m above the old base
        // is 0.5 m above the new one), normalised by 0.05; the 4 columns ahead are unknown.
        let p1 = PlanarPose::new(14.0, 5.0, 2.5, 0.0);
        let prior = a.prior_at(p1, t0 + 100_000_000).unwrap();
        for r in 0..16 {
            for c in 0..16 {
                let v = prior[r * 16 + c];
                if c < 12 {
                    assert!((v - 0.025).abs() < 1e-6, "({r}, {c}): {v}");
                } else {
                    assert!(v.is_nan(), "({r}, {c}): {v}");
                }
            }
        }
        // Turned by 90 degrees in place: the columns ahead now come from the old rows.
        let p2 = PlanarPose::new(10.0, 5.0, 2.0, std::f64::consts::FRAC_PI_2);
        let prior = a.prior_at(p2, t0 + 100_000_000).unwrap();
        assert!(prior.iter().all(|v| (v - 0.05).abs() < 1e-6));
        // More than a second later the old prediction is no prior.
        assert!(a.prior_at(p1, t0 + 1_500_000_000).is_none());
    }

    #[test]
    fn a_frame_is_due_only_when_every_camera_is_in_sync() {
        let xr = XRacerConfig::preset("cpu").unwrap();
        let cams = ["camera_front".to_string(), "camera_rear".to_string()];
        let mut a = FrameAssembler::new(&cams, 16, 16, 1.0, 0.05, &xr);
        let image = |name: &str, t: u64| RecordedMessage {
            topic: format!("/camera/{name}/image").into(),
            schema_name: "foxglove.CompressedImage".into(),
            message_encoding: "protobuf".into(),
            log_time_ns: t,
            publish_time_ns: t,
            sequence: 0,
            data: foxglove::CompressedImage {
                timestamp: Some(rr_proto::timestamp_from_nanos(t)),
                frame_id: name.into(),
                data: vec![0xff, 0xd8],
                format: "jpeg".into(),
            }
            .encode_to_vec(),
        };
        a.feed(&image("camera_front", 100_000_000)).unwrap();
        assert_eq!(a.due_stamp(), None);
        // 20 ms apart: not one frame.
        a.feed(&image("camera_rear", 120_000_000)).unwrap();
        assert_eq!(a.due_stamp(), None);
        a.feed(&image("camera_front", 122_000_000)).unwrap();
        assert_eq!(a.due_stamp(), Some(122_000_000));
        // A newer synced pair replaces the due frame, which counts as skipped.
        a.feed(&image("camera_rear", 220_000_000)).unwrap();
        a.feed(&image("camera_front", 221_000_000)).unwrap();
        assert_eq!(a.due_stamp(), Some(221_000_000));
        assert_eq!(a.stats().skipped, 1);
        // Without odometry it waits 100 ms of later input, then gives up (no pose, no frame).
        assert!(a.take_ready(250_000_000).is_none());
        assert_eq!(a.due_stamp(), Some(221_000_000));
        assert!(a.take_ready(330_000_000).is_none());
        assert_eq!(a.due_stamp(), None);
        assert_eq!(a.stats().incomplete, 1);
        // A malformed message is an error the caller counts.
        let mut bad = image("camera_front", 400_000_000);
        bad.data = vec![0xff; 7];
        assert!(a.feed(&bad).is_err());
    }
}
