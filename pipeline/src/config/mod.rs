//! Experiments in YAML: raw serde types are parsed first (unknown keys and wrong types are
//! rejected there, with serde_yaml's location), then lowered and validated against the stage
//! kinds' schemas into [`Experiment`], which is all the engine ever sees.

mod data;
mod locate;
mod overrides;
mod section;

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::de::{DeserializeOwned, IgnoredAny};
use serde::Deserialize;
use serde_yaml::Value;
use xslider_store::{hash_bytes, ContentHash};

pub use data::{compare_values, DataInstance, DataSource};
pub use locate::{Location, LocationIndex};
pub use overrides::Override;
pub use section::{ReportLowering, ReportSection};

use crate::params::{describe_yaml, ParamType, ParamValue};
use crate::stage::{Arity, Stage, StageRegistry};

/// One problem in an experiment file, with where it is.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Diagnostic {
    pub file: PathBuf,
    pub line: usize,
    pub column: usize,
    /// The dotted path of the key at fault, e.g. `stages.train.params.lr`.
    pub key: String,
    pub message: String,
    /// The command-line override (`PATH=VALUE`) at fault, when it is one rather than the file;
    /// line and column are then 0.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub set: Option<String>,
}

impl fmt::Display for Diagnostic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if let Some(arg) = &self.set {
            return write!(
                f,
                "{}: --set {arg}: {}: {}",
                self.file.display(),
                self.key,
                self.message
            );
        }
        write!(
            f,
            "{}:{}:{}: {}: {}",
            self.file.display(),
            self.line,
            self.column,
            self.key,
            self.message
        )
    }
}

/// Every problem found in an experiment file (not just the first).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConfigError {
    pub diagnostics: Vec<Diagnostic>,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, d) in self.diagnostics.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "{d}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ConfigError {}

