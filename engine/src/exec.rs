//! The executor: computes cache keys, reuses what is cached, runs the rest in
//! parallel, stores results, writes exports and the run record.
//!
//! Keys are computed top-down from parameters, input keys and file contents, before
//! anything runs, so a fully cached rerun reads only manifests. Per-subject ops get one
//! key (and one cache entry) per subject, built from that subject's inputs only.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::mpsc;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use arrow_array::RecordBatch;

use crate::cache::{Cache, CacheError, Lookup, Manifest};
use crate::graph::{Graph, Node};
use crate::hash::{hash_path, KeyHasher};
use crate::op::{Inputs, OpError, Partition, RunCtx};
use crate::record::{NodeRecord, RunRecord};
use crate::registry::Registry;
use crate::table;

/// What happened to a node (or one subject of a per-subject node).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    /// Taken from the cache.
    Cached,
    /// Computed in this run.
    Computed,
    /// Failed.
    Failed,
    /// Not run because an input failed.
    Skipped,
}

/// One event of a run. Tests assert on the sequence of `Computed` events.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// Node id.
    pub node: String,
    /// Subject, for per-subject nodes.
    pub partition: Option<String>,
    /// What happened.
    pub outcome: Outcome,
    /// Why it was computed (or why it failed).
    pub reason: Option<String>,
    /// Wall time in milliseconds.
    pub wall_ms: u64,
}

/// Receives progress while a run goes on. All methods have empty defaults.
pub trait Progress: Sync {
    /// A node starts computing `parts` partitions.
    fn started(&self, node: &str, parts: usize) {
        let _ = (node, parts);
    }
    /// Progress of a running node in [0, 1].
    fn progress(&self, node: &str, fraction: f64) {
        let _ = (node, fraction);
    }
    /// An event happened.
    fn event(&self, event: &Event) {
        let _ = event;
    }
    /// A message about the run as a whole (e.g. a Slurm array submitted).
    fn note(&self, message: &str) {
        let _ = message;
    }
}

/// A progress sink that ignores everything.
pub struct Quiet;
impl Progress for Quiet {}

/// Where the nodes of a run compute, as graph files and `--executor` name it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExecutorKind {
    /// In this process, on `--threads` threads.
    Local,
    /// As Slurm job arrays (see [`crate::slurm`]).
    Slurm,
}

impl ExecutorKind {
    /// The names graph files and the command line use.
    pub const NAMES: [&'static str; 2] = ["local", "slurm"];

    /// The kind a name stands for.
    pub fn parse(s: &str) -> Option<ExecutorKind> {
        match s {
            "local" => Some(ExecutorKind::Local),
            "slurm" => Some(ExecutorKind::Slurm),
            _ => None,
        }
    }

    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            ExecutorKind::Local => "local",
            ExecutorKind::Slurm => "slurm",
        }
    }
}

/// Where the nodes of a run compute.
#[derive(Debug, Default)]
pub enum Executor {
    /// Everything in this process, on `threads` threads.
    #[default]
    Local,
    /// Every unit (a subject of a per-subject node, or a whole node) of the nodes that
    /// compute into the cache as tasks of Slurm job arrays, each running
    /// `faceflow task` for exactly one unit ([`run_task`]); this process submits the
    /// units as their inputs become ready, waits for them and reads their entries from
    /// the shared cache. Sinks, finishers, exports and nodes that read a sink's output
    /// run here.
    Slurm(crate::slurm::SlurmConfig),
}

impl Executor {
    fn interrupted(&self) -> bool {
        match self {
            Executor::Local => false,
            Executor::Slurm(c) => c.interrupted(),
        }
    }
}

/// How to run.
pub struct RunOptions<'a> {
    /// Total threads for the run (nodes in parallel times threads inside a node never
    /// exceeds this).
    pub threads: usize,
    /// The cache.
    pub cache: Cache,
    /// Where run records go (`None`: none written).
    pub runs_dir: Option<PathBuf>,
    /// Previous run record of this graph, to say why nodes rerun.
    pub previous: Option<RunRecord>,
    /// Progress sink.
    pub progress: &'a dyn Progress,
    /// Whether to write the `[[export]]` files.
    pub exports: bool,
    /// Where nodes compute.
    pub executor: Executor,
}

/// The result of a run.
#[derive(Debug)]
pub struct RunReport {
    /// Every event in the order it happened.
    pub events: Vec<Event>,
    /// The record written (or that would have been).
    pub record: RunRecord,
    /// Where the record was written.
    pub record_path: Option<PathBuf>,
    /// Failures: (node, message).
    pub failures: Vec<(String, String)>,
    /// Corrupt cache entries found (and recomputed): (node, reason).
    pub corrupt: Vec<(String, String)>,
    /// Outputs of every node that finished, for reading after the run.
    pub outputs: Outputs,
}

impl RunReport {
    /// Node ids (with subject) that were computed, in order.
    pub fn computed(&self) -> Vec<String> {
        self.events
            .iter()
            .filter(|e| e.outcome == Outcome::Computed)
            .map(|e| match &e.partition {
                Some(p) => format!("{}[{p}]", e.node),
                None => e.node.clone(),
            })
            .collect()
    }

    /// Whether every node succeeded.
    pub fn ok(&self) -> bool {
        self.failures.is_empty()
    }
}

/// Read access to node outputs after a run.
#[derive(Debug, Clone, Default)]
pub struct Outputs {
    cache: Option<Cache>,
    ports: BTreeMap<(String, String), Arc<PortState>>,
}

impl Outputs {
    /// The table on `node.port` (loaded from the cache if needed).
    pub fn get(&self, node: &str, port: &str) -> Result<Arc<RecordBatch>, String> {
        let st = self
            .ports
            .get(&(node.to_string(), port.to_string()))
            .ok_or_else(|| format!("no output `{node}.{port}` in this run"))?;
        let cache = self.cache.as_ref().ok_or("no cache")?;
        st.load(cache).map_err(|e| e.to_string())
    }
}

/// What a finisher sees of its run (see [`Op::finisher`](crate::op::Op::finisher)):
/// the run's header, the record of every node that finished before it, and read
/// access to their output tables. Nothing in it can change the run.
#[derive(Debug)]
pub struct RunView {
    /// `[graph] name`, or the file stem.
    pub graph: String,
    /// The main graph file, as given.
    pub graph_path: PathBuf,
    /// Hash of the checked graph.
    pub graph_hash: String,
    /// Start of the run, UTC, ISO 8601 (as in the run record).
    pub started: String,
    /// Wall time from the start of the run to the start of this finisher, ms.
    pub elapsed_ms: u64,
    /// Threads of the run (`--threads`).
    pub threads: usize,
    /// The faceflow version running.
    pub faceflow_version: String,
    /// Every node that finished before this finisher, in the graph's topological order
    /// (ordinary nodes first, then the finishers that ran before this one).
    pub nodes: Vec<NodeView>,
    outputs: Outputs,
}

/// One node as a finisher sees it: its definition and what happened to it.
#[derive(Debug, Clone)]
pub struct NodeView {
    /// Node id.
    pub id: String,
    /// Op name.
    pub op: String,
    /// The validated parameters, defaults filled in (paths as written, relative to the
    /// graph file's folder).
    pub params: toml::Table,
    /// Declared output ports, in order.
    pub outputs: Vec<String>,
    /// Whether the op is a sink (writes files; outputs kept in memory).
    pub sink: bool,
    /// Whether the op is a finisher.
    pub finisher: bool,
    /// Cached, computed, failed or skipped.
    pub outcome: Outcome,
    /// Subjects it ran for (per-subject ops; 0 otherwise).
    pub partitions: usize,
    /// Wall time in this run, ms.
    pub wall_ms: u64,
    /// Time spent computing, ms (zero when cached).
    pub compute_ms: u64,
    /// Rows over all output ports.
    pub rows: u64,
    /// Bytes over all output ports (as stored in the cache; zero for sinks).
    pub bytes: u64,
    /// Error message, for failed and skipped nodes.
    pub error: Option<String>,
}

impl RunView {
    /// A node by id.
    pub fn node(&self, id: &str) -> Option<&NodeView> {
        self.nodes.iter().find(|n| n.id == id)
    }

