//! Iterative closest point, point-to-point and point-to-plane, with Open3D's loop
//! (`registration_icp`) and an optional robust kernel.
//!
//! Each iteration pairs every (transformed) source point with its nearest target point,
//! keeps the pairs closer than `max_correspondence_distance`, solves for an update and
//! composes it on the left (`T ← ΔT · T`). The run stops when both the inlier ratio and the
//! inlier RMSE change by less than `relative_fitness` / `relative_rmse` between two
//! iterations (absolute changes, despite Open3D's names), or after `max_iterations` updates.
//!
//! * Point-to-point: weighted Kabsch on the pairs ([`crate::rigid`]); Open3D's
//!   `TransformationEstimationPointToPoint(with_scaling = false)`.
//! * Point-to-plane: Gauss–Newton on `rᵢ = (sᵢ − tᵢ)·nᵢ` with `Jᵢ = [sᵢ × nᵢ, nᵢ]`, update
//!   `(α, β, γ, t)` mapped to `Rz(γ) Ry(β) Rx(α)` as Open3D's `TransformVector6dToMatrix4d`.
//!
//! With a robust kernel each pair is weighted by `w(r)` (Open3D's `RobustKernel` weights;
//! point-to-point uses `r = ‖sᵢ − tᵢ‖`). Sums are accumulated over fixed chunks and reduced in
//! order, so the result does not depend on the thread count.

use nalgebra::{Matrix6, Vector3, Vector6};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, check_non_negative, check_points, check_positive};
use crate::result::{Evaluation, Registration};
use crate::rigid::{Moments, pose_from_rt};
use apr_cloud::{KdTree, PointCloud, Pose};

/// The error ICP minimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IcpMethod {
    /// `Σ ‖T sᵢ − tᵢ‖²`.
    PointToPoint,
    /// `Σ ((T sᵢ − tᵢ)·nᵢ)²` with target normals `nᵢ`.
    PointToPlane,
}

/// Per-residual weights of iteratively reweighted least squares (Open3D's `RobustKernel`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum RobustKernel {
    /// Plain least squares (`w = 1`).
    L2,
    /// `w = 1` for `|r| ≤ k`, else `k / |r|`.
    Huber {
        /// Threshold \[m\].
        k: f64,
    },
    /// `w = 1 / (1 + (r / k)²)`.
    Cauchy {
        /// Scale \[m\].
        k: f64,
    },
    /// `w = k / (k + r²)²` (Geman–McClure).
    GemanMcClure {
        /// Scale \[m²\].
        k: f64,
    },
    /// `w = (1 − (r / k)²)²` for `|r| ≤ k`, else 0.
    Tukey {
        /// Cut-off \[m\].
        k: f64,
    },
}

impl RobustKernel {
    /// The weight of residual `r` \[m\].
    pub fn weight(&self, r: f64) -> f64 {
        match *self {
            RobustKernel::L2 => 1.0,
            RobustKernel::Huber { k } => {
                if r.abs() <= k {
                    1.0
                } else {
                    k / r.abs()
                }
            }
            RobustKernel::Cauchy { k } => 1.0 / (1.0 + (r / k).powi(2)),
            RobustKernel::GemanMcClure { k } => k / (k + r * r).powi(2),
            RobustKernel::Tukey { k } => {
                if r.abs() > k {
                    0.0
                } else {
                    (1.0 - (r / k).powi(2)).powi(2)
                }
            }
        }
    }

    fn validate(&self) -> Result<()> {
        match *self {
            RobustKernel::L2 => Ok(()),
            RobustKernel::Huber { k }
            | RobustKernel::Cauchy { k }
            | RobustKernel::GemanMcClure { k }
            | RobustKernel::Tukey { k } => check_positive("kernel.k", k),
        }
    }
}

/// ICP parameters. Defaults: the ICP refinement of the FPFH baseline (docs/REFERENCES.md;
/// point-to-plane, 0.6 m, `ICPConvergenceCriteria(1e-6, 1e-6, 50)`; Open3D's own default cap
/// is 30).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IcpConfig {
    /// Pairs farther apart than this are ignored \[m\]. Default 0.6 (2 × voxel).
    pub max_correspondence_distance: f64,
    /// Error metric. Default point-to-plane.
    pub method: IcpMethod,
    /// Robust kernel. Default none (L2), as Open3D.
    pub kernel: RobustKernel,
    /// Stop when the inlier ratio changes by less than this \[ratio\]. Default 1e-6.
    pub relative_fitness: f64,
    /// … and the inlier RMSE by less than this \[m\]. Default 1e-6.
    pub relative_rmse: f64,
    /// Update cap \[count\], at least 1. Default 50.
    pub max_iterations: usize,
}

impl Default for IcpConfig {
    fn default() -> Self {
        IcpConfig {
            max_correspondence_distance: 0.6,
            method: IcpMethod::PointToPlane,
            kernel: RobustKernel::L2,
            relative_fitness: 1e-6,
            relative_rmse: 1e-6,
            max_iterations: 50,
        }
    }
}

