//! `eval.depth`: decoded points against the truth surface of the same instant.

use std::collections::BTreeMap;

use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Partition, PortDecl, RunCtx};

use super::kernel::{point_distances_within, summarize, EvalError, EvalParams, MeshBvh, Visibility};
use crate::capture::op::rig_of;
use crate::io;
use crate::render::kernel::{MeshScene, Renderer};

/// See [`Op::doc`].
pub struct EvalDepth;

impl Op for EvalDepth {
    fn name(&self) -> &'static str {
        "eval.depth"
    }
    fn doc(&self) -> &'static str {
        "Error of decoded points against the ground-truth surface: for every 3-D frame, the exact distance of each point \
         to the truth mesh at the frame's middle camera image (column `image` of the points), then RMS, mean, median, \
         99th percentile, max and the count over `outlier_mm`; completeness = decoded face pixels / face pixels that \
         both camera and projector see (traced from the truth mesh restricted to the face vertices)."
    }
    fn version(&self) -> u32 {
        2
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::new("outlier_mm", ParamTy::Float { min: Some(0.0), max: None }, 1.0, "distance above which a point counts as an outlier (issue 4: 1 mm)"),
            ParamDecl::new(
                "face_vertices",
                ParamTy::Int { min: Some(1), max: None },
                6706,
                "truth vertices 0..n are the face proper (ICT light: 6,706; the rest is ears, neck, scalp); only points on face pixels (both camera and projector see a face triangle there) are evaluated, against the whole truth surface",
            ),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("points", "points", "decoded points with their `image` column"),
            PortDecl::new("truth", "mesh", "ground-truth mesh per camera image (synth.capture's `mesh`)"),
            PortDecl::new("faces", "faces", "truth triangles"),
            PortDecl::new("capture", "capture", "the capture (its calibration traces the visibility)"),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("errors", "depth_errors", "one row per 3-D frame")]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let pts = inputs.get("points")?;
        let rig = rig_of(inputs.get("capture")?, "capture")?;
        let truth = io::read_mesh(inputs.get("truth")?, "truth")?;
        let all_faces = io::read_faces(inputs.get("faces")?, "faces", truth.values().next().map(|v| v.len()))?;
        let nface = ctx.params.usize("face_vertices")?;
        let faces: Vec<[u32; 3]> =
            all_faces.iter().copied().filter(|t| t.iter().all(|&v| (v as usize) < nface)).collect();
        if faces.is_empty() {
            return Err(OpError::new(format!("parameter `face_vertices` = {nface} leaves no truth triangle")));
        }
        let subj = io::str_column(pts, "points", "subject")?;
        let frame = io::u32_column(pts, "points", "frame")?;
        let image = io::u32_column(pts, "points", "image")
            .map_err(|e| OpError::new(format!("{e} (points from fringe.decode carry it)")))?;
        let u = io::f64_column(pts, "points", "u")?;
        let v = io::f64_column(pts, "points", "v")?;
        let x = io::f64_column(pts, "points", "x")?;
        let y = io::f64_column(pts, "points", "y")?;
        let z = io::f64_column(pts, "points", "z")?;
        let mut groups: BTreeMap<(String, u32), (u32, Vec<usize>)> = BTreeMap::new();
        for i in 0..subj.len() {
            groups.entry((subj[i].clone(), frame[i])).or_insert((image[i], Vec::new())).1.push(i);
        }
        let renderer = Renderer::new(&rig).map_err(|e| OpError::new(format!("calibration: {e}")))?;
        let params = EvalParams { outlier_mm: ctx.params.f64("outlier_mm")? };
        let mut rows = Vec::new();
        let mut template: Option<(String, MeshBvh)> = None;
        for ((s, f), (img, idx)) in &groups {
            let mesh = truth.get(&(s.clone(), *img)).ok_or_else(|| {
                OpError::new(format!("input `truth` has no mesh for subject {s} image {img} (frame {f} of the points)"))
            })?;
            let albedo = vec![0.5f32; mesh.len()];
            let gb = renderer
                .trace_mesh(&MeshScene { vertices: mesh, faces: &faces, albedo: &albedo, rgb: None })
                .map_err(|e| OpError::new(format!("subject {s} image {img}: {e}")))?;
            // Face pixels both camera and projector see; only points there are evaluated,
            // against the whole truth surface (so a point near the face border is not
            // pulled towards a missing neighbour).
            let mask = gb.measurable();
            let w = rig.camera.width as usize;
            let keep: Vec<usize> = idx.iter().copied().filter(|&i| mask[v[i] as usize * w + u[i] as usize]).collect();
            let p3: Vec<[f64; 3]> = keep.iter().map(|&i| [x[i], y[i], z[i]]).collect();
            let px: Vec<[u16; 2]> = keep.iter().map(|&i| [u[i] as u16, v[i] as u16]).collect();
            let vis = Visibility { width: w, height: rig.camera.height as usize, mask: &mask };
            // The truth surface point each pixel's ray hits bounds that pixel's point's
            // distance; the hierarchy is built once per subject and refitted per frame.
            let bounds: Vec<f64> = keep
                .iter()
                .zip(&p3)
                .map(|(&i, p)| {
                    let q = gb.point[v[i] as usize * w + u[i] as usize];
                    (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>().sqrt()
                })
                .collect();
            let frame_err = |e: EvalError| OpError::new(format!("subject {s} frame {f}: {e}"));
            if template.as_ref().is_none_or(|(ts, _)| ts != s) {
                template = Some((s.clone(), MeshBvh::new(mesh, &all_faces).map_err(frame_err)?));
            }
            let bvh = template.as_ref().expect("set above").1.refit(mesh, &all_faces).map_err(frame_err)?;
            let d = point_distances_within(&bvh, &p3, &bounds);
            let r = summarize(&d, &px, Some(vis), &params).map_err(frame_err)?;
            rows.push((s.clone(), *f, r));
        }
        let col = |g: &dyn Fn(&super::kernel::DepthReport) -> f64| io::f64s(rows.iter().map(|r| g(&r.2)));
        Ok(Outputs::from([(
            "errors".into(),
            io::table(vec![
                ("subject", io::strings(rows.iter().map(|r| r.0.as_str()))),
                ("frame", io::u32s(rows.iter().map(|r| r.1))),
                ("points", io::u32s(rows.iter().map(|r| r.2.count as u32))),
                ("rms_mm", col(&|r| r.rms)),
                ("mean_mm", col(&|r| r.mean)),
                ("median_mm", col(&|r| r.median)),
                ("p99_mm", col(&|r| r.p99)),
                ("max_mm", col(&|r| r.max)),
                ("over_outlier", io::u32s(rows.iter().map(|r| r.2.over_threshold as u32))),
                ("completeness", col(&|r| r.completeness.unwrap_or(0.0))),
            ]),
        )]))
    }
}
