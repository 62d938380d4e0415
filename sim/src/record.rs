//! Drives a simulated vehicle through a world and writes what it senses as an MCAP recording,
//! with the same Foxglove-compatible messages a real vehicle's recorder would write, plus the
//! privileged ground truth under its own `/truth/` topic prefix.
//!
//! Topics (all protobuf, schemas from `rr-proto`):
//!
//! | topic | type | rate |
//! |---|---|---|
//! | `/camera/<name>/image` | `foxglove.CompressedImage` (jpeg) | camera rate |
//! | `/camera/<name>/calibration` | `foxglove.CameraCalibration` | camera rate |
//! | `/camera/<name>/semantic` | `foxglove.CompressedImage` (png, labels = `SemanticClass` values) | camera rate |
//! | `/lidar/<name>/points` | `foxglove.PointCloud` (x, y, z, intensity, ring, time) | 10 Hz |
//! | `/tf_static` | `foxglove.FrameTransform` base → every sensor | once |
//! | `/tf` | `foxglove.FrameTransform` odom → base | odometry rate |
//! | `/odom` | `roadrunner.v1.Odometry` | odometry rate |
//! | `/truth/pose` | `foxglove.PoseInFrame` base in `world` | odometry rate |
//! | `/truth/odom_in_world` | `foxglove.FrameTransform` world → odom | odometry rate |
//! | `/truth/follower_pose` | `foxglove.PoseInFrame` the following vehicle, when enabled | odometry rate |
//! | `/truth/map` | `roadrunner.v1.MapSet` elevation, class, risk (yaw-fixed, `world` frame) | truth rate |
//!
//! A metadata record `rr-sim` holds the world, seed, preset, overrides and simulator version.
//! Everything is a pure function of the configuration: the same arguments give the same bytes.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::mpsc::{SyncSender, sync_channel};
use std::thread::JoinHandle;

use gridmap::recording::{RecordingError, RecordingSummary, RecordingWriter, WriterOptions};
use gridmap::{GridGeometry, LayerEncoding, MapFrame, PlanarPose};
use nalgebra::{Isometry3, Point2};
use rayon::prelude::*;
use rr_proto::foxglove::{FrameTransform, Pose, PoseInFrame, Quaternion, Vector3};
use rr_proto::roadrunner::v1 as pb;
use rr_proto::timestamp_from_nanos;

use crate::camera::{CameraRenderer, CameraRigConfig, RenderConfig};
use crate::lidar::{LidarModel, LidarRig, SweepTime};
use crate::scene::{Material, OrientedBox, SemanticClass, WithActors};
use crate::vehicle::{OdometryNoise, Trajectory, VehicleConfig, VehicleSim};
use crate::world::{RouteKind, World, WorldError, WorldId};

/// Version of the simulator written into every recording.
pub const SIM_VERSION: &str = env!("CARGO_PKG_VERSION");

/// Log time of the first message of every recording (2026-01-01T00:00:00Z), fixed so recordings
/// are reproducible byte for byte.
pub const EPOCH_NS: u64 = 1_767_225_600_000_000_000;

