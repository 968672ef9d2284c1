//! KITTI odometry text formats (`poses.txt`, `calib.txt`, `times.txt`), SemanticKITTI
//! `.label` files and NumPy pose arrays: writers for the dataset layouts, and readers that
//! `apr view` and the tests use to read them back exactly as a KITTI user would.
//!
//! Poses in `poses.txt` are camera-0 poses relative to the first frame, 12 numbers per line
//! (a row-major 3 × 4 matrix). `calib.txt`'s `Tr` maps LiDAR (velodyne) to camera-0
//! coordinates, and the LiDAR pose of frame `i` is `Tr⁻¹ · P(i) · Tr` (FCGF_APR's
//! `get_slam_odometry`; docs/REFERENCES.md, APR's poses).

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::Matrix3;

use apr_cloud::{Pose, pose_from_rows, pose_to_rows, project_to_so3};

use crate::{Error, Result};

/// `Tr` of KITTI odometry sequence 00 (velodyne → camera 0), row-major 3 × 4, as published.
/// The simulator uses it with its rotation projected onto SO(3) ([`velo_to_cam`]).
pub const KITTI_00_TR: [[f64; 4]; 3] = [
    [
        4.276802385584e-04,
        -9.999672484946e-01,
        -8.084491683471e-03,
        -1.198459927713e-02,
    ],
    [
        -7.210626507497e-03,
        8.081198471645e-03,
        -9.999413164504e-01,
        -5.403984729748e-02,
    ],
    [
        9.999738645903e-01,
        4.859485810390e-04,
        -7.206933692422e-03,
        -2.921968648686e-01,
    ],
];

/// Camera projection matrices P0–P3 of KITTI odometry sequence 00 (written for tools that
/// expect them; the simulator has no cameras).
pub const KITTI_00_P: [[f64; 12]; 4] = [
    [
        7.188560e+02,
        0.0,
        6.071928e+02,
        0.0,
        0.0,
        7.188560e+02,
        1.852157e+02,
        0.0,
        0.0,
        0.0,
        1.0,
        0.0,
    ],
    [
        7.188560e+02,
        0.0,
        6.071928e+02,
        -3.861448e+02,
        0.0,
        7.188560e+02,
        1.852157e+02,
        0.0,
        0.0,
        0.0,
        1.0,
        0.0,
    ],
    [
        7.188560e+02,
        0.0,
        6.071928e+02,
        4.538225e+01,
        0.0,
        7.188560e+02,
        1.852157e+02,
        -1.130887e-01,
        0.0,
        0.0,
        1.0,
        3.779761e-03,
    ],
    [
        7.188560e+02,
        0.0,
        6.071928e+02,
        -3.372877e+02,
        0.0,
        7.188560e+02,
        1.852157e+02,
        2.369057e+00,
        0.0,
        0.0,
        1.0,
        4.915215e-03,
    ],
];

/// `camera0_from_velodyne` of the synthetic datasets: KITTI 00's `Tr` with its rotation made
/// exactly orthonormal, so `Tr⁻¹` is a rigid inverse.
pub fn velo_to_cam() -> Pose {
    let m = Matrix3::from_fn(|r, c| KITTI_00_TR[r][c]);
    let rot = project_to_so3(&m);
    let mut rows = KITTI_00_TR;
    for r in 0..3 {
        for c in 0..3 {
            rows[r][c] = rot[(r, c)];
        }
    }
    pose_from_rows(&rows)
}

/// KITTI camera poses of LiDAR poses: `P(i) = Tr · L(0)⁻¹ · L(i) · Tr⁻¹`, so that the first is
/// the identity and `Tr⁻¹ · P(i) · Tr = L(0)⁻¹ · L(i)`.
pub fn camera_poses(world_from_lidar: &[Pose], tr: &Pose) -> Vec<Pose> {
    let Some(first) = world_from_lidar.first() else {
        return Vec::new();
    };
    let first_inv = first.inverse();
    let tr_inv = tr.inverse();
    world_from_lidar
        .iter()
        .map(|l| tr * (first_inv * l) * tr_inv)
        .collect()
}

/// LiDAR poses (relative to the first frame) of KITTI camera poses: `Tr⁻¹ · P(i) · Tr`.
pub fn lidar_poses(camera: &[Pose], tr: &Pose) -> Vec<Pose> {
    let tr_inv = tr.inverse();
    camera.iter().map(|p| tr_inv * p * tr).collect()
}

/// `x` in C's `%.{digits}e` style (`1.500000e+00`), which every KITTI tool parses.
pub fn c_exp(x: f64, digits: usize) -> String {
    let s = format!("{x:.digits$e}");
    match s.split_once('e') {
        Some((mant, exp)) => {
            let (sign, num) = match exp.strip_prefix('-') {
                Some(n) => ('-', n),
                None => ('+', exp),
            };
            format!("{mant}e{sign}{num:0>2}")
        }
        None => s,
    }
}

