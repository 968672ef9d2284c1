//! The encoders APR trains. [`predator`] holds Predator's KPFCNN (KPConv blocks, overlap
//! attention, score heads; APR paper §5, Predator+APR). The crate root is the FCGF encoder: the
//! residual sparse U-Net family `ResUNet2` of FCGF (Choy et al., ICCV
//! 2019) that APR trains as its encoder (FCGF `model/resunet.py`; APR paper §4, "Key-frame
//! Feature Extraction"), built on `apr-sparse`.
//!
//! One [`FcgfConfig`] describes the family; [`Preset`] gives the two variants in use:
//! * `ResUNetBN2C` (FCGF on KITTI): channels 32-64-128-256, transposed 64-64-64-128, first
//!   kernel 5, 16-d or 32-d output (8 753 408 parameters at 32-d);
//! * `ResUNetFatBN` (APR's scripts): transposed 128-128-128-256, 32-d or 128-d output
//!   (14 964 480 parameters at 32-d).
//!
//! The layer list is that of FCGF's `ResUNet2` (`model/resunet.py`): four encoder stages (a
//! convolution, batch norm, a residual [`BasicBlock`]; stride 2 from the second on), three
//! transposed-convolution decoder stages each concatenated (`ME.cat(decoder, skip)`) with the
//! encoder output of the same stride, a pointwise `conv1_tr` + ReLU, and a pointwise `final`
//! convolution — the only one with a bias — followed by per-point L2 normalisation. Variable
//! names are FCGF's `state_dict` keys (`conv1.kernel`, `block1.norm2.bn.running_var`,
//! `final.bias`, …) and kernels use MinkowskiEngine's layout and offset order, so converted FCGF
//! weights load with `apr_sparse::checkpoint::load`.

pub mod predator;

use apr_sparse::functional::{add_relu, cat, l2_normalize, relu};
use apr_sparse::{BatchNorm, BatchNormConfig, ConvSpec, SparseConv3d, SparseTensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

/// Errors of the backbone.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration field has an unusable value.
    #[error("invalid FCGF config: {field} = {value}: {reason}")]
    Config {
        /// The field name.
        field: &'static str,
        /// Its value.
        value: String,
        /// Why it is invalid.
        reason: &'static str,
    },
    /// The input does not fit the model.
    #[error("FCGF input: {0}")]
    Input(String),
    /// An error of the sparse layers.
    #[error(transparent)]
    Sparse(#[from] apr_sparse::Error),
    /// An error of a tensor operation.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// An error of the neighbour search.
    #[error(transparent)]
    Cloud(#[from] apr_cloud::Error),
}

/// `Result` with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// The named variants of the family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Preset {
    /// FCGF's KITTI model (`model/resunet.py::ResUNetBN2C`).
    ResUNetBN2C,
    /// APR's encoder (`FCGF_APR/model/resunet.py::ResUNetFatBN`).
    ResUNetFatBN,
}

impl std::str::FromStr for Preset {
    type Err = Error;

    fn from_str(s: &str) -> Result<Preset> {
        match s.to_ascii_lowercase().as_str() {
            "resunetbn2c" | "bn2c" => Ok(Preset::ResUNetBN2C),
            "resunetfatbn" | "fatbn" => Ok(Preset::ResUNetFatBN),
            _ => Err(Error::Config {
                field: "preset",
                value: s.to_string(),
                reason: "expected ResUNetBN2C (bn2c) or ResUNetFatBN (fatbn)",
            }),
        }
    }
}

/// Shape and normalisation settings of an FCGF network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FcgfConfig {
    /// Input feature channels \[1\]; FCGF feeds one constant-one channel (`lib/data_loaders.py`).
    pub in_channels: usize,
    /// Encoder channels `C1..C4` of the strides 1, 2, 4, 8 \[1\].
    pub channels: [usize; 4],
    /// Decoder channels `T1..T4` \[1\]: `T4..T2` after the transposed convolutions to strides
    /// 4, 2, 1, `T1` after the pointwise `conv1_tr`.
    pub tr_channels: [usize; 4],
    /// Kernel size of the first convolution \[voxels\] (5 for KITTI, 7 for 3DMatch).
    pub conv1_kernel_size: u32,
    /// Descriptor dimension \[1\].
    pub out_channels: usize,
    /// Batch-norm momentum, PyTorch convention \[1\].
    pub bn_momentum: f64,
    /// Batch-norm epsilon \[1\].
    pub bn_eps: f64,
    /// Whether the output rows are L2-normalised.
    pub normalize_feature: bool,
    /// Added to the squared norm before the square root of the L2 normalisation \[1\]
    /// (FCGF uses none; this keeps the gradient of an all-zero row finite).
    pub normalize_eps: f64,
}

