//! The correspondence-graph estimator recovers seeded random rigid motions at 50 %, 90 % and
//! 99 % outliers, never reports a pose the correspondences do not support, refuses degenerate
//! input, and gives the same answer for every thread count.

mod common;

use apr_register::{
    Correspondence, Error, GraphConfig, GraphScoring, Registration, SuccessCriterion,
    graph_from_correspondences, pose_error,
};
use common::*;
use rand::RngExt;

struct Case {
    source: Vec<[f32; 3]>,
    target: Vec<[f32; 3]>,
    correspondences: Vec<Correspondence>,
    truth: apr_cloud::Pose,
}

/// `num` correspondences of which `num_inliers` map i ↔ i (moved by the truth, with noise)
/// and the rest i ↔ a random target point.
fn case(seed: u64, num: usize, num_inliers: usize, noise: f32) -> Case {
    let mut rng = rng(seed);
    let truth = random_motion(&mut rng);
    let source = random_points(&mut rng, num);
    let mut target = moved(&source, &truth);
    add_noise(&mut rng, &mut target, noise);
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

fn cfg() -> GraphConfig {
    // The scenes are 40 m wide with 2 cm noise: a 0.1 m inlier threshold.
    GraphConfig {
        inlier_threshold: 0.1,
        compatibility_threshold: 0.2,
        nms_radius: 0.1,
        ..GraphConfig::default()
    }
}

fn run(c: &Case, cfg: &GraphConfig) -> Result<Registration, Error> {
    graph_from_correspondences(&c.source, &c.target, &c.correspondences, None, cfg)
}

#[test]
fn recovers_motions_at_50_90_and_99_percent_outliers() {
    for (num, num_inliers) in [(1000, 500), (2000, 200), (5000, 50)] {
        for seed in 0..3u64 {
            let c = case(10 * num as u64 + seed, num, num_inliers, 0.02);
            let r = run(&c, &cfg()).unwrap();
            let e = pose_error(&r.target_from_source, &c.truth);
            assert!(
                SuccessCriterion::STRICT.accepts(&e) && e.rre_deg < 0.2 && e.rte_m < 0.05,
                "{num_inliers}/{num} inliers, seed {seed}: {e:?} ({r})"
            );
            // Every true inlier is found (2 cm noise, 0.1 m threshold); chance agreements of
            // the outliers add at most a few.
            assert!(
                r.num_inliers >= num_inliers && r.num_inliers <= num_inliers + num / 100,
                "{r}"
            );
            assert!(r.converged);
            assert_eq!(r.num_correspondences, num);
        }
    }
}

#[test]
fn both_scorings_agree_on_a_clear_case_and_refinement_only_helps() {
    let c = case(7, 2000, 200, 0.02);
    let truncated = run(&c, &cfg()).unwrap();
    let count = run(
        &c,
        &GraphConfig {
            scoring: GraphScoring::Count,
            ..cfg()
        },
    )
    .unwrap();
    let raw = run(
        &c,
        &GraphConfig {
            refine_iterations: 0,
            ..cfg()
        },
    )
    .unwrap();
    for r in [&truncated, &count, &raw] {
        let e = pose_error(&r.target_from_source, &c.truth);
        assert!(SuccessCriterion::STRICT.accepts(&e), "{e:?}");
    }
    // The refit on ~200 inliers averages their noise: it is at least as close as the 20-point
    // consensus fit.
    let e_ref = pose_error(&truncated.target_from_source, &c.truth);
    let e_raw = pose_error(&raw.target_from_source, &c.truth);
    assert!(truncated.num_inliers >= raw.num_inliers);
    assert!(e_ref.rte_m <= e_raw.rte_m + 1e-3, "{e_ref:?} vs {e_raw:?}");
}

#[test]
fn pure_outliers_give_no_confident_pose() {
    // No inlier at all: either an error, or a pose that only a handful of chance agreements
    // support, never one reported with a sizeable inlier set.
    for seed in 0..3u64 {
        let c = case(900 + seed, 2000, 0, 0.0);
        match run(&c, &cfg()) {
            Err(Error::Unsupported { need: 3, .. }) => {}
            Ok(r) => {
                assert!(r.num_inliers >= 3, "{r}");
                assert!(r.inlier_ratio < 0.01, "seed {seed}: {r}");
            }
            Err(e) => panic!("seed {seed}: {e}"),
        }
    }
}

#[test]
fn degenerate_and_invalid_input_is_an_error() {
    // Collinear points: every consensus set leaves the rotation about the line free.
    let line: Vec<[f32; 3]> = (0..200).map(|i| [i as f32 * 0.5, 0.0, 0.0]).collect();
    let shifted: Vec<[f32; 3]> = line.iter().map(|p| [p[0] + 3.0, p[1], p[2]]).collect();
    let corr: Vec<Correspondence> = (0..200u32)
        .map(|i| Correspondence {
            source: i,
            target: i,
        })
        .collect();
    match graph_from_correspondences(&line, &shifted, &corr, None, &cfg()) {
        Err(Error::Degenerate { .. }) => {}
        other => panic!("expected Degenerate, got {other:?}"),
    }
    // Fewer correspondences than a minimal set.
    assert!(matches!(
        graph_from_correspondences(&line, &shifted, &corr[..2], None, &cfg()),
        Err(Error::TooFew { need: 3, .. })
    ));
    // A NaN point, an index out of range.
    let mut bad = line.clone();
    bad[5][1] = f32::NAN;
    assert!(matches!(
        graph_from_correspondences(&bad, &shifted, &corr, None, &cfg()),
        Err(Error::NonFinite {
            name: "source",
            index: 5
        })
    ));
    let mut oob = corr.clone();
    oob[3].target = 999;
    assert!(matches!(
        graph_from_correspondences(&line, &shifted, &oob, None, &cfg()),
        Err(Error::IndexOutOfRange { .. })
    ));
}

#[test]
fn the_result_does_not_depend_on_the_thread_count() {
    let c = case(11, 3000, 90, 0.02);
    let in_pool = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| run(&c, &cfg()).unwrap())
    };
    let one = in_pool(1);
    assert_eq!(one, in_pool(2));
    assert_eq!(one, in_pool(4));
}
