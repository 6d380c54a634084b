//! Run records: `.faceflow/runs/<time>-<graph>.json`, one per run.

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::cache::Manifest;
use crate::exec::Outcome;
use crate::graph::{Graph, Node};

/// What one run did.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunRecord {
    /// faceflow version that ran.
    pub faceflow_version: String,
    /// Graph name.
    pub graph: String,
    /// Graph file.
    pub graph_path: String,
    /// Hash of the checked graph.
    pub graph_hash: String,
    /// Start time, UTC, ISO 8601.
    pub started: String,
    /// Wall time of the whole run.
    pub wall_ms: u64,
    /// Threads used.
    pub threads: usize,
    /// One record per node, in topological order.
    pub nodes: Vec<NodeRecord>,
    /// Files exported.
    pub exports: Vec<String>,
}

/// What happened to one node.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct NodeRecord {
    /// Node id.
    pub node: String,
    /// Op name.
    pub op: String,
    /// Op implementation version.
    pub op_version: u32,
    /// Cache key (for per-subject nodes: a key per subject in `partitions`).
    pub key: String,
    /// Per-subject keys.
    pub partitions: Vec<(String, String)>,
    /// Hash of the canonical parameters.
    pub params_hash: String,
    /// Keys of the inputs, `port=key`.
    pub input_keys: Vec<String>,
    /// Cached, computed (at least one partition computed), failed or skipped.
    pub outcome: Outcome,
    /// Wall time in this run.
    pub wall_ms: u64,
    /// Time spent computing (zero when cached).
    pub compute_ms: u64,
    /// Rows over all output ports.
    pub rows: u64,
    /// Bytes over all output ports.
    pub bytes: u64,
    /// Error message, for failures.
    pub error: Option<String>,
}

impl NodeRecord {
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn finished(
        node: &Node,
        keys: &[(Option<String>, String)],
        params_hash: &str,
        input_keys: &[String],
        manifests: &[Manifest],
        wall_ms: u64,
        compute_ms: u64,
        computed: bool,
    ) -> NodeRecord {
        let rows = manifests.iter().flat_map(|m| m.ports.values()).map(|p| p.rows).sum();
        let bytes = manifests.iter().flat_map(|m| m.ports.values()).map(|p| p.bytes).sum();
        let partitions: Vec<(String, String)> =
            keys.iter().filter_map(|(s, k)| s.as_ref().map(|s| (s.clone(), k.clone()))).collect();
        let key = if partitions.is_empty() {
            keys.first().map(|k| k.1.clone()).unwrap_or_default()
        } else {
            let mut h = crate::hash::KeyHasher::new("partition-set");
            for (s, k) in &partitions {
                h.str(s);
                h.str(k);
            }
            h.finish_hex()
        };
        NodeRecord {
            node: node.id.clone(),
            op: node.op.name().to_string(),
            op_version: node.op.version(),
            key,
            partitions,
            params_hash: params_hash.to_string(),
            input_keys: input_keys.to_vec(),
            // Whether this run computed any of it: not a matter of time spent (waiting for
            // another process's lock on a key takes time, and then reuses its entry).
            outcome: if computed { Outcome::Computed } else { Outcome::Cached },
            wall_ms,
            compute_ms,
            rows,
            bytes,
            error: None,
        }
    }

    pub(crate) fn failed(node: &Node, msg: String) -> NodeRecord {
        NodeRecord {
            node: node.id.clone(),
            op: node.op.name().to_string(),
            op_version: node.op.version(),
            key: String::new(),
            partitions: Vec::new(),
            params_hash: String::new(),
            input_keys: Vec::new(),
            outcome: Outcome::Failed,
            wall_ms: 0,
            compute_ms: 0,
            rows: 0,
            bytes: 0,
            error: Some(msg),
        }
    }

    pub(crate) fn skipped(node: &Node, why: &str) -> NodeRecord {
        NodeRecord { outcome: Outcome::Skipped, error: Some(why.into()), ..NodeRecord::failed(node, String::new()) }
    }

    /// Whether the per-subject keys differ from `keys` (files read changed, say).
    pub(crate) fn file_keys_changed(&self, keys: &[(Option<String>, String)]) -> bool {
        let mine: Vec<&String> =
            if self.partitions.is_empty() { vec![&self.key] } else { self.partitions.iter().map(|p| &p.1).collect() };
        let theirs: Vec<&String> = keys.iter().map(|k| &k.1).collect();
        mine != theirs
    }
}

