//! Thin wrappers around faer's dense decompositions that take the parallelism
//! explicitly (faer's convenience methods read a global setting, which kernels must not
//! depend on), plus a few small helpers.

use super::error::{numerical, Result};
use dyn_stack::{MemBuffer, MemStack};
use faer::linalg::evd::{self, ComputeEigenvectors};
use faer::linalg::svd::{self, ComputeSvdVectors};
use faer::{Accum, Mat, MatRef, Par};

/// The parallelism to hand to faer when running on the caller's rayon pool.
pub fn current_par() -> Par {
    let n = rayon::current_num_threads();
    if n <= 1 {
        Par::Seq
    } else {
        Par::rayon(n)
    }
}

/// Eigen-decomposition of a symmetric matrix (only the lower triangle is read).
/// Returns the eigenvalues in nondecreasing order and the unit-norm eigenvectors as
/// columns.
pub fn sym_eig(a: MatRef<'_, f64>, par: Par) -> Result<(Vec<f64>, Mat<f64>)> {
    let n = a.nrows();
    let mut u = Mat::<f64>::zeros(n, n);
    let mut s = faer::diag::Diag::<f64>::zeros(n);
    let req = evd::self_adjoint_evd_scratch::<f64>(n, ComputeEigenvectors::Yes, par, default());
    let mut buf = MemBuffer::new(req);
    evd::self_adjoint_evd(a, s.as_mut(), Some(u.as_mut()), par, MemStack::new(&mut buf), default())
        .map_err(|e| numerical(format!("symmetric eigendecomposition did not converge ({e:?})")))?;
    let vals: Vec<f64> = (0..n).map(|i| s[i]).collect();
    Ok((vals, u))
}

/// Thin singular value decomposition `a = U diag(s) V^T`, singular values nonincreasing.
pub fn thin_svd(a: MatRef<'_, f64>, par: Par) -> Result<(Mat<f64>, Vec<f64>, Mat<f64>)> {
    let (m, n) = a.shape();
    let k = m.min(n);
    let mut u = Mat::<f64>::zeros(m, k);
    let mut v = Mat::<f64>::zeros(n, k);
    let mut s = faer::diag::Diag::<f64>::zeros(k);
    let req = svd::svd_scratch::<f64>(m, n, ComputeSvdVectors::Thin, ComputeSvdVectors::Thin, par, default());
    let mut buf = MemBuffer::new(req);
    svd::svd(a, s.as_mut(), Some(u.as_mut()), Some(v.as_mut()), par, MemStack::new(&mut buf), default())
        .map_err(|e| numerical(format!("singular value decomposition did not converge ({e:?})")))?;
    let sv: Vec<f64> = (0..k).map(|i| s[i]).collect();
    Ok((u, sv, v))
}

/// Full SVD's left factor (all `m` columns), used to obtain null-space bases.
pub fn full_left_svd(a: MatRef<'_, f64>, par: Par) -> Result<(Mat<f64>, Vec<f64>)> {
    let (m, n) = a.shape();
    let k = m.min(n);
    let mut u = Mat::<f64>::zeros(m, m);
    let mut s = faer::diag::Diag::<f64>::zeros(k);
    let req = svd::svd_scratch::<f64>(m, n, ComputeSvdVectors::Full, ComputeSvdVectors::No, par, default());
    let mut buf = MemBuffer::new(req);
    svd::svd(a, s.as_mut(), Some(u.as_mut()), None, par, MemStack::new(&mut buf), default())
        .map_err(|e| numerical(format!("singular value decomposition did not converge ({e:?})")))?;
    Ok((u, (0..k).map(|i| s[i]).collect()))
}

/// `lhs * rhs` into a new matrix.
pub fn matmul(lhs: MatRef<'_, f64>, rhs: MatRef<'_, f64>, par: Par) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(lhs.nrows(), rhs.ncols());
    faer::linalg::matmul::matmul(out.as_mut(), Accum::Replace, lhs, rhs, 1.0, par);
    out
}

