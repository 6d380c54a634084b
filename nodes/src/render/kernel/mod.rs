//! Image synthesis for the synthetic structured-light capture (issue 3, points 3 and 8).
//!
//! A render is split in two stages so that the geometry work is shared:
//!
//! 1. `Renderer::trace_mesh` (triangle meshes, fast rasterising path) or
//!    `Renderer::trace_surface` (any `Surface`, one ray per pixel) find, for every camera
//!    pixel centre, the surface point its distortion-aware ray hits, and whether the
//!    projector lights that point. The result, a `GeometryBuffer`, is also the per-pixel
//!    ground truth (depth, visibility) for the evaluator.
//! 2. `Renderer::shade` turns a geometry buffer into one camera image for one pattern
//!    (albedo x pattern + ambient, shot and read noise, quantisation), and
//!    `Renderer::texture` into a flat-lit colour image.
//!
//! Both stages run on the caller's rayon pool (parallel over rows or row bands) and are
//! bit-identical for any number of threads: every pixel is computed independently, and
//! the noise of a pixel is a hash of (seed, image key, pixel index).

mod noise;
mod raster;
mod surface;

pub use surface::{Hit, MeshSurface, Plane, Sphere, Surface};

use crate::rig::Rig;
use rayon::prelude::*;
use std::sync::Mutex;
use surface::{dot, normalize, sub};

/// Errors of the renderer. Messages name the offending input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RenderError {
    /// The mesh is malformed.
    #[error("mesh: {0}")]
    BadMesh(String),
    /// The rig cannot be rendered through.
    #[error("rig: {0}")]
    BadRig(String),
    /// A pattern that the rig does not have was requested.
    #[error("pattern: {0}")]
    BadPattern(String),
    /// An image-model parameter is out of range.
    #[error("image model: {0}")]
    BadModel(String),
}

/// A triangle mesh in the camera frame (mm) with per-vertex albedo.
#[derive(Clone, Copy, Debug)]
pub struct MeshScene<'a> {
    /// Vertex positions, camera frame, mm.
    pub vertices: &'a [[f64; 3]],
    /// Triangles as vertex indices.
    pub faces: &'a [[u32; 3]],
    /// Grey albedo per vertex, in [0, 1].
    pub albedo: &'a [f32],
    /// Optional colour albedo per vertex (for the texture image); grey when absent.
    pub rgb: Option<&'a [[f32; 3]]>,
}

impl MeshScene<'_> {
    /// Checks indices, lengths and finiteness.
    pub fn validate(&self) -> Result<(), RenderError> {
        let nv = self.vertices.len();
        if self.albedo.len() != nv {
            return Err(RenderError::BadMesh(format!("{} albedo values for {} vertices", self.albedo.len(), nv)));
        }
        if let Some(rgb) = self.rgb {
            if rgb.len() != nv {
                return Err(RenderError::BadMesh(format!("{} colour values for {} vertices", rgb.len(), nv)));
            }
            if let Some(i) = rgb.iter().position(|c| c.iter().any(|x| !x.is_finite())) {
                return Err(RenderError::BadMesh(format!("colour of vertex {i} is not finite")));
            }
        }
        if let Some(i) = self.vertices.iter().position(|v| v.iter().any(|x| !x.is_finite())) {
            return Err(RenderError::BadMesh(format!("vertex {i} is not finite")));
        }
        if let Some(i) = self.albedo.iter().position(|a| !a.is_finite()) {
            return Err(RenderError::BadMesh(format!("albedo of vertex {i} is not finite")));
        }
        if let Some(f) = self.faces.iter().position(|f| f.iter().any(|&i| i as usize >= nv)) {
            return Err(RenderError::BadMesh(format!("face {f} refers to a vertex beyond the {nv} vertices")));
        }
        Ok(())
    }

    /// Hit record on face `fi` at barycentric (b1, b2) and ray parameter t.
    pub(crate) fn hit_at(&self, t: f64, fi: usize, b1: f64, b2: f64) -> Hit {
        self.hit_with_normal(t, fi, b1, b2, self.face_normal(fi))
    }

    /// Unit normal of face `fi` (right-handed in the vertex order).
    #[inline]
    fn face_normal(&self, fi: usize) -> [f64; 3] {
        let f = self.faces[fi];
        let v = self.vertices;
        let (a, b, c) = (v[f[0] as usize], v[f[1] as usize], v[f[2] as usize]);
        normalize(surface::cross(sub(b, a), sub(c, a)))
    }

    /// As [`MeshScene::hit_at`] with the face normal `n` given (precomputed per face).
    #[inline]
    fn hit_with_normal(&self, t: f64, fi: usize, b1: f64, b2: f64, n: [f64; 3]) -> Hit {
        let f = self.faces[fi];
        let (i0, i1, i2) = (f[0] as usize, f[1] as usize, f[2] as usize);
        let b0 = 1.0 - b1 - b2;
        let al = self.albedo;
        let albedo = b0 * al[i0] as f64 + b1 * al[i1] as f64 + b2 * al[i2] as f64;
        let rgb = match self.rgb {
            Some(c) => [0, 1, 2].map(|k| b0 * c[i0][k] as f64 + b1 * c[i1][k] as f64 + b2 * c[i2][k] as f64),
            None => [albedo; 3],
        };
        Hit { t, normal: n, albedo: albedo.clamp(0.0, 1.0), rgb: rgb.map(|x| x.clamp(0.0, 1.0)) }
    }
}

