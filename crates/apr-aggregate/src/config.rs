//! [`AggregateConfig`]: every parameter that shapes an APC, with the paper's defaults.

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// How the concatenated, cropped non-key frames are voxelized (docs/REFERENCES.md, the APC row).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Voxelization {
    /// One raw point per occupied voxel of the origin-anchored grid `floor(p / v)`, the first in
    /// concatenation order: FCGF_APR's `ME.utils.sparse_quantize(apc / 0.3)`, whose kept raw
    /// points are the Chamfer target ([`apr_cloud::voxel::quantize`]).
    FirstPoint,
    /// The centroid of each voxel of Open3D's cloud-anchored grid: Predator_APR's
    /// `voxel_down_sample(0.3)` ([`apr_cloud::voxel::voxel_downsample`]).
    Centroid,
    /// No voxelization (the raw cropped concatenation; for inspection only).
    None,
}

/// Centre of the crop sphere (docs/REFERENCES.md, the APC row).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CropCenter {
    /// The key frame's LiDAR origin, radius = the key frame's maximum range `max ‖p‖`
    /// (Predator_APR; FCGF_APR nuScenes validation).
    SensorOrigin,
    /// The key frame's centroid, radius = `max ‖p − centroid‖` over the key frame: what FCGF_APR
    /// KITTI ends up doing because its hard-coded `test_augmentation` centres the key frame
    /// before the crop (quirk 1 of docs/REFERENCES.md). Kept as the faithful option; the small
    /// random rotation of that augmentation does not change distances to the centroid, so it
    /// belongs to training augmentation, not here.
    KeyCentroid,
}

/// The random rotation of the robustness study (paper §5, "Robustness Analysis", Table 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Disturbance {
    /// The paper's wording: an angle θ ~ U[−π, π] about an axis drawn uniformly on the sphere.
    AxisAngle,
    /// The reference code's `mutate_neighbour_percentage`: three Euler angles, each
    /// ~ U[−π, π), composed as `Rz(γ)·Ry(β)·Rx(α)` (intrinsic z-y′-x″; whether the reference
    /// composes intrinsically or extrinsically is not settled; docs/REFERENCES.md, the N_disturb
    /// row).
    EulerZyx,
}

/// Every parameter that affects an aggregated point cloud.
///
/// Defaults: the paper's ψ = 3, α = 10 m (§5, "We set default parameters as ψ = 3 and
/// α = 10"), the 0.3 m voxel of all KITTI/nuScenes experiments, FCGF_APR's voxelization and
/// the crop about the LiDAR origin (docs/REFERENCES.md, the APC row), no disturbance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AggregateConfig {
    /// ψ, non-key frames on each side of the key frame \[frames\]. Reference key
    /// `num_complement_one_side` (FCGF_APR scripts: 3).
    pub num_per_side: usize,
    /// α, the distance step between non-key frames \[m\]: the i-th frame on a side is the
    /// temporally nearest one farther than i·α from the key frame. Reference key
    /// `complement_pair_dist` (FCGF_APR scripts: 10).
    pub spacing: f64,
    /// The search window on each side \[frames\]; `None` = the reference's `10·ψ·α` (the metre
    /// value read as a frame count, as FCGF_APR's `_get_complement_frames` does).
    pub window_frames: Option<usize>,
    /// Voxel edge \[m\] (all KITTI/nuScenes experiments: 0.3).
    pub voxel_size: f32,
    /// Voxelization flavour (FCGF_APR: first point; Predator_APR: centroid).
    pub voxelization: Voxelization,
    /// Centre of the crop sphere.
    pub crop_center: CropCenter,
    /// N_disturb, non-key frames whose pose is rotated at random before aggregation \[frames\]
    /// (paper Table 4: 0..5 of 6); 0 = off.
    pub num_disturbed: usize,
    /// The kind of random rotation applied to disturbed frames.
    pub disturbance: Disturbance,
    /// Seed of the disturbance stream (ChaCha8; stream = key-frame index).
    pub seed: u64,
}

impl Default for AggregateConfig {
    fn default() -> Self {
        AggregateConfig {
            num_per_side: 3,
            spacing: 10.0,
            window_frames: None,
            voxel_size: 0.3,
            voxelization: Voxelization::FirstPoint,
            crop_center: CropCenter::SensorOrigin,
            num_disturbed: 0,
            disturbance: Disturbance::AxisAngle,
            seed: 0,
        }
    }
}

