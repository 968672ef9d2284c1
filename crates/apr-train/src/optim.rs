//! The optimisers, with PyTorch's semantics over candle `Var`s, and the learning-rate schedules
//! (FCGF's `config.py` settings, docs/REFERENCES.md, the training row; candle-nn's `SGD` has no
//! momentum).
//!
//! For every parameter `θ` with a gradient `g`, [`OptimiserKind::Sgd`] is `torch.optim.SGD`
//! (`maximize=False`):
//!
//! ```text
//! g ← g + wd·θ                              weight decay added to the gradient
//! b ← g                 on the first step   (the buffer is a copy of g, no dampening)
//! b ← μ·b + (1 − τ)·g   afterwards          momentum μ, dampening τ
//! g ← g + μ·b  (Nesterov)   or   g ← b
//! θ ← θ − lr·g
//! ```
//!
//! and [`OptimiserKind::Adam`] / [`OptimiserKind::AdamW`] are `torch.optim.Adam` / `AdamW`
//! (no AMSGrad), with `t` the parameter's own step count:
//!
//! ```text
//! g ← g + wd·θ            (Adam: L2 added to the gradient)
//! θ ← θ·(1 − lr·wd)       (AdamW: decoupled decay)
//! m ← β₁·m + (1 − β₁)·g,   v ← β₂·v + (1 − β₂)·g²      m, v start at 0
//! θ ← θ − (lr / (1 − β₁ᵗ))·m / (√v / √(1 − β₂ᵗ) + ε)
//! ```
//!
//! Parameters without a gradient are left alone (no decay, no state update), as PyTorch skips
//! `p.grad is None`. Each operation is an element-wise candle op in the parameter's dtype, so
//! the update is deterministic and works on any device. The state (momentum buffers, moment
//! estimates, step counts) goes into training checkpoints under the slot names of
//! [`Optimiser::state_tensors`]. [`learning_rate`] gives the rate of a step of a stage:
//! `ExponentialLR` stepped once per epoch (`lr_e = lr₀·γ^e`, the reference) or a per-step half
//! cosine, either after an optional linear warm-up.

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::config::{LrSchedule, OptimiserConfig, OptimiserKind};
use crate::{Error, Result};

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

pub use apr_model::checkpoint::{
    SLOT_ADAM_STEP, SLOT_EXP_AVG, SLOT_EXP_AVG_SQ, SLOT_MOMENTUM, SLOTS,
};

/// The state of one parameter.
#[derive(Debug, Clone)]
enum ParamState {
    /// SGD's momentum buffer.
    Momentum(Tensor),
    /// Adam's moment averages and step count.
    Adam { m: Tensor, v: Tensor, t: u64 },
}

/// SGD, Adam or AdamW with per-parameter state keyed by parameter name; see the module docs.
#[derive(Debug, Clone)]
pub struct Optimiser {
    config: OptimiserConfig,
    state: BTreeMap<String, ParamState>,
}

impl Optimiser {
    /// An optimiser with empty state.
    pub fn new(config: &OptimiserConfig) -> Optimiser {
        Optimiser {
            config: config.clone(),
            state: BTreeMap::new(),
        }
    }

    /// The settings.
    pub fn config(&self) -> &OptimiserConfig {
        &self.config
    }

