//! Graph files: loading (with includes and `--set` overrides), validation, and the
//! checked [`Graph`] that the executor runs.
//!
//! Two stages, as in ripgrep's flags: first the files are read exactly as written
//! (every key with its span), then they are lowered into a checked `Graph` with resolved
//! ops, typed parameters and port kinds. Every problem found on the way is collected;
//! nothing runs unless there are none.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::ops::Range;
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use crate::diag::{nearest, DiagKind, Diagnostic, Diagnostics, Location, SourceFile};
use crate::exec::ExecutorKind;
use crate::hash::KeyHasher;
use crate::op::{Op, ParamDecl, ParamTy, Params, PathRole, PortDecl, Resources};
use crate::registry::Registry;
use crate::spanned::{self, SEntry, SKind};

/// A checked graph, ready to run. Nodes are in a topological order.
pub struct Graph {
    /// `[graph] name`, or the file stem.
    pub name: String,
    /// The main graph file.
    pub path: PathBuf,
    /// Its folder: relative paths resolve here.
    pub dir: PathBuf,
    /// Every graph file read (main file and includes), for watching.
    pub files: Vec<PathBuf>,
    /// Nodes in topological order.
    pub nodes: Vec<Node>,
    /// `[[export]]` tables.
    pub exports: Vec<Export>,
    /// `[[expect]]` tables, checked; evaluated by `faceflow test`.
    pub expects: Vec<crate::expect::Expect>,
    /// Hash of the whole checked graph (ops, versions, parameters, wiring).
    pub hash: String,
    /// `[graph] executor`: where the graph asks to be run (`--executor` overrides it).
    /// Not part of the hash: it changes no output.
    pub executor: Option<ExecutorKind>,
}

/// One node of a checked graph.
pub struct Node {
    /// Node id (`[nodes.ID]`).
    pub id: String,
    /// The op it runs.
    pub op: Arc<dyn Op>,
    /// Validated parameters.
    pub params: Params,
    /// Declared input ports.
    pub input_decls: Vec<PortDecl>,
    /// Declared output ports.
    pub output_decls: Vec<PortDecl>,
    /// Connected inputs: port -> (index of the producing node, its output port).
    pub inputs: BTreeMap<String, (usize, String)>,
    /// Files and folders the node reads (input path parameters), resolved.
    pub reads: Vec<PathBuf>,
    /// What one run of it asks a cluster scheduler for: the op's defaults with the
    /// node's `resources` table applied. Not part of any key.
    pub resources: Resources,
    /// Where the node is defined.
    pub loc: Location,
}

/// One `[[export]]`.
pub struct Export {
    /// Producing node index.
    pub node: usize,
    /// Its output port.
    pub port: String,
    /// Target path, resolved.
    pub path: PathBuf,
    /// Where the table is defined.
    pub loc: Location,
}

/// A table from the graph file kept with its location for later interpretation.
#[derive(Debug, Clone)]
pub struct RawTable {
    /// Keys with their values and locations.
    pub entries: Vec<(String, toml::Value, Location)>,
    /// Where the table starts.
    pub loc: Location,
}

/// Options for loading a graph.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// `--set NODE.PARAM=VALUE` overrides, as written on the command line.
    pub overrides: Vec<String>,
}

/// Loads, merges and checks a graph file; returns every problem at once on failure.
pub fn load(path: &Path, registry: &Registry, opts: &LoadOptions) -> Result<Graph, Diagnostics> {
    let mut ld = Loader {
        files: Vec::new(),
        diags: Vec::new(),
        main_dir: path.parent().map(Path::to_path_buf).unwrap_or_default(),
    };
    let defs = ld.load_file(path, &mut Vec::new());
    let main_dir = ld.main_dir.clone();
    let mut defs = defs.unwrap_or_default();
    ld.apply_overrides(&mut defs, &opts.overrides);
    let graph = ld.lower(path, &main_dir, defs, registry);
    if ld.diags.is_empty() {
        Ok(graph.expect("a graph without diagnostics is lowered"))
    } else {
        let mut d = ld.diags;
        d.sort_by(|a, b| (&a.loc.file, a.loc.line, a.loc.col).cmp(&(&b.loc.file, b.loc.line, b.loc.col)));
        d.dedup();
        Err(Diagnostics(d))
    }
}

/// The `from` of an `[[export]]` table, when it is a string.
fn export_from(t: &RawTable) -> Option<&str> {
    t.entries.iter().find(|e| e.0 == "from").and_then(|e| e.1.as_str())
}

/// A node after its op, parameters and ports checked out.
type Resolved = (Arc<dyn Op>, Params, Vec<PortDecl>, Vec<PortDecl>, Vec<PathBuf>);

#[derive(Default)]
struct FileDefs {
    name: Option<String>,
    executor: Option<(String, Location)>,
    nodes: Vec<RawNode>,
    exports: Vec<RawTable>,
    expects: Vec<RawTable>,
}

struct RawNode {
    id: String,
    loc: Location,
    /// Whether the node was defined by an included file (for duplicate detection).
    from_include: bool,
    op: Option<(String, Location)>,
    /// (port, "node.port", key location, value location)
    inputs: Vec<(String, String, Location, Location)>,
    /// name -> (value, key location, value location, folder of the defining file)
    params: BTreeMap<String, (toml::Value, Location, Location, PathBuf)>,
    /// `resources = { ... }`: name -> (value, key location, value location)
    resources: BTreeMap<String, (toml::Value, Location, Location)>,
}

struct Loader {
    files: Vec<PathBuf>,
    diags: Vec<Diagnostic>,
    main_dir: PathBuf,
}

