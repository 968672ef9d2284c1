//! Positive pairs for the metric-learning loss (FCGF's `get_matching_indices` in
//! `util/pointcloud.py`):
//! every source voxel, moved by the ground-truth `target_from_source`, is paired with **all**
//! target voxels within the radius (FCGF: 1.5 × voxel = 0.45 m, Open3D radius search, no
//! cap). Plain slices in, index pairs out, so the data pipeline can call it without tensors.

use apr_cloud::{KdTree, Pose, transform_points};

use crate::{Error, Result};

/// All `(source index, target index)` pairs with `‖T·s − t‖ ≤ radius`, source index
/// ascending and, per source point, targets closest first (ties by index).
///
/// `radius` \[m\]; the points are the voxels' representative positions \[m\]. Fails on
/// non-finite points or a non-positive radius.
pub fn positive_pairs(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    target_from_source: &Pose,
    radius: f32,
) -> Result<Vec<[u32; 2]>> {
    if !(radius > 0.0 && radius.is_finite()) {
        return Err(Error::invalid(
            "radius",
            radius,
            "must be a positive finite length [m]",
        ));
    }
    apr_cloud::check_finite(source)?;
    if source.len() > u32::MAX as usize {
        return Err(Error::invalid(
            "source.len()",
            source.len(),
            "more than u32::MAX points",
        ));
    }
    let tree = KdTree::new(target)?;
    let mut moved = source.to_vec();
    transform_points(&mut moved, target_from_source);
    let hits = tree.within_batch(&moved, radius);
    let mut pairs = Vec::with_capacity(hits.iter().map(Vec::len).sum());
    for (i, h) in hits.iter().enumerate() {
        pairs.extend(h.iter().map(|n| [i as u32, n.index]));
    }
    Ok(pairs)
}

/// Stacks the positive pairs of `B` batch elements into indices of the stacked feature
/// matrices (`F0` = the sources one after the other, `F1` likewise), as FCGF's collate does.
///
/// `pairs[b]` indexes batch element `b`'s own `num_source[b]` and `num_target[b]` points.
pub fn stack_positive_pairs(
    pairs: &[Vec<[u32; 2]>],
    num_source: &[usize],
    num_target: &[usize],
) -> Result<Vec<[u32; 2]>> {
    if pairs.len() != num_source.len() || pairs.len() != num_target.len() {
        return Err(Error::invalid(
            "num_source/num_target lengths",
            format!("{}/{}", num_source.len(), num_target.len()),
            "must equal the number of batch elements",
        ));
    }
    let (mut off0, mut off1) = (0usize, 0usize);
    let mut out = Vec::with_capacity(pairs.iter().map(Vec::len).sum());
    for (b, p) in pairs.iter().enumerate() {
        for (k, pair) in p.iter().enumerate() {
            for (side, index, len) in [
                ("source", pair[0], num_source[b]),
                ("target", pair[1], num_target[b]),
            ] {
                if index as usize >= len {
                    return Err(Error::PairIndex {
                        pair: k,
                        value: *pair,
                        side,
                        index,
                        len,
                    });
                }
            }
            out.push([
                (pair[0] as usize + off0) as u32,
                (pair[1] as usize + off1) as u32,
            ]);
        }
        off0 += num_source[b];
        off1 += num_target[b];
    }
    if off0 > u32::MAX as usize || off1 > u32::MAX as usize {
        return Err(Error::invalid(
            "stacked points",
            off0.max(off1),
            "more than u32::MAX rows",
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn matches_brute_force_under_a_transform() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut cloud = |n: usize| -> Vec<[f32; 3]> {
            (0..n)
                .map(|_| {
                    [
                        rng.random_range(-4.0..4.0),
                        rng.random_range(-4.0..4.0),
                        rng.random_range(-0.5..0.5),
                    ]
                })
                .collect()
        };
        let source = cloud(300);
        let target = cloud(400);
        let pose = Pose::from_parts(
            Translation3::new(0.3, -0.2, 0.05),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.2),
        );
        let r = 0.45;
        let got = positive_pairs(&source, &target, &pose, r).unwrap();
        let mut want = vec![];
        for (i, s) in source.iter().enumerate() {
            let p = pose.transform_point(&nalgebra::Point3::new(
                s[0] as f64,
                s[1] as f64,
                s[2] as f64,
            ));
            for (j, t) in target.iter().enumerate() {
                let d2 = (p.x - t[0] as f64).powi(2)
                    + (p.y - t[1] as f64).powi(2)
                    + (p.z - t[2] as f64).powi(2);
                if d2 <= (r as f64).powi(2) {
                    want.push([i as u32, j as u32]);
                }
            }
        }
        let mut sorted = got.clone();
        sorted.sort();
        assert!(want.len() > 50, "the test needs pairs: {}", want.len());
        assert_eq!(sorted, want);
        assert!(got.windows(2).all(|w| w[0][0] <= w[1][0]));
        assert!(positive_pairs(&source, &target, &pose, 0.0).is_err());
        assert!(positive_pairs(&[[f32::NAN, 0.0, 0.0]], &target, &pose, r).is_err());
    }

    #[test]
    fn stacking_offsets_each_batch_element() {
        let p =
            stack_positive_pairs(&[vec![[0, 1], [2, 0]], vec![[1, 1]]], &[3, 2], &[2, 5]).unwrap();
        assert_eq!(p, vec![[0, 1], [2, 0], [4, 3]]);
        assert!(matches!(
            stack_positive_pairs(&[vec![[3, 0]]], &[3], &[1]),
            Err(Error::PairIndex {
                side: "source",
                index: 3,
                ..
            })
        ));
        assert!(stack_positive_pairs(&[vec![]], &[1, 2], &[1]).is_err());
    }
}
