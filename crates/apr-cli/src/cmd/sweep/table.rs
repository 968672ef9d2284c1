//! The sweep's tables and plots, assembled from each evaluation's `report.json`.
//!
//! One [`Row`] per model, evaluation and report row (a model evaluated with two estimators has
//! two). Seeds of one point are pooled into a [`Cell`]: the mean registration recall and its
//! spread over the seeds (sample standard deviation), and with one seed the 95 % Wilson
//! interval of the pair count, so a difference the pairs cannot resolve reads as such.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use apr_model::eval::stats::{Z95, wilson_interval};
use apr_model::eval::{EvalReport, NamedCriterion};
use serde::Serialize;

use super::spec::Plan;
use crate::plot::{LineChart, Series};

/// What the tables show of one model under one evaluation (one report row).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Row {
    /// The model's folder (`phi-4_hidden-512x256`, `ref-fcgf`, `fpfh`).
    pub run: String,
    /// The evaluation's folder (`eval`, `eval_ratio-0.5`).
    pub evaluation: String,
    /// The model's row name (`FCGF+APR(a)`, a baseline's name, `FPFH`).
    pub model: String,
    /// The report row (`FCGF+APR(a) [graph]`).
    pub method: String,
    /// `ransac` or `graph`.
    pub estimator: String,
    /// Whether the model is a baseline (or FPFH) rather than a swept point.
    pub baseline: bool,
    /// The training seed, when the spec lists seeds.
    pub seed: Option<u64>,
    /// Axis label → value (the training axes for swept models, the evaluation axes always).
    pub values: BTreeMap<String, String>,
    /// Pairs evaluated (failures included).
    pub num_pairs: usize,
    /// Pairs accepted by the criterion.
    pub num_successful: usize,
    /// Mean RRE over the accepted pairs \[deg\].
    pub mean_rre_deg: Option<f64>,
    /// Mean RTE over the accepted pairs \[m\].
    pub mean_rte_m: Option<f64>,
    /// RR per distance bin: (d1, d2, successes, pairs).
    pub bins: Vec<(f64, f64, usize, usize)>,
    /// Whether the evaluation was stopped before its last pair.
    pub partial: bool,
}

/// The rows of one report (every method row it holds).
pub fn rows_of(report: &EvalReport, criterion: NamedCriterion, template: &Row) -> Vec<Row> {
    report
        .methods
        .iter()
        .map(|m| {
            let c = m.criteria.iter().find(|c| c.criterion == criterion);
            let estimator = if m.method.ends_with(" [graph]") {
                "graph"
            } else {
                "ransac"
            };
            Row {
                method: m.method.clone(),
                estimator: estimator.to_string(),
                num_pairs: m.num_pairs,
                num_successful: c.map_or(0, |c| c.summary.num_successful),
                mean_rre_deg: c.and_then(|c| c.summary.mean_rre_deg_successful),
                mean_rte_m: c.and_then(|c| c.summary.mean_rte_m_successful),
                bins: m
                    .bins
                    .iter()
                    .map(|b| (b.min_m, b.max_m, b.num_successful, b.num_pairs))
                    .collect(),
                partial: report.is_partial(),
                ..template.clone()
            }
        })
        .collect()
}

