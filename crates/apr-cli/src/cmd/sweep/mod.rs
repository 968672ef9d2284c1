//! `apr sweep SPEC` (also `cargo xtask sweep SPEC`): the paper's ablations as data.
//!
//! ```text
//! cargo xtask sweep configs/sweeps/table2-synth.toml --dry-run   # the points, their state, the ETA
//! cargo xtask sweep configs/sweeps/table2-synth.toml             # train, evaluate, tabulate
//! cargo xtask sweep configs/sweeps/table2-synth.toml --only phi=2
//! ```
//!
//! A spec ([`spec`]) is a base experiment config, overrides for every point, axes (any config
//! key and its values, or `eval.FIELD` for an evaluation setting), how they combine (grid,
//! zip, one at a time), seeds, baselines and the evaluation. Every point's config is built
//! and validated before anything trains, so an unknown key or an invalid value is reported
//! first, naming the point and the key.
//!
//! Under `--sweeps-dir` (default `runs/sweeps`) the sweep's folder `<name>/` holds:
//! * `spec.toml`: the spec as last run; `configs/<point>.toml`: each point's resolved config;
//! * `<point>/`: an `apr train` run folder (config, metrics, checkpoints) and its evaluations
//!   `<point>/eval/` (or `<point>/eval_<axis-value>/` for evaluation axes), each an `apr eval`
//!   output folder; `ref-<baseline>/` likewise, `fpfh/eval…/` for FPFH;
//! * `report.md`, `report.json` (every row and the plan), `results.csv` (one line per model,
//!   evaluation and estimator) and `rr[_<axis>].png`, `rre[…].png`, `rte[…].png`.
//!
//! Each training and evaluation runs as its own `apr train` / `apr eval` process (this
//! binary), so everything those commands guarantee holds here: **resumable** (a finished point
//! is never retrained, an interrupted one continues from its checkpoint bit for bit, an
//! interrupted evaluation from its `records.jsonl`), so a sweep may span several sittings;
//! the first Ctrl-C (SIGINT, SIGTERM, SIGHUP) is passed to the running child, which stops at
//! its next safe point, and the sweep then exits with status 130 after writing the report of
//! what is done; a second one quits at once. An evaluation axis (`eval.downsample_source`, the
//! density study) reuses the trained model. A point whose run folder holds a run of a
//! different config is an error (the sweep never mixes two configs under one name). A point
//! whose config (all but its name) another sweep in the same sweeps folder has finished is not
//! retrained: its encoder is evaluated from there (the report says so). `sweep.lock` keeps two
//! sweeps (or a sweep and the orphaned child of a killed one) out of one folder.

pub mod spec;
pub mod table;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use apr_model::eval::EvalReport;

use spec::{Plan, Run, Spec};
use table::{Measure, Row};

/// Arguments of `apr sweep`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The sweep spec (TOML; `configs/sweeps/`).
    pub spec: PathBuf,
    /// Folder of sweeps: this one writes into `SWEEPS_DIR/<name>/`.
    #[arg(long, default_value = "runs/sweeps")]
    pub sweeps_dir: PathBuf,
    /// List the points, what each has done and the estimated time left; run nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Run only the points with this axis value: KEY=VALUE, KEY an axis's key or label, VALUE
    /// as in the folder names (e.g. `hidden=512x256`); repeatable, all must hold. Baselines
    /// and FPFH are still evaluated where these points are.
    #[arg(long, value_name = "KEY=VALUE")]
    pub only: Vec<String>,
    /// Worker threads of each training and evaluation (default: theirs).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Where a run stands.
#[derive(Debug, Clone, PartialEq)]
enum State {
    /// Trained (or a given checkpoint).
    Done,
    /// Started: its last checkpoint is at this step.
    Started(usize),
    /// Not started, but a finished run of the same config (all but its name) exists in this
    /// folder of another sweep: its encoder is evaluated, nothing is trained.
    Elsewhere(PathBuf),
    /// Not started.
    New,
}

