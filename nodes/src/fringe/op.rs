//! `fringe.decode`: the Arrow adapter over [`super::kernel::Decoder`].

use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Partition, PortDecl, RunCtx};
use rayon::prelude::*;

use super::kernel::{window_starts, DecodeConfig, Decoder, Unresolved, UnwrapMethod, WindowMode};
use crate::capture::op::{images_of, rig_of, textures_of};
use crate::io;

/// See [`Op::doc`].
pub struct FringeDecode;

impl Op for FringeDecode {
    fn name(&self) -> &'static str {
        "fringe.decode"
    }
    fn doc(&self) -> &'static str {
        "Decodes a capture into 3-D points (paper §2): N-step wrapped phase (any N >= 3) with offset, modulation and a \
         validity mask; unwrapping either temporal (hierarchical over all frequency sets) or spatial (quality-guided, \
         Herráez et al. 2002, union-find merging) with the absolute fringe order from the cross marker, found along its \
         epipolar line, or from the working-distance prior; groups neither reaches are dropped, never guessed; \
         triangulation of the undistorted camera ray with the projector's plane of constant column. Block windows (P \
         consecutive images per 3-D frame, the paper's 40 Hz) or sliding windows (every image with the P - 1 before it, \
         120 Hz). Colour from the texture image when `textures` is connected. No NaN or infinite coordinate leaves."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        let d = DecodeConfig::default();
        vec![
            ParamDecl::new("unwrap", ParamTy::Choice(vec!["spatial", "temporal"]), "spatial", "spatial: one set plus marker or prior (the paper's); temporal: multi-frequency"),
            ParamDecl::new("window", ParamTy::Choice(vec!["block", "sliding"]), "block", "block: P images per 3-D frame; sliding: every image with the P - 1 before it"),
            ParamDecl::new("min_modulation", ParamTy::Float { min: Some(0.0), max: Some(1.0) }, d.mask.min_modulation as f64, "minimum fringe modulation B (fraction of full scale)"),
            ParamDecl::new("min_gamma", ParamTy::Float { min: Some(0.0), max: None }, d.mask.min_gamma as f64, "minimum data modulation B / A"),
            ParamDecl::new("min_offset", ParamTy::Float { min: Some(0.0), max: Some(1.0) }, d.mask.min_offset as f64, "minimum offset A (fraction of full scale): background"),
            ParamDecl::new("saturation", ParamTy::Float { min: Some(0.0), max: Some(1.0) }, d.mask.saturation as f64, "a pixel with any step at or above this fraction of full scale is saturated"),
            ParamDecl::new("max_phase_step", ParamTy::Float { min: Some(0.0), max: None }, d.spatial.max_phase_step as f64, "spatial: mask pixels whose wrapped phase jumps more than this (rad) to a neighbour (grazing silhouettes); >= pi gives plain Herráez"),
            ParamDecl::new("min_group_size", ParamTy::Int { min: Some(1), max: None }, d.spatial.min_group_size as i64, "spatial: smaller unwrapped groups are dropped"),
            ParamDecl::new("unresolved", ParamTy::Choice(vec!["drop", "prior"]), "drop", "spatial: groups the marker does not reach are dropped, or placed by the working-distance prior"),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("capture", "capture", "camera images and calibration"),
            PortDecl::optional("textures", "textures", "colour images, sampled for r, g, b"),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new(
                "points",
                "points",
                "3-D points; extra columns `image` (the window's middle camera image) and, with textures, r, g, b",
            ),
            PortDecl::new("stats", "table", "per 3-D frame: valid pixels, groups (marker, prior, dropped), points"),
        ]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let p = ctx.params;
        let cap = inputs.get("capture")?;
        let rig = rig_of(cap, "capture")?;
        let d = DecodeConfig::default();
        let cfg = DecodeConfig {
            unwrap: if p.str("unwrap")? == "temporal" { UnwrapMethod::Temporal } else { UnwrapMethod::Spatial },
            mask: super::kernel::MaskParams {
                min_modulation: p.f64("min_modulation")? as f32,
                min_gamma: p.f64("min_gamma")? as f32,
                min_offset: p.f64("min_offset")? as f32,
                saturation: p.f64("saturation")? as f32,
            },
            spatial: super::kernel::SpatialParams {
                max_phase_step: p.f64("max_phase_step")? as f32,
                min_group_size: p.usize("min_group_size")?,
                ..d.spatial
            },
            unresolved: if p.str("unresolved")? == "prior" { Unresolved::Prior } else { Unresolved::Drop },
            ..d
        };
        let mode = if p.str("window")? == "sliding" { WindowMode::Sliding } else { WindowMode::Block };
        let dec = Decoder::new(&rig, &cfg).map_err(|e| OpError::new(format!("calibration: {e}")))?;
        let per_block = rig.patterns_per_block();
        let textures = match inputs.opt("textures") {
            Some(t) if t.num_rows() > 0 => Some(textures_of(t, "textures")?),
            _ => None,
        };
        let mut cols = Cols::default();
        for (subject, images) in images_of(cap, "capture")? {
            for (i, im) in images.iter().enumerate() {
                if im.width != rig.camera.width || im.height != rig.camera.height {
                    return Err(OpError::new(format!(
                        "subject {subject} image {i} is {}x{} but the calibration's camera is {}x{}",
                        im.width, im.height, rig.camera.width, rig.camera.height
                    )));
                }
            }
            if images.len() % per_block != 0 {
                return Err(OpError::new(format!(
                    "subject {subject}: {} images is not a whole number of pattern blocks of {per_block}",
                    images.len()
                )));
            }
            let starts = window_starts(images.len(), per_block, mode);
            let decoded: Vec<_> = starts
                .par_iter()
                .map(|&s| {
                    let window: Vec<&[u16]> = images[s..s + per_block].iter().map(|im| im.data.as_slice()).collect();
                    dec.decode(&window, s)
                        .map_err(|e| OpError::new(format!("subject {subject} frame at image {s}: {e}")))
                })
                .collect::<Result<_, _>>()?;
            for (f, (d, &s)) in decoded.iter().zip(&starts).enumerate() {
                let pts = &d.points;
                let tex = textures.as_ref().and_then(|t| t.get(&subject)).and_then(|t| t.get(s / per_block));
                for k in 0..pts.u.len() {
                    cols.subject.push(subject.clone());
                    cols.frame.push(f as u32);
                    cols.u.push(pts.u[k]);
                    cols.v.push(pts.v[k]);
                    cols.x.push(pts.x[k]);
                    cols.y.push(pts.y[k]);
                    cols.z.push(pts.z[k]);
                    cols.q.push(pts.quality[k]);
                    cols.image.push((s + (per_block - 1) / 2) as u32);
                    if let Some(t) = tex {
                        let idx = 3 * (pts.v[k] as usize * t.width as usize + pts.u[k] as usize);
                        cols.rgb.push([t.data[idx], t.data[idx + 1], t.data[idx + 2]]);
                    }
                }
                cols.stats.push((
                    subject.clone(),
                    f as u32,
                    s as u32,
                    d.stats.valid_pixels,
                    d.stats.groups,
                    d.stats.groups_marker,
                    d.stats.groups_prior,
                    d.stats.groups_dropped,
                    pts.u.len(),
                ));
            }
        }
        Ok(cols.into_outputs(textures.is_some()))
    }
}

