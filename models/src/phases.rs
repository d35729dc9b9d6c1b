//! Wall time of the tracker's CPU step by phase, summed over calls since the last [`take`]:
//! where a step goes, phase by phase, without a profiler (`xslider bench model` reports it per
//! case). Timing never changes a result; the counters are process-wide, so a reading covers
//! every step that ran since the last one, on any thread.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// The phases of the host path, in the order a training step runs them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// g_loc: the convolutions and the windows' means.
    ConvForward,
    /// The stacked LSTM over all steps.
    LstmForward,
    /// The latent layer and the feedback regressor.
    HeadForward,
    HeadBackward,
    LstmBackward,
    ConvBackward,
}

impl Phase {
    pub const ALL: [Phase; 6] = [
        Phase::ConvForward,
        Phase::LstmForward,
        Phase::HeadForward,
        Phase::HeadBackward,
        Phase::LstmBackward,
        Phase::ConvBackward,
    ];

    /// The name the bench's JSON uses.
    pub fn name(self) -> &'static str {
        match self {
            Phase::ConvForward => "conv_forward",
            Phase::LstmForward => "lstm_forward",
            Phase::HeadForward => "head_forward",
            Phase::HeadBackward => "head_backward",
            Phase::LstmBackward => "lstm_backward",
            Phase::ConvBackward => "conv_backward",
        }
    }
}

static NANOS: [AtomicU64; 6] = [const { AtomicU64::new(0) }; 6];
static CALLS: [AtomicU64; 6] = [const { AtomicU64::new(0) }; 6];

/// Runs `work`, adding its wall time to `phase`'s.
pub fn time<T>(phase: Phase, work: impl FnOnce() -> T) -> T {
    let start = Instant::now();
    let out = work();
    let nanos = start.elapsed().as_nanos().min(u64::MAX as u128) as u64;
    NANOS[phase as usize].fetch_add(nanos, Ordering::Relaxed);
    CALLS[phase as usize].fetch_add(1, Ordering::Relaxed);
    out
}

/// Each phase's summed seconds and number of calls since the last call, and resets them.
pub fn take() -> Vec<(Phase, f64, u64)> {
    Phase::ALL
        .into_iter()
        .map(|phase| {
            let nanos = NANOS[phase as usize].swap(0, Ordering::Relaxed);
            let calls = CALLS[phase as usize].swap(0, Ordering::Relaxed);
            (phase, nanos as f64 * 1e-9, calls)
        })
        .collect()
}
