//! Closed-form rigid and similarity fits: weighted Kabsch (1976) / Umeyama (1991).
//!
//! Given pairs `(sᵢ, tᵢ)` and weights `wᵢ ≥ 0`, the fit minimises `Σ wᵢ ‖s·R sᵢ + t − tᵢ‖²`
//! over rotations `R`, translations `t` and (for [`fit_similarity`]) a scale `s`. With
//! centroids `s̄, t̄` and `H = Σ wᵢ (sᵢ − s̄)(tᵢ − t̄)ᵀ = U Σ Vᵀ`, the rotation is
//! `R = V diag(1, 1, d) Uᵀ` with `d = sign det(V Uᵀ)`: the **reflection guard**, which keeps
//! `det R = +1` even for mirrored or planar inputs, so every estimate lies on SO(3).
//! Umeyama's scale is `s = (σ₁ + σ₂ + d σ₃) / Σ wᵢ ‖sᵢ − s̄‖²`.
//!
//! Arithmetic is `f64`; points come in as `f32` (`[f32; 3]`, the workspace's point type).

use nalgebra::{Matrix3, Translation3, UnitQuaternion, Vector3};

use crate::error::{Error, Result, check_points, check_same_len};
use apr_cloud::Pose;

/// A similarity transform: `p_target = scale · R p_source + t` with the rotation and
/// translation in `target_from_source`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    /// Rotation and translation.
    pub target_from_source: Pose,
    /// Isotropic scale (1 for a rigid motion).
    pub scale: f64,
}

/// The rigid motion that best maps `source[i]` onto `target[i]` in the weighted
/// least-squares sense (weighted Kabsch with the reflection guard).
///
/// `weights` (one per pair, `≥ 0`, finite) default to 1. Errors: mismatched lengths, fewer
/// than 3 pairs, non-finite values, negative weights, or all weights zero.
pub fn fit_rigid(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    weights: Option<&[f64]>,
) -> Result<Pose> {
    Ok(fit(source, target, weights, false)?.target_from_source)
}

/// The similarity (rotation, translation, isotropic scale) that best maps `source[i]` onto
/// `target[i]` (Umeyama 1991 with weights). Same errors as [`fit_rigid`], plus
/// [`Error::Degenerate`] when all source points coincide (the scale is undefined).
pub fn fit_similarity(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    weights: Option<&[f64]>,
) -> Result<Similarity> {
    fit(source, target, weights, true)
}

fn fit(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    weights: Option<&[f64]>,
    with_scale: bool,
) -> Result<Similarity> {
    check_same_len("source", source.len(), "target", target.len())?;
    if source.len() < 3 {
        return Err(Error::TooFew {
            name: "source",
            got: source.len(),
            need: 3,
        });
    }
    check_points("source", source)?;
    check_points("target", target)?;
    if let Some(w) = weights {
        check_same_len("weights", w.len(), "source", source.len())?;
        if let Some(index) = w.iter().position(|x| !x.is_finite() || *x < 0.0) {
            return Err(Error::NonFinite {
                name: "weights",
                index,
            });
        }
    }
    let v = |p: &[f32; 3]| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    let w_of = |i: usize| weights.map_or(1.0, |w| w[i]);
    let mut acc = Moments::default();
    for i in 0..source.len() {
        acc.add(&v(&source[i]), &v(&target[i]), w_of(i));
    }
    acc.solve(with_scale)
}

/// Weighted first and second moments of point pairs, accumulated in one pass.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Moments {
    sum_w: f64,
    sum_s: Vector3<f64>,
    sum_t: Vector3<f64>,
    /// Σ w s tᵀ
    sum_st: Matrix3<f64>,
    /// Σ w ‖s‖²
    sum_ss: f64,
}

impl Default for Moments {
    fn default() -> Self {
        Moments {
            sum_w: 0.0,
            sum_s: Vector3::zeros(),
            sum_t: Vector3::zeros(),
            sum_st: Matrix3::zeros(),
            sum_ss: 0.0,
        }
    }
}

impl Moments {
    #[inline]
    pub(crate) fn add(&mut self, s: &Vector3<f64>, t: &Vector3<f64>, w: f64) {
        self.sum_w += w;
        self.sum_s += s * w;
        self.sum_t += t * w;
        self.sum_st += (s * w) * t.transpose();
        self.sum_ss += w * s.norm_squared();
    }

