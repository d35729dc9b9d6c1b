//! The data path on hand-made sessions: every kind of bad input is counted or rejected with its
//! file and line, and good data goes through sync and label translation as the equations say.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use xslider_recording::{
    BodyAxes, Conventions, HeadingConvention, ImuMounting, Manifest, Message, Offset2,
    SessionWriter, Topic, Units, FORMAT_VERSION,
};
use xslider_stages::ingest_session;

fn manifest(units: Units) -> Manifest {
    Manifest {
        format_version: FORMAT_VERSION,
        session_id: "test-session".into(),
        source: "recorded".into(),
        domain_index: 2,
        slider_offset_cm: 1.6,
        imus: BTreeMap::from([
            (
                "imu1".to_owned(),
                ImuMounting {
                    x_m: -0.05,
                    y_m: 0.045,
                    yaw_rad: 0.0,
                },
            ),
            (
                "imu2".to_owned(),
                ImuMounting {
                    x_m: 0.016,
                    y_m: -0.02,
                    yaw_rad: 0.0,
                },
            ),
        ]),
        slam_anchor: Offset2 {
            x_m: 0.12,
            y_m: 0.0,
        },
        units,
        conventions: Default::default(),
        nominal_rate_hz: 70.0,
        start_ns: 0,
        notes: String::new(),
        generator: None,
    }
}

const MS: i64 = 1_000_000;

/// A session of `seconds`: both IMUs at 70 Hz at rest, fusion at 10 Hz, SLAM at 5 Hz, plus
/// `extra` raw lines appended.
fn write_session(
    dir: &Path,
    seconds: i64,
    manifest: &Manifest,
    skip: &[Topic],
    extra: &[&str],
) -> (PathBuf, PathBuf) {
    let session = dir.join("s.jsonl");
    let mut w = SessionWriter::create(&session, xslider_recording::Compression::Plain).unwrap();
    let rest = Message::Imu {
        acc: [0.0, 0.0, 9.81],
        gyr: [0.0, 0.0, 0.0],
        mag: Some([20.0, 0.0, -40.0]),
    };
    let n = seconds * 70;
    if !skip.contains(&Topic::Slider) {
        w.write(
            Topic::Slider,
            0,
            0,
            &Message::Slider {
                index: manifest.domain_index,
                offset_cm: manifest.slider_offset_cm,
            },
        )
        .unwrap();
    }
    for k in 0..n {
        let t = k * 1000 * MS / 70;
        for topic in [Topic::Imu1, Topic::Imu2] {
            if !skip.contains(&topic) {
                w.write(topic, t + 3 * MS, t, &rest).unwrap();
            }
        }
        if k % 7 == 0 {
            for topic in [Topic::Fusion1, Topic::Fusion2] {
                if !skip.contains(&topic) {
                    w.write(
                        topic,
                        t + 3 * MS,
                        t,
                        &Message::Fusion {
                            heading: 90.0,
                            lin_acc: [0.0; 3],
                            gravity: [0.0, 0.0, 9.81],
                        },
                    )
                    .unwrap();
                }
            }
        }
        if k % 14 == 0 && !skip.contains(&Topic::Slam) {
            // Driving along x at 0.2 m/s, heading 0; the anchor is 12 cm ahead.
            let x = 0.2 * t as f64 / 1e9 + 0.12;
            w.write(
                Topic::Slam,
                t + 80 * MS,
                t,
                &Message::Slam {
                    x,
                    y: 0.0,
                    heading: 0.0,
                },
            )
            .unwrap();
        }
    }
    for line in extra {
        w.write_raw(line.as_bytes()).unwrap();
    }
    w.finish().unwrap();
    let manifest_path = dir.join("s.manifest.json");
    std::fs::write(&manifest_path, serde_json::to_vec(manifest).unwrap()).unwrap();
    (session, manifest_path)
}

fn required() -> Vec<String> {
    vec!["imu1".into(), "imu2".into(), "slam".into()]
}

