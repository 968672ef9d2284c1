//! Training augmentation of FCGF_APR's KITTI loader (`lib/complement_data_loader.py`, with
//! FCGF's `sample_random_trans` and `Jitter`; docs/REFERENCES.md, the augmentation row), with
//! its unit bugs fixed by default and each reproducible behind a named option.
//!
//! Per pair, in this draw order from the pair's own ChaCha8 stream:
//! 1. for the source, then the target key frame: a rotation by `θ = range·(u − ½)` about the
//!    axis `a = (u₁, u₂, u₃) − ½` (normalised; [`RotationAxis::Vertical`]: `z`), and with
//!    [`AugmentationConfig::center`] the translation `−R·mean(key)` that centres the frame
//!    (`sample_random_trans`); it moves the key frame **and** its APC, and the ground truth
//!    becomes `T₁ · M · T₀⁻¹`;
//! 2. with probability `scale_probability`, one scale `s ~ U(min_scale, max_scale)` for the
//!    pair: both key frames, the ground-truth translation and the positive radius are scaled,
//!    and (fixed) so are the APCs;
//! 3. per key frame, with probability `jitter_probability`, Gaussian noise of standard
//!    deviation `jitter_std` added to the constant-one input features (FCGF's `Jitter`).
//!
//! The reference's quirks, and the options that reproduce them:
//! * quirk 2: `sample_random_trans` reads its range in degrees while FCGF_APR passes `2π`
//!   meaning radians, so its KITTI rotations are only ±3.14°. Here the range is
//!   [`AugmentationConfig::rotation_range_deg`] in degrees (default 360°, the intended `2π`);
//!   [`AugmentationConfig::rotation_range_in_radians_read_as_degrees`] reproduces the bug
//!   (360 → ±3.14°).
//! * quirk 3: FCGF_APR scales the key frames but not the APC, so the Chamfer target is in
//!   other units than the reconstruction; [`AugmentationConfig::scale_apc`] `= false`
//!   reproduces it. FCGF's own loader also leaves the ground-truth translation unscaled;
//!   [`AugmentationConfig::scale_translation`] `= false` reproduces that.

use apr_cloud::Pose;
use nalgebra::{Translation3, Unit, UnitQuaternion, Vector3};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The axis of the random rotation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RotationAxis {
    /// `(u₁, u₂, u₃) − ½`, normalised (the reference's `rand(3) − 0.5`).
    Random,
    /// The sensor's `z` axis (yaw only).
    Vertical,
}

/// Training augmentation; see the module docs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentationConfig {
    /// Augment training pairs at all.
    pub enabled: bool,
    /// Full width of the rotation-angle draw, `θ = range·(u − ½)` \[deg\]; 0 disables rotation.
    pub rotation_range_deg: f64,
    /// Axis of the rotation.
    pub rotation_axis: RotationAxis,
    /// Reproduce quirk 2: convert the range to radians and read that number as degrees
    /// (360 → ±3.14°, FCGF_APR's effective KITTI rotation).
    pub rotation_range_in_radians_read_as_degrees: bool,
    /// Centre each key frame (and its APC) on the key frame's mean after rotating
    /// (`t = −R·mean`, as `sample_random_trans`).
    pub center: bool,
    /// Probability that a pair is scaled \[1\].
    pub scale_probability: f64,
    /// Lower end of the scale draw \[1\].
    pub min_scale: f64,
    /// Upper end of the scale draw \[1\].
    pub max_scale: f64,
    /// Scale the APCs with their key frames (`false` reproduces FCGF_APR's quirk 3).
    pub scale_apc: bool,
    /// Scale the ground-truth translation with the clouds (`false` reproduces FCGF's KITTI
    /// loader and FCGF_APR's nuScenes loader).
    pub scale_translation: bool,
    /// Probability that a key frame's input features are jittered \[1\].
    pub jitter_probability: f64,
    /// Standard deviation of the feature jitter \[1\].
    pub jitter_std: f64,
}

impl Default for AugmentationConfig {
    /// FCGF_APR's KITTI training loader (`use_random_scale`, `Jitter`, the hard-coded
    /// `test_augmentation` rotation; docs/REFERENCES.md, the augmentation row) with quirks 2
    /// and 3 fixed.
    fn default() -> Self {
        AugmentationConfig {
            enabled: true,
            rotation_range_deg: 360.0,
            rotation_axis: RotationAxis::Random,
            rotation_range_in_radians_read_as_degrees: false,
            center: true,
            scale_probability: 0.95,
            min_scale: 0.8,
            max_scale: 1.2,
            scale_apc: true,
            scale_translation: true,
            jitter_probability: 0.95,
            jitter_std: 0.01,
        }
    }
}

