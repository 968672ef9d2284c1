//! FCGF's hardest-contrastive loss (Choy et al. 2019; FCGF
//! `lib/trainer.py::HardestContrastiveLossTrainer`), the metric-learning term `L_ML` of
//! FCGF+APR.
//!
//! Per call, with `B` batch elements whose features are stacked into `F0` `[N0, C]` and `F1`
//! `[N1, C]` and positive pairs `P` indexing those stacks:
//! 1. `num_pos = 1024·B`, `num_hn = 256·B`;
//! 2. `sel0` = `min(N0, num_hn)` rows of `F0` drawn without replacement, then `sel1` likewise
//!    from `F1` (the candidate pools span the whole batch);
//! 3. if `|P| > num_pos`, `num_pos` pairs are drawn without replacement;
//! 4. for each sampled pair `(i, j)` the hardest negatives are
//!    `n0 = argmin_{k∈sel1} d(F0_i, F1_k)` and `n1 = argmin_{k∈sel0} d(F1_j, F0_k)` with
//!    `d(a, b) = √(‖a − b‖² + ε)`, `ε = 1e-7`;
//! 5. a negative that is itself a positive pair is dropped: the key `i + n0·M` (resp.
//!    `n1 + j·M`), `M = max(N0, N1)`, is looked up among the keys of *all* of `P`;
//! 6. `pos = mean_P relu(‖F0_i − F1_j‖² − 0.1)` (squared distance, no extra square);
//! 7. `neg = (mean relu(1.4 − d(F0_i, F1_{n0}))² + mean relu(1.4 − d(F1_j, F0_{n1}))²) / 2`;
//! 8. `loss = pos + neg_weight·neg`.
//!
//! The argmins are found without gradient (as `torch.min`'s index), in `f64`, first index on
//! ties; the gradient flows through the selected distances only, which is the gradient of the
//! reference's row minimum. Draws come from the caller's RNG in the order above
//! (`rand::seq::index::sample`), so a ChaCha8 stream seeded per step reproduces a run; the
//! indices differ from numpy's for the same seed.
//!
//! One deviation: when every hardest negative of one side is masked, the reference's mean of
//! an empty set is NaN (and poisons the whole loss); here that side contributes 0.

use candle_core::{DType, Tensor};
use rand::Rng;
use rustc_hash::FxHashSet;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Parameters of the hardest-contrastive loss and of positive-pair mining.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContrastiveConfig {
    /// Positive pairs sampled per batch element \[pairs\].
    pub num_pos_per_batch: usize,
    /// Hardest-negative candidates sampled per batch element and side \[points\].
    pub num_hn_samples_per_batch: usize,
    /// Margin of the positive term, on the *squared* feature distance \[1\].
    pub pos_margin: f64,
    /// Margin of the negative term, on the feature distance (squared hinge) \[1\].
    pub neg_margin: f64,
    /// Weight of the negative term \[1\].
    pub neg_weight: f64,
    /// Added under the square root of the feature distance \[1\].
    pub eps: f64,
    /// Radius of positive-pair mining in voxels \[voxels\]: a source voxel (transformed by the
    /// ground truth) and every target voxel within `positive_radius_voxels · voxel_size` form
    /// a pair ([`crate::positive_pairs`]).
    pub positive_radius_voxels: f64,
}

impl Default for ContrastiveConfig {
    /// FCGF's `HardestContrastiveLossTrainer` as configured by `config.py` and the APR KITTI
    /// scripts (FCGF `lib/trainer.py`, FCGF_APR `config.py`): 1024 positives and 256
    /// hardest-negative candidates per batch element, `pos_thresh = 0.1`, `neg_thresh = 1.4`,
    /// `neg_weight = 1`, `ε = 1e-7` of its `pdist`, and
    /// `positive_pair_search_voxel_size_multiplier = 1.5` (0.45 m at the 0.3 m voxel).
    fn default() -> Self {
        ContrastiveConfig {
            num_pos_per_batch: 1024,
            num_hn_samples_per_batch: 256,
            pos_margin: 0.1,
            neg_margin: 1.4,
            neg_weight: 1.0,
            eps: 1e-7,
            positive_radius_voxels: 1.5,
        }
    }
}

