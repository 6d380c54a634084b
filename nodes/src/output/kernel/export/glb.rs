//! glTF 2.0 binary (.glb) writer: one mesh whose morph targets are the frames of the
//! sequence, and an animation on the `weights` path that plays them at a given rate.

use super::{validate_frame, vertex_normals, ExportError};
use serde_json::{json, Value};
use std::io::Write;

/// How keyframes are blended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Interpolation {
    /// Linear cross-fade between consecutive frames (positions interpolate linearly).
    Linear,
    /// Each frame is held until the next keyframe.
    Step,
}

/// Coordinate frame conversion applied to positions and normals before writing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AxisConversion {
    /// Data are in the OpenCV camera frame (x right, y down, z forward); glTF wants
    /// y up and the viewer looking along -z, so (x, y, z) becomes (x, -y, -z). This is
    /// a rotation (180 degrees about x), so winding and handedness are preserved and the
    /// face looks at the default glTF camera.
    OpenCvToGltf,
    /// Write coordinates unchanged.
    None,
}

/// Parameters of [`write_glb`].
#[derive(Debug, Clone, PartialEq)]
pub struct GlbParams {
    /// Playback rate in frames per second; keyframe k sits at t_k = k / fps. Default 30.
    pub fps: f32,
    /// Keyframe blending; default [`Interpolation::Linear`] as the issue asks.
    pub interpolation: Interpolation,
    /// Names of the frames (morph targets), written to `mesh.extras.targetNames`;
    /// default `frame_00000`, `frame_00001`, ...
    pub frame_names: Option<Vec<String>>,
    /// Mesh and node name; default "face".
    pub mesh_name: String,
    /// Frame used as the base mesh; the morph targets are deltas from it. Default 0.
    pub base_frame: usize,
    /// Write NORMAL attributes (base and per-target deltas); default true.
    pub normals: bool,
    /// Axis conversion; default [`AxisConversion::OpenCvToGltf`].
    pub axis: AxisConversion,
    /// Unit scale applied to positions; default 0.001 (millimetres to metres, the glTF
    /// unit, so Blender shows a face 0.2 m wide).
    pub scale: f32,
    /// Material base colour (linear RGBA) used when no vertex colours are given (the
    /// vertex colours multiply it otherwise); default a light skin tone.
    pub base_color: [f32; 4],
    /// Render both sides of the surface (open face scans); default true.
    pub double_sided: bool,
}

impl Default for GlbParams {
    fn default() -> Self {
        GlbParams {
            fps: 30.0,
            interpolation: Interpolation::Linear,
            frame_names: None,
            mesh_name: "face".into(),
            base_frame: 0,
            normals: true,
            axis: AxisConversion::OpenCvToGltf,
            scale: 0.001,
            base_color: [0.8, 0.62, 0.52, 1.0],
            double_sided: true,
        }
    }
}

const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;
const FLOAT: u32 = 5126;
const UNSIGNED_INT: u32 = 5125;

struct Builder {
    bin: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
}

impl Builder {
    /// Appends one buffer view (4-byte aligned, tightly packed, so no byteStride).
    fn view(&mut self, bytes: &[u8], target: Option<u32>) -> usize {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        let offset = self.bin.len();
        self.bin.extend_from_slice(bytes);
        let mut v = json!({ "buffer": 0, "byteOffset": offset, "byteLength": bytes.len() });
        if let Some(t) = target {
            v["target"] = json!(t);
        }
        self.views.push(v);
        self.views.len() - 1
    }

