//! Registry throughput on both back ends (run by hand:
//! `XSLIDER_TEST_POSTGRES=postgres://... cargo bench -p xslider-tests --bench registry`; without
//! a server, SQLite alone), printed as JSON: N trivial nodes planned, then claimed and recorded
//! (one output, one metric each) by R concurrent runners, each with its own connections and
//! walking every node from its own starting point, as runners that share a batch do. Every node
//! must be executed exactly once. `--nodes N` (10,000) and `--runners R` (4).

use std::collections::HashMap;
use std::time::Instant;

use serde_json::json;
use xslider_store::registry::{
    Claim, ClaimRequest, FinishedExecution, FinishedOutput, Lease, Liveness, NodeRecord,
    RegistryLocation,
};
use xslider_store::{hash_bytes, Registry};

fn alive(_: u32) -> bool {
    true
}

async fn measure(location: &RegistryLocation, nodes: usize, runners: usize) -> serde_json::Value {
    let registry = Registry::open_at(location).await.unwrap();
    let records: Vec<NodeRecord> = (0..nodes)
        .map(|i| NodeRecord {
            node_id: format!("n{i}"),
            stage: "emit".into(),
            kind: "emit".into(),
            axes_json: format!("{{\"salt\": {i}}}"),
            seed: 0,
            group_id: format!("g{i}"),
            params_json: "{}".into(),
            current_key: None,
        })
        .collect();
    let started = Instant::now();
    let id = registry
        .record_plan("bench", "bench.yaml", "h", &[], &records, &[])
        .await
        .unwrap();
    let plan_s = started.elapsed().as_secs_f64();
    registry.close().await;
    let started = Instant::now();
    let mut tasks = Vec::new();
    for r in 0..runners {
        let location = location.clone();
        tasks.push(tokio::spawn(async move {
            let registry = Registry::open_at(&location).await.unwrap();
            let lease = Lease {
                host: "bench".into(),
                pid: std::process::id(),
                runner_id: format!("runner-{r}"),
            };
            let liveness = Liveness {
                this_host: "bench",
                stale_after_ms: 60_000,
                pid_alive: &alive,
            };
            let mut executed = Vec::new();
            for i in 0..nodes {
                let n = (i + r * nodes / runners) % nodes;
                let (node, key) = (format!("n{n}"), format!("key-{n}"));
                let request = ClaimRequest {
                    experiment_id: id,
                    node_id: &node,
                    key: &key,
                    preimage_json: "{}",
                    lease: &lease,
                    log_path: "",
                    reason: "new",
                };
                if let Claim::Claimed { execution_id, .. } =
                    registry.claim(&request, &liveness).await.unwrap()
                {
                    let finished = FinishedExecution {
                        outputs: vec![FinishedOutput {
                            name: "out".into(),
                            hash: hash_bytes(key.as_bytes()),
                            size_bytes: 8,
                            format: "txt".into(),
                        }],
                        metrics: vec![("value".into(), n as f64)],
                        ..FinishedExecution::default()
                    };
                    registry.finish(execution_id, &finished).await.unwrap();
                    executed.push(n);
                }
            }
            registry.close().await;
            executed
        }));
    }
    let mut count: HashMap<usize, usize> = HashMap::new();
    for task in tasks {
        for n in task.await.unwrap() {
            *count.entry(n).or_default() += 1;
        }
    }
    let wall_s = started.elapsed().as_secs_f64();
    assert_eq!(count.len(), nodes, "every node executed");
    assert!(count.values().all(|&c| c == 1), "no node executed twice");
    json!({
        "plan_s": plan_s,
        "claim_and_record_s": wall_s,
        "nodes_per_s": nodes as f64 / wall_s,
    })
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let flag = |name: &str, default: usize| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .map(|v| v.parse().expect("a number"))
            .unwrap_or(default)
    };
    let (nodes, runners) = (flag("--nodes", 10_000), flag("--runners", 4));
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        let dir = tempfile::tempdir().unwrap();
        let sqlite = RegistryLocation::Sqlite(dir.path().join("registry.sqlite"));
        let mut results = serde_json::Map::new();
        results.insert("nodes".into(), nodes.into());
        results.insert("runners".into(), runners.into());
        let on_sqlite = measure(&sqlite, nodes, runners).await;
        results.insert("sqlite".into(), on_sqlite.clone());
        if let Ok(server) = std::env::var("XSLIDER_TEST_POSTGRES") {
            let location = xslider_tests::fresh_postgres_database(&server).await;
            let on_postgres = measure(&location, nodes, runners).await;
            results.insert(
                "postgres_time_over_sqlite".into(),
                (on_postgres["claim_and_record_s"].as_f64().unwrap()
                    / on_sqlite["claim_and_record_s"].as_f64().unwrap())
                .into(),
            );
            results.insert("postgres".into(), on_postgres);
        }
        println!("{}", serde_json::Value::Object(results));
    });
}
