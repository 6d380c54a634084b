//! Iterative solver for the damped LM normal equations of a fine lattice
//! level: projected preconditioned conjugate gradients with a geometric
//! multigrid V-cycle as preconditioner.
//!
//! The system is `(H + mu I) delta = -g` subject to `A delta = c` (the hard
//! constraints, `c` nonzero only on the step that moves onto them). The
//! solution is split as `delta = delta_p + delta_n`: `delta_p = A^T (A
//! A^T)^-1 c` is the minimum-norm step onto the constraints and `delta_n`
//! lies in the null space of `A`, where CG runs with the projector `Pi = I -
//! A^T (A A^T)^-1 A` applied to every residual and preconditioned residual
//! (so every iterate meets the constraints exactly, up to rounding). `A A^T`
//! (3 rows per constraint, 64 weights each) is small and factorised densely.
//!
//! Preconditioner: a V-cycle over coarser lattices obtained by doubling the
//! cells along every axis with an even cell count. Each coarse operator is
//! assembled directly from the fine level's samples and residual weights on
//! the coarse lattice (for the data term this is exactly the Galerkin
//! product `P^T J^T W J P`, because the B-spline refinement `P` reproduces
//! the coarse deformation; the bending term uses the fine level's scale).
//! Smoother: damped block Jacobi (3 x 3 per node). Coarsest operator: sparse
//! Cholesky. The V-cycle is symmetric (same sweeps before and after the
//! coarse correction), so CG applies.
//!
//! Determinism: the matrix-vector products run in parallel over block rows,
//! each row summed sequentially in a fixed order; all dot products, the
//! restriction and the constraint projections are sequential. The result
//! does not depend on the thread count.

use super::{assemble, build_level_opts, symbolic_for, Eval, FitParams, LevelOptions, LevelSystem};
use super::{factorize, solve_factored, solve_factored_multi, RegisterError, Sample};
use crate::register::kernel::ffd::Lattice;
use nalgebra::{DMatrix, DVector, Matrix3};
use rayon::prelude::*;
use std::borrow::Cow;

/// Parameters of the linear solver of each LM step.
#[derive(Debug, Clone, PartialEq)]
pub struct SolverParams {
    /// Levels with at least this many unknowns use the iterative solver
    /// (projected PCG); smaller ones the sparse Cholesky. Default 6000: the
    /// 10 mm level of a face (about 8K unknowns) is iterative, the 20 mm
    /// level (about 2.6K) direct.
    pub pcg_min_unknowns: usize,
    /// CG stops when the preconditioned residual norm `sqrt(r^T M^-1 r)`
    /// (an estimate of the energy norm of the error) falls below this
    /// fraction of its value at the start. Default 0.05 (an inexact
    /// Newton step; LM only needs a good descent direction).
    pub cg_rel_tol: f64,
    /// At most this many CG iterations per LM step. Default 20.
    pub cg_max_iterations: usize,
    /// The multigrid hierarchy stops coarsening once a level has at most
    /// this many unknowns; that level is solved by Cholesky. Default 3000.
    pub coarse_max_unknowns: usize,
    /// Degree of the Chebyshev smoother (block-Jacobi preconditioned)
    /// applied before and after each coarse correction. Default 2.
    pub smoother_degree: usize,
    /// The smoother damps the eigenvalues of `D^-1 A` in `[l / ratio, l]`,
    /// `l` the largest (estimated by power iteration once per lattice
    /// level, times 1.3). Default 20.
    pub smoother_ratio: f64,
    /// Samples per cell used to assemble the coarse operators (at most).
    /// With no limit the data term of every coarse operator is exactly
    /// the Galerkin product; a limit makes them cheaper and approximate.
    /// Default 256.
    pub coarse_max_samples_per_cell: usize,
    /// Start CG from the best multiple of the previous LM step (projected
    /// onto the constraints' null space) rather than from zero. Default true.
    pub warm_start: bool,
}

impl Default for SolverParams {
    fn default() -> Self {
        Self {
            pcg_min_unknowns: 6000,
            cg_rel_tol: 5e-2,
            cg_max_iterations: 20,
            coarse_max_unknowns: 3000,
            smoother_degree: 2,
            smoother_ratio: 20.0,
            warm_start: true,
            coarse_max_samples_per_cell: 256,
        }
    }
}