fn ingest_error(session: &Path, manifest: &Path) -> String {
    match ingest_session(session, manifest, &required(), 0.1, 10.0) {
        Ok(_) => panic!("expected the session to be rejected"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn sequence_numbers_count_what_was_lost_and_what_came_twice() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = manifest(Units::bno055());
    // A file without sequence numbers (format version 1 as it was) reports none.
    let (plain, manifest_path) = write_session(dir.path(), 2, &manifest, &[], &[]);
    let report = ingest_session(&plain, &manifest_path, &required(), 0.1, 10.0)
        .unwrap()
        .report;
    assert_eq!(report.topics["imu2"].sequence, None);
    let json = serde_json::to_string(&report).unwrap();
    assert!(
        !json.contains("sequence"),
        "a version 1 report is unchanged"
    );
    // The same session with imu2 sequenced: 5 and 9 never arrive, 7 arrives twice (a QoS 1
    // redelivery, the same device time stamp), 3 arrives late.
    let mut extra = Vec::new();
    for seq in [0u64, 1, 2, 4, 3, 6, 7, 7, 8, 10] {
        let t = 100_000 * MS + seq as i64 * 14 * MS;
        extra.push(format!(
            "{{\"topic\":\"imu2\",\"recv_ns\":{},\"t_ns\":{t},\"seq\":{seq},\"payload\":{{\"acc\":[0.0,0.0,9.81],\"gyr\":[0.0,0.0,0.0]}}}}\n",
            t + 3 * MS
        ));
    }
    let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
    let (session, manifest_path) = write_session(dir.path(), 2, &manifest, &[], &extra);
    let ingested = ingest_session(&session, &manifest_path, &required(), 0.1, 10.0).unwrap();
    let sequence = ingested.report.topics["imu2"].sequence.clone().unwrap();
    assert_eq!(
        (
            sequence.received,
            sequence.unsequenced,
            sequence.duplicates,
            sequence.lost,
            sequence.restarts
        ),
        (10, 140, 1, 2, 0),
        "{sequence:?}"
    );
    // The duplicate is removed as ingest removes any: one of the two copies is kept.
    assert_eq!(ingested.report.topics["imu2"].kept, 140 + 9);
    assert_eq!(ingested.report.topics["imu1"].sequence, None);
}

#[test]
fn a_clean_session_ingests_every_message() {
    let dir = tempfile::tempdir().unwrap();
    let (session, manifest) = write_session(dir.path(), 10, &manifest(Units::bno055()), &[], &[]);
    let ingested = ingest_session(&session, &manifest, &required(), 0.1, 10.0).unwrap();
    let report = &ingested.report;
    assert!(report.rejected_lines.is_empty());
    assert_eq!(report.topics["imu1"].kept, 700);
    assert_eq!(report.topics["imu2"].kept, 700);
    assert_eq!(report.topics["slam"].kept, 50);
    assert_eq!(report.topics["imu2"].gaps, 0);
    assert!((report.topics["imu1"].mean_rate_hz - 70.0).abs() < 0.1);
    assert!((report.topics["slam"].latency_p50_ms - 80.0).abs() < 1e-9);
    // Units are converted to SI: deg/s to rad/s, degrees to radians.
    assert!(
        (ingested.fusion[0].channel("heading_rad").unwrap()[0] - std::f64::consts::FRAC_PI_2).abs()
            < 1e-12
    );
}

#[test]
fn compass_headings_and_forward_right_down_vectors_are_turned_into_xslider_s_conventions() {
    let dir = tempfile::tempdir().unwrap();
    let mut declared = manifest(Units::bno055());
    declared.conventions = Conventions {
        pose_heading: HeadingConvention::CwFromY,
        fusion_heading: HeadingConvention::CwFromY,
        body_axes: BodyAxes::Frd,
    };
    let (session, manifest_path) = write_session(dir.path(), 2, &declared, &[], &[]);
    let ingested = ingest_session(&session, &manifest_path, &required(), 0.1, 10.0).unwrap();
    let first = |stream: &xslider_stages::Stream, name: &str| stream.channel(name).unwrap()[0];
    // The session's rest message is acc (0, 0, 9.81) and mag (20, 0, -40): in FRD axes z is
    // down, so up is -z.
    assert_eq!(first(&ingested.imu[0], "acc_z"), -9.81);
    assert_eq!(first(&ingested.imu[1], "mag_z"), 40.0);
    assert_eq!(first(&ingested.fusion[0], "gravity_z"), -9.81);
    // Compass 90 degrees (east) is 0 counter-clockwise from east; compass 0 (north) is pi/2.
    assert!(first(&ingested.fusion[0], "heading_rad").abs() < 1e-12);
    assert!((first(&ingested.slam, "heading_rad") - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    assert_eq!(ingested.report.source_conventions, declared.conventions);
    assert_eq!(ingested.manifest.conventions, Conventions::default());

    // An unknown convention is refused, naming what is expected.
    let mut text: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&manifest_path).unwrap()).unwrap();
    text["conventions"]["fusion_heading"] = "clockwise".into();
    std::fs::write(&manifest_path, serde_json::to_vec(&text).unwrap()).unwrap();
    let error = ingest_error(&session, &manifest_path);
    assert!(
        error.contains("unknown variant `clockwise`, expected one of `ccw-from-x`, `cw-from-x`, `ccw-from-y`, `cw-from-y`"),
        "{error}"
    );
}

#[test]
fn bad_lines_are_counted_with_their_line_numbers_and_the_rest_is_kept() {
    let dir = tempfile::tempdir().unwrap();
    let t = 10_000 * MS;
    let extra = [
        format!("{{\"topic\":\"imu1\",\"recv_ns\":{t},\"t_ns\":{t},\"payload\":{{\"acc\":[NaN,0,9.8],\"gyr\":[0,0,0]}}}}\n"),
        format!("{{\"topic\":\"imu1\",\"recv_ns\":{t},\"t_ns\":{t},\"payload\":{{\"acc\":[Infinity,0,9.8],\"gyr\":[0,0,0]}}}}\n"),
        "{\"topic\":\"imu2\",\"recv_ns\":1,\"t_ns\":1,\"payload\":{\"acc\":[0,0,9.8]}}\n".to_string(),
        "{\"topic\":\"imu1\",\"recv_ns\":1,\"t_n".to_string(),
    ];
    let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
    let (session, manifest) = write_session(dir.path(), 2, &manifest(Units::bno055()), &[], &extra);
    let report = ingest_session(&session, &manifest, &required(), 0.1, 10.0)
        .unwrap()
        .report;
    assert_eq!(
        report.rejected_lines,
        BTreeMap::from([
            ("invalid".to_string(), 1),
            ("non-finite".to_string(), 2),
            ("truncated".to_string(), 1)
        ])
    );
    let lines: Vec<u64> = report.rejected_examples.iter().map(|e| e.0).collect();
    let total = report.lines;
    assert_eq!(lines, vec![total - 3, total - 2, total - 1, total]);
    assert_eq!(report.topics["imu1"].kept, 140);
}

#[test]
fn duplicates_out_of_order_gaps_and_clock_jumps_are_repaired_or_reported() {
    let dir = tempfile::tempdir().unwrap();
    let line = |t: i64, ax: f64| {
        format!("{{\"topic\":\"imu2\",\"recv_ns\":{t},\"t_ns\":{t},\"payload\":{{\"acc\":[{ax:?},0.0,9.81],\"gyr\":[0.0,0.0,0.0],\"mag\":[20.0,0.0,-40.0]}}}}\n")
    };
    // Samples near t = 1 s that repeat, come late, and one 30 s later (a clock jump).
    let extra = [
        line(1_000 * MS, 0.0),
        line(1_000 * MS, 0.5),
        line(500 * MS + 1, 0.0),
        line(31_000 * MS, 0.0),
    ];
    let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
    let (session, manifest) = write_session(dir.path(), 2, &manifest(Units::bno055()), &[], &extra);
    let ingested = ingest_session(&session, &manifest, &required(), 0.1, 10.0).unwrap();
    let q = &ingested.report.topics["imu2"];
    assert_eq!(q.messages, 144);
    assert_eq!(
        (q.duplicates_identical, q.duplicates_conflicting),
        (1, 1),
        "t = 1 s is sample 70 of the regular stream"
    );
    assert_eq!(
        q.out_of_order_repaired, 3,
        "all three late samples arrive after the stream has moved on"
    );
    assert_eq!(q.clock_jumps, 1);
    assert_eq!(q.kept, 142);
    assert!(
        ingested.imu[1].t_ns.windows(2).all(|w| w[0] < w[1]),
        "sorted by device time"
    );
}

#[test]
fn gaps_are_counted_and_masked_by_sync() {
    let dir = tempfile::tempdir().unwrap();
    let (session, manifest_path) =
        write_session(dir.path(), 6, &manifest(Units::bno055()), &[], &[]);
    // Remove half a second of IMU2 (t in [2, 2.5) s).
    let text = std::fs::read_to_string(&session).unwrap();
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            let t: i64 = l
                .split("\"t_ns\":")
                .nth(1)
                .unwrap()
                .split(',')
                .next()
                .unwrap()
                .parse()
                .unwrap();
            !(l.contains("\"imu2\"") && (2_000 * MS..2_500 * MS).contains(&t))
        })
        .collect();
    std::fs::write(&session, kept.join("\n") + "\n").unwrap();
    let ingested = ingest_session(&session, &manifest_path, &required(), 0.1, 10.0).unwrap();
    assert_eq!(ingested.report.topics["imu2"].gaps, 1);
    assert!((ingested.report.topics["imu2"].longest_gap_s - 0.514).abs() < 0.02);
}

