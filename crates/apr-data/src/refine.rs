//! FCGF's ICP refinement of KITTI pair ground truth (FCGF `lib/data_loaders.py`), with a cache
//! of refined poses.
//!
//! The official odometry poses drift; FCGF and Predator therefore refine each pair's relative
//! pose by ICP before using it as ground truth:
//!
//! 1. the prior `M = Tr⁻¹ · P(t1)⁻¹ · P(t0) · Tr` maps LiDAR frame t0 into t1 (open the sequence
//!    with [`crate::PoseSource::OdometryFcgfCalibration`] for FCGF's hard-coded `Tr`);
//! 2. both scans are voxelized at 5 cm (MinkowskiEngine quantization, one raw point per voxel;
//!    Predator skips this and uses the full scans: `voxel_size: None`);
//! 3. point-to-point ICP from the identity aligns `M · source` to `target` (0.2 m, 200
//!    iterations, relative fitness/RMSE 1e-6: Open3D `ICPConvergenceCriteria(max_iteration=200)`),
//!    giving `T_icp`;
//! 4. the refined pose is `T_icp · M`.
//!
//! **Quirk 8 (docs/REFERENCES.md, 'Reference quirks by number').** FCGF composes `M @ T_icp`
//! instead. Since `T_icp` was estimated on points already mapped by `M`, only `T_icp · M` maps
//! source points onto the target; `M · T_icp` applies the correction in the wrong frame (the
//! two agree only when `M`'s rotation is the identity). [`Composition::IcpAfterPrior`] is the
//! default; [`Composition::FcgfPriorAfterIcp`] reproduces FCGF's cached ground truth.
//!
//! APR itself uses the SemanticKITTI poses without ICP for every paper result (paper §5;
//! docs/REFERENCES.md, APR's poses); this refinement is for FCGF/Predator-style benchmarks on
//! the official poses.

use std::path::{Path, PathBuf};

use apr_cloud::{PointCloud, Pose, pose_from_rows, pose_to_rows};
use apr_register::{IcpConfig, IcpMethod, Registration, RobustKernel, icp};
use serde::{Deserialize, Serialize};

use crate::{Error, Result, Sequence};

/// How the ICP correction is composed with the prior.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Composition {
    /// `T_icp · M`: the correction applied after the prior (correct; default).
    IcpAfterPrior,
    /// `M · T_icp`: FCGF's `M2 = M @ T_icp` (faithful reproduction of its cached ground truth).
    FcgfPriorAfterIcp,
}

/// The refinement. Defaults: FCGF's (`lib/data_loaders.py`, `KITTIPairDataset`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcpRefineConfig {
    /// Voxel edge of the quantization before ICP \[m\]; `None` = the full scans (Predator).
    pub voxel_size: Option<f32>,
    /// ICP correspondence distance \[m\].
    pub max_correspondence_distance: f64,
    /// ICP iteration cap \[iterations\].
    pub max_iterations: usize,
    /// How `T_icp` and the prior compose.
    pub composition: Composition,
}

impl Default for IcpRefineConfig {
    fn default() -> Self {
        IcpRefineConfig {
            voxel_size: Some(0.05),
            max_correspondence_distance: 0.2,
            max_iterations: 200,
            composition: Composition::IcpAfterPrior,
        }
    }
}

impl IcpRefineConfig {
    /// One line recording every parameter (cache headers).
    pub fn describe(&self) -> String {
        format!(
            "icp-refine voxel={} max_correspondence_distance={} max_iterations={} composition={:?}",
            self.voxel_size
                .map_or_else(|| "none".to_string(), |v| v.to_string()),
            self.max_correspondence_distance,
            self.max_iterations,
            self.composition
        )
    }

    fn icp_config(&self) -> IcpConfig {
        IcpConfig {
            max_correspondence_distance: self.max_correspondence_distance,
            method: IcpMethod::PointToPoint,
            kernel: RobustKernel::L2,
            relative_fitness: 1e-6,
            relative_rmse: 1e-6,
            max_iterations: self.max_iterations,
        }
    }
}

