//! The Slurm executor: the units of a run (one subject of a per-subject node, or a
//! whole node) computed as tasks of Slurm job arrays on a cache folder that the
//! cluster's nodes share.
//!
//! The scheduler in [`crate::exec`] plans every node as usual. A node whose units are
//! not all cached, that computes into the cache (not a sink, not a finisher) and that
//! reads no sink's in-memory output, is handed to the driver here instead of a local
//! thread. The driver writes, for each such node, a [`TaskSpec`] (its inputs' cache
//! entries), groups the missing units of everything that became ready together by
//! resource request into arrays (`sbatch --array=0-N`, one array index per unit), and
//! waits: a task leaves a status file when it ends, and `squeue` tells about tasks that
//! ended without one (time limit, out of memory, node failure, cancelled). When every
//! unit of a node has ended the scheduler reads the node's entries from the cache and
//! goes on with the nodes after it, which may be submitted in turn.
//!
//! Each task runs `faceflow task GRAPH --node ID [--partition SUBJECT] --key KEY
//! --inputs SPEC --status FILE`, which loads the same graph with the same overrides,
//! recomputes the unit's key from the entries in SPEC ([`crate::exec::run_task`]),
//! refuses to run under another key, and computes under the key's lock unless the
//! entry is already there. A task's log is its `sbatch --output` file; a failed task's
//! message ends with the last lines of it.
//!
//! Layout of a run's folder (under the cache, `slurm/<graph>-<time>-<pid>/`, so that
//! the compute nodes see it): `nodes/<n>-<node>.json` (task specs),
//! `array-<n>/job.sh` (the batch script: array index -> unit), `array-<n>/<index>.log`
//! and `array-<n>/<index>.status`. It is removed when every task succeeded and kept,
//! for its logs, otherwise (`faceflow cache gc` removes old ones).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::exec::{Done, Event, Outcome, Progress, TaskOutcome, TaskSpec};
use crate::op::Resources;

/// Largest array Slurm accepts by default (`MaxArraySize` = 1001: indices 0..=1000).
const MAX_ARRAY: usize = 1000;

/// Lines of a failed task's log shown in its error.
const LOG_TAIL: usize = 30;

/// How to submit to Slurm.
#[derive(Debug, Clone)]
pub struct SlurmConfig {
    /// The command a task runs, up to the unit's own arguments: the faceflow binary,
    /// `task`, the graph file, `--cache DIR` and the `--set` overrides, all absolute
    /// or valid in the compute nodes' working directory (the submission folder).
    pub task_command: Vec<String>,
    /// `--partition` for sbatch; `None` leaves it to sbatch (`SBATCH_PARTITION`, then
    /// the cluster's default partition).
    pub partition: Option<String>,
    /// `--account` for sbatch; `None` leaves it to sbatch (`SBATCH_ACCOUNT`, then the
    /// user's default account).
    pub account: Option<String>,
    /// Further sbatch options, passed as they are (e.g. `--qos=short`).
    pub sbatch_args: Vec<String>,
    /// Folder for this run's task specs, batch scripts, logs and status files. It must
    /// be visible from the compute nodes: the default is under the cache folder.
    pub work_dir: PathBuf,
    /// How often the driver looks for status files of finished tasks.
    pub poll: Duration,
    /// How often it asks `squeue` about tasks that may have ended without a status
    /// file (time limit, out of memory, node failure, cancelled from outside).
    pub squeue_every: Duration,
    /// How long a task that Slurm says has ended may stay without a status file or
    /// cache entry before it counts as failed (a shared filesystem may show another
    /// host's new files late).
    pub grace: Duration,
    /// Set (by a Ctrl-C handler, say) to cancel every submitted array (`scancel`) and
    /// end the run: nothing new starts, and the nodes not finished fail.
    pub interrupt: Arc<AtomicBool>,
}