#[test]
fn empty_sessions_missing_topics_and_bad_manifests_are_rejected_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let good = manifest(Units::bno055());
    let (session, manifest_path) = write_session(dir.path(), 0, &good, &[Topic::Slider], &[]);
    assert!(
        ingest_error(&session, &manifest_path)
            .contains("the session has no valid message (0 lines"),
        "{}",
        ingest_error(&session, &manifest_path)
    );

    let (session, manifest_path) = write_session(dir.path(), 1, &good, &[Topic::Imu2], &[]);
    assert!(ingest_error(&session, &manifest_path).ends_with("no message on required topic `imu2`"));

    let (session, manifest_path) =
        write_session(dir.path(), 1, &good, &[Topic::Fusion1, Topic::Fusion2], &[]);
    let report = ingest_session(&session, &manifest_path, &required(), 0.1, 10.0)
        .unwrap()
        .report;
    assert_eq!(
        report.missing_optional_topics,
        vec!["imu1/fusion", "imu2/fusion"]
    );

    let mut wrong_units = good.clone();
    wrong_units.units.acceleration = "km/h".into();
    let (session, manifest_path) = write_session(dir.path(), 1, &wrong_units, &[], &[]);
    let error = ingest_error(&session, &manifest_path);
    assert!(
        error.contains("s.manifest.json")
            && error.contains("units.acceleration: unknown unit `km/h`, expected m/s^2, g or mg"),
        "{error}"
    );

    let mut centimetres = good.clone();
    centimetres.imus.get_mut("imu2").unwrap().x_m = 1.6;
    let (session, manifest_path) = write_session(dir.path(), 1, &centimetres, &[], &[]);
    assert!(ingest_error(&session, &manifest_path)
        .contains("imus.imu2: offset (1.6, -0.02) m is not on the robot"));

    let mut wrong_domain = good.clone();
    wrong_domain.domain_index = 5;
    let (session, manifest_path) = write_session(dir.path(), 1, &good, &[], &[]);
    std::fs::write(&manifest_path, serde_json::to_vec(&wrong_domain).unwrap()).unwrap();
    assert!(ingest_error(&session, &manifest_path)
        .ends_with("the slider reports index 2 but the manifest says domain 5"));
}

