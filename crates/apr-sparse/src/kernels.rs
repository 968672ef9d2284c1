//! Fused CPU kernels of the sparse convolution: gather → GEMM → accumulate, in blocks.
//!
//! * [`conv_forward`]: the output rows are cut into blocks of `KernelMap::block_rows` rows
//!   (≤ 1024, so a block of outputs plus its gathered inputs stays in L2). For each block and
//!   each offset `k`, the block's pairs of `k` are a contiguous segment: their input rows are
//!   gathered into a buffer, multiplied by `W_k` with the `gemm` crate (single-threaded inside
//!   a block) and added to their output rows. Where a segment's input rows are consecutive the
//!   gather is skipped, and where its output rows are consecutive the GEMM accumulates straight
//!   into the block. Blocks run in parallel (rayon).
//! * [`conv_weight_grad`]: `∂L/∂W_k = Σ_pairs x_inᵀ · g_out`, computed over fixed chunks of at
//!   most [`WGRAD_CHUNK`] pairs of one offset, in parallel, then summed per offset in chunk
//!   order.
//!
//! With at most [`DIRECT_CHANNELS`] input or output channels (the first layer of a network
//! fed with one constant channel) both kernels multiply-add pair by pair instead.
//!
//! The gradient with respect to the input features is [`conv_forward`] on the transposed map
//! with `W_kᵀ`. Every floating-point sum runs in an order fixed by the kernel map alone, so all
//! three results are bitwise identical across runs and thread counts.

use gemm::Parallelism;
use rayon::prelude::*;

use crate::kernel_map::KernelMap;
use crate::simd::vectorized;

/// Pairs per weight-gradient task.
pub const WGRAD_CHUNK: usize = 4096;

/// Below this many input or output channels the kernels multiply-add pair by pair instead
/// of calling a GEMM (a GEMM with an inner or outer dimension of 1–4 is mostly overhead).
pub const DIRECT_CHANNELS: usize = 4;

/// The element types the kernels run on (`f32`, `f64`).
pub trait Element:
    Copy
    + Send
    + Sync
    + Default
    + std::ops::AddAssign
    + std::ops::MulAssign
    + std::ops::Add<Output = Self>
    + std::ops::Mul<Output = Self>
    + 'static
{
    /// The multiplicative identity.
    const ONE: Self;
}

impl Element for f32 {
    const ONE: f32 = 1.0;
}

impl Element for f64 {
    const ONE: f64 = 1.0;
}

/// [`Element`]s that convert to and from `f64` (used for exact per-channel sums).
pub(crate) trait Real: Element + candle_core::WithDType {
    fn to64(self) -> f64;
    fn from64(v: f64) -> Self;
}

impl Real for f32 {
    #[inline]
    fn to64(self) -> f64 {
        self as f64
    }
    #[inline]
    fn from64(v: f64) -> Self {
        v as f32
    }
}

impl Real for f64 {
    #[inline]
    fn to64(self) -> f64 {
        self
    }
    #[inline]
    fn from64(v: f64) -> Self {
        v
    }
}

/// A row-major matrix view `(ptr, row stride, column stride)`.
#[derive(Clone, Copy)]
pub(crate) struct View<T> {
    pub(crate) ptr: *const T,
    pub(crate) rs: isize,
    pub(crate) cs: isize,
}

/// `dst[m × n] (+)= lhs[m × k] · rhs[k × n]`, single-threaded.
///
/// # Safety
/// The views must cover the addressed elements; `dst` is row-major with row stride `dst_rs`.
#[inline]
pub(crate) unsafe fn gemm_into<T: Element>(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut T,
    dst_rs: usize,
    accumulate: bool,
    lhs: View<T>,
    rhs: View<T>,
) {
    // SAFETY: the caller guarantees the views; gemm reads lhs/rhs and writes dst only.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            lhs.ptr,
            lhs.cs,
            lhs.rs,
            rhs.ptr,
            rhs.cs,
            rhs.rs,
            T::ONE,
            T::ONE,
            false,
            false,
            false,
            Parallelism::None,
        )
    }
}

fn consecutive(rows: &[u32]) -> bool {
    rows.windows(2).all(|w| w[1] == w[0] + 1)
}

