//! Point-cloud files. This module is the only place in `apr-cloud` that touches the file system.
//!
//! | format | extension | read | write | attributes stored |
//! |---|---|---|---|---|
//! | KITTI velodyne | `.bin` | memory map | yes | intensity (0 written where absent) |
//! | nuScenes LiDAR | `.pcd.bin` | memory map | yes | intensity, ring (0 written where absent) |
//! | PLY | `.ply` | ASCII, binary LE and BE | binary LE (ASCII via [`write_ply`]) | intensity, normals, ring, labels |
//! | PCD | `.pcd` | ASCII, binary, binary_compressed (LZF) | binary (others via [`write_pcd`]) | intensity, normals, ring, labels |
//! | NumPy | `.npy` | `<f4`/`<f8`, `N×k`, `k ≥ 3` | `<f4`, `N×3/4/5` | intensity (col 3), ring (col 4) |
//!
//! [`read()`] and [`write()`] choose the format from the extension ([`Format::from_path`];
//! `.pcd.bin` is recognised before `.bin`). [`decode`] and [`encode`] do the same on bytes in
//! memory, which is what the property tests and `cargo xtask fuzz-readers` drive. The generic
//! `.npy` functions ([`read_npy_f64`], [`write_npy_f64`], …) read and write arrays of any shape,
//! e.g. the `K×4×4` pose stacks of converted nuScenes sequences.
//!
//! **Why hand-written readers, not crates.** Speed: measured on this machine class before these
//! readers were written (figures repeated in docs/PERFORMANCE.md, 'apr-cloud I/O'), a
//! hand-written binary PLY took 0.8 ms to read and 0.4 ms to write 120k points against 100 ms /
//! 76 ms for `ply-rs-bw`, and `pcd-rs` wrote in 53 ms; a KITTI frame is read hundreds of times
//! per training epoch. Fewer dependencies. And typed errors: every failure is an [`Error`]
//! naming the file and what is wrong (the offending key, value, point or byte offset), never a
//! panic and never a generic parse error.
//!
//! **Bad input.** Every reader checks what its header promises against the bytes it has before
//! allocating, so a header claiming 10¹⁸ points costs nothing; record sizes, empty files,
//! truncated bodies, unknown types, missing `x`/`y`/`z`, PCD `WIDTH·HEIGHT ≠ POINTS` and
//! non-integral ring/label values are errors. Fuzzing: 11,000,000 seeded mutated and random
//! inputs ran through every decoder without a panic or an abort —
//! `cargo xtask fuzz-readers --inputs 1000000 --seed 1` and `--inputs 10000000 --seed 2`
//! (2026-12-14; the first run before a fix found a PCD header whose 4·10⁹ `COUNT` allocated
//! 32 GB for zero points). Property tests in `tests/io_fuzz.rs` repeat this on every
//! `cargo test` (a few thousand inputs).
//!
//! **Non-finite points.** Decoders keep NaN/infinite coordinates; [`read_with`] then applies a
//! [`NonFinitePolicy`]: by default such points are dropped and counted
//! ([`ReadOutcome::num_non_finite`]), because organised PCD files legitimately mark missing
//! returns with NaN; [`NonFinitePolicy::Reject`] turns them into [`Error::NonFinite`].

mod columns;
mod kitti;
mod lzf;
mod npy;
mod nuscenes;
mod pcd;
mod ply;

pub use kitti::{decode_kitti_bin, encode_kitti_bin, read_kitti_bin, write_kitti_bin};
pub use npy::{
    decode_npy_cloud, decode_npy_f32, decode_npy_f64, encode_npy_cloud, encode_npy_f32,
    encode_npy_f64, read_npy_f32, read_npy_f64, write_npy_f32, write_npy_f64,
};
pub use nuscenes::{
    decode_nuscenes_bin, encode_nuscenes_bin, read_nuscenes_bin, write_nuscenes_bin,
};
pub use pcd::{PcdEncoding, decode_pcd, encode_pcd, write_pcd};
pub use ply::{PlyEncoding, decode_ply, encode_ply, write_ply};

/// LZF (liblzf) decompression as PCD `binary_compressed` uses it, exposed for fuzzing.
pub use lzf::{compress as lzf_compress, decompress as lzf_decompress};

use std::io::Write;
use std::path::Path;

use crate::{Error, PointCloud, Result};

/// A point-cloud file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Format {
    /// KITTI velodyne `.bin`: `f32` x, y, z, reflectance.
    KittiBin,
    /// nuScenes `.pcd.bin`: `f32` x, y, z, intensity, ring.
    NuScenesBin,
    /// Stanford PLY (`.ply`).
    Ply,
    /// Point Cloud Library PCD (`.pcd`).
    Pcd,
    /// NumPy `.npy`, an `N×k` array.
    Npy,
}