/// The image model (issue 3 point 3). All intensities are fractions of the camera's
/// full scale `2^bit_depth - 1`.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageModel {
    /// Pattern offset A before albedo. Default 0.5 (issue 3).
    pub offset: f64,
    /// Pattern amplitude B before albedo. Default 0.4 (issue 3).
    pub amplitude: f64,
    /// Ambient light reaching the surface, before albedo. Default 0.03: a dim room, so
    /// that shadowed skin is visible but well below the fringes.
    pub ambient: f64,
    /// Level of background pixels (no surface). Default 0.01.
    pub background: f64,
    /// Projector gamma: the projected radiance is `pattern^gamma`. Default 1 (a
    /// linearised projector, as the paper's system assumes).
    pub gamma: f64,
    /// Full-well capacity in electrons at full scale, for shot noise; 0 turns shot
    /// noise off. Default 40,000 (issue 3).
    pub full_well: f64,
    /// Read noise, standard deviation as a fraction of full scale; 0 turns it off.
    /// Default 0.003 (issue 3).
    pub read_noise: f64,
    /// Seed of the noise.
    pub seed: u64,
}

impl Default for ImageModel {
    fn default() -> Self {
        ImageModel {
            offset: 0.5,
            amplitude: 0.4,
            ambient: 0.03,
            background: 0.01,
            gamma: 1.0,
            full_well: 40_000.0,
            read_noise: 0.003,
            seed: 0,
        }
    }
}

impl ImageModel {
    /// The default model with both noise sources off.
    pub fn noiseless() -> Self {
        ImageModel { full_well: 0.0, read_noise: 0.0, ..Default::default() }
    }

    fn validate(&self) -> Result<(), RenderError> {
        let vals = [
            ("offset", self.offset),
            ("amplitude", self.amplitude),
            ("ambient", self.ambient),
            ("background", self.background),
            ("gamma", self.gamma),
            ("full_well", self.full_well),
            ("read_noise", self.read_noise),
        ];
        for (name, v) in vals {
            if !v.is_finite() || v < 0.0 {
                return Err(RenderError::BadModel(format!("{name} = {v} must be finite and >= 0")));
            }
        }
        if self.gamma <= 0.0 {
            return Err(RenderError::BadModel("gamma must be > 0".into()));
        }
        Ok(())
    }
}

/// What a camera pixel sees.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum PixelState {
    /// No surface along the ray.
    Background = 0,
    /// A surface point the projector does not light (shadowed, facing away from the
    /// projector, or outside the projector's image): ambient light only.
    Unlit = 1,
    /// A surface point lit by the projector.
    Lit = 2,
}

/// Per-camera-pixel result of tracing, row-major. Also the ground truth of a frame.
/// `GeometryBuffer::default()` is an empty buffer for `Renderer::trace_mesh_into` to
/// size and fill.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GeometryBuffer {
    /// Image width (camera pixels).
    pub width: u32,
    /// Image height (camera pixels).
    pub height: u32,
    /// What each pixel sees.
    pub state: Vec<PixelState>,
    /// Camera-frame surface point (mm); zero for background pixels.
    pub point: Vec<[f64; 3]>,
    /// Projector pixel coordinates of the point; zero unless `Lit`.
    pub proj_uv: Vec<[f64; 2]>,
    /// Grey albedo of the point; zero for background.
    pub albedo: Vec<f32>,
    /// Colour albedo of the point; zero for background.
    pub rgb: Vec<[f32; 3]>,
}

