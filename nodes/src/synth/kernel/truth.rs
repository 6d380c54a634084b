//! Ground-truth meshes: identity + expression blend of the ICT model, posed and placed
//! in the camera frame.

use super::ict::IctModel;
use super::pose::{HeadMotion, HeadPose, PoseParams};
use super::rng::Rng;
use super::style::ResolvedStyle;
use super::SynthError;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// How identity weights are drawn.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdentityParams {
    /// Standard deviation of every PCA weight: 1 (shapes.json: standard normal, as the
    /// ICT-FaceKit sampler).
    pub sigma: f64,
    /// Weights are clipped to +-clip * sigma, so that no subject is a far outlier: 2.5.
    pub clip: f64,
    /// Number of leading modes drawn; the others are 0: all 50.
    pub n_modes: usize,
}

impl Default for IdentityParams {
    fn default() -> Self {
        IdentityParams { sigma: 1.0, clip: 2.5, n_modes: 50 }
    }
}

/// Seeded identity weights (length `n_identity_modes`): w_i ~ N(0, sigma^2) clipped, from
/// xoshiro256** stream "identity" of `seed`.
pub fn identity_weights(seed: u64, n_identity_modes: usize, p: &IdentityParams) -> Result<Vec<f64>, SynthError> {
    if !(p.sigma.is_finite() && p.sigma >= 0.0 && p.clip.is_finite() && p.clip > 0.0) {
        return Err(SynthError::Param("identity sigma must be >= 0 and clip > 0".into()));
    }
    let mut rng = Rng::stream(seed, 0x4944);
    Ok((0..n_identity_modes)
        .map(|i| {
            let z = rng.normal().clamp(-p.clip, p.clip);
            if i < p.n_modes {
                p.sigma * z
            } else {
                0.0
            }
        })
        .collect())
}

const CHUNK: usize = 512;

/// Adds sum_k w_k * deltas[k] (cm) into `out` (cm), sparse over non-zero weights, in
/// parallel over vertex chunks. Per vertex the terms are added in shape order, so the
/// result does not depend on the number of threads.
fn add_deltas(out: &mut [[f64; 3]], deltas: &[f32], weights: &[f64]) {
    let nv = out.len();
    let terms: Vec<(usize, f64)> = weights.iter().copied().enumerate().filter(|(_, w)| *w != 0.0).collect();
    if terms.is_empty() {
        return;
    }
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, chunk)| {
        let v0 = c * CHUNK;
        for &(k, w) in &terms {
            let base = (k * nv + v0) * 3;
            let d = &deltas[base..base + chunk.len() * 3];
            for (p, dv) in chunk.iter_mut().zip(d.chunks_exact(3)) {
                p[0] += w * dv[0] as f64;
                p[1] += w * dv[1] as f64;
                p[2] += w * dv[2] as f64;
            }
        }
    });
}

/// A subject: the ICT model with fixed identity weights (identity mesh precomputed).
#[derive(Clone, Debug)]
pub struct Subject<'a> {
    pub model: &'a IctModel,
    pub identity_weights: Vec<f64>,
    /// neutral + sum w_i identity_i, cm.
    identity_cm: Vec<[f64; 3]>,
}

/// One ground-truth instant.
#[derive(Clone, Debug, PartialEq)]
pub struct TruthFrame {
    pub t: f64,
    /// ICT topology, camera frame (OpenCV), mm.
    pub vertices: Vec<[f64; 3]>,
    /// Dense expression weights, one per ICT shape.
    pub expression_weights: Vec<f64>,
    pub pose: HeadPose,
}

impl<'a> Subject<'a> {
    pub fn new(model: &'a IctModel, identity_weights: &[f64]) -> Result<Subject<'a>, SynthError> {
        if identity_weights.len() != model.identity_names.len() {
            return Err(SynthError::Size {
                what: "identity weights",
                expected: model.identity_names.len(),
                got: identity_weights.len(),
            });
        }
        if identity_weights.iter().any(|w| !w.is_finite()) {
            return Err(SynthError::Param("identity weights must be finite".into()));
        }
        let mut id = model.neutral_cm.clone();
        add_deltas(&mut id, &model.identity_deltas, identity_weights);
        Ok(Subject { model, identity_weights: identity_weights.to_vec(), identity_cm: id })
    }

    /// Object-frame mesh (ICT frame, mm) for the given expression weights.
    pub fn object_mesh(&self, expression_weights: &[f64]) -> Result<Vec<[f64; 3]>, SynthError> {
        if expression_weights.len() != self.model.expression_names.len() {
            return Err(SynthError::Size {
                what: "expression weights",
                expected: self.model.expression_names.len(),
                got: expression_weights.len(),
            });
        }
        if expression_weights.iter().any(|w| !w.is_finite()) {
            return Err(SynthError::Param("expression weights must be finite".into()));
        }
        let mut m = self.identity_cm.clone();
        add_deltas(&mut m, &self.model.expression_deltas, expression_weights);
        m.par_iter_mut().for_each(|p| *p = p.map(|c| c * 10.0));
        Ok(m)
    }

    /// Ground truth at time t: style weights, head pose, posed mesh in the camera frame.
    pub fn frame(&self, style: &ResolvedStyle, motion: &HeadMotion, t: f64) -> Result<TruthFrame, SynthError> {
        if style.n_shapes != self.model.expression_names.len() {
            return Err(SynthError::Size {
                what: "style shape count",
                expected: self.model.expression_names.len(),
                got: style.n_shapes,
            });
        }
        let w = style.weights_at(t);
        self.frame_with_weights(w, motion, t)
    }

    /// Ground truth at each of `times`, with the weights of several styles added up
    /// (e.g. a smile, then a brow raise later in the same take). Frames are computed in
    /// parallel on the caller's rayon pool; the output does not depend on the thread count.
    pub fn sequence(
        &self,
        styles: &[ResolvedStyle],
        motion: &HeadMotion,
        times: &[f64],
    ) -> Result<Vec<TruthFrame>, SynthError> {
        let n = self.model.expression_names.len();
        if let Some(s) = styles.iter().find(|s| s.n_shapes != n) {
            return Err(SynthError::Size { what: "style shape count", expected: n, got: s.n_shapes });
        }
        if times.iter().any(|t| !t.is_finite()) {
            return Err(SynthError::Param("sequence times must be finite".into()));
        }
        times
            .par_iter()
            .map(|&t| self.frame_with_weights(super::style::combined_weights_at(styles, n, t), motion, t))
            .collect()
    }

    /// Ground truth at time t for explicit expression weights.
    pub fn frame_with_weights(&self, w: Vec<f64>, motion: &HeadMotion, t: f64) -> Result<TruthFrame, SynthError> {
        if !t.is_finite() {
            return Err(SynthError::Param(format!("time {t} is not finite")));
        }
        let mut m = self.object_mesh(&w)?;
        let pose = motion.at(t);
        m.par_iter_mut().for_each(|p| *p = pose.apply(*p));
        Ok(TruthFrame { t, vertices: m, expression_weights: w, pose })
    }
}

/// One-shot ground truth: subject mesh for `identity_weights` performing `style` at time
/// t (s), posed by `pose` and placed in the camera frame (mm). For sequences build a
/// [`Subject`] and a [`HeadMotion`] once and call [`Subject::frame`].
pub fn truth_mesh(
    model: &IctModel,
    identity_weights: &[f64],
    style: &ResolvedStyle,
    pose: &PoseParams,
    t: f64,
) -> Result<TruthFrame, SynthError> {
    let s = Subject::new(model, identity_weights)?;
    let m = HeadMotion::new(pose)?;
    s.frame(style, &m, t)
}
