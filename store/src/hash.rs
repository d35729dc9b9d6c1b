use std::collections::HashMap;
use std::fmt;
use std::fs;
use std::io::Read;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::StoreError;

/// A BLAKE3 content hash in lower-case hex: the name of an artifact and the currency of cache keys.
#[derive(Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ContentHash(String);

impl ContentHash {
    pub fn from_hex(hex: &str) -> Option<ContentHash> {
        let valid = hex.len() == 64
            && hex
                .bytes()
                .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b));
        valid.then(|| ContentHash(hex.to_owned()))
    }
    pub fn as_str(&self) -> &str {
        &self.0
    }
    pub fn short(&self) -> &str {
        &self.0[..12]
    }
}

impl fmt::Display for ContentHash {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl fmt::Debug for ContentHash {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "ContentHash({})", self.short())
    }
}

pub fn hash_bytes(bytes: &[u8]) -> ContentHash {
    ContentHash(blake3::hash(bytes).to_hex().to_string())
}

/// Files at least this large are memory-mapped and hashed on all cores.
const PARALLEL_HASH_BYTES: u64 = 16 << 20;

/// Hashes a file at disk speed: small files are streamed in large blocks; large ones are
/// memory-mapped and hashed with BLAKE3's tree parallelism, so hashing is not bound by one core.
pub fn hash_file(path: &Path) -> Result<ContentHash, StoreError> {
    let mut file = fs::File::open(path).map_err(StoreError::io("opening", path))?;
    let mut hasher = blake3::Hasher::new();
    let size = file
        .metadata()
        .map_err(StoreError::io("reading metadata of", path))?
        .len();
    if size >= PARALLEL_HASH_BYTES {
        hasher
            .update_mmap_rayon(path)
            .map_err(StoreError::io("reading", path))?;
        return Ok(ContentHash(hasher.finalize().to_hex().to_string()));
    }
    let mut buffer = vec![0u8; 1 << 20];
    loop {
        let n = file
            .read(&mut buffer)
            .map_err(StoreError::io("reading", path))?;
        if n == 0 {
            break;
        }
        hasher.update(&buffer[..n]);
    }
    Ok(ContentHash(hasher.finalize().to_hex().to_string()))
}

/// What identifies one version of a file without reading it: if any of these change, the file
/// is hashed again.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileStamp {
    pub size_bytes: u64,
    pub mtime_ns: i64,
    pub inode: u64,
}

impl FileStamp {
    pub fn of(path: &Path) -> Result<FileStamp, StoreError> {
        let meta = fs::metadata(path).map_err(StoreError::io("reading metadata of", path))?;
        Ok(FileStamp::from_metadata(&meta))
    }
    pub fn from_metadata(meta: &fs::Metadata) -> FileStamp {
        FileStamp {
            size_bytes: meta.len(),
            mtime_ns: meta.mtime() * 1_000_000_000 + meta.mtime_nsec(),
            inode: meta.ino(),
        }
    }
}

/// Memoised file hashes keyed by path and stamp, so that a cached re-run costs a `stat` per file
/// instead of a read. The registry persists it between runs.
#[derive(Default, Debug)]
pub struct FileHashMemo {
    entries: HashMap<PathBuf, (FileStamp, ContentHash)>,
    changed: HashMap<PathBuf, (FileStamp, ContentHash)>,
}

impl FileHashMemo {
    pub fn from_entries(
        entries: impl IntoIterator<Item = (PathBuf, FileStamp, ContentHash)>,
    ) -> Self {
        let entries = entries.into_iter().map(|(p, s, h)| (p, (s, h))).collect();
        FileHashMemo {
            entries,
            changed: HashMap::new(),
        }
    }

    /// The file's content hash, read from the memo when the stamp is unchanged.
    pub fn hash(&mut self, path: &Path) -> Result<ContentHash, StoreError> {
        let stamp = FileStamp::of(path)?;
        if let Some((known, hash)) = self.entries.get(path) {
            if *known == stamp {
                return Ok(hash.clone());
            }
        }
        let hash = hash_file(path)?;
        // A file modified while it was hashed gets a new stamp; remembering the old one would
        // tie a stale hash to the new contents.
        if FileStamp::of(path)? == stamp {
            self.remember(path.to_path_buf(), stamp, hash.clone());
        }
        Ok(hash)
    }

    pub fn remember(&mut self, path: PathBuf, stamp: FileStamp, hash: ContentHash) {
        self.entries.insert(path.clone(), (stamp, hash.clone()));
        self.changed.insert(path, (stamp, hash));
    }

    pub fn forget(&mut self, path: &Path) {
        self.entries.remove(path);
        self.changed.remove(path);
    }

    /// Entries learnt since the memo was loaded: what the registry must write back.
    pub fn take_changed(&mut self) -> Vec<(PathBuf, FileStamp, ContentHash)> {
        self.changed.drain().map(|(p, (s, h))| (p, s, h)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memo_reuses_a_hash_until_the_file_changes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        fs::write(&path, b"one").unwrap();
        let mut memo = FileHashMemo::default();
        assert_eq!(memo.hash(&path).unwrap(), hash_bytes(b"one"));
        // A memo entry with a wrong hash but the file's current stamp is trusted: that is the
        // point of memoising (and why the stamp includes size, mtime and inode).
        let stamp = FileStamp::of(&path).unwrap();
        memo.remember(path.clone(), stamp, hash_bytes(b"remembered"));
        assert_eq!(memo.hash(&path).unwrap(), hash_bytes(b"remembered"));
        std::thread::sleep(std::time::Duration::from_millis(5));
        fs::write(&path, b"two!").unwrap();
        assert_eq!(memo.hash(&path).unwrap(), hash_bytes(b"two!"));
        assert_eq!(memo.take_changed().len(), 1);
    }

    #[test]
    fn file_hash_equals_hash_of_its_bytes_across_buffer_boundaries() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big");
        let bytes: Vec<u8> = (0..(20 << 20) + 17).map(|i| (i * 31 % 251) as u8).collect();
        fs::write(&path, &bytes).unwrap();
        assert_eq!(hash_file(&path).unwrap(), hash_bytes(&bytes));
    }
}
