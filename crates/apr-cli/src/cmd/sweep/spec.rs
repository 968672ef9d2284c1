//! The sweep spec (`configs/sweeps/*.toml`) and its expansion into training runs and
//! evaluations.
//!
//! A spec names a base experiment config, overrides for every point (`[set]`, merged into the
//! base table by table), axes (any config key with a list of values; `eval.FIELD` for an
//! evaluation setting), how the axes combine (`mode`), the seeds, the baselines trained or
//! loaded beside the swept model, and the evaluation (`[eval]`). Expansion builds and
//! validates every point's experiment config before anything trains, so a misspelt key or an
//! invalid value is reported with the point and the key before the first step.
//!
//! Relative paths (the base config, data roots, pair lists, checkpoints) are relative to the
//! working directory, as in every experiment config.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail, ensure};
use apr_model::ExperimentConfig;
use apr_model::eval::NamedCriterion;
use serde::{Deserialize, Serialize};
use toml::{Table, Value};

/// How the axes combine into points.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Every combination of the axes' values (the first axis varies slowest).
    #[default]
    Grid,
    /// The i-th value of every axis together (all axes have the same length).
    Zip,
    /// Each axis varied alone, the others at the base config's values (the paper's Table 2:
    /// φ at the default decoder, the decoder at φ = 4); each axis's values must include the
    /// base value, and the base point is trained once.
    OneAtATime,
}

impl Mode {
    /// The name a spec writes (`grid`, `zip`, `one-at-a-time`).
    pub fn name(self) -> &'static str {
        match self {
            Mode::Grid => "grid",
            Mode::Zip => "zip",
            Mode::OneAtATime => "one-at-a-time",
        }
    }
}

/// One swept key.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Axis {
    /// A dotted key of the experiment config (`decoder.point_generation_ratio`), or
    /// `eval.FIELD` for a field of `[eval]` (evaluated with the same trained model).
    pub key: String,
    /// Short name in folder names, tables and plots (default: the key's last part).
    #[serde(default)]
    pub label: Option<String>,
    /// The values, any TOML value the key takes.
    pub values: Vec<Value>,
}

impl Axis {
    /// The label, or the key's last part.
    pub fn name(&self) -> &str {
        self.label
            .as_deref()
            .unwrap_or_else(|| self.key.rsplit('.').next().unwrap_or(&self.key))
    }

    /// The `[eval]` field this axis sets, if it is an evaluation axis.
    pub fn eval_field(&self) -> Option<&str> {
        self.key.strip_prefix("eval.")
    }
}

/// A model evaluated beside the swept one at every evaluation point.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Baseline {
    /// Its row name in the tables (e.g. `FCGF`).
    pub name: String,
    /// Trained by the sweep from the base config with `[set]` and then these overrides (the
    /// paper's "/" column: the same recipe without APR), once per seed.
    #[serde(default)]
    pub set: Table,
    /// Or an encoder checkpoint evaluated as it is (nothing trained).
    #[serde(default)]
    pub weights: Option<PathBuf>,
}

/// The evaluation of each trained point (the options of `apr eval`).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSpec {
    /// Row name of the swept model (e.g. `FCGF+APR(a)`); graph rows add ` [graph]`.
    pub method: String,
    /// Dataset root (default: the config's `data.root`).
    #[serde(default)]
    pub dataset: Option<PathBuf>,
    /// A pair list (CSV of `apr distill`), or `range` instead.
    #[serde(default)]
    pub pairs: Option<PathBuf>,
    /// Pairs distilled with APR's rule for this distance range \[m\].
    #[serde(default)]
    pub range: Option<[f64; 2]>,
    /// Sequences for `range` (default: the dataset's test split).
    #[serde(default)]
    pub sequences: Vec<String>,
    /// `range`: start position \[frames\] (default: the reference's).
    #[serde(default)]
    pub start: Option<usize>,
    /// `range`: next t0 this many frames after a pair's t0 (default: after its partner).
    #[serde(default)]
    pub stride: Option<usize>,
    /// At most this many pairs, evenly spread over the list.
    #[serde(default)]
    pub max_pairs: Option<usize>,
    /// Global estimators, each a row per model: `ransac`, `graph`.
    #[serde(default = "default_estimators")]
    pub estimators: Vec<String>,
    /// The criterion of the tables and plots.
    #[serde(default = "default_criterion")]
    pub criterion: NamedCriterion,
    /// Also evaluate FPFH (once per evaluation point).
    #[serde(default)]
    pub fpfh: bool,
    /// RANSAC hypotheses (default: `apr eval`'s, the reference's 4 000 000).
    #[serde(default)]
    pub ransac_iterations: Option<usize>,
    /// Match this many random voxels per cloud instead of all.
    #[serde(default)]
    pub sample_points: Option<usize>,
    /// The density study: keep this fraction of each source scan's points, in (0, 1].
    #[serde(default)]
    pub downsample_source: Option<f64>,
    /// Seed of RANSAC, the sampling and the thinning.
    #[serde(default)]
    pub seed: Option<u64>,
}

