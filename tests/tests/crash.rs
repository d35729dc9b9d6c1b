//! Crash safety and concurrent runners, with real processes: a runner aborted at any fault point
//! (as `kill -9` would: no cleanup) and then resumed gives the artifacts of one uninterrupted run,
//! and two runners on one store never execute the same node twice.

use std::path::Path;
use std::process::Command;

use xslider_tests::artifacts_by_node;

const RUNNER: &str = env!("CARGO_BIN_EXE_xslider-test-runner");

const EXPERIMENT: &str = r#"
experiment: crashy
stages:
  a:
    kind: emit
    params: { value: alpha }
  b:
    kind: upper
    inputs: { text: a }
  c:
    kind: emit
    params: { value: gamma, with_seed: true }
    seeds: 3
  d:
    kind: concat
    inputs:
      parts: { from: c, gather: [seed] }
  e:
    kind: upper
    inputs: { text: d }
    sweep:
      factor: [1, 2]
"#;

const NODES: &[&str] = &[
    "a",
    "b",
    "c[seed=0]",
    "c[seed=1]",
    "c[seed=2]",
    "d",
    "e[factor=1]",
    "e[factor=2]",
];
const POINTS: &[&str] = &[
    "stage-started",
    "outputs-written",
    "outputs-committed",
    "execution-recorded",
];

fn run_runner(
    store: &Path,
    experiment: &Path,
    crash: Option<&str>,
    exec_log: &Path,
    jobs: usize,
) -> std::process::Output {
    let mut command = Command::new(RUNNER);
    command
        .arg(store)
        .arg(experiment)
        .arg(jobs.to_string())
        .env("XSLIDER_TEST_EXEC_LOG", exec_log);
    if let Some(spec) = crash {
        command.env("XSLIDER_TEST_CRASH", spec);
    }
    command.output().expect("runner starts")
}

fn executions(log: &Path) -> Vec<String> {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .map(str::to_owned)
        .collect()
}

fn reference_artifacts() -> &'static Vec<(String, String, Vec<u8>)> {
    static REFERENCE: std::sync::OnceLock<Vec<(String, String, Vec<u8>)>> =
        std::sync::OnceLock::new();
    REFERENCE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("exp.yaml");
        std::fs::write(&file, EXPERIMENT).unwrap();
        let output = run_runner(
            &dir.path().join("store"),
            &file,
            None,
            &dir.path().join("exec.log"),
            2,
        );
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        let runtime = tokio::runtime::Runtime::new().unwrap();
        let artifacts = runtime.block_on(artifacts_by_node(&dir.path().join("store"), "crashy"));
        assert_eq!(artifacts.len(), NODES.len());
        artifacts
    })
}

/// The crash scenarios: `CASES` of one to three (point, node) places in a row and a job
/// count, drawn from a fixed seed so that a failure names a case that reruns as it failed.
fn crash_scenarios() -> Vec<(Vec<(usize, usize)>, usize)> {
    const CASES: usize = 12;
    let mut state = 0x6372_6173_6821_u64;
    let mut draw = |n: usize| {
        // SplitMix64.
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) % n as u64) as usize
    };
    (0..CASES)
        .map(|_| {
            let count = 1 + draw(3);
            let crashes = (0..count)
                .map(|_| (draw(POINTS.len()), draw(NODES.len())))
                .collect();
            (crashes, 1 + draw(2))
        })
        .collect()
}

/// Crash at one to three (point, node) places in a row, then resume to completion.
#[test]
fn interrupted_and_resumed_equals_run_once() {
    for (case, (crashes, jobs)) in crash_scenarios().into_iter().enumerate() {
        let context = format!("case {case}: crashes {crashes:?}, jobs {jobs}");
        interrupted_and_resumed(&crashes, jobs, &context);
    }
}

