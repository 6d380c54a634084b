//! Test and benchmark helpers: loading the generic model JSON and making
//! synthetic scans from the rig itself. Not used by the kernels (which never
//! read files); public so that examples and the integrator's tests can share
//! them.

use crate::register::kernel::rigid::Similarity;
use crate::track::kernel::rig::{CoarseRig, RigModel};
use crate::track::kernel::TrackError;
use nalgebra::Vector3;

/// The coarse level of the generic face model, as owned data.
#[derive(Debug, Clone)]
pub struct CoarseModel {
    /// Vertex positions (model frame, mm).
    pub positions: Vec<[f64; 3]>,
    /// Triangles.
    pub triangles: Vec<[u32; 3]>,
    /// Region names.
    pub region_names: Vec<String>,
    /// Soft region weights, row-major.
    pub region_weights: Vec<f64>,
    /// Feature points.
    pub feature_points: Vec<(String, u32)>,
    /// Triangles of the fine level.
    pub fine_triangles: Vec<[u32; 3]>,
    /// Fine vertex = sum of weight x coarse vertex (the model's
    /// `fine_stencils`; an interpolating subdivision, so the fine surface
    /// passes through the coarse vertices and is smoother between them).
    pub fine_stencils: Vec<Vec<(u32, f64)>>,
}

impl CoarseModel {
    /// Parses the `coarse` level, `region_names` and `feature_points` of the
    /// face model JSON text.
    pub fn from_json(text: &str) -> Result<Self, String> {
        let v: serde_json::Value = serde_json::from_str(text).map_err(|e| e.to_string())?;
        let c = &v["coarse"];
        let num = |x: &serde_json::Value| x.as_f64().ok_or("not a number".to_string());
        let positions = c["positions"]
            .as_array()
            .ok_or("coarse.positions missing")?
            .iter()
            .map(|p| Ok([num(&p[0])?, num(&p[1])?, num(&p[2])?]))
            .collect::<Result<Vec<_>, String>>()?;
        let triangles = c["triangles"]
            .as_array()
            .ok_or("coarse.triangles missing")?
            .iter()
            .map(|t| {
                let g = |k: usize| t[k].as_u64().map(|x| x as u32).ok_or("bad index");
                Ok([g(0)?, g(1)?, g(2)?])
            })
            .collect::<Result<Vec<_>, &str>>()?;
        let region_weights = c["region_weights"]
            .as_array()
            .ok_or("coarse.region_weights missing")?
            .iter()
            .map(num)
            .collect::<Result<Vec<_>, String>>()?;
        let region_names = v["region_names"]
            .as_array()
            .ok_or("region_names missing")?
            .iter()
            .map(|s| s.as_str().map(String::from).ok_or("bad region name"))
            .collect::<Result<Vec<_>, &str>>()?;
        let feature_points = v["feature_points"]
            .as_array()
            .ok_or("feature_points missing")?
            .iter()
            .map(|f| {
                Ok((
                    f["name"].as_str().ok_or("bad feature name")?.to_string(),
                    f["vertex"].as_u64().ok_or("bad feature vertex")? as u32,
                ))
            })
            .collect::<Result<Vec<_>, &str>>()?;
        let fine_triangles = v["fine"]["triangles"]
            .as_array()
            .ok_or("fine.triangles missing")?
            .iter()
            .map(|t| {
                let g = |k: usize| t[k].as_u64().map(|x| x as u32).ok_or("bad index");
                Ok([g(0)?, g(1)?, g(2)?])
            })
            .collect::<Result<Vec<_>, &str>>()?;
        let fine_stencils = v["fine_stencils"]
            .as_array()
            .ok_or("fine_stencils missing")?
            .iter()
            .map(|st| {
                st.as_array()
                    .ok_or("bad stencil")?
                    .iter()
                    .map(|e| {
                        Ok((
                            e[0].as_u64().ok_or("bad stencil index")? as u32,
                            e[1].as_f64().ok_or("bad stencil weight")?,
                        ))
                    })
                    .collect::<Result<Vec<_>, &str>>()
            })
            .collect::<Result<Vec<_>, &str>>()?;
        Ok(Self { fine_triangles, fine_stencils, positions, triangles, region_names, region_weights, feature_points })
    }

    /// The coarse level of a built face model.
    pub fn from_face_model(m: &crate::face::kernel::FaceModel) -> Self {
        CoarseModel {
            positions: m.coarse.positions.clone(),
            triangles: m.coarse.triangles.clone(),
            region_names: crate::face::kernel::REGION_NAMES.iter().map(|s| s.to_string()).collect(),
            region_weights: m.coarse.region_weights.clone(),
            feature_points: m.feature_points.iter().map(|f| (f.name.clone(), f.vertex)).collect(),
            fine_triangles: m.fine.triangles.clone(),
            fine_stencils: m.fine_stencils(),
        }
    }

