//! The `Stage` trait every stage kind implements, and what a stage sees while it runs.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use tokio::sync::mpsc::UnboundedSender;
use tokio_util::sync::CancellationToken;
use xslider_store::registry::SeriesPoint;
use xslider_store::ArtifactStore;

use crate::events::RunEvent;
use crate::params::{ParamSpec, ParamValue, Params};

/// How many artifacts sets an input slot takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arity {
    /// Exactly one upstream node (or data source).
    One,
    /// One or more: the slot gathers over sweep axes.
    Many,
}

#[derive(Clone, Debug)]
pub struct InputSpec {
    pub name: &'static str,
    pub arity: Arity,
    pub doc: &'static str,
}

#[derive(Clone, Debug)]
pub struct OutputSpec {
    pub name: &'static str,
    /// `parquet`, `json`, `safetensors`, ...: recorded with the artifact for readers.
    pub format: &'static str,
    pub doc: &'static str,
}

/// A stage kind. Implementations are pure functions of their parameters, seed and input
/// artifacts: that is what makes caching by content sound.
pub trait Stage: Send + Sync + 'static {
    fn kind(&self) -> &'static str;
    /// Bump whenever the stage's logic changes what it writes; it is part of every key.
    fn version(&self) -> u32;
    fn doc(&self) -> &'static str;
    fn params(&self) -> Vec<ParamSpec>;
    fn inputs(&self) -> Vec<InputSpec>;
    fn outputs(&self) -> Vec<OutputSpec>;
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError>;
    /// What one execution with these parameters needs of a machine, for a batch scheduler.
    fn resources(&self, _params: &Params) -> Resources {
        Resources::default()
    }
    /// The axes of its inputs whose values this stage reads (`InputArtifacts::axes`): `domain`
    /// for a method that orders or indexes domains. Only these reach it, and their values are
    /// in its key, so the same bytes at another coordinate are another input here while a stage
    /// that reads none keeps its early cutoff.
    fn reads_axes(&self) -> &'static [&'static str] {
        &[]
    }
}

/// What a stage execution asks a batch scheduler for (Slurm's `--cpus-per-task`, `--mem`,
/// `--gres=gpu:N`, `--time`). The default fits the data stages: one core, 2 GiB, an hour.
/// Ordered so that a batch scheduler can group nodes that ask for the same.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
pub struct Resources {
    pub cpus: u32,
    pub memory_mib: u64,
    pub gpus: u32,
    pub time_limit_min: u32,
}

impl Default for Resources {
    fn default() -> Self {
        Resources {
            cpus: 1,
            memory_mib: 2048,
            gpus: 0,
            time_limit_min: 60,
        }
    }
}

/// The stage kinds an engine knows, by name.
#[derive(Clone, Default)]
pub struct StageRegistry {
    kinds: BTreeMap<&'static str, Arc<dyn Stage>>,
}

impl StageRegistry {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn register(&mut self, stage: impl Stage) {
        let previous = self.kinds.insert(stage.kind(), Arc::new(stage));
        assert!(previous.is_none(), "stage kind registered twice");
    }
    pub fn get(&self, kind: &str) -> Option<&Arc<dyn Stage>> {
        self.kinds.get(kind)
    }
    pub fn kinds(&self) -> impl Iterator<Item = &Arc<dyn Stage>> {
        self.kinds.values()
    }
    pub fn names(&self) -> Vec<&'static str> {
        self.kinds.keys().copied().collect()
    }
}

/// The artifacts of one upstream node (or one data source) bound to an input slot.
#[derive(Clone, Debug)]
pub struct InputArtifacts {
    /// The upstream node id, or `data.NAME` for a data source.
    pub source: String,
    /// The upstream node's (or data source instance's) coordinates along the axes the stage
    /// reads ([`Stage::reads_axes`]), so that a gathering stage knows which is which.
    pub axes: BTreeMap<String, ParamValue>,
    pub artifacts: BTreeMap<String, PathBuf>,
}

