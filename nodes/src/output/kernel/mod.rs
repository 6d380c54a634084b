//! Output kernels: mesh files (PLY, OBJ, glTF binary with the sequence as animation), a
//! software rasteriser with contact sheets, and plots.

pub mod export;
pub mod plot;
pub mod raster;
