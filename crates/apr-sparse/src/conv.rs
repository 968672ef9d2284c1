//! Sparse 3-D convolution: the fused candle custom op, the composed oracle, and the layer.
//!
//! [`sparse_conv`] computes `y_u = Σ_k x_{in(u,k)} · W_k` (MinkowskiEngine 0.5 semantics, as
//! FCGF's `model/resunet.py` uses them; see [`crate::kernel_map`]) as a [`CustomOp2`] of
//! `(features, weight)`: its CPU forward and both backward products are the fused kernels of
//! [`crate::kernels`]. The op only has a CPU implementation; `cuda_fwd` is candle's default (an
//! error naming the op), which is where a CUDA kernel would plug in. [`sparse_conv_composed`]
//! builds the same result from candle's `index_select`/`matmul`/`index_add`, whose autograd
//! candle provides: it is the oracle the tests compare against.

use std::sync::Arc;

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::kernel_map::{KernelMap, kernel_offsets};
use crate::kernels::{self, Element};
use crate::storage;
use crate::tensor::SparseTensor;
use crate::{Error, Result};

/// `y = conv(x, W)` on a kernel map; with `weight_transposed` the weight is read as
/// `[K, C_out, C_in]` and used transposed (this is how the input gradient runs).
#[derive(Debug, Clone)]
struct ConvOp {
    map: Arc<KernelMap>,
    weight_transposed: bool,
}

impl ConvOp {
    fn run<T: Element + candle_core::WithDType>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(Vec<T>, Shape)> {
        let (n, c_in) = l1.shape().dims2()?;
        let (k, a, b) = l2.shape().dims3()?;
        let c_out = if self.weight_transposed { a } else { b };
        let w_in = if self.weight_transposed { b } else { a };
        if n != self.map.num_in() || k != self.map.kernel_volume() || w_in != c_in {
            candle_core::bail!(
                "apr-sparse conv: features {:?} / weight {:?} do not fit a kernel map of {} inputs and {} offsets",
                l1.dims(),
                l2.dims(),
                self.map.num_in(),
                self.map.kernel_volume()
            );
        }
        let x = storage::contiguous::<T>(s1, l1, &"apr-sparse: features")?;
        let w = storage::contiguous::<T>(s2, l2, &"apr-sparse: weight")?;
        let y = kernels::conv_forward(&self.map, x, c_in, w, c_out, self.weight_transposed);
        Ok((y, Shape::from((self.map.num_out(), c_out))))
    }
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        "apr-sparse-conv"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => {
                let (y, s) = self.run::<f32>(s1, l1, s2, l2)?;
                Ok((CpuStorage::F32(y), s))
            }
            (CpuStorage::F64(_), CpuStorage::F64(_)) => {
                let (y, s) = self.run::<f64>(s1, l1, s2, l2)?;
                Ok((CpuStorage::F64(y), s))
            }
            _ => candle_core::bail!(
                "apr-sparse conv: features and weight must both be f32 or both f64, got {:?} and {:?}",
                s1.dtype(),
                s2.dtype()
            ),
        }
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        // Inputs that are neither variables nor computed from one get no gradient (e.g. the
        // constant-one input features of a network).
        let dx = if x.track_op() {
            let back = ConvOp {
                map: self.map.transposed(),
                weight_transposed: !self.weight_transposed,
            };
            Some(grad.apply_op2_no_bwd(w, &back)?)
        } else {
            None
        };
        if !w.track_op() {
            return Ok((dx, None));
        }
        let dw = if self.weight_transposed {
            // w is [K, C_out, C_in]: its gradient is the per-offset transpose of Σ xᵀ g.
            x.apply_op2_no_bwd(
                &grad,
                &WeightGradOp {
                    map: self.map.clone(),
                },
            )?
            .transpose(1, 2)?
            .contiguous()?
        } else {
            x.apply_op2_no_bwd(
                &grad,
                &WeightGradOp {
                    map: self.map.clone(),
                },
            )?
        };
        Ok((dx, Some(dw)))
    }
}

/// `∂L/∂W = Σ xᵀ g` per offset, from `(features, grad of the output)`.
#[derive(Debug, Clone)]
struct WeightGradOp {
    map: Arc<KernelMap>,
}

