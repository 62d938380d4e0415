//! BEV pooling, the "splat" of Lift-Splat-Shoot in the improved form of BEVFusion (paper
//! Section III-D, "Lifting"): feature points that fall into the same grid cell are summed
//! channel-wise into that cell; cells with no point stay 0.
//!
//! With a fixed calibration every point's cell is fixed, so [`BevPoolPlan`] computes the cell
//! ranks, sorts them once and stores the sort order and the intervals of equal rank (starts,
//! lengths). Pooling a batch then only gathers the features in that order, sums each interval
//! (`segment_reduce`, which has autograd: every point of an interval receives its cell's
//! gradient) and writes the sums into their cells. It is plain libtorch, so it runs (and gives
//! the same result) on CPU and CUDA.

use tch::{Device, Kind, Tensor};

/// Why a plan could not be built or applied.
#[derive(Debug, thiserror::Error)]
pub enum PoolError {
    /// A tensor argument has the wrong shape or element type.
    #[error("bev pool: {what} must be {expected}, got {kind:?} {shape:?}")]
    Shape {
        /// Which argument.
        what: &'static str,
        /// What it must be.
        expected: String,
        /// Its shape.
        shape: Vec<i64>,
        /// Its element type.
        kind: Kind,
    },
    /// The features hold another number of points than the plan was built for.
    #[error(
        "bev pool: features hold {got} points per sample but the plan was built for {expected}; rebuild the plan for this calibration"
    )]
    PointCount {
        /// Points the plan was built for.
        expected: i64,
        /// Points in the features.
        got: i64,
    },
    /// The grid has no cells or a non-positive resolution, or the height band is empty.
    #[error("bev pool: invalid grid {0}")]
    Grid(String),
    /// Features and plan are on different devices.
    #[error(
        "bev pool: features on {features:?}, plan on {plan:?}; move the plan with BevPoolPlan::to_device"
    )]
    Device {
        /// The features' device.
        features: Device,
        /// The plan's device.
        plan: Device,
    },
    /// libtorch reported an error.
    #[error("bev pool: libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// The robot-centric BEV grid the features are splatted into, in the project's layout
/// (ARCHITECTURE.md, "Grid layout"): rows along +y, columns along +x, row-major, the grid
/// centred on the frame's origin; points outside `[z_min, z_max)` are dropped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevGrid {
    /// Cells along y.
    pub rows: i64,
    /// Cells along x.
    pub cols: i64,
    /// Cell size, metres.
    pub resolution: f64,
    /// Lowest kept height (inclusive), metres.
    pub z_min: f64,
    /// Highest kept height (exclusive), metres.
    pub z_max: f64,
}

impl BevGrid {
    /// The paper's grid: 100 m x 100 m at 0.2 m (500 x 500 cells, Section III-D), with a
    /// generous height band of ±20 m, the range the elevation normalisation allows.
    pub fn paper() -> Self {
        BevGrid {
            rows: 500,
            cols: 500,
            resolution: 0.2,
            z_min: -20.0,
            z_max: 20.0,
        }
    }

    /// Number of cells.
    pub fn cells(&self) -> i64 {
        self.rows * self.cols
    }

    fn check(&self) -> Result<(), PoolError> {
        let ok = self.rows > 0
            && self.cols > 0
            && self.resolution.is_finite()
            && self.resolution > 0.0
            && self.z_min < self.z_max;
        if ok {
            Ok(())
        } else {
            Err(PoolError::Grid(format!("{self:?}")))
        }
    }

    /// Each point's cell rank `row · cols + col`, or −1 for points outside the grid (or NaN).
    ///
    /// `points` is N x 3 (x, y, z) in the grid's frame. The column is floor(x / res + cols / 2)
    /// (the row likewise from y): floor, not LSS's truncation toward zero, which would put points
    /// up to one cell beyond the lower edges into the first cells. Computed in f64.
    pub fn cell_ranks(&self, points: &Tensor) -> Result<Tensor, PoolError> {
        self.check()?;
        let size = points.size();
        if size.len() != 2 || size[1] != 3 || !points.is_floating_point() {
            return Err(shape_err("points", "a float N x 3 tensor", points));
        }
        let p = points.f_to_kind(Kind::Double)?;
        let col = (p.f_select(1, 0)? / self.resolution + self.cols as f64 / 2.0).f_floor()?;
        let row = (p.f_select(1, 1)? / self.resolution + self.rows as f64 / 2.0).f_floor()?;
        let z = p.f_select(1, 2)?;
        // Comparisons with NaN are false, so NaN points fail every test and are dropped.
        let inside = col
            .f_ge(0.0)?
            .f_logical_and(&col.f_lt(self.cols as f64)?)?
            .f_logical_and(&row.f_ge(0.0)?)?
            .f_logical_and(&row.f_lt(self.rows as f64)?)?
            .f_logical_and(&z.f_ge(self.z_min)?)?
            .f_logical_and(&z.f_lt(self.z_max)?)?;
        let rank = (row * self.cols as f64 + col).f_where_scalarother(&inside, -1.0)?;
        Ok(rank.f_to_kind(Kind::Int64)?)
    }
}

