//! The z-buffer rasterizer: deferred shading of supersampled triangle fragments.

use super::{RasterError, Rgb8Image};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// A rigid pose mapping mesh coordinates into the camera frame: X_cam = R X + t.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Default for Pose {
    fn default() -> Self {
        Pose { rotation: Matrix3::identity(), translation: Vector3::zeros() }
    }
}

impl Pose {
    /// Maps a mesh point into the camera frame.
    pub fn apply(&self, p: [f32; 3]) -> Vector3<f64> {
        self.rotation * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + self.translation
    }

    /// A pose turning the mesh about a point: rotation by `yaw_deg` about the camera's y
    /// axis and `pitch_deg` about its x axis, keeping `center` fixed. Handy for side views
    /// of a face that sits in front of the camera.
    pub fn orbit(center: [f64; 3], yaw_deg: f64, pitch_deg: f64) -> Pose {
        let (y, p) = (yaw_deg.to_radians(), pitch_deg.to_radians());
        let ry = Matrix3::new(y.cos(), 0.0, y.sin(), 0.0, 1.0, 0.0, -y.sin(), 0.0, y.cos());
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, p.cos(), -p.sin(), 0.0, p.sin(), p.cos());
        let r = rx * ry;
        let c = Vector3::new(center[0], center[1], center[2]);
        Pose { rotation: r, translation: c - r * c }
    }
}

/// A camera in the OpenCV convention (x right, y down, z forward; pixel centres at
/// integer coordinates, so pixel (i, j) covers [i - 0.5, i + 0.5) x [j - 0.5, j + 0.5)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Camera {
    /// Pinhole: u = fx x / z + cx, v = fy y / z + cy for camera-frame (x, y, z).
    Perspective { fx: f64, fy: f64, cx: f64, cy: f64, pose: Pose },
    /// Orthographic along +z: u = scale x + cx, v = scale y + cy (scale in pixels per
    /// mesh unit).
    Orthographic { scale: f64, cx: f64, cy: f64, pose: Pose },
}

impl Camera {
    /// An orthographic camera looking along +z of `pose`'s camera frame that fits the
    /// bounding box of `positions` into a `width` x `height` image, leaving `margin` (a
    /// fraction of the image size per side, in [0, 0.45]) free.
    pub fn orthographic_fit(
        positions: &[[f32; 3]],
        pose: Pose,
        width: u32,
        height: u32,
        margin: f64,
    ) -> Result<Camera, RasterError> {
        Self::orthographic_fit_all(&[positions], pose, width, height, margin)
    }

    /// [`Camera::orthographic_fit`] to the union of several frames, so that every tile
    /// of a sequence or morph grid shares one camera (same scale and framing).
    pub fn orthographic_fit_all(
        frames: &[&[[f32; 3]]],
        pose: Pose,
        width: u32,
        height: u32,
        margin: f64,
    ) -> Result<Camera, RasterError> {
        if frames.iter().all(|f| f.is_empty()) {
            return Err(RasterError::BadMesh("cannot fit a view to an empty mesh".into()));
        }
        if width == 0 || height == 0 || !(0.0..=0.45).contains(&margin) {
            return Err(RasterError::BadParameter(format!(
                "orthographic_fit needs a non-empty image and margin in [0, 0.45] (got {width}x{height}, {margin})"
            )));
        }
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for p in frames.iter().flat_map(|f| f.iter()) {
            let q = pose.apply(*p);
            if !q.iter().all(|c| c.is_finite()) {
                return Err(RasterError::BadMesh("non-finite vertex position".into()));
            }
            for k in 0..2 {
                lo[k] = lo[k].min(q[k]);
                hi[k] = hi[k].max(q[k]);
            }
        }
        let (w, h) = (width as f64, height as f64);
        let ext = [(hi[0] - lo[0]).max(1e-12), (hi[1] - lo[1]).max(1e-12)];
        let scale = (w * (1.0 - 2.0 * margin) / ext[0]).min(h * (1.0 - 2.0 * margin) / ext[1]);
        let mid = [(lo[0] + hi[0]) * 0.5, (lo[1] + hi[1]) * 0.5];
        // Image centre in OpenCV pixel coordinates is ((w - 1) / 2, (h - 1) / 2).
        Ok(Camera::Orthographic {
            scale,
            cx: (w - 1.0) * 0.5 - scale * mid[0],
            cy: (h - 1.0) * 0.5 - scale * mid[1],
            pose,
        })
    }

