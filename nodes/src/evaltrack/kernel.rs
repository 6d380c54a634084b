//! Correspondence drift and surface distance of a tracked mesh sequence against a truth
//! mesh sequence of another topology.
//!
//! At the first frame every tracked vertex is anchored to its closest point on the truth
//! surface, kept as a truth triangle and barycentric coordinates. At a later frame the
//! anchored point moves with the truth (same triangle, same coordinates on the deformed
//! truth), so the distance between it and the tracked vertex measures how far the
//! tracker's correspondence slid, not only whether it stayed on the surface. The surface
//! distance (tracked vertex to the closest truth point of the same instant) is reported
//! beside it.
//!
//! The drift of a frame includes the vertex's distance from its anchor at the first
//! frame: the error of the registration the tracker started from. The drift change
//! removes it: the first frame's offset from the anchor, written in the anchor
//! triangle's orthonormal frame, is carried by that triangle's frame to every later
//! frame and added to the anchored point, so a vertex that keeps its offset on the
//! deforming surface has none (and every vertex has none at the first frame).

use rayon::prelude::*;

use crate::evaldepth::kernel::{barycentric, EvalError, MeshBvh};
use crate::register::kernel::distance::KdTree;

/// Where a tracked vertex sits on the truth surface at the first frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Anchor {
    /// Truth triangle (index into the truth face list).
    pub triangle: u32,
    /// Barycentric coordinates on it.
    pub bary: [f64; 3],
    /// Distance from the vertex to that point at the first frame (mm).
    pub distance: f64,
    /// The vertex minus that point at the first frame, in the triangle's frame
    /// ([`triangle_frame`]: along its first edge, across it, along its normal).
    pub offset: [f64; 3],
    /// Whether the vertex counts: its anchor lies on a truth triangle of the face region
    /// that faces the camera.
    pub evaluated: bool,
}

impl Anchor {
    /// The anchored point on a truth mesh of the same topology (any frame).
    pub fn point(&self, truth: &[[f64; 3]], faces: &[[u32; 3]]) -> [f64; 3] {
        let t = faces[self.triangle as usize].map(|k| truth[k as usize]);
        let w = self.bary;
        [0, 1, 2].map(|c| w[0] * t[0][c] + w[1] * t[1][c] + w[2] * t[2][c])
    }

    /// The anchored point `q` ([`Anchor::point`] on `truth`) plus the first frame's
    /// offset carried by the triangle's frame there: where the vertex would be had it
    /// kept its offset on the surface.
    pub fn carried(&self, q: [f64; 3], truth: &[[f64; 3]], faces: &[[u32; 3]]) -> [f64; 3] {
        let [a, b, c] = faces[self.triangle as usize].map(|k| truth[k as usize]);
        let f = triangle_frame(a, b, c);
        let o = self.offset;
        [0, 1, 2].map(|k| q[k] + o[0] * f[0][k] + o[1] * f[1][k] + o[2] * f[2][k])
    }
}

