//! The scan's distance function, built from a raw point cloud.
//!
//! A structured-light scan is a point cloud with noise, holes and stray
//! points. We embed it implicitly, as in Huang, Paragios and Metaxas (MICCAI
//! 2003), by a distance function; here the distance is evaluated on demand
//! with a k-d tree (kiddo) instead of being stored on a volumetric grid:
//!
//! One k-nearest-neighbour pass over the whole scan feeds the first two steps.
//!
//! 1. Outlier removal: a point whose mean distance to its
//!    `outlier_neighbours` nearest neighbours exceeds `outlier_factor` times
//!    the median of that statistic over the scan is dropped (the classic
//!    statistical outlier filter).
//! 2. Local planes: for every kept point, principal component analysis over
//!    its `normal_neighbours` nearest kept neighbours gives a centroid and a
//!    normal (the eigenvector of the smallest eigenvalue). Normals are oriented
//!    toward the camera, i.e. so that `n.z < 0` (the camera looks along +z in
//!    the OpenCV frame). The neighbourhood radius (distance to the farthest of
//!    those neighbours) is kept as the local sampling scale.
//! 3. Boundary flags: a point whose neighbourhood centroid lies off the point,
//!    in the tangent plane, by more than `boundary_ratio` times the
//!    neighbourhood radius has neighbours on one side only: it is on the rim
//!    of the scan or of a hole.
//!
//! The distance at a query point `q` with nearest kept point `p` is the
//! point-to-plane distance `n_p . (q - c_p)`: signed (positive on the camera
//! side of the surface) or unsigned (its absolute value). A query is flagged
//! `off_surface` when its foot point on the plane lies farther than
//! `max_tangential_factor` neighbourhood radii from `p`, which happens beyond
//! the rim of the scan and across holes; and `at_boundary` when `p` is a rim
//! point. Registration drops both kinds of matches.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use std::fmt;
use std::num::NonZeroUsize;

/// Errors of the distance-function kernels.
#[derive(Debug, Clone, PartialEq)]
pub enum DistanceError {
    /// Too few points to estimate local planes.
    TooFewPoints { got: usize, need: usize },
    /// A scan coordinate was NaN or infinite.
    NonFinite { index: usize },
    /// A parameter is out of range.
    BadParameter(String),
    /// The k-d tree could not be built.
    Tree(String),
}

impl fmt::Display for DistanceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DistanceError::TooFewPoints { got, need } => {
                write!(f, "the scan has {got} usable points, at least {need} are needed to estimate normals")
            }
            DistanceError::NonFinite { index } => {
                write!(f, "scan point {index} has a NaN or infinite coordinate")
            }
            DistanceError::BadParameter(s) => write!(f, "invalid distance parameter: {s}"),
            DistanceError::Tree(s) => write!(f, "could not build the k-d tree: {s}"),
        }
    }
}

impl std::error::Error for DistanceError {}

/// Parameters of the scan distance function.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanDistanceParams {
    /// Neighbours used for the PCA plane of each point. Default 12: enough
    /// for a stable plane on a noisy grid-like scan, small enough to keep
    /// detail (a 3x3 pixel patch plus a ring).
    pub normal_neighbours: usize,
    /// Neighbours used for the outlier statistic. Default 8.
    pub outlier_neighbours: usize,
    /// Outlier threshold as a multiple of the median mean-neighbour distance.
    /// Default 3.0; set to `f64::INFINITY` to keep every point.
    pub outlier_factor: f64,
    /// Rim test: centroid offset / neighbourhood radius above which a point is
    /// a boundary point. Default 0.25 (an interior point of an even sampling
    /// has an offset near 0, a rim point near 0.4).
    pub boundary_ratio: f64,
    /// A query whose tangential offset from its nearest point exceeds this
    /// many neighbourhood radii is off the surface. Default 1.5.
    pub max_tangential_factor: f64,
}

impl Default for ScanDistanceParams {
    fn default() -> Self {
        Self {
            normal_neighbours: 12,
            outlier_neighbours: 8,
            outlier_factor: 3.0,
            boundary_ratio: 0.25,
            max_tangential_factor: 1.5,
        }
    }
}

