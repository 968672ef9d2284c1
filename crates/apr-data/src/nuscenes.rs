//! nuScenes v1.0: the native tables, the KITTI-style conversion the APR reference trains on, and
//! the reference's axis convention (APR `resources/export_kitti_minimal.py`; docs/REFERENCES.md,
//! the nuScenes row).
//!
//! # Native tables
//!
//! `ROOT/<version>/{scene, log, sample, sample_data, ego_pose, calibrated_sensor, sensor}.json`
//! (`sensor.json` optional: without it `LIDAR_TOP` is recognised by the `samples/LIDAR_TOP/`
//! file prefix). A *log* is one recording (`n008-2018-08-01-15-34-25-0400`); the reference and
//! the LoNuScenes list use the log name as the sequence name and number each log's 2 Hz
//! keyframe `LIDAR_TOP` sweeps (single sweep, no accumulation) `000000, 000001, …` in time
//! order, over all scenes of the log.
//!
//! # Axis convention
//!
//! nuScenes' `LIDAR_TOP` frame has x right, y forward; KITTI's velodyne has x forward, y left.
//! The reference (`export_kitti_minimal.py`) stores
//!
//! * points `p_kitti = Rz(+90°)⁻¹ · p_lidar`, and
//! * poses `world_from_lidar_kitti = world_from_ego · ego_from_lidar · Rz(+90°)`
//!   (`ego_pose` ∘ `calibrated_sensor` ∘ the axis change),
//!
//! so that `world_from_lidar_kitti · p_kitti` is the nuScenes world point and relative poses
//! read like KITTI's. Quaternions in the tables are `[w, x, y, z]`.
//!
//! # Converted layout
//!
//! [`write_converted_log`] writes `OUT/<split>/sequences/<log>/velodyne/%06d.bin` (x, y, z and
//! the raw 0–255 intensity as `f32`), `poses.npy` (`K×4×4` `f64`, the reference's file), and, so
//! that the KITTI reader reads it unchanged, `poses.txt` with the same LiDAR poses, a
//! `calib.txt` whose `Tr` is the identity, and `times.txt` (seconds since the first sweep).
//! Which logs form which split is the caller's choice (the devkit's split lists are not
//! reproduced here; how the reference made its test split is not known, see the nuScenes row
//! of docs/REFERENCES.md).

use std::collections::HashMap;
use std::fmt;
use std::io::BufReader;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};

use apr_cloud::Pose;
use nalgebra::{Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;
use serde::de::{DeserializeOwned, DeserializeSeed, SeqAccess, Visitor};

use crate::{Error, FrameFile, Result, Sequence, kitti};

/// `Rz(+90°)`, the reference's change from nuScenes `LIDAR_TOP` axes to KITTI's.
pub fn kitti_from_nuscenes_axes() -> Pose {
    Pose::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
    )
}

#[derive(Debug, Clone, Deserialize)]
struct SceneRecord {
    token: String,
    log_token: String,
    #[serde(default)]
    name: String,
}

#[derive(Debug, Clone, Deserialize)]
struct LogRecord {
    token: String,
    logfile: String,
}

#[derive(Debug, Clone, Deserialize)]
struct SampleRecord {
    token: String,
    scene_token: String,
}

#[derive(Debug, Clone, Deserialize)]
struct SampleDataRecord {
    token: String,
    sample_token: String,
    ego_pose_token: String,
    calibrated_sensor_token: String,
    timestamp: i64,
    is_key_frame: bool,
    filename: String,
}

#[derive(Debug, Clone, Deserialize)]
struct PoseRecord {
    token: String,
    translation: [f64; 3],
    rotation: [f64; 4],
}

#[derive(Debug, Clone, Deserialize)]
struct CalibratedSensorRecord {
    token: String,
    sensor_token: String,
    translation: [f64; 3],
    rotation: [f64; 4],
}

#[derive(Debug, Clone, Deserialize)]
struct SensorRecord {
    token: String,
    channel: String,
}