impl SlurmConfig {
    /// A configuration with the default timings (status files every 0.5 s, `squeue`
    /// every 10 s, a 60 s grace for files written on other hosts) and no partition,
    /// account or extra options.
    pub fn new(task_command: Vec<String>, work_dir: PathBuf) -> SlurmConfig {
        SlurmConfig {
            task_command,
            partition: None,
            account: None,
            sbatch_args: Vec::new(),
            work_dir,
            poll: Duration::from_millis(500),
            squeue_every: Duration::from_secs(10),
            grace: Duration::from_secs(60),
            interrupt: Arc::new(AtomicBool::new(false)),
        }
    }

    /// Whether the run has been interrupted.
    pub fn interrupted(&self) -> bool {
        self.interrupt.load(Ordering::SeqCst)
    }
}

/// The status file a task writes when it ends (atomically: a temporary file, then a
/// rename), read by the coordinator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskStatus {
    /// `computed`, `cached` or `failed`.
    pub outcome: String,
    /// Compute time, ms (computed only).
    #[serde(default)]
    pub ms: u64,
    /// The error, for failed tasks.
    #[serde(default)]
    pub error: Option<String>,
    /// The host the task ran on.
    #[serde(default)]
    pub host: String,
    /// The task process's peak resident memory, MiB (0: unknown).
    #[serde(default)]
    pub peak_mb: u64,
}

impl TaskStatus {
    /// The status of a finished [`run_task`](crate::exec::run_task).
    pub fn of(result: &Result<TaskOutcome, String>) -> TaskStatus {
        let (host, peak_mb) = (hostname(), peak_memory_mb().unwrap_or(0));
        let (outcome, ms, error) = match result {
            Ok(TaskOutcome::Computed { ms }) => ("computed", *ms, None),
            Ok(TaskOutcome::Cached) => ("cached", 0, None),
            Err(e) => ("failed", 0, Some(e.clone())),
        };
        TaskStatus { outcome: outcome.into(), ms, error, host, peak_mb }
    }

    /// Writes it to `path` atomically.
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        let tmp = path.with_extension(format!("tmp-{}", std::process::id()));
        std::fs::write(&tmp, serde_json::to_vec(self).expect("statuses serialise"))?;
        std::fs::rename(&tmp, path)
    }

    fn read(path: &Path) -> Option<TaskStatus> {
        serde_json::from_slice(&std::fs::read(path).ok()?).ok()
    }
}

/// This process's peak resident memory (`VmHWM` on Linux), MiB.
pub fn peak_memory_mb() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb.div_ceil(1024))
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .or_else(|_| std::env::var("HOSTNAME"))
        .unwrap_or_default()
}

/// A node handed to the driver: its missing units and what its tasks need.
pub(crate) struct Submission {
    /// Index of the node in the graph.
    pub index: usize,
    /// Node id.
    pub node: String,
    /// Op name (for messages).
    pub op: String,
    /// What each of its tasks asks for.
    pub resources: Resources,
    /// Its inputs' entries.
    pub spec: TaskSpec,
    /// The units to compute.
    pub units: Vec<SubUnit>,
}

/// One unit to compute on the cluster.
pub(crate) struct SubUnit {
    /// Subject, for per-subject nodes.
    pub subject: Option<String>,
    /// The key the task must compute under.
    pub key: String,
    /// Why it is computed (for its event).
    pub reason: String,
}

/// How one submitted unit ended.
pub(crate) struct UnitReport {
    /// The task's outcome, or its error (with the log's last lines).
    pub result: Result<TaskOutcome, String>,
}

/// A node in flight.
struct Flight {
    sub: Submission,
    reports: Vec<Option<UnitReport>>,
    left: usize,
    /// Over its computed tasks: how many, the longest compute time (ms) and the
    /// highest peak memory (MiB), to compare with the request.
    computed: usize,
    longest_ms: u64,
    peak_mb: u64,
}

/// One task: a unit of a node in flight, at an index of an array.
struct Task {
    node: usize,
    unit: usize,
    array: usize,
    index: usize,
    done: bool,
    /// When Slurm was first seen to have ended it without a status file.
    ended: Option<(Instant, String)>,
}

/// One submitted array.
struct Array {
    job: String,
    dir: PathBuf,
}

