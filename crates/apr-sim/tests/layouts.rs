//! What `write_kitti_sequence` and `write_nuscenes_log` put on disk reads back as the crate
//! docs specify: the KITTI reader's `.bin`, `Tr⁻¹ · P · Tr` poses, times, labels; NumPy poses
//! and 0–255 intensities for the nuScenes-style layout.

mod common;

use apr_cloud::io::read_kitti_bin;
use apr_sim::kitti::{self, lidar_poses, read_calib_tr, read_labels, read_npy_poses, read_poses};
use apr_sim::output::{write_kitti_sequence, write_nuscenes_log};
use apr_sim::{Class, SimConfig, Simulation, unpack_label};

fn close(a: &apr_cloud::Pose, b: &apr_cloud::Pose, tol: f64) -> bool {
    let d = a.inverse() * b;
    d.translation.vector.norm() < tol && d.rotation.angle() < tol
}

#[test]
fn kitti_layout_reads_back_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let sim = Simulation::new(&common::light_config(), 5, 6).unwrap();
    let mut seen = Vec::new();
    let summary = write_kitti_sequence(dir.path(), 7, &sim, |i| seen.push(i)).unwrap();
    assert_eq!(seen, (0..6).collect::<Vec<_>>());
    let seq = dir.path().join("sequences/07");
    assert_eq!(summary.dir, seq);
    assert_eq!(summary.num_frames, 6);

    // Poses: camera frame, first = identity, LiDAR poses recovered as for real KITTI.
    let cam = read_poses(&seq.join("poses.txt")).unwrap();
    let tr = read_calib_tr(&seq.join("calib.txt")).unwrap();
    assert_eq!(cam.len(), 6);
    assert!(close(&cam[0], &apr_cloud::Pose::identity(), 1e-12));
    let lidar = lidar_poses(&cam, &tr);
    let first_inv = sim.lidar_poses()[0].inverse();
    for (got, want) in lidar.iter().zip(sim.lidar_poses()) {
        assert!(close(got, &(first_inv * want), 1e-9), "{got} vs {want}");
    }
    let official = read_poses(&dir.path().join("poses/07.txt")).unwrap();
    assert_eq!(official.len(), 6);
    let times = kitti::read_times(&seq.join("times.txt")).unwrap();
    assert_eq!(times, vec![0.0, 0.1, 0.2, 0.3, 0.4, 0.5]);

    // Clouds and labels: the scans, in order, with one label per point.
    let mut total = 0;
    for i in 0..6 {
        let cloud = read_kitti_bin(&seq.join(format!("velodyne/{i:06}.bin"))).unwrap();
        let labels = read_labels(&seq.join(format!("labels/{i:06}.label"))).unwrap();
        let scan = sim.scan(i).unwrap();
        assert_eq!(cloud.positions(), scan.cloud.positions());
        assert_eq!(cloud.intensity(), scan.cloud.intensity());
        assert_eq!(labels.as_slice(), scan.cloud.labels().unwrap());
        assert!(cloud.len() > 15_000, "frame {i}: {} points", cloud.len());
        for &l in &labels {
            let (class, instance) = unpack_label(l);
            let class = Class::from_id(class).unwrap();
            assert!(instance == 0 || matches!(class, Class::Car | Class::MovingCar));
        }
        let i_max = cloud
            .intensity()
            .unwrap()
            .iter()
            .copied()
            .fold(0.0, f32::max);
        assert!(
            i_max <= 1.0 && i_max > 0.3,
            "KITTI reflectance in [0, 1]: {i_max}"
        );
        total += cloud.len();
    }
    assert_eq!(summary.num_points, total);
    let meta = std::fs::read_to_string(seq.join("sim.toml")).unwrap();
    assert!(
        meta.contains("seed = 5") && meta.contains("[config.sensor]"),
        "{meta}"
    );
}

#[test]
fn nuscenes_layout_has_npy_poses_and_byte_intensities() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = SimConfig::hdl32e();
    cfg.world = common::light_config().world;
    let sim = Simulation::new(&cfg, 2, 3).unwrap();
    let summary = write_nuscenes_log(dir.path(), "train", "synth-0000", &sim, |_| {}).unwrap();
    let log = dir.path().join("train/sequences/synth-0000");
    assert_eq!(summary.dir, log);
    let poses = read_npy_poses(&log.join("poses.npy")).unwrap();
    assert_eq!(poses.len(), 3);
    for (got, want) in poses.iter().zip(sim.lidar_poses()) {
        assert!(close(got, want, 1e-9));
    }
    // 2 Hz keyframes: 0.5 s apart, so the car moves up to 7.5 m between frames.
    let times = kitti::read_times(&log.join("times.txt")).unwrap();
    assert_eq!(times, vec![0.0, 0.5, 1.0]);
    let cloud = read_kitti_bin(&log.join("velodyne/000001.bin")).unwrap();
    assert!(
        cloud.len() > 20_000 && cloud.len() <= 32 * 1080,
        "{}",
        cloud.len()
    );
    let int = cloud.intensity().unwrap();
    assert!(
        int.iter()
            .all(|&v| (0.0..=255.0).contains(&v) && v.fract() == 0.0)
    );
    assert!(int.iter().any(|&v| v > 60.0));
    assert!(
        write_nuscenes_log(dir.path(), "../up", "x", &sim, |_| {}).is_err(),
        "a split that leaves the root is rejected"
    );
}

#[test]
fn a_frame_subset_writes_the_same_scans_and_every_pose() {
    let full = tempfile::tempdir().unwrap();
    let part = tempfile::tempdir().unwrap();
    let sim = Simulation::new(&common::light_config(), 9, 6).unwrap();
    write_kitti_sequence(full.path(), 2, &sim, |_| {}).unwrap();
    let mut seen = Vec::new();
    let summary =
        apr_sim::output::write_kitti_frames(part.path(), 2, &sim, &[4, 1, 4], |i| seen.push(i))
            .unwrap();
    assert_eq!(seen, vec![1, 4]);
    assert_eq!(summary.num_frames, 2);
    let (f, p) = (
        full.path().join("sequences/02"),
        part.path().join("sequences/02"),
    );
    for file in ["poses.txt", "calib.txt", "times.txt", "sim.toml"] {
        assert_eq!(
            std::fs::read(f.join(file)).unwrap(),
            std::fs::read(p.join(file)).unwrap(),
            "{file}"
        );
    }
    for i in 0..6 {
        let name = format!("velodyne/{i:06}.bin");
        if i == 1 || i == 4 {
            assert_eq!(
                std::fs::read(f.join(&name)).unwrap(),
                std::fs::read(p.join(&name)).unwrap()
            );
        } else {
            assert!(!p.join(&name).exists(), "{name}");
        }
    }
    let e = apr_sim::output::write_kitti_frames(part.path(), 2, &sim, &[6], |_| {}).unwrap_err();
    assert!(e.to_string().contains('6'), "{e}");
}
