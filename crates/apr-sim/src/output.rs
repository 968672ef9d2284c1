//! Writing simulated sequences in the KITTI odometry layout and in the nuScenes-style layout
//! of APR's converter (the crate docs give both layouts in full).
//!
//! Frames are simulated one after another (each frame's rays in parallel) while a writer
//! thread puts the previous frames on disk, every file through a temporary name and a rename
//! ([`apr_cloud::io::write_atomic`]), so an interrupted run never leaves a truncated file.

use std::path::{Path, PathBuf};
use std::sync::mpsc;

use serde::Serialize;

use apr_cloud::io::{write_atomic, write_kitti_bin};
use apr_cloud::{PointCloud, pose_to_rows};

use crate::config::SimConfig;
use crate::kitti;
use crate::sim::Simulation;
use crate::{Error, Result};

/// What a writer produced.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceSummary {
    /// The sequence folder.
    pub dir: PathBuf,
    /// Frames written.
    pub num_frames: usize,
    /// Points written, all frames together.
    pub num_points: usize,
}

/// The provenance file `sim.toml` written next to every sequence.
#[derive(Debug, Serialize)]
struct Metadata<'a> {
    generator: String,
    layout: &'a str,
    seed: u64,
    num_frames: usize,
    /// `world_from_lidar` of frame 0 (row-major 3 × 4): the KITTI poses are relative to it.
    world_from_first_lidar: [[f64; 4]; 3],
    config: &'a SimConfig,
}

fn metadata_text(sim: &Simulation, layout: &str) -> Result<String> {
    let meta = Metadata {
        generator: format!("apr-sim {}", env!("CARGO_PKG_VERSION")),
        layout,
        seed: sim.seed(),
        num_frames: sim.num_frames(),
        world_from_first_lidar: pose_to_rows(&sim.lidar_poses()[0]),
        config: sim.config(),
    };
    let body = toml::to_string(&meta).map_err(|e| Error::World {
        seed: sim.seed(),
        reason: format!("serialising sim.toml: {e}"),
    })?;
    Ok(format!(
        "# Synthetic LiDAR sequence written by apr-sim; `config` reproduces it with `seed`.\n{body}"
    ))
}

fn create_dir(path: &Path) -> Result<()> {
    std::fs::create_dir_all(path).map_err(|e| Error::io(path, e))
}

/// Simulates the frames `frames` of `sim` (in that order) and writes frame `i`'s cloud to
/// `velodyne/%06d.bin` and its labels to `labels/%06d.label` under `dir`, calling
/// `progress(i)` after each frame.
fn write_frames(
    sim: &Simulation,
    dir: &Path,
    frames: &[usize],
    mut progress: impl FnMut(usize),
) -> Result<usize> {
    let velodyne = dir.join("velodyne");
    let labels = dir.join("labels");
    create_dir(&velodyne)?;
    create_dir(&labels)?;
    let (tx, rx) = mpsc::sync_channel::<(usize, PointCloud)>(2);
    std::thread::scope(|scope| {
        let writer = scope.spawn(move || -> Result<()> {
            for (i, cloud) in rx {
                write_kitti_bin(&velodyne.join(format!("{i:06}.bin")), &cloud)?;
                let l = cloud.labels().unwrap_or(&[]);
                write_atomic(
                    &labels.join(format!("{i:06}.label")),
                    &kitti::encode_labels(l),
                )?;
            }
            Ok(())
        });
        let mut num_points = 0;
        let mut result = Ok(());
        for &i in frames {
            let scan = match sim.scan(i) {
                Ok(s) => s,
                Err(e) => {
                    result = Err(e);
                    break;
                }
            };
            num_points += scan.cloud.len();
            if tx.send((i, scan.cloud)).is_err() {
                // The writer stopped on an error, which its join reports.
                break;
            }
            progress(i);
        }
        drop(tx);
        let written = writer.join().expect("the writer thread does not panic");
        result.and(written).map(|()| num_points)
    })
}

