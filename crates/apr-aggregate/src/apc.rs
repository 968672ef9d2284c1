//! APC construction (paper §4.1 "APG"; FCGF_APR `lib/complement_data_loader.py`).
//!
//! Per key frame `k` with non-key frames `n_1..n_2ψ` ([`crate::select_non_key_frames`]):
//!
//! 1. optionally disturb N of the non-key poses ([`crate::draw_disturbance`]);
//! 2. map every non-key frame into the key frame, `x ← (P_k⁻¹ · P_n) x` (poses `world_from_lidar`,
//!    arithmetic in `f64`);
//! 3. concatenate in the order `[L_1..L_ψ, R_1..R_ψ]`;
//! 4. crop with the sphere about the crop centre whose radius is the key frame's own maximum
//!    range, keeping `‖a − c‖² < max_{p ∈ key} ‖p − c‖²` (strict, in `f32` as the reference);
//! 5. voxelize at 0.3 m, first raw point per voxel (FCGF_APR) or centroids (Predator_APR).
//!
//! The key frame itself is never part of the APC: it only supplies the crop centre and radius.

use std::sync::Arc;

use apr_cloud::{PointCloud, Pose, dist_sq};
use rayon::prelude::*;

use crate::{
    AggregateConfig, CropCenter, Error, FrameSource, Result, Voxelization, disturb_pose,
    draw_disturbance, select_non_key_frames,
};

/// An aggregated point cloud and how it was made.
#[derive(Debug, Clone, PartialEq)]
pub struct Apc {
    /// The APC in the key frame's LiDAR coordinates (voxelized as configured).
    pub cloud: PointCloud,
    /// The 2ψ non-key frames (positions in the sequence), `[L_1..L_ψ, R_1..R_ψ]`.
    pub non_key_frames: Vec<usize>,
    /// Which entries of `non_key_frames` were disturbed (positions `0..2ψ`), ascending.
    pub disturbed: Vec<usize>,
    /// `key_from_frame` used for each non-key frame (disturbance included).
    pub key_from_frames: Vec<Pose>,
    /// Centre of the crop sphere in key-frame coordinates \[m\].
    pub crop_center: [f32; 3],
    /// Radius of the crop sphere (the key frame's maximum range about the centre) \[m\].
    pub crop_radius: f32,
    /// Points after the crop, before voxelization.
    pub num_cropped_points: usize,
}

/// The crop sphere of a key frame: (centre, squared radius \[m²\]).
pub fn crop_sphere(key: &PointCloud, center: CropCenter) -> Result<([f32; 3], f32)> {
    if key.is_empty() {
        return Err(Error::invalid(
            "key",
            "0 points",
            "the crop radius is the key frame's maximum range, undefined for an empty frame",
        ));
    }
    key.check_finite()?;
    let c = match center {
        CropCenter::SensorOrigin => [0.0f32; 3],
        CropCenter::KeyCentroid => {
            let mut s = [0f64; 3];
            for p in key.positions() {
                for a in 0..3 {
                    s[a] += p[a] as f64;
                }
            }
            let n = key.len() as f64;
            s.map(|v| (v / n) as f32)
        }
    };
    let r2 = key
        .positions()
        .iter()
        .map(|p| dist_sq(p, &c))
        .fold(0.0f32, f32::max);
    Ok((c, r2))
}

/// The core of APG on frames in memory: aligns each `(frame, key_from_frame)` into the key
/// frame, concatenates in the given order, crops and voxelizes (module docs, steps 2–5).
///
/// Returns the APC cloud, the crop sphere (centre, radius \[m\]) and the number of points after
/// the crop.
pub fn aggregate(
    key: &PointCloud,
    frames: &[(&PointCloud, Pose)],
    config: &AggregateConfig,
) -> Result<(PointCloud, [f32; 3], f32, usize)> {
    config.validate()?;
    let (center, r2) = crop_sphere(key, config.crop_center)?;
    let first_point = config.voxelization == Voxelization::FirstPoint;
    // Per frame, in parallel: align, crop and, for first-point voxels, keep each frame's own
    // representatives. The first point of a voxel in the concatenation is the representative
    // of the first frame that reaches it, so quantizing the concatenated representatives gives
    // exactly `quantize(concat(frames))` (same grid, same order) at a fraction of the hashing.
    let pieces: Vec<(PointCloud, usize)> = frames
        .par_iter()
        .map(|(frame, key_from_frame)| {
            let moved = frame.transformed(key_from_frame);
            let cropped = moved.filter(|_, p| dist_sq(p, &center) < r2);
            let n = cropped.len();
            if first_point {
                Ok((
                    apr_cloud::voxel::quantize_cloud(&cropped, config.voxel_size)?.0,
                    n,
                ))
            } else {
                Ok((cropped, n))
            }
        })
        .collect::<Result<_>>()?;
    let mut all = PointCloud::default();
    let total: usize = pieces.iter().map(|p| p.1).sum();
    for (piece, _) in &pieces {
        all.extend(piece);
    }
    let cloud = match config.voxelization {
        Voxelization::FirstPoint => apr_cloud::voxel::quantize_cloud(&all, config.voxel_size)?.0,
        Voxelization::Centroid => apr_cloud::voxel::voxel_downsample(&all, config.voxel_size)?,
        Voxelization::None => all,
    };
    Ok((cloud, center, r2.sqrt(), total))
}

