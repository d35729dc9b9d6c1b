//! Parquet, the format of every tabular artifact, so that users open them from Python as they are.

use std::fs;
use std::path::Path;
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Decimal128Type, Float16Type, Float32Type, Float64Type, Int16Type, Int32Type, Int64Type,
    Int8Type, UInt16Type, UInt32Type, UInt64Type, UInt8Type,
};
use arrow_array::{Array, RecordBatch, RecordBatchReader};
use arrow_schema::{DataType, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::{ArrowWriter, ProjectionMask};
use parquet::basic::{Compression, Encoding};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;

use crate::writeback::WritebackFile;
use crate::StoreError;

fn parquet_error(path: &Path) -> impl Fn(String) -> StoreError + '_ {
    move |message| StoreError::Parquet {
        path: path.to_path_buf(),
        message,
    }
}

/// Writes batches to one Parquet file. The writer settings follow from the schema and the first
/// batch alone, so that the same batches always give the same bytes, which is what lets an
/// unchanged output leave downstream cached.
pub fn write_parquet(
    path: &Path,
    schema: Arc<Schema>,
    batches: &[RecordBatch],
) -> Result<u64, StoreError> {
    let mut sink = ParquetSink::create(path, schema)?;
    for batch in batches {
        sink.write(batch)?;
    }
    sink.finish()
}

/// A Parquet file written piece by piece with [`write_parquet`]'s settings, so that a long table
/// need not be held whole. The values are those of one batch; page boundaries may differ from
/// writing it whole, so a stage that switches to pieces bumps its version.
pub struct ParquetSink {
    path: std::path::PathBuf,
    schema: Arc<Schema>,
    /// Open from the first batch on, whose values choose each float column's codec.
    writer: Option<ArrowWriter<WritebackFile>>,
    rows: u64,
}

/// Values of a float column's first batch that judge its codec.
const CODEC_SAMPLE: usize = 1 << 16;

impl ParquetSink {
    pub fn create(path: &Path, schema: Arc<Schema>) -> Result<ParquetSink, StoreError> {
        Ok(ParquetSink {
            path: path.to_path_buf(),
            schema,
            writer: None,
            rows: 0,
        })
    }

    /// The file and its writer, with the settings `first` (the first batch, if any) chooses.
    fn open(&self, first: Option<&RecordBatch>) -> Result<ArrowWriter<WritebackFile>, StoreError> {
        let file = fs::File::create(&self.path).map_err(StoreError::io("creating", &self.path))?;
        // Snappy without dictionaries or float statistics. Every table is an artifact that the
        // next stage reads back at once, so the codec is chosen for speed: Snappy writes and
        // reads these tables in half zstd 1's CPU time for 12-47% more bytes (docs/benchmarks.md).
        // Sensor floats are high-cardinality, so dictionary pages only cost time, and their
        // minima and maxima (a sixth of a write) serve no reader; integers keep statistics per
        // column chunk, so that a reader can skip row groups by time.
        let mut properties = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_dictionary_enabled(false)
            .set_statistics_enabled(EnabledStatistics::None)
            .set_created_by("xslider".to_owned());
        for (i, field) in self.schema.fields().iter().enumerate() {
            let column = ColumnPath::from(field.name().as_str());
            match field.data_type() {
                // Integers (time stamps on a grid or a clock, indices, counters) as deltas: a
                // third of a raw stream's bytes are its two clocks, which deltas shrink to little.
                DataType::Int32 | DataType::Int64 => {
                    properties = properties
                        .set_column_encoding(column.clone(), Encoding::DELTA_BINARY_PACKED)
                        .set_column_statistics_enabled(column, EnabledStatistics::Chunk);
                }
                // Interpolated and derived floats (positions, labels, resampled channels) fill
                // their bits and Snappy spends a pass on them for a few percent; quantised
                // readings (a raw stream's) shrink several times. The first batch tells which.
                DataType::Float32 | DataType::Float64 => {
                    if let Some(values) = first.and_then(|b| float_bytes(b.column(i).as_ref())) {
                        if !snappy_saves_an_eighth(values) {
                            properties = properties
                                .set_column_compression(column, Compression::UNCOMPRESSED);
                        }
                    }
                }
                _ => {}
            }
        }
        ArrowWriter::try_new(
            WritebackFile::new(file),
            self.schema.clone(),
            Some(properties.build()),
        )
        .map_err(|e| parquet_error(&self.path)(e.to_string()))
    }

