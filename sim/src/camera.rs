//! Pinhole cameras: the four-camera rig, projection and calibration, a ray-traced renderer with
//! sun, shadows, sky light, haze and a lagging auto-exposure, a simulated segmentation network's
//! label image, and JPEG/PNG encoding to Foxglove messages.
//!
//! Conventions: camera optical frame +x right, +y down, +z forward. Pixel coordinates follow
//! OpenCV/ROS: pixel column `i` is centred at `u = i` (the image spans `u ∈ [-0.5, width - 0.5)`),
//! so `cx = (width - 1) / 2` for a centred principal point and the renderer casts its ray for
//! pixel `(i, j)` through `(u, v) = (i, j)`.
//!
//! The semantic image is published as a lossless PNG `CompressedImage` (8-bit grey, value =
//! [`SemanticClass`] as `u8`): PNG keeps labels exact, is several times smaller than a mono8
//! `RawImage`, and Foxglove displays it directly.

#[path = "sensors/noise.rs"]
pub(crate) mod noise;
#[path = "sensors/segmentation.rs"]
mod segmentation;
#[cfg(test)]
#[path = "sensors/test_scene.rs"]
pub(crate) mod test_scene;

pub use segmentation::SegmentationNoise;

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use rr_proto::foxglove;

use crate::scene::{Ray, Scene, SemanticClass};
use noise::{Stream, name_id};
use segmentation::TruthImage;

/// Frame id of the vehicle base frame.
pub const BASE_FRAME_ID: &str = "base";
/// Frame ids of the four cameras, in rig order.
pub const CAMERA_NAMES: [&str; 4] = ["camera_left", "camera_front", "camera_right", "camera_rear"];

// Purposes of the per-pixel and per-frame random draws.
const P_PIXEL_NOISE: u64 = 0x11;
const P_EXPOSURE_JUMP: u64 = 0x21;
const P_EXPOSURE_SIZE: u64 = 0x22;
const P_SEGMENTATION: u64 = 0x31;

/// Errors of image encoding.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// JPEG stores each side in 16 bits.
    #[error("image {width}x{height} is too large for JPEG (at most 65535 pixels per side)")]
    TooLarge {
        /// Image width, pixels.
        width: u32,
        /// Image height, pixels.
        height: u32,
    },
    /// JPEG quality outside 1..=100.
    #[error("JPEG quality must be in 1..=100, got {0}")]
    BadQuality(u8),
    /// The JPEG encoder failed.
    #[error("JPEG encoding failed: {0}")]
    Jpeg(#[from] jpeg_encoder::EncodingError),
    /// The PNG encoder failed.
    #[error("PNG encoding failed: {0}")]
    Png(#[from] png::EncodingError),
}

/// Pinhole intrinsics (no distortion), pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraIntrinsics {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl CameraIntrinsics {
    /// Square pixels, centred principal point and the given horizontal field of view.
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f64) -> Self {
        let fx = f64::from(width) / 2.0 / (hfov_deg.to_radians() / 2.0).tan();
        Self {
            width,
            height,
            fx,
            fy: fx,
            cx: (f64::from(width) - 1.0) / 2.0,
            cy: (f64::from(height) - 1.0) / 2.0,
        }
    }

    /// Horizontal field of view, degrees.
    pub fn hfov_deg(&self) -> f64 {
        2.0 * (f64::from(self.width) / 2.0 / self.fx).atan().to_degrees()
    }

    /// Vertical field of view, degrees.
    pub fn vfov_deg(&self) -> f64 {
        2.0 * (f64::from(self.height) / 2.0 / self.fy).atan().to_degrees()
    }

    /// The 3x3 camera matrix K, row-major.
    pub fn k(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    /// The 3x4 projection matrix P = [K | 0], row-major.
    pub fn p(&self) -> [f64; 12] {
        [
            self.fx, 0.0, self.cx, 0.0, 0.0, self.fy, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ]
    }

    /// Pixel coordinates of a point in the optical frame, if it is in front and inside the image.
    pub fn project_optical(&self, p: &Point3<f64>) -> Option<(f64, f64)> {
        if p.z <= 1e-9 {
            return None;
        }
        let u = self.fx * p.x / p.z + self.cx;
        let v = self.fy * p.y / p.z + self.cy;
        let inside = u >= -0.5
            && u < f64::from(self.width) - 0.5
            && v >= -0.5
            && v < f64::from(self.height) - 0.5;
        inside.then_some((u, v))
    }

    /// Unit direction of the ray through pixel coordinates (u, v), optical frame.
    pub fn ray_optical(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0).normalize()
    }
}

/// One camera: a name (its frame id), intrinsics and its pose in the base frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Frame id, e.g. `camera_front`.
    pub name: String,
    /// Pinhole intrinsics.
    pub intrinsics: CameraIntrinsics,
    /// Pose of the optical frame in the base frame (maps optical-frame points to base).
    pub extrinsics: Isometry3<f64>,
}

/// Rotation from the optical frame (x right, y down, z forward) to a body frame (x forward,
/// y left, z up) looking the same way.
fn optical_to_body() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, 0.0, 1.0, //
        -1.0, 0.0, 0.0, //
        0.0, -1.0, 0.0,
    ))
}

pub(crate) fn to_foxglove_transform(
    parent: &str,
    child: &str,
    pose: &Isometry3<f64>,
    stamp_ns: u64,
) -> foxglove::FrameTransform {
    let t = pose.translation.vector;
    let q = pose.rotation;
    foxglove::FrameTransform {
        timestamp: Some(rr_proto::timestamp_from_nanos(stamp_ns)),
        parent_frame_id: parent.to_owned(),
        child_frame_id: child.to_owned(),
        translation: Some(foxglove::Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        }),
        rotation: Some(foxglove::Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }),
    }
}

