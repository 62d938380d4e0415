//! The frozen image trunk: EfficientNet-B0 topology (paper Section III-D, "Preprocessing and
//! Feature Extraction"), with the EfficientNet-Lite0 variant whose pretrained weights the project
//! ships by default.
//!
//! Both variants share the B0 block table (16 MBConv blocks, 32 → 320 channels). B0 uses
//! squeeze-excitation and swish; Lite0 drops squeeze-excitation and uses ReLU6 (it was designed
//! for integer accelerators), with stem and head fixed at 32 and 1280 channels. Convolutions use
//! TensorFlow "SAME" padding (the pretrained weights come from TensorFlow), batch norm eps 1e-3.
//!
//! [`ImageTrunk::forward`] returns the two endpoints Lift-Splat-Shoot uses: `reduction_4`
//! (112 channels at 1/16 of the input) and `reduction_5` (320 channels at 1/32).

mod weights;

pub use weights::{WEIGHTS_FORMAT, WeightsError, default_weights_path};

use tch::nn::{self, Init, ModuleT};
use tch::{Device, Kind, Tensor};

/// Which EfficientNet variant a trunk is built as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Variant {
    /// EfficientNet-B0: squeeze-excitation (ratio 0.25) and swish.
    B0,
    /// EfficientNet-Lite0: no squeeze-excitation, ReLU6; the shipped pretrained weights.
    Lite0,
}

impl Variant {
    /// The name used in weight files' metadata and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Variant::B0 => "b0",
            Variant::Lite0 => "lite0",
        }
    }

    /// Parses [`Variant::name`].
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "b0" => Some(Variant::B0),
            "lite0" => Some(Variant::Lite0),
            _ => None,
        }
    }

    fn has_se(self) -> bool {
        self == Variant::B0
    }
}

/// One stage of the B0 block table: `repeats` blocks, the first with `stride`.
struct Stage {
    repeats: usize,
    kernel: i64,
    stride: i64,
    expand: i64,
    input: i64,
    output: i64,
}

/// EfficientNet-B0's stages (Tan & Le 2019, Table 1); Lite0 keeps them at depth/width 1.0.
const STAGES: [Stage; 7] = [
    Stage {
        repeats: 1,
        kernel: 3,
        stride: 1,
        expand: 1,
        input: 32,
        output: 16,
    },
    Stage {
        repeats: 2,
        kernel: 3,
        stride: 2,
        expand: 6,
        input: 16,
        output: 24,
    },
    Stage {
        repeats: 2,
        kernel: 5,
        stride: 2,
        expand: 6,
        input: 24,
        output: 40,
    },
    Stage {
        repeats: 3,
        kernel: 3,
        stride: 2,
        expand: 6,
        input: 40,
        output: 80,
    },
    Stage {
        repeats: 3,
        kernel: 5,
        stride: 1,
        expand: 6,
        input: 80,
        output: 112,
    },
    Stage {
        repeats: 4,
        kernel: 5,
        stride: 2,
        expand: 6,
        input: 112,
        output: 192,
    },
    Stage {
        repeats: 1,
        kernel: 3,
        stride: 1,
        expand: 6,
        input: 192,
        output: 320,
    },
];

/// Stem output channels (fixed for Lite0, 32 at B0's width anyway).
const STEM_CHANNELS: i64 = 32;
/// Head output channels (fixed for Lite0, 1280 at B0's width anyway).
const HEAD_CHANNELS: i64 = 1280;
/// ImageNet classes of the classifier the checkpoints carry.
const CLASSES: i64 = 1000;
/// Channels of the `reduction_4` endpoint (the 1/16 stage's output).
pub const REDUCTION_4_CHANNELS: i64 = 112;
/// Channels of the `reduction_5` endpoint (the last block's output, 1/32).
pub const REDUCTION_5_CHANNELS: i64 = 320;

/// Batch-norm settings of the TensorFlow checkpoints: eps 1e-3, momentum 0.01 (PyTorch
/// convention), and weight 1 / bias 0 at initialisation (tch defaults the weight to U(0, 1)).
fn bn_config() -> nn::BatchNormConfig {
    nn::BatchNormConfig {
        cudnn_enabled: true,
        eps: 1e-3,
        momentum: 0.01,
        affine: true,
        ws_init: Init::Const(1.0),
        bs_init: Init::Const(0.0),
    }
}

/// A bias-free convolution with TensorFlow "SAME" padding, followed by batch norm.
#[derive(Debug)]
struct ConvBn {
    weight: Tensor,
    kernel: i64,
    stride: i64,
    groups: i64,
    bn: nn::BatchNorm,
}

