//! Heading-turned pairs: every scan turned by its own random yaw about its sensor, the ground
//! truth adjusted, to measure how much a method's recall depends on the relative heading of
//! the two vehicles.
//!
//! Pairs distilled from one drive turn by at most a few tens of degrees between their frames;
//! two vehicles that meet at a crossing can face any way. [`Turned`] wraps any
//! [`PairSource`]: frame `f` of sequence `s` is rotated by `θ(s, f)` about the sensor's vertical
//! axis (`p' = R_z(θ)·p`), drawn uniformly from `[−180°, 180°)` by a stream derived from the
//! seed and `(s, f)`, so a frame shared by several pairs is turned the same way in each and the
//! turn does not depend on the list or the order. The ground truth becomes
//! `T' = R_z(θ₁)·T·R_z(θ₀)⁻¹`; its translation has the same length as `T`'s, so every pair
//! stays in its distance bin.

use std::sync::Arc;

use apr_cloud::{PointCloud, Pose};
use apr_data::Pair;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::RngExt;

use super::PairSource;
use crate::rng::{Purpose, stream};

/// A [`PairSource`] whose frames are turned by a seeded random heading each (module docs).
pub struct Turned<'a> {
    inner: &'a mut dyn PairSource,
    seed: u64,
}

impl std::fmt::Debug for Turned<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Turned").field("seed", &self.seed).finish()
    }
}

impl<'a> Turned<'a> {
    /// Turns every frame of `inner` by the heading [`heading_rad`] gives for `seed`.
    pub fn new(inner: &'a mut dyn PairSource, seed: u64) -> Turned<'a> {
        Turned { inner, seed }
    }
}

/// FNV-1a of a sequence name (stable across runs and platforms); also keys the evaluation's
/// per-pair streams.
pub(crate) fn name_hash(name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.as_bytes() {
        h = (h ^ *b as u64).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The heading by which frame `frame` of `sequence` is turned under `seed` \[rad\], uniform in
/// `[−π, π)`.
pub fn heading_rad(seed: u64, sequence: &str, frame: u64) -> f64 {
    let mut rng = stream(
        seed,
        Purpose::Evaluation,
        &[name_hash(sequence), frame, u64::MAX],
    );
    let u: f64 = rng.random();
    std::f64::consts::PI * (2.0 * u - 1.0)
}

/// The turn of a frame: a rotation by `heading` about the sensor's z axis.
pub fn heading_turn(heading: f64) -> Pose {
    Pose::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), heading),
    )
}

impl PairSource for Turned<'_> {
    fn ground_truth(&mut self, pair: &Pair) -> Result<Pose, String> {
        let t = self.inner.ground_truth(pair)?;
        let r0 = heading_turn(heading_rad(self.seed, &pair.sequence, pair.t0));
        let r1 = heading_turn(heading_rad(self.seed, &pair.sequence, pair.t1));
        Ok(r1 * t * r0.inverse())
    }

    fn frame(&mut self, sequence: &str, frame: u64) -> Result<Arc<PointCloud>, String> {
        let cloud = self.inner.frame(sequence, frame)?;
        let turn = heading_turn(heading_rad(self.seed, sequence, frame));
        Ok(Arc::new(cloud.transformed(&turn)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Two {
        truth: Pose,
        clouds: [PointCloud; 2],
    }

    impl PairSource for Two {
        fn ground_truth(&mut self, _pair: &Pair) -> Result<Pose, String> {
            Ok(self.truth)
        }
        fn frame(&mut self, _sequence: &str, frame: u64) -> Result<Arc<PointCloud>, String> {
            Ok(Arc::new(self.clouds[frame as usize].clone()))
        }
    }

    #[test]
    fn turned_frames_still_agree_with_the_adjusted_truth() {
        let truth = Pose::from_parts(
            Translation3::new(12.0, -3.0, 0.2),
            UnitQuaternion::from_euler_angles(0.01, -0.02, 0.4),
        );
        let source: Vec<[f32; 3]> = (0..50)
            .map(|i| {
                let f = i as f32;
                [f * 0.7 - 10.0, (f * 1.3).sin() * 8.0, (f * 0.1).cos()]
            })
            .collect();
        let target: Vec<[f32; 3]> = source
            .iter()
            .map(|p| apr_cloud::transform_point(p, &truth))
            .collect();
        let mut inner = Two {
            truth,
            clouds: [PointCloud::new(source), PointCloud::new(target)],
        };
        let pair = Pair {
            sequence: "05".into(),
            t0: 0,
            t1: 1,
        };
        let mut turned = Turned::new(&mut inner, 3);
        let t = turned.ground_truth(&pair).unwrap();
        let s = turned.frame("05", 0).unwrap();
        let g = turned.frame("05", 1).unwrap();
        // The frames were moved: neither is where it was.
        assert!((s.positions()[0][0] - (-10.0)).abs() > 1e-3 || s.positions()[0][1].abs() > 1e-3);
        // The adjusted truth still maps each source point onto its target point.
        for (a, b) in s.positions().iter().zip(g.positions()) {
            let m = apr_cloud::transform_point(a, &t);
            let d = apr_cloud::dist_sq(&m, b).sqrt();
            assert!(d < 1e-3, "{m:?} vs {b:?}: {d} m");
        }
        // The pair distance is kept.
        assert!((t.translation.vector.norm() - truth.translation.vector.norm()).abs() < 1e-9);
        // Sensors stay at the origin: the turn is about the sensor.
        let origin = apr_cloud::transform_point(&[0.0; 3], &heading_turn(1.0));
        assert_eq!(origin, [0.0; 3]);
    }

    #[test]
    fn headings_are_seeded_per_frame_and_spread_over_the_circle() {
        assert_eq!(heading_rad(0, "00", 5), heading_rad(0, "00", 5));
        assert_ne!(heading_rad(0, "00", 5), heading_rad(1, "00", 5));
        assert_ne!(heading_rad(0, "00", 5), heading_rad(0, "01", 5));
        let h: Vec<f64> = (0..2000).map(|f| heading_rad(7, "x", f)).collect();
        assert!(
            h.iter()
                .all(|&a| (-std::f64::consts::PI..std::f64::consts::PI).contains(&a))
        );
        // Every quarter of the circle gets about a quarter of the frames.
        for q in 0..4 {
            let lo = -std::f64::consts::PI + q as f64 * std::f64::consts::FRAC_PI_2;
            let n = h
                .iter()
                .filter(|&&a| a >= lo && a < lo + std::f64::consts::FRAC_PI_2)
                .count();
            assert!((400..600).contains(&n), "quarter {q}: {n}");
        }
    }
}
