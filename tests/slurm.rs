//! The Slurm executor against a real Slurm: a single-node cluster on this machine
//! (`tools/slurm/start-local-cluster.sh`, which `.ci/run` calls before the tests).
//!
//! Without Slurm these tests print a notice and pass, unless `FACEFLOW_SLURM_TESTS` is
//! set (`.ci/run` sets it to `require`): then a missing or broken cluster fails them.

mod common;

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::*;

fn faceflow() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_faceflow"));
    // Notice a task that died without a status file quickly.
    c.env("FACEFLOW_SLURM_SQUEUE_S", "1").env("FACEFLOW_SLURM_GRACE_S", "1");
    c
}

/// Whether a cluster answers; panics when one is required and does not.
fn slurm_ready(test: &str) -> bool {
    let required = std::env::var_os("FACEFLOW_SLURM_TESTS").is_some();
    let problem = match Command::new("sinfo").args(["--noheader", "--format=%T"]).output() {
        Err(e) => Some(format!("cannot run sinfo: {e}")),
        Ok(o) if !o.status.success() => Some(format!("sinfo failed: {}", String::from_utf8_lossy(&o.stderr).trim())),
        Ok(o) => {
            let states = String::from_utf8_lossy(&o.stdout).to_string();
            let up = states.lines().any(|s| ["idle", "mixed", "allocated", "completing"].contains(&s.trim()));
            (!up).then(|| format!("no node is up (sinfo: {})", states.trim()))
        }
    };
    match problem {
        None => true,
        Some(p) if required => {
            panic!(
                "{test}: FACEFLOW_SLURM_TESTS is set but Slurm is not usable: {p} (tools/slurm/start-local-cluster.sh)"
            )
        }
        Some(p) => {
            eprintln!(
                "NOTICE: {test} skipped: {p}; run tools/slurm/start-local-cluster.sh (as root) to test against Slurm"
            );
            false
        }
    }
}

fn text(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string() + &String::from_utf8_lossy(&o.stdout)
}

/// `(job id, array line)` of every array the coordinator submitted.
fn arrays(log: &str) -> Vec<(String, String)> {
    log.lines()
        .filter_map(|l| l.strip_prefix("[faceflow] slurm: job "))
        .map(|rest| {
            let (job, what) = rest.split_once(": ").expect("a job line names its array");
            (job.to_string(), what.to_string())
        })
        .collect()
}

fn computed(log: &str) -> Vec<String> {
    let mut v: Vec<String> = log
        .lines()
        .filter(|l| l.contains(": computed in"))
        .map(|l| l.trim_start_matches("[faceflow] ").split(':').next().unwrap().to_string())
        .collect();
    v.sort();
    v
}

/// (node[subject], port) -> blake3 of the stored Arrow file, over a cache's entries.
fn entry_checksums(cache: &Path) -> BTreeMap<(String, String), String> {
    let c = faceflow_engine::Cache::open(cache).unwrap();
    let mut out = BTreeMap::new();
    for (_, m) in c.list() {
        let m = m.expect("readable manifests");
        let who = match &m.partition {
            Some(p) => format!("{}[{p}]", m.node),
            None => m.node.clone(),
        };
        for (port, pe) in &m.ports {
            out.insert((who.clone(), port.clone()), pe.blake3.clone());
        }
    }
    out
}

const TABLES: &str = r#"
[graph]
name = "slurm-tables"

[nodes.gen]
op = "table.synthetic"
subjects = ["s1", "s2", "s3", "s4"]
frames = 300
dims = 6
seed = 11

[nodes.scaled]
op = "table.scale"
in = { features = "gen.features" }
factor = 2.5
offset = -1.0

# Ready together with `scaled`, with its own resource request: a second array.
[nodes.other]
op = "table.scale"
in = { features = "gen.features" }
factor = -1.0
resources = { cpus = 2, memory = "512M", time = "0:10:00" }

[nodes.both]
op = "table.concat"
in = { a = "scaled.features", b = "other.features" }

[[export]]
from = "both.table"
path = "out/both.parquet"

[[export]]
from = "scaled.features"
path = "out/scaled.arrow"
"#;

