//! The asymmetric decoder: a per-point MLP over a feature matrix (FCGF_APR `model/mlp.py`; APR
//! paper §4.2 "Asymmetrical Design", `O_i = D_asym(f_i)`).

use apr_sparse::dense::{Activation, linear};
use apr_sparse::{BatchNorm, BatchNormConfig};
use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

use crate::config::{AsymmetricConfig, OffsetMode};
use crate::{Error, Result};

/// A dense affine layer `y = x·Wᵀ + b` with PyTorch's `nn.Linear` initialisation: weight and
/// bias uniform in `±1/√in_features` (Kaiming-uniform with `a = √5`). Through
/// `apr_sparse::seeded_var_builder` the draw is reproducible. Variables: `weight`
/// `[out, in]`, `bias` `[out]` (PyTorch's names and layout). The forward is
/// `apr_sparse::dense::linear`, one fused op with the optional ReLU.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
    in_features: usize,
    out_features: usize,
}

impl Linear {
    /// Creates (or loads) `weight` and `bias` under `vb`.
    pub fn new(in_features: usize, out_features: usize, vb: VarBuilder<'_>) -> Result<Linear> {
        if in_features == 0 || out_features == 0 {
            return Err(Error::invalid(
                "in_features/out_features",
                format!("{in_features}/{out_features}"),
                "must be positive",
            ));
        }
        let bound = 1.0 / (in_features as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let weight = vb.get_with_hints((out_features, in_features), "weight", init)?;
        let bias = vb.get_with_hints(out_features, "bias", init)?;
        Ok(Linear {
            weight,
            bias,
            in_features,
            out_features,
        })
    }

    /// Number of parameters of a layer of this size.
    pub fn num_parameters(in_features: usize, out_features: usize) -> usize {
        in_features * out_features + out_features
    }

    /// `x·Wᵀ + b`.
    ///
    /// # Shapes
    /// * `x`: `[N, in_features]`; result `[N, out_features]`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, Activation::Identity)
    }

    /// `act(x·Wᵀ + b)`, fused.
    ///
    /// # Shapes
    /// * `x`: `[N, in_features]`; result `[N, out_features]`
    pub fn forward_with(&self, x: &Tensor, activation: Activation) -> Result<Tensor> {
        let d = x.dims();
        if d.len() != 2 || d[1] != self.in_features {
            return Err(Error::shape(
                "linear input",
                format!("[N, {}]", self.in_features),
                d,
            ));
        }
        Ok(linear(x, &self.weight, &self.bias, activation)?)
    }

    /// Output width.
    pub fn out_features(&self) -> usize {
        self.out_features
    }
}

/// One hidden layer: `Linear → ReLU → BatchNorm1d` (FCGF_APR's order).
#[derive(Debug, Clone)]
struct Hidden {
    linear: Linear,
    norm: BatchNorm,
}

/// The per-point MLP decoder; see [`AsymmetricConfig`].
///
/// Variables under `vb`: `linear{i}.{weight,bias}` and `norm{i}.bn.{weight,bias,running_mean,
/// running_var}` for hidden layer `i = 1, 2, …`, then `final.{weight,bias}`.
#[derive(Debug, Clone)]
pub struct MlpDecoder {
    hidden: Vec<Hidden>,
    last: Linear,
    /// The batch norm after the last layer ([`OffsetMode::ReluBatchNorm`]).
    last_norm: Option<BatchNorm>,
    offsets: OffsetMode,
    in_channels: usize,
}

impl MlpDecoder {
    /// An MLP from `in_channels` features to `num_outputs` values per point.
    pub fn new(
        config: &AsymmetricConfig,
        in_channels: usize,
        num_outputs: usize,
        vb: VarBuilder<'_>,
    ) -> Result<MlpDecoder> {
        let bn = BatchNormConfig {
            momentum: config.bn_momentum,
            eps: config.bn_eps,
        };
        let mut hidden = Vec::with_capacity(config.hidden_channels.len());
        let mut width = in_channels;
        for (i, &h) in config.hidden_channels.iter().enumerate() {
            hidden.push(Hidden {
                linear: Linear::new(width, h, vb.pp(format!("linear{}", i + 1)))?,
                norm: BatchNorm::new(h, bn, vb.pp(format!("norm{}", i + 1)))?,
            });
            width = h;
        }
        let last_norm = match config.offsets {
            OffsetMode::ReluBatchNorm => {
                Some(BatchNorm::new(num_outputs, bn, vb.pp("final_norm"))?)
            }
            _ => None,
        };
        Ok(MlpDecoder {
            hidden,
            last: Linear::new(width, num_outputs, vb.pp("final"))?,
            last_norm,
            offsets: config.offsets,
            in_channels,
        })
    }

    /// Trainable parameters (weights, biases, batch-norm `γ` and `β`; running statistics
    /// excluded) of this architecture. FCGF_APR's `GenerativeMLP_98` at 128 → 12: 201 996
    /// (counted from its layer list; docs/REFERENCES.md, the asymmetric decoder row).
    pub fn num_parameters(
        config: &AsymmetricConfig,
        in_channels: usize,
        num_outputs: usize,
    ) -> usize {
        let mut n = 0;
        let mut width = in_channels;
        for &h in &config.hidden_channels {
            n += Linear::num_parameters(width, h) + 2 * h;
            width = h;
        }
        let last_norm = match config.offsets {
            OffsetMode::ReluBatchNorm => 2 * num_outputs,
            _ => 0,
        };
        n + Linear::num_parameters(width, num_outputs) + last_norm
    }

    /// The network output of one point cloud: offsets in voxel units. Batch-norm statistics
    /// are those of the rows given, so call it once per cloud (as FCGF_APR does).
    ///
    /// # Shapes
    /// * `x`: `[N, in_channels]` (`N ≥ 2` when `train`); result `[N, num_outputs]`
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let d = x.dims();
        if d.len() != 2 || d[1] != self.in_channels {
            return Err(Error::shape(
                "asymmetric decoder input",
                format!("[N, {}]", self.in_channels),
                d,
            ));
        }
        let mut h = x.clone();
        for layer in &self.hidden {
            h = layer.linear.forward_with(&h, Activation::Relu)?;
            h = layer.norm.forward_features(&h, train)?;
        }
        let activation = match self.offsets {
            OffsetMode::NonNegative | OffsetMode::ReluBatchNorm => Activation::Relu,
            OffsetMode::Signed => Activation::Identity,
        };
        let out = self.last.forward_with(&h, activation)?;
        match &self.last_norm {
            Some(norm) => Ok(norm.forward_features(&out, train)?),
            None => Ok(out),
        }
    }
}
