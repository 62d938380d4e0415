//! The shared traversability risk definition (paper Section III-B, X-Racer's "Traversability
//! Assessment", after Fan et al. 2021): geometric risks (slope, curvature, roughness, positive and
//! negative steps) from an elevation layer plus semantic risks (hard and soft obstacles), combined
//! per cell and reduced to a *wheel risk* with CVaR over the wheel footprint.
//!
//! Both the simulator's ground truth and X-Racer use these functions, so a difference between the
//! two maps is a perception error, never a difference of risk models.
//!
//! # Definition
//!
//! For every cell with a known elevation (NaN = unknown stays NaN in every output):
//!
//! * a plane `z = a·x + b·y + c` is fitted by least squares to the known heights in the square
//!   window of half-width `normal_radius_m`;
//!   * **slope** = `acos(n_z)` of the plane normal `n ∝ (−a, −b, 1)`, i.e. `atan(√(a² + b²))`;
//!   * **roughness** = standard deviation of the window's residuals to the plane;
//!   * **curvature** = `max(|∂²h/∂x²|, |∂²h/∂y²|)` of the plane-smoothed height `c`, by central
//!     differences at the window half-width (1/m);
//! * **positive step** = `max(h̃) − h̃(cell)` and **negative step** = `h̃(cell) − min(h̃)` over the
//!   window of half-width `step_radius_m`, i.e. the window's `max − min` split by sign relative to
//!   the cell, where `h̃` is the height de-trended by the cell's fitted plane: a uniform slope is
//!   accounted for once, by the slope risk, instead of also reading as a step of
//!   `tan(slope)·radius` (which made every 15° hillside a hazard);
//! * each geometric value maps to a risk `value / critical`, clamped to `[0, 1]`;
//! * **semantic risk** = `1 − (1 − p_hard·r_hard)(1 − p_soft·r_soft)` from the per-cell hard and
//!   soft obstacle probabilities;
//! * the **combined** cell risk treats the components as independent failure probabilities:
//!   `r = 1 − Π_k (1 − r_k)`; any critical component alone gives 1, all-zero gives 0;
//! * the **wheel risk** is the CVaR at level α of the combined risks over the wheel footprint (the
//!   square window of half-width `footprint_radius_m`), with the footprint's risk distribution
//!   approximated by a Gaussian of the samples' mean μ and standard deviation σ:
//!   `CVaR_α = μ + σ · φ(Φ⁻¹(α)) / (1 − α)` (α = 0.95 → μ + 2.0627σ), clamped to `[0, 1]`.
//!
//! The Gaussian form is used instead of the empirical CVaR because with a footprint of 3 x 3 cells
//! and α = 0.95 the empirical tail holds less than one sample, which makes the empirical CVaR a
//! plain max filter; the Gaussian form keeps the risk graded with the fraction of risky cells under
//! the wheel (one fatal cell of nine gives 0.76) and costs O(1) per cell from window moments.
//! [`cvar_empirical`] is provided for evaluation and tests.
//!
//! A cell is a hazard when its wheel risk reaches `fatal_risk` (the paper's *fatal risk value*,
//! Section IV).
//!
//! Cost: every window sum is computed separably and directly (no running or prefix sums, so the
//! precision does not depend on the map size), in bands of rows spread over rayon's thread pool;
//! the result does not depend on the number of threads, and a test holds it bit for bit to the
//! straightforward serial form. On the project's 2-core x86-64 VM with no other load, a 500 x 500
//! map takes about 18 ms on one core and 14 ms wall on two (medians of the `risk::compute` rows
//! of the `gridmap` bench; the serial form took 45-65 ms on one core in the same minutes). About
//! 70 % of it is the first pass: the plane fit (one `atan` per cell) and the step window (25
//! cells per cell at the default radii).

use rayon::prelude::*;

use crate::grid::{GridError, GridMap, LayerKind};

/// Errors from the risk computation.
#[derive(Debug, thiserror::Error)]
pub enum RiskError {
    /// A configuration value is out of range.
    #[error("invalid risk configuration: {0}")]
    InvalidConfig(String),
    /// An input slice does not hold `rows * cols` values.
    #[error("risk input `{name}` has {got} values but the {rows}x{cols} grid needs {}", rows * cols)]
    Length {
        /// Which input.
        name: &'static str,
        /// Rows.
        rows: usize,
        /// Columns.
        cols: usize,
        /// Values supplied.
        got: usize,
    },
    /// The resolution is not a finite positive cell size.
    #[error("resolution {0} m: it must be a finite positive cell size")]
    Resolution(f64),
    /// A layer lookup or insertion on a grid map failed.
    #[error(transparent)]
    Grid(#[from] GridError),
}

/// Critical values and windows of the risk model; defaults suit a side-by-side vehicle on a
/// 0.2 m grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RiskConfig {
    /// Slope at which the slope risk reaches 1, radians (default 30°).
    pub critical_slope_rad: f64,
    /// Curvature at which the curvature risk reaches 1, 1/m (default 2.0).
    pub critical_curvature: f64,
    /// Roughness (residual std) at which the roughness risk reaches 1, metres (default 0.1).
    pub critical_roughness_m: f64,
    /// Positive step at which the step risk reaches 1, metres (default 0.3).
    pub critical_step_m: f64,
    /// Negative step (drop) at which the negative-step risk reaches 1, metres (default 0.3).
    pub critical_negative_step_m: f64,
    /// Half-width of the plane-fit window for slope, roughness and curvature, metres (default 0.4).
    pub normal_radius_m: f64,
    /// Half-width of the step window, metres (default 0.4).
    pub step_radius_m: f64,
    /// Half-width of the wheel footprint the CVaR is taken over, metres (default 0.25).
    pub footprint_radius_m: f64,
    /// Risk of a cell that certainly holds a hard obstacle (default 1.0).
    pub hard_obstacle_risk: f64,
    /// Risk of a cell that certainly holds a soft obstacle such as a bush (default 0.35).
    pub soft_obstacle_risk: f64,
    /// CVaR confidence level α in `[0, 1)` (default 0.95).
    pub cvar_alpha: f64,
    /// Wheel risk at or above which a cell is a hazard (default 0.7: a 21° slope, or one fatal cell
    /// in a 3 x 3 footprint, which gives 0.76).
    pub fatal_risk: f64,
}

impl Default for RiskConfig {
    fn default() -> Self {
        Self {
            critical_slope_rad: 30f64.to_radians(),
            critical_curvature: 2.0,
            critical_roughness_m: 0.1,
            critical_step_m: 0.3,
            critical_negative_step_m: 0.3,
            normal_radius_m: 0.4,
            step_radius_m: 0.4,
            footprint_radius_m: 0.25,
            hard_obstacle_risk: 1.0,
            soft_obstacle_risk: 0.35,
            cvar_alpha: 0.95,
            fatal_risk: 0.7,
        }
    }
}

impl RiskConfig {
    /// Checks every value's range.
    pub fn validate(&self) -> Result<(), RiskError> {
        let positive = [
            ("critical_slope_rad", self.critical_slope_rad),
            ("critical_curvature", self.critical_curvature),
            ("critical_roughness_m", self.critical_roughness_m),
            ("critical_step_m", self.critical_step_m),
            ("critical_negative_step_m", self.critical_negative_step_m),
            ("normal_radius_m", self.normal_radius_m),
            ("step_radius_m", self.step_radius_m),
            ("footprint_radius_m", self.footprint_radius_m),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(RiskError::InvalidConfig(format!(
                    "{name} = {v}: it must be finite and positive"
                )));
            }
        }
        let unit = [
            ("hard_obstacle_risk", self.hard_obstacle_risk),
            ("soft_obstacle_risk", self.soft_obstacle_risk),
            ("fatal_risk", self.fatal_risk),
        ];
        for (name, v) in unit {
            if !(0.0..=1.0).contains(&v) {
                return Err(RiskError::InvalidConfig(format!(
                    "{name} = {v}: it must lie in [0, 1]"
                )));
            }
        }
        if !(0.0..1.0).contains(&self.cvar_alpha) {
            return Err(RiskError::InvalidConfig(format!(
                "cvar_alpha = {}: it must lie in [0, 1)",
                self.cvar_alpha
            )));
        }
        Ok(())
    }
}

