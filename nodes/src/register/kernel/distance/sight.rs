//! Lines of sight: which decoded point the camera sees along a query's ray.
//!
//! A structured-light scan is a depth map: every decoded point is the first
//! surface the camera sees along its pixel's ray, so the space between the
//! camera centre and that point is empty. A model point that lies on the
//! ray of a decoded point, nearer the camera than it, is therefore in free
//! space, whatever its nearest neighbour in 3-D says. Where the scan has a
//! gap in 3-D (the steep walls of a concave crease such as the alar groove,
//! which the decoder drops at the depth step) but the crease's floor is
//! decoded, the nearest-point match of a model that bridges the crease is a
//! rim point, and registration learns nothing there; the ray match gives the
//! floor's depth. This is the free-space (visibility) constraint of
//! depth-map fusion (Curless and Levoy, SIGGRAPH 1996) and of projective
//! data association in depth-camera tracking (Newcombe et al., KinectFusion,
//! ISMAR 2011), used here as a fallback for matches the distance function
//! rejects.
//!
//! The index needs no calibration: points are in the camera frame (camera
//! centre at the origin, SPEC §3), so a point's ray is its direction
//! `(x/z, y/z)`. The angular pixel pitch is the median, over the points, of
//! the angle to the nearest other point's ray.

use super::kdtree::KdTree;
use nalgebra::Vector3;

/// Parameters of the line-of-sight fallback
/// ([`super::ScanDistanceParams::line_of_sight`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineOfSight {
    /// A query farther than this (mm) behind the decoded point on its ray is
    /// taken to be occluded, not matched (the camera cannot see it). Default
    /// 3 mm: the registration's inner clones sit 1.5 mm behind their surface
    /// sample and must stay matched when the surface reaches the data.
    pub behind: f64,
    /// A query farther than this (mm) in front of the decoded point on its
    /// ray is not matched (the gap to a surface far behind, such as the neck
    /// behind the chin's silhouette, says nothing about where the query's
    /// own surface is).
    pub max_gap: f64,
    /// A decoded point is on the query's ray when their directions differ by
    /// at most this many pixel pitches along each image axis. Default 0.5:
    /// the query's own pixel. Wider, a ray that grazes an occluding edge (the
    /// nose's side over the lip) picks up the far surface of the next pixel.
    pub radius_px: f64,
    /// The fallback also needs the query's surface normal (when the caller
    /// gives it) within this angle (degrees) of the decoded point's: at a
    /// silhouette the surface seen behind faces elsewhere. Default 45.
    pub max_normal_angle_deg: f64,
}

impl Default for LineOfSight {
    fn default() -> Self {
        Self { behind: 3.0, max_gap: 10.0, radius_px: 0.5, max_normal_angle_deg: 45.0 }
    }
}

impl LineOfSight {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<(), String> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !ok(self.behind) {
            return Err(format!("line of sight: behind must be > 0 mm, got {}", self.behind));
        }
        if !ok(self.max_gap) {
            return Err(format!("line of sight: max_gap must be > 0 mm, got {}", self.max_gap));
        }
        if !(ok(self.radius_px) && self.radius_px <= 3.0) {
            return Err(format!("line of sight: radius_px must be in (0, 3], got {}", self.radius_px));
        }
        if !(self.max_normal_angle_deg.is_finite() && (0.0..=180.0).contains(&self.max_normal_angle_deg)) {
            return Err(format!(
                "line of sight: max_normal_angle_deg must be in [0, 180], got {}",
                self.max_normal_angle_deg
            ));
        }
        Ok(())
    }
}

/// The points' rays, indexed by direction.
pub(super) struct Sight {
    /// Directions `(x/z, y/z)` in pixel pitches, as 3-D points with z = 0;
    /// ids are the callers' indices (positions in the distance function's
    /// tree).
    tree: KdTree,
    /// Angular pitch (radians, at the optical axis).
    pitch: f64,
    /// Cosine of `params.max_normal_angle_deg`.
    min_cos: f64,
    params: LineOfSight,
}

