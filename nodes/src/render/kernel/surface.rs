//! Ray-surface intersection: the `Surface` trait and its analytic and mesh
//! implementations.

use super::{MeshScene, RenderError};

/// The nearest intersection of a ray with a surface.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter: the hit point is `origin + t * dir` (mm when `dir` is a unit
    /// vector).
    pub t: f64,
    /// Unit geometric normal at the hit point (either orientation).
    pub normal: [f64; 3],
    /// Grey albedo at the hit point, in [0, 1].
    pub albedo: f64,
    /// Colour albedo at the hit point, each channel in [0, 1].
    pub rgb: [f64; 3],
}

/// Anything a camera or projector ray can hit.
pub trait Surface: Sync {
    /// Nearest hit with `t > t_min` along `origin + t dir`, or `None`.
    fn intersect(&self, origin: [f64; 3], dir: [f64; 3], t_min: f64) -> Option<Hit>;
}

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

pub(crate) fn normalize(a: [f64; 3]) -> [f64; 3] {
    let l = dot(a, a).sqrt();
    if l > 0.0 {
        [a[0] / l, a[1] / l, a[2] / l]
    } else {
        [0.0, 0.0, 1.0]
    }
}

/// An infinite plane of constant albedo.
#[derive(Clone, Debug, PartialEq)]
pub struct Plane {
    /// Any point of the plane, mm.
    pub point: [f64; 3],
    /// Normal of the plane (need not be unit).
    pub normal: [f64; 3],
    /// Grey albedo.
    pub albedo: f64,
}

impl Surface for Plane {
    fn intersect(&self, origin: [f64; 3], dir: [f64; 3], t_min: f64) -> Option<Hit> {
        let n = normalize(self.normal);
        let denom = dot(n, dir);
        if denom.abs() < 1e-12 {
            return None;
        }
        let t = dot(n, sub(self.point, origin)) / denom;
        (t > t_min && t.is_finite()).then_some(Hit { t, normal: n, albedo: self.albedo, rgb: [self.albedo; 3] })
    }
}

/// A sphere of constant albedo.
#[derive(Clone, Debug, PartialEq)]
pub struct Sphere {
    /// Centre, mm.
    pub center: [f64; 3],
    /// Radius, mm.
    pub radius: f64,
    /// Grey albedo.
    pub albedo: f64,
}

impl Surface for Sphere {
    fn intersect(&self, origin: [f64; 3], dir: [f64; 3], t_min: f64) -> Option<Hit> {
        // |o + t d - c|^2 = r^2 with a = d.d, b' = d.(o - c), c' = |o - c|^2 - r^2.
        let oc = sub(origin, self.center);
        let a = dot(dir, dir);
        let b = dot(dir, oc);
        let c = dot(oc, oc) - self.radius * self.radius;
        let disc = b * b - a * c;
        if disc.is_nan() || disc < 0.0 || a <= 0.0 {
            return None;
        }
        let sq = disc.sqrt();
        // Numerically stable pair of roots.
        let q = if b > 0.0 { -b - sq } else { -b + sq };
        let (mut t0, mut t1) = (q / a, if q != 0.0 { c / q } else { 0.0 });
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
        }
        let t = if t0 > t_min {
            t0
        } else if t1 > t_min {
            t1
        } else {
            return None;
        };
        let p = [origin[0] + t * dir[0], origin[1] + t * dir[1], origin[2] + t * dir[2]];
        Some(Hit { t, normal: normalize(sub(p, self.center)), albedo: self.albedo, rgb: [self.albedo; 3] })
    }
}

/// Möller–Trumbore ray-triangle intersection: (t, b1, b2) with the hit at
/// `(1 - b1 - b2) a + b1 b + b2 c`. Both sides of the triangle are hit.
#[inline]
pub(crate) fn ray_triangle(
    origin: [f64; 3],
    dir: [f64; 3],
    a: [f64; 3],
    b: [f64; 3],
    c: [f64; 3],
) -> Option<(f64, f64, f64)> {
    let e1 = sub(b, a);
    let e2 = sub(c, a);
    let p = cross(dir, e2);
    let det = dot(e1, p);
    if det.abs() < 1e-18 {
        return None;
    }
    let inv = 1.0 / det;
    let s = sub(origin, a);
    let b1 = dot(s, p) * inv;
    if !(-1e-12..=1.0 + 1e-12).contains(&b1) {
        return None;
    }
    let q = cross(s, e1);
    let b2 = dot(dir, q) * inv;
    if b2 < -1e-12 || b1 + b2 > 1.0 + 1e-12 {
        return None;
    }
    let t = dot(e2, q) * inv;
    t.is_finite().then_some((t, b1, b2))
}

/// A triangle mesh as a `Surface`, by brute force over all triangles behind a
/// bounding-box test. It is the reference the rasterising renderer is checked
/// against; use it for small meshes only (the fast path is `Renderer::trace_mesh`).
pub struct MeshSurface<'a> {
    scene: MeshScene<'a>,
    lo: [f64; 3],
    hi: [f64; 3],
}

impl<'a> MeshSurface<'a> {
    /// Wraps a validated mesh scene.
    pub fn new(scene: MeshScene<'a>) -> Result<Self, RenderError> {
        scene.validate()?;
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for v in scene.vertices {
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
        Ok(MeshSurface { scene, lo, hi })
    }

    fn hits_box(&self, o: [f64; 3], d: [f64; 3]) -> bool {
        let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
        for k in 0..3 {
            if d[k].abs() < 1e-300 {
                if o[k] < self.lo[k] || o[k] > self.hi[k] {
                    return false;
                }
            } else {
                let a = (self.lo[k] - o[k]) / d[k];
                let b = (self.hi[k] - o[k]) / d[k];
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
        }
        t1 >= t0 && t1 > 0.0
    }
}

impl Surface for MeshSurface<'_> {
    fn intersect(&self, origin: [f64; 3], dir: [f64; 3], t_min: f64) -> Option<Hit> {
        if !self.hits_box(origin, dir) {
            return None;
        }
        let mut best: Option<(f64, usize, f64, f64)> = None;
        for (fi, f) in self.scene.faces.iter().enumerate() {
            let v = self.scene.vertices;
            let (a, b, c) = (v[f[0] as usize], v[f[1] as usize], v[f[2] as usize]);
            if let Some((t, b1, b2)) = ray_triangle(origin, dir, a, b, c) {
                if t > t_min && best.is_none_or(|bst| t < bst.0) {
                    best = Some((t, fi, b1, b2));
                }
            }
        }
        best.map(|(t, fi, b1, b2)| self.scene.hit_at(t, fi, b1, b2))
    }
}
