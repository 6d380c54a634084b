//! Glue for the whole generative model: unify the subjects' embeddings, fit the GRBF
//! mappings on centres along the mean manifold, and decompose them into styles. Also the
//! default `k = auto` criterion (paper §4.1): the reconstruction error of the fitted
//! generative model.

use super::error::{param, Result};
use super::grbf::{fit_grbf, reconstruct, GrbfParams, SubjectData};
use super::lle::{choose_k, lle, LleParams};
use super::style::{style_svd, StyleModel};
use super::unify::{unify, Unified, UnifyParams};
use faer::{Mat, MatRef};

/// Parameters of [`learn_model`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ModelParams {
    /// Manifold unification.
    pub unify: UnifyParams,
    /// GRBF mapping.
    pub grbf: GrbfParams,
    /// Style components `J` (`None` = all, `J = K`).
    pub components: Option<usize>,
}

/// A learned decomposable generative model.
#[derive(Debug, Clone)]
pub struct Model {
    /// The unified manifold and per-subject warps.
    pub unified: Unified,
    /// GRBF centres on the mean manifold, row-major `N x e`.
    pub centres: Vec<f64>,
    /// Per-subject `B^s`, each `d x (N + e + 1)`.
    pub mappings: Vec<Mat<f64>>,
    /// The style decomposition.
    pub style: StyleModel,
}

/// Learns the model from per-subject embeddings (`T_s x e`) and motions (row-major
/// `T_s x dims`).
pub fn learn_model(embeddings: &[MatRef<'_, f64>], motions: &[&[f64]], dims: usize, p: &ModelParams) -> Result<Model> {
    if embeddings.len() != motions.len() {
        return Err(param("one motion per embedding is needed"));
    }
    let unified = unify(embeddings, &p.unify)?;
    let centres = unified.centres(p.grbf.centres)?;
    let subjects: Vec<SubjectData<'_>> = unified
        .subjects
        .iter()
        .zip(motions)
        .map(|(s, m)| SubjectData { coords: s.unified.as_ref(), motion: m })
        .collect();
    let mappings = fit_grbf(&centres, unified.dim, &subjects, dims, &p.grbf)?;
    let refs: Vec<MatRef<'_, f64>> = mappings.iter().map(|m| m.as_ref()).collect();
    let style = style_svd(&refs, p.components.unwrap_or(mappings.len()))?;
    Ok(Model { unified, centres, mappings, style })
}

impl Model {
    /// Synthesises `y_t = A x_3 b x_2 psi(x_t)` for style `b` at unified coordinates
    /// `coords` (`T x e`); returns `T x d`.
    pub fn synthesize(&self, style: &[f64], coords: MatRef<'_, f64>) -> Result<Mat<f64>> {
        let b = self.style.mapping(style)?;
        reconstruct(b.as_ref(), &self.centres, self.unified.dim, coords)
    }

    /// Reconstructs subject `s`'s training sequence from its own style vector.
    pub fn reconstruct_subject(&self, s: usize) -> Result<Mat<f64>> {
        if s >= self.unified.subjects.len() {
            return Err(param(format!("subject {s} does not exist")));
        }
        self.synthesize(&self.style.style(s), self.unified.subjects[s].unified.as_ref())
    }
}

/// RMS difference between a `T x d` matrix and row-major data.
pub fn rms_error(a: MatRef<'_, f64>, data: &[f64]) -> f64 {
    let (t, d) = a.shape();
    let mut s = 0.0;
    for i in 0..t {
        for j in 0..d {
            s += (a[(i, j)] - data[i * d + j]).powi(2);
        }
    }
    (s / (t * d).max(1) as f64).sqrt()
}

/// The default `k = auto` criterion for one subject: embed with `k` neighbours, unify
/// the single curve (spline, resampling, normalisation), fit the GRBF and return the
/// RMS reconstruction error of the training sequence (row-major `frames x dims`).
pub fn model_error(
    data: &[f64],
    frames: usize,
    dims: usize,
    k: usize,
    lle_params: &LleParams,
    p: &ModelParams,
) -> Result<f64> {
    let lp = LleParams { n_neighbors: k, ..*lle_params };
    let emb = lle(data, frames, dims, &lp)?;
    let unified = unify(&[emb.coords.as_ref()], &p.unify)?;
    let centres = unified.centres(p.grbf.centres)?;
    let b = fit_grbf(
        &centres,
        unified.dim,
        &[SubjectData { coords: unified.subjects[0].unified.as_ref(), motion: data }],
        dims,
        &p.grbf,
    )?;
    let y = reconstruct(b[0].as_ref(), &centres, unified.dim, unified.subjects[0].unified.as_ref())?;
    Ok(rms_error(y.as_ref(), data))
}

/// `k = auto` with the default criterion over `candidates` (see [`choose_k`]).
pub fn choose_k_by_model(
    data: &[f64],
    frames: usize,
    dims: usize,
    candidates: &[usize],
    lle_params: &LleParams,
    p: &ModelParams,
) -> Result<(usize, Vec<(usize, f64)>)> {
    choose_k(candidates, |k| model_error(data, frames, dims, k, lle_params, p))
}
