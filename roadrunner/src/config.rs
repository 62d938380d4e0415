//! The network's configuration and its two presets (`paper`, `cpu`), with the ablation switches
//! of the paper's Table IV.

use serde::{Deserialize, Serialize};

use crate::bev_pool::BevGrid;
use crate::efficientnet::Variant;
use crate::frustum::FrustumConfig;

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// No preset of that name.
    #[error("model config: unknown preset {0:?}; use `paper` or `cpu`")]
    UnknownPreset(String),
    /// A value is out of range or inconsistent.
    #[error("model config: {0}")]
    Invalid(String),
}

/// The PointPillars LiDAR encoder's sizes (paper Section III-D; Lang et al. 2019).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PillarsConfig {
    /// Channels of the pillar feature net (PFN) output.
    pub pfn_channels: i64,
    /// Output channels of the backbone's three blocks (at 1/2, 1/4 and 1/8 of the grid).
    pub block_channels: [i64; 3],
    /// 3x3 convolutions per block (the first strided).
    pub block_layers: [i64; 3],
    /// Channels of each block's upsampling branch; the encoder outputs 3 x this at 1/2 of the
    /// grid (paper: 96), upsampled to the grid.
    pub up_channels: i64,
    /// Intensity divisor, so the PFN sees intensities in [0, 1] (the simulator records 0–255).
    pub intensity_scale: f64,
}

impl PillarsConfig {
    /// Channels of the encoder's output feature map.
    pub fn out_channels(&self) -> i64 {
        3 * self.up_channels
    }
}

/// One residual decoder's sizes (paper Section III-D, "Multi-Modal Fusion").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecoderConfig {
    /// Channels at 1/2, 1/4 and 1/8 of the grid.
    pub channels: [i64; 3],
    /// Channels of the upsampling path: after fusing 1/8 into 1/2, and at the full grid (LSS's
    /// BEV encoder: 256 and 128). The full-grid convolution is the decoder's largest cost.
    pub up_channels: [i64; 2],
    /// Whether the prior elevation and its local relief join the last convolution at the full
    /// grid. Everything else in the decoder runs at 1/2 of the grid or coarser, and X-Racer's
    /// step and roughness risks (which the labels inherit) live at single cells; artifacts
    /// written before this switch existed decode without it.
    #[serde(default)]
    pub prior_skip: bool,
}

/// Which outputs the paper's 5x5 median filter smooths (Section III-D: "to enforce a smooth
/// traversability output, a median filter of window size 5 x 5 is applied").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MedianTarget {
    /// No filtering.
    None,
    /// The traversability output only.
    Traversability,
    /// The elevation output only.
    Elevation,
    /// Both outputs.
    Both,
}

/// Table IV's switches. `loss_weighting` and `frozen_trunk` concern training only; the others
/// change the network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ablation {
    /// Lift-Splat-Shoot image branch on (off: "PointPillars only").
    pub camera: bool,
    /// PointPillars LiDAR branch on (off: "Lift-Splat-Shoot only").
    pub lidar: bool,
    /// One decoder with two outputs instead of two ("common decoder").
    pub common_decoder: bool,
    /// The trunk stays frozen (off: "backbone not frozen").
    pub frozen_trunk: bool,
    /// Histogram loss weights (off: "no loss weighting", every weight 1).
    pub loss_weighting: bool,
}

impl Default for Ablation {
    fn default() -> Self {
        Ablation {
            camera: true,
            lidar: true,
            common_decoder: false,
            frozen_trunk: true,
            loss_weighting: true,
        }
    }
}

impl Ablation {
    /// The ablations by name, as `rr-train --ablation` takes them and Table IV lists them.
    pub fn named(name: &str) -> Result<Self, ConfigError> {
        let mut a = Ablation::default();
        match name {
            "full" => {}
            "lidar-only" => a.camera = false,
            "camera-only" => a.lidar = false,
            "no-weighting" => a.loss_weighting = false,
            "not-frozen" => a.frozen_trunk = false,
            "common-decoder" => a.common_decoder = true,
            other => {
                return Err(ConfigError::Invalid(format!(
                    "unknown ablation {other:?}; use one of {}",
                    Self::NAMES.join(", ")
                )));
            }
        }
        Ok(a)
    }