/// Per-cell risk layers, row-major, all in `[0, 1]` (NaN where the elevation is unknown).
#[derive(Debug, Clone, PartialEq)]
pub struct RiskLayers {
    /// Rows of the grid.
    pub rows: usize,
    /// Columns of the grid.
    pub cols: usize,
    /// Slope risk.
    pub slope: Vec<f32>,
    /// Curvature risk.
    pub curvature: Vec<f32>,
    /// Roughness risk.
    pub roughness: Vec<f32>,
    /// Positive-step risk.
    pub step: Vec<f32>,
    /// Negative-step (drop) risk.
    pub negative_step: Vec<f32>,
    /// Semantic (hard and soft obstacle) risk.
    pub semantic: Vec<f32>,
    /// Combined per-cell risk `1 − Π(1 − r_k)`.
    pub combined: Vec<f32>,
    /// CVaR wheel risk over the footprint: the traversability (0 safe, 1 untraversable).
    pub wheel: Vec<f32>,
}

impl RiskLayers {
    /// Cells whose wheel risk reaches `fatal_risk` (unknown cells are not hazards).
    pub fn hazard_mask(&self, fatal_risk: f64) -> Vec<bool> {
        self.wheel
            .iter()
            .map(|&w| f64::from(w) >= fatal_risk)
            .collect()
    }

    /// Adds the layers to `map` as `{prefix}` (wheel risk) and `{prefix}_slope`,
    /// `{prefix}_curvature`, `{prefix}_roughness`, `{prefix}_step`, `{prefix}_negative_step`,
    /// `{prefix}_semantic`, `{prefix}_combined`.
    pub fn add_to_map(self, map: &mut GridMap, prefix: &str) -> Result<(), RiskError> {
        let layers = [
            (String::new(), self.wheel),
            ("_slope".to_string(), self.slope),
            ("_curvature".to_string(), self.curvature),
            ("_roughness".to_string(), self.roughness),
            ("_step".to_string(), self.step),
            ("_negative_step".to_string(), self.negative_step),
            ("_semantic".to_string(), self.semantic),
            ("_combined".to_string(), self.combined),
        ];
        for (suffix, data) in layers {
            map.add_layer_data(&format!("{prefix}{suffix}"), LayerKind::Scalar, data)?;
        }
        Ok(())
    }
}

