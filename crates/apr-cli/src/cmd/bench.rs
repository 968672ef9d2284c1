//! `apr bench …`: timings of whole components on any scan, so the figures in
//! `docs/PERFORMANCE.md` can be checked on another machine.
//!
//! `apr bench fcgf SCAN [--preset bn2c|fatbn] [--voxel 0.3] [--out-dim 32] [--repeats 5]
//! [--threads N]` voxelizes the scan as FCGF does (`lib/data_loaders.py`; docs/REFERENCES.md,
//! the voxelization row), builds the FCGF encoder with seeded weights and prints the median wall
//! time of a forward pass (evaluation mode, kernel maps built from scratch as for every new scan)
//! and of a forward + backward pass (training mode, loss `Σ F ⊙ G`).
//!
//! `apr bench predator SOURCE TARGET [--preset lite|reference] [--repeats 5] [--threads N]`
//! times Predator on a pair (its descriptors need both scans): the layer-0 centroids at 0.3 m
//! and the input pyramid (neighbour limits calibrated on this pair, as training calibrates them
//! on its pairs), the forward pass, and forward + backward (loss `Σ F ⊙ G` on the descriptors
//! and both score heads), with the peak memory the process reached.
//!
//! `apr bench train-step SOURCE TARGET [--config FILE] [--gt FILE] [--source-apc FILE
//! --target-apc FILE] [--repeats 5]` times one training step on a pair of scans, split as in
//! `docs/PERFORMANCE.md`: data (augmentation, voxelization, positive pairs), forward (encoder on
//! both key frames, decoder, losses), backward, optimiser. Without `--config` it is the issue's
//! reference setting: FCGF ResUNetBN2C 32-d + APR(a) with the paper's defaults, batch 1.
//! `--gt` holds `target_from_source` as 12 or 16 numbers (row-major 3 × 4 or 4 × 4; identity if
//! absent). Without APC files each key frame stands in for its own APC (the step then costs
//! slightly less than with a real 7-frame APC; the printout says so). It ends with the process's
//! peak memory. A Predator config times a Predator step (neighbour limits calibrated on the
//! pair).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use apr_backbone::{Fcgf, FcgfConfig, Preset};
use apr_sparse::{SparseTensor, seeded_var_builder};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

/// Arguments of `apr bench`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    target: Target,
}

#[derive(Debug, clap::Subcommand)]
enum Target {
    /// Median forward and forward + backward time of the FCGF encoder on one scan.
    Fcgf(FcgfArgs),
    /// Median time of one training step on a pair of scans, split into its parts.
    TrainStep(TrainStepArgs),
    /// Median pyramid, forward and forward + backward time of Predator on a pair of scans.
    Predator(PredatorArgs),
}