impl GeometryBuffer {
    fn empty(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        GeometryBuffer {
            width,
            height,
            state: vec![PixelState::Background; n],
            point: vec![[0.0; 3]; n],
            proj_uv: vec![[0.0; 2]; n],
            albedo: vec![0.0; n],
            rgb: vec![[0.0; 3]; n],
        }
    }

    /// Resizes to width x height (contents unspecified until the next trace).
    fn resize(&mut self, width: u32, height: u32) {
        let n = width as usize * height as usize;
        self.width = width;
        self.height = height;
        self.state.resize(n, PixelState::Background);
        self.point.resize(n, [0.0; 3]);
        self.proj_uv.resize(n, [0.0; 2]);
        self.albedo.resize(n, 0.0);
        self.rgb.resize(n, [0.0; 3]);
    }

    /// True depth z (mm, camera frame) per pixel; 0 where the pixel sees no surface.
    pub fn depth(&self) -> Vec<f64> {
        self.point.iter().map(|p| p[2]).collect()
    }

    /// True when the pixel sees a surface point that the projector lights, i.e. a
    /// point a decoder could in principle measure (the denominator of completeness).
    pub fn measurable(&self) -> Vec<bool> {
        self.state.iter().map(|&s| s == PixelState::Lit).collect()
    }
}

/// A rig with its precomputed camera rays; renders any number of images.
pub struct Renderer {
    rig: Rig,
    rays: Vec<[f64; 3]>,
    proj_center: [f64; 3],
    /// Scratch buffers of `trace_mesh` (rasters, projected vertices, face normals),
    /// reused from image to image; one per concurrent trace. They never influence the
    /// output: every element read is written first in the same trace.
    scratch: Mutex<Vec<TraceScratch>>,
}

/// Per-trace working memory of [`Renderer::trace_mesh_into`] (~12 MB for the default
/// rig, mostly the projector raster).
#[derive(Default)]
struct TraceScratch {
    cam: raster::Raster,
    proj: raster::Raster,
    cam_pts: Vec<Option<[f64; 3]>>,
    proj_pts: Vec<Option<[f64; 3]>>,
    normals: Vec<[f64; 3]>,
}

/// `x.round() as isize` (half away from zero) for finite |x| < 2^52, without the libm
/// call that `f64::round` is on the baseline x86-64 target. `x - trunc(x)` is exact.
#[inline]
fn round_isize(x: f64) -> isize {
    let t = x as isize;
    let f = x - t as f64;
    if f >= 0.5 {
        t + 1
    } else if f <= -0.5 {
        t - 1
    } else {
        t
    }
}

/// Per-pixel data the tracers hand to the lighting step.
struct PixelHit {
    point: [f64; 3],
    hit: Hit,
    /// Triangle index for meshes (0 for other surfaces).
    face: u32,
}

impl Renderer {
    /// Precomputes the distortion-aware ray of every camera pixel centre.
    pub fn new(rig: &Rig) -> Result<Self, RenderError> {
        let c = &rig.camera;
        let p = &rig.projector;
        if c.width == 0 || c.height == 0 || p.width == 0 || p.height == 0 {
            return Err(RenderError::BadRig("camera and projector need a non-zero size".into()));
        }
        let finite = [c.fx, c.fy, c.cx, c.cy, p.fx, p.fy, p.cx, p.cy]
            .iter()
            .chain(c.distortion.iter())
            .chain(p.translation.iter())
            .chain(p.rotation.iter().flatten())
            .all(|x| x.is_finite());
        if !finite || c.fx <= 0.0 || c.fy <= 0.0 || p.fx <= 0.0 || p.fy <= 0.0 {
            return Err(RenderError::BadRig("focal lengths must be > 0 and all parameters finite".into()));
        }
        if rig.bit_depth == 0 || rig.bit_depth > 16 {
            return Err(RenderError::BadRig(format!("bit_depth {} is not in 1..=16", rig.bit_depth)));
        }
        let w = c.width as usize;
        let rays: Vec<[f64; 3]> =
            (0..w * c.height as usize).into_par_iter().map(|i| c.ray([(i % w) as f64, (i / w) as f64])).collect();
        Ok(Renderer { rig: rig.clone(), rays, proj_center: p.center_in_camera(), scratch: Mutex::new(Vec::new()) })
    }

    /// The rig this renderer was built for.
    pub fn rig(&self) -> &Rig {
        &self.rig
    }