/// Orthonormal frame of triangle (a, b, c): the unit first edge, the unit vector across
/// it in the triangle's plane, and the unit normal ((b - a) x (c - a) direction). A
/// degenerate triangle gets the camera axes (its offset is then carried unrotated).
pub fn triangle_frame(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> [[f64; 3]; 3] {
    let e = sub(b, a);
    let n = cross(e, sub(c, a));
    let (le, ln) = (norm(e), norm(n));
    if le < 1e-12 || ln < 1e-12 * le * le {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let e1 = e.map(|x| x / le);
    let n = n.map(|x| x / ln);
    [e1, cross(n, e1), n]
}

/// Parameters of [`anchor`].
#[derive(Clone, Debug, PartialEq)]
pub struct AnchorParams {
    /// Truth vertices `0..face_vertices` are the face region; a triangle belongs to it
    /// when all three of its vertices do (`usize::MAX`: every triangle).
    pub face_vertices: usize,
    /// Camera centre (the origin of the camera frame): a triangle faces the camera when
    /// its outward normal points toward it.
    pub camera: [f64; 3],
}

impl Default for AnchorParams {
    fn default() -> Self {
        AnchorParams { face_vertices: usize::MAX, camera: [0.0; 3] }
    }
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

fn check_mesh(what: &str, v: &[[f64; 3]]) -> Result<(), EvalError> {
    match v.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
        Some(i) => Err(EvalError::BadMesh(format!("{what}: vertex {i} is not finite"))),
        None => Ok(()),
    }
}

/// Anchors every tracked vertex of the first frame on the truth surface.
pub fn anchor(
    tracked: &[[f64; 3]],
    truth: &[[f64; 3]],
    faces: &[[u32; 3]],
    params: &AnchorParams,
) -> Result<Vec<Anchor>, EvalError> {
    let bvh = MeshBvh::new(truth, faces)?;
    anchor_on(&bvh, &facing_triangles(truth, faces, params), tracked, truth, faces)
}

/// Which truth triangles count for anchoring: inside the face region and facing the
/// camera (see [`AnchorParams`]).
pub fn facing_triangles(truth: &[[f64; 3]], faces: &[[u32; 3]], params: &AnchorParams) -> Vec<bool> {
    faces
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| truth[i as usize]);
            let n = cross(sub(b, a), sub(c, a));
            let centre = [(a[0] + b[0] + c[0]) / 3.0, (a[1] + b[1] + c[1]) / 3.0, (a[2] + b[2] + c[2]) / 3.0];
            let in_face = t.iter().all(|&i| (i as usize) < params.face_vertices);
            in_face && dot(n, sub(params.camera, centre)) > 0.0
        })
        .collect()
}

/// [`anchor`] with the truth's search structure and [`facing_triangles`] built once by
/// the caller (for repeated anchoring on the same truth, e.g. inside an alignment).
pub fn anchor_on(
    bvh: &MeshBvh,
    facing: &[bool],
    tracked: &[[f64; 3]],
    truth: &[[f64; 3]],
    faces: &[[u32; 3]],
) -> Result<Vec<Anchor>, EvalError> {
    check_mesh("tracked mesh", tracked)?;
    Ok(tracked
        .par_iter()
        .map(|&p| {
            let (ti, q, d2) = bvh.closest_on_face(p);
            let [a, b, c] = faces[ti].map(|i| truth[i as usize]);
            let f = triangle_frame(a, b, c);
            let d = sub(p, q);
            Anchor {
                triangle: ti as u32,
                bary: barycentric(q, a, b, c),
                distance: d2.sqrt(),
                offset: f.map(|axis| dot(d, axis)),
                evaluated: facing[ti],
            }
        })
        .collect())
}

/// Restricts the evaluation to vertices whose anchor (at the first frame) lies within
/// `radius` mm of a point of `scan`, the first frame's decoded points: what the capture
/// measured. A single view cannot register the surface it did not see (the far cheek, a
/// projector shadow beside the nose), so those vertices are only extrapolated by the fit.
/// Returns how many evaluated vertices were dropped.
pub fn restrict_to_observed(
    anchors: &mut [Anchor],
    truth: &[[f64; 3]],
    faces: &[[u32; 3]],
    scan: &[[f64; 3]],
    radius: f64,
) -> Result<usize, EvalError> {
    if scan.is_empty() {
        return Err(EvalError::Length("no decoded points in the first frame".into()));
    }
    let tree = KdTree::new(scan);
    let r2 = radius * radius;
    let drop: Vec<bool> = anchors
        .par_iter()
        .map(|a| {
            if !a.evaluated {
                return false;
            }
            let q = a.point(truth, faces);
            tree.nearest(&q).is_some_and(|(_, d2)| d2 > r2)
        })
        .collect();
    let mut n = 0;
    for (a, d) in anchors.iter_mut().zip(drop) {
        if d {
            a.evaluated = false;
            n += 1;
        }
    }
    Ok(n)
}

