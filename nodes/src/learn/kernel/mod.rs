//! The decomposable generative model of Wang et al. 2004, §4 and §5.2, after Elgammal &
//! Lee (CVPR 2004): normalisation, locally linear embedding, unified manifold, GRBF
//! mapping and style SVD. See API.md in the crate for the contracts.

// Negated comparisons such as `!(x > 0.0)` are deliberate: they also reject NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod error;
pub mod grbf;
pub mod knn;
pub mod linalg;
pub mod lle;
pub mod model;
pub mod normalize;
pub mod procrustes;
pub mod spline;
pub mod style;
pub mod tps;
pub mod unify;

#[cfg(test)]
pub(crate) mod tests;
