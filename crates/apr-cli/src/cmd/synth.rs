//! `apr synth`: synthetic LiDAR sequences from `apr-sim`, written in the KITTI odometry layout
//! (HDL-64E) or the converted nuScenes layout (HDL-32E), so that the readers of real data read
//! them unchanged.
//!
//! ```text
//! apr synth --out data/synth --sequences 4 --frames 300             # sequences/00..03
//! apr synth --out data/synth-nu --sensor hdl32 --frames 80 --split train
//! apr synth --out data/synth --config my-sensor.toml --first 4      # sequences/04..
//! ```
//!
//! Sequence `k` (0-based over `--first .. --first + --sequences`) is simulated from
//! `apr_sim::sequence_seed(seed, k)`, so `--first 4 --sequences 1` writes exactly the sequence
//! 04 that `--sequences 5` would have written. The same seed gives byte-identical files on any
//! thread count.

use std::path::PathBuf;

use anyhow::{Context, bail};
use apr_sim::{SimConfig, Simulation, output, sequence_seed};
use indicatif::{ProgressBar, ProgressStyle};

/// Sensor presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Sensor {
    /// Velodyne HDL-64E as on KITTI (10 Hz); KITTI odometry layout.
    Hdl64,
    /// Velodyne HDL-32E as on nuScenes (2 Hz keyframes); converted nuScenes layout.
    Hdl32,
}

/// Arguments of `apr synth`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output root (created if absent). Existing frames of the same sequences are overwritten.
    #[arg(long)]
    out: PathBuf,
    /// Number of sequences.
    #[arg(long, default_value_t = 1)]
    sequences: usize,
    /// Index of the first sequence (folder `NN` for KITTI, `sim-NNNN` for nuScenes).
    #[arg(long, default_value_t = 0)]
    first: usize,
    /// Frames per sequence (HDL-64E: 10 per second of driving; HDL-32E: 2 per second).
    #[arg(long, default_value_t = 200)]
    frames: usize,
    /// Sensor preset; also chooses the layout.
    #[arg(long, value_enum, default_value_t = Sensor::Hdl64)]
    sensor: Sensor,
    /// A simulator config in TOML instead of the preset: any of its `[sensor]`, `[world]`,
    /// `[trajectory]`, `[traffic]` keys, the rest at the HDL-64E preset's values (unknown
    /// keys are errors).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Split folder of the nuScenes layout (HDL-32E only).
    #[arg(long, default_value = "train")]
    split: String,
    /// World seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Worker threads (default: rayon's default, `RAYON_NUM_THREADS` or one per core).
    #[arg(long)]
    threads: Option<usize>,
}

/// Runs `apr synth`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(n) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("setting up the thread pool")?;
    }
    if args.sequences == 0 {
        bail!("--sequences must be at least 1");
    }
    if args.sensor == Sensor::Hdl64 && args.first + args.sequences > 100 {
        bail!("the KITTI layout numbers sequences 00–99; --first + --sequences must be ≤ 100");
    }
    let config = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            let c: SimConfig =
                toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
            c.validate()
                .with_context(|| format!("checking {}", path.display()))?;
            c
        }
        None => match args.sensor {
            Sensor::Hdl64 => SimConfig::hdl64e(),
            Sensor::Hdl32 => SimConfig::hdl32e(),
        },
    };
    let total = (args.sequences * args.frames) as u64;
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} frames {elapsed_precise} ETA {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    let started = std::time::Instant::now();
    let mut points = 0usize;
    for k in args.first..args.first + args.sequences {
        bar.set_prefix(format!("sequence {k:02}"));
        let sim = Simulation::new(&config, sequence_seed(args.seed, k), args.frames)
            .with_context(|| format!("building sequence {k}"))?;
        let summary = match args.sensor {
            Sensor::Hdl64 => output::write_kitti_sequence(&args.out, k, &sim, |_| bar.inc(1)),
            Sensor::Hdl32 => output::write_nuscenes_log(
                &args.out,
                &args.split,
                &format!("sim-{k:04}"),
                &sim,
                |_| bar.inc(1),
            ),
        }
        .with_context(|| format!("writing sequence {k} under {}", args.out.display()))?;
        points += summary.num_points;
        bar.println(format!(
            "{}: {} frames, {:.0} points per frame",
            summary.dir.display(),
            summary.num_frames,
            summary.num_points as f64 / summary.num_frames.max(1) as f64
        ));
    }
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    println!(
        "wrote {} sequence(s), {} frames, {} points under {} in {:.1} s ({:.1} frames/s)",
        args.sequences,
        total,
        points,
        args.out.display(),
        secs,
        total as f64 / secs.max(1e-9)
    );
    Ok(())
}
