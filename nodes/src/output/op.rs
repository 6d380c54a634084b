//! `export.mesh`, `render.sheet`, `plot.embedding`, `plot.styles`: sinks that write files.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, PathRole, PortDecl, RunCtx};

use super::kernel::export::{glb_bytes, obj_bytes, ply_bytes, GlbParams, ObjParams, PlyFormat, PlyParams};
use super::kernel::plot::{bar_chart, plot3d, BarGroup, Plot3dParams, PlotParams, Series3d};
use super::kernel::raster::{
    contact_sheet, encode_png, render_tiles, sample_texture_uv, Camera, Pose, RenderParams, Rgb8Image, SheetParams,
};
use crate::io;

pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<(), OpError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .map_err(|e| OpError::new(format!("cannot create folder {}: {e}", parent.display())))?;
    }
    // Write next to the target, then rename: a reader never sees half a file.
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes).map_err(|e| OpError::new(format!("cannot write {}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| OpError::new(format!("cannot write {}: {e}", path.display())))
}

pub(crate) fn listing(files: &[(String, PathBuf, usize)]) -> Outputs {
    Outputs::from([(
        "files".into(),
        io::table(vec![
            ("subject", io::strings(files.iter().map(|f| f.0.as_str()))),
            ("path", io::strings(files.iter().map(|f| f.1.display().to_string()))),
            ("bytes", io::u32s(files.iter().map(|f| f.2.min(u32::MAX as usize) as u32))),
        ]),
    )])
}

pub(crate) fn files_port() -> Vec<PortDecl> {
    vec![PortDecl::new("files", "table", "the files written: subject, path, bytes")]
}

/// Safe file-name part of a subject name.
fn file_stem(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' { c } else { '_' }).collect()
}

/// Subject -> (frame, vertices) in frame order.
type MeshFrames = BTreeMap<String, Vec<(u32, Vec<[f32; 3]>)>>;

/// The frames of each subject of a mesh table as f32, in frame order.
fn mesh_frames(batch: &arrow_array::RecordBatch, port: &str) -> Result<MeshFrames, OpError> {
    let seq = io::read_mesh(batch, port)?;
    let mut out: MeshFrames = BTreeMap::new();
    for ((s, f), v) in seq {
        let v32: Vec<[f32; 3]> = v.iter().map(|p| [p[0] as f32, p[1] as f32, p[2] as f32]).collect();
        out.entry(s).or_default().push((f, v32));
    }
    Ok(out)
}

/// The `mesh` and `faces` inputs, the faces checked against the vertex count.
fn mesh_and_faces(inputs: &Inputs) -> Result<(MeshFrames, Vec<[u32; 3]>), OpError> {
    let subjects = mesh_frames(inputs.get("mesh")?, "mesh")?;
    let nv = subjects.values().next().and_then(|f| f.first()).map(|f| f.1.len());
    let faces = io::read_faces(inputs.get("faces")?, "faces", nv)?;
    Ok((subjects, faces))
}

/// See [`Op::doc`].
pub struct ExportMesh;

impl Op for ExportMesh {
    fn name(&self) -> &'static str {
        "export.mesh"
    }
    fn doc(&self) -> &'static str {
        "Writes mesh sequences as files: per subject a folder with PLY (binary little-endian, or ASCII) and OBJ files \
         per frame (with vertex normals), and a glTF 2.0 binary SUBJECT.glb holding the whole sequence as one mesh \
         with a morph target per frame and an animation of the morph weights at `fps` (plays in Blender and three.js; \
         checked with the Khronos glTF validator). The glb is converted to glTF's frame (y up, metres)."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::required("path", ParamTy::Path(PathRole::Output), "the folder to write into"),
            ParamDecl::new(
                "formats",
                ParamTy::List(Box::new(ParamTy::Choice(vec!["ply", "obj", "glb"]))),
                toml::Value::Array(vec!["ply".into(), "glb".into()]),
                "which files: ply and obj per frame, glb per subject",
            ),
            ParamDecl::new("ascii", ParamTy::Bool, false, "PLY as ASCII instead of binary little-endian"),
            ParamDecl::new(
                "fps",
                ParamTy::Float { min: Some(0.1), max: Some(1000.0) },
                20.0,
                "glb animation frames per second (3-D frames of the capture: camera fps / images per frame)",
            ),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("mesh", "mesh", "mesh sequence"), PortDecl::new("faces", "faces", "its triangles")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        files_port()
    }
    fn sink(&self) -> bool {
        true
    }
    fn sink_files(&self) -> Option<&'static str> {
        Some("files")
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let dir = ctx.params.path("path")?;
        let formats: Vec<String> = ctx
            .params
            .get("formats")
            .and_then(|v| v.as_array())
            .map(|a| a.iter().filter_map(|x| x.as_str().map(String::from)).collect())
            .unwrap_or_default();
        let (subjects, faces) = mesh_and_faces(inputs)?;
        let ply = PlyParams {
            format: if ctx.params.bool("ascii")? { PlyFormat::Ascii } else { PlyFormat::BinaryLittleEndian },
            ..PlyParams::default()
        };
        let mut files = Vec::new();
        for (si, (s, frames)) in subjects.iter().enumerate() {
            let stem = file_stem(s);
            for (f, v) in frames {
                for fmt in formats.iter().filter(|f| *f != "glb") {
                    let bytes = match fmt.as_str() {
                        "ply" => ply_bytes(v, &faces, None, &ply),
                        _ => obj_bytes(v, &faces, None, &ObjParams::default()),
                    }
                    .map_err(|e| OpError::new(format!("subject {s} frame {f}: {e}")))?;
                    let p = dir.join(&stem).join(format!("frame_{f:05}.{fmt}"));
                    write_file(&p, &bytes)?;
                    files.push((s.clone(), p, bytes.len()));
                }
            }
            if formats.iter().any(|f| f == "glb") {
                let refs: Vec<&[[f32; 3]]> = frames.iter().map(|f| f.1.as_slice()).collect();
                let params = GlbParams {
                    fps: ctx.params.f64("fps")? as f32,
                    frame_names: Some(frames.iter().map(|f| format!("frame_{:05}", f.0)).collect()),
                    mesh_name: s.clone(),
                    ..GlbParams::default()
                };
                let bytes =
                    glb_bytes(&refs, &faces, None, &params).map_err(|e| OpError::new(format!("subject {s}: {e}")))?;
                let p = dir.join(format!("{stem}.glb"));
                write_file(&p, &bytes)?;
                files.push((s.clone(), p, bytes.len()));
            }
            ctx.progress((si + 1) as f64 / subjects.len() as f64);
        }
        Ok(listing(&files))
    }
}

