//! `fit.initial`: the generic model registered to each subject's first decoded frame.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow_array::{ArrayRef, RecordBatch};
use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Params, Partition, PortDecl, RunCtx};

use super::kernel::distance::{DistanceMethod, LineOfSight, RobustLoss, ScanDistanceParams};
use super::kernel::fit::{fit_initial, FitParams, InitialFitParams, LatticeStart};
use super::kernel::landmarks::{lift_landmarks, LiftParams, PixelPoint};
use super::kernel::rigid::Similarity;
use crate::io;

/// The FFD parameters every registration op exposes, with the kernel's defaults.
pub fn ffd_param_decls(levels: i64, max_iterations: i64) -> Vec<ParamDecl> {
    vec![
        ParamDecl::new(
            "cell_mm",
            ParamTy::Float { min: Some(1.0), max: None },
            40.0,
            "FFD lattice cell size of the first level (mm): a face gets about 5 x 6 x 2 cells, a nearly rigid start",
        ),
        ParamDecl::new(
            "levels",
            ParamTy::Int { min: Some(1), max: Some(6) },
            levels,
            "lattice levels, cells halved per axis from one to the next while above min_cell_mm",
        ),
        ParamDecl::new(
            "min_cell_mm",
            ParamTy::List(Box::new(ParamTy::Float { min: Some(0.5), max: None })),
            toml::Value::Array(vec![4.0.into(), 4.0.into(), 25.0.into()]),
            "smallest cell per axis (x, y, z in the camera frame, mm): depth cells stay coarse since a single-camera scan is 2.5-D",
        ),
        ParamDecl::new(
            "clone_offsets_mm",
            ParamTy::List(Box::new(ParamTy::Float { min: Some(-20.0), max: Some(20.0) })),
            toml::Value::Array(vec![(-1.5).into(), 0.0.into(), 1.5.into()]),
            "offsets along the normals of the surface samples and their clones in the narrow band (the paper's clones in the volumetric embedding)",
        ),
        ParamDecl::new(
            "smoothness",
            ParamTy::Float { min: Some(0.0), max: None },
            2.0,
            "weight of the FFD bending energy (mm^4 per unit volume)",
        ),
        ParamDecl::new(
            "huber_mm",
            ParamTy::Float { min: Some(0.0), max: None },
            1.0,
            "Huber threshold of the robust loss on distance differences (mm); 0 uses plain squares",
        ),
        ParamDecl::new(
            "max_distance_mm",
            ParamTy::Float { min: Some(0.1), max: None },
            10.0,
            "samples farther than this from the scan are trimmed (cost a constant)",
        ),
        ParamDecl::new(
            "max_iterations",
            ParamTy::Int { min: Some(1), max: Some(1000) },
            max_iterations,
            "Levenberg-Marquardt iterations per lattice level",
        ),
        ParamDecl::new(
            "rel_energy_tol",
            ParamTy::Float { min: Some(0.0), max: None },
            1e-3,
            "a level stops when an accepted step lowers the energy by less than this fraction",
        ),
        ParamDecl::new(
            "step_tol_mm",
            ParamTy::Float { min: Some(0.0), max: None },
            0.01,
            "a level stops when no sample moves more than this in a step (mm)",
        ),
        ParamDecl::new(
            "damping",
            ParamTy::Float { min: Some(0.0), max: None },
            1e-3,
            "Levenberg-Marquardt damping relative to the mean diagonal of the normal matrix; larger values also damp motion along the surface, which the distance data cannot see",
        ),
        ParamDecl::new(
            "max_samples_per_cell",
            ParamTy::Int { min: Some(1), max: None },
            64,
            "at most this many surface samples per lattice cell and level (weighted to stand for the rest)",
        ),
        ParamDecl::new(
            "distance",
            ParamTy::Choice(DistanceMethod::NAMES.to_vec()),
            "kdtree",
            "index behind the scan distance function's nearest-point queries: `kdtree`, or `grid` (a narrow-band voxel grid of candidate lists in front of the tree, 1 mm cells, 2 mm band); both give the same answers bit for bit, the k-d tree alone is faster for one fit (ARCHITECTURE.md has the figures)",
        ),
        ParamDecl::new(
            "line_of_sight_mm",
            ParamTy::Float { min: Some(0.0), max: Some(50.0) },
            0.0,
            "line-of-sight fallback: a sample whose nearest scan point is unusable (at the rim of the scan or of a hole) is matched along its camera ray to the decoded point of its pixel (the nearest to the camera, not itself on a rim, its normal within 45 degrees of the model's), when the sample is at most this far in front of it and at most 3 mm behind it (the inner clones sit 1.5 mm behind the surface): the space between the camera and a decoded point is empty. It is meant for a model that bridges a crease whose steep walls the decoder dropped but whose floor it decoded (the alar grooves). 0 turns it off",
        ),
    ]
}

