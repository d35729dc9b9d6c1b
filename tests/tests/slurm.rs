//! The Slurm executor against a real Slurm (`scripts/slurm-test-cluster.sh`; CI starts one and
//! sets `XSLIDER_REQUIRE_SLURM`): batches of test stages submitted as jobs that run
//! `xslider-test-runner node-job`, as the binary's jobs run `xslider node-job`.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use tokio_util::sync::CancellationToken;
use xslider_pipeline::slurm::{NodeJobCommand, SlurmConfig, SlurmOutcome, Submission};
use xslider_pipeline::{Dag, Engine, Experiment};
use xslider_store::registry::ExecutionFilter;
use xslider_store::Registry;
use xslider_tests::{slurm_cluster, test_stages, Harness, Recorder};

const RUNNER: &str = env!("CARGO_BIN_EXE_xslider-test-runner");

struct Batch {
    harness: Harness,
    file: PathBuf,
    log: PathBuf,
}

impl Batch {
    fn new(experiment: &str) -> Batch {
        let harness = Harness::new();
        let file = harness.write("exp.yaml", experiment);
        let log = harness.path("exec.log");
        Batch { harness, file, log }
    }

    async fn engine(&self) -> (Engine, Experiment, Dag) {
        let engine = Engine::open(&self.harness.store(), test_stages(&Recorder::default(), 1))
            .await
            .unwrap();
        let experiment = engine.load(&self.file).unwrap();
        let dag = Dag::expand(&experiment);
        (engine, experiment, dag)
    }

    fn command(&self, experiment: &Experiment) -> NodeJobCommand {
        NodeJobCommand {
            argv: vec![
                RUNNER.into(),
                "node-job".into(),
                self.harness.store().display().to_string(),
                self.file.display().to_string(),
                experiment.spec_hash.to_string(),
            ],
            secret_env: vec![(
                "XSLIDER_TEST_EXEC_LOG".into(),
                self.log.display().to_string(),
            )],
            build: "test-build".into(),
        }
    }

    /// Submits the whole experiment; returns the number of nodes submitted.
    async fn submit(&self) -> usize {
        let (engine, experiment, dag) = self.engine().await;
        let batch = engine
            .submit_to_slurm(
                &experiment,
                &dag,
                &[],
                &SlurmConfig::default(),
                &self.command(&experiment),
                Submission::Submit,
            )
            .await
            .unwrap();
        engine.registry.close().await;
        batch.n_submitted_nodes()
    }

    async fn watch(&self) -> SlurmOutcome {
        let (engine, experiment, dag) = self.engine().await;
        let outcome = tokio::time::timeout(
            Duration::from_secs(180),
            engine.watch_slurm(
                &experiment,
                &dag,
                &[],
                &SlurmConfig::default(),
                Duration::from_millis(200),
                &CancellationToken::new(),
            ),
        )
        .await
        .expect("the batch ends within 3 minutes")
        .unwrap();
        engine.registry.close().await;
        outcome
    }

    fn executed(&self) -> Vec<String> {
        let mut executed: Vec<String> = std::fs::read_to_string(&self.log)
            .unwrap_or_default()
            .lines()
            .map(str::to_owned)
            .collect();
        executed.sort();
        executed
    }

    async fn states(&self) -> Vec<(String, String)> {
        let (engine, _, _) = self.engine().await;
        let mut states: Vec<(String, String)> = engine
            .registry
            .executions(&ExecutionFilter::default())
            .await
            .unwrap()
            .into_iter()
            .map(|e| (e.node_id, e.state))
            .collect();
        states.sort();
        engine.registry.close().await;
        states
    }
}

/// Every node's output, by node, from the registry of the store: (node, content hash).
async fn outputs(store: &Path) -> Vec<(String, String)> {
    let registry = Registry::open(&store.join("registry.sqlite"))
        .await
        .unwrap();
    let id = registry.experiment_id("wide").await.unwrap().unwrap();
    let mut outputs = Vec::new();
    for stage in ["c", "d"] {
        for o in registry.stage_outputs(id, stage, "out").await.unwrap() {
            outputs.push((o.node_id, o.hash.to_string()));
        }
    }
    registry.close().await;
    outputs.sort();
    outputs
}

