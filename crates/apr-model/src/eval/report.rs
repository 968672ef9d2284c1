//! Aggregation and rendering of evaluation records: Table 1 (RRE, RTE, RR under each
//! criterion) and Table 3 (RR per distance bin) of the paper, per-pair CSV, JSON and Markdown,
//! and the parsers that read them back.
//!
//! Conventions (apr-register's `metrics` module):
//! * RR = successes / **all** pairs of the list, failures of any kind included;
//! * RRE and RTE in the tables are means over the pairs the criterion accepts (the paper's
//!   tables); RTE is shown in cm, as the paper;
//! * Table 3 bins a pair by its ground-truth distance `‖t_gt‖` into the first bin with
//!   `d1 ≤ d ≤ d2`; pairs in no bin (or whose ground truth failed) are counted in an `other`
//!   column, shown only when there are any.

use std::fmt::Write as _;

use apr_register::{RecallSummary, SuccessCriterion, median, recall};
use serde::{Deserialize, Serialize};

use super::stats::{PairedComparison, Z95, paired_bootstrap, wilson_interval};
use super::{EvalConfig, PairRecord, PairStatus};
use crate::{Error, Result};

/// The paper's three criteria.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NamedCriterion {
    /// 5°, 2 m.
    Loose,
    /// 1.5°, 0.6 m.
    Normal,
    /// 0.5°, 0.3 m.
    Strict,
}

impl NamedCriterion {
    /// All three, loosest first.
    pub const ALL: [NamedCriterion; 3] = [
        NamedCriterion::Loose,
        NamedCriterion::Normal,
        NamedCriterion::Strict,
    ];

    /// The thresholds.
    pub fn criterion(self) -> SuccessCriterion {
        match self {
            NamedCriterion::Loose => SuccessCriterion::LOOSE,
            NamedCriterion::Normal => SuccessCriterion::NORMAL,
            NamedCriterion::Strict => SuccessCriterion::STRICT,
        }
    }

    /// `loose`, `normal` or `strict`.
    pub fn name(self) -> &'static str {
        match self {
            NamedCriterion::Loose => "loose",
            NamedCriterion::Normal => "normal",
            NamedCriterion::Strict => "strict",
        }
    }

    /// `Loose (5°, 2 m)` etc.
    pub fn label(self) -> String {
        let c = self.criterion();
        let mut name = self.name().to_string();
        name[..1].make_ascii_uppercase();
        format!("{name} ({}°, {} m)", c.max_rre_deg, c.max_rte_m)
    }
}

/// One criterion's row part of Table 1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriterionSummary {
    /// Which criterion.
    pub criterion: NamedCriterion,
    /// Recall and mean errors (failures count as infinite errors).
    pub summary: RecallSummary,
}

/// One cell of Table 3.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BinSummary {
    /// Lower edge \[m\].
    pub min_m: f64,
    /// Upper edge \[m\].
    pub max_m: f64,
    /// Pairs in the bin.
    pub num_pairs: usize,
    /// Of those, accepted by the bin criterion.
    pub num_successful: usize,
    /// `num_successful / num_pairs` [0–1]; `None` for an empty bin.
    pub recall: Option<f64>,
}

/// Everything the tables show of one method.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodSummary {
    /// The method.
    pub method: String,
    /// Pairs evaluated (the denominator of every recall).
    pub num_pairs: usize,
    /// Pairs with an estimate.
    pub num_registered: usize,
    /// Pairs whose ground truth or frames failed to load.
    pub num_load_failed: usize,
    /// Pairs whose descriptors failed.
    pub num_features_failed: usize,
    /// Pairs for which matching or the estimator failed.
    pub num_registration_failed: usize,
    /// Table 1: loose, normal, strict.
    pub criteria: Vec<CriterionSummary>,
    /// Table 3, one entry per configured bin.
    pub bins: Vec<BinSummary>,
    /// Pairs in no bin (outside every bin, or without a ground truth).
    pub num_unbinned: usize,
    /// Of those, accepted by the bin criterion.
    pub num_unbinned_successful: usize,
    /// Mean wall time of one frame's descriptors, over the frames computed \[s\].
    pub mean_features_s: Option<f64>,
    /// Mean wall time of matching + the estimator (+ ICP), over the pairs that reached it
    /// \[s\].
    pub mean_registration_s: Option<f64>,
    /// Mean fraction of correct putative correspondences (within the estimator's inlier
    /// threshold under the ground truth: RANSAC's 0.3 m or 0.6 m, the graph's 0.6 m), over the
    /// pairs that reached matching.
    pub mean_truth_inlier_ratio: Option<f64>,
    /// Median wall time of one frame's descriptors, over the frames computed \[s\].
    pub median_features_s: Option<f64>,
    /// Median wall time of feature matching per pair, over the pairs that registered \[s\].
    pub median_matching_s: Option<f64>,
    /// Median wall time of the global estimator (RANSAC or the graph) per pair, over the
    /// pairs that registered \[s\].
    pub median_ransac_s: Option<f64>,
    /// Median wall time of ICP per pair, over the pairs that ran it \[s\].
    pub median_icp_s: Option<f64>,
}

