//! The PointPillars LiDAR encoder (paper Section III-D: "The merged point cloud is passed through
//! a PointPillars backbone with the same grid configuration as the target grid map", giving a
//! H_G/2 x W_G/2 x 96 feature map that is "upsampled to H_G x W_G x 96"; Lang et al. 2019).
//!
//! Pillars are dynamic: every kept point belongs to the pillar of its grid cell, with no cap on
//! points per pillar and no padding. The points of a batch are sorted (stably) by
//! `sample · cells + cell rank`, so the per-pillar mean and max are segment reductions over
//! contiguous runs, the same scheme as the camera splat in [`crate::bev_pool`]. The cell rank is
//! [`BevGrid::cell_ranks`], so pillars and the splat share exactly the same cells.
//!
//! The network: each point's 9 decorated features (x, y, z, intensity / scale, offsets to the
//! pillar's point mean, offsets to the pillar centre in x and y) go through the pillar feature
//! net (Linear → BatchNorm1d → ReLU → max over the pillar), are scattered into a pseudo-image and
//! run through the SECOND-style 2D backbone: three blocks at 1/2, 1/4 and 1/8 of the grid, each
//! with an upsampling branch back to 1/2, concatenated and upsampled to the grid.
//!
//! Alignment. Every resampling keeps pixel `i` of a map at stride `s` over the grid cells
//! `[s·i, s·(i+1))`, i.e. top-left aligned:
//! * the 3x3 stride-2 convolutions with padding 1 give `ceil(n / 2)` outputs whose output `i` is
//!   centred on input `2i` (top-left aligned; the trailing input of an odd size is covered only
//!   through padding), so the level sizes are `n2 = ceil(n / 2)`, `n4 = ceil(n2 / 2)`,
//!   `n8 = ceil(n4 / 2)` (paper grid: 500 → 250 → 125 → 63);
//! * the transposed convolutions with kernel = stride `s` write coarse pixel `i` to fine pixels
//!   `[s·i, s·(i+1))`, so their outputs start at the same top-left corner and are at least as
//!   large as the 1/2 level (`2·n4 ≥ n2`, `4·n8 ≥ n2`): cropping the trailing rows/columns keeps
//!   the alignment and padding is never needed;
//! * the last upsampling is bilinear by exactly 2 (align_corners false: coarse pixel `i` is
//!   centred between fine pixels `2i` and `2i + 1`, the same convention) to `2·n2` and is then
//!   cropped to the grid, dropping the one trailing row/column of an odd grid. Bilinear rather
//!   than nearest so the 2x2 blocks of the 1/2 map do not show in the per-cell outputs;
//!   resizing straight to `n` would stretch an odd grid by `n / (n + 1)` and drift the alignment
//!   across the map.

use tch::nn::{self, Init};
use tch::{Device, Kind, Tensor};

use crate::bev_pool::{BevGrid, PoolError};
use crate::config::PillarsConfig;

/// Number of decorated features per point (Lang et al. 2019, Section 2.1).
pub const POINT_FEATURES: i64 = 9;

/// Batch-norm settings of the PointPillars reference (eps 1e-3, momentum 0.01); weight 1 and
/// bias 0 at initialisation, explicitly, because tch defaults the weight to U(0, 1).
const BN_EPS: f64 = 1e-3;
const BN_MOMENTUM: f64 = 0.01;

