//! `track.fine`: per frame, the coarse tracking result carried onto the fine level
//! initialises the FFD fit of the fine mesh to that frame's scan.

use std::collections::BTreeMap;

use nalgebra::Matrix3;
use rayon::prelude::*;

use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Params, Partition, PortDecl, RunCtx};

use crate::io;
use crate::register::kernel::distance::{ScanDistance, ScanMatch};
use crate::register::kernel::fit::vertex_normals;
use crate::register::kernel::fit::{fit_with_scan, FitParams};
use crate::register::kernel::rigid::{procrustes, ScaleMode};
use crate::register::op::{ffd_param_decls, ffd_params, read_scans, subject_mesh, tracked_mesh_table, ScanFrame};
use crate::rig::Camera;
use crate::track::kernel::photometric::{self, PhotometricParams, TextureFrame, TexturedPixel};
use crate::track::kernel::slide::slide_gates;
use crate::track::kernel::smooth::smooth_corrections;
use crate::track::kernel::surface::{
    carry_corrections, first_frame_corrections, first_frame_widening, foot_on_scan, normal_angles,
    project_onto_scan_gated, remaining_widening, NormalGate,
};

/// Reads a `stencils` table: one (parent, weight) list per fine vertex, in vertex order.
pub fn read_stencils(batch: &arrow_array::RecordBatch, port: &str) -> Result<Vec<Vec<(u32, f64)>>, OpError> {
    let vert = io::u32_column(batch, port, "vertex")?;
    let parents = io::read_list_u32(batch, port, "parents")?;
    let weights = io::read_list_f64(batch, port, "weights")?;
    let mut rows = vec![Vec::new(); vert.len()];
    for (i, &v) in vert.iter().enumerate() {
        let v = v as usize;
        if v >= rows.len() || !rows[v].is_empty() {
            return Err(OpError::new(format!("input `{port}`: vertex {v} out of order or twice")));
        }
        if parents[i].len() != weights[i].len() || parents[i].is_empty() {
            return Err(OpError::new(format!("input `{port}`: vertex {v} has unequal or empty parents and weights")));
        }
        rows[v] = parents[i].iter().copied().zip(weights[i].iter().copied()).collect();
    }
    Ok(rows)
}

/// `fine + S (coarse - coarse_ref)`: a coarse-level motion carried onto a fine mesh.
pub fn carry(
    fine: &[[f64; 3]],
    stencils: &[Vec<(u32, f64)>],
    coarse: &[[f64; 3]],
    coarse_ref: &[[f64; 3]],
) -> Vec<[f64; 3]> {
    fine.iter()
        .zip(stencils)
        .map(|(p, st)| {
            let mut q = *p;
            for &(c, w) in st {
                for k in 0..3 {
                    q[k] += w * (coarse[c as usize][k] - coarse_ref[c as usize][k]);
                }
            }
            q
        })
        .collect()
}

/// See [`Op::doc`].
pub struct TrackFine;

fn fine_params(p: &Params) -> Result<FitParams, OpError> {
    let mut f = ffd_params(p, FitParams::tracking())?;
    f.temporal_weight = p.f64("prior_weight")?;
    Ok(f)
}