fn default_estimators() -> Vec<String> {
    vec!["ransac".to_string()]
}

fn default_criterion() -> NamedCriterion {
    NamedCriterion::Normal
}

impl EvalSpec {
    /// Checks what `apr eval` would refuse, naming the field.
    fn check(&self) -> anyhow::Result<()> {
        ensure!(
            !self.method.trim().is_empty(),
            "eval.method: give a row name"
        );
        match (&self.pairs, &self.range) {
            (Some(_), Some(_)) => bail!("eval: give `pairs` or `range`, not both"),
            (None, None) => bail!("eval: give `pairs` (a list) or `range` ([d1, d2] in metres)"),
            (None, Some([a, b])) => ensure!(
                a.is_finite() && b.is_finite() && 0.0 <= *a && a < b,
                "eval.range: need 0 <= d1 < d2, got [{a}, {b}]"
            ),
            _ => {}
        }
        ensure!(
            !self.estimators.is_empty(),
            "eval.estimators: name at least one"
        );
        for e in &self.estimators {
            ensure!(
                apr_register::EstimatorKind::from_name(e).is_some(),
                "eval.estimators: unknown estimator `{e}` (ransac, graph)"
            );
        }
        if let Some(f) = self.downsample_source {
            ensure!(
                f > 0.0 && f <= 1.0,
                "eval.downsample_source: {f} is not a fraction in (0, 1]"
            );
        }
        ensure!(
            self.max_pairs != Some(0),
            "eval.max_pairs: must be at least 1"
        );
        ensure!(
            self.ransac_iterations != Some(0),
            "eval.ransac_iterations: must be at least 1"
        );
        Ok(())
    }

    /// The `apr eval` options (everything but the methods and `--out`).
    pub fn eval_args(&self) -> Vec<String> {
        let mut a = Vec::new();
        if let Some(d) = &self.dataset {
            a.extend(["--dataset".to_string(), d.display().to_string()]);
        }
        if let Some(p) = &self.pairs {
            a.extend(["--pairs".to_string(), p.display().to_string()]);
        }
        if let Some([d1, d2]) = self.range {
            a.extend(["--range".to_string(), format!("{d1},{d2}")]);
        }
        if !self.sequences.is_empty() {
            a.extend(["--sequences".to_string(), self.sequences.join(",")]);
        }
        let mut opt = |flag: &str, v: Option<String>| {
            if let Some(v) = v {
                a.extend([flag.to_string(), v]);
            }
        };
        opt("--start", self.start.map(|v| v.to_string()));
        opt("--stride", self.stride.map(|v| v.to_string()));
        opt("--max-pairs", self.max_pairs.map(|v| v.to_string()));
        opt(
            "--ransac-iterations",
            self.ransac_iterations.map(|v| v.to_string()),
        );
        opt("--sample-points", self.sample_points.map(|v| v.to_string()));
        opt(
            "--downsample-source",
            self.downsample_source.map(|v| v.to_string()),
        );
        opt("--seed", self.seed.map(|v| v.to_string()));
        a.extend(["--estimator".to_string(), self.estimators.join(",")]);
        a
    }
}

/// A sweep spec as written.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Spec {
    /// The sweep's folder name under the sweeps folder (letters, digits, '-', '_', '.').
    pub name: String,
    /// What the sweep measures (the report's first paragraph).
    #[serde(default)]
    pub description: String,
    /// The base experiment config (TOML).
    pub base: PathBuf,
    /// How the axes combine.
    #[serde(default)]
    pub mode: Mode,
    /// Training seeds (the config's `seed`): each point is trained once per seed, and the
    /// tables give the mean and spread; empty: the base config's seed.
    #[serde(default)]
    pub seeds: Vec<u64>,
    /// Overrides of the base config for every point and baseline (e.g. a CPU budget).
    #[serde(default)]
    pub set: Table,
    /// The swept keys.
    #[serde(default)]
    pub axes: Vec<Axis>,
    /// Models evaluated beside the swept one.
    #[serde(default)]
    pub baselines: Vec<Baseline>,
    /// The evaluation of every point.
    pub eval: Table,
}

