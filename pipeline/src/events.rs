//! What a run tells whoever displays it (the binary's progress bars, `--json` lines): the one
//! type both the scheduler and a running stage's context send, kept apart so that neither
//! depends on the other for it.

use serde::Serialize;

/// Progress of a run, for whoever displays it (the binary's progress bars).
#[derive(Clone, Debug, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum RunEvent {
    Planned {
        total: usize,
        cached: usize,
        to_run: usize,
    },
    NodeCached {
        node_id: String,
    },
    NodeStarted {
        node_id: String,
        reasons: Vec<String>,
    },
    NodeProgress {
        node_id: String,
        done: u64,
        total: u64,
    },
    NodeFinished {
        node_id: String,
        wall_ms: i64,
    },
    NodeFailed {
        node_id: String,
        error: String,
    },
    NodeSkipped {
        node_id: String,
        reason: String,
    },
    WaitingOnOtherRunner {
        node_id: String,
        host: String,
        pid: u32,
    },
    LeaseReclaimed {
        node_id: String,
        host: String,
        pid: u32,
    },
}
