//! Velodyne VLP-32C LiDARs: the published beam table, rotation and firing timing, range noise,
//! intensity, dropouts, motion distortion, airborne dust and returns from the vehicle's own body,
//! and the Foxglove `PointCloud` encoding.
//!
//! Frames: LiDAR frame x forward, y left, z up (Velodyne convention). The head spins clockwise
//! seen from above (heading decreases with time) and a sweep starts facing backwards (heading
//! π), so the cut between sweeps lies behind the sensor. Every firing uses the vehicle pose at
//! its own time and reports the point in the sensor frame of that instant, as the real sensor
//! does, so a moving vehicle gives a motion-distorted sweep that X-Racer has to compensate.
//!
//! Ring numbers follow the ROS Velodyne driver: ring 0 is the lowest beam.

use std::sync::{Arc, Mutex, PoisonError};

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use rr_proto::foxglove;
use rr_proto::foxglove::packed_element_field::NumericType;

use crate::camera::noise::{Stream, name_id};
use crate::camera::{BASE_FRAME_ID, to_foxglove_transform};
use crate::scene::{Ray, Scene, SemanticClass};

/// VLP-32C elevation angles by laser id (firing order), degrees, from the sensor's published
/// beam table: non-uniform, dense around the horizon, from −25° to +15°.
pub const VLP32C_ELEVATION_DEG: [f64; 32] = [
    -25.0, -1.0, -1.667, -15.639, -11.31, 0.0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148,
    -5.333, 1.333, 0.667, -4.0, -4.667, 1.667, 1.0, -3.667, -3.333, 3.333, 2.333, -2.667, -3.0,
    7.0, 4.667, -2.333, -2.0, 15.0, 10.333, -1.333,
];

/// VLP-32C azimuth offsets by laser id, degrees (the lasers sit on four columns of the head).
pub const VLP32C_AZIMUTH_OFFSET_DEG: [f64; 32] = [
    1.4, -4.2, 1.4, -1.4, 1.4, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4, -1.4, 4.2, -1.4, 4.2, -1.4, 1.4,
    -4.2, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4, 1.4, -1.4, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4,
];

/// Time between two laser pairs of one VLP-32C firing sequence, seconds (lasers fire in pairs).
pub const VLP32C_PAIR_INTERVAL_S: f64 = 2.304e-6;

/// Frame ids of the three LiDARs, in rig order.
pub const LIDAR_NAMES: [&str; 3] = ["lidar_front", "lidar_left", "lidar_right"];

/// Byte layout of one encoded point: x, y, z, intensity (f32), ring (u16, 2 pad bytes), time (f32).
pub const POINT_STRIDE: u32 = 24;

// Purposes of the per-point random draws.
const P_RANGE: u64 = 0x61;
const P_DROP: u64 = 0x62;
const P_DUST: u64 = 0x63;
const P_DUST_AT: u64 = 0x64;
const P_INTENSITY: u64 = 0x65;

/// Errors of point-cloud decoding.
#[derive(Debug, thiserror::Error)]
pub enum LidarError {
    /// A required field is not in the message.
    #[error("point cloud has no field `{0}`")]
    MissingField(String),
    /// A field has another numeric type than expected.
    #[error("point cloud field `{field}` has numeric type {found}, expected {expected:?}")]
    WrongType {
        /// Field name.
        field: String,
        /// The type value in the message.
        found: i32,
        /// The type this reader needs.
        expected: NumericType,
    },
    /// A field does not fit inside one point.
    #[error("point cloud field `{field}` at offset {offset} overruns the point stride {stride}")]
    FieldOutside {
        /// Field name.
        field: String,
        /// Its byte offset.
        offset: u32,
        /// The point stride.
        stride: u32,
    },
    /// The data is not a whole number of points.
    #[error("point cloud data of {len} bytes is not a multiple of the point stride {stride}")]
    BadLength {
        /// Data length, bytes.
        len: usize,
        /// The point stride.
        stride: u32,
    },
}

/// Sensor model of one spinning LiDAR.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarModel {
    /// Elevation of each laser, degrees, in firing order.
    pub elevation_deg: Vec<f64>,
    /// Azimuth offset of each laser, degrees (same order).
    pub azimuth_offset_deg: Vec<f64>,
    /// Head rotation rate, Hz (one sweep per turn).
    pub rotation_hz: f64,
    /// Azimuth step between firings, degrees.
    pub azimuth_step_deg: f64,
    /// Returns nearer than this are discarded, metres.
    pub min_range_m: f64,
    /// Largest range, metres.
    pub max_range_m: f64,
    /// Standard deviation of the range noise, metres.
    pub range_noise_m: f64,
    /// Probability that any return is lost.
    pub dropout_probability: f64,
    /// Extra loss probability at maximum range (grows with the square of range), modelling weak
    /// far returns.
    pub far_dropout_probability: f64,
    /// Range over which intensity falls by a factor e, metres.
    pub intensity_falloff_m: f64,
}

impl LidarModel {
    /// A VLP-32C at 10 Hz with the given azimuth step.
    pub fn vlp32c(azimuth_step_deg: f64) -> Self {
        Self {
            elevation_deg: VLP32C_ELEVATION_DEG.to_vec(),
            azimuth_offset_deg: VLP32C_AZIMUTH_OFFSET_DEG.to_vec(),
            rotation_hz: 10.0,
            azimuth_step_deg,
            min_range_m: 0.4,
            max_range_m: 200.0,
            range_noise_m: 0.03,
            dropout_probability: 0.005,
            far_dropout_probability: 0.2,
            intensity_falloff_m: 200.0,
        }
    }

    /// The real sensor's 0.2° at 10 Hz (1800 firings per sweep).
    pub fn paper() -> Self {
        Self::vlp32c(0.2)
    }

    /// 0.8° steps (450 firings per sweep) for CPU-only runs: LiDAR rays are the simulator's
    /// largest single cost, and at 0.8° the returns are still 0.2 m apart at 15 m, half the cpu
    /// map's 0.4 m cell.
    pub fn cpu() -> Self {
        Self::vlp32c(0.8)
    }

