//! Criterion benches of the budgets: distillation of a 4,500-frame sequence from poses
//! (≤ 1 s), the overlap filter (≤ 60 s for 1,000 candidates on 2 cores; measured on 100 pairs
//! with no scan reused, ×10), and one APC of 7 real KITTI frames of ~120k points (≤ 150 ms).
//! The real-data benches read `../shared/data/kitti-00` and are skipped where it is absent.

use std::hint::black_box;
use std::path::PathBuf;

use apr_aggregate::{AggregateConfig, build_apc};
use apr_data::{
    AprPairConfig, Dataset, FixedDistanceConfig, OverlapConfig, SequenceOptions, distill_apr,
    distill_fixed, prepare_scan, prepared_overlap, sequence_overlaps,
};
use criterion::{Criterion, criterion_group, criterion_main};

/// A 4,500-frame drive: 0.4–1.4 m per frame along a winding road, with a 200-frame stop.
fn trajectory(num_frames: usize) -> Vec<[f64; 3]> {
    let mut c = Vec::with_capacity(num_frames);
    let (mut s, mut heading) = (0.0f64, 0.0f64);
    let mut p = [0.0f64; 3];
    for i in 0..num_frames {
        c.push(p);
        let speed = if (2000..2200).contains(&i) {
            0.0
        } else {
            0.9 + 0.5 * (i as f64 * 0.003).sin()
        };
        s += speed;
        heading += 0.01 * (s * 0.01).sin();
        p = [
            p[0] + speed * heading.cos(),
            p[1] + speed * heading.sin(),
            0.0,
        ];
    }
    c
}

fn kitti00() -> Option<PathBuf> {
    let p = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/data/kitti-00"
    ));
    if p.join("sequences/00").is_dir() {
        Some(p)
    } else {
        eprintln!("skipping the real-data benches: {} is absent", p.display());
        None
    }
}

fn distill(c: &mut Criterion) {
    let centres = trajectory(4500);
    let mut g = c.benchmark_group("distill_4500_frames");
    for (d1, d2) in [(5.0, 20.0), (5.0, 50.0)] {
        let cfg = AprPairConfig::range(d1, d2);
        g.bench_function(format!("apr_{d1}_{d2}"), |b| {
            b.iter(|| black_box(distill_apr(&centres, &cfg).unwrap().len()))
        });
    }
    let fixed = FixedDistanceConfig::default();
    g.bench_function("fixed_10m", |b| {
        b.iter(|| black_box(distill_fixed(&centres, &fixed).unwrap().len()))
    });
    g.finish();
}

fn real(c: &mut Criterion) {
    let Some(root) = kitti00() else { return };
    let opts = SequenceOptions {
        frame_cache_capacity: 64,
        ..Default::default()
    };
    let seq = Dataset::kitti(&root, opts).open("00").unwrap();
    for i in 0..seq.len() {
        seq.frame(i).unwrap(); // warm the frame cache: the benches measure compute, not disk
    }
    let cfg = OverlapConfig::default();
    let mut g = c.benchmark_group("overlap");
    g.sample_size(10);
    let f0 = seq.frame(0).unwrap();
    let f20 = seq.frame(20).unwrap();
    g.bench_function("prepare_scan_120k", |b| {
        b.iter(|| black_box(prepare_scan(&f0, &cfg).unwrap().points.len()))
    });
    let (p0, p20) = (
        prepare_scan(&f0, &cfg).unwrap(),
        prepare_scan(&f20, &cfg).unwrap(),
    );
    let t = seq.relative_pose(0, 20);
    g.bench_function("prepared_pair_max_both_directions", |b| {
        b.iter(|| black_box(prepared_overlap(&p0, &p20, &t, &cfg).unwrap()))
    });
    // 100 pairs, cache off: every pair thins and indexes both scans, as with distinct frames.
    let pairs: Vec<(usize, usize)> = (0..100).map(|k| (k % 11, 11 + (k * 7) % 20)).collect();
    g.bench_function("sequence_overlaps_100_pairs_no_reuse", |b| {
        b.iter(|| {
            black_box(
                sequence_overlaps(&seq, &pairs, &cfg, 0, &|| {})
                    .unwrap()
                    .len(),
            )
        })
    });
    g.finish();

    let mut g = c.benchmark_group("apc");
    g.sample_size(20);
    // The load-independent yardstick: one frame's first-point quantization in the same run.
    g.bench_function("reference_quantize_one_frame_0.3", |b| {
        b.iter(|| {
            black_box(
                apr_cloud::voxel::quantize(f0.positions(), 0.3)
                    .unwrap()
                    .len(),
            )
        })
    });
    // ψ = 3 with α = 3 m fits the 25 m of real data: 7 real frames of ~120k points.
    let apc_cfg = AggregateConfig::with_neighbourhood(3, 3.0);
    let n = build_apc(&seq, 15, &apc_cfg).unwrap();
    assert_eq!(n.non_key_frames.len(), 6);
    g.bench_function("build_apc_7_real_frames_first_point", |b| {
        b.iter(|| black_box(build_apc(&seq, 15, &apc_cfg).unwrap().cloud.len()))
    });
    let centroid = AggregateConfig {
        voxelization: apr_aggregate::Voxelization::Centroid,
        ..apc_cfg.clone()
    };
    g.bench_function("build_apc_7_real_frames_centroid", |b| {
        b.iter(|| black_box(build_apc(&seq, 15, &centroid).unwrap().cloud.len()))
    });
    g.finish();
}

criterion_group!(benches, distill, real);
criterion_main!(benches);