/// One `poses.txt` line: 12 numbers with 17 significant digits (exact for `f64`).
pub fn pose_line(pose: &Pose) -> String {
    let rows = pose_to_rows(pose);
    let mut s = String::new();
    for (k, v) in rows.iter().flatten().enumerate() {
        if k > 0 {
            s.push(' ');
        }
        s.push_str(&c_exp(*v, 16));
    }
    s
}

/// The text of a `poses.txt`.
pub fn poses_text(poses: &[Pose]) -> String {
    let mut s = String::new();
    for p in poses {
        s.push_str(&pose_line(p));
        s.push('\n');
    }
    s
}

/// The text of a `calib.txt` with KITTI 00's P0–P3 and the given `Tr`.
pub fn calib_text(tr: &Pose) -> String {
    let mut s = String::new();
    for (k, p) in KITTI_00_P.iter().enumerate() {
        let nums: Vec<String> = p.iter().map(|v| c_exp(*v, 12)).collect();
        let _ = writeln!(s, "P{k}: {}", nums.join(" "));
    }
    let _ = writeln!(s, "Tr: {}", pose_line(tr));
    s
}

/// The text of a `times.txt` (one timestamp \[s\] per line, `%e` as KITTI).
pub fn times_text(times: &[f64]) -> String {
    let mut s = String::new();
    for t in times {
        s.push_str(&c_exp(*t, 6));
        s.push('\n');
    }
    s
}

/// The bytes of a SemanticKITTI `.label` file (little-endian `u32` per point).
pub fn encode_labels(labels: &[u32]) -> Vec<u8> {
    labels.iter().flat_map(|l| l.to_le_bytes()).collect()
}

/// The bytes of a NumPy `.npy` (format 1.0) array of `f64` poses, shape `(N, 4, 4)`.
pub fn encode_npy_poses(poses: &[Pose]) -> Vec<u8> {
    let dict = format!(
        "{{'descr': '<f8', 'fortran_order': False, 'shape': ({}, 4, 4), }}",
        poses.len()
    );
    // Magic (6) + version (2) + header length (2) + dict + padding + '\n', a multiple of 64.
    let unpadded = 10 + dict.len() + 1;
    let pad = (64 - unpadded % 64) % 64;
    let header_len = dict.len() + pad + 1;
    let mut out = Vec::with_capacity(10 + header_len + poses.len() * 128);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header_len as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.extend(std::iter::repeat_n(b' ', pad));
    out.push(b'\n');
    for p in poses {
        let m = p.to_homogeneous();
        for r in 0..4 {
            for c in 0..4 {
                out.extend_from_slice(&m[(r, c)].to_le_bytes());
            }
        }
    }
    out
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

fn parse_numbers(path: &Path, line_no: usize, text: &str) -> Result<Vec<f64>> {
    text.split_whitespace()
        .map(|tok| {
            tok.parse::<f64>()
                .map_err(|_| Error::parse(path, line_no, format!("`{tok}` is not a number")))
        })
        .collect()
}

/// Reads a KITTI `poses.txt` (12 numbers per line; blank lines ignored).
pub fn read_poses(path: &Path) -> Result<Vec<Pose>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (k, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v = parse_numbers(path, k + 1, line)?;
        if v.len() != 12 {
            return Err(Error::parse(
                path,
                k + 1,
                format!("expected 12 numbers, found {}", v.len()),
            ));
        }
        let rows: [[f64; 4]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| v[4 * r + c]));
        out.push(pose_from_rows(&rows));
    }
    Ok(out)
}

/// Reads `Tr` (velodyne → camera 0) from a KITTI `calib.txt`.
pub fn read_calib_tr(path: &Path) -> Result<Pose> {
    let text = read_text(path)?;
    for (k, line) in text.lines().enumerate() {
        if let Some(rest) = line.strip_prefix("Tr:") {
            let v = parse_numbers(path, k + 1, rest)?;
            if v.len() != 12 {
                return Err(Error::parse(
                    path,
                    k + 1,
                    format!("`Tr` needs 12 numbers, found {}", v.len()),
                ));
            }
            let rows: [[f64; 4]; 3] =
                std::array::from_fn(|r| std::array::from_fn(|c| v[4 * r + c]));
            return Ok(pose_from_rows(&rows));
        }
    }
    Err(Error::parse(path, 0, "no `Tr:` line"))
}

/// Reads a `times.txt`.
pub fn read_times(path: &Path) -> Result<Vec<f64>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (k, line) in text.lines().enumerate() {
        let v = parse_numbers(path, k + 1, line)?;
        match v.as_slice() {
            [] => {}
            [t] => out.push(*t),
            _ => return Err(Error::parse(path, k + 1, "expected one number")),
        }
    }
    Ok(out)
}

