//! PLY writer (binary little-endian or ASCII) and a reader for the common subset.

use super::{validate_frame, vertex_normals, ExportError, MeshData};
use std::io::{BufRead, Read, Write};

/// PLY encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyFormat {
    /// `binary_little_endian 1.0`: compact and exact (f32 bits are preserved).
    BinaryLittleEndian,
    /// `ascii 1.0`: human readable; floats are written with Rust's shortest round-trip
    /// formatting, so reading back gives the identical f32.
    Ascii,
}

/// Parameters of [`write_ply`].
#[derive(Debug, Clone, PartialEq)]
pub struct PlyParams {
    /// Encoding; default binary little-endian (MeshLab, Blender and trimesh read it).
    pub format: PlyFormat,
    /// Write per-vertex normals `nx, ny, nz` (area-weighted); default true so that
    /// viewers shade smoothly.
    pub normals: bool,
    /// Optional comment line written into the header (no newlines); default none.
    pub comment: Option<String>,
}

impl Default for PlyParams {
    fn default() -> Self {
        PlyParams { format: PlyFormat::BinaryLittleEndian, normals: true, comment: None }
    }
}

/// Writes one frame as PLY: vertices (`x, y, z` float, optional `nx, ny, nz`, optional
/// `red, green, blue` uchar) and faces (`list uchar int vertex_indices`).
pub fn write_ply<W: Write>(
    mut w: W,
    positions: &[[f32; 3]],
    triangles: &[[u32; 3]],
    colors: Option<&[[u8; 3]]>,
    params: &PlyParams,
) -> Result<(), ExportError> {
    validate_frame(0, positions, triangles, colors)?;
    if triangles.len() > i32::MAX as usize || positions.len() > i32::MAX as usize {
        return Err(ExportError::BadParameter("mesh too large for PLY int indices".into()));
    }
    let normals = if params.normals { Some(vertex_normals(positions, triangles)) } else { None };
    let mut h = String::from("ply\n");
    h.push_str(match params.format {
        PlyFormat::BinaryLittleEndian => "format binary_little_endian 1.0\n",
        PlyFormat::Ascii => "format ascii 1.0\n",
    });
    h.push_str("comment written by faceflow\n");
    if let Some(c) = &params.comment {
        if c.contains('\n') || c.contains('\r') {
            return Err(ExportError::BadParameter("PLY comment must be a single line".into()));
        }
        h.push_str(&format!("comment {c}\n"));
    }
    h.push_str(&format!("element vertex {}\n", positions.len()));
    h.push_str("property float x\nproperty float y\nproperty float z\n");
    if normals.is_some() {
        h.push_str("property float nx\nproperty float ny\nproperty float nz\n");
    }
    if colors.is_some() {
        h.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    h.push_str(&format!("element face {}\n", triangles.len()));
    h.push_str("property list uchar int vertex_indices\nend_header\n");
    w.write_all(h.as_bytes())?;
    match params.format {
        PlyFormat::BinaryLittleEndian => {
            let stride = 12 + if normals.is_some() { 12 } else { 0 } + if colors.is_some() { 3 } else { 0 };
            let mut buf = Vec::with_capacity(positions.len() * stride + triangles.len() * 13);
            for (i, p) in positions.iter().enumerate() {
                for c in p {
                    buf.extend_from_slice(&c.to_le_bytes());
                }
                if let Some(n) = &normals {
                    for c in &n[i] {
                        buf.extend_from_slice(&c.to_le_bytes());
                    }
                }
                if let Some(col) = colors {
                    buf.extend_from_slice(&col[i]);
                }
            }
            for t in triangles {
                buf.push(3);
                for &i in t {
                    buf.extend_from_slice(&(i as i32).to_le_bytes());
                }
            }
            w.write_all(&buf)?;
        }
        PlyFormat::Ascii => {
            let mut s = String::with_capacity(positions.len() * 40 + triangles.len() * 20);
            use std::fmt::Write as _;
            for (i, p) in positions.iter().enumerate() {
                let _ = write!(s, "{:?} {:?} {:?}", p[0], p[1], p[2]);
                if let Some(n) = &normals {
                    let _ = write!(s, " {:?} {:?} {:?}", n[i][0], n[i][1], n[i][2]);
                }
                if let Some(col) = colors {
                    let _ = write!(s, " {} {} {}", col[i][0], col[i][1], col[i][2]);
                }
                s.push('\n');
            }
            for t in triangles {
                let _ = writeln!(s, "3 {} {} {}", t[0], t[1], t[2]);
            }
            w.write_all(s.as_bytes())?;
        }
    }
    Ok(())
}

/// [`write_ply`] into a byte vector.
pub fn ply_bytes(
    positions: &[[f32; 3]],
    triangles: &[[u32; 3]],
    colors: Option<&[[u8; 3]]>,
    params: &PlyParams,
) -> Result<Vec<u8>, ExportError> {
    let mut v = Vec::new();
    write_ply(&mut v, positions, triangles, colors, params)?;
    Ok(v)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Scalar> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
}

#[derive(Debug, Clone)]
struct Property {
    name: String,
    ty: Scalar,
    /// `Some(count type)` for list properties.
    list: Option<Scalar>,
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

enum Source<'a> {
    Ascii(std::str::SplitAsciiWhitespace<'a>),
    Binary { data: &'a [u8], pos: usize, big: bool },
}

impl Source<'_> {
    fn next(&mut self, ty: Scalar) -> Result<f64, ExportError> {
        match self {
            Source::Ascii(it) => {
                let tok = it.next().ok_or_else(|| ExportError::Parse("PLY body ends early".into()))?;
                tok.parse::<f64>().map_err(|_| ExportError::Parse(format!("bad PLY number '{tok}'")))
            }
            Source::Binary { data, pos, big } => {
                let n = ty.size();
                if *pos + n > data.len() {
                    return Err(ExportError::Parse("PLY body ends early".into()));
                }
                let mut b = [0u8; 8];
                b[..n].copy_from_slice(&data[*pos..*pos + n]);
                if *big {
                    b[..n].reverse();
                }
                *pos += n;
                Ok(match ty {
                    Scalar::I8 => b[0] as i8 as f64,
                    Scalar::U8 => b[0] as f64,
                    Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
                    Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
                    Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Scalar::F64 => f64::from_le_bytes(b),
                })
            }
        }
    }
}

/// Reads a PLY file (ASCII, binary little- or big-endian) with a `vertex` element
/// (`x, y, z`, optional `nx, ny, nz`, optional `red, green, blue`) and a `face` element
/// with a `vertex_indices` (or `vertex_index`) list; polygons are split into triangle
/// fans. Other elements and properties are skipped.
pub fn read_ply<R: Read>(mut r: R) -> Result<MeshData, ExportError> {
    let mut all = Vec::new();
    r.read_to_end(&mut all)?;
    let mut cursor = std::io::Cursor::new(&all[..]);
    let mut line = String::new();
    let mut read_line = |line: &mut String| -> Result<(), ExportError> {
        line.clear();
        let n = cursor.read_line(line)?;
        if n == 0 {
            return Err(ExportError::Parse("PLY header ends before end_header".into()));
        }
        Ok(())
    };
    read_line(&mut line)?;
    if line.trim() != "ply" {
        return Err(ExportError::Parse("not a PLY file (no 'ply' magic)".into()));
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        read_line(&mut line)?;
        let toks: Vec<&str> = line.split_whitespace().collect();
        match toks.first().copied() {
            Some("format") => format = toks.get(1).map(|s| s.to_string()),
            Some("element") => {
                if toks.len() < 3 {
                    return Err(ExportError::Parse(format!("bad element line '{}'", line.trim())));
                }
                let count =
                    toks[2].parse().map_err(|_| ExportError::Parse(format!("bad element count '{}'", toks[2])))?;
                elements.push(Element { name: toks[1].to_string(), count, props: Vec::new() });
            }
            Some("property") => {
                let el = elements.last_mut().ok_or_else(|| ExportError::Parse("property before any element".into()))?;
                let bad = || ExportError::Parse(format!("bad property line '{}'", line.trim()));
                if toks.get(1) == Some(&"list") {
                    if toks.len() < 5 {
                        return Err(bad());
                    }
                    let ct = Scalar::parse(toks[2]).ok_or_else(bad)?;
                    let ty = Scalar::parse(toks[3]).ok_or_else(bad)?;
                    el.props.push(Property { name: toks[4].to_string(), ty, list: Some(ct) });
                } else {
                    if toks.len() < 3 {
                        return Err(bad());
                    }
                    let ty = Scalar::parse(toks[1]).ok_or_else(bad)?;
                    el.props.push(Property { name: toks[2].to_string(), ty, list: None });
                }
            }
            Some("end_header") => break,
            _ => {}
        }
    }
    let body_start = cursor.position() as usize;
    let body = &all[body_start..];
    let text;
    let mut src = match format.as_deref() {
        Some("ascii") => {
            text = std::str::from_utf8(body).map_err(|_| ExportError::Parse("ASCII PLY body is not UTF-8".into()))?;
            Source::Ascii(text.split_ascii_whitespace())
        }
        Some("binary_little_endian") => Source::Binary { data: body, pos: 0, big: false },
        Some("binary_big_endian") => Source::Binary { data: body, pos: 0, big: true },
        other => return Err(ExportError::Parse(format!("unknown PLY format {other:?}"))),
    };
    let mut mesh = MeshData::default();
    for el in &elements {
        let find = |n: &str| el.props.iter().position(|p| p.name == n);
        let (ix, iy, iz) = (find("x"), find("y"), find("z"));
        let (inx, iny, inz) = (find("nx"), find("ny"), find("nz"));
        let (ir, ig, ib) = (find("red"), find("green"), find("blue"));
        let iface = find("vertex_indices").or_else(|| find("vertex_index"));
        let is_vertex = el.name == "vertex";
        let is_face = el.name == "face";
        let has_n = inx.is_some() && iny.is_some() && inz.is_some();
        let has_c = ir.is_some() && ig.is_some() && ib.is_some();
        if is_vertex {
            if ix.is_none() || iy.is_none() || iz.is_none() {
                return Err(ExportError::Parse("vertex element lacks x, y or z".into()));
            }
            mesh.positions.reserve(el.count);
            if has_n {
                mesh.normals = Some(Vec::with_capacity(el.count));
            }
            if has_c {
                mesh.colors = Some(Vec::with_capacity(el.count));
            }
        }
        let mut scalars = vec![0.0f64; el.props.len()];
        for _ in 0..el.count {
            let mut poly: Vec<u32> = Vec::new();
            for (pi, p) in el.props.iter().enumerate() {
                match p.list {
                    None => scalars[pi] = src.next(p.ty)?,
                    Some(ct) => {
                        let n = src.next(ct)?;
                        if !(0.0..=1e6).contains(&n) {
                            return Err(ExportError::Parse(format!("bad PLY list length {n}")));
                        }
                        let keep = Some(pi) == iface;
                        for _ in 0..n as usize {
                            let v = src.next(p.ty)?;
                            if keep {
                                if v < 0.0 || v > u32::MAX as f64 {
                                    return Err(ExportError::Parse(format!("bad vertex index {v}")));
                                }
                                poly.push(v as u32);
                            }
                        }
                    }
                }
            }
            if is_vertex {
                let g = |i: Option<usize>| scalars[i.unwrap_or(0)] as f32;
                mesh.positions.push([g(ix), g(iy), g(iz)]);
                if let Some(n) = mesh.normals.as_mut() {
                    n.push([g(inx), g(iny), g(inz)]);
                }
                if let Some(c) = mesh.colors.as_mut() {
                    let u = |i: Option<usize>| scalars[i.unwrap_or(0)].clamp(0.0, 255.0) as u8;
                    c.push([u(ir), u(ig), u(ib)]);
                }
            } else if is_face {
                for k in 1..poly.len().saturating_sub(1) {
                    mesh.triangles.push([poly[0], poly[k], poly[k + 1]]);
                }
            }
        }
    }
    let n = mesh.positions.len();
    for (t, tri) in mesh.triangles.iter().enumerate() {
        for &i in tri {
            if i as usize >= n {
                return Err(ExportError::IndexOutOfRange { triangle: t, index: i, vertex_count: n });
            }
        }
    }
    Ok(mesh)
}