struct Driver<'a> {
    cfg: &'a SlurmConfig,
    graph: String,
    emit: &'a (dyn Fn(Event) + Sync),
    progress: &'a dyn Progress,
    cache_root: PathBuf,
    flights: BTreeMap<usize, Flight>,
    tasks: Vec<Task>,
    arrays: Vec<Array>,
    specs: usize,
    last_squeue: Option<Instant>,
    cancelled: bool,
    any_failed: bool,
}

/// Runs the driver until the scheduler drops its end of `batches` and every
/// submitted node has been reported on `done`.
pub(crate) fn drive(
    cfg: &SlurmConfig,
    graph: &str,
    cache_root: &Path,
    batches: Receiver<Vec<Submission>>,
    done: Sender<Done>,
    emit: &(dyn Fn(Event) + Sync),
    progress: &dyn Progress,
) {
    let mut d = Driver {
        cfg,
        graph: graph.to_string(),
        emit,
        progress,
        cache_root: cache_root.to_path_buf(),
        flights: BTreeMap::new(),
        tasks: Vec::new(),
        arrays: Vec::new(),
        specs: 0,
        last_squeue: None,
        cancelled: false,
        any_failed: false,
    };
    let mut open = true;
    loop {
        if open {
            match batches.recv_timeout(cfg.poll) {
                Ok(batch) => d.submit(batch),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => open = false,
            }
        } else if d.flights.is_empty() {
            break;
        } else {
            std::thread::sleep(cfg.poll);
        }
        if cfg.interrupted() && !d.cancelled {
            d.cancel();
        }
        d.poll();
        for i in d.finished() {
            let f = d.flights.remove(&i).expect("finished flights exist");
            let reports = f.reports.into_iter().map(|r| r.expect("every unit reported")).collect();
            let _ = done.send(Done::Remote(i, reports));
        }
    }
    if !d.any_failed && !d.cancelled && !d.arrays.is_empty() {
        let _ = std::fs::remove_dir_all(&cfg.work_dir);
    } else if !d.arrays.is_empty() {
        progress.note(&format!("slurm: scripts and task logs kept in {}", cfg.work_dir.display()));
    }
}

