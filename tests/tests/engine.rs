//! The engine with test stages: what is cached, what runs, and why.

use xslider_pipeline::{OnFailure, RunOptions};
use xslider_tests::Harness;

const PIPELINE: &str = r#"
experiment: cachetest
stages:
  a:
    kind: emit
    params: { value: hello }
  b:
    kind: upper
    inputs: { text: a }
  c:
    kind: emit
    params: { value: x, with_seed: true }
    seeds: 3
  d:
    kind: concat
    inputs:
      parts: { from: c, gather: [seed] }
"#;

fn all_nodes() -> Vec<String> {
    ["a", "b", "c[seed=0]", "c[seed=1]", "c[seed=2]", "d"]
        .iter()
        .map(|s| s.to_string())
        .collect()
}

#[tokio::test]
async fn first_run_executes_everything_and_second_run_nothing() {
    let h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    let summary = h.run(&file).await;
    assert_eq!(
        (summary.ran, summary.cached, summary.exit_code()),
        (6, 0, 0)
    );
    assert_eq!(h.recorder.take(), all_nodes());
    let summary = h.run(&file).await;
    assert_eq!(
        (summary.ran, summary.cached, summary.exit_code()),
        (0, 6, 0)
    );
    assert!(h.recorder.take().is_empty());
    assert!(h
        .plan_lines(&file)
        .await
        .iter()
        .all(|l| l.starts_with("Cached")));
}

#[tokio::test]
async fn gathered_inputs_arrive_in_seed_order() {
    let h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    h.run(&file).await;
    let artifacts = xslider_tests::artifacts_by_node(&h.store(), "cachetest").await;
    let d = artifacts
        .iter()
        .find(|(node, _, _)| node == "d")
        .expect("d has an artifact");
    assert_eq!(String::from_utf8_lossy(&d.2), "x-s0+x-s1+x-s2");
    let b = artifacts
        .iter()
        .find(|(node, _, _)| node == "b")
        .expect("b has an artifact");
    assert_eq!(String::from_utf8_lossy(&b.2), "HELLO");
}

#[tokio::test]
async fn parameter_change_reruns_the_node_and_says_why() {
    let h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    h.run(&file).await;
    h.recorder.take();
    h.write("exp.yaml", &PIPELINE.replace("value: hello", "value: bye"));
    let lines = h.plan_lines(&file).await;
    assert!(
        lines.contains(&"Run a: parameter `value` changed: hello -> bye".to_string()),
        "{lines:#?}"
    );
    assert!(
        lines.contains(&"Pending b: waits on a".to_string()),
        "{lines:#?}"
    );
    assert!(lines.contains(&"Cached d: ".to_string()), "{lines:#?}");
    h.run(&file).await;
    assert_eq!(h.recorder.take(), vec!["a", "b"]);
    let engine = h.engine().await;
    let filter = xslider_store::registry::ExecutionFilter {
        node_id: Some("a".into()),
        limit: Some(1),
        ..Default::default()
    };
    let newest = engine.registry.executions(&filter).await.unwrap().remove(0);
    assert_eq!(
        newest.reason.as_deref(),
        Some("parameter `value` changed: hello -> bye")
    );
}

#[tokio::test]
async fn added_parameter_with_its_default_value_keeps_the_cache() {
    let h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    h.run(&file).await;
    h.recorder.take();
    // Writing a default explicitly, or an int where a float is expected, resolves to the same
    // canonical parameters.
    h.write(
        "exp.yaml",
        &PIPELINE.replace("value: hello }", "value: hello, salt: 0, weight: 1 }"),
    );
    h.run(&file).await;
    assert!(h.recorder.take().is_empty());
}

