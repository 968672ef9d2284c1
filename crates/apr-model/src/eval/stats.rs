//! The statistics behind the tables: how far a registration recall measured on `n` pairs can
//! be trusted, and whether two methods evaluated on the same pairs differ.
//!
//! * [`wilson_interval`]: the Wilson score interval of a binomial proportion (E. B. Wilson,
//!   1927), which stays inside `[0, 1]` and keeps its coverage at 0/n and n/n, where the normal
//!   approximation collapses to a point.
//! * [`mcnemar_exact`]: McNemar's test on paired outcomes, exact form: of the `b + c` pairs on
//!   which the two methods disagree, `b` went to the first; under "no difference" `b` is
//!   Binomial(`b + c`, ½), and the two-sided p-value is `min(1, 2·P(X ≤ min(b, c)))`.
//! * [`paired_bootstrap`]: a percentile interval of the recall difference by resampling pairs
//!   with replacement (both methods' outcomes on a pair stay together), seeded.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// z of the two-sided 95 % normal quantile.
pub const Z95: f64 = 1.959_963_984_540_054;

/// The Wilson score interval `[lo, hi]` of `successes` out of `n` at normal quantile `z`
/// (`Z95` for 95 %); `None` when `n` is 0.
pub fn wilson_interval(successes: usize, n: usize, z: f64) -> Option<[f64; 2]> {
    if n == 0 {
        return None;
    }
    let n = n as f64;
    let p = successes as f64 / n;
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    Some([(centre - half).max(0.0), (centre + half).min(1.0)])
}

/// The exact two-sided McNemar p-value for `b` pairs where only the first method succeeded and
/// `c` where only the second did (1 when they never disagree).
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    // P(X ≤ k) for X ~ Binomial(n, ½), summed in log space for large n.
    let ln_half_n = n as f64 * 0.5f64.ln();
    let mut ln_choose = 0.0f64; // ln C(n, 0)
    let mut tail = 0.0f64;
    for i in 0..=k {
        if i > 0 {
            ln_choose += ((n - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (ln_choose + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

/// The paired comparison of two methods on the same pairs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairedComparison {
    /// Pairs compared.
    pub num_pairs: usize,
    /// Pairs only the first method registered.
    pub only_first: usize,
    /// Pairs only the second method registered.
    pub only_second: usize,
    /// Recall of the first minus recall of the second \[1\].
    pub difference: f64,
    /// 95 % paired-bootstrap percentile interval of the difference \[1\].
    pub interval: [f64; 2],
    /// Exact McNemar two-sided p-value \[1\].
    pub p_value: f64,
}

/// Compares the outcomes `(first, second)` of two methods on the same pairs: counts, the
/// recall difference, its paired-bootstrap 95 % interval (`resamples` draws from a stream
/// seeded by `seed`) and McNemar's exact p-value. `None` for no pairs.
pub fn paired_bootstrap(
    outcomes: &[(bool, bool)],
    resamples: usize,
    seed: u64,
) -> Option<PairedComparison> {
    let n = outcomes.len();
    if n == 0 {
        return None;
    }
    let delta = |o: &(bool, bool)| o.0 as i64 - o.1 as i64;
    let only_first = outcomes.iter().filter(|o| o.0 && !o.1).count();
    let only_second = outcomes.iter().filter(|o| !o.0 && o.1).count();
    let difference = outcomes.iter().map(delta).sum::<i64>() as f64 / n as f64;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut draws: Vec<f64> = (0..resamples.max(1))
        .map(|_| {
            let s: i64 = (0..n)
                .map(|_| delta(&outcomes[rng.random_range(0..n)]))
                .sum();
            s as f64 / n as f64
        })
        .collect();
    draws.sort_by(f64::total_cmp);
    let at = |q: f64| draws[((q * (draws.len() - 1) as f64).round() as usize).min(draws.len() - 1)];
    Some(PairedComparison {
        num_pairs: n,
        only_first,
        only_second,
        difference,
        interval: [at(0.025), at(0.975)],
        p_value: mcnemar_exact(only_first, only_second),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_hand_computed_values() {
        // 20 of 25: centre (0.8 + 1.9208/25)/(1 + 3.8415/25) = 0.7600, half 0.1515.
        let [lo, hi] = wilson_interval(20, 25, Z95).unwrap();
        assert!(
            (lo - 0.6087).abs() < 1e-3 && (hi - 0.9114).abs() < 1e-3,
            "{lo} {hi}"
        );
        // The extremes keep a width: 0/10 → [0, 0.2775], 10/10 → [0.7225, 1].
        let [lo, hi] = wilson_interval(0, 10, Z95).unwrap();
        assert_eq!(lo, 0.0);
        assert!((hi - 0.2775).abs() < 1e-3, "{hi}");
        let [lo, hi] = wilson_interval(10, 10, Z95).unwrap();
        assert!(
            (lo - 0.7225).abs() < 1e-3 && (hi - 1.0).abs() < 1e-12,
            "{lo} {hi}"
        );
        assert!(wilson_interval(0, 0, Z95).is_none());
        // Narrower with more pairs at the same rate.
        let w = |k, n| {
            let [a, b] = wilson_interval(k, n, Z95).unwrap();
            b - a
        };
        assert!(w(80, 100) < w(8, 10));
    }

    #[test]
    fn mcnemar_exact_matches_the_binomial_tail() {
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        // b = 0, c = 5: 2·(½)^5 = 0.0625.
        assert!((mcnemar_exact(0, 5) - 0.0625).abs() < 1e-12);
        assert!((mcnemar_exact(5, 0) - 0.0625).abs() < 1e-12);
        // b = 1, c = 9: 2·(1 + 10)/1024 = 0.021484375.
        assert!((mcnemar_exact(1, 9) - 0.021_484_375).abs() < 1e-12);
        // Balanced disagreement is no evidence.
        assert_eq!(mcnemar_exact(6, 6), 1.0);
        // Large counts stay finite and tiny.
        let p = mcnemar_exact(10, 400);
        assert!(p > 0.0 && p < 1e-80, "{p}");
    }

    #[test]
    fn paired_bootstrap_brackets_the_difference() {
        // 30 pairs: both succeed on 10, only the first on 8, only the second on 2.
        let mut o = vec![(true, true); 10];
        o.extend(vec![(true, false); 8]);
        o.extend(vec![(false, true); 2]);
        o.extend(vec![(false, false); 10]);
        let c = paired_bootstrap(&o, 4000, 1).unwrap();
        assert_eq!((c.num_pairs, c.only_first, c.only_second), (30, 8, 2));
        assert!((c.difference - 0.2).abs() < 1e-12);
        assert!(
            c.interval[0] < 0.2 && 0.2 < c.interval[1],
            "{:?}",
            c.interval
        );
        assert!(
            c.interval[0] > -0.1 && c.interval[1] < 0.45,
            "{:?}",
            c.interval
        );
        assert!((c.p_value - mcnemar_exact(8, 2)).abs() < 1e-15);
        // Seeded: the same interval again.
        assert_eq!(paired_bootstrap(&o, 4000, 1).unwrap(), c);
        // Identical outcomes: a zero difference with a zero-width interval.
        let same = paired_bootstrap(&[(true, true), (false, false)], 100, 0).unwrap();
        assert_eq!((same.difference, same.interval), (0.0, [0.0, 0.0]));
        assert!(paired_bootstrap(&[], 10, 0).is_none());
    }
}