impl ContrastiveConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        if self.num_pos_per_batch == 0 {
            return Err(Error::config(
                "contrastive.num_pos_per_batch",
                0,
                "must be positive",
            ));
        }
        if self.num_hn_samples_per_batch == 0 {
            return Err(Error::config(
                "contrastive.num_hn_samples_per_batch",
                0,
                "must be positive",
            ));
        }
        let finite_nonneg = |v: f64| v.is_finite() && v >= 0.0;
        for (field, v) in [
            ("contrastive.pos_margin", self.pos_margin),
            ("contrastive.neg_margin", self.neg_margin),
            ("contrastive.neg_weight", self.neg_weight),
        ] {
            if !finite_nonneg(v) {
                return Err(Error::config(field, v, "must be finite and non-negative"));
            }
        }
        if !(self.eps > 0.0 && self.eps.is_finite()) {
            return Err(Error::config(
                "contrastive.eps",
                self.eps,
                "must be positive and finite (it keeps the gradient of √ finite)",
            ));
        }
        if !(self.positive_radius_voxels > 0.0 && self.positive_radius_voxels.is_finite()) {
            return Err(Error::config(
                "contrastive.positive_radius_voxels",
                self.positive_radius_voxels,
                "must be positive and finite",
            ));
        }
        Ok(())
    }
}

/// The terms of one hardest-contrastive evaluation.
#[derive(Debug, Clone)]
pub struct ContrastiveLoss {
    /// `pos + neg_weight · neg`, a scalar.
    pub total: Tensor,
    /// The positive term (step 6), a scalar.
    pub positive: Tensor,
    /// The negative term (step 7), a scalar.
    pub negative: Tensor,
    /// Positive pairs used (after sampling).
    pub num_positive: usize,
    /// Hardest negatives kept after masking false negatives, per side (`F0 → F1`, `F1 → F0`).
    pub num_negative: [usize; 2],
}

fn rows_f64(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.detach()
        .to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1::<f64>()?)
}

/// For each query row, the index of the nearest candidate row (squared L2, first on ties).
fn argmin_rows(queries: &[f64], candidates: &[f64], c: usize) -> Vec<usize> {
    queries
        .chunks_exact(c)
        .map(|q| {
            let mut best = (0, f64::INFINITY);
            for (k, cand) in candidates.chunks_exact(c).enumerate() {
                let d: f64 = q.iter().zip(cand).map(|(a, b)| (a - b) * (a - b)).sum();
                if d < best.1 {
                    best = (k, d);
                }
            }
            best.0
        })
        .collect()
}

fn index_tensor(idx: &[u32], like: &Tensor) -> Result<Tensor> {
    Ok(Tensor::from_vec(idx.to_vec(), idx.len(), like.device())?)
}

/// `mean relu(margin − √(‖a − b‖² + ε))²`, or 0 for no rows.
fn negative_side(
    fa: &Tensor,
    ia: &[u32],
    fb: &Tensor,
    ib: &[u32],
    config: &ContrastiveConfig,
) -> Result<Tensor> {
    if ia.is_empty() {
        return Ok(Tensor::zeros((), fa.dtype(), fa.device())?);
    }
    let a = fa.index_select(&index_tensor(ia, fa)?, 0)?;
    let b = fb.index_select(&index_tensor(ib, fb)?, 0)?;
    let d = ((a - b)?.sqr()?.sum(1)? + config.eps)?.sqrt()?;
    Ok(d.affine(-1.0, config.neg_margin)?.relu()?.sqr()?.mean(0)?)
}

