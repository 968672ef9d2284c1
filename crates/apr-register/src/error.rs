//! The one error type of `apr-register`.
//!
//! Invalid input is an error; a poor registration is data (`Registration::converged == false`,
//! a low inlier ratio). The one error that is not about input is
//! [`Error::NoValidHypothesis`]: RANSAC drew hypotheses but none passed the checkers, so there
//! is no estimate at all (Open3D returns the identity in that case, indistinguishable from a
//! real result).

/// Errors of registration and evaluation.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A parameter outside its domain (non-positive distance, `ransac_n < 3`, …).
    #[error("invalid parameter `{name}` = {value}: {reason}")]
    InvalidParameter {
        /// Parameter name, as spelled in the config struct.
        name: &'static str,
        /// The offending value, formatted.
        value: String,
        /// Why it is rejected.
        reason: &'static str,
    },
    /// Two inputs that must have the same length do not.
    #[error("`{left}` has {left_len} entries but `{right}` has {right_len}")]
    LengthMismatch {
        /// First input.
        left: &'static str,
        /// Its length.
        left_len: usize,
        /// Second input.
        right: &'static str,
        /// Its length.
        right_len: usize,
    },
    /// Fewer items than the algorithm needs (points for a fit, correspondences for RANSAC).
    #[error("`{name}` has {got} entries; at least {need} are needed")]
    TooFew {
        /// What is too short.
        name: &'static str,
        /// How many there are.
        got: usize,
        /// How many are needed.
        need: usize,
    },
    /// A NaN or infinite value in an input.
    #[error("`{name}` has a non-finite value at entry {index}")]
    NonFinite {
        /// The input.
        name: &'static str,
        /// Index of the first offending entry (point, row or weight).
        index: usize,
    },
    /// A correspondence or sample index outside the point set it indexes.
    #[error("`{name}` entry {entry} refers to index {index}, but there are only {len}")]
    IndexOutOfRange {
        /// The input holding the index.
        name: &'static str,
        /// Position of the bad entry.
        entry: usize,
        /// The index.
        index: usize,
        /// Size of the indexed set.
        len: usize,
    },
    /// A feature matrix whose length is not rows × dimension.
    #[error("feature matrix `{name}` has {len} values, not a multiple of its dimension {dim}")]
    BadFeatureShape {
        /// The input.
        name: &'static str,
        /// Number of values.
        len: usize,
        /// Declared dimension.
        dim: usize,
    },
    /// Two feature matrices with different dimensions.
    #[error("source features have dimension {source_dim}, target features {target_dim}")]
    FeatureDimMismatch {
        /// Source dimension.
        source_dim: usize,
        /// Target dimension.
        target_dim: usize,
    },
    /// An algorithm that needs normals got a cloud without them.
    #[error("`{name}` has no normals; estimate them first (`estimate_normals`)")]
    MissingNormals {
        /// The cloud.
        name: &'static str,
    },
    /// The points of a rigid fit are degenerate (all weights zero, or all points equal).
    #[error("degenerate rigid fit: {reason}")]
    Degenerate {
        /// What is degenerate.
        reason: &'static str,
    },
    /// RANSAC ran `num_iterations` hypotheses and none passed the checkers: there is no
    /// estimate to return.
    #[error("RANSAC found no hypothesis passing the checkers in {num_iterations} iterations")]
    NoValidHypothesis {
        /// Hypotheses drawn.
        num_iterations: usize,
    },
    /// The estimator's best estimate has fewer inliers than a minimal sample (RANSAC:
    /// `ransac_n`; the graph estimator: 3): no subset of the correspondences as large as the
    /// one it was fitted to agrees with it, so there is no estimate to report.
    #[error(
        "{estimator}'s best estimate has {num_inliers} inliers, fewer than the {need} of a \
         minimal sample, after {num_iterations} hypotheses: the correspondences support no pose"
    )]
    Unsupported {
        /// The estimator (`RANSAC`, `the graph estimator`).
        estimator: &'static str,
        /// Inliers of the best estimate.
        num_inliers: usize,
        /// `ransac_n`.
        need: usize,
        /// Hypotheses scored.
        num_iterations: usize,
    },
    /// An error from `apr-cloud` (k-d tree construction, voxelization).
    #[error(transparent)]
    Cloud(#[from] apr_cloud::Error),
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn invalid(
        name: &'static str,
        value: impl std::fmt::Display,
        reason: &'static str,
    ) -> Self {
        Error::InvalidParameter {
            name,
            value: value.to_string(),
            reason,
        }
    }
}

/// `Ok` when `v` is a positive finite number.
pub(crate) fn check_positive(name: &'static str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(name, v, "must be positive and finite"))
    }
}

/// `Ok` when `v` is finite and not negative.
pub(crate) fn check_non_negative(name: &'static str, v: f64) -> Result<()> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(name, v, "must be finite and not negative"))
    }
}

/// `Ok` when every coordinate is finite.
pub(crate) fn check_points(name: &'static str, points: &[[f32; 3]]) -> Result<()> {
    match points.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
        None => Ok(()),
        Some(index) => Err(Error::NonFinite { name, index }),
    }
}

/// `Ok` when both slices have the same length.
pub(crate) fn check_same_len(
    left: &'static str,
    left_len: usize,
    right: &'static str,
    right_len: usize,
) -> Result<()> {
    if left_len == right_len {
        Ok(())
    } else {
        Err(Error::LengthMismatch {
            left,
            left_len,
            right,
            right_len,
        })
    }
}
