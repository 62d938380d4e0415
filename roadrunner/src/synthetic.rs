//! Synthetic frames with the simulator rig's geometry, for shape tests and latency benchmarks
//! that must not depend on a recorded drive: four cameras (left, front, right, rear, 1.9 m up,
//! pitched 10° down, 100° horizontal field of view), noise images and a scan of a gently
//! rolling ground with a few boxes on it.

use crate::config::ModelConfig;
use crate::frame::{CameraInput, Frame, RgbImage};

/// A small deterministic generator (SplitMix64), so frames repeat exactly without a dependency.
#[derive(Debug, Clone)]
pub struct SplitMix(u64);

impl SplitMix {
    /// Seeded.
    pub fn new(seed: u64) -> Self {
        SplitMix(seed)
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// One camera's calibration: frame id, intrinsics K, camera optical frame → base (row-major).
pub type RigCamera = (String, [[f64; 3]; 3], [[f64; 4]; 4]);

/// The simulator rig's calibration for `cfg`'s image size.
pub fn rig(cfg: &ModelConfig) -> Vec<RigCamera> {
    let (w, h) = (cfg.image_width as f64, cfg.image_height as f64);
    let fx = (w / 2.0) / (100f64.to_radians() / 2.0).tan();
    let k = [[fx, 0.0, w / 2.0], [0.0, fx, h / 2.0], [0.0, 0.0, 1.0]];
    let mounts = [
        (0.0, 0.75, 90.0),
        (0.9, 0.0, 0.0),
        (0.0, -0.75, -90.0),
        (-1.1, 0.0, 180.0),
    ];
    let pitch = 10f64.to_radians();
    cfg.cameras
        .iter()
        .zip(mounts.iter().cycle())
        .map(|(name, &(x, y, yaw_deg))| {
            let yaw = f64::to_radians(yaw_deg);
            // Optical axes in the base frame: forward z along the (pitched) viewing direction,
            // x to the image's right, y down.
            let fwd = [
                yaw.cos() * pitch.cos(),
                yaw.sin() * pitch.cos(),
                -pitch.sin(),
            ];
            let right = [yaw.sin(), -yaw.cos(), 0.0];
            let down = [
                fwd[1] * right[2] - fwd[2] * right[1],
                fwd[2] * right[0] - fwd[0] * right[2],
                fwd[0] * right[1] - fwd[1] * right[0],
            ];
            let m = [
                [right[0], down[0], fwd[0], x],
                [right[1], down[1], fwd[1], y],
                [right[2], down[2], fwd[2], 1.9],
                [0.0, 0.0, 0.0, 1.0],
            ];
            (name.clone(), k, m)
        })
        .collect()
}

/// A frame for `cfg` with noise images and about `points` LiDAR returns.
pub fn frame(cfg: &ModelConfig, points: usize, seed: u64) -> Frame {
    let mut rng = SplitMix::new(seed);
    let (w, h) = (cfg.image_width as u32, cfg.image_height as u32);
    let cameras = rig(cfg)
        .into_iter()
        .map(|(name, intrinsics, camera_to_base)| CameraInput {
            name,
            image: Some(RgbImage {
                width: w,
                height: h,
                data: (0..w * h * 3)
                    .map(|_| (rng.next_u64() & 0xff) as u8)
                    .collect(),
            }),
            intrinsics,
            camera_to_base,
        })
        .collect();
    let half = cfg.grid_rows.min(cfg.grid_cols) as f64 * cfg.resolution_m / 2.0;
    let pts = (0..points)
        .map(|i| {
            let r = 2.0 + (half * 1.3) * rng.unit().sqrt();
            let a = std::f64::consts::TAU * rng.unit();
            let (x, y) = (r * a.cos(), r * a.sin());
            let ground = 0.3 * (x / 7.0).sin() + 0.2 * (y / 5.0).cos() - 1.6;
            // Every tenth return hits one of four boxes 1 m tall.
            let z = if i % 10 == 0 && ((x / 6.0).round() as i64 + (y / 6.0).round() as i64) % 4 == 0
            {
                ground + rng.unit()
            } else {
                ground + 0.02 * rng.unit()
            };
            [x as f32, y as f32, z as f32, (255.0 * rng.unit()) as f32]
        })
        .collect();
    let cells = (cfg.grid_rows * cfg.grid_cols) as usize;
    Frame {
        stamp_ns: 1_700_000_000_000_000_000 + seed,
        cameras,
        points: pts,
        prior_elevation: Some(vec![-1.6 * cfg.elevation_scale as f32; cells]),
    }
}
