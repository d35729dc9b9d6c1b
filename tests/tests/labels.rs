//! Labels that integrate exactly: Polar labels, decoded the way `predict` decodes the Polar head
//! and integrated the way `evaluate` integrates any method, reproduce the Cartesian label track,
//! in every slider domain and through reversing and in-place turns; and the label track follows
//! the simulator's true IMU trajectory within a stated bound.

use std::collections::{BTreeMap, HashMap};

use arrow_array::RecordBatch;
use xslider_recording::{ImuMounting, Manifest, Offset2, Units, FORMAT_VERSION};
use xslider_stages::learn::{predictions_to_rows, targets, SplitTable, Target};
use xslider_stages::{sequence_errors, translate_labels, SplitMix64, Stream};

const RATE_HZ: f64 = 70.0;
const WINDOW: usize = 14;
/// 20 s sequences at 70 Hz.
const SEQUENCE: usize = 1400;
const ANCHOR: Offset2 = Offset2 {
    x_m: 0.12,
    y_m: 0.0,
};

/// IMU2 of domain `d`: -0.4 cm to 6.6 cm along x, 2 cm to the right.
fn imu2_of_domain(d: u32) -> ImuMounting {
    ImuMounting {
        x_m: (10.0 * d as f64 - 4.0) / 1000.0,
        y_m: -0.02,
        yaw_rad: -0.008,
    }
}

fn manifest(imu2: ImuMounting) -> Manifest {
    Manifest {
        format_version: FORMAT_VERSION,
        session_id: "labels".into(),
        source: "simulated".into(),
        domain_index: 0,
        slider_offset_cm: imu2.x_m * 100.0,
        imus: BTreeMap::from([
            (
                "imu1".to_owned(),
                ImuMounting {
                    x_m: -0.05,
                    y_m: 0.045,
                    yaw_rad: 0.0,
                },
            ),
            ("imu2".to_owned(), imu2),
        ]),
        slam_anchor: ANCHOR,
        units: Units::bno055(),
        conventions: Default::default(),
        nominal_rate_hz: RATE_HZ,
        start_ns: 0,
        notes: String::new(),
        generator: None,
    }
}

/// The centre's pose (x, y, heading) along piecewise constant (speed, yaw rate) manoeuvres,
/// integrated exactly (straight lines, arcs, turns in place).
struct Manoeuvres(Vec<(f64, f64, f64)>);

impl Manoeuvres {
    fn pose_at(&self, t: f64) -> (f64, f64, f64) {
        let (mut x, mut y, mut phi): (f64, f64, f64) = (0.3, -0.2, 0.4);
        let mut left = t;
        for &(duration, v, w) in self.0.iter().cycle() {
            let dt = left.min(duration);
            if w.abs() < 1e-12 {
                x += v * dt * phi.cos();
                y += v * dt * phi.sin();
            } else {
                x += v / w * ((phi + w * dt).sin() - phi.sin());
                y -= v / w * ((phi + w * dt).cos() - phi.cos());
            }
            phi += w * dt;
            left -= dt;
            if left <= 0.0 {
                break;
            }
        }
        (x, y, phi)
    }
}

/// Forward, turn in place both ways, reverse straight and on an arc, stop, arcs: 25 s.
fn manoeuvres() -> Manoeuvres {
    Manoeuvres(vec![
        (3.0, 0.3, 0.0),
        (2.4, 0.0, 1.5),
        (2.0, -0.2, 0.0),
        (3.0, 0.25, 0.8),
        (3.0, 0.0, -1.2),
        (1.0, 0.0, 0.0),
        (2.0, -0.15, -0.5),
        (1.6, 0.0, 2.0),
        (3.0, 0.3, -0.3),
        (4.0, -0.1, 0.6),
    ])
}

/// A 5 Hz SLAM stream of the anchor from centre poses (plus optional noise), synced onto a
/// 70 Hz time line with a silent IMU, as `sync` would do it.
fn synced_from_slam(slam_poses: &[(i64, (f64, f64, f64))]) -> RecordBatch {
    let mut slam = Stream::new(&["x_m", "y_m", "heading_rad"]);
    for &(t, (x, y, phi)) in slam_poses {
        let (s, c) = phi.sin_cos();
        let heading = xslider_stages_wrap(phi);
        slam.push(
            t,
            t,
            &[
                x + c * ANCHOR.x_m - s * ANCHOR.y_m,
                y + s * ANCHOR.x_m + c * ANCHOR.y_m,
                heading,
            ],
        );
    }
    let mut imu = Stream::new(&[
        "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z", "mag_x", "mag_y", "mag_z",
    ]);
    let (first, last) = (slam_poses[0].0, slam_poses[slam_poses.len() - 1].0);
    let mut t = first;
    while t <= last {
        imu.push(t, t, &[0.0; 9]);
        t += (1e9 / RATE_HZ) as i64;
    }
    xslider_stages::synchronise(
        &[("imu1", &imu), ("imu2", &imu)],
        &[],
        &slam,
        ANCHOR,
        RATE_HZ,
        0.1,
        0.5,
    )
    .unwrap()
    .batch
}

