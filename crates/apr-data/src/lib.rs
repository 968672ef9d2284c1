//! Datasets and pair protocols of APR (Liu et al., IJCAI 2023, §5; the upstream file of each
//! protocol is in docs/REFERENCES.md).
//!
//! * [`Dataset`] / [`Sequence`]: KITTI odometry, SemanticKITTI and synthetic sequences
//!   (`sequences/NN/{velodyne, poses.txt, calib.txt, times.txt, labels}`), with LiDAR poses
//!   `Tr⁻¹ · P · Tr` from the SemanticKITTI or the official poses ([`PoseSource`]), and the
//!   converted nuScenes layout; frames load lazily into a bounded cache.
//! * [`distill_apr`]: APR's pair distillation for a distance range [d1, d2];
//!   [`distill_fixed`]: FCGF/Predator's fixed 10 m rule.
//! * [`PairList`]: pair lists as CSV with provenance comments; [`check_pairs`] reports missing
//!   frames.
//! * [`refine_pair`] / [`RefinedPoseCache`]: FCGF's ICP refinement of pair ground truth on the
//!   official poses (point-to-point, 0.2 m, 200 iterations, 5 cm voxels), cached.
//! * [`nuscenes`]: the native v1.0 tables and the conversion into the layout APR trains on.
//! * [`LowOverlapConfig`] / [`distill_low_overlap`]: the LoKITTI/LoNuScenes recipe.
//! * [`Splits`]: train/val/test sequences (KITTI 00–05 / 06–07 / 08–10 by default).
//!
//! **Invariants.** No candle, no printing (`tracing` only), no config files. Files are read
//! from the dataset roots the caller names and written only where the caller says.

mod dataset;
mod distill;
mod error;
mod frame_cache;
pub mod kitti;
mod low_overlap;
pub mod nuscenes;
mod overlap;
mod pairs;
mod refine;
mod sequence;

pub use dataset::{Dataset, Layout, Split, Splits};
pub use distill::{
    AprPairConfig, CentreSource, DistilledPair, FCGF_EXCLUDED_PAIRS, FixedDistanceConfig, PairRule,
    StartFrame, Step, distill_apr, distill_dataset, distill_fixed, distill_sequence,
};
pub use error::{Error, Result};
pub use frame_cache::FrameCache;
pub use low_overlap::{LowOverlapConfig, LowOverlapOutcome, LowOverlapPass, distill_low_overlap};
pub use overlap::{
    OverlapConfig, OverlapDirection, OverlapDownsample, PreparedScan, RadiusGrid, pair_overlap,
    prepare_scan, prepared_overlap, sequence_overlaps,
};
pub use pairs::{HEADER, Pair, PairCheck, PairList, check_pairs, load_pairs};
pub use refine::{Composition, IcpRefineConfig, RefinedPair, RefinedPoseCache, refine_pair};
pub use sequence::{
    FrameFile, PoseSource, Sequence, SequenceOptions, list_frames, read_pose_stack,
    write_pose_stack,
};
