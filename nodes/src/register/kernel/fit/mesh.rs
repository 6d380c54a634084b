//! Mesh helpers for the registration.

use super::RegisterError;
use nalgebra::Vector3;

/// Area-weighted unit vertex normals of a triangle mesh, oriented as a whole
/// toward the camera: if the area-weighted mean normal points along +z, every
/// normal is flipped, so that normals of a camera-facing surface have
/// `n.z < 0` like the scan's. Vertices on no face get a zero normal.
pub fn vertex_normals(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> Result<Vec<Vector3<f64>>, RegisterError> {
    if vertices.is_empty() {
        return Err(RegisterError::BadModel("the model has no vertices".into()));
    }
    if let Some(i) = vertices.iter().position(|p| !p.iter().all(|x| x.is_finite())) {
        return Err(RegisterError::BadModel(format!("vertex {i} has a NaN or infinite coordinate")));
    }
    let mut acc = vec![Vector3::zeros(); vertices.len()];
    let mut total = Vector3::zeros();
    for (fi, f) in faces.iter().enumerate() {
        if f.iter().any(|&v| v as usize >= vertices.len()) {
            return Err(RegisterError::BadModel(format!(
                "face {fi} refers to a vertex beyond the {} vertices",
                vertices.len()
            )));
        }
        let p = |k: usize| {
            let v = vertices[f[k] as usize];
            Vector3::new(v[0], v[1], v[2])
        };
        // Twice the area times the unit normal.
        let n = (p(1) - p(0)).cross(&(p(2) - p(0)));
        total += n;
        for &v in f {
            acc[v as usize] += n;
        }
    }
    let flip = if total[2] > 0.0 { -1.0 } else { 1.0 };
    Ok(acc
        .into_iter()
        .map(|n| {
            let len = n.norm();
            if len > 0.0 && len.is_finite() {
                n * (flip / len)
            } else {
                Vector3::zeros()
            }
        })
        .collect())
}
