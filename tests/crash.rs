//! Crash consistency: `faceflow run` killed at many points of a real run, then rerun.
//! Every rerun must finish with outputs bit-identical to an uninterrupted run, and no
//! cache entry may ever be partial (`faceflow cache verify` clean, every entry folder
//! whole).
//!
//! Kill points are of two sorts: SIGKILL at time offsets spread over the run, and the
//! fault hook `FACEFLOW_FAULT_WRITE=kill@N`, which makes the process die just before
//! its N-th cache file write (so between any two files of an entry, and between the
//! last port file and the manifest). `FACEFLOW_CRASH_GRAPH=path` runs the same harness
//! on another graph (docs/reliability.md has the figures of a larger run).

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;

/// The graph: the learning stage on ground-truth sequences (synth.truth, normalize,
/// embed.lle, manifold.unify, fit.grbf, style.svd), made smaller so that one run takes
/// about a second in release. Paths to the shipped data are made absolute.
fn graph_text() -> String {
    if let Ok(p) = std::env::var("FACEFLOW_CRASH_GRAPH") {
        let p = std::fs::canonicalize(p).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        let parent = p.parent().unwrap().parent().unwrap().display().to_string();
        return text.replace("\"../", &format!("\"{parent}/"));
    }
    let data = std::fs::canonicalize("datasets").unwrap().display().to_string();
    std::fs::read_to_string("graphs/learn-small.toml")
        .unwrap()
        .replace("\"../datasets", &format!("\"{data}"))
        .replace("frames = 60", "frames = 40")
}

struct Setup {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

impl Setup {
    fn new() -> Setup {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        Setup { _dir: dir, root }
    }
    /// A fresh copy of the graph in its own folder (state and exports next to it).
    fn graph(&self, name: &str) -> PathBuf {
        write(&self.root.join(name).join("g.toml"), &graph_text())
    }
}

fn faceflow() -> Command {
    Command::new(env!("CARGO_BIN_EXE_faceflow"))
}

fn cache_of(g: &Path) -> PathBuf {
    g.parent().unwrap().join(".faceflow/cache")
}

/// Everything a run produced: each export's bytes' hash and, for every cache entry,
/// its ports' checksums.
#[derive(Debug, PartialEq)]
struct Outputs {
    exports: BTreeMap<String, String>,
    entries: BTreeMap<String, Vec<(String, String)>>,
}

fn outputs(g: &Path) -> Outputs {
    let out = g.parent().unwrap().join("out");
    let mut exports = BTreeMap::new();
    for e in std::fs::read_dir(&out).unwrap().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.contains(".tmp") {
            // The temporary file of an export a killed run was writing: never read as
            // an output (exports are renamed into place whole).
            continue;
        }
        exports.insert(name, file_hash(&e.path()));
    }
    let cache = faceflow_engine::Cache::open(&cache_of(g)).unwrap();
    let mut entries = BTreeMap::new();
    for (key, m) in cache.list() {
        let m = m.unwrap_or_else(|| panic!("entry {key} has no readable manifest"));
        entries.insert(key, m.ports.iter().map(|(p, e)| (p.clone(), e.blake3.clone())).collect());
    }
    Outputs { exports, entries }
}

/// No entry is partial: every entry folder has its manifest and verifies, with the
/// library and with `faceflow cache verify`.
fn assert_whole(g: &Path, when: &str) {
    let cache = faceflow_engine::Cache::open(&cache_of(g)).unwrap();
    for (key, m) in cache.list() {
        assert!(m.is_some(), "{when}: entry folder {key} without a manifest");
        assert!(matches!(cache.lookup(&key), faceflow_engine::cache::Lookup::Hit(_)), "{when}: entry {key} corrupt");
    }
    let out = faceflow().args(["cache", "verify"]).arg(cache_of(g)).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && text.contains(" 0 corrupt"), "{when}: cache verify: {text}");
}

fn run_to_end(g: &Path, when: &str) {
    let out = faceflow().args(["run", "-j", "2"]).arg(g).output().unwrap();
    assert!(out.status.success(), "{when}: the rerun failed: {}", String::from_utf8_lossy(&out.stderr));
}

