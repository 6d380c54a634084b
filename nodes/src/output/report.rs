//! `report`: one self-contained HTML page of a run, written by a finisher (it runs
//! after every other node and reads the run through the engine's `RunView`).
//!
//! The page has no external resources and no script: inline CSS, figures as base64
//! `data:` URIs. Every string from the graph or the tables is HTML-escaped.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type, UInt32Type, UInt64Type};
use arrow_array::{Array, RecordBatch};
use arrow_schema::DataType;
use faceflow_engine::{
    Inputs, NodeView, Op, OpError, Outcome, Outputs, ParamDecl, ParamTy, PathRole, PortDecl, RunCtx, RunView,
};

use super::op::{files_port, listing, write_file};

/// Rows of an eval table shown in full; longer tables are cut with a note.
const MAX_ROWS: usize = 5000;

/// Integer columns that are keys or indices, not counts: no sum for these.
const KEY_COLUMNS: [&str; 4] = ["frame", "image", "vertex", "index"];

/// The PNG file signature.
const PNG_SIGNATURE: &[u8; 8] = b"\x89PNG\r\n\x1a\n";

/// See [`Op::doc`].
pub struct Report;

impl Op for Report {
    fn name(&self) -> &'static str {
        "report"
    }
    fn doc(&self) -> &'static str {
        "Writes one self-contained HTML page of the run (inline CSS, figures embedded as base64 data URIs, no script, \
         no external resource): a header (graph name and file, start time, faceflow version, wall time up to the \
         report, threads, how many nodes were computed, cached, failed, skipped); Metrics: for every `eval.*` node \
         each output table summarised per subject (when it has a `subject` column, plus all subjects together) with \
         mean, median, 95th percentile and max of every float column and also the sum of every integer count column \
         (integer columns other than frame, image, vertex, index), non-finite values left out and counted, then \
         every row in a collapsible table (an empty table is flagged); failed and skipped eval nodes with their error; the same for the tables named in `tables`; Figures: every PNG file \
         listed by a sink of this run, captioned with the node id and its `title` parameter (a missing file is \
         noted); Parameters: every node's op, outcome and parameters (TOML); Timings: every node's outcome, wall \
         and compute milliseconds, rows and bytes in topological order, with totals. Percentiles interpolate \
         linearly between order statistics (numpy's default)."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::required(
                "path",
                ParamTy::Path(PathRole::Output),
                "the HTML file to write (relative to the graph file)",
            ),
            ParamDecl::new("title", ParamTy::Str, "", "page title; empty: the graph name"),
            ParamDecl::new(
                "tables",
                ParamTy::List(Box::new(ParamTy::Str)),
                toml::Value::Array(Vec::new()),
                "further tables summarised under Metrics like the eval.* ones, as \"node.port\" or \"node\" (every \
                 output port), e.g. \"style.styles\" for style.svd's reconstruction error; a name that is not in the \
                 run fails the report",
            ),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        files_port()
    }
    fn sink(&self) -> bool {
        true
    }
    fn finisher(&self) -> bool {
        true
    }
    fn check(&self, params: &faceflow_engine::Params) -> Vec<(String, String)> {
        let names: Vec<String> = params.parse_one("tables").unwrap_or_default();
        names
            .iter()
            .filter(|n| n.trim().is_empty() || n.starts_with('.') || n.ends_with('.'))
            .map(|n| ("tables".to_string(), format!("\"{n}\" is not \"node\" or \"node.port\"")))
            .collect()
    }
    fn run(&self, ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        let view = ctx.run.ok_or_else(|| OpError::new("`report` runs only as a finisher (no view of the run)"))?;
        let path = ctx.params.path("path")?;
        let title = match ctx.params.str("title")? {
            "" => view.graph.clone(),
            t => t.to_string(),
        };
        let names: Vec<String> = ctx.params.parse_one("tables")?;
        let extra = extra_tables(view, &names)?;
        let html = page(view, &title, &extra, &|f| ctx.progress(f));
        write_file(&path, html.as_bytes())?;
        Ok(listing(&[(String::new(), path, html.len())]))
    }
}

