//! The matching kernel: for every query row its nearest reference row, and optionally the
//! reverse, from one pass over the distance matrix.
//!
//! **Algorithm: blocked brute force, chosen by measurement** (docs/PERFORMANCE.md,
//! `benches/register.rs`): a k-d tree in 33 dimensions visits a large part of the tree per
//! query, while all-pairs distances are a matrix product: `‖a − b‖² = ‖a‖² + ‖b‖² − 2 a·b`,
//! computed in register-blocked tiles (8 × 32 on AVX-512, 4 × 24 on AVX2 + FMA, 4 × 16
//! otherwise, selected at run time) and reduced to row and column minima on the fly, so one
//! pass gives both directions of the mutual test. Descriptors are first centred on their
//! common mean (distances do not change, cancellation does).
//!
//! **The same answer on every CPU.** The neighbour is the argmin of one fixed `f32` formula,
//! ties to the lower index: rows centred on the mean (accumulated in `f64`), squared norms
//! summed in order, the dot product accumulated in order with one rounding per step (FMA),
//! `(‖a‖² + ‖b‖²) − 2a·b`. Every kernel evaluates exactly these operations, so the tile shape
//! and the instruction set do not change a single match (the unit tests check each kernel the
//! CPU runs against a scalar reference, on real FPFH with its many near-ties). The formula's
//! error is at most about `(2D + 4)·u·(‖a‖² + ‖b‖²)` (u = 2⁻²⁴), so the chosen row is the exact
//! nearest up to that margin; the reported distance is recomputed exactly (`f64`). An earlier
//! version re-ranked near-ties by the exact distance among the tile lanes' winners, which made
//! the answer depend on the lane width: FPFH registration on KITTI changed by a pair per bin
//! between AVX-512 and AVX2 machines.

use rayon::prelude::*;

use super::{FeatureNeighbor, FeatureView};

/// Query rows per parallel task (a multiple of every MR).
const ROWS_PER_TASK: usize = 256;

/// Centred copies and norms shared by all tasks.
struct Prepared {
    dim: usize,
    /// Query rows, centred, padded with zero rows to a multiple of `ROWS_PER_TASK`.
    a: Vec<f32>,
    /// The same rows packed for the SIMD kernels: groups of `mr` rows laid out `[d][row]`
    /// (empty for the portable kernel).
    a_packed: Vec<f32>,
    a_norm: Vec<f32>,
    num_a: usize,
    /// Reference panels: `nr` columns each, laid out `[d][lane]`; padded columns have norm ∞.
    panels: Vec<f32>,
    b_norm: Vec<f32>,
    num_b: usize,
}

fn prepare(a: FeatureView<'_>, b: FeatureView<'_>, mr: usize, nr: usize) -> Prepared {
    let dim = a.dim;
    let mut mean = vec![0f64; dim];
    for row in a.data.chunks_exact(dim).chain(b.data.chunks_exact(dim)) {
        for (m, v) in mean.iter_mut().zip(row) {
            *m += *v as f64;
        }
    }
    let total = (a.len() + b.len()) as f64;
    let mean: Vec<f32> = mean.iter().map(|m| (m / total) as f32).collect();
    let num_a = a.len();
    let padded_a = num_a.div_ceil(ROWS_PER_TASK) * ROWS_PER_TASK;
    let mut ac = vec![0f32; padded_a * dim];
    let mut a_norm = vec![f32::INFINITY; padded_a];
    for i in 0..num_a {
        let mut s = 0f32;
        for d in 0..dim {
            let v = a.data[i * dim + d] - mean[d];
            ac[i * dim + d] = v;
            s += v * v;
        }
        a_norm[i] = s;
    }
    let mut a_packed = Vec::new();
    if mr > 0 {
        debug_assert_eq!(ROWS_PER_TASK % mr, 0);
        a_packed = vec![0f32; padded_a * dim];
        for i in 0..padded_a {
            let (g, r) = (i / mr, i % mr);
            for d in 0..dim {
                a_packed[(g * dim + d) * mr + r] = ac[i * dim + d];
            }
        }
    }
    let num_b = b.len();
    let num_panels = num_b.div_ceil(nr);
    let mut panels = vec![0f32; num_panels * nr * dim];
    let mut b_norm = vec![f32::INFINITY; num_panels * nr];
    for j in 0..num_b {
        let (p, l) = (j / nr, j % nr);
        let mut s = 0f32;
        for d in 0..dim {
            let v = b.data[j * dim + d] - mean[d];
            panels[(p * dim + d) * nr + l] = v;
            s += v * v;
        }
        b_norm[j] = s;
    }
    Prepared {
        dim,
        a: ac,
        a_packed,
        a_norm,
        num_a,
        panels,
        b_norm,
        num_b,
    }
}

