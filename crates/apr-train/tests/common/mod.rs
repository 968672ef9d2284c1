//! Shared fixtures: small synthetic sequences from apr-sim and a tiny experiment config.

use std::sync::{Arc, OnceLock};

use apr_aggregate::{AggregateConfig, InMemorySequence};
use apr_backbone::FcgfConfig;
use apr_cloud::PointCloud;
use apr_sim::{BeamBlock, SimConfig, Simulation};
use apr_train::{ExperimentConfig, Method, NamedSource, StageConfig, TrainingData};

/// A sparse 16-beam LiDAR (400 columns, 25 m range) driving through a small town.
pub fn sequence(seed: u64, num_frames: usize) -> InMemorySequence {
    sequence_with(seed, num_frames, 16, 400, 25.0)
}

/// [`sequence`] with another sensor resolution and range \[m\].
pub fn sequence_with(
    seed: u64,
    num_frames: usize,
    num_beams: usize,
    num_columns: usize,
    max_range: f64,
) -> InMemorySequence {
    let mut cfg = SimConfig::hdl64e();
    cfg.sensor.beam_blocks = vec![BeamBlock {
        num_beams,
        upper_deg: 2.0,
        lower_deg: -24.8,
    }];
    cfg.sensor.num_columns = num_columns;
    cfg.sensor.max_range = max_range;
    cfg.world.num_blocks = [2, 2];
    let sim = Simulation::new(&cfg, seed, num_frames).expect("simulation");
    let frames = (0..num_frames)
        .map(|i| {
            let scan = sim.scan(i).expect("scan");
            Arc::new(PointCloud::new(scan.cloud.positions().to_vec()))
        })
        .collect();
    InMemorySequence {
        name: format!("sim-{seed}"),
        poses: sim.lidar_poses().to_vec(),
        frames,
    }
}

/// A training and a validation sequence, generated once per test binary.
pub fn data() -> TrainingData {
    static SEQS: OnceLock<(Arc<InMemorySequence>, Arc<InMemorySequence>)> = OnceLock::new();
    let (train, val) =
        SEQS.get_or_init(|| (Arc::new(sequence(11, 200)), Arc::new(sequence(12, 70))));
    TrainingData {
        train: vec![NamedSource::new("train", train.clone())],
        val: vec![NamedSource::new("val", val.clone())],
        ..TrainingData::default()
    }
}

/// A tiny FCGF+APR(a) (or FCGF) experiment on [`data`]: a 16-d U-Net of 8–32 channels, ψ = 1,
/// α = 3 m, pairs at [2, 6] m, batches of 2, validation hits within 1 m.
pub fn tiny_config(method: Method, num_epochs: usize) -> ExperimentConfig {
    let mut c = ExperimentConfig {
        name: "tiny".to_string(),
        seed: 5,
        ..ExperimentConfig::default()
    };
    c.model.method = method;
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
    c.data.apc_memory_capacity = 256;
    c.data.augmentation.rotation_range_deg = 10.0;
    c.data.augmentation.rotation_axis = apr_train::RotationAxis::Vertical;
    c.loss.contrastive.num_pos_per_batch = 256;
    c.loss.contrastive.num_hn_samples_per_batch = 128;
    c.schedule.batch_size = 2;
    c.schedule.stages = vec![StageConfig {
        name: "s".to_string(),
        min_distance: 2.0,
        max_distance: 6.0,
        num_epochs,
    }];
    // All voxels, and hits within 1 m: a 16-beam scan's descriptors need many more steps than a
    // test can take to match within one voxel (0.3 m), but within 1 m recall rises in tens.
    c.evaluation.hit_threshold = 1.0;
    c.evaluation.max_pairs = 8;
    c
}
