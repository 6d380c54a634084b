//! Arrow adapters shared by the ops: building and reading mesh, faces and small
//! per-frame tables. Kernels never see these types.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow_array::builder::{Float32Builder, Float64Builder, ListBuilder, StringBuilder, UInt32Builder};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, UInt32Type};
use arrow_array::{Array, ArrayRef, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use faceflow_engine::OpError;

/// A column by name, with an error naming the port and the columns present.
pub fn column<'a>(batch: &'a RecordBatch, port: &str, name: &str) -> Result<&'a ArrayRef, OpError> {
    batch.column_by_name(name).ok_or_else(|| {
        let have: Vec<String> = batch.schema().fields().iter().map(|f| f.name().clone()).collect();
        OpError::new(format!("input `{port}` has no column `{name}` (columns: {})", have.join(", ")))
    })
}

/// A Float32, Float64 or integer column as f64 values.
pub fn f64_column(batch: &RecordBatch, port: &str, name: &str) -> Result<Vec<f64>, OpError> {
    let c = column(batch, port, name)?;
    let v: Vec<f64> = match c.data_type() {
        DataType::Float64 => c.as_primitive::<Float64Type>().values().to_vec(),
        DataType::Float32 => c.as_primitive::<Float32Type>().values().iter().map(|&x| x as f64).collect(),
        DataType::UInt32 => c.as_primitive::<UInt32Type>().values().iter().map(|&x| x as f64).collect(),
        DataType::UInt16 => {
            c.as_primitive::<arrow_array::types::UInt16Type>().values().iter().map(|&x| x as f64).collect()
        }
        DataType::UInt8 => {
            c.as_primitive::<arrow_array::types::UInt8Type>().values().iter().map(|&x| x as f64).collect()
        }
        t => return Err(OpError::new(format!("column `{name}` of input `{port}` has type {t}, expected a number"))),
    };
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(OpError::new(format!("column `{name}` of input `{port}` is NaN or infinite at row {i}")));
    }
    Ok(v)
}

/// A UInt32 column.
pub fn u32_column(batch: &RecordBatch, port: &str, name: &str) -> Result<Vec<u32>, OpError> {
    let c = column(batch, port, name)?;
    c.as_primitive_opt::<UInt32Type>().map(|a| a.values().to_vec()).ok_or_else(|| {
        OpError::new(format!("column `{name}` of input `{port}` has type {}, expected UInt32", c.data_type()))
    })
}

/// A Utf8 column.
pub fn str_column(batch: &RecordBatch, port: &str, name: &str) -> Result<Vec<String>, OpError> {
    let c = column(batch, port, name)?;
    let a = c.as_string_opt::<i32>().ok_or_else(|| {
        OpError::new(format!("column `{name}` of input `{port}` has type {}, expected Utf8", c.data_type()))
    })?;
    Ok((0..a.len()).map(|i| a.value(i).to_string()).collect())
}

fn schema(fields: Vec<Field>) -> Arc<Schema> {
    Arc::new(Schema::new(fields))
}

/// A table from named columns (all non-null).
pub fn table(cols: Vec<(&str, ArrayRef)>) -> RecordBatch {
    table_nullable(cols, &[])
}

/// A table from named columns, those named in `nullable` declared nullable (whether or
/// not this table has nulls in them, so that every table of the port has one schema).
pub fn table_nullable(cols: Vec<(&str, ArrayRef)>, nullable: &[&str]) -> RecordBatch {
    let fields = cols.iter().map(|(n, a)| Field::new(*n, a.data_type().clone(), nullable.contains(n))).collect();
    RecordBatch::try_new(schema(fields), cols.into_iter().map(|c| c.1).collect()).expect("columns agree")
}

/// One frame of one subject's mesh.
pub struct MeshFrame<'a> {
    /// Subject.
    pub subject: &'a str,
    /// Frame number.
    pub frame: u32,
    /// Vertex positions.
    pub vertices: &'a [[f64; 3]],
}