/// SLAM headings are wrapped, as the recording format has them.
fn xslider_stages_wrap(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}

fn column(batch: &RecordBatch, name: &str) -> Vec<f64> {
    let values = xslider_store::table::column_f64(batch.column_by_name(name).unwrap()).unwrap();
    values.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect()
}

/// Consecutive fully valid sequences of a label table's IMU2, as a segmentation would cut them.
fn split_of_labels(labels: &RecordBatch) -> SplitTable {
    let (dx, dy, heading) = (
        column(labels, "imu2_dx_m"),
        column(labels, "imu2_dy_m"),
        column(labels, "heading_rad"),
    );
    let first = dx.iter().position(|v| v.is_finite()).unwrap();
    let n_sequences = dx[first..].iter().take_while(|v| v.is_finite()).count() / SEQUENCE;
    assert!(n_sequences >= 1, "not one whole valid sequence");
    let rows = first..first + n_sequences * SEQUENCE;
    let pick = |v: &[f64]| v[rows.clone()].to_vec();
    SplitTable {
        ids: (0..n_sequences as i32).collect(),
        length: SEQUENCE,
        t_ns: vec![0; rows.len()],
        k: (0..rows.len()).map(|i| (i % SEQUENCE) as i32).collect(),
        sequence: (0..rows.len()).map(|i| (i / SEQUENCE) as i32).collect(),
        columns: HashMap::from([
            ("dx_m".to_owned(), pick(&dx)),
            ("dy_m".to_owned(), pick(&dy)),
            ("heading_rad".to_owned(), pick(&heading)),
        ]),
    }
}

/// The worst over a split's sequences of (final distance, ATE) between the Polar labels and
/// the Cartesian labels, both turned into displacements by `predict`'s code and integrated by
/// `evaluate`'s, and the worst distance between the Polar track and the per-sample label track
/// at window ends.
fn polar_against_cartesian(split: &SplitTable) -> (f64, f64, f64) {
    let as_rows = |target| {
        let labels = targets(split, target, WINDOW);
        predictions_to_rows(split, target, WINDOW, &labels)
    };
    let (polar, cartesian) = (as_rows(Target::Polar), as_rows(Target::Cartesian));
    let (dx, dy, heading) = (
        split.columns["dx_m"].as_slice(),
        split.columns["dy_m"].as_slice(),
        split.columns["heading_rad"].as_slice(),
    );
    let (mut final_m, mut ate_m, mut window_end_m) = (0.0f64, 0.0f64, 0.0f64);
    for q in 0..split.ids.len() {
        let r = q * split.length..(q + 1) * split.length;
        let e = sequence_errors(
            q as i32,
            (
                &cartesian.0[r.clone()],
                &cartesian.1[r.clone()],
                &heading[r.clone()],
            ),
            (&polar.0[r.clone()], &polar.1[r.clone()], None),
            0.5,
        );
        final_m = final_m.max(e.final_distance_m);
        ate_m = ate_m.max(e.ate_m);
        let (mut lx, mut ly, mut px, mut py) = (0.0, 0.0, 0.0, 0.0);
        for i in r {
            lx += dx[i];
            ly += dy[i];
            px += polar.0[i];
            py += polar.1[i];
            if (i + 1) % WINDOW == 0 {
                window_end_m = window_end_m.max((px - lx).hypot(py - ly));
            }
        }
    }
    (final_m, ate_m, window_end_m)
}

const SLAM_PERIOD_NS: i64 = 200_000_000;