/// Why the encoder refused its input.
#[derive(Debug, thiserror::Error)]
pub enum PillarsError {
    /// A sample's points are not a float N x 4 tensor.
    #[error(
        "pointpillars: points[{sample}] must be a float N x 4 tensor (x, y, z, intensity in the base frame), got {kind:?} {shape:?}; reshape or convert it before calling forward_t"
    )]
    Shape {
        /// Index of the sample in the batch.
        sample: usize,
        /// Its shape.
        shape: Vec<i64>,
        /// Its element type.
        kind: Kind,
    },
    /// A sample's points are on another device than the encoder's weights.
    #[error(
        "pointpillars: points[{sample}] are on {points:?} but the encoder is on {module:?}; move the points with Tensor::to_device"
    )]
    Device {
        /// Index of the sample in the batch.
        sample: usize,
        /// The points' device.
        points: Device,
        /// The encoder's device ([`decorate_batch`] alone: the first sample's).
        module: Device,
    },
    /// The batch has no samples.
    #[error(
        "pointpillars: empty batch; pass one points tensor per sample (a 0 x 4 tensor for a sample without points)"
    )]
    EmptyBatch,
    /// The grid or the intensity scale cannot be used.
    #[error(
        "pointpillars: invalid configuration: {0}; check the model config (ModelConfig::validate)"
    )]
    Config(String),
    /// The cell ranks could not be computed.
    #[error("pointpillars: {0}")]
    Pool(#[from] PoolError),
    /// libtorch reported an error.
    #[error("pointpillars: libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// The points of a batch grouped into pillars: the decorated features in pillar order and the
/// runs of points that share a pillar.
#[derive(Debug)]
pub struct Pillars {
    features: Tensor,
    pillar: Tensor,
    order: Tensor,
    lengths: Tensor,
    cells: Tensor,
}

impl Pillars {
    /// Decorated features K x 9, f64, points grouped by pillar (input order within a pillar):
    /// x, y, z, intensity / scale, x − x̄, y − ȳ, z − z̄, x − x_c, y − y_c.
    pub fn features(&self) -> &Tensor {
        &self.features
    }

    /// The pillar (0..M, into [`Self::cells`]) of each kept point, K, non-decreasing.
    pub fn pillar(&self) -> &Tensor {
        &self.pillar
    }

    /// Index of each kept point in the batch's points concatenated in sample order, K.
    pub fn order(&self) -> &Tensor {
        &self.order
    }

    /// Points per pillar, M.
    pub fn lengths(&self) -> &Tensor {
        &self.lengths
    }

    /// Each pillar's `sample · rows · cols + row · cols + col`, M, strictly increasing.
    pub fn cells(&self) -> &Tensor {
        &self.cells
    }

    /// Kept points, K.
    pub fn point_count(&self) -> i64 {
        self.order.size()[0]
    }

    /// Non-empty pillars, M.
    pub fn pillar_count(&self) -> i64 {
        self.cells.size()[0]
    }
}

fn check_grid(grid: &BevGrid) -> Result<(), PillarsError> {
    let ok = grid.rows > 0
        && grid.cols > 0
        && grid.resolution.is_finite()
        && grid.resolution > 0.0
        && grid.z_min < grid.z_max;
    if ok {
        Ok(())
    } else {
        Err(PillarsError::Config(format!("grid {grid:?}")))
    }
}

fn check_points(sample: usize, t: &Tensor) -> Result<(), PillarsError> {
    let size = t.size();
    if size.len() != 2 || size[1] != 4 || !t.is_floating_point() {
        return Err(PillarsError::Shape {
            sample,
            shape: size,
            kind: t.kind(),
        });
    }
    Ok(())
}

/// The points of one sample (N x 4) that [`decorate_batch`] would keep, in their input order:
/// inside the grid and the height band, with finite coordinates and intensity. Grouping the
/// result gives exactly the pillars of the whole scan, so a trainer that holds thousands of
/// samples in memory can drop the rest once (about half of a scan lies outside the grid).
pub fn points_in_grid(points: &Tensor, grid: &BevGrid) -> Result<Tensor, PillarsError> {
    check_grid(grid)?;
    check_points(0, points)?;
    let p = points.f_to_kind(Kind::Double)?;
    let rank = grid.cell_ranks(&p.f_narrow(1, 0, 3)?)?;
    let finite = p.f_select(1, 3)?.f_isfinite()?;
    let kept = rank.f_ge(0)?.f_logical_and(&finite)?;
    let idx = kept.f_nonzero()?.f_view([-1])?;
    Ok(points.f_index_select(0, &idx)?)
}

/// Groups one sample's points (N x 4 float: x, y, z, intensity in the raw scale) into pillars
/// and decorates them; see [`decorate_batch`].
pub fn decorate(
    points: &Tensor,
    grid: &BevGrid,
    intensity_scale: f64,
) -> Result<Pillars, PillarsError> {
    decorate_batch(std::slice::from_ref(points), grid, intensity_scale)
}

/// Groups a batch's points into pillars and decorates them (Lang et al. 2019, Section 2.1).
///
/// Points outside the grid or the height band, with a NaN coordinate or a non-finite intensity
/// are dropped: a NaN intensity would otherwise poison its pillar's max. Computed in f64, so the
/// mean offsets of far-away points keep their precision.
pub fn decorate_batch(
    points: &[Tensor],
    grid: &BevGrid,
    intensity_scale: f64,
) -> Result<Pillars, PillarsError> {
    check_grid(grid)?;
    if !(intensity_scale.is_finite() && intensity_scale > 0.0) {
        return Err(PillarsError::Config(format!(
            "intensity scale {intensity_scale} must be positive"
        )));
    }
    let first = points.first().ok_or(PillarsError::EmptyBatch)?;
    let device = first.device();
    let cells = grid.cells();
    let mut all = Vec::with_capacity(points.len());
    let mut keys = Vec::with_capacity(points.len());
    for (b, t) in points.iter().enumerate() {
        check_points(b, t)?;
        if t.device() != device {
            return Err(PillarsError::Device {
                sample: b,
                points: t.device(),
                module: device,
            });
        }
        let p = t.f_to_kind(Kind::Double)?;
        let rank = grid.cell_ranks(&p.f_narrow(1, 0, 3)?)?;
        let finite = p.f_select(1, 3)?.f_isfinite()?;
        let kept = rank.f_ge(0)?.f_logical_and(&finite)?;
        // One key space for the whole batch, so one sort and one reduction serve every sample.
        let key = rank
            .f_add_scalar(b as i64 * cells)?
            .f_where_scalarother(&kept, -1)?;
        all.push(p);
        keys.push(key);
    }
    let all = Tensor::f_cat(&all, 0)?;
    let keys = Tensor::f_cat(&keys, 0)?;
    let kept_idx = keys.f_ge(0)?.f_nonzero()?.f_view([-1])?;
    let kept_keys = keys.f_index_select(0, &kept_idx)?;
    // Stable, so a pillar's points keep their input order and the reductions are reproducible.
    let (sorted, perm) = kept_keys.f_sort_stable(true, 0, false)?;
    let order = kept_idx.f_index_select(0, &perm)?;
    let k = sorted.size()[0];
    if k == 0 {
        let none = Tensor::f_zeros([0], (Kind::Int64, device))?;
        return Ok(Pillars {
            features: Tensor::f_zeros([0, POINT_FEATURES], (Kind::Double, device))?,
            pillar: none.shallow_clone(),
            order,
            lengths: none.shallow_clone(),
            cells: none,
        });
    }
    // A pillar starts at 0 and wherever the key changes.
    let change = sorted
        .f_narrow(0, 1, k - 1)?
        .f_ne_tensor(&sorted.f_narrow(0, 0, k - 1)?)?;
    let is_start = Tensor::f_cat(&[Tensor::f_ones([1], (Kind::Bool, device))?, change], 0)?;
    let starts = is_start.f_nonzero()?.f_view([-1])?;
    let m = starts.size()[0];
    let ends = Tensor::f_cat(
        &[
            starts.f_narrow(0, 1, m - 1)?,
            Tensor::f_full([1], k, (Kind::Int64, device))?,
        ],
        0,
    )?;
    let lengths = ends.f_sub(&starts)?;
    let pillar_cells = sorted.f_index_select(0, &starts)?;
    let pillar = is_start.f_cumsum(0, Kind::Int64)?.f_sub_scalar(1)?;

    let p = all.f_index_select(0, &order)?;
    let xyz = p.f_narrow(1, 0, 3)?;
    let intensity = p.f_narrow(1, 3, 1)?.f_div_scalar(intensity_scale)?;
    let mean = Tensor::f_segment_reduce(
        &xyz,
        "mean",
        Some(&lengths),
        None::<&Tensor>,
        None::<&Tensor>,
        0,
        true,
        0.0,
    )?;
    let to_mean = xyz.f_sub(&mean.f_index_select(0, &pillar)?)?;
    // Cell centre from the cell index, the inverse of `cell_ranks`' floor(x / res + cols / 2).
    let local = pillar_cells.f_remainder(cells)?;
    let row = local.f_div_scalar_mode(grid.cols, "floor")?;
    let col = local.f_remainder(grid.cols)?;
    let centre = |idx: &Tensor, n: i64| -> Result<Tensor, PillarsError> {
        Ok(idx
            .f_to_kind(Kind::Double)?
            .f_add_scalar(0.5 - n as f64 / 2.0)?
            .f_mul_scalar(grid.resolution)?)
    };
    let centre_xy = Tensor::f_stack(&[centre(&col, grid.cols)?, centre(&row, grid.rows)?], 1)?;
    let to_centre = xyz
        .f_narrow(1, 0, 2)?
        .f_sub(&centre_xy.f_index_select(0, &pillar)?)?;
    let features = Tensor::f_cat(&[xyz, intensity, to_mean, to_centre], 1)?;
    Ok(Pillars {
        features,
        pillar,
        order,
        lengths,
        cells: pillar_cells,
    })
}

/// Batch norm with the reference settings, applied fallibly (tch's `BatchNorm` panics on a bad
/// input instead of returning an error).
#[derive(Debug)]
struct Norm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
}

