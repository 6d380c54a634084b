//! Small table utilities: a deterministic synthetic feature table, per-subject scaling
//! and concatenation. They need no face maths and serve to build, test and benchmark
//! graphs.

use std::sync::Arc;

use arrow_array::builder::{Float64Builder, ListBuilder, StringBuilder, UInt32Builder};
use arrow_array::cast::AsArray;
use arrow_array::types::Float64Type;
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use faceflow_engine::op::ANY_KIND;
use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Partition, PortDecl, RunCtx};

/// Builds a `features` table from rows of (subject, frame, values).
pub fn features_table(rows: &[(String, u32, Vec<f64>)]) -> RecordBatch {
    let mut s = StringBuilder::new();
    let mut f = UInt32Builder::new();
    let mut v =
        ListBuilder::new(Float64Builder::new()).with_field(Arc::new(Field::new("item", DataType::Float64, false)));
    for (subj, frame, vals) in rows {
        s.append_value(subj);
        f.append_value(*frame);
        v.values().append_slice(vals);
        v.append(true);
    }
    let cols: Vec<ArrayRef> = vec![Arc::new(s.finish()), Arc::new(f.finish()), Arc::new(v.finish())];
    let schema = Schema::new(vec![
        Field::new("subject", DataType::Utf8, false),
        Field::new("frame", DataType::UInt32, false),
        Field::new("values", cols[2].data_type().clone(), false),
    ]);
    RecordBatch::try_new(Arc::new(schema), cols).expect("columns match the schema")
}

/// Reads a `features` table into rows.
pub fn features_rows(batch: &RecordBatch) -> Result<Vec<(String, u32, Vec<f64>)>, OpError> {
    let subj = batch
        .column_by_name("subject")
        .and_then(|c| c.as_string_opt::<i32>())
        .ok_or_else(|| OpError::new("table has no Utf8 column `subject`"))?;
    let frame = batch
        .column_by_name("frame")
        .and_then(|c| c.as_primitive_opt::<arrow_array::types::UInt32Type>())
        .ok_or_else(|| OpError::new("table has no UInt32 column `frame`"))?;
    let values = batch.column_by_name("values").ok_or_else(|| OpError::new("table has no column `values`"))?;
    let mut out = Vec::with_capacity(batch.num_rows());
    for i in 0..batch.num_rows() {
        let v: ArrayRef = match values.data_type() {
            DataType::List(_) => values.as_list::<i32>().value(i),
            DataType::LargeList(_) => values.as_list::<i64>().value(i),
            DataType::FixedSizeList(_, _) => values.as_fixed_size_list().value(i),
            t => return Err(OpError::new(format!("column `values` has type {t}, expected a list of Float64"))),
        };
        let v = v.as_primitive_opt::<Float64Type>().ok_or_else(|| OpError::new("column `values` must hold Float64"))?;
        out.push((subj.value(i).to_string(), frame.value(i), v.values().to_vec()));
    }
    Ok(out)
}

/// A tiny deterministic generator (SplitMix64), so outputs depend on the seed only.
pub fn splitmix(state: &mut u64) -> f64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// See [`Op::doc`].
pub struct Synthetic;

impl Op for Synthetic {
    fn name(&self) -> &'static str {
        "table.synthetic"
    }
    fn doc(&self) -> &'static str {
        "Generates a deterministic `features` table: for each subject, `frames` rows of `dims` values uniform in \
         [-1, 1) drawn from SplitMix64 seeded by `seed` and the subject's position in the list. For building, testing \
         and benchmarking graphs."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::new(
                "subjects",
                ParamTy::List(Box::new(ParamTy::Str)),
                toml::Value::Array(vec!["s1".into()]),
                "subject names",
            ),
            ParamDecl::new("frames", ParamTy::Int { min: Some(1), max: Some(1_000_000) }, 10, "rows per subject"),
            ParamDecl::new("dims", ParamTy::Int { min: Some(1), max: Some(1_000_000) }, 4, "values per row"),
            ParamDecl::new("seed", ParamTy::Int { min: Some(0), max: None }, 0, "random seed"),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("features", "features", "the generated table")]
    }
    fn run(&self, ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        let subjects: Vec<String> = ctx.params.parse_one("subjects")?;
        let frames = ctx.params.usize("frames")?;
        let dims = ctx.params.usize("dims")?;
        let seed = ctx.params.i64("seed")? as u64;
        let mut rows = Vec::with_capacity(subjects.len() * frames);
        for (si, s) in subjects.iter().enumerate() {
            let mut st = seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ (si as u64 + 1);
            for f in 0..frames {
                let v: Vec<f64> = (0..dims).map(|_| 2.0 * splitmix(&mut st) - 1.0).collect();
                rows.push((s.clone(), f as u32, v));
            }
        }
        Ok(Outputs::from([("features".to_string(), features_table(&rows))]))
    }
}

/// See [`Op::doc`].
pub struct Scale;

impl Op for Scale {
    fn name(&self) -> &'static str {
        "table.scale"
    }
    fn doc(&self) -> &'static str {
        "Multiplies every value of a `features` table by `factor` and adds `offset`, once per subject (a per-subject op: \
         each subject is cached on its own)."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::new("factor", ParamTy::Float { min: None, max: None }, 1.0, "multiplier"),
            ParamDecl::new("offset", ParamTy::Float { min: None, max: None }, 0.0, "added after scaling"),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("features", "features", "input vectors")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("features", "features", "scaled vectors")]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let a = ctx.params.f64("factor")?;
        let b = ctx.params.f64("offset")?;
        let mut rows = features_rows(inputs.get("features")?)?;
        for r in &mut rows {
            for v in &mut r.2 {
                *v = a * *v + b;
            }
        }
        Ok(Outputs::from([("features".to_string(), features_table(&rows))]))
    }
}

/// See [`Op::doc`].
pub struct Concat;

impl Op for Concat {
    fn name(&self) -> &'static str {
        "table.concat"
    }
    fn doc(&self) -> &'static str {
        "Concatenates two tables with the same schema (rows of `a`, then rows of `b`). A cross-subject op."
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("a", ANY_KIND, "first table"), PortDecl::new("b", ANY_KIND, "second table")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("table", ANY_KIND, "rows of a then b")]
    }
    fn run(&self, _ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let a = inputs.get("a")?;
        let b = inputs.get("b")?;
        if a.schema().fields() != b.schema().fields() {
            return Err(OpError::new(format!(
                "inputs `a` and `b` have different schemas: {:?} vs {:?}",
                a.schema().fields().iter().map(|f| f.name()).collect::<Vec<_>>(),
                b.schema().fields().iter().map(|f| f.name()).collect::<Vec<_>>()
            )));
        }
        let t = arrow_select::concat::concat_batches(&a.schema(), [a, b])?;
        Ok(Outputs::from([("table".to_string(), t)]))
    }
}