    /// Every name [`Ablation::named`] accepts, the full model first.
    pub const NAMES: [&'static str; 6] = [
        "full",
        "lidar-only",
        "camera-only",
        "no-weighting",
        "not-frozen",
        "common-decoder",
    ];
}

/// Everything that fixes the network's shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Preset name this config started from.
    pub preset: String,
    /// Image trunk variant.
    pub trunk: String,
    /// Cameras per frame, in order.
    pub cameras: Vec<String>,
    /// Input image width, pixels.
    pub image_width: i64,
    /// Input image height, pixels.
    pub image_height: i64,
    /// Image-to-feature downsampling of the lift (16: the trunk's `reduction_4`).
    pub downsample: i64,
    /// First depth bin, metres.
    pub depth_min_m: f64,
    /// Depth bound (exclusive), metres.
    pub depth_max_m: f64,
    /// Depth bin spacing, metres.
    pub depth_step_m: f64,
    /// Channels of the LSS "up" block that fuses `reduction_5` into `reduction_4` (LSS: 512).
    pub lss_up_channels: i64,
    /// Image feature channels lifted per feature point (paper: 328).
    pub image_channels: i64,
    /// Grid rows (along +y).
    pub grid_rows: i64,
    /// Grid columns (along +x).
    pub grid_cols: i64,
    /// Grid cell size, metres.
    pub resolution_m: f64,
    /// Lowest height kept by the splat and the pillars, metres (base frame).
    pub z_min_m: f64,
    /// Highest height kept (exclusive), metres.
    pub z_max_m: f64,
    /// The LiDAR encoder.
    pub pillars: PillarsConfig,
    /// Each decoder.
    pub decoder: DecoderConfig,
    /// Elevation normalisation factor (paper: 0.05, so ±1 is ±20 m).
    pub elevation_scale: f64,
    /// Where the 5x5 median filter applies at inference.
    pub median: MedianTarget,
    /// Median window (paper: 5).
    pub median_window: i64,
    /// Ablation switches.
    pub ablation: Ablation,
}

/// The camera order of the simulator's rig and the dataset.
pub const CAMERAS: [&str; 4] = ["camera_left", "camera_front", "camera_right", "camera_rear"];

impl ModelConfig {
    /// The paper's sizes (Section III-D, III-E): 512 x 384 images, N_D = 230 (4 m to 50 m every
    /// 0.2 m), 328 image channels, 96 LiDAR channels, 500 x 500 cells at 0.2 m.
    pub fn paper() -> Self {
        ModelConfig {
            preset: "paper".into(),
            trunk: Variant::Lite0.name().into(),
            cameras: CAMERAS.iter().map(|s| s.to_string()).collect(),
            image_width: 512,
            image_height: 384,
            downsample: 16,
            depth_min_m: 4.0,
            depth_max_m: 50.0,
            depth_step_m: 0.2,
            lss_up_channels: 512,
            image_channels: 328,
            grid_rows: 500,
            grid_cols: 500,
            resolution_m: 0.2,
            z_min_m: -20.0,
            z_max_m: 20.0,
            pillars: PillarsConfig {
                pfn_channels: 64,
                block_channels: [64, 128, 256],
                block_layers: [4, 6, 6],
                up_channels: 32,
                intensity_scale: 255.0,
            },
            decoder: DecoderConfig {
                channels: [64, 128, 256],
                up_channels: [256, 128],
                prior_skip: true,
            },
            elevation_scale: 0.05,
            median: MedianTarget::Both,
            median_window: 5,
            ablation: Ablation::default(),
        }
    }

    /// Small enough to train on a 2-core CPU: the simulator's `cpu` images (176 x 128), the
    /// dataset's `cpu` grid (128 x 128 at 0.4 m), depth 3 m to 35 m every 0.5 m (the grid's
    /// corners are 36 m away), narrow channels.
    pub fn cpu() -> Self {
        ModelConfig {
            preset: "cpu".into(),
            image_width: 176,
            image_height: 128,
            depth_min_m: 3.0,
            depth_max_m: 35.0,
            depth_step_m: 0.5,
            lss_up_channels: 128,
            image_channels: 32,
            grid_rows: 128,
            grid_cols: 128,
            resolution_m: 0.4,
            pillars: PillarsConfig {
                pfn_channels: 32,
                block_channels: [32, 64, 96],
                block_layers: [2, 3, 3],
                up_channels: 16,
                intensity_scale: 255.0,
            },
            decoder: DecoderConfig {
                channels: [16, 32, 64],
                up_channels: [32, 16],
                prior_skip: true,
            },
            ..Self::paper()
        }
    }

