//! The op interface: what every stage declares (ports, parameters, version) and runs.
//!
//! The engine knows nothing about what an op computes. An op sees its parameters and
//! its input tables, and returns its output tables; it knows nothing about TOML files,
//! the cache or the scheduler.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_schema::{ArrowError, DataType};

/// How an op's work divides.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Partition {
    /// One run over all rows of all inputs.
    Whole,
    /// One run per value of the `subject` column of the inputs: the engine splits the
    /// inputs, caches one entry per subject (keyed by that subject's inputs only) and
    /// concatenates the outputs in subject order.
    PerSubject,
}

/// The name of the partition key column.
pub const PARTITION_COLUMN: &str = "subject";

/// The type a column of a port kind must have.
#[derive(Debug, Clone, PartialEq)]
pub enum ColType {
    /// Exactly this Arrow type.
    Exact(DataType),
    /// `List<Float64>`, `LargeList<Float64>` or `FixedSizeList<Float64>`.
    FloatList,
    /// Any type.
    Any,
}

impl ColType {
    /// Whether a concrete Arrow type satisfies this column type.
    pub fn accepts(&self, dt: &DataType) -> bool {
        match self {
            ColType::Exact(t) => t == dt,
            ColType::FloatList => match dt {
                DataType::List(f) | DataType::LargeList(f) | DataType::FixedSizeList(f, _) => {
                    f.data_type() == &DataType::Float64
                }
                _ => false,
            },
            ColType::Any => true,
        }
    }
}

impl fmt::Display for ColType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ColType::Exact(t) => write!(f, "{t}"),
            ColType::FloatList => write!(f, "List<Float64> or FixedSizeList<Float64>"),
            ColType::Any => write!(f, "any"),
        }
    }
}

/// One column that a port kind requires.
#[derive(Debug, Clone, PartialEq)]
pub struct ColumnSpec {
    /// Column name.
    pub name: &'static str,
    /// Its type.
    pub ty: ColType,
    /// What it holds, with units.
    pub doc: &'static str,
}

/// Which columns beyond the required ones a port kind allows.
#[derive(Debug, Clone, PartialEq)]
pub enum ExtraColumns {
    /// Any further columns.
    Allowed,
    /// Further columns must be named `<prefix>0`, `<prefix>1`, ... and have this type.
    Numbered {
        /// Name prefix, e.g. `x`.
        prefix: &'static str,
        /// Their type.
        ty: DataType,
    },
}

/// A kind of table that flows between ports: a name and the Arrow schema it promises.
#[derive(Debug, Clone, PartialEq)]
pub struct PortKind {
    /// Kind name, used in graph files (e.g. `points`).
    pub name: &'static str,
    /// What one row is.
    pub doc: &'static str,
    /// Required columns, in order.
    pub columns: Vec<ColumnSpec>,
    /// What else may appear.
    pub extra: ExtraColumns,
}

/// The kind that accepts any table.
pub const ANY_KIND: &str = "table";

impl PortKind {
    /// Checks a table against this kind; the error names the column.
    pub fn check(&self, schema: &arrow_schema::Schema) -> Result<(), String> {
        for c in &self.columns {
            match schema.field_with_name(c.name) {
                Ok(f) => {
                    if !c.ty.accepts(f.data_type()) {
                        return Err(format!(
                            "column `{}` has type {} but kind `{}` requires {}",
                            c.name,
                            f.data_type(),
                            self.name,
                            c.ty
                        ));
                    }
                }
                Err(_) => {
                    let have: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
                    return Err(format!(
                        "missing column `{}` required by kind `{}` (columns present: {})",
                        c.name,
                        self.name,
                        have.join(", ")
                    ));
                }
            }
        }
        if let ExtraColumns::Numbered { prefix, ty } = &self.extra {
            let extra: Vec<_> =
                schema.fields().iter().filter(|f| !self.columns.iter().any(|c| c.name == f.name())).collect();
            for (i, f) in extra.iter().enumerate() {
                let want = format!("{prefix}{i}");
                if f.name() != &want || f.data_type() != ty {
                    return Err(format!(
                        "kind `{}` expects numbered columns {prefix}0..{prefix}{} of type {ty}; found `{}` of type {}",
                        self.name,
                        extra.len().saturating_sub(1),
                        f.name(),
                        f.data_type()
                    ));
                }
            }
            if extra.is_empty() {
                return Err(format!("kind `{}` needs at least one column `{prefix}0`", self.name));
            }
        }
        Ok(())
    }
}

