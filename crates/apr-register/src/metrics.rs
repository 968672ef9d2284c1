//! Registration metrics of the APR evaluation (paper §5; docs/REFERENCES.md, the
//! registration-metrics row).
//!
//! * RRE = `arccos((tr(R_gtᵀ R) − 1) / 2)` in degrees, the cosine clamped to [−1, 1] after the
//!   estimate is projected onto SO(3): an R that is orthonormal only to about 1e-5 (as probreg's
//!   FilterReg returns) pushes `(tr − 1) / 2` above 1, which the clamp would read as exactly 0°;
//!   RTE = `‖t − t_gt‖` in metres.
//! * Success under a [`SuccessCriterion`]: `RRE < max_rre_deg` **and** `RTE < max_rte_m`
//!   (strict inequalities, as the reference). Named criteria of the paper: loose (5°, 2 m),
//!   normal (1.5°, 0.6 m), strict (0.5°, 0.3 m); any other via [`SuccessCriterion::custom`].
//! * Registration recall (RR) = successes / evaluated pairs, pooled over all pairs.
//!
//! **Two reporting conventions** for the mean errors, both in [`RecallSummary`]:
//! * *successful pairs* (`mean_*_successful`): means over the pairs that succeed under the
//!   criterion — how the paper's tables read;
//! * *per threshold* (`mean_*_under_threshold`): mean RRE over the pairs with RRE below the
//!   rotation threshold, and mean RTE over the pairs with RTE below the translation threshold,
//!   each filtered on its own — what the reference code (FCGF_APR, Predator_APR testers)
//!   computes.
//!
//! A pair with no estimate at all (e.g. [`crate::Error::NoValidHypothesis`]) is
//! [`PoseError::NO_ESTIMATE`]: infinite errors, counted as evaluated and failed.

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use crate::error::{Result, check_positive};
use apr_cloud::Pose;

/// Rotation and translation error of one estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseError {
    /// Relative rotation error \[deg\].
    pub rre_deg: f64,
    /// Relative translation error \[m\].
    pub rte_m: f64,
}

impl PoseError {
    /// The error of a pair for which the method produced no estimate.
    pub const NO_ESTIMATE: PoseError = PoseError {
        rre_deg: f64::INFINITY,
        rte_m: f64::INFINITY,
    };
}

/// RRE \[deg\] between two rotation matrices; `estimate` is projected onto SO(3) first.
pub fn rre_deg_of_matrices(estimate: &Matrix3<f64>, truth: &Matrix3<f64>) -> f64 {
    let r = apr_cloud::project_to_so3(estimate);
    let c = ((truth.transpose() * r).trace() - 1.0) / 2.0;
    c.clamp(-1.0, 1.0).acos().to_degrees()
}

/// RRE \[deg\] of an estimated pose against the ground truth.
pub fn rre_deg(estimate: &Pose, truth: &Pose) -> f64 {
    rre_deg_of_matrices(
        estimate.rotation.to_rotation_matrix().matrix(),
        truth.rotation.to_rotation_matrix().matrix(),
    )
}

/// RTE \[m\] of an estimated pose against the ground truth.
pub fn rte_m(estimate: &Pose, truth: &Pose) -> f64 {
    (estimate.translation.vector - truth.translation.vector).norm()
}

/// RRE and RTE of an estimate.
pub fn pose_error(estimate: &Pose, truth: &Pose) -> PoseError {
    PoseError {
        rre_deg: rre_deg(estimate, truth),
        rte_m: rte_m(estimate, truth),
    }
}

/// Thresholds for a successful registration (both must hold, strictly).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuccessCriterion {
    /// Rotation threshold \[deg\].
    pub max_rre_deg: f64,
    /// Translation threshold \[m\].
    pub max_rte_m: f64,
}

