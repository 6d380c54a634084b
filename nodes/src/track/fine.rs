//! `track.fine`: per frame, the coarse tracking result carried onto the fine level
//! initialises the FFD fit of the fine mesh to that frame's scan.

use std::collections::BTreeMap;

use rayon::prelude::*;

use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Params, Partition, PortDecl, RunCtx};

use crate::io;
use crate::register::kernel::distance::ScanDistance;
use crate::register::kernel::fit::{fit_with_scan, FitParams};
use crate::register::op::{ffd_param_decls, ffd_params, read_scans, subject_mesh, tracked_mesh_table};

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
         its narrow-band clones, bending energy, robust loss). With `init = \"previous\"` the fit starts from the \
         previous frame's fine result plus the coarse motion since then (temporal coherence; frames then run in \
         sequence). A frame whose fit keeps too few inliers is flagged in `quality` and keeps its starting mesh."
    }
    fn version(&self) -> u32 {
        4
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
                0.3,
                "weight (1/mm^2) of the prior that keeps the FFD near its start, w |d|^2 / n over the active control displacements: the distance data see motion along the normals only, so without it the fit may slide the surface along itself. paper.toml, 3 x 150 frames, mean drift / worst frame / morph end points' worst frame (lambda = 0): 0.03 gives 0.49 mm / - / -, 0.1 gives 0.451 / 1.96 / 0.56 mm, 0.3 gives 0.424 / 2.14 / 0.07 mm, 1.0 gives 0.422 / 2.35 / 0.94 mm (with lambda = 1e-8): larger weights keep the rest frames steadier but hold the apex back",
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
                "per frame: status (ok / lost), inlier fraction, mean distance to the scan (mm), iterations",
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
            let fit_frame = |start: Vec<[f64; 3]>, scan: &[[f64; 3]]| -> (Vec<[f64; 3]>, FrameQuality) {
                if !refine {
                    let q =
                        FrameQuality { ok: true, inliers: 1.0, note: "not refined".into(), ..FrameQuality::failed() };
                    return (start, q);
                }
                let sd = match ScanDistance::build(scan, &params.distance) {
                    Ok(sd) => sd,
                    Err(e) => return (start, FrameQuality { note: e.to_string(), ..FrameQuality::failed() }),
                };
                let constraints = project_features(&start, &feature_vertices, &sd);
                match fit_with_scan(&start, &faces, &sd, &constraints, &params) {
                    Ok(r) => {
                        let ok = r.inlier_fraction >= min_inliers;
                        let q = FrameQuality {
                            ok,
                            inliers: r.inlier_fraction,
                            distance: r.mean_abs_distance,
                            iterations: r.iterations as u32,
                            note: if ok {
                                String::new()
                            } else {
                                format!("only {:.0}% of the surface found the scan", 100.0 * r.inlier_fraction)
                            },
                        };
                        (if ok { r.vertices } else { start }, q)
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
                    let scan: Vec<[f64; 3]> = f.points.iter().map(|p| p.xyz).collect();
                    let r = fit_frame(start, &scan);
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
                        let scan: Vec<[f64; 3]> = f.points.iter().map(|p| p.xyz).collect();
                        fit_frame(start, &scan)
                    })
                    .collect()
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
        let quality = io::table(vec![
            ("subject", io::strings(out_frames.iter().map(|m| m.0.as_str()))),
            ("frame", io::u32s(out_frames.iter().map(|m| m.1))),
            ("status", io::strings(out_frames.iter().map(|m| if m.4.ok { "ok" } else { "lost" }))),
            ("inlier_fraction", q(&|x| x.inliers)),
            ("mean_distance_mm", q(&|x| if x.distance.is_finite() { x.distance } else { -1.0 })),
            ("iterations", io::u32s(out_frames.iter().map(|m| m.4.iterations))),
            ("note", io::strings(out_frames.iter().map(|m| m.4.note.as_str()))),
        ]);
        Ok(Outputs::from([("mesh".into(), mesh), ("quality".into(), quality)]))
    }
}

/// The feature vertices of `start` moved onto the scan along the scan's local normal
/// (point-to-plane foot point); features over a hole or the scan's rim, or farther than
/// 5 mm, are left unconstrained.
fn project_features(start: &[[f64; 3]], features: &[usize], sd: &ScanDistance) -> Vec<(usize, [f64; 3])> {
    let mut out = Vec::new();
    for &v in features {
        let p = start[v];
        let m = sd.query(&nalgebra::Vector3::new(p[0], p[1], p[2]));
        if m.at_boundary || m.off_surface || m.signed.abs() > 5.0 {
            continue;
        }
        let q = nalgebra::Vector3::new(p[0], p[1], p[2]) - m.normal * m.signed;
        out.push((v, [q[0], q[1], q[2]]));
    }
    out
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
}

impl FrameQuality {
    /// A frame whose fit could not run at all (the caller sets the note).
    fn failed() -> Self {
        FrameQuality { ok: false, inliers: 0.0, distance: f64::NAN, iterations: 0, note: String::new() }
    }
}
