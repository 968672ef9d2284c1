//! Predator's KPFCNN (Huang et al., *PREDATOR: Registration of 3D Point Clouds with Low
//! Overlap*, CVPR 2021; `OverlapPredator` `models/architectures.py`, its KITTI configuration
//! `configs/train/kitti.yaml`; docs/REFERENCES.md), the second encoder APR trains (paper §5,
//! Predator+APR).
//!
//! The network runs on one pair at a time, the source's and the target's points stacked, over
//! the input pyramid of [`apr_sparse::kpconv::build_pyramid`]:
//!
//! * **Encoder** (KPConv blocks, LeakyReLU 0.1, instance norm over all points of the pair):
//!   `simple` (KPConv to `C/2`) and `resnetb` at layer 0, then per deeper layer a strided
//!   `resnetb` (queries on the next layer's points, max-pooled shortcut) and two `resnetb`;
//!   with `C = first_channels` doubling per layer. The features entering each strided block are
//!   kept as skips.
//! * **Overlap attention** at the coarsest layer: a 1×1 bottleneck to `gnn_channels`, the GNN
//!   (`self`: DGCNN EdgeConv on each cloud's 10-NN graph; `cross`: 4-head attention from each
//!   cloud to the other, the source updated first), `proj_gnn` → coarse features `f_c` and
//!   `proj_score` → raw overlap scores `o_c`, and the cross-overlap scores
//!   `s = softmax(f̂_c f̂_cᵀ' / τ) · o_c'` (τ = e^ε + 0.03, ε learnt, from −5). The decoder
//!   starts from `cat(o_c, s, f_c)`.
//! * **Decoder**: nearest upsampling to each finer layer, concatenation with its skip, a unary
//!   block (the last one a plain linear map to `final_channels + 2`).
//! * **Heads**: descriptors `F = normalise(x[:, :D])` (per point, `x / max(‖x‖, 10⁻¹²)`), the
//!   overlap logit `x[:, D]` and the matchability logit `x[:, D + 1]`; scores are
//!   `clamp(sigmoid(·), 0, 1)` with non-finite values set to 0
//!   ([`PredatorOutput::overlap_scores`]).
//!
//! [`PredatorConfig::preset`] gives the reference's KITTI network (`Reference`: 22 766 148
//! trainable parameters; the test derives that count block by block from the reference's
//! constructor) and `Lite`, sized for two CPU cores: `first_channels` 64 instead of 256
//! (encoder widths 32 … 512 instead of 128 … 2048) and `gnn_channels` 128 instead of 256,
//! everything else as the reference (layers, radii, kernel points, heads, attention).
//!
//! Deviations, each harmless to the computation: kernel points are drawn from ChaCha8 streams
//! keyed by `kernel_seed` and the layer's name, so a config rebuilds them exactly without
//! storing them (the reference draws them from numpy's global generator and stores them); the
//! four attention projections are initialised independently (the reference deep-copies one
//! initialisation into all four); instance-norm statistics, sums and nearest neighbours are
//! those of the reference, in a fixed order.

mod blocks;
mod gnn;

use apr_sparse::kpconv::{Pyramid, PyramidConfig};
use candle_core::{D, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use blocks::{Bottleneck, ConvShape, Linear, Simple, Unary, nearest_upsample};
pub use gnn::GnnLayer;

use crate::{Error, Result};

/// The named Predator networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PredatorPreset {
    /// Predator's KITTI network.
    Reference,
    /// The two-core network (module docs).
    Lite,
}

/// Shape of a Predator network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PredatorConfig {
    /// Input feature channels \[1\] (Predator feeds one constant-one channel).
    pub in_channels: usize,
    /// Output channels of the first layer's blocks (`first_feats_dim`) \[1\]; doubles per layer.
    pub first_channels: usize,
    /// Descriptor dimension (`final_feats_dim`) \[1\].
    pub final_channels: usize,
    /// Resolutions (`num_layers`) \[1\].
    pub num_layers: usize,
    /// Grid of the layer-0 points (`first_subsampling_dl`) \[m\].
    pub first_subsampling: f32,
    /// Neighbourhood radius in grid cells (`conv_radius`) \[cells\].
    pub conv_radius: f32,
    /// Kernel point extent in grid cells (`KP_extent`) \[cells\].
    pub kp_extent: f32,
    /// Channels of the overlap-attention module (`gnn_feats_dim`) \[1\].
    pub gnn_channels: usize,
    /// Neighbours of the EdgeConv graph (`dgcnn_k`) \[1\].
    pub dgcnn_k: usize,
    /// Attention heads (`num_head`) \[1\].
    pub num_heads: usize,
    /// The module's layers (`nets`).
    pub gnn_layers: Vec<GnnLayer>,
    /// Seed of the kernel points \[1\].
    pub kernel_seed: u64,
}

