//! Criterion benches of the two global estimators on the same correspondences: the
//! correspondence graph and RANSAC (the FPFH baseline's recipe, 50 000 hypotheses with the
//! early exit off), on seeded synthetic sets of 1 000, 2 000 and 5 000 correspondences with 5 %
//! inliers (a 40 m scene, 2 cm noise), and on the mutual FPFH matches of real KITTI frames
//! 10 → 0 when `../shared/data/kitti-00` is present.
//!
//! `cargo bench -p apr-register --bench estimators`.

use std::hint::black_box;
use std::path::Path;

use apr_cloud::{Pose, voxel};
use apr_register::*;
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;
use rand::{RngExt, SeedableRng};

type Set = (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<Correspondence>);

fn synthetic(num: usize, seed: u64) -> Set {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let truth = Pose::new(
        Vector3::new(12.0, -4.0, 0.3),
        Vector3::new(0.02, -0.01, 0.7),
    );
    let mut src = Vec::with_capacity(num);
    let mut tgt = Vec::with_capacity(num);
    for i in 0..num {
        let s: [f32; 3] = [
            rng.random_range(-40.0..40.0),
            rng.random_range(-40.0..40.0),
            rng.random_range(-2.0..8.0),
        ];
        let t = if i % 20 == 0 {
            let p = truth * nalgebra::Point3::new(s[0] as f64, s[1] as f64, s[2] as f64);
            [
                p.x as f32 + rng.random_range(-0.03..0.03),
                p.y as f32 + rng.random_range(-0.03..0.03),
                p.z as f32 + rng.random_range(-0.03..0.03),
            ]
        } else {
            [
                rng.random_range(-40.0..40.0),
                rng.random_range(-40.0..40.0),
                rng.random_range(-2.0..8.0),
            ]
        };
        src.push(s);
        tgt.push(t);
    }
    let corr = (0..num as u32)
        .map(|i| Correspondence {
            source: i,
            target: i,
        })
        .collect();
    (src, tgt, corr)
}

fn kitti() -> Option<Set> {
    let load = |frame: usize| {
        let p = format!(
            "{}/../../../shared/data/kitti-00/sequences/00/velodyne/{frame:06}.bin",
            env!("CARGO_MANIFEST_DIR")
        );
        let raw = apr_cloud::io::read_kitti_bin(Path::new(&p)).ok()?;
        voxel::voxel_downsample(&raw, 0.3).ok()
    };
    let (src, tgt) = (load(10)?, load(0)?);
    let (_, fs) = compute_normals_and_fpfh(
        src.positions(),
        &NormalConfig::default(),
        &FpfhConfig::default(),
    )
    .ok()?;
    let (_, ft) = compute_normals_and_fpfh(
        tgt.positions(),
        &NormalConfig::default(),
        &FpfhConfig::default(),
    )
    .ok()?;
    let m = match_with_distances(fs.view(), ft.view(), true, 9).ok()?;
    Some((
        src.positions().to_vec(),
        tgt.positions().to_vec(),
        m.correspondences,
    ))
}

fn benches(c: &mut Criterion) {
    let graph = GraphConfig::default();
    let mut ransac = RansacConfig::fpfh_baseline();
    ransac.criteria = RansacCriteria::Confidence { confidence: 1.0 };
    let mut g = c.benchmark_group("estimators");
    g.sample_size(10);
    let mut sets: Vec<(String, Set)> = [1000, 2000, 5000]
        .into_iter()
        .map(|n| {
            (
                format!("synthetic {n}, 5 % inliers"),
                synthetic(n, n as u64),
            )
        })
        .collect();
    match kitti() {
        Some(k) => sets.push((format!("KITTI 10->0 FPFH mutual {}", k.2.len()), k)),
        None => println!("SKIPPED the KITTI case: ../shared/data/kitti-00 not found"),
    }
    for (name, (s, t, corr)) in &sets {
        g.bench_with_input(BenchmarkId::new("graph", name), &(), |b, _| {
            b.iter(|| black_box(graph_from_correspondences(s, t, corr, None, &graph).unwrap()))
        });
        g.bench_with_input(BenchmarkId::new("RANSAC 50k", name), &(), |b, _| {
            b.iter(|| black_box(ransac_from_correspondences(s, t, corr, &ransac).unwrap()))
        });
    }
    g.finish();
}

criterion_group!(estimators, benches);
criterion_main!(estimators);
