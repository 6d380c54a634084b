//! Synthetic fringe captures of analytic surfaces (plane, sphere) rendered through the
//! rig with the image model of issue 3 (albedo x pattern + ambient, shot and read noise,
//! quantised to the rig's bit depth). A fixture for the tests and the benchmark, so the
//! decoder can be checked without the renderer crate; every pixel is point-sampled at
//! its centre.

use rayon::prelude::*;

use crate::rig::Rig;

/// An analytic test surface in the camera frame (mm).
#[derive(Clone, Copy, Debug)]
pub enum Surface {
    /// n . X + d = 0 with |n| = 1.
    Plane {
        n: [f64; 3],
        d: f64,
    },
    Sphere {
        c: [f64; 3],
        r: f64,
    },
}

impl Surface {
    /// First intersection of the ray t * dir (t > 0) from the camera centre.
    fn hit(&self, dir: [f64; 3]) -> Option<[f64; 3]> {
        let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        let t = match *self {
            Surface::Plane { n, d } => {
                let den = dot(n, dir);
                if den.abs() < 1e-12 {
                    return None;
                }
                -d / den
            }
            Surface::Sphere { c, r } => {
                let b = dot(dir, c);
                let disc = b * b - (dot(c, c) - r * r);
                if disc < 0.0 {
                    return None;
                }
                b - disc.sqrt()
            }
        };
        (t > 0.0).then(|| [t * dir[0], t * dir[1], t * dir[2]])
    }

    fn normal(&self, x: [f64; 3]) -> [f64; 3] {
        match *self {
            Surface::Plane { n, .. } => n,
            Surface::Sphere { c, r } => [(x[0] - c[0]) / r, (x[1] - c[1]) / r, (x[2] - c[2]) / r],
        }
    }

    /// Unsigned distance of a point to the surface.
    pub fn distance(&self, x: [f64; 3]) -> f64 {
        match *self {
            Surface::Plane { n, d } => (n[0] * x[0] + n[1] * x[1] + n[2] * x[2] + d).abs(),
            Surface::Sphere { c, r } => {
                (((x[0] - c[0]).powi(2) + (x[1] - c[1]).powi(2) + (x[2] - c[2]).powi(2)).sqrt() - r).abs()
            }
        }
    }
}

/// Image model of issue 3: albedo x pattern + ambient, optional shot and read noise,
/// quantised to the rig's bit depth.
#[derive(Clone, Debug)]
pub struct Scene {
    pub surface: Surface,
    pub a: f64,
    pub b: f64,
    pub ambient: f64,
    pub albedo: f64,
    /// Read noise, fraction of full scale (0.003 by default in issue 3).
    pub read_noise: f64,
    /// Full well (electrons at full scale) for shot noise; 0 disables it.
    pub full_well: f64,
    /// Pixels with albedo 0 (holes in the surface), as a predicate on (u, v).
    pub holes: fn(f64, f64) -> bool,
    pub seed: u64,
}

impl Scene {
    /// Issue 3's defaults (A = 0.5, B = 0.4, ambient 0.02, albedo 0.8), noise off.
    pub fn new(surface: Surface) -> Scene {
        Scene {
            surface,
            a: 0.5,
            b: 0.4,
            ambient: 0.02,
            albedo: 0.8,
            read_noise: 0.0,
            full_well: 0.0,
            holes: |_, _| false,
            seed: 1,
        }
    }
    /// Issue 3's default noise: read noise 0.3 % of full scale, full well 40,000 e-.
    pub fn noisy(mut self) -> Scene {
        self.read_noise = 0.003;
        self.full_well = 40_000.0;
        self
    }
}

/// SplitMix64 hash, the noise source (deterministic per seed, image and pixel).
pub fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Standard normal deviate from a seed (Box-Muller).
pub fn gauss(seed: u64) -> f64 {
    let a = splitmix(seed);
    let b = splitmix(a);
    let u1 = ((a >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
    let u2 = (b >> 11) as f64 / (1u64 << 53) as f64;
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Truth per pixel: the surface point (if the camera sees it) and whether the
/// projector lights it.
pub struct Truth {
    /// Surface point seen by each camera pixel.
    pub point: Vec<Option<[f64; 3]>>,
    /// Projector pixel lighting it (None: shadow, hole or outside the projector).
    pub lit: Vec<Option<[f64; 2]>>,
}

/// Ray-casts the scene: per camera pixel the surface point and its projector pixel.
pub fn truth(rig: &Rig, scene: &Scene) -> Truth {
    let (w, h) = (rig.camera.width as usize, rig.camera.height as usize);
    let cp = rig.projector.center_in_camera();
    type PixelTruth = (Option<[f64; 3]>, Option<[f64; 2]>);
    let per: Vec<PixelTruth> = (0..w * h)
        .into_par_iter()
        .map(|p| {
            let uv = [(p % w) as f64, (p / w) as f64];
            let Some(x) = scene.surface.hit(rig.camera.ray(uv)) else {
                return (None, None);
            };
            if (scene.holes)(uv[0], uv[1]) {
                return (Some(x), None);
            }
            let n = scene.surface.normal(x);
            let to_p = [cp[0] - x[0], cp[1] - x[1], cp[2] - x[2]];
            let lit_side = n[0] * to_p[0] + n[1] * to_p[1] + n[2] * to_p[2];
            let to_c = -(n[0] * x[0] + n[1] * x[1] + n[2] * x[2]);
            let facing = match scene.surface {
                Surface::Sphere { .. } => lit_side > 0.0 && to_c > 0.0,
                Surface::Plane { .. } => lit_side * to_c > 0.0,
            };
            let q = rig.projector.project(x).filter(|q| facing && rig.projector.contains(*q));
            (Some(x), q)
        })
        .collect();
    Truth { point: per.iter().map(|t| t.0).collect(), lit: per.iter().map(|t| t.1).collect() }
}

/// Renders capture images `first .. first + count` (image i shows pattern i mod P).
pub fn render(rig: &Rig, scene: &Scene, t: &Truth, first: usize, count: usize) -> Vec<Vec<u16>> {
    let fs = rig.full_scale();
    let w = rig.camera.width as usize;
    (first..first + count)
        .map(|img| {
            let (s, k) = rig.pattern_of_image(img);
            let set = &rig.fringes[s];
            (0..t.point.len())
                .into_par_iter()
                .map(|p| {
                    let mut v = match (t.point[p], t.lit[p]) {
                        (Some(_), Some(q)) => {
                            scene.albedo * (set.pattern(k, q[0], q[1], scene.a, scene.b) + scene.ambient)
                        }
                        (Some(_), None) if !(scene.holes)((p % w) as f64, (p / w) as f64) => {
                            scene.albedo * scene.ambient
                        }
                        _ => 0.0,
                    };
                    let seed = scene.seed ^ ((img as u64) << 40) ^ (p as u64) << 1;
                    if scene.full_well > 0.0 {
                        v += (v.max(0.0) / scene.full_well).sqrt() * gauss(seed);
                    }
                    if scene.read_noise > 0.0 {
                        v += scene.read_noise * gauss(seed ^ 0x5555_5555);
                    }
                    (v * fs).round().clamp(0.0, fs) as u16
                })
                .collect()
        })
        .collect()
}
