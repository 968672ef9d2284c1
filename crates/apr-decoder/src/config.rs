//! Decoder configuration (APR paper §4.2 "Symmetrical/Asymmetrical Design", Table 2; FCGF_APR
//! `model/mlp.py`). `Default` everywhere is the paper's FCGF+APR setting; every deviation from the
//! reference code is a named field whose doc says which value reproduces FCGF_APR.

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The hidden sizes of the asymmetric decoder swept in the paper's Table 2 (lower half):
/// (2⁴), (2⁵, 2⁴), (2⁹, 2⁸) — the chosen one — and (2¹¹, 2¹⁰, 2⁹); FCGF_APR's classes
/// `GenerativeMLP_4`, `GenerativeMLP_54`, `GenerativeMLP_98`, `GenerativeMLP_11_10_9`.
pub const PAPER_HIDDEN_SIZES: [&[usize]; 4] = [&[16], &[32, 16], &[512, 256], &[2048, 1024, 512]];

/// Which decoder turns encoder features into offsets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Architecture {
    /// A per-point MLP, APR(a) (`FCGF_APR/model/mlp.py::GenerativeMLP_98`).
    Asymmetric,
    /// An FCGF residual U-Net on the encoder's sparse output, APR(s) (`--symmetric True`).
    Symmetric,
}

/// The sign of the decoded offsets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OffsetMode {
    /// A ReLU on the network output: every offset component is `≥ 0`, so with
    /// [`Anchor::VoxelCorner`] the points can only move into the voxel's positive octant
    /// (FCGF_APR's MLP ends in `Linear → ReLU`).
    NonNegative,
    /// No final activation: offsets of either sign (FCGF_APR's symmetric U-Net, whose last layer
    /// is a plain convolution).
    Signed,
    /// The last `Linear` followed by a ReLU and a `BatchNorm1d`, like every hidden layer:
    /// Predator_APR's MLP, whose "last layer" branch is unreachable (quirk 5 of
    /// docs/REFERENCES.md). Offsets of either sign, normalised per cloud. Asymmetric only.
    ReluBatchNorm,
}

/// The point of a voxel its `φ` offsets are added to (APR paper §4.2 "Fusion").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Anchor {
    /// `v·c`, the voxel's lower corner from its integer coordinate `c = floor(x / v)`
    /// (FCGF_APR, both decoders).
    VoxelCorner,
    /// `v·(c + ½)`, the voxel's centre (a natural pairing with [`OffsetMode::Signed`]).
    VoxelCenter,
}

/// The asymmetric decoder: `Linear → ReLU → BatchNorm1d` per hidden layer, then
/// `Linear(→ 3φ)` and, for [`OffsetMode::NonNegative`], a ReLU.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AsymmetricConfig {
    /// Widths of the hidden layers, input side first \[channels\]; may be empty (one `Linear`).
    pub hidden_channels: Vec<usize>,
    /// Sign of the offsets.
    pub offsets: OffsetMode,
    /// Batch-norm momentum, PyTorch convention \[1\].
    pub bn_momentum: f64,
    /// Batch-norm epsilon \[1\].
    pub bn_eps: f64,
}

impl Default for AsymmetricConfig {
    /// `GenerativeMLP_98` of FCGF_APR: hidden (2⁹, 2⁸) (paper Table 2 and §5.1 "Effect of
    /// Decoder Size"), non-negative offsets (its final ReLU), `bn_momentum = 0.05` (FCGF_APR
    /// `config.py`, as passed by `train_apr_kitti.sh`) and PyTorch's default `eps = 1e-5`, which
    /// `model/mlp.py` keeps.
    fn default() -> Self {
        AsymmetricConfig {
            hidden_channels: vec![512, 256],
            offsets: OffsetMode::NonNegative,
            bn_momentum: 0.05,
            bn_eps: 1e-5,
        }
    }
}