/// Arguments of `apr bench predator`.
#[derive(Debug, clap::Args)]
struct PredatorArgs {
    /// Source scan (any point-cloud format).
    source: PathBuf,
    /// Target scan.
    target: PathBuf,
    /// Network: `lite` (first 64 channels, GNN 128) or `reference` (Predator's KITTI network).
    #[arg(long, default_value = "lite")]
    preset: String,
    /// Timed repetitions of each measurement (after one warm-up run).
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Worker threads (default: rayon's default).
    #[arg(long)]
    threads: Option<usize>,
}

/// Arguments of `apr bench train-step`.
#[derive(Debug, clap::Args)]
struct TrainStepArgs {
    /// Source key frame (any point-cloud format).
    source: PathBuf,
    /// Target key frame.
    target: PathBuf,
    /// Experiment config (TOML, as for `apr train`); default: BN2C 32-d + APR(a), batch 1.
    #[arg(long)]
    config: Option<PathBuf>,
    /// `target_from_source`: a text file of 12 or 16 numbers (row-major); default identity.
    #[arg(long)]
    gt: Option<PathBuf>,
    /// The source key frame's APC (APR only; default: the key frame itself).
    #[arg(long, requires = "target_apc")]
    source_apc: Option<PathBuf>,
    /// The target key frame's APC.
    #[arg(long, requires = "source_apc")]
    target_apc: Option<PathBuf>,
    /// Timed steps (after one warm-up step).
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Worker threads (default: rayon's default).
    #[arg(long)]
    threads: Option<usize>,
}

/// Arguments of `apr bench fcgf`.
#[derive(Debug, clap::Args)]
struct FcgfArgs {
    /// The scan (any format `apr info` reads, e.g. KITTI `.bin`).
    scan: PathBuf,
    /// Network variant: `bn2c` (ResUNetBN2C, FCGF on KITTI) or `fatbn` (ResUNetFatBN, APR).
    #[arg(long, default_value = "bn2c")]
    preset: String,
    /// Voxel size in metres.
    #[arg(long, default_value_t = 0.3)]
    voxel: f32,
    /// Descriptor dimension.
    #[arg(long, default_value_t = 32)]
    out_dim: usize,
    /// Timed repetitions of each measurement (after one warm-up run).
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Worker threads (default: rayon's default, `RAYON_NUM_THREADS` or one per core).
    #[arg(long)]
    threads: Option<usize>,
}

/// Runs the chosen benchmark.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.target {
        Target::Fcgf(a) => with_threads(a.threads, || fcgf(a)),
        Target::Predator(a) => with_threads(a.threads, || predator(a)),
        Target::TrainStep(a) => with_threads(a.threads, || train_step(a)),
    }
}

/// Runs `f` in a pool of `threads` workers (rayon's default pool when `None`).
fn with_threads(
    threads: Option<usize>,
    f: impl FnOnce() -> anyhow::Result<()> + Send,
) -> anyhow::Result<()> {
    match threads {
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .context("building the thread pool")?
            .install(f),
        None => f(),
    }
}

fn read_pose(path: &std::path::Path) -> anyhow::Result<apr_cloud::Pose> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .with_context(|| format!("{}: `{t}` is not a number", path.display()))
        })
        .collect::<anyhow::Result<_>>()?;
    anyhow::ensure!(
        v.len() == 12 || v.len() == 16,
        "{}: {} numbers; a pose is 12 (3 × 4) or 16 (4 × 4)",
        path.display(),
        v.len()
    );
    let m = nalgebra::Matrix4::from_fn(|r, c| {
        if r < 3 {
            v[r * 4 + c]
        } else if c == 3 {
            1.0
        } else {
            0.0
        }
    });
    let rot = nalgebra::Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
    let err = (rot.matrix() - m.fixed_view::<3, 3>(0, 0)).abs().max();
    anyhow::ensure!(
        err < 1e-4,
        "{}: the 3 × 3 block is not a rotation (off by {err:.1e})",
        path.display()
    );
    Ok(apr_cloud::Pose::from_parts(
        nalgebra::Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

fn train_step(a: TrainStepArgs) -> anyhow::Result<()> {
    use apr_train::{AugmentMode, ExperimentConfig, Model, Optimiser, PairRef, SampleOptions, rng};
    anyhow::ensure!(a.repeats > 0, "--repeats must be at least 1");
    let config = match &a.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let c = ExperimentConfig::from_toml_str(&text, &p.display().to_string())?;
            c.validate()?;
            c
        }
        None => {
            let mut c = ExperimentConfig::default();
            c.model.encoder = FcgfConfig::preset(Preset::ResUNetBN2C, 32);
            c.schedule.batch_size = 1;
            c
        }
    };
    let read =
        |p: &PathBuf| apr_cloud::io::read(p).with_context(|| format!("reading {}", p.display()));
    let (source, target) = (read(&a.source)?, read(&a.target)?);
    let gt = match &a.gt {
        Some(p) => read_pose(p)?,
        None => apr_cloud::Pose::identity(),
    };
    let apcs = match (&a.source_apc, &a.target_apc) {
        (Some(s), Some(t)) => Some((read(s)?, read(t)?)),
        _ => None,
    };
    let predator = (config.backbone() == apr_model::Backbone::Predator).then(|| {
        apr_train::data::PredatorSampleOptions {
            network: config.model.predator.clone(),
            settings: config.predator.clone(),
            limits: None,
        }
    });
    let mut options = SampleOptions {
        voxel_size: config.data.voxel_size,
        max_range: config.data.max_range,
        positive_radius: config.positive_radius(),
        augmentation: config.data.augmentation.clone(),
        predator,
    };
    let pair = PairRef {
        sequence: 0,
        t0: 0,
        t1: 1,
    };
    let apr = config.is_apr();
    // Predator: the neighbour limits calibrated on this pair alone (training calibrates on
    // its training pairs), so the timed pyramid is cut as a trained model's would be.
    let limits = match options.predator.as_mut() {
        Some(p) => {
            let cal = &config.predator.calibration;
            let layers = p.network.num_layers;
            p.limits = Some(cal.uncut_limits(layers));
            let s = apr_train::data::prepare_predator_sample(
                pair,
                &source,
                &target,
                None,
                &gt,
                config.data.max_range,
                p,
                AugmentMode::None,
                None,
            )?;
            let input = s
                .predator
                .context("a scan has no point left after the range cut and the grid")?;
            let mut hist = cal.histograms(layers);
            hist.add(&input.pyramid)?;
            let limits = cal.limits(&hist);
            p.limits = Some(limits.clone());
            Some(limits)
        }
        None => None,
    };
    let draw = |i: u64| -> anyhow::Result<(apr_train::Sample, Duration)> {
        let mut r = rng::stream(config.seed, rng::Purpose::Augment, &[i]);
        let t = Instant::now();
        let apc_refs = if apr {
            Some(match &apcs {
                Some((s, t)) => (s, t),
                None => (&source, &target),
            })
        } else {
            None
        };
        let s = apr_train::prepare_either(
            pair,
            &source,
            &target,
            apc_refs,
            &gt,
            &options,
            AugmentMode::Train,
            Some(&mut r),
        )?;
        Ok((s, t.elapsed()))
    };
    let mut model = Model::new(&config, &Device::Cpu)?;
    model.set_neighbor_limits(limits.clone());
    let mut opt = Optimiser::new(&config.optimiser);
    // The peak rate of the first stage (after any warm-up).
    let lr = config.optimiser.learning_rate;
    let mut parts: [Vec<f64>; 5] = Default::default();
    let mut first = None;
    for i in 0..=a.repeats {
        let (s, data) = draw(i as u64)?;
        let mut r = rng::stream(config.seed, rng::Purpose::Loss, &[i as u64]);
        let out = apr_train::train_step(
            &model,
            &mut opt,
            std::slice::from_ref(&s),
            &config,
            lr,
            &mut r,
        )?;
        if i == 0 {
            first = Some((
                s.source.points.len(),
                s.target.points.len(),
                s.positives.len(),
            ));
            continue; // warm-up
        }
        let t = &out.timing;
        let data = data.as_secs_f64();
        for (k, v) in [
            data,
            t.forward,
            t.backward,
            t.optimiser,
            data + t.forward + t.backward + t.optimiser,
        ]
        .into_iter()
        .enumerate()
        {
            parts[k].push(v);
        }
    }
    let (ns, nt, np) = first.expect("one warm-up step ran");
    let (enc_params, _) = model.num_parameters();
    let grid = match config.backbone() {
        apr_model::Backbone::Fcgf => config.data.voxel_size,
        apr_model::Backbone::Predator => config.model.predator.first_subsampling,
    };
    if let Some(l) = &limits {
        println!("neighbour limits (calibrated on this pair): {l:?}");
    }
    println!(
        "{} + {}: {ns} + {nt} voxels at {} m, {np} positive pairs; {:?} ({} encoder parameters){}; {} threads; {} repeats",
        a.source.display(),
        a.target.display(),
        grid,
        config.model.method,
        enc_params,
        match (apr, apcs.is_some()) {
            (true, true) => " + decoder, APCs from files",
            (true, false) => " + decoder, each key frame as its own APC",
            _ => "",
        },
        rayon::current_num_threads(),
        a.repeats
    );
    for (name, v) in ["data", "forward", "backward", "optimiser", "step (all)"]
        .iter()
        .zip(parts.iter_mut())
    {
        v.sort_by(f64::total_cmp);
        println!("{name:<12} median {:8.1} ms", v[v.len() / 2] * 1e3);
    }
    if let Some(m) = peak_memory_mib() {
        println!("peak memory  {m:8.0} MiB");
    }
    Ok(())
}

