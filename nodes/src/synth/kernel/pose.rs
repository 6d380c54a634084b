//! Small, smooth, seeded head motion and the placement of the head in the camera frame.

use super::rng::Rng;
use super::SynthError;
use serde::{Deserialize, Serialize};

/// Head-motion and placement parameters (defaults in API.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseParams {
    /// Seed of the motion: 1.
    pub seed: u64,
    /// Bound of each rotation-vector component, degrees: 2.
    pub rotation_amplitude_deg: f64,
    /// Bound of each translation component, mm: 2.
    pub translation_amplitude_mm: f64,
    /// Frequencies of the motion components are drawn uniformly in this band, Hz: 0.15..0.6.
    pub min_frequency_hz: f64,
    pub max_frequency_hz: f64,
    /// Rotation centre in the ICT object frame, mm (roughly the upper neck): [0, -60, 0].
    pub pivot_mm: [f64; 3],
    /// ICT-frame point put on the optical axis at the working distance, mm: [0, 0, 90]
    /// (between the eye corners and the nose tip, so the face surface spans about
    /// 660-740 mm from the camera).
    pub anchor_mm: [f64; 3],
    /// Camera-to-anchor distance along the optical axis, mm: 700.
    pub working_distance_mm: f64,
}

impl Default for PoseParams {
    fn default() -> Self {
        PoseParams {
            seed: 1,
            rotation_amplitude_deg: 2.0,
            translation_amplitude_mm: 2.0,
            min_frequency_hz: 0.15,
            max_frequency_hz: 0.6,
            pivot_mm: [0.0, -60.0, 0.0],
            anchor_mm: [0.0, 0.0, 90.0],
            working_distance_mm: 700.0,
        }
    }
}

/// Head pose at one instant.
#[derive(Clone, Debug, PartialEq)]
pub struct HeadPose {
    /// Small-motion rotation vector (axis * angle, radians) in the ICT object frame.
    pub rotation_vector_rad: [f64; 3],
    /// Small-motion translation, mm, ICT object frame.
    pub translation_mm: [f64; 3],
    /// Full object (ICT, mm) -> camera (OpenCV, mm) rigid map: p_cam = R p + t.
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl HeadPose {
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        let t = &self.translation;
        [
            r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + t[0],
            r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + t[1],
            r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + t[2],
        ]
    }
}

/// Rodrigues' formula: rotation matrix of a rotation vector.
pub fn rotation_from_vector(r: [f64; 3]) -> [[f64; 3]; 3] {
    let th = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    if th < 1e-300 {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let k = [r[0] / th, r[1] / th, r[2] / th];
    let (s, c) = th.sin_cos();
    let v = 1.0 - c;
    [
        [c + k[0] * k[0] * v, k[0] * k[1] * v - k[2] * s, k[0] * k[2] * v + k[1] * s],
        [k[1] * k[0] * v + k[2] * s, c + k[1] * k[1] * v, k[1] * k[2] * v - k[0] * s],
        [k[2] * k[0] * v - k[1] * s, k[2] * k[1] * v + k[0] * s, c + k[2] * k[2] * v],
    ]
}

/// The motion of one degree of freedom: three sinusoids with seeded frequencies, phases
/// and relative amplitudes summing to 1, so |value| <= amplitude.
#[derive(Clone, Debug, PartialEq)]
pub struct HeadMotion {
    params: PoseParams,
    /// [dof][component] = (relative amplitude, frequency Hz, phase rad); dofs rx ry rz tx ty tz.
    comps: Vec<[(f64, f64, f64); 3]>,
}

impl HeadMotion {
    pub fn new(params: &PoseParams) -> Result<HeadMotion, SynthError> {
        let p = params;
        let ok = |x: f64| x.is_finite() && x >= 0.0;
        if !(ok(p.rotation_amplitude_deg) && ok(p.translation_amplitude_mm) && p.rotation_amplitude_deg <= 30.0) {
            return Err(SynthError::Param("pose amplitudes must be finite, >= 0, rotation <= 30 degrees".into()));
        }
        if !(ok(p.min_frequency_hz) && p.max_frequency_hz.is_finite() && p.max_frequency_hz >= p.min_frequency_hz) {
            return Err(SynthError::Param(
                "pose frequencies must satisfy 0 <= min_frequency_hz <= max_frequency_hz".into(),
            ));
        }
        if !(p.working_distance_mm.is_finite() && p.working_distance_mm > 0.0)
            || p.pivot_mm.iter().chain(p.anchor_mm.iter()).any(|x| !x.is_finite())
        {
            return Err(SynthError::Param("working_distance_mm must be > 0, pivot and anchor finite".into()));
        }
        let mut rng = Rng::stream(p.seed, 0x504f5345);
        let mut comps = Vec::with_capacity(6);
        for _ in 0..6 {
            let mut c = [(0.0, 0.0, 0.0); 3];
            let mut sum = 0.0;
            for ci in c.iter_mut() {
                let a = 0.5 + 0.5 * rng.uniform();
                let f = p.min_frequency_hz + (p.max_frequency_hz - p.min_frequency_hz) * rng.uniform();
                let ph = 2.0 * std::f64::consts::PI * rng.uniform();
                *ci = (a, f, ph);
                sum += a;
            }
            for ci in c.iter_mut() {
                ci.0 /= sum;
            }
            comps.push(c);
        }
        Ok(HeadMotion { params: p.clone(), comps })
    }

    fn dof(&self, d: usize, t: f64) -> f64 {
        self.comps[d].iter().map(|&(a, f, ph)| a * (2.0 * std::f64::consts::PI * f * t + ph).sin()).sum()
    }

    /// Pose at time t (s). The object-to-camera map is
    /// p_cam = C (R (p - pivot) + pivot + T - anchor) + (0, 0, D), with C = diag(1, -1, -1)
    /// turning ICT axes (+X subject left, +Y up, +Z toward the camera) into OpenCV camera
    /// axes (x right, y down, z forward) for a face looking into the camera.
    pub fn at(&self, t: f64) -> HeadPose {
        let p = &self.params;
        let ra = p.rotation_amplitude_deg.to_radians();
        let ta = p.translation_amplitude_mm;
        let rv = [ra * self.dof(0, t), ra * self.dof(1, t), ra * self.dof(2, t)];
        let tv = [ta * self.dof(3, t), ta * self.dof(4, t), ta * self.dof(5, t)];
        let r = rotation_from_vector(rv);
        // Object-frame offset: pivot - R pivot + T - anchor.
        let rp = [
            r[0][0] * p.pivot_mm[0] + r[0][1] * p.pivot_mm[1] + r[0][2] * p.pivot_mm[2],
            r[1][0] * p.pivot_mm[0] + r[1][1] * p.pivot_mm[1] + r[1][2] * p.pivot_mm[2],
            r[2][0] * p.pivot_mm[0] + r[2][1] * p.pivot_mm[1] + r[2][2] * p.pivot_mm[2],
        ];
        let off: [f64; 3] = std::array::from_fn(|k| p.pivot_mm[k] - rp[k] + tv[k] - p.anchor_mm[k]);
        let c = [1.0, -1.0, -1.0];
        let rotation: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| c[i] * r[i][j]));
        let translation = [off[0], -off[1], -off[2] + p.working_distance_mm];
        HeadPose { rotation_vector_rad: rv, translation_mm: tv, rotation, translation }
    }
}