impl MethodSummary {
    /// The summary under `criterion`.
    pub fn under(&self, criterion: NamedCriterion) -> Option<&RecallSummary> {
        self.criteria
            .iter()
            .find(|c| c.criterion == criterion)
            .map(|c| &c.summary)
    }
}

/// The whole evaluation: settings, per-method summaries, every record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalReport {
    /// The settings it ran with.
    pub config: EvalConfig,
    /// One summary per method, in evaluation order.
    pub methods: Vec<MethodSummary>,
    /// Every (pair, method) record, pair-major.
    pub records: Vec<PairRecord>,
    /// Pairs the evaluation was asked for; more than the records cover when it was stopped
    /// before the end ([`EvalReport::is_partial`]).
    #[serde(default)]
    pub num_pairs_listed: usize,
}

impl EvalReport {
    /// Pairs with records.
    pub fn num_pairs_done(&self) -> usize {
        self.records.len() / self.methods.len().max(1)
    }

    /// Whether the evaluation stopped before its last pair.
    pub fn is_partial(&self) -> bool {
        self.num_pairs_done() < self.num_pairs_listed
    }
}

fn bin_of(bins: &[[f64; 2]], d: Option<f64>) -> Option<usize> {
    let d = d?;
    bins.iter().position(|b| b[0] <= d && d <= b[1])
}

/// Aggregates `records` into the tables; `methods` gives the row order (methods without
/// records get empty rows).
pub fn summarize(records: Vec<PairRecord>, methods: &[String], cfg: &EvalConfig) -> EvalReport {
    let bin_criterion = cfg.bin_criterion.criterion();
    let summaries = methods
        .iter()
        .map(|name| {
            let mine: Vec<&PairRecord> = records.iter().filter(|r| &r.method == name).collect();
            let errors: Vec<_> = mine.iter().map(|r| r.pose_error()).collect();
            let count = |s: PairStatus| mine.iter().filter(|r| r.status == s).count();
            let mut bins: Vec<BinSummary> = cfg
                .bins
                .iter()
                .map(|b| BinSummary {
                    min_m: b[0],
                    max_m: b[1],
                    num_pairs: 0,
                    num_successful: 0,
                    recall: None,
                })
                .collect();
            let (mut unbinned, mut unbinned_ok) = (0, 0);
            for r in &mine {
                let ok = r.accepted(&bin_criterion) as usize;
                match bin_of(&cfg.bins, r.distance_m) {
                    Some(b) => {
                        bins[b].num_pairs += 1;
                        bins[b].num_successful += ok;
                    }
                    None => {
                        unbinned += 1;
                        unbinned_ok += ok;
                    }
                }
            }
            for b in &mut bins {
                b.recall = (b.num_pairs > 0).then(|| b.num_successful as f64 / b.num_pairs as f64);
            }
            let mean =
                |v: Vec<f64>| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
            let feature_time: f64 = mine.iter().map(|r| r.features_s).sum();
            let frames_computed: usize = mine.iter().map(|r| r.frames_described).sum();
            MethodSummary {
                method: name.clone(),
                num_pairs: mine.len(),
                num_registered: count(PairStatus::Registered),
                num_load_failed: count(PairStatus::LoadFailed),
                num_features_failed: count(PairStatus::FeaturesFailed),
                num_registration_failed: count(PairStatus::RegistrationFailed),
                criteria: NamedCriterion::ALL
                    .iter()
                    .map(|c| CriterionSummary {
                        criterion: *c,
                        summary: recall(&errors, &c.criterion()),
                    })
                    .collect(),
                bins,
                num_unbinned: unbinned,
                num_unbinned_successful: unbinned_ok,
                mean_features_s: (frames_computed > 0)
                    .then(|| feature_time / frames_computed as f64),
                mean_registration_s: mean(
                    mine.iter()
                        .filter(|r| {
                            matches!(
                                r.status,
                                PairStatus::Registered | PairStatus::RegistrationFailed
                            )
                        })
                        .map(|r| r.registration_s)
                        .collect(),
                ),
                mean_truth_inlier_ratio: mean(
                    mine.iter().filter_map(|r| r.truth_inlier_ratio).collect(),
                ),
                median_features_s: median(
                    mine.iter()
                        .filter(|r| r.frames_described > 0)
                        .map(|r| r.features_s / r.frames_described as f64)
                        .collect(),
                ),
                median_matching_s: median(mine.iter().filter_map(|r| r.matching_s).collect()),
                median_ransac_s: median(mine.iter().filter_map(|r| r.ransac_s).collect()),
                median_icp_s: median(mine.iter().filter_map(|r| r.icp_s).collect()),
            }
        })
        .collect();
    let num_pairs_listed = records.len() / methods.len().max(1);
    EvalReport {
        config: cfg.clone(),
        methods: summaries,
        records,
        num_pairs_listed,
    }
}