impl ConvBn {
    fn new(p: &nn::Path, cin: i64, cout: i64, kernel: i64, stride: i64, groups: i64) -> Self {
        let init = Init::Kaiming {
            dist: nn::init::NormalOrUniform::Normal,
            fan: nn::init::FanInOut::FanOut,
            non_linearity: nn::init::NonLinearity::ReLU,
        };
        let weight = (p / "conv").var("weight", &[cout, cin / groups, kernel, kernel], init);
        let bn = nn::batch_norm2d(p / "bn", cout, bn_config());
        ConvBn {
            weight,
            kernel,
            stride,
            groups,
            bn,
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let y = if self.stride == 1 {
            // Stride 1 with an odd kernel: "SAME" is the symmetric k/2 padding, done by the conv.
            let pad = self.kernel / 2;
            x.conv2d(
                &self.weight,
                None::<Tensor>,
                [1, 1],
                [pad, pad],
                [1, 1],
                self.groups,
            )
        } else {
            x.constant_pad_nd(same_padding(x, self.kernel, self.stride))
                .conv2d(
                    &self.weight,
                    None::<Tensor>,
                    [self.stride, self.stride],
                    [0, 0],
                    [1, 1],
                    self.groups,
                )
        };
        // Always evaluation mode: the trunk is frozen with its ImageNet statistics (Section III-D).
        self.bn.forward_t(&y, false)
    }
}

/// TensorFlow "SAME" padding `[left, right, top, bottom]` for an NCHW input: the output is
/// ceil(in / stride) and, when the total padding is odd, the extra pixel goes right/bottom.
fn same_padding(x: &Tensor, kernel: i64, stride: i64) -> [i64; 4] {
    let size = x.size();
    let pad = |len: i64| {
        let out = (len + stride - 1) / stride;
        ((out - 1) * stride + kernel - len).max(0)
    };
    let (ph, pw) = (pad(size[2]), pad(size[3]));
    [pw / 2, pw - pw / 2, ph / 2, ph - ph / 2]
}

/// Squeeze-excitation (B0 only): global average, 1x1 reduce, swish, 1x1 expand, sigmoid gate.
#[derive(Debug)]
struct SqueezeExcite {
    reduce: nn::Conv2D,
    expand: nn::Conv2D,
}

impl SqueezeExcite {
    fn forward(&self, x: &Tensor) -> Tensor {
        let s = x.mean_dim([2i64, 3].as_slice(), true, Kind::Float);
        let s = s.apply(&self.reduce).silu().apply(&self.expand).sigmoid();
        x * s
    }
}

/// One MBConv block: optional 1x1 expansion, depthwise kxk, optional squeeze-excitation,
/// 1x1 projection, and an identity skip when the shape is kept.
#[derive(Debug)]
struct MbConv {
    expand: Option<ConvBn>,
    depthwise: ConvBn,
    se: Option<SqueezeExcite>,
    project: ConvBn,
    skip: bool,
}

/// An EfficientNet (B0 or Lite0) built into a [`nn::Path`]; see the module docs.
#[derive(Debug)]
pub struct EfficientNet {
    variant: Variant,
    stem: ConvBn,
    blocks: Vec<MbConv>,
    /// Index of the block whose output is `reduction_4` (the last one at 1/16).
    reduction_4_block: usize,
    head: Option<(ConvBn, nn::Linear)>,
}

impl EfficientNet {
    /// Builds the network under `p`; `include_head` adds the 1x1 → 1280 head and the ImageNet
    /// classifier, which Lift-Splat-Shoot does not use but full checkpoints carry.
    pub fn new(p: &nn::Path, variant: Variant, include_head: bool) -> Self {
        let stem = ConvBn::new(&(p / "stem"), 3, STEM_CHANNELS, 3, 2, 1);
        let mut blocks = Vec::new();
        let mut total_stride = 2;
        let mut reduction_4_block = 0;
        for stage in &STAGES {
            for r in 0..stage.repeats {
                let (cin, stride) = if r == 0 {
                    (stage.input, stage.stride)
                } else {
                    (stage.output, 1)
                };
                let bp = p / "blocks" / blocks.len();
                let mid = cin * stage.expand;
                let expand =
                    (stage.expand != 1).then(|| ConvBn::new(&(&bp / "expand"), cin, mid, 1, 1, 1));
                let depthwise =
                    ConvBn::new(&(&bp / "depthwise"), mid, mid, stage.kernel, stride, mid);
                let se = variant.has_se().then(|| {
                    // Squeeze width from the block's input channels, not the expanded ones.
                    let squeezed = (cin / 4).max(1);
                    let sp = &bp / "se";
                    SqueezeExcite {
                        reduce: nn::conv2d(&sp / "reduce", mid, squeezed, 1, Default::default()),
                        expand: nn::conv2d(&sp / "expand", squeezed, mid, 1, Default::default()),
                    }
                });
                let project = ConvBn::new(&(&bp / "project"), mid, stage.output, 1, 1, 1);
                total_stride *= stride;
                if total_stride == 16 {
                    reduction_4_block = blocks.len();
                }
                blocks.push(MbConv {
                    expand,
                    depthwise,
                    se,
                    project,
                    skip: stride == 1 && cin == stage.output,
                });
            }
        }
        let head = include_head.then(|| {
            let last = STAGES[STAGES.len() - 1].output;
            let conv = ConvBn::new(&(p / "head"), last, HEAD_CHANNELS, 1, 1, 1);
            let fc = nn::linear(p / "classifier", HEAD_CHANNELS, CLASSES, Default::default());
            (conv, fc)
        });
        EfficientNet {
            variant,
            stem,
            blocks,
            reduction_4_block,
            head,
        }
    }