impl SolverParams {
    pub(super) fn validate(&self) -> Result<(), String> {
        if !(self.cg_rel_tol.is_finite() && self.cg_rel_tol > 0.0 && self.cg_rel_tol < 1.0) {
            return Err(format!("solver.cg_rel_tol must be in (0, 1), got {}", self.cg_rel_tol));
        }
        if self.coarse_max_samples_per_cell == 0 {
            return Err("solver.coarse_max_samples_per_cell must be >= 1".into());
        }
        if self.cg_max_iterations == 0 {
            return Err("solver.cg_max_iterations must be >= 1".into());
        }
        if self.smoother_degree == 0 || self.smoother_degree > 20 {
            return Err(format!("solver.smoother_degree must be in 1..=20, got {}", self.smoother_degree));
        }
        if !(self.smoother_ratio.is_finite() && self.smoother_ratio > 1.0) {
            return Err(format!("solver.smoother_ratio must be > 1, got {}", self.smoother_ratio));
        }
        Ok(())
    }
}

/// Safety factor on the power-iteration estimate of the largest eigenvalue
/// of `D^-1 A` (power iteration approaches it from below; a Chebyshev
/// smoother whose interval misses the top of the spectrum amplifies it).
const LMAX_SAFETY: f64 = 1.3;

/// One coarse level of the hierarchy (fixed for a lattice level).
pub(super) struct CoarseLevel {
    pub(super) lattice: Lattice,
    pub(super) sys: LevelSystem,
    /// Prolongation to the next finer level: for each of its active nodes,
    /// `p_ptr[a]..p_ptr[a + 1]` entries (coarse active node, weight).
    p_ptr: Vec<usize>,
    p_col: Vec<u32>,
    p_w: Vec<f64>,
    /// Damping multiplier relative to the finest level (the row sums of
    /// `P^T P`: 2 per refined axis).
    damping_factor: f64,
    bottom: bool,
}

/// Coarser lattice (cells doubled along the axes with an even count), or
/// `None` when no axis can be coarsened.
fn coarsen(lat: &Lattice) -> Option<(Lattice, [bool; 3])> {
    let mut cells = lat.cells;
    let mut spacing = lat.spacing;
    let mut axes = [false; 3];
    for a in 0..3 {
        if cells[a] >= 2 && cells[a].is_multiple_of(2) {
            cells[a] /= 2;
            spacing[a] *= 2.0;
            axes[a] = true;
        }
    }
    if !axes.contains(&true) {
        return None;
    }
    Lattice::new(lat.origin, spacing, cells).ok().map(|l| (l, axes))
}

/// 1-D subdivision weights: fine node `f` receives coarse node `q` with
/// mask `(1, 4, 6, 4, 1) / 8` at `f - 2 q + 1` (the rule of
/// `Lattice::refine_axes`).
fn subdivision_1d(f: usize, n_coarse: usize, halved: bool) -> Vec<(usize, f64)> {
    if !halved {
        return vec![(f, 1.0)];
    }
    let f = f as isize;
    let qlo = (f - 1).div_euclid(2);
    let mut out = Vec::with_capacity(3);
    for q in qlo.max(0)..=(qlo + 2).min(n_coarse as isize - 1) {
        let s = match f - 2 * q + 1 {
            -2 | 2 => 1.0 / 8.0,
            -1 | 1 => 4.0 / 8.0,
            0 => 6.0 / 8.0,
            _ => continue,
        };
        out.push((q as usize, s));
    }
    out
}

/// 1-D subdivision matrix of a fine cell at sub-position `s` (0 or 1) of
/// its coarse cell: `R[a][b]` = weight of coarse cell node `b` in fine cell
/// node `a`.
fn cell_subdivision(s: usize) -> [[f64; 4]; 4] {
    let mask = [1.0 / 8.0, 4.0 / 8.0, 6.0 / 8.0, 4.0 / 8.0, 1.0 / 8.0];
    let mut r = [[0.0; 4]; 4];
    for (a, row) in r.iter_mut().enumerate() {
        for (b, v) in row.iter_mut().enumerate() {
            let kk = s as isize + a as isize - 2 * b as isize + 1;
            if (-2..=2).contains(&kk) {
                *v = mask[(kk + 2) as usize];
            }
        }
    }
    r
}

