//! `track.coarse`: the coarse region model tracked through each subject's sequence.

use std::collections::BTreeMap;

use rayon::prelude::*;

use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Partition, PortDecl, RunCtx};

use super::kernel::fit::{ImageParams, ImageTerm};
use super::kernel::photometric::TextureFrame;
use super::kernel::rig::{CoarseRig, RigModel, PARAMS};
use super::kernel::sequence::{FrameResult, FrameStatus, TrackConfig, Tracker};
use crate::face::kernel::REGION_NAMES;
use crate::io;
use crate::register::kernel::distance::{ScanDistance, ScanDistanceParams};
use crate::register::kernel::rigid::Similarity;
use crate::register::op::{read_scans, read_transforms, subject_mesh, tracked_mesh_table};

/// See [`Op::doc`].
pub struct TrackCoarse;

/// Frames whose scans are prepared at once (in parallel) before they are tracked in order.
const CHUNK: usize = 8;

/// Reads the soft region weights of one level of a `regions` table, in vertex order.
pub fn read_region_weights(batch: &arrow_array::RecordBatch, port: &str, level: &str) -> Result<Vec<f64>, OpError> {
    let lv = io::str_column(batch, port, "level")?;
    let vert = io::u32_column(batch, port, "vertex")?;
    let w = io::read_list_f64(batch, port, "weights")?;
    let mut rows: BTreeMap<u32, &Vec<f64>> = BTreeMap::new();
    for i in 0..lv.len() {
        if lv[i] == level {
            rows.insert(vert[i], &w[i]);
        }
    }
    let nr = REGION_NAMES.len();
    let mut out = Vec::with_capacity(rows.len() * nr);
    for (k, (v, r)) in rows.iter().enumerate() {
        if *v as usize != k {
            return Err(OpError::new(format!("input `{port}`: level {level} misses vertex {k}")));
        }
        if r.len() != nr {
            return Err(OpError::new(format!(
                "input `{port}`: vertex {v} has {} region weights, faceflow has {nr} regions",
                r.len()
            )));
        }
        out.extend_from_slice(r);
    }
    if out.is_empty() {
        return Err(OpError::new(format!("input `{port}` has no `{level}` rows")));
    }
    Ok(out)
}

/// Every frame's decoded pixels with their intensity, for the image term (an error
/// naming the port, and `image_weight` as the way out, when the points carry no colour).
pub fn read_image_pixels(
    batch: &arrow_array::RecordBatch,
    port: &str,
    scans: &BTreeMap<String, Vec<crate::register::op::ScanFrame>>,
) -> Result<BTreeMap<(String, u32), Vec<super::kernel::photometric::TexturedPixel>>, OpError> {
    super::fine::read_texture_pixels(batch, port, scans, "track.coarse's image term", "image_weight = 0")
}

