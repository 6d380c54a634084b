//! The `report` finisher end to end, through the `faceflow` binary: a small capture
//! decoded and measured (`eval.depth`, two subjects), a contact sheet and an embedding
//! plot, and the HTML page of the run. The page's numbers are checked against the
//! exported table, its images against the PNG files, its timings against the graph.

mod common;

use std::path::Path;
use std::process::Command;

use arrow_array::cast::AsArray;
use arrow_array::types::Float64Type;
use arrow_array::RecordBatch;
use arrow_schema::DataType;

const PNG_SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";

fn faceflow(dir: &Path, args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_faceflow")).args(args).current_dir(dir).output().unwrap();
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// The capture part of tests/graphs/acquire.toml with two subjects, plus figures and
/// the report.
fn graph(dir: &Path, depth_faces: &str, extra: &str) -> std::path::PathBuf {
    let root = env!("CARGO_MANIFEST_DIR");
    common::write(
        &dir.join("g.toml"),
        &format!(
            r#"[graph]
name = "report-test"

[nodes.scan]
op = "synth.capture"
ict = "{root}/datasets/ict-face-light"
mediapipe = "{root}/datasets/mediapipe-face"
frames = 2
calibration = {{ fringes = [{{ period = 24.0, steps = 3 }}, {{ period = 1200.0, steps = 3 }}] }}
subjects = [{{ name = "s1", identity_seed = 1, styles = ["s1"] }}, {{ name = "s2", identity_seed = 2, styles = ["s2"] }}]

[nodes.points]
op = "fringe.decode"
in = {{ capture = "scan.capture" }}
unwrap = "temporal"

[nodes.depth]
op = "eval.depth"
in = {{ points = "points.points", truth = "scan.mesh", faces = "{depth_faces}", capture = "scan.capture" }}

[nodes.sheet]
op = "render.sheet"
in = {{ mesh = "scan.mesh", faces = "scan.faces" }}
path = "out/sheet.png"
columns = 2
tile_px = 96
supersample = 1
title = "truth <b>meshes</b>"

[nodes.gen]
op = "table.synthetic"
frames = 30

[nodes.lle]
op = "embed.lle"
in = {{ features = "gen.features" }}
k = 6

[nodes.plot]
op = "plot.embedding"
in = {{ embedding = "lle.embedding" }}
path = "out/embedding.png"

[nodes.report]
op = "report"
path = "out/report.html"
title = "Depth <and> figures & more"
tables = ["lle.embedding"]

[[export]]
from = "depth.errors"
path = "out/depth.arrow"
{extra}"#
        ),
    )
}

/// The value of `data-stat="STAT"` in the summary row of (subject, column).
fn summary_value(html: &str, subject: &str, column: &str, stat: &str) -> f64 {
    let row_start = format!("<tr data-subject=\"{subject}\" data-column=\"{column}\">");
    let i = html.find(&row_start).unwrap_or_else(|| panic!("no summary row for {subject}/{column}"));
    let row = &html[i..i + html[i..].find("</tr>").unwrap()];
    let key = format!("data-stat=\"{stat}\" data-v=\"");
    let j = row.find(&key).unwrap_or_else(|| panic!("no {stat} in {row}")) + key.len();
    row[j..j + row[j..].find('"').unwrap()].parse().unwrap()
}

fn b64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| -> u32 {
        match c {
            b'A'..=b'Z' => u32::from(c - b'A'),
            b'a'..=b'z' => u32::from(c - b'a') + 26,
            b'0'..=b'9' => u32::from(c - b'0') + 52,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("not base64: {c}"),
        }
    };
    let b = s.as_bytes();
    assert_eq!(b.len() % 4, 0, "base64 length");
    let mut out = Vec::new();
    for q in b.chunks(4) {
        let pad = q.iter().filter(|&&c| c == b'=').count();
        let n = q.iter().take(4 - pad).enumerate().fold(0u32, |n, (k, &c)| n | (val(c) << (18 - 6 * k)));
        let bytes = [(n >> 16) as u8, (n >> 8) as u8, n as u8];
        out.extend_from_slice(&bytes[..3 - pad]);
    }
    out
}

