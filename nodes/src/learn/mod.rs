//! The decomposable generative model (paper §4, §5.2): `normalize`, `embed.lle`,
//! `manifold.unify`, `fit.grbf`, `style.svd`.

pub mod kernel;
pub mod op;
