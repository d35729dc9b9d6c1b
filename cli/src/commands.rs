//! One function per subcommand; each returns the process exit code.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicI32, Ordering};
use std::sync::Arc;

use anyhow::Context as _;
use serde_json::json;
use tokio_util::sync::CancellationToken;
use xslider_pipeline::{
    Dag, DirtyReason, Engine, GcMode, KeyPreimage, NodeState, OnFailure, Override, PipelineError,
    RunOptions,
};
use xslider_store::registry::{ExecutionFilter, RegistryLocation};

use crate::{Cli, Command, DagFormat, Executor, Overrides, PositionEffectArgs, StepperMagnetArg};

const EXIT_BAD_INPUT: i32 = 2;

/// Where a command finds its store and registry.
pub struct Place {
    pub store: PathBuf,
    /// Elsewhere than the SQLite file in the store.
    pub registry: Option<RegistryLocation>,
}

pub async fn dispatch(cli: Cli) -> i32 {
    let registry = match cli
        .registry
        .as_deref()
        .map(RegistryLocation::parse)
        .transpose()
    {
        Ok(registry) => registry,
        Err(e) => {
            eprintln!("error: --registry: {e}");
            return EXIT_BAD_INPUT;
        }
    };
    let place = Place {
        store: cli.store,
        registry,
    };
    let result = execute(&place, cli.command).await;
    exit_code(result)
}

/// Hands a command to its group's function, which matches only the commands routed to it.
async fn execute(place: &Place, command: Command) -> anyhow::Result<i32> {
    match command {
        Command::Run {
            executor: Executor::Slurm,
            ..
        }
        | Command::Cancel { .. }
        | Command::NodeJob { .. } => slurm_command(place, command).await,
        Command::Run { .. }
        | Command::Plan { .. }
        | Command::Dag { .. }
        | Command::Report { .. } => experiment_command(place, command).await,
        Command::Status { .. }
        | Command::Runs { .. }
        | Command::Show { .. }
        | Command::Diff { .. }
        | Command::Gc { .. } => store_command(place, command).await,
        Command::Stages { .. } | Command::Sinkhorn { .. } => tool_command(command),
        Command::Bench { .. } => bench(command),
        Command::Record { .. } | Command::Replay { .. } | Command::Simulate { .. } => {
            session_command(command).await
        }
    }
}

/// Usage errors print as they are; others with each cause once and the advice for them.
fn exit_code(result: anyhow::Result<i32>) -> i32 {
    match result {
        Ok(code) => code,
        Err(error) => {
            let code = error
                .downcast_ref::<PipelineError>()
                .map(PipelineError::exit_code)
                .unwrap_or(1);
            if code == EXIT_BAD_INPUT {
                eprintln!("{error}");
            } else {
                eprintln!("error: {}", describe_error(&error));
            }
            code
        }
    }
}

async fn slurm_command(place: &Place, command: Command) -> anyhow::Result<i32> {
    match command {
        Command::Run {
            experiment,
            targets,
            set,
            json,
            executor: Executor::Slurm,
            dry_run,
            detach,
            slurm,
            ..
        } => {
            crate::batch::run_on_slurm(
                place,
                &experiment,
                &set,
                &targets,
                &slurm,
                crate::SlurmRun { dry_run, detach },
                crate::Output::of(json),
            )
            .await
        }
        Command::Cancel { experiment, json } => {
            crate::batch::cancel(place, &experiment, crate::Output::of(json)).await
        }
        Command::NodeJob {
            experiment,
            node,
            build,
            spec_hash,
            set,
        } => crate::batch::node_job(place, &experiment, &node, &build, &spec_hash, &set).await,
        _ => unreachable!("execute routes only the Slurm executor's commands here"),
    }
}

/// The commands that load an experiment: run it here, plan it, export its graph or report it.
async fn experiment_command(place: &Place, command: Command) -> anyhow::Result<i32> {
    match command {
        Command::Run {
            experiment,
            targets,
            set,
            jobs,
            keep_going,
            json,
            ..
        } => {
            let options = RunOptions {
                targets,
                on_failure: if keep_going {
                    OnFailure::KeepGoing
                } else {
                    OnFailure::Stop
                },
                ..RunOptions::default()
            };
            run(place, &experiment, &set, options, jobs, json).await
        }
        Command::Plan {
            experiment,
            targets,
            set,
            json,
        } => plan(place, &experiment, &set, &targets, json).await,
        Command::Dag {
            experiment,
            set,
            format,
        } => dag(place, &experiment, &set, format).await,
        Command::Report {
            experiment,
            set,
            out,
            json,
        } => report(place, &experiment, &set, out.as_deref(), json).await,
        _ => unreachable!("execute routes only the commands on an experiment here"),
    }
}

/// The commands on what the registry and the store already hold.
async fn store_command(place: &Place, command: Command) -> anyhow::Result<i32> {
    match command {
        Command::Status { json } => status(place, json).await,
        Command::Runs {
            experiment,
            state,
            stage,
            node,
            limit,
            json,
        } => {
            let filter = ExecutionFilter {
                experiment,
                state,
                stage,
                node_id: node,
                since_ms: None,
                limit: Some(limit),
            };
            runs(place, &filter, json).await
        }
        Command::Show {
            node,
            experiment,
            json,
        } => show(place, &node, experiment.as_deref(), json).await,
        Command::Diff {
            a,
            b,
            experiment,
            json,
        } => diff(place, &a, &b, experiment.as_deref(), json).await,
        Command::Gc { dry_run, json } => gc(place, dry_run, json).await,
        _ => unreachable!("execute routes only the commands on the store here"),
    }
}