    /// A preset by name.
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        match name {
            "paper" => Ok(Self::paper()),
            "cpu" => Ok(Self::cpu()),
            other => Err(ConfigError::UnknownPreset(other.into())),
        }
    }

    /// The trunk variant.
    pub fn trunk_variant(&self) -> Result<Variant, ConfigError> {
        Variant::from_name(&self.trunk).ok_or_else(|| {
            ConfigError::Invalid(format!("unknown trunk {:?}; use lite0 or b0", self.trunk))
        })
    }

    /// The lift's frustum configuration.
    pub fn frustum(&self) -> FrustumConfig {
        FrustumConfig {
            image_height: self.image_height,
            image_width: self.image_width,
            downsample: self.downsample,
            depth_min: self.depth_min_m,
            depth_max: self.depth_max_m,
            depth_step: self.depth_step_m,
        }
    }

    /// The BEV grid the splat, the pillars and the outputs share.
    pub fn grid(&self) -> BevGrid {
        BevGrid {
            rows: self.grid_rows,
            cols: self.grid_cols,
            resolution: self.resolution_m,
            z_min: self.z_min_m,
            z_max: self.z_max_m,
        }
    }

    /// Channels of the fused feature map: image + LiDAR + prior elevation (paper: 328 + 96 + 1).
    pub fn fused_channels(&self) -> i64 {
        let img = if self.ablation.camera {
            self.image_channels
        } else {
            0
        };
        let pcd = if self.ablation.lidar {
            self.pillars.out_channels()
        } else {
            0
        };
        img + pcd + 1
    }

    /// Checks that the sizes make a network.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.trunk_variant()?;
        let bad = |m: &str| Err(ConfigError::Invalid(m.to_string()));
        if self.cameras.is_empty() {
            return bad("no cameras");
        }
        if self.image_width < self.downsample || self.image_height < self.downsample {
            return bad("image smaller than one feature pixel");
        }
        if self.frustum().depth_bins() <= 0 {
            return bad("no depth bins");
        }
        if self.grid_rows < 8 || self.grid_cols < 8 || self.resolution_m <= 0.0 {
            return bad("grid needs at least 8 x 8 cells of positive size");
        }
        if self.z_min_m >= self.z_max_m {
            return bad("empty height band");
        }
        if !self.ablation.camera && !self.ablation.lidar {
            return bad("both the camera and the LiDAR branch are off");
        }
        if self.median_window < 1 || self.median_window % 2 == 0 {
            return bad("median window must be odd");
        }
        let positive = [
            self.lss_up_channels,
            self.image_channels,
            self.pillars.pfn_channels,
            self.pillars.up_channels,
        ]
        .into_iter()
        .chain(self.pillars.block_channels)
        .chain(self.pillars.block_layers)
        .chain(self.decoder.channels)
        .chain(self.decoder.up_channels)
        .all(|c| c > 0);
        if !positive {
            return bad("every channel and layer count must be positive");
        }
        if !(self.elevation_scale > 0.0 && self.elevation_scale.is_finite()) {
            return bad("elevation scale must be positive");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_fuse_the_papers_channels() {
        let p = ModelConfig::paper();
        p.validate().unwrap();
        assert_eq!(p.fused_channels(), 425);
        assert_eq!(p.frustum().depth_bins(), 230);
        let c = ModelConfig::cpu();
        c.validate().unwrap();
        assert_eq!(c.frustum().depth_bins(), 64);
        assert_eq!(c.frustum().feature_size(), (8, 11));
        assert!(ModelConfig::preset("gpu").is_err());
    }

    #[test]
    fn ablations_switch_branches() {
        let mut c = ModelConfig::paper();
        c.ablation = Ablation::named("lidar-only").unwrap();
        assert_eq!(c.fused_channels(), 97);
        c.ablation = Ablation::named("camera-only").unwrap();
        assert_eq!(c.fused_channels(), 329);
        c.ablation.camera = false;
        assert!(c.validate().is_err());
        assert!(Ablation::named("bogus").is_err());
        for n in Ablation::NAMES {
            Ablation::named(n).unwrap();
        }
    }
}