/// A `mesh` table: one row per vertex per frame.
pub fn mesh_table(frames: &[MeshFrame<'_>]) -> RecordBatch {
    let n: usize = frames.iter().map(|f| f.vertices.len()).sum();
    let mut s = StringBuilder::with_capacity(n, n * 4);
    let mut fr = UInt32Builder::with_capacity(n);
    let mut vx = UInt32Builder::with_capacity(n);
    let (mut x, mut y, mut z) =
        (Float32Builder::with_capacity(n), Float32Builder::with_capacity(n), Float32Builder::with_capacity(n));
    for f in frames {
        for (i, p) in f.vertices.iter().enumerate() {
            s.append_value(f.subject);
            fr.append_value(f.frame);
            vx.append_value(i as u32);
            x.append_value(p[0] as f32);
            y.append_value(p[1] as f32);
            z.append_value(p[2] as f32);
        }
    }
    table(vec![
        ("subject", Arc::new(s.finish())),
        ("frame", Arc::new(fr.finish())),
        ("vertex", Arc::new(vx.finish())),
        ("x", Arc::new(x.finish())),
        ("y", Arc::new(y.finish())),
        ("z", Arc::new(z.finish())),
    ])
}

/// A `faces` table.
pub fn faces_table(tris: &[[u32; 3]]) -> RecordBatch {
    let col =
        |k: usize| -> ArrayRef { Arc::new(arrow_array::UInt32Array::from_iter_values(tris.iter().map(|t| t[k]))) };
    table(vec![("a", col(0)), ("b", col(1)), ("c", col(2))])
}

/// Reads a `faces` table, checking indices against the vertex count.
pub fn read_faces(batch: &RecordBatch, port: &str, n_vertices: Option<usize>) -> Result<Vec<[u32; 3]>, OpError> {
    let a = u32_column(batch, port, "a")?;
    let b = u32_column(batch, port, "b")?;
    let c = u32_column(batch, port, "c")?;
    let tris: Vec<[u32; 3]> = (0..a.len()).map(|i| [a[i], b[i], c[i]]).collect();
    if let Some(n) = n_vertices {
        if let Some((i, t)) = tris.iter().enumerate().find(|(_, t)| t.iter().any(|&v| v as usize >= n)) {
            return Err(OpError::new(format!(
                "input `{port}`: triangle {i} = {t:?} refers to a vertex beyond the mesh's {n} vertices"
            )));
        }
        if let Some((i, _)) = tris.iter().enumerate().find(|(_, t)| t[0] == t[1] || t[1] == t[2] || t[0] == t[2]) {
            return Err(OpError::new(format!("input `{port}`: triangle {i} is degenerate (repeats a vertex)")));
        }
    }
    Ok(tris)
}

/// Checks that triangles form an oriented 2-manifold (with boundary): every edge is
/// shared by at most two triangles, and two triangles sharing an edge run through it in
/// opposite directions. The generic model's triangles must be, for normals, narrow-band
/// clones and FFD samples to mean anything.
pub fn check_manifold(tris: &[[u32; 3]], port: &str) -> Result<(), OpError> {
    // An edge in three or more triangles always has two of them running through it in
    // the same direction, so one directed-edge map finds non-manifold edges, flipped
    // triangles and duplicates alike.
    let mut directed: BTreeMap<(u32, u32), usize> = BTreeMap::new();
    for (i, t) in tris.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            if let Some(j) = directed.insert((a, b), i) {
                return Err(OpError::new(format!(
                    "input `{port}`: triangles {j} and {i} run through edge {a}-{b} in the same direction: a non-manifold edge (shared by more than two triangles), an inconsistent orientation or a duplicate triangle"
                )));
            }
        }
    }
    Ok(())
}

/// A mesh sequence: (subject, frame) -> vertex positions, checked to be complete.
pub type MeshSeq = BTreeMap<(String, u32), Vec<[f64; 3]>>;

/// Reads a `mesh` table into frames; every frame must have vertices 0..n once.
pub fn read_mesh(batch: &RecordBatch, port: &str) -> Result<MeshSeq, OpError> {
    let subj = str_array(batch, port, "subject")?;
    let frame = u32_column(batch, port, "frame")?;
    let vert = u32_column(batch, port, "vertex")?;
    let x = f64_column(batch, port, "x")?;
    let y = f64_column(batch, port, "y")?;
    let z = f64_column(batch, port, "z")?;
    // Rows come in runs of one (subject, frame); work run by run, so that a key is
    // built and looked up once per run, not per row.
    let runs = key_runs(subj, &frame);
    let mut out: MeshSeq = BTreeMap::new();
    let mut counts: BTreeMap<(&str, u32), usize> = BTreeMap::new();
    for &(a, b) in &runs {
        *counts.entry((subj.value(a), frame[a])).or_default() += b - a;
    }
    for ((s, f), n) in &counts {
        out.insert((s.to_string(), *f), vec![[f64::NAN; 3]; *n]);
    }
    for &(a, b) in &runs {
        let key = (subj.value(a).to_string(), frame[a]);
        let v = out.get_mut(&key).expect("counted");
        for i in a..b {
            let idx = vert[i] as usize;
            if idx >= v.len() || !v[idx][0].is_nan() {
                return Err(OpError::new(format!(
                    "input `{port}`: subject {} frame {} has vertex {} out of order or twice (vertices must be 0..n, once each)",
                    key.0, key.1, idx
                )));
            }
            v[idx] = [x[i], y[i], z[i]];
        }
    }
    Ok(out)
}