    /// The table a finished node produced on `port`: read (and checksum-verified) from
    /// the cache, or a sink's in-memory listing. An error for a failed or skipped node
    /// and for a port the node does not have.
    pub fn table(&self, node: &str, port: &str) -> Result<Arc<RecordBatch>, String> {
        if let Some(n) = self.node(node) {
            if matches!(n.outcome, Outcome::Failed | Outcome::Skipped) {
                return Err(format!("node `{node}` {} in this run: it has no outputs", outcome_word(n.outcome)));
            }
        }
        self.outputs.get(node, port)
    }
}

fn outcome_word(o: Outcome) -> &'static str {
    match o {
        Outcome::Cached => "was cached",
        Outcome::Computed => "was computed",
        Outcome::Failed => "failed",
        Outcome::Skipped => "was skipped",
    }
}

impl std::fmt::Debug for Cache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Cache({})", self.root().display())
    }
}

/// Where one output port's data lives.
#[derive(Debug)]
pub struct PortState {
    port: String,
    source: Source,
    /// Key used by whole-table consumers.
    whole_key: String,
    /// Subject -> digest, for tables split by subject.
    digests: Option<BTreeMap<String, String>>,
    loaded: OnceLock<Arc<RecordBatch>>,
}

#[derive(Debug)]
enum Source {
    Whole(Manifest),
    Parts(Vec<(String, Manifest)>),
    /// Outputs of a sink, never stored.
    Memory,
}

impl PortState {
    fn load(&self, cache: &Cache) -> Result<Arc<RecordBatch>, CacheError> {
        if let Some(b) = self.loaded.get() {
            return Ok(Arc::clone(b));
        }
        let batch = match &self.source {
            Source::Memory => {
                return Err(CacheError::Corrupt {
                    key: self.whole_key.clone(),
                    reason: "sink output not in memory".into(),
                })
            }
            Source::Whole(m) => cache.load(m, &self.port)?,
            Source::Parts(parts) => {
                let mut batches = Vec::with_capacity(parts.len());
                for (_, m) in parts {
                    batches.push(cache.load(m, &self.port)?);
                }
                if batches.is_empty() {
                    return Err(CacheError::Corrupt { key: self.whole_key.clone(), reason: "no partitions".into() });
                }
                let schema = batches[0].schema();
                table::concat(&schema, &batches).map_err(|e| CacheError::Corrupt {
                    key: self.whole_key.clone(),
                    reason: format!("partitions do not concatenate: {e}"),
                })?
            }
        };
        let arc = Arc::new(batch);
        let _ = self.loaded.set(Arc::clone(&arc));
        Ok(arc)
    }

    fn load_part(&self, cache: &Cache, subject: &str) -> Result<Arc<RecordBatch>, CacheError> {
        if let Source::Parts(parts) = &self.source {
            if let Some((_, m)) = parts.iter().find(|(s, _)| s == subject) {
                return Ok(Arc::new(cache.load(m, &self.port)?));
            }
        }
        let whole = self.load(cache)?;
        table::filter_subject(&whole, subject)
            .map(Arc::new)
            .map_err(|e| CacheError::Corrupt { key: self.whole_key.clone(), reason: e.to_string() })
    }
}

/// Key material of one node computed before it runs.
struct Plan {
    /// Whole-node key, or per-subject keys.
    units: Vec<Unit>,
    params_hash: String,
    input_keys: Vec<String>,
    partitioned: bool,
}

struct Unit {
    subject: Option<String>,
    key: String,
}

/// What a worker (a local node's thread, or the Slurm driver) reports back.
pub(crate) enum Done {
    /// A node computed in this process.
    Local(usize, Box<Result<NodeDone, String>>),
    /// Every submitted unit of a node has finished on the cluster.
    Remote(usize, Vec<crate::slurm::UnitReport>),
}

pub(crate) struct NodeDone {
    ports: Vec<Arc<PortState>>,
    record: NodeRecord,
}

