//! Per-voxel descriptors of a scan with trained weights (what registration consumes): the scan
//! goes through the preprocessing of training ([`crate::preprocess`]: `data.max_range`, then
//! `floor(p / v)` voxels with their first raw point) and the encoder runs in evaluation mode
//! (batch-norm running statistics). Only the encoder is built: any checkpoint of `apr train`
//! (training state, stage best/last, or the weights-only `encoder.safetensors`, FCGF or
//! FCGF+APR) loads into it, and nothing of training is involved.
//!
//! A Predator encoder ([`Backbone::Predator`]) describes a **pair**: its cross-attention makes
//! each scan's descriptors depend on the other scan, so [`Encoder::features`] refuses it and
//! [`Encoder::pair_features`] runs the network on both scans at once (layer-0 centroids of
//! [`crate::predator::layer0_points`], the pyramid cut to the checkpoint's calibrated neighbour
//! limits) and also returns each point's overlap × matchability score, by which the
//! registration samples its points (`predator.num_sample_points`).

use std::path::Path;

use apr_backbone::Fcgf;
use apr_backbone::predator::{Predator, PredatorOutput};
use apr_cloud::PointCloud;
use apr_sparse::kpconv::{Pyramid, build_pyramid};
use apr_sparse::{SparseTensor, seeded_var_builder};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

use crate::checkpoint::Checkpoint;
use crate::config::{Backbone, ExperimentConfig};
use crate::preprocess::{range_cut, voxelize};
use crate::rng::{Purpose, derive};
use crate::{Error, Result};

/// The descriptors of one scan, row-aligned.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanFeatures {
    /// Integer voxel coordinates \[voxels\] (FCGF; empty for Predator, whose points are centroids).
    pub coords: Vec<[i32; 3]>,
    /// The representative point of each voxel \[m\]: the first raw one (FCGF), the centroid (Predator).
    pub points: Vec<[f32; 3]>,
    /// Descriptors, `dim` values per voxel, row-major \[1\].
    pub features: Vec<f32>,
    /// Descriptor dimension.
    pub dim: usize,
    /// Predator: each point's overlap × matchability score \[1\] (the registration's sampling
    /// weights); `None` for FCGF.
    pub scores: Option<Vec<f32>>,
}

#[derive(Debug, Clone)]
enum Net {
    Fcgf(Box<Fcgf>),
    Predator {
        net: Box<Predator>,
        limits: Option<Vec<usize>>,
    },
}

/// An encoder loaded from a checkpoint, with the config it was trained with.
#[derive(Clone)]
pub struct Encoder {
    varmap: VarMap,
    net: Net,
    config: ExperimentConfig,
}

/// The layer-0 points of a pair stacked into Predator's input pyramid, cut to `limits`.
pub fn predator_pyramid(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    config: &apr_backbone::predator::PredatorConfig,
    limits: Option<&[usize]>,
) -> Result<Pyramid> {
    if source.is_empty() || target.is_empty() {
        return Err(Error::config(
            "scan",
            if source.is_empty() {
                "source"
            } else {
                "target"
            },
            "has no point left after the range cut and the voxel grid",
        ));
    }
    Ok(build_pyramid(&[source, target], &config.pyramid(), limits)?)
}