/// `repeats` wall times of `f`, after one warm-up call.
fn timed(repeats: usize, f: &dyn Fn() -> anyhow::Result<()>) -> anyhow::Result<Vec<Duration>> {
    f()?;
    (0..repeats)
        .map(|_| {
            let t = Instant::now();
            f()?;
            Ok(t.elapsed())
        })
        .collect()
}

fn median(mut t: Vec<Duration>) -> Duration {
    t.sort();
    t[t.len() / 2]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn fcgf(a: FcgfArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.repeats > 0, "--repeats must be at least 1");
    let preset: Preset = a.preset.parse()?;
    let cloud =
        apr_cloud::io::read(&a.scan).with_context(|| format!("reading {}", a.scan.display()))?;
    let q = apr_cloud::voxel::quantize(cloud.positions(), a.voxel).context("voxelizing")?;
    anyhow::ensure!(
        q.len() >= 2,
        "{}: fewer than 2 voxels at {} m",
        a.scan.display(),
        a.voxel
    );
    let config = FcgfConfig::preset(preset, a.out_dim);
    let varmap = VarMap::new();
    let dev = Device::Cpu;
    let net = Fcgf::new(&config, seeded_var_builder(&varmap, 0, DType::F32, &dev))?;
    let grad = Tensor::ones((q.len(), a.out_dim), DType::F32, &dev)?;
    let forward = || -> anyhow::Result<()> {
        let x = SparseTensor::ones(&q.coords, &dev)?;
        net.forward(&x, false)?;
        Ok(())
    };
    let forward_backward = || -> anyhow::Result<()> {
        let x = SparseTensor::ones(&q.coords, &dev)?;
        let y = net.forward(&x, true)?;
        (y.features() * &grad)?.sum_all()?.backward()?;
        Ok(())
    };
    let time = |f: &dyn Fn() -> anyhow::Result<()>| timed(a.repeats, f);
    let tf = time(&forward)?;
    let tfb = time(&forward_backward)?;
    println!(
        "{}: {} points -> {} voxels at {} m; {:?} {}-d ({} parameters); {} threads; {} repeats",
        a.scan.display(),
        cloud.len(),
        q.len(),
        a.voxel,
        preset,
        a.out_dim,
        config.num_parameters(),
        rayon::current_num_threads(),
        a.repeats
    );
    println!("forward           median {:8.1} ms", ms(median(tf)));
    println!("forward+backward  median {:8.1} ms", ms(median(tfb)));
    Ok(())
}

