//! KPFCNN's blocks (Predator `models/blocks.py`) on `[N, C]` features.

use std::sync::Arc;

use apr_sparse::dense::Activation;
use apr_sparse::kpconv::{KpConv, KpGeometry, Neighbors, kernel_points};
use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::{Error, Result};

/// Slope of KPFCNN's LeakyReLU.
pub(crate) const LEAKY_SLOPE: f64 = 0.1;

/// Added to the variance by PyTorch's `InstanceNorm` \[1\].
const NORM_EPS: f64 = 1e-5;

/// `max(x, slope·x)`.
pub(crate) fn leaky_relu(x: &Tensor, slope: f64) -> Result<Tensor> {
    Ok(x.contiguous()?.apply_op1(LeakyReluOp { slope })?)
}

/// `x > 0 ? x : slope·x` with PyTorch's gradient (`1` or `slope`, `slope` at 0), one pass each
/// way (a composed `maximum(x, slope·x)` costs five tensor passes in its backward).
struct LeakyReluOp {
    slope: f64,
}

impl CustomOp1 for LeakyReluOp {
    fn name(&self) -> &'static str {
        "apr-backbone-leaky-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let Some((a, b)) = l.contiguous_offsets() else {
            candle_core::bail!("leaky relu: input must be contiguous");
        };
        let out = match s {
            CpuStorage::F32(v) => {
                let k = self.slope as f32;
                CpuStorage::F32(
                    v[a..b]
                        .iter()
                        .map(|&x| if x > 0.0 { x } else { k * x })
                        .collect(),
                )
            }
            CpuStorage::F64(v) => {
                let k = self.slope;
                CpuStorage::F64(
                    v[a..b]
                        .iter()
                        .map(|&x| if x > 0.0 { x } else { k * x })
                        .collect(),
                )
            }
            other => candle_core::bail!("leaky relu: f32 or f64 expected, got {:?}", other.dtype()),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let positive = x.gt(0.0)?.to_dtype(x.dtype())?;
        // 1 where x > 0, slope elsewhere: slope + (1 − slope)·[x > 0].
        let factor = positive.affine(1.0 - self.slope, self.slope)?;
        Ok(Some(g.mul(&factor)?))
    }
}

/// Predator's "BatchNormBlock": an instance norm over all points of the pair.
///
/// # Shapes
/// `[N, C]` → `[N, C]`.
pub(crate) fn instance_norm(x: &Tensor) -> Result<Tensor> {
    Ok(apr_sparse::instance_norm(x, NORM_EPS)?)
}

/// A linear map stored as PyTorch's `nn.Linear` (`weight` `[out, in]`, optional `bias`),
/// initialised as PyTorch does (`U(−1/√in, 1/√in)`); with a bias it is apr-sparse's fused
/// dense layer.
#[derive(Debug, Clone)]
pub(crate) struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub(crate) fn new(vb: VarBuilder<'_>, inp: usize, out: usize, bias: bool) -> Result<Linear> {
        Linear::with_bias(vb, inp, out, bias.then_some(Linear::uniform(inp)))
    }

    /// A linear map whose bias starts at zero (SuperGlue's last MLP layer).
    pub(crate) fn zero_bias(vb: VarBuilder<'_>, inp: usize, out: usize) -> Result<Linear> {
        Linear::with_bias(vb, inp, out, Some(Init::Const(0.0)))
    }

    /// PyTorch's default initialisation of `nn.Linear(inp, ·)`.
    fn uniform(inp: usize) -> Init {
        let b = 1.0 / (inp as f64).sqrt();
        Init::Uniform { lo: -b, up: b }
    }

    fn with_bias(vb: VarBuilder<'_>, inp: usize, out: usize, bias: Option<Init>) -> Result<Linear> {
        let weight = vb.get_with_hints((out, inp), "weight", Linear::uniform(inp))?;
        let bias = bias
            .map(|init| vb.get_with_hints(out, "bias", init))
            .transpose()?;
        Ok(Linear { weight, bias })
    }

    /// The weight `[out, in]`.
    pub(crate) fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// Whether the map has a bias.
    pub(crate) fn has_bias(&self) -> bool {
        self.bias.is_some()
    }

    /// # Shapes
    /// `[N, in]` → `[N, out]`.
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(match &self.bias {
            Some(b) => apr_sparse::dense::linear(x, &self.weight, b, Activation::Identity)?,
            None => x.matmul(&self.weight.t()?)?,
        })
    }
}