    /// Unit ray of camera pixel index `i` (row-major).
    pub fn ray(&self, i: usize) -> [f64; 3] {
        self.rays[i]
    }

    /// Traces any surface: one exact ray per camera pixel centre, and a shadow ray from
    /// the projector centre to every hit.
    pub fn trace_surface(&self, surface: &dyn Surface) -> GeometryBuffer {
        let cam = &self.rig.camera;
        let mut gb = GeometryBuffer::empty(cam.width, cam.height);
        let cp = self.proj_center;
        self.fill(
            &mut gb,
            true,
            |i, _, _| {
                let d = self.rays[i];
                let hit = surface.intersect([0.0; 3], d, 1e-9)?;
                Some(PixelHit { point: [hit.t * d[0], hit.t * d[1], hit.t * d[2]], hit, face: 0 })
            },
            |point, _uv, _face| {
                let to = sub(point, cp);
                let dist = dot(to, to).sqrt();
                let dir = normalize(to);
                match surface.intersect(cp, dir, 1e-9) {
                    Some(h) => h.t >= dist * (1.0 - 1e-9) - 1e-6,
                    None => true,
                }
            },
        );
        gb
    }

    /// Traces a triangle mesh: z-buffer rasterisation into the camera (triangle id per
    /// pixel), then exact ray-triangle intersection of each pixel's own ray with the
    /// candidate triangles of its 3 x 3 neighbourhood; shadows by rasterising the mesh
    /// into the projector and casting the exact projector ray against the triangles the
    /// projector sees around the point.
    pub fn trace_mesh(&self, scene: &MeshScene) -> Result<GeometryBuffer, RenderError> {
        let cam = &self.rig.camera;
        let mut gb = GeometryBuffer::empty(cam.width, cam.height);
        self.trace_mesh_impl(scene, &mut gb, true)?;
        Ok(gb)
    }

    /// As [`Renderer::trace_mesh`], reusing the allocation of `gb` (any earlier
    /// content is overwritten; it is resized to the camera if needed). Rendering a
    /// sequence this way avoids ~15 MB of fresh memory per image.
    pub fn trace_mesh_into(&self, scene: &MeshScene, gb: &mut GeometryBuffer) -> Result<(), RenderError> {
        self.trace_mesh_impl(scene, gb, false)
    }