/// The `tables` parameter resolved against the run: (node, its ports to show), in the
/// order given; an unknown node or port is an error naming the parameter.
fn extra_tables<'v>(view: &'v RunView, names: &[String]) -> Result<Vec<(&'v NodeView, Vec<String>)>, OpError> {
    let mut out: Vec<(&NodeView, Vec<String>)> = Vec::new();
    for name in names {
        // A node id may itself contain dots: the longest id that matches wins.
        let whole = view.node(name);
        let split = name.rsplit_once('.').and_then(|(n, p)| view.node(n).map(|v| (v, p)));
        let (node, ports) = match (whole, split) {
            (Some(n), _) => (n, n.outputs.clone()),
            (None, Some((n, p))) if n.outputs.iter().any(|o| o == p) => (n, vec![p.to_string()]),
            (None, Some((n, p))) => {
                return Err(OpError::new(format!(
                    "parameter `tables`: node `{}` (op `{}`) has no output `{p}`; its outputs are: {}",
                    n.id,
                    n.op,
                    n.outputs.join(", ")
                )))
            }
            (None, None) => {
                let ids: Vec<&str> = view.nodes.iter().map(|n| n.id.as_str()).collect();
                return Err(OpError::new(format!(
                    "parameter `tables`: \"{name}\" names no node of this run (nodes: {})",
                    ids.join(", ")
                )));
            }
        };
        if node.finisher {
            return Err(OpError::new(format!(
                "parameter `tables`: `{}` is a finisher, not a table of the run",
                node.id
            )));
        }
        match out.iter_mut().find(|(n, _)| n.id == node.id) {
            Some((_, have)) => have.extend(ports.into_iter().filter(|p| !have.contains(p)).collect::<Vec<_>>()),
            None => out.push((node, ports)),
        }
    }
    // eval.* nodes are shown anyway.
    out.retain(|(n, _)| !n.op.starts_with("eval."));
    Ok(out)
}

/// The whole page.
fn page(view: &RunView, title: &str, extra: &[(&NodeView, Vec<String>)], progress: &dyn Fn(f64)) -> String {
    let mut h = String::with_capacity(1 << 16);
    let t = esc(title);
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n\
         <meta name=\"generator\" content=\"faceflow {}\">\n<title>{t}</title>\n<style>{CSS}</style>\n</head>\n<body>\n",
        esc(&view.faceflow_version)
    );
    header(&mut h, view, &t);
    progress(0.1);
    metrics(&mut h, view, extra);
    progress(0.4);
    figures(&mut h, view);
    progress(0.9);
    parameters(&mut h, view);
    timings(&mut h, view);
    h.push_str("</body>\n</html>\n");
    h
}

fn count(view: &RunView, o: Outcome) -> usize {
    view.nodes.iter().filter(|n| n.outcome == o).count()
}

fn outcome_name(o: Outcome) -> &'static str {
    match o {
        Outcome::Cached => "cached",
        Outcome::Computed => "computed",
        Outcome::Failed => "failed",
        Outcome::Skipped => "skipped",
    }
}

