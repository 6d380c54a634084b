//! Rigid (similarity) alignment: Procrustes with scale from landmark pairs
//! (Umeyama 1991) and trimmed point-to-plane ICP refinement (Chen and Medioni
//! 1992, with the trimming of Chetverikov et al. 2002).

use crate::register::kernel::distance::ScanDistance;
use nalgebra::{Matrix3, Matrix6, Rotation3, Vector3, Vector6};
use rayon::prelude::*;
use std::fmt;

/// Errors of the rigid alignment.
#[derive(Debug, Clone, PartialEq)]
pub enum RigidError {
    /// Landmark lists differ in length or are too short.
    BadLandmarks(String),
    /// A coordinate was NaN or infinite.
    NonFinite(String),
    /// The landmarks are degenerate (all coincident or collinear).
    Degenerate(String),
    /// A parameter is out of range.
    BadParameter(String),
}

impl fmt::Display for RigidError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RigidError::BadLandmarks(s) => write!(f, "invalid landmark pairs: {s}"),
            RigidError::NonFinite(s) => write!(f, "non-finite input: {s}"),
            RigidError::Degenerate(s) => write!(f, "degenerate alignment: {s}"),
            RigidError::BadParameter(s) => write!(f, "invalid ICP parameter: {s}"),
        }
    }
}

impl std::error::Error for RigidError {}

/// A similarity transform `x -> scale * rotation * x + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    /// Rotation (proper, det = +1).
    pub rotation: Matrix3<f64>,
    /// Uniform scale.
    pub scale: f64,
    /// Translation (mm).
    pub translation: Vector3<f64>,
}

impl Similarity {
    /// The identity.
    pub fn identity() -> Self {
        Self { rotation: Matrix3::identity(), scale: 1.0, translation: Vector3::zeros() }
    }

    /// Applies the transform to a point.
    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * p) + self.translation
    }

    /// Applies the transform to many points.
    pub fn apply_all(&self, pts: &[[f64; 3]]) -> Vec<[f64; 3]> {
        pts.iter()
            .map(|p| {
                let y = self.apply(&Vector3::new(p[0], p[1], p[2]));
                [y[0], y[1], y[2]]
            })
            .collect()
    }

    /// `self` after `first` (first applied first).
    pub fn compose(&self, first: &Similarity) -> Similarity {
        Similarity {
            rotation: self.rotation * first.rotation,
            scale: self.scale * first.scale,
            translation: self.scale * (self.rotation * first.translation) + self.translation,
        }
    }
}

/// Whether Procrustes estimates a scale.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScaleMode {
    /// Similarity (rotation, translation and uniform scale).
    Estimate,
    /// Rigid (scale fixed to 1).
    Fixed,
}

/// Least-squares similarity mapping `source[i]` onto `target[i]` (Umeyama):
/// minimises `sum_i |s R source_i + t - target_i|^2`, with `R` a proper
/// rotation (a reflection is never returned). Needs at least 3
/// non-collinear pairs.
pub fn procrustes(source: &[[f64; 3]], target: &[[f64; 3]], mode: ScaleMode) -> Result<Similarity, RigidError> {
    if source.len() != target.len() {
        return Err(RigidError::BadLandmarks(format!("{} source and {} target landmarks", source.len(), target.len())));
    }
    if source.len() < 3 {
        return Err(RigidError::BadLandmarks(format!("at least 3 landmark pairs are needed, got {}", source.len())));
    }
    if source.iter().chain(target.iter()).any(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(RigidError::NonFinite("a landmark coordinate".into()));
    }
    let n = source.len() as f64;
    let v = |p: &[f64; 3]| Vector3::new(p[0], p[1], p[2]);
    let ms = source.iter().map(v).sum::<Vector3<f64>>() / n;
    let mt = target.iter().map(v).sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    let mut var_s = 0.0;
    for (s, t) in source.iter().zip(target.iter()) {
        let a = v(s) - ms;
        let b = v(t) - mt;
        cov += b * a.transpose();
        var_s += a.norm_squared();
    }
    cov /= n;
    var_s /= n;
    if var_s <= 1e-24 {
        return Err(RigidError::Degenerate("all source landmarks coincide".into()));
    }
    let svd = cov.svd(true, true);
    let (u, vt) = match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => (u, vt),
        _ => return Err(RigidError::Degenerate("SVD failed".into())),
    };
    let sv = svd.singular_values;
    let mut smax = 0.0f64;
    let mut smin = f64::INFINITY;
    for i in 0..3 {
        smax = smax.max(sv[i]);
        smin = smin.min(sv[i]);
    }
    // Rank < 2 means collinear landmarks: the rotation about their line is free.
    let mut sorted = [sv[0], sv[1], sv[2]];
    sorted.sort_by(|a, b| b.total_cmp(a));
    if sorted[1] <= 1e-12 * smax.max(1e-300) {
        return Err(RigidError::Degenerate("the landmarks are collinear".into()));
    }
    let mut sgn = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        sgn[(2, 2)] = -1.0;
    }
    // nalgebra's SVD orders singular values decreasingly, so the sign flip
    // goes on the smallest one (index 2).
    let rotation = u * sgn * vt;
    let scale = match mode {
        ScaleMode::Fixed => 1.0,
        ScaleMode::Estimate => {
            let tr = sv[0] * sgn[(0, 0)] + sv[1] * sgn[(1, 1)] + sv[2] * sgn[(2, 2)];
            tr / var_s
        }
    };
    let _ = smin;
    let translation = mt - scale * (rotation * ms);
    Ok(Similarity { rotation, scale, translation })
}