/// Runs a checked graph.
pub fn run(graph: &Graph, registry: &Registry, opts: &RunOptions<'_>) -> RunReport {
    let started = Instant::now();
    let started_wall = std::time::SystemTime::now();
    let n = graph.nodes.len();
    let threads = opts.threads.max(1);
    // The distinct nodes each node reads from, and the reverse.
    let producers: Vec<BTreeSet<usize>> =
        graph.nodes.iter().map(|nd| nd.inputs.values().map(|(j, _)| *j).collect()).collect();
    let mut dependents: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (i, ps) in producers.iter().enumerate() {
        for &j in ps {
            dependents[j].push(i);
        }
    }
    let mut waiting: Vec<usize> = producers.iter().map(|ps| ps.len()).collect();
    let level = bottom_levels(&producers, &dependents);
    let states: Vec<OnceLock<Vec<Arc<PortState>>>> = (0..n).map(|_| OnceLock::new()).collect();
    let mut records: Vec<Option<NodeRecord>> = (0..n).map(|_| None).collect();
    let events = Mutex::new(Vec::new());
    let emit = |e: Event| {
        opts.progress.event(&e);
        events.lock().expect("event log").push(e);
    };
    let mut failures = Vec::new();
    let mut corrupt_all = Vec::new();
    let mut failed = vec![false; n];
    // Finishers have no inputs and no dependents (the graph checks both); they run
    // after the scheduler below has finished every other node.
    let finisher: Vec<bool> = graph.nodes.iter().map(|nd| nd.op.finisher()).collect();
    let mut ready: BTreeSet<usize> = (0..n).filter(|&i| waiting[i] == 0 && !finisher[i]).collect();
    let mut to_launch: Vec<(usize, Plan)> = Vec::new();
    let mut used_threads = 0usize;
    let mut running: BTreeMap<usize, usize> = BTreeMap::new();
    // With the Slurm executor: which nodes go to the cluster (those that compute into
    // the cache and read no sink's in-memory output), and the plans of those submitted.
    let slurm = match &opts.executor {
        Executor::Slurm(cfg) => Some(cfg),
        Executor::Local => None,
    };
    let remote: Vec<bool> = graph
        .nodes
        .iter()
        .map(|nd| {
            slurm.is_some()
                && !nd.op.sink()
                && !nd.op.finisher()
                && !nd.inputs.values().any(|(j, _)| graph.nodes[*j].op.sink())
        })
        .collect();
    let mut submitted: BTreeMap<usize, (Plan, Instant)> = BTreeMap::new();

    std::thread::scope(|scope| {
        let (tx, rx) = mpsc::channel::<Done>();
        let emit = &emit;
        let to_driver = slurm.map(|cfg| {
            let (btx, brx) = mpsc::channel::<Vec<crate::slurm::Submission>>();
            let tx = tx.clone();
            let progress = opts.progress;
            let root = opts.cache.root();
            scope.spawn(move || crate::slurm::drive(cfg, &graph.name, root, brx, tx, emit, progress));
            btx
        });
        loop {
            let interrupted = opts.executor.interrupted();
            let mut to_submit: Vec<crate::slurm::Submission> = Vec::new();
            // Plan ready nodes; finish the fully cached ones right here.
            while let Some(i) = ready.pop_first() {
                let node = &graph.nodes[i];
                let input_failed = node.inputs.values().any(|(j, _)| failed[*j]);
                if input_failed || interrupted {
                    failed[i] = true;
                    let why = if input_failed { "an input failed" } else { "the run was interrupted" };
                    emit(Event {
                        node: node.id.clone(),
                        partition: None,
                        outcome: Outcome::Skipped,
                        reason: Some(why.into()),
                        wall_ms: 0,
                    });
                    records[i] = Some(NodeRecord::skipped(node, why));
                    for &d in &dependents[i] {
                        waiting[d] -= 1;
                        if waiting[d] == 0 {
                            ready.insert(d);
                        }
                    }
                    continue;
                }
                let inputs = input_states(graph, i, &states);
                match plan_node(node, &inputs) {
                    Err(msg) => {
                        failed[i] = true;
                        failures.push((node.id.clone(), msg.clone()));
                        emit(Event {
                            node: node.id.clone(),
                            partition: None,
                            outcome: Outcome::Failed,
                            reason: Some(msg.clone()),
                            wall_ms: 0,
                        });
                        records[i] = Some(NodeRecord::failed(node, msg));
                        for &d in &dependents[i] {
                            waiting[d] -= 1;
                            if waiting[d] == 0 {
                                ready.insert(d);
                            }
                        }
                    }
                    Ok(plan) if node.op.sink() => to_launch.push((i, plan)),
                    Ok(plan) => {
                        let hits: Vec<Lookup> = plan.units.iter().map(|u| opts.cache.lookup(&u.key)).collect();
                        if hits.iter().all(|h| matches!(h, Lookup::Hit(_))) {
                            let manifests: Vec<Manifest> = hits
                                .into_iter()
                                .map(|h| match h {
                                    Lookup::Hit(m) => m,
                                    _ => unreachable!(),
                                })
                                .collect();
                            let ports = port_states(node, &plan, manifests.clone());
                            for (u, _) in plan.units.iter().zip(&manifests) {
                                emit(Event {
                                    node: node.id.clone(),
                                    partition: u.subject.clone(),
                                    outcome: Outcome::Cached,
                                    reason: None,
                                    wall_ms: 0,
                                });
                            }
                            records[i] = Some(NodeRecord::finished(
                                node,
                                &plan_keys(&plan),
                                &plan.params_hash,
                                &plan.input_keys,
                                &manifests,
                                0,
                                0,
                                false,
                            ));
                            let _ = states[i].set(ports);
                            for &d in &dependents[i] {
                                waiting[d] -= 1;
                                if waiting[d] == 0 {
                                    ready.insert(d);
                                }
                            }
                        } else {
                            for (u, h) in plan.units.iter().zip(&hits) {
                                if let Lookup::Corrupt(reason) = h {
                                    corrupt_all.push((unit_name(node, u.subject.as_deref()), reason.clone()));
                                }
                            }
                            if remote[i] {
                                let prev =
                                    opts.previous.as_ref().and_then(|r| r.nodes.iter().find(|x| x.node == node.id));
                                let sub = submission(graph, i, node, &plan, &hits, &inputs, prev, &corrupt_all, emit);
                                opts.progress.started(&node.id, plan.units.len());
                                to_submit.push(sub);
                                running.insert(i, 0);
                                submitted.insert(i, (plan, Instant::now()));
                            } else {
                                to_launch.push((i, plan));
                            }
                        }
                    }
                }
            }
            if let (Some(btx), false) = (&to_driver, to_submit.is_empty()) {
                // The driver lives as long as this loop; a send cannot fail.
                let _ = btx.send(to_submit);
            }
            if interrupted {
                for (i, _) in to_launch.drain(..) {
                    failed[i] = true;
                    let node = &graph.nodes[i];
                    emit(Event {
                        node: node.id.clone(),
                        partition: None,
                        outcome: Outcome::Skipped,
                        reason: Some("the run was interrupted".into()),
                        wall_ms: 0,
                    });
                    records[i] = Some(NodeRecord::skipped(node, "the run was interrupted"));
                    for &d in &dependents[i] {
                        waiting[d] -= 1;
                        if waiting[d] == 0 {
                            ready.insert(d);
                        }
                    }
                }
            }
            // Launch computations while threads are free, critical path first: the
            // ready node with the longest chain of nodes still ahead of it, and among
            // equals the one with more units, then graph order. The free threads are
            // shared among the ready nodes of that highest level, in proportion to
            // their units (rounded up, at least one); nodes further from the end of the
            // graph wait for the next free thread.
            to_launch.sort_by_key(|(i, plan)| (std::cmp::Reverse(level[*i]), std::cmp::Reverse(plan.units.len()), *i));
            while !to_launch.is_empty() && used_threads < threads {
                let free = threads - used_threads;
                let top = level[to_launch[0].0];
                let peer_units: usize =
                    to_launch.iter().filter(|(j, _)| level[*j] == top).map(|(_, p)| p.units.len().max(1)).sum();
                let units = to_launch[0].1.units.len().max(1);
                let t = (free * units).div_ceil(peer_units).clamp(1, free);
                let (i, plan) = to_launch.remove(0);
                used_threads += t;
                running.insert(i, t);
                let inputs = input_states(graph, i, &states);
                let tx = tx.clone();
                let node = &graph.nodes[i];
                let prev = opts.previous.as_ref().and_then(|r| r.nodes.iter().find(|x| x.node == node.id)).cloned();
                let cache = opts.cache.clone();
                let corrupt_here: Vec<(String, String)> = corrupt_all
                    .iter()
                    .filter(|(w, _)| w == &node.id || w.starts_with(&format!("{}[", node.id)))
                    .cloned()
                    .collect();
                scope.spawn(move || {
                    let r = compute_node(
                        node,
                        registry,
                        &plan,
                        &inputs,
                        &cache,
                        t,
                        opts.progress,
                        prev.as_ref(),
                        &corrupt_here,
                        emit,
                    );
                    let _ = tx.send(Done::Local(i, Box::new(r)));
                });
            }
            if running.is_empty() && ready.is_empty() && to_launch.is_empty() {
                break;
            }
            if running.is_empty() {
                continue;
            }
            let (i, res) = match rx.recv().expect("workers report") {
                Done::Local(i, res) => (i, *res),
                Done::Remote(i, reports) => {
                    let (plan, t0) = submitted.remove(&i).expect("a submitted node reports once");
                    (i, finish_remote(&graph.nodes[i], &plan, &reports, &opts.cache, t0))
                }
            };
            used_threads -= running.remove(&i).unwrap_or(0);
            let node = &graph.nodes[i];
            match res {
                Ok(done) => {
                    records[i] = Some(done.record);
                    let _ = states[i].set(done.ports);
                }
                Err(msg) => {
                    failed[i] = true;
                    failures.push((node.id.clone(), msg.clone()));
                    records[i] = Some(NodeRecord::failed(node, msg));
                }
            }
            for &d in &dependents[i] {
                waiting[d] -= 1;
                if waiting[d] == 0 {
                    ready.insert(d);
                }
            }
        }
    });

    // Finishers, one at a time, in graph order, each with every thread of the run.
    let interrupted = opts.executor.interrupted();
    for i in (0..n).filter(|&i| finisher[i]) {
        let node = &graph.nodes[i];
        if interrupted {
            failed[i] = true;
            emit(Event {
                node: node.id.clone(),
                partition: None,
                outcome: Outcome::Skipped,
                reason: Some("the run was interrupted".into()),
                wall_ms: 0,
            });
            records[i] = Some(NodeRecord::skipped(node, "the run was interrupted"));
            continue;
        }
        let view = RunView {
            graph: graph.name.clone(),
            graph_path: graph.path.clone(),
            graph_hash: graph.hash.clone(),
            started: crate::record::iso8601(started_wall),
            elapsed_ms: started.elapsed().as_millis() as u64,
            threads,
            faceflow_version: env!("CARGO_PKG_VERSION").to_string(),
            nodes: (0..n).filter_map(|j| records[j].as_ref().map(|r| node_view(&graph.nodes[j], r))).collect(),
            outputs: collect_outputs(graph, &states, &opts.cache),
        };
        let res = plan_node(node, &BTreeMap::new())
            .and_then(|plan| run_finisher(node, registry, &plan, &opts.cache, threads, opts.progress, &emit, &view));
        match res {
            Ok(done) => {
                records[i] = Some(done.record);
                let _ = states[i].set(done.ports);
            }
            Err(msg) => {
                failed[i] = true;
                emit(Event {
                    node: node.id.clone(),
                    partition: None,
                    outcome: Outcome::Failed,
                    reason: Some(msg.clone()),
                    wall_ms: 0,
                });
                failures.push((node.id.clone(), msg.clone()));
                records[i] = Some(NodeRecord::failed(node, msg));
            }
        }
    }

    // Exports.
    let outputs = collect_outputs(graph, &states, &opts.cache);
    let mut exported = Vec::new();
    if opts.exports && !interrupted {
        for ex in &graph.exports {
            let node = &graph.nodes[ex.node];
            if failed[ex.node] {
                continue;
            }
            // An export whose file already holds this very table (same port key, same
            // bytes as when it was written) is not written again.
            let stamp = outputs.ports.get(&(node.id.clone(), ex.port.clone())).map(|st| {
                let mut h = KeyHasher::new("export-stamp");
                h.str(&st.whole_key);
                h.str(&ex.path.display().to_string());
                opts.cache.root().join("exports").join(h.finish_hex())
            });
            if stamp.as_ref().is_some_and(|p| export_unchanged(p, &ex.path)) {
                exported.push(ex.path.display().to_string());
                continue;
            }
            match outputs.get(&node.id, &ex.port).and_then(|b| table::write_table(&ex.path, &b)) {
                Ok(()) => {
                    // Hash only once the clock has passed the file's time, so the note
                    // below vouches for it at once (see `tick_probe`).
                    crate::hash::wait_until_after(&tick_probe(&opts.cache), &[&ex.path]);
                    if let (Some(p), Some(h)) = (&stamp, file_hash(&ex.path)) {
                        if crate::hash::write_atomic(p, &h).is_ok() {
                            crate::hash::write_stat_note(&stat_note_of(p), &[&ex.path]);
                        }
                    }
                    exported.push(ex.path.display().to_string())
                }
                Err(e) => failures.push((node.id.clone(), format!("export to {}: {e}", ex.path.display()))),
            }
        }
    }

    let events = events.into_inner().expect("event log");
    let record = RunRecord::new(
        graph,
        started_wall,
        started.elapsed().as_millis() as u64,
        threads,
        records.into_iter().flatten().collect(),
        exported,
    );
    let record_path = opts.runs_dir.as_ref().and_then(|dir| record.write(dir).ok());
    RunReport { events, record, record_path, failures, corrupt: corrupt_all, outputs }
}