/// A refined pair.
#[derive(Debug, Clone, PartialEq)]
pub struct RefinedPair {
    /// The prior `target_from_source` from the sequence's poses.
    pub prior: Pose,
    /// The refined `target_from_source`.
    pub refined: Pose,
    /// The ICP run (`None` when read from the cache).
    pub icp: Option<Registration>,
}

fn thin(cloud: &PointCloud, voxel: Option<f32>) -> Result<PointCloud> {
    Ok(match voxel {
        Some(v) => {
            apr_cloud::voxel::quantize_cloud(&PointCloud::new(cloud.positions().to_vec()), v)?.0
        }
        None => PointCloud::new(cloud.positions().to_vec()),
    })
}

/// Refines the pose of the pair `(t0, t1)` (positions) of `sequence` (module docs).
pub fn refine_pair(
    sequence: &Sequence,
    t0: usize,
    t1: usize,
    config: &IcpRefineConfig,
) -> Result<RefinedPair> {
    let prior = sequence.relative_pose(t0, t1);
    let (frame0, frame1) = (sequence.frame(t0)?, sequence.frame(t1)?);
    let mut source = thin(&frame0, config.voxel_size)?;
    let target = thin(&frame1, config.voxel_size)?;
    source.transform(&prior);
    let reg = icp(&source, &target, &Pose::identity(), &config.icp_config())?;
    let t_icp = reg.target_from_source;
    let refined = match config.composition {
        Composition::IcpAfterPrior => t_icp * prior,
        Composition::FcgfPriorAfterIcp => prior * t_icp,
    };
    tracing::debug!(
        sequence = sequence.name(),
        t0,
        t1,
        inlier_rmse = reg.inlier_rmse,
        num_iterations = reg.num_iterations,
        "refined pair"
    );
    Ok(RefinedPair {
        prior,
        refined,
        icp: Some(reg),
    })
}

/// A folder of refined poses, one text file per pair: `<sequence>_<t0>_<t1>.txt` (frame ids, as
/// FCGF's `icp/{drive}_{t0}_{t1}.npy`) holding a header line with the configuration and the
/// prior's exact bits, then the refined 3×4 matrix. An entry whose header differs (another
/// configuration or pose source) is recomputed and overwritten.
#[derive(Debug, Clone)]
pub struct RefinedPoseCache {
    dir: PathBuf,
}