/// Per-task output: for each of its rows the best per lane (the first on ties), and for every
/// reference column the best row of this task (the first on ties).
struct TaskOut {
    row_best_d: Vec<f32>,
    row_best_i: Vec<u32>,
    col_best_d: Vec<f32>,
    col_best_i: Vec<u32>,
}

impl TaskOut {
    /// Nothing seen yet, for `nr` lanes and `num_panels` reference panels (the column minima
    /// only when `cols`).
    fn new(nr: usize, num_panels: usize, cols: bool) -> TaskOut {
        let num_cols = if cols { num_panels * nr } else { 0 };
        TaskOut {
            row_best_d: vec![f32::INFINITY; ROWS_PER_TASK * nr],
            row_best_i: vec![0; ROWS_PER_TASK * nr],
            col_best_d: vec![f32::INFINITY; num_cols],
            col_best_i: vec![0; num_cols],
        }
    }
}

#[inline(always)]
fn task_kernel<const MR: usize, const NR: usize, const COLS: bool>(
    p: &Prepared,
    task: usize,
) -> TaskOut {
    let dim = p.dim;
    let num_panels = p.b_norm.len() / NR;
    let row0 = task * ROWS_PER_TASK;
    let TaskOut {
        mut row_best_d,
        mut row_best_i,
        mut col_best_d,
        mut col_best_i,
    } = TaskOut::new(NR, num_panels, COLS);
    for pi in 0..num_panels {
        let panel = &p.panels[pi * dim * NR..(pi + 1) * dim * NR];
        let bn = &p.b_norm[pi * NR..(pi + 1) * NR];
        let mut cbd = [f32::INFINITY; NR];
        let mut cbi = [0u32; NR];
        for r0 in (0..ROWS_PER_TASK).step_by(MR) {
            let arows = &p.a[(row0 + r0) * dim..(row0 + r0 + MR) * dim];
            let mut acc = [[0f32; NR]; MR];
            for d in 0..dim {
                let bv: &[f32; NR] = panel[d * NR..(d + 1) * NR]
                    .try_into()
                    .expect("panel row has NR lanes");
                for r in 0..MR {
                    let av = arows[r * dim + d];
                    for l in 0..NR {
                        // One rounding per step, as the FMA kernels.
                        acc[r][l] = av.mul_add(bv[l], acc[r][l]);
                    }
                }
            }
            for r in 0..MR {
                let an = p.a_norm[row0 + r0 + r];
                let rb = (r0 + r) * NR;
                let row_idx = (row0 + r0 + r) as u32;
                for l in 0..NR {
                    let dist = an + bn[l] - 2.0 * acc[r][l];
                    let better = dist < row_best_d[rb + l];
                    row_best_d[rb + l] = if better { dist } else { row_best_d[rb + l] };
                    row_best_i[rb + l] = if better {
                        (pi * NR + l) as u32
                    } else {
                        row_best_i[rb + l]
                    };
                    if COLS {
                        let cb = dist < cbd[l];
                        cbd[l] = if cb { dist } else { cbd[l] };
                        cbi[l] = if cb { row_idx } else { cbi[l] };
                    }
                }
            }
        }
        if COLS {
            col_best_d[pi * NR..(pi + 1) * NR].copy_from_slice(&cbd);
            col_best_i[pi * NR..(pi + 1) * NR].copy_from_slice(&cbi);
        }
    }
    TaskOut {
        row_best_d,
        row_best_i,
        col_best_d,
        col_best_i,
    }
}

