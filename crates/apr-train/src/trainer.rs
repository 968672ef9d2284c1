//! The training loop (FCGF `lib/trainer.py`, FCGF_APR `lib/complement_trainer.py`; paper §5
//! "Training Strategy"; docs/REFERENCES.md, the training, validation and two-stage rows).
//!
//! ```text
//! for each stage (pretrain [5, 20] m, finetune [5, d2] m, …):
//!     pairs ← distil the stage's range (or the pair lists); validation subset fixed per stage
//!     validate once before the first epoch (FCGF)
//!     for epoch e: lr = lr₀·γ^e
//!         shuffle the pairs (stream (stage, e)); batches of B in that order
//!         per batch: samples (augmentation stream (stage, e, position)); drop unusable pairs
//!                    encoder on sources, encoder on targets, loss (stream (stage, e, step))
//!                    non-finite loss or gradient ⇒ skip (running statistics restored), count
//!                    backward; SGD step
//!         validate (feature-match recall) ⇒ best checkpoint if it improved; last checkpoint
//!     next stage: the previous stage's weights only (fresh optimiser, lr, epoch counter)
//! ```
//!
//! **Exact resume.** A checkpoint stores the weights (running statistics included), the
//! optimiser state and the [`TrainingState`] counters, and every random stream is derived from
//! the seed and those counters, so a run resumed from any checkpoint, also one written mid-epoch,
//! takes bit-for-bit the steps of the uninterrupted run on the same machine: every reduction
//! in the step has a fixed order (apr-sparse's kernels, candle's CPU reductions, the
//! deterministic k-d trees), and the samples of a batch are prepared in parallel but each
//! from its own stream.
//!
//! **Files.** The trainer writes only in the checkpoint folder its caller names:
//! `last.safetensors` (the resume point, after every epoch and every
//! `checkpoint_every_steps`), `<stage>-best.safetensors` (best validation of the stage: the
//! feature-match recall, Predator's circle recall),
//! `<stage>-last.safetensors` (the stage's final weights) and `encoder.safetensors` (the final
//! encoder, weights only). Metrics go to the caller's [`Observer`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use apr_decoder::LossValues;
use candle_core::{Device, Tensor};
use rand::Rng;
use rand::seq::SliceRandom;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, Checkpoint, EpochSums, TrainingState};
use crate::config::{ExperimentConfig, StageInit};
use crate::data::{
    AugmentMode, PairRef, PredatorSampleOptions, Sample, SampleOptions, SampleSource, TrainingData,
    distill_pairs, pairs_from_list,
};
use crate::model::{Model, PredatorLossValues};
use crate::optim::{Optimiser, StepPosition, learning_rate};
use crate::rng::{Purpose, stream};
use crate::validate::{ValidationSummary, hit_ratio};
use crate::{Error, Result};
use apr_model::Backbone;

/// Why a step did not update the weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SkipReason {
    /// The loss was NaN or infinite.
    NonFiniteLoss,
    /// A gradient was NaN or infinite.
    NonFiniteGradient,
    /// No pair of the batch was usable.
    EmptyBatch,
}

/// Wall time of the parts of a step \[s\].
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StepTiming {
    /// Loading frames and APCs, augmentation, voxelization, positive pairs \[s\].
    pub data: f64,
    /// Encoder on both sides, decoder, losses (k-d trees of the Chamfer targets included) \[s\].
    pub forward: f64,
    /// Back-propagation and the gradient norm \[s\].
    pub backward: f64,
    /// The SGD update \[s\].
    pub optimiser: f64,
}

/// The result of [`train_step`] on prepared samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepOutcome {
    /// The loss terms (also when the step was skipped for a non-finite value).
    pub loss: Option<LossValues>,
    /// The positive term of the hardest-contrastive loss \[1\].
    pub positive_loss: f64,
    /// The negative term \[1\].
    pub negative_loss: f64,
    /// Positive pairs used by the loss.
    pub num_positive: usize,
    /// Hardest negatives kept per side.
    pub num_negative: [usize; 2],
    /// Predator's loss terms (the contrastive fields are then NaN and 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub predator: Option<PredatorLossValues>,
    /// L2 norm of all gradients \[1\].
    pub grad_norm: f64,
    /// Why the weights were not updated, if they were not.
    pub skipped: Option<SkipReason>,
    /// Forward, backward and optimiser time (data is the caller's).
    pub timing: StepTiming,
}