/// See [`Op::doc`].
pub struct RenderSheet;

impl Op for RenderSheet {
    fn name(&self) -> &'static str {
        "render.sheet"
    }
    fn doc(&self) -> &'static str {
        "Renders a mesh sequence into one PNG contact sheet (the paper's Figs. 5, 7, 9, 10): one row per subject (or \
         per synthesized style), one column per chosen frame, shaded with a software rasteriser (z-buffer, Lambert \
         and Blinn-Phong, supersampled) in an orthographic view of the camera frame fitted to all tiles; optionally \
         textured from the capture's colour images (each vertex projected into its frame's image through the \
         calibrated camera, lens distortion included)."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::required("path", ParamTy::Path(PathRole::Output), "the PNG file to write"),
            ParamDecl::new(
                "frames",
                ParamTy::List(Box::new(ParamTy::Int { min: Some(0), max: None })),
                toml::Value::Array(Vec::new()),
                "frame numbers shown as columns; empty: `columns` frames evenly spread over each subject's sequence",
            ),
            ParamDecl::new(
                "columns",
                ParamTy::Int { min: Some(1), max: Some(64) },
                5,
                "columns when `frames` is empty",
            ),
            ParamDecl::new(
                "tile_px",
                ParamTy::Int { min: Some(32), max: Some(4096) },
                256,
                "tile width and height, pixels",
            ),
            ParamDecl::new("title", ParamTy::Str, "", "title above the grid"),
            ParamDecl::new("supersample", ParamTy::Int { min: Some(1), max: Some(8) }, 3, "samples per pixel side"),
            ParamDecl::new(
                "texture",
                ParamTy::Choice(vec!["each", "first"]),
                "each",
                "with `textures`: each frame coloured from its own texture image, or every frame with the colours \
                 its vertices took from the first frame's (the texture then moves with the mesh: for synthesised \
                 sequences on a captured base)",
            ),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("mesh", "mesh", "mesh sequence (camera frame)"),
            PortDecl::new("faces", "faces", "its triangles"),
            PortDecl::optional(
                "textures",
                "textures",
                "colour images of the capture (synth.capture, load.capture): vertices are coloured by projecting \
                 them into the image of their subject and frame; subjects without images stay grey",
            ),
            PortDecl::optional(
                "capture",
                "capture",
                "the capture, for its camera calibration (needed with `textures`)",
            ),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        files_port()
    }
    fn sink(&self) -> bool {
        true
    }
    fn sink_files(&self) -> Option<&'static str> {
        Some("files")
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let path = ctx.params.path("path")?;
        let (subjects, faces) = mesh_and_faces(inputs)?;
        let chosen: Vec<u32> = ctx
            .params
            .get("frames")
            .and_then(|v| v.as_array())
            .map(|a| a.iter().filter_map(|x| x.as_integer().map(|i| i as u32)).collect())
            .unwrap_or_default();
        let ncol = if chosen.is_empty() { ctx.params.usize("columns")? } else { chosen.len() };
        let tile = ctx.params.usize("tile_px")? as u32;
        let mut tiles_src: Vec<&[[f32; 3]]> = Vec::new();
        // Per tile: subject, frame number, and the subject's first frame.
        let mut tile_of: Vec<(&str, u32, &[[f32; 3]])> = Vec::new();
        let mut col_labels: Vec<String> = Vec::new();
        let mut slots: Vec<Option<usize>> = Vec::new();
        for (name, frames) in &subjects {
            let pick: Vec<Option<usize>> = if chosen.is_empty() {
                (0..ncol).map(|c| Some(if ncol == 1 { 0 } else { c * (frames.len() - 1) / (ncol - 1) })).collect()
            } else {
                chosen.iter().map(|f| frames.iter().position(|x| x.0 == *f)).collect()
            };
            if col_labels.is_empty() {
                col_labels = pick
                    .iter()
                    .zip(0..)
                    .map(|(p, c)| match (p, chosen.get(c)) {
                        (_, Some(f)) => format!("frame {f}"),
                        (Some(i), None) => format!("frame {}", frames[*i].0),
                        (None, None) => String::new(),
                    })
                    .collect();
            }
            for p in pick {
                slots.push(p.map(|i| {
                    tiles_src.push(frames[i].1.as_slice());
                    tile_of.push((name.as_str(), frames[i].0, frames[0].1.as_slice()));
                    tiles_src.len() - 1
                }));
            }
        }
        if tiles_src.is_empty() {
            return Err(OpError::new("none of the chosen frames is in the mesh table"));
        }
        let camera = Camera::orthographic_fit_all(&tiles_src, Pose::default(), tile, tile, 0.05)
            .map_err(|e| OpError::new(e.to_string()))?;
        let rp = RenderParams {
            width: tile,
            height: tile,
            supersample: ctx.params.usize("supersample")? as u32,
            ..RenderParams::default()
        };
        let colors = match inputs.opt("textures") {
            None => None,
            Some(tb) => {
                let cap = inputs.opt("capture").ok_or_else(|| {
                    OpError::new(
                        "input `textures` needs input `capture` too (its camera calibration projects the vertices)",
                    )
                })?;
                let rig = crate::capture::op::rig_of(cap, "capture")?;
                // Each texture converted once, not once per tile.
                let tex: BTreeMap<String, Vec<Rgb8Image>> = crate::capture::op::textures_of(tb, "textures")?
                    .into_iter()
                    .map(|(s, imgs)| {
                        let imgs = imgs
                            .into_iter()
                            .map(|i| Rgb8Image { width: i.width, height: i.height, data: i.data })
                            .collect();
                        (s, imgs)
                    })
                    .collect();
                let first = ctx.params.str("texture")? == "first";
                let mut out = Vec::with_capacity(tiles_src.len());
                for (pos, (name, frame, first_pos)) in tiles_src.iter().zip(&tile_of) {
                    let (pts, f) = if first { (*first_pos, 0) } else { (*pos, *frame as usize) };
                    let c = match tex.get(*name).and_then(|t| t.get(f)) {
                        Some(img) => {
                            let uv: Vec<Option<[f64; 2]>> =
                                pts.iter().map(|p| rig.camera.project(p.map(f64::from))).collect();
                            sample_texture_uv(img, &uv, rp.base_color)
                                .map_err(|e| OpError::new(format!("input `textures`: subject {name} frame {f}: {e}")))?
                        }
                        None => vec![rp.base_color; pos.len()],
                    };
                    out.push(c);
                }
                Some(out)
            }
        };
        let color_refs: Option<Vec<&[[u8; 3]]>> = colors.as_ref().map(|c| c.iter().map(|v| v.as_slice()).collect());
        let rendered = render_tiles(&tiles_src, &faces, color_refs.as_deref(), &camera, &rp)
            .map_err(|e| OpError::new(e.to_string()))?;
        let blank = super::kernel::raster::Rgb8Image::new(tile, tile, rp.background);
        let tiles: Vec<_> =
            slots.iter().map(|s| s.map(|i| rendered[i].clone()).unwrap_or_else(|| blank.clone())).collect();
        let title = ctx.params.str("title")?;
        let sp = SheetParams {
            title: (!title.is_empty()).then(|| title.to_string()),
            row_labels: subjects.keys().cloned().collect(),
            col_labels,
            ..SheetParams::default()
        };
        let sheet = contact_sheet(&tiles, subjects.len(), ncol, &sp).map_err(|e| OpError::new(e.to_string()))?;
        let png = encode_png(&sheet).map_err(|e| OpError::new(e.to_string()))?;
        write_file(&path, &png)?;
        Ok(listing(&[(String::new(), path, png.len())]))
    }
}

