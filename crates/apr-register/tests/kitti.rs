//! Real KITTI: frames 10 (source) and 0 (target) of sequence 00 registered by FPFH + RANSAC +
//! ICP must pass the strict criterion (0.5°, 0.3 m). Ground truth from SemanticKITTI
//! `poses.txt` and `calib.txt` (`T_world_velo = Tr⁻¹ · P · Tr`), parsed here. Skips with a
//! message when `../shared/data/kitti-00` is absent.

use std::path::{Path, PathBuf};

use apr_cloud::{Pose, pose_from_rows};
use apr_register::{FpfhRegistrationConfig, SuccessCriterion, pose_error, register_fpfh};

fn data_dir() -> PathBuf {
    Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/data/kitti-00/sequences/00"
    ))
    .to_path_buf()
}

fn rows_of(numbers: &[f64]) -> [[f64; 4]; 3] {
    std::array::from_fn(|r| std::array::from_fn(|c| numbers[4 * r + c]))
}

fn numbers(line: &str) -> Vec<f64> {
    line.split_whitespace()
        .map(|v| v.parse().expect("a number"))
        .collect()
}

/// `T_world_velo(i)` of every frame.
fn lidar_poses(dir: &Path) -> Vec<Pose> {
    let calib = std::fs::read_to_string(dir.join("calib.txt")).expect("calib.txt");
    let tr_line = calib
        .lines()
        .find_map(|l| l.strip_prefix("Tr:"))
        .expect("a Tr line");
    let tr = pose_from_rows(&rows_of(&numbers(tr_line)));
    let poses = std::fs::read_to_string(dir.join("poses.txt")).expect("poses.txt");
    poses
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| tr.inverse() * pose_from_rows(&rows_of(&numbers(l))) * tr)
        .collect()
}

#[test]
fn fpfh_ransac_icp_passes_the_strict_criterion_on_frames_0_and_10() {
    let dir = data_dir();
    if !dir.join("velodyne/000010.bin").is_file() {
        println!(
            "SKIPPED: {} not found (real KITTI frames live in ../shared/data)",
            dir.display()
        );
        return;
    }
    let poses = lidar_poses(&dir);
    let truth = poses[0].inverse() * poses[10];
    // The pair is about 8 m apart.
    assert!(truth.translation.vector.norm() > 5.0);
    let source = apr_cloud::io::read_kitti_bin(&dir.join("velodyne/000010.bin")).unwrap();
    let target = apr_cloud::io::read_kitti_bin(&dir.join("velodyne/000000.bin")).unwrap();
    let out = register_fpfh(&source, &target, &FpfhRegistrationConfig::default()).unwrap();
    let e_ransac = pose_error(&out.global.target_from_source, &truth);
    let e = pose_error(&out.registration.target_from_source, &truth);
    println!("RANSAC {e_ransac:?} ({}), final {e:?}", out.global);
    assert!(
        SuccessCriterion::LOOSE.accepts(&e_ransac),
        "RANSAC {e_ransac:?}"
    );
    assert!(SuccessCriterion::STRICT.accepts(&e), "final {e:?}");
    let icp = out.icp.expect("ICP ran");
    assert!(icp.inlier_ratio > 0.5 && icp.num_iterations >= 1);
    // Same seed, same answer.
    let again = register_fpfh(&source, &target, &FpfhRegistrationConfig::default()).unwrap();
    assert_eq!(again.registration, out.registration);
}
