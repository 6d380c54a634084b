//! Standard locally linear embedding (Roweis & Saul 2000), written to reproduce
//! scikit-learn's `LocallyLinearEmbedding(method="standard")` step by step:
//!
//! 1. the `k` nearest neighbours of every frame, excluding the frame itself
//!    ([`super::knn::knn`]; ties go to the smaller frame index);
//! 2. reconstruction weights: with `Z` the neighbours minus the frame (k x D), the local
//!    Gram matrix `C = Z Z^T` gets `R = reg * trace(C)` added to its diagonal (or `R = reg`
//!    when the trace is zero), exactly like sklearn's `barycenter_weights` (always, not
//!    only when k > D); `C w = 1` is solved by Cholesky and `w` is scaled to sum to one;
//! 3. `M = (I - W)^T (I - W)`;
//! 4. the embedding is the eigenvectors of `M` for the 2nd to `(e+1)`-th smallest
//!    eigenvalues (the smallest, whose eigenvector is the constant, is skipped). Like
//!    sklearn the eigenvectors have unit Euclidean norm (no `sqrt(T)` scaling).
//!
//! Eigenvector signs are free; this implementation makes the entry of largest absolute
//! value of each column positive (the first such entry on ties), so results are
//! reproducible. Within a (near-)degenerate eigenvalue cluster the basis is also only
//! defined up to rotation, which is why comparisons use orthogonal Procrustes.
//!
//! Two eigensolvers: the dense one builds `M` as a dense matrix and calls faer's
//! symmetric eigendecomposition (this is sklearn's `eigen_solver="dense"`); the sparse
//! one keeps `M` sparse (at most about `k^2` nonzeros per row), factors `M + sigma I`
//! with faer's sparse Cholesky (AMD ordering), and runs block inverse (subspace)
//! iteration with Rayleigh-Ritz on that factorisation, projecting out the constant
//! vector. See [`SparseParams`].

use super::error::{check_finite, numerical, param, LearnError, Result};
#[cfg(test)]
use super::knn::knn;
use super::knn::{knn_with_gram, Gram};
use super::linalg::{cholesky_solve_small, dot, sym_eig};
use dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::cholesky::{factorize_symbolic_cholesky, LltRef, SymbolicCholesky, SymmetricOrdering};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, Mat, MatRef, Par, Side};
use rayon::prelude::*;

/// Which eigensolver to use for the bottom eigenvectors of `M`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EigenSolver {
    /// Dense below or at [`LleParams::dense_max_frames`] frames, sparse above.
    Auto,
    /// Dense symmetric eigendecomposition of the full `M` (O(T^3), exact reference).
    Dense,
    /// Sparse Cholesky shift-invert subspace iteration.
    Sparse,
}

/// Parameters of the sparse eigensolver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SparseParams {
    /// The shift `sigma` relative to the largest diagonal entry of `M` (default 1e-12):
    /// `M + sigma I` must be numerically positive definite (M itself is singular: the
    /// constant vector is in its null space) but `sigma` should stay below the wanted
    /// eigenvalues so that convergence is fast. If the factorisation fails the shift is
    /// multiplied by 100, up to five times.
    pub relative_shift: f64,
    /// Extra vectors in the iterated block beyond the `e` wanted ones (default 8); the
    /// convergence factor per iteration is about `lambda_e / lambda_(e+extra)`.
    pub extra_vectors: usize,
    /// Iteration limit (default 300).
    pub max_iterations: usize,
    /// Convergence: the wanted Ritz vectors change by less than this (Frobenius norm of
    /// the change of the projector, default 1e-12) between iterations, or their
    /// residuals `|M x - theta x|` fall below `tolerance * max diag(M)`.
    pub tolerance: f64,
}

impl Default for SparseParams {
    fn default() -> Self {
        SparseParams { relative_shift: 1e-12, extra_vectors: 8, max_iterations: 300, tolerance: 1e-12 }
    }
}

