//! End-to-end behaviour of the training loop on small synthetic sequences (apr-sim): learning,
//! exact resume, atomic checkpoints under a simulated failure, non-finite steps.

mod common;

use std::path::Path;

use apr_train::checkpoint::write_atomic_with;
use apr_train::{
    Checkpoint, EpochRecord, ExperimentConfig, Method, Observer, OptimiserKind, RunOutcome,
    StepRecord, Trainer, ValidationRecord,
};
use candle_core::Tensor;

/// Collects every record; stops after `stop_after` steps when set.
#[derive(Default)]
struct Recorder {
    steps: Vec<StepRecord>,
    validations: Vec<ValidationRecord>,
    epochs: Vec<EpochRecord>,
    /// Every call in order: `step`, `validation`, `epoch`, `before`, `saved <file>`.
    events: Vec<String>,
    stop_after: Option<usize>,
}

impl Observer for Recorder {
    fn on_step(&mut self, r: &StepRecord) {
        self.steps.push(r.clone());
        self.events.push(format!("step {}", r.global_step));
    }
    fn on_validation(&mut self, r: &ValidationRecord) {
        self.validations.push(r.clone());
        self.events.push("validation".to_string());
    }
    fn on_epoch(&mut self, r: &EpochRecord) {
        self.epochs.push(r.clone());
        self.events.push("epoch".to_string());
    }
    fn before_checkpoint(&mut self) {
        self.events.push("before".to_string());
    }
    fn on_checkpoint(&mut self, path: &Path) {
        let name = path.file_name().unwrap().to_string_lossy();
        self.events.push(format!("saved {name}"));
    }
    fn should_stop(&mut self) -> bool {
        self.stop_after.is_some_and(|n| self.steps.len() >= n)
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn apr_training_lowers_the_loss_and_raises_feature_match_recall() {
    let mut config = common::tiny_config(Method::Apr, 4);
    config.data.max_pairs_per_epoch = Some(16);
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(config, common::data(), Some(dir.path().to_path_buf())).unwrap();
    let mut rec = Recorder::default();
    assert_eq!(t.run(&mut rec).unwrap(), RunOutcome::Finished);
    let losses: Vec<f64> = rec
        .steps
        .iter()
        .filter(|s| s.outcome.skipped.is_none())
        .map(|s| s.outcome.loss.unwrap().total)
        .collect();
    assert!(losses.len() >= 24, "{} steps", losses.len());
    let k = losses.len() / 4;
    let (first, last) = (mean(&losses[..k]), mean(&losses[losses.len() - k..]));
    assert!(last < first, "loss did not fall: {first} → {last}");
    // The reconstruction terms are part of the loss.
    assert!(
        rec.steps
            .iter()
            .filter_map(|s| s.outcome.loss)
            .all(|l| l.chamfer > 0.0)
    );
    let initial = &rec.validations[0];
    assert_eq!(initial.epoch, 0, "validation before training");
    let best = rec
        .validations
        .iter()
        .map(|v| v.summary.feature_match_recall)
        .fold(f64::MIN, f64::max);
    assert!(
        best > initial.summary.feature_match_recall,
        "feature-match recall did not rise above {}: {:?}",
        initial.summary.feature_match_recall,
        rec.validations
            .iter()
            .map(|v| &v.summary)
            .collect::<Vec<_>>()
    );
    assert!(
        rec.validations.last().unwrap().summary.mean_hit_ratio > initial.summary.mean_hit_ratio
    );
    // Best, last, stage-last and the encoder export are on disk and load.
    for f in ["last", "s-best", "s-last", "encoder"] {
        let p = dir.path().join(format!("{f}.safetensors"));
        let ck = Checkpoint::read(&p).unwrap();
        assert_eq!(ck.config().name, "tiny");
    }
    let last = Checkpoint::read(&dir.path().join("last.safetensors")).unwrap();
    assert!(last.state().unwrap().finished);
    assert_eq!(rec.epochs.len(), 4);
    assert!(rec.epochs.iter().any(|e| e.is_best));
}

/// Step records without the wall times (which differ between runs).
fn comparable(steps: &[StepRecord]) -> Vec<StepRecord> {
    steps
        .iter()
        .map(|s| {
            let mut s = s.clone();
            s.outcome.timing = Default::default();
            s
        })
        .collect()
}

#[test]
fn an_interrupted_and_resumed_run_takes_the_same_steps_bit_for_bit() {
    let mut config = common::tiny_config(Method::Apr, 2);
    config.data.max_pairs_per_epoch = Some(8);
    check_exact_resume(config);
}

/// The same with AdamW, whose moment estimates and step counts go through the checkpoint.
#[test]
fn an_interrupted_and_resumed_adamw_run_takes_the_same_steps_bit_for_bit() {
    let mut config = common::tiny_config(Method::Apr, 2);
    config.data.max_pairs_per_epoch = Some(8);
    config.optimiser.kind = OptimiserKind::AdamW;
    config.optimiser.learning_rate = 1e-3;
    config.optimiser.weight_decay = 1e-2;
    check_exact_resume(config);
}

fn check_exact_resume(config: ExperimentConfig) {
    let data = common::data();
    let kind = config.optimiser.kind;

    let mut full = Recorder::default();
    Trainer::new(config.clone(), data.clone(), None)
        .unwrap()
        .run(&mut full)
        .unwrap();
    assert_eq!(full.steps.len(), 8);

    let dir = tempfile::tempdir().unwrap();
    let ckdir = dir.path().to_path_buf();
    let mut first = Recorder {
        stop_after: Some(3),
        ..Recorder::default()
    };
    let mut t = Trainer::new(config.clone(), data.clone(), Some(ckdir.clone())).unwrap();
    assert_eq!(t.run(&mut first).unwrap(), RunOutcome::Stopped);
    drop(t);
    let last = ckdir.join("last.safetensors");
    let state = Checkpoint::read(&last).unwrap().state().cloned().unwrap();
    assert_eq!(
        (state.epoch, state.step_in_epoch, state.global_step),
        (0, 3, 3)
    );
    let mut second = Recorder::default();
    let mut t = Trainer::resume(config.clone(), data.clone(), Some(ckdir.clone()), &last).unwrap();
    assert_eq!(t.run(&mut second).unwrap(), RunOutcome::Finished);

    let mut joined = first.steps.clone();
    joined.extend(second.steps.clone());
    assert_eq!(comparable(&joined), comparable(&full.steps));
    // Losses equal to the bit (the comparison above is on f64 values; make it explicit).
    for (a, b) in joined.iter().zip(&full.steps) {
        let (la, lb) = (a.outcome.loss.unwrap(), b.outcome.loss.unwrap());
        assert_eq!(la.total.to_bits(), lb.total.to_bits());
        assert_eq!(a.outcome.grad_norm.to_bits(), b.outcome.grad_norm.to_bits());
    }
    assert!(first.epochs.is_empty());
    assert_eq!(second.epochs, full.epochs);
    // The final weights are identical too.
    let w = |p: &Path| Checkpoint::read(p).unwrap();
    let resumed = w(&ckdir.join("last.safetensors"));
    let mut ref_run = Trainer::new(config, data, None).unwrap();
    ref_run.run(&mut Recorder::default()).unwrap();
    // The checkpoint holds the optimiser's state under its kind's slots.
    let slots: &[&str] = match kind {
        OptimiserKind::Sgd => &["momentum"],
        _ => &["exp_avg", "exp_avg_sq", "adam_step"],
    };
    let state = resumed
        .optimiser_state(&ref_run.model().trainable_vars())
        .unwrap();
    assert!(!state.is_empty());
    assert!(
        state
            .keys()
            .all(|k| slots.contains(&k.split_once('.').unwrap().0)),
        "{:?}",
        state.keys().take(4).collect::<Vec<_>>()
    );
    for (name, var) in ref_run.model().named_vars() {
        let a: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = resumed.model_tensors()[&name]
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{name}"
        );
    }
}

#[test]
fn a_crash_while_saving_leaves_the_previous_checkpoint_loadable() {
    let mut config = common::tiny_config(Method::Fcgf, 1);
    config.data.max_pairs_per_epoch = Some(6);
    config.evaluation.validate_before_training = false;
    let data = common::data();
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(config.clone(), data.clone(), Some(dir.path().to_path_buf())).unwrap();
    let mut rec = Recorder {
        stop_after: Some(1),
        ..Recorder::default()
    };
    t.run(&mut rec).unwrap();
    let last = dir.path().join("last.safetensors");
    let before = std::fs::read(&last).unwrap();
    // A newer save dies half-way through writing the file.
    let newer = {
        let mut rec = Recorder {
            stop_after: Some(1),
            ..Recorder::default()
        };
        let mut t2 = Trainer::resume(config.clone(), data.clone(), None, &last).unwrap();
        t2.run(&mut rec).unwrap();
        apr_train::checkpoint::training_bytes(
            t2.config(),
            t2.model(),
            &apr_train::Optimiser::new(&t2.config().optimiser),
            t2.state(),
        )
        .unwrap()
    };
    assert_ne!(newer, before);
    let e = write_atomic_with(&last, |w| {
        w.write_all(&newer[..newer.len() / 2])?;
        Err(std::io::Error::other("simulated power cut"))
    })
    .unwrap_err();
    assert!(e.to_string().contains("simulated power cut"), "{e}");
    assert_eq!(std::fs::read(&last).unwrap(), before);
    // A temporary file a killed process left behind does not matter either.
    std::fs::write(
        dir.path().join(".last.safetensors.tmp999999"),
        &newer[..100],
    )
    .unwrap();
    let mut t3 = Trainer::resume(config, data, Some(dir.path().to_path_buf()), &last).unwrap();
    assert_eq!(t3.state().global_step, 1);
    assert_eq!(
        t3.run(&mut Recorder::default()).unwrap(),
        RunOutcome::Finished
    );
    // A torn file is refused with a message naming it.
    let torn = dir.path().join("torn.safetensors");
    std::fs::write(&torn, &newer[..newer.len() / 2]).unwrap();
    let e = Checkpoint::read(&torn).unwrap_err().to_string();
    assert!(e.contains("torn.safetensors"), "{e}");
}

#[test]
fn non_finite_steps_are_skipped_counted_and_stop_the_run() {
    let mut config = common::tiny_config(Method::Fcgf, 1);
    config.evaluation.validate_before_training = false;
    config.schedule.max_nonfinite_steps = 2;
    let t0 = Trainer::new(config.clone(), common::data(), None).unwrap();
    // Poison one weight: every forward pass gives NaN.
    let (name, var) = t0
        .model()
        .trainable_vars()
        .into_iter()
        .find(|(n, _)| n.ends_with("final.kernel"))
        .unwrap();
    let nan = Tensor::full(f32::NAN, var.dims(), var.device()).unwrap();
    var.set(&nan).unwrap();
    let stats_before: Vec<Vec<f32>> = t0
        .model()
        .running_stats()
        .iter()
        .map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
        .collect();
    let mut t = t0;
    let mut rec = Recorder::default();
    let e = t.run(&mut rec).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(
            e,
            apr_train::Error::NonFiniteLimit {
                count: 3,
                limit: 2,
                ..
            }
        ),
        "{msg}"
    );
    assert!(
        msg.contains("max_nonfinite_steps") && msg.contains("stage `s`"),
        "{msg}"
    );
    assert_eq!(rec.steps.len(), 3, "{name}");
    assert!(rec.steps.iter().all(|s| s.outcome.skipped.is_some()));
    // Skipped steps leave the running statistics as they were.
    let stats_after: Vec<Vec<f32>> = t
        .model()
        .running_stats()
        .iter()
        .map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
        .collect();
    assert_eq!(stats_before, stats_after);
}

