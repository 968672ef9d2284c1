//! The experiment config: one typed, serde struct per section (the settings of FCGF_APR's
//! `config.py` and scripts; docs/REFERENCES.md, 'Protocol by protocol').
//!
//! ```toml
//! name = "fcgf-apr-a-kitti"
//! seed = 0
//! [data]            # where pairs come from, voxelization, APC, augmentation
//! [model]           # method (FCGF, FCGF+APR, Predator, Predator+APR) and the encoder
//! [decoder]         # APR's decoder (read when model.method = "apr")
//! [loss]            # hardest-contrastive loss, λ1 (Chamfer), λ2 (offset L2)
//! [optimiser]       # SGD, PyTorch semantics, exponential learning-rate decay
//! [schedule]        # batch size, the stages (pretrain / finetune), checkpoints
//! [evaluation]      # validation: feature-match recall
//! [predator]        # Predator's losses, augmentation, calibration (read for Predator methods)
//! ```
//!
//! Every section rejects unknown keys and defaults to the paper's FCGF+APR(a) KITTI setting
//! (FCGF_APR `scripts/train_apr_kitti.sh` over the defaults of its `config.py`; docs/REFERENCES.md,
//! the row of that script's settings); each field's doc names its unit in brackets and, where it
//! departs from the reference code, which value reproduces it.
//! Relative paths are resolved by the caller (`apr train`: against its working directory).

use std::path::PathBuf;

use apr_aggregate::AggregateConfig;
use apr_backbone::FcgfConfig;
use apr_backbone::predator::PredatorConfig;
use apr_data::{PoseSource, StartFrame, Step};
use apr_decoder::{DecoderConfig, LossConfig};
use serde::{Deserialize, Serialize};

use crate::augment::AugmentationConfig;
use crate::predator::PredatorSettings;
use crate::{Error, Result};

/// What is trained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// FCGF alone: the encoder with the hardest-contrastive loss (`L = L_ML`).
    Fcgf,
    /// FCGF+APR: the encoder, the decoder of `[decoder]` and `L = L_ML + λ1·L_CD + λ2·L_L2`
    /// against each key frame's aggregated point cloud (paper §4.2–§4.3).
    Apr,
    /// Predator (KPFCNN of `model.predator`) with its circle, overlap and matchability losses
    /// (`[predator]`), one pair per forward pass.
    Predator,
    /// Predator+APR(a): Predator and the asymmetric decoder of `[decoder]` on its layer-0
    /// descriptors, `L = L_Predator + λ1·L_CD + λ2·L_L2` (paper §5, Predator_APR).
    PredatorApr,
}

/// Which encoder a [`Method`] trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backbone {
    /// FCGF's sparse-convolution U-Net (`model.encoder`).
    Fcgf,
    /// Predator's KPConv network (`model.predator`).
    Predator,
}

impl Method {
    /// The encoder the method trains.
    pub fn backbone(self) -> Backbone {
        match self {
            Method::Fcgf | Method::Apr => Backbone::Fcgf,
            Method::Predator | Method::PredatorApr => Backbone::Predator,
        }
    }

    /// Whether the decoder and the reconstruction loss are trained.
    pub fn is_apr(self) -> bool {
        matches!(self, Method::Apr | Method::PredatorApr)
    }
}

/// The whole experiment; see the module docs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExperimentConfig {
    /// Name of the run \[text\]: `apr train` writes `runs/<name>/`. Letters, digits, `-`, `_`, `.`.
    pub name: String,
    /// Seed of every random stream \[1\]: initialisation, pair shuffling, augmentation,
    /// loss sampling and validation sampling are ChaCha8 streams derived from it
    /// (FCGF: `torch.manual_seed(0)`).
    pub seed: u64,
    /// Data: sequences, pairs, voxelization, APC, augmentation.
    pub data: DataConfig,
    /// The method and the encoder.
    pub model: ModelConfig,
    /// APR's decoder (read when `model.method = "apr"`).
    pub decoder: DecoderConfig,
    /// Loss terms and weights.
    pub loss: LossConfig,
    /// SGD and the learning-rate schedule.
    pub optimiser: OptimiserConfig,
    /// Batches, stages and checkpoints.
    pub schedule: ScheduleConfig,
    /// Validation.
    pub evaluation: EvaluationConfig,
    /// Predator's training and inference settings (read by the Predator methods).
    pub predator: PredatorSettings,
}