impl Driver<'_> {
    /// Writes the specs and scripts of a batch and submits its arrays.
    fn submit(&mut self, batch: Vec<Submission>) {
        // Units by resource request, in node order: each group is one array (or a few).
        let mut groups: BTreeMap<(u32, u64, u64), Vec<(usize, usize)>> = BTreeMap::new();
        let mut spec_paths: BTreeMap<usize, PathBuf> = BTreeMap::new();
        for sub in batch {
            let i = sub.index;
            let r = sub.resources;
            let n = sub.units.len();
            let spec_path =
                self.cfg.work_dir.join("nodes").join(format!("{:03}-{}.json", self.specs, sanitize(&sub.node)));
            self.specs += 1;
            let written = std::fs::create_dir_all(spec_path.parent().expect("has a parent")).and_then(|_| {
                std::fs::write(&spec_path, serde_json::to_vec_pretty(&sub.spec).expect("specs serialise"))
            });
            let mut f = Flight {
                sub,
                reports: (0..n).map(|_| None).collect(),
                left: n,
                computed: 0,
                longest_ms: 0,
                peak_mb: 0,
            };
            if let Err(e) = written {
                let msg = format!("node `{}`: cannot write its task spec {}: {e}", f.sub.node, spec_path.display());
                for u in 0..n {
                    self.report(&mut f, u, Err(msg.clone()), 0);
                }
            } else {
                for u in 0..n {
                    groups.entry((r.cpus, r.memory_mb, r.time_min)).or_default().push((i, u));
                }
            }
            spec_paths.insert(i, spec_path);
            self.flights.insert(i, f);
        }
        for ((cpus, memory_mb, time_min), units) in groups {
            let res = Resources { cpus, memory_mb, time_min };
            for chunk in units.chunks(MAX_ARRAY) {
                self.submit_array(res, chunk, &spec_paths);
            }
        }
    }

    fn submit_array(&mut self, res: Resources, units: &[(usize, usize)], spec_paths: &BTreeMap<usize, PathBuf>) {
        let a = self.arrays.len();
        let dir = self.cfg.work_dir.join(format!("array-{a:03}"));
        let first_task = self.tasks.len();
        for (index, &(node, unit)) in units.iter().enumerate() {
            self.tasks.push(Task { node, unit, array: a, index, done: false, ended: None });
        }
        let names: Vec<String> = units.iter().map(|&(n, u)| self.unit_name(n, u)).collect();
        let fail_all = |d: &mut Self, msg: String| {
            for t in first_task..d.tasks.len() {
                d.finish_task(t, Err(msg.clone()));
            }
        };
        if self.cfg.interrupted() {
            fail_all(self, "not submitted: the run was interrupted".into());
            self.arrays.push(Array { job: String::new(), dir });
            return;
        }
        let script = self.script(&dir, units, spec_paths, res);
        let path = dir.join("job.sh");
        if let Err(e) = std::fs::create_dir_all(&dir).and_then(|_| std::fs::write(&path, script)) {
            fail_all(self, format!("cannot write the batch script {}: {e}", path.display()));
            self.arrays.push(Array { job: String::new(), dir });
            return;
        }
        let mut cmd = Command::new("sbatch");
        cmd.arg("--parsable")
            .arg(format!("--array=0-{}", units.len() - 1))
            .arg(format!("--job-name=faceflow-{}", sanitize(&self.graph)))
            .arg(format!("--output={}", dir.join("%a.log").display()))
            .arg(format!("--cpus-per-task={}", res.cpus))
            .arg(format!("--mem={}M", res.memory_mb))
            .arg(format!("--time={}", res.time_min));
        if let Some(p) = &self.cfg.partition {
            cmd.arg(format!("--partition={p}"));
        }
        if let Some(acc) = &self.cfg.account {
            cmd.arg(format!("--account={acc}"));
        }
        cmd.args(&self.cfg.sbatch_args).arg(&path);
        let job = match cmd.output() {
            Ok(out) if out.status.success() => {
                // `--parsable` prints `jobid` or `jobid;cluster`.
                let text = String::from_utf8_lossy(&out.stdout);
                text.trim().split(';').next().unwrap_or("").to_string()
            }
            Ok(out) => {
                let err = String::from_utf8_lossy(&out.stderr).trim().to_string();
                fail_all(self, format!("sbatch refused the array ({}): {err}", describe_request(self.cfg, res)));
                self.arrays.push(Array { job: String::new(), dir });
                return;
            }
            Err(e) => {
                fail_all(self, format!("cannot run sbatch: {e} (is Slurm installed, and sbatch on PATH?)"));
                self.arrays.push(Array { job: String::new(), dir });
                return;
            }
        };
        self.progress.note(&format!(
            "slurm: job {job}: array 0-{} ({}), {} per task",
            units.len() - 1,
            summarize(&names),
            res
        ));
        self.arrays.push(Array { job, dir });
    }

    /// The batch script: the array index picks the unit.
    fn script(
        &self,
        dir: &Path,
        units: &[(usize, usize)],
        spec_paths: &BTreeMap<usize, PathBuf>,
        res: Resources,
    ) -> String {
        let mut s = String::from("#!/bin/sh\n");
        s.push_str(&format!(
            "# faceflow: {} task(s) of graph `{}`, {res} each. Array index -> unit:\n",
            units.len(),
            self.graph
        ));
        for (index, &(n, u)) in units.iter().enumerate() {
            s.push_str(&format!("#   {index}: {}\n", self.unit_name(n, u)));
        }
        s.push_str("set -u\ncase \"${SLURM_ARRAY_TASK_ID:-}\" in\n");
        for (index, &(n, u)) in units.iter().enumerate() {
            let f = &self.flights[&n];
            let unit = &f.sub.units[u];
            let mut args = vec!["--node".to_string(), f.sub.node.clone()];
            if let Some(subject) = &unit.subject {
                args.push("--partition".into());
                args.push(subject.clone());
            }
            args.push("--key".into());
            args.push(unit.key.clone());
            args.push("--inputs".into());
            args.push(spec_paths[&n].display().to_string());
            args.push("--status".into());
            args.push(dir.join(format!("{index}.status")).display().to_string());
            let quoted: Vec<String> = args.iter().map(|a| shell_quote(a)).collect();
            s.push_str(&format!("  {index}) set -- {} ;;\n", quoted.join(" ")));
        }
        s.push_str("  *) echo \"faceflow: no task ${SLURM_ARRAY_TASK_ID:-} in this array\" >&2; exit 2 ;;\nesac\n");
        let cmd: Vec<String> = self.cfg.task_command.iter().map(|a| shell_quote(a)).collect();
        s.push_str(&format!("exec {} --threads \"${{SLURM_CPUS_PER_TASK:-{}}}\" \"$@\"\n", cmd.join(" "), res.cpus));
        s
    }

    fn unit_name(&self, node: usize, unit: usize) -> String {
        let f = &self.flights[&node];
        match &f.sub.units[unit].subject {
            Some(s) => format!("{}[{s}]", f.sub.node),
            None => f.sub.node.clone(),
        }
    }

    /// Records a unit's end: its event, its node's progress; once the node's last
    /// unit has ended, a note comparing what its tasks used with what they asked for.
    fn report(&mut self, f: &mut Flight, unit: usize, result: Result<TaskOutcome, String>, peak_mb: u64) {
        if f.reports[unit].is_some() {
            return;
        }
        let u = &f.sub.units[unit];
        let (outcome, reason, ms) = match &result {
            Ok(TaskOutcome::Computed { ms }) => {
                f.computed += 1;
                f.longest_ms = f.longest_ms.max(*ms);
                f.peak_mb = f.peak_mb.max(peak_mb);
                (Outcome::Computed, Some(u.reason.clone()), *ms)
            }
            Ok(TaskOutcome::Cached) => (Outcome::Cached, None, 0),
            Err(e) => {
                self.any_failed = true;
                (Outcome::Failed, Some(e.clone()), 0)
            }
        };
        (self.emit)(Event { node: f.sub.node.clone(), partition: u.subject.clone(), outcome, reason, wall_ms: ms });
        f.reports[unit] = Some(UnitReport { result });
        f.left -= 1;
        let n = f.reports.len();
        self.progress.progress(&f.sub.node, (n - f.left) as f64 / n as f64);
        if f.left == 0 && f.computed > 0 {
            let peak = if f.peak_mb > 0 { format!(", peak memory {} MiB", f.peak_mb) } else { String::new() };
            self.progress.note(&format!(
                "slurm: {}: {} task(s) computed, longest {:.1} s{peak} (asked {} each)",
                f.sub.node,
                f.computed,
                f.longest_ms as f64 / 1000.0,
                f.sub.resources
            ));
        }
    }

    fn finish_task(&mut self, t: usize, result: Result<TaskOutcome, String>) {
        self.finish_task_peak(t, result, 0);
    }

    fn finish_task_peak(&mut self, t: usize, result: Result<TaskOutcome, String>, peak_mb: u64) {
        let task = &mut self.tasks[t];
        if task.done {
            return;
        }
        task.done = true;
        let (node, unit) = (task.node, task.unit);
        let mut f = self.flights.remove(&node).expect("a task's node is in flight");
        self.report(&mut f, unit, result, peak_mb);
        self.flights.insert(node, f);
    }

    fn finished(&self) -> Vec<usize> {
        self.flights.iter().filter(|(_, f)| f.left == 0).map(|(i, _)| *i).collect()
    }

    /// Reads new status files; every `squeue_every`, asks Slurm about the rest.
    fn poll(&mut self) {
        let open: Vec<usize> = (0..self.tasks.len()).filter(|&t| !self.tasks[t].done).collect();
        for &t in &open {
            if let Some(st) = TaskStatus::read(&self.status_path(t)) {
                let peak = st.peak_mb;
                let r = self.status_result(t, st);
                self.finish_task_peak(t, r, peak);
            }
        }
        let open: Vec<usize> = open.into_iter().filter(|&t| !self.tasks[t].done).collect();
        if open.is_empty() {
            return;
        }
        let due = self.last_squeue.is_none_or(|at| at.elapsed() >= self.cfg.squeue_every);
        let waiting = open.iter().any(|&t| self.tasks[t].ended.is_some());
        if !due && !waiting {
            return;
        }
        if due {
            self.last_squeue = Some(Instant::now());
            let jobs: BTreeSet<&str> =
                open.iter().map(|&t| self.arrays[self.tasks[t].array].job.as_str()).filter(|j| !j.is_empty()).collect();
            let Some(states) = squeue(&jobs) else {
                return;
            };
            for &t in &open {
                let job = &self.arrays[self.tasks[t].array].job;
                let state = states.get(&format!("{job}_{}", self.tasks[t].index));
                let ended = match state {
                    None => Some("no longer known to Slurm".to_string()),
                    Some(s) if is_terminal(s) => Some(format!("Slurm state {s}")),
                    Some(_) => None,
                };
                let task = &mut self.tasks[t];
                match ended {
                    Some(why) if task.ended.is_none() => task.ended = Some((Instant::now(), why)),
                    Some(_) => {}
                    // Requeued (after a node failure, say): it runs again.
                    None => task.ended = None,
                }
            }
        }
        // Ended without a status file: done if its entry is in the cache, failed once
        // the grace for late files has passed.
        let cache = crate::cache::Cache::open(&self.cache_root).ok();
        for t in open {
            let Some((since, why)) = self.tasks[t].ended.clone() else { continue };
            if let Some(st) = TaskStatus::read(&self.status_path(t)) {
                let peak = st.peak_mb;
                let r = self.status_result(t, st);
                self.finish_task_peak(t, r, peak);
                continue;
            }
            let key = self.unit_key(t);
            if let Some(Ok(Some(m))) = cache.as_ref().map(|c| c.manifest(&key)) {
                self.finish_task(t, Ok(TaskOutcome::Computed { ms: m.compute_ms }));
                continue;
            }
            if since.elapsed() >= self.cfg.grace {
                let msg =
                    self.failure(t, &format!("ended in Slurm task {} without a result ({why})", self.job_of(t)), None);
                self.finish_task(t, Err(msg));
            }
        }
    }

    fn status_path(&self, t: usize) -> PathBuf {
        let task = &self.tasks[t];
        self.arrays[task.array].dir.join(format!("{}.status", task.index))
    }

    fn unit_key(&self, t: usize) -> String {
        let task = &self.tasks[t];
        self.flights[&task.node].sub.units[task.unit].key.clone()
    }

    fn status_result(&self, t: usize, st: TaskStatus) -> Result<TaskOutcome, String> {
        match st.outcome.as_str() {
            "computed" => Ok(TaskOutcome::Computed { ms: st.ms }),
            "cached" => Ok(TaskOutcome::Cached),
            _ => {
                let on = if st.host.is_empty() { String::new() } else { format!(" on {}", st.host) };
                let error = st.error.unwrap_or_else(|| "(no message)".into());
                Err(self.failure(t, &format!("failed in Slurm task {}{on}", self.job_of(t)), Some(&error)))
            }
        }
    }

    fn job_of(&self, t: usize) -> String {
        let task = &self.tasks[t];
        format!("{}_{}", self.arrays[task.array].job, task.index)
    }

    /// A failed task's message: the unit, what happened in which job, and the end of
    /// its log (which has the task's error), or the error itself when the log cannot
    /// be read.
    fn failure(&self, t: usize, what: &str, error: Option<&str>) -> String {
        let task = &self.tasks[t];
        let f = &self.flights[&task.node];
        let log = self.arrays[task.array].dir.join(format!("{}.log", task.index));
        let head = format!("node `{}` (op `{}`) {what}", self.unit_name(task.node, task.unit), f.sub.op);
        let error = error.map(|e| format!(": {e}")).unwrap_or_default();
        match std::fs::read_to_string(&log) {
            Ok(text) if !text.trim().is_empty() => {
                let lines: Vec<&str> = text.lines().collect();
                let from = lines.len().saturating_sub(LOG_TAIL);
                let body: Vec<String> = lines[from..].iter().map(|l| format!("    | {l}")).collect();
                format!("{head}; its log, {}, ends:\n{}", log.display(), body.join("\n"))
            }
            Ok(_) => format!("{head}{error}\n  (its log, {}, is empty)", log.display()),
            Err(e) => format!("{head}{error}\n  (its log, {}, cannot be read: {e})", log.display()),
        }
    }

    /// Cancels every array with unfinished tasks; those tasks fail.
    fn cancel(&mut self) {
        self.cancelled = true;
        let open: Vec<usize> = (0..self.tasks.len()).filter(|&t| !self.tasks[t].done).collect();
        let jobs: BTreeSet<String> =
            open.iter().map(|&t| self.arrays[self.tasks[t].array].job.clone()).filter(|j| !j.is_empty()).collect();
        if !jobs.is_empty() {
            let list: Vec<&str> = jobs.iter().map(String::as_str).collect();
            let res = Command::new("scancel").args(&list).output();
            let how = match res {
                Ok(o) if o.status.success() => String::new(),
                Ok(o) => format!(" (scancel: {})", String::from_utf8_lossy(&o.stderr).trim()),
                Err(e) => format!(" (cannot run scancel: {e})"),
            };
            self.progress.note(&format!("slurm: interrupted: cancelled job(s) {}{how}", list.join(", ")));
        }
        for t in open {
            // A task that finished just before the cancel keeps its result.
            if let Some(st) = TaskStatus::read(&self.status_path(t)) {
                let peak = st.peak_mb;
                let r = self.status_result(t, st);
                self.finish_task_peak(t, r, peak);
                continue;
            }
            let task = &self.tasks[t];
            let msg = format!(
                "node `{}`: Slurm task {} cancelled: the run was interrupted",
                self.unit_name(task.node, task.unit),
                self.job_of(t)
            );
            self.finish_task(t, Err(msg));
        }
    }
}

