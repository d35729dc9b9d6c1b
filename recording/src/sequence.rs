//! Loss accounting by the devices' sequence numbers: what arrived of each topic, what arrived
//! twice (QoS 1 redelivers after a lost acknowledgement) and what never arrived.

use serde::Serialize;

/// How far back a sequence number may arrive and still count as reordered rather than as the
/// first of a device that restarted (which counts from 0 again).
pub const REORDER_WINDOW: u64 = 1024;

/// What the sequence numbers of one topic say.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct SequenceQuality {
    /// Messages with a sequence number.
    pub received: u64,
    /// Messages without one, on a topic whose others have one.
    pub unsequenced: u64,
    /// Messages whose number had already arrived (since the device's last restart).
    pub duplicates: u64,
    /// Numbers missing between the first and the last of each run of the device.
    pub lost: u64,
    /// Times the numbers started again from below (a device reboot).
    pub restarts: u64,
}

/// Collects one topic's sequence numbers in arrival order.
#[derive(Clone, Debug, Default)]
pub struct SequenceCount {
    runs: Vec<Vec<u64>>,
    /// The highest number of the last run so far, so that a message costs no scan of its run.
    last_run_highest: u64,
    unsequenced: u64,
}

impl SequenceCount {
    pub fn observe(&mut self, seq: Option<u64>) {
        let Some(seq) = seq else {
            self.unsequenced += 1;
            return;
        };
        let restarted = self.runs.is_empty() || seq + REORDER_WINDOW < self.last_run_highest;
        if restarted {
            self.runs.push(Vec::new());
            self.last_run_highest = 0;
        }
        self.runs.last_mut().expect("a run exists").push(seq);
        self.last_run_highest = self.last_run_highest.max(seq);
    }

    /// None where no message had a sequence number (a source that sends none).
    pub fn quality(&self) -> Option<SequenceQuality> {
        if self.runs.is_empty() {
            return None;
        }
        let mut quality = SequenceQuality {
            unsequenced: self.unsequenced,
            restarts: self.runs.len() as u64 - 1,
            ..SequenceQuality::default()
        };
        for run in &self.runs {
            let mut sorted = run.clone();
            sorted.sort_unstable();
            let n = sorted.len() as u64;
            sorted.dedup();
            let distinct = sorted.len() as u64;
            quality.received += n;
            quality.duplicates += n - distinct;
            let span = sorted[sorted.len() - 1] - sorted[0] + 1;
            quality.lost += span - distinct;
        }
        Some(quality)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(seqs: &[Option<u64>]) -> Option<SequenceQuality> {
        let mut c = SequenceCount::default();
        for &s in seqs {
            c.observe(s);
        }
        c.quality()
    }

    #[test]
    fn losses_duplicates_reordering_and_restarts_are_told_apart() {
        assert_eq!(count(&[None, None]), None, "a source without numbers");
        let q = count(&[Some(0), Some(1), Some(3), Some(2), Some(3), Some(6)]).unwrap();
        assert_eq!(
            q,
            SequenceQuality {
                received: 6,
                unsequenced: 0,
                duplicates: 1,
                lost: 2,
                restarts: 0
            },
            "4 and 5 lost, 3 twice, 2 late but there"
        );
        let q = count(&[Some(5000), Some(5001), Some(0), Some(1), Some(3), None]).unwrap();
        assert_eq!(
            (q.received, q.unsequenced, q.duplicates, q.lost, q.restarts),
            (5, 1, 0, 1, 1),
            "the device restarted at 0; 2 lost after it"
        );
    }
}