fn scancel(job: &str) {
    let status = std::process::Command::new("scancel")
        .arg(job)
        .status()
        .unwrap();
    assert!(status.success());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_of_a_few_hundred_nodes_runs_through_slurm_as_it_runs_here() {
    if !slurm_cluster() {
        return;
    }
    let experiment = "
experiment: wide
stages:
  c:
    kind: emit
    params: { value: gamma, with_seed: true }
    seeds: 8
    sweep:
      salt: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24]
  d:
    kind: concat
    inputs:
      parts: { from: c, gather: [seed] }
";
    let batch = Batch::new(experiment);
    let started = Instant::now();
    assert_eq!(batch.submit().await, 225);
    eprintln!(
        "submitted 225 nodes in {:.2} s",
        started.elapsed().as_secs_f64()
    );
    let outcome = batch.watch().await;
    eprintln!(
        "ran 225 nodes through Slurm in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    assert_eq!(
        (outcome.done, outcome.failed.len(), outcome.skipped),
        (225, 0, 0),
        "{:?}",
        outcome.failed.first()
    );
    let executed = batch.executed();
    let mut distinct = executed.clone();
    distinct.dedup();
    // Each key once: the 25 gathers have one key (a salt changes no output), so the first to
    // run does the work and the others find it done.
    assert_eq!(
        (executed.len(), distinct.len()),
        (201, 201),
        "each key once"
    );
    // The same artifacts, by content hash, as the same experiment run here.
    let local = Harness::new();
    let local_file = local.write("exp.yaml", experiment);
    local.run(&local_file).await;
    assert_eq!(
        outputs(&batch.harness.store()).await,
        outputs(&local.store()).await
    );
    // Submitting again finds everything done.
    assert_eq!(batch.submit().await, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_node_skips_its_dependents_and_leaves_nothing_pending() {
    if !slurm_cluster() {
        return;
    }
    let batch = Batch::new(
        "
experiment: failing
stages:
  a:
    kind: emit
    params: { value: alpha, fail: true }
  b:
    kind: upper
    inputs: { text: a }
  c:
    kind: upper
    inputs: { text: b }
  z:
    kind: emit
    params: { value: zeta }
",
    );
    assert_eq!(batch.submit().await, 4);
    let outcome = batch.watch().await;
    assert_eq!(outcome.done, 1, "{outcome:?}");
    assert_eq!(outcome.failed.len(), 1, "{outcome:?}");
    assert!(outcome.failed[0].1.contains("asked to fail"), "{outcome:?}");
    assert_eq!((outcome.skipped, outcome.live_jobs), (2, 0), "{outcome:?}");
    assert_eq!(outcome.exit_code(), 1);
    let states = batch.states().await;
    let of = |node: &str| -> Vec<&str> {
        states
            .iter()
            .filter(|(n, _)| n == node)
            .map(|(_, s)| s.as_str())
            .collect()
    };
    assert_eq!(of("a"), ["failed"]);
    assert_eq!(of("b"), ["skipped"]);
    assert_eq!(of("c"), ["skipped"]);
    assert_eq!(of("z"), ["done"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_cancelled_with_scancel_ends_its_node_and_skips_the_dependents() {
    if !slurm_cluster() {
        return;
    }
    let batch = Batch::new(
        "
experiment: cancelled
stages:
  s:
    kind: emit
    params: { value: slow, sleep_ms: 60000 }
  t:
    kind: upper
    inputs: { text: s }
",
    );
    assert_eq!(batch.submit().await, 2);
    // Once the slow node has started, its job is cancelled.
    let deadline = Instant::now() + Duration::from_secs(60);
    while batch.executed().is_empty() {
        assert!(Instant::now() < deadline, "the slow node never started");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let (engine, experiment, _) = batch.engine().await;
    let jobs = engine
        .slurm_jobs(&experiment.name, &SlurmConfig::default())
        .await
        .unwrap();
    let s_job = jobs
        .iter()
        .find(|j| j.node_id == "s")
        .unwrap()
        .job_id
        .clone();
    engine.registry.close().await;
    scancel(&s_job);
    let outcome = batch.watch().await;
    assert_eq!(
        (
            outcome.done,
            outcome.failed.len(),
            outcome.skipped,
            outcome.live_jobs
        ),
        (0, 1, 1, 0),
        "{outcome:?}"
    );
    let states = batch.states().await;
    assert_eq!(
        states,
        [
            ("s".to_owned(), "cancelled".to_owned()),
            ("t".to_owned(), "skipped".to_owned())
        ],
        "the stage saw SIGTERM and recorded itself cancelled"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_runner_started_again_while_jobs_are_queued_submits_nothing_twice() {
    if !slurm_cluster() {
        return;
    }
    let batch = Batch::new(
        "
experiment: requeued
stages:
  q:
    kind: emit
    params: { value: q, with_seed: true, sleep_ms: 1500 }
    seeds: 4
  r:
    kind: concat
    inputs:
      parts: { from: q, gather: [seed] }
",
    );
    assert_eq!(batch.submit().await, 5);
    // The first runner has exited; a second one finds the jobs queued.
    let (engine, experiment, dag) = batch.engine().await;
    let again = engine
        .submit_to_slurm(
            &experiment,
            &dag,
            &[],
            &SlurmConfig::default(),
            &batch.command(&experiment),
            Submission::Submit,
        )
        .await
        .unwrap();
    engine.registry.close().await;
    assert_eq!(again.n_submitted_nodes(), 0, "{again:?}");
    assert_eq!(again.still_queued.len(), 5, "{again:?}");
    let outcome = batch.watch().await;
    assert_eq!((outcome.done, outcome.failed.len()), (5, 0), "{outcome:?}");
    let executed = batch.executed();
    assert_eq!(executed.len(), 5, "each node once: {executed:?}");
}

/// Three seeds of a stage and the node that gathers them.
const GATHER: &str = "
experiment: gather
stages:
  c:
    kind: emit
    params: { value: gamma, with_seed: true }
    seeds: 3
  d:
    kind: concat
    inputs:
      parts: { from: c, gather: [seed] }
";

#[test]
fn a_dry_run_prints_the_scripts_and_submits_nothing() {
    // No cluster needed: nothing reaches Slurm.
    let batch = Batch::new(GATHER);
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let dry = runtime.block_on(async {
        let (engine, experiment, dag) = batch.engine().await;
        let config = SlurmConfig {
            sbatch: "/nonexistent/sbatch".into(),
            ..SlurmConfig::default()
        };
        engine
            .submit_to_slurm(
                &experiment,
                &dag,
                &[],
                &config,
                &batch.command(&experiment),
                Submission::DryRun,
            )
            .await
            .unwrap()
    });
    assert_eq!(dry.submitted.len(), 2);
    assert!(dry.submitted[0].script.contains("#SBATCH --array=0-2"));
    assert!(dry.submitted.iter().all(|s| s.job_id.is_none()));
    let dependency = dry.submitted[1]
        .script
        .lines()
        .find(|l| l.starts_with("#SBATCH --dependency=afterok:"))
        .expect("the gather waits for the array");
    // On the array as a whole, not its three tasks one by one.
    assert!(
        dependency.starts_with("#SBATCH --dependency=afterok:<c.")
            && dependency.matches("<c.").count() == 1
            && !dependency.contains(">_"),
        "{dependency}"
    );
    assert!(
        !Path::new(&dry.submitted[0].script_path).exists(),
        "a dry run writes nothing"
    );
}

#[test]
fn a_node_job_whose_upstream_is_not_done_refuses_and_records_nothing() {
    // No cluster needed: the node job runs here.
    let batch = Batch::new(GATHER);
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let (engine, experiment, dag) = batch.engine().await;
        let spec_hash = experiment.spec_hash.to_string();
        let error = engine
            .run_node_job(
                &experiment,
                &dag,
                "d",
                &spec_hash,
                &xslider_pipeline::RunOptions::default(),
                CancellationToken::new(),
            )
            .await
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("upstream of d, is not done") && error.contains("`c[seed="),
            "{error}"
        );
        let other = engine
            .run_node_job(
                &experiment,
                &dag,
                "c[seed=0]",
                "another-version",
                &xslider_pipeline::RunOptions::default(),
                CancellationToken::new(),
            )
            .await
            .unwrap_err()
            .to_string();
        assert!(
            other.contains("changed since the batch was submitted"),
            "{other}"
        );
        engine.registry.close().await;
    });
    // Without the check the run would have executed c's seeds and then d.
    assert!(
        runtime.block_on(batch.states()).is_empty(),
        "nothing ran, nothing was recorded"
    );
}

#[tokio::test]
async fn a_swept_data_source_runs_through_slurm_as_it_runs_here() {
    if !slurm_cluster() {
        return;
    }
    let experiment = "
experiment: rig
data:
  logs:
    path: rig/imu{imu}.txt
    discover: true
stages:
  read:
    kind: read-file
    inputs: { source: data.logs }
  tags:
    kind: tag
    inputs:
      parts: { from: read, gather: [imu] }
";
    let batch = Batch::new(experiment);
    let local = Harness::new();
    for harness in [&batch.harness, &local] {
        std::fs::create_dir_all(harness.path("rig")).unwrap();
        for imu in 1..=3 {
            std::fs::write(harness.path(&format!("rig/imu{imu}.txt")), format!("{imu}")).unwrap();
        }
    }
    // Each node job discovers the folders again and runs its own node of them.
    assert_eq!(batch.submit().await, 4);
    let outcome = batch.watch().await;
    assert_eq!(
        (outcome.done, outcome.failed.len(), outcome.skipped),
        (4, 0, 0),
        "{:?}",
        outcome.failed.first()
    );
    let local_file = local.write("exp.yaml", experiment);
    assert_eq!(local.run(&local_file).await.exit_code(), 0);
    let hashes = |store: PathBuf| async move {
        let engine = Engine::open(&store, test_stages(&Recorder::default(), 1))
            .await
            .unwrap();
        let mut hashes = Vec::new();
        for node in ["read[imu=1]", "read[imu=2]", "read[imu=3]", "tags"] {
            let (outputs, _) = xslider_tests::done_node(&engine.registry, "rig", node).await;
            hashes.push(outputs[0].hash.to_string());
        }
        engine.registry.close().await;
        hashes
    };
    assert_eq!(
        hashes(batch.harness.store()).await,
        hashes(local.store()).await
    );
}
