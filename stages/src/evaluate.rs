//! `evaluate`: integrates a method's predicted per-step displacements over each test sequence
//! into a trajectory and compares it with the labels; percentiles as metrics and full CDFs as
//! artifacts. Every method is judged on the segmentation's test samples (the predictions must
//! hold exactly those rows), with:
//!
//! - `final_distance_m`: distance between the predicted and true positions at the end;
//! - `ate_m`: absolute trajectory error, RMS over the sequence's samples;
//! - `heading_error_deg`, for methods with a heading estimate (a `dphi_rad` column: the fusion
//!   baseline's fused heading, and RoNIN's, which is the same fused heading it rotates its
//!   inputs by): the error of the estimate at the sequence's end, from the true initial heading,
//!   against the true heading. The paper's heading error (fusion under 9 degrees at p90);
//! - `course_error_deg`, for every method: the course of travel at the sequence's end, the
//!   direction from the position `course_distance_m` (straight line) before the end of the true
//!   track to its end, against the direction of the predicted track between the same samples.
//!   A property of the integrated trajectory, not an estimate of the heading, so it means the
//!   same for Cartesian, Polar, RoNIN and fusion; a sequence whose true track never spans
//!   `course_distance_m` has none (`course_sequences` counts those that do).
//!
//! The initial conditions a method was given (the predictions' schema metadata, written by
//! `predictions_table`) become metrics, `given.initial_position`, `given.initial_heading` and
//! `given.initial_velocity` (1: the truth, 0: not given or zero), so a comparison of methods
//! shows what each was handed.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{ArrayRef, Float64Array, Int32Array, Int64Array, StringArray};
use arrow_schema::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};
use xslider_pipeline::{
    Arity, InputSpec, OutputSpec, ParamSpec, ParamValue, Stage, StageContext, StageError,
};

use crate::describe::quantile_sorted;
use crate::sync::{unwrap_angles, wrap_angle};
use crate::table::{int32_column, int64_column, numeric_column, read_table, write_table};
use crate::StagesError;

pub struct Evaluate;

/// One test sequence's errors.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceErrors {
    pub sequence: i32,
    pub final_distance_m: f64,
    pub ate_m: f64,
    /// Course error at the end (module doc); NaN when the true track is too short.
    pub course_error_rad: f64,
    /// Error of the heading estimate at the end; NaN when the method has none.
    pub heading_error_rad: f64,
}

/// What a method knows of the truth at each sequence's start.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Given {
    GroundTruth,
    Zero,
    /// The method has no such state.
    NotUsed,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct InitialConditions {
    pub position: Given,
    pub heading: Given,
    pub velocity: Given,
}

impl InitialConditions {
    /// The learners: they start from the true pose (the frame of their targets) and never see a
    /// velocity.
    pub fn dead_reckoning() -> InitialConditions {
        InitialConditions {
            position: Given::GroundTruth,
            heading: Given::GroundTruth,
            velocity: Given::NotUsed,
        }
    }
}

const INITIAL_CONDITIONS_KEY: &str = "xslider.initial_conditions";

/// The `predictions` table every method writes for `evaluate`: one row per test sample,
/// world-frame displacements, the robot's heading change where the method predicts one, and
/// the initial conditions it was given in the schema metadata.
pub fn predictions_table(
    sequence: Vec<i32>,
    k: Vec<i32>,
    t_ns: Vec<i64>,
    dx: Vec<f64>,
    dy: Vec<f64>,
    dphi: Option<Vec<f64>>,
    initial: &InitialConditions,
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
    let metadata = std::collections::HashMap::from([(
        INITIAL_CONDITIONS_KEY.to_owned(),
        serde_json::to_string(initial).expect("serialises"),
    )]);
    Ok(RecordBatch::try_new(
        Arc::new(Schema::new_with_metadata(fields, metadata)),
        columns,
    )?)
}

/// The initial conditions recorded in a predictions table, if it has them.
pub fn initial_conditions(predictions: &RecordBatch) -> Option<InitialConditions> {
    let schema = predictions.schema();
    serde_json::from_str(schema.metadata().get(INITIAL_CONDITIONS_KEY)?).ok()
}

/// Per-step rows grouped by sequence, in row order.
fn by_sequence(ids: &[i32]) -> BTreeMap<i32, Vec<usize>> {
    let mut groups: BTreeMap<i32, Vec<usize>> = BTreeMap::new();
    for (row, id) in ids.iter().enumerate() {
        groups.entry(*id).or_default().push(row);
    }
    groups
}