fn fmt_opt(v: Option<f64>, scale: f64, digits: usize) -> String {
    match v {
        Some(x) => format!("{:.*}", digits, x * scale),
        None => "–".to_string(),
    }
}

fn bin_label(min_m: f64, max_m: f64) -> String {
    format!("[{min_m}, {max_m}]")
}

impl EvalReport {
    /// The summary of `method`.
    pub fn method(&self, method: &str) -> Option<&MethodSummary> {
        self.methods.iter().find(|m| m.method == method)
    }

    /// Table 1 in Markdown: per method, mean RRE [°], mean RTE \[cm\] over the accepted pairs
    /// and RR [%] under each criterion, then the number of pairs and of failures.
    pub fn table1_markdown(&self) -> String {
        let mut s = String::from("| Method |");
        for c in NamedCriterion::ALL {
            let n = c.name();
            let _ = write!(s, " {n} RRE (°) | {n} RTE (cm) | {n} RR (%) |");
        }
        s.push_str(" Pairs | Failed |\n|---|");
        for _ in 0..9 {
            s.push_str("---:|");
        }
        s.push_str("---:|---:|\n");
        for m in &self.methods {
            let _ = write!(s, "| {} |", m.method);
            for c in NamedCriterion::ALL {
                let r = m.under(c);
                let _ = write!(
                    s,
                    " {} | {} | {} |",
                    fmt_opt(r.and_then(|r| r.mean_rre_deg_successful), 1.0, 2),
                    fmt_opt(r.and_then(|r| r.mean_rte_m_successful), 100.0, 1),
                    fmt_opt(r.map(|r| r.recall), 100.0, 1)
                );
            }
            let _ = writeln!(s, " {} | {} |", m.num_pairs, m.num_pairs - m.num_registered);
        }
        s
    }

    /// Table 3 in Markdown: RR [%] under the bin criterion per distance bin, each cell
    /// `RR [lo, hi] (successes/pairs)` with the 95 % Wilson interval.
    pub fn table3_markdown(&self) -> String {
        let show_other = self.methods.iter().any(|m| m.num_unbinned > 0);
        let mut s = String::from("| Method |");
        for b in &self.config.bins {
            let _ = write!(s, " {} |", bin_label(b[0], b[1]));
        }
        if show_other {
            s.push_str(" other |");
        }
        s.push_str("\n|---|");
        for _ in 0..self.config.bins.len() + show_other as usize {
            s.push_str("---:|");
        }
        s.push('\n');
        let cell = |ok: usize, n: usize| match wilson_interval(ok, n, Z95) {
            None => "– (0/0)".to_string(),
            Some([lo, hi]) => format!(
                "{:.1} [{:.0}, {:.0}] ({ok}/{n})",
                100.0 * ok as f64 / n as f64,
                100.0 * lo,
                100.0 * hi
            ),
        };
        for m in &self.methods {
            let _ = write!(s, "| {} |", m.method);
            for b in &m.bins {
                let _ = write!(s, " {} |", cell(b.num_successful, b.num_pairs));
            }
            if show_other {
                let _ = write!(s, " {} |", cell(m.num_unbinned_successful, m.num_unbinned));
            }
            s.push('\n');
        }
        s
    }

