//! `[[expect]]`: expectations on a graph's outputs, checked by `faceflow test`.
//!
//! ```toml
//! [[expect]]
//! name = "depth RMS of s1"               # optional label
//! from = "depth.errors"                  # NODE.PORT
//! column = "error_mm"
//! where = { subject = "s1" }             # optional row filter (equality per column)
//! agg = "rms"                            # min max mean median p95 p99 rms sum count
//! max = 0.05                             # and/or min = ..., or approx = ... with tol = ...
//! ```
//!
//! A row-count expectation is `agg = "count"` (no column needed); a schema expectation
//! is `has_columns = ["u", "v"]` (no aggregate).

use arrow_array::cast::AsArray;
use arrow_array::types::*;
use arrow_array::{Array, RecordBatch};
use arrow_schema::DataType;

use crate::diag::Location;
use crate::graph::RawTable;

/// Aggregates an expectation can take.
pub const AGGS: &[&str] = &["min", "max", "mean", "median", "p95", "p99", "rms", "sum", "count"];

/// A checked expectation.
#[derive(Debug, Clone)]
pub struct Expect {
    /// Label shown in reports.
    pub name: String,
    /// Node index and port.
    pub node: usize,
    /// Output port.
    pub port: String,
    /// Column aggregated (None for counts and schema checks).
    pub column: Option<(String, Location)>,
    /// Row filter: column = value.
    pub filter: Vec<(String, toml::Value, Location)>,
    /// Aggregate (None for schema checks).
    pub agg: Option<String>,
    /// Bounds.
    pub min: Option<f64>,
    /// Upper bound.
    pub max: Option<f64>,
    /// Value and tolerance.
    pub approx: Option<(f64, f64)>,
    /// Columns that must exist.
    pub has_columns: Vec<String>,
    /// Where it is written.
    pub loc: Location,
}

/// Result of one expectation.
#[derive(Debug, Clone)]
pub struct Verdict {
    /// Passed?
    pub ok: bool,
    /// One line: value against bound, or what went wrong.
    pub line: String,
}

/// Parses the keys of an `[[expect]]` table (the `from` reference is resolved by the
/// caller). Problems come back with their locations.
#[allow(clippy::type_complexity)]
pub fn parse(t: &RawTable) -> Result<(String, Location, Expect), Vec<(Location, String)>> {
    let mut errs = Vec::new();
    let mut e = Expect {
        name: String::new(),
        node: 0,
        port: String::new(),
        column: None,
        filter: Vec::new(),
        agg: None,
        min: None,
        max: None,
        approx: None,
        has_columns: Vec::new(),
        loc: t.loc.clone(),
    };
    let mut from = None;
    let mut tol = None;
    let num = |v: &toml::Value| match v {
        toml::Value::Float(f) => Some(*f),
        toml::Value::Integer(i) => Some(*i as f64),
        _ => None,
    };
    for (k, v, l) in &t.entries {
        match (k.as_str(), v) {
            ("name", toml::Value::String(s)) => e.name = s.clone(),
            ("from", toml::Value::String(s)) => from = Some((s.clone(), l.clone())),
            ("column", toml::Value::String(s)) => e.column = Some((s.clone(), l.clone())),
            ("agg", toml::Value::String(s)) => {
                if AGGS.contains(&s.as_str()) {
                    e.agg = Some(s.clone());
                } else {
                    let near = crate::diag::nearest(s, AGGS.iter().copied());
                    errs.push((
                        l.clone(),
                        format!(
                            "unknown aggregate \"{s}\" (one of {}){}",
                            AGGS.join(", "),
                            if near.is_empty() { String::new() } else { format!("; did you mean `{}`?", near[0]) }
                        ),
                    ));
                }
            }
            ("where", toml::Value::Table(w)) => {
                for (c, val) in w {
                    e.filter.push((c.clone(), val.clone(), l.clone()));
                }
            }
            ("has_columns", toml::Value::Array(a)) => {
                for x in a {
                    match x {
                        toml::Value::String(s) => e.has_columns.push(s.clone()),
                        _ => errs.push((l.clone(), "`has_columns` must list column names".into())),
                    }
                }
            }
            ("min" | "max" | "approx" | "tol", v) => match num(v) {
                Some(x) => match k.as_str() {
                    "min" => e.min = Some(x),
                    "max" => e.max = Some(x),
                    "approx" => e.approx = Some((x, 0.0)),
                    _ => tol = Some(x),
                },
                None => errs.push((l.clone(), format!("`{k}` must be a number, not {}", v.type_str()))),
            },
            (k @ ("name" | "from" | "column" | "agg" | "where" | "has_columns"), v) => {
                errs.push((l.clone(), format!("`{k}` has the wrong type ({})", v.type_str())))
            }
            (other, _) => {
                let keys = ["name", "from", "column", "where", "agg", "min", "max", "approx", "tol", "has_columns"];
                let near = crate::diag::nearest(other, keys);
                errs.push((
                    l.clone(),
                    format!(
                        "unknown expectation key `{other}`{}",
                        if near.is_empty() { String::new() } else { format!("; did you mean `{}`?", near[0]) }
                    ),
                ))
            }
        }
    }
    if let Some((a, _)) = e.approx {
        e.approx = Some((a, tol.unwrap_or(1e-9 * a.abs().max(1.0))));
    } else if tol.is_some() {
        errs.push((t.loc.clone(), "`tol` needs `approx`".into()));
    }
    let Some((from, from_loc)) = from else {
        errs.push((t.loc.clone(), "an [[expect]] needs `from = \"node.port\"`".into()));
        return Err(errs);
    };
    match (&e.agg, &e.column, e.has_columns.is_empty()) {
        (None, _, true) => {
            errs.push((t.loc.clone(), "an [[expect]] needs `agg` (with a bound) or `has_columns`".into()))
        }
        (Some(a), None, _) if a != "count" => errs.push((t.loc.clone(), format!("aggregate `{a}` needs a `column`"))),
        _ => {}
    }
    if e.agg.is_some() && e.min.is_none() && e.max.is_none() && e.approx.is_none() {
        errs.push((t.loc.clone(), "an aggregate needs a bound: `max`, `min` or `approx`".into()));
    }
    if e.name.is_empty() {
        e.name = match (&e.agg, &e.column) {
            (Some(a), Some((c, _))) => format!("{a}({from}.{c})"),
            (Some(a), None) => format!("{a}({from})"),
            _ => format!("columns of {from}"),
        };
        if !e.filter.is_empty() {
            let f: Vec<String> = e.filter.iter().map(|(c, v, _)| format!("{c}={v}")).collect();
            e.name.push_str(&format!(" where {}", f.join(", ")));
        }
    }
    if errs.is_empty() {
        Ok((from, from_loc, e))
    } else {
        Err(errs)
    }
}