impl Loader {
    fn diag(&mut self, kind: DiagKind, loc: Location, message: impl Into<String>) {
        self.diags.push(Diagnostic { kind, loc, message: message.into() });
    }

    fn load_file(&mut self, path: &Path, stack: &mut Vec<PathBuf>) -> Option<FileDefs> {
        let canon = path.canonicalize().unwrap_or_else(|_| path.to_path_buf());
        if stack.contains(&canon) {
            let chain: Vec<String> =
                stack.iter().chain(std::iter::once(&canon)).map(|p| p.display().to_string()).collect();
            self.diag(DiagKind::Cycle, Location::file_only(path), format!("include cycle: {}", chain.join(" -> ")));
            return None;
        }
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) => {
                self.diag(DiagKind::Syntax, Location::file_only(path), format!("cannot read graph file: {e}"));
                return None;
            }
        };
        self.files.push(path.to_path_buf());
        let src = SourceFile::new(path.to_path_buf(), text);
        let doc = match spanned::parse(&src.text) {
            Ok(d) => d,
            Err((span, msg)) => {
                let msg = msg.trim().replace('\n', " ");
                self.diag(DiagKind::Syntax, Location::of(&src, &span), format!("invalid TOML: {msg}"));
                return None;
            }
        };
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let loc = |span: &Range<usize>| Location::of(&src, span);
        let mut includes = Vec::new();
        let mut own = FileDefs::default();
        for top in doc.as_table().unwrap_or(&[]) {
            match top.key.as_str() {
                "graph" => {
                    let Some(entries) = top.value.as_table() else {
                        self.diag(DiagKind::Syntax, loc(&top.value.span), "`graph` must be a table");
                        continue;
                    };
                    for e in entries {
                        match e.key.as_str() {
                            "name" => match e.value.as_str() {
                                Some(s) => own.name = Some(s.to_string()),
                                None => {
                                    self.diag(DiagKind::BadParam, loc(&e.value.span), "`graph.name` must be a string")
                                }
                            },
                            "include" => match &e.value.kind {
                                SKind::Array(items) => {
                                    for it in items {
                                        match it.as_str() {
                                            Some(s) => includes.push((s.to_string(), loc(&it.span))),
                                            None => self.diag(
                                                DiagKind::BadParam,
                                                loc(&it.span),
                                                "`include` entries must be strings (paths)",
                                            ),
                                        }
                                    }
                                }
                                _ => self.diag(
                                    DiagKind::BadParam,
                                    loc(&e.value.span),
                                    "`graph.include` must be an array of paths",
                                ),
                            },
                            "executor" => match e.value.as_str() {
                                Some(s) => own.executor = Some((s.to_string(), loc(&e.value.span))),
                                None => self.diag(
                                    DiagKind::BadParam,
                                    loc(&e.value.span),
                                    "`graph.executor` must be a string: \"local\" or \"slurm\"",
                                ),
                            },
                            other => {
                                let near = nearest(other, ["name", "include", "executor"]);
                                self.diag(
                                    DiagKind::UnknownKey,
                                    loc(&e.key_span),
                                    format!("unknown key `graph.{other}`{}", suggest(&near)),
                                )
                            }
                        }
                    }
                }
                "nodes" => {
                    let Some(entries) = top.value.as_table() else {
                        self.diag(DiagKind::Syntax, loc(&top.value.span), "`nodes` must be a table of tables");
                        continue;
                    };
                    for n in entries {
                        if let Some(node) = self.raw_node(&src, &dir, n) {
                            own.nodes.push(node);
                        }
                    }
                }
                "export" | "expect" => {
                    let SKind::Array(items) = &top.value.kind else {
                        self.diag(
                            DiagKind::BadExport,
                            loc(&top.key_span),
                            format!("`{}` must be written as [[{}]] tables", top.key, top.key),
                        );
                        continue;
                    };
                    for it in items {
                        let Some(entries) = it.as_table() else {
                            self.diag(DiagKind::BadExport, loc(&it.span), "expected a table");
                            continue;
                        };
                        let mut t = RawTable { entries: Vec::new(), loc: loc(&it.span) };
                        for e in entries {
                            let mut v = e.value.to_value();
                            if top.key == "export" && e.key == "path" {
                                if let toml::Value::String(p) = &v {
                                    v = toml::Value::String(rebase(&dir, &self.main_dir, p));
                                }
                            }
                            t.entries.push((e.key.clone(), v, loc(&e.value.span)));
                        }
                        if top.key == "export" {
                            own.exports.push(t);
                        } else {
                            own.expects.push(t);
                        }
                    }
                }
                other => {
                    let near = nearest(other, ["graph", "nodes", "export", "expect"]);
                    self.diag(
                        DiagKind::UnknownKey,
                        loc(&top.key_span),
                        format!("unknown top-level key `{other}`{}", suggest(&near)),
                    );
                }
            }
        }

        // Includes first, in order; then this file's own definitions override them.
        stack.push(canon);
        let mut merged = FileDefs::default();
        let mut origin: HashMap<String, Location> = HashMap::new();
        for (inc, inc_loc) in includes {
            let inc_path = dir.join(&inc);
            if !inc_path.exists() {
                self.diag(
                    DiagKind::MissingFile,
                    inc_loc,
                    format!("included file `{}` does not exist", inc_path.display()),
                );
                continue;
            }
            let Some(sub) = self.load_file(&inc_path, stack) else {
                continue;
            };
            for mut n in sub.nodes {
                if let Some(first) = origin.get(&n.id) {
                    self.diag(
                        DiagKind::DuplicateId,
                        n.loc.clone(),
                        format!("node id `{}` is defined in two included files (first at {first})", n.id),
                    );
                    continue;
                }
                origin.insert(n.id.clone(), n.loc.clone());
                n.from_include = true;
                merged.nodes.push(n);
            }
            merged.exports.extend(sub.exports);
            merged.expects.extend(sub.expects);
            if merged.name.is_none() {
                merged.name = sub.name;
            }
            if merged.executor.is_none() {
                merged.executor = sub.executor;
            }
        }
        stack.pop();
        for n in own.nodes {
            if let Some(base) = merged.nodes.iter_mut().find(|m| m.id == n.id) {
                // Key-level override of an included definition.
                if n.op.is_some() {
                    base.op = n.op;
                }
                for (port, from, kl, l) in n.inputs {
                    base.inputs.retain(|(p, _, _, _)| p != &port);
                    base.inputs.push((port, from, kl, l));
                }
                base.params.extend(n.params);
                base.resources.extend(n.resources);
                base.loc = n.loc;
                base.from_include = false;
            } else {
                merged.nodes.push(n);
            }
        }
        // An export of this file replaces the included files' exports of the same port
        // (so a variant can send an included graph's tables elsewhere).
        let own_from: Vec<&str> = own.exports.iter().filter_map(export_from).collect();
        merged.exports.retain(|t| export_from(t).is_none_or(|f| !own_from.contains(&f)));
        merged.exports.extend(own.exports);
        merged.expects.extend(own.expects);
        if own.name.is_some() {
            merged.name = own.name;
        }
        if own.executor.is_some() {
            merged.executor = own.executor;
        }
        Some(merged)
    }

    fn raw_node(&mut self, src: &SourceFile, dir: &Path, n: &SEntry) -> Option<RawNode> {
        let loc = |span: &Range<usize>| Location::of(src, span);
        let Some(entries) = n.value.as_table() else {
            self.diag(
                DiagKind::Syntax,
                loc(&n.key_span),
                format!("node `{}` must be a table ([nodes.{}])", n.key, n.key),
            );
            return None;
        };
        let mut node = RawNode {
            id: n.key.clone(),
            loc: loc(&n.key_span),
            from_include: false,
            op: None,
            inputs: Vec::new(),
            params: BTreeMap::new(),
            resources: BTreeMap::new(),
        };
        for e in entries {
            match e.key.as_str() {
                "op" => match e.value.as_str() {
                    Some(s) => node.op = Some((s.to_string(), loc(&e.value.span))),
                    None => self.diag(
                        DiagKind::MissingOp,
                        loc(&e.value.span),
                        format!("`op` of node `{}` must be a string", n.key),
                    ),
                },
                "in" => match e.value.as_table() {
                    Some(ports) => {
                        for p in ports {
                            match p.value.as_str() {
                                Some(s) => node.inputs.push((
                                    p.key.clone(),
                                    s.to_string(),
                                    loc(&p.key_span),
                                    loc(&p.value.span),
                                )),
                                None => self.diag(
                                    DiagKind::UnknownPort,
                                    loc(&p.value.span),
                                    format!(
                                        "input `{}` of node `{}` must be a string \"node.port\", not a {}",
                                        p.key,
                                        n.key,
                                        p.value.type_name()
                                    ),
                                ),
                            }
                        }
                    }
                    None => self.diag(
                        DiagKind::UnknownPort,
                        loc(&e.value.span),
                        "`in` must be a table: in = { port = \"node.port\" }",
                    ),
                },
                "resources" => match e.value.as_table() {
                    Some(items) => {
                        for r in items {
                            node.resources
                                .insert(r.key.clone(), (r.value.to_value(), loc(&r.key_span), loc(&r.value.span)));
                        }
                    }
                    None => self.diag(
                        DiagKind::BadParam,
                        loc(&e.value.span),
                        format!(
                            "`resources` of node `{}` must be a table: resources = {{ cpus = 4, memory = \"8G\", \
                             time = \"2:00:00\" }}",
                            n.key
                        ),
                    ),
                },
                _ => {
                    node.params.insert(
                        e.key.clone(),
                        (e.value.to_value(), loc(&e.key_span), loc(&e.value.span), dir.to_path_buf()),
                    );
                }
            }
        }
        Some(node)
    }

    fn apply_overrides(&mut self, defs: &mut FileDefs, overrides: &[String]) {
        for (i, o) in overrides.iter().enumerate() {
            let cli = Location { file: PathBuf::from("<--set>"), line: 1, col: i + 1 };
            let Some((lhs, rhs)) = o.split_once('=') else {
                self.diag(DiagKind::BadOverride, cli, format!("`--set {o}`: expected NODE.PARAM=VALUE"));
                continue;
            };
            let Some((node_id, param)) = lhs.trim().split_once('.') else {
                self.diag(DiagKind::BadOverride, cli, format!("`--set {o}`: expected NODE.PARAM=VALUE"));
                continue;
            };
            let value = match toml::from_str::<toml::Table>(&format!("v = {rhs}")) {
                Ok(t) => t.get("v").cloned().unwrap_or(toml::Value::Boolean(false)),
                Err(e) => {
                    self.diag(
                        DiagKind::BadOverride,
                        cli,
                        format!("`--set {o}`: VALUE must be TOML (quote strings: {param}=\"text\"): {}", e.message()),
                    );
                    continue;
                }
            };
            let ids: Vec<&str> = defs.nodes.iter().map(|n| n.id.as_str()).collect();
            let near = nearest(node_id, ids);
            let Some(node) = defs.nodes.iter_mut().find(|n| n.id == node_id) else {
                self.diag(
                    DiagKind::BadOverride,
                    cli,
                    format!("`--set {o}`: there is no node `{node_id}`{}", suggest(&near)),
                );
                continue;
            };
            // `--set NODE.resources={ cpus = 4 }` or `--set NODE.resources.cpus=4`.
            if param == "resources" {
                match value {
                    toml::Value::Table(t) => {
                        for (k, v) in t {
                            node.resources.insert(k, (v, cli.clone(), cli.clone()));
                        }
                    }
                    _ => self.diag(
                        DiagKind::BadOverride,
                        cli,
                        format!("`--set {o}`: `resources` must be a table, e.g. {node_id}.resources={{cpus=4}}"),
                    ),
                }
                continue;
            }
            if let Some(r) = param.strip_prefix("resources.") {
                node.resources.insert(r.to_string(), (value, cli.clone(), cli));
                continue;
            }
            node.params.insert(param.to_string(), (value, cli.clone(), cli, self.main_dir.clone()));
        }
    }

    fn lower(&mut self, path: &Path, main_dir: &Path, defs: FileDefs, reg: &Registry) -> Option<Graph> {
        let ids: BTreeMap<String, usize> = defs.nodes.iter().enumerate().map(|(i, n)| (n.id.clone(), i)).collect();
        let mut resolved: Vec<Option<Resolved>> = Vec::new();

        // Pass 1: ops, parameters, ports and resource requests of every node.
        let mut resources = Vec::with_capacity(defs.nodes.len());
        for n in &defs.nodes {
            resolved.push(self.lower_node(n, main_dir, reg));
            let base = n.op.as_ref().and_then(|(o, _)| reg.op(o)).map(|o| o.resources()).unwrap_or_default();
            resources.push(self.lower_resources(n, base));
        }
        let executor = match &defs.executor {
            None => None,
            Some((s, l)) => match ExecutorKind::parse(s) {
                Some(k) => Some(k),
                None => {
                    let near = nearest(s, ExecutorKind::NAMES);
                    self.diag(
                        DiagKind::BadParam,
                        l.clone(),
                        format!("`graph.executor` is \"{s}\": expected \"local\" or \"slurm\"{}", suggest(&near)),
                    );
                    None
                }
            },
        };

        // Pass 2: wiring.
        let mut edges: Vec<(usize, usize)> = Vec::new();
        let mut wiring: Vec<BTreeMap<String, (usize, String)>> = vec![BTreeMap::new(); defs.nodes.len()];
        for (i, n) in defs.nodes.iter().enumerate() {
            // Static declarations stand in when the node's parameters did not check out.
            let fallback = n.op.as_ref().and_then(|(o, _)| reg.op(o)).map(|o| o.inputs());
            let decls = resolved[i].as_ref().map(|r| &r.2).or(fallback.as_ref());
            let is_finisher =
                |id: Option<&(String, Location)>| id.and_then(|(o, _)| reg.op(o)).is_some_and(|o| o.finisher());
            for (port, from, kl, l) in &n.inputs {
                if is_finisher(n.op.as_ref()) {
                    self.diag(
                        DiagKind::Finisher,
                        kl.clone(),
                        format!(
                            "node `{}` (op `{}`) is a finisher: it runs after every other node and reads their \
                             outputs itself, so it takes no inputs; remove `{port}` from `in`",
                            n.id,
                            n.op.as_ref().map(|o| o.0.as_str()).unwrap_or("?"),
                        ),
                    );
                    continue;
                }
                if let Some(decls) = decls {
                    if !decls.iter().any(|d| &d.name == port) {
                        let valid: Vec<&str> = decls.iter().map(|d| d.name.as_str()).collect();
                        self.diag(
                            DiagKind::UnknownPort,
                            kl.clone(),
                            format!(
                                "node `{}` (op `{}`) has no input port `{port}`; its inputs are: {}",
                                n.id,
                                n.op.as_ref().map(|o| o.0.as_str()).unwrap_or("?"),
                                list_or_none(&valid)
                            ),
                        );
                        continue;
                    }
                }
                let Some((src_id, src_port)) = from.split_once('.') else {
                    self.diag(
                        DiagKind::UnknownPort,
                        l.clone(),
                        format!("input `{port}` = \"{from}\": expected \"node.port\""),
                    );
                    continue;
                };
                let Some(&j) = ids.get(src_id) else {
                    let near = nearest(src_id, ids.keys().map(String::as_str));
                    self.diag(
                        DiagKind::UnknownPort,
                        l.clone(),
                        format!("input `{port}` refers to unknown node `{src_id}`{}", suggest(&near)),
                    );
                    continue;
                };
                if is_finisher(defs.nodes[j].op.as_ref()) {
                    self.diag(
                        DiagKind::Finisher,
                        l.clone(),
                        format!(
                            "input `{port}` of node `{}` takes `{from}`, an output of the finisher `{src_id}` (op `{}`), \
                             which runs after every other node; export it with [[export]] instead",
                            n.id,
                            defs.nodes[j].op.as_ref().map(|o| o.0.as_str()).unwrap_or("?"),
                        ),
                    );
                    continue;
                }
                edges.push((j, i));
                wiring[i].insert(port.clone(), (j, src_port.to_string()));
                let (Some(dst), Some(srcr)) = (&resolved[i], &resolved[j]) else {
                    continue;
                };
                let Some(out) = srcr.3.iter().find(|d| d.name == src_port) else {
                    let valid: Vec<&str> = srcr.3.iter().map(|d| d.name.as_str()).collect();
                    self.diag(
                        DiagKind::UnknownPort,
                        l.clone(),
                        format!(
                            "node `{src_id}` (op `{}`) has no output port `{src_port}`; its outputs are: {}",
                            srcr.0.name(),
                            list_or_none(&valid)
                        ),
                    );
                    continue;
                };
                let inp = dst.2.iter().find(|d| &d.name == port).expect("checked above");
                if !reg.compatible(&out.kind, &inp.kind) {
                    self.diag(
                        DiagKind::KindMismatch,
                        l.clone(),
                        format!(
                            "port kind mismatch: `{src_id}.{src_port}` is `{}` but input `{port}` of `{}` (op `{}`) takes `{}`",
                            out.kind,
                            n.id,
                            dst.0.name(),
                            inp.kind
                        ),
                    );
                }
            }
            if let Some(r) = &resolved[i] {
                for d in &r.2 {
                    if !d.optional && !n.inputs.iter().any(|(p, _, _, _)| p == &d.name) {
                        self.diag(
                            DiagKind::MissingPort,
                            n.loc.clone(),
                            format!(
                                "node `{}` (op `{}`) needs input `{}` ({}, kind `{}`): add in = {{ {} = \"node.port\" }}",
                                n.id,
                                r.0.name(),
                                d.name,
                                d.doc,
                                d.kind,
                                d.name
                            ),
                        );
                    }
                }
            }
        }

        // Pass 3: cycles.
        let order = match topo_order(defs.nodes.len(), &edges, &defs.nodes) {
            Ok(o) => o,
            Err(cycle) => {
                let names: Vec<&str> = cycle.iter().map(|&i| defs.nodes[i].id.as_str()).collect();
                self.diag(
                    DiagKind::Cycle,
                    defs.nodes[cycle[0]].loc.clone(),
                    format!("the nodes form a cycle: {}", names.join(" -> ")),
                );
                Vec::new()
            }
        };

        // Pass 4: exports.
        let mut exports_raw = Vec::new();
        for t in &defs.exports {
            let mut from = None;
            let mut to = None;
            for (k, v, l) in &t.entries {
                match (k.as_str(), v) {
                    ("from", toml::Value::String(s)) => from = Some((s.clone(), l.clone())),
                    ("path", toml::Value::String(s)) => to = Some((s.clone(), l.clone())),
                    ("from" | "path", _) => {
                        self.diag(DiagKind::BadExport, l.clone(), format!("export `{k}` must be a string"))
                    }
                    (other, _) => self.diag(
                        DiagKind::BadExport,
                        l.clone(),
                        format!("unknown export key `{other}` (exports have `from` and `path`)"),
                    ),
                }
            }
            let (Some((from, fl)), Some((to, tl))) = (from, to) else {
                self.diag(DiagKind::BadExport, t.loc.clone(), "an [[export]] needs `from = \"node.port\"` and `path`");
                continue;
            };
            let ext = Path::new(&to).extension().and_then(|e| e.to_str()).unwrap_or("");
            if !matches!(ext, "parquet" | "arrow" | "csv") {
                self.diag(
                    DiagKind::BadExport,
                    tl.clone(),
                    format!("export path `{to}` must end in .parquet, .arrow or .csv"),
                );
            }
            match self.resolve_ref(&from, &fl, &ids, &resolved, &defs.nodes) {
                Some((j, port)) => exports_raw.push((j, port, main_dir.join(&to), t.loc.clone())),
                None => continue,
            }
        }

        // Pass 5: expectations.
        let mut expects_raw = Vec::new();
        for t in &defs.expects {
            match crate::expect::parse(t) {
                Ok((from, fl, mut e)) => {
                    if let Some((j, port)) = self.resolve_ref(&from, &fl, &ids, &resolved, &defs.nodes) {
                        let kind = resolved[j]
                            .as_ref()
                            .and_then(|r| r.3.iter().find(|d| d.name == port))
                            .and_then(|d| reg.kind(&d.kind));
                        if let (Some(kind), Some((c, cl))) = (kind, &e.column) {
                            if let Some(msg) = static_column_problem(kind, c) {
                                self.diag(DiagKind::BadExpect, cl.clone(), format!("`{from}`: {msg}"));
                            }
                        }
                        e.port = port;
                        expects_raw.push((j, e));
                    }
                }
                Err(errs) => {
                    for (l, m) in errs {
                        self.diag(DiagKind::BadExpect, l, m);
                    }
                }
            }
        }

        if !self.diags.is_empty() {
            return None;
        }

        // Lower in topological order, finishers last (they have neither inputs nor
        // dependents, so this is still a topological order; ties stay by id).
        let mut order = order;
        order.sort_by_key(|&i| resolved[i].as_ref().is_some_and(|r| r.0.finisher()));
        let mut new_index = vec![0usize; defs.nodes.len()];
        for (pos, &i) in order.iter().enumerate() {
            new_index[i] = pos;
        }
        let mut nodes_by_old: Vec<Option<Node>> = Vec::new();
        for (i, (n, r)) in defs.nodes.iter().zip(resolved).enumerate() {
            let (op, params, ins, outs, reads) = r.expect("no diagnostics");
            let inputs = wiring[i].iter().map(|(p, (j, sp))| (p.clone(), (new_index[*j], sp.clone()))).collect();
            nodes_by_old.push(Some(Node {
                id: n.id.clone(),
                op,
                params,
                input_decls: ins,
                output_decls: outs,
                inputs,
                reads,
                resources: resources[i],
                loc: n.loc.clone(),
            }));
        }
        let nodes: Vec<Node> = order.iter().map(|&i| nodes_by_old[i].take().expect("each node once")).collect();
        let exports = exports_raw
            .into_iter()
            .map(|(j, port, path, loc)| Export { node: new_index[j], port, path, loc })
            .collect();
        let expects = expects_raw
            .into_iter()
            .map(|(j, mut e)| {
                e.node = new_index[j];
                e
            })
            .collect();
        let name = defs
            .name
            .clone()
            .unwrap_or_else(|| path.file_stem().and_then(|s| s.to_str()).unwrap_or("graph").to_string());
        let hash = graph_hash(&nodes);
        Some(Graph {
            name,
            path: path.to_path_buf(),
            dir: main_dir.to_path_buf(),
            files: self.files.clone(),
            nodes,
            exports,
            expects,
            hash,
            executor,
        })
    }

    /// The op's resource request with the node's `resources` table applied.
    fn lower_resources(&mut self, n: &RawNode, base: Resources) -> Resources {
        let mut r = base;
        for (k, (v, kl, vl)) in &n.resources {
            let what = format!("`resources.{k}` of node `{}`", n.id);
            match k.as_str() {
                "cpus" => match v {
                    toml::Value::Integer(c) if (1..=4096).contains(c) => r.cpus = *c as u32,
                    _ => self.diag(DiagKind::BadParam, vl.clone(), format!("{what}: expected an integer in [1, 4096]")),
                },
                "memory" => {
                    let parsed = match v {
                        toml::Value::Integer(mb) if *mb > 0 => Ok(*mb as u64),
                        toml::Value::String(s) => Resources::parse_memory(s),
                        _ => Err("expected MiB as an integer, or a string such as \"8G\" or \"500M\"".to_string()),
                    };
                    match parsed {
                        Ok(mb) => r.memory_mb = mb,
                        Err(e) => self.diag(DiagKind::BadParam, vl.clone(), format!("{what}: {e}")),
                    }
                }
                "time" => {
                    let parsed = match v {
                        toml::Value::Integer(m) if *m > 0 => Ok(*m as u64),
                        toml::Value::String(s) => Resources::parse_time(s),
                        _ => Err("expected minutes as an integer, or a string such as \"2:00:00\"".to_string()),
                    };
                    match parsed {
                        Ok(m) => r.time_min = m,
                        Err(e) => self.diag(DiagKind::BadParam, vl.clone(), format!("{what}: {e}")),
                    }
                }
                other => {
                    let near = nearest(other, ["cpus", "memory", "time"]);
                    self.diag(
                        DiagKind::UnknownKey,
                        kl.clone(),
                        format!(
                            "unknown key `resources.{other}` of node `{}`{}{}",
                            n.id,
                            suggest(&near),
                            if near.is_empty() { "; resources are cpus, memory and time" } else { "" }
                        ),
                    );
                }
            }
        }
        r
    }

    fn resolve_ref(
        &mut self,
        from: &str,
        l: &Location,
        ids: &BTreeMap<String, usize>,
        resolved: &[Option<Resolved>],
        nodes: &[RawNode],
    ) -> Option<(usize, String)> {
        let Some((id, port)) = from.split_once('.') else {
            self.diag(DiagKind::BadExport, l.clone(), format!("`{from}`: expected \"node.port\""));
            return None;
        };
        let Some(&j) = ids.get(id) else {
            let near = nearest(id, nodes.iter().map(|n| n.id.as_str()));
            self.diag(
                DiagKind::UnknownPort,
                l.clone(),
                format!("`{from}` refers to unknown node `{id}`{}", suggest(&near)),
            );
            return None;
        };
        if let Some(r) = &resolved[j] {
            if !r.3.iter().any(|d| d.name == port) {
                let valid: Vec<&str> = r.3.iter().map(|d| d.name.as_str()).collect();
                self.diag(
                    DiagKind::UnknownPort,
                    l.clone(),
                    format!(
                        "node `{id}` (op `{}`) has no output port `{port}`; its outputs are: {}",
                        r.0.name(),
                        list_or_none(&valid)
                    ),
                );
                return None;
            }
        }
        Some((j, port.to_string()))
    }

    fn lower_node(&mut self, n: &RawNode, main_dir: &Path, reg: &Registry) -> Option<Resolved> {
        let Some((op_name, op_loc)) = &n.op else {
            self.diag(
                DiagKind::MissingOp,
                n.loc.clone(),
                format!("node `{}` has no `op`; set op = \"...\" (see `faceflow ops`)", n.id),
            );
            return None;
        };
        let Some(op) = reg.op(op_name) else {
            let near = nearest(op_name, reg.op_names());
            self.diag(DiagKind::UnknownOp, op_loc.clone(), format!("unknown op `{op_name}`{}", suggest(&near)));
            return None;
        };
        let decls = op.params();
        let mut values = toml::Table::new();
        let mut ok = true;
        for (k, (v, kl, vl, defdir)) in &n.params {
            let Some(d) = decls.iter().find(|d| d.name == k) else {
                let near = nearest(k, decls.iter().map(|d| d.name));
                let all: Vec<&str> = decls.iter().map(|d| d.name).collect();
                self.diag(
                    DiagKind::UnknownParam,
                    kl.clone(),
                    format!(
                        "op `{op_name}` has no parameter `{k}`{}{}",
                        suggest(&near),
                        if near.is_empty() {
                            format!("; its parameters are: {}", list_or_none(&all))
                        } else {
                            String::new()
                        }
                    ),
                );
                ok = false;
                continue;
            };
            match check_value(&d.ty, v) {
                Ok(mut canon) => {
                    if let (ParamTy::Path(_), toml::Value::String(p)) = (&d.ty, &canon) {
                        canon = toml::Value::String(rebase(defdir, main_dir, p));
                    }
                    values.insert(k.clone(), canon);
                }
                Err(msg) => {
                    self.diag(
                        DiagKind::BadParam,
                        vl.clone(),
                        format!("parameter `{k}` of node `{}` (op `{op_name}`): {msg}", n.id),
                    );
                    ok = false;
                }
            }
        }
        for d in &decls {
            if values.contains_key(d.name) || n.params.contains_key(d.name) {
                continue;
            }
            match &d.default {
                Some(v) => {
                    values.insert(d.name.to_string(), check_value(&d.ty, v).unwrap_or_else(|_| v.clone()));
                }
                None => {
                    self.diag(
                        DiagKind::BadParam,
                        n.loc.clone(),
                        format!(
                            "node `{}` (op `{op_name}`) must set parameter `{}` ({}): {}",
                            n.id, d.name, d.ty, d.doc
                        ),
                    );
                    ok = false;
                }
            }
        }
        if !ok {
            return None;
        }
        let params = Params::new(values, main_dir.to_path_buf());
        for (p, msg) in op.check(&params) {
            let l = n.params.get(&p).map(|x| x.2.clone()).unwrap_or_else(|| n.loc.clone());
            self.diag(DiagKind::BadParam, l, format!("parameter `{p}` of node `{}` (op `{op_name}`): {msg}", n.id));
            ok = false;
        }
        // Files the node reads.
        let mut reads = Vec::new();
        for d in &decls {
            let ParamTy::Path(role) = d.ty else { continue };
            if role == PathRole::Output {
                continue;
            }
            // An empty path means "none" for optional path parameters.
            if params.str(d.name).map(str::is_empty).unwrap_or(true) {
                continue;
            }
            let Ok(p) = params.path(d.name) else { continue };
            let exists = match role {
                PathRole::InputFile => p.is_file(),
                PathRole::InputDir => p.is_dir(),
                _ => p.exists(),
            };
            if !exists {
                let l = n.params.get(d.name).map(|x| x.2.clone()).unwrap_or_else(|| n.loc.clone());
                let what = match role {
                    PathRole::InputFile => "file",
                    PathRole::InputDir => "folder",
                    _ => "file or folder",
                };
                self.diag(
                    DiagKind::MissingFile,
                    l,
                    format!(
                        "node `{}` reads {what} `{}` (parameter `{}`), which does not exist",
                        n.id,
                        p.display(),
                        d.name
                    ),
                );
                ok = false;
            }
            reads.push(p);
        }
        let (ins, outs) = match op.ports(&params) {
            Ok(p) => p,
            Err(msg) => {
                self.diag(DiagKind::BadParam, n.loc.clone(), format!("node `{}`: {msg}", n.id));
                return None;
            }
        };
        if op.finisher() && !ins.is_empty() {
            let names: Vec<&str> = ins.iter().map(|d| d.name.as_str()).collect();
            self.diag(
                DiagKind::Finisher,
                op_loc.clone(),
                format!(
                    "op `{op_name}` of node `{}` is a finisher but declares input ports ({}): a finisher takes no \
                     inputs, it reads the run's outputs after every other node (a bug in the op)",
                    n.id,
                    names.join(", ")
                ),
            );
            return None;
        }
        for d in ins.iter().chain(outs.iter()) {
            if reg.kind(&d.kind).is_none() {
                let near = nearest(&d.kind, reg.kinds().map(|k| k.name));
                self.diag(
                    DiagKind::KindMismatch,
                    n.loc.clone(),
                    format!("node `{}`: port `{}` has unknown kind `{}`{}", n.id, d.name, d.kind, suggest(&near)),
                );
                ok = false;
            }
        }
        if !ok {
            return None;
        }
        Some((Arc::clone(op), params, ins, outs, reads))
    }
}