/// A declared input or output port.
#[derive(Debug, Clone, PartialEq)]
pub struct PortDecl {
    /// Port name, as written in `in = { NAME = "node.port" }`.
    pub name: String,
    /// Kind name (see [`PortKind`]).
    pub kind: String,
    /// What flows through it.
    pub doc: String,
    /// Inputs only: whether the port may be left unconnected.
    pub optional: bool,
    /// Inputs of per-subject ops only: the port is not split by subject; every
    /// partition sees the whole table (a model, a calibration), and its subjects do not
    /// add partitions.
    pub whole: bool,
}

impl PortDecl {
    /// A required port.
    pub fn new(name: &str, kind: &str, doc: &str) -> PortDecl {
        PortDecl { name: name.into(), kind: kind.into(), doc: doc.into(), optional: false, whole: false }
    }

    /// An input port that may be left unconnected.
    pub fn optional(name: &str, kind: &str, doc: &str) -> PortDecl {
        PortDecl { optional: true, ..PortDecl::new(name, kind, doc) }
    }

    /// The same port, passed whole to every partition of a per-subject op.
    pub fn whole(mut self) -> PortDecl {
        self.whole = true;
        self
    }
}

/// What a path parameter points at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PathRole {
    /// A file the op reads: must exist; its content goes into the cache key.
    InputFile,
    /// A folder the op reads: must exist; its whole content goes into the cache key.
    InputDir,
    /// A file or folder the op reads, either: must exist; content goes into the key.
    Input,
    /// Something the op writes; not checked, not hashed.
    Output,
}

/// The type of a parameter.
#[derive(Debug, Clone, PartialEq)]
pub enum ParamTy {
    /// `true` or `false`.
    Bool,
    /// An integer, optionally bounded (inclusive).
    Int {
        /// Smallest allowed value.
        min: Option<i64>,
        /// Largest allowed value.
        max: Option<i64>,
    },
    /// A float (integers are accepted and converted), optionally bounded (inclusive).
    Float {
        /// Smallest allowed value.
        min: Option<f64>,
        /// Largest allowed value.
        max: Option<f64>,
    },
    /// Any string.
    Str,
    /// One of a fixed set of strings.
    Choice(Vec<&'static str>),
    /// A path, relative to the graph file that sets it.
    Path(PathRole),
    /// An array of values of one type.
    List(Box<ParamTy>),
    /// A table (structure checked by the op itself).
    Table,
    /// Any of several types (e.g. an integer or `"auto"`).
    OneOf(Vec<ParamTy>),
}

impl fmt::Display for ParamTy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ParamTy::Bool => write!(f, "bool"),
            ParamTy::Int { min, max } => {
                write!(f, "integer")?;
                fmt_range(f, min.map(|v| v as f64), max.map(|v| v as f64))
            }
            ParamTy::Float { min, max } => {
                write!(f, "float")?;
                fmt_range(f, *min, *max)
            }
            ParamTy::Str => write!(f, "string"),
            ParamTy::Choice(c) => {
                let q: Vec<String> = c.iter().map(|s| format!("\"{s}\"")).collect();
                write!(f, "one of {}", q.join(", "))
            }
            ParamTy::Path(PathRole::Output) => write!(f, "path (written)"),
            ParamTy::Path(_) => write!(f, "path (read)"),
            ParamTy::List(t) => write!(f, "array of {t}"),
            ParamTy::Table => write!(f, "table"),
            ParamTy::OneOf(ts) => {
                let s: Vec<String> = ts.iter().map(|t| t.to_string()).collect();
                write!(f, "{}", s.join(" or "))
            }
        }
    }
}