fn header(h: &mut String, view: &RunView, title: &str) {
    let _ = write!(h, "<header>\n<h1>{title}</h1>\n<table class=\"kv\">\n");
    let rows = [
        ("graph", esc(&view.graph)),
        ("file", format!("<code>{}</code>", esc(&view.graph_path.display().to_string()))),
        ("started", esc(&view.started)),
        ("faceflow", esc(&view.faceflow_version)),
        ("wall time", format!("{} ms (up to this report)", view.elapsed_ms)),
        ("threads", view.threads.to_string()),
        (
            "nodes",
            format!(
                "<span class=\"computed\">{} computed</span>, <span class=\"cached\">{} cached</span>, \
                 <span class=\"failed\">{} failed</span>, <span class=\"skipped\">{} skipped</span>",
                count(view, Outcome::Computed),
                count(view, Outcome::Cached),
                count(view, Outcome::Failed),
                count(view, Outcome::Skipped)
            ),
        ),
        ("graph hash", format!("<code>{}</code>", esc(&view.graph_hash))),
    ];
    for (k, v) in rows {
        let _ = writeln!(h, "<tr><th>{k}</th><td>{v}</td></tr>");
    }
    h.push_str("</table>\n");
    let failed: Vec<&NodeView> = view.nodes.iter().filter(|n| n.outcome == Outcome::Failed).collect();
    if !failed.is_empty() {
        h.push_str("<div class=\"failures\"><strong>Failures</strong><ul>\n");
        for n in failed {
            let _ = writeln!(
                h,
                "<li><a href=\"#node-{}\">{}</a>: {}</li>",
                esc(&n.id),
                esc(&n.id),
                esc(n.error.as_deref().unwrap_or(""))
            );
        }
        h.push_str("</ul></div>\n");
    }
    h.push_str(
        "<nav><a href=\"#metrics\">Metrics</a> · <a href=\"#figures\">Figures</a> · \
         <a href=\"#parameters\">Parameters</a> · <a href=\"#timings\">Timings</a></nav>\n</header>\n",
    );
}

fn metrics(h: &mut String, view: &RunView, extra: &[(&NodeView, Vec<String>)]) {
    h.push_str("<section id=\"metrics\">\n<h2>Metrics</h2>\n");
    let evals: Vec<(&NodeView, Vec<String>)> =
        view.nodes.iter().filter(|n| n.op.starts_with("eval.")).map(|n| (n, n.outputs.clone())).collect();
    if evals.is_empty() {
        h.push_str("<p class=\"note\">No <code>eval.*</code> node in this graph.</p>\n");
    }
    for (n, ports) in evals.iter().map(|(n, p)| (*n, p)).chain(extra.iter().map(|(n, p)| (*n, p))) {
        let _ = writeln!(
            h,
            "<article class=\"eval\" id=\"eval-{}\">\n<h3>{} <span class=\"op\">{}</span> <span class=\"{o}\">{o}</span></h3>",
            esc(&n.id),
            esc(&n.id),
            esc(&n.op),
            o = outcome_name(n.outcome)
        );
        if matches!(n.outcome, Outcome::Failed | Outcome::Skipped) {
            let _ = writeln!(
                h,
                "<p class=\"error\">{}: {}</p>",
                outcome_name(n.outcome),
                esc(n.error.as_deref().unwrap_or("(no message)"))
            );
            h.push_str("</article>\n");
            continue;
        }
        for port in ports {
            let _ = writeln!(h, "<h4>{}.{}</h4>", esc(&n.id), esc(port));
            match view.table(&n.id, port) {
                Ok(b) => eval_table(h, &n.id, port, &b),
                Err(e) => {
                    let _ = writeln!(h, "<p class=\"error\">cannot read the table: {}</p>", esc(&e));
                }
            }
        }
        h.push_str("</article>\n");
    }
    h.push_str("</section>\n");
}

/// A numeric column: its values as f64, and whether it counts things (integers).
struct NumCol {
    name: String,
    values: Vec<f64>,
    count: bool,
}

