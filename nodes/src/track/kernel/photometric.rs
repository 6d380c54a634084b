//! Photometric refinement: the texture term of the fine tracker.
//!
//! The distance data of a scan see a surface's motion along its normals only,
//! so a tracker driven by geometry alone lets the mesh slide along the skin
//! wherever the coarse rig cannot follow the expression (a smile's cheeks and
//! mouth). The paper's coarse tracker comes from Goldenstein, Vogler and
//! Metaxas (2003), a model-based tracker whose image term is optical flow:
//! points of the model keep their brightness as they move (DeCarlo and
//! Metaxas 2000). This module carries that term to the 3-D fine level: every
//! visible vertex keeps the colour it had in the first frame's texture image.
//!
//! # Energy
//!
//! With `x_v` the start of vertex `v` (the coarse result carried onto the fine
//! level), `c_v` its reference intensity (the first frame's texture at the
//! projection of the base mesh), `I` the frame's smoothed texture intensity
//! and `pi` the calibrated camera projection (lens distortion included), the
//! correction `D` (one 3-vector per vertex) minimises
//!
//! ```text
//! E(D) = sum_v rho((I(pi(x_v + D_v)) - c_v) / sigma)
//!      + alpha sum_v (n_v . D_v)^2 + beta sum_(i,j) |D_i - D_j|^2 + gamma sum_v |D_v|^2
//! ```
//!
//! `rho` is Huber's loss (IRLS weights), the second term keeps the correction
//! tangential (the distance fit that follows owns the normal direction), the
//! third is a membrane over the mesh edges that fills in the aperture problem
//! (a residual constrains only the motion along its image gradient), and the
//! last makes the system definite where no vertex sees the texture.
//!
//! Gauss-Newton: each iteration linearises the image at the current
//! correction, `I(pi(x + D)) ~ I_k + g_v . (D_v - D_v^k)` with `g_v = J_pi^T
//! grad I` (intensity per mm), and solves the sparse normal equations for `D`
//! by conjugate gradients with a 3 x 3 block-Jacobi preconditioner, warm
//! started from `D^k`, to a relative residual of 1e-4. A vertex takes part
//! when the pixels around its projection are usable (at least 60% of the
//! smoothing kernel's weight on decoded pixels, for the pixel and its four
//! neighbours, so one- and two-pixel dropouts are filled and larger holes and
//! the scan's rim are not), the decoded point there lies within
//! `depth_tolerance` of it (not occluded) and its normal is not grazing
//! (`min_cos`); the same tests pick the vertices that get a reference.
//!
//! `track.fine` runs this before the FFD fit (on the coarse start) and again
//! after it, because the distance fit slides the surface along itself as well.
//! The texture is the mean of the colour image's r, g, b at the decoded pixels,
//! which is what `fringe.decode` writes into the points when its `textures` input
//! is connected.

use rayon::prelude::*;

use crate::rig::Camera;

/// A pixel is usable when at least this fraction of its smoothing kernel's weight
/// falls on decoded pixels (and so do its four neighbours').
const MIN_SUPPORT: f32 = 0.6;

/// Conjugate gradients stop once the residual falls below this fraction of the
/// right-hand side: each Gauss-Newton step is warm started from the last, and
/// the linearisation's own error is far larger.
const CG_REL_TOL: f64 = 1e-4;

/// A frame's texture intensity over the decoded pixels, smoothed, with its
/// gradient and the decoded depth per pixel.
#[derive(Debug, Clone)]
pub struct TextureFrame {
    width: usize,
    height: usize,
    value: Vec<f32>,
    grad: Vec<[f32; 2]>,
    depth: Vec<f32>,
    /// The pixel and its 4-neighbours are decoded (value and gradient usable).
    usable: Vec<bool>,
}

/// One decoded pixel of a frame: pixel centre (u, v), camera-frame depth z (mm) and
/// intensity in [0, 1].
#[derive(Debug, Clone, Copy)]
pub struct TexturedPixel {
    pub u: u32,
    pub v: u32,
    pub z: f64,
    pub intensity: f64,
}

