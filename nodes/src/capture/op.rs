//! `load.capture` and `save.capture`, and the conversion between a capture folder and
//! its three tables: `capture` (camera images; the calibration rides in the schema
//! metadata as calibration.toml text), `textures`, `landmarks`.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::{ArrayRef, BinaryArray, RecordBatch};
use arrow_schema::Schema;
use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, PathRole, PortDecl, RunCtx};

use super::kernel::{
    load_capture, parse_calibration, save_capture, write_calibration, Capture, Image16, RgbImage, SubjectCapture,
};
use crate::io;
use crate::rig::Rig;

/// Schema metadata key holding the calibration (calibration.toml text).
pub const CALIBRATION_KEY: &str = "faceflow.calibration";

fn with_meta(b: RecordBatch, rig: &Rig) -> RecordBatch {
    let mut md = std::collections::HashMap::new();
    md.insert(CALIBRATION_KEY.to_string(), write_calibration(rig));
    let schema = Schema::new_with_metadata(b.schema().fields().clone(), md);
    b.with_schema(Arc::new(schema)).expect("same fields")
}

/// The rig of a `capture` table.
pub fn rig_of(batch: &RecordBatch, port: &str) -> Result<Rig, OpError> {
    let text = batch.schema().metadata().get(CALIBRATION_KEY).cloned().ok_or_else(|| {
        OpError::new(format!(
            "input `{port}` carries no calibration (schema metadata `{CALIBRATION_KEY}`): is it a capture table?"
        ))
    })?;
    parse_calibration(&text, std::path::Path::new("<capture table>")).map_err(|e| OpError::new(e.to_string()))
}

/// A capture as tables.
pub fn capture_tables(cap: &Capture) -> (RecordBatch, RecordBatch, RecordBatch) {
    let (mut s, mut idx, mut w, mut h, mut bd, mut px) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut ts, mut tf, mut tw, mut th, mut trgb) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut ls, mut ln, mut lu, mut lv) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for sub in &cap.subjects {
        for (i, im) in sub.images.iter().enumerate() {
            s.push(sub.name.clone());
            idx.push(i as u32);
            w.push(im.width);
            h.push(im.height);
            bd.push(im.bit_depth);
            px.push(im.data.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>());
        }
        for (i, t) in sub.textures.iter().enumerate() {
            ts.push(sub.name.clone());
            tf.push(i as u32);
            tw.push(t.width);
            th.push(t.height);
            trgb.push(t.data.clone());
        }
        for (n, u, v) in &sub.landmarks {
            ls.push(sub.name.clone());
            ln.push(n.clone());
            lu.push(*u);
            lv.push(*v);
        }
    }
    let bin = |v: &[Vec<u8>]| -> ArrayRef { Arc::new(BinaryArray::from_iter_values(v.iter())) };
    let images = io::table(vec![
        ("subject", io::strings(&s)),
        ("image", io::u32s(idx)),
        ("width", io::u32s(w)),
        ("height", io::u32s(h)),
        ("bit_depth", io::u32s(bd)),
        ("pixels", bin(&px)),
    ]);
    let textures = io::table(vec![
        ("subject", io::strings(&ts)),
        ("frame", io::u32s(tf)),
        ("width", io::u32s(tw)),
        ("height", io::u32s(th)),
        ("rgb", bin(&trgb)),
    ]);
    let landmarks = io::table(vec![
        ("subject", io::strings(&ls)),
        ("name", io::strings(&ln)),
        ("u", io::f64s(lu)),
        ("v", io::f64s(lv)),
    ]);
    (with_meta(images, &cap.rig), textures, landmarks)
}

/// The rows of one subject in [`capture_tables_flat`]: its name, its clicked landmarks.
pub struct FlatSubject<'a> {
    /// Subject name (the `subject` column).
    pub name: &'a str,
    /// Clicked feature points: (name, u, v) in camera pixels.
    pub landmarks: &'a [(String, f64, f64)],
}