fn numeric_columns(b: &RecordBatch) -> Vec<NumCol> {
    let mut out = Vec::new();
    for (f, c) in b.schema().fields().iter().zip(b.columns()) {
        let name = f.name().clone();
        let key = KEY_COLUMNS.contains(&name.as_str());
        let get = |i: usize| -> Option<f64> {
            if c.is_null(i) {
                return None;
            }
            Some(match c.data_type() {
                DataType::Float64 => c.as_primitive::<Float64Type>().value(i),
                DataType::Float32 => c.as_primitive::<Float32Type>().value(i) as f64,
                DataType::UInt32 => c.as_primitive::<UInt32Type>().value(i) as f64,
                DataType::UInt64 => c.as_primitive::<UInt64Type>().value(i) as f64,
                DataType::Int32 => c.as_primitive::<Int32Type>().value(i) as f64,
                DataType::Int64 => c.as_primitive::<Int64Type>().value(i) as f64,
                _ => return None,
            })
        };
        let (is_num, count) = match c.data_type() {
            DataType::Float64 | DataType::Float32 => (true, false),
            DataType::UInt32 | DataType::UInt64 | DataType::Int32 | DataType::Int64 => (!key, true),
            _ => (false, false),
        };
        if !is_num {
            continue;
        }
        // Nulls become NaN: left out of the statistics like other non-finite values.
        let values = (0..c.len()).map(|i| get(i).unwrap_or(f64::NAN)).collect();
        out.push(NumCol { name, values, count });
    }
    out
}

/// Summary statistics of the finite values of a column.
#[derive(Debug, Clone, PartialEq)]
struct Stats {
    n: usize,
    non_finite: usize,
    mean: f64,
    median: f64,
    p95: f64,
    max: f64,
    sum: f64,
}

fn stats(values: &[f64]) -> Stats {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    let non_finite = values.len() - v.len();
    let sum: f64 = v.iter().sum();
    let n = v.len();
    v.sort_by(f64::total_cmp);
    Stats {
        n,
        non_finite,
        mean: if n == 0 { f64::NAN } else { sum / n as f64 },
        median: quantile(&v, 0.5),
        p95: quantile(&v, 0.95),
        max: v.last().copied().unwrap_or(f64::NAN),
        sum,
    }
}

/// Linear interpolation between order statistics of sorted values (numpy's "linear").
fn quantile(sorted: &[f64], q: f64) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        1 => sorted[0],
        n => {
            let pos = q * (n - 1) as f64;
            let lo = pos.floor() as usize;
            let hi = (lo + 1).min(n - 1);
            let w = pos - lo as f64;
            sorted[lo] + (sorted[hi] - sorted[lo]) * w
        }
    }
}

fn eval_table(h: &mut String, node: &str, port: &str, b: &RecordBatch) {
    let subjects: Option<Vec<String>> = b
        .column_by_name("subject")
        .and_then(|c| c.as_string_opt::<i32>().map(|a| (0..a.len()).map(|i| a.value(i).to_string()).collect()));
    if b.num_rows() == 0 {
        h.push_str("<p class=\"error\">The table is empty: nothing was measured.</p>\n");
        return;
    }
    let _ = writeln!(h, "<p>{} rows.</p>", b.num_rows());
    let cols = numeric_columns(b);
    if cols.is_empty() {
        h.push_str("<p class=\"note\">No numeric column to summarise.</p>\n");
    } else {
        // Groups: each subject (sorted), then all together when there are several.
        let mut groups: Vec<(String, Vec<usize>)> = Vec::new();
        match &subjects {
            Some(s) => {
                let mut by: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
                for (i, x) in s.iter().enumerate() {
                    by.entry(x.as_str()).or_default().push(i);
                }
                let many = by.len() > 1;
                groups.extend(by.into_iter().map(|(k, v)| (k.to_string(), v)));
                if many {
                    groups.push(("(all subjects)".into(), (0..b.num_rows()).collect()));
                }
            }
            None => groups.push(("(all rows)".into(), (0..b.num_rows()).collect())),
        }
        let _ = writeln!(
            h,
            "<table class=\"summary\" data-node=\"{}\" data-port=\"{}\">\n<thead><tr><th>subject</th><th>column</th>\
             <th>n</th><th>mean</th><th>median</th><th>p95</th><th>max</th><th>sum</th></tr></thead>\n<tbody>",
            esc(node),
            esc(port)
        );
        for (g, rows) in &groups {
            for (ci, c) in cols.iter().enumerate() {
                let vals: Vec<f64> = rows.iter().map(|&i| c.values[i]).collect();
                let s = stats(&vals);
                let first = if ci == 0 {
                    format!("<th rowspan=\"{}\" class=\"subject\">{}</th>", cols.len(), esc(g))
                } else {
                    String::new()
                };
                let n = if s.non_finite > 0 {
                    format!("{} <span class=\"note\">(+{} non-finite)</span>", s.n, s.non_finite)
                } else {
                    s.n.to_string()
                };
                let _ = write!(
                    h,
                    "<tr data-subject=\"{}\" data-column=\"{}\">{first}<td class=\"name\">{}</td><td>{n}</td>",
                    esc(g),
                    esc(&c.name),
                    esc(&c.name)
                );
                for (stat, v) in [("mean", s.mean), ("median", s.median), ("p95", s.p95), ("max", s.max)] {
                    h.push_str(&num_cell(stat, v));
                }
                if c.count {
                    h.push_str(&num_cell("sum", s.sum));
                } else {
                    h.push_str("<td></td>");
                }
                h.push_str("</tr>\n");
            }
        }
        h.push_str("</tbody>\n</table>\n");
    }
    rows_table(h, b);
}