impl Default for ExperimentConfig {
    /// FCGF+APR(a) on KITTI as FCGF_APR `scripts/train_apr_kitti.sh` trains it, with the
    /// paper's two-stage schedule (§5 "Training Strategy").
    fn default() -> Self {
        ExperimentConfig {
            name: "fcgf-apr-a-kitti".to_string(),
            seed: 0,
            data: DataConfig::default(),
            model: ModelConfig::default(),
            decoder: DecoderConfig::default(),
            loss: LossConfig::default(),
            optimiser: OptimiserConfig::default(),
            schedule: ScheduleConfig::default(),
            evaluation: EvaluationConfig::default(),
            predator: PredatorSettings::default(),
        }
    }
}

/// The method and the encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// FCGF alone or FCGF+APR.
    pub method: Method,
    /// The FCGF encoder (`apr_backbone::FcgfConfig`; its input must be 1 channel, the
    /// constant-one features of FCGF's KITTI loader; docs/REFERENCES.md, the voxelization row).
    /// Read by the FCGF methods.
    pub encoder: FcgfConfig,
    /// The Predator network (`apr_backbone::predator::PredatorConfig`; default the reference's
    /// KITTI network). Read by the Predator methods.
    pub predator: PredatorConfig,
}

impl Default for ModelConfig {
    /// FCGF+APR with `ResUNetFatBN`, 32-d normalised descriptors: the encoder of FCGF_APR's KITTI
    /// scripts (docs/REFERENCES.md, the row on which encoder APR trains; the APR script's
    /// `MODEL_N_OUT` default is 128 while its README's model paths say 32 — set
    /// `encoder.out_channels` for the other).
    fn default() -> Self {
        ModelConfig {
            method: Method::Apr,
            encoder: FcgfConfig::default(),
            predator: PredatorConfig::default(),
        }
    }
}

/// Which pairs the distillation of each stage keeps (apart from the distance range, which is
/// the stage's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PairSelectionConfig {
    /// Seed of the per-sequence stream of distance draws \[1\] (the reference: numpy seed 0).
    pub seed: u64,
    /// Search window \[frames\]; `None` = the reference's `10·ψ·α`.
    pub window_frames: Option<usize>,
    /// Where distillation starts (the reference: `min(5·ψ·α, N/2)`).
    pub start: StartFrame,
    /// Where it continues after an accepted pair (the reference: after the partner).
    pub step: Step,
    /// Keep only pairs whose two frames have their 2ψ non-key frames (the reference always
    /// does, for FCGF baselines too, so FCGF and FCGF+APR see the same pairs).
    pub require_non_key_frames: bool,
}

impl Default for PairSelectionConfig {
    /// `prepare_kitty_ply` of FCGF_APR `lib/complement_data_loader.py` (docs/REFERENCES.md, the
    /// pair-selection row).
    fn default() -> Self {
        PairSelectionConfig {
            seed: 0,
            window_frames: None,
            start: StartFrame::Reference,
            step: Step::AfterPartner,
            require_non_key_frames: true,
        }
    }
}

