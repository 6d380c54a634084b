//! `eval.sequence`: synthesised sequences against ground truth.
pub mod kernel;
pub mod op;
