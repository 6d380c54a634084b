//! Outputs (sinks): mesh files, contact sheets, plots.

pub mod kernel;
pub mod op;
