//! `apr train`: train FCGF or FCGF+APR from an experiment config (`configs/*.toml`).
//!
//! ```text
//! apr train --config configs/fcgf-apr-a-synth.toml
//! apr train --resume fcgf-apr-a-synth            # continue runs/fcgf-apr-a-synth exactly
//! ```
//!
//! The run directory `runs/<name>/` (`--runs-dir` moves it) holds:
//! * `config.toml`: the resolved config (every key, defaults filled in);
//! * `git-revision`: the revision the `apr` binary was built from (`git describe --always
//!   --dirty` at build time, `build.rs`);
//! * `metrics.jsonl`: one JSON object per line, `"type"` = `step`, `validation` or `epoch`
//!   (the learning curve);
//! * `checkpoints/`: `last.safetensors` (resume point), `<stage>-best.safetensors`,
//!   `<stage>-last.safetensors`, `encoder.safetensors` (final encoder, for `apr features`).
//!
//! Relative paths in the config (`data.root`, pair lists, caches) are resolved against the
//! working directory.
//!
//! **Stopping and resuming.** The first SIGINT (Ctrl-C), SIGTERM or SIGHUP lets the step in
//! progress finish, writes `last.safetensors`, prints the resume command and exits with status
//! 130; a second one quits at once (the run then resumes from its last periodic checkpoint).
//! Every record of `metrics.jsonl` is flushed and synced to disk before each checkpoint is
//! written, and `--resume` cuts the file back to the checkpoint's step, so after any stop or
//! kill the file reads as one uninterrupted run. Temporary files of a save that a kill
//! interrupted are removed when a run starts or resumes, and a new run that fails before its
//! first step (bad `data.root`, no pairs) leaves no run folder behind.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use apr_aggregate::ApcCache;
use apr_data::{Dataset, PairList, SequenceOptions};
use apr_train::{
    Checkpoint, EpochRecord, ExperimentConfig, NamedSource, Observer, RunOutcome, StageInfo,
    StepRecord, Trainer, TrainingData, ValidationRecord,
};
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `apr train`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The experiment config (TOML). With `--resume` it may be left out (the run's own
    /// `config.toml` is used); if given it must match it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Continue a run: its name under the runs folder, or its folder.
    #[arg(long)]
    resume: Option<String>,
    /// Folder of run directories.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    /// Worker threads (default: rayon's default, `RAYON_NUM_THREADS` or one per core).
    #[arg(long)]
    threads: Option<usize>,
    /// Print a line every this many steps (loss, learning rate, step time); 0: none. Default:
    /// 10 when stderr is not a terminal (a log file), 0 on a terminal (the progress bar shows
    /// them).
    #[arg(long, value_name = "STEPS")]
    log_every: Option<u64>,
}

/// Runs `apr train`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(n) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("setting up the thread pool")?;
    }
    let (config, run_dir, resume_from) = match &args.resume {
        None => {
            let path = args
                .config
                .as_ref()
                .context("give --config FILE (or --resume RUN)")?;
            let config = super::read_config(path)?;
            let run_dir = args.runs_dir.join(&config.name);
            if run_dir
                .join("checkpoints")
                .join("last.safetensors")
                .exists()
            {
                bail!(
                    "{} already holds a run; continue it with `apr train --resume {}` or change \
                     `name` in {}",
                    run_dir.display(),
                    config.name,
                    path.display()
                );
            }
            (config, run_dir, None)
        }
        Some(run) => {
            let run_dir = if Path::new(run).is_dir() {
                PathBuf::from(run)
            } else {
                args.runs_dir.join(run)
            };
            let saved = super::read_config(&run_dir.join("config.toml"))?;
            if let Some(path) = &args.config {
                let given = super::read_config(path)?;
                if given != saved {
                    bail!(
                        "{} differs from the config the run was started with ({}); resume \
                         without --config, or start a new run",
                        path.display(),
                        run_dir.join("config.toml").display()
                    );
                }
            }
            let ck = run_dir.join("checkpoints").join("last.safetensors");
            anyhow::ensure!(
                ck.is_file(),
                "{} has no checkpoint to resume from",
                run_dir.display()
            );
            (saved, run_dir, Some(ck))
        }
    };
    config.validate()?;
    let fresh_dir = resume_from.is_none() && !run_dir.exists();
    let log_every =
        args.log_every
            .unwrap_or(if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
                0
            } else {
                10
            });
    let result = train(&config, &run_dir, resume_from.as_deref(), log_every);
    if let Err(e) = &result
        && fresh_dir
        && e.downcast_ref::<crate::stop::Stopped>().is_none()
        && !run_dir
            .join("checkpoints")
            .join("last.safetensors")
            .exists()
    {
        // Nothing was trained: leave nothing behind.
        if let Err(rm) = std::fs::remove_dir_all(&run_dir) {
            eprintln!("warning: could not remove {}: {rm}", run_dir.display());
        }
    }
    result
}

