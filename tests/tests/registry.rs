//! The registry on both back ends: every test makes its calls on SQLite and, where a server is
//! given (`XSLIDER_TEST_POSTGRES`; CI starts one and sets `XSLIDER_REQUIRE_POSTGRES`), on
//! PostgreSQL, and the two give the same answers.

use std::collections::BTreeMap;
use std::process::Command;
use std::time::Duration;

use serde_json::{json, Value};
use sqlx::Executor as _;
use xslider_store::registry::{
    Claim, ClaimRequest, ExecutionFilter, FinishedExecution, FinishedOutput, Lease, Liveness,
    NodeRecord, RegistryLocation, SeedGroupRecord, SeriesPoint,
};
use xslider_store::{hash_bytes, FileStamp, Registry};
use xslider_tests::{fresh_postgres_database, postgres_server};

const RUNNER: &str = env!("CARGO_BIN_EXE_xslider-test-runner");

struct Backend {
    name: &'static str,
    location: RegistryLocation,
    _dir: tempfile::TempDir,
}

/// SQLite always; PostgreSQL where a server is given.
async fn backends() -> Vec<Backend> {
    let dir = tempfile::tempdir().unwrap();
    let mut backends = vec![Backend {
        name: "sqlite",
        location: RegistryLocation::Sqlite(dir.path().join("registry.sqlite")),
        _dir: dir,
    }];
    if let Some(server) = postgres_server() {
        backends.push(Backend {
            name: "postgres",
            location: fresh_postgres_database(&server).await,
            _dir: tempfile::tempdir().unwrap(),
        });
    }
    backends
}

fn lease(runner: &str) -> Lease {
    Lease {
        host: "this-host".into(),
        pid: 7,
        runner_id: runner.into(),
    }
}

fn claim_request<'a>(id: i64, node: &'a str, key: &'a str, lease: &'a Lease) -> ClaimRequest<'a> {
    ClaimRequest {
        experiment_id: id,
        node_id: node,
        key,
        preimage_json: "{\"stage\": \"s\"}",
        lease,
        log_path: "logs/n.log",
        reason: "new",
    }
}

fn alive(_: u32) -> bool {
    true
}

const PATIENT: Liveness<'static> = Liveness {
    this_host: "this-host",
    stale_after_ms: 60_000,
    pid_alive: &alive,
};

/// Drops what differs between two faithful registries: row ids and wall-clock times.
fn without_ids_and_times(value: Value) -> Value {
    match value {
        Value::Object(map) => Value::Object(
            map.into_iter()
                .filter(|(k, _)| k != "id" && k != "execution_id" && !k.ends_with("_at_ms"))
                .map(|(k, v)| (k, without_ids_and_times(v)))
                .collect(),
        ),
        Value::Array(items) => Value::Array(items.into_iter().map(without_ids_and_times).collect()),
        other => other,
    }
}

