use std::path::PathBuf;

/// Everything that can go wrong in the store, with the file or database call at fault.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{action} {path}: {source}")]
    Io {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("registry {path}: {action}: {source}")]
    Database {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: sqlx::Error,
    },
    #[error("registry {path} has schema version {found}, newer than this xslider understands ({supported}); upgrade xslider")]
    SchemaTooNew {
        path: PathBuf,
        found: i64,
        supported: i64,
    },
    #[error("parquet {path}: {message}")]
    Parquet { path: PathBuf, message: String },
    #[error("registry {path}: corrupt record: {message}")]
    Corrupt { path: PathBuf, message: String },
}

impl StoreError {
    pub(crate) fn io(
        action: &'static str,
        path: impl Into<PathBuf>,
    ) -> impl FnOnce(std::io::Error) -> StoreError {
        let path = path.into();
        move |source| StoreError::Io {
            action,
            path,
            source,
        }
    }
}