fn train(
    config: &ExperimentConfig,
    run_dir: &Path,
    resume_from: Option<&Path>,
    log_every: u64,
) -> anyhow::Result<()> {
    crate::stop::install("after this step")?;
    let checkpoints = run_dir.join("checkpoints");
    let data = open_data(config)?;
    std::fs::create_dir_all(&checkpoints)
        .with_context(|| format!("creating {}", checkpoints.display()))?;
    match apr_train::checkpoint::remove_stale_temporaries(&checkpoints) {
        Ok(removed) => {
            for p in removed {
                tracing::info!(file = %p.display(), "removed a stale temporary file");
            }
        }
        Err(e) => eprintln!("warning: {e}"),
    }
    let metrics = run_dir.join("metrics.jsonl");
    if let Some(ck) = resume_from {
        let state = Checkpoint::read(ck)?
            .state()
            .cloned()
            .context("the checkpoint holds no training state")?;
        truncate_metrics(&metrics, state.global_step)?;
    } else {
        let text = config.to_toml_string()?;
        let header = "# Resolved experiment config of this run (written by `apr train`).\n";
        apr_cloud::io::write_atomic(
            &run_dir.join("config.toml"),
            format!("{header}{text}").as_bytes(),
        )?;
        apr_cloud::io::write_atomic(&run_dir.join("git-revision"), git_revision().as_bytes())?;
        if metrics.exists() {
            std::fs::remove_file(&metrics)
                .with_context(|| format!("removing the stale {}", metrics.display()))?;
        }
    }
    let mut trainer = match resume_from {
        None => Trainer::new(config.clone(), data, Some(checkpoints.clone()))?,
        Some(ck) => Trainer::resume(config.clone(), data, Some(checkpoints.clone()), ck)?,
    };
    let (enc, dec) = trainer.model().num_parameters();
    eprintln!(
        "{}: {:?} with {} encoder and {} decoder parameters; run directory {}",
        config.name,
        config.model.method,
        enc,
        dec,
        run_dir.display()
    );
    let file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics)
        .with_context(|| format!("opening {}", metrics.display()))?;
    let mut observer = CliObserver {
        metrics: BufWriter::new(file),
        metrics_path: metrics.clone(),
        bar: None,
        error: None,
        log_every,
    };
    let outcome = trainer.run(&mut observer);
    if let Some(bar) = observer.bar.take() {
        bar.finish_and_clear();
    }
    observer.metrics.flush().context("writing metrics.jsonl")?;
    if let Some(e) = observer.error.take() {
        return Err(e);
    }
    match outcome? {
        RunOutcome::Finished => {
            let s = trainer.state();
            eprintln!(
                "done: {} steps ({} skipped as non-finite, {} pairs left out); learning curve in \
                 {}, weights in {}",
                s.global_step,
                s.num_nonfinite,
                s.num_dropped_samples,
                metrics.display(),
                checkpoints.display()
            );
        }
        RunOutcome::Stopped => {
            let s = trainer.state();
            let line = format!(
                "stopped after step {} (stage {}, epoch {}, step {} of the epoch), checkpoint in \
                 {}; continue with `apr train --resume {}`",
                s.global_step,
                s.stage,
                s.epoch + 1,
                s.step_in_epoch,
                checkpoints.join("last.safetensors").display(),
                run_dir.display()
            );
            if crate::stop::requested() {
                return Err(crate::stop::Stopped(line).into());
            }
            eprintln!("{line}");
        }
    }
    Ok(())
}