/// Starts a run and SIGKILLs it after `delay`; returns whether it was still running.
fn kill_after(g: &Path, delay: Duration) -> bool {
    let mut child = faceflow().args(["run", "-j", "2"]).arg(g).stderr(Stdio::null()).spawn().unwrap();
    std::thread::sleep(delay);
    let alive = child.try_wait().unwrap().is_none();
    let _ = child.kill();
    let _ = child.wait();
    alive
}

/// Runs with the fault hook killing the process before its `n`-th cache write; returns
/// whether it died there.
fn kill_at_write(g: &Path, n: usize) -> bool {
    let st = faceflow()
        .args(["run", "-j", "2"])
        .arg(g)
        .env("FACEFLOW_FAULT_WRITE", format!("kill@{n}"))
        .stderr(Stdio::null())
        .status()
        .unwrap();
    !st.success()
}

fn clean(g: &Path) {
    let d = g.parent().unwrap();
    let _ = std::fs::remove_dir_all(d.join(".faceflow"));
    let _ = std::fs::remove_dir_all(d.join("out"));
}

#[test]
fn killed_runs_rerun_to_bit_identical_outputs_and_never_leave_a_partial_entry() {
    let s = Setup::new();
    // The uninterrupted run.
    let reference = s.graph("reference");
    let t0 = Instant::now();
    run_to_end(&reference, "reference");
    let mut wall = t0.elapsed();
    let want = outputs(&reference);
    // The time offsets are spread over the shorter of two uninterrupted runs (the
    // machine's load varies; a slow first run would put late offsets after the end).
    let again = s.graph("reference-2");
    let t1 = Instant::now();
    run_to_end(&again, "second reference");
    wall = wall.min(t1.elapsed());
    assert_eq!(outputs(&again), want, "two uninterrupted runs agree");
    let writes = want.entries.values().map(|p| p.len() + 1).sum::<usize>();
    assert!(want.entries.len() >= 5, "a graph of several nodes: {:?}", want.entries.keys());

    let g = s.graph("killed");
    let mut tried = 0;
    let mut died = 0;

    // 1. The fault hook: death just before every cache file write of the run.
    // Every second write by default (alternately a port file and a manifest of the
    // sequence); FACEFLOW_CRASH_WRITE_STEP=1 tries every one.
    let step = std::env::var("FACEFLOW_CRASH_WRITE_STEP").ok().and_then(|s| s.parse().ok()).unwrap_or(2);
    for n in (1..=writes).step_by(step) {
        clean(&g);
        tried += 1;
        if kill_at_write(&g, n) {
            died += 1;
        }
        let when = format!("killed before cache write {n} of {writes}");
        assert_whole(&g, &when);
        run_to_end(&g, &when);
        assert_eq!(outputs(&g), want, "{when}");
        assert_whole(&g, &when);
    }
    assert_eq!(died, tried, "the hook killed {died} of {tried} runs");
    let write_points = tried;

    // 2. SIGKILL at offsets spread over the run.
    let points: u32 = std::env::var("FACEFLOW_CRASH_POINTS").ok().and_then(|s| s.parse().ok()).unwrap_or(10);
    let mut alive = 0;
    for i in 0..points {
        clean(&g);
        let at = wall.mul_f64((f64::from(i) + 0.5) / f64::from(points));
        tried += 1;
        if kill_after(&g, at) {
            alive += 1;
        }
        let when = format!("SIGKILL at {} ms of {} ms", at.as_millis(), wall.as_millis());
        assert_whole(&g, &when);
        run_to_end(&g, &when);
        assert_eq!(outputs(&g), want, "{when}");
    }
    assert!(alive >= points / 4, "only {alive} of {points} runs were still going when killed");

    // 3. Repeated crashes on one cache, each run getting a little further, then a rerun.
    clean(&g);
    for i in 1..=5u32 {
        tried += 1;
        kill_after(&g, wall.mul_f64(f64::from(i) * 0.3));
        assert_whole(&g, &format!("chained kill {i}"));
    }
    run_to_end(&g, "after five chained kills");
    assert_eq!(outputs(&g), want, "after five chained kills");

    eprintln!(
        "crash consistency: {tried} kill points ({write_points} of the {writes} cache writes, {points} time offsets over a {} ms run of which {alive} found it still running, 5 chained), all reruns bit-identical",
        wall.as_millis()
    );
}