async fn run_real(
    experiment: &Path,
    store: &Path,
) -> (xslider_pipeline::Engine, xslider_pipeline::RunSummary) {
    let (engine, _, summary) =
        xslider_tests::run_builtin(experiment, store, &Default::default()).await;
    (engine, summary)
}

async fn metric(
    engine: &xslider_pipeline::Engine,
    experiment: &str,
    node: &str,
    name: &str,
) -> f64 {
    let (_, metrics) = xslider_tests::done_node(&engine.registry, experiment, node).await;
    metrics
        .into_iter()
        .find(|(n, _)| n == name)
        .unwrap_or_else(|| panic!("{node} has no metric {name}"))
        .1
}

#[tokio::test]
async fn a_session_goes_through_sync_labels_and_segmentation() {
    let dir = tempfile::tempdir().unwrap();
    let recording = dir.path().join("recording");
    std::fs::create_dir(&recording).unwrap();
    write_session(&recording, 30, &manifest(Units::bno055()), &[], &[]);
    let file = dir.path().join("exp.yaml");
    std::fs::write(
        &file,
        "experiment: handmade\ndata:\n  rec: { path: recording }\nstages:\n  ingest:\n    kind: ingest\n    inputs: { recording: data.rec }\n  sync:\n    kind: sync\n    inputs: { streams: ingest }\n  labels:\n    kind: label-translation\n    inputs: { synced: sync }\n  segments:\n    kind: segmentation\n    inputs: { synced: sync, labels: labels }\n    params: { sequence_s: 2, block_sequences: 2 }\n",
    )
    .unwrap();
    let (engine, summary) = run_real(&file, &dir.path().join("store")).await;
    assert_eq!(summary.exit_code(), 0, "{:?}", summary.failed);
    // 0.2 m/s for 29.8 s of SLAM: the centre of mass and IMU2 (same heading) travel the same.
    let com = metric(&engine, "handmade", "labels", "com_path_m").await;
    assert!((com - 0.2 * 29.8).abs() < 0.02, "{com}");
    assert_eq!(
        metric(&engine, "handmade", "sync", "masked_fraction").await,
        0.0
    );
    let train = metric(&engine, "handmade", "segments", "train_sequences").await;
    let test = metric(&engine, "handmade", "segments", "test_sequences").await;
    assert_eq!(
        train + test,
        14.0,
        "29.8 s of valid samples make 14 sequences of 2 s"
    );
    assert!(test >= 2.0);
    // The labels place IMU2 at its offset from the centre of mass: x + 0.016, y - 0.02.
    let (outputs, _) = xslider_tests::done_node(&engine.registry, "handmade", "labels").await;
    let (_, batches) =
        xslider_store::table::read_parquet(&engine.store.object_path(&outputs[0].hash)).unwrap();
    let column = |name: &str| -> Vec<Option<f64>> {
        let array = batches[0].column_by_name(name).unwrap();
        let floats = array
            .as_any()
            .downcast_ref::<arrow_array::Float64Array>()
            .unwrap();
        floats.iter().collect()
    };
    let (com_x, imu_x, imu_y, dx) = (
        column("com_x_m"),
        column("imu2_x_m"),
        column("imu2_y_m"),
        column("imu2_dx_m"),
    );
    for k in [0, 500, 1500] {
        assert!((imu_x[k].unwrap() - com_x[k].unwrap() - 0.016).abs() < 1e-9);
        assert!((imu_y[k].unwrap() + 0.02).abs() < 1e-9);
        assert!((dx[k].unwrap() - 0.2 / 70.0).abs() < 1e-6, "{:?}", dx[k]);
    }
}

#[tokio::test]
async fn the_real_f1tenth_recordings_import_segment_and_meet_every_baseline() {
    let experiment = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/f1tenth.yaml");
    let dir = tempfile::tempdir().unwrap();
    let (engine, summary) = run_real(&experiment, &dir.path().join("store")).await;
    assert_eq!(summary.exit_code(), 0, "{:?}", summary.failed);
    assert_eq!(summary.ran, 62);
    // The tracker, RoNIN (the car's IMU has a fused yaw) and gyro dead reckoning on every run;
    // the two with a heading estimate have a heading error.
    for run in 1..=5 {
        for (node, heading) in [
            (format!("evaluate-tracker[run={run}]"), false),
            (format!("evaluate-ronin[run={run}]"), true),
            (format!("evaluate-gyro[run={run},speed=mean]"), true),
            (format!("evaluate-gyro[run={run},speed=regressed]"), true),
        ] {
            let p90 = metric(&engine, "f1tenth", &node, "final_distance_m.p90").await;
            assert!(p90.is_finite() && p90 > 0.0, "{node}: {p90}");
            assert_eq!(
                engine_has_metric(&engine, "f1tenth", &node, "heading_error_deg.p90").await,
                heading,
                "{node}"
            );
        }
    }
    for run in 1..=5 {
        let node = format!("import[run={run}]");
        assert_eq!(
            metric(&engine, "f1tenth", &node, "rejected_lines").await,
            0.0
        );
        assert!(
            metric(
                &engine,
                "f1tenth",
                &format!("labels[run={run}]"),
                "com_path_m"
            )
            .await
                > 100.0,
            "every run covers over 100 m"
        );
        assert!(
            metric(
                &engine,
                "f1tenth",
                &format!("segments[run={run}]"),
                "train_sequences"
            )
            .await
                >= 2.0
        );
    }
    // DS1 is about 43 s at about 33 Hz.
    let rows = metric(&engine, "f1tenth", "import[run=1]", "imu1.kept").await;
    assert!((1300.0..1500.0).contains(&rows), "{rows}");
}