/// A JSON array read element by element, keeping those `keep` accepts (so the multi-gigabyte
/// `sample_data.json` of v1.0-trainval never sits in memory whole).
fn read_table<T: DeserializeOwned>(path: &Path, keep: impl FnMut(&T) -> bool) -> Result<Vec<T>> {
    struct Filter<T, F>(F, PhantomData<T>);
    impl<'de, T: DeserializeOwned, F: FnMut(&T) -> bool> DeserializeSeed<'de> for Filter<T, F> {
        type Value = Vec<T>;
        fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<Vec<T>, D::Error> {
            d.deserialize_seq(self)
        }
    }
    impl<'de, T: DeserializeOwned, F: FnMut(&T) -> bool> Visitor<'de> for Filter<T, F> {
        type Value = Vec<T>;
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("a JSON array of records")
        }
        fn visit_seq<A: SeqAccess<'de>>(mut self, mut seq: A) -> Result<Vec<T>, A::Error> {
            let mut out = Vec::new();
            while let Some(rec) = seq.next_element::<T>()? {
                if (self.0)(&rec) {
                    out.push(rec);
                }
            }
            Ok(out)
        }
    }
    let file = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(Error::Missing {
                path: path.to_path_buf(),
                what: "nuScenes table",
            });
        }
        Err(e) => return Err(Error::io(path, e)),
    };
    let mut de = serde_json::Deserializer::from_reader(BufReader::with_capacity(1 << 20, file));
    let v = Filter(keep, PhantomData)
        .deserialize(&mut de)
        .map_err(|e| Error::Json {
            path: path.to_path_buf(),
            source: e,
        })?;
    de.end().map_err(|e| Error::Json {
        path: path.to_path_buf(),
        source: e,
    })?;
    Ok(v)
}

fn pose_of(t: &[f64; 3], q: &[f64; 4], path: &Path, token: &str) -> Result<Pose> {
    let quat = Quaternion::new(q[0], q[1], q[2], q[3]);
    let norm = quat.norm();
    if !(norm.is_finite() && norm > 1e-9) || t.iter().any(|v| !v.is_finite()) {
        return Err(Error::parse(
            path,
            0,
            format!("record `{token}`: rotation {q:?} / translation {t:?} is not a valid pose"),
        ));
    }
    Ok(Pose::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(quat),
    ))
}

/// One keyframe `LIDAR_TOP` sweep of a log.
#[derive(Debug, Clone, PartialEq)]
pub struct NuscenesFrame {
    /// The sample's token.
    pub sample_token: String,
    /// The scene's name (`scene-0061`).
    pub scene: String,
    /// Sweep timestamp \[µs\].
    pub timestamp_us: i64,
    /// The `.pcd.bin` file.
    pub path: PathBuf,
    /// `world_from_lidar` in the KITTI axis convention (module docs).
    pub world_from_lidar: Pose,
}

/// The keyframe sweeps of one log, in time order.
#[derive(Debug, Clone, PartialEq)]
pub struct NuscenesLog {
    /// The log name (`logfile`), used as the sequence name.
    pub name: String,
    /// Its sweeps.
    pub frames: Vec<NuscenesFrame>,
}

impl NuscenesLog {
    /// The log as a [`Sequence`] reading the native files: points are turned into the KITTI
    /// axes on load, ids are `0..K` in time order (as the converted layout numbers them).
    pub fn sequence(&self, frame_cache_capacity: usize) -> Result<Sequence> {
        let frames = self
            .frames
            .iter()
            .enumerate()
            .map(|(i, f)| FrameFile {
                id: i as u64,
                path: f.path.clone(),
            })
            .collect();
        let t0 = self.frames.first().map_or(0, |f| f.timestamp_us);
        Sequence::from_parts(
            &self.name,
            "nuscenes-native",
            frames,
            self.frames.iter().map(|f| f.world_from_lidar).collect(),
            Some(
                self.frames
                    .iter()
                    .map(|f| (f.timestamp_us - t0) as f64 * 1e-6)
                    .collect(),
            ),
            Some(kitti_from_nuscenes_axes().inverse()),
            frame_cache_capacity,
        )
    }
}