fn section<'a>(html: &'a str, id: &str) -> &'a str {
    let start = html.find(&format!("<section id=\"{id}\">")).unwrap_or_else(|| panic!("no section {id}"));
    &html[start..start + html[start..].find("</section>").unwrap()]
}

#[test]
fn the_report_holds_every_eval_metric_every_figure_and_every_node() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    graph(d, "scan.faces", "");
    let (code, stderr) = faceflow(d, &["run", "g.toml"]);
    assert_eq!(code, 0, "{stderr}");
    let html = std::fs::read_to_string(d.join("out/report.html")).expect("the report is written");
    assert!(html.starts_with("<!DOCTYPE html>"));
    // Self-contained: no external resource, no script.
    for bad in ["<script", "<link", "src=\"http", "href=\"http", "url("] {
        assert!(!html.contains(bad), "the page has `{bad}`");
    }

    // Metrics: the eval node, its columns, and the per-subject means of the exported table.
    let metrics = section(&html, "metrics");
    assert!(metrics.contains("id=\"eval-depth\""));
    let table: RecordBatch = faceflow_engine::table::read_table(&d.join("out/depth.arrow"), None).unwrap();
    assert_eq!(table.num_rows(), 4, "two frames of two subjects");
    let subjects = table.column_by_name("subject").unwrap().as_string::<i32>().clone();
    let mut checked = 0;
    for (f, c) in table.schema().fields().iter().zip(table.columns()) {
        if f.data_type() != &DataType::Float64 {
            continue;
        }
        let v = c.as_primitive::<Float64Type>();
        for s in ["s1", "s2"] {
            let vals: Vec<f64> = (0..v.len()).filter(|&i| subjects.value(i) == s).map(|i| v.value(i)).collect();
            let mean = vals.iter().sum::<f64>() / vals.len() as f64;
            let max = vals.iter().copied().fold(f64::MIN, f64::max);
            let got = summary_value(metrics, s, f.name(), "mean");
            assert!((got - mean).abs() <= 1e-12 * mean.abs().max(1.0), "{s} {}: mean {got} vs {mean}", f.name());
            assert_eq!(summary_value(metrics, s, f.name(), "max"), max, "{s} {}", f.name());
            checked += 1;
        }
    }
    assert_eq!(checked, 2 * 6, "rms, mean, median, p99, max, completeness for each subject");
    for col in ["rms_mm", "median_mm", "p99_mm", "completeness", "over_outlier", "points"] {
        assert!(metrics.contains(&format!("<td class=\"name\">{col}</td>")), "{col}");
    }
    // Counts are summed: points over both frames of s1.
    let points = table.column_by_name("points").unwrap().as_primitive::<arrow_array::types::UInt32Type>();
    let s1_points: u64 =
        (0..points.len()).filter(|&i| subjects.value(i) == "s1").map(|i| u64::from(points.value(i))).sum();
    assert_eq!(summary_value(metrics, "s1", "points", "sum"), s1_points as f64);
    assert!(metrics.contains("<details><summary>all 4 rows</summary>"));
    // A table named in `tables` is summarised the same way (one subject: no "all" rows).
    assert!(metrics.contains("<table class=\"summary\" data-node=\"lle\" data-port=\"embedding\">"));
    assert!(metrics.contains("<tr data-subject=\"s1\" data-column=\"x2\">"));
    assert!(!metrics.contains("data-port=\"k\""), "only the port asked for");

    // Figures: one <img> per PNG written, each the file's bytes.
    let figures = section(&html, "figures");
    let imgs: Vec<&str> = figures.split("<img ").skip(1).collect();
    assert_eq!(imgs.len(), 2, "the contact sheet and the embedding plot");
    assert_eq!(html.matches("<img ").count(), 2);
    for (img, file) in imgs.iter().zip(["out/embedding.png", "out/sheet.png"]) {
        let key = "src=\"data:image/png;base64,";
        let a = img.find(key).unwrap() + key.len();
        let bytes = b64_decode(&img[a..a + img[a..].find('"').unwrap()]);
        assert!(bytes.starts_with(PNG_SIGNATURE));
        assert_eq!(bytes, std::fs::read(d.join(file)).unwrap(), "{file}");
    }
    // Captions: node id and (escaped) title.
    assert!(figures.contains("<strong>sheet</strong>: truth &lt;b&gt;meshes&lt;/b&gt;"), "{}", &figures[..200]);

    // Escaping: the title's `<` never reaches the page raw.
    assert!(html.contains("<title>Depth &lt;and&gt; figures &amp; more</title>"));
    assert!(!html.contains("<and>") && !html.contains("<b>meshes"));

    // Timings and parameters: every node but the report itself.
    let timings = section(&html, "timings");
    let parameters = section(&html, "parameters");
    for id in ["scan", "points", "depth", "sheet", "gen", "lle", "plot"] {
        assert!(timings.contains(&format!("<tr data-node=\"{id}\">")), "{id} in the timings");
        assert!(parameters.contains(&format!("id=\"node-{id}\"")), "{id} in the parameters");
    }
    assert!(timings.contains("total (7 nodes"));
    assert!(parameters.contains("title = &quot;truth &lt;b&gt;meshes&lt;/b&gt;&quot;"));

    // A rerun with everything cached writes the page again, from the cache.
    std::fs::remove_file(d.join("out/report.html")).unwrap();
    let (code, stderr) = faceflow(d, &["run", "g.toml"]);
    assert_eq!(code, 0, "{stderr}");
    assert!(stderr.contains("report: computed"), "{stderr}");
    let again = std::fs::read_to_string(d.join("out/report.html")).unwrap();
    // The sinks count as cached too: the files they wrote are in place, unchanged.
    assert!(again.contains("<span class=\"cached\">7 cached</span>"), "scan, points, depth, gen, lle, sheet, plot");
    assert_eq!(summary_value(&again, "s2", "rms_mm", "mean"), summary_value(&html, "s2", "rms_mm", "mean"));

    // A name in `tables` that the run does not have fails the report, naming it; an
    // empty one is refused before running.
    let (code, stderr) = faceflow(d, &["run", "g.toml", "--set", "report.tables=[\"lle.embeding\"]"]);
    assert_eq!(code, 1, "{stderr}");
    assert!(
        stderr.contains(
            "node `report` (op `report`) failed: parameter `tables`: node `lle` (op `embed.lle`) has no output \
             `embeding`; its outputs are: embedding, k"
        ),
        "{stderr}"
    );
    let (code, stderr) = faceflow(d, &["run", "g.toml", "--set", "report.tables=[\"nope\"]"]);
    assert_eq!(code, 1, "{stderr}");
    assert!(stderr.contains("parameter `tables`: \"nope\" names no node of this run (nodes: gen, lle, plot, scan, points, depth, sheet)"), "{stderr}");
    let (code, stderr) = faceflow(d, &["check", "g.toml", "--set", "report.tables=[\"\"]"]);
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("parameter `tables` of node `report` (op `report`): \"\" is not"), "{stderr}");
}

#[test]
fn a_failed_eval_node_is_listed_with_its_error_and_the_page_is_still_written() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    common::write(&d.join("bad-faces.csv"), "a,b,c\n0,1,2\n1,2,99999\n");
    graph(d, "faces.table", "\n[nodes.faces]\nop = \"load.table\"\npath = \"bad-faces.csv\"\nkind = \"faces\"\n");
    let (code, stderr) = faceflow(d, &["run", "g.toml"]);
    assert_eq!(code, 1, "{stderr}");
    let html = std::fs::read_to_string(d.join("out/report.html")).expect("the report is written");
    let metrics = section(&html, "metrics");
    assert!(metrics.contains("<span class=\"failed\">failed</span>"), "{metrics}");
    assert!(metrics.contains("refers to a vertex beyond the mesh"), "{metrics}");
    assert!(html.contains("<span class=\"failed\">1 failed</span>"));
    assert!(section(&html, "timings").contains("<tr data-node=\"depth\">"));
}