#[tokio::test]
async fn identical_output_stops_propagation_early_cutoff() {
    let h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    h.run(&file).await;
    h.recorder.take();
    h.write(
        "exp.yaml",
        &PIPELINE.replace("value: hello }", "value: hello, salt: 7 }"),
    );
    let lines = h.plan_lines(&file).await;
    assert!(
        lines.contains(&"Run a: parameter `salt` changed: 0 -> 7".to_string()),
        "{lines:#?}"
    );
    h.run(&file).await;
    assert_eq!(
        h.recorder.take(),
        vec!["a"],
        "b reads identical bytes and stays cached"
    );
}

#[tokio::test]
async fn code_version_bump_reruns_every_node_of_the_kind() {
    let mut h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    h.run(&file).await;
    h.recorder.take();
    h.emit_version = 2;
    let lines = h.plan_lines(&file).await;
    assert!(
        lines.contains(&"Run a: code version of `emit` bumped: 1 -> 2".to_string()),
        "{lines:#?}"
    );
    assert!(
        lines.contains(&"Run c[seed=1]: code version of `emit` bumped: 1 -> 2".to_string()),
        "{lines:#?}"
    );
    h.run(&file).await;
    // The outputs are the same bytes, so upper and concat stay cached.
    assert_eq!(
        h.recorder.take(),
        vec!["a", "c[seed=0]", "c[seed=1]", "c[seed=2]"]
    );
}

#[tokio::test]
async fn changed_data_file_reruns_its_readers() {
    let h = Harness::new();
    h.write("input.txt", "one");
    let file = h.write(
        "exp.yaml",
        "experiment: data\ndata:\n  text:\n    path: input.txt\nstages:\n  read:\n    kind: read-file\n    inputs: { source: data.text }\n  up:\n    kind: upper\n    inputs: { text: read }\n",
    );
    h.run(&file).await;
    assert_eq!(h.recorder.take(), vec!["read", "up"]);
    h.run(&file).await;
    assert!(h.recorder.take().is_empty());
    h.write("input.txt", "two");
    let lines = h.plan_lines(&file).await;
    assert_eq!(
        lines,
        vec![
            "Run read: input `source` changed",
            "Pending up: waits on read"
        ]
    );
    h.run(&file).await;
    assert_eq!(h.recorder.take(), vec!["read", "up"]);
}

async fn artifact_path(h: &Harness, experiment: &str, node: &str) -> std::path::PathBuf {
    let store = xslider_store::ArtifactStore::open(&h.store()).unwrap();
    let registry = xslider_store::Registry::open(&store.registry_path())
        .await
        .unwrap();
    let (outputs, _) = xslider_tests::done_node(&registry, experiment, node).await;
    registry.close().await;
    store.object_path(&outputs[0].hash)
}

#[tokio::test]
async fn corrupt_artifact_is_recomputed_not_trusted() {
    let h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    h.run(&file).await;
    h.recorder.take();
    let path = artifact_path(&h, "cachetest", "b").await;
    let mut permissions = std::fs::metadata(&path).unwrap().permissions();
    #[allow(clippy::permissions_set_readonly_false)]
    permissions.set_readonly(false);
    std::fs::set_permissions(&path, permissions).unwrap();
    std::fs::write(&path, "TAMPERED").unwrap();
    let lines = h.plan_lines(&file).await;
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("Run b: artifact `out` corrupt: named ")),
        "{lines:#?}"
    );
    h.run(&file).await;
    assert_eq!(h.recorder.take(), vec!["b"]);
    assert_eq!(std::fs::read_to_string(&path).unwrap(), "HELLO");
    assert!(h
        .plan_lines(&file)
        .await
        .iter()
        .all(|l| l.starts_with("Cached")));
}

#[tokio::test]
async fn missing_artifact_is_recomputed() {
    let h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    h.run(&file).await;
    h.recorder.take();
    let path = artifact_path(&h, "cachetest", "c[seed=1]").await;
    std::fs::remove_file(&path).unwrap();
    let lines = h.plan_lines(&file).await;
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("Run c[seed=1]: artifact `out` (") && l.ends_with("missing")),
        "{lines:#?}"
    );
    h.run(&file).await;
    assert_eq!(
        h.recorder.take(),
        vec!["c[seed=1]"],
        "the recomputed bytes are identical, so d stays cached"
    );
    assert!(path.is_file());
}

