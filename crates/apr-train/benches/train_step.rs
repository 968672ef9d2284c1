//! One training step of FCGF (ResUNetBN2C, 32-d) + APR(a) on a pair of real KITTI frames at
//! 0.3 m (about 20k voxels each), batch 1, split into data, forward, backward and optimiser
//! (the target: ≤ 2.5 s for the whole step on 2 cores).
//!
//! Reads `../shared/data/kitti-00` (frames 10 and 20 with their APCs from ψ = 1, α = 5 m);
//! skips with a message where it is absent. `cargo bench -p apr-train --bench train_step`.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use apr_backbone::{FcgfConfig, Preset};
use apr_data::{Dataset, SequenceOptions};
use apr_train::{
    AugmentMode, ExperimentConfig, Model, NamedSource, Optimiser, PairRef, SampleOptions,
    SampleSource, rng, train_step,
};
use candle_core::Device;
use criterion::{Criterion, criterion_group, criterion_main};

fn kitti_root() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/data/kitti-00"
    ))
}

fn config() -> ExperimentConfig {
    let mut c = ExperimentConfig::default();
    c.model.encoder = FcgfConfig::preset(Preset::ResUNetBN2C, 32);
    c.schedule.batch_size = 1;
    c.data.aggregate = apr_aggregate::AggregateConfig::with_neighbourhood(1, 5.0);
    c
}

fn bench(c: &mut Criterion) {
    apr_sparse::runtime::tune();
    let root = kitti_root();
    if !root.is_dir() {
        eprintln!(
            "skipping the train-step bench: {} is absent (real KITTI frames are needed)",
            root.display()
        );
        return;
    }
    let config = config();
    let dataset = Dataset::detect(&root, SequenceOptions::default()).expect("dataset");
    let seq = dataset.open("00").expect("sequence 00");
    let sources = vec![NamedSource::new("00", Arc::new(seq))];
    let options = SampleOptions {
        voxel_size: config.data.voxel_size,
        max_range: None,
        positive_radius: config.positive_radius(),
        augmentation: config.data.augmentation.clone(),
        predator: None,
    };
    let source = SampleSource::new(
        sources,
        options,
        Some(config.data.aggregate.clone()),
        None,
        8,
    );
    let pair = PairRef {
        sequence: 0,
        t0: 10,
        t1: 20,
    };
    let draw = |i: u64| {
        let mut r = rng::stream(0, rng::Purpose::Augment, &[i]);
        source
            .sample(pair, AugmentMode::Train, Some(&mut r))
            .expect("sample")
    };
    let s = draw(0);
    eprintln!(
        "train step on KITTI 00 frames 10/20: {} + {} voxels, APCs {} + {} points, {} positives",
        s.source.coords.len(),
        s.target.coords.len(),
        s.source.apc.as_ref().map_or(0, Vec::len),
        s.target.apc.as_ref().map_or(0, Vec::len),
        s.positives.len()
    );
    let model = Model::new(&config, &Device::Cpu).expect("model");
    let mut opt = Optimiser::new(&config.optimiser);
    let lr = config.optimiser.learning_rate;
    let mut g = c.benchmark_group("train_step");
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(30));
    let mut k = 1u64;
    g.bench_function("data (augment, voxelize, positives; APCs in memory)", |b| {
        b.iter(|| {
            k += 1;
            draw(k)
        })
    });
    type Part = fn(&apr_train::StepTiming) -> f64;
    let parts: [(&str, Part); 4] = [
        ("forward (2 x encoder, decoder, losses)", |t| t.forward),
        ("backward", |t| t.backward),
        ("optimiser", |t| t.optimiser),
        ("forward + backward + optimiser", |t| {
            t.forward + t.backward + t.optimiser
        }),
    ];
    for (name, part) in parts {
        g.bench_function(name, |b| {
            b.iter_custom(|iters| {
                let mut total = 0.0;
                for i in 0..iters {
                    let mut r = rng::stream(0, rng::Purpose::Loss, &[i]);
                    let out = train_step(
                        &model,
                        &mut opt,
                        std::slice::from_ref(&s),
                        &config,
                        lr,
                        &mut r,
                    )
                    .expect("step");
                    total += part(&out.timing);
                }
                Duration::from_secs_f64(total)
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
