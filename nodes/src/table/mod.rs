//! Generic table ops: loading tables of a declared kind, and small utilities used to
//! build and test graphs (no face maths here).

pub mod load;
pub mod util;
