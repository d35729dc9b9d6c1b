//! Runs an experiment of test stages in its own process, for crash and concurrency tests.
//! `XSLIDER_TEST_EXEC_LOG` appends one line per stage execution; `XSLIDER_TEST_CRASH=POINT:NODE`
//! aborts the process (as `kill -9` would: no cleanup) at that fault point of that node;
//! `XSLIDER_REGISTRY` puts the registry elsewhere than the store, as the CLI's does.
//!
//! usage: xslider-test-runner STORE EXPERIMENT.yaml [JOBS]
//!        xslider-test-runner node-job STORE EXPERIMENT.yaml SPEC_HASH   (node from XSLIDER_NODE,
//!        as the Slurm executor's jobs run it; SIGTERM cancels the node)

use std::path::PathBuf;
use std::sync::Arc;

use tokio_util::sync::CancellationToken;
use xslider_pipeline::{Dag, Engine, FaultPoint, RunOptions};
use xslider_store::registry::RegistryLocation;
use xslider_tests::{test_stages, Recorder};

fn parse_point(name: &str) -> FaultPoint {
    match name {
        "stage-started" => FaultPoint::StageStarted,
        "outputs-written" => FaultPoint::OutputsWritten,
        "outputs-committed" => FaultPoint::OutputsCommitted,
        "execution-recorded" => FaultPoint::ExecutionRecorded,
        other => panic!("unknown fault point {other}"),
    }
}

#[tokio::main]
async fn main() {
    let mut args: Vec<String> = std::env::args().collect();
    let node_job = args.get(1).map(String::as_str) == Some("node-job");
    if node_job {
        args.remove(1);
    }
    let store = PathBuf::from(&args[1]);
    let file = PathBuf::from(&args[2]);
    let jobs = match node_job {
        true => 1,
        false => args.get(3).map(|j| j.parse().expect("jobs")).unwrap_or(2),
    };
    let recorder = std::env::var("XSLIDER_TEST_EXEC_LOG")
        .map(|p| Recorder::to_file(p.into()))
        .unwrap_or_default();
    let registry = std::env::var("XSLIDER_REGISTRY")
        .ok()
        .map(|text| RegistryLocation::parse(&text).expect("registry location"));
    let engine = match Engine::open_with_registry(
        &store,
        test_stages(&recorder, 1),
        registry.as_ref(),
    )
    .await
    {
        Ok(engine) => engine,
        Err(e) => fail(e),
    };
    let experiment = engine.load(&file).expect("experiment loads");
    let dag = Dag::expand(&experiment);
    if node_job {
        let node = std::env::var("XSLIDER_NODE").expect("XSLIDER_NODE names the node");
        let cancel = CancellationToken::new();
        let on_term = cancel.clone();
        tokio::spawn(async move {
            let mut term =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                    .expect("SIGTERM handler");
            term.recv().await;
            on_term.cancel();
        });
        let summary = engine
            .run_node_job(
                &experiment,
                &dag,
                &node,
                &args[3],
                &RunOptions::default(),
                cancel,
            )
            .await;
        finish(summary);
    }
    let mut options = RunOptions {
        jobs,
        ..RunOptions::default()
    };
    if let Ok(spec) = std::env::var("XSLIDER_TEST_CRASH") {
        let (point, node) = spec.split_once(':').expect("POINT:NODE");
        let (point, node) = (parse_point(point), node.to_owned());
        options.fault_hook = Some(Arc::new(move |at: FaultPoint, node_id: &str| {
            if at == point && node_id == node {
                std::process::abort();
            }
        }));
    }
    finish(
        engine
            .run(&experiment, &dag, &options, None, CancellationToken::new())
            .await,
    );
}

/// Prints the summary as JSON and exits with its code.
fn finish(summary: Result<xslider_pipeline::RunSummary, xslider_pipeline::PipelineError>) -> ! {
    let summary = summary.unwrap_or_else(|e| fail(e));
    println!(
        "{}",
        serde_json::to_string(&summary).expect("summary serialises")
    );
    std::process::exit(summary.exit_code());
}

/// Ends the process as the CLI does on an error: its message on stderr, exit status 1.
fn fail(error: xslider_pipeline::PipelineError) -> ! {
    eprintln!("error: {error}");
    std::process::exit(1)
}