/// Builds the kernel's FFD parameters from the op parameters of [`ffd_param_decls`].
pub fn ffd_params(p: &Params, base: FitParams) -> Result<FitParams, OpError> {
    let list = |name: &str| -> Result<Vec<f64>, OpError> {
        let v =
            p.get(name).and_then(|v| v.as_array()).ok_or_else(|| OpError::new(format!("`{name}` is not an array")))?;
        v.iter()
            .map(|x| x.as_float().or_else(|| x.as_integer().map(|i| i as f64)))
            .collect::<Option<Vec<f64>>>()
            .ok_or_else(|| OpError::new(format!("`{name}` must hold numbers")))
    };
    let min_cell = list("min_cell_mm")?;
    if min_cell.len() != 3 {
        return Err(OpError::new(format!("parameter `min_cell_mm` needs 3 numbers (x, y, z), got {}", min_cell.len())));
    }
    let offsets = list("clone_offsets_mm")?;
    if offsets.is_empty() {
        return Err(OpError::new("parameter `clone_offsets_mm` needs at least one offset"));
    }
    let huber = p.f64("huber_mm")?;
    let method = DistanceMethod::from_name(p.str("distance")?)
        .ok_or_else(|| OpError::new(format!("parameter `distance` must be one of {:?}", DistanceMethod::NAMES)))?;
    let los = p.f64("line_of_sight_mm")?;
    let line_of_sight = (los > 0.0).then(|| LineOfSight { max_gap: los, ..LineOfSight::default() });
    let distance = ScanDistanceParams { method, line_of_sight, ..base.distance.clone() };
    Ok(FitParams {
        distance,
        lattice: LatticeStart::CellSize(p.f64("cell_mm")?),
        levels: p.usize("levels")?,
        min_cell_size: [min_cell[0], min_cell[1], min_cell[2]],
        clone_offsets: offsets,
        smoothness: p.f64("smoothness")?,
        loss: if huber > 0.0 { RobustLoss::Huber { k: huber } } else { RobustLoss::Squared },
        max_distance: p.f64("max_distance_mm")?,
        max_iterations: p.usize("max_iterations")?,
        rel_energy_tol: p.f64("rel_energy_tol")?,
        step_tol: p.f64("step_tol_mm")?,
        max_samples_per_cell: p.usize("max_samples_per_cell")?,
        lm_damping: p.f64("damping")?,
        ..base
    })
}

/// A `transform` table: one similarity (model frame -> camera frame) per subject.
pub fn transform_table(rows: &[(String, Similarity)]) -> RecordBatch {
    let mut cols: Vec<(String, ArrayRef)> = vec![
        ("subject".into(), io::strings(rows.iter().map(|r| r.0.as_str()))),
        ("scale".into(), io::f64s(rows.iter().map(|r| r.1.scale))),
    ];
    for i in 0..3 {
        for j in 0..3 {
            cols.push((format!("r{i}{j}"), io::f64s(rows.iter().map(|r| r.1.rotation[(i, j)]))));
        }
    }
    for (k, n) in ["tx", "ty", "tz"].iter().enumerate() {
        cols.push((n.to_string(), io::f64s(rows.iter().map(|r| r.1.translation[k]))));
    }
    io::table(cols.iter().map(|(n, a)| (n.as_str(), Arc::clone(a))).collect())
}