/// Peak resident memory of this process \[MiB\] (`VmHWM` of `/proc/self/status`), where the
/// system reports it.
fn peak_memory_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn predator(a: PredatorArgs) -> anyhow::Result<()> {
    use apr_backbone::predator::{Predator, PredatorConfig, PredatorPreset};
    anyhow::ensure!(a.repeats > 0, "--repeats must be at least 1");
    let preset = match a.preset.as_str() {
        "lite" => PredatorPreset::Lite,
        "reference" => PredatorPreset::Reference,
        other => anyhow::bail!("--preset {other}: expected `lite` or `reference`"),
    };
    let config = PredatorConfig::preset(preset);
    let read =
        |p: &PathBuf| apr_cloud::io::read(p).with_context(|| format!("reading {}", p.display()));
    let (source, target) = (read(&a.source)?, read(&a.target)?);
    let grid = config.first_subsampling;
    let s = apr_model::predator::layer0_points(&source, grid, None)?;
    let t = apr_model::predator::layer0_points(&target, grid, None)?;
    let calibration = apr_model::predator::CalibrationConfig::default();
    let full = apr_model::features::predator_pyramid(
        &s,
        &t,
        &config,
        Some(&calibration.uncut_limits(config.num_layers)),
    )?;
    let mut cal = calibration.histograms(config.num_layers);
    cal.add(&full)?;
    let limits = calibration.limits(&cal);
    let varmap = VarMap::new();
    let dev = Device::Cpu;
    let net = Predator::new(&config, seeded_var_builder(&varmap, 0, DType::F32, &dev))?;
    let pyramid = || apr_model::features::predator_pyramid(&s, &t, &config, Some(&limits));
    let time = |f: &dyn Fn() -> anyhow::Result<()>| timed(a.repeats, f);
    let tp = time(&|| {
        pyramid()?;
        Ok(())
    })?;
    let p = pyramid()?;
    let forward = || -> anyhow::Result<()> {
        apr_model::features::run_predator(&net, &p)?;
        Ok(())
    };
    let forward_backward = || -> anyhow::Result<()> {
        let out = apr_model::features::run_predator(&net, &p)?;
        let g = Tensor::ones(out.features.dims(), DType::F32, &dev)?;
        let loss = ((out.features * &g)?.sum_all()?
            + out.overlap_logits.sum_all()?
            + out.saliency_logits.sum_all()?)?;
        loss.backward()?;
        Ok(())
    };
    let tf = time(&forward)?;
    let tfb = time(&forward_backward)?;
    let params: usize = apr_sparse::checkpoint::num_trainable_parameters(&varmap);
    println!(
        "{} + {}: {} + {} layer-0 points at {grid} m, layers {:?} points, neighbour limits {limits:?} (calibrated on this pair); {:?} ({params} parameters); {} threads; {} repeats",
        a.source.display(),
        a.target.display(),
        s.len(),
        t.len(),
        p.layers.iter().map(|l| l.points.len()).collect::<Vec<_>>(),
        preset,
        rayon::current_num_threads(),
        a.repeats
    );
    println!("pyramid           median {:8.1} ms", ms(median(tp)));
    println!(
        "forward           median {:8.1} ms (the pair)",
        ms(median(tf))
    );
    println!(
        "forward+backward  median {:8.1} ms (the pair)",
        ms(median(tfb))
    );
    if let Some(m) = peak_memory_mib() {
        println!("peak memory       {m:8.0} MiB");
    }
    Ok(())
}
