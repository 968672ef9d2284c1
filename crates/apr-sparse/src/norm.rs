//! Batch normalisation over sparse features (`MinkowskiBatchNorm` = PyTorch `BatchNorm1d` on the
//! `[N, C]` feature matrix; FCGF `model/common.py`).
//!
//! Training mode normalises with the batch mean and the biased batch variance and updates the
//! running statistics with PyTorch's momentum convention,
//! `running ← (1 − m)·running + m·batch`, using the *unbiased* variance `var·N/(N − 1)` for
//! `running_var`. Evaluation mode uses the running statistics. Variables follow PyTorch's names
//! under the `bn` prefix MinkowskiEngine adds: `bn.weight`, `bn.bias`, `bn.running_mean`,
//! `bn.running_var` (PyTorch's `num_batches_tracked` is not kept: it only matters when the
//! momentum is `None`).
//!
//! The training-mode forward and backward are fused CPU kernels (a [`CustomOp3`] of
//! `(x, γ, β)`); per-channel sums run over fixed 1024-row chunks in `f64` and are combined in
//! chunk order, so results do not depend on the thread count. [`batch_norm_train_composed`]
//! is the candle-ops oracle.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor, Var};
use candle_nn::{Init, VarBuilder};
use rayon::prelude::*;

use crate::kernels::Real;
use crate::pointwise::channel_affine;
use crate::simd::vectorized;
use crate::storage;
use crate::tensor::SparseTensor;
use crate::{Error, Result};

const CHUNK_ROWS: usize = 1024;

/// Momentum and epsilon of a [`BatchNorm`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchNormConfig {
    /// Weight of the batch statistic in the running average (PyTorch convention) \[1\].
    pub momentum: f64,
    /// Added to the variance before the square root \[1\].
    pub eps: f64,
}

impl Default for BatchNormConfig {
    /// FCGF's `bn_momentum = 0.05` (its `config.py`) and PyTorch's `eps = 1e-5`.
    fn default() -> Self {
        BatchNormConfig {
            momentum: 0.05,
            eps: 1e-5,
        }
    }
}

/// Per-channel mean and biased variance, as `f64`.
#[derive(Debug, Clone)]
struct Stats {
    mean: Vec<f64>,
    var: Vec<f64>,
}

/// Σ over rows of `f(row)` per channel, over fixed chunks combined in order.
fn column_sums<T: Real>(n: usize, c: usize, f: impl Fn(usize, &mut [f64]) + Sync) -> Vec<f64> {
    let parts: Vec<Vec<f64>> = (0..n.div_ceil(CHUNK_ROWS))
        .into_par_iter()
        .map(|chunk| {
            let mut acc = vec![0.0; c];
            vectorized(|| {
                for r in chunk * CHUNK_ROWS..((chunk + 1) * CHUNK_ROWS).min(n) {
                    f(r, &mut acc);
                }
            });
            acc
        })
        .collect();
    let mut total = vec![0.0; c];
    for p in parts {
        for (t, v) in total.iter_mut().zip(p) {
            *t += v;
        }
    }
    total
}

fn stats<T: Real>(x: &[T], n: usize, c: usize) -> Stats {
    let sums = column_sums::<T>(n, c, |r, acc| {
        for (a, &v) in acc.iter_mut().zip(&x[r * c..(r + 1) * c]) {
            *a += v.to64();
        }
    });
    let mean: Vec<f64> = sums.iter().map(|s| s / n as f64).collect();
    let sq = column_sums::<T>(n, c, |r, acc| {
        for ((a, &v), m) in acc.iter_mut().zip(&x[r * c..(r + 1) * c]).zip(&mean) {
            let d = v.to64() - m;
            *a += d * d;
        }
    });
    let var = sq.iter().map(|s| s / n as f64).collect();
    Stats { mean, var }
}

/// `y = (x − μ)/√(σ² + ε)·γ + β` with batch statistics, followed by a ReLU when `relu`;
/// remembers the statistics for the running update and the backward pass.
#[derive(Debug, Clone)]
struct BatchNormTrainOp {
    eps: f64,
    relu: bool,
    stats: Arc<Mutex<Option<Stats>>>,
}