    /// The paired comparison of methods `first` and `second` on the pairs both were evaluated
    /// on whose distance lies in `range` (\[m\], inclusive; `None`: every pair), under the bin
    /// criterion: see [`paired_bootstrap`] (10 000 resamples, seed 0). `None` when no pair is
    /// shared.
    pub fn paired(
        &self,
        first: &str,
        second: &str,
        range: Option<[f64; 2]>,
    ) -> Option<PairedComparison> {
        let criterion = self.config.bin_criterion.criterion();
        let key = |r: &PairRecord| (r.sequence.clone(), r.t0, r.t1);
        let seconds: std::collections::HashMap<_, bool> = self
            .records
            .iter()
            .filter(|r| r.method == second)
            .map(|r| (key(r), r.accepted(&criterion)))
            .collect();
        let outcomes: Vec<(bool, bool)> = self
            .records
            .iter()
            .filter(|r| r.method == first)
            .filter(|r| {
                range.is_none_or(|[lo, hi]| r.distance_m.is_some_and(|d| lo <= d && d <= hi))
            })
            .filter_map(|r| seconds.get(&key(r)).map(|&b| (r.accepted(&criterion), b)))
            .collect();
        paired_bootstrap(&outcomes, 10_000, 0)
    }

    /// Paired comparisons in Markdown: one row per two methods (`A − B`, in evaluation order),
    /// one column per bin, per [`EvalConfig::comparison_ranges`] and for all pairs; each cell
    /// the RR difference in points, its 95 % paired-bootstrap interval, the pairs only A / only
    /// B registered and McNemar's exact p-value.
    pub fn paired_markdown(&self) -> String {
        let mut columns: Vec<(String, Option<[f64; 2]>)> = self
            .config
            .bins
            .iter()
            .chain(&self.config.comparison_ranges)
            .map(|b| (bin_label(b[0], b[1]), Some(*b)))
            .collect();
        columns.push(("all".to_string(), None));
        let mut s = String::from("| A − B |");
        for (label, _) in &columns {
            let _ = write!(s, " {label} |");
        }
        s.push_str("\n|---|");
        for _ in &columns {
            s.push_str("---:|");
        }
        s.push('\n');
        for (i, a) in self.methods.iter().enumerate() {
            for b in &self.methods[i + 1..] {
                let _ = write!(s, "| {} − {} |", a.method, b.method);
                for (_, range) in &columns {
                    let cell = match self.paired(&a.method, &b.method, *range) {
                        None => "–".to_string(),
                        Some(c) => format!(
                            "{:+.1} [{:+.0}, {:+.0}] ({}/{}, p {:.2})",
                            100.0 * c.difference,
                            100.0 * c.interval[0],
                            100.0 * c.interval[1],
                            c.only_first,
                            c.only_second,
                            c.p_value
                        ),
                    };
                    let _ = write!(s, " {cell} |");
                }
                s.push('\n');
            }
        }
        s
    }