impl WeightGradOp {
    fn run<T: Element + candle_core::WithDType>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(Vec<T>, Shape)> {
        let (n_in, c_in) = l1.shape().dims2()?;
        let (n_out, c_out) = l2.shape().dims2()?;
        if n_in != self.map.num_in() || n_out != self.map.num_out() {
            candle_core::bail!("apr-sparse weight gradient: shapes do not fit the kernel map");
        }
        let x = storage::contiguous::<T>(s1, l1, &"apr-sparse: features")?;
        let g = storage::contiguous::<T>(s2, l2, &"apr-sparse: output gradient")?;
        let dw = kernels::conv_weight_grad(&self.map, x, c_in, g, c_out);
        Ok((dw, Shape::from((self.map.kernel_volume(), c_in, c_out))))
    }
}

impl CustomOp2 for WeightGradOp {
    fn name(&self) -> &'static str {
        "apr-sparse-conv-weight-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => {
                let (y, s) = self.run::<f32>(s1, l1, s2, l2)?;
                Ok((CpuStorage::F32(y), s))
            }
            (CpuStorage::F64(_), CpuStorage::F64(_)) => {
                let (y, s) = self.run::<f64>(s1, l1, s2, l2)?;
                Ok((CpuStorage::F64(y), s))
            }
            _ => candle_core::bail!("apr-sparse weight gradient: mixed dtypes"),
        }
    }
}

fn check_conv_args(features: &Tensor, weight: &Tensor, map: &KernelMap) -> Result<()> {
    let fd = features.dims();
    if fd.len() != 2 || fd[0] != map.num_in() {
        return Err(Error::shape(
            "features",
            format!("[{}, C_in]", map.num_in()),
            fd,
        ));
    }
    let wd = weight.dims();
    if wd.len() != 3 || wd[0] != map.kernel_volume() || wd[1] != fd[1] {
        return Err(Error::shape(
            "weight",
            format!("[{}, {}, C_out]", map.kernel_volume(), fd[1]),
            wd,
        ));
    }
    if features.dtype() != weight.dtype() || !matches!(features.dtype(), DType::F32 | DType::F64) {
        return Err(Error::invalid(
            "dtype",
            format!("{:?}/{:?}", features.dtype(), weight.dtype()),
            "features and weight must both be f32 or both f64",
        ));
    }
    Ok(())
}

/// Fused sparse convolution `[N_in, C_in] × [K, C_in, C_out] → [N_out, C_out]` on `map`
/// (differentiable in both arguments).
///
/// # Shapes
/// * `features`: `[map.num_in(), C_in]`
/// * `weight`: `[map.kernel_volume(), C_in, C_out]`
/// * result: `[map.num_out(), C_out]`
pub fn sparse_conv(features: &Tensor, weight: &Tensor, map: &Arc<KernelMap>) -> Result<Tensor> {
    check_conv_args(features, weight, map)?;
    let op = ConvOp {
        map: map.clone(),
        weight_transposed: false,
    };
    Ok(features
        .contiguous()?
        .apply_op2(&weight.contiguous()?, op)?)
}

/// The same convolution composed from candle ops (`index_select` → `matmul` → `index_add` per
/// offset); slow, kept as the oracle for [`sparse_conv`].
///
/// # Shapes
/// As [`sparse_conv`].
pub fn sparse_conv_composed(features: &Tensor, weight: &Tensor, map: &KernelMap) -> Result<Tensor> {
    check_conv_args(features, weight, map)?;
    let dev = features.device();
    let c_out = weight.dim(2)?;
    let mut y = Tensor::zeros((map.num_out(), c_out), features.dtype(), dev)?;
    for k in 0..map.kernel_volume() {
        let (ins, outs) = map.pairs(k);
        if ins.is_empty() {
            continue;
        }
        let ins = Tensor::from_slice(ins, ins.len(), dev)?;
        let outs = Tensor::from_slice(outs, outs.len(), dev)?;
        let c = features.index_select(&ins, 0)?.matmul(&weight.get(k)?)?;
        y = y.index_add(&outs, &c, 0)?;
    }
    Ok(y)
}

