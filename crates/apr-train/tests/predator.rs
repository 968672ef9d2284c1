//! Predator and Predator+APR(a) through the one training loop: the neighbour calibration, the
//! circle / overlap / matchability losses with the reconstruction terms, the matchability
//! switch, exact resume, and the trained model at inference (pair descriptors, the scored
//! sampling, registration).

mod common;

use apr_backbone::predator::PredatorConfig;
use apr_model::eval::{EvalConfig, EvalMethod, register_pair};
use apr_train::{
    Checkpoint, ExperimentConfig, Method, Observer, RunOutcome, StepRecord, Trainer,
    ValidationRecord,
};

#[derive(Default)]
struct Recorder {
    steps: Vec<StepRecord>,
    validations: Vec<ValidationRecord>,
    stop_after: Option<usize>,
}

impl Observer for Recorder {
    fn on_step(&mut self, r: &StepRecord) {
        self.steps.push(r.clone());
    }
    fn on_validation(&mut self, r: &ValidationRecord) {
        self.validations.push(r.clone());
    }
    fn should_stop(&mut self) -> bool {
        self.stop_after.is_some_and(|n| self.steps.len() >= n)
    }
}

/// A three-layer KPFCNN of 16 channels on the tiny synthetic sequences, one pair per step.
fn tiny_predator(method: Method, num_epochs: usize) -> ExperimentConfig {
    let mut c = common::tiny_config(method, num_epochs);
    c.model.predator = PredatorConfig {
        first_channels: 16,
        final_channels: 16,
        num_layers: 3,
        gnn_channels: 16,
        ..PredatorConfig::default()
    };
    c.schedule.batch_size = 1;
    c.data.max_pairs_per_epoch = Some(4);
    c.data.aggregate.voxelization = apr_aggregate::Voxelization::Centroid;
    c.predator.circle.max_points = 128;
    c.predator.calibration.min_samples = 300;
    c.predator.calibration.max_pairs = 8;
    c.optimiser.learning_rate = 0.01;
    c.optimiser.momentum = 0.9;
    c.loss.chamfer_weight = 1e-3;
    c.loss.offset_weight = 1e-5;
    c.evaluation.max_pairs = 3;
    c
}

#[test]
fn predator_apr_trains_resumes_exactly_and_registers_with_its_scores() {
    let config = tiny_predator(Method::PredatorApr, 2);
    let data = common::data();
    let dir = tempfile::tempdir().unwrap();
    let ckdir = dir.path().to_path_buf();
    let mut full = Recorder::default();
    let mut t = Trainer::new(config.clone(), data.clone(), Some(ckdir.clone())).unwrap();
    assert_eq!(t.run(&mut full).unwrap(), RunOutcome::Finished);
    assert_eq!(full.steps.len(), 8);
    let limits = t.model().neighbor_limits().unwrap().to_vec();
    assert_eq!(limits.len(), 3);
    assert!(limits.iter().all(|&l| l >= 1), "{limits:?}");
    for s in &full.steps {
        assert!(s.outcome.skipped.is_none(), "{s:?}");
        let l = s.outcome.loss.unwrap();
        let p = s.outcome.predator.unwrap();
        assert!(
            l.total.is_finite() && p.circle > 0.0 && p.overlap > 0.0,
            "{l:?} {p:?}"
        );
        assert!(
            l.chamfer > 0.0 && l.offset_l2 > 0.0,
            "the decoder is trained: {l:?}"
        );
        assert!(p.num_correspondences >= 50.0);
        // The metric loss is the circle and overlap terms while the matchability term is off.
        if p.matchability_weight == 0.0 {
            assert!(
                (l.metric - (p.circle + p.overlap)).abs() < 1e-4,
                "{l:?} {p:?}"
            );
        }
    }
    // Validation reports Predator's recall beside the feature-match recall.
    assert!(
        full.validations
            .iter()
            .all(|v| v.summary.circle_recall.is_some())
    );

    // Stop after 3 steps, resume: the same steps bit for bit.
    let dir2 = tempfile::tempdir().unwrap();
    let ck2 = dir2.path().to_path_buf();
    let mut first = Recorder {
        stop_after: Some(3),
        ..Recorder::default()
    };
    let mut t = Trainer::new(config.clone(), data.clone(), Some(ck2.clone())).unwrap();
    assert_eq!(t.run(&mut first).unwrap(), RunOutcome::Stopped);
    drop(t);
    let last = ck2.join("last.safetensors");
    assert_eq!(
        Checkpoint::read(&last).unwrap().neighbor_limits(),
        Some(&limits[..])
    );
    let mut second = Recorder::default();
    let mut t = Trainer::resume(config.clone(), data.clone(), Some(ck2), &last).unwrap();
    assert_eq!(t.run(&mut second).unwrap(), RunOutcome::Finished);
    let mut joined = first.steps.clone();
    joined.extend(second.steps);
    assert_eq!(joined.len(), full.steps.len());
    for (a, b) in joined.iter().zip(&full.steps) {
        let (la, lb) = (a.outcome.loss.unwrap(), b.outcome.loss.unwrap());
        assert_eq!(
            la.total.to_bits(),
            lb.total.to_bits(),
            "step {}",
            a.global_step
        );
        assert_eq!(a.outcome.grad_norm.to_bits(), b.outcome.grad_norm.to_bits());
    }

    // Inference: the encoder export carries the limits and describes pairs only.
    let enc = apr_model::Encoder::load(&ckdir.join("encoder.safetensors")).unwrap();
    assert!(enc.describes_pairs());
    let seq = common::sequence(12, 30);
    let (s, tg) = (&seq.frames[10], &seq.frames[14]);
    assert!(enc.features(s).is_err(), "a Predator scan needs its pair");
    let (fs, ft) = enc.pair_features(s, tg).unwrap();
    assert_eq!(fs.dim, 16);
    assert_eq!(fs.features.len(), fs.points.len() * 16);
    for row in fs.features.chunks(16) {
        let n: f32 = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-4, "unit descriptors: {n}");
    }
    let scores = fs.scores.as_ref().unwrap();
    assert_eq!(scores.len(), fs.points.len());
    assert!(scores.iter().all(|v| (0.0..=1.0).contains(v)));
    assert_eq!(ft.scores.as_ref().unwrap().len(), ft.points.len());
    // The descriptors of a scan depend on its partner (cross-attention).
    let (other, _) = enc.pair_features(s, &seq.frames[20]).unwrap();
    assert_ne!(other.features, fs.features);
    // Registration through the evaluation path (points sampled by score beyond 5000).
    let mut cfg = EvalConfig::default();
    cfg.ransac.max_iterations = 20_000;
    let method = EvalMethod::encoder("Predator+APR(a)", enc.clone());
    let (ds, dt, r) = register_pair(&method, s, tg, &cfg).unwrap();
    assert_eq!(ds.scored.as_ref().unwrap().num_points, 5000);
    assert!(r.num_matched_points[0] <= ds.points.len());
    assert_eq!(dt.points.len(), ft.points.len());
}