fn num_cell(stat: &str, v: f64) -> String {
    if v.is_finite() {
        format!("<td data-stat=\"{stat}\" data-v=\"{v}\">{}</td>", fmt_num(v))
    } else {
        format!("<td data-stat=\"{stat}\">–</td>")
    }
}

/// Every row, in a collapsible table.
fn rows_table(h: &mut String, b: &RecordBatch) {
    let n = b.num_rows();
    let shown = n.min(MAX_ROWS);
    let _ =
        write!(h, "<details><summary>all {n} rows</summary>\n<div class=\"scroll\"><table class=\"rows\"><thead><tr>");
    for f in b.schema().fields() {
        let _ = write!(h, "<th>{}</th>", esc(f.name()));
    }
    h.push_str("</tr></thead>\n<tbody>\n");
    let opts = arrow_cast::display::FormatOptions::default().with_null("");
    let fmts: Vec<Option<arrow_cast::display::ArrayFormatter<'_>>> =
        b.columns().iter().map(|c| arrow_cast::display::ArrayFormatter::try_new(c.as_ref(), &opts).ok()).collect();
    for i in 0..shown {
        h.push_str("<tr>");
        for (c, f) in b.columns().iter().zip(&fmts) {
            let cell = match c.data_type() {
                DataType::Float64 if !c.is_null(i) => fmt_num(c.as_primitive::<Float64Type>().value(i)),
                DataType::Float32 if !c.is_null(i) => fmt_num(c.as_primitive::<Float32Type>().value(i) as f64),
                _ => f.as_ref().map(|f| esc(&f.value(i).to_string())).unwrap_or_else(|| "?".into()),
            };
            let _ = write!(h, "<td>{cell}</td>");
        }
        h.push_str("</tr>\n");
    }
    h.push_str("</tbody></table></div>\n");
    if shown < n {
        let _ = writeln!(h, "<p class=\"note\">First {shown} of {n} rows shown; export the table for the rest.</p>");
    }
    h.push_str("</details>\n");
}