/// `R` is the `report:` section's raw type, which the crate that lowers it defines: parsing it
/// with the rest of the file gives its syntax errors serde_yaml's key paths and locations.
#[derive(Deserialize)]
#[serde(deny_unknown_fields, bound = "R: DeserializeOwned")]
struct RawExperiment<R> {
    experiment: String,
    #[serde(default)]
    description: String,
    #[serde(default)]
    data: BTreeMap<String, data::RawDataSource>,
    stages: BTreeMap<String, RawStage>,
    report: Option<R>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStage {
    kind: String,
    #[serde(default)]
    description: String,
    #[serde(default)]
    params: BTreeMap<String, Value>,
    #[serde(default)]
    inputs: BTreeMap<String, Value>,
    #[serde(default)]
    sweep: BTreeMap<String, Value>,
    seeds: Option<u32>,
}

/// A validated experiment.
#[derive(Clone)]
pub struct Experiment {
    pub name: String,
    pub description: String,
    pub file: PathBuf,
    /// Hash of the file's text and the overrides: recorded so the registry knows which version
    /// was planned.
    pub spec_hash: ContentHash,
    /// The command-line overrides applied to the file, as `PATH=VALUE`, in order.
    pub overrides: Vec<String>,
    pub data: BTreeMap<String, DataSource>,
    pub stages: BTreeMap<String, StageDecl>,
}

#[derive(Clone)]
pub struct StageDecl {
    pub name: String,
    pub kind: String,
    pub description: String,
    pub stage: Arc<dyn Stage>,
    /// Fixed parameters with defaults filled in; swept parameters are absent.
    pub params: BTreeMap<String, ParamValue>,
    /// Parameters whose value depends on the node's coordinate along an axis.
    pub per_axis: BTreeMap<String, PerAxis>,
    /// Sweep axes in file order of their names (sorted); `seed` is one of them when swept.
    pub sweep: Vec<(String, Vec<ParamValue>)>,
    pub inputs: BTreeMap<String, InputBinding>,
    /// Sweep axes that are input slots sweeping over data sources (not parameters).
    pub input_axes: BTreeSet<String>,
}

/// A parameter's values by an axis's values (`{ per: imu, values: { front: 0.2, rear: -0.3 } }`).
#[derive(Clone, Debug, PartialEq)]
pub struct PerAxis {
    pub axis: String,
    pub table: Vec<(ParamValue, ParamValue)>,
}

impl PerAxis {
    /// The parameter's value at a coordinate (numbers compare by value: `1` finds `1.0`).
    pub fn at(&self, coordinate: &ParamValue) -> Option<&ParamValue> {
        self.table
            .iter()
            .find(|(k, _)| compare_values(k, coordinate).is_eq() && same_kind(k, coordinate))
            .map(|(_, v)| v)
    }
}

fn same_kind(a: &ParamValue, b: &ParamValue) -> bool {
    a.as_number().is_some() == b.as_number().is_some()
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Source {
    Stage(String),
    Data(String),
    /// A list of data sources: an axis named after the input slot, one node per source.
    DataSweep(Vec<String>),
}

impl fmt::Display for Source {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Source::Stage(name) => f.write_str(name),
            Source::Data(name) => write!(f, "data.{name}"),
            Source::DataSweep(names) => write!(
                f,
                "[{}]",
                names
                    .iter()
                    .map(|n| format!("data.{n}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Gather {
    /// Bind the one upstream node with the same sweep coordinates.
    Nothing,
    /// Bind every upstream node that differs only along these axes.
    Axes(Vec<String>),
    /// Bind every upstream node.
    All,
}

#[derive(Clone, Debug)]
pub struct InputBinding {
    pub source: Source,
    pub gather: Gather,
    /// Upstream axis -> the name it has here (`rename: { domain: source }`), so that a model
    /// trained per domain can be crossed with every domain's test data instead of joined.
    pub rename: BTreeMap<String, String>,
}

impl InputBinding {
    /// An upstream axis's name in this stage.
    pub fn local_axis(&self, upstream: &str) -> String {
        self.rename
            .get(upstream)
            .cloned()
            .unwrap_or_else(|| upstream.to_owned())
    }
}

pub const SEED_AXIS: &str = "seed";

/// Whether a name (of an experiment, stage, data source or report item) is letters, digits,
/// `-` and `_`: names become file names.
pub fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

struct Lowering<'a> {
    file: &'a Path,
    index: LocationIndex,
    overrides: &'a [Override],
    diagnostics: Vec<Diagnostic>,
}

impl Lowering<'_> {
    /// A problem at `path`: blamed on the last override that set it or an ancestor, otherwise
    /// on the file at `location`.
    fn error_at(&mut self, location: Location, path: &[&str], message: impl Into<String>) {
        let set = self
            .overrides
            .iter()
            .rev()
            .find(|o| o.covers(path))
            .map(Override::arg);
        let location = if set.is_some() {
            Location { line: 0, column: 0 }
        } else {
            location
        };
        self.diagnostics.push(Diagnostic {
            file: self.file.to_path_buf(),
            line: location.line,
            column: location.column,
            key: if path.is_empty() {
                "(document)".to_owned()
            } else {
                path.join(".")
            },
            message: message.into(),
            set,
        });
    }
    fn key_error(&mut self, path: &[&str], message: impl Into<String>) {
        let location = self.index.key(path);
        self.error_at(location, path, message);
    }
    fn value_error(&mut self, path: &[&str], message: impl Into<String>) {
        let location = self.index.value(path);
        self.error_at(location, path, message);
    }
}

/// Reads, parses and validates an experiment file against the known stage kinds. Its `report:`
/// section is parsed as YAML but not checked: [`load_experiment_with_report`] checks it.
pub fn load_experiment(file: &Path, kinds: &StageRegistry) -> Result<Experiment, ConfigError> {
    load_experiment_with(file, kinds, &[])
}

/// [`load_experiment`] with command-line overrides applied (in order) before validation.
pub fn load_experiment_with(
    file: &Path,
    kinds: &StageRegistry,
    overrides: &[Override],
) -> Result<Experiment, ConfigError> {
    load_experiment_with_report::<IgnoredAny>(file, kinds, overrides).map(|(e, _)| e)
}

/// [`load_experiment_with`] that also lowers the `report:` section as `R`, its errors among
/// the file's.
pub fn load_experiment_with_report<R: ReportSection>(
    file: &Path,
    kinds: &StageRegistry,
    overrides: &[Override],
) -> Result<(Experiment, Option<R::Lowered>), ConfigError> {
    let text = std::fs::read_to_string(file).map_err(|e| ConfigError {
        diagnostics: vec![Diagnostic {
            file: file.to_path_buf(),
            line: 0,
            column: 0,
            key: "(file)".into(),
            message: format!("cannot read the experiment file: {e}"),
            set: None,
        }],
    })?;
    parse_experiment_with_report::<R>(file, &text, kinds, overrides)
}

pub fn parse_experiment(
    file: &Path,
    text: &str,
    kinds: &StageRegistry,
) -> Result<Experiment, ConfigError> {
    parse_experiment_with(file, text, kinds, &[])
}

pub fn parse_experiment_with(
    file: &Path,
    text: &str,
    kinds: &StageRegistry,
    overrides: &[Override],
) -> Result<Experiment, ConfigError> {
    parse_experiment_with_report::<IgnoredAny>(file, text, kinds, overrides).map(|(e, _)| e)
}

/// The file's own errors come first, with their lines; then the overrides are applied to the
/// document and everything is validated again, blaming each remaining error on an override.
/// The `report:` section is lowered as `R` once the stages are valid.
pub fn parse_experiment_with_report<R: ReportSection>(
    file: &Path,
    text: &str,
    kinds: &StageRegistry,
    overrides: &[Override],
) -> Result<(Experiment, Option<R::Lowered>), ConfigError> {
    let raw: RawExperiment<R> = serde_yaml::from_str(text).map_err(|e| yaml_error(file, &e))?;
    let raw = if overrides.is_empty() {
        raw
    } else {
        apply_overrides(file, text, overrides)?
    };
    let mut lowering = Lowering {
        file,
        index: LocationIndex::build(text),
        overrides: &[],
        diagnostics: Vec::new(),
    };
    for (path, location) in std::mem::take(&mut lowering.index.duplicates) {
        let key = path.last().cloned().unwrap_or_default();
        let parent: Vec<&str> = path[..path.len() - 1].iter().map(String::as_str).collect();
        lowering.error_at(location, &parent, format!("duplicate key `{key}`"));
    }
    if !lowering.diagnostics.is_empty() {
        return Err(ConfigError {
            diagnostics: lowering.diagnostics,
        });
    }
    lowering.overrides = overrides;
    if !valid_name(&raw.experiment) {
        lowering.value_error(
            &["experiment"],
            "an experiment name is letters, digits, `-` and `_`",
        );
    }
    let data = lower_data_sources(&mut lowering, file, &raw.data);
    let mut stages = BTreeMap::new();
    for (name, raw_stage) in &raw.stages {
        if let Some(decl) = lower_stage(&mut lowering, name, raw_stage, &raw, kinds) {
            stages.insert(name.clone(), decl);
        }
    }
    check_cycles(&mut lowering, &stages);
    let mut report = None;
    if lowering.diagnostics.is_empty() {
        let axes_of = check_axes(&mut lowering, &stages, &data);
        report = raw.report.as_ref().map(|r| {
            r.lower(&mut ReportLowering {
                lowering: &mut lowering,
                axes_of: &axes_of,
                outputs_of: &outputs_of(&stages, kinds),
            })
        });
    }
    if !lowering.diagnostics.is_empty() {
        lowering.diagnostics.sort_by_key(|d| (d.line, d.column));
        return Err(ConfigError {
            diagnostics: lowering.diagnostics,
        });
    }
    let experiment = Experiment {
        name: raw.experiment,
        description: raw.description,
        file: std::fs::canonicalize(file).unwrap_or_else(|_| file.to_path_buf()),
        spec_hash: spec_hash(text, overrides),
        overrides: overrides.iter().map(Override::arg).collect(),
        data,
        stages,
    };
    Ok((experiment, report))
}

/// serde_yaml's error as a diagnostic at its line and column, its key split out of its
/// message ("path.to.key: message at line L column C").
fn yaml_error(file: &Path, e: &serde_yaml::Error) -> ConfigError {
    let (line, column) = e
        .location()
        .map(|l| (l.line(), l.column()))
        .unwrap_or((1, 1));
    let message = e.to_string();
    let message = message
        .split(" at line ")
        .next()
        .unwrap_or(&message)
        .to_owned();
    let (key, message) = match message.split_once(": ") {
        Some((key, rest)) if !key.contains(' ') => (key.to_owned(), rest.to_owned()),
        _ => ("(document)".to_owned(), message),
    };
    ConfigError {
        diagnostics: vec![Diagnostic {
            file: file.to_path_buf(),
            line,
            column,
            key,
            message,
            set: None,
        }],
    }
}

/// The `data:` section, its paths relative to the experiment file's directory.
fn lower_data_sources(
    lowering: &mut Lowering<'_>,
    file: &Path,
    raw: &BTreeMap<String, data::RawDataSource>,
) -> BTreeMap<String, DataSource> {
    let base_dir = match file.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let mut data = BTreeMap::new();
    for (name, source) in raw {
        if !valid_name(name) {
            lowering.key_error(
                &["data", name],
                "a data source name is letters, digits, `-` and `_`",
            );
        }
        if let Some(source) = data::lower_data_source(lowering, &base_dir, name, source) {
            data.insert(name.clone(), source);
        }
    }
    data
}

/// Each stage's output names, for the report's references to them.
fn outputs_of(
    stages: &BTreeMap<String, StageDecl>,
    kinds: &StageRegistry,
) -> BTreeMap<String, Vec<String>> {
    stages
        .iter()
        .map(|(name, decl)| {
            let outputs = kinds
                .get(&decl.kind)
                .map(|k| k.outputs().iter().map(|o| o.name.to_owned()).collect())
                .unwrap_or_default();
            (name.clone(), outputs)
        })
        .collect()
}

/// The hash of what was planned: the file's text and, after it, the overrides in order.
fn spec_hash(text: &str, overrides: &[Override]) -> ContentHash {
    if overrides.is_empty() {
        return hash_bytes(text.as_bytes());
    }
    let mut spec = text.to_owned();
    for o in overrides {
        spec.push_str("\n# --set ");
        spec.push_str(&o.arg());
    }
    hash_bytes(spec.as_bytes())
}

/// The raw experiment with every override applied. A type error that serde finds only after
/// the overrides is blamed on the first override that causes it when applied alone.
fn apply_overrides<R: DeserializeOwned>(
    file: &Path,
    text: &str,
    overrides: &[Override],
) -> Result<RawExperiment<R>, ConfigError> {
    let original: Value = serde_yaml::from_str(text).expect("the file parsed as an experiment");
    let diagnostic = |o: &Override, message: String| Diagnostic {
        file: file.to_path_buf(),
        line: 0,
        column: 0,
        key: o.path.join("."),
        message,
        set: Some(o.arg()),
    };
    let mut document = original.clone();
    let mut diagnostics = Vec::new();
    for o in overrides {
        if let Err(message) = o.apply(&mut document) {
            diagnostics.push(diagnostic(o, message));
        }
    }
    if !diagnostics.is_empty() {
        return Err(ConfigError { diagnostics });
    }
    serde_yaml::from_value(document).map_err(|error| {
        let culprit = overrides.iter().find(|o| {
            let mut alone = original.clone();
            o.apply(&mut alone).is_ok()
                && serde_yaml::from_value::<RawExperiment<R>>(alone).is_err()
        });
        let diagnostics = match culprit {
            Some(o) => vec![diagnostic(o, error.to_string())],
            None => overrides
                .iter()
                .map(|o| diagnostic(o, format!("together with the other overrides: {error}")))
                .collect(),
        };
        ConfigError { diagnostics }
    })
}

fn lower_stage<R>(
    lw: &mut Lowering<'_>,
    name: &str,
    raw: &RawStage,
    experiment: &RawExperiment<R>,
    kinds: &StageRegistry,
) -> Option<StageDecl> {
    if !valid_name(name) {
        lw.key_error(
            &["stages", name],
            "a stage name is letters, digits, `-` and `_`",
        );
    }
    let stage = stage_kind(lw, name, raw, kinds)?;
    let schema = StageSchema {
        name,
        raw,
        specs: stage.params(),
    };
    let (mut params, per_axis) = schema.lower_params(lw);
    let mut sweep = schema.lower_sweep(lw);
    schema.fill_defaults(lw, &mut params, &per_axis, &sweep);
    let input_specs = stage.inputs();
    let inputs = schema.lower_inputs(lw, &input_specs, experiment);
    schema.check_missing_inputs(lw, &input_specs);
    let input_axes = schema.sweep_data_inputs(lw, &inputs, &mut sweep);
    sweep.sort_by(|a, b| a.0.cmp(&b.0));
    Some(StageDecl {
        name: name.to_owned(),
        kind: raw.kind.clone(),
        description: raw.description.clone(),
        stage: stage.clone(),
        params,
        per_axis,
        sweep,
        inputs,
        input_axes,
    })
}

fn stage_kind<'k>(
    lw: &mut Lowering<'_>,
    name: &str,
    raw: &RawStage,
    kinds: &'k StageRegistry,
) -> Option<&'k Arc<dyn Stage>> {
    let stage = kinds.get(&raw.kind);
    if stage.is_none() {
        lw.value_error(
            &["stages", name, "kind"],
            format!(
                "unknown stage kind `{}`; known kinds: {}",
                raw.kind,
                kinds.names().join(", ")
            ),
        );
    }
    stage
}

/// An error that lists what a schema takes says `none` rather than nothing.
pub(crate) fn known_or_none(known: &[&str]) -> String {
    if known.is_empty() {
        "none".into()
    } else {
        known.join(", ")
    }
}

/// What each step of lowering one stage checks against and names in its errors.
struct StageSchema<'a> {
    name: &'a str,
    raw: &'a RawStage,
    specs: Vec<crate::params::ParamSpec>,
}