    fn pose(&self) -> &Pose {
        match self {
            Camera::Perspective { pose, .. } | Camera::Orthographic { pose, .. } => pose,
        }
    }

    /// Projects a camera-frame point to pixel coordinates and depth (camera z); `None`
    /// when a perspective point is not in front of the camera.
    fn project_cam(&self, q: &Vector3<f64>) -> Option<[f64; 3]> {
        match *self {
            Camera::Perspective { fx, fy, cx, cy, .. } => {
                if q.z <= 0.0 {
                    None
                } else {
                    Some([fx * q.x / q.z + cx, fy * q.y / q.z + cy, q.z])
                }
            }
            Camera::Orthographic { scale, cx, cy, .. } => Some([scale * q.x + cx, scale * q.y + cy, q.z]),
        }
    }

    /// Projects a mesh point to pixel coordinates (u, v) and camera depth z.
    pub fn project(&self, p: [f32; 3]) -> Option<[f64; 3]> {
        self.project_cam(&self.pose().apply(p))
    }

    fn check(&self) -> Result<(), RasterError> {
        let (vals, pose): (Vec<f64>, &Pose) = match self {
            Camera::Perspective { fx, fy, cx, cy, pose } => (vec![*fx, *fy, *cx, *cy], pose),
            Camera::Orthographic { scale, cx, cy, pose } => (vec![*scale, *cx, *cy], pose),
        };
        if !vals.iter().all(|v| v.is_finite()) || vals[0] <= 0.0 || (vals.len() == 4 && vals[1] <= 0.0) {
            return Err(RasterError::BadParameter(
                "camera parameters must be finite with positive focal lengths / scale".into(),
            ));
        }
        if !pose.rotation.iter().chain(pose.translation.iter()).all(|v| v.is_finite()) {
            return Err(RasterError::BadParameter("camera pose must be finite".into()));
        }
        Ok(())
    }
}

/// Rendering parameters. Colours are sRGB; shading runs in linear light.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderParams {
    /// Output size in pixels; default 512 x 512 (one contact-sheet tile).
    pub width: u32,
    pub height: u32,
    /// Background colour; default white, as in the paper's figures.
    pub background: [u8; 3],
    /// Surface colour when no per-vertex colours are given; default light grey (200).
    pub base_color: [u8; 3],
    /// Direction from the surface towards the (directional) light in the camera frame;
    /// default (-0.3, -0.4, -1): from the upper left of the camera.
    pub light_dir: [f64; 3],
    /// Ambient term; default 0.15.
    pub ambient: f64,
    /// Lambert diffuse weight; default 0.8.
    pub diffuse: f64,
    /// Blinn-Phong specular weight (white highlight); default 0.12, "a little".
    pub specular: f64,
    /// Blinn-Phong exponent; default 40.
    pub shininess: f64,
    /// Supersampling factor per axis (s x s samples per pixel, box filtered); 1..=8,
    /// default 3 (9 samples: smooth silhouettes at modest cost).
    pub supersample: u32,
    /// Triangles with a vertex closer than this to a perspective camera's plane are
    /// skipped (no clipping); default 1e-3 mesh units.
    pub near: f64,
    /// Output rows per parallel work item; default 8. Does not change the result.
    pub band_rows: u32,
}

impl Default for RenderParams {
    fn default() -> Self {
        RenderParams {
            width: 512,
            height: 512,
            background: [255, 255, 255],
            base_color: [200, 200, 200],
            light_dir: [-0.3, -0.4, -1.0],
            ambient: 0.15,
            diffuse: 0.8,
            specular: 0.12,
            shininess: 40.0,
            supersample: 3,
            near: 1e-3,
            band_rows: 8,
        }
    }
}

/// The rendered image with per-pixel geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOutput {
    pub image: Rgb8Image,
    /// Nearest camera depth (z) among the pixel's covered samples; `None` if uncovered.
    pub depth: Vec<Option<f32>>,
    /// Fraction of the pixel's samples covered by the mesh, in [0, 1].
    pub coverage: Vec<f32>,
}