impl TextureFrame {
    /// Builds the frame from its decoded pixels (pixels outside the image are an
    /// error). A decoded pixel unlike all but at most one of its decoded 8-neighbours
    /// (at least four of them; unlike: intensities more than `outlier` apart) is an
    /// impulse and gives no intensity: it keeps its depth and is filled from around it like a
    /// dropout (`outlier` = 0 keeps every pixel). The intensity is then smoothed by a
    /// normalised Gaussian of `sigma_px` pixels over the decoded pixels only
    /// (undecoded pixels neither contribute nor receive), then differentiated by
    /// central differences.
    pub fn from_pixels(
        width: usize,
        height: usize,
        pixels: &[TexturedPixel],
        sigma_px: f64,
        outlier: f64,
    ) -> Result<Self, String> {
        if width == 0 || height == 0 {
            return Err("the texture frame has no pixels".into());
        }
        if !(sigma_px.is_finite() && sigma_px >= 0.0) {
            return Err(format!("smoothing sigma {sigma_px} px must be finite and >= 0"));
        }
        if !(outlier.is_finite() && outlier >= 0.0) {
            return Err(format!("impulse threshold {outlier} must be finite and >= 0"));
        }
        let n = width * height;
        let mut raw = vec![0.0f32; n];
        let mut mask = vec![0.0f32; n];
        let mut depth = vec![f32::NAN; n];
        for (k, p) in pixels.iter().enumerate() {
            let (u, v) = (p.u as usize, p.v as usize);
            if u >= width || v >= height {
                return Err(format!("point {k} lies at pixel ({u}, {v}), outside the {width} x {height} image"));
            }
            if !(p.z.is_finite() && p.intensity.is_finite()) {
                return Err(format!("point {k} has a non-finite depth or intensity"));
            }
            let i = v * width + u;
            raw[i] = p.intensity as f32;
            mask[i] = 1.0;
            depth[i] = p.z as f32;
        }
        // The pixels that give an intensity: decoded and not an impulse.
        let mut imask = mask.clone();
        if outlier > 0.0 {
            for (i, impulse) in impulses(&raw, &mask, width, height, outlier as f32).into_iter().enumerate() {
                if impulse {
                    raw[i] = 0.0;
                    imask[i] = 0.0;
                }
            }
        }
        // Normalised convolution: `support` is the fraction of the kernel's weight on
        // decoded pixels, so one- and two-pixel dropouts are filled from around them.
        let (value, support) = if sigma_px > 0.0 {
            // `raw` is already zero off the decoded pixels.
            let num = blur(&raw, width, height, sigma_px);
            let den = blur(&imask, width, height, sigma_px);
            let full = blur(&vec![1.0f32; n], width, height, sigma_px);
            let value = num.iter().zip(&den).map(|(a, b)| if *b > 1e-6 { a / b } else { 0.0 }).collect();
            let support = den.iter().zip(&full).map(|(d, f)| d / f).collect();
            (value, support)
        } else {
            (raw, imask)
        };
        // Depth of undecoded pixels: the mean over the decoded ones of their 3 x 3
        // neighbourhood (a dropout inside the surface), else none.
        let depth: Vec<f32> = (0..n)
            .into_par_iter()
            .map(|i| {
                if mask[i] > 0.0 {
                    return depth[i];
                }
                let (x, y) = ((i % width) as isize, (i / width) as isize);
                let (mut s, mut c) = (0.0f32, 0usize);
                for dy in -1..=1isize {
                    for dx in -1..=1isize {
                        let (xx, yy) = (x + dx, y + dy);
                        if xx >= 0 && yy >= 0 && (xx as usize) < width && (yy as usize) < height {
                            let j = yy as usize * width + xx as usize;
                            if mask[j] > 0.0 {
                                s += depth[j];
                                c += 1;
                            }
                        }
                    }
                }
                if c > 0 {
                    s / c as f32
                } else {
                    f32::NAN
                }
            })
            .collect();
        let ok = |i: usize| support[i] >= MIN_SUPPORT;
        let mut usable = vec![false; n];
        let mut grad = vec![[0.0f32; 2]; n];
        for y in 1..height.saturating_sub(1) {
            for x in 1..width - 1 {
                let i = y * width + x;
                if ok(i) && ok(i - 1) && ok(i + 1) && ok(i - width) && ok(i + width) && depth[i].is_finite() {
                    usable[i] = true;
                    grad[i] = [0.5 * (value[i + 1] - value[i - 1]), 0.5 * (value[i + width] - value[i - width])];
                }
            }
        }
        Ok(TextureFrame { width, height, value, grad, depth, usable })
    }

    /// Bilinear intensity, gradient (per pixel) and the nearest pixel's depth at
    /// (u, v); `None` unless all four surrounding pixels are usable.
    pub fn sample(&self, uv: [f64; 2]) -> Option<(f64, [f64; 2], f64)> {
        let (u, v) = (uv[0], uv[1]);
        if !(u.is_finite() && v.is_finite()) || u < 0.0 || v < 0.0 {
            return None;
        }
        let (x0, y0) = (u.floor() as usize, v.floor() as usize);
        if x0 + 1 >= self.width || y0 + 1 >= self.height {
            return None;
        }
        let (fx, fy) = (u - x0 as f64, v - y0 as f64);
        let idx = [
            y0 * self.width + x0,
            y0 * self.width + x0 + 1,
            (y0 + 1) * self.width + x0,
            (y0 + 1) * self.width + x0 + 1,
        ];
        if idx.iter().any(|&i| !self.usable[i]) {
            return None;
        }
        let w = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy];
        let mut val = 0.0;
        let mut g = [0.0; 2];
        for k in 0..4 {
            val += w[k] * self.value[idx[k]] as f64;
            g[0] += w[k] * self.grad[idx[k]][0] as f64;
            g[1] += w[k] * self.grad[idx[k]][1] as f64;
        }
        let near = (u.round() as usize).min(self.width - 1) + (v.round() as usize).min(self.height - 1) * self.width;
        Some((val, g, self.depth[near] as f64))
    }
}

