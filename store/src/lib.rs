//! The store: content-addressed artifacts on the local file system and the SQLite run registry.
//!
//! Architecture invariant: this crate knows nothing of stages, experiments' YAML or the DAG. It
//! stores bytes under their content hash and records what the pipeline tells it to record.

mod atomic;
mod error;
mod hash;
mod objects;
pub mod registry;
pub mod table;

pub use atomic::{fsync_dir, write_atomic};
pub use error::{io_advice, StoreError, BUSY_ADVICE, DISK_FULL_ADVICE};
pub use hash::{hash_bytes, hash_file, ContentHash, FileHashMemo, FileStamp};
pub use objects::{ArtifactCheck, ArtifactStore, CommittedObject};
pub use registry::Registry;

/// Milliseconds since the Unix epoch, the registry's time unit.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}