/// Read access to the outputs of every node that has finished so far.
fn collect_outputs(graph: &Graph, states: &[OnceLock<Vec<Arc<PortState>>>], cache: &Cache) -> Outputs {
    let mut outputs = Outputs { cache: Some(cache.clone()), ports: BTreeMap::new() };
    for (i, node) in graph.nodes.iter().enumerate() {
        if let Some(ports) = states[i].get() {
            for p in ports {
                outputs.ports.insert((node.id.clone(), p.port.clone()), Arc::clone(p));
            }
        }
    }
    outputs
}

fn node_view(node: &Node, r: &NodeRecord) -> NodeView {
    NodeView {
        id: node.id.clone(),
        op: node.op.name().to_string(),
        params: node.params.values().clone(),
        outputs: node.output_decls.iter().map(|d| d.name.clone()).collect(),
        sink: node.op.sink(),
        finisher: node.op.finisher(),
        outcome: r.outcome,
        partitions: r.partitions.len(),
        wall_ms: r.wall_ms,
        compute_ms: r.compute_ms,
        rows: r.rows,
        bytes: r.bytes,
        error: r.error.clone(),
    }
}

fn input_states(graph: &Graph, i: usize, states: &[OnceLock<Vec<Arc<PortState>>>]) -> BTreeMap<String, Arc<PortState>> {
    let mut out = BTreeMap::new();
    for (port, (j, sp)) in &graph.nodes[i].inputs {
        if let Some(ports) = states[*j].get() {
            if let Some(st) = ports.iter().find(|p| &p.port == sp) {
                out.insert(port.clone(), Arc::clone(st));
            }
        }
    }
    out
}

fn plan_keys(plan: &Plan) -> Vec<(Option<String>, String)> {
    plan.units.iter().map(|u| (u.subject.clone(), u.key.clone())).collect()
}

/// Computes the key(s) of a node from its parameters, its inputs' keys and the content
/// of the files it reads.
fn plan_node(node: &Node, inputs: &BTreeMap<String, Arc<PortState>>) -> Result<Plan, String> {
    let op = &node.op;
    let mut ph = KeyHasher::new("params");
    ph.value(&toml::Value::Table(node.params.values().clone()));
    let params_hash = ph.finish_hex();
    let mut file_hashes = Vec::new();
    for p in &node.reads {
        let h = hash_path(p).map_err(|e| format!("cannot read {}: {e}", p.display()))?;
        file_hashes.push((p.display().to_string(), h));
    }
    let input_keys: Vec<String> = inputs.iter().map(|(p, s)| format!("{p}={}", s.whole_key)).collect();
    let base = |h: &mut KeyHasher| {
        h.u64(u64::from(crate::cache::FORMAT));
        h.str(op.name());
        h.u64(u64::from(op.version()));
        h.value(&toml::Value::Table(node.params.values().clone()));
        h.usize(file_hashes.len());
        for (_, fh) in &file_hashes {
            h.str(fh);
        }
    };
    let whole: BTreeSet<&str> = node.input_decls.iter().filter(|d| d.whole).map(|d| d.name.as_str()).collect();
    let subjects: Option<BTreeSet<String>> = if op.partition() == Partition::PerSubject {
        let mut any = false;
        let mut set = BTreeSet::new();
        for (p, st) in inputs {
            if whole.contains(p.as_str()) {
                continue;
            }
            if let Some(d) = &st.digests {
                any = true;
                set.extend(d.keys().cloned());
            }
        }
        (any && !set.is_empty()).then_some(set)
    } else {
        None
    };
    match subjects {
        None => {
            let mut h = KeyHasher::new("node");
            base(&mut h);
            h.usize(inputs.len());
            for (p, s) in inputs {
                h.str(p);
                h.str(&s.whole_key);
            }
            Ok(Plan {
                units: vec![Unit { subject: None, key: h.finish_hex() }],
                params_hash,
                input_keys,
                partitioned: false,
            })
        }
        Some(subjects) => {
            let units = subjects
                .into_iter()
                .map(|s| {
                    let mut h = KeyHasher::new("node-partition");
                    base(&mut h);
                    h.str(&s);
                    h.usize(inputs.len());
                    for (p, st) in inputs {
                        h.str(p);
                        match &st.digests {
                            _ if whole.contains(p.as_str()) => h.str(&st.whole_key),
                            Some(d) => match d.get(&s) {
                                Some(dg) => h.str(dg),
                                None => h.str("absent"),
                            },
                            None => h.str(&st.whole_key),
                        }
                    }
                    Unit { subject: Some(s), key: h.finish_hex() }
                })
                .collect();
            Ok(Plan { units, params_hash, input_keys, partitioned: true })
        }
    }
}

fn port_states(node: &Node, plan: &Plan, manifests: Vec<Manifest>) -> Vec<Arc<PortState>> {
    let entries = plan.units.iter().map(|u| u.subject.clone()).zip(manifests).collect();
    port_states_from(node, plan.partitioned, entries)
}

/// The output ports of a node from its entries: one whole entry, or one per subject.
fn port_states_from(node: &Node, partitioned: bool, entries: Vec<(Option<String>, Manifest)>) -> Vec<Arc<PortState>> {
    node.output_decls
        .iter()
        .map(|d| {
            if partitioned {
                let parts: Vec<(String, Manifest)> =
                    entries.iter().map(|(s, m)| (s.clone().unwrap_or_default(), m.clone())).collect();
                let mut h = KeyHasher::new("port-parts");
                h.str(&d.name);
                h.usize(parts.len());
                let mut digests = BTreeMap::new();
                for (s, m) in &parts {
                    h.str(s);
                    h.str(&m.key);
                    // Only subjects that actually have rows on this port.
                    if m.ports.get(&d.name).is_some_and(|p| p.partitions.is_some()) {
                        let mut dh = KeyHasher::new("part-digest");
                        dh.str(&m.key);
                        dh.str(&d.name);
                        digests.insert(s.clone(), dh.finish_hex());
                    }
                }
                let any_subject_col =
                    parts.iter().any(|(_, m)| m.ports.get(&d.name).is_some_and(|p| p.partitions.is_some()));
                Arc::new(PortState {
                    port: d.name.clone(),
                    source: Source::Parts(parts),
                    whole_key: h.finish_hex(),
                    digests: any_subject_col.then_some(digests),
                    loaded: OnceLock::new(),
                })
            } else {
                let m = entries[0].1.clone();
                let mut h = KeyHasher::new("port");
                h.str(&m.key);
                h.str(&d.name);
                let digests = m.ports.get(&d.name).and_then(|p| p.partitions.clone());
                Arc::new(PortState {
                    port: d.name.clone(),
                    source: Source::Whole(m),
                    whole_key: h.finish_hex(),
                    digests,
                    loaded: OnceLock::new(),
                })
            }
        })
        .collect()
}

