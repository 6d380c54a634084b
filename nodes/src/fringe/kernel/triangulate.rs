//! Camera ray / projector column-plane triangulation.
//!
//! A camera pixel (u, v) is undistorted (OpenCV model, inverted by `rig::Camera::undistort`)
//! to normalised coordinates (x_n, y_n), giving the ray `X = s (x_n, y_n, 1)` from the
//! camera centre. The projector column c is the plane `(r1 - a r3) . X + (t1 - a t3) = 0`
//! with `a = (c - cx_p) / fx_p`, r1, r3 the first and third rows of R and t1, t3 of t
//! (`X_p = R X_c + t`). Hence `s = (a t3 - t1) / (r1.r - a r3.r)` with `r = (x_n, y_n, 1)`;
//! the camera-frame depth z equals s. [`Triangulator`] caches the undistorted ray per
//! pixel and forms `r1.r` and `r3.r` from it (two dot products, cheaper than reading
//! them from a second per-pixel table: a decode is bound by memory traffic), so a point
//! costs a handful of flops.

use rayon::prelude::*;

use super::error::DecodeError;
use crate::rig::{Camera, Projector, Rig};

/// Smallest |denominator| accepted: below it the ray is (nearly) parallel to the plane.
const MIN_DEN: f64 = 1e-9;

/// Intersects the camera ray through distorted pixel `uv` with the plane of projector
/// column `column`. Returns `None` when the ray is parallel to the plane or the point is
/// behind the camera or the projector.
pub fn triangulate(camera: &Camera, projector: &Projector, uv: [f64; 2], column: f64) -> Option<[f64; 3]> {
    let n = camera.undistort(uv);
    intersect(projector, n, column)
}

fn intersect(projector: &Projector, n: [f64; 2], column: f64) -> Option<[f64; 3]> {
    let r = &projector.rotation;
    let t = &projector.translation;
    let ray = [n[0], n[1], 1.0];
    let p1 = r[0][0] * ray[0] + r[0][1] * ray[1] + r[0][2];
    let p3 = r[2][0] * ray[0] + r[2][1] * ray[1] + r[2][2];
    let a = (column - projector.cx) / projector.fx;
    solve(p1, p3, t[0], t[2], a).map(|s| [s * n[0], s * n[1], s])
}

#[inline]
fn solve(p1: f64, p3: f64, t1: f64, t3: f64, a: f64) -> Option<f64> {
    let (s, ok) = solve_flag(p1, p3, t1, t3, a);
    ok.then_some(s)
}

/// [`solve`] without branches (for loops that vectorise): the depth and whether it is
/// valid.
#[inline(always)]
fn solve_flag(p1: f64, p3: f64, t1: f64, t3: f64, a: f64) -> (f64, bool) {
    let den = p1 - a * p3;
    let s = (a * t3 - t1) / den;
    // A plane (nearly) parallel to the ray gives none; else in front of the camera and
    // of the projector.
    let ok = !den.is_nan() & (den.abs() > MIN_DEN) & s.is_finite() & (s > 0.0) & (s * p3 + t3 > 0.0);
    (s, ok)
}

/// Per-pixel cache of undistorted rays for one calibration.
#[derive(Clone, Debug)]
pub struct Triangulator {
    pub width: usize,
    pub height: usize,
    /// Normalised undistorted (x_n, y_n) per pixel.
    rays: Vec<[f64; 2]>,
    /// The first and third rows of the projector's rotation.
    r1: [f64; 3],
    r3: [f64; 3],
    t1: f64,
    t3: f64,
    cx: f64,
    inv_fx: f64,
}

impl Triangulator {
    /// Builds the ray table on the caller's rayon pool.
    pub fn new(rig: &Rig) -> Result<Self, DecodeError> {
        let cam = &rig.camera;
        let pr = &rig.projector;
        let finite = [cam.fx, cam.fy, cam.cx, cam.cy, pr.fx, pr.fy, pr.cx, pr.cy]
            .iter()
            .chain(cam.distortion.iter())
            .chain(pr.rotation.iter().flatten())
            .chain(pr.translation.iter())
            .all(|x| x.is_finite());
        if !finite || cam.fx == 0.0 || cam.fy == 0.0 || pr.fx == 0.0 || pr.fy == 0.0 {
            return Err(DecodeError::BadCalibration(
                "camera and projector intrinsics and pose must be finite with non-zero focal lengths".into(),
            ));
        }
        if cam.width == 0 || cam.height == 0 || pr.width == 0 || pr.height == 0 {
            return Err(DecodeError::BadCalibration("camera and projector sizes must be positive".into()));
        }
        let (w, h) = (cam.width as usize, cam.height as usize);
        let rays: Vec<[f64; 2]> = (0..w * h)
            .into_par_iter()
            .with_min_len(1024)
            .map(|p| {
                let n = cam.undistort([(p % w) as f64, (p / w) as f64]);
                if n[0].is_finite() && n[1].is_finite() {
                    n
                } else {
                    [f64::NAN, f64::NAN]
                }
            })
            .collect();
        Ok(Triangulator {
            width: w,
            height: h,
            rays,
            r1: pr.rotation[0],
            r3: pr.rotation[2],
            t1: pr.translation[0],
            t3: pr.translation[2],
            cx: pr.cx,
            inv_fx: 1.0 / pr.fx,
        })
    }