pub(crate) fn srgb_to_linear(c: u8) -> f32 {
    let x = c as f32 / 255.0;
    if x <= 0.04045 {
        x / 12.92
    } else {
        ((x + 0.055) / 1.055).powf(2.4)
    }
}

pub(crate) fn linear_to_srgb(x: f32) -> u8 {
    let x = x.clamp(0.0, 1.0);
    let s = if x <= 0.003_130_8 { x * 12.92 } else { 1.055 * x.powf(1.0 / 2.4) - 0.055 };
    (s * 255.0).round().clamp(0.0, 255.0) as u8
}

/// Linear-to-sRGB encoding through a table (16385 entries: below one 8-bit level of
/// error everywhere except the very darkest tones, where it is within one level).
struct SrgbLut(Vec<u8>);

impl SrgbLut {
    const N: usize = 16384;
    fn new() -> Self {
        SrgbLut((0..=Self::N).map(|i| linear_to_srgb(i as f32 / Self::N as f32)).collect())
    }
    fn encode(&self, x: f32) -> u8 {
        // x is clamped to [0, 1], so adding 0.5 and truncating rounds to nearest
        // (without a libm call on baseline x86-64).
        let i = (x.clamp(0.0, 1.0) * Self::N as f32 + 0.5) as usize;
        self.0[i.min(Self::N)]
    }
}

struct Setup {
    tri: u32,
    x0: i64,
    x1: i64,
    y0: i64,
    y1: i64,
}