impl Camera {
    /// A camera at `position` (base frame) looking along heading `yaw_deg` (0 = forward,
    /// 90 = left), tilted down by `pitch_down_deg`.
    pub fn mounted(
        name: &str,
        intrinsics: CameraIntrinsics,
        position: Vector3<f64>,
        yaw_deg: f64,
        pitch_down_deg: f64,
    ) -> Self {
        // A positive rotation about y tips the forward axis downwards.
        let body = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians())
            * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), pitch_down_deg.to_radians());
        let rotation = body * UnitQuaternion::from_rotation_matrix(&optical_to_body());
        Self {
            name: name.to_owned(),
            intrinsics,
            extrinsics: Isometry3::from_parts(Translation3::from(position), rotation),
        }
    }

    /// Pose of the optical frame in the world for a vehicle at `vehicle_pose`.
    pub fn world_pose(&self, vehicle_pose: &Isometry3<f64>) -> Isometry3<f64> {
        vehicle_pose * self.extrinsics
    }

    /// Pixel coordinates (u, v) of a world point, if it is in front of the camera and in view.
    pub fn project(
        &self,
        point_world: &Point3<f64>,
        vehicle_pose: &Isometry3<f64>,
    ) -> Option<(f64, f64)> {
        let p = self
            .world_pose(vehicle_pose)
            .inverse_transform_point(point_world);
        self.intrinsics.project_optical(&p)
    }

    /// Unit direction of the ray through pixel coordinates (u, v), in the optical frame.
    pub fn pixel_ray(&self, u: f64, v: f64) -> Vector3<f64> {
        self.intrinsics.ray_optical(u, v)
    }

    /// The world-frame ray through pixel coordinates (u, v).
    pub fn world_ray(&self, u: f64, v: f64, vehicle_pose: &Isometry3<f64>) -> Ray {
        let pose = self.world_pose(vehicle_pose);
        Ray::new(
            Point3::from(pose.translation.vector),
            pose.rotation * self.pixel_ray(u, v),
        )
    }

    /// The Foxglove calibration message (plumb_bob with zero distortion, R = identity).
    pub fn calibration(&self, stamp_ns: u64) -> foxglove::CameraCalibration {
        foxglove::CameraCalibration {
            timestamp: Some(rr_proto::timestamp_from_nanos(stamp_ns)),
            frame_id: self.name.clone(),
            width: self.intrinsics.width,
            height: self.intrinsics.height,
            distortion_model: "plumb_bob".to_owned(),
            d: vec![0.0; 5],
            k: self.intrinsics.k().to_vec(),
            r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: self.intrinsics.p().to_vec(),
        }
    }

    /// The static transform `base` → this camera's optical frame.
    pub fn frame_transform(&self, stamp_ns: u64) -> foxglove::FrameTransform {
        to_foxglove_transform(BASE_FRAME_ID, &self.name, &self.extrinsics, stamp_ns)
    }
}

/// Parameters of the four-camera rig; every field may be overridden before [`Self::build`].
#[derive(Debug, Clone, PartialEq)]
pub struct CameraRigConfig {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Horizontal field of view of every camera, degrees.
    pub hfov_deg: f64,
    /// Height of the cameras above the ground, metres.
    pub mount_height_m: f64,
    /// Downward tilt of every camera, degrees.
    pub pitch_down_deg: f64,
    /// x of the front camera (on the roll cage above the windscreen), metres.
    pub front_x_m: f64,
    /// x of the rear camera, metres.
    pub rear_x_m: f64,
    /// x of the two side cameras, metres.
    pub side_x_m: f64,
    /// |y| of the two side cameras, metres.
    pub side_y_m: f64,
}

impl CameraRigConfig {
    /// The paper's 512 x 384 images.
    pub fn paper() -> Self {
        Self {
            width: 512,
            height: 384,
            hfov_deg: 100.0,
            mount_height_m: 1.9,
            pitch_down_deg: 10.0,
            front_x_m: 0.9,
            rear_x_m: -1.1,
            side_x_m: 0.0,
            side_y_m: 0.75,
        }
    }

    /// Small images for CPU-only runs (176 x 128: both sides divisible by 16 for the trunk).
    pub fn cpu() -> Self {
        Self {
            width: 176,
            height: 128,
            ..Self::paper()
        }
    }

    /// The rig: left, front, right, rear.
    pub fn build(&self) -> CameraRig {
        let k = CameraIntrinsics::from_hfov(self.width, self.height, self.hfov_deg);
        let h = self.mount_height_m;
        let mounts = [
            (self.side_x_m, self.side_y_m, 90.0),
            (self.front_x_m, 0.0, 0.0),
            (self.side_x_m, -self.side_y_m, -90.0),
            (self.rear_x_m, 0.0, 180.0),
        ];
        let cameras = CAMERA_NAMES
            .iter()
            .zip(mounts)
            .map(|(name, (x, y, yaw))| {
                Camera::mounted(name, k, Vector3::new(x, y, h), yaw, self.pitch_down_deg)
            })
            .collect();
        CameraRig { cameras }
    }
}

/// The cameras of one vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraRig {
    /// Cameras in rig order (left, front, right, rear for the presets).
    pub cameras: Vec<Camera>,
}

impl CameraRig {
    /// Four cameras at 512 x 384.
    pub fn paper() -> Self {
        CameraRigConfig::paper().build()
    }

    /// Four cameras at 176 x 128.
    pub fn cpu() -> Self {
        CameraRigConfig::cpu().build()
    }

    /// The camera with frame id `name`.
    pub fn camera(&self, name: &str) -> Option<&Camera> {
        self.cameras.iter().find(|c| c.name == name)
    }

    /// Calibration messages of every camera.
    pub fn calibrations(&self, stamp_ns: u64) -> Vec<foxglove::CameraCalibration> {
        self.cameras
            .iter()
            .map(|c| c.calibration(stamp_ns))
            .collect()
    }

    /// Static transforms `base` → each camera.
    pub fn frame_transforms(&self, stamp_ns: u64) -> Vec<foxglove::FrameTransform> {
        self.cameras
            .iter()
            .map(|c| c.frame_transform(stamp_ns))
            .collect()
    }
}

/// Auto-exposure: meters each frame and moves towards the target with a lag, with occasional
/// sudden exposure changes like a real camera's AE hunting.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutoExposure {
    /// Target log-average of the exposed linear luminance (0.18 = mid grey).
    pub key: f32,
    /// Fraction (in log space) of the gap to the target closed per frame; 1 = no lag.
    pub adaptation: f32,
    /// Probability per frame of a sudden exposure change.
    pub jump_probability: f32,
    /// Largest sudden change, stops (factor 2^±stops).
    pub jump_max_stops: f32,
    /// Smallest exposure factor.
    pub min_exposure: f32,
    /// Largest exposure factor.
    pub max_exposure: f32,
}