/// Positions after each step, starting from the origin: n + 1 points.
fn track(dx: &[f64], dy: &[f64]) -> Vec<(f64, f64)> {
    let mut points = vec![(0.0, 0.0)];
    let (mut x, mut y) = (0.0, 0.0);
    for (a, b) in dx.iter().zip(dy) {
        x += a;
        y += b;
        points.push((x, y));
    }
    points
}

/// The course error at the end of a sequence (module doc); NaN when the true track never
/// spans `course_distance_m`.
pub fn course_error(truth: &[(f64, f64)], predicted: &[(f64, f64)], course_distance_m: f64) -> f64 {
    let end = truth.len() - 1;
    let (tx, ty) = truth[end];
    let Some(j) = (0..end)
        .rev()
        .find(|&j| (tx - truth[j].0).hypot(ty - truth[j].1) >= course_distance_m)
    else {
        return f64::NAN;
    };
    let true_course = (ty - truth[j].1).atan2(tx - truth[j].0);
    let (px, py) = predicted[end];
    let predicted_course = (py - predicted[j].1).atan2(px - predicted[j].0);
    wrap_angle(predicted_course - true_course).abs()
}

/// Errors of predicted against true per-step displacements of one sequence; `truth.2` is the
/// robot's heading at each sample.
pub fn sequence_errors(
    sequence: i32,
    truth: (&[f64], &[f64], &[f64]),
    predicted: (&[f64], &[f64], Option<&[f64]>),
    course_distance_m: f64,
) -> SequenceErrors {
    let (true_track, predicted_track) = (track(truth.0, truth.1), track(predicted.0, predicted.1));
    let squared: f64 = true_track[1..]
        .iter()
        .zip(&predicted_track[1..])
        .map(|(t, p)| (p.0 - t.0).powi(2) + (p.1 - t.1).powi(2))
        .sum();
    let (t_end, p_end) = (
        true_track[true_track.len() - 1],
        predicted_track[predicted_track.len() - 1],
    );
    let heading_error_rad = match predicted.2 {
        Some(dphi) => {
            let heading = unwrap_angles(truth.2);
            let true_change = heading[heading.len() - 1] - heading[0];
            wrap_angle(dphi.iter().sum::<f64>() - true_change).abs()
        }
        None => f64::NAN,
    };
    SequenceErrors {
        sequence,
        final_distance_m: (p_end.0 - t_end.0).hypot(p_end.1 - t_end.1),
        ate_m: (squared / truth.0.len().max(1) as f64).sqrt(),
        course_error_rad: course_error(&true_track, &predicted_track, course_distance_m),
        heading_error_rad,
    }
}

impl Stage for Evaluate {
    fn kind(&self) -> &'static str {
        "evaluate"
    }
    fn version(&self) -> u32 {
        // 2: a course error for every method, the yaw error for heading predictions, the same
        // test samples enforced, the initial conditions as metrics.
        // 3: the `tracks` output.
        // 4: the heading estimate's error named `heading_error_deg`, the track's course
        // `course_error_deg`.
        4
    }
    fn doc(&self) -> &'static str {
        "Integrates predicted per-step displacements over each test sequence and reports final distance error, absolute trajectory error, the course error of every method and the error of the heading estimate of methods that have one (fusion, RoNIN): percentiles and CDFs, and the initial conditions each method was given."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::int(
                "cdf_points",
                "probability levels at which each CDF is tabulated",
            )
            .default_value(ParamValue::Int(101))
            .range(Some(2.0), Some(100000.0)),
            ParamSpec::float(
                "course_distance_m",
                "straight-line distance at the end of a sequence over which the course is compared",
            )
            .default_float(0.5)
            .range(Some(0.01), None),
            ParamSpec::int(
                "track_stride",
                "every how many samples a point of the `tracks` output is kept (7: 10 Hz at 70 Hz); each sequence's last point is always kept",
            )
            .default_value(ParamValue::Int(7))
            .range(Some(1.0), Some(100000.0)),
        ]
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
                doc: "sequence, final_distance_m, ate_m, course_error_deg (the track's course; null when the track is too short), heading_error_deg (the heading estimate's; null unless the method has one)",
            },
            OutputSpec {
                name: "cdf",
                format: "parquet",
                doc: "metric, probability, value",
            },
            OutputSpec {
                name: "tracks",
                format: "parquet",
                doc: "sequence, k (samples from the start), x_true_m, y_true_m, x_m, y_m: the true and predicted trajectories from the sequence's start, every `track_stride` samples and the last",
            },
        ]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let predictions = read_table(ctx.single_input("predictions")?.path("predictions")?)?;
        let test = read_table(ctx.single_input("segments")?.path("test")?)?;
        let compared = ComparedColumns::read(&test, &predictions)?;
        let course_distance_m = ctx.float("course_distance_m")?;
        let stride = ctx.int("track_stride")? as usize;
        let (errors, tracks) = compared.per_sequence(course_distance_m, stride);
        if errors.is_empty() {
            return Err(StageError::bad_input("the test split has no sequence"));
        }
        let points = ctx.int("cdf_points")? as usize;
        let cdf = error_distributions(ctx, &errors, points);
        ctx.metric("sequences", errors.len() as f64);
        record_initial_conditions(ctx, &predictions);
        let table = errors_table(&errors)?;
        let cdf = cdf.into_batch()?;
        let path = ctx.create_output("errors");
        write_table(&path, &table)?;
        let path = ctx.create_output("cdf");
        write_table(&path, &cdf)?;
        let path = ctx.create_output("tracks");
        write_table(&path, &tracks.into_batch()?)?;
        Ok(())
    }
}

