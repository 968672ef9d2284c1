//! The fused KPConv operator (forward and both backward products) and the composed oracle.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::geometry::{Influence, KpGeometry, Neighbors};
use crate::kernels::{Real, View, gemm_into};
use crate::storage;
use crate::{Error, Result};

/// Output rows per block of the forward kernel (the block's `[rows, K·C_in]` weighted
/// features stay in L2 for the usual channel counts).
const BLOCK_ROWS: usize = 64;

/// Query rows per task of the weight gradient (partial sums reduced in task order).
const WGRAD_ROWS: usize = 1024;

/// Adds row `r`'s weighted neighbour features into `a[r]` (`[K · C_in]`, kernel-major).
#[inline]
fn accumulate_row<T: Real>(inf: &Influence, row: usize, x: &[T], c_in: usize, a: &mut [T]) {
    for e in inf.ptr[row]..inf.ptr[row + 1] {
        let j = inf.other[e] as usize;
        let k = usize::from(inf.kernel[e]);
        let h = T::from64(f64::from(inf.weight[e]));
        let dst = &mut a[k * c_in..(k + 1) * c_in];
        for (d, &v) in dst.iter_mut().zip(&x[j * c_in..(j + 1) * c_in]) {
            *d += h * v;
        }
    }
}

/// `y_r = scale_r · Σ_k (Σ_e h_e x_{other(e)}) · W_k` over the rows of `inf`, with `w`
/// contiguous `[K, C_in, C_out]` read as `[K·C_in, C_out]`.
fn gather_gemm<T: Real>(
    inf: &Influence,
    num_k: usize,
    x: &[T],
    c_in: usize,
    w: &[T],
    c_out: usize,
    scale: Option<&[f64]>,
) -> Vec<T> {
    let rows = inf.num_rows();
    let kc = num_k * c_in;
    let mut y = vec![T::default(); rows * c_out];
    if c_out == 0 {
        return y;
    }
    y.par_chunks_mut(BLOCK_ROWS * c_out)
        .enumerate()
        .for_each_init(Vec::new, |a: &mut Vec<T>, (b, out)| {
            let r0 = b * BLOCK_ROWS;
            let n = out.len() / c_out;
            a.clear();
            a.resize(n * kc, T::default());
            for r in 0..n {
                accumulate_row(inf, r0 + r, x, c_in, &mut a[r * kc..(r + 1) * kc]);
            }
            if kc > 0 {
                // SAFETY: `a` is [n, kc] row-major, `w` is [kc, c_out], `out` is [n, c_out].
                unsafe {
                    gemm_into(
                        n,
                        c_out,
                        kc,
                        out.as_mut_ptr(),
                        c_out,
                        false,
                        View {
                            ptr: a.as_ptr(),
                            rs: kc as isize,
                            cs: 1,
                        },
                        View {
                            ptr: w.as_ptr(),
                            rs: c_out as isize,
                            cs: 1,
                        },
                    )
                };
            }
            if let Some(s) = scale {
                for (r, row) in out.chunks_mut(c_out).enumerate() {
                    let f = T::from64(s[r0 + r]);
                    for v in row {
                        *v *= f;
                    }
                }
            }
        });
    y
}

/// `∂L/∂W = Σ_r a_rᵀ g_r` (`[K·C_in, C_out]`), `a_r` the weighted features of row `r`, over
/// fixed chunks of rows summed in chunk order.
fn weight_grad<T: Real>(
    inf: &Influence,
    num_k: usize,
    x: &[T],
    c_in: usize,
    g: &[T],
    c_out: usize,
) -> Vec<T> {
    let rows = inf.num_rows();
    let kc = num_k * c_in;
    let size = kc * c_out;
    let partials: Vec<Vec<T>> = (0..rows.div_ceil(WGRAD_ROWS))
        .into_par_iter()
        .map(|t| {
            let r0 = t * WGRAD_ROWS;
            let n = WGRAD_ROWS.min(rows - r0);
            let mut a = vec![T::default(); n * kc];
            for r in 0..n {
                accumulate_row(inf, r0 + r, x, c_in, &mut a[r * kc..(r + 1) * kc]);
            }
            let mut dw = vec![T::default(); size];
            if size > 0 {
                // SAFETY: aᵀ is [kc, n] (row stride 1, column stride kc), g's rows r0.. are
                // [n, c_out], dw is [kc, c_out].
                unsafe {
                    gemm_into(
                        kc,
                        c_out,
                        n,
                        dw.as_mut_ptr(),
                        c_out,
                        false,
                        View {
                            ptr: a.as_ptr(),
                            rs: 1,
                            cs: kc as isize,
                        },
                        View {
                            ptr: g[r0 * c_out..].as_ptr(),
                            rs: c_out as isize,
                            cs: 1,
                        },
                    )
                };
            }
            dw
        })
        .collect();
    let mut dw = vec![T::default(); size];
    for p in partials {
        for (d, v) in dw.iter_mut().zip(p) {
            *d += v;
        }
    }
    dw
}

