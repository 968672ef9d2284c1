//! Pair distillation: which frame pairs of a sequence form a registration benchmark.
//!
//! # APR's rule for a distance range [d1, d2] (FCGF_APR `prepare_kitty_ply`)
//!
//! With `R = ψ·α` and LiDAR centres `c_i`:
//!
//! ```text
//! curr = min(floor(5·R), N / 2)                       # frame 150 for ψ = 3, α = 10
//! rng  = ChaCha8(seed)                                # once per sequence
//! while curr < N:
//!     d = d1 + U[0,1)·(d2 − d1)                       # one draw per iteration, also failed ones
//!     j = first frame in (curr, curr + 10·R) with ‖c_j − c_curr‖ > d
//!     if none: curr += 1; continue
//!     nxt = j − 1                                     # the last frame not exceeding d
//!     if curr or nxt lacks its 2ψ non-key frames: curr += 1; continue
//!     emit (curr, nxt); curr = nxt + 1                # or curr + s with Step::Fixed(s)
//! ```
//!
//! Consequences worth knowing: the realised distance is `≤ d` and can fall below `d1` by up to
//! one frame step (the rule looks for the frame *before* the first one beyond `d`); the pairs
//! depend on ψ and α through the start, the window and the neighbourhood test, also for test
//! lists. The neighbourhood test is [`apr_aggregate::select_non_key_frames`] with the same ψ, α
//! and window.
//!
//! **Random stream.** The reference seeds numpy (`np.random.seed(0)`, MT19937) per sequence;
//! this crate draws from ChaCha8 ([`rand_chacha`]) seeded with [`AprPairConfig::seed`], so the
//! same seed gives the same list on every machine, but not numpy's list. Use the shipped lists
//! (`datasets/`) where the exact published pairs matter.
//!
//! **One deliberate deviation.** Where the frame right after `curr` is already beyond `d`
//! (`nxt == curr`), the reference would emit the pair `(curr, curr)`; this crate treats it as a
//! failed iteration (`curr += 1`). It cannot happen on KITTI (≤ 3 m per frame, d ≥ 5 m).
//!
//! # FCGF / Predator's fixed 10 m rule (FCGF `KITTINMPairDataset`)
//!
//! From frame 0: `j` = first frame in `(curr, curr + 100)` farther than 10 m; none ⇒
//! `curr += 1`; else emit `(curr, j − 1)` and continue at `j`. The distances are between the
//! camera-0 centres of the official poses; the pair `(8, 15, 58)` is removed. (The loop looks
//! as if it re-tested a stale `next` when nothing is beyond 10 m; in the code, `next_time` is
//! first reassigned to the empty `np.where` result, and `empty_array in inames` is false, so no
//! stale pair is ever emitted: there is no quirk to reproduce.)

use apr_aggregate::select_non_key_frames;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Where distillation starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StartFrame {
    /// The reference's `min(floor(5·ψ·α), N / 2)` (frame 150 for ψ = 3, α = 10).
    Reference,
    /// An explicit position.
    Position(usize),
}

/// Where the search continues after an accepted pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Step {
    /// `curr = t1 + 1` (APR, FCGF, Predator).
    AfterPartner,
    /// `curr = t0 + s`, the "constant distance between t0s" variant of the same author's
    /// GCL-KPConv/EYOC loaders (`curr += 11`), which the LoKITTI list's stride-11 t0 lattice
    /// reflects (docs/REFERENCES.md, the row on how the low-overlap lists were made).
    Fixed(usize),
}

/// APR's pair distillation for a distance range (module docs).
///
/// Defaults: APR's pre-training range [5, 20] m with ψ = 3, α = 10 m, the reference start and
/// step, seed 0 (FCGF_APR `scripts/train_apr_kitti.sh`; the pre-training range of the paper's
/// §5, "Training Strategy").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AprPairConfig {
    /// d1, the lower end of the distance range \[m\] (`--pair_min_dist`).
    pub min_distance: f64,
    /// d2, the upper end \[m\] (`--pair_max_dist`).
    pub max_distance: f64,
    /// ψ, non-key frames per side of each key frame's APC \[frames\] (`num_complement_one_side`).
    pub num_per_side: usize,
    /// α, spacing of the non-key frames \[m\] (`complement_pair_dist`).
    pub spacing: f64,
    /// Require both frames of a pair to have their 2ψ non-key frames (the reference always does,
    /// also for test lists).
    pub require_non_key_frames: bool,
    /// The search window \[frames\]; `None` = `floor(10·ψ·α)` as the reference.
    pub window_frames: Option<usize>,
    /// Where to start.
    pub start: StartFrame,
    /// How to continue after an accepted pair.
    pub step: Step,
    /// Seed of the per-sequence ChaCha8 stream of distance draws.
    pub seed: u64,
}

