//! The trained model: the FCGF encoder and, for APR, the decoder, in one `VarMap` with the
//! prefixes `encoder.` and `decoder.` (so the encoder's names after the prefix are FCGF's
//! `state_dict` keys), and the loss of a batch (FCGF_APR `lib/complement_trainer.py`,
//! `GenerativePairTrainer`; docs/REFERENCES.md, the total-loss row):
//!
//! `L = L_ML(F0, F1) + λ1·Σ_clouds CD(P̂, APC) + λ2·Σ_clouds mean ‖Δ‖²`
//!
//! with the encoder run once on the batch's source frames and once on its target frames (as
//! FCGF does), and the decoder on each of the two outputs.
//!
//! For Predator (`model.method = "predator"` / `"predator_apr"`; Predator `lib/trainer.py`,
//! Predator_APR) the network runs once per pair on the pair's pyramid, and
//!
//! `L_pair = w_c·L_circle + w_o·L_overlap + w_s·L_matchability (+ λ1·Σ CD + λ2·Σ L2)`
//!
//! on the raw layer-0 points (`w_s` = `predator.saliency_weight` once the validation recall has
//! switched it on, 0 before), the decoder on each side's descriptors with its offsets added to
//! that side's layer-0 points (input or raw frame, `predator.decoder_frame`). A batch's metric
//! loss is the mean over its pairs (the reference trains one pair per step); a term a pair
//! cannot form (no correspondence closer than the positive radius, …) counts 0.

use apr_backbone::Fcgf;
use apr_backbone::predator::Predator;
use apr_decoder::{
    ChamferTarget, ContrastiveLoss, Decoder, ReconstructionLoss, TotalLoss, circle_loss,
    hardest_contrastive, matchability_loss, overlap_loss, reconstruction_loss,
    stack_positive_pairs,
};
use apr_model::Backbone;
use apr_model::predator::DecoderFrame;
use apr_sparse::{SparseTensor, checkpoint, seeded_var_builder};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use rand::Rng;

use crate::config::ExperimentConfig;
use crate::data::{FrameSample, Sample};
use crate::rng::{Purpose, derive};
use crate::{Error, Result};

/// The encoder network of a [`Model`].
#[derive(Debug, Clone)]
pub enum EncoderNet {
    /// FCGF's U-Net.
    Fcgf(Box<Fcgf>),
    /// Predator's KPFCNN.
    Predator(Box<Predator>),
}

/// Encoder and optional decoder; see the module docs.
#[derive(Clone)]
pub struct Model {
    varmap: VarMap,
    encoder: EncoderNet,
    decoder: Option<Decoder>,
    voxel_size: f64,
    device: Device,
    neighbor_limits: Option<Vec<usize>>,
    saliency_on: bool,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (enc, dec) = self.num_parameters();
        let encoder: &dyn std::fmt::Debug = match &self.encoder {
            EncoderNet::Fcgf(e) => e.config(),
            EncoderNet::Predator(p) => p.config(),
        };
        f.debug_struct("Model")
            .field("encoder", encoder)
            .field("decoder", &self.decoder.as_ref().map(|d| d.config()))
            .field("num_encoder_parameters", &enc)
            .field("num_decoder_parameters", &dec)
            .finish()
    }
}

/// The loss of one batch and its parts.
#[derive(Debug, Clone)]
pub struct BatchLoss {
    /// `L` and its terms.
    pub total: TotalLoss,
    /// FCGF: the hardest-contrastive loss with its positive and negative parts.
    pub contrastive: Option<ContrastiveLoss>,
    /// Predator: its loss terms, means over the batch's pairs.
    pub predator: Option<PredatorLossValues>,
}

/// Predator's loss terms of a batch as numbers, means over its pairs (module docs).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PredatorLossValues {
    /// The circle loss \[1\].
    pub circle: f64,
    /// The overlap loss \[1\].
    pub overlap: f64,
    /// The matchability loss \[1\] (computed whether or not it is weighted in).
    pub matchability: f64,
    /// The weight the matchability loss had \[1\].
    pub matchability_weight: f64,
    /// The circle loss's feature-match recall on the selected correspondences \[1\].
    pub recall: f64,
    /// Correspondences per pair (all, before the circle loss's selection).
    pub num_correspondences: f64,
}

