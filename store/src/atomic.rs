use std::fs;
use std::io::Write;
use std::path::Path;

use crate::StoreError;

/// Writes `bytes` to `path` so that a crash leaves either the old file or the new one, never a
/// torn one: temporary file beside the target, fsync, rename, fsync of the directory.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), StoreError> {
    let dir = path.parent().unwrap_or_else(|| Path::new("."));
    fs::create_dir_all(dir).map_err(StoreError::io("creating directory", dir))?;
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let temp = dir.join(format!(
        ".{file_name}.tmp-{}-{}",
        std::process::id(),
        unique_suffix()
    ));
    {
        let mut file = fs::File::create(&temp).map_err(StoreError::io("creating", &temp))?;
        file.write_all(bytes)
            .map_err(StoreError::io("writing", &temp))?;
        file.sync_all().map_err(StoreError::io("syncing", &temp))?;
    }
    fs::rename(&temp, path).map_err(StoreError::io("renaming into place", path))?;
    fsync_dir(dir)
}

/// Makes a rename durable: on Linux the new directory entry survives power loss only once the
/// directory itself is synced.
pub fn fsync_dir(dir: &Path) -> Result<(), StoreError> {
    let handle = fs::File::open(dir).map_err(StoreError::io("opening directory", dir))?;
    handle
        .sync_all()
        .map_err(StoreError::io("syncing directory", dir))
}

pub(crate) fn unique_suffix() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos() as u64)
        .unwrap_or(0);
    (COUNTER.fetch_add(1, Ordering::Relaxed) << 32) ^ nanos
}

#[cfg(test)]
mod tests {
    #[test]
    fn write_atomic_replaces_whole_files_and_leaves_no_temporaries() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub").join("file.json");
        super::write_atomic(&path, b"first").unwrap();
        super::write_atomic(&path, b"second").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        assert_eq!(
            std::fs::read_dir(path.parent().unwrap()).unwrap().count(),
            1
        );
    }
}
