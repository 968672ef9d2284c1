//! Ground-truth poses are consistent with the geometry: points read from the written files and
//! put into the world frame through `Tr⁻¹ · P · Tr` lie on the town's surfaces within the range
//! noise, and the points of a static object seen from two frames 10 frames apart agree.

mod common;

use apr_cloud::io::read_kitti_bin;
use apr_cloud::{KdTree, Pose, transform_points};
use apr_sim::kitti::{lidar_poses, read_calib_tr, read_labels, read_poses};
use apr_sim::output::write_kitti_sequence;
use apr_sim::{Class, Simulation, unpack_label};
use nalgebra::{Matrix3, Point3, Translation3, Vector3};

/// Frame `i`'s points of classes that reflect from their surface (not vegetation), in
/// frame 0's LiDAR coordinates through the poses on disk.
fn frame_in_first(seq: &std::path::Path, i: usize) -> (Vec<[f32; 3]>, Vec<u16>) {
    let cam = read_poses(&seq.join("poses.txt")).unwrap();
    let tr = read_calib_tr(&seq.join("calib.txt")).unwrap();
    let first_from_i = lidar_poses(&cam, &tr)[i];
    let cloud = read_kitti_bin(&seq.join(format!("velodyne/{i:06}.bin"))).unwrap();
    let labels = read_labels(&seq.join(format!("labels/{i:06}.label"))).unwrap();
    let mut pts = Vec::new();
    let mut cls = Vec::new();
    for (p, l) in cloud.positions().iter().zip(labels) {
        let (c, _) = unpack_label(l);
        if c != Class::Vegetation.id() {
            pts.push(*p);
            cls.push(c);
        }
    }
    transform_points(&mut pts, &first_from_i);
    (pts, cls)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[test]
fn points_lie_on_the_surfaces_and_static_objects_agree_between_frames() {
    let dir = tempfile::tempdir().unwrap();
    let sim = Simulation::new(&common::light_config(), 9, 11).unwrap();
    write_kitti_sequence(dir.path(), 0, &sim, |_| {}).unwrap();
    let seq = dir.path().join("sequences/00");
    let world_from_first = sim.lidar_poses()[0];
    let sigma = sim.config().sensor.range_noise_std;

    // 1. On the surfaces: distance to the nearest primitive or the ground.
    let surface_residuals = |first_from_world_shift: &Pose, i: usize| {
        let (pts, _) = frame_in_first(&seq, i);
        pts.iter()
            .step_by(7)
            .map(|p| {
                let q = first_from_world_shift
                    * world_from_first
                    * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                sim.world().surface_distance([q.x, q.y, q.z])
            })
            .collect::<Vec<f64>>()
    };
    for i in [0, 10] {
        let d = surface_residuals(&Pose::identity(), i);
        let within = d.iter().filter(|&&x| x < 4.0 * sigma + 0.01).count() as f64 / d.len() as f64;
        assert!(
            within > 0.99,
            "frame {i}: only {within:.4} of points on a surface"
        );
        assert!(median(d) < 1.5 * sigma, "frame {i}");
    }
    // The check can fail: 15 cm off, the points leave the surfaces.
    let shifted = Pose::from_parts(Translation3::new(0.15, 0.0, 0.1), Default::default());
    assert!(median(surface_residuals(&shifted, 10)) > 0.05);

    // 2. Between frames: frame 10's building points against the planes of frame 0's.
    let (p0, c0) = frame_in_first(&seq, 0);
    let (p10, c10) = frame_in_first(&seq, 10);
    let pick = |p: &[[f32; 3]], c: &[u16]| -> Vec<[f32; 3]> {
        p.iter()
            .zip(c)
            .filter(|(_, c)| **c == Class::Building.id())
            .map(|(p, _)| *p)
            .collect()
    };
    let (b0, b10) = (pick(&p0, &c0), pick(&p10, &c10));
    assert!(
        b0.len() > 1000 && b10.len() > 1000,
        "{} {}",
        b0.len(),
        b10.len()
    );
    let moved = (sim.lidar_poses()[0].inverse() * sim.lidar_poses()[10])
        .translation
        .vector
        .norm();
    assert!(
        moved > 3.0,
        "the car must move between the frames ({moved} m)"
    );
    let tree = KdTree::new(&b0).unwrap();
    let plane_residuals = |pts: &[[f32; 3]]| {
        let mut out = Vec::new();
        for q in pts {
            let nn = tree.knn(q, 10);
            if nn.len() < 10 || nn[9].distance_sq > 0.5 * 0.5 {
                continue;
            }
            let ps: Vec<Vector3<f64>> = nn
                .iter()
                .map(|n| b0[n.index as usize].map(f64::from).into())
                .collect();
            let c = ps.iter().sum::<Vector3<f64>>() / ps.len() as f64;
            let cov = ps
                .iter()
                .fold(Matrix3::zeros(), |m, p| m + (p - c) * (p - c).transpose());
            let eig = cov.symmetric_eigen();
            let k = eig.eigenvalues.imin();
            let n = eig.eigenvectors.column(k).into_owned();
            let q: Vector3<f64> = q.map(f64::from).into();
            out.push((q - c).dot(&n).abs());
        }
        out
    };
    let good = plane_residuals(&b10);
    assert!(good.len() > 300, "{} overlapping facade points", good.len());
    let m = median(good);
    assert!(m < 1.5 * sigma, "facades disagree by {m} m between frames");
    // A 0.5° yaw error makes them disagree.
    let yaw = Pose::rotation(Vector3::new(0.0, 0.0, 0.5f64.to_radians()));
    let mut wrong = b10.clone();
    transform_points(&mut wrong, &yaw);
    let bad = median(plane_residuals(&wrong));
    assert!(bad > 3.0 * m && bad > 0.04, "{bad} vs {m}");
}