fn tool_command(command: Command) -> anyhow::Result<i32> {
    match command {
        Command::Stages { json, .. } => stages(json),
        Command::Sinkhorn {
            x,
            y,
            epsilon,
            relative,
            debias,
            max_iterations,
            tolerance,
            f32_costs,
            scaling,
            json,
            ..
        } => crate::sinkhorn::run(&crate::sinkhorn::SinkhornArgs {
            x: &x,
            y: &y,
            epsilon,
            relative,
            debias,
            max_iterations,
            tolerance,
            f32_costs,
            scaling,
            json,
        }),
        _ => unreachable!("execute routes only `stages` and `sinkhorn` here"),
    }
}

fn bench(command: Command) -> anyhow::Result<i32> {
    match command {
        Command::Bench {
            what: crate::BenchTarget::Sinkhorn,
            warmup,
            iters,
            ..
        } => bench_sinkhorn(warmup, iters),
        Command::Bench {
            what: crate::BenchTarget::Model,
            device,
            train_batch,
            infer_batch,
            target_share,
            product_rates,
            warmup,
            iters,
            ..
        } => bench_model(
            &device,
            (train_batch, infer_batch, target_share),
            (warmup, iters),
            product_rates,
        ),
        Command::Bench {
            what: crate::BenchTarget::Training,
            device,
            epochs,
            tolerance,
            ..
        } => bench_training(&device, epochs, tolerance),
        _ => unreachable!("execute routes only `bench` here"),
    }
}

/// The commands on recorded or simulated sessions, which need no store.
async fn session_command(command: Command) -> anyhow::Result<i32> {
    match command {
        Command::Record {
            link,
            manifest,
            out,
            duration,
            json,
            ..
        } => {
            crate::acquire::record(&link, &manifest, &out, duration, crate::Output::of(json)).await
        }
        Command::Replay {
            session,
            link,
            speed,
            json,
            ..
        } => crate::acquire::replay(&session, &link, &speed, crate::Output::of(json)).await,
        Command::Simulate {
            out,
            scale,
            domains,
            duration_s,
            seed,
            uncompressed,
            effects,
            json,
            ..
        } => {
            let spec_for = |domain, duration_s| {
                effects.apply(xslider_sim::SessionSpec {
                    compressed: !uncompressed,
                    ..xslider_sim::SessionSpec::with_duration(domain, duration_s, seed)
                })
            };
            simulate(&out, &scale, &domains, duration_s, &spec_for, json)
        }
        _ => unreachable!("execute routes only the commands on sessions here"),
    }
}

/// The error and its causes, each said once, then what the user can do about it. Errors here
/// often include their source in their own message (`registry R: opening: {source}`) and also
/// return it as `source()`, so printing the whole chain would repeat every cause.
pub(crate) fn describe_error(error: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in error.chain() {
        let message = cause.to_string();
        if text.contains(&message) {
            continue;
        }
        if !text.is_empty() {
            text.push_str(": ");
        }
        text.push_str(&message);
    }
    if let Some(advice) = advice(error) {
        text.push_str("\n  ");
        text.push_str(advice);
    }
    text
}

fn advice(error: &anyhow::Error) -> Option<&'static str> {
    error.chain().find_map(|cause| {
        if let Some(e) = cause.downcast_ref::<PipelineError>() {
            e.advice()
        } else if let Some(e) = cause.downcast_ref::<xslider_store::StoreError>() {
            e.advice()
        } else {
            cause
                .downcast_ref::<std::io::Error>()
                .and_then(xslider_store::io_advice)
        }
    })
}

pub(crate) async fn open_engine(place: &Place) -> anyhow::Result<Engine> {
    Ok(Engine::open_with_registry(
        &place.store,
        xslider_stages::builtin_stages(),
        place.registry.as_ref(),
    )
    .await?)
}

fn parse_overrides(set: &Overrides) -> Result<Vec<Override>, PipelineError> {
    set.args
        .iter()
        .map(|arg| Override::parse(arg).map_err(PipelineError::Usage))
        .collect()
}

pub(crate) async fn load(
    store: &Place,
    experiment: &Path,
    set: &Overrides,
) -> anyhow::Result<(Engine, xslider_pipeline::Experiment, Dag)> {
    let overrides = parse_overrides(set)?;
    let engine = open_engine(store).await?;
    // The report section is checked here too, so that a typo in it fails before a batch runs.
    let (experiment, _) = xslider_reports::load_experiment(experiment, &engine.kinds, &overrides)
        .map_err(PipelineError::from)?;
    let dag = Dag::expand(&experiment);
    Ok((engine, experiment, dag))
}

/// `--set a=1 --set b=2`, for listings.
fn overrides_text(overrides: &[String]) -> String {
    overrides
        .iter()
        .map(|o| format!("--set {o}"))
        .collect::<Vec<_>>()
        .join(" ")
}

