//! The data path's benchmark (run by hand: `cargo bench --workspace --locked --bench data`), as
//! JSON: simulating one paper-scale session (6.75 h), then ingest (raw JSON lines to typed
//! Parquet streams), sync (resampling onto 70 Hz) and label translation of that session, and the
//! same work done by Python polars + numpy (`benches/python/ingest_sync.py`, which goes on to
//! the segmentation) on the same file and machine, as ratios. `XSLIDER_BENCH_SECONDS` shortens
//! the session.

use std::process::Command;
use std::time::Instant;

use xslider_sim::{simulate_session, Scale, SessionSpec};
use xslider_stages::{ingest_session, synchronise_to_file, translate_labels};

fn main() {
    let duration_s = std::env::var("XSLIDER_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(Scale::Paper.session_duration_s());
    let dir = tempfile::tempdir().unwrap();
    let mut results = serde_json::Map::new();
    let started = Instant::now();
    let summary =
        simulate_session(&SessionSpec::with_duration(3, duration_s, 0), dir.path()).unwrap();
    results.insert("session_s".into(), duration_s.into());
    results.insert("simulate_s".into(), started.elapsed().as_secs_f64().into());
    results.insert(
        "session_bytes".into(),
        std::fs::metadata(&summary.session_path)
            .unwrap()
            .len()
            .into(),
    );

    // Decompression and JSON parsing alone, to see what the rest of ingest costs.
    let started = Instant::now();
    let mut lines = 0u64;
    xslider_recording::read_session(&summary.session_path, |_, _| lines += 1).unwrap();
    results.insert(
        "parse_only_s".into(),
        started.elapsed().as_secs_f64().into(),
    );

    let started = Instant::now();
    let required: Vec<String> = vec!["imu1".into(), "imu2".into(), "slam".into()];
    let ingested = ingest_session(
        &summary.session_path,
        &summary.manifest_path,
        &required,
        0.1,
        10.0,
    )
    .unwrap();
    let out = dir.path().join("rust");
    std::fs::create_dir(&out).unwrap();
    for (name, stream) in [
        ("imu1", &ingested.imu[0]),
        ("imu2", &ingested.imu[1]),
        ("fusion1", &ingested.fusion[0]),
        ("fusion2", &ingested.fusion[1]),
        ("slam", &ingested.slam),
    ] {
        stream.write(&out.join(format!("{name}.parquet"))).unwrap();
    }
    let ingest_s = started.elapsed().as_secs_f64();
    let started = Instant::now();
    let imus = [("imu1", &ingested.imu[0]), ("imu2", &ingested.imu[1])];
    let fusions = [
        ("fusion1", &ingested.fusion[0]),
        ("fusion2", &ingested.fusion[1]),
    ];
    // What the stage does: the table written in pieces as it is resampled.
    let synced_path = out.join("synced.parquet");
    let sync_report = synchronise_to_file(
        &synced_path,
        &imus,
        &fusions,
        &ingested.slam,
        ingested.manifest.slam_anchor,
        70.0,
        0.1,
        0.5,
    )
    .unwrap();
    let sync_s = started.elapsed().as_secs_f64();

    // Label translation as its stage does it: the pose columns read back, the labels written.
    let started = Instant::now();
    let (schema, batches) = xslider_store::table::read_parquet_columns(
        &synced_path,
        &["t_ns", "valid", "slam_x_m", "slam_y_m", "slam_heading_rad"],
    )
    .unwrap();
    let pose = arrow_select::concat::concat_batches(&schema, &batches).unwrap();
    let labels = translate_labels(&pose, &ingested.manifest).unwrap();
    xslider_store::table::write_parquet(
        &out.join("labels.parquet"),
        labels.schema(),
        std::slice::from_ref(&labels),
    )
    .unwrap();
    let label_s = started.elapsed().as_secs_f64();
    results.insert("messages".into(), ingested.report.lines.into());
    results.insert("ingest_s".into(), ingest_s.into());
    results.insert("sync_s".into(), sync_s.into());
    results.insert("label_s".into(), label_s.into());
    results.insert("grid_samples".into(), sync_report.samples.into());

    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/python/ingest_sync.py");
    let py_out = dir.path().join("python");
    std::fs::create_dir(&py_out).unwrap();
    match Command::new("python3")
        .arg(script)
        .arg(&summary.session_path)
        .arg(&py_out)
        .output()
    {
        Ok(output) if output.status.success() => {
            let python: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
            let (pi, ps) = (
                python["ingest_s"].as_f64().unwrap(),
                python["sync_s"].as_f64().unwrap(),
            );
            let (pl, pseg) = (
                python["label_s"].as_f64().unwrap(),
                python["segment_s"].as_f64().unwrap(),
            );
            results.insert("polars_ingest_s".into(), pi.into());
            results.insert("polars_sync_s".into(), ps.into());
            results.insert("numpy_label_s".into(), pl.into());
            results.insert("polars_segment_s".into(), pseg.into());
            results.insert("speedup_ingest".into(), (pi / ingest_s).into());
            results.insert("speedup_sync".into(), (ps / sync_s).into());
            results.insert("speedup_label".into(), (pl / label_s).into());
        }
        Ok(output) => {
            results.insert(
                "polars".into(),
                format!("failed: {}", String::from_utf8_lossy(&output.stderr)).into(),
            );
        }
        Err(e) => {
            results.insert("polars".into(), format!("not run: {e}").into());
        }
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::Value::Object(results)).unwrap()
    );
}