/// The bending term of a coarse level as the exact Galerkin image of the
/// finest level's: the sum over the finest active cells of `R^T K R`, `R`
/// the (tensor-product) subdivision from the containing coarse cell.
/// `halvings[a]` is the number of halvings along axis `a` between the two.
fn galerkin_bending(
    fine_lat: &Lattice,
    fine: &LevelSystem,
    clat: &Lattice,
    coarse: &LevelSystem,
    halvings: [u32; 3],
) -> Vec<f64> {
    use std::collections::HashMap;
    let mut out = vec![0.0; coarse.bend_blocks.len()];
    let kf = DMatrix::from_row_slice(64, 64, &fine.bend);
    let mut cache: HashMap<[usize; 3], Vec<f64>> = HashMap::new();
    let (fx, fy) = (fine_lat.cells[0], fine_lat.cells[1]);
    let (cx, cy) = (clat.cells[0], clat.cells[1]);
    for &fc in &fine.cells {
        let fc = fc as usize;
        let f = [fc % fx, (fc / fx) % fy, fc / (fx * fy)];
        let sub: [usize; 3] = std::array::from_fn(|a| f[a] & ((1usize << halvings[a]) - 1));
        let cc: [usize; 3] = std::array::from_fn(|a| f[a] >> halvings[a]);
        let cflat = (cc[0] + cx * (cc[1] + cy * cc[2])) as u32;
        let Ok(ci) = coarse.cells.binary_search(&cflat) else {
            continue;
        };
        let ksub = cache.entry(sub).or_insert_with(|| {
            // Composite 1-D subdivision per axis, finest first.
            let r1: Vec<nalgebra::Matrix4<f64>> = (0..3)
                .map(|a| {
                    let mut m = nalgebra::Matrix4::<f64>::identity();
                    for lv in 0..halvings[a] {
                        let r = cell_subdivision((sub[a] >> lv) & 1);
                        m *= nalgebra::Matrix4::from_fn(|i, j| r[i][j]);
                    }
                    m
                })
                .collect();
            let r64 = DMatrix::<f64>::from_fn(64, 64, |l, m| {
                let (la, lb, lc) = (l % 4, (l / 4) % 4, l / 16);
                let (ma, mb, mc) = (m % 4, (m / 4) % 4, m / 16);
                r1[0][(la, ma)] * r1[1][(lb, mb)] * r1[2][(lc, mc)]
            });
            let k = r64.transpose() * &kf * &r64;
            (0..64 * 64).map(|i| k[(i / 64, i % 64)]).collect()
        });
        let cb = &coarse.cell_blocks[ci * 2080..(ci + 1) * 2080];
        let mut p = 0;
        for l in 0..64 {
            for m in l..64 {
                let pos = cb[p] as usize;
                p += 1;
                let k = ksub[l * 64 + m];
                for c in 0..3 {
                    out[9 * pos + 4 * c] += k;
                }
            }
        }
    }
    out
}

/// Builds the coarse hierarchy below the fine level `(lattice, sys)`.
pub(super) fn build_hierarchy(
    lattice: &Lattice,
    sys: &LevelSystem,
    samples: &[Sample],
    cons: &[(nalgebra::Vector3<f64>, nalgebra::Vector3<f64>)],
    params: &FitParams,
) -> Result<Vec<CoarseLevel>, RegisterError> {
    let sp = &params.solver;
    // Every coarse level is built from the fine level's used samples (with
    // their multiplicities), so its samples index the fine evaluations.
    let fine_samples: Vec<Sample> = sys.kept.iter().map(|&k| samples[k as usize]).collect();
    let mut out: Vec<CoarseLevel> = Vec::new();
    let mut cur_lat = lattice.clone();
    let mut damping_factor = 1.0;
    let mut halvings = [0u32; 3];
    loop {
        let finer_sys: &LevelSystem = out.last().map(|c| &c.sys).unwrap_or(sys);
        if 3 * finer_sys.active_nodes.len() <= sp.coarse_max_unknowns && !out.is_empty() {
            break;
        }
        let Some((clat, axes)) = coarsen(&cur_lat) else {
            break;
        };
        let csys = build_level_opts(
            &clat,
            &fine_samples,
            cons,
            params.smoothness,
            sp.coarse_max_samples_per_cell,
            &LevelOptions {
                sample_mult: Some(&sys.mult),
                total_mult: Some(sys.total_mult),
                bend_scale: Some(sys.bend_scale),
                symbolic: false,
            },
        )?;
        let mut csys = csys;
        halvings.iter_mut().zip(axes).for_each(|(h, a)| *h += a as u32);
        csys.bend_blocks = galerkin_bending(lattice, sys, &clat, &csys, halvings);
        // Prolongation from `clat` to `cur_lat` over active nodes.
        let fdims = cur_lat.dims();
        let cdims = clat.dims();
        let mut p_ptr = vec![0usize];
        let mut p_col = Vec::new();
        let mut p_w = Vec::new();
        for &nd in &finer_sys.active_nodes {
            let nd = nd as usize;
            let fc = [nd % fdims[0], (nd / fdims[0]) % fdims[1], nd / (fdims[0] * fdims[1])];
            let w: Vec<Vec<(usize, f64)>> = (0..3).map(|a| subdivision_1d(fc[a], cdims[a], axes[a])).collect();
            for &(k, wk) in &w[2] {
                for &(j, wj) in &w[1] {
                    for &(i, wi) in &w[0] {
                        let cn = i + cdims[0] * (j + cdims[1] * k);
                        let ca = csys.active_of[cn];
                        if ca != u32::MAX {
                            p_col.push(ca);
                            p_w.push(wi * wj * wk);
                        }
                    }
                }
            }
            p_ptr.push(p_col.len());
        }
        // Row sums of P^T P: 2 per halved axis (the lumped Galerkin image
        // of a multiple of the identity; right for the smooth modes the
        // coarse correction is for).
        damping_factor *= 2.0f64.powi(axes.iter().filter(|&&h| h).count() as i32);
        out.push(CoarseLevel { lattice: clat.clone(), sys: csys, p_ptr, p_col, p_w, damping_factor, bottom: false });
        cur_lat = clat;
    }
    if let Some(last) = out.last_mut() {
        last.bottom = true;
        symbolic_for(&last.lattice, &mut last.sys)?;
    }
    Ok(out)
}