pub(crate) fn print_json(value: &impl serde::Serialize) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    serde_json::to_writer_pretty(&mut out, value)?;
    writeln!(out)?;
    Ok(())
}

async fn run(
    store: &Place,
    experiment: &Path,
    set: &Overrides,
    mut options: RunOptions,
    jobs: Option<usize>,
    json: bool,
) -> anyhow::Result<i32> {
    let (engine, experiment, dag) = load(store, experiment, set).await?;
    if let Some(jobs) = jobs {
        options.jobs = jobs.max(1);
    }
    let cancel = CancellationToken::new();
    let stop_signal = Arc::new(AtomicI32::new(0));
    let signals = tokio::spawn(cancel_on_signals(cancel.clone(), stop_signal.clone()));
    let (sender, receiver) = tokio::sync::mpsc::unbounded_channel();
    let display = tokio::spawn(crate::progress::show_progress(receiver));
    let summary = engine
        .run(&experiment, &dag, &options, Some(sender), cancel)
        .await;
    let _ = display.await;
    signals.abort();
    let summary = summary?;
    if json {
        print_json(&summary)?;
    } else {
        println!(
            "{}: {} nodes, {} cached, {} ran, {} done by another runner, {} failed, {} skipped{} in {:.1} s",
            summary.experiment,
            summary.selected,
            summary.cached,
            summary.ran,
            summary.done_elsewhere,
            summary.failed.len(),
            summary.skipped,
            if summary.cancelled { ", CANCELLED" } else { "" },
            summary.wall_ms as f64 / 1000.0
        );
        for (node, error) in &summary.failed {
            println!("  failed {node}: {error}");
        }
        print_where_results_are(&engine, &experiment);
    }
    match stop_signal.load(Ordering::SeqCst) {
        0 => Ok(summary.exit_code()),
        // A run stopped by a signal exits as the shell reports a process killed by it.
        signal => Ok(128 + signal),
    }
}

/// The store and the commands that look at what a run left there.
fn print_where_results_are(engine: &Engine, experiment: &xslider_pipeline::Experiment) {
    let root = engine.store.root();
    let mut store = if root == Path::new(".xslider") {
        String::new()
    } else {
        format!(" --store {}", root.display())
    };
    if engine.registry.path().is_none() {
        store.push_str(&format!(" --registry {}", engine.registry.location()));
    }
    let commands = [
        (
            format!("report {}", experiment.name),
            "metrics over seed groups",
        ),
        ("status".to_owned(), "progress of each experiment"),
        ("runs --state failed".to_owned(), "what failed, and why"),
    ];
    let width = commands.iter().map(|(c, _)| c.len()).max().unwrap_or(0);
    println!("results in {}:", root.display());
    for (command, what) in commands {
        println!("  xslider{store} {command:<width$}  {what}");
    }
}

/// Ctrl-C and SIGTERM (service managers, containers and batch schedulers stop with it) both
/// stop launching and cancel running stages through their token; the same signal a second time
/// exits at once. `stop_signal` records which signal it was, for the exit code.
pub(crate) async fn cancel_on_signals(cancel: CancellationToken, stop_signal: Arc<AtomicI32>) {
    #[cfg(unix)]
    let mut terminate =
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(stream) => stream,
            Err(e) => {
                eprintln!("warning: cannot handle SIGTERM: {e}");
                return;
            }
        };
    #[cfg(unix)]
    let (signal, name) = tokio::select! {
        r = tokio::signal::ctrl_c() => { if r.is_err() { return; } (libc::SIGINT, "Ctrl-C") }
        _ = terminate.recv() => (libc::SIGTERM, "SIGTERM"),
    };
    #[cfg(not(unix))]
    let (signal, name) = match tokio::signal::ctrl_c().await {
        Ok(()) => (2, "Ctrl-C"),
        Err(_) => return,
    };
    stop_signal.store(signal, Ordering::SeqCst);
    eprintln!(
        "\n{name}: cancelling: waiting for running stages to stop ({name} again to abort at once)"
    );
    cancel.cancel();
    #[cfg(unix)]
    if signal == libc::SIGTERM {
        terminate.recv().await;
    } else {
        let _ = tokio::signal::ctrl_c().await;
    }
    #[cfg(not(unix))]
    let _ = tokio::signal::ctrl_c().await;
    std::process::exit(128 + signal);
}

async fn plan(
    store: &Place,
    experiment: &Path,
    set: &Overrides,
    targets: &[String],
    json: bool,
) -> anyhow::Result<i32> {
    let (engine, experiment, dag) = load(store, experiment, set).await?;
    let plan = engine.plan(&experiment, &dag, targets).await?;
    if json {
        let data: Vec<_> = experiment.data.values().map(data_source_json).collect();
        let mut value = serde_json::to_value(&plan)?;
        value["data"] = serde_json::Value::Array(data);
        print_json(&value)?;
        return Ok(0);
    }
    let mut out = std::io::stdout().lock();
    print_data_sources(&mut out, &experiment)?;
    for node in &plan.nodes {
        let state = match node.state {
            NodeState::Cached => "cached ",
            NodeState::Run => "run    ",
            NodeState::Pending => "pending",
        };
        let reasons: Vec<String> = node.reasons.iter().map(DirtyReason::to_string).collect();
        if reasons.is_empty() {
            writeln!(out, "{state} {}", node.node_id)?;
        } else {
            writeln!(out, "{state} {}  ({})", node.node_id, reasons.join("; "))?;
        }
    }
    writeln!(
        out,
        "{} nodes: {} cached, {} to run, {} waiting on upstream",
        plan.nodes.len(),
        plan.count(NodeState::Cached),
        plan.count(NodeState::Run),
        plan.count(NodeState::Pending)
    )?;
    Ok(0)
}

