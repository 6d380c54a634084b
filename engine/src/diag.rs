//! Diagnostics: problems found in graph files, each pointing at a file, line and column.

use std::fmt;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// One source file that diagnostics can point into.
#[derive(Debug, Clone)]
pub struct SourceFile {
    /// The path as it should be shown to the user.
    pub path: PathBuf,
    /// The whole text of the file.
    pub text: String,
    line_starts: Vec<usize>,
}

impl SourceFile {
    /// Wraps a file's text so byte offsets can be turned into lines and columns.
    pub fn new(path: PathBuf, text: String) -> Self {
        let mut line_starts = vec![0];
        for (i, b) in text.bytes().enumerate() {
            if b == b'\n' {
                line_starts.push(i + 1);
            }
        }
        SourceFile { path, text, line_starts }
    }

    /// The 1-based line and column (in characters) of a byte offset.
    pub fn line_col(&self, offset: usize) -> (usize, usize) {
        let offset = offset.min(self.text.len());
        let line = match self.line_starts.binary_search(&offset) {
            Ok(i) => i,
            Err(i) => i - 1,
        };
        let start = self.line_starts[line];
        let col = self.text[start..offset].chars().count() + 1;
        (line + 1, col)
    }
}

/// A location in a graph file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Location {
    /// File as shown to the user.
    pub file: PathBuf,
    /// 1-based line.
    pub line: usize,
    /// 1-based column.
    pub col: usize,
}

impl Location {
    /// The location of a byte span's start in a source file.
    pub fn of(file: &SourceFile, span: &Range<usize>) -> Location {
        let (line, col) = file.line_col(span.start);
        Location { file: file.path.clone(), line, col }
    }

    /// A location naming only a file (its first line).
    pub fn file_only(path: &Path) -> Location {
        Location { file: path.to_path_buf(), line: 1, col: 1 }
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}:{}", self.file.display(), self.line, self.col)
    }
}

/// What kind of problem a diagnostic reports. Tests match on these.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DiagKind {
    /// The file is not valid TOML, or could not be read.
    Syntax,
    /// A key or table that graph files do not have.
    UnknownKey,
    /// A node without `op`.
    MissingOp,
    /// `op` names no registered op.
    UnknownOp,
    /// A parameter the op does not declare.
    UnknownParam,
    /// A parameter whose value has the wrong type or is out of range.
    BadParam,
    /// A required input port that is not connected.
    MissingPort,
    /// An input or output port name the op does not have, or a reference to an unknown node.
    UnknownPort,
    /// An output of one kind connected to an input of another.
    KindMismatch,
    /// The nodes form a cycle.
    Cycle,
    /// The same node id defined in two included files.
    DuplicateId,
    /// A file or folder that a node reads does not exist.
    MissingFile,
    /// An `[[export]]` table that is malformed.
    BadExport,
    /// An `[[expect]]` table that is malformed.
    BadExpect,
    /// A `--set` override that does not parse or names nothing.
    BadOverride,
    /// A finisher (a run-level sink such as `report`) wired like an ordinary node: an
    /// input connected to it, its output taken as another node's input, or a finisher
    /// op that declares input ports.
    Finisher,
}

impl DiagKind {
    /// A short stable name, printed in brackets after the location.
    pub fn code(self) -> &'static str {
        match self {
            DiagKind::Syntax => "syntax",
            DiagKind::UnknownKey => "unknown-key",
            DiagKind::MissingOp => "missing-op",
            DiagKind::UnknownOp => "unknown-op",
            DiagKind::UnknownParam => "unknown-param",
            DiagKind::BadParam => "bad-param",
            DiagKind::MissingPort => "missing-port",
            DiagKind::UnknownPort => "unknown-port",
            DiagKind::KindMismatch => "kind-mismatch",
            DiagKind::Cycle => "cycle",
            DiagKind::DuplicateId => "duplicate-id",
            DiagKind::MissingFile => "missing-file",
            DiagKind::BadExport => "bad-export",
            DiagKind::BadExpect => "bad-expect",
            DiagKind::BadOverride => "bad-override",
            DiagKind::Finisher => "finisher",
        }
    }
}

/// One problem in a graph, with where it is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Diagnostic {
    /// What kind of problem.
    pub kind: DiagKind,
    /// Where it is.
    pub loc: Location,
    /// A sentence saying what is wrong and, where possible, what would be right.
    pub message: String,
}

impl fmt::Display for Diagnostic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: error[{}]: {}", self.loc, self.kind.code(), self.message)
    }
}

/// Every problem found while loading and validating a graph.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Diagnostics(pub Vec<Diagnostic>);

impl fmt::Display for Diagnostics {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for d in &self.0 {
            writeln!(f, "{d}")?;
        }
        write!(f, "{} problem{} found", self.0.len(), if self.0.len() == 1 { "" } else { "s" })
    }
}

impl std::error::Error for Diagnostics {}

/// The names among `candidates` closest to `name` by edit distance, best first.
pub fn nearest<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> Vec<String> {
    let mut scored: Vec<(usize, &str)> = candidates.into_iter().map(|c| (edit_distance(name, c), c)).collect();
    scored.sort();
    let best = scored.first().map(|s| s.0).unwrap_or(0);
    let limit = (name.chars().count() / 2).max(2).min(best + 2);
    scored
        .into_iter()
        .filter(|(d, _)| *d <= limit && *d < name.chars().count())
        .take(3)
        .map(|(_, c)| c.to_string())
        .collect()
}

/// Levenshtein distance in characters.
pub fn edit_distance(a: &str, b: &str) -> usize {
    let a: Vec<char> = a.chars().collect();
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    let mut cur = vec![0; b.len() + 1];
    for i in 1..=a.len() {
        cur[0] = i;
        for j in 1..=b.len() {
            let sub = prev[j - 1] + usize::from(a[i - 1] != b[j - 1]);
            cur[j] = sub.min(prev[j] + 1).min(cur[j - 1] + 1);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_col_counts_from_one() {
        let f = SourceFile::new("g.toml".into(), "a = 1\nbé = 2\n".into());
        assert_eq!(f.line_col(0), (1, 1));
        assert_eq!(f.line_col(6), (2, 1));
        // "bé" is 3 bytes; the '=' after "bé " is at column 4.
        assert_eq!(f.line_col(10), (2, 4));
    }

    #[test]
    fn nearest_suggests_close_names() {
        let names = ["fringe.decode", "face.model", "fit.grbf"];
        assert_eq!(nearest("fringe.decod", names), vec!["fringe.decode"]);
        assert!(nearest("zzzzzzzzzz", names).is_empty());
    }
}