impl Norm {
    fn new(p: nn::Path, channels: i64) -> Self {
        Norm {
            weight: p.var("weight", &[channels], Init::Const(1.0)),
            bias: p.var("bias", &[channels], Init::Const(0.0)),
            running_mean: p.zeros_no_train("running_mean", &[channels]),
            running_var: p.ones_no_train("running_var", &[channels]),
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor, PillarsError> {
        Ok(x.f_batch_norm(
            Some(&self.weight),
            Some(&self.bias),
            Some(&self.running_mean),
            Some(&self.running_var),
            train,
            BN_MOMENTUM,
            BN_EPS,
            true,
        )?)
    }
}

/// A bias-free 3x3 convolution (padding 1) + BatchNorm2d + ReLU.
#[derive(Debug)]
struct ConvBnRelu {
    weight: Tensor,
    stride: i64,
    bn: Norm,
}

impl ConvBnRelu {
    fn new(p: &nn::Path, cin: i64, cout: i64, stride: i64) -> Self {
        let init = Init::Kaiming {
            dist: nn::init::NormalOrUniform::Normal,
            fan: nn::init::FanInOut::FanIn,
            non_linearity: nn::init::NonLinearity::ReLU,
        };
        ConvBnRelu {
            weight: p.var("weight", &[cout, cin, 3, 3], init),
            stride,
            bn: Norm::new(p / "bn", cout),
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor, PillarsError> {
        let y = x.f_conv2d(
            &self.weight,
            None::<&Tensor>,
            [self.stride, self.stride],
            [1, 1],
            [1, 1],
            1,
        )?;
        Ok(self.bn.forward_t(&y, train)?.f_relu()?)
    }
}

/// A bias-free transposed convolution with kernel = stride (each coarse pixel becomes an s x s
/// block, see the module's alignment notes) + BatchNorm2d + ReLU; stride 1 is a 1x1 conv.
#[derive(Debug)]
struct UpBnRelu {
    weight: Tensor,
    stride: i64,
    bn: Norm,
}

impl UpBnRelu {
    fn new(p: &nn::Path, cin: i64, cout: i64, stride: i64) -> Self {
        // He init with the fan-in the forward actually sees: with kernel = stride every output
        // pixel receives exactly one tap from each input channel, so the fan-in is `cin` (tch's
        // FanIn would read `cout · s²` from the transposed weight layout).
        let init = Init::Randn {
            mean: 0.0,
            stdev: (2.0 / cin as f64).sqrt(),
        };
        UpBnRelu {
            weight: p.var("weight", &[cin, cout, stride, stride], init),
            stride,
            bn: Norm::new(p / "bn", cout),
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor, PillarsError> {
        let s = self.stride;
        let y = x.f_conv_transpose2d(
            &self.weight,
            None::<&Tensor>,
            [s, s],
            [0, 0],
            [0, 0],
            1,
            [1, 1],
        )?;
        Ok(self.bn.forward_t(&y, train)?.f_relu()?)
    }
}

/// Sizes of a grid side at 1/2, 1/4 and 1/8: `ceil` at each stride-2 convolution.
fn level_sizes(n: i64) -> [i64; 3] {
    let half = |m: i64| (m + 1) / 2;
    let n2 = half(n);
    let n4 = half(n2);
    [n2, n4, half(n4)]
}

/// The PointPillars encoder: pillar feature net, scatter, SECOND-style 2D backbone.
#[derive(Debug)]
pub struct PointPillars {
    grid: BevGrid,
    intensity_scale: f64,
    pfn_channels: i64,
    up_channels: i64,
    pfn_weight: Tensor,
    pfn_bn: Norm,
    blocks: Vec<Vec<ConvBnRelu>>,
    ups: Vec<UpBnRelu>,
}

impl PointPillars {
    /// Builds the variables under `p` (a tch nn::Path).
    ///
    /// Variables: `pfn/linear/weight`, `pfn/bn/*`, `block{i}/conv{j}/weight`,
    /// `block{i}/conv{j}/bn/*`, `up{i}/weight`, `up{i}/bn/*`. Sizes are taken as given
    /// ([`crate::config::ModelConfig::validate`] checks they are positive); a block always has
    /// at least its strided convolution.
    pub fn new(p: &nn::Path, cfg: &PillarsConfig, grid: BevGrid) -> Self {
        let pfn = p / "pfn";
        let init = Init::Kaiming {
            dist: nn::init::NormalOrUniform::Normal,
            fan: nn::init::FanInOut::FanIn,
            non_linearity: nn::init::NonLinearity::ReLU,
        };
        let pfn_weight = (&pfn / "linear").var("weight", &[cfg.pfn_channels, POINT_FEATURES], init);
        let pfn_bn = Norm::new(&pfn / "bn", cfg.pfn_channels);
        let mut blocks = Vec::with_capacity(3);
        let mut ups = Vec::with_capacity(3);
        let mut cin = cfg.pfn_channels;
        for (i, (&cout, &layers)) in cfg
            .block_channels
            .iter()
            .zip(cfg.block_layers.iter())
            .enumerate()
        {
            let bp = p / format!("block{i}");
            let block = (0..layers.max(1))
                .map(|j| {
                    let (c_in, stride) = if j == 0 { (cin, 2) } else { (cout, 1) };
                    ConvBnRelu::new(&(&bp / format!("conv{j}")), c_in, cout, stride)
                })
                .collect();
            blocks.push(block);
            // Block i is at 1/2^(i+1) of the grid; its branch goes back to 1/2.
            ups.push(UpBnRelu::new(
                &(p / format!("up{i}")),
                cout,
                cfg.up_channels,
                1 << i,
            ));
            cin = cout;
        }
        PointPillars {
            grid,
            intensity_scale: cfg.intensity_scale,
            pfn_channels: cfg.pfn_channels,
            up_channels: cfg.up_channels,
            pfn_weight,
            pfn_bn,
            blocks,
            ups,
        }
    }

    /// Channels of the output feature map (3 x the upsampling branches' channels).
    pub fn out_channels(&self) -> i64 {
        3 * self.up_channels
    }

    /// The grid the encoder was built for.
    pub fn grid(&self) -> BevGrid {
        self.grid
    }

    /// The device of the encoder's weights.
    pub fn device(&self) -> Device {
        self.pfn_weight.device()
    }

    /// `points`: one tensor per sample, each N_i x 4 float (x, y, z, intensity in the raw 0–255
    /// scale) in the base frame, on the module's device; N_i may be 0.
    /// Returns B x cfg.out_channels() x grid.rows x grid.cols.
    pub fn forward_t(&self, points: &[Tensor], train: bool) -> Result<Tensor, PillarsError> {
        let device = self.device();
        for (sample, t) in points.iter().enumerate() {
            check_points(sample, t)?;
            if t.device() != device {
                return Err(PillarsError::Device {
                    sample,
                    points: t.device(),
                    module: device,
                });
            }
        }
        let pillars = decorate_batch(points, &self.grid, self.intensity_scale)?;
        let canvas = self.scatter(&pillars, points.len() as i64, train)?;
        self.backbone(&canvas, train)
    }

    /// Pillar feature net and scatter: the pseudo-image B x pfn x rows x cols, 0 where no pillar.
    fn scatter(&self, pillars: &Pillars, batch: i64, train: bool) -> Result<Tensor, PillarsError> {
        let g = &self.grid;
        let kind = self.pfn_weight.kind();
        let canvas = Tensor::f_zeros(
            [batch * g.cells(), self.pfn_channels],
            (kind, self.device()),
        )?;
        let canvas = if pillars.point_count() == 0 {
            canvas
        } else {
            let x = pillars.features.f_to_kind(kind)?;
            let h = x.f_linear(&self.pfn_weight, None::<&Tensor>)?;
            let h = self.pfn_bn.forward_t(&h, train)?.f_relu()?;
            // After the ReLU every value is ≥ 0, so the initial 0 of the max changes nothing;
            // the lengths cover the sorted points exactly, so libtorch's check is skipped.
            let pooled = Tensor::f_segment_reduce(
                &h,
                "max",
                Some(&pillars.lengths),
                None::<&Tensor>,
                None::<&Tensor>,
                0,
                true,
                0.0,
            )?;
            canvas.f_index_copy(0, &pillars.cells, &pooled)?
        };
        Ok(canvas
            .f_view([batch, g.rows, g.cols, self.pfn_channels])?
            .f_permute([0, 3, 1, 2])?
            .f_contiguous()?)
    }

    /// The 2D backbone: blocks at 1/2, 1/4, 1/8, branches back to 1/2 (cropped top-left
    /// aligned), concatenation, bilinear x2 and crop to the grid (module docs, "Alignment").
    fn backbone(&self, canvas: &Tensor, train: bool) -> Result<Tensor, PillarsError> {
        let g = &self.grid;
        let (h2, w2) = (level_sizes(g.rows)[0], level_sizes(g.cols)[0]);
        let mut x = canvas.shallow_clone();
        let mut branches = Vec::with_capacity(self.blocks.len());
        for (block, up) in self.blocks.iter().zip(&self.ups) {
            for layer in block {
                x = layer.forward_t(&x, train)?;
            }
            let y = up.forward_t(&x, train)?;
            branches.push(y.f_narrow(2, 0, h2)?.f_narrow(3, 0, w2)?);
        }
        let fused = Tensor::f_cat(&branches, 1)?;
        let up = fused.f_upsample_bilinear2d([2 * h2, 2 * w2], false, None, None)?;
        Ok(up.f_narrow(2, 0, g.rows)?.f_narrow(3, 0, g.cols)?)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn level_sizes_match_libtorch_strided_convs() {
        assert_eq!(level_sizes(500), [250, 125, 63]);
        assert_eq!(level_sizes(128), [64, 32, 16]);
        assert_eq!(level_sizes(37), [19, 10, 5]);
        // The formula is what a 3x3 stride-2 padding-1 convolution actually gives.
        let w = Tensor::ones([1, 1, 3, 3], (Kind::Float, Device::Cpu));
        for n in [500, 37, 9, 1] {
            let mut x = Tensor::zeros([1, 1, n, 1], (Kind::Float, Device::Cpu));
            for want in level_sizes(n) {
                x = x.conv2d(&w, None::<&Tensor>, [2, 2], [1, 1], [1, 1], 1);
                assert_eq!(x.size()[2], want, "side {n}");
            }
        }
    }

    #[test]
    fn branches_cover_the_half_level() {
        // Transposed convs with kernel = stride give s · n_s ≥ n_2: cropping always suffices.
        for n in 1..600 {
            let [n2, n4, n8] = level_sizes(n);
            assert!(2 * n4 >= n2 && 4 * n8 >= n2 && 2 * n2 >= n, "side {n}");
        }
    }

    #[test]
    fn top_left_alignment_of_the_transposed_branch() {
        // Coarse pixel i of a stride-4 branch lands on fine pixels [4i, 4i + 4).
        let vs = nn::VarStore::new(Device::Cpu);
        let up = UpBnRelu::new(&vs.root(), 1, 1, 4);
        tch::no_grad(|| {
            let _ = up.weight.shallow_clone().fill_(1.0);
        });
        let x = Tensor::from_slice(&[0f32, 1., 0.]).view([1, 1, 1, 3]);
        let y = up.forward_t(&x, false).unwrap();
        let row = Vec::<f32>::try_from(y.select(2, 0).view([-1])).unwrap();
        // BN in eval with its initial statistics scales by 1/sqrt(1 + eps).
        let one = 1.0 / (1.0f32 + BN_EPS as f32).sqrt();
        let want: Vec<f32> = (0..12)
            .map(|j| if (4..8).contains(&j) { one } else { 0.0 })
            .collect();
        assert_eq!(row.len(), 12);
        for (a, b) in row.iter().zip(&want) {
            assert!((a - b).abs() < 1e-6, "{row:?}");
        }
    }
}