impl StageSchema<'_> {
    fn spec(&self, param: &str) -> Option<&crate::params::ParamSpec> {
        self.specs.iter().find(|s| s.name == param)
    }

    /// A mapping with `per` is a per-axis parameter (`{ per: AXIS, values: ... }`), not a value.
    fn lower_params(
        &self,
        lw: &mut Lowering<'_>,
    ) -> (BTreeMap<String, ParamValue>, BTreeMap<String, PerAxis>) {
        let mut params = BTreeMap::new();
        let mut per_axis = BTreeMap::new();
        for (param, value) in &self.raw.params {
            let path = ["stages", self.name, "params", param.as_str()];
            let Some(spec) = self.spec(param) else {
                let known: Vec<_> = self.specs.iter().map(|s| s.name).collect();
                lw.key_error(
                    &path,
                    format!(
                        "unknown parameter of `{}`; it takes: {}",
                        self.raw.kind,
                        known_or_none(&known)
                    ),
                );
                continue;
            };
            match value {
                Value::Mapping(map) if map.contains_key("per") => {
                    if let Some(table) = lower_per_axis(lw, &path, map, spec) {
                        per_axis.insert(param.clone(), table);
                    }
                }
                _ => match spec.ty.coerce(value) {
                    Ok(v) => {
                        params.insert(param.clone(), v);
                    }
                    Err(message) => lw.value_error(&path, message),
                },
            }
        }
        (params, per_axis)
    }

    /// Unsorted, like `sweep_data_inputs`: the caller sorts once every axis is in.
    fn lower_sweep(&self, lw: &mut Lowering<'_>) -> Vec<(String, Vec<ParamValue>)> {
        let mut sweep: Vec<_> = self.lower_seeds(lw).into_iter().collect();
        for (axis, values) in &self.raw.sweep {
            let path = ["stages", self.name, "sweep", axis.as_str()];
            let Some(ty) = self.sweep_type(lw, &path, axis) else {
                continue;
            };
            if let Some(coerced) = lower_sweep_values(lw, &path, &ty, values) {
                sweep.push((axis.clone(), coerced));
            }
        }
        sweep
    }

    /// `seeds: N` is shorthand for sweeping the seed over `0..N`.
    fn lower_seeds(&self, lw: &mut Lowering<'_>) -> Option<(String, Vec<ParamValue>)> {
        let n = self.raw.seeds?;
        let path = ["stages", self.name, "seeds"];
        if self.raw.sweep.contains_key(SEED_AXIS) {
            lw.key_error(
                &path,
                "`seeds` and `sweep.seed` both set the seeds; keep one",
            );
            None
        } else if n == 0 {
            lw.value_error(&path, "expected at least one seed");
            None
        } else {
            Some((
                SEED_AXIS.to_owned(),
                (0..n as i64).map(ParamValue::Int).collect(),
            ))
        }
    }

    fn sweep_type(&self, lw: &mut Lowering<'_>, path: &[&str], axis: &str) -> Option<ParamType> {
        if axis == SEED_AXIS {
            return Some(ParamType::Int {
                min: Some(0),
                max: None,
            });
        }
        let Some(spec) = self.spec(axis) else {
            lw.key_error(path, format!("cannot sweep `{axis}`: `{}` has no such parameter (sweep `seed` or one of its parameters)", self.raw.kind));
            return None;
        };
        if self.raw.params.contains_key(axis) {
            lw.key_error(
                path,
                format!("`{axis}` is both set in `params` and swept; keep one"),
            );
            return None;
        }
        Some(spec.ty.clone())
    }

    /// A parameter that is swept or set per axis takes its value per node: it needs no default.
    fn fill_defaults(
        &self,
        lw: &mut Lowering<'_>,
        params: &mut BTreeMap<String, ParamValue>,
        per_axis: &BTreeMap<String, PerAxis>,
        sweep: &[(String, Vec<ParamValue>)],
    ) {
        let swept: BTreeSet<&str> = sweep.iter().map(|(a, _)| a.as_str()).collect();
        for spec in &self.specs {
            if params.contains_key(spec.name)
                || swept.contains(spec.name)
                || self.raw.params.contains_key(spec.name)
                || per_axis.contains_key(spec.name)
            {
                continue;
            }
            match &spec.default {
                Some(default) => {
                    params.insert(spec.name.to_owned(), default.clone());
                }
                None => lw.key_error(
                    &["stages", self.name],
                    format!(
                        "missing required parameter `{}` of `{}` ({})",
                        spec.name, self.raw.kind, spec.doc
                    ),
                ),
            }
        }
    }

    fn lower_inputs<R>(
        &self,
        lw: &mut Lowering<'_>,
        input_specs: &[crate::stage::InputSpec],
        experiment: &RawExperiment<R>,
    ) -> BTreeMap<String, InputBinding> {
        let mut inputs = BTreeMap::new();
        for (slot, value) in &self.raw.inputs {
            let path = ["stages", self.name, "inputs", slot.as_str()];
            let Some(spec) = input_specs.iter().find(|s| s.name == slot) else {
                let known: Vec<_> = input_specs.iter().map(|s| s.name).collect();
                lw.key_error(
                    &path,
                    format!(
                        "unknown input of `{}`; it takes: {}",
                        self.raw.kind,
                        known_or_none(&known)
                    ),
                );
                continue;
            };
            let Some(binding) = lower_input(lw, &path, value, experiment) else {
                continue;
            };
            if spec.arity == Arity::One && binding.gather != Gather::Nothing {
                lw.value_error(
                    &path,
                    format!(
                        "input `{slot}` of `{}` takes one upstream node; it cannot gather",
                        self.raw.kind
                    ),
                );
                continue;
            }
            inputs.insert(slot.clone(), binding);
        }
        inputs
    }

    fn check_missing_inputs(&self, lw: &mut Lowering<'_>, input_specs: &[crate::stage::InputSpec]) {
        for spec in input_specs {
            if !self.raw.inputs.contains_key(spec.name) {
                lw.key_error(
                    &["stages", self.name],
                    format!(
                        "missing input `{}` of `{}` ({})",
                        spec.name, self.raw.kind, spec.doc
                    ),
                );
            }
        }
    }

    /// Left unsorted: the caller sorts once every axis is in.
    fn sweep_data_inputs(
        &self,
        lw: &mut Lowering<'_>,
        inputs: &BTreeMap<String, InputBinding>,
        sweep: &mut Vec<(String, Vec<ParamValue>)>,
    ) -> BTreeSet<String> {
        let mut input_axes = BTreeSet::new();
        for (slot, binding) in inputs {
            let Source::DataSweep(names) = &binding.source else {
                continue;
            };
            if self.spec(slot).is_some() || self.raw.sweep.contains_key(slot) {
                lw.key_error(&["stages", self.name, "inputs", slot], format!("input `{slot}` sweeps data sources, but `{slot}` is also a parameter or sweep axis"));
            }
            input_axes.insert(slot.clone());
            sweep.push((
                slot.clone(),
                names.iter().map(|n| ParamValue::Str(n.clone())).collect(),
            ));
        }
        input_axes
    }
}