#[test]
fn slurm_and_local_executors_give_bit_identical_outputs() {
    if !slurm_ready("slurm_and_local_executors_give_bit_identical_outputs") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let local = write(&tmp.path().join("local/g.toml"), TABLES);
    let slurm = write(&tmp.path().join("slurm/g.toml"), TABLES);
    let out = faceflow().args(["run", "-j", "2"]).arg(&local).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));

    let t0 = Instant::now();
    let out = faceflow().args(["run", "--executor", "slurm"]).arg(&slurm).output().unwrap();
    let log = text(&out);
    assert!(out.status.success(), "{log}");
    eprintln!("slurm run of 4 nodes (10 units) in {:.1} s", t0.elapsed().as_secs_f64());
    // gen; then scaled and other together, one array per resource request; then both.
    let subs = arrays(&log);
    let what: Vec<&str> = subs.iter().map(|(_, w)| w.as_str()).collect();
    assert_eq!(subs.len(), 4, "{log}");
    assert!(what[0].starts_with("array 0-0 (gen), 1 CPU, 2 GiB, 1 h"), "{log}");
    assert!(what.contains(&"array 0-3 (other[s1], other[s2], other[s3], other[s4]), 2 CPUs, 512 MiB, 10 min per task"));
    assert!(what.contains(&"array 0-3 (scaled[s1], scaled[s2], scaled[s3], scaled[s4]), 1 CPU, 2 GiB, 1 h per task"));
    assert!(what[3].starts_with("array 0-0 (both)"), "{log}");
    // The request reached Slurm.
    let other_job = &subs.iter().find(|(_, w)| w.contains("(other[s1]")).unwrap().0;
    let show = Command::new("scontrol").args(["show", "job", other_job]).output().unwrap();
    let show = String::from_utf8_lossy(&show.stdout);
    assert!(show.contains("MinMemoryNode=512M") && show.contains("TimeLimit=00:10:00"), "{show}");
    assert!(show.contains("MinCPUsNode=2") || show.contains("CPUs/Task=2"), "{show}");
    assert_eq!(computed(&log).len(), 10, "{log}");
    // The run's folder is gone once everything succeeded.
    let kept = std::fs::read_dir(slurm.parent().unwrap().join(".faceflow/cache/slurm")).unwrap().count();
    assert_eq!(kept, 0, "the run folder is removed after a successful run");

    for f in ["out/both.parquet", "out/scaled.arrow"] {
        let a = file_hash(&local.parent().unwrap().join(f));
        let b = file_hash(&slurm.parent().unwrap().join(f));
        assert_eq!(a, b, "{f} differs between the local and the Slurm executor");
    }
    let a = entry_checksums(&local.parent().unwrap().join(".faceflow/cache"));
    let b = entry_checksums(&slurm.parent().unwrap().join(".faceflow/cache"));
    assert_eq!(a.len(), 10, "{a:?}");
    assert_eq!(a, b, "cache entries differ between the local and the Slurm executor");

    // Nothing to do the second time: nothing submitted.
    let out = faceflow().args(["run", "--executor", "slurm"]).arg(&slurm).output().unwrap();
    let log = text(&out);
    assert!(out.status.success(), "{log}");
    assert!(arrays(&log).is_empty() && computed(&log).is_empty(), "{log}");
    // The graph file may ask for Slurm itself; `--executor local` overrides it.
    let asking = TABLES.replace("name = \"slurm-tables\"", "name = \"slurm-tables\"\nexecutor = \"slurm\"");
    std::fs::write(&slurm, asking).unwrap();
    let out = faceflow().args(["run", "--set", "scaled.factor=3.0"]).arg(&slurm).output().unwrap();
    let log = text(&out);
    assert!(out.status.success(), "{log}");
    assert_eq!(arrays(&log).len(), 2, "scaled, then both: {log}");
    let out =
        faceflow().args(["run", "--executor", "local", "--set", "scaled.factor=4.0"]).arg(&slurm).output().unwrap();
    let log = text(&out);
    assert!(out.status.success() && arrays(&log).is_empty(), "{log}");
    assert_eq!(computed(&log).len(), 5, "{log}");
}

const FLAKY: &str = r#"
[graph]
name = "slurm-flaky"

[nodes.gen]
op = "table.synthetic"
subjects = ["s1", "s2", "s3"]
frames = 5
dims = 2

# s2 fails until the file `fixed` exists next to the graph (it is not part of the
# key, as a flaky machine would not be).
[nodes.pass]
op = "exec.subject"
command = ["sh", "-c", "if [ \"$FACEFLOW_SUBJECT\" = s2 ] && [ ! -e fixed ]; then echo \"boom: $FACEFLOW_SUBJECT is broken\" >&2; exit 3; fi; cat"]
inputs = { features = "features" }
outputs = { features = "features" }
in = { features = "gen.features" }

[nodes.all]
op = "table.concat"
in = { a = "pass.features", b = "gen.features" }
"#;

