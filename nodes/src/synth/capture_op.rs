//! `synth.capture`: synthetic subjects rendered through the projector-camera model into
//! a capture (SPEC §4), with the ground truth of every camera image.

use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, PortDecl, RunCtx};
use rayon::prelude::*;

use super::op::{correspondence_table, subject_params, synth_from_params, truth_frames, truth_ports, truth_tables};
use crate::capture::kernel::{parse_calibration, write_calibration};
use crate::capture::op::{capture_ports, capture_tables_flat, FlatSubject};
use crate::render::kernel::{GeometryBuffer, ImageModel, MeshScene, Renderer};
use crate::rig::Rig;

/// Procedural skin albedo per vertex: a smooth pattern of light and darker patches
/// (so textures show correspondence) in [0.45, 0.75] grey, tinted for the colour image.
pub fn skin_albedo(rest: &[[f64; 3]]) -> (Vec<f32>, Vec<[f32; 3]>) {
    let grey: Vec<f32> = rest
        .iter()
        .map(|p| {
            let s = (p[0] / 7.0).sin() * (p[1] / 9.0).sin() * (p[2] / 11.0).sin();
            let fine = (p[0] / 2.3 + p[1] / 3.1).sin() * 0.3;
            (0.6 + 0.12 * s + 0.03 * fine) as f32
        })
        .collect();
    let rgb = grey.iter().map(|&g| [(g * 1.25).min(1.0), g, g * 0.82]).collect();
    (grey, rgb)
}

/// See [`Op::doc`].
pub struct SynthCapture;

fn model_from(p: &faceflow_engine::Params) -> Result<ImageModel, OpError> {
    let t = match p.get("image") {
        Some(toml::Value::Table(t)) => t.clone(),
        _ => toml::Table::new(),
    };
    let mut m = ImageModel::default();
    for (k, v) in &t {
        let x = match v {
            toml::Value::Float(f) => *f,
            toml::Value::Integer(i) => *i as f64,
            _ => return Err(OpError::new(format!("parameter `image.{k}` must be a number"))),
        };
        match k.as_str() {
            "offset" => m.offset = x,
            "amplitude" => m.amplitude = x,
            "ambient" => m.ambient = x,
            "background" => m.background = x,
            "gamma" => m.gamma = x,
            "full_well" => m.full_well = x,
            "read_noise" => m.read_noise = x,
            "seed" => m.seed = x as u64,
            other => {
                return Err(OpError::new(format!(
                    "parameter `image` has no field `{other}` (offset, amplitude, ambient, background, gamma, full_well, read_noise, seed)"
                )))
            }
        }
    }
    Ok(m)
}

