//! APR's decoders and losses: the "NPR" half of the autoencoder of Liu et al., *APR: Online
//! Distant Point Cloud Registration through Aggregated Point Cloud Reconstruction* (IJCAI 2023),
//! and the losses that train the FCGF encoder (upstream files in docs/REFERENCES.md).
//!
//! * [`Decoder`] (`Decoder::new(&DecoderConfig, in_channels, vb)`): the encoder's per-voxel
//!   features → `3φ` offsets per voxel (paper §4.2, `O = D(F)`), either
//!   - **asymmetric** ([`MlpDecoder`], APR(a)): FCGF_APR's `GenerativeMLP_98`,
//!     `Linear → ReLU → BatchNorm1d` per hidden layer (default (2⁹, 2⁸), the paper's Table 2
//!     sweeps [`PAPER_HIDDEN_SIZES`]), then `Linear(→ 3φ) → ReLU`, run per cloud; or
//!   - **symmetric** (APR(s)): an FCGF residual U-Net (`apr_backbone::Fcgf`, ResUNetFatBN
//!     channels by default) from the encoder's sparse output to `3φ` channels, run per batch.
//! * Fusion ([`Decoder::reconstruct`], [`fuse`]): offsets × voxel size \[m\] added to the voxel
//!   anchor (FCGF_APR: the voxel's integer corner `v·c`) give the `φ·N` reconstructed points.
//! * Losses: [`chamfer_distance`] / [`chamfer_distance_to`] (paper Eq. 1), [`offset_l2`]
//!   (Eq. 2), [`hardest_contrastive`] (FCGF's `L_ML`), combined by
//!   [`LossConfig::total`] into `L = L_ML + λ1·L_CD + λ2·L_L2` (paper §4.3).
//! * Predator's losses ([`circle_loss`], [`overlap_loss`], [`matchability_loss`] over the
//!   class-balanced [`balanced_bce`]; `OverlapPredator` `lib/loss.py`), for the KPConv backbone.
//! * [`positive_pairs`]: the ground-truth correspondences at 1.5 voxels (0.45 m) that the
//!   contrastive loss needs (FCGF's `get_matching_indices`), on plain slices.
//!
//! # Reference behaviour and options
//! Defaults reproduce FCGF_APR (`scripts/train_apr_kitti.sh`) except where its behaviour is a
//! side effect the paper does not describe; each such place is a named option:
//! * [`OffsetMode`]: `non_negative` (the MLP's final ReLU, FCGF_APR's asymmetric default) or
//!   `signed` (no final activation; FCGF_APR's symmetric decoder, and the variant for
//!   experiments with signed offsets).
//! * [`SymmetricConfig::normalize_output`]: FCGF_APR L2-normalises the U-Net decoder's `3φ`
//!   output (its shared `normalize_feature` flag), which fixes every voxel's offsets to a total
//!   norm of one voxel size; off by default (the paper's `O = D_sym(F)`), `true` reproduces it.
//! * [`Anchor`]: the voxel corner (FCGF_APR) or centre; [`fuse`] takes any anchors, e.g. raw
//!   representative points as in the paper's text and Predator_APR.
//! * The hardest-contrastive loss gives 0 for a side whose hardest negatives are all masked,
//!   where the reference's empty mean is NaN.
//!
//! # Determinism
//! Initialisation goes through `apr_sparse::seeded_var_builder`; the contrastive loss draws
//! from the caller's RNG (use a ChaCha8 stream per step); nearest neighbours are exact and
//! deterministic. Nothing here reads files or prints.

mod chamfer;
mod circle;
mod config;
mod contrastive;
mod decoder;
mod error;
mod loss;
mod mlp;
mod pairs;

pub use chamfer::{ChamferTarget, chamfer_distance, chamfer_distance_to};
pub use circle::{
    BalancedBce, CircleConfig, CircleOutput, balanced_bce, circle_loss, matchability_loss,
    overlap_loss,
};
pub use config::{
    Anchor, Architecture, AsymmetricConfig, DecoderConfig, OffsetMode, PAPER_HIDDEN_SIZES,
    SymmetricConfig,
};
pub use contrastive::{ContrastiveConfig, ContrastiveLoss, hardest_contrastive};
pub use decoder::{Decoder, Reconstruction, fuse, voxel_anchors};
pub use error::{Error, Result};
pub use loss::{
    LossConfig, LossValues, ReconstructionLoss, TotalLoss, offset_l2, reconstruction_loss,
};
pub use mlp::{Linear, MlpDecoder};
pub use pairs::{positive_pairs, stack_positive_pairs};
