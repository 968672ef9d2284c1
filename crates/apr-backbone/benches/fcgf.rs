//! Criterion benches of the FCGF encoder on a real KITTI frame at 0.3 m (FCGF's KITTI voxel):
//! ResUNetBN2C 32-d forward (evaluation mode, kernel maps built from scratch each time, as for
//! every new scan) and forward + backward (training mode, loss `Σ F ⊙ G`).
//!
//! `cargo bench -p apr-backbone --bench fcgf`. Without `../shared/data` it says so and benches
//! nothing.

use std::path::PathBuf;
use std::time::Duration;

use apr_backbone::{Fcgf, FcgfConfig, Preset};
use apr_sparse::{SparseTensor, seeded_var_builder};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use criterion::{Criterion, criterion_group, criterion_main};

fn benches(c: &mut Criterion) {
    apr_sparse::runtime::tune();
    let path = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data"))
        .join("kitti-00/sequences/00/velodyne/000000.bin");
    let Ok(cloud) = apr_cloud::io::read_kitti_bin(&path) else {
        println!("SKIP: {} is absent; nothing to bench", path.display());
        return;
    };
    let q = apr_cloud::voxel::quantize(cloud.positions(), 0.3).unwrap();
    let vm = VarMap::new();
    let config = FcgfConfig::preset(Preset::ResUNetBN2C, 32);
    let net = Fcgf::new(
        &config,
        seeded_var_builder(&vm, 1, DType::F32, &Device::Cpu),
    )
    .unwrap();
    println!(
        "{} points -> {} voxels at 0.3 m; threads {}; loadavg {}",
        cloud.len(),
        q.len(),
        rayon::current_num_threads(),
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    let g = Tensor::ones((q.len(), 32), DType::F32, &Device::Cpu).unwrap();
    let mut group = c.benchmark_group("fcgf_bn2c_kitti_0.3m");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(8));
    group.bench_function("forward", |b| {
        b.iter(|| {
            let x = SparseTensor::ones(&q.coords, &Device::Cpu).unwrap();
            net.forward(&x, false).unwrap()
        })
    });
    group.bench_function("forward_backward", |b| {
        b.iter(|| {
            let x = SparseTensor::ones(&q.coords, &Device::Cpu).unwrap();
            let y = net.forward(&x, true).unwrap();
            (y.features() * &g)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap()
        })
    });
    group.finish();
}

criterion_group!(fcgf, benches);
criterion_main!(fcgf);