/// See [`Op::doc`].
pub struct PlotEmbedding;

impl Op for PlotEmbedding {
    fn name(&self) -> &'static str {
        "plot.embedding"
    }
    fn doc(&self) -> &'static str {
        "Plots embeddings as 3-D curves (the paper's Fig. 6: one subject's LLE embedding; Fig. 8 left: every subject \
         on the unified manifold, with the mean manifold when connected): one curve per subject through its frames in \
         order, coordinates x0, x1, x2 (x2 = 0 for a 2-D embedding), orthographic view, ticks and legend."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::required("path", ParamTy::Path(PathRole::Output), "the PNG file to write"),
            ParamDecl::new("title", ParamTy::Str, "", "figure title"),
            ParamDecl::new("subject", ParamTy::Str, "", "plot only this subject (empty: every subject)"),
            ParamDecl::new("width_px", ParamTy::Int { min: Some(200), max: Some(4096) }, 800, "image width"),
            ParamDecl::new("height_px", ParamTy::Int { min: Some(200), max: Some(4096) }, 640, "image height"),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("embedding", "embedding", "coordinates per frame"),
            PortDecl::optional(
                "mean",
                "embedding",
                "the mean manifold (manifold.unify `mean`), drawn thicker in black",
            ),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        files_port()
    }
    fn sink(&self) -> bool {
        true
    }
    fn sink_files(&self) -> Option<&'static str> {
        Some("files")
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let path = ctx.params.path("path")?;
        let only = ctx.params.str("subject")?;
        let mut series = embedding_series(inputs.get("embedding")?, "embedding", only)?;
        if series.is_empty() {
            return Err(OpError::new(format!(
                "input `embedding` has no rows{}",
                if only.is_empty() { String::new() } else { format!(" for subject {only}") }
            )));
        }
        if let Some(m) = inputs.opt("mean") {
            for mut s in embedding_series(m, "mean", "")? {
                s.color = Some([0, 0, 0]);
                s.line_width = 3.0;
                series.push(s);
            }
        }
        let title = ctx.params.str("title")?;
        let params = Plot3dParams {
            plot: PlotParams {
                width: ctx.params.usize("width_px")? as u32,
                height: ctx.params.usize("height_px")? as u32,
                title: (!title.is_empty()).then(|| title.to_string()),
                x_label: "x0".into(),
                y_label: "x1".into(),
                ..PlotParams::default()
            },
            z_label: "x2".into(),
            ..Plot3dParams::default()
        };
        let plot = plot3d(&series, &params).map_err(|e| OpError::new(e.to_string()))?;
        let png = encode_png(&plot.image).map_err(|e| OpError::new(e.to_string()))?;
        write_file(&path, &png)?;
        Ok(listing(&[(only.to_string(), path, png.len())]))
    }
}

