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

/// The environment variable that sets [`input_memory_limit`], in bytes (a `k`, `M` or
/// `G` suffix multiplies by 1024, 1024^2, 1024^3).
pub const MEMORY_LIMIT_VAR: &str = "FACEFLOW_MAX_INPUT_BYTES";

/// The most memory one input file (a table, or a whole capture folder) may need to be
/// loaded: `FACEFLOW_MAX_INPUT_BYTES` if set, otherwise half of the machine's memory.
/// Loaders estimate the need from file sizes and headers before allocating anything and
/// refuse larger inputs with an error instead of running out of memory.
pub fn input_memory_limit() -> u64 {
    if let Some(v) = std::env::var(MEMORY_LIMIT_VAR).ok().and_then(|v| parse_bytes(&v)) {
        return v;
    }
    let total_kib = std::fs::read_to_string("/proc/meminfo").ok().and_then(|t| {
        t.lines().find(|l| l.starts_with("MemTotal:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
    });
    match total_kib {
        Some(k) => k.saturating_mul(1024) / 2,
        None => u64::MAX,
    }
}

fn parse_bytes(v: &str) -> Option<u64> {
    let v = v.trim();
    let (num, mul) = match v.char_indices().last()? {
        (i, 'k' | 'K') => (&v[..i], 1u64 << 10),
        (i, 'm' | 'M') => (&v[..i], 1 << 20),
        (i, 'g' | 'G') => (&v[..i], 1 << 30),
        _ => (v, 1),
    };
    num.trim().parse::<u64>().ok()?.checked_mul(mul)
}

/// The error of an input that needs more memory than [`input_memory_limit`] allows.
pub fn too_large(path: &Path, what: &str, need: u64, limit: u64) -> String {
    format!(
        "{}: {what} needs about {} of memory to load, more than the limit of {} \
         (set {MEMORY_LIMIT_VAR} to raise it, or split the input)",
        path.display(),
        human_bytes(need),
        human_bytes(limit)
    )
}

/// A byte count for people: `512 B`, `3.2 KiB`, `1.5 GiB`.
pub fn human_bytes(n: u64) -> String {
    const UNITS: [&str; 5] = ["KiB", "MiB", "GiB", "TiB", "PiB"];
    if n < 1024 {
        return format!("{n} B");
    }
    let mut x = n as f64 / 1024.0;
    let mut u = 0;
    while x >= 1024.0 && u + 1 < UNITS.len() {
        x /= 1024.0;
        u += 1;
    }
    format!("{x:.1} {}", UNITS[u])
}

/// Reads a whole table from a Parquet, Arrow IPC or CSV file. CSV columns are typed by
/// `schema` when given (so a declared kind reads exactly), or inferred otherwise.
/// A table whose estimated size in memory (from the file size, or for Parquet from the
/// uncompressed sizes in its footer) exceeds [`input_memory_limit`] is refused before
/// it is read.
pub fn read_table(path: &Path, schema: Option<SchemaRef>) -> Result<RecordBatch, String> {
    // The Parquet, IPC and CSV readers panic on some malformed files (found by
    // tests/fuzz.rs: e.g. a Parquet column chunk with a negative offset); such a file
    // is reported as damaged, naming it, instead of as a bug in the op.
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read_table_unguarded(path, schema))).unwrap_or_else(|p| {
        let why = p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default();
        Err(format!("{}: the file is damaged or not a valid table file (the reader failed: {why})", path.display()))
    })
}

fn read_table_unguarded(path: &Path, schema: Option<SchemaRef>) -> Result<RecordBatch, String> {
    let fmt = Format::of(path)
        .ok_or_else(|| format!("{}: unknown table format (use .parquet, .arrow or .csv)", path.display()))?;
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let f = File::open(path).map_err(|e| err(&e))?;
    let size = f.metadata().map_err(|e| err(&e))?.len();
    let limit = input_memory_limit();
    // Arrow and CSV: the bytes read plus the decoded columns.
    if fmt != Format::Parquet && size.saturating_mul(2) > limit {
        return Err(too_large(path, "the table", size.saturating_mul(2), limit));
    }
    match fmt {
        Format::Parquet => {
            let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| err(&e))?;
            let need = b
                .metadata()
                .row_groups()
                .iter()
                .map(|rg| u64::try_from(rg.total_byte_size()).unwrap_or(u64::MAX))
                .fold(size, u64::saturating_add);
            if need > limit {
                return Err(too_large(path, "the table", need, limit));
            }
            let r = b.build().map_err(|e| err(&e))?;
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
    // Rows come in long runs of one subject: look each run up once, copy each name once.
    let mut seen = std::collections::BTreeSet::new();
    let mut last = None;
    for v in col.iter().flatten() {
        if last != Some(v) {
            seen.insert(v);
            last = Some(v);
        }
    }
    Some(seen.into_iter().map(str::to_string).collect())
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subjects_are_the_sorted_distinct_names() {
        let names = ["s2", "s2", "s10", "a", "s2", "", "a", "s10", "s10"];
        let mut col: Vec<Option<&str>> = names.iter().map(|s| Some(*s)).collect();
        col.insert(3, None);
        let b = RecordBatch::try_from_iter([(PARTITION_COLUMN, Arc::new(StringArray::from(col)) as _)]).unwrap();
        let mut want: Vec<String> = names.iter().map(|s| s.to_string()).collect();
        want.sort();
        want.dedup();
        assert_eq!(subjects(&b), Some(want));
        let none = RecordBatch::try_from_iter([("other", Arc::new(StringArray::from(vec!["x"])) as _)]).unwrap();
        assert_eq!(subjects(&none), None);
    }
}