/// `UnaryBlock`: linear (no bias) → instance norm → LeakyReLU(0.1) unless `no_relu`;
/// `LastUnaryBlock` is the linear map alone.
#[derive(Debug, Clone)]
pub(crate) struct Unary {
    linear: Linear,
    norm: bool,
    relu: bool,
}

impl Unary {
    pub(crate) fn new(vb: VarBuilder<'_>, inp: usize, out: usize, relu: bool) -> Result<Unary> {
        Ok(Unary {
            linear: Linear::new(vb.pp("mlp"), inp, out, false)?,
            norm: true,
            relu,
        })
    }

    pub(crate) fn last(vb: VarBuilder<'_>, inp: usize, out: usize) -> Result<Unary> {
        Ok(Unary {
            linear: Linear::new(vb.pp("mlp"), inp, out, false)?,
            norm: false,
            relu: false,
        })
    }

    /// # Shapes
    /// `[N, in]` → `[N, out]`.
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = self.linear.forward(x)?;
        if self.norm {
            y = instance_norm(&y)?;
        }
        if self.relu {
            y = leaky_relu(&y, LEAKY_SLOPE)?;
        }
        Ok(y)
    }
}

/// The fixed geometry of one KPConv: its kernel points and extent.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ConvShape {
    pub(crate) radius: f32,
    pub(crate) extent: f32,
    pub(crate) seed: u64,
}

/// A KPConv whose kernel points are drawn from the network's kernel seed and the layer's name
/// (so a config rebuilds them exactly), under the reference's variable name `KPConv.weights`.
fn kp_layer(vb: &VarBuilder<'_>, inp: usize, out: usize, shape: ConvShape) -> Result<KpConv> {
    let vb = vb.pp("KPConv");
    let name = vb.prefix();
    let kp = kernel_points(shape.radius, apr_sparse::init::name_seed(shape.seed, &name))?;
    Ok(KpConv::new(vb, inp, out, kp, shape.extent)?)
}

/// `SimpleBlock`: KPConv(in → out/2) → instance norm → LeakyReLU(0.1).
#[derive(Debug, Clone)]
pub(crate) struct Simple {
    pub(crate) conv: KpConv,
}

impl Simple {
    pub(crate) fn new(
        vb: VarBuilder<'_>,
        inp: usize,
        out: usize,
        shape: ConvShape,
    ) -> Result<Simple> {
        Ok(Simple {
            conv: kp_layer(&vb, inp, out / 2, shape)?,
        })
    }

    /// # Shapes
    /// `[N, in]` → `[N, out/2]`.
    pub(crate) fn forward(&self, x: &Tensor, g: &Arc<KpGeometry>) -> Result<Tensor> {
        leaky_relu(&instance_norm(&self.conv.forward(x, g)?)?, LEAKY_SLOPE)
    }
}

/// `ResnetBottleneckBlock` (plain or strided).
#[derive(Debug, Clone)]
pub(crate) struct Bottleneck {
    unary1: Option<Unary>,
    pub(crate) conv: KpConv,
    unary2: Unary,
    shortcut: Option<Unary>,
    pub(crate) strided: bool,
}

impl Bottleneck {
    pub(crate) fn new(
        vb: VarBuilder<'_>,
        inp: usize,
        out: usize,
        shape: ConvShape,
        strided: bool,
    ) -> Result<Bottleneck> {
        if out < 4 {
            return Err(Error::Config {
                field: "channels",
                value: out.to_string(),
                reason: "a bottleneck block needs at least 4 output channels",
            });
        }
        let q = out / 4;
        let unary1 = if inp != q {
            Some(Unary::new(vb.pp("unary1"), inp, q, true)?)
        } else {
            None
        };
        let conv = kp_layer(&vb, q, q, shape)?;
        let unary2 = Unary::new(vb.pp("unary2"), q, out, false)?;
        let shortcut = if inp != out {
            Some(Unary::new(vb.pp("unary_shortcut"), inp, out, false)?)
        } else {
            None
        };
        Ok(Bottleneck {
            unary1,
            conv,
            unary2,
            shortcut,
            strided,
        })
    }

