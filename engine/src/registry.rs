//! The registry: every op and port kind a graph may name.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::op::{ExtraColumns, Op, PortKind, ANY_KIND};

/// The keys of a `[nodes.ID]` table that are not parameters.
pub const RESERVED: [&str; 3] = ["op", "in", "resources"];

/// Ops and port kinds by name.
#[derive(Clone, Default)]
pub struct Registry {
    ops: BTreeMap<&'static str, Arc<dyn Op>>,
    kinds: BTreeMap<&'static str, PortKind>,
}

impl Registry {
    /// An empty registry that knows only the `table` kind (any table).
    pub fn new() -> Registry {
        let mut r = Registry::default();
        r.add_kind(PortKind {
            name: ANY_KIND,
            doc: "Any Arrow table; no columns are required.",
            columns: Vec::new(),
            extra: ExtraColumns::Allowed,
        });
        r
    }

    /// Registers an op. Panics on a duplicate name, and on a parameter named like one
    /// of a node's own keys (`op`, `in`, `resources`), which a graph file could not
    /// set: both are programming errors.
    pub fn add(&mut self, op: Arc<dyn Op>) {
        let name = op.name();
        for p in op.params() {
            assert!(!RESERVED.contains(&p.name), "op `{name}` declares parameter `{}`, a node key", p.name);
        }
        assert!(self.ops.insert(name, op).is_none(), "op `{name}` registered twice");
    }

    /// Registers a port kind. Panics on a duplicate name.
    pub fn add_kind(&mut self, kind: PortKind) {
        let name = kind.name;
        assert!(self.kinds.insert(name, kind).is_none(), "kind `{name}` registered twice");
    }

    /// An op by name.
    pub fn op(&self, name: &str) -> Option<&Arc<dyn Op>> {
        self.ops.get(name)
    }

    /// A kind by name.
    pub fn kind(&self, name: &str) -> Option<&PortKind> {
        self.kinds.get(name)
    }

    /// All ops, by name.
    pub fn ops(&self) -> impl Iterator<Item = &Arc<dyn Op>> {
        self.ops.values()
    }

    /// All kinds, by name.
    pub fn kinds(&self) -> impl Iterator<Item = &PortKind> {
        self.kinds.values()
    }

    /// Op names.
    pub fn op_names(&self) -> impl Iterator<Item = &str> {
        self.ops.keys().copied()
    }

    /// Whether an output of kind `from` may feed an input of kind `to`.
    pub fn compatible(&self, from: &str, to: &str) -> bool {
        to == ANY_KIND || from == to
    }
}