fn lower_sweep_values(
    lw: &mut Lowering<'_>,
    path: &[&str],
    ty: &ParamType,
    values: &Value,
) -> Option<Vec<ParamValue>> {
    let Value::Sequence(items) = values else {
        lw.value_error(
            path,
            format!(
                "expected a list of values to sweep, found {}",
                describe_yaml(values)
            ),
        );
        return None;
    };
    if items.is_empty() {
        lw.value_error(path, "expected at least one value to sweep");
        return None;
    }
    let mut coerced = Vec::new();
    for (i, item) in items.iter().enumerate() {
        let index = i.to_string();
        let at = [path, &[index.as_str()]].concat();
        match ty.coerce(item) {
            Ok(v) if coerced.contains(&v) => lw.value_error(&at, format!("`{v}` is swept twice")),
            Ok(v) => coerced.push(v),
            Err(message) => lw.value_error(&at, message),
        }
    }
    Some(coerced)
}

/// `{ per: AXIS, values: { VALUE: X, ... } }`: a parameter whose value depends on the node's
/// coordinate along an axis (an IMU's mounting offsets, keyed by the IMU), each value checked
/// against the parameter's type.
fn lower_per_axis(
    lw: &mut Lowering<'_>,
    path: &[&str],
    map: &serde_yaml::Mapping,
    spec: &crate::params::ParamSpec,
) -> Option<PerAxis> {
    let mut axis = None;
    let mut table = Vec::new();
    let mut ok = true;
    for (key, item) in map {
        let key = key.as_str().unwrap_or("<non-string key>");
        let at = [path, &[key]].concat();
        match (key, item) {
            ("per", Value::String(a)) if valid_name(a) => axis = Some(a.clone()),
            ("values", Value::Mapping(values)) if !values.is_empty() => {
                for (value, x) in values {
                    let Some(coordinate) = data::axis_value(value) else {
                        lw.value_error(
                            &at,
                            format!(
                                "expected axis values as keys, found {}",
                                describe_yaml(value)
                            ),
                        );
                        ok = false;
                        continue;
                    };
                    let text = coordinate.to_string();
                    match spec.ty.coerce(x) {
                        Ok(v) => table.push((coordinate, v)),
                        Err(message) => {
                            lw.value_error(&[&at[..], &[text.as_str()]].concat(), message);
                            ok = false;
                        }
                    }
                }
            }
            ("per", _) => {
                lw.value_error(&at, "expected the name of an axis of this stage");
                ok = false;
            }
            ("values", other) => {
                lw.value_error(
                    &at,
                    format!(
                        "expected a mapping of axis values to parameter values, found {}",
                        describe_yaml(other)
                    ),
                );
                ok = false;
            }
            _ => {
                lw.key_error(
                    &at,
                    "unknown key of a per-axis parameter; expected `per` and `values`",
                );
                ok = false;
            }
        }
    }
    if !map.contains_key("values") {
        lw.value_error(
            path,
            "missing `values`: the parameter's value for each value of the axis",
        );
        ok = false;
    }
    match (axis, ok) {
        (Some(axis), true) => Some(PerAxis { axis, table }),
        _ => None,
    }
}