fn shape_err(what: &'static str, expected: &str, t: &Tensor) -> PoolError {
    PoolError::Shape {
        what,
        expected: expected.into(),
        shape: t.size(),
        kind: t.kind(),
    }
}

/// The precomputed splat for one calibration: which points are kept, their sort order by cell,
/// and the intervals of points sharing a cell.
#[derive(Debug)]
pub struct BevPoolPlan {
    /// Indices of the kept points, sorted by cell rank (stable), K.
    order: Tensor,
    /// First position (into `order`) of each interval, M.
    starts: Tensor,
    /// Number of points of each interval, M.
    lengths: Tensor,
    /// Cell rank of each interval, M, strictly increasing.
    cells: Tensor,
    /// Points per sample the plan was built for, N.
    points: i64,
    rows: i64,
    cols: i64,
}

impl BevPoolPlan {
    /// Builds the plan from each point's cell rank (`row · cols + col`, N, int64); ranks outside
    /// `[0, rows · cols)` (e.g. the −1 of [`BevGrid::cell_ranks`]) drop the point.
    pub fn from_ranks(ranks: &Tensor, rows: i64, cols: i64) -> Result<Self, PoolError> {
        if rows <= 0 || cols <= 0 {
            return Err(PoolError::Grid(format!("{rows} x {cols} cells")));
        }
        if ranks.dim() != 1 || ranks.kind() != Kind::Int64 {
            return Err(shape_err("ranks", "an int64 vector", ranks));
        }
        let points = ranks.size()[0];
        let kept = ranks.f_ge(0)?.f_logical_and(&ranks.f_lt(rows * cols)?)?;
        let kept_idx = kept.f_nonzero()?.f_view([-1])?;
        let kept_ranks = ranks.f_index_select(0, &kept_idx)?;
        // Stable, so points of one cell keep their input order and sums are reproducible.
        let (sorted, perm) = kept_ranks.f_sort_stable(true, 0, false)?;
        let order = kept_idx.f_index_select(0, &perm)?;
        let k = sorted.size()[0];
        let device = ranks.device();
        let (starts, lengths, cells) = if k == 0 {
            let empty = Tensor::f_zeros([0], (Kind::Int64, device))?;
            (empty.shallow_clone(), empty.shallow_clone(), empty)
        } else {
            // An interval starts at 0 and wherever the rank changes (BEVFusion's `kept` mask).
            let change =
                sorted
                    .f_narrow(0, 1, k - 1)?
                    .f_ne_tensor(&sorted.f_narrow(0, 0, k - 1)?)?;
            let first = Tensor::f_ones([1], (Kind::Bool, device))?;
            let is_start = Tensor::f_cat(&[first, change], 0)?;
            let starts = is_start.f_nonzero()?.f_view([-1])?;
            let ends = Tensor::f_cat(
                &[
                    starts.f_narrow(0, 1, starts.size()[0] - 1)?,
                    Tensor::f_full([1], k, (Kind::Int64, device))?,
                ],
                0,
            )?;
            let lengths = ends.f_sub(&starts)?;
            let cells = sorted.f_index_select(0, &starts)?;
            (starts, lengths, cells)
        };
        Ok(BevPoolPlan {
            order,
            starts,
            lengths,
            cells,
            points,
            rows,
            cols,
        })
    }

    /// Builds the plan for feature points N x 3 in the grid's frame (see [`BevGrid::cell_ranks`]).
    pub fn from_points(points: &Tensor, grid: &BevGrid) -> Result<Self, PoolError> {
        let ranks = grid.cell_ranks(points)?;
        Self::from_ranks(&ranks, grid.rows, grid.cols)
    }

    /// The cell rank of each of the N points the plan was built for (−1 for a dropped point):
    /// [`BevPoolPlan::from_ranks`] rebuilds exactly this plan from it, so a plan can be stored
    /// as one vector and rebuilt without trusting stored intervals.
    pub fn cell_ranks(&self) -> Result<Tensor, PoolError> {
        let device = self.order.device();
        let ranks = Tensor::f_full([self.points], -1, (Kind::Int64, device))?;
        let per_point =
            self.cells
                .f_repeat_interleave_self_tensor(&self.lengths, 0, self.order.size()[0])?;
        Ok(ranks.f_index_put(&[Some(&self.order)], &per_point, false)?)
    }

