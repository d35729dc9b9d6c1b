//! Whole sessions: the files read back cleanly, rates, losses, the slider message, the
//! manifest, determinism.

use std::path::Path;

use xslider_recording::{read_session, validate_manifest, LineOutcome, Message, Topic};
use xslider_sim::floorplan::FloorPlan;
use xslider_sim::planner::MAX_SPEED;
use xslider_sim::{
    mounting_for_domain, simulate_session, start_ns_for_domain, Scale, SessionSpec, SimError,
    DEFAULT_CENTRE_SLIDER_CM,
};

struct Read {
    lines: u64,
    rejected: u64,
    messages: Vec<(Topic, i64, i64, Message)>,
}

fn read(path: &Path) -> Read {
    let mut messages = Vec::new();
    let mut rejected = 0;
    let lines = read_session(path, |_, outcome| match outcome {
        LineOutcome::Message {
            topic,
            recv_ns,
            t_ns,
            message,
            ..
        } => messages.push((topic, recv_ns, t_ns, message)),
        LineOutcome::Rejected(e) => {
            eprintln!("{e:?}");
            rejected += 1
        }
    })
    .unwrap();
    Read {
        lines,
        rejected,
        messages,
    }
}

/// Device time, acceleration, angular rate.
type ImuSample = (i64, [f64; 3], [f64; 3]);

fn rate_hz(t_ns: &[i64]) -> f64 {
    (t_ns.len() - 1) as f64 / ((t_ns[t_ns.len() - 1] - t_ns[0]) as f64 / 1e9)
}