impl Default for AprPairConfig {
    fn default() -> Self {
        AprPairConfig {
            min_distance: 5.0,
            max_distance: 20.0,
            num_per_side: 3,
            spacing: 10.0,
            require_non_key_frames: true,
            window_frames: None,
            start: StartFrame::Reference,
            step: Step::AfterPartner,
            seed: 0,
        }
    }
}

impl AprPairConfig {
    /// The range [d1, d2] with everything else at its default.
    pub fn range(min_distance: f64, max_distance: f64) -> Self {
        AprPairConfig {
            min_distance,
            max_distance,
            ..Default::default()
        }
    }

    /// The search window \[frames\].
    pub fn window(&self) -> usize {
        self.window_frames
            .unwrap_or_else(|| apr_aggregate::reference_window(self.num_per_side, self.spacing))
    }

    /// The start position for a sequence of `num_frames` frames.
    pub fn start_position(&self, num_frames: usize) -> usize {
        match self.start {
            StartFrame::Reference => {
                let five_r = (5.0 * self.num_per_side as f64 * self.spacing).floor() as usize;
                five_r.min(num_frames / 2)
            }
            StartFrame::Position(p) => p,
        }
    }

    /// Checks every field's domain.
    pub fn validate(&self) -> Result<()> {
        let (d1, d2) = (self.min_distance, self.max_distance);
        if !(d1.is_finite() && d1 >= 0.0) {
            return Err(Error::invalid(
                "min_distance",
                d1,
                "must be a finite non-negative distance [m]",
            ));
        }
        if !(d2.is_finite() && d2 >= d1) {
            return Err(Error::invalid(
                "max_distance",
                d2,
                "must be finite and at least min_distance [m]",
            ));
        }
        if self.num_per_side == 0 {
            return Err(Error::invalid("num_per_side", 0, "must be at least 1"));
        }
        if !(self.spacing.is_finite() && self.spacing > 0.0) {
            return Err(Error::invalid(
                "spacing",
                self.spacing,
                "must be a positive finite distance [m]",
            ));
        }
        if self.window() < 2 {
            return Err(Error::invalid(
                "window_frames",
                self.window(),
                "the search window must hold at least two frames",
            ));
        }
        if self.step == Step::Fixed(0) {
            return Err(Error::invalid("step", 0, "a fixed step must be at least 1"));
        }
        Ok(())
    }

    /// One line recording every parameter, for pair-list headers.
    pub fn describe(&self) -> String {
        format!(
            "apr d1={} d2={} psi={} alpha={} require_non_key_frames={} window={} start={} step={} \
             seed={} rng=chacha8",
            self.min_distance,
            self.max_distance,
            self.num_per_side,
            self.spacing,
            self.require_non_key_frames,
            self.window(),
            match self.start {
                StartFrame::Reference => "reference".to_string(),
                StartFrame::Position(p) => p.to_string(),
            },
            match self.step {
                Step::AfterPartner => "after_partner".to_string(),
                Step::Fixed(s) => format!("fixed:{s}"),
            },
            self.seed
        )
    }
}

/// A distilled pair, by positions in the sequence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistilledPair {
    /// Position of the first frame (the source).
    pub t0: usize,
    /// Position of the partner (the target), `t1 > t0`.
    pub t1: usize,
    /// The drawn distance d of the iteration that produced the pair \[m\] (10 for the fixed rule).
    pub target_distance: f64,
    /// The LiDAR-centre distance of the pair \[m\].
    pub distance: f64,
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    apr_aggregate::centre_distance(a, b)
}

