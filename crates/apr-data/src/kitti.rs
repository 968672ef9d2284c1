//! KITTI odometry / SemanticKITTI text files: poses, calibration, timestamps (FCGF
//! `lib/data_loaders.py`, FCGF_APR `lib/complement_data_loader.py`).
//!
//! * `poses.txt` (SemanticKITTI, `sequences/NN/`) and `poses/NN.txt` (official odometry ground
//!   truth): one row-major 3×4 matrix `world_from_cam0` per line, 12 numbers.
//! * `calib.txt`: `KEY: v…` lines; `Tr` (12 numbers) is `cam0_from_velo`.
//! * `times.txt`: one timestamp \[s\] per line.
//!
//! The LiDAR pose is `world_from_velo = Tr⁻¹ · P · Tr` ([`lidar_poses`]): `Tr` maps LiDAR points
//! into camera 0, `P` maps camera 0 of frame i into camera 0 of frame 0, and the outer `Tr⁻¹`
//! makes the world frame the LiDAR frame of frame 0, so relative poses
//! `world_from_velo(i)⁻¹ · world_from_velo(j)` are those APR uses (`get_slam_odometry`).

use std::path::Path;

use apr_cloud::{Pose, pose_from_rows, pose_to_rows};

use crate::{Error, Result};

/// The velodyne→cam0 matrix FCGF and Predator hard-code for every KITTI sequence (the KITTI
/// raw 2011_09_26 calibration; FCGF `lib/data_loaders.py`). Row-major 3×4.
pub const FCGF_CAM_FROM_VELO: [[f64; 4]; 3] = [
    [7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
    [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
    [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01],
];

fn read_text(path: &Path, what: &'static str) -> Result<String> {
    match std::fs::read_to_string(path) {
        Ok(t) => Ok(t),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(Error::Missing {
            path: path.to_path_buf(),
            what,
        }),
        Err(e) => Err(Error::io(path, e)),
    }
}

fn parse_numbers(path: &Path, line_no: usize, text: &str, expected: usize) -> Result<Vec<f64>> {
    let mut v = Vec::with_capacity(expected);
    for tok in text.split_whitespace() {
        let x: f64 = tok
            .parse()
            .map_err(|_| Error::parse(path, line_no, format!("`{tok}` is not a number")))?;
        if !x.is_finite() {
            return Err(Error::parse(
                path,
                line_no,
                format!("`{tok}` is not finite"),
            ));
        }
        v.push(x);
    }
    if v.len() != expected {
        return Err(Error::parse(
            path,
            line_no,
            format!("expected {expected} numbers, found {}", v.len()),
        ));
    }
    Ok(v)
}

fn rows_of(v: &[f64]) -> [[f64; 4]; 3] {
    std::array::from_fn(|r| std::array::from_fn(|c| v[4 * r + c]))
}

/// The lines of a text file that carry data: trailing blank lines are dropped, a blank line
/// before the last data line is an error (it would shift every later frame).
fn data_lines<'a>(path: &Path, text: &'a str) -> Result<Vec<&'a str>> {
    let lines: Vec<&str> = text.lines().collect();
    let last = lines.iter().rposition(|l| !l.trim().is_empty());
    let Some(last) = last else {
        return Ok(Vec::new());
    };
    for (i, l) in lines[..=last].iter().enumerate() {
        if l.trim().is_empty() {
            return Err(Error::parse(
                path,
                i + 1,
                "blank line inside the data (one line per frame is expected)",
            ));
        }
    }
    Ok(lines[..=last].to_vec())
}

/// Reads a KITTI pose file: one 3×4 row-major matrix per line.
pub fn read_poses(path: &Path) -> Result<Vec<Pose>> {
    let text = read_text(path, "poses file")?;
    data_lines(path, &text)?
        .iter()
        .enumerate()
        .map(|(i, l)| {
            Ok(pose_from_rows(&rows_of(&parse_numbers(
                path,
                i + 1,
                l,
                12,
            )?)))
        })
        .collect()
}

/// Writes a KITTI pose file (12 numbers per line, full `f64` precision).
pub fn write_poses(path: &Path, poses: &[Pose]) -> Result<()> {
    let mut s = String::with_capacity(poses.len() * 200);
    for p in poses {
        let rows = pose_to_rows(p);
        let line: Vec<String> = rows.iter().flatten().map(|v| format!("{v:e}")).collect();
        s.push_str(&line.join(" "));
        s.push('\n');
    }
    apr_cloud::io::write_atomic(path, s.as_bytes())?;
    Ok(())
}

/// Reads the `Tr` entry (`cam0_from_velo`) of a KITTI `calib.txt` (also accepts KITTI raw's
/// `Tr_velo_to_cam`).
pub fn read_calib_tr(path: &Path) -> Result<Pose> {
    let text = read_text(path, "calibration file")?;
    let mut found = None;
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let Some((key, values)) = line.split_once(':') else {
            return Err(Error::parse(
                path,
                i + 1,
                format!("expected `KEY: values`, found `{}`", line.trim()),
            ));
        };
        let key = key.trim();
        if key == "Tr" || key == "Tr_velo_to_cam" {
            let v = parse_numbers(path, i + 1, values, 12).map_err(|e| match e {
                Error::Parse { path, line, reason } => Error::Parse {
                    path,
                    line,
                    reason: format!("key `{key}`: {reason}"),
                },
                e => e,
            })?;
            found = Some(pose_from_rows(&rows_of(&v)));
        }
    }
    found.ok_or_else(|| Error::MissingKey {
        path: path.to_path_buf(),
        key: "Tr".into(),
    })
}

