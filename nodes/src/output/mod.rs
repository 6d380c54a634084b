//! Outputs (sinks): mesh files, contact sheets, plots, and the run's HTML report.

pub mod kernel;
pub mod op;
pub mod report;