impl IcpConfig {
    /// Checks every field (the errors name the field).
    pub fn validate(&self) -> Result<()> {
        check_positive(
            "max_correspondence_distance",
            self.max_correspondence_distance,
        )?;
        check_non_negative("relative_fitness", self.relative_fitness)?;
        check_non_negative("relative_rmse", self.relative_rmse)?;
        if self.max_iterations == 0 {
            return Err(Error::invalid("max_iterations", 0, "must be at least 1"));
        }
        self.kernel.validate()
    }
}

/// Pairs of one ICP iteration: `(source index, target index, squared distance)`.
fn pair_up(
    source: &[[f32; 3]],
    tree: &KdTree,
    pose: &Pose,
    max_dist: f64,
) -> (Vec<(u32, u32, f32)>, Evaluation) {
    let moved: Vec<[f32; 3]> = source
        .par_iter()
        .with_min_len(2048)
        .map(|p| apr_cloud::transform_point(p, pose))
        .collect();
    let nn = tree.nearest_batch(&moved).unwrap_or_default();
    let r2 = (max_dist * max_dist) as f32;
    let pairs: Vec<(u32, u32, f32)> = nn
        .iter()
        .enumerate()
        .filter(|(_, n)| n.distance_sq < r2)
        .map(|(i, n)| (i as u32, n.index, n.distance_sq))
        .collect();
    let err: f64 = pairs.iter().map(|p| p.2 as f64).sum();
    let num_inliers = pairs.len();
    let eval = Evaluation {
        num_points: source.len(),
        num_inliers,
        inlier_ratio: if source.is_empty() {
            0.0
        } else {
            num_inliers as f64 / source.len() as f64
        },
        inlier_rmse: if num_inliers > 0 {
            (err / num_inliers as f64).sqrt()
        } else {
            0.0
        },
    };
    (pairs, eval)
}

/// How well `target_from_source` aligns `source` to `target`: every source point paired with
/// its nearest target point, inliers closer than `max_correspondence_distance` \[m\] (Open3D's
/// `evaluate_registration`).
pub fn evaluate_registration(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    max_correspondence_distance: f64,
    target_from_source: &Pose,
) -> Result<Evaluation> {
    check_positive("max_correspondence_distance", max_correspondence_distance)?;
    check_points("source", source)?;
    let tree = KdTree::new(target)?;
    Ok(pair_up(
        source,
        &tree,
        target_from_source,
        max_correspondence_distance,
    )
    .1)
}

/// Pairs per chunk of the ordered parallel reductions.
const CHUNK: usize = 2048;

fn v3(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

/// One update `ΔT` (applied on the left of the current pose), or `None` when the system is
/// degenerate.
fn solve_update(
    moved: &[Vector3<f64>],
    target: &[[f32; 3]],
    normals: Option<&[[f32; 3]]>,
    pairs: &[(u32, u32, f32)],
    cfg: &IcpConfig,
) -> Option<Pose> {
    match (cfg.method, normals) {
        (IcpMethod::PointToPlane, Some(normals)) => {
            let partial: Vec<(Matrix6<f64>, Vector6<f64>)> = pairs
                .par_chunks(CHUNK)
                .map(|chunk| {
                    let mut jtj = Matrix6::<f64>::zeros();
                    let mut jtr = Vector6::<f64>::zeros();
                    for &(i, j, _) in chunk {
                        let s = moved[i as usize];
                        let t = v3(&target[j as usize]);
                        let n = v3(&normals[j as usize]);
                        let r = (s - t).dot(&n);
                        let w = cfg.kernel.weight(r);
                        let c = s.cross(&n);
                        let jr = Vector6::new(c.x, c.y, c.z, n.x, n.y, n.z);
                        jtj += jr * jr.transpose() * w;
                        jtr += jr * (r * w);
                    }
                    (jtj, jtr)
                })
                .collect();
            let (mut jtj, mut jtr) = (Matrix6::<f64>::zeros(), Vector6::<f64>::zeros());
            for (a, b) in &partial {
                jtj += a;
                jtr += b;
            }
            let x = jtj.cholesky()?.solve(&(-jtr));
            if !x.iter().all(|v| v.is_finite()) {
                return None;
            }
            let rot = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), x[2])
                * nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), x[1])
                * nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), x[0]);
            Some(pose_from_rt(rot.matrix(), &Vector3::new(x[3], x[4], x[5])))
        }
        _ => {
            let partial: Vec<Moments> = pairs
                .par_chunks(CHUNK)
                .map(|chunk| {
                    let mut m = Moments::default();
                    for &(i, j, d2) in chunk {
                        let w = cfg.kernel.weight((d2 as f64).sqrt());
                        m.add(&moved[i as usize], &v3(&target[j as usize]), w);
                    }
                    m
                })
                .collect();
            let mut m = Moments::default();
            for p in &partial {
                m.merge(p);
            }
            m.solve(false).ok().map(|s| s.target_from_source)
        }
    }
}