/// What a [`SparseConv3d`] does with the coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvKind {
    /// Stride 1, outputs on the input coordinates (`MinkowskiConvolution`, stride 1).
    Submanifold,
    /// Outputs on the coarser set of tensor stride `s_in · stride` (`MinkowskiConvolution`).
    Strided {
        /// The stride factor (≥ 2).
        stride: u32,
    },
    /// Outputs on the existing finer set of tensor stride `s_in / stride`
    /// (`MinkowskiConvolutionTranspose`, non-generative).
    Transposed {
        /// The stride factor (≥ 2).
        stride: u32,
    },
}

/// Shape of a [`SparseConv3d`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSpec {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Odd cubic kernel size `K` (1, 3, 5, …).
    pub kernel_size: u32,
    /// How outputs relate to inputs.
    pub kind: ConvKind,
    /// Whether the layer adds a bias (MinkowskiEngine's default is no bias).
    pub bias: bool,
}

impl ConvSpec {
    /// A submanifold convolution without bias.
    pub fn submanifold(in_channels: usize, out_channels: usize, kernel_size: u32) -> ConvSpec {
        ConvSpec {
            in_channels,
            out_channels,
            kernel_size,
            kind: ConvKind::Submanifold,
            bias: false,
        }
    }

    /// A strided convolution without bias.
    pub fn strided(
        in_channels: usize,
        out_channels: usize,
        kernel_size: u32,
        stride: u32,
    ) -> ConvSpec {
        ConvSpec {
            kind: ConvKind::Strided { stride },
            ..Self::submanifold(in_channels, out_channels, kernel_size)
        }
    }

    /// A transposed convolution without bias.
    pub fn transposed(
        in_channels: usize,
        out_channels: usize,
        kernel_size: u32,
        stride: u32,
    ) -> ConvSpec {
        ConvSpec {
            kind: ConvKind::Transposed { stride },
            ..Self::submanifold(in_channels, out_channels, kernel_size)
        }
    }

    /// With a bias.
    pub fn with_bias(self) -> ConvSpec {
        ConvSpec { bias: true, ..self }
    }

    /// Number of kernel offsets `K³`.
    pub fn kernel_volume(&self) -> usize {
        (self.kernel_size as usize).pow(3)
    }

    /// Whether the layer is a plain matrix product: `K = 1` and stride 1, where MinkowskiEngine
    /// stores the kernel as `[C_in, C_out]` (`use_mm`) instead of `[1, C_in, C_out]`.
    pub fn is_pointwise(&self) -> bool {
        self.kernel_size == 1 && self.kind == ConvKind::Submanifold
    }

    /// Number of trainable parameters.
    pub fn num_parameters(&self) -> usize {
        self.kernel_volume() * self.in_channels * self.out_channels
            + if self.bias { self.out_channels } else { 0 }
    }

    fn validate(&self) -> Result<()> {
        kernel_offsets(self.kernel_size)?;
        if self.in_channels == 0 || self.out_channels == 0 {
            return Err(Error::invalid(
                "channels",
                format!("{}→{}", self.in_channels, self.out_channels),
                "must be positive",
            ));
        }
        if let ConvKind::Strided { stride } | ConvKind::Transposed { stride } = self.kind
            && stride < 2
        {
            return Err(Error::invalid(
                "stride",
                stride,
                "strided and transposed convolutions need stride >= 2",
            ));
        }
        Ok(())
    }
}

/// The initialisation MinkowskiEngine 0.5 gives a convolution (`reset_parameters`):
/// `U(−b, b)` with `b = 1/√(C·K³)`, `C = C_in` (or `C_out` for a transposed convolution), for
/// the kernel and the bias alike. This is Kaiming-uniform with PyTorch's default `a = √5`;
/// FCGF's `ResUNet2` keeps it (it calls no re-initialisation).
pub fn minkowski_init(spec: &ConvSpec) -> Init {
    let fan = match spec.kind {
        ConvKind::Transposed { .. } => spec.out_channels,
        _ => spec.in_channels,
    } * spec.kernel_volume();
    let b = 1.0 / (fan as f64).sqrt();
    Init::Uniform { lo: -b, up: b }
}

