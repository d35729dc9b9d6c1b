//! A third-party recording as it comes: a car with one 6-DoF IMU (no magnetometer, no on-chip
//! fusion) at 120 Hz in forward-right-down axes and RTK-like positions at 10 Hz without a
//! heading. It must import (heading from the course over ground), train, predict and evaluate;
//! what needs channels it lacks must say so.

use std::f64::consts::PI;
use std::fmt::Write as _;
use std::path::Path;

const WHEELBASE_M: f64 = 2.7;
/// The IMU sits this far ahead of the rear axle, the point whose positions RTK reports.
const IMU_AHEAD_M: f64 = 0.3;
const GRAVITY: f64 = 9.80665;
const DURATION_S: f64 = 400.0;
/// The car stands still between these times.
const STOP_S: (f64, f64) = (180.0, 192.0);

/// Speed (m/s) of the rear axle: varying, with a stop ramped in and out over 3 s.
fn speed(t: f64) -> f64 {
    let cruise = 4.0 + 1.5 * (0.05 * t).sin();
    let ramp = |x: f64| 0.5 - 0.5 * (PI * x.clamp(0.0, 1.0)).cos();
    let envelope = if t < STOP_S.0 {
        1.0 - ramp((t - (STOP_S.0 - 3.0)) / 3.0)
    } else if t < STOP_S.1 {
        0.0
    } else {
        ramp((t - STOP_S.1) / 3.0)
    };
    // Moving off from rest at the start, too.
    cruise * envelope * ramp(t / 2.0)
}

fn steering(t: f64) -> f64 {
    0.25 * (0.15 * t).sin() + 0.1 * (0.37 * t + 0.5).sin()
}

fn yaw_rate(t: f64) -> f64 {
    speed(t) * steering(t).tan() / WHEELBASE_M
}

fn derivative(f: impl Fn(f64) -> f64, t: f64) -> f64 {
    let h = 1e-4;
    (f(t + h) - f(t - h)) / (2.0 * h)
}

/// A deterministic normal draw (xorshift and Box-Muller): the fixture needs no RNG crate.
struct Noise(u64);

impl Noise {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (2.0 * PI * v).cos()
    }
}

struct Truth {
    /// (t_s, heading_rad) of every RTK fix.
    headings: Vec<(f64, f64)>,
}

/// Writes `imu.csv` (time in ms, acceleration in g, rates in deg/s, FRD axes) and `rtk.csv`
/// (time in s, east and north in m) of one drive, and returns the true headings.
fn write_car_recording(dir: &Path) -> Truth {
    let t0 = 1_700_000_000.0;
    let dt = 1.0 / 1200.0;
    let mut noise = Noise(0x9e37_79b9_7f4a_7c15);
    let (mut x, mut y, mut heading) = (0.0f64, 0.0f64, 0.3f64);
    let mut imu = String::from("time_ms,ax,ay,az,gx,gy,gz\n");
    let mut rtk = String::from("t,east,north\n");
    let mut truth = Truth {
        headings: Vec::new(),
    };
    let acc_bias = [0.03, -0.02, 0.05];
    let steps = (DURATION_S / dt) as usize;
    for step in 0..steps {
        let t = step as f64 * dt;
        if step % 10 == 0 {
            // Rigid-body terms at the IMU's point, in body axes (x forward, y left, z up).
            let (v, w) = (speed(t), yaw_rate(t));
            let forward = derivative(speed, t) - w * w * IMU_AHEAD_M;
            let left = v * w + derivative(yaw_rate, t) * IMU_AHEAD_M;
            let flu = [forward, left, GRAVITY];
            // Forward-right-down: a half turn about x.
            let acc = [flu[0], -flu[1], -flu[2]];
            let gyr = [0.0, 0.0, -w];
            let mut line = format!("{:.4}", (t0 + t) * 1e3);
            for (a, bias) in acc.iter().zip(acc_bias) {
                let g = (a + bias + 0.02 * noise.normal()) / GRAVITY;
                write!(line, ",{g:.6}").unwrap();
            }
            for r in gyr {
                let deg = (r + 0.002 * noise.normal()).to_degrees();
                write!(line, ",{deg:.5}").unwrap();
            }
            imu.push_str(&line);
            imu.push('\n');
        }
        if step % 120 == 0 {
            let (e, n) = (x + 0.01 * noise.normal(), y + 0.01 * noise.normal());
            writeln!(rtk, "{:.3},{e:.4},{n:.4}", t0 + t).unwrap();
            truth.headings.push((t, heading));
        }
        // Midpoint integration of the rear axle's kinematics.
        let tm = t + 0.5 * dt;
        let hm = heading + 0.5 * dt * yaw_rate(t);
        x += dt * speed(tm) * hm.cos();
        y += dt * speed(tm) * hm.sin();
        heading += dt * yaw_rate(tm);
    }
    std::fs::write(dir.join("imu.csv"), imu).unwrap();
    std::fs::write(dir.join("rtk.csv"), rtk).unwrap();
    truth
}