impl Default for FcgfConfig {
    /// `ResUNetFatBN` with 32-d output, as `FCGF_APR/scripts/train_fcgf_kitti.sh` trains it
    /// (APR's encoder is FatBN, docs/REFERENCES.md; its APR script's `MODEL_N_OUT` default is 128
    /// while the README's model paths say 32 — set `out_channels` for the other).
    fn default() -> Self {
        FcgfConfig::preset(Preset::ResUNetFatBN, 32)
    }
}

impl FcgfConfig {
    /// A preset with the given descriptor dimension; input 1 channel, first kernel 5, BN
    /// momentum 0.05 and ε 1e-5, normalised output (FCGF `config.py`, `model/common.py`).
    pub fn preset(preset: Preset, out_channels: usize) -> FcgfConfig {
        let tr_channels = match preset {
            Preset::ResUNetBN2C => [64, 64, 64, 128],
            Preset::ResUNetFatBN => [128, 128, 128, 256],
        };
        FcgfConfig {
            in_channels: 1,
            channels: [32, 64, 128, 256],
            tr_channels,
            conv1_kernel_size: 5,
            out_channels,
            bn_momentum: 0.05,
            bn_eps: 1e-5,
            normalize_feature: true,
            normalize_eps: 1e-12,
        }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field, value: String, reason| {
            Err(Error::Config {
                field,
                value,
                reason,
            })
        };
        if self.in_channels == 0 || self.out_channels == 0 {
            return bad(
                "in_channels/out_channels",
                format!("{}/{}", self.in_channels, self.out_channels),
                "must be positive",
            );
        }
        if self.channels.contains(&0) {
            return bad(
                "channels",
                format!("{:?}", self.channels),
                "must be positive",
            );
        }
        if self.tr_channels.contains(&0) {
            return bad(
                "tr_channels",
                format!("{:?}", self.tr_channels),
                "must be positive",
            );
        }
        if self.conv1_kernel_size.is_multiple_of(2) {
            return bad(
                "conv1_kernel_size",
                self.conv1_kernel_size.to_string(),
                "must be odd",
            );
        }
        if !(0.0..=1.0).contains(&self.bn_momentum) {
            return bad(
                "bn_momentum",
                self.bn_momentum.to_string(),
                "must be in [0, 1]",
            );
        }
        let positive = |v: f64| v > 0.0 && v.is_finite();
        if !positive(self.bn_eps) || !positive(self.normalize_eps) {
            return bad(
                "bn_eps/normalize_eps",
                format!("{}/{}", self.bn_eps, self.normalize_eps),
                "must be positive",
            );
        }
        Ok(())
    }

    fn specs(&self) -> Specs {
        let [c1, c2, c3, c4] = self.channels;
        let [t1, t2, t3, t4] = self.tr_channels;
        Specs {
            conv1: ConvSpec::submanifold(self.in_channels, c1, self.conv1_kernel_size),
            conv2: ConvSpec::strided(c1, c2, 3, 2),
            conv3: ConvSpec::strided(c2, c3, 3, 2),
            conv4: ConvSpec::strided(c3, c4, 3, 2),
            conv4_tr: ConvSpec::transposed(c4, t4, 3, 2),
            conv3_tr: ConvSpec::transposed(c3 + t4, t3, 3, 2),
            conv2_tr: ConvSpec::transposed(c2 + t3, t2, 3, 2),
            conv1_tr: ConvSpec::submanifold(c1 + t2, t1, 1),
            final_: ConvSpec::submanifold(t1, self.out_channels, 1).with_bias(),
        }
    }