    pub fn write(&mut self, batch: &RecordBatch) -> Result<(), StoreError> {
        if self.writer.is_none() {
            // An empty batch writes nothing and would judge every float column on no values.
            if batch.num_rows() == 0 {
                return Ok(());
            }
            self.writer = Some(self.open(Some(batch))?);
        }
        let writer = self.writer.as_mut().expect("opened above");
        writer
            .write(batch)
            .map_err(|e| parquet_error(&self.path)(e.to_string()))?;
        self.rows += batch.num_rows() as u64;
        Ok(())
    }

    /// Writes the footer, closes the file and returns its number of rows. The file is not yet
    /// durable: its writeback has started, and the fsync is the store's, when it commits the
    /// file. Syncing here too would wait for the disk twice per table, each fsync's cache
    /// flush behind whatever else is being written, before the stage may go on to its next
    /// output.
    pub fn finish(mut self) -> Result<u64, StoreError> {
        let writer = match self.writer.take() {
            Some(writer) => writer,
            None => self.open(None)?,
        };
        // Closing the writeback file starts the writeback of its tail.
        writer
            .into_inner()
            .map_err(|e| parquet_error(&self.path)(e.to_string()))?
            .into_inner();
        Ok(self.rows)
    }
}

/// The bytes of the first [`CODEC_SAMPLE`] values of a float column (nulls' slots included:
/// their values are not stored, but a column of them is rare and cheap either way).
fn float_bytes(column: &dyn Array) -> Option<&[u8]> {
    let (bytes, width) = match column.data_type() {
        DataType::Float32 => (column.as_primitive::<Float32Type>().values().inner(), 4),
        DataType::Float64 => (column.as_primitive::<Float64Type>().values().inner(), 8),
        _ => return None,
    };
    let bytes = bytes.as_slice();
    Some(&bytes[..bytes.len().min(CODEC_SAMPLE * width)])
}

/// Whether Snappy stores `values` in at most seven eighths of their bytes.
fn snappy_saves_an_eighth(values: &[u8]) -> bool {
    match snap::raw::Encoder::new().compress_vec(values) {
        Ok(packed) => packed.len() * 8 <= values.len() * 7,
        Err(_) => true,
    }
}

/// Reads a whole Parquet file.
pub fn read_parquet(path: &Path) -> Result<(Arc<Schema>, Vec<RecordBatch>), StoreError> {
    read(path, None)
}

/// The schema of a Parquet file, read from its footer alone.
pub fn read_parquet_schema(path: &Path) -> Result<Arc<Schema>, StoreError> {
    let file = fs::File::open(path).map_err(StoreError::io("opening", path))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| parquet_error(path)(e.to_string()))?;
    Ok(builder.schema().clone())
}

/// Reads only the named top-level columns of a Parquet file (in the file's column order):
/// stages that need a few channels of a wide table skip decoding the rest.
pub fn read_parquet_columns(
    path: &Path,
    columns: &[&str],
) -> Result<(Arc<Schema>, Vec<RecordBatch>), StoreError> {
    read(path, Some(columns))
}

fn read(
    path: &Path,
    columns: Option<&[&str]>,
) -> Result<(Arc<Schema>, Vec<RecordBatch>), StoreError> {
    let err = parquet_error(path);
    let file = fs::File::open(path).map_err(StoreError::io("opening", path))?;
    let mut builder =
        ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| err(e.to_string()))?;
    if let Some(columns) = columns {
        let fields = builder.schema().fields();
        let mut roots = Vec::with_capacity(columns.len());
        for name in columns {
            roots.push(
                fields
                    .iter()
                    .position(|f| f.name() == name)
                    .ok_or_else(|| err(format!("no column `{name}`")))?,
            );
        }
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        builder = builder.with_projection(mask);
    }
    // The file's schema metadata (what a writer says about the whole table) survives a
    // projection; the reader's own schema would drop it.
    let metadata = builder.schema().metadata().clone();
    // One batch for the whole file: the stages want whole columns, and concatenating batches
    // would copy them once more.
    let rows = builder.metadata().file_metadata().num_rows().max(1) as usize;
    let reader = builder
        .with_batch_size(rows)
        .build()
        .map_err(|e| err(e.to_string()))?;
    let schema = Arc::new(reader.schema().as_ref().clone().with_metadata(metadata));
    let batches = reader
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| err(e.to_string()))?;
    Ok((schema, batches))
}

