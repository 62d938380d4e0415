//! The residual decoders (paper Section III-D, "Multi-Modal Fusion": "each decoder consists of
//! a set of convolutional, batch norm, and ReLU activation layers following a residual
//! architecture") and the 5x5 median filter applied to the outputs.
//!
//! The layout follows the BEV encoder of Lift-Splat-Shoot: a strided stem, three stages of two
//! ResNet basic blocks at 1/2, 1/4 and 1/8 of the grid, the 1/8 features upsampled and fused
//! with the 1/2 features, then upsampled to the grid and projected to the outputs.

use tch::Tensor;
use tch::nn::{self, Module};

use crate::config::DecoderConfig;
use crate::lift::{ConvBnRelu, batch_norm2d, conv2d};

/// A ResNet basic block: two 3x3 conv + BN with a skip (1x1 conv + BN when the shape changes).
#[derive(Debug)]
struct BasicBlock {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    conv2: nn::Conv2D,
    bn2: nn::BatchNorm,
    skip: Option<(nn::Conv2D, nn::BatchNorm)>,
}

impl BasicBlock {
    fn new(p: &nn::Path, cin: i64, cout: i64, stride: i64) -> Self {
        let skip = (stride != 1 || cin != cout).then(|| {
            (
                conv2d(p / "skip" / "conv", cin, cout, 1, stride),
                batch_norm2d(p / "skip" / "bn", cout),
            )
        });
        BasicBlock {
            conv1: conv2d(p / "conv1", cin, cout, 3, stride),
            bn1: batch_norm2d(p / "bn1", cout),
            conv2: conv2d(p / "conv2", cout, cout, 3, 1),
            bn2: batch_norm2d(p / "bn2", cout),
            skip,
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let y = x
            .apply(&self.conv1)
            .apply_t(&self.bn1, train)
            .relu()
            .apply(&self.conv2)
            .apply_t(&self.bn2, train);
        let s = match &self.skip {
            Some((c, b)) => x.apply(c).apply_t(b, train),
            None => x.shallow_clone(),
        };
        (y + s).relu()
    }
}

/// One residual decoder: fused BEV features B x C_in x H x W → B x outputs x H x W (raw, no
/// output activation).
#[derive(Debug)]
pub struct ResidualDecoder {
    stem: ConvBnRelu,
    stage1: [BasicBlock; 2],
    stage2: [BasicBlock; 2],
    stage3: [BasicBlock; 2],
    up1a: ConvBnRelu,
    up1b: ConvBnRelu,
    up2: ConvBnRelu,
    head: nn::Conv2D,
    prior_skip: bool,
}

/// Channels of [`prior_skip_features`].
pub const PRIOR_SKIP_CHANNELS: i64 = 2;

/// Relief scale: a cell 0.25 m above its 5 x 5 neighbourhood's mean reads 1, so a 0.5 m step
/// (the height of X-Racer's fatal step risk) enters the skip at order one instead of as the
/// 0.025 it is in the normalised prior.
const RELIEF_SCALE_M: f64 = 0.25;

/// The full-grid features the decoders' last convolution sees when `prior_skip` is on: the
/// normalised prior (B x 1 x H x W) and its local relief (metres above the 5 x 5 mean, edges
/// replicated, over [`RELIEF_SCALE_M`], clipped to ±4).
pub fn prior_skip_features(prior: &Tensor, elevation_scale: f64) -> Result<Tensor, tch::TchError> {
    let metres = prior / elevation_scale;
    let mean = metres
        .f_pad([2, 2, 2, 2], "replicate", None)?
        .f_avg_pool2d([5, 5], [1, 1], [0, 0], false, true, None::<i64>)?;
    let relief = ((metres - mean) / RELIEF_SCALE_M).f_clamp(-4.0, 4.0)?;
    Tensor::f_cat(&[prior, &relief], 1)
}

impl ResidualDecoder {
    /// Builds the decoder under `p`.
    pub fn new(p: &nn::Path, cin: i64, cfg: &DecoderConfig, outputs: i64) -> Self {
        let [c1, c2, c3] = cfg.channels;
        let [u1, u2] = cfg.up_channels;
        let skip = if cfg.prior_skip {
            PRIOR_SKIP_CHANNELS
        } else {
            0
        };
        ResidualDecoder {
            stem: ConvBnRelu::new(&(p / "stem"), cin, c1, 3, 2),
            stage1: [
                BasicBlock::new(&(p / "stage1" / "0"), c1, c1, 1),
                BasicBlock::new(&(p / "stage1" / "1"), c1, c1, 1),
            ],
            stage2: [
                BasicBlock::new(&(p / "stage2" / "0"), c1, c2, 2),
                BasicBlock::new(&(p / "stage2" / "1"), c2, c2, 1),
            ],
            stage3: [
                BasicBlock::new(&(p / "stage3" / "0"), c2, c3, 2),
                BasicBlock::new(&(p / "stage3" / "1"), c3, c3, 1),
            ],
            up1a: ConvBnRelu::new(&(p / "up1a"), c3 + c1, u1, 3, 1),
            up1b: ConvBnRelu::new(&(p / "up1b"), u1, u1, 3, 1),
            up2: ConvBnRelu::new(&(p / "up2"), u1 + skip, u2, 3, 1),
            head: nn::conv2d(p / "head", u2, outputs, 1, Default::default()),
            prior_skip: cfg.prior_skip,
        }
    }

