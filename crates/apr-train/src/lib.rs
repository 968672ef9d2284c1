//! Training of FCGF, FCGF+APR, Predator and Predator+APR(a): the loop, the optimiser, checkpoint
//! writing and validation
//! (Liu et al., *APR: Online Distant Point Cloud Registration through Aggregated Point Cloud
//! Reconstruction*, IJCAI 2023, §4.3 "Loss Formulation" and §5 "Training Strategy"; the upstream
//! file behind each step is in docs/REFERENCES.md, 'Protocol by protocol').
//!
//! * [`ExperimentConfig`] (defined in `apr-model`, re-exported here with the checkpoint format,
//!   the augmentation settings, the random streams and the error type: what a checkpoint holds
//!   is the inference crate's, so running a model never depends on training).
//! * [`Trainer`] (`Trainer::new(config, TrainingData, checkpoint_dir)`, `run(&mut observer)`,
//!   `Trainer::resume`): stages (pretrain [5, 20] m, finetune [5, d2] m from the weights only),
//!   epochs of shuffled batches of pairs, per batch the encoder on both key frames,
//!   the hardest-contrastive loss on positives within 1.5 voxels (0.45 m), and for APR the
//!   decoder's `φ·N` points against each key frame's APC by Chamfer distance plus the offset
//!   L2 (`L = L_ML + λ1·L_CD + λ2·L_L2`, paper §4.3 Eq. (1)/(2)), then SGD. Validation by
//!   feature-match recall each epoch, best and last checkpoints.
//! * [`Optimiser`]: PyTorch's SGD (the reference's: momentum 0.8, weight decay 1e-4 added to
//!   the gradient, buffer `b = μ·b + g`, dampening 0, no Nesterov), Adam or AdamW
//!   ([`OptimiserKind`]) over candle `Var`s; [`learning_rate`] the
//!   `ExponentialLR(0.99)` per epoch (the reference) or a per-step cosine, either after an
//!   optional linear warm-up ([`LrSchedule`]; the synthetic presets' CPU recipe).
//! * [`checkpoint`]: training checkpoints (model, optimiser state, [`TrainingState`]) written
//!   atomically in `apr-model`'s format.
//! * [`data`]: training pairs and samples (the augmentation of `apr_model::augment`, the
//!   preprocessing of `apr_model::preprocess`, which inference shares; Predator's samples:
//!   raw layer-0 centroids with their correspondences for the losses, the augmented input
//!   pyramid for the network).
//! * Predator (`model.method = "predator"` or `"predator_apr"`, Predator `lib/trainer.py`,
//!   Predator_APR): the same loop with one pair per step by default; `L = w_c·L_circle +
//!   w_o·L_overlap + w_s·L_matchability (+ λ1·ΣCD + λ2·ΣL2)` ([`model`]); the neighbour limits
//!   calibrated on the first stage's training pairs before the first step and saved in every
//!   checkpoint; the matchability weight switched on after a validation whose circle-loss
//!   recall exceeds `predator.saliency_recall_threshold` (0.3), and off when it falls back.
//!
//! Descriptors of a trained model (`apr_model::Encoder`) and the evaluation protocol
//! (`apr_model::eval`) live in `apr-model`.
//!
//! # Determinism
//! Every random draw comes from a ChaCha8 stream derived from the seed and the run's counters
//! ([`rng`]); the weights are initialised through `apr_sparse::seeded_var_builder`; every
//! reduction of a step has a fixed order. A run interrupted and resumed from its checkpoint
//! reproduces the uninterrupted run's losses bit for bit on the CPU (tested).
//!
//! # Reference behaviour and options
//! Defaults follow FCGF_APR's `scripts/train_apr_kitti.sh` except where its behaviour is a bug;
//! each such place is a named option that reproduces it:
//! * `data.augmentation.rotation_range_in_radians_read_as_degrees` (quirk 2, ±3.14° instead of
//!   the intended ±180°);
//! * `data.augmentation.scale_apc = false` (quirk 3: APC not scaled with its key frame);
//! * `data.augmentation.scale_translation = false` (FCGF: ground-truth translation unscaled);
//! * `evaluation.augment = true` (quirk 1: validation pairs rotated as training pairs);
//! * `decoder.asymmetric.offsets = "relu_batch_norm"` (quirk 5: Predator_APR's MLP ends in
//!   ReLU + BatchNorm) and `predator.decoder_frame = "raw"` (Predator_APR reconstructs the raw
//!   APC from features of the augmented input);
//! * `data.aggregate.crop_center = "key_centroid"` (quirk 1's effect on the APC crop).
//!
//! Pairs with fewer than `data.min_positive_pairs` positives (FCGF raises at 1000) and
//! steps with a non-finite loss or gradient are skipped and counted, not fatal, until
//! `schedule.max_nonfinite_steps`.
//!
//! Nothing here reads config files, walks folders or prints: the binary (`apr train`,
//! `apr eval`) opens the dataset, creates the run directory and writes metrics through an
//! [`Observer`].

pub mod checkpoint;
pub mod data;
pub mod model;
pub mod optim;
pub mod trainer;
pub mod validate;

// What a checkpoint holds and the types every part of a run shares (module paths as before,
// so `apr_train::config::…` keeps working).
pub use apr_model::{AugmentationConfig, RotationAxis};
pub use apr_model::{
    DataConfig, EvaluationConfig, ExperimentConfig, LrSchedule, Method, ModelConfig,
    OptimiserConfig, OptimiserKind, PairSelectionConfig, ScheduleConfig, StageConfig, StageInit,
};
pub use apr_model::{Error, Result};
pub use apr_model::{augment, config, rng};
pub use checkpoint::{Checkpoint, EpochSums, TrainingState};
pub use data::{
    AugmentMode, FrameSample, NamedSource, PairRef, Sample, SampleOptions, SampleSource,
    SharedSource, TrainingData, distill_pairs, pairs_from_list, prepare_either, prepare_sample,
};
pub use model::{BatchLoss, Model};
pub use optim::{Optimiser, StepPosition, learning_rate};
pub use trainer::{
    EpochRecord, NoObserver, Observer, RunOutcome, SkipReason, StageInfo, StepOutcome, StepRecord,
    StepTiming, Trainer, ValidationRecord, train_step,
};
pub use validate::{ValidationSummary, hit_ratio, nearest_features};