    /// The variant this network was built as.
    pub fn variant(&self) -> Variant {
        self.variant
    }

    /// Whether the head and classifier exist (and so must be in a loaded checkpoint).
    pub fn has_head(&self) -> bool {
        self.head.is_some()
    }

    fn act(&self, x: Tensor) -> Tensor {
        match self.variant {
            Variant::B0 => x.silu(),
            Variant::Lite0 => x.relu6(),
        }
    }

    fn block(&self, b: &MbConv, x: &Tensor) -> Tensor {
        let mut y = match &b.expand {
            Some(e) => self.act(e.forward(x)),
            None => x.shallow_clone(),
        };
        y = self.act(b.depthwise.forward(&y));
        if let Some(se) = &b.se {
            y = se.forward(&y);
        }
        y = b.project.forward(&y);
        if b.skip { y + x } else { y }
    }

    /// Runs stem and blocks on normalised NCHW float images of any size; no shape checks.
    fn endpoints(&self, images: &Tensor) -> TrunkFeatures {
        let mut x = self.act(self.stem.forward(images));
        let mut reduction_4 = None;
        for (i, b) in self.blocks.iter().enumerate() {
            x = self.block(b, &x);
            if i == self.reduction_4_block {
                reduction_4 = Some(x.shallow_clone());
            }
        }
        // `reduction_4_block` is always a valid block index, so the endpoint was recorded.
        let reduction_4 = reduction_4.unwrap_or_else(|| x.shallow_clone());
        TrunkFeatures {
            reduction_4,
            reduction_5: x,
        }
    }

    /// ImageNet logits from the head and classifier; `None` when built without the head.
    fn logits(&self, images: &Tensor) -> Option<Tensor> {
        let (conv, fc) = self.head.as_ref()?;
        let x = self.endpoints(images).reduction_5;
        let x = self
            .act(conv.forward(&x))
            .mean_dim([2i64, 3].as_slice(), false, Kind::Float);
        Some(x.apply(fc))
    }
}

/// The trunk's two endpoints for a batch of images.
#[derive(Debug)]
pub struct TrunkFeatures {
    /// 112 channels at 1/16 of the input (ceil), N x 112 x H/16 x W/16.
    pub reduction_4: Tensor,
    /// 320 channels at 1/32 of the input (ceil), N x 320 x H/32 x W/32.
    pub reduction_5: Tensor,
}

/// Why the trunk refused an input.
#[derive(Debug, thiserror::Error)]
pub enum TrunkError {
    /// The images are not a float N x 3 x H x W tensor.
    #[error(
        "image trunk: expected float images N x 3 x H x W, got {kind:?} {shape:?}; convert and normalise the images first"
    )]
    BadInput {
        /// The input's shape.
        shape: Vec<i64>,
        /// The input's element kind.
        kind: Kind,
    },
    /// The images are on another device than the trunk's weights.
    #[error(
        "image trunk: images are on {images:?} but the weights on {weights:?}; move one of them"
    )]
    Device {
        /// The images' device.
        images: Device,
        /// The weights' device.
        weights: Device,
    },
    /// The trunk was built without the head, so it cannot classify.
    #[error(
        "image trunk: built without the head and classifier; build with include_head to classify"
    )]
    NoHead,
}

/// The frozen, pretrained image trunk: an [`EfficientNet`] with its own [`nn::VarStore`].
///
/// It owns its variables so that freezing them (no gradients, paper Section III-D) never touches
/// the trainable rest of the network, and the "not frozen" ablation can unfreeze them alone.
#[derive(Debug)]
pub struct ImageTrunk {
    vs: nn::VarStore,
    net: EfficientNet,
    frozen: bool,
}

