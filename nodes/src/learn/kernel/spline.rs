//! Natural cubic interpolating splines of a curve in R^e (one spline per coordinate,
//! shared knots). "Natural" means zero second derivative at both ends; it is chosen over
//! not-a-knot because the ends of an expression (neutral start and end) should not be
//! extrapolated from interior curvature.

use super::error::{param, Result};

/// A parametric natural cubic spline `u -> R^e` through `(u_i, p_i)`.
#[derive(Debug, Clone, PartialEq)]
pub struct CubicSpline {
    knots: Vec<f64>,
    dim: usize,
    /// Values at the knots, row-major `n x e`.
    values: Vec<f64>,
    /// Second derivatives at the knots, row-major `n x e`.
    second: Vec<f64>,
}

impl CubicSpline {
    /// Builds the spline. `knots` must be strictly increasing and finite; `points` is
    /// row-major `knots.len() x dim`. With two knots the spline is the straight segment.
    pub fn new(knots: &[f64], points: &[f64], dim: usize) -> Result<Self> {
        let n = knots.len();
        if n < 2 {
            return Err(param("a spline needs at least two points"));
        }
        if dim == 0 || points.len() != n * dim {
            return Err(param("spline points must be knots x dim values"));
        }
        if !knots.iter().chain(points).all(|v| v.is_finite()) {
            return Err(param("spline knots and points must be finite"));
        }
        if knots.windows(2).any(|w| !(w[1] > w[0])) {
            return Err(param("spline knots must be strictly increasing"));
        }
        let mut second = vec![0.0; n * dim];
        if n > 2 {
            // Tridiagonal system for the interior second derivatives (Thomas algorithm;
            // the matrix is strictly diagonally dominant, so no pivoting is needed).
            let m = n - 2;
            let h: Vec<f64> = knots.windows(2).map(|w| w[1] - w[0]).collect();
            let mut diag = vec![0.0; m];
            let mut sub = vec![0.0; m];
            let mut sup = vec![0.0; m];
            for i in 0..m {
                diag[i] = 2.0 * (h[i] + h[i + 1]);
                sub[i] = h[i];
                sup[i] = h[i + 1];
            }
            let mut cp = vec![0.0; m];
            let mut dinv = vec![0.0; m];
            for i in 0..m {
                let denom = if i == 0 { diag[0] } else { diag[i] - sub[i] * cp[i - 1] };
                dinv[i] = 1.0 / denom;
                cp[i] = sup[i] * dinv[i];
            }
            for a in 0..dim {
                let y = |i: usize| points[i * dim + a];
                let mut r = vec![0.0; m];
                for i in 0..m {
                    r[i] = 6.0 * ((y(i + 2) - y(i + 1)) / h[i + 1] - (y(i + 1) - y(i)) / h[i]);
                }
                let mut z = vec![0.0; m];
                for i in 0..m {
                    let prev = if i == 0 { 0.0 } else { sub[i] * z[i - 1] };
                    z[i] = (r[i] - prev) * dinv[i];
                }
                for i in (0..m.saturating_sub(1)).rev() {
                    z[i] -= cp[i] * z[i + 1];
                }
                for i in 0..m {
                    second[(i + 1) * dim + a] = z[i];
                }
            }
        }
        Ok(CubicSpline { knots: knots.to_vec(), dim, values: points.to_vec(), second })
    }

    /// The dimension `e` of the curve.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Evaluates the curve at `u` into `out` (length `e`). Outside the knot range the
    /// end cubic pieces are continued.
    pub fn eval_into(&self, u: f64, out: &mut [f64]) {
        let n = self.knots.len();
        let i = match self.knots.partition_point(|&k| k <= u) {
            0 => 0,
            p if p >= n => n - 2,
            p => p - 1,
        };
        let (u0, u1) = (self.knots[i], self.knots[i + 1]);
        let h = u1 - u0;
        let a = (u1 - u) / h;
        let b = (u - u0) / h;
        for (d, o) in out.iter_mut().enumerate().take(self.dim) {
            let y0 = self.values[i * self.dim + d];
            let y1 = self.values[(i + 1) * self.dim + d];
            let m0 = self.second[i * self.dim + d];
            let m1 = self.second[(i + 1) * self.dim + d];
            *o = a * y0 + b * y1 + ((a * a * a - a) * m0 + (b * b * b - b) * m1) * h * h / 6.0;
        }
    }

    /// Evaluates at many parameters; row-major `us.len() x e`.
    pub fn eval_many(&self, us: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; us.len() * self.dim];
        for (k, &u) in us.iter().enumerate() {
            self.eval_into(u, &mut out[k * self.dim..(k + 1) * self.dim]);
        }
        out
    }
}

/// `n` equally spaced parameters on [0, 1] (`n >= 2`), `u_m = m / (n - 1)`.
pub fn uniform_parameters(n: usize) -> Vec<f64> {
    (0..n).map(|m| m as f64 / (n - 1).max(1) as f64).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_and_reproduces_lines() {
        let knots = [0.0, 0.1, 0.35, 0.5, 0.8, 1.0];
        let pts: Vec<f64> = knots.iter().flat_map(|&u| [2.0 * u - 1.0, 3.0 + 0.5 * u]).collect();
        let s = CubicSpline::new(&knots, &pts, 2).unwrap();
        let mut o = [0.0; 2];
        for &u in &[0.0, 0.05, 0.3, 0.77, 1.0] {
            s.eval_into(u, &mut o);
            assert!((o[0] - (2.0 * u - 1.0)).abs() < 1e-13);
            assert!((o[1] - (3.0 + 0.5 * u)).abs() < 1e-13);
        }
        let pts2: Vec<f64> = knots.iter().map(|&u| (5.0 * u).sin()).collect();
        let s2 = CubicSpline::new(&knots, &pts2, 1).unwrap();
        for (k, &u) in knots.iter().enumerate() {
            s2.eval_into(u, &mut o[..1]);
            assert!((o[0] - pts2[k]).abs() < 1e-14);
        }
    }

    #[test]
    fn converges_to_smooth_function() {
        // Natural spline error for sin on [0,1] with 41 knots is small away from the ends.
        let knots = uniform_parameters(41);
        let pts: Vec<f64> = knots.iter().map(|&u| (3.0 * u).sin()).collect();
        let s = CubicSpline::new(&knots, &pts, 1).unwrap();
        let mut o = [0.0];
        for k in 0..100 {
            let u = 0.2 + 0.6 * k as f64 / 99.0;
            s.eval_into(u, &mut o);
            assert!((o[0] - (3.0 * u).sin()).abs() < 1e-6);
        }
    }

    #[test]
    fn rejects_bad_knots() {
        assert!(CubicSpline::new(&[0.0, 0.0, 1.0], &[0.0; 3], 1).is_err());
        assert!(CubicSpline::new(&[0.0], &[0.0], 1).is_err());
    }
}