/// A column's values as f64, or `None` where its type holds no numbers. Integers, float16/32
/// and decimals are widened, booleans are 1 and 0, and text is read as Rust reads a decimal
/// (the CSV import's own test of a number, so a text column is one where some cell is not);
/// nulls, and text that is no number, are `None`.
pub fn column_f64(column: &dyn Array) -> Option<Vec<Option<f64>>> {
    macro_rules! widened {
        ($type:ty) => {
            column
                .as_primitive::<$type>()
                .iter()
                .map(|v| v.map(|x| x as f64))
                .collect()
        };
    }
    fn text<'a>(cells: impl Iterator<Item = Option<&'a str>>) -> Vec<Option<f64>> {
        cells
            .map(|cell| cell.and_then(|c| c.trim().parse::<f64>().ok()))
            .collect()
    }
    Some(match column.data_type() {
        DataType::Float64 => column.as_primitive::<Float64Type>().iter().collect(),
        DataType::Float32 => widened!(Float32Type),
        DataType::Float16 => column
            .as_primitive::<Float16Type>()
            .iter()
            .map(|v| v.map(|x| x.to_f64()))
            .collect(),
        DataType::Int8 => widened!(Int8Type),
        DataType::Int16 => widened!(Int16Type),
        DataType::Int32 => widened!(Int32Type),
        DataType::Int64 => widened!(Int64Type),
        DataType::UInt8 => widened!(UInt8Type),
        DataType::UInt16 => widened!(UInt16Type),
        DataType::UInt32 => widened!(UInt32Type),
        DataType::UInt64 => widened!(UInt64Type),
        DataType::Decimal128(_, scale) => {
            let unit = 10f64.powi(i32::from(*scale));
            column
                .as_primitive::<Decimal128Type>()
                .iter()
                .map(|v| v.map(|x| x as f64 / unit))
                .collect()
        }
        DataType::Boolean => column
            .as_boolean()
            .iter()
            .map(|v| v.map(|b| if b { 1.0 } else { 0.0 }))
            .collect(),
        DataType::Utf8 => text(column.as_string::<i32>().iter()),
        DataType::LargeUtf8 => text(column.as_string::<i64>().iter()),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow_array::{
        BooleanArray, Date32Array, Decimal128Array, Float32Array, Int64Array, StringArray,
        UInt8Array,
    };

    #[test]
    fn a_column_reads_as_numbers_with_its_nulls() {
        let ints = Int64Array::from(vec![Some(-3), None, Some(1 << 40)]);
        assert_eq!(
            column_f64(&ints),
            Some(vec![Some(-3.0), None, Some((1u64 << 40) as f64)])
        );
        let floats = Float32Array::from(vec![Some(0.1f32), None]);
        assert_eq!(column_f64(&floats), Some(vec![Some(0.1f32 as f64), None]));
        assert_eq!(
            column_f64(&UInt8Array::from(vec![255u8])),
            Some(vec![Some(255.0)])
        );
        let decimals = Decimal128Array::from(vec![Some(12345i128), None])
            .with_precision_and_scale(10, 2)
            .unwrap();
        assert_eq!(column_f64(&decimals), Some(vec![Some(123.45), None]));
        let flags = BooleanArray::from(vec![Some(true), Some(false), None]);
        assert_eq!(column_f64(&flags), Some(vec![Some(1.0), Some(0.0), None]));
    }

    #[test]
    fn text_is_a_number_only_where_rust_reads_one() {
        let cells = StringArray::from(vec![
            Some(" 2.5 "),
            Some("1e-3"),
            Some("n/a"),
            None,
            Some(""),
        ]);
        assert_eq!(
            column_f64(&cells),
            Some(vec![Some(2.5), Some(1e-3), None, None, None])
        );
    }

    /// Each float column's codec is judged on its first batch: Snappy where it saves an
    /// eighth of the bytes (quantised readings), none where it does not (a smooth signal's
    /// full-precision values); integers are always delta-encoded and Snappy-compressed.
    #[test]
    fn a_float_column_is_compressed_only_where_snappy_saves_an_eighth() {
        use parquet::file::reader::{FileReader, SerializedFileReader};

        let schema = Arc::new(Schema::new(vec![
            arrow_schema::Field::new("t_ns", DataType::Int64, false),
            arrow_schema::Field::new("smooth", DataType::Float64, false),
            arrow_schema::Field::new("quantised", DataType::Float32, false),
            arrow_schema::Field::new("empty", DataType::Float32, true),
        ]));
        let n = 20_000;
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(Int64Array::from_iter_values((0..n).map(|i| i * 5_000_000))),
                Arc::new(arrow_array::Float64Array::from_iter_values(
                    (0..n).map(|i| (i as f64 * 0.013).sin() * 3.7),
                )),
                Arc::new(arrow_array::Float32Array::from_iter_values(
                    (0..n).map(|i| ((i % 9) as f32 - 4.0) * 0.01),
                )),
                Arc::new(arrow_array::Float32Array::from(vec![
                    None::<f32>;
                    n as usize
                ])),
            ],
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("table.parquet");
        // An empty first piece does not choose the codecs: the first rows do.
        write_parquet(
            &path,
            schema.clone(),
            &[
                batch.slice(0, 0),
                batch.slice(0, 15_000),
                batch.slice(15_000, 5_000),
            ],
        )
        .unwrap();
        let file = SerializedFileReader::new(fs::File::open(&path).unwrap()).unwrap();
        let codecs: Vec<Compression> = (0..file.metadata().num_row_groups())
            .flat_map(|g| {
                let group = file.metadata().row_group(g);
                (0..4)
                    .map(|c| group.column(c).compression())
                    .collect::<Vec<_>>()
            })
            .collect();
        assert_eq!(
            codecs,
            [
                Compression::SNAPPY,
                Compression::UNCOMPRESSED,
                Compression::SNAPPY,
                Compression::SNAPPY
            ]
        );
        let (_, batches) = read_parquet(&path).unwrap();
        let times: Vec<i64> = batches
            .iter()
            .flat_map(|b| b.column(0).as_primitive::<Int64Type>().values().to_vec())
            .collect();
        assert_eq!(
            times,
            batch
                .column(0)
                .as_primitive::<Int64Type>()
                .values()
                .to_vec()
        );
        for c in 1..4 {
            let read: Vec<Option<f64>> = batches
                .iter()
                .flat_map(|b| column_f64(b.column(c)).unwrap())
                .collect();
            assert_eq!(read, column_f64(batch.column(c)).unwrap(), "column {c}");
        }
        // No batch at all: the file is still written, with the default codec.
        let empty = dir.path().join("empty.parquet");
        assert_eq!(write_parquet(&empty, schema.clone(), &[]).unwrap(), 0);
        assert_eq!(read_parquet_schema(&empty).unwrap(), schema);
    }

    #[test]
    fn a_table_reads_back_as_written_with_time_statistics_and_no_float_ones() {
        use parquet::file::reader::{FileReader, SerializedFileReader};
        use parquet::file::statistics::Statistics;

        let schema = Arc::new(Schema::new(vec![
            arrow_schema::Field::new("t_ns", DataType::Int64, false),
            arrow_schema::Field::new("acc_x", DataType::Float64, true),
        ]));
        let times: Vec<i64> = (0..10_000)
            .map(|i| 1_622_880_000_000_000_000 + i * 14_285_714)
            .collect();
        let values: Vec<Option<f64>> = (0..10_000)
            .map(|i| (i % 7 != 3).then(|| (i as f64 * 0.37).sin()))
            .collect();
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(Int64Array::from(times.clone())),
                Arc::new(arrow_array::Float64Array::from(values.clone())),
            ],
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("table.parquet");
        let halves = [batch.slice(0, 4_000), batch.slice(4_000, 6_000)];
        assert_eq!(
            write_parquet(&path, schema.clone(), &halves).unwrap(),
            10_000
        );

        let (read_schema, batches) = read_parquet(&path).unwrap();
        assert_eq!(read_schema, schema);
        let read_times: Vec<i64> = batches
            .iter()
            .flat_map(|b| b.column(0).as_primitive::<Int64Type>().values().to_vec())
            .collect();
        let read_values: Vec<Option<f64>> = batches
            .iter()
            .flat_map(|b| column_f64(b.column(1)).unwrap())
            .collect();
        assert_eq!(read_times, times);
        assert_eq!(read_values, values);

        let file = SerializedFileReader::new(fs::File::open(&path).unwrap()).unwrap();
        let group = file.metadata().row_group(0);
        let (time, acc) = (group.column(0), group.column(1));
        assert_eq!(time.compression(), Compression::SNAPPY);
        match time.statistics() {
            Some(Statistics::Int64(range)) => {
                assert_eq!(range.min_opt(), times.first());
                assert_eq!(range.max_opt(), times.last());
            }
            other => panic!("t_ns has no range: {other:?}"),
        }
        assert!(acc.statistics().is_none_or(|s| s.min_bytes_opt().is_none()));
        let second = write_parquet(&dir.path().join("again.parquet"), schema, &halves).unwrap();
        assert_eq!(second, 10_000);
        assert_eq!(
            fs::read(&path).unwrap(),
            fs::read(dir.path().join("again.parquet")).unwrap(),
            "the same table gives the same bytes"
        );
    }

    #[test]
    fn a_column_of_no_numbers_is_none() {
        assert_eq!(column_f64(&Date32Array::from(vec![1, 2])), None);
    }
}