    /// Firings per sweep.
    pub fn columns(&self) -> usize {
        (360.0 / self.azimuth_step_deg.max(1e-3)).round().max(1.0) as usize
    }

    /// Sweep duration, seconds.
    pub fn period_s(&self) -> f64 {
        1.0 / self.rotation_hz.max(1e-6)
    }

    /// Ring number of each laser: its rank by elevation, 0 = lowest.
    pub fn rings(&self) -> Vec<u16> {
        let mut order: Vec<usize> = (0..self.elevation_deg.len()).collect();
        order.sort_by(|&a, &b| self.elevation_deg[a].total_cmp(&self.elevation_deg[b]));
        let mut rings = vec![0u16; order.len()];
        for (rank, &laser) in order.iter().enumerate() {
            rings[laser] = rank as u16;
        }
        rings
    }
}

/// An axis-aligned box in the base frame, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyBox {
    /// Lower corner.
    pub min: Point3<f64>,
    /// Upper corner.
    pub max: Point3<f64>,
}

impl BodyBox {
    /// A box from its corners, in any order.
    pub fn new(a: Point3<f64>, b: Point3<f64>) -> Self {
        Self {
            min: a.inf(&b),
            max: a.sup(&b),
        }
    }

    /// Whether `p` lies inside the box grown by `margin`.
    pub fn contains(&self, p: &Point3<f64>, margin: f64) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] - margin && p[i] <= self.max[i] + margin)
    }

    /// Entry and exit parameters of a ray (origin `o`, direction `d`) through the box, with the
    /// axis of the entry face; `None` when it misses or lies behind.
    fn slab(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<(f64, f64, usize)> {
        let (mut t0, mut t1, mut axis) = (f64::NEG_INFINITY, f64::INFINITY, 0);
        for i in 0..3 {
            if d[i].abs() < 1e-15 {
                if o[i] < self.min[i] || o[i] > self.max[i] {
                    return None;
                }
                continue;
            }
            let (a, b) = ((self.min[i] - o[i]) / d[i], (self.max[i] - o[i]) / d[i]);
            let (near, far) = if a < b { (a, b) } else { (b, a) };
            if near > t0 {
                t0 = near;
                axis = i;
            }
            t1 = t1.min(far);
        }
        (t1 >= t0.max(0.0)).then_some((t0, t1, axis))
    }
}

/// The ego vehicle's body as boxes the beams can hit (chassis, roll cage, roof).
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleBody {
    /// Boxes in the base frame.
    pub boxes: Vec<BodyBox>,
    /// LiDAR reflectivity of the body.
    pub reflectivity: f32,
}

impl VehicleBody {
    /// No body: beams never hit the vehicle.
    pub fn none() -> Self {
        Self {
            boxes: Vec::new(),
            reflectivity: 0.5,
        }
    }

    /// A Polaris RZR-like side-by-side: 3 m x 1.6 m chassis, four cage pillars and a roof at
    /// about 1.95 m.
    pub fn rzr() -> Self {
        let p = Point3::new;
        let mut boxes = vec![
            BodyBox::new(p(-1.5, -0.8, 0.3), p(1.5, 0.8, 1.1)),
            BodyBox::new(p(-1.15, -0.78, 1.88), p(0.95, 0.78, 1.95)),
        ];
        for x in [-1.1, 0.9] {
            for y in [-0.72, 0.72] {
                boxes.push(BodyBox::new(
                    p(x - 0.03, y - 0.03, 1.1),
                    p(x + 0.03, y + 0.03, 1.88),
                ));
            }
        }
        Self {
            boxes,
            reflectivity: 0.5,
        }
    }

    /// The smallest box holding the whole body (a starting point for a body mask).
    pub fn bounding_box(&self) -> Option<BodyBox> {
        let first = self.boxes.first()?;
        Some(self.boxes.iter().fold(*first, |acc, b| BodyBox {
            min: acc.min.inf(&b.min),
            max: acc.max.sup(&b.max),
        }))
    }

    /// Whether a base-frame point lies on or within `margin` of the body.
    pub fn contains(&self, p: &Point3<f64>, margin: f64) -> bool {
        self.boxes.iter().any(|b| b.contains(p, margin))
    }

    /// Nearest hit of a base-frame ray: distance and unit normal of the entry face.
    fn hit(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<(f64, Vector3<f64>)> {
        let mut best: Option<(f64, Vector3<f64>)> = None;
        for b in &self.boxes {
            if let Some((t0, _, axis)) = b.slab(o, d)
                && t0 > 1e-6
                && best.is_none_or(|(t, _)| t0 < t)
            {
                let mut n = Vector3::zeros();
                n[axis] = -d[axis].signum();
                best = Some((t0, n));
            }
        }
        best
    }
}

/// Airborne dust kicked up by the wheels, densest behind a fast vehicle. Dust regions move with
/// the vehicle (boxes in the base frame); a beam crossing optical depth τ of dust returns from
/// the dust with probability 1 − exp(−τ), at low intensity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DustConfig {
    /// Extinction per metre around the wheels at full speed, 1/m.
    pub wheel_density_per_m: f64,
    /// Extinction per metre in the trail behind the vehicle at full speed, 1/m.
    pub trail_density_per_m: f64,
    /// Speed below which there is no dust, m/s.
    pub onset_speed_mps: f64,
    /// Speed at which the dust reaches full density and trail length, m/s.
    pub full_speed_mps: f64,
    /// Length of the dust trail at full speed, metres.
    pub trail_length_m: f64,
    /// Reflectivity of dust (intensity is at most 255 x this).
    pub reflectivity: f32,
}

impl Default for DustConfig {
    fn default() -> Self {
        Self {
            wheel_density_per_m: 0.06,
            trail_density_per_m: 0.04,
            onset_speed_mps: 3.0,
            full_speed_mps: 15.0,
            trail_length_m: 15.0,
            reflectivity: 0.03,
        }
    }
}

impl DustConfig {
    /// No dust at all.
    pub fn none() -> Self {
        Self {
            wheel_density_per_m: 0.0,
            trail_density_per_m: 0.0,
            ..Self::default()
        }
    }

