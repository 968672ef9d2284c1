//! The Chamfer distance of APR (paper Eq. (1); chamferdist 1.0.x semantics, as FCGF_APR's
//! `chamfer_distance` in `lib/complement_trainer.py` calls it):
//!
//! `CD(A, B) = 1/|A| Σ_{a∈A} min_{b∈B} ‖a − b‖² + 1/|B| Σ_{b∈B} min_{a∈A} ‖a − b‖²`
//!
//! — squared distances, both directions, each averaged over its own set. Nearest neighbours
//! come from `apr_cloud::KdTree` (exact, `f32`) and carry no gradient; the distances are then
//! recomputed from the tensors with `index_select`, so the gradient flows to both point sets
//! exactly as through the reference's KNN (which also does not differentiate the argmin). No
//! square root is taken, so coincident points have a finite (zero) gradient.

use apr_cloud::KdTree;
use candle_core::{DType, Device, Tensor};

use crate::{Error, Result};

/// A fixed point set (the aggregated point cloud) with its k-d tree and tensor, for repeated
/// [`chamfer_distance_to`] calls.
#[derive(Debug, Clone)]
pub struct ChamferTarget {
    points: Vec<[f32; 3]>,
    tree: KdTree,
    tensor: Tensor,
}

impl ChamferTarget {
    /// Indexes `points` \[m\]; the tensor is `[M, 3]` of `dtype` on `device`. Fails on an empty
    /// set and on non-finite coordinates.
    pub fn new(points: &[[f32; 3]], dtype: DType, device: &Device) -> Result<ChamferTarget> {
        if points.is_empty() {
            return Err(Error::EmptyPointSet {
                what: "Chamfer target",
            });
        }
        if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
            return Err(Error::NonFinitePoint {
                what: "Chamfer target",
                index: i,
                value: points[i].map(f64::from),
            });
        }
        let tree = KdTree::new(points)?;
        let flat: Vec<f32> = points.iter().flatten().copied().collect();
        let tensor = Tensor::from_vec(flat, (points.len(), 3), device)?.to_dtype(dtype)?;
        Ok(ChamferTarget {
            points: points.to_vec(),
            tree,
            tensor,
        })
    }

    /// The points \[m\].
    pub fn points(&self) -> &[[f32; 3]] {
        &self.points
    }

    /// The points as a `[M, 3]` tensor.
    pub fn tensor(&self) -> &Tensor {
        &self.tensor
    }

    /// Number of points `M`.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always `false` (an empty target is rejected by [`ChamferTarget::new`]).
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// The points of an `[N, 3]` tensor as `f32`, or `None` when one is not finite.
fn points_of(t: &Tensor, what: &'static str) -> Result<Option<Vec<[f32; 3]>>> {
    let d = t.dims();
    if d.len() != 2 || d[1] != 3 {
        return Err(Error::shape(what, "[N, 3]", d));
    }
    if d[0] == 0 {
        return Err(Error::EmptyPointSet { what });
    }
    let flat = t
        .detach()
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    if !flat.iter().all(|v| v.is_finite()) {
        return Ok(None);
    }
    Ok(Some(
        flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
    ))
}

/// `mean_i ‖a_i − b_{nn(i)}‖²`, differentiable in `a` and `b`.
fn directed(a: &Tensor, b: &Tensor, nn: Vec<u32>) -> Result<Tensor> {
    let idx = Tensor::from_vec(nn, a.dim(0)?, a.device())?;
    Ok((a - b.index_select(&idx, 0)?)?.sqr()?.sum(1)?.mean(0)?)
}

fn nearest_indices(tree: &KdTree, queries: &[[f32; 3]]) -> Vec<u32> {
    tree.nearest_batch(queries)
        .map(|v| v.into_iter().map(|n| n.index).collect())
        .unwrap_or_default()
}

fn nan_like(t: &Tensor) -> Result<Tensor> {
    Ok(Tensor::new(f64::NAN, t.device())?.to_dtype(t.dtype())?)
}

/// The Chamfer distance between two point sets \[m²\], differentiable in both.
///
/// Non-finite coordinates give a NaN loss (what the reference's Chamfer gives), so a training
/// loop that skips non-finite losses also skips a diverged step; an empty set is an error.
///
/// # Shapes
/// * `a`: `[N, 3]`, `b`: `[M, 3]` (same dtype); result: a scalar
pub fn chamfer_distance(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (Some(pa), Some(pb)) = (
        points_of(a, "Chamfer point set A")?,
        points_of(b, "Chamfer point set B")?,
    ) else {
        return nan_like(a);
    };
    let tree_a = KdTree::new(&pa)?;
    let tree_b = KdTree::new(&pb)?;
    let ab = directed(a, b, nearest_indices(&tree_b, &pa))?;
    let ba = directed(b, a, nearest_indices(&tree_a, &pb))?;
    Ok((ab + ba)?)
}