impl Default for AutoExposure {
    fn default() -> Self {
        Self {
            key: 0.18,
            adaptation: 0.25,
            jump_probability: 0.02,
            jump_max_stops: 0.7,
            min_exposure: 1e-4,
            max_exposure: 1e4,
        }
    }
}

/// Rendering parameters shared by every camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderConfig {
    /// Seed of every random draw (pixel noise, exposure jumps, segmentation errors).
    pub seed: u64,
    /// Cast a shadow ray per lit pixel.
    pub shadows: bool,
    /// Direct sun irradiance relative to the sky's zenith luminance, so the sun/sky balance
    /// does not depend on the world's radiance units.
    pub sun_to_sky: f32,
    /// Scale of the ambient sky light.
    pub sky_light: f32,
    /// Haze: the fraction of the horizon sky colour mixed in is 1 − exp(−distance / this).
    pub haze_distance_m: f64,
    /// Primary rays stop after this distance (sky beyond; haze hides the cut), metres.
    pub max_distance_m: f64,
    /// Shadow rays look this far towards the sun for occluders, metres.
    pub shadow_distance_m: f64,
    /// Standard deviation of sensor noise on the exposed linear value (0–1 scale).
    pub noise_sigma: f32,
    /// Auto-exposure behaviour.
    pub exposure: AutoExposure,
    /// Error model of the semantic labels.
    pub segmentation: SegmentationNoise,
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            shadows: true,
            sun_to_sky: 4.0,
            sky_light: 1.0,
            haze_distance_m: 300.0,
            // Long rays dominate the cost in procedural worlds; beyond 400 m haze is above 70 %.
            max_distance_m: 400.0,
            shadow_distance_m: 150.0,
            noise_sigma: 0.006,
            exposure: AutoExposure::default(),
            segmentation: SegmentationNoise::default(),
        }
    }
}

/// One rendered camera image with its labels and ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// Camera frame id.
    pub camera: String,
    /// Capture time, nanoseconds since the Unix epoch.
    pub stamp_ns: u64,
    /// Frame counter that keyed the random draws.
    pub frame_index: u64,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// sRGB pixels, RGB8, row-major.
    pub rgb: Vec<u8>,
    /// Labels of the simulated segmentation network (`SemanticClass as u8`), row-major.
    pub labels: Vec<u8>,
    /// True classes, row-major.
    pub true_labels: Vec<u8>,
    /// Depth along the optical axis (camera z), metres; infinite for sky.
    pub depth: Vec<f32>,
    /// Exposure factor applied to this frame.
    pub exposure: f32,
    /// Exposure that would put this frame's log-average luminance at the key.
    pub target_exposure: f32,
}

impl CameraFrame {
    /// RGB of pixel (x, y).
    pub fn rgb_at(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// Noisy label of pixel (x, y).
    pub fn label_at(&self, x: u32, y: u32) -> u8 {
        self.labels[y as usize * self.width as usize + x as usize]
    }

    /// True class of pixel (x, y).
    pub fn true_label_at(&self, x: u32, y: u32) -> u8 {
        self.true_labels[y as usize * self.width as usize + x as usize]
    }

    /// Fraction of pixels whose noisy label differs from the true class.
    pub fn label_error_rate(&self) -> f64 {
        let wrong = self
            .labels
            .iter()
            .zip(&self.true_labels)
            .filter(|(a, b)| a != b)
            .count();
        wrong as f64 / self.labels.len().max(1) as f64
    }

    /// The image as a JPEG `CompressedImage` (quality 1–100).
    pub fn to_jpeg(&self, quality: u8) -> Result<foxglove::CompressedImage, CameraError> {
        if !(1..=100).contains(&quality) {
            return Err(CameraError::BadQuality(quality));
        }
        let too_large = CameraError::TooLarge {
            width: self.width,
            height: self.height,
        };
        let w = u16::try_from(self.width).map_err(|_| too_large)?;
        let h = u16::try_from(self.height).map_err(|_| CameraError::TooLarge {
            width: self.width,
            height: self.height,
        })?;
        let mut data = Vec::with_capacity(self.rgb.len() / 8);
        jpeg_encoder::Encoder::new(&mut data, quality).encode(
            &self.rgb,
            w,
            h,
            jpeg_encoder::ColorType::Rgb,
        )?;
        Ok(foxglove::CompressedImage {
            timestamp: Some(rr_proto::timestamp_from_nanos(self.stamp_ns)),
            frame_id: self.camera.clone(),
            data,
            format: "jpeg".to_owned(),
        })
    }

    /// The noisy label image as a lossless 8-bit grey PNG `CompressedImage`.
    pub fn labels_png(&self) -> Result<foxglove::CompressedImage, CameraError> {
        Ok(foxglove::CompressedImage {
            timestamp: Some(rr_proto::timestamp_from_nanos(self.stamp_ns)),
            frame_id: self.camera.clone(),
            data: encode_mono8_png(&self.labels, self.width, self.height)?,
            format: "png".to_owned(),
        })
    }
}

fn encode_mono8_png(pixels: &[u8], width: u32, height: u32) -> Result<Vec<u8>, CameraError> {
    let mut data = Vec::new();
    let mut enc = png::Encoder::new(&mut data, width, height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    // Label images are mostly flat regions: fast compression already gets most of the gain.
    enc.set_compression(png::Compression::Fast);
    let mut writer = enc.write_header()?;
    writer.write_image_data(pixels)?;
    writer.finish()?;
    Ok(data)
}

fn luminance(c: [f32; 3]) -> f32 {
    0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]
}

fn srgb_encode(linear: f32) -> u8 {
    let l = linear.clamp(0.0, 1.0);
    let s = if l <= 0.003_130_8 {
        12.92 * l
    } else {
        1.055 * l.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5) as u8
}

/// Buckets of [`srgb_encode_fast`]'s index over `[0, 1)`: the steepest part of the encoding is
/// under one code per 1/4096, so a bucket holds at most one code boundary.
const SRGB_BUCKETS: usize = 4096;

/// [`srgb_encode`] by table: the smallest linear value of each 8-bit code (the encoding is
/// monotonic, so the code of `l` is the number of thresholds at or below it), found from the
/// count at the start of `l`'s bucket and a compare or two instead of a `powf` per channel.
fn srgb_encode_fast(linear: f32) -> u8 {
    struct Tables {
        thresholds: [f32; 255],
        /// Thresholds at or below each bucket's start `b / SRGB_BUCKETS`.
        base: [u8; SRGB_BUCKETS],
    }
    static TABLES: std::sync::OnceLock<Tables> = std::sync::OnceLock::new();
    let tables = TABLES.get_or_init(|| {
        let mut t = [0.0f32; 255];
        for (i, slot) in t.iter_mut().enumerate() {
            let code = i as u8 + 1;
            // Non-negative f32 bit patterns are ordered like their values: bisect on them.
            let (mut lo, mut hi) = (0u32, 1.0f32.to_bits());
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                if srgb_encode(f32::from_bits(mid)) >= code {
                    hi = mid;
                } else {
                    lo = mid + 1;
                }
            }
            *slot = f32::from_bits(lo);
        }
        let mut base = [0u8; SRGB_BUCKETS];
        for (b, slot) in base.iter_mut().enumerate() {
            let start = b as f32 / SRGB_BUCKETS as f32;
            *slot = t.partition_point(|&x| x <= start) as u8;
        }
        Tables {
            thresholds: t,
            base,
        }
    });
    // NaN and everything at or below zero encode as 0, like the clamp of the formula.
    if linear.is_nan() || linear <= 0.0 {
        return 0;
    }
    if linear >= 1.0 {
        return 255;
    }
    // Scaling by a power of two is exact, so `linear` lies in its bucket exactly.
    let mut code = tables.base[(linear * SRGB_BUCKETS as f32) as usize] as usize;
    while code < 255 && tables.thresholds[code] <= linear {
        code += 1;
    }
    code as u8
}

