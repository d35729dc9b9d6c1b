//! Artifact tables, read whole, for the items that read artifacts rather than metrics (CDFs
//! and trajectories): columns as numbers or values, rows filtered by column values, and errors
//! that name the node, output and file.

use std::collections::BTreeMap;
use std::path::PathBuf;

use arrow_array::RecordBatch;
use arrow_array::{Array, Float32Array, Float64Array, Int32Array, Int64Array, StringArray};
use arrow_schema::DataType;
use xslider_store::registry::NodeOutput;
use xslider_store::ArtifactStore;

use crate::model::compare_values;
use crate::ReportError;

/// One artifact table, read whole, with what to name in an error.
pub(crate) struct ArtifactTable {
    node: String,
    output: String,
    path: PathBuf,
    batch: RecordBatch,
}

impl ArtifactTable {
    pub(crate) fn read(
        store: &ArtifactStore,
        output: &NodeOutput,
    ) -> Result<ArtifactTable, ReportError> {
        let path = store.object_path(&output.hash);
        let (schema, batches) = xslider_store::table::read_parquet(&path)?;
        let batch = arrow_select::concat::concat_batches(&schema, &batches).map_err(|e| {
            ReportError::Artifact {
                node: output.node_id.clone(),
                output: output.output.clone(),
                path: path.clone(),
                message: e.to_string(),
            }
        })?;
        Ok(ArtifactTable {
            node: output.node_id.clone(),
            output: output.output.clone(),
            path,
            batch,
        })
    }

    pub(crate) fn error(&self, message: String) -> ReportError {
        ReportError::Artifact {
            node: self.node.clone(),
            output: self.output.clone(),
            path: self.path.clone(),
            message,
        }
    }

    pub(crate) fn column(&self, name: &str) -> Result<&dyn Array, ReportError> {
        self.batch
            .column_by_name(name)
            .map(|c| c.as_ref())
            .ok_or_else(|| {
                let columns: Vec<String> = self
                    .batch
                    .schema()
                    .fields()
                    .iter()
                    .map(|f| f.name().clone())
                    .collect();
                self.error(format!(
                    "no column `{name}` (its columns: {})",
                    columns.join(", ")
                ))
            })
    }

    /// A numeric column as numbers, None where null.
    pub(crate) fn numbers(&self, name: &str) -> Result<Vec<Option<f64>>, ReportError> {
        let column = self.column(name)?;
        let any = column.as_any();
        let values: Vec<Option<f64>> = match column.data_type() {
            DataType::Float64 => any
                .downcast_ref::<Float64Array>()
                .map(|a| a.iter().collect())
                .unwrap_or_default(),
            DataType::Float32 => any
                .downcast_ref::<Float32Array>()
                .map(|a| a.iter().map(|v| v.map(f64::from)).collect())
                .unwrap_or_default(),
            DataType::Int64 => any
                .downcast_ref::<Int64Array>()
                .map(|a| a.iter().map(|v| v.map(|x| x as f64)).collect())
                .unwrap_or_default(),
            DataType::Int32 => any
                .downcast_ref::<Int32Array>()
                .map(|a| a.iter().map(|v| v.map(f64::from)).collect())
                .unwrap_or_default(),
            other => return Err(self.error(format!("column `{name}` holds {other}, not numbers"))),
        };
        Ok(values)
    }

    /// A column as JSON values (numbers or texts), for filters and splits.
    pub(crate) fn values(&self, name: &str) -> Result<Vec<serde_json::Value>, ReportError> {
        let column = self.column(name)?;
        if let Some(texts) = column.as_any().downcast_ref::<StringArray>() {
            return Ok(texts
                .iter()
                .map(|t| t.map(serde_json::Value::from).unwrap_or_default())
                .collect());
        }
        let integral = matches!(column.data_type(), DataType::Int32 | DataType::Int64);
        Ok(self
            .numbers(name)?
            .into_iter()
            .map(|v| match v {
                Some(x) if integral => serde_json::Value::from(x as i64),
                Some(x) => serde_json::Value::from(x),
                None => serde_json::Value::Null,
            })
            .collect())
    }

    /// Which rows hold every filter's value.
    pub(crate) fn filtered_rows(
        &self,
        filter: &BTreeMap<String, serde_json::Value>,
    ) -> Result<Vec<bool>, ReportError> {
        let mut keep = vec![true; self.batch.num_rows()];
        for (column, wanted) in filter {
            for (k, value) in self.values(column)?.iter().enumerate() {
                keep[k] &= compare_values(value, wanted).is_eq();
            }
        }
        Ok(keep)
    }
}