/// The Chamfer distance between a (differentiable) point set and a fixed target \[m²\].
///
/// # Shapes
/// * `points`: `[N, 3]` of the target's dtype; result: a scalar
pub fn chamfer_distance_to(points: &Tensor, target: &ChamferTarget) -> Result<Tensor> {
    let Some(p) = points_of(points, "reconstructed points")? else {
        return nan_like(points);
    };
    let tree = KdTree::new(&p)?;
    let forward = directed(points, &target.tensor, nearest_indices(&target.tree, &p))?;
    let backward = directed(
        &target.tensor,
        points,
        nearest_indices(&tree, &target.points),
    )?;
    Ok((forward + backward)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn t(p: &[[f64; 3]]) -> Tensor {
        Tensor::from_vec(
            p.iter().flatten().copied().collect::<Vec<_>>(),
            (p.len(), 3),
            &Device::Cpu,
        )
        .unwrap()
    }

    fn brute(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
        let d = |p: &[f64; 3], q: &[f64; 3]| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>();
        let one = |a: &[[f64; 3]], b: &[[f64; 3]]| {
            a.iter()
                .map(|p| b.iter().map(|q| d(p, q)).fold(f64::INFINITY, f64::min))
                .sum::<f64>()
                / a.len() as f64
        };
        one(a, b) + one(b, a)
    }

    #[test]
    fn hand_computed_value() {
        // A = {(0,0,0), (2,0,0)}, B = {(0,1,0), (3,0,0), (3,0,2)}.
        // A→B: 1, 1 → mean 1. B→A: 1, 1, 1 + 4 = 5 → mean 7/3. CD = 10/3.
        let a = t(&[[0., 0., 0.], [2., 0., 0.]]);
        let b = t(&[[0., 1., 0.], [3., 0., 0.], [3., 0., 2.]]);
        let cd = chamfer_distance(&a, &b)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert!((cd - 10.0 / 3.0).abs() < 1e-12, "{cd}");
        let target = ChamferTarget::new(
            &[[0., 1., 0.], [3., 0., 0.], [3., 0., 2.]],
            DType::F64,
            &Device::Cpu,
        )
        .unwrap();
        let cd2 = chamfer_distance_to(&a, &target)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert!((cd2 - 10.0 / 3.0).abs() < 1e-12, "{cd2}");
        // Identical sets: zero, and a zero (finite) gradient.
        let v = candle_core::Var::from_tensor(&a).unwrap();
        let cd = chamfer_distance(v.as_tensor(), &a).unwrap();
        assert_eq!(cd.to_scalar::<f64>().unwrap(), 0.0);
        let g = cd.backward().unwrap();
        let g = g.get(v.as_tensor()).unwrap().flatten_all().unwrap();
        assert!(g.to_vec1::<f64>().unwrap().iter().all(|x| *x == 0.0));
    }

    #[test]
    fn matches_brute_force_on_random_sets() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for (n, m) in [(1, 1), (7, 30), (50, 40), (200, 3)] {
            let mut pts = |k: usize| -> Vec<[f64; 3]> {
                (0..k)
                    .map(|_| {
                        [
                            rng.random_range(-5.0..5.0),
                            rng.random_range(-5.0..5.0),
                            rng.random_range(-1.0..1.0),
                        ]
                    })
                    .collect()
            };
            let a = pts(n);
            let b = pts(m);
            let cd = chamfer_distance(&t(&a), &t(&b))
                .unwrap()
                .to_scalar::<f64>()
                .unwrap();
            let want = brute(&a, &b);
            assert!(
                (cd - want).abs() <= 1e-6 * want.max(1.0),
                "{n}x{m}: {cd} vs {want}"
            );
        }
    }

    #[test]
    fn bad_inputs_are_errors_and_non_finite_points_give_nan() {
        let a = t(&[[0., 0., 0.]]);
        let empty = Tensor::zeros((0, 3), DType::F64, &Device::Cpu).unwrap();
        assert!(matches!(
            chamfer_distance(&a, &empty),
            Err(Error::EmptyPointSet { .. })
        ));
        let flat = Tensor::zeros((4, 2), DType::F64, &Device::Cpu).unwrap();
        assert!(matches!(
            chamfer_distance(&flat, &a),
            Err(Error::Shape { .. })
        ));
        assert!(matches!(
            ChamferTarget::new(&[], DType::F32, &Device::Cpu),
            Err(Error::EmptyPointSet { .. })
        ));
        let e = ChamferTarget::new(
            &[[0.0, 0.0, 0.0], [f32::NAN, 0.0, 1.0]],
            DType::F32,
            &Device::Cpu,
        )
        .unwrap_err();
        assert!(matches!(e, Error::NonFinitePoint { index: 1, .. }), "{e}");
        let nan = t(&[[f64::NAN, 0., 0.]]);
        assert!(
            chamfer_distance(&nan, &a)
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
                .is_nan()
        );
    }
}
