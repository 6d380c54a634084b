//! Regularised thin-plate-spline regression `R^e -> R^m`, shared by the GRBF mapping
//! (eq. 2) and by the non-rigid warps of the manifold unification.
//!
//! Model: `f(x) = sum_j w_j phi(|x - c_j|) + a_0 + a_1 x_1 + ... + a_e x_e` with
//! `phi(r) = r^2 log r` (`phi(0) = 0`) and `N` centres `c_j`. The coefficient vector of
//! one output is `[w_1 .. w_N, a_0, a_1 .. a_e]` (length `N + e + 1`).
//!
//! Given data points `x_t` (T of them) and values `y_t`, the fit minimises
//! `sum_t |f(x_t) - y_t|^2 + lambda w^T K w` subject to `P_c^T w = 0`, where
//! `K_ij = phi(|c_i - c_j|)` and `P_c = [1, c]` (the usual TPS side conditions;
//! `w^T K w` is the bending energy). When the data points are the centres this is
//! exactly the standard smoothing-TPS system `[[K + lambda I, P], [P^T, 0]]`, and with
//! `lambda = 0` it interpolates. It is solved by parametrising `w = Q_2 z` with `Q_2`
//! an orthonormal basis of the null space of `P_c^T`, writing the regulariser as
//! `|sqrt(lambda) L^T z|^2` with `L L^T = Q_2^T K Q_2` (from its eigendecomposition,
//! negative rounding-level eigenvalues clamped to zero), and taking the pseudo-inverse
//! of the stacked least-squares matrix by SVD with relative cutoff `rcond`. The result
//! is a linear operator `S` ((N+e+1) x T) with `coefficients = S Y`, so any number of
//! outputs costs one matrix product after a single small factorisation.

use super::error::{param, LearnError, Result};
use super::linalg::{full_left_svd, matmul, sym_eig, thin_svd};
use faer::{Mat, MatRef, Par};

/// Thin-plate radial function of the squared distance: `r^2 log r = r2 log(r2) / 2`.
#[inline]
pub fn phi_sq(r2: f64) -> f64 {
    if r2 > 0.0 {
        0.5 * r2 * r2.ln()
    } else {
        0.0
    }
}

/// Parameters of a TPS fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TpsParams {
    /// Bending-energy regulariser `lambda >= 0` (absolute, in the units of `K`).
    pub lambda: f64,
    /// Relative singular-value cutoff of the least-squares solve (default 1e-12):
    /// directions below `rcond * sigma_max` are dropped (minimum-norm solution), which
    /// keeps the fit finite for coincident centres or collinear data.
    pub rcond: f64,
}

impl Default for TpsParams {
    fn default() -> Self {
        TpsParams { lambda: 0.0, rcond: 1e-12 }
    }
}

/// Centres and coefficients of a fitted TPS.
#[derive(Debug, Clone)]
pub struct Tps {
    /// Centres, row-major `N x e`.
    pub centres: Vec<f64>,
    /// Input dimension `e`.
    pub dim: usize,
    /// Coefficients, `(N + e + 1) x m`: column `k` is output `k`'s
    /// `[w_1 .. w_N, a_0, a_1 .. a_e]`.
    pub coeffs: Mat<f64>,
}

fn check_points(what: &str, pts: &[f64], dim: usize) -> Result<usize> {
    if dim == 0 || !pts.len().is_multiple_of(dim) {
        return Err(LearnError::Shape {
            what: format!("{what} (rows x {dim})"),
            expected: dim * (pts.len() / dim.max(1)),
            got: pts.len(),
        });
    }
    if !pts.iter().all(|v| v.is_finite()) {
        return Err(LearnError::NonFinite { what: what.into() });
    }
    Ok(pts.len() / dim)
}

/// The basis row `psi(x) = [phi(|x - c_1|) .. phi(|x - c_N|), 1, x_1 .. x_e]`.
pub fn basis_into(centres: &[f64], dim: usize, x: &[f64], out: &mut [f64]) {
    let n = centres.len() / dim;
    for j in 0..n {
        let c = &centres[j * dim..(j + 1) * dim];
        let r2: f64 = c.iter().zip(x).map(|(a, b)| (a - b) * (a - b)).sum();
        out[j] = phi_sq(r2);
    }
    out[n] = 1.0;
    out[n + 1..n + 1 + dim].copy_from_slice(&x[..dim]);
}

/// The design matrix `T x (N + e + 1)` whose rows are `psi(x_t)`.
pub fn design(centres: &[f64], dim: usize, points: &[f64]) -> Mat<f64> {
    let n = centres.len() / dim;
    let t = points.len() / dim;
    let mut row = vec![0.0; n + dim + 1];
    let mut d = Mat::<f64>::zeros(t, n + dim + 1);
    for i in 0..t {
        basis_into(centres, dim, &points[i * dim..(i + 1) * dim], &mut row);
        for (j, v) in row.iter().enumerate() {
            d[(i, j)] = *v;
        }
    }
    d
}