fn lower_input<R>(
    lw: &mut Lowering<'_>,
    path: &[&str],
    value: &Value,
    experiment: &RawExperiment<R>,
) -> Option<InputBinding> {
    match value {
        Value::String(reference) => {
            resolve_source(lw, experiment, reference, path).map(|source| InputBinding {
                source,
                gather: Gather::Nothing,
                rename: BTreeMap::new(),
            })
        }
        Value::Mapping(map) => lower_input_mapping(lw, path, map, experiment),
        Value::Sequence(items)
            if !items.is_empty()
                && items
                    .iter()
                    .all(|i| i.as_str().is_some_and(|r| r.starts_with("data."))) =>
        {
            lower_data_sweep(lw, path, items, experiment)
        }
        other => {
            lw.value_error(
                path,
                format!(
                    "expected a stage name, `data.NAME`, a list of data sources or a mapping with `from`, found {}",
                    describe_yaml(other)
                ),
            );
            None
        }
    }
}

/// What an input's reference names: a data source (`data.NAME`) or a stage of this experiment.
fn resolve_source<R>(
    lw: &mut Lowering<'_>,
    experiment: &RawExperiment<R>,
    reference: &str,
    at: &[&str],
) -> Option<Source> {
    if let Some(data) = reference.strip_prefix("data.") {
        if experiment.data.contains_key(data) {
            return Some(Source::Data(data.to_owned()));
        }
        let known: Vec<&str> = experiment.data.keys().map(String::as_str).collect();
        lw.value_error(
            at,
            format!(
                "no data source `{data}` (declared: {})",
                known_or_none(&known)
            ),
        );
        return None;
    }
    if experiment.stages.contains_key(reference) {
        return Some(Source::Stage(reference.to_owned()));
    }
    lw.value_error(at, format!("no stage `{reference}` in this experiment (an input names a stage, or `data.NAME` for a data source)"));
    None
}