/// Data: sequences, pairs, voxelization, APC, augmentation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Dataset root \[path\]: KITTI odometry / SemanticKITTI (`sequences/NN/…`), the output of
    /// `apr synth`, or a converted nuScenes root.
    pub root: PathBuf,
    /// Where the LiDAR poses come from (APR: SemanticKITTI poses; docs/REFERENCES.md, the row on
    /// APR's poses).
    pub pose_source: PoseSource,
    /// Training sequences \[names\] (KITTI: 00–05).
    pub train_sequences: Vec<String>,
    /// Validation sequences \[names\] (KITTI: 06–07).
    pub val_sequences: Vec<String>,
    /// A pair list (`sequence,t0,t1` CSV of apr-data) used instead of distillation for
    /// training, in every stage \[path\].
    pub train_pairs: Option<PathBuf>,
    /// Likewise for validation \[path\].
    pub val_pairs: Option<PathBuf>,
    /// Pair distillation settings (the distance range is each stage's).
    pub pairs: PairSelectionConfig,
    /// Voxel edge of the key frames \[m\] (all KITTI experiments: 0.3).
    pub voxel_size: f32,
    /// Keep only key-frame and APC points closer than this to the key frame's sensor \[m\];
    /// `None` keeps all (the reference). A CPU-budget knob.
    pub max_range: Option<f32>,
    /// A training pair with fewer positive voxel pairs is left out of its batch \[pairs\]
    /// (FCGF raises on fewer than 1000 matches; here the pair is skipped and counted).
    pub min_positive_pairs: usize,
    /// Pairs drawn per epoch \[pairs\]; `None` = all (the reference). A CPU-budget knob.
    pub max_pairs_per_epoch: Option<usize>,
    /// The aggregated point clouds (APG: ψ, α, crop, voxelization; paper §4.1).
    pub aggregate: AggregateConfig,
    /// A folder for APCs cached on disk between runs \[path\]; `None` builds them in memory.
    pub apc_cache_dir: Option<PathBuf>,
    /// APCs kept in memory \[clouds\] (0 = none).
    pub apc_memory_capacity: usize,
    /// Frames each sequence keeps in memory \[frames\].
    pub frame_cache_capacity: usize,
    /// Training augmentation.
    pub augmentation: AugmentationConfig,
}

impl Default for DataConfig {
    /// KITTI with SemanticKITTI poses, train 00–05 / val 06–07, voxel 0.3 m, ψ = 3, α = 10 m
    /// (FCGF_APR's KITTI loader; docs/REFERENCES.md, the rows on splits, pair selection and APCs).
    fn default() -> Self {
        let names = |r: std::ops::RangeInclusive<u32>| r.map(|n| format!("{n:02}")).collect();
        DataConfig {
            root: PathBuf::from("data/kitti"),
            pose_source: PoseSource::SemanticKitti,
            train_sequences: names(0..=5),
            val_sequences: names(6..=7),
            train_pairs: None,
            val_pairs: None,
            pairs: PairSelectionConfig::default(),
            voxel_size: 0.3,
            max_range: None,
            min_positive_pairs: 1000,
            max_pairs_per_epoch: None,
            aggregate: AggregateConfig::default(),
            apc_cache_dir: None,
            apc_memory_capacity: 0,
            frame_cache_capacity: 32,
            augmentation: AugmentationConfig::default(),
        }
    }
}

/// The optimiser (PyTorch's SGD, Adam or AdamW semantics) and the learning-rate schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimiserConfig {
    /// Which update rule (default: SGD with momentum, the reference's).
    pub kind: OptimiserKind,
    /// Initial learning rate of each stage \[1\].
    pub learning_rate: f64,
    /// Momentum `μ` of `b ← μ·b + (1 − dampening)·g` \[1\] (FCGF's `config.momentum`; its
    /// `sgd_momentum` key is unused).
    pub momentum: f64,
    /// L2 weight decay added to the gradient, `g ← g + wd·θ` \[1\].
    pub weight_decay: f64,
    /// Dampening of the momentum update \[1\] (PyTorch default 0; FCGF's `sgd_dampening` key is
    /// unused).
    pub dampening: f64,
    /// Nesterov momentum.
    pub nesterov: bool,
    /// Learning-rate factor per epoch, `lr_e = lr·γ^e` (`ExponentialLR`, stepped once per
    /// epoch) \[1\]; used by [`LrSchedule::Exponential`] only.
    pub lr_decay: f64,
    /// How the learning rate moves within a stage (default: the reference's `ExponentialLR`).
    pub lr_schedule: LrSchedule,
    /// Steps of linear warm-up at the start of each stage, from `learning_rate / warmup_steps`
    /// up to `learning_rate` \[steps\] (0: none, the reference).
    pub warmup_steps: usize,
    /// The learning rate that [`LrSchedule::Cosine`] ends a stage at \[1\].
    pub min_learning_rate: f64,
    /// Adam/AdamW: decay `β₁` of the first-moment average \[1\] (PyTorch default 0.9).
    pub beta1: f64,
    /// Adam/AdamW: decay `β₂` of the second-moment average \[1\] (PyTorch default 0.999).
    pub beta2: f64,
    /// Adam/AdamW: `ε` added to `√v̂` in the denominator \[gradient units\] (PyTorch default 1e-8).
    pub eps: f64,
}