/// The test split's and the predictions' columns that are compared, once the predictions are
/// known to follow the test samples row by row and to hold finite displacements.
struct ComparedColumns {
    sequence: Vec<i32>,
    true_dx: Vec<f64>,
    true_dy: Vec<f64>,
    true_heading: Vec<f64>,
    dx: Vec<f64>,
    dy: Vec<f64>,
    dphi: Option<Vec<f64>>,
}

impl ComparedColumns {
    fn read(test: &RecordBatch, predictions: &RecordBatch) -> Result<ComparedColumns, StageError> {
        let (truth_ids, pred_ids) = (
            int32_column(test, "sequence")?,
            int32_column(predictions, "sequence")?,
        );
        // Every method on the same samples: a method that skipped or moved some would be
        // judged on other data.
        if truth_ids != pred_ids
            || int64_column(test, "t_ns")? != int64_column(predictions, "t_ns")?
        {
            return Err(StageError::bad_input(format!("the predictions have {} rows and do not follow the test split's {} samples (sequence and t_ns) row by row", pred_ids.len(), truth_ids.len())));
        }
        let (true_dx, true_dy, true_heading) = (
            numeric_column(test, "dx_m")?,
            numeric_column(test, "dy_m")?,
            numeric_column(test, "heading_rad")?,
        );
        let (dx, dy) = (
            numeric_column(predictions, "dx_m")?,
            numeric_column(predictions, "dy_m")?,
        );
        let dphi = predictions
            .column_by_name("dphi_rad")
            .map(|_| numeric_column(predictions, "dphi_rad"))
            .transpose()?;
        if dx.iter().chain(&dy).any(|v| !v.is_finite()) {
            return Err(StageError::bad_input(
                "the predictions hold non-finite displacements",
            ));
        }
        Ok(ComparedColumns {
            sequence: truth_ids,
            true_dx,
            true_dy,
            true_heading,
            dx,
            dy,
            dphi,
        })
    }

    /// Each test sequence's errors and its two tracks, in sequence order.
    fn per_sequence(
        &self,
        course_distance_m: f64,
        stride: usize,
    ) -> (Vec<SequenceErrors>, TrackColumns) {
        let mut errors = Vec::new();
        let mut tracks = TrackColumns::default();
        for (sequence, rows) in by_sequence(&self.sequence) {
            let pick = |v: &[f64]| rows.iter().map(|&r| v[r]).collect::<Vec<f64>>();
            let phi = self.dphi.as_ref().map(|p| pick(p));
            let (true_dx, true_dy, pred_dx, pred_dy) = (
                pick(&self.true_dx),
                pick(&self.true_dy),
                pick(&self.dx),
                pick(&self.dy),
            );
            errors.push(sequence_errors(
                sequence,
                (&true_dx, &true_dy, &pick(&self.true_heading)),
                (&pred_dx, &pred_dy, phi.as_deref()),
                course_distance_m,
            ));
            tracks.push(
                sequence,
                &track(&true_dx, &true_dy),
                &track(&pred_dx, &pred_dy),
                stride,
            );
        }
        (errors, tracks)
    }
}

