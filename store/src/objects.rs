use std::fs;
use std::path::{Path, PathBuf};

use crate::atomic::{fsync_dir, unique_suffix};
use crate::hash::{hash_file, ContentHash, FileHashMemo, FileStamp};
use crate::StoreError;

/// The file-system half of the store: artifacts named by their content hash.
///
/// Layout under the root (by default `.xslider/`):
/// `objects/<2 hex>/<62 hex>` artifacts, `tmp/` outputs being written, `work/<key>/` scratch
/// space a stage keeps across a crash (checkpoints), `logs/` one log file per node execution,
/// `registry.sqlite` the registry.
#[derive(Clone, Debug)]
pub struct ArtifactStore {
    root: PathBuf,
}

/// An output now in the store.
#[derive(Clone, Debug)]
pub struct CommittedObject {
    pub hash: ContentHash,
    pub path: PathBuf,
    pub stamp: FileStamp,
}

/// The outcome of checking an artifact against its name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ArtifactCheck {
    Intact,
    Missing,
    Corrupt { actual: ContentHash },
}

impl ArtifactStore {
    pub fn open(root: &Path) -> Result<ArtifactStore, StoreError> {
        for dir in ["objects", "tmp", "work", "logs"] {
            let path = root.join(dir);
            fs::create_dir_all(&path).map_err(StoreError::io("creating store directory", &path))?;
        }
        let root =
            fs::canonicalize(root).map_err(StoreError::io("resolving store directory", root))?;
        Ok(ArtifactStore { root })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn registry_path(&self) -> PathBuf {
        self.root.join("registry.sqlite")
    }

    pub fn object_path(&self, hash: &ContentHash) -> PathBuf {
        let hex = hash.as_str();
        self.root.join("objects").join(&hex[..2]).join(&hex[2..])
    }

    pub fn logs_dir(&self) -> PathBuf {
        self.root.join("logs")
    }

    /// A fresh path under `tmp/` for an output being written; nothing reads it until
    /// [`ArtifactStore::commit`] has moved it into `objects/`.
    pub fn temp_path(&self, label: &str) -> PathBuf {
        let label: String = label
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        self.root.join("tmp").join(format!(
            "{label}-{}-{:016x}",
            std::process::id(),
            unique_suffix()
        ))
    }

    /// Scratch directory tied to one cache key; it survives a crash so a stage can resume from its
    /// checkpoints, and is removed once the node's outputs are committed.
    pub fn work_dir(&self, key: &ContentHash) -> Result<PathBuf, StoreError> {
        let path = self.root.join("work").join(key.as_str());
        fs::create_dir_all(&path).map_err(StoreError::io("creating work directory", &path))?;
        Ok(path)
    }

    pub fn remove_work_dir(&self, key: &ContentHash) -> Result<(), StoreError> {
        let path = self.root.join("work").join(key.as_str());
        match fs::remove_dir_all(&path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                Err(StoreError::io("removing work directory", &path)(e))
            }
            _ => Ok(()),
        }
    }

    /// Moves a finished output into the store under its content hash: fsync, rename, fsync of the
    /// directory, so a crash leaves either no object or a complete one. An existing object of the
    /// same hash is replaced by an identical file, which also repairs a corrupt one. Returns the
    /// object's stamp so the caller can memoise its hash.
    pub fn commit(&self, temp: &Path) -> Result<CommittedObject, StoreError> {
        let file = fs::File::open(temp).map_err(StoreError::io("opening output", temp))?;
        file.sync_all()
            .map_err(StoreError::io("syncing output", temp))?;
        drop(file);
        let hash = hash_file(temp)?;
        let target = self.object_path(&hash);
        let dir = target.parent().expect("object paths have a parent");
        fs::create_dir_all(dir).map_err(StoreError::io("creating object directory", dir))?;
        let mut permissions = fs::metadata(temp)
            .map_err(StoreError::io("reading metadata of", temp))?
            .permissions();
        // Objects are read-only: editing one in place would silently invalidate its name.
        permissions.set_readonly(true);
        fs::set_permissions(temp, permissions)
            .map_err(StoreError::io("protecting output", temp))?;
        fs::rename(temp, &target).map_err(StoreError::io("moving output into store", &target))?;
        fsync_dir(dir)?;
        let stamp = FileStamp::of(&target)?;
        Ok(CommittedObject {
            hash,
            path: target,
            stamp,
        })
    }

    /// Checks that the object exists and still has the content its name promises; the memo makes
    /// this a `stat` unless the file changed since it was last hashed.
    pub fn check(
        &self,
        hash: &ContentHash,
        memo: &mut FileHashMemo,
    ) -> Result<ArtifactCheck, StoreError> {
        let path = self.object_path(hash);
        if !path.is_file() {
            memo.forget(&path);
            return Ok(ArtifactCheck::Missing);
        }
        let actual = memo.hash(&path)?;
        Ok(if &actual == hash {
            ArtifactCheck::Intact
        } else {
            ArtifactCheck::Corrupt { actual }
        })
    }

