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

/// Number of triangles of `faces` whose normal on `end` points away (by more than 90
/// degrees) from its normal on `start`: fold-overs of a deformation from `start` to
/// `end`, which a distance-only energy cannot see. Triangles degenerate on `start` are
/// not counted; one that collapses to zero area on `end` is. Both meshes share `faces`,
/// and faces must index vertices of both.
pub fn folded_triangles(start: &[[f64; 3]], end: &[[f64; 3]], faces: &[[u32; 3]]) -> Result<usize, RegisterError> {
    if start.len() != end.len() {
        return Err(RegisterError::BadModel(format!(
            "fold count: the meshes have {} and {} vertices",
            start.len(),
            end.len()
        )));
    }
    let normal = |v: &[[f64; 3]], f: &[u32; 3]| {
        let p = |k: usize| Vector3::new(v[f[k] as usize][0], v[f[k] as usize][1], v[f[k] as usize][2]);
        (p(1) - p(0)).cross(&(p(2) - p(0)))
    };
    let mut folded = 0;
    for (fi, f) in faces.iter().enumerate() {
        if f.iter().any(|&v| v as usize >= start.len()) {
            return Err(RegisterError::BadModel(format!(
                "face {fi} refers to a vertex beyond the {} vertices",
                start.len()
            )));
        }
        let a = normal(start, f);
        if a.norm_squared() == 0.0 {
            continue;
        }
        if a.dot(&normal(end, f)) <= 0.0 {
            folded += 1;
        }
    }
    Ok(folded)
}

#[cfg(test)]
mod tests {
    use super::folded_triangles;

    /// An n x n grid of unit squares in the plane z = 0, two triangles each.
    fn grid(n: usize) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let pos = (0..(n + 1) * (n + 1)).map(|k| [(k % (n + 1)) as f64, (k / (n + 1)) as f64, 0.0]).collect();
        let mut tris = Vec::new();
        for j in 0..n {
            for i in 0..n {
                let v = |a: usize, b: usize| ((j + b) * (n + 1) + i + a) as u32;
                tris.push([v(0, 0), v(1, 0), v(1, 1)]);
                tris.push([v(0, 0), v(1, 1), v(0, 1)]);
            }
        }
        (pos, tris)
    }

    #[test]
    fn rigid_motions_and_smooth_bends_fold_nothing() {
        let (p, t) = grid(6);
        let (s, c) = 0.7f64.sin_cos();
        let moved: Vec<[f64; 3]> = p.iter().map(|q| [c * q[0] - s * q[2] + 3.0, q[1], s * q[0] + c * q[2]]).collect();
        assert_eq!(folded_triangles(&p, &moved, &t).unwrap(), 0);
        let bent: Vec<[f64; 3]> = p.iter().map(|q| [q[0], q[1], 0.2 * (q[0] - 3.0).powi(2)]).collect();
        assert_eq!(folded_triangles(&p, &bent, &t).unwrap(), 0);
    }

    #[test]
    fn a_vertex_pushed_across_its_neighbours_folds_its_fan() {
        let (p, t) = grid(6);
        // Vertex (3, 3) moved 1.5 units along +x, past its right neighbour (4, 3): the
        // triangles of its fan on the right-hand side turn over, the others do not.
        let mut q = p.clone();
        let v = 3 * 7 + 3;
        q[v][0] += 1.5;
        let n = folded_triangles(&p, &q, &t).unwrap();
        assert!(n > 0 && n < 6, "{n}");
        // A mirror image folds everything.
        let m: Vec<[f64; 3]> = p.iter().map(|x| [-x[0], x[1], x[2]]).collect();
        assert_eq!(folded_triangles(&p, &m, &t).unwrap(), t.len());
        // Collapsing all vertices onto one point counts every triangle.
        let z = vec![[1.0, 2.0, 3.0]; p.len()];
        assert_eq!(folded_triangles(&p, &z, &t).unwrap(), t.len());
        assert!(folded_triangles(&p, &z[..3], &t).is_err());
    }
}
