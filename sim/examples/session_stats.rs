//! Simulates a session and prints what it contains: rates, losses, latencies, the fusion's
//! heading error against SLAM, speeds and the signal levels.
//!
//! `cargo run --release -p xslider-sim --example session_stats -- [duration_s] [domain] [seed]`

use xslider_recording::{read_session, validate_manifest, LineOutcome, Message, Topic};
use xslider_sim::{simulate_session, SessionSpec};

fn percentile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let duration_s: f64 = args.get(1).map_or(600.0, |s| s.parse().unwrap());
    let domain: u32 = args.get(2).map_or(3, |s| s.parse().unwrap());
    let seed: u64 = args.get(3).map_or(1, |s| s.parse().unwrap());
    let dir = std::env::temp_dir().join(format!("xslider-stats-{}", std::process::id()));
    let spec = SessionSpec::with_duration(domain, duration_s, seed);
    let start = std::time::Instant::now();
    let summary = simulate_session(&spec, &dir).unwrap();
    println!(
        "simulated {duration_s} s in {:.2} s: {summary:?}",
        start.elapsed().as_secs_f64()
    );
    let manifest = validate_manifest(&summary.manifest_path).unwrap();
    let yaw = [
        manifest.imus["imu1"].yaw_rad.to_degrees(),
        manifest.imus["imu2"].yaw_rad.to_degrees(),
    ];
    let mut contents = Contents::read(&summary.session_path);
    println!(
        "rejected {}, out of order {}",
        contents.rejected, contents.out_of_order
    );
    contents.print_imus();
    let total = summary.n_imu_samples[0]
        + summary.n_imu_samples[1]
        + summary.n_slam
        + (contents.fusion[0].len() + contents.fusion[1].len()) as u64;
    println!(
        "lost {} of {} ({:.3} %)",
        summary.n_lost_packets,
        total + summary.n_lost_packets,
        100.0 * summary.n_lost_packets as f64 / (total + summary.n_lost_packets) as f64
    );
    contents.print_heading_errors(yaw);
    let mut speeds: Vec<f64> = contents
        .slam
        .windows(6)
        .map(|w| ((w[5].1 - w[0].1).hypot(w[5].2 - w[0].2)) / ((w[5].0 - w[0].0) as f64 / 1e9))
        .collect();
    println!(
        "slam speed p50/p99/max {:.3}/{:.3}/{:.3} m/s, distance {:.1} m",
        percentile(&mut speeds, 0.5),
        percentile(&mut speeds, 0.99),
        percentile(&mut speeds, 1.0),
        summary.distance_m
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// What the session file holds, gathered in one pass.
#[derive(Default)]
struct Contents {
    imu_t: [Vec<i64>; 2],
    /// Receive minus device time (ms): the two IMUs, then SLAM.
    latency: [Vec<f64>; 3],
    slam: Vec<(i64, f64, f64, f64)>,
    fusion: [Vec<(i64, f64)>; 2],
    acc_sums: [[f64; 3]; 2],
    gyr_max: [f64; 2],
    rejected: u64,
    out_of_order: u64,
}

impl Contents {
    fn read(path: &std::path::Path) -> Contents {
        let mut c = Contents::default();
        let mut last_recv = i64::MIN;
        read_session(path, |_, o| match o {
            LineOutcome::Rejected(_) => c.rejected += 1,
            LineOutcome::Message {
                topic,
                recv_ns,
                t_ns,
                message,
                ..
            } => {
                if recv_ns < last_recv {
                    c.out_of_order += 1;
                }
                last_recv = recv_ns;
                let lat = (recv_ns - t_ns) as f64 / 1e6;
                match (topic, message) {
                    (Topic::Imu1 | Topic::Imu2, Message::Imu { acc, gyr, .. }) => {
                        let i = (topic == Topic::Imu2) as usize;
                        c.imu_t[i].push(t_ns);
                        c.latency[i].push(lat);
                        for (sum, a) in c.acc_sums[i].iter_mut().zip(acc) {
                            *sum += a;
                        }
                        c.gyr_max[i] = c.gyr_max[i].max(gyr[2].abs());
                    }
                    (Topic::Fusion1 | Topic::Fusion2, Message::Fusion { heading, .. }) => {
                        c.fusion[(topic == Topic::Fusion2) as usize].push((t_ns, heading));
                    }
                    (Topic::Slam, Message::Slam { x, y, heading }) => {
                        c.latency[2].push(lat);
                        c.slam.push((t_ns, x, y, heading));
                    }
                    _ => {}
                }
            }
        })
        .unwrap();
        c
    }

    /// Each IMU's rate, intervals, mean acceleration and latencies, then SLAM's.
    fn print_imus(&mut self) {
        for i in 0..2 {
            let t = &self.imu_t[i];
            let span = (t[t.len() - 1] - t[0]) as f64 / 1e9;
            let mut gaps: Vec<f64> = t.windows(2).map(|w| (w[1] - w[0]) as f64 / 1e6).collect();
            let n = t.len() as f64;
            println!(
                "imu{}: {} samples, {:.2} Hz, interval p1/p50/p99 {:.1}/{:.1}/{:.1} ms, mean acc {:?}, max |gyr z| {:.1} deg/s",
                i + 1,
                t.len(),
                (n - 1.0) / span,
                percentile(&mut gaps, 0.01),
                percentile(&mut gaps, 0.5),
                percentile(&mut gaps, 0.99),
                self.acc_sums[i].map(|s| (s / n * 1000.0).round() / 1000.0),
                self.gyr_max[i]
            );
            let l = &mut self.latency[i];
            println!(
                "  latency p50/p90/p99/max {:.1}/{:.1}/{:.1}/{:.1} ms",
                percentile(l, 0.5),
                percentile(l, 0.9),
                percentile(l, 0.99),
                percentile(l, 1.0)
            );
        }
        let l = &mut self.latency[2];
        println!(
            "slam: {} poses, latency p50 {:.1} ms max {:.1}",
            self.slam.len(),
            percentile(l, 0.5),
            percentile(l, 1.0)
        );
    }

    /// Each fusion's heading against the nearest SLAM heading plus the IMU's mounting yaw.
    fn print_heading_errors(&self, yaw: [f64; 2]) {
        let slam = &self.slam;
        for (i, (fusion, yaw)) in self.fusion.iter().zip(yaw).enumerate() {
            let mut errs = Vec::new();
            let mut j = 0;
            for &(t, h) in fusion {
                while j + 1 < slam.len() && (slam[j + 1].0 - t).abs() <= (slam[j].0 - t).abs() {
                    j += 1;
                }
                if (slam[j].0 - t).abs() > 60_000_000 {
                    continue;
                }
                // The fusion heading is a compass heading (clockwise).
                let e = (-h - slam[j].3 - yaw).rem_euclid(360.0);
                let e = if e > 180.0 { e - 360.0 } else { e };
                errs.push(e.abs());
            }
            println!(
                "fusion{} heading |error| p50/p90/p99 {:.2}/{:.2}/{:.2} deg",
                i + 1,
                percentile(&mut errs, 0.5),
                percentile(&mut errs, 0.9),
                percentile(&mut errs, 0.99)
            );
        }
    }
}
