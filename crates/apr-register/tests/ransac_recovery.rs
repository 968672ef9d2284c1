//! RANSAC recovers seeded random rigid motions from exact and noisy correspondences with up to
//! 90 % outliers, deterministically for a seed and independently of the thread count.

mod common;

use apr_register::{
    Correspondence, RansacConfig, RansacCriteria, Registration, SuccessCriterion, pose_error,
    ransac_from_correspondences,
};
use common::*;
use rand::RngExt;

struct Case {
    source: Vec<[f32; 3]>,
    target: Vec<[f32; 3]>,
    correspondences: Vec<Correspondence>,
    truth: apr_cloud::Pose,
}

/// `num` correspondences of which `inlier_fraction` map i ↔ i and the rest i ↔ random.
fn case(seed: u64, num: usize, inlier_fraction: f64, noise: f32) -> Case {
    let mut rng = rng(seed);
    let truth = random_motion(&mut rng);
    let source = random_points(&mut rng, num);
    let mut target = moved(&source, &truth);
    add_noise(&mut rng, &mut target, noise);
    let num_inliers = (num as f64 * inlier_fraction).round() as usize;
    let correspondences = (0..num)
        .map(|i| Correspondence {
            source: i as u32,
            target: if i < num_inliers {
                i as u32
            } else {
                rng.random_range(0..num as u32)
            },
        })
        .collect();
    Case {
        source,
        target,
        correspondences,
        truth,
    }
}

fn cfg(threshold: f64, seed: u64) -> RansacConfig {
    RansacConfig {
        max_correspondence_distance: threshold,
        ransac_n: 3,
        edge_length_similarity: Some(0.9),
        distance_threshold: Some(threshold),
        max_iterations: 30_000,
        criteria: RansacCriteria::Confidence { confidence: 0.999 },
        mutual_filter: false,
        refit_on_inliers: false,
        ground: None,
        seed,
    }
}

fn run(c: &Case, cfg: &RansacConfig) -> Registration {
    ransac_from_correspondences(&c.source, &c.target, &c.correspondences, cfg).unwrap()
}

#[test]
fn exact_correspondences_with_up_to_90_percent_outliers() {
    for (k, fraction) in [1.0, 0.5, 0.2, 0.1].into_iter().enumerate() {
        for seed in 0..3u64 {
            let c = case(100 + 10 * k as u64 + seed, 1000, fraction, 0.0);
            let r = run(&c, &cfg(0.05, seed));
            let e = pose_error(&r.target_from_source, &c.truth);
            assert!(
                e.rre_deg < 1e-3 && e.rte_m < 1e-3,
                "inliers {fraction}, seed {seed}: {e:?}"
            );
            let want = (1000.0 * fraction) as usize;
            assert!(r.num_inliers >= want, "{} < {want}", r.num_inliers);
            assert!((r.inlier_ratio - r.num_inliers as f64 / 1000.0).abs() < 1e-12);
            assert_eq!(r.num_correspondences, 1000);
        }
    }
}

#[test]
fn noisy_correspondences_with_90_percent_outliers() {
    for seed in 0..4u64 {
        let c = case(200 + seed, 2000, 0.1, 0.02);
        let mut config = cfg(0.1, seed);
        let r = run(&c, &config);
        let e = pose_error(&r.target_from_source, &c.truth);
        assert!(
            SuccessCriterion::STRICT.accepts(&e) && e.rre_deg < 0.2 && e.rte_m < 0.05,
            "seed {seed}: {e:?}"
        );
        // Refitting on the inliers can only keep or raise the inlier count, and it averages
        // the noise of ~200 pairs instead of 3.
        config.refit_on_inliers = true;
        let refit = run(&c, &config);
        let e2 = pose_error(&refit.target_from_source, &c.truth);
        assert!(refit.num_inliers >= r.num_inliers);
        assert!(
            e2.rte_m < 0.02 && e2.rre_deg < 0.05,
            "refit seed {seed}: {e2:?}"
        );
    }
}

#[test]
fn confidence_stops_early_and_one_never_does() {
    let c = case(300, 1000, 0.5, 0.0);
    let r = run(&c, &cfg(0.05, 1));
    // Inlier ratio 0.5, n 3: at most ⌈log(0.001) / log(0.875)⌉ = 52 iterations after the best.
    assert!(r.converged);
    assert!(r.num_iterations <= 52 + 64, "{}", r.num_iterations);
    let mut never = cfg(0.05, 1);
    never.criteria = RansacCriteria::Confidence { confidence: 1.0 };
    never.max_iterations = 3000;
    let r = run(&c, &never);
    assert!(!r.converged);
    assert_eq!(r.num_iterations, 3000);
}

#[test]
fn max_validation_semantics_stop_after_the_validations() {
    let c = case(400, 500, 0.3, 0.0);
    let mut config = cfg(0.05, 2);
    config.criteria = RansacCriteria::MaxValidation { max_validation: 40 };
    config.max_iterations = 100_000;
    let r = run(&c, &config);
    assert!(r.converged, "stopped by the validation budget");
    assert!(r.num_iterations < 100_000);
    let e = pose_error(&r.target_from_source, &c.truth);
    assert!(e.rre_deg < 1e-3 && e.rte_m < 1e-3, "{e:?}");
    // The same run with a bigger budget draws more iterations.
    config.criteria = RansacCriteria::MaxValidation { max_validation: 80 };
    let r2 = run(&c, &config);
    assert!(r2.num_iterations > r.num_iterations);
}

#[test]
fn results_depend_on_the_seed_only_not_on_the_thread_count() {
    let c = case(500, 1500, 0.1, 0.02);
    let config = cfg(0.1, 7);
    let in_pool = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| run(&c, &config))
    };
    let one = in_pool(1);
    let two = in_pool(2);
    let three = in_pool(3);
    assert_eq!(one, two);
    assert_eq!(one, three);
    assert_eq!(one, run(&c, &config));
    // Another seed draws other hypotheses.
    let other = run(&c, &cfg(0.1, 8));
    assert_ne!(
        (one.num_iterations, one.target_from_source),
        (other.num_iterations, other.target_from_source)
    );
}
