//! Synthetic subjects from the ICT-FaceKit light model: identities, expression styles,
//! head motion and ground-truth mesh sequences (`synth.truth`, and `synth.capture`'s
//! geometry).

pub mod capture_op;
pub mod kernel;
pub mod op;
