//! The offset regulariser and APR's total loss (APR paper Eq. (2) and §4.3 "Loss Formulation";
//! FCGF_APR `lib/complement_trainer.py`):
//!
//! `L = L_ML + λ1 · Σ_clouds CD(P̂, APC) + λ2 · Σ_clouds mean_{ij} ‖Δ_ij‖²`
//!
//! summed (not averaged) over both key frames of every batch element, as FCGF_APR's
//! `GenerativePairTrainer` does.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::chamfer::{ChamferTarget, chamfer_distance_to};
use crate::contrastive::ContrastiveConfig;
use crate::{Error, Result};

/// Weights of the loss terms and the metric-learning settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    /// The hardest-contrastive loss `L_ML`.
    pub contrastive: ContrastiveConfig,
    /// `λ1`, the weight of the Chamfer distance [1/m²] (FCGF_APR's `loss_ratio`).
    pub chamfer_weight: f64,
    /// `λ2`, the weight of the mean squared offset [1/m²] (FCGF_APR's
    /// `loss_ratio · regularization_strength`).
    pub offset_weight: f64,
}

impl Default for LossConfig {
    /// `FCGF_APR/scripts/train_apr_kitti.sh`: `--loss_ratio 2e-3`,
    /// `--regularization_strength 0.01`, so `λ1 = 2e-3` and `λ2 = 2e-5` on the raw squared
    /// offsets in metres; FCGF's contrastive defaults.
    fn default() -> Self {
        LossConfig {
            contrastive: ContrastiveConfig::default(),
            chamfer_weight: 2e-3,
            offset_weight: 2e-5,
        }
    }
}

impl LossConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        self.contrastive.validate()?;
        for (field, v) in [
            ("chamfer_weight", self.chamfer_weight),
            ("offset_weight", self.offset_weight),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::config(field, v, "must be finite and non-negative"));
            }
        }
        Ok(())
    }

    /// `L = L_ML + λ1·Σ CD + λ2·Σ L2` over the given clouds (none for plain FCGF).
    ///
    /// # Shapes
    /// * `metric`: a scalar; each reconstruction term: scalars; result: scalars
    pub fn total(&self, metric: &Tensor, clouds: &[ReconstructionLoss]) -> Result<TotalLoss> {
        if metric.rank() != 0 {
            return Err(Error::shape("metric loss", "a scalar", metric.dims()));
        }
        let zero = metric.zeros_like()?.detach();
        let mut chamfer = zero.clone();
        let mut offset_l2 = zero;
        for c in clouds {
            chamfer = (chamfer + &c.chamfer)?;
            offset_l2 = (offset_l2 + &c.offset_l2)?;
        }
        let total =
            ((metric + (&chamfer * self.chamfer_weight)?)? + (&offset_l2 * self.offset_weight)?)?;
        Ok(TotalLoss {
            total,
            metric: metric.clone(),
            chamfer,
            offset_l2,
        })
    }
}

/// The mean squared offset `mean_{ij} ‖Δ_ij‖²` \[m²\] (FCGF_APR's `regularization_type='L2'`).
///
/// # Shapes
/// * `offsets`: `[M, 3]`, `M ≥ 1`; result: a scalar
pub fn offset_l2(offsets: &Tensor) -> Result<Tensor> {
    let d = offsets.dims();
    if d.len() != 2 || d[1] != 3 {
        return Err(Error::shape("offsets", "[M, 3]", d));
    }
    if d[0] == 0 {
        return Err(Error::EmptyPointSet { what: "offsets" });
    }
    Ok(offsets.sqr()?.sum(1)?.mean(0)?)
}

/// The reconstruction terms of one cloud.
#[derive(Debug, Clone)]
pub struct ReconstructionLoss {
    /// `CD(P̂, APC)` \[m²\], a scalar.
    pub chamfer: Tensor,
    /// `mean ‖Δ‖²` \[m²\], a scalar.
    pub offset_l2: Tensor,
}

/// The Chamfer distance of reconstructed `points` to the cloud's aggregated point cloud and
/// the regulariser of their `offsets`.
///
/// # Shapes
/// * `points`, `offsets`: `[M, 3]` \[m\] (a [`crate::Reconstruction`]'s fields); results: scalars
pub fn reconstruction_loss(
    points: &Tensor,
    offsets: &Tensor,
    apc: &ChamferTarget,
) -> Result<ReconstructionLoss> {
    Ok(ReconstructionLoss {
        chamfer: chamfer_distance_to(points, apc)?,
        offset_l2: offset_l2(offsets)?,
    })
}

