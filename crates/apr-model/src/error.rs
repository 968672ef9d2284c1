//! The error type of `apr-train`.

use std::path::PathBuf;

/// Everything that can go wrong in `apr-train`; each variant names the offending file, key or
/// value.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration field has an unusable value.
    #[error("invalid experiment config: {field} = {value}: {reason}")]
    Config {
        /// The dotted key inside the experiment config (`schedule.stages[1].max_distance`).
        field: String,
        /// Its value, formatted.
        value: String,
        /// Why it is invalid.
        reason: String,
    },
    /// An experiment config file could not be parsed (syntax, unknown key, wrong type).
    #[error("experiment config {origin}: {message}")]
    ConfigParse {
        /// Where the text came from (a path or `<string>`).
        origin: String,
        /// The parser's message (it names the key and line).
        message: String,
    },
    /// A file operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A checkpoint file is not one this crate wrote, or lacks something.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A checkpoint does not fit the model or config it is loaded into.
    #[error("checkpoint {path}: tensor `{name}`: {reason}")]
    CheckpointTensor {
        /// The file.
        path: PathBuf,
        /// The tensor name.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// The data of a split gave no training or validation pair.
    #[error("no {what}: {hint}")]
    NoPairs {
        /// Which pairs (`training pairs of stage pretrain`, …).
        what: String,
        /// What to check.
        hint: String,
    },
    /// A pair list names a sequence or frame the sources lack.
    #[error("pair list: pair {index} ({sequence}, {t0}, {t1}): {reason}")]
    PairList {
        /// Position of the pair in the list.
        index: usize,
        /// Its sequence name.
        sequence: String,
        /// Source frame id.
        t0: u64,
        /// Target frame id.
        t1: u64,
        /// What is missing.
        reason: String,
    },
    /// Too many steps had a non-finite loss or gradient: the run stops.
    #[error(
        "training stopped: {count} steps had a non-finite loss or gradient (limit \
         schedule.max_nonfinite_steps = {limit}); the last was stage `{stage}` epoch {epoch} \
         step {step} with loss {loss}. The last checkpoint is intact; lower \
         optimiser.learning_rate or check the data before resuming"
    )]
    NonFiniteLimit {
        /// Non-finite steps so far.
        count: usize,
        /// The configured limit.
        limit: usize,
        /// Stage name.
        stage: String,
        /// Epoch (0-based) within the stage.
        epoch: usize,
        /// Step within the epoch.
        step: usize,
        /// The offending loss value.
        loss: f64,
    },
    /// Too many steps of an epoch were skipped (no usable pair, or a non-finite loss).
    #[error(
        "training stopped: {skipped} of the {total} steps of stage `{stage}` epoch {epoch} were \
         skipped (limit schedule.max_skipped_fraction = {limit}; over the run {empty} batches had \
         no usable pair and {nonfinite} steps a non-finite loss or gradient). A batch has no \
         usable pair when every pair of it has fewer than data.min_positive_pairs positives or \
         an empty APC: check data.root, the stage's distance range and data.min_positive_pairs"
    )]
    SkippedSteps {
        /// Stage name.
        stage: String,
        /// Epoch (1-based, as the epoch records count).
        epoch: usize,
        /// Steps of the epoch skipped.
        skipped: usize,
        /// Steps of the epoch.
        total: usize,
        /// The configured fraction.
        limit: f64,
        /// Batches without a usable pair over the run.
        empty: usize,
        /// Non-finite steps over the run.
        nonfinite: usize,
    },
    /// The sample of a pair could not be prepared.
    #[error("pair ({sequence}, {t0}, {t1}): {reason}")]
    Sample {
        /// Sequence name.
        sequence: String,
        /// Source frame position.
        t0: usize,
        /// Target frame position.
        t1: usize,
        /// What went wrong.
        reason: String,
    },
    /// An error of the point-cloud layer.
    #[error(transparent)]
    Cloud(#[from] apr_cloud::Error),
    /// An error of the dataset layer.
    #[error(transparent)]
    Data(#[from] apr_data::Error),
    /// An error of APC generation.
    #[error(transparent)]
    Aggregate(#[from] apr_aggregate::Error),
    /// An error of the sparse layers.
    #[error(transparent)]
    Sparse(#[from] apr_sparse::Error),
    /// An error of the encoder.
    #[error(transparent)]
    Backbone(#[from] apr_backbone::Error),
    /// An error of registration (matching, RANSAC, ICP, FPFH) during evaluation.
    #[error(transparent)]
    Register(#[from] apr_register::Error),
    /// An error of the decoder or a loss.
    #[error(transparent)]
    Decoder(#[from] apr_decoder::Error),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl Error {
    /// A [`Error::Config`] for `field`.
    pub fn config(
        field: impl Into<String>,
        value: impl std::fmt::Display,
        reason: impl Into<String>,
    ) -> Error {
        Error::Config {
            field: field.into(),
            value: value.to_string(),
            reason: reason.into(),
        }
    }

    /// An [`Error::Io`].
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Error {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// An [`Error::Checkpoint`].
    pub fn checkpoint(path: impl Into<PathBuf>, reason: impl Into<String>) -> Error {
        Error::Checkpoint {
            path: path.into(),
            reason: reason.into(),
        }
    }
}

/// `Result` with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
