//! Every invalid input of the public API returns its typed error (never a panic, never an
//! identity pose).

use apr_cloud::{PointCloud, Pose};
use apr_register::*;

fn square() -> Vec<[f32; 3]> {
    vec![
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [1.0, 1.0, 0.5],
        [2.0, 0.3, 0.1],
    ]
}

fn corr(n: u32) -> Vec<Correspondence> {
    (0..n)
        .map(|i| Correspondence {
            source: i,
            target: i,
        })
        .collect()
}

#[test]
fn ransac_rejects_bad_inputs() {
    let p = square();
    let cfg = RansacConfig::fpfh_baseline();
    // Fewer correspondences than ransac_n.
    assert!(matches!(
        ransac_from_correspondences(&p, &p, &corr(2), &cfg),
        Err(Error::TooFew {
            name: "correspondences",
            got: 2,
            need: 3
        })
    ));
    // An index out of range.
    let mut c = corr(5);
    c[3].target = 99;
    assert!(matches!(
        ransac_from_correspondences(&p, &p, &c, &cfg),
        Err(Error::IndexOutOfRange {
            name: "correspondences.target",
            entry: 3,
            index: 99,
            ..
        })
    ));
    // NaN in the points.
    let mut bad = p.clone();
    bad[1][0] = f32::NAN;
    assert!(matches!(
        ransac_from_correspondences(&bad, &p, &corr(5), &cfg),
        Err(Error::NonFinite {
            name: "source",
            index: 1
        })
    ));
    // Non-positive thresholds and other bad fields.
    for f in [
        |c: &mut RansacConfig| c.max_correspondence_distance = 0.0,
        |c: &mut RansacConfig| c.max_correspondence_distance = -0.3,
        |c: &mut RansacConfig| c.distance_threshold = Some(0.0),
        |c: &mut RansacConfig| c.ransac_n = 2,
        |c: &mut RansacConfig| c.max_iterations = 0,
        |c: &mut RansacConfig| c.edge_length_similarity = Some(f64::NAN),
        |c: &mut RansacConfig| {
            c.criteria = RansacCriteria::Confidence {
                confidence: 10_000.0,
            }
        },
    ] {
        let mut c2 = cfg;
        f(&mut c2);
        assert!(matches!(
            ransac_from_correspondences(&p, &p, &corr(5), &c2),
            Err(Error::InvalidParameter { .. })
        ));
    }
    // Features: mismatched lengths and dimensions.
    let f5 = Features::new(vec![1.0; 5 * 4], 4).unwrap();
    let f4 = Features::new(vec![1.0; 4 * 4], 4).unwrap();
    let g5 = Features::new(vec![1.0; 5 * 3], 3).unwrap();
    assert!(matches!(
        ransac_from_features(&p, &p, f4.view(), f5.view(), &cfg),
        Err(Error::LengthMismatch { .. })
    ));
    assert!(matches!(
        ransac_from_features(&p, &p, f5.view(), g5.view(), &cfg),
        Err(Error::FeatureDimMismatch { .. })
    ));
}

#[test]
fn ransac_without_a_valid_hypothesis_is_an_error_not_the_identity() {
    // Source inside a 1 m cube, target spread over 100 m: every sample fails the EdgeLength
    // checker (only a sample drawing one correspondence three times would pass, p = 1e-6).
    let p: Vec<[f32; 3]> = (0..1000)
        .map(|i| {
            [
                (i % 10) as f32 * 0.1,
                ((i / 10) % 10) as f32 * 0.1,
                (i / 100) as f32 * 0.1,
            ]
        })
        .collect();
    let q: Vec<[f32; 3]> = p
        .iter()
        .map(|a| [a[0] * 997.0, a[2] * 1013.0, a[1] * 401.0])
        .collect();
    let cfg = RansacConfig {
        max_iterations: 300,
        ..RansacConfig::fpfh_baseline()
    };
    assert!(matches!(
        ransac_from_correspondences(&p, &q, &corr(1000), &cfg),
        Err(Error::NoValidHypothesis {
            num_iterations: 300
        })
    ));
}

