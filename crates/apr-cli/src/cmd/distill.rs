//! `apr distill`: pair lists for any distance range and dataset (APR's rule, FCGF's fixed
//! 10 m rule, optionally the ≤ 30 % overlap filter), and `--check LIST` to see which frames of a
//! list a dataset root lacks.
//!
//! ```text
//! apr distill --root /data/kitti --split test --min-dist 5 --max-dist 20 --out kitti_5_20.csv
//! apr distill --root /data/kitti --sequences 8 --rule fixed --poses odometry --out fcgf_10m.csv
//! apr distill --root /data/nuscenes-kitti --split test --min-dist 10 --max-dist 20 --max-overlap 0.3
//! apr distill --root /data/kitti --check datasets/lokitti_50.csv
//! ```

use std::path::PathBuf;

use anyhow::{Context, bail};
use apr_data::{
    AprPairConfig, CentreSource, Dataset, FixedDistanceConfig, OverlapConfig, OverlapDirection,
    PairList, PairRule, PoseSource, SequenceOptions, Split, Splits, StartFrame, Step, check_pairs,
    distill_dataset, sequence_overlaps,
};

/// Which distillation rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Rule {
    /// APR: d ~ U[d1, d2] per iteration, last frame not exceeding d, full APC neighbourhoods.
    Apr,
    /// FCGF / Predator: the last frame within `--max-dist` (default 10 m), window 100 frames.
    Fixed,
}

/// Pose sources of the KITTI layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Poses {
    /// SemanticKITTI `poses.txt` + `calib.txt` `Tr` (APR).
    SemanticKitti,
    /// Official `poses/NN.txt` + the sequence's `Tr`.
    Odometry,
    /// Official `poses/NN.txt` + FCGF's hard-coded velodyne→cam0 matrix.
    OdometryFcgfCalib,
}

/// Arguments of `apr distill`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset root (`sequences/NN/…` for KITTI and synthetic data, `<split>/sequences/<log>/…`
    /// for converted nuScenes; detected). `--dataset` is the same flag, as in `apr eval`.
    #[arg(long, visible_alias = "dataset")]
    root: PathBuf,
    /// Sequences, comma-separated (KITTI: `8` or `08`); default: the split's.
    #[arg(long, value_delimiter = ',')]
    sequences: Vec<String>,
    /// Split whose sequences to use when `--sequences` is absent (KITTI: 00–05 / 06–07 / 08–10;
    /// converted nuScenes: the split folder).
    #[arg(long, default_value = "test")]
    split: String,
    /// Check this pair list against the root instead of distilling: report missing frames.
    #[arg(long, conflicts_with_all = ["out", "sequences"])]
    check: Option<PathBuf>,
    /// Distillation rule.
    #[arg(long, value_enum, default_value_t = Rule::Apr)]
    rule: Rule,
    /// d1, lower end of the distance range in metres (APR rule).
    #[arg(long, default_value_t = 5.0)]
    min_dist: f64,
    /// d2, upper end of the distance range in metres (APR rule; the fixed rule's distance,
    /// default 10).
    #[arg(long)]
    max_dist: Option<f64>,
    /// Both ends at once, `d1,d2` in metres, as `apr eval --range` (instead of `--min-dist`
    /// and `--max-dist`).
    #[arg(long, value_parser = super::eval::parse_range, conflicts_with_all = ["min_dist", "max_dist"])]
    range: Option<(f64, f64)>,
    /// ψ, non-key frames per side required around both frames.
    #[arg(long, default_value_t = 3)]
    psi: usize,
    /// α, spacing of the non-key frames in metres.
    #[arg(long, default_value_t = 10.0)]
    alpha: f64,
    /// Do not require full APC neighbourhoods.
    #[arg(long)]
    no_neighbourhood: bool,
    /// Start position (default: the reference's min(5·ψ·α, N/2); the fixed rule: 0).
    #[arg(long)]
    start: Option<usize>,
    /// After an accepted pair continue at t0 + STRIDE instead of t1 + 1.
    #[arg(long)]
    stride: Option<usize>,
    /// Seed of the distance draws (ChaCha8; not numpy's stream).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Pose source (KITTI layout).
    #[arg(long, value_enum, default_value_t = Poses::SemanticKitti)]
    poses: Poses,
    /// Keep only pairs whose overlap is at most this ratio (LoKITTI: 0.3).
    #[arg(long)]
    max_overlap: Option<f64>,
    /// Overlap voxel size in metres.
    #[arg(long, default_value_t = 0.3)]
    overlap_voxel: f32,
    /// Overlap radius in metres.
    #[arg(long, default_value_t = 0.3)]
    overlap_radius: f32,
    /// Overlap direction: `max` (FCGF's `compute_overlap_ratio`), `min`, `mean`,
    /// `source-to-target` (Predator's `get_overlap_ratio`) or `target-to-source`.
    #[arg(long, default_value = "max")]
    overlap_direction: OverlapDirection,
    /// Keep every N-th distilled pair (the reference's nuScenes training list: 3).
    #[arg(long)]
    every: Option<usize>,
    /// Keep at most this many pairs after `--every` (the reference's nuScenes training list: 1200).
    #[arg(long)]
    max_pairs: Option<usize>,
    /// Output CSV (default: print to stdout).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Worker threads (default: rayon's default, `RAYON_NUM_THREADS` or one per core).
    #[arg(long)]
    threads: Option<usize>,
}