/// Solves `a x = b` for a small symmetric positive definite `a` (row-major, n x n) by
/// an in-place Cholesky factorisation. Returns `None` if `a` is not positive definite.
pub fn cholesky_solve_small(a: &mut [f64], n: usize, b: &mut [f64]) -> Option<()> {
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        if d.is_nan() || d <= 0.0 {
            return None;
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in (j + 1)..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / d;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i * n + k] * b[k];
        }
        b[i] = s / a[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in (i + 1)..n {
            s -= a[k * n + i] * b[k];
        }
        b[i] = s / a[i * n + i];
    }
    Some(())
}

/// Dot product with a fixed summation order (four interleaved partial sums, combined
/// pairwise), so results do not depend on threading.
#[inline]
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let mut s = [0.0f64; 4];
    let chunks = n / 4;
    for c in 0..chunks {
        let i = 4 * c;
        s[0] += a[i] * b[i];
        s[1] += a[i + 1] * b[i + 1];
        s[2] += a[i + 2] * b[i + 2];
        s[3] += a[i + 3] * b[i + 3];
    }
    let mut tail = 0.0;
    for i in (4 * chunks)..n {
        tail += a[i] * b[i];
    }
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}

/// Squared Euclidean distance with the same fixed summation order as [`dot`].
#[inline]
pub fn sq_dist(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let mut s = [0.0f64; 4];
    let chunks = n / 4;
    for c in 0..chunks {
        let i = 4 * c;
        let d0 = a[i] - b[i];
        let d1 = a[i + 1] - b[i + 1];
        let d2 = a[i + 2] - b[i + 2];
        let d3 = a[i + 3] - b[i + 3];
        s[0] += d0 * d0;
        s[1] += d1 * d1;
        s[2] += d2 * d2;
        s[3] += d3 * d3;
    }
    let mut tail = 0.0;
    for i in (4 * chunks)..n {
        let d = a[i] - b[i];
        tail += d * d;
    }
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}

fn default<T: Default>() -> T {
    T::default()
}

/// Copies a faer matrix into a row-major vector.
pub fn to_row_major(m: MatRef<'_, f64>) -> Vec<f64> {
    let mut out = Vec::with_capacity(m.nrows() * m.ncols());
    for i in 0..m.nrows() {
        for j in 0..m.ncols() {
            out.push(m[(i, j)]);
        }
    }
    out
}

/// `lhs * rhs` with the columns of `rhs` split into fixed chunks of `CHUNK_COLS`,
/// each chunk a sequential faer product on the caller's rayon pool. Each output entry
/// is computed by exactly one sequential product, so the result does not depend on the
/// number of threads, and this degrades gracefully on an oversubscribed machine.
pub fn par_matmul(lhs: MatRef<'_, f64>, rhs: MatRef<'_, f64>) -> Mat<f64> {
    use rayon::prelude::*;
    const CHUNK_COLS: usize = 1024;
    let (m, n) = (lhs.nrows(), rhs.ncols());
    let mut out = Mat::<f64>::zeros(m, n);
    if n <= CHUNK_COLS {
        faer::linalg::matmul::matmul(out.as_mut(), Accum::Replace, lhs, rhs, 1.0, Par::Seq);
        return out;
    }
    let pieces: Vec<Mat<f64>> = (0..n.div_ceil(CHUNK_COLS))
        .into_par_iter()
        .map(|c| {
            let c0 = c * CHUNK_COLS;
            let w = CHUNK_COLS.min(n - c0);
            matmul(lhs, rhs.subcols(c0, w), Par::Seq)
        })
        .collect();
    for (c, p) in pieces.iter().enumerate() {
        out.as_mut().subcols_mut(c * CHUNK_COLS, p.ncols()).copy_from(p.as_ref());
    }
    out
}