fn embedding_series(batch: &arrow_array::RecordBatch, port: &str, only: &str) -> Result<Vec<Series3d>, OpError> {
    let subj = io::str_column(batch, port, "subject")?;
    let frame = io::u32_column(batch, port, "frame")?;
    let x0 = io::f64_column(batch, port, "x0")?;
    let x1 = io::f64_column(batch, port, "x1").unwrap_or_else(|_| vec![0.0; x0.len()]);
    let x2 = io::f64_column(batch, port, "x2").unwrap_or_else(|_| vec![0.0; x0.len()]);
    let mut by: BTreeMap<&str, Vec<(u32, [f64; 3])>> = BTreeMap::new();
    for i in 0..subj.len() {
        if only.is_empty() || subj[i] == only {
            if ![x0[i], x1[i], x2[i]].iter().all(|v| v.is_finite()) {
                return Err(OpError::new(format!("input `{port}`: row {i} has a non-finite coordinate")));
            }
            by.entry(subj[i].as_str()).or_default().push((frame[i], [x0[i], x1[i], x2[i]]));
        }
    }
    Ok(by
        .into_iter()
        .map(|(s, mut pts)| {
            pts.sort_by_key(|p| p.0);
            Series3d::line(s, pts.into_iter().map(|p| p.1).collect())
        })
        .collect())
}