    /// `fresh`: `gb` comes from `GeometryBuffer::empty` with the camera's size (all
    /// background, all zero), so background pixels need not be written; the zero
    /// pages of a fresh allocation then stay untouched (no page faults).
    fn trace_mesh_impl(&self, scene: &MeshScene, gb: &mut GeometryBuffer, fresh: bool) -> Result<(), RenderError> {
        scene.validate()?;
        let cam = &self.rig.camera;
        let pr = &self.rig.projector;
        let mut sc = self.scratch.lock().unwrap_or_else(|e| e.into_inner()).pop().unwrap_or_default();
        // Camera-side raster in distorted pixel coordinates.
        sc.cam_pts.clear();
        sc.cam_pts.par_extend(scene.vertices.par_iter().map(|&v| {
            if v[2] < 1.0 {
                return None;
            }
            cam.project(v).map(|uv| [uv[0], uv[1], 1.0 / v[2]])
        }));
        sc.cam.rasterize(cam.width, cam.height, &sc.cam_pts, scene.faces);
        // Projector-side raster (pinhole, exact 1/z interpolation).
        sc.proj_pts.clear();
        sc.proj_pts.par_extend(scene.vertices.par_iter().map(|&v| {
            let q = pr.to_projector_frame(v);
            if q[2] < 1.0 {
                return None;
            }
            Some([pr.fx * q[0] / q[2] + pr.cx, pr.fy * q[1] / q[2] + pr.cy, 1.0 / q[2]])
        }));
        sc.proj.rasterize(pr.width, pr.height, &sc.proj_pts, scene.faces);
        // Face normals once per face rather than once per pixel (the same expression as
        // `MeshScene::hit_at`, so the same bits).
        sc.normals.clear();
        sc.normals.par_extend((0..scene.faces.len()).into_par_iter().map(|fi| scene.face_normal(fi)));
        let (cam_ids, proj_ids, normals) = (&sc.cam.ids[..], &sc.proj.ids[..], &sc.normals[..]);

        let w = cam.width as usize;
        let (pw, ph) = (pr.width as usize, pr.height as usize);
        let h = cam.height as usize;
        let cp = self.proj_center;
        let verts = scene.vertices;
        let tri = |fi: u32| {
            let f = scene.faces[fi as usize];
            (verts[f[0] as usize], verts[f[1] as usize], verts[f[2] as usize])
        };
        gb.resize(cam.width, cam.height);
        // Rows y-1..=y+1 of the camera raster: the leftmost and rightmost covered
        // columns, so background pixels far from the mesh are skipped at once.
        let span: Vec<(usize, usize)> = cam_ids[..w * h]
            .par_chunks(w)
            .map(|row| match row.iter().position(|&id| id != raster::NONE) {
                Some(a) => (a, row.iter().rposition(|&id| id != raster::NONE).unwrap_or(a)),
                None => (usize::MAX, 0),
            })
            .collect();
        let near: Vec<(usize, usize)> = (0..h)
            .into_par_iter()
            .map(|y| {
                let lo = y.saturating_sub(1);
                let hi = (y + 1).min(h - 1);
                span[lo..=hi].iter().fold((usize::MAX, 0), |acc, &(a, b)| (acc.0.min(a), acc.1.max(b)))
            })
            .collect();
        let faces = scene.faces;
        let adjacent = |f1: u32, f2: u32| {
            let (a, b) = (faces[f1 as usize], faces[f2 as usize]);
            a.iter().any(|v| b.contains(v))
        };
        self.fill(
            gb,
            fresh,
            |i, x, y| {
                // The rasterised triangle first; if the pixel's exact ray misses it (a
                // sub-pixel sliver at an edge) or there is none, the nearest exact hit
                // among the triangles of the 3 x 3 neighbourhood.
                let (lo, hi) = near[y];
                if lo == usize::MAX || x + 1 < lo || x > hi + 1 {
                    return None;
                }
                let d = self.rays[i];
                let own = cam_ids[i];
                if own != raster::NONE {
                    let (a, b, c) = tri(own);
                    if let Some((t, b1, b2)) = surface::ray_triangle([0.0; 3], d, a, b, c) {
                        if t > 1e-6 {
                            return Some(mesh_hit(scene, normals, d, t, own, b1, b2));
                        }
                    }
                }
                let (x, y) = (x as isize, y as isize);
                let mut best: Option<(f64, u32, f64, f64)> = None;
                let mut seen = [own; 10];
                let mut ns = 1;
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let (xx, yy) = (x + dx, y + dy);
                        if xx < 0 || yy < 0 || xx >= w as isize || yy >= h as isize {
                            continue;
                        }
                        let id = cam_ids[yy as usize * w + xx as usize];
                        if id == raster::NONE || seen[..ns].contains(&id) {
                            continue;
                        }
                        seen[ns] = id;
                        ns += 1;
                        let (a, b, c) = tri(id);
                        if let Some((t, b1, b2)) = surface::ray_triangle([0.0; 3], d, a, b, c) {
                            if t > 1e-6 && best.is_none_or(|bs| t < bs.0 || (t == bs.0 && id < bs.1)) {
                                best = Some((t, id, b1, b2));
                            }
                        }
                    }
                }
                best.map(|(t, id, b1, b2)| mesh_hit(scene, normals, d, t, id, b1, b2))
            },
            |point, uv, face| {
                // If the projector pixel nearest to the point sees the point's own
                // triangle, the point is lit. Otherwise the exact ray from the projector
                // centre is tested against the other triangles the projector sees in the
                // 3 x 3 neighbourhood: any hit before the point shadows it.
                let (i0, j0) = (round_isize(uv[0]), round_isize(uv[1]));
                let inside = |xx: isize, yy: isize| xx >= 0 && yy >= 0 && xx < pw as isize && yy < ph as isize;
                // The same holds for a triangle sharing a vertex with it: a neighbour
                // on the surface cannot stand between the point and the projector
                // unless the mesh folds over within one triangle.
                if inside(i0, j0) {
                    let id = proj_ids[j0 as usize * pw + i0 as usize];
                    if id == face || (id != raster::NONE && adjacent(id, face)) {
                        return true;
                    }
                }
                let to = sub(point, cp);
                let dist = dot(to, to).sqrt();
                let dir = [to[0] / dist, to[1] / dist, to[2] / dist];
                let mut seen = [face; 10];
                let mut ns = 1;
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let (xx, yy) = (i0 + dx, j0 + dy);
                        if !inside(xx, yy) {
                            continue;
                        }
                        let id = proj_ids[yy as usize * pw + xx as usize];
                        if id == raster::NONE || seen[..ns].contains(&id) {
                            continue;
                        }
                        seen[ns] = id;
                        ns += 1;
                        let (a, b, c) = tri(id);
                        if let Some((t, _, _)) = surface::ray_triangle(cp, dir, a, b, c) {
                            if t > 1e-6 && t < dist - 1e-4 - 1e-9 * dist {
                                return false;
                            }
                        }
                    }
                }
                true
            },
        );
        self.scratch.lock().unwrap_or_else(|e| e.into_inner()).push(sc);
        Ok(())
    }

    /// Fills a geometry buffer from a per-pixel hit function (of the pixel index and
    /// its column and row) and a projector visibility function, in parallel over rows.
    /// `fresh`: the buffer is all background and zero (`GeometryBuffer::empty`), so
    /// pixels without a hit are left untouched.
    fn fill<H, V>(&self, gb: &mut GeometryBuffer, fresh: bool, hit_of: H, visible: V)
    where
        H: Fn(usize, usize, usize) -> Option<PixelHit> + Sync,
        V: Fn([f64; 3], [f64; 2], u32) -> bool + Sync,
    {
        let pr = &self.rig.projector;
        let cp = self.proj_center;
        let w = gb.width as usize;
        gb.state
            .par_chunks_mut(w)
            .zip(gb.point.par_chunks_mut(w))
            .zip(gb.proj_uv.par_chunks_mut(w))
            .zip(gb.albedo.par_chunks_mut(w))
            .zip(gb.rgb.par_chunks_mut(w))
            .enumerate()
            .for_each(|(row, ((((st, pt), puv), al), rgb))| {
                for x in 0..w {
                    let i = row * w + x;
                    // Every field of every pixel is written (a fresh buffer already
                    // holds these values), so a buffer can be reused.
                    if !fresh {
                        st[x] = PixelState::Background;
                        pt[x] = [0.0; 3];
                        puv[x] = [0.0; 2];
                        al[x] = 0.0;
                        rgb[x] = [0.0; 3];
                    }
                    let Some(ph) = hit_of(i, x, row) else { continue };
                    let p = ph.point;
                    if !p.iter().all(|c| c.is_finite()) {
                        continue;
                    }
                    pt[x] = p;
                    al[x] = ph.hit.albedo as f32;
                    rgb[x] = ph.hit.rgb.map(|c| c as f32);
                    st[x] = PixelState::Unlit;
                    // Lit only when the camera and the projector are on the same side
                    // of the surface, the point is inside the projector's image, and
                    // nothing lies between it and the projector.
                    let n = ph.hit.normal;
                    let s_cam = -dot(n, p);
                    let s_proj = dot(n, sub(cp, p));
                    if s_cam * s_proj <= 0.0 {
                        continue;
                    }
                    let Some(uv) = pr.project(p) else { continue };
                    if !pr.contains(uv) || !visible(p, uv, ph.face) {
                        continue;
                    }
                    st[x] = PixelState::Lit;
                    puv[x] = uv;
                }
            });
    }

    /// Noise-free, unquantised intensity (in camera counts, i.e. units of
    /// `full_scale`) of every pixel for pattern (set, step).
    pub fn shade_float(
        &self,
        gb: &GeometryBuffer,
        set: usize,
        step: u32,
        model: &ImageModel,
    ) -> Result<Vec<f64>, RenderError> {
        self.check(gb, set, step, model)?;
        let fs = self.rig.full_scale();
        let fringe = &self.rig.fringes[set];
        Ok((0..gb.state.len()).into_par_iter().map(|i| fs * intensity(gb, i, fringe, step, model)).collect())
    }

    /// One camera image for pattern (set, step): intensity, then shot noise (Gaussian
    /// with the Poisson variance of `full_well` electrons at full scale), read noise,
    /// rounding to the nearest count and clamping to `0..=2^bit_depth - 1`.
    /// `image_key` (e.g. the image number in the capture) selects the noise
    /// realisation together with `model.seed`.
    pub fn shade(
        &self,
        gb: &GeometryBuffer,
        set: usize,
        step: u32,
        model: &ImageModel,
        image_key: u64,
    ) -> Result<Vec<u16>, RenderError> {
        let mut out = Vec::new();
        self.shade_into(gb, set, step, model, image_key, &mut out)?;
        Ok(out)
    }

    /// As [`Renderer::shade`], writing into `out` (resized to the image).
    pub fn shade_into(
        &self,
        gb: &GeometryBuffer,
        set: usize,
        step: u32,
        model: &ImageModel,
        image_key: u64,
        out: &mut Vec<u16>,
    ) -> Result<(), RenderError> {
        out.resize(gb.state.len(), 0);
        self.shade_to(gb, set, step, model, image_key, out)
    }

    /// As [`Renderer::shade`], writing into `out`, which must hold exactly one value per
    /// pixel (e.g. one image's part of a whole capture's pixel buffer).
    pub fn shade_to(
        &self,
        gb: &GeometryBuffer,
        set: usize,
        step: u32,
        model: &ImageModel,
        image_key: u64,
        out: &mut [u16],
    ) -> Result<(), RenderError> {
        self.check(gb, set, step, model)?;
        if out.len() != gb.state.len() {
            return Err(RenderError::BadModel(format!(
                "output image has {} values, the geometry buffer {} pixels",
                out.len(),
                gb.state.len()
            )));
        }
        let fs = self.rig.full_scale();
        let fringe = &self.rig.fringes[set];
        let key = noise::mix(model.seed ^ noise::mix(image_key.wrapping_add(0x5851_f42d)));
        let w = gb.width as usize;
        let noisy = model.full_well > 0.0 || model.read_noise > 0.0;
        // Shot and read noise are independent Gaussians, so their sum is one Gaussian
        // whose variance is the sum: shot variance (in counts^2) s * fs^2 / full_well,
        // read variance (read_noise * fs)^2.
        let shot = if model.full_well > 0.0 { fs * fs / model.full_well } else { 0.0 };
        let read2 = (model.read_noise * fs).powi(2);
        // Background pixels all have intensity `model.background`: one square root.
        let sigma_bg = (model.background.max(0.0) * shot + read2).sqrt();
        out.par_chunks_mut(w).enumerate().for_each(|(row, o)| {
            // The row's standard normal deviates in batches (`noise::gauss_into`, bit
            // for bit `noise::gauss(key, i)`).
            const BATCH: usize = 64;
            let mut g = [0.0f64; BATCH];
            for (c, oc) in o.chunks_mut(BATCH).enumerate() {
                let i0 = row * w + c * BATCH;
                if noisy {
                    noise::gauss_into(key, i0 as u64, &mut g[..oc.len()]);
                }
                for (k, ov) in oc.iter_mut().enumerate() {
                    let i = i0 + k;
                    let s = intensity(gb, i, fringe, step, model);
                    let mut counts = s * fs;
                    if noisy {
                        let sigma = if gb.state[i] == PixelState::Background {
                            sigma_bg
                        } else {
                            (s.max(0.0) * shot + read2).sqrt()
                        };
                        counts += sigma * g[k];
                    }
                    // Round half up after clamping: the value is >= 0.5, so truncation
                    // is the floor (without the libm call `floor` is on baseline x86-64).
                    *ov = ((counts.clamp(0.0, fs) + 0.5) as u16).min(fs as u16);
                }
            }
        });
        Ok(())
    }

    /// Colour texture image (RGB, 8 bits per channel, row-major interleaved), flat-lit
    /// by the projector's mean intensity (the offset A: averaging the N phase-shifted
    /// patterns cancels the fringe, as in the paper's colour camera). Scaled so that a
    /// white lit surface is 255: value = rgb * (A^gamma + ambient) / (A^gamma + ambient)
    /// when lit, rgb * ambient / (A^gamma + ambient) when unlit. Noise-free.
    pub fn texture(&self, gb: &GeometryBuffer, model: &ImageModel) -> Result<Vec<u8>, RenderError> {
        let mut out = vec![0u8; 3 * gb.state.len()];
        self.texture_to(gb, model, &mut out)?;
        Ok(out)
    }

    /// As [`Renderer::texture`], writing into `out`, which must hold exactly 3 bytes
    /// per pixel (e.g. one frame's part of a whole capture's texture buffer).
    pub fn texture_to(&self, gb: &GeometryBuffer, model: &ImageModel, out: &mut [u8]) -> Result<(), RenderError> {
        model.validate()?;
        self.check_buffer(gb)?;
        if out.len() != 3 * gb.state.len() {
            return Err(RenderError::BadModel(format!(
                "output texture has {} bytes, the geometry buffer {} pixels (3 bytes each)",
                out.len(),
                gb.state.len()
            )));
        }
        let lit = model.offset.clamp(0.0, 1.0).powf(model.gamma);
        let norm = (lit + model.ambient).max(1e-12);
        let bg = [(model.background / norm * 255.0).round().clamp(0.0, 255.0) as u8; 3];
        let unlit = model.ambient / norm;
        let w = gb.width as usize;
        out.par_chunks_mut(3 * w.max(1)).enumerate().for_each(|(row, o)| {
            for (x, px) in o.chunks_exact_mut(3).enumerate() {
                let i = row * w + x;
                let f = match gb.state[i] {
                    PixelState::Background => None,
                    PixelState::Unlit => Some(unlit),
                    PixelState::Lit => Some(1.0),
                };
                let c = match f {
                    None => bg,
                    Some(f) => gb.rgb[i].map(|c| (c as f64 * f * 255.0).round().clamp(0.0, 255.0) as u8),
                };
                px.copy_from_slice(&c);
            }
        });
        Ok(())
    }

    fn check_buffer(&self, gb: &GeometryBuffer) -> Result<(), RenderError> {
        let cam = &self.rig.camera;
        let n = gb.width as usize * gb.height as usize;
        let lens = [gb.state.len(), gb.point.len(), gb.proj_uv.len(), gb.albedo.len(), gb.rgb.len()];
        if lens.iter().any(|&l| l != n) {
            return Err(RenderError::BadModel(format!(
                "geometry buffer arrays have lengths {lens:?}, expected {n} each"
            )));
        }
        if gb.width != cam.width || gb.height != cam.height {
            return Err(RenderError::BadModel(format!(
                "geometry buffer is {}x{}, the camera {}x{}",
                gb.width, gb.height, cam.width, cam.height
            )));
        }
        Ok(())
    }

    fn check(&self, gb: &GeometryBuffer, set: usize, step: u32, model: &ImageModel) -> Result<(), RenderError> {
        model.validate()?;
        self.check_buffer(gb)?;
        let Some(f) = self.rig.fringes.get(set) else {
            return Err(RenderError::BadPattern(format!(
                "fringe set {set} requested, the rig has {}",
                self.rig.fringes.len()
            )));
        };
        if step >= f.steps {
            return Err(RenderError::BadPattern(format!("step {step} requested, set {set} has {} steps", f.steps)));
        }
        if !(f.period.is_finite() && f.period > 0.0) {
            return Err(RenderError::BadPattern(format!("set {set} has period {}", f.period)));
        }
        Ok(())
    }

    /// Convenience: traces the mesh and shades one image of capture image number
    /// `image_index` (its pattern is `rig.pattern_of_image(image_index)`; the image
    /// number is also the noise key).
    pub fn render_mesh_image(
        &self,
        scene: &MeshScene,
        image_index: usize,
        model: &ImageModel,
    ) -> Result<Vec<u16>, RenderError> {
        if self.rig.patterns_per_block() == 0 {
            return Err(RenderError::BadPattern("the rig has no fringe patterns".into()));
        }
        let gb = self.trace_mesh(scene)?;
        let (set, step) = self.rig.pattern_of_image(image_index);
        self.shade(&gb, set, step, model, image_index as u64)
    }
}

