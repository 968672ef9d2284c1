//! The one error type of `apr-cloud`.
//!
//! Every variant that comes from a file names the file, so a message printed by a binary
//! (`apr info broken.ply`) says what was wrong and where without any extra context.

use std::path::PathBuf;

/// Errors of point-cloud construction, geometry and file I/O.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused an operation on `path`.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The file extension does not name a format this crate reads or writes.
    #[error("{path}: unknown point-cloud format (expected .bin, .pcd.bin, .ply, .pcd or .npy)")]
    UnknownFormat {
        /// The file.
        path: PathBuf,
    },
    /// The file is empty.
    #[error("{path}: file is empty")]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// A raw float file whose size is not a whole number of records.
    #[error("{path}: size {len} bytes is not a multiple of the {record} bytes of one point")]
    BadRecordSize {
        /// The file.
        path: PathBuf,
        /// File size \[bytes\].
        len: u64,
        /// Size of one point record \[bytes\].
        record: usize,
    },
    /// A header (PLY, PCD, NPY) that cannot be parsed or contradicts itself.
    #[error("{path}: bad header: {reason}")]
    BadHeader {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the offending key or value.
        reason: String,
    },
    /// A body shorter than its header promises, or a malformed value in it.
    #[error("{path}: bad body: {reason}")]
    BadBody {
        /// The file.
        path: PathBuf,
        /// What is wrong (line or byte offset where known).
        reason: String,
    },
    /// A feature of a format that is valid but not supported here (named in `what`).
    #[error("{path}: unsupported: {what}")]
    Unsupported {
        /// The file.
        path: PathBuf,
        /// The construct, e.g. `PCD DATA binary_compressed`.
        what: String,
    },
    /// Non-finite coordinates where the caller asked for them to be rejected.
    #[error("{path}: {count} points have NaN or infinite coordinates (first at point {first})")]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// Number of offending points.
        count: usize,
        /// Index of the first offending point.
        first: usize,
    },
    /// An attribute whose length differs from the number of points.
    #[error("attribute `{name}` has {got} values for {expected} points")]
    AttributeLength {
        /// Attribute name (`intensity`, `ring`, `normals`, `labels`).
        name: &'static str,
        /// Number of points.
        expected: usize,
        /// Number of values given.
        got: usize,
    },
    /// A parameter outside its domain (non-positive voxel size, k = 0, …).
    #[error("invalid parameter `{name}` = {value}: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// The offending value, formatted.
        value: String,
        /// Why it is rejected.
        reason: &'static str,
    },
    /// Coordinates that are NaN or infinite in an in-memory cloud given to an algorithm.
    #[error("point {index} has a non-finite coordinate {point:?}")]
    NonFinitePoint {
        /// Index of the point.
        index: usize,
        /// Its coordinates.
        point: [f32; 3],
    },
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn invalid(
        name: &'static str,
        value: impl std::fmt::Display,
        reason: &'static str,
    ) -> Self {
        Error::InvalidParameter {
            name,
            value: value.to_string(),
            reason,
        }
    }
}