#[derive(Default)]
struct Cols {
    subject: Vec<String>,
    frame: Vec<u32>,
    u: Vec<u16>,
    v: Vec<u16>,
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    q: Vec<f32>,
    image: Vec<u32>,
    rgb: Vec<[u8; 3]>,
    #[allow(clippy::type_complexity)]
    stats: Vec<(String, u32, u32, usize, usize, usize, usize, usize, usize)>,
}

impl Cols {
    fn into_outputs(self, colour: bool) -> Outputs {
        use std::sync::Arc;
        let u16s = |v: Vec<u16>| -> arrow_array::ArrayRef { Arc::new(arrow_array::UInt16Array::from(v)) };
        let u8s = |k: usize| -> arrow_array::ArrayRef {
            Arc::new(arrow_array::UInt8Array::from_iter_values(self.rgb.iter().map(|c| c[k])))
        };
        let mut c = vec![
            ("subject", io::strings(&self.subject)),
            ("frame", io::u32s(self.frame.iter().copied())),
            ("u", u16s(self.u.clone())),
            ("v", u16s(self.v.clone())),
            ("x", io::f32s(self.x.iter().copied())),
            ("y", io::f32s(self.y.iter().copied())),
            ("z", io::f32s(self.z.iter().copied())),
            ("quality", io::f32s(self.q.iter().copied())),
            ("image", io::u32s(self.image.iter().copied())),
        ];
        if colour {
            c.push(("r", u8s(0)));
            c.push(("g", u8s(1)));
            c.push(("b", u8s(2)));
        }
        let s = &self.stats;
        let stats = io::table(vec![
            ("subject", io::strings(s.iter().map(|x| x.0.as_str()))),
            ("frame", io::u32s(s.iter().map(|x| x.1))),
            ("first_image", io::u32s(s.iter().map(|x| x.2))),
            ("valid_pixels", io::u32s(s.iter().map(|x| x.3 as u32))),
            ("groups", io::u32s(s.iter().map(|x| x.4 as u32))),
            ("groups_marker", io::u32s(s.iter().map(|x| x.5 as u32))),
            ("groups_prior", io::u32s(s.iter().map(|x| x.6 as u32))),
            ("groups_dropped", io::u32s(s.iter().map(|x| x.7 as u32))),
            ("points", io::u32s(s.iter().map(|x| x.8 as u32))),
        ]);
        Outputs::from([("points".into(), io::table(c)), ("stats".into(), stats)])
    }
}
