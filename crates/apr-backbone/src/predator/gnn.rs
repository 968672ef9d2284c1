//! Predator's overlap-attention module at the bottleneck (`models/gcn.py`): DGCNN EdgeConv
//! self-attention within each cloud and SuperGlue-style multi-head cross-attention between
//! them, on `[N, C]` features.

use apr_cloud::KdTree;
use candle_core::{D, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use apr_sparse::kpconv::Neighbors;

use super::blocks::{Linear, instance_norm, leaky_relu, max_pool};
use crate::{Error, Result};

/// One layer of the module.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GnnLayer {
    /// EdgeConv within each cloud.
    #[serde(rename = "self")]
    SelfAttention,
    /// Attention from each cloud to the other.
    Cross,
}

/// Slope of the module's LeakyReLU.
const SLOPE: f64 = 0.2;

/// The `k` nearest other points of each point (closest first; the first of the `k + 1`
/// nearest is dropped, as the reference drops its top-k's first column). With fewer than
/// `k + 1` points every other point is a neighbour.
fn knn_graph(coords: &[[f32; 3]], k: usize) -> Result<(Vec<u32>, usize)> {
    let n = coords.len();
    let k = k.min(n.saturating_sub(1));
    if k == 0 {
        return Ok((Vec::new(), 0));
    }
    let tree = KdTree::new(coords)?;
    let rows = tree.knn_batch(coords, k + 1);
    let mut idx = Vec::with_capacity(n * k);
    for r in rows {
        idx.extend(r.iter().skip(1).take(k).map(|nb| nb.index));
    }
    Ok((idx, k))
}

/// The bias-free 1×1 convolution `conv` of the edge features `cat(x_i, x_j − x_i)` of the
/// graph, `[N·k, out]`, without building them: with `W = [W_a | W_b]`,
/// `W·[x_i; x_j − x_i] = (W_a − W_b)·x_i + W_b·x_j`, two `[N, C] × [C, out]` products and a
/// gather instead of one `[N·k, 2C] × [2C, out]` product over copied features.
fn edge_conv(x: &Tensor, idx: &Tensor, k: usize, conv: &Linear) -> Result<Tensor> {
    let (n, c) = x.dims2()?;
    debug_assert!(!conv.has_bias());
    let w = conv.weight();
    let wa = w.narrow(1, 0, c)?;
    let wb = w.narrow(1, c, c)?;
    let a = x.matmul(&wa.sub(&wb)?.t()?.contiguous()?)?;
    let b = x.matmul(&wb.t()?.contiguous()?)?;
    let out = a.dim(1)?;
    let bj = b.index_select(idx, 0)?.reshape((n, k, out))?;
    Ok(bj.broadcast_add(&a.unsqueeze(1)?)?.reshape((n * k, out))?)
}

/// DGCNN's EdgeConv stack (`SelfAttention`): two edge convolutions on the coordinate kNN
/// graph, each maxed over the neighbours, then a 1×1 convolution of all three.
#[derive(Debug, Clone)]
struct SelfAttention {
    conv1: Linear,
    conv2: Linear,
    conv3: Linear,
    k: usize,
}

impl SelfAttention {
    fn new(vb: VarBuilder<'_>, c: usize, k: usize) -> Result<SelfAttention> {
        Ok(SelfAttention {
            conv1: Linear::new(vb.pp("conv1"), 2 * c, c, false)?,
            conv2: Linear::new(vb.pp("conv2"), 2 * c, 2 * c, false)?,
            conv3: Linear::new(vb.pp("conv3"), 4 * c, c, false)?,
            k,
        })
    }

    /// # Shapes
    /// `[N, C]` → `[N, C]` (replaces the features; no residual).
    pub(crate) fn forward(&self, coords: &[[f32; 3]], x: &Tensor) -> Result<Tensor> {
        let (n, c) = x.dims2()?;
        let (idx, k) = knn_graph(coords, self.k)?;
        // The max over each point's k edges, as the fused max pool over rows `i·k .. i·k + k`
        // (no shadow): the same values as a `max` over the middle axis of `[N, k, C]`, with a
        // cheaper backward.
        let kk = k.max(1);
        let groups =
            std::sync::Arc::new(Neighbors::new(n * kk, kk, (0..(n * kk) as u32).collect())?);
        let edge = |f: &Tensor, conv: &Linear| -> Result<Tensor> {
            let e = if k == 0 {
                conv.forward(&Tensor::cat(&[f, &f.zeros_like()?], 1)?)?
            } else {
                let idx = Tensor::from_slice(&idx, idx.len(), f.device())?;
                edge_conv(f, &idx, k, conv)?
            };
            let y = leaky_relu(&instance_norm(&e)?, SLOPE)?;
            max_pool(&y, &groups)
        };
        let x1 = edge(x, &self.conv1)?;
        let x2 = edge(&x1, &self.conv2)?;
        let x3 = Tensor::cat(&[x, &x1, &x2], 1)?;
        debug_assert_eq!(x3.dim(1)?, 4 * c);
        leaky_relu(&instance_norm(&self.conv3.forward(&x3)?)?, SLOPE)
    }
}

/// SuperGlue's `AttentionalPropagation`: multi-head attention from `x` to `source`, then an
/// MLP on `cat(x, message)`.
#[derive(Debug, Clone)]
struct Cross {
    q: Linear,
    k: Linear,
    v: Linear,
    merge: Linear,
    mlp1: Linear,
    mlp2: Linear,
    heads: usize,
}

