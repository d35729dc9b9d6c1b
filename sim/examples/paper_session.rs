//! Simulates one paper-scale session (6.75 h) into a temporary directory and prints the wall
//! time and the file sizes.
//!
//! `cargo run --release -p xslider-sim --example paper_session -- [domain] [seed]`

use std::time::Instant;

use xslider_sim::{simulate_session, Scale, SessionSpec};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let domain: u32 = args.get(1).map_or(3, |s| s.parse().expect("domain 0 to 7"));
    let seed: u64 = args.get(2).map_or(0, |s| s.parse().expect("a seed"));
    let dir = std::env::temp_dir().join(format!("xslider-paper-session-{}", std::process::id()));
    let spec = SessionSpec::new(domain, Scale::Paper, seed);
    let start = Instant::now();
    let summary = simulate_session(&spec, &dir).expect("the session simulates");
    let wall = start.elapsed().as_secs_f64();
    let size = std::fs::metadata(&summary.session_path)
        .map(|m| m.len())
        .unwrap_or(0);
    println!(
        "{}: {:.2} h simulated in {wall:.2} s ({:.0}x real time)",
        summary.session_id,
        spec.duration_s / 3600.0,
        spec.duration_s / wall
    );
    println!(
        "  {} ({:.1} MiB), IMU samples {:?}, SLAM poses {}, lost packets {}, distance {:.0} m",
        summary.session_path.display(),
        size as f64 / (1 << 20) as f64,
        summary.n_imu_samples,
        summary.n_slam,
        summary.n_lost_packets,
        summary.distance_m
    );
    std::fs::remove_dir_all(&dir).ok();
}