fn why(prev: Option<&NodeRecord>, node: &Node, plan: &Plan, corrupt: Option<&String>) -> String {
    if let Some(c) = corrupt {
        return format!("corrupt cache entry recomputed ({c})");
    }
    let Some(p) = prev else {
        return "not in cache (no previous run of this node)".into();
    };
    match p.outcome {
        Outcome::Failed => return "it failed in the previous run".into(),
        Outcome::Skipped => return "it was skipped in the previous run".into(),
        _ => {}
    }
    if p.op_version != node.op.version() {
        return format!("op version changed ({} -> {})", p.op_version, node.op.version());
    }
    if p.params_hash != plan.params_hash {
        return "parameter changed".into();
    }
    if p.input_keys != plan.input_keys {
        return "input changed".into();
    }
    if p.file_keys_changed(&plan_keys(plan)) {
        return "input file changed".into();
    }
    "cache miss".into()
}

#[allow(clippy::too_many_arguments)]
fn compute_node(
    node: &Node,
    registry: &Registry,
    plan: &Plan,
    inputs: &BTreeMap<String, Arc<PortState>>,
    cache: &Cache,
    threads: usize,
    progress: &dyn Progress,
    prev: Option<&NodeRecord>,
    corrupt: &[(String, String)],
    emit: &(dyn Fn(Event) + Sync),
) -> Result<NodeDone, String> {
    let _span = tracing::info_span!("node", id = %node.id, op = node.op.name()).entered();
    let t0 = Instant::now();
    let pool = node_pool(threads)?;
    let todo = plan.units.len();
    progress.started(&node.id, todo);
    if node.op.sink() {
        return run_sink(node, registry, plan, inputs, cache, threads, progress, emit, &pool, t0, None);
    }
    // Units (one per subject, or the whole table) run on up to `threads` workers at
    // once, all sharing the node's pool: a unit's own parallel loops steal idle
    // threads from the others, so a node with several subjects keeps every thread busy
    // even where one subject's work is partly sequential. At most `threads` units are
    // in flight (each holds its inputs in memory). Results do not depend on this:
    // every unit is computed from its own inputs, and ops are deterministic for any
    // thread count. The first failure (in unit order) fails the node; units not yet
    // started are not started, finished ones stay in the cache.
    let workers = threads.min(todo).max(1);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let stop = std::sync::atomic::AtomicBool::new(false);
    // Each unit's result and event, in unit order. Events go out in that order (as soon
    // as every earlier unit has reported), so logs and run summaries do not depend on
    // which unit finished first.
    type Slot = Option<(Result<UnitDone, UnitError>, Option<Event>)>;
    let done: std::sync::Mutex<(usize, Vec<Slot>)> = std::sync::Mutex::new((0, (0..todo).map(|_| None).collect()));
    let report = |ui: usize, r: Result<UnitDone, UnitError>, ev: Option<Event>| {
        let mut d = done.lock().unwrap_or_else(|e| e.into_inner());
        let (next, slots) = &mut *d;
        slots[ui] = Some((r, ev));
        while let Some(Some((_, ev))) = slots.get_mut(*next) {
            if let Some(e) = ev.take() {
                emit(e);
            }
            *next += 1;
        }
    };
    let work = || loop {
        if stop.load(std::sync::atomic::Ordering::SeqCst) {
            break;
        }
        let ui = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        if ui >= todo {
            break;
        }
        let unit = &plan.units[ui];
        let who = unit_name(node, unit.subject.as_deref());
        let reason = || why(prev, node, plan, corrupt.iter().find(|(w, _)| w == &who).map(|(_, r)| r));
        let node_id = node.id.clone();
        let frac = move |f: f64| progress.progress(&node_id, (ui as f64 + f) / todo as f64);
        let r = compute_unit(node, registry, unit, inputs, cache, threads, &frac, &pool);
        let ev = match &r {
            Ok(UnitDone::Cached(_)) => Some(Event {
                node: node.id.clone(),
                partition: unit.subject.clone(),
                outcome: Outcome::Cached,
                reason: None,
                wall_ms: 0,
            }),
            Ok(UnitDone::Computed(_, ms)) => Some(Event {
                node: node.id.clone(),
                partition: unit.subject.clone(),
                outcome: Outcome::Computed,
                reason: Some(reason()),
                wall_ms: *ms,
            }),
            Err(UnitError { message, op_ms }) => {
                stop.store(true, std::sync::atomic::Ordering::SeqCst);
                op_ms.map(|ms| Event {
                    node: node.id.clone(),
                    partition: unit.subject.clone(),
                    outcome: Outcome::Failed,
                    reason: Some(message.clone()),
                    wall_ms: ms,
                })
            }
        };
        report(ui, r, ev);
    };
    if workers == 1 {
        work();
    } else {
        std::thread::scope(|sc| {
            for _ in 0..workers {
                sc.spawn(work);
            }
        });
    }
    let mut manifests = Vec::with_capacity(todo);
    let mut computed_ms = 0;
    let mut computed_any = false;
    for slot in done.into_inner().unwrap_or_else(|e| e.into_inner()).1 {
        match slot.map(|(r, _)| r) {
            Some(Ok(UnitDone::Cached(m))) => manifests.push(m),
            Some(Ok(UnitDone::Computed(m, ms))) => {
                computed_ms += ms;
                computed_any = true;
                manifests.push(m);
            }
            Some(Err(UnitError { message, .. })) => return Err(message),
            // Units start in order and only a failure stops them, so a unit that never
            // started comes after a failed one, which returned above.
            None => return Err(format!("node `{}`: a unit did not run", node.id)),
        }
    }
    let ports = port_states(node, plan, manifests.clone());
    let record = NodeRecord::finished(
        node,
        &plan_keys(plan),
        &plan.params_hash,
        &plan.input_keys,
        &manifests,
        t0.elapsed().as_millis() as u64,
        computed_ms,
        computed_any,
    );
    Ok(NodeDone { ports, record })
}

/// What a task needs besides the graph file to compute a unit of one node: the node
/// and, for each input port, the producing node's cache entries (whole, or one per
/// subject) as the coordinator found them. The task rebuilds its inputs from these
/// entries and recomputes the unit's key from them with the same code as the
/// coordinator, so a task never computes under a key the coordinator did not ask for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskSpec {
    /// Node id.
    pub node: String,
    /// Input port -> where its table is.
    pub inputs: BTreeMap<String, InputSpec>,
}

/// One input of a [`TaskSpec`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputSpec {
    /// `node.port` it is wired to.
    pub from: String,
    /// Whether the producer stores one entry per subject.
    pub partitioned: bool,
    /// The producer's entries: (subject, key), or one (None, key).
    pub entries: Vec<(Option<String>, String)>,
}

/// What [`run_task`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", tag = "outcome")]
pub enum TaskOutcome {
    /// The entry was already in the cache: nothing to do.
    Cached,
    /// Computed and stored.
    Computed {
        /// Compute time, ms.
        ms: u64,
    },
}

