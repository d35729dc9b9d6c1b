//! `bootstrap-mean` (seeded) and `seed-summary` (gathers the seeds of a seed group): the
//! uncertainty of a column's mean and how much of it is resampling noise.

use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{ArrayRef, Float64Array, Int64Array, StringArray};
use arrow_schema::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};
use xslider_pipeline::{
    Arity, InputSpec, OutputSpec, ParamSpec, ParamValue, Stage, StageContext, StageError,
};

use crate::describe::{quantile_sorted, summarise};
use crate::table::{numeric_column, read_table, write_table};
use crate::{SplitMix64, StagesError};

pub struct BootstrapMean;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct BootstrapEstimate {
    pub column: String,
    pub seed: u64,
    pub n_values: u64,
    pub n_excluded: u64,
    pub resamples: u64,
    pub confidence: f64,
    pub mean: f64,
    pub std_error: f64,
    pub ci_low: f64,
    pub ci_high: f64,
}

/// Percentile bootstrap of the mean: `resamples` means of samples drawn with replacement.
pub fn bootstrap_mean(
    values: &[f64],
    resamples: u64,
    confidence: f64,
    seed: u64,
) -> (f64, f64, f64, f64) {
    let n = values.len() as u64;
    let mean = values.iter().sum::<f64>() / n as f64;
    let mut rng = SplitMix64::new(seed);
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| (0..n).map(|_| values[rng.below(n) as usize]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(|a, b| a.partial_cmp(b).expect("finite means compare"));
    let spread = summarise(&means).std;
    let alpha = (1.0 - confidence) / 2.0;
    (
        mean,
        spread,
        quantile_sorted(&means, alpha),
        quantile_sorted(&means, 1.0 - alpha),
    )
}

impl Stage for BootstrapMean {
    fn kind(&self) -> &'static str {
        "bootstrap-mean"
    }
    fn version(&self) -> u32 {
        1
    }
    fn doc(&self) -> &'static str {
        "Percentile-bootstrap confidence interval of a column's mean over its finite values, resampled with the node's seed."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::string("column", "the numeric column"),
            ParamSpec::int("resamples", "number of bootstrap resamples")
                .default_int(1000)
                .range(Some(2.0), Some(1e7)),
            ParamSpec::float("confidence", "coverage of the interval")
                .default_float(0.95)
                .range(Some(0.5), Some(0.999)),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "table",
            arity: Arity::One,
            doc: "the table holding the column",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![OutputSpec {
            name: "estimate",
            format: "json",
            doc: "mean, bootstrap standard error and interval",
        }]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let column = ctx.string("column")?.to_owned();
        let values = numeric_column(
            &read_table(ctx.single_input("table")?.path("table")?)?,
            &column,
        )?;
        let finite: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if finite.is_empty() {
            return Err(StageError::bad_input(format!(
                "column `{column}` has no finite value"
            )));
        }
        let resamples = ctx.int("resamples")? as u64;
        let confidence = ctx.float("confidence")?;
        let (mean, std_error, ci_low, ci_high) =
            bootstrap_mean(&finite, resamples, confidence, ctx.seed());
        let estimate = BootstrapEstimate {
            column,
            seed: ctx.seed(),
            n_values: finite.len() as u64,
            n_excluded: (values.len() - finite.len()) as u64,
            resamples,
            confidence,
            mean,
            std_error,
            ci_low,
            ci_high,
        };
        ctx.metric("mean", mean);
        ctx.metric("std_error", std_error);
        ctx.metric("ci_low", ci_low);
        ctx.metric("ci_high", ci_high);
        let path = ctx.create_output("estimate");
        std::fs::write(
            &path,
            serde_json::to_vec_pretty(&estimate).expect("estimates serialise"),
        )
        .map_err(|source| StagesError::Io {
            path: path.clone(),
            source,
        })?;
        Ok(())
    }
}

pub struct SeedSummary;

impl Stage for SeedSummary {
    fn kind(&self) -> &'static str {
        "seed-summary"
    }
    fn version(&self) -> u32 {
        1
    }
    fn doc(&self) -> &'static str {
        "Tabulates the bootstrap estimates of a seed group and how much the interval bounds vary with the seed."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::int("expected_seeds", "the group's size; fewer estimates is an error, so nothing is averaged over an incomplete group").default_value(ParamValue::Int(1)).range(Some(1.0), None)]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "estimates",
            arity: Arity::Many,
            doc: "bootstrap-mean outputs gathered over seeds",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![OutputSpec {
            name: "summary",
            format: "parquet",
            doc: "one row per seed: source node, seed, mean, std error, interval",
        }]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let mut estimates = Vec::new();
        for input in ctx.input("estimates")? {
            let path = input.path("estimate")?;
            let text = std::fs::read(path).map_err(|source| StagesError::Io {
                path: path.to_path_buf(),
                source,
            })?;
            let estimate: BootstrapEstimate =
                serde_json::from_slice(&text).map_err(|e| StagesError::BadFile {
                    path: path.to_path_buf(),
                    message: format!("not a bootstrap estimate: {e}"),
                })?;
            estimates.push((input.source.clone(), estimate));
        }
        let expected = ctx.int("expected_seeds")? as usize;
        if estimates.len() != expected {
            return Err(StageError::bad_input(format!(
                "expected {expected} seeds, the group has {}",
                estimates.len()
            )));
        }
        for (name, pick) in [
            (
                "ci_low",
                (|e: &BootstrapEstimate| e.ci_low) as fn(&BootstrapEstimate) -> f64,
            ),
            ("ci_high", |e| e.ci_high),
            ("std_error", |e| e.std_error),
        ] {
            let values: Vec<f64> = estimates.iter().map(|(_, e)| pick(e)).collect();
            let summary = summarise(&values);
            ctx.metric(&format!("{name}.mean"), summary.mean);
            ctx.metric(&format!("{name}.spread"), summary.max - summary.min);
        }
        ctx.metric("n_seeds", estimates.len() as f64);
        let schema = Schema::new(vec![
            Field::new("node", DataType::Utf8, false),
            Field::new("seed", DataType::Int64, false),
            Field::new("mean", DataType::Float64, false),
            Field::new("std_error", DataType::Float64, false),
            Field::new("ci_low", DataType::Float64, false),
            Field::new("ci_high", DataType::Float64, false),
        ]);
        let column = |f: fn(&BootstrapEstimate) -> f64| -> ArrayRef {
            Arc::new(Float64Array::from(
                estimates.iter().map(|(_, e)| f(e)).collect::<Vec<_>>(),
            ))
        };
        let columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(
                estimates.iter().map(|(s, _)| s.clone()).collect::<Vec<_>>(),
            )),
            Arc::new(Int64Array::from(
                estimates
                    .iter()
                    .map(|(_, e)| e.seed as i64)
                    .collect::<Vec<_>>(),
            )),
            column(|e| e.mean),
            column(|e| e.std_error),
            column(|e| e.ci_low),
            column(|e| e.ci_high),
        ];
        let batch = RecordBatch::try_new(Arc::new(schema), columns).map_err(StagesError::from)?;
        let path = ctx.create_output("summary");
        write_table(&path, &batch)?;
        Ok(())
    }
}
