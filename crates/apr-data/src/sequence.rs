//! [`Sequence`]: the frames and LiDAR poses of one drive, read lazily, one type for every
//! dataset (KITTI, SemanticKITTI, synthetic sequences, nuScenes converted or native).
//!
//! Frames are identified two ways: their **id** (the number in the file name, what pair lists
//! store) and their **position** (`0..len()`, what distillation and APG index). For KITTI the
//! two coincide; a folder with gaps keeps them apart. Frames are read on first use and kept in
//! a bounded LRU cache ([`FrameCache`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use apr_cloud::{PointCloud, Pose};
use serde::{Deserialize, Serialize};

use crate::frame_cache::FrameCache;
use crate::kitti::{FCGF_CAM_FROM_VELO, lidar_poses, read_calib_tr, read_poses, read_times};
use crate::{Error, Result};

/// Where a KITTI-layout sequence's poses come from (docs/REFERENCES.md: APR's poses, FCGF's
/// KITTI pairs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseSource {
    /// SemanticKITTI `sequences/NN/poses.txt` (SuMa) with the sequence's `calib.txt` `Tr`: what
    /// APR uses for every paper result (`use_old_pose=False`). Synthetic sequences use it too.
    SemanticKitti,
    /// The official odometry ground truth `poses/NN.txt` with the sequence's own `Tr`.
    Odometry,
    /// `poses/NN.txt` with the velodyne→cam0 matrix FCGF and Predator hard-code for every
    /// sequence ([`FCGF_CAM_FROM_VELO`]): the faithful reproduction of their ground truth.
    OdometryFcgfCalibration,
    /// LiDAR poses stored in the sequence folder as `poses.npy` (`K×4×4`, the converted nuScenes
    /// layout of the APR reference).
    StoredLidar,
}

impl PoseSource {
    /// Short name used in messages and cache keys.
    pub fn name(self) -> &'static str {
        match self {
            PoseSource::SemanticKitti => "semantic-kitti",
            PoseSource::Odometry => "odometry",
            PoseSource::OdometryFcgfCalibration => "odometry-fcgf-calib",
            PoseSource::StoredLidar => "stored-lidar",
        }
    }
}

/// How a sequence is opened.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SequenceOptions {
    /// Pose source (default: SemanticKITTI, as APR).
    pub pose_source: PoseSource,
    /// Frames kept in memory \[frames\]; 0 disables the cache. Default 32 (about 64 MB of
    /// KITTI scans).
    pub frame_cache_capacity: usize,
}

impl Default for SequenceOptions {
    fn default() -> Self {
        SequenceOptions {
            pose_source: PoseSource::SemanticKitti,
            frame_cache_capacity: 32,
        }
    }
}

/// One frame file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameFile {
    /// The id (file number).
    pub id: u64,
    /// The point file.
    pub path: PathBuf,
}

/// The frames and poses of one sequence; see the module docs.
#[derive(Debug)]
pub struct Sequence {
    name: String,
    source: String,
    dir: PathBuf,
    frames: Vec<FrameFile>,
    poses: Vec<Pose>,
    camera_poses: Option<Vec<Pose>>,
    times: Option<Vec<f64>>,
    labels_dir: Option<PathBuf>,
    sensor_from_file: Option<Pose>,
    cache: FrameCache<PointCloud>,
}

/// The frame files of a folder: names `<digits><ext>`, sorted by id.
pub fn list_frames(dir: &Path, ext: &str) -> Result<Vec<FrameFile>> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(Error::Missing {
                path: dir.to_path_buf(),
                what: "frame folder",
            });
        }
        Err(e) => return Err(Error::io(dir, e)),
    };
    let mut frames = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name().to_string_lossy().to_string();
        let Some(stem) = name.strip_suffix(ext) else {
            continue;
        };
        if stem.is_empty() || !stem.bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        let Ok(id) = stem.parse::<u64>() else {
            continue;
        };
        frames.push(FrameFile {
            id,
            path: entry.path(),
        });
    }
    frames.sort_by_key(|f| f.id);
    if let Some(w) = frames.windows(2).find(|w| w[0].id == w[1].id) {
        return Err(Error::invalid(
            "frame id",
            w[0].id,
            "two files in the frame folder carry the same id",
        ));
    }
    if frames.is_empty() {
        return Err(Error::Missing {
            path: dir.to_path_buf(),
            what: "frame files (`NNNNNN.bin`)",
        });
    }
    Ok(frames)
}