/// One level's operator for one LM step.
pub(super) struct Op<'a> {
    sys: &'a LevelSystem,
    blocks: Cow<'a, [f64]>,
    mu: f64,
    /// Inverse diagonal blocks (row-major 3 x 3) of `H + mu I`.
    dinv: Vec<[f64; 9]>,
    /// Cholesky factor values (bottom level only).
    chol: Option<Vec<f64>>,
    /// Upper estimate of the largest eigenvalue of `D^-1 (H + mu I)`.
    lmax: f64,
}

impl Op<'_> {
    pub(super) fn new<'a>(sys: &'a LevelSystem, blocks: Cow<'a, [f64]>, mu: f64) -> Op<'a> {
        let dinv = (0..sys.active_nodes.len())
            .map(|a| {
                let p = 9 * sys.block_col_ptr[a];
                let b = &blocks[p..p + 9];
                let m = Matrix3::from_row_slice(b) + Matrix3::identity() * mu;
                let inv = m
                    .try_inverse()
                    .unwrap_or_else(|| Matrix3::from_diagonal(&m.diagonal().map(|x| 1.0 / x.max(1e-300))));
                let mut o = [0.0; 9];
                for r in 0..3 {
                    for c in 0..3 {
                        o[3 * r + c] = inv[(r, c)];
                    }
                }
                o
            })
            .collect();
        Op { sys, blocks, mu, dinv, chol: None, lmax: 1.0 }
    }

    /// Largest eigenvalue of `D^-1 A` by power iteration (in the `D` inner
    /// product, where `D^-1 A` is self-adjoint), from a fixed start.
    fn estimate_lmax(&self, iterations: usize) -> f64 {
        let n = self.n();
        let mut v: Vec<f64> = (0..n).map(|i| 1.0 + 0.5 * (((i * 7919) % 101) as f64 / 101.0 - 0.5)).collect();
        let mut av = vec![0.0; n];
        let mut lam = 1.0;
        for _ in 0..iterations {
            self.apply(&v, &mut av);
            let mut w = vec![0.0; n];
            self.jacobi(&av, 1.0, &mut w);
            // Rayleigh quotient (v^T A v) / (v^T D v) with D v = A v... use
            // the norm ratio in the Euclidean norm of w = D^-1 A v.
            let nv = dot(&v, &v).sqrt();
            let nw = dot(&w, &w).sqrt();
            if !(nw > 0.0 && nw.is_finite()) {
                break;
            }
            lam = nw / nv;
            for i in 0..n {
                v[i] = w[i] / nw;
            }
        }
        lam
    }

    /// Chebyshev smoothing of `A x = r` from `x = 0`: returns the correction
    /// (a fixed polynomial in `D^-1 A` applied to `D^-1 r`).
    fn chebyshev(&self, r: &[f64], sp: &SolverParams) -> Vec<f64> {
        let n = self.n();
        let hi = self.lmax;
        let lo = hi / sp.smoother_ratio;
        let theta = 0.5 * (hi + lo);
        let delta = 0.5 * (hi - lo);
        let mut x = vec![0.0; n];
        let mut d = vec![0.0; n];
        self.jacobi(r, 1.0 / theta, &mut d);
        let sigma = theta / delta;
        let mut rho_old = 1.0 / sigma;
        let mut ax = vec![0.0; n];
        let mut res = vec![0.0; n];
        let mut zr = vec![0.0; n];
        for _ in 1..sp.smoother_degree {
            for i in 0..n {
                x[i] += d[i];
            }
            self.apply(&x, &mut ax);
            for i in 0..n {
                res[i] = r[i] - ax[i];
            }
            let rho = 1.0 / (2.0 * sigma - rho_old);
            zr.iter_mut().for_each(|z| *z = 0.0);
            self.jacobi(&res, 1.0, &mut zr);
            for i in 0..n {
                d[i] = rho * rho_old * d[i] + 2.0 * rho / delta * zr[i];
            }
            rho_old = rho;
        }
        for i in 0..n {
            x[i] += d[i];
        }
        x
    }

    fn n(&self) -> usize {
        3 * self.sys.active_nodes.len()
    }

    /// `y = (H + mu I) x`, parallel over block rows, each row in fixed order.
    pub(super) fn apply(&self, x: &[f64], y: &mut [f64]) {
        let s = self.sys;
        let bl = &self.blocks;
        y.par_chunks_mut(3).enumerate().for_each(|(a, ya)| {
            let mut acc = [0.0; 3];
            for e in s.row_ptr[a]..s.row_ptr[a + 1] {
                let b = s.row_col[e] as usize;
                let v = &bl[9 * s.row_pos[e] as usize..9 * s.row_pos[e] as usize + 9];
                let xb = &x[3 * b..3 * b + 3];
                if s.row_transposed[e] {
                    for c2 in 0..3 {
                        acc[c2] += v[c2] * xb[0] + v[3 + c2] * xb[1] + v[6 + c2] * xb[2];
                    }
                } else {
                    for c1 in 0..3 {
                        acc[c1] += v[3 * c1] * xb[0] + v[3 * c1 + 1] * xb[1] + v[3 * c1 + 2] * xb[2];
                    }
                }
            }
            for c in 0..3 {
                ya[c] = acc[c] + self.mu * x[3 * a + c];
            }
        });
    }

    /// `x += omega D^-1 r`.
    fn jacobi(&self, r: &[f64], omega: f64, x: &mut [f64]) {
        for (a, di) in self.dinv.iter().enumerate() {
            let ra = &r[3 * a..3 * a + 3];
            for c in 0..3 {
                x[3 * a + c] += omega * (di[3 * c] * ra[0] + di[3 * c + 1] * ra[1] + di[3 * c + 2] * ra[2]);
            }
        }
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).fold(0.0, |s, (p, q)| s + p * q)
}

