//! The raw xSlider recording format (documented in `docs/recording-format.md`): what one
//! measurement session leaves in the MQTT broker's database. One JSON Lines file per session,
//! one line per MQTT message, optionally zstd-compressed, and a manifest beside it.
//!
//! Architecture invariant: this crate knows the format only: no physics, no stages, no store.

mod fast_line;
mod manifest;
mod message;
mod reader;
mod sequence;
mod writer;

pub use manifest::{
    validate_manifest, BodyAxes, Conventions, HeadingConvention, ImuMounting, Manifest, Offset2,
    Units, FORMAT_VERSION,
};
pub use message::{Envelope, Message, Payload, Topic};
pub use reader::{read_session, LineError, LineOutcome};
pub use sequence::{SequenceCount, SequenceQuality, REORDER_WINDOW};
pub use writer::SessionWriter;

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    BadManifest { path: PathBuf, message: String },
}

/// How a session file is written: zstd-compressed JSON Lines (`.jsonl.zst`) or plain.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Compression {
    Zstd,
    Plain,
}

/// The conventional file names of a session inside a directory.
pub fn session_file_name(session_id: &str, compression: Compression) -> String {
    match compression {
        Compression::Zstd => format!("{session_id}.jsonl.zst"),
        Compression::Plain => format!("{session_id}.jsonl"),
    }
}

pub fn manifest_file_name(session_id: &str) -> String {
    format!("{session_id}.manifest.json")
}