impl RefinedPoseCache {
    /// A cache in `dir` (created on first store).
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        RefinedPoseCache { dir: dir.into() }
    }

    /// The cache folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn header(prior: &Pose, config: &IcpRefineConfig) -> String {
        let bits: Vec<String> = pose_to_rows(prior)
            .iter()
            .flatten()
            .map(|v| format!("{:016x}", v.to_bits()))
            .collect();
        format!(
            "# apr refined pose v1; {}; prior {}",
            config.describe(),
            bits.join(" ")
        )
    }

    /// The refined pose of `(t0, t1)` from the cache, or refined now and stored.
    pub fn get_or_refine(
        &self,
        sequence: &Sequence,
        t0: usize,
        t1: usize,
        config: &IcpRefineConfig,
    ) -> Result<RefinedPair> {
        let prior = sequence.relative_pose(t0, t1);
        let header = Self::header(&prior, config);
        let path = self.dir.join(format!(
            "{}_{}_{}.txt",
            sequence.name(),
            sequence.frame_id(t0),
            sequence.frame_id(t1)
        ));
        match std::fs::read_to_string(&path) {
            Ok(text) => {
                let mut lines = text.lines();
                if lines.next() == Some(header.as_str()) {
                    let v: Vec<f64> = lines
                        .next()
                        .unwrap_or("")
                        .split_whitespace()
                        .map(|t| t.parse::<f64>())
                        .collect::<std::result::Result<_, _>>()
                        .map_err(|_| Error::parse(&path, 2, "not 12 numbers"))?;
                    if v.len() != 12 {
                        return Err(Error::parse(
                            &path,
                            2,
                            format!("expected 12 numbers, found {}", v.len()),
                        ));
                    }
                    let rows = std::array::from_fn(|r| std::array::from_fn(|c| v[4 * r + c]));
                    return Ok(RefinedPair {
                        prior,
                        refined: pose_from_rows(&rows),
                        icp: None,
                    });
                }
                tracing::debug!(path = %path.display(), "refined pose cached for other parameters; recomputing");
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(Error::io(&path, e)),
        }
        let refined = refine_pair(sequence, t0, t1, config)?;
        std::fs::create_dir_all(&self.dir).map_err(|e| Error::io(&self.dir, e))?;
        let row: Vec<String> = pose_to_rows(&refined.refined)
            .iter()
            .flatten()
            .map(|v| format!("{v:?}"))
            .collect();
        apr_cloud::io::write_atomic(&path, format!("{header}\n{}\n", row.join(" ")).as_bytes())?;
        Ok(refined)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::FrameFile;
    use nalgebra::Vector3;

    /// Two views of a box-shaped room: the target is the source under `truth`.
    fn pair(dir: &Path, truth: &Pose) -> Sequence {
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                let (u, v) = (i as f32 * 0.25 - 5.0, j as f32 * 0.25 - 5.0);
                pts.push([u, v, -1.5]);
                pts.push([6.0, u, v * 0.3]);
                pts.push([u, 7.0, v * 0.3]);
            }
        }
        let source = PointCloud::new(pts);
        let target = source.transformed(truth);
        let files: Vec<FrameFile> = [source, target]
            .iter()
            .enumerate()
            .map(|(i, c)| {
                let path = dir.join(format!("{i:06}.bin"));
                apr_cloud::io::write_kitti_bin(&path, c).unwrap();
                FrameFile { id: i as u64, path }
            })
            .collect();
        // world_from_lidar: frame 0 at the origin, frame 1 such that P1⁻¹·P0 = prior.
        let prior = Pose::new(Vector3::new(0.3, -0.1, 0.0), Vector3::new(0.0, 0.0, 0.02)) * truth;
        Sequence::from_parts(
            "t",
            "test",
            files,
            vec![Pose::identity(), prior.inverse()],
            None,
            None,
            0,
        )
        .unwrap()
    }

    #[test]
    fn refinement_recovers_the_truth_and_fcgf_composes_the_other_way() {
        let dir = tempfile::tempdir().unwrap();
        let truth = Pose::new(Vector3::new(2.0, 0.5, 0.0), Vector3::new(0.0, 0.0, 0.3));
        let seq = pair(dir.path(), &truth);
        let cfg = IcpRefineConfig {
            voxel_size: None,
            max_correspondence_distance: 0.5,
            ..Default::default()
        };
        let r = refine_pair(&seq, 0, 1, &cfg).unwrap();
        let err = (r.refined.to_homogeneous() - truth.to_homogeneous()).norm();
        let prior_err = (r.prior.to_homogeneous() - truth.to_homogeneous()).norm();
        assert!(err < 1e-3 && prior_err > 0.1, "{err} (prior {prior_err})");
        let t_icp = r.icp.unwrap().target_from_source;
        let fcgf = refine_pair(
            &seq,
            0,
            1,
            &IcpRefineConfig {
                composition: Composition::FcgfPriorAfterIcp,
                ..cfg
            },
        )
        .unwrap();
        assert!((fcgf.refined.to_homogeneous() - (r.prior * t_icp).to_homogeneous()).norm() < 1e-9);
        // With a rotating prior the faithful composition misses the truth.
        let fcgf_err = (fcgf.refined.to_homogeneous() - truth.to_homogeneous()).norm();
        assert!(fcgf_err > 10.0 * err, "{fcgf_err} vs {err}");
    }
}