/// A model the sweep trains or loads.
#[derive(Debug, Clone, PartialEq)]
pub struct Run {
    /// Folder name under the sweep's folder (also the config's `name`).
    pub name: String,
    /// Row name in the tables.
    pub label: String,
    /// The training config, or `None` for a given checkpoint.
    pub config: Option<ExperimentConfig>,
    /// The given checkpoint (baselines with `weights`).
    pub weights: Option<PathBuf>,
    /// Whether it is a baseline rather than a swept point.
    pub baseline: bool,
    /// The training seed (when the spec lists seeds).
    pub seed: Option<u64>,
    /// The training axes' values: (label, value as written in folder names).
    pub values: Vec<(String, String)>,
}

/// One evaluation setting (the `[eval]` table with the evaluation axes applied).
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    /// Folder suffix: `eval` for none, else `eval_<axis-value…>`.
    pub folder: String,
    /// The settings.
    pub spec: EvalSpec,
    /// The evaluation axes' values.
    pub values: Vec<(String, String)>,
}

/// One point of the sweep: a swept run under one evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    /// Value index per axis (spec order).
    pub assignment: Vec<usize>,
    /// Index into [`Plan::runs`].
    pub run: usize,
    /// Index into [`Plan::evaluations`].
    pub evaluation: usize,
}

/// The expanded sweep.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The spec.
    pub spec: Spec,
    /// Runs in training order: the first point's, the baselines', then the other points'.
    pub runs: Vec<Run>,
    /// Distinct evaluation settings.
    pub evaluations: Vec<Evaluation>,
    /// Every point, in expansion order.
    pub points: Vec<Point>,
    /// For one-at-a-time sweeps, the value index of each axis at the base config.
    pub base_assignment: Option<Vec<usize>>,
}

/// A plain folder name: letters, digits, '-', '_', '.', not empty, not `.`/`..`.
pub fn plain_name(s: &str) -> bool {
    !s.is_empty()
        && s != "."
        && s != ".."
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// A value as it appears in folder names: numbers as written, arrays joined by `x`, other
/// characters than letters, digits, '-', '.' replaced by '_'.
pub fn value_slug(v: &Value) -> String {
    let raw = match v {
        Value::String(s) => s.clone(),
        Value::Integer(i) => i.to_string(),
        Value::Float(f) => format!("{f:?}"),
        Value::Boolean(b) => b.to_string(),
        Value::Array(a) => a.iter().map(value_slug).collect::<Vec<_>>().join("x"),
        other => other.to_string(),
    };
    raw.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '.') {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Merges `over` into `base`: tables key by key (recursively), anything else replaced.
pub fn merge(base: &mut Table, over: &Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(Value::Table(b)), Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

/// Sets the dotted `key` in `table`, creating tables on the way.
pub fn set_key(table: &mut Table, key: &str, value: Value) -> anyhow::Result<()> {
    let parts: Vec<&str> = key.split('.').collect();
    ensure!(
        parts.iter().all(|p| !p.is_empty()),
        "`{key}` is not a dotted key"
    );
    let mut t = table;
    for (i, p) in parts[..parts.len() - 1].iter().enumerate() {
        let entry = t
            .entry(p.to_string())
            .or_insert_with(|| Value::Table(Table::new()));
        t = match entry {
            Value::Table(inner) => inner,
            _ => bail!(
                "`{key}`: `{}` is a value, not a table",
                parts[..=i].join(".")
            ),
        };
    }
    t.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

/// The value at the dotted `key`, if any.
pub fn get_key<'t>(table: &'t Table, key: &str) -> Option<&'t Value> {
    let mut parts = key.split('.');
    let mut v = table.get(parts.next()?)?;
    for p in parts {
        v = v.as_table()?.get(p)?;
    }
    Some(v)
}

fn read_toml(path: &Path) -> anyhow::Result<Table> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.parse::<Table>()
        .with_context(|| format!("parsing {}", path.display()))
}

/// A TOML value equal to `b` (integers and floats compare by value).
fn same_value(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Integer(x), Value::Float(y)) | (Value::Float(y), Value::Integer(x)) => {
            (*x as f64) == *y
        }
        (Value::Array(x), Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(p, q)| same_value(p, q))
        }
        _ => a == b,
    }
}