    /// Dust boxes (base frame) with their extinction for a vehicle moving at `velocity` (base
    /// frame); the trail lies opposite the direction of travel.
    fn regions(&self, velocity: &Vector3<f64>) -> Vec<(BodyBox, f64)> {
        let speed = velocity.xy().norm();
        let span = (self.full_speed_mps - self.onset_speed_mps).max(1e-6);
        let s = ((speed - self.onset_speed_mps) / span).clamp(0.0, 1.0);
        if s <= 0.0 {
            return Vec::new();
        }
        let p = Point3::new;
        let mut out = Vec::new();
        if self.wheel_density_per_m > 0.0 {
            out.push((
                BodyBox::new(p(-1.8, -1.2, 0.0), p(1.8, 1.2, 0.8)),
                self.wheel_density_per_m * s,
            ));
        }
        if self.trail_density_per_m > 0.0 {
            let len = self.trail_length_m * s;
            let sign = if velocity.x >= 0.0 { 1.0 } else { -1.0 };
            out.push((
                BodyBox::new(p(-sign * 1.6, -1.6, 0.0), p(-sign * (1.6 + len), 1.6, 2.5)),
                self.trail_density_per_m * s,
            ));
        }
        out
    }
}

/// One LiDAR: frame id, sensor model and pose in the base frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Lidar {
    /// Frame id, e.g. `lidar_front`.
    pub name: String,
    /// Sensor model.
    pub model: LidarModel,
    /// Pose of the LiDAR frame in the base frame (maps LiDAR-frame points to base).
    pub extrinsics: Isometry3<f64>,
}

/// One return, in the LiDAR frame of its firing instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LidarPoint {
    /// Position, LiDAR frame, metres.
    pub position: [f32; 3],
    /// Intensity, 0–255 like the sensor's calibrated reflectivity byte.
    pub intensity: f32,
    /// Ring (0 = lowest beam).
    pub ring: u16,
    /// Seconds since the sweep start.
    pub time: f32,
    /// Measured range, metres.
    pub range: f32,
    /// What produced the return (truth for evaluating filters): the surface class,
    /// [`SemanticClass::Vehicle`] for the ego body, [`SemanticClass::Dust`] for dust.
    pub class: SemanticClass,
}

/// One sweep of one LiDAR.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarScan {
    /// LiDAR frame id.
    pub lidar: String,
    /// Sweep start, nanoseconds since the Unix epoch.
    pub stamp_ns: u64,
    /// Sweep counter that keyed the random draws.
    pub sweep_index: u64,
    /// Returns in firing order (non-decreasing time).
    pub points: Vec<LidarPoint>,
}

/// A decoded point of a Foxglove point cloud in this crate's layout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecodedPoint {
    /// Position, metres.
    pub position: [f32; 3],
    /// Intensity.
    pub intensity: f32,
    /// Ring.
    pub ring: u16,
    /// Seconds since the sweep start.
    pub time: f32,
}

/// When a sweep happens: its start on the caller's clock, its epoch stamp and its counter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepTime {
    /// Sweep start, seconds, on the clock of the vehicle pose function.
    pub start_s: f64,
    /// Sweep start, nanoseconds since the Unix epoch (the message stamp).
    pub stamp_ns: u64,
    /// Sweep counter (keys the random draws).
    pub index: u64,
}

/// What the beams can meet besides the world: the ego body and dust, plus the noise seed.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanEnvironment {
    /// The ego vehicle's body.
    pub body: VehicleBody,
    /// Airborne dust.
    pub dust: DustConfig,
    /// Seed of every random draw.
    pub seed: u64,
}

impl Default for ScanEnvironment {
    fn default() -> Self {
        Self {
            body: VehicleBody::rzr(),
            dust: DustConfig::default(),
            seed: 0,
        }
    }
}

fn field(name: &str, offset: u32, t: NumericType) -> foxglove::PackedElementField {
    foxglove::PackedElementField {
        name: name.to_owned(),
        offset,
        r#type: t as i32,
    }
}

impl LidarScan {
    /// The sweep as a Foxglove `PointCloud` in the LiDAR frame (fields x, y, z, intensity as
    /// FLOAT32, ring UINT16, time FLOAT32 seconds since the sweep start; stride 24).
    pub fn to_point_cloud(&self) -> foxglove::PointCloud {
        let mut data = Vec::with_capacity(self.points.len() * POINT_STRIDE as usize);
        for p in &self.points {
            for v in p.position {
                data.extend_from_slice(&v.to_le_bytes());
            }
            data.extend_from_slice(&p.intensity.to_le_bytes());
            data.extend_from_slice(&p.ring.to_le_bytes());
            data.extend_from_slice(&[0, 0]);
            data.extend_from_slice(&p.time.to_le_bytes());
        }
        foxglove::PointCloud {
            timestamp: Some(rr_proto::timestamp_from_nanos(self.stamp_ns)),
            frame_id: self.lidar.clone(),
            pose: Some(foxglove::Pose {
                position: Some(foxglove::Vector3 {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                }),
                orientation: Some(foxglove::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                }),
            }),
            point_stride: POINT_STRIDE,
            fields: vec![
                field("x", 0, NumericType::Float32),
                field("y", 4, NumericType::Float32),
                field("z", 8, NumericType::Float32),
                field("intensity", 12, NumericType::Float32),
                field("ring", 16, NumericType::Uint16),
                field("time", 20, NumericType::Float32),
            ],
            data,
        }
    }
}