#[tokio::test]
async fn failure_stops_the_batch_and_is_reported_next_time() {
    let h = Harness::new();
    let failing = PIPELINE.replace("value: hello }", "value: hello, fail: true }");
    let file = h.write("exp.yaml", &failing);
    let summary = h
        .run_with(
            &file,
            RunOptions {
                jobs: 1,
                ..RunOptions::default()
            },
        )
        .await;
    assert_eq!(summary.exit_code(), 1);
    assert_eq!(
        summary.failed,
        vec![(
            "a".to_string(),
            "failed: asked to fail (value hello)".to_string()
        )]
    );
    assert!(!h.recorder.take().contains(&"b".to_string()));
    let lines = h.plan_lines(&file).await;
    assert!(
        lines.contains(
            &"Run a: previous attempt failed: failed: asked to fail (value hello)".to_string()
        ),
        "{lines:#?}"
    );
    h.write("exp.yaml", PIPELINE);
    let summary = h.run(&file).await;
    assert_eq!(summary.exit_code(), 0);
}

#[tokio::test]
async fn keep_going_finishes_independent_branches() {
    let h = Harness::new();
    let file = h.write(
        "exp.yaml",
        &PIPELINE.replace("value: hello }", "value: hello, fail: true }"),
    );
    let summary = h
        .run_with(
            &file,
            RunOptions {
                jobs: 1,
                on_failure: OnFailure::KeepGoing,
                ..RunOptions::default()
            },
        )
        .await;
    assert_eq!(summary.exit_code(), 1);
    assert_eq!(summary.skipped, 1, "b depends on the failed a");
    assert_eq!(
        h.recorder.take(),
        vec!["a", "c[seed=0]", "c[seed=1]", "c[seed=2]", "d"]
    );
}

#[tokio::test]
async fn targets_run_only_what_they_need() {
    let h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    let summary = h
        .run_with(
            &file,
            RunOptions {
                targets: vec!["b".into()],
                ..RunOptions::default()
            },
        )
        .await;
    assert_eq!(summary.selected, 2);
    assert_eq!(h.recorder.take(), vec!["a", "b"]);
    h.run_with(
        &file,
        RunOptions {
            targets: vec!["c[seed=2]".into()],
            ..RunOptions::default()
        },
    )
    .await;
    assert_eq!(h.recorder.take(), vec!["c[seed=2]"]);
    h.run_with(
        &file,
        RunOptions {
            targets: vec!["concat".into()],
            ..RunOptions::default()
        },
    )
    .await;
    assert_eq!(h.recorder.take(), vec!["c[seed=0]", "c[seed=1]", "d"]);
    let (engine, experiment, dag) = h.load(&file).await;
    let options = RunOptions {
        targets: vec!["nope".into()],
        ..RunOptions::default()
    };
    let error = engine
        .run(&experiment, &dag, &options, None, Default::default())
        .await
        .expect_err("unknown target");
    assert_eq!(error.exit_code(), 2);
    assert!(error.to_string().contains("target `nope`"), "{error}");
}

