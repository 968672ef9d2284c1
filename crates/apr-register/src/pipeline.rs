//! The whole FPFH pipeline of the project's baseline, as one call: voxel downsampling →
//! normals → FPFH → [`crate::register_features`] (feature correspondences → RANSAC or the
//! graph estimator) → optional ICP, each stage timed.
//!
//! This composes the public functions of the other modules and nothing else, so any stage can
//! be replaced (learned features go to [`crate::register_features`] directly).

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::error::{Result, check_positive};
use crate::estimator::{Estimator, register_features};
use crate::features::{FpfhConfig, NormalConfig, compute_normals_and_fpfh};
use crate::icp::{IcpConfig, icp};
use crate::ransac::RansacConfig;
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

/// Parameters of [`register_fpfh`]. Defaults: the FPFH baseline, Open3D's tutorial recipe at
/// 0.3 m voxels (docs/REFERENCES.md, the FPFH baseline row): 0.3 m centroid voxels, normals
/// 0.6 m / 30, FPFH 1.5 m / 100, RANSAC [`RansacConfig::fpfh_baseline`], point-to-plane ICP 0.6 m.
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
    /// The global estimator (`[estimator.ransac]` or `[estimator.graph]`). Default RANSAC
    /// with [`RansacConfig::fpfh_baseline`].
    pub estimator: Estimator,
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
            estimator: Estimator::Ransac(RansacConfig::fpfh_baseline()),
            icp: Some(IcpConfig::default()),
        }
    }
}

/// Points of the scan that the FPFH baseline's 0.3 m voxel was tuned on: an HDL-64E sweep
/// (KITTI) holds about 120 000.
pub const REFERENCE_SCAN_POINTS: usize = 120_000;

/// The FPFH voxel for scans of `num_points` points \[m\]: the baseline's 0.3 m scaled by
/// `√(120 000 / num_points)` (a scan with half the points per sweep covers the same street
/// at about `1/√2` the linear density), rounded to 0.05 m and kept within [0.3, 0.6]. An
/// HDL-64E scan (KITTI, ~120 000 points) gets 0.3 m; a 32-beam one (nuScenes HDL-32E keyframes,
/// ~30 000 points) gets 0.6 m. Zero points give 0.6.
pub fn fpfh_voxel_for(num_points: usize) -> f32 {
    let v = 0.3 * (REFERENCE_SCAN_POINTS as f64 / num_points.max(1) as f64).sqrt();
    ((v / 0.05).round() * 0.05).clamp(0.3, 0.6) as f32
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
    /// The global estimator (RANSAC hypotheses or the correspondence graph).
    pub estimation: Duration,
    /// ICP (zero when skipped).
    pub icp: Duration,
}

impl StageTimings {
    /// Sum of all stages.
    pub fn total(&self) -> Duration {
        self.voxel + self.features + self.matching + self.estimation + self.icp
    }
}

/// Everything [`register_fpfh`] produced.
#[derive(Debug, Clone)]
pub struct FpfhRegistration {
    /// The final estimate: ICP's when it ran, the global estimator's otherwise.
    pub registration: Registration,
    /// The global estimator's estimate (RANSAC's or the graph's).
    pub global: Registration,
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

/// Registers `source` to `target` with FPFH + the configured estimator (+ ICP), returning
/// `target_from_source` and the stage results.
pub fn register_fpfh(
    source: &PointCloud,
    target: &PointCloud,
    cfg: &FpfhRegistrationConfig,
) -> Result<FpfhRegistration> {
    check_positive("voxel_size", cfg.voxel_size as f64)?;
    cfg.estimator.validate()?;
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

    let matched = register_features(
        src.positions(),
        tgt.positions(),
        f_src.view(),
        f_tgt.view(),
        &cfg.estimator,
    )?;
    timings.matching = matched.matching;
    timings.estimation = matched.estimation;
    let global = matched.registration;

    let mut final_reg = global;
    let mut icp_reg = None;
    if let Some(icp_cfg) = &cfg.icp {
        let t = Instant::now();
        let r = icp(&src, &tgt, &global.target_from_source, icp_cfg)?;
        timings.icp = t.elapsed();
        final_reg = r;
        icp_reg = Some(r);
    }
    tracing::debug!(?timings, "FPFH registration finished");
    Ok(FpfhRegistration {
        registration: final_reg,
        global,
        icp: icp_reg,
        source: src,
        target: tgt,
        timings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_voxel_follows_the_scan_density() {
        assert!((fpfh_voxel_for(121_000) - 0.3).abs() < 1e-6);
        assert!((fpfh_voxel_for(500_000) - 0.3).abs() < 1e-6);
        assert!((fpfh_voxel_for(60_000) - 0.4).abs() < 1e-6);
        assert!((fpfh_voxel_for(34_000) - 0.55).abs() < 1e-6);
        assert!((fpfh_voxel_for(28_000) - 0.6).abs() < 1e-6);
        assert!((fpfh_voxel_for(0) - 0.6).abs() < 1e-6);
    }
}
