//! Kernels of the registration stage.

pub mod distance;
pub mod ffd;
pub mod fit;
pub mod landmarks;
pub mod rigid;