/// Standard normal density φ(x).
fn normal_pdf(x: f64) -> f64 {
    (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt()
}

/// Standard normal CDF Φ(x) by a continued-fraction-free series/asymptotic split, accurate to
/// about 1e-12 over the range CVaR needs.
fn normal_cdf(x: f64) -> f64 {
    // Φ(x) = ½·erfc(−x/√2); erfc by the Taylor series of erf for small |x| and by Laplace's
    // continued fraction for the tails, where the series loses precision.
    let z = x / std::f64::consts::SQRT_2;
    if z.abs() < 3.0 {
        // erf(z) = 2/√π Σ (−1)^n z^(2n+1) / (n! (2n+1))
        let mut term = z;
        let mut sum = z;
        let z2 = z * z;
        for n in 1..200 {
            term *= -z2 / n as f64;
            let add = term / (2 * n + 1) as f64;
            sum += add;
            if add.abs() < 1e-17 {
                break;
            }
        }
        0.5 * (1.0 + sum * 2.0 / std::f64::consts::PI.sqrt())
    } else {
        // erfc(|z|) = exp(−z²)/√π · 1/(|z| + (1/2)/(|z| + 1/(|z| + (3/2)/(|z| + …))))
        let a = z.abs();
        let mut frac = a;
        for k in (1..60).rev() {
            frac = a + (k as f64 * 0.5) / frac;
        }
        let erfc = (-a * a).exp() / (std::f64::consts::PI.sqrt() * frac);
        if z > 0.0 {
            1.0 - 0.5 * erfc
        } else {
            0.5 * erfc
        }
    }
}

/// Standard normal quantile Φ⁻¹(p) for `p` in (0, 1), by bisection on [`normal_cdf`] (called once
/// per map, so speed does not matter).
fn normal_quantile(p: f64) -> f64 {
    let (mut lo, mut hi) = (-40.0f64, 40.0f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if normal_cdf(mid) < p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The factor `φ(Φ⁻¹(α)) / (1 − α)` of the Gaussian CVaR (2.0627 at α = 0.95).
pub fn cvar_factor(alpha: f64) -> f64 {
    if alpha <= 0.0 {
        return 0.0;
    }
    normal_pdf(normal_quantile(alpha)) / (1.0 - alpha)
}

/// CVaR at level α of a Gaussian `N(mean, std²)`: `mean + std·φ(Φ⁻¹(α))/(1 − α)`.
pub fn cvar_gaussian(mean: f64, std: f64, alpha: f64) -> f64 {
    mean + std * cvar_factor(alpha)
}

/// Empirical CVaR at level α of equally weighted samples: the mean of the worst `1 − α` of the
/// probability mass (fractional samples weighted), `NaN` for no samples. Non-finite samples are
/// ignored.
pub fn cvar_empirical(samples: &[f64], alpha: f64) -> f64 {
    let mut s: Vec<f64> = samples.iter().copied().filter(|v| v.is_finite()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(|a, b| b.total_cmp(a));
    let tail = (1.0 - alpha.clamp(0.0, 1.0)) * s.len() as f64;
    if tail <= 0.0 {
        return s[0];
    }
    // Walk the worst samples, each carrying mass 1, until the tail mass is used up.
    let mut left = tail;
    let mut acc = 0.0;
    for v in &s {
        let w = left.min(1.0);
        acc += w * v;
        left -= w;
        if left <= 0.0 {
            break;
        }
    }
    acc / tail
}

/// Window half-width in cells for a radius in metres (at least one cell).
fn half_width(radius_m: f64, resolution: f64) -> usize {
    ((radius_m / resolution).round() as usize).max(1)
}

fn check_len(name: &'static str, got: usize, rows: usize, cols: usize) -> Result<(), RiskError> {
    if got != rows * cols {
        return Err(RiskError::Length {
            name,
            rows,
            cols,
            got,
        });
    }
    Ok(())
}

#[inline]
fn to_risk(value: f64, critical: f64) -> f32 {
    (value / critical).clamp(0.0, 1.0) as f32
}

/// Rows per parallel task: about eight tasks per thread (load balance on a shared machine), and
/// at least 16 rows so that the halo rows a task recomputes stay a small share of its work.
fn band_rows(rows: usize) -> usize {
    rows.div_ceil(8 * rayon::current_num_threads()).max(16)
}

/// `n` zeros, written by the pool's threads rather than zeroed by the calling thread (every value
/// is overwritten; this only spreads the first touch of the pages).
fn zeroed<T: Default + Send>(n: usize) -> Vec<T> {
    (0..n).into_par_iter().map(|_| T::default()).collect()
}

/// Makes `v` hold `n` values, keeping its storage when it already does (every value is
/// overwritten by the caller, so the old contents do not matter).
fn reuse<T: Default + Send>(v: &mut Vec<T>, n: usize) {
    if v.len() != n {
        *v = zeroed(n);
    }
}

/// Splits `buf` into `N` consecutive planes of `len` values (`buf` holds at least `N · len`).
fn planes<const N: usize>(buf: &mut [f64], len: usize) -> [&mut [f64]; N] {
    let mut rest = buf;
    std::array::from_fn(|_| {
        let (plane, tail) = std::mem::take(&mut rest).split_at_mut(len);
        rest = tail;
        plane
    })
}

/// Rows `first ..= last` of the heights relative to `z0` (NaN = unknown), each row padded by
/// `pad` NaN cells on both sides so that every window is a plain slice and unknown cells drop out
/// by arithmetic. Indexed by grid row; `rows` is the whole grid's.
struct Padded {
    z: Vec<f64>,
    rows: usize,
    cols: usize,
    pad: usize,
    first: usize,
}

impl Padded {
    /// Rows `first ..= last` of the `rows` x `cols` elevation layer, in `buf` (a buffer reused
    /// from band to band).
    fn new(
        mut buf: Vec<f64>,
        elevation: &[f32],
        (rows, cols): (usize, usize),
        (first, last): (usize, usize),
        pad: usize,
        z0: f64,
    ) -> Self {
        let width = cols + 2 * pad;
        buf.clear();
        buf.resize((last + 1 - first) * width, f64::NAN);
        for (zr, er) in buf
            .chunks_exact_mut(width)
            .zip(elevation[first * cols..(last + 1) * cols].chunks_exact(cols))
        {
            for (d, &v) in zr[pad..pad + cols].iter_mut().zip(er) {
                *d = if v.is_finite() {
                    f64::from(v) - z0
                } else {
                    f64::NAN
                };
            }
        }
        Self {
            z: buf,
            rows,
            cols,
            pad,
            first,
        }
    }

    /// Values per padded row.
    #[inline]
    fn width(&self) -> usize {
        self.cols + 2 * self.pad
    }

    /// Grid row `r` from column `−off` on (`off` ≤ `pad`).
    #[inline]
    fn row_from(&self, r: usize, off: usize) -> &[f64] {
        let width = self.width();
        let r = r - self.first;
        &self.z[r * width + self.pad - off..(r + 1) * width]
    }
}

/// Runs `block::<L>(c0)` over the columns in blocks of `L` (accumulators that stay in registers)
/// and `block::<1>` over the remainder; both do the same arithmetic per cell.
macro_rules! by_blocks {
    ($cols:expr, $l:literal, |$c0:ident, $lanes:ident| $body:block) => {{
        let cols = $cols;
        let mut $c0 = 0;
        while $c0 + $l <= cols {
            const $lanes: usize = $l;
            $body
            $c0 += $l;
        }
        while $c0 < cols {
            const $lanes: usize = 1;
            $body
            $c0 += 1;
        }
    }};
}

/// Horizontal window sums of one padded row for the `L` cells from column `c0`, over the window
/// of half-width `k`: count, Σx, Σx², Σz, Σxz, Σz² (x in cells from the window centre). An
/// unknown cell adds zeros, which leaves every sum bit for bit as if it were skipped (a sum that
/// starts at +0 never becomes −0).
#[inline(always)]
#[allow(clippy::needless_range_loop)] // Lane loops over fixed-size arrays vectorize best.
fn moments_block<const L: usize>(src: &[f64], c0: usize, k: usize) -> [[f64; L]; 6] {
    let mut m = [[0.0f64; L]; 6];
    // x runs over the integers −k ..= k (exact, as `cc − c` of the column indices).
    let mut x = -(k as f64);
    for s in src[c0..c0 + 2 * k + L].windows(L) {
        let xx = x * x;
        for l in 0..L {
            let (w, v) = if s[l].is_nan() {
                (0.0, 0.0)
            } else {
                (1.0, s[l])
            };
            m[0][l] += w;
            m[1][l] += w * x;
            m[2][l] += w * xx;
            m[3][l] += v;
            m[4][l] += x * v;
            m[5][l] += v * v;
        }
        x += 1.0;
    }
    m
}

/// The sums of [`moments_block`] for the whole row `r`, into six planes of `cols` values.
fn row_moments(zp: &Padded, r: usize, k: usize, out: &mut [f64]) {
    let cols = zp.cols;
    let src = zp.row_from(r, k);
    by_blocks!(cols, 2, |c0, L| {
        let m = moments_block::<L>(src, c0, k);
        for (q, m) in m.iter().enumerate() {
            out[q * cols + c0..q * cols + c0 + L].copy_from_slice(m);
        }
    });
}

/// The sums of the plane fit that depend only on which cells are known, `[cnt, Σx, Σy, Σxx, Σyy,
/// Σxy]` over the window of half-width `k` around `(r, c)` of a `rows` x `cols` grid, summed in
/// the order of the separable passes (exact small integers in any case).
fn mask_sums(
    (rows, cols): (usize, usize),
    (r, c): (usize, usize),
    k: usize,
    known: impl Fn(usize, usize) -> bool,
) -> [f64; 6] {
    let mut s = [0.0f64; 6];
    for rr in r.saturating_sub(k)..=(r + k).min(rows - 1) {
        let y = rr as f64 - r as f64;
        let mut m = [0.0f64; 3];
        for cc in c.saturating_sub(k)..=(c + k).min(cols - 1) {
            if known(rr, cc) {
                let x = cc as f64 - c as f64;
                m[0] += 1.0;
                m[1] += x;
                m[2] += x * x;
            }
        }
        s[0] += m[0];
        s[1] += m[1];
        s[2] += y * m[0];
        s[3] += m[2];
        s[4] += y * y * m[0];
        s[5] += y * m[1];
    }
    s
}

/// Max and min of the de-trended heights `z − z_c − a·dx − b·dy` over the step window of
/// half-width `ks` for the `L` cells of row `r` from column `c0` (`zc`, `a`, `b`: the row's
/// heights and plane gradients). An unknown height gives a NaN residual, which no comparison
/// picks; the max and min do not depend on the order.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // Lane loops over fixed-size arrays vectorize best.
fn step_extremes<const L: usize>(
    zp: &Padded,
    (r, c0): (usize, usize),
    ks: usize,
    zc: &[f64],
    a: &[f64],
    b: &[f64],
) -> ([f64; L], [f64; L]) {
    let zc: [f64; L] = std::array::from_fn(|l| zc[c0 + l]);
    let a: [f64; L] = std::array::from_fn(|l| a[c0 + l]);
    let b: [f64; L] = std::array::from_fn(|l| b[c0 + l]);
    let (mut hi, mut lo) = ([0.0f64; L], [0.0f64; L]);
    let (first, last) = (r.saturating_sub(ks), (r + ks).min(zp.rows - 1));
    let width = zp.width();
    // Start of the window's first row and column in the padded rows.
    let start = (first - zp.first) * width + zp.pad + c0 - ks;
    // dx and dy run over the integers −ks ..= ks (exact, as the differences of the indices).
    let mut dx = -(ks as f64);
    for j in 0..=2 * ks {
        let adx: [f64; L] = std::array::from_fn(|l| a[l] * dx);
        let mut dy = first as f64 - r as f64;
        for i in 0..=last - first {
            let s = &zp.z[start + i * width + j..start + i * width + j + L];
            for l in 0..L {
                let res = s[l] - zc[l] - adx[l] - b[l] * dy;
                hi[l] = if res > hi[l] { res } else { hi[l] };
                lo[l] = if res < lo[l] { res } else { lo[l] };
            }
            dy += 1.0;
        }
        dx += 1.0;
    }
    (hi, lo)
}

/// Output of the first pass.
#[derive(Debug, Clone, Default)]
struct PlaneFit {
    slope: Vec<f32>,
    roughness: Vec<f32>,
    /// Plane-smoothed height `c` (NaN where unknown).
    smooth: Vec<f64>,
    step: Vec<f32>,
    negative_step: Vec<f32>,
}

/// Least-squares plane fit in the window of half-width `k` around every known cell (slope and
/// roughness risks, the smoothed height) and the steps over the window of half-width `ks` of the
/// heights de-trended by the cell's plane.
#[allow(clippy::needless_range_loop)] // Plain index loops over equal-length rows vectorize.
fn plane_fit(
    elevation: &[f32],
    (rows, cols): (usize, usize),
    (k, ks): (usize, usize),
    resolution: f64,
    cfg: &RiskConfig,
    out: &mut PlaneFit,
) {
    let n = rows * cols;
    // Heights relative to one known value keep the squared moments small.
    let z0 = elevation
        .iter()
        .copied()
        .find(|v| v.is_finite())
        .map_or(0.0, f64::from);
    let pad = k.max(ks);
    reuse(&mut out.slope, n);
    reuse(&mut out.roughness, n);
    reuse(&mut out.smooth, n);
    reuse(&mut out.step, n);
    reuse(&mut out.negative_step, n);
    // The mask sums of a window with every cell known, as `mask_sums` gives them.
    let side = 2 * k + 1;
    let full = mask_sums((side, side), (k, k), k, |_, _| true);
    let band = band_rows(rows);
    let chunk = band * cols;
    let plane = 6 * cols;
    (
        out.slope.par_chunks_mut(chunk),
        out.roughness.par_chunks_mut(chunk),
        out.smooth.par_chunks_mut(chunk),
        out.step.par_chunks_mut(chunk),
        out.negative_step.par_chunks_mut(chunk),
    )
        .into_par_iter()
        .enumerate()
        .for_each_init(
            // Scratch reused from band to band: the padded heights, the ring of the horizontal
            // sums of rows r − k ..= r + k (row `rr` in slot rr % side), the current row's window
            // sums and plane fit (one plane of `cols` values each).
            || {
                let ring = vec![0.0f64; side * plane];
                let (sums, fit) = (vec![0.0f64; 10 * cols], vec![0.0f64; 5 * cols]);
                (Vec::new(), ring, Vec::with_capacity(side), sums, fit)
            },
            |(heights, ring, taps, sums, fit),
             (bi, (slope, roughness, smooth, step, negative_step))| {
                let r0 = bi * band;
                let r1 = r0 + slope.len() / cols - 1;
                // The band's heights and those of the rows its windows reach.
                let zp = Padded::new(
                    std::mem::take(heights),
                    elevation,
                    (rows, cols),
                    (r0.saturating_sub(pad), (r1 + pad).min(rows - 1)),
                    pad,
                    z0,
                );
                let mut next = r0.saturating_sub(k);
                for lr in 0..slope.len() / cols {
                    let r = r0 + lr;
                    let last = (r + k).min(rows - 1);
                    while next <= last {
                        let slot = next % side;
                        row_moments(&zp, next, k, &mut ring[slot * plane..(slot + 1) * plane]);
                        next += 1;
                    }
                    taps.clear();
                    taps.extend(
                        (r.saturating_sub(k)..=last)
                            .map(|rr| (rr as f64 - r as f64, (rr % side) * plane)),
                    );
                    let zc = &zp.row_from(r, 0)[..cols];
                    let [cnt, sx, sy, sxx, syy, sxy, sz, sxz, syz, szz] = planes(sums, cols);
                    // Vertical sums, tap by tap in row order.
                    cnt.fill(0.0);
                    sz.fill(0.0);
                    sxz.fill(0.0);
                    syz.fill(0.0);
                    szz.fill(0.0);
                    for &(y, base) in taps.iter() {
                        let m = |q: usize| &ring[base + q * cols..base + (q + 1) * cols];
                        let (m0, m3, m4, m5) = (m(0), m(3), m(4), m(5));
                        for c in 0..cols {
                            cnt[c] += m0[c];
                            sz[c] += m3[c];
                            sxz[c] += m4[c];
                            syz[c] += y * m3[c];
                            szz[c] += m5[c];
                        }
                    }
                    // The sums that depend only on which cells are known: those of a full
                    // window, unless a cell of the window is unknown or off the grid (then fewer
                    // cells count and they are summed like the others, tap by tap).
                    for c in 0..cols {
                        let m = if cnt[c] == full[0] {
                            full
                        } else if zc[c].is_nan() {
                            continue;
                        } else {
                            let mut m = [cnt[c], 0.0, 0.0, 0.0, 0.0, 0.0];
                            for &(y, base) in taps.iter() {
                                let at = |q: usize| ring[base + q * cols + c];
                                let (m0, m1, m2) = (at(0), at(1), at(2));
                                m[1] += m1;
                                m[2] += y * m0;
                                m[3] += m2;
                                m[4] += y * y * m0;
                                m[5] += y * m1;
                            }
                            m
                        };
                        sx[c] = m[1];
                        sy[c] = m[2];
                        sxx[c] = m[3];
                        syy[c] = m[4];
                        sxy[c] = m[5];
                    }
                    let [fa, fb, fh, fgrad, fstd] = planes(fit, cols);
                    // Normal equations of z = a·x + b·y + c, solved by Cramer's rule (a flat plane
                    // at the mean height where they are degenerate); branch-free, so it
                    // vectorizes.
                    for c in 0..cols {
                        let (cnt, sx, sy, sxx, syy) = (cnt[c], sx[c], sy[c], sxx[c], syy[c]);
                        let (sxy, sz, sxz, syz, szz) = (sxy[c], sz[c], sxz[c], syz[c], szz[c]);
                        let det = sxx * (syy * cnt - sy * sy) - sxy * (sxy * cnt - sy * sx)
                            + sx * (sxy * sy - syy * sx);
                        let da = sxz * (syy * cnt - sy * sy) - sxy * (syz * cnt - sy * sz)
                            + sx * (syz * sy - syy * sz);
                        let db = sxx * (syz * cnt - sz * sy) - sxz * (sxy * cnt - sy * sx)
                            + sx * (sxy * sz - syz * sx);
                        let dc = sxx * (syy * sz - sy * syz) - sxy * (sxy * sz - sy * sxz)
                            + sxz * (sxy * sy - syy * sx);
                        let ok = cnt >= 3.0 && det.abs() > 1e-9;
                        let a = if ok { da / det } else { 0.0 };
                        let b = if ok { db / det } else { 0.0 };
                        let h = if ok { dc / det } else { sz / cnt.max(1.0) };
                        let sse = (szz - a * sxz - b * syz - h * sz).max(0.0);
                        fa[c] = a;
                        fb[c] = b;
                        fh[c] = h;
                        fgrad[c] = (a * a + b * b).sqrt() / resolution;
                        fstd[c] = (sse / cnt.max(1.0)).sqrt();
                    }
                    let row = lr * cols..(lr + 1) * cols;
                    let (slope, roughness) = (&mut slope[row.clone()], &mut roughness[row.clone()]);
                    let smooth = &mut smooth[row.clone()];
                    for c in 0..cols {
                        if zc[c].is_nan() {
                            slope[c] = f32::NAN;
                            roughness[c] = f32::NAN;
                            smooth[c] = f64::NAN;
                        } else {
                            slope[c] = to_risk(fgrad[c].atan(), cfg.critical_slope_rad);
                            roughness[c] = to_risk(fstd[c], cfg.critical_roughness_m);
                            smooth[c] = fh[c];
                        }
                    }
                    let (step, negative_step) = (&mut step[row.clone()], &mut negative_step[row]);
                    by_blocks!(cols, 8, |c0, L| {
                        let (hi, lo) = step_extremes::<L>(&zp, (r, c0), ks, zc, fa, fb);
                        for l in 0..L {
                            let c = c0 + l;
                            if zc[c].is_nan() {
                                step[c] = f32::NAN;
                                negative_step[c] = f32::NAN;
                            } else {
                                step[c] = to_risk(hi[l], cfg.critical_step_m);
                                negative_step[c] = to_risk(-lo[l], cfg.critical_negative_step_m);
                            }
                        }
                    });
                }
                *heights = zp.z;
            },
        );
}

/// Per-cell layers of the second pass.
#[derive(Debug, Clone, Default)]
struct CellRisks {
    curvature: Vec<f32>,
    semantic: Vec<f32>,
    combined: Vec<f32>,
}

/// Curvature (second differences of the smoothed height at `d` cells), semantic and combined
/// risk.
#[allow(clippy::needless_range_loop)] // Plain index loops over equal-length rows vectorize.
fn cell_risks(
    elevation: &[f32],
    plane: &PlaneFit,
    (rows, cols): (usize, usize),
    (d, resolution): (usize, f64),
    (hard, soft): (Option<&[f32]>, Option<&[f32]>),
    cfg: &RiskConfig,
    out: &mut CellRisks,
) {
    let n = rows * cols;
    reuse(&mut out.curvature, n);
    reuse(&mut out.semantic, n);
    reuse(&mut out.combined, n);
    let h2 = (d as f64 * resolution).powi(2);
    let (critical, hard_risk, soft_risk) = (
        cfg.critical_curvature,
        cfg.hard_obstacle_risk,
        cfg.soft_obstacle_risk,
    );
    // An absent obstacle layer gives probability 0, as a layer of zeros does.
    let zeros = vec![0.0f32; cols];
    let smooth = &plane.smooth;
    (
        out.curvature.par_chunks_mut(cols),
        out.semantic.par_chunks_mut(cols),
        out.combined.par_chunks_mut(cols),
    )
        .into_par_iter()
        .enumerate()
        .with_min_len(8)
        .for_each_init(
            || vec![0.0f64; cols],
            |curv, (r, (curvature, semantic, combined))| {
                let row = r * cols..(r + 1) * cols;
                let sm = &smooth[row.clone()];
                // max(0, |∂²h/∂x²|, |∂²h/∂y²|) where both neighbours are known; every term is
                // +0 or more (NaN only where the cell itself is unknown), so a plain compare is
                // `f64::max` and the max does not depend on the order.
                curv.fill(0.0);
                if cols > 2 * d {
                    for (((o, &l), &h), &rt) in curv[d..cols - d]
                        .iter_mut()
                        .zip(sm)
                        .zip(&sm[d..])
                        .zip(&sm[2 * d..])
                    {
                        let v = ((l + rt - 2.0 * h) / h2).abs();
                        // Non-short-circuit `&`: branch-free, so the loop vectorizes.
                        *o = if l.is_finite() & rt.is_finite() & (v > *o) {
                            v
                        } else {
                            *o
                        };
                    }
                }
                if r >= d && r + d < rows {
                    let dn = &smooth[row.start - d * cols..row.end - d * cols];
                    let up = &smooth[row.start + d * cols..row.end + d * cols];
                    for (((o, &dn), &h), &up) in curv.iter_mut().zip(dn).zip(sm).zip(up) {
                        let v = ((dn + up - 2.0 * h) / h2).abs();
                        *o = if dn.is_finite() & up.is_finite() & (v > *o) {
                            v
                        } else {
                            *o
                        };
                    }
                }
                let elev = &elevation[row.clone()][..cols];
                let hard = &hard.map_or(&zeros[..], |h| &h[row.clone()])[..cols];
                let soft = &soft.map_or(&zeros[..], |s| &s[row.clone()])[..cols];
                let slope = &plane.slope[row.clone()][..cols];
                let roughness = &plane.roughness[row.clone()][..cols];
                let step = &plane.step[row.clone()][..cols];
                let negative_step = &plane.negative_step[row][..cols];
                let (sm, curv) = (&sm[..cols], &curv[..cols]);
                let (curvature, semantic, combined) = (
                    &mut curvature[..cols],
                    &mut semantic[..cols],
                    &mut combined[..cols],
                );
                let prob = |v: f32| -> f64 {
                    let v = f64::from(v);
                    if v.is_finite() {
                        v.clamp(0.0, 1.0)
                    } else {
                        0.0
                    }
                };
                for c in 0..cols {
                    let cu = if sm[c].is_nan() {
                        f32::NAN
                    } else {
                        to_risk(curv[c], critical)
                    };
                    let rh = prob(hard[c]) * hard_risk;
                    let rs = prob(soft[c]) * soft_risk;
                    let sem = 1.0 - (1.0 - rh) * (1.0 - rs);
                    let mut safe = 1.0 - sem;
                    for comp in [slope[c], cu, roughness[c], step[c], negative_step[c]] {
                        safe *= 1.0 - f64::from(comp);
                    }
                    // Unknown height: NaN in every layer.
                    let known = elev[c].is_finite();
                    curvature[c] = if known { cu } else { f32::NAN };
                    semantic[c] = if known { sem as f32 } else { f32::NAN };
                    combined[c] = if known {
                        (1.0 - safe).clamp(0.0, 1.0) as f32
                    } else {
                        f32::NAN
                    };
                }
            },
        );
}

/// Gaussian CVaR of the combined risks over the footprint window of half-width `kf`, into
/// `wheel`.
fn wheel_risk(
    combined: &[f32],
    rows: usize,
    cols: usize,
    kf: usize,
    factor: f64,
    wheel: &mut Vec<f32>,
) {
    reuse(wheel, rows * cols);
    let band = band_rows(rows);
    let slots = 2 * kf + 1;
    let plane = 3 * cols;
    wheel
        .par_chunks_mut(band * cols)
        .enumerate()
        .for_each(|(bi, wheel)| {
            let r0 = bi * band;
            // Ring of the horizontal moments (count, Σr, Σr²) of rows r − kf ..= r + kf, row
            // `rr` in slot rr % slots; one row of combined risks as (weight, value) padded by
            // kf unknown cells on each side; the window sums of the current row.
            let mut ring = vec![0.0f64; slots * plane];
            let mut padded = vec![(0.0f64, 0.0f64); cols + 2 * kf];
            let mut acc = vec![0.0f64; plane];
            let mut next = r0.saturating_sub(kf);
            for (lr, out) in wheel.chunks_exact_mut(cols).enumerate() {
                let r = r0 + lr;
                let last = (r + kf).min(rows - 1);
                while next <= last {
                    let src = &combined[next * cols..(next + 1) * cols];
                    for (p, &v) in padded[kf..kf + cols].iter_mut().zip(src) {
                        // An unknown cell adds zeros: the same sums as skipping it.
                        *p = if v.is_finite() {
                            (1.0, f64::from(v))
                        } else {
                            (0.0, 0.0)
                        };
                    }
                    let slot = next % slots;
                    let [m0, m1, m2] = planes(&mut ring[slot * plane..(slot + 1) * plane], cols);
                    m0.fill(0.0);
                    m1.fill(0.0);
                    m2.fill(0.0);
                    for j in 0..=2 * kf {
                        for (((m0, m1), m2), &(w, v)) in m0
                            .iter_mut()
                            .zip(m1.iter_mut())
                            .zip(m2.iter_mut())
                            .zip(&padded[j..])
                        {
                            *m0 += w;
                            *m1 += v;
                            *m2 += v * v;
                        }
                    }
                    next += 1;
                }
                acc.fill(0.0);
                for rr in r.saturating_sub(kf)..=last {
                    let slot = rr % slots;
                    for (s, &h) in acc.iter_mut().zip(&ring[slot * plane..(slot + 1) * plane]) {
                        *s += h;
                    }
                }
                let (m0, rest) = acc.split_at(cols);
                let (m1, m2) = rest.split_at(cols);
                let centre = &combined[r * cols..(r + 1) * cols];
                for ((((w, &v), &m0), &m1), &m2) in
                    out.iter_mut().zip(centre).zip(m0).zip(m1).zip(m2)
                {
                    let mean = m1 / m0;
                    let var = (m2 / m0 - mean * mean).max(0.0);
                    let risk = (mean + var.sqrt() * factor).clamp(0.0, 1.0) as f32;
                    *w = if v.is_nan() { f32::NAN } else { risk };
                }
            }
        });
}

/// Computes every risk layer from a row-major elevation layer (metres, NaN = unknown) and optional
/// per-cell hard- and soft-obstacle probabilities in `[0, 1]` (NaN or absent = 0).
///
/// Rows are split over rayon's pool; the result does not depend on the number of threads.
pub fn compute(
    elevation: &[f32],
    rows: usize,
    cols: usize,
    resolution: f64,
    hard: Option<&[f32]>,
    soft: Option<&[f32]>,
    cfg: &RiskConfig,
) -> Result<RiskLayers, RiskError> {
    let mut buffers = RiskBuffers::default();
    compute_into(
        elevation,
        rows,
        cols,
        resolution,
        (hard, soft),
        cfg,
        &mut buffers,
    )?;
    Ok(buffers.into_layers())
}

/// The layers of [`compute_into`], kept between calls: a caller that computes a map per update
/// reuses their storage instead of allocating (and faulting in) about 40 bytes per cell each time.
#[derive(Debug, Clone, Default)]
pub struct RiskBuffers {
    rows: usize,
    cols: usize,
    plane: PlaneFit,
    cells: CellRisks,
    wheel: Vec<f32>,
}

impl RiskBuffers {
    /// The wheel risk of the last computation (the traversability, see [`RiskLayers::wheel`]).
    pub fn wheel(&self) -> &[f32] {
        &self.wheel
    }

    /// A copy of every layer of the last computation.
    pub fn to_layers(&self) -> RiskLayers {
        self.clone().into_layers()
    }

    /// Every layer of the last computation, giving up the storage.
    pub fn into_layers(self) -> RiskLayers {
        RiskLayers {
            rows: self.rows,
            cols: self.cols,
            slope: self.plane.slope,
            curvature: self.cells.curvature,
            roughness: self.plane.roughness,
            step: self.plane.step,
            negative_step: self.plane.negative_step,
            semantic: self.cells.semantic,
            combined: self.cells.combined,
            wheel: self.wheel,
        }
    }
}

/// [`compute`] into `out`, whose storage is reused when the grid size is the same; the layers are
/// bit for bit those of [`compute`].
pub fn compute_into(
    elevation: &[f32],
    rows: usize,
    cols: usize,
    resolution: f64,
    (hard, soft): (Option<&[f32]>, Option<&[f32]>),
    cfg: &RiskConfig,
    out: &mut RiskBuffers,
) -> Result<(), RiskError> {
    cfg.validate()?;
    if !(resolution.is_finite() && resolution > 0.0) {
        return Err(RiskError::Resolution(resolution));
    }
    check_len("elevation", elevation.len(), rows, cols)?;
    if let Some(h) = hard {
        check_len("hard", h.len(), rows, cols)?;
    }
    if let Some(s) = soft {
        check_len("soft", s.len(), rows, cols)?;
    }
    (out.rows, out.cols) = (rows, cols);
    if rows * cols == 0 {
        *out = RiskBuffers {
            rows,
            cols,
            ..RiskBuffers::default()
        };
        return Ok(());
    }
    let k = half_width(cfg.normal_radius_m, resolution);
    let ks = half_width(cfg.step_radius_m, resolution);
    let kf = half_width(cfg.footprint_radius_m, resolution);
    plane_fit(
        elevation,
        (rows, cols),
        (k, ks),
        resolution,
        cfg,
        &mut out.plane,
    );
    cell_risks(
        elevation,
        &out.plane,
        (rows, cols),
        (k, resolution),
        (hard, soft),
        cfg,
        &mut out.cells,
    );
    wheel_risk(
        &out.cells.combined,
        rows,
        cols,
        kf,
        cvar_factor(cfg.cvar_alpha),
        &mut out.wheel,
    );
    Ok(())
}

/// [`compute`] on a map's layers: `elevation` by name, optional hard/soft obstacle probability
/// layers by name.
pub fn compute_map(
    map: &GridMap,
    elevation: &str,
    hard: Option<&str>,
    soft: Option<&str>,
    cfg: &RiskConfig,
) -> Result<RiskLayers, RiskError> {
    let g = map.geometry();
    let elev = map.layer(elevation)?;
    let hard = hard.map(|h| map.layer(h)).transpose()?;
    let soft = soft.map(|s| map.layer(s)).transpose()?;
    compute(elev, g.rows(), g.cols(), g.resolution(), hard, soft, cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    const RES: f64 = 0.2;
    const N: usize = 40;

    fn grid(f: impl Fn(f64, f64) -> f64) -> Vec<f32> {
        let mut v = vec![0.0f32; N * N];
        for r in 0..N {
            for c in 0..N {
                v[r * N + c] = f(c as f64 * RES, r as f64 * RES) as f32;
            }
        }
        v
    }

    fn run(elev: &[f32]) -> RiskLayers {
        compute(elev, N, N, RES, None, None, &RiskConfig::default()).unwrap()
    }

    #[test]
    fn flat_plane_is_safe() {
        let out = run(&grid(|_, _| 12.5));
        for layer in [
            &out.slope,
            &out.roughness,
            &out.curvature,
            &out.step,
            &out.negative_step,
            &out.combined,
            &out.wheel,
        ] {
            assert!(layer.iter().all(|&v| v.abs() < 1e-6), "{layer:?}");
        }
    }

    #[test]
    fn ramp_slope_risk() {
        // 45° ramp: slope risk 1; a 15° ramp: half of the 30° critical value.
        let out = run(&grid(|x, _| x));
        let mid = 20 * N + 20;
        assert!((out.slope[mid] - 1.0).abs() < 1e-6);
        assert!(out.roughness[mid] < 1e-4 && out.curvature[mid] < 1e-4);
        let t = 15f64.to_radians().tan();
        let out = run(&grid(|_, y| y * t));
        assert!((out.slope[mid] - 0.5).abs() < 1e-4, "{}", out.slope[mid]);
    }

    #[test]
    fn step_risk_only_near_the_edge() {
        // 0.5 m step at x = 4.0 m (between columns 19 and 20); step window ±2 cells.
        let out = run(&grid(|x, _| if x >= 4.0 - 1e-9 { 0.5 } else { 0.0 }));
        let row = 20 * N;
        // Next to the edge the de-trended step is 0.35 m (0.5 m less the fitted plane's rise of
        // 0.15 m per cell) -> risk 1; two cells away 0.3 m -> risk ≈ 1.
        assert_eq!(out.step[row + 19], 1.0);
        assert!(out.step[row + 18] > 0.99, "{}", out.step[row + 18]);
        // High side sees the drop.
        assert_eq!(out.negative_step[row + 20], 1.0);
        assert!(out.negative_step[row + 21] > 0.99);
        // Three cells away, and on a uniform ramp: no step risk at all.
        let ramp = run(&grid(|x, _| 0.3 * x));
        assert!(
            ramp.step
                .iter()
                .chain(&ramp.negative_step)
                .all(|&v| v < 1e-6)
        );
        for c in [0, 10, 16, 17, 22, 23, 30, 39] {
            assert_eq!(out.step[row + c], 0.0, "col {c}");
            assert_eq!(out.negative_step[row + c], 0.0, "col {c}");
        }
        assert!(out.wheel[row + 19] >= 0.99 && out.wheel[row + 5] < 1e-6);
        let hazards = out.hazard_mask(RiskConfig::default().fatal_risk);
        assert!(hazards[row + 20] && !hazards[row + 30]);
    }

    #[test]
    fn roughness_of_a_checkerboard() {
        // ±5 cm checkerboard: residual std 0.05 m (plane fit ≈ flat) -> roughness risk ≈ 0.5.
        let mut e = vec![0.0f32; N * N];
        for r in 0..N {
            for c in 0..N {
                e[r * N + c] = if (r + c) % 2 == 0 { 0.05 } else { -0.05 };
            }
        }
        let out = run(&e);
        let mid = 20 * N + 20;
        assert!(
            (out.roughness[mid] - 0.5).abs() < 0.01,
            "{}",
            out.roughness[mid]
        );
    }

    #[test]
    fn nan_stays_nan() {
        let mut e = grid(|_, _| 0.0);
        e[5 * N + 5] = f32::NAN;
        let out = run(&e);
        let i = 5 * N + 5;
        for layer in [&out.slope, &out.step, &out.combined, &out.wheel] {
            assert!(layer[i].is_nan());
            assert!(layer[i + 1].is_finite() && layer[i + 1].abs() < 1e-6);
        }
    }

    #[test]
    fn semantic_obstacles_and_cvar_footprint() {
        let e = grid(|_, _| 0.0);
        let mut hard = vec![0.0f32; N * N];
        hard[20 * N + 20] = 1.0;
        let mut soft = vec![0.0f32; N * N];
        soft[10 * N + 10] = 1.0;
        let out = compute(
            &e,
            N,
            N,
            RES,
            Some(&hard),
            Some(&soft),
            &RiskConfig::default(),
        )
        .unwrap();
        assert_eq!(out.semantic[20 * N + 20], 1.0);
        assert!((out.semantic[10 * N + 10] - 0.35).abs() < 1e-6);
        // One fatal cell in a 3x3 footprint: μ = 1/9, σ = √(1/9 − 1/81) -> μ + 2.0627σ = 0.7594.
        let w = out.wheel[20 * N + 20];
        assert!((w - 0.7594).abs() < 1e-3, "{w}");
        assert!((out.wheel[20 * N + 21] - w).abs() < 1e-6);
        assert_eq!(out.wheel[20 * N + 22], 0.0);
    }

    #[test]
    fn cvar_numbers() {
        assert!((cvar_factor(0.95) - 2.0627).abs() < 1e-4);
        assert!((cvar_gaussian(1.0, 2.0, 0.95) - 5.1254).abs() < 1e-3);
        assert!((cvar_factor(0.9) - 1.7550).abs() < 1e-4);
        assert!((normal_cdf(1.959964) - 0.975).abs() < 1e-6);
        assert!((normal_cdf(-4.5) - 3.3976e-6).abs() < 1e-9);
        // Ten samples 0.0..0.9, α = 0.8: the worst two, (0.9 + 0.8)/2.
        let s: Vec<f64> = (0..10).map(|i| i as f64 / 10.0).collect();
        assert!((cvar_empirical(&s, 0.8) - 0.85).abs() < 1e-12);
        // α = 0.75 on 10 samples: mass 2.5 -> (0.9 + 0.8 + 0.5·0.7)/2.5 = 0.82.
        assert!((cvar_empirical(&s, 0.75) - 0.82).abs() < 1e-12);
        assert!(cvar_empirical(&[], 0.9).is_nan());
    }

    #[test]
    fn bad_inputs_are_errors() {
        let e = grid(|_, _| 0.0);
        assert!(compute(&e[1..], N, N, RES, None, None, &RiskConfig::default()).is_err());
        let cfg = RiskConfig {
            cvar_alpha: 1.0,
            ..RiskConfig::default()
        };
        assert!(compute(&e, N, N, RES, None, None, &cfg).is_err());
        assert!(compute(&e, N, N, 0.0, None, None, &RiskConfig::default()).is_err());
    }

    /// The straightforward serial form of [`compute`] (the implementation before it was split into
    /// parallel row bands): every output must match it bit for bit.
    fn reference(
        elevation: &[f32],
        rows: usize,
        cols: usize,
        resolution: f64,
        hard: Option<&[f32]>,
        soft: Option<&[f32]>,
        cfg: &RiskConfig,
    ) -> Result<RiskLayers, RiskError> {
        cfg.validate()?;
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(RiskError::Resolution(resolution));
        }
        check_len("elevation", elevation.len(), rows, cols)?;
        if let Some(h) = hard {
            check_len("hard", h.len(), rows, cols)?;
        }
        if let Some(s) = soft {
            check_len("soft", s.len(), rows, cols)?;
        }
        let n = rows * cols;
        // Heights relative to one known value keep the squared moments small.
        let z0 = elevation
            .iter()
            .copied()
            .find(|v| v.is_finite())
            .map_or(0.0, f64::from);
        let z: Vec<f64> = elevation
            .iter()
            .map(|&v| {
                if v.is_finite() {
                    f64::from(v) - z0
                } else {
                    f64::NAN
                }
            })
            .collect();

        // Horizontal window moments (in cell units, relative to the window centre): count, Σx, Σx²,
        // Σz, Σxz, Σz². The vertical pass below turns them into the full 2-D moments.
        let k = half_width(cfg.normal_radius_m, resolution);
        let ki = k as isize;
        let mut hm = vec![[0.0f64; 6]; n];
        for r in 0..rows {
            for c in 0..cols {
                let mut m = [0.0f64; 6];
                let lo = c.saturating_sub(k);
                let hi = (c + k).min(cols - 1);
                for cc in lo..=hi {
                    let v = z[r * cols + cc];
                    if v.is_nan() {
                        continue;
                    }
                    let x = cc as f64 - c as f64;
                    m[0] += 1.0;
                    m[1] += x;
                    m[2] += x * x;
                    m[3] += v;
                    m[4] += x * v;
                    m[5] += v * v;
                }
                hm[r * cols + c] = m;
            }
        }

        let mut slope = vec![f32::NAN; n];
        let mut roughness = vec![f32::NAN; n];
        let mut smooth = vec![f64::NAN; n];
        // Plane gradient per cell (cell units) for de-trending the steps.
        let mut plane = vec![(0.0f64, 0.0f64); n];
        for r in 0..rows {
            for c in 0..cols {
                let i = r * cols + c;
                if z[i].is_nan() {
                    continue;
                }
                // [cnt, Σx, Σy, Σxx, Σyy, Σxy, Σz, Σxz, Σyz, Σzz]
                let mut s = [0.0f64; 10];
                for dy in -ki..=ki {
                    let rr = r as isize + dy;
                    if rr < 0 || rr >= rows as isize {
                        continue;
                    }
                    let m = &hm[rr as usize * cols + c];
                    let y = dy as f64;
                    s[0] += m[0];
                    s[1] += m[1];
                    s[2] += y * m[0];
                    s[3] += m[2];
                    s[4] += y * y * m[0];
                    s[5] += y * m[1];
                    s[6] += m[3];
                    s[7] += m[4];
                    s[8] += y * m[3];
                    s[9] += m[5];
                }
                let [cnt, sx, sy, sxx, syy, sxy, sz, sxz, syz, szz] = s;
                // Normal equations of z = a·x + b·y + c, solved by Cramer's rule.
                let det = sxx * (syy * cnt - sy * sy) - sxy * (sxy * cnt - sy * sx)
                    + sx * (sxy * sy - syy * sx);
                let (a, b, c0) = if cnt >= 3.0 && det.abs() > 1e-9 {
                    let da = sxz * (syy * cnt - sy * sy) - sxy * (syz * cnt - sy * sz)
                        + sx * (syz * sy - syy * sz);
                    let db = sxx * (syz * cnt - sz * sy) - sxz * (sxy * cnt - sy * sx)
                        + sx * (sxy * sz - syz * sx);
                    let dc = sxx * (syy * sz - sy * syz) - sxy * (sxy * sz - sy * sxz)
                        + sxz * (sxy * sy - syy * sx);
                    (da / det, db / det, dc / det)
                } else {
                    (0.0, 0.0, sz / cnt.max(1.0))
                };
                let sse = (szz - a * sxz - b * syz - c0 * sz).max(0.0);
                let grad = (a * a + b * b).sqrt() / resolution;
                slope[i] = to_risk(grad.atan(), cfg.critical_slope_rad);
                roughness[i] = to_risk((sse / cnt.max(1.0)).sqrt(), cfg.critical_roughness_m);
                smooth[i] = c0;
                plane[i] = (a, b);
            }
        }

        // Curvature: second differences of the plane-smoothed height at the window half-width.
        let mut curvature = vec![f32::NAN; n];
        let d = k;
        let h2 = (d as f64 * resolution).powi(2);
        for r in 0..rows {
            for c in 0..cols {
                let i = r * cols + c;
                let h = smooth[i];
                if h.is_nan() {
                    continue;
                }
                let mut curv = 0.0f64;
                if c >= d && c + d < cols {
                    let (l, rt) = (smooth[i - d], smooth[i + d]);
                    if l.is_finite() && rt.is_finite() {
                        curv = curv.max(((l + rt - 2.0 * h) / h2).abs());
                    }
                }
                if r >= d && r + d < rows {
                    let (dn, up) = (smooth[i - d * cols], smooth[i + d * cols]);
                    if dn.is_finite() && up.is_finite() {
                        curv = curv.max(((dn + up - 2.0 * h) / h2).abs());
                    }
                }
                curvature[i] = to_risk(curv, cfg.critical_curvature);
            }
        }

        // Steps over the step window, on heights de-trended by the cell's plane.
        let ks = half_width(cfg.step_radius_m, resolution);
        let mut step = vec![f32::NAN; n];
        let mut negative_step = vec![f32::NAN; n];
        for r in 0..rows {
            let (r0, r1) = (r.saturating_sub(ks), (r + ks).min(rows - 1));
            for c in 0..cols {
                let i = r * cols + c;
                let zc = z[i];
                if zc.is_nan() {
                    continue;
                }
                let (a, b) = plane[i];
                let (c0, c1) = (c.saturating_sub(ks), (c + ks).min(cols - 1));
                let (mut hi, mut lo) = (0.0f64, 0.0f64);
                for rr in r0..=r1 {
                    let dy = rr as f64 - r as f64;
                    for cc in c0..=c1 {
                        let v = z[rr * cols + cc];
                        if v.is_nan() {
                            continue;
                        }
                        let res = v - zc - a * (cc as f64 - c as f64) - b * dy;
                        // Plain compares: `f64::max` pays for NaN handling `res` never needs.
                        if res > hi {
                            hi = res;
                        }
                        if res < lo {
                            lo = res;
                        }
                    }
                }
                step[i] = to_risk(hi, cfg.critical_step_m);
                negative_step[i] = to_risk(-lo, cfg.critical_negative_step_m);
            }
        }
        let mut semantic = vec![f32::NAN; n];
        let mut combined = vec![f32::NAN; n];
        let prob = |s: Option<&[f32]>, i: usize| -> f64 {
            s.map_or(0.0, |s| {
                let v = f64::from(s[i]);
                if v.is_finite() {
                    v.clamp(0.0, 1.0)
                } else {
                    0.0
                }
            })
        };
        for i in 0..n {
            let h = elevation[i];
            if !h.is_finite() {
                continue;
            }
            let rh = prob(hard, i) * cfg.hard_obstacle_risk;
            let rs = prob(soft, i) * cfg.soft_obstacle_risk;
            let sem = 1.0 - (1.0 - rh) * (1.0 - rs);
            semantic[i] = sem as f32;
            let mut safe = 1.0 - sem;
            for comp in [
                slope[i],
                curvature[i],
                roughness[i],
                step[i],
                negative_step[i],
            ] {
                safe *= 1.0 - f64::from(comp);
            }
            combined[i] = (1.0 - safe).clamp(0.0, 1.0) as f32;
        }

        // Wheel risk: Gaussian CVaR of the combined risks over the footprint window.
        let kf = half_width(cfg.footprint_radius_m, resolution);
        let factor = cvar_factor(cfg.cvar_alpha);
        let mut hrow = vec![[0.0f64; 3]; n];
        for r in 0..rows {
            for c in 0..cols {
                let lo = c.saturating_sub(kf);
                let hi = (c + kf).min(cols - 1);
                let mut m = [0.0f64; 3];
                for &v in &combined[r * cols + lo..=r * cols + hi] {
                    if v.is_finite() {
                        let v = f64::from(v);
                        m[0] += 1.0;
                        m[1] += v;
                        m[2] += v * v;
                    }
                }
                hrow[r * cols + c] = m;
            }
        }
        let mut wheel = vec![f32::NAN; n];
        for r in 0..rows {
            let lo = r.saturating_sub(kf);
            let hi = (r + kf).min(rows - 1);
            for c in 0..cols {
                let i = r * cols + c;
                if combined[i].is_nan() {
                    continue;
                }
                let mut m = [0.0f64; 3];
                for rr in lo..=hi {
                    let h = &hrow[rr * cols + c];
                    m[0] += h[0];
                    m[1] += h[1];
                    m[2] += h[2];
                }
                let mean = m[1] / m[0];
                let var = (m[2] / m[0] - mean * mean).max(0.0);
                wheel[i] = (mean + var.sqrt() * factor).clamp(0.0, 1.0) as f32;
            }
        }

        Ok(RiskLayers {
            rows,
            cols,
            slope,
            curvature,
            roughness,
            step,
            negative_step,
            semantic,
            combined,
            wheel,
        })
    }

    /// Uniform in [0, 1) from a splitmix64 step: reproducible test inputs.
    fn uniform(state: &mut u64) -> f64 {
        *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut x = *state;
        x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((x ^ (x >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn row_bands_match_the_serial_reference_bit_for_bit() {
        // Odd sizes (column blocks with remainders, several row bands on three threads, windows
        // wider than the grid), terrain with ramps, steps, spikes, an unknown patch, scattered
        // unknown cells and an infinite height, obstacle layers with NaN and out-of-range
        // values, and configurations with different windows.
        let configs = [
            (0.2, RiskConfig::default()),
            (
                0.1,
                RiskConfig {
                    normal_radius_m: 0.2,
                    step_radius_m: 0.6,
                    footprint_radius_m: 0.5,
                    cvar_alpha: 0.9,
                    ..RiskConfig::default()
                },
            ),
            (
                0.35,
                RiskConfig {
                    normal_radius_m: 1.0,
                    step_radius_m: 0.2,
                    footprint_radius_m: 0.1,
                    cvar_alpha: 0.0,
                    ..RiskConfig::default()
                },
            ),
        ];
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let mut state = 7u64;
        for (rows, cols) in [(37, 53), (45, 17), (3, 200), (200, 3), (2, 9), (1, 1)] {
            for (variant, (res, cfg)) in configs.iter().enumerate() {
                let n = rows * cols;
                let unknown = [0.02, 0.2, 0.5][variant];
                let mut e: Vec<f32> = (0..n)
                    .map(|i| {
                        let (x, y) = ((i % cols) as f64 * res, (i / cols) as f64 * res);
                        let mut h = 1.0e3 * variant as f64 + 0.4 * x - 0.2 * y
                            + (0.7 * y).sin()
                            + 0.05 * uniform(&mut state);
                        if (x + 0.5 * y).rem_euclid(2.3) < 0.5 {
                            h += 0.45;
                        }
                        if uniform(&mut state) < 0.03 {
                            h -= 0.8;
                        }
                        let patch = (5..12).contains(&(i / cols)) && (3..9).contains(&(i % cols));
                        if patch || uniform(&mut state) < unknown {
                            f32::NAN
                        } else {
                            h as f32
                        }
                    })
                    .collect();
                e[n / 2] = f32::INFINITY;
                let mut layer = || -> Vec<f32> {
                    (0..n)
                        .map(|_| match uniform(&mut state) {
                            u if u < 0.05 => f32::NAN,
                            u if u < 0.1 => 1.5,
                            u if u < 0.15 => -0.5,
                            u if u < 0.6 => 0.0,
                            u => u as f32,
                        })
                        .collect()
                };
                let (hard, soft) = match variant {
                    0 => (None, None),
                    1 => (Some(layer()), Some(layer())),
                    _ => (None, Some(layer())),
                };
                let (hard, soft) = (hard.as_deref(), soft.as_deref());
                let want = reference(&e, rows, cols, *res, hard, soft, cfg).unwrap();
                let got = pool
                    .install(|| compute(&e, rows, cols, *res, hard, soft, cfg))
                    .unwrap();
                let layers = |l: &RiskLayers| {
                    [
                        l.slope.clone(),
                        l.curvature.clone(),
                        l.roughness.clone(),
                        l.step.clone(),
                        l.negative_step.clone(),
                        l.semantic.clone(),
                        l.combined.clone(),
                        l.wheel.clone(),
                    ]
                };
                for (k, (w, g)) in layers(&want).iter().zip(layers(&got)).enumerate() {
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(
                        bits(w),
                        bits(&g),
                        "{rows}x{cols}, config {variant}, layer {k}"
                    );
                }
                // The inputs are not degenerate: some cells carry risk.
                if n > 100 {
                    assert!(want.wheel.iter().any(|&w| w > 0.5));
                }
            }
        }
    }
}