#[tokio::test]
async fn seed_groups_track_completion_and_reports_mark_partial_groups() {
    let h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    h.run_with(
        &file,
        RunOptions {
            targets: vec!["c[seed=0]".into(), "c[seed=2]".into()],
            ..RunOptions::default()
        },
    )
    .await;
    let engine = h.engine().await;
    let id = engine
        .registry
        .experiment_id("cachetest")
        .await
        .unwrap()
        .unwrap();
    let groups = engine.registry.seed_group_progress(id).await.unwrap();
    let c = groups.iter().find(|g| g.group.stage == "c").unwrap();
    assert_eq!((c.n_done, c.group.n_seeds), (2, 3));
    let rows = xslider_reports::seed_group_report(&engine.registry, "cachetest")
        .await
        .unwrap();
    let seed_metric = rows
        .iter()
        .find(|r| r.stage == "c" && r.metric == "seed")
        .unwrap();
    assert!(!seed_metric.complete);
    assert_eq!(seed_metric.mean, 1.0);
    engine.registry.close().await;
    h.run(&file).await;
    let engine = h.engine().await;
    let rows = xslider_reports::seed_group_report(&engine.registry, "cachetest")
        .await
        .unwrap();
    let seed_metric = rows
        .iter()
        .find(|r| r.stage == "c" && r.metric == "seed")
        .unwrap();
    assert!(seed_metric.complete);
    assert_eq!((seed_metric.n_done, seed_metric.mean), (3, 1.0));
}

#[tokio::test]
async fn gc_removes_only_what_no_current_node_needs() {
    let h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    h.run(&file).await;
    h.write("exp.yaml", &PIPELINE.replace("value: hello", "value: bye"));
    h.run(&file).await;
    h.recorder.take();
    let engine = h.engine().await;
    let dry = engine.gc(xslider_pipeline::GcMode::DryRun).await.unwrap();
    assert_eq!(dry.removed, 2, "the old outputs of a and b");
    let report = engine.gc(xslider_pipeline::GcMode::Delete).await.unwrap();
    assert_eq!((report.removed, report.kept), (2, 6));
    engine.registry.close().await;
    assert_eq!(h.run(&file).await.cached, 6);
    // Going back to the collected version recomputes it instead of trusting a dangling record.
    h.write("exp.yaml", PIPELINE);
    h.run(&file).await;
    assert_eq!(h.recorder.take(), vec!["a", "b"]);
}

#[tokio::test]
async fn each_execution_has_a_log_file_and_recorded_metrics() {
    let h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    h.run(&file).await;
    let engine = h.engine().await;
    let filter = xslider_store::registry::ExecutionFilter {
        node_id: Some("c[seed=1]".into()),
        ..Default::default()
    };
    let runs = engine.registry.executions(&filter).await.unwrap();
    assert_eq!(runs.len(), 1);
    assert_eq!(runs[0].state, "done");
    assert!(runs[0].peak_rss_bytes.unwrap() > 0);
    let log = std::fs::read_to_string(runs[0].log_path.as_ref().unwrap()).unwrap();
    assert!(log.contains("node c[seed=1] key"), "{log}");
    assert!(log.contains("runs because: new"), "{log}");
    assert_eq!(
        runs[0].reason.as_deref(),
        Some("new"),
        "the registry records why it ran"
    );
    let (_, _, metrics, _) = engine
        .registry
        .done_execution(runs[0].key.as_ref().unwrap())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        metrics,
        vec![("length".to_string(), 4.0), ("seed".to_string(), 1.0)]
    );
}

#[tokio::test]
async fn cancelling_stops_running_stages_and_a_rerun_resumes() {
    let h = Harness::new();
    let file = h.write("exp.yaml", "experiment: slow\nstages:\n  a:\n    kind: emit\n    params: { value: v, sleep_ms: 5000 }\n  b:\n    kind: upper\n    inputs: { text: a }\n");
    let (engine, experiment, dag) = h.load(&file).await;
    let cancel = tokio_util::sync::CancellationToken::new();
    let trigger = cancel.clone();
    tokio::spawn(async move {
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
        trigger.cancel();
    });
    let started = std::time::Instant::now();
    let summary = engine
        .run(&experiment, &dag, &RunOptions::default(), None, cancel)
        .await
        .unwrap();
    assert!(
        started.elapsed() < std::time::Duration::from_secs(3),
        "the stage observed the cancellation"
    );
    assert!(summary.cancelled);
    assert_eq!(summary.exit_code(), 130);
    let filter = xslider_store::registry::ExecutionFilter {
        experiment: Some("slow".into()),
        ..Default::default()
    };
    let mut states: Vec<(String, String)> = engine
        .registry
        .executions(&filter)
        .await
        .unwrap()
        .into_iter()
        .map(|e| (e.node_id, e.state))
        .collect();
    states.sort();
    assert_eq!(
        states,
        vec![
            ("a".into(), "cancelled".into()),
            ("b".into(), "cancelled".into())
        ]
    );
    engine.registry.close().await;
    h.write("exp.yaml", "experiment: slow\nstages:\n  a:\n    kind: emit\n    params: { value: v, sleep_ms: 1 }\n  b:\n    kind: upper\n    inputs: { text: a }\n");
    assert_eq!(h.run(&file).await.ran, 2);
}