impl Op for TrackFine {
    fn name(&self) -> &'static str {
        "track.fine"
    }
    fn doc(&self) -> &'static str {
        "Fine tracking (paper §3): for every frame, the coarse tracker's motion of the coarse nodes is carried onto the \
         subject's fine base mesh through the subdivision stencils (fine = base + S (coarse_t - coarse_base)), and that \
         mesh starts the cubic B-spline FFD fit to the frame's scan (SSD of the distance embeddings over the surface and \
         its narrow-band clones, bending energy, robust loss, and a penalty on sliding along the scan that holds \
         the surface where the scan's distances did not change since the first frame: `slide_*`). With \
         `init = \"previous\"` the fit starts from the \
         previous frame's fine result plus the coarse motion since then (temporal coherence; frames then run in \
         sequence). With `capture` connected (for its calibration) and points that carry r, g, b, a texture term \
         (model-based optical flow, after the image term of the paper's coarse tracker [GVM03]; docs/tracking.md) \
         corrects the start before the fit and the fit's result after it, so that every visible vertex keeps the \
         texture intensity it had in the first frame: the distance data cannot see the skin sliding along itself. \
         Last, every vertex the scan measured moves along the normal of its nearest decoded point's local plane onto \
         it (`surface_max_mm`, widened per vertex by how far the base mesh was off the first frame's scan: \
         `surface_first_mm`, a correction the first frame needed carried into every frame by the head's \
         rotation: `surface_first_mode`), where the vertex's own normal agrees with that plane's to within \
         `surface_max_angle_deg` more than it did in the first frame: the shape detail the FFD's cells are too coarse \
         for, without moving the vertex along the skin. Once every frame is fitted, each frame's non-rigid correction (fitted minus carried coarse, its rigid part \
         kept per frame) is averaged with its neighbours' over time, per vertex and only among frames where \
         neither the coarse tracker nor the fit moved the vertex (a bilateral filter in time: `smooth_*`), which \
         takes out the per-frame noise of the fit and the texture term without smoothing the coarse motion. \
         A frame whose fit keeps too few inliers is flagged in `quality` and keeps its starting mesh."
    }
    fn version(&self) -> u32 {
        13
    }
    fn params(&self) -> Vec<ParamDecl> {
        let mut p = vec![
            ParamDecl::new(
                "init",
                ParamTy::Choice(vec!["coarse", "previous"]),
                "coarse",
                "start of each frame's fit: the base mesh moved by the coarse result (frames independent, run in parallel), or the previous frame's fine result moved by the coarse motion since then",
            ),
            ParamDecl::new(
                "prior_weight",
                ParamTy::Float { min: Some(0.0), max: None },
                0.1,
                "weight (1/mm^2) of the prior that keeps the FFD near its start, w |d|^2 / n over the active control displacements: the distance data see motion along the normals only, so without it the fit may slide the surface along itself. With the texture term (v5), paper.toml, 3 x 150 frames, mean drift / worst frame / max: 0.1 gives 0.270 / 0.75 / 7.5 mm, 0.3 gives 0.270 / 0.84 / 8.2 mm; track.toml, mean drift s1 / s2 / s3: 0.03 gives 0.348 / 0.507 / 0.305 mm, 0.1 gives 0.332 / 0.544 / 0.281, 0.3 gives 0.347 / 0.612 / 0.277, 1.0 gives 0.381 / 0.732 / 0.279, 0 diverges (1.0-1.1 mm): larger weights keep the rest frames steadier (paper.toml's last 50 frames 0.177-0.252 mm at 0.3, 0.185-0.264 at 0.1) but hold the apex back. Without the texture term (v4) 0.3 was best (0.424 / 2.14 mm on paper.toml against 0.451 / 1.96 at 0.1)",
            ),
            ParamDecl::new(
                "slide_weight",
                ParamTy::Float { min: Some(0.0), max: None },
                10.0,
                "weight (1/mm^2) of the FFD fit's penalty on sliding the surface along the scan (fit.initial's tangential_weight), scaled per vertex by the gate below: held where the vertex's neighbourhood fits this frame's scan as the base mesh fitted the first frame's, free where the distances changed (v6; docs/tracking.md). paper.toml, 3 x 150 frames, fine drift / drift change (last 50 frames, rest) / worst frame / max: 0 (v5) gives 0.191 / 0.130 (0.066-0.091) / 0.68 / 6.8 mm, 10 gives 0.178 / 0.102 (0.039-0.050) / 0.68 / 6.9; tests/graphs/track.toml (8 frames of a fast smile), worst frame / mean 0.389 / 0.282 -> 0.384 / 0.281 mm. With the gentler gate s^2 / (s^2 + R^2), whose tail leaves some hold where the distances changed, the apex was held back (0.184 / 0.72 / 7.2 mm); the same penalty without a gate (0.3-3, tried before) more so. 0 turns it off",
            ),
            ParamDecl::new(
                "slide_gate_mm",
                ParamTy::Float { min: Some(1e-6), max: None },
                0.05,
                "the gate's scale: a vertex's factor on slide_weight is exp(-R^2 / s^2), R the RMS over its neighbourhood of how much the signed distance to the scan changed from the base mesh on the first frame to this frame's start",
            ),
            ParamDecl::new(
                "slide_radius_mm",
                ParamTy::Float { min: Some(1e-3), max: None },
                10.0,
                "radius (mm) of that neighbourhood",
            ),
            ParamDecl::new(
                "smooth_frames",
                ParamTy::Float { min: Some(0.0), max: Some(100.0) },
                3.0,
                "sigma (frames) of a Gaussian over neighbouring frames of each frame's correction, the fitted mesh minus the coarse result carried onto the fine level: its rigid part is kept per frame, the rest averaged, each neighbour's rotated first by the rigid motion between the two frames' starts; the coarse motion itself is not smoothed (v7; docs/tracking.md). paper.toml, 3 x 150 frames, fine drift / drift change (last 50 frames, rest) / worst frame: 0 (v6) gives 0.178 / 0.102 (0.039-0.050) / 0.68 mm, 3 with the two factors below 0.171 / 0.089 (0.026-0.033) / 0.67; time alone (no factors) at 2 frames 0.179 / 0.101 / 0.77: s2's smile starts within 3 frames of the first, whose correction then took some of it. 0 turns it off",
            ),
            ParamDecl::new(
                "smooth_shape_mm",
                ParamTy::Float { min: Some(0.0), max: None },
                0.05,
                "scale (mm) of the smoothing's second factor exp(-D^2 / (2 s^2)) on a neighbour's weight, per vertex, D the distance the vertex's coarse result moved between the two frames once the head's motion is taken out: where the expression changes, the neighbour counts less (a bilateral filter in time). paper.toml with smooth_frames 3 and no third factor: 0.03 and 0.05 give 0.170 mm fine drift. 0 turns the factor off",
            ),
            ParamDecl::new(
                "smooth_fit_mm",
                ParamTy::Float { min: Some(0.0), max: None },
                0.4,
                "scale (mm) of the smoothing's third factor, the same with D the distance between the vertex's two fitted positions (head motion taken out): where the fit moved the skin and the coarse tracker did not (an expression it missed), the neighbour counts less. tests/graphs/track.toml (a smile in 8 frames, the rig lagging it everywhere), worst frame / mean drift: 0.384 / 0.281 mm unsmoothed (v6), 0.395 / 0.284 without this factor, 0.389 / 0.282 at 0.4, 0.386 / 0.281 at 0.2; paper.toml 0.170 / 0.171 / 0.172 mm fine drift. 0 turns the factor off",
            ),
            ParamDecl::new(
                "refine",
                ParamTy::Bool,
                true,
                "false skips the FFD fit and outputs the coarse result carried onto the fine level (the coarse-alone baseline of eval.tracking)",
            ),
            ParamDecl::new(
                "feature_constraints",
                ParamTy::Bool,
                false,
                "hold the named feature points (with `features` connected) at their coarse-tracked positions projected onto the scan, as hard constraints of the fine fit. Off by default: the coarse positions carry the coarse tracker's own error and the projection onto the scan adds a tangential one at steep features (lip and eye corners), and pinning the FFD there raised the drift above the coarse tracker's (paper.toml, 3 x 150 frames: mean 0.78 mm with, 0.42 without, coarse 0.42; track-small 1.47 with, 1.01 without, coarse 1.34); the prior above is what keeps the surface from sliding",
            ),
            ParamDecl::new(
                "min_inlier_fraction",
                ParamTy::Float { min: Some(0.0), max: Some(1.0) },
                0.5,
                "a frame whose fit keeps fewer surface samples than this fraction is flagged (quality `lost`) and keeps the coarse result",
            ),
        ];
        p.extend(photometric_param_decls());
        p.extend(surface_param_decls());
        p.extend(ffd_param_decls(2, 5));
        p
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("base", "mesh", "each subject's fine base mesh (fit.initial `mesh`)"),
            PortDecl::new("coarse", "mesh", "coarse tracking result per frame (track.coarse `mesh`)"),
            PortDecl::new("points", "points", "decoded points per frame"),
            PortDecl::new("faces", "faces", "fine triangles (face.model `fine_faces`)").whole(),
            PortDecl::new("stencils", "stencils", "coarse -> fine map (face.model `stencils`)").whole(),
            PortDecl::optional(
                "features",
                "feature_points",
                "feature points (face.model `features`), for `feature_constraints`",
            )
            .whole(),
            PortDecl::optional(
                "capture",
                "capture",
                "the capture, for its camera calibration: with it, and `points` carrying r, g, b (fringe.decode with \
                 `textures`), the texture term runs (`texture`, `texture_pass`)",
            ),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new(
                "mesh",
                "mesh",
                "the fine mesh per frame (camera frame, mm; column `image` when the points carry it)",
            ),
            PortDecl::new(
                "quality",
                "table",
                "per frame: status (ok / lost), inlier fraction, mean distance to the scan (mm), iterations, note; the \
                 texture term's vertices (at its last pass), mean |residual| / texture_sigma at the first pass's start \
                 and the last pass's end, and its mean correction (mm) before and after the fit (0 when it did not run)",
            ),
        ]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn check(&self, params: &Params) -> Vec<(String, String)> {
        match fine_params(params) {
            Ok(_) => Vec::new(),
            Err(e) => vec![("min_cell_mm".into(), e.to_string())],
        }
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let base = io::read_mesh(inputs.get("base")?, "base")?;
        let coarse = io::read_mesh(inputs.get("coarse")?, "coarse")?;
        let scans = read_scans(inputs.get("points")?, "points")?;
        let stencils = read_stencils(inputs.get("stencils")?, "stencils")?;
        let faces = io::read_faces(inputs.get("faces")?, "faces", Some(stencils.len()))?;
        io::check_manifold(&faces, "faces")?;
        let params = fine_params(ctx.params)?;
        let previous = ctx.params.str("init")? == "previous";
        let min_inliers = ctx.params.f64("min_inlier_fraction")?;
        let refine = ctx.params.bool("refine")?;
        let smooth = ctx.params.f64("smooth_frames")?;
        let smooth_shape = ctx.params.f64("smooth_shape_mm")?;
        let smooth_fit = ctx.params.f64("smooth_fit_mm")?;
        let surface_max = ctx.params.f64("surface_max_mm")?;
        let surface_first = ctx.params.f64("surface_first_mm")?;
        let surface_carry = ctx.params.str("surface_first_mode")? == "carry";
        let surface_angle = ctx.params.f64("surface_max_angle_deg")?;
        let surface_along_mesh = ctx.params.str("surface_direction")? == "mesh";
        let surface_gate_first = ctx.params.bool("surface_angle_first")?;
        let slide = Slide {
            weight: ctx.params.f64("slide_weight")?,
            sigma: ctx.params.f64("slide_gate_mm")?,
            radius: ctx.params.f64("slide_radius_mm")?,
        };
        let feature_vertices: Vec<usize> = match (ctx.params.bool("feature_constraints")?, inputs.opt("features")) {
            (true, Some(f)) => io::u32_column(f, "features", "vertex")?.into_iter().map(|v| v as usize).collect(),
            _ => Vec::new(),
        };
        if let Some(v) = feature_vertices.iter().find(|&&v| v >= stencils.len()) {
            return Err(OpError::new(format!(
                "input `features`: vertex {v} is beyond the fine level's {}",
                stencils.len()
            )));
        }
        let texture = match inputs.opt("capture") {
            Some(cap) if refine && ctx.params.bool("texture")? => {
                let rig = crate::capture::op::rig_of(cap, "capture")?;
                let pixels = read_texture_pixels(
                    inputs.get("points")?,
                    "points",
                    &scans,
                    "the texture term",
                    "texture = false",
                )?;
                Some(Texture {
                    camera: rig.camera,
                    pixels,
                    params: photometric_params(ctx.params)?,
                    blur: ctx.params.f64("texture_blur_px")?,
                    outlier: ctx.params.f64("texture_outlier")?,
                    edges: photometric::mesh_edges(&faces),
                    before: ctx.params.str("texture_pass")? != "after",
                    after: ctx.params.str("texture_pass")? != "before",
                })
            }
            _ => None,
        };
        let mut out_frames: Vec<OutFrame> = Vec::new();
        let subjects: Vec<&String> = scans.keys().collect();
        for s in subjects {
            let frames = &scans[s];
            let b = subject_mesh(&base, s, "base")?;
            if b.len() != stencils.len() {
                return Err(OpError::new(format!(
                    "input `base`: subject {s} has {} vertices, the stencils map onto {}",
                    b.len(),
                    stencils.len()
                )));
            }
            let nc = stencils.iter().flat_map(|r| r.iter().map(|x| x.0 as usize + 1)).max().unwrap_or(0);
            let coarse_ref: Vec<[f64; 3]> = b[..nc.min(b.len())].to_vec();
            let mut coarse_of = BTreeMap::new();
            for f in frames {
                let c = coarse.get(&(s.clone(), f.frame)).ok_or_else(|| {
                    OpError::new(format!("input `coarse` has no mesh for subject {s} frame {}", f.frame))
                })?;
                if c.len() != nc {
                    return Err(OpError::new(format!(
                        "input `coarse`: subject {s} frame {} has {} vertices, the stencils need {nc}",
                        f.frame,
                        c.len()
                    )));
                }
                coarse_of.insert(f.frame, c);
            }
            // The texture term's reference intensities, from the subject's first frame.
            let refs = match (&texture, frames.first()) {
                (Some(t), Some(f0)) => Some(t.reference(s, f0.frame, b, &faces)?),
                _ => None,
            };
            // The base mesh's signed distances to the first frame's scan: the reference
            // of the sliding gate (none, and no gate, when that scan is unusable: the
            // frame itself is then flagged by its own fit below).
            let first_matches = match frames.first() {
                Some(f0) if refine && (slide.weight > 0.0 || surface_first > 0.0 || surface_angle < 90.0) => {
                    first_frame_matches(f0, b, &params)
                }
                _ => None,
            };
            let base_distances =
                first_matches.as_deref().filter(|_| slide.weight > 0.0).map(|m| gate_distances(m, params.max_distance));
            // Each vertex's widening of the surface step's limit: how far the base mesh
            // was off the first frame's scan, up to surface_first_mm.
            let first_offsets = first_matches
                .as_deref()
                .filter(|_| surface_first > 0.0)
                .map(|m| first_frame_widening(m, params.max_distance, surface_first));
            // With surface_first_mode = "carry", the widened vertices' first-frame
            // corrections, carried into every frame by the head's rotation; their own
            // limit in each frame's step is then surface_max_mm alone.
            let carried = first_matches
                .as_deref()
                .zip(first_offsets.as_deref())
                .filter(|_| surface_carry)
                .map(|(m, w)| first_frame_corrections(m, w, surface_max));
            // How far each vertex's normal was from the first frame's plane: the
            // normal gate's limit is relative to it (surface_angle_first).
            let first_angles = first_matches
                .as_deref()
                .filter(|_| surface_angle < 90.0 && surface_gate_first)
                .and_then(|m| unit_normals(b, &faces).ok().map(|n| normal_angles(&n, m)));
            let step_offsets = match &carried {
                Some(c) => first_offsets.as_deref().map(|w| remaining_widening(w, c)),
                None => first_offsets,
            };
            let fit_frame = |start: Vec<[f64; 3]>, f: &ScanFrame| -> (Vec<[f64; 3]>, FrameQuality) {
                if !refine {
                    let q =
                        FrameQuality { ok: true, inliers: 1.0, note: "not refined".into(), ..FrameQuality::failed() };
                    return (start, q);
                }
                let scan: Vec<[f64; 3]> = f.points.iter().map(|p| p.xyz).collect();
                // The head's rotation from the base mesh to this frame's start.
                let rotation = carried.as_ref().map(|_| {
                    procrustes(b, &start, ScaleMode::Fixed).map(|t| t.rotation).unwrap_or_else(|_| Matrix3::identity())
                });
                let sd = match ScanDistance::build(&scan, &params.distance) {
                    Ok(sd) => sd,
                    Err(e) => return (start, FrameQuality { note: e.to_string(), ..FrameQuality::failed() }),
                };
                // A frame the texture term cannot use keeps its start (and says why).
                let tex_in = texture.as_ref().zip(refs.as_ref());
                let tex_frame = tex_in.map(|(t, _)| t.frame(s, f.frame));
                let (start, tex, tex_note) = match (tex_in, &tex_frame) {
                    (_, Some(Err(e))) => (start, None, e.clone()),
                    (Some((t, refs)), Some(Ok(tf))) if t.before => match t.refine(tf, &start, &faces, refs) {
                        Ok((v, rep)) => (v, Some(rep), String::new()),
                        Err(e) => (start, None, e),
                    },
                    _ => (start, None, String::new()),
                };
                let constraints = project_features(&start, &feature_vertices, &sd);
                let gated;
                let fit_params = match &base_distances {
                    Some(r0) => {
                        let now = signed_distances(&sd, &start, params.max_distance);
                        let change: Vec<Option<f64>> =
                            now.iter().zip(r0).map(|(a, b)| a.zip(*b).map(|(a, b)| a - b)).collect();
                        gated = FitParams {
                            tangential_weight: slide.weight,
                            tangential_vertex_weights: slide_gates(&start, &change, slide.radius, slide.sigma),
                            ..params.clone()
                        };
                        &gated
                    }
                    None => &params,
                };
                match fit_with_scan(&start, &faces, &sd, &constraints, fit_params) {
                    Ok(r) => {
                        let ok = r.inlier_fraction >= min_inliers;
                        let q = FrameQuality {
                            ok,
                            inliers: r.inlier_fraction,
                            distance: r.mean_abs_distance,
                            iterations: r.iterations as u32,
                            note: if ok {
                                tex_note
                            } else {
                                format!("only {:.0}% of the surface found the scan", 100.0 * r.inlier_fraction)
                            },
                            texture: tex,
                            texture_after: None,
                        };
                        if !ok {
                            return (start, q);
                        }
                        // The FFD fit slides the surface along itself too: the texture
                        // term's second pass takes that back.
                        let (v, q) = match (tex_in, &tex_frame) {
                            (Some((t, refs)), Some(Ok(tf))) if t.after => {
                                match t.refine(tf, &r.vertices, &faces, refs) {
                                    Ok((v, rep)) => (v, FrameQuality { texture_after: Some(rep), ..q }),
                                    Err(e) => (r.vertices, FrameQuality { note: e, ..q }),
                                }
                            }
                            _ => (r.vertices, q),
                        };
                        // Last, the detail the smooth FFD cannot bend to: the first frame's
                        // corrections carried (with surface_first_mode = "carry"), then every
                        // measured vertex onto the scan's local plane, along its normal (as
                        // far as surface_max_mm plus the first-frame widening it has left).
                        let v = match carried.as_deref().zip(rotation.as_ref()) {
                            Some((c, r)) => carry_corrections(&v, c, r),
                            None => v,
                        };
                        // With surface_max_angle_deg below 90, only where the mesh's own
                        // normal agrees with the plane's.
                        let normals = ((surface_angle < 90.0 || surface_along_mesh) && surface_max > 0.0)
                            .then(|| unit_normals(&v, &faces).ok())
                            .flatten();
                        let gate = normals.as_deref().map(|n| NormalGate {
                            normals: n,
                            max_angle_deg: surface_angle,
                            along_mesh: surface_along_mesh,
                            first_angles: first_angles.as_deref(),
                        });
                        (project_onto_scan_gated(&v, &sd, surface_max, step_offsets.as_deref(), gate.as_ref()).0, q)
                    }
                    Err(e) => (start, FrameQuality { note: e.to_string(), ..FrameQuality::failed() }),
                }
            };
            let results: Vec<(Vec<[f64; 3]>, FrameQuality)> = if previous {
                let mut out: Vec<(Vec<[f64; 3]>, FrameQuality)> = Vec::with_capacity(frames.len());
                let mut prev: Option<Previous<'_>> = None;
                for (i, f) in frames.iter().enumerate() {
                    let c = coarse_of[&f.frame];
                    let start = match &prev {
                        Some((pf, pc)) => carry(pf, &stencils, c, pc),
                        None => carry(b, &stencils, c, &coarse_ref),
                    };
                    let r = fit_frame(start, f);
                    if r.1.ok {
                        prev = Some((r.0.clone(), c));
                    }
                    out.push(r);
                    ctx.progress((i + 1) as f64 / frames.len() as f64);
                }
                out
            } else {
                frames
                    .par_iter()
                    .map(|f| {
                        let start = carry(b, &stencils, coarse_of[&f.frame], &coarse_ref);
                        fit_frame(start, f)
                    })
                    .collect()
            };
            let results = if refine && smooth > 0.0 {
                let starts: Vec<Vec<[f64; 3]>> =
                    frames.iter().map(|f| carry(b, &stencils, coarse_of[&f.frame], &coarse_ref)).collect();
                let fitted: Vec<Option<&[[f64; 3]]>> =
                    results.iter().map(|(v, q)| q.ok.then_some(v.as_slice())).collect();
                let numbers: Vec<u32> = frames.iter().map(|f| f.frame).collect();
                let smoothed = smooth_corrections(&starts, &fitted, &numbers, smooth, smooth_shape, smooth_fit)
                    .map_err(|e| OpError::new(format!("subject {s}: temporal smoothing: {e}")))?;
                results.into_iter().zip(smoothed).map(|((v, q), m)| (m.unwrap_or(v), q)).collect()
            } else {
                results
            };
            for (f, (v, q)) in frames.iter().zip(results) {
                out_frames.push((s.clone(), f.frame, f.image, v, q));
            }
        }
        let mf: Vec<io::MeshFrame<'_>> =
            out_frames.iter().map(|m| io::MeshFrame { subject: &m.0, frame: m.1, vertices: &m.3 }).collect();
        let images: Vec<Option<u32>> = out_frames.iter().map(|m| m.2).collect();
        let mesh = tracked_mesh_table(&mf, &images);
        let q = |g: &dyn Fn(&FrameQuality) -> f64| io::f64s(out_frames.iter().map(|m| g(&m.4)));
        let first = |q: &FrameQuality| q.texture.clone().or_else(|| q.texture_after.clone());
        let last = |q: &FrameQuality| q.texture_after.clone().or_else(|| q.texture.clone());
        let quality = io::table(vec![
            ("subject", io::strings(out_frames.iter().map(|m| m.0.as_str()))),
            ("frame", io::u32s(out_frames.iter().map(|m| m.1))),
            ("status", io::strings(out_frames.iter().map(|m| if m.4.ok { "ok" } else { "lost" }))),
            ("inlier_fraction", q(&|x| x.inliers)),
            ("mean_distance_mm", q(&|x| if x.distance.is_finite() { x.distance } else { -1.0 })),
            ("iterations", io::u32s(out_frames.iter().map(|m| m.4.iterations))),
            ("note", io::strings(out_frames.iter().map(|m| m.4.note.as_str()))),
            ("texture_vertices", io::u32s(out_frames.iter().map(|m| last(&m.4).map_or(0, |t| t.observed as u32)))),
            (
                "texture_residual_start",
                io::f64s(out_frames.iter().map(|m| first(&m.4).map_or(0.0, |t| t.residual_before))),
            ),
            ("texture_residual_end", io::f64s(out_frames.iter().map(|m| last(&m.4).map_or(0.0, |t| t.residual_after)))),
            (
                "texture_shift_before_mm",
                io::f64s(out_frames.iter().map(|m| m.4.texture.as_ref().map_or(0.0, |t| t.mean_shift))),
            ),
            (
                "texture_shift_after_mm",
                io::f64s(out_frames.iter().map(|m| m.4.texture_after.as_ref().map_or(0.0, |t| t.mean_shift))),
            ),
        ]);
        Ok(Outputs::from([("mesh".into(), mesh), ("quality".into(), quality)]))
    }
}

