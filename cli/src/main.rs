//! `xslider`: the only place that prints, installs logging and (later) picks the burn backend.

mod acquire;
mod batch;
mod commands;
mod progress;
mod sinkhorn;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};

#[derive(Parser)]
#[command(
    name = "xslider",
    version,
    about = "Deep inertial navigation experiments as cached, resumable DAGs"
)]
struct Cli {
    /// Store directory: artifacts, registry and logs.
    #[arg(long, global = true, env = "XSLIDER_STORE", default_value = ".xslider")]
    store: PathBuf,
    /// Run registry, if not the SQLite file in the store: a PostgreSQL database that runners on
    /// many machines share, `postgres://USER@HOST:PORT/DATABASE` (the password from PGPASSWORD
    /// or a password file, PGPASSFILE or ~/.pgpass; never shown).
    #[arg(long, global = true, env = "XSLIDER_REGISTRY", hide_env_values = true)]
    registry: Option<String>,
    #[command(subcommand)]
    command: Command,
}

/// `--set PATH=VALUE`, repeatable: changes one key of the experiment before it is validated.
#[derive(clap::Args, Clone, Default)]
pub struct Overrides {
    /// Override a key of the experiment file, e.g. `--set stages.train.params.epochs=60`
    /// (VALUE is YAML; repeatable, applied in order).
    #[arg(long = "set", value_name = "PATH=VALUE")]
    pub args: Vec<String>,
}

/// How a command prints its result: for a person, or one JSON document (`--json`).
#[derive(Clone, Copy, PartialEq, Eq)]
pub enum Output {
    Text,
    Json,
}

impl Output {
    pub fn of(json: bool) -> Output {
        if json {
            Output::Json
        } else {
            Output::Text
        }
    }
}