#[tokio::test]
async fn simulated_sessions_go_from_raw_messages_to_sequences_and_a_shift_matrix() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("sim.yaml");
    std::fs::write(
        &file,
        "experiment: simulated\nstages:\n  simulate:\n    kind: simulate\n    params: { duration_s: 90 }\n    sweep: { domain: [0, 7] }\n  ingest:\n    kind: ingest\n    inputs: { recording: simulate }\n  sync:\n    kind: sync\n    inputs: { streams: ingest }\n  labels:\n    kind: label-translation\n    inputs: { synced: sync }\n  segments:\n    kind: segmentation\n    inputs: { synced: sync, labels: labels }\n    params: { sequence_s: 10, block_sequences: 1 }\n  shift:\n    kind: domain-shift\n    inputs:\n      synced: { from: sync, gather: [domain] }\n    params: { quantities: [acc_norm, horizontal_specific_force, imu_difference, radial_difference] }\n  fusion:\n    kind: fusion-baseline\n    inputs: { synced: sync, segments: segments }\n  evaluate:\n    kind: evaluate\n    inputs: { predictions: fusion, segments: segments }\n",
    )
    .unwrap();
    let (engine, summary) = run_real(&file, &dir.path().join("store")).await;
    assert_eq!(summary.exit_code(), 0, "{:?}", summary.failed);
    for domain in [0, 7] {
        let ingest = format!("ingest[domain={domain}]");
        assert_eq!(
            metric(&engine, "simulated", &ingest, "rejected_lines").await,
            0.0,
            "the simulator writes clean lines"
        );
        let kept = metric(&engine, "simulated", &ingest, "imu2.kept").await;
        assert!(
            (kept - 90.0 * 70.0).abs() < 90.0 * 70.0 * 0.05,
            "~70 Hz less ~0.5% lost packets: {kept}"
        );
        let masked = metric(
            &engine,
            "simulated",
            &format!("sync[domain={domain}]"),
            "masked_fraction",
        )
        .await;
        assert!(masked < 0.05, "{masked}");
        let sequences = metric(
            &engine,
            "simulated",
            &format!("segments[domain={domain}]"),
            "train_sequences",
        )
        .await
            + metric(
                &engine,
                "simulated",
                &format!("segments[domain={domain}]"),
                "test_sequences",
            )
            .await;
        assert!(sequences >= 7.0, "{sequences}");
        let test = metric(
            &engine,
            "simulated",
            &format!("segments[domain={domain}]"),
            "test_sequences",
        )
        .await;
        let evaluated = metric(
            &engine,
            "simulated",
            &format!("evaluate[domain={domain}]"),
            "sequences",
        )
        .await;
        assert_eq!(evaluated, test, "the baseline predicts every test sequence");
        let p50 = metric(
            &engine,
            "simulated",
            &format!("evaluate[domain={domain}]"),
            "final_distance_m.p50",
        )
        .await;
        let p90 = metric(
            &engine,
            "simulated",
            &format!("evaluate[domain={domain}]"),
            "final_distance_m.p90",
        )
        .await;
        // Double integration of a biased accelerometer: metres, not centimetres, over 10 s.
        assert!(p50 > 0.05 && p90 >= p50 && p90 < 50.0, "{p50} {p90}");
        // The baseline estimates heading, so it has a heading error beside the course error, and it
        // was handed the true initial velocity (the default).
        for name in [
            "course_error_deg.p90",
            "heading_error_deg.p90",
            "given.initial_velocity",
        ] {
            let value = metric(
                &engine,
                "simulated",
                &format!("evaluate[domain={domain}]"),
                name,
            )
            .await;
            assert!(value.is_finite(), "{name}: {value}");
        }
        assert_eq!(
            metric(
                &engine,
                "simulated",
                &format!("evaluate[domain={domain}]"),
                "given.initial_velocity",
            )
            .await,
            1.0
        );
    }
    let matrices = shift_matrices(&engine, "simulated", "shift").await;
    for quantity in QUANTITIES {
        let distances = &matrices[quantity];
        assert_eq!(distances.len(), 4, "{quantity}");
        assert_eq!((distances[0], distances[3]), (0.0, 0.0), "{quantity}");
        assert!(
            distances[1] > 0.0 && (distances[1] - distances[2]).abs() < 1e-12,
            "{quantity}: {distances:?}"
        );
        assert_eq!(
            metric(&engine, "simulated", "shift", &format!("w1.{quantity}.0_7")).await,
            distances[1]
        );
    }
}

const QUANTITIES: [&str; 4] = [
    "acc_norm",
    "horizontal_specific_force",
    "imu_difference",
    "radial_difference",
];