/// The git revision the binary was built from (`build.rs`), with a newline.
fn git_revision() -> String {
    format!("{}\n", env!("APR_GIT_REVISION"))
}

/// Keeps the lines of `metrics.jsonl` up to `global_step` (the resumed checkpoint's).
fn truncate_metrics(path: &Path, global_step: u64) -> anyhow::Result<()> {
    let Ok(file) = File::open(path) else {
        return Ok(());
    };
    let mut kept = String::new();
    for line in std::io::BufReader::new(file).lines() {
        let line = line.with_context(|| format!("reading {}", path.display()))?;
        let keep = serde_json::from_str::<serde_json::Value>(&line)
            .ok()
            .and_then(|v| v.get("global_step").and_then(serde_json::Value::as_u64))
            .is_some_and(|g| g <= global_step);
        if keep {
            kept.push_str(&line);
            kept.push('\n');
        }
    }
    apr_cloud::io::write_atomic(path, kept.as_bytes())?;
    Ok(())
}

fn open_data(config: &ExperimentConfig) -> anyhow::Result<TrainingData> {
    let d = &config.data;
    let options = SequenceOptions {
        pose_source: d.pose_source,
        frame_cache_capacity: d.frame_cache_capacity,
    };
    let dataset = Dataset::detect(&d.root, options)
        .with_context(|| format!("opening the dataset data.root = {}", d.root.display()))?;
    let open = |names: &[String], what: &str| -> anyhow::Result<Vec<NamedSource>> {
        names
            .iter()
            .map(|n| {
                let seq = dataset
                    .open(n)
                    .with_context(|| format!("opening {what} sequence {n}"))?;
                Ok(NamedSource::new(n.clone(), Arc::new(seq)))
            })
            .collect()
    };
    let read_list = |p: &Option<PathBuf>| -> anyhow::Result<Option<PairList>> {
        p.as_ref()
            .map(|p| {
                PairList::read(p).with_context(|| format!("reading pair list {}", p.display()))
            })
            .transpose()
    };
    let mut train_names = d.train_sequences.clone();
    let mut val_names = d.val_sequences.clone();
    let train_pairs = read_list(&d.train_pairs)?;
    let val_pairs = read_list(&d.val_pairs)?;
    // A pair list may name sequences the config does not list: open those too.
    for (list, names) in [
        (&train_pairs, &mut train_names),
        (&val_pairs, &mut val_names),
    ] {
        if let Some(l) = list {
            for p in &l.pairs {
                let c = dataset.canonical_name(&p.sequence);
                if !names.iter().any(|n| dataset.canonical_name(n) == c) {
                    names.push(p.sequence.clone());
                }
            }
        }
    }
    Ok(TrainingData {
        train: open(&train_names, "training")?,
        val: open(&val_names, "validation")?,
        train_pairs,
        val_pairs,
        apc_cache: d.apc_cache_dir.as_ref().map(ApcCache::new),
    })
}

/// Writes `metrics.jsonl` and drives the progress bar.
struct CliObserver {
    metrics: BufWriter<File>,
    metrics_path: PathBuf,
    bar: Option<ProgressBar>,
    error: Option<anyhow::Error>,
    /// A line every this many steps (0: none).
    log_every: u64,
}

impl CliObserver {
    fn write(&mut self, kind: &str, value: &impl serde::Serialize) {
        if self.error.is_some() {
            return;
        }
        let result = (|| -> anyhow::Result<()> {
            let mut v = serde_json::to_value(value)?;
            if let Some(o) = v.as_object_mut() {
                o.insert("type".to_string(), serde_json::Value::from(kind));
            }
            serde_json::to_writer(&mut self.metrics, &v)?;
            self.metrics.write_all(b"\n")?;
            Ok(())
        })();
        if let Err(e) = result {
            self.error = Some(e.context(format!("writing {}", self.metrics_path.display())));
        }
    }

    fn say(&self, line: String) {
        match &self.bar {
            Some(b) if !b.is_hidden() => b.println(line),
            _ => eprintln!("{line}"),
        }
    }
}