impl Default for PredatorConfig {
    fn default() -> Self {
        PredatorConfig {
            in_channels: 1,
            first_channels: 256,
            final_channels: 32,
            num_layers: 4,
            first_subsampling: 0.3,
            conv_radius: 4.25,
            kp_extent: 2.0,
            gnn_channels: 256,
            dgcnn_k: 10,
            num_heads: 4,
            gnn_layers: vec![
                GnnLayer::SelfAttention,
                GnnLayer::Cross,
                GnnLayer::SelfAttention,
            ],
            kernel_seed: 0,
        }
    }
}

impl PredatorConfig {
    /// The network of `preset`.
    pub fn preset(preset: PredatorPreset) -> PredatorConfig {
        match preset {
            PredatorPreset::Reference => PredatorConfig::default(),
            PredatorPreset::Lite => PredatorConfig {
                first_channels: 64,
                gnn_channels: 128,
                ..PredatorConfig::default()
            },
        }
    }

    /// The input pyramid this network expects.
    pub fn pyramid(&self) -> PyramidConfig {
        PyramidConfig {
            first_subsampling: self.first_subsampling,
            conv_radius: self.conv_radius,
            num_layers: self.num_layers,
        }
    }

    /// Kernel point extent of layer `l` \[m\]: `r_l · KP_extent / conv_radius`.
    pub fn extent(&self, l: usize) -> f32 {
        self.pyramid().radius(l) * self.kp_extent / self.conv_radius
    }

    /// Rejects shapes the network cannot take, naming the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, value: String, reason: &'static str| {
            Err(Error::Config {
                field,
                value,
                reason,
            })
        };
        if self.in_channels == 0 {
            return bad("in_channels", "0".into(), "must be at least 1");
        }
        if self.first_channels < 8 || !self.first_channels.is_multiple_of(8) {
            return bad(
                "first_channels",
                self.first_channels.to_string(),
                "must be a positive multiple of 8 (the bottleneck width is a quarter of half of it)",
            );
        }
        if self.final_channels == 0 {
            return bad("final_channels", "0".into(), "must be at least 1");
        }
        if !(2..=8).contains(&self.num_layers) {
            return bad(
                "num_layers",
                self.num_layers.to_string(),
                "must be between 2 and 8",
            );
        }
        for (field, v) in [
            ("first_subsampling", self.first_subsampling),
            ("conv_radius", self.conv_radius),
            ("kp_extent", self.kp_extent),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, v.to_string(), "must be positive and finite");
            }
        }
        if self.gnn_channels == 0
            || self.num_heads == 0
            || !self.gnn_channels.is_multiple_of(self.num_heads)
        {
            return bad(
                "gnn_channels",
                self.gnn_channels.to_string(),
                "must be a positive multiple of num_heads",
            );
        }
        if self.dgcnn_k == 0 {
            return bad("dgcnn_k", "0".into(), "must be at least 1");
        }
        Ok(())
    }
}

/// What the network gives per layer-0 point of the pair (source rows first).
#[derive(Debug, Clone)]
pub struct PredatorOutput {
    /// L2-normalised descriptors `[N0, D]`.
    pub features: Tensor,
    /// Overlap logits `[N0]`.
    pub overlap_logits: Tensor,
    /// Matchability logits `[N0]`.
    pub saliency_logits: Tensor,
    /// Layer-0 points of the source \[points\].
    pub num_source: usize,
}

fn scores(logits: &Tensor) -> Result<Vec<f32>> {
    let v: Vec<f32> = logits.to_dtype(candle_core::DType::F32)?.to_vec1()?;
    Ok(v.into_iter()
        .map(|x| {
            let s = 1.0 / (1.0 + (-x).exp());
            if s.is_finite() {
                s.clamp(0.0, 1.0)
            } else {
                0.0
            }
        })
        .collect())
}

impl PredatorOutput {
    /// `clamp(sigmoid(overlap logit), 0, 1)`, non-finite values set to 0 (the reference's
    /// `regular_score`).
    pub fn overlap_scores(&self) -> Result<Vec<f32>> {
        scores(&self.overlap_logits)
    }

    /// The same for the matchability logits.
    pub fn saliency_scores(&self) -> Result<Vec<f32>> {
        scores(&self.saliency_logits)
    }
}