/// Whether each support row's features sum to more than zero (summed in `f64`).
fn positive_rows<T: Real>(x: &[T], c: usize) -> Vec<bool> {
    if c == 0 {
        return vec![false; x.len()];
    }
    x.par_chunks(c)
        .with_min_len(1024)
        .map(|r| r.iter().map(|v| v.to64()).sum::<f64>() > 0.0)
        .collect()
}

/// `(features, weight) → output` of one KPConv application; `transposed` runs it from the
/// queries back onto the supports (the input gradient, with `W_kᵀ`), without normalisation.
#[derive(Debug, Clone)]
struct KpConvOp {
    geometry: Arc<KpGeometry>,
    transposed: bool,
}

impl KpConvOp {
    fn influence(&self) -> &Influence {
        if self.transposed {
            &self.geometry.by_support
        } else {
            &self.geometry.by_query
        }
    }

    fn run<T: Real>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<Vec<T>> {
        let g = &self.geometry;
        let (n, c_in) = l1.shape().dims2()?;
        let (k, a, c_out) = l2.shape().dims3()?;
        let n_in = self.num_rows().1;
        if n != n_in || k != g.num_kernel_points || a != c_in {
            candle_core::bail!(
                "apr-sparse kpconv: features {:?} / weight {:?} do not fit a geometry of {} inputs and {} kernel points",
                l1.dims(),
                l2.dims(),
                n_in,
                g.num_kernel_points
            );
        }
        let x = storage::contiguous::<T>(s1, l1, &"apr-sparse kpconv: features")?;
        let w = storage::contiguous::<T>(s2, l2, &"apr-sparse kpconv: weight")?;
        let scale = (!self.transposed).then(|| g.inverse_counts(&positive_rows(x, c_in)));
        Ok(gather_gemm(
            self.influence(),
            k,
            x,
            c_in,
            w,
            c_out,
            scale.as_deref(),
        ))
    }

    /// `(output rows, input rows)`.
    fn num_rows(&self) -> (usize, usize) {
        let g = &self.geometry;
        if self.transposed {
            (g.num_supports(), g.num_queries())
        } else {
            (g.num_queries(), g.num_supports())
        }
    }
}

