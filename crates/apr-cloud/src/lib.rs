//! Point clouds for APR: the bottom layer every other crate stands on.
//!
//! * [`PointCloud`]: `f32` positions plus optional intensity, ring, normals and labels.
//! * [`Pose`] (`nalgebra::Isometry3<f64>`): rigid transforms, named `target_from_source`.
//! * [`io`]: KITTI `.bin`, nuScenes `.pcd.bin`, PLY, PCD and `.npy`; the only module that
//!   touches the file system.
//! * [`voxel`]: MinkowskiEngine-style quantization and Open3D-style centroid downsampling
//!   (the two voxelization rows of docs/REFERENCES.md).
//! * [`KdTree`]: exact k-NN, radius and hybrid search (a Morton-ordered radix tree), single and
//!   batched.
//! * [`overlap_ratio`]: the overlap of two clouds under a transform (LoKITTI selection).
//!
//! **Invariants.** No candle, no config files, no printing (diagnostics go to `tracing`).
//! Every fallible operation returns [`Error`], which names the file, parameter or point.

mod cloud;
mod error;
pub mod io;
mod neighbors;
mod overlap;
pub mod voxel;

pub use cloud::{
    Aabb, PointAttributes, PointCloud, Pose, Sampling, check_finite, dist_sq, pose_from_rows,
    pose_to_rows, project_to_so3, random_indices, transform_point, transform_points,
};
pub use error::{Error, Result};
pub use neighbors::{KdTree, Neighbor};
pub use overlap::{overlap_ratio, overlap_ratio_with_tree};