/// See [`Op::doc`].
pub struct PlotStyles;

impl Op for PlotStyles {
    fn name(&self) -> &'static str {
        "plot.styles"
    }
    fn doc(&self) -> &'static str {
        "Plots the style vectors b^s of style.svd as a grouped bar chart, one group per component and one colour per \
         subject (the paper's Fig. 8 right)."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::required("path", ParamTy::Path(PathRole::Output), "the PNG file to write"),
            ParamDecl::new("title", ParamTy::Str, "", "figure title"),
            ParamDecl::new("width_px", ParamTy::Int { min: Some(200), max: Some(4096) }, 800, "image width"),
            ParamDecl::new("height_px", ParamTy::Int { min: Some(200), max: Some(4096) }, 480, "image height"),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("styles", "style_vectors", "style vectors per subject (style.svd)")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        files_port()
    }
    fn sink(&self) -> bool {
        true
    }
    fn sink_files(&self) -> Option<&'static str> {
        Some("files")
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let path = ctx.params.path("path")?;
        let b = inputs.get("styles")?;
        let subj = io::str_column(b, "styles", "subject")?;
        let vals = io::read_list_f64(b, "styles", "values")?;
        let k = vals.iter().map(|v| v.len()).max().unwrap_or(0);
        if k == 0 {
            return Err(OpError::new("input `styles` holds no style vector"));
        }
        let cats: Vec<String> = (0..k).map(|j| format!("b{j}")).collect();
        let groups: Vec<BarGroup> = subj
            .iter()
            .zip(&vals)
            .map(|(s, v)| BarGroup {
                name: s.clone(),
                values: (0..k).map(|j| v.get(j).copied().unwrap_or(0.0)).collect(),
                color: None,
            })
            .collect();
        let title = ctx.params.str("title")?;
        let params = PlotParams {
            width: ctx.params.usize("width_px")? as u32,
            height: ctx.params.usize("height_px")? as u32,
            title: (!title.is_empty()).then(|| title.to_string()),
            x_label: "component".into(),
            y_label: "value".into(),
            ..PlotParams::default()
        };
        let plot = bar_chart(&cats, &groups, &params).map_err(|e| OpError::new(e.to_string()))?;
        let png = encode_png(&plot.image).map_err(|e| OpError::new(e.to_string()))?;
        write_file(&path, &png)?;
        Ok(listing(&[(String::new(), path, png.len())]))
    }
}