/// What the camera sees along a query's ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct RayHit {
    /// The caller's index of the decoded point.
    pub id: u32,
    /// Depth of the decoded point along the query's ray minus the query's
    /// distance from the camera (mm): positive when the query is in front.
    pub gap: f64,
    /// Unit direction of the query's ray (away from the camera).
    pub dir: Vector3<f64>,
}

impl Sight {
    /// Indexes `points` by their indices (the index keeps no copy of them:
    /// [`hit`](Self::hit) asks the caller for a point by index). Points with a
    /// non-finite coordinate (the caller's way to leave one out) or at or
    /// behind the camera plane are left out. `None` when fewer than two remain.
    pub(super) fn build(points: &[[f64; 3]], params: LineOfSight) -> Option<Self> {
        let ids: Vec<u32> = (0..points.len() as u32)
            .filter(|&i| points[i as usize].iter().all(|v| v.is_finite()) && points[i as usize][2] > 0.0)
            .collect();
        if ids.len() < 2 {
            return None;
        }
        let dirs: Vec<[f64; 3]> = ids
            .iter()
            .map(|&i| {
                let p = &points[i as usize];
                [p[0] / p[2], p[1] / p[2], 0.0]
            })
            .collect();
        // Pitch: median angle to the nearest other ray.
        let raw = KdTree::new(&dirs);
        let mut near: Vec<f64> = dirs
            .iter()
            .map(|d| {
                let mut out = [(0.0, 0usize); 2];
                raw.nearest_k(d, &mut out);
                out[1].0.sqrt()
            })
            .filter(|d| d.is_finite() && *d > 0.0)
            .collect();
        if near.is_empty() {
            return None;
        }
        let mid = near.len() / 2;
        near.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
        let pitch = near[mid];
        let scaled: Vec<[f64; 3]> = dirs.iter().map(|d| [d[0] / pitch, d[1] / pitch, 0.0]).collect();
        let tree = KdTree::with_ids(&scaled, ids);
        let min_cos = params.max_normal_angle_deg.to_radians().cos();
        Some(Self { tree, pitch, min_cos, params })
    }

    /// Cosine of the largest angle between the query's normal and the decoded point's.
    pub(super) fn min_normal_cos(&self) -> f64 {
        self.min_cos
    }

    /// Angular pixel pitch (radians).
    #[cfg(test)]
    pub(super) fn pitch(&self) -> f64 {
        self.pitch
    }

    /// The decoded surface on `q`'s ray: among the points whose direction is
    /// within `radius_px` pitches of the ray's along both image axes (with
    /// the default, the point of `q`'s pixel), the one nearest the camera
    /// (the camera sees the nearest surface). `None` when no point is on the
    /// ray, or when `q` is more than `behind` behind it or more than `max_gap`
    /// in front. `point` gives an indexed point by its index.
    pub(super) fn hit(&self, q: &Vector3<f64>, point: impl Fn(u32) -> [f64; 3]) -> Option<RayHit> {
        if q[2].is_nan() || q[2] <= 0.0 {
            return None;
        }
        let a = [q[0] / q[2] / self.pitch, q[1] / q[2] / self.pitch, 0.0];
        let mut out = [(0.0, 0usize); 4];
        self.tree.nearest_k(&a, &mut out);
        // A little slack so that a ray through a pixel's edge finds it.
        let half = self.params.radius_px * (1.0 + 1e-9);
        let len = q.norm();
        let dir = q / len;
        let mut best: Option<(f64, u32)> = None;
        let pts = self.tree.points();
        for &(_, pos) in &out {
            if pos == usize::MAX || (pts[pos][0] - a[0]).abs() > half || (pts[pos][1] - a[1]).abs() > half {
                continue;
            }
            let id = self.tree.ids()[pos];
            let p = point(id);
            let t = dir[0] * p[0] + dir[1] * p[1] + dir[2] * p[2];
            if best.is_none_or(|(bt, _)| t < bt) {
                best = Some((t, id));
            }
        }
        let (t, id) = best?;
        let gap = t - len;
        (gap >= -self.params.behind && gap <= self.params.max_gap).then_some(RayHit { id, gap, dir })
    }
}
