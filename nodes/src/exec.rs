//! `exec`: a process plugin. Runs any command (a Python script, say) that reads its
//! inputs as Arrow IPC streams and writes its outputs as Arrow IPC streams. Ports and
//! their kinds are declared in the graph file and checked like any op's.
//!
//! Protocol (docs/plugins.md):
//! - one input port: its table arrives on stdin as an Arrow IPC stream; with several,
//!   each is written to a file whose path is in `FACEFLOW_IN_<PORT>` (upper case), and
//!   stdin is empty;
//! - one output port: the command writes an Arrow IPC stream on stdout; with several,
//!   it writes each to the file named by `FACEFLOW_OUT_<PORT>`;
//! - `FACEFLOW_PARAMS` holds the node's `params` table as JSON, `FACEFLOW_NODE` the
//!   node id, `FACEFLOW_SUBJECT` the subject when the plugin runs per subject,
//!   `FACEFLOW_THREADS` the thread budget;
//! - exit status 0 means success; anything else fails the node with the command's
//!   stderr shown. Nothing is cached from a failed run.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use faceflow_engine::table::{read_ipc_stream, write_ipc_stream};
use faceflow_engine::{
    Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Params, Partition, PathRole, PortDecl, RunCtx,
};

/// See [`Op::doc`].
pub struct Exec;

fn port_table(params: &Params, key: &str) -> Result<BTreeMap<String, String>, String> {
    match params.get(key) {
        Some(toml::Value::Table(t)) => t
            .iter()
            .map(|(k, v)| match v {
                toml::Value::String(s) => Ok((k.clone(), s.clone())),
                _ => Err(format!("`{key}.{k}` must be a kind name (a string)")),
            })
            .collect(),
        _ => Err(format!("`{key}` must be a table of port = \"kind\"")),
    }
}

impl Op for Exec {
    fn name(&self) -> &'static str {
        "exec"
    }
    fn doc(&self) -> &'static str {
        "Runs an external command as a node (a process plugin). Inputs go to it as Arrow IPC streams (stdin for one \
         input, files named by FACEFLOW_IN_<PORT> for several); outputs come back as Arrow IPC streams (stdout for one \
         output, files named by FACEFLOW_OUT_<PORT> for several). Ports and kinds are declared with `inputs` and \
         `outputs`; the command line, `params` and the content of `script` are part of the cache key. A non-zero exit, \
         an output that does not match its kind, a timeout or a missing command fail the node; nothing is cached then. \
         See docs/plugins.md."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::required(
                "command",
                ParamTy::List(Box::new(ParamTy::Str)),
                "program and arguments, e.g. [\"python3\", \"smooth.py\"]; relative program paths resolve against the graph file's folder",
            ),
            ParamDecl::new(
                "script",
                ParamTy::Path(PathRole::InputFile),
                "",
                "the script file the command runs, relative to the graph file; its content goes into the cache key (empty: none)",
            ),
            ParamDecl::new("inputs", ParamTy::Table, toml::Value::Table(toml::Table::new()), "input ports: { port = \"kind\" }"),
            ParamDecl::required("outputs", ParamTy::Table, "output ports: { port = \"kind\" } (at least one)"),
            ParamDecl::new("params", ParamTy::Table, toml::Value::Table(toml::Table::new()), "parameters passed to the command as JSON in FACEFLOW_PARAMS"),
            ParamDecl::new("timeout_s", ParamTy::Float { min: Some(0.001), max: None }, 600.0, "seconds before the command is killed and the node fails"),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        Vec::new()
    }
    fn ports(&self, params: &Params) -> Result<(Vec<PortDecl>, Vec<PortDecl>), String> {
        let ins = port_table(params, "inputs")?;
        let outs = port_table(params, "outputs")?;
        if outs.is_empty() {
            return Err("`outputs` must declare at least one port".into());
        }
        Ok((
            ins.iter().map(|(p, k)| PortDecl::new(p, k, "plugin input")).collect(),
            outs.iter().map(|(p, k)| PortDecl::new(p, k, "plugin output")).collect(),
        ))
    }
    fn check(&self, params: &Params) -> Vec<(String, String)> {
        match params.get("command") {
            Some(toml::Value::Array(a)) if a.is_empty() => vec![("command".into(), "must name a program".into())],
            _ => Vec::new(),
        }
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        run_exec(ctx, inputs)
    }
}

/// The same plugin, run once per subject (`op = "exec.subject"`).
pub struct ExecPerSubject;

impl Op for ExecPerSubject {
    fn name(&self) -> &'static str {
        "exec.subject"
    }
    fn doc(&self) -> &'static str {
        "Like `exec`, but run once per subject: the engine splits every input with a `subject` column and caches each \
         subject's outputs on their own. FACEFLOW_SUBJECT names the subject."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        Exec.params()
    }
    fn outputs(&self) -> Vec<PortDecl> {
        Vec::new()
    }
    fn ports(&self, params: &Params) -> Result<(Vec<PortDecl>, Vec<PortDecl>), String> {
        Exec.ports(params)
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn check(&self, params: &Params) -> Vec<(String, String)> {
        Exec.check(params)
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        run_exec(ctx, inputs)
    }
}