#[test]
fn the_matchability_loss_switches_on_with_the_validation_recall() {
    let mut config = tiny_predator(Method::Predator, 2);
    // Any recall is above −1: on after the first epoch's validation. The validation before
    // training does not switch it (the reference switches after epochs).
    config.predator.saliency_recall_threshold = -1.0;
    config.data.max_pairs_per_epoch = Some(2);
    let dir = tempfile::tempdir().unwrap();
    let mut rec = Recorder::default();
    let mut t = Trainer::new(
        config.clone(),
        common::data(),
        Some(dir.path().to_path_buf()),
    )
    .unwrap();
    t.run(&mut rec).unwrap();
    let weights: Vec<f64> = rec
        .steps
        .iter()
        .map(|s| s.outcome.predator.unwrap().matchability_weight)
        .collect();
    assert_eq!(weights, [0.0, 0.0, 1.0, 1.0]);
    let last = Checkpoint::read(&dir.path().join("last.safetensors")).unwrap();
    assert!(last.state().unwrap().saliency_on);
    // The stage's best is by circle recall (the reference's `model_best_recall.pth`).
    let best_recall = rec
        .validations
        .iter()
        .filter(|v| v.epoch > 0)
        .map(|v| v.summary.circle_recall.unwrap())
        .fold(f64::NEG_INFINITY, f64::max);
    let stage = &config.schedule.stages[0].name;
    let best = Checkpoint::read(&dir.path().join(format!("{stage}-best.safetensors"))).unwrap();
    assert_eq!(best.state().unwrap().best_metric, Some(best_recall));
    // A second stage starts with it off again (the reference's finetune launch is a fresh
    // trainer) and its own first validation turns it back on.
    let mut two = config.clone();
    let first = two.schedule.stages[0].clone();
    two.schedule.stages = vec![
        first.clone(),
        apr_model::config::StageConfig {
            name: "finetune".into(),
            ..first
        },
    ];
    let mut rec = Recorder::default();
    Trainer::new(two, common::data(), None)
        .unwrap()
        .run(&mut rec)
        .unwrap();
    let weights: Vec<f64> = rec
        .steps
        .iter()
        .map(|s| s.outcome.predator.unwrap().matchability_weight)
        .collect();
    assert_eq!(weights, [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0]);
    // A threshold no recall reaches keeps it off.
    config.predator.saliency_recall_threshold = 1.0;
    let mut rec = Recorder::default();
    Trainer::new(config, common::data(), None)
        .unwrap()
        .run(&mut rec)
        .unwrap();
    assert!(
        rec.steps
            .iter()
            .all(|s| s.outcome.predator.unwrap().matchability_weight == 0.0)
    );
}

#[test]
fn predator_configs_are_checked_before_anything_trains() {
    let mut c = tiny_predator(Method::PredatorApr, 1);
    c.decoder.architecture = apr_decoder::Architecture::Symmetric;
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("decoder.architecture"), "{e}");
    let mut c = tiny_predator(Method::Predator, 1);
    c.model.predator.first_channels = 12;
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("model.predator.first_channels"), "{e}");
    let mut c = tiny_predator(Method::Predator, 1);
    c.predator.circle.pos_radius = -1.0;
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("predator.circle.pos_radius"), "{e}");
    let e = ExperimentConfig::from_toml_str("[predator]\noverlap = 0.45", "<t>").unwrap_err();
    assert!(e.to_string().contains("overlap"), "{e}");
}
