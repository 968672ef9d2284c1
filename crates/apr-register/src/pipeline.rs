//! The whole FPFH pipeline of the project's baseline, as one call: voxel downsampling →
//! normals → FPFH → feature correspondences → RANSAC → optional ICP, each stage timed.
//!
//! This composes the public functions of the other modules and nothing else, so any stage can
//! be replaced (learned features go to [`crate::ransac_from_features`] directly).

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::error::{Result, check_positive};
use crate::features::{FpfhConfig, NormalConfig, compute_normals_and_fpfh};
use crate::icp::{IcpConfig, icp};
use crate::ransac::{RansacConfig, feature_correspondences, ransac_from_correspondences};
use crate::result::Registration;
use apr_cloud::{PointCloud, voxel};

/// How the clouds are downsampled before features are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Downsample {
    /// Open3D's `voxel_down_sample`: the centroid of each voxel (what the peers run).
    Centroid,
    /// MinkowskiEngine's `sparse_quantize`: the first point of each voxel (FCGF, APR).
    FirstPoint,
}

/// Parameters of [`register_fpfh`]. Defaults: the FPFH baseline of
/// `../shared/peers/bench_o3d_reg.py` (0.3 m centroid voxels, normals 0.6 m / 30, FPFH
/// 1.5 m / 100, [`RansacConfig::fpfh_baseline`], point-to-plane ICP 0.6 m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FpfhRegistrationConfig {
    /// Voxel edge \[m\]. Default 0.3 (every KITTI experiment of the paper).
    pub voxel_size: f32,
    /// Downsampling flavour. Default centroid (Open3D).
    pub downsample: Downsample,
    /// Normal estimation.
    pub normals: NormalConfig,
    /// FPFH.
    pub fpfh: FpfhConfig,
    /// RANSAC.
    pub ransac: RansacConfig,
    /// ICP refinement on the downsampled clouds; `None` skips it.
    pub icp: Option<IcpConfig>,
}

impl Default for FpfhRegistrationConfig {
    fn default() -> Self {
        FpfhRegistrationConfig {
            voxel_size: 0.3,
            downsample: Downsample::Centroid,
            normals: NormalConfig::default(),
            fpfh: FpfhConfig::default(),
            ransac: RansacConfig::fpfh_baseline(),
            icp: Some(IcpConfig::default()),
        }
    }
}

/// Wall time of each stage (both clouds together).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimings {
    /// Voxel downsampling.
    pub voxel: Duration,
    /// Normals and FPFH descriptors (one neighbour pass per cloud).
    pub features: Duration,
    /// Nearest neighbours in feature space (and the mutual filter).
    pub matching: Duration,
    /// RANSAC hypotheses.
    pub ransac: Duration,
    /// ICP (zero when skipped).
    pub icp: Duration,
}

impl StageTimings {
    /// Sum of all stages.
    pub fn total(&self) -> Duration {
        self.voxel + self.features + self.matching + self.ransac + self.icp
    }
}

/// Everything [`register_fpfh`] produced.
#[derive(Debug, Clone)]
pub struct FpfhRegistration {
    /// The final estimate: ICP's when it ran, RANSAC's otherwise.
    pub registration: Registration,
    /// RANSAC's estimate.
    pub ransac: Registration,
    /// ICP's estimate, when it ran.
    pub icp: Option<Registration>,
    /// The downsampled source, with normals.
    pub source: PointCloud,
    /// The downsampled target, with normals.
    pub target: PointCloud,
    /// Stage wall times.
    pub timings: StageTimings,
}

fn downsample(cloud: &PointCloud, size: f32, how: Downsample) -> Result<PointCloud> {
    Ok(match how {
        Downsample::Centroid => voxel::voxel_downsample(cloud, size)?,
        Downsample::FirstPoint => voxel::quantize_cloud(cloud, size)?.0,
    })
}

/// Registers `source` to `target` with FPFH + RANSAC (+ ICP), returning `target_from_source`
/// and the stage results.
pub fn register_fpfh(
    source: &PointCloud,
    target: &PointCloud,
    cfg: &FpfhRegistrationConfig,
) -> Result<FpfhRegistration> {
    check_positive("voxel_size", cfg.voxel_size as f64)?;
    cfg.ransac.validate()?;
    if let Some(icp_cfg) = &cfg.icp {
        icp_cfg.validate()?;
    }
    let mut timings = StageTimings::default();

    let t = Instant::now();
    let (src, tgt) = rayon::join(
        || downsample(source, cfg.voxel_size, cfg.downsample),
        || downsample(target, cfg.voxel_size, cfg.downsample),
    );
    let (mut src, mut tgt) = (src?, tgt?);
    timings.voxel = t.elapsed();

    // Normals and FPFH share one neighbour pass per cloud (`compute_normals_and_fpfh`).
    let t = Instant::now();
    let (n_src, f_src) = compute_normals_and_fpfh(src.positions(), &cfg.normals, &cfg.fpfh)?;
    let (n_tgt, f_tgt) = compute_normals_and_fpfh(tgt.positions(), &cfg.normals, &cfg.fpfh)?;
    src.set_normals(Some(n_src))?;
    tgt.set_normals(Some(n_tgt))?;
    timings.features = t.elapsed();

    let t = Instant::now();
    let corr = feature_correspondences(f_src.view(), f_tgt.view(), &cfg.ransac)?;
    timings.matching = t.elapsed();

    let t = Instant::now();
    let ransac = ransac_from_correspondences(src.positions(), tgt.positions(), &corr, &cfg.ransac)?;
    timings.ransac = t.elapsed();

    let mut final_reg = ransac;
    let mut icp_reg = None;
    if let Some(icp_cfg) = &cfg.icp {
        let t = Instant::now();
        let r = icp(&src, &tgt, &ransac.target_from_source, icp_cfg)?;
        timings.icp = t.elapsed();
        final_reg = r;
        icp_reg = Some(r);
    }
    tracing::debug!(?timings, "FPFH registration finished");
    Ok(FpfhRegistration {
        registration: final_reg,
        ransac,
        icp: icp_reg,
        source: src,
        target: tgt,
        timings,
    })
}
