//! Progress display: bars on a terminal, plain lines otherwise.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Duration;

use faceflow_engine::{Event, Graph, Outcome, Progress};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

/// One line per finished node, for logs and pipes.
pub struct Lines;

impl Progress for Lines {
    fn event(&self, e: &Event) {
        eprintln!("{}", describe(e));
    }
    fn note(&self, message: &str) {
        eprintln!("[faceflow] {message}");
    }
}

fn describe(e: &Event) -> String {
    let who = match &e.partition {
        Some(p) => format!("{}[{p}]", e.node),
        None => e.node.clone(),
    };
    match e.outcome {
        Outcome::Cached => format!("[faceflow] {who}: cached"),
        Outcome::Computed => format!(
            "[faceflow] {who}: computed in {:.2} s ({})",
            e.wall_ms as f64 / 1000.0,
            e.reason.as_deref().unwrap_or("")
        ),
        Outcome::Failed => format!("[faceflow] {who}: FAILED: {}", e.reason.as_deref().unwrap_or("")),
        Outcome::Skipped => format!("[faceflow] {who}: skipped ({})", e.reason.as_deref().unwrap_or("an input failed")),
    }
}

/// Per-node progress bars (indicatif).
pub struct Bars {
    multi: MultiProgress,
    bars: Mutex<HashMap<String, ProgressBar>>,
}

impl Bars {
    /// Bars for a graph's nodes, created as they start.
    pub fn new(_graph: &Graph) -> Bars {
        Bars { multi: MultiProgress::new(), bars: Mutex::new(HashMap::new()) }
    }
}

impl Progress for Bars {
    fn started(&self, node: &str, _parts: usize) {
        let pb = self.multi.add(ProgressBar::new(1000));
        pb.set_style(
            ProgressStyle::with_template("{spinner} {prefix:<20} [{bar:30}] {percent:>3}% {elapsed}")
                .expect("valid template")
                .progress_chars("=> "),
        );
        pb.set_prefix(node.to_string());
        pb.enable_steady_tick(Duration::from_millis(200));
        self.bars.lock().expect("bars").insert(node.to_string(), pb);
    }
    fn progress(&self, node: &str, fraction: f64) {
        if let Some(pb) = self.bars.lock().expect("bars").get(node) {
            pb.set_position((fraction * 1000.0) as u64);
        }
    }
    fn note(&self, message: &str) {
        let _ = self.multi.println(format!("[faceflow] {message}"));
    }
    fn event(&self, e: &Event) {
        let bars = self.bars.lock().expect("bars");
        match bars.get(&e.node) {
            Some(pb) if e.outcome != Outcome::Cached => {
                pb.finish_and_clear();
                let _ = self.multi.println(describe(e));
            }
            _ => {
                if e.outcome != Outcome::Cached {
                    let _ = self.multi.println(describe(e));
                }
            }
        }
    }
}
