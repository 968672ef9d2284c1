//! Criterion benches of apr-cloud on a real KITTI frame (`../shared/data/kitti-00`, frame 0,
//! about 124k points): `.bin` read, quantization and centroid downsampling at 0.3 m, and 1-NN
//! of 100k queries against the frame including the tree build. Medians go to
//! docs/PERFORMANCE.md beside the peers of the micro-benchmark script (voxelization and 1-NN in
//! Open3D, small_gicp, kiss-icp and scipy: docs/REFERENCES.md, 'Peer benchmarks').
//! `io_benches`: PLY binary encode and read, PCD binary (and LZF-compressed) read and
//! `io::read` of the `.bin` itself, on the same frame (files in a temporary folder, so reads
//! come from the page cache; encoding is timed in memory because `io::write` ends in an fsync
//! whose cost is the disk's, not the encoder's).

use std::hint::black_box;
use std::path::PathBuf;

use apr_cloud::{KdTree, PointCloud, Pose, io, voxel};
use criterion::{Criterion, criterion_group, criterion_main};

fn frame_path(i: usize) -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/data/kitti-00/sequences/00/velodyne"
    ))
    .join(format!("{i:06}.bin"))
}

fn benches(c: &mut Criterion) {
    let path = frame_path(0);
    if !path.is_file() {
        eprintln!("skipping apr-cloud benches: {} is absent", path.display());
        return;
    }
    let cloud = io::read_kitti_bin(&path).expect("frame 0 reads");
    // Queries: frame 10 moved into frame 0's coordinates by a fixed offset, 100k of them, as
    // the peers' benchmark draws its queries from an aligned second scan.
    let other = io::read_kitti_bin(&frame_path(10)).expect("frame 10 reads");
    let mut queries: Vec<[f32; 3]> = other.positions().iter().copied().take(100_000).collect();
    apr_cloud::transform_points(&mut queries, &Pose::translation(-8.0, 0.0, 0.0));

    c.bench_function("read_kitti_bin 124k", |b| {
        b.iter(|| black_box(io::read_kitti_bin(black_box(&path)).unwrap()))
    });
    c.bench_function("quantize 0.3 m", |b| {
        b.iter(|| black_box(voxel::quantize(black_box(cloud.positions()), 0.3).unwrap()))
    });
    c.bench_function("voxel_downsample 0.3 m", |b| {
        b.iter(|| black_box(voxel::voxel_downsample(black_box(&cloud), 0.3).unwrap()))
    });
    let positions = PointCloud::new(cloud.positions().to_vec());
    c.bench_function("kdtree build 124k", |b| {
        b.iter(|| black_box(KdTree::new(black_box(positions.positions())).unwrap()))
    });
    c.bench_function("1-NN 100k queries incl. build", |b| {
        b.iter(|| {
            let tree = KdTree::new(positions.positions()).unwrap();
            black_box(tree.nearest_batch(black_box(&queries)).unwrap())
        })
    });
}

fn io_benches(c: &mut Criterion) {
    let path = frame_path(0);
    if !path.is_file() {
        eprintln!(
            "skipping apr-cloud I/O benches: {} is absent",
            path.display()
        );
        return;
    }
    let cloud = io::read(&path).expect("frame 0 reads");
    let dir = tempfile::tempdir().expect("temporary folder");
    let ply = dir.path().join("frame.ply");
    let pcd = dir.path().join("frame.pcd");
    let pcd_lzf = dir.path().join("frame-lzf.pcd");
    io::write(&ply, &cloud).expect("PLY written");
    io::write(&pcd, &cloud).expect("PCD written");
    io::write_pcd(&pcd_lzf, &cloud, io::PcdEncoding::BinaryCompressed).expect("PCD written");

    c.bench_function("io::read .bin 124k", |b| {
        b.iter(|| black_box(io::read(black_box(&path)).unwrap()))
    });
    c.bench_function("encode_ply binary 124k", |b| {
        b.iter(|| {
            black_box(io::encode_ply(
                black_box(&cloud),
                io::PlyEncoding::BinaryLittleEndian,
            ))
        })
    });
    c.bench_function("io::read PLY binary 124k", |b| {
        b.iter(|| black_box(io::read(black_box(&ply)).unwrap()))
    });
    c.bench_function("io::read PCD binary 124k", |b| {
        b.iter(|| black_box(io::read(black_box(&pcd)).unwrap()))
    });
    c.bench_function("io::read PCD binary_compressed 124k", |b| {
        b.iter(|| black_box(io::read(black_box(&pcd_lzf)).unwrap()))
    });
}

criterion_group! {
    name = cloud;
    config = Criterion::default().sample_size(30);
    targets = benches, io_benches
}
criterion_main!(cloud);