/// Symmetric V-cycle: returns an approximation of `(H_l + mu_l I)^-1 r`.
fn vcycle(ops: &[Op], coarse: &[CoarseLevel], l: usize, r: &[f64], sp: &SolverParams) -> Vec<f64> {
    let op = &ops[l];
    let n = op.n();
    if let Some(lv) = &op.chol {
        let mut x = r.to_vec();
        solve_factored(op.sys, lv, &mut x);
        return x;
    }
    let mut x = op.chebyshev(r, sp);
    let mut ax = vec![0.0; n];
    let mut res = vec![0.0; n];
    if l + 1 < ops.len() {
        op.apply(&x, &mut ax);
        for i in 0..n {
            res[i] = r[i] - ax[i];
        }
        let cl = &coarse[l];
        // Restriction P^T res (sequential scatter, fixed order).
        let nc = ops[l + 1].n();
        let mut rc = vec![0.0; nc];
        for a in 0..n / 3 {
            for e in cl.p_ptr[a]..cl.p_ptr[a + 1] {
                let ca = cl.p_col[e] as usize;
                let w = cl.p_w[e];
                for c in 0..3 {
                    rc[3 * ca + c] += w * res[3 * a + c];
                }
            }
        }
        let xc = vcycle(ops, coarse, l + 1, &rc, sp);
        for a in 0..n / 3 {
            let mut acc = [0.0; 3];
            for e in cl.p_ptr[a]..cl.p_ptr[a + 1] {
                let ca = cl.p_col[e] as usize;
                let w = cl.p_w[e];
                for c in 0..3 {
                    acc[c] += w * xc[3 * ca + c];
                }
            }
            for c in 0..3 {
                x[3 * a + c] += acc[c];
            }
        }
    }
    op.apply(&x, &mut ax);
    for i in 0..n {
        res[i] = r[i] - ax[i];
    }
    let corr = op.chebyshev(&res, sp);
    for i in 0..n {
        x[i] += corr[i];
    }
    x
}