/// A data source as `dag` and `plan` show it: its pattern, and each instance's coordinates and
/// path (what `discover` found, and what did not match).
fn data_source_json(source: &xslider_pipeline::config::DataSource) -> serde_json::Value {
    let instances: Vec<_> = source
        .instances
        .iter()
        .map(|i| json!({"axes": i.axes, "path": i.path}))
        .collect();
    json!({
        "name": source.name,
        "path": source.pattern,
        "axes": source.axes,
        "instances": instances,
        "unmatched": source.unmatched,
    })
}

/// The swept data sources' values, one line each, and what `discover` left unmatched.
fn print_data_sources(
    out: &mut impl Write,
    experiment: &xslider_pipeline::config::Experiment,
) -> std::io::Result<()> {
    for source in experiment.data.values().filter(|s| !s.axes.is_empty()) {
        let mut per_axis = Vec::new();
        for axis in &source.axes {
            let mut values: Vec<&xslider_pipeline::ParamValue> =
                source.instances.iter().map(|i| &i.axes[axis]).collect();
            values.sort_by(|a, b| xslider_pipeline::config::compare_values(a, b));
            values.dedup();
            let mut shown: Vec<String> = values.iter().take(10).map(|v| v.to_string()).collect();
            if values.len() > 10 {
                shown.push(format!("... {} in all", values.len()));
            }
            per_axis.push(format!("{axis} = {}", shown.join(", ")));
        }
        writeln!(
            out,
            "data.{}: {} instances of {} ({})",
            source.name,
            source.instances.len(),
            source.pattern,
            per_axis.join("; ")
        )?;
        for path in &source.unmatched {
            writeln!(
                out,
                "data.{}: not matching the pattern: {}",
                source.name,
                path.display()
            )?;
        }
    }
    Ok(())
}

async fn dag(
    store: &Place,
    experiment: &Path,
    set: &Overrides,
    format: DagFormat,
) -> anyhow::Result<i32> {
    let (_engine, experiment, dag) = load(store, experiment, set).await?;
    match format {
        DagFormat::Dot => print!("{}", dag.to_dot(&experiment)),
        DagFormat::Mermaid => print!("{}", dag.to_mermaid(&experiment)),
        DagFormat::Json => {
            let nodes: Vec<_> = dag.nodes.iter().map(|n| json!({"id": n.id, "stage": n.stage, "kind": n.kind, "axes": n.axes, "seed": n.seed, "group": n.group_id, "params": n.params})).collect();
            let edges: Vec<_> = dag.edges().into_iter().map(|(a, b, slot)| json!({"from": dag.nodes[a].id, "to": dag.nodes[b].id, "slot": slot})).collect();
            let data: Vec<_> = experiment.data.values().map(data_source_json).collect();
            print_json(
                &json!({"experiment": experiment.name, "overrides": experiment.overrides, "data": data, "nodes": nodes, "edges": edges}),
            )?;
        }
    }
    Ok(0)
}

async fn status(store: &Place, json: bool) -> anyhow::Result<i32> {
    let engine = open_engine(store).await?;
    let progress = engine.registry.progress().await?;
    if json {
        let mut rows = Vec::new();
        for p in &progress {
            let groups = engine.registry.seed_group_progress(p.experiment.id).await?;
            let running = engine.registry.running_series(p.experiment.id).await?;
            rows.push(json!({"progress": p, "seed_groups": groups, "running_series": running}));
        }
        print_json(&rows)?;
        return Ok(0);
    }
    if progress.is_empty() {
        println!(
            "no experiment recorded in {}",
            engine.store.root().display()
        );
    }
    for p in &progress {
        println!(
            "{}: {}/{} nodes done, {} running, {} failed; seed groups complete {}/{}  ({})",
            p.experiment.name,
            p.n_done,
            p.n_nodes,
            p.n_running,
            p.n_failed,
            p.n_seed_groups_complete,
            p.n_seed_groups,
            p.experiment.path
        );
        if !p.experiment.overrides.is_empty() {
            println!("  overrides {}", overrides_text(&p.experiment.overrides));
        }
        for g in engine.registry.seed_group_progress(p.experiment.id).await? {
            if g.group.n_seeds > 1 {
                println!(
                    "  {} {}: {}/{} seeds done",
                    g.group.stage, g.group.axes_json, g.n_done, g.group.n_seeds
                );
            }
        }
        // A running training's newest epoch, one line per node.
        let running = engine.registry.running_series(p.experiment.id).await?;
        let mut by_node: Vec<(&str, Vec<&xslider_store::registry::RunningSeries>)> = Vec::new();
        for r in &running {
            match by_node.last_mut() {
                Some((node, points)) if *node == r.node_id => points.push(r),
                _ => by_node.push((&r.node_id, vec![r])),
            }
        }
        for (node, points) in by_node {
            let step = points.iter().map(|p| p.step).max().unwrap_or(0);
            let values: Vec<String> = points
                .iter()
                .filter(|p| p.step == step)
                .map(|p| format!("{} {:.5}", p.name, p.value))
                .collect();
            let running_for = points[0]
                .started_at_ms
                .map(|t| {
                    format!(
                        ", running {:.0} s",
                        (xslider_store::now_ms() - t) as f64 / 1e3
                    )
                })
                .unwrap_or_default();
            println!(
                "  {node}: {} at step {step}{running_for}",
                values.join(", ")
            );
        }
    }
    Ok(0)
}