impl CustomOp2 for KpConvOp {
    fn name(&self) -> &'static str {
        "apr-sparse-kpconv"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let shape = Shape::from((self.num_rows().0, l2.shape().dims3()?.2));
        let y = storage::by_float_type!(s1, "apr-sparse kpconv", |T| self.run::<T>(s1, l1, s2, l2));
        Ok((y, shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        // The normalisation is a per-row constant of the forward (the count of positive
        // neighbours has no gradient, as `torch.gt` has none): scale the gradient by it.
        let c_in = x.dim(1)?;
        let inv = match x.dtype() {
            DType::F32 => storage::with_slice::<f32, _>(x, &"kpconv features", |s| {
                Ok(self.geometry.inverse_counts(&positive_rows(s, c_in)))
            })?,
            DType::F64 => storage::with_slice::<f64, _>(x, &"kpconv features", |s| {
                Ok(self.geometry.inverse_counts(&positive_rows(s, c_in)))
            })?,
            d => candle_core::bail!("apr-sparse kpconv: unsupported dtype {d:?}"),
        };
        let n = inv.len();
        let inv = Tensor::from_vec(inv, (n, 1), grad.device())?.to_dtype(grad.dtype())?;
        let gs = grad.contiguous()?.broadcast_mul(&inv)?.contiguous()?;
        let dx = if x.track_op() {
            let wt = w.transpose(1, 2)?.contiguous()?;
            let back = KpConvOp {
                geometry: self.geometry.clone(),
                transposed: true,
            };
            Some(gs.apply_op2_no_bwd(&wt, &back)?)
        } else {
            None
        };
        let dw = if w.track_op() {
            let op = KpWeightGradOp {
                geometry: self.geometry.clone(),
            };
            Some(x.contiguous()?.apply_op2_no_bwd(&gs, &op)?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}

/// `(features, scaled output gradient) → ∂L/∂W` `[K, C_in, C_out]`.
#[derive(Debug, Clone)]
struct KpWeightGradOp {
    geometry: Arc<KpGeometry>,
}

impl KpWeightGradOp {
    fn run<T: Real>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<Vec<T>> {
        let g = &self.geometry;
        let (n_in, c_in) = l1.shape().dims2()?;
        let (n_out, c_out) = l2.shape().dims2()?;
        if n_in != g.num_supports() || n_out != g.num_queries() {
            candle_core::bail!("apr-sparse kpconv weight gradient: shapes do not fit the geometry");
        }
        let x = storage::contiguous::<T>(s1, l1, &"apr-sparse kpconv: features")?;
        let gr = storage::contiguous::<T>(s2, l2, &"apr-sparse kpconv: output gradient")?;
        let k = g.num_kernel_points;
        Ok(weight_grad(&g.by_query, k, x, c_in, gr, c_out))
    }
}

impl CustomOp2 for KpWeightGradOp {
    fn name(&self) -> &'static str {
        "apr-sparse-kpconv-weight-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let shape = Shape::from((
            self.geometry.num_kernel_points,
            l1.shape().dims2()?.1,
            l2.shape().dims2()?.1,
        ));
        let dw = storage::by_float_type!(s1, "apr-sparse kpconv weight gradient", |T| self
            .run::<T>(s1, l1, s2, l2));
        Ok((dw, shape))
    }
}

fn check_args(features: &Tensor, weight: &Tensor, num_in: usize, num_k: usize) -> Result<()> {
    let fd = features.dims();
    if fd.len() != 2 || fd[0] != num_in {
        return Err(Error::shape(
            "kpconv features",
            format!("[{num_in}, C_in]"),
            fd,
        ));
    }
    let wd = weight.dims();
    if wd.len() != 3 || wd[0] != num_k || wd[1] != fd[1] {
        return Err(Error::shape(
            "kpconv weight",
            format!("[{num_k}, {}, C_out]", fd[1]),
            wd,
        ));
    }
    Ok(())
}

/// KPConv (rigid, linear influence, sum aggregation, normalised by the neighbours with
/// positive features) of `features` on the supports onto the queries of `geometry`:
/// `y_i = (Σ_k Σ_j h_kj x_j W_k) / max(1, #{j : Σ_c x_jc > 0})`.
///
/// # Shapes
/// `features`: `[N_supports, C_in]`; `weight`: `[K, C_in, C_out]`; result `[N_queries, C_out]`.
/// f32 or f64, CPU; differentiable in both operands.
pub fn kpconv(features: &Tensor, weight: &Tensor, geometry: &Arc<KpGeometry>) -> Result<Tensor> {
    check_args(
        features,
        weight,
        geometry.num_supports(),
        geometry.num_kernel_points,
    )?;
    let op = KpConvOp {
        geometry: geometry.clone(),
        transposed: false,
    };
    Ok(features
        .contiguous()?
        .apply_op2(&weight.contiguous()?, op)?)
}

/// The same computation as [`kpconv`] from candle operations, written as Predator's
/// `models/blocks.py::KPConv.forward` is (shadow point at 10⁶ and a zero feature row
/// appended, influences from the gathered neighbour offsets, `[M, K, H] × [M, H, C]`, then
/// one product per kernel point summed, divided by the positive-neighbour count). It
/// recomputes the influences from the coordinates, independently of [`KpGeometry`], and is
/// the oracle the tests compare the fused operator with.
///
/// # Shapes
/// `features`: `[N_supports, C_in]`; `weight`: `[K, C_in, C_out]`; result `[N_queries, C_out]`.
pub fn kpconv_composed(
    features: &Tensor,
    weight: &Tensor,
    queries: &[[f32; 3]],
    supports: &[[f32; 3]],
    neighbors: &Neighbors,
    kernel_points: &[[f32; 3]],
    extent: f32,
) -> Result<Tensor> {
    check_args(features, weight, supports.len(), kernel_points.len())?;
    let dev = features.device();
    let dt = features.dtype();
    let (m, h) = (neighbors.num_queries(), neighbors.width());
    let c = features.dim(1)?;
    let flat = |p: &[[f32; 3]]| -> Vec<f32> { p.iter().flatten().copied().collect() };
    let mut s = flat(supports);
    s.extend([1e6f32; 3]);
    // The geometry in f32, as the reference computes it on float32 points.
    let s_pts = Tensor::from_vec(s, (supports.len() + 1, 3), dev)?;
    let q_pts = Tensor::from_vec(flat(queries), (queries.len(), 3), dev)?;
    let kp = Tensor::from_vec(flat(kernel_points), (kernel_points.len(), 3), dev)?;
    let inds = Tensor::from_slice(neighbors.indices(), m * h, dev)?;
    let nb = s_pts
        .index_select(&inds, 0)?
        .reshape((m, h, 3))?
        .broadcast_sub(&q_pts.unsqueeze(1)?)?;
    let diff = nb
        .unsqueeze(2)?
        .broadcast_sub(&kp.reshape((1, 1, kernel_points.len(), 3))?)?;
    let dist = diff.sqr()?.sum(3)?.sqrt()?;
    // `1 − d / σ` with a true division, as `torch.clamp(1 - torch.sqrt(sq) / extent, min=0)`.
    let sigma = Tensor::new(&[extent], dev)?;
    let infl = dist
        .broadcast_div(&sigma)?
        .neg()?
        .affine(1.0, 1.0)?
        .relu()?
        .transpose(1, 2)?
        .contiguous()?
        .to_dtype(dt)?;
    let x = Tensor::cat(&[features, &Tensor::zeros((1, c), dt, dev)?], 0)?;
    let nx = x.index_select(&inds, 0)?.reshape((m, h, c))?;
    let weighted = infl.matmul(&nx)?;
    let per_kernel = weighted
        .transpose(0, 1)?
        .contiguous()?
        .matmul(&weight.contiguous()?)?;
    let out = per_kernel.sum(0)?;
    let count = nx
        .sum(2)?
        .gt(0.0)?
        .to_dtype(dt)?
        .sum(1)?
        .maximum(1.0)?
        .unsqueeze(1)?;
    Ok(out.broadcast_div(&count)?)
}