/// Writes `sim` as KITTI odometry sequence `index` under `root` (see the crate docs for the
/// files). Returns the sequence folder and counts.
pub fn write_kitti_sequence(
    root: &Path,
    index: usize,
    sim: &Simulation,
    progress: impl FnMut(usize),
) -> Result<SequenceSummary> {
    let all: Vec<usize> = (0..sim.num_frames()).collect();
    write_kitti_frames(root, index, sim, &all, progress)
}

/// As [`write_kitti_sequence`], but simulates and writes only the scans of `frames` (sorted,
/// duplicates removed); `poses.txt`, `times.txt` and `sim.toml` still cover every frame, so the
/// KITTI readers (which look poses up by frame number) open the partial sequence unchanged,
/// and each written scan is byte-identical to the full sequence's. For evaluations that need
/// a few frames of a long drive (`apr demo`).
pub fn write_kitti_frames(
    root: &Path,
    index: usize,
    sim: &Simulation,
    frames: &[usize],
    progress: impl FnMut(usize),
) -> Result<SequenceSummary> {
    let mut frames = frames.to_vec();
    frames.sort_unstable();
    frames.dedup();
    if let Some(&last) = frames.last()
        && last >= sim.num_frames()
    {
        return Err(Error::FrameOutOfRange {
            frame: last,
            num_frames: sim.num_frames(),
        });
    }
    let dir = root.join("sequences").join(format!("{index:02}"));
    create_dir(&dir)?;
    let tr = kitti::velo_to_cam();
    let cam = kitti::camera_poses(sim.lidar_poses(), &tr);
    let poses = kitti::poses_text(&cam);
    write_atomic(&dir.join("calib.txt"), kitti::calib_text(&tr).as_bytes())?;
    write_atomic(&dir.join("poses.txt"), poses.as_bytes())?;
    write_atomic(
        &dir.join("times.txt"),
        kitti::times_text(sim.times()).as_bytes(),
    )?;
    let official = root.join("poses");
    create_dir(&official)?;
    write_atomic(&official.join(format!("{index:02}.txt")), poses.as_bytes())?;
    write_atomic(
        &dir.join("sim.toml"),
        metadata_text(sim, "kitti")?.as_bytes(),
    )?;
    let num_points = write_frames(sim, &dir, &frames, progress)?;
    Ok(SequenceSummary {
        dir,
        num_frames: frames.len(),
        num_points,
    })
}

/// Writes `sim` as log `log` of split `split` in the nuScenes-style layout of APR's
/// `export_kitti_minimal.py` (see the crate docs): points in KITTI LiDAR axes, intensity as
/// configured (0–255 for the HDL-32E preset), `poses.npy` with `world_from_lidar`.
pub fn write_nuscenes_log(
    root: &Path,
    split: &str,
    log: &str,
    sim: &Simulation,
    progress: impl FnMut(usize),
) -> Result<SequenceSummary> {
    for (key, value) in [("split", split), ("log", log)] {
        if value.is_empty()
            || !value
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
            || value.starts_with('.')
        {
            return Err(Error::config(
                if key == "split" { "split" } else { "log" },
                value,
                "must be a plain folder name (letters, digits, '-', '_', '.')",
            ));
        }
    }
    let dir = root.join(split).join("sequences").join(log);
    create_dir(&dir)?;
    write_atomic(
        &dir.join("poses.npy"),
        &kitti::encode_npy_poses(sim.lidar_poses()),
    )?;
    write_atomic(
        &dir.join("times.txt"),
        kitti::times_text(sim.times()).as_bytes(),
    )?;
    write_atomic(
        &dir.join("sim.toml"),
        metadata_text(sim, "nuscenes")?.as_bytes(),
    )?;
    let all: Vec<usize> = (0..sim.num_frames()).collect();
    let num_points = write_frames(sim, &dir, &all, progress)?;
    Ok(SequenceSummary {
        dir,
        num_frames: sim.num_frames(),
        num_points,
    })
}