fn fmt_range(f: &mut fmt::Formatter<'_>, min: Option<f64>, max: Option<f64>) -> fmt::Result {
    match (min, max) {
        (Some(a), Some(b)) => write!(f, " in [{a}, {b}]"),
        (Some(a), None) => write!(f, " >= {a}"),
        (None, Some(b)) => write!(f, " <= {b}"),
        (None, None) => Ok(()),
    }
}

/// A declared parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamDecl {
    /// Parameter name.
    pub name: &'static str,
    /// Its type.
    pub ty: ParamTy,
    /// Its default; `None` makes the parameter required.
    pub default: Option<toml::Value>,
    /// What it controls, with units and the reason for the default.
    pub doc: &'static str,
}

impl ParamDecl {
    /// A parameter with a default.
    pub fn new(name: &'static str, ty: ParamTy, default: impl Into<toml::Value>, doc: &'static str) -> Self {
        ParamDecl { name, ty, default: Some(default.into()), doc }
    }

    /// A parameter the graph file must set.
    pub fn required(name: &'static str, ty: ParamTy, doc: &'static str) -> Self {
        ParamDecl { name, ty, default: None, doc }
    }
}

/// An op's parameters after validation: every declared parameter present (defaults
/// filled in), integers given for floats converted, paths as written.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    values: toml::Table,
    base_dir: PathBuf,
}

impl Params {
    /// Builds parameters from already-checked values. `base_dir` is the folder of the
    /// graph file that set them, against which relative paths resolve.
    pub fn new(values: toml::Table, base_dir: PathBuf) -> Params {
        Params { values, base_dir }
    }

    /// All values, canonical.
    pub fn values(&self) -> &toml::Table {
        &self.values
    }

    /// The folder relative paths resolve against.
    pub fn base_dir(&self) -> &Path {
        &self.base_dir
    }

    /// A raw value.
    pub fn get(&self, name: &str) -> Option<&toml::Value> {
        self.values.get(name)
    }

    /// A float parameter.
    pub fn f64(&self, name: &str) -> Result<f64, OpError> {
        match self.values.get(name) {
            Some(toml::Value::Float(v)) => Ok(*v),
            Some(toml::Value::Integer(v)) => Ok(*v as f64),
            _ => Err(OpError::new(format!("parameter `{name}` is not a number"))),
        }
    }

    /// An integer parameter.
    pub fn i64(&self, name: &str) -> Result<i64, OpError> {
        match self.values.get(name) {
            Some(toml::Value::Integer(v)) => Ok(*v),
            _ => Err(OpError::new(format!("parameter `{name}` is not an integer"))),
        }
    }

    /// A non-negative integer parameter as usize.
    pub fn usize(&self, name: &str) -> Result<usize, OpError> {
        let v = self.i64(name)?;
        usize::try_from(v).map_err(|_| OpError::new(format!("parameter `{name}` is negative")))
    }

    /// A boolean parameter.
    pub fn bool(&self, name: &str) -> Result<bool, OpError> {
        match self.values.get(name) {
            Some(toml::Value::Boolean(v)) => Ok(*v),
            _ => Err(OpError::new(format!("parameter `{name}` is not a boolean"))),
        }
    }

    /// A string parameter.
    pub fn str(&self, name: &str) -> Result<&str, OpError> {
        match self.values.get(name) {
            Some(toml::Value::String(v)) => Ok(v),
            _ => Err(OpError::new(format!("parameter `{name}` is not a string"))),
        }
    }

    /// A path parameter resolved against the graph file's folder.
    pub fn path(&self, name: &str) -> Result<PathBuf, OpError> {
        let p = self.str(name)?;
        Ok(self.base_dir.join(p))
    }

    /// Deserialises all parameters into an op's own typed struct.
    pub fn parse<T: serde::de::DeserializeOwned>(&self) -> Result<T, OpError> {
        toml::Value::Table(self.values.clone())
            .try_into()
            .map_err(|e: toml::de::Error| OpError::new(format!("parameters: {e}")))
    }