/// The non-key frames and their `key_from_frame` poses (disturbance included) for `key`.
///
/// Returns `(non_key_frames, disturbed, key_from_frames)`.
pub fn plan_apc(
    source: &dyn FrameSource,
    key: usize,
    config: &AggregateConfig,
) -> Result<(Vec<usize>, Vec<usize>, Vec<Pose>)> {
    config.validate()?;
    let num_frames = source.num_frames();
    if key >= num_frames {
        return Err(Error::FrameOutOfRange {
            sequence: source.name(),
            index: key,
            num_frames,
        });
    }
    let centres = source.centres();
    let window = config.window();
    let non_key = select_non_key_frames(&centres, key, config.num_per_side, config.spacing, window)
        .ok_or_else(|| Error::IncompleteNeighbourhood {
            sequence: source.name(),
            index: key,
            num_per_side: config.num_per_side,
            spacing: config.spacing,
            window_frames: window,
        })?;
    let draw = draw_disturbance(
        non_key.len(),
        config.num_disturbed,
        config.disturbance,
        config.seed,
        key,
    );
    let key_from_world = source.pose(key).inverse();
    let key_from_frames = non_key
        .iter()
        .enumerate()
        .map(|(slot, &n)| {
            let mut world_from_frame = source.pose(n);
            if let Some(d) = draw.disturbed.iter().position(|&s| s == slot) {
                world_from_frame = disturb_pose(&world_from_frame, &draw.rotations[d]);
            }
            key_from_world * world_from_frame
        })
        .collect();
    Ok((non_key, draw.disturbed, key_from_frames))
}