    fn vec3(&mut self, data: &[[f32; 3]], with_bounds: bool) -> usize {
        let mut bytes = Vec::with_capacity(data.len() * 12);
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in data {
            for k in 0..3 {
                bytes.extend_from_slice(&p[k].to_le_bytes());
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let view = self.view(&bytes, Some(ARRAY_BUFFER));
        let mut a = json!({ "bufferView": view, "componentType": FLOAT, "count": data.len(), "type": "VEC3" });
        if with_bounds {
            a["min"] = json!(lo.map(|x| x as f64));
            a["max"] = json!(hi.map(|x| x as f64));
        }
        self.accessors.push(a);
        self.accessors.len() - 1
    }

    fn scalars(&mut self, data: &[f32], bounds: bool) -> usize {
        let mut bytes = Vec::with_capacity(data.len() * 4);
        for x in data {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        let view = self.view(&bytes, None);
        let mut a = json!({ "bufferView": view, "componentType": FLOAT, "count": data.len(), "type": "SCALAR" });
        if bounds {
            let lo = data.iter().copied().fold(f32::INFINITY, f32::min);
            let hi = data.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            a["min"] = json!([lo as f64]);
            a["max"] = json!([hi as f64]);
        }
        self.accessors.push(a);
        self.accessors.len() - 1
    }
}

fn srgb_to_linear(c: u8) -> f32 {
    let x = c as f32 / 255.0;
    if x <= 0.04045 {
        x / 12.92
    } else {
        ((x + 0.055) / 1.055).powf(2.4)
    }
}

/// Writes the sequence as a .glb: base positions/normals/indices of `frames[base_frame]`,
/// one morph target per frame (POSITION and NORMAL deltas from the base, POSITION with
/// min/max), and, for two or more frames, an animation whose `weights` sampler has
/// keyframe k at t_k = k / fps with weight 1 on target k and 0 elsewhere, so that frame k
/// shows exactly at t_k. Vertex colours (sRGB) become a linear float COLOR_0.
pub fn write_glb<W: Write>(
    mut w: W,
    frames: &[&[[f32; 3]]],
    triangles: &[[u32; 3]],
    colors: Option<&[[u8; 3]]>,
    params: &GlbParams,
) -> Result<(), ExportError> {
    let bytes = glb_bytes(frames, triangles, colors, params)?;
    w.write_all(&bytes)?;
    Ok(())
}

/// [`write_glb`] into a byte vector.
pub fn glb_bytes(
    frames: &[&[[f32; 3]]],
    triangles: &[[u32; 3]],
    colors: Option<&[[u8; 3]]>,
    params: &GlbParams,
) -> Result<Vec<u8>, ExportError> {
    if frames.is_empty() {
        return Err(ExportError::NoFrames);
    }
    if !(params.fps.is_finite() && params.fps > 0.0) {
        return Err(ExportError::BadParameter(format!("fps must be positive, got {}", params.fps)));
    }
    if !(params.scale.is_finite() && params.scale > 0.0) {
        return Err(ExportError::BadParameter(format!("scale must be positive, got {}", params.scale)));
    }
    if params.base_frame >= frames.len() {
        return Err(ExportError::BadParameter(format!(
            "base_frame {} is past the last frame {}",
            params.base_frame,
            frames.len() - 1
        )));
    }
    if !params.base_color.iter().all(|c| (0.0..=1.0).contains(c)) {
        return Err(ExportError::BadParameter("base_color components must lie in [0, 1]".into()));
    }
    if triangles.is_empty() {
        return Err(ExportError::BadParameter("the mesh has no triangles".into()));
    }
    let n = frames[0].len();
    for (f, fr) in frames.iter().enumerate() {
        if fr.len() != n {
            return Err(ExportError::VertexCountMismatch { frame: f, expected: n, found: fr.len() });
        }
        validate_frame(f, fr, triangles, if f == 0 { colors } else { None })?;
    }
    let names: Vec<String> = match &params.frame_names {
        Some(v) => {
            if v.len() != frames.len() {
                return Err(ExportError::BadParameter(format!("{} frame names for {} frames", v.len(), frames.len())));
            }
            v.clone()
        }
        None => (0..frames.len()).map(|k| format!("frame_{k:05}")).collect(),
    };
    // Convert every frame into glTF coordinates; reject overflow to infinity.
    let (sy, sz) = match params.axis {
        AxisConversion::OpenCvToGltf => (-1.0f32, -1.0f32),
        AxisConversion::None => (1.0, 1.0),
    };
    let s = params.scale;
    let conv: Vec<Vec<[f32; 3]>> =
        frames.iter().map(|fr| fr.iter().map(|p| [p[0] * s, p[1] * s * sy, p[2] * s * sz]).collect()).collect();
    for (f, fr) in conv.iter().enumerate() {
        if let Some(v) = fr.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
            return Err(ExportError::NonFinite { frame: f, vertex: v });
        }
    }
    let normals: Vec<Vec<[f32; 3]>> =
        if params.normals { conv.iter().map(|fr| vertex_normals(fr, triangles)).collect() } else { Vec::new() };
    let b = params.base_frame;
    let mut bd = Builder { bin: Vec::new(), views: Vec::new(), accessors: Vec::new() };
    let pos_acc = bd.vec3(&conv[b], true);
    let mut attributes = json!({ "POSITION": pos_acc });
    if params.normals {
        attributes["NORMAL"] = json!(bd.vec3(&normals[b], false));
    }
    if let Some(c) = colors {
        let lin: Vec<[f32; 3]> = c.iter().map(|c| c.map(srgb_to_linear)).collect();
        attributes["COLOR_0"] = json!(bd.vec3(&lin, false));
    }
    let mut idx = Vec::with_capacity(triangles.len() * 12);
    let mut max_index = 0u32;
    for t in triangles {
        for &i in t {
            idx.extend_from_slice(&i.to_le_bytes());
            max_index = max_index.max(i);
        }
    }
    let iview = bd.view(&idx, Some(ELEMENT_ARRAY_BUFFER));
    bd.accessors.push(json!({
        "bufferView": iview, "componentType": UNSIGNED_INT, "count": triangles.len() * 3,
        "type": "SCALAR", "min": [0], "max": [max_index]
    }));
    let idx_acc = bd.accessors.len() - 1;

    let animated = frames.len() >= 2;
    let mut primitive = json!({ "attributes": attributes, "indices": idx_acc, "mode": 4, "material": 0 });
    let mut mesh = json!({ "name": params.mesh_name, "primitives": [] });
    let mut animations = Vec::new();
    if animated {
        let mut targets = Vec::with_capacity(frames.len());
        for f in 0..frames.len() {
            let dp: Vec<[f32; 3]> =
                conv[f].iter().zip(&conv[b]).map(|(p, q)| [p[0] - q[0], p[1] - q[1], p[2] - q[2]]).collect();
            let mut t = json!({ "POSITION": bd.vec3(&dp, true) });
            if params.normals {
                let dn: Vec<[f32; 3]> =
                    normals[f].iter().zip(&normals[b]).map(|(p, q)| [p[0] - q[0], p[1] - q[1], p[2] - q[2]]).collect();
                t["NORMAL"] = json!(bd.vec3(&dn, false));
            }
            targets.push(t);
        }
        primitive["targets"] = json!(targets);
        let mut weights0 = vec![0.0f64; frames.len()];
        weights0[b] = 1.0;
        mesh["weights"] = json!(weights0);
        mesh["extras"] = json!({ "targetNames": names });
        let nf = frames.len();
        // Keyframe times are rounded *down* to f32, so that a player asked for the
        // exact time t_k = k / fps (in double precision) is at or past keyframe k: with
        // STEP interpolation, rounding up would show frame k - 1 at t_k.
        let times: Vec<f32> = (0..nf)
            .map(|k| {
                let t = k as f64 / params.fps as f64;
                let t32 = t as f32;
                if t32 as f64 > t && t32 > 0.0 {
                    f32::from_bits(t32.to_bits() - 1)
                } else {
                    t32
                }
            })
            .collect();
        if times.windows(2).any(|w| w[1] <= w[0]) || !times.iter().all(|t| t.is_finite()) {
            return Err(ExportError::BadParameter(format!(
                "fps {} is too high for {} keyframes to be distinct in f32 time",
                params.fps, nf
            )));
        }
        let mut wts = vec![0.0f32; nf * nf];
        for k in 0..nf {
            wts[k * nf + k] = 1.0;
        }
        let tin = bd.scalars(&times, true);
        let tout = bd.scalars(&wts, false);
        let interp = match params.interpolation {
            Interpolation::Linear => "LINEAR",
            Interpolation::Step => "STEP",
        };
        animations.push(json!({
            "name": "sequence",
            "samplers": [{ "input": tin, "output": tout, "interpolation": interp }],
            "channels": [{ "sampler": 0, "target": { "node": 0, "path": "weights" } }]
        }));
    }
    mesh["primitives"] = json!([primitive]);
    while !bd.bin.len().is_multiple_of(4) {
        bd.bin.push(0);
    }
    let mut doc = json!({
        "asset": { "version": "2.0", "generator": "faceflow ff_output" },
        "scene": 0,
        "scenes": [{ "nodes": [0] }],
        "nodes": [{ "mesh": 0, "name": params.mesh_name }],
        "meshes": [mesh],
        "materials": [{
            "name": "skin",
            "pbrMetallicRoughness": {
                "baseColorFactor": params.base_color.map(|x| x as f64),
                "metallicFactor": 0.0,
                "roughnessFactor": 0.6
            },
            "doubleSided": params.double_sided
        }],
        "accessors": bd.accessors,
        "bufferViews": bd.views,
        "buffers": [{ "byteLength": bd.bin.len() }]
    });
    if animated {
        doc["animations"] = json!(animations);
    }
    let mut js = serde_json::to_vec(&doc).map_err(|e| ExportError::BadParameter(e.to_string()))?;
    while !js.len().is_multiple_of(4) {
        js.push(b' ');
    }
    let total = 12 + 8 + js.len() + 8 + bd.bin.len();
    if total > u32::MAX as usize {
        return Err(ExportError::BadParameter(format!(
            "the .glb would be {total} bytes, over the 4 GiB limit of the format"
        )));
    }
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(&0x4654_6C67u32.to_le_bytes());
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(js.len() as u32).to_le_bytes());
    out.extend_from_slice(&0x4E4F_534Au32.to_le_bytes());
    out.extend_from_slice(&js);
    out.extend_from_slice(&(bd.bin.len() as u32).to_le_bytes());
    out.extend_from_slice(&0x004E_4942u32.to_le_bytes());
    out.extend_from_slice(&bd.bin);
    Ok(out)
}