/// Parameters of [`lle`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LleParams {
    /// Number of neighbours `k` (default 8; must be below the number of frames).
    pub n_neighbors: usize,
    /// Embedding dimension `e` (default 3, as in the paper's Fig. 6).
    pub n_components: usize,
    /// Regularisation of the local Gram matrix relative to its trace (default 1e-3,
    /// sklearn's default).
    pub reg: f64,
    /// Eigensolver choice (default [`EigenSolver::Auto`]).
    pub solver: EigenSolver,
    /// Largest sequence length solved densely under `Auto` (default 200, measured on a
    /// shared 2-core machine with d = 50: dense 9 ms vs sparse 3 ms at 200 frames, 173
    /// vs 19 ms at 600, 1.08 s vs 0.12 s at 1200; 200 is also sklearn's own switch to
    /// ARPACK). Below it the dense path is the exact reference and cheap.
    pub dense_max_frames: usize,
    /// Sparse eigensolver settings.
    pub sparse: SparseParams,
    /// After the dense eigendecomposition, polish the eigenvectors with up to three
    /// shift-invert subspace iterations (default true; costs a sparse Cholesky, much
    /// less than the dense decomposition). Dense eigenvectors of nearly degenerate
    /// bottom spectra carry rounding errors of about `eps / gap`; the polish removes
    /// most of ours, so what remains in a comparison is mostly the reference's.
    pub refine_dense: bool,
}

impl Default for LleParams {
    fn default() -> Self {
        LleParams {
            n_neighbors: 8,
            n_components: 3,
            reg: 1e-3,
            solver: EigenSolver::Auto,
            dense_max_frames: 200,
            sparse: SparseParams::default(),
            refine_dense: true,
        }
    }
}

/// Which solver actually ran.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolverUsed {
    /// Dense eigendecomposition.
    Dense,
    /// Sparse subspace iteration, with the number of iterations it took.
    Sparse {
        /// Iterations performed.
        iterations: usize,
        /// Whether the convergence test was met (otherwise the iteration limit was hit).
        converged: bool,
    },
}

/// Result of [`lle`].
#[derive(Debug, Clone)]
pub struct Embedding {
    /// Embedded coordinates, `frames x e` (column `j` is the unit-norm eigenvector of the
    /// `(j+2)`-th smallest eigenvalue).
    pub coords: Mat<f64>,
    /// The eigenvalues belonging to the columns of `coords`.
    pub eigenvalues: Vec<f64>,
    /// Their sum, which is what sklearn reports as `reconstruction_error_`.
    pub reconstruction_error: f64,
    /// The neighbour lists, row-major `frames x k`.
    pub neighbors: Vec<usize>,
    /// Which solver ran.
    pub solver: SolverUsed,
}

/// The reconstruction weights, row-major `frames x k`, aligned with `neighbors`.
pub fn barycenter_weights(
    data: &[f64],
    frames: usize,
    dims: usize,
    neighbors: &[usize],
    k: usize,
    reg: f64,
) -> Result<Vec<f64>> {
    barycenter_weights_impl(data, frames, dims, neighbors, k, reg, None)
}

/// Relative cancellation beyond which a local Gram matrix taken from the global one is
/// recomputed from the data: `trace(C)` below this fraction of the neighbours' squared
/// norms (so at most about 5 of 16 digits are lost).
const GRAM_CANCELLATION: f64 = 1e-5;