/// An input written out: `from`, and optionally `gather` and `rename`.
fn lower_input_mapping<R>(
    lw: &mut Lowering<'_>,
    path: &[&str],
    map: &serde_yaml::Mapping,
    experiment: &RawExperiment<R>,
) -> Option<InputBinding> {
    let mut source = None;
    let mut gather = Gather::Nothing;
    let mut rename = BTreeMap::new();
    for (key, item) in map {
        let key = key.as_str().unwrap_or("<non-string key>");
        let at = [path, &[key]].concat();
        match (key, item) {
            ("from", Value::String(reference)) => {
                source = resolve_source(lw, experiment, reference, &at)
            }
            ("gather", Value::String(all)) if all == "all" => gather = Gather::All,
            ("gather", Value::Sequence(axes)) => gather = lower_gather_axes(lw, &at, axes),
            ("rename", Value::Mapping(pairs)) => lower_renames(lw, &at, pairs, &mut rename),
            ("rename", other) => lw.value_error(
                &at,
                format!(
                    "expected a mapping of upstream axes to new names, found {}",
                    describe_yaml(other)
                ),
            ),
            ("from", other) => lw.value_error(
                &at,
                format!(
                    "expected a stage name or `data.NAME`, found {}",
                    describe_yaml(other)
                ),
            ),
            ("gather", other) => lw.value_error(
                &at,
                format!(
                    "expected a list of sweep axes or `all`, found {}",
                    describe_yaml(other)
                ),
            ),
            _ => lw.key_error(
                &at,
                "unknown key of an input; expected `from` and optionally `gather` and `rename`",
            ),
        }
    }
    if !map.contains_key("from") {
        lw.value_error(
            path,
            "missing `from`: the stage or `data.NAME` this input reads",
        );
    }
    source.map(|source| InputBinding {
        source,
        gather,
        rename,
    })
}

/// `gather: [axis, ...]`: the sweep axes whose nodes the input collects.
fn lower_gather_axes(lw: &mut Lowering<'_>, at: &[&str], axes: &[Value]) -> Gather {
    let mut names = Vec::new();
    for (i, axis) in axes.iter().enumerate() {
        match axis.as_str() {
            Some(a) => names.push(a.to_owned()),
            None => lw.value_error(
                &[at, &[i.to_string().as_str()]].concat(),
                "expected an axis name",
            ),
        }
    }
    Gather::Axes(names)
}

/// `rename: {upstream_axis: new_name, ...}`.
fn lower_renames(
    lw: &mut Lowering<'_>,
    at: &[&str],
    pairs: &serde_yaml::Mapping,
    rename: &mut BTreeMap<String, String>,
) {
    for (from, to) in pairs {
        match (from.as_str(), to.as_str()) {
            (Some(f), Some(t)) if valid_name(t) => {
                rename.insert(f.to_owned(), t.to_owned());
            }
            _ => lw.value_error(
                &[at, &[from.as_str().unwrap_or("?")]].concat(),
                "expected `upstream_axis: new_name` with a plain name",
            ),
        }
    }
}