/// Every record is reported before the checkpoint that covers it, so a log flushed in
/// `before_checkpoint` holds exactly what a resumed run must not repeat: the epoch record comes
/// before the epoch's `last.safetensors`, and no periodic checkpoint falls between an epoch's
/// last step and its validation.
#[test]
fn records_come_before_the_checkpoint_that_covers_them() {
    let mut config = common::tiny_config(Method::Fcgf, 2);
    config.data.max_pairs_per_epoch = Some(8);
    config.schedule.checkpoint_every_steps = 2; // 4 steps per epoch: steps 2 and 4 are multiples
    let dir = tempfile::tempdir().unwrap();
    let mut rec = Recorder::default();
    Trainer::new(config, common::data(), Some(dir.path().to_path_buf()))
        .unwrap()
        .run(&mut rec)
        .unwrap();
    let e = &rec.events;
    for (i, ev) in e.iter().enumerate() {
        if ev.starts_with("saved") && !ev.ends_with("encoder.safetensors") {
            assert_eq!(e[i - 1], "before", "{:?}", &e[..=i]);
        }
    }
    let saves_after = |step: &str| {
        let i = e.iter().position(|x| x == step).unwrap();
        e[i + 1..]
            .iter()
            .take_while(|x| !x.starts_with("step"))
            .cloned()
            .collect::<Vec<_>>()
    };
    // Step 2 (mid-epoch): the periodic checkpoint.
    assert_eq!(saves_after("step 2"), ["before", "saved last.safetensors"]);
    // Step 4 ends epoch 1: no periodic save; validation, best, the epoch record, then last.
    let end = saves_after("step 4");
    assert_eq!(end[0], "validation", "{end:?}");
    let epoch = end.iter().position(|x| x == "epoch").unwrap();
    let last = end
        .iter()
        .position(|x| x == "saved last.safetensors")
        .unwrap();
    assert!(epoch < last, "{end:?}");
    assert_eq!(
        end.iter()
            .filter(|x| *x == "saved last.safetensors")
            .count(),
        1
    );
}