/// The tables of [`capture_tables`] for a capture whose pixels already lie end to end:
/// every subject has `images` camera images and `textures` colour images of the rig's
/// camera size, in `pixels` (subject after subject, image after image, row-major) and
/// `rgb` (likewise, 3 bytes per pixel). The buffers become the tables' binary columns
/// without a copy. The same tables, bit for bit, as `capture_tables` of the same images.
pub fn capture_tables_flat(
    rig: &Rig,
    subjects: &[FlatSubject<'_>],
    images: usize,
    mut pixels: Vec<u16>,
    textures: usize,
    rgb: Vec<u8>,
) -> Result<(RecordBatch, RecordBatch, RecordBatch), OpError> {
    let (w, h) = (rig.camera.width, rig.camera.height);
    let npx = w as usize * h as usize;
    let n_sub = subjects.len();
    if pixels.len() != n_sub * images * npx || rgb.len() != n_sub * textures * 3 * npx {
        return Err(OpError::new(format!(
            "capture buffers hold {} pixel values and {} texture bytes, expected {} and {} ({n_sub} subjects, \
             {images} images and {textures} textures each, {w} x {h})",
            pixels.len(),
            rgb.len(),
            n_sub * images * npx,
            n_sub * textures * 3 * npx
        )));
    }
    // Pixel values are stored little-endian (a no-op on little-endian machines).
    pixels.iter_mut().for_each(|v| *v = v.to_le());
    let images_t = io::table(vec![
        ("subject", io::strings(subjects.iter().flat_map(|s| std::iter::repeat_n(s.name, images)))),
        ("image", io::u32s((0..n_sub).flat_map(|_| 0..images as u32))),
        ("width", io::u32s(std::iter::repeat_n(w, n_sub * images))),
        ("height", io::u32s(std::iter::repeat_n(h, n_sub * images))),
        ("bit_depth", io::u32s(std::iter::repeat_n(rig.bit_depth, n_sub * images))),
        ("pixels", flat_binary(arrow_buffer::Buffer::from_vec(pixels), 2 * npx, n_sub * images, "pixels")?),
    ]);
    let textures_t = io::table(vec![
        ("subject", io::strings(subjects.iter().flat_map(|s| std::iter::repeat_n(s.name, textures)))),
        ("frame", io::u32s((0..n_sub).flat_map(|_| 0..textures as u32))),
        ("width", io::u32s(std::iter::repeat_n(w, n_sub * textures))),
        ("height", io::u32s(std::iter::repeat_n(h, n_sub * textures))),
        ("rgb", flat_binary(arrow_buffer::Buffer::from_vec(rgb), 3 * npx, n_sub * textures, "rgb")?),
    ]);
    let lm = || subjects.iter().flat_map(|s| s.landmarks.iter().map(move |l| (s.name, l)));
    let landmarks = io::table(vec![
        ("subject", io::strings(lm().map(|(s, _)| s))),
        ("name", io::strings(lm().map(|(_, l)| l.0.as_str()))),
        ("u", io::f64s(lm().map(|(_, l)| l.1))),
        ("v", io::f64s(lm().map(|(_, l)| l.2))),
    ]);
    Ok((with_meta(images_t, rig), textures_t, landmarks))
}

/// A Binary column of `n` values of `size` bytes each, laid end to end in `values`.
fn flat_binary(values: arrow_buffer::Buffer, size: usize, n: usize, what: &str) -> Result<ArrayRef, OpError> {
    let too_big = || {
        OpError::new(format!(
            "column `{what}`: {n} values of {size} bytes exceed the 2 GiB of one Binary column (fewer frames or subjects per node)"
        ))
    };
    let total = size.checked_mul(n).ok_or_else(too_big)?;
    if total > i32::MAX as usize {
        return Err(too_big());
    }
    let offsets: Vec<i32> = (0..=n).map(|k| (k * size) as i32).collect();
    let offsets = arrow_buffer::OffsetBuffer::new(arrow_buffer::ScalarBuffer::from(offsets));
    let a = BinaryArray::try_new(offsets, values, None).map_err(|e| OpError::new(format!("column `{what}`: {e}")))?;
    Ok(Arc::new(a))
}

/// Images of each subject in capture order, from a `capture` table.
pub fn images_of(batch: &RecordBatch, port: &str) -> Result<BTreeMap<String, Vec<Image16>>, OpError> {
    let s = io::str_column(batch, port, "subject")?;
    let idx = io::u32_column(batch, port, "image")?;
    let w = io::u32_column(batch, port, "width")?;
    let h = io::u32_column(batch, port, "height")?;
    let bd = io::u32_column(batch, port, "bit_depth")?;
    let px = io::column(batch, port, "pixels")?
        .as_binary_opt::<i32>()
        .ok_or_else(|| OpError::new(format!("column `pixels` of input `{port}` must be Binary")))?;
    let mut rows: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (i, name) in s.iter().enumerate() {
        rows.entry(name.clone()).or_default().push(i);
    }
    let mut out = BTreeMap::new();
    for (name, mut r) in rows {
        r.sort_by_key(|&i| idx[i]);
        let mut ims = Vec::with_capacity(r.len());
        for (k, &i) in r.iter().enumerate() {
            if idx[i] as usize != k {
                return Err(OpError::new(format!(
                    "input `{port}`: subject {name} has no image {k} (images must be numbered from 0 without gaps)"
                )));
            }
            let bytes = px.value(i);
            let n = (w[i] as usize) * (h[i] as usize);
            if bytes.len() != 2 * n {
                return Err(OpError::new(format!(
                    "input `{port}`: subject {name} image {k}: {} bytes of pixels for {}x{} (want {})",
                    bytes.len(),
                    w[i],
                    h[i],
                    2 * n
                )));
            }
            let data = bytes.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
            ims.push(Image16 { width: w[i], height: h[i], bit_depth: bd[i], data });
        }
        out.insert(name, ims);
    }
    Ok(out)
}

/// Textures of each subject, by 3-D frame.
pub fn textures_of(batch: &RecordBatch, port: &str) -> Result<BTreeMap<String, Vec<RgbImage>>, OpError> {
    let s = io::str_column(batch, port, "subject")?;
    let f = io::u32_column(batch, port, "frame")?;
    let w = io::u32_column(batch, port, "width")?;
    let h = io::u32_column(batch, port, "height")?;
    let px = io::column(batch, port, "rgb")?
        .as_binary_opt::<i32>()
        .ok_or_else(|| OpError::new(format!("column `rgb` of input `{port}` must be Binary")))?;
    let mut rows: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (i, name) in s.iter().enumerate() {
        rows.entry(name.clone()).or_default().push(i);
    }
    let mut out = BTreeMap::new();
    for (name, mut r) in rows {
        r.sort_by_key(|&i| f[i]);
        out.insert(
            name,
            r.iter().map(|&i| RgbImage { width: w[i], height: h[i], data: px.value(i).to_vec() }).collect(),
        );
    }
    Ok(out)
}

/// Rebuilds a capture from its tables.
pub fn capture_from_tables(
    images: &RecordBatch,
    textures: Option<&RecordBatch>,
    landmarks: Option<&RecordBatch>,
) -> Result<Capture, OpError> {
    let rig = rig_of(images, "capture")?;
    let ims = images_of(images, "capture")?;
    let mut tex = match textures {
        Some(t) => textures_of(t, "textures")?,
        None => BTreeMap::new(),
    };
    let mut lms: BTreeMap<String, Vec<(String, f64, f64)>> = BTreeMap::new();
    if let Some(l) = landmarks {
        let s = io::str_column(l, "landmarks", "subject")?;
        let n = io::str_column(l, "landmarks", "name")?;
        let u = io::f64_column(l, "landmarks", "u")?;
        let v = io::f64_column(l, "landmarks", "v")?;
        for i in 0..s.len() {
            lms.entry(s[i].clone()).or_default().push((n[i].clone(), u[i], v[i]));
        }
    }
    let subjects = ims
        .into_iter()
        .map(|(name, images)| SubjectCapture {
            textures: tex.remove(&name).unwrap_or_default(),
            landmarks: lms.remove(&name).unwrap_or_default(),
            name,
            images,
        })
        .collect();
    Ok(Capture { rig, subjects })
}

/// The three capture ports.
pub fn capture_ports() -> Vec<PortDecl> {
    vec![
        PortDecl::new("capture", "capture", "camera images in capture order, calibration in the schema metadata"),
        PortDecl::new("textures", "textures", "colour images, one per 3-D frame (may be empty)"),
        PortDecl::new("landmarks", "landmarks", "clicked feature points on frame 0 (may be empty)"),
    ]
}

/// See [`Op::doc`].
pub struct LoadCapture;

impl Op for LoadCapture {
    fn name(&self) -> &'static str {
        "load.capture"
    }
    fn doc(&self) -> &'static str {
        "Reads a capture folder (SPEC §4): calibration.toml, then per subject folder img_00000.png ... (8- or 16-bit \
         grayscale, values 0..2^bit_depth-1), optional texture_00000.png (colour, one per 3-D frame) and landmarks.csv \
         (name,u,v). Rejects, naming the file: a missing calibration or a bad field in it, images of the wrong size or \
         bit depth, a missing image, an image count that is not a whole number of pattern blocks, landmark names that \
         are not feature points of the model connected to `features`."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![ParamDecl::required("path", ParamTy::Path(PathRole::InputDir), "the capture folder")]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::optional(
            "features",
            "feature_points",
            "the model's feature points: landmark names are checked against them",
        )]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        capture_ports()
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let dir = ctx.params.path("path")?;
        let names: Option<Vec<String>> = match inputs.opt("features") {
            Some(f) => Some(io::str_column(f, "features", "name")?),
            None => None,
        };
        let refs: Option<Vec<&str>> = names.as_ref().map(|n| n.iter().map(String::as_str).collect());
        let cap = load_capture(&dir, refs.as_deref()).map_err(|e| OpError::new(e.to_string()))?;
        let (c, t, l) = capture_tables(&cap);
        Ok(Outputs::from([("capture".into(), c), ("textures".into(), t), ("landmarks".into(), l)]))
    }
}

