//! Synthetic test surfaces for the registration: a face-sized bumpy height
//! field seen by a camera looking along +z, a known smooth warp, and scans of
//! the warped surface with noise, a hole and stray points. Used by the tests,
//! the benchmark and the baseline comparison; not a face model.

use nalgebra::Vector3;

/// A model mesh: a regular grid over the height field.
#[derive(Debug, Clone)]
pub struct Surface {
    /// Vertex positions (mm).
    pub vertices: Vec<[f64; 3]>,
    /// Triangles.
    pub faces: Vec<[u32; 3]>,
}

/// Size of the synthetic face-like patch (mm).
pub const WIDTH: f64 = 160.0;
/// Height of the patch (mm).
pub const HEIGHT: f64 = 200.0;
/// Distance from the camera (mm).
pub const DEPTH: f64 = 600.0;

/// The undeformed shape: a dome (nose-like bulge toward the camera) with
/// bumps, at parameter `(x, y)` in `[-WIDTH/2, WIDTH/2] x [-HEIGHT/2, HEIGHT/2]`.
pub fn shape(x: f64, y: f64) -> Vector3<f64> {
    let dome = -45.0 * (-(x * x) / (2.0 * 55.0 * 55.0) - (y * y) / (2.0 * 70.0 * 70.0)).exp();
    let nose = -12.0 * (-(x * x) / (2.0 * 10.0 * 10.0) - (y + 5.0).powi(2) / (2.0 * 18.0 * 18.0)).exp();
    let bumps = 3.0 * (x / 14.0).sin() * (y / 19.0).cos();
    Vector3::new(x, y, DEPTH + dome + nose + bumps)
}

/// A known smooth warp of space (amplitude a few mm, wavelengths 60-150 mm).
pub fn warp(p: &Vector3<f64>) -> Vector3<f64> {
    let (x, y, z) = (p[0], p[1], p[2] - DEPTH);
    p + Vector3::new(
        1.5 * (x / 30.0 + 0.3).sin() * (y / 40.0).cos() + 0.01 * z,
        1.2 * (x / 35.0).cos() * (y / 25.0 + 1.0).sin(),
        2.5 * (x / 40.0).sin() * (y / 45.0).sin() + 1.0 * (y / 60.0).cos() - 0.5,
    )
}

/// [`warp`] plus a fine-scale component of amplitude `detail` (mm) along
/// the depth axis, with wavelengths of 16-25 mm (the scale of the nose
/// sides, lips and eyelids), that a 10 mm lattice cannot follow well but a
/// 5 mm lattice can. `detail = 0` is [`warp`].
pub fn warp_detailed(p: &Vector3<f64>, detail: f64) -> Vector3<f64> {
    let w = warp(p);
    if detail == 0.0 {
        return w;
    }
    let (x, y) = (p[0], p[1]);
    let f = (x / 2.6 + 0.4).sin() * (y / 3.9).cos() + 0.5 * ((x + y) / 3.2).sin();
    w + Vector3::new(0.0, 0.0, detail * f / 1.5)
}

/// Grid mesh of [`shape`] with `nx` x `ny` vertices.
pub fn model(nx: usize, ny: usize) -> Surface {
    let mut vertices = Vec::with_capacity(nx * ny);
    for j in 0..ny {
        for i in 0..nx {
            let x = -WIDTH / 2.0 + WIDTH * i as f64 / (nx - 1) as f64;
            let y = -HEIGHT / 2.0 + HEIGHT * j as f64 / (ny - 1) as f64;
            let p = shape(x, y);
            vertices.push([p[0], p[1], p[2]]);
        }
    }
    let mut faces = Vec::new();
    for j in 0..ny - 1 {
        for i in 0..nx - 1 {
            let a = (i + nx * j) as u32;
            let b = a + 1;
            let c = a + nx as u32;
            let d = c + 1;
            faces.push([a, b, d]);
            faces.push([a, d, c]);
        }
    }
    Surface { vertices, faces }
}