#[test]
fn polar_labels_reproduce_the_cartesian_track_through_reversing_and_turns_in_place() {
    let path = manoeuvres();
    let mut rng = SplitMix64::new(7);
    for noise_m in [0.0, 0.003] {
        // 5 Hz SLAM over 25 s, optionally with 3 mm of white noise and 0.4 degrees of heading
        // noise: the Polar labels must follow the track whatever it is.
        let slam: Vec<(i64, (f64, f64, f64))> = (0..=125)
            .map(|j| {
                let t = j as i64 * SLAM_PERIOD_NS;
                let (x, y, phi) = path.pose_at(t as f64 / 1e9);
                let mut normal = || {
                    let (u, v) = (rng.uniform().max(1e-300), rng.uniform());
                    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
                };
                let (ex, ey, eh) = (
                    noise_m * normal(),
                    noise_m * normal(),
                    noise_m / 0.003 * 0.4f64.to_radians() * normal(),
                );
                (t, (x + ex, y + ey, phi + eh))
            })
            .collect();
        let synced = synced_from_slam(&slam);
        for domain in 0..8 {
            let labels = translate_labels(&synced, &manifest(imu2_of_domain(domain))).unwrap();
            let (final_m, ate_m, window_end_m) = polar_against_cartesian(&split_of_labels(&labels));
            eprintln!(
                "synthetic, SLAM noise {noise_m} m, domain {domain}: final {final_m:.2e} m, ATE {ate_m:.2e} m, window ends {window_end_m:.2e} m"
            );
            assert!(
                final_m < 1e-3 && ate_m < 1e-3 && window_end_m < 1e-3,
                "domain {domain}: {final_m} {ate_m} {window_end_m}"
            );
        }
    }
}

#[test]
fn the_label_track_follows_the_true_imu_within_the_interpolation_bound() {
    // Noiseless SLAM of the synthetic manoeuvres: what is left is the 5 Hz interpolation.
    let path = manoeuvres();
    let slam: Vec<(i64, (f64, f64, f64))> = (0..=125)
        .map(|j| {
            let t = j as i64 * SLAM_PERIOD_NS;
            (t, path.pose_at(t as f64 / 1e9))
        })
        .collect();
    let synced = synced_from_slam(&slam);
    let t_ns = time_line(&synced);
    for domain in [0, 4, 7] {
        let imu2 = imu2_of_domain(domain);
        let labels = translate_labels(&synced, &manifest(imu2)).unwrap();
        let (x, y) = (column(&labels, "imu2_x_m"), column(&labels, "imu2_y_m"));
        let mut worst = 0.0f64;
        for (i, &t) in t_ns.iter().enumerate() {
            let (cx, cy, phi) = path.pose_at(t as f64 / 1e9);
            let (tx, ty) = xslider_stages::imu_position(cx, cy, phi, &imu2);
            worst = worst.max((x[i] - tx).hypot(y[i] - ty));
        }
        eprintln!("synthetic, domain {domain}: label track vs true IMU, worst {worst:.2e} m");
        assert!(worst < SYNTHETIC_BOUND_M, "domain {domain}: {worst}");
    }
}

/// How far the label track may be from the true IMU position on the synthetic manoeuvres (each
/// a constant speed and yaw rate between two SLAM poses): `sync` interpolates the centre, which
/// stands still in a turn in place (the anchor, 12 cm ahead, would cut its arc's chord by
/// 0.12 (1 - cos 0.2) = 2.4 mm at 2 rad/s), so what is left is the centre's own chord on the
/// tightest arc, 0.3125 m (1 - cos 0.08) = 1.0 mm.
const SYNTHETIC_BOUND_M: f64 = 1.05e-3;
/// The same on the simulated robot at the 99th percentile: it also accelerates between poses
/// (a dt^2 / 8 = 2 mm at 0.4 m/s^2).
const LABEL_TRACK_BOUND_M: f64 = 2.5e-3;
/// The same through a bumper impact between two SLAM poses.
const LABEL_TRACK_IMPACT_BOUND_M: f64 = 0.01;

/// The synced table's sample instants, ns.
fn time_line(synced: &arrow_array::RecordBatch) -> Vec<i64> {
    synced
        .column_by_name("t_ns")
        .unwrap()
        .as_any()
        .downcast_ref::<arrow_array::Int64Array>()
        .unwrap()
        .values()
        .to_vec()
}