impl SuccessCriterion {
    /// Loose (5°, 2 m): the paper's Table 1 and the reference testers.
    pub const LOOSE: SuccessCriterion = SuccessCriterion {
        max_rre_deg: 5.0,
        max_rte_m: 2.0,
    };
    /// Normal (1.5°, 0.6 m): paper §5.
    pub const NORMAL: SuccessCriterion = SuccessCriterion {
        max_rre_deg: 1.5,
        max_rte_m: 0.6,
    };
    /// Strict (0.5°, 0.3 m): paper §5.
    pub const STRICT: SuccessCriterion = SuccessCriterion {
        max_rre_deg: 0.5,
        max_rte_m: 0.3,
    };
    /// The three named criteria with their names, loosest first.
    pub const NAMED: [(&'static str, SuccessCriterion); 3] = [
        ("loose", SuccessCriterion::LOOSE),
        ("normal", SuccessCriterion::NORMAL),
        ("strict", SuccessCriterion::STRICT),
    ];

    /// Any other thresholds (positive, finite).
    pub fn custom(max_rre_deg: f64, max_rte_m: f64) -> Result<Self> {
        check_positive("max_rre_deg", max_rre_deg)?;
        check_positive("max_rte_m", max_rte_m)?;
        Ok(SuccessCriterion {
            max_rre_deg,
            max_rte_m,
        })
    }

    /// Whether `e` is a success (`RRE < max_rre_deg` and `RTE < max_rte_m`; NaN fails).
    pub fn accepts(&self, e: &PoseError) -> bool {
        e.rre_deg < self.max_rre_deg && e.rte_m < self.max_rte_m
    }
}

/// Registration recall and mean errors of a set of pairs under one criterion (conventions in
/// the module docs). Means are `None` when no pair qualifies.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RecallSummary {
    /// The criterion.
    pub criterion: SuccessCriterion,
    /// Pairs evaluated.
    pub num_pairs: usize,
    /// Pairs accepted by the criterion.
    pub num_successful: usize,
    /// `num_successful / num_pairs` [0–1] (0 for no pairs).
    pub recall: f64,
    /// Mean RRE over the successful pairs \[deg\] (the paper's tables).
    pub mean_rre_deg_successful: Option<f64>,
    /// Mean RTE over the successful pairs \[m\] (the paper's tables).
    pub mean_rte_m_successful: Option<f64>,
    /// Median RRE over the successful pairs \[deg\] (the peers' tables).
    pub median_rre_deg_successful: Option<f64>,
    /// Median RTE over the successful pairs \[m\] (the peers' tables).
    pub median_rte_m_successful: Option<f64>,
    /// Mean RRE over the pairs with RRE below the rotation threshold \[deg\] (reference code).
    pub mean_rre_deg_under_threshold: Option<f64>,
    /// Mean RTE over the pairs with RTE below the translation threshold \[m\] (reference code).
    pub mean_rte_m_under_threshold: Option<f64>,
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// The median of `v` (the mean of the two middle values for an even count), `None` when empty.
pub fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

/// Recall and mean errors of `errors` (one per evaluated pair) under `criterion`.
pub fn recall(errors: &[PoseError], criterion: &SuccessCriterion) -> RecallSummary {
    let ok: Vec<&PoseError> = errors.iter().filter(|e| criterion.accepts(e)).collect();
    RecallSummary {
        criterion: *criterion,
        num_pairs: errors.len(),
        num_successful: ok.len(),
        recall: if errors.is_empty() {
            0.0
        } else {
            ok.len() as f64 / errors.len() as f64
        },
        mean_rre_deg_successful: mean(ok.iter().map(|e| e.rre_deg)),
        mean_rte_m_successful: mean(ok.iter().map(|e| e.rte_m)),
        median_rre_deg_successful: median(ok.iter().map(|e| e.rre_deg).collect()),
        median_rte_m_successful: median(ok.iter().map(|e| e.rte_m).collect()),
        mean_rre_deg_under_threshold: mean(
            errors
                .iter()
                .map(|e| e.rre_deg)
                .filter(|r| *r < criterion.max_rre_deg),
        ),
        mean_rte_m_under_threshold: mean(
            errors
                .iter()
                .map(|e| e.rte_m)
                .filter(|t| *t < criterion.max_rte_m),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn medians_of_odd_even_and_empty_lists() {
        assert_eq!(median(vec![]), None);
        assert_eq!(median(vec![3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), Some(2.5));
    }

    #[test]
    fn rre_and_rte_of_known_poses() {
        let truth = Pose::new(Vector3::new(1.0, 2.0, 3.0), Vector3::new(0.0, 0.0, 0.3));
        let est = Pose::new(
            Vector3::new(1.0, 2.0, 3.5),
            Vector3::new(0.0, 0.0, 0.3 + 2f64.to_radians()),
        );
        assert!((rre_deg(&est, &truth) - 2.0).abs() < 1e-9);
        assert!((rte_m(&est, &truth) - 0.5).abs() < 1e-12);
        assert_eq!(rre_deg(&truth, &truth), 0.0);
        // A flip reads 180°, not NaN (the cosine is clamped).
        let flip = Pose::new(
            Vector3::zeros(),
            Vector3::new(0.0, 0.0, std::f64::consts::PI),
        );
        assert!((rre_deg(&flip, &Pose::identity()) - 180.0).abs() < 1e-6);
    }

    #[test]
    fn non_orthonormal_estimates_are_projected_first() {
        // A scaled rotation would read exactly 0° after clamping without the projection.
        let truth = Matrix3::identity();
        let r = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 1f64.to_radians());
        let est = r.matrix() * 1.0001;
        assert!((rre_deg_of_matrices(&est, &truth) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn criteria_are_strict_and_named() {
        let c = SuccessCriterion::NORMAL;
        assert!(c.accepts(&PoseError {
            rre_deg: 1.49,
            rte_m: 0.59
        }));
        assert!(!c.accepts(&PoseError {
            rre_deg: 1.5,
            rte_m: 0.1
        }));
        assert!(!c.accepts(&PoseError {
            rre_deg: f64::NAN,
            rte_m: 0.1
        }));
        assert!(!c.accepts(&PoseError::NO_ESTIMATE));
        assert_eq!(SuccessCriterion::NAMED[2].1, SuccessCriterion::STRICT);
        assert!(SuccessCriterion::custom(0.0, 1.0).is_err());
        assert!(SuccessCriterion::custom(1.0, f64::INFINITY).is_err());
        assert_eq!(SuccessCriterion::custom(2.0, 1.0).unwrap().max_rte_m, 1.0);
    }

    #[test]
    fn both_reporting_conventions() {
        let e = |rre_deg, rte_m| PoseError { rre_deg, rte_m };
        let errors = [
            e(1.0, 0.1),
            e(3.0, 0.3),
            e(4.0, 5.0), // RRE under 5°, RTE over 2 m: fails, but counts in the RRE mean.
            e(10.0, 1.0), // RTE under 2 m, RRE over 5°: fails, counts in the RTE mean.
            PoseError::NO_ESTIMATE,
        ];
        let s = recall(&errors, &SuccessCriterion::LOOSE);
        assert_eq!(s.num_pairs, 5);
        assert_eq!(s.num_successful, 2);
        assert!((s.recall - 0.4).abs() < 1e-12);
        assert_eq!(s.mean_rre_deg_successful, Some(2.0));
        assert!((s.mean_rte_m_successful.unwrap() - 0.2).abs() < 1e-12);
        assert!((s.mean_rre_deg_under_threshold.unwrap() - 8.0 / 3.0).abs() < 1e-12);
        assert!((s.mean_rte_m_under_threshold.unwrap() - 1.4 / 3.0).abs() < 1e-12);
        assert_eq!(s.median_rre_deg_successful, Some(2.0));
        let none = recall(&[], &SuccessCriterion::STRICT);
        assert_eq!(none.recall, 0.0);
        assert_eq!(none.mean_rre_deg_successful, None);
    }
}