#[derive(Debug, Clone)]
enum EncoderBlock {
    Simple(Simple),
    Bottleneck(Bottleneck),
}

#[derive(Debug, Clone)]
struct EncoderStep {
    block: EncoderBlock,
    /// Layer of the block's supports (the features entering a strided block are a skip).
    layer: usize,
}

/// Predator's KPFCNN (module docs).
#[derive(Debug, Clone)]
pub struct Predator {
    config: PredatorConfig,
    encoder: Vec<EncoderStep>,
    bottle: Linear,
    gnn: gnn::Gnn,
    proj_gnn: Linear,
    proj_score: Linear,
    epsilon: Tensor,
    decoder: Vec<Unary>,
}

/// `x / max(‖x‖, 10⁻¹²)` per row (`F.normalize`), with a gradient that stays finite at 0.
fn normalize_rows(x: &Tensor) -> Result<Tensor> {
    let n = x.sqr()?.sum_keepdim(1)?.maximum(1e-24)?.sqrt()?;
    Ok(x.broadcast_div(&n)?)
}

impl Predator {
    /// Creates (or loads) the network's variables under `vb`, with the reference's names
    /// (`encoder_blocks.{i}.…`, `bottle`, `gnn.layers.{i}.…`, `proj_gnn`, `proj_score`,
    /// `epsilon`, `decoder_blocks.{i}.…`).
    pub fn new(config: &PredatorConfig, vb: VarBuilder<'_>) -> Result<Predator> {
        config.validate()?;
        let c = config;
        let shape = |l: usize| ConvShape {
            radius: c.pyramid().radius(l),
            extent: c.extent(l),
            seed: c.kernel_seed,
        };
        let mut encoder = Vec::new();
        let mut skip_dims = Vec::new();
        let (mut inp, mut out) = (c.in_channels, c.first_channels);
        let eb = vb.pp("encoder_blocks");
        let mut block = |layer: usize, step: EncoderBlock| {
            encoder.push(EncoderStep { block: step, layer });
        };
        block(
            0,
            EncoderBlock::Simple(Simple::new(eb.pp(0), inp, out, shape(0))?),
        );
        inp = out / 2;
        block(
            0,
            EncoderBlock::Bottleneck(Bottleneck::new(eb.pp(1), inp, out, shape(0), false)?),
        );
        inp = out;
        let mut i = 2;
        for l in 1..c.num_layers {
            skip_dims.push(inp);
            block(
                l - 1,
                EncoderBlock::Bottleneck(Bottleneck::new(eb.pp(i), inp, out, shape(l - 1), true)?),
            );
            i += 1;
            inp = out;
            out *= 2;
            for _ in 0..2 {
                block(
                    l,
                    EncoderBlock::Bottleneck(Bottleneck::new(eb.pp(i), inp, out, shape(l), false)?),
                );
                i += 1;
                inp = out;
            }
        }
        let g = c.gnn_channels;
        let bottle = Linear::new(vb.pp("bottle"), inp, g, true)?;
        let gnn = gnn::Gnn::new(vb.pp("gnn"), g, c.dgcnn_k, c.num_heads, &c.gnn_layers)?;
        let proj_gnn = Linear::new(vb.pp("proj_gnn"), g, g, true)?;
        let proj_score = Linear::new(vb.pp("proj_score"), g, 1, true)?;
        let epsilon = vb.get_with_hints((), "epsilon", Init::Const(-5.0))?;
        let db = vb.pp("decoder_blocks");
        let mut decoder = Vec::new();
        let (mut din, mut dout) = (g + 2, g + 2);
        for (k, l) in (1..c.num_layers).rev().enumerate() {
            dout /= 2;
            let cat = din + skip_dims[l - 1];
            // Decoder block indices follow the reference's list, where each unary comes after
            // an upsampling block (indices 1, 3, 5, …).
            let vb = db.pp(2 * k + 1);
            decoder.push(if l == 1 {
                Unary::last(vb, cat, c.final_channels + 2)?
            } else {
                Unary::new(vb, cat, dout.max(1), true)?
            });
            din = dout.max(1);
        }
        Ok(Predator {
            config: config.clone(),
            encoder,
            bottle,
            gnn,
            proj_gnn,
            proj_score,
            epsilon,
            decoder,
        })
    }

    /// The network's config.
    pub fn config(&self) -> &PredatorConfig {
        &self.config
    }