    /// Borrowed view for [`CoarseRig::new`].
    pub fn view(&self) -> RigModel<'_> {
        RigModel {
            positions: &self.positions,
            triangles: &self.triangles,
            region_names: &self.region_names,
            region_weights: &self.region_weights,
            feature_points: &self.feature_points,
        }
    }

    /// Fine-level vertices from coarse ones (any frame: the stencils are
    /// affine combinations).
    pub fn fine_vertices(&self, coarse: &[[f64; 3]]) -> Vec<[f64; 3]> {
        self.fine_stencils
            .iter()
            .map(|st| {
                let mut p = [0.0; 3];
                for &(i, w) in st {
                    for c in 0..3 {
                        p[c] += w * coarse[i as usize][c];
                    }
                }
                p
            })
            .collect()
    }

    /// The rig of this model.
    pub fn rig(&self) -> Result<CoarseRig, TrackError> {
        CoarseRig::new(&self.view())
    }
}

/// A small deterministic random generator (SplitMix64).
#[derive(Debug, Clone)]
pub struct Rng(pub u64);

impl Rng {
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u = self.uniform().max(1e-300);
        let v = self.uniform();
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

/// Options of a synthetic scan.
#[derive(Debug, Clone)]
pub struct ScanOptions {
    /// Samples per mm^2 of camera-facing surface.
    pub density: f64,
    /// Gaussian noise per coordinate (mm).
    pub sigma: f64,
    /// Spherical holes (camera-frame centre, radius mm).
    pub holes: Vec<([f64; 3], f64)>,
    /// Keep only points with camera x above this (mm), e.g. half a face.
    pub min_x: f64,
    /// Random seed.
    pub seed: u64,
}

impl Default for ScanOptions {
    fn default() -> Self {
        Self { density: 1.0, sigma: 0.05, holes: Vec::new(), min_x: f64::NEG_INFINITY, seed: 1 }
    }
}

/// Samples the camera-facing triangles of a camera-frame mesh uniformly.
pub fn sample_mesh(vertices: &[[f64; 3]], triangles: &[[u32; 3]], opt: &ScanOptions) -> Vec<[f64; 3]> {
    let mut rng = Rng(opt.seed);
    let mut out = Vec::new();
    let v = |i: u32| Vector3::new(vertices[i as usize][0], vertices[i as usize][1], vertices[i as usize][2]);
    for t in triangles {
        let (a, b, c) = (v(t[0]), v(t[1]), v(t[2]));
        let n = (b - a).cross(&(c - a));
        let centroid = (a + b + c) / 3.0;
        if n.dot(&centroid) >= 0.0 {
            continue;
        }
        let area = 0.5 * n.norm();
        let expect = area * opt.density;
        let mut k = expect.floor() as usize;
        if rng.uniform() < expect - k as f64 {
            k += 1;
        }
        for _ in 0..k {
            let mut s = rng.uniform();
            let mut r = rng.uniform();
            if s + r > 1.0 {
                s = 1.0 - s;
                r = 1.0 - r;
            }
            let mut p = a + (b - a) * s + (c - a) * r;
            if p.x < opt.min_x {
                continue;
            }
            if opt.holes.iter().any(|(h, rad)| (p - Vector3::new(h[0], h[1], h[2])).norm() < *rad) {
                continue;
            }
            for q in 0..3 {
                p[q] += opt.sigma * rng.normal();
            }
            out.push([p.x, p.y, p.z]);
        }
    }
    out
}

/// A synthetic scan of the rig at `params` and `pose`.
pub fn rig_scan(
    rig: &CoarseRig,
    params: &[f64],
    pose: &Similarity,
    opt: &ScanOptions,
) -> Result<Vec<[f64; 3]>, TrackError> {
    let v = rig.deform(params, pose)?;
    Ok(sample_mesh(&v, rig.triangles(), opt))
}

/// A synthetic scan of the rig at `params` and `pose`, sampled on the fine
/// (subdivided) level of `model`: a smooth surface through the coarse
/// vertices, closer to a real face than the faceted coarse mesh.
pub fn fine_scan(
    model: &CoarseModel,
    rig: &CoarseRig,
    params: &[f64],
    pose: &Similarity,
    opt: &ScanOptions,
) -> Result<Vec<[f64; 3]>, TrackError> {
    let v = rig.deform(params, pose)?;
    let f = model.fine_vertices(&v);
    Ok(sample_mesh(&f, &model.fine_triangles, opt))
}