/// A list of data sources: one input swept over them, each listed once.
fn lower_data_sweep<R>(
    lw: &mut Lowering<'_>,
    path: &[&str],
    items: &[Value],
    experiment: &RawExperiment<R>,
) -> Option<InputBinding> {
    let mut names = Vec::new();
    for (i, item) in items.iter().enumerate() {
        let index = i.to_string();
        let at = [path, &[index.as_str()]].concat();
        let reference = item
            .as_str()
            .expect("the caller checked every item is a string");
        if let Some(Source::Data(name)) = resolve_source(lw, experiment, reference, &at) {
            if names.contains(&name) {
                lw.value_error(&at, format!("`data.{name}` is listed twice"));
            }
            names.push(name);
        }
    }
    (names.len() == items.len()).then_some(InputBinding {
        rename: BTreeMap::new(),
        source: Source::DataSweep(names),
        gather: Gather::Nothing,
    })
}

/// Rejects dependency cycles between stages, naming every stage on the cycle.
fn check_cycles(lw: &mut Lowering<'_>, stages: &BTreeMap<String, StageDecl>) {
    let mut graph = petgraph::graph::DiGraph::<&str, ()>::new();
    let ids: BTreeMap<&str, _> = stages
        .keys()
        .map(|name| (name.as_str(), graph.add_node(name.as_str())))
        .collect();
    for (name, decl) in stages {
        for binding in decl.inputs.values() {
            if let Source::Stage(upstream) = &binding.source {
                if let Some(&from) = ids.get(upstream.as_str()) {
                    graph.add_edge(from, ids[name.as_str()], ());
                }
            }
        }
    }
    for component in petgraph::algo::tarjan_scc(&graph) {
        let is_cycle = component.len() > 1 || graph.contains_edge(component[0], component[0]);
        if !is_cycle {
            continue;
        }
        let mut members: Vec<&str> = component.iter().map(|&i| graph[i]).collect();
        members.sort();
        let first = members[0];
        let slot = stages[first]
            .inputs
            .iter()
            .find(|(_, b)| matches!(&b.source, Source::Stage(s) if members.contains(&s.as_str())))
            .map(|(slot, _)| slot.clone())
            .unwrap_or_default();
        lw.value_error(
            &["stages", first, "inputs", &slot],
            format!("dependency cycle between stages: {}", members.join(" -> ")),
        );
    }
}

/// An axis reaching a stage: its values, and the data source it comes from, if one.
#[derive(Clone)]
struct AxisOrigin {
    values: Vec<ParamValue>,
    data: Option<String>,
}

impl AxisOrigin {
    fn same_values(&self, other: &AxisOrigin) -> bool {
        let sorted = |v: &[ParamValue]| {
            let mut v = v.to_vec();
            v.sort_by(compare_values);
            v
        };
        sorted(&self.values) == sorted(&other.values)
    }
}

fn list_values(values: &[ParamValue]) -> String {
    const SHOWN: usize = 12;
    let mut text: Vec<String> = values.iter().take(SHOWN).map(|v| v.to_string()).collect();
    if values.len() > SHOWN {
        text.push(format!("... ({} in all)", values.len()));
    }
    format!("[{}]", text.join(", "))
}

/// The axes of a data source with each one's distinct values.
fn data_axes(source: &DataSource) -> BTreeMap<String, AxisOrigin> {
    source
        .axes
        .iter()
        .map(|axis| {
            let mut values: Vec<ParamValue> = source
                .instances
                .iter()
                .map(|instance| instance.axes[axis].clone())
                .collect();
            values.sort_by(compare_values);
            values.dedup();
            (
                axis.clone(),
                AxisOrigin {
                    values,
                    data: Some(source.name.clone()),
                },
            )
        })
        .collect()
}

/// Checks how axes flow between stages and data sources (gathered and renamed axes must exist
/// upstream, a stage must not sweep an axis it inherits, two inputs joined on an axis from a
/// data source must agree on its values) and returns every stage's axes.
fn check_axes(
    lw: &mut Lowering<'_>,
    stages: &BTreeMap<String, StageDecl>,
    data: &BTreeMap<String, DataSource>,
) -> BTreeMap<String, BTreeSet<String>> {
    let mut axes_of: BTreeMap<&str, BTreeMap<String, AxisOrigin>> = BTreeMap::new();
    let order = stage_order(stages);
    for name in order {
        let decl = &stages[name];
        let mut inherited: BTreeMap<String, (AxisOrigin, String)> = BTreeMap::new();
        for (slot, binding) in &decl.inputs {
            let at = ["stages", name, "inputs", slot.as_str()];
            let (upstream_axes, what) = match &binding.source {
                Source::Stage(upstream) => (
                    axes_of.get(upstream.as_str()).cloned().unwrap_or_default(),
                    format!("stage `{upstream}`"),
                ),
                Source::Data(source) => match data.get(source) {
                    Some(source) => (data_axes(source), format!("data source `{}`", source.name)),
                    None => continue,
                },
                Source::DataSweep(names) => {
                    for source in names.iter().filter_map(|n| data.get(n)) {
                        if !source.axes.is_empty() {
                            lw.value_error(
                                &at,
                                format!(
                                    "a list of data sources takes fixed paths, but `data.{}` is swept along {}; read it alone as `data.{}`",
                                    source.name,
                                    source.axes.join(", "),
                                    source.name
                                ),
                            );
                        }
                    }
                    continue;
                }
            };
            let reaching = reaching_axes(lw, &at, binding, upstream_axes, &what);
            for (axis, origin) in reaching {
                if let Some((earlier, earlier_slot)) = inherited.get(&axis) {
                    let from_data = origin.data.is_some() || earlier.data.is_some();
                    if from_data && !origin.same_values(earlier) {
                        lw.value_error(
                            &at,
                            format!(
                                "input `{slot}` ({what}) and input `{earlier_slot}` are joined on the axis `{axis}`, but their values differ: {} against {}; a join would drop the values one of them lacks",
                                list_values(&origin.values),
                                list_values(&earlier.values)
                            ),
                        );
                    }
                    continue;
                }
                inherited.insert(axis, (origin, slot.clone()));
            }
        }
        let mut axes: BTreeMap<String, AxisOrigin> = inherited
            .iter()
            .map(|(a, (origin, _))| (a.clone(), origin.clone()))
            .collect();
        for (axis, values) in &decl.sweep {
            if let Some((origin, _)) = inherited.get(axis) {
                let message = match &origin.data {
                    Some(source) => format!(
                        "`{axis}` is an axis of data source `{source}`, which this stage reads; it inherits it and cannot sweep it too"
                    ),
                    None => format!("`{axis}` is already swept upstream; this stage inherits it"),
                };
                lw.key_error(&["stages", name, "sweep", axis], message);
            }
            axes.insert(
                axis.clone(),
                AxisOrigin {
                    values: values.clone(),
                    data: None,
                },
            );
        }
        check_per_axis(lw, name, decl, &axes);
        axes_of.insert(name, axes);
    }
    axes_of
        .into_iter()
        .map(|(name, axes)| (name.to_owned(), axes.into_keys().collect()))
        .collect()
}

