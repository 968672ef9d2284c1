//! The one error type of `apr-aggregate`.

use std::path::PathBuf;

/// A boxed error from a [`crate::FrameSource`] (the dataset crate's own error type).
pub type SourceError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Errors of non-key-frame selection, aggregation and the APC cache.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A geometry or file error from `apr-cloud`.
    #[error(transparent)]
    Cloud(#[from] apr_cloud::Error),
    /// The frame source could not deliver a frame.
    #[error("loading frame {index} of `{sequence}`: {source}")]
    Source {
        /// The source's name (dataset and sequence).
        sequence: String,
        /// Position of the frame in the sequence.
        index: usize,
        /// What the source said.
        source: SourceError,
    },
    /// A frame index past the end of the sequence.
    #[error("frame index {index} is out of range: `{sequence}` has {num_frames} frames")]
    FrameOutOfRange {
        /// The source's name.
        sequence: String,
        /// The offending index.
        index: usize,
        /// Number of frames.
        num_frames: usize,
    },
    /// The key frame lacks ψ non-key frames farther than i·α on one side (as FCGF_APR's
    /// `_get_complement_frames` rejects it).
    #[error(
        "frame {index} of `{sequence}` has no complete neighbourhood of {num_per_side} non-key \
         frames per side spaced {spacing} m within {window_frames} frames"
    )]
    IncompleteNeighbourhood {
        /// The source's name.
        sequence: String,
        /// The key frame's position.
        index: usize,
        /// ψ.
        num_per_side: usize,
        /// α \[m\].
        spacing: f64,
        /// The search window \[frames\].
        window_frames: usize,
    },
    /// The key frame has no points, so the crop radius (its maximum range) is undefined.
    #[error("key frame {index} of `{sequence}` is empty: its maximum range is undefined")]
    EmptyKeyFrame {
        /// The source's name.
        sequence: String,
        /// The key frame's position.
        index: usize,
    },
    /// A configuration value outside its domain.
    #[error("invalid parameter `{name}` = {value}: {reason}")]
    InvalidParameter {
        /// Field name.
        name: &'static str,
        /// The offending value, formatted.
        value: String,
        /// Why it is rejected.
        reason: &'static str,
    },
    /// The cache folder or one of its files could not be read or written.
    #[error("APC cache {path}: {source}")]
    CacheIo {
        /// The file or folder.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// A cache entry whose key file does not match the request (hash collision or tampering).
    #[error("APC cache {path}: {reason}")]
    CacheCorrupt {
        /// The entry.
        path: PathBuf,
        /// What does not match.
        reason: String,
    },
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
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
