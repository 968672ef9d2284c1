//! Interleaved timings of the sparse convolution against the machine's dense GEMM, measured in
//! the same rounds so that load on a shared machine affects both alike.
//!
//! Each round times, once each: a dense `[20000 × 64] · [64 × 64]` GEMM (the `gemm` crate on
//! rayon, as candle's matmul runs), the fused forward, the fused input- and weight-gradient
//! kernels, the full candle backward of `Σ y ⊙ G`, and the same at one thread. Medians over
//! the rounds, GFLOP/s and the ratio to the GEMM's GFLOP/s are printed as a Markdown table.
//! The voxels are those of `sparse_conv.rs` (20k nearest the sensor of a KITTI frame at
//! 0.25 m).
//!
//! `cargo bench -p apr-sparse --bench conv_ratios [-- ROUNDS]`.

mod common;

use std::sync::Arc;
use std::time::Instant;

use apr_sparse::{CoordinateSet, KernelMap, kernels, sparse_conv};
use candle_core::{Device, Tensor, Var};

const N_VOX: usize = 20_000;
const C: usize = 64;
const VOXEL: f32 = 0.25;

fn main() {
    apr_sparse::runtime::tune();
    let rounds: usize = std::env::args()
        .filter_map(|a| a.parse().ok())
        .next()
        .unwrap_or(15);
    let Some(coords) = common::nearest_voxels(N_VOX, VOXEL) else {
        println!("SKIP: ../shared/data/kitti-00 is absent");
        return;
    };
    let set = CoordinateSet::new(1, coords).unwrap();
    let map = Arc::new(KernelMap::submanifold(&set, 3).unwrap());
    let mt = map.transposed();
    let n = set.len();
    let pairs = map.num_pairs();
    let conv_flop = 2.0 * pairs as f64 * (C * C) as f64;
    let gemm_flop = 2.0 * (n * C * C) as f64;
    let dev = Device::Cpu;
    let xs = common::normal(1, n * C, 1.0);
    let ws = common::normal(2, 27 * C * C, 1.0 / ((27 * C) as f32).sqrt());
    let gs = common::normal(3, n * C, 1.0);
    let x = Var::from_tensor(&Tensor::from_vec(xs.clone(), (n, C), &dev).unwrap()).unwrap();
    let w = Var::from_tensor(&Tensor::from_vec(ws.clone(), (27, C, C), &dev).unwrap()).unwrap();
    let g = Tensor::from_vec(gs.clone(), (n, C), &dev).unwrap();
    let y = sparse_conv(x.as_tensor(), w.as_tensor(), &map).unwrap();
    let loss = (&y * &g).unwrap().sum_all().unwrap();
    let mut gemm_out = vec![0f32; n * C];
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();

    let mut gemm_run = || unsafe {
        // SAFETY: xs is n×C, ws holds ≥ C×C, gemm_out n×C, all row-major.
        gemm::gemm(
            n,
            C,
            C,
            gemm_out.as_mut_ptr(),
            1,
            C as isize,
            false,
            xs.as_ptr(),
            1,
            C as isize,
            ws.as_ptr(),
            1,
            C as isize,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::Rayon(0),
        )
    };
    let names = [
        "dense GEMM 20000×64·64×64",
        "fused forward (candle op)",
        "kernel: forward",
        "kernel: grad features",
        "kernel: grad weights",
        "kernel: grad weights chunk 1024",
        "kernel: grad weights chunk 16384",
        "fused backward (candle autograd of Σ y⊙G)",
        "fused forward, 1 thread",
        "fused backward, 1 thread",
    ];
    let flop = [
        gemm_flop,
        conv_flop,
        conv_flop,
        conv_flop,
        conv_flop,
        conv_flop,
        conv_flop,
        2.0 * conv_flop,
        conv_flop,
        2.0 * conv_flop,
    ];
    let mut t: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    let time = |f: &mut dyn FnMut()| {
        let s = Instant::now();
        f();
        s.elapsed().as_secs_f64()
    };
    for round in 0..=rounds {
        let r = [
            time(&mut || gemm_run()),
            time(&mut || drop(sparse_conv(x.as_tensor(), w.as_tensor(), &map).unwrap())),
            time(&mut || drop(kernels::conv_forward(&map, &xs, C, &ws, C, false))),
            time(&mut || drop(kernels::conv_forward(&mt, &gs, C, &ws, C, true))),
            time(&mut || drop(kernels::conv_weight_grad(&map, &xs, C, &gs, C))),
            time(&mut || {
                drop(kernels::conv_weight_grad_chunked(
                    &map, &xs, C, &gs, C, 1024,
                ))
            }),
            time(&mut || {
                drop(kernels::conv_weight_grad_chunked(
                    &map, &xs, C, &gs, C, 16384,
                ))
            }),
            time(&mut || drop(loss.backward().unwrap())),
            time(&mut || {
                one.install(|| drop(sparse_conv(x.as_tensor(), w.as_tensor(), &map).unwrap()))
            }),
            time(&mut || one.install(|| drop(loss.backward().unwrap()))),
        ];
        if round > 0 {
            for (a, b) in t.iter_mut().zip(r) {
                a.push(b);
            }
        }
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let meds: Vec<f64> = t.iter_mut().map(med).collect();
    let gemm_rate = gemm_flop / meds[0];
    println!(
        "{n} voxels, {pairs} pairs ({:.2}/voxel), {:.3} GFLOP per product, {rounds} rounds, {} threads, loadavg {}",
        pairs as f64 / n as f64,
        conv_flop / 1e9,
        rayon::current_num_threads(),
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    println!("| measurement | median ms | GFLOP/s | vs dense GEMM |");
    println!("|---|---:|---:|---:|");
    for i in 0..names.len() {
        let rate = flop[i] / meds[i];
        println!(
            "| {} | {:.1} | {:.1} | {:.0} % |",
            names[i],
            meds[i] * 1e3,
            rate / 1e9,
            100.0 * rate / gemm_rate
        );
    }
}
