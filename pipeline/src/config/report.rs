//! The experiment file's optional `report:` section: which tables, matrices and curves
//! `xslider report` shows. It is validated with the rest of the file (stage names, sweep axes,
//! unique names), so a typo fails before a batch runs, not after.

use std::collections::{BTreeMap, BTreeSet};

use serde::Deserialize;

use super::{valid_name, Lowering};

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub(super) struct RawReport {
    #[serde(default)]
    title: String,
    #[serde(default)]
    tables: Vec<RawTable>,
    #[serde(default)]
    matrices: Vec<RawMatrix>,
    #[serde(default)]
    curves: Vec<RawCurve>,
    #[serde(default)]
    cdfs: Vec<RawCdf>,
    #[serde(default)]
    bars: Vec<RawBars>,
    #[serde(default)]
    trajectories: Vec<RawTrajectories>,
    #[serde(default)]
    correlations: Vec<RawCorrelation>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCorrelation {
    name: String,
    #[serde(default)]
    label: String,
    #[serde(default)]
    caption: String,
    matrices: Vec<String>,
    #[serde(default)]
    within_rows: bool,
}

/// A sweep coordinate or a table cell a report item picks: a number or a text.
#[derive(Deserialize, Clone)]
#[serde(untagged)]
enum RawValue {
    Int(i64),
    Float(f64),
    Text(String),
}

impl RawValue {
    fn json(&self) -> serde_json::Value {
        match self {
            RawValue::Int(i) => serde_json::Value::from(*i),
            RawValue::Float(f) => serde_json::Value::from(*f),
            RawValue::Text(t) => serde_json::Value::from(t.as_str()),
        }
    }
}

fn json_map(raw: &BTreeMap<String, RawValue>) -> BTreeMap<String, serde_json::Value> {
    raw.iter().map(|(k, v)| (k.clone(), v.json())).collect()
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTable {
    name: String,
    #[serde(default)]
    label: String,
    #[serde(default)]
    caption: String,
    stages: Vec<String>,
    #[serde(default)]
    metrics: Vec<String>,
    #[serde(default)]
    paper: BTreeMap<String, f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMatrix {
    name: String,
    #[serde(default)]
    label: String,
    #[serde(default)]
    caption: String,
    stages: Vec<String>,
    metric: String,
    rows: String,
    columns: String,
    #[serde(default)]
    symmetric: bool,
    #[serde(default)]
    seen_unseen: bool,
    #[serde(default)]
    select: BTreeMap<String, RawValue>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCdf {
    name: String,
    #[serde(default)]
    label: String,
    #[serde(default)]
    caption: String,
    stages: Vec<String>,
    output: String,
    column: String,
    #[serde(default)]
    probability: Option<String>,
    #[serde(default)]
    split: Option<String>,
    #[serde(default, rename = "where")]
    filter: BTreeMap<String, RawValue>,
    #[serde(default)]
    select: BTreeMap<String, RawValue>,
    #[serde(default)]
    pool: Vec<String>,
    #[serde(default)]
    unit: String,
    #[serde(default = "default_percentiles")]
    percentiles: Vec<f64>,
    #[serde(default)]
    paper: BTreeMap<String, BTreeMap<String, f64>>,
    #[serde(default)]
    clip: f64,
}

fn default_percentiles() -> Vec<f64> {
    vec![50.0, 90.0]
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBars {
    name: String,
    #[serde(default)]
    label: String,
    #[serde(default)]
    caption: String,
    stages: Vec<String>,
    metric: String,
    #[serde(default)]
    unit: String,
    #[serde(default)]
    select: BTreeMap<String, RawValue>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTrajectories {
    name: String,
    #[serde(default)]
    label: String,
    #[serde(default)]
    caption: String,
    stages: Vec<String>,
    #[serde(default)]
    sequences: Vec<i64>,
    #[serde(default)]
    first: Option<usize>,
    #[serde(default)]
    select: BTreeMap<String, RawValue>,
    #[serde(default)]
    seed: Option<i64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCurve {
    name: String,
    #[serde(default)]
    label: String,
    #[serde(default)]
    caption: String,
    stage: String,
    series: Vec<String>,
}

/// What a report shows. Absent from the file, the report is every metric of every `evaluate`
/// stage ([`ReportSpec::default_for`]).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct ReportSpec {
    pub title: String,
    pub tables: Vec<TableSpec>,
    pub matrices: Vec<MatrixSpec>,
    pub curves: Vec<CurveSpec>,
    pub cdfs: Vec<CdfSpec>,
    pub bars: Vec<BarSpec>,
    pub trajectories: Vec<TrajectorySpec>,
    pub correlations: Vec<CorrelationSpec>,
}

/// Spearman's rank correlation between matrices of the same report, over the off-diagonal
/// cells (row != column) each pair of panels holds: whether one shift follows another.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct CorrelationSpec {
    pub name: String,
    pub label: String,
    pub caption: String,
    /// Names of matrices of this report; every panel of each takes part.
    pub matrices: Vec<String>,
    /// Rank within each row and average the rows' correlations, for matrices whose rows are on
    /// scales of their own (the latents of one model per row).
    pub within_rows: bool,
}

/// One row per seed group of each stage (a method), one column per metric.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TableSpec {
    /// File name of its outputs (`tables/NAME.csv`).
    pub name: String,
    /// The paper's label of the table or figure it reproduces, e.g. `fig:navigation_vs_baselines`.
    pub label: String,
    pub caption: String,
    pub stages: Vec<String>,
    /// Empty: every metric the stages record.
    pub metrics: Vec<String>,
    /// Values the paper states for a metric, shown beside ours.
    pub paper: BTreeMap<String, f64>,
}

/// A heatmap on one colour scale. Rows and columns are two sweep axes (one panel per stage),
/// or, where `metric` holds the placeholders `{ROWS}` and `{COLUMNS}` (as in
/// `w1.acc_norm.{domain_a}_{domain_b}`), the numbers those take in the metric names one node
/// records (one panel per seed group).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct MatrixSpec {
    pub name: String,
    pub label: String,
    pub caption: String,
    pub stages: Vec<String>,
    pub metric: String,
    pub rows: String,
    pub columns: String,
    /// A cell missing at (i, j) takes the value at (j, i): for distances recorded once a pair.
    pub symmetric: bool,
    /// Rows count the labelled domains (the k lowest) and columns are domains: per row, the
    /// mean over the columns below the row's value (seen, labelled) and over the others
    /// (unseen by augmentation; seen unlabelled by the adapting methods).
    pub seen_unseen: bool,
    /// Only seed groups at these sweep coordinates (each applies to the stages swept along it).
    pub select: BTreeMap<String, serde_json::Value>,
}

impl MatrixSpec {
    /// Whether rows and columns come from the metric's name rather than from sweep axes.
    pub fn is_pattern(&self) -> bool {
        self.metric.contains('{')
    }
}

/// Empirical CDFs of one column of an artifact table, pooled over seeds (and the `pool` axes):
/// one line per stage and remaining seed group (and value of `split`).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct CdfSpec {
    pub name: String,
    pub label: String,
    pub caption: String,
    pub stages: Vec<String>,
    /// The stages' output to read, a Parquet table.
    pub output: String,
    /// The column whose distribution is drawn.
    pub column: String,
    /// Where the table is already a quantile function (`domain-shift`'s `cdf`): its
    /// probability column. Pooled nodes' quantile functions are averaged at each probability.
    pub probability: Option<String>,
    /// A column whose values split a node's rows into lines (such as `domain`).
    pub split: Option<String>,
    /// Only rows whose columns hold these values.
    pub filter: BTreeMap<String, serde_json::Value>,
    /// Only seed groups at these sweep coordinates.
    pub select: BTreeMap<String, serde_json::Value>,
    /// Sweep axes pooled into one line, beside the seeds.
    pub pool: Vec<String>,
    pub unit: String,
    /// Percentiles (0 to 100) of each pooled line, tabulated under the figure.
    pub percentiles: Vec<f64>,
    /// The paper's values by stage and percentile (`p90`), shown beside ours.
    pub paper: BTreeMap<String, BTreeMap<String, f64>>,
    /// The value axis spans the lines' `clip` to `1 - clip` quantiles (0: all of it), so that
    /// a long tail does not squeeze the body; points beyond are drawn on the edge.
    pub clip: f64,
}

/// One bar per seed group of a metric (a run time, say), with its 95% interval.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct BarSpec {
    pub name: String,
    pub label: String,
    pub caption: String,
    pub stages: Vec<String>,
    pub metric: String,
    pub unit: String,
    pub select: BTreeMap<String, serde_json::Value>,
}

/// Chosen test sequences' true trajectories against each stage's (an `evaluate`'s `tracks`):
/// one panel per sequence of one test split.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TrajectorySpec {
    pub name: String,
    pub label: String,
    pub caption: String,
    pub stages: Vec<String>,
    /// Test sequences by id, or, with `first`, the first so many of each test split.
    pub sequences: Vec<i64>,
    pub first: Option<usize>,
    pub select: BTreeMap<String, serde_json::Value>,
    /// The seed whose model is drawn; the lowest done seed where absent.
    pub seed: Option<i64>,
}

