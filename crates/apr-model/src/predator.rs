//! Predator in an experiment (`model.method = "predator"` or `"predator_apr"`): the `[predator]`
//! settings of the config (losses, the matchability switch, the augmentation, the neighbour
//! calibration, the sampling at inference) and the preprocessing training and inference share
//! (Predator `datasets/kitti.py`, `datasets/dataloader.py`, `lib/trainer.py`, `lib/tester.py`;
//! Predator_APR; docs/REFERENCES.md, the Predator rows).
//!
//! A scan becomes the network's layer-0 points by [`layer0_points`]: the range cut of
//! `data.max_range`, then Open3D's `voxel_down_sample` at `model.predator.first_subsampling`
//! (the voxel **centroids**). The pair's two point sets are stacked (source first) into the
//! input pyramid of `apr_sparse::kpconv::build_pyramid`, whose neighbour lists are cut to the
//! limits calibrated on the training pairs ([`CalibrationConfig`]); the checkpoint carries
//! those limits, so inference runs the network it was trained as.
//!
//! Training (apr-train) computes the correspondences (`‖T·s_i − t_j‖ < overlap_radius`) and
//! every loss on the **raw** layer-0 points; only the network's input is augmented
//! ([`PredatorAugmentation`]): uniform noise, a random rotation of one of the two clouds,
//! one scale for both and a shift per cloud.

use apr_cloud::PointCloud;
use apr_decoder::CircleConfig;
use apr_sparse::kpconv::NeighborCalibration;
use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use crate::preprocess::range_cut;
use crate::{Error, Result};

/// Where Predator+APR's decoder reconstructs the aggregated point cloud.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DecoderFrame {
    /// In the network's input frame: the APC goes through the source's (or target's)
    /// augmentation, and the offsets are added to the augmented layer-0 points, so the decoder
    /// predicts geometry in the frame its features saw.
    Input,
    /// In the raw, non-augmented frame (Predator_APR: the offsets are added to `src_pcd_raw`
    /// and compared with the raw APC while the features come from the rotated, scaled and
    /// shifted input; method-spec §5.6).
    Raw,
}

/// How Predator's augmentation rotates one cloud of a pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PredatorRotation {
    /// Euler `zyx` angles, each uniform in `[0, 2π)` (the reference: any orientation).
    Full,
    /// A turn about the vertical by an angle uniform in `±yaw_range_deg / 2` (the CPU recipe's
    /// choice for same-drive pairs, as the FCGF presets).
    Yaw,
    /// No rotation.
    None,
}

/// Predator's training augmentation (`datasets/kitti.py`, train only, network input only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PredatorAugmentation {
    /// Augment training pairs at all.
    pub enabled: bool,
    /// Full width of the per-coordinate uniform noise, `(u − ½)·noise` \[m\] (`augment_noise`).
    pub noise: f32,
    /// The rotation of one of the two clouds (either with probability ½).
    pub rotation: PredatorRotation,
    /// Full width of the yaw draw of [`PredatorRotation::Yaw`] \[deg\].
    pub yaw_range_deg: f64,
    /// Each cloud is shifted by a vector uniform in `[−shift_range, shift_range]³` \[m\]
    /// (`augment_shift_range`).
    pub shift_range: f32,
    /// Lower end of the scale both clouds share \[1\] (`augment_scale_min`).
    pub min_scale: f64,
    /// Upper end \[1\] (`augment_scale_max`).
    pub max_scale: f64,
}

impl Default for PredatorAugmentation {
    /// Predator's KITTI configuration: noise 0.01 m, rotation, shifts ±2 m, scale 0.8 … 1.2.
    fn default() -> Self {
        PredatorAugmentation {
            enabled: true,
            noise: 0.01,
            rotation: PredatorRotation::Full,
            yaw_range_deg: 360.0,
            shift_range: 2.0,
            min_scale: 0.8,
            max_scale: 1.2,
        }
    }
}

/// The drawn augmentation of a pair: each cloud's input point is `s·(R·p) + shift` (the
/// noise aside), as a similarity `x ↦ scale·(rotation·x) + shift`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairAugmentation {
    /// The source's rotation (identity unless the source was the one rotated).
    pub source_rotation: UnitQuaternion<f64>,
    /// The target's rotation.
    pub target_rotation: UnitQuaternion<f64>,
    /// The scale of both \[1\].
    pub scale: f64,
    /// The source's shift \[m\].
    pub source_shift: Vector3<f64>,
    /// The target's shift \[m\].
    pub target_shift: Vector3<f64>,
}