/// Computes exactly one unit (node `spec.node`, subject `partition`; `None` for a
/// whole node) into the cache, as a Slurm task does (`faceflow task`): the inputs come
/// from the entries named in `spec`, the key is computed as in [`run`] and must equal
/// `key`, the one the coordinator submitted. An entry already in the cache (the task
/// ran before, or another process computed it) is left as it is.
///
/// # Errors
///
/// A message naming the node and subject: the graph no longer has the node or its
/// wiring changed, an input entry is missing, the key differs (the graph file, a file
/// the node reads or faceflow changed since submission), or the op failed.
pub fn run_task(
    graph: &Graph,
    registry: &Registry,
    cache: &Cache,
    spec: &TaskSpec,
    partition: Option<&str>,
    key: &str,
    threads: usize,
) -> Result<TaskOutcome, String> {
    let changed = "the graph file changed since this task was submitted; rerun the graph";
    let node = graph
        .nodes
        .iter()
        .find(|n| n.id == spec.node)
        .ok_or_else(|| format!("the graph has no node `{}`: {changed}", spec.node))?;
    let who = unit_name(node, partition);
    let _span = tracing::info_span!("task", unit = %who, op = node.op.name()).entered();
    let wired: BTreeMap<&str, String> =
        node.inputs.iter().map(|(p, (j, sp))| (p.as_str(), format!("{}.{sp}", graph.nodes[*j].id))).collect();
    let asked: BTreeMap<&str, String> = spec.inputs.iter().map(|(p, s)| (p.as_str(), s.from.clone())).collect();
    if wired != asked {
        return Err(format!(
            "node `{who}`: its inputs are {wired:?} in the graph file but {asked:?} in the task: {changed}"
        ));
    }
    let mut inputs = BTreeMap::new();
    for (port, is) in &spec.inputs {
        let (j, sp) = &node.inputs[port];
        let producer = &graph.nodes[*j];
        let mut entries = Vec::with_capacity(is.entries.len());
        for (subject, k) in &is.entries {
            let m = cache
                .manifest(k)
                .map_err(|e| format!("node `{who}`: input `{port}` (`{}`): {e}", is.from))?
                .ok_or_else(|| {
                    format!(
                        "node `{who}`: input `{port}` (`{}`): entry {k}{} is not in the cache at {}",
                        is.from,
                        subject.as_ref().map(|s| format!(" of subject {s}")).unwrap_or_default(),
                        cache.root().display()
                    )
                })?;
            entries.push((subject.clone(), m));
        }
        if entries.is_empty() {
            return Err(format!("node `{who}`: input `{port}` (`{}`) names no entries", is.from));
        }
        let st = port_states_from(producer, is.partitioned, entries)
            .into_iter()
            .find(|p| &p.port == sp)
            .ok_or_else(|| format!("node `{who}`: `{}` has no output `{sp}`: {changed}", producer.id))?;
        inputs.insert(port.clone(), st);
    }
    let plan = plan_node(node, &inputs).map_err(|e| format!("node `{who}`: {e}"))?;
    let unit = plan.units.iter().find(|u| u.subject.as_deref() == partition).ok_or_else(|| {
        let have: Vec<String> =
            plan.units.iter().map(|u| u.subject.clone().unwrap_or_else(|| "(whole)".into())).collect();
        format!("node `{}` has no partition {}; it has: {}", node.id, partition.unwrap_or("(whole)"), have.join(", "))
    })?;
    if unit.key != key {
        return Err(format!(
            "node `{who}`: the key computed here ({}) is not the one submitted ({key}): the graph file, a file \
             the node reads or the faceflow binary changed since submission; rerun the graph",
            unit.key
        ));
    }
    let pool = node_pool(threads)?;
    match compute_unit(node, registry, unit, &inputs, cache, threads, &|_| {}, &pool) {
        Ok(UnitDone::Cached(_)) => Ok(TaskOutcome::Cached),
        Ok(UnitDone::Computed(_, ms)) => Ok(TaskOutcome::Computed { ms }),
        Err(e) => Err(e.message),
    }
}

/// The submission of a node's missing units to the cluster (units already cached are
/// reported as such here).
#[allow(clippy::too_many_arguments)]
fn submission(
    graph: &Graph,
    index: usize,
    node: &Node,
    plan: &Plan,
    hits: &[Lookup],
    inputs: &BTreeMap<String, Arc<PortState>>,
    prev: Option<&NodeRecord>,
    corrupt: &[(String, String)],
    emit: &(dyn Fn(Event) + Sync),
) -> crate::slurm::Submission {
    let mut units = Vec::new();
    for (u, h) in plan.units.iter().zip(hits) {
        if matches!(h, Lookup::Hit(_)) {
            emit(Event {
                node: node.id.clone(),
                partition: u.subject.clone(),
                outcome: Outcome::Cached,
                reason: None,
                wall_ms: 0,
            });
            continue;
        }
        let who = unit_name(node, u.subject.as_deref());
        let reason = why(prev, node, plan, corrupt.iter().find(|(w, _)| w == &who).map(|(_, r)| r));
        units.push(crate::slurm::SubUnit { subject: u.subject.clone(), key: u.key.clone(), reason });
    }
    let spec = TaskSpec {
        node: node.id.clone(),
        inputs: inputs
            .iter()
            .map(|(port, st)| {
                let (j, sp) = &node.inputs[port];
                let (partitioned, entries) = match &st.source {
                    Source::Whole(m) => (false, vec![(None, m.key.clone())]),
                    Source::Parts(parts) => {
                        (true, parts.iter().map(|(s, m)| (Some(s.clone()), m.key.clone())).collect())
                    }
                    // Nodes that read a sink's output are not submitted.
                    Source::Memory => (false, Vec::new()),
                };
                (port.clone(), InputSpec { from: format!("{}.{sp}", graph.nodes[*j].id), partitioned, entries })
            })
            .collect(),
    };
    crate::slurm::Submission {
        index,
        node: node.id.clone(),
        op: node.op.name().to_string(),
        resources: node.resources,
        spec,
        units,
    }
}

/// A submitted node once all its units have finished on the cluster: its entries
/// read back from the cache (verified), or every failed unit's message.
fn finish_remote(
    node: &Node,
    plan: &Plan,
    reports: &[crate::slurm::UnitReport],
    cache: &Cache,
    t0: Instant,
) -> Result<NodeDone, String> {
    let errors: Vec<&str> = reports.iter().filter_map(|r| r.result.as_ref().err().map(String::as_str)).collect();
    if !errors.is_empty() {
        return Err(errors.join("\n"));
    }
    let mut manifests = Vec::with_capacity(plan.units.len());
    for u in &plan.units {
        match cache.lookup(&u.key) {
            Lookup::Hit(m) => manifests.push(m),
            other => {
                return Err(format!(
                    "node `{}`: its task finished but entry {} is {} in the cache at {}: do the compute nodes \
                     share this cache folder?",
                    unit_name(node, u.subject.as_deref()),
                    u.key,
                    match other {
                        Lookup::Corrupt(why) => format!("corrupt ({why})"),
                        _ => "missing".to_string(),
                    },
                    cache.root().display()
                ))
            }
        }
    }
    let computed: Vec<u64> = reports
        .iter()
        .filter_map(|r| match r.result {
            Ok(TaskOutcome::Computed { ms }) => Some(ms),
            _ => None,
        })
        .collect();
    let ports = port_states(node, plan, manifests.clone());
    let record = NodeRecord::finished(
        node,
        &plan_keys(plan),
        &plan.params_hash,
        &plan.input_keys,
        &manifests,
        t0.elapsed().as_millis() as u64,
        computed.iter().sum(),
        !computed.is_empty(),
    );
    Ok(NodeDone { ports, record })
}

/// `node` or `node[subject]`, as messages and events name a unit.
pub(crate) fn unit_name(node: &Node, subject: Option<&str>) -> String {
    match subject {
        Some(s) => format!("{}[{s}]", node.id),
        None => node.id.clone(),
    }
}

/// What became of one unit (a whole node, or one subject of a per-subject node).
enum UnitDone {
    /// Its entry was already in the cache (another process computed it).
    Cached(Manifest),
    /// Computed and stored, in this many ms.
    Computed(Manifest, u64),
}

/// Why a unit failed; `op_ms` is set when the op itself failed (after running that long).
struct UnitError {
    message: String,
    op_ms: Option<u64>,
}

impl From<String> for UnitError {
    fn from(message: String) -> Self {
        UnitError { message, op_ms: None }
    }
}