/// Checks a value against a parameter type; returns its canonical form.
pub fn check_value(ty: &ParamTy, v: &toml::Value) -> Result<toml::Value, String> {
    use toml::Value as V;
    match (ty, v) {
        (ParamTy::Bool, V::Boolean(_)) => Ok(v.clone()),
        (ParamTy::Int { min, max }, V::Integer(i)) => {
            if min.is_some_and(|m| *i < m) || max.is_some_and(|m| *i > m) {
                Err(format!("{i} is out of range: expected {ty}"))
            } else {
                Ok(v.clone())
            }
        }
        (ParamTy::Float { min, max }, V::Float(_) | V::Integer(_)) => {
            let x = match v {
                V::Float(f) => *f,
                V::Integer(i) => *i as f64,
                _ => unreachable!(),
            };
            if !x.is_finite() {
                return Err(format!("{x} is not a finite number"));
            }
            if min.is_some_and(|m| x < m) || max.is_some_and(|m| x > m) {
                Err(format!("{x} is out of range: expected {ty}"))
            } else {
                Ok(V::Float(x))
            }
        }
        (ParamTy::Str | ParamTy::Path(_), V::String(_)) => Ok(v.clone()),
        (ParamTy::Choice(c), V::String(s)) => {
            if c.contains(&s.as_str()) {
                Ok(v.clone())
            } else {
                let near = nearest(s, c.iter().copied());
                Err(format!("\"{s}\" is not {ty}{}", suggest(&near)))
            }
        }
        (ParamTy::List(t), V::Array(items)) => {
            let mut out = Vec::with_capacity(items.len());
            for (i, it) in items.iter().enumerate() {
                out.push(check_value(t, it).map_err(|e| format!("element {i}: {e}"))?);
            }
            Ok(V::Array(out))
        }
        (ParamTy::Table, V::Table(_)) => Ok(v.clone()),
        (ParamTy::OneOf(ts), _) => {
            let mut errs = Vec::new();
            for t in ts {
                match check_value(t, v) {
                    Ok(c) => return Ok(c),
                    Err(e) => errs.push(e),
                }
            }
            Err(format!("expected {ty}, got {} `{v}`", v.type_str()))
        }
        _ => Err(format!("expected {ty}, got {} `{v}`", v.type_str())),
    }
}