/// The hard constraints on the active unknowns: rows of `A` (64 entries
/// each) and the Cholesky factor of `A A^T`.
struct ConstraintRows {
    idx: Vec<[u32; 64]>,
    w: Vec<[f64; 64]>,
    aat: Option<nalgebra::Cholesky<f64, nalgebra::Dyn>>,
    /// `W A^T` (column-major, `n x m`) with `W = P H_c^-1 P^T` the coarse
    /// approximate inverse, and the Cholesky factor of `A W A^T`.
    wa: Vec<f64>,
    s: Option<nalgebra::Cholesky<f64, nalgebra::Dyn>>,
}

impl ConstraintRows {
    fn new(sys: &LevelSystem, n: usize) -> Result<Self, RegisterError> {
        let mut idx = Vec::new();
        let mut w = Vec::new();
        for pw in &sys.cons_weights {
            for c in 0..3 {
                let ii: [u32; 64] = std::array::from_fn(|l| 3 * sys.active_of[pw.nodes[l] as usize] + c as u32);
                idx.push(ii);
                w.push(pw.w);
            }
        }
        let m = idx.len();
        if m == 0 {
            return Ok(Self { idx, w, aat: None, wa: Vec::new(), s: None });
        }
        let mut dense = vec![0.0; n];
        let mut aat = DMatrix::<f64>::zeros(m, m);
        for i in 0..m {
            for l in 0..64 {
                dense[idx[i][l] as usize] += w[i][l];
            }
            for k in 0..=i {
                let mut s = 0.0;
                for l in 0..64 {
                    s += w[k][l] * dense[idx[k][l] as usize];
                }
                aat[(i, k)] = s;
                aat[(k, i)] = s;
            }
            for l in 0..64 {
                dense[idx[i][l] as usize] = 0.0;
            }
        }
        let chol = aat.cholesky().ok_or_else(|| {
            RegisterError::DegenerateConstraints(
                "the constraint system is singular (duplicate or conflicting feature points?)".into(),
            )
        })?;
        Ok(Self { idx, w, aat: Some(chol), wa: Vec::new(), s: None })
    }

    /// Sets up the `W`-projection from the hierarchy (one coarse solve per
    /// constraint row). Falls back to the Euclidean projection when `A W
    /// A^T` is not positive definite.
    fn setup_coarse(&mut self, ops: &[Op], coarse: &[CoarseLevel], n: usize) {
        let m = self.idx.len();
        if m == 0 || coarse.is_empty() || ops.last().is_none_or(|o| o.chol.is_none()) {
            return;
        }
        // Restrict every column of A^T to the bottom, solve all of them at
        // once, prolong back.
        let bottom = ops.len() - 1;
        let mut cols: Vec<Vec<f64>> = (0..m)
            .map(|i| {
                let mut v = vec![0.0; n];
                for l in 0..64 {
                    v[self.idx[i][l] as usize] += self.w[i][l];
                }
                for (k, cl) in coarse.iter().enumerate() {
                    v = cl.restrict(&v, ops[k + 1].n());
                }
                v
            })
            .collect();
        let nb = ops[bottom].n();
        let mut block = Vec::with_capacity(nb * m);
        for c in &cols {
            block.extend_from_slice(c);
        }
        if let Some(lv) = &ops[bottom].chol {
            solve_factored_multi(ops[bottom].sys, lv, &mut block, m);
        }
        for (i, c) in cols.iter_mut().enumerate() {
            c.copy_from_slice(&block[i * nb..(i + 1) * nb]);
        }
        let mut wa = vec![0.0; n * m];
        for (i, c) in cols.into_iter().enumerate() {
            let mut x = c;
            for k in (0..coarse.len()).rev() {
                x = coarse[k].prolong(&x, ops[k].n());
            }
            wa[i * n..(i + 1) * n].copy_from_slice(&x);
        }
        let mut smat = DMatrix::<f64>::zeros(m, m);
        for k in 0..m {
            let a_col = self.a_mul(&wa[k * n..(k + 1) * n]);
            for i in 0..m {
                smat[(i, k)] = a_col[i];
            }
        }
        let smat = (&smat + smat.transpose()) * 0.5;
        if let Some(ch) = smat.cholesky() {
            self.wa = wa;
            self.s = Some(ch);
        }
    }

    /// `W A^T y` added to `v` with factor `f`.
    fn wa_mul_add(&self, y: &DVector<f64>, f: f64, v: &mut [f64]) {
        let n = v.len();
        for (i, &yi) in y.iter().enumerate() {
            let col = &self.wa[i * n..(i + 1) * n];
            let fy = f * yi;
            for j in 0..n {
                v[j] += fy * col[j];
            }
        }
    }

