//! Criterion benches of KPConv on the first layer of Predator's KITTI network: a real KITTI
//! frame voxelized at 0.3 m (voxel centroids, as Open3D's `voxel_down_sample`), radius
//! neighbours at r = 1.275 m cut to the 80th-percentile count (the reference's neighbour-limit
//! calibration, here on this frame), 15 kernel points of extent 0.6 m, 64 → 64 channels (the
//! KPConv inside layer 0's bottleneck block). Benched: the geometry (influences), the fused
//! forward, the fused forward + backward, and the composed candle oracle's forward.
//!
//! It also writes the inputs to `target/kpconv-bench/` so that the PyTorch peer
//! (`benches/peers/kpconv_torch.py`, the reference's gather + matmul code) times the same
//! points, neighbours and kernel points.
//!
//! `cargo bench -p apr-sparse --bench kpconv`. Without `../shared/data` it says so and benches
//! nothing.

mod common;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use apr_sparse::kpconv::{
    KpGeometry, NeighborCalibration, PyramidConfig, build_pyramid, kernel_points, kpconv,
    kpconv_composed,
};
use candle_core::{Device, Tensor, Var};
use criterion::{Criterion, criterion_group, criterion_main};

const C: usize = 64;
const GRID: f32 = 0.3;
const RADIUS: f32 = 1.275;
const EXTENT: f32 = 0.6;

fn write(dir: &std::path::Path, name: &str, bytes: &[u8]) {
    std::fs::write(dir.join(name), bytes).expect("writing the peer's inputs");
}

fn bench(c: &mut Criterion) {
    let Some(path) = common::kitti_frame() else {
        eprintln!("kpconv bench: ../shared/data/kitti-00 is absent; nothing to bench");
        return;
    };
    let cloud = apr_cloud::io::read_kitti_bin(&path).expect("KITTI frame");
    let points = apr_cloud::voxel::voxel_downsample(&cloud, GRID)
        .expect("voxelizing")
        .positions()
        .to_vec();
    let n = points.len();
    // The neighbour limit: the reference's calibration (80 % of points keep all neighbours)
    // on this frame, from a one-layer pyramid cut at the histogram size as the reference does.
    let one_layer = PyramidConfig {
        first_subsampling: GRID,
        conv_radius: RADIUS / GRID,
        num_layers: 1,
    };
    let size = NeighborCalibration::histogram_size(5.0);
    let mut cal = NeighborCalibration::new(1, size);
    cal.add(&build_pyramid(&[&points], &one_layer, Some(&[size])).unwrap())
        .unwrap();
    let limit = cal.limits(0.8)[0];
    let neighbors = build_pyramid(&[&points], &one_layer, Some(&[limit]))
        .unwrap()
        .layers
        .remove(0)
        .neighbors;
    let kp = kernel_points(RADIUS, 0).unwrap();
    eprintln!(
        "kpconv bench: {n} points at {GRID} m, {} neighbour columns (80th percentile), {C} -> {C}",
        neighbors.width()
    );

    let dir = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../target/kpconv-bench"
    ));
    std::fs::create_dir_all(&dir).expect("creating target/kpconv-bench");
    let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    write(
        &dir,
        "points.f32",
        &f32s(&points.iter().flatten().copied().collect::<Vec<f32>>()),
    );
    write(
        &dir,
        "kernel_points.f32",
        &f32s(&kp.iter().flatten().copied().collect::<Vec<f32>>()),
    );
    write(
        &dir,
        "neighbors.u32",
        &neighbors
            .indices()
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect::<Vec<u8>>(),
    );
    write(
        &dir,
        "meta.json",
        format!(
            "{{\"points\": {n}, \"width\": {}, \"channels\": {C}, \"extent\": {EXTENT}, \"radius\": {RADIUS}}}",
            neighbors.width()
        )
        .as_bytes(),
    );

    let dev = Device::Cpu;
    let x =
        Var::from_tensor(&Tensor::from_vec(common::normal(1, n * C, 1.0), (n, C), &dev).unwrap())
            .unwrap();
    let w = Var::from_tensor(
        &Tensor::from_vec(common::normal(2, 15 * C * C, 0.05), (15, C, C), &dev).unwrap(),
    )
    .unwrap();
    let mut g = c.benchmark_group("kpconv_layer0");
    g.sample_size(10).measurement_time(Duration::from_secs(20));
    g.bench_function("geometry", |b| {
        b.iter(|| KpGeometry::new(&points, &points, &neighbors, &kp, EXTENT).unwrap())
    });
    let geometry = Arc::new(KpGeometry::new(&points, &points, &neighbors, &kp, EXTENT).unwrap());
    g.bench_function("fused_forward", |b| {
        b.iter(|| kpconv(x.as_tensor(), w.as_tensor(), &geometry).unwrap())
    });
    g.bench_function("fused_forward_backward", |b| {
        b.iter(|| {
            let y = kpconv(x.as_tensor(), w.as_tensor(), &geometry).unwrap();
            y.sum_all().unwrap().backward().unwrap()
        })
    });
    g.bench_function("composed_forward", |b| {
        b.iter(|| {
            kpconv_composed(
                x.as_tensor(),
                w.as_tensor(),
                &points,
                &points,
                &neighbors,
                &kp,
                EXTENT,
            )
            .unwrap()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