/// A run whose batches never hold a usable pair stops with an error naming the setting after
/// its first epoch, instead of finishing with untrained weights.
#[test]
fn a_run_that_only_skips_fails_and_says_why() {
    let mut config = common::tiny_config(Method::Fcgf, 3);
    config.data.max_pairs_per_epoch = Some(4);
    config.evaluation.validate_before_training = false;
    config.data.min_positive_pairs = 1_000_000;
    let dir = tempfile::tempdir().unwrap();
    let mut rec = Recorder::default();
    let e = Trainer::new(
        config.clone(),
        common::data(),
        Some(dir.path().to_path_buf()),
    )
    .unwrap()
    .run(&mut rec)
    .unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(
            e,
            apr_train::Error::SkippedSteps {
                skipped: 2,
                total: 2,
                empty: 2,
                ..
            }
        ),
        "{msg}"
    );
    assert!(msg.contains("min_positive_pairs"), "{msg}");
    assert_eq!(rec.epochs.len(), 1);
    assert!(!dir.path().join("encoder.safetensors").exists());
    // With the bound at 1 the same run finishes (the old behaviour, on request).
    config.schedule.max_skipped_fraction = 1.0;
    Trainer::new(config, common::data(), None)
        .unwrap()
        .run(&mut Recorder::default())
        .unwrap();
}