    /// `geometry` maps this block's supports onto its queries (the next layer's points when
    /// strided, with `pools` their neighbour lists).
    ///
    /// # Shapes
    /// `[N_supports, in]` → `[N_queries, out]`.
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        geometry: &Arc<KpGeometry>,
        pools: Option<&Arc<Neighbors>>,
    ) -> Result<Tensor> {
        let y = match &self.unary1 {
            Some(u) => u.forward(x)?,
            None => x.clone(),
        };
        let y = leaky_relu(
            &instance_norm(&self.conv.forward(&y, geometry)?)?,
            LEAKY_SLOPE,
        )?;
        let y = self.unary2.forward(&y)?;
        let sc = match (self.strided, pools) {
            (true, Some(p)) => max_pool(x, p)?,
            (true, None) => {
                return Err(Error::Input(
                    "a strided block needs the pooling neighbours".into(),
                ));
            }
            (false, _) => x.clone(),
        };
        let sc = match &self.shortcut {
            Some(u) => u.forward(&sc)?,
            None => sc,
        };
        leaky_relu(&y.add(&sc)?, LEAKY_SLOPE)
    }
}

/// Max over each query's neighbour rows, the shadow counting as a zero row (as the reference
/// pads the features with one); the gradient goes to the first maximal neighbour.
struct MaxPoolOp {
    neighbors: Arc<Neighbors>,
    /// The forward's winners, kept for the backward of the same call.
    arg: std::sync::Mutex<Option<Vec<u32>>>,
}

/// The "none" of [`argmax_rows`]: the shadow's zero is the maximum.
const SHADOW_WINS: u32 = u32::MAX;

/// For query `i` and channel `c` (entry `i·c + ch`): the index of the first maximal neighbour,
/// or [`SHADOW_WINS`] where the shadow's zero is larger than every neighbour (a row padded with
/// the shadow starts from it, so a neighbour must exceed 0 to win). Rows in parallel; within a
/// row the neighbours in list order, each with its channels contiguous.
fn argmax_rows(n: &Neighbors, x: &[f32], c: usize) -> Vec<u32> {
    use rayon::prelude::*;
    let shadow = n.num_supports() as u32;
    let mut out = vec![SHADOW_WINS; n.num_queries() * c];
    if c == 0 {
        return out;
    }
    out.par_chunks_mut(c).enumerate().for_each_init(
        || vec![0f32; c],
        |best, (i, arg)| {
            let row = n.row(i);
            let mut started = row.contains(&shadow);
            if started {
                best.fill(0.0);
            }
            for &j in row.iter().filter(|&&j| j != shadow) {
                let v = &x[j as usize * c..(j as usize + 1) * c];
                if !started {
                    best.copy_from_slice(v);
                    arg.fill(j);
                    started = true;
                    continue;
                }
                for ((b, a), &x) in best.iter_mut().zip(arg.iter_mut()).zip(v) {
                    let gt = x > *b;
                    *b = if gt { x } else { *b };
                    *a = if gt { j } else { *a };
                }
            }
        },
    );
    out
}

impl CustomOp1 for MaxPoolOp {
    fn name(&self) -> &'static str {
        "apr-backbone-max-pool"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (n, c) = l.shape().dims2()?;
        if n != self.neighbors.num_supports() {
            candle_core::bail!(
                "max pool: {n} rows for {} supports",
                self.neighbors.num_supports()
            );
        }
        let CpuStorage::F32(v) = s else {
            candle_core::bail!("max pool: f32 features expected, got {:?}", s.dtype());
        };
        let Some((a, b)) = l.contiguous_offsets() else {
            candle_core::bail!("max pool: features must be contiguous");
        };
        let x = &v[a..b];
        let arg = argmax_rows(&self.neighbors, x, c);
        let y: Vec<f32> = arg
            .iter()
            .enumerate()
            .map(|(k, &j)| {
                if j == SHADOW_WINS {
                    0.0
                } else {
                    x[j as usize * c + k % c]
                }
            })
            .collect();
        *self.arg.lock().unwrap_or_else(|e| e.into_inner()) = Some(arg);
        Ok((
            CpuStorage::F32(y),
            Shape::from((self.neighbors.num_queries(), c)),
        ))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (n, c) = x.dims2()?;
        let gs: Vec<f32> = g.flatten_all()?.to_vec1()?;
        let cached = self.arg.lock().unwrap_or_else(|e| e.into_inner()).take();
        let arg = match cached {
            Some(a) if a.len() == gs.len() => a,
            _ => argmax_rows(&self.neighbors, &x.flatten_all()?.to_vec1::<f32>()?, c),
        };
        let mut dx = vec![0f32; n * c];
        for (k, &j) in arg.iter().enumerate() {
            if j != SHADOW_WINS {
                dx[j as usize * c + k % c] += gs[k];
            }
        }
        Ok(Some(Tensor::from_vec(dx, (n, c), x.device())?))
    }
}