    /// Merges another accumulator (for ordered parallel reductions).
    pub(crate) fn merge(&mut self, o: &Moments) {
        self.sum_w += o.sum_w;
        self.sum_s += o.sum_s;
        self.sum_t += o.sum_t;
        self.sum_st += o.sum_st;
        self.sum_ss += o.sum_ss;
    }

    /// The weighted Kabsch / Umeyama solution.
    pub(crate) fn solve(&self, with_scale: bool) -> Result<Similarity> {
        if self.sum_w <= 0.0 {
            return Err(Error::Degenerate {
                reason: "all weights are zero",
            });
        }
        let cs = self.sum_s / self.sum_w;
        let ct = self.sum_t / self.sum_w;
        // H = Σ w (s − s̄)(t − t̄)ᵀ = Σ w s tᵀ − W s̄ t̄ᵀ
        let h = self.sum_st - (cs * ct.transpose()) * self.sum_w;
        let svd = h.svd(true, true);
        let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
            return Err(Error::Degenerate {
                reason: "SVD did not converge",
            });
        };
        // The rotation is determined only when the cross-covariance has rank ≥ 2: points on one
        // line (or all at one place) leave the rotation about that line free, and any answer
        // would be an arbitrary one reported as a fit.
        let mut sv: Vec<f64> = svd.singular_values.iter().copied().collect();
        sv.sort_by(|a, b| b.total_cmp(a));
        // (NaN singular values count as undetermined too.)
        let determined = sv[1] > 1e-9 * sv[0];
        if !determined {
            return Err(Error::Degenerate {
                reason: "the points are collinear or coincide: the rotation about their line is undetermined",
            });
        }
        let vu = vt.transpose() * u.transpose();
        let d = if vu.determinant() < 0.0 { -1.0 } else { 1.0 };
        let r = vt.transpose() * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
        let scale = if with_scale {
            let var_s = self.sum_ss - self.sum_w * cs.norm_squared();
            if var_s <= f64::EPSILON * self.sum_ss.max(1.0) {
                return Err(Error::Degenerate {
                    reason: "all source points coincide, the scale is undefined",
                });
            }
            let sv = svd.singular_values;
            (sv[0] + sv[1] + d * sv[2]) / var_s
        } else {
            1.0
        };
        let t = ct - r * cs * scale;
        Ok(Similarity {
            target_from_source: pose_from_rt(&r, &t),
            scale,
        })
    }
}

