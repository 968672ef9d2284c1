//! Per-voxel descriptors of a scan with trained weights (what registration consumes): the scan
//! is voxelized as in training (method-spec §3.2, `floor(p/v)`, first raw point per voxel,
//! optionally cut to `data.max_range`) and the encoder runs in evaluation mode.

use std::path::Path;

use apr_cloud::PointCloud;
use candle_core::Device;

use crate::Result;
use crate::checkpoint::Checkpoint;
use crate::config::{ExperimentConfig, Method};
use crate::model::Model;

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
#[derive(Debug, Clone)]
pub struct Encoder {
    model: Model,
    config: ExperimentConfig,
}

impl Encoder {
    /// Loads the encoder of any checkpoint of `apr train` (training state, stage best/last, or
    /// the weights-only `encoder.safetensors`).
    pub fn load(path: &Path) -> Result<Encoder> {
        let ck = Checkpoint::read(path)?;
        let mut config = ck.config().clone();
        config.model.method = Method::Fcgf;
        let model = Model::new(&config, &Device::Cpu)?;
        ck.load_model(&model, false)?;
        Ok(Encoder {
            model,
            config: ck.config().clone(),
        })
    }

    /// The encoder of `config` with its seeded initial weights (`Model::new`: the weights a
    /// run of `config` starts training from), not trained: the floor any trained encoder of
    /// the same config must beat.
    pub fn random(config: &ExperimentConfig) -> Result<Encoder> {
        let mut c = config.clone();
        c.model.method = Method::Fcgf;
        let model = Model::new(&c, &Device::Cpu)?;
        Ok(Encoder {
            model,
            config: config.clone(),
        })
    }

    /// The experiment config of the checkpoint.
    pub fn config(&self) -> &ExperimentConfig {
        &self.config
    }

    /// Descriptors of every voxel of `cloud` (module docs).
    pub fn features(&self, cloud: &PointCloud) -> Result<ScanFeatures> {
        let voxel = self.config.data.voxel_size;
        let points: Vec<[f32; 3]> = match self.config.data.max_range {
            Some(r) => cloud
                .positions()
                .iter()
                .filter(|p| p[0] * p[0] + p[1] * p[1] + p[2] * p[2] < r * r)
                .copied()
                .collect(),
            None => cloud.positions().to_vec(),
        };
        let q = apr_cloud::voxel::quantize(&points, voxel)?;
        let reps: Vec<[f32; 3]> = q.indices.iter().map(|&i| points[i as usize]).collect();
        let dim = self.config.model.encoder.out_channels;
        if q.is_empty() {
            return Ok(ScanFeatures {
                coords: Vec::new(),
                points: Vec::new(),
                features: Vec::new(),
                dim,
            });
        }
        let ones = vec![1.0f32; q.len()];
        let f = self.model.describe(&q.coords, &ones)?;
        Ok(ScanFeatures {
            coords: q.coords,
            points: reps,
            features: f.flatten_all()?.to_vec1::<f32>()?,
            dim,
        })
    }
}