async fn runs(store: &Place, filter: &ExecutionFilter, json: bool) -> anyhow::Result<i32> {
    let engine = open_engine(store).await?;
    let rows = engine.registry.executions(filter).await?;
    if json {
        print_json(&rows)?;
        return Ok(0);
    }
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "{:>6}  {:<11} {:>9}  {:<16} node",
        "id", "state", "wall", "experiment"
    )?;
    for r in rows {
        let wall = r
            .wall_ms
            .map(|w| format!("{:.2}s", w as f64 / 1000.0))
            .unwrap_or_default();
        writeln!(
            out,
            "{:>6}  {:<11} {:>9}  {:<16} {}",
            r.id, r.state, wall, r.experiment, r.node_id
        )?;
        if let Some(reason) = r.reason.filter(|_| r.state != "cached") {
            writeln!(out, "        because: {reason}")?;
        }
        if let Some(error) = r.error {
            writeln!(out, "        {error}")?;
        }
    }
    Ok(0)
}

async fn show(
    store: &Place,
    node_id: &str,
    experiment: Option<&str>,
    json: bool,
) -> anyhow::Result<i32> {
    let engine = open_engine(store).await?;
    let (experiment_name, node) = recorded_node(&engine, node_id, experiment).await?;
    let key = node.current_key.clone();
    let preimage = match &key {
        Some(k) => engine.registry.preimage(k).await?,
        None => None,
    };
    let done = match &key {
        Some(k) => engine.registry.done_execution(k).await?,
        None => None,
    };
    let artifacts: Vec<_> = done
        .as_ref()
        .map(|(_, outputs, _, _)| outputs.iter().map(|o| json!({"name": o.name, "hash": o.hash, "path": engine.store.object_path(&o.hash)})).collect())
        .unwrap_or_default();
    let overrides = engine
        .registry
        .experiment(&experiment_name)
        .await?
        .map(|e| e.overrides)
        .unwrap_or_default();
    let value = json!({
        "experiment": experiment_name,
        "overrides": overrides,
        "node": node,
        "params": serde_json::from_str::<serde_json::Value>(&node.params_json)?,
        "key": key,
        "preimage": preimage.as_deref().map(serde_json::from_str::<serde_json::Value>).transpose()?,
        "execution": done.as_ref().map(|d| &d.0),
        "artifacts": artifacts,
        "metrics": done.as_ref().map(|d| d.2.iter().map(|(n, v)| (n.clone(), json!(v))).collect::<serde_json::Map<_, _>>()),
        "series": done.as_ref().map(|d| &d.3),
    });
    if json {
        print_json(&value)?;
        return Ok(0);
    }
    println!(
        "node        {} ({}, experiment {experiment_name})",
        node.node_id, node.kind
    );
    println!("seed        {}  group {}", node.seed, node.group_id);
    if !overrides.is_empty() {
        println!("overrides   {}", overrides_text(&overrides));
    }
    println!("params      {}", node.params_json);
    println!(
        "key         {}",
        key.as_deref()
            .unwrap_or("(not known yet: an input has not been computed)")
    );
    if let Some(p) = &preimage {
        println!("pre-image   {p}");
    }
    match &done {
        None => println!("state       not done"),
        Some((execution, outputs, metrics, series)) => {
            print_done_execution(&engine, execution, outputs, metrics, series.len())
        }
    }
    Ok(0)
}

/// The one recorded node of that id (in `experiment`, where given); a usage error where there
/// is none or it is in several experiments.
async fn recorded_node(
    engine: &Engine,
    node_id: &str,
    experiment: Option<&str>,
) -> anyhow::Result<(String, xslider_store::registry::NodeRecord)> {
    let nodes = engine.registry.node(experiment, node_id).await?;
    match nodes.as_slice() {
        [] => Err(PipelineError::Usage(format!(
            "no node `{node_id}` is recorded (see `xslider plan` for node ids)"
        ))
        .into()),
        [one] => Ok(one.clone()),
        many => {
            let names: Vec<&str> = many.iter().map(|(e, _)| e.as_str()).collect();
            Err(PipelineError::Usage(format!(
                "node `{node_id}` is in several experiments ({}); pass --experiment",
                names.join(", ")
            ))
            .into())
        }
    }
}

