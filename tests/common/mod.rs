//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use faceflow_engine::record::RunRecord;
use faceflow_engine::{Cache, LoadOptions, Quiet, RunOptions, RunReport};

/// Loads and runs a graph with the library, as `faceflow run` does, and returns the
/// report (whose events say exactly which nodes were computed).
pub fn run(graph: &Path, overrides: &[&str], threads: usize) -> RunReport {
    run_in(graph, overrides, threads, &graph.parent().unwrap().join(".faceflow"))
}

/// Same with an explicit state folder (cache and run records).
pub fn run_in(graph: &Path, overrides: &[&str], threads: usize, state: &Path) -> RunReport {
    let reg = faceflow_nodes::registry();
    let g = faceflow_engine::load(
        graph,
        &reg,
        &LoadOptions { overrides: overrides.iter().map(|s| s.to_string()).collect() },
    )
    .unwrap_or_else(|d| panic!("{d}"));
    let runs = state.join("runs");
    let opts = RunOptions {
        threads,
        cache: Cache::open(&state.join("cache")).unwrap(),
        previous: RunRecord::latest(&runs, &g.name),
        runs_dir: Some(runs),
        progress: &Quiet,
        exports: true,
        executor: Default::default(),
    };
    faceflow_engine::run(&g, &reg, &opts)
}

/// Writes a file, creating folders.
pub fn write(path: &Path, text: &str) -> PathBuf {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
    path.to_path_buf()
}

/// blake3 of a file.
pub fn file_hash(path: &Path) -> String {
    blake3::hash(&std::fs::read(path).unwrap()).to_hex().to_string()
}

/// Every file of every cache entry.
pub fn entry_files(cache: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for shard in std::fs::read_dir(cache.join("entries")).unwrap().flatten() {
        for e in std::fs::read_dir(shard.path()).unwrap().flatten() {
            for f in std::fs::read_dir(e.path()).unwrap().flatten() {
                out.push(f.path());
            }
        }
    }
    out.sort();
    out
}

/// A small graph used by several tests:
/// gen -> a -> b, gen -> c, (b, c) -> both, exported.
pub const DIAMOND: &str = r#"
[graph]
name = "diamond"

[nodes.gen]
op = "table.synthetic"
subjects = ["s1", "s2"]
frames = 8
dims = 3

[nodes.a]
op = "table.scale"
in = { features = "gen.features" }
factor = 2.0

[nodes.b]
op = "table.scale"
in = { features = "a.features" }
offset = 1.0

[nodes.c]
op = "table.scale"
in = { features = "gen.features" }
factor = -1.0

[nodes.both]
op = "table.concat"
in = { a = "b.features", b = "c.features" }

[[export]]
from = "both.table"
path = "out/both.arrow"

[[export]]
from = "both.table"
path = "out/both.parquet"
"#;
