//! Unified embedding of several subjects' expression manifolds (paper §4.1, after
//! Elgammal & Lee 2004 and the non-rigid point matching of Chui & Rangarajan 2003).
//!
//! For every subject `s` with embedded frames `x_t` (T_s x e):
//! 1. parameter `u_t` in [0, 1]: by default the normalised frame index `t / (T_s - 1)`
//!    (the paper assumes similar start and end states, and the frame index is robust to
//!    repeated frames); optionally the normalised chord length along the embedded
//!    points ([`Parametrisation::ChordLength`]), which is insensitive to speed;
//! 2. a natural cubic spline through `(u_t, x_t)`, resampled at `M` equal intervals
//!    `u_m = m / (M - 1)`: these are the correspondences across subjects;
//! 3. similarity normalisation: the resampled curve is centred and scaled to unit RMS
//!    radius (LLE's unit-norm eigenvectors make raw scales depend on T_s);
//! 4. orthogonal Procrustes (rotation and reflection, LLE's sign is free) onto the
//!    reference subject's normalised curve;
//! 5. mean manifold: start from the mean of the aligned curves; repeat: fit for each
//!    subject a regularised TPS warp `R^e -> R^e` (bending regulariser `warp_lambda`)
//!    taking its aligned curve to the current mean, average the warped curves, centre
//!    them and give them back the covariance of the first mean (whiten, then colour),
//!    until the mean moves less than `tolerance` (RMS over samples) or
//!    `max_iterations` is reached. The covariance, not only the RMS radius, because the
//!    warped curves are linear in the mean (`H_s mean`, below): with a rescale alone the
//!    loop is a power iteration of the averaged hat operator on each coordinate, every
//!    coordinate converges to the same dominant eigenvector, and the mean collapses onto
//!    a line. On paper.toml's tracked sequences it did (singular values of the centred
//!    mean 10, 0.22 and 0.0003, every frame's unified point on one line), so rest frames
//!    with different geometry met at one manifold point. Restoring the covariance makes
//!    it a subspace iteration that keeps the first mean's spread in every direction.
//!
//! Every frame's unified coordinates are its normalised, aligned embedded point passed
//! through its subject's final warp (the spline interpolates the frames, so this is the
//! frame's curve point mapped through the warp). The frame's position on the mean
//! manifold at its own parameter is given too.

use super::error::{param, LearnError, Result};
use super::procrustes::orthogonal_procrustes;
use super::spline::{uniform_parameters, CubicSpline};
use super::tps::{Tps, TpsParams};
use faer::{Mat, MatRef, Par};

/// How each subject's curve parameter is defined.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Parametrisation {
    /// `u_t = t / (T - 1)`.
    FrameIndex,
    /// Cumulative chord length between consecutive embedded points, normalised to
    /// [0, 1]; increments are floored at `1e-9` of the mean increment so that repeated
    /// frames keep strictly increasing knots.
    ChordLength,
}

/// Parameters of [`unify`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnifyParams {
    /// Resampled points per curve, `M` (default 100).
    pub samples: usize,
    /// Curve parametrisation (default frame index).
    pub parametrisation: Parametrisation,
    /// Bending regulariser of the warps, for curves of unit RMS radius (default 0.01:
    /// large enough that a warp cannot fold a curve, small enough that the warped
    /// curves come within about 1% of the mean).
    pub warp_lambda: f64,
    /// Iteration limit of the mean-manifold loop (default 200).
    pub max_iterations: usize,
    /// Convergence threshold on the RMS change of the mean per iteration, for a mean of
    /// unit RMS radius (default 1e-7). The fixed-point iteration contracts quickly in
    /// directions of high bending energy and only slowly in the low-energy ones, so a
    /// much smaller threshold mostly buys iterations, not accuracy.
    pub tolerance: f64,
    /// Index of the subject whose orientation is the reference (default 0).
    pub reference: usize,
}

impl Default for UnifyParams {
    fn default() -> Self {
        UnifyParams {
            samples: 100,
            parametrisation: Parametrisation::FrameIndex,
            warp_lambda: 0.01,
            max_iterations: 200,
            tolerance: 1e-7,
            reference: 0,
        }
    }
}