    /// The failure and timing table in Markdown.
    pub fn failures_markdown(&self) -> String {
        let mut s = String::from(
            "| Method | Registered | Load failed | Descriptors failed | Estimator failed | \
             Correct matches (%) | Descriptors per frame (s) | Registration per pair (s) |\n\
             |---|---:|---:|---:|---:|---:|---:|---:|\n",
        );
        for m in &self.methods {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} |",
                m.method,
                m.num_registered,
                m.num_load_failed,
                m.num_features_failed,
                m.num_registration_failed,
                fmt_opt(m.mean_truth_inlier_ratio, 100.0, 1),
                fmt_opt(m.mean_features_s, 1.0, 2),
                fmt_opt(m.mean_registration_s, 1.0, 2)
            );
        }
        s
    }

    /// Median time per pair of each stage in Markdown: descriptors (two frames: twice the
    /// per-frame median), matching, RANSAC, ICP and their sum, in milliseconds.
    pub fn timing_markdown(&self) -> String {
        let mut s = String::from(
            "| Method | Descriptors, 2 frames (ms) | Matching (ms) | Estimator (ms) | ICP (ms) | \
             Total (ms) |\n|---|---:|---:|---:|---:|---:|\n",
        );
        for m in &self.methods {
            let features = m.median_features_s.map(|f| 2.0 * f);
            let parts = [features, m.median_matching_s, m.median_ransac_s];
            let total = parts
                .iter()
                .try_fold(0.0, |acc, p| p.map(|v| acc + v))
                .map(|t| t + m.median_icp_s.unwrap_or(0.0));
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} |",
                m.method,
                fmt_opt(features, 1e3, 0),
                fmt_opt(m.median_matching_s, 1e3, 0),
                fmt_opt(m.median_ransac_s, 1e3, 0),
                fmt_opt(m.median_icp_s, 1e3, 0),
                fmt_opt(total, 1e3, 0),
            );
        }
        s
    }

    /// The whole report: `title`, the caller's `preamble` lines (command, data), the settings,
    /// Table 1, Table 3, the failure table and the per-stage timing table.
    pub fn to_markdown(&self, title: &str, preamble: &[String]) -> String {
        let mut s = format!("# {title}\n\n");
        if self.is_partial() {
            let _ = writeln!(
                s,
                "**Partial: {} of the {} pairs were evaluated** (the run was stopped; `--resume` \
                 continues it). Every table covers those pairs only.\n",
                self.num_pairs_done(),
                self.num_pairs_listed
            );
        }
        for line in preamble {
            let _ = writeln!(s, "{line}  ");
        }
        let describe_graph = |g: &apr_register::GraphConfig| {
            format!(
                "{} m inliers, {} m compatibility, at most {} correspondences, seeds {} of them \
                 (NMS {} m), consensus {} then {}, {} scoring, mutual filter {}",
                g.inlier_threshold,
                g.compatibility_threshold,
                g.max_correspondences,
                g.seed_ratio,
                g.nms_radius,
                g.k1,
                g.k2,
                match g.scoring {
                    apr_register::GraphScoring::Truncated => "truncated",
                    apr_register::GraphScoring::Count => "count",
                },
                if g.mutual_filter { "on" } else { "off" },
            )
        };
        let describe = |r: &apr_register::RansacConfig| {
            format!(
                "{} m, n = {}, EdgeLength {}, Distance {}, mutual filter {}, at most {} \
                 iterations ({})",
                r.max_correspondence_distance,
                r.ransac_n,
                r.edge_length_similarity
                    .map_or("off".to_string(), |v| v.to_string()),
                r.distance_threshold
                    .map_or("off".to_string(), |v| format!("{v} m")),
                if r.mutual_filter { "on" } else { "off" },
                r.max_iterations,
                match r.criteria {
                    apr_register::RansacCriteria::Confidence { confidence } =>
                        format!("stop at confidence {confidence}"),
                    apr_register::RansacCriteria::MaxValidation { max_validation } =>
                        format!("stop after {max_validation} validated hypotheses"),
                }
            )
        };
        let _ = write!(
            s,
            "\nSettings: estimators {}; RANSAC {}; FPFH's RANSAC {}; Predator's RANSAC {}; graph {}; \
             FPFH's graph {}; \
             {}; ICP {}; heading search {}{}. RR counts every pair of the list: a pair that fails \
             to load, describe or register is a failure, never dropped.\n\n",
            self.config
                .estimators
                .iter()
                .map(|k| k.name())
                .collect::<Vec<_>>()
                .join(", "),
            describe(&self.config.ransac),
            self.config
                .fpfh_ransac
                .as_ref()
                .map_or("the same".to_string(), describe),
            self.config
                .predator_ransac
                .as_ref()
                .map_or("the same".to_string(), describe),
            describe_graph(&self.config.graph),
            self.config
                .fpfh_graph
                .as_ref()
                .map_or("the same".to_string(), describe_graph),
            match self.config.sample_points {
                None => "every voxel matched".to_string(),
                Some(n) => format!("{n} random voxels per cloud matched"),
            },
            if self.config.icp.is_some() {
                "on"
            } else {
                "off"
            },
            self.config
                .heading_search
                .map_or("off".to_string(), |h| format!(
                    "{} headings for the learned methods, probes of {} hypotheses on {} voxels per \
                 side (their time is in the descriptor and registration columns)",
                    h.num_headings, h.probe_iterations, h.probe_points
                )),
            self.config
                .source_keep_fraction
                .map_or(String::new(), |f| format!(
                    "; every source scan thinned to {f} of its points (seeded, uniform), the \
                     target left whole"
                )),
        );
        let _ = write!(
            s,
            "## Table 1: registration under three criteria\n\nMean RRE and RTE over the pairs \
             each criterion accepts; RR over all pairs.\n\n{}\n",
            self.table1_markdown()
        );
        let _ = write!(
            s,
            "## Table 3: RR (%) per distance bin, {} criterion\n\nCells: RR [95 % Wilson \
             interval] (successes/pairs); a pair belongs to the first bin with d1 <= ‖t_gt‖ <= \
             d2.\n\n{}\n",
            self.config.bin_criterion.label(),
            self.table3_markdown()
        );
        if self.methods.len() > 1 {
            let _ = write!(
                s,
                "## Paired comparisons, {} criterion\n\nOn the pairs both methods were \
                 evaluated on: RR(A) − RR(B) in points, its 95 % paired-bootstrap interval over \
                 pairs, (pairs only A registered / only B registered, McNemar's exact two-sided \
                 p-value).\n\n{}\n",
                self.config.bin_criterion.label(),
                self.paired_markdown()
            );
        }
        let _ = write!(s, "## Failures and timing\n\n{}", self.failures_markdown());
        let _ = write!(
            s,
            "\n## Time per pair and stage (medians)\n\nDescriptors: voxelization and the \
             method's features of both key frames (twice the per-frame median); matching: \
             nearest neighbours in feature space; RANSAC; ICP when enabled. Wall time on the \
             evaluation's threads.\n\n{}",
            self.timing_markdown()
        );
        s
    }

    /// The report as pretty JSON (settings, summaries, records).
    pub fn to_json(&self) -> Result<String> {
        serde_json::to_string_pretty(self)
            .map_err(|e| Error::config("report", "json", e.to_string()))
    }

    /// Parses [`EvalReport::to_json`].
    pub fn from_json(text: &str) -> Result<EvalReport> {
        serde_json::from_str(text).map_err(|e| Error::config("report", "json", e.to_string()))
    }
}