/// The hardest-contrastive loss of a batch of `batch_size` pairs; see the module docs.
///
/// # Shapes
/// * `f0`: `[N0, C]` (source features of all batch elements, stacked), `f1`: `[N1, C]`
/// * `positives`: pairs `(row of f0, row of f1)`
/// * result: scalar tensors
pub fn hardest_contrastive<R: Rng + ?Sized>(
    f0: &Tensor,
    f1: &Tensor,
    positives: &[[u32; 2]],
    batch_size: usize,
    config: &ContrastiveConfig,
    rng: &mut R,
) -> Result<ContrastiveLoss> {
    config.validate()?;
    let (d0, d1) = (f0.dims(), f1.dims());
    if d0.len() != 2 || d0[0] == 0 || d0[1] == 0 {
        return Err(Error::shape(
            "contrastive features F0",
            "[N0 ≥ 1, C ≥ 1]",
            d0,
        ));
    }
    if d1.len() != 2 || d1[1] != d0[1] || d1[0] == 0 {
        return Err(Error::shape(
            "contrastive features F1",
            format!("[N1 ≥ 1, {}]", d0[1]),
            d1,
        ));
    }
    if batch_size == 0 {
        return Err(Error::invalid("batch_size", 0, "must be positive"));
    }
    if positives.is_empty() {
        return Err(Error::NoPositivePairs);
    }
    let (n0, n1, c) = (d0[0], d1[0], d0[1]);
    for (k, p) in positives.iter().enumerate() {
        for (side, index, len) in [("source", p[0], n0), ("target", p[1], n1)] {
            if index as usize >= len {
                return Err(Error::PairIndex {
                    pair: k,
                    value: *p,
                    side,
                    index,
                    len,
                });
            }
        }
    }
    let num_pos = config.num_pos_per_batch * batch_size;
    let num_hn = config.num_hn_samples_per_batch * batch_size;

    // Steps 2–3: candidate pools, then positives, in the reference's order.
    let sel0: Vec<u32> = rand::seq::index::sample(rng, n0, n0.min(num_hn))
        .into_iter()
        .map(|i| i as u32)
        .collect();
    let sel1: Vec<u32> = rand::seq::index::sample(rng, n1, n1.min(num_hn))
        .into_iter()
        .map(|i| i as u32)
        .collect();
    let sampled: Vec<[u32; 2]> = if positives.len() > num_pos {
        rand::seq::index::sample(rng, positives.len(), num_pos)
            .into_iter()
            .map(|k| positives[k])
            .collect()
    } else {
        positives.to_vec()
    };
    let pos0: Vec<u32> = sampled.iter().map(|p| p[0]).collect();
    let pos1: Vec<u32> = sampled.iter().map(|p| p[1]).collect();

    // Step 4: hardest negatives, without gradient.
    let pf0 = f0.index_select(&index_tensor(&pos0, f0)?, 0)?;
    let pf1 = f1.index_select(&index_tensor(&pos1, f1)?, 0)?;
    let sub0 = rows_f64(&f0.index_select(&index_tensor(&sel0, f0)?, 0)?)?;
    let sub1 = rows_f64(&f1.index_select(&index_tensor(&sel1, f1)?, 0)?)?;
    let hn0: Vec<u32> = argmin_rows(&rows_f64(&pf0)?, &sub1, c)
        .into_iter()
        .map(|k| sel1[k])
        .collect();
    let hn1: Vec<u32> = argmin_rows(&rows_f64(&pf1)?, &sub0, c)
        .into_iter()
        .map(|k| sel0[k])
        .collect();

    // Step 5: drop negatives that are positive pairs (keys over the full positive set).
    let m = n0.max(n1) as u64;
    let key = |i: u32, j: u32| i as u64 + j as u64 * m;
    let keys: FxHashSet<u64> = positives.iter().map(|p| key(p[0], p[1])).collect();
    let (mut a0, mut b0, mut a1, mut b1) = (vec![], vec![], vec![], vec![]);
    for k in 0..sampled.len() {
        if !keys.contains(&key(pos0[k], hn0[k])) {
            a0.push(pos0[k]);
            b0.push(hn0[k]);
        }
        if !keys.contains(&key(hn1[k], pos1[k])) {
            a1.push(pos1[k]);
            b1.push(hn1[k]);
        }
    }

    // Steps 6–8.
    let positive = (pf0 - pf1)?
        .sqr()?
        .sum(1)?
        .affine(1.0, -config.pos_margin)?
        .relu()?
        .mean(0)?;
    let neg0 = negative_side(f0, &a0, f1, &b0, config)?;
    let neg1 = negative_side(f1, &a1, f0, &b1, config)?;
    let negative = ((neg0 + neg1)? * 0.5)?;
    let total = (&positive + (&negative * config.neg_weight)?)?;
    Ok(ContrastiveLoss {
        total,
        positive,
        negative,
        num_positive: sampled.len(),
        num_negative: [a0.len(), a1.len()],
    })
}
