//! The coarse deformable face rig: 20 named parameters plus head pose.
//!
//! Every parameter except `jaw_open` is a displacement field on the subject's
//! base coarse mesh, linear in the parameter: `D_k(i) = g_k(i) d_k(i)`, where
//! the falloff `g_k(i) = m_k(i) phi(|b_i - c_k| / rho_k)` multiplies a region
//! mask `m_k(i) = sum_r alpha_{k,r} w_{i,r}` (the model's soft region weights,
//! so the falloff between regions is as smooth as those weights) by a compact
//! radial kernel `phi(s) = (1 - s^2)^2` (C1, zero beyond `s = 1`) around a
//! centre `c_k` placed at feature points. The field is normalised so that the
//! parameter's main feature point moves exactly 1 mm at parameter value 1:
//! the unit of every such parameter is "mm of displacement of its main
//! feature point". Radii are given for the generic model and scaled by the
//! subject's face width (distance between `face_left_side` and
//! `face_right_side`, 154.9 mm on the generic model).
//!
//! `jaw_open` (degrees) rotates the jaw, chin and lower lip about a hinge axis
//! through a point behind and below the line between the face sides (the
//! ears' line), weighted per vertex by the soft jaw weight; the local
//! displacements of the other parameters ride along with that rotation:
//!
//! `u_i = h + Rot(axis, w_i theta) (b_i + sum_k p_k D_k(i) - h)`,
//! `x_i = s R u_i + t` (the head pose, a `Similarity` from the model frame to
//! the camera frame; `R` includes the axis flip between the model frame,
//! +Y up and +Z toward the camera, and the camera frame, y down, z forward).
//!
//! Directions are in the model frame (+X subject left, +Y up, +Z toward the
//! camera); the `_R` parameters are the mirror images (X negated, left and
//! right regions and feature points swapped) of the `_L` ones.

use crate::register::kernel::rigid::Similarity;
use crate::track::kernel::TrackError;
use nalgebra::{Rotation3, Unit, Vector3};

/// Number of expression parameters of the rig.
pub const NUM_PARAMS: usize = 20;
/// Number of pose unknowns (rotation increment, translation increment).
pub const NUM_POSE: usize = 6;
/// Number of columns of the Jacobian: parameters, then pose.
pub const NUM_VARS: usize = NUM_PARAMS + NUM_POSE;

/// Generic face width (mm) between `face_left_side` and `face_right_side`;
/// the radii below are for this width and scale with the subject's.
const GENERIC_WIDTH: f64 = 154.9;

/// One parameter of the rig: its name, unit, plausible range and geometric
/// definition.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamSpec {
    /// Name an animator understands.
    pub name: &'static str,
    /// Unit of the parameter value.
    pub unit: &'static str,
    /// Lower box bound used by the fit (plausible range).
    pub lower: f64,
    /// Upper box bound used by the fit.
    pub upper: f64,
    /// Geometric definition (model frame: +X subject left, +Y up, +Z front).
    pub definition: &'static str,
}

macro_rules! spec {
    ($n:expr, $u:expr, $lo:expr, $hi:expr, $d:expr) => {
        ParamSpec { name: $n, unit: $u, lower: $lo, upper: $hi, definition: $d }
    };
}

const MM: &str = "mm of the main feature point";