/// Reads a `transform` table: subject -> similarity.
pub fn read_transforms(batch: &RecordBatch, port: &str) -> Result<BTreeMap<String, Similarity>, OpError> {
    let subj = io::str_column(batch, port, "subject")?;
    let scale = io::f64_column(batch, port, "scale")?;
    let mut r = Vec::new();
    for i in 0..3 {
        for j in 0..3 {
            r.push(io::f64_column(batch, port, &format!("r{i}{j}"))?);
        }
    }
    let t: Vec<Vec<f64>> =
        ["tx", "ty", "tz"].iter().map(|n| io::f64_column(batch, port, n)).collect::<Result<_, _>>()?;
    let mut out = BTreeMap::new();
    for (k, s) in subj.iter().enumerate() {
        let rot = nalgebra::Matrix3::from_fn(|i, j| r[i * 3 + j][k]);
        let sim = Similarity {
            rotation: rot,
            scale: scale[k],
            translation: nalgebra::Vector3::new(t[0][k], t[1][k], t[2][k]),
        };
        let orth = (rot.transpose() * rot - nalgebra::Matrix3::identity()).abs().max();
        if !(orth < 1e-6 && rot.determinant() > 0.0 && scale[k] > 0.0 && t.iter().all(|c| c[k].is_finite())) {
            return Err(OpError::new(format!(
                "input `{port}`: the transform of subject {s} is not a similarity (rotation not orthonormal, or scale not positive)"
            )));
        }
        out.insert(s.clone(), sim);
    }
    Ok(out)
}

/// One frame of decoded points of one subject: pixels, positions, camera image.
pub struct ScanFrame {
    pub frame: u32,
    pub image: Option<u32>,
    pub points: Vec<PixelPoint>,
}

/// Reads a `points` table into frames per subject (frames in increasing order).
pub fn read_scans(batch: &RecordBatch, port: &str) -> Result<BTreeMap<String, Vec<ScanFrame>>, OpError> {
    let subj = io::str_array(batch, port, "subject")?;
    let frame = io::u32_column(batch, port, "frame")?;
    let u = io::f64_column(batch, port, "u")?;
    let v = io::f64_column(batch, port, "v")?;
    let x = io::f64_column(batch, port, "x")?;
    let y = io::f64_column(batch, port, "y")?;
    let z = io::f64_column(batch, port, "z")?;
    let image = io::u32_column(batch, port, "image").ok();
    let mut map: BTreeMap<String, BTreeMap<u32, ScanFrame>> = BTreeMap::new();
    // Run by run of one (subject, frame): one lookup per run, not per point.
    for (a, b) in io::key_runs(subj, &frame) {
        let s = subj.value(a);
        if !map.contains_key(s) {
            map.insert(s.to_string(), BTreeMap::new());
        }
        let f = map.get_mut(s).expect("inserted").entry(frame[a]).or_insert_with(|| ScanFrame {
            frame: frame[a],
            image: image.as_ref().map(|im| im[a]),
            points: Vec::new(),
        });
        f.points.reserve(b - a);
        for i in a..b {
            let xyz = [x[i], y[i], z[i]];
            if !xyz.iter().all(|c| c.is_finite()) || !u[i].is_finite() || !v[i].is_finite() {
                return Err(OpError::new(format!(
                    "input `{port}`: row {i} (subject {s}, frame {}) has a non-finite coordinate",
                    frame[i]
                )));
            }
            f.points.push(PixelPoint { u: u[i], v: v[i], xyz });
        }
    }
    Ok(map.into_iter().map(|(s, fr)| (s, fr.into_values().collect())).collect())
}