/// One optimiser step of `model` on prepared `samples` at learning rate `lr`: forward, loss,
/// backward, update (module docs). A non-finite loss or gradient leaves the weights, the
/// optimiser state and the running statistics as they were and is reported in
/// [`StepOutcome::skipped`].
pub fn train_step<R: Rng + ?Sized>(
    model: &Model,
    optimiser: &mut Optimiser,
    samples: &[Sample],
    config: &ExperimentConfig,
    lr: f64,
    rng: &mut R,
) -> Result<StepOutcome> {
    let mut out = StepOutcome {
        loss: None,
        positive_loss: f64::NAN,
        negative_loss: f64::NAN,
        num_positive: 0,
        num_negative: [0, 0],
        predator: None,
        grad_norm: f64::NAN,
        skipped: None,
        timing: StepTiming::default(),
    };
    if samples.is_empty() {
        out.skipped = Some(SkipReason::EmptyBatch);
        return Ok(out);
    }
    let t = Instant::now();
    let snapshot = model.snapshot_running_stats()?;
    let loss = model.batch_loss(samples, config, rng)?;
    let values = loss.total.values()?;
    let scalar = |t: &Tensor| -> Result<f64> {
        Ok(t.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?)
    };
    if let Some(c) = &loss.contrastive {
        out.positive_loss = scalar(&c.positive)?;
        out.negative_loss = scalar(&c.negative)?;
        out.num_positive = c.num_positive;
        out.num_negative = c.num_negative;
    }
    if let Some(p) = loss.predator {
        out.num_positive = p.num_correspondences.round() as usize;
        out.predator = Some(p);
    }
    out.loss = Some(values);
    out.timing.forward = t.elapsed().as_secs_f64();
    if !values.total.is_finite() {
        Model::restore_running_stats(&snapshot)?;
        out.skipped = Some(SkipReason::NonFiniteLoss);
        return Ok(out);
    }
    let t = Instant::now();
    let grads = loss.total.total.backward()?;
    let params = model.trainable_vars();
    let mut sq = 0f64;
    for (_, v) in &params {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g
                .sqr()?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    out.grad_norm = sq.sqrt();
    out.timing.backward = t.elapsed().as_secs_f64();
    if !out.grad_norm.is_finite() {
        Model::restore_running_stats(&snapshot)?;
        out.skipped = Some(SkipReason::NonFiniteGradient);
        return Ok(out);
    }
    let t = Instant::now();
    optimiser.step(&params, &grads, lr)?;
    out.timing.optimiser = t.elapsed().as_secs_f64();
    Ok(out)
}

/// What the loop reports after each step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// Stage name.
    pub stage: String,
    /// Stage index.
    pub stage_index: usize,
    /// Epoch (0-based) within the stage.
    pub epoch: usize,
    /// Step (0-based) within the epoch.
    pub step: usize,
    /// Steps in this epoch.
    pub num_steps: usize,
    /// Steps completed over the run, this one included.
    pub global_step: u64,
    /// Learning rate of the epoch \[1\].
    pub learning_rate: f64,
    /// Pairs used.
    pub num_samples: usize,
    /// Pairs of the batch left out (too few positives, empty APC).
    pub num_dropped: usize,
    /// The step itself.
    #[serde(flatten)]
    pub outcome: StepOutcome,
}

/// What the loop reports after each validation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValidationRecord {
    /// Stage name.
    pub stage: String,
    /// Stage index.
    pub stage_index: usize,
    /// Epochs of the stage completed before this validation (0: before training).
    pub epoch: usize,
    /// Steps completed over the run.
    pub global_step: u64,
    /// The result.
    #[serde(flatten)]
    pub summary: ValidationSummary,
    /// Wall time \[s\].
    pub elapsed: f64,
}

/// What the loop reports after each epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// Stage name.
    pub stage: String,
    /// Stage index.
    pub stage_index: usize,
    /// Epochs of the stage completed (1-based, this one included).
    pub epoch: usize,
    /// Epochs of the stage.
    pub num_epochs: usize,
    /// Steps completed over the run.
    pub global_step: u64,
    /// Learning rate of the epoch's last step \[1\].
    pub learning_rate: f64,
    /// Steps that updated the weights.
    pub num_steps: usize,
    /// Steps skipped.
    pub num_skipped: usize,
    /// Mean total loss over the updating steps \[1\].
    pub mean_loss: f64,
    /// Mean metric loss \[1\].
    pub mean_metric_loss: f64,
    /// Mean Σ Chamfer \[m²\].
    pub mean_chamfer: f64,
    /// Mean Σ offset L2 \[m²\].
    pub mean_offset_l2: f64,
    /// Validation after the epoch.
    pub validation: Option<ValidationSummary>,
    /// Whether it is the best of the stage so far.
    pub is_best: bool,
}