impl Model {
    /// Builds the model of `config` with weights initialised from the experiment seed
    /// (MinkowskiEngine's init for sparse convolutions, PyTorch's for linear layers; BN
    /// `γ = 1`, `β = 0`).
    pub fn new(config: &ExperimentConfig, device: &Device) -> Result<Model> {
        let varmap = VarMap::new();
        let seed = derive(config.seed, Purpose::Init, &[]);
        let vb = seeded_var_builder(&varmap, seed, DType::F32, device);
        let encoder = match config.backbone() {
            Backbone::Fcgf => EncoderNet::Fcgf(Box::new(Fcgf::new(
                &config.model.encoder,
                vb.pp("encoder"),
            )?)),
            Backbone::Predator => EncoderNet::Predator(Box::new(Predator::new(
                &config.model.predator,
                vb.pp("encoder"),
            )?)),
        };
        let decoder = if config.is_apr() {
            Some(Decoder::new(
                &config.decoder,
                config.descriptor_dim(),
                vb.pp("decoder"),
            )?)
        } else {
            None
        };
        Ok(Model {
            varmap,
            encoder,
            decoder,
            voxel_size: config.data.voxel_size as f64,
            device: device.clone(),
            neighbor_limits: None,
            saliency_on: false,
        })
    }

    /// The encoder network.
    pub fn encoder_net(&self) -> &EncoderNet {
        &self.encoder
    }

    /// The FCGF encoder (`None` for Predator).
    pub fn encoder(&self) -> Option<&Fcgf> {
        match &self.encoder {
            EncoderNet::Fcgf(f) => Some(f),
            EncoderNet::Predator(_) => None,
        }
    }

    /// Predator's calibrated neighbour limits (saved with the weights).
    pub fn neighbor_limits(&self) -> Option<&[usize]> {
        self.neighbor_limits.as_deref()
    }

    /// Sets Predator's neighbour limits.
    pub fn set_neighbor_limits(&mut self, limits: Option<Vec<usize>>) {
        self.neighbor_limits = limits;
    }

    /// Whether Predator's matchability loss is weighted in.
    pub fn saliency_on(&self) -> bool {
        self.saliency_on
    }

    /// Switches Predator's matchability loss on or off.
    pub fn set_saliency_on(&mut self, on: bool) {
        self.saliency_on = on;
    }

    /// The decoder, for APR.
    pub fn decoder(&self) -> Option<&Decoder> {
        self.decoder.as_ref()
    }

