//! What the Slurm executor builds on, without Slurm: resource requests (op defaults,
//! graph overrides) and `run_task`, which computes one unit from the entries a
//! coordinator names, under the key the coordinator computed and no other.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{RecordBatch, StringArray, UInt32Array};
use arrow_schema::{DataType, Field, Schema};
use faceflow_engine::exec::InputSpec;
use faceflow_engine::*;

fn rows(subjects: &[&str], frames: &[u32]) -> RecordBatch {
    let schema =
        Schema::new(vec![Field::new("subject", DataType::Utf8, false), Field::new("frame", DataType::UInt32, false)]);
    RecordBatch::try_new(
        Arc::new(schema),
        vec![Arc::new(StringArray::from(subjects.to_vec())), Arc::new(UInt32Array::from(frames.to_vec()))],
    )
    .unwrap()
}

/// Three subjects, two rows each.
struct Source;

impl Op for Source {
    fn name(&self) -> &'static str {
        "test.source"
    }
    fn doc(&self) -> &'static str {
        "test source"
    }
    fn version(&self) -> u32 {
        1
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("out", "rows", "rows")]
    }
    fn run(&self, _ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        Ok(Outputs::from([("out".to_string(), rows(&["a", "a", "b", "b", "c", "c"], &[0, 1, 0, 1, 0, 1]))]))
    }
}

/// Per subject, adding `add` to every frame; asks a cluster for 4 CPUs and 16 GiB.
struct Heavy;

impl Op for Heavy {
    fn name(&self) -> &'static str {
        "test.heavy"
    }
    fn doc(&self) -> &'static str {
        "per-subject op with its own resource request"
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![ParamDecl::new("add", ParamTy::Int { min: Some(0), max: None }, 0, "added to every frame")]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("data", "rows", "split by subject")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("out", "rows", "rows")]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn resources(&self) -> Resources {
        Resources { cpus: 4, memory_mb: 16 * 1024, time_min: 240 }
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let d = inputs.get("data")?;
        let add = ctx.params.i64("add")? as u32;
        let s = ctx.partition.unwrap_or("none");
        let frames: Vec<u32> = (0..d.num_rows() as u32).map(|f| f + add).collect();
        Ok(Outputs::from([("out".to_string(), rows(&vec![s; frames.len()], &frames))]))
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
    r.add(Arc::new(Heavy));
    r
}

const GRAPH: &str = "[nodes.src]\nop = \"test.source\"\n\
    [nodes.h]\nop = \"test.heavy\"\nin = { data = \"src.out\" }\nadd = 10\n\
    [nodes.light]\nop = \"test.heavy\"\nin = { data = \"src.out\" }\nresources = { cpus = 1, time = \"0:30:00\" }\n";

fn load(path: &Path, overrides: &[&str]) -> Graph {
    let opts = LoadOptions { overrides: overrides.iter().map(|s| s.to_string()).collect() };
    faceflow_engine::load(path, &registry(), &opts).unwrap_or_else(|d| panic!("{d}"))
}

fn node<'a>(g: &'a Graph, id: &str) -> &'a graph::Node {
    g.nodes.iter().find(|n| n.id == id).unwrap()
}

#[test]
fn resource_requests_come_from_the_op_and_the_graph_overrides_them_key_by_key() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("g.toml");
    std::fs::write(&p, GRAPH).unwrap();
    let g = load(&p, &[]);
    assert_eq!(node(&g, "src").resources, Resources::DEFAULT);
    assert_eq!(node(&g, "h").resources, Resources { cpus: 4, memory_mb: 16384, time_min: 240 });
    assert_eq!(node(&g, "light").resources, Resources { cpus: 1, memory_mb: 16384, time_min: 30 });
    let g2 = load(&p, &["h.resources.memory=\"1G\"", "light.resources={ cpus = 2 }"]);
    assert_eq!(node(&g2, "h").resources.memory_mb, 1024);
    assert_eq!(node(&g2, "light").resources, Resources { cpus: 2, memory_mb: 16384, time_min: 30 });
    // An including file overrides an included node's request key by key.
    let inc = dir.path().join("variant.toml");
    std::fs::write(
        &inc,
        "[graph]\ninclude = [\"g.toml\"]\nexecutor = \"slurm\"\n[nodes.light]\nresources = { time = 5 }\n",
    )
    .unwrap();
    let g3 = load(&inc, &[]);
    assert_eq!(node(&g3, "light").resources, Resources { cpus: 1, memory_mb: 16384, time_min: 5 });
    assert_eq!(g3.executor, Some(ExecutorKind::Slurm));
    assert_eq!(g.executor, None);
    // None of it is part of the graph's hash.
    assert_eq!(g.hash, g2.hash);
    assert_eq!(g.hash, g3.hash);
}

