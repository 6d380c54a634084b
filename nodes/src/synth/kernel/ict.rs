//! The ICT-FaceKit light model: neutral face area, identity PCA modes and ARKit-named
//! expression shapes as per-vertex deltas (cm on disk, mm out).

use super::SynthError;
use crate::face::kernel::parse_obj;
use serde::Deserialize;

/// The ICT light model, as read from its files. Deltas are kept as stored (float32, cm).
#[derive(Clone, Debug)]
pub struct IctModel {
    /// Neutral positions, cm, ICT object frame (+X subject left, +Y up, +Z toward camera).
    pub neutral_cm: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
    pub identity_names: Vec<String>,
    pub expression_names: Vec<String>,
    /// [mode][vertex][xyz], cm.
    pub identity_deltas: Vec<f32>,
    /// [shape][vertex][xyz], cm.
    pub expression_deltas: Vec<f32>,
    /// The 68 Multi-PIE landmark vertices (empty if shapes.json has none).
    pub landmarks68: Vec<u32>,
    /// Vertices 0..narrow_face_vertices form ICT's narrow face area (the face without
    /// neck and ears), from shapes.json "narrow_face_area_vertices": "0-6705"; the whole
    /// mesh when absent.
    pub narrow_face_vertices: usize,
}

#[derive(Deserialize)]
struct ShapesJson {
    vertices: usize,
    triangles: usize,
    expressions: Vec<String>,
    identity_modes: Vec<String>,
    #[serde(default)]
    landmarks_multipie68: Vec<u32>,
    #[serde(default)]
    narrow_face_area_vertices: Option<String>,
}

fn read_f32(bytes: &[u8], what: &'static str, expected: usize) -> Result<Vec<f32>, SynthError> {
    if bytes.len() != expected * 4 {
        return Err(SynthError::Size { what, expected: expected * 4, got: bytes.len() });
    }
    let v: Vec<f32> = bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(SynthError::Data(format!("{what}: value {i} is not finite")));
    }
    Ok(v)
}

impl IctModel {
    /// Builds the model from the texts of `face_neutral.obj` and `shapes.json` and the
    /// bytes of `identity_deltas.f32` and `expression_deltas.f32`.
    pub fn from_parts(
        obj: &str,
        shapes_json: &str,
        identity: &[u8],
        expression: &[u8],
    ) -> Result<IctModel, SynthError> {
        let mesh = parse_obj(obj).map_err(SynthError::Face)?;
        let sj: ShapesJson = serde_json::from_str(shapes_json).map_err(|e| SynthError::Json(e.to_string()))?;
        let nv = mesh.positions.len();
        if sj.vertices != nv {
            return Err(SynthError::Data(format!(
                "shapes.json says {} vertices but face_neutral.obj has {nv}",
                sj.vertices
            )));
        }
        if sj.triangles != mesh.triangles.len() {
            return Err(SynthError::Data(format!(
                "shapes.json says {} triangles but face_neutral.obj has {}",
                sj.triangles,
                mesh.triangles.len()
            )));
        }
        if let Some(&v) = sj.landmarks_multipie68.iter().find(|&&v| v as usize >= nv) {
            return Err(SynthError::Data(format!("landmark vertex {v} is out of range ({nv} vertices)")));
        }
        if !sj.landmarks_multipie68.is_empty() && sj.landmarks_multipie68.len() != 68 {
            return Err(SynthError::Data(format!(
                "landmarks_multipie68 has {} entries, expected 68",
                sj.landmarks_multipie68.len()
            )));
        }
        let narrow_face_vertices = match &sj.narrow_face_area_vertices {
            None => nv,
            Some(r) => {
                let parsed = r
                    .split_once('-')
                    .and_then(|(a, b)| Some((a.trim().parse::<usize>().ok()?, b.trim().parse::<usize>().ok()?)));
                match parsed {
                    Some((0, last)) if last < nv => last + 1,
                    _ => {
                        return Err(SynthError::Data(format!(
                            "narrow_face_area_vertices '{r}' is not a range 0-N within the mesh"
                        )))
                    }
                }
            }
        };
        let identity_deltas = read_f32(identity, "identity_deltas.f32 bytes", sj.identity_modes.len() * nv * 3)?;
        let expression_deltas = read_f32(expression, "expression_deltas.f32 bytes", sj.expressions.len() * nv * 3)?;
        Ok(IctModel {
            neutral_cm: mesh.positions,
            triangles: mesh.triangles,
            identity_names: sj.identity_modes,
            expression_names: sj.expressions,
            identity_deltas,
            expression_deltas,
            landmarks68: sj.landmarks_multipie68,
            narrow_face_vertices,
        })
    }

    pub fn n_vertices(&self) -> usize {
        self.neutral_cm.len()
    }

    /// Index of an expression shape by ARKit name.
    pub fn expression_index(&self, name: &str) -> Option<usize> {
        self.expression_names.iter().position(|n| n == name)
    }

    /// Neutral in mm.
    pub fn neutral_mm(&self) -> Vec<[f64; 3]> {
        self.neutral_cm.iter().map(|p| p.map(|c| c * 10.0)).collect()
    }
}