impl PairAugmentation {
    /// No augmentation.
    pub fn identity() -> PairAugmentation {
        PairAugmentation {
            source_rotation: UnitQuaternion::identity(),
            target_rotation: UnitQuaternion::identity(),
            scale: 1.0,
            source_shift: Vector3::zeros(),
            target_shift: Vector3::zeros(),
        }
    }

    fn apply(points: &mut [[f32; 3]], r: &UnitQuaternion<f64>, s: f64, t: &Vector3<f64>) {
        let m = r.to_rotation_matrix();
        for p in points.iter_mut() {
            let v = m * Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let v = v * s + t;
            *p = [v.x as f32, v.y as f32, v.z as f32];
        }
    }

    /// Moves source points into the source's input frame.
    pub fn apply_source(&self, points: &mut [[f32; 3]]) {
        Self::apply(
            points,
            &self.source_rotation,
            self.scale,
            &self.source_shift,
        );
    }

    /// Moves target points into the target's input frame.
    pub fn apply_target(&self, points: &mut [[f32; 3]]) {
        Self::apply(
            points,
            &self.target_rotation,
            self.scale,
            &self.target_shift,
        );
    }
}

impl PredatorAugmentation {
    /// Rejects values the draws cannot take, naming the key under `predator.augmentation`.
    pub fn validate(&self) -> Result<()> {
        let key = |f: &str| format!("predator.augmentation.{f}");
        if !(self.noise.is_finite() && self.noise >= 0.0) {
            return Err(Error::config(
                key("noise"),
                self.noise,
                "must be a length ≥ 0 [m]",
            ));
        }
        if !(self.yaw_range_deg.is_finite() && (0.0..=360.0).contains(&self.yaw_range_deg)) {
            return Err(Error::config(
                key("yaw_range_deg"),
                self.yaw_range_deg,
                "must be in [0, 360] [deg]",
            ));
        }
        if !(self.shift_range.is_finite() && self.shift_range >= 0.0) {
            return Err(Error::config(
                key("shift_range"),
                self.shift_range,
                "must be a length ≥ 0 [m]",
            ));
        }
        if !(self.min_scale > 0.0 && self.min_scale <= self.max_scale && self.max_scale.is_finite())
        {
            return Err(Error::config(
                key("min_scale"),
                self.min_scale,
                "need 0 < min_scale ≤ max_scale < ∞",
            ));
        }
        Ok(())
    }

    /// Draws the augmentation of a pair and adds the noise to the input points, in the
    /// reference's order (noise, rotation of one cloud, scale, shifts).
    pub fn draw<R: Rng + ?Sized>(
        &self,
        source: &mut [[f32; 3]],
        target: &mut [[f32; 3]],
        rng: &mut R,
    ) -> PairAugmentation {
        let mut aug = PairAugmentation::identity();
        if !self.enabled {
            return aug;
        }
        for p in source.iter_mut().chain(target.iter_mut()) {
            for v in p.iter_mut() {
                *v += (rng.random::<f32>() - 0.5) * self.noise;
            }
        }
        let rotation = match self.rotation {
            PredatorRotation::Full => {
                let a: [f64; 3] =
                    std::array::from_fn(|_| rng.random::<f64>() * std::f64::consts::TAU);
                // scipy's `from_euler('zyx', [z, y, x])`, lower case = extrinsic: about the
                // fixed z axis first, then y, then x, so R = Rx · Ry · Rz.
                let r = Rotation3::from_axis_angle(&Vector3::x_axis(), a[2])
                    * Rotation3::from_axis_angle(&Vector3::y_axis(), a[1])
                    * Rotation3::from_axis_angle(&Vector3::z_axis(), a[0]);
                Some(UnitQuaternion::from_rotation_matrix(&r))
            }
            PredatorRotation::Yaw => {
                let a = (rng.random::<f64>() - 0.5) * self.yaw_range_deg.to_radians();
                Some(UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a))
            }
            PredatorRotation::None => None,
        };
        if let Some(q) = rotation {
            if rng.random::<f64>() > 0.5 {
                aug.source_rotation = q;
            } else {
                aug.target_rotation = q;
            }
        }
        aug.scale = self.min_scale + (self.max_scale - self.min_scale) * rng.random::<f64>();
        let r = f64::from(self.shift_range);
        let mut shift = || -> Vector3<f64> {
            Vector3::from_fn(|_, _| {
                if r > 0.0 {
                    rng.random_range(-r..r)
                } else {
                    0.0
                }
            })
        };
        aug.source_shift = shift();
        aug.target_shift = shift();
        PairAugmentation::apply(source, &aug.source_rotation, aug.scale, &aug.source_shift);
        PairAugmentation::apply(target, &aug.target_rotation, aug.scale, &aug.target_shift);
        aug
    }
}