impl InputArtifacts {
    pub fn path(&self, artifact: &str) -> Result<&Path, StageError> {
        self.artifacts
            .get(artifact)
            .map(PathBuf::as_path)
            .ok_or_else(|| {
                StageError::bad_input(format!(
                    "input `{}` has no artifact `{artifact}` (it has: {})",
                    self.source,
                    self.artifacts
                        .keys()
                        .cloned()
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
            })
    }
}

/// Everything a running stage may touch. Outputs are created under the store's `tmp/` and
/// committed by the engine only after `run` returns `Ok`.
pub struct StageContext<'a> {
    pub(crate) node_id: &'a str,
    pub(crate) params: &'a Params,
    pub(crate) seed: u64,
    pub(crate) inputs: &'a BTreeMap<String, Vec<InputArtifacts>>,
    pub(crate) store: &'a ArtifactStore,
    pub(crate) work_dir: PathBuf,
    pub(crate) cancel: CancellationToken,
    pub(crate) events: Option<UnboundedSender<RunEvent>>,
    pub(crate) outputs: BTreeMap<String, PathBuf>,
    pub(crate) metrics: Vec<(String, f64)>,
    pub(crate) series: Vec<SeriesPoint>,
    /// Where series points go as they come, for the registry: (execution id, sender).
    pub(crate) live_series: Option<(i64, UnboundedSender<(i64, SeriesPoint)>)>,
}

impl<'a> StageContext<'a> {
    pub fn node_id(&self) -> &str {
        self.node_id
    }
    pub fn seed(&self) -> u64 {
        self.seed
    }
    pub fn params(&self) -> &Params {
        self.params
    }

    fn param(&self, name: &str) -> Result<&ParamValue, StageError> {
        self.params.get(name).ok_or_else(|| {
            StageError::internal(format!("stage asked for undeclared parameter `{name}`"))
        })
    }
    pub fn int(&self, name: &str) -> Result<i64, StageError> {
        match self.param(name)? {
            ParamValue::Int(v) => Ok(*v),
            other => Err(StageError::internal(format!(
                "parameter `{name}` is {other:?}, not an integer"
            ))),
        }
    }
    pub fn float(&self, name: &str) -> Result<f64, StageError> {
        match self.param(name)? {
            ParamValue::Float(v) => Ok(*v),
            ParamValue::Int(v) => Ok(*v as f64),
            other => Err(StageError::internal(format!(
                "parameter `{name}` is {other:?}, not a number"
            ))),
        }
    }
    pub fn string(&self, name: &str) -> Result<&str, StageError> {
        match self.param(name)? {
            ParamValue::Str(v) => Ok(v),
            other => Err(StageError::internal(format!(
                "parameter `{name}` is {other:?}, not a string"
            ))),
        }
    }
    pub fn boolean(&self, name: &str) -> Result<bool, StageError> {
        match self.param(name)? {
            ParamValue::Bool(v) => Ok(*v),
            other => Err(StageError::internal(format!(
                "parameter `{name}` is {other:?}, not a boolean"
            ))),
        }
    }
    pub fn strings(&self, name: &str) -> Result<Vec<String>, StageError> {
        match self.param(name)? {
            ParamValue::List(items) => items
                .iter()
                .map(|item| match item {
                    ParamValue::Str(s) => Ok(s.clone()),
                    other => Err(StageError::internal(format!(
                        "parameter `{name}` holds {other:?}, not a string"
                    ))),
                })
                .collect(),
            other => Err(StageError::internal(format!(
                "parameter `{name}` is {other:?}, not a list"
            ))),
        }
    }
    pub fn floats(&self, name: &str) -> Result<Vec<f64>, StageError> {
        match self.param(name)? {
            ParamValue::List(items) => items
                .iter()
                .map(|item| match item {
                    ParamValue::Float(v) => Ok(*v),
                    ParamValue::Int(v) => Ok(*v as f64),
                    other => Err(StageError::internal(format!(
                        "parameter `{name}` holds {other:?}, not a number"
                    ))),
                })
                .collect(),
            other => Err(StageError::internal(format!(
                "parameter `{name}` is {other:?}, not a list"
            ))),
        }
    }

    /// The artifacts bound to an input slot: one entry for `Arity::One`, one or more for `Many`.
    pub fn input(&self, slot: &str) -> Result<&[InputArtifacts], StageError> {
        self.inputs.get(slot).map(Vec::as_slice).ok_or_else(|| {
            StageError::internal(format!("stage asked for undeclared input `{slot}`"))
        })
    }
    /// The single artifact set of an `Arity::One` slot.
    pub fn single_input(&self, slot: &str) -> Result<&InputArtifacts, StageError> {
        match self.input(slot)? {
            [one] => Ok(one),
            many => Err(StageError::internal(format!(
                "input `{slot}` has {} bindings, expected one",
                many.len()
            ))),
        }
    }

    /// A temporary path to write output `name` to; the engine moves it into the store.
    pub fn create_output(&mut self, name: &str) -> PathBuf {
        let path = self.store.temp_path(name);
        self.outputs.insert(name.to_owned(), path.clone());
        path
    }

