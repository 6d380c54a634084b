//! Orthogonal Procrustes alignment (rotation and reflection, no scale).

use super::error::{param, Result};
use super::linalg::{matmul, thin_svd};
use faer::{Mat, MatRef, Par};

/// The orthogonal matrix `Q` (e x e, reflections allowed) minimising `|a Q - b|_F`,
/// from the SVD `a^T b = U S V^T`, `Q = U V^T`. `a` and `b` are `n x e`.
pub fn orthogonal_procrustes(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Result<Mat<f64>> {
    if a.shape() != b.shape() {
        return Err(param(format!("Procrustes needs equal shapes, got {:?} and {:?}", a.shape(), b.shape())));
    }
    let atb = matmul(a.transpose(), b, Par::Seq);
    let (u, _, v) = thin_svd(atb.as_ref(), Par::Seq)?;
    Ok(matmul(u.as_ref(), v.transpose(), Par::Seq))
}

/// `|a Q - b|_F / |b|_F` for the optimal orthogonal `Q`: the residual after allowing
/// sign flips and rotations (not scale or translation) relative to the size of `b`.
pub fn procrustes_residual(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Result<f64> {
    let q = orthogonal_procrustes(a, b)?;
    let aq = matmul(a, q.as_ref(), Par::Seq);
    let mut num = 0.0;
    let mut den = 0.0;
    for j in 0..b.ncols() {
        for i in 0..b.nrows() {
            num += (aq[(i, j)] - b[(i, j)]).powi(2);
            den += b[(i, j)].powi(2);
        }
    }
    if den == 0.0 {
        return Err(param("Procrustes reference is all zeros"));
    }
    Ok((num / den).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_rotation_with_reflection() {
        let a = Mat::<f64>::from_fn(20, 3, |i, j| {
            ((i * 7 + j * 3) as f64 * 0.31).sin() + ((i * j) as f64 * 0.17).cos() * (j as f64)
        });
        let (c, s) = (0.3f64.cos(), 0.3f64.sin());
        // Rotation about z followed by a reflection of x.
        let q = faer::mat![[-c, -s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]];
        let b = matmul(a.as_ref(), q.as_ref(), Par::Seq);
        let qq = orthogonal_procrustes(a.as_ref(), b.as_ref()).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                assert!((qq[(i, j)] - q[(i, j)]).abs() < 1e-12);
            }
        }
        assert!(procrustes_residual(a.as_ref(), b.as_ref()).unwrap() < 1e-12);
    }
}
