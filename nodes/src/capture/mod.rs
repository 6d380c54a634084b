//! The capture folder of SPEC §4 (`load.capture`, `save.capture`) and its tables.

pub mod kernel;
pub mod op;
