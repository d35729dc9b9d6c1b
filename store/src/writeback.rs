//! A file that hands its bytes to the disk while it is still being written.
//!
//! Every artifact is fsynced before it is committed, and a stage's tables run to hundreds of
//! megabytes. Left to itself the kernel keeps them dirty in the page cache until that fsync,
//! which then waits for the whole file to reach the disk while the core idles. Starting the
//! writeback of each finished stretch as the writer moves on (`sync_file_range` with
//! `SYNC_FILE_RANGE_WRITE`, which queues the pages and returns) overlaps the disk with the
//! stage's work, so the closing fsync finds less left to wait for. Durability is the fsync's
//! alone (the store's commit, `objects.rs`): an error of the early writeback surfaces there.

use std::fs::File;
use std::io::{self, Write};

/// Bytes between two writeback requests: large enough that the requests cost nothing against
/// the writing, small enough that the disk starts early.
const STRETCH: u64 = 8 << 20;

/// A [`File`] written from its start, front to back, that starts the writeback of every
/// [`STRETCH`] written.
pub struct WritebackFile {
    file: File,
    written: u64,
    /// Everything before this offset has been handed to the disk.
    requested: u64,
}

impl WritebackFile {
    pub fn new(file: File) -> WritebackFile {
        WritebackFile {
            file,
            written: 0,
            requested: 0,
        }
    }

    /// The file once it is whole, for its closing fsync: the writeback of what no stretch has
    /// covered starts here, so that the disk has all of it by the time the fsync comes.
    pub fn into_inner(self) -> File {
        if self.written > self.requested {
            let _ = start_writeback(&self.file, self.requested, self.written - self.requested);
        }
        self.file
    }

    fn written(&mut self, bytes: usize) {
        self.written += bytes as u64;
        if let Some((offset, length)) = next_stretch(self.requested, self.written) {
            // Only a hint: the pages stay dirty until written either way, and a failed write
            // shows at the fsync that every artifact ends with.
            let _ = start_writeback(&self.file, offset, length);
            self.requested = offset + length;
        }
    }
}

/// The stretch to hand to the disk once `written` bytes are out and those before `requested`
/// have been: whole stretches only, so that a page the writer is still filling waits.
fn next_stretch(requested: u64, written: u64) -> Option<(u64, u64)> {
    let whole = (written - requested) / STRETCH * STRETCH;
    (whole > 0).then_some((requested, whole))
}

#[cfg(target_os = "linux")]
fn start_writeback(file: &File, offset: u64, length: u64) -> io::Result<()> {
    use std::os::fd::AsRawFd;
    // The offsets' C type differs between C libraries (off64_t in glibc, off_t in musl).
    let (Ok(offset), Ok(length)) = (offset.try_into(), length.try_into()) else {
        return Err(io::Error::from(io::ErrorKind::InvalidInput));
    };
    // SAFETY: the descriptor is open for as long as `file` is borrowed, and the call reads no
    // memory of ours.
    let status = unsafe {
        libc::sync_file_range(
            file.as_raw_fd(),
            offset,
            length,
            libc::SYNC_FILE_RANGE_WRITE,
        )
    };
    if status == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

#[cfg(not(target_os = "linux"))]
fn start_writeback(_file: &File, _offset: u64, _length: u64) -> io::Result<()> {
    Ok(())
}

impl Write for WritebackFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.file.write(buf)?;
        self.written(n);
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.file.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stretches_are_whole_contiguous_and_leave_the_tail() {
        assert_eq!(next_stretch(0, STRETCH - 1), None);
        assert_eq!(next_stretch(0, STRETCH), Some((0, STRETCH)));
        assert_eq!(
            next_stretch(STRETCH, 3 * STRETCH + 5),
            Some((STRETCH, 2 * STRETCH))
        );
        assert_eq!(next_stretch(3 * STRETCH, 3 * STRETCH + 5), None);
    }

    #[test]
    fn the_file_holds_what_was_written_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("file");
        let mut file = WritebackFile::new(File::create(&path).unwrap());
        let mut expected = Vec::new();
        // Pieces of odd sizes across several stretches, through both write methods.
        let mut state = 7u32;
        while expected.len() < 3 * STRETCH as usize + 12_345 {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let piece: Vec<u8> = (0..(state >> 12) as usize % 1_000_003)
                .map(|i| (i as u32 ^ state) as u8)
                .collect();
            if state.is_multiple_of(2) {
                file.write_all(&piece).unwrap();
            } else {
                let mut rest = &piece[..];
                while !rest.is_empty() {
                    let n = file.write(rest).unwrap();
                    rest = &rest[n..];
                }
            }
            expected.extend_from_slice(&piece);
        }
        assert_eq!(file.requested, expected.len() as u64 / STRETCH * STRETCH);
        // The request itself is accepted, so the writes do start early.
        start_writeback(&file.file, 0, STRETCH).unwrap();
        file.into_inner().sync_all().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), expected);
    }
}