/// Bounds-checked 16-lane loads and stores for the AVX-512 kernel.
#[cfg(target_arch = "x86_64")]
mod lanes {
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(super) fn load_ps(s: &[f32]) -> __m512 {
        let s = &s[..16];
        // SAFETY: `s` holds 16 floats; the load is unaligned.
        unsafe { _mm512_loadu_ps(s.as_ptr()) }
    }

    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(super) fn store_ps(s: &mut [f32], v: __m512) {
        let s = &mut s[..16];
        // SAFETY: `s` holds 16 floats; the store is unaligned.
        unsafe { _mm512_storeu_ps(s.as_mut_ptr(), v) }
    }

    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(super) fn load_epi32(s: &[u32]) -> __m512i {
        let s = &s[..16];
        // SAFETY: `s` holds 16 u32; the load is unaligned.
        unsafe { _mm512_loadu_si512(s.as_ptr().cast()) }
    }

    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(super) fn store_epi32(s: &mut [u32], v: __m512i) {
        let s = &mut s[..16];
        // SAFETY: `s` holds 16 u32; the store is unaligned.
        unsafe { _mm512_storeu_si512(s.as_mut_ptr().cast(), v) }
    }
}

/// The AVX-512 task: 8 × 32 register tiles (16 `zmm` accumulators), epilogue in vector form.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn task_avx512<const COLS: bool>(p: &Prepared, task: usize) -> TaskOut {
    use lanes::*;
    use std::arch::x86_64::*;
    const MR: usize = 8;
    const NR: usize = 32;
    let dim = p.dim;
    let num_panels = p.b_norm.len() / NR;
    let row0 = task * ROWS_PER_TASK;
    let TaskOut {
        mut row_best_d,
        mut row_best_i,
        mut col_best_d,
        mut col_best_i,
    } = TaskOut::new(NR, num_panels, COLS);
    let a_packed = &p.a_packed[row0 * dim..(row0 + ROWS_PER_TASK) * dim];
    let a_norm = &p.a_norm[row0..row0 + ROWS_PER_TASK];
    let lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    let minus2 = _mm512_set1_ps(-2.0);
    for pi in 0..num_panels {
        let panel = &p.panels[pi * dim * NR..(pi + 1) * dim * NR];
        let bn0 = load_ps(&p.b_norm[pi * NR..]);
        let bn1 = load_ps(&p.b_norm[pi * NR + 16..]);
        let col_idx0 = _mm512_add_epi32(lane, _mm512_set1_epi32((pi * NR) as i32));
        let col_idx1 = _mm512_add_epi32(col_idx0, _mm512_set1_epi32(16));
        let mut cbd0 = _mm512_set1_ps(f32::INFINITY);
        let mut cbd1 = cbd0;
        let mut cbi0 = _mm512_setzero_si512();
        let mut cbi1 = cbi0;
        for r0 in (0..ROWS_PER_TASK).step_by(MR) {
            let group = &a_packed[r0 * dim..(r0 + MR) * dim];
            let mut c0 = [_mm512_setzero_ps(); MR];
            let mut c1 = [_mm512_setzero_ps(); MR];
            for (b, a) in panel.chunks_exact(NR).zip(group.chunks_exact(MR)) {
                let a: &[f32; MR] = a.try_into().expect("MR rows");
                let b0 = load_ps(b);
                let b1 = load_ps(&b[16..]);
                for r in 0..MR {
                    let av = _mm512_set1_ps(a[r]);
                    c0[r] = _mm512_fmadd_ps(av, b0, c0[r]);
                    c1[r] = _mm512_fmadd_ps(av, b1, c1[r]);
                }
            }
            for r in 0..MR {
                let an = _mm512_set1_ps(a_norm[r0 + r]);
                let d0 = _mm512_fmadd_ps(c0[r], minus2, _mm512_add_ps(an, bn0));
                let d1 = _mm512_fmadd_ps(c1[r], minus2, _mm512_add_ps(an, bn1));
                let rb = (r0 + r) * NR;
                let best0 = load_ps(&row_best_d[rb..]);
                let best1 = load_ps(&row_best_d[rb + 16..]);
                let m0 = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(d0, best0);
                let m1 = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(d1, best1);
                if m0 | m1 != 0 {
                    let i0 = load_epi32(&row_best_i[rb..]);
                    let i1 = load_epi32(&row_best_i[rb + 16..]);
                    store_ps(&mut row_best_d[rb..], _mm512_mask_blend_ps(m0, best0, d0));
                    store_ps(
                        &mut row_best_d[rb + 16..],
                        _mm512_mask_blend_ps(m1, best1, d1),
                    );
                    store_epi32(
                        &mut row_best_i[rb..],
                        _mm512_mask_blend_epi32(m0, i0, col_idx0),
                    );
                    store_epi32(
                        &mut row_best_i[rb + 16..],
                        _mm512_mask_blend_epi32(m1, i1, col_idx1),
                    );
                }
                if COLS {
                    let ri = _mm512_set1_epi32((row0 + r0 + r) as i32);
                    let k0 = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(d0, cbd0);
                    let k1 = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(d1, cbd1);
                    cbd0 = _mm512_mask_blend_ps(k0, cbd0, d0);
                    cbd1 = _mm512_mask_blend_ps(k1, cbd1, d1);
                    cbi0 = _mm512_mask_blend_epi32(k0, cbi0, ri);
                    cbi1 = _mm512_mask_blend_epi32(k1, cbi1, ri);
                }
            }
        }
        if COLS {
            store_ps(&mut col_best_d[pi * NR..], cbd0);
            store_ps(&mut col_best_d[pi * NR + 16..], cbd1);
            store_epi32(&mut col_best_i[pi * NR..], cbi0);
            store_epi32(&mut col_best_i[pi * NR + 16..], cbi1);
        }
    }
    TaskOut {
        row_best_d,
        row_best_i,
        col_best_d,
        col_best_i,
    }
}

