//! Several IMUs on one vehicle as domains: each IMU (its mounting is what differs) a domain,
//! each mission a session, CSV logs in `car/imu{domain}/{mission}/`, the mounting offsets given
//! per domain. The car's IMU signals come from the simulator's rigid-body kinematics at each
//! IMU's offset; the third IMU lacks one mission, as a real fleet's logs do.

use std::f64::consts::PI;
use std::fmt::Write as _;
use std::path::Path;

use xslider_sim::kinematics::{body_to_sensor, specific_force_body};

const WHEELBASE_M: f64 = 2.7;
const DURATION_S: f64 = 240.0;

/// (domain, x forward, y left, yaw of the axes) of each IMU, relative to the rear axle whose
/// positions the pose log gives. The third is mounted sideways.
const IMUS: [(u32, f64, f64, f64); 3] = [
    (1, 0.3, 0.0, 0.0),
    (2, -0.5, 0.4, 0.0),
    (3, 1.2, -0.3, PI / 2.0),
];

/// A mission's speed (m/s) and steering (rad) as functions of time.
struct Mission {
    name: &'static str,
    cruise: f64,
    steer: f64,
    period_s: f64,
}

const MISSIONS: [Mission; 2] = [
    Mission {
        name: "city",
        cruise: 3.0,
        steer: 0.3,
        period_s: 25.0,
    },
    Mission {
        name: "loop",
        cruise: 6.0,
        steer: 0.12,
        period_s: 60.0,
    },
];

impl Mission {
    fn speed(&self, t: f64) -> f64 {
        let ramp = 0.5 - 0.5 * (PI * (t / 3.0).clamp(0.0, 1.0)).cos();
        ramp * self.cruise * (1.0 + 0.3 * (2.0 * PI * t / self.period_s).sin())
    }
    fn yaw_rate(&self, t: f64) -> f64 {
        let steering = self.steer * (2.0 * PI * t / self.period_s + 0.7).sin();
        self.speed(t) * steering.tan() / WHEELBASE_M
    }
}

fn derivative(f: impl Fn(f64) -> f64, t: f64) -> f64 {
    let h = 1e-4;
    (f(t + h) - f(t - h)) / (2.0 * h)
}

/// A deterministic normal draw (xorshift and Box-Muller).
struct Noise(u64);