/// `show`'s lines for a node's done execution: where and how long it ran, its log, artifacts,
/// metrics and how many series points it recorded.
fn print_done_execution(
    engine: &Engine,
    execution: &xslider_store::registry::ExecutionRow,
    outputs: &[xslider_store::registry::OutputRecord],
    metrics: &[(String, f64)],
    series_points: usize,
) {
    println!(
        "execution   #{} {} in {} ms on {}:{}",
        execution.id,
        execution.state,
        execution.wall_ms.unwrap_or(0),
        execution.host.as_deref().unwrap_or("?"),
        execution.pid.unwrap_or(0)
    );
    if let Some(log) = &execution.log_path {
        println!("log         {log}");
    }
    for o in outputs {
        println!(
            "artifact    {} = {}",
            o.name,
            engine.store.object_path(&o.hash).display()
        );
    }
    for (name, v) in metrics {
        println!("metric      {name} = {v}");
    }
    if series_points > 0 {
        println!("series      {series_points} points");
    }
}

async fn resolve_preimage(
    engine: &Engine,
    reference: &str,
    experiment: Option<&str>,
) -> anyhow::Result<(String, KeyPreimage)> {
    let key = if reference.len() == 64 && reference.bytes().all(|b| b.is_ascii_hexdigit()) {
        reference.to_owned()
    } else {
        let nodes = engine.registry.node(experiment, reference).await?;
        let [(_, node)] = nodes.as_slice() else {
            return Err(PipelineError::Usage(format!(
                "`{reference}` names no single recorded node (pass a key, or --experiment)"
            ))
            .into());
        };
        node.current_key
            .clone()
            .ok_or_else(|| PipelineError::Usage(format!("node `{reference}` has no key yet")))?
    };
    let json = engine
        .registry
        .preimage(&key)
        .await?
        .ok_or_else(|| PipelineError::Usage(format!("no pre-image recorded for key {key}")))?;
    Ok((
        key,
        serde_json::from_str(&json).context("reading a recorded pre-image")?,
    ))
}

async fn diff(
    store: &Place,
    a: &str,
    b: &str,
    experiment: Option<&str>,
    json: bool,
) -> anyhow::Result<i32> {
    let engine = open_engine(store).await?;
    let (key_a, pre_a) = resolve_preimage(&engine, a, experiment).await?;
    let (key_b, pre_b) = resolve_preimage(&engine, b, experiment).await?;
    let reasons = xslider_pipeline::key::diff_preimages(
        &pre_a,
        &pre_b,
        xslider_pipeline::key::InputHashes::Known,
    );
    if json {
        print_json(&json!({"a": key_a, "b": key_b, "differences": reasons}))?;
    } else if reasons.is_empty() {
        println!("same pre-image ({key_a})");
    } else {
        for r in reasons {
            println!("{r}");
        }
    }
    Ok(0)
}

/// `experiment` is a recorded experiment's name, or its file; with a file, `--set` names the
/// overrides the report is for, and they must be those of the experiment's latest plan.
async fn report(
    store: &Place,
    experiment: &str,
    set: &Overrides,
    out_dir: Option<&Path>,
    json: bool,
) -> anyhow::Result<i32> {
    let engine = open_engine(store).await?;
    let mut loaded_spec = None;
    let (name, asked) = if Path::new(experiment).is_file() {
        let (loaded, spec) = xslider_reports::load_experiment(
            Path::new(experiment),
            &engine.kinds,
            &parse_overrides(set)?,
        )
        .map_err(PipelineError::from)?;
        loaded_spec = Some(spec);
        (loaded.name, Some(loaded.overrides))
    } else if !set.args.is_empty() {
        return Err(PipelineError::Usage(format!(
            "--set needs the experiment's file, and `{experiment}` is not a file"
        ))
        .into());
    } else {
        (experiment.to_owned(), None)
    };
    let unknown = || {
        PipelineError::Usage(format!(
            "no experiment `{name}` in the registry (run it first, or see `xslider status`)"
        ))
    };
    let recorded = engine
        .registry
        .experiment(&name)
        .await?
        .ok_or_else(unknown)?;
    if let Some(asked) = asked.filter(|asked| *asked != recorded.overrides) {
        return Err(overrides_differ(&name, &recorded.overrides, &asked).into());
    }
    let spec = match loaded_spec {
        Some(spec) => spec,
        None => spec_as_last_planned(&engine, &recorded)?,
    };
    let report =
        xslider_reports::build_report(&engine.registry, &engine.store, &spec, &name).await?;
    let rows = xslider_reports::seed_group_report(&engine.registry, &name).await?;
    if let Some(dir) = out_dir {
        let generated = format!(
            "Generated {}.",
            xslider_store::utc_timestamp(xslider_store::now_ms())
        );
        let written = xslider_reports::write_report(&report, dir, &generated)?;
        if !json {
            println!(
                "wrote {} files; open {}",
                written.len(),
                dir.join("index.html").display()
            );
        }
    }
    if json {
        print_json(
            &json!({"experiment": name, "overrides": recorded.overrides, "rows": rows, "report": report}),
        )?;
        return Ok(0);
    }
    print!("{}", xslider_reports::terminal(&report));
    Ok(0)
}

