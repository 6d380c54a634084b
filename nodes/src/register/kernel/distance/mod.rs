//! The scan's distance function, built from a raw point cloud.
//!
//! A structured-light scan is a point cloud with noise, holes and stray
//! points. We embed it implicitly, as in Huang, Paragios and Metaxas (MICCAI
//! 2003), by a distance function; here the distance is evaluated on demand
//! with a static k-d tree ([`kdtree`]), optionally accelerated by a narrow-band
//! voxel grid of candidate lists ([`grid`], [`DistanceMethod::Grid`]) that gives
//! the same answers bit for bit:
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
//! point. Registration drops both kinds of matches, unless the line-of-sight
//! fallback ([`ScanDistanceParams::line_of_sight`], the `sight` module) is
//! on: then such a query is matched along its camera ray to the decoded point
//! of its pixel ([`ScanDistance::query_along_ray`]), when there is one within
//! the fallback's limits.
//!
//! Which index answers the nearest-point queries ([`DistanceMethod`]) does not
//! change any answer: the grid stores, per cell of a narrow band around the
//! kept points, every point that can be nearest to a query in the cell, and
//! falls back to the tree elsewhere (see [`grid`]). It only trades build time
//! for query time; ARCHITECTURE.md records which is faster for one fit.

use nalgebra::Vector3;
use rayon::prelude::*;
use std::fmt;

pub mod grid;
pub mod kdtree;
mod sight;
pub use grid::{GridParams, GridStats};
pub use kdtree::KdTree;
pub use sight::LineOfSight;

/// Errors of the distance-function kernels.
#[derive(Debug, Clone, PartialEq)]
pub enum DistanceError {
    /// Too few points to estimate local planes.
    TooFewPoints { got: usize, need: usize },
    /// A scan coordinate was NaN or infinite.
    NonFinite { index: usize },
    /// A parameter is out of range.
    BadParameter(String),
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
    /// Which index answers the nearest-point queries. Default the k-d tree
    /// alone (faster for one fit, see [`DistanceMethod`]). The answers are
    /// the same either way.
    pub method: DistanceMethod,
    /// When set, [`ScanDistance::query_along_ray`] answers: the match along a
    /// query's camera ray, to the decoded point of its pixel (see
    /// [`LineOfSight`] and the `sight` module), which registration uses where
    /// the nearest-point match is unusable (at the rim, across a hole).
    /// Needs the scan in the camera frame. Default `None`.
    pub line_of_sight: Option<LineOfSight>,
}

/// The index behind the nearest-point queries; both give identical answers.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum DistanceMethod {
    /// The k-d tree alone.
    #[default]
    KdTree,
    /// A narrow-band grid of candidate lists in front of the tree (the tree
    /// answers outside the band).
    Grid(GridParams),
}

impl DistanceMethod {
    /// Parses `"kdtree"` or `"grid"` (the grid with default parameters).
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "kdtree" => Some(DistanceMethod::KdTree),
            "grid" => Some(DistanceMethod::Grid(GridParams::default())),
            _ => None,
        }
    }

    /// The names [`from_name`](Self::from_name) accepts.
    pub const NAMES: [&'static str; 2] = ["kdtree", "grid"];
}