#[test]
fn icp_rejects_bad_inputs() {
    let src = PointCloud::new(square());
    let tgt = PointCloud::new(square());
    let id = Pose::identity();
    // Point-to-plane without target normals.
    assert!(matches!(
        icp(&src, &tgt, &id, &IcpConfig::default()),
        Err(Error::MissingNormals { name: "target" })
    ));
    let p2p = IcpConfig {
        method: IcpMethod::PointToPoint,
        ..Default::default()
    };
    for f in [
        |c: &mut IcpConfig| c.max_correspondence_distance = 0.0,
        |c: &mut IcpConfig| c.max_correspondence_distance = f64::INFINITY,
        |c: &mut IcpConfig| c.relative_fitness = -1.0,
        |c: &mut IcpConfig| c.max_iterations = 0,
        |c: &mut IcpConfig| c.kernel = RobustKernel::Cauchy { k: -1.0 },
    ] {
        let mut c = p2p;
        f(&mut c);
        assert!(matches!(
            icp(&src, &tgt, &id, &c),
            Err(Error::InvalidParameter { .. })
        ));
    }
    let mut bad = square();
    bad[0][2] = f32::INFINITY;
    assert!(matches!(
        icp(&PointCloud::new(bad.clone()), &tgt, &id, &p2p),
        Err(Error::NonFinite { name: "source", .. })
    ));
    assert!(icp(&src, &PointCloud::new(bad.clone()), &id, &p2p).is_err());
    assert!(matches!(
        evaluate_registration(&square(), &square(), 0.0, &id),
        Err(Error::InvalidParameter { .. })
    ));
    // A poor result is data: a far-off guess converges to something, reported honestly.
    let far = Pose::translation(100.0, 0.0, 0.0);
    let r = icp(&src, &tgt, &far, &p2p).unwrap();
    assert_eq!(r.num_inliers, 0);
    assert_eq!(r.inlier_ratio, 0.0);
    assert!(!r.converged);
}

#[test]
fn features_and_fits_reject_bad_inputs() {
    let p = square();
    assert!(matches!(
        fit_rigid(&p, &p[..4], None),
        Err(Error::LengthMismatch { .. })
    ));
    assert!(matches!(
        fit_rigid(&p[..2], &p[..2], None),
        Err(Error::TooFew { .. })
    ));
    assert!(matches!(
        compute_normals(
            &p,
            &NormalConfig {
                radius: -1.0,
                ..Default::default()
            }
        ),
        Err(Error::InvalidParameter { .. })
    ));
    assert!(matches!(
        compute_fpfh(&PointCloud::new(p.clone()), &FpfhConfig::default()),
        Err(Error::MissingNormals { .. })
    ));
    assert!(matches!(
        FeatureView::new(&[1.0, 2.0, 3.0], 2),
        Err(Error::BadFeatureShape { .. })
    ));
    assert!(matches!(
        FeatureView::new(&[1.0, f32::NAN], 1),
        Err(Error::NonFinite { index: 1, .. })
    ));
    assert!(matches!(
        sample_weighted(&[1.0, f32::NAN], 1, 0),
        Err(Error::NonFinite { .. })
    ));
    let cloud = PointCloud::new(p);
    let cfg = FpfhRegistrationConfig {
        voxel_size: 0.0,
        ..Default::default()
    };
    assert!(matches!(
        register_fpfh(&cloud, &cloud, &cfg),
        Err(Error::InvalidParameter {
            name: "voxel_size",
            ..
        })
    ));
    assert!(SuccessCriterion::custom(-1.0, 1.0).is_err());
}

/// Correspondences that support no rigid motion give an error, never a pose reported as
/// converged with fewer inliers than the minimal sample it was fitted to: a 10 m right triangle
/// against a copy whose third vertex is lifted 3 m passes the EdgeLength checker (ratios ≥ 0.95)
/// with the distance checker off; the best rigid fit leaves residuals of 0.19, 0.08 and 0.27 m,
/// so at a 0.2 m threshold only two of the three correspondences it was fitted to agree.
#[test]
fn an_estimate_below_the_minimal_sample_is_an_error() {
    let p = vec![[0.0f32, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]];
    let mut q = p.clone();
    q[2][2] = 3.0;
    let c = [(0, 0), (1, 1), (2, 2)]
        .map(|(s, t)| Correspondence {
            source: s,
            target: t,
        })
        .to_vec();
    let cfg = RansacConfig {
        max_iterations: 1000,
        max_correspondence_distance: 0.2,
        distance_threshold: None,
        ..RansacConfig::fpfh_baseline()
    };
    match ransac_from_correspondences(&p, &q, &c, &cfg) {
        Err(Error::Unsupported {
            num_inliers: 2,
            need: 3,
            ..
        }) => {}
        other => panic!("expected Unsupported with 2 inliers, got {other:?}"),
    }
    // The same triangle unlifted registers (the check is not a blanket refusal).
    let r = ransac_from_correspondences(&p, &p, &c, &cfg).unwrap();
    assert_eq!(r.num_inliers, 3);
}

/// Points on one line leave the rotation about it free: every hypothesis is refused (the fit
/// reports the degeneracy) instead of an arbitrary rotation reported as converged.
#[test]
fn collinear_correspondences_give_no_pose() {
    let p: Vec<[f32; 3]> = (0..50).map(|i| [i as f32 * 0.37 - 9.0, 0.0, 0.0]).collect();
    let q: Vec<[f32; 3]> = p.iter().map(|a| [a[0] + 2.0, a[1], a[2]]).collect();
    let c: Vec<Correspondence> = (0..50)
        .map(|i| Correspondence {
            source: i,
            target: i,
        })
        .collect();
    let cfg = RansacConfig {
        max_iterations: 500,
        ..RansacConfig::fpfh_baseline()
    };
    let r = ransac_from_correspondences(&p, &q, &c, &cfg);
    assert!(matches!(r, Err(Error::NoValidHypothesis { .. })), "{r:?}");
}