#[test]
fn a_smoke_session_reads_back_with_the_expected_rates_and_contents() {
    let dir = tempfile::tempdir().unwrap();
    let domain = 5;
    let spec = SessionSpec {
        compressed: false,
        ..SessionSpec::with_duration(domain, 30.0, 42)
    };
    let summary = simulate_session(&spec, dir.path()).unwrap();
    assert_eq!(summary.session_id, "xslider-d5-s42");
    assert_eq!(
        summary.session_path,
        dir.path().join("xslider-d5-s42.jsonl")
    );
    let r = read(&summary.session_path);
    assert_eq!(r.rejected, 0);
    assert_eq!(r.lines, r.messages.len() as u64);

    // Broker receive order.
    assert!(r.messages.windows(2).all(|w| w[0].1 <= w[1].1));
    let of = |topic: Topic| -> Vec<&(Topic, i64, i64, Message)> {
        r.messages.iter().filter(|m| m.0 == topic).collect()
    };
    let times = |topic: Topic| -> Vec<i64> {
        let mut t: Vec<i64> = of(topic).iter().map(|m| m.2).collect();
        t.sort();
        t
    };
    for (topic, hz, n) in [
        (Topic::Imu1, 70.0, summary.n_imu_samples[0]),
        (Topic::Imu2, 70.0, summary.n_imu_samples[1]),
    ] {
        let t = times(topic);
        assert_eq!(t.len() as u64, n);
        let rate = rate_hz(&t);
        assert!((rate / hz - 1.0).abs() < 0.05, "{topic:?}: {rate} Hz");
        // Device time stamps never repeat or go back within a topic.
        assert!(t.windows(2).all(|w| w[1] > w[0]));
    }
    for topic in [Topic::Fusion1, Topic::Fusion2] {
        let rate = rate_hz(&times(topic));
        assert!((rate / 10.0 - 1.0).abs() < 0.05, "{topic:?}: {rate} Hz");
    }
    let slam = times(Topic::Slam);
    assert_eq!(slam.len() as u64, summary.n_slam);
    assert!((rate_hz(&slam) / 5.0 - 1.0).abs() < 0.05);

    // About 0.5 % of the packets are lost.
    let delivered = r.messages.len() as u64 - 1;
    let loss = summary.n_lost_packets as f64 / (delivered + summary.n_lost_packets) as f64;
    assert!((0.002..0.01).contains(&loss), "loss {loss}");

    // The slider message comes first with the domain.
    let sliders = of(Topic::Slider);
    assert_eq!(sliders.len(), 1);
    assert_eq!(r.messages[0].0, Topic::Slider);
    assert_eq!(
        sliders[0].3,
        Message::Slider {
            index: domain,
            offset_cm: 4.6
        }
    );

    // Latencies: NTP offsets under 1 ms, Wi-Fi stalls at most a few hundred ms.
    for m in &r.messages {
        let latency = (m.1 - m.2) as f64 / 1e6;
        assert!(
            (-2.0..400.0).contains(&latency),
            "{:?} latency {latency} ms",
            m.0
        );
    }
    let start = start_ns_for_domain(domain);
    assert!(r.messages.iter().all(|m| m.2 >= start - 1_000_000));

    // Units and ranges: a resting robot at the start reads about +1 g on z, gyros near zero.
    let mut first_imu = 0;
    for m in &r.messages {
        match &m.3 {
            Message::Imu { acc, gyr, mag } => {
                assert!(acc.iter().all(|a| a.abs() <= 39.23));
                assert!(gyr.iter().all(|g| g.abs() <= 2000.0));
                let mag = mag.expect("9-DoF");
                let b = (mag[0] * mag[0] + mag[1] * mag[1] + mag[2] * mag[2]).sqrt();
                assert!((20.0..90.0).contains(&b), "|B| = {b} uT");
                if m.2 < start + 2_000_000_000 {
                    first_imu += 1;
                    assert!((acc[2] - 9.80665).abs() < 0.4, "{acc:?}");
                    assert!(gyr.iter().all(|g| g.abs() < 2.0), "{gyr:?}");
                }
                // Quantised to the chip's resolution.
                assert!(acc
                    .iter()
                    .all(|a| ((a * 100.0).round() - a * 100.0).abs() < 1e-6));
                assert!(gyr.iter().all(|g| (g * 16.0).fract() == 0.0));
                assert!(mag.iter().all(|b| (b * 16.0).fract() == 0.0));
            }
            Message::Fusion {
                heading,
                lin_acc,
                gravity,
            } => {
                assert!((0.0..360.0).contains(heading));
                let g = (gravity[0].powi(2) + gravity[1].powi(2) + gravity[2].powi(2)).sqrt();
                assert!((g - 9.80665).abs() < 0.03, "{gravity:?}");
                assert!(lin_acc.iter().all(|a| a.abs() < 15.0));
            }
            Message::Slam { heading, .. } => assert!(*heading > -180.0 && *heading <= 180.0),
            Message::Slider { .. } => {}
        }
    }
    assert!(first_imu > 100);

    // The robot (its centre of mass, from the SLAM anchor) stays in the flat and under its
    // speed limit, and it does move.
    let (_, _, anchor) = mounting_for_domain(domain, DEFAULT_CENTRE_SLIDER_CM);
    let plan = FloorPlan::flat();
    let mut poses: Vec<(i64, [f64; 2])> = of(Topic::Slam)
        .iter()
        .map(|m| match m.3 {
            Message::Slam { x, y, heading } => {
                let h = heading.to_radians();
                let com = [
                    x - h.cos() * anchor.x_m + h.sin() * anchor.y_m,
                    y - h.sin() * anchor.x_m - h.cos() * anchor.y_m,
                ];
                (m.2, com)
            }
            _ => unreachable!(),
        })
        .collect();
    poses.sort_by_key(|p| p.0);
    for (_, p) in &poses {
        assert!(plan.contains_disc(*p, 0.15), "{p:?}");
    }
    let mut travelled = 0.0;
    for w in poses.windows(6) {
        let d = (w[5].1[0] - w[0].1[0]).hypot(w[5].1[1] - w[0].1[1]);
        let dt = (w[5].0 - w[0].0) as f64 / 1e9;
        assert!(d / dt < MAX_SPEED + 0.03, "{} m/s", d / dt);
    }
    for w in poses.windows(2) {
        travelled += (w[1].1[0] - w[0].1[0]).hypot(w[1].1[1] - w[0].1[1]);
    }
    assert!(summary.distance_m > 1.0, "{}", summary.distance_m);
    assert!((travelled - summary.distance_m).abs() < 0.3 * summary.distance_m + 0.5);

    // The manifest.
    let manifest = validate_manifest(&summary.manifest_path).unwrap();
    let (imu1, imu2, anchor) = mounting_for_domain(domain, DEFAULT_CENTRE_SLIDER_CM);
    assert_eq!(manifest.session_id, summary.session_id);
    assert_eq!(manifest.source, "simulated");
    assert_eq!(manifest.domain_index, domain);
    // The slider message carries the slider's own coordinate, the manifest the offset from the
    // turning centre (3.1 cm on the slider).
    assert_eq!(manifest.slider_offset_cm, 1.5);
    assert_eq!(manifest.imus["imu1"], imu1);
    assert_eq!(manifest.imus["imu2"], imu2);
    assert_eq!(manifest.slam_anchor, anchor);
    assert_eq!(manifest.start_ns, start);
    assert_eq!(manifest.nominal_rate_hz, 70.0);
    let generator = manifest.generator.unwrap();
    assert_eq!(generator["seed"], 42);
    assert_eq!(generator["duration_s"], 30.0);
}

