//! Validation by feature-match recall, FCGF's model-selection metric (FCGF `lib/trainer.py`,
//! `HardestContrastiveLossTrainer._valid_epoch` with `find_corr` and `evaluate_hit_ratio`;
//! docs/REFERENCES.md, the validation row).
//!
//! Per validation pair, with the encoder in evaluation mode (running statistics):
//! 1. `min(N, num_points)` voxels are sampled without replacement from each cloud;
//! 2. each sampled source voxel is matched to its nearest sampled target voxel in feature
//!    space (squared L2, computed in blocks of 500 rows as FCGF's `nn_max_n`);
//! 3. the pair's hit ratio is the fraction of matches whose representative points lie closer
//!    than `hit_threshold` after the ground truth;
//! 4. the pair is a feature match when its hit ratio exceeds `feature_match_threshold`.
//!
//! Feature-match recall is the mean of 4 over the pairs.

use apr_cloud::{Pose, Sampling, random_indices, transform_point};
use candle_core::{DType, Tensor};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::Result;
use crate::config::EvaluationConfig;

const NN_BLOCK_ROWS: usize = 500;

/// The validation of a set of pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValidationSummary {
    /// Pairs evaluated.
    pub num_pairs: usize,
    /// Fraction of pairs whose hit ratio exceeds the threshold \[1\].
    pub feature_match_recall: f64,
    /// Mean hit ratio over the pairs \[1\].
    pub mean_hit_ratio: f64,
    /// Predator: the mean over the pairs of the circle loss's feature-match recall (the
    /// reference's validation `recall`, which switches the matchability loss) \[1\].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub circle_recall: Option<f64>,
}

impl ValidationSummary {
    /// The summary of per-pair hit ratios.
    pub fn from_hit_ratios(hit_ratios: &[f64], config: &EvaluationConfig) -> ValidationSummary {
        let n = hit_ratios.len();
        let matched = hit_ratios
            .iter()
            .filter(|&&h| h > config.feature_match_threshold)
            .count();
        ValidationSummary {
            num_pairs: n,
            feature_match_recall: if n == 0 {
                0.0
            } else {
                matched as f64 / n as f64
            },
            mean_hit_ratio: if n == 0 {
                0.0
            } else {
                hit_ratios.iter().sum::<f64>() / n as f64
            },
            circle_recall: None,
        }
    }
}

/// For each row of `queries` `[n, C]`, the index of its nearest row of `candidates` `[m, C]`
/// (squared L2).
pub fn nearest_features(queries: &Tensor, candidates: &Tensor) -> Result<Vec<u32>> {
    let queries = queries.detach().to_dtype(DType::F32)?;
    let candidates = candidates.detach().to_dtype(DType::F32)?;
    let n = queries.dim(0)?;
    let ct = candidates.t()?.contiguous()?;
    // ‖q − c‖² = ‖q‖² − 2 q·c + ‖c‖²; the first term does not change the argmin.
    let cn = candidates.sqr()?.sum(1)?.unsqueeze(0)?;
    let mut out = Vec::with_capacity(n);
    let mut start = 0;
    while start < n {
        let len = NN_BLOCK_ROWS.min(n - start);
        let q = queries.narrow(0, start, len)?;
        let d = cn.broadcast_sub(&(q.matmul(&ct)? * 2.0)?)?;
        out.extend(d.argmin(1)?.to_vec1::<u32>()?);
        start += len;
    }
    Ok(out)
}

