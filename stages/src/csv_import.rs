//! `csv-import`: a CSV file with a header becomes a typed Parquet table and an import report.

use std::path::Path;
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{ArrayRef, Float64Array, Int64Array, StringArray};
use arrow_schema::{DataType, Field, Schema};
use serde::Serialize;
use xslider_pipeline::{
    Arity, InputSpec, OutputSpec, ParamSpec, ParamType, ParamValue, Stage, StageContext, StageError,
};

use crate::table::write_table;
use crate::StagesError;

pub struct CsvImport;

/// A column's values as parsed so far; it widens Int -> Float -> Text as cells demand.
enum ColumnValues {
    Int(Vec<Option<i64>>),
    Float(Vec<Option<f64>>),
    Text(Vec<Option<String>>),
}

impl ColumnValues {
    fn push(&mut self, cell: &str) {
        let cell = cell.trim();
        if cell.is_empty() {
            match self {
                ColumnValues::Int(v) => v.push(None),
                ColumnValues::Float(v) => v.push(None),
                ColumnValues::Text(v) => v.push(None),
            }
            return;
        }
        loop {
            match self {
                ColumnValues::Int(v) => match cell.parse::<i64>() {
                    Ok(x) => return v.push(Some(x)),
                    Err(_) => {
                        *self = ColumnValues::Float(v.iter().map(|x| x.map(|x| x as f64)).collect())
                    }
                },
                ColumnValues::Float(v) => match cell.parse::<f64>() {
                    Ok(x) => return v.push(Some(x)),
                    Err(_) => {
                        *self =
                            ColumnValues::Text(v.iter().map(|x| x.map(|x| x.to_string())).collect())
                    }
                },
                ColumnValues::Text(v) => return v.push(Some(cell.to_owned())),
            }
        }
    }

    /// Empty cells, and cells that read as a float but not a finite one.
    fn nulls_and_non_finite(&self) -> (u64, u64) {
        let (nulls, non_finite) = match self {
            ColumnValues::Int(v) => (v.iter().filter(|x| x.is_none()).count(), 0),
            ColumnValues::Float(v) => (
                v.iter().filter(|x| x.is_none()).count(),
                v.iter()
                    .filter(|x| x.is_some_and(|x| !x.is_finite()))
                    .count(),
            ),
            ColumnValues::Text(v) => (v.iter().filter(|x| x.is_none()).count(), 0),
        };
        (nulls as u64, non_finite as u64)
    }

    fn into_array(self) -> (DataType, ArrayRef) {
        match self {
            ColumnValues::Int(v) => (DataType::Int64, Arc::new(Int64Array::from(v))),
            ColumnValues::Float(v) => (DataType::Float64, Arc::new(Float64Array::from(v))),
            ColumnValues::Text(v) => (DataType::Utf8, Arc::new(StringArray::from(v))),
        }
    }
}

#[derive(Serialize)]
struct ColumnReport {
    name: String,
    source_name: String,
    data_type: String,
    nulls: u64,
    non_finite: u64,
}

#[derive(Serialize)]
struct ImportReport {
    file: String,
    rows: u64,
    columns: Vec<ColumnReport>,
    null_cells: u64,
    non_finite_cells: u64,
    renamed_columns: Vec<(String, String)>,
}

pub fn import_csv(
    path: &Path,
    delimiter: u8,
    wanted: &[String],
) -> Result<(RecordBatch, serde_json::Value), StagesError> {
    let bad_file = |message: String| StagesError::BadFile {
        path: path.to_path_buf(),
        message,
    };
    let mut reader = csv::ReaderBuilder::new()
        .delimiter(delimiter)
        .flexible(true)
        .from_path(path)
        .map_err(|e| StagesError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::other(e.to_string()),
        })?;
    let header = reader
        .headers()
        .map_err(|e| bad_file(format!("cannot read the header: {e}")))?
        .clone();
    if header.is_empty() {
        return Err(bad_file("the file is empty: expected a header line".into()));
    }
    let (names, renamed) = column_names(&header).map_err(bad_file)?;
    let selected = select_columns(&names, wanted).map_err(bad_file)?;
    let (columns, rows) = read_columns(&mut reader, path, names.len(), &selected)?;
    let mut fields = Vec::new();
    let mut arrays = Vec::new();
    let mut reports = Vec::new();
    for (column, &i) in columns.into_iter().zip(&selected) {
        let (nulls, non_finite) = column.nulls_and_non_finite();
        let (data_type, array) = column.into_array();
        reports.push(ColumnReport {
            name: names[i].clone(),
            source_name: header[i].to_owned(),
            data_type: data_type.to_string(),
            nulls,
            non_finite,
        });
        fields.push(Field::new(&names[i], data_type, true));
        arrays.push(array);
    }
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), arrays)?;
    let report = ImportReport {
        file: crate::table::file_name(path),
        rows,
        null_cells: reports.iter().map(|r| r.nulls).sum(),
        non_finite_cells: reports.iter().map(|r| r.non_finite).sum(),
        columns: reports,
        renamed_columns: renamed,
    };
    Ok((
        batch,
        serde_json::to_value(report).expect("reports serialise"),
    ))
}