/// The columns of the per-pair CSV, in order.
pub const CSV_COLUMNS: [&str; 26] = [
    "method",
    "sequence",
    "t0",
    "t1",
    "distance_m",
    "status",
    "rre_deg",
    "rte_m",
    "loose",
    "normal",
    "strict",
    "num_source_voxels",
    "num_target_voxels",
    "num_correspondences",
    "num_inliers",
    "ransac_iterations",
    "truth_inlier_ratio",
    "frames_described",
    "features_s",
    "registration_s",
    "matching_s",
    "ransac_s",
    "icp_s",
    "estimate",
    "message",
    "pair_index",
];

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn opt<T: std::fmt::Display>(v: &Option<T>) -> String {
    v.as_ref().map_or(String::new(), |x| x.to_string())
}

/// The per-pair CSV: a header of [`CSV_COLUMNS`] and one row per record (floats in Rust's
/// shortest round-trip form, absent values empty, `estimate` as 12 space-separated numbers
/// of the row-major 3 × 4 matrix, `pair_index` the pair's position in the list).
pub fn records_csv(records: &[PairRecord]) -> String {
    let mut s = CSV_COLUMNS.join(",");
    s.push('\n');
    let mut index = 0usize;
    let mut prev: Option<(String, u64, u64)> = None;
    for (k, r) in records.iter().enumerate() {
        let id = (r.sequence.clone(), r.t0, r.t1);
        if k > 0 && prev.as_ref() != Some(&id) {
            index += 1;
        }
        prev = Some(id);
        let estimate = r.estimate.as_ref().map_or(String::new(), |m| {
            m.iter()
                .flatten()
                .map(|v| v.to_string())
                .collect::<Vec<_>>()
                .join(" ")
        });
        let fields = [
            csv_field(&r.method),
            csv_field(&r.sequence),
            r.t0.to_string(),
            r.t1.to_string(),
            opt(&r.distance_m),
            r.status.name().to_string(),
            opt(&r.rre_deg),
            opt(&r.rte_m),
            r.loose.to_string(),
            r.normal.to_string(),
            r.strict.to_string(),
            opt(&r.num_source_voxels),
            opt(&r.num_target_voxels),
            opt(&r.num_correspondences),
            opt(&r.num_inliers),
            opt(&r.ransac_iterations),
            opt(&r.truth_inlier_ratio),
            r.frames_described.to_string(),
            r.features_s.to_string(),
            r.registration_s.to_string(),
            opt(&r.matching_s),
            opt(&r.ransac_s),
            opt(&r.icp_s),
            estimate,
            csv_field(r.message.as_deref().unwrap_or("")),
            index.to_string(),
        ];
        s.push_str(&fields.join(","));
        s.push('\n');
    }
    s
}