/// The learning test: a regression that stops the encoder from learning fails here. A tiny
/// FCGF encoder trains on four fixed pairs (validated on the same four, no augmentation) with
/// the shipped recipe's optimiser (lr 0.5, warm-up, cosine); within 48 steps (about 15 s) the
/// hit ratio at 0.6 m must rise from its initialisation level to at least 1.6× it.
#[test]
fn fcgf_learns_to_match_a_fixed_pair_set() {
    let mut config = common::tiny_config(Method::Fcgf, 6);
    config.data.augmentation.enabled = false;
    config.optimiser.learning_rate = 0.5;
    config.optimiser.lr_schedule = apr_train::LrSchedule::Cosine;
    config.optimiser.warmup_steps = 8;
    config.optimiser.min_learning_rate = 0.005;
    config.evaluation.hit_threshold = 0.6;
    config.evaluation.num_points = 2000;
    let mut data = common::data();
    data.val = data.train.clone();
    let list = apr_data::PairList {
        comments: Vec::new(),
        pairs: [20u64, 70, 120, 170]
            .into_iter()
            .map(|t0| apr_data::Pair {
                sequence: "train".into(),
                t0,
                t1: t0 + 4,
            })
            .collect(),
        lines: Vec::new(),
    };
    // Each epoch sees every pair four times (8 steps), so that validation runs every 8 steps.
    let mut repeated = list.clone();
    repeated.pairs = (0..4).flat_map(|_| list.pairs.clone()).collect();
    data.train_pairs = Some(repeated);
    data.val_pairs = Some(list);
    let mut t = Trainer::new(config, data, None).unwrap();
    let mut rec = Recorder::default();
    assert_eq!(t.run(&mut rec).unwrap(), RunOutcome::Finished);
    assert_eq!(rec.steps.len(), 48);
    assert!(
        rec.steps.iter().all(|s| s.num_samples == 2),
        "a fixed pair was dropped: {:?}",
        rec.steps.iter().map(|s| s.num_samples).collect::<Vec<_>>()
    );
    let initial = rec.validations[0].summary.clone();
    let last = rec.validations.last().unwrap().summary.clone();
    let curve: Vec<f64> = rec
        .validations
        .iter()
        .map(|v| v.summary.mean_hit_ratio)
        .collect();
    // Measured: 0.023 → 0.046 (a plateau near 0.05 follows on these sparse 16-beam scans);
    // an optimiser, loss or gradient that stopped working stays at the initial level.
    assert!(
        last.mean_hit_ratio > 0.035 && last.mean_hit_ratio > 1.6 * initial.mean_hit_ratio,
        "hit ratio {} → {}: {curve:?}",
        initial.mean_hit_ratio,
        last.mean_hit_ratio
    );
    // And it rose steadily, not by one lucky validation.
    let k = curve.len() / 2;
    assert!(
        curve[k..].iter().all(|&h| h > 1.4 * initial.mean_hit_ratio),
        "{curve:?}"
    );
}