/// Hit record of face `face` of the mesh, its normal taken from `normals`.
#[inline]
fn mesh_hit(scene: &MeshScene, normals: &[[f64; 3]], d: [f64; 3], t: f64, face: u32, b1: f64, b2: f64) -> PixelHit {
    let hit = scene.hit_with_normal(t, face as usize, b1, b2, normals[face as usize]);
    PixelHit { point: [t * d[0], t * d[1], t * d[2]], hit, face }
}

/// Noise-free intensity of pixel i as a fraction of full scale.
#[inline]
fn intensity(gb: &GeometryBuffer, i: usize, fringe: &crate::rig::FringeSet, step: u32, m: &ImageModel) -> f64 {
    match gb.state[i] {
        PixelState::Background => m.background,
        PixelState::Unlit => gb.albedo[i] as f64 * m.ambient,
        PixelState::Lit => {
            let [u, v] = gb.proj_uv[i];
            let p = fringe.pattern(step, u, v, m.offset, m.amplitude).clamp(0.0, 1.0);
            let p = if m.gamma == 1.0 { p } else { p.powf(m.gamma) };
            gb.albedo[i] as f64 * (p + m.ambient)
        }
    }
}

#[cfg(test)]
mod tests;

#[cfg(test)]
mod geometric_tests;