/// A `mesh` table of tracked frames, with a UInt32 column `image` (the camera image of
/// each frame's decoding window) when every frame knows it.
pub fn tracked_mesh_table(frames: &[io::MeshFrame<'_>], images: &[Option<u32>]) -> RecordBatch {
    let batch = io::mesh_table(frames);
    if images.len() != frames.len() || images.iter().any(|i| i.is_none()) {
        return batch;
    }
    let per_row = frames.iter().zip(images).flat_map(|(f, i)| std::iter::repeat_n(i.unwrap_or(0), f.vertices.len()));
    let mut cols: Vec<(String, ArrayRef)> =
        batch.schema().fields().iter().zip(batch.columns()).map(|(f, c)| (f.name().clone(), Arc::clone(c))).collect();
    cols.push(("image".into(), io::u32s(per_row)));
    io::table(cols.iter().map(|(n, a)| (n.as_str(), Arc::clone(a))).collect())
}

/// The first mesh of `subject` in a sequence (a subject's base mesh), or an error naming the port.
pub fn subject_mesh<'a>(seq: &'a io::MeshSeq, subject: &str, port: &str) -> Result<&'a Vec<[f64; 3]>, OpError> {
    seq.iter()
        .find(|((s, _), _)| s == subject)
        .map(|(_, v)| v)
        .ok_or_else(|| OpError::new(format!("input `{port}` has no mesh for subject {subject}")))
}

/// The feature points of the model (`features` input): name -> vertex.
pub fn read_features(batch: &RecordBatch, n_vertices: usize) -> Result<BTreeMap<String, usize>, OpError> {
    let fnames = io::str_column(batch, "features", "name")?;
    let fverts = io::u32_column(batch, "features", "vertex")?;
    let feature: BTreeMap<String, usize> = fnames.into_iter().zip(fverts.into_iter().map(|v| v as usize)).collect();
    if let Some((n, v)) = feature.iter().find(|(_, v)| **v >= n_vertices) {
        return Err(OpError::new(format!(
            "input `features`: feature point {n} is vertex {v}, beyond the model's {n_vertices} vertices"
        )));
    }
    Ok(feature)
}

/// The clicked landmarks (`landmarks` input), one entry a row.
pub struct Clicks {
    pub subject: Vec<String>,
    pub name: Vec<String>,
    pub u: Vec<f64>,
    pub v: Vec<f64>,
}

/// Reads a `landmarks` table.
pub fn read_clicks(batch: &RecordBatch) -> Result<Clicks, OpError> {
    Ok(Clicks {
        subject: io::str_column(batch, "landmarks", "subject")?,
        name: io::str_column(batch, "landmarks", "name")?,
        u: io::f64_column(batch, "landmarks", "u")?,
        v: io::f64_column(batch, "landmarks", "v")?,
    })
}

/// The kernel parameters of `fit.initial` from its op parameters: the landmark lift,
/// the initial fit (landmark alignment, ICP, FFD) and the excluded landmark names.
pub fn initial_params(params: &Params) -> Result<(LiftParams, InitialFitParams, Vec<String>), OpError> {
    let exclude: Vec<String> = params
        .get("exclude_landmarks")
        .and_then(|v| v.as_array())
        .map(|a| a.iter().filter_map(|x| x.as_str().map(String::from)).collect())
        .unwrap_or_default();
    let lift = LiftParams {
        radius_px: params.f64("landmark_radius_px")?,
        min_points: params.usize("landmark_min_points")?,
        max_extrapolation_px: params.f64("landmark_extrapolation_px")?,
        ..LiftParams::default()
    };
    let mut ip = InitialFitParams::default();
    ip.fit = ffd_params(params, ip.fit)?;
    ip.icp.max_iterations = params.usize("icp_iterations")?;
    ip.icp.trim_fraction = params.f64("icp_trim")?;
    ip.landmark_outlier_mm = params.f64("landmark_outlier_mm")?;
    ip.fit.tangential_weight = params.f64("tangential_weight")?;
    Ok((lift, ip, exclude))
}

/// One subject's landmark constraints on its first frame, as `fit.initial` uses them.
pub struct SubjectConstraints {
    /// (model vertex, 3-D target on the decoded points), in the order of the clicks.
    pub constraints: Vec<(usize, [f64; 3])>,
    /// The feature point name of each constraint.
    pub names: Vec<String>,
    /// Clicks that could not be lifted, each with the reason.
    pub skipped: Vec<String>,
}