/// Renders a triangle mesh. `normals` (per vertex, mesh frame) default to area-weighted
/// normals; `colors` (per vertex, sRGB) default to `params.base_color`. Lighting is
/// two-sided, so open scans look right from either side. Runs on the caller's rayon
/// pool, in bands of rows; the result is identical for any thread count because every
/// pixel is computed from the triangles in index order (ties in depth go to the lower
/// index).
pub fn render(
    positions: &[[f32; 3]],
    triangles: &[[u32; 3]],
    normals: Option<&[[f32; 3]]>,
    colors: Option<&[[u8; 3]]>,
    camera: &Camera,
    params: &RenderParams,
) -> Result<RenderOutput, RasterError> {
    let p = params;
    if p.width == 0 || p.height == 0 || p.width > 16384 || p.height > 16384 {
        return Err(RasterError::BadParameter(format!("image size {}x{} must be in 1..=16384", p.width, p.height)));
    }
    if !(1..=8).contains(&p.supersample) {
        return Err(RasterError::BadParameter(format!("supersample {} must be in 1..=8", p.supersample)));
    }
    let shade_vals = [p.ambient, p.diffuse, p.specular, p.shininess, p.near];
    if !shade_vals.iter().all(|v| v.is_finite() && *v >= 0.0) {
        return Err(RasterError::BadParameter(
            "ambient, diffuse, specular, shininess and near must be finite and >= 0".into(),
        ));
    }
    let l = Vector3::new(p.light_dir[0], p.light_dir[1], p.light_dir[2]);
    if !(l.norm().is_finite() && l.norm() > 0.0) {
        return Err(RasterError::BadParameter("light_dir must be a finite non-zero vector".into()));
    }
    let light = l.normalize();
    camera.check()?;
    let n = positions.len();
    if let Some(v) = positions.iter().position(|q| !q.iter().all(|c| c.is_finite())) {
        return Err(RasterError::BadMesh(format!("vertex {v} has a non-finite coordinate")));
    }
    for (t, tri) in triangles.iter().enumerate() {
        if let Some(&i) = tri.iter().find(|&&i| i as usize >= n) {
            return Err(RasterError::BadMesh(format!("triangle {t} refers to vertex {i} of {n}")));
        }
    }
    if let Some(c) = colors {
        if c.len() != n {
            return Err(RasterError::BadMesh(format!("{} colours for {n} vertices", c.len())));
        }
    }
    let computed;
    let nrm: &[[f32; 3]] = match normals {
        Some(v) => {
            if v.len() != n {
                return Err(RasterError::BadMesh(format!("{} normals for {n} vertices", v.len())));
            }
            if !v.iter().all(|q| q.iter().all(|c| c.is_finite())) {
                return Err(RasterError::BadMesh("non-finite normal".into()));
            }
            v
        }
        None => {
            computed = crate::output::kernel::export::vertex_normals(positions, triangles);
            &computed
        }
    };
    let pose = *camera.pose();
    let s = p.supersample as i64;
    let (ws, hs) = (p.width as i64 * s, p.height as i64 * s);
    // Camera-frame positions and normals, and supersampled screen coordinates.
    let cam: Vec<Vector3<f64>> = positions.par_iter().map(|q| pose.apply(*q)).collect();
    let cnorm: Vec<Vector3<f64>> =
        nrm.par_iter().map(|q| pose.rotation * Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)).collect();
    let perspective = matches!(camera, Camera::Perspective { .. });
    let screen: Vec<Option<[f64; 3]>> = cam
        .par_iter()
        .map(|q| {
            if perspective && q.z <= p.near {
                return None;
            }
            camera
                .project_cam(q)
                .map(|u| [(u[0] + 0.5) * s as f64 - 0.5, (u[1] + 0.5) * s as f64 - 0.5, u[2]])
                .filter(|u| u.iter().all(|c| c.is_finite()))
        })
        .collect();
    let albedo: Vec<[f32; 3]> = match colors {
        Some(c) => c.iter().map(|c| c.map(srgb_to_linear)).collect(),
        None => vec![p.base_color.map(srgb_to_linear); 1],
    };
    let setups: Vec<Setup> = triangles
        .par_iter()
        .enumerate()
        .filter_map(|(t, tri)| {
            let a = screen[tri[0] as usize]?;
            let b = screen[tri[1] as usize]?;
            let c = screen[tri[2] as usize]?;
            let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
            if area == 0.0 || !area.is_finite() {
                return None;
            }
            let x0 = a[0].min(b[0]).min(c[0]).ceil().max(0.0);
            let x1 = a[0].max(b[0]).max(c[0]).floor().min((ws - 1) as f64);
            let y0 = a[1].min(b[1]).min(c[1]).ceil().max(0.0);
            let y1 = a[1].max(b[1]).max(c[1]).floor().min((hs - 1) as f64);
            if x0 > x1 || y0 > y1 {
                return None;
            }
            Some(Setup { tri: t as u32, x0: x0 as i64, x1: x1 as i64, y0: y0 as i64, y1: y1 as i64 })
        })
        .collect();

    let bg = p.background.map(srgb_to_linear);
    let lut = SrgbLut::new();
    let spec_cutoff = if p.specular > 0.0 && p.shininess > 0.0 {
        (1e-4f64 / p.specular).min(1.0).powf(1.0 / p.shininess)
    } else {
        2.0
    };
    let band = p.band_rows.max(1) as usize;
    let w = p.width as usize;
    let h = p.height as usize;
    let mut data = vec![0u8; 3 * w * h];
    let mut depth = vec![None; w * h];
    let mut coverage = vec![0f32; w * h];
    data.par_chunks_mut(3 * w * band)
        .zip(depth.par_chunks_mut(w * band))
        .zip(coverage.par_chunks_mut(w * band))
        .enumerate()
        .for_each(|(bi, ((out, dout), cout))| {
            let rows = out.len() / (3 * w);
            let sy0 = (bi * band) as i64 * s;
            let sy1 = sy0 + rows as i64 * s; // exclusive
            let bw = ws as usize;
            let nsamp = bw * (rows * s as usize);
            let mut zbuf = vec![f64::INFINITY; nsamp];
            let mut tid = vec![u32::MAX; nsamp];
            let mut bary = vec![[0f64; 3]; nsamp];
            for st in &setups {
                if st.y1 < sy0 || st.y0 >= sy1 {
                    continue;
                }
                let tri = triangles[st.tri as usize];
                let a = screen[tri[0] as usize].unwrap_or([0.0; 3]);
                let b = screen[tri[1] as usize].unwrap_or([0.0; 3]);
                let c = screen[tri[2] as usize].unwrap_or([0.0; 3]);
                let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
                let inv_area = 1.0 / area;
                let iz = [1.0 / a[2], 1.0 / b[2], 1.0 / c[2]];
                for y in st.y0.max(sy0)..=st.y1.min(sy1 - 1) {
                    let fy = y as f64;
                    let row = (y - sy0) as usize * bw;
                    for x in st.x0..=st.x1 {
                        let fx = x as f64;
                        let w0 = (b[0] - fx) * (c[1] - fy) - (b[1] - fy) * (c[0] - fx);
                        let w1 = (c[0] - fx) * (a[1] - fy) - (c[1] - fy) * (a[0] - fx);
                        let w2 = (a[0] - fx) * (b[1] - fy) - (a[1] - fy) * (b[0] - fx);
                        let inside = (w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0) || (w0 <= 0.0 && w1 <= 0.0 && w2 <= 0.0);
                        if !inside {
                            continue;
                        }
                        let l = [w0 * inv_area, w1 * inv_area, w2 * inv_area];
                        let i = row + x as usize;
                        // Perspective: 1/z is affine in screen space; the
                        // perspective-correct weights are l_k z / z_k.
                        let z = if perspective {
                            1.0 / (l[0] * iz[0] + l[1] * iz[1] + l[2] * iz[2])
                        } else {
                            l[0] * a[2] + l[1] * b[2] + l[2] * c[2]
                        };
                        if z < zbuf[i] {
                            let q =
                                if perspective { [l[0] * iz[0] * z, l[1] * iz[1] * z, l[2] * iz[2] * z] } else { l };
                            zbuf[i] = z;
                            tid[i] = st.tri;
                            bary[i] = q;
                        }
                    }
                }
            }
            // Deferred shading and box-filter downsampling. Within one output pixel,
            // samples that hit the same triangle are shaded once at their mean
            // barycentric coordinates (as multisample anti-aliasing does): silhouettes
            // and occlusion edges keep the full supersampled coverage while the shading
            // cost stays near one evaluation per pixel.
            let inv = 1.0 / (s * s) as f32;
            let ss = s as usize;
            let mut groups: Vec<(u32, u32, [f64; 3])> = Vec::with_capacity(ss * ss);
            for r in 0..rows {
                for px in 0..w {
                    groups.clear();
                    let mut covered = 0u32;
                    let mut background = 0u32;
                    let mut zmin = f64::INFINITY;
                    for sy in 0..ss {
                        let base = (r * ss + sy) * bw + px * ss;
                        for i in base..base + ss {
                            let t = tid[i];
                            if t == u32::MAX {
                                background += 1;
                                continue;
                            }
                            covered += 1;
                            zmin = zmin.min(zbuf[i]);
                            match groups.iter_mut().find(|g| g.0 == t) {
                                Some(g) => {
                                    g.1 += 1;
                                    for (acc, b) in g.2.iter_mut().zip(bary[i]) {
                                        *acc += b;
                                    }
                                }
                                None => groups.push((t, 1, bary[i])),
                            }
                        }
                    }
                    let mut acc = [0f32; 3];
                    for k in 0..3 {
                        acc[k] = bg[k] * background as f32;
                    }
                    for &(t, cnt, q) in &groups {
                        let c = cnt as f64;
                        let q = [q[0] / c, q[1] / c, q[2] / c];
                        let col = shade(
                            t,
                            q,
                            triangles,
                            &cam,
                            &cnorm,
                            &albedo,
                            colors.is_some(),
                            perspective,
                            &light,
                            spec_cutoff,
                            p,
                        );
                        for k in 0..3 {
                            acc[k] += col[k] * cnt as f32;
                        }
                    }
                    let o = r * w + px;
                    for k in 0..3 {
                        out[3 * o + k] = lut.encode(acc[k] * inv);
                    }
                    cout[o] = covered as f32 * inv;
                    dout[o] = if covered > 0 && zmin.is_finite() { Some(zmin as f32) } else { None };
                }
            }
        });
    Ok(RenderOutput { image: Rgb8Image { width: p.width, height: p.height, data }, depth, coverage })
}

