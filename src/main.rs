//! The `faceflow` command line: run, check, watch, test, ops, graph, show, cache, and
//! the hidden `task` that a Slurm array task runs.
//!
//! Exit codes: 0 success, 1 a run failed, 2 invalid graph or usage.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{anyhow, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use faceflow_engine::cache::Lookup;
use faceflow_engine::record::RunRecord;
use faceflow_engine::slurm::{SlurmConfig, TaskStatus};
use faceflow_engine::{
    catalogue, dot, Cache, Executor, ExecutorKind, Graph, LoadOptions, Outcome, Progress, Registry, RunOptions,
    TaskSpec,
};

mod interrupt;
mod progress;
mod watch;

#[derive(Parser)]
#[command(name = "faceflow", version, about = "Declarative experiment graphs for dynamic 3-D facial expressions")]
struct Cli {
    /// Show tracing spans (timing of every node); twice for debug detail.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args, Clone)]
struct GraphArgs {
    /// The graph file.
    graph: PathBuf,
    /// Override a parameter: NODE.PARAM=VALUE (VALUE is TOML: quote strings).
    #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
    set: Vec<String>,
}

#[derive(clap::Args, Clone)]
struct ExecArgs {
    /// Cache folder (default: .faceflow/cache next to the graph file).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Threads in all (default: every core).
    #[arg(long, short = 'j')]
    threads: Option<usize>,
    /// Do not write the graph's [[export]] files.
    #[arg(long)]
    no_export: bool,
    /// Where nodes compute: `local` (this process) or `slurm` (job arrays on a shared
    /// cache; docs/cluster.md). Default: the graph's `[graph] executor`, else local.
    #[arg(long, value_enum)]
    executor: Option<ExecutorArg>,
    /// Slurm partition for the arrays (default: sbatch's own, e.g. SBATCH_PARTITION).
    #[arg(long, value_name = "NAME")]
    slurm_partition: Option<String>,
    /// Slurm account for the arrays (default: sbatch's own, e.g. SBATCH_ACCOUNT).
    #[arg(long, value_name = "NAME")]
    slurm_account: Option<String>,
    /// A further sbatch option for every array, e.g. --slurm-arg=--qos=short.
    #[arg(long, value_name = "OPTION", allow_hyphen_values = true)]
    slurm_arg: Vec<String>,
}

#[derive(Clone, Copy, ValueEnum)]
enum ExecutorArg {
    Local,
    Slurm,
}

#[derive(Subcommand)]
enum Cmd {
    /// Validate and run a graph, reusing cached results.
    Run {
        #[command(flatten)]
        g: GraphArgs,
        #[command(flatten)]
        x: ExecArgs,
    },
    /// Rerun a graph whenever the graph file, an included file or an input changes.
    Watch {
        #[command(flatten)]
        g: GraphArgs,
        #[command(flatten)]
        x: ExecArgs,
        /// Milliseconds to gather changes before rerunning.
        #[arg(long, default_value_t = 300)]
        debounce_ms: u64,
    },
    /// Run graphs and check their [[expect]] tables; exit 1 if any expectation fails.
    Test {
        /// Graph files.
        graphs: Vec<PathBuf>,
        /// Override a parameter in every graph: NODE.PARAM=VALUE.
        #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
        set: Vec<String>,
        #[command(flatten)]
        x: ExecArgs,
    },
    /// Validate a graph and report every problem with file:line:col.
    Check {
        #[command(flatten)]
        g: GraphArgs,
    },
    /// List ops, or show one (ports, parameters, defaults).
    Ops {
        /// An op name.
        name: Option<String>,
        /// Print the whole catalogue as Markdown (docs/ops.md).
        #[arg(long)]
        markdown: bool,
        /// Print the port kinds as Markdown (docs/data-model.md's generated part).
        #[arg(long)]
        kinds: bool,
    },
    /// Print the graph as Graphviz dot or Mermaid.
    Graph {
        #[command(flatten)]
        g: GraphArgs,
        #[arg(long, value_enum, default_value = "dot")]
        format: DrawFormat,
    },
    /// Show the schema and first rows of a node's output (computing it if needed).
    Show {
        #[command(flatten)]
        g: GraphArgs,
        /// NODE.PORT
        port: String,
        /// Rows to print.
        #[arg(long, default_value_t = 10)]
        rows: usize,
        #[command(flatten)]
        x: ExecArgs,
    },
    /// Inspect or maintain a cache folder.
    Cache {
        #[command(subcommand)]
        cmd: CacheCmd,
    },
    /// Compute one unit (a node, or one subject of it) into the cache, as a Slurm
    /// array task does; the coordinator writes the arguments into its batch script.
    #[command(hide = true)]
    Task(TaskArgs),
}

#[derive(clap::Args)]
struct TaskArgs {
    #[command(flatten)]
    g: GraphArgs,
    /// Cache folder (default: .faceflow/cache next to the graph file).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Node id.
    #[arg(long)]
    node: String,
    /// Subject, for a per-subject node.
    #[arg(long)]
    partition: Option<String>,
    /// The key the coordinator computed; the task refuses to compute under another.
    #[arg(long)]
    key: String,
    /// The node's task spec (its inputs' cache entries), written by the coordinator.
    #[arg(long, value_name = "FILE")]
    inputs: PathBuf,
    /// Where to write the outcome for the coordinator.
    #[arg(long, value_name = "FILE")]
    status: Option<PathBuf>,
    /// Threads (default: every core).
    #[arg(long, short = 'j')]
    threads: Option<usize>,
}

#[derive(Clone, Copy, ValueEnum)]
enum DrawFormat {
    Dot,
    Mermaid,
}

#[derive(Subcommand)]
enum CacheCmd {
    /// List entries.
    Ls(CacheWhere),
    /// Check every entry's checksums; remove and report corrupt ones.
    Verify(CacheWhere),
    /// Remove interrupted writes and entries no recorded run of any graph uses.
    Gc(CacheWhere),
    /// Remove every entry.
    Clear(CacheWhere),
}

#[derive(clap::Args)]
struct CacheWhere {
    /// The cache folder, or a graph file (then its .faceflow/cache).
    path: PathBuf,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_tracing(cli.verbose);
    let reg = faceflow_nodes::registry();
    match dispatch(cli.cmd, &reg) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn init_tracing(verbose: u8) {
    use tracing_subscriber::fmt::format::FmtSpan;
    let level = match verbose {
        0 => return,
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_span_events(FmtSpan::CLOSE)
        .with_writer(std::io::stderr)
        .init();
}

fn load(g: &GraphArgs, reg: &Registry) -> Result<Graph, ExitCode> {
    faceflow_engine::load(&g.graph, reg, &LoadOptions { overrides: g.set.clone() }).map_err(|d| {
        eprintln!("{d}");
        ExitCode::from(2)
    })
}

fn default_state_dir(graph: &Path) -> PathBuf {
    graph.parent().map(Path::to_path_buf).unwrap_or_default().join(".faceflow")
}

fn dispatch(cmd: Cmd, reg: &Registry) -> Result<ExitCode> {
    match cmd {
        Cmd::Run { g, x } => {
            let graph = match load(&g, reg) {
                Ok(gr) => gr,
                Err(c) => return Ok(c),
            };
            let report = match run_graph(&graph, reg, &x, &g.set, true)? {
                Ok(r) => r,
                Err(c) => return Ok(c),
            };
            Ok(if report.ok() { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Cmd::Watch { g, x, debounce_ms } => {
            let runner = WatchRunner { g: g.clone(), x, last_good: Default::default() };
            watch::watch(&g.graph, reg, std::time::Duration::from_millis(debounce_ms), runner)?;
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Test { graphs, set, x } => {
            let mut failed = 0usize;
            let mut passed = 0usize;
            let mut invalid = false;
            for path in graphs {
                let g = GraphArgs { graph: path.clone(), set: set.clone() };
                let graph = match load(&g, reg) {
                    Ok(gr) => gr,
                    Err(_) => {
                        invalid = true;
                        continue;
                    }
                };
                let report = match run_graph(&graph, reg, &ExecArgs { no_export: true, ..x.clone() }, &set, true)? {
                    Ok(r) => r,
                    Err(c) => return Ok(c),
                };
                if !report.ok() {
                    failed += graph.expects.len().max(1);
                    println!("FAIL {}: the run failed", path.display());
                    continue;
                }
                for e in &graph.expects {
                    let node = &graph.nodes[e.node].id;
                    let v = match report.outputs.get(node, &e.port) {
                        Ok(t) => faceflow_engine::expect::evaluate(e, &t),
                        Err(msg) => {
                            faceflow_engine::expect::Verdict { ok: false, line: format!("FAIL {}: {msg}", e.name) }
                        }
                    };
                    println!("{}", v.line);
                    if v.ok {
                        passed += 1;
                    } else {
                        failed += 1;
                    }
                }
            }
            println!("expectations: {passed} passed, {failed} failed");
            Ok(if invalid {
                ExitCode::from(2)
            } else if failed > 0 {
                ExitCode::from(1)
            } else {
                ExitCode::SUCCESS
            })
        }
        Cmd::Check { g } => match load(&g, reg) {
            Ok(graph) => {
                println!("{}: ok ({} nodes, {} exports)", g.graph.display(), graph.nodes.len(), graph.exports.len());
                Ok(ExitCode::SUCCESS)
            }
            Err(c) => Ok(c),
        },
        Cmd::Ops { name, markdown, kinds } => {
            if markdown {
                print!("{}", catalogue::ops_markdown(reg));
            } else if kinds {
                print!("{}", catalogue::kinds_markdown(reg));
            } else if let Some(n) = name {
                match catalogue::op_markdown(reg, &n) {
                    Some(s) => print!("{s}"),
                    None => {
                        let near = faceflow_engine::diag::nearest(&n, reg.op_names());
                        eprintln!(
                            "unknown op `{n}`{}",
                            if near.is_empty() {
                                String::new()
                            } else {
                                format!("; did you mean {}?", near.join(" or "))
                            }
                        );
                        return Ok(ExitCode::from(2));
                    }
                }
            } else {
                for op in reg.ops() {
                    // The first sentence: up to a full stop followed by a capital letter.
                    let doc = op.doc();
                    let end = doc
                        .char_indices()
                        .find(|&(i, c)| {
                            c == '.'
                                && doc[i + 1..].starts_with(' ')
                                && doc[i + 2..].starts_with(|c: char| c.is_uppercase())
                        })
                        .map(|(i, _)| i)
                        .unwrap_or(doc.len());
                    let first = &doc[..end];
                    println!("{:<18} {}", op.name(), first.trim_end_matches('.'));
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Graph { g, format } => {
            let graph = match load(&g, reg) {
                Ok(gr) => gr,
                Err(c) => return Ok(c),
            };
            match format {
                DrawFormat::Dot => print!("{}", dot::to_dot(&graph)),
                DrawFormat::Mermaid => print!("{}", dot::to_mermaid(&graph)),
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Show { g, port, rows, x } => {
            let graph = match load(&g, reg) {
                Ok(gr) => gr,
                Err(c) => return Ok(c),
            };
            let Some((node, p)) = port.split_once('.') else {
                eprintln!("`{port}`: expected NODE.PORT");
                return Ok(ExitCode::from(2));
            };
            let Some(n) = graph.nodes.iter().find(|n| n.id == node) else {
                let near = faceflow_engine::diag::nearest(node, graph.nodes.iter().map(|n| n.id.as_str()));
                eprintln!(
                    "no node `{node}` in {}{}",
                    g.graph.display(),
                    if near.is_empty() { String::new() } else { format!("; did you mean {}?", near.join(" or ")) }
                );
                return Ok(ExitCode::from(2));
            };
            if !n.output_decls.iter().any(|d| d.name == p) {
                let valid: Vec<&str> = n.output_decls.iter().map(|d| d.name.as_str()).collect();
                eprintln!("node `{node}` has no output `{p}`; its outputs are: {}", valid.join(", "));
                return Ok(ExitCode::from(2));
            }
            let report = match run_graph(&graph, reg, &ExecArgs { no_export: true, ..x }, &g.set, false)? {
                Ok(r) => r,
                Err(c) => return Ok(c),
            };
            let batch = match report.outputs.get(node, p) {
                Ok(b) => b,
                Err(e) => {
                    eprintln!("{e}");
                    return Ok(ExitCode::from(1));
                }
            };
            match print_table(&batch, rows) {
                Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {}
                r => r?,
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Cache { cmd } => cache_cmd(cmd),
        Cmd::Task(t) => task(t, reg),
    }
}

struct WatchRunner {
    g: GraphArgs,
    x: ExecArgs,
    last_good: std::collections::BTreeSet<PathBuf>,
}

impl watch::Runner for WatchRunner {
    fn run_once(&mut self, reg: &Registry, cycle: usize) -> std::collections::BTreeSet<PathBuf> {
        let (graph, files) = watch::graph_files(&self.g.graph, reg, &LoadOptions { overrides: self.g.set.clone() });
        let Some(graph) = graph else {
            eprintln!("[watch] run {cycle}: graph invalid; fix it and save again");
            return files.union(&self.last_good).cloned().collect();
        };
        match run_graph(&graph, reg, &self.x, &self.g.set, true) {
            Ok(Err(_)) => eprintln!("[watch] run {cycle}: cannot run (see above)"),
            Ok(Ok(report)) => {
                let computed = report.computed();
                eprintln!(
                    "[watch] run {cycle}: {} ({} computed: {})",
                    if report.ok() { "ok" } else { "FAILED" },
                    computed.len(),
                    if computed.is_empty() { "nothing".to_string() } else { computed.join(", ") }
                );
            }
            Err(e) => eprintln!("[watch] run {cycle}: error: {e:#}"),
        }
        self.last_good = files.clone();
        files
    }
}

/// Runs a loaded graph as `faceflow run` does; `Err(code)` for a usage problem that has
/// been printed (the Slurm executor without Slurm, say).
fn run_graph(
    graph: &Graph,
    reg: &Registry,
    x: &ExecArgs,
    overrides: &[String],
    loud: bool,
) -> Result<Result<faceflow_engine::RunReport, ExitCode>> {
    let state = default_state_dir(&graph.path);
    let cache_dir = x.cache.clone().unwrap_or_else(|| state.join("cache"));
    let cache = Cache::open(&cache_dir).with_context(|| format!("opening cache {}", cache_dir.display()))?;
    let kind = match x.executor {
        Some(ExecutorArg::Local) => ExecutorKind::Local,
        Some(ExecutorArg::Slurm) => ExecutorKind::Slurm,
        None => graph.executor.unwrap_or(ExecutorKind::Local),
    };
    let executor = match kind {
        ExecutorKind::Local => Executor::Local,
        ExecutorKind::Slurm => match slurm_config(graph, x, overrides, &cache_dir)? {
            Ok(cfg) => Executor::Slurm(cfg),
            Err(msg) => {
                eprintln!("error: {msg}");
                return Ok(Err(ExitCode::from(2)));
            }
        },
    };
    let cache = match fault_hook()? {
        Some(h) => cache.with_write_hook(h),
        None => cache,
    };
    let runs_dir = state.join("runs");
    let previous = RunRecord::latest(&runs_dir, &graph.name);
    let threads = x.threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let sink: Box<dyn Progress> =
        if std::io::stderr().is_terminal() { Box::new(progress::Bars::new(graph)) } else { Box::new(progress::Lines) };
    let opts = RunOptions {
        threads,
        cache,
        runs_dir: Some(runs_dir),
        previous,
        progress: sink.as_ref(),
        exports: !x.no_export,
        executor,
    };
    let report = faceflow_engine::run(graph, reg, &opts);
    drop(sink);
    for (who, why) in &report.corrupt {
        eprintln!("warning: cache entry of `{who}` was corrupt and has been recomputed: {why}");
    }
    for (node, msg) in &report.failures {
        eprintln!("error: {node}: {msg}");
    }
    if loud {
        let computed = report.events.iter().filter(|e| e.outcome == Outcome::Computed).count();
        let cached = report.events.iter().filter(|e| e.outcome == Outcome::Cached).count();
        eprintln!(
            "{}: {} computed, {} cached, {} failed in {:.2} s{}",
            graph.name,
            computed,
            cached,
            report.failures.len(),
            report.record.wall_ms as f64 / 1000.0,
            report.record_path.as_ref().map(|p| format!(" (record: {})", p.display())).unwrap_or_default()
        );
    }
    Ok(Ok(report))
}

/// The Slurm executor's settings: the task command (this binary, the graph, the cache
/// and the overrides, all absolute), partition and account, the run's folder under the
/// cache, and the interrupt flag. `Err` when Slurm is not usable here.
fn slurm_config(
    graph: &Graph,
    x: &ExecArgs,
    overrides: &[String],
    cache_dir: &Path,
) -> Result<Result<SlurmConfig, String>> {
    match std::process::Command::new("sbatch").arg("--version").output() {
        Ok(o) if o.status.success() => {}
        Ok(o) => {
            return Ok(Err(format!(
                "--executor slurm: `sbatch --version` failed: {}",
                String::from_utf8_lossy(&o.stderr).trim()
            )))
        }
        Err(e) => {
            return Ok(Err(format!(
                "--executor slurm: cannot run sbatch ({e}): Slurm's commands must be on PATH (docs/cluster.md)"
            )))
        }
    }
    let abs = |p: &Path| std::path::absolute(p).with_context(|| format!("resolving {}", p.display()));
    let exe = std::env::current_exe().context("finding the faceflow binary for the Slurm tasks")?;
    let cache_abs = abs(cache_dir)?;
    let mut cmd = vec![
        exe.display().to_string(),
        "task".to_string(),
        abs(&graph.path)?.display().to_string(),
        "--cache".to_string(),
        cache_abs.display().to_string(),
    ];
    for o in overrides {
        cmd.push(format!("--set={o}"));
    }
    let stamp = faceflow_engine::record::iso8601(std::time::SystemTime::now()).replace([':', '-'], "");
    let name: String =
        graph.name.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect();
    let work = cache_abs.join("slurm").join(format!("{name}-{stamp}-{}", std::process::id()));
    let mut cfg = SlurmConfig::new(cmd, work);
    cfg.partition = x.slurm_partition.clone();
    cfg.account = x.slurm_account.clone();
    cfg.sbatch_args = x.slurm_arg.clone();
    for (var, field) in [("FACEFLOW_SLURM_SQUEUE_S", &mut cfg.squeue_every), ("FACEFLOW_SLURM_GRACE_S", &mut cfg.grace)]
    {
        if let Ok(v) = std::env::var(var) {
            let secs: f64 = v
                .parse()
                .ok()
                .filter(|s: &f64| s.is_finite() && *s >= 0.0)
                .ok_or_else(|| anyhow!("{var}=`{v}`: expected seconds"))?;
            *field = std::time::Duration::from_secs_f64(secs);
        }
    }
    cfg.interrupt = interrupt::flag()?;
    Ok(Ok(cfg))
}

/// `faceflow task`: one unit into the cache; the outcome also goes to `--status`.
fn task(t: TaskArgs, reg: &Registry) -> Result<ExitCode> {
    let who = match &t.partition {
        Some(p) => format!("{}[{p}]", t.node),
        None => t.node.clone(),
    };
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    println!("faceflow task: {who} of {} on {}, key {}", t.g.graph.display(), host.trim(), t.key);
    let result = (|| -> std::result::Result<faceflow_engine::TaskOutcome, String> {
        let graph = faceflow_engine::load(&t.g.graph, reg, &LoadOptions { overrides: t.g.set.clone() })
            .map_err(|d| format!("the graph no longer loads:\n{d}"))?;
        let text =
            std::fs::read(&t.inputs).map_err(|e| format!("cannot read the task spec {}: {e}", t.inputs.display()))?;
        let spec: TaskSpec = serde_json::from_slice(&text)
            .map_err(|e| format!("the task spec {} is not valid: {e}", t.inputs.display()))?;
        if spec.node != t.node {
            return Err(format!("the task spec {} is for node `{}`, not `{}`", t.inputs.display(), spec.node, t.node));
        }
        let state = default_state_dir(&graph.path);
        let cache_dir = t.cache.clone().unwrap_or_else(|| state.join("cache"));
        let cache = Cache::open(&cache_dir).map_err(|e| format!("opening cache {}: {e}", cache_dir.display()))?;
        let threads =
            t.threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)).max(1);
        faceflow_engine::run_task(&graph, reg, &cache, &spec, t.partition.as_deref(), &t.key, threads)
    })();
    match &result {
        Ok(faceflow_engine::TaskOutcome::Computed { ms }) => println!(
            "faceflow task: {who}: computed in {:.2} s, peak memory {} MiB",
            *ms as f64 / 1000.0,
            faceflow_engine::slurm::peak_memory_mb().unwrap_or(0)
        ),
        Ok(faceflow_engine::TaskOutcome::Cached) => {
            println!("faceflow task: {who}: already in the cache, nothing to do")
        }
        Err(e) => eprintln!("faceflow task: {who}: error: {e}"),
    }
    if let Some(path) = &t.status {
        TaskStatus::of(&result).write(path).with_context(|| format!("writing the task status {}", path.display()))?;
    }
    Ok(if result.is_ok() { ExitCode::SUCCESS } else { ExitCode::from(1) })
}

/// Fault injection for the reliability tests (docs/reliability.md): with
/// `FACEFLOW_FAULT_WRITE=kill@N` the process dies at once (abort: no unwinding, no
/// clean-up, like SIGKILL) just before its N-th cache file write; with `enospc@N` that
/// write and every later one fail with "No space left on device", as on a full disk.
fn fault_hook() -> Result<Option<faceflow_engine::cache::WriteHook>> {
    use std::sync::atomic::{AtomicU64, Ordering};
    let Ok(spec) = std::env::var("FACEFLOW_FAULT_WRITE") else {
        return Ok(None);
    };
    let bad = || anyhow!("FACEFLOW_FAULT_WRITE=`{spec}`: expected kill@N or enospc@N (N >= 1)");
    let (what, n) = spec.split_once('@').ok_or_else(bad)?;
    let n: u64 = n.parse().ok().filter(|&n| n >= 1).ok_or_else(bad)?;
    let kill = match what {
        "kill" => true,
        "enospc" => false,
        _ => return Err(bad()),
    };
    let count = std::sync::Arc::new(AtomicU64::new(0));
    Ok(Some(std::sync::Arc::new(move |_p: &Path| {
        let i = count.fetch_add(1, Ordering::SeqCst) + 1;
        if i < n {
            Ok(())
        } else if kill {
            std::process::abort()
        } else {
            Err(std::io::Error::from_raw_os_error(28))
        }
    })))
}

fn print_table(batch: &arrow_array::RecordBatch, rows: usize) -> std::io::Result<()> {
    use arrow_cast::display::{ArrayFormatter, FormatOptions};
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    writeln!(out, "schema:")?;
    for f in batch.schema().fields() {
        writeln!(out, "  {}: {}{}", f.name(), f.data_type(), if f.is_nullable() { " (nullable)" } else { "" })?;
    }
    for (k, v) in batch.schema().metadata() {
        let short: String = v.chars().take(80).collect();
        writeln!(out, "  metadata {k} = {short}{}", if v.len() > 80 { "..." } else { "" })?;
    }
    writeln!(out, "rows: {}", batch.num_rows())?;
    let opts = FormatOptions::default();
    let fmts: Vec<ArrayFormatter> = batch
        .columns()
        .iter()
        .map(|c| ArrayFormatter::try_new(c.as_ref(), &opts))
        .collect::<Result<_, _>>()
        .map_err(std::io::Error::other)?;
    let names: Vec<String> = batch.schema().fields().iter().map(|f| f.name().clone()).collect();
    let n = rows.min(batch.num_rows());
    let cells: Vec<Vec<String>> = (0..n)
        .map(|r| {
            fmts.iter()
                .map(|f| {
                    let s = f.value(r).to_string();
                    if s.chars().count() > 40 {
                        format!("{}…", s.chars().take(39).collect::<String>())
                    } else {
                        s
                    }
                })
                .collect()
        })
        .collect();
    let widths: Vec<usize> = (0..names.len())
        .map(|c| cells.iter().map(|r| r[c].chars().count()).chain([names[c].chars().count()]).max().unwrap_or(0))
        .collect();
    let line =
        |vals: &[String]| vals.iter().zip(&widths).map(|(v, w)| format!("{v:<w$}")).collect::<Vec<_>>().join(" | ");
    writeln!(out, "{}", line(&names))?;
    writeln!(out, "{}", widths.iter().map(|w| "-".repeat(*w)).collect::<Vec<_>>().join("-+-"))?;
    for r in &cells {
        writeln!(out, "{}", line(r))?;
    }
    Ok(())
}

fn cache_root(p: &Path) -> PathBuf {
    if p.is_file() {
        default_state_dir(p).join("cache")
    } else {
        p.to_path_buf()
    }
}

fn cache_cmd(cmd: CacheCmd) -> Result<ExitCode> {
    match cmd {
        CacheCmd::Ls(w) => {
            let cache = Cache::open(&cache_root(&w.path))?;
            let mut total = 0;
            for (key, m) in cache.list() {
                let bytes = cache.entry_bytes(&key);
                total += bytes;
                match m {
                    Some(m) => println!(
                        "{}  {:<16} {:<20} {:>10} B  {}",
                        &key[..16.min(key.len())],
                        m.op,
                        match &m.partition {
                            Some(p) => format!("{}[{p}]", m.node),
                            None => m.node.clone(),
                        },
                        bytes,
                        m.ports.keys().cloned().collect::<Vec<_>>().join(",")
                    ),
                    None => println!("{}  (unreadable manifest)", &key[..16.min(key.len())]),
                }
            }
            println!("total {total} B");
            Ok(ExitCode::SUCCESS)
        }
        CacheCmd::Verify(w) => {
            let cache = Cache::open(&cache_root(&w.path))?;
            let mut bad = 0;
            let list = cache.list();
            for (key, _) in &list {
                if let Lookup::Corrupt(why) = cache.lookup(key) {
                    bad += 1;
                    println!("corrupt (removed): {key}: {why}");
                }
            }
            println!("{} entries checked, {bad} corrupt", list.len());
            Ok(if bad == 0 { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        CacheCmd::Gc(w) => {
            let root = cache_root(&w.path);
            let cache = Cache::open(&root)?;
            let runs = root.parent().map(|p| p.join("runs")).ok_or_else(|| anyhow!("cache folder has no parent"))?;
            let mut keep = std::collections::HashSet::new();
            let records = RunRecord::all(&runs);
            // Keep what the latest run of each graph used.
            let mut latest: std::collections::BTreeMap<String, &RunRecord> = Default::default();
            for r in &records {
                if latest.get(&r.graph).is_none_or(|x| r.started > x.started) {
                    latest.insert(r.graph.clone(), r);
                }
            }
            for r in latest.values() {
                for n in &r.nodes {
                    keep.insert(n.key.clone());
                    for (_, k) in &n.partitions {
                        keep.insert(k.clone());
                    }
                }
            }
            let tmp = cache.clean_tmp(3600);
            // Slurm run folders kept for their logs, untouched for a week.
            let slurm_runs = faceflow_engine::slurm::clean_run_dirs(&root, 7 * 24 * 3600);
            let mut removed = 0;
            if latest.is_empty() {
                println!("no run records in {}: keeping every entry", runs.display());
            } else {
                for (key, _) in cache.list() {
                    if !keep.contains(&key) {
                        cache.remove(&key);
                        removed += 1;
                    }
                }
            }
            println!(
                "removed {removed} unused entries, {tmp} interrupted writes and {slurm_runs} old Slurm run folders"
            );
            Ok(ExitCode::SUCCESS)
        }
        CacheCmd::Clear(w) => {
            let cache = Cache::open(&cache_root(&w.path))?;
            cache.clear()?;
            println!("cleared {}", cache.root().display());
            Ok(ExitCode::SUCCESS)
        }
    }
}
