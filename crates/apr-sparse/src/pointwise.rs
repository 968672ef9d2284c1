//! Fused element-wise custom ops on feature matrices, with hand-written backward passes:
//! ReLU, residual add + ReLU, per-channel affine `x·a + b`, row bias, and per-row L2
//! normalisation.
//!
//! candle runs large element-wise ops on its own spin-barrier thread pool, whose workers busy-wait
//! beside rayon's (which runs the convolutions); on a two-core machine the two pools fight.
//! These ops run on rayon over fixed chunks instead, and their per-channel sums are combined in
//! chunk order, so results stay independent of the thread count.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::kernels::Real;
use crate::simd::vectorized;
use crate::storage;

/// Elements per parallel task of the row-wise loops.
const CHUNK: usize = 1 << 14;

fn data<'a, T: candle_core::WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
    op: &str,
) -> candle_core::Result<&'a [T]> {
    storage::contiguous(s, l, &format_args!("{op}: an input"))
}

/// `f` over fixed chunks of `n` outputs, in parallel.
fn map_chunks<T: Real>(n: usize, f: impl Fn(usize, &mut [T]) + Sync) -> Vec<T> {
    let mut out = vec![T::default(); n];
    out.par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(c, o)| vectorized(|| f(c * CHUNK, o)));
    out
}

/// Per-channel sums of `f(row, channel)` over fixed row chunks, combined in order.
fn channel_sums(n: usize, c: usize, f: impl Fn(usize, usize) -> f64 + Sync) -> Vec<f64> {
    let rows = (CHUNK / c.max(1)).max(1);
    let parts: Vec<Vec<f64>> = (0..n.div_ceil(rows))
        .into_par_iter()
        .map(|chunk| {
            let mut acc = vec![0.0; c];
            vectorized(|| {
                for r in chunk * rows..((chunk + 1) * rows).min(n) {
                    for (j, a) in acc.iter_mut().enumerate() {
                        *a += f(r, j);
                    }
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

// ---------------------------------------------------------------------------------------------
// ReLU and add + ReLU

#[derive(Debug, Clone, Copy)]
struct Relu;

fn relu_fwd<T: Real>(s: &CpuStorage, l: &Layout) -> candle_core::Result<Vec<T>> {
    let x = data::<T>(s, l, "relu")?;
    Ok(map_chunks(x.len(), |o0, out| {
        for (o, &v) in out.iter_mut().zip(&x[o0..]) {
            *o = if v.to64() > 0.0 { v } else { T::default() };
        }
    }))
}

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "apr-sparse-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        Ok((
            storage::by_float_type!(s, "relu", |T| relu_fwd::<T>(s, l)),
            l.shape().clone(),
        ))
    }

    fn bwd(&self, _x: &Tensor, y: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(g.contiguous()?.apply_op2_no_bwd(y, &ReluMask)?))
    }
}

/// `g` where `y > 0`, else 0.
#[derive(Debug, Clone, Copy)]
struct ReluMask;

fn mask_fwd<T: Real>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> candle_core::Result<Vec<T>> {
    let g = data::<T>(s1, l1, "relu backward")?;
    let y = data::<T>(s2, l2, "relu backward")?;
    Ok(relu_mask(g, y))
}

/// `g` where `y > 0`, else 0 (the ReLU's backward from its output `y`), in parallel over fixed
/// chunks. `g` and `y` have the same length.
pub(crate) fn relu_mask<T: Real>(g: &[T], y: &[T]) -> Vec<T> {
    map_chunks(g.len(), |o0, out| {
        for ((o, &gv), &yv) in out.iter_mut().zip(&g[o0..]).zip(&y[o0..]) {
            *o = if yv > T::default() { gv } else { T::default() };
        }
    })
}

impl CustomOp2 for ReluMask {
    fn name(&self) -> &'static str {
        "apr-sparse-relu-mask"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            candle_core::bail!("relu backward: shapes differ");
        }
        Ok((
            storage::by_float_type!(s1, "relu backward", |T| mask_fwd::<T>(s1, l1, s2, l2)),
            l1.shape().clone(),
        ))
    }
}

#[derive(Debug, Clone, Copy)]
struct AddRelu;

fn add_relu_fwd<T: Real>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> candle_core::Result<Vec<T>> {
    let a = data::<T>(s1, l1, "add_relu")?;
    let b = data::<T>(s2, l2, "add_relu")?;
    Ok(map_chunks(a.len(), |o0, out| {
        for ((o, &x), &y) in out.iter_mut().zip(&a[o0..]).zip(&b[o0..]) {
            let v = x + y;
            *o = if v.to64() > 0.0 { v } else { T::default() };
        }
    }))
}

impl CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "apr-sparse-add-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            candle_core::bail!(
                "add_relu: shapes differ: {:?} and {:?}",
                l1.dims(),
                l2.dims()
            );
        }
        Ok((
            storage::by_float_type!(s1, "add_relu", |T| add_relu_fwd::<T>(s1, l1, s2, l2)),
            l1.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let m = g.contiguous()?.apply_op2_no_bwd(y, &ReluMask)?;
        Ok((Some(m.clone()), Some(m)))
    }
}

