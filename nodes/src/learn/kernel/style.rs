//! Style decomposition (eq. 3-4): the mapping coefficients `B^1 .. B^K` (each
//! `d x n`, `n = N + e + 1`) are flattened column-major into the columns of the
//! `(d n) x K` matrix `B`, and `B = U S V^T` (thin SVD). With `J <= K` components:
//!
//! * the style vector of subject `s` is row `s` of `V[:, :J]` (unit-norm columns, as in
//!   the paper: "the style vectors b^s are the rows of V"), so the singular values live
//!   in the tensor;
//! * the tensor `A` (`d x n x J`) is `U[:, :J] S[:J]`, slice `j` being column `j`
//!   reshaped column-major to `d x n`;
//! * any style `b` (length J) gives `B(b) = A x_3 b = sum_j b_j A_j`, so
//!   `y = A x_3 b x_2 psi(x)` = `B(b) psi(x)`; a new style `a b1 + (1 - a) b2` gives
//!   `a B(b1) + (1 - a) B(b2)`.
//!
//! Signs: each singular pair is flipped so that the largest-magnitude entry of the `V`
//! column is positive.

use super::error::{param, LearnError, Result};
use super::linalg::thin_svd;
use faer::{Mat, MatRef, Par};

/// Result of [`style_svd`].
#[derive(Debug, Clone)]
pub struct StyleModel {
    /// Rows `d` of each mapping.
    pub rows: usize,
    /// Columns `n = N + e + 1` of each mapping.
    pub cols: usize,
    /// The tensor `A` flattened: `(d n) x J`, column `j` = vec(A_j) (column-major).
    pub tensor: Mat<f64>,
    /// All `K` singular values of the stacked matrix (nonincreasing).
    pub singular_values: Vec<f64>,
    /// Style vectors, `K x J` (row `s` = `b^s`).
    pub styles: Mat<f64>,
    /// Per subject, `|B^s - B(b^s)|_F / |B^s|_F` with the kept `J` components.
    pub relative_errors: Vec<f64>,
    /// Overall `sqrt(sum_{j >= J} s_j^2 / sum_j s_j^2)`.
    pub overall_error: f64,
}