/// The update rule of [`OptimiserConfig`] (formulas in `apr_train::optim`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimiserKind {
    /// `torch.optim.SGD`: momentum, dampening, Nesterov; weight decay added to the gradient
    /// (FCGF / FCGF_APR).
    #[default]
    Sgd,
    /// `torch.optim.Adam`: bias-corrected moment estimates; weight decay added to the gradient
    /// (L2). `momentum`, `dampening` and `nesterov` are unused.
    Adam,
    /// `torch.optim.AdamW`: Adam with decoupled weight decay, `θ ← θ·(1 − lr·wd)` before the
    /// update. `momentum`, `dampening` and `nesterov` are unused.
    AdamW,
}

/// The learning-rate schedule of a stage (each stage starts it afresh, as it starts a fresh
/// optimiser).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    /// `lr·γ^epoch`, stepped once per epoch (FCGF / FCGF_APR's `ExponentialLR`).
    Exponential,
    /// Half a cosine from `learning_rate` after the warm-up down to `min_learning_rate` at the
    /// stage's last step, stepped every step.
    Cosine,
}

impl Default for OptimiserConfig {
    /// FCGF/FCGF_APR: `SGD(lr 0.1, momentum 0.8, weight_decay 1e-4)`, `ExponentialLR(0.99)`
    /// (FCGF `config.py`, FCGF_APR `scripts/train_apr_kitti.sh`; docs/REFERENCES.md, the training
    /// row).
    fn default() -> Self {
        OptimiserConfig {
            kind: OptimiserKind::Sgd,
            learning_rate: 0.1,
            momentum: 0.8,
            weight_decay: 1e-4,
            dampening: 0.0,
            nesterov: false,
            lr_decay: 0.99,
            lr_schedule: LrSchedule::Exponential,
            warmup_steps: 0,
            min_learning_rate: 0.0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Which weights a later stage starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageInit {
    /// The previous stage's last weights (APR's finetune loads `checkpoint.pth`, the last).
    Last,
    /// The previous stage's best-validated weights.
    Best,
}

/// One stage of the schedule: a distance range and a number of epochs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    /// Name \[text\], used in checkpoint names (`<name>-best.safetensors`).
    pub name: String,
    /// d1 of the pairs \[m\].
    pub min_distance: f64,
    /// d2 of the pairs \[m\].
    pub max_distance: f64,
    /// Epochs \[1\].
    pub num_epochs: usize,
}

/// Batches, stages and checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScheduleConfig {
    /// Pairs per optimiser step \[pairs\] (FCGF_APR scripts: 4; FCGF: 8).
    pub batch_size: usize,
    /// The stages, run in order. Each stage after the first starts from the previous
    /// stage's weights only: fresh optimiser state, learning rate back to its initial
    /// value, epoch counter from 0 (FCGF_APR's `--finetune_restart`; docs/REFERENCES.md, the
    /// two-stage row).
    pub stages: Vec<StageConfig>,
    /// Which weights of the previous stage a later stage starts from.
    pub stage_init: StageInit,
    /// Weights to start the first stage from (a checkpoint of `apr train`) \[path\]; `None`
    /// initialises from the seed.
    pub init_weights: Option<PathBuf>,
    /// Steps with a non-finite loss or gradient are skipped; after this many the run stops
    /// with an error \[steps\].
    pub max_nonfinite_steps: usize,
    /// An epoch whose skipped steps (no usable pair in the batch, or a non-finite loss) are more
    /// than this fraction of its steps stops the run with an error \[1\] (1 = never).
    pub max_skipped_fraction: f64,
    /// Also write the resumable checkpoint every this many steps \[steps\]; 0 = at the end of
    /// every epoch only (the reference).
    pub checkpoint_every_steps: usize,
}

impl Default for ScheduleConfig {
    /// Batch 4 (FCGF_APR scripts); pretrain on [5, 20] m, then finetune on [5, 50] m, 200
    /// epochs each (the paper's §5 "Training Strategy": finetuning on [5, d2] for d2 ≥ 30;
    /// neither the paper nor the scripts give the d2 and epoch counts behind the published
    /// models, docs/REFERENCES.md, the two-stage row, and 50 m covers the widest range the paper
    /// evaluates).
    fn default() -> Self {
        ScheduleConfig {
            batch_size: 4,
            stages: vec![
                StageConfig {
                    name: "pretrain".to_string(),
                    min_distance: 5.0,
                    max_distance: 20.0,
                    num_epochs: 200,
                },
                StageConfig {
                    name: "finetune".to_string(),
                    min_distance: 5.0,
                    max_distance: 50.0,
                    num_epochs: 200,
                },
            ],
            stage_init: StageInit::Last,
            init_weights: None,
            max_nonfinite_steps: 10,
            max_skipped_fraction: 0.5,
            checkpoint_every_steps: 0,
        }
    }
}

/// Validation: FCGF's feature-match recall on sampled points (FCGF `lib/trainer.py`;
/// docs/REFERENCES.md, the validation row).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvaluationConfig {
    /// Points sampled from each cloud of a validation pair \[points\] (`find_corr`: 5000).
    pub num_points: usize,
    /// A correspondence is a hit when its points lie closer than this after the ground
    /// truth \[m\] (`hit_ratio_thresh`: 0.3 in APR's scripts, 0.1 in FCGF's config).
    pub hit_threshold: f64,
    /// A pair is a feature match when more than this fraction of its correspondences are
    /// hits \[1\] (FCGF's hard-coded 0.05).
    pub feature_match_threshold: f64,
    /// Validation pairs used per validation \[pairs\] (`val_max_iter`: 400).
    pub max_pairs: usize,
    /// Validate once before the first epoch of each stage (FCGF does).
    pub validate_before_training: bool,
    /// Apply the training rotation (and centring) to validation pairs too: FCGF_APR's KITTI
    /// loader hard-codes `test_augmentation = True` (quirk 1 of docs/REFERENCES.md). Off by
    /// default; `true` reproduces it.
    pub augment: bool,
}

