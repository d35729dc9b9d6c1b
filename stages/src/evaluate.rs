//! `evaluate`: integrates a method's predicted per-step displacements over each test sequence
//! into a trajectory and compares it with the labels: final distance error, absolute
//! trajectory error (RMS over the sequence) and, where the method predicts heading changes, the
//! final heading error; percentiles as metrics and full CDFs as artifacts.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, Int32Array, Int64Array, StringArray};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use xslider_pipeline::{
    Arity, InputSpec, OutputSpec, ParamSpec, ParamValue, Stage, StageContext, StageError,
};

use crate::describe::quantile_sorted;
use crate::sync::wrap_angle;
use crate::table::{int32_column, numeric_column, read_table, write_table};
use crate::StagesError;

pub struct Evaluate;

/// One test sequence's errors.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceErrors {
    pub sequence: i32,
    pub final_distance_m: f64,
    pub ate_m: f64,
    /// NaN when the method predicts no heading.
    pub heading_error_rad: f64,
}

/// The `predictions` table every method writes for `evaluate`: one row per test sample,
/// world-frame displacements, and the heading change where the method predicts one.
pub fn predictions_table(
    sequence: Vec<i32>,
    k: Vec<i32>,
    t_ns: Vec<i64>,
    dx: Vec<f64>,
    dy: Vec<f64>,
    dphi: Option<Vec<f64>>,
) -> Result<RecordBatch, StagesError> {
    let mut fields = vec![
        Field::new("sequence", DataType::Int32, false),
        Field::new("k", DataType::Int32, false),
        Field::new("t_ns", DataType::Int64, false),
        Field::new("dx_m", DataType::Float64, false),
        Field::new("dy_m", DataType::Float64, false),
    ];
    let mut columns: Vec<ArrayRef> = vec![
        Arc::new(Int32Array::from(sequence)),
        Arc::new(Int32Array::from(k)),
        Arc::new(Int64Array::from(t_ns)),
        Arc::new(Float64Array::from(dx)),
        Arc::new(Float64Array::from(dy)),
    ];
    if let Some(dphi) = dphi {
        fields.push(Field::new("dphi_rad", DataType::Float64, false));
        columns.push(Arc::new(Float64Array::from(dphi)));
    }
    Ok(RecordBatch::try_new(
        Arc::new(Schema::new(fields)),
        columns,
    )?)
}

/// Per-step rows grouped by sequence, in row order.
fn by_sequence(ids: &[i32]) -> BTreeMap<i32, Vec<usize>> {
    let mut groups: BTreeMap<i32, Vec<usize>> = BTreeMap::new();
    for (row, id) in ids.iter().enumerate() {
        groups.entry(*id).or_default().push(row);
    }
    groups
}

/// Errors of predicted against true per-step displacements of one sequence.
pub fn sequence_errors(
    sequence: i32,
    truth: (&[f64], &[f64], &[f64]),
    predicted: (&[f64], &[f64], Option<&[f64]>),
) -> SequenceErrors {
    let (mut tx, mut ty, mut px, mut py) = (0.0, 0.0, 0.0, 0.0);
    let mut squared = 0.0;
    for k in 0..truth.0.len() {
        tx += truth.0[k];
        ty += truth.1[k];
        px += predicted.0[k];
        py += predicted.1[k];
        squared += (px - tx).powi(2) + (py - ty).powi(2);
    }
    let heading_error_rad = match predicted.2 {
        Some(dphi) => wrap_angle(dphi.iter().sum::<f64>() - truth.2.iter().sum::<f64>()).abs(),
        None => f64::NAN,
    };
    SequenceErrors {
        sequence,
        final_distance_m: (px - tx).hypot(py - ty),
        ate_m: (squared / truth.0.len().max(1) as f64).sqrt(),
        heading_error_rad,
    }
}

