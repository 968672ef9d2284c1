//! Per-voxel descriptors of a scan with trained weights (what registration consumes): the scan
//! goes through the preprocessing of training ([`crate::preprocess`]: `data.max_range`, then
//! `floor(p / v)` voxels with their first raw point) and the encoder runs in evaluation mode
//! (batch-norm running statistics). Only the encoder is built: any checkpoint of `apr train`
//! (training state, stage best/last, or the weights-only `encoder.safetensors`, FCGF or
//! FCGF+APR) loads into it, and nothing of training is involved.

use std::path::Path;

use apr_backbone::Fcgf;
use apr_cloud::PointCloud;
use apr_sparse::{SparseTensor, seeded_var_builder};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

use crate::Result;
use crate::checkpoint::Checkpoint;
use crate::config::ExperimentConfig;
use crate::preprocess::{range_cut, voxelize};
use crate::rng::{Purpose, derive};

/// The descriptors of one scan, row-aligned.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanFeatures {
    /// Integer voxel coordinates \[voxels\].
    pub coords: Vec<[i32; 3]>,
    /// The representative (first raw) point of each voxel \[m\].
    pub points: Vec<[f32; 3]>,
    /// Descriptors, `dim` values per voxel, row-major \[1\].
    pub features: Vec<f32>,
    /// Descriptor dimension.
    pub dim: usize,
}

/// An encoder loaded from a checkpoint, with the config it was trained with.
#[derive(Clone)]
pub struct Encoder {
    varmap: VarMap,
    net: Fcgf,
    config: ExperimentConfig,
}

impl std::fmt::Debug for Encoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Encoder")
            .field("name", &self.config.name)
            .field("encoder", &self.config.model.encoder)
            .finish_non_exhaustive()
    }
}

impl Encoder {
    /// The encoder of `config` with the seeded initial weights a run of `config` starts
    /// training from (the variables are named and drawn as in training, `encoder.*` under the
    /// experiment seed), not trained: the floor any trained encoder of the same config must
    /// beat.
    pub fn random(config: &ExperimentConfig) -> Result<Encoder> {
        let varmap = VarMap::new();
        let seed = derive(config.seed, Purpose::Init, &[]);
        let vb = seeded_var_builder(&varmap, seed, DType::F32, &Device::Cpu);
        let net = Fcgf::new(&config.model.encoder, vb.pp("encoder"))?;
        Ok(Encoder {
            varmap,
            net,
            config: config.clone(),
        })
    }

    /// Loads the encoder of any checkpoint of `apr train` (module docs).
    pub fn load(path: &Path) -> Result<Encoder> {
        let ck = Checkpoint::read(path)?;
        let enc = Encoder::random(ck.config())?;
        let vars: Vec<(String, candle_core::Var)> = {
            let data = enc.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
            let mut v: Vec<_> = data.iter().map(|(n, v)| (n.clone(), v.clone())).collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        ck.load_vars(&vars, false)?;
        Ok(enc)
    }

    /// The experiment config of the checkpoint.
    pub fn config(&self) -> &ExperimentConfig {
        &self.config
    }

    /// The network.
    pub fn net(&self) -> &Fcgf {
        &self.net
    }

    /// Descriptors of every voxel of `cloud` (module docs).
    pub fn features(&self, cloud: &PointCloud) -> Result<ScanFeatures> {
        let points = range_cut(cloud.positions(), self.config.data.max_range);
        let (coords, reps) = voxelize(&points, self.config.data.voxel_size)?;
        let dim = self.config.model.encoder.out_channels;
        if coords.is_empty() {
            return Ok(ScanFeatures {
                coords,
                points: reps,
                features: Vec::new(),
                dim,
            });
        }
        let f = self.describe(&coords, &vec![1.0f32; coords.len()])?;
        Ok(ScanFeatures {
            coords,
            points: reps,
            features: f.flatten_all()?.to_vec1::<f32>()?,
            dim,
        })
    }

    /// Descriptors of one frame's voxels with input features `features` (one value per voxel),
    /// in evaluation mode.
    ///
    /// # Shapes
    /// * `coords`: `N` voxels; `features`: `N` values; result `[N, out_channels]`
    pub fn describe(&self, coords: &[[i32; 3]], features: &[f32]) -> Result<Tensor> {
        let x = Tensor::from_vec(features.to_vec(), (features.len(), 1), &Device::Cpu)?;
        let x = SparseTensor::from_voxels(coords, x)?;
        Ok(self.net.forward(&x, false)?.features().clone())
    }
}
