//! `eval.depth`: decoded points against the truth surface.

pub mod kernel;
pub mod op;
