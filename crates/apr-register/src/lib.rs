//! Registration of two LiDAR scans, usable on its own: normals, FPFH, correspondences in
//! any feature space, two global estimators (RANSAC and a correspondence graph), ICP, and the
//! metrics of the APR evaluation.
//!
//! ```
//! use apr_cloud::io::read_kitti_bin;
//! use apr_register::{FpfhRegistrationConfig, SuccessCriterion, pose_error, register_fpfh};
//! # use apr_cloud::{PointCloud, Pose, io::write_kitti_bin};
//! # use rand::{RngExt, SeedableRng};
//! #
//! # // Two scans of a synthetic street (ground, recessed house fronts, boxes), every other point
//! # // each; the source seen from 2 m further along and turned by 0.2 rad. Written as KITTI
//! # // `.bin` files to a temporary folder.
//! # let dir = std::env::temp_dir().join(format!("apr-register-doctest-{}", std::process::id()));
//! # std::fs::create_dir_all(&dir)?;
//! # let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
//! # let mut world: Vec<[f32; 3]> = Vec::new();
//! # let mut patch = |o: [f32; 3], a: [f32; 3], b: [f32; 3]| {
//! #     let c = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
//! #     let area = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
//! #     for _ in 0..(area * 16.0) as usize {
//! #         let (u, v): (f32, f32) = (rng.random_range(0.0..1.0), rng.random_range(0.0..1.0));
//! #         world.push(std::array::from_fn(|k| o[k] + u * a[k] + v * b[k]));
//! #     }
//! # };
//! # patch([-20.0, -8.0, -1.7], [40.0, 0.0, 0.4], [0.0, 16.0, 0.0]);
//! # for k in 0..8 {
//! #     let (x, d) = (-20.0 + 5.0 * k as f32, [0.0, 0.8, 0.3, 1.5, 0.0, 0.6, 1.1, 0.2][k]);
//! #     patch([x, 8.0 + d, -1.7], [5.0, 0.0, 0.0], [0.0, 0.0, 6.0]);
//! #     patch([x, -8.0 - 0.7 * d, -1.7], [5.0, 0.0, 0.0], [0.0, 0.0, 6.0]);
//! # }
//! # let boxes = [(-12.0, 3.0, 1.0, 1.5), (-4.0, -4.0, 2.0, 1.0), (5.0, 2.0, 0.8, 1.8), (13.0, -3.0, 1.5, 1.2)];
//! # for (cx, cy, w, h) in boxes {
//! #     patch([cx - w, cy - w, -1.7], [2.0 * w, 0.0, 0.0], [0.0, 0.0, h]);
//! #     patch([cx - w, cy + w, -1.7], [2.0 * w, 0.0, 0.0], [0.0, 0.0, h]);
//! #     patch([cx - w, cy - w, -1.7], [0.0, 2.0 * w, 0.0], [0.0, 0.0, h]);
//! #     patch([cx + w, cy - w, -1.7], [0.0, 2.0 * w, 0.0], [0.0, 0.0, h]);
//! #     patch([cx - w, cy - w, h - 1.7], [2.0 * w, 0.0, 0.0], [0.0, 2.0 * w, 0.0]);
//! # }
//! # let truth = Pose::new([2.0, 0.3, 0.0].into(), [0.0, 0.0, 0.2].into());
//! # let mut source: Vec<[f32; 3]> = world.iter().step_by(2).copied().collect();
//! # apr_cloud::transform_points(&mut source, &truth.inverse());
//! # let target: Vec<[f32; 3]> = world.iter().skip(1).step_by(2).copied().collect();
//! # write_kitti_bin(&dir.join("000010.bin"), &PointCloud::new(source))?;
//! # write_kitti_bin(&dir.join("000000.bin"), &PointCloud::new(target))?;
//! let source = read_kitti_bin(&dir.join("000010.bin"))?;
//! let target = read_kitti_bin(&dir.join("000000.bin"))?;
//! let out = register_fpfh(&source, &target, &FpfhRegistrationConfig::default())?;
//! println!("{}\n{}", out.registration.target_from_source.to_homogeneous(), out.registration);
//! // `truth`: the pair's ground-truth `target_from_source` (from the dataset's poses).
//! let ok = SuccessCriterion::STRICT.accepts(&pose_error(&out.registration.target_from_source, &truth));
//! assert!(ok);
//! # std::fs::remove_dir_all(&dir)?;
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

mod cpu;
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