    /// `(W A^T)^T v` = `A W v`.
    fn wa_t_mul(&self, v: &[f64]) -> DVector<f64> {
        let n = v.len();
        DVector::from_iterator(self.idx.len(), (0..self.idx.len()).map(|i| dot(&self.wa[i * n..(i + 1) * n], v)))
    }

    /// Applies the projected preconditioner `Pi_W M Pi_W^T r`, with `Pi_W
    /// = I - W A^T S^-1 A` (or the Euclidean projection around `M`).
    fn precondition(&self, ops: &[Op], coarse: &[CoarseLevel], r: &[f64], sp: &SolverParams) -> Vec<f64> {
        match &self.s {
            Some(s) => {
                let mut rr = r.to_vec();
                let y = s.solve(&self.wa_t_mul(r));
                self.at_mul_add(&y, -1.0, &mut rr);
                let mut z = vcycle(ops, coarse, 0, &rr, sp);
                let y2 = s.solve(&self.a_mul(&z));
                self.wa_mul_add(&y2, -1.0, &mut z);
                z
            }
            None => {
                let mut rr = r.to_vec();
                self.project(&mut rr);
                let mut z = vcycle(ops, coarse, 0, &rr, sp);
                self.project(&mut z);
                z
            }
        }
    }

    fn a_mul(&self, v: &[f64]) -> DVector<f64> {
        DVector::from_iterator(
            self.idx.len(),
            self.idx.iter().zip(&self.w).map(|(ii, ww)| {
                let mut s = 0.0;
                for l in 0..64 {
                    s += ww[l] * v[ii[l] as usize];
                }
                s
            }),
        )
    }

    /// `v += f * A^T y`.
    fn at_mul_add(&self, y: &DVector<f64>, f: f64, v: &mut [f64]) {
        for (i, (ii, ww)) in self.idx.iter().zip(&self.w).enumerate() {
            let yi = f * y[i];
            for l in 0..64 {
                v[ii[l] as usize] += ww[l] * yi;
            }
        }
    }

    /// Projection onto the null space of `A`.
    fn project(&self, v: &mut [f64]) {
        if let Some(ch) = &self.aat {
            let y = ch.solve(&self.a_mul(v));
            self.at_mul_add(&y, -1.0, v);
        }
    }
}

/// Outcome of one iterative step solve.
pub(super) struct PcgStep {
    pub step: Vec<f64>,
    pub iterations: usize,
}

