//! A real `faceflow watch` process: edits rerun exactly what they change.

mod common;

use std::io::BufRead;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use common::*;

struct Watch {
    child: std::process::Child,
    lines: mpsc::Receiver<String>,
    seen: Vec<String>,
}

impl Watch {
    fn start(graph: &std::path::Path) -> Watch {
        let mut child = Command::new(env!("CARGO_BIN_EXE_faceflow"))
            .args(["watch", graph.to_str().unwrap(), "--debounce-ms", "150"])
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        let err = child.stderr.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for l in std::io::BufReader::new(err).lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        Watch { child, lines: rx, seen: Vec::new() }
    }

    /// Waits for a line containing `pat`; returns it.
    fn wait_for(&mut self, pat: &str) -> String {
        let deadline = Instant::now() + Duration::from_secs(30);
        while Instant::now() < deadline {
            if let Ok(l) = self.lines.recv_timeout(Duration::from_millis(100)) {
                self.seen.push(l.clone());
                if l.contains(pat) {
                    return l;
                }
            }
        }
        panic!("no line with `{pat}`; saw:\n{}", self.seen.join("\n"));
    }

    /// Asserts that no line containing `pat` arrives within `wait`.
    fn quiet_for(&mut self, pat: &str, wait: Duration) {
        let deadline = Instant::now() + wait;
        while Instant::now() < deadline {
            if let Ok(l) = self.lines.recv_timeout(Duration::from_millis(50)) {
                assert!(!l.contains(pat), "unexpected `{l}`; saw:\n{}", self.seen.join("\n"));
                self.seen.push(l);
            }
        }
    }
}

impl Drop for Watch {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn settle() {
    // Let the watcher arm before editing (and file mtimes move on).
    std::thread::sleep(Duration::from_millis(400));
}

#[test]
fn watch_reruns_only_what_an_edit_changes_and_survives_a_broken_edit() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(&dir.path().join("g.toml"), DIAMOND);
    write(&dir.path().join("notes.txt"), "unrelated");
    let mut w = Watch::start(&g);
    let first = w.wait_for("[watch] run 0:");
    assert!(first.contains("ok (8 computed"), "{first}");
    w.wait_for("[watch] watching");
    settle();

    // One parameter: that node and its descendants, nothing else.
    std::fs::write(&g, DIAMOND.replace("factor = 2.0", "factor = 2.5")).unwrap();
    let l = w.wait_for("[watch] run 1:");
    assert!(l.contains("ok (5 computed: a[s1], a[s2], b[s1], b[s2], both)"), "{l}");
    assert!(w.seen.iter().any(|s| s.contains("a[s1]: computed") && s.contains("parameter changed")), "{:?}", w.seen);
    w.wait_for("[watch] watching");
    settle();

    // A file no node reads: nothing reruns.
    std::fs::write(dir.path().join("notes.txt"), "edited").unwrap();
    w.quiet_for("[watch] run", Duration::from_millis(1200));

    // A broken edit prints its diagnostics and keeps watching.
    std::fs::write(&g, DIAMOND.replace("op = \"table.concat\"", "op = \"table.concta\"")).unwrap();
    let l = w.wait_for("error[unknown-op]");
    assert!(l.contains("g.toml:") && l.contains("did you mean `table.concat`?"), "{l}");
    w.wait_for("[watch] run 2: graph invalid");
    w.wait_for("[watch] watching");
    settle();

    // The fix runs again: every key is back to one already cached, so nothing computes.
    std::fs::write(&g, DIAMOND.replace("factor = 2.0", "factor = 2.5")).unwrap();
    let l = w.wait_for("[watch] run 3:");
    assert!(l.contains("ok (0 computed: nothing)"), "{l}");

    // Ctrl-C exits cleanly.
    settle();
    let pid = w.child.id().to_string();
    Command::new("kill").args(["-INT", &pid]).status().unwrap();
    w.wait_for("[watch] stopped");
    let status = w.child.wait().unwrap();
    assert!(status.success(), "{status}");
    // The cache is consistent afterwards.
    let cache = faceflow_engine::Cache::open(&dir.path().join(".faceflow/cache")).unwrap();
    for (key, _) in cache.list() {
        assert!(matches!(cache.lookup(&key), faceflow_engine::cache::Lookup::Hit(_)));
    }
}