fn config_path(sweep: &Path, run: &Run) -> PathBuf {
    sweep.join("configs").join(format!("{}.toml", run.name))
}

fn run_dir(sweep: &Path, run: &Run) -> PathBuf {
    sweep.join(&run.name)
}

/// The encoder a run's evaluation loads.
fn encoder_path(sweep: &Path, run: &Run, state: Option<&State>) -> PathBuf {
    match (&run.weights, state) {
        (Some(w), _) => w.clone(),
        (None, Some(State::Elsewhere(dir))) => dir.join("checkpoints/encoder.safetensors"),
        (None, _) => run_dir(sweep, run).join("checkpoints/encoder.safetensors"),
    }
}

/// A finished run in another sweep under `sweeps_dir` whose config equals `config` but for
/// its name.
fn trained_elsewhere(
    sweeps_dir: &Path,
    sweep: &Path,
    config: &apr_model::ExperimentConfig,
) -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = Vec::new();
    for other in std::fs::read_dir(sweeps_dir).ok()?.flatten() {
        let other = other.path();
        if other == sweep || !other.is_dir() {
            continue;
        }
        for run in std::fs::read_dir(&other).into_iter().flatten().flatten() {
            let dir = run.path();
            if dir.join("checkpoints/encoder.safetensors").is_file()
                && let Ok(theirs) = super::read_config(&dir.join("config.toml"))
                && (apr_model::ExperimentConfig {
                    name: config.name.clone(),
                    ..theirs
                }) == *config
            {
                found.push(dir);
            }
        }
    }
    found.sort();
    found.into_iter().next()
}

/// The training steps of a config, when its epochs are bounded (`max_pairs_per_epoch`).
fn planned_steps(run: &Run) -> Option<usize> {
    let c = run.config.as_ref()?;
    let per_epoch = c
        .data
        .max_pairs_per_epoch?
        .div_ceil(c.schedule.batch_size.max(1));
    Some(
        c.schedule
            .stages
            .iter()
            .map(|s| s.num_epochs * per_epoch)
            .sum(),
    )
}

/// The state of `run`; a run folder trained with another config is an error.
fn state(sweeps_dir: &Path, sweep: &Path, run: &Run) -> anyhow::Result<State> {
    let Some(config) = &run.config else {
        anyhow::ensure!(
            run.weights.as_ref().is_some_and(|w| w.is_file()),
            "baseline `{}`: no checkpoint at {}",
            run.label,
            run.weights
                .as_ref()
                .map_or("?".to_string(), |w| w.display().to_string())
        );
        return Ok(State::Done);
    };
    let dir = run_dir(sweep, run);
    let saved = dir.join("config.toml");
    let ck = dir.join("checkpoints");
    let started = ck.join("last.safetensors").is_file();
    if !started && !ck.join("encoder.safetensors").is_file() {
        return Ok(match trained_elsewhere(sweeps_dir, sweep, config) {
            Some(dir) => State::Elsewhere(dir),
            None => State::New,
        });
    }
    let theirs = super::read_config(&saved)?;
    if &theirs != config {
        bail!(
            "{} holds a run of another config than the sweep's point `{}` ({}); move it away \
             or rename the sweep",
            dir.display(),
            run.name,
            sweep
                .join("configs")
                .join(format!("{}.toml", run.name))
                .display()
        );
    }
    if ck.join("encoder.safetensors").is_file() {
        return Ok(State::Done);
    }
    let step = apr_model::Checkpoint::read(&ck.join("last.safetensors"))
        .ok()
        .and_then(|c| c.state().map(|s| s.global_step))
        .unwrap_or(0);
    Ok(State::Started(step as usize))
}