    /// Runs the network on a pair.
    ///
    /// # Shapes
    /// `pyramid`: two clouds (source, target) of `num_layers` layers; `features`:
    /// `[N0, in_channels]` f32 for the stacked layer-0 points → [`PredatorOutput`].
    pub fn forward(&self, pyramid: &Pyramid, features: &Tensor) -> Result<PredatorOutput> {
        let c = &self.config;
        if pyramid.layers.len() != c.num_layers {
            return Err(Error::Input(format!(
                "the pyramid has {} layers, the network {}",
                pyramid.layers.len(),
                c.num_layers
            )));
        }
        if pyramid.layers.iter().any(|l| l.lengths.len() != 2) {
            return Err(Error::Input(
                "Predator takes one pair: two clouds per layer".into(),
            ));
        }
        let n0 = pyramid.layers[0].points.len();
        if features.dims() != [n0, c.in_channels] {
            return Err(Error::Input(format!(
                "features {:?} for {n0} layer-0 points and {} input channels",
                features.dims(),
                c.in_channels
            )));
        }
        let mut x = features.clone();
        let mut skips = Vec::new();
        for step in &self.encoder {
            let here = &pyramid.layers[step.layer];
            match &step.block {
                EncoderBlock::Simple(b) => {
                    let g = b
                        .conv
                        .geometry(&here.points, &here.points, &here.neighbors)?;
                    x = b.forward(&x, &g)?;
                }
                EncoderBlock::Bottleneck(b) if b.strided => {
                    skips.push(x.clone());
                    let next = &pyramid.layers[step.layer + 1];
                    let pools = here.pools.as_ref().ok_or_else(|| {
                        Error::Input(format!("layer {} has no pooling neighbours", step.layer))
                    })?;
                    let g = b.conv.geometry(&next.points, &here.points, pools)?;
                    x = b.forward(&x, &g, Some(pools))?;
                }
                EncoderBlock::Bottleneck(b) => {
                    let g = b
                        .conv
                        .geometry(&here.points, &here.points, &here.neighbors)?;
                    x = b.forward(&x, &g, None)?;
                }
            }
        }
        // Overlap attention at the coarsest layer.
        let coarse = &pyramid.layers[c.num_layers - 1];
        let (ns, nt) = (coarse.lengths[0], coarse.lengths[1]);
        let x = self.bottle.forward(&x)?;
        let (d0, d1) = self.gnn.forward(
            &coarse.points[..ns],
            &x.narrow(0, 0, ns)?,
            &coarse.points[ns..],
            &x.narrow(0, ns, nt)?,
        )?;
        let feats_c = self.proj_gnn.forward(&Tensor::cat(&[&d0, &d1], 0)?)?;
        let scores_c = self.proj_score.forward(&feats_c)?; // [Nc, 1]
        let fn_c = normalize_rows(&feats_c)?;
        let (fs, ft) = (fn_c.narrow(0, 0, ns)?, fn_c.narrow(0, ns, nt)?);
        let inner = fs.matmul(&ft.t()?)?;
        let tau = self.epsilon.exp()?.affine(1.0, 0.03)?;
        let s1 =
            gnn::softmax_rows_times(&inner.broadcast_div(&tau)?, &scores_c.narrow(0, ns, nt)?)?;
        let s2 = gnn::softmax_rows_times(
            &inner.t()?.contiguous()?.broadcast_div(&tau)?,
            &scores_c.narrow(0, 0, ns)?,
        )?;
        let saliency = Tensor::cat(&[&s1, &s2], 0)?;
        let mut x = Tensor::cat(&[&scores_c, &saliency, &feats_c], 1)?;
        // Decoder.
        for (k, l) in (1..c.num_layers).rev().enumerate() {
            let finer = &pyramid.layers[l - 1];
            let ups = finer.upsamples.as_ref().ok_or_else(|| {
                Error::Input(format!("layer {} has no upsampling neighbours", l - 1))
            })?;
            x = nearest_upsample(&x, ups)?;
            x = Tensor::cat(&[&x, &skips[l - 1]], 1)?;
            x = self.decoder[k].forward(&x)?;
        }
        let d = c.final_channels;
        let features = normalize_rows(&x.narrow(1, 0, d)?)?;
        let overlap_logits = x.narrow(1, d, 1)?.squeeze(D::Minus1)?.contiguous()?;
        let saliency_logits = x.narrow(1, d + 1, 1)?.squeeze(D::Minus1)?.contiguous()?;
        Ok(PredatorOutput {
            features,
            overlap_logits,
            saliency_logits,
            num_source: pyramid.layers[0].lengths[0],
        })
    }
}

#[cfg(test)]
mod tests;