/// Decodes x, y, z, intensity, ring and time of a point cloud by field name and offset (any
/// stride and field order; other fields are ignored).
pub fn decode_point_cloud(cloud: &foxglove::PointCloud) -> Result<Vec<DecodedPoint>, LidarError> {
    let stride = cloud.point_stride;
    let find = |name: &str, t: NumericType| -> Result<usize, LidarError> {
        let f = cloud
            .fields
            .iter()
            .find(|f| f.name == name)
            .ok_or_else(|| LidarError::MissingField(name.to_owned()))?;
        if f.r#type != t as i32 {
            return Err(LidarError::WrongType {
                field: name.to_owned(),
                found: f.r#type,
                expected: t,
            });
        }
        let size = if t == NumericType::Uint16 { 2 } else { 4 };
        if u64::from(f.offset) + size > u64::from(stride) {
            return Err(LidarError::FieldOutside {
                field: name.to_owned(),
                offset: f.offset,
                stride,
            });
        }
        Ok(f.offset as usize)
    };
    let offsets = [
        find("x", NumericType::Float32)?,
        find("y", NumericType::Float32)?,
        find("z", NumericType::Float32)?,
        find("intensity", NumericType::Float32)?,
        find("time", NumericType::Float32)?,
    ];
    let ring = find("ring", NumericType::Uint16)?;
    if stride == 0 || cloud.data.len() % stride as usize != 0 {
        return Err(LidarError::BadLength {
            len: cloud.data.len(),
            stride,
        });
    }
    let f32_at = |p: &[u8], o: usize| f32::from_le_bytes([p[o], p[o + 1], p[o + 2], p[o + 3]]);
    Ok(cloud
        .data
        .chunks_exact(stride as usize)
        .map(|p| DecodedPoint {
            position: [
                f32_at(p, offsets[0]),
                f32_at(p, offsets[1]),
                f32_at(p, offsets[2]),
            ],
            intensity: f32_at(p, offsets[3]),
            ring: u16::from_le_bytes([p[ring], p[ring + 1]]),
            time: f32_at(p, offsets[4]),
        })
        .collect())
}

/// The crossed dust segments (start, end, extinction) along a base-frame ray up to `t_end`, in
/// region order.
fn dust_segments<'a>(
    regions: &'a [(BodyBox, f64)],
    o: &'a Point3<f64>,
    d: &'a Vector3<f64>,
    t_end: f64,
) -> impl Iterator<Item = (f64, f64, f64)> + 'a {
    regions.iter().filter_map(move |(b, density)| {
        let (t0, t1, _) = b.slab(o, d)?;
        let (a, e) = (t0.max(0.0), t1.min(t_end));
        (e > a).then_some((a, e, *density))
    })
}

/// Optical depth of dust along a base-frame ray up to `t_end` (no allocation: every beam asks,
/// few get a dust return and walk the segments again).
fn dust_along(regions: &[(BodyBox, f64)], o: &Point3<f64>, d: &Vector3<f64>, t_end: f64) -> f64 {
    let mut total = 0.0;
    for (a, e, density) in dust_segments(regions, o, d, t_end) {
        total += density * (e - a);
    }
    total
}

/// Per-beam constants of one LiDAR, the same every sweep: LiDAR-frame direction, time since
/// the sweep start, base-frame direction and the hit on the ego body (fixed in the base frame,
/// so the same every sweep too), indexed `column * lasers + laser`.
struct BeamTable {
    d_lidar: Vec<Vector3<f64>>,
    t: Vec<f64>,
    d_base: Vec<Vector3<f64>>,
    body_hit: Vec<Option<(f64, Vector3<f64>)>>,
}

/// Beam tables of recently scanned LiDARs, keyed by model, mounting and body: recomputing the
/// four trigonometric calls and the rotation per beam every sweep cost about a tenth of a
/// sweep, and the body's six slab tests per beam a few per cent more.
type BeamCache = Vec<(LidarModel, Isometry3<f64>, VehicleBody, Arc<BeamTable>)>;

/// Process-wide [`BeamCache`]; a handful of entries (one rig has three LiDARs).
static BEAM_TABLES: Mutex<BeamCache> = Mutex::new(Vec::new());

/// Most entries of [`BEAM_TABLES`].
const BEAM_CACHE_ENTRIES: usize = 8;

