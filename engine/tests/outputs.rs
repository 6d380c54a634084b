//! The engine checks every output against its declared kind and never caches a
//! failed or ill-formed result. Ops here are defined by the test itself: the engine
//! knows no faceflow op.

use std::sync::Arc;

use arrow_array::{Float64Array, RecordBatch, StringArray, UInt32Array};
use arrow_schema::{DataType, Field, Schema};
use faceflow_engine::*;

struct Emit {
    name: &'static str,
    frame_type: DataType,
}

impl Op for Emit {
    fn name(&self) -> &'static str {
        self.name
    }
    fn doc(&self) -> &'static str {
        "test op"
    }
    fn version(&self) -> u32 {
        1
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("out", "rows", "rows")]
    }
    fn run(&self, _ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        let frame: Arc<dyn arrow_array::Array> = match self.frame_type {
            DataType::UInt32 => Arc::new(UInt32Array::from(vec![0u32, 1])),
            _ => Arc::new(Float64Array::from(vec![0.0, 1.0])),
        };
        let schema = Schema::new(vec![
            Field::new("subject", DataType::Utf8, false),
            Field::new("frame", self.frame_type.clone(), false),
        ]);
        let b =
            RecordBatch::try_new(Arc::new(schema), vec![Arc::new(StringArray::from(vec!["s", "s"])), frame]).unwrap();
        Ok(Outputs::from([("out".to_string(), b)]))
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
        Err(OpError::new("the input file frames.csv has no column `u`"))
    }
}

struct Panics;
impl Op for Panics {
    fn name(&self) -> &'static str {
        "test.panics"
    }
    fn doc(&self) -> &'static str {
        "panics"
    }
    fn version(&self) -> u32 {
        1
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("out", "rows", "rows")]
    }
    fn run(&self, _ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        panic!("index out of bounds")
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
    r.add(Arc::new(Emit { name: "test.good", frame_type: DataType::UInt32 }));
    r.add(Arc::new(Emit { name: "test.bad", frame_type: DataType::Float64 }));
    r.add(Arc::new(Fails));
    r.add(Arc::new(Panics));
    r
}

fn run_graph(text: &str) -> (RunReport, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("g.toml");
    std::fs::write(&p, text).unwrap();
    let reg = registry();
    let g = load(&p, &reg, &LoadOptions::default()).unwrap_or_else(|d| panic!("{d}"));
    let opts = RunOptions {
        threads: 2,
        cache: Cache::open(&dir.path().join("cache")).unwrap(),
        runs_dir: None,
        previous: None,
        progress: &Quiet,
        exports: true,
        executor: Default::default(),
    };
    (run(&g, &reg, &opts), dir)
}

#[test]
fn an_output_that_does_not_match_its_kind_fails_the_node_and_is_not_cached() {
    let (r, dir) = run_graph("[nodes.x]\nop = \"test.bad\"\n[nodes.y]\nop = \"test.good\"\n");
    assert_eq!(r.failures.len(), 1);
    let (node, msg) = &r.failures[0];
    assert_eq!(node, "x");
    assert!(msg.contains("output `out` does not match kind `rows`: column `frame` has type Float64"), "{msg}");
    let cache = Cache::open(&dir.path().join("cache")).unwrap();
    let ops: Vec<String> = cache.list().into_iter().filter_map(|e| e.1).map(|m| m.op).collect();
    assert_eq!(ops, ["test.good"]);
}

#[test]
fn op_errors_and_panics_name_the_node_and_nothing_is_cached() {
    let (r, dir) = run_graph("[nodes.f]\nop = \"test.fails\"\n[nodes.p]\nop = \"test.panics\"\n");
    let mut f = r.failures.clone();
    f.sort();
    assert!(
        f[0].1.contains("node `f` (op `test.fails`) failed: the input file frames.csv has no column `u`"),
        "{:?}",
        f[0]
    );
    assert!(f[1].1.contains("internal error (a bug in op `test.panics`): index out of bounds"), "{:?}", f[1]);
    let cache = Cache::open(&dir.path().join("cache")).unwrap();
    assert!(cache.list().is_empty());
}

#[test]
fn a_full_disk_fails_the_run_cleanly_and_leaves_the_cache_consistent() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("g.toml");
    std::fs::write(&p, "[nodes.a]\nop = \"test.good\"\n").unwrap();
    let reg = registry();
    let g = load(&p, &reg, &LoadOptions::default()).unwrap();
    let hook: faceflow_engine::cache::WriteHook = Arc::new(|path: &std::path::Path| {
        if path.extension().is_some_and(|e| e == "json") {
            Err(std::io::Error::new(std::io::ErrorKind::StorageFull, "No space left on device"))
        } else {
            Ok(())
        }
    });
    let cache = Cache::open(&dir.path().join("cache")).unwrap().with_write_hook(hook);
    let opts = RunOptions {
        threads: 1,
        cache,
        runs_dir: None,
        previous: None,
        progress: &Quiet,
        exports: true,
        executor: Default::default(),
    };
    let r = run(&g, &reg, &opts);
    assert_eq!(r.failures.len(), 1);
    assert!(r.failures[0].1.contains("No space left on device"), "{:?}", r.failures);
    let cache = Cache::open(&dir.path().join("cache")).unwrap();
    assert!(cache.list().is_empty(), "no entry left behind");
    assert_eq!(std::fs::read_dir(dir.path().join("cache/tmp")).unwrap().count(), 0, "no temporary left behind");
    // A later run with room computes it.
    let opts = RunOptions {
        threads: 1,
        cache,
        runs_dir: None,
        previous: None,
        progress: &Quiet,
        exports: true,
        executor: Default::default(),
    };
    assert!(run(&g, &reg, &opts).ok());
}