/// With `gram` given, the local Gram matrices are read off the centred global Gram
/// matrix, `C_ab = G_ja,jb - G_i,ja - G_i,jb + G_ii`, unless that cancels too many digits
/// (see [`GRAM_CANCELLATION`]), in which case `Z Z^T` is computed directly.
fn barycenter_weights_impl(
    data: &[f64],
    frames: usize,
    dims: usize,
    neighbors: &[usize],
    k: usize,
    reg: f64,
    gram: Option<&Gram>,
) -> Result<Vec<f64>> {
    let mut w = vec![0.0; frames * k];
    let failed = std::sync::atomic::AtomicBool::new(false);
    w.par_chunks_mut(k).enumerate().for_each(|(i, wi)| {
        let xi = &data[i * dims..(i + 1) * dims];
        let nb = &neighbors[i * k..(i + 1) * k];
        let mut c = vec![0.0; k * k];
        let mut from_gram = false;
        if let Some(gm) = gram {
            let g = &gm.g;
            let mut scale = 0.0;
            for a in 0..k {
                for b in 0..=a {
                    let v = g[(nb[a], nb[b])] - g[(i, nb[a])] - g[(i, nb[b])] + g[(i, i)];
                    c[a * k + b] = v;
                    c[b * k + a] = v;
                }
                scale += gm.norms[nb[a]] + gm.norms[i];
            }
            let trace: f64 = (0..k).map(|a| c[a * k + a]).sum();
            from_gram = trace > GRAM_CANCELLATION * scale;
        }
        if !from_gram {
            // Z = neighbours - x_i, row-major k x dims.
            let mut z = vec![0.0; k * dims];
            for (a, &j) in nb.iter().enumerate() {
                let xj = &data[j * dims..(j + 1) * dims];
                for ((zv, a_), b_) in z[a * dims..(a + 1) * dims].iter_mut().zip(xj).zip(xi) {
                    *zv = a_ - b_;
                }
            }
            for a in 0..k {
                for b in 0..=a {
                    let v = dot(&z[a * dims..(a + 1) * dims], &z[b * dims..(b + 1) * dims]);
                    c[a * k + b] = v;
                    c[b * k + a] = v;
                }
            }
        }
        let trace: f64 = (0..k).map(|a| c[a * k + a]).sum();
        let r = if trace > 0.0 { reg * trace } else { reg };
        for a in 0..k {
            c[a * k + a] += r;
        }
        wi.iter_mut().for_each(|v| *v = 1.0);
        if cholesky_solve_small(&mut c, k, wi).is_none() {
            failed.store(true, std::sync::atomic::Ordering::Relaxed);
            return;
        }
        let s: f64 = wi.iter().sum();
        if !(s.is_finite() && s != 0.0) {
            failed.store(true, std::sync::atomic::Ordering::Relaxed);
            return;
        }
        wi.iter_mut().for_each(|v| *v /= s);
    });
    if failed.into_inner() {
        return Err(numerical("a local Gram matrix is singular (duplicated frames with reg = 0?); use reg > 0"));
    }
    Ok(w)
}

/// Locally linear embedding of a row-major `frames x dims` sequence (see the module
/// documentation). Runs on the caller's rayon pool; the output does not depend on the
/// number of threads.
pub fn lle(data: &[f64], frames: usize, dims: usize, p: &LleParams) -> Result<Embedding> {
    let k = p.n_neighbors;
    let e = p.n_components;
    if data.len() != frames * dims {
        return Err(LearnError::Shape {
            what: "LLE input (frames x dims)".into(),
            expected: frames * dims,
            got: data.len(),
        });
    }
    if dims == 0 {
        return Err(param("LLE input has zero dimensions"));
    }
    if e == 0 {
        return Err(param("the embedding dimension must be at least 1"));
    }
    if k == 0 || k >= frames {
        return Err(param(format!(
            "n_neighbors must be in 1..{} for {frames} frames, got {k}",
            frames.saturating_sub(1)
        )));
    }
    if e + 1 > frames {
        return Err(param(format!("embedding dimension {e} needs at least {} frames, got {frames}", e + 1)));
    }
    if !(p.reg >= 0.0) || !p.reg.is_finite() {
        return Err(param(format!("reg must be finite and >= 0, got {}", p.reg)));
    }
    check_finite("the LLE input", data)?;
    let (neighbors, gram) = knn_with_gram(data, frames, dims, k)?;
    let w = barycenter_weights_impl(data, frames, dims, &neighbors, k, p.reg, gram.as_ref())?;
    let use_dense = match p.solver {
        EigenSolver::Dense => true,
        EigenSolver::Sparse => false,
        EigenSolver::Auto => frames <= p.dense_max_frames,
    };
    // The sparse iteration needs room for its block.
    let use_dense = use_dense || frames <= e + 2;
    let (mut coords, eigenvalues, solver) = if use_dense {
        let m = dense_m(frames, k, &neighbors, &w);
        let (vals, vecs) = sym_eig(m.as_ref(), Par::Seq)?;
        let mut coords = vecs.subcols(1, e).to_owned();
        let mut values = vals[1..=e].to_vec();
        if p.refine_dense && frames > e + 2 {
            // Polish: a few shift-invert subspace iterations started from the dense
            // eigenvectors, which sharpens them to the accuracy inverse iteration gives.
            let b = (e + p.sparse.extra_vectors.max(1)).min(frames - 1);
            let init = vecs.subcols(1, b).to_owned();
            let sp = SparseParams { max_iterations: 3, ..p.sparse };
            let (c, v, _) = sparse_bottom(frames, k, &neighbors, &w, e, &sp, Some(init))?;
            coords = c;
            values = v;
        }
        (coords, values, SolverUsed::Dense)
    } else {
        sparse_bottom(frames, k, &neighbors, &w, e, &p.sparse, None)?
    };
    fix_signs(&mut coords);
    let reconstruction_error = eigenvalues.iter().sum();
    if !coords.col_iter().all(|c| c.iter().all(|v| v.is_finite())) {
        return Err(numerical("the embedding contains non-finite values"));
    }
    Ok(Embedding { coords, eigenvalues, reconstruction_error, neighbors, solver })
}