/// The `wasserstein` output of a `domain-shift` node: per quantity, the distances row by row.
async fn shift_matrices(
    engine: &xslider_pipeline::Engine,
    experiment: &str,
    node: &str,
) -> std::collections::BTreeMap<String, Vec<f64>> {
    let (outputs, _) = xslider_tests::done_node(&engine.registry, experiment, node).await;
    let matrix = outputs.iter().find(|o| o.name == "wasserstein").unwrap();
    let (_, batches) =
        xslider_store::table::read_parquet(&engine.store.object_path(&matrix.hash)).unwrap();
    let mut out = std::collections::BTreeMap::<String, Vec<f64>>::new();
    for batch in &batches {
        let quantity = batch
            .column_by_name("quantity")
            .unwrap()
            .as_any()
            .downcast_ref::<arrow_array::StringArray>()
            .unwrap();
        let distance = batch
            .column_by_name("distance_ms2")
            .unwrap()
            .as_any()
            .downcast_ref::<arrow_array::Float64Array>()
            .unwrap();
        for row in 0..batch.num_rows() {
            out.entry(quantity.value(row).to_owned())
                .or_default()
                .push(distance.value(row));
        }
    }
    out
}

#[tokio::test]
async fn domain_shift_has_a_day_control_and_a_signed_turning_force() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("shift.yaml");
    std::fs::write(
        &file,
        "experiment: shift\nstages:\n  simulate:\n    kind: simulate\n    params: { duration_s: 60 }\n    sweep: { domain: [0, 7], repetition: [0, 1] }\n  ingest:\n    kind: ingest\n    inputs: { recording: simulate }\n  sync:\n    kind: sync\n    inputs: { streams: ingest }\n  shift:\n    kind: domain-shift\n    inputs:\n      synced: { from: sync, gather: [domain, repetition] }\n    params: { quantities: [horizontal_specific_force] }\n",
    )
    .unwrap();
    let (engine, summary) = run_real(&file, &dir.path().join("store")).await;
    assert_eq!(summary.exit_code(), 0, "{:?}", summary.failed);
    // The matrix compares each domain's first day; the other day is its control.
    assert_eq!(
        shift_matrices(&engine, "shift", "shift").await["horizontal_specific_force"].len(),
        4
    );
    let cross = metric(
        &engine,
        "shift",
        "shift",
        "w1.horizontal_specific_force.0_7",
    )
    .await;
    let days = [
        metric(
            &engine,
            "shift",
            "shift",
            "w1.horizontal_specific_force.day.0_1",
        )
        .await,
        metric(
            &engine,
            "shift",
            "shift",
            "w1.horizontal_specific_force.day.7_1",
        )
        .await,
    ];
    assert!(days.iter().all(|w| w.is_finite() && *w > 0.0), "{days:?}");
    assert_eq!(
        metric(
            &engine,
            "shift",
            "shift",
            "w1.horizontal_specific_force.day_max"
        )
        .await,
        days[0].max(days[1])
    );
    assert!(cross.is_finite() && cross > 0.0);
    // Domains 0 and 7 sit on either side of the turning centre: the body-x force while turning
    // (less its mean while not turning) falls with the offset along body x, at the rigid
    // body's slope -(E[omega^2 | turning] - E[omega^2 | not]) up to the
    // sessions' own errors (a mirror, not a twin).
    let (f0, f7) = (
        metric(&engine, "shift", "shift", "turning_body_x_mps2.0").await,
        metric(&engine, "shift", "shift", "turning_body_x_mps2.7").await,
    );
    let (measured, rigid) = (
        metric(&engine, "shift", "shift", "turning_body_x.slope_per_m").await,
        metric(
            &engine,
            "shift",
            "shift",
            "turning_body_x.rigid_slope_per_m",
        )
        .await,
    );
    assert!(
        rigid < 0.0 && f0.is_finite() && f7.is_finite(),
        "{rigid} {f0} {f7}"
    );
    assert!(
        measured < 0.0 && (0.5..2.0).contains(&(measured / rigid)),
        "slope {measured} against the rigid body's {rigid}"
    );
}

