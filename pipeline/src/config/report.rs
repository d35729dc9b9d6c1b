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

/// A heatmap of one metric over two sweep axes, one panel per stage on one colour scale.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct MatrixSpec {
    pub name: String,
    pub label: String,
    pub caption: String,
    pub stages: Vec<String>,
    pub metric: String,
    pub rows: String,
    pub columns: String,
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

/// Checks the raw section against the stages and their sweep axes.
pub(super) fn lower_report(
    lw: &mut Lowering<'_>,
    raw: &RawReport,
    axes_of: &BTreeMap<String, BTreeSet<String>>,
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
        for (j, stage) in matrix.stages.iter().enumerate() {
            let j = j.to_string();
            let path = ["report", "matrices", &i, "stages", &j];
            if !check_stage(lw, &path, stage) {
                continue;
            }
            for axis in [&matrix.rows, &matrix.columns] {
                if !axes_of[stage].contains(axis) {
                    lw.value_error(
                        &path,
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
        }
        spec.matrices.push(MatrixSpec {
            name: matrix.name.clone(),
            label: matrix.label.clone(),
            caption: matrix.caption.clone(),
            stages: matrix.stages.clone(),
            metric: matrix.metric.clone(),
            rows: matrix.rows.clone(),
            columns: matrix.columns.clone(),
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
    spec
}