fn suggest(near: &[String]) -> String {
    if near.is_empty() {
        String::new()
    } else {
        let q: Vec<String> = near.iter().map(|n| format!("`{n}`")).collect();
        format!("; did you mean {}?", q.join(" or "))
    }
}

fn list_or_none(items: &[&str]) -> String {
    if items.is_empty() {
        "(none)".into()
    } else {
        items.join(", ")
    }
}

/// Re-expresses a path written relative to `from_dir` relative to `main_dir`
/// (lexically; absolute paths stay as they are).
fn rebase(from_dir: &Path, main_dir: &Path, p: &str) -> String {
    let path = Path::new(p);
    if path.is_absolute() || from_dir == main_dir {
        return p.to_string();
    }
    let rel = from_dir.strip_prefix(main_dir).unwrap_or(from_dir);
    normalize(&rel.join(path)).to_string_lossy().into_owned()
}

fn normalize(p: &Path) -> PathBuf {
    let mut out: Vec<Component> = Vec::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => match out.last() {
                Some(Component::Normal(_)) => {
                    out.pop();
                }
                _ => out.push(c),
            },
            _ => out.push(c),
        }
    }
    out.iter().collect()
}

/// Kahn's algorithm with ties broken by node id; on a cycle returns its nodes.
fn topo_order(n: usize, edges: &[(usize, usize)], nodes: &[RawNode]) -> Result<Vec<usize>, Vec<usize>> {
    let mut g = petgraph::graph::DiGraph::<usize, ()>::new();
    let idx: Vec<_> = (0..n).map(|i| g.add_node(i)).collect();
    let uniq: BTreeSet<(usize, usize)> = edges.iter().copied().collect();
    for &(a, b) in &uniq {
        g.add_edge(idx[a], idx[b], ());
    }
    let mut indeg: Vec<usize> = vec![0; n];
    for &(_, b) in &uniq {
        indeg[b] += 1;
    }
    let mut ready: BTreeSet<(&str, usize)> =
        (0..n).filter(|&i| indeg[i] == 0).map(|i| (nodes[i].id.as_str(), i)).collect();
    let mut order = Vec::with_capacity(n);
    while let Some(first) = ready.pop_first() {
        let i = first.1;
        order.push(i);
        for nb in g.neighbors(idx[i]) {
            let j = g[nb];
            indeg[j] -= 1;
            if indeg[j] == 0 {
                ready.insert((nodes[j].id.as_str(), j));
            }
        }
    }
    if order.len() == n {
        return Ok(order);
    }
    // Find one cycle among the remaining nodes by walking predecessors: every remaining
    // node has one (its in-degree never reached 0), whereas a node downstream of a
    // cycle may have no remaining successor (found by tests/fuzz.rs).
    let remaining: BTreeSet<usize> = (0..n).filter(|i| !order.contains(i)).collect();
    let start = *remaining.iter().next().expect("a cycle has nodes");
    let mut path = vec![start];
    let mut seen = HashMap::new();
    seen.insert(start, 0usize);
    let mut cur = start;
    loop {
        let next = uniq
            .iter()
            .find(|(a, b)| *b == cur && remaining.contains(a))
            .map(|(a, _)| *a)
            .expect("every remaining node has a remaining predecessor");
        if let Some(&pos) = seen.get(&next) {
            // The walk went against the edges: reverse it.
            let mut cyc = path[pos..].to_vec();
            cyc.push(next);
            cyc.reverse();
            return Err(cyc);
        }
        seen.insert(next, path.len());
        path.push(next);
        cur = next;
    }
}