    /// The device of the variables.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Every variable (running statistics included), sorted by name.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        checkpoint::named_vars(&self.varmap)
    }

    /// The variables the optimiser updates (all but batch-norm running statistics), sorted.
    pub fn trainable_vars(&self) -> Vec<(String, Var)> {
        checkpoint::trainable_vars(&self.varmap)
    }

    /// The batch-norm running statistics, sorted by name.
    pub fn running_stats(&self) -> Vec<(String, Var)> {
        self.named_vars()
            .into_iter()
            .filter(|(n, _)| checkpoint::is_running_stat(n))
            .collect()
    }

    /// Trainable scalars of the encoder and of the decoder.
    pub fn num_parameters(&self) -> (usize, usize) {
        let mut enc = 0;
        let mut dec = 0;
        for (n, v) in self.trainable_vars() {
            if n.starts_with("encoder.") {
                enc += v.elem_count();
            } else {
                dec += v.elem_count();
            }
        }
        (enc, dec)
    }

    /// A copy of the current values of the running statistics (restored when a step is
    /// skipped, so a skipped step leaves no trace).
    pub fn snapshot_running_stats(&self) -> Result<Vec<(Var, Tensor)>> {
        self.running_stats()
            .into_iter()
            .map(|(_, v)| {
                let t = v.as_tensor().copy()?;
                Ok((v, t))
            })
            .collect()
    }

    /// Writes back a [`Model::snapshot_running_stats`].
    pub fn restore_running_stats(snapshot: &[(Var, Tensor)]) -> Result<()> {
        for (v, t) in snapshot {
            v.set(t)?;
        }
        Ok(())
    }

    fn batch_input(&self, frames: &[&FrameSample]) -> Result<SparseTensor> {
        let coords: Vec<&[[i32; 3]]> = frames.iter().map(|f| f.coords.as_slice()).collect();
        let feats: Vec<f32> = frames
            .iter()
            .flat_map(|f| f.features.iter().copied())
            .collect();
        let n = feats.len();
        let x = Tensor::from_vec(feats, (n, 1), &self.device)?;
        Ok(SparseTensor::from_batches(&coords, x)?)
    }

    /// The encoder on a batch of frames (batch index = position in `frames`).
    ///
    /// # Shapes
    /// * result: features `[Σ N_b, out_channels]`
    pub fn encode(&self, frames: &[&FrameSample], train: bool) -> Result<SparseTensor> {
        Ok(self.fcgf()?.forward(&self.batch_input(frames)?, train)?)
    }

    fn fcgf(&self) -> Result<&Fcgf> {
        self.encoder().ok_or_else(|| {
            Error::config(
                "model.method",
                "predator",
                "Predator runs on pairs: use Model::predator_pair",
            )
        })
    }

    /// Predator on a sample's pyramid: descriptors of the source and of the target, the
    /// overlap and matchability logits.
    ///
    /// # Shapes
    /// * result: features `[N_s, D]`, `[N_t, D]` and the network output for `N_s + N_t` points
    pub fn predator_pair(
        &self,
        sample: &Sample,
    ) -> Result<(Tensor, Tensor, apr_backbone::predator::PredatorOutput)> {
        let EncoderNet::Predator(net) = &self.encoder else {
            return Err(Error::config(
                "model.method",
                "fcgf",
                "an FCGF model has no Predator forward pass",
            ));
        };
        let input = sample.predator.as_deref().ok_or_else(|| {
            Error::config(
                "model.method",
                "predator",
                "a sample without Predator's input reached the Predator network",
            )
        })?;
        let out = apr_model::features::run_predator(net, &input.pyramid)?;
        let ns = out.num_source;
        let n = out.features.dim(0)?;
        let fs = out.features.narrow(0, 0, ns)?;
        let ft = out.features.narrow(0, ns, n - ns)?;
        Ok((fs, ft, out))
    }

    /// Descriptors of one frame in evaluation mode (running statistics), as a tensor.
    ///
    /// # Shapes
    /// * `coords`: `N` voxels; `features`: `N` values; result `[N, out_channels]`
    pub fn describe(&self, coords: &[[i32; 3]], features: &[f32]) -> Result<Tensor> {
        let x = Tensor::from_vec(features.to_vec(), (features.len(), 1), &self.device)?;
        let x = SparseTensor::from_voxels(coords, x)?;
        Ok(self.fcgf()?.forward(&x, false)?.features().clone())
    }

    /// The training loss of a batch of samples (module docs); the contrastive loss draws its
    /// positives and negative candidates from `rng` (Predator: the circle loss its subset).
    pub fn batch_loss<R: Rng + ?Sized>(
        &self,
        samples: &[Sample],
        config: &ExperimentConfig,
        rng: &mut R,
    ) -> Result<BatchLoss> {
        if samples.is_empty() {
            return Err(Error::config(
                "batch",
                0,
                "a batch needs at least one sample",
            ));
        }
        if let EncoderNet::Predator(_) = &self.encoder {
            return self.predator_loss(samples, config, rng);
        }
        let loss = &config.loss;
        let src: Vec<&FrameSample> = samples.iter().map(|s| &s.source).collect();
        let tgt: Vec<&FrameSample> = samples.iter().map(|s| &s.target).collect();
        let f0 = self.encode(&src, true)?;
        let f1 = self.encode(&tgt, true)?;
        let pairs: Vec<Vec<[u32; 2]>> = samples.iter().map(|s| s.positives.clone()).collect();
        let n0: Vec<usize> = src.iter().map(|f| f.coords.len()).collect();
        let n1: Vec<usize> = tgt.iter().map(|f| f.coords.len()).collect();
        let positives = stack_positive_pairs(&pairs, &n0, &n1)?;
        let contrastive = hardest_contrastive(
            f0.features(),
            f1.features(),
            &positives,
            samples.len(),
            &loss.contrastive,
            rng,
        )?;
        let mut clouds: Vec<ReconstructionLoss> = Vec::new();
        if let Some(decoder) = &self.decoder {
            for (out, frames) in [(&f0, &src), (&f1, &tgt)] {
                let recs = decoder.reconstruct(out, self.voxel_size, true)?;
                for rec in recs {
                    let frame = frames[rec.batch_index as usize];
                    let apc = frame.apc.as_deref().ok_or_else(|| {
                        Error::config(
                            "model.method",
                            "apr",
                            "a sample without its aggregated point cloud reached the decoder",
                        )
                    })?;
                    let target = ChamferTarget::new(apc, DType::F32, &self.device)?;
                    clouds.push(reconstruction_loss(&rec.points, &rec.offsets, &target)?);
                }
            }
        }
        let total = loss.total(&contrastive.total, &clouds)?;
        Ok(BatchLoss {
            total,
            contrastive: Some(contrastive),
            predator: None,
        })
    }

    fn predator_loss<R: Rng + ?Sized>(
        &self,
        samples: &[Sample],
        config: &ExperimentConfig,
        rng: &mut R,
    ) -> Result<BatchLoss> {
        let p = &config.predator;
        let w_s = if self.saliency_on {
            p.saliency_weight
        } else {
            0.0
        };
        let scalar =
            |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
        let mut metric: Option<Tensor> = None;
        let mut clouds: Vec<ReconstructionLoss> = Vec::new();
        let mut sums = [0f64; 4];
        for s in samples {
            let (fs, ft, out) = self.predator_pair(s)?;
            let aligned = s.aligned_source_points();
            let tgt = &s.target.points;
            let circle = circle_loss(&fs, &ft, &aligned, tgt, &s.positives, &p.circle, rng)?;
            let overlap = overlap_loss(&out.overlap_logits, out.num_source, &s.positives)?;
            let sal = matchability_loss(
                &out.saliency_logits,
                &fs,
                &ft,
                &aligned,
                tgt,
                &s.positives,
                &p.circle,
            )?;
            let zero = || -> Result<Tensor> { Ok(Tensor::zeros((), DType::F32, &self.device)?) };
            let c = circle.as_ref().map_or_else(zero, |c| Ok(c.loss.clone()))?;
            let o = overlap.as_ref().map_or_else(zero, |o| Ok(o.loss.clone()))?;
            let m = sal.as_ref().map_or_else(zero, |m| Ok(m.loss.clone()))?;
            sums[0] += scalar(&c)?;
            sums[1] += scalar(&o)?;
            sums[2] += scalar(&m)?;
            sums[3] += circle.as_ref().map_or(0.0, |c| c.recall);
            let pair = ((c * p.circle_weight)? + (o * p.overlap_weight)?)?;
            let pair = if w_s > 0.0 {
                (pair + (m * w_s)?)?
            } else {
                pair
            };
            metric = Some(match metric {
                Some(acc) => (acc + pair)?,
                None => pair,
            });
            if let Some(decoder) = &self.decoder {
                let input = s
                    .predator
                    .as_deref()
                    .expect("predator_pair checked the input");
                let sides = [
                    (&fs, &s.source, &input.source_points),
                    (&ft, &s.target, &input.target_points),
                ];
                for (feats, frame, input_points) in sides {
                    let anchors = match p.decoder_frame {
                        DecoderFrame::Input => input_points,
                        DecoderFrame::Raw => &frame.points,
                    };
                    let rec = decoder.reconstruct_points(feats, anchors, p.offset_unit, true)?;
                    let apc = frame.apc.as_deref().ok_or_else(|| {
                        Error::config(
                            "model.method",
                            "predator_apr",
                            "a sample without its aggregated point cloud reached the decoder",
                        )
                    })?;
                    let target = ChamferTarget::new(apc, DType::F32, &self.device)?;
                    clouds.push(reconstruction_loss(&rec.points, &rec.offsets, &target)?);
                }
            }
        }
        let b = samples.len() as f64;
        let metric = (metric.expect("at least one sample") / b)?;
        let total = config.loss.total(&metric, &clouds)?;
        let n_corr: usize = samples.iter().map(|s| s.positives.len()).sum();
        Ok(BatchLoss {
            total,
            contrastive: None,
            predator: Some(PredatorLossValues {
                circle: sums[0] / b,
                overlap: sums[1] / b,
                matchability: sums[2] / b,
                matchability_weight: w_s,
                recall: sums[3] / b,
                num_correspondences: n_corr as f64 / b,
            }),
        })
    }
}