#[test]
fn the_same_spec_gives_identical_files_and_other_seeds_or_domains_differ() {
    let dir = tempfile::tempdir().unwrap();
    let spec = SessionSpec::with_duration(2, 12.0, 7);
    let a = simulate_session(&spec, &dir.path().join("a")).unwrap();
    let b = simulate_session(&spec, &dir.path().join("b")).unwrap();
    let bytes = |p: &Path| std::fs::read(p).unwrap();
    assert!(a.session_path.to_string_lossy().ends_with(".jsonl.zst"));
    assert_eq!(bytes(&a.session_path), bytes(&b.session_path));
    assert_eq!(bytes(&a.manifest_path), bytes(&b.manifest_path));
    assert_eq!(a.n_imu_samples, b.n_imu_samples);

    let imu1 = |p: &Path| -> Vec<Message> {
        read(p)
            .messages
            .into_iter()
            .filter(|m| m.0 == Topic::Imu1)
            .map(|m| m.3)
            .collect()
    };
    let other_seed = simulate_session(
        &SessionSpec {
            seed: 8,
            ..spec.clone()
        },
        &dir.path().join("c"),
    )
    .unwrap();
    assert_ne!(bytes(&a.session_path), bytes(&other_seed.session_path));
    assert_ne!(imu1(&a.session_path), imu1(&other_seed.session_path));
    // Another domain of the campaign is another session: the same chips, other session draws
    // (turn-on bias, noise, timing), so even IMU1, which does not move, differs.
    let other_domain = simulate_session(
        &SessionSpec {
            domain_index: 3,
            ..spec.clone()
        },
        &dir.path().join("d"),
    )
    .unwrap();
    assert_ne!(imu1(&a.session_path), imu1(&other_domain.session_path));
}

#[test]
fn specs_and_scales_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let bad = SessionSpec {
        compressed: false,
        ..SessionSpec::with_duration(8, 10.0, 0)
    };
    assert!(matches!(
        simulate_session(&bad, dir.path()),
        Err(SimError::InvalidSpec(_))
    ));
    let bad = SessionSpec {
        domain_index: 0,
        duration_s: f64::NAN,
        ..bad
    };
    assert!(matches!(
        simulate_session(&bad, dir.path()),
        Err(SimError::InvalidSpec(_))
    ));
    assert_eq!("smoke".parse::<Scale>().unwrap(), Scale::Smoke);
    assert_eq!("paper".parse::<Scale>().unwrap(), Scale::Paper);
    assert!("huge".parse::<Scale>().is_err());
    assert_eq!(Scale::Paper.session_duration_s(), 24_300.0);
    assert_eq!(Scale::Smoke.session_duration_s(), 120.0);
    for d in 0..8 {
        let (imu1, imu2, anchor) = mounting_for_domain(d, DEFAULT_CENTRE_SLIDER_CM);
        assert!((imu2.x_m - (-0.004 - 0.031 + 0.01 * d as f64)).abs() < 1e-15);
        assert_eq!((imu1.x_m, imu1.y_m), (-0.05, 0.045));
        assert_eq!((anchor.x_m, anchor.y_m), (0.12, 0.0));
    }
}