/// Per-frame values indexed by frame id: checks there are enough and picks them out.
fn by_id<T: Clone>(
    values: &[T],
    frames: &[FrameFile],
    path: &Path,
    what: &'static str,
    frames_dir: &Path,
) -> Result<Vec<T>> {
    let max_id = frames.last().map_or(0, |f| f.id);
    if (values.len() as u64) <= max_id {
        return Err(Error::TooFewLines {
            path: path.to_path_buf(),
            what,
            num_lines: values.len(),
            num_frames: frames.len(),
            max_frame_id: max_id,
            frames_dir: frames_dir.to_path_buf(),
        });
    }
    if (values.len() as u64) > max_id + 1 {
        tracing::debug!(
            path = %path.display(),
            num_lines = values.len(),
            num_frames = frames.len(),
            "more {what} lines than frames; the extra lines are ignored"
        );
    }
    Ok(frames
        .iter()
        .map(|f| values[f.id as usize].clone())
        .collect())
}

impl Sequence {
    /// Opens a KITTI-layout sequence folder `dir` (`velodyne/`, `poses.txt`, `calib.txt`,
    /// optional `times.txt` and `labels/`). `odometry_poses` is the official `poses/NN.txt`,
    /// needed only by the odometry pose sources. `name` is how pair lists call the sequence.
    pub fn open_kitti_layout(
        name: &str,
        dir: &Path,
        odometry_poses: Option<&Path>,
        options: &SequenceOptions,
    ) -> Result<Sequence> {
        let velodyne = dir.join("velodyne");
        let frames = list_frames(&velodyne, ".bin")?;
        let need_odometry = || {
            odometry_poses.ok_or(Error::Missing {
                path: dir.join("../../poses"),
                what: "official odometry poses (poses/NN.txt)",
            })
        };
        let (camera, lidar, pose_path) = match options.pose_source {
            PoseSource::SemanticKitti => {
                let p = dir.join("poses.txt");
                let cam = read_poses(&p)?;
                let tr = read_calib_tr(&dir.join("calib.txt"))?;
                let cam = by_id(&cam, &frames, &p, "pose", &velodyne)?;
                let lidar = lidar_poses(&cam, &tr);
                (Some(cam), lidar, p)
            }
            PoseSource::Odometry | PoseSource::OdometryFcgfCalibration => {
                let p = need_odometry()?.to_path_buf();
                let cam = read_poses(&p)?;
                let tr = if options.pose_source == PoseSource::Odometry {
                    read_calib_tr(&dir.join("calib.txt"))?
                } else {
                    apr_cloud::pose_from_rows(&FCGF_CAM_FROM_VELO)
                };
                let cam = by_id(&cam, &frames, &p, "pose", &velodyne)?;
                let lidar = lidar_poses(&cam, &tr);
                (Some(cam), lidar, p)
            }
            PoseSource::StoredLidar => {
                let p = dir.join("poses.npy");
                let lidar = read_pose_stack(&p)?;
                let lidar = by_id(&lidar, &frames, &p, "pose", &velodyne)?;
                (None, lidar, p)
            }
        };
        let times_path = dir.join("times.txt");
        let times = if times_path.is_file() {
            let t = read_times(&times_path)?;
            Some(by_id(&t, &frames, &times_path, "timestamp", &velodyne)?)
        } else {
            None
        };
        let labels = dir.join("labels");
        tracing::debug!(
            sequence = name,
            num_frames = frames.len(),
            poses = %pose_path.display(),
            "opened sequence"
        );
        Ok(Sequence {
            name: name.to_string(),
            source: format!("{}:{}", dir.display(), options.pose_source.name()),
            dir: dir.to_path_buf(),
            frames,
            poses: lidar,
            camera_poses: camera,
            times,
            labels_dir: labels.is_dir().then_some(labels),
            sensor_from_file: None,
            cache: FrameCache::new(options.frame_cache_capacity),
        })
    }