impl AugmentationConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        let key = |f: &str| format!("data.augmentation.{f}");
        if !(self.rotation_range_deg.is_finite()
            && (0.0..=720.0).contains(&self.rotation_range_deg))
        {
            return Err(Error::config(
                key("rotation_range_deg"),
                self.rotation_range_deg,
                "must be in [0, 720] degrees",
            ));
        }
        for (f, p) in [
            ("scale_probability", self.scale_probability),
            ("jitter_probability", self.jitter_probability),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(Error::config(key(f), p, "must be a probability in [0, 1]"));
            }
        }
        if !(self.min_scale > 0.0 && self.max_scale >= self.min_scale && self.max_scale.is_finite())
        {
            return Err(Error::config(
                key("min_scale/max_scale"),
                format!("{}/{}", self.min_scale, self.max_scale),
                "need 0 < min_scale <= max_scale",
            ));
        }
        if !(self.jitter_std >= 0.0 && self.jitter_std.is_finite()) {
            return Err(Error::config(
                key("jitter_std"),
                self.jitter_std,
                "must be non-negative",
            ));
        }
        Ok(())
    }

    /// The half-width of the rotation-angle draw actually applied \[rad\].
    pub fn effective_half_range(&self) -> f64 {
        let full_deg = if self.rotation_range_in_radians_read_as_degrees {
            self.rotation_range_deg.to_radians()
        } else {
            self.rotation_range_deg
        };
        full_deg.to_radians() / 2.0
    }

    /// Draws the rigid transform of one key frame (module docs, step 1): `[R | −R·mean]`,
    /// or `[R | 0]` without centring.
    pub fn draw_rigid(&self, points: &[[f32; 3]], rng: &mut ChaCha8Rng) -> Pose {
        let axis = [
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
        ];
        let u: f64 = rng.random();
        let theta = 2.0 * self.effective_half_range() * (u - 0.5);
        let axis = match self.rotation_axis {
            RotationAxis::Random => Vector3::new(axis[0], axis[1], axis[2]),
            RotationAxis::Vertical => Vector3::z(),
        };
        let rotation = match Unit::try_new(axis, 1e-12) {
            Some(a) => UnitQuaternion::from_axis_angle(&a, theta),
            None => UnitQuaternion::identity(),
        };
        let t = if self.center && !points.is_empty() {
            let mut m = Vector3::zeros();
            for p in points {
                m += Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            }
            m /= points.len() as f64;
            -(rotation * m)
        } else {
            Vector3::zeros()
        };
        Pose::from_parts(Translation3::from(t), rotation)
    }

    /// Draws the pair's scale (module docs, step 2); 1 when the coin says no.
    pub fn draw_scale(&self, rng: &mut ChaCha8Rng) -> f64 {
        let coin: f64 = rng.random();
        let u: f64 = rng.random();
        if coin < self.scale_probability {
            self.min_scale + (self.max_scale - self.min_scale) * u
        } else {
            1.0
        }
    }

    /// The input features of `n` voxels: ones, jittered with the configured probability
    /// (module docs, step 3) when `rng` is given.
    pub fn input_features(&self, n: usize, rng: Option<&mut ChaCha8Rng>) -> Vec<f32> {
        let mut f = vec![1.0f32; n];
        if let Some(rng) = rng {
            let coin: f64 = rng.random();
            if coin < self.jitter_probability && self.jitter_std > 0.0 {
                for v in &mut f {
                    let z: f64 = rng.sample(StandardNormal);
                    *v += (self.jitter_std * z) as f32;
                }
            }
        }
        f
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn the_unit_bug_option_shrinks_the_rotation_to_the_references() {
        let fixed = AugmentationConfig::default();
        assert!((fixed.effective_half_range() - std::f64::consts::PI).abs() < 1e-12);
        let faithful = AugmentationConfig {
            rotation_range_in_radians_read_as_degrees: true,
            ..AugmentationConfig::default()
        };
        // 2π "degrees" → ±π degrees = ±3.14°.
        assert!((faithful.effective_half_range().to_degrees() - std::f64::consts::PI).abs() < 1e-9);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pts = [[10.0f32, 0.0, 0.0], [12.0, 2.0, 0.0]];
        let mut max_angle: f64 = 0.0;
        for _ in 0..200 {
            let t = faithful.draw_rigid(&pts, &mut rng);
            max_angle = max_angle.max(t.rotation.angle());
            // Centring: the mean of the moved points is the origin.
            let m = pts
                .iter()
                .map(|p| t * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
                .fold(Vector3::zeros(), |a, p| a + p.coords)
                / 2.0;
            assert!(m.norm() < 1e-9);
        }
        assert!(max_angle <= std::f64::consts::PI.to_radians() + 1e-12);
        assert!(max_angle > 0.9 * std::f64::consts::PI.to_radians());
        let mut big: f64 = 0.0;
        for _ in 0..200 {
            big = big.max(fixed.draw_rigid(&pts, &mut rng).rotation.angle());
        }
        assert!(big > 2.5, "the fixed range reaches large angles: {big}");
    }

    #[test]
    fn scale_and_jitter_follow_their_probabilities() {
        let c = AugmentationConfig::default();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let scales: Vec<f64> = (0..2000).map(|_| c.draw_scale(&mut rng)).collect();
        let unscaled = scales.iter().filter(|&&s| s == 1.0).count() as f64 / 2000.0;
        assert!((unscaled - 0.05).abs() < 0.02, "{unscaled}");
        assert!(scales.iter().all(|s| (0.8..=1.2).contains(s)));
        let f = c.input_features(10_000, Some(&mut ChaCha8Rng::seed_from_u64(1)));
        let mean = f.iter().map(|&v| v as f64).sum::<f64>() / 1e4;
        let sd = (f.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / 1e4).sqrt();
        assert!(
            (mean - 1.0).abs() < 1e-3 && (sd - 0.01).abs() < 1e-3,
            "{mean} {sd}"
        );
        assert_eq!(c.input_features(3, None), vec![1.0; 3]);
        let bad = AugmentationConfig {
            min_scale: 1.5,
            ..c.clone()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("min_scale")
        );
    }
}
