//! A fused dense layer on feature matrices: `y = act(x·Wᵀ + b)` with `act` the identity or
//! ReLU, as one candle `CustomOp3` with a hand-written backward (PyTorch's `nn.Linear`
//! layout: `W` is `[out, in]`, `b` is `[out]`).
//!
//! Composed from candle ops, one such layer is four graph nodes (`matmul`, the bias broadcast,
//! `broadcast_add`, `relu`), and candle's backward pass allocates a zeroed gradient for every
//! node's input and adds into it, and reduces the bias gradient with a strided sum. On the
//! APR decoder's `[N, 512]` hidden layers that bookkeeping cost more than the matrix products
//! themselves. Here the forward is one GEMM per block of rows with the bias and the ReLU applied
//! in place, and the backward is one pass over fixed chunks of rows that masks the output
//! gradient by `y > 0` and produces `∂L/∂x = dz·W`, the chunk's part of `∂L/∂W = dzᵀ·x` and
//! of `∂L/∂b = Σ dz`; the parts are summed in chunk order (the bias part in `f64`), so every
//! result is bitwise identical across runs and thread counts. [`linear_composed`] is the same
//! layer from candle ops, kept as the oracle.

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::kernels::{Real, View, gemm_into};
use crate::simd::vectorized;
use crate::storage;
use crate::{Error, Result};

/// Rows per forward task.
const FORWARD_ROWS: usize = 256;

/// Rows per backward task (a fixed constant: the weight-gradient sum runs in this chunk order).
const BACKWARD_ROWS: usize = 2048;

/// The activation after the affine map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// `y = x·Wᵀ + b`.
    Identity,
    /// `y = max(x·Wᵀ + b, 0)`; the gradient is passed where `y > 0` (PyTorch's convention at 0).
    Relu,
}

#[derive(Debug, Clone, Copy)]
struct LinearOp {
    activation: Activation,
}

/// Checks `x [N, in]`, `w [out, in]`, `b [out]` and returns `(N, in, out)`.
fn dims(l1: &Layout, l2: &Layout, l3: &Layout) -> candle_core::Result<(usize, usize, usize)> {
    let (n, c_in) = l1.shape().dims2()?;
    let (c_out, w_in) = l2.shape().dims2()?;
    if w_in != c_in || l3.shape().elem_count() != c_out {
        candle_core::bail!(
            "apr-sparse linear: x {:?}, weight {:?} and bias {:?} do not fit ([N, in], [out, in], [out])",
            l1.shape().dims(),
            l2.shape().dims(),
            l3.shape().dims()
        );
    }
    Ok((n, c_in, c_out))
}

/// `y = act(x·Wᵀ + b)`, `[n × c_out]`.
fn forward<T: Real>(
    x: &[T],
    w: &[T],
    b: &[T],
    n: usize,
    c_in: usize,
    c_out: usize,
    activation: Activation,
) -> Vec<T> {
    let mut y = vec![T::default(); n * c_out];
    if c_out == 0 {
        return y;
    }
    y.par_chunks_mut(FORWARD_ROWS * c_out)
        .enumerate()
        .for_each(|(chunk, out)| {
            let r0 = chunk * FORWARD_ROWS;
            let m = out.len() / c_out;
            for row in out.chunks_mut(c_out) {
                row.copy_from_slice(b);
            }
            if c_in > 0 {
                let lhs = View {
                    ptr: x[r0 * c_in..].as_ptr(),
                    rs: c_in as isize,
                    cs: 1,
                };
                // Wᵀ (c_in × c_out): element (i, o) = w[o·c_in + i].
                let rhs = View {
                    ptr: w.as_ptr(),
                    rs: 1,
                    cs: c_in as isize,
                };
                // SAFETY: x holds m rows of c_in from r0, w is c_out × c_in, out is m × c_out.
                unsafe { gemm_into(m, c_out, c_in, out.as_mut_ptr(), c_out, true, lhs, rhs) };
            }
            if activation == Activation::Relu {
                vectorized(|| {
                    for v in out.iter_mut() {
                        *v = if *v > T::default() { *v } else { T::default() };
                    }
                })
            }
        });
    y
}