/// Evaluates an expectation on a table.
pub fn evaluate(e: &Expect, t: &RecordBatch) -> Verdict {
    let fail = |msg: String| Verdict { ok: false, line: format!("FAIL {}: {msg} ({})", e.name, e.loc) };
    for c in &e.has_columns {
        if t.schema().field_with_name(c).is_err() {
            return fail(format!("column `{c}` is missing"));
        }
    }
    let Some(agg) = &e.agg else {
        return Verdict { ok: true, line: format!("ok   {}: columns present", e.name) };
    };
    // Row filter.
    let mut keep = vec![true; t.num_rows()];
    for (c, v, l) in &e.filter {
        let Some(col) = t.column_by_name(c) else {
            return Verdict {
                ok: false,
                line: format!("FAIL {}: {l}: no column `{c}` to filter on ({})", e.name, columns(t)),
            };
        };
        for (i, k) in keep.iter_mut().enumerate() {
            if *k && !cell_equals(col.as_ref(), i, v) {
                *k = false;
            }
        }
    }
    let values: Vec<f64> = if agg == "count" {
        Vec::new()
    } else {
        let (c, l) = e.column.as_ref().expect("parse checked");
        let Some(col) = t.column_by_name(c) else {
            return Verdict { ok: false, line: format!("FAIL {}: {l}: no column `{c}` ({})", e.name, columns(t)) };
        };
        match numeric(col.as_ref()) {
            Some(v) => v.into_iter().zip(&keep).filter(|(_, k)| **k).filter_map(|(x, _)| x).collect(),
            None => {
                return Verdict {
                    ok: false,
                    line: format!("FAIL {}: {l}: column `{c}` is {}, not numeric", e.name, col.data_type()),
                }
            }
        }
    };
    let n = keep.iter().filter(|k| **k).count();
    let value = if agg == "count" {
        n as f64
    } else {
        if values.is_empty() {
            return fail("no rows to aggregate (check `where`)".into());
        }
        aggregate(agg, &values)
    };
    if !value.is_finite() {
        return fail(format!("{agg} is {value}"));
    }
    let mut ok = true;
    let mut bounds = Vec::new();
    if let Some(m) = e.max {
        ok &= value <= m;
        bounds.push(format!("<= {}", fmt(m)));
    }
    if let Some(m) = e.min {
        ok &= value >= m;
        bounds.push(format!(">= {}", fmt(m)));
    }
    if let Some((a, tol)) = e.approx {
        ok &= (value - a).abs() <= tol;
        bounds.push(format!("≈ {} ± {}", fmt(a), fmt(tol)));
    }
    Verdict {
        ok,
        line: format!(
            "{} {}: {} (want {}; {n} rows)",
            if ok { "ok  " } else { "FAIL" },
            e.name,
            fmt(value),
            bounds.join(", ")
        ),
    }
}