/// APR's distillation over the centres of one sequence (module docs).
pub fn distill_apr(centres: &[[f64; 3]], config: &AprPairConfig) -> Result<Vec<DistilledPair>> {
    config.validate()?;
    let n = centres.len();
    let window = config.window();
    let (psi, alpha) = (config.num_per_side, config.spacing);
    // Neighbourhood completeness per position, computed on demand (each position is asked at
    // most a few times).
    let mut complete: Vec<Option<bool>> = vec![None; n];
    let mut has_nk = |i: usize| -> bool {
        *complete[i]
            .get_or_insert_with(|| select_non_key_frames(centres, i, psi, alpha, window).is_some())
    };
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut pairs = Vec::new();
    let mut curr = config.start_position(n);
    while curr < n {
        let u: f64 = rng.random();
        let d = config.min_distance + u * (config.max_distance - config.min_distance);
        let hi = curr.saturating_add(window).min(n);
        let c0 = &centres[curr];
        let Some(j) = (curr + 1..hi).find(|&j| dist(&centres[j], c0) > d) else {
            curr += 1;
            continue;
        };
        let nxt = j - 1;
        if nxt == curr {
            curr += 1;
            continue;
        }
        if config.require_non_key_frames && !(has_nk(curr) && has_nk(nxt)) {
            curr += 1;
            continue;
        }
        pairs.push(DistilledPair {
            t0: curr,
            t1: nxt,
            target_distance: d,
            distance: dist(&centres[nxt], c0),
        });
        curr = match config.step {
            Step::AfterPartner => nxt + 1,
            Step::Fixed(s) => curr + s,
        };
    }
    Ok(pairs)
}

/// FCGF / Predator's fixed-distance rule (module docs).
///
/// Defaults: 10 m, a 100-frame window, start at frame 0 (`KITTINMPairDataset.MIN_DIST = 10`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FixedDistanceConfig {
    /// The distance the partner must not exceed \[m\].
    pub distance: f64,
    /// The search window \[frames\].
    pub window_frames: usize,
    /// The start position.
    pub start: usize,
}

impl Default for FixedDistanceConfig {
    fn default() -> Self {
        FixedDistanceConfig {
            distance: 10.0,
            window_frames: 100,
            start: 0,
        }
    }
}

impl FixedDistanceConfig {
    /// One line recording every parameter, for pair-list headers.
    pub fn describe(&self) -> String {
        format!(
            "fixed distance={} window={} start={}",
            self.distance, self.window_frames, self.start
        )
    }
}

/// Pairs FCGF and Predator remove from KITTI (`(sequence, t0, t1)`, "pair (8, 15, 58) is wrong").
pub const FCGF_EXCLUDED_PAIRS: [(u32, u64, u64); 1] = [(8, 15, 58)];

/// The fixed-distance rule over the centres of one sequence (module docs). The exclusion list
/// is applied by the caller, who knows the sequence's name ([`FCGF_EXCLUDED_PAIRS`]).
pub fn distill_fixed(
    centres: &[[f64; 3]],
    config: &FixedDistanceConfig,
) -> Result<Vec<DistilledPair>> {
    if !(config.distance.is_finite() && config.distance > 0.0) {
        return Err(Error::invalid(
            "distance",
            config.distance,
            "must be a positive finite distance [m]",
        ));
    }
    if config.window_frames < 2 {
        return Err(Error::invalid(
            "window_frames",
            config.window_frames,
            "must be at least 2",
        ));
    }
    let n = centres.len();
    let mut pairs = Vec::new();
    let mut curr = config.start;
    while curr < n {
        let hi = curr.saturating_add(config.window_frames).min(n);
        let c0 = &centres[curr];
        match (curr + 1..hi).find(|&j| dist(&centres[j], c0) > config.distance) {
            Some(j) if j - 1 > curr => {
                let nxt = j - 1;
                pairs.push(DistilledPair {
                    t0: curr,
                    t1: nxt,
                    target_distance: config.distance,
                    distance: dist(&centres[nxt], c0),
                });
                curr = nxt + 1;
            }
            _ => curr += 1,
        }
    }
    Ok(pairs)
}

/// Which centres the fixed-distance rule measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CentreSource {
    /// LiDAR centres (translations of the LiDAR poses).
    Lidar,
    /// Camera-0 centres of the KITTI pose file, as FCGF/Predator (with the odometry pose source).
    Camera,
}