impl Op for TrackCoarse {
    fn name(&self) -> &'static str {
        "track.coarse"
    }
    fn doc(&self) -> &'static str {
        "Coarse tracking (paper §3): the coarse level of each subject's base mesh becomes a rig of 20 named parameters \
         an animator reads (jaw_open in degrees; lip corner pull, lip stretch, upper-lip raise, lower-lip depress, \
         pucker, cheek raise, inner and outer brow raise, brow lower, eye squint, nose wrinkle, lip corner back (the \
         dimpler) in mm of their main feature point), each a smooth field over the soft regions, plus the 6-DOF head \
         pose. Every frame is fitted by Levenberg-Marquardt on robust point-to-plane distances to the frame's scan, \
         starting from the last good frame with a temporal prior; a frame that cannot be fitted (too few inliers, \
         residual too large, a pose jump) is flagged `lost`, keeps the last good solution, and the next frame \
         re-acquires (pose first, then everything). With `capture` connected (for its calibration) and points that \
         carry r, g, b, the fit has the image term of the paper's coarse tracker [GVM03] as well: model-based optical \
         flow, every fit vertex keeps the texture intensity it had in the first frame, which the distance data cannot \
         see when the skin slides along itself (v5; docs/tracking.md). The parameters are the tracker's own, not the \
         synthetic data's ICT shapes."
    }
    fn version(&self) -> u32 {
        5
    }
    fn params(&self) -> Vec<ParamDecl> {
        let d = TrackConfig::default();
        let di = ImageParams::default();
        vec![
            ParamDecl::new(
                "temporal_weight",
                ParamTy::Float { min: Some(0.0), max: None },
                d.fit.temporal_weight,
                "weight of the prior toward the previous frame's parameters (per mm^2 of feature motion, relative to the mean squared residual)",
            ),
            ParamDecl::new(
                "max_iterations",
                ParamTy::Int { min: Some(1), max: Some(1000) },
                d.fit.max_iterations as i64,
                "Levenberg-Marquardt iterations per frame",
            ),
            ParamDecl::new(
                "min_inlier_fraction",
                ParamTy::Float { min: Some(0.0), max: Some(1.0) },
                d.min_inlier_fraction,
                "a frame with fewer matched vertices than this fraction is lost",
            ),
            ParamDecl::new(
                "max_rms_mm",
                ParamTy::Float { min: Some(0.01), max: None },
                d.max_rms,
                "a frame whose inlier RMS point-to-plane residual exceeds this is lost (mm)",
            ),
            ParamDecl::new(
                "max_distance_mm",
                ParamTy::Float { min: Some(0.1), max: None },
                d.fit.max_distance,
                "matches farther than this from the scan are rejected (mm)",
            ),
            ParamDecl::new(
                "image_weight",
                ParamTy::Float { min: Some(0.0), max: None },
                di.weight,
                "with `capture` connected: weight of the image term (model-based optical flow) against the \
                 point-to-plane term, both averaged over the fit vertices; 0 turns it off",
            ),
            ParamDecl::new(
                "image_sigma",
                ParamTy::Float { min: Some(1e-6), max: None },
                di.sigma,
                "intensity (0..1) per unit of the image term's residual (Huber threshold 2, residuals beyond 10 \
                 left out of a step)",
            ),
            ParamDecl::new(
                "image_depth_mm",
                ParamTy::Float { min: Some(1e-3), max: None },
                di.depth_tolerance,
                "a vertex takes part in the image term only where the decoded depth at its pixel is within this of its \
                 own (mm): off the surface, a vertex's projection moves over the skin as the head turns",
            ),
            ParamDecl::new(
                "image_blur_px",
                ParamTy::Float { min: Some(0.0), max: None },
                2.0,
                "Gaussian smoothing of the texture (pixels) before it is differentiated",
            ),
            ParamDecl::new(
                "image_outlier",
                ParamTy::Float { min: Some(0.0), max: None },
                0.05,
                "impulse threshold of the texture (intensity 0..1; as track.fine's texture_outlier): a decoded pixel \
                 further than this from all but at most one of its decoded 8-neighbours gives no intensity",
            ),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new(
                "base",
                "mesh",
                "each subject's fine base mesh (fit.initial `mesh`); its first coarse-count nodes are the coarse level",
            ),
            PortDecl::new(
                "transform",
                "transform",
                "each subject's model -> camera transform (fit.initial `transform`): the initial head pose",
            ),
            PortDecl::new("points", "points", "decoded points per frame"),
            PortDecl::new("faces", "faces", "coarse triangles (face.model `coarse_faces`)").whole(),
            PortDecl::new("regions", "regions", "region weights (face.model `regions`)").whole(),
            PortDecl::new("features", "feature_points", "feature points (face.model `features`)").whole(),
            PortDecl::optional(
                "capture",
                "capture",
                "the capture, for its camera calibration: with it, and `points` carrying r, g, b (fringe.decode with \
                 `textures`), the fit has the image term (`image_*`)",
            ),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new(
                "mesh",
                "mesh",
                "the coarse mesh per frame (camera frame, mm; column `image` when the points carry it)",
            ),
            PortDecl::new("params", "rig_params", "per frame: status, the 20 parameters, head pose and fit quality"),
        ]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let base = io::read_mesh(inputs.get("base")?, "base")?;
        let transforms = read_transforms(inputs.get("transform")?, "transform")?;
        let scans = read_scans(inputs.get("points")?, "points")?;
        let weights = read_region_weights(inputs.get("regions")?, "regions", "coarse")?;
        let nc = weights.len() / REGION_NAMES.len();
        let faces = io::read_faces(inputs.get("faces")?, "faces", Some(nc))?;
        io::check_manifold(&faces, "faces")?;
        let feat = inputs.get("features")?;
        let features: Vec<(String, u32)> = io::str_column(feat, "features", "name")?
            .into_iter()
            .zip(io::u32_column(feat, "features", "vertex")?)
            .collect();
        let mut cfg = TrackConfig::default();
        cfg.fit.temporal_weight = ctx.params.f64("temporal_weight")?;
        cfg.fit.max_iterations = ctx.params.usize("max_iterations")?;
        cfg.fit.max_distance = ctx.params.f64("max_distance_mm")?;
        cfg.min_inlier_fraction = ctx.params.f64("min_inlier_fraction")?;
        cfg.max_rms = ctx.params.f64("max_rms_mm")?;
        let image_params = ImageParams {
            weight: ctx.params.f64("image_weight")?,
            sigma: ctx.params.f64("image_sigma")?,
            depth_tolerance: ctx.params.f64("image_depth_mm")?,
            ..ImageParams::default()
        };
        image_params.validate().map_err(|e| OpError::new(e.to_string()))?;
        let blur = ctx.params.f64("image_blur_px")?;
        let outlier = ctx.params.f64("image_outlier")?;
        let texture = match inputs.opt("capture") {
            Some(cap) if image_params.weight > 0.0 => {
                let rig = crate::capture::op::rig_of(cap, "capture")?;
                let pixels = read_image_pixels(inputs.get("points")?, "points", &scans)?;
                Some((rig.camera, pixels))
            }
            _ => None,
        };
        let texture_frame = |s: &str, frame: u32| -> Result<TextureFrame, String> {
            let (cam, pixels) = texture.as_ref().expect("texture frames are built only with the texture");
            super::fine::texture_frame(cam, pixels, s, frame, blur, outlier)
        };
        let region_names: Vec<String> = REGION_NAMES.iter().map(|s| s.to_string()).collect();
        let mut rows: Vec<(String, u32, Option<u32>, FrameResult)> = Vec::new();
        for (s, frames) in &scans {
            let b = subject_mesh(&base, s, "base")?;
            if b.len() < nc {
                return Err(OpError::new(format!(
                    "input `base`: subject {s} has {} vertices, fewer than the coarse level's {nc}",
                    b.len()
                )));
            }
            let t = transforms
                .get(s)
                .ok_or_else(|| OpError::new(format!("input `transform` has no row for subject {s}")))?;
            // The rig works in the model's orientation at the subject's size: undo the
            // rotation and translation, keep the scale in the geometry.
            let rt = t.rotation.transpose();
            let base_model: Vec<[f64; 3]> = b[..nc]
                .iter()
                .map(|p| {
                    let q = rt * (nalgebra::Vector3::new(p[0], p[1], p[2]) - t.translation);
                    [q[0], q[1], q[2]]
                })
                .collect();
            let pose = Similarity { rotation: t.rotation, scale: 1.0, translation: t.translation };
            let rig = CoarseRig::new(&RigModel {
                positions: &base_model,
                triangles: &faces,
                region_names: &region_names,
                region_weights: &weights,
                feature_points: &features,
            })
            .map_err(|e| OpError::new(format!("subject {s}: coarse rig: {e}")))?;
            // The image term's reference intensities: the first frame's texture where
            // the base mesh's coarse vertices fall.
            let refs: Option<Vec<Option<f64>>> = match (&texture, frames.first()) {
                (Some((cam, _)), Some(f0)) => {
                    let tf = texture_frame(s, f0.frame).map_err(OpError::new)?;
                    let vis = image_params.visibility();
                    let normals: Vec<[f64; 3]> = rig
                        .base_normals()
                        .iter()
                        .map(|n| {
                            let m = t.rotation * n;
                            [m.x, m.y, m.z]
                        })
                        .collect();
                    let r = super::kernel::photometric::reference(cam, &tf, &b[..nc], &normals, &vis);
                    if r.iter().all(|x| x.is_none()) {
                        return Err(OpError::new(format!(
                            "image term: no coarse vertex of subject {s}'s base mesh is visible in frame {}'s \
                             texture (is `capture` the capture these points were decoded from?)",
                            f0.frame
                        )));
                    }
                    Some(r)
                }
                _ => None,
            };
            let zero = vec![0.0; PARAMS.len()];
            let mut tracker =
                Tracker::new(&rig, &zero, &pose, &cfg).map_err(|e| OpError::new(format!("subject {s}: {e}")))?;
            let dparams = ScanDistanceParams::default();
            for (ci, chunk) in frames.chunks(CHUNK).enumerate() {
                let built: Vec<Result<(ScanDistance, Option<TextureFrame>), String>> = chunk
                    .par_iter()
                    .map(|f| {
                        let pts: Vec<[f64; 3]> = f.points.iter().map(|p| p.xyz).collect();
                        let sd = ScanDistance::build(&pts, &dparams).map_err(|e| e.to_string())?;
                        let tf = match refs {
                            Some(_) => Some(texture_frame(s, f.frame)?),
                            None => None,
                        };
                        Ok((sd, tf))
                    })
                    .collect();
                for (f, scan) in chunk.iter().zip(built) {
                    let r = match scan {
                        Ok((sd, tf)) => {
                            let term = match (&texture, &refs, &tf) {
                                (Some((cam, _)), Some(r), Some(tf)) => {
                                    Some(ImageTerm { camera: cam, frame: tf, refs: r, params: &image_params })
                                }
                                _ => None,
                            };
                            tracker.track_frame_with_image(&sd, term.as_ref())
                        }
                        Err(e) => tracker.lost_frame(&format!("scan unusable: {e}")),
                    };
                    rows.push((s.clone(), f.frame, f.image, r));
                }
                ctx.progress(((ci + 1) * CHUNK).min(frames.len()) as f64 / frames.len() as f64);
            }
        }
        let mf: Vec<io::MeshFrame<'_>> =
            rows.iter().map(|r| io::MeshFrame { subject: &r.0, frame: r.1, vertices: &r.3.vertices }).collect();
        let images: Vec<Option<u32>> = rows.iter().map(|r| r.2).collect();
        let mesh = tracked_mesh_table(&mf, &images);
        let mut cols: Vec<(String, arrow_array::ArrayRef)> = vec![
            ("subject".into(), io::strings(rows.iter().map(|r| r.0.as_str()))),
            ("frame".into(), io::u32s(rows.iter().map(|r| r.1))),
            (
                "status".into(),
                io::strings(rows.iter().map(|r| match &r.3.quality.status {
                    FrameStatus::Ok => "ok".to_string(),
                    FrameStatus::Lost(why) => format!("lost: {why:?}"),
                })),
            ),
        ];
        for (k, p) in PARAMS.iter().enumerate() {
            cols.push((p.name.to_string(), io::f64s(rows.iter().map(|r| r.3.params[k]))));
        }
        let pose_cols: Vec<[f64; 6]> = rows
            .iter()
            .map(|r| {
                let rv = nalgebra::Rotation3::from_matrix_unchecked(r.3.pose.rotation).scaled_axis();
                let t = r.3.pose.translation;
                [rv[0], rv[1], rv[2], t[0], t[1], t[2]]
            })
            .collect();
        for (k, n) in ["pose_rx", "pose_ry", "pose_rz", "pose_tx", "pose_ty", "pose_tz"].iter().enumerate() {
            cols.push((n.to_string(), io::f64s(pose_cols.iter().map(|p| p[k]))));
        }
        cols.push(("inlier_fraction".into(), io::f64s(rows.iter().map(|r| r.3.quality.inlier_fraction))));
        cols.push(("rms_mm".into(), io::f64s(rows.iter().map(|r| r.3.quality.rms))));
        cols.push(("coverage".into(), io::f64s(rows.iter().map(|r| r.3.quality.coverage))));
        cols.push(("iterations".into(), io::u32s(rows.iter().map(|r| r.3.quality.iterations as u32))));
        let params = io::table(cols.iter().map(|(n, a)| (n.as_str(), std::sync::Arc::clone(a))).collect());
        Ok(Outputs::from([("mesh".into(), mesh), ("params".into(), params)]))
    }
}
