//! Tables in and out: Arrow IPC (cache entries, `.arrow` exports), Parquet and CSV;
//! splitting by subject and concatenating.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Cursor;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{Array, BooleanArray, RecordBatch, RecordBatchReader, StringArray};
use arrow_schema::{ArrowError, DataType, Schema, SchemaRef};

use crate::hash::KeyHasher;
use crate::op::PARTITION_COLUMN;

/// Serialises a table as an Arrow IPC file in memory.
pub fn ipc_bytes(batch: &RecordBatch) -> Result<Vec<u8>, ArrowError> {
    let mut buf = Vec::new();
    {
        let mut w = arrow_ipc::writer::FileWriter::try_new(&mut buf, batch.schema_ref())?;
        w.write(batch)?;
        w.finish()?;
    }
    Ok(buf)
}

/// Reads an Arrow IPC file from memory into one table.
pub fn read_ipc_bytes(bytes: &[u8]) -> Result<RecordBatch, ArrowError> {
    let r = arrow_ipc::reader::FileReader::try_new(Cursor::new(bytes), None)?;
    let schema = r.schema();
    let batches: Vec<RecordBatch> = r.collect::<Result<_, _>>()?;
    concat(&schema, &batches)
}

/// Reads an Arrow IPC stream (what `exec` plugins write) into one table.
pub fn read_ipc_stream(bytes: &[u8]) -> Result<RecordBatch, ArrowError> {
    let r = arrow_ipc::reader::StreamReader::try_new(Cursor::new(bytes), None)?;
    let schema = r.schema();
    let batches: Vec<RecordBatch> = r.collect::<Result<_, _>>()?;
    concat(&schema, &batches)
}

/// Writes a table as an Arrow IPC stream.
pub fn write_ipc_stream(batch: &RecordBatch, out: &mut impl std::io::Write) -> Result<(), ArrowError> {
    let mut w = arrow_ipc::writer::StreamWriter::try_new(out, batch.schema_ref())?;
    w.write(batch)?;
    w.finish()
}

/// Concatenates batches of one schema (an empty list gives an empty table).
pub fn concat(schema: &SchemaRef, batches: &[RecordBatch]) -> Result<RecordBatch, ArrowError> {
    if batches.len() == 1 {
        return Ok(batches[0].clone());
    }
    arrow_select::concat::concat_batches(schema, batches)
}

/// The table format of a path, from its extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// Apache Parquet.
    Parquet,
    /// Arrow IPC file.
    Arrow,
    /// Comma-separated values with a header line.
    Csv,
}

impl Format {
    /// From a file extension.
    pub fn of(path: &Path) -> Option<Format> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("parquet") => Some(Format::Parquet),
            Some("arrow") | Some("ipc") | Some("feather") => Some(Format::Arrow),
            Some("csv") => Some(Format::Csv),
            _ => None,
        }
    }
}

/// Writes a table to a file in the format its extension names, atomically (temporary
/// file then rename). Parquet files hold plain columns readable by pyarrow and polars.
pub fn write_table(path: &Path, batch: &RecordBatch) -> Result<(), String> {
    let fmt = Format::of(path)
        .ok_or_else(|| format!("{}: unknown table format (use .parquet, .arrow or .csv)", path.display()))?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    let tmp = path.with_extension(format!(
        "{}.tmp{}",
        path.extension().and_then(|e| e.to_str()).unwrap_or(""),
        std::process::id()
    ));
    let res = (|| -> Result<(), String> {
        let f = File::create(&tmp).map_err(|e| format!("{}: {e}", tmp.display()))?;
        match fmt {
            Format::Parquet => {
                let props = parquet::file::properties::WriterProperties::builder()
                    .set_compression(parquet::basic::Compression::SNAPPY)
                    .build();
                let mut w = parquet::arrow::ArrowWriter::try_new(f, batch.schema(), Some(props))
                    .map_err(|e| format!("{}: {e}", path.display()))?;
                w.write(batch).map_err(|e| format!("{}: {e}", path.display()))?;
                let f = w.into_inner().map_err(|e| format!("{}: {e}", path.display()))?;
                f.sync_all().map_err(|e| format!("{}: {e}", path.display()))?;
            }
            Format::Arrow => {
                let mut w = arrow_ipc::writer::FileWriter::try_new(f, batch.schema_ref())
                    .map_err(|e| format!("{}: {e}", path.display()))?;
                w.write(batch).map_err(|e| format!("{}: {e}", path.display()))?;
                w.finish().map_err(|e| format!("{}: {e}", path.display()))?;
            }
            Format::Csv => {
                for f in batch.schema().fields() {
                    if matches!(
                        f.data_type(),
                        DataType::List(_)
                            | DataType::LargeList(_)
                            | DataType::FixedSizeList(_, _)
                            | DataType::Struct(_)
                            | DataType::Binary
                            | DataType::LargeBinary
                    ) {
                        return Err(format!(
                            "{}: column `{}` ({}) cannot be written to CSV; export to .parquet or .arrow instead",
                            path.display(),
                            f.name(),
                            f.data_type()
                        ));
                    }
                }
                let mut w = arrow_csv::WriterBuilder::new().with_header(true).build(f);
                w.write(batch).map_err(|e| format!("{}: {e}", path.display()))?;
            }
        }
        Ok(())
    })();
    match res {
        Ok(()) => std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display())),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// Reads a whole table from a Parquet, Arrow IPC or CSV file. CSV columns are typed by