/// The seconds summed over the timed steps of the `metrics.jsonl` in `dir`, and how many
/// steps were timed (validation not included); `None` when the file cannot be read.
fn step_timing(dir: &Path) -> Option<(f64, usize)> {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).ok()?;
    let (mut total, mut n) = (0.0, 0usize);
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        if v["type"] == "step"
            && let Some(t) = v["timing"].as_object()
        {
            total += t
                .values()
                .filter_map(serde_json::Value::as_f64)
                .sum::<f64>();
            n += 1;
        }
    }
    Some((total, n))
}

/// The training pace so far, from every run's `metrics.jsonl` in the sweep's folder (each
/// read once).
struct Pace {
    /// Mean seconds per step over all timed steps of the sweep, and how many were timed.
    mean: Option<(f64, usize)>,
    /// Per run (`plan.runs` order), the seconds per step to expect: its own mean where it has
    /// timed steps (a point with a larger decoder or φ is slower than the sweep's mean), else
    /// the sweep's mean.
    per_run: Vec<Option<f64>>,
}

fn pace(sweep: &Path, plan: &Plan) -> Pace {
    let timings: Vec<Option<(f64, usize)>> = plan
        .runs
        .iter()
        .map(|r| {
            r.config
                .is_some()
                .then(|| step_timing(&run_dir(sweep, r)))
                .flatten()
                .filter(|&(_, n)| n > 0)
        })
        .collect();
    let (total, n) = timings
        .iter()
        .flatten()
        .fold((0.0, 0), |(t, n), (a, b)| (t + a, n + b));
    let mean = (n > 0).then(|| (total / n as f64, n));
    let per_run = timings
        .iter()
        .map(|t| t.map(|(t, n)| t / n as f64).or(mean.map(|(s, _)| s)))
        .collect();
    Pace { mean, per_run }
}

fn duration(s: f64) -> String {
    let m = (s / 60.0).round() as u64;
    if m >= 90 {
        format!("{}h{:02}", m / 60, m % 60)
    } else {
        format!("{m} min")
    }
}

/// `sweep.lock` in the sweep's folder: this process and the child it waits on, so that a
/// second sweep over the same folder (or one started while an orphaned child of a killed
/// sweep still trains) refuses to run instead of writing into the same run folders.
struct Lock {
    path: PathBuf,
}

