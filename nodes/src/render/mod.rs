//! See kernel/.

pub mod kernel;