/// Predator's neighbour calibration (`calibrate_neighbors`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationConfig {
    /// A layer's limit keeps this share of its points' full neighbourhoods \[1\].
    pub keep_ratio: f64,
    /// Pairs are added until every layer has counted more than this many points \[points\].
    pub min_samples: u64,
    /// At most this many training pairs are read \[pairs\].
    pub max_pairs: usize,
    /// `deform_radius` of the reference, which sizes the histograms: counts of
    /// `⌈4/3·π·(deform_radius + 1)³⌉` or more are not counted \[cells\].
    pub deform_radius: f32,
}

impl Default for CalibrationConfig {
    /// The reference: keep ratio 0.8, more than 2000 samples per layer, deform radius 5 (905
    /// bins).
    fn default() -> Self {
        CalibrationConfig {
            keep_ratio: 0.8,
            min_samples: 2000,
            max_pairs: 1000,
            deform_radius: 5.0,
        }
    }
}

impl CalibrationConfig {
    /// Bins of the neighbour-count histograms: `⌈4/3·π·(deform_radius + 1)³⌉` (905).
    pub fn histogram_size(&self) -> usize {
        NeighborCalibration::histogram_size(self.deform_radius)
    }

    /// The limits the pyramids being calibrated are built with: the histogram size on every
    /// layer, as the reference.
    pub fn uncut_limits(&self, num_layers: usize) -> Vec<usize> {
        vec![self.histogram_size(); num_layers]
    }

    /// Empty histograms for a network of `num_layers`.
    pub fn histograms(&self, num_layers: usize) -> NeighborCalibration {
        NeighborCalibration::new(num_layers, self.histogram_size())
    }

    /// Whether the histograms have counted enough points on every layer.
    pub fn enough(&self, calibration: &NeighborCalibration) -> bool {
        calibration.min_samples() > self.min_samples
    }

    /// The layers' limits at `keep_ratio`, at least one column each.
    pub fn limits(&self, calibration: &NeighborCalibration) -> Vec<usize> {
        calibration
            .limits(self.keep_ratio)
            .into_iter()
            .map(|l| l.max(1))
            .collect()
    }
}

/// The `[predator]` section: what Predator and Predator+APR(a) train and run with beyond the
/// network's shape (`model.predator`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PredatorSettings {
    /// The circle loss and the matchability labels (`apr_decoder::CircleConfig`; pos radius
    /// 0.21 m, safe radius 0.75 m, margins 0.1 / 1.4, γ 16, at most 512 correspondences,
    /// matchability radius 0.3 m).
    pub circle: CircleConfig,
    /// Correspondences: raw layer-0 points closer than this after the ground truth \[m\]
    /// (`overlap_radius`). Training pairs with fewer than `data.min_positive_pairs` of them
    /// are left out (the reference replaces pairs with fewer than `max_points`).
    pub overlap_radius: f32,
    /// Weight of the circle loss \[1\] (`w_circle_loss`).
    pub circle_weight: f64,
    /// Weight of the overlap loss \[1\] (`w_overlap_loss`).
    pub overlap_weight: f64,
    /// Weight of the matchability loss once it is on \[1\]. It starts off (weight 0) and is
    /// switched on after an epoch whose validation recall exceeds
    /// `saliency_recall_threshold`, off again when it falls back (the reference's
    /// `w_saliency_loss` update).
    pub saliency_weight: f64,
    /// The validation recall (the circle loss's feature-match recall) above which the
    /// matchability loss is on \[1\].
    pub saliency_recall_threshold: f64,
    /// The network input's augmentation.
    pub augmentation: PredatorAugmentation,
    /// Where Predator+APR(a) reconstructs the APC (default the input frame; `"raw"` is
    /// Predator_APR's behaviour).
    pub decoder_frame: DecoderFrame,
    /// The offsets of Predator+APR(a)'s decoder are its outputs times this length \[m\]
    /// (Predator_APR: 1, offsets in metres).
    pub offset_unit: f64,
    /// Neighbour limits of the input pyramid.
    pub calibration: CalibrationConfig,
    /// Points of each scan registration uses: drawn without replacement with probability
    /// proportional to overlap × matchability score when a scan has more (`KITTITester`: 5000)
    /// \[points\].
    pub num_sample_points: usize,
}