/// Which decoded pixels (`mask` > 0) are impulses: of their decoded 8-neighbours, of
/// which there are at least four, at most one lies within `threshold` of their
/// intensity. Unlike a median test this keeps sharp structure: a step edge, a corner
/// of a bright patch and a line one pixel wide all have two or more neighbours like
/// them. A pixel with fewer than four decoded neighbours is kept (too little to judge).
fn impulses(raw: &[f32], mask: &[f32], width: usize, height: usize, threshold: f32) -> Vec<bool> {
    (0..raw.len())
        .into_par_iter()
        .map(|i| {
            if mask[i] <= 0.0 {
                return false;
            }
            let (x, y) = ((i % width) as isize, (i / width) as isize);
            let (mut decoded, mut alike) = (0, 0);
            for dy in -1..=1isize {
                for dx in -1..=1isize {
                    let (xx, yy) = (x + dx, y + dy);
                    if (dx, dy) == (0, 0) || xx < 0 || yy < 0 || xx as usize >= width || yy as usize >= height {
                        continue;
                    }
                    let j = yy as usize * width + xx as usize;
                    if mask[j] > 0.0 {
                        decoded += 1;
                        if (raw[j] - raw[i]).abs() <= threshold {
                            alike += 1;
                        }
                    }
                }
            }
            decoded >= 4 && alike <= 1
        })
        .collect()
}

/// Separable Gaussian blur (kernel truncated at 3 sigma, zero outside the image).
fn blur(img: &[f32], w: usize, h: usize, sigma: f64) -> Vec<f32> {
    let r = (3.0 * sigma).ceil() as isize;
    let k: Vec<f32> = (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32).collect();
    let mut tmp = vec![0.0f32; img.len()];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let src = &img[y * w..(y + 1) * w];
        for (x, o) in row.iter_mut().enumerate() {
            let mut s = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let xx = x as isize + j as isize - r;
                if xx >= 0 && (xx as usize) < w {
                    s += kv * src[xx as usize];
                }
            }
            *o = s;
        }
    });
    let mut out = vec![0.0f32; img.len()];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let mut s = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let yy = y as isize + j as isize - r;
                if yy >= 0 && (yy as usize) < h {
                    s += kv * tmp[yy as usize * w + x];
                }
            }
            *o = s;
        }
    });
    out
}

/// Parameters of [`refine`] and [`reference`].
#[derive(Debug, Clone, PartialEq)]
pub struct PhotometricParams {
    /// Intensity noise `sigma` (intensity in [0, 1]); the data term is in units of it.
    pub sigma: f64,
    /// Huber threshold, in units of `sigma`.
    pub huber: f64,
    /// Weight `alpha` (per mm^2) of the normal component of the correction.
    pub normal_weight: f64,
    /// Weight `beta` (per mm^2) of the membrane over the mesh edges.
    pub smoothness: f64,
    /// Weight `gamma` (per mm^2) of the correction itself.
    pub damping: f64,
    /// Gauss-Newton iterations.
    pub iterations: usize,
    /// Conjugate-gradient iterations per Gauss-Newton step (at most).
    pub cg_iterations: usize,
    /// A vertex is occluded when the decoded depth at its pixel differs by more (mm).
    pub depth_tolerance: f64,
    /// A vertex is grazing when |cos| between its normal and its camera ray is below this.
    pub min_cos: f64,
}

impl Default for PhotometricParams {
    fn default() -> Self {
        PhotometricParams {
            sigma: 3e-4,
            huber: 3.0,
            normal_weight: 100.0,
            smoothness: 30.0,
            damping: 1e-3,
            iterations: 6,
            cg_iterations: 200,
            depth_tolerance: 3.0,
            min_cos: 0.3,
        }
    }
}

impl PhotometricParams {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |x: f64| x.is_finite() && x > 0.0;
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        if !pos(self.sigma) || !pos(self.huber) || !pos(self.depth_tolerance) {
            return Err("sigma, huber and depth_tolerance must be finite and > 0".into());
        }
        if !nonneg(self.normal_weight) || !nonneg(self.smoothness) || !pos(self.damping) {
            return Err("normal_weight and smoothness must be >= 0 and damping > 0, all finite".into());
        }
        if !(0.0..1.0).contains(&self.min_cos) {
            return Err(format!("min_cos {} must lie in [0, 1)", self.min_cos));
        }
        Ok(())
    }
}