/// Per-step series (a training's losses), averaged over each seed group.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct CurveSpec {
    pub name: String,
    pub label: String,
    pub caption: String,
    pub stage: String,
    pub series: Vec<String>,
}

impl TableSpec {
    /// A table of every metric of one stage, named after it.
    pub fn every_metric_of(stage: &str) -> TableSpec {
        TableSpec {
            name: stage.to_owned(),
            label: String::new(),
            caption: String::new(),
            stages: vec![stage.to_owned()],
            metrics: Vec::new(),
            paper: BTreeMap::new(),
        }
    }
}

impl ReportSpec {
    /// The report of an experiment without a `report:` section: a table of every metric of
    /// each stage of kind `evaluate` (one row per method and domain), or of every stage where
    /// there is none; titled by the experiment.
    pub fn default_for(experiment: &super::Experiment) -> ReportSpec {
        let evaluates = experiment.stages.values().any(|s| s.kind == "evaluate");
        let tables = experiment
            .stages
            .values()
            .filter(|s| !evaluates || s.kind == "evaluate")
            .map(|s| TableSpec::every_metric_of(&s.name))
            .collect();
        ReportSpec {
            title: experiment.name.clone(),
            tables,
            ..Default::default()
        }
    }
}

/// The `{name}` placeholders of a metric pattern, in order.
fn placeholders(pattern: &str) -> Vec<String> {
    let mut found = Vec::new();
    let mut rest = pattern;
    while let Some(open) = rest.find('{') {
        let Some(close) = rest[open..].find('}') else {
            break;
        };
        found.push(rest[open + 1..open + close].to_owned());
        rest = &rest[open + close + 1..];
    }
    found
}