/// CSV rows with the 1-based line each starts on.
type CsvRows = Vec<(usize, Vec<String>)>;

/// Splits CSV text into records of fields (RFC 4180 quoting); errors are (line, reason).
fn split_csv(text: &str) -> std::result::Result<CsvRows, (usize, String)> {
    let mut rows = Vec::new();
    let mut fields = Vec::new();
    let mut field = String::new();
    let mut quoted = false;
    let mut line = 1usize;
    let mut row_line = 1usize;
    let mut chars = text.chars().peekable();
    let mut at_field_start = true;
    while let Some(c) = chars.next() {
        if quoted {
            match c {
                '"' if chars.peek() == Some(&'"') => {
                    chars.next();
                    field.push('"');
                }
                '"' => quoted = false,
                '\n' => {
                    line += 1;
                    field.push(c);
                }
                _ => field.push(c),
            }
            continue;
        }
        match c {
            '"' if at_field_start => {
                quoted = true;
                at_field_start = false;
            }
            '"' => return Err((line, "a quote inside an unquoted field".to_string())),
            ',' => {
                fields.push(std::mem::take(&mut field));
                at_field_start = true;
            }
            '\r' => {}
            '\n' => {
                fields.push(std::mem::take(&mut field));
                rows.push((row_line, std::mem::take(&mut fields)));
                line += 1;
                row_line = line;
                at_field_start = true;
            }
            _ => {
                field.push(c);
                at_field_start = false;
            }
        }
    }
    if quoted {
        return Err((row_line, "unterminated quoted field".to_string()));
    }
    if !field.is_empty() || !fields.is_empty() {
        fields.push(field);
        rows.push((row_line, fields));
    }
    Ok(rows)
}

