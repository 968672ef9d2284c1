//! KPConv, the point convolution of Predator's KPFCNN backbone (Thomas et al., ICCV 2019;
//! Huang et al., CVPR 2021), rigid with linear influence, as `OverlapPredator`'s
//! `models/blocks.py::KPConv` computes it (docs/REFERENCES.md, the Predator rows).
//!
//! For a query point `q` with radius neighbours `s_j` (features `x_j`) and kernel points
//! `k_k` (relative to `q`, extent σ):
//!
//! ```text
//! h_kj = max(0, 1 − ‖(s_j − q) − k_k‖ / σ)
//! y(q) = Σ_k Σ_j h_kj · x_j · W_k  /  max(1, #{j : Σ_c x_jc > 0})
//! ```
//!
//! with `W` of shape `[K, C_in, C_out]`. The division by the number of neighbours whose
//! features sum to more than zero is the reference's (shadow neighbours, which pad the
//! neighbour lists, carry zero features and never count).
//!
//! * [`Neighbors`]: padded radius-neighbour lists (closest first, shadow index = number of
//!   supports), as Predator's data loader produces them.
//! * [`KpGeometry`]: the positive influences `h_kj`, computed once per layer from the
//!   coordinates and stored sparsely by query and by support.
//! * [`kpconv`]: the operator as a candle `CustomOp2` of `(features, weight)`. Forward: per
//!   block of 64 queries, the weighted neighbour features `Σ_j h_kj x_j` are accumulated into a
//!   `[rows, K·C_in]` buffer and multiplied by `W` read as `[K·C_in, C_out]` (one GEMM).
//!   Backward: the input gradient is the same kernel run from the queries back onto the
//!   supports with `W_kᵀ`, and the weight gradient sums `aᵀ·g` over fixed chunks of queries.
//!   Every sum runs in an order fixed by the geometry, so results are bitwise identical on any
//!   thread count.
//! * [`kpconv_composed`]: the same computation from candle operations, mirroring the
//!   reference's tensor code (it recomputes the influences itself); the tests hold the fused
//!   operator to it and to finite differences.
//! * [`KpConv`]: the layer (weights `weights` `[K, C_in, C_out]`, PyTorch's
//!   `kaiming_uniform_(a = √5)`, whose fan-in for a 3-D tensor is `C_in · C_out`).
//! * [`kernel_points()`]: the 15-point disposition, jittered, scaled and turned.

mod geometry;
mod kernel_points;
mod op;
mod pyramid;

use std::sync::Arc;

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

pub use geometry::{KpGeometry, Neighbors};
pub use kernel_points::{KERNEL_JITTER, UNIT_DISPOSITION_15, kernel_points};
pub use op::{kpconv, kpconv_composed};
pub use pyramid::{
    NeighborCalibration, Pyramid, PyramidConfig, PyramidLayer, batch_neighbors, build_pyramid,
    grid_subsample,
};

use crate::{Error, Result};

/// A KPConv layer: its weight and the kernel points it was built with.
#[derive(Debug, Clone)]
pub struct KpConv {
    weight: Tensor,
    kernel_points: Vec<[f32; 3]>,
    extent: f32,
}

impl KpConv {
    /// Creates (or loads) `weights` `[K, C_in, C_out]` under `vb`, initialised as PyTorch's
    /// `kaiming_uniform_(a = √5)`: `U(−b, b)` with `b = 1 / √(C_in · C_out)`. The kernel points
    /// (relative to the query, \[m\]) and the extent σ \[m\] are the layer's fixed geometry.
    pub fn new(
        vb: VarBuilder<'_>,
        in_channels: usize,
        out_channels: usize,
        kernel_points: Vec<[f32; 3]>,
        extent: f32,
    ) -> Result<KpConv> {
        if in_channels == 0 || out_channels == 0 {
            return Err(Error::invalid(
                "kpconv channels",
                format!("{in_channels} -> {out_channels}"),
                "must be at least 1",
            ));
        }
        if kernel_points.is_empty() {
            return Err(Error::invalid("kernel points", 0, "need at least one"));
        }
        if !(extent.is_finite() && extent > 0.0) {
            return Err(Error::invalid(
                "extent",
                extent,
                "must be a positive finite length [m]",
            ));
        }
        let b = 1.0 / ((in_channels * out_channels) as f64).sqrt();
        let weight = vb.get_with_hints(
            (kernel_points.len(), in_channels, out_channels),
            "weights",
            Init::Uniform { lo: -b, up: b },
        )?;
        Ok(KpConv {
            weight,
            kernel_points,
            extent,
        })
    }

    /// The weight `[K, C_in, C_out]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The kernel points relative to the query \[m\].
    pub fn kernel_points(&self) -> &[[f32; 3]] {
        &self.kernel_points
    }

    /// The kernel point extent σ \[m\].
    pub fn extent(&self) -> f32 {
        self.extent
    }

    /// The geometry of this layer between `queries` and `supports`.
    pub fn geometry(
        &self,
        queries: &[[f32; 3]],
        supports: &[[f32; 3]],
        neighbors: &Arc<Neighbors>,
    ) -> Result<Arc<KpGeometry>> {
        Ok(Arc::new(KpGeometry::new(
            queries,
            supports,
            neighbors,
            &self.kernel_points,
            self.extent,
        )?))
    }

    /// Applies the layer.
    ///
    /// # Shapes
    /// `features`: `[N_supports, C_in]` → `[N_queries, C_out]` of `geometry`, which must have
    /// been built with this layer's kernel points ([`KpConv::geometry`]).
    pub fn forward(&self, features: &Tensor, geometry: &Arc<KpGeometry>) -> Result<Tensor> {
        if geometry.num_kernel_points() != self.kernel_points.len() {
            return Err(Error::invalid(
                "kpconv geometry",
                geometry.num_kernel_points(),
                "was built with another number of kernel points than the layer's",
            ));
        }
        kpconv(features, &self.weight, geometry)
    }
}

#[cfg(test)]
mod tests;
