//! The Slurm executor's commands: `run --executor slurm`, `cancel`, and `node-job`, what each
//! batch job runs.

use std::path::Path;
use std::sync::atomic::{AtomicI32, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use serde_json::json;
use tokio_util::sync::CancellationToken;
use xslider_pipeline::slurm::{NodeJobCommand, SlurmBatch, SlurmConfig, SlurmOutcome, Submission};
use xslider_pipeline::{PipelineError, RunOptions};
use xslider_store::registry::RegistryLocation;

use crate::commands::{cancel_on_signals, load, open_engine, print_json, Place};
use crate::{Output, Overrides, SlurmArgs, SlurmRun};

/// Exit status of a node job that another build runs.
const EXIT_WRONG_BUILD: i32 = 2;

fn slurm_config(args: &SlurmArgs) -> SlurmConfig {
    SlurmConfig {
        partition: args.slurm_partition.clone(),
        account: args.slurm_account.clone(),
        qos: args.slurm_qos.clone(),
        extra: args.slurm_options.clone(),
        max_array_tasks: args.slurm_max_array_size.saturating_sub(1).max(1),
        ..SlurmConfig::default()
    }
}

/// This binary's build: the hash of its own file, the same on every machine that runs it
/// from the shared file system.
fn this_build() -> anyhow::Result<String> {
    let exe = std::env::current_exe().context("finding this program's file")?;
    Ok(xslider_store::hash_file(&exe)
        .with_context(|| format!("hashing {}", exe.display()))?
        .to_string())
}

/// The command line a job runs, and the registry password it must not show (given to `sbatch`
/// in its environment, which Slurm hands to the job).
fn node_job_command(
    place: &Place,
    experiment: &Path,
    spec_hash: &str,
    set: &Overrides,
    build: &str,
) -> anyhow::Result<NodeJobCommand> {
    let absolute = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    let exe = std::env::current_exe().context("finding this program's file")?;
    let mut argv = vec![
        exe.display().to_string(),
        "--store".to_owned(),
        absolute(&place.store).display().to_string(),
    ];
    let mut secret_env = Vec::new();
    match &place.registry {
        Some(RegistryLocation::Postgres(url)) => {
            let mut shown = url.clone();
            if let Some(password) = url.password() {
                secret_env.push(("PGPASSWORD".to_owned(), password.to_owned()));
                let _ = shown.set_password(None);
            }
            argv.extend(["--registry".to_owned(), shown.to_string()]);
        }
        Some(RegistryLocation::Sqlite(path)) => {
            argv.extend([
                "--registry".to_owned(),
                absolute(path).display().to_string(),
            ]);
        }
        None => {}
    }
    argv.extend([
        "node-job".to_owned(),
        absolute(experiment).display().to_string(),
        "--build".to_owned(),
        build.to_owned(),
        "--spec-hash".to_owned(),
        spec_hash.to_owned(),
    ]);
    for o in &set.args {
        argv.extend(["--set".to_owned(), o.clone()]);
    }
    Ok(NodeJobCommand {
        argv,
        secret_env,
        build: build.to_owned(),
    })
}

pub async fn run_on_slurm(
    place: &Place,
    experiment_file: &Path,
    set: &Overrides,
    targets: &[String],
    args: &SlurmArgs,
    how: SlurmRun,
    output: Output,
) -> anyhow::Result<i32> {
    let SlurmRun { dry_run, detach } = how;
    let json = output == Output::Json;
    let (engine, experiment, dag) = load(place, experiment_file, set).await?;
    let config = slurm_config(args);
    let build = this_build()?;
    let command = node_job_command(
        place,
        experiment_file,
        experiment.spec_hash.as_str(),
        set,
        &build,
    )?;
    let started = std::time::Instant::now();
    let batch = engine
        .submit_to_slurm(
            &experiment,
            &dag,
            targets,
            &config,
            &command,
            if dry_run {
                Submission::DryRun
            } else {
                Submission::Submit
            },
        )
        .await?;
    let submit_s = started.elapsed().as_secs_f64();
    if dry_run {
        print_dry_run(&batch, json)?;
        return Ok(0);
    }
    eprintln!("{}", submitted_line(&experiment.name, &batch, submit_s));
    if detach {
        if json {
            print_json(&json!({"batch": batch, "submit_s": submit_s}))?;
        }
        return Ok(0);
    }
    let stop = CancellationToken::new();
    let stop_signal = Arc::new(AtomicI32::new(0));
    let signals = tokio::spawn(cancel_on_signals(stop.clone(), stop_signal.clone()));
    let mut outcome = engine
        .watch_slurm(
            &experiment,
            &dag,
            targets,
            &config,
            Duration::from_secs(2),
            &stop,
        )
        .await?;
    signals.abort();
    // Ctrl-C cancels the batch; SIGTERM (a session or service manager stopping) leaves it.
    if stop_signal.load(Ordering::SeqCst) == libc::SIGINT {
        let cancelled = engine.cancel_slurm_jobs(&experiment.name, &config).await?;
        eprintln!("cancelled {} jobs", cancelled.len());
        outcome.cancelled = true;
    }
    if json {
        print_json(&json!({"batch": batch, "submit_s": submit_s, "outcome": outcome}))?;
    } else {
        print_outcome(&outcome);
    }
    engine.registry.close().await;
    Ok(outcome.exit_code())
}

/// What a dry run would submit: each job's script, then the counts.
fn print_dry_run(batch: &SlurmBatch, json: bool) -> anyhow::Result<()> {
    if json {
        return print_json(batch);
    }
    for submission in &batch.submitted {
        println!(
            "# {} ({} nodes): {}",
            submission.stage,
            submission.nodes.len(),
            submission.script_path.display()
        );
        print!("{}", submission.script);
    }
    println!(
        "# dry run: {} jobs for {} nodes would be submitted ({} cached, {} still queued)",
        batch.submitted.len(),
        batch.n_submitted_nodes(),
        batch.cached,
        batch.still_queued.len()
    );
    Ok(())
}

/// The line that says what was submitted, cached, still queued and replaced.
fn submitted_line(experiment: &str, batch: &SlurmBatch, submit_s: f64) -> String {
    format!(
        "{experiment}: submitted {} nodes in {} jobs in {submit_s:.2} s; {} cached, {} still queued from before{}",
        batch.n_submitted_nodes(),
        batch.submitted.len(),
        batch.cached,
        batch.still_queued.len(),
        if batch.replaced.is_empty() {
            String::new()
        } else {
            format!("; cancelled {} jobs of another version", batch.replaced.len())
        }
    )
}

fn print_outcome(outcome: &SlurmOutcome) {
    println!(
        "{}: {} nodes, {} done, {} failed, {} skipped, {} jobs still queued or running",
        outcome.experiment,
        outcome.selected,
        outcome.done,
        outcome.failed.len(),
        outcome.skipped,
        outcome.live_jobs
    );
    for (node, error) in &outcome.failed {
        println!("  failed {node}: {error}");
    }
}

pub async fn cancel(place: &Place, experiment: &str, output: Output) -> anyhow::Result<i32> {
    let engine = open_engine(place).await?;
    let cancelled = engine
        .cancel_slurm_jobs(experiment, &SlurmConfig::default())
        .await?;
    if output == Output::Json {
        print_json(&json!({"experiment": experiment, "cancelled": cancelled}))?;
    } else {
        println!("{experiment}: cancelled {} jobs", cancelled.len());
    }
    Ok(0)
}

pub async fn node_job(
    place: &Place,
    experiment_file: &Path,
    node: &str,
    build: &str,
    spec_hash: &str,
    set: &Overrides,
) -> anyhow::Result<i32> {
    let this = this_build()?;
    if this != build {
        eprintln!(
            "error: this job runs build {this} of xslider, but its batch was submitted by build {build}: \
             a node runs only with the binary that planned it; submit the batch again with this binary"
        );
        return Ok(EXIT_WRONG_BUILD);
    }
    let (engine, experiment, dag) = load(place, experiment_file, set).await?;
    let cancel = CancellationToken::new();
    let stop_signal = Arc::new(AtomicI32::new(0));
    let signals = tokio::spawn(cancel_on_signals(cancel.clone(), stop_signal.clone()));
    let summary = engine
        .run_node_job(
            &experiment,
            &dag,
            node,
            spec_hash,
            &RunOptions::default(),
            cancel,
        )
        .await;
    signals.abort();
    let summary = match summary {
        Ok(summary) => summary,
        Err(PipelineError::Usage(message)) => {
            eprintln!("error: {message}");
            return Ok(EXIT_WRONG_BUILD);
        }
        Err(e) => return Err(e.into()),
    };
    engine.registry.close().await;
    if summary.cancelled && stop_signal.load(Ordering::SeqCst) == libc::SIGTERM {
        // Preemption or the time limit's warning: the node checkpointed; back in the queue,
        // it resumes from there. A job cancelled by scancel is past requeueing, which fails.
        if let Ok(job) = std::env::var("SLURM_JOB_ID") {
            let requeued = std::process::Command::new("scontrol")
                .args(["requeue", &job])
                .status()
                .map(|s| s.success())
                .unwrap_or(false);
            eprintln!(
                "{node}: stopped by SIGTERM; {}",
                if requeued {
                    "requeued"
                } else {
                    "not requeued (cancelled)"
                }
            );
        }
        return Ok(128 + libc::SIGTERM);
    }
    eprintln!(
        "{node}: {}",
        if summary.ran == 1 {
            "done"
        } else if summary.cached + summary.done_elsewhere == summary.selected {
            "already done"
        } else {
            "failed"
        }
    );
    Ok(summary.exit_code())
}
