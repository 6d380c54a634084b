//! Non-rigid registration (paper §3, [HPM03]): cubic B-spline FFD, the scan's distance
//! function, the constrained Levenberg-Marquardt fit, rigid alignment.

pub mod kernel;
pub mod op;