    /// Deserialises one parameter into a typed value.
    pub fn parse_one<T: serde::de::DeserializeOwned>(&self, name: &str) -> Result<T, OpError> {
        let v = self.values.get(name).cloned().ok_or_else(|| OpError::new(format!("parameter `{name}` is missing")))?;
        v.try_into().map_err(|e: toml::de::Error| OpError::new(format!("parameter `{name}`: {e}")))
    }
}

/// An op failed. The message should name the file, column or parameter at fault.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OpError {
    /// What went wrong.
    pub message: String,
}

impl OpError {
    /// An error with a message.
    pub fn new(message: impl Into<String>) -> OpError {
        OpError { message: message.into() }
    }
}

impl fmt::Display for OpError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for OpError {}

impl From<ArrowError> for OpError {
    fn from(e: ArrowError) -> Self {
        OpError::new(format!("arrow: {e}"))
    }
}

/// Input tables of one run, by port name.
#[derive(Debug, Clone, Default)]
pub struct Inputs {
    tables: BTreeMap<String, Arc<RecordBatch>>,
}

impl Inputs {
    /// Wraps a map of tables.
    pub fn new(tables: BTreeMap<String, Arc<RecordBatch>>) -> Inputs {
        Inputs { tables }
    }

    /// A connected input; an error naming the port if it is not connected.
    pub fn get(&self, port: &str) -> Result<&RecordBatch, OpError> {
        self.tables
            .get(port)
            .map(|b| b.as_ref())
            .ok_or_else(|| OpError::new(format!("input port `{port}` is not connected")))
    }

    /// An optional input.
    pub fn opt(&self, port: &str) -> Option<&RecordBatch> {
        self.tables.get(port).map(|b| b.as_ref())
    }

    /// All connected inputs.
    pub fn iter(&self) -> impl Iterator<Item = (&String, &Arc<RecordBatch>)> {
        self.tables.iter()
    }
}

/// Output tables of one run, by port name.
pub type Outputs = BTreeMap<String, RecordBatch>;

/// What an op gets besides its inputs.
pub struct RunCtx<'a> {
    /// The node id in the graph (for messages).
    pub node: &'a str,
    /// The validated parameters.
    pub params: &'a Params,
    /// How many threads this run may use. The engine already runs the op inside a
    /// rayon pool of this size; pass it on to kernels that take explicit parallelism
    /// (e.g. faer's `Par`).
    pub threads: usize,
    /// The subject this run covers, for per-subject ops.
    pub partition: Option<&'a str>,
    /// Where to report progress in [0, 1].
    pub progress: &'a (dyn Fn(f64) + Sync),
    /// Finishers only (see [`Op::finisher`]): a read-only view of the run so far, every
    /// other node's record and outputs. `None` for every other op.
    pub run: Option<&'a crate::exec::RunView>,
}

impl RunCtx<'_> {
    /// Reports progress in [0, 1].
    pub fn progress(&self, fraction: f64) {
        (self.progress)(fraction.clamp(0.0, 1.0));
    }
}

/// What one run of an op asks a cluster scheduler for: with the Slurm executor, each
/// task of a job array computes one partition of one node (or one whole node) with
/// these. The local executor ignores them (it shares `--threads` among running nodes).
/// Ops declare their own defaults ([`Op::resources`]); a graph file overrides them per
/// node (`resources = { cpus = 4, memory = "8G", time = "2:00:00" }`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Resources {
    /// CPUs, which are also the threads the op runs with in its task.
    pub cpus: u32,
    /// Memory in MiB (Slurm's `--mem`).
    pub memory_mb: u64,
    /// Wall-time limit in minutes (Slurm's `--time`).
    pub time_min: u64,
}

impl Resources {
    /// The engine's default request: 1 CPU, 2 GiB, 1 hour.
    pub const DEFAULT: Resources = Resources { cpus: 1, memory_mb: 2048, time_min: 60 };