    /// A sequence from explicit frame files and LiDAR poses (one per frame, same order).
    ///
    /// `sensor_from_file` is applied to every frame on load (e.g. nuScenes' LIDAR_TOP axes into
    /// the KITTI convention); `source` names the data in messages and cache keys.
    pub fn from_parts(
        name: &str,
        source: &str,
        frames: Vec<FrameFile>,
        poses: Vec<Pose>,
        times: Option<Vec<f64>>,
        sensor_from_file: Option<Pose>,
        frame_cache_capacity: usize,
    ) -> Result<Sequence> {
        if frames.len() != poses.len() {
            return Err(Error::invalid(
                "poses.len()",
                poses.len(),
                "one pose per frame is needed",
            ));
        }
        if let Some(t) = &times
            && t.len() != frames.len()
        {
            return Err(Error::invalid(
                "times.len()",
                t.len(),
                "one timestamp per frame is needed",
            ));
        }
        let dir = frames
            .first()
            .and_then(|f| f.path.parent())
            .map(Path::to_path_buf)
            .unwrap_or_default();
        Ok(Sequence {
            name: name.to_string(),
            source: source.to_string(),
            dir,
            frames,
            poses,
            camera_poses: None,
            times,
            labels_dir: None,
            sensor_from_file,
            cache: FrameCache::new(frame_cache_capacity),
        })
    }

    /// The sequence's name (as pair lists spell it).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The sequence folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether the sequence has no frames (never true for an opened sequence).
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The frame files, sorted by id.
    pub fn frames(&self) -> &[FrameFile] {
        &self.frames
    }

    /// The id of the frame at `position`.
    pub fn frame_id(&self, position: usize) -> u64 {
        self.frames[position].id
    }

    /// The position of frame `id`, if the sequence has it.
    pub fn position(&self, id: u64) -> Option<usize> {
        self.frames.binary_search_by_key(&id, |f| f.id).ok()
    }

    /// The position of frame `id`, or [`Error::NoSuchFrame`].
    pub fn require_position(&self, id: u64) -> Result<usize> {
        self.position(id).ok_or_else(|| Error::NoSuchFrame {
            sequence: self.name.clone(),
            frame_id: id,
        })
    }

    /// `world_from_lidar` of every frame.
    pub fn poses(&self) -> &[Pose] {
        &self.poses
    }

    /// `world_from_cam0` of every frame, for the KITTI layouts.
    pub fn camera_poses(&self) -> Option<&[Pose]> {
        self.camera_poses.as_deref()
    }

    /// LiDAR centres (translations of the LiDAR poses) \[m\].
    pub fn lidar_centres(&self) -> Vec<[f64; 3]> {
        centres(&self.poses)
    }

    /// Camera-0 centres \[m\] (what FCGF's 10 m rule measures), for the KITTI layouts.
    pub fn camera_centres(&self) -> Option<Vec<[f64; 3]>> {
        self.camera_poses.as_deref().map(centres)
    }

    /// Timestamps \[s\], where the sequence has `times.txt`.
    pub fn times(&self) -> Option<&[f64]> {
        self.times.as_deref()
    }

    /// `target_from_source` between two positions: `P(target)⁻¹ · P(source)`.
    pub fn relative_pose(&self, source: usize, target: usize) -> Pose {
        self.poses[target].inverse() * self.poses[source]
    }

    /// The points of the frame at `position`, in its LiDAR coordinates (cached).
    pub fn frame(&self, position: usize) -> Result<Arc<PointCloud>> {
        let file = self.frames.get(position).ok_or(Error::invalid(
            "position",
            position,
            "past the last frame of the sequence",
        ))?;
        self.cache.get_or_load(position, || {
            let mut cloud = apr_cloud::io::read(&file.path)?;
            if let Some(t) = &self.sensor_from_file {
                cloud.transform(t);
            }
            Ok(cloud)
        })
    }