    /// Sets the output projection's weights and bias of output `channel` to zero, so the
    /// decoder starts by predicting exactly 0 there: for the elevation residual that means the
    /// network's first guess is the prior itself, and training starts from X-Racer's map
    /// instead of from metres of random noise.
    pub fn zero_output(&mut self, channel: i64) {
        tch::no_grad(|| {
            let _ = self.head.ws.narrow(0, channel, 1).zero_();
            if let Some(b) = &self.head.bs {
                let _ = b.narrow(0, channel, 1).zero_();
            }
        });
    }

    /// Sets the output projection's bias of output `channel` to `bias`: the traversability
    /// head starts at sigmoid(bias), near the label's mean, instead of at 0.5 (most cells are
    /// safe, paper Fig. 5), so the first steps are not spent unlearning a uniform 0.5.
    pub fn set_output_bias(&mut self, channel: i64, bias: f64) {
        tch::no_grad(|| {
            if let Some(b) = &self.head.bs {
                let _ = b.narrow(0, channel, 1).fill_(bias);
            }
        });
    }

    /// Decodes fused features B x C_in x H x W into B x outputs x H x W; `skip` is
    /// [`prior_skip_features`] when the decoder was built with `prior_skip`.
    pub fn forward_t(
        &self,
        x: &Tensor,
        skip: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor, tch::TchError> {
        let size = x.size();
        let (h, w) = (size[2], size[3]);
        let x1 = self.stem.forward_t(x, train);
        let x1 = self.stage1[1].forward_t(&self.stage1[0].forward_t(&x1, train), train);
        let x2 = self.stage2[1].forward_t(&self.stage2[0].forward_t(&x1, train), train);
        let x3 = self.stage3[1].forward_t(&self.stage3[0].forward_t(&x2, train), train);
        // Sizes are given explicitly: strided convolutions round odd sizes up, so a factor of
        // 4 or 2 would not land on the finer map's size (500 → 250 → 125 → 63).
        let s1 = x1.size();
        let up = x3.f_upsample_bilinear2d([s1[2], s1[3]], true, None, None)?;
        let y = Tensor::f_cat(&[&up, &x1], 1)?;
        let y = self.up1b.forward_t(&self.up1a.forward_t(&y, train), train);
        let mut y = y.f_upsample_bilinear2d([h, w], true, None, None)?;
        match (self.prior_skip, skip) {
            (true, Some(s)) => y = Tensor::f_cat(&[&y, s], 1)?,
            (false, None) => {}
            (true, None) => {
                return Err(tch::TchError::Shape(
                    "this decoder takes the prior skip features".into(),
                ));
            }
            (false, Some(_)) => {
                return Err(tch::TchError::Shape(
                    "this decoder was built without the prior skip".into(),
                ));
            }
        }
        Ok(self.head.forward(&self.up2.forward_t(&y, train)))
    }
}

/// Median over a `window` x `window` neighbourhood of each cell of B x C x H x W (edges
/// replicated), the paper's smoothing of the outputs (Section III-D). An odd window keeps the
/// median an actual neighbourhood value.
pub fn median_filter(x: &Tensor, window: i64) -> Result<Tensor, tch::TchError> {
    if window <= 1 {
        return Ok(x.shallow_clone());
    }
    let r = window / 2;
    let size = x.size();
    let padded = x.f_pad([r, r, r, r], "replicate", None)?;
    let patches = padded
        .f_unfold(2, window, 1)?
        .f_unfold(3, window, 1)?
        .f_reshape([size[0], size[1], size[2], size[3], window * window])?;
    let (median, _) = patches.f_median_dim(-1, false)?;
    Ok(median)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn median_removes_an_outlier_and_keeps_a_step() {
        let mut v = vec![0f32; 100];
        v[55] = 10.0; // a single outlier
        let x = Tensor::from_slice(&v).view([1, 1, 10, 10]);
        let m = median_filter(&x, 5).unwrap();
        assert_eq!(m.abs().max().double_value(&[]), 0.0);
        // A straight step edge survives a 5x5 median unchanged.
        let step: Vec<f32> = (0..100)
            .map(|i| if i % 10 < 5 { 0.0 } else { 1.0 })
            .collect();
        let x = Tensor::from_slice(&step).view([1, 1, 10, 10]);
        let m = median_filter(&x, 5).unwrap();
        assert_eq!((m - x).abs().max().double_value(&[]), 0.0);
    }

    #[test]
    fn decoder_keeps_odd_grid_sizes() {
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = DecoderConfig {
            channels: [8, 16, 24],
            up_channels: [16, 8],
            prior_skip: true,
        };
        let d = ResidualDecoder::new(&vs.root(), 5, &cfg, 2);
        let x = Tensor::randn([2, 5, 37, 50], (Kind::Float, Device::Cpu));
        let prior = Tensor::randn([2, 1, 37, 50], (Kind::Float, Device::Cpu)) * 0.01;
        let skip = prior_skip_features(&prior, 0.05).unwrap();
        let y = d.forward_t(&x, Some(&skip), false).unwrap();
        assert_eq!(y.size(), [2, 2, 37, 50]);
        // A decoder built with the skip refuses to run without it, and one without refuses it.
        assert!(d.forward_t(&x, None, false).is_err());
        let plain = ResidualDecoder::new(
            &vs.root().sub("plain"),
            5,
            &DecoderConfig {
                prior_skip: false,
                ..cfg
            },
            2,
        );
        assert_eq!(
            plain.forward_t(&x, None, false).unwrap().size(),
            [2, 2, 37, 50]
        );
        assert!(plain.forward_t(&x, Some(&skip), false).is_err());
    }

    #[test]
    fn relief_reads_a_step_in_quarter_metres() {
        // A 0.5 m step at column 5 of a flat 10 x 10 prior, normalised by 0.05.
        let v: Vec<f32> = (0..100)
            .map(|i| if i % 10 < 5 { 0.0 } else { 0.5 * 0.05 })
            .collect();
        let prior = Tensor::from_slice(&v).view([1, 1, 10, 10]);
        let f = prior_skip_features(&prior, 0.05).unwrap();
        assert_eq!(f.size(), [1, 2, 10, 10]);
        let relief = f.get(0).get(1);
        let at = |c: i64| relief.double_value(&[4, c]);
        // Far from the step the cell equals its neighbourhood's mean.
        assert!(at(0).abs() < 1e-5 && at(9).abs() < 1e-5);
        // Next to the step: 2 of 5 columns are 0.5 m higher (low side), 2 of 5 lower (high).
        assert!((at(4) - (-0.2 / 0.25)).abs() < 1e-5, "{}", at(4));
        assert!((at(5) - (0.2 / 0.25)).abs() < 1e-5, "{}", at(5));
        // The first channel is the prior itself.
        assert_eq!(
            (f.get(0).get(0) - prior.get(0).get(0))
                .abs()
                .max()
                .double_value(&[]),
            0.0
        );
    }
}