/// The error series the metrics and CDFs are of, angles in degrees; an angle a sequence has
/// none of (NaN) is left out.
fn error_series(errors: &[SequenceErrors]) -> [(&'static str, Vec<f64>); 4] {
    let degrees = |values: Vec<f64>| -> Vec<f64> {
        values
            .into_iter()
            .map(f64::to_degrees)
            .filter(|v| v.is_finite())
            .collect()
    };
    [
        (
            "final_distance_m",
            errors.iter().map(|e| e.final_distance_m).collect(),
        ),
        ("ate_m", errors.iter().map(|e| e.ate_m).collect()),
        (
            "course_error_deg",
            degrees(errors.iter().map(|e| e.course_error_rad).collect()),
        ),
        (
            "heading_error_deg",
            degrees(errors.iter().map(|e| e.heading_error_rad).collect()),
        ),
    ]
}

/// The median and 90th percentile of each error series as metrics, and its CDF at `points`
/// probability levels; a series with no value (no heading estimate) has neither.
fn error_distributions(
    ctx: &mut StageContext<'_>,
    errors: &[SequenceErrors],
    points: usize,
) -> CdfColumns {
    let series = error_series(errors);
    ctx.metric("course_sequences", series[2].1.len() as f64);
    let mut cdf = CdfColumns::default();
    for (name, mut values) in series {
        if values.is_empty() {
            continue;
        }
        values.sort_by(|a, b| a.partial_cmp(b).expect("finite errors"));
        ctx.metric(&format!("{name}.p50"), quantile_sorted(&values, 0.5));
        ctx.metric(&format!("{name}.p90"), quantile_sorted(&values, 0.9));
        cdf.push(name, &values, points);
    }
    cdf
}

/// The initial conditions the predictions record, as metrics: 1 where the method was given
/// the truth.
fn record_initial_conditions(ctx: &mut StageContext<'_>, predictions: &RecordBatch) {
    if let Some(initial) = initial_conditions(predictions) {
        for (name, given) in [
            ("position", initial.position),
            ("heading", initial.heading),
            ("velocity", initial.velocity),
        ] {
            let truth = if given == Given::GroundTruth {
                1.0
            } else {
                0.0
            };
            ctx.metric(&format!("given.initial_{name}"), truth);
        }
    }
}

/// The `errors` output: one row per sequence, angles in degrees, null where there is none.
fn errors_table(errors: &[SequenceErrors]) -> Result<RecordBatch, StagesError> {
    let degrees_or_null = |rad: f64| rad.is_finite().then(|| rad.to_degrees());
    Ok(RecordBatch::try_new(
        Arc::new(Schema::new(vec![
            Field::new("sequence", DataType::Int32, false),
            Field::new("final_distance_m", DataType::Float64, false),
            Field::new("ate_m", DataType::Float64, false),
            Field::new("course_error_deg", DataType::Float64, true),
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
                    .map(|e| degrees_or_null(e.course_error_rad))
                    .collect::<Float64Array>(),
            ),
            Arc::new(
                errors
                    .iter()
                    .map(|e| degrees_or_null(e.heading_error_rad))
                    .collect::<Float64Array>(),
            ),
        ],
    )?)
}

/// The `cdf` output's columns, metric after metric.
#[derive(Default)]
struct CdfColumns {
    metric: Vec<&'static str>,
    probability: Vec<f64>,
    value: Vec<f64>,
}

impl CdfColumns {
    /// The CDF of `sorted` at `points` probability levels from 0 to 1.
    fn push(&mut self, name: &'static str, sorted: &[f64], points: usize) {
        for k in 0..points {
            let p = k as f64 / (points - 1) as f64;
            self.metric.push(name);
            self.probability.push(p);
            self.value.push(quantile_sorted(sorted, p));
        }
    }

    fn into_batch(self) -> Result<RecordBatch, StagesError> {
        Ok(RecordBatch::try_new(
            Arc::new(Schema::new(vec![
                Field::new("metric", DataType::Utf8, false),
                Field::new("probability", DataType::Float64, false),
                Field::new("value", DataType::Float64, false),
            ])),
            vec![
                Arc::new(StringArray::from(self.metric)) as ArrayRef,
                Arc::new(Float64Array::from(self.probability)),
                Arc::new(Float64Array::from(self.value)),
            ],
        )?)
    }
}

/// The `tracks` output's columns, sequence after sequence.
#[derive(Default)]
struct TrackColumns {
    sequence: Vec<i32>,
    k: Vec<i32>,
    true_x: Vec<f64>,
    true_y: Vec<f64>,
    x: Vec<f64>,
    y: Vec<f64>,
}

impl TrackColumns {
    /// Every `stride`-th point of one sequence's two tracks, and its last.
    fn push(
        &mut self,
        sequence: i32,
        truth: &[(f64, f64)],
        predicted: &[(f64, f64)],
        stride: usize,
    ) {
        let last = truth.len() - 1;
        for k in (0..=last).filter(|&k| k % stride == 0 || k == last) {
            self.sequence.push(sequence);
            self.k.push(k as i32);
            self.true_x.push(truth[k].0);
            self.true_y.push(truth[k].1);
            self.x.push(predicted[k].0);
            self.y.push(predicted[k].1);
        }
    }

    fn into_batch(self) -> Result<RecordBatch, StagesError> {
        let float = |name: &str| Field::new(name, DataType::Float64, false);
        Ok(RecordBatch::try_new(
            Arc::new(Schema::new(vec![
                Field::new("sequence", DataType::Int32, false),
                Field::new("k", DataType::Int32, false),
                float("x_true_m"),
                float("y_true_m"),
                float("x_m"),
                float("y_m"),
            ])),
            vec![
                Arc::new(Int32Array::from(self.sequence)) as ArrayRef,
                Arc::new(Int32Array::from(self.k)),
                Arc::new(Float64Array::from(self.true_x)),
                Arc::new(Float64Array::from(self.true_y)),
                Arc::new(Float64Array::from(self.x)),
                Arc::new(Float64Array::from(self.y)),
            ],
        )?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_predictions_have_no_error_and_a_constant_bias_grows_linearly() {
        let heading: Vec<f64> = (0..100).map(|k| k as f64 * 0.001).collect();
        // A heading method's dphi is the change to the next sample; the last has none.
        let mut dphi = vec![0.001; 99];
        dphi.push(0.0);
        let truth = (vec![0.01; 100], vec![0.0; 100], heading);
        let e = sequence_errors(
            0,
            (&truth.0, &truth.1, &truth.2),
            (&truth.0, &truth.1, Some(&dphi)),
            0.5,
        );
        assert_eq!(
            (e.final_distance_m, e.ate_m, e.course_error_rad),
            (0.0, 0.0, 0.0)
        );
        assert!(e.heading_error_rad < 1e-15, "{}", e.heading_error_rad);
        // A bias of 1 mm per step in y: 10 cm at the end, RMS over the ramp sqrt(sum k^2 / n) mm.
        let biased = vec![0.001; 100];
        let e = sequence_errors(
            0,
            (&truth.0, &truth.1, &truth.2),
            (&truth.0, &biased, None),
            0.5,
        );
        assert!((e.final_distance_m - 0.1).abs() < 1e-12);
        let expected_ate =
            ((1..=100).map(|k| (k as f64 * 0.001).powi(2)).sum::<f64>() / 100.0).sqrt();
        assert!((e.ate_m - expected_ate).abs() < 1e-12);
        // Over the last 0.5 m (50 steps) the prediction drifts 5 cm sideways: atan(0.1).
        assert!((e.course_error_rad - 0.1f64.atan()).abs() < 1e-12);
        assert!(e.heading_error_rad.is_nan());
    }

    #[test]
    fn the_course_is_that_of_the_last_stretch_and_needs_enough_motion() {
        // Reversing along -x: predicted and true tracks agree in direction, so no error.
        let back = vec![-0.01; 100];
        let zero = vec![0.0; 100];
        let e = sequence_errors(0, (&back, &zero, &zero), (&back, &zero, None), 0.5);
        assert_eq!(e.course_error_rad, 0.0);
        // A prediction that drives forwards while the robot reverses is off by pi.
        let e = sequence_errors(
            0,
            (&back, &zero, &zero),
            (&vec![0.01; 100], &zero, None),
            0.5,
        );
        assert!((e.course_error_rad - std::f64::consts::PI).abs() < 1e-12);
        // 20 cm in all: no stretch of 0.5 m, no course.
        let short = vec![0.002; 100];
        let e = sequence_errors(0, (&short, &zero, &zero), (&short, &zero, None), 0.5);
        assert!(e.course_error_rad.is_nan());
    }
}