/// The feature vertices of `start` moved onto the scan along the scan's local normal
/// (point-to-plane foot point); features over a hole or the scan's rim, or farther than
/// 5 mm, are left unconstrained.
fn project_features(start: &[[f64; 3]], features: &[usize], sd: &ScanDistance) -> Vec<(usize, [f64; 3])> {
    features
        .iter()
        .filter_map(|&v| {
            let p = start[v];
            let m = sd.query(&nalgebra::Vector3::new(p[0], p[1], p[2]));
            foot_on_scan(p, &m, 5.0, f64::INFINITY).map(|q| (v, q))
        })
        .collect()
}

/// The sliding gate's parameters (`slide_*`).
struct Slide {
    weight: f64,
    sigma: f64,
    radius: f64,
}

/// The base mesh's matches on `first`'s scan (the reference of the sliding gate and
/// of the surface step's widening), or `None` when that scan cannot give a distance
/// function (too few points).
fn first_frame_matches(first: &ScanFrame, base: &[[f64; 3]], params: &FitParams) -> Option<Vec<ScanMatch>> {
    let scan: Vec<[f64; 3]> = first.points.iter().map(|p| p.xyz).collect();
    let sd = ScanDistance::build(&scan, &params.distance).ok()?;
    Some(sd.query_many(base))
}

