//! The identity trap, built on purpose: two scans 15 m apart along a street whose road matches
//! itself at equal positions in the two sensor frames. Ground-to-ground correspondences that
//! agree with the identity outnumber the true ones two to one; with plain inlier counting
//! both estimators return the identity, and with the ground weighting (the graph's default,
//! RANSAC's option) both return the truth.

mod common;

use apr_cloud::Pose;
use apr_register::{
    Correspondence, GraphConfig, GroundConfig, RansacConfig, SuccessCriterion,
    graph_from_correspondences, pose_error, ransac_from_correspondences,
};
use common::*;
use nalgebra::Vector3;
use rand::RngExt;

struct Trap {
    source: Vec<[f32; 3]>,
    target: Vec<[f32; 3]>,
    correspondences: Vec<Correspondence>,
    truth: Pose,
}

fn trap(seed: u64) -> Trap {
    let mut rng = rng(seed);
    let truth = Pose::new(Vector3::new(-15.0, 0.4, 0.0), Vector3::new(0.0, 0.0, 0.02));
    let (mut source, mut target, mut correspondences) = (Vec::new(), Vec::new(), Vec::new());
    let mut push = |s: [f32; 3], t: [f32; 3]| {
        correspondences.push(Correspondence {
            source: source.len() as u32,
            target: target.len() as u32,
        });
        source.push(s);
        target.push(t);
    };
    let ground = |rng: &mut rand_chacha::ChaCha8Rng| -> [f32; 3] {
        [
            rng.random_range(-30.0..30.0),
            rng.random_range(-8.0..8.0),
            -1.73 + rng.random_range(-0.03..0.03),
        ]
    };
    // 200 road points matched to the road at the same place in the other sensor's frame.
    for _ in 0..200 {
        let s = ground(&mut rng);
        let t = [s[0] + rng.random_range(-0.1..0.1), s[1], s[2]];
        push(s, t);
    }
    // 100 true matches on the buildings and poles (0.5–8 m above the road).
    for _ in 0..100 {
        let s = [
            rng.random_range(-30.0..30.0),
            if rng.random_bool(0.5) { -9.0 } else { 9.0 },
            rng.random_range(-1.2..6.0),
        ];
        let t = apr_cloud::transform_point(&s, &truth);
        push(s, [t[0] + 0.03, t[1] - 0.02, t[2] + 0.02]);
    }
    // 1 000 random matches, half of them on the road, the rest above it.
    let above = |rng: &mut rand_chacha::ChaCha8Rng| -> [f32; 3] {
        [
            rng.random_range(-30.0..30.0),
            rng.random_range(-10.0..10.0),
            rng.random_range(-1.2..6.0),
        ]
    };
    for k in 0..1000 {
        let (s, t) = if k % 2 == 0 {
            (ground(&mut rng), ground(&mut rng))
        } else {
            (above(&mut rng), above(&mut rng))
        };
        push(s, t);
    }
    Trap {
        source,
        target,
        correspondences,
        truth,
    }
}

fn is_identity_like(e: &apr_register::PoseError) -> bool {
    e.rre_deg < 2.0 && e.rte_m > 14.0
}

#[test]
fn ground_weighting_frees_both_estimators_from_the_identity() {
    for seed in 0..3u64 {
        let c = trap(seed);
        let graph = |ground| {
            let cfg = GraphConfig {
                ground,
                ..GraphConfig::default()
            };
            let r =
                graph_from_correspondences(&c.source, &c.target, &c.correspondences, None, &cfg)
                    .unwrap();
            pose_error(&r.target_from_source, &c.truth)
        };
        let ransac = |ground| {
            let cfg = RansacConfig {
                ground,
                seed,
                ..RansacConfig::fpfh_baseline()
            };
            let r = ransac_from_correspondences(&c.source, &c.target, &c.correspondences, &cfg)
                .unwrap();
            pose_error(&r.target_from_source, &c.truth)
        };
        let (g0, g1) = (graph(None), graph(Some(GroundConfig::default())));
        let (r0, r1) = (ransac(None), ransac(Some(GroundConfig::default())));
        assert!(
            is_identity_like(&g0),
            "seed {seed}: graph, plain count: {g0:?}"
        );
        assert!(
            is_identity_like(&r0),
            "seed {seed}: RANSAC, plain count: {r0:?}"
        );
        assert!(
            SuccessCriterion::NORMAL.accepts(&g1),
            "seed {seed}: graph: {g1:?}"
        );
        assert!(
            SuccessCriterion::NORMAL.accepts(&r1),
            "seed {seed}: RANSAC: {r1:?}"
        );
    }
}