/// Everything the registry answers about one experiment.
async fn everything(registry: &Registry, experiment_id: i64, key: &str) -> Value {
    let done = registry.done_execution(key).await.unwrap().map(|(row, outputs, metrics, series)| {
        json!({"row": row, "outputs": outputs, "metrics": metrics, "series": series})
    });
    let mut referenced: Vec<String> = registry
        .referenced_artifacts()
        .await
        .unwrap()
        .into_iter()
        .collect();
    referenced.sort();
    let mut file_hashes: Vec<(String, u64, i64, u64, String)> = registry
        .load_file_hashes()
        .await
        .unwrap()
        .into_iter()
        .map(|(p, s, h)| {
            (
                p.display().to_string(),
                s.size_bytes,
                s.mtime_ns,
                s.inode,
                h.to_string(),
            )
        })
        .collect();
    file_hashes.sort();
    let sorted = |map: std::collections::HashMap<String, (String, Option<String>)>| {
        map.into_iter().collect::<BTreeMap<_, _>>()
    };
    let failed = ExecutionFilter {
        state: Some("failed".into()),
        ..ExecutionFilter::default()
    };
    without_ids_and_times(json!({
        "experiments": registry.experiments().await.unwrap(),
        "progress": registry.progress().await.unwrap(),
        "seed_groups": registry.seed_group_progress(experiment_id).await.unwrap(),
        "metrics": registry.current_metrics(experiment_id).await.unwrap(),
        "outputs": registry.stage_outputs(experiment_id, "train", "model").await.unwrap(),
        "not_done": registry.nodes_not_done(experiment_id).await.unwrap(),
        "series": registry.stage_series(experiment_id, "train").await.unwrap(),
        "running_series": registry.running_series(experiment_id).await.unwrap(),
        "executions": registry.executions(&ExecutionFilter::default()).await.unwrap(),
        "failed": registry.executions(&failed).await.unwrap(),
        "node": registry.node(None, "n0").await.unwrap(),
        "done": done,
        "cached": registry.done_outputs().await.unwrap().into_iter().collect::<BTreeMap<_, _>>(),
        "last_done": registry.last_done_preimages(experiment_id).await.unwrap().into_iter().collect::<BTreeMap<_, _>>(),
        "last_attempts": sorted(registry.last_attempts(experiment_id).await.unwrap()),
        "preimage": registry.preimage(key).await.unwrap(),
        "referenced": referenced,
        "file_hashes": file_hashes,
    }))
}