impl BatchNormTrainOp {
    fn fwd<T: Real>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<Vec<T>> {
        let (n, c) = l1.shape().dims2()?;
        let x = storage::contiguous::<T>(s1, l1, &"apr-sparse batch norm: features")?;
        let g = storage::contiguous::<T>(s2, l2, &"apr-sparse batch norm: weight")?;
        let b = storage::contiguous::<T>(s3, l3, &"apr-sparse batch norm: bias")?;
        if g.len() != c || b.len() != c {
            candle_core::bail!(
                "apr-sparse batch norm: weight/bias length differs from {c} channels"
            );
        }
        let st = stats(x, n, c);
        let scale: Vec<f64> = (0..c)
            .map(|j| g[j].to64() / (st.var[j] + self.eps).sqrt())
            .collect();
        let shift: Vec<f64> = (0..c)
            .map(|j| b[j].to64() - st.mean[j] * scale[j])
            .collect();
        let relu = self.relu;
        let mut y = vec![T::default(); n * c];
        y.par_chunks_mut(CHUNK_ROWS * c.max(1))
            .enumerate()
            .for_each(|(chunk, out)| {
                let r0 = chunk * CHUNK_ROWS;
                let xs = &x[r0 * c..r0 * c + out.len()];
                vectorized(|| {
                    for (row, xr) in out.chunks_exact_mut(c).zip(xs.chunks_exact(c)) {
                        for (((o, &v), &a), &b) in row.iter_mut().zip(xr).zip(&scale).zip(&shift) {
                            *o = T::from64(v.to64() * a + b);
                        }
                        if relu {
                            // The ReLU of the rounded output, exactly as a separate op.
                            for o in row.iter_mut() {
                                *o = if *o > T::default() { *o } else { T::default() };
                            }
                        }
                    }
                })
            });
        *self.stats.lock().unwrap_or_else(|e| e.into_inner()) = Some(st);
        Ok(y)
    }
}

