//! A report's content, built from the registry for a [`ReportSpec`]: every number with the
//! seeds it holds and the nodes (ids and keys) it comes from. The formats render this alone.

use std::collections::{BTreeMap, BTreeSet};

use serde::Serialize;
use xslider_pipeline::{CurveSpec, MatrixSpec, ReportSpec, TableSpec};
use xslider_store::registry::{NodeMetric, NodeNotDone, NodeSeriesPoint, SeedGroupProgress};
use xslider_store::Registry;

use crate::stats::SeedStatistics;
use crate::ReportError;

/// Where a cell's values come from.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Source {
    pub node_id: String,
    pub seed: i64,
    pub key: String,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Cell {
    #[serde(flatten)]
    pub statistics: SeedStatistics,
    pub sources: Vec<Source>,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct TableRow {
    pub stage: String,
    /// The seed group's sweep coordinates (without the seed), by axis.
    pub coordinates: BTreeMap<String, serde_json::Value>,
    /// One per metric of the table; None where the group has no such metric.
    pub cells: Vec<Option<Cell>>,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Table {
    #[serde(flatten)]
    pub spec: TableSpec,
    /// The union of the rows' axes, sorted.
    pub axes: Vec<String>,
    /// The metrics shown, in the spec's order (or sorted, where the spec names none).
    pub columns: Vec<String>,
    pub rows: Vec<TableRow>,
    /// Nodes of the table's stages that are not done: failed (with their error), running, or
    /// not started; their groups' cells hold the seeds that are done.
    pub not_done: Vec<NodeNotDone>,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct MatrixPanel {
    pub stage: String,
    /// `cells[row][column]`; None where no node is done.
    pub cells: Vec<Vec<Option<Cell>>>,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Matrix {
    #[serde(flatten)]
    pub spec: MatrixSpec,
    pub row_values: Vec<serde_json::Value>,
    pub column_values: Vec<serde_json::Value>,
    pub panels: Vec<MatrixPanel>,
    /// The colour scale every panel shares, so that panels compare.
    pub min: f64,
    pub max: f64,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct CurveLine {
    /// The seed group's coordinates and the series name, e.g. `domain=3 validation_loss`.
    pub label: String,
    pub series: String,
    /// (step, mean over the seeds that reached it, seeds).
    pub points: Vec<(i64, f64, usize)>,
    /// Some of its nodes are still running.
    pub running: bool,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Curve {
    #[serde(flatten)]
    pub spec: CurveSpec,
    pub lines: Vec<CurveLine>,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Provenance {
    pub experiment: String,
    pub experiment_file: String,
    /// The hash of the experiment file (and overrides) last planned.
    pub spec_hash: String,
    pub overrides: Vec<String>,
    pub store: String,
    pub xslider_version: String,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Report {
    pub title: String,
    pub provenance: Provenance,
    pub tables: Vec<Table>,
    pub matrices: Vec<Matrix>,
    pub curves: Vec<Curve>,
}

fn coordinates(axes_json: &str) -> BTreeMap<String, serde_json::Value> {
    let mut map: BTreeMap<String, serde_json::Value> =
        serde_json::from_str(axes_json).unwrap_or_default();
    map.remove("seed");
    map
}

/// A coordinate as a label: strings without their quotes.
pub fn coordinate_text(value: &serde_json::Value) -> String {
    match value {
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// Metrics of one seed group, by metric name.
struct Group<'a> {
    stage: &'a str,
    coordinates: BTreeMap<String, serde_json::Value>,
    n_seeds: usize,
    metrics: BTreeMap<&'a str, Vec<&'a NodeMetric>>,
}

fn groups<'a>(
    metrics: &'a [NodeMetric],
    progress: &[SeedGroupProgress],
) -> BTreeMap<&'a str, Group<'a>> {
    let sizes: BTreeMap<&str, i64> = progress
        .iter()
        .map(|g| (g.group.group_id.as_str(), g.group.n_seeds))
        .collect();
    let mut groups: BTreeMap<&str, Group<'_>> = BTreeMap::new();
    for m in metrics {
        let group = groups.entry(m.group_id.as_str()).or_insert_with(|| Group {
            stage: &m.stage,
            coordinates: coordinates(&m.axes_json),
            n_seeds: sizes.get(m.group_id.as_str()).copied().unwrap_or(1) as usize,
            metrics: BTreeMap::new(),
        });
        group.metrics.entry(m.name.as_str()).or_default().push(m);
    }
    groups
}

fn cell(values: &[&NodeMetric], n_seeds: usize) -> Cell {
    let numbers: Vec<f64> = values.iter().map(|m| m.value).collect();
    Cell {
        statistics: SeedStatistics::of(&numbers, n_seeds),
        sources: values
            .iter()
            .map(|m| Source {
                node_id: m.node_id.clone(),
                seed: m.seed,
                key: m.key.clone(),
            })
            .collect(),
    }
}

/// Sweep values in order: as numbers where both are numbers, else as text.
fn compare_values(a: &serde_json::Value, b: &serde_json::Value) -> std::cmp::Ordering {
    match (a.as_f64(), b.as_f64()) {
        (Some(x), Some(y)) => x.total_cmp(&y),
        _ => coordinate_text(a).cmp(&coordinate_text(b)),
    }
}

/// Seed groups in sweep order: axis by axis (names sorted), each by its value.
fn compare_coordinates(
    a: &BTreeMap<String, serde_json::Value>,
    b: &BTreeMap<String, serde_json::Value>,
) -> std::cmp::Ordering {
    a.iter()
        .zip(b)
        .map(|((ka, va), (kb, vb))| ka.cmp(kb).then_with(|| compare_values(va, vb)))
        .find(|o| o.is_ne())
        .unwrap_or_else(|| a.len().cmp(&b.len()))
}

fn table(spec: &TableSpec, groups: &BTreeMap<&str, Group<'_>>, not_done: &[NodeNotDone]) -> Table {
    let mut axes = BTreeSet::new();
    let mut metric_names = BTreeSet::new();
    let mut rows = Vec::new();
    for stage in &spec.stages {
        let mut stage_groups: Vec<&Group<'_>> =
            groups.values().filter(|g| g.stage == stage).collect();
        stage_groups.sort_by(|a, b| compare_coordinates(&a.coordinates, &b.coordinates));
        for g in stage_groups {
            axes.extend(g.coordinates.keys().cloned());
            metric_names.extend(g.metrics.keys().map(|m| m.to_string()));
            rows.push(g);
        }
    }
    let columns: Vec<String> = if spec.metrics.is_empty() {
        metric_names.into_iter().collect()
    } else {
        spec.metrics.clone()
    };
    Table {
        spec: spec.clone(),
        axes: axes.into_iter().collect(),
        rows: rows
            .into_iter()
            .map(|g| TableRow {
                stage: g.stage.to_owned(),
                coordinates: g.coordinates.clone(),
                cells: columns
                    .iter()
                    .map(|c| g.metrics.get(c.as_str()).map(|v| cell(v, g.n_seeds)))
                    .collect(),
            })
            .collect(),
        columns,
        not_done: not_done
            .iter()
            .filter(|n| spec.stages.contains(&n.stage))
            .cloned()
            .collect(),
    }
}

fn matrix(spec: &MatrixSpec, groups: &BTreeMap<&str, Group<'_>>) -> Matrix {
    let mut row_values = Vec::new();
    let mut column_values = Vec::new();
    for g in groups
        .values()
        .filter(|g| spec.stages.iter().any(|s| s == g.stage))
    {
        if let (Some(r), Some(c)) = (
            g.coordinates.get(&spec.rows),
            g.coordinates.get(&spec.columns),
        ) {
            if !row_values.contains(r) {
                row_values.push(r.clone());
            }
            if !column_values.contains(c) {
                column_values.push(c.clone());
            }
        }
    }
    row_values.sort_by(compare_values);
    column_values.sort_by(compare_values);
    let (mut min, mut max) = (f64::INFINITY, f64::NEG_INFINITY);
    let panels = spec
        .stages
        .iter()
        .map(|stage| {
            let mut cells = vec![vec![None; column_values.len()]; row_values.len()];
            for g in groups.values().filter(|g| g.stage == stage) {
                let (Some(r), Some(c)) = (
                    g.coordinates.get(&spec.rows),
                    g.coordinates.get(&spec.columns),
                ) else {
                    continue;
                };
                let (Some(i), Some(j)) = (
                    row_values.iter().position(|v| v == r),
                    column_values.iter().position(|v| v == c),
                ) else {
                    continue;
                };
                if let Some(values) = g.metrics.get(spec.metric.as_str()) {
                    let c = cell(values, g.n_seeds);
                    min = min.min(c.statistics.mean);
                    max = max.max(c.statistics.mean);
                    cells[i][j] = Some(c);
                }
            }
            MatrixPanel {
                stage: stage.clone(),
                cells,
            }
        })
        .collect();
    Matrix {
        spec: spec.clone(),
        row_values,
        column_values,
        panels,
        min,
        max,
    }
}

fn curve(spec: &CurveSpec, points: &[NodeSeriesPoint]) -> Curve {
    // (group, series) -> step -> values; and whether a node of the line is running.
    let mut lines: BTreeMap<(&str, &str), (String, BTreeMap<i64, Vec<f64>>, bool)> =
        BTreeMap::new();
    for p in points.iter().filter(|p| spec.series.contains(&p.name)) {
        let line = lines
            .entry((p.group_id.as_str(), p.name.as_str()))
            .or_insert_with(|| {
                let label = coordinates(&p.axes_json)
                    .iter()
                    .map(|(k, v)| format!("{k}={}", coordinate_text(v)))
                    .chain([p.name.clone()])
                    .collect::<Vec<_>>()
                    .join(" ");
                (label, BTreeMap::new(), false)
            });
        line.1.entry(p.step).or_default().push(p.value);
        line.2 |= p.running;
    }
    Curve {
        spec: spec.clone(),
        lines: lines
            .into_iter()
            .map(|((_, series), (label, steps, running))| CurveLine {
                label,
                series: series.to_owned(),
                points: steps
                    .into_iter()
                    .map(|(step, v)| (step, v.iter().sum::<f64>() / v.len() as f64, v.len()))
                    .collect(),
                running,
            })
            .collect(),
    }
}

/// Builds the report of a recorded experiment from the registry. An empty spec shows a table
/// of every stage that recorded metrics.
pub async fn build_report(
    registry: &Registry,
    spec: &ReportSpec,
    experiment: &str,
    store: &str,
) -> Result<Report, ReportError> {
    let recorded = registry
        .experiment(experiment)
        .await?
        .ok_or_else(|| ReportError::UnknownExperiment(experiment.to_owned()))?;
    let metrics = registry.current_metrics(recorded.id).await?;
    let progress = registry.seed_group_progress(recorded.id).await?;
    let not_done = registry.nodes_not_done(recorded.id).await?;
    let groups = groups(&metrics, &progress);
    let every_stage;
    let spec = if spec.tables.is_empty() && spec.matrices.is_empty() && spec.curves.is_empty() {
        let stages: BTreeSet<&str> = metrics.iter().map(|m| m.stage.as_str()).collect();
        every_stage = ReportSpec {
            title: spec.title.clone(),
            tables: stages.into_iter().map(TableSpec::every_metric_of).collect(),
            ..Default::default()
        };
        &every_stage
    } else {
        spec
    };
    let mut curves = Vec::new();
    for c in &spec.curves {
        let points = registry.stage_series(recorded.id, &c.stage).await?;
        curves.push(curve(c, &points));
    }
    Ok(Report {
        title: if spec.title.is_empty() {
            experiment.to_owned()
        } else {
            spec.title.clone()
        },
        provenance: Provenance {
            experiment: experiment.to_owned(),
            experiment_file: recorded.path.clone(),
            spec_hash: recorded.spec_hash.clone(),
            overrides: recorded.overrides.clone(),
            store: store.to_owned(),
            xslider_version: env!("CARGO_PKG_VERSION").to_owned(),
        },
        tables: spec
            .tables
            .iter()
            .map(|t| table(t, &groups, &not_done))
            .collect(),
        matrices: spec.matrices.iter().map(|m| matrix(m, &groups)).collect(),
        curves,
    })
}
