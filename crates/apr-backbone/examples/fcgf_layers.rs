//! Prints, for a scan, the voxel count of every tensor stride FCGF visits and the kernel-map
//! pairs and multiply-add FLOPs of every convolution of ResUNetBN2C, with the per-layer time
//! of one evaluation-mode forward pass. `cargo run --release -p apr-backbone --example
//! fcgf_layers -- SCAN [VOXEL]`.

use std::time::Instant;

use apr_sparse::{
    ConvSpec, CoordinateManager, CoordinateSet, SparseConv3d, SparseTensor, seeded_var_builder,
};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args
        .get(1)
        .ok_or_else(|| anyhow::anyhow!("usage: fcgf_layers SCAN [VOXEL]"))?;
    let voxel: f32 = args.get(2).map(|v| v.parse()).transpose()?.unwrap_or(0.3);
    let cloud = apr_cloud::io::read(std::path::Path::new(path))?;
    let q = apr_cloud::voxel::quantize(cloud.positions(), voxel)?;
    let coords: Vec<[i32; 4]> = q.coords.iter().map(|c| [0, c[0], c[1], c[2]]).collect();
    let t = Instant::now();
    let (m, s1) = CoordinateManager::new(CoordinateSet::new(1, coords)?);
    let k5 = m.submanifold_map(&s1, 5)?;
    let k3 = m.submanifold_map(&s1, 3)?;
    let (s2, d12) = m.strided_map(&s1, 2, 3)?;
    let k3_2 = m.submanifold_map(&s2, 3)?;
    let (s4, d24) = m.strided_map(&s2, 2, 3)?;
    let k3_4 = m.submanifold_map(&s4, 3)?;
    let (s8, d48) = m.strided_map(&s4, 2, 3)?;
    let k3_8 = m.submanifold_map(&s8, 3)?;
    println!(
        "kernel maps built in {:.1} ms",
        t.elapsed().as_secs_f64() * 1e3
    );
    println!(
        "voxels per stride: 1: {}, 2: {}, 4: {}, 8: {}",
        s1.len(),
        s2.len(),
        s4.len(),
        s8.len()
    );
    // (name, pairs, c_in, c_out, count)
    let layers = [
        ("conv1 k5 1→32", k5.num_pairs(), 1, 32, 1),
        ("block1 2× k3 32→32", k3.num_pairs(), 32, 32, 2),
        ("conv2 s2 32→64", d12.num_pairs(), 32, 64, 1),
        ("block2 2× 64→64", k3_2.num_pairs(), 64, 64, 2),
        ("conv3 s2 64→128", d24.num_pairs(), 64, 128, 1),
        ("block3 2× 128→128", k3_4.num_pairs(), 128, 128, 2),
        ("conv4 s2 128→256", d48.num_pairs(), 128, 256, 1),
        ("block4 2× 256→256", k3_8.num_pairs(), 256, 256, 2),
        ("conv4_tr 256→128", d48.num_pairs(), 256, 128, 1),
        ("block4_tr 2× 128→128", k3_4.num_pairs(), 128, 128, 2),
        ("conv3_tr 256→64", d24.num_pairs(), 256, 64, 1),
        ("block3_tr 2× 64→64", k3_2.num_pairs(), 64, 64, 2),
        ("conv2_tr 128→64", d12.num_pairs(), 128, 64, 1),
        ("block2_tr 2× 64→64", k3.num_pairs(), 64, 64, 2),
        ("conv1_tr 96→64 (matmul)", s1.len(), 96, 64, 1),
        ("final 64→32 (matmul)", s1.len(), 64, 32, 1),
    ];
    let mut total = 0.0;
    for (name, pairs, ci, co, n) in layers {
        let f = 2.0 * (pairs * ci * co * n) as f64;
        total += f;
        println!("{name:28} pairs {pairs:8} GFLOP {:7.3}", f / 1e9);
    }
    println!("total forward GFLOP {:.2}", total / 1e9);
    // Time each distinct conv shape once on the real maps.
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 0, DType::F32, &dev);
    let x1 = SparseTensor::from_voxels(&q.coords, Tensor::ones((q.len(), 1), DType::F32, &dev)?)?;
    for (name, spec, c) in [
        ("conv1 k5 1→32", ConvSpec::submanifold(1, 32, 5), 1),
        ("k3 32→32", ConvSpec::submanifold(32, 32, 3), 32),
        ("s2 32→64", ConvSpec::strided(32, 64, 3, 2), 32),
    ] {
        let conv = SparseConv3d::new(spec, vb.pp(name))?;
        let x = x1.with_features(Tensor::ones((q.len(), c), DType::F32, &dev)?)?;
        conv.forward(&x)?;
        let t = Instant::now();
        for _ in 0..5 {
            conv.forward(&x)?;
        }
        println!(
            "{name:28} {:.1} ms per forward",
            t.elapsed().as_secs_f64() * 1e3 / 5.0
        );
    }
    // Whole network: wall time and process CPU time (user + system) per forward.
    let net = apr_backbone::Fcgf::new(
        &apr_backbone::FcgfConfig::preset(apr_backbone::Preset::ResUNetBN2C, 32),
        vb.pp("net"),
    )?;
    let g = Tensor::ones((q.len(), 32), DType::F32, &dev)?;
    for (name, train) in [
        ("forward (eval)", false),
        ("forward+backward (train)", true),
    ] {
        let mut walls = Vec::new();
        let mut cpus = Vec::new();
        for _ in 0..6 {
            let (c0, t0) = (cpu_seconds(), Instant::now());
            let x = SparseTensor::ones(&q.coords, &dev)?;
            let y = net.forward(&x, train)?;
            if train {
                (y.features() * &g)?.sum_all()?.backward()?;
            }
            walls.push(t0.elapsed().as_secs_f64());
            cpus.push(cpu_seconds() - c0);
        }
        walls.remove(0);
        cpus.remove(0);
        walls.sort_by(f64::total_cmp);
        cpus.sort_by(f64::total_cmp);
        println!(
            "{name:28} wall median {:.0} ms, CPU median {:.0} ms ({} threads)",
            walls[2] * 1e3,
            cpus[2] * 1e3,
            rayon::current_num_threads()
        );
    }
    Ok(())
}

/// User + system CPU time of this process \[s\], from `/proc/self/stat` (clock ticks of 10 ms).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = f.get(11).and_then(|v| v.parse().ok()).unwrap_or(0.0)
        + f.get(12).and_then(|v| v.parse().ok()).unwrap_or(0.0);
    ticks / 100.0
}