/// Each vertex's signed distance to the scan, `None` over a hole, at the scan's
/// rim or farther than `max_distance`.
fn signed_distances(sd: &ScanDistance, vertices: &[[f64; 3]], max_distance: f64) -> Vec<Option<f64>> {
    gate_distances(&sd.query_many(vertices), max_distance)
}

/// [`signed_distances`] from the matches.
fn gate_distances(matches: &[ScanMatch], max_distance: f64) -> Vec<Option<f64>> {
    matches.iter().map(|m| (m.usable() && m.signed.abs() <= max_distance).then_some(m.signed)).collect()
}

/// Subject, frame, camera image, fine vertices, quality.
type OutFrame = (String, u32, Option<u32>, Vec<[f64; 3]>, FrameQuality);

/// The previous frame's fine result and its coarse mesh.
type Previous<'a> = (Vec<[f64; 3]>, &'a Vec<[f64; 3]>);

struct FrameQuality {
    ok: bool,
    inliers: f64,
    distance: f64,
    iterations: u32,
    note: String,
    /// The texture term's passes before and after the FFD fit.
    texture: Option<photometric::RefineReport>,
    texture_after: Option<photometric::RefineReport>,
}

impl FrameQuality {
    /// A frame whose fit could not run at all (the caller sets the note).
    fn failed() -> Self {
        FrameQuality {
            ok: false,
            inliers: 0.0,
            distance: f64::NAN,
            iterations: 0,
            note: String::new(),
            texture: None,
            texture_after: None,
        }
    }
}

