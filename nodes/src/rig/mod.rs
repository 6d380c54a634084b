//! Pure geometry of the projector-camera rig of SPEC §4.
//!
//! Everything is in millimetres and f64. Positions are expressed in the camera frame
//! (OpenCV convention: x right, y down, z forward). The camera is a pinhole with the
//! OpenCV distortion model (k1, k2, p1, p2, k3); the projector is an inverse pinhole
//! camera without distortion, placed by `X_p = R X_c + t`. Pixel column i, row j has its
//! centre at image coordinates (u, v) = (i, j), for the camera and the projector alike.

use std::f64::consts::PI;

/// Pinhole camera with OpenCV lens distortion.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along u, pixels.
    pub fx: f64,
    /// Focal length along v, pixels.
    pub fy: f64,
    /// Principal point u, pixels.
    pub cx: f64,
    /// Principal point v, pixels.
    pub cy: f64,
    /// OpenCV distortion coefficients in the order k1, k2, p1, p2, k3.
    pub distortion: [f64; 5],
}

/// Projector: an inverse pinhole camera (no distortion) placed relative to the camera.
#[derive(Clone, Debug, PartialEq)]
pub struct Projector {
    /// Pattern width in projector pixels (fringes vary along this axis).
    pub width: u32,
    /// Pattern height in projector pixels.
    pub height: u32,
    /// Focal length along u, projector pixels.
    pub fx: f64,
    /// Focal length along v, projector pixels.
    pub fy: f64,
    /// Principal point u, projector pixels.
    pub cx: f64,
    /// Principal point v, projector pixels.
    pub cy: f64,
    /// Row-major rotation R of `X_p = R X_c + t`.
    pub rotation: [[f64; 3]; 3],
    /// Translation t of `X_p = R X_c + t`, millimetres.
    pub translation: [f64; 3],
}

/// Cross-shaped marker in which a fringe set shows no fringe (SPEC §4).
#[derive(Clone, Debug, PartialEq)]
pub struct Marker {
    /// Centre of the cross, projector pixels (u, v).
    pub center: [f64; 2],
    /// Arm length (full length of each bar), projector pixels.
    pub arm: f64,
    /// Arm width, projector pixels.
    pub width: f64,
}

/// One frequency set of phase-shifted fringe patterns.
#[derive(Clone, Debug, PartialEq)]
pub struct FringeSet {
    /// Projector pixels per fringe period, along projector columns.
    pub period: f64,
    /// Number of phase steps N.
    pub steps: u32,
    /// Optional cross marker giving the set its absolute phase.
    pub marker: Option<Marker>,
}

/// The whole calibration of a capture (SPEC §4 `calibration.toml`).
#[derive(Clone, Debug, PartialEq)]
pub struct Rig {
    /// The camera.
    pub camera: Camera,
    /// The projector.
    pub projector: Projector,
    /// Camera frame rate, images per second.
    pub camera_fps: f64,
    /// Meaningful bits of the stored images: values run 0..=2^bit_depth - 1.
    pub bit_depth: u32,
    /// Optional prior on the distance to the subject, millimetres.
    pub working_distance: Option<f64>,
    /// Fringe sets in capture order.
    pub fringes: Vec<FringeSet>,
}

fn mat_vec(m: &[[f64; 3]; 3], x: [f64; 3]) -> [f64; 3] {
    [
        m[0][0] * x[0] + m[0][1] * x[1] + m[0][2] * x[2],
        m[1][0] * x[0] + m[1][1] * x[1] + m[1][2] * x[2],
        m[2][0] * x[0] + m[2][1] * x[1] + m[2][2] * x[2],
    ]
}

fn mat_t_vec(m: &[[f64; 3]; 3], x: [f64; 3]) -> [f64; 3] {
    [
        m[0][0] * x[0] + m[1][0] * x[1] + m[2][0] * x[2],
        m[0][1] * x[0] + m[1][1] * x[1] + m[2][1] * x[2],
        m[0][2] * x[0] + m[1][2] * x[1] + m[2][2] * x[2],
    ]
}

impl Camera {
    /// Applies the OpenCV distortion model to normalised undistorted coordinates
    /// (x/z, y/z) and returns the distorted normalised coordinates.
    pub fn distort_normalized(&self, xy: [f64; 2]) -> [f64; 2] {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let (x, y) = (xy[0], xy[1]);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        [
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        ]
    }