/// Parameters of [`icp`].
#[derive(Debug, Clone, PartialEq)]
pub struct IcpParams {
    /// Maximum iterations. Default 30.
    pub max_iterations: usize,
    /// Fraction of the matches (smallest residuals) kept each iteration.
    /// Default 0.9: tolerates up to ~10 % of model points over holes or
    /// beyond the scan.
    pub trim_fraction: f64,
    /// Matches farther than this (mm) are never used. Default 20 mm.
    pub max_distance: f64,
    /// Stop when the update rotates by less than this (radians) and moves by
    /// less than `translation_tol`. Default 1e-6.
    pub rotation_tol: f64,
    /// Translation tolerance (mm). Default 1e-4.
    pub translation_tol: f64,
    /// Reject matches on the scan rim or across holes. Default true.
    pub reject_rim: bool,
}

impl Default for IcpParams {
    fn default() -> Self {
        Self {
            max_iterations: 30,
            trim_fraction: 0.9,
            max_distance: 20.0,
            rotation_tol: 1e-6,
            translation_tol: 1e-4,
            reject_rim: true,
        }
    }
}

/// Result of [`icp`].
#[derive(Debug, Clone, PartialEq)]
pub struct IcpResult {
    /// The refined transform (applied to the original source points).
    pub transform: Similarity,
    /// Iterations run.
    pub iterations: usize,
    /// RMS point-to-plane residual (mm) of the kept matches, per iteration.
    pub rms: Vec<f64>,
}

/// Rigid trimmed point-to-plane ICP of `source` (e.g. model vertices) to the
/// scan, starting from `initial` (whose scale is kept fixed). Each iteration
/// matches every transformed source point to the scan's distance function,
/// keeps the `trim_fraction` smallest residuals, and solves the linearised
/// (small-angle) point-to-plane problem exactly. Runs on the caller's rayon
/// pool; deterministic.
pub fn icp(
    source: &[[f64; 3]],
    scan: &ScanDistance,
    initial: &Similarity,
    params: &IcpParams,
) -> Result<IcpResult, RigidError> {
    if !(params.trim_fraction > 0.0 && params.trim_fraction <= 1.0) {
        return Err(RigidError::BadParameter(format!("trim_fraction must be in (0, 1], got {}", params.trim_fraction)));
    }
    if params.max_distance.is_nan() || params.max_distance <= 0.0 {
        return Err(RigidError::BadParameter("max_distance must be positive".into()));
    }
    if source.len() < 6 {
        return Err(RigidError::BadLandmarks(format!("ICP needs at least 6 source points, got {}", source.len())));
    }
    if source.iter().any(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(RigidError::NonFinite("a source point".into()));
    }
    let mut tf = *initial;
    let mut rms_log = Vec::new();
    let mut iterations = 0;
    for _ in 0..params.max_iterations {
        let moved = tf.apply_all(source);
        let matches: Vec<(f64, Vector3<f64>, Vector3<f64>, bool)> = moved
            .par_iter()
            .map(|p| {
                let q = Vector3::new(p[0], p[1], p[2]);
                let m = scan.query(&q);
                let ok = (!params.reject_rim || m.usable()) && m.signed.abs() <= params.max_distance;
                (m.signed, m.normal, q, ok)
            })
            .collect();
        let mut res: Vec<(f64, usize)> =
            matches.iter().enumerate().filter(|(_, m)| m.3).map(|(i, m)| (m.0.abs(), i)).collect();
        if res.len() < 6 {
            break;
        }
        res.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let keep = ((res.len() as f64 * params.trim_fraction).ceil() as usize).clamp(6, res.len());
        // Linearised point-to-plane: r + n.(w x q + t) = 0 around the centroid.
        let mut c = Vector3::zeros();
        for &(_, i) in &res[..keep] {
            c += matches[i].2;
        }
        c /= keep as f64;
        let mut a = Matrix6::zeros();
        let mut b = Vector6::zeros();
        let mut ss = 0.0;
        for &(_, i) in &res[..keep] {
            let (r, n, q, _) = matches[i];
            let qc = q - c;
            let jr = qc.cross(&n);
            let j = Vector6::new(jr[0], jr[1], jr[2], n[0], n[1], n[2]);
            a += j * j.transpose();
            b -= j * r;
            ss += r * r;
        }
        rms_log.push((ss / keep as f64).sqrt());
        iterations += 1;
        let x = match a.cholesky() {
            Some(ch) => ch.solve(&b),
            None => break,
        };
        let w = Vector3::new(x[0], x[1], x[2]);
        let t = Vector3::new(x[3], x[4], x[5]);
        let rot = Rotation3::new(w).into_inner();
        // Update about the centroid: q -> R (q - c) + c + t.
        let step = Similarity { rotation: rot, scale: 1.0, translation: c + t - rot * c };
        tf = step.compose(&tf);
        if w.norm() < params.rotation_tol && t.norm() < params.translation_tol {
            break;
        }
    }
    Ok(IcpResult { transform: tf, iterations, rms: rms_log })
}

#[cfg(test)]
mod tests;
