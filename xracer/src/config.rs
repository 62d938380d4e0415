//! X-Racer configuration and its presets.

use gridmap::risk::RiskConfig;
use nalgebra::Point3;

use sim::scene::SemanticClass;

use crate::XRacerError;

/// An axis-aligned box of the body mask, base frame, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyMaskBox {
    /// Lower corner.
    pub min: Point3<f64>,
    /// Upper corner.
    pub max: Point3<f64>,
}

/// Everything that determines X-Racer's output (see the crate docs for each step).
#[derive(Debug, Clone, PartialEq)]
pub struct XRacerConfig {
    /// Side of the square output map and of the voxel map, metres.
    pub size_m: f64,
    /// Cell and voxel edge, metres.
    pub resolution_m: f64,
    /// Height of the voxel map, centred on the vehicle, metres.
    pub height_m: f64,
    /// Points nearer than this to their sensor are invalid, metres.
    pub min_range_m: f64,
    /// Points farther than this from their sensor are invalid, metres.
    pub max_range_m: f64,
    /// The vehicle body mask (base frame).
    pub body_mask: Vec<BodyMaskBox>,
    /// Margin added around every body mask box, metres.
    pub body_margin_m: f64,
    /// Dust rule: returns weaker than this …
    pub dust_max_intensity: f32,
    /// … and nearer than this to the sensor are dust, metres.
    pub dust_max_range_m: f64,
    /// Voxel evidence halves every this many seconds.
    pub decay_half_life_s: f64,
    /// Decayed hit weight at which a voxel is occupied.
    pub occupied_weight: f64,
    /// Voxels whose weight decays below this are dropped.
    pub prune_weight: f64,
    /// Radius of the ground reference (lowest surface nearby), metres.
    pub reference_radius_m: f64,
    /// Voxels more than this above the ground reference are canopy, metres (paper: 2.5 m).
    pub canopy_clearance_m: f64,
    /// Occupied voxels more than this above the surface are obstacle evidence, metres.
    pub obstacle_height_m: f64,
    /// Hard-obstacle probability of unlabelled obstacle evidence.
    pub unlabelled_hard: f64,
    /// Decayed hits that make a column's reliability 1 − 1/e.
    pub reliability_points: f64,
    /// Unknown cells this near observed ones get the nearest observed elevation, metres.
    pub fill_distance_m: f64,
    /// Estimate the ground beneath vegetation (step 4 of the crate docs).
    pub ground_under_vegetation: bool,
    /// Classes whose returns hide the ground (tall grass).
    pub vegetation_classes: Vec<SemanticClass>,
    /// A surface is vegetation when at least this share of its labelled hits has such a class.
    pub vegetation_share: f64,
    /// Ground under vegetation is bridged from vegetation-free surfaces up to this far, metres.
    pub vegetation_bridge_m: f64,
    /// Farther in, the ground is assumed this far below the lowest vegetation return, metres.
    pub vegetation_depth_m: f64,
    /// The estimate is smoothed over vegetation with a box mean of this half-width, metres.
    pub vegetation_smooth_m: f64,
    /// A camera label older or newer than this relative to a sweep is not used, seconds.
    pub max_label_age_s: f64,
    /// Odometry kept for deskewing and image poses, seconds.
    pub pose_history_s: f64,
    /// The shared risk definition.
    pub risk: RiskConfig,
    /// Also output every risk component (`risk_slope`, `risk_step`, …; `risk` is the wheel risk).
    pub component_layers: bool,
}

/// Preset names.
pub const PRESETS: [&str; 2] = ["paper", "cpu"];

impl XRacerConfig {
    /// The paper's X-Racer output: 100 m x 100 m at 0.2 m, 30 m high.
    pub fn paper() -> Self {
        Self {
            size_m: 100.0,
            resolution_m: 0.2,
            height_m: 30.0,
            min_range_m: 0.5,
            max_range_m: 200.0,
            // The simulated side-by-side's chassis and cage (rr-sim's `VehicleBody::rzr`).
            body_mask: vec![BodyMaskBox {
                min: Point3::new(-1.5, -0.8, 0.0),
                max: Point3::new(1.5, 0.8, 1.95),
            }],
            body_margin_m: 0.15,
            dust_max_intensity: 9.0,
            dust_max_range_m: 30.0,
            decay_half_life_s: 4.0,
            occupied_weight: 0.5,
            prune_weight: 0.05,
            reference_radius_m: 1.0,
            canopy_clearance_m: 2.5,
            obstacle_height_m: 0.4,
            unlabelled_hard: 1.0,
            reliability_points: 3.0,
            fill_distance_m: 0.6,
            ground_under_vegetation: true,
            vegetation_classes: vec![SemanticClass::TallGrass],
            vegetation_share: 0.5,
            vegetation_bridge_m: 3.0,
            vegetation_depth_m: 0.5,
            vegetation_smooth_m: 0.0,
            max_label_age_s: 0.15,
            pose_history_s: 3.0,
            risk: RiskConfig::default(),
            component_layers: false,
        }
    }