fn run_exec(ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
    let p = ctx.params;
    let argv: Vec<String> = p.parse_one("command")?;
    let outs = port_table(p, "outputs").map_err(OpError::new)?;
    let ins = port_table(p, "inputs").map_err(OpError::new)?;
    let timeout = Duration::from_secs_f64(p.f64("timeout_s")?);
    let params_json =
        serde_json::to_string(&toml_to_json(p.get("params").unwrap_or(&toml::Value::Table(Default::default()))))
            .map_err(|e| OpError::new(e.to_string()))?;
    let work = tempdir(ctx.node)?;
    let base = p.base_dir().to_path_buf();
    let mut program = PathBuf::from(&argv[0]);
    if program.components().count() > 1 && program.is_relative() {
        program = base.join(program);
    }
    let mut cmd = Command::new(&program);
    cmd.args(&argv[1..])
        .current_dir(if base.as_os_str().is_empty() { PathBuf::from(".") } else { base.clone() })
        .env("FACEFLOW_PARAMS", &params_json)
        .env("FACEFLOW_NODE", ctx.node)
        .env("FACEFLOW_THREADS", ctx.threads.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .stdin(Stdio::piped());
    if let Some(s) = ctx.partition {
        cmd.env("FACEFLOW_SUBJECT", s);
    }
    // Inputs.
    let mut stdin_bytes = Vec::new();
    if ins.len() == 1 {
        let (port, _) = ins.iter().next().expect("one input");
        write_ipc_stream(inputs.get(port)?, &mut stdin_bytes)?;
    } else {
        for port in ins.keys() {
            let f = work.join(format!("in-{port}.arrows"));
            let mut bytes = Vec::new();
            write_ipc_stream(inputs.get(port)?, &mut bytes)?;
            std::fs::write(&f, bytes).map_err(|e| OpError::new(format!("{}: {e}", f.display())))?;
            cmd.env(format!("FACEFLOW_IN_{}", port.to_uppercase()), &f);
        }
    }
    let out_files: BTreeMap<String, PathBuf> =
        outs.keys().map(|o| (o.clone(), work.join(format!("out-{o}.arrows")))).collect();
    if outs.len() > 1 {
        for (o, f) in &out_files {
            cmd.env(format!("FACEFLOW_OUT_{}", o.to_uppercase()), f);
        }
    }
    let shown = argv.join(" ");
    let mut child = cmd.spawn().map_err(|e| {
        let _ = std::fs::remove_dir_all(&work);
        if e.kind() == std::io::ErrorKind::NotFound {
            OpError::new(format!("command not found: `{}` (from command = [{}])", argv[0], quoted(&argv)))
        } else {
            OpError::new(format!("cannot start `{shown}`: {e}"))
        }
    })?;
    let mut stdin = child.stdin.take().expect("piped");
    let writer = std::thread::spawn(move || {
        let _ = stdin.write_all(&stdin_bytes);
    });
    let mut out_pipe = child.stdout.take().expect("piped");
    let mut err_pipe = child.stderr.take().expect("piped");
    let reader = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = out_pipe.read_to_end(&mut v);
        v
    });
    let err_reader = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = err_pipe.read_to_end(&mut v);
        v
    });
    let t0 = Instant::now();
    let status = loop {
        match child.try_wait().map_err(|e| OpError::new(e.to_string()))? {
            Some(s) => break s,
            None if t0.elapsed() > timeout => {
                let _ = child.kill();
                let _ = child.wait();
                let _ = std::fs::remove_dir_all(&work);
                return Err(OpError::new(format!(
                    "`{shown}` timed out after {:.1} s (timeout_s)",
                    timeout.as_secs_f64()
                )));
            }
            None => std::thread::sleep(Duration::from_millis(5)),
        }
    };
    let _ = writer.join();
    let stdout = reader.join().unwrap_or_default();
    let stderr = String::from_utf8_lossy(&err_reader.join().unwrap_or_default()).to_string();
    if !status.success() {
        let _ = std::fs::remove_dir_all(&work);
        return Err(OpError::new(format!(
            "`{shown}` exited with {}; its stderr:\n{}",
            status,
            indent(stderr.trim_end())
        )));
    }
    let mut result = Outputs::new();
    for (o, f) in &out_files {
        let bytes = if outs.len() == 1 {
            stdout.clone()
        } else {
            std::fs::read(f)
                .map_err(|e| OpError::new(format!("`{shown}` did not write output `{o}` to {}: {e}", f.display())))?
        };
        let batch = read_ipc_stream(&bytes).map_err(|e| {
            OpError::new(format!(
                "output `{o}` of `{shown}` is not an Arrow IPC stream ({e}); stderr:\n{}",
                indent(stderr.trim_end())
            ))
        })?;
        result.insert(o.clone(), batch);
    }
    let _ = std::fs::remove_dir_all(&work);
    Ok(result)
}

fn quoted(argv: &[String]) -> String {
    argv.iter().map(|a| format!("\"{a}\"")).collect::<Vec<_>>().join(", ")
}

fn indent(s: &str) -> String {
    s.lines().map(|l| format!("    {l}")).collect::<Vec<_>>().join("\n")
}

fn tempdir(node: &str) -> Result<PathBuf, OpError> {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let safe: String = node.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '_' }).collect();
    let d = std::env::temp_dir().join(format!("faceflow-exec-{safe}-{}-{t}", std::process::id()));
    std::fs::create_dir_all(&d).map_err(|e| OpError::new(format!("{}: {e}", d.display())))?;
    Ok(d)
}

/// TOML to JSON for FACEFLOW_PARAMS.
pub fn toml_to_json(v: &toml::Value) -> serde_json::Value {
    match v {
        toml::Value::String(s) => serde_json::Value::String(s.clone()),
        toml::Value::Integer(i) => serde_json::Value::from(*i),
        toml::Value::Float(f) => serde_json::Value::from(*f),
        toml::Value::Boolean(b) => serde_json::Value::Bool(*b),
        toml::Value::Datetime(d) => serde_json::Value::String(d.to_string()),
        toml::Value::Array(a) => serde_json::Value::Array(a.iter().map(toml_to_json).collect()),
        toml::Value::Table(t) => {
            serde_json::Value::Object(t.iter().map(|(k, v)| (k.clone(), toml_to_json(v))).collect())
        }
    }
}
