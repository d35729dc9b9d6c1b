//! Reports read the registry and aggregate: the paper reports every figure as the mean of 8
//! seeds, so the unit of a report row is a seed group, and an incomplete group says so.
//!
//! Architecture invariant: reports only read (the registry and artifacts); they never run
//! stages, never write to the store, and never print (the binary formats what they return).

use std::collections::BTreeMap;

use serde::Serialize;
use xslider_store::registry::{NodeMetric, SeedGroupProgress};
use xslider_store::{Registry, StoreError};

/// Errors of report building.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("no experiment `{0}` in the registry (run it first, or see `xslider status`)")]
    UnknownExperiment(String),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// One metric of one seed group, averaged over the seeds that are done.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct GroupMetric {
    pub stage: String,
    pub group_id: String,
    /// The group's sweep coordinates without the seed.
    pub axes: serde_json::Value,
    pub metric: String,
    pub n_seeds: i64,
    /// Seeds whose value is in the mean.
    pub n_done: i64,
    pub complete: bool,
    pub mean: f64,
    /// Sample standard deviation over seeds; None below two seeds.
    pub std: Option<f64>,
    pub min: f64,
    pub max: f64,
}

/// (stage, the group's coordinates as JSON, group id, metric name).
type GroupMetricKey<'a> = (&'a str, String, &'a str, &'a str);

/// Averages every metric over the seeds of its group. Groups with missing seeds are kept but
/// marked `complete: false`, so a table can never silently average a partial group.
pub fn aggregate_seed_groups(
    metrics: &[NodeMetric],
    groups: &[SeedGroupProgress],
) -> Vec<GroupMetric> {
    let sizes: BTreeMap<&str, &SeedGroupProgress> = groups
        .iter()
        .map(|g| (g.group.group_id.as_str(), g))
        .collect();
    // Keyed by stage, then the group's coordinates, so that rows read in sweep order.
    let mut values: BTreeMap<GroupMetricKey<'_>, (Vec<f64>, &str)> = BTreeMap::new();
    for m in metrics {
        let coordinates = sizes
            .get(m.group_id.as_str())
            .map(|g| g.group.axes_json.clone())
            .unwrap_or_default();
        values
            .entry((
                m.stage.as_str(),
                coordinates,
                m.group_id.as_str(),
                m.name.as_str(),
            ))
            .or_insert_with(|| (Vec::new(), m.axes_json.as_str()))
            .0
            .push(m.value);
    }
    let mut rows = Vec::new();
    for ((stage, _, group_id, metric), (vals, axes_json)) in values {
        let n_seeds = sizes
            .get(group_id)
            .map(|g| g.group.n_seeds)
            .unwrap_or(vals.len() as i64);
        let n = vals.len();
        let mean = vals.iter().sum::<f64>() / n as f64;
        let std = (n > 1).then(|| {
            (vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        });
        let mut axes: serde_json::Value =
            serde_json::from_str(axes_json).unwrap_or(serde_json::Value::Null);
        if let Some(map) = axes.as_object_mut() {
            map.remove("seed");
        }
        rows.push(GroupMetric {
            stage: stage.to_owned(),
            group_id: group_id.to_owned(),
            axes,
            metric: metric.to_owned(),
            n_seeds,
            n_done: n as i64,
            complete: n as i64 == n_seeds,
            mean,
            std,
            min: vals.iter().copied().fold(f64::INFINITY, f64::min),
            max: vals.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        });
    }
    rows
}

/// The seed-group table of an experiment, straight from the registry.
pub async fn seed_group_report(
    registry: &Registry,
    experiment: &str,
) -> Result<Vec<GroupMetric>, ReportError> {
    let id = registry
        .experiment_id(experiment)
        .await?
        .ok_or_else(|| ReportError::UnknownExperiment(experiment.to_owned()))?;
    let metrics = registry.current_metrics(id).await?;
    let groups = registry.seed_group_progress(id).await?;
    Ok(aggregate_seed_groups(&metrics, &groups))
}

/// `12.3 ± 0.4 (8/8)` or, for a partial group, `12.3 ± 0.4 (5/8, INCOMPLETE)`.
pub fn format_group_value(row: &GroupMetric) -> String {
    let spread = row
        .std
        .map(|s| format!(" ± {}", significant(s)))
        .unwrap_or_default();
    let completeness = if row.complete {
        format!("{}/{}", row.n_done, row.n_seeds)
    } else {
        format!("{}/{}, INCOMPLETE", row.n_done, row.n_seeds)
    };
    format!("{}{spread} ({completeness})", significant(row.mean))
}

fn significant(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    if x.abs() < 1e-3 || x.abs() >= 1e7 {
        return format!("{x:.3e}");
    }
    let digits = (4 - x.abs().log10().floor() as i32 - 1).clamp(0, 10) as usize;
    format!("{x:.digits$}")
}

#[cfg(test)]
mod tests {
    use super::*;
    use xslider_store::registry::SeedGroupRecord;

    fn metric(group: &str, seed: i64, value: f64) -> NodeMetric {
        NodeMetric {
            node_id: format!("train[seed={seed}]"),
            stage: "train".into(),
            group_id: group.into(),
            axes_json: format!("{{\"seed\":{seed}}}"),
            seed,
            name: "p90_error_m".into(),
            value,
        }
    }

    fn group(id: &str, n_seeds: i64, n_done: i64) -> SeedGroupProgress {
        SeedGroupProgress {
            group: SeedGroupRecord {
                group_id: id.into(),
                stage: "train".into(),
                axes_json: "{}".into(),
                n_seeds,
            },
            n_done,
        }
    }

    #[test]
    fn complete_group_is_averaged_over_all_seeds() {
        let metrics: Vec<_> = (0..4).map(|s| metric("g", s, s as f64)).collect();
        let rows = aggregate_seed_groups(&metrics, &[group("g", 4, 4)]);
        assert_eq!(rows.len(), 1);
        assert!(rows[0].complete);
        assert_eq!(rows[0].mean, 1.5);
        assert!((rows[0].std.unwrap() - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(rows[0].axes, serde_json::json!({}));
        assert_eq!(format_group_value(&rows[0]), "1.500 ± 1.291 (4/4)");
    }

    #[test]
    fn incomplete_group_says_so() {
        let metrics: Vec<_> = (0..5).map(|s| metric("g", s, 1.0)).collect();
        let rows = aggregate_seed_groups(&metrics, &[group("g", 8, 5)]);
        assert!(!rows[0].complete);
        assert_eq!(rows[0].n_done, 5);
        assert!(format_group_value(&rows[0]).ends_with("(5/8, INCOMPLETE)"));
    }
}