#[test]
fn simulated_kinematics_and_the_label_track_agree_within_the_bound() {
    // The simulator's own robot, noiseless: the anchor sampled at 5 Hz, the true IMU from
    // the rigid-body kinematics on the 70 Hz time line sync makes.
    let duration_s = 120.0;
    let steps = (duration_s / xslider_sim::SIM_DT).round() as usize;
    let slam_every = (0.2 / xslider_sim::SIM_DT).round() as usize;
    let mut robot = xslider_sim::Robot::for_session(&xslider_sim::SessionSpec::new(
        7,
        xslider_sim::Scale::Smoke,
        3,
    ));
    let mut slam = Vec::new();
    for k in 0..=steps {
        if k % slam_every == 0 {
            let s = robot.state();
            slam.push((
                (s.t * 1e9).round() as i64,
                (s.position[0], s.position[1], s.yaw),
            ));
        }
        robot.step();
    }
    let synced = synced_from_slam(&slam);
    let t_ns = time_line(&synced);
    for domain in [0, 7] {
        let imu2 = imu2_of_domain(domain);
        let labels = translate_labels(&synced, &manifest(imu2)).unwrap();
        let (x, y) = (column(&labels, "imu2_x_m"), column(&labels, "imu2_y_m"));
        let mut robot = xslider_sim::Robot::for_session(&xslider_sim::SessionSpec::new(
            7,
            xslider_sim::Scale::Smoke,
            3,
        ));
        let (mut planar, mut full) = (Vec::new(), Vec::new());
        for (i, &t) in t_ns.iter().enumerate() {
            let t_s = t as f64 / 1e9;
            while robot.time() + xslider_sim::SIM_DT <= t_s {
                robot.step();
            }
            let s = robot.state_at(t_s - robot.time());
            let (px, py) = xslider_stages::imu_position(s.position[0], s.position[1], s.yaw, &imu2);
            if x[i].is_finite() {
                planar.push((x[i] - px).hypot(y[i] - py));
                let truth = xslider_sim::noiseless_imu(&s, &imu2).position;
                full.push((x[i] - truth[0]).hypot(y[i] - truth[1]));
            }
        }
        let quantiles = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            (v[v.len() / 2], v[v.len() * 99 / 100], v[v.len() - 1])
        };
        let (p50, p99, worst) = quantiles(&mut planar);
        let (_, tilted_p99, tilted_worst) = quantiles(&mut full);
        eprintln!(
            "simulated robot, domain {domain}: label track vs planar rigid body p50 {p50:.2e} p99 {p99:.2e} max {worst:.2e} m; vs the tilted IMU p99 {tilted_p99:.2e} max {tilted_worst:.2e} m"
        );
        // Smooth driving and turning stay within the synthetic bound; a bumper impact (the
        // robot stops from 0.2 m/s within a few ms) between two SLAM poses is invisible to
        // interpolation and costs up to a centimetre at the samples around it.
        assert!(p99 < LABEL_TRACK_BOUND_M, "domain {domain}: {p99}");
        assert!(
            worst < LABEL_TRACK_IMPACT_BOUND_M,
            "domain {domain}: {worst}"
        );
        // The chassis' tilt moves the IMU, 8.5 cm above the centre, a little more; a 2-D label
        // cannot see it.
        assert!(
            tilted_p99 < LABEL_TRACK_BOUND_M + 1e-3,
            "domain {domain}: {tilted_p99}"
        );
        assert!(
            tilted_worst < LABEL_TRACK_IMPACT_BOUND_M,
            "domain {domain}: {tilted_worst}"
        );
    }
}

#[test]
fn polar_labels_reproduce_the_cartesian_track_on_simulated_sessions_through_the_stages() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("labels.yaml");
    std::fs::write(
        &file,
        "experiment: labels\nstages:\n  simulate:\n    kind: simulate\n    params: { duration_s: 70 }\n    sweep: { domain: [0, 1, 2, 3, 4, 5, 6, 7] }\n  ingest:\n    kind: ingest\n    inputs: { recording: simulate }\n  sync:\n    kind: sync\n    inputs: { streams: ingest }\n  labels:\n    kind: label-translation\n    inputs: { synced: sync }\n  segments:\n    kind: segmentation\n    inputs: { synced: sync, labels: labels }\n    params: { block_sequences: 1, test_fraction: 0.5 }\n",
    )
    .unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let engine =
            xslider_pipeline::Engine::open(&dir.path().join("store"), xslider_stages::builtin_stages())
                .await
                .unwrap();
        let exp = engine.load(&file).unwrap_or_else(|e| panic!("{e}"));
        let dag = xslider_pipeline::Dag::expand(&exp);
        let summary = engine
            .run(&exp, &dag, &xslider_pipeline::RunOptions::default(), None, Default::default())
            .await
            .unwrap();
        assert_eq!(summary.exit_code(), 0, "{:?}", summary.failed);
        for domain in 0..8 {
            let node = format!("segments[domain={domain}]");
            let (outputs, _) = xslider_tests::done_node(&engine.registry, "labels", &node).await;
            for split in ["train", "test"] {
                let output = outputs.iter().find(|o| o.name == split).unwrap();
                let table =
                    SplitTable::read(&engine.store.object_path(&output.hash), &[]).unwrap();
                if table.ids.is_empty() {
                    continue;
                }
                let (final_m, ate_m, window_end_m) = polar_against_cartesian(&table);
                eprintln!(
                    "simulated, domain {domain}, {split}: final {final_m:.2e} m, ATE {ate_m:.2e} m, window ends {window_end_m:.2e} m"
                );
                assert!(
                    final_m < 1e-3 && ate_m < 1e-3 && window_end_m < 1e-3,
                    "domain {domain}: {final_m} {ate_m} {window_end_m}"
                );
            }
        }
    });
}