/// Rows of one model, evaluation and estimator pooled over seeds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Cell {
    /// Seeds pooled.
    pub num_seeds: usize,
    /// Mean RR over the seeds \[%\].
    pub rr: f64,
    /// Sample standard deviation of RR over the seeds \[%\] (two or more seeds).
    pub rr_std: Option<f64>,
    /// 95 % Wilson interval of one seed's RR \[%\].
    pub wilson: Option<(f64, f64)>,
    /// Successes and pairs summed over the seeds.
    pub successes: usize,
    /// Pairs summed over the seeds.
    pub pairs: usize,
    /// Mean over seeds of the mean RRE \[deg\].
    pub rre_deg: Option<f64>,
    /// Mean over seeds of the mean RTE \[cm\].
    pub rte_cm: Option<f64>,
    /// Whether a pooled evaluation was stopped early.
    pub partial: bool,
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Pools `rows` (one per seed).
pub fn cell(rows: &[&Row]) -> Option<Cell> {
    if rows.is_empty() {
        return None;
    }
    let rrs: Vec<f64> = rows
        .iter()
        .map(|r| {
            if r.num_pairs == 0 {
                0.0
            } else {
                100.0 * r.num_successful as f64 / r.num_pairs as f64
            }
        })
        .collect();
    let rr = mean(&rrs).unwrap_or(0.0);
    let rr_std = (rrs.len() > 1).then(|| {
        (rrs.iter().map(|x| (x - rr).powi(2)).sum::<f64>() / (rrs.len() - 1) as f64).sqrt()
    });
    let wilson = (rows.len() == 1)
        .then(|| wilson_interval(rows[0].num_successful, rows[0].num_pairs, Z95))
        .flatten()
        .map(|[lo, hi]| (100.0 * lo, 100.0 * hi));
    let rre: Vec<f64> = rows.iter().filter_map(|r| r.mean_rre_deg).collect();
    let rte: Vec<f64> = rows.iter().filter_map(|r| r.mean_rte_m).collect();
    Some(Cell {
        num_seeds: rows.len(),
        rr,
        rr_std,
        wilson,
        successes: rows.iter().map(|r| r.num_successful).sum(),
        pairs: rows.iter().map(|r| r.num_pairs).sum(),
        rre_deg: mean(&rre),
        rte_cm: mean(&rte).map(|m| 100.0 * m),
        partial: rows.iter().any(|r| r.partial),
    })
}

impl Cell {
    /// `RR [lo, hi] (s/n)` or `mean ± std (k seeds)`.
    pub fn rr_text(&self) -> String {
        let mut s = match (self.rr_std, self.wilson) {
            (Some(sd), _) => format!(
                "{:.1} ± {:.1} ({} seeds, {}/{})",
                self.rr, sd, self.num_seeds, self.successes, self.pairs
            ),
            (None, Some((lo, hi))) => format!(
                "{:.1} [{:.0}, {:.0}] ({}/{})",
                self.rr, lo, hi, self.successes, self.pairs
            ),
            (None, None) => format!("{:.1} ({}/{})", self.rr, self.successes, self.pairs),
        };
        if self.partial {
            s.push_str(" partial");
        }
        s
    }
}

/// One line of a table: a swept point (its axis values) or a baseline.
#[derive(Debug, Clone)]
struct Line {
    /// The first column.
    title: String,
    /// The model row name and the run folders it pools (one per seed).
    model: String,
    runs: Vec<String>,
    evaluation: String,
}