/// Predator on a pair's pyramid with constant-one input features.
pub fn run_predator(net: &Predator, pyramid: &Pyramid) -> Result<PredatorOutput> {
    let n = pyramid.layers[0].points.len();
    let ones = Tensor::ones((n, net.config().in_channels), DType::F32, &Device::Cpu)?;
    Ok(net.forward(pyramid, &ones)?)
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
        let net = match config.backbone() {
            Backbone::Fcgf => Net::Fcgf(Box::new(Fcgf::new(
                &config.model.encoder,
                vb.pp("encoder"),
            )?)),
            Backbone::Predator => Net::Predator {
                net: Box::new(Predator::new(&config.model.predator, vb.pp("encoder"))?),
                limits: None,
            },
        };
        Ok(Encoder {
            varmap,
            net,
            config: config.clone(),
        })
    }

    /// Loads the encoder of any checkpoint of `apr train` (module docs).
    pub fn load(path: &Path) -> Result<Encoder> {
        let ck = Checkpoint::read(path)?;
        let mut enc = Encoder::random(ck.config())?;
        if let Net::Predator { net, limits } = &mut enc.net {
            let l = ck.neighbor_limits().ok_or_else(|| {
                Error::checkpoint(path, "a Predator model without `apr.neighbor_limits`")
            })?;
            if l.len() != net.config().num_layers {
                return Err(Error::checkpoint(
                    path,
                    format!(
                        "{} neighbour limits for a {}-layer network",
                        l.len(),
                        net.config().num_layers
                    ),
                ));
            }
            *limits = Some(l.to_vec());
        }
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

    /// The FCGF network (`None` for Predator).
    pub fn fcgf(&self) -> Option<&Fcgf> {
        match &self.net {
            Net::Fcgf(f) => Some(f),
            Net::Predator { .. } => None,
        }
    }

    fn pairs_only(&self) -> Error {
        Error::config(
            "model.method",
            format!("{:?}", self.config.model.method),
            "Predator describes a scan against the other scan of its pair (cross-attention): \
             describe pairs",
        )
    }

    /// Whether a scan's descriptors depend on the other scan of its pair (Predator): describe
    /// such scans with [`Encoder::pair_features`].
    pub fn describes_pairs(&self) -> bool {
        matches!(self.net, Net::Predator { .. })
    }

    /// Descriptors of the layer-0 points of both scans of a pair, with their sampling scores
    /// (module docs). For FCGF, each scan's [`Encoder::features`].
    pub fn pair_features(
        &self,
        source: &PointCloud,
        target: &PointCloud,
    ) -> Result<(ScanFeatures, ScanFeatures)> {
        let (net, limits) = match &self.net {
            Net::Fcgf(_) => return Ok((self.features(source)?, self.features(target)?)),
            Net::Predator { net, limits } => (net, limits),
        };
        let c = net.config();
        let max_range = self.config.data.max_range;
        let s = crate::predator::layer0_points(source, c.first_subsampling, max_range)?;
        let t = crate::predator::layer0_points(target, c.first_subsampling, max_range)?;
        let pyramid = predator_pyramid(&s, &t, c, limits.as_deref())?;
        let out = run_predator(net, &pyramid)?;
        let ns = out.num_source;
        let overlap = out.overlap_scores()?;
        let saliency = out.saliency_scores()?;
        let scores: Vec<f32> = overlap.iter().zip(&saliency).map(|(o, m)| o * m).collect();
        let dim = c.final_channels;
        let f: Vec<f32> = out.features.flatten_all()?.to_vec1()?;
        let side = |points: Vec<[f32; 3]>, rows: std::ops::Range<usize>| ScanFeatures {
            coords: Vec::new(),
            points,
            features: f[rows.start * dim..rows.end * dim].to_vec(),
            dim,
            scores: Some(scores[rows].to_vec()),
        };
        let n = s.len() + t.len();
        Ok((side(s, 0..ns), side(t, ns..n)))
    }

    /// Descriptors of every voxel of `cloud` (module docs); an error for Predator, whose
    /// descriptors need the pair ([`Encoder::pair_features`]).
    pub fn features(&self, cloud: &PointCloud) -> Result<ScanFeatures> {
        if self.describes_pairs() {
            return Err(self.pairs_only());
        }
        let points = range_cut(cloud.positions(), self.config.data.max_range);
        let (coords, reps) = voxelize(&points, self.config.data.voxel_size)?;
        let dim = self.config.model.encoder.out_channels;
        if coords.is_empty() {
            return Ok(ScanFeatures {
                coords,
                points: reps,
                features: Vec::new(),
                dim,
                scores: None,
            });
        }
        let f = self.describe(&coords, &vec![1.0f32; coords.len()])?;
        Ok(ScanFeatures {
            coords,
            points: reps,
            features: f.flatten_all()?.to_vec1::<f32>()?,
            dim,
            scores: None,
        })
    }

    /// Descriptors of one frame's voxels with input features `features` (one value per voxel),
    /// in evaluation mode.
    ///
    /// # Shapes
    /// * `coords`: `N` voxels; `features`: `N` values; result `[N, out_channels]`
    pub fn describe(&self, coords: &[[i32; 3]], features: &[f32]) -> Result<Tensor> {
        let Some(net) = self.fcgf() else {
            return Err(self.pairs_only());
        };
        let x = Tensor::from_vec(features.to_vec(), (features.len(), 1), &Device::Cpu)?;
        let x = SparseTensor::from_voxels(coords, x)?;
        Ok(net.forward(&x, false)?.features().clone())
    }
}
