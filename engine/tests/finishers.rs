//! Finishers (run-level sinks, such as a report): they run after every other node,
//! see every node's record and can read their tables, see failures, are never cached
//! and run again on a fully cached run. Wiring one like an ordinary node is a graph
//! error. The ops here are the test's own: the engine knows no faceflow op.

use std::sync::Arc;

use arrow_array::{Array, ArrayRef, Int64Array, RecordBatch, StringArray, UInt32Array};
use arrow_schema::DataType;
use faceflow_engine::record::RunRecord;
use faceflow_engine::*;

fn rows(n: u32) -> RecordBatch {
    RecordBatch::try_from_iter(vec![
        ("subject", Arc::new(StringArray::from_iter_values((0..n).map(|i| format!("s{}", i % 2)))) as ArrayRef),
        ("frame", Arc::new(UInt32Array::from_iter_values(0..n)) as ArrayRef),
    ])
    .unwrap()
}

/// Emits `n` rows (n from the parameter `n`).
struct Source;
impl Op for Source {
    fn name(&self) -> &'static str {
        "test.source"
    }
    fn doc(&self) -> &'static str {
        "rows"
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![ParamDecl::new("n", ParamTy::Int { min: Some(0), max: None }, 3, "rows")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("out", "rows", "rows")]
    }
    fn run(&self, ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        assert!(ctx.run.is_none(), "ordinary ops get no run view");
        Ok(Outputs::from([("out".to_string(), rows(ctx.params.usize("n")? as u32))]))
    }
}

/// Passes its input on.
struct Pass;
impl Op for Pass {
    fn name(&self) -> &'static str {
        "test.pass"
    }
    fn doc(&self) -> &'static str {
        "identity"
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("in", "rows", "rows")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("out", "rows", "rows")]
    }
    fn run(&self, _ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        Ok(Outputs::from([("out".to_string(), inputs.get("in")?.clone())]))
    }
}

struct Fails;
impl Op for Fails {
    fn name(&self) -> &'static str {
        "test.fails"
    }
    fn doc(&self) -> &'static str {
        "always fails"
    }
    fn version(&self) -> u32 {
        1
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("out", "rows", "rows")]
    }
    fn run(&self, _ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        Err(OpError::new("no such file frames.csv"))
    }
}

/// A sink: its listing lives in memory only.
struct Sink;
impl Op for Sink {
    fn name(&self) -> &'static str {
        "test.sink"
    }
    fn doc(&self) -> &'static str {
        "sink"
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("in", "rows", "rows")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("files", "table", "listing")]
    }
    fn sink(&self) -> bool {
        true
    }
    fn run(&self, _ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let n = inputs.get("in")?.num_rows();
        let b = RecordBatch::try_from_iter(vec![(
            "path",
            Arc::new(StringArray::from_iter_values((0..n).map(|i| format!("f{i}")))) as ArrayRef,
        )])
        .unwrap();
        Ok(Outputs::from([("files".to_string(), b)]))
    }
}

/// A finisher: one row per node it sees, with what it read of the node's first port
/// (its row count, or -1 and the error), plus a header row `#run`.
struct Finish;
impl Op for Finish {
    fn name(&self) -> &'static str {
        "test.finish"
    }
    fn doc(&self) -> &'static str {
        "finisher"
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![ParamDecl::new("fail", ParamTy::Bool, false, "fail after reading everything")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("seen", "table", "what it saw")]
    }
    fn finisher(&self) -> bool {
        true
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        assert_eq!(inputs.iter().count(), 0);
        let view = ctx.run.ok_or_else(|| OpError::new("no run view"))?;
        let mut node = vec!["#run".to_string()];
        let mut op = vec![view.graph.clone()];
        let mut outcome = vec![format!("{}", view.threads)];
        let mut read = vec![view.nodes.len() as i64];
        let mut detail = vec![view.started.clone()];
        for n in &view.nodes {
            node.push(n.id.clone());
            op.push(n.op.clone());
            outcome.push(format!("{:?}", n.outcome).to_lowercase());
            let port = n.outputs.first().cloned().unwrap_or_default();
            match view.table(&n.id, &port) {
                Ok(b) => {
                    read.push(b.num_rows() as i64);
                    detail.push(format!("rows={} params={}", n.rows, toml::to_string(&n.params).unwrap().trim()));
                }
                Err(e) => {
                    read.push(-1);
                    detail.push(format!("{e} | {}", n.error.clone().unwrap_or_default()));
                }
            }
        }
        if ctx.params.bool("fail")? {
            return Err(OpError::new("cannot write report.html"));
        }
        let s = |v: Vec<String>| Arc::new(StringArray::from(v)) as ArrayRef;
        let b = RecordBatch::try_from_iter(vec![
            ("node", s(node)),
            ("op", s(op)),
            ("outcome", s(outcome)),
            ("read", Arc::new(Int64Array::from(read)) as ArrayRef),
            ("detail", s(detail)),
        ])
        .unwrap();
        Ok(Outputs::from([("seen".to_string(), b)]))
    }
}