/// Which distance function to evaluate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sign {
    /// Point-to-plane distance, positive on the camera side (-z normals).
    Signed,
    /// Absolute point-to-plane distance.
    Unsigned,
}

/// The answer of one distance query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanMatch {
    /// Index of the nearest kept point, in the caller's scan numbering.
    pub point: u32,
    /// Signed point-to-plane distance (mm), positive on the camera side.
    pub signed: f64,
    /// Euclidean distance to the nearest point (mm).
    pub euclidean: f64,
    /// Oriented unit normal of the nearest point's plane; the gradient of the
    /// signed distance with respect to the query.
    pub normal: Vector3<f64>,
    /// The nearest point lies on the rim of the scan or of a hole.
    pub at_boundary: bool,
    /// The query's foot point is beyond the data (across a hole or the rim).
    pub off_surface: bool,
}

impl ScanMatch {
    /// The distance of the requested kind.
    pub fn distance(&self, sign: Sign) -> f64 {
        match sign {
            Sign::Signed => self.signed,
            Sign::Unsigned => self.signed.abs(),
        }
    }

    /// Whether registration should use this match.
    pub fn usable(&self) -> bool {
        !(self.at_boundary || self.off_surface)
    }
}

/// The scan's distance function: kept points, their planes and a k-d tree.
pub struct ScanDistance {
    tree: ImmutableKdTree<f64, 3>,
    points: Vec<[f64; 3]>,
    original: Vec<u32>,
    centroids: Vec<[f64; 3]>,
    normals: Vec<[f64; 3]>,
    radius: Vec<f64>,
    boundary: Vec<bool>,
    max_tangential_factor: f64,
}

impl std::fmt::Debug for ScanDistance {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ScanDistance")
            .field("kept_points", &self.points.len())
            .field("boundary_points", &self.num_boundary())
            .finish()
    }
}

fn to_v(p: &[f64; 3]) -> Vector3<f64> {
    Vector3::new(p[0], p[1], p[2])
}

fn build_tree(points: &[[f64; 3]]) -> Result<ImmutableKdTree<f64, 3>, DistanceError> {
    ImmutableKdTree::<f64, 3>::new_from_slice(points).map_err(|e| DistanceError::Tree(format!("{e:?}")))
}

impl ScanDistance {
    /// Builds the distance function of a scan. Runs on the caller's rayon
    /// pool; the result does not depend on the number of threads.
    pub fn build(scan: &[[f64; 3]], params: &ScanDistanceParams) -> Result<Self, DistanceError> {
        let kn = params.normal_neighbours;
        let ko = params.outlier_neighbours;
        if kn < 3 {
            return Err(DistanceError::BadParameter(format!("normal_neighbours must be at least 3, got {kn}")));
        }
        if ko < 1 {
            return Err(DistanceError::BadParameter("outlier_neighbours must be at least 1".into()));
        }
        let positive = |name: &str, v: f64| {
            if v.is_nan() || v <= 0.0 {
                Err(DistanceError::BadParameter(format!("{name} must be positive, got {v}")))
            } else {
                Ok(())
            }
        };
        positive("outlier_factor", params.outlier_factor)?;
        positive("boundary_ratio", params.boundary_ratio)?;
        positive("max_tangential_factor", params.max_tangential_factor)?;
        if let Some(i) = scan.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
            return Err(DistanceError::NonFinite { index: i });
        }
        let need = kn.max(ko) + 1;
        if scan.len() < need {
            return Err(DistanceError::TooFewPoints { got: scan.len(), need });
        }
        if scan.len() > u32::MAX as usize {
            return Err(DistanceError::BadParameter("too many scan points".into()));
        }

