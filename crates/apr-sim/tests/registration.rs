//! Two simulated frames about 10 m apart register with apr-register's FPFH + RANSAC to
//! within 5° and 2 m of the simulator's ground-truth relative pose (the light test sensor and
//! town of `common`, 0.5 m voxels so that it stays fast in the test profile).

mod common;

use apr_register::{
    Estimator, FpfhConfig, FpfhRegistrationConfig, NormalConfig, RansacConfig, pose_error,
    register_fpfh,
};
use apr_sim::Simulation;

#[test]
fn frames_ten_metres_apart_register_with_fpfh_ransac() {
    let sim = Simulation::new(&common::light_config(), 5, 40).unwrap();
    let poses = sim.lidar_poses();
    // The first frame at least 10 m (of straight-line distance) from frame 0.
    let target = 0;
    let source = (1..poses.len())
        .find(|&j| (poses[j].translation.vector - poses[target].translation.vector).norm() >= 10.0)
        .expect("the ego car drives 10 m within 40 frames (4 s)");
    // target_from_source = (world_from_target)⁻¹ · world_from_source.
    let truth = poses[target].inverse() * poses[source];
    let d = truth.translation.vector.norm();
    assert!(
        (10.0..12.0).contains(&d),
        "frames {target} and {source} are {d} m apart"
    );

    let voxel = 0.5f32;
    let cfg = FpfhRegistrationConfig {
        voxel_size: voxel,
        normals: NormalConfig {
            radius: 2.0 * voxel,
            ..NormalConfig::default()
        },
        fpfh: FpfhConfig {
            radius: 5.0 * voxel,
            ..FpfhConfig::default()
        },
        estimator: Estimator::Ransac(RansacConfig {
            max_correspondence_distance: 2.0 * f64::from(voxel),
            distance_threshold: Some(2.0 * f64::from(voxel)),
            ..RansacConfig::fpfh_baseline()
        }),
        icp: None,
        ..FpfhRegistrationConfig::default()
    };
    let src = sim.scan(source).unwrap().cloud;
    let tgt = sim.scan(target).unwrap().cloud;
    let out = register_fpfh(&src, &tgt, &cfg).unwrap();
    let e = pose_error(&out.global.target_from_source, &truth);
    println!(
        "frames {source} → {target} ({d:.1} m, {} / {} points after {voxel} m voxels): {e:?}",
        out.source.len(),
        out.target.len()
    );
    assert!(e.rre_deg < 5.0 && e.rte_m < 2.0, "{e:?} ({})", out.global);
    // Registering the frame with itself moved by the wrong pose would fail: the estimate is
    // not the identity.
    let identity = pose_error(&apr_cloud::Pose::identity(), &truth);
    assert!(identity.rte_m > 9.0, "{identity:?}");
}
