//! Wavefront OBJ writer with vertex normals, and a reader for the common subset.

use super::{validate_frame, vertex_normals, ExportError, MeshData};
use std::fmt::Write as _;
use std::io::{Read, Write};

/// Parameters of [`write_obj`].
#[derive(Debug, Clone, PartialEq)]
pub struct ObjParams {
    /// Write `vn` lines (area-weighted vertex normals) and `f a//a ...` faces; default
    /// true, as the issue asks for smooth shading in viewers.
    pub normals: bool,
    /// Object name for the `o` line; default "face".
    pub object_name: String,
}

impl Default for ObjParams {
    fn default() -> Self {
        ObjParams { normals: true, object_name: "face".into() }
    }
}

/// Writes one frame as OBJ. Colours, when given, use the widespread `v x y z r g b`
/// extension (components in [0, 1]) that MeshLab, Blender and trimesh read.
pub fn write_obj<W: Write>(
    mut w: W,
    positions: &[[f32; 3]],
    triangles: &[[u32; 3]],
    colors: Option<&[[u8; 3]]>,
    params: &ObjParams,
) -> Result<(), ExportError> {
    validate_frame(0, positions, triangles, colors)?;
    if params.object_name.contains('\n') {
        return Err(ExportError::BadParameter("OBJ object name must be a single line".into()));
    }
    let mut s = String::with_capacity(positions.len() * 60 + triangles.len() * 30);
    let _ = writeln!(s, "# written by faceflow\no {}", params.object_name);
    for (i, p) in positions.iter().enumerate() {
        let _ = write!(s, "v {:?} {:?} {:?}", p[0], p[1], p[2]);
        if let Some(c) = colors {
            let f = |x: u8| x as f32 / 255.0;
            let _ = write!(s, " {:?} {:?} {:?}", f(c[i][0]), f(c[i][1]), f(c[i][2]));
        }
        s.push('\n');
    }
    if params.normals {
        for n in vertex_normals(positions, triangles) {
            let _ = writeln!(s, "vn {:?} {:?} {:?}", n[0], n[1], n[2]);
        }
        for t in triangles {
            let (a, b, c) = (t[0] as u64 + 1, t[1] as u64 + 1, t[2] as u64 + 1);
            let _ = writeln!(s, "f {a}//{a} {b}//{b} {c}//{c}");
        }
    } else {
        for t in triangles {
            let _ = writeln!(s, "f {} {} {}", t[0] as u64 + 1, t[1] as u64 + 1, t[2] as u64 + 1);
        }
    }
    w.write_all(s.as_bytes())?;
    Ok(())
}

/// [`write_obj`] into a byte vector.
pub fn obj_bytes(
    positions: &[[f32; 3]],
    triangles: &[[u32; 3]],
    colors: Option<&[[u8; 3]]>,
    params: &ObjParams,
) -> Result<Vec<u8>, ExportError> {
    let mut v = Vec::new();
    write_obj(&mut v, positions, triangles, colors, params)?;
    Ok(v)
}

fn resolve(tok: &str, count: usize, line: usize) -> Result<Option<u32>, ExportError> {
    if tok.is_empty() {
        return Ok(None);
    }
    let i: i64 = tok.parse().map_err(|_| ExportError::Parse(format!("line {line}: bad index '{tok}'")))?;
    let idx = if i > 0 { i - 1 } else { count as i64 + i };
    if i == 0 || idx < 0 || idx >= count as i64 {
        return Err(ExportError::Parse(format!("line {line}: index {i} out of range")));
    }
    Ok(Some(idx as u32))
}

/// Reads an OBJ file: `v` (with optional `r g b` colours in [0, 1]), `vn` and `f` lines
/// (forms `a`, `a/b`, `a/b/c`, `a//c`, negative indices allowed); polygons are split
/// into triangle fans. Normals are returned per vertex only when every face corner
/// names one, taking the last normal seen for each vertex.
pub fn read_obj<R: Read>(mut r: R) -> Result<MeshData, ExportError> {
    let mut text = String::new();
    r.read_to_string(&mut text)?;
    let mut mesh = MeshData::default();
    let mut colors: Vec<[u8; 3]> = Vec::new();
    let mut vn: Vec<[f32; 3]> = Vec::new();
    let mut corner_normals: Vec<(u32, u32)> = Vec::new();
    let mut all_have_normals = true;
    for (ln, line) in text.lines().enumerate() {
        let ln = ln + 1;
        let mut toks = line.split_whitespace();
        let Some(kw) = toks.next() else { continue };
        let nums = |toks: std::str::SplitWhitespace| -> Result<Vec<f32>, ExportError> {
            toks.map(|t| t.parse::<f32>().map_err(|_| ExportError::Parse(format!("line {ln}: bad number '{t}'"))))
                .collect()
        };
        match kw {
            "v" => {
                let v = nums(toks)?;
                if v.len() < 3 {
                    return Err(ExportError::Parse(format!("line {ln}: vertex with fewer than 3 coordinates")));
                }
                mesh.positions.push([v[0], v[1], v[2]]);
                if v.len() >= 6 {
                    colors.push([v[3], v[4], v[5]].map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8));
                }
            }
            "vn" => {
                let v = nums(toks)?;
                if v.len() < 3 {
                    return Err(ExportError::Parse(format!("line {ln}: normal with fewer than 3 components")));
                }
                vn.push([v[0], v[1], v[2]]);
            }
            "f" => {
                let mut poly = Vec::new();
                for t in toks {
                    let mut parts = t.split('/');
                    let v = resolve(parts.next().unwrap_or(""), mesh.positions.len(), ln)?
                        .ok_or_else(|| ExportError::Parse(format!("line {ln}: face corner without vertex")))?;
                    let _vt = parts.next();
                    let n = match parts.next() {
                        Some(s) => resolve(s, vn.len(), ln)?,
                        None => None,
                    };
                    match n {
                        Some(n) => corner_normals.push((v, n)),
                        None => all_have_normals = false,
                    }
                    poly.push(v);
                }
                for k in 1..poly.len().saturating_sub(1) {
                    mesh.triangles.push([poly[0], poly[k], poly[k + 1]]);
                }
            }
            _ => {}
        }
    }
    if !colors.is_empty() {
        if colors.len() != mesh.positions.len() {
            return Err(ExportError::Parse("only some vertices carry colours".into()));
        }
        mesh.colors = Some(colors);
    }
    if all_have_normals && !corner_normals.is_empty() {
        let mut normals = vec![[0.0f32; 3]; mesh.positions.len()];
        for (v, n) in corner_normals {
            normals[v as usize] = vn[n as usize];
        }
        mesh.normals = Some(normals);
    }
    Ok(mesh)
}