impl RunRecord {
    pub(crate) fn new(
        graph: &Graph,
        started: SystemTime,
        wall_ms: u64,
        threads: usize,
        nodes: Vec<NodeRecord>,
        exports: Vec<String>,
    ) -> RunRecord {
        RunRecord {
            faceflow_version: env!("CARGO_PKG_VERSION").to_string(),
            graph: graph.name.clone(),
            graph_path: graph.path.display().to_string(),
            graph_hash: graph.hash.clone(),
            started: iso8601(started),
            wall_ms,
            threads,
            nodes,
            exports,
        }
    }

    /// Writes the record as `<dir>/<time>-<graph>.json` (atomically).
    pub fn write(&self, dir: &Path) -> std::io::Result<PathBuf> {
        std::fs::create_dir_all(dir)?;
        let stamp: String = self.started.chars().filter(|c| c.is_ascii_alphanumeric()).collect();
        let safe: String = self
            .graph
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
            .collect();
        // Several processes may finish in the same millisecond: the temporary file is
        // unique to this process, and the final name is claimed with a hard link (which
        // fails if the name is taken) rather than a rename (which would overwrite).
        static UNIQUE: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let u = UNIQUE.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let tmp = dir.join(format!(".{stamp}-{safe}.{}-{u}.json.tmp", std::process::id()));
        std::fs::write(&tmp, serde_json::to_vec_pretty(self).map_err(std::io::Error::other)?)?;
        let mut n = 0;
        loop {
            let path = match n {
                0 => dir.join(format!("{stamp}-{safe}.json")),
                _ => dir.join(format!("{stamp}-{safe}-{n}.json")),
            };
            match std::fs::hard_link(&tmp, &path) {
                Ok(()) => {
                    let _ = std::fs::remove_file(&tmp);
                    return Ok(path);
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => n += 1,
                // A filesystem without hard links: a plain rename (a race in the same
                // millisecond may then lose a record).
                Err(_) if !path.exists() => {
                    std::fs::rename(&tmp, &path)?;
                    return Ok(path);
                }
                Err(e) => {
                    let _ = std::fs::remove_file(&tmp);
                    return Err(e);
                }
            }
        }
    }

    /// The most recent record of a graph in a folder.
    pub fn latest(dir: &Path, graph: &str) -> Option<RunRecord> {
        let mut best: Option<(String, RunRecord)> = None;
        for e in std::fs::read_dir(dir).ok()?.flatten() {
            let p = e.path();
            if p.extension().and_then(|x| x.to_str()) != Some("json") {
                continue;
            }
            let Ok(text) = std::fs::read(&p) else { continue };
            let Ok(r) = serde_json::from_slice::<RunRecord>(&text) else { continue };
            if r.graph != graph {
                continue;
            }
            let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            let stamp = format!("{}|{name}", r.started);
            if best.as_ref().is_none_or(|(s, _)| &stamp > s) {
                best = Some((stamp, r));
            }
        }
        best.map(|b| b.1)
    }

    /// Every record in a folder.
    pub fn all(dir: &Path) -> Vec<RunRecord> {
        let Ok(d) = std::fs::read_dir(dir) else { return Vec::new() };
        d.flatten()
            .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
            .filter_map(|e| std::fs::read(e.path()).ok())
            .filter_map(|t| serde_json::from_slice(&t).ok())
            .collect()
    }
}

/// UTC time as `YYYY-MM-DDTHH:MM:SS.mmmZ`.
pub fn iso8601(t: SystemTime) -> String {
    let d = t.duration_since(UNIX_EPOCH).unwrap_or_default();
    let secs = d.as_secs() as i64;
    let ms = d.subsec_millis();
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    let (y, m, day) = civil_from_days(days);
    format!("{y:04}-{m:02}-{day:02}T{:02}:{:02}:{:02}.{ms:03}Z", rem / 3600, (rem / 60) % 60, rem % 60)
}

/// Days since 1970-01-01 to (year, month, day), proleptic Gregorian (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (if m <= 2 { y + 1 } else { y }, m, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates_are_gregorian() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(19_723), (2024, 1, 1));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
    }
}