impl Lidar {
    /// A LiDAR at `position` (base frame), level, with its x axis at heading `yaw_deg`.
    pub fn mounted(name: &str, model: LidarModel, position: Vector3<f64>, yaw_deg: f64) -> Self {
        Self {
            name: name.to_owned(),
            model,
            extrinsics: Isometry3::from_parts(
                Translation3::from(position),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians()),
            ),
        }
    }

    /// The static transform `base` → this LiDAR.
    pub fn frame_transform(&self, stamp_ns: u64) -> foxglove::FrameTransform {
        to_foxglove_transform(BASE_FRAME_ID, &self.name, &self.extrinsics, stamp_ns)
    }

    /// Unit beam direction (LiDAR frame) and time since the sweep start of laser `laser` in
    /// firing `column`.
    pub fn beam(&self, column: usize, laser: usize) -> (Vector3<f64>, f64) {
        let m = &self.model;
        let column_dt = m.period_s() / m.columns() as f64;
        let t = column as f64 * column_dt + (laser / 2) as f64 * VLP32C_PAIR_INTERVAL_S;
        let omega = std::f64::consts::TAU * m.rotation_hz;
        let offset = m.azimuth_offset_deg.get(laser).copied().unwrap_or(0.0);
        let yaw = std::f64::consts::PI - omega * t - offset.to_radians();
        let el = m.elevation_deg[laser].to_radians();
        (
            Vector3::new(el.cos() * yaw.cos(), el.cos() * yaw.sin(), el.sin()),
            t,
        )
    }

    /// The beam table of this LiDAR with `body`, from the cache or computed with
    /// [`Self::beam`].
    fn beam_table(&self, body: &VehicleBody) -> Arc<BeamTable> {
        let hit = |cache: &BeamCache| {
            cache
                .iter()
                .find(|(m, e, b, _)| *m == self.model && *e == self.extrinsics && b == body)
                .map(|(_, _, _, t)| t.clone())
        };
        if let Some(t) = hit(&BEAM_TABLES.lock().unwrap_or_else(PoisonError::into_inner)) {
            return t;
        }
        let (columns, lasers) = (self.model.columns(), self.model.elevation_deg.len());
        let mut table = BeamTable {
            d_lidar: Vec::with_capacity(columns * lasers),
            t: Vec::with_capacity(columns * lasers),
            d_base: Vec::with_capacity(columns * lasers),
            body_hit: Vec::with_capacity(columns * lasers),
        };
        let sensor_origin = Point3::from(self.extrinsics.translation.vector);
        for c in 0..columns {
            for laser in 0..lasers {
                let (d, t) = self.beam(c, laser);
                let d_base = self.extrinsics.rotation * d;
                table.d_lidar.push(d);
                table.t.push(t);
                table.d_base.push(d_base);
                table.body_hit.push(body.hit(&sensor_origin, &d_base));
            }
        }
        let table = Arc::new(table);
        let mut cache = BEAM_TABLES.lock().unwrap_or_else(PoisonError::into_inner);
        if cache.len() >= BEAM_CACHE_ENTRIES {
            cache.remove(0);
        }
        cache.push((
            self.model.clone(),
            self.extrinsics,
            body.clone(),
            table.clone(),
        ));
        table
    }

    /// Scans one sweep. `vehicle_pose_at(t)` gives the base pose in the world at time `t`
    /// (seconds, the caller's clock); it is called once per firing (all lasers of a firing share
    /// the pose: they fire within 37 µs) plus twice for the speed that drives the dust. Firings
    /// are cast in parallel; every random draw is keyed by (seed, LiDAR, sweep, point), so the
    /// output does not depend on the thread count.
    pub fn scan<S: Scene + ?Sized>(
        &self,
        scene: &S,
        vehicle_pose_at: &dyn Fn(f64) -> Isometry3<f64>,
        time: SweepTime,
        env: &ScanEnvironment,
    ) -> LidarScan {
        let m = &self.model;
        let columns = m.columns();
        let lasers = m.elevation_deg.len();
        let column_dt = m.period_s() / columns as f64;
        let poses: Vec<Isometry3<f64>> = (0..columns)
            .map(|c| vehicle_pose_at(time.start_s + c as f64 * column_dt))
            .collect();
        let mid = time.start_s + 0.5 * m.period_s();
        let (before, after) = (vehicle_pose_at(mid - 0.01), vehicle_pose_at(mid + 0.01));
        let world_velocity = (after.translation.vector - before.translation.vector) / 0.02;
        let velocity = vehicle_pose_at(mid).rotation.inverse() * world_velocity;
        let dust = env.dust.regions(&velocity);
        let rings = m.rings();
        let stream = Stream::new(env.seed, name_id(&self.name), time.index);
        let sensor_origin = Point3::from(self.extrinsics.translation.vector);
        let origins: Vec<Point3<f64>> = poses.iter().map(|pose| pose * sensor_origin).collect();
        let beams = self.beam_table(&env.body);

        let fire = |c: usize, laser: usize| -> Option<LidarPoint> {
            let k = c * lasers + laser;
            let index = k as u64;
            let (d_lidar, t, d_base) = (beams.d_lidar[k], beams.t[k], beams.d_base[k]);
            let pose = &poses[c];
            let ray = Ray {
                origin: origins[c],
                dir: nalgebra::Unit::new_unchecked(pose.rotation * d_base),
            };
            let mut hit: Option<(f64, f64, f32, SemanticClass)> =
                scene.cast(&ray, 1e-4, m.max_range_m).map(|h| {
                    let cos = h.normal.dot(&ray.dir).abs();
                    (h.t, cos, h.material.reflectivity, h.material.class)
                });
            if let Some((tb, n)) = beams.body_hit[k]
                && tb <= m.max_range_m
                && hit.is_none_or(|h| tb < h.0)
            {
                hit = Some((
                    tb,
                    n.dot(&d_base).abs(),
                    env.body.reflectivity,
                    SemanticClass::Vehicle,
                ));
            }
            let t_end = hit.map_or(m.max_range_m, |h| h.0);
            let tau = dust_along(&dust, &sensor_origin, &d_base, t_end);
            let mut intensity;
            if tau > 0.0 && stream.uniform(index, P_DUST) < 1.0 - (-tau).exp() {
                // Where along the dust the return comes from: inverse of the crossed depth.
                let mut left = stream.uniform(index, P_DUST_AT) * tau;
                let mut at = t_end;
                for (a, e, density) in dust_segments(&dust, &sensor_origin, &d_base, t_end) {
                    let depth = density * (e - a);
                    if left <= depth {
                        at = a + left / density;
                        break;
                    }
                    left -= depth;
                }
                intensity = 255.0
                    * env.dust.reflectivity
                    * (0.3 + 0.7 * stream.uniform(index, P_INTENSITY) as f32);
                hit = Some((at, 1.0, env.dust.reflectivity, SemanticClass::Dust));
            } else {
                intensity = 0.0;
            }
            let (t_true, cos, reflectivity, class) = hit?;
            let range = t_true + m.range_noise_m * stream.normal(index, P_RANGE);
            if range < m.min_range_m || range > m.max_range_m {
                return None;
            }
            let far = (range / m.max_range_m).powi(2);
            let p_drop = m.dropout_probability + m.far_dropout_probability * far;
            if stream.uniform(index, P_DROP) < p_drop {
                return None;
            }
            if class != SemanticClass::Dust {
                // Surfaces are not ideal Lambertian: grazing hits keep a third of the signal.
                let angular = 0.35 + 0.65 * cos as f32;
                let falloff = (-range / m.intensity_falloff_m.max(1e-3)).exp() as f32;
                let jitter = 1.0 + 0.05 * stream.normal(index, P_INTENSITY) as f32;
                intensity = 255.0 * reflectivity * angular * falloff * jitter;
            }
            let p = d_lidar * range;
            Some(LidarPoint {
                position: [p.x as f32, p.y as f32, p.z as f32],
                intensity: intensity.clamp(0.0, 255.0),
                ring: rings[laser],
                time: t as f32,
                range: range as f32,
                class,
            })
        };

        let per_column: Vec<Vec<LidarPoint>> = (0..columns)
            .into_par_iter()
            .map(|c| (0..lasers).filter_map(|l| fire(c, l)).collect())
            .collect();
        LidarScan {
            lidar: self.name.clone(),
            stamp_ns: time.stamp_ns,
            sweep_index: time.index,
            points: per_column.concat(),
        }
    }
}

/// The vehicle's LiDARs and what else their beams meet.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarRig {
    /// LiDARs in rig order.
    pub lidars: Vec<Lidar>,
    /// Body, dust and seed.
    pub env: ScanEnvironment,
}