impl CustomOp3 for BatchNormTrainOp {
    fn name(&self) -> &'static str {
        "apr-sparse-batch-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let shape = l1.shape().clone();
        let out = storage::by_float_type!(s1, "apr-sparse batch norm", |T| self
            .fwd::<T>(s1, l1, s2, l2, s3, l3));
        Ok((out, shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let st = self
            .stats
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
            .ok_or_else(|| candle_core::Error::Msg("batch norm backward before forward".into()))?;
        let (n, c) = x.dims2()?;
        let op = BatchNormBackwardOp {
            eps: self.eps,
            stats: st,
            relu_output: if self.relu {
                Some(y.contiguous()?)
            } else {
                None
            },
        };
        let all = x.apply_op3_no_bwd(gamma, &grad.contiguous()?, &op)?;
        let dx = all.narrow(0, 0, n)?;
        let dgamma = all.narrow(0, n, 1)?.reshape(c)?;
        let dbeta = all.narrow(0, n + 1, 1)?.reshape(c)?;
        Ok((Some(dx), Some(dgamma), Some(dbeta)))
    }
}

/// From `(x, γ, ∂L/∂y)`: rows `0..N` are `∂L/∂x`, row `N` is `∂L/∂γ`, row `N + 1` `∂L/∂β`.
/// With `relu_output` (the fused ReLU's output), `∂L/∂y` is first masked by `y > 0`.
#[derive(Debug, Clone)]
struct BatchNormBackwardOp {
    eps: f64,
    stats: Stats,
    relu_output: Option<Tensor>,
}

impl BatchNormBackwardOp {
    fn run<T: Real>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<Vec<T>> {
        let (n, c) = l1.shape().dims2()?;
        let x = storage::contiguous::<T>(s1, l1, &"apr-sparse batch norm: features")?;
        let g = storage::contiguous::<T>(s2, l2, &"apr-sparse batch norm: weight")?;
        let dy = storage::contiguous::<T>(s3, l3, &"apr-sparse batch norm: output gradient")?;
        let masked: Vec<T>;
        let dy = match &self.relu_output {
            None => dy,
            Some(y) => {
                masked = storage::with_slice::<T, _>(y, &"apr-sparse batch norm: output", |y| {
                    if y.len() != dy.len() {
                        candle_core::bail!(
                            "apr-sparse batch norm: output and gradient differ in size"
                        );
                    }
                    Ok(crate::pointwise::relu_mask(dy, y))
                })?;
                &masked
            }
        };
        let st = &self.stats;
        let inv: Vec<f64> = st.var.iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect();
        // Σ dy and Σ dy·(x − μ) per channel in one pass (chunk sums of 2C values, in order).
        let sums = column_sums::<T>(n, 2 * c, |r, acc| {
            let (ab, ag) = acc.split_at_mut(c);
            let dyr = &dy[r * c..(r + 1) * c];
            let xr = &x[r * c..(r + 1) * c];
            for ((((b, g), &d), &v), &m) in ab.iter_mut().zip(ag).zip(dyr).zip(xr).zip(&st.mean) {
                let d = d.to64();
                *b += d;
                *g += d * (v.to64() - m);
            }
        });
        let dbeta = &sums[..c];
        let dgamma: Vec<f64> = sums[c..].iter().zip(&inv).map(|(s, i)| s * i).collect();
        // ∂L/∂x = γ·inv·(dy − mean(dy) − x̂·mean(dy·x̂)) = k1·dy + k2·x + k3 per channel.
        let nf = n as f64;
        let mut k1 = vec![0.0; c];
        let mut k2 = vec![0.0; c];
        let mut k3 = vec![0.0; c];
        for j in 0..c {
            let gi = g[j].to64() * inv[j];
            let mg = dgamma[j] / nf;
            let mb = dbeta[j] / nf;
            k1[j] = gi;
            k2[j] = -gi * inv[j] * mg;
            k3[j] = gi * (st.mean[j] * inv[j] * mg - mb);
        }
        let mut out = vec![T::default(); (n + 2) * c];
        let (dx, tail) = out.split_at_mut(n * c);
        dx.par_chunks_mut(CHUNK_ROWS * c.max(1))
            .enumerate()
            .for_each(|(chunk, block)| {
                let e0 = chunk * CHUNK_ROWS * c;
                let dys = &dy[e0..e0 + block.len()];
                let xs = &x[e0..e0 + block.len()];
                for ((row, dyr), xr) in block
                    .chunks_exact_mut(c)
                    .zip(dys.chunks_exact(c))
                    .zip(xs.chunks_exact(c))
                {
                    for (((((o, &d), &v), &a), &b), &k) in
                        row.iter_mut().zip(dyr).zip(xr).zip(&k1).zip(&k2).zip(&k3)
                    {
                        *o = T::from64(a * d.to64() + b * v.to64() + k);
                    }
                }
            });
        for j in 0..c {
            tail[j] = T::from64(dgamma[j]);
            tail[c + j] = T::from64(dbeta[j]);
        }
        Ok(out)
    }
}

impl CustomOp3 for BatchNormBackwardOp {
    fn name(&self) -> &'static str {
        "apr-sparse-batch-norm-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (n, c) = l1.shape().dims2()?;
        let shape = Shape::from((n + 2, c));
        let out = storage::by_float_type!(s1, "apr-sparse batch norm backward", |T| self
            .run::<T>(s1, l1, s2, l2, s3, l3));
        Ok((out, shape))
    }
}

/// Training-mode batch norm composed from candle ops (the oracle of the fused kernel).
///
/// # Shapes
/// * `x`: `[N, C]`, `gamma`, `beta`: `[C]`; result `[N, C]`
pub fn batch_norm_train_composed(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
) -> Result<Tensor> {
    let mean = x.mean_keepdim(0)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(0)?;
    let inv = (var + eps)?.sqrt()?.recip()?;
    Ok(xc
        .broadcast_mul(&inv)?
        .broadcast_mul(gamma)?
        .broadcast_add(beta)?)
}

