//! Registration of the committed fixture pair (two synthetic HDL-64E scans 5.4 m apart, 7 638
//! and 7 995 points; `tests/fixtures/synth-05-51-55/README.md`), on every machine: the path
//! `apr register` takes (apr-model's FPFH method → apr-register), and apr-register alone.

use apr_model::eval::{EvalConfig, EvalMethod, register_pair};
use apr_register::{
    Estimator, EstimatorKind, FpfhRegistrationConfig, GraphConfig, PoseError, SuccessCriterion,
    fpfh_voxel_for, pose_error, register_fpfh,
};
use apr_tests::fixture_pair;

/// FPFH at the voxel `apr register` picks for these scans, then `kind`.
fn through_apr_model(kind: EstimatorKind, swap: bool) -> PoseError {
    let (s, t, gt) = fixture_pair();
    let (s, t, gt) = if swap {
        (t, s, gt.inverse())
    } else {
        (s, t, gt)
    };
    let v = fpfh_voxel_for(s.len());
    assert_eq!(v, 0.6, "about 7 600 points get the sparse-scan voxel");
    let mut cfg = EvalConfig {
        estimators: vec![kind],
        ..EvalConfig::default()
    };
    cfg.scale_fpfh_estimators(v);
    let (ds, dt, r) = register_pair(&EvalMethod::fpfh_at(v), &s, &t, &cfg).unwrap();
    assert!(
        ds.points.len() < s.len() && dt.points.len() < t.len(),
        "voxelized"
    );
    assert_eq!(ds.dim, 33, "FPFH");
    pose_error(&r.estimate, &gt)
}

#[test]
fn the_graph_estimator_registers_the_fixture_under_the_strict_criterion() {
    let e = through_apr_model(EstimatorKind::Graph, false);
    assert!(SuccessCriterion::STRICT.accepts(&e), "{e:?}");
}

#[test]
fn ransac_registers_the_fixture_under_the_normal_criterion() {
    let e = through_apr_model(EstimatorKind::Ransac, false);
    assert!(SuccessCriterion::NORMAL.accepts(&e), "{e:?}");
}

#[test]
fn the_reversed_pair_gives_the_inverse_transform() {
    let e = through_apr_model(EstimatorKind::Graph, true);
    assert!(SuccessCriterion::STRICT.accepts(&e), "{e:?}");
}

/// apr-register on its own (what a user who takes only the registration crate runs): FPFH on
/// 0.6 m centroid voxels with radii and graph thresholds scaled to it, then point-to-plane ICP.
#[test]
fn apr_register_alone_registers_the_fixture_strictly() {
    let (s, t, gt) = fixture_pair();
    let v = 0.6f32;
    let mut cfg = FpfhRegistrationConfig {
        voxel_size: v,
        ..FpfhRegistrationConfig::default()
    };
    cfg.normals.radius = 2.0 * v;
    cfg.fpfh.radius = 5.0 * v;
    cfg.estimator = Estimator::Graph(GraphConfig {
        inlier_threshold: 2.0 * f64::from(v),
        compatibility_threshold: 4.0 * f64::from(v),
        nms_radius: 2.0 * f64::from(v),
        ..GraphConfig::fpfh()
    });
    let r = register_fpfh(&s, &t, &cfg).unwrap();
    let global = pose_error(&r.global.target_from_source, &gt);
    assert!(SuccessCriterion::NORMAL.accepts(&global), "{global:?}");
    let refined = pose_error(&r.registration.target_from_source, &gt);
    assert!(r.icp.is_some());
    assert!(SuccessCriterion::STRICT.accepts(&refined), "{refined:?}");
}