/// Makes the largest-magnitude entry of every column positive.
pub fn fix_signs(m: &mut Mat<f64>) {
    for j in 0..m.ncols() {
        let mut best = 0usize;
        for i in 0..m.nrows() {
            if m[(i, j)].abs() > m[(best, j)].abs() {
                best = i;
            }
        }
        if m[(best, j)] < 0.0 {
            for i in 0..m.nrows() {
                m[(i, j)] = -m[(i, j)];
            }
        }
    }
}

/// Dense `M = (I - W)^T (I - W)`, assembled in a fixed order.
fn dense_m(frames: usize, k: usize, nb: &[usize], w: &[f64]) -> Mat<f64> {
    let mut m = Mat::<f64>::zeros(frames, frames);
    for i in 0..frames {
        m[(i, i)] += 1.0;
        let ni = &nb[i * k..(i + 1) * k];
        let wi = &w[i * k..(i + 1) * k];
        for a in 0..k {
            m[(i, ni[a])] -= wi[a];
            m[(ni[a], i)] -= wi[a];
            for b in 0..k {
                m[(ni[a], ni[b])] += wi[a] * wi[b];
            }
        }
    }
    m
}

/// Sparse `M` in compressed-column form with sorted rows, both triangles.
struct Csc {
    n: usize,
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    val: Vec<f64>,
}

fn sparse_m(frames: usize, k: usize, nb: &[usize], w: &[f64]) -> Csc {
    // (col, row, value) contributions in a fixed order, then a stable sort and merge.
    let mut trip: Vec<(usize, usize, f64)> = Vec::with_capacity(frames * (k * k + 2 * k + 1));
    for i in 0..frames {
        trip.push((i, i, 1.0));
        let ni = &nb[i * k..(i + 1) * k];
        let wi = &w[i * k..(i + 1) * k];
        for a in 0..k {
            trip.push((ni[a], i, -wi[a]));
            trip.push((i, ni[a], -wi[a]));
            for b in 0..k {
                trip.push((ni[b], ni[a], wi[a] * wi[b]));
            }
        }
    }
    trip.sort_by_key(|x| (x.0, x.1));
    let mut col_ptr = vec![0usize; frames + 1];
    let mut row_idx = Vec::new();
    let mut val: Vec<f64> = Vec::new();
    let mut last: Option<(usize, usize)> = None;
    for (c, r, v) in trip {
        if last == Some((c, r)) {
            *val.last_mut().expect("entry exists") += v;
        } else {
            row_idx.push(r);
            val.push(v);
            col_ptr[c + 1] += 1;
            last = Some((c, r));
        }
    }
    for c in 0..frames {
        col_ptr[c + 1] += col_ptr[c];
    }
    Csc { n: frames, col_ptr, row_idx, val }
}

impl Csc {
    /// `out = self * x` for a column-major block `x`.
    fn apply(&self, x: MatRef<'_, f64>) -> Mat<f64> {
        let mut out = Mat::<f64>::zeros(self.n, x.ncols());
        for j in 0..x.ncols() {
            for c in 0..self.n {
                let xc = x[(c, j)];
                for p in self.col_ptr[c]..self.col_ptr[c + 1] {
                    out[(self.row_idx[p], j)] += self.val[p] * xc;
                }
            }
        }
        out
    }

    /// Lower triangle of `self + shift I` (the diagonal is always stored).
    fn lower_shifted(&self, shift: f64) -> (Vec<usize>, Vec<usize>, Vec<f64>) {
        let mut cp = vec![0usize; self.n + 1];
        let mut ri = Vec::new();
        let mut v = Vec::new();
        for c in 0..self.n {
            for p in self.col_ptr[c]..self.col_ptr[c + 1] {
                let r = self.row_idx[p];
                if r >= c {
                    ri.push(r);
                    v.push(if r == c { self.val[p] + shift } else { self.val[p] });
                }
            }
            cp[c + 1] = ri.len();
        }
        (cp, ri, v)
    }
}

