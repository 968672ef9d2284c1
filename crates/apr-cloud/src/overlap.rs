//! Overlap ratio of two clouds under a transform (needed for the LoKITTI selection).

use crate::{KdTree, Pose, Result, transform_points};

/// Fraction of `source` points that have a `target` point within `radius` \[m\] after mapping
/// the source by `target_from_source`; 0 for an empty source.
///
/// The ratio is directional (÷ source points). Symmetric variants are built by the caller
/// from two calls, e.g. `min` or mean of both directions.
pub fn overlap_ratio(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    target_from_source: &Pose,
    radius: f32,
) -> Result<f64> {
    let tree = KdTree::new(target)?;
    overlap_ratio_with_tree(source, &tree, target_from_source, radius)
}

/// [`overlap_ratio`] against a prebuilt tree of the target (reuse it across many sources).
pub fn overlap_ratio_with_tree(
    source: &[[f32; 3]],
    target_tree: &KdTree,
    target_from_source: &Pose,
    radius: f32,
) -> Result<f64> {
    if !(radius.is_finite() && radius > 0.0) {
        return Err(crate::Error::invalid(
            "radius",
            radius,
            "must be a positive finite length [m]",
        ));
    }
    if source.is_empty() {
        return Ok(0.0);
    }
    let mut moved = source.to_vec();
    transform_points(&mut moved, target_from_source);
    let Some(nn) = target_tree.nearest_batch(&moved) else {
        return Ok(0.0);
    };
    let r2 = radius * radius;
    let hits = nn.iter().filter(|n| n.distance_sq <= r2).count();
    Ok(hits as f64 / source.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn overlap_counts_source_points_near_target() {
        let target: Vec<[f32; 3]> = (0..10).map(|i| [i as f32, 0.0, 0.0]).collect();
        let source: Vec<[f32; 3]> = (0..10).map(|i| [i as f32 - 5.0, 0.0, 0.0]).collect();
        // Shift the source by +5 m: all ten land on target points.
        let t = Pose::translation(5.0, 0.0, 0.0);
        assert_eq!(overlap_ratio(&source, &target, &t, 0.1).unwrap(), 1.0);
        // Identity: only source x in 0..=4 lie on target points.
        assert_eq!(
            overlap_ratio(&source, &target, &Pose::identity(), 0.1).unwrap(),
            0.5
        );
        let far = Pose::new(Vector3::new(0.0, 100.0, 0.0), Vector3::zeros());
        assert_eq!(overlap_ratio(&source, &target, &far, 0.1).unwrap(), 0.0);
        assert!(overlap_ratio(&source, &target, &far, 0.0).is_err());
        assert_eq!(overlap_ratio(&source, &[], &far, 1.0).unwrap(), 0.0);
    }
}