#[allow(clippy::too_many_arguments)]
fn shade(
    t: u32,
    q: [f64; 3],
    triangles: &[[u32; 3]],
    cam: &[Vector3<f64>],
    cnorm: &[Vector3<f64>],
    albedo: &[[f32; 3]],
    per_vertex: bool,
    perspective: bool,
    light: &Vector3<f64>,
    spec_cutoff: f64,
    p: &RenderParams,
) -> [f32; 3] {
    let tri = triangles[t as usize].map(|i| i as usize);
    let pos = cam[tri[0]] * q[0] + cam[tri[1]] * q[1] + cam[tri[2]] * q[2];
    let mut nrm = cnorm[tri[0]] * q[0] + cnorm[tri[1]] * q[1] + cnorm[tri[2]] * q[2];
    if nrm.norm().is_nan() || nrm.norm() <= 1e-12 {
        nrm = (cam[tri[1]] - cam[tri[0]]).cross(&(cam[tri[2]] - cam[tri[0]]));
    }
    let nn = nrm.norm();
    let mut nrm = if nn > 0.0 && nn.is_finite() { nrm / nn } else { Vector3::new(0.0, 0.0, -1.0) };
    let view = if perspective && pos.norm() > 0.0 { -pos.normalize() } else { Vector3::new(0.0, 0.0, -1.0) };
    if nrm.dot(&view) < 0.0 {
        nrm = -nrm;
    }
    let base = if per_vertex {
        let a = albedo[tri[0]];
        let b = albedo[tri[1]];
        let c = albedo[tri[2]];
        [0, 1, 2].map(|k| (a[k] as f64 * q[0] + b[k] as f64 * q[1] + c[k] as f64 * q[2]) as f32)
    } else {
        albedo[0]
    };
    let diff = nrm.dot(light).max(0.0);
    let half = light + view;
    // The highlight is skipped where it would add less than 1e-4 (most of the surface),
    // which saves the power function there.
    let spec = if diff > 0.0 && half.norm() > 0.0 {
        let c = nrm.dot(&half.normalize());
        if c > spec_cutoff {
            c.powf(p.shininess)
        } else {
            0.0
        }
    } else {
        0.0
    };
    let lum = p.ambient + p.diffuse * diff;
    base.map(|b| ((b as f64 * lum + p.specular * spec) as f32).clamp(0.0, 1.0))
}