/// A stage as it starts (or resumes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageInfo {
    /// Stage index.
    pub index: usize,
    /// Name.
    pub name: String,
    /// Epochs.
    pub num_epochs: usize,
    /// Epoch it starts at (0 unless resumed).
    pub start_epoch: usize,
    /// Step of that epoch it starts at.
    pub start_step: usize,
    /// Training pairs of the stage.
    pub num_train_pairs: usize,
    /// Validation pairs used.
    pub num_val_pairs: usize,
    /// Steps per epoch.
    pub steps_per_epoch: usize,
}

/// Receives the loop's records; every method has a do-nothing default.
pub trait Observer {
    /// A stage starts or resumes.
    fn on_stage_start(&mut self, _info: &StageInfo) {}
    /// A step finished.
    fn on_step(&mut self, _record: &StepRecord) {}
    /// A validation finished.
    fn on_validation(&mut self, _record: &ValidationRecord) {}
    /// An epoch finished (after its validation and best checkpoint, before the resumable
    /// `last.safetensors` of its end, so that a log flushed by
    /// [`Observer::before_checkpoint`] holds the record whenever the checkpoint does).
    fn on_epoch(&mut self, _record: &EpochRecord) {}
    /// A checkpoint is about to be written: everything reported so far belongs to it, so an
    /// observer that logs should make its log durable now (flush, `fsync`). A run resumed
    /// from that checkpoint continues right after the last record reported before it.
    fn before_checkpoint(&mut self) {}
    /// A checkpoint was written.
    fn on_checkpoint(&mut self, _path: &Path) {}
    /// Asked after every step and epoch: `true` writes `last.safetensors` and returns
    /// [`RunOutcome::Stopped`].
    fn should_stop(&mut self) -> bool {
        false
    }
}

/// An observer that ignores everything.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoObserver;

impl Observer for NoObserver {}

/// How [`Trainer::run`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunOutcome {
    /// Every stage is done.
    Finished,
    /// The observer asked to stop; the run can resume from `last.safetensors`.
    Stopped,
}

#[derive(Debug)]
struct StagePairs {
    stage: usize,
    train: Vec<PairRef>,
    val: Vec<PairRef>,
}

/// The training loop; see the module docs.
#[derive(Debug)]
pub struct Trainer {
    config: ExperimentConfig,
    model: Model,
    optimiser: Optimiser,
    state: TrainingState,
    train: SampleSource,
    val: SampleSource,
    train_list: Option<Vec<PairRef>>,
    val_list: Option<Vec<PairRef>>,
    checkpoint_dir: Option<PathBuf>,
    best_weights: Option<BTreeMap<String, Tensor>>,
    pairs: Option<StagePairs>,
}