/// PyTorch's `InstanceNorm1d(C)` on the `[1, C, N]` view of `[N, C]` features (no affine
/// parameters, no running statistics; Predator's "BatchNormBlock"): per channel over the rows,
/// `(x − μ)/√(σ² + ε)` with the biased variance. It is the training-mode batch norm's fused
/// kernel with `γ = 1`, `β = 0`, so it shares that kernel's backward and determinism.
///
/// # Shapes
/// * `x`: `[N, C]`; result `[N, C]`
pub fn instance_norm(x: &Tensor, eps: f64) -> Result<Tensor> {
    let d = x.dims();
    if d.len() != 2 {
        return Err(Error::shape("instance norm input", "[N, C]", d));
    }
    let ones = Tensor::ones(d[1], x.dtype(), x.device())?;
    let zeros = Tensor::zeros(d[1], x.dtype(), x.device())?;
    let op = BatchNormTrainOp {
        eps,
        relu: false,
        stats: Arc::new(Mutex::new(None)),
    };
    Ok(x.contiguous()?.apply_op3(&ones, &zeros, op)?)
}

/// Batch normalisation with running statistics; see the module docs.
#[derive(Debug, Clone)]
pub struct BatchNorm {
    num_features: usize,
    config: BatchNormConfig,
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
}