/// What a vertex sees in a texture frame: the intensity and gradient (per pixel) where it
/// falls, and whether it passes the module's visibility tests there.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Look {
    pub val: f64,
    pub grad: [f64; 2],
    /// Not grazing (`min_cos`), and the decoded depth at its pixel within
    /// `depth_tolerance` of its own (not occluded).
    pub visible: bool,
}

/// [`Look`] of vertex `x` with unit normal `n` in `frame`; `None` where it projects
/// outside the usable pixels.
pub(crate) fn look(
    cam: &Camera,
    frame: &TextureFrame,
    x: [f64; 3],
    n: [f64; 3],
    p: &PhotometricParams,
) -> Option<Look> {
    let uv = cam.project(x)?;
    let len = (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
    let cos = (n[0] * x[0] + n[1] * x[1] + n[2] * x[2]) / len;
    let (val, grad, depth) = frame.sample(uv)?;
    let grazing = cos.abs() < p.min_cos;
    let occluded = !depth.is_finite() || (depth - x[2]).abs() > p.depth_tolerance;
    Some(Look { val, grad, visible: !grazing && !occluded })
}

/// The intensity and gradient (per pixel) where vertex `x` with unit normal `n` falls in
/// `frame`, if it is visible by the module's tests.
fn observe(
    cam: &Camera,
    frame: &TextureFrame,
    x: [f64; 3],
    n: [f64; 3],
    p: &PhotometricParams,
) -> Option<(f64, [f64; 2])> {
    look(cam, frame, x, n, p).filter(|l| l.visible).map(|l| (l.val, l.grad))
}

/// The reference intensity of every vertex of `base` in its first frame, `None`
/// where the vertex is not visible there.
pub fn reference(
    cam: &Camera,
    frame: &TextureFrame,
    base: &[[f64; 3]],
    normals: &[[f64; 3]],
    p: &PhotometricParams,
) -> Vec<Option<f64>> {
    base.par_iter().zip(normals).map(|(x, n)| observe(cam, frame, *x, *n, p).map(|o| o.0)).collect()
}

/// What [`refine`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct RefineReport {
    /// Vertices with a reference that were visible at the last iteration.
    pub observed: usize,
    /// Mean |I - c| / sigma over them before the first and after the last step.
    pub residual_before: f64,
    pub residual_after: f64,
    /// Mean and largest |D| (mm).
    pub mean_shift: f64,
    pub max_shift: f64,
}

/// Unique undirected edges of a triangle mesh.
pub fn mesh_edges(faces: &[[u32; 3]]) -> Vec<[u32; 2]> {
    let mut e: Vec<[u32; 2]> = faces
        .iter()
        .flat_map(|f| [[f[0], f[1]], [f[1], f[2]], [f[2], f[0]]])
        .map(|[a, b]| if a < b { [a, b] } else { [b, a] })
        .collect();
    e.sort_unstable();
    e.dedup();
    e
}