/// The import's parameters, but for where the pose heading comes from.
const IMPORT_PARAMS: &str = r#"      imu_file: imu.csv
      pose_file: rtk.csv
      imu_time_columns: [time_ms]
      imu_time_unit: ms
      acc_columns: [ax, ay, az]
      acc_unit: g
      gyr_columns: [gx, gy, gz]
      gyr_unit: deg/s
      body_axes: frd
      pose_time_columns: [t]
      pose_columns: [east, north]
      imu_x_m: 0.3
      nominal_rate_hz: 120
"#;

const EXPERIMENT: &str = r#"experiment: car
data:
  car: { path: car }
stages:
  import:
    kind: import-table
    inputs: { recording: data.car }
    params:
      pose_heading_from: course
IMPORT
  import-without-heading:
    kind: import-table
    inputs: { recording: data.car }
    params:
      pose_heading_from: columns
IMPORT
  sync:
    kind: sync
    inputs: { streams: import }
    params: { rate_hz: 100 }
  labels:
    kind: label-translation
    inputs: { synced: sync }
  segments:
    kind: segmentation
    inputs: { synced: sync, labels: labels }
    params:
      imu: imu1
      channels: [acc_x, acc_y, acc_z, gyr_x, gyr_y, gyr_z]
      sequence_s: 10
      window_samples: 10
      block_sequences: 2
  segments-with-magnetometer:
    kind: segmentation
    inputs: { synced: sync, labels: labels }
    params: { imu: imu1, sequence_s: 10, window_samples: 10 }
  segments-of-imu2:
    kind: segmentation
    inputs: { synced: sync, labels: labels }
    params: { imu: imu2, channels: [acc_x], sequence_s: 10, window_samples: 10 }
  tracker:
    kind: train-tracker
    inputs: { segments: segments }
    params: { head: polar, window: 10, conv_channels: 8, lstm_hidden: 16, latent: 8, regressor_hidden: 8, epochs: 2, batch_size: 8 }
  tracker-with-magnetometer:
    kind: train-tracker
    inputs: { segments: segments }
    params: { window: 10, conv_channels: 4, lstm_hidden: 4, latent: 4, regressor_hidden: 4, epochs: 1, channels: [acc_x, mag_x] }
  predict:
    kind: predict
    inputs: { model: tracker, segments: segments }
  evaluate:
    kind: evaluate
    inputs: { predictions: predict, segments: segments }
  fusion:
    kind: fusion-baseline
    inputs: { synced: sync, segments: segments }
    params: { imu: imu1 }
  ronin:
    kind: train-ronin
    inputs: { segments: segments }
    params: { window: 10, lstm_layers: 1, lstm_hidden: 8, epochs: 1 }
  gyro:
    kind: gyro-dead-reckoning
    inputs: { segments: segments }
    sweep: { speed: [mean, regressed] }
  evaluate-gyro:
    kind: evaluate
    inputs: { predictions: gyro, segments: segments }
"#;

fn column(batch: &arrow_array::RecordBatch, name: &str) -> Vec<f64> {
    let values = xslider_store::table::column_f64(batch.column_by_name(name).unwrap()).unwrap();
    values.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect()
}

async fn output(engine: &xslider_pipeline::Engine, node: &str, name: &str) -> std::path::PathBuf {
    let (outputs, _) = xslider_tests::done_node(&engine.registry, "car", node).await;
    let output = outputs.iter().find(|o| o.name == name).unwrap();
    engine.store.object_path(&output.hash)
}

async fn metric(engine: &xslider_pipeline::Engine, node: &str, name: &str) -> Option<f64> {
    let (_, metrics) = xslider_tests::done_node(&engine.registry, "car", node).await;
    metrics.into_iter().find(|(n, _)| n == name).map(|m| m.1)
}