    /// Scratch space that survives a crash of this node (for checkpoints) and is removed once
    /// the node succeeds.
    pub fn work_dir(&self) -> &Path {
        &self.work_dir
    }

    pub fn metric(&mut self, name: &str, value: f64) {
        // The registry measures `run.*` itself (wall time, peak memory) for every node.
        debug_assert!(
            !name.starts_with("run."),
            "`{name}`: `run.` names are the registry's"
        );
        self.metrics.push((name.to_owned(), value));
    }
    /// A point of a series (a training's loss per epoch). It reaches the registry at once, so
    /// that `status` and reports show a running node's curve; the node's success records the
    /// whole series again.
    pub fn series(&mut self, name: &str, step: i64, value: f64) {
        let point = SeriesPoint {
            name: name.to_owned(),
            step,
            value,
        };
        if let Some((execution_id, sender)) = &self.live_series {
            let _ = sender.send((*execution_id, point.clone()));
        }
        self.series.push(point);
    }

    /// Reports progress of a long stage; the binary shows it as a bar on a terminal.
    pub fn progress(&self, done: u64, total: u64) {
        if let Some(events) = &self.events {
            let _ = events.send(RunEvent::NodeProgress {
                node_id: self.node_id.to_owned(),
                done,
                total,
            });
        }
    }

    pub fn is_cancelled(&self) -> bool {
        self.cancel.is_cancelled()
    }
    /// Returns `Err(Cancelled)` once the batch is being cancelled; long loops call it often.
    pub fn check_cancelled(&self) -> Result<(), StageError> {
        if self.cancel.is_cancelled() {
            Err(StageError::cancelled())
        } else {
            Ok(())
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StageErrorKind {
    /// The stage's input (data, files) is bad: the message says which and why.
    BadInput,
    /// The computation failed (diverging loss, numerical failure, I/O).
    Failed,
    /// The batch was cancelled while the stage ran.
    Cancelled,
    /// A bug: the stage and its declaration disagree.
    Internal,
}

/// A stage failure. Deliberately not `std::error::Error`, so that any error converts into it
/// with `?` (as with anyhow), while the engine still knows its kind.
pub struct StageError {
    pub kind: StageErrorKind,
    pub source: Box<dyn std::error::Error + Send + Sync>,
}

impl StageError {
    pub fn new(kind: StageErrorKind, message: impl Into<String>) -> StageError {
        StageError {
            kind,
            source: message.into().into(),
        }
    }
    pub fn bad_input(message: impl Into<String>) -> StageError {
        StageError::new(StageErrorKind::BadInput, message)
    }
    pub fn failed(message: impl Into<String>) -> StageError {
        StageError::new(StageErrorKind::Failed, message)
    }
    pub fn internal(message: impl Into<String>) -> StageError {
        StageError::new(StageErrorKind::Internal, message)
    }
    pub fn cancelled() -> StageError {
        StageError::new(StageErrorKind::Cancelled, "cancelled")
    }
}

/// How an error is filed when `?` turns it into a [`StageError`]: each error type says which
/// of its cases are bad input, failures or cancellation.
pub trait ErrorClass {
    fn class(&self) -> StageErrorKind;
}

/// Writing or reading files and the store fails for reasons of the machine, not the input: a
/// stage that knows an input file is at fault says so with its own error.
impl ErrorClass for std::io::Error {
    fn class(&self) -> StageErrorKind {
        StageErrorKind::Failed
    }
}

/// JSON the engine or a stage wrote and reads back; a stage reading a user's JSON files a bad
/// one as bad input with its own error.
impl ErrorClass for serde_json::Error {
    fn class(&self) -> StageErrorKind {
        StageErrorKind::Failed
    }
}

impl ErrorClass for xslider_store::StoreError {
    fn class(&self) -> StageErrorKind {
        StageErrorKind::Failed
    }
}

impl<E: std::error::Error + ErrorClass + Send + Sync + 'static> From<E> for StageError {
    fn from(error: E) -> StageError {
        StageError {
            kind: error.class(),
            source: Box::new(error),
        }
    }
}

impl fmt::Display for StageError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.source)?;
        let mut cause = self.source.source();
        while let Some(c) = cause {
            write!(f, ": {c}")?;
            cause = c.source();
        }
        Ok(())
    }
}

impl fmt::Debug for StageError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "StageError({:?}: {self})", self.kind)
    }
}