/// Errors from configuring or running a simulated drive.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The preset name is not known.
    #[error("unknown preset `{0}`; valid presets are {valid}", valid = PRESETS.join(", "))]
    UnknownPreset(String),
    /// An override is malformed, names no field or has a bad value.
    #[error("bad override `{text}`: {reason}")]
    BadOverride {
        /// The override as given.
        text: String,
        /// What is wrong and what is accepted.
        reason: String,
    },
    /// A configuration value is out of range.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// The world could not answer a query (route, truth).
    #[error(transparent)]
    World(#[from] WorldError),
    /// The vehicle could not drive the route.
    #[error(transparent)]
    Vehicle(#[from] crate::vehicle::VehicleError),
    /// Writing the recording failed.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// Encoding a camera image failed.
    #[error(transparent)]
    Camera(#[from] crate::camera::CameraError),
    /// The recording writer stopped on an error (reported separately).
    #[error("the recording writer stopped")]
    WriterStopped,
}

/// Half size of the following vehicle's body box (a side-by-side like the ego vehicle).
const FOLLOWER_HALF_EXTENTS: nalgebra::Vector3<f64> = nalgebra::Vector3::new(1.5, 0.8, 0.95);

/// What the following vehicle looks like to cameras and LiDARs.
const FOLLOWER_MATERIAL: Material = Material {
    class: SemanticClass::Vehicle,
    albedo: [0.12, 0.16, 0.32],
    reflectivity: 0.6,
    texture: 0.0,
};

/// The following vehicle's base pose at `t`: it drives the ego vehicle's own path `lag_s` seconds
/// later and joins once the ego vehicle has cleared the start; `None` before that or when off.
pub fn follower_pose(trajectory: &Trajectory, lag_s: f64, t: f64) -> Option<Isometry3<f64>> {
    (lag_s > 0.0 && t >= lag_s).then(|| trajectory.truth_at(t - lag_s))
}

/// The world with the following vehicle (if any) at time `t`.
pub fn scene_with_follower<'a>(
    world: &'a World,
    trajectory: &Trajectory,
    lag_s: f64,
    t: f64,
) -> WithActors<'a, World> {
    WithActors {
        scene: world,
        actors: follower_pose(trajectory, lag_s, t)
            .map(|pose| OrientedBox {
                pose: pose * nalgebra::Translation3::new(0.0, 0.0, FOLLOWER_HALF_EXTENTS.z),
                half_extents: FOLLOWER_HALF_EXTENTS,
            })
            .into_iter()
            .collect(),
        material: FOLLOWER_MATERIAL,
    }
}

/// Preset names.
pub const PRESETS: [&str; 2] = ["cpu", "paper"];

/// Everything that determines a simulated drive.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Preset the configuration started from.
    pub preset: String,
    /// `key=value` overrides applied on top of the preset, in order.
    pub overrides: Vec<String>,
    /// Camera rig.
    pub cameras: CameraRigConfig,
    /// Camera rendering.
    pub render: RenderConfig,
    /// LiDAR model (all three LiDARs).
    pub lidar: LidarModel,
    /// Camera frame rate, Hz (the LiDARs always spin at their own rate).
    pub camera_rate_hz: f64,
    /// Odometry, `/tf` and `/truth/pose` rate, Hz.
    pub odometry_rate_hz: f64,
    /// Truth map rate, Hz (0 disables `/truth/map`).
    pub truth_rate_hz: f64,
    /// Side of the square truth map, metres.
    pub truth_size_m: f64,
    /// Cell size of the truth map, metres.
    pub truth_resolution_m: f64,
    /// JPEG quality, 1–100.
    pub jpeg_quality: u8,
    /// Vehicle limits.
    pub vehicle: VehicleConfig,
    /// Odometry drift model.
    pub odometry: OdometryNoise,
    /// zstd chunk size of the recording, bytes.
    pub chunk_size: u64,
    /// A second vehicle follows the ego vehicle along its path this many seconds behind (the
    /// paper's failure case for hindsight labels); 0 disables it.
    pub follower_lag_s: f64,
}

impl SimConfig {
    /// The configuration of a named preset: `paper` (4 x 512x384 images, full VLP-32C, 0.2 m
    /// truth) or `cpu` (small images and coarse azimuth so the flywheel runs on two cores).
    pub fn preset(name: &str) -> Result<Self, SimError> {
        let (cameras, lidar, truth_resolution_m) = match name {
            "paper" => (CameraRigConfig::paper(), LidarModel::paper(), 0.2),
            "cpu" => (CameraRigConfig::cpu(), LidarModel::cpu(), 0.4),
            other => return Err(SimError::UnknownPreset(other.to_string())),
        };
        let render = if name == "cpu" {
            // Far camera rays dominate the cost (they cross and generate many tiles); at 176 px
            // over 100° a pixel is 2 m wide at 200 m, and thicker haze hides the cut-off.
            RenderConfig {
                max_distance_m: 200.0,
                haze_distance_m: 120.0,
                ..RenderConfig::default()
            }
        } else {
            RenderConfig::default()
        };
        Ok(Self {
            preset: name.to_string(),
            overrides: Vec::new(),
            cameras,
            render,
            lidar,
            camera_rate_hz: 10.0,
            odometry_rate_hz: 50.0,
            truth_rate_hz: 1.0,
            truth_size_m: 100.0,
            truth_resolution_m,
            jpeg_quality: 85,
            vehicle: VehicleConfig::default(),
            odometry: OdometryNoise::default(),
            chunk_size: 4 * 1024 * 1024,
            follower_lag_s: 0.0,
        })
    }

