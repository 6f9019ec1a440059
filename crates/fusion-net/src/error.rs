//! Error type of the crate.

use std::path::PathBuf;

/// Everything that can go wrong in `fusion-net`.
///
/// Bad input never panics: it is reported as one of these variants.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum NetError {
    /// The [`crate::compact::NetConfig`] is unusable (zero widths, mismatched stage counts, …).
    #[error("invalid network config: {0}")]
    Config(String),
    /// The [`crate::compact::TrainConfig`] is unusable (negative learning rate, …).
    #[error("invalid training config: {0}")]
    TrainConfig(String),
    /// One sample of a batch failed [`crate::compact::Sample::validate`].
    #[error("invalid sample {index}: {reason}")]
    Sample {
        /// Position of the sample in the batch (0 when validated alone).
        index: usize,
        /// What is wrong with it.
        reason: String,
    },
    /// The samples of a batch do not fit together (different sizes, empty batch).
    #[error("invalid batch: {0}")]
    Batch(String),
    /// A tensor operation failed; `context` says what the crate was doing.
    #[error("tensor error while {context}: {source}")]
    Candle {
        /// What the crate was doing.
        context: &'static str,
        /// The underlying error of the tensor library.
        #[source]
        source: BackendError,
    },
    /// A checkpoint file is missing pieces, corrupt or does not match its config.
    #[error("checkpoint {}: {reason}", path.display())]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// Reading or writing a file failed.
    #[error("I/O error on {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The loss of a training step was NaN or infinite; the update was skipped.
    #[error("non-finite training loss ({0}); step skipped")]
    NonFiniteLoss(String),
    /// The compute device asked for is unknown, not built in, or not usable.
    #[error("device: {0}")]
    Device(String),
    /// Dynamic keypoint selection (crate `dks-select`) failed.
    #[error("keypoint selection failed: {0}")]
    Dks(String),
}

/// An error of the tensor library (candle) behind the networks, kept opaque so that
/// candle's types stay out of the public API; its message and source chain are kept.
#[derive(Debug)]
pub struct BackendError(candle_core::Error);

impl std::fmt::Display for BackendError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

impl std::error::Error for BackendError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        self.0.source()
    }
}

impl From<candle_core::Error> for BackendError {
    fn from(e: candle_core::Error) -> Self {
        BackendError(e)
    }
}

/// Adds a context string to candle results.
pub(crate) trait Ctx<T> {
    /// Wraps a candle error as [`NetError::Candle`] with `context`.
    fn ctx(self, context: &'static str) -> Result<T, NetError>;
}

impl<T> Ctx<T> for candle_core::Result<T> {
    fn ctx(self, context: &'static str) -> Result<T, NetError> {
        self.map_err(|source| NetError::Candle { context, source: BackendError(source) })
    }
}