/// Computes one unit into the cache under its key's lock, unless the entry is there.
/// The same code runs in the local executor and in a Slurm task.
#[allow(clippy::too_many_arguments)]
fn compute_unit(
    node: &Node,
    registry: &Registry,
    unit: &Unit,
    inputs: &BTreeMap<String, Arc<PortState>>,
    cache: &Cache,
    threads: usize,
    progress: &(dyn Fn(f64) + Sync),
    pool: &rayon::ThreadPool,
) -> Result<UnitDone, UnitError> {
    let who = unit_name(node, unit.subject.as_deref());
    // One computation per key across processes.
    let _lock = cache.lock(&unit.key).map_err(|e| e.to_string())?;
    if let Lookup::Hit(m) = cache.lookup(&unit.key) {
        return Ok(UnitDone::Cached(m));
    }
    let u0 = Instant::now();
    let mut tables = BTreeMap::new();
    for (port, st) in inputs {
        let whole = node.input_decls.iter().any(|d| d.whole && &d.name == port);
        let b = match &unit.subject {
            Some(s) if st.digests.is_some() && !whole => st.load_part(cache, s),
            _ => st.load(cache),
        }
        .map_err(|e| format!("input `{port}`: {e}"))?;
        tables.insert(port.clone(), b);
    }
    let inputs_v = Inputs::new(tables);
    let ctx = RunCtx {
        node: &node.id,
        params: &node.params,
        threads,
        partition: unit.subject.as_deref(),
        progress,
        run: None,
    };
    let outputs = run_guarded(node, &ctx, &inputs_v, pool).map_err(|e| UnitError {
        message: format!("node `{who}` (op `{}`) failed: {}", node.op.name(), e.message),
        op_ms: Some(u0.elapsed().as_millis() as u64),
    })?;
    let ports = check_outputs(node, registry, &who, &outputs)?;
    let ms = u0.elapsed().as_millis() as u64;
    let m = cache
        .store(&unit.key, node.op.name(), &node.id, unit.subject.as_deref(), &ports, ms)
        .map_err(|e| format!("node `{who}`: cannot store result: {e}"))?;
    Ok(UnitDone::Computed(m, ms))
}

use crate::cache::PortData as PortRow;

/// Every declared output present, nothing undeclared, each matching its kind's schema.
fn check_outputs<'a>(
    node: &Node,
    registry: &Registry,
    who: &str,
    outputs: &'a crate::op::Outputs,
) -> Result<Vec<PortRow<'a>>, String> {
    let mut rows = Vec::new();
    for d in &node.output_decls {
        let Some(b) = outputs.get(&d.name) else {
            return Err(format!(
                "node `{who}` (op `{}`) produced no output `{}` (a bug in the op)",
                node.op.name(),
                d.name
            ));
        };
        if let Some(kind) = registry.kind(&d.kind) {
            kind.check(b.schema_ref()).map_err(|e| {
                format!(
                    "node `{who}` (op `{}`): output `{}` does not match kind `{}`: {e}",
                    node.op.name(),
                    d.name,
                    d.kind
                )
            })?;
        }
        let digests = table::partition_digests(b).map_err(|e| format!("node `{who}`: {e}"))?;
        rows.push((d.name.clone(), b, digests));
    }
    for k in outputs.keys() {
        if !node.output_decls.iter().any(|d| &d.name == k) {
            return Err(format!(
                "node `{who}` (op `{}`) produced undeclared output `{k}` (a bug in the op)",
                node.op.name()
            ));
        }
    }
    Ok(rows)
}

/// Runs an op in its pool; a panic becomes an error naming the op as buggy.
fn run_guarded(
    node: &Node,
    ctx: &RunCtx<'_>,
    inputs: &Inputs,
    pool: &rayon::ThreadPool,
) -> Result<crate::op::Outputs, OpError> {
    pool.install(|| {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| node.op.run(ctx, inputs))).unwrap_or_else(|p| {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "panic".into());
            Err(OpError::new(format!("internal error (a bug in op `{}`): {msg}", node.op.name())))
        })
    })
}

/// Each node's bottom level: the number of nodes on the longest chain from it to a
/// node nothing depends on (1 for such a node). Finishers count as ends of the graph.
/// `producers[i]` are the distinct nodes `i` reads from, `dependents[j]` the nodes that
/// read from `j` (each once).
fn bottom_levels(producers: &[BTreeSet<usize>], dependents: &[Vec<usize>]) -> Vec<usize> {
    let n = producers.len();
    let mut level = vec![1usize; n];
    let mut left: Vec<usize> = dependents.iter().map(|d| d.len()).collect();
    let mut queue: Vec<usize> = (0..n).filter(|&i| left[i] == 0).collect();
    while let Some(j) = queue.pop() {
        for &p in &producers[j] {
            level[p] = level[p].max(level[j] + 1);
            left[p] -= 1;
            if left[p] == 0 {
                queue.push(p);
            }
        }
    }
    level
}

/// The rayon pool a node runs in: exactly its thread budget.
fn node_pool(threads: usize) -> Result<rayon::ThreadPool, String> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("faceflow-{i}"))
        .build()
        .map_err(|e| format!("cannot start threads: {e}"))
}

/// A sink's outputs as in-memory port states.
fn memory_ports(node: &Node, key: &str, outputs: &crate::op::Outputs) -> Vec<Arc<PortState>> {
    node.output_decls
        .iter()
        .map(|d| {
            let st = PortState {
                port: d.name.clone(),
                source: Source::Memory,
                whole_key: key.to_string(),
                digests: None,
                loaded: OnceLock::new(),
            };
            if let Some(b) = outputs.get(&d.name) {
                let _ = st.loaded.set(Arc::new(b.clone()));
            }
            Arc::new(st)
        })
        .collect()
}

/// The blake3 of a file, hex, or `None` when it cannot be read.
fn file_hash(path: &std::path::Path) -> Option<String> {
    crate::hash::hash_file(path).ok()
}

/// The note of sizes and modification times kept beside a stamp.
fn stat_note_of(stamp: &std::path::Path) -> std::path::PathBuf {
    let mut n = stamp.as_os_str().to_owned();
    n.push(".stat");
    std::path::PathBuf::from(n)
}

/// Whether the export file still holds what its stamp (its blake3 as written) says:
/// when the note beside the stamp vouches for its size and modification time, without
/// reading it; otherwise by its blake3, and a match renews the note.
fn export_unchanged(stamp: &std::path::Path, path: &std::path::Path) -> bool {
    let Ok(text) = std::fs::read_to_string(stamp) else {
        return false;
    };
    let note = stat_note_of(stamp);
    if crate::hash::stat_note_holds(&note, &[path]) {
        return true;
    }
    let same = text.split_whitespace().next().is_some_and(|h| file_hash(path).as_deref() == Some(h));
    if same {
        crate::hash::write_stat_note(&note, &[path]);
    }
    same
}

/// A sink's listing with a `blake3` column: the hash of every listed file as written.
/// The files are hashed only once the clock has passed their times (see `tick_probe`).
fn stamp_listing(cache: &Cache, listing: &RecordBatch) -> Result<RecordBatch, String> {
    use arrow_array::{Array, StringArray};
    let paths = listing
        .column_by_name("path")
        .and_then(|c| c.as_any().downcast_ref::<StringArray>())
        .ok_or("a sink's file listing needs a Utf8 column `path`")?;
    let files: Vec<&std::path::Path> = (0..paths.len()).map(|i| std::path::Path::new(paths.value(i))).collect();
    crate::hash::wait_until_after(&tick_probe(cache), &files);
    let hashes: Vec<String> = (0..paths.len())
        .map(|i| {
            file_hash(std::path::Path::new(paths.value(i)))
                .ok_or_else(|| format!("cannot read back the file it wrote, {}", paths.value(i)))
        })
        .collect::<Result<_, _>>()?;
    let mut fields: Vec<arrow_schema::Field> = listing.schema().fields().iter().map(|f| f.as_ref().clone()).collect();
    let mut cols: Vec<arrow_array::ArrayRef> = listing.columns().to_vec();
    if let Ok(i) = listing.schema().index_of("blake3") {
        fields.remove(i);
        cols.remove(i);
    }
    fields.push(arrow_schema::Field::new("blake3", arrow_schema::DataType::Utf8, false));
    cols.push(Arc::new(StringArray::from(hashes)));
    RecordBatch::try_new(Arc::new(arrow_schema::Schema::new(fields)), cols).map_err(|e| e.to_string())
}

