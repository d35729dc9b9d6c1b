use std::path::PathBuf;

/// Everything that can go wrong in this crate.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a readable checkpoint: {message}")]
    Checkpoint { path: PathBuf, message: String },
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("invalid training data: {0}")]
    Data(String),
    /// The loss became NaN or infinite, or exploded past the configured limit.
    #[error("training diverged at epoch {epoch}, batch {batch}: loss {loss} ({why})")]
    Diverged {
        epoch: usize,
        batch: usize,
        loss: f64,
        why: &'static str,
    },
    #[error("cancelled")]
    Cancelled,
    #[error("device `{0}` is not available in this build (known: cpu{1})")]
    Device(String, &'static str),
}

impl ModelError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ModelError::Io {
            path: path.into(),
            source,
        }
    }
}