/// Which of the plan's models and evaluations a group shows, as table lines.
fn lines(plan: &Plan, group: &[usize]) -> Vec<Line> {
    let mut out: Vec<Line> = Vec::new();
    let eval_axes: Vec<&str> = plan
        .spec
        .axes
        .iter()
        .filter(|a| a.eval_field().is_some())
        .map(|a| a.name())
        .collect();
    // Swept points: one line per assignment (seeds pooled).
    let mut evals_shown: Vec<usize> = Vec::new();
    for &k in group {
        let p = &plan.points[k];
        let run = &plan.runs[p.run];
        let evaluation = plan.evaluations[p.evaluation].folder.clone();
        if !evals_shown.contains(&p.evaluation) {
            evals_shown.push(p.evaluation);
        }
        let title = plan
            .point_values(k)
            .into_iter()
            .map(|(l, v)| format!("{l} = {v}"))
            .collect::<Vec<_>>()
            .join(", ");
        let title = if title.is_empty() {
            run.label.clone()
        } else {
            title
        };
        match out
            .iter_mut()
            .find(|l| l.title == title && l.evaluation == evaluation && !l.runs.is_empty())
        {
            Some(l) if !l.runs.contains(&run.name) => l.runs.push(run.name.clone()),
            Some(_) => {}
            None => out.push(Line {
                title,
                model: run.label.clone(),
                runs: vec![run.name.clone()],
                evaluation,
            }),
        }
    }
    // Baselines and FPFH at each evaluation the group shows.
    for &e in &evals_shown {
        let ev = &plan.evaluations[e];
        let suffix = if eval_axes.is_empty() {
            String::new()
        } else {
            format!(
                " ({})",
                ev.values
                    .iter()
                    .map(|(l, v)| format!("{l} = {v}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        };
        let mut by_label: Vec<(String, Vec<String>)> = Vec::new();
        for r in plan.runs.iter().filter(|r| r.baseline) {
            match by_label.iter_mut().find(|(l, _)| *l == r.label) {
                Some((_, runs)) => runs.push(r.name.clone()),
                None => by_label.push((r.label.clone(), vec![r.name.clone()])),
            }
        }
        if ev.spec.fpfh {
            by_label.push(("FPFH".to_string(), vec!["fpfh".to_string()]));
        }
        for (label, runs) in by_label {
            out.push(Line {
                title: format!("{label}{suffix}"),
                model: label,
                runs,
                evaluation: ev.folder.clone(),
            });
        }
    }
    out
}

fn find<'r>(rows: &'r [Row], line: &Line, estimator: &str) -> Vec<&'r Row> {
    rows.iter()
        .filter(|r| {
            line.runs.contains(&r.run)
                && r.evaluation == line.evaluation
                && r.estimator == estimator
                && r.model == line.model
        })
        .collect()
}

fn estimators(plan: &Plan) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for e in &plan.evaluations {
        for k in &e.spec.estimators {
            if !out.contains(k) {
                out.push(k.clone());
            }
        }
    }
    out
}

/// The Markdown tables: one per group (an axis of a one-at-a-time sweep, or every point), a
/// line per point and per baseline, per estimator RR, mean RRE and mean RTE.
pub fn markdown(plan: &Plan, rows: &[Row], criterion: NamedCriterion) -> String {
    let mut s = String::new();
    let ests = estimators(plan);
    for (axis, group) in plan.groups() {
        match &axis {
            Some(a) => {
                let _ = writeln!(s, "### `{a}` varied, the other axes at the base config\n");
            }
            None => {
                let _ = writeln!(s, "### Every point\n");
            }
        }
        let mut header = vec!["point".to_string()];
        for e in &ests {
            header.push(format!("RR (%) {e}"));
            header.push(format!("RRE (°) {e}"));
            header.push(format!("RTE (cm) {e}"));
        }
        let _ = writeln!(s, "| {} |", header.join(" | "));
        let _ = writeln!(
            s,
            "|{}|",
            header
                .iter()
                .enumerate()
                .map(|(i, _)| if i == 0 { "---" } else { "---:" })
                .collect::<Vec<_>>()
                .join("|")
        );
        for line in lines(plan, &group) {
            let mut cells = vec![line.title.clone()];
            for e in &ests {
                match cell(&find(rows, &line, e)) {
                    Some(c) => {
                        cells.push(c.rr_text());
                        cells.push(c.rre_deg.map_or("–".into(), |v| format!("{v:.2}")));
                        cells.push(c.rte_cm.map_or("–".into(), |v| format!("{v:.1}")));
                    }
                    None => cells.extend(["not run".to_string(), "–".into(), "–".into()]),
                }
            }
            let _ = writeln!(s, "| {} |", cells.join(" | "));
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(
        s,
        "RR under the {} criterion over every pair of the list (a pair that fails to load, \
         describe or register counts as a failure); brackets: the 95 % Wilson interval of the \
         pair count (one seed), or mean ± standard deviation over seeds. RRE and RTE: means \
         over the accepted pairs.",
        criterion.label()
    );
    s
}

/// What a chart plots.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Measure {
    /// Registration recall \[%\].
    Rr,
    /// Mean RRE \[deg\].
    Rre,
    /// Mean RTE \[cm\].
    Rte,
}

impl Measure {
    /// File-name stem.
    pub fn stem(self) -> &'static str {
        match self {
            Measure::Rr => "rr",
            Measure::Rre => "rre",
            Measure::Rte => "rte",
        }
    }
}

/// One chart per group: the measure against the group's points (categorical x, labelled by
/// their axis values), a line per model and estimator; RR with its interval (Wilson or ±1 std
/// over seeds).
pub fn charts(
    plan: &Plan,
    rows: &[Row],
    criterion: NamedCriterion,
    measure: Measure,
) -> Vec<(Option<String>, LineChart)> {
    let ests = estimators(plan);
    let mut out = Vec::new();
    for (axis, group) in plan.groups() {
        let all = lines(plan, &group);
        let swept: Vec<&Line> = all
            .iter()
            .filter(|l| !l.runs.is_empty() && !is_baseline(plan, l))
            .collect();
        let n = swept.len();
        let x_of = |i: usize| i as f64 + 1.0;
        let mut series = Vec::new();
        let mut ymax: f64 = 0.0;
        let mut color = 0;
        // The swept model, then each baseline, each per estimator.
        let mut models: Vec<String> = vec![plan.evaluations[0].spec.method.clone()];
        for l in all.iter().filter(|l| is_baseline(plan, l)) {
            if !models.contains(&l.model) {
                models.push(l.model.clone());
            }
        }
        for model in &models {
            for e in &ests {
                let mut points = Vec::new();
                let mut intervals = Vec::new();
                for (i, l) in swept.iter().enumerate() {
                    // A baseline's value at this point's evaluation.
                    let line = if *model == l.model {
                        Some((*l).clone())
                    } else {
                        all.iter()
                            .find(|b| b.model == *model && b.evaluation == l.evaluation)
                            .cloned()
                    };
                    let c = line.and_then(|line| cell(&find(rows, &line, e)));
                    let (y, iv) = match (measure, &c) {
                        (_, None) => (None, None),
                        (Measure::Rr, Some(c)) => (
                            Some(c.rr),
                            c.rr_std.map(|sd| (c.rr - sd, c.rr + sd)).or(c.wilson),
                        ),
                        (Measure::Rre, Some(c)) => (c.rre_deg, None),
                        (Measure::Rte, Some(c)) => (c.rte_cm, None),
                    };
                    if let Some(y) = y {
                        ymax = ymax.max(iv.map_or(y, |(_, hi)| hi.max(y)));
                    }
                    points.push((x_of(i), y));
                    intervals.push(iv);
                }
                if points.iter().all(|(_, y)| y.is_none()) {
                    continue;
                }
                let name = if e == "graph" {
                    format!("{model} [graph]")
                } else {
                    model.clone()
                };
                series.push(Series {
                    name,
                    color: apr_sim::bev::PALETTE[color % apr_sim::bev::PALETTE.len()],
                    points,
                    intervals,
                });
                color += 1;
            }
        }
        let (y_range, y_ticks, decimals, y_label) = match measure {
            Measure::Rr => (
                (-4.0, 104.0),
                vec![0.0, 20.0, 40.0, 60.0, 80.0, 100.0],
                0,
                format!("RR (%), {} criterion", criterion.name()),
            ),
            Measure::Rre | Measure::Rte => {
                let top = nice_ceiling(ymax.max(1e-3));
                let ticks = (0..=4).map(|k| top * k as f64 / 4.0).collect();
                let dec = if top < 2.0 {
                    2
                } else if top < 20.0 {
                    1
                } else {
                    0
                };
                let label = if measure == Measure::Rre {
                    "mean RRE of accepted pairs (deg)"
                } else {
                    "mean RTE of accepted pairs (cm)"
                };
                ((0.0, top * 1.04), ticks, dec, label.to_string())
            }
        };
        let title = format!(
            "{}: {} against {}",
            plan.spec.name,
            match measure {
                Measure::Rr => "registration recall",
                Measure::Rre => "rotation error",
                Measure::Rte => "translation error",
            },
            axis.clone()
                .unwrap_or_else(|| "the sweep's points".to_string())
        );
        out.push((
            axis.clone(),
            LineChart {
                title,
                x_label: match measure {
                    Measure::Rr => {
                        "point (n = pairs; whiskers: 95 % Wilson interval, or 1 std over seeds)"
                            .to_string()
                    }
                    _ => "point".to_string(),
                },
                y_label,
                x_range: (0.4, n as f64 + 0.6),
                y_range,
                x_ticks: swept
                    .iter()
                    .enumerate()
                    .map(|(i, l)| {
                        let pairs = cell(&find(rows, l, &ests[0]))
                            .map_or(0, |c| c.pairs / c.num_seeds.max(1));
                        let short = match &axis {
                            Some(a) => l
                                .title
                                .split(", ")
                                .find(|t| t.starts_with(&format!("{a} = ")))
                                .unwrap_or(&l.title)
                                .to_string(),
                            None => l.title.clone(),
                        };
                        (x_of(i), format!("{short}\nn = {pairs}"))
                    })
                    .collect(),
                y_ticks,
                y_decimals: decimals,
                legend_outside: true,
                series,
            },
        ));
    }
    out
}

fn is_baseline(plan: &Plan, l: &Line) -> bool {
    l.runs
        .iter()
        .all(|r| r == "fpfh" || plan.runs.iter().any(|p| p.name == *r && p.baseline))
}

/// The smallest of 1, 2, 2.5, 5 × 10^k at or above `v`.
fn nice_ceiling(v: f64) -> f64 {
    let p = 10f64.powf(v.log10().floor());
    for m in [1.0, 2.0, 2.5, 5.0, 10.0] {
        if m * p >= v {
            return m * p;
        }
    }
    10.0 * p
}

/// `results.csv`: one line per row.
pub fn csv(rows: &[Row], axes: &[String]) -> String {
    let mut s = String::new();
    let mut header: Vec<String> = vec![
        "run".into(),
        "evaluation".into(),
        "model".into(),
        "method".into(),
        "estimator".into(),
        "baseline".into(),
        "seed".into(),
    ];
    header.extend(axes.iter().cloned());
    header.extend(
        [
            "num_pairs",
            "num_successful",
            "rr_percent",
            "mean_rre_deg",
            "mean_rte_m",
            "partial",
        ]
        .map(String::from),
    );
    let _ = writeln!(s, "{}", header.join(","));
    let quote = |t: &str| {
        if t.contains([',', '"', '\n']) {
            format!("\"{}\"", t.replace('"', "\"\""))
        } else {
            t.to_string()
        }
    };
    for r in rows {
        let mut f: Vec<String> = vec![
            quote(&r.run),
            quote(&r.evaluation),
            quote(&r.model),
            quote(&r.method),
            r.estimator.clone(),
            r.baseline.to_string(),
            r.seed.map_or(String::new(), |s| s.to_string()),
        ];
        for a in axes {
            f.push(quote(r.values.get(a).map_or("", String::as_str)));
        }
        let rr = if r.num_pairs == 0 {
            0.0
        } else {
            100.0 * r.num_successful as f64 / r.num_pairs as f64
        };
        f.extend([
            r.num_pairs.to_string(),
            r.num_successful.to_string(),
            format!("{rr:.2}"),
            r.mean_rre_deg.map_or(String::new(), |v| format!("{v:.4}")),
            r.mean_rte_m.map_or(String::new(), |v| format!("{v:.4}")),
            r.partial.to_string(),
        ]);
        let _ = writeln!(s, "{}", f.join(","));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::super::spec::Spec;
    use super::*;

    fn row(run: &str, model: &str, est: &str, s: usize, n: usize) -> Row {
        Row {
            run: run.into(),
            evaluation: "eval".into(),
            model: model.into(),
            method: if est == "graph" {
                format!("{model} [graph]")
            } else {
                model.into()
            },
            estimator: est.into(),
            baseline: run.starts_with("ref-") || run == "fpfh",
            seed: None,
            values: BTreeMap::new(),
            num_pairs: n,
            num_successful: s,
            mean_rre_deg: Some(0.5),
            mean_rte_m: Some(0.1),
            bins: Vec::new(),
            partial: false,
        }
    }

    fn plan() -> Plan {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("b.toml");
        std::fs::write(
            &base,
            "name = \"b\"\n[data]\nroot = \"d\"\ntrain_sequences = [\"00\"]\n\
             val_sequences = [\"01\"]\n[model]\nmethod = \"apr\"\n",
        )
        .unwrap();
        let text = format!(
            r#"name = "t"
base = "{}"
mode = "one-at-a-time"
[[axes]]
key = "decoder.point_generation_ratio"
label = "phi"
values = [1, 4]
[[axes]]
key = "decoder.asymmetric.hidden_channels"
label = "hidden"
values = [[16], [512, 256]]
[[baselines]]
name = "FCGF"
set = {{ model = {{ method = "fcgf" }} }}
[eval]
method = "APR"
range = [5.0, 20.0]
estimators = ["ransac", "graph"]
fpfh = true
"#,
            base.display()
        );
        let s: Spec = toml::from_str(&text).unwrap();
        s.plan().unwrap()
    }

    /// Report assembly from fixture rows: the tables pool seeds and place the baselines under
    /// each group; a missing evaluation reads "not run".
    #[test]
    fn tables_and_charts_from_fixture_results() {
        let plan = plan();
        let rows = vec![
            row("phi-1_hidden-512x256", "APR", "ransac", 10, 20),
            row("phi-1_hidden-512x256", "APR", "graph", 15, 20),
            row("phi-4_hidden-512x256", "APR", "ransac", 12, 20),
            row("phi-4_hidden-512x256", "APR", "graph", 18, 20),
            row("ref-fcgf", "FCGF", "ransac", 11, 20),
            row("ref-fcgf", "FCGF", "graph", 16, 20),
            row("fpfh", "FPFH", "ransac", 5, 20),
        ];
        let md = markdown(&plan, &rows, NamedCriterion::Normal);
        assert!(md.contains("### `phi` varied"), "{md}");
        assert!(md.contains("### `hidden` varied"), "{md}");
        // φ = 1 at RANSAC: 10/20 = 50 % with its Wilson interval [30, 70].
        assert!(
            md.contains("| phi = 1, hidden = 512x256 | 50.0 [30, 70] (10/20) |"),
            "{md}"
        );
        // The hidden = 16 point has no results yet.
        assert!(md.contains("| phi = 4, hidden = 16 | not run |"), "{md}");
        // Baselines under each group; FPFH has no graph row.
        assert_eq!(md.matches("| FCGF | 55.0").count(), 2, "{md}");
        assert!(
            md.contains("| FPFH | 25.0 [11, 47] (5/20) | 0.50 | 10.0 | not run |"),
            "{md}"
        );

        let charts = charts(&plan, &rows, NamedCriterion::Normal, Measure::Rr);
        assert_eq!(charts.len(), 2);
        let (axis, phi) = &charts[0];
        assert_eq!(axis.as_deref(), Some("phi"));
        assert_eq!(phi.x_ticks.len(), 2);
        assert_eq!(phi.x_ticks[0].1, "phi = 1\nn = 20");
        let names: Vec<&str> = phi.series.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            ["APR", "APR [graph]", "FCGF", "FCGF [graph]", "FPFH"]
        );
        // The baseline is drawn at every point of the group, with its interval.
        assert_eq!(phi.series[2].points, [(1.0, Some(55.0)), (2.0, Some(55.0))]);
        assert!(phi.series[0].intervals[0].is_some());
        let png = phi.render(900, 500).encode_png().unwrap();
        assert!(png.len() > 1000);

        let text = csv(&rows, &["phi".into(), "hidden".into()]);
        assert_eq!(text.lines().count(), 1 + rows.len());
        assert!(
            text.lines()
                .nth(1)
                .unwrap()
                .ends_with(",20,10,50.00,0.5000,0.1000,false"),
            "{text}"
        );
    }

    #[test]
    fn seeds_pool_into_mean_and_spread() {
        let a = row("p_seed-0", "APR", "ransac", 10, 20);
        let b = row("p_seed-1", "APR", "ransac", 14, 20);
        let c = cell(&[&a, &b]).unwrap();
        assert_eq!(c.rr, 60.0);
        let sd = c.rr_std.unwrap();
        assert!((sd - 200f64.sqrt()).abs() < 1e-9, "{sd}");
        assert!(c.wilson.is_none());
        assert_eq!(c.rr_text(), "60.0 ± 14.1 (2 seeds, 24/40)");
        assert!(cell(&[]).is_none());
        assert_eq!(nice_ceiling(0.37), 0.5);
        assert_eq!(nice_ceiling(12.0), 20.0);
    }
}
