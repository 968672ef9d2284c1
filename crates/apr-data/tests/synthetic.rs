//! The protocols on a synthetic sequence written by `apr-sim` in the KITTI layout, long enough
//! for the paper's ψ = 3, α = 10 m: the same reader, distillation and APG as for real KITTI.

use std::path::Path;

use apr_aggregate::{AggregateConfig, ApcCache, CacheOutcome, build_apc, plan_apc};
use apr_cloud::KdTree;
use apr_data::{
    AprPairConfig, Dataset, LowOverlapConfig, LowOverlapPass, OverlapConfig, PairRule,
    SequenceOptions, distill_apr, distill_dataset, distill_low_overlap, pair_overlap,
};
use apr_sim::{SimConfig, Simulation, output::write_kitti_sequence};

/// 200 frames at a constant 10 m/s (1 m per frame), a lighter 64 × 500 scan.
fn write_sequence(root: &Path) {
    let mut cfg = SimConfig::hdl64e();
    cfg.sensor.num_columns = 500;
    cfg.trajectory.speed = [10.0, 10.0];
    cfg.trajectory.stop_probability = 0.0;
    // Reach cruise speed at once and keep it through curves.
    cfg.trajectory.max_acceleration = 50.0;
    cfg.trajectory.max_lateral_acceleration = 50.0;
    let sim = Simulation::new(&cfg, 7, 200).unwrap();
    write_kitti_sequence(root, 0, &sim, |_| {}).unwrap();
}

#[test]
fn synthetic_sequence_goes_through_every_protocol() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    let ds = Dataset::kitti(dir.path(), SequenceOptions::default());
    let seq = ds.open("00").unwrap();
    assert_eq!(seq.len(), 200);
    let c = seq.lidar_centres();
    let step = apr_aggregate::centre_distance(&c[100], &c[101]);
    assert!((0.8..1.1).contains(&step), "{step} m per frame");

    // Pairs for [5, 10] and [10, 20] with the paper's ψ = 3, α = 10.
    for (d1, d2) in [(5.0, 10.0), (10.0, 20.0)] {
        let cfg = AprPairConfig::range(d1, d2);
        let pairs = distill_apr(&c, &cfg).unwrap();
        assert!(!pairs.is_empty(), "[{d1}, {d2}]");
        assert_eq!(pairs[0].t0, 100, "reference start min(150, N/2)");
        for p in &pairs {
            assert!(p.distance <= p.target_distance);
            assert!(apr_aggregate::centre_distance(&c[p.t0], &c[p.t1 + 1]) > p.target_distance);
            assert!(apr_aggregate::has_non_key_frames(&c, p.t0, 3, 10.0, 300));
            assert!(apr_aggregate::has_non_key_frames(&c, p.t1, 3, 10.0, 300));
        }
    }
    let rule = PairRule::Apr(AprPairConfig::range(5.0, 20.0));
    assert_eq!(
        distill_dataset(&ds, &["0".into()], &rule).unwrap(),
        distill_dataset(&ds, &["0".into()], &rule).unwrap()
    );

    // An APC with ψ = 3, α = 10 lines up with its key frame.
    let cfg = AggregateConfig::default();
    let apc = build_apc(&seq, 100, &cfg).unwrap();
    assert_eq!(apc.non_key_frames.len(), 6);
    let key = seq.frame(100).unwrap();
    let tree = KdTree::new(apc.cloud.positions()).unwrap();
    let mut d: Vec<f32> = tree
        .nearest_batch(key.positions())
        .unwrap()
        .iter()
        .map(|n| n.distance_sq.sqrt())
        .filter(|&d| d < 1.0)
        .collect();
    d.sort_by(f32::total_cmp);
    assert!(d.len() > key.len() / 2, "{} of {}", d.len(), key.len());
    assert!(d[d.len() / 2] < 0.15, "median {}", d[d.len() / 2]);

    // N_disturb changes exactly N of the six frames.
    let (_, _, clean) = plan_apc(&seq, 100, &cfg).unwrap();
    for n in [1, 3, 5] {
        let (_, disturbed, poses) = plan_apc(
            &seq,
            100,
            &AggregateConfig {
                num_disturbed: n,
                ..cfg.clone()
            },
        )
        .unwrap();
        let changed = (0..6)
            .filter(|&i| (poses[i].to_homogeneous() - clean[i].to_homogeneous()).norm() > 1e-9)
            .count();
        assert_eq!((changed, disturbed.len()), (n, n));
    }

    // The APC cache: built once, then read back identically.
    let cache = ApcCache::new(dir.path().join("apc-cache"));
    let (a, o1) = cache.get_or_build(&seq, 100, &cfg).unwrap();
    let (b, o2) = cache.get_or_build(&seq, 100, &cfg).unwrap();
    assert_eq!((o1, o2), (CacheOutcome::Built, CacheOutcome::Hit));
    assert_eq!(a, b);
    assert_eq!(a, apc);

    // The overlap falls with the gap.
    let o: Vec<f64> = [5, 15, 30, 45]
        .iter()
        .map(|&g| {
            let (s, t) = (100, 100 + g);
            pair_overlap(
                &seq.frame(s).unwrap(),
                &seq.frame(t).unwrap(),
                &seq.relative_pose(s, t),
                &OverlapConfig::default(),
            )
            .unwrap()
        })
        .collect();
    assert!(o.windows(2).all(|w| w[1] < w[0]), "{o:?}");

    // The low-overlap recipe runs end to end (one short pass that fits 200 frames).
    let low = LowOverlapConfig {
        passes: vec![LowOverlapPass {
            max_distance: 50.0,
            start: 40,
        }],
        ..LowOverlapConfig::lokitti()
    };
    let seen = std::sync::atomic::AtomicUsize::new(0);
    let out = distill_low_overlap(&ds, &["00".into()], &low, &|_| {}, &|| {
        seen.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    })
    .unwrap();
    assert!(out.num_candidates() > 0);
    assert_eq!(seen.into_inner(), out.num_candidates());
    assert!(out.overlaps.iter().all(|&o| o <= 0.3));
    assert_eq!(out.list.pairs.len(), out.num_kept());
    assert!(
        out.list
            .comments
            .iter()
            .any(|c| c.contains("overlap <= 0.3"))
    );
}
