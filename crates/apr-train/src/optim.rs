//! SGD with PyTorch's semantics over candle `Var`s, and the exponential learning-rate decay
//! (method-spec §3.6; candle-nn's `SGD` has no momentum).
//!
//! For every parameter `θ` with a gradient `g` (PyTorch `torch.optim.SGD`, `maximize=False`):
//!
//! ```text
//! g ← g + wd·θ                              weight decay added to the gradient
//! b ← g                 on the first step   (the buffer is a copy of g, no dampening)
//! b ← μ·b + (1 − τ)·g   afterwards          momentum μ, dampening τ
//! g ← g + μ·b  (Nesterov)   or   g ← b
//! θ ← θ − lr·g
//! ```
//!
//! Parameters without a gradient are left alone (no decay, no buffer update), as PyTorch skips
//! `p.grad is None`. Each operation is an element-wise candle op in the parameter's dtype, so
//! the update is deterministic and works on any device. [`learning_rate`] gives the rate of a
//! step of a stage: `ExponentialLR` stepped once per epoch (`lr_e = lr₀·γ^e`, the reference) or
//! a per-step half cosine, either after an optional linear warm-up.

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::Result;
use crate::config::{LrSchedule, OptimiserConfig};

/// Where a step stands in its stage, for [`learning_rate`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepPosition {
    /// Epoch of the stage (0-based).
    pub epoch: usize,
    /// Step within the epoch (0-based).
    pub step: usize,
    /// Steps per epoch of the stage.
    pub steps_per_epoch: usize,
    /// Epochs of the stage.
    pub num_epochs: usize,
}

impl StepPosition {
    /// The step's index within its stage (0-based).
    pub fn index(&self) -> usize {
        self.epoch * self.steps_per_epoch + self.step
    }

    /// Steps of the whole stage.
    pub fn total(&self) -> usize {
        self.num_epochs * self.steps_per_epoch
    }
}

/// The learning rate of the step at `at` of a stage (module docs):
///
/// ```text
/// warm-up (i < W):  lr₀·(i + 1)/W
/// exponential:      lr₀·γ^epoch
/// cosine:           lr_min + (lr₀ − lr_min)·(1 + cos(π·(i − W)/(S − W − 1)))/2
/// ```
///
/// with `i` the step's index in the stage, `W` the warm-up steps and `S` the stage's steps.
pub fn learning_rate(config: &OptimiserConfig, at: StepPosition) -> f64 {
    let i = at.index();
    let w = config.warmup_steps;
    if i < w {
        return config.learning_rate * (i + 1) as f64 / w as f64;
    }
    match config.lr_schedule {
        LrSchedule::Exponential => config.learning_rate * config.lr_decay.powi(at.epoch as i32),
        LrSchedule::Cosine => {
            let span = at.total().saturating_sub(w + 1);
            let progress = if span == 0 {
                0.0
            } else {
                ((i - w) as f64 / span as f64).min(1.0)
            };
            let lo = config.min_learning_rate;
            lo + (config.learning_rate - lo) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
        }
    }
}

/// SGD with momentum buffers keyed by parameter name; see the module docs.
#[derive(Debug, Clone)]
pub struct Sgd {
    config: OptimiserConfig,
    buffers: BTreeMap<String, Tensor>,
}

impl Sgd {
    /// An optimiser with empty momentum buffers.
    pub fn new(config: &OptimiserConfig) -> Sgd {
        Sgd {
            config: config.clone(),
            buffers: BTreeMap::new(),
        }
    }

    /// The settings.
    pub fn config(&self) -> &OptimiserConfig {
        &self.config
    }