/// Bounds-checked 8-lane loads and stores for the AVX2 kernel.
#[cfg(target_arch = "x86_64")]
mod lanes8 {
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx2")]
    #[inline]
    pub(super) fn load_ps(s: &[f32]) -> __m256 {
        let s = &s[..8];
        // SAFETY: `s` holds 8 floats; the load is unaligned.
        unsafe { _mm256_loadu_ps(s.as_ptr()) }
    }

    #[target_feature(enable = "avx2")]
    #[inline]
    pub(super) fn store_ps(s: &mut [f32], v: __m256) {
        let s = &mut s[..8];
        // SAFETY: `s` holds 8 floats; the store is unaligned.
        unsafe { _mm256_storeu_ps(s.as_mut_ptr(), v) }
    }

    #[target_feature(enable = "avx2")]
    #[inline]
    pub(super) fn load_epi32(s: &[u32]) -> __m256i {
        let s = &s[..8];
        // SAFETY: `s` holds 8 u32; the load is unaligned.
        unsafe { _mm256_loadu_si256(s.as_ptr().cast()) }
    }

    #[target_feature(enable = "avx2")]
    #[inline]
    pub(super) fn store_epi32(s: &mut [u32], v: __m256i) {
        let s = &mut s[..8];
        // SAFETY: `s` holds 8 u32; the store is unaligned.
        unsafe { _mm256_storeu_si256(s.as_mut_ptr().cast(), v) }
    }
}

/// Query rows per AVX2 register tile.
const AVX2_MR: usize = 4;
/// Reference columns per AVX2 register tile (three `ymm` vectors).
const AVX2_NR: usize = 24;