/// The symmetric decoder: an FCGF U-Net (`apr_backbone::Fcgf`) with the encoder's descriptor
/// dimension as input and `3φ` output channels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SymmetricConfig {
    /// Encoder channels `C1..C4` of the U-Net \[channels\].
    pub channels: [usize; 4],
    /// Decoder channels `T1..T4` of the U-Net \[channels\].
    pub tr_channels: [usize; 4],
    /// Kernel size of its first convolution \[voxels\].
    pub conv1_kernel_size: u32,
    /// Batch-norm momentum, PyTorch convention \[1\].
    pub bn_momentum: f64,
    /// Batch-norm epsilon \[1\].
    pub bn_eps: f64,
    /// L2-normalise each voxel's `3φ` output vector before scaling by the voxel size. FCGF_APR
    /// does (its generator shares the encoder's `normalize_feature = True`), which pins the
    /// offsets of every voxel to a combined norm of exactly one voxel size and makes the L2
    /// regulariser a constant; the paper's `O = D_sym(F)` has no normalisation, so the default
    /// is `false`. Set `true` to reproduce FCGF_APR.
    pub normalize_output: bool,
    /// Sign of the offsets (FCGF_APR: signed, the U-Net ends in a plain convolution).
    pub offsets: OffsetMode,
}

impl Default for SymmetricConfig {
    /// `ResUNetFatBN`, the `--generator_model` of `FCGF_APR/scripts/train_apr_kitti.sh`
    /// (channels 32-64-128-256, transposed 128-128-128-256, first kernel 5, BN momentum 0.05;
    /// FCGF_APR `model/resunet.py`), signed and unnormalised (see [`Self::normalize_output`]).
    fn default() -> Self {
        SymmetricConfig {
            channels: [32, 64, 128, 256],
            tr_channels: [128, 128, 128, 256],
            conv1_kernel_size: 5,
            bn_momentum: 0.05,
            bn_eps: 1e-5,
            normalize_output: false,
            offsets: OffsetMode::Signed,
        }
    }
}

impl SymmetricConfig {
    /// The backbone configuration of this U-Net for `in_channels` inputs and `out_channels`
    /// outputs.
    pub fn fcgf_config(&self, in_channels: usize, out_channels: usize) -> apr_backbone::FcgfConfig {
        apr_backbone::FcgfConfig {
            in_channels,
            channels: self.channels,
            tr_channels: self.tr_channels,
            conv1_kernel_size: self.conv1_kernel_size,
            out_channels,
            bn_momentum: self.bn_momentum,
            bn_eps: self.bn_eps,
            normalize_feature: self.normalize_output,
            ..apr_backbone::FcgfConfig::default()
        }
    }
}

/// Everything that defines an APR decoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DecoderConfig {
    /// Asymmetric (MLP) or symmetric (U-Net).
    pub architecture: Architecture,
    /// Points generated per voxel, `φ` [points/voxel].
    pub point_generation_ratio: usize,
    /// Where a voxel's offsets start.
    pub anchor: Anchor,
    /// Settings of the asymmetric decoder (read when `architecture = "asymmetric"`).
    pub asymmetric: AsymmetricConfig,
    /// Settings of the symmetric decoder (read when `architecture = "symmetric"`).
    pub symmetric: SymmetricConfig,
}

impl Default for DecoderConfig {
    /// FCGF+APR(a) as in the paper: asymmetric (2⁹, 2⁸) MLP, `φ = 4` (paper §5.1 "Effect of
    /// Point Generation Ratio", `--point_generation_ratio 4` in every shipped script), offsets
    /// from the voxel corner (FCGF_APR `lib/complement_trainer.py`).
    fn default() -> Self {
        DecoderConfig {
            architecture: Architecture::Asymmetric,
            point_generation_ratio: 4,
            anchor: Anchor::VoxelCorner,
            asymmetric: AsymmetricConfig::default(),
            symmetric: SymmetricConfig::default(),
        }
    }
}

impl DecoderConfig {
    /// The paper's symmetric FCGF+APR(s) decoder (everything else default).
    pub fn symmetric() -> DecoderConfig {
        DecoderConfig {
            architecture: Architecture::Symmetric,
            ..DecoderConfig::default()
        }
    }

    /// Number of network outputs per voxel, `3φ`.
    pub fn num_outputs(&self) -> usize {
        3 * self.point_generation_ratio
    }