/// Per-vertex colours sampled from a texture image (e.g. the capture's colour camera)
/// at each vertex's projection through `camera`, with bilinear interpolation. Vertices
/// projecting outside the image (or behind a perspective camera) get `fallback`.
/// Occlusion is not tested: for a face seen by its own capture camera this is harmless.
pub fn sample_texture_at_projection(
    texture: &Rgb8Image,
    camera: &Camera,
    positions: &[[f32; 3]],
    fallback: [u8; 3],
) -> Result<Vec<[u8; 3]>, RasterError> {
    camera.check()?;
    let uv: Vec<Option<[f64; 2]>> = positions.par_iter().map(|&pt| camera.project(pt).map(|p| [p[0], p[1]])).collect();
    sample_texture_uv(texture, &uv, fallback)
}

/// Per-vertex colours sampled bilinearly from a texture image at given pixel
/// coordinates (`None`, non-finite or outside the image: `fallback`). Lets a caller
/// project with its own camera model (e.g. one with lens distortion).
pub fn sample_texture_uv(
    texture: &Rgb8Image,
    uv: &[Option<[f64; 2]>],
    fallback: [u8; 3],
) -> Result<Vec<[u8; 3]>, RasterError> {
    if texture.data.len() != 3 * texture.width as usize * texture.height as usize
        || texture.width == 0
        || texture.height == 0
    {
        return Err(RasterError::BadParameter("texture image has an inconsistent size".into()));
    }
    let (w, h) = (texture.width as f64, texture.height as f64);
    Ok(uv
        .par_iter()
        .map(|&p| {
            let Some([u, v]) = p else {
                return fallback;
            };
            if !(u.is_finite() && v.is_finite()) || u < 0.0 || v < 0.0 || u > w - 1.0 || v > h - 1.0 {
                return fallback;
            }
            let (x0, y0) = (u.floor() as i64, v.floor() as i64);
            let (fx, fy) = (u - x0 as f64, v - y0 as f64);
            let g = |x: i64, y: i64| {
                texture.get(x.min(texture.width as i64 - 1), y.min(texture.height as i64 - 1)).unwrap_or(fallback)
            };
            let (c00, c10, c01, c11) = (g(x0, y0), g(x0 + 1, y0), g(x0, y0 + 1), g(x0 + 1, y0 + 1));
            [0, 1, 2].map(|k| {
                let top = c00[k] as f64 * (1.0 - fx) + c10[k] as f64 * fx;
                let bot = c01[k] as f64 * (1.0 - fx) + c11[k] as f64 * fx;
                (top * (1.0 - fy) + bot * fy).round().clamp(0.0, 255.0) as u8
            })
        })
        .collect())
}
