//! Mesh sequence export: PLY (binary little-endian or ASCII) and OBJ per frame, and a
//! glTF 2.0 binary (.glb) holding the whole sequence as a morph-target animation.
//!
//! Every kernel works on plain data: per frame a slice of `[f32; 3]` positions, one
//! triangle list `[u32; 3]` shared by all frames, and optional per-vertex sRGB colours.
//! Kernels write to any `impl Write` or return bytes; they never touch the file system.

mod glb;
mod obj;
mod ply;
#[cfg(test)]
mod tests;

pub use glb::{glb_bytes, write_glb, AxisConversion, GlbParams, Interpolation};
pub use obj::{obj_bytes, read_obj, write_obj, ObjParams};
pub use ply::{ply_bytes, read_ply, write_ply, PlyFormat, PlyParams};

use std::fmt;

/// Errors of the export kernels. Each message names the offending frame, vertex or
/// triangle so that a researcher can find the bad input.
#[derive(Debug)]
pub enum ExportError {
    /// The sequence has no frames.
    NoFrames,
    /// A frame has no vertices.
    NoVertices,
    /// A frame has a different vertex count from frame 0.
    VertexCountMismatch { frame: usize, expected: usize, found: usize },
    /// A triangle refers to a vertex that does not exist.
    IndexOutOfRange { triangle: usize, index: u32, vertex_count: usize },
    /// A coordinate is NaN or infinite.
    NonFinite { frame: usize, vertex: usize },
    /// The colour array does not have one entry per vertex.
    ColorCountMismatch { expected: usize, found: usize },
    /// A parameter is outside its valid range.
    BadParameter(String),
    /// A file being read is malformed.
    Parse(String),
    /// The underlying writer or reader failed.
    Io(std::io::Error),
}

impl fmt::Display for ExportError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ExportError::NoFrames => write!(f, "the mesh sequence has no frames"),
            ExportError::NoVertices => write!(f, "the mesh has no vertices"),
            ExportError::VertexCountMismatch { frame, expected, found } => write!(
                f,
                "frame {frame} has {found} vertices but frame 0 has {expected}; all frames must share one topology"
            ),
            ExportError::IndexOutOfRange { triangle, index, vertex_count } => {
                write!(f, "triangle {triangle} refers to vertex {index}, but the mesh has only {vertex_count} vertices")
            }
            ExportError::NonFinite { frame, vertex } => {
                write!(f, "vertex {vertex} of frame {frame} has a NaN or infinite coordinate")
            }
            ExportError::ColorCountMismatch { expected, found } => {
                write!(f, "{found} vertex colours given for a mesh of {expected} vertices")
            }
            ExportError::BadParameter(s) => write!(f, "bad export parameter: {s}"),
            ExportError::Parse(s) => write!(f, "malformed mesh file: {s}"),
            ExportError::Io(e) => write!(f, "i/o error while exporting: {e}"),
        }
    }
}

impl std::error::Error for ExportError {}

impl From<std::io::Error> for ExportError {
    fn from(e: std::io::Error) -> Self {
        ExportError::Io(e)
    }
}

/// A mesh read back from a PLY or OBJ file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MeshData {
    pub positions: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
    /// Per-vertex normals, when the file has them.
    pub normals: Option<Vec<[f32; 3]>>,
    /// Per-vertex sRGB colours, when the file has them.
    pub colors: Option<Vec<[u8; 3]>>,
}

/// Checks one frame against the shared topology: non-empty, finite, indices in range,
/// colours (if any) one per vertex.
pub fn validate_frame(
    frame: usize,
    positions: &[[f32; 3]],
    triangles: &[[u32; 3]],
    colors: Option<&[[u8; 3]]>,
) -> Result<(), ExportError> {
    if positions.is_empty() {
        return Err(ExportError::NoVertices);
    }
    for (v, p) in positions.iter().enumerate() {
        if !p.iter().all(|c| c.is_finite()) {
            return Err(ExportError::NonFinite { frame, vertex: v });
        }
    }
    let n = positions.len();
    for (t, tri) in triangles.iter().enumerate() {
        for &i in tri {
            if i as usize >= n {
                return Err(ExportError::IndexOutOfRange { triangle: t, index: i, vertex_count: n });
            }
        }
    }
    if let Some(c) = colors {
        if c.len() != n {
            return Err(ExportError::ColorCountMismatch { expected: n, found: c.len() });
        }
    }
    Ok(())
}

/// Area-weighted per-vertex normals (the sum of the adjacent triangles' cross products,
/// normalised). The triangle winding defines the outside: a counter-clockwise triangle
/// seen from a point faces that point. Vertices with no (or only degenerate) triangles
/// get the fallback normal `[0, 0, -1]`, which in the camera frame points at the camera.
/// Accumulation runs in f64 in triangle order, so the result is deterministic.
pub fn vertex_normals(positions: &[[f32; 3]], triangles: &[[u32; 3]]) -> Vec<[f32; 3]> {
    let mut acc = vec![[0.0f64; 3]; positions.len()];
    for tri in triangles {
        let [a, b, c] = tri.map(|i| i as usize);
        if a >= positions.len() || b >= positions.len() || c >= positions.len() {
            continue;
        }
        let p = |i: usize| positions[i].map(|x| x as f64);
        let (pa, pb, pc) = (p(a), p(b), p(c));
        let e1 = [pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]];
        let e2 = [pc[0] - pa[0], pc[1] - pa[1], pc[2] - pa[2]];
        let n = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
        for &i in &[a, b, c] {
            for k in 0..3 {
                acc[i][k] += n[k];
            }
        }
    }
    acc.iter()
        .map(|n| {
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if len > 0.0 && len.is_finite() {
                [(n[0] / len) as f32, (n[1] / len) as f32, (n[2] / len) as f32]
            } else {
                [0.0, 0.0, -1.0]
            }
        })
        .collect()
}