/// The error for a report asked with other overrides than the experiment last ran with.
fn overrides_differ(name: &str, recorded: &[String], asked: &[String]) -> PipelineError {
    let said = |o: &[String]| {
        if o.is_empty() {
            "no overrides".to_owned()
        } else {
            overrides_text(o)
        }
    };
    PipelineError::Usage(format!(
        "`{name}` was last run with {}, not {}: run it with these overrides first",
        said(recorded),
        said(asked)
    ))
}

/// The report section of the file the experiment was last planned from, with the overrides it
/// was planned with; every metric of every stage, with a warning, where that file no longer
/// loads.
fn spec_as_last_planned(
    engine: &Engine,
    recorded: &xslider_store::registry::ExperimentRow,
) -> anyhow::Result<xslider_reports::ReportSpec> {
    let overrides = recorded
        .overrides
        .iter()
        .map(|o| Override::parse(o))
        .collect::<Result<Vec<_>, _>>()
        .map_err(PipelineError::Usage)?;
    match xslider_reports::load_experiment(Path::new(&recorded.path), &engine.kinds, &overrides) {
        Ok((_, spec)) => Ok(spec),
        Err(e) => {
            eprintln!(
                "warning: {}: {e}; reporting every metric of every stage",
                recorded.path
            );
            Ok(xslider_reports::ReportSpec::default())
        }
    }
}

async fn gc(store: &Place, dry_run: bool, json: bool) -> anyhow::Result<i32> {
    let engine = open_engine(store).await?;
    let report = engine
        .gc(if dry_run {
            GcMode::DryRun
        } else {
            GcMode::Delete
        })
        .await?;
    if json {
        print_json(&report)?;
    } else {
        println!(
            "{} {} unreferenced artifacts ({:.1} MB), kept {}; removed {} temporaries and {} work directories",
            if dry_run { "would remove" } else { "removed" },
            report.removed,
            report.removed_bytes as f64 / 1e6,
            report.kept,
            report.temporaries_removed,
            report.work_dirs_removed
        );
    }
    Ok(0)
}

fn bench_sinkhorn(warmup: usize, iters: usize) -> anyhow::Result<i32> {
    let bench = xslider_models::bench::sinkhorn(512, 66, 0.1, 100, warmup, iters);
    print_json(&json!({
        "available_parallelism": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "rayon_threads": std::env::var("RAYON_NUM_THREADS").ok(),
        "reference_divergence": bench.reference_divergence,
        "reference_iterations": bench.reference_iterations,
        "cases": bench.cases,
    }))?;
    Ok(0)
}

fn bench_training(device: &str, epochs: usize, tolerance: f64) -> anyhow::Result<i32> {
    let device_handle = xslider_models::device::pick(device)?;
    let check = xslider_models::bench::training_check(&device_handle, device, epochs, tolerance)?;
    println!("{}", serde_json::to_string(&check)?);
    if !check.agrees {
        eprintln!(
            "error: training on {device} differs from the CPU's by {:.3e} (relative), beyond {tolerance:.1e}",
            check.max_relative_difference
        );
        return Ok(1);
    }
    Ok(0)
}

fn bench_model(
    device: &str,
    (train_batch, infer_batch, target_batch_share): (usize, usize, f64),
    (warmup, iters): (usize, usize),
    product_rates: bool,
) -> anyhow::Result<i32> {
    let device_handle = xslider_models::device::pick(device)?;
    let options = xslider_models::bench::BenchOptions {
        train_batch,
        infer_batch,
        target_batch_share,
        warmup,
        iters,
        product_rates,
        ..Default::default()
    };
    let report = xslider_models::bench::run(&options, &device_handle);
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "device": device,
            "available_parallelism": threads,
            "rayon_threads": std::env::var("RAYON_NUM_THREADS").ok(),
            "cpu_kernels": xslider_models::host_gemm::kernel_level().name(),
            "report": report,
        }))?
    );
    Ok(0)
}

fn stages(json: bool) -> anyhow::Result<i32> {
    let registry = xslider_stages::builtin_stages();
    let kinds: Vec<_> = registry
        .kinds()
        .map(|s| {
            json!({
                "kind": s.kind(),
                "version": s.version(),
                "doc": s.doc(),
                "params": s.params().iter().map(|p| json!({"name": p.name, "type": p.ty.describe(), "default": p.default, "doc": p.doc})).collect::<Vec<_>>(),
                "inputs": s.inputs().iter().map(|i| json!({"name": i.name, "many": i.arity == xslider_pipeline::Arity::Many, "doc": i.doc})).collect::<Vec<_>>(),
                "outputs": s.outputs().iter().map(|o| json!({"name": o.name, "format": o.format, "doc": o.doc})).collect::<Vec<_>>(),
            })
        })
        .collect();
    if json {
        print_json(&kinds)?;
        return Ok(0);
    }
    for s in registry.kinds() {
        println!("{} (v{}): {}", s.kind(), s.version(), s.doc());
        for p in s.params() {
            let default = p
                .default
                .as_ref()
                .map(|d| format!(" [default {d}]"))
                .unwrap_or_else(|| " [required]".into());
            println!(
                "  param  {}: {}{default}: {}",
                p.name,
                p.ty.describe(),
                p.doc
            );
        }
        for i in s.inputs() {
            println!(
                "  input  {}{}: {}",
                i.name,
                if i.arity == xslider_pipeline::Arity::Many {
                    " (many)"
                } else {
                    ""
                },
                i.doc
            );
        }
        for o in s.outputs() {
            println!("  output {} ({}): {}", o.name, o.format, o.doc);
        }
    }
    Ok(0)
}