#[test]
fn a_failed_task_shows_its_log_and_a_rerun_submits_only_what_is_missing() {
    if !slurm_ready("a_failed_task_shows_its_log_and_a_rerun_submits_only_what_is_missing") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let g = write(&tmp.path().join("g.toml"), FLAKY);
    let out = faceflow().args(["run", "--executor", "slurm"]).arg(&g).output().unwrap();
    let log = text(&out);
    assert_eq!(out.status.code(), Some(1), "{log}");
    // The failure names node and subject, the job, and shows the task's log.
    let err = log
        .lines()
        .position(|l| l.starts_with("error: pass: node `pass[s2]` (op `exec.subject`) failed in Slurm task"));
    let err = err.unwrap_or_else(|| panic!("no error line for pass[s2]: {log}"));
    let rest: Vec<&str> = log.lines().skip(err).collect();
    assert!(rest[0].contains("its log, ") && rest[0].ends_with(".log, ends:"), "{log}");
    assert!(rest.iter().any(|l| l.starts_with("    | ") && l.contains("boom: s2 is broken")), "{log}");
    assert!(log.contains("[faceflow] all: skipped (an input failed)"), "{log}");
    assert_eq!(computed(&log), ["gen", "pass[s1]", "pass[s3]"], "{log}");
    let run_dir = std::fs::read_dir(tmp.path().join(".faceflow/cache/slurm")).unwrap().next().unwrap().unwrap().path();
    assert!(log.contains(&format!("task logs kept in {}", run_dir.display())), "{log}");

    // A task whose entry is already in the cache does nothing: array 1's task 0 is
    // pass[s1], which succeeded.
    let script = run_dir.join("array-001/job.sh");
    let s1 = tmp.path().join(".faceflow/cache");
    let before = entry_checksums(&s1);
    let out = Command::new("sh").arg(&script).env("SLURM_ARRAY_TASK_ID", "0").output().unwrap();
    let task_log = text(&out);
    assert!(out.status.success(), "{task_log}");
    assert!(task_log.contains("pass[s1]: already in the cache, nothing to do"), "{task_log}");
    let status = std::fs::read_to_string(run_dir.join("array-001/0.status")).unwrap();
    assert!(status.contains("\"outcome\":\"cached\""), "{status}");
    assert_eq!(entry_checksums(&s1), before);
    // A task never computes under a key other than the one it was given.
    let spec = std::fs::read_dir(run_dir.join("nodes"))
        .unwrap()
        .flatten()
        .find(|e| e.file_name().to_string_lossy().contains("pass"));
    let out = faceflow()
        .args(["task", "--node", "pass", "--partition", "s2", "--key", "0000", "--inputs"])
        .arg(spec.unwrap().path())
        .arg(&g)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out).contains("is not the one submitted (0000)"), "{}", text(&out));

    // Fixed: the rerun submits pass[s2] alone, then `all`.
    std::fs::write(tmp.path().join("fixed"), "").unwrap();
    let out = faceflow().args(["run", "--executor", "slurm"]).arg(&g).output().unwrap();
    let log = text(&out);
    assert!(out.status.success(), "{log}");
    let what: Vec<String> = arrays(&log).into_iter().map(|(_, w)| w).collect();
    assert_eq!(what.len(), 2, "{log}");
    assert!(what[0].starts_with("array 0-0 (pass[s2]),"), "{log}");
    assert!(what[1].starts_with("array 0-0 (all),"), "{log}");
    assert_eq!(computed(&log), ["all", "pass[s2]"], "{log}");
}

#[test]
fn a_task_that_dies_without_a_result_is_reported_with_its_slurm_state() {
    if !slurm_ready("a_task_that_dies_without_a_result_is_reported_with_its_slurm_state") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    // The plugin kills its parent, the `faceflow task` process, as an out-of-memory
    // kill or a lost node would: no status file, no entry.
    let g = write(
        &tmp.path().join("g.toml"),
        &FLAKY.replace("if [ \\\"$FACEFLOW_SUBJECT\\\" = s2 ] && [ ! -e fixed ]; then echo \\\"boom: $FACEFLOW_SUBJECT is broken\\\" >&2; exit 3; fi; cat", "if [ \\\"$FACEFLOW_SUBJECT\\\" = s3 ]; then echo dying >&2; kill -9 $PPID; sleep 5; fi; cat"),
    );
    assert!(std::fs::read_to_string(&g).unwrap().contains("kill -9"));
    let out = faceflow().args(["run", "--executor", "slurm"]).arg(&g).output().unwrap();
    let log = text(&out);
    assert_eq!(out.status.code(), Some(1), "{log}");
    assert!(log.contains("error: pass: node `pass[s3]` (op `exec.subject`) ended in Slurm task"), "{log}");
    assert!(log.contains("without a result (Slurm state FAILED)"), "{log}");
    assert!(log.contains("    | faceflow task: pass[s3] of "), "the log's start is shown: {log}");
    assert_eq!(computed(&log), ["gen", "pass[s1]", "pass[s2]"], "{log}");
}

