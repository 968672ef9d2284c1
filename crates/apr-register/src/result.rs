//! The one result type of every registration algorithm, and the evaluation of a given pose.

use apr_cloud::Pose;

/// The outcome of a registration algorithm (RANSAC or ICP). Every field has one meaning for
/// every algorithm (unlike Open3D's `fitness_`, which is a different ratio for RANSAC and ICP).
///
/// *Putative correspondences* are the pairs the estimator scores: for RANSAC the feature
/// matches it was given; for ICP every source point paired with its nearest target point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Registration {
    /// The estimate: maps source coordinates into the target frame.
    pub target_from_source: Pose,
    /// Number of putative correspondences scored.
    pub num_correspondences: usize,
    /// Putative correspondences with `‖T s − t‖ < max_correspondence_distance` under the
    /// estimate.
    pub num_inliers: usize,
    /// `num_inliers / num_correspondences` (0 when there are none).
    pub inlier_ratio: f64,
    /// Root mean square of `‖T s − t‖` over the inliers \[m\] (0 when there are none).
    pub inlier_rmse: f64,
    /// RANSAC: hypotheses drawn; ICP: iterations run (pose updates).
    pub num_iterations: usize,
    /// Whether the algorithm's own stopping rule ended the run before its iteration cap
    /// (RANSAC: the confidence or max-validation rule; ICP: the relative fitness and RMSE
    /// criteria). `false` means the cap was reached, not that the estimate is wrong.
    pub converged: bool,
}

/// How well a given pose aligns two clouds (Open3D's `evaluate_registration`): every source
/// point is paired with its nearest target point after the transform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evaluation {
    /// Number of source points.
    pub num_points: usize,
    /// Source points whose nearest target point is closer than the distance threshold.
    pub num_inliers: usize,
    /// `num_inliers / num_points` (Open3D's ICP `fitness`; 0 for an empty source).
    pub inlier_ratio: f64,
    /// Root mean square distance over the inliers \[m\] (0 when there are none).
    pub inlier_rmse: f64,
}

impl std::fmt::Display for Registration {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} / {} inliers ({:.2} %), inlier RMSE {:.4} m, {} iterations{}",
            self.num_inliers,
            self.num_correspondences,
            100.0 * self.inlier_ratio,
            self.inlier_rmse,
            self.num_iterations,
            if self.converged { ", converged" } else { "" }
        )
    }
}