/// How `run --executor slurm` submits: `--dry-run` only prints the job scripts, `--detach`
/// exits once the jobs are submitted.
#[derive(Clone, Copy, Default)]
pub struct SlurmRun {
    pub dry_run: bool,
    pub detach: bool,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Executor {
    Local,
    Slurm,
}

/// Where Slurm jobs go: the site's partition, account and QoS, and any other `sbatch` option.
#[derive(clap::Args, Clone, Default)]
pub struct SlurmArgs {
    #[arg(long, env = "XSLIDER_SLURM_PARTITION")]
    pub slurm_partition: Option<String>,
    #[arg(long, env = "XSLIDER_SLURM_ACCOUNT")]
    pub slurm_account: Option<String>,
    #[arg(long, env = "XSLIDER_SLURM_QOS")]
    pub slurm_qos: Option<String>,
    /// One more `sbatch` option for every job, e.g. `--slurm-option=--constraint=a100`
    /// (repeatable).
    #[arg(long = "slurm-option", value_name = "OPTION")]
    pub slurm_options: Vec<String>,
    /// The cluster's MaxArraySize (`scontrol show config`): arrays hold one task fewer.
    #[arg(long, default_value_t = 1001)]
    pub slurm_max_array_size: usize,
}

/// The global `--store` and `--registry` declared again, hidden, in the commands that use
/// neither, so that their `--help` does not list options that mean nothing to them (a local
/// argument of the same name takes the global's place there).
#[derive(clap::Args, Clone, Default)]
pub struct NoStore {
    #[arg(long, hide = true)]
    store: Option<PathBuf>,
    #[arg(long, hide = true)]
    registry: Option<String>,
}

/// How `record` and `replay` reach the broker.
#[derive(clap::Args, Clone)]
pub struct BrokerArgs {
    /// `mqtt://HOST:PORT`, or `mqtts://HOST:PORT` for TLS.
    #[arg(long)]
    pub broker: String,
    /// The rig's topic prefix: topics are PREFIX/imu1, ... (default: the bare names).
    #[arg(long, default_value = "")]
    pub prefix: String,
    /// MQTT client id (default `xslider-recorder` or `xslider-replay`): the broker keeps a
    /// recorder's session under it while the recorder is away.
    #[arg(long)]
    pub client_id: Option<String>,
    #[arg(long)]
    pub username: Option<String>,
    /// PEM certificate of the authority that signed a TLS broker's (`mqtts://`) certificate.
    #[arg(long)]
    pub ca_file: Option<PathBuf>,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum DagFormat {
    Dot,
    Mermaid,
    Json,
}

/// `simulate`'s position effects, all on unless switched off (docs/simulator.md says what
/// each one is); the same switches as the `simulate` stage's parameters.
#[derive(clap::Args, Clone)]
pub struct PositionEffectArgs {
    /// IMU2's kinematics are those over the turning centre in every domain.
    #[arg(long)]
    pub no_lever_arm: bool,
    /// No stepper motor field in IMU2's magnetometer.
    #[arg(long)]
    pub no_stepper_field: bool,
    /// The stepper's magnet: a NEMA 11 rotor whose transverse part turns with the shaft's
    /// angle at the stop, or one weaker fixed dipole.
    #[arg(long, value_enum, default_value = "shaft-phase")]
    pub stepper_magnet: StepperMagnetArg,
    /// The stepper driver lets the coils go at the stop (no holding field, no holding heat).
    #[arg(long)]
    pub no_holding_current: bool,
    /// IMU2's orientation ignores the rail's bow and twist.
    #[arg(long)]
    pub no_rail_tilt: bool,
    /// The carriage sits square, without a per-session angle in its play.
    #[arg(long)]
    pub no_carriage_play: bool,
    /// The frame under the rail does not bend.
    #[arg(long)]
    pub no_frame_vibration: bool,
    /// The stepper motor's heat does not reach IMU2.
    #[arg(long)]
    pub no_motor_heat: bool,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum StepperMagnetArg {
    ShaftPhase,
    Fixed,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum BenchTarget {
    Model,
    Sinkhorn,
    /// The canonical tracker trained on `--device` (burn's tensor path) against the CPU's host
    /// kernels, epoch by epoch; exits 1 where the losses disagree beyond `--tolerance`.
    Training,
}

#[derive(Subcommand)]
enum Command {
    /// Run an experiment, or only what the named targets need.
    Run {
        experiment: PathBuf,
        /// Node ids, stage names or stage kinds; with their upstream nodes.
        targets: Vec<String>,
        #[command(flatten)]
        set: Overrides,
        /// Stages running at once.
        #[arg(long, short = 'j')]
        jobs: Option<usize>,
        /// After a failure, keep running the nodes that do not depend on it.
        #[arg(long, short = 'k')]
        keep_going: bool,
        /// Print the run summary as JSON.
        #[arg(long)]
        json: bool,
        /// Where nodes run: `local` (this process) or `slurm` (one batch job per node, or
        /// job arrays, chained by Slurm's dependencies).
        #[arg(long, value_enum, env = "XSLIDER_EXECUTOR", default_value = "local")]
        executor: Executor,
        /// With `--executor slurm`: print the job scripts it would submit, submit nothing.
        #[arg(long)]
        dry_run: bool,
        /// With `--executor slurm`: exit once the jobs are submitted (`xslider status` and
        /// `xslider run` again pick up).
        #[arg(long)]
        detach: bool,
        #[command(flatten)]
        slurm: SlurmArgs,
    },
    /// Cancel an experiment's batch jobs that are still queued or running (`scancel`).
    Cancel {
        experiment: String,
        #[arg(long)]
        json: bool,
    },
    /// Run one node as a batch job does (what the Slurm executor's jobs run).
    #[command(hide = true)]
    NodeJob {
        experiment: PathBuf,
        #[arg(long, env = "XSLIDER_NODE")]
        node: String,
        /// The build of the binary that submitted the job: a job run by another refuses.
        #[arg(long)]
        build: String,
        #[arg(long)]
        spec_hash: String,
        #[command(flatten)]
        set: Overrides,
    },
    /// List every node and whether it is cached or must run, and why.
    Plan {
        experiment: PathBuf,
        targets: Vec<String>,
        #[command(flatten)]
        set: Overrides,
        #[arg(long)]
        json: bool,
    },
    /// Export the graph of stage instances.
    Dag {
        experiment: PathBuf,
        #[command(flatten)]
        set: Overrides,
        #[arg(long, value_enum, default_value = "dot")]
        format: DagFormat,
    },
    /// Progress of each recorded experiment and its seed groups.
    Status {
        #[arg(long)]
        json: bool,
    },
    /// List executions, newest first.
    Runs {
        #[arg(long)]
        experiment: Option<String>,
        /// queued, running, done, cached, failed, cancelled, skipped, abandoned, invalidated
        #[arg(long)]
        state: Option<String>,
        #[arg(long)]
        stage: Option<String>,
        #[arg(long)]
        node: Option<String>,
        #[arg(long, default_value_t = 50)]
        limit: i64,
        #[arg(long)]
        json: bool,
    },
    /// One node: resolved parameters, key pre-image, artifact paths and metrics.
    Show {
        node: String,
        #[arg(long)]
        experiment: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// Compare the key pre-images of two nodes (ids) or keys (hex).
    Diff {
        a: String,
        b: String,
        #[arg(long)]
        experiment: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// The experiment's tables, matrices and curves (its `report:` section, or every
    /// evaluate metric), over each seed group with 95% intervals; incomplete groups are marked.
    Report {
        /// The experiment's name (as in its `experiment:` key), or its file (needed with --set).
        experiment: String,
        #[command(flatten)]
        set: Overrides,
        /// Also write index.html, report.md, report.tex, report.json, tables/*.csv and
        /// figures/*.svg here.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Remove artifacts that no recorded node references.
    Gc {
        #[arg(long)]
        dry_run: bool,
        #[arg(long)]
        json: bool,
    },
    /// Record a session from an MQTT broker into the raw recording format (QoS 1, a
    /// persistent session, reconnecting; a live per-topic summary on stderr). Stops on Ctrl-C
    /// or after --duration. The password, if the broker wants one, comes from
    /// XSLIDER_MQTT_PASSWORD and is written nowhere; `mqtts://` with --ca-file for TLS.
    Record {
        #[command(flatten)]
        no_store: NoStore,
        #[command(flatten)]
        link: BrokerArgs,
        /// The session's manifest (docs/recording-format.md); its `session_id` names the files.
        #[arg(long)]
        manifest: PathBuf,
        /// Where the session and its manifest go.
        #[arg(long)]
        out: PathBuf,
        /// Seconds to record (default: until Ctrl-C).
        #[arg(long)]
        duration: Option<f64>,
        #[arg(long)]
        json: bool,
    },
    /// Publish a recorded or simulated session into a broker as its sensors would.
    Replay {
        #[command(flatten)]
        no_store: NoStore,
        session: PathBuf,
        #[command(flatten)]
        link: BrokerArgs,
        /// 1 is real time, 10 ten times faster, `max` as fast as the broker takes it.
        #[arg(long, default_value = "1")]
        speed: String,
        #[arg(long)]
        json: bool,
    },
    /// Simulate xSlider sessions in the raw recording format (docs/recording-format.md), one
    /// folder per domain (`OUT/domain3/`), as a campaign that a swept data source reads.
    Simulate {
        #[command(flatten)]
        no_store: NoStore,
        /// Where the per-domain folders of session files and manifests go.
        #[arg(long)]
        out: PathBuf,
        /// smoke (2 minutes a session) or paper (6.75 h a session).
        #[arg(long, default_value = "smoke")]
        scale: String,
        /// Slider domains to simulate, one session each.
        #[arg(long, value_delimiter = ',', default_value = "0,1,2,3,4,5,6,7")]
        domains: Vec<u32>,
        /// Overrides the scale's session length.
        #[arg(long)]
        duration_s: Option<f64>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Write plain JSON Lines instead of zstd.
        #[arg(long)]
        uncompressed: bool,
        #[command(flatten)]
        effects: PositionEffectArgs,
        #[arg(long)]
        json: bool,
    },
    /// Benchmarks, as JSON: `model` times training and inference of the canonical tracker;
    /// `sinkhorn` the debiased Sinkhorn divergence with its gradient (n = m = 512, d = 66);
    /// `training` trains it on a device and on the CPU and compares the loss curves.
    Bench {
        #[command(flatten)]
        no_store: NoStore,
        #[arg(value_enum)]
        what: BenchTarget,
        /// cpu (burn's flex backend) or, in a build with --features tch, libtorch /
        /// libtorch-cuda[:N] (docs/gpu.md).
        #[arg(long, default_value = "cpu")]
        device: String,
        #[arg(long, default_value_t = 32)]
        train_batch: usize,
        #[arg(long, default_value_t = 256)]
        infer_batch: usize,
        /// `model`: target sequences of the adapted steps as a share of --train-batch.
        #[arg(long, default_value_t = xslider_models::adapt::DEFAULT_TARGET_BATCH_SHARE)]
        target_share: f64,
        /// `model`: each case also reports its matrix products' rates by shape, timed inside
        /// the step (each product's call timed; off, the products are not).
        #[arg(long)]
        product_rates: bool,
        #[arg(long, default_value_t = 3)]
        warmup: usize,
        #[arg(long, default_value_t = 20)]
        iters: usize,
        /// `training`: epochs of each run.
        #[arg(long, default_value_t = 3)]
        epochs: usize,
        /// `training`: the largest relative difference of an epoch's loss that agrees.
        #[arg(long, default_value_t = 1e-3)]
        tolerance: f64,
    },
    /// Entropic OT between two point clouds (CSV or Parquet files, one row a point): the full
    /// entropic value, its linear part and, with --debias, the debiased Sinkhorn divergence,
    /// with the squared Euclidean cost and uniform weights, as POT's `ot.solve` and
    /// `ot.sinkhorn2` define them. Exits 3 where a solve did not converge.
    Sinkhorn {
        #[command(flatten)]
        no_store: NoStore,
        x: PathBuf,
        y: PathBuf,
        /// The entropic regularisation, in the cost's units (with --relative: times the mean cost).
        #[arg(long)]
        epsilon: f64,
        #[arg(long)]
        relative: bool,
        /// Also solve the two self problems and print the debiased divergence.
        #[arg(long)]
        debias: bool,
        #[arg(long, default_value_t = 1000)]
        max_iterations: usize,
        /// Marginal error (Euclidean norm) at which a solve stops.
        #[arg(long, default_value_t = 1e-9)]
        tolerance: f64,
        /// Keep the cost matrices in f32, as training does (potentials stay f64).
        #[arg(long = "f32")]
        f32_costs: bool,
        /// Epsilon scaling: one update per stage at epsilons falling from the largest cost by
        /// this factor (for example 0.9) before iterating at --epsilon.
        #[arg(long)]
        scaling: Option<f64>,
        #[arg(long)]
        json: bool,
    },
    /// List the stage kinds with their parameters, inputs and outputs.
    Stages {
        #[command(flatten)]
        no_store: NoStore,
        #[arg(long)]
        json: bool,
    },
}

fn install_logging() {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let level = std::env::var("XSLIDER_LOG")
        .ok()
        .and_then(|l| l.parse::<tracing::Level>().ok())
        .unwrap_or(tracing::Level::WARN);
    let stderr = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_filter(tracing_subscriber::filter::LevelFilter::from_level(level));
    let _ = tracing_subscriber::registry()
        .with(stderr)
        .with(xslider_pipeline::nodelog::NodeLogLayer)
        .try_init();
}

use tracing_subscriber::Layer as _;

/// Training allocates and frees the same few-megabyte buffers every step. glibc hands blocks
/// above its mmap threshold back to the kernel on free, so each step faulted them in again
/// (about a sixth of a training step's time, `perf stat -e page-faults`); with the threshold
/// at its maximum (32 MiB) they are reused. The data path's nodes free hundreds of megabytes
/// each, on whichever thread ran them: free heap above 64 MiB is given back, and two arenas
/// serve all threads, so what one node freed serves the next instead of sitting in another
/// thread's arena (the paper-scale path peaked at up to 2.6 GiB with a trim threshold of
/// 512 MiB or 64 MiB and an arena per thread, 1.5-1.7 GiB so; training runs as fast, with
/// fewer page faults: docs/benchmarks.md).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes the allocator's tuning; called before any thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 64 << 20);
        libc::mallopt(libc::M_ARENA_MAX, 2);
    }
}

fn main() -> ExitCode {
    // `xslider status | head` should end quietly when the reader goes away, as other Unix tools
    // do, not panic in println!: restore the default SIGPIPE action Rust's runtime ignores.
    #[cfg(unix)]
    // SAFETY: called first thing, before any thread exists; SIG_DFL is a valid handler.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    keep_freed_memory();
    let cli = Cli::parse();
    install_logging();
    // A kernel level the CPU cannot run is bad input: refused before any model code runs.
    let kernels = xslider_models::host_gemm::kernel_level_from_env()
        .and_then(|level| level.map_or(Ok(()), xslider_models::host_gemm::set_kernel_level));
    if let Err(e) = kernels {
        eprintln!("error: {e}");
        return ExitCode::from(2);
    }
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(runtime) => runtime,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return ExitCode::from(1);
        }
    };
    let code = runtime.block_on(commands::dispatch(cli));
    ExitCode::from(code as u8)
}