#[test]
fn ctrl_c_cancels_the_submitted_arrays() {
    if !slurm_ready("ctrl_c_cancels_the_submitted_arrays") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let g = write(
        &tmp.path().join("g.toml"),
        &FLAKY.replace(
            "if [ \\\"$FACEFLOW_SUBJECT\\\" = s2 ] && [ ! -e fixed ]; then echo \\\"boom: $FACEFLOW_SUBJECT is broken\\\" >&2; exit 3; fi; cat",
            "sleep 120; cat",
        ),
    );
    assert!(std::fs::read_to_string(&g).unwrap().contains("sleep 120"));
    let mut child = faceflow()
        .args(["run", "--executor", "slurm"])
        .arg(&g)
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let log = Arc::new(Mutex::new(String::new()));
    let reader = {
        let log = Arc::clone(&log);
        let stderr = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let mut l = log.lock().unwrap();
                l.push_str(&line);
                l.push('\n');
            }
        })
    };
    // Wait for the array of `pass` to be submitted.
    let t0 = Instant::now();
    let job = loop {
        let found = arrays(&log.lock().unwrap()).into_iter().find(|(_, w)| w.contains("(pass[s1]"));
        if let Some((job, _)) = found {
            break job;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "never submitted: {}", log.lock().unwrap());
        std::thread::sleep(Duration::from_millis(100));
    };
    let states = |job: &str| -> Vec<String> {
        let o = Command::new("squeue")
            .args(["--noheader", "--array", "--states=all", "--format=%T", &format!("--jobs={job}")])
            .output()
            .unwrap();
        String::from_utf8_lossy(&o.stdout).lines().map(|s| s.trim().to_string()).collect()
    };
    assert!(states(&job).iter().any(|s| s == "PENDING" || s == "RUNNING"), "{:?}", states(&job));
    let kill = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(kill.success());
    let status = child.wait().unwrap();
    reader.join().unwrap();
    let log = log.lock().unwrap().clone();
    assert_eq!(status.code(), Some(1), "{log}");
    assert!(log.contains(&format!("slurm: interrupted: cancelled job(s) {job}")), "{log}");
    assert!(log.contains("pass[s1]: FAILED: node `pass[s1]`: Slurm task"), "{log}");
    assert!(log.contains("cancelled: the run was interrupted"), "{log}");
    assert!(log.contains("[faceflow] all: skipped (the run was interrupted)") || log.contains("all: skipped"), "{log}");
    // Slurm lets go of every task.
    let t0 = Instant::now();
    loop {
        let st = states(&job);
        if st.iter().all(|s| s == "CANCELLED") {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "tasks of job {job} still {st:?}");
        std::thread::sleep(Duration::from_millis(200));
    }
    let cached: Vec<String> = entry_checksums(&tmp.path().join(".faceflow/cache")).into_keys().map(|k| k.0).collect();
    assert_eq!(cached, ["gen"], "nothing of `pass` was stored");
}

#[test]
fn resource_requests_and_the_executor_change_no_key() {
    // No Slurm needed: the keys a run records are the same with and without them.
    let tmp = tempfile::tempdir().unwrap();
    let plain = write(
        &tmp.path().join("a/g.toml"),
        &TABLES.replace("resources = { cpus = 2, memory = \"512M\", time = \"0:10:00\" }", ""),
    );
    let asking = write(
        &tmp.path().join("b/g.toml"),
        &TABLES.replace("name = \"slurm-tables\"", "name = \"slurm-tables\"\nexecutor = \"slurm\""),
    );
    let keys = |g: &PathBuf| {
        let r = run_in(g, &[], 1, &g.parent().unwrap().join(".faceflow"));
        assert!(r.ok(), "{:?}", r.failures);
        (
            r.record.graph_hash.clone(),
            r.record.nodes.iter().map(|n| (n.node.clone(), n.key.clone())).collect::<Vec<_>>(),
        )
    };
    assert_eq!(keys(&plain), keys(&asking));
}