/// A pose from a rotation matrix (projected onto SO(3) through the quaternion) and a
/// translation.
pub(crate) fn pose_from_rt(r: &Matrix3<f64>, t: &Vector3<f64>) -> Pose {
    let rot = nalgebra::Rotation3::from_matrix_unchecked(*r);
    Pose::from_parts(
        Translation3::from(*t),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// Unweighted Kabsch on a handful of pairs already in `f64`, for RANSAC hypotheses: no input
/// checks, `None` when the SVD fails.
#[inline]
pub(crate) fn fit_rigid_minimal(source: &[Vector3<f64>], target: &[Vector3<f64>]) -> Option<Pose> {
    let mut acc = Moments::default();
    for (s, t) in source.iter().zip(target) {
        acc.add(s, t, 1.0);
    }
    acc.solve(false).ok().map(|s| s.target_from_source)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn random_pose(rng: &mut rand_chacha::ChaCha8Rng) -> Pose {
        Pose::new(
            Vector3::new(
                rng.random_range(-10.0..10.0),
                rng.random_range(-10.0..10.0),
                rng.random_range(-2.0..2.0),
            ),
            Vector3::new(
                rng.random_range(-1.5..1.5),
                rng.random_range(-1.5..1.5),
                rng.random_range(-1.5..1.5),
            ),
        )
    }

    fn apply(p: &Pose, s: f64, x: &[f32; 3]) -> [f32; 3] {
        let q = p.rotation * Vector3::new(x[0] as f64, x[1] as f64, x[2] as f64) * s
            + p.translation.vector;
        [q.x as f32, q.y as f32, q.z as f32]
    }

    #[test]
    fn recovers_random_rigid_motions_exactly() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for _ in 0..20 {
            let pose = random_pose(&mut rng);
            let src: Vec<[f32; 3]> = (0..50)
                .map(|_| std::array::from_fn(|_| rng.random_range(-20.0..20.0)))
                .collect();
            let tgt: Vec<[f32; 3]> = src.iter().map(|p| apply(&pose, 1.0, p)).collect();
            let est = fit_rigid(&src, &tgt, None).unwrap();
            let dr = (est.rotation.inverse() * pose.rotation).angle();
            let dt = (est.translation.vector - pose.translation.vector).norm();
            assert!(dr < 1e-5 && dt < 1e-4, "dr {dr} dt {dt}");
        }
    }

    #[test]
    fn weights_select_the_weighted_pairs() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
        let pose = random_pose(&mut rng);
        let src: Vec<[f32; 3]> = (0..40)
            .map(|_| std::array::from_fn(|_| rng.random_range(-5.0..5.0)))
            .collect();
        let mut tgt: Vec<[f32; 3]> = src.iter().map(|p| apply(&pose, 1.0, p)).collect();
        // Corrupt the second half and give it zero weight.
        for t in &mut tgt[20..] {
            t[0] += 30.0;
        }
        let w: Vec<f64> = (0..40).map(|i| if i < 20 { 1.0 } else { 0.0 }).collect();
        let est = fit_rigid(&src, &tgt, Some(&w)).unwrap();
        assert!((est.translation.vector - pose.translation.vector).norm() < 1e-4);
        let unweighted = fit_rigid(&src, &tgt, None).unwrap();
        assert!((unweighted.translation.vector - pose.translation.vector).norm() > 1.0);
    }

    #[test]
    fn reflection_guard_keeps_a_proper_rotation() {
        // Target is the mirror image of the source: the unguarded solution has det −1.
        let src: Vec<[f32; 3]> = vec![
            [1.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [0.0, 0.0, 3.0],
            [1.0, 1.0, 1.0],
        ];
        let tgt: Vec<[f32; 3]> = src.iter().map(|p| [-p[0], p[1], p[2]]).collect();
        let est = fit_rigid(&src, &tgt, None).unwrap();
        let r = est.rotation.to_rotation_matrix().into_inner();
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        assert!(((r.transpose() * r) - Matrix3::identity()).abs().max() < 1e-12);
    }

    #[test]
    fn umeyama_recovers_scale() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let pose = random_pose(&mut rng);
        let src: Vec<[f32; 3]> = (0..30)
            .map(|_| std::array::from_fn(|_| rng.random_range(-5.0..5.0)))
            .collect();
        let tgt: Vec<[f32; 3]> = src.iter().map(|p| apply(&pose, 1.5, p)).collect();
        let s = fit_similarity(&src, &tgt, None).unwrap();
        assert!((s.scale - 1.5).abs() < 1e-5, "scale {}", s.scale);
        assert!((s.target_from_source.translation.vector - pose.translation.vector).norm() < 1e-3);
    }

    #[test]
    fn invalid_inputs_are_errors() {
        let p = [[0.0f32; 3]; 4];
        assert!(matches!(
            fit_rigid(&p, &p[..3], None),
            Err(Error::LengthMismatch { .. })
        ));
        assert!(matches!(
            fit_rigid(&p[..2], &p[..2], None),
            Err(Error::TooFew { need: 3, .. })
        ));
        let mut q = p;
        q[1][2] = f32::NAN;
        assert!(matches!(
            fit_rigid(&q, &p, None),
            Err(Error::NonFinite {
                name: "source",
                index: 1
            })
        ));
        assert!(matches!(
            fit_rigid(&p, &p, Some(&[1.0, -1.0, 1.0, 1.0])),
            Err(Error::NonFinite {
                name: "weights",
                index: 1
            })
        ));
        assert!(matches!(
            fit_rigid(&p, &p, Some(&[0.0; 4])),
            Err(Error::Degenerate { .. })
        ));
        assert!(matches!(
            fit_similarity(&p, &p, None),
            Err(Error::Degenerate { .. })
        ));
    }
}
