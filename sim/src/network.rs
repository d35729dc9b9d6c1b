//! Time stamps and delivery: NTP-disciplined device clocks, sample timing jitter, and the Wi-Fi
//! links to the MQTT broker (a few ms of latency, occasional stalls that queue packets for
//! 100-300 ms and deliver them in a burst, lost packets, in-order delivery per device).

use crate::rng::Rng;

/// Probability that a packet never reaches the broker.
pub const LOSS_PROBABILITY: f64 = 0.005;
/// Mean time between Wi-Fi stalls, s, and their duration range, s.
pub const STALL_MEAN_INTERVAL_S: f64 = 25.0;
pub const STALL_DURATION_S: (f64, f64) = (0.1, 0.3);
/// Normal Wi-Fi latency: a floor plus an exponential tail (mean), capped, s.
pub const LATENCY_FLOOR_S: f64 = 0.0015;
pub const LATENCY_TAIL_MEAN_S: f64 = 0.0025;
pub const LATENCY_CAP_S: f64 = 0.04;
/// SLAM poses leave the robot 50 to 150 ms after the instant they describe.
pub const SLAM_LATENCY_S: (f64, f64) = (0.05, 0.15);
/// Spacing of packets that arrive back to back, s.
pub const BURST_SPACING_S: f64 = 0.0001;

/// An NTP-synchronised clock: `offset(t) = o + d t + A sin(2 pi t / P + phi)`, below 1 ms.
#[derive(Clone, Debug)]
pub struct DeviceClock {
    offset: f64,
    drift: f64,
    wobble: f64,
    period: f64,
    phase: f64,
}

impl DeviceClock {
    pub fn new(rng: &mut Rng) -> DeviceClock {
        DeviceClock {
            offset: rng.sym(0.5e-3),
            drift: rng.sym(1e-8),
            wobble: rng.range(0.05e-3, 0.2e-3),
            period: rng.range(600.0, 3600.0),
            phase: rng.range(0.0, std::f64::consts::TAU),
        }
    }

    pub fn offset(&self, t: f64) -> f64 {
        self.offset
            + self.drift * t
            + self.wobble * (std::f64::consts::TAU * t / self.period + self.phase).sin()
    }

    /// The device's time stamp (ns since the epoch) of true time `t` (s since `start_ns`).
    pub fn stamp(&self, start_ns: i64, t: f64) -> i64 {
        start_ns + ((t + self.offset(t)) * 1e9).round() as i64
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LinkKind {
    /// An ESP32 on Wi-Fi.
    Wifi,
    /// The robot's own SLAM publisher.
    Slam,
}

/// The path of one device's packets to the broker.
pub struct Link {
    kind: LinkKind,
    rng: Rng,
    last_recv: f64,
    stall: (f64, f64),
}

impl Link {
    pub fn new(kind: LinkKind, mut rng: Rng) -> Link {
        let start = rng.exponential(STALL_MEAN_INTERVAL_S);
        let end = start + rng.range(STALL_DURATION_S.0, STALL_DURATION_S.1);
        Link {
            kind,
            rng,
            last_recv: f64::NEG_INFINITY,
            stall: (start, end),
        }
    }

    /// When a packet sent at true time `t` reaches the broker, or `None` if it is lost. Calls
    /// must come in the device's send order.
    pub fn deliver(&mut self, t: f64) -> Option<f64> {
        if self.rng.chance(LOSS_PROBABILITY) {
            return None;
        }
        let raw = match self.kind {
            LinkKind::Wifi => {
                while t >= self.stall.1 {
                    let start = self.stall.1 + self.rng.exponential(STALL_MEAN_INTERVAL_S);
                    let end = start + self.rng.range(STALL_DURATION_S.0, STALL_DURATION_S.1);
                    self.stall = (start, end);
                }
                let latency = (LATENCY_FLOOR_S + self.rng.exponential(LATENCY_TAIL_MEAN_S))
                    .min(LATENCY_CAP_S);
                if t >= self.stall.0 {
                    // Queued until the link recovers.
                    self.stall.1 + latency
                } else {
                    t + latency
                }
            }
            LinkKind::Slam => t + self.rng.range(SLAM_LATENCY_S.0, SLAM_LATENCY_S.1),
        };
        let recv = raw.max(self.last_recv + BURST_SPACING_S);
        self.last_recv = recv;
        Some(recv)
    }
}

/// Sampling instants of a device's loop: mean interval `interval` with Gaussian jitter
/// truncated symmetrically (so the mean is kept), never below `interval - max_dev`.
pub struct Sampler {
    next: f64,
    interval: f64,
    jitter: f64,
    max_dev: f64,
    rng: Rng,
}

impl Sampler {
    pub fn new(first: f64, interval: f64, jitter: f64, max_dev: f64, rng: Rng) -> Sampler {
        Sampler {
            next: first,
            interval,
            jitter,
            max_dev,
            rng,
        }
    }

    pub fn peek(&self) -> f64 {
        self.next
    }

    pub fn advance(&mut self) -> f64 {
        let t = self.next;
        let dev = loop {
            let d = self.jitter * self.rng.normal();
            if d.abs() <= self.max_dev {
                break d;
            }
        };
        self.next += self.interval + dev;
        t
    }
}