/// The listing remembered under `stamp_key`, if every file in it is still in place
/// with the content it had when the sink wrote it.
fn sink_stamp_hit(cache: &Cache, stamp_key: &str, port: &str) -> Option<RecordBatch> {
    use arrow_array::{Array, StringArray};
    let Lookup::Hit(m) = cache.lookup(stamp_key) else {
        return None;
    };
    let listing = cache.load(&m, port).ok()?;
    let col = |n: &str| listing.column_by_name(n).and_then(|c| c.as_any().downcast_ref::<StringArray>().cloned());
    let (paths, hashes) = (col("path")?, col("blake3")?);
    let files: Vec<&std::path::Path> = (0..paths.len()).map(|i| std::path::Path::new(paths.value(i))).collect();
    let note = sink_stat_path(cache, stamp_key);
    if crate::hash::stat_note_holds(&note, &files) {
        return Some(listing);
    }
    let unchanged = files.iter().zip(0..).all(|(f, i)| file_hash(f).as_deref() == Some(hashes.value(i)));
    if unchanged {
        crate::hash::write_stat_note(&note, &files);
    }
    unchanged.then_some(listing)
}

/// Where a sink stamp's note of its files' sizes and modification times lives.
/// A scratch file for [`crate::hash::wait_until_after`], unique to this process and
/// call. A file's note (size and modification time) only vouches for it when the file
/// is strictly older than the note, and file times come from the kernel's coarse
/// clock; waiting for that clock to pass a file just written, before hashing it,
/// lets the note written after the hash hold on the next run instead of making that
/// run read the file in full again. A change after the wait gets a later time, so
/// nothing goes unseen that the note would not have caught anyway.
fn tick_probe(cache: &Cache) -> std::path::PathBuf {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    cache.root().join("tmp").join(format!(".tick-{}-{n}", std::process::id()))
}

fn sink_stat_path(cache: &Cache, stamp_key: &str) -> std::path::PathBuf {
    cache.root().join("exports").join(format!("sink-{stamp_key}.stat"))
}

/// Runs a finisher: like a sink without inputs, with a view of the run.
#[allow(clippy::too_many_arguments)]
fn run_finisher(
    node: &Node,
    registry: &Registry,
    plan: &Plan,
    cache: &Cache,
    threads: usize,
    progress: &dyn Progress,
    emit: &(dyn Fn(Event) + Sync),
    view: &RunView,
) -> Result<NodeDone, String> {
    let _span = tracing::info_span!("node", id = %node.id, op = node.op.name()).entered();
    let t0 = Instant::now();
    let pool = node_pool(threads)?;
    progress.started(&node.id, 1);
    run_sink(node, registry, plan, &BTreeMap::new(), cache, threads, progress, emit, &pool, t0, Some(view))
}

/// Runs a sink: whole inputs, no cache, outputs kept in memory.
#[allow(clippy::too_many_arguments)]
fn run_sink(
    node: &Node,
    registry: &Registry,
    plan: &Plan,
    inputs: &BTreeMap<String, Arc<PortState>>,
    cache: &Cache,
    threads: usize,
    progress: &dyn Progress,
    emit: &(dyn Fn(Event) + Sync),
    pool: &rayon::ThreadPool,
    t0: Instant,
    run: Option<&RunView>,
) -> Result<NodeDone, String> {
    let key = plan.units.first().map(|u| u.key.clone()).unwrap_or_default();
    let stamp_key = node.op.sink_files().map(|port| {
        let mut h = KeyHasher::new("sink-stamp");
        h.str(&key);
        h.str(port);
        h.finish_hex()
    });
    if let (Some(port), Some(sk)) = (node.op.sink_files(), &stamp_key) {
        if let Some(listing) = sink_stamp_hit(cache, sk, port) {
            emit(Event {
                node: node.id.clone(),
                partition: None,
                outcome: Outcome::Cached,
                reason: Some("the files it wrote for these inputs are in place, unchanged".into()),
                wall_ms: t0.elapsed().as_millis() as u64,
            });
            let ports = memory_ports(node, &key, &BTreeMap::from([(port.to_string(), listing)]));
            let mut record = NodeRecord::finished(
                node,
                &plan_keys(plan),
                &plan.params_hash,
                &plan.input_keys,
                &[],
                t0.elapsed().as_millis() as u64,
                0,
                false,
            );
            record.rows = ports.iter().filter_map(|p| p.loaded.get()).map(|b| b.num_rows() as u64).sum();
            return Ok(NodeDone { ports, record });
        }
    }
    let mut tables = BTreeMap::new();
    for (port, st) in inputs {
        tables.insert(port.clone(), st.load(cache).map_err(|e| format!("input `{port}`: {e}"))?);
    }
    let inputs_v = Inputs::new(tables);
    let node_id = node.id.clone();
    let frac = move |f: f64| progress.progress(&node_id, f);
    let ctx = RunCtx { node: &node.id, params: &node.params, threads, partition: None, progress: &frac, run };
    let mut outputs = run_guarded(node, &ctx, &inputs_v, pool)
        .map_err(|e| format!("node `{}` (op `{}`) failed: {}", node.id, node.op.name(), e.message))?;
    if let (Some(port), Some(sk)) = (node.op.sink_files(), &stamp_key) {
        if let Some(listing) = outputs.get(port) {
            let stamped = stamp_listing(cache, listing)
                .map_err(|e| format!("node `{}` (op `{}`): output `{port}`: {e}", node.id, node.op.name()))?;
            // A stamp that cannot be stored only costs a rerun next time.
            let _ = cache.store(sk, node.op.name(), &node.id, None, &[(port.to_string(), &stamped, None)], 0);
            if let Some(paths) =
                stamped.column_by_name("path").and_then(|c| c.as_any().downcast_ref::<arrow_array::StringArray>())
            {
                use arrow_array::Array;
                let files: Vec<&std::path::Path> =
                    (0..paths.len()).map(|i| std::path::Path::new(paths.value(i))).collect();
                crate::hash::write_stat_note(&sink_stat_path(cache, sk), &files);
            }
            outputs.insert(port.to_string(), stamped);
        }
    }
    check_outputs(node, registry, &node.id, &outputs)?;
    let ms = t0.elapsed().as_millis() as u64;
    emit(Event {
        node: node.id.clone(),
        partition: None,
        outcome: Outcome::Computed,
        reason: Some(
            if run.is_some() {
                "finisher (runs after every other node, on every run)"
            } else {
                "writes files (sinks always run)"
            }
            .into(),
        ),
        wall_ms: ms,
    });
    let ports = memory_ports(node, &key, &outputs);
    let mut record =
        NodeRecord::finished(node, &plan_keys(plan), &plan.params_hash, &plan.input_keys, &[], ms, ms, true);
    record.rows = outputs.values().map(|b| b.num_rows() as u64).sum();
    Ok(NodeDone { ports, record })
}

#[cfg(test)]
mod tests {
    use super::bottom_levels;
    use std::collections::BTreeSet;

    fn levels(edges: &[(usize, usize)], n: usize) -> Vec<usize> {
        let mut producers = vec![BTreeSet::new(); n];
        let mut dependents = vec![Vec::new(); n];
        for &(from, to) in edges {
            if producers[to].insert(from) {
                dependents[from].push(to);
            }
        }
        bottom_levels(&producers, &dependents)
    }

    #[test]
    fn bottom_levels_count_the_longest_chain_to_an_end() {
        // 0 -> 1 -> 2, and a lone node 3.
        assert_eq!(levels(&[(0, 1), (1, 2)], 4), vec![3, 2, 1, 1]);
        // A diamond with a long and a short arm: 0 -> 1 -> 2 -> 4, 0 -> 3 -> 4, and 5 -> 3.
        assert_eq!(levels(&[(0, 1), (1, 2), (2, 4), (0, 3), (3, 4), (5, 3)], 6), vec![4, 3, 2, 2, 1, 3]);
        // A node read twice by the same consumer counts once.
        assert_eq!(levels(&[(0, 1), (0, 1)], 2), vec![2, 1]);
        assert!(levels(&[], 0).is_empty());
    }
}