#[tokio::test]
async fn the_summary_counts_cache_hits_found_by_early_cutoff() {
    let h = Harness::new();
    let file = h.write("exp.yaml", PIPELINE);
    h.run(&file).await;
    h.write(
        "exp.yaml",
        &PIPELINE.replace("value: hello }", "value: hello, salt: 3 }"),
    );
    let summary = h.run(&file).await;
    assert_eq!(
        (summary.ran, summary.cached, summary.selected),
        (1, 5, 6),
        "b was pending at plan time and hit the cache after a re-ran"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_running_node_s_series_reach_the_registry_as_they_come() {
    let h = Harness::new();
    let file = h.write(
        "exp.yaml",
        "experiment: live\nstages:\n  slow:\n    kind: emit\n    params: { value: a, series_steps: 4, step_ms: 300 }\n  failing:\n    kind: emit\n    params: { value: b, series_steps: 2, fail: true }\n",
    );
    let (engine, experiment, dag) = h.load(&file).await;
    let options = xslider_pipeline::RunOptions {
        jobs: 2,
        on_failure: xslider_pipeline::OnFailure::KeepGoing,
        ..Default::default()
    };
    let run = tokio::spawn(async move {
        engine
            .run(&experiment, &dag, &options, None, Default::default())
            .await
            .unwrap()
    });
    // While `slow` runs, its newest point is in the registry.
    let watcher = h.engine().await;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    let seen = loop {
        assert!(
            std::time::Instant::now() < deadline,
            "no series point seen while running"
        );
        if let Some(id) = watcher.registry.experiment_id("live").await.unwrap() {
            let running = watcher.registry.running_series(id).await.unwrap();
            if let Some(point) = running.iter().find(|p| p.node_id == "slow" && p.step >= 1) {
                break point.clone();
            }
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    };
    assert_eq!(seen.name, "progress");
    assert_eq!(seen.value, seen.step as f64 / 2.0);
    let summary = run.await.unwrap();
    assert_eq!(summary.failed.len(), 1);
    let id = watcher
        .registry
        .experiment_id("live")
        .await
        .unwrap()
        .unwrap();
    assert!(watcher
        .registry
        .running_series(id)
        .await
        .unwrap()
        .is_empty());
    // Done: the whole series, once per step. Failed: what it reported before failing.
    let series_of = |state: &'static str, node: &'static str| {
        let registry = watcher.registry.clone();
        async move {
            let filter = xslider_store::registry::ExecutionFilter {
                node_id: Some(node.into()),
                ..Default::default()
            };
            let run = registry.executions(&filter).await.unwrap().remove(0);
            assert_eq!(run.state, state);
            registry.series_of_execution(run.id).await.unwrap()
        }
    };
    let done = series_of("done", "slow").await;
    assert_eq!(
        done.iter().map(|p| p.step).collect::<Vec<_>>(),
        vec![0, 1, 2, 3]
    );
    let failed = series_of("failed", "failing").await;
    assert_eq!(
        failed.iter().map(|p| p.step).collect::<Vec<_>>(),
        vec![0, 1]
    );
}
