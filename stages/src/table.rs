//! Small helpers over Arrow tables shared by the stages.

use std::path::Path;
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{Array, ArrayRef, Float32Array, Float64Array};
use arrow_buffer::{NullBuffer, ScalarBuffer};
use arrow_schema::{DataType, Schema};
use arrow_select::concat::concat_batches;

use crate::StagesError;

pub fn read_table(path: &Path) -> Result<RecordBatch, StagesError> {
    let (schema, batches) = xslider_store::table::read_parquet(path)?;
    one_batch(schema, batches)
}

/// The batches as one, without copying where there is only one (what the store's reader gives
/// for a file of one row group).
fn one_batch(
    schema: Arc<Schema>,
    mut batches: Vec<RecordBatch>,
) -> Result<RecordBatch, StagesError> {
    if batches.len() == 1 {
        return Ok(batches.pop().expect("one batch").with_schema(schema)?);
    }
    Ok(concat_batches(&schema, &batches)?)
}

/// Only the named columns of a table (see `xslider_store::table::read_parquet_columns`).
pub fn read_table_columns(path: &Path, columns: &[&str]) -> Result<RecordBatch, StagesError> {
    let (schema, batches) = xslider_store::table::read_parquet_columns(path, columns)?;
    one_batch(schema, batches)
}

/// The names of a table's columns, from its footer.
pub fn table_columns(path: &Path) -> Result<Vec<String>, StagesError> {
    let schema = xslider_store::table::read_parquet_schema(path)?;
    Ok(schema.fields().iter().map(|f| f.name().clone()).collect())
}

pub fn write_table(path: &Path, batch: &RecordBatch) -> Result<(), StagesError> {
    xslider_store::table::write_parquet(path, batch.schema(), std::slice::from_ref(batch))?;
    Ok(())
}

