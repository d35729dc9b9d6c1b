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
    #[error("registry {registry}: {action}: {source}")]
    Database {
        action: &'static str,
        /// The registry's path or URL, never with a password.
        registry: String,
        #[source]
        source: sqlx::Error,
    },
    #[error("registry {registry} has schema version {found}, newer than this xslider understands ({supported}); upgrade xslider")]
    SchemaTooNew {
        registry: String,
        found: i64,
        supported: i64,
    },
    #[error("parquet {path}: {message}")]
    Parquet { path: PathBuf, message: String },
    #[error("registry {registry}: corrupt record: {message}")]
    Corrupt { registry: String, message: String },
    #[error("registry location {location:?}: {message}")]
    RegistryLocation { location: String, message: String },
    #[error("registry {path} is on a network file system ({file_system}): SQLite's locks and its write-ahead log's shared memory do not work across machines there, so runners could corrupt it; put the store on a local disk (--store DIR)")]
    NetworkFileSystem {
        path: PathBuf,
        file_system: &'static str,
    },
}

/// What a user can do about a full file system.
pub const DISK_FULL_ADVICE: &str =
    "free space on the store's file system and re-run: nothing done is lost";
/// What a user can do when another process held the registry past the busy timeout.
pub const BUSY_ADVICE: &str = "another process held the registry's write lock for longer than \
     the busy timeout (60 s): let it finish or stop it, then re-run: nothing done is lost";

impl StoreError {
    /// What the user can do about this error, where the cause is one they can remove.
    pub fn advice(&self) -> Option<&'static str> {
        match self {
            StoreError::Io { source, .. } => io_advice(source),
            StoreError::Database { source, .. } => match source {
                sqlx::Error::Database(db) => {
                    if let Some(postgres) = db.try_downcast_ref::<sqlx::postgres::PgDatabaseError>()
                    {
                        // SQLSTATE class 53: insufficient resources; 55P03: lock timeout.
                        let code = postgres.code();
                        return match code {
                            "53100" => Some(DISK_FULL_ADVICE),
                            "55P03" => Some(BUSY_ADVICE),
                            _ => None,
                        };
                    }
                    // SQLite's extended result codes carry the primary code in their low byte.
                    let code = db.code()?.parse::<i32>().ok()? & 0xff;
                    match code {
                        SQLITE_FULL => Some(DISK_FULL_ADVICE),
                        SQLITE_BUSY | SQLITE_LOCKED => Some(BUSY_ADVICE),
                        _ => None,
                    }
                }
                sqlx::Error::Io(source) => io_advice(source),
                _ => None,
            },
            _ => None,
        }
    }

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

const SQLITE_BUSY: i32 = 5;
const SQLITE_LOCKED: i32 = 6;
const SQLITE_FULL: i32 = 13;

/// Advice for an I/O error, wherever it comes from.
pub fn io_advice(error: &std::io::Error) -> Option<&'static str> {
    match error.kind() {
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded => {
            Some(DISK_FULL_ADVICE)
        }
        _ => None,
    }
}