    /// The frame with its SemanticKITTI labels (`labels/NNNNNN.label`, one `u32` per point),
    /// or `None` when the sequence has no label file for it.
    pub fn frame_with_labels(&self, position: usize) -> Result<Option<PointCloud>> {
        let Some(dir) = &self.labels_dir else {
            return Ok(None);
        };
        let id = self.frame_id(position);
        let path = dir.join(format!("{id:06}.label"));
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(Error::io(&path, e)),
        };
        if bytes.len() % 4 != 0 {
            return Err(Error::parse(
                &path,
                0,
                format!("{} bytes is not a whole number of u32 labels", bytes.len()),
            ));
        }
        let labels: Vec<u32> = bytes
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let mut cloud = (*self.frame(position)?).clone();
        let (num_labels, num_points) = (labels.len(), cloud.len());
        cloud.set_labels(Some(labels)).map_err(|_| {
            Error::parse(
                &path,
                0,
                format!("{num_labels} labels for a frame of {num_points} points"),
            )
        })?;
        Ok(Some(cloud))
    }

    /// (hits, misses) of the frame cache.
    pub fn cache_stats(&self) -> (u64, u64) {
        self.cache.stats()
    }
}

fn centres(poses: &[Pose]) -> Vec<[f64; 3]> {
    poses
        .iter()
        .map(|p| {
            let t = p.translation.vector;
            [t.x, t.y, t.z]
        })
        .collect()
}

/// Reads a `K×4×4` (or `K×3×4`) pose stack from `.npy`.
pub fn read_pose_stack(path: &Path) -> Result<Vec<Pose>> {
    if !path.is_file() {
        return Err(Error::Missing {
            path: path.to_path_buf(),
            what: "poses file",
        });
    }
    let (shape, v) = apr_cloud::io::read_npy_f64(path)?;
    let rows_per = match shape.as_slice() {
        [_, 4, 4] => 4,
        [_, 3, 4] => 3,
        _ => {
            return Err(Error::parse(
                path,
                0,
                format!("expected a K×4×4 pose stack, found shape {shape:?}"),
            ));
        }
    };
    let stride = rows_per * 4;
    v.chunks_exact(stride)
        .enumerate()
        .map(|(k, m)| {
            if m.iter().any(|x| !x.is_finite()) {
                return Err(Error::parse(path, 0, format!("pose {k} is not finite")));
            }
            let rows = std::array::from_fn(|r| std::array::from_fn(|c| m[4 * r + c]));
            Ok(apr_cloud::pose_from_rows(&rows))
        })
        .collect()
}

/// Writes a `K×4×4` `f64` pose stack to `.npy`.
pub fn write_pose_stack(path: &Path, poses: &[Pose]) -> Result<()> {
    let mut v = Vec::with_capacity(poses.len() * 16);
    for p in poses {
        let m = p.to_homogeneous();
        for r in 0..4 {
            for c in 0..4 {
                v.push(m[(r, c)]);
            }
        }
    }
    apr_cloud::io::write_npy_f64(path, &[poses.len(), 4, 4], &v)?;
    Ok(())
}

impl apr_aggregate::FrameSource for Sequence {
    fn name(&self) -> String {
        format!("{} ({})", self.name, self.source)
    }

    fn num_frames(&self) -> usize {
        self.len()
    }

    fn pose(&self, index: usize) -> Pose {
        self.poses[index]
    }

    fn load(
        &self,
        index: usize,
    ) -> std::result::Result<Arc<PointCloud>, apr_aggregate::SourceError> {
        self.frame(index)
            .map_err(|e| Box::new(e) as apr_aggregate::SourceError)
    }

    fn frame_id(&self, index: usize) -> u64 {
        self.frames[index].id
    }

    fn fingerprint(&self, index: usize) -> Option<String> {
        let meta = std::fs::metadata(&self.frames.get(index)?.path).ok()?;
        let mtime = meta
            .modified()
            .ok()?
            .duration_since(std::time::UNIX_EPOCH)
            .ok()?
            .as_nanos();
        Some(format!("{}b@{mtime}", meta.len()))
    }

    fn centres(&self) -> Vec<[f64; 3]> {
        self.lidar_centres()
    }
}