/// Inference (`apr_model::Encoder`) runs the encoder that training built and saved: its seeded
/// initial weights are the training model's, and `encoder.safetensors` as `save_encoder`
/// writes it loads back to the trained model's descriptors.
#[test]
fn the_inference_encoder_is_the_trained_encoder() {
    let config = common::tiny_config(Method::Apr, 1);
    let model = apr_train::Model::new(&config, &candle_core::Device::Cpu).unwrap();
    let coords: Vec<[i32; 3]> = (0..60).map(|i| [i % 5, (i / 5) % 4, i / 20]).collect();
    let ones = vec![1.0f32; coords.len()];
    let describe = |d: candle_core::Result<Tensor>| -> Vec<f32> {
        d.unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    let initial = describe(
        model
            .describe(&coords, &ones)
            .map_err(|e| candle_core::Error::Msg(e.to_string())),
    );
    let random = apr_model::Encoder::random(&config).unwrap();
    assert_eq!(
        describe(
            random
                .describe(&coords, &ones)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))
        ),
        initial,
        "seeded initial weights"
    );
    // "Train": move every weight, then save and load the encoder.
    for (_, var) in model.named_vars() {
        var.set(&(var.as_tensor() * 1.25).unwrap()).unwrap();
    }
    let trained = describe(
        model
            .describe(&coords, &ones)
            .map_err(|e| candle_core::Error::Msg(e.to_string())),
    );
    assert_ne!(trained, initial);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("encoder.safetensors");
    apr_train::checkpoint::save_encoder(&path, &config, &model).unwrap();
    let loaded = apr_model::Encoder::load(&path).unwrap();
    assert_eq!(
        describe(
            loaded
                .describe(&coords, &ones)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))
        ),
        trained,
        "encoder.safetensors"
    );
    assert_eq!(loaded.config(), &config);
}