    /// Parses a memory size as Slurm writes it: an integer with an optional unit
    /// `K`, `M` (the default), `G` or `T` (binary multiples), e.g. `"512M"`, `"8G"`.
    /// Returns MiB, rounded up.
    pub fn parse_memory(s: &str) -> Result<u64, String> {
        let t = s.trim();
        let (num, unit) = match t.find(|c: char| !c.is_ascii_digit()) {
            Some(i) => t.split_at(i),
            None => (t, "M"),
        };
        let bad = || format!("memory `{s}`: expected an integer with an optional unit K, M, G or T (\"8G\", \"500M\")");
        let n: u64 = num.parse().map_err(|_| bad())?;
        let mb = match unit.to_ascii_uppercase().as_str() {
            "K" => n.div_ceil(1024),
            "M" => n,
            "G" => n.checked_mul(1024).ok_or_else(bad)?,
            "T" => n.checked_mul(1024 * 1024).ok_or_else(bad)?,
            _ => return Err(bad()),
        };
        if mb == 0 {
            return Err(format!("memory `{s}`: must be more than 0"));
        }
        Ok(mb)
    }

    /// Parses a time limit in one of Slurm's forms: `minutes`, `minutes:seconds`,
    /// `hours:minutes:seconds`, `days-hours`, `days-hours:minutes` or
    /// `days-hours:minutes:seconds`. Returns minutes, rounded up.
    pub fn parse_time(s: &str) -> Result<u64, String> {
        let bad = || {
            format!(
                "time `{s}`: expected minutes, MM:SS, HH:MM:SS, D-HH, D-HH:MM or D-HH:MM:SS (Slurm's forms), \
                 e.g. \"90\" or \"2:00:00\""
            )
        };
        let num = |x: &str| -> Result<u64, String> {
            if x.is_empty() || !x.chars().all(|c| c.is_ascii_digit()) {
                return Err(bad());
            }
            x.parse().map_err(|_| bad())
        };
        let t = s.trim();
        let (days, rest) = match t.split_once('-') {
            Some((d, r)) => (Some(num(d)?), r),
            None => (None, t),
        };
        let parts: Vec<u64> = rest.split(':').map(num).collect::<Result<_, _>>()?;
        let secs = match (days, parts.as_slice()) {
            (None, [m]) => m * 60,
            (None, [m, s]) => m * 60 + s,
            (None, [h, m, s]) => h * 3600 + m * 60 + s,
            (Some(d), [h]) => d * 86400 + h * 3600,
            (Some(d), [h, m]) => d * 86400 + h * 3600 + m * 60,
            (Some(d), [h, m, s]) => d * 86400 + h * 3600 + m * 60 + s,
            _ => return Err(bad()),
        };
        if secs == 0 {
            return Err(format!("time `{s}`: must be more than 0"));
        }
        Ok(secs.div_ceil(60))
    }
}

impl Default for Resources {
    fn default() -> Self {
        Resources::DEFAULT
    }
}

impl fmt::Display for Resources {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mem = if self.memory_mb.is_multiple_of(1024) {
            format!("{} GiB", self.memory_mb / 1024)
        } else {
            format!("{} MiB", self.memory_mb)
        };
        let time = if self.time_min.is_multiple_of(60) {
            format!("{} h", self.time_min / 60)
        } else {
            format!("{} min", self.time_min)
        };
        write!(f, "{} CPU{}, {mem}, {time}", self.cpus, if self.cpus == 1 { "" } else { "s" })
    }
}

