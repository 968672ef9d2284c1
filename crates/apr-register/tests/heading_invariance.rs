//! FPFH of a scan and of the same scan turned about its sensor agree point by point under the
//! default normal orientation (upward, walls facing the sensor), and do not under the
//! eigen-solver's sign: the guard for the heading invariance of the FPFH pipeline.

mod common;

use apr_cloud::Pose;
use apr_register::{FpfhConfig, NormalConfig, NormalOrientation, compute_normals_and_fpfh};
use common::*;
use nalgebra::Vector3;

/// Fraction of points whose FPFH rows differ by more than 1 % of the row's L1 mass (300).
fn disagreeing(points: &[[f32; 3]], yaw: f64, orientation: NormalOrientation) -> f64 {
    let normals = NormalConfig {
        orientation,
        ..NormalConfig::default()
    };
    let turn = Pose::new(Vector3::zeros(), Vector3::new(0.0, 0.0, yaw));
    let turned = moved(points, &turn);
    let (_, a) = compute_normals_and_fpfh(points, &normals, &FpfhConfig::default()).unwrap();
    let (_, b) = compute_normals_and_fpfh(&turned, &normals, &FpfhConfig::default()).unwrap();
    let bad = (0..points.len())
        .filter(|&i| {
            let l1: f32 = a
                .row(i)
                .iter()
                .zip(b.row(i))
                .map(|(x, y)| (x - y).abs())
                .sum();
            l1 > 3.0
        })
        .count();
    bad as f64 / points.len() as f64
}

#[test]
fn fpfh_of_a_turned_scan_agrees_with_the_default_orientation_only() {
    // A street with 2 cm of range noise: exactly planar patches would put FPFH's angles on
    // bin edges, where rounding alone moves them.
    let mut rng = rng(21);
    let mut scene = street_scene(&mut rng, 0.3);
    add_noise(&mut rng, &mut scene, 0.02);
    for yaw in [0.7, 2.0, -2.9] {
        let upward = disagreeing(&scene, yaw, NormalOrientation::UPWARD);
        // A few rows may move where a neighbour sits on a search radius or a normal is within
        // rounding of the 0.3 boundary.
        assert!(upward < 0.01, "yaw {yaw}: {:.2} % disagree", 100.0 * upward);
        let eigen = disagreeing(&scene, yaw, NormalOrientation::Unoriented);
        assert!(
            eigen > 0.05,
            "yaw {yaw}: the eigen-solver's sign should flip with the turn, {:.2} % disagree",
            100.0 * eigen
        );
    }
}
