//! `eval.tracking`: tracked meshes against the ground-truth meshes of the same instants.

use std::collections::BTreeMap;

use rayon::prelude::*;

use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Partition, PortDecl, RunCtx};

use super::kernel::{anchor, frame_errors_with, restrict_to_observed, AnchorParams, FrameErrors};
use crate::io;
use crate::register::op::read_scans;

/// See [`Op::doc`].
pub struct EvalTracking;

/// (subject, frame) -> camera image.
type ImageMap = BTreeMap<(String, u32), u32>;

/// One subject's tracked frames: frame number and vertices.
type Frames<'a> = Vec<(u32, &'a Vec<[f64; 3]>)>;

/// The camera image of each (subject, frame) of a mesh table with an `image` column.
fn images_of(batch: &arrow_array::RecordBatch, port: &str) -> Result<Option<ImageMap>, OpError> {
    if batch.schema().index_of("image").is_err() {
        return Ok(None);
    }
    let s = io::str_column(batch, port, "subject")?;
    let f = io::u32_column(batch, port, "frame")?;
    let im = io::u32_column(batch, port, "image")?;
    let mut out = BTreeMap::new();
    for i in 0..s.len() {
        out.entry((s[i].clone(), f[i])).or_insert(im[i]);
    }
    Ok(Some(out))
}