impl Observer for CliObserver {
    fn on_stage_start(&mut self, info: &StageInfo) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
        let total = (info.num_epochs * info.steps_per_epoch) as u64;
        let done = (info.start_epoch * info.steps_per_epoch + info.start_step) as u64;
        let bar = ProgressBar::new(total);
        bar.set_style(
            ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} steps {msg} (ETA {eta})")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_prefix(info.name.clone());
        bar.set_position(done);
        bar.reset_eta();
        self.bar = Some(bar);
        self.say(format!(
            "stage {} `{}`: {} training pairs, {} validation pairs, {} steps per epoch, {} epochs{}",
            info.index,
            info.name,
            info.num_train_pairs,
            info.num_val_pairs,
            info.steps_per_epoch,
            info.num_epochs,
            if done > 0 {
                format!(" (resuming at epoch {} step {})", info.start_epoch, info.start_step)
            } else {
                String::new()
            }
        ));
    }

    fn on_step(&mut self, r: &StepRecord) {
        self.write("step", r);
        if self.log_every > 0 && r.global_step.is_multiple_of(self.log_every) {
            let t = &r.outcome.timing;
            self.say(format!(
                "  step {} (`{}` epoch {} step {}/{}): loss {}, lr {:.2e}, {:.2} s{}",
                r.global_step,
                r.stage,
                r.epoch + 1,
                r.step + 1,
                r.num_steps,
                r.outcome
                    .loss
                    .map_or_else(|| "-".to_string(), |l| format!("{:.4}", l.total)),
                r.learning_rate,
                t.data + t.forward + t.backward + t.optimiser,
                r.outcome
                    .skipped
                    .map_or(String::new(), |s| format!(" [skipped: {s:?}]"))
            ));
        }
        if let Some(b) = &self.bar {
            let loss = r
                .outcome
                .loss
                .map_or_else(|| "-".to_string(), |l| format!("{:.4}", l.total));
            b.set_message(format!(
                "epoch {} loss {loss} lr {:.2e}{}",
                r.epoch + 1,
                r.learning_rate,
                r.outcome
                    .skipped
                    .map_or(String::new(), |s| format!(" [skipped: {s:?}]"))
            ));
            b.inc(1);
        }
    }

    fn on_validation(&mut self, r: &ValidationRecord) {
        self.write("validation", r);
        // Predator's circle-loss recall is what switches its matchability loss on.
        let circle = r
            .summary
            .circle_recall
            .map_or(String::new(), |c| format!(", circle recall {c:.3}"));
        self.say(format!(
            "  validation after epoch {}: feature-match recall {:.3}, mean hit ratio {:.3}{circle} ({} pairs, {:.1} s)",
            r.epoch,
            r.summary.feature_match_recall,
            r.summary.mean_hit_ratio,
            r.summary.num_pairs,
            r.elapsed
        ));
    }

    fn on_epoch(&mut self, r: &EpochRecord) {
        self.write("epoch", r);
        self.say(format!(
            "  epoch {}/{} of `{}`: mean loss {:.4} (metric {:.4}, Chamfer {:.4}), {} steps{}{}",
            r.epoch,
            r.num_epochs,
            r.stage,
            r.mean_loss,
            r.mean_metric_loss,
            r.mean_chamfer,
            r.num_steps,
            if r.num_skipped > 0 {
                format!(", {} skipped", r.num_skipped)
            } else {
                String::new()
            },
            if r.is_best { ", best so far" } else { "" }
        ));
        if let Err(e) = self.metrics.flush() {
            self.error = Some(
                anyhow::Error::from(e).context(format!("writing {}", self.metrics_path.display())),
            );
        }
    }

    fn before_checkpoint(&mut self) {
        if self.error.is_some() {
            return;
        }
        let synced = self
            .metrics
            .flush()
            .and_then(|()| self.metrics.get_ref().sync_data());
        if let Err(e) = synced {
            self.error = Some(
                anyhow::Error::from(e).context(format!("writing {}", self.metrics_path.display())),
            );
        }
    }

    fn should_stop(&mut self) -> bool {
        // A metrics write error stops the run at once (the checkpoint is written first), as
        // does an interrupt.
        self.error.is_some() || crate::stop::requested()
    }
}
