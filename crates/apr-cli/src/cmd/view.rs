//! `apr view`: a bird's-eye PNG of one or more point clouds.
//!
//! ```text
//! apr view a.bin b.bin --out bev.png                         # as stored, one colour per file
//! apr view seq/velodyne/000000.bin seq/velodyne/000040.bin \
//!     --poses seq/poses.txt --calib seq/calib.txt --out bev.png   # in the world frame
//! apr view scan.bin --color height --max-height 3 --out scan.png
//! ```
//!
//! With `--poses`, every file's numeric stem (`000040.bin` → 40) selects its line of the pose
//! file. KITTI pose files hold camera-0 poses; `--calib` converts them to LiDAR poses
//! (`Tr⁻¹ · P · Tr`). Without `--calib` the lines are taken as LiDAR poses.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use apr_cloud::Pose;
use apr_sim::bev::{BevOptions, ColorMode, render};

/// Colour schemes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Color {
    /// One colour per file (10-colour palette).
    Cloud,
    /// A ramp over height.
    Height,
}

/// Arguments of `apr view`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Point-cloud files (any format `apr info` reads).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// The PNG to write (its name must end in `.png`).
    #[arg(long)]
    out: PathBuf,
    /// KITTI-style pose file (3×4 per line); each file's numeric stem picks its line.
    #[arg(long)]
    poses: Option<PathBuf>,
    /// KITTI `calib.txt` whose `Tr` turns the camera poses of `--poses` into LiDAR poses.
    #[arg(long, requires = "poses")]
    calib: Option<PathBuf>,
    /// Colour scheme.
    #[arg(long, value_enum, default_value_t = Color::Cloud)]
    color: Color,
    /// Ground size of one pixel in metres.
    #[arg(long, default_value_t = 0.1)]
    resolution: f64,
    /// Largest image side in pixels; the resolution is coarsened to respect it.
    #[arg(long, default_value_t = 4000)]
    max_pixels: u32,
    /// Leave out points more than this above the lowest 2 % (see under trees) in metres.
    #[arg(long)]
    max_height: Option<f64>,
}

pub(crate) fn frame_index(path: &Path) -> anyhow::Result<usize> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    let stem = name.split('.').next().unwrap_or("");
    stem.parse().with_context(|| {
        format!(
            "{}: a poses file needs scans named by frame number (e.g. 000040.bin)",
            path.display()
        )
    })
}

/// Runs `apr view`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let is_png = args
        .out
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    anyhow::ensure!(
        is_png,
        "--out {}: apr view writes PNG images only; name the file *.png",
        args.out.display()
    );
    let poses: Option<Vec<Pose>> = match &args.poses {
        None => None,
        Some(p) => {
            let cam = apr_data::kitti::read_poses(p)?;
            Some(match &args.calib {
                None => cam,
                Some(c) => {
                    let tr = apr_data::kitti::read_calib_tr(c)?;
                    let tr_inv = tr.inverse();
                    cam.iter().map(|p| tr_inv * p * tr).collect()
                }
            })
        }
    };
    let mut clouds = Vec::with_capacity(args.files.len());
    for f in &args.files {
        let cloud = apr_cloud::io::read(f)?;
        let pose = match &poses {
            None => Pose::identity(),
            Some(list) => {
                let i = frame_index(f)?;
                match list.get(i) {
                    Some(p) => *p,
                    None => bail!(
                        "{}: frame {i} has no pose ({} holds {} lines)",
                        f.display(),
                        args.poses.as_ref().expect("poses given").display(),
                        list.len()
                    ),
                }
            }
        };
        clouds.push((cloud, pose));
    }
    let opts = BevOptions {
        resolution: args.resolution,
        max_pixels: args.max_pixels,
        color: match args.color {
            Color::Cloud => ColorMode::PerCloud,
            Color::Height => ColorMode::Height,
        },
        max_height: args.max_height,
        mark_poses: poses.is_some(),
        ..BevOptions::default()
    };
    let refs: Vec<(&apr_cloud::PointCloud, Pose)> = clouds.iter().map(|(c, p)| (c, *p)).collect();
    let image = render(&refs, &opts)?;
    let mut legend: Vec<String> = match opts.color {
        ColorMode::PerCloud => args
            .files
            .iter()
            .enumerate()
            .map(|(k, f)| {
                let name = apr_sim::bev::PALETTE_NAMES[k % apr_sim::bev::PALETTE_NAMES.len()];
                format!("{name}: {}", f.display())
            })
            .collect(),
        ColorMode::Height => vec!["colour by height: blue low, red high".to_string()],
    };
    if opts.mark_poses {
        legend.push("+ each scan's sensor position".to_string());
    }
    let png = crate::plot::annotate_bev(&image, &legend).encode_png()?;
    apr_cloud::io::write_atomic(&args.out, &png)?;
    println!(
        "wrote {} ({} × {} pixels, {} cloud(s), {} points)",
        args.out.display(),
        image.width,
        image.height,
        clouds.len(),
        clouds.iter().map(|(c, _)| c.len()).sum::<usize>()
    );
    Ok(())
}