impl AggregateConfig {
    /// The paper's ψ and α with everything else at its default.
    pub fn with_neighbourhood(num_per_side: usize, spacing: f64) -> Self {
        AggregateConfig {
            num_per_side,
            spacing,
            ..Default::default()
        }
    }

    /// N_disturb for the reference's `mutate_neighbour_percentage` p: `int(p · 2ψ)` frames
    /// (FCGF_APR's loader; `train_apr_nuscenes.sh` sets 0.9, quirk 13 of docs/REFERENCES.md).
    pub fn num_disturbed_for_fraction(&self, fraction: f64) -> usize {
        if fraction.is_finite() && fraction > 0.0 {
            ((fraction * (2 * self.num_per_side) as f64) as usize).min(2 * self.num_per_side)
        } else {
            0
        }
    }

    /// The search window on each side \[frames\]: `window_frames`, or `floor(10·ψ·α)`.
    pub fn window(&self) -> usize {
        self.window_frames
            .unwrap_or_else(|| reference_window(self.num_per_side, self.spacing))
    }

    /// Checks every field's domain.
    pub fn validate(&self) -> Result<()> {
        if self.num_per_side == 0 {
            return Err(Error::invalid(
                "num_per_side",
                self.num_per_side,
                "an APC needs at least one non-key frame per side",
            ));
        }
        if !(self.spacing.is_finite() && self.spacing > 0.0) {
            return Err(Error::invalid(
                "spacing",
                self.spacing,
                "must be a positive finite distance [m]",
            ));
        }
        if self.window() == 0 {
            return Err(Error::invalid(
                "window_frames",
                0,
                "the search window must hold at least one frame",
            ));
        }
        if self.voxelization != Voxelization::None
            && !(self.voxel_size.is_finite() && self.voxel_size > 0.0)
        {
            return Err(Error::invalid(
                "voxel_size",
                self.voxel_size,
                "must be a positive finite length [m]",
            ));
        }
        if self.num_disturbed > 2 * self.num_per_side {
            return Err(Error::invalid(
                "num_disturbed",
                self.num_disturbed,
                "cannot exceed the 2ψ non-key frames",
            ));
        }
        Ok(())
    }
}

/// The reference's search window `10·R` frames with `R = ψ·α` ("complement_range").
pub fn reference_window(num_per_side: usize, spacing: f64) -> usize {
    let w = 10.0 * num_per_side as f64 * spacing;
    if w.is_finite() && w > 0.0 {
        w.floor() as usize
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers() {
        let c = AggregateConfig::default();
        assert_eq!((c.num_per_side, c.spacing, c.voxel_size), (3, 10.0, 0.3));
        assert_eq!(c.window(), 300);
        assert_eq!(c.num_disturbed_for_fraction(0.9), 5); // int(0.9 · 6)
        assert_eq!(c.num_disturbed_for_fraction(0.0), 0);
        assert_eq!(c.num_disturbed_for_fraction(2.0), 6);
        assert!(c.validate().is_ok());
    }

    #[test]
    fn bad_values_are_rejected() {
        let bad = [
            AggregateConfig {
                num_per_side: 0,
                ..Default::default()
            },
            AggregateConfig {
                spacing: -1.0,
                ..Default::default()
            },
            AggregateConfig {
                voxel_size: 0.0,
                ..Default::default()
            },
            AggregateConfig {
                num_disturbed: 7,
                ..Default::default()
            },
            AggregateConfig {
                window_frames: Some(0),
                ..Default::default()
            },
        ];
        for c in bad {
            assert!(c.validate().is_err(), "{c:?}");
        }
        // No voxelization needs no voxel size.
        let raw = AggregateConfig {
            voxelization: Voxelization::None,
            voxel_size: 0.0,
            ..Default::default()
        };
        assert!(raw.validate().is_ok());
    }

    #[test]
    fn unknown_keys_fail_to_deserialize() {
        let e = serde_json_like("{\"num_per_side\": 2, \"psi\": 3}");
        assert!(e.is_err());
        let ok = serde_json_like("{\"num_per_side\": 2, \"voxelization\": \"centroid\"}").unwrap();
        assert_eq!(ok.num_per_side, 2);
        assert_eq!(ok.voxelization, Voxelization::Centroid);
        assert_eq!(ok.spacing, 10.0);
    }

    fn serde_json_like(s: &str) -> std::result::Result<AggregateConfig, String> {
        serde_json::from_str(s).map_err(|e| e.to_string())
    }
}