    /// One step at learning rate `lr` over `params` (name, variable) with the gradients of
    /// `grads`; returns the number of parameters updated.
    pub fn step(&mut self, params: &[(String, Var)], grads: &GradStore, lr: f64) -> Result<usize> {
        let c = &self.config;
        let mut updated = 0;
        for (name, var) in params {
            let Some(grad) = grads.get(var.as_tensor()) else {
                continue;
            };
            let theta = var.as_tensor().detach();
            let mut g = grad.detach();
            if c.weight_decay != 0.0 {
                g = (g + (&theta * c.weight_decay)?)?;
            }
            if c.momentum != 0.0 {
                let b = match self.buffers.get(name) {
                    None => g.copy()?,
                    Some(b) => {
                        let b = (b * c.momentum)?;
                        if c.dampening != 0.0 {
                            (b + (&g * (1.0 - c.dampening))?)?
                        } else {
                            (b + &g)?
                        }
                    }
                };
                g = if c.nesterov {
                    (g + (&b * c.momentum)?)?
                } else {
                    b.clone()
                };
                self.buffers.insert(name.clone(), b);
            }
            var.set(&(theta - (g * lr)?)?)?;
            updated += 1;
        }
        Ok(updated)
    }

    /// The momentum buffers by parameter name (for checkpoints).
    pub fn buffers(&self) -> &BTreeMap<String, Tensor> {
        &self.buffers
    }

    /// Replaces the momentum buffers (from a checkpoint).
    pub fn set_buffers(&mut self, buffers: BTreeMap<String, Tensor>) {
        self.buffers = buffers;
    }