/// Minimises the module's energy from `start` and returns the corrected
/// vertices. `normals` are unit normals of `start`, `refs` the vertices'
/// reference intensities ([`reference`]) and `edges` the mesh's edges
/// ([`mesh_edges`]).
pub fn refine(
    cam: &Camera,
    frame: &TextureFrame,
    start: &[[f64; 3]],
    normals: &[[f64; 3]],
    refs: &[Option<f64>],
    edges: &[[u32; 2]],
    p: &PhotometricParams,
) -> Result<(Vec<[f64; 3]>, RefineReport), String> {
    p.validate()?;
    let n = start.len();
    if normals.len() != n || refs.len() != n {
        return Err(format!("{n} vertices, {} normals and {} references", normals.len(), refs.len()));
    }
    if let Some(e) = edges.iter().find(|e| e[0] as usize >= n || e[1] as usize >= n) {
        return Err(format!("edge ({}, {}) refers to a vertex beyond the {n}", e[0], e[1]));
    }
    // Neighbours of every vertex (CSR), so the membrane applies row by row in parallel.
    let mut count = vec![0usize; n + 1];
    for e in edges {
        count[e[0] as usize + 1] += 1;
        count[e[1] as usize + 1] += 1;
    }
    for i in 0..n {
        count[i + 1] += count[i];
    }
    let mut nbr = vec![0u32; count[n]];
    let mut fill = count.clone();
    for e in edges {
        nbr[fill[e[0] as usize]] = e[1];
        fill[e[0] as usize] += 1;
        nbr[fill[e[1] as usize]] = e[0];
        fill[e[1] as usize] += 1;
    }
    let degree: Vec<f64> = (0..n).map(|v| (count[v + 1] - count[v]) as f64).collect();
    let mut d = vec![[0.0f64; 3]; n];
    let mut first_residual = None;
    let mut last = (0usize, 0.0f64);
    let inv_s = 1.0 / p.sigma;
    for _ in 0..p.iterations.max(1) {
        // Linearise: per vertex the 3x3 block and right-hand side of the data term.
        let lin: Vec<Option<([f64; 3], f64, f64)>> = (0..n)
            .into_par_iter()
            .map(|v| {
                let c = refs[v]?;
                let x = add(start[v], d[v]);
                let (val, g) = observe(cam, frame, x, normals[v], p)?;
                let j = projection_jacobian(cam, x)?;
                let gv = [
                    (j[0][0] * g[0] + j[1][0] * g[1]) * inv_s,
                    (j[0][1] * g[0] + j[1][1] * g[1]) * inv_s,
                    (j[0][2] * g[0] + j[1][2] * g[1]) * inv_s,
                ];
                let r = (val - c) * inv_s;
                let w = if r.abs() <= p.huber { 1.0 } else { p.huber / r.abs() };
                Some((gv, r, w))
            })
            .collect();
        let (cnt, sum) = lin.iter().flatten().fold((0usize, 0.0), |(c, s), l| (c + 1, s + l.1.abs()));
        let mean = if cnt > 0 { sum / cnt as f64 } else { 0.0 };
        first_residual.get_or_insert(mean);
        last = (cnt, mean);
        // Block diagonal (data + normal + damping + membrane degree) and rhs.
        let mut diag = vec![[[0.0f64; 3]; 3]; n];
        let mut rhs = vec![[0.0f64; 3]; n];
        for v in 0..n {
            let nv = normals[v];
            for a in 0..3 {
                for b in 0..3 {
                    diag[v][a][b] = p.normal_weight * nv[a] * nv[b];
                }
                diag[v][a][a] += p.damping + p.smoothness * degree[v];
            }
            if let Some((g, r, w)) = lin[v] {
                let gd = dot(g, d[v]);
                for a in 0..3 {
                    for b in 0..3 {
                        diag[v][a][b] += w * g[a] * g[b];
                    }
                    rhs[v][a] = w * g[a] * (gd - r);
                }
            }
        }
        let apply = |x: &[[f64; 3]], out: &mut [[f64; 3]]| {
            out.par_iter_mut().enumerate().for_each(|(v, o)| {
                let mut y = mat_vec(&diag[v], x[v]);
                for &j in &nbr[count[v]..count[v + 1]] {
                    for a in 0..3 {
                        y[a] -= p.smoothness * x[j as usize][a];
                    }
                }
                *o = y;
            });
        };
        let inv: Vec<[[f64; 3]; 3]> = diag.iter().map(inverse3).collect::<Option<_>>().ok_or("singular block")?;
        d = conjugate_gradients(&apply, &inv, &rhs, d, p.cg_iterations);
    }
    // Observe once more at the result.
    let fin: Vec<Option<f64>> = (0..n)
        .into_par_iter()
        .map(|v| {
            let c = refs[v]?;
            let x = add(start[v], d[v]);
            observe(cam, frame, x, normals[v], p).map(|o| ((o.0 - c) * inv_s).abs())
        })
        .collect();
    let (cnt, sum) = fin.iter().flatten().fold((0usize, 0.0), |(c, s), r| (c + 1, s + r));
    if cnt > 0 {
        last = (cnt, sum / cnt as f64);
    }
    let shifts: Vec<f64> = d.iter().map(|x| dot(*x, *x).sqrt()).collect();
    let out: Vec<[f64; 3]> = start.iter().zip(&d).map(|(s, x)| add(*s, *x)).collect();
    if out.iter().any(|x| !x.iter().all(|c| c.is_finite())) {
        return Err("the photometric correction is not finite".into());
    }
    Ok((
        out,
        RefineReport {
            observed: last.0,
            residual_before: first_residual.unwrap_or(0.0),
            residual_after: last.1,
            mean_shift: shifts.iter().sum::<f64>() / n.max(1) as f64,
            max_shift: shifts.iter().fold(0.0, |a, &b| a.max(b)),
        },
    ))
}

/// d(u, v)/d(x, y, z) of the camera projection at `x` (central differences of
/// 1e-3 mm; the projection is smooth and the step far above rounding).
pub(crate) fn projection_jacobian(cam: &Camera, x: [f64; 3]) -> Option<[[f64; 3]; 2]> {
    let h = 1e-3;
    let mut j = [[0.0; 3]; 2];
    for a in 0..3 {
        let mut xp = x;
        let mut xm = x;
        xp[a] += h;
        xm[a] -= h;
        let (p, m) = (cam.project(xp)?, cam.project(xm)?);
        j[0][a] = (p[0] - m[0]) / (2.0 * h);
        j[1][a] = (p[1] - m[1]) / (2.0 * h);
    }
    Some(j)
}

/// `out = A x` for the system's matrix `A`.
type Apply<'a> = &'a dyn Fn(&[[f64; 3]], &mut [[f64; 3]]);