/// The recorded paired IMUs carry the lever-arm physics: regressing IMU2 - IMU1 acceleration
/// along x on the measured yaw rate squared gives the slider offset (centripetal
/// `-omega^2 (x2 - x1)`), and the fusion heading agrees with the SLAM heading.
#[test]
fn the_recorded_difference_between_the_imus_is_the_centripetal_term_of_their_offset() {
    let dir = tempfile::tempdir().unwrap();
    let domain = 7;
    let spec = SessionSpec {
        compressed: false,
        ..SessionSpec::with_duration(domain, 90.0, 1)
    };
    let summary = simulate_session(&spec, dir.path()).unwrap();
    let r = read(&summary.session_path);
    let mut imu: [Vec<ImuSample>; 2] = Default::default();
    let mut fusion: [Vec<(i64, f64)>; 2] = Default::default();
    let mut slam: Vec<(i64, f64)> = Vec::new();
    for (topic, _, t, m) in r.messages {
        match (topic, m) {
            (Topic::Imu1, Message::Imu { acc, gyr, .. }) => imu[0].push((t, acc, gyr)),
            (Topic::Imu2, Message::Imu { acc, gyr, .. }) => imu[1].push((t, acc, gyr)),
            (Topic::Fusion1, Message::Fusion { heading, .. }) => fusion[0].push((t, heading)),
            (Topic::Fusion2, Message::Fusion { heading, .. }) => fusion[1].push((t, heading)),
            (Topic::Slam, Message::Slam { heading, .. }) => slam.push((t, heading)),
            _ => {}
        }
    }
    for v in &mut imu {
        v.sort_by_key(|s| s.0);
    }
    // Pair each IMU2 sample with the nearest IMU1 sample.
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    let mut j = 0;
    for s2 in &imu[1] {
        while j + 1 < imu[0].len() && (imu[0][j + 1].0 - s2.0).abs() <= (imu[0][j].0 - s2.0).abs() {
            j += 1;
        }
        let s1 = &imu[0][j];
        if (s1.0 - s2.0).abs() > 8_000_000 {
            continue;
        }
        let w = (0.5 * (s1.2[2] + s2.2[2])).to_radians();
        xs.push(-w * w);
        ys.push(s2.1[0] - s1.1[0]);
    }
    let n = xs.len() as f64;
    let (mx, my) = (xs.iter().sum::<f64>() / n, ys.iter().sum::<f64>() / n);
    let sxy: f64 = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum();
    let sxx: f64 = xs.iter().map(|x| (x - mx) * (x - mx)).sum();
    let slope = sxy / sxx;
    let (imu1, imu2, _) = mounting_for_domain(domain, DEFAULT_CENTRE_SLIDER_CM);
    let dx = imu2.x_m - imu1.x_m;
    assert!(sxx / n > 0.05, "the robot turned in place");
    assert!(
        (slope / dx - 1.0).abs() < 0.1,
        "slope {slope} vs offset {dx}"
    );

    // Fusion heading vs SLAM heading (plus the mounting yaw), a few degrees apart once the
    // compass heading (clockwise) is turned counter-clockwise as the manifest says.
    slam.sort_by_key(|s| s.0);
    for (i, m) in [imu1, imu2].iter().enumerate() {
        let mut errors: Vec<f64> = fusion[i]
            .iter()
            .map(|&(t, h)| {
                let k = slam.partition_point(|s| s.0 < t).min(slam.len() - 1);
                let e = (-h - slam[k].1 - m.yaw_rad.to_degrees()).rem_euclid(360.0);
                if e > 180.0 {
                    360.0 - e
                } else {
                    e
                }
            })
            .collect();
        errors.sort_by(|a, b| a.total_cmp(b));
        let median = errors[errors.len() / 2];
        // Includes up to 200 ms of SLAM staleness while turning.
        assert!(median < 12.0, "imu{}: median heading error {median}", i + 1);
    }
}