        // One k-nearest-neighbour pass over all points serves both the
        // outlier statistic and the local planes.
        let kmax = kn.max(ko);
        let full_tree = build_tree(scan)?;
        let kq = NonZeroUsize::new(kmax + 1).expect("kmax + 1 > 0");
        let neigh: Vec<Vec<(u32, f64)>> = scan
            .par_iter()
            .map(|p| {
                let mut v: Vec<(u32, f64)> = full_tree
                    .query(p)
                    .nearest_n::<SquaredEuclidean<f64>>(kq)
                    .unsorted()
                    .execute()
                    .iter()
                    .map(|r| (r.item, r.distance))
                    .collect();
                // Our own total order (distance, then index): deterministic
                // whatever the tree's internal order.
                v.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
                v
            })
            .collect();
        // 1. Statistical outlier removal.
        let keep: Vec<bool> = if params.outlier_factor.is_finite() {
            let stat: Vec<f64> = neigh
                .iter()
                .map(|nn| {
                    let s: f64 = nn.iter().skip(1).take(ko).map(|r| r.1.sqrt()).sum();
                    s / ko as f64
                })
                .collect();
            let mut sorted = stat.clone();
            sorted.sort_by(|a, b| a.total_cmp(b));
            let thr = params.outlier_factor * sorted[sorted.len() / 2];
            stat.iter().map(|&v| v <= thr).collect()
        } else {
            vec![true; scan.len()]
        };
        let original: Vec<u32> = (0..scan.len() as u32).filter(|&i| keep[i as usize]).collect();
        let points: Vec<[f64; 3]> = original.iter().map(|&i| scan[i as usize]).collect();
        if points.len() < kn + 1 {
            return Err(DistanceError::TooFewPoints { got: points.len(), need: kn + 1 });
        }
        let tree = build_tree(&points)?;

        // 2. Local planes and 3. rim flags, from the kept neighbours (the
        // point itself and its `normal_neighbours` nearest kept points).
        let planes: Vec<([f64; 3], [f64; 3], f64, bool)> = original
            .par_iter()
            .map(|&oi| {
                let p = &scan[oi as usize];
                let nn = &neigh[oi as usize];
                let mut idx: Vec<(u32, f64)> = nn.iter().filter(|r| keep[r.0 as usize]).take(kn + 1).copied().collect();
                if idx.len() < 4 {
                    // Too many neighbours were outliers: ask the kept tree.
                    idx = tree
                        .query(p)
                        .nearest_n::<SquaredEuclidean<f64>>(NonZeroUsize::new(kn + 1).expect("kn + 1 > 0"))
                        .execute()
                        .iter()
                        .map(|r| (original[r.item as usize], r.distance))
                        .collect();
                }
                let pv = to_v(p);
                let mut c = Vector3::zeros();
                let mut rmax2: f64 = 0.0;
                for r in idx.iter() {
                    c += to_v(&scan[r.0 as usize]);
                    rmax2 = rmax2.max(r.1);
                }
                c /= idx.len() as f64;
                let mut cov = Matrix3::zeros();
                for r in idx.iter() {
                    let e = to_v(&scan[r.0 as usize]) - c;
                    cov += e * e.transpose();
                }
                let n = smallest_eigenvector(&cov);
                let n = if n[2] > 0.0 { -n } else { n };
                let radius = rmax2.sqrt().max(f64::MIN_POSITIVE);
                let off = c - pv;
                let tang = off - n * n.dot(&off);
                let boundary = tang.norm() > params.boundary_ratio * radius;
                ([c[0], c[1], c[2]], [n[0], n[1], n[2]], radius, boundary)
            })
            .collect();
        let mut centroids = Vec::with_capacity(points.len());
        let mut normals = Vec::with_capacity(points.len());
        let mut radius = Vec::with_capacity(points.len());
        let mut boundary = Vec::with_capacity(points.len());
        for (c, n, r, b) in planes {
            centroids.push(c);
            normals.push(n);
            radius.push(r);
            boundary.push(b);
        }
        Ok(Self {
            tree,
            points,
            original,
            centroids,
            normals,
            radius,
            boundary,
            max_tangential_factor: params.max_tangential_factor,
        })
    }

    /// Number of points kept after outlier removal.
    pub fn num_kept(&self) -> usize {
        self.points.len()
    }

    /// Number of kept points flagged as rim points.
    pub fn num_boundary(&self) -> usize {
        self.boundary.iter().filter(|b| **b).count()
    }

    /// Kept points, their oriented normals and rim flags, in kept order, with
    /// the caller's indices.
    pub fn kept(&self) -> impl Iterator<Item = (u32, [f64; 3], [f64; 3], bool)> + '_ {
        (0..self.points.len()).map(|i| (self.original[i], self.points[i], self.normals[i], self.boundary[i]))
    }

    /// Evaluates the distance function at `q`.
    pub fn query(&self, q: &Vector3<f64>) -> ScanMatch {
        let qa = [q[0], q[1], q[2]];
        let nn = self.tree.query(&qa).nearest_one::<SquaredEuclidean<f64>>().execute();
        let i = nn.item as usize;
        let n = to_v(&self.normals[i]);
        let c = to_v(&self.centroids[i]);
        let p = to_v(&self.points[i]);
        let signed = n.dot(&(q - c));
        let dp = q - p;
        let tang = dp - n * n.dot(&dp);
        ScanMatch {
            point: self.original[i],
            signed,
            euclidean: nn.distance.max(0.0).sqrt(),
            normal: n,
            at_boundary: self.boundary[i],
            off_surface: tang.norm() > self.max_tangential_factor * self.radius[i],
        }
    }

    /// Evaluates the distance function at many points (parallel, order kept).
    pub fn query_many(&self, qs: &[[f64; 3]]) -> Vec<ScanMatch> {
        qs.par_iter().map(|q| self.query(&to_v(q))).collect()
    }

    /// Distance of the requested kind at `q`.
    pub fn distance(&self, q: &Vector3<f64>, sign: Sign) -> f64 {
        self.query(q).distance(sign)
    }
}

/// Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix.
fn smallest_eigenvector(m: &Matrix3<f64>) -> Vector3<f64> {
    let eig = m.symmetric_eigen();
    let mut k = 0;
    for i in 1..3 {
        if eig.eigenvalues[i] < eig.eigenvalues[k] {
            k = i;
        }
    }
    let v: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
    let len = v.norm();
    if len > 0.0 && len.is_finite() {
        v / len
    } else {
        Vector3::new(0.0, 0.0, -1.0)
    }
}

/// Robust loss on a residual `r` (mm), used by the registration energy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobustLoss {
    /// Plain least squares, `r^2`.
    Squared,
    /// Huber: `r^2` for `|r| <= k`, `2 k |r| - k^2` beyond (k in mm).
    Huber { k: f64 },
    /// Geman-McClure: `r^2 s^2 / (s^2 + r^2)`, saturating at `s^2` (s in mm).
    GemanMcClure { s: f64 },
}

impl RobustLoss {
    /// The loss value. All three equal `r^2` near zero.
    pub fn rho(&self, r: f64) -> f64 {
        match *self {
            RobustLoss::Squared => r * r,
            RobustLoss::Huber { k } => {
                let a = r.abs();
                if a <= k {
                    r * r
                } else {
                    2.0 * k * a - k * k
                }
            }
            RobustLoss::GemanMcClure { s } => {
                let s2 = s * s;
                r * r * s2 / (s2 + r * r)
            }
        }
    }

    /// Iteratively-reweighted least-squares weight `rho'(r) / (2 r)`, in [0, 1].
    pub fn irls_weight(&self, r: f64) -> f64 {
        match *self {
            RobustLoss::Squared => 1.0,
            RobustLoss::Huber { k } => {
                let a = r.abs();
                if a <= k {
                    1.0
                } else {
                    k / a
                }
            }
            RobustLoss::GemanMcClure { s } => {
                let s2 = s * s;
                let q = s2 + r * r;
                s2 * s2 / (q * q)
            }
        }
    }

    /// Checks the scale parameter.
    pub fn validate(&self) -> Result<(), String> {
        match *self {
            RobustLoss::Squared => Ok(()),
            RobustLoss::Huber { k: v } | RobustLoss::GemanMcClure { s: v } => {
                if v.is_finite() && v > 0.0 {
                    Ok(())
                } else {
                    Err(format!("robust loss scale must be finite and positive, got {v}"))
                }
            }
        }
    }
}

#[cfg(test)]
mod tests;