impl Format {
    /// Every format.
    pub const ALL: [Format; 5] = [
        Format::KittiBin,
        Format::NuScenesBin,
        Format::Ply,
        Format::Pcd,
        Format::Npy,
    ];

    /// The format named by `path`'s extension (case-insensitive; `.pcd.bin` before `.bin`).
    pub fn from_path(path: &Path) -> Result<Format> {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        let format = if name.ends_with(".pcd.bin") {
            Format::NuScenesBin
        } else if name.ends_with(".bin") {
            Format::KittiBin
        } else if name.ends_with(".ply") {
            Format::Ply
        } else if name.ends_with(".pcd") {
            Format::Pcd
        } else if name.ends_with(".npy") {
            Format::Npy
        } else {
            return Err(Error::UnknownFormat { path: path.into() });
        };
        Ok(format)
    }

    /// A short human-readable name.
    pub fn name(self) -> &'static str {
        match self {
            Format::KittiBin => "KITTI .bin",
            Format::NuScenesBin => "nuScenes .pcd.bin",
            Format::Ply => "PLY",
            Format::Pcd => "PCD",
            Format::Npy => "NumPy .npy",
        }
    }

    /// The file extension, without the leading dot.
    pub fn extension(self) -> &'static str {
        match self {
            Format::KittiBin => "bin",
            Format::NuScenesBin => "pcd.bin",
            Format::Ply => "ply",
            Format::Pcd => "pcd",
            Format::Npy => "npy",
        }
    }

    /// The attributes [`write()`] stores in this format (others are dropped on writing).
    pub fn stored_attributes(self) -> &'static [&'static str] {
        match self {
            Format::KittiBin => &["intensity"],
            Format::NuScenesBin | Format::Npy => &["intensity", "ring"],
            Format::Ply | Format::Pcd => &["intensity", "ring", "normals", "labels"],
        }
    }
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Names of the attributes `cloud` has, in a fixed order.
pub fn attribute_names(cloud: &PointCloud) -> Vec<&'static str> {
    let mut names = Vec::new();
    if cloud.intensity().is_some() {
        names.push("intensity");
    }
    if cloud.ring().is_some() {
        names.push("ring");
    }
    if cloud.normals().is_some() {
        names.push("normals");
    }
    if cloud.labels().is_some() {
        names.push("labels");
    }
    names
}

/// What to do with points whose coordinates are NaN or infinite.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NonFinitePolicy {
    /// Drop them and count them in [`ReadOutcome::num_non_finite`] (organised PCD files mark
    /// missing returns with NaN).
    #[default]
    Drop,
    /// Fail with [`Error::NonFinite`].
    Reject,
}

/// Options of [`read_with`] and [`decode_with`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReadOptions {
    /// Treatment of NaN/infinite coordinates.
    pub non_finite: NonFinitePolicy,
}

/// The result of [`read_with`].
#[derive(Debug, Clone, PartialEq)]
pub struct ReadOutcome {
    /// The cloud, without the points the policy dropped.
    pub cloud: PointCloud,
    /// The format it was read as.
    pub format: Format,
    /// Number of points with NaN or infinite coordinates in the file (dropped under
    /// [`NonFinitePolicy::Drop`]).
    pub num_non_finite: usize,
}

/// Reads a point cloud, format from the extension, dropping non-finite points.
pub fn read(path: &Path) -> Result<PointCloud> {
    read_with(path, &ReadOptions::default()).map(|o| o.cloud)
}

/// Reads a point cloud, format from the extension, with the given options.
pub fn read_with(path: &Path, options: &ReadOptions) -> Result<ReadOutcome> {
    let format = Format::from_path(path)?;
    let map = map_file(path)?;
    decode_with(format, &map, path, options)
}

/// Memory-maps a whole file read-only ([`Error::Empty`] for an empty one, which cannot be
/// mapped).
pub(crate) fn map_file(path: &Path) -> Result<memmap2::Mmap> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    if len == 0 {
        return Err(Error::Empty { path: path.into() });
    }
    // SAFETY: the map is read-only and every caller drops it before returning; a concurrent
    // truncation of the file by another process is outside what any mmap-based reader can
    // defend against.
    // `populate` pre-faults the whole map in one call: every byte is read anyway, and one
    // fault per page would cost more than the decoding.
    unsafe { memmap2::MmapOptions::new().populate().map(&file) }.map_err(|e| Error::io(path, e))
}

/// Decodes the bytes of a file in `format`, keeping non-finite points. `path` only names the
/// input in errors.
pub fn decode(format: Format, bytes: &[u8], path: &Path) -> Result<PointCloud> {
    if bytes.is_empty() {
        return Err(Error::Empty { path: path.into() });
    }
    match format {
        Format::KittiBin => {
            check_records(bytes, 16, path)?;
            Ok(decode_kitti_bin(bytes))
        }
        Format::NuScenesBin => decode_nuscenes_bin(bytes, path),
        Format::Ply => decode_ply(bytes, path),
        Format::Pcd => decode_pcd(bytes, path),
        Format::Npy => decode_npy_cloud(bytes, path),
    }
}