/// `max(x, 0)`, fused (differentiable).
///
/// # Shapes
/// * `x`: any contiguous f32/f64 tensor; result: the same shape
pub fn relu(x: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(Relu)
}

/// `max(a + b, 0)`, fused (differentiable).
///
/// # Shapes
/// * `a`, `b`: the same shape; result: that shape
pub fn add_relu(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    a.contiguous()?.apply_op2(&b.contiguous()?, AddRelu)
}

// ---------------------------------------------------------------------------------------------
// Per-channel affine and row bias

/// `y = x·a + b` per channel for `x = [N, C]`, `a`, `b` of `C` elements.
#[derive(Debug, Clone, Copy)]
struct Affine;

fn affine_fwd<T: Real>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    s3: &CpuStorage,
    l3: &Layout,
) -> candle_core::Result<Vec<T>> {
    let (_, c) = l1.shape().dims2()?;
    let x = data::<T>(s1, l1, "affine")?;
    let a = data::<T>(s2, l2, "affine")?;
    let b = data::<T>(s3, l3, "affine")?;
    if a.len() != c || b.len() != c {
        candle_core::bail!("affine: scale/shift must have {c} elements");
    }
    Ok(map_chunks(x.len(), |o0, out| {
        for (i, o) in out.iter_mut().enumerate() {
            let e = o0 + i;
            let j = e % c;
            *o = T::from64(x[e].to64() * a[j].to64() + b[j].to64());
        }
    }))
}

impl CustomOp3 for Affine {
    fn name(&self) -> &'static str {
        "apr-sparse-affine"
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
        Ok((
            storage::by_float_type!(s1, "affine", |T| affine_fwd::<T>(s1, l1, s2, l2, s3, l3)),
            l1.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        a: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let n = x.dim(0)?;
        let all = x.apply_op3_no_bwd(a, &g.contiguous()?, &AffineBackward)?;
        let dx = all.narrow(0, 0, n)?;
        let da = all.narrow(0, n, 1)?.reshape(a.shape())?;
        let db = all.narrow(0, n + 1, 1)?.reshape(b.shape())?;
        Ok((Some(dx), Some(da), Some(db)))
    }
}

/// From `(x, a, g)`: rows `0..N` are `g·a`, row `N` is `Σ g·x`, row `N + 1` is `Σ g`.
#[derive(Debug, Clone, Copy)]
struct AffineBackward;

fn affine_bwd<T: Real>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    s3: &CpuStorage,
    l3: &Layout,
) -> candle_core::Result<Vec<T>> {
    let (n, c) = l1.shape().dims2()?;
    let x = data::<T>(s1, l1, "affine backward")?;
    let a = data::<T>(s2, l2, "affine backward")?;
    let g = data::<T>(s3, l3, "affine backward")?;
    let da = channel_sums(n, c, |r, j| g[r * c + j].to64() * x[r * c + j].to64());
    let db = channel_sums(n, c, |r, j| g[r * c + j].to64());
    let mut out = map_chunks(n * c + 2 * c, |o0, out| {
        for (i, o) in out.iter_mut().enumerate() {
            let e = o0 + i;
            if e < n * c {
                *o = T::from64(g[e].to64() * a[e % c].to64());
            }
        }
    });
    for j in 0..c {
        out[n * c + j] = T::from64(da[j]);
        out[n * c + c + j] = T::from64(db[j]);
    }
    Ok(out)
}

impl CustomOp3 for AffineBackward {
    fn name(&self) -> &'static str {
        "apr-sparse-affine-backward"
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
        Ok((
            storage::by_float_type!(s1, "affine backward", |T| affine_bwd::<T>(
                s1, l1, s2, l2, s3, l3
            )),
            Shape::from((n + 2, c)),
        ))
    }
}

/// `x·a + b` per channel, fused (differentiable in all three).
///
/// # Shapes
/// * `x`: `[N, C]`; `a`, `b`: `C` elements (`[C]` or `[1, C]`); result `[N, C]`
pub fn channel_affine(x: &Tensor, a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?
        .apply_op3(&a.contiguous()?, &b.contiguous()?, Affine)
}

/// `x + b` per channel, fused (differentiable in both).
///
/// # Shapes
/// * `x`: `[N, C]`; `b`: `C` elements (`[C]` or `[1, C]`); result `[N, C]`
pub fn add_bias(x: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op2(&b.contiguous()?, BiasAdd)
}

#[derive(Debug, Clone, Copy)]
struct BiasAdd;

fn bias_fwd<T: Real>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> candle_core::Result<Vec<T>> {
    let (_, c) = l1.shape().dims2()?;
    let x = data::<T>(s1, l1, "add_bias")?;
    let b = data::<T>(s2, l2, "add_bias")?;
    if b.len() != c {
        candle_core::bail!("add_bias: the bias must have {c} elements");
    }
    Ok(map_chunks(x.len(), |o0, out| {
        for (i, o) in out.iter_mut().enumerate() {
            let e = o0 + i;
            *o = x[e] + b[e % c];
        }
    }))
}

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "apr-sparse-add-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        Ok((
            storage::by_float_type!(s1, "add_bias", |T| bias_fwd::<T>(s1, l1, s2, l2)),
            l1.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let db = g.apply_op1_no_bwd(&ColumnSum)?.reshape(b.shape())?;
        Ok((Some(g), Some(db)))
    }
}