impl Default for ScanDistanceParams {
    fn default() -> Self {
        Self {
            normal_neighbours: 12,
            outlier_neighbours: 8,
            outlier_factor: 3.0,
            boundary_ratio: 0.25,
            max_tangential_factor: 1.5,
            method: DistanceMethod::KdTree,
            line_of_sight: None,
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
    /// The match is along the query's camera ray (the line-of-sight
    /// fallback): `signed` is the depth of the decoded point on the ray less
    /// the query's distance from the camera, `normal` the ray direction
    /// toward the camera (the gradient of that difference), `point` the
    /// decoded point.
    pub line_of_sight: bool,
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

/// The local plane of one kept point, in the kept tree's order.
#[derive(Clone, Copy)]
struct Plane {
    /// The point.
    p: [f64; 3],
    /// Centroid of its neighbourhood.
    c: [f64; 3],
    /// Oriented unit normal.
    n: [f64; 3],
    /// Neighbourhood radius.
    radius: f64,
    /// Rim flag.
    boundary: bool,
}

/// The scan's distance function: kept points, their planes and a k-d tree.
pub struct ScanDistance {
    /// Over the scan's points, outliers removed; ids are the caller's scan
    /// indices.
    tree: KdTree,
    /// Per point, in the tree's order (a placeholder for outliers).
    planes: Vec<Plane>,
    /// Tree positions of the kept points in increasing scan index.
    by_original: Vec<u32>,
    max_tangential_factor: f64,
    /// The narrow-band grid, when asked for.
    grid: Option<grid::Grid>,
    /// The rays of the kept interior points, when the line-of-sight fallback is asked for.
    sight: Option<sight::Sight>,
}

impl std::fmt::Debug for ScanDistance {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ScanDistance")
            .field("kept_points", &self.num_kept())
            .field("boundary_points", &self.num_boundary())
            .finish()
    }
}

fn to_v(p: &[f64; 3]) -> Vector3<f64> {
    Vector3::new(p[0], p[1], p[2])
}

/// Queries per parallel task in the k-nearest-neighbour pass.
const KNN_CHUNK: usize = 1024;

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
        if let DistanceMethod::Grid(gp) = &params.method {
            gp.validate()?;
        }
        if let Some(los) = &params.line_of_sight {
            los.validate().map_err(DistanceError::BadParameter)?;
        }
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
        // outlier statistic and the local planes. Queries run in tree order
        // (neighbouring queries visit the same leaves); each point's list is
        // sorted by (squared distance, scan index), the point itself first.
        let kq = kn.max(ko) + 1;
        let mut tree = KdTree::new(scan);
        let n = scan.len();
        let mut neigh = vec![(0.0f64, 0u32); n * kq];
        {
            let tpts = tree.points();
            let tids = tree.ids();
            neigh.par_chunks_mut(KNN_CHUNK * kq).enumerate().for_each(|(ci, out)| {
                let mut buf = vec![(0.0, 0usize); kq];
                let mut hint: Vec<usize> = Vec::with_capacity(kq);
                for (j, row) in out.chunks_mut(kq).enumerate() {
                    // The previous point's neighbours (usually next to this
                    // one in tree order) bound the search from the start.
                    tree.nearest_k_hinted(&tpts[ci * KNN_CHUNK + j], &hint, &mut buf);
                    hint.clear();
                    hint.extend(buf.iter().map(|b| b.1));
                    for (o, b) in row.iter_mut().zip(&buf) {
                        *o = (b.0, tids[b.1]);
                    }
                }
            });
        }
        // Tree position of every scan point.
        let mut pos_of = vec![0u32; n];
        for (pos, &id) in tree.ids().iter().enumerate() {
            pos_of[id as usize] = pos as u32;
        }
        // 1. Statistical outlier removal (`keep` by tree position).
        let keep: Vec<bool> = if params.outlier_factor.is_finite() {
            let stat: Vec<f64> = neigh
                .chunks(kq)
                .map(|nn| {
                    let s: f64 = nn.iter().skip(1).take(ko).map(|r| r.0.sqrt()).sum();
                    s / ko as f64
                })
                .collect();
            let mut sorted = stat.clone();
            sorted.sort_by(|a, b| a.total_cmp(b));
            let thr = params.outlier_factor * sorted[sorted.len() / 2];
            stat.iter().map(|&v| v <= thr).collect()
        } else {
            vec![true; n]
        };
        let num_kept = keep.iter().filter(|&&k| k).count();
        if num_kept < kn + 1 {
            return Err(DistanceError::TooFewPoints { got: num_kept, need: kn + 1 });
        }
        // From here on the tree answers for the kept points only.
        tree.remove((0..n).filter(|&p| !keep[p]));
        let kept_id = |id: u32| keep[pos_of[id as usize] as usize];

        // 2. Local planes and 3. rim flags, from the kept neighbours (the
        // point itself and its `normal_neighbours` nearest kept points), by
        // tree position (removed points get a placeholder never returned).
        let tree_ref = &tree;
        let planes: Vec<Plane> = (0..n)
            .into_par_iter()
            .with_min_len(KNN_CHUNK)
            .map_init(
                || (Vec::with_capacity(kn + 1), vec![(0.0, 0usize); kn + 1]),
                |(idx, buf), pos| {
                    if !keep[pos] {
                        return Plane {
                            p: [f64::INFINITY; 3],
                            c: [0.0; 3],
                            n: [0.0, 0.0, -1.0],
                            radius: 0.0,
                            boundary: true,
                        };
                    }
                    let oi = tree_ref.ids()[pos];
                    let p = &scan[oi as usize];
                    idx.clear();
                    idx.extend(neigh[pos * kq..(pos + 1) * kq].iter().filter(|r| kept_id(r.1)).take(kn + 1));
                    if idx.len() < 4 {
                        // Too many neighbours were outliers: ask the kept tree.
                        tree_ref.nearest_k(p, buf);
                        idx.clear();
                        idx.extend(buf.iter().filter(|b| b.1 != usize::MAX).map(|b| (b.0, tree_ref.ids()[b.1])));
                    }
                    let pv = to_v(p);
                    let mut c = Vector3::zeros();
                    let mut rmax2: f64 = 0.0;
                    for r in idx.iter() {
                        c += to_v(&scan[r.1 as usize]);
                        rmax2 = rmax2.max(r.0);
                    }
                    c /= idx.len() as f64;
                    let mut cov = [0.0f64; 6];
                    for r in idx.iter() {
                        let e = to_v(&scan[r.1 as usize]) - c;
                        cov[0] += e[0] * e[0];
                        cov[1] += e[0] * e[1];
                        cov[2] += e[0] * e[2];
                        cov[3] += e[1] * e[1];
                        cov[4] += e[1] * e[2];
                        cov[5] += e[2] * e[2];
                    }
                    let n = smallest_eigenvector(&cov);
                    let n = if n[2] > 0.0 { -n } else { n };
                    let radius = rmax2.sqrt().max(f64::MIN_POSITIVE);
                    let off = c - pv;
                    let tang = off - n * n.dot(&off);
                    let boundary = tang.norm() > params.boundary_ratio * radius;
                    Plane { p: *p, c: [c[0], c[1], c[2]], n: [n[0], n[1], n[2]], radius, boundary }
                },
            )
            .collect();
        let mut by_original: Vec<u32> = (0..n as u32).filter(|&p| keep[p as usize]).collect();
        by_original.sort_unstable_by_key(|&pos| tree.ids()[pos as usize]);
        let grid = match &params.method {
            DistanceMethod::KdTree => None,
            DistanceMethod::Grid(gp) => Some(grid::Grid::build(&tree, gp)?),
        };
        // Rim points are left out of the rays: their depth mixes surfaces.
        let sight = params.line_of_sight.and_then(|los| {
            let pts: Vec<[f64; 3]> =
                planes.iter().map(|pl| if pl.boundary { [f64::INFINITY; 3] } else { pl.p }).collect();
            sight::Sight::build(&pts, los)
        });
        Ok(Self { tree, planes, by_original, max_tangential_factor: params.max_tangential_factor, grid, sight })
    }

