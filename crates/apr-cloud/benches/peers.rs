//! The inputs of the peers' micro-benchmark script (`bench_micro.py`, docs/REFERENCES.md 'Peer
//! benchmarks'), for a ratio against Open3D, small_gicp and kiss-icp measured in the same
//! session: 120k points drawn from the synthetic street scan `$PEERS_ROOT/data/s00_d10/target.bin`
//! and 100k queries from the ground-truth-aligned `source.bin` (written by `gen_pairs.py`). The
//! draw uses ChaCha8, not numpy's generator, so the subsets differ from the peers' but have the
//! same sizes and come from the same scans.
//!
//! Run: `PEERS_ROOT=/work/peers-work cargo bench -p apr-cloud --bench peers`.

use std::hint::black_box;
use std::path::PathBuf;

use apr_cloud::{KdTree, PointCloud, Sampling, io, pose_from_rows, random_indices, voxel};
use criterion::{Criterion, criterion_group, criterion_main};

fn load() -> Option<(PointCloud, Vec<[f32; 3]>)> {
    let root = PathBuf::from(std::env::var_os("PEERS_ROOT")?).join("data/s00_d10");
    let target = io::read_kitti_bin(&root.join("target.bin")).ok()?;
    let source = io::read_kitti_bin(&root.join("source.bin")).ok()?;
    let gt_text = std::fs::read_to_string(root.join("gt.txt")).ok()?;
    let v: Vec<f64> = gt_text
        .split_whitespace()
        .filter_map(|t| t.parse().ok())
        .collect();
    if v.len() < 12 {
        return None;
    }
    let rows: [[f64; 4]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| v[4 * r + c]));
    let target_from_source = pose_from_rows(&rows);
    let idx = random_indices(target.len(), 120_000, Sampling::WithoutReplacement, 0).ok()?;
    let cloud = PointCloud::new(idx.iter().map(|&i| target.positions()[i]).collect());
    let aligned = source.transformed(&target_from_source);
    let qi = random_indices(aligned.len(), 100_000, Sampling::WithoutReplacement, 1).ok()?;
    let queries = qi.iter().map(|&i| aligned.positions()[i]).collect();
    Some((cloud, queries))
}

fn benches(c: &mut Criterion) {
    let Some((cloud, queries)) = load() else {
        eprintln!(
            "skipping peer-input benches: set PEERS_ROOT to a folder where gen_pairs.py wrote data/s00_d10"
        );
        return;
    };
    for v in [0.3f32, 0.1] {
        c.bench_function(&format!("peers quantize {v} m (first point)"), |b| {
            b.iter(|| black_box(voxel::quantize(black_box(cloud.positions()), v).unwrap()))
        });
        c.bench_function(&format!("peers voxel_downsample {v} m (centroid)"), |b| {
            b.iter(|| black_box(voxel::voxel_downsample(black_box(&cloud), v).unwrap()))
        });
    }
    c.bench_function("peers kdtree build 120k", |b| {
        b.iter(|| black_box(KdTree::new(black_box(cloud.positions())).unwrap()))
    });
    let tree = KdTree::new(cloud.positions()).unwrap();
    c.bench_function("peers 1-NN 100k queries (query only)", |b| {
        b.iter(|| black_box(tree.nearest_batch(black_box(&queries)).unwrap()))
    });
    c.bench_function("peers 1-NN 100k queries incl. build", |b| {
        b.iter(|| {
            let t = KdTree::new(cloud.positions()).unwrap();
            black_box(t.nearest_batch(black_box(&queries)).unwrap())
        })
    });
}

criterion_group! {
    name = peers;
    config = Criterion::default().sample_size(30);
    targets = benches
}
criterion_main!(peers);