/// Deterministic pseudo-random numbers in [-1, 1) (64-bit LCG, top bits).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }
}

/// Removes the mean of every column (projection orthogonal to the constant vector),
/// then orthonormalises the columns by twice-repeated modified Gram-Schmidt.
fn project_orthonormalize(x: &mut Mat<f64>, rng: &mut Lcg) {
    let (n, b) = x.shape();
    for j in 0..b {
        for attempt in 0..3 {
            for _ in 0..2 {
                let mean = x.col(j).iter().sum::<f64>() / n as f64;
                for i in 0..n {
                    x[(i, j)] -= mean;
                }
                for q in 0..j {
                    let mut d = 0.0;
                    for i in 0..n {
                        d += x[(i, q)] * x[(i, j)];
                    }
                    for i in 0..n {
                        x[(i, j)] -= d * x[(i, q)];
                    }
                }
            }
            let nrm = x.col(j).iter().map(|v| v * v).sum::<f64>().sqrt();
            if nrm > 1e-200 && attempt < 3 {
                for i in 0..n {
                    x[(i, j)] /= nrm;
                }
                break;
            }
            for i in 0..n {
                x[(i, j)] = rng.next();
            }
        }
    }
}

/// Bottom `e` non-constant eigenpairs of the sparse `M` by shift-invert subspace
/// iteration on a sparse Cholesky factorisation of `M + sigma I`.
fn sparse_bottom(
    frames: usize,
    k: usize,
    nb: &[usize],
    w: &[f64],
    e: usize,
    sp: &SparseParams,
    initial: Option<Mat<f64>>,
) -> Result<(Mat<f64>, Vec<f64>, SolverUsed)> {
    let m = sparse_m(frames, k, nb, w);
    let max_diag = (0..frames)
        .map(|c| (m.col_ptr[c]..m.col_ptr[c + 1]).find(|&p| m.row_idx[p] == c).map(|p| m.val[p]).unwrap_or(0.0))
        .fold(0.0f64, f64::max);
    if !(sp.relative_shift > 0.0) || !(sp.tolerance > 0.0) {
        return Err(param("the sparse solver's shift and tolerance must be positive"));
    }
    let par = Par::Seq;
    let mut shift = sp.relative_shift * max_diag.max(1e-300);
    let (cp, ri, _) = m.lower_shifted(0.0);
    let sym = SymbolicSparseColMatRef::new_checked(frames, frames, &cp, None, &ri);
    let symbolic: SymbolicCholesky<usize> =
        factorize_symbolic_cholesky(sym, Side::Lower, SymmetricOrdering::Amd, Default::default())
            .map_err(|e| numerical(format!("sparse symbolic Cholesky failed ({e:?})")))?;
    let mut lvals = vec![0.0; symbolic.len_val()];
    let mut ok = false;
    for _ in 0..6 {
        let (_, _, v) = m.lower_shifted(shift);
        let a = SparseColMatRef::new(sym, &v);
        let mut buf = MemBuffer::new(symbolic.factorize_numeric_llt_scratch::<f64>(par, Default::default()));
        let r = symbolic.factorize_numeric_llt(
            &mut lvals,
            a,
            Side::Lower,
            LltRegularization::default(),
            par,
            MemStack::new(&mut buf),
            Default::default(),
        );
        if r.is_ok() {
            ok = true;
            break;
        }
        shift *= 100.0;
    }
    if !ok {
        return Err(numerical("M + sigma I could not be factored even with an enlarged shift"));
    }
    let llt = LltRef::new(&symbolic, &lvals);
    let b = (e + sp.extra_vectors.max(1)).min(frames - 1);
    let mut rng = Lcg(0x5eed_1e57_u64);
    let mut x = match initial {
        Some(init) if init.shape() == (frames, b) => init,
        _ => Mat::<f64>::from_fn(frames, b, |_, _| rng.next()),
    };
    project_orthonormalize(&mut x, &mut rng);
    let mut solve_buf = MemBuffer::new(symbolic.solve_in_place_scratch::<f64>(b, par));
    let tol_res = sp.tolerance * max_diag;
    let mut prev: Option<Mat<f64>> = None;
    let mut theta = vec![0.0; b];
    let mut iterations = 0;
    let mut converged = false;
    while iterations < sp.max_iterations {
        iterations += 1;
        llt.solve_in_place_with_conj(Conj::No, x.as_mut(), par, MemStack::new(&mut solve_buf));
        if !x.col_iter().all(|c| c.iter().all(|v| v.is_finite())) {
            return Err(numerical("the shift-invert iteration produced non-finite values"));
        }
        project_orthonormalize(&mut x, &mut rng);
        // Rayleigh-Ritz on span(x).
        let mx = m.apply(x.as_ref());
        let mut h = Mat::<f64>::zeros(b, b);
        for i in 0..b {
            for j in 0..=i {
                let mut s = 0.0;
                for r in 0..frames {
                    s += x[(r, i)] * mx[(r, j)];
                }
                h[(i, j)] = s;
                h[(j, i)] = s;
            }
        }
        let (vals, vecs) = sym_eig(h.as_ref(), Par::Seq)?;
        x = super::linalg::matmul(x.as_ref(), vecs.as_ref(), Par::Seq);
        let mxr = super::linalg::matmul(mx.as_ref(), vecs.as_ref(), Par::Seq);
        theta.copy_from_slice(&vals);
        let mut max_res = 0.0f64;
        for j in 0..e {
            let mut s = 0.0;
            for r in 0..frames {
                let d = mxr[(r, j)] - theta[j] * x[(r, j)];
                s += d * d;
            }
            max_res = max_res.max(s.sqrt());
        }
        let cur = x.subcols(0, e).to_owned();
        if max_res <= tol_res {
            converged = true;
            break;
        }
        if let Some(p) = &prev {
            // Distance between the projectors onto the old and new wanted subspaces:
            // sqrt(2 (e - |P^T C|_F^2)).
            let pc = super::linalg::matmul(p.transpose(), cur.as_ref(), Par::Seq);
            let f2: f64 = pc.col_iter().map(|c| c.iter().map(|v| v * v).sum::<f64>()).sum();
            let change = (2.0 * (e as f64 - f2)).max(0.0).sqrt();
            if change <= sp.tolerance {
                converged = true;
                break;
            }
        }
        prev = Some(cur);
    }
    let coords = x.subcols(0, e).to_owned();
    Ok((coords, theta[..e].to_vec(), SolverUsed::Sparse { iterations, converged }))
}