    /// Number of trainable parameters (kernels, the final bias, batch-norm `γ` and `β`;
    /// running statistics excluded), computed from the layer list.
    pub fn num_parameters(&self) -> usize {
        let s = self.specs();
        let [c1, c2, c3, c4] = self.channels;
        let [_, t2, t3, t4] = self.tr_channels;
        let block = |c: usize| BasicBlock::num_parameters(c);
        let bn = |c: usize| 2 * c;
        [
            s.conv1, s.conv2, s.conv3, s.conv4, s.conv4_tr, s.conv3_tr, s.conv2_tr, s.conv1_tr,
            s.final_,
        ]
        .iter()
        .map(ConvSpec::num_parameters)
        .sum::<usize>()
            + [c1, c2, c3, c4, t4, t3, t2]
                .iter()
                .map(|&c| bn(c) + block(c))
                .sum::<usize>()
    }
}

struct Specs {
    conv1: ConvSpec,
    conv2: ConvSpec,
    conv3: ConvSpec,
    conv4: ConvSpec,
    conv4_tr: ConvSpec,
    conv3_tr: ConvSpec,
    conv2_tr: ConvSpec,
    conv1_tr: ConvSpec,
    final_: ConvSpec,
}

/// FCGF's `BasicBlockBN`: `conv3 → BN → ReLU → conv3 → BN → (+ input) → ReLU`, channels kept.
#[derive(Debug, Clone)]
pub struct BasicBlock {
    conv1: SparseConv3d,
    norm1: BatchNorm,
    conv2: SparseConv3d,
    norm2: BatchNorm,
}

impl BasicBlock {
    /// Creates `conv1`, `norm1`, `conv2`, `norm2` under `vb`.
    pub fn new(channels: usize, bn: BatchNormConfig, vb: VarBuilder<'_>) -> Result<BasicBlock> {
        Ok(BasicBlock {
            conv1: SparseConv3d::new(ConvSpec::submanifold(channels, channels, 3), vb.pp("conv1"))?,
            norm1: BatchNorm::new(channels, bn, vb.pp("norm1"))?,
            conv2: SparseConv3d::new(ConvSpec::submanifold(channels, channels, 3), vb.pp("conv2"))?,
            norm2: BatchNorm::new(channels, bn, vb.pp("norm2"))?,
        })
    }

    /// Trainable parameters of a block of `c` channels.
    pub fn num_parameters(c: usize) -> usize {
        2 * 27 * c * c + 4 * c
    }

    /// # Shapes
    /// * `x`: features `[N, C]`; result `[N, C]` on the same coordinates
    pub fn forward(&self, x: &SparseTensor, train: bool) -> Result<SparseTensor> {
        let out = self.norm1.forward_relu(&self.conv1.forward(x)?, train)?;
        let out = self.norm2.forward(&self.conv2.forward(&out)?, train)?;
        Ok(add_relu(&out, x)?)
    }
}

/// One encoder or decoder stage: convolution → BN → residual block.
#[derive(Debug, Clone)]
struct Stage {
    conv: SparseConv3d,
    norm: BatchNorm,
    block: BasicBlock,
}

impl Stage {
    fn new(spec: ConvSpec, index: &str, bn: BatchNormConfig, vb: &VarBuilder<'_>) -> Result<Stage> {
        Ok(Stage {
            conv: SparseConv3d::new(spec, vb.pp(format!("conv{index}")))?,
            norm: BatchNorm::new(spec.out_channels, bn, vb.pp(format!("norm{index}")))?,
            block: BasicBlock::new(spec.out_channels, bn, vb.pp(format!("block{index}")))?,
        })
    }

    fn forward(&self, x: &SparseTensor, train: bool) -> Result<SparseTensor> {
        let out = self.norm.forward(&self.conv.forward(x)?, train)?;
        self.block.forward(&out, train)
    }
}

/// The FCGF residual U-Net; see the crate docs.
#[derive(Debug, Clone)]
pub struct Fcgf {
    config: FcgfConfig,
    enc1: Stage,
    enc2: Stage,
    enc3: Stage,
    enc4: Stage,
    dec4: Stage,
    dec3: Stage,
    dec2: Stage,
    conv1_tr: SparseConv3d,
    final_: SparseConv3d,
}