/// The AVX2 task: 4 × 24 register tiles (12 `ymm` accumulators, three column loads and one
/// broadcast per feature dimension: 16 registers), epilogue in vector form.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn task_avx2<const COLS: bool>(p: &Prepared, task: usize) -> TaskOut {
    use lanes8::*;
    use std::arch::x86_64::*;
    const MR: usize = AVX2_MR;
    const NR: usize = AVX2_NR;
    const V: usize = NR / 8;
    let dim = p.dim;
    let num_panels = p.b_norm.len() / NR;
    let row0 = task * ROWS_PER_TASK;
    let TaskOut {
        mut row_best_d,
        mut row_best_i,
        mut col_best_d,
        mut col_best_i,
    } = TaskOut::new(NR, num_panels, COLS);
    let a_packed = &p.a_packed[row0 * dim..(row0 + ROWS_PER_TASK) * dim];
    let a_norm = &p.a_norm[row0..row0 + ROWS_PER_TASK];
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let minus2 = _mm256_set1_ps(-2.0);
    for pi in 0..num_panels {
        let panel = &p.panels[pi * dim * NR..(pi + 1) * dim * NR];
        let mut bn = [_mm256_setzero_ps(); V];
        let mut col_idx = [_mm256_setzero_si256(); V];
        for v in 0..V {
            bn[v] = load_ps(&p.b_norm[pi * NR + 8 * v..]);
            col_idx[v] = _mm256_add_epi32(lane, _mm256_set1_epi32((pi * NR + 8 * v) as i32));
        }
        let mut cbd = [_mm256_set1_ps(f32::INFINITY); V];
        let mut cbi = [_mm256_setzero_si256(); V];
        for r0 in (0..ROWS_PER_TASK).step_by(MR) {
            let group = &a_packed[r0 * dim..(r0 + MR) * dim];
            let mut c = [[_mm256_setzero_ps(); V]; MR];
            for (b, a) in panel.chunks_exact(NR).zip(group.chunks_exact(MR)) {
                let a: &[f32; MR] = a.try_into().expect("MR rows");
                let b0 = load_ps(b);
                let b1 = load_ps(&b[8..]);
                let b2 = load_ps(&b[16..]);
                for r in 0..MR {
                    let av = _mm256_set1_ps(a[r]);
                    c[r][0] = _mm256_fmadd_ps(av, b0, c[r][0]);
                    c[r][1] = _mm256_fmadd_ps(av, b1, c[r][1]);
                    c[r][2] = _mm256_fmadd_ps(av, b2, c[r][2]);
                }
            }
            for r in 0..MR {
                let an = _mm256_set1_ps(a_norm[r0 + r]);
                let rb = (r0 + r) * NR;
                let ri = _mm256_set1_epi32((row0 + r0 + r) as i32);
                for v in 0..V {
                    let d = _mm256_fmadd_ps(c[r][v], minus2, _mm256_add_ps(an, bn[v]));
                    let o = rb + 8 * v;
                    let best = load_ps(&row_best_d[o..]);
                    let m = _mm256_cmp_ps::<_CMP_LT_OQ>(d, best);
                    if _mm256_movemask_ps(m) != 0 {
                        let i = load_epi32(&row_best_i[o..]);
                        store_ps(&mut row_best_d[o..], _mm256_blendv_ps(best, d, m));
                        let mi = _mm256_castps_si256(m);
                        store_epi32(&mut row_best_i[o..], _mm256_blendv_epi8(i, col_idx[v], mi));
                    }
                    if COLS {
                        let k = _mm256_cmp_ps::<_CMP_LT_OQ>(d, cbd[v]);
                        cbd[v] = _mm256_blendv_ps(cbd[v], d, k);
                        cbi[v] = _mm256_blendv_epi8(cbi[v], ri, _mm256_castps_si256(k));
                    }
                }
            }
        }
        if COLS {
            for v in 0..V {
                store_ps(&mut col_best_d[pi * NR + 8 * v..], cbd[v]);
                store_epi32(&mut col_best_i[pi * NR + 8 * v..], cbi[v]);
            }
        }
    }
    TaskOut {
        row_best_d,
        row_best_i,
        col_best_d,
        col_best_i,
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Isa {
    Avx512,
    Avx2,
    Portable,
}

fn detect_isa() -> Isa {
    if crate::cpu::avx512f() {
        return Isa::Avx512;
    }
    if crate::cpu::avx2_fma() {
        return Isa::Avx2;
    }
    Isa::Portable
}

fn run_task<const COLS: bool>(isa: Isa, p: &Prepared, task: usize) -> TaskOut {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `detect_isa` returned Avx512 only after detecting avx512f (which implies
        // avx2 and fma on every CPU that has it; checked at run time above).
        Isa::Avx512 => unsafe { task_avx512::<COLS>(p, task) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: avx2 and fma were detected at run time by `detect_isa`.
        Isa::Avx2 => unsafe { task_avx2::<COLS>(p, task) },
        _ => task_kernel::<4, 16, COLS>(p, task),
    }
}

#[inline]
fn exact_dist(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let d = *x as f64 - *y as f64;
            d * d
        })
        .sum()
}

