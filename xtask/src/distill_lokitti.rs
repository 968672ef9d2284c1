//! `cargo xtask distill-lokitti`: the LoKITTI recipe of `apr_data::LowOverlapConfig::lokitti`
//! (three APR passes, d ~ U[5, 30|40|50] m from frames 150/200/250 with a stride-11 t0 lattice,
//! then overlap ≤ 30 %) over KITTI sequences, with a progress bar and a summary of the
//! candidates seen and kept per pass and sequence.
//!
//! ```text
//! cargo xtask distill-lokitti --kitti-root /data/kitti [--sequences 8,9,10] [--max-overlap 0.3] [--out lokitti.csv]
//! ```

use std::path::PathBuf;

use anyhow::Context;
use apr_data::{
    Dataset, LowOverlapConfig, LowOverlapPass, OverlapDirection, SequenceOptions,
    distill_low_overlap,
};
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `cargo xtask distill-lokitti`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// KITTI odometry / SemanticKITTI root (holding `sequences/NN/`).
    #[arg(long)]
    kitti_root: PathBuf,
    /// Sequences (LoKITTI: the test split 8, 9, 10).
    #[arg(long, value_delimiter = ',', default_value = "8,9,10")]
    sequences: Vec<String>,
    /// Keep pairs whose overlap is at most this ratio.
    #[arg(long, default_value_t = 0.3)]
    max_overlap: f64,
    /// Upper ends of the passes' distance ranges (m); pass k starts at frame 5·d2_k.
    #[arg(long, value_delimiter = ',', default_value = "30,40,50")]
    max_dists: Vec<f64>,
    /// Lower end of every pass's range (m).
    #[arg(long, default_value_t = 5.0)]
    min_dist: f64,
    /// t0 step after an accepted candidate (frames).
    #[arg(long, default_value_t = 11)]
    stride: usize,
    /// Seed of the distance draws (ChaCha8; not numpy's stream).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Overlap voxel size (m).
    #[arg(long, default_value_t = 0.3)]
    overlap_voxel: f32,
    /// Overlap radius (m).
    #[arg(long, default_value_t = 0.3)]
    overlap_radius: f32,
    /// Overlap direction: `max` (FCGF's `compute_overlap_ratio`), `min`, `mean`,
    /// `source-to-target` (Predator's `get_overlap_ratio`) or `target-to-source`.
    #[arg(long, default_value = "max")]
    overlap_direction: OverlapDirection,
    /// Output CSV.
    #[arg(long, default_value = "lokitti.csv")]
    out: PathBuf,
}

/// Runs the recipe, writes the list and prints the summary.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let mut config = LowOverlapConfig::lokitti();
    config.passes = args
        .max_dists
        .iter()
        .map(|&d2| LowOverlapPass {
            max_distance: d2,
            start: (5.0 * d2) as usize,
        })
        .collect();
    config.min_distance = args.min_dist;
    config.stride = args.stride;
    config.pair.seed = args.seed;
    config.max_overlap = args.max_overlap;
    config.overlap.voxel_size = args.overlap_voxel;
    config.overlap.radius = args.overlap_radius;
    config.overlap.direction = args.overlap_direction;
    let dataset = Dataset::kitti(&args.kitti_root, SequenceOptions::default());
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template(
            "{bar:40} {pos}/{len} candidate pairs measured {elapsed_precise} ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let outcome = distill_low_overlap(
        &dataset,
        &args.sequences,
        &config,
        &|n| bar.inc_length(n as u64),
        &|| bar.inc(1),
    )
    .with_context(|| format!("distilling {}", args.kitti_root.display()))?;
    bar.finish_and_clear();
    outcome
        .list
        .write(&args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!("pass  sequence  candidates  kept");
    for (k, seq, seen, kept) in &outcome.counts {
        println!(
            "{:>4}  {:>8}  {:>10}  {:>4}   [{}, {}] m",
            k + 1,
            seq,
            seen,
            kept,
            config.min_distance,
            config.passes[*k].max_distance
        );
    }
    println!(
        "{}: {} of {} candidates kept (overlap <= {})",
        args.out.display(),
        outcome.num_kept(),
        outcome.num_candidates(),
        args.max_overlap
    );
    Ok(())
}
