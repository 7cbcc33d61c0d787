use std::path::PathBuf;

/// Everything loading or running the model can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("{file}: `{field}` = {value} is not supported; allowed: {allowed}")]
    Unsupported {
        file: String,
        field: &'static str,
        value: String,
        allowed: &'static str,
    },
    #[error("{0}")]
    Invalid(String),
    /// Not the error's `source`: the message already includes it (a chain would repeat it).
    #[error("candle: {0}")]
    Candle(candle_core::Error),
    #[error("interrupted: the prediction was stopped before it finished")]
    Interrupted,
    #[error(transparent)]
    Bf16(#[from] crate::bf16::Bf16Error),
}

pub type Result<T> = std::result::Result<T, ModelError>;

impl From<candle_core::Error> for ModelError {
    fn from(e: candle_core::Error) -> Self {
        Self::Candle(e)
    }
}

pub(crate) fn unsupported(
    file: &str,
    field: &'static str,
    value: impl std::fmt::Debug,
    allowed: &'static str,
) -> ModelError {
    ModelError::Unsupported {
        file: file.to_string(),
        field,
        value: format!("{value:?}"),
        allowed,
    }
}