fn alive(pid: u64) -> bool {
    Command::new("kill")
        .args(["-0", &pid.to_string()])
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

impl Lock {
    fn take(sweep: &Path) -> anyhow::Result<Lock> {
        let path = sweep.join("sweep.lock");
        if let Ok(text) = std::fs::read_to_string(&path)
            && let Ok(v) = serde_json::from_str::<serde_json::Value>(&text)
        {
            for (what, key) in [("a sweep", "pid"), ("its training or evaluation", "child")] {
                if let Some(pid) = v[key].as_u64()
                    && pid != u64::from(std::process::id())
                    && alive(pid)
                {
                    bail!(
                        "{what} (pid {pid}) is still running in {}; wait for it or stop it                          (remove {} if that process is not a sweep's)",
                        sweep.display(),
                        path.display()
                    );
                }
            }
        }
        let lock = Lock { path };
        lock.set_child(None)?;
        Ok(lock)
    }

    fn set_child(&self, child: Option<u32>) -> anyhow::Result<()> {
        let v = serde_json::json!({ "pid": std::process::id(), "child": child });
        apr_cloud::io::write_atomic(&self.path, v.to_string().as_bytes())?;
        Ok(())
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Runs `apr ARGS` as a child in its own process group (a terminal's Ctrl-C reaches it once,
/// through [`crate::stop`]); stdout is kept when `capture`.
fn child(lock: &Lock, args: &[String], capture: bool) -> anyhow::Result<(i32, String)> {
    // `/proc/self/exe` runs this very binary even after a rebuild has replaced its file (the
    // path `current_exe` gives then no longer exists), so a sweep runs one build throughout.
    let proc_exe = std::path::Path::new("/proc/self/exe");
    let exe = if proc_exe.exists() {
        proc_exe.to_path_buf()
    } else {
        std::env::current_exe().context("finding the apr binary")?
    };
    let mut cmd = Command::new(exe);
    cmd.args(args).stdin(Stdio::null());
    if capture {
        cmd.stdout(Stdio::piped());
    }
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt as _;
        cmd.process_group(0);
    }
    let mut c = cmd
        .spawn()
        .with_context(|| format!("starting `apr {}`", args.join(" ")))?;
    crate::stop::set_child(Some(c.id()));
    lock.set_child(Some(c.id()))?;
    let mut out = String::new();
    if let Some(mut so) = c.stdout.take() {
        use std::io::Read as _;
        let _ = so.read_to_string(&mut out);
    }
    let status = loop {
        if let Some(s) = c.try_wait()? {
            break s;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    crate::stop::set_child(None);
    lock.set_child(None)?;
    Ok((status.code().unwrap_or(crate::stop::EXIT_STOPPED), out))
}

fn stopped(spec: &Path, what: &str) -> anyhow::Error {
    crate::stop::Stopped(format!(
        "sweep stopped {what}; continue with `cargo xtask sweep {}` (finished points are kept, \
         the interrupted one resumes)",
        spec.display()
    ))
    .into()
}

/// An evaluation to run: (model folder, row name, run index or `None` for FPFH, evaluation
/// index).
type Job = (String, String, Option<usize>, usize);

/// The evaluations to run.
fn evaluation_jobs(plan: &Plan, selected: &[usize]) -> Vec<Job> {
    let mut jobs: Vec<Job> = Vec::new();
    let mut push = |j: Job| {
        if !jobs.iter().any(|k| k.0 == j.0 && k.3 == j.3) {
            jobs.push(j);
        }
    };
    let mut evals: Vec<usize> = Vec::new();
    for &k in selected {
        let p = &plan.points[k];
        let run = &plan.runs[p.run];
        push((
            run.name.clone(),
            run.label.clone(),
            Some(p.run),
            p.evaluation,
        ));
        if !evals.contains(&p.evaluation) {
            evals.push(p.evaluation);
        }
    }
    for &e in &evals {
        for (i, run) in plan.runs.iter().enumerate().filter(|(_, r)| r.baseline) {
            push((run.name.clone(), run.label.clone(), Some(i), e));
        }
        if plan.evaluations[e].spec.fpfh {
            push(("fpfh".to_string(), "FPFH".to_string(), None, e));
        }
    }
    jobs
}

/// Runs `apr sweep`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let plan = Spec::read(&args.spec)?
        .plan()
        .with_context(|| format!("the sweep spec {}", args.spec.display()))?;
    let selected = plan.select(&args.only)?;
    anyhow::ensure!(!selected.is_empty(), "--only leaves no point to run");
    let sweep = args.sweeps_dir.join(&plan.spec.name);
    // The runs the selected points need, baselines included, in training order.
    let needed: Vec<usize> = (0..plan.runs.len())
        .filter(|&i| plan.runs[i].baseline || selected.iter().any(|&k| plan.points[k].run == i))
        .collect();
    let states: Vec<State> = needed
        .iter()
        .map(|&i| state(&args.sweeps_dir, &sweep, &plan.runs[i]))
        .collect::<anyhow::Result<_>>()?;
    let pace_now = pace(&sweep, &plan);
    let timing = pace_now.mean;
    let step_secs: Vec<Option<f64>> = needed.iter().map(|&i| pace_now.per_run[i]).collect();
    let left_steps: Vec<Option<usize>> = needed
        .iter()
        .zip(&states)
        .map(|(&i, s)| {
            let total = planned_steps(&plan.runs[i]);
            match s {
                State::Done | State::Elsewhere(_) => Some(0),
                State::Started(k) => total.map(|t| t.saturating_sub(*k)),
                State::New => total,
            }
        })
        .collect();
    eprintln!(
        "sweep `{}`: {} points ({} selected), {} runs to train or load, {} evaluations; folder {}",
        plan.spec.name,
        plan.points.len(),
        selected.len(),
        needed.len(),
        evaluation_jobs(&plan, &selected).len(),
        sweep.display()
    );
    for (((&i, s), left), sps) in needed.iter().zip(&states).zip(&left_steps).zip(&step_secs) {
        let r = &plan.runs[i];
        let what = match s {
            State::Done if r.weights.is_some() => "given checkpoint".to_string(),
            State::Done => "trained".to_string(),
            State::Started(k) => format!("resumes at step {k}"),
            State::Elsewhere(d) => format!("trained as {}", d.display()),
            State::New => "new".to_string(),
        };
        let eta = match (left, sps) {
            (Some(0), _) => String::new(),
            (Some(n), Some(sps)) => {
                format!(
                    ", {n} steps left, ~{} at {sps:.1} s per step",
                    duration(*n as f64 * sps)
                )
            }
            (Some(n), None) => format!(", {n} steps left"),
            (None, _) => ", steps unbounded (no data.max_pairs_per_epoch)".to_string(),
        };
        eprintln!("  {:<32} {:<14} {what}{eta}", r.name, r.label);
    }
    let total_left: usize = left_steps.iter().flatten().sum();
    let unbounded = left_steps.iter().filter(|s| s.is_none()).count();
    let more = if unbounded > 0 {
        format!(" and {unbounded} runs of unbounded epochs")
    } else {
        String::new()
    };
    // Each run's left steps at its own pace (`Pace::per_run`).
    let left_seconds: f64 = left_steps
        .iter()
        .zip(&step_secs)
        .filter_map(|(n, s)| Some(n.unwrap_or(0) as f64 * (*s)?))
        .sum();
    match timing {
        Some((sps, n)) => eprintln!(
            "training left: {total_left} steps{more}, ~{} (each point at its own mean seconds per \
             step where it has timed steps, else at {sps:.2} s, the mean of the {n} steps timed so \
             far in this sweep; validation not included)",
            duration(left_seconds)
        ),
        None => eprintln!("training left: {total_left} steps{more} (no step timed yet, so no ETA)"),
    }
    if args.dry_run {
        return Ok(());
    }

    std::fs::create_dir_all(sweep.join("configs"))
        .with_context(|| format!("creating {}", sweep.join("configs").display()))?;
    let spec_text =
        std::fs::read(&args.spec).with_context(|| format!("reading {}", args.spec.display()))?;
    let lock = Lock::take(&sweep)?;
    let reused: BTreeMap<String, PathBuf> = needed
        .iter()
        .zip(&states)
        .filter_map(|(&i, s)| match s {
            State::Elsewhere(d) => Some((plan.runs[i].name.clone(), d.clone())),
            _ => None,
        })
        .collect();
    apr_cloud::io::write_atomic(&sweep.join("spec.toml"), &spec_text)?;
    crate::stop::install("after the current point's safe point")?;
    let threads: Vec<String> = args
        .threads
        .map(|t| vec!["--threads".to_string(), t.to_string()])
        .unwrap_or_default();
    let started = Instant::now();
    let to_train: Vec<(usize, &State)> = needed
        .iter()
        .zip(&states)
        .filter(|(_, s)| !matches!(s, State::Done | State::Elsewhere(_)))
        .map(|(&i, s)| (i, s))
        .collect();
    // Every run's resolved config, for the record and for `apr train` / `apr eval`.
    for r in plan.runs.iter().filter(|r| r.config.is_some()) {
        let text = format!(
            "# Point `{}` of the sweep `{}` ({}), resolved; written by `apr sweep`.\n{}",
            r.name,
            plan.spec.name,
            args.spec.display(),
            r.config.as_ref().expect("filtered").to_toml_string()?
        );
        apr_cloud::io::write_atomic(&config_path(&sweep, r), text.as_bytes())?;
    }
    let state_of = |i: usize| needed.iter().position(|&n| n == i).map(|k| &states[k]);
    let jobs = evaluation_jobs(&plan, &selected);
    let num_jobs = jobs.len();
    // One evaluation (skipped when its marker says it is done with these options).
    let evaluate = |k: usize, job: &Job| -> anyhow::Result<()> {
        let (folder, label, run, e) = job;
        let ev = &plan.evaluations[*e];
        let out = sweep.join(folder).join(&ev.folder);
        let mut a: Vec<String> = vec!["eval".into()];
        match run {
            Some(i) => {
                let path = encoder_path(&sweep, &plan.runs[*i], state_of(*i));
                a.extend([
                    "--no-fpfh".into(),
                    "--weights".into(),
                    format!("{label}={}", path.display()),
                ]);
            }
            None => {
                // FPFH: the dataset and pose source of the sweep's configs.
                if let Some(r) = plan.runs.iter().find(|r| r.config.is_some()) {
                    a.extend([
                        "--config".into(),
                        config_path(&sweep, r).display().to_string(),
                    ]);
                }
            }
        }
        a.extend(ev.spec.eval_args());
        a.extend(["--out".into(), out.display().to_string(), "--json".into()]);
        // `sweep-eval.json`: these options and whether the evaluation finished with them; an
        // evaluation interrupted under other options (the spec changed) starts afresh. The
        // thread count is not among them: it changes the speed, not the result.
        let marker = out.join("sweep-eval.json");
        let recorded: Option<(Vec<String>, bool)> = std::fs::read_to_string(&marker)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| {
                Some((
                    serde_json::from_value(v["args"].clone()).ok()?,
                    v["done"].as_bool()?,
                ))
            });
        let same = recorded.as_ref().is_some_and(|(r, _)| *r == a);
        if same && recorded.as_ref().is_some_and(|(_, d)| *d) && out.join("report.json").is_file() {
            return Ok(());
        }
        let resume = same && out.join(super::output::RECORDS_LOG).is_file();
        let mark = |done: bool| -> anyhow::Result<()> {
            let v = serde_json::json!({ "args": a, "done": done });
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            apr_cloud::io::write_atomic(&marker, v.to_string().as_bytes())?;
            Ok(())
        };
        mark(false)?;
        let mut a = a.clone();
        a.extend(threads.iter().cloned());
        if resume {
            a.push("--resume".into());
        }
        eprintln!(
            "\n[eval {}/{}] {label} ({folder}) under `{}`{}",
            k + 1,
            num_jobs,
            ev.folder,
            if resume { ", resuming" } else { "" }
        );
        let (code, _) = child(&lock, &a, true)?;
        if code == crate::stop::EXIT_STOPPED || crate::stop::requested() {
            write_report(&plan, &sweep, &args.spec, &reused)?;
            return Err(stopped(&args.spec, &format!("while evaluating `{folder}`")));
        }
        if code != 0 {
            bail!(
                "evaluating `{folder}` under `{}` failed (exit status {code}; its messages are \
                     above)",
                ev.folder
            );
        }
        mark(true)?;
        Ok(())
    };
    // FPFH and the models trained earlier first, then each training followed by its
    // evaluations, the report rewritten after each, so results come in as the sweep runs.
    let mut k_eval = 0;
    for (k, job) in jobs.iter().enumerate() {
        if job.2.is_none_or(|i| !to_train.iter().any(|(t, _)| *t == i)) {
            evaluate(k, job)?;
            k_eval += 1;
        }
    }
    if k_eval > 0 {
        write_report(&plan, &sweep, &args.spec, &reused)?;
    }
    for (k, &(i, s)) in to_train.iter().enumerate() {
        let r = &plan.runs[i];
        let cfg_path = config_path(&sweep, r);
        // The runs left, each at its own pace so far (else the sweep's mean), re-read now that
        // the runs trained in this process have timed steps too.
        let per_run = pace(&sweep, &plan).per_run;
        let left: Option<f64> = to_train[k..]
            .iter()
            .map(|(j, _)| {
                let idx = needed.iter().position(|n| n == j)?;
                Some(left_steps[idx].unwrap_or(0) as f64 * per_run[*j]?)
            })
            .sum();
        let eta = left.map_or(String::new(), |s| format!(", sweep ETA ~{}", duration(s)));
        eprintln!(
            "\n[{}/{}] training `{}` ({}{}){eta}",
            k + 1,
            to_train.len(),
            r.name,
            r.label,
            match s {
                State::Started(step) => format!(", resuming at step {step}"),
                _ => String::new(),
            }
        );
        let mut a: Vec<String> = vec!["train".into()];
        match s {
            State::Started(_) => {
                a.extend(["--resume".into(), run_dir(&sweep, r).display().to_string()]);
                a.extend(["--config".into(), cfg_path.display().to_string()]);
            }
            _ => {
                a.extend(["--config".into(), cfg_path.display().to_string()]);
                a.extend(["--runs-dir".into(), sweep.display().to_string()]);
            }
        }
        a.extend(threads.iter().cloned());
        let (code, _) = child(&lock, &a, false)?;
        if code == crate::stop::EXIT_STOPPED || crate::stop::requested() {
            write_report(&plan, &sweep, &args.spec, &reused)?;
            return Err(stopped(&args.spec, &format!("while training `{}`", r.name)));
        }
        if code != 0 {
            bail!(
                "training the point `{}` failed (exit status {code}; its messages are above); \
                 the points trained so far are kept",
                r.name
            );
        }
        for (j, job) in jobs.iter().enumerate() {
            if job.2 == Some(i) {
                evaluate(j, job)?;
            }
        }
        write_report(&plan, &sweep, &args.spec, &reused)?;
    }
    let written = write_report(&plan, &sweep, &args.spec, &reused)?;
    eprintln!(
        "\nsweep `{}` done in {}; tables in {}",
        plan.spec.name,
        duration(started.elapsed().as_secs_f64()),
        written.display()
    );
    Ok(())
}

/// Reads every evaluation present and writes the tables and plots; returns `report.md`.
fn write_report(
    plan: &Plan,
    sweep: &Path,
    spec_path: &Path,
    reused: &BTreeMap<String, PathBuf>,
) -> anyhow::Result<PathBuf> {
    let criterion = plan.evaluations[0].spec.criterion;
    let mut rows: Vec<Row> = Vec::new();
    // The runs, then FPFH (a `Run` without config or weights, evaluated from `fpfh/`).
    let fpfh = Run {
        name: "fpfh".into(),
        label: "FPFH".into(),
        config: None,
        weights: None,
        baseline: true,
        seed: None,
        values: Vec::new(),
    };
    for Run {
        name,
        label,
        baseline,
        seed,
        values,
        ..
    } in plan.runs.iter().chain(std::iter::once(&fpfh))
    {
        for ev in &plan.evaluations {
            let path = sweep.join(name).join(&ev.folder).join("report.json");
            let Ok(text) = std::fs::read_to_string(&path) else {
                continue;
            };
            let report = EvalReport::from_json(&text)
                .with_context(|| format!("reading {}", path.display()))?;
            let mut all_values: std::collections::BTreeMap<String, String> =
                values.iter().cloned().collect();
            all_values.extend(ev.values.iter().cloned());
            let template = Row {
                run: name.clone(),
                evaluation: ev.folder.clone(),
                model: label.clone(),
                method: String::new(),
                estimator: String::new(),
                baseline: *baseline,
                seed: *seed,
                values: all_values,
                num_pairs: 0,
                num_successful: 0,
                mean_rre_deg: None,
                mean_rte_m: None,
                bins: Vec::new(),
                partial: false,
            };
            rows.extend(table::rows_of(&report, criterion, &template));
        }
    }
    let mut md = String::new();
    use std::fmt::Write as _;
    let _ = writeln!(md, "# Sweep `{}`\n", plan.spec.name);
    if !plan.spec.description.trim().is_empty() {
        let _ = writeln!(md, "{}\n", plan.spec.description.trim());
    }
    let _ = writeln!(
        md,
        "Spec: `{}` (copied to `spec.toml`); base config `{}`; mode {}; {} points, {} runs \
         (resolved configs in `configs/`). Command: `cargo xtask sweep {}`.\n",
        spec_path.display(),
        plan.spec.base.display(),
        plan.spec.mode.name(),
        plan.points.len(),
        plan.runs.len(),
        spec_path.display()
    );
    let trained: Vec<String> = plan
        .runs
        .iter()
        .filter_map(|r| {
            let steps = planned_steps(r)?;
            let dir = reused
                .get(&r.name)
                .cloned()
                .unwrap_or_else(|| sweep.join(&r.name));
            let (secs, n) = step_timing(&dir)?;
            Some(format!(
                "`{}` {n}/{steps} steps, {:.1} s per step{}",
                r.name,
                if n > 0 { secs / n as f64 } else { 0.0 },
                reused.get(&r.name).map_or(String::new(), |d| format!(
                    " (the same config trained by another sweep: `{}`)",
                    d.display()
                ))
            ))
        })
        .collect();
    if !trained.is_empty() {
        let _ = writeln!(
            md,
            "Training (steps done / planned, mean step time): {}.\n",
            trained.join("; ")
        );
    }
    if let [only] = plan.evaluations.as_slice() {
        let _ = writeln!(
            md,
            "Evaluation: `apr eval {}` per model.\n",
            only.spec.eval_args().join(" ")
        );
    } else {
        md.push_str("Evaluations, each per model:\n\n");
        for ev in &plan.evaluations {
            let _ = writeln!(
                md,
                "- `{}`: `apr eval {}`",
                ev.folder,
                ev.spec.eval_args().join(" ")
            );
        }
        md.push('\n');
    }
    md.push_str(&table::markdown(plan, &rows, criterion));
    let mut charts = Vec::new();
    for m in [Measure::Rr, Measure::Rre, Measure::Rte] {
        for (axis, chart) in table::charts(plan, &rows, criterion, m) {
            let file = match axis {
                Some(a) => format!("{}_{a}.png", m.stem()),
                None => format!("{}.png", m.stem()),
            };
            let png = chart.render(1200, 560).encode_png()?;
            apr_cloud::io::write_atomic(&sweep.join(&file), &png)?;
            charts.push(file);
        }
    }
    let _ = writeln!(
        md,
        "\nPlots: {}.",
        charts
            .iter()
            .map(|c| format!("`{c}`"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let report_md = sweep.join("report.md");
    apr_cloud::io::write_atomic(&report_md, md.as_bytes())?;
    let axes: Vec<String> = plan
        .spec
        .axes
        .iter()
        .map(|a| a.name().to_string())
        .collect();
    apr_cloud::io::write_atomic(
        &sweep.join("results.csv"),
        table::csv(&rows, &axes).as_bytes(),
    )?;
    let json = serde_json::json!({
        "name": plan.spec.name,
        "spec": plan.spec,
        "runs": plan.runs.iter().map(|r| serde_json::json!({
            "name": r.name, "label": r.label, "baseline": r.baseline, "seed": r.seed,
            "values": r.values, "weights": r.weights,
        })).collect::<Vec<_>>(),
        "rows": rows,
    });
    apr_cloud::io::write_atomic(
        &sweep.join("report.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    Ok(report_md)
}