/// The linear fitting operator `S` ((N + e + 1) x T): the coefficients for values `Y`
/// (T x m) are `S Y`. See the module documentation.
pub fn solve_operator(centres: &[f64], points: &[f64], dim: usize, p: &TpsParams) -> Result<Mat<f64>> {
    let n = check_points("TPS centres", centres, dim)?;
    let t = check_points("TPS data points", points, dim)?;
    if n == 0 || t == 0 {
        return Err(param("a TPS fit needs at least one centre and one data point"));
    }
    if !(p.lambda >= 0.0) || !p.lambda.is_finite() {
        return Err(param(format!("lambda must be finite and >= 0, got {}", p.lambda)));
    }
    if !(p.rcond > 0.0 && p.rcond < 1.0) {
        return Err(param(format!("rcond must be in (0, 1), got {}", p.rcond)));
    }
    let np = dim + 1;
    // Null space of P_c^T.
    let pc = Mat::<f64>::from_fn(n, np, |i, j| if j == 0 { 1.0 } else { centres[i * dim + j - 1] });
    let (u, s) = full_left_svd(pc.as_ref(), Par::Seq)?;
    let smax = s.first().copied().unwrap_or(0.0);
    let rank = s.iter().filter(|&&v| v > 1e-10 * smax).count();
    let nz = n - rank;
    let q2 = u.subcols(rank, nz).to_owned();
    let full = design(centres, dim, points);
    let a = full.subcols(0, n);
    let px = full.subcols(n, np);
    let aq2 = matmul(a, q2.as_ref(), Par::Seq);
    let ncol = nz + np;
    let reg_rows = if p.lambda > 0.0 { nz } else { 0 };
    let mut st = Mat::<f64>::zeros(t + reg_rows, ncol);
    for i in 0..t {
        for j in 0..nz {
            st[(i, j)] = aq2[(i, j)];
        }
        for j in 0..np {
            st[(i, nz + j)] = px[(i, j)];
        }
    }
    if reg_rows > 0 {
        let kcc = Mat::<f64>::from_fn(n, n, |i, j| {
            let r2: f64 = (0..dim).map(|a| (centres[i * dim + a] - centres[j * dim + a]).powi(2)).sum();
            phi_sq(r2)
        });
        let r = matmul(matmul(q2.transpose(), kcc.as_ref(), Par::Seq).as_ref(), q2.as_ref(), Par::Seq);
        let rs = Mat::<f64>::from_fn(nz, nz, |i, j| 0.5 * (r[(i, j)] + r[(j, i)]));
        let (ev, evec) = sym_eig(rs.as_ref(), Par::Seq)?;
        let sl = p.lambda.sqrt();
        for k in 0..nz {
            let g = sl * ev[k].max(0.0).sqrt();
            for j in 0..nz {
                st[(t + k, j)] = g * evec[(j, k)];
            }
        }
    }
    let (us, sig, vs) = thin_svd(st.as_ref(), Par::Seq)?;
    let smax = sig.first().copied().unwrap_or(0.0);
    if !(smax > 0.0) {
        return Err(param("the TPS least-squares system is zero"));
    }
    // small = V diag(1/sigma) U_top^T  (ncol x t)
    let kk = sig.len();
    let mut vs_scaled = vs.clone();
    for k in 0..kk {
        let inv = if sig[k] > p.rcond * smax { 1.0 / sig[k] } else { 0.0 };
        for i in 0..ncol {
            vs_scaled[(i, k)] *= inv;
        }
    }
    let small = matmul(vs_scaled.as_ref(), us.subrows(0, t).transpose(), Par::Seq);
    let w_part = matmul(q2.as_ref(), small.subrows(0, nz), Par::Seq);
    let mut op = Mat::<f64>::zeros(n + np, t);
    for j in 0..t {
        for i in 0..n {
            op[(i, j)] = w_part[(i, j)];
        }
        for i in 0..np {
            op[(n + i, j)] = small[(nz + i, j)];
        }
    }
    Ok(op)
}

impl Tps {
    /// Fits a TPS with the given centres to values `y` (T x m) at `points` (row-major
    /// T x e). The product `S Y` runs with the given faer parallelism.
    pub fn fit(
        centres: &[f64],
        points: &[f64],
        dim: usize,
        y: MatRef<'_, f64>,
        p: &TpsParams,
        par: Par,
    ) -> Result<Tps> {
        let t = points.len() / dim.max(1);
        if y.nrows() != t {
            return Err(LearnError::Shape {
                what: "TPS values (rows must match the data points)".into(),
                expected: t,
                got: y.nrows(),
            });
        }
        super::error::check_mat_finite("TPS values", y)?;
        let op = solve_operator(centres, points, dim, p)?;
        let coeffs = matmul(op.as_ref(), y, par);
        Ok(Tps { centres: centres.to_vec(), dim, coeffs })
    }