/// The keyframe `LIDAR_TOP` sweeps of every log of `ROOT/<version>` (module docs), logs sorted
/// by name.
pub fn read_nuscenes_logs(root: &Path, version: &str) -> Result<Vec<NuscenesLog>> {
    let dir = root.join(version);
    if !dir.is_dir() {
        return Err(Error::Missing {
            path: dir,
            what: "nuScenes table folder",
        });
    }
    let table = |name: &str| dir.join(format!("{name}.json"));
    let scenes: Vec<SceneRecord> = read_table(&table("scene"), |_| true)?;
    let logs: Vec<LogRecord> = read_table(&table("log"), |_| true)?;
    let samples: Vec<SampleRecord> = read_table(&table("sample"), |_| true)?;
    let calibrated: Vec<CalibratedSensorRecord> =
        read_table(&table("calibrated_sensor"), |_| true)?;
    let sensor_path = table("sensor");
    let lidar_sensors: Option<std::collections::HashSet<String>> = if sensor_path.is_file() {
        let sensors: Vec<SensorRecord> =
            read_table(&sensor_path, |s: &SensorRecord| s.channel == "LIDAR_TOP")?;
        Some(sensors.into_iter().map(|s| s.token).collect())
    } else {
        None
    };
    let calibrated: HashMap<String, CalibratedSensorRecord> = calibrated
        .into_iter()
        .map(|c| (c.token.clone(), c))
        .collect();
    let is_lidar_top = |sd: &SampleDataRecord| -> bool {
        match &lidar_sensors {
            Some(set) => calibrated
                .get(&sd.calibrated_sensor_token)
                .is_some_and(|c| set.contains(&c.sensor_token)),
            None => sd.filename.starts_with("samples/LIDAR_TOP/"),
        }
    };
    let sd_path = table("sample_data");
    let sample_data: Vec<SampleDataRecord> = read_table(&sd_path, |sd: &SampleDataRecord| {
        sd.is_key_frame && is_lidar_top(sd)
    })?;
    let needed: std::collections::HashSet<&str> = sample_data
        .iter()
        .map(|s| s.ego_pose_token.as_str())
        .collect();
    let ego_path = table("ego_pose");
    let ego: Vec<PoseRecord> = read_table(&ego_path, |p: &PoseRecord| {
        needed.contains(p.token.as_str())
    })?;
    let ego: HashMap<&str, &PoseRecord> = ego.iter().map(|p| (p.token.as_str(), p)).collect();

    let log_names: HashMap<&str, &str> = logs
        .iter()
        .map(|l| (l.token.as_str(), l.logfile.as_str()))
        .collect();
    let scene_by_token: HashMap<&str, &SceneRecord> =
        scenes.iter().map(|s| (s.token.as_str(), s)).collect();
    let mut lidar_of_sample: HashMap<&str, &SampleDataRecord> = HashMap::new();
    for sd in &sample_data {
        if lidar_of_sample
            .insert(sd.sample_token.as_str(), sd)
            .is_some()
        {
            tracing::warn!(sample = %sd.sample_token, "two keyframe LIDAR_TOP sweeps for one sample; keeping the later record");
        }
    }
    let sample_path = table("sample");
    let mut by_log: HashMap<String, Vec<NuscenesFrame>> = HashMap::new();
    let mut num_without_lidar = 0usize;
    for s in &samples {
        let scene =
            scene_by_token
                .get(s.scene_token.as_str())
                .ok_or_else(|| Error::DanglingToken {
                    path: sample_path.clone(),
                    record: "sample",
                    token: s.token.clone(),
                    field: "scene_token",
                    target: s.scene_token.clone(),
                })?;
        let log = log_names
            .get(scene.log_token.as_str())
            .ok_or_else(|| Error::DanglingToken {
                path: table("scene"),
                record: "scene",
                token: scene.token.clone(),
                field: "log_token",
                target: scene.log_token.clone(),
            })?;
        let Some(sd) = lidar_of_sample.get(s.token.as_str()) else {
            num_without_lidar += 1;
            continue;
        };
        let e = ego
            .get(sd.ego_pose_token.as_str())
            .ok_or_else(|| Error::DanglingToken {
                path: sd_path.clone(),
                record: "sample_data",
                token: sd.token.clone(),
                field: "ego_pose_token",
                target: sd.ego_pose_token.clone(),
            })?;
        let c =
            calibrated
                .get(&sd.calibrated_sensor_token)
                .ok_or_else(|| Error::DanglingToken {
                    path: sd_path.clone(),
                    record: "sample_data",
                    token: sd.token.clone(),
                    field: "calibrated_sensor_token",
                    target: sd.calibrated_sensor_token.clone(),
                })?;
        let world_from_ego = pose_of(&e.translation, &e.rotation, &ego_path, &e.token)?;
        let ego_from_lidar = pose_of(
            &c.translation,
            &c.rotation,
            &table("calibrated_sensor"),
            &c.token,
        )?;
        by_log
            .entry(log.to_string())
            .or_default()
            .push(NuscenesFrame {
                sample_token: s.token.clone(),
                scene: scene.name.clone(),
                timestamp_us: sd.timestamp,
                path: root.join(&sd.filename),
                world_from_lidar: world_from_ego * ego_from_lidar * kitti_from_nuscenes_axes(),
            });
    }
    if num_without_lidar > 0 {
        tracing::warn!(
            num_without_lidar,
            "samples without a keyframe LIDAR_TOP sweep were skipped"
        );
    }
    let mut out: Vec<NuscenesLog> = by_log
        .into_iter()
        .map(|(name, mut frames)| {
            frames.sort_by(|a, b| {
                a.timestamp_us
                    .cmp(&b.timestamp_us)
                    .then_with(|| a.sample_token.cmp(&b.sample_token))
            });
            NuscenesLog { name, frames }
        })
        .collect();
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// Writes one log in the converted layout under `out_root/<split>/sequences/<log>/` (module
/// docs); `on_frame()` is called after each sweep. Returns the sequence folder.
pub fn write_converted_log(
    log: &NuscenesLog,
    out_root: &Path,
    split: &str,
    on_frame: &dyn Fn(),
) -> Result<PathBuf> {
    let dir = out_root.join(split).join("sequences").join(&log.name);
    let velodyne = dir.join("velodyne");
    std::fs::create_dir_all(&velodyne).map_err(|e| Error::io(&velodyne, e))?;
    let lidar_from_file = kitti_from_nuscenes_axes().inverse();
    for (i, f) in log.frames.iter().enumerate() {
        let mut cloud = apr_cloud::io::read(&f.path)?;
        cloud.transform(&lidar_from_file);
        // Keep x, y, z and intensity (the KITTI record); the ring is not part of the layout.
        let mut kitti = apr_cloud::PointCloud::new(cloud.positions().to_vec());
        kitti.set_intensity(cloud.intensity().map(<[f32]>::to_vec))?;
        apr_cloud::io::write_kitti_bin(&velodyne.join(format!("{i:06}.bin")), &kitti)?;
        on_frame();
    }
    let poses: Vec<Pose> = log.frames.iter().map(|f| f.world_from_lidar).collect();
    crate::write_pose_stack(&dir.join("poses.npy"), &poses)?;
    kitti::write_poses(&dir.join("poses.txt"), &poses)?;
    kitti::write_calib_tr(&dir.join("calib.txt"), &Pose::identity())?;
    let t0 = log.frames.first().map_or(0, |f| f.timestamp_us);
    let times: Vec<f64> = log
        .frames
        .iter()
        .map(|f| (f.timestamp_us - t0) as f64 * 1e-6)
        .collect();
    kitti::write_times(&dir.join("times.txt"), &times)?;
    tracing::info!(log = %log.name, num_frames = log.frames.len(), dir = %dir.display(), "converted");
    Ok(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_change_maps_forward_and_left() {
        let to_kitti = kitti_from_nuscenes_axes().inverse();
        // nuScenes: forward is +y, right is +x.
        let fwd = to_kitti * nalgebra::Point3::new(0.0, 1.0, 0.0);
        let right = to_kitti * nalgebra::Point3::new(1.0, 0.0, 0.0);
        assert!((fwd.coords - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        // KITTI: left is +y, so right is −y.
        assert!((right.coords - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
    }
}