/// `schema` when given (so a declared kind reads exactly), or inferred otherwise.
pub fn read_table(path: &Path, schema: Option<SchemaRef>) -> Result<RecordBatch, String> {
    let fmt = Format::of(path)
        .ok_or_else(|| format!("{}: unknown table format (use .parquet, .arrow or .csv)", path.display()))?;
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let f = File::open(path).map_err(|e| err(&e))?;
    match fmt {
        Format::Parquet => {
            let r = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
                .map_err(|e| err(&e))?
                .build()
                .map_err(|e| err(&e))?;
            let schema = r.schema();
            let batches: Vec<RecordBatch> = r.collect::<Result<_, _>>().map_err(|e| err(&e))?;
            concat(&schema, &batches).map_err(|e| err(&e))
        }
        Format::Arrow => {
            let bytes = std::fs::read(path).map_err(|e| err(&e))?;
            read_ipc_bytes(&bytes).or_else(|_| read_ipc_stream(&bytes)).map_err(|e| err(&e))
        }
        Format::Csv => {
            let schema = match schema {
                Some(s) => s,
                None => {
                    let fmt = arrow_csv::reader::Format::default().with_header(true);
                    let (s, _) =
                        fmt.infer_schema(File::open(path).map_err(|e| err(&e))?, Some(1000)).map_err(|e| err(&e))?;
                    Arc::new(s)
                }
            };
            let r = arrow_csv::ReaderBuilder::new(schema.clone()).with_header(true).build(f).map_err(|e| err(&e))?;
            let batches: Vec<RecordBatch> = r.collect::<Result<_, _>>().map_err(|e| {
                // arrow-csv reports the line of a malformed value.
                err(&e)
            })?;
            concat(&schema, &batches).map_err(|e| err(&e))
        }
    }
}

/// The `subject` column, if the table has one of type Utf8.
pub fn subject_column(batch: &RecordBatch) -> Option<&StringArray> {
    batch.column_by_name(PARTITION_COLUMN).and_then(|c| c.as_any().downcast_ref::<StringArray>())
}

/// Distinct subjects of a table, sorted.
pub fn subjects(batch: &RecordBatch) -> Option<Vec<String>> {
    let col = subject_column(batch)?;
    let mut s: Vec<String> = (0..col.len()).filter(|&i| col.is_valid(i)).map(|i| col.value(i).to_string()).collect();
    s.sort();
    s.dedup();
    Some(s)
}

/// The rows of one subject.
pub fn filter_subject(batch: &RecordBatch, subject: &str) -> Result<RecordBatch, ArrowError> {
    let col = subject_column(batch).ok_or_else(|| ArrowError::SchemaError("no subject column".into()))?;
    let mask: BooleanArray = (0..col.len()).map(|i| Some(col.is_valid(i) && col.value(i) == subject)).collect();
    arrow_select::filter::filter_record_batch(batch, &mask)
}

/// A digest of each subject's rows (for tables with a `subject` column).
pub fn partition_digests(batch: &RecordBatch) -> Result<Option<BTreeMap<String, String>>, ArrowError> {
    let Some(subs) = subjects(batch) else {
        return Ok(None);
    };
    let mut out = BTreeMap::new();
    for s in subs {
        let part = filter_subject(batch, &s)?;
        let bytes = ipc_bytes(&part)?;
        let mut h = KeyHasher::new("partition-content");
        h.str(&s);
        h.bytes(&bytes);
        out.insert(s, h.finish_hex());
    }
    Ok(Some(out))
}

/// An empty table with a schema.
pub fn empty(schema: &Schema) -> RecordBatch {
    RecordBatch::new_empty(Arc::new(schema.clone()))
}