impl Spec {
    /// Reads a spec file, rejecting unknown keys.
    pub fn read(path: &Path) -> anyhow::Result<Spec> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("parsing the sweep spec {}", path.display()))
    }

    /// Expands and validates every run and evaluation (nothing is trained or written).
    pub fn plan(self) -> anyhow::Result<Plan> {
        ensure!(
            plain_name(&self.name),
            "name: `{}` must be a plain folder name (letters, digits, '-', '_', '.')",
            self.name
        );
        let mut base = read_toml(&self.base)?;
        merge(&mut base, &self.set);
        for key in ["name", "seed"] {
            ensure!(
                !self.axes.iter().any(|a| a.key == key),
                "axes: `{key}` is set by the sweep (point names; `seeds`), not an axis"
            );
        }
        for (i, a) in self.axes.iter().enumerate() {
            ensure!(
                !a.values.is_empty(),
                "axes.{}: `{}` has no values",
                i,
                a.key
            );
            ensure!(
                plain_name(a.name()),
                "axes.{i}: label `{}` must be a plain name (letters, digits, '-', '_', '.')",
                a.name()
            );
            ensure!(
                !self.axes[..i]
                    .iter()
                    .any(|b| b.name() == a.name() || b.key == a.key),
                "axes.{i}: `{}` is swept twice (or two axes share its label)",
                a.key
            );
            for (j, v) in a.values.iter().enumerate() {
                ensure!(
                    !a.values[..j].iter().any(|w| same_value(v, w)),
                    "axes.{i}: `{}` lists {v} twice",
                    a.key
                );
            }
        }
        let mut seen = Vec::new();
        for b in &self.baselines {
            ensure!(
                !b.name.trim().is_empty(),
                "baselines: every baseline needs a name"
            );
            ensure!(
                !seen.contains(&&b.name),
                "baselines: `{}` is listed twice",
                b.name
            );
            seen.push(&b.name);
            ensure!(
                b.weights.is_none() || b.set.is_empty(),
                "baselines `{}`: give `weights` (evaluated as it is) or `set` (trained), not both",
                b.name
            );
        }
        // The resolved base (defaults filled in), for one-at-a-time's base values.
        let resolved_base: Table = {
            let cfg = ExperimentConfig::from_toml_str(
                &toml::to_string(&base)?,
                &format!("{} with the spec's [set]", self.base.display()),
            )?;
            cfg.to_toml_string()?.parse()?
        };
        let base_eval: EvalSpec = self
            .eval
            .clone()
            .try_into()
            .context("the spec's [eval] table")?;
        let resolved_eval: Table = Table::try_from(&base_eval)?;

        let mut base_assignment = None;
        let assignments: Vec<Vec<usize>> = match self.mode {
            Mode::Grid => {
                let mut out = vec![Vec::new()];
                for a in &self.axes {
                    out = out
                        .into_iter()
                        .flat_map(|prefix| {
                            (0..a.values.len()).map(move |j| {
                                let mut p = prefix.clone();
                                p.push(j);
                                p
                            })
                        })
                        .collect();
                }
                out
            }
            Mode::Zip => {
                let n = self.axes.first().map_or(1, |a| a.values.len());
                for a in &self.axes {
                    ensure!(
                        a.values.len() == n,
                        "mode = \"zip\": `{}` has {} values, the first axis {n}",
                        a.key,
                        a.values.len()
                    );
                }
                (0..n).map(|j| vec![j; self.axes.len()]).collect()
            }
            Mode::OneAtATime => {
                let mut base_idx = Vec::new();
                for a in &self.axes {
                    let (table, key) = match a.eval_field() {
                        Some(f) => (&resolved_eval, f),
                        None => (&resolved_base, a.key.as_str()),
                    };
                    let current = get_key(table, key);
                    let j = current
                        .and_then(|c| a.values.iter().position(|v| same_value(v, c)))
                        .with_context(|| {
                            format!(
                                "mode = \"one-at-a-time\": the base value of `{}` ({}) is not \
                                 among its values",
                                a.key,
                                current.map_or("unset".to_string(), |c| c.to_string())
                            )
                        })?;
                    base_idx.push(j);
                }
                base_assignment = Some(base_idx.clone());
                let mut out: Vec<Vec<usize>> = Vec::new();
                for (i, a) in self.axes.iter().enumerate() {
                    for j in 0..a.values.len() {
                        let mut p = base_idx.clone();
                        p[i] = j;
                        if !out.contains(&p) {
                            out.push(p);
                        }
                    }
                }
                if out.is_empty() {
                    out.push(Vec::new());
                }
                out
            }
        };
        let seeds: Vec<Option<u64>> = if self.seeds.is_empty() {
            vec![None]
        } else {
            self.seeds.iter().map(|&s| Some(s)).collect()
        };
        for (i, s) in self.seeds.iter().enumerate() {
            ensure!(!self.seeds[..i].contains(s), "seeds: {s} is listed twice");
        }
        let seed_part = |s: Option<u64>| -> Option<String> {
            (self.seeds.len() > 1).then(|| format!("seed-{}", s.unwrap_or(0)))
        };

        let mut runs: Vec<Run> = Vec::new();
        let mut evaluations: Vec<Evaluation> = Vec::new();
        let mut points = Vec::new();
        let build =
            |table: &Table, name: &str, seed: Option<u64>| -> anyhow::Result<ExperimentConfig> {
                let mut t = table.clone();
                if let Some(s) = seed {
                    set_key(&mut t, "seed", Value::Integer(s as i64))?;
                }
                set_key(&mut t, "name", Value::String(name.to_string()))?;
                let origin = format!("sweep `{}`, point `{name}`", self.name);
                let cfg = ExperimentConfig::from_toml_str(&toml::to_string(&t)?, &origin)?;
                cfg.validate()
                    .with_context(|| format!("sweep `{}`, point `{name}`", self.name))?;
                Ok(cfg)
            };
        for assignment in &assignments {
            let mut train_values = Vec::new();
            let mut eval_values = Vec::new();
            let mut table = base.clone();
            let mut eval_table = self.eval.clone();
            for (a, &j) in self.axes.iter().zip(assignment) {
                let v = a.values[j].clone();
                let shown = (a.name().to_string(), value_slug(&v));
                match a.eval_field() {
                    Some(f) => {
                        set_key(&mut eval_table, f, v)
                            .with_context(|| format!("axis `{}`", a.key))?;
                        eval_values.push(shown);
                    }
                    None => {
                        set_key(&mut table, &a.key, v)
                            .with_context(|| format!("axis `{}`", a.key))?;
                        train_values.push(shown);
                    }
                }
            }
            let spec: EvalSpec = eval_table.try_into().with_context(|| {
                format!(
                    "[eval] of the point {}",
                    eval_values
                        .iter()
                        .map(|(l, v)| format!("{l} = {v}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })?;
            spec.check()?;
            let folder = if eval_values.is_empty() {
                "eval".to_string()
            } else {
                format!(
                    "eval_{}",
                    eval_values
                        .iter()
                        .map(|(l, v)| format!("{l}-{v}"))
                        .collect::<Vec<_>>()
                        .join("_")
                )
            };
            let evaluation = match evaluations.iter().position(|e| e.folder == folder) {
                Some(k) => k,
                None => {
                    evaluations.push(Evaluation {
                        folder,
                        spec,
                        values: eval_values,
                    });
                    evaluations.len() - 1
                }
            };
            for &seed in &seeds {
                let mut parts: Vec<String> = train_values
                    .iter()
                    .map(|(l, v)| format!("{l}-{v}"))
                    .collect();
                parts.extend(seed_part(seed));
                let name = if parts.is_empty() {
                    "base".to_string()
                } else {
                    parts.join("_")
                };
                let run = match runs.iter().position(|r| r.name == name) {
                    Some(k) => k,
                    None => {
                        let config = build(&table, &name, seed)?;
                        runs.push(Run {
                            name: name.clone(),
                            label: evaluations[evaluation].spec.method.clone(),
                            config: Some(config),
                            weights: None,
                            baseline: false,
                            seed,
                            values: train_values.clone(),
                        });
                        runs.len() - 1
                    }
                };
                points.push(Point {
                    assignment: assignment.clone(),
                    run,
                    evaluation,
                });
            }
        }
        // Baselines, trained (or loaded) after the first point.
        let mut baseline_runs = Vec::new();
        for b in &self.baselines {
            let slug = value_slug(&Value::String(b.name.to_ascii_lowercase()));
            if let Some(w) = &b.weights {
                baseline_runs.push(Run {
                    name: format!("ref-{slug}"),
                    label: b.name.clone(),
                    config: None,
                    weights: Some(w.clone()),
                    baseline: true,
                    seed: None,
                    values: Vec::new(),
                });
                continue;
            }
            let mut table = base.clone();
            merge(&mut table, &b.set);
            for &seed in &seeds {
                let mut name = format!("ref-{slug}");
                if let Some(p) = seed_part(seed) {
                    name = format!("{name}_{p}");
                }
                let config = build(&table, &name, seed)?;
                baseline_runs.push(Run {
                    name,
                    label: b.name.clone(),
                    config: Some(config),
                    weights: None,
                    baseline: true,
                    seed,
                    values: Vec::new(),
                });
            }
        }
        for (i, b) in baseline_runs.iter().enumerate() {
            ensure!(
                !runs
                    .iter()
                    .chain(&baseline_runs[..i])
                    .any(|r| r.name == b.name),
                "baselines: `{}` gives the folder `{}`, which another run has",
                b.label,
                b.name
            );
        }
        // Training order: the first point, the baselines, then the rest.
        let first = usize::from(!runs.is_empty());
        let nb = baseline_runs.len();
        let rest = runs.split_off(first);
        runs.extend(baseline_runs);
        runs.extend(rest);
        for p in &mut points {
            if p.run >= first {
                p.run += nb;
            }
        }
        Ok(Plan {
            spec: self,
            runs,
            evaluations,
            points,
            base_assignment,
        })
    }
}

impl Plan {
    /// The points whose axis values match every `KEY=VALUE` filter (KEY: an axis's key or
    /// label; VALUE as in folder names, e.g. `512x256`); an unknown key is an error.
    pub fn select(&self, filters: &[String]) -> anyhow::Result<Vec<usize>> {
        let mut parsed = Vec::new();
        for f in filters {
            let (k, v) = f
                .split_once('=')
                .with_context(|| format!("--only `{f}`: expected KEY=VALUE"))?;
            let axis = self
                .spec
                .axes
                .iter()
                .position(|a| a.key == k || a.name() == k)
                .with_context(|| {
                    format!(
                        "--only `{f}`: no axis `{k}` (axes: {})",
                        self.spec
                            .axes
                            .iter()
                            .map(|a| a.name())
                            .collect::<Vec<_>>()
                            .join(", ")
                    )
                })?;
            let a = &self.spec.axes[axis];
            ensure!(
                a.values.iter().any(|x| value_slug(x) == v),
                "--only `{f}`: `{}` has no value `{v}` (values: {})",
                a.name(),
                a.values
                    .iter()
                    .map(value_slug)
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            parsed.push((axis, v.to_string()));
        }
        Ok((0..self.points.len())
            .filter(|&i| {
                parsed.iter().all(|(axis, v)| {
                    value_slug(&self.spec.axes[*axis].values[self.points[i].assignment[*axis]])
                        == *v
                })
            })
            .collect())
    }

    /// The groups of points the tables and plots show: for one-at-a-time sweeps one per axis
    /// (the points that vary it, the base included, in the axis's order), else one of every
    /// point. Each group: (axis label or `None`, point indices).
    pub fn groups(&self) -> Vec<(Option<String>, Vec<usize>)> {
        match &self.base_assignment {
            Some(base) if !self.spec.axes.is_empty() => self
                .spec
                .axes
                .iter()
                .enumerate()
                .map(|(i, a)| {
                    let mut members: Vec<usize> = (0..self.points.len())
                        .filter(|&k| {
                            let p = &self.points[k].assignment;
                            p.iter().enumerate().all(|(j, &v)| j == i || v == base[j])
                        })
                        .collect();
                    members.sort_by_key(|&k| (self.points[k].assignment[i], k));
                    (Some(a.name().to_string()), members)
                })
                .collect(),
            _ => vec![(None, (0..self.points.len()).collect())],
        }
    }

    /// Each point's axis values as `label = value`, in axis order.
    pub fn point_values(&self, point: usize) -> Vec<(String, String)> {
        self.spec
            .axes
            .iter()
            .zip(&self.points[point].assignment)
            .map(|(a, &j)| (a.name().to_string(), value_slug(&a.values[j])))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn base_file(dir: &Path) -> PathBuf {
        let path = dir.join("base.toml");
        std::fs::write(
            &path,
            r#"name = "b"
[data]
root = "data/synth"
train_sequences = ["00"]
val_sequences = ["01"]
[model]
method = "apr"
[decoder]
point_generation_ratio = 4
[decoder.asymmetric]
hidden_channels = [512, 256]
"#,
        )
        .unwrap();
        path
    }

    fn spec(dir: &Path, body: &str) -> anyhow::Result<Plan> {
        let text = format!(
            "name = \"s\"\nbase = \"{}\"\n{body}",
            base_file(dir).display()
        );
        let s: Spec = toml::from_str(&text)?;
        s.plan()
    }

    const EVAL: &str = "[eval]\nmethod = \"FCGF+APR(a)\"\nrange = [5.0, 20.0]\n";

    #[test]
    fn grid_zip_and_one_at_a_time_expand_as_documented() {
        let dir = tempfile::tempdir().unwrap();
        let axes = r#"
[[axes]]
key = "decoder.point_generation_ratio"
label = "phi"
values = [1, 4]
[[axes]]
key = "decoder.asymmetric.hidden_channels"
label = "hidden"
values = [[16], [512, 256]]
"#;
        let grid = spec(dir.path(), &format!("{axes}{EVAL}")).unwrap();
        let names: Vec<&str> = grid.runs.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "phi-1_hidden-16",
                "phi-1_hidden-512x256",
                "phi-4_hidden-16",
                "phi-4_hidden-512x256"
            ]
        );
        let c = grid.runs[2].config.as_ref().unwrap();
        assert_eq!(c.name, "phi-4_hidden-16");
        assert_eq!(c.decoder.point_generation_ratio, 4);
        assert_eq!(c.decoder.asymmetric.hidden_channels, [16]);

        let zip = spec(dir.path(), &format!("mode = \"zip\"\n{axes}{EVAL}")).unwrap();
        let names: Vec<&str> = zip.runs.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(names, ["phi-1_hidden-16", "phi-4_hidden-512x256"]);

        // One at a time around the base (φ = 4, (512, 256)): the base once.
        let oat = spec(
            dir.path(),
            &format!("mode = \"one-at-a-time\"\n{axes}{EVAL}"),
        )
        .unwrap();
        let names: Vec<&str> = oat.runs.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "phi-1_hidden-512x256",
                "phi-4_hidden-512x256",
                "phi-4_hidden-16"
            ]
        );
        let groups = oat.groups();
        assert_eq!(groups.len(), 2);
        let shown = |g: &[usize]| -> Vec<String> {
            g.iter()
                .map(|&k| oat.runs[oat.points[k].run].name.clone())
                .collect()
        };
        assert_eq!(
            shown(&groups[0].1),
            ["phi-1_hidden-512x256", "phi-4_hidden-512x256"]
        );
        assert_eq!(
            shown(&groups[1].1),
            ["phi-4_hidden-16", "phi-4_hidden-512x256"]
        );
        // --only picks by label or key.
        assert_eq!(oat.select(&["phi=1".into()]).unwrap(), [0]);
        assert_eq!(
            oat.select(&["decoder.asymmetric.hidden_channels=16".into()])
                .unwrap()
                .len(),
            1
        );
        assert!(
            oat.select(&["phy=1".into()])
                .unwrap_err()
                .to_string()
                .contains("no axis")
        );
        assert!(
            oat.select(&["phi=3".into()])
                .unwrap_err()
                .to_string()
                .contains("no value")
        );

        // A zip of unequal axes, a base value missing from a one-at-a-time axis.
        let bad = r#"
[[axes]]
key = "decoder.point_generation_ratio"
values = [1, 2]
[[axes]]
key = "seed_of_nothing"
values = [1]
"#;
        let e = spec(dir.path(), &format!("mode = \"zip\"\n{bad}{EVAL}")).unwrap_err();
        assert!(e.to_string().contains("has 1 values"), "{e:#}");
        let e = spec(
            dir.path(),
            &format!(
                "mode = \"one-at-a-time\"\n[[axes]]\nkey = \"decoder.point_generation_ratio\"\n\
                 values = [1, 2]\n{EVAL}"
            ),
        )
        .unwrap_err();
        assert!(e.to_string().contains("not among its values"), "{e:#}");
    }

    #[test]
    fn seeds_baselines_and_evaluation_axes() {
        let dir = tempfile::tempdir().unwrap();
        let body = r#"
seeds = [0, 1]
[[axes]]
key = "decoder.point_generation_ratio"
label = "phi"
values = [2, 4]
[[axes]]
key = "eval.downsample_source"
label = "ratio"
values = [0.5, 1.0]
[[baselines]]
name = "FCGF"
set = { model = { method = "fcgf" } }
[[baselines]]
name = "shipped"
weights = "models/fcgf-synth.safetensors"
"#;
        let plan = spec(dir.path(), &format!("{body}{EVAL}")).unwrap();
        let names: Vec<&str> = plan.runs.iter().map(|r| r.name.as_str()).collect();
        // The first point, the baselines (one per seed, the loaded one once), the rest; the
        // evaluation axis does not train anything.
        assert_eq!(
            names,
            [
                "phi-2_seed-0",
                "ref-fcgf_seed-0",
                "ref-fcgf_seed-1",
                "ref-shipped",
                "phi-2_seed-1",
                "phi-4_seed-0",
                "phi-4_seed-1"
            ]
        );
        let fcgf = plan.runs[2].config.as_ref().unwrap();
        assert_eq!(fcgf.seed, 1);
        assert_eq!(fcgf.model.method, apr_model::Method::Fcgf);
        assert!(plan.runs[3].config.is_none());
        assert_eq!(plan.points.len(), 2 * 2 * 2);
        let folders: Vec<&str> = plan.evaluations.iter().map(|e| e.folder.as_str()).collect();
        assert_eq!(folders, ["eval_ratio-0.5", "eval_ratio-1.0"]);
        assert_eq!(plan.evaluations[0].spec.downsample_source, Some(0.5));
        let args = plan.evaluations[0].spec.eval_args();
        assert!(
            args.windows(2).any(|w| w == ["--downsample-source", "0.5"]),
            "{args:?}"
        );
        assert!(
            args.windows(2).any(|w| w == ["--range", "5,20"]),
            "{args:?}"
        );
    }

    #[test]
    fn invalid_specs_name_the_key_before_anything_runs() {
        let dir = tempfile::tempdir().unwrap();
        let cases: &[(&str, &str)] = &[
            // A misspelt config key: the config's own unknown-field error names it.
            (
                "[[axes]]\nkey = \"decoder.point_generation_ration\"\nvalues = [1]\n",
                "point_generation_ration",
            ),
            // A value the config rejects: validation names the key and the point.
            (
                "[[axes]]\nkey = \"decoder.point_generation_ratio\"\nvalues = [0]\n",
                "point_generation_ratio",
            ),
            // A key below a value.
            ("[[axes]]\nkey = \"seed.x\"\nvalues = [1]\n", "[seed]"),
            (
                "[[axes]]\nkey = \"name\"\nvalues = [\"a\"]\n",
                "set by the sweep",
            ),
            (
                "[[axes]]\nkey = \"decoder.point_generation_ratio\"\nvalues = [1, 1]\n",
                "twice",
            ),
            ("[[axes]]\nkey = \"eval.ratio\"\nvalues = [1]\n", "ratio"),
            (
                "[[axes]]\nkey = \"eval.downsample_source\"\nvalues = [1.5]\n",
                "downsample_source",
            ),
            ("unknown_key = 1\n", "unknown_key"),
            ("[set.data]\nvoxel_sise = 0.3\n", "voxel_sise"),
        ];
        for (body, needle) in cases {
            let e = match spec(dir.path(), &format!("{body}{EVAL}")) {
                Ok(_) => panic!("accepted: {body}"),
                Err(e) => format!("{e:#}"),
            };
            assert!(e.contains(needle), "{body}: {e}");
        }
        let e = spec(dir.path(), "[eval]\nmethod = \"m\"\n").unwrap_err();
        assert!(e.to_string().contains("`range`"), "{e:#}");
        let e = spec(
            dir.path(),
            "[eval]\nmethod = \"m\"\nrange = [5.0, 20.0]\nestimators = [\"icp\"]\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("icp"), "{e:#}");
    }

    #[test]
    fn keys_merge_and_values_become_folder_names() {
        let mut t: Table = "a = 1\n[b]\nc = 2\nd = [1, 2]\n".parse().unwrap();
        let o: Table = "[b]\nd = [3]\ne = \"x\"\n".parse().unwrap();
        merge(&mut t, &o);
        assert_eq!(get_key(&t, "b.c"), Some(&Value::Integer(2)));
        assert_eq!(get_key(&t, "b.d").unwrap().as_array().unwrap().len(), 1);
        set_key(&mut t, "f.g.h", Value::Boolean(true)).unwrap();
        assert_eq!(get_key(&t, "f.g.h"), Some(&Value::Boolean(true)));
        assert!(set_key(&mut t, "a.b", Value::Integer(1)).is_err());
        assert_eq!(
            value_slug(&Value::Array(vec![
                Value::Integer(2048),
                Value::Integer(1024)
            ])),
            "2048x1024"
        );
        assert_eq!(value_slug(&Value::Float(0.1)), "0.1");
        assert_eq!(value_slug(&Value::Float(1.0)), "1.0");
        assert_eq!(value_slug(&Value::String("a b/c".into())), "a_b_c");
        assert!(same_value(&Value::Integer(1), &Value::Float(1.0)));
        assert!(plain_name("phi-4_hidden-512x256") && !plain_name("..") && !plain_name("a/b"));
    }
}