    /// The slots this optimiser's kind keeps per parameter.
    pub fn slots(&self) -> &'static [&'static str] {
        match self.config.kind {
            OptimiserKind::Sgd if self.config.momentum != 0.0 => &[SLOT_MOMENTUM],
            OptimiserKind::Sgd => &[],
            OptimiserKind::Adam | OptimiserKind::AdamW => {
                &[SLOT_EXP_AVG, SLOT_EXP_AVG_SQ, SLOT_ADAM_STEP]
            }
        }
    }

    /// One step at learning rate `lr` over `params` (name, variable) with the gradients of
    /// `grads`; returns the number of parameters updated.
    pub fn step(&mut self, params: &[(String, Var)], grads: &GradStore, lr: f64) -> Result<usize> {
        let mut updated = 0;
        for (name, var) in params {
            let Some(grad) = grads.get(var.as_tensor()) else {
                continue;
            };
            let theta = var.as_tensor().detach();
            let g = grad.detach();
            let next = match self.config.kind {
                OptimiserKind::Sgd => self.sgd(name, theta, g, lr)?,
                OptimiserKind::Adam | OptimiserKind::AdamW => self.adam(name, theta, g, lr)?,
            };
            var.set(&next)?;
            updated += 1;
        }
        Ok(updated)
    }

    fn sgd(&mut self, name: &str, theta: Tensor, mut g: Tensor, lr: f64) -> Result<Tensor> {
        let c = &self.config;
        if c.weight_decay != 0.0 {
            g = (g + (&theta * c.weight_decay)?)?;
        }
        if c.momentum != 0.0 {
            let b = match self.state.get(name) {
                Some(ParamState::Momentum(b)) => {
                    let b = (b * c.momentum)?;
                    if c.dampening != 0.0 {
                        (b + (&g * (1.0 - c.dampening))?)?
                    } else {
                        (b + &g)?
                    }
                }
                _ => g.copy()?,
            };
            g = if c.nesterov {
                (g + (&b * c.momentum)?)?
            } else {
                b.clone()
            };
            self.state.insert(name.to_string(), ParamState::Momentum(b));
        }
        Ok((theta - (g * lr)?)?)
    }

    fn adam(&mut self, name: &str, mut theta: Tensor, mut g: Tensor, lr: f64) -> Result<Tensor> {
        let c = &self.config;
        if c.weight_decay != 0.0 {
            if c.kind == OptimiserKind::AdamW {
                theta = (theta * (1.0 - lr * c.weight_decay))?;
            } else {
                g = (g + (&theta * c.weight_decay)?)?;
            }
        }
        let (m, v, t) = match self.state.get(name) {
            Some(ParamState::Adam { m, v, t }) => (m.clone(), v.clone(), *t),
            _ => (g.zeros_like()?, g.zeros_like()?, 0),
        };
        let t = t + 1;
        let m = ((m * c.beta1)? + (&g * (1.0 - c.beta1))?)?;
        let v = ((v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
        let bias1 = 1.0 - c.beta1.powf(t as f64);
        let bias2 = 1.0 - c.beta2.powf(t as f64);
        let denom = ((v.sqrt()? / bias2.sqrt())? + c.eps)?;
        let next = (theta - ((&m / denom)? * (lr / bias1))?)?;
        self.state
            .insert(name.to_string(), ParamState::Adam { m, v, t });
        Ok(next)
    }

    /// The state as named tensors, `<slot>.<parameter>` with the slots of [`Optimiser::slots`]
    /// (for checkpoints; SGD's are the `momentum.<name>` buffers of earlier checkpoints).
    pub fn state_tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        for (name, s) in &self.state {
            match s {
                ParamState::Momentum(b) => out.push((format!("{SLOT_MOMENTUM}.{name}"), b.clone())),
                ParamState::Adam { m, v, t } => {
                    out.push((format!("{SLOT_EXP_AVG}.{name}"), m.clone()));
                    out.push((format!("{SLOT_EXP_AVG_SQ}.{name}"), v.clone()));
                    let step = Tensor::new(*t as f64, m.device())?;
                    out.push((format!("{SLOT_ADAM_STEP}.{name}"), step));
                }
            }
        }
        Ok(out)
    }

    /// Replaces the state with `tensors` as [`Optimiser::state_tensors`] names them (from a
    /// checkpoint whose shapes were checked against the model). A slot that this kind does not
    /// keep, or a parameter with only part of its slots, is an error naming the tensor.
    pub fn set_state(&mut self, tensors: &BTreeMap<String, Tensor>) -> Result<()> {
        let kind = format!("{:?}", self.config.kind).to_lowercase();
        let bad = |key: &str, reason: &str| {
            Error::config(
                "optimiser.kind",
                &kind,
                format!("the optimiser state tensor `{key}` {reason}"),
            )
        };
        let slots = self.slots();
        let mut params: BTreeMap<&str, BTreeMap<&str, &Tensor>> = BTreeMap::new();
        for (key, t) in tensors {
            let (slot, name) = key
                .split_once('.')
                .ok_or_else(|| bad(key, "not of the form <slot>.<parameter>"))?;
            if !slots.contains(&slot) {
                return Err(bad(key, "is not kept by this optimiser kind"));
            }
            params.entry(name).or_default().insert(slot, t);
        }
        let mut state = BTreeMap::new();
        for (name, have) in params {
            let missing = slots.iter().find(|s| !have.contains_key(*s));
            if let Some(s) = missing {
                return Err(bad(
                    &format!("{s}.{name}"),
                    "is missing beside the other slots",
                ));
            }
            let s = match self.config.kind {
                OptimiserKind::Sgd => ParamState::Momentum(have[SLOT_MOMENTUM].clone()),
                OptimiserKind::Adam | OptimiserKind::AdamW => {
                    let step = have[SLOT_ADAM_STEP]
                        .to_dtype(candle_core::DType::F64)?
                        .to_scalar::<f64>()?;
                    if !(step >= 1.0 && step.fract() == 0.0 && step < 2f64.powi(53)) {
                        return Err(bad(
                            &format!("{SLOT_ADAM_STEP}.{name}"),
                            "must be a whole number of steps, at least 1",
                        ));
                    }
                    ParamState::Adam {
                        m: have[SLOT_EXP_AVG].clone(),
                        v: have[SLOT_EXP_AVG_SQ].clone(),
                        t: step as u64,
                    }
                }
            };
            state.insert(name.to_string(), s);
        }
        self.state = state;
        Ok(())
    }

    /// Whether any parameter has state.
    pub fn is_empty(&self) -> bool {
        self.state.is_empty()
    }

    /// Forgets all state (a new stage starts from the weights only).
    pub fn reset(&mut self) {
        self.state.clear();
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

    fn slot(opt: &Optimiser, key: &str) -> Vec<f64> {
        let all = opt.state_tensors().unwrap();
        let (_, t) = all.iter().find(|(k, _)| k == key).expect(key);
        t.flatten_all().unwrap().to_vec1().unwrap()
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
        let mut opt = Optimiser::new(&OptimiserConfig::default());
        let params = vec![("theta".to_string(), theta.clone())];
        let expected = [
            ([2.0001, -12.0002], [0.79999, -0.79998]),
            ([3.200139999, -14.400119998], [0.4799760001, 0.6400319998]),
            ([3.520111997, -7.679839996], [0.1279648004, 1.4080159994]),
        ];
        for (b, t) in expected {
            opt.step(&params, &grads(&theta, &c), 0.1).unwrap();
            close(&slot(&opt, "momentum.theta"), &b);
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
        let mut opt = Optimiser::new(&cfg);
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
        let mut opt = Optimiser::new(&cfg);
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
        assert!(
            opt.state_tensors()
                .unwrap()
                .iter()
                .all(|(k, _)| !k.ends_with(".o"))
        );
        opt.reset();
        assert!(opt.is_empty());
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
        Optimiser::new(&OptimiserConfig::default())
            .step(&[("x".to_string(), t32.clone())], &g, 0.1)
            .unwrap();
        assert_eq!(t32.dtype(), DType::F32);
        let v: Vec<f32> = t32.as_tensor().to_vec1().unwrap();
        assert!((v[0] - (1.0 - 0.1 * 2.0001)).abs() < 1e-7);
    }

    /// Three steps of `torch.optim.Adam` / `AdamW([θ], lr=0.1, betas=(0.9, 0.999), eps=1e-8,
    /// weight_decay=1e-2)` on the loss above from θ = (1, −2), in float64: θ, `exp_avg` and
    /// `exp_avg_sq` after each step as PyTorch 2.16 printed them (`foreach=False`).
    #[test]
    fn adam_and_adamw_match_pytorch() {
        type Row = ([f64; 2], [f64; 2], [f64; 2]);
        let adam: [Row; 3] = [
            (
                [0.900000000497512, -1.90000000008319],
                [0.201, -1.202],
                [0.0040401, 0.1444804],
            ),
            (
                [0.800412228686715, -1.80016648577849],
                [0.3618000001, -2.22370000005],
                [0.007308540903618, 0.274729480611419],
            ),
            (
                [0.701586272938277, -1.70062339153561],
                [0.48650285805603, -3.08323005799787],
                [0.00988956176144616, 0.391505524670651],
            ),
        ];
        let adamw: [Row; 3] = [
            (
                [0.8990000005, -1.89800000008333],
                [0.2, -1.2],
                [0.004, 0.144],
            ),
            (
                [0.798519027168522, -1.79627258830796],
                [0.3598000001, -2.21880000005],
                [0.00722880400359601, 0.273542544011388],
            ),
            (
                [0.698911183158232, -1.69494451387483],
                [0.483523805523704, -3.07468355302978],
                [0.00977210574659306, 0.389426429081614],
            ),
        ];
        for (kind, rows) in [(OptimiserKind::Adam, adam), (OptimiserKind::AdamW, adamw)] {
            let cfg = OptimiserConfig {
                kind,
                weight_decay: 1e-2,
                ..OptimiserConfig::default()
            };
            let theta = var(&[1.0, -2.0]);
            let params = vec![("theta".to_string(), theta.clone())];
            let mut opt = Optimiser::new(&cfg);
            for (step, (t, m, v)) in rows.iter().enumerate() {
                opt.step(&params, &grads(&theta, &[1.0, 3.0]), 0.1).unwrap();
                close(&values(&theta), t);
                close(&slot(&opt, "exp_avg.theta"), m);
                close(&slot(&opt, "exp_avg_sq.theta"), v);
                assert_eq!(slot(&opt, "adam_step.theta"), vec![(step + 1) as f64]);
            }
        }
    }

    /// The state written to a checkpoint and read back continues exactly as if never saved;
    /// a slot of another kind, a missing slot or a bad step count is refused.
    #[test]
    fn state_round_trips_and_bad_state_is_refused() {
        for kind in [
            OptimiserKind::Sgd,
            OptimiserKind::Adam,
            OptimiserKind::AdamW,
        ] {
            let cfg = OptimiserConfig {
                kind,
                ..OptimiserConfig::default()
            };
            let a = var(&[1.0, -2.0]);
            let b = var(&[0.5, 0.25]);
            let pa = vec![("theta".to_string(), a.clone())];
            let pb = vec![("theta".to_string(), b.clone())];
            let mut oa = Optimiser::new(&cfg);
            oa.step(&pa, &grads(&a, &[1.0, 3.0]), 0.1).unwrap();
            b.set(a.as_tensor()).unwrap();
            let saved: BTreeMap<String, Tensor> = oa.state_tensors().unwrap().into_iter().collect();
            assert_eq!(saved.len(), oa.slots().len());
            let mut ob = Optimiser::new(&cfg);
            ob.set_state(&saved).unwrap();
            for _ in 0..2 {
                oa.step(&pa, &grads(&a, &[1.0, 3.0]), 0.1).unwrap();
                ob.step(&pb, &grads(&b, &[1.0, 3.0]), 0.1).unwrap();
            }
            assert_eq!(values(&a), values(&b), "{kind:?}");
        }
        let adam = Optimiser::new(&OptimiserConfig {
            kind: OptimiserKind::Adam,
            ..OptimiserConfig::default()
        });
        let dev = Device::Cpu;
        let z = Tensor::zeros(2, DType::F64, &dev).unwrap();
        let one = |k: &str, t: &Tensor| BTreeMap::from([(k.to_string(), t.clone())]);
        let err = adam
            .clone()
            .set_state(&one("momentum.theta", &z))
            .unwrap_err();
        assert!(err.to_string().contains("momentum.theta"), "{err}");
        let err = adam
            .clone()
            .set_state(&one("exp_avg.theta", &z))
            .unwrap_err();
        assert!(err.to_string().contains("exp_avg_sq.theta"), "{err}");
        let mut full = BTreeMap::from([
            ("exp_avg.theta".to_string(), z.clone()),
            ("exp_avg_sq.theta".to_string(), z.clone()),
            (
                "adam_step.theta".to_string(),
                Tensor::new(0.5f64, &dev).unwrap(),
            ),
        ]);
        let err = adam.clone().set_state(&full).unwrap_err();
        assert!(err.to_string().contains("whole number"), "{err}");
        full.insert(
            "adam_step.theta".to_string(),
            Tensor::new(3.0f64, &dev).unwrap(),
        );
        adam.clone().set_state(&full).unwrap();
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
