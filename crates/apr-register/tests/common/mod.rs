//! Helpers shared by the integration tests (seeded scenes and motions).
#![allow(dead_code)]

use apr_cloud::Pose;
use nalgebra::Vector3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// A random rigid motion: any yaw, roll/pitch up to ±0.3 rad, translation up to ±15 m.
pub fn random_motion(rng: &mut ChaCha8Rng) -> Pose {
    Pose::new(
        Vector3::new(
            rng.random_range(-15.0..15.0),
            rng.random_range(-15.0..15.0),
            rng.random_range(-2.0..2.0),
        ),
        Vector3::new(
            rng.random_range(-0.3..0.3),
            rng.random_range(-0.3..0.3),
            rng.random_range(-3.1..3.1),
        ),
    )
}

pub fn random_points(rng: &mut ChaCha8Rng, n: usize) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| {
            [
                rng.random_range(-20.0..20.0),
                rng.random_range(-20.0..20.0),
                rng.random_range(-3.0..3.0),
            ]
        })
        .collect()
}

pub fn moved(points: &[[f32; 3]], pose: &Pose) -> Vec<[f32; 3]> {
    let mut out = points.to_vec();
    apr_cloud::transform_points(&mut out, pose);
    out
}

/// Gaussian-ish noise (sum of uniforms) of standard deviation `sigma` \[m\] on every coordinate.
pub fn add_noise(rng: &mut ChaCha8Rng, points: &mut [[f32; 3]], sigma: f32) {
    for p in points {
        for c in p.iter_mut() {
            let u: f32 = (0..4).map(|_| rng.random_range(-1.0f32..1.0)).sum();
            *c += u * sigma * (3.0f32 / 4.0).sqrt();
        }
    }
}

/// A street-like scene seen from a sensor at the origin: ground, two building fronts, boxes
/// and poles, sampled uniformly at random with about one point per `step²` of surface (no
/// lattice, which would give ICP aliased local minima).
pub fn street_scene(rng: &mut ChaCha8Rng, step: f32) -> Vec<[f32; 3]> {
    let mut pts = Vec::new();
    let density = 1.0 / (step * step);
    // `n` points uniform on the rectangle `origin + u·a + v·b`, u, v in [0, 1].
    let mut patch = |rng: &mut ChaCha8Rng, origin: [f32; 3], a: [f32; 3], b: [f32; 3]| {
        let area = {
            let c = [
                a[1] * b[2] - a[2] * b[1],
                a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0],
            ];
            (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt()
        };
        let n = (area * density) as usize;
        for _ in 0..n {
            let (u, v): (f32, f32) = (rng.random_range(0.0..1.0), rng.random_range(0.0..1.0));
            pts.push(std::array::from_fn(|k| origin[k] + u * a[k] + v * b[k]));
        }
    };
    patch(rng, [-25.0, -8.0, -1.7], [50.0, 0.0, 0.5], [0.0, 16.0, 0.0]);
    // Building fronts with recesses (different depths along x) so the street is not x-invariant.
    for k in 0..10 {
        let x0 = -25.0 + 5.0 * k as f32;
        let depth = [0.0f32, 0.8, 0.3, 1.5, 0.0, 0.6, 1.1, 0.2, 0.9, 0.4][k];
        patch(
            rng,
            [x0, 8.0 + depth, -1.7],
            [5.0, 0.0, 0.0],
            [0.0, 0.0, 7.7],
        );
        patch(
            rng,
            [x0, -8.0 - depth * 0.7, -1.7],
            [5.0, 0.0, 0.0],
            [0.0, 0.0, 7.7],
        );
    }
    for _ in 0..12 {
        let (cx, cy): (f32, f32) = (rng.random_range(-20.0..20.0), rng.random_range(-6.0..6.0));
        let (w, h): (f32, f32) = (rng.random_range(0.5..2.5), rng.random_range(0.5..2.0));
        let z = -1.7;
        patch(rng, [cx - w, cy - w, z], [2.0 * w, 0.0, 0.0], [0.0, 0.0, h]);
        patch(rng, [cx - w, cy + w, z], [2.0 * w, 0.0, 0.0], [0.0, 0.0, h]);
        patch(rng, [cx - w, cy - w, z], [0.0, 2.0 * w, 0.0], [0.0, 0.0, h]);
        patch(rng, [cx + w, cy - w, z], [0.0, 2.0 * w, 0.0], [0.0, 0.0, h]);
        patch(
            rng,
            [cx - w, cy - w, z + h],
            [2.0 * w, 0.0, 0.0],
            [0.0, 2.0 * w, 0.0],
        );
    }
    pts
}