    /// Keys accepted by [`Self::apply_override`].
    pub const OVERRIDE_KEYS: [&'static str; 17] = [
        "camera.width",
        "camera.height",
        "camera.hfov_deg",
        "camera.rate_hz",
        "camera.shadows",
        "camera.jpeg_quality",
        "camera.max_distance_m",
        "camera.shadow_distance_m",
        "lidar.azimuth_step_deg",
        "lidar.max_range_m",
        "lidar.range_noise_m",
        "odometry.rate_hz",
        "truth.rate_hz",
        "truth.resolution_m",
        "vehicle.max_speed",
        "vehicle.min_speed",
        "follower.lag_s",
    ];

    /// Applies one `key=value` override (see [`Self::OVERRIDE_KEYS`]).
    pub fn apply_override(&mut self, text: &str) -> Result<(), SimError> {
        let bad = |reason: String| SimError::BadOverride {
            text: text.to_string(),
            reason,
        };
        let (key, value) = text
            .split_once('=')
            .ok_or_else(|| bad("expected key=value, e.g. camera.width=320".into()))?;
        let (key, value) = (key.trim(), value.trim());
        let num = || -> Result<f64, SimError> {
            value
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v > 0.0)
                .ok_or_else(|| bad(format!("`{value}` is not a positive number")))
        };
        let int = |lo: u32, hi: u32| -> Result<u32, SimError> {
            value
                .parse::<u32>()
                .ok()
                .filter(|v| (lo..=hi).contains(v))
                .ok_or_else(|| bad(format!("`{value}` is not an integer in {lo}..={hi}")))
        };
        match key {
            "camera.width" => self.cameras.width = int(16, 4096)?,
            "camera.height" => self.cameras.height = int(16, 4096)?,
            "camera.hfov_deg" => {
                let v = num()?;
                if v >= 170.0 {
                    return Err(bad(
                        "a pinhole camera needs a field of view below 170°".into()
                    ));
                }
                self.cameras.hfov_deg = v;
            }
            "camera.rate_hz" => self.camera_rate_hz = num()?,
            "camera.shadows" => {
                self.render.shadows = match value {
                    "true" | "1" => true,
                    "false" | "0" => false,
                    _ => return Err(bad("expected true or false".into())),
                }
            }
            "camera.jpeg_quality" => self.jpeg_quality = int(1, 100)? as u8,
            "camera.max_distance_m" => self.render.max_distance_m = num()?,
            "camera.shadow_distance_m" => self.render.shadow_distance_m = num()?,
            "lidar.azimuth_step_deg" => self.lidar.azimuth_step_deg = num()?,
            "lidar.max_range_m" => self.lidar.max_range_m = num()?,
            "lidar.range_noise_m" => self.lidar.range_noise_m = num()?,
            "odometry.rate_hz" => self.odometry_rate_hz = num()?,
            "truth.rate_hz" => {
                self.truth_rate_hz = value
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite() && *v >= 0.0)
                    .ok_or_else(|| bad(format!("`{value}` is not a rate >= 0")))?
            }
            "truth.resolution_m" => self.truth_resolution_m = num()?,
            "vehicle.max_speed" => self.vehicle.max_speed = num()?,
            "vehicle.min_speed" => self.vehicle.min_speed = num()?,
            "follower.lag_s" => {
                self.follower_lag_s = value
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite() && *v >= 0.0)
                    .ok_or_else(|| bad(format!("`{value}` is not a lag in seconds >= 0")))?
            }
            _ => {
                return Err(bad(format!(
                    "unknown key `{key}`; known keys: {}",
                    Self::OVERRIDE_KEYS.join(", ")
                )));
            }
        }
        self.overrides.push(text.to_string());
        Ok(())
    }

    fn validate(&self) -> Result<(), SimError> {
        let invalid = |m: String| Err(SimError::InvalidConfig(m));
        if self.vehicle.min_speed > self.vehicle.max_speed {
            return invalid(format!(
                "vehicle.min_speed {} exceeds vehicle.max_speed {}",
                self.vehicle.min_speed, self.vehicle.max_speed
            ));
        }
        if self.odometry_rate_hz < self.camera_rate_hz {
            return invalid("odometry.rate_hz must be at least camera.rate_hz".into());
        }
        if self.truth_size_m / self.truth_resolution_m > 2000.0 {
            return invalid(format!(
                "a {} m truth map at {} m has more than 2000 cells per side",
                self.truth_size_m, self.truth_resolution_m
            ));
        }
        Ok(())
    }
}