impl LidarRig {
    /// Three LiDARs of `model` on posts 25 cm above the roof: one at the front edge, two at the
    /// rear corners. Each spins 360°; the roof shadows part of each one's view and the other two
    /// see into that shadow, so together they cover all around the vehicle.
    pub fn with_model(model: LidarModel, seed: u64) -> Self {
        let h = 2.2;
        let lidars = vec![
            Lidar::mounted(
                LIDAR_NAMES[0],
                model.clone(),
                Vector3::new(1.1, 0.0, h),
                0.0,
            ),
            Lidar::mounted(
                LIDAR_NAMES[1],
                model.clone(),
                Vector3::new(-0.9, 0.75, h),
                90.0,
            ),
            Lidar::mounted(LIDAR_NAMES[2], model, Vector3::new(-0.9, -0.75, h), -90.0),
        ];
        Self {
            lidars,
            env: ScanEnvironment {
                seed,
                ..ScanEnvironment::default()
            },
        }
    }

    /// Three VLP-32Cs at the real 0.2° resolution.
    pub fn paper(seed: u64) -> Self {
        Self::with_model(LidarModel::paper(), seed)
    }

    /// Three VLP-32Cs at 0.8° steps.
    pub fn cpu(seed: u64) -> Self {
        Self::with_model(LidarModel::cpu(), seed)
    }

    /// One sweep of every LiDAR (they are phase-locked: all sweeps start together).
    pub fn scan<S: Scene + ?Sized>(
        &self,
        scene: &S,
        vehicle_pose_at: &dyn Fn(f64) -> Isometry3<f64>,
        time: SweepTime,
    ) -> Vec<LidarScan> {
        self.lidars
            .iter()
            .map(|l| l.scan(scene, vehicle_pose_at, time, &self.env))
            .collect()
    }