/// [`decode`] followed by the non-finite policy of `options`.
pub fn decode_with(
    format: Format,
    bytes: &[u8],
    path: &Path,
    options: &ReadOptions,
) -> Result<ReadOutcome> {
    let cloud = decode(format, bytes, path)?;
    let (cloud, num_non_finite) = apply_non_finite(cloud, options.non_finite, path)?;
    Ok(ReadOutcome {
        cloud,
        format,
        num_non_finite,
    })
}

fn apply_non_finite(
    cloud: PointCloud,
    policy: NonFinitePolicy,
    path: &Path,
) -> Result<(PointCloud, usize)> {
    let Some(first) = cloud.first_non_finite() else {
        return Ok((cloud, 0));
    };
    let finite = |p: &[f32; 3]| p.iter().all(|c| c.is_finite());
    let count = cloud.positions().iter().filter(|p| !finite(p)).count();
    match policy {
        NonFinitePolicy::Reject => Err(Error::NonFinite {
            path: path.into(),
            count,
            first,
        }),
        NonFinitePolicy::Drop => {
            tracing::debug!(path = %path.display(), count, "dropped non-finite points");
            Ok((cloud.filter(|_, p| finite(p)), count))
        }
    }
}

/// Checks that a raw float file holds a whole number of `record`-byte points.
pub(crate) fn check_records(bytes: &[u8], record: usize, path: &Path) -> Result<()> {
    if bytes.is_empty() {
        return Err(Error::Empty { path: path.into() });
    }
    if !bytes.len().is_multiple_of(record) {
        return Err(Error::BadRecordSize {
            path: path.into(),
            len: bytes.len() as u64,
            record,
        });
    }
    Ok(())
}

/// Encodes a cloud in `format` (PLY binary little-endian, PCD binary, `.npy` `<f4`).
pub fn encode(format: Format, cloud: &PointCloud) -> Vec<u8> {
    let dropped: Vec<&str> = attribute_names(cloud)
        .into_iter()
        .filter(|a| !format.stored_attributes().contains(a))
        .collect();
    if !dropped.is_empty() {
        tracing::debug!(%format, ?dropped, "attributes not stored by the format");
    }
    match format {
        Format::KittiBin => encode_kitti_bin(cloud),
        Format::NuScenesBin => encode_nuscenes_bin(cloud),
        Format::Ply => encode_ply(cloud, PlyEncoding::BinaryLittleEndian),
        Format::Pcd => encode_pcd(cloud, PcdEncoding::Binary),
        Format::Npy => encode_npy_cloud(cloud),
    }
}

/// Writes a cloud atomically, format from the extension (see [`encode`]).
pub fn write(path: &Path, cloud: &PointCloud) -> Result<()> {
    let format = Format::from_path(path)?;
    write_atomic(path, &encode(format, cloud))
}

/// Reads a rigid transform written as a 4×4 or 3×4 row-major text matrix (numbers separated
/// by whitespace or commas; the `gt.txt` of a pair, a `target_from_source` of `apr register
/// --out-pose`). The rotation part is used as written; non-finite entries and other counts are
/// errors naming the file.
pub fn read_pose_matrix(path: &Path) -> Result<crate::Pose> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let bad = |reason: String| Error::BadBody {
        path: path.to_path_buf(),
        reason,
    };
    let values: Vec<f64> = text
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<f64>()
                .map_err(|_| bad(format!("`{s}` is not a number")))
        })
        .collect::<Result<_>>()?;
    if values.len() != 16 && values.len() != 12 {
        return Err(bad(format!(
            "expected a 4x4 or 3x4 matrix (16 or 12 numbers), found {} numbers",
            values.len()
        )));
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(bad("the matrix has a non-finite entry".to_string()));
    }
    let rows: [[f64; 4]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| values[4 * r + c]));
    Ok(crate::pose_from_rows(&rows))
}

