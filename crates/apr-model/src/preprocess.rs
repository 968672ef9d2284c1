//! The one preprocessing of a scan that training and inference share (so the descriptors a
//! model computes at run time come from exactly the input it was trained on): the points are
//! cut to a range around the sensor, then voxelized FCGF's way — integer coordinates
//! `floor(p / v)` and the first raw point of each voxel as its representative (the reference
//! voxelizes with MinkowskiEngine's `sparse_quantize` on `floor(p / v)`; docs/REFERENCES.md,
//! "voxelization of a scan").

use crate::Result;

/// The points strictly closer to the sensor (the origin) than `max_range` \[m\]; all of them
/// for `None`.
pub fn range_cut(points: &[[f32; 3]], max_range: Option<f32>) -> Vec<[f32; 3]> {
    match max_range {
        Some(r) => {
            let r2 = r * r;
            points
                .iter()
                .filter(|p| p[0] * p[0] + p[1] * p[1] + p[2] * p[2] < r2)
                .copied()
                .collect()
        }
        None => points.to_vec(),
    }
}

/// Voxel coordinates and the representative (first) point of each voxel, in first-occurrence
/// order.
pub type Voxels = (Vec<[i32; 3]>, Vec<[f32; 3]>);

/// Voxelizes `points` with edge `voxel_size` \[m\] (module docs).
pub fn voxelize(points: &[[f32; 3]], voxel_size: f32) -> Result<Voxels> {
    let q = apr_cloud::voxel::quantize(points, voxel_size)?;
    let reps = q.indices.iter().map(|&i| points[i as usize]).collect();
    Ok((q.coords, reps))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_cut_is_strict_and_voxels_keep_their_first_point() {
        let pts = [
            [1.0f32, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [0.1, 0.05, 0.0],
            [-0.1, 0.0, 0.0],
        ];
        assert_eq!(range_cut(&pts, Some(2.0)).len(), 3, "2 m is out at 2 m");
        assert_eq!(range_cut(&pts, None).len(), 4);
        let (coords, reps) = voxelize(&pts, 0.3).unwrap();
        // (1, 0, 0) → voxel (3, 0, 0); (0.1, 0.05, 0) and the origin share voxel (0, 0, 0)
        // with the first of them as representative; (-0.1, 0, 0) → (-1, 0, 0).
        assert_eq!(coords, [[3, 0, 0], [0, 6, 0], [0, 0, 0], [-1, 0, 0]]);
        assert_eq!(reps[2], [0.1, 0.05, 0.0]);
        assert!(voxelize(&pts, 0.0).is_err());
    }
}