/// `Σ_rows g` of `[N, C]` as `[C]`, in fixed chunk order.
#[derive(Debug, Clone, Copy)]
struct ColumnSum;

fn column_sum_fwd<T: Real>(s: &CpuStorage, l: &Layout) -> candle_core::Result<Vec<T>> {
    let (n, c) = l.shape().dims2()?;
    let g = data::<T>(s, l, "column sum")?;
    Ok(channel_sums(n, c, |r, j| g[r * c + j].to64())
        .into_iter()
        .map(T::from64)
        .collect())
}

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "apr-sparse-column-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (_, c) = l.shape().dims2()?;
        Ok((
            storage::by_float_type!(s, "column sum", |T| column_sum_fwd::<T>(s, l)),
            Shape::from(c),
        ))
    }
}

// ---------------------------------------------------------------------------------------------
// L2 normalisation

/// `y = x / √(Σ x² + ε)` per row of `[N, C]`.
#[derive(Debug, Clone, Copy)]
struct L2Normalize {
    eps: f64,
}

fn row_norms<T: Real>(x: &[T], c: usize, eps: f64) -> Vec<f64> {
    let n = x.len() / c.max(1);
    let rows = (CHUNK / c.max(1)).max(1);
    let mut norms = vec![0.0; n];
    norms
        .par_chunks_mut(rows)
        .enumerate()
        .for_each(|(chunk, out)| {
            for (i, o) in out.iter_mut().enumerate() {
                let r = chunk * rows + i;
                let s: f64 = x[r * c..(r + 1) * c]
                    .iter()
                    .map(|v| v.to64() * v.to64())
                    .sum();
                *o = (s + eps).sqrt();
            }
        });
    norms
}

fn l2_fwd<T: Real>(s: &CpuStorage, l: &Layout, eps: f64) -> candle_core::Result<Vec<T>> {
    let (_, c) = l.shape().dims2()?;
    let x = data::<T>(s, l, "l2_normalize")?;
    let norms = row_norms(x, c, eps);
    Ok(map_chunks(x.len(), |o0, out| {
        for (i, o) in out.iter_mut().enumerate() {
            let e = o0 + i;
            *o = T::from64(x[e].to64() / norms[e / c]);
        }
    }))
}

impl CustomOp1 for L2Normalize {
    fn name(&self) -> &'static str {
        "apr-sparse-l2-normalize"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        Ok((
            storage::by_float_type!(s, "l2_normalize", |T| l2_fwd::<T>(s, l, self.eps)),
            l.shape().clone(),
        ))
    }

    fn bwd(&self, x: &Tensor, y: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(x.apply_op3_no_bwd(
            y,
            &g.contiguous()?,
            &L2NormalizeBackward { eps: self.eps },
        )?))
    }
}

/// From `(x, y, g)`: `(g − y·(y·g)) / ‖x‖_ε` per row.
#[derive(Debug, Clone, Copy)]
struct L2NormalizeBackward {
    eps: f64,
}

fn l2_bwd<T: Real>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    s3: &CpuStorage,
    l3: &Layout,
    eps: f64,
) -> candle_core::Result<Vec<T>> {
    let (_, c) = l1.shape().dims2()?;
    let x = data::<T>(s1, l1, "l2_normalize backward")?;
    let y = data::<T>(s2, l2, "l2_normalize backward")?;
    let g = data::<T>(s3, l3, "l2_normalize backward")?;
    let norms = row_norms(x, c, eps);
    let rows = (CHUNK / c.max(1)).max(1);
    let mut out = vec![T::default(); x.len()];
    out.par_chunks_mut(rows * c.max(1))
        .enumerate()
        .for_each(|(chunk, o)| {
            for (i, orow) in o.chunks_mut(c).enumerate() {
                let r = chunk * rows + i;
                let (yr, gr) = (&y[r * c..(r + 1) * c], &g[r * c..(r + 1) * c]);
                let dot: f64 = yr.iter().zip(gr).map(|(a, b)| a.to64() * b.to64()).sum();
                for j in 0..c {
                    orow[j] = T::from64((gr[j].to64() - yr[j].to64() * dot) / norms[r]);
                }
            }
        });
    Ok(out)
}

impl CustomOp3 for L2NormalizeBackward {
    fn name(&self) -> &'static str {
        "apr-sparse-l2-normalize-backward"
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
        Ok((
            storage::by_float_type!(s1, "l2_normalize backward", |T| l2_bwd::<T>(
                s1, l1, s2, l2, s3, l3, self.eps
            )),
            l1.shape().clone(),
        ))
    }
}

/// Per-row `x / √(Σ x² + ε)`, fused (differentiable).
///
/// # Shapes
/// * `x`: `[N, C]`; result `[N, C]`
pub fn l2_normalize(x: &Tensor, eps: f64) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(L2Normalize { eps })
}