/// One small batch through every writing call: a node done, one failed, one still running, one
/// skipped, a second runner finding the done one cached; then garbage collection.
async fn batch(location: &RegistryLocation) -> (Value, Value) {
    let registry = Registry::open_at(location).await.unwrap();
    let node = |i: usize, group: &str, seed: i64| NodeRecord {
        node_id: format!("n{i}"),
        stage: "train".into(),
        kind: "train-tracker".into(),
        axes_json: format!("{{\"domain\": {i}}}"),
        seed,
        group_id: group.into(),
        params_json: "{\"epochs\": 3}".into(),
        current_key: None,
    };
    let nodes = vec![
        node(0, "g0", 0),
        node(1, "g0", 1),
        node(2, "g1", 0),
        node(3, "g2", 0),
    ];
    let groups: Vec<SeedGroupRecord> = [("g0", 2), ("g1", 1), ("g2", 1)]
        .into_iter()
        .map(|(g, n)| SeedGroupRecord {
            group_id: g.into(),
            stage: "train".into(),
            axes_json: "{}".into(),
            n_seeds: n,
        })
        .collect();
    let id = registry
        .record_plan("exp", "exp.yaml", "spec", &["a=1".into()], &nodes, &groups)
        .await
        .unwrap();
    let keys = ["k0", "k1", "k2", "k3"];
    for (n, key) in nodes.iter().zip(keys) {
        registry.set_current_key(id, &n.node_id, key).await.unwrap();
    }
    let runner = lease("runner-a");
    let ids: Vec<String> = nodes.iter().map(|n| n.node_id.clone()).collect();
    registry.enqueue(id, &ids, &runner).await.unwrap();

    let Claim::Claimed {
        execution_id: e0, ..
    } = registry
        .claim(&claim_request(id, "n0", "k0", &runner), &PATIENT)
        .await
        .unwrap()
    else {
        panic!("n0 is claimable")
    };
    let model = hash_bytes(b"model");
    let point = |name: &str, step, value| SeriesPoint {
        name: name.into(),
        step,
        value,
    };
    registry
        .finish(
            e0,
            &FinishedExecution {
                outputs: vec![FinishedOutput {
                    name: "model".into(),
                    hash: model.clone(),
                    size_bytes: 5,
                    format: "bin".into(),
                }],
                metrics: vec![("loss".into(), 0.5), ("ate_m".into(), 1.25)],
                series: vec![point("train_loss", 0, 1.0), point("train_loss", 1, 0.25)],
                wall_ms: 1500,
                peak_rss_bytes: 3 << 20,
            },
        )
        .await
        .unwrap();
    let Claim::Claimed {
        execution_id: e1, ..
    } = registry
        .claim(&claim_request(id, "n1", "k1", &runner), &PATIENT)
        .await
        .unwrap()
    else {
        panic!("n1 is claimable")
    };
    registry
        .record_series(e1, &[point("train_loss", 0, 2.0)])
        .await
        .unwrap();
    registry
        .end_unsuccessfully(e1, "failed", "diverged: loss is NaN", 20)
        .await
        .unwrap();
    let Claim::Claimed {
        execution_id: e2, ..
    } = registry
        .claim(&claim_request(id, "n2", "k2", &runner), &PATIENT)
        .await
        .unwrap()
    else {
        panic!("n2 is claimable")
    };
    registry
        .record_series(
            e2,
            &[point("train_loss", 0, 3.0), point("train_loss", 1, 1.5)],
        )
        .await
        .unwrap();
    // Recording a point again replaces it.
    registry
        .record_series(e2, &[point("train_loss", 1, 1.75)])
        .await
        .unwrap();
    registry
        .end_queued("runner-a", &["n3".into()], "skipped", "upstream n1 failed")
        .await
        .unwrap();
    let stamp = FileStamp {
        size_bytes: 10,
        mtime_ns: 1_700_000_000_123_456_789,
        inode: 42,
    };
    registry
        .save_file_hashes(&[("data/a.bin".into(), stamp, hash_bytes(b"a"))])
        .await
        .unwrap();
    let newer = FileStamp {
        size_bytes: 11,
        ..stamp
    };
    registry
        .save_file_hashes(&[("data/a.bin".into(), newer, hash_bytes(b"a2"))])
        .await
        .unwrap();

    // A second runner, with its own connections, finds n0's key done and n2's held.
    let other = Registry::open_at(location).await.unwrap();
    let runner_b = lease("runner-b");
    match other
        .claim(&claim_request(id, "n0", "k0", &runner_b), &PATIENT)
        .await
        .unwrap()
    {
        Claim::AlreadyDone { outputs, .. } => assert_eq!(outputs[0].hash, model),
        claim => panic!("k0 is done, not {claim:?}"),
    }
    match other
        .claim(&claim_request(id, "n2", "k2", &runner_b), &PATIENT)
        .await
        .unwrap()
    {
        Claim::HeldBy(held) => assert_eq!(held.lease, runner),
        claim => panic!("k2 is held by runner-a, not {claim:?}"),
    }
    let before = everything(&other, id, "k0").await;

    registry
        .forget_artifacts(&[model.to_string()])
        .await
        .unwrap();
    registry
        .invalidate_key("k2", "not done: nothing to invalidate")
        .await
        .unwrap();
    let after = everything(&registry, id, "k0").await;
    registry.close().await;
    other.close().await;
    (before, after)
}

