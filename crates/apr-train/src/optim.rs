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
//! the update is deterministic and works on any device. [`learning_rate`] is `ExponentialLR`
//! stepped once per epoch: `lr_e = lr₀·γ^e`.

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::Result;
use crate::config::OptimiserConfig;

/// The learning rate of epoch `epoch` (0-based) of a stage: `lr₀·γ^epoch`.
pub fn learning_rate(config: &OptimiserConfig, epoch: usize) -> f64 {
    config.learning_rate * config.lr_decay.powi(epoch as i32)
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

    #[test]
    fn exponential_decay_per_epoch() {
        let c = OptimiserConfig::default();
        assert_eq!(learning_rate(&c, 0), 0.1);
        assert!((learning_rate(&c, 2) - 0.1 * 0.99 * 0.99).abs() < 1e-15);
    }
}