/// A finisher that (wrongly) declares an input.
struct BadFinish;
impl Op for BadFinish {
    fn name(&self) -> &'static str {
        "test.bad_finish"
    }
    fn doc(&self) -> &'static str {
        "finisher with an input"
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::optional("in", "rows", "rows")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("seen", "table", "nothing")]
    }
    fn finisher(&self) -> bool {
        true
    }
    fn run(&self, _ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        unreachable!("never runs: the graph is rejected")
    }
}

fn registry() -> Registry {
    let mut r = Registry::new();
    r.add_kind(PortKind {
        name: "rows",
        doc: "test rows",
        columns: vec![
            ColumnSpec { name: "subject", ty: ColType::Exact(DataType::Utf8), doc: "" },
            ColumnSpec { name: "frame", ty: ColType::Exact(DataType::UInt32), doc: "" },
        ],
        extra: ExtraColumns::Allowed,
    });
    r.add(Arc::new(Source));
    r.add(Arc::new(Pass));
    r.add(Arc::new(Fails));
    r.add(Arc::new(Sink));
    r.add(Arc::new(Finish));
    r.add(Arc::new(BadFinish));
    r
}

fn write_graph(dir: &std::path::Path, text: &str) -> std::path::PathBuf {
    let p = dir.join("g.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn run_in(dir: &std::path::Path, text: &str) -> RunReport {
    let p = write_graph(dir, text);
    let reg = registry();
    let g = load(&p, &reg, &LoadOptions::default()).unwrap_or_else(|d| panic!("{d}"));
    let opts = RunOptions {
        threads: 2,
        cache: Cache::open(&dir.join("cache")).unwrap(),
        runs_dir: Some(dir.join("runs")),
        previous: None,
        progress: &Quiet,
        exports: true,
        executor: Default::default(),
    };
    run(&g, &reg, &opts)
}

fn col(b: &RecordBatch, name: &str) -> Vec<String> {
    let a = b.column_by_name(name).unwrap();
    if let Some(s) = a.as_any().downcast_ref::<StringArray>() {
        return (0..s.len()).map(|i| s.value(i).to_string()).collect();
    }
    let i = a.as_any().downcast_ref::<Int64Array>().unwrap();
    (0..i.len()).map(|k| i.value(k).to_string()).collect()
}

/// a -> b, a -> sink, bad (fails) -> after (skipped), and the finisher `aaa_fin`, whose
/// id sorts first: it still runs last.
const GRAPH: &str = r#"
[graph]
name = "fin"

[nodes.aaa_fin]
op = "test.finish"

[nodes.a]
op = "test.source"
n = 4

[nodes.b]
op = "test.pass"
in = { in = "a.out" }

[nodes.sink]
op = "test.sink"
in = { in = "a.out" }

[nodes.bad]
op = "test.fails"

[nodes.after]
op = "test.pass"
in = { in = "bad.out" }

[[export]]
from = "aaa_fin.seen"
path = "seen.csv"
"#;

#[test]
fn a_finisher_runs_last_and_sees_every_node_their_tables_and_their_failures() {
    let dir = tempfile::tempdir().unwrap();
    let r = run_in(dir.path(), GRAPH);
    // Only `bad` failed (and `after` was skipped); the finisher ran.
    assert_eq!(r.failures.len(), 1, "{:?}", r.failures);
    assert_eq!(r.failures[0].0, "bad");
    let last = r.events.last().unwrap();
    assert_eq!((last.node.as_str(), last.outcome), ("aaa_fin", Outcome::Computed), "{:?}", r.events);
    assert_eq!(r.events.iter().filter(|e| e.node == "aaa_fin").count(), 1);

    let seen = r.outputs.get("aaa_fin", "seen").unwrap();
    let node = col(&seen, "node");
    let outcome = col(&seen, "outcome");
    let read = col(&seen, "read");
    let detail = col(&seen, "detail");
    // Header: graph name, threads, number of nodes seen (all five others), start time.
    assert_eq!((col(&seen, "op")[0].as_str(), outcome[0].as_str(), read[0].as_str()), ("fin", "2", "5"));
    assert!(detail[0].ends_with('Z') && detail[0].starts_with("20"), "{}", detail[0]);
    // Every other node, in topological order (ties by id), with its outcome.
    let got: Vec<(&str, &str, &str)> =
        (1..node.len()).map(|i| (node[i].as_str(), outcome[i].as_str(), read[i].as_str())).collect();
    assert_eq!(
        got,
        [
            ("a", "computed", "4"),
            ("b", "computed", "4"),
            ("bad", "failed", "-1"),
            ("after", "skipped", "-1"),
            ("sink", "computed", "4")
        ],
        "{detail:?}"
    );
    // Parameters (defaults filled in) and row counts; errors of failed nodes.
    assert_eq!(detail[1], "rows=4 params=n = 4");
    assert!(
        detail[3].contains("node `bad` failed in this run") && detail[3].contains("no such file frames.csv"),
        "{}",
        detail[3]
    );
    assert!(detail[4].contains("an input failed"), "{}", detail[4]);

    // Its output is exported, its record is in the run record, last; it is not cached.
    let csv = std::fs::read_to_string(dir.path().join("seen.csv")).unwrap();
    assert!(csv.contains("sink,test.sink,computed,4"), "{csv}");
    let rec = RunRecord::latest(&dir.path().join("runs"), "fin").unwrap();
    let ids: Vec<&str> = rec.nodes.iter().map(|n| n.node.as_str()).collect();
    assert_eq!(ids, ["a", "b", "bad", "after", "sink", "aaa_fin"]);
    assert_eq!(rec.nodes[5].outcome, Outcome::Computed);
    assert_eq!(rec.nodes[5].rows, 6);
    let cache = Cache::open(&dir.path().join("cache")).unwrap();
    let mut ops: Vec<String> = cache.list().into_iter().filter_map(|e| e.1).map(|m| m.op).collect();
    ops.sort();
    assert_eq!(ops, ["test.pass", "test.source"]);
}

#[test]
fn a_finisher_runs_again_on_a_fully_cached_run_and_reads_cached_tables() {
    let dir = tempfile::tempdir().unwrap();
    let g = "[nodes.report]\nop = \"test.finish\"\n[nodes.a]\nop = \"test.source\"\n\
             [nodes.b]\nop = \"test.pass\"\nin = { in = \"a.out\" }\n";
    let first = run_in(dir.path(), g);
    assert!(first.ok(), "{:?}", first.failures);
    assert_eq!(first.computed(), ["a", "b", "report"]);
    let second = run_in(dir.path(), g);
    assert!(second.ok(), "{:?}", second.failures);
    assert_eq!(second.computed(), ["report"]);
    let seen = second.outputs.get("report", "seen").unwrap();
    assert_eq!(col(&seen, "outcome")[1..], ["cached", "cached"]);
    assert_eq!(col(&seen, "read")[1..], ["3", "3"], "tables read back from the cache");
}

#[test]
fn a_failing_finisher_is_reported_like_any_node_and_keeps_the_runs_work() {
    let dir = tempfile::tempdir().unwrap();
    let g = "[nodes.report]\nop = \"test.finish\"\nfail = true\n[nodes.a]\nop = \"test.source\"\n\
             [[export]]\nfrom = \"a.out\"\npath = \"a.csv\"\n";
    let r = run_in(dir.path(), g);
    assert_eq!(r.failures.len(), 1);
    assert_eq!(r.failures[0].0, "report");
    assert!(
        r.failures[0].1.contains("node `report` (op `test.finish`) failed: cannot write report.html"),
        "{:?}",
        r.failures
    );
    let last = r.events.last().unwrap();
    assert_eq!((last.node.as_str(), last.outcome), ("report", Outcome::Failed));
    // The other node's work is cached and exported; the record says what happened.
    assert!(dir.path().join("a.csv").exists());
    let rec = RunRecord::latest(&dir.path().join("runs"), "g").unwrap();
    assert_eq!(
        rec.nodes.iter().map(|n| (n.node.as_str(), n.outcome)).collect::<Vec<_>>(),
        [("a", Outcome::Computed), ("report", Outcome::Failed)]
    );
    assert!(rec.nodes[1].error.as_deref().unwrap().contains("cannot write report.html"));
    let again = run_in(dir.path(), g);
    assert_eq!(again.computed(), Vec::<String>::new(), "a is cached; the finisher failed again");
    assert_eq!(again.events.iter().filter(|e| e.outcome == Outcome::Cached).count(), 1);
}

fn diagnostics(text: &str) -> String {
    let dir = tempfile::tempdir().unwrap();
    let p = write_graph(dir.path(), text);
    match load(&p, &registry(), &LoadOptions::default()) {
        Ok(_) => panic!("the graph should be rejected"),
        Err(d) => d.to_string().replace(&p.display().to_string(), "g.toml"),
    }
}

#[test]
fn wiring_a_finisher_like_an_ordinary_node_is_a_graph_error() {
    let d = diagnostics(
        "[nodes.a]\nop = \"test.source\"\n\
         [nodes.fin]\nop = \"test.finish\"\nin = { x = \"a.out\" }\n\
         [nodes.b]\nop = \"test.pass\"\nin = { in = \"fin.seen\" }\n",
    );
    assert_eq!(
        d,
        "g.toml:5:8: error[finisher]: node `fin` (op `test.finish`) is a finisher: it runs after every other node \
         and reads their outputs itself, so it takes no inputs; remove `x` from `in`\n\
         g.toml:8:13: error[finisher]: input `in` of node `b` takes `fin.seen`, an output of the finisher `fin` (op \
         `test.finish`), which runs after every other node; export it with [[export]] instead\n\
         2 problems found"
    );
    let d = diagnostics("[nodes.fin]\nop = \"test.bad_finish\"\n");
    assert_eq!(
        d,
        "g.toml:2:6: error[finisher]: op `test.bad_finish` of node `fin` is a finisher but declares input ports \
         (in): a finisher takes no inputs, it reads the run's outputs after every other node (a bug in the op)\n\
         1 problem found"
    );
}

#[test]
fn drawings_mark_finishers_and_put_them_last() {
    let dir = tempfile::tempdir().unwrap();
    let p = write_graph(dir.path(), "[nodes.aaa]\nop = \"test.finish\"\n[nodes.b]\nop = \"test.source\"\n");
    let g = load(&p, &registry(), &LoadOptions::default()).unwrap();
    assert_eq!(g.nodes.iter().map(|n| n.id.as_str()).collect::<Vec<_>>(), ["b", "aaa"]);
    let dot = faceflow_engine::dot::to_dot(&g);
    assert!(dot.contains("\"aaa\" [label=\"aaa\\ntest.finish\", style=dashed];"), "{dot}");
    assert!(dot.contains("\"b\" [label=\"b\\ntest.source\"];"), "{dot}");
    assert!(faceflow_engine::dot::to_mermaid(&g).contains("aaa[[\"aaa<br/><i>test.finish</i>\"]]"));
}