/// Removes the folders Slurm runs left under `<cache>/slurm/` (kept for their logs
/// after a failure or an interrupt) in which no file has changed for `min_age_s`
/// seconds; returns how many. Used by `faceflow cache gc`.
pub fn clean_run_dirs(cache_root: &Path, min_age_s: u64) -> usize {
    fn newest(p: &Path) -> Option<std::time::SystemTime> {
        let mut t = std::fs::metadata(p).and_then(|m| m.modified()).ok()?;
        if let Ok(d) = std::fs::read_dir(p) {
            for e in d.flatten() {
                if let Some(u) = newest(&e.path()) {
                    t = t.max(u);
                }
            }
        }
        Some(t)
    }
    let mut n = 0;
    let Ok(runs) = std::fs::read_dir(cache_root.join("slurm")) else { return 0 };
    for r in runs.flatten() {
        let old = newest(&r.path()).and_then(|t| t.elapsed().ok()).is_some_and(|a| a.as_secs() >= min_age_s);
        if old && std::fs::remove_dir_all(r.path()).is_ok() {
            n += 1;
        }
    }
    n
}

/// The state of every task of `jobs` (`<job>_<index>` -> state), or `None` when
/// squeue cannot answer (slurmctld unreachable, say: try again later). Jobs Slurm no
/// longer knows (ended more than `MinJobAge` ago) are absent.
fn squeue(jobs: &BTreeSet<&str>) -> Option<BTreeMap<String, String>> {
    if jobs.is_empty() {
        return Some(BTreeMap::new());
    }
    let list: Vec<&str> = jobs.iter().copied().collect();
    let out = Command::new("squeue")
        .args(["--noheader", "--array", "--states=all", "--format=%i|%T"])
        .arg(format!("--jobs={}", list.join(",")))
        .output()
        .ok()?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    if !out.status.success() && !stderr.contains("Invalid job id") {
        return None;
    }
    Some(parse_squeue(&String::from_utf8_lossy(&out.stdout)))
}

