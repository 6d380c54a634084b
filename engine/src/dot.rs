//! Drawing a graph: Graphviz dot and Mermaid.

use crate::graph::Graph;

/// The graph in Graphviz dot.
pub fn to_dot(g: &Graph) -> String {
    let mut s =
        format!("digraph \"{}\" {{\n  rankdir=LR;\n  node [shape=box, fontname=\"Helvetica\"];\n", esc(&g.name));
    for n in &g.nodes {
        // Finishers have no edges (they read the whole run after it): drawn dashed.
        let style = if n.op.finisher() { ", style=dashed" } else { "" };
        s.push_str(&format!("  \"{}\" [label=\"{}\\n{}\"{style}];\n", esc(&n.id), esc(&n.id), esc(n.op.name())));
    }
    for n in &g.nodes {
        for (port, (j, sp)) in &n.inputs {
            s.push_str(&format!(
                "  \"{}\" -> \"{}\" [label=\"{}→{}\"];\n",
                esc(&g.nodes[*j].id),
                esc(&n.id),
                esc(sp),
                esc(port)
            ));
        }
    }
    s.push_str("}\n");
    s
}

/// The graph as a Mermaid flowchart.
pub fn to_mermaid(g: &Graph) -> String {
    let id = |s: &str| s.replace(|c: char| !c.is_ascii_alphanumeric() && c != '_', "_");
    let mut s = String::from("flowchart LR\n");
    for n in &g.nodes {
        // Finishers (no edges: they read the whole run after it) as subroutine boxes.
        let (a, b) = if n.op.finisher() { ("[[", "]]") } else { ("[", "]") };
        s.push_str(&format!("  {}{a}\"{}<br/><i>{}</i>\"{b}\n", id(&n.id), n.id, n.op.name()));
    }
    for n in &g.nodes {
        for (port, (j, sp)) in &n.inputs {
            s.push_str(&format!("  {} -->|{}→{}| {}\n", id(&g.nodes[*j].id), sp, port, id(&n.id)));
        }
    }
    s
}

fn esc(s: &str) -> String {
    s.replace('\\', "\\\\").replace('"', "\\\"")
}