impl Trainer {
    /// A new run of `config` on `data` (validated first). Checkpoints go to
    /// `checkpoint_dir` when given (created if needed).
    pub fn new(
        config: ExperimentConfig,
        data: TrainingData,
        checkpoint_dir: Option<PathBuf>,
    ) -> Result<Trainer> {
        config.validate()?;
        let device = Device::Cpu;
        let mut model = Model::new(&config, &device)?;
        if let Some(path) = &config.schedule.init_weights {
            let ck = Checkpoint::read(path)?;
            ck.load_vars(&model.named_vars(), false)?;
            if config.backbone() == Backbone::Predator {
                model.set_neighbor_limits(ck.neighbor_limits().map(<[usize]>::to_vec));
            }
            tracing::info!(path = %path.display(), "initial weights loaded");
        }
        let predator = (config.backbone() == Backbone::Predator).then(|| PredatorSampleOptions {
            network: config.model.predator.clone(),
            settings: config.predator.clone(),
            limits: model.neighbor_limits().map(<[usize]>::to_vec),
        });
        let options = SampleOptions {
            voxel_size: config.data.voxel_size,
            max_range: config.data.max_range,
            positive_radius: config.positive_radius(),
            augmentation: config.data.augmentation.clone(),
            predator,
        };
        let train_list = data
            .train_pairs
            .as_ref()
            .map(|l| pairs_from_list(&data.train, l))
            .transpose()?;
        let val_list = data
            .val_pairs
            .as_ref()
            .map(|l| pairs_from_list(&data.val, l))
            .transpose()?;
        let aggregate = config.is_apr().then(|| config.data.aggregate.clone());
        let train = SampleSource::new(
            data.train,
            options.clone(),
            aggregate,
            data.apc_cache,
            config.data.apc_memory_capacity,
        );
        let val = SampleSource::new(data.val, options, None, None, 0);
        if let Some(dir) = &checkpoint_dir {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        Ok(Trainer {
            optimiser: Optimiser::new(&config.optimiser),
            config,
            model,
            state: TrainingState::default(),
            train,
            val,
            train_list,
            val_list,
            checkpoint_dir,
            best_weights: None,
            pairs: None,
        })
    }

    /// Continues the run of a training checkpoint: weights, optimiser state, counters and streams
    /// as they were. `config` must equal the checkpoint's.
    pub fn resume(
        config: ExperimentConfig,
        data: TrainingData,
        checkpoint_dir: Option<PathBuf>,
        checkpoint: &Path,
    ) -> Result<Trainer> {
        let ck = Checkpoint::read(checkpoint)?;
        if ck.config() != &config {
            return Err(Error::checkpoint(
                checkpoint,
                "it was written with another experiment config (compare its `apr.config` \
                 metadata with the run's config.toml)",
            ));
        }
        let state = ck.state().cloned().ok_or_else(|| {
            Error::checkpoint(checkpoint, "holds weights only, no training state")
        })?;
        let mut config = config;
        // The initial weights are in the checkpoint already.
        config.schedule.init_weights = None;
        let mut t = Trainer::new(config, data, checkpoint_dir)?;
        t.config = ck.config().clone();
        ck.load_vars(&t.model.named_vars(), true)?;
        t.optimiser
            .set_state(&ck.optimiser_state(&t.model.trainable_vars())?)?;
        if t.config.backbone() == Backbone::Predator {
            let limits = ck.neighbor_limits().map(<[usize]>::to_vec).ok_or_else(|| {
                Error::checkpoint(checkpoint, "a Predator run without `apr.neighbor_limits`")
            })?;
            t.set_neighbor_limits(limits);
        }
        t.model.set_saliency_on(state.saliency_on);
        t.state = state;
        tracing::info!(
            path = %checkpoint.display(),
            stage = t.state.stage,
            epoch = t.state.epoch,
            step = t.state.step_in_epoch,
            "resumed"
        );
        Ok(t)
    }

    /// The config.
    pub fn config(&self) -> &ExperimentConfig {
        &self.config
    }

    fn set_neighbor_limits(&mut self, limits: Vec<usize>) {
        self.train.set_neighbor_limits(Some(limits.clone()));
        self.val.set_neighbor_limits(Some(limits.clone()));
        self.model.set_neighbor_limits(Some(limits));
    }

    /// Predator's `calibrate_neighbors` on the current stage's training pairs (module docs of
    /// `apr_model::predator`): pairs in a seeded order, augmented as in training, until every
    /// layer has counted more than `min_samples` points (or `max_pairs` pairs were read).
    fn calibrate(&mut self) -> Result<Vec<usize>> {
        let c = self.config.predator.calibration.clone();
        let layers = self.config.model.predator.num_layers;
        let mut options = self.train.options().clone();
        if let Some(p) = options.predator.as_mut() {
            p.limits = Some(c.uncut_limits(layers));
        }
        let source = SampleSource::new(self.train.sources().to_vec(), options, None, None, 0);
        let mut order = self
            .pairs
            .as_ref()
            .expect("stage pairs are set")
            .train
            .clone();
        order.shuffle(&mut stream(self.config.seed, Purpose::Calibration, &[]));
        let mut cal = c.histograms(layers);
        let mut read = 0;
        for (k, &pair) in order.iter().take(c.max_pairs).enumerate() {
            let mut rng = stream(self.config.seed, Purpose::Calibration, &[k as u64]);
            let s = source.sample(pair, AugmentMode::Train, Some(&mut rng))?;
            read += 1;
            if let Some(input) = &s.predator {
                cal.add(&input.pyramid)?;
            }
            if c.enough(&cal) {
                break;
            }
        }
        let limits = c.limits(&cal);
        tracing::info!(
            ?limits,
            pairs = read,
            samples = cal.min_samples(),
            "neighbour limits calibrated"
        );
        Ok(limits)
    }

    /// The model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Where the run stands.
    pub fn state(&self) -> &TrainingState {
        &self.state
    }

    fn stage_pairs(&mut self, stage: usize) -> Result<()> {
        if self.pairs.as_ref().is_some_and(|p| p.stage == stage) {
            return Ok(());
        }
        let st = &self.config.schedule.stages[stage];
        let pair_cfg = self.config.pair_config(stage);
        let train = match &self.train_list {
            Some(l) => l.clone(),
            None => distill_pairs(self.train.sources(), &pair_cfg)?,
        };
        if train.is_empty() {
            return Err(Error::NoPairs {
                what: format!("training pairs in stage `{}`", st.name),
                hint: format!(
                    "[{}, {}] m with ψ = {}, α = {} m over {} sequences: check data.root, the \
                     sequences, their length and data.aggregate",
                    st.min_distance,
                    st.max_distance,
                    pair_cfg.num_per_side,
                    pair_cfg.spacing,
                    self.train.sources().len()
                ),
            });
        }
        let mut val = match &self.val_list {
            Some(l) => l.clone(),
            None if self.val.sources().is_empty() => Vec::new(),
            None => distill_pairs(self.val.sources(), &pair_cfg)?,
        };
        if val.is_empty() && !self.val.sources().is_empty() {
            return Err(Error::NoPairs {
                what: format!("validation pairs in stage `{}`", st.name),
                hint: "the validation sequences gave none for this range".to_string(),
            });
        }
        if val.len() > self.config.evaluation.max_pairs {
            let mut rng = stream(self.config.seed, Purpose::Validation, &[stage as u64]);
            val.shuffle(&mut rng);
            val.truncate(self.config.evaluation.max_pairs);
        }
        if val.is_empty() {
            tracing::warn!("no validation sequences: no validation, no best checkpoint");
        }
        self.pairs = Some(StagePairs { stage, train, val });
        Ok(())
    }

    fn epoch_order(&self, stage: usize, epoch: usize, num_pairs: usize) -> Vec<usize> {
        let mut order: Vec<usize> = (0..num_pairs).collect();
        let mut rng = stream(
            self.config.seed,
            Purpose::Shuffle,
            &[stage as u64, epoch as u64],
        );
        order.shuffle(&mut rng);
        if let Some(m) = self.config.data.max_pairs_per_epoch {
            order.truncate(m);
        }
        order
    }

    /// Feature-match recall of the current model on `pairs` of the validation sources
    /// (module docs of [`crate::validate`]); the same samples every call for a stage.
    pub fn validate_pairs(&self, stage: usize, pairs: &[PairRef]) -> Result<ValidationSummary> {
        let eval = &self.config.evaluation;
        let mode = if eval.augment {
            AugmentMode::RigidOnly
        } else {
            AugmentMode::None
        };
        let mut hits = Vec::with_capacity(pairs.len());
        let mut circle_recalls = Vec::new();
        for (k, &pair) in pairs.iter().enumerate() {
            let key = [stage as u64, k as u64];
            let mut aug = stream(self.config.seed, Purpose::Validation, &[key[0], key[1], 0]);
            let s = self.val.sample(pair, mode, Some(&mut aug))?;
            let mut rng = stream(self.config.seed, Purpose::Validation, &[key[0], key[1], 1]);
            let (f0, f1) = if self.config.backbone() == Backbone::Predator {
                if s.predator.is_none() {
                    // An empty scan: no descriptor, no hit.
                    hits.push(0.0);
                    circle_recalls.push(0.0);
                    continue;
                }
                let (fs, ft, _) = self.model.predator_pair(&s)?;
                let aligned = s.aligned_source_points();
                let mut sub = stream(self.config.seed, Purpose::Validation, &[key[0], key[1], 2]);
                let c = apr_decoder::circle_loss(
                    &fs,
                    &ft,
                    &aligned,
                    &s.target.points,
                    &s.positives,
                    &self.config.predator.circle,
                    &mut sub,
                )?;
                circle_recalls.push(c.map_or(0.0, |c| c.recall));
                (fs, ft)
            } else {
                (
                    self.model.describe(&s.source.coords, &s.source.features)?,
                    self.model.describe(&s.target.coords, &s.target.features)?,
                )
            };
            hits.push(hit_ratio(
                &s.source.points,
                &f0,
                &s.target.points,
                &f1,
                &s.target_from_source,
                eval,
                &mut rng,
            )?);
        }
        let mut summary = ValidationSummary::from_hit_ratios(&hits, eval);
        if self.config.backbone() == Backbone::Predator {
            let n = circle_recalls.len().max(1) as f64;
            summary.circle_recall = Some(circle_recalls.iter().sum::<f64>() / n);
        }
        Ok(summary)
    }

    fn validate_stage(&self, obs: &mut dyn Observer) -> Result<Option<ValidationSummary>> {
        let Some(p) = &self.pairs else {
            return Ok(None);
        };
        if p.val.is_empty() {
            return Ok(None);
        }
        let t = Instant::now();
        let summary = self.validate_pairs(p.stage, &p.val)?;
        obs.on_validation(&ValidationRecord {
            stage: self.config.schedule.stages[p.stage].name.clone(),
            stage_index: p.stage,
            epoch: self.state.epoch,
            global_step: self.state.global_step,
            summary: summary.clone(),
            elapsed: t.elapsed().as_secs_f64(),
        });
        Ok(Some(summary))
    }

    fn checkpoint_path(&self, file: &str) -> Option<PathBuf> {
        self.checkpoint_dir.as_ref().map(|d| d.join(file))
    }

    fn save(&self, file: &str, obs: &mut dyn Observer) -> Result<()> {
        let Some(path) = self.checkpoint_path(file) else {
            return Ok(());
        };
        obs.before_checkpoint();
        checkpoint::save_training(
            &path,
            &self.config,
            &self.model,
            &self.optimiser,
            &self.state,
        )?;
        obs.on_checkpoint(&path);
        Ok(())
    }

    fn weights_snapshot(&self) -> Result<BTreeMap<String, Tensor>> {
        self.model
            .named_vars()
            .into_iter()
            .map(|(n, v)| Ok((n, v.as_tensor().copy()?)))
            .collect()
    }

    /// One batch of the current epoch: samples, then [`train_step`].
    fn step(
        &mut self,
        stage: usize,
        epoch: usize,
        step: usize,
        batch: &[usize],
        lr: f64,
    ) -> Result<StepRecord> {
        let t = Instant::now();
        let pairs = &self.pairs.as_ref().expect("stage pairs are set").train;
        let seed = self.config.seed;
        let base = step * self.config.schedule.batch_size;
        let items: Vec<(usize, PairRef)> = batch
            .iter()
            .enumerate()
            .map(|(i, &pi)| (base + i, pairs[pi]))
            .collect();
        let samples: Vec<Sample> = items
            .par_iter()
            .map(|&(k, pair)| {
                let mut rng = stream(
                    seed,
                    Purpose::Augment,
                    &[stage as u64, epoch as u64, k as u64],
                );
                self.train.sample(pair, AugmentMode::Train, Some(&mut rng))
            })
            .collect::<Result<_>>()?;
        let min_pos = self.config.data.min_positive_pairs;
        let apr = self.config.is_apr();
        let predator = self.config.backbone() == Backbone::Predator;
        let (usable, dropped): (Vec<Sample>, Vec<Sample>) = samples.into_iter().partition(|s| {
            s.positives.len() >= min_pos
                && (!predator || s.predator.is_some())
                && (!apr
                    || (s.source.apc.as_ref().is_some_and(|a| !a.is_empty())
                        && s.target.apc.as_ref().is_some_and(|a| !a.is_empty())))
        });
        for s in &dropped {
            tracing::debug!(
                sequence = %self.train.sources()[s.pair.sequence].name,
                t0 = s.pair.t0,
                t1 = s.pair.t1,
                num_positive = s.positives.len(),
                "pair left out of its batch"
            );
        }
        let data_time = t.elapsed().as_secs_f64();
        let mut rng = stream(
            seed,
            Purpose::Loss,
            &[stage as u64, epoch as u64, step as u64],
        );
        let mut outcome = train_step(
            &self.model,
            &mut self.optimiser,
            &usable,
            &self.config,
            lr,
            &mut rng,
        )?;
        outcome.timing.data = data_time;
        Ok(StepRecord {
            stage: self.config.schedule.stages[stage].name.clone(),
            stage_index: stage,
            epoch,
            step,
            num_steps: 0,
            global_step: self.state.global_step + 1,
            learning_rate: lr,
            num_samples: usable.len(),
            num_dropped: dropped.len(),
            outcome,
        })
    }

    /// Runs (or continues) the schedule until every stage is done or `observer` asks to
    /// stop.
    pub fn run(&mut self, observer: &mut dyn Observer) -> Result<RunOutcome> {
        while !self.state.finished {
            let stage = self.state.stage;
            self.stage_pairs(stage)?;
            if self.config.backbone() == Backbone::Predator
                && self.model.neighbor_limits().is_none()
            {
                let limits = self.calibrate()?;
                self.set_neighbor_limits(limits);
            }
            let st = self.config.schedule.stages[stage].clone();
            let b = self.config.schedule.batch_size;
            let (num_train, num_val) = {
                let p = self.pairs.as_ref().expect("set above");
                (p.train.len(), p.val.len())
            };
            let per_epoch = self
                .config
                .data
                .max_pairs_per_epoch
                .map_or(num_train, |m| m.min(num_train));
            observer.on_stage_start(&StageInfo {
                index: stage,
                name: st.name.clone(),
                num_epochs: st.num_epochs,
                start_epoch: self.state.epoch,
                start_step: self.state.step_in_epoch,
                num_train_pairs: num_train,
                num_val_pairs: num_val,
                steps_per_epoch: per_epoch.div_ceil(b),
            });
            if !self.state.initial_validation_done
                && self.state.epoch == 0
                && self.state.step_in_epoch == 0
            {
                if self.config.evaluation.validate_before_training {
                    self.validate_stage(observer)?;
                }
                self.state.initial_validation_done = true;
            }
            while self.state.epoch < st.num_epochs {
                let epoch = self.state.epoch;
                let order = self.epoch_order(stage, epoch, num_train);
                let batches: Vec<Vec<usize>> = order.chunks(b).map(<[usize]>::to_vec).collect();
                let position = |step: usize| StepPosition {
                    epoch,
                    step,
                    steps_per_epoch: per_epoch.div_ceil(b),
                    num_epochs: st.num_epochs,
                };
                for step in self.state.step_in_epoch..batches.len() {
                    let lr = learning_rate(&self.config.optimiser, position(step));
                    let mut rec = self.step(stage, epoch, step, &batches[step], lr)?;
                    rec.num_steps = batches.len();
                    let accounted = self.account(&rec);
                    self.state.step_in_epoch = step + 1;
                    self.state.global_step += 1;
                    observer.on_step(&rec);
                    accounted?;
                    let every = self.config.schedule.checkpoint_every_steps as u64;
                    let stop = observer.should_stop();
                    // The epoch's last step is saved by the epoch's end, after its validation:
                    // a checkpoint between the two would let a resumed run validate twice.
                    let periodic = every > 0
                        && self.state.global_step.is_multiple_of(every)
                        && step + 1 < batches.len();
                    if stop || periodic {
                        self.save("last.safetensors", observer)?;
                    }
                    if stop {
                        return Ok(RunOutcome::Stopped);
                    }
                }
                self.state.epoch += 1;
                self.state.step_in_epoch = 0;
                let validation = self.validate_stage(observer)?;
                if let Some(r) = validation.as_ref().and_then(|v| v.circle_recall) {
                    let on = r > self.config.predator.saliency_recall_threshold;
                    self.state.saliency_on = on;
                    self.model.set_saliency_on(on);
                }
                // The stage's best: Predator's by its circle recall (the reference keeps
                // `model_best_recall.pth`), FCGF's by its feature-match recall.
                let metric = validation
                    .as_ref()
                    .map(|v| v.circle_recall.unwrap_or(v.feature_match_recall));
                let is_best = metric.is_some_and(|m| self.state.best_metric.is_none_or(|b| m > b));
                if is_best {
                    self.state.best_metric = metric;
                    self.state.best_epoch = Some(self.state.epoch);
                    if self.config.schedule.stage_init == StageInit::Best {
                        self.best_weights = Some(self.weights_snapshot()?);
                    }
                    self.save(&format!("{}-best.safetensors", st.name), observer)?;
                }
                let sums = std::mem::take(&mut self.state.epoch_sums);
                let mean = |s: f64| {
                    if sums.num_steps == 0 {
                        f64::NAN
                    } else {
                        s / sums.num_steps as f64
                    }
                };
                let record = EpochRecord {
                    stage: st.name.clone(),
                    stage_index: stage,
                    epoch: self.state.epoch,
                    num_epochs: st.num_epochs,
                    global_step: self.state.global_step,
                    learning_rate: learning_rate(
                        &self.config.optimiser,
                        position(batches.len().saturating_sub(1)),
                    ),
                    num_steps: sums.num_steps,
                    num_skipped: sums.num_skipped,
                    mean_loss: mean(sums.total),
                    mean_metric_loss: mean(sums.metric),
                    mean_chamfer: mean(sums.chamfer),
                    mean_offset_l2: mean(sums.offset_l2),
                    validation,
                    is_best,
                };
                observer.on_epoch(&record);
                self.check_skipped(&record)?;
                self.save("last.safetensors", observer)?;
                if observer.should_stop() && self.state.epoch < st.num_epochs {
                    return Ok(RunOutcome::Stopped);
                }
            }
            self.finish_stage(stage, observer)?;
            if observer.should_stop() && !self.state.finished {
                return Ok(RunOutcome::Stopped);
            }
        }
        Ok(RunOutcome::Finished)
    }

    /// Stops the run when more than `schedule.max_skipped_fraction` of an epoch's steps were
    /// skipped: a run that learns nothing must not end as a success.
    fn check_skipped(&self, record: &EpochRecord) -> Result<()> {
        let total = record.num_steps + record.num_skipped;
        let limit = self.config.schedule.max_skipped_fraction;
        if total > 0 && record.num_skipped as f64 > limit * total as f64 {
            return Err(Error::SkippedSteps {
                stage: record.stage.clone(),
                epoch: record.epoch,
                skipped: record.num_skipped,
                total,
                limit,
                empty: self.state.num_empty_batches,
                nonfinite: self.state.num_nonfinite,
            });
        }
        Ok(())
    }

    fn account(&mut self, rec: &StepRecord) -> Result<()> {
        match (rec.outcome.skipped, rec.outcome.loss) {
            (None, Some(l)) => {
                self.state.num_optimiser_steps += 1;
                self.state.epoch_sums.num_steps += 1;
                self.state.epoch_sums.total += l.total;
                self.state.epoch_sums.metric += l.metric;
                self.state.epoch_sums.chamfer += l.chamfer;
                self.state.epoch_sums.offset_l2 += l.offset_l2;
            }
            (Some(SkipReason::EmptyBatch), _) => {
                self.state.epoch_sums.num_skipped += 1;
                self.state.num_empty_batches += 1;
                tracing::warn!(
                    stage = %rec.stage,
                    epoch = rec.epoch,
                    step = rec.step,
                    "no usable pair in the batch; step skipped"
                );
            }
            (Some(reason), loss) => {
                self.state.epoch_sums.num_skipped += 1;
                self.state.num_nonfinite += 1;
                let value = loss.map_or(f64::NAN, |l| l.total);
                tracing::warn!(
                    stage = %rec.stage,
                    epoch = rec.epoch,
                    step = rec.step,
                    ?reason,
                    loss = value,
                    count = self.state.num_nonfinite,
                    "non-finite step skipped"
                );
                if self.state.num_nonfinite > self.config.schedule.max_nonfinite_steps {
                    return Err(Error::NonFiniteLimit {
                        count: self.state.num_nonfinite,
                        limit: self.config.schedule.max_nonfinite_steps,
                        stage: rec.stage.clone(),
                        epoch: rec.epoch,
                        step: rec.step,
                        loss: value,
                    });
                }
            }
            (None, None) => {}
        }
        self.state.num_dropped_samples += rec.num_dropped;
        Ok(())
    }

    fn finish_stage(&mut self, stage: usize, obs: &mut dyn Observer) -> Result<()> {
        let name = self.config.schedule.stages[stage].name.clone();
        self.save(&format!("{name}-last.safetensors"), obs)?;
        if stage + 1 < self.config.schedule.stages.len() {
            if self.config.schedule.stage_init == StageInit::Best {
                self.load_best(&name)?;
            }
            self.optimiser.reset();
            self.state.stage += 1;
            self.state.epoch = 0;
            self.state.step_in_epoch = 0;
            self.state.best_metric = None;
            self.state.best_epoch = None;
            self.state.initial_validation_done = false;
            // Predator's matchability loss starts each stage off, as the reference's fresh
            // trainer of a finetune launch does, until a validation recall passes the threshold.
            self.state.saliency_on = false;
            self.model.set_saliency_on(false);
            self.best_weights = None;
            self.state.epoch_sums = EpochSums::default();
        } else {
            self.state.finished = true;
            if let Some(path) = self.checkpoint_path("encoder.safetensors") {
                checkpoint::save_encoder(&path, &self.config, &self.model)?;
                obs.on_checkpoint(&path);
            }
        }
        self.save("last.safetensors", obs)
    }

    fn load_best(&mut self, stage_name: &str) -> Result<()> {
        if let Some(w) = self.best_weights.take() {
            for (name, var) in self.model.named_vars() {
                if let Some(t) = w.get(&name) {
                    var.set(t)?;
                }
            }
            return Ok(());
        }
        let file = format!("{stage_name}-best.safetensors");
        match self.checkpoint_path(&file) {
            Some(p) if p.is_file() => {
                Checkpoint::read(&p)?.load_vars(&self.model.named_vars(), true)
            }
            _ => {
                tracing::warn!(
                    stage = stage_name,
                    "no best weights of the stage (no validation ran); the next stage starts \
                     from its last weights"
                );
                Ok(())
            }
        }
    }
}
