//! The per-subject generalised RBF mapping of eq. 2, `y = B^s psi(x)`, from the unified
//! embedding `R^e` to the subject's motion `R^d`, with thin-plate basis functions.
//!
//! Layout: `psi(x) = [phi(|x - c_1|) .. phi(|x - c_N|), 1, x_1 .. x_e]` (length
//! `N + e + 1`; the paper's `N` basis functions plus the linear polynomial tail of
//! the TPS), so `B^s` is `d x (N + e + 1)`. The fit is the regularised TPS regression of
//! [`super::tps`] with the subject's frames as data points; its solve operator is
//! computed once per subject and applied to all `d` outputs in one matrix product.

use super::error::{param, LearnError, Result};
use super::linalg::par_matmul;
use super::tps::{design, solve_operator, TpsParams};
use faer::{Mat, MatRef};

/// Parameters of the GRBF fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GrbfParams {
    /// Number of centres `N` along the mean manifold (default 30).
    pub centres: usize,
    /// Bending regulariser `lambda` (default 1e-6: numerically stabilising, far below
    /// anything that would visibly smooth the motion for unit-radius embeddings).
    pub lambda: f64,
    /// Relative SVD cutoff of the solve (default 1e-12).
    pub rcond: f64,
}

impl Default for GrbfParams {
    fn default() -> Self {
        GrbfParams { centres: 30, lambda: 1e-6, rcond: 1e-12 }
    }
}

/// One subject's data for [`fit_grbf`].
#[derive(Debug, Clone, Copy)]
pub struct SubjectData<'a> {
    /// Unified embedding coordinates of its frames, `T x e`.
    pub coords: MatRef<'a, f64>,
    /// Its motion, row-major `T x d` (e.g. normalised displacements).
    pub motion: &'a [f64],
}

