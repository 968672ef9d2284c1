//! `apr features`: per-voxel descriptors of a scan with trained weights.
//!
//! ```text
//! apr features scan.bin --weights runs/fcgf-apr-a-synth/checkpoints/encoder.safetensors --out f.npy
//! ```
//!
//! The scan is voxelized with the checkpoint's `data.voxel_size` (and `data.max_range`) as in
//! training. Writes `--out` (`.npy`, `float32` `[N, C]`, one descriptor per voxel) and the
//! voxels' coordinates next to it (`<out stem>.xyz.npy`, `float32` `[N, 3]`: the
//! representative raw point of each voxel in the scan's frame \[m\], row-aligned with the
//! descriptors; `--coords-out` names another file).

use std::path::PathBuf;

use anyhow::Context;
use apr_model::Encoder;

/// Arguments of `apr features`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The scan (any format `apr info` reads, e.g. KITTI `.bin`).
    scan: PathBuf,
    /// A checkpoint of `apr train` (any of `checkpoints/*.safetensors`).
    #[arg(long)]
    weights: PathBuf,
    /// Output `.npy` of the descriptors.
    #[arg(long)]
    out: PathBuf,
    /// Output `.npy` of the voxel coordinates (default: `<out stem>.xyz.npy`).
    #[arg(long)]
    coords_out: Option<PathBuf>,
    /// Worker threads (default: rayon's default, `RAYON_NUM_THREADS` or one per core).
    #[arg(long)]
    threads: Option<usize>,
}

/// Runs `apr features`.
pub fn run(args: Args) -> anyhow::Result<()> {
    super::eval::set_threads(args.threads)?;
    anyhow::ensure!(
        args.out.extension().is_some_and(|e| e == "npy"),
        "--out {} must end in .npy",
        args.out.display()
    );
    let encoder = Encoder::load(&args.weights)
        .with_context(|| format!("loading {}", args.weights.display()))?;
    let cloud = apr_cloud::io::read(&args.scan)
        .with_context(|| format!("reading {}", args.scan.display()))?;
    let f = encoder.features(&cloud)?;
    let n = f.coords.len();
    apr_cloud::io::write_npy_f32(&args.out, &[n, f.dim], &f.features)
        .with_context(|| format!("writing {}", args.out.display()))?;
    let coords_out = args.coords_out.clone().unwrap_or_else(|| {
        let stem = args.out.file_stem().unwrap_or_default().to_string_lossy();
        args.out.with_file_name(format!("{stem}.xyz.npy"))
    });
    let xyz: Vec<f32> = f.points.iter().flatten().copied().collect();
    apr_cloud::io::write_npy_f32(&coords_out, &[n, 3], &xyz)
        .with_context(|| format!("writing {}", coords_out.display()))?;
    println!(
        "{}: {} points -> {} voxels at {} m; {}-d descriptors -> {}; coordinates -> {}",
        args.scan.display(),
        cloud.len(),
        n,
        encoder.config().data.voxel_size,
        f.dim,
        args.out.display(),
        coords_out.display()
    );
    Ok(())
}