/// Parses `squeue --array --format=%i|%T` lines, expanding any `job_[0-3,7]` ranges.
fn parse_squeue(text: &str) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    for line in text.lines() {
        let Some((id, state)) = line.trim().split_once('|') else { continue };
        let state = state.trim().to_string();
        match id.split_once("_[") {
            Some((job, ranges)) => {
                let ranges = ranges.trim_end_matches(']');
                let ranges = ranges.split('%').next().unwrap_or("");
                for r in ranges.split(',') {
                    let (a, b) = r.split_once('-').unwrap_or((r, r));
                    if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                        for i in a..=b {
                            out.insert(format!("{job}_{i}"), state.clone());
                        }
                    }
                }
            }
            None => {
                out.insert(id.to_string(), state);
            }
        }
    }
    out
}

/// Whether a job state is final (the task will not run again by itself).
fn is_terminal(state: &str) -> bool {
    matches!(
        state,
        "COMPLETED"
            | "FAILED"
            | "CANCELLED"
            | "TIMEOUT"
            | "OUT_OF_MEMORY"
            | "NODE_FAIL"
            | "PREEMPTED"
            | "BOOT_FAIL"
            | "DEADLINE"
            | "REVOKED"
    )
}

fn describe_request(cfg: &SlurmConfig, res: Resources) -> String {
    let mut s = format!("{res} per task");
    if let Some(p) = &cfg.partition {
        s.push_str(&format!(", partition {p}"));
    }
    if let Some(a) = &cfg.account {
        s.push_str(&format!(", account {a}"));
    }
    s
}