    /// The two-core preset: 51.2 m x 51.2 m at 0.4 m, 20 m high.
    pub fn cpu() -> Self {
        Self {
            size_m: 51.2,
            resolution_m: 0.4,
            height_m: 20.0,
            // One cell of the risk windows is 0.4 m: keep the windows one cell wide.
            fill_distance_m: 0.8,
            ..Self::paper()
        }
    }

    /// A named preset.
    pub fn preset(name: &str) -> Result<Self, XRacerError> {
        match name {
            "paper" => Ok(Self::paper()),
            "cpu" => Ok(Self::cpu()),
            other => Err(XRacerError::Config(format!(
                "unknown preset `{other}`; valid presets are {}",
                PRESETS.join(", ")
            ))),
        }
    }

    /// Output cells per side (even, so the map centre lies on a voxel corner).
    pub fn cells(&self) -> usize {
        let n = (self.size_m / self.resolution_m).round() as usize;
        n + n % 2
    }

    /// Ground reference radius in cells.
    pub fn reference_radius_cells(&self) -> usize {
        (self.reference_radius_m / self.resolution_m).round() as usize
    }

    /// Checks every value's range.
    pub fn validate(&self) -> Result<(), XRacerError> {
        let bad = |m: String| Err(XRacerError::Config(m));
        let positive = [
            ("size_m", self.size_m),
            ("resolution_m", self.resolution_m),
            ("height_m", self.height_m),
            ("max_range_m", self.max_range_m),
            ("decay_half_life_s", self.decay_half_life_s),
            ("occupied_weight", self.occupied_weight),
            ("reliability_points", self.reliability_points),
            ("canopy_clearance_m", self.canopy_clearance_m),
            ("obstacle_height_m", self.obstacle_height_m),
            ("pose_history_s", self.pose_history_s),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{name} = {v}: must be finite and positive"));
            }
        }
        if self.size_m / self.resolution_m > 4096.0 {
            return bad(format!(
                "{} m at {} m is more than 4096 cells per side",
                self.size_m, self.resolution_m
            ));
        }
        if !(0.0..=1.0).contains(&self.unlabelled_hard) {
            return bad(format!(
                "unlabelled_hard = {}: must lie in [0, 1]",
                self.unlabelled_hard
            ));
        }
        if self.min_range_m < 0.0 || self.min_range_m >= self.max_range_m {
            return bad(format!(
                "min_range_m = {} must be >= 0 and below max_range_m = {}",
                self.min_range_m, self.max_range_m
            ));
        }
        if !(self.vegetation_share > 0.0 && self.vegetation_share <= 1.0) {
            return bad(format!(
                "vegetation_share = {}: must lie in (0, 1]",
                self.vegetation_share
            ));
        }
        for (name, v) in [
            ("vegetation_bridge_m", self.vegetation_bridge_m),
            ("vegetation_depth_m", self.vegetation_depth_m),
            ("vegetation_smooth_m", self.vegetation_smooth_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("{name} = {v}: must be finite and not negative"));
            }
        }
        self.risk.validate()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_have_even_cells() {
        for name in PRESETS {
            let c = XRacerConfig::preset(name).unwrap();
            c.validate().unwrap();
            assert_eq!(c.cells() % 2, 0);
        }
        assert_eq!(XRacerConfig::paper().cells(), 500);
        assert_eq!(XRacerConfig::cpu().cells(), 128);
        assert!(XRacerConfig::preset("gpu").is_err());
        let mut c = XRacerConfig::cpu();
        c.resolution_m = -1.0;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("resolution_m")
        );
    }
}