/// A sparse convolution layer with MinkowskiEngine's parameter names: `kernel`
/// (`[K³, C_in, C_out]`, or `[C_in, C_out]` when [`ConvSpec::is_pointwise`]) and `bias`
/// (`[1, C_out]`).
#[derive(Debug, Clone)]
pub struct SparseConv3d {
    spec: ConvSpec,
    kernel: Tensor,
    bias: Option<Tensor>,
}

impl SparseConv3d {
    /// Creates (or loads, depending on `vb`) the layer's variables, initialised by
    /// [`minkowski_init`].
    pub fn new(spec: ConvSpec, vb: VarBuilder<'_>) -> Result<SparseConv3d> {
        spec.validate()?;
        let init = minkowski_init(&spec);
        let kernel = if spec.is_pointwise() {
            vb.get_with_hints((spec.in_channels, spec.out_channels), "kernel", init)?
        } else {
            vb.get_with_hints(
                (spec.kernel_volume(), spec.in_channels, spec.out_channels),
                "kernel",
                init,
            )?
        };
        let bias = if spec.bias {
            Some(vb.get_with_hints((1, spec.out_channels), "bias", init)?)
        } else {
            None
        };
        Ok(SparseConv3d { spec, kernel, bias })
    }

    /// The layer's shape.
    pub fn spec(&self) -> &ConvSpec {
        &self.spec
    }

    /// The kernel tensor.
    pub fn kernel(&self) -> &Tensor {
        &self.kernel
    }

    /// The bias tensor, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// The kernel map and output coordinates for input `x` (built once per coordinate
    /// manager and cached).
    fn plan(&self, x: &SparseTensor) -> Result<(Arc<KernelMap>, Arc<crate::CoordinateSet>)> {
        let m = x.manager();
        match self.spec.kind {
            ConvKind::Submanifold => Ok((
                m.submanifold_map(x.coordinate_set(), self.spec.kernel_size)?,
                x.coordinate_set().clone(),
            )),
            ConvKind::Strided { stride } => {
                let (set, map) =
                    m.strided_map(x.coordinate_set(), stride, self.spec.kernel_size)?;
                Ok((map, set))
            }
            ConvKind::Transposed { stride } => {
                let (set, map) =
                    m.transposed_map(x.coordinate_set(), stride, self.spec.kernel_size)?;
                Ok((map, set))
            }
        }
    }

    fn check_input(&self, x: &SparseTensor) -> Result<()> {
        if x.num_channels() != self.spec.in_channels {
            return Err(Error::shape(
                "sparse conv input features",
                format!("[N, {}]", self.spec.in_channels),
                x.features().dims(),
            ));
        }
        Ok(())
    }

    /// Applies the layer with the fused kernels.
    ///
    /// # Shapes
    /// * `x`: features `[N_in, C_in]` at tensor stride `s`
    /// * result: features `[N_out, C_out]` at stride `s` (submanifold), `s·f` (strided) or
    ///   `s/f` (transposed), where `N_out` is the size of that coordinate set
    pub fn forward(&self, x: &SparseTensor) -> Result<SparseTensor> {
        self.check_input(x)?;
        let (y, set) = if self.spec.is_pointwise() {
            (
                x.features().matmul(&self.kernel)?,
                x.coordinate_set().clone(),
            )
        } else {
            let (map, set) = self.plan(x)?;
            (sparse_conv(x.features(), &self.kernel, &map)?, set)
        };
        let y = match &self.bias {
            Some(b) => crate::pointwise::add_bias(&y, b)?,
            None => y,
        };
        SparseTensor::on_set(y, set, x.manager().clone())
    }

    /// The same layer through [`sparse_conv_composed`] (the test oracle).
    ///
    /// # Shapes
    /// As [`SparseConv3d::forward`].
    pub fn forward_composed(&self, x: &SparseTensor) -> Result<SparseTensor> {
        self.check_input(x)?;
        let (map, set) = self.plan(x)?;
        let kernel = if self.spec.is_pointwise() {
            self.kernel.unsqueeze(0)?
        } else {
            self.kernel.clone()
        };
        let y = sparse_conv_composed(x.features(), &kernel, &map)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        SparseTensor::on_set(y, set, x.manager().clone())
    }
}