/// See [`Op::doc`].
pub struct SaveCapture;

impl Op for SaveCapture {
    fn name(&self) -> &'static str {
        "save.capture"
    }
    fn doc(&self) -> &'static str {
        "Writes a capture folder exactly as SPEC §4 describes (what a scanner writes, what `load.capture` reads): \
         calibration.toml, img_NNNNN.png (16-bit when bit_depth > 8), texture_NNNNN.png, landmarks.csv. The folder \
         must be empty or absent unless `overwrite = true` (then it is replaced). A sink: it runs on every run."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::required("path", ParamTy::Path(PathRole::Output), "the folder to write"),
            ParamDecl::new("overwrite", ParamTy::Bool, false, "replace an existing capture folder"),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("capture", "capture", "camera images"),
            PortDecl::optional("textures", "textures", "colour images"),
            PortDecl::optional("landmarks", "landmarks", "clicked points"),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("files", "table", "subjects and image counts written")]
    }
    fn sink(&self) -> bool {
        true
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let dir = ctx.params.path("path")?;
        let cap = capture_from_tables(inputs.get("capture")?, inputs.opt("textures"), inputs.opt("landmarks"))?;
        if dir.exists() && ctx.params.bool("overwrite")? {
            if !dir.join("calibration.toml").exists()
                && std::fs::read_dir(&dir).map(|mut d| d.next().is_some()).unwrap_or(false)
            {
                return Err(OpError::new(format!("{}: not a capture folder; refusing to overwrite it", dir.display())));
            }
            std::fs::remove_dir_all(&dir).map_err(|e| OpError::new(format!("{}: {e}", dir.display())))?;
        }
        save_capture(&dir, &cap).map_err(|e| OpError::new(e.to_string()))?;
        let mut out = Outputs::new();
        out.insert(
            "files".into(),
            io::table(vec![
                ("subject", io::strings(cap.subjects.iter().map(|s| s.name.as_str()))),
                ("images", io::u32s(cap.subjects.iter().map(|s| s.images.len() as u32))),
                ("textures", io::u32s(cap.subjects.iter().map(|s| s.textures.len() as u32))),
                ("path", io::strings(cap.subjects.iter().map(|s| dir.join(&s.name).display().to_string()))),
            ]),
        );
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_tables_are_the_tables_of_the_same_images() {
        let mut rig = Rig::default_synthetic();
        rig.camera.width = 16;
        rig.camera.height = 8;
        let npx = 16 * 8;
        let names = ["s1", "other"];
        let (n_img, n_tex) = (6, 2);
        let pixels: Vec<u16> = (0..2 * n_img * npx).map(|i| (i as u16).wrapping_mul(2654) % 4096).collect();
        let rgb: Vec<u8> = (0..2 * n_tex * 3 * npx).map(|i| (i * 31 % 251) as u8).collect();
        let lms = [vec![("nose_tip".to_string(), 3.5, 2.25), ("chin".to_string(), 1.0, 7.0)], vec![]];
        let cap = Capture {
            rig: rig.clone(),
            subjects: (0..2)
                .map(|s| SubjectCapture {
                    name: names[s].into(),
                    images: (0..n_img)
                        .map(|i| Image16 {
                            width: 16,
                            height: 8,
                            bit_depth: rig.bit_depth,
                            data: pixels[(s * n_img + i) * npx..(s * n_img + i + 1) * npx].to_vec(),
                        })
                        .collect(),
                    textures: (0..n_tex)
                        .map(|i| RgbImage {
                            width: 16,
                            height: 8,
                            data: rgb[(s * n_tex + i) * 3 * npx..(s * n_tex + i + 1) * 3 * npx].to_vec(),
                        })
                        .collect(),
                    landmarks: lms[s].clone(),
                })
                .collect(),
        };
        let (c, t, l) = capture_tables(&cap);
        let flat: Vec<FlatSubject<'_>> =
            (0..2).map(|s| FlatSubject { name: names[s], landmarks: lms[s].as_slice() }).collect();
        let (fc, ft, fl) = capture_tables_flat(&rig, &flat, n_img, pixels.clone(), n_tex, rgb.clone()).unwrap();
        for (a, b) in [(&c, &fc), (&t, &ft), (&l, &fl)] {
            assert!(a == b);
            let (x, y) = (faceflow_engine::table::ipc_bytes(a).unwrap(), faceflow_engine::table::ipc_bytes(b).unwrap());
            assert!(x == y, "IPC bytes differ");
        }
        // Buffers of the wrong size are an error, not a panic.
        assert!(capture_tables_flat(&rig, &flat, n_img, pixels[1..].to_vec(), n_tex, rgb).is_err());
    }
}
