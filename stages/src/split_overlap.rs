//! `split-overlap`: whether any test sequence of one segmentation overlaps in time a training
//! sequence of another, as when a model trained on IMU2's training split is tested on IMU1's
//! test split of the same session: an overlap would let the test see moments the model was
//! trained on. Both segmentations must come from the same session (one time line).
//!
//! Metrics: `test_sequences`, `train_sequences`, `overlapping` (test sequences that overlap
//! some training sequence) and `overlap_s` (their total overlapping time). With `fail` (the
//! default) any overlap fails the node, naming the first.

use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{ArrayRef, Int32Array, Int64Array};
use arrow_schema::{DataType, Field, Schema};
use xslider_pipeline::{
    Arity, InputSpec, OutputSpec, ParamSpec, ParamValue, Stage, StageContext, StageError,
};

use crate::table::{int32_column, int64_column, read_table_columns, write_table};
use crate::StagesError;

pub struct SplitOverlap;

/// (sequence, first t_ns, last t_ns) of each sequence of a split, in time order.
fn spans(path: &std::path::Path) -> Result<Vec<(i32, i64, i64)>, StageError> {
    let table = read_table_columns(path, &["sequence", "t_ns"])?;
    let (ids, t) = (
        int32_column(&table, "sequence")?,
        int64_column(&table, "t_ns")?,
    );
    let mut spans: Vec<(i32, i64, i64)> = Vec::new();
    for (id, t) in ids.into_iter().zip(t) {
        match spans.last_mut() {
            Some(last) if last.0 == id => {
                last.1 = last.1.min(t);
                last.2 = last.2.max(t);
            }
            _ => spans.push((id, t, t)),
        }
    }
    spans.sort_by_key(|s| s.1);
    Ok(spans)
}

/// The overlap in ns of each test span with the training spans (both sorted by start).
pub fn overlaps(test: &[(i32, i64, i64)], train: &[(i32, i64, i64)]) -> Vec<(i32, i64)> {
    test.iter()
        .map(|&(id, a, b)| {
            // Training spans that start before this one ends; those ending before it starts
            // do not overlap.
            let end = train.partition_point(|s| s.1 <= b);
            let overlap: i64 = train[..end]
                .iter()
                .map(|&(_, c, d)| (b.min(d) - a.max(c)).max(0))
                .sum();
            (id, overlap)
        })
        .collect()
}

impl Stage for SplitOverlap {
    fn kind(&self) -> &'static str {
        "split-overlap"
    }
    fn version(&self) -> u32 {
        1
    }
    fn doc(&self) -> &'static str {
        "Checks that no test sequence of one segmentation overlaps in time a training sequence of another of the same session (for a model tested on another IMU's test split)."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::boolean("fail", "fail the node where any test sequence overlaps")
                .default_value(ParamValue::Bool(true)),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![
            InputSpec {
                name: "test",
                arity: Arity::One,
                doc: "the segmentation whose `test` split is checked",
            },
            InputSpec {
                name: "train",
                arity: Arity::One,
                doc: "the segmentation whose `train` split the model learnt from",
            },
        ]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![OutputSpec {
            name: "overlaps",
            format: "parquet",
            doc: "sequence (of the test split), overlap_ns with the training split's sequences",
        }]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let test = spans(ctx.single_input("test")?.path("test")?)?;
        let train = spans(ctx.single_input("train")?.path("train")?)?;
        let found = overlaps(&test, &train);
        let overlapping: Vec<&(i32, i64)> = found.iter().filter(|(_, o)| *o > 0).collect();
        ctx.metric("test_sequences", test.len() as f64);
        ctx.metric("train_sequences", train.len() as f64);
        ctx.metric("overlapping", overlapping.len() as f64);
        ctx.metric(
            "overlap_s",
            overlapping.iter().map(|(_, o)| *o as f64 * 1e-9).sum(),
        );
        if let (true, Some((id, ns))) = (ctx.boolean("fail")?, overlapping.first()) {
            return Err(StageError::bad_input(format!(
                "{} test sequence(s) overlap training sequences in time, the first (sequence {id}) by {:.3} s",
                overlapping.len(),
                *ns as f64 * 1e-9
            )));
        }
        let table = RecordBatch::try_new(
            Arc::new(Schema::new(vec![
                Field::new("sequence", DataType::Int32, false),
                Field::new("overlap_ns", DataType::Int64, false),
            ])),
            vec![
                Arc::new(Int32Array::from(
                    found.iter().map(|f| f.0).collect::<Vec<_>>(),
                )) as ArrayRef,
                Arc::new(Int64Array::from(
                    found.iter().map(|f| f.1).collect::<Vec<_>>(),
                )),
            ],
        )
        .map_err(StagesError::from)?;
        let path = ctx.create_output("overlaps");
        write_table(&path, &table)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlaps_are_measured_against_every_training_span() {
        let train = [(0, 0, 10), (1, 20, 30), (2, 40, 50)];
        let test = [(7, 10, 20), (8, 25, 45), (9, 60, 70), (10, 5, 8)];
        assert_eq!(
            overlaps(&test, &train),
            [(7, 0), (8, 10), (9, 0), (10, 3)],
            "touching ends do not overlap; a span across two counts both"
        );
    }
}