/// The texture term's inputs: the camera, every frame's decoded pixels with their
/// intensity, and its parameters.
struct Texture {
    camera: Camera,
    pixels: BTreeMap<(String, u32), Vec<TexturedPixel>>,
    params: PhotometricParams,
    blur: f64,
    /// Impulse threshold of the texture (intensity); 0 keeps every pixel.
    outlier: f64,
    edges: Vec<[u32; 2]>,
    /// Run the pass before the FFD fit, and the one after it.
    before: bool,
    after: bool,
}

impl Texture {
    fn frame(&self, subject: &str, frame: u32) -> Result<TextureFrame, String> {
        texture_frame(&self.camera, &self.pixels, subject, frame, self.blur, self.outlier)
    }

    /// Reference intensities of the base mesh in the subject's first frame.
    fn reference(
        &self,
        subject: &str,
        frame: u32,
        base: &[[f64; 3]],
        faces: &[[u32; 3]],
    ) -> Result<Vec<Option<f64>>, OpError> {
        let tf = self.frame(subject, frame).map_err(OpError::new)?;
        let n = unit_normals(base, faces).map_err(OpError::new)?;
        let refs = photometric::reference(&self.camera, &tf, base, &n, &self.params);
        if refs.iter().all(|r| r.is_none()) {
            return Err(OpError::new(format!(
                "texture term: no vertex of subject {subject}'s base mesh is visible in frame {frame}'s texture \
                 (is `capture` the capture these points were decoded from?)"
            )));
        }
        Ok(refs)
    }

