//! Trained models at run time: what a checkpoint of `apr train` holds and how to run it, with
//! no training code (Liu et al., *APR: Online Distant Point Cloud Registration through
//! Aggregated Point Cloud Reconstruction*, IJCAI 2023; only the encoder runs at inference,
//! paper §4). The walk of a scan from a file to `target_from_source` is `apr-cli` → this
//! crate (load, preprocess, describe) → `apr-register` (match, estimate, refine).
//!
//! * [`ExperimentConfig`] ([`config`]; TOML, every section `deny_unknown_fields`, defaults =
//!   the paper's FCGF+APR(a) on KITTI): `data`, `model`, `decoder`, `loss`, `optimiser`,
//!   `schedule`, `evaluation`. A checkpoint carries the config it was trained with, so the
//!   config is part of the model; presets live in the workspace's `configs/`.
//! * [`checkpoint`]: the safetensors format (tensors, the config and the training state in the
//!   metadata), its reader, and the atomic writer (temporary file, `fsync`, rename) that
//!   `apr-train` saves through.
//! * [`preprocess`]: the range cut and voxelization shared by training and inference.
//! * [`Encoder`]: descriptors of a scan from any checkpoint (`apr features`, `apr register
//!   --weights`), or of the seeded initial weights of a config ([`Encoder::random`]).
//! * [`eval`]: registration evaluation of encoders (and FPFH, the built-in baseline) on pair
//!   lists: RANSAC or the correspondence graph of `apr-register`, RRE / RTE / RR under the
//!   loose, normal and strict criteria, the paper's Table 1 and Table 3 with Wilson intervals,
//!   paired comparisons (bootstrap and exact McNemar, [`eval::stats`]), heading-turned pairs
//!   ([`eval::turn`]), a test-time heading search, the density study's source thinning, and
//!   per-pair CSV, JSON and Markdown (`apr eval`, `apr demo`, `apr sweep`).
//! * [`augment`]: the augmentation settings an experiment config describes (FCGF_APR's, with
//!   its unit bugs fixed by default and reproducible by name; docs/REFERENCES.md, "Where the
//!   reference code misbehaves") and their seeded draws, which training applies.
//! * [`rng`]: the seeded ChaCha8 streams every random choice of training and evaluation draws
//!   from.
//! * [`predator`]: what Predator and Predator+APR(a) add to an experiment (`[predator]`: the
//!   loss weights and the matchability switch, Predator's augmentation, the neighbour
//!   calibration, the scored sampling at registration) and the centroid grid of their layer-0
//!   points. A Predator [`Encoder`] describes pairs ([`Encoder::pair_features`]).
//!
//! # Evaluation
//! ```text
//! apr eval --run runs/fcgf-synth --pairs test_5_50.csv --dataset data/synth      # FPFH + FCGF
//! apr eval --weights FCGF=models/fcgf-synth.safetensors \
//!          --weights FCGF+APR(a)=models/fcgf-apr-a-synth.safetensors \
//!          --dataset data/synth --sequences 05,06 --range 5,50 --estimator ransac,graph
//! apr demo            # no dataset needed: simulates, distils, evaluates, writes the plots
//! ```
//! [`eval::evaluate`] takes the methods, a pair list, a [`eval::PairSource`] that loads
//! ground truths and frames, and an [`eval::EvalConfig`] (estimators, RANSAC budget, the
//! 5000-point sampling mode, ICP, distance bins); it returns an [`eval::EvalReport`] whose
//! records count every pair, failures included.
//!
//! Nothing here reads config files, walks folders or prints: the binary opens datasets and
//! writes the outputs.

mod error;

pub mod augment;
pub mod checkpoint;
pub mod config;
pub mod eval;
pub mod features;
pub mod predator;
pub mod preprocess;
pub mod rng;

pub use augment::{AugmentationConfig, RotationAxis};
pub use checkpoint::{Checkpoint, EpochSums, TrainingState};
pub use config::{
    Backbone, DataConfig, EvaluationConfig, ExperimentConfig, LrSchedule, Method, ModelConfig,
    OptimiserConfig, OptimiserKind, PairSelectionConfig, ScheduleConfig, StageConfig, StageInit,
};
pub use error::{Error, Result};
pub use features::{Encoder, ScanFeatures};