    /// Deletes an object (a corrupt one before it is recomputed, or garbage).
    pub fn remove(&self, hash: &ContentHash, memo: &mut FileHashMemo) -> Result<(), StoreError> {
        let path = self.object_path(hash);
        memo.forget(&path);
        match fs::remove_file(&path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                Err(StoreError::io("removing object", &path)(e))
            }
            _ => Ok(()),
        }
    }

    /// Every object in the store with its size, for garbage collection.
    pub fn list_objects(&self) -> Result<Vec<(ContentHash, u64)>, StoreError> {
        let objects = self.root.join("objects");
        let mut found = Vec::new();
        for shard in fs::read_dir(&objects).map_err(StoreError::io("listing", &objects))? {
            let shard = shard.map_err(StoreError::io("listing", &objects))?;
            let prefix = shard.file_name().to_string_lossy().into_owned();
            if !shard.path().is_dir() {
                continue;
            }
            for entry in
                fs::read_dir(shard.path()).map_err(StoreError::io("listing", shard.path()))?
            {
                let entry = entry.map_err(StoreError::io("listing", shard.path()))?;
                let name = format!("{prefix}{}", entry.file_name().to_string_lossy());
                if let Some(hash) = ContentHash::from_hex(&name) {
                    let size = entry.metadata().map(|m| m.len()).unwrap_or(0);
                    found.push((hash, size));
                }
            }
        }
        found.sort();
        Ok(found)
    }

    /// Removes leftovers of interrupted writes in `tmp/` made by processes that no longer run.
    pub fn sweep_temp(&self, is_live_pid: impl Fn(u32) -> bool) -> Result<usize, StoreError> {
        let tmp = self.root.join("tmp");
        let mut removed = 0;
        for entry in fs::read_dir(&tmp).map_err(StoreError::io("listing", &tmp))? {
            let entry = entry.map_err(StoreError::io("listing", &tmp))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            let pid = name.rsplit('-').nth(1).and_then(|p| p.parse::<u32>().ok());
            if pid.is_some_and(|pid| !is_live_pid(pid)) {
                let path = entry.path();
                let result = if path.is_dir() {
                    fs::remove_dir_all(&path)
                } else {
                    fs::remove_file(&path)
                };
                result.map_err(StoreError::io("removing stale temporary", &path))?;
                removed += 1;
            }
        }
        Ok(removed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn committed(store: &ArtifactStore, bytes: &[u8]) -> CommittedObject {
        let temp = store.temp_path("out");
        fs::write(&temp, bytes).unwrap();
        store.commit(&temp).unwrap()
    }

    #[test]
    fn commit_names_the_object_by_its_content_and_protects_it() {
        let dir = tempfile::tempdir().unwrap();
        let store = ArtifactStore::open(dir.path()).unwrap();
        let object = committed(&store, b"hello");
        assert_eq!(object.hash, crate::hash_bytes(b"hello"));
        assert_eq!(fs::read(&object.path).unwrap(), b"hello");
        assert!(fs::metadata(&object.path).unwrap().permissions().readonly());
        assert_eq!(
            fs::read_dir(dir.path().join("tmp")).unwrap().count(),
            0,
            "the temporary was moved"
        );
        // Committing the same bytes again is idempotent.
        assert_eq!(committed(&store, b"hello").path, object.path);
    }

    #[test]
    fn check_tells_intact_missing_and_corrupt_apart() {
        let dir = tempfile::tempdir().unwrap();
        let store = ArtifactStore::open(dir.path()).unwrap();
        let object = committed(&store, b"payload");
        let mut memo = FileHashMemo::default();
        assert_eq!(
            store.check(&object.hash, &mut memo).unwrap(),
            ArtifactCheck::Intact
        );
        let mut permissions = fs::metadata(&object.path).unwrap().permissions();
        #[allow(clippy::permissions_set_readonly_false)]
        permissions.set_readonly(false);
        fs::set_permissions(&object.path, permissions).unwrap();
        fs::write(&object.path, b"payloaD").unwrap();
        assert_eq!(
            store.check(&object.hash, &mut memo).unwrap(),
            ArtifactCheck::Corrupt {
                actual: crate::hash_bytes(b"payloaD")
            }
        );
        store.remove(&object.hash, &mut memo).unwrap();
        assert_eq!(
            store.check(&object.hash, &mut memo).unwrap(),
            ArtifactCheck::Missing
        );
    }

    #[test]
    fn sweep_removes_temporaries_of_dead_processes_only() {
        let dir = tempfile::tempdir().unwrap();
        let store = ArtifactStore::open(dir.path()).unwrap();
        let mine = store.temp_path("out");
        fs::write(&mine, b"x").unwrap();
        let dead = dir
            .path()
            .join("tmp")
            .join("out-999999999-0000000000000001");
        fs::write(&dead, b"y").unwrap();
        let removed = store.sweep_temp(|pid| pid == std::process::id()).unwrap();
        assert_eq!(removed, 1);
        assert!(mine.exists() && !dead.exists());
    }
}
