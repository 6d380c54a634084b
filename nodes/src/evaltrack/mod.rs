//! `eval.tracking`: tracked meshes against the ground truth (surface distance and
//! correspondence drift).

pub mod kernel;
pub mod op;
