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
    Arrow(#[from] arrow_schema::ArrowError),
    #[error(transparent)]
    Model(#[from] xslider_models::ModelError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// `?` files a stage error by what went wrong: bad records, files and columns, and a model or
/// checkpoint that does not fit, are bad input; a cancelled training is cancelled; the rest
/// (I/O, the store, arrow) failures.
impl xslider_pipeline::ErrorClass for StagesError {
    fn class(&self) -> xslider_pipeline::StageErrorKind {
        use xslider_models::ModelError;
        use xslider_pipeline::StageErrorKind;
        match self {
            StagesError::BadRecord { .. }
            | StagesError::BadFile { .. }
            | StagesError::BadColumn { .. }
            | StagesError::Model(ModelError::Config(_))
            | StagesError::Model(ModelError::Data(_))
            | StagesError::Model(ModelError::Checkpoint { .. }) => StageErrorKind::BadInput,
            StagesError::Model(ModelError::Cancelled) => StageErrorKind::Cancelled,
            _ => StageErrorKind::Failed,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use xslider_pipeline::{StageError, StageErrorKind};

    /// What a bare `?` makes of each error: the class follows the case, with no conversion at
    /// the call.
    fn class_of(result: Result<(), StagesError>) -> StageErrorKind {
        let staged = || -> Result<(), StageError> {
            result?;
            Ok(())
        };
        staged().unwrap_err().kind
    }

    #[test]
    fn a_bare_question_mark_files_each_error_by_its_case() {
        let bad_file = StagesError::BadFile {
            path: "x.csv".into(),
            message: "no header".into(),
        };
        assert_eq!(class_of(Err(bad_file)), StageErrorKind::BadInput);
        let bad_column = StagesError::BadColumn {
            column: "t".into(),
            message: "not a number".into(),
        };
        assert_eq!(class_of(Err(bad_column)), StageErrorKind::BadInput);
        let cancelled = StagesError::Model(xslider_models::ModelError::Cancelled);
        assert_eq!(class_of(Err(cancelled)), StageErrorKind::Cancelled);
        let io = StagesError::Io {
            path: "out".into(),
            source: std::io::Error::other("disk full"),
        };
        assert_eq!(class_of(Err(io)), StageErrorKind::Failed);
        let plain = || -> Result<(), StageError> {
            Err(std::io::Error::other("disk full"))?;
            Ok(())
        };
        assert_eq!(plain().unwrap_err().kind, StageErrorKind::Failed);
    }
}