/// A distillation rule for whole sequences.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum PairRule {
    /// APR's rule for a distance range.
    Apr(AprPairConfig),
    /// FCGF/Predator's fixed-distance rule, with the centres it measures and whether
    /// [`FCGF_EXCLUDED_PAIRS`] are removed.
    Fixed {
        /// The rule's parameters.
        config: FixedDistanceConfig,
        /// Which centres are measured.
        centres: CentreSource,
        /// Remove the pairs FCGF/Predator drop.
        exclude_fcgf_pairs: bool,
    },
}

impl PairRule {
    /// One line recording every parameter.
    pub fn describe(&self) -> String {
        match self {
            PairRule::Apr(c) => c.describe(),
            PairRule::Fixed {
                config,
                centres,
                exclude_fcgf_pairs,
            } => format!(
                "{} centres={centres:?} exclude_fcgf_pairs={exclude_fcgf_pairs}",
                config.describe()
            ),
        }
    }
}

/// Distils one opened sequence: the pairs as frame ids (list names from `dataset`) and the
/// position-level details.
pub fn distill_sequence(
    dataset: &crate::Dataset,
    sequence: &crate::Sequence,
    rule: &PairRule,
) -> Result<Vec<(crate::Pair, DistilledPair)>> {
    let list_name = dataset.list_name(sequence.name());
    let pairs = match rule {
        PairRule::Apr(c) => distill_apr(&sequence.lidar_centres(), c)?,
        PairRule::Fixed {
            config,
            centres,
            exclude_fcgf_pairs,
        } => {
            let c = match centres {
                CentreSource::Lidar => sequence.lidar_centres(),
                CentreSource::Camera => sequence.camera_centres().ok_or(Error::invalid(
                    "centres",
                    "camera",
                    "this sequence has no camera poses (only KITTI layouts do)",
                ))?,
            };
            let mut p = distill_fixed(&c, config)?;
            if *exclude_fcgf_pairs {
                let seq_num: Option<u32> = sequence.name().parse().ok();
                p.retain(|d| {
                    !FCGF_EXCLUDED_PAIRS.iter().any(|&(s, t0, t1)| {
                        Some(s) == seq_num
                            && sequence.frame_id(d.t0) == t0
                            && sequence.frame_id(d.t1) == t1
                    })
                });
            }
            p
        }
    };
    Ok(pairs
        .into_iter()
        .map(|d| {
            (
                crate::Pair {
                    sequence: list_name.clone(),
                    t0: sequence.frame_id(d.t0),
                    t1: sequence.frame_id(d.t1),
                },
                d,
            )
        })
        .collect())
}