fn figures(h: &mut String, view: &RunView) {
    h.push_str("<section id=\"figures\">\n<h2>Figures</h2>\n");
    let mut any = false;
    for n in view.nodes.iter().filter(|n| n.sink && !matches!(n.outcome, Outcome::Failed | Outcome::Skipped)) {
        let title = n.params.get("title").and_then(|v| v.as_str()).filter(|t| !t.is_empty());
        for port in &n.outputs {
            let Ok(b) = view.table(&n.id, port) else { continue };
            let Some(paths) = b.column_by_name("path").and_then(|c| c.as_string_opt::<i32>()) else { continue };
            let subjects = b.column_by_name("subject").and_then(|c| c.as_string_opt::<i32>());
            for i in 0..paths.len() {
                let p = paths.value(i);
                if !p.to_ascii_lowercase().ends_with(".png") {
                    continue;
                }
                any = true;
                let subject = subjects.map(|s| s.value(i)).filter(|s| !s.is_empty());
                let mut caption = format!("<strong>{}</strong>", esc(&n.id));
                if let Some(t) = title {
                    let _ = write!(caption, ": {}", esc(t));
                }
                if let Some(s) = subject {
                    let _ = write!(caption, " ({})", esc(s));
                }
                let _ = write!(caption, " <span class=\"file\">{}</span>", esc(p));
                match std::fs::read(p) {
                    Ok(bytes) if bytes.starts_with(PNG_SIGNATURE) => {
                        let _ = writeln!(
                            h,
                            "<figure data-node=\"{}\"><img alt=\"{}\" src=\"data:image/png;base64,{}\">\
                             <figcaption>{caption}</figcaption></figure>",
                            esc(&n.id),
                            esc(title.unwrap_or(&n.id)),
                            base64(&bytes)
                        );
                    }
                    Ok(_) => {
                        let _ = writeln!(h, "<p class=\"note\">{caption}: not a PNG file, left out.</p>");
                    }
                    Err(e) => {
                        let _ = writeln!(
                            h,
                            "<p class=\"note\">{caption}: missing ({}), left out.</p>",
                            esc(&e.to_string())
                        );
                    }
                }
            }
        }
    }
    if !any {
        h.push_str("<p class=\"note\">No sink wrote a PNG file in this run.</p>\n");
    }
    h.push_str("</section>\n");
}

fn parameters(h: &mut String, view: &RunView) {
    h.push_str("<section id=\"parameters\">\n<h2>Parameters</h2>\n");
    for n in &view.nodes {
        let text = toml::to_string(&n.params).unwrap_or_else(|e| format!("(cannot print: {e})"));
        let _ = writeln!(
            h,
            "<div class=\"params\" id=\"node-{}\"><h3>{} <span class=\"op\">{}</span> <span class=\"{o}\">{o}</span></h3>\
             <pre>{}</pre></div>",
            esc(&n.id),
            esc(&n.id),
            esc(&n.op),
            if text.trim().is_empty() { "(no parameters)".to_string() } else { esc(text.trim_end()) },
            o = outcome_name(n.outcome)
        );
    }
    h.push_str("</section>\n");
}

fn timings(h: &mut String, view: &RunView) {
    h.push_str(
        "<section id=\"timings\">\n<h2>Timings</h2>\n<table class=\"timings\">\n<thead><tr><th>node</th><th>op</th>\
         <th>outcome</th><th>wall ms</th><th>compute ms</th><th>rows</th><th>bytes</th></tr></thead>\n<tbody>\n",
    );
    let (mut wall, mut compute, mut rows, mut bytes) = (0u64, 0u64, 0u64, 0u64);
    for n in &view.nodes {
        wall += n.wall_ms;
        compute += n.compute_ms;
        rows += n.rows;
        bytes += n.bytes;
        let _ = writeln!(
            h,
            "<tr data-node=\"{}\"><td>{}</td><td>{}</td><td class=\"{o}\">{o}</td><td>{}</td><td>{}</td><td>{}</td>\
             <td>{}</td></tr>",
            esc(&n.id),
            esc(&n.id),
            esc(&n.op),
            n.wall_ms,
            n.compute_ms,
            n.rows,
            n.bytes,
            o = outcome_name(n.outcome)
        );
    }
    let _ = writeln!(
        h,
        "</tbody>\n<tfoot><tr><th colspan=\"3\">total ({} nodes; wall times of nodes that ran in parallel overlap)</th>\
         <td>{wall}</td><td>{compute}</td><td>{rows}</td><td>{bytes}</td></tr></tfoot>\n</table>\n\
         <p class=\"note\">This report itself is not included. Bytes are as stored in the cache (sinks keep theirs \
         in memory: 0).</p>\n</section>",
        view.nodes.len()
    );
}