/// The total loss and its parts.
#[derive(Debug, Clone)]
pub struct TotalLoss {
    /// `L`, the scalar to differentiate.
    pub total: Tensor,
    /// `L_ML`.
    pub metric: Tensor,
    /// `Σ_clouds CD` \[m²\] (unweighted).
    pub chamfer: Tensor,
    /// `Σ_clouds mean ‖Δ‖²` \[m²\] (unweighted).
    pub offset_l2: Tensor,
}

/// [`TotalLoss`] as plain numbers, for logging.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossValues {
    /// `L` \[1\].
    pub total: f64,
    /// `L_ML` \[1\].
    pub metric: f64,
    /// `Σ CD` \[m²\].
    pub chamfer: f64,
    /// `Σ mean ‖Δ‖²` \[m²\].
    pub offset_l2: f64,
}

impl TotalLoss {
    /// The values of the terms.
    pub fn values(&self) -> Result<LossValues> {
        let v = |t: &Tensor| -> Result<f64> {
            Ok(t.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?)
        };
        Ok(LossValues {
            total: v(&self.total)?,
            metric: v(&self.metric)?,
            chamfer: v(&self.chamfer)?,
            offset_l2: v(&self.offset_l2)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn defaults_are_the_reference_weights() {
        let c: LossConfig = toml::from_str("").unwrap();
        assert_eq!(c, LossConfig::default());
        assert_eq!((c.chamfer_weight, c.offset_weight), (2e-3, 2e-5));
        assert_eq!(c.contrastive.num_pos_per_batch, 1024);
        assert_eq!(c.contrastive.num_hn_samples_per_batch, 256);
        assert_eq!(
            (c.contrastive.pos_margin, c.contrastive.neg_margin),
            (0.1, 1.4)
        );
        assert!(toml::from_str::<LossConfig>("chamfer_wieght = 1.0").is_err());
        assert!(toml::from_str::<LossConfig>("[contrastive]\nmargin = 1.0").is_err());
        let bad = LossConfig {
            offset_weight: -1.0,
            ..LossConfig::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(Error::Config {
                field: "offset_weight",
                ..
            })
        ));
    }

    #[test]
    fn offset_l2_and_total_by_hand() {
        let dev = Device::Cpu;
        // ‖(1,2,2)‖² = 9, ‖(0,0,1)‖² = 1 → mean 5.
        let o = Tensor::new(&[[1.0f64, 2.0, 2.0], [0.0, 0.0, 1.0]], &dev).unwrap();
        assert_eq!(offset_l2(&o).unwrap().to_scalar::<f64>().unwrap(), 5.0);
        assert!(offset_l2(&Tensor::zeros((0, 3), DType::F64, &dev).unwrap()).is_err());
        // One cloud: points {(0,0,0), (1,0,0)} against APC {(0,0,1)}:
        // forward (1 + 2)/2 = 1.5, backward 1 → CD 2.5.
        let apc = ChamferTarget::new(&[[0.0, 0.0, 1.0]], DType::F64, &dev).unwrap();
        let p = Tensor::new(&[[0.0f64, 0.0, 0.0], [1.0, 0.0, 0.0]], &dev).unwrap();
        let r = reconstruction_loss(&p, &o, &apc).unwrap();
        assert!((r.chamfer.to_scalar::<f64>().unwrap() - 2.5).abs() < 1e-12);
        let cfg = LossConfig {
            chamfer_weight: 0.1,
            offset_weight: 0.01,
            ..LossConfig::default()
        };
        let metric = Tensor::new(0.75f64, &dev).unwrap();
        let t = cfg.total(&metric, &[r.clone(), r]).unwrap();
        let v = t.values().unwrap();
        // 0.75 + 0.1·(2·2.5) + 0.01·(2·5) = 1.35
        assert!((v.total - 1.35).abs() < 1e-12, "{v:?}");
        assert_eq!((v.chamfer, v.offset_l2, v.metric), (5.0, 10.0, 0.75));
        let plain = cfg.total(&metric, &[]).unwrap().values().unwrap();
        assert_eq!(plain.total, 0.75);
    }
}