    /// Forgets every momentum buffer (a new stage starts from the weights only).
    pub fn reset(&mut self) {
        self.buffers.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn var(v: &[f64]) -> Var {
        Var::from_tensor(&Tensor::new(v, &Device::Cpu).unwrap()).unwrap()
    }

    fn values(v: &Var) -> Vec<f64> {
        v.as_tensor().to_vec1().unwrap()
    }

    /// `loss = Σ c_i θ_i²`, so `g = 2·c·θ`.
    fn grads(theta: &Var, c: &[f64]) -> GradStore {
        let c = Tensor::new(c, &Device::Cpu).unwrap();
        (theta.as_tensor().sqr().unwrap() * c)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
    }

    fn close(a: &[f64], b: &[f64]) {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-9, "{a:?} vs {b:?}");
        }
    }

    /// Three steps of `torch.optim.SGD([θ], lr=0.1, momentum=0.8, weight_decay=1e-4)` on
    /// `loss = θ₀² + 3·θ₁²` (so `∇ = (2θ₀, 6θ₁)`) from θ = (1, −2), by hand:
    ///
    /// | step | g = ∇ + 1e-4·θ | b | θ − 0.1·b |
    /// |---|---|---|---|
    /// | 1 | (2.0001, −12.0002) | = g | (0.79999, −0.79998) |
    /// | 2 | (1.600059999, −4.799959998) | 0.8·b + g = (3.200139999, −14.400119998) | (0.4799760001, 0.6400319998) |
    /// | 3 | (0.9599999978, 3.840256002) | (3.520111997, −7.679839996) | (0.1279648004, 1.4080159994) |
    #[test]
    fn matches_hand_computed_pytorch_steps() {
        let theta = var(&[1.0, -2.0]);
        let c = [1.0, 3.0];
        let mut opt = Sgd::new(&OptimiserConfig::default());
        let params = vec![("theta".to_string(), theta.clone())];
        let expected = [
            ([2.0001, -12.0002], [0.79999, -0.79998]),
            ([3.200139999, -14.400119998], [0.4799760001, 0.6400319998]),
            ([3.520111997, -7.679839996], [0.1279648004, 1.4080159994]),
        ];
        for (b, t) in expected {
            opt.step(&params, &grads(&theta, &c), 0.1).unwrap();
            close(&opt.buffers()["theta"].to_vec1::<f64>().unwrap(), &b);
            close(&values(&theta), &t);
        }
    }

    #[test]
    fn dampening_nesterov_and_missing_gradients() {
        // Nesterov, no decay: g = 2θ = 2; b = 2; step = g + μ·b = 2 + 0.8·2 = 3.6.
        let theta = var(&[1.0]);
        let cfg = OptimiserConfig {
            weight_decay: 0.0,
            nesterov: true,
            ..OptimiserConfig::default()
        };
        let mut opt = Sgd::new(&cfg);
        let params = vec![("t".to_string(), theta.clone())];
        opt.step(&params, &grads(&theta, &[1.0]), 0.1).unwrap();
        close(&values(&theta), &[1.0 - 0.36]);
        // Dampening 0.5, second step: b = 0.8·b + 0.5·g.
        let theta = var(&[1.0]);
        let cfg = OptimiserConfig {
            weight_decay: 0.0,
            dampening: 0.5,
            ..OptimiserConfig::default()
        };
        let mut opt = Sgd::new(&cfg);
        let params = vec![("t".to_string(), theta.clone())];
        opt.step(&params, &grads(&theta, &[1.0]), 0.1).unwrap(); // b = 2 (no dampening), θ = 0.8
        opt.step(&params, &grads(&theta, &[1.0]), 0.1).unwrap(); // g = 1.6, b = 1.6 + 0.8 = 2.4
        close(&values(&theta), &[0.8 - 0.24]);
        // A parameter without a gradient is not touched, not even by weight decay.
        let other = var(&[5.0]);
        let params = vec![
            ("t".to_string(), theta.clone()),
            ("o".to_string(), other.clone()),
        ];
        let n = opt.step(&params, &grads(&theta, &[1.0]), 0.1).unwrap();
        assert_eq!(n, 1);
        assert_eq!(values(&other), vec![5.0]);
        assert!(!opt.buffers().contains_key("o"));
        opt.reset();
        assert!(opt.buffers().is_empty());
        // f32 works the same way.
        let t32 = Var::from_tensor(&Tensor::new(&[1.0f32], &Device::Cpu).unwrap()).unwrap();
        let g = t32
            .as_tensor()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        Sgd::new(&OptimiserConfig::default())
            .step(&[("x".to_string(), t32.clone())], &g, 0.1)
            .unwrap();
        assert_eq!(t32.dtype(), DType::F32);
        let v: Vec<f32> = t32.as_tensor().to_vec1().unwrap();
        assert!((v[0] - (1.0 - 0.1 * 2.0001)).abs() < 1e-7);
    }

    fn at(epoch: usize, step: usize) -> StepPosition {
        StepPosition {
            epoch,
            step,
            steps_per_epoch: 10,
            num_epochs: 5,
        }
    }

    #[test]
    fn exponential_decay_per_epoch() {
        let c = OptimiserConfig::default();
        assert_eq!(learning_rate(&c, at(0, 0)), 0.1);
        assert_eq!(learning_rate(&c, at(0, 9)), 0.1);
        assert!((learning_rate(&c, at(2, 3)) - 0.1 * 0.99 * 0.99).abs() < 1e-15);
    }

    #[test]
    fn warm_up_then_cosine_reaches_the_floor_at_the_last_step() {
        let c = OptimiserConfig {
            learning_rate: 0.5,
            lr_schedule: LrSchedule::Cosine,
            warmup_steps: 4,
            min_learning_rate: 0.01,
            ..OptimiserConfig::default()
        };
        // Linear warm-up: 1/4, 2/4, 3/4, 4/4 of the rate.
        for (i, f) in [0.25, 0.5, 0.75].into_iter().enumerate() {
            assert!((learning_rate(&c, at(0, i)) - 0.5 * f).abs() < 1e-12);
        }
        // The first step after it is at the peak, the stage's last at the floor.
        assert!((learning_rate(&c, at(0, 4)) - 0.5).abs() < 1e-12);
        assert!((learning_rate(&c, at(4, 9)) - 0.01).abs() < 1e-12);
        // Half way through the cosine: the mean of peak and floor.
        let mid = 4 + (50 - 4 - 1) / 2;
        let (e, s) = (mid / 10, mid % 10);
        let expect = 0.01 + 0.49 * 0.5 * (1.0 + (std::f64::consts::PI * 22.0 / 45.0).cos());
        assert!((learning_rate(&c, at(e, s)) - expect).abs() < 1e-12);
        // Monotone after the warm-up.
        let mut prev = f64::INFINITY;
        for i in 4..50 {
            let lr = learning_rate(&c, at(i / 10, i % 10));
            assert!(lr <= prev, "step {i}: {lr} > {prev}");
            prev = lr;
        }
        // Warm-up applies to the exponential schedule too.
        let e = OptimiserConfig {
            warmup_steps: 2,
            ..OptimiserConfig::default()
        };
        assert!((learning_rate(&e, at(0, 0)) - 0.05).abs() < 1e-15);
        assert!((learning_rate(&e, at(0, 2)) - 0.1).abs() < 1e-15);
    }
}
