//! Sparse 3-D tensors and trainable sparse convolution on candle: the project's
//! MinkowskiEngine, with the semantics FCGF relies on (docs/REFERENCES.md, 'Protocol by
//! protocol').
//!
//! * [`SparseTensor`]: features `[N, C]` (a candle `Tensor`) on batched integer voxel
//!   coordinates `[batch, x, y, z]` at a tensor stride, sharing a [`CoordinateManager`] with
//!   every tensor derived from the same input.
//! * [`CoordinateManager`]: one hashed [`CoordinateSet`] per tensor stride and cached
//!   [`KernelMap`]s (input/output row pairs per kernel offset) for submanifold convolutions
//!   (kernel 1, 3, 5, …; stride 1), strided convolutions (onto the coarser set MinkowskiEngine
//!   builds) and transposed convolutions (back onto the existing finer set).
//! * [`sparse_conv`]: the convolution as a candle `CustomOp2` whose CPU forward and backward
//!   are fused gather → GEMM → accumulate kernels ([`kernels`]); [`sparse_conv_composed`] is the
//!   same computation from candle ops, kept as the oracle. [`SparseConv3d`] is the layer.
//! * [`BatchNorm`] (PyTorch momentum semantics, fused train-mode kernels), [`functional`]
//!   (ReLU, residual add, L2 normalisation with ε, channel concatenation), [`dense::linear`] (a
//!   fused `act(x·Wᵀ + b)` for per-point MLPs).
//! * [`init`]: seeded initialisation through a `VarBuilder` backend; [`checkpoint`]: safetensors
//!   save/load with stable names.
//! * [`runtime::tune`] (binaries only): the allocator policy ([`alloc`]) and candle's element-wise
//!   pool on the calling thread, so only rayon's pool runs in parallel. The kernels' element-wise
//!   loops run AVX-512/AVX2-wide when the CPU has it (chosen at run time, same results).
//!
//! Semantics follow MinkowskiEngine 0.5 so converted FCGF weights load unchanged: kernels are
//! `[K³, C_in, C_out]` in the offset order documented in [`kernel_map`] (x fastest), a
//! `K = 1`, stride-1 convolution is a matrix product with a `[C_in, C_out]` kernel, biases are
//! `[1, C_out]`, and parameter names are MinkowskiEngine's (`kernel`, `bias`, `bn.weight`, …).
//!
//! Determinism: kernel maps, coordinate sets and every reduction of the fused kernels are
//! computed in an order fixed by the input coordinates alone, so outputs and gradients are
//! bitwise identical across runs and thread counts (the kernels use single-threaded GEMMs inside
//! fixed blocks and parallelise over the blocks). Only CPU kernels exist; on another device the
//! custom ops return candle's "no cuda implementation" error, and the `cuda` feature only
//! forwards to candle's.

mod error;

pub mod alloc;
pub mod checkpoint;
pub mod conv;
pub mod coords;
pub mod dense;
pub mod functional;
pub mod init;
pub mod kernel_map;
pub mod kernels;
pub mod kpconv;
pub mod manager;
pub mod norm;
pub mod pointwise;
pub mod runtime;
mod simd;
mod storage;
pub mod tensor;
#[cfg(test)]
mod testing;

pub use conv::{
    ConvKind, ConvSpec, SparseConv3d, minkowski_init, sparse_conv, sparse_conv_composed,
};
pub use coords::CoordinateSet;
pub use error::{Error, Result};
pub use init::seeded_var_builder;
pub use kernel_map::{KernelMap, MapKind, kernel_offsets};
pub use manager::CoordinateManager;
pub use norm::{BatchNorm, BatchNormConfig, instance_norm};
pub use tensor::SparseTensor;