fn graph_hash(nodes: &[Node]) -> String {
    let mut h = KeyHasher::new("graph");
    h.usize(nodes.len());
    for n in nodes {
        h.str(&n.id);
        h.str(n.op.name());
        h.u64(u64::from(n.op.version()));
        h.value(&toml::Value::Table(n.params.values().clone()));
        h.usize(n.inputs.len());
        for (p, (j, sp)) in &n.inputs {
            h.str(p);
            h.str(&nodes[*j].id);
            h.str(sp);
        }
    }
    h.finish_hex()
}

/// The declared parameters of an op, for documentation.
pub fn param_table(decls: &[ParamDecl]) -> Vec<(String, String, String, String)> {
    decls
        .iter()
        .map(|d| {
            (
                d.name.to_string(),
                d.ty.to_string(),
                d.default.as_ref().map(|v| v.to_string()).unwrap_or_else(|| "(required)".into()),
                d.doc.to_string(),
            )
        })
        .collect()
}

/// What can be said about an expectation's column from the port kind alone.
fn static_column_problem(kind: &crate::op::PortKind, column: &str) -> Option<String> {
    use crate::op::{ColType, ExtraColumns};
    use arrow_schema::DataType;
    if let Some(c) = kind.columns.iter().find(|c| c.name == column) {
        let numeric = match &c.ty {
            ColType::Exact(t) => t.is_numeric() || t == &DataType::Boolean,
            ColType::FloatList => false,
            ColType::Any => true,
        };
        return (!numeric).then(|| format!("column `{column}` of kind `{}` is {}, not numeric", kind.name, c.ty));
    }
    match &kind.extra {
        ExtraColumns::Numbered { prefix, .. } => {
            let ok =
                column.strip_prefix(prefix).is_some_and(|r| !r.is_empty() && r.chars().all(|ch| ch.is_ascii_digit()));
            (!ok).then(|| {
                let names: Vec<&str> = kind.columns.iter().map(|c| c.name).collect();
                format!(
                    "kind `{}` has no column `{column}` (it has {}, {prefix}0, {prefix}1, ...)",
                    kind.name,
                    names.join(", ")
                )
            })
        }
        ExtraColumns::Allowed => None,
    }
}