/// Parses [`records_csv`]; `origin` names the input in errors (with the line and column).
pub fn parse_records_csv(text: &str, origin: &str) -> Result<Vec<PairRecord>> {
    let bad = |line: usize, what: String| Error::ConfigParse {
        origin: origin.to_string(),
        message: format!("line {line}: {what}"),
    };
    let rows = split_csv(text).map_err(|(l, m)| bad(l, m))?;
    let mut rows = rows.into_iter();
    let (hl, header) = rows
        .next()
        .ok_or_else(|| bad(1, "empty; expected the header".to_string()))?;
    if header != CSV_COLUMNS {
        return Err(bad(
            hl,
            format!(
                "header `{}`, expected `{}`",
                header.join(","),
                CSV_COLUMNS.join(",")
            ),
        ));
    }
    let mut out = Vec::new();
    for (line, f) in rows {
        if f.len() == 1 && f[0].is_empty() {
            continue;
        }
        if f.len() != CSV_COLUMNS.len() {
            return Err(bad(
                line,
                format!("{} fields, expected {}", f.len(), CSV_COLUMNS.len()),
            ));
        }
        let col = |i: usize| (CSV_COLUMNS[i], f[i].as_str());
        fn num<T: std::str::FromStr>(
            (name, v): (&str, &str),
            line: usize,
            bad: &dyn Fn(usize, String) -> Error,
        ) -> Result<T> {
            v.parse::<T>()
                .map_err(|_| bad(line, format!("column `{name}`: `{v}` is not a number")))
        }
        fn opt_num<T: std::str::FromStr>(
            c: (&str, &str),
            line: usize,
            bad: &dyn Fn(usize, String) -> Error,
        ) -> Result<Option<T>> {
            if c.1.is_empty() {
                Ok(None)
            } else {
                num(c, line, bad).map(Some)
            }
        }
        let flag = |i: usize| -> Result<bool> {
            match f[i].as_str() {
                "true" => Ok(true),
                "false" => Ok(false),
                v => Err(bad(
                    line,
                    format!("column `{}`: `{v}` is not true or false", CSV_COLUMNS[i]),
                )),
            }
        };
        let status = PairStatus::from_name(&f[5])
            .ok_or_else(|| bad(line, format!("column `status`: unknown `{}`", f[5])))?;
        let estimate = if f[23].is_empty() {
            None
        } else {
            let v: Vec<f64> = f[23]
                .split(' ')
                .map(|x| num(("estimate", x), line, &bad))
                .collect::<Result<_>>()?;
            if v.len() != 12 {
                return Err(bad(
                    line,
                    format!("column `estimate`: {} numbers, expected 12", v.len()),
                ));
            }
            Some(std::array::from_fn(|r| {
                std::array::from_fn(|c| v[4 * r + c])
            }))
        };
        out.push(PairRecord {
            method: f[0].clone(),
            sequence: f[1].clone(),
            t0: num(col(2), line, &bad)?,
            t1: num(col(3), line, &bad)?,
            distance_m: opt_num(col(4), line, &bad)?,
            status,
            rre_deg: opt_num(col(6), line, &bad)?,
            rte_m: opt_num(col(7), line, &bad)?,
            loose: flag(8)?,
            normal: flag(9)?,
            strict: flag(10)?,
            num_source_voxels: opt_num(col(11), line, &bad)?,
            num_target_voxels: opt_num(col(12), line, &bad)?,
            num_correspondences: opt_num(col(13), line, &bad)?,
            num_inliers: opt_num(col(14), line, &bad)?,
            ransac_iterations: opt_num(col(15), line, &bad)?,
            truth_inlier_ratio: opt_num(col(16), line, &bad)?,
            frames_described: num(col(17), line, &bad)?,
            features_s: num(col(18), line, &bad)?,
            registration_s: num(col(19), line, &bad)?,
            matching_s: opt_num(col(20), line, &bad)?,
            ransac_s: opt_num(col(21), line, &bad)?,
            icp_s: opt_num(col(22), line, &bad)?,
            estimate,
            message: (!f[24].is_empty()).then(|| f[24].clone()),
        });
        let _: usize = num(col(25), line, &bad)?;
    }
    Ok(out)
}

/// A Markdown table read back: the nearest heading above it, the header cells and the rows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MarkdownTable {
    /// The text of the last `#` heading before the table (without the `#`s).
    pub heading: String,
    /// Header cells.
    pub header: Vec<String>,
    /// Body rows, cells trimmed.
    pub rows: Vec<Vec<String>>,
}

impl MarkdownTable {
    /// The cell of `row_label` (first column) under column `column`.
    pub fn cell(&self, row_label: &str, column: &str) -> Option<&str> {
        let c = self.header.iter().position(|h| h == column)?;
        self.rows
            .iter()
            .find(|r| r.first().map(String::as_str) == Some(row_label))
            .and_then(|r| r.get(c))
            .map(String::as_str)
    }
}

/// Every pipe table of a Markdown text (a `|` header line, a `|---|` separator, `|` rows).
pub fn parse_markdown_tables(text: &str) -> Vec<MarkdownTable> {
    let cells = |l: &str| -> Vec<String> {
        let t = l.trim();
        let t = t.strip_prefix('|').unwrap_or(t);
        let t = t.strip_suffix('|').unwrap_or(t);
        t.split('|').map(|c| c.trim().to_string()).collect()
    };
    let is_sep = |l: &str| {
        let c = cells(l);
        !c.is_empty()
            && c.iter().all(|x| {
                !x.is_empty() && x.chars().all(|ch| matches!(ch, '-' | ':')) && x.contains('-')
            })
    };
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    let mut heading = String::new();
    let mut i = 0;
    while i < lines.len() {
        let l = lines[i].trim();
        if l.starts_with('#') {
            heading = l.trim_start_matches('#').trim().to_string();
        } else if l.starts_with('|') && i + 1 < lines.len() && is_sep(lines[i + 1]) {
            let header = cells(l);
            let mut rows = Vec::new();
            i += 2;
            while i < lines.len() && lines[i].trim().starts_with('|') {
                rows.push(cells(lines[i]));
                i += 1;
            }
            out.push(MarkdownTable {
                heading: heading.clone(),
                header,
                rows,
            });
            continue;
        }
        i += 1;
    }
    out
}