fn gather<T: Element>(src: &[T], cols: usize, rows: &[u32], buf: &mut Vec<T>) {
    buf.clear();
    buf.reserve(rows.len() * cols);
    for &r in rows {
        let r = r as usize * cols;
        buf.extend_from_slice(&src[r..r + cols]);
    }
}

/// `y[num_out × c_out] = Σ_k scatter_out(gather_in(x) · W_k)`.
///
/// `x` is `[num_in × c_in]` row-major. `w` is `[K, c_in, c_out]`, or, with
/// `weight_transposed`, `[K, c_out, c_in]` used as its per-offset transpose.
pub fn conv_forward<T: Element>(
    map: &KernelMap,
    x: &[T],
    c_in: usize,
    w: &[T],
    c_out: usize,
    weight_transposed: bool,
) -> Vec<T> {
    let num_k = map.kernel_volume();
    assert_eq!(
        x.len(),
        map.num_in() * c_in,
        "input features do not match the kernel map"
    );
    assert_eq!(
        w.len(),
        num_k * c_in * c_out,
        "weights do not match the kernel map"
    );
    let mut y = vec![T::default(); map.num_out() * c_out];
    if c_out == 0 || c_in == 0 {
        return y;
    }
    let rows = map.block_rows();
    let in_rows = map.all_in_rows();
    let out_rows = map.all_out_rows();
    // Per-offset weight view `c_in × c_out`.
    let (w_rs, w_cs) = if weight_transposed {
        (1, c_in as isize)
    } else {
        (c_out as isize, 1)
    };
    let x_addr = x.as_ptr() as usize;
    let w_addr = w.as_ptr() as usize;
    y.par_chunks_mut(rows * c_out)
        .enumerate()
        .for_each(|(b, block)| {
            vectorized(|| {
                let x_ptr = x_addr as *const T;
                let w_ptr = w_addr as *const T;
                let o0 = b * rows;
                let mut gbuf: Vec<T> = Vec::new();
                let mut tbuf: Vec<T> = Vec::new();
                for k in 0..num_k {
                    let (s, e) = map.segment(k, b);
                    if s == e {
                        continue;
                    }
                    let m = e - s;
                    let ins = &in_rows[s..e];
                    let outs = &out_rows[s..e];
                    if c_in.min(c_out) <= DIRECT_CHANNELS {
                        // Too narrow for a GEMM to pay off: multiply-add pair by pair.
                        let wk = &w[k * c_in * c_out..(k + 1) * c_in * c_out];
                        for (&i, &o) in ins.iter().zip(outs) {
                            let xr = &x[i as usize * c_in..(i as usize + 1) * c_in];
                            let dst = &mut block[(o as usize - o0) * c_out..][..c_out];
                            if weight_transposed {
                                // W_k(r, c) = wk[c·c_in + r]: a dot product per output channel.
                                for (c, d) in dst.iter_mut().enumerate() {
                                    let mut acc = T::default();
                                    for (&xv, &wv) in xr.iter().zip(&wk[c * c_in..(c + 1) * c_in]) {
                                        acc += xv * wv;
                                    }
                                    *d += acc;
                                }
                            } else {
                                for (r, &xv) in xr.iter().enumerate() {
                                    for (d, &wv) in
                                        dst.iter_mut().zip(&wk[r * c_out..(r + 1) * c_out])
                                    {
                                        *d += xv * wv;
                                    }
                                }
                            }
                        }
                        continue;
                    }
                    let lhs = if consecutive(ins) {
                        View {
                            // SAFETY: ins[0] + m - 1 < num_in, checked when the map was built.
                            ptr: unsafe { x_ptr.add(ins[0] as usize * c_in) },
                            rs: c_in as isize,
                            cs: 1,
                        }
                    } else {
                        gather(x, c_in, ins, &mut gbuf);
                        View {
                            ptr: gbuf.as_ptr(),
                            rs: c_in as isize,
                            cs: 1,
                        }
                    };
                    let rhs = View {
                        // SAFETY: k < K, the weight slice holds K·c_in·c_out elements.
                        ptr: unsafe { w_ptr.add(k * c_in * c_out) },
                        rs: w_rs,
                        cs: w_cs,
                    };
                    if outs[m - 1] - outs[0] == (m - 1) as u32 {
                        // Consecutive outputs: accumulate straight into the block.
                        let first = outs[0] as usize - o0;
                        // SAFETY: rows first..first+m lie in this block (segment of block b).
                        unsafe {
                            gemm_into(
                                m,
                                c_out,
                                c_in,
                                block.as_mut_ptr().add(first * c_out),
                                c_out,
                                true,
                                lhs,
                                rhs,
                            )
                        };
                    } else {
                        tbuf.clear();
                        tbuf.resize(m * c_out, T::default());
                        // SAFETY: tbuf holds m·c_out elements.
                        unsafe {
                            gemm_into(m, c_out, c_in, tbuf.as_mut_ptr(), c_out, false, lhs, rhs)
                        };
                        for (j, &o) in outs.iter().enumerate() {
                            let dst = &mut block[(o as usize - o0) * c_out..][..c_out];
                            for (d, &t) in dst.iter_mut().zip(&tbuf[j * c_out..(j + 1) * c_out]) {
                                *d += t;
                            }
                        }
                    }
                }
            })
        });
    y
}