fn dataset(args: &Args) -> anyhow::Result<Dataset> {
    let options = SequenceOptions {
        pose_source: match args.poses {
            Poses::SemanticKitti => PoseSource::SemanticKitti,
            Poses::Odometry => PoseSource::Odometry,
            Poses::OdometryFcgfCalib => PoseSource::OdometryFcgfCalibration,
        },
        ..Default::default()
    };
    Dataset::detect(&args.root, options)
        .with_context(|| format!("opening dataset {}", args.root.display()))
}

fn rule(args: &Args) -> anyhow::Result<PairRule> {
    Ok(match args.rule {
        Rule::Apr => PairRule::Apr(AprPairConfig {
            min_distance: args.range.map_or(args.min_dist, |r| r.0),
            max_distance: args.range.map_or(args.max_dist.unwrap_or(20.0), |r| r.1),
            num_per_side: args.psi,
            spacing: args.alpha,
            require_non_key_frames: !args.no_neighbourhood,
            window_frames: None,
            start: args
                .start
                .map_or(StartFrame::Reference, StartFrame::Position),
            step: args.stride.map_or(Step::AfterPartner, Step::Fixed),
            seed: args.seed,
        }),
        Rule::Fixed => {
            if args.stride.is_some() {
                bail!("--stride applies to the APR rule only");
            }
            PairRule::Fixed {
                config: FixedDistanceConfig {
                    distance: args.range.map_or(args.max_dist.unwrap_or(10.0), |r| r.1),
                    start: args.start.unwrap_or(0),
                    ..Default::default()
                },
                centres: if args.poses == Poses::SemanticKitti {
                    CentreSource::Lidar
                } else {
                    CentreSource::Camera
                },
                exclude_fcgf_pairs: true,
            }
        }
    })
}

/// Distils (or checks) and prints a summary.
pub fn run(args: Args) -> anyhow::Result<()> {
    super::eval::set_threads(args.threads)?;
    let ds = dataset(&args)?;
    if let Some(list_path) = &args.check {
        let list = PairList::read(list_path)?;
        let check = check_pairs(&list, &ds).into_result(list_path)?;
        println!("{}: {}", list_path.display(), check.summary());
        return Ok(());
    }
    let sequences = if args.sequences.is_empty() {
        match ds.layout() {
            apr_data::Layout::Kitti => {
                let split: Split = args.split.parse()?;
                Splits::default().get(split).to_vec()
            }
            apr_data::Layout::NuscenesConverted => ds.nuscenes_split(&args.split)?,
        }
    } else {
        args.sequences.clone()
    };
    let rule = rule(&args)?;
    let mut list = distill_dataset(&ds, &sequences, &rule)?;
    if args.every.is_some() || args.max_pairs.is_some() {
        list = list.every_nth(
            args.every.unwrap_or(1),
            args.max_pairs.unwrap_or(usize::MAX),
        );
    }
    let num_candidates = list.pairs.len();
    if let Some(max_overlap) = args.max_overlap {
        let overlap = OverlapConfig {
            voxel_size: args.overlap_voxel,
            radius: args.overlap_radius,
            direction: args.overlap_direction,
            ..Default::default()
        };
        let mut kept = Vec::new();
        for name in &sequences {
            let seq = ds.open(name)?;
            let list_name = ds.list_name(seq.name());
            let idx: Vec<usize> = (0..list.pairs.len())
                .filter(|&i| list.pairs[i].sequence == list_name)
                .collect();
            let positions = idx
                .iter()
                .map(|&i| {
                    let p = &list.pairs[i];
                    Ok((seq.require_position(p.t0)?, seq.require_position(p.t1)?))
                })
                .collect::<apr_data::Result<Vec<_>>>()?;
            let overlaps = sequence_overlaps(&seq, &positions, &overlap, 256, &|| {})?;
            kept.extend(
                idx.iter()
                    .zip(&overlaps)
                    .filter(|(_, o)| **o <= max_overlap)
                    .map(|(&i, _)| list.pairs[i].clone()),
            );
        }
        list.pairs = kept;
        list.comments.push(format!(
            "filter: overlap <= {max_overlap} with {}",
            overlap.describe()
        ));
    }
    let mut per_seq: std::collections::BTreeMap<&str, usize> = Default::default();
    for p in &list.pairs {
        *per_seq.entry(p.sequence.as_str()).or_default() += 1;
    }
    match &args.out {
        Some(out) => {
            list.write(out)
                .with_context(|| format!("writing {}", out.display()))?;
            let counts: Vec<String> = per_seq.iter().map(|(s, n)| format!("{s}: {n}")).collect();
            println!(
                "{}: {} pairs ({}){}",
                out.display(),
                list.pairs.len(),
                counts.join(", "),
                if args.max_overlap.is_some() {
                    format!(", {num_candidates} candidates before the overlap filter")
                } else {
                    String::new()
                }
            );
        }
        None => print!("{}", list.to_csv()),
    }
    Ok(())
}