    /// Whether the line-of-sight fallback is on (and found rays to index).
    pub fn has_line_of_sight(&self) -> bool {
        self.sight.is_some()
    }

    /// Number of points kept after outlier removal.
    pub fn num_kept(&self) -> usize {
        self.by_original.len()
    }

    /// Size of the narrow-band grid, if one was built.
    pub fn grid_stats(&self) -> Option<GridStats> {
        self.grid.as_ref().map(|g| g.stats())
    }

    /// Whether the narrow-band grid (if any) answers a query at `q` without
    /// the tree.
    pub fn grid_covers(&self, q: &Vector3<f64>) -> bool {
        self.grid.as_ref().is_some_and(|g| g.covers(&[q[0], q[1], q[2]]))
    }

    /// Number of kept points flagged as rim points.
    pub fn num_boundary(&self) -> usize {
        self.by_original.iter().filter(|&&pos| self.planes[pos as usize].boundary).count()
    }

    /// Kept points, their oriented normals and rim flags, in increasing order
    /// of the caller's indices.
    pub fn kept(&self) -> impl Iterator<Item = (u32, [f64; 3], [f64; 3], bool)> + '_ {
        self.by_original.iter().map(|&pos| {
            let pl = &self.planes[pos as usize];
            (self.tree.ids()[pos as usize], pl.p, pl.n, pl.boundary)
        })
    }

    /// Evaluates the distance function at `q` (the nearest-point match).
    pub fn query(&self, q: &Vector3<f64>) -> ScanMatch {
        let qa = [q[0], q[1], q[2]];
        let (i, d2) = match self.grid.as_ref().and_then(|g| g.nearest(&self.tree, &qa)) {
            Some(hit) => hit,
            None => self.tree.nearest(&qa).expect("a distance function keeps points"),
        };
        let pl = &self.planes[i];
        let n = to_v(&pl.n);
        let c = to_v(&pl.c);
        let p = to_v(&pl.p);
        let signed = n.dot(&(q - c));
        let dp = q - p;
        let tang = dp - n * n.dot(&dp);
        ScanMatch {
            point: self.tree.ids()[i],
            signed,
            euclidean: d2.max(0.0).sqrt(),
            normal: n,
            at_boundary: pl.boundary,
            off_surface: tang.norm() > self.max_tangential_factor * pl.radius,
            line_of_sight: false,
        }
    }

    /// The match along `q`'s camera ray, the line-of-sight fallback for a
    /// query whose nearest-point match is unusable: `None` when the fallback
    /// is off, or when the decoded point of `q`'s pixel is missing, beyond the
    /// fallback's limits, or (given the query's surface `normal`, oriented
    /// toward the camera) turned away from it by more than the limit.
    /// `euclidean` is passed through: the distance to the nearest point, for
    /// callers that gate on it.
    pub fn query_along_ray(
        &self,
        q: &Vector3<f64>,
        euclidean: f64,
        normal: Option<&Vector3<f64>>,
    ) -> Option<ScanMatch> {
        let sight = self.sight.as_ref()?;
        let h = sight.hit(q, |id| self.planes[id as usize].p)?;
        if let Some(n) = normal {
            // Both normals toward the camera (the planes' already are).
            let n = if n.dot(q) > 0.0 { -n } else { *n };
            let pn = to_v(&self.planes[h.id as usize].n);
            if n.dot(&pn) < sight.min_normal_cos() * n.norm() {
                return None;
            }
        }
        Some(ScanMatch {
            point: self.tree.ids()[h.id as usize],
            signed: h.gap,
            euclidean,
            normal: -h.dir,
            at_boundary: false,
            off_surface: false,
            line_of_sight: true,
        })
    }

    /// The nearest-point match at `q`, or, when that is unusable and the
    /// line-of-sight fallback gives a match along `q`'s ray
    /// ([`query_along_ray`](Self::query_along_ray), with the query's surface
    /// `normal`), that one.
    pub fn query_or_along_ray(&self, q: &Vector3<f64>, normal: &Vector3<f64>) -> ScanMatch {
        let m = self.query(q);
        if m.usable() {
            return m;
        }
        self.query_along_ray(q, m.euclidean, Some(normal)).unwrap_or(m)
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

/// Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix
/// given by its upper triangle `[a00, a01, a02, a11, a12, a22]`.
///
/// Closed form: the eigenvalues of the matrix scaled by its largest entry
/// from the trigonometric solution of the characteristic cubic, the smallest
/// polished by two Newton steps on `det(A - l I)` (the trigonometric form
/// loses half the digits when the two largest eigenvalues are close, as they
/// are for a round surface patch), then the eigenvector as the longest cross
/// product of two rows of `A - l I`. When the smallest eigenvalue is double
/// (a degenerate, line-like neighbourhood) any unit vector orthogonal to the
/// largest eigenvalue's eigenvector is an answer; when all three are equal,
/// `(0, 0, -1)`.
fn smallest_eigenvector(m: &[f64; 6]) -> Vector3<f64> {
    let fallback = Vector3::new(0.0, 0.0, -1.0);
    let scale = m.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return fallback;
    }
    let [a00, a01, a02, a11, a12, a22] = m.map(|v| v / scale);
    let q = (a00 + a11 + a22) / 3.0;
    let (b00, b11, b22) = (a00 - q, a11 - q, a22 - q);
    let off2 = a01 * a01 + a02 * a02 + a12 * a12;
    let p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off2) / 6.0;
    if p2 <= 1e-30 {
        return fallback;
    }
    let p = p2.sqrt();
    let det_b = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02);
    let r = (det_b / (2.0 * p2 * p)).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let mut lam = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let lmax = q + 2.0 * p * phi.cos();
    // Newton on f(l) = det(A - l I) = -l^3 + t l^2 - s l + d.
    let t = a00 + a11 + a22;
    let s = a00 * a11 - a01 * a01 + a00 * a22 - a02 * a02 + a11 * a22 - a12 * a12;
    let d = a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02) + a02 * (a01 * a12 - a11 * a02);
    for _ in 0..2 {
        let f = ((-lam + t) * lam - s) * lam + d;
        let df = (-3.0 * lam + 2.0 * t) * lam - s;
        if df.abs() > 0.0 {
            let step = f / df;
            if step.is_finite() {
                lam -= step;
            }
        }
    }
    let eigvec = |l: f64| -> (Vector3<f64>, f64) {
        let r0 = Vector3::new(a00 - l, a01, a02);
        let r1 = Vector3::new(a01, a11 - l, a12);
        let r2 = Vector3::new(a02, a12, a22 - l);
        let cands = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)];
        let mut best = cands[0];
        let mut bn = best.norm_squared();
        for c in &cands[1..] {
            let cn = c.norm_squared();
            if cn > bn {
                best = *c;
                bn = cn;
            }
        }
        (best, bn)
    };
    let (v, vn) = eigvec(lam);
    // Rows of A - l I have entries up to ~1 (the matrix is scaled); a cross
    // product this short means a rank-1 A - l I, i.e. a double eigenvalue.
    if vn > 1e-24 && vn.is_finite() {
        return v / vn.sqrt();
    }
    let (u, un) = eigvec(lmax);
    if !(un > 1e-24 && un.is_finite()) {
        return fallback;
    }
    let u = u / un.sqrt();
    // Any unit vector orthogonal to u: cross with the axis least aligned.
    let ax = if u[0].abs() <= u[1].abs() && u[0].abs() <= u[2].abs() {
        Vector3::x()
    } else if u[1].abs() <= u[2].abs() {
        Vector3::y()
    } else {
        Vector3::z()
    };
    u.cross(&ax).normalize()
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