/// The rig's parameters, in the order of the parameter vector.
pub const PARAMS: [ParamSpec; NUM_PARAMS] = [
    spec!("jaw_open", "degrees", -5.0, 25.0,
        "rotation of jaw, chin, lower lip (mouth corners half) about the hinge axis (face-side to face-side direction, through a point 0.1 face heights below and behind the face sides' midpoint); positive opens; chin_bottom moves ~2.3 mm per degree on the generic model"),
    spec!("lip_corner_pull_L", MM, -3.0, 15.0,
        "mouth_corner_left moves outward, up and back (0.55, 0.65, -0.5 normalised); radius 45 mm; mouth corner, left cheek and jaw 1, lips 0.6, chin 0.3, nose 0.2"),
    spec!("lip_corner_pull_R", MM, -3.0, 15.0, "mirror of lip_corner_pull_L"),
    spec!("lip_stretch_L", MM, -3.0, 12.0,
        "mouth_corner_left moves outward, slightly down and back (0.85, -0.35, -0.3); radius 25 mm; corner, lips, half the left cheek and jaw"),
    spec!("lip_stretch_R", MM, -3.0, 12.0, "mirror of lip_stretch_L"),
    spec!("upper_lip_raise", MM, -3.0, 8.0,
        "upper_lip_top_mid moves up and slightly forward (0, 0.9, 0.3); radius 30 mm around it; upper lip, corners 0.4, nose and cheeks 0.2"),
    spec!("lower_lip_depress", MM, -3.0, 8.0,
        "lower_lip_bottom_mid moves down and slightly forward (0, -0.9, 0.3); radius 28 mm; lower lip, chin 0.5, corners 0.4"),
    spec!("lip_pucker", MM, -3.0, 10.0,
        "both lips move forward (+Z) and toward the mouth centre (0.6 mm per half mouth width of in-plane offset); radius 35 mm around the mouth centre; unit at upper_lip_top_mid"),
    spec!("cheek_raise_L", MM, -3.0, 8.0,
        "cheek_left moves up and forward (0.15, 0.85, 0.5); radius 40 mm; left cheek, eye 0.3, mouth corner 0.3"),
    spec!("cheek_raise_R", MM, -3.0, 8.0, "mirror of cheek_raise_L"),
    spec!("brow_inner_raise_L", MM, -3.0, 12.0,
        "left_brow_inner moves up along the surface (+Y projected on its tangent plane); radius 35 mm; left brow and forehead 1, eye 0.3"),
    spec!("brow_inner_raise_R", MM, -3.0, 12.0, "mirror of brow_inner_raise_L"),
    spec!("brow_outer_raise_L", MM, -3.0, 12.0,
        "left_brow_outer moves up along the surface; radius 35 mm; left brow and forehead 1, eye 0.3"),
    spec!("brow_outer_raise_R", MM, -3.0, 12.0, "mirror of brow_outer_raise_L"),
    spec!("brow_lower", MM, -3.0, 8.0,
        "both brows move down and toward the midline (-0.5 tanh(x/8), -0.85, 0); radius 30 mm around the midpoint of the inner brow points; brows, forehead 0.8, nose 0.5; unit at left_brow_inner"),
    spec!("eye_squint_L", MM, -2.0, 5.0,
        "left_eye_lower_lid_mid moves up (0, 1, 0.2); radius 14 mm; left eye, cheek 0.6"),
    spec!("eye_squint_R", MM, -2.0, 5.0, "mirror of eye_squint_L"),
    spec!("nose_wrinkle", MM, -2.0, 6.0,
        "both nose wings move up and back (0, 0.9, -0.3), one kernel of radius 14 mm at each of nose_alar_left/right; nose, cheeks 0.4, upper lip 0.3; unit at nose_alar_left"),
    spec!("lip_corner_back_L", MM, -2.0, 10.0,
        "mouth_corner_left moves back and slightly outward (0.25, 0, -1), the dimpler (FACS AU14, the buccinator); radius 25 mm; mouth corner 1, lips 0.6, left cheek 0.5, jaw 0.3"),
    spec!("lip_corner_back_R", MM, -2.0, 10.0, "mirror of lip_corner_back_L"),
];

/// Index of a parameter by name.
pub fn param_index(name: &str) -> Option<usize> {
    PARAMS.iter().position(|p| p.name == name)
}

/// Region names the rig needs (the model's `region_names`).
pub const REQUIRED_REGIONS: [&str; 14] = crate::face::kernel::REGION_NAMES;

/// Feature points the rig needs.
pub const REQUIRED_FEATURES: [&str; 18] = [
    "face_left_side",
    "face_right_side",
    "forehead_top",
    "chin_bottom",
    "mouth_corner_left",
    "mouth_corner_right",
    "upper_lip_top_mid",
    "lower_lip_bottom_mid",
    "cheek_left",
    "cheek_right",
    "left_brow_inner",
    "right_brow_inner",
    "left_brow_outer",
    "right_brow_outer",
    "left_eye_lower_lid_mid",
    "right_eye_lower_lid_mid",
    "nose_alar_left",
    "nose_alar_right",
];

/// The subject's coarse model, as plain slices.
#[derive(Debug, Clone, Copy)]
pub struct RigModel<'a> {
    /// Base (neutral) coarse vertex positions of the subject, model frame, mm.
    pub positions: &'a [[f64; 3]],
    /// Triangles (counter-clockwise seen from the front).
    pub triangles: &'a [[u32; 3]],
    /// Region names, in the column order of `region_weights`.
    pub region_names: &'a [String],
    /// Soft region weights, row-major, `positions.len() * region_names.len()`.
    pub region_weights: &'a [f64],
    /// Named feature points: (name, vertex index).
    pub feature_points: &'a [(String, u32)],
}