/// The winner among one query's lanes `(approximate distance, index)`: the smallest
/// distance, ties to the lower index; its distance is then recomputed exactly (f64).
fn resolve(query: &[f32], reference: FeatureView<'_>, lanes: &[(f32, u32)]) -> FeatureNeighbor {
    let n = reference.len() as u32;
    let best = lanes
        .iter()
        .filter(|l| l.1 < n)
        .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
        .copied();
    let j = match best {
        Some((d, j)) if d.is_finite() => j,
        // Only when every approximate distance overflowed: the exact nearest over all rows.
        _ => {
            let mut out = (f64::INFINITY, 0u32);
            for j in 0..n {
                let d = exact_dist(query, reference.row(j as usize));
                if d < out.0 {
                    out = (d, j);
                }
            }
            out.1
        }
    };
    FeatureNeighbor {
        index: j,
        distance_sq: exact_dist(query, reference.row(j as usize)) as f32,
    }
}

pub(super) fn brute_force(
    a: FeatureView<'_>,
    b: FeatureView<'_>,
    cols: bool,
) -> (Vec<FeatureNeighbor>, Vec<FeatureNeighbor>) {
    brute_force_on(detect_isa(), a, b, cols)
}

/// [`brute_force`] on a given kernel; `isa` must be supported by this CPU.
fn brute_force_on(
    isa: Isa,
    a: FeatureView<'_>,
    b: FeatureView<'_>,
    cols: bool,
) -> (Vec<FeatureNeighbor>, Vec<FeatureNeighbor>) {
    let (mr, nr) = match isa {
        Isa::Avx512 => (8, 32),
        Isa::Avx2 => (AVX2_MR, AVX2_NR),
        Isa::Portable => (0, 16),
    };
    let p = prepare(a, b, mr, nr);
    let num_tasks = p.num_a.div_ceil(ROWS_PER_TASK);
    let outs: Vec<TaskOut> = (0..num_tasks)
        .into_par_iter()
        .map(|t| {
            if cols {
                run_task::<true>(isa, &p, t)
            } else {
                run_task::<false>(isa, &p, t)
            }
        })
        .collect();
    let rows: Vec<FeatureNeighbor> = (0..p.num_a)
        .into_par_iter()
        .with_min_len(256)
        .map_init(Vec::new, |lanes, i| {
            let (t, r) = (i / ROWS_PER_TASK, i % ROWS_PER_TASK);
            let o = &outs[t];
            lanes.clear();
            lanes.extend((0..nr).map(|l| (o.row_best_d[r * nr + l], o.row_best_i[r * nr + l])));
            resolve(a.row(i), b, lanes)
        })
        .collect();
    if !cols {
        return (rows, Vec::new());
    }
    let cols: Vec<FeatureNeighbor> = (0..p.num_b)
        .into_par_iter()
        .with_min_len(256)
        .map_init(Vec::new, |lanes, j| {
            lanes.clear();
            lanes.extend(outs.iter().map(|o| (o.col_best_d[j], o.col_best_i[j])));
            resolve(b.row(j), a, lanes)
        })
        .collect();
    (rows, cols)
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub(crate) fn fpfh_like(n: usize, dim: usize, seed: u64) -> Vec<f32> {
        // Non-negative histogram-like rows with a few dominant bins, as FPFH.
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut v = Vec::with_capacity(n * dim);
        for _ in 0..n {
            let peak = rng.random_range(0..dim);
            for d in 0..dim {
                let base: f32 = rng.random_range(0.0..3.0);
                v.push(if d == peak { base + 60.0 } else { base });
            }
        }
        v
    }

    pub(crate) fn brute(a: &[f32], b: &[f32], dim: usize) -> Vec<(u32, f64)> {
        a.chunks_exact(dim)
            .map(|q| {
                let mut best = (u32::MAX, f64::INFINITY);
                for (j, r) in b.chunks_exact(dim).enumerate() {
                    let d = exact_dist(q, r);
                    if d < best.1 {
                        best = (j as u32, d);
                    }
                }
                best
            })
            .collect()
    }

    /// The specification of the kernels, one pair at a time: rows centred on the common mean
    /// (f64, rounded), squared norms summed in f32, the dot product accumulated with one
    /// rounding per step (FMA), `(‖a‖² + ‖b‖²) − 2a·b`; the smallest, ties to the lower index.
    fn reference_argmin(a: &[f32], b: &[f32], dim: usize) -> (Vec<u32>, Vec<u32>) {
        let mut mean = vec![0f64; dim];
        for row in a.chunks_exact(dim).chain(b.chunks_exact(dim)) {
            for (m, v) in mean.iter_mut().zip(row) {
                *m += *v as f64;
            }
        }
        let total = (a.len() / dim + b.len() / dim) as f64;
        let mean: Vec<f32> = mean.iter().map(|m| (m / total) as f32).collect();
        let centre = |x: &[f32]| -> Vec<Vec<f32>> {
            x.chunks_exact(dim)
                .map(|r| r.iter().zip(&mean).map(|(v, m)| v - m).collect())
                .collect()
        };
        let (ca, cb) = (centre(a), centre(b));
        let norm = |r: &[f32]| {
            let mut s = 0f32;
            for v in r {
                s += v * v;
            }
            s
        };
        let (na, nb): (Vec<f32>, Vec<f32>) = (
            ca.iter().map(|r| norm(r)).collect(),
            cb.iter().map(|r| norm(r)).collect(),
        );
        let dist = |x: &[f32], nx: f32, y: &[f32], ny: f32| {
            let mut acc = 0f32;
            for (u, v) in x.iter().zip(y) {
                acc = u.mul_add(*v, acc);
            }
            (nx + ny) - 2.0 * acc
        };
        let argmin = |q: &[f32], nq: f32, refs: &[Vec<f32>], nr: &[f32]| {
            let mut best = (f32::INFINITY, 0u32);
            for (j, r) in refs.iter().enumerate() {
                let d = dist(q, nq, r, nr[j]);
                if d < best.0 {
                    best = (d, j as u32);
                }
            }
            best.1
        };
        (
            ca.iter()
                .zip(&na)
                .map(|(q, &n)| argmin(q, n, &cb, &nb))
                .collect(),
            cb.iter()
                .zip(&nb)
                .map(|(q, &n)| argmin(q, n, &ca, &na))
                .collect(),
        )
    }

    fn isas() -> Vec<Isa> {
        let mut isas = vec![Isa::Portable];
        if crate::cpu::avx2_fma() {
            isas.push(Isa::Avx2);
        }
        if crate::cpu::avx512f() {
            isas.push(Isa::Avx512);
        }
        isas
    }

    /// Every kernel this CPU runs gives the reference's neighbours, index for index, in both
    /// directions; the reported distances are exact; the chosen neighbours are the exact (f64)
    /// nearest up to the f32 error bound of the formula.
    fn check_kernels(a: &[f32], b: &[f32], dim: usize) {
        let va = FeatureView::new(a, dim).unwrap();
        let vb = FeatureView::new(b, dim).unwrap();
        let (want_fwd, want_back) = reference_argmin(a, b, dim);
        let exact_fwd = brute(a, b, dim);
        let row = |x: &'_ [f32], i: u32| x[i as usize * dim..][..dim].to_vec();
        for isa in isas() {
            let (fwd, back) = brute_force_on(isa, va, vb, true);
            let fi: Vec<u32> = fwd.iter().map(|n| n.index).collect();
            let bi: Vec<u32> = back.iter().map(|n| n.index).collect();
            assert_eq!(fi, want_fwd, "{isa:?} dim {dim} forward");
            assert_eq!(bi, want_back, "{isa:?} dim {dim} backward");
            let (only_fwd, _) = brute_force_on(isa, va, vb, false);
            assert_eq!(only_fwd, fwd, "{isa:?} dim {dim}: one direction");
            for (i, g) in fwd.iter().enumerate() {
                let q = row(a, i as u32);
                let r = row(b, g.index);
                let chosen = exact_dist(&q, &r);
                assert!((g.distance_sq as f64 - chosen).abs() <= 1e-6 * chosen.max(1.0));
                let scale: f64 = q.iter().chain(&r).map(|v| (*v as f64).powi(2)).sum();
                let bound = 4.0 * (2.0 * dim as f64 + 4.0) * f32::EPSILON as f64 * scale;
                assert!(
                    chosen - exact_fwd[i].1 <= bound,
                    "{isa:?} row {i}: {chosen} against {}",
                    exact_fwd[i].1
                );
            }
        }
    }

    #[test]
    fn every_kernel_computes_the_reference_argmin() {
        // Sizes that leave partial tiles and panels for every kernel.
        for (dim, na, nb) in [
            (33, 700, 650),
            (16, 300, 1000),
            (128, 257, 99),
            (32, 517, 389),
            (7, 5, 3),
            (5, 1, 1),
        ] {
            let a = fpfh_like(na, dim, dim as u64);
            let b = fpfh_like(nb, dim, 100 + dim as u64);
            check_kernels(&a, &b, dim);
        }
        // Near-ties far below the f32 error of the formula (large norms, rows that differ by
        // 1e-3 in one bin) and exact ties: the kernels must still agree with the reference.
        let dim = 33;
        let base = fpfh_like(60, dim, 5);
        let mut b = Vec::new();
        for (k, row) in base.chunks_exact(dim).enumerate() {
            for copy in 0..5 {
                let mut r: Vec<f32> = row.iter().map(|v| v * 40.0).collect();
                r[(k + copy) % dim] += 1e-3 * (copy % 3) as f32;
                b.extend(r);
            }
        }
        let a = b[..40 * dim].to_vec();
        check_kernels(&a, &b, dim);
    }

    /// Real FPFH descriptors have exact ties and many near-ties (flat ground gives nearly
    /// equal histograms): every kernel must still give the reference's neighbours, so that a
    /// pipeline's result does not depend on the CPU it runs on.
    #[test]
    fn every_kernel_computes_the_reference_argmin_on_real_fpfh_of_kitti() {
        let load = |frame: usize| {
            let p = format!(
                "{}/../../../shared/data/kitti-00/sequences/00/velodyne/{frame:06}.bin",
                env!("CARGO_MANIFEST_DIR")
            );
            let path = std::path::Path::new(&p);
            if !path.is_file() {
                return None;
            }
            let raw = apr_cloud::io::read_kitti_bin(path).unwrap();
            Some(apr_cloud::voxel::voxel_downsample(&raw, 0.3).unwrap())
        };
        let (Some(src), Some(tgt)) = (load(10), load(0)) else {
            println!("SKIPPED: ../shared/data/kitti-00 not found");
            return;
        };
        let (ncfg, fcfg) = (crate::NormalConfig::default(), crate::FpfhConfig::default());
        let (_, fs) = crate::compute_normals_and_fpfh(src.positions(), &ncfg, &fcfg).unwrap();
        let (_, ft) = crate::compute_normals_and_fpfh(tgt.positions(), &ncfg, &fcfg).unwrap();
        // A subsample keeps the scalar reference fast in debug builds.
        let sub: Vec<usize> = (0..fs.len().min(ft.len())).step_by(9).collect();
        let (fs, ft) = (fs.select(&sub), ft.select(&sub));
        check_kernels(fs.as_slice(), ft.as_slice(), fs.dim());
    }
}