/// Lifts `subject`'s clicks (minus `exclude`) onto the decoded points of its first
/// frame; an error when a click names no feature point or fewer than 4 lift.
pub fn subject_constraints(
    subject: &str,
    first: &ScanFrame,
    clicks: &Clicks,
    feature: &BTreeMap<String, usize>,
    exclude: &[String],
    lift: &LiftParams,
) -> Result<SubjectConstraints, OpError> {
    let s = subject;
    let mut names = Vec::new();
    let mut uv = Vec::new();
    let mut unknown = Vec::new();
    for i in 0..clicks.subject.len() {
        if clicks.subject[i] != s || exclude.contains(&clicks.name[i]) {
            continue;
        }
        match feature.get(&clicks.name[i]) {
            Some(&v) => {
                names.push((clicks.name[i].clone(), v));
                uv.push([clicks.u[i], clicks.v[i]]);
            }
            None => unknown.push(clicks.name[i].clone()),
        }
    }
    if !unknown.is_empty() {
        return Err(OpError::new(format!(
            "input `landmarks`: subject {s}: {} not feature points of the model ({})",
            if unknown.len() == 1 { "is" } else { "are" },
            unknown.join(", ")
        )));
    }
    let lifted = lift_landmarks(&first.points, &uv, lift);
    let mut out = SubjectConstraints { constraints: Vec::new(), names: Vec::new(), skipped: Vec::new() };
    for ((name, v), r) in names.iter().zip(&lifted) {
        match r {
            Ok(t) => {
                out.constraints.push((*v, *t));
                out.names.push(name.clone());
            }
            Err(e) => out.skipped.push(format!("{name} ({e})")),
        }
    }
    if out.constraints.len() < 4 {
        return Err(OpError::new(format!(
            "subject {s}: only {} of {} landmarks could be lifted to 3-D on frame {} (at least 4 needed); skipped: {}",
            out.constraints.len(),
            names.len(),
            first.frame,
            out.skipped.join("; ")
        )));
    }
    Ok(out)
}

struct FitStats {
    subject: String,
    frame: u32,
    used: u32,
    skipped: String,
    icp_iterations: u32,
    ffd_iterations: u32,
    inlier_fraction: f64,
    mean_abs_distance: f64,
    constraint_residual_max: f64,
    scale: f64,
    landmark_residual_max: f64,
    folded: u32,
}

/// See [`Op::doc`].
pub struct FitInitial;

