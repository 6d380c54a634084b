//! faceflow's engine: graph files, validation, typed ports, the op registry, the
//! scheduler (local, or Slurm job arrays), the content-addressed cache and run records.
//!
//! **Architecture invariant:** this crate knows nothing about faces. Ops are opaque
//! values implementing [`op::Op`]; the engine only moves Arrow tables between them.

pub mod cache;
pub mod catalogue;
pub mod diag;
pub mod dot;
pub mod exec;
pub mod expect;
pub mod graph;
pub mod hash;
pub mod op;
pub mod record;
pub mod registry;
pub mod slurm;
pub mod spanned;
pub mod table;

pub use cache::Cache;
pub use diag::{DiagKind, Diagnostic, Diagnostics};
pub use exec::{
    run, run_task, Event, Executor, ExecutorKind, NodeView, Outcome, Progress, Quiet, RunOptions, RunReport, RunView,
    TaskOutcome, TaskSpec,
};
pub use graph::{load, Graph, LoadOptions};
pub use op::{
    ColType, ColumnSpec, ExtraColumns, Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Params, Partition, PathRole,
    PortDecl, PortKind, Resources, RunCtx,
};
pub use registry::Registry;