/// ICP from `init` (see the module docs). Point-to-plane needs target normals
/// ([`Error::MissingNormals`] otherwise).
///
/// Errors also on an invalid config or non-finite points. Too few pairs to solve (fewer than
/// 6 for point-to-plane, 3 for point-to-point) or a singular system end the run with
/// `converged: false` and the last pose.
pub fn icp(
    source: &PointCloud,
    target: &PointCloud,
    init: &Pose,
    cfg: &IcpConfig,
) -> Result<Registration> {
    cfg.validate()?;
    let normals = match cfg.method {
        IcpMethod::PointToPlane => Some(
            target
                .normals()
                .ok_or(Error::MissingNormals { name: "target" })?,
        ),
        IcpMethod::PointToPoint => None,
    };
    check_points("source", source.positions())?;
    let tree = KdTree::new(target.positions())?;
    icp_with_tree(
        source.positions(),
        target.positions(),
        normals,
        &tree,
        init,
        cfg,
    )
}

/// [`icp`] against a prebuilt tree of `target` (reuse it across many sources). `target_normals`
/// is required for point-to-plane.
pub fn icp_with_tree(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    target_normals: Option<&[[f32; 3]]>,
    target_tree: &KdTree,
    init: &Pose,
    cfg: &IcpConfig,
) -> Result<Registration> {
    cfg.validate()?;
    crate::error::check_same_len("target", target.len(), "target tree", target_tree.len())?;
    if let Some(n) = target_normals {
        crate::error::check_same_len("target", target.len(), "target normals", n.len())?;
        check_points("target normals", n)?;
    } else if cfg.method == IcpMethod::PointToPlane {
        return Err(Error::MissingNormals { name: "target" });
    }
    check_points("source", source)?;
    let min_pairs = match cfg.method {
        IcpMethod::PointToPlane => 6,
        IcpMethod::PointToPoint => 3,
    };
    let max_dist = cfg.max_correspondence_distance;
    let mut pose = *init;
    let (mut pairs, mut eval) = pair_up(source, target_tree, &pose, max_dist);
    let mut num_iterations = 0;
    let mut converged = false;
    for _ in 0..cfg.max_iterations {
        if pairs.len() < min_pairs {
            break;
        }
        let moved: Vec<Vector3<f64>> = source
            .par_iter()
            .with_min_len(2048)
            .map(|p| pose * nalgebra::Point3::from(v3(p)))
            .map(|p| p.coords)
            .collect();
        let Some(update) = solve_update(&moved, target, target_normals, &pairs, cfg) else {
            break;
        };
        pose = update * pose;
        num_iterations += 1;
        let previous = eval;
        (pairs, eval) = pair_up(source, target_tree, &pose, max_dist);
        if (previous.inlier_ratio - eval.inlier_ratio).abs() < cfg.relative_fitness
            && (previous.inlier_rmse - eval.inlier_rmse).abs() < cfg.relative_rmse
        {
            converged = true;
            break;
        }
    }
    tracing::debug!(
        num_iterations,
        converged,
        inlier_rmse = eval.inlier_rmse,
        "ICP finished"
    );
    Ok(Registration {
        target_from_source: pose,
        num_correspondences: source.len(),
        num_inliers: eval.num_inliers,
        inlier_ratio: eval.inlier_ratio,
        inlier_rmse: eval.inlier_rmse,
        num_iterations,
        converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_weights_match_open3d() {
        assert_eq!(RobustKernel::L2.weight(3.0), 1.0);
        assert_eq!(RobustKernel::Huber { k: 1.0 }.weight(0.5), 1.0);
        assert_eq!(RobustKernel::Huber { k: 1.0 }.weight(-4.0), 0.25);
        assert_eq!(RobustKernel::Cauchy { k: 2.0 }.weight(2.0), 0.5);
        assert_eq!(RobustKernel::Tukey { k: 1.0 }.weight(1.5), 0.0);
        assert!((RobustKernel::Tukey { k: 2.0 }.weight(1.0) - 0.5625).abs() < 1e-12);
        assert!((RobustKernel::GemanMcClure { k: 1.0 }.weight(1.0) - 0.25).abs() < 1e-12);
    }

    #[test]
    fn config_validation_names_the_field() {
        let mut c = IcpConfig::default();
        c.validate().unwrap();
        c.max_correspondence_distance = -1.0;
        assert!(matches!(
            c.validate(),
            Err(Error::InvalidParameter {
                name: "max_correspondence_distance",
                ..
            })
        ));
        let c = IcpConfig {
            kernel: RobustKernel::Huber { k: 0.0 },
            ..Default::default()
        };
        assert!(matches!(
            c.validate(),
            Err(Error::InvalidParameter {
                name: "kernel.k",
                ..
            })
        ));
        let c = IcpConfig {
            relative_rmse: f64::NAN,
            ..Default::default()
        };
        assert!(c.validate().is_err());
        let c: IcpConfig =
            toml::from_str("method = \"point_to_point\"\nkernel = { huber = { k = 0.1 } }")
                .unwrap();
        assert_eq!(c.method, IcpMethod::PointToPoint);
        assert_eq!(c.kernel, RobustKernel::Huber { k: 0.1 });
        assert!(toml::from_str::<IcpConfig>("max_iteration = 3").is_err());
    }
}
