//! Correspondence of the face model's named feature points with ICT vertices, and the
//! rigid / similarity fits used to align the two models.

use super::ict::IctModel;
use super::SynthError;
use crate::face::kernel::FaceModel;
use nalgebra::{Matrix3, Vector3};

/// Feature point name -> Multi-PIE 68 landmark index (0-based; 0-16 jaw from the subject's
/// right, 17-21 right brow, 22-26 left brow, 27-35 nose, 36-47 eyes, 48-67 mouth).
pub const MULTIPIE_OF_FEATURE: [(&str, usize); 24] = [
    ("chin_bottom", 8),
    ("nasion", 27),
    ("nose_tip", 30),
    ("subnasale", 33),
    ("nose_alar_right", 31),
    ("nose_alar_left", 35),
    ("right_eye_outer_corner", 36),
    ("right_eye_inner_corner", 39),
    ("left_eye_inner_corner", 42),
    ("left_eye_outer_corner", 45),
    ("right_brow_outer", 17),
    ("right_brow_mid", 19),
    ("right_brow_inner", 21),
    ("left_brow_inner", 22),
    ("left_brow_mid", 24),
    ("left_brow_outer", 26),
    ("mouth_corner_right", 48),
    ("upper_lip_top_mid", 51),
    ("mouth_corner_left", 54),
    ("lower_lip_bottom_mid", 57),
    ("mouth_inner_corner_right", 60),
    ("upper_lip_inner_mid", 62),
    ("mouth_inner_corner_left", 64),
    ("lower_lip_inner_mid", 66),
];

/// How a feature point's ICT vertex was found.
#[derive(Clone, Debug, PartialEq)]
pub enum Correspondence {
    /// The ICT Multi-PIE landmark vertex of this index.
    MultiPie(usize),
    /// The ICT vertex nearest to the feature point after a similarity alignment of the
    /// face model to ICT on the Multi-PIE pairs; distance after alignment, mm.
    Nearest(f64),
}

#[derive(Clone, Debug, PartialEq)]
pub struct FeatureOnIct {
    pub name: String,
    pub vertex: u32,
    pub source: Correspondence,
}

/// A similarity transform q = s R p + t.
#[derive(Clone, Debug, PartialEq)]
pub struct Similarity {
    pub scale: f64,
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
    /// RMS residual over the fitted pairs, mm.
    pub rms: f64,
}

impl Similarity {
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        std::array::from_fn(|i| self.scale * (r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2]) + self.translation[i])
    }
}

/// Least-squares rigid (with_scale = false) or similarity fit of src onto dst (Umeyama).
pub fn fit_similarity(src: &[[f64; 3]], dst: &[[f64; 3]], with_scale: bool) -> Result<Similarity, SynthError> {
    if src.len() != dst.len() || src.len() < 3 {
        return Err(SynthError::Param("a rigid fit needs at least 3 point pairs of equal count".into()));
    }
    let n = src.len() as f64;
    let v = |p: [f64; 3]| Vector3::new(p[0], p[1], p[2]);
    let ca = src.iter().map(|&p| v(p)).sum::<Vector3<f64>>() / n;
    let cb = dst.iter().map(|&p| v(p)).sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    let mut var = 0.0;
    for (a, b) in src.iter().zip(dst) {
        let (da, db) = (v(*a) - ca, v(*b) - cb);
        h += db * da.transpose();
        var += da.norm_squared();
    }
    let svd = h.svd(true, true);
    let (u, vt) = match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => (u, vt),
        _ => return Err(SynthError::Param("rigid fit: SVD failed".into())),
    };
    let d = (u * vt).determinant().signum();
    let dm = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
    let r = u * dm * vt;
    let s = if with_scale {
        let sv = svd.singular_values;
        (sv[0] + sv[1] + d * sv[2]) / var
    } else {
        1.0
    };
    let t = cb - s * r * ca;
    let mut sim = Similarity {
        scale: s,
        rotation: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])),
        translation: [t[0], t[1], t[2]],
        rms: 0.0,
    };
    let ss: f64 = src
        .iter()
        .zip(dst)
        .map(|(a, b)| {
            let q = sim.apply(*a);
            (0..3).map(|k| (q[k] - b[k]).powi(2)).sum::<f64>()
        })
        .sum();
    sim.rms = (ss / n).sqrt();
    Ok(sim)
}

/// Two equally long point lists: (face-model positions, ICT positions), mm.
pub type PointPairs = (Vec<[f64; 3]>, Vec<[f64; 3]>);

/// The (face-model position, ICT neutral position in mm) pairs of the Multi-PIE table.
pub fn multipie_pairs(face: &FaceModel, ict: &IctModel) -> Result<PointPairs, SynthError> {
    if ict.landmarks68.len() != 68 {
        return Err(SynthError::Data("the ICT model has no Multi-PIE 68 landmarks".into()));
    }
    let mut a = Vec::new();
    let mut b = Vec::new();
    for (name, k) in MULTIPIE_OF_FEATURE {
        let Some(f) = face.feature(name) else {
            continue;
        };
        a.push(face.base.positions[f.vertex as usize]);
        b.push(ict.neutral_cm[ict.landmarks68[k] as usize].map(|c| c * 10.0));
    }
    Ok((a, b))
}

/// ICT vertex of every named feature point of the face model: the Multi-PIE landmark
/// vertex where the table has one, otherwise the nearest ICT neutral vertex after a
/// similarity alignment of the face model onto ICT on the Multi-PIE pairs.
pub fn feature_vertices_on_ict(face: &FaceModel, ict: &IctModel) -> Result<Vec<FeatureOnIct>, SynthError> {
    let (a, b) = multipie_pairs(face, ict)?;
    let sim = fit_similarity(&a, &b, true)?;
    let ict_mm: Vec<[f64; 3]> = ict.neutral_mm();
    let mut out = Vec::new();
    for f in &face.feature_points {
        if let Some(&(_, k)) = MULTIPIE_OF_FEATURE.iter().find(|(n, _)| *n == f.name) {
            out.push(FeatureOnIct {
                name: f.name.clone(),
                vertex: ict.landmarks68[k],
                source: Correspondence::MultiPie(k),
            });
        } else {
            let q = sim.apply(face.base.positions[f.vertex as usize]);
            let (best, d2) = ict_mm
                .iter()
                .enumerate()
                .map(|(i, p)| (i, (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>()))
                .fold((0usize, f64::INFINITY), |acc, x| if x.1 < acc.1 { x } else { acc });
            out.push(FeatureOnIct {
                name: f.name.clone(),
                vertex: best as u32,
                source: Correspondence::Nearest(d2.sqrt()),
            });
        }
    }
    Ok(out)
}
