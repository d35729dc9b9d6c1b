//! What a recorder has received per topic: counts, bytes, rate, the jitter of the device's
//! sampling intervals, sequence gaps and duplicates; live (cheap, once a second) and final.

use std::collections::BTreeMap;

use serde::Serialize;
use xslider_recording::{SequenceCount, SequenceQuality};

#[derive(Clone, Debug, Default, Serialize)]
pub struct TopicSummary {
    pub messages: u64,
    pub bytes: u64,
    /// Payloads that were not messages of the format (written as such, and rejected by ingest).
    pub malformed: u64,
    /// Messages per second over the last summary interval.
    pub rate_hz: f64,
    /// Standard deviation of the device's intervals between messages, ms.
    pub jitter_ms: f64,
    /// From the sequence numbers, as far as they tell so far.
    pub gaps: u64,
    pub duplicates: u64,
    /// The exact accounting, once the recording has ended.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sequence: Option<SequenceQuality>,
}

#[derive(Default)]
pub(crate) struct TopicTracker {
    pub summary: TopicSummary,
    since_tick: u64,
    last_t_ns: Option<i64>,
    intervals: (u64, f64, f64),
    next_seq: Option<u64>,
    sequence: SequenceCount,
}

impl TopicTracker {
    pub fn message(&mut self, bytes: usize, t_ns: i64, seq: Option<u64>) {
        self.summary.messages += 1;
        self.summary.bytes += bytes as u64;
        self.since_tick += 1;
        if let Some(last) = self.last_t_ns {
            let dt = (t_ns - last) as f64 / 1e6;
            if dt > 0.0 {
                let (n, sum, sum_sq) = &mut self.intervals;
                *n += 1;
                *sum += dt;
                *sum_sq += dt * dt;
            }
        }
        self.last_t_ns = Some(t_ns);
        if let Some(seq) = seq {
            match self.next_seq {
                Some(next) if seq < next => self.summary.duplicates += 1,
                Some(next) => self.summary.gaps += seq - next,
                None => {}
            }
            self.next_seq = Some(self.next_seq.map_or(seq + 1, |next| next.max(seq + 1)));
        }
        self.sequence.observe(seq);
    }

    pub fn malformed(&mut self, bytes: usize) {
        self.summary.malformed += 1;
        self.summary.bytes += bytes as u64;
    }

    /// Ends a summary interval of `seconds`.
    pub fn tick(&mut self, seconds: f64) {
        self.summary.rate_hz = self.since_tick as f64 / seconds.max(1e-9);
        self.since_tick = 0;
        let (n, sum, sum_sq) = self.intervals;
        if n > 1 {
            let mean = sum / n as f64;
            self.summary.jitter_ms = (sum_sq / n as f64 - mean * mean).max(0.0).sqrt();
        }
    }

    pub fn finish(&mut self) -> TopicSummary {
        self.summary.sequence = self.sequence.quality();
        self.summary.clone()
    }
}

/// One line per topic, for a terminal.
pub fn render(topics: &BTreeMap<String, TopicSummary>) -> String {
    topics
        .iter()
        .map(|(topic, s)| {
            format!(
                "{topic:<12} {:>9} msgs {:>8.1} Hz  jitter {:>6.2} ms  gaps {:>5}  dup {:>4}  bad {:>4}  {:>8.1} KiB",
                s.messages,
                s.rate_hz,
                s.jitter_ms,
                s.gaps,
                s.duplicates,
                s.malformed,
                s.bytes as f64 / 1024.0
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
}