/// Per-frame lighting constants, computed once so the per-pixel work is only the rays.
struct Lighting {
    sun: Vector3<f64>,
    sun_rgb: [f32; 3],
    zenith: [f32; 3],
    horizon: [f32; 3],
}

impl Lighting {
    fn new<S: Scene + ?Sized>(scene: &S, config: &RenderConfig) -> Self {
        let zenith = scene.sky_radiance(&Vector3::z());
        let mut horizon = [0.0f32; 3];
        for d in [Vector3::x(), Vector3::y(), -Vector3::x(), -Vector3::y()] {
            let s = scene.sky_radiance(&d);
            for c in 0..3 {
                horizon[c] += s[c] / 4.0;
            }
        }
        let sun = scene.sun_direction();
        let sun = if sun.norm() > 1e-12 {
            sun.normalize()
        } else {
            Vector3::z()
        };
        // A slightly warm sun against the blue sky.
        let e = luminance(zenith) * config.sun_to_sky;
        Self {
            sun,
            sun_rgb: [e, e * 0.96, e * 0.9],
            zenith,
            horizon,
        }
    }
}

/// Linear radiance, true label and depth of one pixel.
fn shade_pixel<S: Scene + ?Sized>(
    scene: &S,
    ray: &Ray,
    optical_z: f64,
    light: &Lighting,
    config: &RenderConfig,
) -> ([f32; 3], u8, f32) {
    let Some(hit) = scene.cast(ray, 1e-4, config.max_distance_m) else {
        return (
            scene.sky_radiance(&ray.dir),
            SemanticClass::Sky as u8,
            f32::INFINITY,
        );
    };
    let n = hit.normal;
    let ndl = n.dot(&light.sun);
    let mut sun_vis = 0.0f32;
    if ndl > 0.0 {
        sun_vis = ndl as f32;
        if config.shadows {
            let origin = hit.point + n * (1e-3 + 1e-5 * hit.t);
            let shadow = Ray {
                origin,
                dir: nalgebra::Unit::new_unchecked(light.sun),
            };
            if scene.occluded(&shadow, 1e-4, config.shadow_distance_m) {
                sun_vis = 0.0;
            }
        }
    }
    // Sky light from the hemisphere the normal faces: zenith-coloured when facing up.
    let up = (0.5 + 0.5 * n.z) as f32;
    let albedo = hit.material.albedo;
    let haze = (1.0 - (-hit.t / config.haze_distance_m.max(1e-3)).exp()) as f32;
    let mut radiance = [0.0f32; 3];
    for c in 0..3 {
        let sky = light.horizon[c] * (1.0 - up) + light.zenith[c] * up;
        let e = light.sun_rgb[c] * sun_vis + sky * config.sky_light;
        radiance[c] = albedo[c] * e * (1.0 - haze) + light.horizon[c] * haze;
    }
    (
        radiance,
        hit.material.class as u8,
        (hit.t * optical_z) as f32,
    )
}