    /// Checks every field that the chosen architecture reads.
    pub fn validate(&self) -> Result<()> {
        if self.point_generation_ratio == 0 {
            return Err(Error::config(
                "point_generation_ratio",
                0,
                "must be at least 1 point per voxel",
            ));
        }
        let check_bn = |m: f64, e: f64, fm: &'static str, fe: &'static str| -> Result<()> {
            if !(0.0..=1.0).contains(&m) {
                return Err(Error::config(fm, m, "must be in [0, 1]"));
            }
            if !(e > 0.0 && e.is_finite()) {
                return Err(Error::config(fe, e, "must be positive and finite"));
            }
            Ok(())
        };
        match self.architecture {
            Architecture::Asymmetric => {
                let a = &self.asymmetric;
                if a.hidden_channels.contains(&0) {
                    return Err(Error::config(
                        "asymmetric.hidden_channels",
                        format!("{:?}", a.hidden_channels),
                        "every hidden layer needs at least one channel",
                    ));
                }
                check_bn(
                    a.bn_momentum,
                    a.bn_eps,
                    "asymmetric.bn_momentum",
                    "asymmetric.bn_eps",
                )
            }
            Architecture::Symmetric => {
                let s = &self.symmetric;
                if s.channels.contains(&0) || s.tr_channels.contains(&0) {
                    return Err(Error::config(
                        "symmetric.channels/tr_channels",
                        format!("{:?}/{:?}", s.channels, s.tr_channels),
                        "must be positive",
                    ));
                }
                if s.offsets == OffsetMode::ReluBatchNorm {
                    return Err(Error::config(
                        "symmetric.offsets",
                        "relu_batch_norm",
                        "the final batch norm is the asymmetric MLP's (Predator_APR); the U-Net \
                         takes non_negative or signed",
                    ));
                }
                if s.conv1_kernel_size.is_multiple_of(2) {
                    return Err(Error::config(
                        "symmetric.conv1_kernel_size",
                        s.conv1_kernel_size,
                        "must be odd",
                    ));
                }
                check_bn(
                    s.bn_momentum,
                    s.bn_eps,
                    "symmetric.bn_momentum",
                    "symmetric.bn_eps",
                )
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_and_unknown_keys_are_rejected() {
        let c: DecoderConfig = toml::from_str("").unwrap();
        assert_eq!(c, DecoderConfig::default());
        assert_eq!(c.asymmetric.hidden_channels, vec![512, 256]);
        assert_eq!(c.num_outputs(), 12);
        assert_eq!(c.asymmetric.offsets, OffsetMode::NonNegative);
        assert_eq!(c.symmetric.offsets, OffsetMode::Signed);
        let c: DecoderConfig = toml::from_str(
            "architecture = \"symmetric\"\npoint_generation_ratio = 2\n[symmetric]\nnormalize_output = true\n",
        )
        .unwrap();
        assert_eq!(c.architecture, Architecture::Symmetric);
        assert!(c.symmetric.normalize_output);
        assert_eq!(c.symmetric.tr_channels, [128, 128, 128, 256]);
        assert!(toml::from_str::<DecoderConfig>("point_generation_rate = 4").is_err());
        assert!(toml::from_str::<DecoderConfig>("[asymmetric]\nhidden = [16]").is_err());
        assert!(toml::from_str::<DecoderConfig>("anchor = \"voxel_middle\"").is_err());
        let round: DecoderConfig =
            toml::from_str(&toml::to_string(&DecoderConfig::symmetric()).unwrap()).unwrap();
        assert_eq!(round, DecoderConfig::symmetric());
    }

    #[test]
    fn validation_names_the_field() {
        let bad = DecoderConfig {
            point_generation_ratio: 0,
            ..DecoderConfig::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(Error::Config {
                field: "point_generation_ratio",
                ..
            })
        ));
        let mut bad = DecoderConfig::default();
        bad.asymmetric.hidden_channels = vec![16, 0];
        let e = bad.validate().unwrap_err().to_string();
        assert!(
            e.contains("asymmetric.hidden_channels") && e.contains("[16, 0]"),
            "{e}"
        );
        let mut bad = DecoderConfig::symmetric();
        bad.symmetric.conv1_kernel_size = 4;
        assert!(matches!(
            bad.validate(),
            Err(Error::Config {
                field: "symmetric.conv1_kernel_size",
                ..
            })
        ));
        // The asymmetric decoder does not read the symmetric section.
        let mut ok = DecoderConfig::default();
        ok.symmetric.conv1_kernel_size = 4;
        assert!(ok.validate().is_ok());
        for h in PAPER_HIDDEN_SIZES {
            let mut c = DecoderConfig::default();
            c.asymmetric.hidden_channels = h.to_vec();
            assert!(c.validate().is_ok());
        }
    }
}