    /// Camera-frame point of pixel index `p` (row-major) lit by projector column
    /// `column`, or `None` (see [`triangulate`]). A pixel whose ray could not be
    /// undistorted gives `None`.
    #[inline]
    pub fn point(&self, p: usize, column: f64) -> Option<[f64; 3]> {
        let (x, ok) = self.point_flag_with(self.rays[p], column);
        ok.then_some(x)
    }

    /// [`point`](Self::point) without branches, from a pixel's entry of
    /// [`rows`](Self::rows): the point and whether it is valid (the point is meaningless
    /// when not).
    #[inline(always)]
    pub fn point_flag_with(&self, ray: [f64; 2], column: f64) -> ([f64; 3], bool) {
        let (r1, r3) = (&self.r1, &self.r3);
        let p1 = r1[0] * ray[0] + r1[1] * ray[1] + r1[2];
        let p3 = r3[0] * ray[0] + r3[1] * ray[1] + r3[2];
        let a = (column - self.cx) * self.inv_fx;
        let (s, ok) = solve_flag(p1, p3, self.t1, self.t3, a);
        let x = [s * ray[0], s * ray[1], s];
        (x, ok & x[0].is_finite() & x[1].is_finite() & x[2].is_finite())
    }

    /// The cached rays of pixels `start .. start + len`.
    pub fn rows(&self, start: usize, len: usize) -> &[[f64; 2]] {
        &self.rays[start..start + len]
    }

    /// Normalised undistorted coordinates of pixel index `p`.
    pub fn ray(&self, p: usize) -> [f64; 2] {
        self.rays[p]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_point_pixel_column_point() {
        let rig = Rig::default_synthetic();
        let tri = Triangulator::new(&rig).unwrap();
        let mut worst: f64 = 0.0;
        for i in 0..200 {
            let x = [
                -100.0 + (i as f64 * 7.3) % 200.0,
                -90.0 + (i as f64 * 3.1) % 180.0,
                600.0 + (i as f64 * 11.7) % 250.0,
            ];
            let uv = rig.camera.project(x).unwrap();
            let col = rig.projector.project(x).unwrap()[0];
            let y = triangulate(&rig.camera, &rig.projector, uv, col).unwrap();
            let e = ((x[0] - y[0]).powi(2) + (x[1] - y[1]).powi(2) + (x[2] - y[2]).powi(2)).sqrt();
            worst = worst.max(e);
        }
        assert!(worst < 1e-6, "round trip error {worst} mm");
        // The cached path agrees with the direct one at pixel centres.
        for &p in &[0usize, 1000, 131_000, 262_143] {
            let uv = [(p % 512) as f64, (p / 512) as f64];
            let a = triangulate(&rig.camera, &rig.projector, uv, 500.0).unwrap();
            let b = tri.point(p, 500.0).unwrap();
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-9);
            }
            // And the point lies on the column plane.
            let (n, d) = rig.projector.column_plane(500.0);
            assert!((n[0] * b[0] + n[1] * b[1] + n[2] * b[2] + d).abs() < 1e-9);
        }
    }

    #[test]
    fn degenerate_geometry_gives_none() {
        let mut rig = Rig::default_synthetic();
        // Projector at the camera centre with the same orientation: every column plane
        // contains the camera centre, so rays either lie in it or meet it at s = 0.
        rig.projector.rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        rig.projector.translation = [0.0, 0.0, 0.0];
        let r = triangulate(&rig.camera, &rig.projector, [100.0, 100.0], 300.0);
        assert!(r.is_none());
        rig.camera.fx = f64::NAN;
        assert!(Triangulator::new(&rig).is_err());
    }
}