/// Renders one camera image. `exposure = None` meters this frame and exposes it at once (a
/// converged auto-exposure); otherwise the given factor is applied. Rows run in parallel; every
/// random draw is keyed by (seed, camera, frame, pixel), so the bytes do not depend on threads.
pub fn render_camera<S: Scene + ?Sized>(
    camera: &Camera,
    scene: &S,
    vehicle_pose: &Isometry3<f64>,
    config: &RenderConfig,
    frame_index: u64,
    stamp_ns: u64,
    exposure: Option<f32>,
) -> CameraFrame {
    let k = camera.intrinsics;
    let (w, h) = (k.width as usize, k.height as usize);
    let pose = camera.world_pose(vehicle_pose);
    let origin = Point3::from(pose.translation.vector);
    let rotation = pose.rotation.to_rotation_matrix();
    let light = Lighting::new(scene, config);
    let stream = Stream::new(config.seed, name_id(&camera.name), frame_index);

    let mut radiance = vec![[0.0f32; 3]; w * h];
    let mut true_labels = vec![0u8; w * h];
    let mut depth = vec![0.0f32; w * h];
    radiance
        .par_chunks_mut(w.max(1))
        .zip(true_labels.par_chunks_mut(w.max(1)))
        .zip(depth.par_chunks_mut(w.max(1)))
        .enumerate()
        .for_each(|(y, ((rad, lab), dep))| {
            for x in 0..w {
                let d_cam = k.ray_optical(x as f64, y as f64);
                let ray = Ray {
                    origin,
                    dir: nalgebra::Unit::new_unchecked(rotation * d_cam),
                };
                let (l, c, z) = shade_pixel(scene, &ray, d_cam.z, &light, config);
                rad[x] = l;
                lab[x] = c;
                dep[x] = z;
            }
        });

    // Metering: per-row sums combined in row order, so the float sum is thread-independent.
    let row_logs: Vec<f64> = radiance
        .par_chunks(w.max(1))
        .map(|row| {
            row.iter()
                .map(|&c| f64::from(luminance(c).max(0.0) + 1e-4).ln())
                .sum::<f64>()
        })
        .collect();
    let log_avg = (row_logs.iter().sum::<f64>() / (w * h).max(1) as f64).exp() as f32;
    let ae = config.exposure;
    let target = (ae.key / log_avg.max(1e-9)).clamp(ae.min_exposure, ae.max_exposure);
    let exposure = exposure.unwrap_or(target);

    let mut rgb = vec![0u8; w * h * 3];
    rgb.par_chunks_mut((w * 3).max(1))
        .zip(radiance.par_chunks(w.max(1)))
        .enumerate()
        .for_each(|(y, (out, rad))| {
            for (x, l) in rad.iter().enumerate() {
                let i = (y * w + x) as u64;
                for c in 0..3 {
                    let v = l[c] * exposure;
                    // Read noise plus a shot-noise term that grows with the signal.
                    let sigma = config.noise_sigma * (1.0 + 2.0 * v.max(0.0)).sqrt();
                    let noise = stream.approx_normal(i, P_PIXEL_NOISE + c as u64) as f32;
                    out[x * 3 + c] = srgb_encode_fast(v + sigma * noise);
                }
            }
        });

    let seg_stream = Stream::new(
        config.seed ^ P_SEGMENTATION,
        name_id(&camera.name),
        frame_index,
    );
    let truth = TruthImage {
        labels: &true_labels,
        depth: &depth,
        width: w,
        height: h,
    };
    let seg_frame = config.segmentation.frame(&seg_stream, w, h);
    let mut labels = vec![0u8; w * h];
    labels
        .par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(y, row)| config.segmentation.apply_row(&seg_frame, &truth, y, row));

    CameraFrame {
        camera: camera.name.clone(),
        stamp_ns,
        frame_index,
        width: k.width,
        height: k.height,
        rgb,
        labels,
        true_labels,
        depth,
        exposure,
        target_exposure: target,
    }
}

/// Renders a rig frame after frame, carrying each camera's auto-exposure state between frames.
///
/// The exposure of frame k is decided from frames before k (lag), so frames must be rendered in
/// order for reproducible output; given the same sequence of calls, the output is identical.
#[derive(Debug, Clone)]
pub struct CameraRenderer {
    /// The cameras.
    pub rig: CameraRig,
    /// Rendering parameters.
    pub config: RenderConfig,
    exposure: Vec<Option<f32>>,
}

impl CameraRenderer {
    /// A renderer whose cameras start with converged exposure.
    pub fn new(rig: CameraRig, config: RenderConfig) -> Self {
        let n = rig.cameras.len();
        Self {
            rig,
            config,
            exposure: vec![None; n],
        }
    }

    /// Current exposure factor of camera `index`, if it has rendered a frame.
    pub fn exposure(&self, index: usize) -> Option<f32> {
        self.exposure.get(index).copied().flatten()
    }