/// Chooses the neighbourhood size with the lowest error among `candidates`, where
/// `error(k)` is any model-quality criterion (the paper uses the reconstruction error of
/// the fitted generative model, §4.1; see `super::auto::model_error`). Candidates whose
/// evaluation fails are skipped; ties go to the smaller `k`. Returns the chosen `k` and
/// every `(k, error)` evaluated, in the order given.
pub fn choose_k<F>(candidates: &[usize], mut error: F) -> Result<(usize, Vec<(usize, f64)>)>
where
    F: FnMut(usize) -> Result<f64>,
{
    if candidates.is_empty() {
        return Err(param("k = auto needs a non-empty candidate range"));
    }
    let mut table = Vec::new();
    let mut best: Option<(usize, f64)> = None;
    let mut last_err = None;
    for &k in candidates {
        match error(k) {
            Ok(v) if v.is_finite() => {
                table.push((k, v));
                let better = match best {
                    None => true,
                    Some((bk, bv)) => v < bv || (v == bv && k < bk),
                };
                if better {
                    best = Some((k, v));
                }
            }
            Ok(_) => {}
            Err(e) => last_err = Some(e),
        }
    }
    match best {
        Some((k, _)) => Ok((k, table)),
        None => Err(last_err.unwrap_or_else(|| numerical("no candidate neighbourhood size gave a finite model error"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::kernel::procrustes::procrustes_residual;

    pub(crate) fn helix(frames: usize, dims: usize) -> Vec<f64> {
        let mut d = Vec::with_capacity(frames * dims);
        for t in 0..frames {
            let s = t as f64 / (frames - 1) as f64 * 3.0;
            for a in 0..dims {
                let f = 1.0 + (a % 5) as f64 * 0.3;
                let ph = a as f64 * 0.77;
                d.push((f * s + ph).sin() + 0.01 * ((t * 31 + a * 17) % 13) as f64 / 13.0);
            }
        }
        d
    }

    #[test]
    fn weights_sum_to_one_and_reconstruct_in_plane() {
        // Points on a plane in R^3, k = 4 > intrinsic dimension: weights sum to one.
        let frames = 40;
        let d: Vec<f64> = (0..frames)
            .flat_map(|t| {
                let (u, v) = ((t % 8) as f64, (t / 8) as f64);
                [u, v + 0.1 * u, 2.0 * u - v]
            })
            .collect();
        let nb = knn(&d, frames, 3, 4).unwrap();
        let w = barycenter_weights(&d, frames, 3, &nb, 4, 1e-3).unwrap();
        for i in 0..frames {
            let s: f64 = w[i * 4..(i + 1) * 4].iter().sum();
            assert!((s - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn embedding_is_orthonormal_and_orthogonal_to_constant() {
        let (frames, dims) = (120, 30);
        let d = helix(frames, dims);
        let emb = lle(&d, frames, dims, &LleParams::default()).unwrap();
        let c = &emb.coords;
        for a in 0..3 {
            let s: f64 = c.col(a).iter().sum();
            // Orthogonal to the normalised constant vector up to rounding over the gap
            // between the zero eigenvalue and the next one (here about 3e-9).
            let c1 = s / (frames as f64).sqrt();
            assert!(c1.abs() < 1e-6, "component along the constant {c1}, eigenvalues {:?}", emb.eigenvalues);
            for b in 0..3 {
                let dd: f64 = (0..frames).map(|i| c[(i, a)] * c[(i, b)]).sum();
                let want = if a == b { 1.0 } else { 0.0 };
                assert!((dd - want).abs() < 1e-10);
            }
        }
        assert!(emb.eigenvalues.windows(2).all(|w| w[0] <= w[1]));
    }

    #[test]
    fn sparse_matches_dense() {
        let (frames, dims) = (300, 20);
        let d = helix(frames, dims);
        let mut p = LleParams { n_neighbors: 10, solver: EigenSolver::Dense, ..LleParams::default() };
        let a = lle(&d, frames, dims, &p).unwrap();
        p.solver = EigenSolver::Sparse;
        let b = lle(&d, frames, dims, &p).unwrap();
        assert!(matches!(b.solver, SolverUsed::Sparse { .. }));
        let r = procrustes_residual(a.coords.as_ref(), b.coords.as_ref()).unwrap();
        assert!(r < 1e-6, "relative Procrustes residual {r}");
        for (x, y) in a.eigenvalues.iter().zip(&b.eigenvalues) {
            assert!((x - y).abs() <= 1e-8 * y.abs() + 1e-13, "{a:?} {b:?}", a = a.eigenvalues, b = b.eigenvalues);
        }
    }

    #[test]
    fn deterministic_across_thread_counts() {
        let (frames, dims) = (200, 64);
        let d = helix(frames, dims);
        for solver in [EigenSolver::Dense, EigenSolver::Sparse] {
            let p = LleParams { solver, ..LleParams::default() };
            let run = |n| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .build()
                    .unwrap()
                    .install(|| lle(&d, frames, dims, &p).unwrap())
            };
            let (a, b) = (run(1), run(2));
            assert_eq!(a.neighbors, b.neighbors);
            for j in 0..3 {
                for i in 0..frames {
                    assert_eq!(a.coords[(i, j)].to_bits(), b.coords[(i, j)].to_bits());
                }
            }
        }
    }

    #[test]
    fn choose_k_picks_minimum() {
        let (k, table) = choose_k(&[4, 5, 6, 7], |k| Ok(((k as f64) - 5.7).abs())).unwrap();
        assert_eq!(k, 6);
        assert_eq!(table.len(), 4);
        assert!(choose_k(&[], |_| Ok(0.0)).is_err());
    }

    #[test]
    fn rejects_bad_parameters() {
        let d = helix(10, 4);
        let p = LleParams { n_neighbors: 10, ..LleParams::default() };
        assert!(lle(&d, 10, 4, &p).is_err());
        let mut bad = d.clone();
        bad[3] = f64::NAN;
        assert!(lle(&bad, 10, 4, &LleParams::default()).is_err());
    }
}