impl Noise {
    fn normal(&mut self) -> f64 {
        let mut uniform = || {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let (u, v) = (uniform(), uniform());
        (-2.0 * u.ln()).sqrt() * (2.0 * PI * v).cos()
    }
}

/// `imu.csv` (s, m/s^2, rad/s, the IMU's own axes) and `pose.csv` (s, m) of one IMU on one
/// mission: the specific force at the IMU's offset, `a + alpha x r + omega x (omega x r) + g`.
fn write_log(dir: &Path, mission: &Mission, imu: (u32, f64, f64, f64), seed: u64) {
    std::fs::create_dir_all(dir).unwrap();
    let (_, x_m, y_m, yaw) = imu;
    let dt = 1.0 / 1000.0;
    let mut noise = Noise(seed);
    let (mut x, mut y, mut heading) = (0.0f64, 0.0f64, 0.4f64);
    let mut imu_csv = String::from("t,ax,ay,az,gx,gy,gz\n");
    let mut pose_csv = String::from("t,x,y\n");
    for step in 0..(DURATION_S / dt) as usize {
        let t = step as f64 * dt;
        if step % 10 == 0 {
            let (v, w) = (mission.speed(t), mission.yaw_rate(t));
            let a_ref = [derivative(|s| mission.speed(s), t), v * w];
            let alpha = derivative(|s| mission.yaw_rate(s), t);
            let f = body_to_sensor(specific_force_body(a_ref, w, alpha, [x_m, y_m]), yaw);
            write!(imu_csv, "{t:.3}").unwrap();
            for a in f {
                write!(imu_csv, ",{:.5}", a + 0.03 * noise.normal()).unwrap();
            }
            for r in body_to_sensor([0.0, 0.0, w], yaw) {
                write!(imu_csv, ",{:.6}", r + 0.002 * noise.normal()).unwrap();
            }
            imu_csv.push('\n');
        }
        if step % 100 == 0 {
            writeln!(
                pose_csv,
                "{t:.3},{:.4},{:.4}",
                x + 0.01 * noise.normal(),
                y + 0.01 * noise.normal()
            )
            .unwrap();
        }
        let tm = t + 0.5 * dt;
        let hm = heading + 0.5 * dt * mission.yaw_rate(t);
        x += dt * mission.speed(tm) * hm.cos();
        y += dt * mission.speed(tm) * hm.sin();
        heading += dt * mission.yaw_rate(tm);
    }
    std::fs::write(dir.join("imu.csv"), imu_csv).unwrap();
    std::fs::write(dir.join("pose.csv"), pose_csv).unwrap();
}

fn per_domain(values: impl Fn(&(u32, f64, f64, f64)) -> f64) -> String {
    let pairs: Vec<String> = IMUS
        .iter()
        .map(|i| format!("{}: {}", i.0, values(i)))
        .collect();
    format!("{{ per: domain, values: {{ {} }} }}", pairs.join(", "))
}

fn experiment() -> String {
    let small = "conv_channels: 8, lstm_hidden: 16, latent: 8, regressor_hidden: 8, epochs: 2, batch_size: 4, window: 10, channels: [acc_x, acc_y, acc_z, gyr_x, gyr_y, gyr_z]";
    format!(
        "experiment: car
data:
  logs:
    path: car/imu{{domain}}/{{mission}}
    discover: true
stages:
  import:
    kind: import-table
    inputs: {{ recording: data.logs }}
    params:
      imu_file: imu.csv
      pose_file: pose.csv
      imu_time_columns: [t]
      imu_time_unit: s
      acc_columns: [ax, ay, az]
      gyr_columns: [gx, gy, gz]
      pose_time_columns: [t]
      pose_columns: [x, y]
      pose_heading_from: course
      nominal_rate_hz: 100
      imu_x_m: {x}
      imu_y_m: {y}
      imu_yaw_rad: {yaw}
  sync:
    kind: sync
    inputs: {{ streams: import }}
    params: {{ rate_hz: 100 }}
  labels:
    kind: label-translation
    inputs: {{ synced: sync }}
  segments:
    kind: segmentation
    inputs: {{ synced: sync, labels: labels }}
    params: {{ imu: imu1, channels: [acc_x, acc_y, acc_z, gyr_x, gyr_y, gyr_z], sequence_s: 10, window_samples: 10, block_sequences: 1 }}
  tracker:
    kind: train-tracker
    inputs:
      segments: {{ from: segments, gather: [mission] }}
    params: {{ {small} }}
  predict:
    kind: predict
    inputs:
      model: {{ from: tracker, rename: {{ domain: source }} }}
      segments: segments
  evaluate:
    kind: evaluate
    inputs: {{ predictions: predict, segments: segments }}
  adapted:
    kind: adapt-tracker
    inputs:
      segments: {{ from: segments, gather: [domain, mission] }}
    params: {{ labelled: 1, ot_points: 64, {small} }}
    sweep: {{ method: [ot, cida] }}
  predict-adapted:
    kind: predict
    inputs: {{ model: adapted, segments: segments }}
  evaluate-adapted:
    kind: evaluate
    inputs: {{ predictions: predict-adapted, segments: segments }}
report:
  matrices:
    - name: fragility
      stages: [evaluate]
      metric: final_distance_m.p90
      rows: source
      columns: domain
      select: {{ mission: city }}
",
        x = per_domain(|i| i.1),
        y = per_domain(|i| i.2),
        yaw = per_domain(|i| i.3),
    )
}

#[tokio::test]
async fn three_imus_on_one_car_are_domains_with_their_own_lever_arms() {
    let h = xslider_tests::Harness::new();
    for (k, imu) in IMUS.iter().enumerate() {
        for (m, mission) in MISSIONS.iter().enumerate() {
            // The sideways IMU was not fitted for the loop mission.
            if imu.0 == 3 && mission.name == "loop" {
                continue;
            }
            let dir = h.path(&format!("car/imu{}/{}", imu.0, mission.name));
            write_log(&dir, mission, *imu, 0x9e37_79b9 + (k * 10 + m) as u64);
        }
    }
    let file = h.write("car.yaml", &experiment());
    let report = xslider_tests::run_and_report_builtin(&file, &h.store()).await;
    let engine = xslider_tests::builtin_engine(&h.store()).await;

    // Each IMU's import carries its own mounting: the lever arm and axes its labels use.
    for (domain, x_m, y_m, yaw) in IMUS {
        let missions: &[&str] = if domain == 3 {
            &["city"]
        } else {
            &["city", "loop"]
        };
        for mission in missions {
            let node = format!("import[domain={domain},mission={mission}]");
            let (outputs, _) = xslider_tests::done_node(&engine.registry, "car", &node).await;
            let manifest = outputs.iter().find(|o| o.name == "manifest").unwrap();
            let manifest: serde_json::Value = serde_json::from_slice(
                &std::fs::read(engine.store.object_path(&manifest.hash)).unwrap(),
            )
            .unwrap();
            let imu1 = &manifest["imus"]["imu1"];
            assert_eq!(
                (
                    imu1["x_m"].as_f64(),
                    imu1["y_m"].as_f64(),
                    imu1["yaw_rad"].as_f64()
                ),
                (Some(x_m), Some(y_m), Some(yaw)),
                "{node}"
            );
        }
    }
    let experiment = engine.load(&file).unwrap();
    let dag = xslider_pipeline::Dag::expand(&experiment);
    assert_eq!(experiment.data["logs"].instances.len(), 5);
    assert!(dag.index_of("import[domain=3,mission=loop]").is_none());

    // Fragility: a tracker per IMU (its missions pooled) on every IMU's city mission, 3 x 3.
    let fragility = &report.matrices[0];
    assert_eq!(fragility.row_values.len(), 3);
    assert_eq!(fragility.column_values.len(), 3);
    assert_eq!(
        fragility.panels[0].cells.iter().flatten().flatten().count(),
        9
    );
    // Adaptation: IMU 1 labelled, IMUs 2 and 3 adapted to, every mission of theirs pooled.
    for method in ["ot", "cida"] {
        let node = format!("adapted[method={method}]");
        let (_, metrics) = xslider_tests::done_node(&engine.registry, "car", &node).await;
        let metric = |name: &str| metrics.iter().find(|(n, _)| n == name).map(|m| m.1);
        assert_eq!(metric("source_domains"), Some(1.0), "{method}");
        assert_eq!(metric("target_domains"), Some(2.0), "{method}");
        assert_eq!(metric("adapted"), Some(1.0), "{method}");
        for (domain, missions) in [(1, 2), (2, 2), (3, 1)] {
            for mission in ["city", "loop"].iter().take(missions) {
                let evaluate =
                    format!("evaluate-adapted[domain={domain},method={method},mission={mission}]");
                xslider_tests::done_node(&engine.registry, "car", &evaluate).await;
            }
        }
    }
    engine.registry.close().await;
}
