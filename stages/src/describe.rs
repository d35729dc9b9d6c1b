//! `describe`: summary statistics of the numeric columns of a table.

use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{ArrayRef, Float64Array, StringArray, UInt64Array};
use arrow_schema::{DataType, Field, Schema};
use xslider_pipeline::{
    Arity, InputSpec, OutputSpec, ParamSpec, ParamType, ParamValue, Stage, StageContext, StageError,
};

pub use xslider_stats::quantile_sorted;

use crate::table::{is_numeric, numeric_column, read_table, write_table};

pub struct Describe;

/// Count, mean, sample standard deviation and quantiles of the finite values; NaN and nulls are
/// counted apart, never mixed in.
#[derive(Clone, Debug, PartialEq)]
pub struct ColumnSummary {
    pub count: u64,
    pub missing: u64,
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub p10: f64,
    pub p50: f64,
    pub p90: f64,
    pub max: f64,
}

pub fn summarise(values: &[f64]) -> ColumnSummary {
    let mut finite: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    finite.sort_by(|a, b| a.partial_cmp(b).expect("finite values compare"));
    let n = finite.len();
    let mean = if n > 0 {
        finite.iter().sum::<f64>() / n as f64
    } else {
        f64::NAN
    };
    let std = if n > 1 {
        (finite.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
    } else {
        f64::NAN
    };
    ColumnSummary {
        count: n as u64,
        missing: (values.len() - n) as u64,
        mean,
        std,
        min: finite.first().copied().unwrap_or(f64::NAN),
        p10: quantile_sorted(&finite, 0.1),
        p50: quantile_sorted(&finite, 0.5),
        p90: quantile_sorted(&finite, 0.9),
        max: finite.last().copied().unwrap_or(f64::NAN),
    }
}

impl Stage for Describe {
    fn kind(&self) -> &'static str {
        "describe"
    }
    fn version(&self) -> u32 {
        1
    }
    fn doc(&self) -> &'static str {
        "Per numeric column: count of finite values, missing (null, NaN, infinite), mean, sample std, min, 10/50/90th percentiles, max."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::list(
            "columns",
            ParamType::Str,
            "columns to describe; empty describes every numeric column",
        )
        .default_value(ParamValue::List(Vec::new()))]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "table",
            arity: Arity::One,
            doc: "the table to describe",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![OutputSpec {
            name: "summary",
            format: "parquet",
            doc: "one row per column with its statistics",
        }]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let batch = read_table(ctx.single_input("table")?.path("table")?)?;
        let mut names = ctx.strings("columns")?;
        if names.is_empty() {
            names = batch
                .schema()
                .fields()
                .iter()
                .filter(|f| is_numeric(f.data_type()))
                .map(|f| f.name().clone())
                .collect();
        }
        let mut summaries = Vec::new();
        for (i, name) in names.iter().enumerate() {
            ctx.check_cancelled()?;
            let summary = summarise(&numeric_column(&batch, name)?);
            ctx.metric(
                &format!("{name}.mean"),
                if summary.mean.is_finite() {
                    summary.mean
                } else {
                    0.0
                },
            );
            summaries.push(summary);
            ctx.progress(i as u64 + 1, names.len() as u64);
        }
        ctx.metric("rows", batch.num_rows() as f64);
        let float_column = |f: fn(&ColumnSummary) -> f64| -> ArrayRef {
            Arc::new(Float64Array::from(
                summaries.iter().map(f).collect::<Vec<_>>(),
            ))
        };
        let schema = Schema::new(vec![
            Field::new("column", DataType::Utf8, false),
            Field::new("count", DataType::UInt64, false),
            Field::new("missing", DataType::UInt64, false),
            Field::new("mean", DataType::Float64, false),
            Field::new("std", DataType::Float64, false),
            Field::new("min", DataType::Float64, false),
            Field::new("p10", DataType::Float64, false),
            Field::new("p50", DataType::Float64, false),
            Field::new("p90", DataType::Float64, false),
            Field::new("max", DataType::Float64, false),
        ]);
        let columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(names.clone())),
            Arc::new(UInt64Array::from(
                summaries.iter().map(|s| s.count).collect::<Vec<_>>(),
            )),
            Arc::new(UInt64Array::from(
                summaries.iter().map(|s| s.missing).collect::<Vec<_>>(),
            )),
            float_column(|s| s.mean),
            float_column(|s| s.std),
            float_column(|s| s.min),
            float_column(|s| s.p10),
            float_column(|s| s.p50),
            float_column(|s| s.p90),
            float_column(|s| s.max),
        ];
        let out =
            RecordBatch::try_new(Arc::new(schema), columns).map_err(crate::StagesError::from)?;
        let path = ctx.create_output("summary");
        write_table(&path, &out)?;
        Ok(())
    }
}
