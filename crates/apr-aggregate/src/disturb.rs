//! The robustness study's pose disturbance (paper §5, "Robustness Analysis", and Table 4, "N_disturb").
//!
//! N of the 2ψ non-key frames get a random rotation composed on the right of their pose,
//! `world_from_frame · R`, i.e. a rotation about the frame's own LiDAR origin, before they are
//! aligned into the key frame. This simulates APG failing to align some frames. The reference
//! code (FCGF_APR's `mutate_neighbour_percentage`, docs/REFERENCES.md) does the same with Euler
//! angles; see [`Disturbance`].
//!
//! The stream is ChaCha8 seeded with the configured seed, on the stream numbered by the key
//! frame's index, so every key frame draws its own disturbance and the result does not depend
//! on the order in which APCs are built.

use nalgebra::{Rotation3, Unit, UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{Disturbance, Pose};

/// The disturbance drawn for one key frame.
#[derive(Debug, Clone, PartialEq)]
pub struct DisturbanceDraw {
    /// Positions (into the 2ψ non-key frames) that are disturbed, ascending.
    pub disturbed: Vec<usize>,
    /// The rotation of each disturbed position, in the order of `disturbed`.
    pub rotations: Vec<UnitQuaternion<f64>>,
}

/// Draws which of `num_frames` non-key frames are disturbed and by which rotation.
///
/// `num_disturbed` must not exceed `num_frames` (checked by
/// [`crate::AggregateConfig::validate`]); larger values are clamped.
pub fn draw_disturbance(
    num_frames: usize,
    num_disturbed: usize,
    kind: Disturbance,
    seed: u64,
    key_index: usize,
) -> DisturbanceDraw {
    let num = num_disturbed.min(num_frames);
    if num == 0 {
        return DisturbanceDraw {
            disturbed: Vec::new(),
            rotations: Vec::new(),
        };
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(key_index as u64);
    // Partial Fisher–Yates: the first `num` entries are a uniform subset.
    let mut idx: Vec<usize> = (0..num_frames).collect();
    for i in 0..num {
        let j = rng.random_range(i..num_frames);
        idx.swap(i, j);
    }
    let mut disturbed = idx[..num].to_vec();
    disturbed.sort_unstable();
    let rotations = disturbed
        .iter()
        .map(|_| random_rotation(&mut rng, kind))
        .collect();
    DisturbanceDraw {
        disturbed,
        rotations,
    }
}

fn random_rotation(rng: &mut ChaCha8Rng, kind: Disturbance) -> UnitQuaternion<f64> {
    use std::f64::consts::PI;
    match kind {
        Disturbance::AxisAngle => {
            // A uniform axis: normalise a 3-D standard normal (Box–Muller), rejecting the
            // (measure-zero) near-zero vector.
            let axis = loop {
                let v = Vector3::from_fn(|_, _| standard_normal(rng));
                if v.norm() > 1e-9 {
                    break Unit::new_normalize(v);
                }
            };
            let theta = rng.random_range(-PI..=PI);
            UnitQuaternion::from_axis_angle(&axis, theta)
        }
        Disturbance::EulerZyx => {
            let yaw = rng.random_range(-PI..PI);
            let pitch = rng.random_range(-PI..PI);
            let roll = rng.random_range(-PI..PI);
            let r = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
                * Rotation3::from_axis_angle(&Vector3::y_axis(), pitch)
                * Rotation3::from_axis_angle(&Vector3::x_axis(), roll);
            UnitQuaternion::from_rotation_matrix(&r)
        }
    }
}

fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller; u1 in (0, 1] so the logarithm is finite.
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// `world_from_frame` with `rotation` composed about the frame's own origin.
pub fn disturb_pose(world_from_frame: &Pose, rotation: &UnitQuaternion<f64>) -> Pose {
    world_from_frame * Pose::from_parts(nalgebra::Translation3::identity(), *rotation)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exactly_n_distinct_frames_are_drawn() {
        for n in 0..=6 {
            let d = draw_disturbance(6, n, Disturbance::AxisAngle, 7, 150);
            assert_eq!(d.disturbed.len(), n);
            assert_eq!(d.rotations.len(), n);
            let mut u = d.disturbed.clone();
            u.dedup();
            assert_eq!(u.len(), n);
            assert!(d.disturbed.iter().all(|&i| i < 6));
            for r in &d.rotations {
                assert!(r.angle() > 1e-6, "a disturbance must rotate");
            }
        }
    }

    #[test]
    fn draws_are_reproducible_and_differ_by_key_frame() {
        let a = draw_disturbance(6, 3, Disturbance::EulerZyx, 1, 10);
        let b = draw_disturbance(6, 3, Disturbance::EulerZyx, 1, 10);
        let c = draw_disturbance(6, 3, Disturbance::EulerZyx, 1, 11);
        assert_eq!(a, b);
        assert_ne!(a.rotations, c.rotations);
    }

    #[test]
    fn angles_cover_the_range() {
        // Over many key frames the axis-angle draw reaches large angles in both halves.
        let mut max_angle: f64 = 0.0;
        let mut axes_z_sign = [0usize; 2];
        for k in 0..400 {
            let d = draw_disturbance(1, 1, Disturbance::AxisAngle, 3, k);
            let r = d.rotations[0];
            max_angle = max_angle.max(r.angle());
            if let Some(ax) = r.axis() {
                axes_z_sign[(ax.z > 0.0) as usize] += 1;
            }
        }
        assert!(max_angle > 3.0, "max angle {max_angle}");
        assert!(
            axes_z_sign[0] > 120 && axes_z_sign[1] > 120,
            "{axes_z_sign:?}"
        );
    }

    #[test]
    fn disturbance_rotates_about_the_frame_origin() {
        let pose = Pose::translation(10.0, 0.0, 0.0);
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1.0);
        let p = disturb_pose(&pose, &rot);
        // The LiDAR centre does not move; directions do.
        assert!((p.translation.vector - pose.translation.vector).norm() < 1e-12);
        assert!((p.rotation.angle() - 1.0).abs() < 1e-12);
    }
}