impl PositionEffectArgs {
    /// `spec` with these switches.
    fn apply(&self, spec: xslider_sim::SessionSpec) -> xslider_sim::SessionSpec {
        use xslider_sim::{HoldingCurrent, StepperMagnet};
        xslider_sim::SessionSpec {
            lever_arm: !self.no_lever_arm,
            stepper_field: !self.no_stepper_field,
            stepper_magnet: match self.stepper_magnet {
                StepperMagnetArg::ShaftPhase => StepperMagnet::ShaftPhase,
                StepperMagnetArg::Fixed => StepperMagnet::Fixed,
            },
            holding_current: if self.no_holding_current {
                HoldingCurrent::Off
            } else {
                HoldingCurrent::Energised
            },
            rail_tilt: !self.no_rail_tilt,
            carriage_play: !self.no_carriage_play,
            frame_vibration: !self.no_frame_vibration,
            motor_heat: !self.no_motor_heat,
            ..spec
        }
    }
}

/// Simulates one session per domain, domains in parallel on all cores; `spec_for(domain,
/// duration_s)` is a domain's session.
fn simulate(
    out: &Path,
    scale: &str,
    domains: &[u32],
    duration_s: Option<f64>,
    spec_for: &(dyn Fn(u32, f64) -> xslider_sim::SessionSpec + Sync),
    json: bool,
) -> anyhow::Result<i32> {
    use std::str::FromStr;
    let scale = xslider_sim::Scale::from_str(scale).map_err(|_| {
        PipelineError::Usage(format!("unknown scale `{scale}`: expected smoke or paper"))
    })?;
    if let Some(bad) = domains.iter().find(|d| **d > 7) {
        return Err(PipelineError::Usage(format!(
            "domain {bad} is not a slider position (0 to 7)"
        ))
        .into());
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let duration_s = duration_s.unwrap_or(scale.session_duration_s());
    let started = std::time::Instant::now();
    let workers = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..workers.min(domains.len()) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(&domain) = domains.get(i) else { break };
                let spec = spec_for(domain, duration_s);
                // One folder per domain, as a swept data source reads a campaign:
                // `path: DIR/domain{domain}`.
                let result =
                    xslider_sim::simulate_session(&spec, &out.join(format!("domain{domain}")));
                results.lock().expect("results lock").push((domain, result));
            });
        }
    });
    let mut results = results.into_inner().expect("results lock");
    results.sort_by_key(|(d, _)| *d);
    let mut rows = Vec::new();
    for (domain, result) in results {
        let summary = result.with_context(|| format!("simulating domain {domain}"))?;
        rows.push(json!({
            "domain": domain,
            "session": summary.session_path,
            "manifest": summary.manifest_path,
            "imu_samples": summary.n_imu_samples,
            "slam_poses": summary.n_slam,
            "distance_m": summary.distance_m,
            "lost_packets": summary.n_lost_packets,
        }));
    }
    if json {
        print_json(&json!({"sessions": rows, "wall_s": started.elapsed().as_secs_f64()}))?;
    } else {
        for row in &rows {
            println!(
                "domain {}: {} ({} m, {} lost packets)",
                row["domain"],
                row["session"].as_str().unwrap_or(""),
                row["distance_m"],
                row["lost_packets"]
            );
        }
        println!(
            "{} sessions of {:.0} s in {:.1} s",
            rows.len(),
            duration_s,
            started.elapsed().as_secs_f64()
        );
    }
    Ok(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An error that, like `StoreError::Database`, puts its source in its own message and also
    /// returns it as its source.
    #[derive(Debug)]
    struct Repeats(&'static str, Option<Box<Repeats>>);

    impl std::fmt::Display for Repeats {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            match &self.1 {
                Some(source) => write!(f, "{}: {source}", self.0),
                None => f.write_str(self.0),
            }
        }
    }

    impl std::error::Error for Repeats {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            self.1.as_deref().map(|e| e as _)
        }
    }

    #[test]
    fn each_cause_is_said_once() {
        let inner = Repeats("(code: 13) database or disk is full", None);
        let middle = Repeats("error returned from database", Some(Box::new(inner)));
        let error = anyhow::Error::new(Repeats("recording failure", Some(Box::new(middle))))
            .context("registry S/registry.sqlite");
        assert_eq!(
            describe_error(&error),
            "registry S/registry.sqlite: recording failure: error returned from database: (code: 13) database or disk is full"
        );
    }

    #[test]
    fn a_full_disk_says_what_to_do() {
        let error = anyhow::Error::new(std::io::Error::from(std::io::ErrorKind::StorageFull))
            .context("writing an artifact");
        let text = describe_error(&error);
        assert!(
            text.ends_with(&format!("\n  {}", xslider_store::DISK_FULL_ADVICE)),
            "{text}"
        );
    }
}