/// Decomposes the mappings with `components = J` (`1 <= J <= K`).
pub fn style_svd(mappings: &[MatRef<'_, f64>], components: usize) -> Result<StyleModel> {
    let k = mappings.len();
    if k == 0 {
        return Err(param("style SVD needs at least one subject"));
    }
    if components == 0 || components > k {
        return Err(param(format!("the number of style components must be in 1..={k}, got {components}")));
    }
    let (d, n) = mappings[0].shape();
    for (s, m) in mappings.iter().enumerate() {
        if m.shape() != (d, n) {
            return Err(LearnError::Shape {
                what: format!("mapping B^{s} (all must be {d} x {n})"),
                expected: d * n,
                got: m.nrows() * m.ncols(),
            });
        }
        super::error::check_mat_finite(&format!("mapping B^{s}"), *m)?;
    }
    let len = d * n;
    let mut big = Mat::<f64>::zeros(len, k);
    for (s, m) in mappings.iter().enumerate() {
        for c in 0..n {
            for r in 0..d {
                big[(c * d + r, s)] = m[(r, c)];
            }
        }
    }
    let (mut u, sv, mut v) = thin_svd(big.as_ref(), Par::Seq)?;
    for j in 0..sv.len() {
        let mut best = 0;
        for i in 0..k {
            if v[(i, j)].abs() > v[(best, j)].abs() {
                best = i;
            }
        }
        if v[(best, j)] < 0.0 {
            for i in 0..k {
                v[(i, j)] = -v[(i, j)];
            }
            for i in 0..len {
                u[(i, j)] = -u[(i, j)];
            }
        }
    }
    let jn = components;
    let tensor = Mat::from_fn(len, jn, |i, j| u[(i, j)] * sv[j]);
    let styles = Mat::from_fn(k, jn, |i, j| v[(i, j)]);
    let mut model = StyleModel {
        rows: d,
        cols: n,
        tensor,
        singular_values: sv.clone(),
        styles,
        relative_errors: Vec::new(),
        overall_error: 0.0,
    };
    let total: f64 = sv.iter().map(|s| s * s).sum();
    let rest: f64 = sv.iter().skip(jn).map(|s| s * s).sum();
    model.overall_error = if total > 0.0 { (rest / total).sqrt() } else { 0.0 };
    for (s, m) in mappings.iter().enumerate() {
        let b: Vec<f64> = (0..jn).map(|j| model.styles[(s, j)]).collect();
        let r = model.mapping(&b)?;
        let mut num = 0.0;
        let mut den = 0.0;
        for c in 0..n {
            for i in 0..d {
                num += (r[(i, c)] - m[(i, c)]).powi(2);
                den += m[(i, c)].powi(2);
            }
        }
        model.relative_errors.push(if den > 0.0 { (num / den).sqrt() } else { num.sqrt() });
    }
    Ok(model)
}

impl StyleModel {
    /// Number of kept components `J`.
    pub fn components(&self) -> usize {
        self.tensor.ncols()
    }

    /// The style vector of subject `s`.
    pub fn style(&self, s: usize) -> Vec<f64> {
        (0..self.components()).map(|j| self.styles[(s, j)]).collect()
    }

    /// `B(b) = A x_3 b`, a `d x n` mapping, for any style vector `b` of length `J`.
    pub fn mapping(&self, b: &[f64]) -> Result<Mat<f64>> {
        style_mapping(self.tensor.as_ref(), self.rows, self.cols, b)
    }

    /// The style `alpha b1 + (1 - alpha) b2` (eq. 5).
    pub fn blend(b1: &[f64], b2: &[f64], alpha: f64) -> Vec<f64> {
        b1.iter().zip(b2).map(|(x, y)| alpha * x + (1.0 - alpha) * y).collect()
    }
}

/// `B(b) = A x_3 b = sum_j b_j A_j` for a tensor stored as in [`StyleModel::tensor`]
/// (`(d n) x J`, column `j` = vec(A_j) column-major), returned as `d x n`.
pub fn style_mapping(tensor: MatRef<'_, f64>, rows: usize, cols: usize, b: &[f64]) -> Result<Mat<f64>> {
    if tensor.nrows() != rows * cols {
        return Err(LearnError::Shape {
            what: "style tensor rows (d x n)".into(),
            expected: rows * cols,
            got: tensor.nrows(),
        });
    }
    if b.len() != tensor.ncols() {
        return Err(LearnError::Shape { what: "style vector".into(), expected: tensor.ncols(), got: b.len() });
    }
    if !b.iter().all(|v| v.is_finite()) {
        return Err(LearnError::NonFinite { what: "style vector".into() });
    }
    let mut out = Mat::<f64>::zeros(rows, cols);
    for c in 0..cols {
        for r in 0..rows {
            let i = c * rows + r;
            let mut s = 0.0;
            for (j, bj) in b.iter().enumerate() {
                s += tensor[(i, j)] * bj;
            }
            out[(r, c)] = s;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mappings() -> Vec<Mat<f64>> {
        (0..4)
            .map(|s| {
                Mat::from_fn(50, 9, |i, j| {
                    ((i * 3 + j) as f64 * 0.1 + s as f64).sin() * (1.0 + s as f64) + (j * s) as f64 * 0.01
                })
            })
            .collect()
    }

    #[test]
    fn full_rank_reconstructs_exactly() {
        let ms = mappings();
        let refs: Vec<MatRef<'_, f64>> = ms.iter().map(|m| m.as_ref()).collect();
        let m = style_svd(&refs, 4).unwrap();
        for e in &m.relative_errors {
            assert!(*e < 1e-9);
        }
        assert!(m.overall_error < 1e-12);
        // Style vectors are orthonormal columns.
        for a in 0..4 {
            for b in 0..4 {
                let d: f64 = (0..4).map(|s| m.styles[(s, a)] * m.styles[(s, b)]).sum();
                assert!((d - if a == b { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn truncation_error_matches_singular_values_and_blend_is_linear() {
        let ms = mappings();
        let refs: Vec<MatRef<'_, f64>> = ms.iter().map(|m| m.as_ref()).collect();
        let m = style_svd(&refs, 2).unwrap();
        let total: f64 = ms
            .iter()
            .map(|b| b.col_iter().flat_map(|c| c.iter().map(|v| v * v).collect::<Vec<_>>()).sum::<f64>())
            .sum();
        let resid: f64 = ms
            .iter()
            .zip(&m.relative_errors)
            .map(|(b, e)| e * e * b.col_iter().flat_map(|c| c.iter().map(|v| v * v).collect::<Vec<_>>()).sum::<f64>())
            .sum();
        assert!(((resid / total).sqrt() - m.overall_error).abs() < 1e-10);
        let (b1, b2) = (m.style(0), m.style(1));
        let mix = StyleModel::blend(&b1, &b2, 0.3);
        let bm = m.mapping(&mix).unwrap();
        let (m1, m2) = (m.mapping(&b1).unwrap(), m.mapping(&b2).unwrap());
        for c in 0..9 {
            for r in 0..50 {
                assert!((bm[(r, c)] - (0.3 * m1[(r, c)] + 0.7 * m2[(r, c)])).abs() < 1e-12);
            }
        }
        assert!(style_svd(&refs, 5).is_err());
    }
}
