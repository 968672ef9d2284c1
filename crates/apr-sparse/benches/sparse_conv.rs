//! Criterion benches of the sparse convolution: a submanifold 3³ convolution 64→64 on the
//! 20 000 voxels nearest the sensor of a real KITTI frame at 0.25 m (the voxel set of the
//! MinkowskiEngine / spconv peer, docs/REFERENCES.md 'Peer benchmarks'), fused and
//! composed, forward and backward, at the default thread count and at one thread; the kernel
//! map build; and dense GEMMs of the same size for the machine's GEMM throughput.
//!
//! `cargo bench -p apr-sparse --bench sparse_conv`. Without `../shared/data` it says so and
//! benches nothing.

mod common;

use std::time::Duration;

use apr_sparse::{
    CoordinateManager, CoordinateSet, KernelMap, kernels, sparse_conv, sparse_conv_composed,
};
use candle_core::{Device, Tensor, Var};
use criterion::{Criterion, criterion_group, criterion_main};

const N_VOX: usize = 20_000;
const C: usize = 64;
const VOXEL: f32 = 0.25;

fn gemm_routine(m: usize, n: usize, k: usize) -> impl FnMut() {
    let a = common::normal(5, m * k, 1.0);
    let b = common::normal(6, k * n, 1.0);
    let mut c = vec![0f32; m * n];
    move || unsafe {
        // SAFETY: a is m×k, b k×n, c m×n, all row-major and fully allocated.
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            n as isize,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::Rayon(0),
        )
    }
}

fn benches(c: &mut Criterion) {
    apr_sparse::runtime::tune();
    let Some(coords) = common::nearest_voxels(N_VOX, VOXEL) else {
        println!("SKIP: ../shared/data/kitti-00 is absent; nothing to bench");
        return;
    };
    let set = CoordinateSet::new(1, coords).unwrap();
    let map = std::sync::Arc::new(KernelMap::submanifold(&set, 3).unwrap());
    let pairs = map.num_pairs();
    let flops = 2.0 * pairs as f64 * (C * C) as f64;
    println!(
        "voxels {}, pairs {pairs} ({:.2} per voxel), {:.3} GFLOP per product; threads {}; loadavg {}",
        set.len(),
        pairs as f64 / set.len() as f64,
        flops / 1e9,
        rayon::current_num_threads(),
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    let dev = Device::Cpu;
    let x = Var::from_tensor(
        &Tensor::from_vec(common::normal(1, set.len() * C, 1.0), (set.len(), C), &dev).unwrap(),
    )
    .unwrap();
    let w = Var::from_tensor(
        &Tensor::from_vec(
            common::normal(2, 27 * C * C, 1.0 / ((27 * C) as f32).sqrt()),
            (27, C, C),
            &dev,
        )
        .unwrap(),
    )
    .unwrap();
    let g = Tensor::from_vec(common::normal(3, set.len() * C, 1.0), (set.len(), C), &dev).unwrap();

    let mut group = c.benchmark_group("sparse_conv_3x3x3_64to64_20k");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(4));
    let coords = set.coords().to_vec();
    group.bench_function("kernel_map", |b| {
        b.iter(|| {
            let (m, s) = CoordinateManager::new(CoordinateSet::new(1, coords.clone()).unwrap());
            m.submanifold_map(&s, 3).unwrap()
        })
    });
    group.bench_function("forward_fused", |b| {
        b.iter(|| sparse_conv(x.as_tensor(), w.as_tensor(), &map).unwrap())
    });
    let y = sparse_conv(x.as_tensor(), w.as_tensor(), &map).unwrap();
    let loss = (&y * &g).unwrap().sum_all().unwrap();
    group.bench_function("backward_fused", |b| b.iter(|| loss.backward().unwrap()));
    let xs = x
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let ws = w
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let gs = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let mt = map.transposed();
    group.bench_function("kernel_forward", |b| {
        b.iter(|| kernels::conv_forward(&map, &xs, C, &ws, C, false))
    });
    group.bench_function("kernel_grad_input", |b| {
        b.iter(|| kernels::conv_forward(&mt, &gs, C, &ws, C, true))
    });
    group.bench_function("kernel_grad_weight", |b| {
        b.iter(|| kernels::conv_weight_grad(&map, &xs, C, &gs, C))
    });
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    group.bench_function("forward_fused_1thread", |b| {
        b.iter(|| one.install(|| sparse_conv(x.as_tensor(), w.as_tensor(), &map).unwrap()))
    });
    group.bench_function("backward_fused_1thread", |b| {
        b.iter(|| one.install(|| loss.backward().unwrap()))
    });
    group.bench_function("gemm_20000x64x64", |b| {
        b.iter(gemm_routine(set.len(), C, C))
    });
    group.bench_function("gemm_pairsx64x64", |b| b.iter(gemm_routine(pairs, C, C)));
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(6));
    group.bench_function("forward_composed", |b| {
        b.iter(|| sparse_conv_composed(x.as_tensor(), w.as_tensor(), &map).unwrap())
    });
    let yc = sparse_conv_composed(x.as_tensor(), w.as_tensor(), &map).unwrap();
    let loss_c = (&yc * &g).unwrap().sum_all().unwrap();
    group.bench_function("backward_composed", |b| {
        b.iter(|| loss_c.backward().unwrap())
    });
    group.finish();
}

criterion_group!(sparse, benches);
criterion_main!(sparse);