/// From `(x, w, y, ∂L/∂y)`: `[∂L/∂x (n·c_in) | ∂L/∂W (c_out·c_in) | ∂L/∂b (c_out)]`.
#[allow(clippy::too_many_arguments)]
fn backward<T: Real>(
    x: &[T],
    w: &[T],
    y: &[T],
    g: &[T],
    n: usize,
    c_in: usize,
    c_out: usize,
    activation: Activation,
) -> Vec<T> {
    let size = c_out * c_in;
    let mut out = vec![T::default(); n * c_in + size + c_out];
    let (dx, tail) = out.split_at_mut(n * c_in);
    if c_out == 0 || n == 0 {
        return out;
    }
    let task = |chunk: usize, dxc: &mut [T]| -> (Vec<T>, Vec<f64>) {
        let r0 = chunk * BACKWARD_ROWS;
        let m = (n - r0).min(BACKWARD_ROWS);
        let gc = &g[r0 * c_out..(r0 + m) * c_out];
        let masked;
        let dz: &[T] = match activation {
            Activation::Identity => gc,
            Activation::Relu => {
                let yc = &y[r0 * c_out..(r0 + m) * c_out];
                masked = vectorized(|| {
                    gc.iter()
                        .zip(yc)
                        .map(|(&gv, &yv)| if yv > T::default() { gv } else { T::default() })
                        .collect::<Vec<T>>()
                });
                &masked
            }
        };
        let mut db = vec![0f64; c_out];
        vectorized(|| {
            for row in dz.chunks_exact(c_out) {
                for (a, &v) in db.iter_mut().zip(row) {
                    *a += v.to64();
                }
            }
        });
        let mut dw = vec![T::default(); size];
        if c_in > 0 {
            let dz_rows = View {
                ptr: dz.as_ptr(),
                rs: c_out as isize,
                cs: 1,
            };
            let w_rows = View {
                ptr: w.as_ptr(),
                rs: c_in as isize,
                cs: 1,
            };
            // SAFETY: dz is m × c_out, w is c_out × c_in, dxc is m × c_in.
            unsafe {
                gemm_into(
                    m,
                    c_in,
                    c_out,
                    dxc.as_mut_ptr(),
                    c_in,
                    false,
                    dz_rows,
                    w_rows,
                )
            };
            // dzᵀ (c_out × m): element (o, r) = dz[r·c_out + o].
            let dz_t = View {
                ptr: dz.as_ptr(),
                rs: 1,
                cs: c_out as isize,
            };
            let x_rows = View {
                ptr: x[r0 * c_in..].as_ptr(),
                rs: c_in as isize,
                cs: 1,
            };
            // SAFETY: x holds m rows of c_in from r0; dw is c_out × c_in.
            unsafe { gemm_into(c_out, c_in, m, dw.as_mut_ptr(), c_in, false, dz_t, x_rows) };
        }
        (dw, db)
    };
    let parts: Vec<(Vec<T>, Vec<f64>)> = if c_in == 0 {
        (0..n.div_ceil(BACKWARD_ROWS))
            .into_par_iter()
            .map(|chunk| task(chunk, &mut []))
            .collect()
    } else {
        dx.par_chunks_mut(BACKWARD_ROWS * c_in)
            .enumerate()
            .map(|(chunk, dxc)| task(chunk, dxc))
            .collect()
    };
    let (dw, db) = tail.split_at_mut(size);
    let mut db64 = vec![0f64; c_out];
    for (i, (pw, pb)) in parts.iter().enumerate() {
        if i == 0 {
            dw.copy_from_slice(pw);
        } else {
            for (a, &v) in dw.iter_mut().zip(pw) {
                *a += v;
            }
        }
        for (a, &v) in db64.iter_mut().zip(pb) {
            *a += v;
        }
    }
    for (d, v) in db.iter_mut().zip(db64) {
        *d = T::from64(v);
    }
    out
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "apr-sparse-linear"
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
        let (n, c_in, c_out) = dims(l1, l2, l3)?;
        let y = storage::by_float_type!(s1, "apr-sparse linear", |T| {
            let x = storage::contiguous::<T>(s1, l1, &"apr-sparse linear: x")?;
            let w = storage::contiguous::<T>(s2, l2, &"apr-sparse linear: weight")?;
            let b = storage::contiguous::<T>(s3, l3, &"apr-sparse linear: bias")?;
            candle_core::Result::Ok(forward(x, w, b, n, c_in, c_out, self.activation))
        });
        Ok((y, Shape::from((n, c_out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, c_in) = x.dims2()?;
        let c_out = w.dim(0)?;
        let op = LinearBackwardOp {
            activation: self.activation,
            y: y.contiguous()?,
        };
        let all = x.apply_op3_no_bwd(w, &grad.contiguous()?, &op)?;
        let dx = all.narrow(0, 0, n * c_in)?.reshape((n, c_in))?;
        let dw = all
            .narrow(0, n * c_in, c_out * c_in)?
            .reshape((c_out, c_in))?;
        let db = all
            .narrow(0, n * c_in + c_out * c_in, c_out)?
            .reshape(b.shape())?;
        Ok((
            x.track_op().then_some(dx),
            w.track_op().then_some(dw),
            b.track_op().then_some(db),
        ))
    }
}

/// The backward kernel as an op of `(x, w, ∂L/∂y)`, reading the forward output `y` for the
/// ReLU mask.
#[derive(Debug, Clone)]
struct LinearBackwardOp {
    activation: Activation,
    y: Tensor,
}

impl CustomOp3 for LinearBackwardOp {
    fn name(&self) -> &'static str {
        "apr-sparse-linear-backward"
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
        let (n, c_in) = l1.shape().dims2()?;
        let (c_out, w_in) = l2.shape().dims2()?;
        if w_in != c_in || l3.shape().dims2()? != (n, c_out) {
            candle_core::bail!("apr-sparse linear backward: inputs do not fit the forward shapes");
        }
        let all = storage::by_float_type!(s1, "apr-sparse linear backward", |T| {
            let x = storage::contiguous::<T>(s1, l1, &"apr-sparse linear: x")?;
            let w = storage::contiguous::<T>(s2, l2, &"apr-sparse linear: weight")?;
            let g = storage::contiguous::<T>(s3, l3, &"apr-sparse linear: output gradient")?;
            storage::with_slice::<T, _>(&self.y, &"apr-sparse linear: output", |y| {
                if y.len() != g.len() {
                    candle_core::bail!("apr-sparse linear backward: output and gradient differ");
                }
                Ok(backward(x, w, y, g, n, c_in, c_out, self.activation))
            })
        });
        Ok((all, Shape::from(n * c_in + c_out * c_in + c_out)))
    }
}

fn check(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<()> {
    let (xd, wd) = (x.dims(), w.dims());
    if xd.len() != 2 {
        return Err(Error::shape("linear input", "[N, in]", xd));
    }
    if wd.len() != 2 || wd[1] != xd[1] {
        return Err(Error::shape(
            "linear weight",
            format!("[out, {}]", xd[1]),
            wd,
        ));
    }
    if b.elem_count() != wd[0] || b.rank() > 2 {
        return Err(Error::shape(
            "linear bias",
            format!("[{}]", wd[0]),
            b.dims(),
        ));
    }
    Ok(())
}

/// `act(x·Wᵀ + b)` as one fused, differentiable op (module docs).
///
/// # Shapes
/// * `x`: `[N, in]`; `weight`: `[out, in]`; `bias`: `out` elements; result `[N, out]`
pub fn linear(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    activation: Activation,
) -> Result<Tensor> {
    check(x, weight, bias)?;
    Ok(x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LinearOp { activation },
    )?)
}

/// The same layer from candle ops (the oracle of [`linear`]).
///
/// # Shapes
/// * as [`linear`]
pub fn linear_composed(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    activation: Activation,
) -> Result<Tensor> {
    check(x, weight, bias)?;
    let z = x
        .matmul(&weight.t()?)?
        .broadcast_add(&bias.flatten_all()?)?;
    Ok(match activation {
        Activation::Identity => z,
        Activation::Relu => z.relu()?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::max_abs_diff;
    use candle_core::{DType, Device, Var};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random(shape: (usize, usize), seed: u64) -> Vec<f64> {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        (0..shape.0 * shape.1)
            .map(|_| r.random_range(-1.0..1.0))
            .collect()
    }

    fn vars(n: usize, c_in: usize, c_out: usize, seed: u64) -> (Var, Var, Var) {
        let d = Device::Cpu;
        let x = Var::from_vec(random((n, c_in), seed), (n, c_in), &d).unwrap();
        let w = Var::from_vec(random((c_out, c_in), seed + 1), (c_out, c_in), &d).unwrap();
        let b = Var::from_vec(random((1, c_out), seed + 2), c_out, &d).unwrap();
        (x, w, b)
    }

    /// Values and all three gradients against the candle-ops oracle in f64, on sizes that
    /// cross the forward and backward chunk boundaries, for both activations.
    #[test]
    fn matches_the_composed_oracle() {
        for (n, c_in, c_out, act) in [
            (5, 3, 4, Activation::Identity),
            (BACKWARD_ROWS + 300, 32, 70, Activation::Relu),
            (FORWARD_ROWS * 3 + 1, 17, 12, Activation::Identity),
            (2 * BACKWARD_ROWS + 1, 9, 5, Activation::Relu),
        ] {
            let (x, w, b) = vars(n, c_in, c_out, n as u64);
            let probe = Tensor::from_vec(random((n, c_out), 99), (n, c_out), &Device::Cpu).unwrap();
            let fused = linear(&x, &w, &b, act).unwrap();
            let composed = linear_composed(&x, &w, &b, act).unwrap();
            assert!(
                max_abs_diff(&fused, &composed) < 1e-12,
                "values at {n}×{c_in}→{c_out}"
            );
            let gf = (&fused * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let gc = (&composed * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for (v, what) in [(&x, "x"), (&w, "weight"), (&b, "bias")] {
                let a = gf.get(v.as_tensor()).unwrap();
                let c = gc.get(v.as_tensor()).unwrap();
                assert_eq!(a.dims(), c.dims(), "{what} gradient shape");
                let scale = 1.0 + n as f64 * 1e-3;
                assert!(
                    max_abs_diff(a, c) < 1e-10 * scale,
                    "{what} gradient at {n}×{c_in}→{c_out}: {}",
                    max_abs_diff(a, c)
                );
            }
            if act == Activation::Relu {
                let v = fused.flatten_all().unwrap().to_vec1::<f64>().unwrap();
                assert!(v.iter().all(|&e| e >= 0.0));
                assert!(v.contains(&0.0) && v.iter().any(|&e| e > 0.0));
            }
        }
    }

    /// The gradient of an input that is not a variable is not computed, and f32 works.
    #[test]
    fn constants_get_no_gradient_and_f32_runs() {
        let d = Device::Cpu;
        let x = Tensor::from_vec(random((40, 6), 1), (40, 6), &d)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let w = Var::from_tensor(
            &Tensor::from_vec(random((3, 6), 2), (3, 6), &d)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap(),
        )
        .unwrap();
        let b = Var::zeros(3, DType::F32, &d).unwrap();
        let y = linear(&x, &w, &b, Activation::Relu).unwrap();
        assert_eq!(y.dims(), &[40, 3]);
        let g = y.sum_all().unwrap().backward().unwrap();
        assert!(g.get(&x).is_none());
        assert_eq!(g.get(w.as_tensor()).unwrap().dims(), &[3, 6]);
        assert_eq!(g.get(b.as_tensor()).unwrap().dims(), &[3]);
    }

    /// Results do not depend on the thread count.
    #[test]
    fn bitwise_identical_across_thread_counts() {
        let (x, w, b) = vars(3 * BACKWARD_ROWS + 7, 24, 40, 5);
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    let y = linear(&x, &w, &b, Activation::Relu).unwrap();
                    let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
                    [
                        y,
                        g.get(x.as_tensor()).unwrap().clone(),
                        g.get(w.as_tensor()).unwrap().clone(),
                        g.get(b.as_tensor()).unwrap().clone(),
                    ]
                    .map(|t| t.flatten_all().unwrap().to_vec1::<f64>().unwrap())
                })
        };
        assert_eq!(run(1), run(3));
    }

    #[test]
    fn shape_errors_name_the_argument() {
        let (x, w, b) = vars(4, 3, 2, 0);
        let e = linear(&x, &w.t().unwrap(), &b, Activation::Identity).unwrap_err();
        assert!(e.to_string().contains("linear weight"), "{e}");
        let b3 = Tensor::zeros(3, DType::F64, &Device::Cpu).unwrap();
        let e = linear(&x, &w, &b3, Activation::Identity).unwrap_err();
        assert!(e.to_string().contains("linear bias"), "{e}");
    }
}
