//! APG, the aggregated-point-cloud generator of APR (Liu et al., IJCAI 2023, §4.1; the upstream
//! files are in docs/REFERENCES.md).
//!
//! For a key frame, APG picks 2ψ non-key frames, ψ behind and ψ ahead, the i-th on each side
//! being the temporally nearest frame farther than i·α from the key frame
//! ([`select_non_key_frames`]); aligns them into the key frame by the ground-truth poses;
//! concatenates them; crops them with a sphere whose radius is the key frame's own maximum
//! range (strict `<`); and voxelizes the result at 0.3 m ([`build_apc`]). The key frame itself
//! is excluded: the APC is the reconstruction target of the decoder (paper Eq. (1), the
//! Chamfer term). Defaults ψ = 3, α = 10 m ([`AggregateConfig`]).
//!
//! * [`FrameSource`]: the only thing APG needs from a dataset (poses, frames, a name);
//!   `apr-data` implements it, [`InMemorySequence`] holds frames in memory.
//! * [`aggregate`]: the core on frames in memory (for callers with their own loaders).
//! * [`draw_disturbance`]: the robustness study's N_disturb random rotations (paper §5,
//!   "Robustness Analysis").
//! * [`ApcCache`]: a disk cache keyed by everything that affects an APC.
//!
//! **Invariants.** No candle, no dataset layout knowledge, no printing (`tracing` only). The
//! only files touched are the cache folder the caller hands to [`ApcCache`]. All randomness is
//! seeded ChaCha8.

mod apc;
mod cache;
mod config;
mod disturb;
mod error;
mod select;
mod source;

pub use apc::{Apc, aggregate, build_apc, crop_sphere, plan_apc};
pub use apr_cloud::Pose;
pub use cache::{ApcCache, CacheOutcome, fnv1a64};
pub use config::{AggregateConfig, CropCenter, Disturbance, Voxelization, reference_window};
pub use disturb::{DisturbanceDraw, disturb_pose, draw_disturbance};
pub use error::{Error, Result, SourceError};
pub use select::{centre_distance, has_non_key_frames, select_non_key_frames};
pub use source::{FrameSource, InMemorySequence};