impl Default for PredatorSettings {
    /// Predator's KITTI training configuration (`configs/train/kitti.yaml`).
    fn default() -> Self {
        PredatorSettings {
            circle: CircleConfig::default(),
            overlap_radius: 0.45,
            circle_weight: 1.0,
            overlap_weight: 1.0,
            saliency_weight: 1.0,
            saliency_recall_threshold: 0.3,
            augmentation: PredatorAugmentation::default(),
            decoder_frame: DecoderFrame::Input,
            offset_unit: 1.0,
            calibration: CalibrationConfig::default(),
            num_sample_points: 5000,
        }
    }
}

impl PredatorSettings {
    /// Checks every field, naming its key.
    pub fn validate(&self) -> Result<()> {
        self.circle.validate().map_err(|e| match e {
            apr_decoder::Error::InvalidArgument {
                name,
                value,
                reason,
            } => Error::config(format!("predator.circle.{name}"), value, reason),
            other => other.into(),
        })?;
        if !(self.overlap_radius.is_finite() && self.overlap_radius > 0.0) {
            return Err(Error::config(
                "predator.overlap_radius",
                self.overlap_radius,
                "must be a positive length [m]",
            ));
        }
        for (key, v) in [
            ("circle_weight", self.circle_weight),
            ("overlap_weight", self.overlap_weight),
            ("saliency_weight", self.saliency_weight),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::config(
                    format!("predator.{key}"),
                    v,
                    "must be finite and non-negative",
                ));
            }
        }
        if !(self.offset_unit.is_finite() && self.offset_unit > 0.0) {
            return Err(Error::config(
                "predator.offset_unit",
                self.offset_unit,
                "must be a positive length [m]",
            ));
        }
        let c = &self.calibration;
        if !(c.keep_ratio > 0.0 && c.keep_ratio <= 1.0) {
            return Err(Error::config(
                "predator.calibration.keep_ratio",
                c.keep_ratio,
                "must be in (0, 1]",
            ));
        }
        if c.max_pairs == 0 {
            return Err(Error::config(
                "predator.calibration.max_pairs",
                0,
                "must be at least 1",
            ));
        }
        if !(c.deform_radius.is_finite() && c.deform_radius > 0.0) {
            return Err(Error::config(
                "predator.calibration.deform_radius",
                c.deform_radius,
                "must be positive",
            ));
        }
        if self.num_sample_points == 0 {
            return Err(Error::config(
                "predator.num_sample_points",
                0,
                "must be at least 1",
            ));
        }
        self.augmentation.validate()
    }
}