/// # Shapes
/// `[N_supports, C]` → `[N_queries, C]`.
pub(crate) fn max_pool(x: &Tensor, neighbors: &Arc<Neighbors>) -> Result<Tensor> {
    Ok(x.contiguous()?.apply_op1(MaxPoolOp {
        neighbors: neighbors.clone(),
        arg: std::sync::Mutex::new(None),
    })?)
}

/// `NearestUpsampleBlock`: each fine point takes the features of its closest coarse
/// neighbour (zeros when it has none).
///
/// # Shapes
/// `[N_coarse, C]` → `[N_fine, C]`.
pub(crate) fn nearest_upsample(x: &Tensor, upsamples: &Neighbors) -> Result<Tensor> {
    let c = x.dim(1)?;
    let padded = Tensor::cat(&[x, &Tensor::zeros((1, c), x.dtype(), x.device())?], 0)?;
    let first: Vec<u32> = (0..upsamples.num_queries())
        .map(|i| upsamples.row(i)[0])
        .collect();
    let idx = Tensor::from_vec(first, upsamples.num_queries(), x.device())?;
    Ok(padded.index_select(&idx, 0)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    /// The reference's max pool written plainly: the shadow row is a zero row of the padded
    /// features, `max` over the gathered neighbours, the gradient to the first maximum.
    fn naive(n: &Neighbors, x: &[f32], c: usize) -> (Vec<f32>, Vec<f32>) {
        let shadow = n.num_supports() as u32;
        let mut y = vec![0f32; n.num_queries() * c];
        let mut dx = vec![0f32; n.num_supports() * c];
        for i in 0..n.num_queries() {
            for ch in 0..c {
                let mut best: Option<(f32, u32)> = None;
                for &j in n.row(i) {
                    let v = if j == shadow {
                        0.0
                    } else {
                        x[j as usize * c + ch]
                    };
                    // The shadow's zero, wherever it sits, counts before every neighbour.
                    let earlier = j == shadow && best.is_some_and(|(b, _)| v == b);
                    if best.is_none_or(|(b, _)| v > b) || earlier {
                        best = Some((v, j));
                    }
                }
                let (v, j) = best.unwrap();
                y[i * c + ch] = v;
                if j != shadow {
                    dx[j as usize * c + ch] += 1.0;
                }
            }
        }
        (y, dx)
    }

    #[test]
    fn leaky_relu_and_its_gradient_are_pytorchs() {
        let x = candle_core::Var::from_vec(
            vec![-2.0f64, -0.5, 0.0, 0.5, 3.0],
            5,
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let y = leaky_relu(x.as_tensor(), 0.1).unwrap();
        // Halving and doubling 0.1 is exact, so these are the literals.
        assert_eq!(y.to_vec1::<f64>().unwrap(), [-0.2, -0.05, 0.0, 0.5, 3.0]);
        let g = y.sum_all().unwrap().backward().unwrap();
        let d = g.get(x.as_tensor()).unwrap().to_vec1::<f64>().unwrap();
        assert_eq!(d, [0.1, 0.1, 0.1, 1.0, 1.0]);
    }

    #[test]
    fn the_max_pool_and_its_gradient_match_the_plain_definition() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (supports, queries, c) = (50, 37, 5);
        let x: Vec<f32> = (0..supports * c)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect();
        // Rows of 1–6 neighbours, some padded with the shadow; all-negative rows lose to it.
        let rows: Vec<Vec<u32>> = (0..queries)
            .map(|_| {
                let k = rng.random_range(1..=6);
                (0..k)
                    .map(|_| rng.random_range(0..supports as u32))
                    .collect()
            })
            .collect();
        let n = Arc::new(Neighbors::from_rows(supports, &rows, None).unwrap());
        let xt = candle_core::Var::from_vec(x.clone(), (supports, c), &candle_core::Device::Cpu)
            .unwrap();
        let y = max_pool(xt.as_tensor(), &n).unwrap();
        let (want_y, want_dx) = naive(&n, &x, c);
        assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), want_y);
        let grads = y.sum_all().unwrap().backward().unwrap();
        let dx: Vec<f32> = grads
            .get(xt.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(dx, want_dx);
        assert!(want_y.contains(&0.0), "some row loses to the shadow");
    }
}
