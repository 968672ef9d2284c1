//! The whole method across the libraries, on data simulated in memory: simulate two drives
//! (apr-sim) → train a tiny FCGF+APR(a) with its APCs (apr-data's pairs, apr-aggregate,
//! apr-train), stopped after two steps and resumed from its checkpoint → load the encoder the
//! way inference does (apr-model) → evaluate it beside FPFH on distilled held-out pairs →
//! register the committed fixture pair with it (apr-register underneath).

use std::sync::Arc;

use apr_aggregate::{AggregateConfig, InMemorySequence};
use apr_backbone::FcgfConfig;
use apr_cloud::{PointCloud, Pose};
use apr_data::{AprPairConfig, Pair, StartFrame, Step};
use apr_model::eval::{EvalConfig, EvalMethod, PairSource, PairStatus};
use apr_model::{Encoder, ExperimentConfig, Method, RotationAxis, StageConfig};
use apr_sim::{BeamBlock, SimConfig, Simulation};
use apr_train::{NamedSource, Observer, RunOutcome, StepRecord, Trainer, TrainingData};

/// A 16-beam, 400-column, 25 m LiDAR driving `num_frames` frames through a small town.
fn drive(seed: u64, num_frames: usize) -> InMemorySequence {
    let mut cfg = SimConfig::hdl64e();
    cfg.sensor.beam_blocks = vec![BeamBlock {
        num_beams: 16,
        upper_deg: 2.0,
        lower_deg: -24.8,
    }];
    cfg.sensor.num_columns = 400;
    cfg.sensor.max_range = 25.0;
    cfg.world.num_blocks = [2, 2];
    let sim = Simulation::new(&cfg, seed, num_frames).unwrap();
    InMemorySequence {
        name: format!("sim-{seed}"),
        poses: sim.lidar_poses().to_vec(),
        frames: (0..num_frames)
            .map(|i| {
                Arc::new(PointCloud::new(
                    sim.scan(i).unwrap().cloud.positions().to_vec(),
                ))
            })
            .collect(),
    }
}

/// FCGF+APR(a) at toy size: a 16-d U-Net of 8–32 channels, ψ = 1, α = 3 m, pairs at [2, 6] m,
/// one epoch of 4 steps of 2 pairs.
fn config() -> ExperimentConfig {
    let mut c = ExperimentConfig {
        name: "e2e".to_string(),
        seed: 3,
        ..ExperimentConfig::default()
    };
    c.model.method = Method::Apr;
    c.model.encoder = FcgfConfig {
        channels: [8, 16, 16, 32],
        tr_channels: [16, 16, 16, 16],
        conv1_kernel_size: 3,
        out_channels: 16,
        ..FcgfConfig::default()
    };
    c.decoder.asymmetric.hidden_channels = vec![32];
    c.data.aggregate = AggregateConfig::with_neighbourhood(1, 3.0);
    c.data.max_range = Some(20.0);
    c.data.min_positive_pairs = 50;
    c.data.max_pairs_per_epoch = Some(8);
    c.data.augmentation.rotation_range_deg = 10.0;
    c.data.augmentation.rotation_axis = RotationAxis::Vertical;
    c.loss.contrastive.num_pos_per_batch = 256;
    c.loss.contrastive.num_hn_samples_per_batch = 128;
    c.schedule.batch_size = 2;
    c.schedule.checkpoint_every_steps = 1;
    c.schedule.stages = vec![StageConfig {
        name: "s".to_string(),
        min_distance: 2.0,
        max_distance: 6.0,
        num_epochs: 1,
    }];
    c.evaluation.hit_threshold = 1.0;
    c.evaluation.max_pairs = 4;
    c
}

/// Stops the run after `stop_after` steps (when set).
#[derive(Default)]
struct StopAfter {
    stop_after: Option<usize>,
    steps: usize,
}

impl Observer for StopAfter {
    fn on_step(&mut self, _record: &StepRecord) {
        self.steps += 1;
    }
    fn should_stop(&mut self) -> bool {
        self.stop_after.is_some_and(|n| self.steps >= n)
    }
}

/// The held-out drive as an evaluation's pair source.
struct Held(Arc<InMemorySequence>);

impl PairSource for Held {
    fn ground_truth(&mut self, pair: &Pair) -> Result<Pose, String> {
        let p = &self.0.poses;
        Ok(p[pair.t1 as usize].inverse() * p[pair.t0 as usize])
    }
    fn frame(&mut self, _sequence: &str, frame: u64) -> Result<Arc<PointCloud>, String> {
        self.0
            .frames
            .get(frame as usize)
            .cloned()
            .ok_or_else(|| format!("no frame {frame}"))
    }
}