impl Op for FitInitial {
    fn name(&self) -> &'static str {
        "fit.initial"
    }
    fn doc(&self) -> &'static str {
        "Registers the generic model's fine level to each subject's first decoded frame (paper §3): the clicked \
         landmarks are lifted to 3-D on the decoded points (local affine fit around the click), a similarity with scale \
         from them (Procrustes; outlier landmarks dropped), rigid trimmed point-to-plane ICP, then the cubic B-spline FFD fit that minimises the \
         squared difference of the model's and the scan's distance functions over the surface and its clones in a narrow \
         band, with the FFD bending energy, a robust (Huber, trimmed) loss, coarse-to-fine lattices, and the landmarks \
         as hard constraints (exact at convergence). Output: each subject's base mesh in correspondence with the generic \
         model, in the camera frame."
    }
    fn version(&self) -> u32 {
        7
    }
    fn params(&self) -> Vec<ParamDecl> {
        let mut p = vec![
            ParamDecl::new(
                "landmark_radius_px",
                ParamTy::Float { min: Some(1.0), max: Some(50.0) },
                3.0,
                "window radius (pixels) of the local fit that lifts a click to 3-D",
            ),
            ParamDecl::new(
                "landmark_min_points",
                ParamTy::Int { min: Some(3), max: None },
                6,
                "fewest decoded points in that window; a click in a hole is skipped (listed in `stats`)",
            ),
            ParamDecl::new(
                "landmark_extrapolation_px",
                ParamTy::Float { min: Some(0.0), max: Some(10.0) },
                1.5,
                "a click just outside the decoded area (a lid margin) is still lifted when a decoded point lies this close (pixels)",
            ),
            ParamDecl::new(
                "exclude_landmarks",
                ParamTy::List(Box::new(ParamTy::Str)),
                toml::Value::Array(Vec::new()),
                "landmark names not to use (e.g. ones clicked badly)",
            ),
            ParamDecl::new(
                "landmark_outlier_mm",
                ParamTy::Float { min: Some(0.1), max: None },
                15.0,
                "a landmark farther than this from its target after the similarity alignment is dropped (worst first, \
                 refitting each time, at least 4 kept) and listed in `stats`",
            ),
            ParamDecl::new(
                "icp_iterations",
                ParamTy::Int { min: Some(0), max: Some(1000) },
                30,
                "rigid ICP iterations after the landmark alignment (0 skips ICP)",
            ),
            ParamDecl::new(
                "icp_trim",
                ParamTy::Float { min: Some(0.1), max: Some(1.0) },
                0.9,
                "fraction of the closest ICP matches kept per iteration",
            ),
            ParamDecl::new(
                "tangential_weight",
                ParamTy::Float { min: Some(0.0), max: None },
                0.003,
                "weight (1/mm^2) of a penalty on the part of each matched surface sample's displacement from the \
                 rigidly aligned model that lies along the scan (tau sum_s |(I - n n^T) u_s|^2 / n): the distance \
                 data and the bending energy leave sliding along the surface free, and without it 6 points less \
                 at the chin's edge moved 1,823 of 7,342 vertices more than 5 mm (tests/graphs/track.toml); \
                 0.003 keeps them within 1.1 mm; 0.01 and up cost issue 5's accuracy (fit.toml p99 1.11 mm); \
                 0 turns it off",
            ),
        ];
        p.extend(ffd_param_decls(4, 10));
        if let Some(l) = p.iter_mut().find(|d| d.name == "levels") {
            l.doc = "lattice levels, cells halved per axis from one to the next while above min_cell_mm: 4 ends \
                     at 5 mm cells across the face (40, 20, 10, 5 mm), fine enough for the lips and the eyelids. \
                     v7; with 3 (10 mm, v6) tests/graphs/fit.toml's mean / p99 distance to the truth was 0.146 / \
                     0.970 mm, with 4 it is 0.105 / 0.769 mm, at about 4x the time (7 -> 29 s for one subject)";
        }
        p
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("model", "mesh", "the generic model's fine level (face.model `fine`)").whole(),
            PortDecl::new("faces", "faces", "its triangles (face.model `fine_faces`)").whole(),
            PortDecl::new("features", "feature_points", "named feature points (face.model `features`)").whole(),
            PortDecl::new("points", "points", "decoded points; the first frame of each subject is fitted"),
            PortDecl::new("landmarks", "landmarks", "feature points clicked on frame 0"),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("mesh", "mesh", "the fitted base mesh per subject (frame 0, camera frame, mm; column `image` when the points carry it)"),
            PortDecl::new("transform", "transform", "the rigid part: generic model frame -> camera frame after ICP"),
            PortDecl::new("stats", "table", "per subject: landmarks used and skipped (with the reason), ICP and FFD iterations, inlier fraction, mean distance, largest constraint residual, scale, largest landmark distance after the alignment, and the number of triangles the FFD turned over (normal more than 90 degrees from the rigidly aligned model's)"),
        ]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn check(&self, params: &Params) -> Vec<(String, String)> {
        let mut out = Vec::new();
        if let Err(e) = ffd_params(params, FitParams::default()) {
            out.push(("min_cell_mm".into(), e.to_string()));
        }
        out
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let model = io::read_mesh(inputs.get("model")?, "model")?;
        let (_, verts) = model
            .iter()
            .next()
            .ok_or_else(|| OpError::new("input `model` is empty (connect face.model's `fine` port)"))?;
        if model.len() > 1 {
            return Err(OpError::new(format!(
                "input `model` holds {} meshes; connect the single generic model (face.model's `fine` port)",
                model.len()
            )));
        }
        let faces = io::read_faces(inputs.get("faces")?, "faces", Some(verts.len()))?;
        io::check_manifold(&faces, "faces")?;
        let feature = read_features(inputs.get("features")?, verts.len())?;
        let scans = read_scans(inputs.get("points")?, "points")?;
        let clicks = read_clicks(inputs.get("landmarks")?)?;
        let (lift, ip, exclude) = initial_params(ctx.params)?;

        let mut meshes = Vec::new();
        let mut transforms = Vec::new();
        let mut stats: Vec<FitStats> = Vec::new();
        for (s, frames) in &scans {
            let first = &frames[0];
            let SubjectConstraints { constraints, names: cname, mut skipped } =
                subject_constraints(s, first, &clicks, &feature, &exclude, &lift)?;
            let scan: Vec<[f64; 3]> = first.points.iter().map(|p| p.xyz).collect();
            let r = fit_initial(verts, &faces, &scan, &constraints, &ip)
                .map_err(|e| OpError::new(format!("subject {s}, frame {}: {e}", first.frame)))?;
            let start = r.rigid_transform.apply_all(verts);
            let folded = crate::register::kernel::fit::folded_triangles(&start, &r.fit.vertices, &faces)
                .map_err(|e| OpError::new(format!("subject {s}: {e}")))?;
            ctx.progress((meshes.len() + 1) as f64 / scans.len() as f64);
            for &(i, d) in &r.rejected {
                skipped.push(format!(
                    "{} ({d:.1} mm from its target after the landmark alignment, over landmark_outlier_mm)",
                    cname[i]
                ));
            }
            stats.push(FitStats {
                subject: s.clone(),
                frame: first.frame,
                used: (constraints.len() - r.rejected.len()) as u32,
                skipped: skipped.join("; "),
                icp_iterations: r.icp_iterations as u32,
                ffd_iterations: r.fit.iterations as u32,
                inlier_fraction: r.fit.inlier_fraction,
                mean_abs_distance: r.fit.mean_abs_distance,
                constraint_residual_max: r.fit.constraint_residual_max,
                scale: r.rigid_transform.scale,
                landmark_residual_max: r.landmark_residual_max,
                folded: folded as u32,
            });
            meshes.push((s.clone(), first.frame, first.image, r.fit.vertices));
            transforms.push((s.clone(), r.rigid_transform));
        }
        let frames: Vec<io::MeshFrame<'_>> =
            meshes.iter().map(|m| io::MeshFrame { subject: &m.0, frame: m.1, vertices: &m.3 }).collect();
        let images: Vec<Option<u32>> = meshes.iter().map(|m| m.2).collect();
        let mesh = tracked_mesh_table(&frames, &images);
        let st = &stats;
        let stats_t = io::table(vec![
            ("subject", io::strings(st.iter().map(|r| r.subject.as_str()))),
            ("frame", io::u32s(st.iter().map(|r| r.frame))),
            ("landmarks_used", io::u32s(st.iter().map(|r| r.used))),
            ("landmarks_skipped", io::strings(st.iter().map(|r| r.skipped.as_str()))),
            ("icp_iterations", io::u32s(st.iter().map(|r| r.icp_iterations))),
            ("ffd_iterations", io::u32s(st.iter().map(|r| r.ffd_iterations))),
            ("inlier_fraction", io::f64s(st.iter().map(|r| r.inlier_fraction))),
            ("mean_abs_distance_mm", io::f64s(st.iter().map(|r| r.mean_abs_distance))),
            ("constraint_residual_max_mm", io::f64s(st.iter().map(|r| r.constraint_residual_max))),
            ("scale", io::f64s(st.iter().map(|r| r.scale))),
            ("landmark_residual_max_mm", io::f64s(st.iter().map(|r| r.landmark_residual_max))),
            ("folded_triangles", io::u32s(st.iter().map(|r| r.folded))),
        ]);
        Ok(Outputs::from([
            ("mesh".into(), mesh),
            ("transform".into(), transform_table(&transforms)),
            ("stats".into(), stats_t),
        ]))
    }
}
