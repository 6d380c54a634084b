//! Coarse region-model tracker (issue 6, points 1 and 5).
//!
//! The coarse level of the generic face model is animated by a small rig of
//! named, animator-readable parameters (jaw open, lip-corner pull, brow
//! raise, ...) plus a 6-DOF head pose. Each frame of a scan sequence is fitted
//! by Levenberg-Marquardt on robust point-to-plane distances to the scan
//! (`crate::register::kernel::distance::ScanDistance`), initialised from the previous good
//! frame; frames that cannot be fitted are flagged and fall back to the last
//! good solution.
//!
//! * [`rig`]: [`rig::CoarseRig`], its parameters ([`rig::PARAMS`]), evaluation
//!   and exact Jacobian.
//! * [`fit`]: the per-frame fit [`fit::fit_frame`] and its [`fit::FitConfig`].
//! * [`sequence`]: [`sequence::Tracker`] and [`sequence::track_sequence`] with
//!   the per-frame quality record.

pub mod fit;
pub mod photometric;
pub mod rig;
pub mod sequence;
pub mod slide;
pub mod smooth;
pub mod surface;
pub mod synthetic;

#[cfg(test)]
mod tests;

use std::fmt;

/// Errors of the coarse tracker.
#[derive(Debug, Clone, PartialEq)]
pub enum TrackError {
    /// Two inputs that must have matching sizes do not.
    SizeMismatch { what: &'static str, expected: usize, got: usize },
    /// A coordinate, weight or parameter is NaN or infinite.
    NonFinite { what: &'static str, index: usize },
    /// A triangle refers to a vertex that does not exist.
    BadTriangle { triangle: usize, vertex: u32 },
    /// A feature point the rig needs is not in the model.
    MissingFeature(String),
    /// A feature point refers to a vertex that does not exist.
    BadFeature { name: String, vertex: u32 },
    /// A region the rig needs is not in the model.
    MissingRegion(String),
    /// The model geometry is degenerate (e.g. coincident feature points).
    Degenerate(String),
    /// A configuration value is out of range.
    BadParameter(String),
    /// The head pose is not a proper rotation with positive scale.
    BadPose(String),
}

impl fmt::Display for TrackError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TrackError::SizeMismatch { what, expected, got } => {
                write!(f, "{what}: expected {expected} values, got {got}")
            }
            TrackError::NonFinite { what, index } => {
                write!(f, "{what} {index} is NaN or infinite")
            }
            TrackError::BadTriangle { triangle, vertex } => {
                write!(f, "triangle {triangle} refers to vertex {vertex}, which does not exist")
            }
            TrackError::MissingFeature(n) => {
                write!(f, "the coarse rig needs the feature point '{n}', which the model lacks")
            }
            TrackError::BadFeature { name, vertex } => {
                write!(f, "feature point '{name}' refers to vertex {vertex}, which does not exist")
            }
            TrackError::MissingRegion(n) => {
                write!(f, "the coarse rig needs the region '{n}', which the model lacks")
            }
            TrackError::Degenerate(s) => write!(f, "degenerate face model: {s}"),
            TrackError::BadParameter(s) => write!(f, "invalid tracker parameter: {s}"),
            TrackError::BadPose(s) => write!(f, "invalid head pose: {s}"),
        }
    }
}

impl std::error::Error for TrackError {}