/// The hit ratio of one pair (module docs, steps 1–3). `points*` are the voxels'
/// representative points \[m\], `features*` the descriptors `[N, C]`, row-aligned.
pub fn hit_ratio(
    source_points: &[[f32; 3]],
    source_features: &Tensor,
    target_points: &[[f32; 3]],
    target_features: &Tensor,
    target_from_source: &Pose,
    config: &EvaluationConfig,
    rng: &mut ChaCha8Rng,
) -> Result<f64> {
    let (n0, n1) = (source_points.len(), target_points.len());
    if n0 == 0 || n1 == 0 {
        return Ok(0.0);
    }
    let seed0: u64 = rng.random();
    let seed1: u64 = rng.random();
    let sel0 = random_indices(
        n0,
        n0.min(config.num_points),
        Sampling::WithoutReplacement,
        seed0,
    )?;
    let sel1 = random_indices(
        n1,
        n1.min(config.num_points),
        Sampling::WithoutReplacement,
        seed1,
    )?;
    let dev = source_features.device();
    let idx = |s: &[usize]| {
        Tensor::from_vec(
            s.iter().map(|&i| i as u32).collect::<Vec<_>>(),
            s.len(),
            dev,
        )
    };
    let q = source_features.index_select(&idx(&sel0)?, 0)?;
    let c = target_features.index_select(&idx(&sel1)?, 0)?;
    let nn = nearest_features(&q, &c)?;
    let t2 = (config.hit_threshold * config.hit_threshold) as f32;
    let hits = sel0
        .iter()
        .zip(&nn)
        .filter(|&(&i, &j)| {
            let p = transform_point(&source_points[i], target_from_source);
            apr_cloud::dist_sq(&p, &target_points[sel1[j as usize]]) < t2
        })
        .count();
    Ok(hits as f64 / sel0.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use rand::SeedableRng;

    #[test]
    fn nearest_features_is_the_brute_force_argmin() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (n, m, c) = (1200, 300, 8);
        let a: Vec<f32> = (0..n * c).map(|_| rng.random_range(-1.0..1.0)).collect();
        let b: Vec<f32> = (0..m * c).map(|_| rng.random_range(-1.0..1.0)).collect();
        let ta = Tensor::from_vec(a.clone(), (n, c), &Device::Cpu).unwrap();
        let tb = Tensor::from_vec(b.clone(), (m, c), &Device::Cpu).unwrap();
        let got = nearest_features(&ta, &tb).unwrap();
        let mut agree = 0;
        for i in 0..n {
            let d = |j: usize| -> f64 {
                (0..c)
                    .map(|k| (a[i * c + k] as f64 - b[j * c + k] as f64).powi(2))
                    .sum()
            };
            let best = (0..m).min_by(|&x, &y| d(x).total_cmp(&d(y))).unwrap();
            if best == got[i] as usize || (d(best) - d(got[i] as usize)).abs() < 1e-5 {
                agree += 1;
            }
        }
        assert_eq!(agree, n);
    }

    #[test]
    fn perfect_features_hit_and_random_ones_miss() {
        // Points on a line; the target is the source moved by 2 m. Features = one-hot of the
        // point index (identical for corresponding points) → every match is a hit.
        let n = 40;
        let src: Vec<[f32; 3]> = (0..n).map(|i| [i as f32, 0.0, 0.0]).collect();
        let tgt: Vec<[f32; 3]> = src.iter().map(|p| [p[0] + 2.0, 0.0, 0.0]).collect();
        let mut eye = vec![0f32; n * n];
        for i in 0..n {
            eye[i * n + i] = 1.0;
        }
        let f = Tensor::from_vec(eye, (n, n), &Device::Cpu).unwrap();
        let gt = Pose::translation(2.0, 0.0, 0.0);
        let cfg = EvaluationConfig {
            num_points: 30,
            ..EvaluationConfig::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        // With 30 of 40 points sampled per side, a source point's partner is among the
        // target samples 75 % of the time on average; otherwise its match misses.
        let h = hit_ratio(&src, &f, &tgt, &f, &gt, &cfg, &mut rng).unwrap();
        assert!(h > 0.5 && h <= 1.0, "{h}");
        let all = EvaluationConfig {
            num_points: 100,
            ..cfg.clone()
        };
        assert_eq!(
            hit_ratio(&src, &f, &tgt, &f, &gt, &all, &mut rng).unwrap(),
            1.0
        );
        // Wrong ground truth: nothing hits.
        let wrong = Pose::translation(-5.0, 0.0, 0.0);
        assert_eq!(
            hit_ratio(&src, &f, &tgt, &f, &wrong, &all, &mut rng).unwrap(),
            0.0
        );
        let s = ValidationSummary::from_hit_ratios(&[0.0, 0.04, 0.06, 1.0], &cfg);
        assert_eq!(s.feature_match_recall, 0.5);
        assert!((s.mean_hit_ratio - 0.275).abs() < 1e-12);
    }
}