/// A column renamed: its name in the file and the name it is given.
type Rename = (String, String);

/// The header's names, trimmed, an unnamed column named by its place (with the renames made),
/// or why they cannot name the columns.
fn column_names(header: &csv::StringRecord) -> Result<(Vec<String>, Vec<Rename>), String> {
    let mut renamed = Vec::new();
    let names: Vec<String> = header
        .iter()
        .enumerate()
        .map(|(i, name)| {
            let name = name.trim();
            if name.is_empty() {
                // pandas writes its index as an unnamed first column.
                let new = format!("column_{i}");
                renamed.push((name.to_owned(), new.clone()));
                new
            } else {
                name.to_owned()
            }
        })
        .collect();
    for (i, name) in names.iter().enumerate() {
        if names[..i].contains(name) {
            return Err(format!("column `{name}` appears twice in the header"));
        }
    }
    Ok((names, renamed))
}

/// The indices of the wanted columns in the header (all of them if none is named).
fn select_columns(names: &[String], wanted: &[String]) -> Result<Vec<usize>, String> {
    if wanted.is_empty() {
        return Ok((0..names.len()).collect());
    }
    wanted
        .iter()
        .map(|w| {
            names
                .iter()
                .position(|n| n == w)
                .ok_or_else(|| format!("no column `{w}` (the header has: {})", names.join(", ")))
        })
        .collect()
}

/// The selected columns' values and the number of rows, every record checked to have the
/// header's number of fields.
fn read_columns(
    reader: &mut csv::Reader<std::fs::File>,
    path: &Path,
    fields: usize,
    selected: &[usize],
) -> Result<(Vec<ColumnValues>, u64), StagesError> {
    let mut columns: Vec<ColumnValues> = selected
        .iter()
        .map(|_| ColumnValues::Int(Vec::new()))
        .collect();
    let mut rows = 0u64;
    let mut record = csv::StringRecord::new();
    loop {
        match reader.read_record(&mut record) {
            Ok(false) => break,
            Ok(true) => {}
            Err(e) => {
                let line = e.position().map(|p| p.line()).unwrap_or(rows + 2);
                return Err(StagesError::BadRecord {
                    path: path.to_path_buf(),
                    line,
                    message: e.to_string(),
                });
            }
        }
        if record.len() != fields {
            let line = record.position().map(|p| p.line()).unwrap_or(rows + 2);
            return Err(StagesError::BadRecord {
                path: path.to_path_buf(),
                line,
                message: format!(
                    "expected {fields} fields as in the header, found {}",
                    record.len()
                ),
            });
        }
        for (column, &i) in columns.iter_mut().zip(selected) {
            column.push(&record[i]);
        }
        rows += 1;
    }
    Ok((columns, rows))
}

