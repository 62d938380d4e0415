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
//! precision does not depend on the map size); a 500 x 500 map takes about 15 ms on one core (see
//! the `world` bench of `rr-sim`).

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

/// Computes every risk layer from a row-major elevation layer (metres, NaN = unknown) and optional
/// per-cell hard- and soft-obstacle probabilities in `[0, 1]` (NaN or absent = 0).
pub fn compute(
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
}