    /// Evaluates at row-major `points` (T x e); returns `T x m`.
    pub fn eval(&self, points: &[f64], par: Par) -> Result<Mat<f64>> {
        check_points("TPS evaluation points", points, self.dim)?;
        let d = design(&self.centres, self.dim, points);
        Ok(matmul(d.as_ref(), self.coeffs.as_ref(), par))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scattered(n: usize, dim: usize, seed: f64) -> Vec<f64> {
        (0..n * dim)
            .map(|i| ((i as f64 + seed) * 0.618_033_988_7).fract() * 2.0 - 1.0 + 0.1 * ((i * i) as f64).sin())
            .collect()
    }

    #[test]
    fn interpolates_at_centres_when_unregularised() {
        for dim in [1, 2, 3] {
            let c = scattered(25, dim, 0.3);
            let y = Mat::<f64>::from_fn(25, 4, |i, k| ((i * (k + 1)) as f64 * 0.37).sin());
            let f = Tps::fit(&c, &c, dim, y.as_ref(), &TpsParams::default(), Par::Seq).unwrap();
            let z = f.eval(&c, Par::Seq).unwrap();
            for i in 0..25 {
                for k in 0..4 {
                    assert!((z[(i, k)] - y[(i, k)]).abs() < 1e-8, "dim {dim}");
                }
            }
        }
    }

    #[test]
    fn reproduces_affine_functions_for_any_lambda() {
        let dim = 2;
        let c = scattered(15, dim, 0.1);
        let x = scattered(60, dim, 0.7);
        let y = Mat::<f64>::from_fn(60, 2, |i, k| 1.5 - 2.0 * x[i * 2] + (k as f64 + 0.5) * x[i * 2 + 1]);
        for lambda in [0.0, 0.1, 10.0] {
            let p = TpsParams { lambda, ..TpsParams::default() };
            let f = Tps::fit(&c, &x, dim, y.as_ref(), &p, Par::Seq).unwrap();
            let q = scattered(10, dim, 2.2);
            let z = f.eval(&q, Par::Seq).unwrap();
            for i in 0..10 {
                for k in 0..2 {
                    let want = 1.5 - 2.0 * q[i * 2] + (k as f64 + 0.5) * q[i * 2 + 1];
                    assert!((z[(i, k)] - want).abs() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn smoothing_matches_standard_system_at_centres() {
        // With data at the centres, compare against the direct solve of
        // [[K + lambda I, P], [P^T, 0]].
        let dim = 2;
        let n = 12;
        let c = scattered(n, dim, 0.9);
        let lambda = 0.05;
        let y = Mat::<f64>::from_fn(n, 1, |i, _| (3.0 * c[2 * i]).sin() + c[2 * i + 1].powi(2));
        let p = TpsParams { lambda, ..TpsParams::default() };
        let f = Tps::fit(&c, &c, dim, y.as_ref(), &p, Par::Seq).unwrap();
        let m = n + dim + 1;
        let mut a = Mat::<f64>::zeros(m, m);
        let d = design(&c, dim, &c);
        for i in 0..n {
            for j in 0..m {
                a[(i, j)] = d[(i, j)];
                if j >= n {
                    a[(j, i)] = d[(i, j)];
                }
            }
            a[(i, i)] += lambda;
        }
        let mut rhs = Mat::<f64>::zeros(m, 1);
        for i in 0..n {
            rhs[(i, 0)] = y[(i, 0)];
        }
        let (u, s, v) = thin_svd(a.as_ref(), Par::Seq).unwrap();
        let utb = matmul(u.transpose(), rhs.as_ref(), Par::Seq);
        let sol = Mat::<f64>::from_fn(m, 1, |i, _| (0..m).map(|k| v[(i, k)] * utb[(k, 0)] / s[k]).sum());
        for i in 0..m {
            assert!((sol[(i, 0)] - f.coeffs[(i, 0)]).abs() < 1e-8);
        }
    }

    #[test]
    fn coincident_centres_stay_finite() {
        let c = vec![0.0, 0.0, 1.0, 1.0, 0.5];
        let x = vec![0.0, 0.25, 0.5, 0.75, 1.0];
        let y = Mat::<f64>::from_fn(5, 1, |i, _| x[i] * x[i]);
        let f = Tps::fit(&c, &x, 1, y.as_ref(), &TpsParams::default(), Par::Seq).unwrap();
        assert!(f.coeffs.col(0).iter().all(|v| v.is_finite()));
    }
}