#[test]
fn a_task_computes_exactly_its_unit_under_the_coordinators_key() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("g.toml");
    std::fs::write(&p, GRAPH).unwrap();
    let reg = registry();
    let g = load(&p, &[]);
    let cache = Cache::open(&dir.path().join("cache")).unwrap();
    let opts = RunOptions {
        threads: 2,
        cache: cache.clone(),
        runs_dir: None,
        previous: None,
        progress: &Quiet,
        exports: false,
        executor: Executor::Local,
    };
    let report = faceflow_engine::run(&g, &reg, &opts);
    assert!(report.ok(), "{:?}", report.failures);
    let rec = |id: &str| report.record.nodes.iter().find(|n| n.node == id).unwrap().clone();
    let (src, h) = (rec("src"), rec("h"));
    let keys: BTreeMap<String, String> = h.partitions.iter().cloned().collect();
    let want = cache.load(&manifest(&cache, &keys["b"]), "out").unwrap();

    // The spec a coordinator would write for `h`: its input's single whole entry.
    let spec = TaskSpec {
        node: "h".into(),
        inputs: BTreeMap::from([(
            "data".to_string(),
            InputSpec { from: "src.out".into(), partitioned: false, entries: vec![(None, src.key.clone())] },
        )]),
    };
    let task = |partition: &str, key: &str| run_task(&g, &reg, &cache, &spec, Some(partition), key, 1);
    // Entry present: nothing to do.
    assert_eq!(task("b", &keys["b"]), Ok(TaskOutcome::Cached));
    // Entry gone: computed again, bit for bit the same, and nothing else is touched.
    cache.remove(&keys["b"]);
    let before: Vec<String> = cache.list().into_iter().map(|(k, _)| k).collect();
    assert!(matches!(task("b", &keys["b"]), Ok(TaskOutcome::Computed { .. })));
    let after: Vec<String> = cache.list().into_iter().map(|(k, _)| k).collect();
    assert_eq!(after.len(), before.len() + 1);
    assert_eq!(cache.load(&manifest(&cache, &keys["b"]), "out").unwrap(), want);
    // Another key (a changed graph, say) is refused before anything runs.
    let err = task("c", &keys["b"]).unwrap_err();
    assert!(err.contains("node `h[c]`") && err.contains("is not the one submitted"), "{err}");
    let err = task("z", &keys["b"]).unwrap_err();
    assert!(err.contains("has no partition z; it has: a, b, c"), "{err}");
    // The graph changed under the task: a parameter (the key differs) or the wiring.
    let g2 = load(&p, &["h.add=11"]);
    let err = run_task(&g2, &reg, &cache, &spec, Some("a"), &keys["a"], 1).unwrap_err();
    assert!(err.contains("is not the one submitted"), "{err}");
    let rewired = TaskSpec { inputs: BTreeMap::new(), ..spec.clone() };
    let err = run_task(&g, &reg, &cache, &rewired, Some("a"), &keys["a"], 1).unwrap_err();
    assert!(err.contains("graph file changed since this task was submitted"), "{err}");
    // An input entry missing from the cache is named.
    cache.remove(&src.key);
    let err = task("a", &keys["a"]).unwrap_err();
    assert!(err.contains("input `data` (`src.out`): entry") && err.contains("is not in the cache"), "{err}");
}

fn manifest(cache: &Cache, key: &str) -> cache::Manifest {
    cache.manifest(key).unwrap().expect("entry present")
}