fn interrupted_and_resumed(crashes: &[(usize, usize)], jobs: usize, context: &str) {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let file = dir.path().join("exp.yaml");
    std::fs::write(&file, EXPERIMENT).unwrap();
    let log = dir.path().join("exec.log");
    let runtime = tokio::runtime::Runtime::new().unwrap();
    for (round, (point, node)) in crashes.iter().enumerate() {
        let spec = format!("{}:{}", POINTS[*point], NODES[*node]);
        let output = run_runner(&store, &file, Some(&spec), &log, jobs);
        assert!(
            round > 0 || !output.status.success(),
            "the first crash always happens ({context})"
        );
        if output.status.success() {
            // The crash node was already done in an earlier round, so nothing crashed.
            continue;
        }
        assert!(
            output.status.code().is_none(),
            "aborted by a signal, not an error: {:?} ({context})",
            output
        );
        let done_before_crash: Vec<String> = runtime
            .block_on(artifacts_by_node(&store, "crashy"))
            .into_iter()
            .map(|r| r.0)
            .collect();
        let resumed_from = executions(&log).len();
        let output = run_runner(&store, &file, None, &log, jobs);
        assert!(
            output.status.success(),
            "resume failed: {} ({context})",
            String::from_utf8_lossy(&output.stderr)
        );
        let rerun: Vec<String> = executions(&log)[resumed_from..].to_vec();
        for node in &rerun {
            assert!(
                !done_before_crash.contains(node),
                "{node} was done before the crash but ran again ({context})"
            );
        }
    }
    let output = run_runner(&store, &file, None, &log, jobs);
    assert!(output.status.success(), "{context}");
    let artifacts = runtime.block_on(artifacts_by_node(&store, "crashy"));
    assert_eq!(&artifacts, reference_artifacts(), "{context}");
    let mut counts = std::collections::BTreeMap::new();
    for node in executions(&log) {
        *counts.entry(node).or_insert(0) += 1;
    }
    // A node executes again only if a crash interrupted it: each crash interrupts at most
    // `jobs` nodes in flight (the nodes done before it never rerun, checked above).
    let extra: usize = counts.values().map(|c| c - 1).sum();
    assert!(
        extra <= crashes.len() * jobs,
        "{counts:?} after {crashes:?} ({context})"
    );
    assert_eq!(counts.len(), NODES.len(), "{context}");
    let tmp_left = std::fs::read_dir(store.join("tmp")).unwrap().count();
    assert_eq!(
        tmp_left, 0,
        "temporaries of dead runs are swept ({context})"
    );
}

#[test]
fn two_concurrent_runners_never_execute_a_node_twice() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let slow = EXPERIMENT
        .replace(
            "value: gamma, with_seed: true }",
            "value: gamma, with_seed: true, sleep_ms: 300 }",
        )
        .replace("value: alpha }", "value: alpha, sleep_ms: 300 }");
    let file = dir.path().join("exp.yaml");
    std::fs::write(&file, slow).unwrap();
    let log = dir.path().join("exec.log");
    // Create the registry first so that both runners race on claims, not on migrations.
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let s = xslider_store::ArtifactStore::open(&store).unwrap();
        xslider_store::Registry::open(&s.registry_path())
            .await
            .unwrap()
            .close()
            .await;
    });
    let spawn = || {
        Command::new(RUNNER)
            .arg(&store)
            .arg(&file)
            .arg("2")
            .env("XSLIDER_TEST_EXEC_LOG", &log)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (first, second) = (spawn(), spawn());
    let outputs = [
        first.wait_with_output().unwrap(),
        second.wait_with_output().unwrap(),
    ];
    let mut ran_total = 0;
    for output in &outputs {
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        let summary: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        ran_total += summary["ran"].as_u64().unwrap();
        let accounted = summary["ran"].as_u64().unwrap()
            + summary["done_elsewhere"].as_u64().unwrap()
            + summary["cached"].as_u64().unwrap();
        assert_eq!(accounted as usize, NODES.len(), "{summary}");
    }
    let mut executed = executions(&log);
    executed.sort();
    let mut expected: Vec<String> = NODES.iter().map(|s| s.to_string()).collect();
    expected.sort();
    assert_eq!(
        executed, expected,
        "each node exactly once across both runners"
    );
    assert_eq!(ran_total as usize, NODES.len());
}
