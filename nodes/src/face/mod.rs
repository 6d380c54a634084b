//! The generic tracking model (`face.model`): MediaPipe's canonical mesh opened at the
//! mouth and eyes, subdivided into a coarse and a fine level, with regions, soft region
//! weights and named feature points (paper §3).

pub mod kernel;
pub mod op;
