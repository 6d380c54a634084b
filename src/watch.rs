//! `faceflow watch`: rerun a graph whenever its files or inputs change.
//!
//! The engine does no watching; this module drives `load` and `run` from file-system
//! events (notify, debounced). It watches the graph file, every included file, and
//! every file or folder a loader reads. A broken edit prints its diagnostics and keeps
//! watching; the next good edit runs.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::time::Duration;

use anyhow::{Context, Result};
use faceflow_engine::{LoadOptions, Registry};
use notify::RecursiveMode;

/// What the watcher needs to run a graph once.
pub trait Runner {
    /// Loads and runs the graph; returns the files and folders to watch.
    fn run_once(&mut self, reg: &Registry, cycle: usize) -> BTreeSet<PathBuf>;
}

/// Watches until Ctrl-C. `debounce` is how long changes are gathered before a rerun.
pub fn watch(graph: &Path, reg: &Registry, debounce: Duration, mut runner: impl Runner) -> Result<()> {
    let stop = crate::interrupt::flag()?;
    let (tx, rx) = mpsc::channel();
    let mut debouncer =
        notify_debouncer_full::new_debouncer(debounce, None, tx).context("starting the file watcher")?;
    let mut watched: BTreeSet<PathBuf> = BTreeSet::new();
    let mut cycle = 0usize;
    let mut wanted = runner.run_once(reg, cycle);
    loop {
        // Watch folders, not files: editors often save by writing a new file and renaming
        // it over the old one, which a watch on the old file would miss.
        let mut dirs: BTreeSet<(PathBuf, RecursiveMode)> = BTreeSet::new();
        for p in &wanted {
            if p.is_dir() {
                dirs.insert((p.clone(), RecursiveMode::Recursive));
            } else if let Some(parent) = p.parent() {
                let parent = if parent.as_os_str().is_empty() { Path::new(".") } else { parent };
                dirs.insert((parent.to_path_buf(), RecursiveMode::NonRecursive));
            }
        }
        let now: BTreeSet<PathBuf> = dirs.iter().map(|d| d.0.clone()).collect();
        for old in watched.difference(&now) {
            let _ = debouncer.unwatch(old);
        }
        for (d, mode) in &dirs {
            if !watched.contains(d) {
                debouncer.watch(d, *mode).with_context(|| format!("watching {}", d.display()))?;
            }
        }
        watched = now;
        let canon: BTreeSet<PathBuf> = wanted.iter().filter_map(|p| p.canonicalize().ok()).collect();
        eprintln!("[watch] watching {} path(s) of {}; Ctrl-C to stop", wanted.len(), graph.display());
        // Wait for a relevant change.
        let mut changed: BTreeSet<PathBuf> = BTreeSet::new();
        while changed.is_empty() {
            if stop.load(Ordering::SeqCst) {
                eprintln!("[watch] stopped");
                return Ok(());
            }
            let events = match rx.recv_timeout(Duration::from_millis(200)) {
                Ok(Ok(events)) => events,
                Ok(Err(errors)) => {
                    for e in errors {
                        eprintln!("[watch] watcher error: {e}");
                    }
                    continue;
                }
                Err(mpsc::RecvTimeoutError::Timeout) => continue,
                Err(mpsc::RecvTimeoutError::Disconnected) => return Ok(()),
            };
            for ev in events {
                if ev.event.kind.is_access() {
                    continue;
                }
                for p in &ev.event.paths {
                    if is_relevant(p, &wanted, &canon) {
                        changed.insert(p.clone());
                    }
                }
            }
        }
        cycle += 1;
        let list: Vec<String> = changed.iter().map(|p| p.display().to_string()).collect();
        eprintln!("[watch] change in {}", list.join(", "));
        wanted = runner.run_once(reg, cycle);
    }
}

fn is_relevant(p: &Path, wanted: &BTreeSet<PathBuf>, canon: &BTreeSet<PathBuf>) -> bool {
    // The engine's own state never triggers a rerun.
    if p.components().any(|c| c.as_os_str() == ".faceflow") {
        return false;
    }
    let pc = p.canonicalize().unwrap_or_else(|_| p.to_path_buf());
    wanted.iter().any(|w| p == w || p.starts_with(w))
        || canon.iter().any(|w| pc == *w || pc.starts_with(w) || p.starts_with(w))
        || wanted.iter().any(|w| {
            w.file_name().is_some()
                && p.file_name() == w.file_name()
                && p.parent().and_then(|x| x.canonicalize().ok()) == w.parent().and_then(|x| x.canonicalize().ok())
        })
}

/// Loads the graph (keeping the files it managed to read when it is broken).
pub fn graph_files(
    graph: &Path,
    reg: &Registry,
    opts: &LoadOptions,
) -> (Option<faceflow_engine::Graph>, BTreeSet<PathBuf>) {
    match faceflow_engine::load(graph, reg, opts) {
        Ok(g) => {
            let mut set: BTreeSet<PathBuf> = g.files.iter().cloned().collect();
            for n in &g.nodes {
                set.extend(n.reads.iter().cloned());
            }
            (Some(g), set)
        }
        Err(d) => {
            eprintln!("{d}");
            let mut set: BTreeSet<PathBuf> = d.0.iter().map(|x| x.loc.file.clone()).filter(|f| f.exists()).collect();
            set.insert(graph.to_path_buf());
            (None, set)
        }
    }
}