fn conjugate_gradients(
    apply: Apply<'_>,
    inv: &[[[f64; 3]; 3]],
    b: &[[f64; 3]],
    mut x: Vec<[f64; 3]>,
    max_iter: usize,
) -> Vec<[f64; 3]> {
    let n = b.len();
    let mut ax = vec![[0.0; 3]; n];
    apply(&x, &mut ax);
    let mut r: Vec<[f64; 3]> = b.iter().zip(&ax).map(|(b, a)| sub(*b, *a)).collect();
    let bnorm = b.iter().map(|v| dot(*v, *v)).sum::<f64>().sqrt();
    if bnorm == 0.0 && r.iter().all(|v| dot(*v, *v) == 0.0) {
        return x;
    }
    let mut z: Vec<[f64; 3]> = r.iter().zip(inv).map(|(r, m)| mat_vec(m, *r)).collect();
    let mut pdir = z.clone();
    let mut rz: f64 = r.iter().zip(&z).map(|(a, b)| dot(*a, *b)).sum();
    let tol = CG_REL_TOL * bnorm.max(1e-300);
    let mut ap = vec![[0.0; 3]; n];
    for _ in 0..max_iter {
        apply(&pdir, &mut ap);
        let pap: f64 = pdir.iter().zip(&ap).map(|(a, b)| dot(*a, *b)).sum();
        if pap.is_nan() || pap <= 0.0 {
            break;
        }
        let alpha = rz / pap;
        for i in 0..n {
            for a in 0..3 {
                x[i][a] += alpha * pdir[i][a];
                r[i][a] -= alpha * ap[i][a];
            }
        }
        let rn = r.iter().map(|v| dot(*v, *v)).sum::<f64>().sqrt();
        if rn <= tol {
            break;
        }
        for i in 0..n {
            z[i] = mat_vec(&inv[i], r[i]);
        }
        let rz_new: f64 = r.iter().zip(&z).map(|(a, b)| dot(*a, *b)).sum();
        let beta = rz_new / rz;
        rz = rz_new;
        for i in 0..n {
            for a in 0..3 {
                pdir[i][a] = z[i][a] + beta * pdir[i][a];
            }
        }
    }
    x
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn mat_vec(m: &[[f64; 3]; 3], x: [f64; 3]) -> [f64; 3] {
    [dot(m[0], x), dot(m[1], x), dot(m[2], x)]
}

/// The inverse of a 3 x 3 block (`None` when singular).
fn inverse3(m: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let inv = nalgebra::Matrix3::from_fn(|i, j| m[i][j]).try_inverse()?;
    Some(std::array::from_fn(|i| std::array::from_fn(|j| inv[(i, j)])))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::Rig;

    /// Albedo of the test plane at material coordinates (x, y) mm: structure in two
    /// directions at several scales, 0.3..0.7.
    fn albedo(x: f64, y: f64) -> f64 {
        0.5 + 0.1 * (x / 5.0).sin() * (y / 6.0).sin() + 0.06 * ((x + 0.7 * y) / 3.0).sin() + 0.04 * (y / 4.0).cos()
    }

    /// A smooth tangential slide of the plane's material (mm), up to about 1.5 mm.
    fn slide(x: f64, y: f64) -> [f64; 2] {
        [1.0 + 0.3 * (y / 20.0).sin(), -0.8 * (x / 25.0).cos()]
    }

    const Z: f64 = 700.0;

    /// The camera's view of the plane z = Z whose material has slid by `slide` (or
    /// not): every pixel's decoded depth and 8-bit intensity.
    fn view(cam: &Camera, slid: bool) -> Vec<TexturedPixel> {
        let mut out = Vec::new();
        for v in 0..cam.height {
            for u in 0..cam.width {
                let r = cam.ray([u as f64, v as f64]);
                let q = [r[0] * Z / r[2], r[1] * Z / r[2]];
                if q[0].abs() > 60.0 || q[1].abs() > 60.0 {
                    continue;
                }
                // Material point m with m + slide(m) = q (fixed point; the slide is smooth).
                let mut m = q;
                if slid {
                    for _ in 0..30 {
                        let s = slide(m[0], m[1]);
                        m = [q[0] - s[0], q[1] - s[1]];
                    }
                }
                let a = (albedo(m[0], m[1]) * 255.0).round() / 255.0;
                out.push(TexturedPixel { u, v, z: Z, intensity: a });
            }
        }
        out
    }

    /// A grid of vertices on the plane (2 mm apart, 40 mm square) and its triangles.
    fn grid() -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let n = 21;
        let mut v = Vec::new();
        for j in 0..n {
            for i in 0..n {
                v.push([-20.0 + 2.0 * i as f64, -20.0 + 2.0 * j as f64, Z]);
            }
        }
        let mut f = Vec::new();
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                let a = (j * n + i) as u32;
                f.push([a, a + 1, a + n as u32]);
                f.push([a + 1, a + n as u32 + 1, a + n as u32]);
            }
        }
        (v, f)
    }

    /// Camera, reference and current texture frames, vertices, faces and normals.
    type Scene = (Camera, TextureFrame, TextureFrame, Vec<[f64; 3]>, Vec<[u32; 3]>, Vec<[f64; 3]>);

    fn setup(slid: bool) -> Scene {
        let cam = Rig::default_synthetic().camera;
        let f0 = TextureFrame::from_pixels(512, 512, &view(&cam, false), 1.5, 0.05).unwrap();
        let f1 = TextureFrame::from_pixels(512, 512, &view(&cam, slid), 1.5, 0.05).unwrap();
        let (v, f) = grid();
        let normals = vec![[0.0, 0.0, -1.0]; v.len()];
        (cam, f0, f1, v, f, normals)
    }

    #[test]
    fn recovers_a_tangential_slide_of_the_texture() {
        let (cam, f0, f1, v, f, normals) = setup(true);
        let p = PhotometricParams::default();
        let refs = reference(&cam, &f0, &v, &normals, &p);
        assert!(refs.iter().all(|r| r.is_some()), "every vertex of the plane is visible");
        let (out, rep) = refine(&cam, &f1, &v, &normals, &refs, &mesh_edges(&f), &p).unwrap();
        // The truth: each vertex's material has moved by slide(x, y).
        let (mut err, mut before, mut normal) = (0.0, 0.0, 0.0f64);
        for (a, b) in v.iter().zip(&out) {
            let s = slide(a[0], a[1]);
            let t = [a[0] + s[0], a[1] + s[1]];
            err += ((b[0] - t[0]).powi(2) + (b[1] - t[1]).powi(2)).sqrt();
            before += (s[0] * s[0] + s[1] * s[1]).sqrt();
            normal = normal.max((b[2] - Z).abs());
        }
        let n = v.len() as f64;
        let (err, before) = (err / n, before / n);
        assert!(before > 1.0, "the slide is over a millimetre on average ({before})");
        // Measured: 0.025 mm left of 1.23 mm, largest normal move 0.001 mm, residual
        // 38.8 -> 0.063 sigma.
        assert!(err < 0.05 * before, "mean error {err} mm after, {before} mm before");
        assert!(normal < 0.01, "the correction stays tangential (largest normal move {normal} mm)");
        assert!(rep.residual_after < 0.01 * rep.residual_before, "{rep:?}");
        assert_eq!(rep.observed, v.len());
    }

    #[test]
    fn no_motion_gives_no_correction() {
        let (cam, f0, f1, v, f, normals) = setup(false);
        let p = PhotometricParams::default();
        let refs = reference(&cam, &f0, &v, &normals, &p);
        let (out, rep) = refine(&cam, &f1, &v, &normals, &refs, &mesh_edges(&f), &p).unwrap();
        assert!(rep.max_shift < 1e-9, "{rep:?}");
        assert!(out.iter().zip(&v).all(|(a, b)| a == b || (0..3).all(|k| (a[k] - b[k]).abs() < 1e-9)));
    }

    #[test]
    fn occluded_grazing_and_undecoded_vertices_take_no_part() {
        let (cam, f0, _, v, _, normals) = setup(false);
        let p = PhotometricParams::default();
        // 10 mm in front of the plane: the decoded depth there disagrees.
        let off: Vec<[f64; 3]> = v.iter().map(|x| [x[0], x[1], x[2] - 10.0]).collect();
        assert!(reference(&cam, &f0, &off, &normals, &p).iter().all(|r| r.is_none()));
        // Normals nearly perpendicular to the camera rays.
        let side = vec![[1.0, 0.0, 0.0]; v.len()];
        assert!(reference(&cam, &f0, &v, &side, &p).iter().all(|r| r.is_none()));
        // Outside the decoded square.
        let far = vec![[100.0, 0.0, Z]];
        assert!(reference(&cam, &f0, &far, &normals[..1], &p)[0].is_none());
    }

    #[test]
    fn fills_single_pixel_dropouts_but_not_large_holes() {
        let cam = Rig::default_synthetic().camera;
        let mut px = view(&cam, false);
        let full = TextureFrame::from_pixels(512, 512, &px, 1.5, 0.05).unwrap();
        // Drop every 7th pixel, and a 20 x 20 pixel hole around the image centre.
        px = px
            .into_iter()
            .enumerate()
            .filter(|(i, p)| i % 7 != 3 && !(p.u.abs_diff(256) < 10 && p.v.abs_diff(256) < 10))
            .map(|(_, p)| p)
            .collect();
        let holed = TextureFrame::from_pixels(512, 512, &px, 1.5, 0.05).unwrap();
        let (a, b) = (full.sample([230.3, 240.6]).unwrap(), holed.sample([230.3, 240.6]).unwrap());
        assert!((a.0 - b.0).abs() < 2e-3, "intensity {} vs {}", a.0, b.0);
        assert!(holed.sample([256.2, 255.7]).is_none(), "the hole's centre has no texture");
    }

    #[test]
    fn bad_input_is_an_error() {
        let px = [TexturedPixel { u: 600, v: 3, z: Z, intensity: 0.5 }];
        assert!(TextureFrame::from_pixels(512, 512, &px, 1.5, 0.05).unwrap_err().contains("outside"));
        let px = [TexturedPixel { u: 6, v: 3, z: f64::NAN, intensity: 0.5 }];
        assert!(TextureFrame::from_pixels(512, 512, &px, 1.5, 0.05).unwrap_err().contains("non-finite"));
        assert!(TextureFrame::from_pixels(512, 512, &[], f64::NAN, 0.05).is_err());
        let (cam, f0, _, v, f, normals) = setup(false);
        let p = PhotometricParams::default();
        let refs = reference(&cam, &f0, &v, &normals, &p);
        let e = refine(&cam, &f0, &v, &normals[..3], &refs, &mesh_edges(&f), &p).unwrap_err();
        assert!(e.contains("normals"), "{e}");
        let e = refine(&cam, &f0, &v, &normals, &refs, &[[0, 9999]], &p).unwrap_err();
        assert!(e.contains("edge"), "{e}");
        let bad = PhotometricParams { min_cos: 1.5, ..p };
        assert!(refine(&cam, &f0, &v, &normals, &refs, &[], &bad).is_err());
    }

    /// A 40 x 40 decoded patch: a smooth ramp, a 0.3 step edge down its middle and a
    /// bright 6 x 6 square, with `impulses` pixels set to 0.95.
    fn impulse_patch(impulses: &[(u32, u32)]) -> Vec<TexturedPixel> {
        let mut px = Vec::new();
        for v in 100..140u32 {
            for u in 100..140u32 {
                let mut i = 0.3 + 0.002 * (u as f64 - 100.0) + if u >= 120 { 0.3 } else { 0.0 };
                if (105..111).contains(&u) && (125..131).contains(&v) {
                    i += 0.25;
                }
                if impulses.contains(&(u, v)) {
                    i = 0.95;
                }
                px.push(TexturedPixel { u, v, z: Z, intensity: i });
            }
        }
        px
    }

    #[test]
    fn impulse_pixels_give_no_intensity_and_edges_keep_theirs() {
        let hits = [(110, 110), (111, 110), (130, 132)];
        let clean = impulse_patch(&[]);
        let dirty = impulse_patch(&hits);
        let mut decoded = vec![0.0f32; 512 * 512];
        let mut raw = vec![0.0f32; 512 * 512];
        for p in &dirty {
            decoded[(p.v * 512 + p.u) as usize] = 1.0;
            raw[(p.v * 512 + p.u) as usize] = p.intensity as f32;
        }
        // Exactly the impulses are found, also the two side by side; neither the step
        // edge nor the square's corners and sides are (a 3 x 3 median test flags the
        // corners).
        let found = impulses(&raw, &decoded, 512, 512, 0.05);
        let flagged: Vec<(u32, u32)> =
            (0..found.len()).filter(|&i| found[i]).map(|i| ((i % 512) as u32, (i / 512) as u32)).collect();
        assert_eq!(flagged, vec![(110, 110), (111, 110), (130, 132)]);
        // Filled from around them: the smoothed frame with the impulses matches the clean
        // one there; without the test it does not.
        let c = TextureFrame::from_pixels(512, 512, &clean, 1.5, 0.05).unwrap();
        let d = TextureFrame::from_pixels(512, 512, &dirty, 1.5, 0.05).unwrap();
        let kept = TextureFrame::from_pixels(512, 512, &dirty, 1.5, 0.0).unwrap();
        for &(u, v) in &hits {
            let at = [u as f64, v as f64];
            let (a, b, k) = (c.sample(at).unwrap().0, d.sample(at).unwrap().0, kept.sample(at).unwrap().0);
            // The filled value is the ramp's to 1e-4 (0.3 texture_sigma); the kept impulse,
            // blurred, is 0.02-0.08 off (70-270 texture_sigma).
            assert!((a - b).abs() < 1e-3, "({u}, {v}): clean {a}, filled {b}");
            assert!((k - a).abs() > 0.015, "({u}, {v}): without the test the impulse stays ({k} against {a})");
        }
        // Far from the impulses the frames agree exactly, edge and square included.
        for at in [[118.0, 120.0], [121.0, 120.0], [105.0, 125.0], [110.5, 130.5], [135.0, 105.0]] {
            assert_eq!(c.sample(at).unwrap().0, d.sample(at).unwrap().0, "{at:?}");
        }
        assert!(TextureFrame::from_pixels(512, 512, &clean, 1.5, f64::NAN).is_err());
        assert!(TextureFrame::from_pixels(512, 512, &clean, 1.5, -1.0).is_err());
    }
}