/// Fits `B^s` (`d x (N + e + 1)`) for every subject, with centres (row-major `N x e`)
/// shared by all subjects. The subjects' solve operators are computed in parallel and
/// each `B^s = Y^T S^T` is one product split over fixed row blocks of the output, all
/// on the caller's rayon pool; every output entry comes from one sequential product, so
/// the result does not depend on the number of threads.
pub fn fit_grbf(
    centres: &[f64],
    dim: usize,
    subjects: &[SubjectData<'_>],
    dims: usize,
    p: &GrbfParams,
) -> Result<Vec<Mat<f64>>> {
    use rayon::prelude::*;
    if dims == 0 {
        return Err(param("the motion has zero dimensions"));
    }
    let tp = TpsParams { lambda: p.lambda, rcond: p.rcond };
    for (s, sub) in subjects.iter().enumerate() {
        let t = sub.coords.nrows();
        if sub.coords.ncols() != dim {
            return Err(LearnError::Shape {
                what: format!("subject {s}'s embedding dimension"),
                expected: dim,
                got: sub.coords.ncols(),
            });
        }
        if sub.motion.len() != t * dims {
            return Err(LearnError::Shape {
                what: format!("subject {s}'s motion (frames x dims)"),
                expected: t * dims,
                got: sub.motion.len(),
            });
        }
    }
    let ops: Vec<Mat<f64>> = subjects
        .par_iter()
        .map(|sub| solve_operator(centres, &super::linalg::to_row_major(sub.coords), dim, &tp))
        .collect::<Result<_>>()?;
    let mut out = Vec::with_capacity(subjects.len());
    for (s, (sub, op)) in subjects.iter().zip(&ops).enumerate() {
        let t = sub.coords.nrows();
        // The motion is row-major T x d, so its transpose is a column-major d x T view.
        let yt = MatRef::from_row_major_slice(sub.motion, t, dims).transpose();
        let b = par_matmul_rows(yt, op.transpose());
        // A non-finite motion value makes its whole output row non-finite (0 * inf and
        // 0 * NaN are NaN), so checking B (N + e + 1 values per dimension instead of T)
        // finds every bad input; the input is then scanned only to name the problem.
        if !b.col_iter().all(|c| c.iter().all(|v| v.is_finite())) {
            super::error::check_finite(&format!("subject {s}'s motion"), sub.motion)?;
            return Err(super::error::numerical(format!("subject {s}'s GRBF coefficients overflowed")));
        }
        out.push(b);
    }
    Ok(out)
}

/// `lhs * rhs` for a tall `lhs`, with the rows of the output split into fixed blocks of
/// `ROWS`, each block one sequential faer product on the caller's rayon pool.
fn par_matmul_rows(lhs: MatRef<'_, f64>, rhs: MatRef<'_, f64>) -> Mat<f64> {
    use rayon::prelude::*;
    const ROWS: usize = 2048;
    let (m, n) = (lhs.nrows(), rhs.ncols());
    let pieces: Vec<Mat<f64>> = (0..m.div_ceil(ROWS))
        .into_par_iter()
        .map(|c| {
            let r0 = c * ROWS;
            super::linalg::matmul(lhs.subrows(r0, ROWS.min(m - r0)), rhs, faer::Par::Seq)
        })
        .collect();
    let mut out = Mat::<f64>::zeros(m, n);
    for (c, piece) in pieces.iter().enumerate() {
        out.as_mut().subrows_mut(c * ROWS, piece.nrows()).copy_from(piece.as_ref());
    }
    out
}

/// Evaluates `y_t = B psi(x_t)` for `B` (`d x (N + e + 1)`) at `points` (`T x e`);
/// returns `T x d`.
pub fn reconstruct(b: MatRef<'_, f64>, centres: &[f64], dim: usize, points: MatRef<'_, f64>) -> Result<Mat<f64>> {
    let n = centres.len() / dim.max(1);
    if points.ncols() != dim || b.ncols() != n + dim + 1 {
        return Err(param(format!(
            "B must be d x {} and the points T x {dim}; got B with {} columns and points with {}",
            n + dim + 1,
            b.ncols(),
            points.ncols()
        )));
    }
    let pts = super::linalg::to_row_major(points);
    let psi = design(centres, dim, &pts);
    Ok(par_matmul(psi.as_ref(), b.transpose()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::Par;

    fn line_points(t: usize) -> Mat<f64> {
        Mat::from_fn(t, 2, |i, a| {
            let s = i as f64 / (t - 1) as f64;
            if a == 0 {
                s
            } else {
                0.4 * (2.0 * s).sin()
            }
        })
    }

    #[test]
    fn interpolates_at_centres_and_reproduces_linear_functions() {
        let t = 20;
        let x = line_points(t);
        let centres = super::super::linalg::to_row_major(x.as_ref());
        let dims = 7;
        let motion: Vec<f64> = (0..t * dims).map(|k| ((k / dims) as f64 * 0.3 + (k % dims) as f64).cos()).collect();
        let p = GrbfParams { centres: t, lambda: 0.0, ..GrbfParams::default() };
        let b = fit_grbf(&centres, 2, &[SubjectData { coords: x.as_ref(), motion: &motion }], dims, &p).unwrap();
        assert_eq!(b[0].shape(), (dims, t + 3));
        let y = reconstruct(b[0].as_ref(), &centres, 2, x.as_ref()).unwrap();
        for i in 0..t {
            for j in 0..dims {
                assert!((y[(i, j)] - motion[i * dims + j]).abs() < 1e-8);
            }
        }
        // A linear function of the coordinates, fitted with fewer centres and lambda > 0,
        // is reproduced exactly everywhere.
        let fewer: Vec<f64> = super::super::linalg::to_row_major(line_points(6).as_ref());
        let lin: Vec<f64> = (0..t).flat_map(|i| [2.0 * x[(i, 0)] - x[(i, 1)] + 0.5, -x[(i, 0)]]).collect();
        let p2 = GrbfParams { lambda: 0.1, ..p };
        let b2 = fit_grbf(&fewer, 2, &[SubjectData { coords: x.as_ref(), motion: &lin }], 2, &p2).unwrap();
        let q = Mat::from_fn(5, 2, |i, a| 0.13 * i as f64 - 0.2 * a as f64);
        let z = reconstruct(b2[0].as_ref(), &fewer, 2, q.as_ref()).unwrap();
        for i in 0..5 {
            assert!((z[(i, 0)] - (2.0 * q[(i, 0)] - q[(i, 1)] + 0.5)).abs() < 1e-9);
            assert!((z[(i, 1)] + q[(i, 0)]).abs() < 1e-9);
        }
        let _ = Par::Seq;
    }

    #[test]
    fn reproduces_smooth_training_sequence() {
        // Least-squares fits with fewer centres than frames: the training error is the
        // O(h^2) approximation error of the basis and falls as centres are added.
        let t = 80;
        let x = line_points(t);
        let dims = 30;
        let motion: Vec<f64> = (0..t * dims)
            .map(|k| {
                let s = (k / dims) as f64 / (t - 1) as f64;
                ((k % dims) as f64 * 0.2 + 3.0 * s).sin() * s
            })
            .collect();
        let mut errs = Vec::new();
        for n in [10, 20, 40] {
            let centres = super::super::linalg::to_row_major(line_points(n).as_ref());
            let b = fit_grbf(
                &centres,
                2,
                &[SubjectData { coords: x.as_ref(), motion: &motion }],
                dims,
                &GrbfParams::default(),
            )
            .unwrap();
            let y = reconstruct(b[0].as_ref(), &centres, 2, x.as_ref()).unwrap();
            let mut worst = 0.0f64;
            for i in 0..t {
                for j in 0..dims {
                    worst = worst.max((y[(i, j)] - motion[i * dims + j]).abs());
                }
            }
            errs.push(worst);
        }
        assert!(errs[0] < 2e-2 && errs[1] < 4e-3 && errs[2] < 1e-3, "{errs:?}");
        assert!(errs[1] < 0.5 * errs[0] && errs[2] < 0.5 * errs[1], "{errs:?}");
    }

    #[test]
    fn fit_is_identical_across_thread_counts() {
        let t = 40;
        let x = line_points(t);
        let centres = super::super::linalg::to_row_major(line_points(12).as_ref());
        let dims = 2500; // more than one column chunk
        let motion: Vec<f64> = (0..t * dims).map(|k| ((k % 97) as f64 * 0.1).sin()).collect();
        let run = |n| {
            rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap().install(|| {
                fit_grbf(
                    &centres,
                    2,
                    &[SubjectData { coords: x.as_ref(), motion: &motion }],
                    dims,
                    &GrbfParams::default(),
                )
                .unwrap()
            })
        };
        let (a, b) = (run(1), run(2));
        for j in 0..a[0].ncols() {
            for i in 0..dims {
                assert_eq!(a[0][(i, j)].to_bits(), b[0][(i, j)].to_bits());
            }
        }
    }
}

#[cfg(test)]
mod bad_input_tests {
    use super::*;

    #[test]
    fn non_finite_motion_is_reported_for_its_subject() {
        let t = 20;
        let x = Mat::<f64>::from_fn(t, 2, |i, a| if a == 0 { i as f64 / (t - 1) as f64 } else { 0.0 });
        let centres = super::super::linalg::to_row_major(x.subrows(0, 5).as_ref());
        let dims = 3000;
        let good: Vec<f64> = (0..t * dims).map(|k| (k as f64 * 0.01).sin()).collect();
        for bad_value in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let mut bad = good.clone();
            bad[7 * dims + 2500] = bad_value;
            let subs =
                [SubjectData { coords: x.as_ref(), motion: &good }, SubjectData { coords: x.as_ref(), motion: &bad }];
            let err = fit_grbf(&centres, 2, &subs, dims, &GrbfParams::default()).unwrap_err();
            assert!(matches!(&err, LearnError::NonFinite { what } if what.contains("subject 1")), "{err}");
        }
    }
}