/// The coarse rig: base mesh, displacement fields and jaw hinge.
#[derive(Debug, Clone)]
pub struct CoarseRig {
    base: Vec<Vector3<f64>>,
    normals: Vec<Vector3<f64>>,
    triangles: Vec<[u32; 3]>,
    /// Displacement fields of parameters 1.. (index 0, the jaw, is unused).
    fields: Vec<Vec<Vector3<f64>>>,
    jaw_weight: Vec<f64>,
    hinge_point: Vector3<f64>,
    hinge_axis: Unit<Vector3<f64>>,
    /// Displacement (mm) of the main feature point per unit of each parameter.
    unit_mm: [f64; NUM_PARAMS],
    scale: f64,
    boundary: Vec<bool>,
    adjacency: Vec<Vec<u32>>,
}

/// The rig evaluated at some parameters: positions and, optionally, the
/// Jacobian.
#[derive(Debug, Clone)]
pub struct RigEval {
    /// Evaluated vertices (camera frame), in the order requested.
    pub vertices: Vec<[f64; 3]>,
    /// Row-major Jacobian, `3 * vertices.len()` rows by [`NUM_VARS`] columns:
    /// row `3 v + c` is coordinate `c` of vertex `v`; columns are the
    /// parameters, then the rotation increment `omega` (radians, camera
    /// frame, `R' = exp([omega]) R`, about the posed model origin `t`), then
    /// the translation increment (mm). Empty if not requested.
    pub jacobian: Vec<f64>,
}

fn v3(p: &[f64; 3]) -> Vector3<f64> {
    Vector3::new(p[0], p[1], p[2])
}

fn kernel(s: f64) -> f64 {
    if s >= 1.0 {
        0.0
    } else {
        let a = 1.0 - s * s;
        a * a
    }
}

/// Checks that a pose is a finite proper rotation with positive scale.
pub fn validate_pose(pose: &Similarity) -> Result<(), TrackError> {
    let r = &pose.rotation;
    if r.iter().any(|v| !v.is_finite()) || pose.translation.iter().any(|v| !v.is_finite()) || !pose.scale.is_finite() {
        return Err(TrackError::BadPose("NaN or infinite entry".into()));
    }
    if pose.scale <= 0.0 {
        return Err(TrackError::BadPose(format!("scale must be positive, got {}", pose.scale)));
    }
    let e = (r.transpose() * r - nalgebra::Matrix3::identity()).abs().max();
    if e > 1e-6 || r.determinant() <= 0.0 {
        return Err(TrackError::BadPose("rotation is not orthonormal with determinant +1".into()));
    }
    Ok(())
}

/// Applies a pose increment `[omega; delta_t]`: `R' = exp([omega]) R`,
/// `t' = t + delta_t` (the convention of the Jacobian's pose columns).
pub fn apply_pose_increment(pose: &Similarity, inc: &[f64; 6]) -> Similarity {
    let w = Vector3::new(inc[0], inc[1], inc[2]);
    let rot = Rotation3::from_scaled_axis(w);
    let mut r = rot.matrix() * pose.rotation;
    // Re-orthonormalise to keep rounding from accumulating over a sequence.
    let rr = Rotation3::from_matrix_eps(&r, 1e-15, 8, Rotation3::from_matrix_unchecked(r));
    if rr.matrix().iter().all(|v| v.is_finite()) {
        r = *rr.matrix();
    }
    Similarity { rotation: r, scale: pose.scale, translation: pose.translation + Vector3::new(inc[3], inc[4], inc[5]) }
}

/// The pose that looks at the model from the front: the axis flip
/// (x, y, z) -> (x, -y, -z) and a translation (model origin in the camera
/// frame).
pub fn frontal_pose(translation: [f64; 3]) -> Similarity {
    Similarity {
        rotation: nalgebra::Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)),
        scale: 1.0,
        translation: v3(&translation),
    }
}

struct Builder<'a> {
    base: &'a [Vector3<f64>],
    normals: &'a [Vector3<f64>],
    weights: &'a [f64],
    nreg: usize,
    region_col: [usize; 14],
    scale: f64,
}

