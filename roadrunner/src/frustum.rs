//! The lift geometry of Lift-Splat-Shoot (paper Section III-D, "Lifting"): the frustum of
//! feature points along each feature pixel's ray, and its transform into the gravity-aligned
//! base frame through a camera's intrinsics and extrinsics.
//!
//! A frustum point is (u·d, v·d, d) in the camera's optical frame (+x right, +y down, +z
//! forward), where d is the depth bin (camera z, not ray length) and (u, v) the feature pixel's
//! image coordinates: u = linspace(0, W − 1, fW), v = linspace(0, H − 1, fH), so the feature
//! grid spans the image rather than sitting on patch centres. Then p_base = R · K⁻¹ · p + t.

use tch::{Device, Kind, Tensor};

/// Why a frustum could not be built.
#[derive(Debug, thiserror::Error)]
pub enum FrustumError {
    /// The configuration has no feature pixels or no depth bins.
    #[error("frustum: invalid configuration {0}")]
    Config(String),
    /// The intrinsic matrix cannot be inverted.
    #[error("frustum: intrinsics {0:?} are singular; check the camera calibration")]
    Singular([[f64; 3]; 3]),
    /// libtorch reported an error.
    #[error("frustum: libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Image size, downsampling and depth bins of the lift.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrustumConfig {
    /// Input image height, pixels.
    pub image_height: i64,
    /// Input image width, pixels.
    pub image_width: i64,
    /// Image-to-feature downsampling (16 for the trunk's `reduction_4`).
    pub downsample: i64,
    /// First depth bin, metres (inclusive).
    pub depth_min: f64,
    /// Depth bound, metres (exclusive).
    pub depth_max: f64,
    /// Depth bin spacing, metres.
    pub depth_step: f64,
}

impl FrustumConfig {
    /// The paper's setting: 512 x 384 images, features at 1/16 (32 x 24), depth 4 m to 50 m
    /// every 0.2 m, N_D = 230 (Section III-E).
    pub fn paper() -> Self {
        FrustumConfig {
            image_height: 384,
            image_width: 512,
            downsample: 16,
            depth_min: 4.0,
            depth_max: 50.0,
            depth_step: 0.2,
        }
    }

    /// Feature map size (fH, fW): the image size / downsample, rounded up as the trunk's "SAME"
    /// convolutions do (the same as LSS's floor when the image divides evenly).
    pub fn feature_size(&self) -> (i64, i64) {
        let d = self.downsample.max(1);
        (
            (self.image_height + d - 1) / d,
            (self.image_width + d - 1) / d,
        )
    }

    /// Number of depth bins N_D: d = min, min + step, … < max.
    pub fn depth_bins(&self) -> i64 {
        // A hair below the exact quotient, so (50 − 4) / 0.2 = 229.99999999999997 and an exact
        // 230.0000001 both give 230 bins, as an exclusive upper bound means.
        let n = ((self.depth_max - self.depth_min) / self.depth_step - 1e-9).ceil();
        if n.is_finite() && n > 0.0 {
            n as i64
        } else {
            0
        }
    }

    /// Feature points per camera, N_D · fH · fW.
    pub fn points_per_camera(&self) -> i64 {
        let (fh, fw) = self.feature_size();
        self.depth_bins() * fh * fw
    }

    fn check(&self) -> Result<(), FrustumError> {
        let ok = self.image_height > 0
            && self.image_width > 0
            && self.downsample > 0
            && self.depth_step > 0.0
            && self.depth_min.is_finite()
            && self.depth_bins() > 0;
        if ok {
            Ok(())
        } else {
            Err(FrustumError::Config(format!("{self:?}")))
        }
    }

    /// The frustum in the camera frame, N_D x fH x fW x 3 (f64): (u·d, v·d, d).
    pub fn frustum(&self) -> Result<Tensor, FrustumError> {
        self.check()?;
        let (fh, fw) = self.feature_size();
        let nd = self.depth_bins();
        let opts = (Kind::Double, Device::Cpu);
        let d = (Tensor::f_arange(nd, opts)? * self.depth_step + self.depth_min)
            .f_view([nd, 1, 1])?
            .f_expand([nd, fh, fw], false)?;
        let u = Tensor::f_linspace(0.0, (self.image_width - 1) as f64, fw, opts)?
            .f_view([1, 1, fw])?
            .f_expand([nd, fh, fw], false)?;
        let v = Tensor::f_linspace(0.0, (self.image_height - 1) as f64, fh, opts)?
            .f_view([1, fh, 1])?
            .f_expand([nd, fh, fw], false)?;
        Ok(Tensor::f_stack(&[u * &d, v * &d, d], 3)?)
    }
}

/// A camera's calibration for the lift, all in the image's pixel units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraGeometry {
    /// Intrinsics K (row-major) for the network's input image size.
    pub intrinsics: [[f64; 3]; 3],
    /// Rotation from the camera optical frame to the base frame (row-major).
    pub rotation: [[f64; 3]; 3],
    /// Camera origin in the base frame, metres.
    pub translation: [f64; 3],
}

/// The frustum's points in the base frame, N_D x fH x fW x 3 (f64): R · K⁻¹ · p + t.
pub fn frustum_in_base(frustum: &Tensor, cam: &CameraGeometry) -> Result<Tensor, FrustumError> {
    let k = &cam.intrinsics;
    let det = k[0][0] * (k[1][1] * k[2][2] - k[1][2] * k[2][1])
        - k[0][1] * (k[1][0] * k[2][2] - k[1][2] * k[2][0])
        + k[0][2] * (k[1][0] * k[2][1] - k[1][1] * k[2][0]);
    if !det.is_finite() || det.abs() < 1e-12 {
        return Err(FrustumError::Singular(*k));
    }
    let mat = |m: &[[f64; 3]; 3]| Tensor::from_slice(&m.concat()).view([3, 3]);
    let m = mat(&cam.rotation).f_matmul(&Tensor::f_linalg_inv(&mat(k))?)?;
    let t = Tensor::from_slice(&cam.translation);
    // Row vectors: p_base = p · Mᵀ + t.
    Ok(frustum
        .f_to_kind(Kind::Double)?
        .f_matmul(&m.f_transpose(0, 1)?)?
        + t)
}