#[tokio::test]
async fn one_batch_reads_back_the_same_on_both_back_ends() {
    let mut answers = Vec::new();
    for backend in backends().await {
        answers.push((backend.name, batch(&backend.location).await));
    }
    let (_, (before, after)) = &answers[0];
    // What the batch did, on SQLite.
    let progress = &before["progress"][0];
    assert_eq!(
        (
            &progress["n_nodes"],
            &progress["n_done"],
            &progress["n_running"],
            &progress["n_failed"]
        ),
        (&json!(4), &json!(1), &json!(1), &json!(1)),
        "{progress}"
    );
    let metrics: Vec<(String, f64)> = before["metrics"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            (
                m["name"].as_str().unwrap().to_owned(),
                m["value"].as_f64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        metrics,
        [
            ("ate_m".into(), 1.25),
            ("loss".into(), 0.5),
            ("run.peak_rss_mib".into(), 3.0),
            ("run.wall_time_s".into(), 1.5)
        ]
    );
    let running: Vec<f64> = before["running_series"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["value"].as_f64().unwrap())
        .collect();
    assert_eq!(running, [1.75], "the newest point of n2, as recorded last");
    assert_eq!(
        before["file_hashes"][0][1],
        json!(11),
        "a stamp is replaced, not added"
    );
    assert_eq!(before["failed"][0]["error"], json!("diverged: loss is NaN"));
    assert_eq!(before["referenced"].as_array().unwrap().len(), 1);
    assert_eq!(
        after["referenced"].as_array().unwrap().len(),
        0,
        "gc forgets the model"
    );
    assert_eq!(after["done"], Value::Null, "k0 is no longer a cache entry");
    assert_eq!(after["progress"][0]["n_done"], json!(0));
    // And the same on every other back end.
    for (name, (other_before, other_after)) in &answers[1..] {
        assert_eq!(other_before, before, "{name} before gc");
        assert_eq!(other_after, after, "{name} after gc");
    }
}

#[tokio::test]
async fn a_dead_runners_lease_is_reclaimed_after_its_heartbeat_goes_stale() {
    for backend in backends().await {
        let registry = Registry::open_at(&backend.location).await.unwrap();
        let id = registry
            .record_plan("e", "e.yaml", "h", &[], &[], &[])
            .await
            .unwrap();
        let far = Lease {
            host: "other-host".into(),
            pid: 1,
            runner_id: "far".into(),
        };
        let near = lease("near");
        assert!(matches!(
            registry
                .claim(&claim_request(id, "n", "k", &far), &PATIENT)
                .await
                .unwrap(),
            Claim::Claimed {
                reclaimed: None,
                ..
            }
        ));
        match registry
            .claim(&claim_request(id, "n", "k", &near), &PATIENT)
            .await
            .unwrap()
        {
            Claim::HeldBy(held) => assert_eq!(held.lease, far),
            other => panic!(
                "{}: expected the lease to be held, got {other:?}",
                backend.name
            ),
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
        let impatient = Liveness {
            stale_after_ms: 10,
            ..PATIENT
        };
        match registry
            .claim(&claim_request(id, "n", "k", &near), &impatient)
            .await
            .unwrap()
        {
            Claim::Claimed {
                reclaimed: Some(held),
                ..
            } => assert_eq!(held.lease, far),
            other => panic!(
                "{}: expected a reclaimed lease, got {other:?}",
                backend.name
            ),
        }
        let states: Vec<String> = registry
            .executions(&ExecutionFilter::default())
            .await
            .unwrap()
            .into_iter()
            .map(|e| e.state)
            .collect();
        assert_eq!(states, vec!["running", "abandoned"], "{}", backend.name);
        registry.close().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn four_runners_claiming_the_same_keys_execute_each_once() {
    const KEYS: usize = 300;
    for backend in backends().await {
        let first = Registry::open_at(&backend.location).await.unwrap();
        let id = first
            .record_plan("race", "race.yaml", "h", &[], &[], &[])
            .await
            .unwrap();
        first.close().await;
        let mut runners = Vec::new();
        for r in 0..4usize {
            let location = backend.location.clone();
            runners.push(tokio::spawn(async move {
                let registry = Registry::open_at(&location).await.unwrap();
                let lease = lease(&format!("runner-{r}"));
                let mut claimed = Vec::new();
                // Each runner walks the keys from its own starting point.
                for i in 0..KEYS {
                    let key = format!("k{}", (i + r * KEYS / 4) % KEYS);
                    let request = claim_request(id, &key, &key, &lease);
                    if let Claim::Claimed { execution_id, .. } =
                        registry.claim(&request, &PATIENT).await.unwrap()
                    {
                        let finished = FinishedExecution {
                            metrics: vec![("runner".into(), r as f64)],
                            ..FinishedExecution::default()
                        };
                        registry.finish(execution_id, &finished).await.unwrap();
                        claimed.push(key);
                    }
                }
                registry.close().await;
                claimed
            }));
        }
        let mut claims: BTreeMap<String, usize> = BTreeMap::new();
        for runner in runners {
            for key in runner.await.unwrap() {
                *claims.entry(key).or_default() += 1;
            }
        }
        assert_eq!(claims.len(), KEYS, "{}: every key ran", backend.name);
        assert!(
            claims.values().all(|&n| n == 1),
            "{}: a key ran twice",
            backend.name
        );
        let registry = Registry::open_at(&backend.location).await.unwrap();
        let done = ExecutionFilter {
            state: Some("done".into()),
            ..ExecutionFilter::default()
        };
        assert_eq!(
            registry.executions(&done).await.unwrap().len(),
            KEYS,
            "{}",
            backend.name
        );
        registry.close().await;
    }
}

/// Columns of every table, with type class and nullability, as each back end describes them.
async fn schema(location: &RegistryLocation) -> BTreeMap<String, Vec<(String, bool)>> {
    use sqlx::Row as _;
    let registry = Registry::open_at(location).await.unwrap();
    registry.close().await;
    let url = match location {
        RegistryLocation::Sqlite(path) => format!("sqlite://{}", path.display()),
        RegistryLocation::Postgres(url) => url.to_string(),
    };
    let mut connection = <sqlx::AnyConnection as sqlx::Connection>::connect(&url)
        .await
        .unwrap();
    let sql = match location {
        RegistryLocation::Sqlite(_) => {
            "SELECT m.name, p.name, p.\"notnull\" + p.pk FROM sqlite_master m, pragma_table_info(m.name) p
             WHERE m.type = 'table' ORDER BY m.name, p.cid"
        }
        RegistryLocation::Postgres(_) => {
            "SELECT table_name::TEXT, column_name::TEXT, CASE WHEN is_nullable = 'NO' THEN 1 ELSE 0 END
             FROM information_schema.columns WHERE table_schema = 'public' AND table_name <> 'schema_version'
             ORDER BY table_name, ordinal_position"
        }
    };
    let mut tables: BTreeMap<String, Vec<(String, bool)>> = BTreeMap::new();
    for row in connection.fetch_all(sql).await.unwrap() {
        let not_null: i64 = row.get::<i64, _>(2);
        tables
            .entry(row.get(0))
            .or_default()
            .push((row.get(1), not_null > 0));
    }
    tables
}

#[tokio::test]
async fn both_back_ends_hold_the_same_schema() {
    let mut schemas = Vec::new();
    for backend in backends().await {
        schemas.push((backend.name, schema(&backend.location).await));
    }
    let (_, sqlite) = &schemas[0];
    assert_eq!(sqlite.len(), 11, "{:?}", sqlite.keys());
    assert!(sqlite["executions"].contains(&("reason".into(), false)));
    for (name, other) in &schemas[1..] {
        assert_eq!(other, sqlite, "{name}");
    }
}

#[tokio::test]
async fn a_registry_of_a_newer_schema_is_refused_on_both_back_ends() {
    for backend in backends().await {
        Registry::open_at(&backend.location)
            .await
            .unwrap()
            .close()
            .await;
        let (url, bump) = match &backend.location {
            RegistryLocation::Sqlite(path) => (
                format!("sqlite://{}", path.display()),
                "PRAGMA user_version = 99",
            ),
            RegistryLocation::Postgres(url) => {
                (url.to_string(), "UPDATE schema_version SET version = 99")
            }
        };
        let mut connection = <sqlx::AnyConnection as sqlx::Connection>::connect(&url)
            .await
            .unwrap();
        connection.execute(bump).await.unwrap();
        let error = Registry::open_at(&backend.location)
            .await
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("schema version 99, newer than this xslider understands (4)"),
            "{}: {error}",
            backend.name
        );
    }
}

#[tokio::test]
async fn a_password_is_never_shown() {
    let location =
        RegistryLocation::parse("postgres://alice:s3cret-Pw@db.example:5432/xslider").unwrap();
    assert_eq!(
        location.to_string(),
        "postgres://alice:***@db.example:5432/xslider"
    );
    assert!(!format!("{location:?}").contains("s3cret"));
    // A location that does not parse is shown without its password too.
    let error = RegistryLocation::parse("postgres://alice:s3cret-Pw@/x")
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("alice:***@") && !error.contains("s3cret"),
        "{error}"
    );
    assert!(RegistryLocation::parse("mysql://a@b/c")
        .unwrap_err()
        .to_string()
        .contains("not a mysql:// URL"));
    assert_eq!(
        RegistryLocation::parse("sqlite:///tmp/r.sqlite").unwrap(),
        RegistryLocation::Sqlite("/tmp/r.sqlite".into())
    );
    let Some(server) = postgres_server() else {
        return;
    };
    // The server refuses a wrong password: the error says so, and shows neither password.
    let mut url = url::Url::parse(&server).unwrap();
    url.set_password(Some("wrong-Pw-123")).unwrap();
    let wrong = RegistryLocation::Postgres(url);
    let error = Registry::open_at(&wrong).await.unwrap_err().to_string();
    assert!(error.contains("password authentication failed"), "{error}");
    assert!(error.contains("xslider:***@"), "{error}");
    assert!(!error.contains("wrong-Pw-123"), "{error}");
    if let Ok(real) = std::env::var("PGPASSWORD") {
        assert!(!error.contains(&real), "{error}");
    }
}

const SLOW: &str = r#"
experiment: slow
stages:
  c:
    kind: emit
    params: { value: gamma, with_seed: true, sleep_ms: 150 }
    seeds: 12
  d:
    kind: concat
    inputs:
      parts: { from: c, gather: [seed] }
"#;

/// The test runner on `store`, with two workers and the registry at `location`.
fn spawn_runner(
    store: &std::path::Path,
    file: &std::path::Path,
    log: &std::path::Path,
    location: &RegistryLocation,
) -> std::process::Child {
    Command::new(RUNNER)
        .arg(store)
        .arg(file)
        .arg("2")
        .env("XSLIDER_TEST_EXEC_LOG", log)
        .env("XSLIDER_REGISTRY", location_url(location))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

fn execution_log(log: &std::path::Path) -> Vec<String> {
    let mut executed: Vec<String> = std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .map(str::to_owned)
        .collect();
    executed.sort();
    executed
}

#[test]
fn connections_dropped_mid_batch_are_replaced_or_fail_the_runner_clearly() {
    let Some(server) = postgres_server() else {
        return;
    };
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let location = runtime.block_on(fresh_postgres_database(&server));
    let RegistryLocation::Postgres(url) = &location else {
        unreachable!()
    };
    let database = url.path().trim_start_matches('/').to_owned();
    let dir = tempfile::tempdir().unwrap();
    let (store, log) = (dir.path().join("store"), dir.path().join("exec.log"));
    let file = dir.path().join("slow.yaml");
    std::fs::write(&file, SLOW).unwrap();
    let runner = spawn_runner(&store, &file, &log, &location);
    // The server ends every session of the batch's database, again and again, while it runs.
    let ended = runtime.block_on(async {
        let mut admin = <sqlx::AnyConnection as sqlx::Connection>::connect(&server)
            .await
            .unwrap();
        let mut ended = 0i64;
        for _ in 0..12 {
            tokio::time::sleep(Duration::from_millis(120)).await;
            let sql = format!(
                "SELECT COUNT(*) FROM (SELECT pg_terminate_backend(pid) FROM pg_stat_activity \
                 WHERE datname = '{database}' AND pid <> pg_backend_pid()) t"
            );
            let row = admin.fetch_one(sqlx::AssertSqlSafe(sql)).await.unwrap();
            ended += sqlx::Row::get::<i64, _>(&row, 0);
        }
        ended
    });
    assert!(ended > 0, "the test ended no session");
    let first = runner.wait_with_output().unwrap();
    let first_stderr = String::from_utf8_lossy(&first.stderr).into_owned();
    if !first.status.success() {
        // A session ended inside a statement fails the runner, naming the registry (without
        // its password) and what it was doing.
        assert!(
            first_stderr.contains("registry postgres://xslider@127.0.0.1"),
            "{first_stderr}"
        );
        assert!(first_stderr.contains(&database), "{first_stderr}");
    }
    if let Ok(password) = std::env::var("PGPASSWORD") {
        assert!(!first_stderr.contains(&password));
    }
    let first_executed = execution_log(&log);
    // A re-run reclaims what the failed runner held and completes the batch.
    let second = spawn_runner(&store, &file, &log, &location)
        .wait_with_output()
        .unwrap();
    assert!(
        second.status.success(),
        "{}",
        String::from_utf8_lossy(&second.stderr)
    );
    let registry = runtime.block_on(Registry::open_at(&location)).unwrap();
    let executions = runtime
        .block_on(registry.executions(&ExecutionFilter::default()))
        .unwrap();
    let mut done: Vec<&str> = executions
        .iter()
        .filter(|e| e.state == "done")
        .map(|e| e.node_id.as_str())
        .collect();
    done.sort();
    let n_done = done.len();
    done.dedup();
    assert_eq!(
        (n_done, done.len()),
        (13, 13),
        "each node done exactly once"
    );
    assert!(
        executions.iter().all(|e| e.state != "running"),
        "no execution left running"
    );
    // Only a node whose first execution was not recorded as done ran again.
    let mut executed = execution_log(&log);
    let total = executed.len();
    executed.dedup();
    assert_eq!(executed.len(), 13);
    let abandoned = executions.iter().filter(|e| e.state == "abandoned").count();
    assert!(
        total - 13 <= abandoned,
        "{total} executions, {abandoned} abandoned: {first_executed:?}"
    );
    runtime.block_on(registry.close());
}

#[test]
fn four_runner_processes_on_one_postgres_execute_each_node_once() {
    let Some(server) = postgres_server() else {
        return;
    };
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let location = runtime.block_on(async {
        let location = fresh_postgres_database(&server).await;
        Registry::open_at(&location).await.unwrap().close().await;
        location
    });
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let file = dir.path().join("slow.yaml");
    std::fs::write(&file, SLOW.replace("sleep_ms: 150", "sleep_ms: 100")).unwrap();
    let log = dir.path().join("exec.log");
    let runners: Vec<_> = (0..4)
        .map(|_| spawn_runner(&store, &file, &log, &location))
        .collect();
    let mut ran = 0;
    for runner in runners {
        let output = runner.wait_with_output().unwrap();
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        let summary: Value = serde_json::from_slice(&output.stdout).unwrap();
        ran += summary["ran"].as_u64().unwrap();
        let accounted = summary["ran"].as_u64().unwrap()
            + summary["done_elsewhere"].as_u64().unwrap()
            + summary["cached"].as_u64().unwrap();
        assert_eq!(accounted, 13, "{summary}");
    }
    let mut executed = execution_log(&log);
    let count = executed.len();
    executed.dedup();
    assert_eq!(
        (count, executed.len(), ran),
        (13, 13, 13),
        "each node once across 4 runners"
    );
}

/// The location as a runner process takes it: its URL (the password travels in PGPASSWORD).
fn location_url(location: &RegistryLocation) -> String {
    match location {
        RegistryLocation::Sqlite(path) => path.display().to_string(),
        RegistryLocation::Postgres(url) => url.to_string(),
    }
}
