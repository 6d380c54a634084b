//! Cubic uniform B-spline free-form deformation (FFD) lattices.
//!
//! The deformation follows Rueckert et al. (1999): a regular lattice of control
//! points covers a box, every control point carries a 3-D displacement, and a
//! point `x` of the box moves to
//!
//! ```text
//! x' = x + sum_{a,b,c = 0..3} B_a(u) B_b(v) B_c(w) d[i + a, j + b, k + c]
//! ```
//!
//! where `(i, j, k)` is the cell containing `x`, `(u, v, w)` are the local
//! coordinates of `x` inside that cell (in `[0, 1)`) and `B_0..B_3` are the
//! uniform cubic B-spline basis functions. With `cells = (cx, cy, cz)` cells per
//! axis the lattice has `(cx + 3) * (cy + 3) * (cz + 3)` control points; control
//! point `i` along an axis sits at `origin + (i - 1) * spacing`, so the
//! deformation is defined on `[origin, origin + cells * spacing]`. Points
//! outside that box are evaluated with the polynomial of the nearest boundary
//! cell (a smooth continuation; the weights still sum to one), so callers
//! should pad the box so that every point of interest lies inside it.
//!
//! Control displacements are stored as one flat vector `d` of length
//! `3 * num_nodes()`: the displacement of node `n` is `d[3n..3n + 3]`, and the
//! flat node index is `n = i + nx * (j + ny * k)` with `(nx, ny, nz)` the node
//! counts. Because the deformed position is linear in `d`, the Jacobian of a
//! deformed point with respect to `d` is the 64 tensor-product weights of the
//! point (times the 3x3 identity): see [`Lattice::weights`] and
//! [`Lattice::jacobian`].

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use std::fmt;

/// Errors of the FFD kernels.
#[derive(Debug, Clone, PartialEq)]
pub enum FfdError {
    /// A lattice needs at least one cell per axis.
    ZeroCells { axis: usize },
    /// Spacing or origin was not a finite positive number.
    BadGeometry(String),
    /// The point set used to size the lattice was empty.
    NoPoints,
    /// A coordinate was NaN or infinite.
    NonFinite { index: usize },
    /// The displacement vector has the wrong length.
    DisplacementLength { expected: usize, got: usize },
}

impl fmt::Display for FfdError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FfdError::ZeroCells { axis } => {
                write!(f, "FFD lattice needs at least one cell along axis {axis}")
            }
            FfdError::BadGeometry(s) => write!(f, "FFD lattice geometry is invalid: {s}"),
            FfdError::NoPoints => write!(f, "cannot size an FFD lattice around an empty point set"),
            FfdError::NonFinite { index } => {
                write!(f, "point {index} has a NaN or infinite coordinate")
            }
            FfdError::DisplacementLength { expected, got } => write!(
                f,
                "control displacement vector has length {got}, the lattice needs {expected} (3 per control point)"
            ),
        }
    }
}

impl std::error::Error for FfdError {}

/// Whether a refinement halves the cells along an axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Subdivide {
    /// Keep the cells along this axis.
    Keep,
    /// Halve the cells along this axis.
    Halve,
}