/// Per-subject results of [`unify`].
#[derive(Debug, Clone)]
pub struct SubjectManifold {
    /// Curve parameter of every frame.
    pub params: Vec<f64>,
    /// Centroid subtracted from the embedding (length e).
    pub centroid: Vec<f64>,
    /// Divisor applied after centring (RMS radius of the resampled curve).
    pub scale: f64,
    /// Orthogonal alignment `e x e`, applied on the right: `aligned = ((x - c)/s) R`.
    pub rotation: Mat<f64>,
    /// The aligned resampled curve before warping, row-major `M x e`.
    pub aligned: Vec<f64>,
    /// The non-rigid warp onto the mean.
    pub warp: Tps,
    /// Unified coordinates of every frame, `T x e`.
    pub unified: Mat<f64>,
    /// The mean manifold evaluated at every frame's parameter, `T x e`.
    pub on_mean: Mat<f64>,
}

/// Result of [`unify`].
#[derive(Debug, Clone)]
pub struct Unified {
    /// Embedding dimension e.
    pub dim: usize,
    /// The mean manifold, row-major `M x e`, at parameters `u_m = m / (M - 1)`.
    pub mean: Vec<f64>,
    /// Per-subject results, in input order.
    pub subjects: Vec<SubjectManifold>,
    /// Iterations of the mean loop.
    pub iterations: usize,
    /// Whether the tolerance was reached.
    pub converged: bool,
}

impl Unified {
    /// The natural cubic spline through the mean manifold samples.
    pub fn mean_spline(&self) -> Result<CubicSpline> {
        let m = self.mean.len() / self.dim;
        CubicSpline::new(&uniform_parameters(m), &self.mean, self.dim)
    }

    /// `n` points evenly spaced in parameter along the mean manifold (row-major n x e),
    /// e.g. the GRBF centres.
    pub fn centres(&self, n: usize) -> Result<Vec<f64>> {
        if n < 1 {
            return Err(param("at least one centre is needed"));
        }
        let s = self.mean_spline()?;
        Ok(if n == 1 { s.eval_many(&[0.5]) } else { s.eval_many(&uniform_parameters(n)) })
    }
}

/// Curve parameters of the rows of `x` (see [`Parametrisation`]).
pub fn curve_parameters(x: MatRef<'_, f64>, how: Parametrisation) -> Vec<f64> {
    let t = x.nrows();
    match how {
        Parametrisation::FrameIndex => uniform_parameters(t),
        Parametrisation::ChordLength => {
            let mut inc: Vec<f64> = (1..t)
                .map(|i| (0..x.ncols()).map(|a| (x[(i, a)] - x[(i - 1, a)]).powi(2)).sum::<f64>().sqrt())
                .collect();
            let mean = inc.iter().sum::<f64>() / inc.len().max(1) as f64;
            let floor = if mean > 0.0 { 1e-9 * mean } else { 1.0 };
            inc.iter_mut().for_each(|v| *v = v.max(floor));
            let mut u = vec![0.0; t];
            for i in 1..t {
                u[i] = u[i - 1] + inc[i - 1];
            }
            let total = u[t - 1];
            u.iter_mut().for_each(|v| *v /= total);
            u[t - 1] = 1.0;
            u
        }
    }
}

fn rms_normalise(pts: &mut [f64], dim: usize) -> (Vec<f64>, f64) {
    let n = pts.len() / dim;
    let mut c = vec![0.0; dim];
    for i in 0..n {
        for a in 0..dim {
            c[a] += pts[i * dim + a];
        }
    }
    c.iter_mut().for_each(|v| *v /= n as f64);
    let mut ss = 0.0;
    for i in 0..n {
        for a in 0..dim {
            pts[i * dim + a] -= c[a];
            ss += pts[i * dim + a].powi(2);
        }
    }
    let s = (ss / n as f64).sqrt();
    if s > 0.0 {
        pts.iter_mut().for_each(|v| *v /= s);
    }
    (c, s)
}

/// Covariance (`dim x dim`) of a centred curve's rows.
fn covariance(pts: &[f64], dim: usize) -> nalgebra::DMatrix<f64> {
    let n = (pts.len() / dim).max(1) as f64;
    let mut cov = nalgebra::DMatrix::<f64>::zeros(dim, dim);
    for row in pts.chunks_exact(dim) {
        for a in 0..dim {
            for b in 0..dim {
                cov[(a, b)] += row[a] * row[b] / n;
            }
        }
    }
    cov
}

/// `C^power` of a symmetric positive semi-definite matrix; eigenvalues below 1e-12 of
/// the largest (directions without extent) map to 0 for negative powers, so that they
/// are left flat instead of being blown up.
fn sym_power(c: &nalgebra::DMatrix<f64>, power: f64) -> nalgebra::DMatrix<f64> {
    let eig = c.clone().symmetric_eigen();
    let top = eig.eigenvalues.max();
    let f = eig.eigenvalues.map(|l| if l > 1e-12 * top { l.powf(power) } else { 0.0 });
    &eig.eigenvectors * nalgebra::DMatrix::from_diagonal(&f) * eig.eigenvectors.transpose()
}

