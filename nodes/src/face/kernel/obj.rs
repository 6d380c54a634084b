//! A small Wavefront OBJ reader: vertex positions and (fan-triangulated) faces only.

use super::FaceError;

/// Positions and triangles read from an OBJ text. Texture coordinates and normals are
/// accepted and ignored; polygons with more than three corners are split into a fan.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjMesh {
    pub positions: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

fn bad(line: usize, msg: impl Into<String>) -> FaceError {
    FaceError::Obj { line, msg: msg.into() }
}

/// Parses the `v` and `f` records of an OBJ file. Face indices may be 1-based absolute or
/// negative (relative to the vertices read so far), in any of the `v`, `v/vt`, `v//vn`,
/// `v/vt/vn` forms. Every error carries its 1-based line number.
pub fn parse_obj(text: &str) -> Result<ObjMesh, FaceError> {
    let mut positions: Vec<[f64; 3]> = Vec::new();
    let mut faces: Vec<(usize, Vec<i64>)> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let content = raw.split('#').next().unwrap_or("");
        let mut it = content.split_whitespace();
        match it.next() {
            Some("v") => {
                let mut p = [0.0f64; 3];
                for (k, slot) in p.iter_mut().enumerate() {
                    let tok = it.next().ok_or_else(|| bad(line, format!("vertex has {k} coordinates, expected 3")))?;
                    let v: f64 =
                        tok.parse().map_err(|_| bad(line, format!("vertex coordinate '{tok}' is not a number")))?;
                    if !v.is_finite() {
                        return Err(bad(line, format!("vertex coordinate '{tok}' is not finite")));
                    }
                    *slot = v;
                }
                positions.push(p);
            }
            Some("f") => {
                let mut idx = Vec::new();
                for tok in it {
                    let first = tok.split('/').next().unwrap_or("");
                    let v: i64 =
                        first.parse().map_err(|_| bad(line, format!("face index '{tok}' is not an integer")))?;
                    let abs = if v > 0 {
                        v - 1
                    } else if v < 0 {
                        positions.len() as i64 + v
                    } else {
                        return Err(bad(line, "face index 0 is invalid (OBJ indices start at 1)"));
                    };
                    idx.push(abs);
                }
                if idx.len() < 3 {
                    return Err(bad(line, format!("face has {} corners, expected at least 3", idx.len())));
                }
                faces.push((line, idx));
            }
            _ => {}
        }
    }
    let n = positions.len() as i64;
    let mut triangles = Vec::new();
    for (line, idx) in faces {
        for &v in &idx {
            if v < 0 || v >= n {
                return Err(bad(line, format!("face refers to vertex {} but the file has {} vertices", v + 1, n)));
            }
        }
        for k in 1..idx.len() - 1 {
            let t = [idx[0] as u32, idx[k] as u32, idx[k + 1] as u32];
            if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
                return Err(bad(line, "face repeats a vertex (degenerate triangle)"));
            }
            triangles.push(t);
        }
    }
    if positions.is_empty() {
        return Err(bad(0, "the file contains no vertices"));
    }
    Ok(ObjMesh { positions, triangles })
}