/// The axes of an input that reach the stage reading it: the upstream's axes under their names
/// here (gathered ones keep theirs and stop there), after checking that every renamed and
/// gathered axis exists upstream.
fn reaching_axes(
    lw: &mut Lowering<'_>,
    at: &[&str],
    binding: &InputBinding,
    upstream_axes: BTreeMap<String, AxisOrigin>,
    what: &str,
) -> Vec<(String, AxisOrigin)> {
    for from in binding.rename.keys() {
        if !upstream_axes.contains_key(from) {
            lw.value_error(
                &[at, &["rename", from]].concat(),
                format!("{what} is not swept along `{from}`"),
            );
        }
    }
    let gathered: &[String] = match &binding.gather {
        Gather::Axes(g) => g,
        _ => &[],
    };
    let upstream_axes: BTreeMap<String, AxisOrigin> = upstream_axes
        .into_iter()
        .map(|(a, origin)| {
            let local = if gathered.contains(&a) {
                a
            } else {
                binding.local_axis(&a)
            };
            (local, origin)
        })
        .collect();
    match &binding.gather {
        Gather::Nothing => upstream_axes.into_iter().collect(),
        Gather::All => {
            if upstream_axes.is_empty() && matches!(binding.source, Source::Data(_)) {
                lw.value_error(at, "a data source with a fixed path has no axes to gather");
            }
            Vec::new()
        }
        Gather::Axes(gathered) => {
            for axis in gathered {
                if !upstream_axes.contains_key(axis) {
                    let known: Vec<&str> = upstream_axes.keys().map(String::as_str).collect();
                    lw.value_error(
                        &[at, &["gather"]].concat(),
                        format!(
                            "{what} is not swept along `{axis}` (its axes: {})",
                            known_or_none(&known)
                        ),
                    );
                }
            }
            upstream_axes
                .into_iter()
                .filter(|(a, _)| !gathered.contains(a))
                .collect()
        }
    }
}

/// Every parameter given per axis value names an axis of its stage and has a value for each of
/// that axis's values.
fn check_per_axis(
    lw: &mut Lowering<'_>,
    name: &str,
    decl: &StageDecl,
    axes: &BTreeMap<String, AxisOrigin>,
) {
    for (param, per) in &decl.per_axis {
        let at = ["stages", name, "params", param.as_str(), "per"];
        let Some(origin) = axes.get(&per.axis) else {
            let known: Vec<&str> = axes.keys().map(String::as_str).collect();
            lw.value_error(
                &at,
                format!(
                    "this stage has no axis `{}` (its axes: {})",
                    per.axis,
                    known_or_none(&known)
                ),
            );
            continue;
        };
        let missing: Vec<ParamValue> = origin
            .values
            .iter()
            .filter(|v| per.at(v).is_none())
            .cloned()
            .collect();
        if !missing.is_empty() {
            lw.value_error(
                &["stages", name, "params", param.as_str(), "values"],
                format!(
                    "no value for {} = {}: every value of the axis needs one",
                    per.axis,
                    list_values(&missing)
                ),
            );
        }
    }
}

/// Stage names in dependency order (inputs first), ties broken by name. Assumes no cycles.
pub fn stage_order(stages: &BTreeMap<String, StageDecl>) -> Vec<&str> {
    let mut order = Vec::with_capacity(stages.len());
    let mut placed = BTreeSet::new();
    while order.len() < stages.len() {
        let before = order.len();
        for (name, decl) in stages {
            if placed.contains(name.as_str()) {
                continue;
            }
            let ready = decl.inputs.values().all(|b| match &b.source {
                Source::Stage(s) => placed.contains(s.as_str()) || !stages.contains_key(s),
                Source::Data(_) | Source::DataSweep(_) => true,
            });
            if ready {
                placed.insert(name.as_str());
                order.push(name.as_str());
            }
        }
        if order.len() == before {
            break;
        }
    }
    order
}