/// Centres the curve and gives it the covariance whose square root is `target_sqrt`:
/// `M <- M C^(-1/2) T` with `C` its own covariance (whitening, then colouring).
fn restore_covariance(pts: &mut [f64], dim: usize, target_sqrt: &nalgebra::DMatrix<f64>) {
    rms_normalise(pts, dim);
    let map = sym_power(&covariance(pts, dim), -0.5) * target_sqrt;
    for row in pts.chunks_exact_mut(dim) {
        let r: Vec<f64> = (0..dim).map(|b| (0..dim).map(|a| row[a] * map[(a, b)]).sum()).collect();
        row.copy_from_slice(&r);
    }
}

fn as_mat(pts: &[f64], dim: usize) -> MatRef<'_, f64> {
    MatRef::from_row_major_slice(pts, pts.len() / dim, dim)
}

/// Unifies the embedded manifolds of several subjects (see the module documentation).
/// Each input is a `T_s x e` embedding with the same `e`.
pub fn unify(embeddings: &[MatRef<'_, f64>], p: &UnifyParams) -> Result<Unified> {
    if embeddings.is_empty() {
        return Err(param("unify needs at least one subject"));
    }
    let dim = embeddings[0].ncols();
    if dim == 0 {
        return Err(param("embeddings have zero dimensions"));
    }
    if p.samples < 4 {
        return Err(param(format!("at least 4 resampled points are needed, got {}", p.samples)));
    }
    if p.reference >= embeddings.len() {
        return Err(param(format!("reference subject {} does not exist ({} subjects)", p.reference, embeddings.len())));
    }
    if !(p.warp_lambda >= 0.0) || !p.warp_lambda.is_finite() || !(p.tolerance > 0.0) {
        return Err(param("warp_lambda must be >= 0 and tolerance > 0"));
    }
    let us = uniform_parameters(p.samples);
    let mut curves = Vec::new();
    let mut frame_params = Vec::new();
    let mut norms = Vec::new();
    for (s, e) in embeddings.iter().enumerate() {
        if e.ncols() != dim {
            return Err(LearnError::Shape {
                what: format!("embedding dimension of subject {s}"),
                expected: dim,
                got: e.ncols(),
            });
        }
        if e.nrows() < 2 {
            return Err(param(format!("subject {s} has fewer than two frames")));
        }
        super::error::check_mat_finite(&format!("embedding of subject {s}"), *e)?;
        let u = curve_parameters(*e, p.parametrisation);
        let pts = super::linalg::to_row_major(*e);
        let spline = CubicSpline::new(&u, &pts, dim)?;
        let mut res = spline.eval_many(&us);
        let (c, sc) = rms_normalise(&mut res, dim);
        if !(sc > 0.0) {
            return Err(super::error::degenerate(format!("subject {s}'s embedded curve has zero extent")));
        }
        curves.push(res);
        frame_params.push(u);
        norms.push((c, sc));
    }
    // Align to the reference.
    let mut rotations = Vec::new();
    for s in 0..curves.len() {
        let r = if s == p.reference {
            Mat::<f64>::identity(dim, dim)
        } else {
            orthogonal_procrustes(as_mat(&curves[s], dim), as_mat(&curves[p.reference], dim))?
        };
        let rotated = super::linalg::matmul(as_mat(&curves[s], dim), r.as_ref(), Par::Seq);
        curves[s] = super::linalg::to_row_major(rotated.as_ref());
        rotations.push(r);
    }
    let average = |cs: &[Vec<f64>]| {
        let mut m = vec![0.0; cs[0].len()];
        for c in cs {
            for (a, b) in m.iter_mut().zip(c) {
                *a += b;
            }
        }
        m.iter_mut().for_each(|v| *v /= cs.len() as f64);
        rms_normalise(&mut m, dim);
        m
    };
    let tp = TpsParams { lambda: p.warp_lambda, ..TpsParams::default() };
    // The warp of a fixed curve is linear in its target: warped = H_s mean, with the hat
    // matrix H_s = D_s S_s (M x M) computed once per subject.
    let mut hats = Vec::new();
    for c in &curves {
        let op = super::tps::solve_operator(c, c, dim, &tp)?;
        let d = super::tps::design(c, dim, c);
        hats.push(super::linalg::matmul(d.as_ref(), op.as_ref(), Par::Seq));
    }
    let mut mean = average(&curves);
    // Every iteration's mean gets the first mean's covariance back (see step 5).
    let target_sqrt = sym_power(&covariance(&mean, dim), 0.5);
    let mut iterations = 0;
    let mut converged = false;
    while iterations < p.max_iterations.max(1) {
        iterations += 1;
        let warped: Vec<Vec<f64>> = hats
            .iter()
            .map(|h| {
                let w = super::linalg::matmul(h.as_ref(), as_mat(&mean, dim), Par::Seq);
                super::linalg::to_row_major(w.as_ref())
            })
            .collect();
        let mut next = average(&warped);
        restore_covariance(&mut next, dim, &target_sqrt);
        let change = (next.iter().zip(&mean).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / p.samples as f64).sqrt();
        mean = next;
        if change <= p.tolerance {
            converged = true;
            break;
        }
    }
    let mut warps: Vec<Tps> = Vec::new();
    // Final warps onto the final mean.
    for c in &curves {
        warps.push(Tps::fit(c, c, dim, as_mat(&mean, dim), &tp, Par::Seq)?);
    }
    let mean_spline = CubicSpline::new(&us, &mean, dim)?;
    let mut subjects = Vec::new();
    for (s, e) in embeddings.iter().enumerate() {
        let (c, sc) = &norms[s];
        let t = e.nrows();
        let mut pts = super::linalg::to_row_major(*e);
        for i in 0..t {
            for a in 0..dim {
                pts[i * dim + a] = (pts[i * dim + a] - c[a]) / sc;
            }
        }
        let aligned_frames = super::linalg::matmul(as_mat(&pts, dim), rotations[s].as_ref(), Par::Seq);
        let af = super::linalg::to_row_major(aligned_frames.as_ref());
        let unified = warps[s].eval(&af, Par::Seq)?;
        let om = mean_spline.eval_many(&frame_params[s]);
        subjects.push(SubjectManifold {
            params: frame_params[s].clone(),
            centroid: c.clone(),
            scale: *sc,
            rotation: rotations[s].clone(),
            aligned: curves[s].clone(),
            warp: warps[s].clone(),
            unified,
            on_mean: Mat::from_fn(t, dim, |i, a| om[i * dim + a]),
        });
    }
    Ok(Unified { dim, mean, subjects, iterations, converged })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve(t: usize, bend: f64) -> Mat<f64> {
        Mat::from_fn(t, 3, |i, a| {
            let s = i as f64 / (t - 1) as f64;
            match a {
                0 => s,
                1 => bend * (s * 3.0).sin(),
                _ => 0.3 * s * s,
            }
        })
    }

    #[test]
    fn rotated_scaled_copies_unify_exactly() {
        let a = curve(60, 0.5);
        // Same curve, 90 frames, scaled, reflected and rotated, shifted.
        let b0 = curve(90, 0.5);
        let (c, s) = (0.4f64.cos(), 0.4f64.sin());
        let q = faer::mat![[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, -1.0]];
        let b =
            Mat::from_fn(90, 3, |i, j| 0.2 * (0..3).map(|k| b0[(i, k)] * q[(k, j)]).sum::<f64>() + [1.0, -2.0, 0.5][j]);
        let u = unify(&[a.as_ref(), b.as_ref()], &UnifyParams::default()).unwrap();
        assert!(u.converged);
        // The first and last frames of both subjects share coordinates, up to the
        // natural spline's O(h^2) end error for the two different samplings.
        let ua = &u.subjects[0].unified;
        let ub = &u.subjects[1].unified;
        for (ia, ib) in [(0, 0), (59, 89)] {
            for k in 0..3 {
                assert!((ua[(ia, k)] - ub[(ib, k)]).abs() < 1e-4, "{} {}", ua[(ia, k)], ub[(ib, k)]);
            }
        }
        // Identical shapes: the warps are (nearly) the identity onto the mean, so the
        // unified points lie on the mean manifold.
        for s in &u.subjects {
            for i in 0..s.unified.nrows() {
                for k in 0..3 {
                    assert!((s.unified[(i, k)] - s.on_mean[(i, k)]).abs() < 1e-4);
                }
            }
        }
        let det = |r: &Mat<f64>| {
            r[(0, 0)] * (r[(1, 1)] * r[(2, 2)] - r[(1, 2)] * r[(2, 1)])
                - r[(0, 1)] * (r[(1, 0)] * r[(2, 2)] - r[(1, 2)] * r[(2, 0)])
                + r[(0, 2)] * (r[(1, 0)] * r[(2, 1)] - r[(1, 1)] * r[(2, 0)])
        };
        assert!((det(&u.subjects[1].rotation) + 1.0).abs() < 1e-9, "reflection recovered");
    }

    #[test]
    fn different_shapes_are_warped_close_to_the_mean() {
        let a = curve(50, 0.3);
        let b = curve(70, 0.6);
        let u = unify(&[a.as_ref(), b.as_ref()], &UnifyParams::default()).unwrap();
        for s in &u.subjects {
            let mut worst = 0.0f64;
            for i in 0..s.unified.nrows() {
                for k in 0..3 {
                    worst = worst.max((s.unified[(i, k)] - s.on_mean[(i, k)]).abs());
                }
            }
            assert!(worst < 0.05, "warped curve deviates {worst} from the mean");
        }
        let c = u.centres(10).unwrap();
        assert_eq!(c.len(), 30);
    }

    #[test]
    fn chord_length_parameters_are_monotone() {
        let mut a = curve(20, 0.3);
        for k in 0..3 {
            a[(5, k)] = a[(4, k)]; // repeated frame
        }
        let u = curve_parameters(a.as_ref(), Parametrisation::ChordLength);
        assert!(u.windows(2).all(|w| w[1] > w[0]));
        assert_eq!(u[0], 0.0);
        assert_eq!(u[19], 1.0);
    }

    /// Sequences like tracked ones: a smile out and back, with most frames near rest and
    /// per-frame jitter, embedded in 3-D and whitened. The mean manifold keeps the first
    /// mean's covariance, and every subject's unified frames keep three directions.
    /// manifold.unify v1 fails the first assertion here; it collapsed onto a line on
    /// paper.toml's tracked sequences, which this small case does not reproduce.
    #[test]
    fn the_mean_manifold_keeps_its_covariance_and_does_not_collapse() {
        let mut seed = 7u64;
        let mut rnd = move || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        let subject = |t: usize, amp: f64, rnd: &mut dyn FnMut() -> f64| {
            Mat::from_fn(t, 3, |i, a| {
                let s = i as f64 / (t - 1) as f64;
                let smile = (std::f64::consts::PI * (s / 0.4).min(1.0)).sin().max(0.0);
                let v = match a {
                    0 => amp * smile,
                    1 => 0.3 * smile * smile + 0.1 * s,
                    _ => 0.2 * (6.0 * s).sin() * smile,
                };
                v + 0.02 * rnd()
            })
        };
        // Whitened, as LLE's embeddings are (orthonormal columns, here unit covariance).
        let whitened = |m: Mat<f64>| {
            let mut pts = super::super::linalg::to_row_major(m.as_ref());
            rms_normalise(&mut pts, 3);
            let w = sym_power(&covariance(&pts, 3), -0.5);
            Mat::from_fn(m.nrows(), 3, |i, b| (0..3).map(|a| pts[i * 3 + a] * w[(a, b)]).sum::<f64>())
        };
        let subs: Vec<Mat<f64>> = (0..3).map(|k| whitened(subject(150, 1.0 + 0.3 * k as f64, &mut rnd))).collect();
        let refs: Vec<MatRef<'_, f64>> = subs.iter().map(|m| m.as_ref()).collect();
        let p = UnifyParams { max_iterations: 200, ..UnifyParams::default() };
        let u = unify(&refs, &p).unwrap();
        // The mean's covariance is the first mean's.
        let mut first = vec![0.0; u.mean.len()];
        let aligned: Vec<Vec<f64>> = u.subjects.iter().map(|s| s.aligned.clone()).collect();
        for c in &aligned {
            for (a, b) in first.iter_mut().zip(c) {
                *a += b / aligned.len() as f64;
            }
        }
        rms_normalise(&mut first, 3);
        let mut mean = u.mean.clone();
        rms_normalise(&mut mean, 3);
        let (c0, c1) = (covariance(&first, 3), covariance(&mean, 3));
        assert!((c0 - c1).abs().max() < 1e-9, "covariance kept");
        // Every subject's unified frames span three directions, as its embedding does.
        for s in &u.subjects {
            let m = &s.unified;
            let n = m.nrows();
            let mut c = nalgebra::Matrix3::<f64>::zeros();
            let mu: Vec<f64> = (0..3).map(|k| (0..n).map(|i| m[(i, k)]).sum::<f64>() / n as f64).collect();
            for i in 0..n {
                let r = nalgebra::Vector3::new(m[(i, 0)] - mu[0], m[(i, 1)] - mu[1], m[(i, 2)] - mu[2]);
                c += r * r.transpose();
            }
            let ev = c.symmetric_eigen().eigenvalues;
            assert!(ev.min() > 0.05 * ev.max(), "unified frames collapsed: variances {ev:?}");
        }
    }
}
