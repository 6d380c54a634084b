//! Engine overhead: validating and running a generated graph of 1,000 small nodes,
//! cold (empty cache) and fully cached. Target: the fully cached rerun under 1 s.

use std::path::Path;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use faceflow_engine::{Cache, LoadOptions, Quiet, RunOptions};

const NODES: usize = 1000;

/// A root generator and 999 per-subject scale nodes, each reading one of the earlier
/// nodes (a wide, deep DAG).
fn graph_text() -> String {
    let mut s = String::from("[graph]\nname = \"bench\"\n\n[nodes.n0]\nop = \"table.synthetic\"\nsubjects = [\"s1\", \"s2\"]\nframes = 4\ndims = 3\n");
    for i in 1..NODES {
        let parent = (i * 7919) % i;
        s.push_str(&format!(
            "\n[nodes.n{i}]\nop = \"table.scale\"\nin = {{ features = \"n{parent}.features\" }}\nfactor = {}.5\n",
            i % 13
        ));
    }
    s
}

fn run(dir: &Path, reg: &faceflow_engine::Registry) {
    let g = faceflow_engine::load(&dir.join("g.toml"), reg, &LoadOptions::default()).unwrap();
    let opts = RunOptions {
        threads: 2,
        cache: Cache::open(&dir.join("cache")).unwrap(),
        runs_dir: None,
        previous: None,
        progress: &Quiet,
        exports: false,
        executor: Default::default(),
    };
    let r = faceflow_engine::run(&g, reg, &opts);
    assert!(r.ok());
}

fn bench(c: &mut Criterion) {
    let reg = faceflow_nodes::registry();
    let text = graph_text();
    let mut group = c.benchmark_group("engine_1000_nodes");
    group.sample_size(10);

    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("g.toml"), &text).unwrap();
    group.bench_function("validate", |b| {
        b.iter(|| faceflow_engine::load(&dir.path().join("g.toml"), &reg, &LoadOptions::default()).unwrap())
    });

    group.bench_function("run_cold", |b| {
        b.iter_batched(
            || {
                let d = tempfile::tempdir().unwrap();
                std::fs::write(d.path().join("g.toml"), &text).unwrap();
                d
            },
            |d| run(d.path(), &reg),
            BatchSize::PerIteration,
        )
    });

    run(dir.path(), &reg);
    group.bench_function("run_fully_cached", |b| b.iter(|| run(dir.path(), &reg)));
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