/// Writes `bytes` to `path` atomically ([`write_atomic_with`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// The one atomic file writer of the workspace (every file the project writes goes through
/// it): `write` fills a temporary file `.<name>.tmp<pid>` next to `path`, which is flushed and
/// synced to disk (`fsync`), renamed onto `path`, and the folder synced, so a crash at any point
/// leaves the old file or the new one under the final name, never a torn one. If `write` (or
/// anything after it) fails, `path` keeps its previous content and the temporary file is
/// removed.
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| Error::io(path, std::io::Error::other("no file name")))?;
    let tmp = dir.join(temporary_name(&name.to_string_lossy()));
    let result = (|| {
        let mut file = std::fs::File::create(&tmp)?;
        {
            let mut buffered = std::io::BufWriter::new(&mut file);
            write(&mut buffered)?;
            buffered.flush()?;
        }
        file.sync_all()?;
        drop(file);
        std::fs::rename(&tmp, path)?;
        // Make the rename itself durable.
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(|e| Error::io(path, e))
}

/// The temporary file [`write_atomic_with`] writes `name` through: `.<name>.tmp<pid>`.
fn temporary_name(name: &str) -> String {
    format!(".{name}.tmp{}", std::process::id())
}

/// Whether `file_name` is a temporary of [`write_atomic_with`] (of any process).
pub fn is_temporary_name(file_name: &str) -> bool {
    file_name.starts_with('.')
        && file_name
            .rsplit_once(".tmp")
            .is_some_and(|(_, pid)| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
}

/// Removes the temporaries that writes interrupted by a kill left in `dir` (a kill between
/// creating and renaming one leaves it behind); returns the paths removed. Call it when no
/// other process writes into `dir`.
pub fn remove_stale_temporaries(dir: &Path) -> Result<Vec<std::path::PathBuf>> {
    let mut removed = Vec::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(removed),
        Err(e) => return Err(Error::io(dir, e)),
    };
    for e in entries.flatten() {
        if is_temporary_name(&e.file_name().to_string_lossy()) {
            std::fs::remove_file(e.path()).map_err(|err| Error::io(e.path(), err))?;
            removed.push(e.path());
        }
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_matrices_read_in_every_written_form_and_name_the_file_when_bad() {
        let dir = std::env::temp_dir().join(format!("apr-pose-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("gt.txt");
        for text in [
            "1 0 0 2\n0 1 0 3\n0 0 1 4\n0 0 0 1\n",
            "1,0,0,2, 0,1,0,3, 0,0,1,4",
        ] {
            std::fs::write(&p, text).unwrap();
            let t = read_pose_matrix(&p).unwrap().translation.vector;
            assert_eq!([t.x, t.y, t.z], [2.0, 3.0, 4.0]);
        }
        for (text, needle) in [
            ("1 0 0 2\n0 1 0 3\n", "found 8 numbers"),
            ("1 0 0 x\n0 1 0 3\n0 0 1 4\n", "`x` is not a number"),
            ("1 0 0 inf\n0 1 0 3\n0 0 1 4\n", "non-finite"),
        ] {
            std::fs::write(&p, text).unwrap();
            let e = read_pose_matrix(&p).unwrap_err().to_string();
            assert!(e.contains("gt.txt") && e.contains(needle), "{e}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn format_from_extension() {
        let f = |s: &str| Format::from_path(Path::new(s));
        assert_eq!(f("a/000000.bin").unwrap(), Format::KittiBin);
        assert_eq!(
            f("n008__LIDAR_TOP__1.pcd.bin").unwrap(),
            Format::NuScenesBin
        );
        assert_eq!(f("X.PLY").unwrap(), Format::Ply);
        assert_eq!(f("x.pcd").unwrap(), Format::Pcd);
        assert_eq!(f("poses.npy").unwrap(), Format::Npy);
        assert!(matches!(f("x.las"), Err(Error::UnknownFormat { .. })));
        assert!(matches!(f("bin"), Err(Error::UnknownFormat { .. })));
    }

    #[test]
    fn non_finite_policy() {
        let cloud = PointCloud::with_intensity(
            vec![
                [0.0, 0.0, 0.0],
                [f32::NAN, 1.0, 2.0],
                [1.0, f32::INFINITY, 0.0],
            ],
            vec![0.1, 0.2, 0.3],
        )
        .unwrap();
        let bytes = encode(Format::KittiBin, &cloud);
        let p = Path::new("n.bin");
        let out = decode_with(Format::KittiBin, &bytes, p, &ReadOptions::default()).unwrap();
        assert_eq!(out.num_non_finite, 2);
        assert_eq!(out.cloud.positions(), &[[0.0, 0.0, 0.0]]);
        assert_eq!(out.cloud.intensity(), Some(&[0.1f32][..]));
        let reject = ReadOptions {
            non_finite: NonFinitePolicy::Reject,
        };
        match decode_with(Format::KittiBin, &bytes, p, &reject) {
            Err(Error::NonFinite { count, first, .. }) => assert_eq!((count, first), (2, 1)),
            other => panic!("expected NonFinite, got {other:?}"),
        }
    }

    #[test]
    fn kitti_record_size_checked() {
        let p = Path::new("k.bin");
        assert!(matches!(
            decode(Format::KittiBin, &[0u8; 17], p),
            Err(Error::BadRecordSize { record: 16, .. })
        ));
        assert!(matches!(
            decode(Format::KittiBin, &[], p),
            Err(Error::Empty { .. })
        ));
    }
}
