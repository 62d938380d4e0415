//! Inference on one frame at a time, as the edge agent runs it: an artifact loaded and checked
//! once, each frame checked against the calibration the model was trained with, the splat plan
//! reused while the calibration stays the same, and a per-stage latency breakdown.

use std::path::Path;
use std::time::Instant;

use tch::{Device, Kind};

use crate::artifact::{ArtifactError, CameraCalibration, ModelManifest, load_artifact};
use crate::frame::Frame;
use crate::model::{FrameFlags, ModelError, PlanCache, RoadRunnerNet, StageTimes};

/// Why a prediction failed.
#[derive(Debug, thiserror::Error)]
pub enum PredictError {
    /// The artifact could not be loaded.
    #[error(transparent)]
    Artifact(#[from] ArtifactError),
    /// The network refused the frame or failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The frame's calibration is not the one the model was trained with.
    #[error(
        "frame {stamp_ns}: camera {camera}: {problem}; the model was trained with another calibration: recalibrate, or train a model for this sensor layout"
    )]
    Calibration {
        /// The frame.
        stamp_ns: u64,
        /// The camera.
        camera: String,
        /// What differs.
        problem: String,
    },
    /// libtorch reported an error.
    #[error("predictor: libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// The maps of one frame, on the model's grid (row-major, rows along +y, columns along +x of
/// the base frame, centred on it).
#[derive(Debug, Clone)]
pub struct Prediction {
    /// Grid rows.
    pub rows: usize,
    /// Grid columns.
    pub cols: usize,
    /// Cell size, metres.
    pub resolution_m: f64,
    /// Elevation, metres, relative to the base frame.
    pub elevation: Vec<f32>,
    /// Traversability risk in [0, 1].
    pub traversability: Vec<f32>,
    /// Missing cameras and the like.
    pub flags: FrameFlags,
    /// Wall time per stage.
    pub times: StageTimes,
}

/// Tolerances of the calibration check: intrinsics must agree to 0.5 % (a different lens or
/// image size), camera positions to 0.5 m and optical axes to 20° (a camera moved or swapped;
/// the vehicle's roll and pitch inside the gravity-aligned extrinsics stay well inside these).
const INTRINSICS_REL_TOL: f64 = 5e-3;
const POSITION_TOL_M: f64 = 0.5;
const AXIS_TOL_DEG: f64 = 20.0;

/// A loaded model ready for frames.
#[derive(Debug)]
pub struct Predictor {
    net: RoadRunnerNet,
    manifest: ModelManifest,
    plans: std::sync::Mutex<PlanCache>,
}

impl Predictor {
    /// Loads and checks an artifact directory onto `device`.
    pub fn load(dir: &Path, device: Device) -> Result<Self, PredictError> {
        let (net, manifest) = load_artifact(dir, device)?;
        Ok(Predictor {
            net,
            manifest,
            plans: Default::default(),
        })
    }

    /// A predictor for a network already in memory (e.g. right after training).
    pub fn from_parts(net: RoadRunnerNet, manifest: ModelManifest) -> Self {
        Predictor {
            net,
            manifest,
            plans: Default::default(),
        }
    }

    /// The artifact's manifest.
    pub fn manifest(&self) -> &ModelManifest {
        &self.manifest
    }

    /// The network.
    pub fn net(&self) -> &RoadRunnerNet {
        &self.net
    }

    /// Splat plans built so far (one per distinct calibration seen in a row).
    pub fn plans_built(&self) -> u64 {
        self.plans.lock().map(|c| c.built).unwrap_or(0)
    }

    /// The device the predictor runs on.
    pub fn device(&self) -> Device {
        self.net.device()
    }

    /// Checks each camera of `frame` against the training calibration.
    pub fn check_calibration(&self, frame: &Frame) -> Result<(), PredictError> {
        for cam in &frame.cameras {
            let Some(reference) = self
                .manifest
                .calibration
                .iter()
                .find(|c| c.name == cam.name)
            else {
                continue;
            };
            if let Some(problem) =
                calibration_difference(reference, &cam.intrinsics, &cam.camera_to_base)
            {
                return Err(PredictError::Calibration {
                    stamp_ns: frame.stamp_ns,
                    camera: cam.name.clone(),
                    problem,
                });
            }
        }
        Ok(())
    }

    /// Predicts the maps of one frame.
    pub fn predict(&self, frame: &Frame) -> Result<Prediction, PredictError> {
        let t0 = Instant::now();
        self.check_calibration(frame)?;
        let (input, mut flags) = {
            // A poisoned lock only means another thread panicked mid-prediction; the cache
            // holds either a complete plan or none, so it stays usable.
            let mut cache = self.plans.lock().unwrap_or_else(|p| p.into_inner());
            self.net
                .prepare_cached(std::slice::from_ref(frame), &mut cache)?
        };
        let prepare_ms = t0.elapsed().as_secs_f64() * 1e3;
        let (out, mut times) = self.net.predict(&input)?;
        times.prepare_ms = prepare_ms;
        let cfg = self.net.config();
        let to_vec = |t: &tch::Tensor| -> Result<Vec<f32>, PredictError> {
            let flat = t
                .f_to_device(Device::Cpu)?
                .f_to_kind(Kind::Float)?
                .f_reshape([-1])?;
            Ok(Vec::<f32>::try_from(&flat)?)
        };
        Ok(Prediction {
            rows: cfg.grid_rows as usize,
            cols: cfg.grid_cols as usize,
            resolution_m: cfg.resolution_m,
            elevation: to_vec(&out.elevation)?,
            traversability: to_vec(&out.traversability)?,
            flags: flags.pop().unwrap_or_default(),
            times,
        })
    }
}

/// What differs between a training calibration and a frame's, if anything beyond the
/// tolerances.
pub fn calibration_difference(
    reference: &CameraCalibration,
    intrinsics: &[[f64; 3]; 3],
    camera_to_base: &[[f64; 4]; 4],
) -> Option<String> {
    let k0 = &reference.intrinsics;
    for (r, c, what) in [(0, 0, "fx"), (1, 1, "fy"), (0, 2, "cx"), (1, 2, "cy")] {
        let (a, b) = (k0[r][c], intrinsics[r][c]);
        if !b.is_finite() || (a - b).abs() > INTRINSICS_REL_TOL * a.abs().max(1.0) {
            return Some(format!("intrinsic {what} is {b}, the model's is {a}"));
        }
    }
    let m0 = &reference.camera_to_base;
    let m = camera_to_base;
    let d = ((0..3).map(|i| (m0[i][3] - m[i][3]).powi(2)).sum::<f64>()).sqrt();
    if !d.is_finite() || d > POSITION_TOL_M {
        return Some(format!("position is {d:.2} m from the model's"));
    }
    // The optical axis is the third column of the rotation.
    let dot: f64 = (0..3).map(|i| m0[i][2] * m[i][2]).sum();
    let angle = dot.clamp(-1.0, 1.0).acos().to_degrees();
    if !angle.is_finite() || angle > AXIS_TOL_DEG {
        return Some(format!("optical axis is {angle:.1}° off the model's"));
    }
    None
}