impl Op for EvalTracking {
    fn name(&self) -> &'static str {
        "eval.tracking"
    }
    fn doc(&self) -> &'static str {
        "Tracked meshes against the truth (issue 6): every tracked vertex of the first frame is anchored to its closest \
         point on the truth mesh of that instant (a truth triangle and barycentric coordinates); at each frame the drift \
         is the distance from the tracked vertex to its anchor on the deformed truth, and the surface distance the \
         distance to the closest truth point. The drift change (columns drift_change_*) removes the registration \
         error the tracking started from: the first frame's offset of each vertex from its anchor, written in the anchor \
         triangle's frame, is carried by that frame and added to the anchor, so only what changed since the first frame \
         counts (0 at the first frame). Only vertices anchored on a camera-facing triangle of the face region \
         count. The truth instant of a tracked frame is its `image` column (the instant of \
         its depth: fringe.decode's `image`, which fit.initial and track.* carry) when present, else the same frame number of the truth."
    }
    fn version(&self) -> u32 {
        2
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::new(
                "face_vertices",
                ParamTy::Int { min: Some(1), max: None },
                6706,
                "truth vertices 0..n are the face region (ICT light: 6,706; the rest is ears, neck, scalp)",
            ),
            ParamDecl::new(
                "observed_mm",
                ParamTy::Float { min: Some(0.0), max: None },
                1.0,
                "with `points` connected: only vertices whose anchor lies within this distance of a decoded point of the first frame count (the surface the capture saw)",
            ),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("mesh", "mesh", "tracked meshes (fit.initial, track.coarse or track.fine)"),
            PortDecl::new("truth", "mesh", "ground-truth meshes (synth.capture's per camera image, or synth.truth's per frame)"),
            PortDecl::new("faces", "faces", "truth triangles").whole(),
            PortDecl::optional(
                "points",
                "points",
                "decoded points: restricts the evaluation to the measured surface (column `unobserved` counts the rest)",
            ),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("errors", "tracking_errors", "one row per tracked frame")]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let tracked = io::read_mesh(inputs.get("mesh")?, "mesh")?;
        let images = images_of(inputs.get("mesh")?, "mesh")?;
        let truth = io::read_mesh(inputs.get("truth")?, "truth")?;
        let nv = truth.values().next().map(|v| v.len());
        let faces = io::read_faces(inputs.get("faces")?, "faces", nv)?;
        let params = AnchorParams { face_vertices: ctx.params.usize("face_vertices")?, camera: [0.0; 3] };
        let mut subjects: BTreeMap<&str, Frames<'_>> = BTreeMap::new();
        for ((s, f), v) in &tracked {
            subjects.entry(s.as_str()).or_default().push((*f, v));
        }
        // Only each subject's first tracked frame of the points is used: take those rows
        // before converting (a 150-frame capture holds ~12M points per subject).
        let scans = match inputs.opt("points") {
            Some(p) => {
                let firsts: std::collections::BTreeSet<u32> = subjects.values().map(|fr| fr[0].0).collect();
                let frame = io::u32_column(p, "points", "frame")?;
                let mask: arrow_array::BooleanArray = frame.iter().map(|f| Some(firsts.contains(f))).collect();
                let part = arrow_select::filter::filter_record_batch(p, &mask)
                    .map_err(|e| OpError::new(format!("input `points`: {e}")))?;
                Some(read_scans(&part, "points")?)
            }
            None => None,
        };
        let observed_mm = ctx.params.f64("observed_mm")?;
        let mut rows: Vec<(String, u32, FrameErrors, u32)> = Vec::new();
        for (s, frames) in subjects {
            let truth_of = |f: u32| -> Result<&Vec<[f64; 3]>, OpError> {
                let key = match &images {
                    Some(m) => m[&(s.to_string(), f)],
                    None => f,
                };
                truth.get(&(s.to_string(), key)).ok_or_else(|| {
                    OpError::new(format!(
                        "input `truth` has no mesh for subject {s} at {} {key} (tracked frame {f})",
                        if images.is_some() { "image" } else { "frame" }
                    ))
                })
            };
            let (f0, v0) = frames[0];
            let mut anchors = anchor(v0, truth_of(f0)?, &faces, &params)
                .map_err(|e| OpError::new(format!("subject {s} frame {f0}: {e}")))?;
            let mut unobserved = 0u32;
            if let Some(scans) = &scans {
                let scan = scans
                    .get(s)
                    .and_then(|fr| fr.iter().find(|x| x.frame == f0))
                    .ok_or_else(|| OpError::new(format!("input `points` has no points for subject {s} frame {f0}")))?;
                let pts: Vec<[f64; 3]> = scan.points.iter().map(|p| p.xyz).collect();
                unobserved = restrict_to_observed(&mut anchors, truth_of(f0)?, &faces, &pts, observed_mm)
                    .map_err(|e| OpError::new(format!("subject {s} frame {f0}: {e}")))?
                    as u32;
            }
            let truths: Vec<&Vec<[f64; 3]>> = frames.iter().map(|(f, _)| truth_of(*f)).collect::<Result<_, _>>()?;
            // One hierarchy over the first truth frame, refitted per frame.
            let template = crate::evaldepth::kernel::MeshBvh::new(truths[0], &faces)
                .map_err(|e| OpError::new(format!("subject {s} frame {f0}: {e}")))?;
            let errs: Vec<Result<FrameErrors, String>> = frames
                .par_iter()
                .zip(&truths)
                .map(|((f, v), t)| {
                    frame_errors_with(v, t, &faces, &anchors, Some(&template))
                        .map_err(|e| format!("subject {s} frame {f}: {e}"))
                })
                .collect();
            for ((f, _), e) in frames.iter().zip(errs) {
                rows.push((s.to_string(), *f, e.map_err(OpError::new)?, unobserved));
            }
        }
        let col = |g: &dyn Fn(&FrameErrors) -> f64| io::f64s(rows.iter().map(|r| g(&r.2)));
        Ok(Outputs::from([(
            "errors".into(),
            io::table(vec![
                ("subject", io::strings(rows.iter().map(|r| r.0.as_str()))),
                ("frame", io::u32s(rows.iter().map(|r| r.1))),
                ("vertices", io::u32s(rows.iter().map(|r| r.2.vertices as u32))),
                ("drift_mean_mm", col(&|r| r.drift_mean)),
                ("drift_p95_mm", col(&|r| r.drift_p95)),
                ("drift_max_mm", col(&|r| r.drift_max)),
                ("surface_mean_mm", col(&|r| r.surface_mean)),
                ("surface_p95_mm", col(&|r| r.surface_p95)),
                ("surface_p99_mm", col(&|r| r.surface_p99)),
                ("unobserved", io::u32s(rows.iter().map(|r| r.3))),
                ("drift_change_mean_mm", col(&|r| r.change_mean)),
                ("drift_change_p95_mm", col(&|r| r.change_p95)),
                ("drift_change_max_mm", col(&|r| r.change_max)),
            ]),
        )]))
    }
}