    /// The same plan on another device.
    pub fn to_device(&self, device: Device) -> Result<Self, PoolError> {
        Ok(BevPoolPlan {
            order: self.order.f_to_device(device)?,
            starts: self.starts.f_to_device(device)?,
            lengths: self.lengths.f_to_device(device)?,
            cells: self.cells.f_to_device(device)?,
            points: self.points,
            rows: self.rows,
            cols: self.cols,
        })
    }

    /// The same plan sharing its index tensors (a cheap copy for a cache).
    pub fn shallow_clone(&self) -> Self {
        BevPoolPlan {
            order: self.order.shallow_clone(),
            starts: self.starts.shallow_clone(),
            lengths: self.lengths.shallow_clone(),
            cells: self.cells.shallow_clone(),
            points: self.points,
            rows: self.rows,
            cols: self.cols,
        }
    }

    /// The device the plan's index tensors live on.
    pub fn device(&self) -> Device {
        self.order.device()
    }

    /// Points per sample the plan expects.
    pub fn points(&self) -> i64 {
        self.points
    }

    /// Points that land in the grid.
    pub fn kept_points(&self) -> i64 {
        self.order.size()[0]
    }

    /// Occupied cells (intervals).
    pub fn occupied_cells(&self) -> i64 {
        self.cells.size()[0]
    }

    /// Kept point indices in cell order.
    pub fn order(&self) -> &Tensor {
        &self.order
    }

    /// Interval starts (positions in [`Self::order`]).
    pub fn starts(&self) -> &Tensor {
        &self.starts
    }

    /// Interval lengths.
    pub fn lengths(&self) -> &Tensor {
        &self.lengths
    }

    /// Cell rank of each interval.
    pub fn cells(&self) -> &Tensor {
        &self.cells
    }

    /// Sums features B x N x C into the grid, B x C x rows x cols (differentiable).
    pub fn pool(&self, features: &Tensor) -> Result<Tensor, PoolError> {
        let size = features.size();
        if size.len() != 3 || !features.is_floating_point() {
            return Err(shape_err("features", "a float B x N x C tensor", features));
        }
        let (b, n, c) = (size[0], size[1], size[2]);
        if n != self.points {
            return Err(PoolError::PointCount {
                expected: self.points,
                got: n,
            });
        }
        if features.device() != self.device() {
            return Err(PoolError::Device {
                features: features.device(),
                plan: self.device(),
            });
        }
        let cells = self.rows * self.cols;
        let out = Tensor::f_zeros([b * c, cells], (features.kind(), features.device()))?;
        if self.kept_points() == 0 {
            return Ok(out.f_view([b, c, self.rows, self.cols])?);
        }
        // Points first, so one gather and one segment sum serve the whole batch: N x (B·C).
        let x = features.f_permute([1, 0, 2])?.f_reshape([n, b * c])?;
        let sorted = x.f_index_select(0, &self.order)?;
        // The plan guarantees the lengths cover `sorted` exactly, so libtorch's check (a device
        // sync on CUDA) is skipped.
        let sums = Tensor::f_segment_reduce(
            &sorted,
            "sum",
            Some(&self.lengths),
            None::<&Tensor>,
            None::<&Tensor>,
            0,
            true,
            0.0,
        )?;
        // M x (B·C) → (B·C) x M, written into the occupied cells; the result is already in
        // B x C x rows x cols order.
        let out = out.f_index_copy(1, &self.cells, &sums.f_transpose(0, 1)?)?;
        Ok(out.f_view([b, c, self.rows, self.cols])?)
    }
}

/// The plain scatter-add splat, the reference [`BevPoolPlan::pool`] is tested against:
/// features B x N x C, ranks N (outside `[0, rows · cols)` dropped) → B x C x rows x cols.
pub fn scatter_add_reference(
    features: &Tensor,
    ranks: &Tensor,
    rows: i64,
    cols: i64,
) -> Result<Tensor, PoolError> {
    let size = features.size();
    if size.len() != 3 {
        return Err(shape_err("features", "a float B x N x C tensor", features));
    }
    let (b, c) = (size[0], size[2]);
    let kept = ranks.f_ge(0)?.f_logical_and(&ranks.f_lt(rows * cols)?)?;
    let idx = kept.f_nonzero()?.f_view([-1])?;
    let x = features.f_index_select(1, &idx)?;
    let r = ranks.f_index_select(0, &idx)?;
    let out = Tensor::f_zeros([b, rows * cols, c], (features.kind(), features.device()))?
        .f_index_add(1, &r, &x)?;
    Ok(out.f_permute([0, 2, 1])?.f_reshape([b, c, rows, cols])?)
}