/// Distils `sequences` of `dataset` into one pair list whose header records the dataset, the
/// sequences and the rule.
pub fn distill_dataset(
    dataset: &crate::Dataset,
    sequences: &[String],
    rule: &PairRule,
) -> Result<crate::PairList> {
    let mut pairs = Vec::new();
    for name in sequences {
        let seq = dataset.open(name)?;
        let got = distill_sequence(dataset, &seq, rule)?;
        tracing::info!(sequence = %seq.name(), num_pairs = got.len(), "distilled");
        pairs.extend(got.into_iter().map(|(p, _)| p));
    }
    let comments = vec![
        "apr pair list".to_string(),
        format!(
            "dataset: {} (layout {:?}, poses {})",
            dataset.root().display(),
            dataset.layout(),
            dataset.options().pose_source.name()
        ),
        format!("sequences: {}", sequences.join(" ")),
        format!("rule: {}", rule.describe()),
    ];
    Ok(crate::PairList::new(comments, pairs))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(n: usize, step: f64) -> Vec<[f64; 3]> {
        (0..n).map(|i| [i as f64 * step, 0.0, 0.0]).collect()
    }

    #[test]
    fn every_pair_obeys_the_rule() {
        let c = line(2000, 0.8);
        let cfg = AprPairConfig::range(5.0, 20.0);
        let pairs = distill_apr(&c, &cfg).unwrap();
        assert!(pairs.len() > 50);
        assert_eq!(pairs[0].t0, 150);
        for p in &pairs {
            assert!(p.distance <= p.target_distance);
            // The next frame is beyond the drawn distance.
            assert!(dist(&c[p.t1 + 1], &c[p.t0]) > p.target_distance);
            assert!((5.0..20.0).contains(&p.target_distance));
        }
        for w in pairs.windows(2) {
            assert_eq!(
                w[1].t0,
                w[0].t1 + 1,
                "reference step: next search at t1 + 1"
            );
        }
        // Both ends have complete neighbourhoods: ψα = 30 m = 37.5 frames from either end.
        assert!(pairs.iter().all(|p| p.t0 >= 38 && p.t1 + 38 < 2000));
    }

    #[test]
    fn same_seed_same_list_other_seed_other_list() {
        let c = line(1500, 0.9);
        let cfg = AprPairConfig::range(5.0, 40.0);
        let a = distill_apr(&c, &cfg).unwrap();
        assert_eq!(a, distill_apr(&c, &cfg).unwrap());
        let b = distill_apr(&c, &AprPairConfig { seed: 1, ..cfg }).unwrap();
        assert_ne!(a, b);
    }

    #[test]
    fn fixed_step_keeps_a_lattice_and_start_is_configurable() {
        let c = line(1000, 1.0);
        let cfg = AprPairConfig {
            step: Step::Fixed(11),
            start: StartFrame::Position(200),
            ..AprPairConfig::range(10.0, 50.0)
        };
        let pairs = distill_apr(&c, &cfg).unwrap();
        // Until the end of the sequence breaks an iteration (curr += 1), t0 walks the lattice
        // 200 + 11·k: every curr ≤ 918 has a partner ≤ 968 with 30 m of frames beyond it.
        assert!(pairs.len() > 60);
        for (k, p) in pairs.iter().take(60).enumerate() {
            assert_eq!(p.t0, 200 + 11 * k);
        }
        // The reference start is min(5ψα, N/2).
        assert_eq!(AprPairConfig::default().start_position(200), 100);
        assert_eq!(AprPairConfig::default().start_position(4000), 150);
    }

    #[test]
    fn short_sequences_and_bad_configs() {
        // Too short for any neighbourhood of ψ = 3, α = 10.
        let c = line(40, 1.0);
        assert!(
            distill_apr(&c, &AprPairConfig::default())
                .unwrap()
                .is_empty()
        );
        // Without the neighbourhood test the same sequence has pairs.
        let cfg = AprPairConfig {
            require_non_key_frames: false,
            ..Default::default()
        };
        assert!(!distill_apr(&c, &cfg).unwrap().is_empty());
        assert!(
            distill_apr(&[], &AprPairConfig::default())
                .unwrap()
                .is_empty()
        );
        for bad in [
            AprPairConfig::range(10.0, 5.0),
            AprPairConfig::range(-1.0, 5.0),
            AprPairConfig {
                step: Step::Fixed(0),
                ..Default::default()
            },
            AprPairConfig {
                spacing: 0.0,
                ..Default::default()
            },
        ] {
            assert!(distill_apr(&c, &bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn a_jump_past_d_is_not_a_self_pair() {
        // Frames 10 m apart, d ∈ [5, 6]: the frame after curr is already beyond d.
        let c = line(100, 10.0);
        let cfg = AprPairConfig {
            require_non_key_frames: false,
            ..AprPairConfig::range(5.0, 6.0)
        };
        assert!(distill_apr(&c, &cfg).unwrap().is_empty());
        assert!(
            distill_fixed(
                &c,
                &FixedDistanceConfig {
                    distance: 5.0,
                    ..Default::default()
                }
            )
            .unwrap()
            .is_empty()
        );
    }

    #[test]
    fn fixed_rule_is_fcgfs() {
        let c = line(100, 1.0);
        let pairs = distill_fixed(&c, &FixedDistanceConfig::default()).unwrap();
        // 0 → 10 (11 is the first beyond 10 m), then 11 → 21, …
        assert_eq!((pairs[0].t0, pairs[0].t1), (0, 10));
        assert_eq!((pairs[1].t0, pairs[1].t1), (11, 21));
        assert!(pairs.iter().all(|p| p.distance <= 10.0));
        // The last start with a frame beyond 10 m in the data.
        assert_eq!(pairs.last().unwrap().t1, 98);
    }
}