impl Fcgf {
    /// Creates (or loads, depending on `vb`) the network's variables. With
    /// `apr_sparse::seeded_var_builder` the initialisation is MinkowskiEngine's default
    /// (`apr_sparse::minkowski_init`, which FCGF keeps), BN `γ = 1`, `β = 0`, reproducible from
    /// the seed.
    pub fn new(config: &FcgfConfig, vb: VarBuilder<'_>) -> Result<Fcgf> {
        config.validate()?;
        let s = config.specs();
        let bn = BatchNormConfig {
            momentum: config.bn_momentum,
            eps: config.bn_eps,
        };
        Ok(Fcgf {
            config: config.clone(),
            enc1: Stage::new(s.conv1, "1", bn, &vb)?,
            enc2: Stage::new(s.conv2, "2", bn, &vb)?,
            enc3: Stage::new(s.conv3, "3", bn, &vb)?,
            enc4: Stage::new(s.conv4, "4", bn, &vb)?,
            dec4: Stage::new(s.conv4_tr, "4_tr", bn, &vb)?,
            dec3: Stage::new(s.conv3_tr, "3_tr", bn, &vb)?,
            dec2: Stage::new(s.conv2_tr, "2_tr", bn, &vb)?,
            conv1_tr: SparseConv3d::new(s.conv1_tr, vb.pp("conv1_tr"))?,
            final_: SparseConv3d::new(s.final_, vb.pp("final"))?,
        })
    }

    /// The configuration the network was built from.
    pub fn config(&self) -> &FcgfConfig {
        &self.config
    }

    /// Per-voxel descriptors. `train` selects batch statistics (and updates the running ones)
    /// or the running statistics in every batch norm.
    ///
    /// # Shapes
    /// * `x`: features `[N, in_channels]` at tensor stride 1 (FCGF: ones, `[N, 1]`)
    /// * result: features `[N, out_channels]` on the same coordinates, unit rows when
    ///   `normalize_feature`
    pub fn forward(&self, x: &SparseTensor, train: bool) -> Result<SparseTensor> {
        if x.tensor_stride() != 1 {
            return Err(Error::Input(format!(
                "tensor stride {} (expected 1)",
                x.tensor_stride()
            )));
        }
        if x.num_channels() != self.config.in_channels {
            return Err(Error::Input(format!(
                "{} feature channels (expected {})",
                x.num_channels(),
                self.config.in_channels
            )));
        }
        // FCGF applies `MEF.relu` to every stage output, but a stage ends in its residual
        // block's ReLU, so those ReLUs are the identity, in value and in gradient (the mask
        // `y > 0` is the block's own), and are left out: seven fewer graph nodes, same bits.
        let out_s1 = self.enc1.forward(x, train)?;
        let out_s2 = self.enc2.forward(&out_s1, train)?;
        let out_s4 = self.enc3.forward(&out_s2, train)?;
        let out_s8 = self.enc4.forward(&out_s4, train)?;
        let out = self.dec4.forward(&out_s8, train)?;
        let out = self.dec3.forward(&cat(&[&out, &out_s4])?, train)?;
        let out = self.dec2.forward(&cat(&[&out, &out_s2])?, train)?;
        let out = relu(&self.conv1_tr.forward(&cat(&[&out, &out_s1])?)?)?;
        let out = self.final_.forward(&out)?;
        if self.config.normalize_feature {
            Ok(l2_normalize(&out, self.config.normalize_eps)?)
        } else {
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameter_counts_match_method_spec() {
        assert_eq!(
            FcgfConfig::preset(Preset::ResUNetBN2C, 32).num_parameters(),
            8_753_408
        );
        assert_eq!(
            FcgfConfig::preset(Preset::ResUNetBN2C, 16).num_parameters(),
            8_752_368
        );
        assert_eq!(
            FcgfConfig::preset(Preset::ResUNetFatBN, 32).num_parameters(),
            14_964_480
        );
        assert_eq!(
            FcgfConfig::preset(Preset::ResUNetFatBN, 128).num_parameters(),
            14_976_864
        );
    }

    #[test]
    fn config_parses_with_defaults_and_rejects_unknown_keys() {
        let c: FcgfConfig = serde_json::from_str(r#"{"out_channels": 16}"#).unwrap();
        assert_eq!(c.out_channels, 16);
        assert_eq!(c.tr_channels, [128, 128, 128, 256]);
        assert!(serde_json::from_str::<FcgfConfig>(r#"{"out_chanels": 16}"#).is_err());
        let bad = FcgfConfig {
            conv1_kernel_size: 4,
            ..FcgfConfig::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(Error::Config {
                field: "conv1_kernel_size",
                ..
            })
        ));
        assert_eq!("bn2c".parse::<Preset>().unwrap(), Preset::ResUNetBN2C);
        assert!("unet".parse::<Preset>().is_err());
    }
}
