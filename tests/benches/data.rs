//! The data path's benchmark (run by hand: `cargo bench -p xslider-tests --bench data`), as
//! JSON: simulating one paper-scale session (6.75 h), then ingest (raw JSON lines to typed
//! Parquet streams) and sync (resampling onto 70 Hz) of that session, and the same ingest and
//! sync done by Python polars + numpy (`benches/python/ingest_sync.py`) on the same file and
//! machine, as a ratio. `XSLIDER_BENCH_SECONDS` shortens the session.

use std::process::Command;
use std::time::Instant;

use xslider_sim::{simulate_session, Scale, SessionSpec};
use xslider_stages::{ingest_session, synchronise};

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
    let synced = synchronise(
        &imus,
        &fusions,
        &ingested.slam,
        ingested.manifest.slam_anchor,
        70.0,
        0.1,
        0.5,
    )
    .unwrap();
    xslider_store::table::write_parquet(
        &out.join("synced.parquet"),
        synced.batch.schema(),
        std::slice::from_ref(&synced.batch),
    )
    .unwrap();
    let sync_s = started.elapsed().as_secs_f64();
    results.insert("messages".into(), ingested.report.lines.into());
    results.insert("ingest_s".into(), ingest_s.into());
    results.insert("sync_s".into(), sync_s.into());
    results.insert("grid_samples".into(), synced.report.samples.into());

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
            results.insert("polars_ingest_s".into(), pi.into());
            results.insert("polars_sync_s".into(), ps.into());
            results.insert("speedup_ingest".into(), (pi / ingest_s).into());
            results.insert("speedup_sync".into(), (ps / sync_s).into());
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