    /// Static transforms `base` → each LiDAR.
    pub fn frame_transforms(&self, stamp_ns: u64) -> Vec<foxglove::FrameTransform> {
        self.lidars
            .iter()
            .map(|l| l.frame_transform(stamp_ns))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::test_scene::{TestScene, material};

    fn level_lidar(model: LidarModel, height: f64) -> Lidar {
        Lidar::mounted("lidar_front", model, Vector3::new(0.0, 0.0, height), 0.0)
    }

    fn bare() -> ScanEnvironment {
        ScanEnvironment {
            body: VehicleBody::none(),
            dust: DustConfig::none(),
            seed: 3,
        }
    }

    fn still(_t: f64) -> Isometry3<f64> {
        Isometry3::identity()
    }

    const T0: SweepTime = SweepTime {
        start_s: 0.0,
        stamp_ns: 1_000_000_000,
        index: 0,
    };

    #[test]
    fn beam_table_is_the_vlp32c() {
        let m = LidarModel::paper();
        assert_eq!(m.elevation_deg.len(), 32);
        let mut sorted = m.elevation_deg.clone();
        sorted.sort_by(f64::total_cmp);
        assert_eq!((sorted[0], sorted[31]), (-25.0, 15.0));
        assert!(sorted.windows(2).all(|w| w[1] > w[0]));
        // Non-uniform: 1/3° spacing around the horizon, 10° at the bottom.
        assert!((sorted[20] - sorted[19] - 0.333).abs() < 1e-9);
        assert!((sorted[1] - sorted[0] - 9.361).abs() < 1e-9);
        let rings = m.rings();
        assert_eq!(rings[0], 0);
        assert_eq!(rings[29], 31);
        let mut r = rings.clone();
        r.sort();
        assert_eq!(r, (0..32).collect::<Vec<u16>>());
        assert_eq!(m.columns(), 1800);
        assert_eq!(LidarModel::cpu().columns(), 450);
    }

    #[test]
    fn flat_ground_gives_the_expected_ring_radii() {
        let h = 2.0;
        let lidar = level_lidar(LidarModel::paper(), h);
        let scan = lidar.scan(&TestScene::ground(), &still, T0, &bare());
        let m = &lidar.model;
        let rings = m.rings();
        for (laser, &el) in m.elevation_deg.iter().enumerate() {
            let pts: Vec<&LidarPoint> = scan
                .points
                .iter()
                .filter(|p| p.ring == rings[laser])
                .collect();
            let reachable = el < 0.0 && h / (-el).to_radians().sin() <= m.max_range_m;
            if !reachable {
                assert!(pts.is_empty(), "beam {el}° returned {} points", pts.len());
                continue;
            }
            let expected = h / (-el).to_radians().tan();
            // Dropouts remove a few; far beams lose more to weak returns.
            assert!(
                pts.len() > 1800 * 80 / 100,
                "beam {el}°: {} points",
                pts.len()
            );
            let sigma = m.range_noise_m * el.to_radians().cos();
            let mut sum = 0.0;
            for p in &pts {
                let r = f64::from(p.position[0]).hypot(f64::from(p.position[1]));
                assert!(
                    (r - expected).abs() < 5.0 * sigma + 1e-3 * expected,
                    "beam {el}°: r {r} vs {expected}"
                );
                assert!(
                    (f64::from(p.position[2]) + h).abs() < 5.0 * m.range_noise_m + 1e-4 * expected
                );
                assert_eq!(p.class, SemanticClass::Ground);
                sum += r;
            }
            let mean = sum / pts.len() as f64;
            assert!(
                (mean - expected).abs() < 0.01 + 1e-4 * expected,
                "beam {el}°: mean {mean} vs {expected}"
            );
        }
        // 22 downward beams reach the ground within 200 m; the 10 others see nothing.
        let hit_rings: std::collections::BTreeSet<u16> =
            scan.points.iter().map(|p| p.ring).collect();
        assert_eq!(hit_rings, (0..19).collect());
    }

    #[test]
    fn empty_scene_gives_no_returns_and_range_noise_is_3cm() {
        let lidar = level_lidar(LidarModel::cpu(), 2.0);
        assert!(
            lidar
                .scan(&TestScene::empty(), &still, T0, &bare())
                .points
                .is_empty()
        );
        // A sphere around the sensor: every beam hits at 10 m, so the range spread is the noise.
        let shell = TestScene::empty().with_sphere(
            Point3::new(0.0, 0.0, 2.0),
            10.0,
            material(SemanticClass::Rock, [0.5; 3], 0.5),
        );
        let scan = lidar.scan(&shell, &still, T0, &bare());
        let n = scan.points.len() as f64;
        assert!(n > 0.98 * 450.0 * 32.0);
        let mean = scan.points.iter().map(|p| f64::from(p.range)).sum::<f64>() / n;
        let var = scan
            .points
            .iter()
            .map(|p| (f64::from(p.range) - mean).powi(2))
            .sum::<f64>()
            / n;
        assert!((mean - 10.0).abs() < 0.002);
        assert!(
            (var.sqrt() - 0.03).abs() < 0.002,
            "range sigma {}",
            var.sqrt()
        );
        let lost = 1.0 - n / (450.0 * 32.0);
        assert!((0.002..0.012).contains(&lost), "dropout {lost}");
    }

    #[test]
    fn point_times_increase_across_the_sweep() {
        let lidar = level_lidar(LidarModel::paper(), 2.0);
        let scan = lidar.scan(&TestScene::ground(), &still, T0, &bare());
        let t: Vec<f32> = scan.points.iter().map(|p| p.time).collect();
        assert!(t.windows(2).all(|w| w[1] >= w[0]));
        assert!(t[0] >= 0.0 && t[0] < 1e-4);
        assert!(*t.last().unwrap() > 0.0999 && *t.last().unwrap() < 0.1);
        // The sweep starts facing backwards and turns clockwise (seen from above): left at 1/4,
        // front at 1/2, right at 3/4 of the sweep.
        let first = scan.points[0].position;
        assert!(first[0] < 0.0 && first[1].abs() < 0.2 * first[0].abs());
        let facing = |t: f32| {
            let p = scan
                .points
                .iter()
                .find(|p| p.time > t && p.ring == 0)
                .unwrap()
                .position;
            f64::from(p[1]).atan2(f64::from(p[0])).to_degrees()
        };
        assert!((facing(0.025) - 90.0).abs() < 3.0, "{}", facing(0.025));
        assert!(facing(0.05).abs() < 3.0, "{}", facing(0.05));
        assert!((facing(0.075) + 90.0).abs() < 3.0, "{}", facing(0.075));
    }

    #[test]
    fn motion_distorts_the_sweep() {
        let wall = TestScene::ground().with_plane(
            Vector3::x(),
            25.0,
            material(SemanticClass::Cliff, [0.5; 3], 0.5),
        );
        let lidar = level_lidar(LidarModel::paper(), 2.0);
        let v = 20.0;
        let moving = move |t: f64| Isometry3::translation(v * t, 0.0, 0.0);
        let spread = |scan: &LidarScan| {
            let xs: Vec<f64> = scan
                .points
                .iter()
                .filter(|p| p.class == SemanticClass::Cliff && p.position[1].abs() < 5.0)
                .map(|p| f64::from(p.position[0]))
                .collect();
            assert!(xs.len() > 1000);
            let (lo, hi) = xs
                .iter()
                .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
            hi - lo
        };
        let still_scan = lidar.scan(&wall, &still, T0, &bare());
        assert!(spread(&still_scan) < 0.2);
        let scan = lidar.scan(&wall, &moving, T0, &bare());
        // |y| < 5 m on a wall 25 m ahead spans ±11° of heading: 6 ms of sweep, 12 cm travelled.
        assert!(spread(&scan) > 0.15);
        // Each point is where the wall was at its own firing time.
        for p in scan
            .points
            .iter()
            .filter(|p| p.class == SemanticClass::Cliff)
        {
            let compensated = f64::from(p.position[0]) + v * f64::from(p.time);
            assert!(
                (compensated - 25.0).abs() < 0.15,
                "x {} at t {}",
                p.position[0],
                p.time
            );
        }
        let all: Vec<f64> = scan
            .points
            .iter()
            .filter(|p| p.class == SemanticClass::Cliff)
            .map(|p| f64::from(p.position[0]))
            .collect();
        let (lo, hi) = all
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
        assert!(hi - lo > 0.6, "whole-wall distortion {}", hi - lo);
    }

    #[test]
    fn intensity_follows_reflectivity() {
        let lidar = level_lidar(LidarModel::cpu(), 2.0);
        let ground = |rho: f32| {
            TestScene::empty().with_plane(
                Vector3::z(),
                0.0,
                material(SemanticClass::Ground, [0.3; 3], rho),
            )
        };
        let mean_ring0 = |rho: f32| {
            let scan = lidar.scan(&ground(rho), &still, T0, &bare());
            let v: Vec<f32> = scan
                .points
                .iter()
                .filter(|p| p.ring == 0)
                .map(|p| p.intensity)
                .collect();
            v.iter().sum::<f32>() / v.len() as f32
        };
        let (dark, bright) = (mean_ring0(0.1), mean_ring0(0.4));
        assert!((bright / dark - 4.0).abs() < 0.1, "{bright} / {dark}");
        // Ring 0 hits at 25°, 4.7 m: 255 x 0.4 x (0.35 + 0.65 sin 25°) x exp(-4.73/200).
        let expected =
            255.0 * 0.4 * (0.35 + 0.65 * 25f32.to_radians().sin()) * (-4.732f32 / 200.0).exp();
        assert!(
            (bright - expected).abs() < 0.02 * expected,
            "{bright} vs {expected}"
        );
    }

    #[test]
    fn fast_driving_raises_low_intensity_dust() {
        let scene = TestScene::ground();
        let lidar = Lidar::mounted(
            "lidar_left",
            LidarModel::cpu(),
            Vector3::new(-0.9, 0.75, 2.2),
            90.0,
        );
        let env = ScanEnvironment {
            body: VehicleBody::none(),
            ..ScanEnvironment::default()
        };
        let parked = lidar.scan(&scene, &still, T0, &env);
        assert!(parked.points.iter().all(|p| p.class != SemanticClass::Dust));
        let fast = |t: f64| Isometry3::translation(18.0 * t, 0.0, 0.0);
        let scan = lidar.scan(&scene, &fast, T0, &env);
        let dust: Vec<&LidarPoint> = scan
            .points
            .iter()
            .filter(|p| p.class == SemanticClass::Dust)
            .collect();
        assert!(dust.len() > 100, "{} dust points", dust.len());
        let max_dust = 255.0 * env.dust.reflectivity;
        let mut behind = 0;
        for p in &dust {
            assert!(p.intensity <= max_dust + 1e-3);
            let b = lidar.extrinsics
                * Point3::new(
                    f64::from(p.position[0]),
                    f64::from(p.position[1]),
                    f64::from(p.position[2]),
                );
            let in_region = env
                .dust
                .regions(&Vector3::new(18.0, 0.0, 0.0))
                .iter()
                .any(|(r, _)| r.contains(&b, 0.15));
            assert!(in_region, "dust at {b} outside the dust regions");
            behind += usize::from(b.x < -1.6);
        }
        assert!(behind * 2 > dust.len(), "most dust trails behind");
        // Ground returns stay far brighter than dust, so an intensity filter can separate them.
        let ground_min = scan
            .points
            .iter()
            .filter(|p| p.class == SemanticClass::Ground && p.range < 60.0)
            .map(|p| p.intensity)
            .fold(f32::MAX, f32::min);
        assert!(ground_min > 2.0 * max_dust, "dimmest ground {ground_min}");
    }

    #[test]
    fn beams_hit_the_vehicle_body() {
        let rig = LidarRig::cpu(5);
        let body = rig.env.body.clone();
        let scans = rig.scan(&TestScene::ground(), &still, T0);
        let bbox = body.bounding_box().unwrap();
        let mut on_body = 0;
        for (lidar, scan) in rig.lidars.iter().zip(&scans) {
            for p in &scan.points {
                let b = lidar.extrinsics
                    * Point3::new(
                        f64::from(p.position[0]),
                        f64::from(p.position[1]),
                        f64::from(p.position[2]),
                    );
                if p.class == SemanticClass::Vehicle {
                    on_body += 1;
                    assert!(body.contains(&b, 0.15), "body return at {b} off the body");
                } else {
                    assert!(
                        !bbox.contains(&b, -0.15),
                        "world return at {b} inside the body"
                    );
                }
            }
        }
        assert!(on_body > 500, "{on_body} body returns");
        // A static mask with a 15 cm margin removes all of them.
        assert!(body.contains(&Point3::new(0.0, 0.0, 1.9), 0.0));
    }

    #[test]
    fn three_lidars_cover_all_around() {
        let rig = LidarRig::cpu(1);
        let scans = rig.scan(&TestScene::ground(), &still, T0);
        let mut bins = [0usize; 36];
        for (lidar, scan) in rig.lidars.iter().zip(&scans) {
            assert_eq!(scan.lidar, lidar.name);
            for p in scan
                .points
                .iter()
                .filter(|p| p.class == SemanticClass::Ground)
            {
                let b = lidar.extrinsics
                    * Point3::new(
                        f64::from(p.position[0]),
                        f64::from(p.position[1]),
                        f64::from(p.position[2]),
                    );
                let r = b.x.hypot(b.y);
                if (3.0..15.0).contains(&r) {
                    let a = b.y.atan2(b.x).to_degrees().rem_euclid(360.0);
                    bins[(a / 10.0) as usize % 36] += 1;
                }
            }
        }
        assert!(bins.iter().all(|&n| n > 50), "coverage per 10°: {bins:?}");
    }

    #[test]
    fn point_cloud_encoding_round_trips() {
        let lidar = level_lidar(LidarModel::cpu(), 2.0);
        let scan = lidar.scan(&TestScene::ground(), &still, T0, &bare());
        let pc = scan.to_point_cloud();
        assert_eq!(pc.frame_id, "lidar_front");
        assert_eq!(pc.point_stride, 24);
        let layout: Vec<(&str, u32, i32)> = pc
            .fields
            .iter()
            .map(|f| (f.name.as_str(), f.offset, f.r#type))
            .collect();
        assert_eq!(
            layout,
            vec![
                ("x", 0, 7),
                ("y", 4, 7),
                ("z", 8, 7),
                ("intensity", 12, 7),
                ("ring", 16, 3),
                ("time", 20, 7)
            ]
        );
        assert_eq!(pc.data.len(), scan.points.len() * 24);
        let ts = pc.timestamp.unwrap();
        assert_eq!((ts.seconds, ts.nanos), (1, 0));
        let decoded = decode_point_cloud(&pc).unwrap();
        assert_eq!(decoded.len(), scan.points.len());
        for (d, p) in decoded.iter().zip(&scan.points) {
            assert_eq!(
                (d.position, d.intensity, d.ring, d.time),
                (p.position, p.intensity, p.ring, p.time)
            );
        }
        let mut bad = pc.clone();
        bad.data.pop();
        assert!(matches!(
            decode_point_cloud(&bad),
            Err(LidarError::BadLength { .. })
        ));
        bad.fields.retain(|f| f.name != "ring");
        assert!(matches!(
            decode_point_cloud(&bad),
            Err(LidarError::MissingField(_))
        ));
    }

    #[test]
    fn scanning_is_deterministic_and_thread_count_independent() {
        let scene = TestScene::ground()
            .with_sphere(
                Point3::new(6.0, 2.0, 0.5),
                0.8,
                material(SemanticClass::Bush, [0.2; 3], 0.3),
            )
            .with_cylinder(
                Point3::new(-4.0, -3.0, 0.0),
                0.3,
                5.0,
                material(SemanticClass::TreeTrunk, [0.3; 3], 0.4),
            );
        let rig = LidarRig::cpu(11);
        let moving = |t: f64| {
            Isometry3::new(
                Vector3::new(15.0 * t, 0.0, 0.0),
                Vector3::new(0.0, 0.0, 0.3 * t),
            )
        };
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| rig.scan(&scene, &moving, T0))
        };
        let a = run(1);
        assert_eq!(a, run(1));
        assert_eq!(a, run(3));
        let other_sweep = rig.scan(&scene, &moving, SweepTime { index: 1, ..T0 });
        assert_ne!(a[0].points, other_sweep[0].points);
    }
}