#[tokio::test]
async fn a_six_dof_car_without_fusion_trains_predicts_and_evaluates() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("car")).unwrap();
    let truth = write_car_recording(&dir.path().join("car"));
    let file = dir.path().join("car.yaml");
    std::fs::write(&file, EXPERIMENT.replace("IMPORT\n", IMPORT_PARAMS)).unwrap();
    let engine =
        xslider_pipeline::Engine::open(&dir.path().join("store"), xslider_stages::builtin_stages())
            .await
            .unwrap();
    let exp = engine.load(&file).unwrap_or_else(|e| panic!("{e}"));
    let dag = xslider_pipeline::Dag::expand(&exp);
    let summary = engine
        .run(
            &exp,
            &dag,
            &xslider_pipeline::RunOptions {
                on_failure: xslider_pipeline::OnFailure::KeepGoing,
                ..Default::default()
            },
            None,
            Default::default(),
        )
        .await
        .unwrap();

    // What needs a channel the source lacks fails, saying which and why; nothing else does.
    let failed: std::collections::BTreeMap<_, _> = summary.failed.iter().cloned().collect();
    let expected = [
        ("import-without-heading", "pose_heading_from: course"),
        ("segments-with-magnetometer", "channel `mag_x` of `imu1` holds no value in any valid sample (the source has no magnetometer?)"),
        ("segments-of-imu2", "`imu2` is not in this recording"),
        ("tracker-with-magnetometer", "`mag_x` is not among the segmentation's channels [acc_x, acc_y, acc_z, gyr_x, gyr_y, gyr_z]"),
        ("fusion", "this recording has none: it cannot run on this source"),
        ("ronin", "this segmentation has none (its source has no fusion output): RoNIN cannot run on this source"),
    ];
    assert_eq!(
        failed.keys().map(String::as_str).collect::<Vec<_>>(),
        {
            let mut names: Vec<_> = expected.iter().map(|e| e.0).collect();
            names.sort();
            names
        },
        "{failed:#?}"
    );
    for (node, message) in expected {
        assert!(failed[node].contains(message), "{node}: {}", failed[node]);
    }
    assert!(failed["import-without-heading"].contains("the pose needs a heading"));

    // Forward-right-down became forward-left-up: gravity up, turns to the left positive.
    let imu = xslider_store::table::read_parquet(&output(&engine, "import", "imu1").await).unwrap();
    let (acc_z, gyr_z) = (column(&imu.1[0], "acc_z"), column(&imu.1[0], "gyr_z"));
    let mean_acc_z = acc_z.iter().sum::<f64>() / acc_z.len() as f64;
    assert!((mean_acc_z - GRAVITY).abs() < 0.1, "{mean_acc_z}");
    let t_imu = column(&imu.1[0], "t_ns");
    let t_start = t_imu[0];
    let mut agree = 0;
    for (t, g) in t_imu.iter().zip(&gyr_z) {
        let w = yaw_rate((t - t_start) / 1e9);
        agree += (w.abs() < 0.05 || w.signum() == g.signum()) as usize;
    }
    assert!(
        agree as f64 > 0.99 * gyr_z.len() as f64,
        "{agree} of {}",
        gyr_z.len()
    );

    // The course over ground gives the heading, held while the car stands still.
    let slam =
        xslider_store::table::read_parquet(&output(&engine, "import", "slam").await).unwrap();
    let heading = column(&slam.1[0], "heading_rad");
    assert_eq!(heading.len(), truth.headings.len());
    let mut errors: Vec<f64> = heading
        .iter()
        .zip(&truth.headings)
        .map(|(h, (_, true_heading))| {
            let e = (h - true_heading).rem_euclid(2.0 * PI);
            e.min(2.0 * PI - e).to_degrees()
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    let p95 = errors[errors.len() * 95 / 100];
    assert!(p95 < 2.0, "course heading p95 error {p95} deg");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(output(&engine, "import", "report").await).unwrap())
            .unwrap();
    let held = report["course_heading"]["held"].as_u64().unwrap();
    // 12 s stopped, plus the slow ends of the ramps and the start, at 10 Hz.
    assert!((120..220).contains(&held), "{held} headings held");
    assert_eq!(report["source_conventions"]["body_axes"], "frd");
    let manifest: serde_json::Value = serde_json::from_slice(
        &std::fs::read(output(&engine, "import", "manifest").await).unwrap(),
    )
    .unwrap();
    assert_eq!(manifest["conventions"]["body_axes"], "flu");

    // Six channels, no fused heading, and a model of six inputs that predicts and evaluates.
    let segments: serde_json::Value = serde_json::from_slice(
        &std::fs::read(output(&engine, "segments", "report").await).unwrap(),
    )
    .unwrap();
    assert_eq!(segments["fusion_heading"], false);
    assert!(
        metric(&engine, "segments", "train_sequences")
            .await
            .unwrap()
            >= 20.0
    );
    let (card, _, _) = xslider_stages::learn::load_model(
        &output(&engine, "tracker", "model").await,
        &xslider_models::Device::flex(),
    )
    .unwrap();
    assert_eq!(
        card.normalisation.channels,
        ["acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"]
    );
    assert_eq!(
        metric(&engine, "evaluate", "sequences").await,
        metric(&engine, "segments", "test_sequences").await
    );
    for name in ["final_distance_m.p90", "course_error_deg.p90"] {
        let value = metric(&engine, "evaluate", name).await.unwrap();
        assert!(value.is_finite() && value >= 0.0, "{name} {value}");
    }

    // The conventional baseline such a source still has: the gyro's heading is nearly exact
    // (no bias, 0.002 rad/s of noise), the mean speed is the drive's, about 4 m/s.
    let mean_speed = metric(&engine, "gyro[speed=mean]", "speed_mps")
        .await
        .unwrap();
    assert!((2.5..5.5).contains(&mean_speed), "{mean_speed}");
    for speed in ["mean", "regressed"] {
        let at = format!("evaluate-gyro[speed={speed}]");
        let heading = metric(&engine, &at, "heading_error_deg.p50").await.unwrap();
        assert!(heading < 3.0, "{at}: median heading error {heading} deg");
        let distance = metric(&engine, &at, "final_distance_m.p90").await.unwrap();
        assert!(distance.is_finite() && distance > 0.0, "{at}: {distance}");
    }
}