/// Errors of one frame over the evaluated vertices.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameErrors {
    pub vertices: usize,
    pub drift_mean: f64,
    pub drift_p95: f64,
    pub drift_max: f64,
    pub surface_mean: f64,
    pub surface_p95: f64,
    pub surface_p99: f64,
    /// Drift change (see the module doc): mean, 95th percentile, max.
    pub change_mean: f64,
    pub change_p95: f64,
    pub change_max: f64,
}

/// The `q`-quantile (0..1) of a sorted slice by the nearest-rank rule (0 when empty).
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let k = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[k - 1]
}

/// Drift and surface distance of one tracked frame against the truth of the same instant.
pub fn frame_errors(
    tracked: &[[f64; 3]],
    truth: &[[f64; 3]],
    faces: &[[u32; 3]],
    anchors: &[Anchor],
) -> Result<FrameErrors, EvalError> {
    frame_errors_with(tracked, truth, faces, anchors, None)
}

/// [`frame_errors`] with the truth's hierarchy refitted from `template` (built on
/// another frame of the same truth topology) instead of built anew. Same results.
pub fn frame_errors_with(
    tracked: &[[f64; 3]],
    truth: &[[f64; 3]],
    faces: &[[u32; 3]],
    anchors: &[Anchor],
    template: Option<&MeshBvh>,
) -> Result<FrameErrors, EvalError> {
    if tracked.len() != anchors.len() {
        return Err(EvalError::Length(format!(
            "the tracked frame has {} vertices, the first frame had {}",
            tracked.len(),
            anchors.len()
        )));
    }
    check_mesh("tracked mesh", tracked)?;
    let bvh = match template {
        Some(t) => t.refit(truth, faces)?,
        None => MeshBvh::new(truth, faces)?,
    };
    let idx: Vec<usize> = (0..tracked.len()).filter(|&i| anchors[i].evaluated).collect();
    let errs: Vec<(f64, f64, f64)> = idx
        .par_iter()
        .map(|&i| {
            let q = anchors[i].point(truth, faces);
            let p = tracked[i];
            let drift = norm(sub(p, q));
            let change = norm(sub(p, anchors[i].carried(q, truth, faces)));
            // The anchored point lies on the truth surface, so the drift bounds the
            // surface distance.
            (drift, bvh.distance_within(p, drift), change)
        })
        .collect();
    let sorted = |g: fn(&(f64, f64, f64)) -> f64| {
        let mut v: Vec<f64> = errs.iter().map(g).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let (drift, surf, change) = (sorted(|e| e.0), sorted(|e| e.1), sorted(|e| e.2));
    let mean = |v: &[f64]| if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 };
    Ok(FrameErrors {
        vertices: idx.len(),
        drift_mean: mean(&drift),
        drift_p95: quantile(&drift, 0.95),
        drift_max: drift.last().copied().unwrap_or(0.0),
        surface_mean: mean(&surf),
        surface_p95: quantile(&surf, 0.95),
        surface_p99: quantile(&surf, 0.99),
        change_mean: mean(&change),
        change_p95: quantile(&change, 0.95),
        change_max: change.last().copied().unwrap_or(0.0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    impl FrameErrors {
        fn surface_max_is_zero(&self) -> bool {
            self.surface_p99 < 1e-9
        }
    }

    /// A flat grid mesh in the plane z = depth, facing the camera at the origin.
    fn grid(n: usize, step: f64, depth: f64) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let mut v = Vec::new();
        for j in 0..n {
            for i in 0..n {
                v.push([i as f64 * step - 50.0, j as f64 * step - 50.0, depth]);
            }
        }
        let mut f = Vec::new();
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                let a = (j * n + i) as u32;
                let (b, c, d) = (a + 1, a + n as u32, a + n as u32 + 1);
                // (c - a) x (b - a) = +y x +x = -z: the outward normal points at the camera.
                f.push([a, c, b]);
                f.push([b, c, d]);
            }
        }
        (v, f)
    }

    #[test]
    fn a_rigidly_moved_copy_has_zero_drift_and_a_sliding_one_does_not() {
        let (truth0, faces) = grid(21, 5.0, 600.0);
        let tracked0: Vec<[f64; 3]> = truth0
            .iter()
            .step_by(3)
            .filter(|p| p[0].abs() < 45.0 && p[1].abs() < 45.0)
            .map(|p| [p[0] + 0.7, p[1] - 0.3, p[2]])
            .collect();
        let anchors = anchor(&tracked0, &truth0, &faces, &AnchorParams::default()).unwrap();
        assert!(anchors.iter().all(|a| a.evaluated && a.distance < 1e-9));
        // The truth moves by a translation; the tracker follows exactly.
        let shift = [3.0, -2.0, 10.0];
        let truth1: Vec<[f64; 3]> =
            truth0.iter().map(|p| [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]]).collect();
        let follow: Vec<[f64; 3]> =
            tracked0.iter().map(|p| [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]]).collect();
        let e = frame_errors(&follow, &truth1, &faces, &anchors).unwrap();
        assert!(e.drift_max < 1e-9 && e.surface_p99 < 1e-9, "{e:?}");
        // A tracker that stays on the surface but slides 0.5 mm sideways: the surface
        // distance cannot see it, the drift does, exactly.
        let slide: Vec<[f64; 3]> = follow.iter().map(|p| [p[0] + 0.5, p[1], p[2]]).collect();
        let e = frame_errors(&slide, &truth1, &faces, &anchors).unwrap();
        assert!(e.surface_max_is_zero(), "{e:?}");
        assert!((e.drift_mean - 0.5).abs() < 1e-9 && (e.drift_max - 0.5).abs() < 1e-9, "{e:?}");
    }

    #[test]
    fn the_drift_change_removes_the_first_frames_offset_and_keeps_what_moved() {
        let (truth0, faces) = grid(21, 5.0, 600.0);
        // Vertices 2 mm in front of the truth (an offset the registration left): their
        // first-frame drift is that offset, their change 0.
        let tracked0: Vec<[f64; 3]> = truth0
            .iter()
            .step_by(3)
            .filter(|p| p[0].abs() < 40.0 && p[1].abs() < 40.0)
            .map(|p| [p[0] + 0.7, p[1] - 0.3, p[2] - 2.0])
            .collect();
        let anchors = anchor(&tracked0, &truth0, &faces, &AnchorParams::default()).unwrap();
        let e0 = frame_errors(&tracked0, &truth0, &faces, &anchors).unwrap();
        assert!((e0.drift_mean - 2.0).abs() < 1e-9 && e0.change_max < 1e-9, "{e0:?}");
        // Head motion: 10 degrees about a tilted axis and 20 mm; the tracker keeps every
        // vertex's offset on the moving surface. The drift stays 2 mm, the change is 0.
        let (ax, th) = ([0.3f64, 0.9, 0.3], 10f64.to_radians());
        let l = norm(ax);
        let k = ax.map(|x| x / l);
        let rot = |p: [f64; 3]| {
            let (c, s) = (th.cos(), th.sin());
            let kxp = cross(k, p);
            let kp = dot(k, p);
            [0, 1, 2].map(|i| p[i] * c + kxp[i] * s + k[i] * kp * (1.0 - c) + [20.0, -5.0, 8.0][i])
        };
        let truth1: Vec<[f64; 3]> = truth0.iter().map(|&p| rot(p)).collect();
        let follow: Vec<[f64; 3]> = tracked0.iter().map(|&p| rot(p)).collect();
        let e = frame_errors(&follow, &truth1, &faces, &anchors).unwrap();
        assert!((e.drift_max - 2.0).abs() < 1e-9 && (e.drift_mean - 2.0).abs() < 1e-9, "{e:?}");
        assert!(e.change_max < 1e-9, "{e:?}");
        // The same motion plus a 0.5 mm slide of every vertex: the change is the slide.
        let d = sub(rot([0.5, 0.0, 0.0]), rot([0.0, 0.0, 0.0]));
        let slid: Vec<[f64; 3]> = follow.iter().map(|p| [p[0] + d[0], p[1] + d[1], p[2] + d[2]]).collect();
        let e = frame_errors(&slid, &truth1, &faces, &anchors).unwrap();
        assert!((e.change_mean - 0.5).abs() < 1e-9 && (e.change_max - 0.5).abs() < 1e-9, "{e:?}");
    }

    #[test]
    fn drift_follows_a_non_rigid_truth_through_barycentric_anchors() {
        let (truth0, faces) = grid(11, 10.0, 500.0);
        let tracked0 = vec![[1.3, 2.9, 500.0], [-17.0, 8.0, 500.0], [33.3, -41.1, 500.0]];
        let anchors = anchor(&tracked0, &truth0, &faces, &AnchorParams::default()).unwrap();
        // Truth deformed by a linear map (exactly representable per triangle).
        let warp = |p: [f64; 3]| [1.1 * p[0] + 0.2 * p[1], 0.9 * p[1], p[2] + 0.05 * p[0]];
        let truth1: Vec<[f64; 3]> = truth0.iter().map(|&p| warp(p)).collect();
        let tracked1: Vec<[f64; 3]> = tracked0.iter().map(|&p| warp(p)).collect();
        let e = frame_errors(&tracked1, &truth1, &faces, &anchors).unwrap();
        assert!(e.drift_max < 1e-9, "{e:?}");
    }

    #[test]
    fn back_facing_and_non_face_triangles_are_not_evaluated() {
        let (truth0, mut faces) = grid(5, 10.0, 500.0);
        for f in faces.iter_mut() {
            f.swap(1, 2);
        }
        let anchors = anchor(&[[0.0, 0.0, 500.0]], &truth0, &faces, &AnchorParams::default()).unwrap();
        assert!(!anchors[0].evaluated);
        let (truth0, faces) = grid(5, 10.0, 500.0);
        let p = AnchorParams { face_vertices: 3, ..AnchorParams::default() };
        let anchors = anchor(&[[0.0, 0.0, 500.0]], &truth0, &faces, &p).unwrap();
        assert!(!anchors[0].evaluated);
    }

    #[test]
    fn unobserved_anchors_are_dropped() {
        let (truth0, faces) = grid(11, 10.0, 500.0);
        let tracked0 = vec![[1.0, 1.0, 500.0], [40.0, 40.0, 500.0]];
        let mut anchors = anchor(&tracked0, &truth0, &faces, &AnchorParams::default()).unwrap();
        // The scan saw only the left half of the plane.
        let scan: Vec<[f64; 3]> =
            (0..200).map(|i| [-50.0 + (i % 20) as f64 * 3.0, -50.0 + (i / 20) as f64 * 10.0, 500.0]).collect();
        let dropped = restrict_to_observed(&mut anchors, &truth0, &faces, &scan, 5.0).unwrap();
        assert_eq!(dropped, 1);
        assert!(anchors[0].evaluated && !anchors[1].evaluated);
    }

    #[test]
    fn bad_input_is_an_error() {
        let (truth0, faces) = grid(5, 10.0, 500.0);
        assert!(anchor(&[[f64::NAN, 0.0, 0.0]], &truth0, &faces, &AnchorParams::default()).is_err());
        let anchors = anchor(&[[0.0, 0.0, 500.0]], &truth0, &faces, &AnchorParams::default()).unwrap();
        assert!(matches!(frame_errors(&[], &truth0, &faces, &anchors), Err(EvalError::Length(_))));
    }

    #[test]
    fn quantiles_by_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.95), 95.0);
        assert_eq!(quantile(&v, 1.0), 100.0);
        assert_eq!(quantile(&[], 0.5), 0.0);
    }
}