impl Builder<'_> {
    fn region(&self, name: &str) -> usize {
        let k = REQUIRED_REGIONS.iter().position(|r| *r == name).expect("internal region name");
        self.region_col[k]
    }

    fn mask(&self, i: usize, mask: &[(&str, f64)]) -> f64 {
        mask.iter().map(|(r, a)| a * self.weights[i * self.nreg + self.region(r)]).sum()
    }

    /// A normalised displacement field; `dir` gives the (unnormalised)
    /// direction per vertex; the field is scaled so that vertex `main` moves
    /// 1 mm.
    fn field(
        &self,
        centres: &[Vector3<f64>],
        radius: f64,
        mask: &[(&str, f64)],
        dir: &dyn Fn(usize) -> Vector3<f64>,
        main: usize,
        what: &str,
    ) -> Result<Vec<Vector3<f64>>, TrackError> {
        let rho = radius * self.scale;
        let mut f: Vec<Vector3<f64>> = (0..self.base.len())
            .map(|i| {
                let k: f64 = centres.iter().map(|c| kernel((self.base[i] - c).norm() / rho)).sum();
                let g = self.mask(i, mask) * k;
                if g == 0.0 {
                    Vector3::zeros()
                } else {
                    dir(i) * g
                }
            })
            .collect();
        let m = f[main].norm();
        if m.is_nan() || m <= 1e-9 {
            return Err(TrackError::Degenerate(format!("the field of {what} does not move its main feature point")));
        }
        for d in f.iter_mut() {
            *d /= m;
        }
        Ok(f)
    }
}

fn mirror_name(s: &str) -> String {
    if let Some(p) = s.strip_suffix("_L") {
        format!("{p}_R")
    } else if let Some(p) = s.strip_suffix("_R") {
        format!("{p}_L")
    } else {
        s.to_string()
    }
}