/// A Utf8 column as the Arrow array itself (no copy).
pub fn str_array<'a>(batch: &'a RecordBatch, port: &str, name: &str) -> Result<&'a StringArray, OpError> {
    let c = column(batch, port, name)?;
    c.as_string_opt::<i32>().ok_or_else(|| {
        OpError::new(format!("column `{name}` of input `{port}` has type {}, expected Utf8", c.data_type()))
    })
}

/// Maximal runs `[a, b)` of consecutive rows with the same (subject, frame).
pub fn key_runs(subj: &StringArray, frame: &[u32]) -> Vec<(usize, usize)> {
    let n = subj.len().min(frame.len());
    let mut runs = Vec::new();
    let mut a = 0;
    while a < n {
        let (s, f) = (subj.value(a), frame[a]);
        let mut b = a + 1;
        while b < n && frame[b] == f && subj.value(b) == s {
            b += 1;
        }
        runs.push((a, b));
        a = b;
    }
    runs
}

/// A list column of f64 vectors.
pub fn list_f64(rows: &[Vec<f64>]) -> ArrayRef {
    let mut b =
        ListBuilder::new(Float64Builder::new()).with_field(Arc::new(Field::new("item", DataType::Float64, false)));
    for r in rows {
        b.values().append_slice(r);
        b.append(true);
    }
    Arc::new(b.finish())
}

/// A list column of u32 vectors.
pub fn list_u32(rows: &[Vec<u32>]) -> ArrayRef {
    let mut b =
        ListBuilder::new(UInt32Builder::new()).with_field(Arc::new(Field::new("item", DataType::UInt32, false)));
    for r in rows {
        b.values().append_slice(r);
        b.append(true);
    }
    Arc::new(b.finish())
}

/// Reads a list column of f64 (List or FixedSizeList).
pub fn read_list_f64(batch: &RecordBatch, port: &str, name: &str) -> Result<Vec<Vec<f64>>, OpError> {
    let c = column(batch, port, name)?;
    let mut out = Vec::with_capacity(c.len());
    for i in 0..c.len() {
        let v: ArrayRef = match c.data_type() {
            DataType::List(_) => c.as_list::<i32>().value(i),
            DataType::LargeList(_) => c.as_list::<i64>().value(i),
            DataType::FixedSizeList(_, _) => c.as_fixed_size_list().value(i),
            t => return Err(OpError::new(format!("column `{name}` of input `{port}` has type {t}, expected a list"))),
        };
        let v = v
            .as_primitive_opt::<Float64Type>()
            .ok_or_else(|| OpError::new(format!("column `{name}` of input `{port}` must hold Float64")))?;
        out.push(v.values().to_vec());
    }
    Ok(out)
}

/// Reads a list column of u32.
pub fn read_list_u32(batch: &RecordBatch, port: &str, name: &str) -> Result<Vec<Vec<u32>>, OpError> {
    let c = column(batch, port, name)?;
    let l = c
        .as_list_opt::<i32>()
        .ok_or_else(|| OpError::new(format!("column `{name}` of input `{port}` must be a List<UInt32>")))?;
    (0..l.len())
        .map(|i| {
            l.value(i)
                .as_primitive_opt::<UInt32Type>()
                .map(|a| a.values().to_vec())
                .ok_or_else(|| OpError::new(format!("column `{name}` of input `{port}` must hold UInt32")))
        })
        .collect()
}

/// Strings column.
pub fn strings<I: IntoIterator<Item = S>, S: AsRef<str>>(it: I) -> ArrayRef {
    let mut b = StringBuilder::new();
    for s in it {
        b.append_value(s.as_ref());
    }
    Arc::new(b.finish())
}

/// UInt32 column.
pub fn u32s(it: impl IntoIterator<Item = u32>) -> ArrayRef {
    Arc::new(arrow_array::UInt32Array::from_iter_values(it))
}

/// Float64 column.
pub fn f64s(it: impl IntoIterator<Item = f64>) -> ArrayRef {
    Arc::new(arrow_array::Float64Array::from_iter_values(it))
}

/// Float32 column.
pub fn f32s(it: impl IntoIterator<Item = f32>) -> ArrayRef {
    Arc::new(arrow_array::Float32Array::from_iter_values(it))
}

/// Reads a whole text file, naming it in the error.
pub fn read_text(path: &std::path::Path) -> Result<String, OpError> {
    std::fs::read_to_string(path).map_err(|e| OpError::new(format!("{}: {e}", path.display())))
}

/// Reads a whole binary file, naming it in the error.
pub fn read_bytes(path: &std::path::Path) -> Result<Vec<u8>, OpError> {
    std::fs::read(path).map_err(|e| OpError::new(format!("{}: {e}", path.display())))
}