/// Small deterministic generator (xorshift64*), uniform in [0, 1).
pub struct Rng(pub u64);
impl Rng {
    /// Next uniform number.
    pub fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let v = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
        (v >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Approximately normal (sum of 4 uniforms, unit variance).
    pub fn normal(&mut self) -> f64 {
        let s: f64 = (0..4).map(|_| self.uniform()).sum();
        (s - 2.0) * 3.0f64.sqrt()
    }
}

/// Scan options.
#[derive(Debug, Clone)]
pub struct ScanSpec {
    /// Samples per axis.
    pub n: usize,
    /// Noise standard deviation (mm), along z.
    pub noise: f64,
    /// Radius (mm) of a circular hole at (25, 30) in parameter space (0: none).
    pub hole_radius: f64,
    /// Fraction of stray points, uniform in the padded bounding box.
    pub outlier_fraction: f64,
    /// Seed.
    pub seed: u64,
    /// Cropping margin (mm): the scan covers the parameter domain shrunk by this.
    pub margin: f64,
    /// Amplitude (mm) of the fine-scale warp component
    /// ([`warp_detailed`]). Default 0.
    pub detail: f64,
}

impl Default for ScanSpec {
    fn default() -> Self {
        Self { n: 150, noise: 0.05, hole_radius: 12.0, outlier_fraction: 0.02, seed: 1, margin: 0.0, detail: 0.0 }
    }
}

/// A scan of the warped shape. Returns the points.
pub fn scan(spec: &ScanSpec) -> Vec<[f64; 3]> {
    let mut rng = Rng(spec.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let mut pts = Vec::with_capacity(spec.n * spec.n);
    let w = WIDTH - 2.0 * spec.margin;
    let h = HEIGHT - 2.0 * spec.margin;
    for j in 0..spec.n {
        for i in 0..spec.n {
            let x = -w / 2.0 + w * (i as f64 + 0.5 * rng.uniform() - 0.25) / (spec.n - 1) as f64;
            let y = -h / 2.0 + h * (j as f64 + 0.5 * rng.uniform() - 0.25) / (spec.n - 1) as f64;
            if spec.hole_radius > 0.0 && (x - 25.0).powi(2) + (y - 30.0).powi(2) < spec.hole_radius.powi(2) {
                continue;
            }
            let p = warp_detailed(&shape(x, y), spec.detail);
            pts.push([p[0], p[1], p[2] + spec.noise * rng.normal()]);
        }
    }
    let n_out = (spec.outlier_fraction * pts.len() as f64).round() as usize;
    for _ in 0..n_out {
        pts.push([
            -WIDTH / 2.0 - 10.0 + (WIDTH + 20.0) * rng.uniform(),
            -HEIGHT / 2.0 - 10.0 + (HEIGHT + 20.0) * rng.uniform(),
            DEPTH - 70.0 + 90.0 * rng.uniform(),
        ]);
    }
    pts
}

/// A dense noise-free sampling of the warped surface: the ground truth.
pub fn truth(n: usize) -> Vec<[f64; 3]> {
    truth_detailed(n, 0.0)
}

/// [`truth`] of the warp with fine-scale detail ([`warp_detailed`]).
pub fn truth_detailed(n: usize, detail: f64) -> Vec<[f64; 3]> {
    let mut pts = Vec::with_capacity(n * n);
    for j in 0..n {
        for i in 0..n {
            let x = -WIDTH / 2.0 + WIDTH * i as f64 / (n - 1) as f64;
            let y = -HEIGHT / 2.0 + HEIGHT * j as f64 / (n - 1) as f64;
            let p = warp_detailed(&shape(x, y), detail);
            pts.push([p[0], p[1], p[2]]);
        }
    }
    pts
}

/// Evenly spread vertex indices of a `nx` x `ny` grid model (about `k` of
/// them, away from the border), with their true warped positions: feature
/// constraints.
pub fn constraints(surface: &Surface, nx: usize, ny: usize, k: usize) -> Vec<(usize, [f64; 3])> {
    constraints_detailed(surface, nx, ny, k, 0.0)
}

/// [`constraints`] with targets on the warp with fine-scale detail.
pub fn constraints_detailed(surface: &Surface, nx: usize, ny: usize, k: usize, detail: f64) -> Vec<(usize, [f64; 3])> {
    let side = (k as f64).sqrt().ceil() as usize;
    let mut out = Vec::new();
    for b in 0..side {
        for a in 0..side {
            if out.len() >= k {
                break;
            }
            let i = 2 + a * (nx - 5) / (side - 1).max(1);
            let j = 2 + b * (ny - 5) / (side - 1).max(1);
            let v = i + nx * j;
            let p = surface.vertices[v];
            let t = warp_detailed(&Vector3::new(p[0], p[1], p[2]), detail);
            out.push((v, [t[0], t[1], t[2]]));
        }
    }
    out
}
