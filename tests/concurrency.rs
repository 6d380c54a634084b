//! Concurrency: several `faceflow run` processes on overlapping graphs share one cache
//! folder at once. All finish with the outputs a solo run gives, and each cache key is
//! computed exactly once over all processes (the per-key lock makes the others wait
//! and reuse the entry).

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use common::*;

fn faceflow() -> Command {
    Command::new(env!("CARGO_BIN_EXE_faceflow"))
}

/// The diamond graph, big enough that nodes overlap in time, with one variation.
fn variant(v: usize) -> String {
    let base = DIAMOND.replace("frames = 8", "frames = 30000");
    match v {
        0 => base,
        1 => base.replace("factor = -1.0", "factor = -3.0"),
        2 => base.replace("offset = 1.0", "offset = 5.0"),
        _ => unreachable!(),
    }
}

/// Distinct keys over the three variants: gen 1, a 2 (per subject), b 2 x 2, c 2 x 2,
/// both 3.
const DISTINCT_KEYS: usize = 14;

fn exports(dir: &Path) -> BTreeMap<String, String> {
    ["out/both.arrow", "out/both.parquet"].iter().map(|f| (f.to_string(), file_hash(&dir.join(f)))).collect()
}

fn computed_lines(stderr: &str) -> usize {
    stderr.lines().filter(|l| l.contains(": computed in")).count()
}

#[test]
fn six_processes_on_overlapping_graphs_share_one_cache_and_compute_each_key_once() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    // Solo references, each with its own cache.
    let mut want = Vec::new();
    for v in 0..3 {
        let g = write(&root.join(format!("solo{v}/g.toml")), &variant(v));
        let out = faceflow().args(["run", "-j", "2"]).arg(&g).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        want.push(exports(g.parent().unwrap()));
    }
    // Six processes (each variant twice) on one cache, started together.
    let cache = root.join("shared-cache");
    let graphs: Vec<(usize, PathBuf)> =
        (0..6).map(|i| (i % 3, write(&root.join(format!("p{i}/g.toml")), &variant(i % 3)))).collect();
    let children: Vec<_> = graphs
        .iter()
        .map(|(_, g)| {
            faceflow()
                .args(["run", "-j", "1", "--cache"])
                .arg(&cache)
                .arg(g)
                .stderr(Stdio::piped())
                .stdout(Stdio::null())
                .spawn()
                .unwrap()
        })
        .collect();
    let mut total_computed = 0;
    let mut log = String::new();
    for ((v, g), child) in graphs.iter().zip(children) {
        let out = child.wait_with_output().unwrap();
        let text = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(out.status.success(), "{}: {text}", g.display());
        assert_eq!(exports(g.parent().unwrap()), want[*v], "outputs of {}", g.display());
        total_computed += computed_lines(&text);
        log.push_str(&text);
    }
    let c = faceflow_engine::Cache::open(&cache).unwrap();
    let entries = c.list();
    assert_eq!(entries.len(), DISTINCT_KEYS, "entries in the shared cache");
    assert!(entries.iter().all(|(_, m)| m.is_some()));
    // No duplicated work: one computation per key over all six processes.
    assert_eq!(total_computed, DISTINCT_KEYS, "computations over all processes:\n{log}");
    let verify = faceflow().args(["cache", "verify"]).arg(&cache).output().unwrap();
    assert!(verify.status.success(), "{}", String::from_utf8_lossy(&verify.stdout));
    // The run records agree: every node of every process is computed or cached, and
    // each key is reported computed by at most one record.
    let mut computed_keys: BTreeMap<String, usize> = BTreeMap::new();
    for (_, g) in &graphs {
        let runs = g.parent().unwrap().join(".faceflow/runs");
        let records = faceflow_engine::record::RunRecord::all(&runs);
        assert_eq!(records.len(), 1, "one record in {}", runs.display());
        for n in &records[0].nodes {
            assert!(n.error.is_none(), "{}: {:?}", n.node, n.error);
            if n.outcome == faceflow_engine::Outcome::Computed && n.partitions.is_empty() {
                *computed_keys.entry(n.key.clone()).or_default() += 1;
            }
        }
    }
    assert!(computed_keys.values().all(|&n| n == 1), "{computed_keys:?}");
    eprintln!("concurrency: 6 processes, {DISTINCT_KEYS} distinct keys, {total_computed} computations in all");
}

#[test]
fn run_records_of_simultaneous_runs_never_overwrite_each_other() {
    // Many runs of one graph that write their records into one folder at once.
    let tmp = tempfile::tempdir().unwrap();
    let g = write(&tmp.path().join("g.toml"), DIAMOND);
    let out = faceflow().arg("run").arg(&g).output().unwrap();
    assert!(out.status.success());
    let children: Vec<_> = (0..8)
        .map(|_| faceflow().args(["run", "--no-export"]).arg(&g).stderr(Stdio::null()).spawn().unwrap())
        .collect();
    for mut c in children {
        assert!(c.wait().unwrap().success());
    }
    let runs = tmp.path().join(".faceflow/runs");
    let names: Vec<String> =
        std::fs::read_dir(&runs).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(faceflow_engine::record::RunRecord::all(&runs).len(), 9, "{names:?}");
    assert!(names.iter().all(|n| n.ends_with(".json")), "{names:?}");
}