/// A stage: declares its interface once and computes outputs from inputs.
///
/// Adding an op is one file implementing this trait plus one line in the registry.
pub trait Op: Send + Sync + 'static {
    /// The op name used in graph files, e.g. `fringe.decode`.
    fn name(&self) -> &'static str;
    /// A paragraph saying what it does (shown by `faceflow ops NAME` and in docs/).
    fn doc(&self) -> &'static str;
    /// Implementation version: bump it whenever the op's output for the same inputs
    /// and parameters changes, so cached entries are not reused.
    fn version(&self) -> u32;
    /// Declared parameters.
    fn params(&self) -> Vec<ParamDecl> {
        Vec::new()
    }
    /// Declared input ports.
    fn inputs(&self) -> Vec<PortDecl> {
        Vec::new()
    }
    /// Declared output ports.
    fn outputs(&self) -> Vec<PortDecl>;
    /// Ports for given parameters. Ops whose ports are declared in the graph file
    /// (such as `exec`) override this; the default is the static declaration.
    fn ports(&self, params: &Params) -> Result<(Vec<PortDecl>, Vec<PortDecl>), String> {
        let _ = params;
        Ok((self.inputs(), self.outputs()))
    }
    /// Whether the op runs once per subject.
    fn partition(&self) -> Partition {
        Partition::Whole
    }
    /// Whether the op writes files outside the cache (a *sink*, e.g. `save.capture`,
    /// `export.mesh`). Sinks are never cached: they run on every run whose inputs are
    /// available, so deleted output files come back. Their output tables (a listing of
    /// what they wrote) live only in memory for the run.
    fn sink(&self) -> bool {
        false
    }
    /// For a sink: the output port listing the files it wrote, in a Utf8 column
    /// `path`. When a sink names one, the engine remembers the listing and every
    /// file's blake3 under the sink's key, and on a later run with the same key skips
    /// the sink if every listed file is still there with the same content (a deleted
    /// or edited file makes it run again). `None` (the default): the sink runs on
    /// every run.
    fn sink_files(&self) -> Option<&'static str> {
        None
    }
    /// Whether the op is a *finisher*: a run-level sink such as a report. A finisher
    /// declares no input ports and no node may take its outputs as inputs (both are
    /// graph errors). The engine runs it after every other node of the run has
    /// finished (computed, cached, failed or skipped), one finisher at a time with all
    /// the run's threads, never caches it (its outputs live in memory, like a sink's),
    /// and hands it a [`RunView`](crate::exec::RunView) in [`RunCtx::run`]: the
    /// record of every node that finished before it and read access to their tables.
    /// A finisher runs on every run, also when everything else was cached.
    fn finisher(&self) -> bool {
        false
    }
    /// What one run (one partition, for per-subject ops) asks a cluster scheduler
    /// for; see [`Resources`]. The default is [`Resources::DEFAULT`]; ops that need
    /// more (or much less) say so here, and graph files may override it per node.
    fn resources(&self) -> Resources {
        Resources::DEFAULT
    }
    /// Checks beyond the declared types (relations between parameters, say);
    /// each problem as (parameter name, message).
    fn check(&self, params: &Params) -> Vec<(String, String)> {
        let _ = params;
        Vec::new()
    }
    /// Computes the outputs. Must be a pure function of the parameters, the inputs
    /// and the content of the files named by input path parameters.
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError>;
}

#[cfg(test)]
mod tests {
    use super::Resources;

    #[test]
    fn memory_sizes_as_slurm_writes_them() {
        let check =
            |s: &str, want: Result<u64, ()>| assert_eq!(Resources::parse_memory(s).map_err(|_| ()), want, "{s}");
        check("512", Ok(512));
        check("512M", Ok(512));
        check("8G", Ok(8192));
        check("8g", Ok(8192));
        check("1T", Ok(1024 * 1024));
        check("1536K", Ok(2));
        for bad in ["", "G", "8 GB", "-1G", "1.5G", "0", "0M", "99999999999999999999T"] {
            check(bad, Err(()));
        }
    }

    #[test]
    fn time_limits_in_every_slurm_form() {
        let check = |s: &str, want: Result<u64, ()>| assert_eq!(Resources::parse_time(s).map_err(|_| ()), want, "{s}");
        check("90", Ok(90));
        check("1:30", Ok(2));
        check("2:00:00", Ok(120));
        check("1-0", Ok(1440));
        check("1-2:30", Ok(1590));
        check("0-0:0:1", Ok(1));
        for bad in ["", "abc", "1:2:3:4", "1-", "-5", "1-2-3", "0", "0:00:00", "1h"] {
            check(bad, Err(()));
        }
    }

    #[test]
    fn requests_read_as_people_write_them() {
        assert_eq!(Resources::DEFAULT.to_string(), "1 CPU, 2 GiB, 1 h");
        assert_eq!(Resources { cpus: 4, memory_mb: 1500, time_min: 90 }.to_string(), "4 CPUs, 1500 MiB, 90 min");
    }
}
