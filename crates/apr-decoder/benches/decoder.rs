//! Criterion benches of APR's reconstruction path:
//! * Chamfer distance forward + backward at 20k × 20k points: 20 000 points sampled from each
//!   of two real KITTI scans (frames 0 and 10 of sequence 00, in their own frames, so they only
//!   partly overlap — the shape of the micro-benchmark peer's input (docs/REFERENCES.md, 'Peer
//!   benchmarks'), whose scipy cKDTree Chamfer took 63 ms for the forward alone in an earlier
//!   run on this machine class; `peer_chamfer.py`
//!   beside this file times the same peer on these two scans for a same-session ratio);
//!   synthetic points when the data is absent;
//! * the default asymmetric decoder (2⁹, 2⁸), φ = 4, forward + fusion + Chamfer + offset L2
//!   and backward on 20 000 voxels × 32-d features (training mode), and the forward's three
//!   dense products alone as the floor it is measured against.
//!
//! `cargo bench -p apr-decoder --bench decoder`.

use std::path::PathBuf;
use std::time::Duration;

use apr_cloud::{Sampling, random_indices};
use apr_decoder::{
    ChamferTarget, Decoder, DecoderConfig, chamfer_distance, chamfer_distance_to,
    reconstruction_loss,
};
use apr_sparse::{SparseTensor, seeded_var_builder};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use criterion::{Criterion, criterion_group, criterion_main};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

const N: usize = 20_000;

fn scan(frame: u32) -> Option<Vec<[f32; 3]>> {
    let path = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data"))
        .join(format!("kitti-00/sequences/00/velodyne/{frame:06}.bin"));
    apr_cloud::io::read_kitti_bin(&path)
        .ok()
        .map(|c| c.into_positions())
}

fn sample(points: &[[f32; 3]], seed: u64) -> Vec<[f32; 3]> {
    random_indices(points.len(), N, Sampling::WithoutReplacement, seed)
        .unwrap()
        .into_iter()
        .map(|i| points[i])
        .collect()
}

fn synthetic(rng: &mut ChaCha8Rng) -> Vec<[f32; 3]> {
    (0..N)
        .map(|_| {
            [
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(-2.0..3.0),
            ]
        })
        .collect()
}

fn tensor(points: &[[f32; 3]]) -> Tensor {
    Tensor::from_vec(
        points.iter().flatten().copied().collect::<Vec<f32>>(),
        (points.len(), 3),
        &Device::Cpu,
    )
    .unwrap()
}

fn benches(c: &mut Criterion) {
    apr_sparse::runtime::tune();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (a, b, source) = match (scan(0), scan(10)) {
        (Some(s0), Some(s10)) => (sample(&s0, 1), sample(&s10, 2), "KITTI 00 frames 0 and 10"),
        _ => {
            println!("../shared/data absent: synthetic points instead of KITTI scans");
            (synthetic(&mut rng), synthetic(&mut rng), "synthetic")
        }
    };
    println!(
        "{source}; cores {}; loadavg {}",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    let (ta, tb) = (tensor(&a), tensor(&b));
    println!(
        "Chamfer of the two 20k samples: {:.4} m²",
        chamfer_distance(&ta, &tb)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    );

    let mut group = c.benchmark_group("apr_decoder");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(8));
    let va = Var::from_tensor(&ta).unwrap();
    group.bench_function("chamfer_20k_x_20k_forward", |bch| {
        bch.iter(|| chamfer_distance(va.as_tensor(), &tb).unwrap())
    });
    group.bench_function("chamfer_20k_x_20k_forward_backward", |bch| {
        bch.iter(|| {
            chamfer_distance(va.as_tensor(), &tb)
                .unwrap()
                .backward()
                .unwrap()
        })
    });
    let target = ChamferTarget::new(&b, DType::F32, &Device::Cpu).unwrap();
    group.bench_function("chamfer_to_prebuilt_target_forward_backward", |bch| {
        bch.iter(|| {
            chamfer_distance_to(va.as_tensor(), &target)
                .unwrap()
                .backward()
                .unwrap()
        })
    });

    // The decoder on 20k voxels of the first scan (0.3 m) with random 32-d features.
    let q = apr_cloud::voxel::quantize(&a, 0.3).unwrap();
    let mut coords = q.coords.clone();
    while coords.len() < N {
        // Fill up with distinct far-away voxels if the sample had fewer occupied voxels.
        let k = coords.len() as i32;
        coords.push([10_000 + k % 100, 10_000 + k / 100 % 100, k / 10_000]);
    }
    coords.truncate(N);
    let feats: Vec<f32> = (0..N * 32).map(|_| rng.random_range(-1.0..1.0)).collect();
    let feats = Var::from_tensor(&Tensor::from_vec(feats, (N, 32), &Device::Cpu).unwrap()).unwrap();
    let vm = VarMap::new();
    let decoder = Decoder::new(
        &DecoderConfig::default(),
        32,
        seeded_var_builder(&vm, 1, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let apc = ChamferTarget::new(&b, DType::F32, &Device::Cpu).unwrap();
    group.bench_function(
        "asymmetric_decoder_20k_voxels_32d_forward_backward",
        |bch| {
            bch.iter(|| {
                let x = SparseTensor::from_voxels(&coords, feats.as_tensor().clone()).unwrap();
                let rec = decoder.reconstruct(&x, 0.3, true).unwrap();
                let l = reconstruction_loss(&rec[0].points, &rec[0].offsets, &apc).unwrap();
                (l.chamfer + l.offset_l2).unwrap().backward().unwrap()
            })
        },
    );
    group.bench_function("asymmetric_decoder_20k_voxels_32d_forward", |bch| {
        bch.iter(|| {
            let x = SparseTensor::from_voxels(&coords, feats.as_tensor().clone()).unwrap();
            decoder.forward(&x, true).unwrap()
        })
    });
    // The floor: the three dense products of the forward pass alone, same shapes.
    let w: Vec<Tensor> = [(32, 512), (512, 256), (256, 12)]
        .iter()
        .map(|&(i, o)| {
            let v: Vec<f32> = (0..i * o).map(|_| rng.random_range(-0.1..0.1)).collect();
            Tensor::from_vec(v, (o, i), &Device::Cpu).unwrap()
        })
        .collect();
    group.bench_function("gemm_floor_20k_voxels_32d_forward", |bch| {
        bch.iter(|| {
            let mut h = feats.as_tensor().clone();
            for wi in &w {
                h = h.matmul(&wi.t().unwrap()).unwrap();
            }
            h
        })
    });
    group.finish();
}

criterion_group!(decoder, benches);
criterion_main!(decoder);
