//! The camera branch of Lift-Splat-Shoot (paper Section III-D, "Lifting"): the trunk's two
//! endpoints fused by the LSS "up" block, a 1x1 convolution predicting a categorical depth
//! distribution over N_D bins and C feature channels per feature pixel, and their outer product,
//! the lifted feature points that [`crate::bev_pool`] splats into the grid.

use tch::nn;
use tch::{Kind, Tensor};

use crate::bev_pool::{BevGrid, BevPoolPlan, PoolError};
use crate::frustum::{CameraGeometry, FrustumError, frustum_in_base};

/// Why the lift failed.
#[derive(Debug, thiserror::Error)]
pub enum LiftError {
    /// The trunk features have the wrong shape.
    #[error("lift: {what} must be {expected}, got {shape:?}")]
    Shape {
        /// Which tensor.
        what: &'static str,
        /// What it must be.
        expected: String,
        /// Its shape.
        shape: Vec<i64>,
    },
    /// Building the frustum failed.
    #[error(transparent)]
    Frustum(#[from] FrustumError),
    /// Splatting failed.
    #[error(transparent)]
    Pool(#[from] PoolError),
    /// libtorch reported an error.
    #[error("lift: libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// A 3x3 convolution (no bias) + batch norm + ReLU.
#[derive(Debug)]
pub(crate) struct ConvBnRelu {
    conv: nn::Conv2D,
    bn: nn::BatchNorm,
}

/// Batch norm with PyTorch's initialisation (weight 1, bias 0; tch's default draws the weight
/// from U(0, 1)), eps 1e-5, momentum 0.1.
pub(crate) fn batch_norm2d(p: nn::Path, channels: i64) -> nn::BatchNorm {
    nn::batch_norm2d(
        p,
        channels,
        nn::BatchNormConfig {
            ws_init: nn::Init::Const(1.0),
            bs_init: nn::Init::Const(0.0),
            ..Default::default()
        },
    )
}

/// A bias-free 2D convolution.
pub(crate) fn conv2d(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64) -> nn::Conv2D {
    nn::conv2d(
        p,
        cin,
        cout,
        k,
        nn::ConvConfig {
            stride,
            padding: k / 2,
            bias: false,
            ..Default::default()
        },
    )
}

impl ConvBnRelu {
    pub(crate) fn new(p: &nn::Path, cin: i64, cout: i64, k: i64, stride: i64) -> Self {
        ConvBnRelu {
            conv: conv2d(p / "conv", cin, cout, k, stride),
            bn: batch_norm2d(p / "bn", cout),
        }
    }

    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        x.apply(&self.conv).apply_t(&self.bn, train).relu()
    }
}

/// Trunk endpoint channels the "up" block takes: `reduction_4` (112) and `reduction_5` (320).
pub const TRUNK_CHANNELS: (i64, i64) = (112, 320);

/// The LSS camera encoder: up block + depth/feature head.
#[derive(Debug)]
pub struct CameraEncoder {
    up1: ConvBnRelu,
    up2: ConvBnRelu,
    depthnet: nn::Conv2D,
    depth_bins: i64,
    channels: i64,
}

/// Lifted features of a batch: B x (cameras · N_D · fH · fW) x C, in the frustum's point order
/// (camera, depth bin, row, column).
#[derive(Debug)]
pub struct Lifted {
    /// The feature points.
    pub features: Tensor,
    /// The depth distribution, B·cameras x N_D x fH x fW (for inspection and tests).
    pub depth: Tensor,
}

impl CameraEncoder {
    /// Builds the encoder under `p`: up block (432 → `up_channels`, two 3x3 conv + BN + ReLU)
    /// and a 1x1 convolution to N_D + C channels (paper: 230 + 328).
    pub fn new(p: &nn::Path, up_channels: i64, depth_bins: i64, channels: i64) -> Self {
        let cin = TRUNK_CHANNELS.0 + TRUNK_CHANNELS.1;
        CameraEncoder {
            up1: ConvBnRelu::new(&(p / "up1"), cin, up_channels, 3, 1),
            up2: ConvBnRelu::new(&(p / "up2"), up_channels, up_channels, 3, 1),
            depthnet: nn::conv2d(
                p / "depthnet",
                up_channels,
                depth_bins + channels,
                1,
                Default::default(),
            ),
            depth_bins,
            channels,
        }
    }

    /// Lifts trunk endpoints of `batch · cameras` images (`reduction_4`: (B·N) x 112 x fH x fW,
    /// `reduction_5`: (B·N) x 320 x ⌈fH/2⌉ x ⌈fW/2⌉) into feature points.
    pub fn lift(
        &self,
        reduction_4: &Tensor,
        reduction_5: &Tensor,
        batch: i64,
        train: bool,
    ) -> Result<Lifted, LiftError> {
        let s4 = reduction_4.size();
        let s5 = reduction_5.size();
        if s4.len() != 4 || s4[1] != TRUNK_CHANNELS.0 || batch <= 0 || s4[0] % batch != 0 {
            return Err(LiftError::Shape {
                what: "reduction_4",
                expected: format!(
                    "(B·cameras) x {} x fH x fW with B = {batch}",
                    TRUNK_CHANNELS.0
                ),
                shape: s4,
            });
        }
        if s5.len() != 4 || s5[1] != TRUNK_CHANNELS.1 || s5[0] != s4[0] {
            return Err(LiftError::Shape {
                what: "reduction_5",
                expected: format!("{} x {} x h x w", s4[0], TRUNK_CHANNELS.1),
                shape: s5,
            });
        }
        let (fh, fw) = (s4[2], s4[3]);
        // LSS upsamples reduction_5 by 2; the target size is given explicitly because "SAME"
        // striding rounds odd sizes up (11 → 6 → 12 ≠ 11).
        let up = reduction_5.f_upsample_bilinear2d([fh, fw], true, None, None)?;
        let x = Tensor::f_cat(&[reduction_4, &up], 1)?;
        let x = self.up2.forward_t(&self.up1.forward_t(&x, train), train);
        let x = x.apply(&self.depthnet);
        let depth = x
            .f_narrow(1, 0, self.depth_bins)?
            .f_softmax(1, Kind::Float)?;
        let feat = x.f_narrow(1, self.depth_bins, self.channels)?;
        // Outer product: every depth bin of a pixel carries the pixel's features weighted by
        // the bin's probability. (B·N) x D x C x fH x fW.
        let lifted = depth.f_unsqueeze(2)? * feat.f_unsqueeze(1)?;
        let n = s4[0] / batch;
        let features = lifted.f_permute([0, 1, 3, 4, 2])?.f_reshape([
            batch,
            n * self.depth_bins * fh * fw,
            self.channels,
        ])?;
        Ok(Lifted { features, depth })
    }

    /// Depth bins N_D.
    pub fn depth_bins(&self) -> i64 {
        self.depth_bins
    }

    /// Feature channels C.
    pub fn channels(&self) -> i64 {
        self.channels
    }
}

/// The splat plan of one frame: every camera's frustum moved into the base frame, in the
/// lifted order; cameras given as `None` (no image) contribute no point.
pub fn frame_plan(
    frustum: &Tensor,
    cameras: &[Option<CameraGeometry>],
    grid: &BevGrid,
) -> Result<BevPoolPlan, LiftError> {
    let per_camera = frustum.numel() as i64 / 3;
    let mut ranks = Vec::with_capacity(cameras.len());
    for cam in cameras {
        match cam {
            Some(g) => {
                let pts = frustum_in_base(frustum, g)?.f_reshape([-1, 3])?;
                ranks.push(grid.cell_ranks(&pts)?);
            }
            None => ranks.push(Tensor::f_full(
                [per_camera],
                -1,
                (Kind::Int64, tch::Device::Cpu),
            )?),
        }
    }
    let ranks = Tensor::f_cat(&ranks, 0)?;
    Ok(BevPoolPlan::from_ranks(&ranks, grid.rows, grid.cols)?)
}