impl Cross {
    fn new(vb: VarBuilder<'_>, c: usize, heads: usize) -> Result<Cross> {
        if heads == 0 || !c.is_multiple_of(heads) {
            return Err(Error::Config {
                field: "num_heads",
                value: heads.to_string(),
                reason: "must divide the GNN channels",
            });
        }
        let a = vb.pp("attn");
        Ok(Cross {
            q: Linear::new(a.pp("proj.0"), c, c, true)?,
            k: Linear::new(a.pp("proj.1"), c, c, true)?,
            v: Linear::new(a.pp("proj.2"), c, c, true)?,
            merge: Linear::new(a.pp("merge"), c, c, true)?,
            mlp1: Linear::new(vb.pp("mlp.0"), 2 * c, 2 * c, true)?,
            mlp2: Linear::zero_bias(vb.pp("mlp.3"), 2 * c, c)?,
            heads,
        })
    }

    /// Channel `c = d·H + h` belongs to head `h` (the reference's `view(B, dim, H, N)`).
    fn split(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c) = x.dims2()?;
        let dim = c / self.heads;
        Ok(x.reshape((n, dim, self.heads))?
            .permute((2, 0, 1))?
            .contiguous()?)
    }

    /// # Shapes
    /// `x`: `[N, C]`, `source`: `[M, C]` → the update `[N, C]`.
    fn forward(&self, x: &Tensor, source: &Tensor) -> Result<Tensor> {
        let (n, c) = x.dims2()?;
        let dim = c / self.heads;
        let q = self.split(&self.q.forward(x)?)?;
        let k = self.split(&self.k.forward(source)?)?;
        let v = self.split(&self.v.forward(source)?)?;
        let scores = q
            .matmul(&k.transpose(1, 2)?.contiguous()?)?
            .affine(1.0 / (dim as f64).sqrt(), 0.0)?;
        // `softmax` (composed, with a gradient); candle's fused `softmax_last_dim` has none.
        let prob = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let msg = prob.matmul(&v)?; // [H, N, dim]
        let msg = msg.permute((1, 2, 0))?.contiguous()?.reshape((n, c))?;
        let msg = self.merge.forward(&msg)?;
        let h = self.mlp1.forward(&Tensor::cat(&[x, &msg], 1)?)?;
        let h = instance_norm(&h)?.relu()?;
        self.mlp2.forward(&h)
    }
}

#[derive(Debug, Clone)]
enum Layer {
    SelfAttention(SelfAttention),
    Cross(Cross),
}

/// The module: layers applied to both clouds with shared weights.
#[derive(Debug, Clone)]
pub(crate) struct Gnn {
    layers: Vec<Layer>,
}

impl Gnn {
    pub(crate) fn new(
        vb: VarBuilder<'_>,
        c: usize,
        k: usize,
        heads: usize,
        names: &[GnnLayer],
    ) -> Result<Gnn> {
        let mut layers = Vec::with_capacity(names.len());
        for (i, l) in names.iter().enumerate() {
            let vb = vb.pp(format!("layers.{i}"));
            layers.push(match l {
                GnnLayer::SelfAttention => Layer::SelfAttention(SelfAttention::new(vb, c, k)?),
                GnnLayer::Cross => Layer::Cross(Cross::new(vb, c, heads)?),
            });
        }
        Ok(Gnn { layers })
    }

    /// `desc0 ← desc0 + f(desc0, desc1)`, then `desc1 ← desc1 + f(desc1, desc0)` with the
    /// updated `desc0` (cross); EdgeConv replaces each cloud's features (self).
    ///
    /// # Shapes
    /// `x0`: `[N0, C]`, `x1`: `[N1, C]` → the same.
    pub(crate) fn forward(
        &self,
        coords0: &[[f32; 3]],
        x0: &Tensor,
        coords1: &[[f32; 3]],
        x1: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let (mut d0, mut d1) = (x0.clone(), x1.clone());
        for l in &self.layers {
            match l {
                Layer::Cross(a) => {
                    d0 = d0.add(&a.forward(&d0, &d1)?)?;
                    d1 = d1.add(&a.forward(&d1, &d0)?)?;
                }
                Layer::SelfAttention(s) => {
                    d0 = s.forward(coords0, &d0)?;
                    d1 = s.forward(coords1, &d1)?;
                }
            }
        }
        Ok((d0, d1))
    }
}

/// `softmax_rows(a) · s` for the cross-overlap scores.
pub(crate) fn softmax_rows_times(a: &Tensor, s: &Tensor) -> Result<Tensor> {
    Ok(candle_nn::ops::softmax(a, D::Minus1)?.matmul(s)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use rand::{RngExt, SeedableRng};

    #[test]
    fn the_edge_convolution_equals_the_convolution_of_the_built_edge_features() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let (n, c, out, k) = (30, 6, 5, 4);
        let x: Vec<f64> = (0..n * c).map(|_| rng.random_range(-1.0..1.0)).collect();
        let x = Tensor::from_vec(x, (n, c), &Device::Cpu).unwrap();
        let vm = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
        let conv = Linear::new(vb.pp("conv"), 2 * c, out, false).unwrap();
        let idx: Vec<u32> = (0..n * k).map(|_| rng.random_range(0..n as u32)).collect();
        let idx = Tensor::from_vec(idx, n * k, &Device::Cpu).unwrap();
        let got = edge_conv(&x, &idx, k, &conv).unwrap();
        // The features built as the reference does: cat(x_i, x_j − x_i), then the 1×1 conv.
        let nb = x.index_select(&idx, 0).unwrap().reshape((n, k, c)).unwrap();
        let center = x.unsqueeze(1).unwrap().broadcast_as((n, k, c)).unwrap();
        let e = Tensor::cat(&[&center, &nb.sub(&center).unwrap()], 2)
            .unwrap()
            .reshape((n * k, 2 * c))
            .unwrap();
        let want = conv.forward(&e).unwrap();
        let d = (got - want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert!(d < 1e-12, "{d}");
    }
}
