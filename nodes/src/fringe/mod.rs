//! `fringe.decode`: phase-shifting decoding to 3-D points (paper §2).

pub mod kernel;
pub mod op;