impl ImageTrunk {
    /// A trunk with random (Kaiming) weights, frozen; mostly for tests and parameter counts.
    pub fn new(variant: Variant, include_head: bool, device: Device) -> Self {
        let mut vs = nn::VarStore::new(device);
        let net = EfficientNet::new(&vs.root(), variant, include_head);
        vs.freeze();
        ImageTrunk {
            vs,
            net,
            frozen: true,
        }
    }

    /// Loads a trunk from a weight file in the project format (see `scripts/convert-efficientnet-weights`).
    ///
    /// The variant comes from the file; when `expect` is given the file must be that variant.
    /// Every tensor the network needs must be present with its exact shape; head and classifier
    /// tensors are ignored when `include_head` is false. The trunk is returned frozen.
    pub fn load(
        path: &std::path::Path,
        expect: Option<Variant>,
        include_head: bool,
        device: Device,
    ) -> Result<Self, WeightsError> {
        weights::load(path, expect, include_head, device)
    }

    /// Writes the weights in the project format (float32 safetensors with format metadata).
    pub fn save(&self, path: &std::path::Path) -> Result<(), WeightsError> {
        weights::save(&self.vs, self.net.variant, path)
    }

    /// The network.
    pub fn net(&self) -> &EfficientNet {
        &self.net
    }

    /// The trunk's variables (for an optimiser in the "not frozen" ablation).
    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    /// Mutable variables, e.g. to randomise batch-norm statistics in tests.
    pub fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }

    /// The device the weights live on.
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Freezes (the paper's setting) or unfreezes (the "not frozen" ablation) the trunk.
    pub fn set_frozen(&mut self, frozen: bool) {
        if frozen {
            self.vs.freeze();
        } else {
            self.vs.unfreeze();
        }
        self.frozen = frozen;
    }

    /// Whether the trunk is frozen.
    pub fn is_frozen(&self) -> bool {
        self.frozen
    }

    /// Number of learnable parameters (convolution and linear weights and biases, batch-norm
    /// weights and biases), as PyTorch's `parameters()` counts them; batch-norm statistics excluded.
    pub fn parameter_count(&self) -> i64 {
        self.vs
            .variables()
            .iter()
            .filter(|(name, _)| !is_bn_statistic(name))
            .map(|(_, t)| t.numel() as i64)
            .sum()
    }

    /// Number of batch-norm statistic values (running means and variances).
    pub fn statistic_count(&self) -> i64 {
        self.vs
            .variables()
            .iter()
            .filter(|(name, _)| is_bn_statistic(name))
            .map(|(_, t)| t.numel() as i64)
            .sum()
    }

    /// Number of batch-norm layers (a PyTorch checkpoint stores one step counter per layer).
    pub fn batch_norm_count(&self) -> i64 {
        self.vs
            .variables()
            .keys()
            .filter(|n| n.ends_with(".running_mean"))
            .count() as i64
    }

    /// The endpoints `reduction_4` and `reduction_5` for normalised float images N x 3 x H x W.
    ///
    /// When frozen the forward runs without autograd, so nothing upstream of the features can
    /// receive gradients through the trunk and no graph is kept.
    pub fn forward(&self, images: &Tensor) -> Result<TrunkFeatures, TrunkError> {
        self.check_input(images)?;
        Ok(if self.frozen {
            tch::no_grad(|| self.net.endpoints(images))
        } else {
            self.net.endpoints(images)
        })
    }

    /// ImageNet logits N x 1000 (needs the head).
    pub fn classify(&self, images: &Tensor) -> Result<Tensor, TrunkError> {
        self.check_input(images)?;
        tch::no_grad(|| self.net.logits(images)).ok_or(TrunkError::NoHead)
    }

    fn check_input(&self, images: &Tensor) -> Result<(), TrunkError> {
        let shape = images.size();
        let kind = images.kind();
        if shape.len() != 4 || shape[1] != 3 || shape[2] < 1 || shape[3] < 1 || kind != Kind::Float
        {
            return Err(TrunkError::BadInput { shape, kind });
        }
        if images.device() != self.device() {
            return Err(TrunkError::Device {
                images: images.device(),
                weights: self.device(),
            });
        }
        Ok(())
    }
}

/// Whether a variable name is a batch-norm statistic (a buffer, not a parameter).
fn is_bn_statistic(name: &str) -> bool {
    name.ends_with(".running_mean") || name.ends_with(".running_var")
}