impl Stage for CsvImport {
    fn kind(&self) -> &'static str {
        "csv-import"
    }
    fn version(&self) -> u32 {
        2
    }
    fn doc(&self) -> &'static str {
        "Reads a CSV file with a header into a typed Parquet table (int64, float64 or text per column, empty cells as nulls) and reports nulls and non-finite values per column."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::list(
                "columns",
                ParamType::Str,
                "columns to keep, in this order; empty keeps all",
            )
            .default_value(ParamValue::List(Vec::new())),
            ParamSpec::string("delimiter", "the field separator, one ASCII character")
                .default_str(","),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "source",
            arity: Arity::One,
            doc: "the CSV file (a data source)",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![
            OutputSpec {
                name: "table",
                format: "parquet",
                doc: "the imported table",
            },
            OutputSpec {
                name: "report",
                format: "json",
                doc: "rows, per-column types, nulls and non-finite counts",
            },
        ]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let path = ctx
            .single_input("source")?
            .path(xslider_pipeline::DATA_ARTIFACT)?
            .to_path_buf();
        let delimiter = match ctx.string("delimiter")?.as_bytes() {
            [d] if d.is_ascii() => *d,
            other => {
                return Err(StageError::bad_input(format!(
                    "parameter `delimiter` must be one ASCII character, found {:?}",
                    String::from_utf8_lossy(other)
                )))
            }
        };
        let (batch, report) = import_csv(&path, delimiter, &ctx.strings("columns")?)?;
        tracing::info!(
            rows = batch.num_rows(),
            columns = batch.num_columns(),
            "imported {}",
            path.display()
        );
        ctx.metric("rows", batch.num_rows() as f64);
        ctx.metric("null_cells", report["null_cells"].as_f64().unwrap_or(0.0));
        ctx.metric(
            "non_finite_cells",
            report["non_finite_cells"].as_f64().unwrap_or(0.0),
        );
        let table = ctx.create_output("table");
        write_table(&table, &batch)?;
        let report_path = ctx.create_output("report");
        std::fs::write(
            &report_path,
            serde_json::to_vec_pretty(&report).expect("reports serialise"),
        )
        .map_err(|source| StagesError::Io {
            path: report_path.clone(),
            source,
        })?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float64Type, Int64Type};

    fn import(
        text: &str,
        wanted: &[&str],
    ) -> Result<(RecordBatch, serde_json::Value), StagesError> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("imu.csv");
        std::fs::write(&path, text).unwrap();
        let wanted: Vec<String> = wanted.iter().map(|w| w.to_string()).collect();
        import_csv(&path, b',', &wanted)
    }

    fn integers(batch: &RecordBatch, column: usize) -> Vec<i64> {
        batch
            .column(column)
            .as_primitive::<Int64Type>()
            .values()
            .to_vec()
    }

    fn names(batch: &RecordBatch) -> Vec<String> {
        batch
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().clone())
            .collect()
    }

    #[test]
    fn columns_widen_from_integers_to_floats_to_text_and_their_gaps_are_counted() {
        let (batch, report) =
            import(",t,x,label\n0,1,2,a\n1,2,inf,\n2,3,,b\n3,4.5,0.25,7\n", &[]).unwrap();
        // pandas' unnamed index column is named by its place.
        assert_eq!(
            report["renamed_columns"],
            serde_json::json!([["", "column_0"]])
        );
        let schema = batch.schema();
        let types: Vec<_> = schema
            .fields()
            .iter()
            .map(|f| (f.name().as_str(), f.data_type().clone()))
            .collect();
        assert_eq!(
            types,
            [
                ("column_0", DataType::Int64),
                ("t", DataType::Float64),
                ("x", DataType::Float64),
                ("label", DataType::Utf8),
            ]
        );
        assert_eq!(integers(&batch, 0), [0, 1, 2, 3]);
        let times = batch.column(1).as_primitive::<Float64Type>().values();
        assert_eq!(times.to_vec(), [1.0, 2.0, 3.0, 4.5]);
        let labels: Vec<Option<&str>> = batch.column(3).as_string::<i32>().iter().collect();
        assert_eq!(labels, [Some("a"), None, Some("b"), Some("7")]);
        assert_eq!(report["rows"], 4);
        assert_eq!(report["null_cells"], 2);
        assert_eq!(report["non_finite_cells"], 1);
        assert_eq!(report["columns"][2]["nulls"], 1);
        assert_eq!(report["columns"][2]["non_finite"], 1);
    }

    #[test]
    fn the_wanted_columns_come_in_the_order_asked() {
        let (batch, _) = import("t,x,y\n1,2,3\n", &["y", "t"]).unwrap();
        assert_eq!(names(&batch), ["y", "t"]);
        assert_eq!(integers(&batch, 0), [3]);
        assert_eq!(integers(&batch, 1), [1]);
    }

    #[test]
    fn a_header_that_cannot_name_the_columns_is_an_error_saying_why() {
        let twice = import("t, x,x\n1,2,3\n", &[]).unwrap_err().to_string();
        assert!(
            twice.contains("column `x` appears twice in the header"),
            "{twice}"
        );
        let missing = import("t,x\n1,2\n", &["y"]).unwrap_err().to_string();
        assert!(
            missing.contains("no column `y` (the header has: t, x)"),
            "{missing}"
        );
        let empty = import("", &[]).unwrap_err().to_string();
        assert!(empty.contains("expected a header line"), "{empty}");
    }

    #[test]
    fn a_record_of_the_wrong_width_names_its_line() {
        match import("t,x\n1,2\n3\n", &[]).unwrap_err() {
            StagesError::BadRecord { line, message, .. } => {
                assert_eq!(line, 3);
                assert_eq!(message, "expected 2 fields as in the header, found 1");
            }
            other => panic!("expected a bad record, got {other}"),
        }
    }
}