/// Solves the damped, equality-constrained step iteratively. `blocks` and
/// `g` are the fine level's assembled normal equations (temporal term
/// included), `mu` its damping, `diag_extra` the multiple of the identity
/// already in `blocks` (the temporal prior), `cres` the constraint residual `b - A d`,
/// `evals` the fine evaluations (for the coarse operators), `warm` the
/// previous step.
#[allow(clippy::too_many_arguments)]
pub(super) fn pcg_step(
    sys: &LevelSystem,
    coarse: &[CoarseLevel],
    blocks: &[f64],
    g: &[f64],
    mu: f64,
    cres: &[f64],
    evals: &[Eval],
    diag_extra: f64,
    warm: Option<&[f64]>,
    lmax_cache: &mut Vec<f64>,
    params: &FitParams,
) -> Result<PcgStep, RegisterError> {
    let sp = &params.solver;
    let n = 3 * sys.active_nodes.len();
    // Operators of the hierarchy.
    let mut ops: Vec<Op> = Vec::with_capacity(coarse.len() + 1);
    ops.push(Op::new(sys, Cow::Borrowed(blocks), mu));
    for cl in coarse {
        let ev: Vec<Eval> = cl.sys.kept.iter().map(|&k| evals[k as usize]).collect();
        let zero = vec![0.0; cl.lattice.num_params()];
        let (cb, _) = assemble(&cl.sys, &cl.lattice, &ev, &zero, params);
        let mut op = Op::new(&cl.sys, Cow::Owned(cb), (mu + diag_extra) * cl.damping_factor);
        if cl.bottom {
            op.chol = Some(factorize(&cl.sys, &op.blocks, op.mu)?);
        }
        ops.push(op);
    }
    // Spectral bounds for the smoothers, estimated on the first step of a
    // lattice level and reused (the operator changes little between steps).
    if lmax_cache.len() != ops.len() {
        *lmax_cache =
            ops.iter().map(|op| if op.chol.is_some() { 1.0 } else { LMAX_SAFETY * op.estimate_lmax(15) }).collect();
    }
    for (op, &l) in ops.iter_mut().zip(lmax_cache.iter()) {
        op.lmax = l;
    }
    let mut cons = ConstraintRows::new(sys, n)?;
    cons.setup_coarse(&ops, coarse, n);
    // Particular solution onto the constraints: `W A^T S^-1 c` (smooth),
    // or the minimum-norm `A^T (A A^T)^-1 c`.
    let mut x = vec![0.0; n];
    if cres.iter().any(|&c| c != 0.0) {
        let c = DVector::from_column_slice(cres);
        if let Some(s) = &cons.s {
            cons.wa_mul_add(&s.solve(&c), 1.0, &mut x);
        } else if let Some(ch) = &cons.aat {
            cons.at_mul_add(&ch.solve(&c), 1.0, &mut x);
        }
    }
    let fine = &ops[0];
    let mut q = vec![0.0; n];
    fine.apply(&x, &mut q);
    let mut r: Vec<f64> = (0..n).map(|i| -g[i] - q[i]).collect();
    cons.project(&mut r);
    let r0 = dot(&r, &r).sqrt();
    if r0 == 0.0 || !r0.is_finite() {
        return Ok(PcgStep { step: x, iterations: 0 });
    }
    let mut iterations = 0;
    // Convergence in the preconditioned residual norm sqrt(r^T M r), an
    // estimate of the energy norm of the error, relative to its value at
    // the start (before the warm start).
    let mut z = cons.precondition(&ops, coarse, &r, sp);
    let z0 = dot(&r, &z);
    if let (Some(w), true) = (warm, sp.warm_start) {
        if w.len() == n {
            let mut p = w.to_vec();
            cons.project(&mut p);
            fine.apply(&p, &mut q);
            let pq = dot(&p, &q);
            if pq > 0.0 {
                let s = dot(&p, &r) / pq;
                for i in 0..n {
                    x[i] += s * p[i];
                    r[i] -= s * q[i];
                }
                cons.project(&mut r);
                z = cons.precondition(&ops, coarse, &r, sp);
            }
        }
    }
    let mut rz = dot(&r, &z);
    let tol2 = sp.cg_rel_tol * sp.cg_rel_tol * z0.max(0.0);
    let mut p = z.clone();
    while iterations < sp.cg_max_iterations && rz > tol2 {
        fine.apply(&p, &mut q);
        let pq = dot(&p, &q);
        if !(pq > 0.0 && rz.is_finite()) {
            break;
        }
        let alpha = rz / pq;
        for i in 0..n {
            x[i] += alpha * p[i];
            r[i] -= alpha * q[i];
        }
        cons.project(&mut r);
        iterations += 1;
        z = cons.precondition(&ops, coarse, &r, sp);
        let rz_new = dot(&r, &z);
        let beta = rz_new / rz;
        rz = rz_new;
        for i in 0..n {
            p[i] = z[i] + beta * p[i];
        }
    }
    Ok(PcgStep { step: x, iterations })
}

impl CoarseLevel {
    /// Restriction `P^T r` of the next finer level's vector (sequential,
    /// fixed order).
    fn restrict(&self, r: &[f64], n_coarse: usize) -> Vec<f64> {
        let mut rc = vec![0.0; n_coarse];
        for a in 0..r.len() / 3 {
            for e in self.p_ptr[a]..self.p_ptr[a + 1] {
                let ca = self.p_col[e] as usize;
                let w = self.p_w[e];
                for c in 0..3 {
                    rc[3 * ca + c] += w * r[3 * a + c];
                }
            }
        }
        rc
    }

    /// Prolongation `P x_c` onto the next finer level's active unknowns.
    pub(super) fn prolong(&self, xc: &[f64], n_fine: usize) -> Vec<f64> {
        let mut x = vec![0.0; n_fine];
        for a in 0..n_fine / 3 {
            for e in self.p_ptr[a]..self.p_ptr[a + 1] {
                let ca = self.p_col[e] as usize;
                for c in 0..3 {
                    x[3 * a + c] += self.p_w[e] * xc[3 * ca + c];
                }
            }
        }
        x
    }

    /// Unknowns of this level.
    pub(super) fn unknowns(&self) -> usize {
        3 * self.sys.active_nodes.len()
    }

    /// Stored entries of its Cholesky factor (0 unless it is the bottom).
    pub(super) fn factor_len(&self) -> usize {
        self.sys.symbolic.as_ref().map_or(0, |s| s.len_val())
    }
}
