//! The point sampling of the reference evaluations: the uniform draw of FCGF_APR
//! `test_fcgf.py` and the overlap·saliency-weighted draw of Predator's `lib/tester.py`
//! (docs/REFERENCES.md: the FCGF baselines' test, Predator's KITTI test).

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use apr_cloud::Sampling;

/// `num` point indices of a cloud of `num_points`, as FCGF_APR `test_fcgf.py` draws its 5000
/// points: a random permutation prefix when `num ≤ num_points`, otherwise `num` independent
/// draws with replacement (ChaCha8 stream, not numpy's MT19937). Errors on an empty cloud.
pub fn sample_uniform(num_points: usize, num: usize, seed: u64) -> Result<Vec<usize>> {
    if num_points == 0 {
        return Err(Error::TooFew {
            name: "points",
            got: 0,
            need: 1,
        });
    }
    let sampling = if num <= num_points {
        Sampling::WithoutReplacement
    } else {
        Sampling::WithReplacement
    };
    Ok(apr_cloud::random_indices(num_points, num, sampling, seed)?)
}

/// `num` indices drawn without replacement with probability ∝ `weights` (Predator's
/// `np.random.choice(n, num, replace=False, p=w / Σw)` on overlap·saliency scores), in draw
/// order; all indices `0..n` when `n ≤ num` (Predator keeps every point then).
///
/// Uses Efraimidis–Spirakis keys `ln(u) / w`, which give the same distribution as sequential
/// renormalised draws. Errors on negative or non-finite weights, or fewer positive weights
/// than `num`.
pub fn sample_weighted(weights: &[f32], num: usize, seed: u64) -> Result<Vec<usize>> {
    if let Some(index) = weights.iter().position(|w| !w.is_finite() || *w < 0.0) {
        return Err(Error::NonFinite {
            name: "weights",
            index,
        });
    }
    if weights.len() <= num {
        return Ok((0..weights.len()).collect());
    }
    let positive = weights.iter().filter(|w| **w > 0.0).count();
    if positive < num {
        return Err(Error::TooFew {
            name: "positive weights",
            got: positive,
            need: num,
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut keys: Vec<(f64, usize)> = weights
        .iter()
        .enumerate()
        .map(|(i, &w)| {
            let u: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
            let k = if w > 0.0 {
                u.ln() / w as f64
            } else {
                f64::NEG_INFINITY
            };
            (k, i)
        })
        .collect();
    let by = |a: &(f64, usize), b: &(f64, usize)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
    keys.select_nth_unstable_by(num - 1, by);
    keys.truncate(num);
    keys.sort_unstable_by(by);
    Ok(keys.into_iter().map(|(_, i)| i).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_follows_the_reference_rules() {
        let s = sample_uniform(10_000, 5000, 3).unwrap();
        let mut u = s.clone();
        u.sort_unstable();
        u.dedup();
        assert_eq!(u.len(), 5000);
        assert_eq!(s, sample_uniform(10_000, 5000, 3).unwrap());
        // Fewer points than asked: with replacement.
        let r = sample_uniform(100, 5000, 3).unwrap();
        assert_eq!(r.len(), 5000);
        assert!(r.iter().all(|&i| i < 100));
        assert!(sample_uniform(0, 5, 1).is_err());

        // Weighted: zero weights are never drawn, heavy ones nearly always.
        let mut w = vec![1.0f32; 1000];
        for x in &mut w[..100] {
            *x = 0.0;
        }
        for x in &mut w[900..] {
            *x = 1000.0;
        }
        let s = sample_weighted(&w, 200, 9).unwrap();
        assert_eq!(s.len(), 200);
        assert!(s.iter().all(|&i| i >= 100));
        let heavy = s.iter().filter(|&&i| i >= 900).count();
        assert!(heavy >= 95, "heavy {heavy}");
        let mut u = s.clone();
        u.sort_unstable();
        u.dedup();
        assert_eq!(u.len(), 200);
        assert_eq!(
            sample_weighted(&w[..50], 200, 9).unwrap(),
            (0..50).collect::<Vec<_>>()
        );
        assert!(matches!(
            sample_weighted(&w, 950, 9),
            Err(Error::TooFew { .. })
        ));
        assert!(sample_weighted(&[1.0, -1.0, 2.0], 1, 0).is_err());
    }
}
