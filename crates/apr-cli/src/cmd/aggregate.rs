//! `apr aggregate`: build one aggregated point cloud (APC) to look at it.
//!
//! ```text
//! apr aggregate --root /data/kitti --sequence 00 --frame 150 --out apc.ply
//! apr aggregate --root ../shared/data/kitti-00 --sequence 0 --frame 15 --psi 1 --alpha 5 \
//!     --out apc.ply --key-out key.ply
//! ```
//! The APC is written in the key frame's LiDAR coordinates, in the format of `--out`'s
//! extension (PLY, PCD, `.bin`, `.npy`).

use std::path::PathBuf;

use anyhow::Context;
use apr_aggregate::{AggregateConfig, ApcCache, CropCenter, Disturbance, Voxelization};
use apr_data::{Dataset, SequenceOptions};

/// Voxelization flavours.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Voxels {
    /// One raw point per 0.3 m voxel (FCGF_APR).
    FirstPoint,
    /// Voxel centroids (Predator_APR).
    Centroid,
    /// No voxelization.
    None,
}

/// Arguments of `apr aggregate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset root (KITTI/synthetic or converted nuScenes; detected). `--dataset` is the same
    /// flag, as in `apr eval`.
    #[arg(long, visible_alias = "dataset")]
    root: PathBuf,
    /// Sequence name (KITTI `00` or `0`; nuScenes log).
    #[arg(long)]
    sequence: String,
    /// Key frame id.
    #[arg(long)]
    frame: u64,
    /// ψ, non-key frames per side.
    #[arg(long, default_value_t = 3)]
    psi: usize,
    /// α, spacing of the non-key frames in metres.
    #[arg(long, default_value_t = 10.0)]
    alpha: f64,
    /// Voxel size in metres.
    #[arg(long, default_value_t = 0.3)]
    voxel: f32,
    /// Voxelization.
    #[arg(long, value_enum, default_value_t = Voxels::FirstPoint)]
    voxelization: Voxels,
    /// Crop about the key frame's centroid instead of its LiDAR origin (FCGF_APR KITTI).
    #[arg(long)]
    crop_about_centroid: bool,
    /// N_disturb: rotate this many non-key frames at random (robustness study).
    #[arg(long, default_value_t = 0)]
    disturb: usize,
    /// Seed of the disturbance.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Read/write the APC through this cache folder.
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Output file (format from the extension).
    #[arg(long)]
    out: PathBuf,
    /// Also write the key frame here.
    #[arg(long)]
    key_out: Option<PathBuf>,
    /// Worker threads (default: rayon's default, `RAYON_NUM_THREADS` or one per core).
    #[arg(long)]
    threads: Option<usize>,
}

/// Builds the APC and prints a summary.
pub fn run(args: Args) -> anyhow::Result<()> {
    super::eval::set_threads(args.threads)?;
    let ds = Dataset::detect(&args.root, SequenceOptions::default())
        .with_context(|| format!("opening dataset {}", args.root.display()))?;
    let seq = ds.open(&args.sequence)?;
    let key = seq.require_position(args.frame)?;
    let config = AggregateConfig {
        num_per_side: args.psi,
        spacing: args.alpha,
        voxel_size: args.voxel,
        voxelization: match args.voxelization {
            Voxels::FirstPoint => Voxelization::FirstPoint,
            Voxels::Centroid => Voxelization::Centroid,
            Voxels::None => Voxelization::None,
        },
        crop_center: if args.crop_about_centroid {
            CropCenter::KeyCentroid
        } else {
            CropCenter::SensorOrigin
        },
        num_disturbed: args.disturb,
        disturbance: Disturbance::AxisAngle,
        seed: args.seed,
        ..Default::default()
    };
    let (apc, outcome) = match &args.cache {
        Some(dir) => {
            let (apc, o) = ApcCache::new(dir).get_or_build(&seq, key, &config)?;
            (apc, format!(" (cache: {o:?})"))
        }
        None => (apr_aggregate::build_apc(&seq, key, &config)?, String::new()),
    };
    apr_cloud::io::write(&args.out, &apc.cloud)
        .with_context(|| format!("writing {}", args.out.display()))?;
    if let Some(k) = &args.key_out {
        let key_cloud = seq.frame(key)?;
        apr_cloud::io::write(k, &key_cloud).with_context(|| format!("writing {}", k.display()))?;
    }
    let ids: Vec<String> = apc
        .non_key_frames
        .iter()
        .map(|&i| seq.frame_id(i).to_string())
        .collect();
    println!(
        "{}: APC of sequence {} frame {} from frames [{}]{}: {} points ({} before voxelization), \
         crop radius {:.2} m{}",
        args.out.display(),
        seq.name(),
        args.frame,
        ids.join(", "),
        if apc.disturbed.is_empty() {
            String::new()
        } else {
            format!(", disturbed slots {:?}", apc.disturbed)
        },
        apc.cloud.len(),
        apc.num_cropped_points,
        apc.crop_radius,
        outcome
    );
    Ok(())
}