impl CoarseRig {
    /// Builds the rig of a subject from its base coarse mesh (model frame),
    /// the soft region weights and the feature points.
    pub fn new(model: &RigModel) -> Result<Self, TrackError> {
        let n = model.positions.len();
        if n < 4 {
            return Err(TrackError::Degenerate(format!("the coarse mesh has {n} vertices")));
        }
        for (i, p) in model.positions.iter().enumerate() {
            if p.iter().any(|v| !v.is_finite()) {
                return Err(TrackError::NonFinite { what: "vertex", index: i });
            }
        }
        if model.triangles.is_empty() {
            return Err(TrackError::Degenerate("the mesh has no triangles".into()));
        }
        for (t, tri) in model.triangles.iter().enumerate() {
            for &v in tri {
                if v as usize >= n {
                    return Err(TrackError::BadTriangle { triangle: t, vertex: v });
                }
            }
        }
        let nreg = model.region_names.len();
        if model.region_weights.len() != n * nreg {
            return Err(TrackError::SizeMismatch {
                what: "region weights (vertices x regions)",
                expected: n * nreg,
                got: model.region_weights.len(),
            });
        }
        for (i, w) in model.region_weights.iter().enumerate() {
            if !w.is_finite() {
                return Err(TrackError::NonFinite { what: "region weight", index: i });
            }
        }
        let mut region_col = [0usize; 14];
        for (k, r) in REQUIRED_REGIONS.iter().enumerate() {
            region_col[k] = model
                .region_names
                .iter()
                .position(|x| x == r)
                .ok_or_else(|| TrackError::MissingRegion(r.to_string()))?;
        }
        for (name, v) in model.feature_points {
            if *v as usize >= n {
                return Err(TrackError::BadFeature { name: name.clone(), vertex: *v });
            }
        }
        let feat = |name: &str| -> Result<usize, TrackError> {
            model
                .feature_points
                .iter()
                .find(|(f, _)| f == name)
                .map(|(_, v)| *v as usize)
                .ok_or_else(|| TrackError::MissingFeature(name.to_string()))
        };
        for f in REQUIRED_FEATURES {
            feat(f)?;
        }

        let base: Vec<Vector3<f64>> = model.positions.iter().map(v3).collect();
        let tri: Vec<[u32; 3]> = model.triangles.to_vec();
        // Area-weighted vertex normals and adjacency.
        let mut normals = vec![Vector3::zeros(); n];
        let mut adjacency: Vec<Vec<u32>> = vec![Vec::new(); n];
        let mut edges: Vec<(u32, u32)> = Vec::with_capacity(3 * tri.len());
        for t in &tri {
            let [a, b, c] = t.map(|v| v as usize);
            let nn = (base[b] - base[a]).cross(&(base[c] - base[a]));
            for &v in &[a, b, c] {
                normals[v] += nn;
            }
            for k in 0..3 {
                let (u, w) = (t[k], t[(k + 1) % 3]);
                edges.push((u.min(w), u.max(w)));
                adjacency[u as usize].push(w);
                adjacency[w as usize].push(u);
            }
        }
        for nv in normals.iter_mut() {
            let l = nv.norm();
            // An isolated vertex gets the frontal direction.
            *nv = if l > 0.0 { *nv / l } else { Vector3::z() };
        }
        for a in adjacency.iter_mut() {
            a.sort_unstable();
            a.dedup();
        }
        edges.sort_unstable();
        let mut boundary = vec![false; n];
        let mut k = 0;
        while k < edges.len() {
            let mut j = k + 1;
            while j < edges.len() && edges[j] == edges[k] {
                j += 1;
            }
            if j - k == 1 {
                boundary[edges[k].0 as usize] = true;
                boundary[edges[k].1 as usize] = true;
            }
            k = j;
        }

        let p = |name: &str| -> Vector3<f64> { base[feat(name).unwrap_or(0)] };
        let side_l = p("face_left_side");
        let side_r = p("face_right_side");
        let width = (side_l - side_r).norm();
        let height = (p("forehead_top") - p("chin_bottom")).norm();
        if width.is_nan() || height.is_nan() || width <= 1.0 || height <= 1.0 {
            return Err(TrackError::Degenerate("face sides or forehead/chin points coincide".into()));
        }
        let scale = width / GENERIC_WIDTH;
        let mid = (side_l + side_r) * 0.5;
        let hinge_point = mid - Vector3::new(0.0, 0.1 * height, 0.1 * height);
        let hinge_axis = Unit::new_normalize(side_l - side_r);

        let b = Builder { base: &base, normals: &normals, weights: model.region_weights, nreg, region_col, scale };
        let jaw_mask =
            [("jaw", 1.0), ("chin", 1.0), ("lips_lower", 1.0), ("mouth_corner_L", 0.5), ("mouth_corner_R", 0.5)];
        let jaw_weight: Vec<f64> = (0..n).map(|i| b.mask(i, &jaw_mask).min(1.0)).collect();

        let mut fields: Vec<Vec<Vector3<f64>>> = vec![Vec::new(); NUM_PARAMS];
        let mut unit_mm = [1.0; NUM_PARAMS];
        // Jaw: displacement of chin_bottom per degree.
        {
            let c = feat("chin_bottom")?;
            let arm = hinge_axis.cross(&(base[c] - hinge_point));
            unit_mm[0] = arm.norm() * jaw_weight[c] * std::f64::consts::PI / 180.0;
            if unit_mm[0].is_nan() || unit_mm[0] <= 1e-6 {
                return Err(TrackError::Degenerate("the chin does not move with the jaw".into()));
            }
        }

        let sgn = |mirror: bool| if mirror { -1.0 } else { 1.0 };
        let lr = |name: &str, mirror: bool| -> String {
            if mirror {
                if name.contains("left") {
                    name.replace("left", "right")
                } else {
                    name.replace("right", "left")
                }
            } else {
                name.to_string()
            }
        };
        let mask_of = |m: &[(&'static str, f64)], mirror: bool| -> Vec<(String, f64)> {
            m.iter().map(|(r, a)| (if mirror { mirror_name(r) } else { r.to_string() }, *a)).collect()
        };
        let build = |centres: &[Vector3<f64>],
                     radius: f64,
                     mask: &[(String, f64)],
                     dir: &dyn Fn(usize) -> Vector3<f64>,
                     main: usize,
                     what: &str|
         -> Result<Vec<Vector3<f64>>, TrackError> {
            let m: Vec<(&str, f64)> = mask.iter().map(|(r, a)| (r.as_str(), *a)).collect();
            b.field(centres, radius, &m, dir, main, what)
        };
        let tangent_up = |v: usize| -> Vector3<f64> {
            let nn = b.normals[v];
            let up = Vector3::y() - nn * nn.y;
            if up.norm() > 1e-6 {
                up.normalize()
            } else {
                Vector3::y()
            }
        };

        for mirror in [false, true] {
            let s = sgn(mirror);
            let off = usize::from(mirror);
            // Lip corner pull.
            let c = feat(&lr("mouth_corner_left", mirror))?;
            let d = Vector3::new(0.55 * s, 0.65, -0.5).normalize();
            fields[1 + off] = build(
                &[base[c]],
                45.0,
                &mask_of(
                    &[
                        ("mouth_corner_L", 1.0),
                        ("lips_upper", 0.6),
                        ("lips_lower", 0.6),
                        ("cheek_L", 1.0),
                        ("jaw", 1.0),
                        ("chin", 0.3),
                        ("nose", 0.2),
                    ],
                    mirror,
                ),
                &|_| d,
                c,
                PARAMS[1 + off].name,
            )?;
            // Lip stretch.
            let d = Vector3::new(0.85 * s, -0.35, -0.3).normalize();
            fields[3 + off] = build(
                &[base[c]],
                25.0,
                &mask_of(
                    &[
                        ("mouth_corner_L", 1.0),
                        ("lips_upper", 0.7),
                        ("lips_lower", 0.7),
                        ("cheek_L", 0.5),
                        ("jaw", 0.5),
                        ("chin", 0.3),
                    ],
                    mirror,
                ),
                &|_| d,
                c,
                PARAMS[3 + off].name,
            )?;
            // Lip corner back (dimpler).
            let d = Vector3::new(0.25 * s, 0.0, -1.0).normalize();
            fields[18 + off] = build(
                &[base[c]],
                25.0,
                &mask_of(
                    &[
                        ("mouth_corner_L", 1.0),
                        ("lips_upper", 0.6),
                        ("lips_lower", 0.6),
                        ("cheek_L", 0.5),
                        ("jaw", 0.3),
                    ],
                    mirror,
                ),
                &|_| d,
                c,
                PARAMS[18 + off].name,
            )?;
            // Cheek raise.
            let c = feat(&lr("cheek_left", mirror))?;
            let d = Vector3::new(0.15 * s, 0.85, 0.5).normalize();
            fields[8 + off] = build(
                &[base[c]],
                40.0,
                &mask_of(&[("cheek_L", 1.0), ("eye_L", 0.3), ("mouth_corner_L", 0.3)], mirror),
                &|_| d,
                c,
                PARAMS[8 + off].name,
            )?;
            // Brow raises.
            let brow_mask = mask_of(&[("brow_L", 1.0), ("forehead", 1.0), ("eye_L", 0.3)], mirror);
            for (k, fname) in [(10, "left_brow_inner"), (12, "left_brow_outer")] {
                let c = feat(&lr(fname, mirror))?;
                let d = tangent_up(c);
                fields[k + off] = build(&[base[c]], 35.0, &brow_mask, &|_| d, c, PARAMS[k + off].name)?;
            }
            // Eye squint.
            let c = feat(&lr("left_eye_lower_lid_mid", mirror))?;
            let d = Vector3::new(0.0, 1.0, 0.2).normalize();
            fields[15 + off] = build(
                &[base[c]],
                14.0,
                &mask_of(&[("eye_L", 1.0), ("cheek_L", 0.6)], mirror),
                &|_| d,
                c,
                PARAMS[15 + off].name,
            )?;
        }
        // Upper lip raise.
        let c = feat("upper_lip_top_mid")?;
        let d = Vector3::new(0.0, 0.9, 0.3).normalize();
        let sym = |m: &[(&'static str, f64)]| mask_of(m, false);
        fields[5] = build(
            &[base[c]],
            30.0,
            &sym(&[
                ("lips_upper", 1.0),
                ("mouth_corner_L", 0.4),
                ("mouth_corner_R", 0.4),
                ("nose", 0.2),
                ("cheek_L", 0.2),
                ("cheek_R", 0.2),
            ]),
            &|_| d,
            c,
            PARAMS[5].name,
        )?;
        // Lower lip depress.
        let c = feat("lower_lip_bottom_mid")?;
        let d = Vector3::new(0.0, -0.9, 0.3).normalize();
        fields[6] = build(
            &[base[c]],
            28.0,
            &sym(&[("lips_lower", 1.0), ("chin", 0.5), ("mouth_corner_L", 0.4), ("mouth_corner_R", 0.4)]),
            &|_| d,
            c,
            PARAMS[6].name,
        )?;
        // Lip pucker: forward and toward the mouth centre.
        let up = feat("upper_lip_top_mid")?;
        let lo = feat("lower_lip_bottom_mid")?;
        let centre = (base[up] + base[lo]) * 0.5;
        let half_w = 0.5 * (p("mouth_corner_left") - p("mouth_corner_right")).norm();
        if half_w.is_nan() || half_w <= 1.0 {
            return Err(TrackError::Degenerate("mouth corners coincide".into()));
        }
        let base_ref = &base;
        let pucker_dir = move |i: usize| -> Vector3<f64> {
            let o = centre - base_ref[i];
            Vector3::new(0.6 * o.x / half_w, 0.6 * o.y / half_w, 1.0)
        };
        fields[7] = build(
            &[centre],
            35.0,
            &sym(&[
                ("lips_upper", 1.0),
                ("lips_lower", 1.0),
                ("mouth_corner_L", 1.0),
                ("mouth_corner_R", 1.0),
                ("chin", 0.3),
                ("cheek_L", 0.3),
                ("cheek_R", 0.3),
                ("jaw", 0.2),
            ]),
            &pucker_dir,
            up,
            PARAMS[7].name,
        )?;
        // Brow lower: down and medial, both sides.
        let bl = feat("left_brow_inner")?;
        let br = feat("right_brow_inner")?;
        let centre = (base[bl] + base[br]) * 0.5;
        let s8 = 8.0 * scale;
        let brow_dir = move |i: usize| -> Vector3<f64> {
            Vector3::new(-0.5 * ((base_ref[i].x - centre.x) / s8).tanh(), -0.85, 0.0)
        };
        fields[14] = build(
            &[centre],
            30.0,
            &sym(&[("brow_L", 1.0), ("brow_R", 1.0), ("forehead", 0.8), ("nose", 0.5), ("eye_L", 0.2), ("eye_R", 0.2)]),
            &brow_dir,
            bl,
            PARAMS[14].name,
        )?;
        // Nose wrinkle: both nose wings.
        let al = feat("nose_alar_left")?;
        let ar = feat("nose_alar_right")?;
        let d = Vector3::new(0.0, 0.9, -0.3).normalize();
        fields[17] = build(
            &[base[al], base[ar]],
            14.0,
            &sym(&[("nose", 1.0), ("cheek_L", 0.4), ("cheek_R", 0.4), ("lips_upper", 0.3)]),
            &|_| d,
            al,
            PARAMS[17].name,
        )?;

        Ok(Self {
            base,
            normals,
            triangles: tri,
            fields,
            jaw_weight,
            hinge_point,
            hinge_axis,
            unit_mm,
            scale,
            boundary,
            adjacency,
        })
    }

    /// Number of coarse vertices.
    pub fn num_vertices(&self) -> usize {
        self.base.len()
    }

    /// The triangles of the coarse mesh.
    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    /// Base vertex normals (model frame, unit, area-weighted).
    pub fn base_normals(&self) -> &[Vector3<f64>] {
        &self.normals
    }

    /// Displacement (mm) of each parameter's main feature point per unit of
    /// the parameter (1 for every mm parameter; mm per degree for the jaw).
    pub fn unit_mm(&self) -> &[f64; NUM_PARAMS] {
        &self.unit_mm
    }

    /// The jaw hinge: a point on the axis and the axis direction (model frame).
    pub fn hinge(&self) -> (Vector3<f64>, Vector3<f64>) {
        (self.hinge_point, self.hinge_axis.into_inner())
    }

    /// Subject scale relative to the generic model (face width ratio).
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// Vertices on an open boundary of the mesh (face oval, lips, eyes).
    pub fn boundary_vertices(&self) -> &[bool] {
        &self.boundary
    }

    /// Vertices at least `rings + 1` edges away from any open boundary (with
    /// `rings = 0`: every vertex not on a boundary), in increasing order.
    pub fn interior_vertices(&self, rings: usize) -> Vec<u32> {
        let mut excluded = self.boundary.clone();
        for _ in 0..rings {
            let prev = excluded.clone();
            for (i, adj) in self.adjacency.iter().enumerate() {
                if !prev[i] && adj.iter().any(|&j| prev[j as usize]) {
                    excluded[i] = true;
                }
            }
        }
        (0..self.base.len() as u32).filter(|&i| !excluded[i as usize]).collect()
    }

    fn check_params(&self, params: &[f64]) -> Result<(), TrackError> {
        if params.len() != NUM_PARAMS {
            return Err(TrackError::SizeMismatch { what: "rig parameters", expected: NUM_PARAMS, got: params.len() });
        }
        if let Some(i) = params.iter().position(|v| !v.is_finite()) {
            return Err(TrackError::NonFinite { what: "rig parameter", index: i });
        }
        Ok(())
    }

    /// The deformed mesh in the model frame (no pose).
    pub fn deform_model(&self, params: &[f64]) -> Result<Vec<[f64; 3]>, TrackError> {
        self.check_params(params)?;
        Ok((0..self.base.len())
            .map(|i| {
                let u = self.local(i, params).0;
                [u.x, u.y, u.z]
            })
            .collect())
    }

    /// The deformed, posed mesh in the camera frame.
    pub fn deform(&self, params: &[f64], pose: &Similarity) -> Result<Vec<[f64; 3]>, TrackError> {
        Ok(self.evaluate(params, pose, None, false)?.vertices)
    }

    /// Local deformation of vertex `i`: the deformed model-frame position,
    /// the jaw rotation of the vertex and the pre-rotation offset from the
    /// hinge.
    fn local(&self, i: usize, params: &[f64]) -> (Vector3<f64>, Rotation3<f64>, Vector3<f64>) {
        let mut y = self.base[i];
        for (k, f) in self.fields.iter().enumerate().skip(1) {
            if params[k] != 0.0 {
                y += f[i] * params[k];
            }
        }
        let a = self.jaw_weight[i] * params[0].to_radians();
        let rot = Rotation3::from_axis_angle(&self.hinge_axis, a);
        let rel = y - self.hinge_point;
        (self.hinge_point + rot * rel, rot, rel)
    }

    /// Evaluates the posed rig at `vertices` (all if `None`) and, if
    /// `with_jacobian`, its exact Jacobian (see [`RigEval::jacobian`]).
    pub fn evaluate(
        &self,
        params: &[f64],
        pose: &Similarity,
        vertices: Option<&[u32]>,
        with_jacobian: bool,
    ) -> Result<RigEval, TrackError> {
        self.check_params(params)?;
        validate_pose(pose)?;
        let n = self.base.len();
        let all: Vec<u32>;
        let idx: &[u32] = match vertices {
            Some(v) => {
                if let Some(&bad) = v.iter().find(|&&i| i as usize >= n) {
                    return Err(TrackError::SizeMismatch {
                        what: "vertex index (must be below the vertex count)",
                        expected: n,
                        got: bad as usize,
                    });
                }
                v
            }
            None => {
                all = (0..n as u32).collect();
                &all
            }
        };
        let sr = pose.rotation * pose.scale;
        let mut out = Vec::with_capacity(idx.len());
        let mut jac = if with_jacobian { vec![0.0; 3 * idx.len() * NUM_VARS] } else { Vec::new() };
        let deg = std::f64::consts::PI / 180.0;
        for (row, &vi) in idx.iter().enumerate() {
            let i = vi as usize;
            let (u, rot, rel) = self.local(i, params);
            let su = sr * u;
            let x = su + pose.translation;
            out.push([x.x, x.y, x.z]);
            if !with_jacobian {
                continue;
            }
            let base_row = 3 * row * NUM_VARS;
            let mut put = |col: usize, d: Vector3<f64>| {
                for c in 0..3 {
                    jac[base_row + c * NUM_VARS + col] = d[c];
                }
            };
            // Jaw (per degree).
            let wj = self.jaw_weight[i];
            if wj != 0.0 {
                let d = self.hinge_axis.cross(&(rot * rel)) * (wj * deg);
                put(0, sr * d);
            }
            let srr = sr * rot.matrix();
            for (k, f) in self.fields.iter().enumerate().skip(1) {
                let d = f[i];
                if d != Vector3::zeros() {
                    put(k, srr * d);
                }
            }
            // Rotation increment about the posed model origin: omega x (sRu).
            for a in 0..3 {
                let mut e = Vector3::zeros();
                e[a] = 1.0;
                put(NUM_PARAMS + a, e.cross(&su));
                put(NUM_PARAMS + 3 + a, e);
            }
        }
        Ok(RigEval { vertices: out, jacobian: jac })
    }
}