impl Op for SynthCapture {
    fn name(&self) -> &'static str {
        "synth.capture"
    }
    fn doc(&self) -> &'static str {
        "Renders synthetic subjects (as `synth.truth`) through the structured-light rig into a capture (SPEC §4): each \
         camera image at its own instant (image i at t = i / camera_fps, so motion within a pattern block is real), \
         showing pattern i mod P; image = albedo x (pattern^gamma + ambient), shadowed and background pixels without \
         fringe; shot noise (full well) and read noise; quantised to the calibration's bit depth. A colour texture per \
         3-D frame (block of P images), taken with the middle image of the finest fringe set (the instant of the \
         decoded depth; the block's middle for a single set), and landmarks.csv-style clicked feature points on image 0 with Gaussian click \
         noise. Ground truth per camera image (`frame` = image index): mesh, weights, pose; identities; the feature \
         points' ICT vertices. The default rig is 512 x 512, 25 degree triangulation, about 260 x 244 mm at 700 mm, \
         one 3-step set of period 24 with a cross marker (see docs/capture.md)."
    }
    fn version(&self) -> u32 {
        2
    }
    fn params(&self) -> Vec<ParamDecl> {
        let mut p = subject_params();
        p.push(ParamDecl::new(
            "frames",
            ParamTy::Int { min: Some(1), max: Some(100_000) },
            4,
            "3-D frames (pattern blocks) per subject: the capture has frames x P camera images",
        ));
        p.push(ParamDecl::new(
            "calibration",
            ParamTy::Table,
            toml::Value::Table(toml::Table::new()),
            "calibration.toml contents overriding the default rig, table by table ([camera], [projector], [capture], [[fringes]]); e.g. fringes = [{ period = 24.0, steps = 3 }, { period = 1200.0, steps = 3 }] for two-frequency temporal unwrapping",
        ));
        p.push(ParamDecl::new(
            "image",
            ParamTy::Table,
            toml::Value::Table(toml::Table::new()),
            "image model overrides: offset (0.5), amplitude (0.4), ambient (0.03), background (0.01), gamma (1), full_well (40000 electrons; 0: no shot noise), read_noise (0.003 of full scale; 0: none), seed (0)",
        ));
        p.push(ParamDecl::new(
            "click_noise_px",
            ParamTy::Float { min: Some(0.0), max: Some(50.0) },
            1.0,
            "standard deviation of the clicked landmarks, camera pixels",
        ));
        p.push(ParamDecl::new("textures", ParamTy::Bool, true, "render a colour texture per 3-D frame"));
        p
    }
    fn outputs(&self) -> Vec<PortDecl> {
        let mut o = capture_ports();
        o.extend(truth_ports());
        o.push(PortDecl::new("correspondence", "correspondence", "ICT vertex of each named feature point"));
        o
    }
    fn run(&self, ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        let p = ctx.params;
        let rig = rig_from(p)?;
        let model = model_from(p)?;
        let synth = synth_from_params(p)?;
        let per_block = rig.patterns_per_block();
        let n_images = p.usize("frames")? * per_block;
        let times: Vec<f64> = (0..n_images).map(|i| i as f64 / rig.camera_fps).collect();
        let truth = truth_frames(&synth, &times)?;
        let renderer = Renderer::new(&rig).map_err(|e| OpError::new(format!("calibration: {e}")))?;
        let neutral = synth.ict.neutral_mm();
        let (albedo, rgb_albedo) = skin_albedo(&neutral);
        let faces = &synth.ict.triangles;
        let face_model = crate::face::op::load_model(&p.path("mediapipe")?, &Default::default())?;
        let corr =
            super::kernel::feature_vertices_on_ict(&face_model, &synth.ict).map_err(|e| OpError::new(e.to_string()))?;
        let click = p.f64("click_noise_px")?;
        let with_tex = p.bool("textures")?;
        let n_sub = truth.len();
        let blocks = p.usize("frames")?;
        let npx = rig.camera.width as usize * rig.camera.height as usize;
        let total = n_sub * n_images;
        let too_big =
            || OpError::new(format!("{n_sub} subjects x {n_images} images of {npx} pixels do not fit in memory"));
        // Every camera image and texture of every subject goes straight into the buffers
        // that become the tables' binary columns: subject after subject, image after image.
        let mut pixels = vec![0u16; total.checked_mul(npx).ok_or_else(too_big)?];
        let mut rgb = vec![0u8; if with_tex { (n_sub * blocks).checked_mul(3 * npx).ok_or_else(too_big)? } else { 0 }];
        let mut tex_slots: Vec<Option<&mut [u8]>> = if with_tex {
            rgb.chunks_mut(3 * npx).map(Some).collect()
        } else {
            (0..n_sub * blocks).map(|_| None).collect()
        };
        let tex_at = texture_position(&rig);
        let done = std::sync::atomic::AtomicUsize::new(0);
        // One task per 3-D frame (pattern block) of any subject, each with its own reused
        // geometry buffer; the truth tables are built alongside. Every output value
        // depends only on its image's mesh and noise key, so the thread count and the
        // order in which tasks run change nothing.
        let render_all = || -> Result<(), OpError> {
            pixels.par_chunks_mut(per_block * npx).zip(tex_slots.par_iter_mut()).enumerate().try_for_each_init(
                GeometryBuffer::default,
                |gb, (b, (px, tex))| -> Result<(), OpError> {
                    let (si, block) = (b / blocks, b % blocks);
                    let (name, frames) = &truth[si];
                    for (j, out) in px.chunks_mut(npx).enumerate() {
                        let i = block * per_block + j;
                        let scene =
                            MeshScene { vertices: &frames[i].vertices, faces, albedo: &albedo, rgb: Some(&rgb_albedo) };
                        renderer
                            .trace_mesh_into(&scene, gb)
                            .map_err(|e| OpError::new(format!("subject {name} image {i}: {e}")))?;
                        let (set, step) = rig.pattern_of_image(i);
                        let key = ((si as u64) << 32) | i as u64;
                        renderer.shade_to(gb, set, step, &model, key, out).map_err(|e| OpError::new(e.to_string()))?;
                        // The texture of a 3-D frame is taken with the middle image of
                        // its finest set, the instant of the decoded depth.
                        if j == tex_at {
                            if let Some(t) = tex.as_deref_mut() {
                                renderer.texture_to(gb, &model, t).map_err(|e| OpError::new(e.to_string()))?;
                            }
                        }
                        let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                        ctx.progress(n as f64 / total as f64);
                    }
                    Ok(())
                },
            )
        };
        let (rendered, mut out) = rayon::join(render_all, || {
            let mut out = Outputs::new();
            truth_tables(&synth, &truth, &mut out);
            out
        });
        rendered?;
        drop(tex_slots);
        // Clicked landmarks on image 0: the feature points' ICT vertices, projected, plus click noise.
        let mut landmarks = Vec::with_capacity(n_sub);
        for (si, (_, frames)) in truth.iter().enumerate() {
            let mut rng = super::kernel::rng::Rng::new(0xC11C_u64 ^ (si as u64) << 8);
            let mut lm = Vec::new();
            for c in &corr {
                let x = frames[0].vertices[c.vertex as usize];
                if let Some(uv) = rig.camera.project(x) {
                    let (du, dv) = (rng.normal() * click, rng.normal() * click);
                    let (u, v) = (uv[0] + du, uv[1] + dv);
                    if rig.camera.contains([u, v]) {
                        lm.push((c.name.clone(), u, v));
                    }
                }
            }
            landmarks.push(lm);
        }
        let flat: Vec<FlatSubject<'_>> = truth
            .iter()
            .zip(&landmarks)
            .map(|((name, _), lm)| FlatSubject { name: name.as_str(), landmarks: lm.as_slice() })
            .collect();
        let n_tex = if with_tex { blocks } else { 0 };
        let (c, t, l) = capture_tables_flat(&rig, &flat, n_images, pixels, n_tex, rgb)?;
        out.insert("capture".into(), c);
        out.insert("textures".into(), t);
        out.insert("landmarks".into(), l);
        out.insert("correspondence".into(), correspondence_table(&corr));
        Ok(out)
    }
}