#[tokio::test]
async fn domain_shift_reports_every_quantity_and_how_it_grows_deterministically() {
    let mut runs = Vec::new();
    for _ in 0..2 {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("shift.yaml");
        std::fs::write(
            &file,
            "experiment: shift\nstages:\n  simulate:\n    kind: simulate\n    params: { duration_s: 30 }\n    sweep: { domain: [0, 3, 7] }\n  ingest:\n    kind: ingest\n    inputs: { recording: simulate }\n  sync:\n    kind: sync\n    inputs: { streams: ingest }\n  shift:\n    kind: domain-shift\n    inputs:\n      synced: { from: sync, gather: [domain] }\n    params: { quantities: [acc_norm, horizontal_specific_force, imu_difference, radial_difference] }\n",
        )
        .unwrap();
        let (engine, summary) = run_real(&file, &dir.path().join("store")).await;
        assert_eq!(summary.exit_code(), 0, "{:?}", summary.failed);
        let (outputs, metrics) = xslider_tests::done_node(&engine.registry, "shift", "shift").await;
        let matrices = shift_matrices(&engine, "shift", "shift").await;
        for quantity in QUANTITIES {
            let w = &matrices[quantity];
            assert_eq!(w.len(), 9, "{quantity}");
            for i in 0..3 {
                assert_eq!(w[i * 3 + i], 0.0, "{quantity}: the diagonal");
                for j in 0..3 {
                    assert_eq!(w[i * 3 + j], w[j * 3 + i], "{quantity}: symmetric");
                }
            }
            for growth in ["spearman_index", "spearman_centre_distance"] {
                let rho = metric(
                    &engine,
                    "shift",
                    "shift",
                    &format!("w1.{quantity}.{growth}"),
                )
                .await;
                assert!((-1.0..=1.0).contains(&rho), "{quantity} {growth}: {rho}");
            }
        }
        for quantity in ["imu_difference", "radial_difference"] {
            let name = format!("w1.{quantity}.spearman_baseline");
            assert!(metrics.iter().any(|(n, _)| *n == name), "{name}");
        }
        // IMU2 sits on the slider at its offset from the centre, 2 cm right of the slider's axis.
        for domain in [0, 3, 7] {
            let slider_offset_m =
                xslider_sim::offset_from_centre_cm(domain, xslider_sim::DEFAULT_CENTRE_SLIDER_CM)
                    / 100.0;
            let d = metric(
                &engine,
                "shift",
                "shift",
                &format!("centre_distance_m.{domain}"),
            )
            .await;
            assert!(
                (d - f64::hypot(slider_offset_m, 0.02)).abs() < 1e-12,
                "{domain}: {d}"
            );
        }
        let hashes: Vec<_> = outputs.into_iter().map(|o| (o.name, o.hash)).collect();
        runs.push((hashes, metrics));
    }
    assert_eq!(runs[0].0, runs[1].0, "byte-identical in a fresh store");
    assert_eq!(runs[0].1, runs[1].1, "the same metrics");
}

#[tokio::test]
async fn the_data_path_is_deterministic_across_stores() {
    let mut hashes = Vec::new();
    for _ in 0..2 {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("sim.yaml");
        std::fs::write(
            &file,
            "experiment: determinism\nstages:\n  simulate:\n    kind: simulate\n    params: { duration_s: 40, domain: 4 }\n  ingest:\n    kind: ingest\n    inputs: { recording: simulate }\n  sync:\n    kind: sync\n    inputs: { streams: ingest }\n  labels:\n    kind: label-translation\n    inputs: { synced: sync }\n  segments:\n    kind: segmentation\n    inputs: { synced: sync, labels: labels }\n    params: { sequence_s: 5, block_sequences: 1 }\n",
        )
        .unwrap();
        let (engine, summary) = run_real(&file, &dir.path().join("store")).await;
        assert_eq!(summary.exit_code(), 0, "{:?}", summary.failed);
        let mut run = Vec::new();
        for node in ["simulate", "ingest", "sync", "labels", "segments"] {
            let (outputs, _) =
                xslider_tests::done_node(&engine.registry, "determinism", node).await;
            run.extend(outputs.into_iter().map(|o| (node, o.name, o.hash)));
        }
        hashes.push(run);
    }
    assert_eq!(hashes[0].len(), 2 + 7 + 3 + 1 + 5);
    assert_eq!(
        hashes[0], hashes[1],
        "every artifact is byte-identical in a fresh store"
    );
}

const LEARN_EXPERIMENT: &str = r#"experiment: learn
stages:
  simulate:
    kind: simulate
    params: { duration_s: 100 }
    sweep: { domain: [0, 7] }
  ingest:
    kind: ingest
    inputs: { recording: simulate }
  sync:
    kind: sync
    inputs: { streams: ingest }
  labels:
    kind: label-translation
    inputs: { synced: sync }
  segments:
    kind: segmentation
    inputs: { synced: sync, labels: labels }
    params: { sequence_s: 4, block_sequences: 1 }
  tracker:
    kind: train-tracker
    inputs:
      segments: { from: segments, gather: [domain] }
    params: { conv_channels: 8, lstm_hidden: 16, latent: 8, regressor_hidden: 8, epochs: 3, batch_size: 8 }
    sweep: { head: [cartesian, polar] }
  predict:
    kind: predict
    inputs: { model: tracker, segments: segments }
  evaluate:
    kind: evaluate
    inputs: { predictions: predict, segments: segments }
  ronin:
    kind: train-ronin
    inputs:
      segments: { from: segments, gather: [domain] }
    params: { lstm_layers: 1, lstm_hidden: 8, epochs: 2, batch_size: 8 }
  predict-ronin:
    kind: predict
    inputs: { model: ronin, segments: segments }
  evaluate-ronin:
    kind: evaluate
    inputs: { predictions: predict-ronin, segments: segments }
  per-domain:
    kind: train-tracker
    inputs: { segments: segments }
    params: { conv_channels: 4, lstm_hidden: 4, latent: 4, regressor_hidden: 4, epochs: 1 }
  cross:
    kind: predict
    inputs:
      model: { from: per-domain, rename: { domain: source } }
      segments: segments
"#;