impl BatchNorm {
    /// Creates (or loads) `bn.weight` (1), `bn.bias` (0), `bn.running_mean` (0) and
    /// `bn.running_var` (1) under `vb`.
    pub fn new(
        num_features: usize,
        config: BatchNormConfig,
        vb: VarBuilder<'_>,
    ) -> Result<BatchNorm> {
        if num_features == 0 {
            return Err(Error::invalid("num_features", 0, "must be positive"));
        }
        if !(0.0..=1.0).contains(&config.momentum) {
            return Err(Error::invalid(
                "momentum",
                config.momentum,
                "must be in [0, 1]",
            ));
        }
        if !(config.eps > 0.0 && config.eps.is_finite()) {
            return Err(Error::invalid(
                "eps",
                config.eps,
                "must be positive and finite",
            ));
        }
        let vb = vb.pp("bn");
        let weight = vb.get_with_hints(num_features, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(num_features, "bias", Init::Const(0.0))?;
        let running_mean = Var::from_tensor(&vb.get_with_hints(
            num_features,
            "running_mean",
            Init::Const(0.0),
        )?)?;
        let running_var =
            Var::from_tensor(&vb.get_with_hints(num_features, "running_var", Init::Const(1.0))?)?;
        Ok(BatchNorm {
            num_features,
            config,
            weight,
            bias,
            running_mean,
            running_var,
        })
    }

    /// The affine scale `γ`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The affine shift `β`.
    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// The running mean.
    pub fn running_mean(&self) -> &Tensor {
        self.running_mean.as_tensor()
    }

    /// The running (unbiased) variance.
    pub fn running_var(&self) -> &Tensor {
        self.running_var.as_tensor()
    }

    /// Normalises a feature matrix; in training mode also updates the running statistics.
    ///
    /// # Shapes
    /// * `x`: `[N, C]` with `N ≥ 2` in training mode; result `[N, C]`
    pub fn forward_features(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.features(x, train, false)
    }

    /// `max(BN(x), 0)` on a feature matrix; in training mode one fused op whose backward
    /// masks the gradient by the output (the same values and gradients, bit for bit, as
    /// [`BatchNorm::forward_features`] followed by [`crate::pointwise::relu`]).
    ///
    /// # Shapes
    /// * `x`: `[N, C]` with `N ≥ 2` in training mode; result `[N, C]`
    pub fn forward_features_relu(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.features(x, train, true)
    }

    fn features(&self, x: &Tensor, train: bool, relu: bool) -> Result<Tensor> {
        let d = x.dims();
        if d.len() != 2 || d[1] != self.num_features {
            return Err(Error::shape(
                "batch norm input",
                format!("[N, {}]", self.num_features),
                d,
            ));
        }
        if !train {
            let inv = (self.running_var.as_tensor() + self.config.eps)?
                .sqrt()?
                .recip()?;
            let scale = (&self.weight * inv)?;
            let shift = (&self.bias - (self.running_mean.as_tensor() * &scale)?)?;
            let y = channel_affine(x, &scale, &shift)?;
            return Ok(if relu { crate::pointwise::relu(&y)? } else { y });
        }
        let n = d[0];
        if n < 2 {
            return Err(Error::invalid(
                "batch size",
                n,
                "training-mode batch norm needs at least 2 rows",
            ));
        }
        let op = BatchNormTrainOp {
            eps: self.config.eps,
            relu,
            stats: Arc::new(Mutex::new(None)),
        };
        let stats = op.stats.clone();
        let y = x.contiguous()?.apply_op3(&self.weight, &self.bias, op)?;
        let st = stats
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
            .ok_or_else(|| Error::invalid("batch norm", "forward", "produced no statistics"))?;
        let m = self.config.momentum;
        let unbias = n as f64 / (n as f64 - 1.0);
        let dtype = self.running_mean.dtype();
        let dev = self.running_mean.device();
        let mean = Tensor::from_vec(st.mean, self.num_features, dev)?.to_dtype(dtype)?;
        let var = Tensor::from_vec(st.var, self.num_features, dev)?.to_dtype(dtype)?;
        let rm = ((self.running_mean.as_tensor().detach() * (1.0 - m))? + (mean * m)?)?;
        let rv = ((self.running_var.as_tensor().detach() * (1.0 - m))? + (var * (m * unbias))?)?;
        self.running_mean.set(&rm)?;
        self.running_var.set(&rv)?;
        Ok(y)
    }

    /// [`BatchNorm::forward_features`] on a sparse tensor's features.
    ///
    /// # Shapes
    /// * `x`: features `[N, C]`; result: features `[N, C]` on the same coordinates
    pub fn forward(&self, x: &SparseTensor, train: bool) -> Result<SparseTensor> {
        x.with_features(self.forward_features(x.features(), train)?)
    }

    /// [`BatchNorm::forward_features_relu`] on a sparse tensor's features.
    ///
    /// # Shapes
    /// * `x`: features `[N, C]`; result: features `[N, C]` on the same coordinates
    pub fn forward_relu(&self, x: &SparseTensor, train: bool) -> Result<SparseTensor> {
        x.with_features(self.forward_features_relu(x.features(), train)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::max_abs_diff;
    use candle_core::{DType, Device};

    #[test]
    fn instance_norm_is_the_composed_normalisation_without_affine() {
        let d = Device::Cpu;
        let v: Vec<f64> = (0..7 * 5)
            .map(|i| ((i * 37 % 11) as f64 - 4.0) * 0.3)
            .collect();
        let x = Var::from_vec(v, (7, 5), &d).unwrap();
        let y = instance_norm(x.as_tensor(), 1e-5).unwrap();
        let (one, zero) = (
            Tensor::ones(5, DType::F64, &d).unwrap(),
            Tensor::zeros(5, DType::F64, &d).unwrap(),
        );
        let want = batch_norm_train_composed(x.as_tensor(), &one, &zero, 1e-5).unwrap();
        assert!(max_abs_diff(&y, &want) < 1e-12);
        let r =
            Tensor::from_vec((0..35).map(|i| (i % 4) as f64 - 1.5).collect(), (7, 5), &d).unwrap();
        let g = y.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
        let gw = want.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
        let (a, b) = (
            g.get(x.as_tensor()).unwrap(),
            gw.get(x.as_tensor()).unwrap(),
        );
        assert!(max_abs_diff(b, &b.zeros_like().unwrap()) > 1e-3);
        assert!(max_abs_diff(a, b) < 1e-12);
        assert!(instance_norm(&x.as_tensor().flatten_all().unwrap(), 1e-5).is_err());
    }
}