/// The layer-0 points of a scan: the range cut, then the centroids of a `grid` \[m\] voxel
/// grid (Open3D's `voxel_down_sample`, as Predator's loader).
pub fn layer0_points(
    cloud: &PointCloud,
    grid: f32,
    max_range: Option<f32>,
) -> Result<Vec<[f32; 3]>> {
    let cut = PointCloud::new(range_cut(cloud.positions(), max_range));
    Ok(apr_cloud::voxel::voxel_downsample(&cut, grid)?
        .positions()
        .to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;
    use apr_cloud::Pose;
    use nalgebra::Translation3;
    use rand::SeedableRng;

    /// `target_from_source` in the augmented frames: `M' = A_t · M · A_s⁻¹` with the similarities
    /// of `aug` (the scale cancels in the rotation; the translation takes it).
    fn augmented_truth(m: &Pose, aug: &PairAugmentation) -> Pose {
        let r = aug.target_rotation * m.rotation * aug.source_rotation.inverse();
        let ts = aug.source_shift;
        let t =
            aug.target_rotation * (m.translation.vector * aug.scale) + aug.target_shift - r * ts;
        Pose::from_parts(Translation3::from(t), r)
    }

    #[test]
    fn the_augmented_truth_maps_augmented_source_points_onto_augmented_target_points() {
        let m = Pose::from_parts(
            Translation3::new(4.0, -1.0, 0.5),
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.7),
        );
        let src: Vec<[f32; 3]> = (0..50)
            .map(|i| [i as f32 * 0.7, (i % 7) as f32, (i % 3) as f32 * 0.2])
            .collect();
        let mut tgt = src.clone();
        apr_cloud::transform_points(&mut tgt, &m);
        let (mut s, mut t) = (src.clone(), tgt.clone());
        let cfg = PredatorAugmentation {
            noise: 0.0,
            ..PredatorAugmentation::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let aug = cfg.draw(&mut s, &mut t, &mut rng);
        assert!((cfg.min_scale..cfg.max_scale).contains(&aug.scale));
        let rotated = aug.source_rotation.angle() > 1e-6 || aug.target_rotation.angle() > 1e-6;
        assert!(rotated, "one of the clouds is rotated");
        assert!(aug.source_rotation.angle() < 1e-12 || aug.target_rotation.angle() < 1e-12);
        let ma = augmented_truth(&m, &aug);
        for (p, q) in s.iter().zip(&t) {
            let p = apr_cloud::transform_point(p, &ma);
            assert!(apr_cloud::dist_sq(&p, q).sqrt() < 1e-3, "{p:?} vs {q:?}");
        }
        // apply_source is the same map the draw used.
        let mut again = src.clone();
        aug.apply_source(&mut again);
        assert!(
            again
                .iter()
                .zip(&s)
                .all(|(a, b)| apr_cloud::dist_sq(a, b) < 1e-10)
        );
        // Noise moves each coordinate by at most half its width.
        let cfg = PredatorAugmentation {
            rotation: PredatorRotation::None,
            shift_range: 0.0,
            min_scale: 1.0,
            max_scale: 1.0,
            ..PredatorAugmentation::default()
        };
        let (mut s, mut t) = (src.clone(), tgt.clone());
        cfg.draw(&mut s, &mut t, &mut rng);
        let max = s
            .iter()
            .zip(&src)
            .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs()))
            .fold(0f32, f32::max);
        assert!(max > 1e-4 && max <= 0.005 + 1e-6, "{max}");
        // A yaw turn stays about the vertical and within half its range.
        let cfg = PredatorAugmentation {
            rotation: PredatorRotation::Yaw,
            yaw_range_deg: 30.0,
            ..PredatorAugmentation::default()
        };
        for _ in 0..20 {
            let (mut s, mut t) = (src.clone(), tgt.clone());
            let aug = cfg.draw(&mut s, &mut t, &mut rng);
            for q in [aug.source_rotation, aug.target_rotation] {
                assert!(q.angle() <= 15f64.to_radians() + 1e-9);
                if let Some(axis) = q.axis() {
                    assert!(axis.z.abs() > 1.0 - 1e-9);
                }
            }
        }
    }

    #[test]
    fn layer0_points_are_centroids_after_the_range_cut() {
        let cloud = PointCloud::new(vec![
            [0.01, 0.01, 0.01],
            [0.05, 0.05, 0.05],
            [1.0, 0.0, 0.0],
            [50.0, 0.0, 0.0],
        ]);
        let p = layer0_points(&cloud, 0.3, Some(10.0)).unwrap();
        assert_eq!(p.len(), 2);
        assert!(p.iter().any(|q| (q[0] - 0.03).abs() < 1e-6));
        assert!(layer0_points(&cloud, 0.0, None).is_err());
    }

    #[test]
    fn bad_settings_name_their_key() {
        let mut s = PredatorSettings::default();
        s.validate().unwrap();
        s.augmentation.min_scale = 2.0;
        assert!(s.validate().unwrap_err().to_string().contains("min_scale"));
        let mut s = PredatorSettings::default();
        s.calibration.keep_ratio = 0.0;
        assert!(s.validate().unwrap_err().to_string().contains("keep_ratio"));
        let mut s = PredatorSettings::default();
        s.circle.max_points = 0;
        assert!(
            s.validate()
                .unwrap_err()
                .to_string()
                .contains("predator.circle")
        );
    }
}
