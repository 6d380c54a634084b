//! `synth.morph` and `synth.transfer` (paper §5): synthesis with the learned generative model.
pub mod kernel;
pub mod op;