/// Where in a pattern block the colour texture is taken: the middle step (the lower
/// middle for an even count) of the finest set ([`Rig::finest_set`]), whose phase
/// gives the decoded depth, so that colour and depth of a 3-D frame share one instant;
/// for a single set, the block's middle image.
pub fn texture_position(rig: &Rig) -> usize {
    rig.finest_set().map_or(0, |s| rig.set_start(s) + (rig.fringes[s].steps as usize).saturating_sub(1) / 2)
}

/// The default synthetic rig with the graph's `calibration` overrides applied.
pub fn rig_from(p: &faceflow_engine::Params) -> Result<Rig, OpError> {
    let base = write_calibration(&Rig::default_synthetic());
    let mut doc: toml::Table = toml::from_str(&base).map_err(|e| OpError::new(format!("default calibration: {e}")))?;
    if let Some(toml::Value::Table(over)) = p.get("calibration") {
        for (k, v) in over {
            match (doc.get_mut(k), v) {
                (Some(toml::Value::Table(dst)), toml::Value::Table(src)) => {
                    for (kk, vv) in src {
                        dst.insert(kk.clone(), vv.clone());
                    }
                }
                _ => {
                    doc.insert(k.clone(), v.clone());
                }
            }
        }
    }
    let text = toml::to_string(&doc).map_err(|e| OpError::new(format!("calibration: {e}")))?;
    parse_calibration(&text, std::path::Path::new("parameter `calibration`")).map_err(|e| OpError::new(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::texture_position;
    use crate::rig::{FringeSet, Rig};

    #[test]
    fn the_texture_is_taken_with_the_middle_step_of_the_finest_set() {
        let set = |period: f64, steps: u32| FringeSet { period, steps, marker: None };
        let mut rig = Rig::default_synthetic();
        assert_eq!(texture_position(&rig), 1, "one 3-step set: the block's middle");
        rig.fringes = vec![set(24.0, 3), set(1200.0, 3)];
        assert_eq!(texture_position(&rig), 1, "fine set first: its images 0-2");
        rig.fringes = vec![set(1200.0, 3), set(96.0, 4), set(24.0, 5)];
        assert_eq!(texture_position(&rig), 9, "fine set last: its images 7-11");
        rig.fringes = vec![set(96.0, 4)];
        assert_eq!(texture_position(&rig), 1, "4 steps: the lower middle");
    }
}
