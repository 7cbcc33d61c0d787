//! One error type for everything the lab reads, writes and checks; every variant names its file
//! or its command-line flag.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum LabError {
    #[error("{flag} {value}: {allowed}")]
    Argument {
        flag: &'static str,
        value: String,
        allowed: String,
    },
    #[error("{}: cannot read: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: missing ({what})", path.display())]
    Missing { path: PathBuf, what: String },
    #[error("{}: {reason}", path.display())]
    Malformed { path: PathBuf, reason: String },
    #[error("{}: not a {dataset} root: expected {expected}", root.display())]
    Layout {
        root: PathBuf,
        dataset: &'static str,
        expected: String,
    },
    #[error("{0}")]
    Options(String),
    #[error("{method}: {reason}")]
    Predict { method: String, reason: String },
    #[error("{}: cannot write: {reason}", path.display())]
    Write { path: PathBuf, reason: String },
    #[error("{}: {source}", path.display())]
    File {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Model(#[from] didsee_model::ModelError),
    /// Not the error's `source`: the message already includes it (a chain would repeat it).
    #[error("tensor: {0}")]
    Tensor(candle_core::Error),
}

impl From<candle_core::Error> for LabError {
    fn from(e: candle_core::Error) -> Self {
        Self::Tensor(e)
    }
}

impl LabError {
    pub fn malformed(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Self::Malformed {
            path: path.into(),
            reason: reason.into(),
        }
    }
    pub fn write(path: impl Into<PathBuf>, reason: impl ToString) -> Self {
        Self::Write {
            path: path.into(),
            reason: reason.to_string(),
        }
    }
}

/// Attaches the file a filesystem call was about.
pub(crate) trait PathContext<T> {
    fn at(self, path: &std::path::Path) -> Result<T, LabError>;
}

impl<T> PathContext<T> for std::io::Result<T> {
    fn at(self, path: &std::path::Path) -> Result<T, LabError> {
        self.map_err(|source| LabError::File {
            path: path.to_path_buf(),
            source,
        })
    }
}