/// Uniform cubic B-spline basis functions at local coordinate `t`.
#[inline]
pub fn basis(t: f64) -> [f64; 4] {
    let s = 1.0 - t;
    let t2 = t * t;
    let t3 = t2 * t;
    [s * s * s / 6.0, (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0, (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0, t3 / 6.0]
}

/// First derivatives of the basis functions with respect to `t`.
#[inline]
pub fn basis_d1(t: f64) -> [f64; 4] {
    let s = 1.0 - t;
    [-0.5 * s * s, 1.5 * t * t - 2.0 * t, -1.5 * t * t + t + 0.5, 0.5 * t * t]
}

/// Second derivatives of the basis functions with respect to `t`.
#[inline]
pub fn basis_d2(t: f64) -> [f64; 4] {
    [1.0 - t, 3.0 * t - 2.0, 1.0 - 3.0 * t, t]
}

/// The 64 control points influencing one point and their weights.
///
/// `nodes[l]` is the flat node index and `w[l]` the weight for local index
/// `l = a + 4 * (b + 4 * c)`; the nodes are in increasing order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointWeights {
    /// Flat index of the cell containing the point.
    pub cell: u32,
    /// Flat node indices, increasing.
    pub nodes: [u32; 64],
    /// Tensor-product weights (they sum to one).
    pub w: [f64; 64],
}

/// Sparse Jacobian of deformed points with respect to the control displacements.
///
/// Row `p` (point `p`) has 64 entries: `d x'_p / d d[3 * nodes[p][l] + c] =
/// weights[p][l]` for every component `c` (and zero across components).
#[derive(Debug, Clone, PartialEq)]
pub struct SparseWeights {
    /// Number of control points of the lattice.
    pub num_nodes: usize,
    /// Per point, its 64 nodes and weights.
    pub rows: Vec<PointWeights>,
}

impl SparseWeights {
    /// Applies the Jacobian to a displacement vector: the displacement of each point.
    pub fn apply(&self, d: &[f64]) -> Vec<Vector3<f64>> {
        self.rows
            .iter()
            .map(|r| {
                let mut acc = Vector3::zeros();
                for l in 0..64 {
                    let n = r.nodes[l] as usize * 3;
                    acc += r.w[l] * Vector3::new(d[n], d[n + 1], d[n + 2]);
                }
                acc
            })
            .collect()
    }
}

/// A regular cubic B-spline control lattice.
#[derive(Debug, Clone, PartialEq)]
pub struct Lattice {
    /// Lower corner of the deformation domain (mm).
    pub origin: Vector3<f64>,
    /// Cell size along each axis (mm).
    pub spacing: Vector3<f64>,
    /// Number of cells along each axis.
    pub cells: [usize; 3],
}

impl Lattice {
    /// Creates a lattice with an explicit origin, spacing and cell count.
    pub fn new(origin: Vector3<f64>, spacing: Vector3<f64>, cells: [usize; 3]) -> Result<Self, FfdError> {
        for (axis, &c) in cells.iter().enumerate() {
            if c == 0 {
                return Err(FfdError::ZeroCells { axis });
            }
        }
        if !origin.iter().all(|v| v.is_finite()) {
            return Err(FfdError::BadGeometry("origin is not finite".into()));
        }
        if !spacing.iter().all(|v| v.is_finite() && *v > 0.0) {
            return Err(FfdError::BadGeometry(format!(
                "spacing must be finite and positive, got {:?}",
                spacing.as_slice()
            )));
        }
        let n = (cells[0] + 3) * (cells[1] + 3) * (cells[2] + 3);
        if n > u32::MAX as usize / 4 {
            return Err(FfdError::BadGeometry(format!("lattice too large ({n} nodes)")));
        }
        Ok(Self { origin, spacing, cells })
    }

    /// A lattice over the bounding box of `points`, enlarged by `padding` mm on
    /// every side, with `cells` cells per axis. A flat axis (zero extent) gets
    /// the padding only, and at least 1 mm of extent.
    pub fn around_points(points: &[[f64; 3]], cells: [usize; 3], padding: f64) -> Result<Self, FfdError> {
        if points.is_empty() {
            return Err(FfdError::NoPoints);
        }
        if !(padding.is_finite() && padding >= 0.0) {
            return Err(FfdError::BadGeometry(format!("padding must be finite and >= 0, got {padding}")));
        }
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for (i, p) in points.iter().enumerate() {
            if !p.iter().all(|v| v.is_finite()) {
                return Err(FfdError::NonFinite { index: i });
            }
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let mut spacing = Vector3::zeros();
        let mut origin = Vector3::zeros();
        for a in 0..3 {
            let ext = (hi[a] - lo[a] + 2.0 * padding).max(1.0);
            let centre = 0.5 * (hi[a] + lo[a]);
            origin[a] = centre - 0.5 * ext;
            spacing[a] = ext / cells[a].max(1) as f64;
        }
        Self::new(origin, spacing, cells)
    }

    /// Node counts per axis (`cells + 3`).
    pub fn dims(&self) -> [usize; 3] {
        [self.cells[0] + 3, self.cells[1] + 3, self.cells[2] + 3]
    }

    /// Total number of control points.
    pub fn num_nodes(&self) -> usize {
        let d = self.dims();
        d[0] * d[1] * d[2]
    }

    /// Length of the flat displacement vector (`3 * num_nodes()`).
    pub fn num_params(&self) -> usize {
        3 * self.num_nodes()
    }

    /// Total number of cells.
    pub fn num_cells(&self) -> usize {
        self.cells[0] * self.cells[1] * self.cells[2]
    }

    /// Flat node index of lattice node `(i, j, k)`.
    pub fn node_index(&self, i: usize, j: usize, k: usize) -> usize {
        let d = self.dims();
        i + d[0] * (j + d[1] * k)
    }

    /// Position of node `(i, j, k)` in space.
    pub fn node_position(&self, i: usize, j: usize, k: usize) -> Vector3<f64> {
        Vector3::new(
            self.origin[0] + (i as f64 - 1.0) * self.spacing[0],
            self.origin[1] + (j as f64 - 1.0) * self.spacing[1],
            self.origin[2] + (k as f64 - 1.0) * self.spacing[2],
        )
    }

    /// Cell containing `x` (clamped to the lattice) and the local coordinates
    /// inside it (in `[0, 1)` inside the domain, outside that range beyond it).
    pub fn locate(&self, x: &Vector3<f64>) -> ([usize; 3], [f64; 3]) {
        let mut c = [0usize; 3];
        let mut t = [0.0f64; 3];
        for a in 0..3 {
            let u = (x[a] - self.origin[a]) / self.spacing[a];
            let fl = u.floor();
            let ci = if fl.is_finite() { fl.clamp(0.0, (self.cells[a] - 1) as f64) as usize } else { 0 };
            c[a] = ci;
            t[a] = if u.is_finite() { u - ci as f64 } else { 0.0 };
        }
        (c, t)
    }

    /// Flat cell index of cell `(i, j, k)`.
    pub fn cell_index(&self, c: [usize; 3]) -> usize {
        c[0] + self.cells[0] * (c[1] + self.cells[1] * c[2])
    }

    /// The 4x4x4 node indices of a cell, local order `a + 4 * (b + 4 * c)`.
    pub fn cell_nodes(&self, c: [usize; 3]) -> [u32; 64] {
        let d = self.dims();
        let mut nodes = [0u32; 64];
        for cc in 0..4 {
            for b in 0..4 {
                for a in 0..4 {
                    nodes[a + 4 * (b + 4 * cc)] = ((c[0] + a) + d[0] * ((c[1] + b) + d[1] * (c[2] + cc))) as u32;
                }
            }
        }
        nodes
    }

    /// Tensor-product weights of the 64 control points influencing `x`.
    pub fn weights(&self, x: &Vector3<f64>) -> PointWeights {
        let (c, t) = self.locate(x);
        let bx = basis(t[0]);
        let by = basis(t[1]);
        let bz = basis(t[2]);
        let mut w = [0.0; 64];
        for cc in 0..4 {
            for b in 0..4 {
                let yz = by[b] * bz[cc];
                for a in 0..4 {
                    w[a + 4 * (b + 4 * cc)] = bx[a] * yz;
                }
            }
        }
        PointWeights { cell: self.cell_index(c) as u32, nodes: self.cell_nodes(c), w }
    }

    /// Spatial gradients of the 64 weights at `x` (per mm).
    pub fn weight_gradients(&self, x: &Vector3<f64>) -> [[f64; 3]; 64] {
        let (_, t) = self.locate(x);
        let b = [basis(t[0]), basis(t[1]), basis(t[2])];
        let db = [basis_d1(t[0]), basis_d1(t[1]), basis_d1(t[2])];
        let mut g = [[0.0; 3]; 64];
        for cc in 0..4 {
            for bb in 0..4 {
                for a in 0..4 {
                    let l = a + 4 * (bb + 4 * cc);
                    g[l] = [
                        db[0][a] * b[1][bb] * b[2][cc] / self.spacing[0],
                        b[0][a] * db[1][bb] * b[2][cc] / self.spacing[1],
                        b[0][a] * b[1][bb] * db[2][cc] / self.spacing[2],
                    ];
                }
            }
        }
        g
    }

    fn check_len(&self, d: &[f64]) -> Result<(), FfdError> {
        if d.len() != self.num_params() {
            return Err(FfdError::DisplacementLength { expected: self.num_params(), got: d.len() });
        }
        Ok(())
    }

    /// Displacement of `x` under control displacements `d`.
    pub fn displacement(&self, d: &[f64], x: &Vector3<f64>) -> Result<Vector3<f64>, FfdError> {
        self.check_len(d)?;
        let pw = self.weights(x);
        Ok(apply_weights(&pw, d))
    }

    /// Deformed position of one point.
    pub fn deform_point(&self, d: &[f64], x: &Vector3<f64>) -> Result<Vector3<f64>, FfdError> {
        Ok(x + self.displacement(d, x)?)
    }

    /// Deformed positions of many points (parallel on the caller's rayon pool;
    /// every point is independent, so the output does not depend on threads).
    pub fn deform(&self, d: &[f64], points: &[[f64; 3]]) -> Result<Vec<[f64; 3]>, FfdError> {
        self.check_len(d)?;
        Ok(points
            .par_iter()
            .map(|p| {
                let x = Vector3::new(p[0], p[1], p[2]);
                let y = x + apply_weights(&self.weights(&x), d);
                [y[0], y[1], y[2]]
            })
            .collect())
    }

    /// Sparse Jacobian of the deformed points with respect to `d` (it does not
    /// depend on `d`: the FFD is linear in its control displacements).
    pub fn jacobian(&self, points: &[[f64; 3]]) -> SparseWeights {
        SparseWeights {
            num_nodes: self.num_nodes(),
            rows: points.par_iter().map(|p| self.weights(&Vector3::new(p[0], p[1], p[2]))).collect(),
        }
    }

    /// Spatial Jacobian `d x' / d x` at `x` (identity plus the gradient of the
    /// displacement field): entry `(r, c)` is `d x'_r / d x_c`.
    pub fn spatial_jacobian(&self, d: &[f64], x: &Vector3<f64>) -> Result<Matrix3<f64>, FfdError> {
        self.check_len(d)?;
        let (c, _) = self.locate(x);
        let nodes = self.cell_nodes(c);
        let g = self.weight_gradients(x);
        let mut m = Matrix3::identity();
        for l in 0..64 {
            let n = nodes[l] as usize * 3;
            for r in 0..3 {
                for col in 0..3 {
                    m[(r, col)] += d[n + r] * g[l][col];
                }
            }
        }
        Ok(m)
    }

    /// Transforms a surface normal at `x` by the deformation (inverse
    /// transpose of the spatial Jacobian), normalised. Returns `None` where the
    /// deformation folds (singular Jacobian).
    pub fn transform_normal(
        &self,
        d: &[f64],
        x: &Vector3<f64>,
        n: &Vector3<f64>,
    ) -> Result<Option<Vector3<f64>>, FfdError> {
        let j = self.spatial_jacobian(d, x)?;
        Ok(j.try_inverse().and_then(|ji| {
            let m = ji.transpose() * n;
            let len = m.norm();
            (len > 0.0 && len.is_finite()).then(|| m / len)
        }))
    }

    /// Exact refinement: a lattice with twice as many cells per axis over the
    /// same domain, and displacements representing the same deformation
    /// (B-spline subdivision, applied per axis).
    pub fn refine(&self, d: &[f64]) -> Result<(Lattice, Vec<f64>), FfdError> {
        self.refine_axes(d, [Subdivide::Halve; 3])
    }

    /// Exact refinement along selected axes only (cells halved where
    /// `axes[a]` is [`Subdivide::Halve`], kept where it is
    /// [`Subdivide::Keep`]). The deformation is unchanged.
    pub fn refine_axes(&self, d: &[f64], axes: [Subdivide; 3]) -> Result<(Lattice, Vec<f64>), FfdError> {
        self.check_len(d)?;
        let mut spacing = self.spacing;
        let mut cells = self.cells;
        for a in 0..3 {
            if axes[a] == Subdivide::Halve {
                spacing[a] /= 2.0;
                cells[a] *= 2;
            }
        }
        let fine = Lattice::new(self.origin, spacing, cells)?;
        let mut cur = d.to_vec();
        let mut dims = self.dims();
        for axis in 0..3 {
            if axes[axis] == Subdivide::Keep {
                continue;
            }
            let nf = 2 * self.cells[axis] + 3;
            let mut nd = dims;
            nd[axis] = nf;
            let mut out = vec![0.0; 3 * nd[0] * nd[1] * nd[2]];
            for k in 0..nd[2] {
                for j in 0..nd[1] {
                    for i in 0..nd[0] {
                        let fi = [i, j, k];
                        let o = 3 * (i + nd[0] * (j + nd[1] * k));
                        // Fine node f along `axis` receives coarse node q with
                        // mask s[f - 2q + 1 + 2], s = (1, 4, 6, 4, 1) / 8.
                        let f = fi[axis] as isize;
                        let qlo = ((f - 1) as f64 / 2.0).floor() as isize;
                        for q in qlo.max(0)..=(qlo + 2).min(dims[axis] as isize - 1) {
                            let kk = f - 2 * q + 1;
                            let s = match kk {
                                -2 | 2 => 1.0 / 8.0,
                                -1 | 1 => 4.0 / 8.0,
                                0 => 6.0 / 8.0,
                                _ => continue,
                            };
                            let mut ci = fi;
                            ci[axis] = q as usize;
                            let src = 3 * (ci[0] + dims[0] * (ci[1] + dims[1] * ci[2]));
                            for comp in 0..3 {
                                out[o + comp] += s * cur[src + comp];
                            }
                        }
                    }
                }
            }
            cur = out;
            dims = nd;
        }
        Ok((fine, cur))
    }

    /// The bending-energy quadratic form of one cell, for one displacement
    /// component: `K[l][m]` (local node indices `a + 4 * (b + 4 * c)`) such that
    /// the integral over the cell of
    /// `f_xx^2 + f_yy^2 + f_zz^2 + 2 f_xy^2 + 2 f_xz^2 + 2 f_yz^2`
    /// equals `sum_{l,m} K[l][m] d_l d_m`. It is the same for every cell.
    pub fn cell_bending_matrix(&self) -> Vec<f64> {
        let g = gram_1d();
        let h = self.spacing;
        // (orders per axis, coefficient)
        let terms: [([usize; 3], f64); 6] = [
            ([2, 0, 0], 1.0),
            ([0, 2, 0], 1.0),
            ([0, 0, 2], 1.0),
            ([1, 1, 0], 2.0),
            ([1, 0, 1], 2.0),
            ([0, 1, 1], 2.0),
        ];
        let mut k = vec![0.0; 64 * 64];
        for (ord, coef) in terms.iter() {
            // Scale: d/dx = (1/h) d/du, dx = h du.
            let mut scale = *coef;
            for a in 0..3 {
                scale *= h[a].powi(1 - 2 * ord[a] as i32);
            }
            for l in 0..64 {
                let (la, lb, lc) = (l % 4, (l / 4) % 4, l / 16);
                for m in 0..64 {
                    let (ma, mb, mc) = (m % 4, (m / 4) % 4, m / 16);
                    k[l * 64 + m] += scale * g[ord[0]][la][ma] * g[ord[1]][lb][mb] * g[ord[2]][lc][mc];
                }
            }
        }
        k
    }

    /// Bending energy of the whole deformation domain (all cells), for all three
    /// displacement components.
    pub fn bending_energy(&self, d: &[f64]) -> Result<f64, FfdError> {
        self.check_len(d)?;
        let k = self.cell_bending_matrix();
        let mut e = 0.0;
        for cz in 0..self.cells[2] {
            for cy in 0..self.cells[1] {
                for cx in 0..self.cells[0] {
                    let nodes = self.cell_nodes([cx, cy, cz]);
                    for comp in 0..3 {
                        for l in 0..64 {
                            let dl = d[nodes[l] as usize * 3 + comp];
                            if dl == 0.0 {
                                continue;
                            }
                            let mut s = 0.0;
                            for m in 0..64 {
                                s += k[l * 64 + m] * d[nodes[m] as usize * 3 + comp];
                            }
                            e += dl * s;
                        }
                    }
                }
            }
        }
        Ok(e)
    }
}

/// Displacement given the weights of a point.
#[inline]
pub fn apply_weights(pw: &PointWeights, d: &[f64]) -> Vector3<f64> {
    let mut acc = [0.0; 3];
    for l in 0..64 {
        let n = pw.nodes[l] as usize * 3;
        let w = pw.w[l];
        acc[0] += w * d[n];
        acc[1] += w * d[n + 1];
        acc[2] += w * d[n + 2];
    }
    Vector3::new(acc[0], acc[1], acc[2])
}

/// One-cell Gram matrices `G[p][a][b] = int_0^1 B_a^(p)(t) B_b^(p)(t) dt` for
/// derivative orders p = 0, 1, 2, by 4-point Gauss-Legendre quadrature (exact
/// for these degree-6 polynomials).
fn gram_1d() -> [[[f64; 4]; 4]; 3] {
    let xs = [-0.861_136_311_594_052_6, -0.339_981_043_584_856_3, 0.339_981_043_584_856_3, 0.861_136_311_594_052_6];
    let ws = [0.347_854_845_137_453_9, 0.652_145_154_862_546_1, 0.652_145_154_862_546_1, 0.347_854_845_137_453_9];
    let mut g = [[[0.0; 4]; 4]; 3];
    for q in 0..4 {
        let t = 0.5 * (xs[q] + 1.0);
        let wq = 0.5 * ws[q];
        let vals = [basis(t), basis_d1(t), basis_d2(t)];
        for p in 0..3 {
            for a in 0..4 {
                for b in 0..4 {
                    g[p][a][b] += wq * vals[p][a] * vals[p][b];
                }
            }
        }
    }
    g
}

#[cfg(test)]
mod tests;
