//! The LoKITTI / LoNuScenes recipe: distance-range candidates, then the ≤ 30 % overlap filter
//! (paper §5, "Distant Point Cloud Datasets"; docs/REFERENCES.md, the row on how the
//! low-overlap lists were made).
//!
//! The published LoKITTI list (545 pairs over KITTI 08–10) is three passes over the test
//! sequences; within a pass all `t0` lie on a stride-11 lattice whose residues fit starting
//! frames 150, 200 and 250, i.e. `5·d2` for `d2` = 30, 40, 50 m, and `_40` is the first two
//! passes, `_50` all three. [`LowOverlapConfig::lokitti`] rebuilds that structure: pass k draws
//! `d ~ U[5, d2_k]` with APR's rule, starts at `5·d2_k`, steps `t0` by 11 (the same author's
//! GCL-KPConv loop), requires the APC neighbourhood (ψ = 3, α = 10 m, as every APR test list),
//! and keeps the pairs whose overlap ([`crate::OverlapConfig`]) is at most 30 %. The lower end
//! 5 m is APR's (all its ranges are `[5, d2]`); neither it nor the overlap formula can be read
//! off the published files, which is why the shipped lists (`datasets/`) remain the benchmark
//! and this recipe is for new sequences and datasets.

use serde::{Deserialize, Serialize};

use crate::{
    AprPairConfig, Dataset, Error, OverlapConfig, Pair, PairList, Result, StartFrame, Step,
    distill_apr, sequence_overlaps,
};

/// One distillation pass of the recipe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LowOverlapPass {
    /// Upper end of the distance range \[m\] (the lower end is [`LowOverlapConfig::min_distance`]).
    pub max_distance: f64,
    /// Start position of the pass \[frames\].
    pub start: usize,
}

/// The low-overlap recipe (module docs). Default: [`LowOverlapConfig::lokitti`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LowOverlapConfig {
    /// The passes, run in order; the list keeps pass order, then sequence order.
    pub passes: Vec<LowOverlapPass>,
    /// Lower end of every pass's distance range \[m\].
    pub min_distance: f64,
    /// The `t0` step after an accepted candidate \[frames\].
    pub stride: usize,
    /// Everything else of APR's rule (ψ, α, neighbourhood requirement, seed); its distance
    /// range, start and step are overridden per pass.
    pub pair: AprPairConfig,
    /// The overlap formula.
    pub overlap: OverlapConfig,
    /// Keep pairs whose overlap is at most this ratio (paper: 0.3).
    pub max_overlap: f64,
    /// Prepared scans kept per sequence while computing overlaps \[frames\].
    pub cache_capacity: usize,
}

impl LowOverlapConfig {
    /// The LoKITTI reconstruction (module docs).
    pub fn lokitti() -> Self {
        LowOverlapConfig {
            passes: [30.0, 40.0, 50.0]
                .into_iter()
                .map(|d2| LowOverlapPass {
                    max_distance: d2,
                    start: (5.0 * d2) as usize,
                })
                .collect(),
            min_distance: 5.0,
            stride: 11,
            pair: AprPairConfig::default(),
            overlap: OverlapConfig::default(),
            max_overlap: 0.3,
            cache_capacity: 256,
        }
    }

    /// The APR rule of pass `pass`.
    pub fn pass_config(&self, pass: &LowOverlapPass) -> AprPairConfig {
        AprPairConfig {
            min_distance: self.min_distance,
            max_distance: pass.max_distance,
            start: StartFrame::Position(pass.start),
            step: Step::Fixed(self.stride),
            ..self.pair.clone()
        }
    }

    /// Header comment lines recording every parameter.
    pub fn describe(&self) -> Vec<String> {
        let passes: Vec<String> = self
            .passes
            .iter()
            .map(|p| {
                format!(
                    "[{}, {}] m from frame {}",
                    self.min_distance, p.max_distance, p.start
                )
            })
            .collect();
        vec![
            format!("low-overlap passes: {}", passes.join("; ")),
            format!("per pass: {}", self.pass_config(&self.passes[0]).describe()),
            format!(
                "filter: overlap <= {} with {}",
                self.max_overlap,
                self.overlap.describe()
            ),
        ]
    }

    fn validate(&self) -> Result<()> {
        if self.passes.is_empty() {
            return Err(Error::invalid("passes", 0, "at least one pass is needed"));
        }
        if !(0.0..=1.0).contains(&self.max_overlap) {
            return Err(Error::invalid(
                "max_overlap",
                self.max_overlap,
                "must be a ratio in [0, 1]",
            ));
        }
        for p in &self.passes {
            self.pass_config(p).validate()?;
        }
        Ok(())
    }
}