/// Reads a SemanticKITTI `.label` file.
pub fn read_labels(path: &Path) -> Result<Vec<u32>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if bytes.len() % 4 != 0 {
        return Err(Error::parse(
            path,
            0,
            format!("size {} is not a multiple of 4 bytes", bytes.len()),
        ));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// Reads an `(N, 4, 4)` little-endian `f64` NumPy array of poses (format 1.0 or 2.0, C order).
pub fn read_npy_poses(path: &Path) -> Result<Vec<Pose>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |reason: &str| Error::parse(path, 0, reason.to_string());
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("not a .npy file (bad magic)"));
    }
    let (header_len, start) = match bytes[6] {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(bad(&format!("unsupported .npy version {v}"))),
    };
    let header = bytes
        .get(start..start + header_len)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| bad("truncated header"))?;
    if !header.contains("'<f8'") {
        return Err(bad("dtype must be '<f8'"));
    }
    if header.contains("'fortran_order': True") {
        return Err(bad("Fortran order is not supported"));
    }
    let shape = header
        .split("'shape':")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .map(|s| s.trim().trim_start_matches('(').to_string())
        .ok_or_else(|| bad("no shape"))?;
    let dims: Vec<usize> = shape
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| bad("bad shape")))
        .collect::<Result<_>>()?;
    if dims.len() != 3 || dims[1] != 4 || dims[2] != 4 {
        return Err(bad(&format!("shape must be (N, 4, 4), found {dims:?}")));
    }
    let body = &bytes[start + header_len..];
    if body.len() != dims[0] * 128 {
        return Err(bad(&format!(
            "body has {} bytes, shape needs {}",
            body.len(),
            dims[0] * 128
        )));
    }
    Ok(body
        .chunks_exact(128)
        .map(|m| {
            let at = |r: usize, c: usize| {
                let k = 8 * (4 * r + c);
                f64::from_le_bytes(m[k..k + 8].try_into().expect("8 bytes"))
            };
            let rows: [[f64; 4]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| at(r, c)));
            pose_from_rows(&rows)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::pose_ypr;

    #[test]
    fn c_style_exponents() {
        assert_eq!(c_exp(0.1, 6), "1.000000e-01");
        assert_eq!(c_exp(0.0, 6), "0.000000e+00");
        assert_eq!(c_exp(-1234.5, 3), "-1.234e+03");
        assert_eq!(c_exp(1e-120, 2), "1.00e-120");
    }

    #[test]
    fn tr_is_a_rotation_close_to_kitti_and_poses_round_trip() {
        let tr = velo_to_cam();
        let m = tr.rotation.to_rotation_matrix();
        for r in 0..3 {
            for c in 0..3 {
                assert!((m[(r, c)] - KITTI_00_TR[r][c]).abs() < 1e-6);
            }
        }
        let lidar: Vec<Pose> = (0..5)
            .map(|i| pose_ypr([10.0 + i as f64, -3.0, 2.0], 0.3 * i as f64, 0.02, -0.01))
            .collect();
        let cam = camera_poses(&lidar, &tr);
        assert!((cam[0].translation.vector.norm()) < 1e-12);
        let dir = std::env::temp_dir().join(format!("apr-sim-kitti-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("poses.txt"), poses_text(&cam)).unwrap();
        std::fs::write(dir.join("calib.txt"), calib_text(&tr)).unwrap();
        let back = read_poses(&dir.join("poses.txt")).unwrap();
        let tr_back = read_calib_tr(&dir.join("calib.txt")).unwrap();
        let rec = lidar_poses(&back, &tr_back);
        let first_inv = lidar[0].inverse();
        for (a, b) in rec.iter().zip(&lidar) {
            let want = first_inv * b;
            let d = a.inverse() * want;
            assert!(d.translation.vector.norm() < 1e-9 && d.rotation.angle() < 1e-9);
        }
        std::fs::write(dir.join("poses.npy"), encode_npy_poses(&lidar)).unwrap();
        let npy = read_npy_poses(&dir.join("poses.npy")).unwrap();
        for (a, b) in npy.iter().zip(&lidar) {
            assert!((a.inverse() * b).translation.vector.norm() < 1e-12);
        }
        std::fs::write(dir.join("bad.txt"), "1 2 3\n").unwrap();
        let e = read_poses(&dir.join("bad.txt")).unwrap_err().to_string();
        assert!(e.contains("bad.txt:1") && e.contains("12"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn npy_header_is_64_byte_aligned() {
        let b = encode_npy_poses(&[Pose::identity(); 3]);
        let header_len = usize::from(u16::from_le_bytes([b[8], b[9]]));
        assert_eq!((10 + header_len) % 64, 0);
        assert_eq!(b.len(), 10 + header_len + 3 * 128);
        assert_eq!(b[10 + header_len - 1], b'\n');
    }
}