/// One simulated drive to record.
#[derive(Debug, Clone, PartialEq)]
pub struct Drive {
    /// The world.
    pub world: WorldId,
    /// How the route runs.
    pub route: RouteKind,
    /// Length of the drive, seconds.
    pub duration_s: f64,
    /// Sensor and rate configuration.
    pub config: SimConfig,
}

/// What a finished recording holds.
#[derive(Debug, Clone)]
pub struct DriveSummary {
    /// The recording writer's summary.
    pub recording: RecordingSummary,
    /// Distance driven, metres.
    pub distance_m: f64,
    /// Camera frames (per camera).
    pub camera_frames: u64,
    /// LiDAR sweeps (per LiDAR).
    pub lidar_sweeps: u64,
}

enum Item {
    Message {
        topic: String,
        schema: String,
        log_time_ns: u64,
        data: Vec<u8>,
    },
    Metadata {
        name: String,
        entries: BTreeMap<String, String>,
    },
}

/// Runs the recording writer (and so zstd) on its own thread, so compression overlaps with
/// rendering the next frame; messages keep their order, so output stays byte-identical.
struct PipelinedWriter {
    tx: Option<SyncSender<Item>>,
    handle: Option<JoinHandle<(RecordingWriter, Result<(), RecordingError>)>>,
}

impl PipelinedWriter {
    fn new(mut writer: RecordingWriter) -> Self {
        // A few frames of backlog: enough to smooth chunk compression, bounded in memory.
        let (tx, rx) = sync_channel::<Item>(256);
        let handle = std::thread::spawn(move || {
            for item in rx {
                let result = match item {
                    Item::Message {
                        topic,
                        schema,
                        log_time_ns,
                        data,
                    } => writer.write_raw(&topic, &schema, log_time_ns, log_time_ns, &data),
                    Item::Metadata { name, entries } => writer.write_metadata(&name, &entries),
                };
                if let Err(e) = result {
                    // Dropping the receiver makes the producer's next send fail, stopping it.
                    return (writer, Err(e));
                }
            }
            (writer, Ok(()))
        });
        Self {
            tx: Some(tx),
            handle: Some(handle),
        }
    }

    fn send(&mut self, item: Item) -> Result<(), SimError> {
        let sent = self.tx.as_ref().is_some_and(|tx| tx.send(item).is_ok());
        if sent {
            Ok(())
        } else {
            // The writer thread stopped on an error; close() reports it.
            Err(SimError::WriterStopped)
        }
    }

    fn write<M: prost::Message + prost::Name>(
        &mut self,
        topic: &str,
        log_time_ns: u64,
        msg: &M,
    ) -> Result<(), SimError> {
        self.send(Item::Message {
            topic: topic.to_string(),
            schema: M::full_name(),
            log_time_ns,
            data: msg.encode_to_vec(),
        })
    }

    fn write_metadata(
        &mut self,
        name: &str,
        entries: &BTreeMap<String, String>,
    ) -> Result<(), SimError> {
        self.send(Item::Metadata {
            name: name.to_string(),
            entries: entries.clone(),
        })
    }

    /// Waits for every queued message to be written and hands the writer back with the first
    /// write error, if any.
    fn close(mut self) -> (RecordingWriter, Result<(), RecordingError>) {
        self.tx = None;
        match self.handle.take().map(JoinHandle::join) {
            Some(Ok(done)) => done,
            // The thread only runs RecordingWriter calls, which return errors instead of
            // panicking; a panic there is a bug to surface, not a condition to recover from.
            Some(Err(panic)) => std::panic::resume_unwind(panic),
            None => unreachable!("close() consumes the writer, so the thread is joined once"),
        }
    }
}

fn quat(iso: &Isometry3<f64>) -> Quaternion {
    let q = iso.rotation.into_inner();
    Quaternion {
        x: q.i,
        y: q.j,
        z: q.k,
        w: q.w,
    }
}