/// `fit[s1], fit[s2], ... (100 units)` for a note.
fn summarize(names: &[String]) -> String {
    if names.len() <= 4 {
        names.join(", ")
    } else {
        format!("{}, {}, ..., {}: {} units", names[0], names[1], names[names.len() - 1], names.len())
    }
}

/// A word for file names: letters, digits, `-`, `_` and `.` kept, the rest `_`.
fn sanitize(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect()
}

/// Single-quotes a word for sh.
fn shell_quote(s: &str) -> String {
    if !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@%".contains(c)) {
        return s.to_string();
    }
    format!("'{}'", s.replace('\'', "'\\''"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn squeue_lines_with_and_without_ranges() {
        let m = parse_squeue("12_0|COMPLETED\n12_[1-3,5%2]|PENDING\n13|RUNNING\nbogus\n");
        assert_eq!(m["12_0"], "COMPLETED");
        for i in [1, 2, 3, 5] {
            assert_eq!(m[&format!("12_{i}")], "PENDING");
        }
        assert!(!m.contains_key("12_4"));
        assert_eq!(m["13"], "RUNNING");
        assert_eq!(m.len(), 6);
    }

    #[test]
    fn terminal_states() {
        assert!(is_terminal("COMPLETED") && is_terminal("OUT_OF_MEMORY") && is_terminal("NODE_FAIL"));
        assert!(!is_terminal("PENDING") && !is_terminal("RUNNING") && !is_terminal("COMPLETING"));
        assert!(!is_terminal("REQUEUED"));
    }

    #[test]
    fn quoting_survives_the_shell() {
        for word in ["plain", "with space", "it's", "$HOME", "a\"b", "", "s1;rm -rf /"] {
            let out = Command::new("sh").arg("-c").arg(format!("printf %s {}", shell_quote(word))).output().unwrap();
            assert_eq!(String::from_utf8_lossy(&out.stdout), word);
        }
    }

    #[test]
    fn summaries_name_the_first_and_last_units() {
        let names: Vec<String> = (1..=6).map(|i| format!("fit[s{i}]")).collect();
        assert_eq!(summarize(&names), "fit[s1], fit[s2], ..., fit[s6]: 6 units");
        assert_eq!(summarize(&names[..2]), "fit[s1], fit[s2]");
    }
}