/// A number with six significant digits, without exponent between 1e-4 and 1e9.
fn fmt_num(v: f64) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    if v == 0.0 {
        return "0".into();
    }
    if v.fract() == 0.0 && v.abs() < 1e15 {
        return format!("{v:.0}");
    }
    let mag = v.abs().log10().floor() as i32;
    if !(-4..9).contains(&mag) {
        return format!("{v:.5e}");
    }
    let decimals = (5 - mag).max(0) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// HTML-escapes text for element content and attribute values.
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

/// Standard base64 (RFC 4648, with padding).
pub fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut o = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for ch in bytes.chunks(3) {
        let b = [ch[0], *ch.get(1).unwrap_or(&0), *ch.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        o.push(A[(n >> 18) as usize & 63] as char);
        o.push(A[(n >> 12) as usize & 63] as char);
        o.push(if ch.len() > 1 { A[(n >> 6) as usize & 63] as char } else { '=' });
        o.push(if ch.len() > 2 { A[n as usize & 63] as char } else { '=' });
    }
    o
}

const CSS: &str = "
body{font:15px/1.45 system-ui,-apple-system,'Segoe UI',sans-serif;color:#1d2330;max-width:1200px;margin:0 auto;padding:1.5em}
h1{margin:.2em 0 .5em}h2{border-bottom:2px solid #d0d6e0;padding-bottom:.2em;margin-top:2em}
h3{margin:1.2em 0 .4em}h4{margin:.8em 0 .3em;font-family:ui-monospace,monospace;font-weight:600}
.op{font:500 .8em ui-monospace,monospace;color:#56627a;background:#eef1f6;padding:.1em .4em;border-radius:3px}
table{border-collapse:collapse;margin:.4em 0;font-variant-numeric:tabular-nums}
th,td{border:1px solid #d8dde6;padding:.2em .55em;text-align:right;vertical-align:top}
th{background:#f3f5f9}td.name,th.subject,.kv th,.kv td,.timings td:nth-child(-n+3){text-align:left}
.kv th{width:9em}code,pre,.file{font-family:ui-monospace,monospace;font-size:.9em}
pre{background:#f6f8fa;border:1px solid #e1e5eb;padding:.5em .8em;overflow-x:auto;margin:.3em 0}
.computed{color:#1a7f37}.cached{color:#0b5cad}.failed{color:#c62828;font-weight:600}.skipped{color:#8a6d00}
.error{color:#c62828}.note{color:#66707f;font-size:.92em}.failures{border-left:4px solid #c62828;padding:.2em .8em;margin:.8em 0}
nav{margin:.8em 0}details{margin:.4em 0 1em}summary{cursor:pointer;color:#0b5cad}
.scroll{overflow-x:auto;max-height:32em;overflow-y:auto}.rows td{font-size:.88em}
figure{margin:1em 0;display:inline-block;max-width:100%}figure img{max-width:100%;border:1px solid #d8dde6}
figcaption{font-size:.92em;color:#3c4657}.file{color:#66707f}
";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc_4648_vectors() {
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(i.as_bytes()), o);
        }
        assert_eq!(base64(&[0xff, 0xfe, 0xfd]), "//79");
    }

    #[test]
    fn escaping_covers_markup_and_quotes() {
        assert_eq!(esc("<a href=\"x\">R&D's</a>"), "&lt;a href=&quot;x&quot;&gt;R&amp;D&#39;s&lt;/a&gt;");
    }

    #[test]
    fn statistics_follow_numpy() {
        // numpy: mean 2.75, median 2.5, percentile(95) 4.7, max 5 for [5, 1, 2, 3, NaN].
        let s = stats(&[5.0, 1.0, 2.0, 3.0, f64::NAN]);
        assert_eq!((s.n, s.non_finite), (4, 1));
        assert_eq!(s.mean, 2.75);
        assert_eq!(s.median, 2.5);
        assert!((s.p95 - 4.7).abs() < 1e-12, "{}", s.p95);
        assert_eq!((s.max, s.sum), (5.0, 11.0));
        assert!(stats(&[]).mean.is_nan());
    }

    fn table(cols: Vec<(&str, arrow_array::ArrayRef)>) -> RecordBatch {
        RecordBatch::try_from_iter(cols).unwrap()
    }

    #[test]
    fn eval_tables_are_summarised_per_subject_with_sums_of_counts_only() {
        use arrow_array::{Float64Array, StringArray, UInt32Array};
        use std::sync::Arc;
        let b = table(vec![
            ("subject", Arc::new(StringArray::from(vec!["b", "a", "b", "a"]))),
            ("frame", Arc::new(UInt32Array::from(vec![0, 0, 1, 1]))),
            ("points", Arc::new(UInt32Array::from(vec![10, 20, 30, 40]))),
            ("rms_mm", Arc::new(Float64Array::from(vec![1.0, 2.0, f64::NAN, 4.0]))),
        ]);
        let mut h = String::new();
        eval_table(&mut h, "ev<1>", "errors", &b);
        assert!(h.contains("data-node=\"ev&lt;1&gt;\""));
        // Subjects sorted, then all of them; `frame` is a key, not summarised.
        let pos = |k: &str| h.find(&format!("data-subject=\"{k}\"")).unwrap_or_else(|| panic!("{k}"));
        assert!(pos("a") < pos("b") && pos("b") < pos("(all subjects)"));
        assert!(!h.contains("data-column=\"frame\""));
        let row = |s: &str, c: &str| {
            let k = format!("<tr data-subject=\"{s}\" data-column=\"{c}\">");
            let i = h.find(&k).unwrap();
            h[i..i + h[i..].find("</tr>").unwrap()].to_string()
        };
        assert!(row("a", "points").contains("data-stat=\"sum\" data-v=\"60\""));
        assert!(row("a", "points").contains("data-stat=\"mean\" data-v=\"30\""));
        assert!(!row("a", "rms_mm").contains("data-stat=\"sum\""), "no sum of a measure");
        // b's NaN is left out and counted.
        assert!(row("b", "rms_mm").contains("<td>1 <span class=\"note\">(+1 non-finite)</span></td>"));
        assert!(row("b", "rms_mm").contains("data-stat=\"mean\" data-v=\"1\""));
        assert!(row("(all subjects)", "rms_mm").contains("data-stat=\"max\" data-v=\"4\""));
        assert!(h.contains("<details><summary>all 4 rows</summary>"));
    }

    #[test]
    fn an_empty_eval_table_says_so_and_a_table_without_subjects_is_one_group() {
        use arrow_array::Float64Array;
        use std::sync::Arc;
        let mut h = String::new();
        eval_table(&mut h, "e", "p", &table(vec![("x", Arc::new(Float64Array::from(Vec::<f64>::new())))]));
        assert!(h.contains("The table is empty: nothing was measured."));
        let mut h = String::new();
        eval_table(&mut h, "e", "p", &table(vec![("x", Arc::new(Float64Array::from(vec![1.0, 3.0])))]));
        assert!(h.contains("<tr data-subject=\"(all rows)\" data-column=\"x\">"));
        assert!(h.contains("data-stat=\"median\" data-v=\"2\""));
    }

    #[test]
    fn numbers_keep_six_significant_digits() {
        assert_eq!(fmt_num(0.0418135376815503), "0.0418135");
        assert_eq!(fmt_num(79054.0), "79054");
        assert_eq!(fmt_num(1.5), "1.5");
        assert_eq!(fmt_num(123.456789), "123.457");
        assert_eq!(fmt_num(1.25e-7), "1.25000e-7");
    }
}