fn fmt(v: f64) -> String {
    // Plain notation for ordinary magnitudes (7 significant digits at most), scientific
    // for very small or very large ones.
    if v != 0.0 && (v.abs() < 1e-3 || v.abs() >= 1e9) {
        return format!("{v:.4e}");
    }
    let short = format!("{v:.7}").trim_end_matches('0').trim_end_matches('.').to_string();
    let exact = format!("{v}");
    if exact.len() <= short.len() {
        exact
    } else {
        short
    }
}

fn columns(t: &RecordBatch) -> String {
    let names: Vec<String> = t.schema().fields().iter().map(|f| f.name().clone()).collect();
    format!("columns: {}", names.join(", "))
}

/// Aggregates values (non-empty).
pub fn aggregate(agg: &str, v: &[f64]) -> f64 {
    let n = v.len() as f64;
    let sorted = || {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        s
    };
    match agg {
        "min" => v.iter().copied().fold(f64::INFINITY, f64::min),
        "max" => v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        "mean" => v.iter().sum::<f64>() / n,
        "sum" => v.iter().sum(),
        "rms" => (v.iter().map(|x| x * x).sum::<f64>() / n).sqrt(),
        "median" => quantile(&sorted(), 0.5),
        "p95" => quantile(&sorted(), 0.95),
        "p99" => quantile(&sorted(), 0.99),
        _ => f64::NAN,
    }
}

/// Linear-interpolation quantile of sorted values (numpy's default).
pub fn quantile(s: &[f64], q: f64) -> f64 {
    let pos = q * (s.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    s[lo] + (s[hi] - s[lo]) * (pos - lo as f64)
}

fn numeric(c: &dyn Array) -> Option<Vec<Option<f64>>> {
    macro_rules! prim {
        ($t:ty) => {
            Some(c.as_primitive::<$t>().iter().map(|x| x.map(|x| x as f64)).collect())
        };
    }
    match c.data_type() {
        DataType::Float64 => prim!(Float64Type),
        DataType::Float32 => prim!(Float32Type),
        DataType::Int8 => prim!(Int8Type),
        DataType::Int16 => prim!(Int16Type),
        DataType::Int32 => prim!(Int32Type),
        DataType::Int64 => prim!(Int64Type),
        DataType::UInt8 => prim!(UInt8Type),
        DataType::UInt16 => prim!(UInt16Type),
        DataType::UInt32 => prim!(UInt32Type),
        DataType::UInt64 => prim!(UInt64Type),
        DataType::Boolean => Some(c.as_boolean().iter().map(|x| x.map(|b| if b { 1.0 } else { 0.0 })).collect()),
        _ => None,
    }
}

fn cell_equals(c: &dyn Array, i: usize, v: &toml::Value) -> bool {
    if c.is_null(i) {
        return false;
    }
    match v {
        toml::Value::String(s) => match c.data_type() {
            DataType::Utf8 => c.as_string::<i32>().value(i) == s,
            DataType::LargeUtf8 => c.as_string::<i64>().value(i) == s,
            _ => false,
        },
        toml::Value::Integer(_) | toml::Value::Float(_) => {
            let want = match v {
                toml::Value::Integer(x) => *x as f64,
                toml::Value::Float(x) => *x,
                _ => unreachable!(),
            };
            let s = c.slice(i, 1);
            numeric(s.as_ref()).and_then(|x| x[0]).is_some_and(|x| x == want)
        }
        toml::Value::Boolean(b) => c.data_type() == &DataType::Boolean && c.as_boolean().value(i) == *b,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_numpy_linear() {
        let s = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile(&s, 0.5), 2.5);
        assert!((quantile(&s, 0.95) - 3.85).abs() < 1e-12);
        assert_eq!(aggregate("rms", &[3.0, 4.0]), (12.5f64).sqrt());
    }
}