/// Writes a minimal `calib.txt` holding only `Tr` (as the nuScenes conversion does, with the
/// identity, so its LiDAR poses read through the KITTI reader unchanged).
pub fn write_calib_tr(path: &Path, cam_from_velo: &Pose) -> Result<()> {
    let rows = pose_to_rows(cam_from_velo);
    let v: Vec<String> = rows.iter().flatten().map(|v| format!("{v:e}")).collect();
    apr_cloud::io::write_atomic(path, format!("Tr: {}\n", v.join(" ")).as_bytes())?;
    Ok(())
}

/// Reads `times.txt`: one timestamp \[s\] per line.
pub fn read_times(path: &Path) -> Result<Vec<f64>> {
    let text = read_text(path, "times file")?;
    data_lines(path, &text)?
        .iter()
        .enumerate()
        .map(|(i, l)| Ok(parse_numbers(path, i + 1, l, 1)?[0]))
        .collect()
}

/// Writes `times.txt`.
pub fn write_times(path: &Path, times: &[f64]) -> Result<()> {
    let s: String = times.iter().map(|t| format!("{t:e}\n")).collect();
    apr_cloud::io::write_atomic(path, s.as_bytes())?;
    Ok(())
}

/// LiDAR poses `Tr⁻¹ · P · Tr` from camera-0 poses and `Tr = cam0_from_velo` (module docs).
pub fn lidar_poses(camera_poses: &[Pose], cam_from_velo: &Pose) -> Vec<Pose> {
    let velo_from_cam = cam_from_velo.inverse();
    camera_poses
        .iter()
        .map(|p| velo_from_cam * p * cam_from_velo)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn tmp(name: &str, text: &str) -> (tempfile::TempDir, std::path::PathBuf) {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join(name);
        std::fs::write(&p, text).unwrap();
        (d, p)
    }

    #[test]
    fn poses_round_trip_and_bad_lines_name_the_line() {
        let poses = vec![
            Pose::identity(),
            Pose::new(Vector3::new(1.0, 2.0, 3.0), Vector3::new(0.1, -0.2, 0.3)),
        ];
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("poses.txt");
        write_poses(&p, &poses).unwrap();
        let back = read_poses(&p).unwrap();
        for (a, b) in poses.iter().zip(&back) {
            assert!((a.to_homogeneous() - b.to_homogeneous()).norm() < 1e-12);
        }
        let (_d, p) = tmp(
            "poses.txt",
            "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n",
        );
        let e = read_poses(&p).unwrap_err().to_string();
        assert!(
            e.contains("poses.txt:2:") && e.contains("expected 12"),
            "{e}"
        );
        let (_d, p) = tmp("poses.txt", "1 0 0 0 0 1 0 0 0 0 1 x\n");
        let e = read_poses(&p).unwrap_err().to_string();
        assert!(e.contains(":1:") && e.contains("`x`"), "{e}");
        let (_d, p) = tmp(
            "poses.txt",
            "1 0 0 0 0 1 0 0 0 0 1 0\n\n1 0 0 0 0 1 0 0 0 0 1 0\n\n",
        );
        let e = read_poses(&p).unwrap_err().to_string();
        assert!(e.contains(":2:") && e.contains("blank line"), "{e}");
        let missing = d.path().join("nope.txt");
        assert!(matches!(read_poses(&missing), Err(Error::Missing { .. })));
    }

    #[test]
    fn calib_needs_a_well_formed_tr() {
        let (_d, p) = tmp("calib.txt", "P0: 1 2 3\nTr: 1 0 0 0.5 0 1 0 0 0 0 1 0\n");
        let tr = read_calib_tr(&p).unwrap();
        assert!((tr.translation.vector.x - 0.5).abs() < 1e-12);
        let (_d, p) = tmp("calib.txt", "P0: 1 2 3\n");
        assert!(matches!(read_calib_tr(&p), Err(Error::MissingKey { .. })));
        let (_d, p) = tmp("calib.txt", "P0: 1 2 3\nTr: 1 0 0\n");
        let e = read_calib_tr(&p).unwrap_err().to_string();
        assert!(e.contains("calib.txt:2:") && e.contains("`Tr`"), "{e}");
        let (_d, p) = tmp("calib.txt", "garbage line\n");
        let e = read_calib_tr(&p).unwrap_err().to_string();
        assert!(e.contains(":1:") && e.contains("KEY: values"), "{e}");
    }

    #[test]
    fn lidar_pose_conjugates_by_tr() {
        // A camera moving 1 m along its z axis (forward); Tr maps LiDAR x (forward) to cam z.
        let tr = pose_from_rows(&[
            [0.0, -1.0, 0.0, 0.0],
            [0.0, 0.0, -1.0, 0.0],
            [1.0, 0.0, 0.0, 0.0],
        ]);
        let cam = [Pose::identity(), Pose::translation(0.0, 0.0, 1.0)];
        let l = lidar_poses(&cam, &tr);
        assert!((l[1].translation.vector - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
    }
}
