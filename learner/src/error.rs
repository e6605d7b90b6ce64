//! The learner's error type: every fallible operation of the learner core returns
//! [`LearnerError`] (through [`Result`]).

use std::path::PathBuf;

/// Errors of the learner core (models, datasets, training, policies, devices).
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// A file-system operation failed.
    #[error("I/O error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// libtorch reported an error.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    /// A configuration value is invalid.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// Input data do not match what the model or dataset expects.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// A dataset or checkpoint file is malformed.
    #[error("corrupt data in {path}: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    /// JSON (de)serialization failed.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
    /// A requested device is not usable.
    #[error("device: {0}")]
    Device(String),
    /// Something the caller asked for does not exist (no checkpoint, unknown camera...).
    #[error("not found: {0}")]
    NotFound(String),
    /// An image could not be decoded.
    #[error("image: {0}")]
    Image(String),
    /// Talking to the simulators over the bridge failed.
    #[error(transparent)]
    Bridge(#[from] bridge::BridgeError),
    /// The experiment could not go on (no simulator, a phase failed).
    #[error("{0}")]
    Other(String),
}

impl From<bridge::keys::KeyError> for LearnerError {
    fn from(e: bridge::keys::KeyError) -> Self {
        LearnerError::Bridge(e.into())
    }
}

impl From<bridge::codec::WireError> for LearnerError {
    fn from(e: bridge::codec::WireError) -> Self {
        LearnerError::Bridge(e.into())
    }
}

/// Result alias of the learner core.
pub type Result<T> = std::result::Result<T, LearnerError>;

/// Attaches a path to an `std::io::Error`.
pub(crate) trait IoContext<T> {
    fn at(self, path: impl Into<PathBuf>) -> Result<T>;
}

impl<T> IoContext<T> for std::io::Result<T> {
    fn at(self, path: impl Into<PathBuf>) -> Result<T> {
        self.map_err(|source| LearnerError::Io {
            path: path.into(),
            source,
        })
    }
}