impl Default for LowOverlapConfig {
    fn default() -> Self {
        LowOverlapConfig::lokitti()
    }
}

/// What [`distill_low_overlap`] produced.
#[derive(Debug, Clone, PartialEq)]
pub struct LowOverlapOutcome {
    /// The kept pairs, with provenance comments.
    pub list: PairList,
    /// Overlap of each kept pair, in list order.
    pub overlaps: Vec<f64>,
    /// Candidates per (pass, sequence): `(pass index, sequence, candidates, kept)`.
    pub counts: Vec<(usize, String, usize, usize)>,
}

impl LowOverlapOutcome {
    /// Total candidates seen.
    pub fn num_candidates(&self) -> usize {
        self.counts.iter().map(|c| c.2).sum()
    }

    /// Total pairs kept.
    pub fn num_kept(&self) -> usize {
        self.counts.iter().map(|c| c.3).sum()
    }
}

/// Runs the recipe on `sequences` of `dataset`.
///
/// `on_candidates(n)` is called once per sequence with the number of candidate pairs about to
/// be measured, `on_done()` once per measured candidate (for progress bars).
pub fn distill_low_overlap(
    dataset: &Dataset,
    sequences: &[String],
    config: &LowOverlapConfig,
    on_candidates: &dyn Fn(usize),
    on_done: &(dyn Fn() + Sync),
) -> Result<LowOverlapOutcome> {
    config.validate()?;
    // Per sequence: candidates of every pass, one overlap computation over their union.
    let mut per_pass: Vec<Vec<(Pair, f64)>> = vec![Vec::new(); config.passes.len()];
    let mut counts = Vec::new();
    for name in sequences {
        let seq = dataset.open(name)?;
        let centres = seq.lidar_centres();
        let mut candidates: Vec<(usize, usize, usize)> = Vec::new();
        for (k, pass) in config.passes.iter().enumerate() {
            for p in distill_apr(&centres, &config.pass_config(pass))? {
                candidates.push((k, p.t0, p.t1));
            }
        }
        on_candidates(candidates.len());
        let positions: Vec<(usize, usize)> = candidates.iter().map(|c| (c.1, c.2)).collect();
        let overlaps = sequence_overlaps(
            &seq,
            &positions,
            &config.overlap,
            config.cache_capacity,
            on_done,
        )?;
        let list_name = dataset.list_name(seq.name());
        for k in 0..config.passes.len() {
            let mut seen = 0;
            let mut kept = 0;
            for (c, &o) in candidates.iter().zip(&overlaps) {
                if c.0 != k {
                    continue;
                }
                seen += 1;
                if o <= config.max_overlap {
                    kept += 1;
                    per_pass[k].push((
                        Pair {
                            sequence: list_name.clone(),
                            t0: seq.frame_id(c.1),
                            t1: seq.frame_id(c.2),
                        },
                        o,
                    ));
                }
            }
            counts.push((k, seq.name().to_string(), seen, kept));
        }
        tracing::info!(sequence = %seq.name(), candidates = candidates.len(), "overlaps measured");
    }
    let mut comments = vec![
        "apr low-overlap pair list".to_string(),
        format!(
            "dataset: {} (layout {:?}, poses {})",
            dataset.root().display(),
            dataset.layout(),
            dataset.options().pose_source.name()
        ),
        format!("sequences: {}", sequences.join(" ")),
    ];
    comments.extend(config.describe());
    let (pairs, overlaps): (Vec<Pair>, Vec<f64>) = per_pass.into_iter().flatten().unzip();
    Ok(LowOverlapOutcome {
        list: PairList::new(comments, pairs),
        overlaps,
        counts,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lokitti_recipe_matches_the_published_structure() {
        let c = LowOverlapConfig::lokitti();
        let starts: Vec<usize> = c.passes.iter().map(|p| p.start).collect();
        assert_eq!(starts, [150, 200, 250]);
        // The residues mod 11 of the published passes: 7, 2, 8.
        let residues: Vec<usize> = starts.iter().map(|s| s % 11).collect();
        assert_eq!(residues, [7, 2, 8]);
        let p = c.pass_config(&c.passes[2]);
        assert_eq!((p.min_distance, p.max_distance), (5.0, 50.0));
        assert_eq!(p.step, Step::Fixed(11));
        assert!(c.validate().is_ok());
        assert!(
            LowOverlapConfig {
                max_overlap: 1.5,
                ..c.clone()
            }
            .validate()
            .is_err()
        );
        assert!(
            LowOverlapConfig {
                passes: vec![],
                ..c
            }
            .validate()
            .is_err()
        );
    }
}
