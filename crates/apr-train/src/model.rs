//! The trained model: the FCGF encoder and, for APR, the decoder, in one `VarMap` with the
//! prefixes `encoder.` and `decoder.` (so the encoder's names after the prefix are FCGF's
//! `state_dict` keys), and the loss of a batch (FCGF_APR `lib/complement_trainer.py`,
//! `GenerativePairTrainer`; docs/REFERENCES.md, the total-loss row):
//!
//! `L = L_ML(F0, F1) + λ1·Σ_clouds CD(P̂, APC) + λ2·Σ_clouds mean ‖Δ‖²`
//!
//! with the encoder run once on the batch's source frames and once on its target frames (as
//! FCGF does), and the decoder on each of the two outputs.

use apr_backbone::Fcgf;
use apr_decoder::{
    ChamferTarget, ContrastiveLoss, Decoder, LossConfig, ReconstructionLoss, TotalLoss,
    hardest_contrastive, reconstruction_loss, stack_positive_pairs,
};
use apr_sparse::{SparseTensor, checkpoint, seeded_var_builder};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use rand::Rng;

use crate::config::ExperimentConfig;
use crate::data::{FrameSample, Sample};
use crate::rng::{Purpose, derive};
use crate::{Error, Result};

/// Encoder and optional decoder; see the module docs.
#[derive(Clone)]
pub struct Model {
    varmap: VarMap,
    encoder: Fcgf,
    decoder: Option<Decoder>,
    voxel_size: f64,
    device: Device,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (enc, dec) = self.num_parameters();
        f.debug_struct("Model")
            .field("encoder", &self.encoder.config())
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
    /// The hardest-contrastive loss with its positive and negative parts.
    pub contrastive: ContrastiveLoss,
}

impl Model {
    /// Builds the model of `config` with weights initialised from the experiment seed
    /// (MinkowskiEngine's init for sparse convolutions, PyTorch's for linear layers; BN
    /// `γ = 1`, `β = 0`).
    pub fn new(config: &ExperimentConfig, device: &Device) -> Result<Model> {
        let varmap = VarMap::new();
        let seed = derive(config.seed, Purpose::Init, &[]);
        let vb = seeded_var_builder(&varmap, seed, DType::F32, device);
        let encoder = Fcgf::new(&config.model.encoder, vb.pp("encoder"))?;
        let decoder = if config.is_apr() {
            Some(Decoder::new(
                &config.decoder,
                config.model.encoder.out_channels,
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
        })
    }

    /// The encoder.
    pub fn encoder(&self) -> &Fcgf {
        &self.encoder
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
        Ok(self.encoder.forward(&self.batch_input(frames)?, train)?)
    }

    /// Descriptors of one frame in evaluation mode (running statistics), as a tensor.
    ///
    /// # Shapes
    /// * `coords`: `N` voxels; `features`: `N` values; result `[N, out_channels]`
    pub fn describe(&self, coords: &[[i32; 3]], features: &[f32]) -> Result<Tensor> {
        let x = Tensor::from_vec(features.to_vec(), (features.len(), 1), &self.device)?;
        let x = SparseTensor::from_voxels(coords, x)?;
        Ok(self.encoder.forward(&x, false)?.features().clone())
    }

    /// The training loss of a batch of samples (module docs); the contrastive loss draws its
    /// positives and negative candidates from `rng`.
    pub fn batch_loss<R: Rng + ?Sized>(
        &self,
        samples: &[Sample],
        loss: &LossConfig,
        rng: &mut R,
    ) -> Result<BatchLoss> {
        if samples.is_empty() {
            return Err(Error::config(
                "batch",
                0,
                "a batch needs at least one sample",
            ));
        }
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
        Ok(BatchLoss { total, contrastive })
    }
}