    /// Jacobian of [`Camera::distort_normalized`] with respect to (x, y), row-major.
    fn distort_jacobian(&self, xy: [f64; 2]) -> [[f64; 2]; 2] {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let (x, y) = (xy[0], xy[1]);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        // d(radial)/d(r2)
        let dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2);
        let dxx = radial + x * dr * 2.0 * x + 2.0 * p1 * y + p2 * 6.0 * x;
        let dxy = x * dr * 2.0 * y + 2.0 * p1 * x + p2 * 2.0 * y;
        let dyx = y * dr * 2.0 * x + p1 * 2.0 * x + 2.0 * p2 * y;
        let dyy = radial + y * dr * 2.0 * y + p1 * 6.0 * y + 2.0 * p2 * x;
        [[dxx, dxy], [dyx, dyy]]
    }

    /// Camera-frame point -> distorted pixel (u, v); `None` if z <= 0.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        if p[2] <= 0.0 || !p.iter().all(|c| c.is_finite()) {
            return None;
        }
        let d = self.distort_normalized([p[0] / p[2], p[1] / p[2]]);
        Some([self.fx * d[0] + self.cx, self.fy * d[1] + self.cy])
    }

    /// Distorted pixel -> normalised undistorted coordinates (x/z, y/z).
    ///
    /// The OpenCV model is inverted by Newton's method on the 2x2 system, started from
    /// the distorted coordinates; it stops once the step falls below 1e-14 (the
    /// residual is then far below 1e-12). For the mild distortion of real lenses this
    /// converges in a handful of iterations; if Newton ever fails to reduce the
    /// residual the best iterate found is returned.
    pub fn undistort(&self, uv: [f64; 2]) -> [f64; 2] {
        let target = [(uv[0] - self.cx) / self.fx, (uv[1] - self.cy) / self.fy];
        if self.distortion.iter().all(|&c| c == 0.0) {
            return target;
        }
        let mut x = target;
        let mut best = x;
        let mut best_res = f64::INFINITY;
        for _ in 0..50 {
            let d = self.distort_normalized(x);
            let r = [d[0] - target[0], d[1] - target[1]];
            let res = r[0].abs().max(r[1].abs());
            if !res.is_finite() {
                break;
            }
            if res < best_res {
                best_res = res;
                best = x;
            }
            if res < 1e-15 {
                break;
            }
            let j = self.distort_jacobian(x);
            let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
            if det.abs() < 1e-300 || !det.is_finite() {
                break;
            }
            let sx = (j[1][1] * r[0] - j[0][1] * r[1]) / det;
            let sy = (-j[1][0] * r[0] + j[0][0] * r[1]) / det;
            x = [x[0] - sx, x[1] - sy];
            if sx.abs().max(sy.abs()) < 1e-16 {
                let d = self.distort_normalized(x);
                let res = (d[0] - target[0]).abs().max((d[1] - target[1]).abs());
                if res < best_res {
                    best = x;
                }
                break;
            }
        }
        best
    }

    /// Unit ray direction (camera frame) through a distorted pixel.
    pub fn ray(&self, uv: [f64; 2]) -> [f64; 3] {
        let n = self.undistort(uv);
        let len = (n[0] * n[0] + n[1] * n[1] + 1.0).sqrt();
        [n[0] / len, n[1] / len, 1.0 / len]
    }

    /// True when (u, v) lies within the image, pixel centres running 0..width-1 and
    /// 0..height-1 and each pixel extending half a pixel around its centre.
    pub fn contains(&self, uv: [f64; 2]) -> bool {
        uv[0] >= -0.5 && uv[1] >= -0.5 && uv[0] < self.width as f64 - 0.5 && uv[1] < self.height as f64 - 0.5
    }
}

impl Projector {
    /// Camera-frame point -> projector-frame point `R X_c + t`.
    pub fn to_projector_frame(&self, p_cam: [f64; 3]) -> [f64; 3] {
        let r = mat_vec(&self.rotation, p_cam);
        [r[0] + self.translation[0], r[1] + self.translation[1], r[2] + self.translation[2]]
    }

    /// Camera-frame point -> projector pixel (u, v) (no distortion); `None` if the
    /// point is not in front of the projector.
    pub fn project(&self, p_cam: [f64; 3]) -> Option<[f64; 2]> {
        let q = self.to_projector_frame(p_cam);
        if q[2] <= 0.0 || !q.iter().all(|c| c.is_finite()) {
            return None;
        }
        Some([self.fx * q[0] / q[2] + self.cx, self.fy * q[1] / q[2] + self.cy])
    }

    /// Projector centre in the camera frame, `-R^T t`.
    pub fn center_in_camera(&self) -> [f64; 3] {
        let c = mat_t_vec(&self.rotation, self.translation);
        [-c[0], -c[1], -c[2]]
    }

    /// Plane (n, d) with `n . X + d = 0` in the camera frame that contains every
    /// camera-frame point whose projector column is u. The normal n has unit length.
    ///
    /// In the projector frame the plane is `x - ((u - cx)/fx) z = 0`; it is mapped to
    /// the camera frame with `X_p = R X_c + t`.
    pub fn column_plane(&self, u: f64) -> ([f64; 3], f64) {
        let np = [1.0, 0.0, -(u - self.cx) / self.fx];
        let n = mat_t_vec(&self.rotation, np);
        let d = np[0] * self.translation[0] + np[1] * self.translation[1] + np[2] * self.translation[2];
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        ([n[0] / len, n[1] / len, n[2] / len], d / len)
    }

    /// True when (u, v) lies within the projector image (half-pixel border as for the
    /// camera).
    pub fn contains(&self, uv: [f64; 2]) -> bool {
        uv[0] >= -0.5 && uv[1] >= -0.5 && uv[0] < self.width as f64 - 0.5 && uv[1] < self.height as f64 - 0.5
    }
}