/// `∂L/∂W[K × c_in × c_out] = Σ_k Σ_pairs x[in]ᵀ · g[out]` for `x = [num_in × c_in]`,
/// `g = [num_out × c_out]`.
pub fn conv_weight_grad<T: Element>(
    map: &KernelMap,
    x: &[T],
    c_in: usize,
    g: &[T],
    c_out: usize,
) -> Vec<T> {
    conv_weight_grad_chunked(map, x, c_in, g, c_out, WGRAD_CHUNK)
}

#[doc(hidden)]
pub fn conv_weight_grad_chunked<T: Element>(
    map: &KernelMap,
    x: &[T],
    c_in: usize,
    g: &[T],
    c_out: usize,
    chunk: usize,
) -> Vec<T> {
    let num_k = map.kernel_volume();
    assert_eq!(
        x.len(),
        map.num_in() * c_in,
        "input features do not match the kernel map"
    );
    assert_eq!(
        g.len(),
        map.num_out() * c_out,
        "output gradient does not match the kernel map"
    );
    let size = c_in * c_out;
    let mut dw = vec![T::default(); num_k * size];
    if size == 0 {
        return dw;
    }
    // Fixed tasks: (offset, first pair, end pair).
    let mut tasks = Vec::new();
    for k in 0..num_k {
        let (s, e) = map.offset_range(k);
        let mut a = s;
        while a < e {
            let b = (a + chunk).min(e);
            tasks.push((k, a, b));
            a = b;
        }
    }
    let in_rows = map.all_in_rows();
    let out_rows = map.all_out_rows();
    let partials: Vec<Vec<T>> = tasks
        .par_iter()
        .map(|&(_, s, e)| {
            vectorized(|| {
                let m = e - s;
                let ins = &in_rows[s..e];
                let outs = &out_rows[s..e];
                if c_in.min(c_out) <= DIRECT_CHANNELS {
                    let mut part = vec![T::default(); size];
                    for (&i, &o) in ins.iter().zip(outs) {
                        let xr = &x[i as usize * c_in..(i as usize + 1) * c_in];
                        let gr = &g[o as usize * c_out..(o as usize + 1) * c_out];
                        for (r, &xv) in xr.iter().enumerate() {
                            for (p, &gv) in part[r * c_out..(r + 1) * c_out].iter_mut().zip(gr) {
                                *p += xv * gv;
                            }
                        }
                    }
                    return part;
                }
                let mut xb = Vec::new();
                let mut gb = Vec::new();
                let xp = if consecutive(ins) {
                    &x[ins[0] as usize * c_in..]
                } else {
                    gather(x, c_in, ins, &mut xb);
                    &xb[..]
                };
                let gp = if consecutive(outs) {
                    &g[outs[0] as usize * c_out..]
                } else {
                    gather(g, c_out, outs, &mut gb);
                    &gb[..]
                };
                let mut part = vec![T::default(); size];
                // lhs = xᵀ (c_in × m): element (r, j) = xp[j·c_in + r].
                let lhs = View {
                    ptr: xp.as_ptr(),
                    rs: 1,
                    cs: c_in as isize,
                };
                let rhs = View {
                    ptr: gp.as_ptr(),
                    rs: c_out as isize,
                    cs: 1,
                };
                // SAFETY: xp holds m·c_in elements from its start, gp m·c_out, part c_in·c_out.
                unsafe { gemm_into(c_in, c_out, m, part.as_mut_ptr(), c_out, false, lhs, rhs) };
                part
            })
        })
        .collect();
    for (&(k, _, _), part) in tasks.iter().zip(&partials) {
        for (d, &p) in dw[k * size..(k + 1) * size].iter_mut().zip(part) {
            *d += p;
        }
    }
    dw
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::coords::CoordinateSet;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn naive_forward(map: &KernelMap, x: &[f64], c_in: usize, w: &[f64], c_out: usize) -> Vec<f64> {
        let mut y = vec![0.0; map.num_out() * c_out];
        for k in 0..map.kernel_volume() {
            let (ins, outs) = map.pairs(k);
            for (&i, &o) in ins.iter().zip(outs) {
                for c in 0..c_out {
                    let mut acc = 0.0;
                    for r in 0..c_in {
                        acc += x[i as usize * c_in + r] * w[(k * c_in + r) * c_out + c];
                    }
                    y[o as usize * c_out + c] += acc;
                }
            }
        }
        y
    }

    fn random_map(seed: u64, n: usize) -> KernelMap {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut coords = Vec::new();
        let mut seen = std::collections::HashSet::new();
        while coords.len() < n {
            let c = [
                0,
                rng.random_range(0..12),
                rng.random_range(0..12),
                rng.random_range(0..12),
            ];
            if seen.insert(c) {
                coords.push(c);
            }
        }
        KernelMap::submanifold(&CoordinateSet::new(1, coords).unwrap(), 3).unwrap()
    }

    #[test]
    fn forward_and_weight_grad_match_a_naive_loop() {
        let map = random_map(1, 700);
        let (c_in, c_out) = (5, 7);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let x: Vec<f64> = (0..map.num_in() * c_in)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let w: Vec<f64> = (0..27 * c_in * c_out)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let y = conv_forward(&map, &x, c_in, &w, c_out, false);
        let y_ref = naive_forward(&map, &x, c_in, &w, c_out);
        for (a, b) in y.iter().zip(&y_ref) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        // Weight gradient of L = Σ y ⊙ g is Σ x_inᵀ g_out.
        let g: Vec<f64> = (0..map.num_out() * c_out)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let dw = conv_weight_grad(&map, &x, c_in, &g, c_out);
        for k in [0, 4, 13, 26] {
            let (ins, outs) = map.pairs(k);
            for r in 0..c_in {
                for c in 0..c_out {
                    let want: f64 = ins
                        .iter()
                        .zip(outs)
                        .map(|(&i, &o)| x[i as usize * c_in + r] * g[o as usize * c_out + c])
                        .sum();
                    let got = dw[(k * c_in + r) * c_out + c];
                    assert!((want - got).abs() < 1e-10, "k {k}: {want} vs {got}");
                }
            }
        }
        // The transposed-weight path on the transposed map is the input gradient g · W_kᵀ.
        let dx = conv_forward(&map.transposed(), &g, c_out, &w, c_in, true);
        let mut dx_ref = vec![0.0; map.num_in() * c_in];
        for k in 0..27 {
            let (ins, outs) = map.pairs(k);
            for (&i, &o) in ins.iter().zip(outs) {
                for r in 0..c_in {
                    for c in 0..c_out {
                        dx_ref[i as usize * c_in + r] +=
                            g[o as usize * c_out + c] * w[(k * c_in + r) * c_out + c];
                    }
                }
            }
        }
        for (a, b) in dx.iter().zip(&dx_ref) {
            assert!((a - b).abs() < 1e-10, "{a} vs {b}");
        }
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let map = random_map(3, 1500);
        let (c_in, c_out) = (16, 8);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let x: Vec<f32> = (0..map.num_in() * c_in)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let w: Vec<f32> = (0..27 * c_in * c_out)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let g: Vec<f32> = (0..map.num_out() * c_out)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                (
                    conv_forward(&map, &x, c_in, &w, c_out, false),
                    conv_weight_grad(&map, &x, c_in, &g, c_out),
                )
            })
        };
        let one = run(1);
        let three = run(3);
        assert_eq!(one.0, three.0);
        assert_eq!(one.1, three.1);
    }
}
