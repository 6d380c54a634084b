//! `synth.truth` (and the truth half of `synth.capture`): synthetic subjects from the ICT
//! light model performing expressions in their own style, with small head motion, as
//! ground-truth meshes in the camera frame (SPEC §4-6).

pub mod ict;
pub mod landmarks;
pub mod pose;
pub mod rng;
pub mod style;
#[cfg(test)]
mod tests;
pub mod truth;

pub use ict::IctModel;
pub use landmarks::{
    feature_vertices_on_ict, fit_similarity, Correspondence, FeatureOnIct, Similarity, MULTIPIE_OF_FEATURE,
};
pub use pose::{rotation_from_vector, HeadMotion, HeadPose, PoseParams};
pub use style::{combined_weights_at, smootherstep, AuxShape, ResolvedStyle, Style, Term, NAMED_STYLES};
pub use truth::{identity_weights, truth_mesh, IdentityParams, Subject, TruthFrame};

use std::fmt;

/// Errors of the synthesis kernels.
#[derive(Clone, Debug, PartialEq)]
pub enum SynthError {
    /// The neutral OBJ did not parse.
    Face(crate::face::kernel::FaceError),
    /// shapes.json did not parse or lacks a field.
    Json(String),
    /// The files disagree with each other.
    Data(String),
    Size {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    Style(String),
    Param(String),
}

impl fmt::Display for SynthError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SynthError::Face(e) => write!(f, "face_neutral.obj: {e}"),
            SynthError::Json(m) => write!(f, "shapes.json: {m}"),
            SynthError::Data(m) => write!(f, "ICT model: {m}"),
            SynthError::Size { what, expected, got } => write!(f, "{what}: expected {expected}, got {got}"),
            SynthError::Style(m) => write!(f, "{m}"),
            SynthError::Param(m) => write!(f, "parameter: {m}"),
        }
    }
}

impl std::error::Error for SynthError {}
