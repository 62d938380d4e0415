//! The paper's optimiser (Section III-E): AdamW (Loshchilov & Hutter) with a one-cycle
//! learning-rate schedule (Smith & Topin). AdamW is written out here rather than taken from
//! tch's `nn::AdamW` so that its moment estimates can be checkpointed and a resumed job
//! continues exactly where the interrupted one stopped.

use tch::{Kind, Tensor};

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWConfig {
    /// β1.
    pub beta1: f64,
    /// β2.
    pub beta2: f64,
    /// ε.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    /// PyTorch's AdamW defaults: β = (0.9, 0.999), ε = 1e-8, weight decay 0.01.
    fn default() -> Self {
        AdamWConfig {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

/// AdamW over a fixed list of parameters.
#[derive(Debug)]
pub struct AdamW {
    cfg: AdamWConfig,
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
}

impl AdamW {
    /// An optimiser for `params` (name, variable), with zero moments.
    pub fn new(params: Vec<(String, Tensor)>, cfg: AdamWConfig) -> Self {
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        AdamW {
            cfg,
            params,
            m,
            v,
            step: 0,
        }
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// Zeroes every parameter's gradient.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// The global L2 norm of the gradients (parameters without one count 0).
    pub fn grad_norm(&self) -> f64 {
        let mut sq = 0.0;
        for (_, p) in &self.params {
            let g = p.grad();
            if g.defined() {
                sq += g.pow_tensor_scalar(2).sum(Kind::Double).double_value(&[]);
            }
        }
        sq.sqrt()
    }

    /// One update at learning rate `lr`:
    /// θ ← θ − lr·(λθ + m̂ / (√v̂ + ε)), m̂ = m / (1 − β1ᵗ), v̂ = v / (1 − β2ᵗ).
    pub fn step(&mut self, lr: f64) {
        self.step += 1;
        let c = self.cfg;
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        tch::no_grad(|| {
            for (i, (_, p)) in self.params.iter_mut().enumerate() {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let m = &mut self.m[i];
                let v = &mut self.v[i];
                let _ = m.g_mul_scalar_(c.beta1).g_add_(&(&g * (1.0 - c.beta1)));
                let _ = v
                    .g_mul_scalar_(c.beta2)
                    .g_add_(&(g.square() * (1.0 - c.beta2)));
                let denom = (&*v / bc2).sqrt() + c.eps;
                let update = (&*m / bc1) / denom;
                let _ = p.g_mul_scalar_(1.0 - lr * c.weight_decay);
                let _ = p.g_sub_(&(update * lr));
            }
        });
    }

    /// The state to checkpoint: `adamw.m.<name>`, `adamw.v.<name>` and the step count.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len() + 1);
        for (i, (name, _)) in self.params.iter().enumerate() {
            out.push((format!("adamw.m.{name}"), self.m[i].shallow_clone()));
            out.push((format!("adamw.v.{name}"), self.v[i].shallow_clone()));
        }
        out.push(("adamw.step".into(), Tensor::from_slice(&[self.step as i64])));
        out
    }

    /// Restores [`Self::state`]; every moment must be present with its parameter's shape.
    pub fn load_state(&mut self, state: &[(String, Tensor)]) -> Result<(), String> {
        let find = |key: &str| state.iter().find(|(k, _)| k == key).map(|(_, t)| t);
        for (i, (name, p)) in self.params.iter().enumerate() {
            for (which, dst) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("adamw.{which}.{name}");
                let src = find(&key).ok_or_else(|| format!("checkpoint lacks {key}"))?;
                if src.size() != p.size() {
                    return Err(format!(
                        "checkpoint {key} has shape {:?}, the parameter {:?}",
                        src.size(),
                        p.size()
                    ));
                }
                *dst = src.to_device(p.device()).to_kind(p.kind());
            }
        }
        let step = find("adamw.step").ok_or("checkpoint lacks adamw.step")?;
        self.step = step.int64_value(&[0]).max(0) as u64;
        Ok(())
    }
}

/// The one-cycle schedule as PyTorch's `OneCycleLR` defaults it: warm-up over the first 30 %
/// of the steps from max/25 to max, then cosine annealing to max/(25·10⁴).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OneCycle {
    /// Peak learning rate (paper: 1e-3).
    pub max_lr: f64,
    /// Total steps.
    pub total_steps: u64,
    /// Fraction of the steps spent warming up.
    pub pct_start: f64,
    /// Initial lr = max / div_factor.
    pub div_factor: f64,
    /// Final lr = initial / final_div_factor.
    pub final_div_factor: f64,
}

impl OneCycle {
    /// The schedule with PyTorch's defaults.
    pub fn new(max_lr: f64, total_steps: u64) -> Self {
        OneCycle {
            max_lr,
            total_steps,
            pct_start: 0.3,
            div_factor: 25.0,
            final_div_factor: 1e4,
        }
    }

    /// The learning rate of step `step` (0-based).
    pub fn lr(&self, step: u64) -> f64 {
        let initial = self.max_lr / self.div_factor;
        let min = initial / self.final_div_factor;
        let total = self.total_steps.max(2) as f64;
        let up_end = (self.pct_start * total - 1.0).max(1.0);
        let s = step as f64;
        let cos = |from: f64, to: f64, pct: f64| {
            to + (from - to) / 2.0 * (1.0 + (std::f64::consts::PI * pct.clamp(0.0, 1.0)).cos())
        };
        if s <= up_end {
            cos(initial, self.max_lr, s / up_end)
        } else {
            cos(
                self.max_lr,
                min,
                (s - up_end) / (total - 1.0 - up_end).max(1.0),
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn one_cycle_matches_pytorch_endpoints() {
        let s = OneCycle::new(1e-3, 100);
        assert!((s.lr(0) - 4e-5).abs() < 1e-12);
        // PyTorch: the peak at step pct_start·total − 1 = 29.
        assert!((s.lr(29) - 1e-3).abs() < 1e-12);
        assert!((s.lr(99) - 4e-9).abs() < 1e-15);
        assert!(s.lr(15) > s.lr(5) && s.lr(60) < s.lr(40));
    }

    #[test]
    fn adamw_first_step_moves_by_lr_and_state_round_trips() {
        let x = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let mut opt = AdamW::new(
            vec![("x".into(), x.shallow_clone())],
            AdamWConfig {
                weight_decay: 0.0,
                ..Default::default()
            },
        );
        let loss = (&x * &x).sum(Kind::Float);
        loss.backward();
        opt.step(0.1);
        // The first Adam step is lr · sign(g) (m̂ / √v̂ = g / |g|).
        let v = Vec::<f32>::try_from(&x.detach()).unwrap();
        assert!(
            (v[0] - 0.9).abs() < 1e-6 && (v[1] + 1.9).abs() < 1e-6,
            "{v:?}"
        );
        let state = opt.state();
        let y = Tensor::zeros([2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let mut opt2 = AdamW::new(vec![("x".into(), y)], AdamWConfig::default());
        opt2.load_state(&state).unwrap();
        assert_eq!(opt2.steps(), 1);
        let bad = vec![("adamw.step".to_string(), Tensor::from_slice(&[1i64]))];
        assert!(opt2.load_state(&bad).is_err());
    }
}
