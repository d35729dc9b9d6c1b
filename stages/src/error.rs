use std::path::PathBuf;

/// Errors of the built-in stages; each names the file and, where there is one, the line and
/// column at fault.
#[derive(Debug, thiserror::Error)]
pub enum StagesError {
    #[error("{path}:{line}: {message}")]
    BadRecord {
        path: PathBuf,
        line: u64,
        message: String,
    },
    #[error("{path}: {message}")]
    BadFile { path: PathBuf, message: String },
    #[error("column `{column}`: {message}")]
    BadColumn { column: String, message: String },
    #[error(transparent)]
    Store(#[from] xslider_store::StoreError),
    #[error("arrow: {0}")]
    Arrow(#[from] arrow::error::ArrowError),
    #[error(transparent)]
    Model(#[from] xslider_models::ModelError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl StagesError {
    /// Into the engine's error with its kind: bad input for bad records, files and columns.
    /// (A plain `?` also converts, but classifies everything as a failure.)
    pub fn into_stage_error(self) -> xslider_pipeline::StageError {
        let error = self;
        let kind = match &error {
            StagesError::BadRecord { .. }
            | StagesError::BadFile { .. }
            | StagesError::BadColumn { .. }
            | StagesError::Model(xslider_models::ModelError::Config(_))
            | StagesError::Model(xslider_models::ModelError::Data(_))
            | StagesError::Model(xslider_models::ModelError::Checkpoint { .. }) => {
                xslider_pipeline::StageErrorKind::BadInput
            }
            StagesError::Model(xslider_models::ModelError::Cancelled) => {
                return xslider_pipeline::StageError::cancelled()
            }
            _ => xslider_pipeline::StageErrorKind::Failed,
        };
        xslider_pipeline::StageError {
            kind,
            source: Box::new(error),
        }
    }
}