impl Default for EvaluationConfig {
    /// FCGF's `_valid_epoch` with APR's `hit_ratio_thresh = 0.3` (FCGF_APR
    /// `scripts/train_apr_kitti.sh`; docs/REFERENCES.md, the validation row).
    fn default() -> Self {
        EvaluationConfig {
            num_points: 5000,
            hit_threshold: 0.3,
            feature_match_threshold: 0.05,
            max_pairs: 400,
            validate_before_training: true,
            augment: false,
        }
    }
}

fn plain_name(s: &str) -> bool {
    !s.is_empty()
        && !s.starts_with('.')
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

impl ExperimentConfig {
    /// Parses TOML text; `origin` names it in errors (a path or `<string>`).
    pub fn from_toml_str(text: &str, origin: &str) -> Result<ExperimentConfig> {
        let c: ExperimentConfig = toml::from_str(text).map_err(|e| Error::ConfigParse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        Ok(c)
    }

    /// The config as TOML (every field, resolved).
    pub fn to_toml_string(&self) -> Result<String> {
        toml::to_string(self).map_err(|e| Error::ConfigParse {
            origin: "<serialising>".to_string(),
            message: e.to_string(),
        })
    }

    /// Whether the decoder and the reconstruction loss are trained.
    pub fn is_apr(&self) -> bool {
        self.model.method.is_apr()
    }

    /// The encoder the method trains.
    pub fn backbone(&self) -> Backbone {
        self.model.method.backbone()
    }

    /// Descriptor dimension of the trained encoder.
    pub fn descriptor_dim(&self) -> usize {
        match self.backbone() {
            Backbone::Fcgf => self.model.encoder.out_channels,
            Backbone::Predator => self.model.predator.final_channels,
        }
    }

    /// Checks every field the run reads; the first problem is returned, naming its key.
    pub fn validate(&self) -> Result<()> {
        if !plain_name(&self.name) {
            return Err(Error::config(
                "name",
                &self.name,
                "must be a plain folder name (letters, digits, '-', '_', '.')",
            ));
        }
        self.validate_data()?;
        match self.backbone() {
            Backbone::Fcgf => {
                let enc = &self.model.encoder;
                enc.validate()?;
                if enc.in_channels != 1 {
                    return Err(Error::config(
                        "model.encoder.in_channels",
                        enc.in_channels,
                        "the training loop feeds FCGF's one constant-one feature channel",
                    ));
                }
            }
            Backbone::Predator => {
                let p = &self.model.predator;
                p.validate().map_err(|e| match e {
                    apr_backbone::Error::Config {
                        field,
                        value,
                        reason,
                    } => Error::config(format!("model.predator.{field}"), value, reason),
                    other => other.into(),
                })?;
                if p.in_channels != 1 {
                    return Err(Error::config(
                        "model.predator.in_channels",
                        p.in_channels,
                        "the training loop feeds Predator's one constant-one feature channel",
                    ));
                }
                self.predator.validate()?;
                if self.is_apr()
                    && self.decoder.architecture != apr_decoder::Architecture::Asymmetric
                {
                    return Err(Error::config(
                        "decoder.architecture",
                        "symmetric",
                        "Predator+APR takes the asymmetric decoder (Predator_APR's symmetric \
                         KPFCNN decoder does not run; method-spec §5.6)",
                    ));
                }
            }
        }
        if self.is_apr() {
            self.decoder.validate()?;
        }
        self.loss.validate()?;
        self.validate_optimiser()?;
        self.validate_schedule()?;
        let e = &self.evaluation;
        if e.num_points == 0 {
            return Err(Error::config(
                "evaluation.num_points",
                0,
                "must be positive",
            ));
        }
        if !(e.hit_threshold > 0.0 && e.hit_threshold.is_finite()) {
            return Err(Error::config(
                "evaluation.hit_threshold",
                e.hit_threshold,
                "must be a positive distance [m]",
            ));
        }
        if !(0.0..1.0).contains(&e.feature_match_threshold) {
            return Err(Error::config(
                "evaluation.feature_match_threshold",
                e.feature_match_threshold,
                "must be in [0, 1)",
            ));
        }
        Ok(())
    }

    fn validate_data(&self) -> Result<()> {
        let d = &self.data;
        if !(d.voxel_size > 0.0 && d.voxel_size.is_finite()) {
            return Err(Error::config(
                "data.voxel_size",
                d.voxel_size,
                "must be a positive length [m]",
            ));
        }
        if let Some(r) = d.max_range
            && !(r > d.voxel_size && r.is_finite())
        {
            return Err(Error::config(
                "data.max_range",
                r,
                "must be a finite range larger than the voxel [m]",
            ));
        }
        if d.train_pairs.is_none() && d.train_sequences.is_empty() {
            return Err(Error::config(
                "data.train_sequences",
                "[]",
                "name at least one training sequence (or data.train_pairs)",
            ));
        }
        if d.min_positive_pairs == 0 {
            return Err(Error::config(
                "data.min_positive_pairs",
                0,
                "the metric loss needs at least one positive pair",
            ));
        }
        if d.max_pairs_per_epoch == Some(0) {
            return Err(Error::config(
                "data.max_pairs_per_epoch",
                0,
                "must be positive (or absent for all pairs)",
            ));
        }
        d.aggregate.validate()?;
        if d.pairs.window_frames.is_some_and(|w| w < 2) {
            return Err(Error::config(
                "data.pairs.window_frames",
                d.pairs.window_frames.unwrap_or(0),
                "must be at least 2",
            ));
        }
        if d.pairs.step == Step::Fixed(0) {
            return Err(Error::config(
                "data.pairs.step",
                "fixed 0",
                "a fixed step must be at least 1 frame",
            ));
        }
        d.augmentation.validate()
    }

    fn validate_optimiser(&self) -> Result<()> {
        let o = &self.optimiser;
        let check = |field: &str, v: f64, ok: bool, reason: &str| -> Result<()> {
            if ok && v.is_finite() {
                Ok(())
            } else {
                Err(Error::config(format!("optimiser.{field}"), v, reason))
            }
        };
        check(
            "learning_rate",
            o.learning_rate,
            o.learning_rate > 0.0,
            "must be positive",
        )?;
        check(
            "momentum",
            o.momentum,
            (0.0..1.0).contains(&o.momentum),
            "must be in [0, 1)",
        )?;
        check(
            "weight_decay",
            o.weight_decay,
            o.weight_decay >= 0.0,
            "must be non-negative",
        )?;
        check(
            "dampening",
            o.dampening,
            (0.0..=1.0).contains(&o.dampening),
            "must be in [0, 1]",
        )?;
        if o.nesterov && (o.momentum == 0.0 || o.dampening != 0.0) {
            return Err(Error::config(
                "optimiser.nesterov",
                true,
                "needs a positive momentum and zero dampening (as PyTorch)",
            ));
        }
        check(
            "lr_decay",
            o.lr_decay,
            o.lr_decay > 0.0 && o.lr_decay <= 1.0,
            "must be in (0, 1]",
        )?;
        check(
            "min_learning_rate",
            o.min_learning_rate,
            o.min_learning_rate >= 0.0 && o.min_learning_rate <= o.learning_rate,
            "must be in [0, optimiser.learning_rate]",
        )?;
        check(
            "beta1",
            o.beta1,
            (0.0..1.0).contains(&o.beta1),
            "must be in [0, 1)",
        )?;
        check(
            "beta2",
            o.beta2,
            (0.0..1.0).contains(&o.beta2),
            "must be in [0, 1)",
        )?;
        check("eps", o.eps, o.eps > 0.0, "must be positive")
    }

    fn validate_schedule(&self) -> Result<()> {
        let s = &self.schedule;
        if !(0.0..=1.0).contains(&s.max_skipped_fraction) {
            return Err(Error::config(
                "schedule.max_skipped_fraction",
                s.max_skipped_fraction,
                "must be in [0, 1]",
            ));
        }
        if s.batch_size == 0 {
            return Err(Error::config(
                "schedule.batch_size",
                0,
                "must be at least 1 pair",
            ));
        }
        if s.stages.is_empty() {
            return Err(Error::config(
                "schedule.stages",
                "[]",
                "name at least one stage",
            ));
        }
        for (i, st) in s.stages.iter().enumerate() {
            let key = |f: &str| format!("schedule.stages[{i}].{f}");
            if !plain_name(&st.name) {
                return Err(Error::config(
                    key("name"),
                    &st.name,
                    "must be a plain name (letters, digits, '-', '_', '.')",
                ));
            }
            if s.stages[..i].iter().any(|o| o.name == st.name) {
                return Err(Error::config(
                    key("name"),
                    &st.name,
                    "stage names must differ",
                ));
            }
            if !(st.min_distance.is_finite() && st.min_distance >= 0.0) {
                return Err(Error::config(
                    key("min_distance"),
                    st.min_distance,
                    "must be a non-negative distance [m]",
                ));
            }
            if !(st.max_distance.is_finite() && st.max_distance >= st.min_distance) {
                return Err(Error::config(
                    key("max_distance"),
                    st.max_distance,
                    "must be finite and at least min_distance [m]",
                ));
            }
            if st.num_epochs == 0 {
                return Err(Error::config(key("num_epochs"), 0, "must be at least 1"));
            }
        }
        Ok(())
    }

    /// The stage called `name`, if any.
    pub fn stage_index(&self, name: &str) -> Option<usize> {
        self.schedule.stages.iter().position(|s| s.name == name)
    }

    /// APR's pair distillation for stage `stage` (the stage's range, ψ and α of the APC).
    pub fn pair_config(&self, stage: usize) -> apr_data::AprPairConfig {
        let st = &self.schedule.stages[stage];
        let p = &self.data.pairs;
        apr_data::AprPairConfig {
            min_distance: st.min_distance,
            max_distance: st.max_distance,
            num_per_side: self.data.aggregate.num_per_side,
            spacing: self.data.aggregate.spacing,
            require_non_key_frames: p.require_non_key_frames,
            window_frames: p.window_frames,
            start: p.start,
            step: p.step,
            seed: p.seed,
        }
    }

    /// The radius of positive pairs \[m\] (`positive_radius_voxels` × voxel, 0.45 m for KITTI).
    pub fn positive_radius(&self) -> f32 {
        (self.loss.contrastive.positive_radius_voxels * self.data.voxel_size as f64) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_and_round_trip() {
        let c = ExperimentConfig::default();
        c.validate().unwrap();
        assert_eq!(c.optimiser.learning_rate, 0.1);
        assert_eq!(c.optimiser.momentum, 0.8);
        assert_eq!(c.optimiser.weight_decay, 1e-4);
        assert_eq!(c.optimiser.lr_decay, 0.99);
        assert_eq!(c.schedule.batch_size, 4);
        assert_eq!(c.schedule.stages[0].max_distance, 20.0);
        assert_eq!(c.evaluation.hit_threshold, 0.3);
        assert!((c.positive_radius() - 0.45).abs() < 1e-6);
        let text = c.to_toml_string().unwrap();
        let back = ExperimentConfig::from_toml_str(&text, "<round trip>").unwrap();
        assert_eq!(back, c);
        assert_eq!(
            ExperimentConfig::from_toml_str("", "<empty>").unwrap(),
            ExperimentConfig::default()
        );
    }

    #[test]
    fn unknown_keys_are_rejected_in_every_section() {
        for bad in [
            "nme = \"x\"",
            "[data]\nvoxel = 0.3",
            "[model]\nmethod = \"apr\"\nencoder_dim = 3",
            "[model.encoder]\nout_dim = 16",
            "[decoder]\nphi = 4",
            "[loss]\nlambda1 = 1.0",
            "[optimiser]\nlr = 0.1",
            "[schedule]\nbatch = 4",
            "[[schedule.stages]]\nname = \"a\"\nmin_distance = 5.0\nmax_distance = 9.0\nnum_epochs = 1\nepochs = 2",
            "[evaluation]\nhit = 0.3",
            "[data.augmentation]\nrotation = 1.0",
            "[data.aggregate]\npsi = 3",
        ] {
            let e = ExperimentConfig::from_toml_str(bad, "<test>").unwrap_err();
            assert!(matches!(e, Error::ConfigParse { .. }), "{bad}: {e}");
        }
    }

    #[test]
    fn validation_names_the_key() {
        let mut c = ExperimentConfig::default();
        c.schedule.stages[1].max_distance = 1.0;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("schedule.stages[1].max_distance"), "{e}");
        let mut c = ExperimentConfig::default();
        c.optimiser.momentum = 1.5;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("optimiser.momentum")
        );
        let c = ExperimentConfig {
            name: "../x".into(),
            ..Default::default()
        };
        assert!(c.validate().is_err());
        let mut c = ExperimentConfig::default();
        c.model.encoder.in_channels = 3;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("in_channels")
        );
        for (key, set) in [
            (
                "optimiser.beta1",
                (|c: &mut OptimiserConfig| c.beta1 = 1.0) as fn(&mut _),
            ),
            ("optimiser.beta2", |c| c.beta2 = -0.1),
            ("optimiser.eps", |c| c.eps = 0.0),
        ] {
            let mut c = ExperimentConfig::default();
            c.optimiser.kind = OptimiserKind::AdamW;
            set(&mut c.optimiser);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(key), "{key}: {e}");
        }
        let c = ExperimentConfig::from_toml_str(
            "[optimiser]\nkind = \"adamw\"\nlearning_rate = 1e-3",
            "<adamw>",
        )
        .unwrap();
        assert_eq!(c.optimiser.kind, OptimiserKind::AdamW);
        c.validate().unwrap();
        let e = ExperimentConfig::from_toml_str("[optimiser]\nkind = \"lamb\"", "<lamb>")
            .unwrap_err()
            .to_string();
        assert!(e.contains("lamb"), "{e}");
        let mut c = ExperimentConfig::default();
        c.schedule.stages[1].name = "pretrain".into();
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("must differ")
        );
    }
}