    /// Renders every camera for a vehicle at `vehicle_pose` (the cameras are hardware-synchronised,
    /// so all share one capture time) and advances the auto-exposure.
    pub fn render<S: Scene + ?Sized>(
        &mut self,
        scene: &S,
        vehicle_pose: &Isometry3<f64>,
        frame_index: u64,
        stamp_ns: u64,
    ) -> Vec<CameraFrame> {
        if self.exposure.len() != self.rig.cameras.len() {
            self.exposure.resize(self.rig.cameras.len(), None);
        }
        let config = &self.config;
        let ae = config.exposure;
        // The cameras render side by side: each frame's serial steps (metering, the
        // segmentation frame) and the tail of its row loop then overlap another camera's rows.
        // Every camera has its own exposure state and random streams, so the frames are the
        // same as rendered one after another.
        self.rig
            .cameras
            .par_iter()
            .zip(self.exposure.par_iter_mut())
            .map(|(cam, state)| {
                let frame = render_camera(
                    cam,
                    scene,
                    vehicle_pose,
                    config,
                    frame_index,
                    stamp_ns,
                    *state,
                );
                let stream = Stream::new(config.seed, name_id(&cam.name), frame_index);
                let gap = (frame.target_exposure / frame.exposure).ln();
                let mut next = frame.exposure * (ae.adaptation.clamp(0.0, 1.0) * gap).exp();
                if stream.uniform(0, P_EXPOSURE_JUMP) < f64::from(ae.jump_probability) {
                    let stops = (stream.uniform(0, P_EXPOSURE_SIZE) * 2.0 - 1.0) as f32;
                    next *= (stops * ae.jump_max_stops).exp2();
                }
                *state = Some(next.clamp(ae.min_exposure, ae.max_exposure));
                frame
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::test_scene::{TestScene, material};
    use super::*;

    #[test]
    fn srgb_table_matches_the_formula() {
        for k in 0..=2_000_000u32 {
            let l = k as f32 / 1_000_000.0 - 0.5;
            assert_eq!(srgb_encode_fast(l), srgb_encode(l), "linear {l}");
        }
        // Either side of every code boundary.
        for code in 1..=255u8 {
            let (mut lo, mut hi) = (0.0f32, 1.0f32);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if srgb_encode(mid) >= code {
                    hi = mid
                } else {
                    lo = mid
                }
            }
            for l in [lo, hi, f32::from_bits(hi.to_bits() + 1)] {
                assert_eq!(srgb_encode_fast(l), srgb_encode(l), "linear {l}");
            }
        }
        assert_eq!(srgb_encode_fast(f32::NAN), srgb_encode(f32::NAN));
        assert_eq!(srgb_encode_fast(7.0), 255);
        assert_eq!(srgb_encode_fast(0.5), 188);
    }

    fn red_sphere_scene() -> (TestScene, Point3<f64>) {
        let centre = Point3::new(12.0, 2.0, 1.0);
        let scene = TestScene::ground().with_sphere(
            centre,
            0.4,
            material(SemanticClass::Rock, [0.8, 0.05, 0.05], 0.5),
        );
        (scene, centre)
    }

    fn quiet() -> RenderConfig {
        RenderConfig {
            segmentation: SegmentationNoise::none(),
            ..RenderConfig::default()
        }
    }

    #[test]
    fn rig_covers_360_degrees_with_the_paper_resolution() {
        let rig = CameraRig::paper();
        assert_eq!(rig.cameras.len(), 4);
        for (cam, name) in rig.cameras.iter().zip(CAMERA_NAMES) {
            assert_eq!(cam.name, name);
            assert_eq!((cam.intrinsics.width, cam.intrinsics.height), (512, 384));
            assert!((cam.intrinsics.hfov_deg() - 100.0).abs() < 1e-9);
            let z = cam.extrinsics.translation.vector.z;
            assert!((1.8..=2.0).contains(&z));
        }
        // Every heading is seen by at least one camera (a point 20 m away at camera height).
        let pose = Isometry3::identity();
        for deg in 0..360 {
            let a = f64::from(deg).to_radians();
            let p = Point3::new(20.0 * a.cos(), 20.0 * a.sin(), 1.0);
            let seen = rig
                .cameras
                .iter()
                .filter(|c| c.project(&p, &pose).is_some())
                .count();
            assert!(seen >= 1, "heading {deg} degrees unseen");
        }
        // The front camera looks forward and slightly down: the optical axis points at +x, -z.
        let front = rig.camera("camera_front").unwrap();
        let axis = front.extrinsics.rotation * Vector3::z();
        assert!(axis.x > 0.98 && axis.z < -0.17 && axis.z > -0.18);
        let cpu = CameraRig::cpu();
        assert_eq!(
            (
                cpu.cameras[0].intrinsics.width,
                cpu.cameras[0].intrinsics.height
            ),
            (176, 128)
        );
    }

    #[test]
    fn project_and_pixel_ray_are_inverse() {
        let cam = CameraRig::paper().cameras[1].clone();
        let pose = Isometry3::new(Vector3::new(3.0, -2.0, 0.5), Vector3::new(0.0, 0.0, 0.7));
        for (u, v) in [(0.0, 0.0), (255.5, 191.5), (100.25, 300.75), (511.0, 383.0)] {
            let ray = cam.world_ray(u, v, &pose);
            let (pu, pv) = cam.project(&ray.at(17.0), &pose).unwrap();
            assert!((pu - u).abs() < 1e-9 && (pv - v).abs() < 1e-9);
        }
        // Behind the camera: no projection.
        let behind = cam.world_ray(256.0, 192.0, &pose).at(-5.0);
        assert!(cam.project(&behind, &pose).is_none());
    }

    #[test]
    fn calibration_message_matches_intrinsics() {
        let cam = CameraRig::paper().cameras[0].clone();
        let cal = cam.calibration(1_500_000_000_123);
        assert_eq!(cal.frame_id, "camera_left");
        assert_eq!((cal.width, cal.height), (512, 384));
        assert_eq!(cal.distortion_model, "plumb_bob");
        assert_eq!(cal.d, vec![0.0; 5]);
        let f = 256.0 / 50f64.to_radians().tan();
        assert!((cal.k[0] - f).abs() < 1e-9 && (cal.k[4] - f).abs() < 1e-9);
        assert_eq!((cal.k[2], cal.k[5], cal.k[8]), (255.5, 191.5, 1.0));
        assert_eq!(cal.r, vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(cal.p.len(), 12);
        assert_eq!(
            (cal.p[0], cal.p[2], cal.p[6], cal.p[10], cal.p[11]),
            (f, 255.5, 191.5, 1.0, 0.0)
        );
        let ts = cal.timestamp.unwrap();
        assert_eq!((ts.seconds, ts.nanos), (1500, 123));
    }

    #[test]
    fn sphere_centre_projects_onto_its_rendered_pixel() {
        let (scene, centre) = red_sphere_scene();
        let rig = CameraRig::paper();
        let cam = rig.camera("camera_front").unwrap();
        let pose = Isometry3::new(Vector3::new(1.0, 0.5, 0.0), Vector3::new(0.0, 0.0, 0.1));
        let frame = render_camera(cam, &scene, &pose, &quiet(), 0, 0, None);
        // Project through the published messages only: P and the base → camera transform.
        let cal = cam.calibration(0);
        let tf = cam.frame_transform(0);
        let (t, q) = (tf.translation.unwrap(), tf.rotation.unwrap());
        let extr = Isometry3::from_parts(
            Translation3::new(t.x, t.y, t.z),
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z)),
        );
        let pc = (pose * extr).inverse_transform_point(&centre);
        let p = &cal.p;
        let (x, y, z) = (
            p[0] * pc.x + p[1] * pc.y + p[2] * pc.z + p[3],
            p[4] * pc.x + p[5] * pc.y + p[6] * pc.z + p[7],
            p[8] * pc.x + p[9] * pc.y + p[10] * pc.z + p[11],
        );
        let (u, v) = ((x / z).round() as u32, (y / z).round() as u32);
        assert_eq!(frame.true_label_at(u, v), SemanticClass::Rock as u8);
        assert_eq!(frame.label_at(u, v), SemanticClass::Rock as u8);
        let [r, g, b] = frame.rgb_at(u, v);
        assert!(
            r > 3 * g.max(b).max(5),
            "sphere pixel {r},{g},{b} is not red"
        );
        // The depth there is the distance to the sphere's near surface along the optical axis.
        let d = frame.depth[v as usize * 512 + u as usize];
        assert!(
            (f64::from(d) - (pc.z - 0.4)).abs() < 0.05,
            "depth {d} vs {}",
            pc.z - 0.4
        );
        // A few pixels beside the sphere it is ground.
        assert_eq!(frame.true_label_at(u + 12, v), SemanticClass::Ground as u8);
    }

    #[test]
    fn ground_in_a_shadow_is_darker_than_lit_ground() {
        let centre = Point3::new(10.0, 0.0, 1.5);
        let scene = TestScene::ground().with_sphere(
            centre,
            0.6,
            material(SemanticClass::Bush, [0.2, 0.4, 0.1], 0.4),
        );
        let sun = scene.sun;
        let shadow = centre - sun * (centre.z / sun.z);
        let lit = shadow + Vector3::new(0.0, 2.5, 0.0);
        let cam = CameraRig::paper().cameras[1].clone();
        let pose = Isometry3::identity();
        let frame = render_camera(&cam, &scene, &pose, &quiet(), 0, 0, None);
        let lum = |p: &Point3<f64>| {
            let (u, v) = cam.project(p, &pose).unwrap();
            let (u, v) = (u.round() as u32, v.round() as u32);
            assert_eq!(frame.true_label_at(u, v), SemanticClass::Ground as u8);
            let [r, g, b] = frame.rgb_at(u, v);
            f64::from(r) + f64::from(g) + f64::from(b)
        };
        let (dark, bright) = (lum(&shadow), lum(&lit));
        assert!(dark * 1.6 < bright, "shadow {dark} vs lit {bright}");
        // Without shadow rays the same spot is lit.
        let no_shadows = RenderConfig {
            shadows: false,
            ..quiet()
        };
        let flat = render_camera(&cam, &scene, &pose, &no_shadows, 0, 0, Some(frame.exposure));
        let (u, v) = cam.project(&shadow, &pose).unwrap();
        let [r, g, b] = flat.rgb_at(u.round() as u32, v.round() as u32);
        let unshadowed = f64::from(r) + f64::from(g) + f64::from(b);
        assert!((unshadowed - bright).abs() < 0.1 * bright);
    }

    #[test]
    fn sky_pixels_are_labelled_sky_and_far_ground_is_hazier() {
        let scene = TestScene::ground();
        let cam = CameraRig::cpu().cameras[1].clone();
        let pose = Isometry3::identity();
        let clear = RenderConfig {
            haze_distance_m: 1e12,
            noise_sigma: 0.0,
            ..quiet()
        };
        let frame = render_camera(&cam, &scene, &pose, &clear, 0, 0, None);
        assert_eq!(frame.true_label_at(88, 0), SemanticClass::Sky as u8);
        assert!(frame.depth[88].is_infinite());
        assert_eq!(frame.true_label_at(88, 127), SemanticClass::Ground as u8);
        // The first ground row below the horizon is far away; haze pulls it towards the sky.
        let row = (0..128u32)
            .find(|&v| frame.true_label_at(88, v) == SemanticClass::Ground as u8)
            .unwrap();
        assert!(frame.depth[row as usize * 176 + 88] > 100.0);
        let hazy = RenderConfig {
            haze_distance_m: 50.0,
            ..clear
        };
        let hazed = render_camera(&cam, &scene, &pose, &hazy, 0, 0, Some(frame.exposure));
        let dist = |f: &CameraFrame| {
            let (a, b) = (f.rgb_at(88, row), f.rgb_at(88, 0));
            (0..3)
                .map(|c| (f64::from(a[c]) - f64::from(b[c])).abs())
                .sum::<f64>()
        };
        assert!(
            dist(&hazed) < 0.5 * dist(&frame),
            "{} vs {}",
            dist(&hazed),
            dist(&frame)
        );
        // Near ground barely changes.
        let near = |f: &CameraFrame| f.rgb_at(88, 127);
        let (n0, n1) = (near(&frame), near(&hazed));
        assert!((0..3).all(|c| (i32::from(n0[c]) - i32::from(n1[c])).abs() <= 12));
    }

    #[test]
    fn rendering_is_deterministic_and_thread_count_independent() {
        let (scene, _) = red_sphere_scene();
        let scene = scene.with_cylinder(
            Point3::new(8.0, -3.0, 0.0),
            0.3,
            4.0,
            material(SemanticClass::TreeTrunk, [0.3, 0.2, 0.1], 0.4),
        );
        let rig = CameraRig::cpu();
        let pose = Isometry3::new(Vector3::new(0.5, 0.0, 0.0), Vector3::new(0.0, 0.0, 0.2));
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut r = CameraRenderer::new(rig.clone(), RenderConfig::default());
                let mut out = Vec::new();
                for k in 0..3 {
                    out.extend(r.render(&scene, &pose, k, k * 100_000_000));
                }
                out
            })
        };
        let a = run(1);
        assert_eq!(a, run(1));
        assert_eq!(a, run(3));
        assert_eq!(a.len(), 12);
    }

    #[test]
    fn auto_exposure_adapts_with_lag() {
        let scene = TestScene::ground();
        let mut dark = scene.clone();
        // A darker world (sky and therefore sun 8x dimmer) needs 8x the exposure.
        dark.sky = [scene.sky[0] / 8.0, scene.sky[1] / 8.0, scene.sky[2] / 8.0];
        let config = RenderConfig {
            exposure: AutoExposure {
                jump_probability: 0.0,
                ..AutoExposure::default()
            },
            ..quiet()
        };
        let rig = CameraRig {
            cameras: vec![CameraRig::cpu().cameras[1].clone()],
        };
        let mut r = CameraRenderer::new(rig, config);
        let pose = Isometry3::identity();
        let bright = r.render(&scene, &pose, 0, 0).remove(0);
        assert_eq!(bright.exposure, bright.target_exposure);
        let mut exposures = Vec::new();
        for k in 1..12 {
            let f = r.render(&dark, &pose, k, 0).remove(0);
            assert!((f.target_exposure / bright.target_exposure - 8.0).abs() < 0.1);
            exposures.push(f.exposure / bright.exposure);
        }
        // Frame 1 still uses the bright exposure; then it climbs monotonically towards 8x.
        assert!((exposures[0] - 1.0).abs() < 1e-6);
        assert!(exposures.windows(2).all(|w| w[1] > w[0]));
        let expected_last = 8f32.powf(1.0 - 0.75f32.powi(10));
        assert!((exposures[10] - expected_last).abs() < 0.01 * expected_last);
    }

    #[test]
    fn exposure_jumps_happen_at_the_configured_rate() {
        let scene = TestScene::ground();
        let config = RenderConfig {
            exposure: AutoExposure {
                adaptation: 1.0,
                jump_probability: 0.2,
                ..AutoExposure::default()
            },
            ..quiet()
        };
        let rig = CameraRig {
            cameras: vec![Camera::mounted(
                "camera_front",
                CameraIntrinsics::from_hfov(16, 12, 100.0),
                Vector3::new(0.0, 0.0, 1.9),
                0.0,
                10.0,
            )],
        };
        let mut r = CameraRenderer::new(rig, config);
        let mut jumps = 0;
        for k in 0..500 {
            let f = r.render(&scene, &Isometry3::identity(), k, 0).remove(0);
            if (f.exposure / f.target_exposure - 1.0).abs() > 1e-3 {
                jumps += 1;
            }
        }
        // 1 frame in the 500 is the first; each jump shows in the next frame only.
        assert!((70..=130).contains(&jumps), "{jumps} jumps in 500 frames");
    }

    #[test]
    fn segmentation_errors_are_realistic_and_configurable() {
        let mut scene = TestScene::empty().with_plane(
            Vector3::z(),
            0.0,
            material(SemanticClass::Grass, [0.3, 0.4, 0.1], 0.3),
        );
        for i in 0..10 {
            let x = 6.0 + 4.0 * f64::from(i);
            scene = scene
                .with_cylinder(
                    Point3::new(x, -3.0 + f64::from(i % 3) * 3.0, 0.0),
                    0.35,
                    3.0,
                    material(SemanticClass::TreeTrunk, [0.3, 0.2, 0.1], 0.4),
                )
                .with_sphere(
                    Point3::new(x + 2.0, 2.0 - f64::from(i % 4) * 1.5, 0.5),
                    0.7,
                    material(SemanticClass::Bush, [0.1, 0.3, 0.1], 0.3),
                );
        }
        let cam = CameraRig::paper().cameras[1].clone();
        let pose = Isometry3::identity();
        let clean = render_camera(&cam, &scene, &pose, &quiet(), 0, 0, None);
        assert_eq!(clean.labels, clean.true_labels);
        let noisy = render_camera(&cam, &scene, &pose, &RenderConfig::default(), 0, 0, None);
        let err = noisy.label_error_rate();
        assert!((0.01..0.15).contains(&err), "label error rate {err}");
        // Boundary bleed alone: errors only within 2 px of a true class edge.
        let only_edges = RenderConfig {
            segmentation: SegmentationNoise {
                boundary_px: 1.5,
                ..SegmentationNoise::none()
            },
            ..quiet()
        };
        let e = render_camera(&cam, &scene, &pose, &only_edges, 0, 0, None);
        let (w, h) = (512i64, 384i64);
        let mut wrong = 0;
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) as usize;
                if e.labels[i] == e.true_labels[i] {
                    continue;
                }
                wrong += 1;
                let near_edge = (-2..=2).any(|dy| {
                    (-2..=2).any(|dx| {
                        let (nx, ny) = ((x + dx).clamp(0, w - 1), (y + dy).clamp(0, h - 1));
                        e.true_labels[(ny * w + nx) as usize] == e.labels[i]
                    })
                });
                assert!(
                    near_edge,
                    "bled label at ({x},{y}) has no source within 2 px"
                );
            }
        }
        assert!(wrong > 50, "boundary bleed changed only {wrong} pixels");
        // Confusion alone flips trunk ↔ bush and grass ↔ tall grass, nothing else.
        let only_confusion = RenderConfig {
            segmentation: SegmentationNoise {
                confusion_rate: 1.0,
                ..SegmentationNoise::none()
            },
            ..quiet()
        };
        let c = render_camera(&cam, &scene, &pose, &only_confusion, 0, 0, None);
        let mut flips = 0;
        for (&l, &t) in c.labels.iter().zip(&c.true_labels) {
            if l != t {
                flips += 1;
                let pair = (SemanticClass::from_label(t), SemanticClass::from_label(l));
                use SemanticClass as C;
                assert!(matches!(
                    pair,
                    (Some(C::Grass), Some(C::TallGrass))
                        | (Some(C::TreeTrunk), Some(C::Bush))
                        | (Some(C::Bush), Some(C::TreeTrunk))
                ));
            }
        }
        assert!(flips > 1000);
    }

    #[test]
    fn jpeg_and_png_round_trip() {
        let (scene, _) = red_sphere_scene();
        let cam = CameraRig::cpu().cameras[1].clone();
        let frame = render_camera(
            &cam,
            &scene,
            &Isometry3::identity(),
            &RenderConfig::default(),
            0,
            42,
            None,
        );
        let jpeg = frame.to_jpeg(90).unwrap();
        assert_eq!(
            (jpeg.format.as_str(), jpeg.frame_id.as_str()),
            ("jpeg", "camera_front")
        );
        let mut dec = jpeg_decoder::Decoder::new(jpeg.data.as_slice());
        let pixels = dec.decode().unwrap();
        let info = dec.info().unwrap();
        assert_eq!((info.width, info.height), (176, 128));
        assert_eq!(pixels.len(), frame.rgb.len());
        let mean_err = pixels
            .iter()
            .zip(&frame.rgb)
            .map(|(&a, &b)| (f64::from(a) - f64::from(b)).abs())
            .sum::<f64>()
            / pixels.len() as f64;
        assert!(mean_err < 4.0, "mean JPEG error {mean_err}");
        assert!(matches!(frame.to_jpeg(0), Err(CameraError::BadQuality(0))));

        let png_msg = frame.labels_png().unwrap();
        assert_eq!(png_msg.format, "png");
        let mut reader = png::Decoder::new(std::io::Cursor::new(png_msg.data))
            .read_info()
            .unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (176, 128));
        assert_eq!(&buf[..info.buffer_size()], frame.labels.as_slice());
    }
}
