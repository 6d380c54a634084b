//! `load.table`: a Parquet, Arrow IPC or CSV file checked against a declared kind.

use std::sync::Arc;

use arrow_array::{Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use faceflow_engine::op::ANY_KIND;
use faceflow_engine::table::read_table;
use faceflow_engine::{
    ColType, Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, PathRole, PortDecl, PortKind, RunCtx,
};

/// See [`Op::doc`].
pub struct LoadTable;

impl LoadTable {
    fn kind(name: &str) -> Option<PortKind> {
        crate::kinds::all().into_iter().find(|k| k.name == name)
    }
}

const KINDS: &[&str] = &[ANY_KIND, "points", "mesh", "faces", "features", "embedding"];

impl Op for LoadTable {
    fn name(&self) -> &'static str {
        "load.table"
    }
    fn doc(&self) -> &'static str {
        "Reads a table from a Parquet (.parquet), Arrow IPC (.arrow) or CSV (.csv) file and checks it against a declared \
         kind: required columns present with their types, no null keys, no NaN or infinite values in floating-point \
         columns, at least one row. CSV files are read with the kind's column types (lists cannot be stored in CSV). \
         The output port `table` carries the declared kind."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::required(
                "path",
                ParamTy::Path(PathRole::InputFile),
                "the file to read, relative to the graph file",
            ),
            ParamDecl::new(
                "kind",
                ParamTy::Choice(KINDS.to_vec()),
                ANY_KIND,
                "the port kind the table must satisfy (`table` accepts any table)",
            ),
            ParamDecl::new(
                "allow_empty",
                ParamTy::Bool,
                false,
                "accept a table with no rows (off by default: an empty input is almost always a mistake)",
            ),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("table", ANY_KIND, "the table, as read")]
    }
    fn ports(&self, params: &faceflow_engine::Params) -> Result<(Vec<PortDecl>, Vec<PortDecl>), String> {
        let kind = params.str("kind").map_err(|e| e.to_string())?;
        Ok((Vec::new(), vec![PortDecl::new("table", kind, "the table, as read")]))
    }
    fn run(&self, ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        let path = ctx.params.path("path")?;
        let batch =
            load_checked(&path, ctx.params.str("kind")?, ctx.params.bool("allow_empty")?).map_err(OpError::new)?;
        let mut out = Outputs::new();
        out.insert("table".into(), batch);
        Ok(out)
    }
}

/// What `load.table` does: reads a table file and checks it against the kind named
/// `kind_name` (`table`: any); every error names the file.
pub fn load_checked(path: &std::path::Path, kind_name: &str, allow_empty: bool) -> Result<RecordBatch, String> {
    let kind = LoadTable::kind(kind_name);
    let csv_schema = kind.as_ref().and_then(|k| csv_schema(path, k));
    let batch = read_table(path, csv_schema)?;
    let shown = path.display();
    if batch.num_rows() == 0 && !allow_empty {
        return Err(format!("{shown}: the table has no rows (set allow_empty = true to accept it)"));
    }
    if let Some(k) = &kind {
        k.check(batch.schema_ref()).map_err(|e| format!("{shown}: not a `{kind_name}` table: {e}"))?;
    }
    check_values(&batch).map_err(|e| format!("{shown}: {e}"))?;
    Ok(batch)
}

/// For CSV files: the kind's columns with their types, other columns inferred as Float64.
fn csv_schema(path: &std::path::Path, kind: &PortKind) -> Option<Arc<Schema>> {
    if path.extension().and_then(|e| e.to_str()) != Some("csv") {
        return None;
    }
    let header = std::fs::read_to_string(path).ok()?.lines().next()?.to_string();
    let fields: Vec<Field> = header
        .split(',')
        .map(|name| {
            let name = name.trim().trim_matches('"');
            let ty = kind
                .columns
                .iter()
                .find(|c| c.name == name)
                .and_then(|c| match &c.ty {
                    ColType::Exact(t) => Some(t.clone()),
                    _ => None,
                })
                .unwrap_or(match name {
                    "subject" => DataType::Utf8,
                    _ => DataType::Float64,
                });
            Field::new(name, ty, true)
        })
        .collect();
    Some(Arc::new(Schema::new(fields)))
}

/// No nulls in key columns, no NaN or infinity in float columns; errors name the column and row.
pub fn check_values(batch: &RecordBatch) -> Result<(), String> {
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float32Type, Float64Type};
    for (f, c) in batch.schema().fields().iter().zip(batch.columns()) {
        if matches!(f.name().as_str(), "subject" | "frame" | "vertex") && c.null_count() > 0 {
            let row = (0..c.len()).find(|&i| c.is_null(i)).unwrap_or(0);
            return Err(format!("column `{}` is empty at row {row} (key columns may not be null)", f.name()));
        }
        let bad = match c.data_type() {
            DataType::Float64 => c.as_primitive::<Float64Type>().iter().position(|v| v.is_some_and(|x| !x.is_finite())),
            DataType::Float32 => c.as_primitive::<Float32Type>().iter().position(|v| v.is_some_and(|x| !x.is_finite())),
            DataType::List(_) | DataType::FixedSizeList(_, _) | DataType::LargeList(_) => {
                let values = match c.data_type() {
                    DataType::List(_) => c.as_list::<i32>().values().clone(),
                    DataType::LargeList(_) => c.as_list::<i64>().values().clone(),
                    _ => c.as_fixed_size_list().values().clone(),
                };
                if values.data_type() == &DataType::Float64 {
                    let v = values.as_primitive::<Float64Type>();
                    v.iter().position(|x| x.is_some_and(|x| !x.is_finite())).map(|i| row_of(c, i))
                } else {
                    None
                }
            }
            _ => None,
        };
        if let Some(row) = bad {
            return Err(format!("column `{}` holds a NaN or infinite value at row {row}", f.name()));
        }
    }
    Ok(())
}

fn row_of(list: &dyn Array, value_index: usize) -> usize {
    use arrow_array::cast::AsArray;
    match list.data_type() {
        DataType::List(_) => {
            let offs = list.as_list::<i32>().value_offsets();
            offs.partition_point(|&o| (o as usize) <= value_index).saturating_sub(1)
        }
        DataType::FixedSizeList(_, n) => value_index / (*n as usize).max(1),
        DataType::LargeList(_) => {
            let offs = list.as_list::<i64>().value_offsets();
            offs.partition_point(|&o| (o as usize) <= value_index).saturating_sub(1)
        }
        _ => value_index,
    }
}