fn vec3(v: &nalgebra::Vector3<f64>) -> Vector3 {
    Vector3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn pose_msg(iso: &Isometry3<f64>) -> Pose {
    Pose {
        position: Some(vec3(&iso.translation.vector)),
        orientation: Some(quat(iso)),
    }
}

fn transform(stamp_ns: u64, parent: &str, child: &str, iso: &Isometry3<f64>) -> FrameTransform {
    FrameTransform {
        timestamp: Some(timestamp_from_nanos(stamp_ns)),
        parent_frame_id: parent.to_string(),
        child_frame_id: child.to_string(),
        translation: Some(vec3(&iso.translation.vector)),
        rotation: Some(quat(iso)),
    }
}

impl Drive {
    /// Plans the route and drives it (no sensors), returning the world and the trajectory.
    pub fn plan(&self) -> Result<(World, Trajectory), SimError> {
        if !(self.duration_s.is_finite()
            && self.duration_s > 0.0
            && self.duration_s <= 24.0 * 3600.0)
        {
            return Err(SimError::InvalidConfig(format!(
                "duration {} s: it must be positive and at most 24 h",
                self.duration_s
            )));
        }
        self.config.validate()?;
        let world = World::new(self.world);
        let length = self.config.vehicle.max_speed * self.duration_s + 50.0;
        let route = world.route(self.route, Point2::new(0.0, 0.0), 0.0, length)?;
        let ground = |x: f64, y: f64| world.true_ground_height(x, y);
        let noise = OdometryNoise {
            seed: self.world.seed ^ 0x0D0E_7000,
            ..self.config.odometry
        };
        let trajectory = {
            let mut sim = VehicleSim::new(self.config.vehicle, noise, &route, &ground)?;
            sim.run(self.duration_s, 0.01)
        };
        Ok((world, trajectory))
    }

    /// Simulates the drive and writes it to `out` (created under a temporary name and renamed
    /// when complete: on any error no file appears at `out`). `progress` is called with the
    /// simulated time after each camera frame.
    pub fn record(
        &self,
        out: &Path,
        mut progress: impl FnMut(f64),
    ) -> Result<DriveSummary, SimError> {
        let (world, trajectory) = self.plan()?;
        let options = WriterOptions {
            chunk_size: self.config.chunk_size,
            ..WriterOptions::default()
        };
        let mut pipe = PipelinedWriter::new(RecordingWriter::create(out, options)?);
        let outcome = self.write_all(&world, &trajectory, &mut pipe, &mut progress);
        let (writer, written) = pipe.close();
        // A write error is the root cause of a WriterStopped outcome, so it wins.
        let result = match (outcome, written) {
            (_, Err(e)) => Err(SimError::from(e)),
            (outcome, Ok(())) => outcome,
        };
        match result {
            Ok((camera_frames, lidar_sweeps)) => {
                let recording = writer.finish()?;
                Ok(DriveSummary {
                    recording,
                    distance_m: trajectory.samples().last().map_or(0.0, |s| s.distance),
                    camera_frames,
                    lidar_sweeps,
                })
            }
            Err(e) => {
                // The error that stopped the drive matters more than a failed cleanup.
                let _ = writer.abort();
                Err(e)
            }
        }
    }

    fn metadata(&self) -> BTreeMap<String, String> {
        let c = &self.config;
        [
            ("world", self.world.to_string()),
            ("ecoregion", self.world.ecoregion.name().to_string()),
            ("seed", self.world.seed.to_string()),
            ("preset", c.preset.clone()),
            ("overrides", c.overrides.join(" ")),
            ("route", format!("{:?}", self.route)),
            ("duration_s", self.duration_s.to_string()),
            ("simulator", format!("rr-sim {SIM_VERSION}")),
            ("camera_rate_hz", c.camera_rate_hz.to_string()),
            (
                "image_size",
                format!("{}x{}", c.cameras.width, c.cameras.height),
            ),
            (
                "lidar_azimuth_step_deg",
                c.lidar.azimuth_step_deg.to_string(),
            ),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    }

    fn write_all(
        &self,
        world: &World,
        trajectory: &Trajectory,
        writer: &mut PipelinedWriter,
        progress: &mut dyn FnMut(f64),
    ) -> Result<(u64, u64), SimError> {
        let c = &self.config;
        writer.write_metadata("rr-sim", &self.metadata())?;
        let rig = c.cameras.build();
        let render = RenderConfig {
            seed: self.world.seed ^ 0xCA3E_8A00,
            ..c.render
        };
        let mut renderer = CameraRenderer::new(rig, render);
        let lidars = LidarRig::with_model(c.lidar.clone(), self.world.seed ^ 0x11DA_8000);
        let ns = |t: f64| EPOCH_NS + (t * 1e9).round() as u64;

        for tf in renderer.rig.frame_transforms(EPOCH_NS) {
            writer.write("/tf_static", EPOCH_NS, &tf)?;
        }
        for tf in lidars.frame_transforms(EPOCH_NS) {
            writer.write("/tf_static", EPOCH_NS, &tf)?;
        }

        // One clock at the odometry rate; cameras, LiDAR sweeps and truth fire on the ticks
        // nearest their own rates, so messages come out in log-time order.
        let duration = trajectory.duration();
        let dt = 1.0 / c.odometry_rate_hz;
        // The epsilon keeps a duration that sums to 2.9999999 s from losing its last tick.
        let ticks = (duration / dt + 1e-6).floor() as u64;
        let camera_every = (c.odometry_rate_hz / c.camera_rate_hz).round().max(1.0) as u64;
        let lidar_period = c.lidar.period_s();
        let truth_every = if c.truth_rate_hz > 0.0 {
            Some((c.odometry_rate_hz / c.truth_rate_hz).round().max(1.0) as u64)
        } else {
            None
        };
        let pose_at = |t: f64| trajectory.truth_at(t);
        let follower_at = |t: f64| follower_pose(trajectory, c.follower_lag_s, t);
        let scene_at = |t: f64| scene_with_follower(world, trajectory, c.follower_lag_s, t);
        let (mut camera_frames, mut lidar_sweeps) = (0u64, 0u64);
        let mut next_sweep = 0.0f64;
        for k in 0..=ticks {
            let t = k as f64 * dt;
            let stamp = ns(t);
            let sample = trajectory.at(t);
            // The odometry frame's pose in the world: truth = odom_in_world ∘ odom.
            let odom_in_world = sample.truth * sample.odom.inverse();
            writer.write(
                "/tf",
                stamp,
                &transform(stamp, "odom", "base", &sample.odom),
            )?;
            writer.write(
                "/odom",
                stamp,
                &pb::Odometry {
                    timestamp: Some(timestamp_from_nanos(stamp)),
                    frame_id: "odom".into(),
                    child_frame_id: "base".into(),
                    pose: Some(pose_msg(&sample.odom)),
                    linear_velocity: Some(Vector3 {
                        x: sample.speed,
                        y: 0.0,
                        z: 0.0,
                    }),
                    angular_velocity: Some(Vector3 {
                        x: 0.0,
                        y: 0.0,
                        z: sample.yaw_rate,
                    }),
                    distance_travelled_m: sample.distance,
                    pose_covariance: Vec::new(),
                },
            )?;
            writer.write(
                "/truth/pose",
                stamp,
                &PoseInFrame {
                    timestamp: Some(timestamp_from_nanos(stamp)),
                    frame_id: "world".into(),
                    pose: Some(pose_msg(&sample.truth)),
                },
            )?;
            writer.write(
                "/truth/odom_in_world",
                stamp,
                &transform(stamp, "world", "odom", &odom_in_world),
            )?;
            if let Some(pose) = follower_at(t) {
                writer.write(
                    "/truth/follower_pose",
                    stamp,
                    &PoseInFrame {
                        timestamp: Some(timestamp_from_nanos(stamp)),
                        frame_id: "world".into(),
                        pose: Some(pose_msg(&pose)),
                    },
                )?;
            }

            let camera_due = k % camera_every == 0;
            // A sweep is written once it has finished turning, stamped with its start time.
            let mut sweeps = Vec::new();
            while next_sweep + lidar_period <= t + 1e-9 {
                sweeps.push(SweepTime {
                    start_s: next_sweep,
                    stamp_ns: ns(next_sweep),
                    index: lidar_sweeps,
                });
                lidar_sweeps += 1;
                next_sweep += lidar_period;
            }
            let truth_due = truth_every.filter(|every| k % every == 0);
            // The tick's camera frames, sweeps and truth map are independent of each other, so
            // they are made side by side (each is parallel inside, but each also has serial
            // steps and a tail that would leave a core idle); they are written in the order
            // they always were, so the recording is the same byte for byte.
            let (frames, (scans, truth)) = rayon::join(
                || -> Result<Vec<_>, SimError> {
                    if !camera_due {
                        return Ok(Vec::new());
                    }
                    let frames = renderer.render(&scene_at(t), &sample.truth, camera_frames, stamp);
                    frames
                        .par_iter()
                        .map(|frame| Ok((frame.to_jpeg(c.jpeg_quality)?, frame.labels_png()?)))
                        .collect()
                },
                || {
                    rayon::join(
                        || -> Vec<Vec<_>> {
                            sweeps
                                .iter()
                                .map(|sweep| {
                                    lidars
                                        .scan(&scene_at(sweep.start_s), &pose_at, *sweep)
                                        .par_iter()
                                        .map(|scan| (scan.lidar.clone(), scan.to_point_cloud()))
                                        .collect()
                                })
                                .collect()
                        },
                        || -> Result<Option<pb::MapSet>, SimError> {
                            let Some(every) = truth_due else {
                                return Ok(None);
                            };
                            let p = sample.truth.translation.vector;
                            let geometry = GridGeometry::square(
                                c.truth_size_m,
                                c.truth_resolution_m,
                                PlanarPose::new(p.x, p.y, p.z, 0.0),
                                MapFrame::YawFixed,
                            )
                            .map_err(WorldError::from)?;
                            let mut truth = world.truth_map(&geometry)?;
                            truth.set_timestamp_ns(stamp);
                            Ok(Some(truth.to_map_set(
                                "world",
                                "sim",
                                pb::map_source::Kind::SimTruth(pb::SimTruthSource {
                                    world: self.world.to_string(),
                                }),
                                k / every,
                                |_| LayerEncoding::Float32,
                            )))
                        },
                    )
                },
            );
            if camera_due {
                for (cam, (image, labels)) in renderer.rig.cameras.iter().zip(frames?) {
                    let base = format!("/camera/{}", cam.name);
                    writer.write(&format!("{base}/image"), stamp, &image)?;
                    writer.write(
                        &format!("{base}/calibration"),
                        stamp,
                        &cam.calibration(stamp),
                    )?;
                    writer.write(&format!("{base}/semantic"), stamp, &labels)?;
                }
                camera_frames += 1;
                progress(t);
            }
            for sweep in scans {
                for (lidar, cloud) in sweep {
                    writer.write(&format!("/lidar/{lidar}/points"), stamp, &cloud)?;
                }
            }
            if let Some(msg) = truth? {
                writer.write("/truth/map", stamp, &msg)?;
            }
        }
        Ok((camera_frames, lidar_sweeps))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gridmap::recording::RecordingReader;
    use sha2::{Digest, Sha256};

    fn short_drive(seed: u64) -> Drive {
        let mut config = SimConfig::preset("cpu").unwrap();
        for o in [
            "camera.width=64",
            "camera.height=48",
            "lidar.azimuth_step_deg=4",
        ] {
            config.apply_override(o).unwrap();
        }
        Drive {
            world: WorldId::new(crate::world::Ecoregion::OakSavanna, seed),
            route: RouteKind::Trail,
            duration_s: 1.0,
            config,
        }
    }

    fn message_hashes(path: &Path) -> Vec<(String, u64, [u8; 32])> {
        let reader = RecordingReader::open(path).unwrap();
        reader
            .messages()
            .map(|m| {
                let m = m.unwrap();
                (
                    m.topic.to_string(),
                    m.log_time_ns,
                    Sha256::digest(&m.data).into(),
                )
            })
            .collect()
    }

    #[test]
    fn same_arguments_give_identical_messages() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
        let drive = short_drive(3);
        let sa = drive.record(&a, |_| {}).unwrap();
        drive.record(&b, |_| {}).unwrap();
        let (ha, hb) = (message_hashes(&a), message_hashes(&b));
        assert_eq!(ha.len() as u64, sa.recording.message_count);
        assert_eq!(ha, hb);
        // 1 s at 10 Hz: frames at t = 0.0 .. 1.0, sweeps finished by 1.0 s.
        assert_eq!(sa.camera_frames, 11);
        assert_eq!(sa.lidar_sweeps, 10);
        let other = short_drive(4);
        let c = dir.path().join("c.mcap");
        other.record(&c, |_| {}).unwrap();
        assert_ne!(
            message_hashes(&c),
            ha,
            "another seed must give another drive"
        );
    }

    #[test]
    fn recording_has_every_topic_and_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("drive.mcap");
        short_drive(5).record(&path, |_| {}).unwrap();
        let reader = RecordingReader::open(&path).unwrap();
        let counts = reader.info().topic_counts();
        for cam in crate::camera::CAMERA_NAMES {
            assert_eq!(counts[&format!("/camera/{cam}/image")], 11);
            assert_eq!(counts[&format!("/camera/{cam}/semantic")], 11);
        }
        for lidar in crate::lidar::LIDAR_NAMES {
            assert_eq!(counts[&format!("/lidar/{lidar}/points")], 10);
        }
        assert_eq!(counts["/odom"], 51);
        // Truth at 1 Hz over t = 0 ..= 1 s.
        assert_eq!(counts["/truth/map"], 2);
        // Each truth map carries the stamp it is logged at.
        for m in reader.read(&gridmap::recording::ReadFilter::new().topic("/truth/map")) {
            let m = m.unwrap();
            let msg: pb::MapSet = m.decode().unwrap();
            let stamp = msg
                .timestamp
                .as_ref()
                .and_then(rr_proto::timestamp_to_nanos);
            assert_eq!(stamp, Some(m.log_time_ns));
        }
        assert_eq!(counts["/tf_static"], 7);
        let meta = &reader.info().metadata[0];
        assert_eq!(meta.name, "rr-sim");
        assert_eq!(meta.entries["world"], "oak-savanna:5");
        assert_eq!(meta.entries["preset"], "cpu");
        assert!(meta.entries["overrides"].contains("camera.width=64"));
    }

    #[test]
    fn a_following_vehicle_shows_up_in_the_rear_camera() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("follow.mcap");
        let mut drive = short_drive(6);
        drive.duration_s = 3.0;
        drive.config.apply_override("follower.lag_s=1.5").unwrap();
        drive
            .config
            .apply_override("lidar.azimuth_step_deg=1")
            .unwrap();
        drive.record(&path, |_| {}).unwrap();
        let reader = RecordingReader::open(&path).unwrap();
        // Follower poses only once it has joined (t >= 1.5 s): 76 of 151 odometry ticks.
        assert_eq!(reader.info().topic_counts()["/truth/follower_pose"], 76);
        // The rear camera sees it: Vehicle labels in the last rear semantic image.
        let last_rear = reader
            .read(&gridmap::recording::ReadFilter::new().topic("/camera/camera_rear/semantic"))
            .last()
            .unwrap()
            .unwrap()
            .decode::<rr_proto::foxglove::CompressedImage>()
            .unwrap();
        let decoder = png::Decoder::new(std::io::Cursor::new(last_rear.data));
        let mut png_reader = decoder.read_info().unwrap();
        let mut buf = vec![0; png_reader.output_buffer_size().unwrap()];
        png_reader.next_frame(&mut buf).unwrap();
        let vehicle_px = buf
            .iter()
            .filter(|&&l| l == SemanticClass::Vehicle as u8)
            .count();
        assert!(
            vehicle_px > 20,
            "only {vehicle_px} vehicle pixels in the rear view"
        );
        // Without the follower, none.
        let plain = dir.path().join("plain.mcap");
        let mut alone = short_drive(6);
        alone.duration_s = 3.0;
        alone.record(&plain, |_| {}).unwrap();
        let reader = RecordingReader::open(&plain).unwrap();
        assert!(
            !reader
                .info()
                .topic_counts()
                .contains_key("/truth/follower_pose")
        );
    }

    #[test]
    fn bad_input_is_a_clear_error_and_leaves_no_file() {
        assert!(matches!(
            SimConfig::preset("gpu"),
            Err(SimError::UnknownPreset(_))
        ));
        let mut c = SimConfig::preset("cpu").unwrap();
        for bad in [
            "camera.width",
            "camera.width=-3",
            "nope=1",
            "camera.shadows=maybe",
        ] {
            let err = c.apply_override(bad).unwrap_err().to_string();
            assert!(err.contains(bad.split('=').next().unwrap()), "{err}");
        }
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("neg.mcap");
        let mut drive = short_drive(1);
        drive.duration_s = -5.0;
        assert!(
            drive
                .record(&out, |_| {})
                .unwrap_err()
                .to_string()
                .contains("duration")
        );
        assert!(!out.exists());
        let unwritable = dir.path().join("no/such/dir/x.mcap");
        drive.duration_s = 1.0;
        assert!(drive.record(&unwritable, |_| {}).is_err());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