/// A numeric column as f64 (integers are widened), nulls as NaN.
pub fn numeric_column(batch: &RecordBatch, name: &str) -> Result<Vec<f64>, StagesError> {
    let column = batch
        .column_by_name(name)
        .ok_or_else(|| StagesError::BadColumn {
            column: name.to_owned(),
            message: format!(
                "no such column (the table has: {})",
                batch
                    .schema()
                    .fields()
                    .iter()
                    .map(|f| f.name().as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        })?;
    // Float64 and float32, what the stages write, are copied (widened) in one pass, nulls as
    // NaN: the streams and the synced table hold nulls, and these are the data path's reads.
    if let Some(values) = column.as_any().downcast_ref::<Float64Array>() {
        return Ok(match values.null_count() {
            0 => values.values().to_vec(),
            _ => values.iter().map(|v| v.unwrap_or(f64::NAN)).collect(),
        });
    }
    if let Some(values) = column.as_any().downcast_ref::<Float32Array>() {
        return Ok(match values.null_count() {
            0 => values.values().iter().map(|&v| v as f64).collect(),
            _ => values
                .iter()
                .map(|v| v.map_or(f64::NAN, f64::from))
                .collect(),
        });
    }
    let values =
        xslider_store::table::column_f64(column).ok_or_else(|| StagesError::BadColumn {
            column: name.to_owned(),
            message: format!("holds {}, not numbers", column.data_type()),
        })?;
    Ok(values.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect())
}

pub fn is_numeric(data_type: &DataType) -> bool {
    matches!(
        data_type,
        DataType::Float64
            | DataType::Float32
            | DataType::Int64
            | DataType::Int32
            | DataType::UInt64
            | DataType::UInt32
    )
}

pub fn with_column(
    batch: &RecordBatch,
    name: &str,
    values: Vec<Option<f64>>,
) -> Result<RecordBatch, StagesError> {
    let mut fields: Vec<_> = batch
        .schema()
        .fields()
        .iter()
        .map(|f| f.as_ref().clone())
        .collect();
    fields.push(arrow_schema::Field::new(name, DataType::Float64, true));
    let mut columns: Vec<ArrayRef> = batch.columns().to_vec();
    columns.push(Arc::new(Float64Array::from(values)));
    Ok(RecordBatch::try_new(
        Arc::new(Schema::new(fields)),
        columns,
    )?)
}

/// A typed column, or an error naming it: what a stage reading its own artifacts expects.
fn typed_column<'a, A: Array + 'static>(
    batch: &'a RecordBatch,
    name: &str,
    type_name: &str,
) -> Result<&'a A, StagesError> {
    let column = batch
        .column_by_name(name)
        .ok_or_else(|| StagesError::BadColumn {
            column: name.into(),
            message: "missing".into(),
        })?;
    column
        .as_any()
        .downcast_ref::<A>()
        .ok_or_else(|| StagesError::BadColumn {
            column: name.into(),
            message: format!("not {type_name}"),
        })
}

pub fn int64_column(batch: &RecordBatch, name: &str) -> Result<Vec<i64>, StagesError> {
    Ok(
        typed_column::<arrow_array::Int64Array>(batch, name, "int64")?
            .values()
            .to_vec(),
    )
}

pub fn int32_column(batch: &RecordBatch, name: &str) -> Result<Vec<i32>, StagesError> {
    Ok(
        typed_column::<arrow_array::Int32Array>(batch, name, "int32")?
            .values()
            .to_vec(),
    )
}

pub fn bool_column(batch: &RecordBatch, name: &str) -> Result<Vec<bool>, StagesError> {
    let values = typed_column::<arrow_array::BooleanArray>(batch, name, "boolean")?;
    Ok((0..values.len()).map(|i| values.value(i)).collect())
}

/// A float64 column with non-finite values stored as nulls, which is how every stage writes
/// "no value here".
pub fn nullable_f64(values: Vec<f64>) -> ArrayRef {
    float64_nulls_where(values, |v| !v.is_finite())
}

/// A float32 column of the values rounded to nearest, non-finite values stored as nulls.
pub fn nullable_f32(values: &[f64]) -> ArrayRef {
    let single: Vec<f32> = values.iter().map(|&v| v as f32).collect();
    let validity = values
        .iter()
        .any(|v| !v.is_finite())
        .then(|| NullBuffer::from_iter(values.iter().map(|v| v.is_finite())));
    Arc::new(Float32Array::new(ScalarBuffer::from(single), validity))
}

/// A float64 column with NaN stored as null (the streams' "no value").
pub fn nan_as_null(values: Vec<f64>) -> ArrayRef {
    float64_nulls_where(values, f64::is_nan)
}

/// The values become the column's buffer as they are (the slots of nulls are not read), and a
/// column without nulls gets no validity buffer: the same Parquet bytes as building it value by
/// value, without the copy.
fn float64_nulls_where(values: Vec<f64>, is_null: impl Fn(f64) -> bool) -> ArrayRef {
    if !values.iter().any(|v| is_null(*v)) {
        return Arc::new(Float64Array::from(values));
    }
    let validity = NullBuffer::from_iter(values.iter().map(|v| !is_null(*v)));
    Arc::new(Float64Array::new(
        ScalarBuffer::from(values),
        Some(validity),
    ))
}

/// A file's name without its directory: what artifacts record of their sources, since the same
/// bytes must not differ by where a store or a checkout lives.
pub fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow_array::Int32Array;
    use arrow_schema::Field;

    #[test]
    fn numeric_columns_read_nulls_as_nan_whatever_their_type() {
        let schema = Schema::new(vec![
            Field::new("f64", DataType::Float64, true),
            Field::new("f32", DataType::Float32, true),
            Field::new("i32", DataType::Int32, true),
        ]);
        let batch = RecordBatch::try_new(
            Arc::new(schema),
            vec![
                Arc::new(Float64Array::from(vec![Some(0.1), None, Some(-2.5)])),
                Arc::new(Float32Array::from(vec![None, Some(0.1f32), Some(3.0)])),
                Arc::new(Int32Array::from(vec![Some(7), Some(-1), None])),
            ],
        )
        .unwrap();
        let bits = |name: &str| -> Vec<u64> {
            numeric_column(&batch, name)
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        let expected = |values: [f64; 3]| values.map(f64::to_bits).to_vec();
        assert_eq!(bits("f64"), expected([0.1, f64::NAN, -2.5]));
        assert_eq!(bits("f32"), expected([f64::NAN, f64::from(0.1f32), 3.0]));
        assert_eq!(bits("i32"), expected([7.0, -1.0, f64::NAN]));
    }
}