fn check_axis(
    lw: &mut Lowering<'_>,
    path: &[&str],
    stage: &str,
    axis: &str,
    axes_of: &BTreeMap<String, BTreeSet<String>>,
) {
    if !axes_of[stage].contains(axis) {
        lw.value_error(
            path,
            format!(
                "stage `{stage}` is not swept along `{axis}` (its axes: {})",
                axes_of[stage]
                    .iter()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        );
    }
}

/// A selected axis applies to the item's stages swept along it; one that none is swept along
/// is a typo.
fn check_select(
    lw: &mut Lowering<'_>,
    path: &[&str],
    stages: &[String],
    select: &BTreeMap<String, RawValue>,
    axes_of: &BTreeMap<String, BTreeSet<String>>,
) {
    for axis in select.keys() {
        let swept = stages
            .iter()
            .any(|s| axes_of.get(s).is_some_and(|axes| axes.contains(axis)));
        if !swept {
            let mut path = path.to_vec();
            path.push(axis);
            lw.value_error(
                &path,
                format!(
                    "none of the stages {} is swept along `{axis}`",
                    stages.join(", ")
                ),
            );
        }
    }
}

fn check_output(
    lw: &mut Lowering<'_>,
    path: &[&str],
    stage: &str,
    output: &str,
    outputs_of: &BTreeMap<String, Vec<String>>,
) {
    let outputs = &outputs_of[stage];
    if !outputs.iter().any(|o| o == output) {
        lw.value_error(
            path,
            format!(
                "stage `{stage}` has no output `{output}` (its outputs: {})",
                outputs.join(", ")
            ),
        );
    }
}

/// Checks the raw section against the stages, their sweep axes and their outputs.
pub(super) fn lower_report(
    lw: &mut Lowering<'_>,
    raw: &RawReport,
    axes_of: &BTreeMap<String, BTreeSet<String>>,
    outputs_of: &BTreeMap<String, Vec<String>>,
) -> ReportSpec {
    let mut names = BTreeSet::new();
    let mut check_name = |lw: &mut Lowering<'_>, path: &[&str], name: &str| {
        if !valid_name(name) {
            lw.value_error(path, "a report item's name is letters, digits, `-` and `_`");
        } else if !names.insert(name.to_owned()) {
            lw.value_error(
                path,
                format!("`{name}` names two report items; names are file names"),
            );
        }
    };
    let check_stage = |lw: &mut Lowering<'_>, path: &[&str], stage: &str| -> bool {
        if axes_of.contains_key(stage) {
            return true;
        }
        lw.value_error(
            path,
            format!(
                "no stage `{stage}`; the experiment has: {}",
                axes_of.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        );
        false
    };
    let mut spec = ReportSpec {
        title: raw.title.clone(),
        ..Default::default()
    };
    for (i, table) in raw.tables.iter().enumerate() {
        let i = i.to_string();
        let at = |key: &'static str| ["report", "tables", i.as_str(), key];
        check_name(lw, &at("name"), &table.name);
        if table.stages.is_empty() {
            lw.value_error(&at("stages"), "a table needs at least one stage");
        }
        for (j, stage) in table.stages.iter().enumerate() {
            let j = j.to_string();
            check_stage(lw, &["report", "tables", &i, "stages", &j], stage);
        }
        spec.tables.push(TableSpec {
            name: table.name.clone(),
            label: table.label.clone(),
            caption: table.caption.clone(),
            stages: table.stages.clone(),
            metrics: table.metrics.clone(),
            paper: table.paper.clone(),
        });
    }
    for (i, matrix) in raw.matrices.iter().enumerate() {
        let i = i.to_string();
        let at = |key: &'static str| ["report", "matrices", i.as_str(), key];
        check_name(lw, &at("name"), &matrix.name);
        if matrix.stages.is_empty() {
            lw.value_error(&at("stages"), "a matrix needs at least one stage");
        }
        if matrix.rows == matrix.columns {
            lw.value_error(&at("columns"), "rows and columns need two different axes");
        }
        let pattern = matrix.metric.contains('{');
        if pattern {
            let placeholders = placeholders(&matrix.metric);
            let expected = [matrix.rows.clone(), matrix.columns.clone()];
            if placeholders.len() != 2 || !expected.iter().all(|e| placeholders.contains(e)) {
                lw.value_error(
                    &at("metric"),
                    format!(
                        "a metric pattern names its rows and columns once each, as `{{{}}}` and `{{{}}}`; found {}",
                        matrix.rows,
                        matrix.columns,
                        if placeholders.is_empty() {
                            "none".to_owned()
                        } else {
                            placeholders
                                .iter()
                                .map(|p| format!("`{{{p}}}`"))
                                .collect::<Vec<_>>()
                                .join(", ")
                        }
                    ),
                );
            }
        }
        for (j, stage) in matrix.stages.iter().enumerate() {
            let j = j.to_string();
            let path = ["report", "matrices", &i, "stages", &j];
            if !check_stage(lw, &path, stage) {
                continue;
            }
            if !pattern {
                for axis in [&matrix.rows, &matrix.columns] {
                    check_axis(lw, &path, stage, axis, axes_of);
                }
            }
        }
        check_select(
            lw,
            &["report", "matrices", &i, "select"],
            &matrix.stages,
            &matrix.select,
            axes_of,
        );
        spec.matrices.push(MatrixSpec {
            name: matrix.name.clone(),
            label: matrix.label.clone(),
            caption: matrix.caption.clone(),
            stages: matrix.stages.clone(),
            metric: matrix.metric.clone(),
            rows: matrix.rows.clone(),
            columns: matrix.columns.clone(),
            symmetric: matrix.symmetric,
            seen_unseen: matrix.seen_unseen,
            select: json_map(&matrix.select),
        });
    }
    for (i, cdf) in raw.cdfs.iter().enumerate() {
        let i = i.to_string();
        let at = |key: &'static str| ["report", "cdfs", i.as_str(), key];
        check_name(lw, &at("name"), &cdf.name);
        if cdf.stages.is_empty() {
            lw.value_error(&at("stages"), "a CDF needs at least one stage");
        }
        for (j, stage) in cdf.stages.iter().enumerate() {
            let j = j.to_string();
            let path = ["report", "cdfs", &i, "stages", &j];
            if !check_stage(lw, &path, stage) {
                continue;
            }
            check_output(lw, &at("output"), stage, &cdf.output, outputs_of);
            for axis in &cdf.pool {
                check_axis(lw, &path, stage, axis, axes_of);
            }
        }
        if !(0.0..0.5).contains(&cdf.clip) {
            lw.value_error(&at("clip"), "`clip` is a probability from 0 up to 0.5");
        }
        if let Some(p) = cdf.percentiles.iter().find(|p| !(0.0..=100.0).contains(*p)) {
            lw.value_error(
                &at("percentiles"),
                format!("a percentile is between 0 and 100, not {p}"),
            );
        }
        for stage in cdf.paper.keys() {
            if !cdf.stages.contains(stage) {
                lw.value_error(
                    &["report", "cdfs", &i, "paper", stage],
                    format!("`{stage}` is not one of this CDF's stages"),
                );
            }
        }
        check_select(lw, &at("select"), &cdf.stages, &cdf.select, axes_of);
        spec.cdfs.push(CdfSpec {
            name: cdf.name.clone(),
            label: cdf.label.clone(),
            caption: cdf.caption.clone(),
            stages: cdf.stages.clone(),
            output: cdf.output.clone(),
            column: cdf.column.clone(),
            probability: cdf.probability.clone(),
            split: cdf.split.clone(),
            filter: json_map(&cdf.filter),
            select: json_map(&cdf.select),
            pool: cdf.pool.clone(),
            unit: cdf.unit.clone(),
            percentiles: cdf.percentiles.clone(),
            paper: cdf.paper.clone(),
            clip: cdf.clip,
        });
    }
    for (i, bars) in raw.bars.iter().enumerate() {
        let i = i.to_string();
        let at = |key: &'static str| ["report", "bars", i.as_str(), key];
        check_name(lw, &at("name"), &bars.name);
        if bars.stages.is_empty() {
            lw.value_error(&at("stages"), "a bar chart needs at least one stage");
        }
        for (j, stage) in bars.stages.iter().enumerate() {
            let j = j.to_string();
            let path = ["report", "bars", &i, "stages", &j];
            check_stage(lw, &path, stage);
        }
        check_select(lw, &at("select"), &bars.stages, &bars.select, axes_of);
        spec.bars.push(BarSpec {
            name: bars.name.clone(),
            label: bars.label.clone(),
            caption: bars.caption.clone(),
            stages: bars.stages.clone(),
            metric: bars.metric.clone(),
            unit: bars.unit.clone(),
            select: json_map(&bars.select),
        });
    }
    for (i, plot) in raw.trajectories.iter().enumerate() {
        let i = i.to_string();
        let at = |key: &'static str| ["report", "trajectories", i.as_str(), key];
        check_name(lw, &at("name"), &plot.name);
        if plot.stages.is_empty() {
            lw.value_error(&at("stages"), "a trajectory plot needs at least one stage");
        }
        match (plot.sequences.is_empty(), plot.first) {
            (true, None) | (true, Some(0)) => lw.value_error(
                &at("sequences"),
                "a trajectory plot needs `sequences` (test sequence ids) or `first: N`",
            ),
            (false, Some(_)) => lw.value_error(
                &at("first"),
                "`first` and `sequences` each choose the sequences; give one",
            ),
            _ => {}
        }
        for (j, stage) in plot.stages.iter().enumerate() {
            let j = j.to_string();
            let path = ["report", "trajectories", &i, "stages", &j];
            if !check_stage(lw, &path, stage) {
                continue;
            }
            check_output(lw, &path, stage, "tracks", outputs_of);
        }
        check_select(lw, &at("select"), &plot.stages, &plot.select, axes_of);
        spec.trajectories.push(TrajectorySpec {
            name: plot.name.clone(),
            label: plot.label.clone(),
            caption: plot.caption.clone(),
            stages: plot.stages.clone(),
            sequences: plot.sequences.clone(),
            first: plot.first,
            select: json_map(&plot.select),
            seed: plot.seed,
        });
    }
    for (i, curve) in raw.curves.iter().enumerate() {
        let i = i.to_string();
        let at = |key: &'static str| ["report", "curves", i.as_str(), key];
        check_name(lw, &at("name"), &curve.name);
        check_stage(lw, &at("stage"), &curve.stage);
        if curve.series.is_empty() {
            lw.value_error(&at("series"), "a curve needs at least one series");
        }
        spec.curves.push(CurveSpec {
            name: curve.name.clone(),
            label: curve.label.clone(),
            caption: curve.caption.clone(),
            stage: curve.stage.clone(),
            series: curve.series.clone(),
        });
    }
    for (i, correlation) in raw.correlations.iter().enumerate() {
        let i = i.to_string();
        let at = |key: &'static str| ["report", "correlations", i.as_str(), key];
        check_name(lw, &at("name"), &correlation.name);
        if correlation.matrices.len() < 2 {
            lw.value_error(&at("matrices"), "a correlation needs at least two matrices");
        }
        for (j, name) in correlation.matrices.iter().enumerate() {
            let j = j.to_string();
            if !raw.matrices.iter().any(|m| &m.name == name) {
                let known: Vec<&str> = raw.matrices.iter().map(|m| m.name.as_str()).collect();
                lw.value_error(
                    &["report", "correlations", &i, "matrices", &j],
                    format!(
                        "no matrix `{name}` in this report (its matrices: {})",
                        if known.is_empty() {
                            "none".to_owned()
                        } else {
                            known.join(", ")
                        }
                    ),
                );
            }
        }
        spec.correlations.push(CorrelationSpec {
            name: correlation.name.clone(),
            label: correlation.label.clone(),
            caption: correlation.caption.clone(),
            matrices: correlation.matrices.clone(),
            within_rows: correlation.within_rows,
        });
    }
    spec
}