    fn refine(
        &self,
        tf: &TextureFrame,
        start: &[[f64; 3]],
        faces: &[[u32; 3]],
        refs: &[Option<f64>],
    ) -> Result<(Vec<[f64; 3]>, photometric::RefineReport), String> {
        let n = unit_normals(start, faces)?;
        photometric::refine(&self.camera, tf, start, &n, refs, &self.edges, &self.params)
            .map_err(|e| format!("texture term: {e}"))
    }
}

/// Unit vertex normals of a mesh (`register`'s `vertex_normals`) as plain arrays, for
/// the texture term and the surface step's normal gate.
fn unit_normals(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> Result<Vec<[f64; 3]>, String> {
    let n = vertex_normals(vertices, faces).map_err(|e| e.to_string())?;
    Ok(n.iter().map(|v| [v[0], v[1], v[2]]).collect())
}

/// One frame's texture from its decoded pixels (`pixels`, by subject and frame),
/// smoothed by `blur` pixels with impulses beyond `outlier` dropped; track.fine's
/// texture term and track.coarse's image term build theirs the same way.
pub(crate) fn texture_frame(
    camera: &Camera,
    pixels: &BTreeMap<(String, u32), Vec<TexturedPixel>>,
    subject: &str,
    frame: u32,
    blur: f64,
    outlier: f64,
) -> Result<TextureFrame, String> {
    let px = pixels
        .get(&(subject.to_string(), frame))
        .ok_or_else(|| format!("input `points` has no r, g, b for subject {subject} frame {frame}"))?;
    TextureFrame::from_pixels(camera.width as usize, camera.height as usize, px, blur, outlier)
        .map_err(|e| format!("input `points`, subject {subject} frame {frame}: {e}"))
}

/// Every frame's decoded pixels with their intensity, the mean of r, g, b over 255 (an
/// error naming the port, the `term` that needs the colour and the `off` switch when the
/// points carry none). The pixels and depths are
/// those `read_scans` already parsed from the same table (`scans`); only the colour
/// columns are read here, row by row in the same order.
pub fn read_texture_pixels(
    batch: &arrow_array::RecordBatch,
    port: &str,
    scans: &BTreeMap<String, Vec<ScanFrame>>,
    term: &str,
    off: &str,
) -> Result<BTreeMap<(String, u32), Vec<TexturedPixel>>, OpError> {
    if batch.column_by_name("r").is_none() {
        return Err(OpError::new(format!(
            "input `capture` is connected for {term}, but input `{port}` has no r, g, b columns \
             (decode with `textures` connected, or set {off})"
        )));
    }
    let subj = io::str_array(batch, port, "subject")?;
    let frame = io::u32_column(batch, port, "frame")?;
    let rgb = [io::f64_column(batch, port, "r")?, io::f64_column(batch, port, "g")?, io::f64_column(batch, port, "b")?];
    let mut out: BTreeMap<(String, u32), Vec<TexturedPixel>> = BTreeMap::new();
    for (a, b) in io::key_runs(subj, &frame) {
        let key = (subj.value(a).to_string(), frame[a]);
        let points = &scans
            .get(&key.0)
            .and_then(|fr| fr.iter().find(|f| f.frame == key.1))
            .ok_or_else(|| OpError::new(format!("input `{port}`: subject {} frame {} was not read", key.0, key.1)))?
            .points;
        let px = out.entry(key).or_default();
        let done = px.len();
        px.extend((a..b).zip(&points[done..]).map(|(i, p)| TexturedPixel {
            u: p.u.max(0.0) as u32,
            v: p.v.max(0.0) as u32,
            z: p.xyz[2],
            intensity: (rgb[0][i] + rgb[1][i] + rgb[2][i]) / (3.0 * 255.0),
        }));
    }
    Ok(out)
}

fn surface_param_decls() -> [ParamDecl; 6] {
    [
        surface_param_decl(),
        ParamDecl::new(
            "surface_angle_first",
            ParamTy::Bool,
            true,
            "the normal gate's limit (surface_max_angle_deg) is added to each vertex's angle in the first frame (base \
             mesh against the first frame's plane): a disagreement the base mesh already had does not stop the step",
        ),
        ParamDecl::new(
            "surface_direction",
            ParamTy::Choice(vec!["scan", "mesh"]),
            "scan",
            "the surface step's direction: `scan` along the nearest point's plane normal, `mesh` along the vertex's own \
             normal to where that line meets the plane (within the same limit; the displaced-surface convention). \
             paper.toml's tracking with `mesh` and no angle gate: fine drift 0.100 / 0.110 / 0.103 mm, max 3.42 / \
             3.67 / 3.38; with an absolute 45-degree gate 0.100 / 0.109 / 0.103 and 2.67 / 3.67 / 2.27 (`scan` with \
             the same gate: 0.099 / 0.109 / 0.103, 2.83 / 3.72 / 2.27)",
        ),
        ParamDecl::new(
            "surface_max_angle_deg",
            ParamTy::Float { min: Some(0.0), max: Some(90.0) },
            10.0,
            "the surface step moves a vertex only where the angle between its own normal (the mesh's, before the \
             step) and its nearest point's plane normal is at most this (degrees), plus, with surface_angle_first, \
             the angle the base mesh had against the first frame's plane there (v13). At the mouth's opening at a \
             smile's apex the nearest plane turns away from the surface the vertex is on, and the step along it moved \
             the mouth corners 1.0-1.5 mm along the skin, away from the truth. paper.toml's tracking, 90 (no gate, \
             v12) -> 10: fine drift 0.095 / 0.105 / 0.096 -> 0.096 / 0.106 / 0.097 mm, max 2.87 / 4.07 / 2.29 -> \
             2.86 / 3.72 / 2.27; an absolute limit of 45 (surface_angle_first = false) gave 0.099 / 0.109 / 0.103 \
             and 2.83 / 3.72 / 2.27 (docs/tracking.md). 90 turns the test off",
        ),
        ParamDecl::new(
            "surface_first_mode",
            ParamTy::Choice(vec!["frame", "carry"]),
            "carry",
            "how a vertex that surface_first_mm widened beyond surface_max_mm reaches the scan in each frame: `carry` \
             (v12) moves it by its first-frame correction (base mesh onto the first frame's plane), turned by the \
             head's rotation from the base mesh to the frame's start, then lets the frame's own step move it within \
             surface_max_mm alone; `frame` (v10, v11) takes the frame's nearest plane within the widened limit, and \
             such a vertex jumped back by its whole offset in every frame whose nearest point there is flagged (a \
             hole's rim) or across a hole. paper.toml's tracking, max (s1 / s2 / s3) frame -> carry: 2.87 / 4.07 / \
             2.36 -> 2.87 / 4.07 / 2.29 mm; the same capture with click_noise_px 0: 5.69 / 3.97 / 4.13 -> 2.97 / \
             3.02 / 2.14; without the six mouth landmarks: 3.71 / 3.64 / 3.76 -> 2.98 / 3.48 / 2.06 (docs/tracking.md)",
        ),
        ParamDecl::new(
            "surface_first_mm",
            ParamTy::Float { min: Some(0.0), max: Some(10.0) },
            5.0,
            "widens surface_max_mm per vertex by how far the base mesh was off the first frame's scan (the distance to \
             its nearest point's plane, where the foot point is on the data), up to this (mm). Detail of the \
             subject's face that the FFD's cells cannot bend to is there in every frame (the alar grooves: \
             fit.initial leaves vertices there 1-3.7 mm in front of the plane), while a wrong nearest plane at an \
             expression's apex is not there at the first frame: a uniform surface_max_mm of 4 moved s2's mouth at \
             the apex onto wrong planes (max 4.16 -> 6.21 mm). A vertex widened beyond surface_max_mm also takes a \
             rim point's plane with the foot on the data (v11): the rim flags at a hole's edge change from frame to \
             frame, and refusing them made such a vertex jump back in those frames. paper.toml, 0 -> 5: fine drift \
             0.104 -> 0.099 mm, max 2.93 / 4.16 / 3.99 -> 2.87 / 4.07 / 2.36, surface 0.053 -> 0.047. 0 turns it off",
        ),
    ]
}

fn surface_param_decl() -> ParamDecl {
    ParamDecl::new(
        "surface_max_mm",
        ParamTy::Float { min: Some(0.0), max: None },
        1.0,
        "after the FFD fit and the texture term, every vertex the scan measured moves along the normal of its nearest \
         decoded point's local plane (the principal plane of 12 points) onto it: the FFD's 20 mm cells follow the \
         face's shape to about 0.08 mm, the scan's planes to a fraction of its 0.03 mm noise. Only where both that \
         plane's distance and the nearest point's are at most this (mm) and the point is not on a rim or across a \
         hole; 0 turns the step off. paper.toml: fine drift 0.164 -> 0.108 mm, first frame 0.114 -> 0.052 mm, \
         mean distance to the truth surface 0.124 -> 0.053 mm (0.5: 0.120 mm)",
    )
}

fn photometric_param_decls() -> Vec<ParamDecl> {
    let d = PhotometricParams::default();
    let f = |min: f64| ParamTy::Float { min: Some(min), max: None };
    vec![
        ParamDecl::new(
            "texture",
            ParamTy::Bool,
            true,
            "with `capture` connected: before the FFD fit, correct each frame's start so that every visible vertex keeps \
             the texture intensity it had in the first frame (model-based optical flow, the image term of the paper's \
             coarse tracker [GVM03] carried to the fine level): the distance data cannot see the skin sliding along itself",
        ),
        ParamDecl::new(
            "texture_pass",
            ParamTy::Choice(vec!["both", "before", "after"]),
            "both",
            "when the texture term runs: on the start before the FFD fit, on its result after, or both (track.toml, \
             3 x 20 frames, mean drift s1 / s2 / s3: both 0.347 / 0.609 / 0.277 mm, after 0.356 / 0.640 / 0.275, \
             before 0.482 / 0.930 / 0.350, none 0.696 / 1.479 / 0.382, coarse alone 0.848 / 1.803 / 0.381): the distance fit slides the surface along \
             itself as well",
        ),
        ParamDecl::new(
            "texture_sigma",
            f(1e-6),
            d.sigma,
            "intensity scale of the texture term's residuals (intensity 0..1): it sets the data term's weight against \
             the membrane and the normal penalty (track.toml, pass before only, mean drift s1 / s2: 0.004 gives \
             0.617 / 1.332 mm, 0.001 gives 0.528 / 1.102, 0.0003 gives 0.482 / 0.930, 0.0001 gives 0.486 / 0.904)",
        ),
        ParamDecl::new("texture_smoothness", f(0.0), d.smoothness, "membrane weight over the mesh edges (1/mm^2, in units of the data term)"),
        ParamDecl::new("texture_normal_weight", f(0.0), d.normal_weight, "weight of the correction's normal component (1/mm^2): the FFD fit owns the normal direction"),
        ParamDecl::new("texture_iterations", ParamTy::Int { min: Some(1), max: Some(100) }, d.iterations as i64, "Gauss-Newton iterations of the texture term"),
        ParamDecl::new("texture_blur_px", f(0.0), 1.5, "Gaussian smoothing of the texture (pixels) before it is differentiated"),
        ParamDecl::new(
            "texture_outlier",
            f(0.0),
            0.05,
            "impulse threshold (intensity 0..1): before the smoothing, a decoded pixel further than this from all but at \
             most one of its decoded 8-neighbours gives no intensity and is filled like a dropout (0 keeps every \
             pixel; edges, corners and one-pixel lines have two or more neighbours like them and are kept). On \
             paper.toml's textures a few pixels per frame are 0.1-0.57 off their neighbours, against a 99.9th \
             percentile of 0.008 (median of the 3 x 3 neighbours): blurred into s2's first-frame reference, one \
             of them dragged the upper lip's vertices up to 1.35 mm off at rest",
        ),
    ]
}

fn photometric_params(p: &Params) -> Result<PhotometricParams, OpError> {
    let out = PhotometricParams {
        sigma: p.f64("texture_sigma")?,
        smoothness: p.f64("texture_smoothness")?,
        normal_weight: p.f64("texture_normal_weight")?,
        iterations: p.usize("texture_iterations")?,
        ..PhotometricParams::default()
    };
    out.validate().map_err(OpError::new)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::register::kernel::landmarks::PixelPoint;

    fn plane_frame(n: usize) -> ScanFrame {
        let points = (0..n * n)
            .map(|i| {
                let (x, y) = ((i % n) as f64 * 0.5, (i / n) as f64 * 0.5);
                PixelPoint { u: (i % n) as f64, v: (i / n) as f64, xyz: [x, y, 500.0] }
            })
            .collect();
        ScanFrame { frame: 0, image: None, points }
    }

    #[test]
    fn the_gate_reference_is_the_base_distance_and_an_unusable_first_scan_turns_the_gate_off() {
        let params = FitParams::tracking();
        // A vertex 0.3 mm in front of a 20 x 20 mm plane, one over its middle, one far off.
        let base = [[10.0, 10.0, 499.7], [10.0, 10.0, 500.0], [10.0, 10.0, 560.0]];
        let gate =
            |f: &ScanFrame| first_frame_matches(f, &base, &params).map(|m| gate_distances(&m, params.max_distance));
        let r = gate(&plane_frame(41)).expect("a usable scan");
        assert!((r[0].unwrap().abs() - 0.3).abs() < 1e-9, "{r:?}");
        assert!(r[1].unwrap().abs() < 1e-9, "{r:?}");
        assert_eq!(r[2], None, "beyond max_distance: {r:?}");
        // A first frame of one point gives no distance function: no gate, no error.
        assert_eq!(gate(&plane_frame(1)), None);
        let empty = ScanFrame { frame: 0, image: None, points: Vec::new() };
        assert_eq!(gate(&empty), None);
    }
}