impl Stage for Evaluate {
    fn kind(&self) -> &'static str {
        "evaluate"
    }
    fn version(&self) -> u32 {
        1
    }
    fn doc(&self) -> &'static str {
        "Integrates predicted per-step displacements over each test sequence and reports final distance error, absolute trajectory error and heading error: percentiles and CDFs."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::int(
            "cdf_points",
            "probability levels at which each CDF is tabulated",
        )
        .default_value(ParamValue::Int(101))
        .range(Some(2.0), Some(100000.0))]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![
            InputSpec { name: "predictions", arity: Arity::One, doc: "a method's `predictions` table: sequence, k, dx_m, dy_m and optionally dphi_rad" },
            InputSpec { name: "segments", arity: Arity::One, doc: "the `segmentation` node whose test split was predicted" },
        ]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![
            OutputSpec {
                name: "errors",
                format: "parquet",
                doc: "sequence, final_distance_m, ate_m, heading_error_deg",
            },
            OutputSpec {
                name: "cdf",
                format: "parquet",
                doc: "metric, probability, value",
            },
        ]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let predictions = read_table(ctx.single_input("predictions")?.path("predictions")?)?;
        let test = read_table(ctx.single_input("segments")?.path("test")?)?;
        let bad = |e: StagesError| e.into_stage_error();
        let (truth_ids, pred_ids) = (
            int32_column(&test, "sequence").map_err(bad)?,
            int32_column(&predictions, "sequence").map_err(bad)?,
        );
        if truth_ids != pred_ids {
            return Err(StageError::bad_input(format!("the predictions have {} rows and do not follow the test split's {} rows sequence by sequence", pred_ids.len(), truth_ids.len())));
        }
        let (tdx, tdy, tdphi) = (
            numeric_column(&test, "dx_m").map_err(bad)?,
            numeric_column(&test, "dy_m").map_err(bad)?,
            numeric_column(&test, "dphi_rad").map_err(bad)?,
        );
        let (pdx, pdy) = (
            numeric_column(&predictions, "dx_m").map_err(bad)?,
            numeric_column(&predictions, "dy_m").map_err(bad)?,
        );
        let pdphi = predictions
            .column_by_name("dphi_rad")
            .map(|_| numeric_column(&predictions, "dphi_rad"))
            .transpose()
            .map_err(bad)?;
        if pdx.iter().chain(&pdy).any(|v| !v.is_finite()) {
            return Err(StageError::bad_input(
                "the predictions hold non-finite displacements",
            ));
        }
        let mut errors = Vec::new();
        for (sequence, rows) in by_sequence(&truth_ids) {
            let pick = |v: &[f64]| rows.iter().map(|&r| v[r]).collect::<Vec<f64>>();
            let phi = pdphi.as_ref().map(|p| pick(p));
            errors.push(sequence_errors(
                sequence,
                (&pick(&tdx), &pick(&tdy), &pick(&tdphi)),
                (&pick(&pdx), &pick(&pdy), phi.as_deref()),
            ));
        }
        if errors.is_empty() {
            return Err(StageError::bad_input("the test split has no sequence"));
        }
        let points = ctx.int("cdf_points")? as usize;
        let (mut metric_col, mut p_col, mut v_col) = (Vec::new(), Vec::new(), Vec::new());
        let series: [(&str, Vec<f64>); 3] = [
            (
                "final_distance_m",
                errors.iter().map(|e| e.final_distance_m).collect(),
            ),
            ("ate_m", errors.iter().map(|e| e.ate_m).collect()),
            (
                "heading_error_deg",
                errors
                    .iter()
                    .map(|e| e.heading_error_rad.to_degrees())
                    .filter(|v| v.is_finite())
                    .collect(),
            ),
        ];
        for (name, mut values) in series {
            if values.is_empty() {
                continue;
            }
            values.sort_by(|a, b| a.partial_cmp(b).expect("finite errors"));
            ctx.metric(&format!("{name}.p50"), quantile_sorted(&values, 0.5));
            ctx.metric(&format!("{name}.p90"), quantile_sorted(&values, 0.9));
            for k in 0..points {
                let p = k as f64 / (points - 1) as f64;
                metric_col.push(name);
                p_col.push(p);
                v_col.push(quantile_sorted(&values, p));
            }
        }
        ctx.metric("sequences", errors.len() as f64);
        let table = RecordBatch::try_new(
            Arc::new(Schema::new(vec![
                Field::new("sequence", DataType::Int32, false),
                Field::new("final_distance_m", DataType::Float64, false),
                Field::new("ate_m", DataType::Float64, false),
                Field::new("heading_error_deg", DataType::Float64, true),
            ])),
            vec![
                Arc::new(Int32Array::from(
                    errors.iter().map(|e| e.sequence).collect::<Vec<_>>(),
                )) as ArrayRef,
                Arc::new(Float64Array::from(
                    errors
                        .iter()
                        .map(|e| e.final_distance_m)
                        .collect::<Vec<_>>(),
                )),
                Arc::new(Float64Array::from(
                    errors.iter().map(|e| e.ate_m).collect::<Vec<_>>(),
                )),
                Arc::new(
                    errors
                        .iter()
                        .map(|e| {
                            e.heading_error_rad
                                .is_finite()
                                .then(|| e.heading_error_rad.to_degrees())
                        })
                        .collect::<Float64Array>(),
                ),
            ],
        )
        .map_err(StagesError::from)?;
        let cdf = RecordBatch::try_new(
            Arc::new(Schema::new(vec![
                Field::new("metric", DataType::Utf8, false),
                Field::new("probability", DataType::Float64, false),
                Field::new("value", DataType::Float64, false),
            ])),
            vec![
                Arc::new(StringArray::from(metric_col)) as ArrayRef,
                Arc::new(Float64Array::from(p_col)),
                Arc::new(Float64Array::from(v_col)),
            ],
        )
        .map_err(StagesError::from)?;
        let path = ctx.create_output("errors");
        write_table(&path, &table)?;
        let path = ctx.create_output("cdf");
        write_table(&path, &cdf)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_predictions_have_no_error_and_a_constant_bias_grows_linearly() {
        let truth = (vec![0.01; 100], vec![0.0; 100], vec![0.001; 100]);
        let e = sequence_errors(
            0,
            (&truth.0, &truth.1, &truth.2),
            (&truth.0, &truth.1, Some(&truth.2)),
        );
        assert_eq!(
            (e.final_distance_m, e.ate_m, e.heading_error_rad),
            (0.0, 0.0, 0.0)
        );
        // A bias of 1 mm per step in y: 10 cm at the end, RMS over the ramp sqrt(sum k^2 / n) mm.
        let biased = vec![0.001; 100];
        let e = sequence_errors(0, (&truth.0, &truth.1, &truth.2), (&truth.0, &biased, None));
        assert!((e.final_distance_m - 0.1).abs() < 1e-12);
        let expected_ate =
            ((1..=100).map(|k| (k as f64 * 0.001).powi(2)).sum::<f64>() / 100.0).sqrt();
        assert!((e.ate_m - expected_ate).abs() < 1e-12);
        assert!(e.heading_error_rad.is_nan());
    }
}
