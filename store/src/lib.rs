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
mod writeback;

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

/// Milliseconds since the Unix epoch as UTC, `2026-12-16T09:43:54.123Z` (RFC 3339).
pub fn utc_timestamp(ms: i64) -> String {
    let (days, ms_of_day) = (ms.div_euclid(86_400_000), ms.rem_euclid(86_400_000));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + (month <= 2) as i64;
    let (h, m, s, milli) = (
        ms_of_day / 3_600_000,
        ms_of_day / 60_000 % 60,
        ms_of_day / 1000 % 60,
        ms_of_day % 1000,
    );
    format!("{year:04}-{month:02}-{day:02}T{h:02}:{m:02}:{s:02}.{milli:03}Z")
}

#[cfg(test)]
mod tests {
    #[test]
    fn utc_timestamps_are_rfc3339() {
        assert_eq!(super::utc_timestamp(0), "1970-01-01T00:00:00.000Z");
        // `date -u -d @1797241434.5 +%FT%T.%3NZ`
        assert_eq!(
            super::utc_timestamp(1_797_241_434_500),
            "2026-12-14T09:43:54.500Z"
        );
        assert_eq!(
            super::utc_timestamp(951_782_400_000),
            "2000-02-29T00:00:00.000Z"
        );
        assert_eq!(super::utc_timestamp(-1), "1969-12-31T23:59:59.999Z");
    }
}