#[tokio::test]
async fn trackers_and_ronin_train_predict_and_evaluate_on_simulated_sessions() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("learn.yaml");
    std::fs::write(&file, LEARN_EXPERIMENT).unwrap();
    let (engine, summary) = run_real(&file, &dir.path().join("store")).await;
    assert_eq!(summary.exit_code(), 0, "{:?}", summary.failed);

    for head in ["cartesian", "polar"] {
        let node = format!("tracker[head={head}]");
        assert_eq!(metric(&engine, "learn", &node, "epochs_run").await, 3.0);
        let (outputs, _) = xslider_tests::done_node(&engine.registry, "learn", &node).await;
        let model = outputs.iter().find(|o| o.name == "model").unwrap();
        let (card, _, params) = xslider_stages::learn::load_model(
            &engine.store.object_path(&model.hash),
            &xslider_models::Device::flex(),
        )
        .unwrap();
        assert_eq!(card.training.epochs_run, 3);
        assert!(params.index("lstm.weight_hh_l1").is_some());
        assert_eq!(card.normalisation.channels.len(), 9);
        for domain in [0, 7] {
            let at = format!("evaluate[domain={domain},head={head}]");
            let test = test_sequences(&engine, domain).await;
            assert_eq!(metric(&engine, "learn", &at, "sequences").await, test);
            let p90 = metric(&engine, "learn", &at, "final_distance_m.p90").await;
            assert!(p90.is_finite() && p90 >= 0.0, "{p90}");
            // Every method has a course error; no tracker estimates the robot's heading.
            assert!(engine_has_metric(&engine, "learn", &at, "course_error_deg.p90").await);
            assert!(!engine_has_metric(&engine, "learn", &at, "heading_error_deg.p90").await);
            for (given, value) in [("position", 1.0), ("heading", 1.0), ("velocity", 0.0)] {
                let name = format!("given.initial_{given}");
                assert_eq!(metric(&engine, "learn", &at, &name).await, value, "{name}");
            }
        }
    }
    // Per-epoch figures reach the registry as series.
    let (_, record) = engine
        .registry
        .node(Some("learn"), "tracker[head=cartesian]")
        .await
        .unwrap()
        .remove(0);
    let (_, _, _, series) = engine
        .registry
        .done_execution(&record.current_key.unwrap())
        .await
        .unwrap()
        .unwrap();
    let losses: Vec<_> = series
        .iter()
        .filter(|s| s.name == "validation_loss")
        .collect();
    assert_eq!(losses.len(), 3);
    for domain in [0, 7] {
        let at = format!("evaluate-ronin[domain={domain}]");
        assert!(metric(&engine, "learn", &at, "final_distance_m.p90")
            .await
            .is_finite());
        // RoNIN navigates by the fused heading, which is its heading estimate.
        assert!(metric(&engine, "learn", &at, "heading_error_deg.p90")
            .await
            .is_finite());
    }
    // `rename` crosses per-domain models with every domain's test split: 2 x 2 predictions.
    for source in [0, 7] {
        for domain in [0, 7] {
            let node = format!("cross[domain={domain},source={source}]");
            let test = test_sequences(&engine, domain).await;
            assert_eq!(metric(&engine, "learn", &node, "sequences").await, test);
        }
    }
}

async fn test_sequences(engine: &xslider_pipeline::Engine, domain: i32) -> f64 {
    metric(
        engine,
        "learn",
        &format!("segments[domain={domain}]"),
        "test_sequences",
    )
    .await
}

async fn engine_has_metric(
    engine: &xslider_pipeline::Engine,
    experiment: &str,
    node: &str,
    name: &str,
) -> bool {
    let (_, metrics) = xslider_tests::done_node(&engine.registry, experiment, node).await;
    metrics.iter().any(|(n, _)| n == name)
}

/// The `simulate` stage's position-effect parameters reach the session's spec, which the
/// manifest's generator records: every effect is on by default and each parameter turns its
/// own off.
#[tokio::test]
async fn the_simulate_stages_position_effect_parameters_reach_the_session() {
    let switches = [
        "lever_arm",
        "stepper_field",
        "holding_current",
        "rail_tilt",
        "carriage_play",
        "frame_vibration",
        "motor_heat",
    ];
    let off: Vec<String> = switches.iter().map(|s| format!("{s}: false")).collect();
    for (params, expected) in [("", true), (off.join(", ").as_str(), false)] {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("sim.yaml");
        let magnet = if expected { "shaft_phase" } else { "fixed" };
        std::fs::write(
            &file,
            format!("experiment: effects\nstages:\n  simulate:\n    kind: simulate\n    params: {{ duration_s: 2, domain: 5, stepper_magnet: {magnet}, {params} }}\n"),
        )
        .unwrap();
        let (engine, summary) = run_real(&file, &dir.path().join("store")).await;
        assert_eq!(summary.exit_code(), 0, "{:?}", summary.failed);
        let (outputs, _) = xslider_tests::done_node(&engine.registry, "effects", "simulate").await;
        let manifest = outputs.iter().find(|o| o.name == "manifest").unwrap();
        let text = std::fs::read(engine.store.object_path(&manifest.hash)).unwrap();
        let generator = &serde_json::from_slice::<serde_json::Value>(&text).unwrap()["generator"];
        for switch in switches.iter().filter(|s| **s != "holding_current") {
            assert_eq!(generator[switch], expected, "{switch}");
        }
        let holding = if expected { "energised" } else { "off" };
        assert_eq!(generator["holding_current"], holding);
        assert_eq!(generator["stepper_magnet"], magnet);
    }
}