impl Marker {
    /// SPEC §4 cross: `|u-mu| <= w/2 && |v-mv| <= arm/2`, or
    /// `|v-mv| <= w/2 && |u-mu| <= arm/2`.
    pub fn contains(&self, u: f64, v: f64) -> bool {
        let du = (u - self.center[0]).abs();
        let dv = (v - self.center[1]).abs();
        let hw = self.width / 2.0;
        let ha = self.arm / 2.0;
        (du <= hw && dv <= ha) || (dv <= hw && du <= ha)
    }
}

impl FringeSet {
    /// Pattern intensity fraction of step k at projector (u, v), SPEC §4 model, given
    /// offset a and amplitude b: `a + b*cos(2 pi u/period + 2 pi k/N)`; the amplitude
    /// is zero inside the marker (the offset is kept).
    pub fn pattern(&self, k: u32, u: f64, v: f64, a: f64, b: f64) -> f64 {
        if let Some(m) = &self.marker {
            if m.contains(u, v) {
                return a;
            }
        }
        let n = self.steps.max(1) as f64;
        a + b * (2.0 * PI * u / self.period + 2.0 * PI * k as f64 / n).cos()
    }
}

impl Rig {
    /// Total number of patterns P over all sets (sum of steps).
    pub fn patterns_per_block(&self) -> usize {
        self.fringes.iter().map(|s| s.steps as usize).sum()
    }

    /// Position of set `s`'s first step in a pattern block (the steps of the sets
    /// before it).
    pub fn set_start(&self, s: usize) -> usize {
        self.fringes[..s].iter().map(|f| f.steps as usize).sum()
    }

    /// The set of the shortest period (the last of equal ones), whose phase a
    /// temporal decode triangulates; `None` without sets.
    pub fn finest_set(&self) -> Option<usize> {
        (0..self.fringes.len()).reduce(|b, s| if self.fringes[s].period <= self.fringes[b].period { s } else { b })
    }

    /// (set index, step index) of camera image number i: pattern (i mod P), ordered
    /// set by set, step by step. A rig without patterns returns (0, 0).
    pub fn pattern_of_image(&self, i: usize) -> (usize, u32) {
        let p = self.patterns_per_block();
        if p == 0 {
            return (0, 0);
        }
        let mut r = i % p;
        for (s, set) in self.fringes.iter().enumerate() {
            let n = set.steps as usize;
            if r < n {
                return (s, r as u32);
            }
            r -= n;
        }
        (0, 0)
    }

    /// Full-scale value of the stored images, `2^bit_depth - 1`.
    pub fn full_scale(&self) -> f64 {
        ((1u64 << self.bit_depth.min(16)) - 1) as f64
    }

    /// Default rig of the synthetic capture (issue 3). See API.md for the derivation.
    ///
    /// - Camera 512 x 512 at the origin, f = 1380 px, so that at the working distance
    ///   of 700 mm it sees 512 * 700 / 1380 = 259.7 mm square (0.507 mm per pixel),
    ///   with mild distortion (k1 = -0.08, k2 = 0.05, p1 = 3e-4, p2 = -2e-4).
    /// - Projector 1024 x 768 on the camera's right at x = 700 tan 25° = 326.4 mm,
    ///   toed in about the y axis so that its optical axis passes through the working
    ///   point (0, 0, 700): triangulation angle 25° there. Its distance to that point is
    ///   772.4 mm and f = 2430 px makes its 768 rows cover 244 mm there, so the
    ///   measurement area (overlap of both fields) is about 260 x 244 mm.
    /// - 120 images/s, 12 bits, one 3-step set of period 24 projector pixels with a
    ///   cross marker (arm 40, width 3) at the projector centre.
    pub fn default_synthetic() -> Rig {
        let angle = 25.0_f64.to_radians();
        let wd = 700.0;
        let (s, c) = angle.sin_cos();
        // Projector centre in the camera frame.
        let centre = [wd * angle.tan(), 0.0, 0.0];
        // Rows of R are the projector axes in camera coordinates: z toward the working
        // point, y shared with the camera, x = y cross z.
        let rotation = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]];
        let rc = mat_vec(&rotation, centre);
        let translation = [-rc[0], -rc[1], -rc[2]];
        Rig {
            camera: Camera {
                width: 512,
                height: 512,
                fx: 1380.0,
                fy: 1380.0,
                cx: 255.5,
                cy: 255.5,
                distortion: [-0.08, 0.05, 3e-4, -2e-4, 0.0],
            },
            projector: Projector {
                width: 1024,
                height: 768,
                fx: 2430.0,
                fy: 2430.0,
                cx: 511.5,
                cy: 383.5,
                rotation,
                translation,
            },
            camera_fps: 120.0,
            bit_depth: 12,
            working_distance: Some(wd),
            fringes: vec![FringeSet {
                period: 24.0,
                steps: 3,
                marker: Some(Marker { center: [511.5, 383.5], arm: 40.0, width: 3.0 }),
            }],
        }
    }
}

#[cfg(test)]
mod tests;