/// Builds the APC of frame `key` of `source` (module docs).
pub fn build_apc(source: &dyn FrameSource, key: usize, config: &AggregateConfig) -> Result<Apc> {
    let (non_key_frames, disturbed, key_from_frames) = plan_apc(source, key, config)?;
    let load = |index: usize| -> Result<Arc<PointCloud>> {
        source.load(index).map_err(|e| Error::Source {
            sequence: source.name(),
            index,
            source: e,
        })
    };
    let key_cloud = load(key)?;
    if key_cloud.is_empty() {
        return Err(Error::EmptyKeyFrame {
            sequence: source.name(),
            index: key,
        });
    }
    let clouds: Vec<Arc<PointCloud>> = non_key_frames
        .par_iter()
        .map(|&i| load(i))
        .collect::<Result<_>>()?;
    let frames: Vec<(&PointCloud, Pose)> = clouds
        .iter()
        .zip(&key_from_frames)
        .map(|(c, p)| (c.as_ref(), *p))
        .collect();
    let (cloud, crop_center, crop_radius, num_cropped_points) =
        aggregate(&key_cloud, &frames, config)?;
    tracing::debug!(
        sequence = %source.name(),
        key,
        num_points = cloud.len(),
        num_cropped_points,
        "built APC"
    );
    Ok(Apc {
        cloud,
        non_key_frames,
        disturbed,
        key_from_frames,
        crop_center,
        crop_radius,
        num_cropped_points,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::InMemorySequence;

    /// A corridor of two walls (y = ±5) sampled from sensors moving along x, 1 m per frame;
    /// every frame sees the walls within 20 m of itself, in its own coordinates.
    fn corridor(num_frames: usize) -> InMemorySequence {
        let mut frames = Vec::new();
        let mut poses = Vec::new();
        for f in 0..num_frames {
            let x0 = f as f64;
            let mut pts = Vec::new();
            for i in -40..=40 {
                let x = x0.round() + i as f64 * 0.5;
                for z in 0..4 {
                    for y in [-5.0, 5.0] {
                        pts.push([(x - x0) as f32, y, z as f32 * 0.5]);
                    }
                }
            }
            frames.push(Arc::new(PointCloud::new(pts)));
            poses.push(Pose::translation(x0, 0.0, 0.0));
        }
        InMemorySequence {
            name: "corridor".into(),
            poses,
            frames,
        }
    }

    #[test]
    fn apc_lines_up_with_the_world_and_respects_the_crop() {
        let seq = corridor(60);
        let cfg = AggregateConfig {
            num_per_side: 2,
            spacing: 5.0,
            voxelization: Voxelization::None,
            ..Default::default()
        };
        let apc = build_apc(&seq, 30, &cfg).unwrap();
        assert_eq!(apc.non_key_frames, vec![24, 19, 36, 41]);
        assert!(!apc.non_key_frames.contains(&30));
        // Every APC point lies on a wall of the world (y = ±5) and inside the key's range.
        let r = apc.crop_radius;
        assert!(apc.cloud.len() > 100);
        for p in apc.cloud.positions() {
            assert!((p[1].abs() - 5.0).abs() < 1e-4, "{p:?}");
            assert!(dist_sq(p, &[0.0; 3]) < r * r);
        }
        // Points of frame 41 (11 m ahead) reach x = 11 + 20 = 31 m before the crop, which
        // keeps only |x| ≲ sqrt(r² − 25 − z²) ≈ 20 m.
        let max_x = apc
            .cloud
            .positions()
            .iter()
            .map(|p| p[0])
            .fold(f32::MIN, f32::max);
        assert!(max_x < r && max_x > 15.0, "max x {max_x}, r {r}");
    }

    #[test]
    fn crop_is_strict() {
        let key = PointCloud::new(vec![[3.0, 4.0, 0.0]]); // range 5
        let other = PointCloud::new(vec![[5.0, 0.0, 0.0], [4.99, 0.0, 0.0], [0.0, -5.0, 0.0]]);
        let cfg = AggregateConfig {
            voxelization: Voxelization::None,
            ..Default::default()
        };
        let (apc, c, r, n) = aggregate(&key, &[(&other, Pose::identity())], &cfg).unwrap();
        assert_eq!(apc.positions(), &[[4.99, 0.0, 0.0]]);
        assert_eq!((c, r, n), ([0.0; 3], 5.0, 1));
        // About the key centroid (= its only point) the radius is 0: nothing survives.
        let cfg = AggregateConfig {
            crop_center: CropCenter::KeyCentroid,
            ..cfg
        };
        let (apc, c, r, _) = aggregate(&key, &[(&other, Pose::identity())], &cfg).unwrap();
        assert!(apc.is_empty());
        assert_eq!((c, r), ([3.0, 4.0, 0.0], 0.0));
    }

    #[test]
    fn both_voxelizations_reduce_to_one_point_per_voxel() {
        let seq = corridor(60);
        for v in [Voxelization::FirstPoint, Voxelization::Centroid] {
            let cfg = AggregateConfig {
                num_per_side: 2,
                spacing: 5.0,
                voxelization: v,
                voxel_size: 0.3,
                ..Default::default()
            };
            let apc = build_apc(&seq, 30, &cfg).unwrap();
            let coords =
                apr_cloud::voxel::voxel_coords(apc.cloud.positions(), cfg.voxel_size).unwrap();
            let mut uniq = coords.clone();
            uniq.sort_unstable();
            uniq.dedup();
            assert!(apc.cloud.len() < apc.num_cropped_points, "{v:?}");
            if v == Voxelization::FirstPoint {
                // Representatives are raw points, one per origin-anchored voxel.
                assert_eq!(uniq.len(), coords.len());
            }
        }
    }

    #[test]
    fn per_frame_prequantization_equals_quantizing_the_concatenation() {
        let seq = corridor(60);
        let cfg = AggregateConfig {
            num_per_side: 2,
            spacing: 5.0,
            ..Default::default()
        };
        let apc = build_apc(&seq, 30, &cfg).unwrap();
        let raw = build_apc(
            &seq,
            30,
            &AggregateConfig {
                voxelization: Voxelization::None,
                ..cfg.clone()
            },
        )
        .unwrap();
        let direct = apr_cloud::voxel::quantize_cloud(&raw.cloud, cfg.voxel_size)
            .unwrap()
            .0;
        assert_eq!(apc.cloud, direct);
        assert_eq!(apc.num_cropped_points, raw.cloud.len());
    }

    #[test]
    fn errors_name_the_problem() {
        let seq = corridor(20);
        let cfg = AggregateConfig::with_neighbourhood(2, 5.0);
        assert!(matches!(
            build_apc(&seq, 3, &cfg),
            Err(Error::IncompleteNeighbourhood { index: 3, .. })
        ));
        assert!(matches!(
            build_apc(&seq, 20, &cfg),
            Err(Error::FrameOutOfRange { index: 20, .. })
        ));
        let empty = InMemorySequence {
            name: "e".into(),
            poses: seq.poses.clone(),
            frames: (0..20).map(|_| Arc::new(PointCloud::default())).collect(),
        };
        assert!(matches!(
            build_apc(&empty, 10, &AggregateConfig::with_neighbourhood(1, 3.0)),
            Err(Error::EmptyKeyFrame { index: 10, .. })
        ));
    }
}
