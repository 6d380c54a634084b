//! The op catalogue and the data model as Markdown, generated from the declarations
//! (docs/ops.md and docs/data-model.md are these texts; a test keeps them in step).

use crate::op::{ExtraColumns, Partition};
use crate::registry::Registry;

/// One op's entry, in Markdown.
pub fn op_markdown(reg: &Registry, name: &str) -> Option<String> {
    let op = reg.op(name)?;
    let mut s = format!("## `{}`\n\n{}\n\n", op.name(), op.doc());
    s.push_str(&format!(
        "Implementation version {}. {}\n\n",
        op.version(),
        match op.partition() {
            _ if op.finisher() => {
                "A finisher: takes no inputs, runs after every other node of the run, on every run (never cached), \
                 and reads the run's records and tables itself."
            }
            Partition::Whole => "Runs once over all subjects.",
            Partition::PerSubject => "Runs once per subject; each subject is cached on its own.",
        }
    ));
    if !op.sink() && !op.finisher() {
        // Sinks and finishers always run in the coordinating process.
        s.truncate(s.len() - 2);
        s.push_str(&format!(
            " With the Slurm executor each of its tasks asks for {} (a node's `resources` changes that).\n\n",
            op.resources()
        ));
    }
    let ins = op.inputs();
    if !ins.is_empty() {
        s.push_str("Inputs:\n\n| port | kind | required | what |\n|---|---|---|---|\n");
        for p in ins {
            s.push_str(&format!(
                "| `{}` | `{}` | {} | {} |\n",
                p.name,
                p.kind,
                if p.optional { "no" } else { "yes" },
                if p.whole { format!("{} (the whole table, for every subject)", p.doc) } else { p.doc.clone() }
            ));
        }
        s.push('\n');
    }
    let outs = op.outputs();
    if !outs.is_empty() {
        s.push_str("Outputs:\n\n| port | kind | what |\n|---|---|---|\n");
        for p in outs {
            s.push_str(&format!("| `{}` | `{}` | {} |\n", p.name, p.kind, p.doc));
        }
        s.push('\n');
    }
    let params = op.params();
    if !params.is_empty() {
        s.push_str("Parameters:\n\n| name | type | default | what |\n|---|---|---|---|\n");
        for (n, t, d, doc) in crate::graph::param_table(&params) {
            s.push_str(&format!("| `{n}` | {t} | `{d}` | {} |\n", doc.replace('|', "\\|")));
        }
        s.push('\n');
    }
    Some(s)
}

/// The whole op catalogue.
pub fn ops_markdown(reg: &Registry) -> String {
    let mut s = String::from(
        "# Op catalogue\n\nGenerated from the op declarations by `faceflow ops --markdown`; do not edit by hand \
         (a test fails when this file is stale).\n\n",
    );
    for name in reg.op_names() {
        s.push_str(&format!("- [`{name}`](#{})\n", anchor(name)));
    }
    s.push('\n');
    for name in reg.op_names() {
        s.push_str(&op_markdown(reg, name).expect("listed ops exist"));
    }
    s
}

/// Every port kind with its Arrow schema.
pub fn kinds_markdown(reg: &Registry) -> String {
    let mut s = String::from(
        "# Port kinds\n\nGenerated from the kind declarations by `faceflow ops --kinds`; do not edit by hand.\n\n",
    );
    for k in reg.kinds() {
        s.push_str(&format!("## `{}`\n\n{}\n\n", k.name, k.doc));
        if !k.columns.is_empty() {
            s.push_str("| column | Arrow type | what |\n|---|---|---|\n");
            for c in &k.columns {
                s.push_str(&format!("| `{}` | {} | {} |\n", c.name, c.ty, c.doc));
            }
            s.push('\n');
        }
        match &k.extra {
            ExtraColumns::Allowed if !k.columns.is_empty() => s.push_str("Further columns may follow.\n\n"),
            ExtraColumns::Allowed => {}
            ExtraColumns::Numbered { prefix, ty } => {
                s.push_str(&format!("Then columns `{prefix}0`, `{prefix}1`, ... of type {ty}.\n\n"))
            }
        }
    }
    s
}

fn anchor(name: &str) -> String {
    name.chars().filter(|c| c.is_ascii_alphanumeric() || *c == '-' || *c == '_').collect::<String>().to_lowercase()
}
