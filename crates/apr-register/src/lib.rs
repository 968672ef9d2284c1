//! Registration of two LiDAR scans, usable on its own: normals, FPFH, correspondences in
//! any feature space, two global estimators (RANSAC and a correspondence graph), ICP, and the
//! metrics of the APR evaluation.
//!
//! ```no_run
//! use apr_cloud::io::read_kitti_bin;
//! use apr_register::{FpfhRegistrationConfig, SuccessCriterion, pose_error, register_fpfh};
//!
//! let source = read_kitti_bin("000010.bin".as_ref())?;
//! let target = read_kitti_bin("000000.bin".as_ref())?;
//! let out = register_fpfh(&source, &target, &FpfhRegistrationConfig::default())?;
//! println!("{}\n{}", out.registration.target_from_source.to_homogeneous(), out.registration);
//! # let truth = apr_cloud::Pose::identity();
//! let ok = SuccessCriterion::STRICT.accepts(&pose_error(&out.registration.target_from_source, &truth));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! The stages, each a plain function over slices (Open3D's vocabulary, `(source, target)`
//! argument order, poses `target_from_source`):
//!
//! | stage | functions | reference |
//! | --- | --- | --- |
//! | rigid fit | [`fit_rigid`], [`fit_similarity`] | weighted Kabsch / Umeyama, reflection guard |
//! | normals | [`compute_normals`], [`estimate_normals`] | PCA over a hybrid radius / max-nn search |
//! | FPFH | [`compute_fpfh`] | Rusu et al. 2009, Open3D's `compute_fpfh_feature` |
//! | matching | [`match_features`], [`nearest_features`], [`sample_uniform`], [`sample_weighted`] | FCGF_APR `test_fcgf.py`, Predator `lib/tester.py` |
//! | RANSAC | [`ransac_from_features`], [`ransac_from_correspondences`] | Open3D ≥ 0.12 and ≤ 0.11 semantics (docs/REFERENCES.md) |
//! | correspondence graph | [`graph_from_correspondences`] | TEASER++ invariants, SC²-PCR (CVPR 2022), spectral matching |
//! | descriptors → pose | [`register_features`], [`Estimator`] | the one path of FPFH, `apr register` and `apr eval` |
//! | ICP | [`icp`], [`evaluate_registration`] | Open3D `registration_icp`, point-to-point / plane |
//! | metrics | [`pose_error`], [`recall`], [`SuccessCriterion`] | paper §5; FCGF_APR `test_apr.py` |
//! | all of it | [`register_fpfh`] | Open3D's FPFH tutorial recipe at 0.3 m voxels (docs/REFERENCES.md) |
//!
//! Every algorithm returns one [`Registration`] whose fields mean the same thing for RANSAC
//! and ICP. Invalid input is an [`Error`]; a poor result is data (`converged: false`, a low
//! inlier ratio). Everything random takes a seed and is identical for every thread count.
//!
//! **Invariants.** No candle, no file system (the PLY of [`encode_aligned_pair_ply`] is
//! returned as bytes), no printing (`tracing` only). Configs are serde structs with
//! `deny_unknown_fields` whose `Default` is the reference's values, each field documented with
//! its unit and source.

mod error;
mod estimator;
mod features;
mod graph;
mod ground;
mod icp;
mod matching;
mod metrics;
mod neighbors;
mod pipeline;
mod ply;
mod ransac;
mod result;
mod rigid;

pub use error::{Error, Result};
pub use estimator::{
    Estimator, EstimatorKind, FeatureRegistration, Matches, match_with_distances, register_features,
};
pub use features::{
    FPFH_DIM, FpfhConfig, NormalConfig, NormalOrientation, compute_fpfh, compute_fpfh_with_normals,
    compute_normals, compute_normals_and_fpfh, estimate_normals,
};
pub use graph::{GraphConfig, GraphScoring, graph_from_correspondences};
pub use ground::{GroundConfig, ground_mask};
pub use icp::{IcpConfig, IcpMethod, RobustKernel, evaluate_registration, icp, icp_with_tree};
pub use matching::{
    Correspondence, FeatureNeighbor, FeatureView, Features, match_features, nearest_features,
    nearest_features_both, sample_uniform, sample_weighted,
};
pub use metrics::{
    PoseError, RecallSummary, SuccessCriterion, median, pose_error, recall, rre_deg,
    rre_deg_of_matrices, rte_m,
};
pub use pipeline::{
    Downsample, FpfhRegistration, FpfhRegistrationConfig, REFERENCE_SCAN_POINTS, StageTimings,
    fpfh_voxel_for, register_fpfh,
};
pub use ply::{SOURCE_COLOR, TARGET_COLOR, encode_aligned_pair_ply};
pub use ransac::{
    RansacConfig, RansacCriteria, feature_correspondences, ransac_from_correspondences,
    ransac_from_features,
};
pub use result::{Evaluation, Registration};
pub use rigid::{Similarity, fit_rigid, fit_similarity};

/// Internals exposed for `benches/` only (not part of the API; may change without notice).
#[doc(hidden)]
pub mod bench_internals {
    /// Hybrid (radius + max_nn) neighbour search of every point, over the grid; returns the
    /// total number of neighbours found.
    pub fn grid_hybrid_self(points: &[[f32; 3]], radius: f32, max_nn: usize) -> usize {
        crate::neighbors::hybrid_self(points, radius, max_nn)
            .indices
            .len()
    }
}
