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
}

impl ResidualDecoder {
    /// Builds the decoder under `p`.
    pub fn new(p: &nn::Path, cin: i64, cfg: &DecoderConfig, outputs: i64) -> Self {
        let [c1, c2, c3] = cfg.channels;
        let [u1, u2] = cfg.up_channels;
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
            up2: ConvBnRelu::new(&(p / "up2"), u1, u2, 3, 1),
            head: nn::conv2d(p / "head", u2, outputs, 1, Default::default()),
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

    /// Decodes fused features B x C_in x H x W into B x outputs x H x W.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor, tch::TchError> {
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
        let y = y.f_upsample_bilinear2d([h, w], true, None, None)?;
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
        };
        let d = ResidualDecoder::new(&vs.root(), 5, &cfg, 2);
        let x = Tensor::randn([2, 5, 37, 50], (Kind::Float, Device::Cpu));
        let y = d.forward_t(&x, false).unwrap();
        assert_eq!(y.size(), [2, 2, 37, 50]);
    }
}