#[test]
fn simulate_train_resume_evaluate_register() {
    let train = Arc::new(drive(21, 120));
    let held = Arc::new(drive(22, 60));
    let data = TrainingData {
        train: vec![NamedSource::new("train", train)],
        val: vec![NamedSource::new("val", held.clone())],
        ..TrainingData::default()
    };
    let config = config();

    // Uninterrupted, and stopped after 2 of the 4 steps then resumed from the checkpoint.
    let whole = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(
        config.clone(),
        data.clone(),
        Some(whole.path().to_path_buf()),
    )
    .unwrap();
    assert_eq!(
        t.run(&mut StopAfter::default()).unwrap(),
        RunOutcome::Finished
    );
    let parts = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(
        config.clone(),
        data.clone(),
        Some(parts.path().to_path_buf()),
    )
    .unwrap();
    let mut first = StopAfter {
        stop_after: Some(2),
        ..StopAfter::default()
    };
    assert_eq!(t.run(&mut first).unwrap(), RunOutcome::Stopped);
    drop(t);
    let last = parts.path().join("last.safetensors");
    let mut t = Trainer::resume(
        config.clone(),
        data,
        Some(parts.path().to_path_buf()),
        &last,
    )
    .unwrap();
    let mut second = StopAfter::default();
    assert_eq!(t.run(&mut second).unwrap(), RunOutcome::Finished);
    assert_eq!((first.steps, second.steps), (2, 2));

    // Inference loads the final encoder of each run: the resumed one describes the fixture
    // exactly as the uninterrupted one.
    let (source, target, truth) = apr_tests::fixture_pair();
    let a = Encoder::load(&whole.path().join("encoder.safetensors")).unwrap();
    let b = Encoder::load(&parts.path().join("encoder.safetensors")).unwrap();
    let (fa, fb) = (a.features(&source).unwrap(), b.features(&source).unwrap());
    assert_eq!(fa.dim, 16);
    assert!(!fa.features.is_empty() && fa.features.iter().all(|x| x.is_finite()));
    assert!(
        fa.features
            .iter()
            .zip(&fb.features)
            .all(|(x, y)| x.to_bits() == y.to_bits()),
        "the resumed run's encoder differs from the uninterrupted run's"
    );
    // Trained: the descriptors moved from the seeded initial weights.
    let initial = Encoder::random(&config).unwrap().features(&source).unwrap();
    assert_ne!(initial.features, fa.features);

    // Evaluated beside FPFH on distilled pairs of the held-out drive: every pair is a record of
    // each method, none fails to load.
    let centres: Vec<[f64; 3]> = held
        .poses
        .iter()
        .map(|p| [p.translation.x, p.translation.y, p.translation.z])
        .collect();
    let rule = AprPairConfig {
        min_distance: 2.0,
        max_distance: 6.0,
        num_per_side: 1,
        spacing: 3.0,
        start: StartFrame::Position(0),
        step: Step::Fixed(10),
        ..AprPairConfig::default()
    };
    let pairs: Vec<Pair> = apr_data::distill_apr(&centres, &rule)
        .unwrap()
        .into_iter()
        .take(3)
        .map(|d| Pair {
            sequence: "held".to_string(),
            t0: d.t0 as u64,
            t1: d.t1 as u64,
        })
        .collect();
    assert!(
        !pairs.is_empty(),
        "the held-out drive gives pairs at [2, 6] m"
    );
    let methods = [
        EvalMethod::fpfh(),
        EvalMethod::encoder("tiny APR(a)", a.clone()),
    ];
    let mut cfg = EvalConfig::default();
    cfg.ransac.max_iterations = 20_000;
    let report =
        apr_model::eval::evaluate(&methods, &pairs, &mut Held(held), &cfg, &mut ()).unwrap();
    assert_eq!(report.records.len(), pairs.len() * methods.len());
    assert!(
        report
            .records
            .iter()
            .all(|r| r.status != PairStatus::LoadFailed)
    );
    assert_eq!(report.method("tiny APR(a)").unwrap().num_pairs, pairs.len());

    // And it registers the fixture pair through the same path as `apr register --weights` (the
    // graph estimator, `apr register`'s default): an estimate whose inliers are among its
    // correspondences (a toy model need not be right).
    cfg.estimators = vec![apr_register::EstimatorKind::Graph];
    let (_, _, r) =
        apr_model::eval::register_pair(&EvalMethod::encoder("tiny", a), &source, &target, &cfg)
            .unwrap();
    assert!(r.global.num_inliers <= r.global.num_correspondences);
    let e = apr_register::pose_error(&r.estimate, &truth);
    assert!(e.rre_deg.is_finite() && e.rte_m.is_finite());
}
