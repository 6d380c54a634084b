//! Arrow adapters of the learning stage. Sequences travel as `features` tables (one
//! row per frame, `values` = 3 x nodes), embeddings as `embedding` tables.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow_array::{ArrayRef, RecordBatch};
use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Params, Partition, PortDecl, RunCtx};
use faer::{Mat, MatRef};

use super::kernel::grbf::{fit_grbf, GrbfParams, SubjectData};
use super::kernel::lle::{lle, EigenSolver, LleParams};
use super::kernel::model::{choose_k_by_model, ModelParams};
use super::kernel::normalize::{normalize, remove_rotation, IDENTITY};
use super::kernel::style::style_svd;
use super::kernel::unify::{unify, Parametrisation, UnifyParams};
use crate::io;
use crate::table::util::{features_rows, features_table};

fn err(e: impl std::fmt::Display) -> OpError {
    OpError::new(e.to_string())
}

/// One subject's sequence: frame numbers, row-major frames x dims values, dims.
pub(crate) type Sequence = (Vec<u32>, Vec<f64>, usize);

/// One subject's embedding: frame numbers and the T x e coordinates.
type SubjectEmbedding = (Vec<u32>, Mat<f64>);

/// Rows of one subject's features sorted by frame, as a row-major matrix.
fn subject_matrix(rows: &[(String, u32, Vec<f64>)], port: &str) -> Result<Sequence, OpError> {
    let mut r: Vec<&(String, u32, Vec<f64>)> = rows.iter().collect();
    r.sort_by_key(|x| x.1);
    let dims = r.first().map(|x| x.2.len()).ok_or_else(|| OpError::new(format!("input `{port}` has no rows")))?;
    let mut data = Vec::with_capacity(r.len() * dims);
    for (i, x) in r.iter().enumerate() {
        if x.2.len() != dims {
            return Err(OpError::new(format!(
                "input `{port}`: frame {} of subject {} has {} values, frame {} has {dims}",
                x.1,
                x.0,
                x.2.len(),
                r[0].1
            )));
        }
        if i > 0 && x.1 == r[i - 1].1 {
            return Err(OpError::new(format!("input `{port}`: frame {} of subject {} appears twice", x.1, x.0)));
        }
        data.extend_from_slice(&x.2);
    }
    Ok((r.iter().map(|x| x.1).collect(), data, dims))
}

/// Groups a features table by subject (sorted).
pub(crate) fn by_subject(batch: &RecordBatch, port: &str) -> Result<BTreeMap<String, Sequence>, OpError> {
    let rows = features_rows(batch)?;
    let mut groups: BTreeMap<String, Vec<(String, u32, Vec<f64>)>> = BTreeMap::new();
    for r in rows {
        groups.entry(r.0.clone()).or_default().push(r);
    }
    groups.into_iter().map(|(s, rows)| Ok((s, subject_matrix(&rows, port)?))).collect()
}

/// An `embedding` table from per-subject coordinates.
pub fn embedding_table(parts: &[(String, Vec<u32>, MatRef<'_, f64>)]) -> RecordBatch {
    let e = parts.first().map(|p| p.2.ncols()).unwrap_or(1);
    let mut subj = Vec::new();
    let mut frames = Vec::new();
    let mut cols: Vec<Vec<f64>> = vec![Vec::new(); e];
    for (s, f, m) in parts {
        for (i, fr) in f.iter().enumerate() {
            subj.push(s.as_str());
            frames.push(*fr);
            for (j, c) in cols.iter_mut().enumerate() {
                c.push(m[(i, j)]);
            }
        }
    }
    let names: Vec<String> = (0..e).map(|j| format!("x{j}")).collect();
    let mut v: Vec<(&str, ArrayRef)> = vec![("subject", io::strings(subj)), ("frame", io::u32s(frames))];
    for (j, c) in cols.into_iter().enumerate() {
        v.push((names[j].as_str(), io::f64s(c)));
    }
    io::table(v)
}

/// Reads an `embedding` table: subject -> (frames, T x e matrix).
pub fn read_embedding(batch: &RecordBatch, port: &str) -> Result<BTreeMap<String, SubjectEmbedding>, OpError> {
    let subj = io::str_column(batch, port, "subject")?;
    let frame = io::u32_column(batch, port, "frame")?;
    let mut e = 0;
    while batch.column_by_name(&format!("x{e}")).is_some() {
        e += 1;
    }
    if e == 0 {
        return Err(OpError::new(format!("input `{port}` has no column x0")));
    }
    let cols: Vec<Vec<f64>> =
        (0..e).map(|j| io::f64_column(batch, port, &format!("x{j}"))).collect::<Result<_, _>>()?;
    let mut idx: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (i, s) in subj.iter().enumerate() {
        idx.entry(s.clone()).or_default().push(i);
    }
    let mut out = BTreeMap::new();
    for (s, mut rows) in idx {
        rows.sort_by_key(|&i| frame[i]);
        let m = Mat::from_fn(rows.len(), e, |r, c| cols[c][rows[r]]);
        out.insert(s, (rows.iter().map(|&i| frame[i]).collect(), m));
    }
    Ok(out)
}

/// See [`Op::doc`].
pub struct Normalize;

impl Op for Normalize {
    fn name(&self) -> &'static str {
        "normalize"
    }
    fn doc(&self) -> &'static str {
        "Normalises each subject's tracked sequence (paper §5.2): the base geometry is frame 0; every frame has its \
         centroid (mean of all nodes) removed and is divided by the base face size (RMS distance of the base nodes from \
         their centroid). Outputs the normalised global positions (for §5.1 morphing), the displacements from the \
         normalised base (for §5.2 transfer), and the scale and per-frame centroids so the normalisation can be undone. \
         With rigid = true (not in the paper) each frame's head rotation relative to frame 0 (Kabsch over all nodes) \
         is removed first and kept in columns r00 .. r22 of `scale`, so the model sees expression only and synthesis \
         puts the rotation back."
    }
    fn version(&self) -> u32 {
        2
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![ParamDecl::new(
            "rigid",
            ParamTy::Bool,
            false,
            "remove each frame's rigid head rotation (kept in `scale`) before normalising",
        )]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("mesh", "mesh", "tracked mesh sequence (one subject per partition)")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("positions", "features", "normalised positions per frame (x0 y0 z0 x1 ...)"),
            PortDecl::new("displacements", "features", "normalised displacements from frame 0"),
            PortDecl::new("scale", "normalization", "face size and centroid per frame"),
        ]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let rigid = ctx.params.bool("rigid")?;
        let seq = io::read_mesh(inputs.get("mesh")?, "mesh")?;
        let mut rot: Vec<[[f64; 3]; 3]> = Vec::new();
        let mut pos_rows = Vec::new();
        let mut disp_rows = Vec::new();
        let (mut ss, mut sf, mut sc, mut cx, mut cy, mut cz) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        type Frames<'a> = Vec<(u32, &'a Vec<[f64; 3]>)>;
        let mut subjects: BTreeMap<&str, Frames<'_>> = BTreeMap::new();
        for ((s, f), v) in &seq {
            subjects.entry(s.as_str()).or_default().push((*f, v));
        }
        for (s, frames) in subjects {
            let n = frames[0].1.len();
            if let Some((f, v)) = frames.iter().find(|(_, v)| v.len() != n) {
                return Err(OpError::new(format!("subject {s}: frame {f} has {} vertices, frame 0 has {n}", v.len())));
            }
            let mut data: Vec<f64> = frames.iter().flat_map(|(_, v)| v.iter().flatten().copied()).collect();
            if rigid {
                let (flat, r) = remove_rotation(&data, frames.len(), 3 * n)
                    .map_err(|e| OpError::new(format!("subject {s}: {e}")))?;
                data = flat;
                rot.extend(r);
            } else {
                rot.extend(std::iter::repeat_n(IDENTITY, frames.len()));
            }
            let nz = normalize(&data, frames.len(), 3 * n).map_err(|e| OpError::new(format!("subject {s}: {e}")))?;
            for (i, (f, _)) in frames.iter().enumerate() {
                let r = i * 3 * n..(i + 1) * 3 * n;
                pos_rows.push((s.to_string(), *f, nz.positions[r.clone()].to_vec()));
                disp_rows.push((s.to_string(), *f, nz.displacements[r].to_vec()));
                ss.push(s.to_string());
                sf.push(*f);
                sc.push(nz.scale);
                cx.push(nz.centroids[3 * i]);
                cy.push(nz.centroids[3 * i + 1]);
                cz.push(nz.centroids[3 * i + 2]);
            }
        }
        let mut out = Outputs::new();
        out.insert("positions".into(), features_table(&pos_rows));
        out.insert("displacements".into(), features_table(&disp_rows));
        out.insert(
            "scale".into(),
            io::table(vec![
                ("subject", io::strings(&ss)),
                ("frame", io::u32s(sf)),
                ("scale", io::f64s(sc)),
                ("cx", io::f64s(cx)),
                ("cy", io::f64s(cy)),
                ("cz", io::f64s(cz)),
                ("r00", io::f64s(rot.iter().map(|r| r[0][0]))),
                ("r01", io::f64s(rot.iter().map(|r| r[0][1]))),
                ("r02", io::f64s(rot.iter().map(|r| r[0][2]))),
                ("r10", io::f64s(rot.iter().map(|r| r[1][0]))),
                ("r11", io::f64s(rot.iter().map(|r| r[1][1]))),
                ("r12", io::f64s(rot.iter().map(|r| r[1][2]))),
                ("r20", io::f64s(rot.iter().map(|r| r[2][0]))),
                ("r21", io::f64s(rot.iter().map(|r| r[2][1]))),
                ("r22", io::f64s(rot.iter().map(|r| r[2][2]))),
            ]),
        );
        Ok(out)
    }
}

fn lle_params(p: &Params) -> Result<LleParams, OpError> {
    let solver = match p.str("solver")? {
        "dense" => EigenSolver::Dense,
        "sparse" => EigenSolver::Sparse,
        _ => EigenSolver::Auto,
    };
    Ok(LleParams {
        n_components: p.usize("components")?,
        reg: p.f64("reg")?,
        solver,
        dense_max_frames: p.usize("dense_max_frames")?,
        ..LleParams::default()
    })
}

/// See [`Op::doc`].
pub struct EmbedLle;

impl Op for EmbedLle {
    fn name(&self) -> &'static str {
        "embed.lle"
    }
    fn doc(&self) -> &'static str {
        "Locally linear embedding (Roweis and Saul 2000) of each subject's sequence, as scikit-learn's \
         LocallyLinearEmbedding(method=\"standard\"): k nearest frames, reconstruction weights with reg x trace added \
         to the local Gram matrix, embedding from the bottom eigenvectors of (I - W)^T (I - W) without the constant \
         one (unit-norm, sign fixed so each column's largest entry is positive). A dense eigensolver up to \
         `dense_max_frames`, a sparse shift-invert subspace iteration beyond. `k = \"auto\"` picks, within \
         `k_range`, the k whose fitted generative model (unify, GRBF) reconstructs the sequence best (paper §4.1)."
    }
    fn version(&self) -> u32 {
        // 3: `k = "auto"` scores with manifold.unify v2's whitened mean.
        3
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::new(
                "k",
                ParamTy::OneOf(vec![ParamTy::Int { min: Some(1), max: None }, ParamTy::Choice(vec!["auto"])]),
                8,
                "neighbours per frame, or \"auto\"",
            ),
            ParamDecl::new(
                "k_range",
                ParamTy::List(Box::new(ParamTy::Int { min: Some(2), max: None })),
                toml::Value::Array(vec![4.into(), 16.into()]),
                "[min, max] of the candidates for k = \"auto\" (inclusive)",
            ),
            ParamDecl::new(
                "components",
                ParamTy::Int { min: Some(1), max: Some(64) },
                3,
                "embedding dimension e (Fig. 6 uses 3)",
            ),
            ParamDecl::new(
                "reg",
                ParamTy::Float { min: Some(0.0), max: None },
                1e-3,
                "regularisation: reg x trace(C) added to each local Gram matrix",
            ),
            ParamDecl::new("solver", ParamTy::Choice(vec!["auto", "dense", "sparse"]), "auto", "eigensolver"),
            ParamDecl::new(
                "dense_max_frames",
                ParamTy::Int { min: Some(1), max: None },
                200,
                "with solver = \"auto\": dense up to this many frames (measured crossover), sparse beyond",
            ),
        ]
    }
    fn check(&self, p: &Params) -> Vec<(String, String)> {
        match p.get("k_range") {
            Some(toml::Value::Array(a)) if a.len() != 2 => vec![("k_range".into(), "give [min, max]".into())],
            Some(toml::Value::Array(a)) if a[0].as_integer() > a[1].as_integer() => {
                vec![("k_range".into(), "min is larger than max".into())]
            }
            _ => Vec::new(),
        }
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("features", "features", "per-frame vectors of one subject (e.g. normalize's displacements)")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("embedding", "embedding", "coordinates x0..x{e-1} per frame"),
            PortDecl::new("k", "table", "the k used (and, for k = \"auto\", every candidate's model error)"),
        ]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let groups = by_subject(inputs.get("features")?, "features")?;
        let lp = lle_params(ctx.params)?;
        let mut parts = Vec::new();
        let (mut ks, mut kk, mut ke, mut kc) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (s, (frames, data, dims)) in &groups {
            let t = frames.len();
            let k = match ctx.params.get("k") {
                Some(toml::Value::Integer(k)) => {
                    let k = *k as usize;
                    if k >= t {
                        return Err(OpError::new(format!(
                            "subject {s}: k = {k} neighbours needs more than {k} frames; the sequence has {t}"
                        )));
                    }
                    k
                }
                _ => {
                    let range: Vec<usize> = ctx.params.parse_one("k_range")?;
                    let cands: Vec<usize> = (range[0]..=range[1]).filter(|&k| k < t).collect();
                    if cands.is_empty() {
                        return Err(OpError::new(format!("subject {s}: no k in k_range is below the {t} frames")));
                    }
                    let (k, table) = choose_k_by_model(data, t, *dims, &cands, &lp, &ModelParams::default())
                        .map_err(|e| OpError::new(format!("subject {s}: k = auto: {e}")))?;
                    for (c, e) in table {
                        ks.push(s.clone());
                        kk.push(c as u32);
                        ke.push(e);
                        kc.push(c == k);
                    }
                    k
                }
            };
            if ks.last() != Some(s) {
                ks.push(s.clone());
                kk.push(k as u32);
                ke.push(f64::NAN);
                kc.push(true);
            }
            let emb = lle(data, t, *dims, &LleParams { n_neighbors: k, ..lp })
                .map_err(|e| OpError::new(format!("subject {s}: {e}")))?;
            parts.push((s.clone(), frames.clone(), emb.coords));
        }
        let refs: Vec<(String, Vec<u32>, MatRef<'_, f64>)> =
            parts.iter().map(|(s, f, m)| (s.clone(), f.clone(), m.as_ref())).collect();
        let mut out = Outputs::new();
        out.insert("embedding".into(), embedding_table(&refs));
        let ke: Vec<f64> = ke.into_iter().map(|x: f64| if x.is_finite() { x } else { -1.0 }).collect();
        out.insert(
            "k".into(),
            io::table(vec![
                ("subject", io::strings(&ks)),
                ("k", io::u32s(kk)),
                ("model_error", io::f64s(ke)),
                ("chosen", Arc::new(arrow_array::BooleanArray::from(kc)) as ArrayRef),
            ]),
        );
        Ok(out)
    }
}

fn unify_params(p: &Params) -> Result<UnifyParams, OpError> {
    Ok(UnifyParams {
        samples: p.usize("samples")?,
        parametrisation: if p.str("parametrisation")? == "chord" {
            Parametrisation::ChordLength
        } else {
            Parametrisation::FrameIndex
        },
        warp_lambda: p.f64("warp_lambda")?,
        max_iterations: p.usize("max_iterations")?,
        tolerance: p.f64("tolerance")?,
        reference: 0,
    })
}

/// See [`Op::doc`].
pub struct ManifoldUnify;

impl Op for ManifoldUnify {
    fn name(&self) -> &'static str {
        "manifold.unify"
    }
    fn doc(&self) -> &'static str {
        "Unifies the subjects' embedded manifolds (paper §4.1): a natural cubic spline through each subject's points with \
         the parameter normalised to [0, 1], resampling at equal intervals, normalisation to unit RMS radius, sign and \
         rotation alignment to the first subject (orthogonal Procrustes with reflection), then the mean manifold by \
         iterated regularised thin-plate-spline warping of every curve to the mean (after Chui and Rangarajan), the mean \
         given back its first covariance after every step so that it cannot collapse onto its dominant direction \
         (version 1 only rescaled it, and on tracked sequences the unified manifold became a line). Outputs every frame's unified \
         coordinates and the mean manifold samples (subject `mean`)."
    }
    fn version(&self) -> u32 {
        2
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::new(
                "samples",
                ParamTy::Int { min: Some(4), max: Some(100_000) },
                100,
                "equal-interval samples per curve",
            ),
            ParamDecl::new(
                "parametrisation",
                ParamTy::Choice(vec!["frame", "chord"]),
                "frame",
                "curve parameter: frame index / (T - 1) (the paper: same start and end) or normalised chord length",
            ),
            ParamDecl::new(
                "warp_lambda",
                ParamTy::Float { min: Some(0.0), max: None },
                0.01,
                "TPS bending regulariser of the warps",
            ),
            ParamDecl::new("max_iterations", ParamTy::Int { min: Some(1), max: None }, 200, "mean-manifold iterations"),
            ParamDecl::new(
                "tolerance",
                ParamTy::Float { min: Some(0.0), max: None },
                1e-7,
                "stop when the mean moves less (RMS)",
            ),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("embedding", "embedding", "every subject's embedding")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("unified", "embedding", "every frame's coordinates on the unified manifold"),
            PortDecl::new("mean", "embedding", "the mean manifold samples (subject `mean`, frame = sample)"),
        ]
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let emb = read_embedding(inputs.get("embedding")?, "embedding")?;
        let mats: Vec<MatRef<'_, f64>> = emb.values().map(|(_, m)| m.as_ref()).collect();
        let u = unify(&mats, &unify_params(ctx.params)?).map_err(err)?;
        let parts: Vec<(String, Vec<u32>, MatRef<'_, f64>)> =
            emb.iter().zip(&u.subjects).map(|((s, (f, _)), m)| (s.clone(), f.clone(), m.unified.as_ref())).collect();
        let mut out = Outputs::new();
        out.insert("unified".into(), embedding_table(&parts));
        let m = u.mean.len() / u.dim;
        let mean = MatRef::from_row_major_slice(&u.mean, m, u.dim);
        out.insert("mean".into(), embedding_table(&[("mean".to_string(), (0..m as u32).collect(), mean)]));
        Ok(out)
    }
}

/// See [`Op::doc`].
pub struct FitGrbf;

impl Op for FitGrbf {
    fn name(&self) -> &'static str {
        "fit.grbf"
    }
    fn doc(&self) -> &'static str {
        "Fits each subject's nonlinear mapping from the unified manifold to its motion (paper §4.2, eq. 2): N centres \
         evenly spaced along the mean manifold, thin-plate basis r^2 log r with a linear polynomial tail, regulariser \
         lambda, one factorisation shared by all d outputs. B^s has d rows and N + e + 1 columns (basis, constant, \
         linear terms)."
    }
    fn version(&self) -> u32 {
        2
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::new("centres", ParamTy::Int { min: Some(1), max: Some(10_000) }, 30, "number of GRBF centres N"),
            ParamDecl::new("lambda", ParamTy::Float { min: Some(0.0), max: None }, 1e-6, "regularisation"),
            ParamDecl::new(
                "samples",
                ParamTy::Int { min: Some(4), max: None },
                100,
                "samples of the mean manifold spline (as manifold.unify)",
            ),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("unified", "embedding", "unified coordinates of every frame"),
            PortDecl::new("mean", "embedding", "mean manifold samples"),
            PortDecl::new(
                "features",
                "features",
                "the motion to map to (e.g. normalize's displacements), every subject",
            ),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("coefficients", "grbf", "B^s: one row per output dimension per subject"),
            PortDecl::new("centres", "embedding", "the GRBF centres (subject `centres`)"),
        ]
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let unified = read_embedding(inputs.get("unified")?, "unified")?;
        let mean = read_embedding(inputs.get("mean")?, "mean")?;
        let (_, mean) = mean.into_iter().next().ok_or_else(|| OpError::new("input `mean` is empty"))?.1.clone();
        let motion = by_subject(inputs.get("features")?, "features")?;
        let e = mean.ncols();
        let n = ctx.params.usize("centres")?;
        let m = mean.nrows();
        let mean_rm: Vec<f64> = (0..m).flat_map(|i| (0..e).map(move |j| (i, j))).map(|(i, j)| mean[(i, j)]).collect();
        let spline = super::kernel::spline::CubicSpline::new(
            &(0..m).map(|i| i as f64 / (m - 1).max(1) as f64).collect::<Vec<_>>(),
            &mean_rm,
            e,
        )
        .map_err(err)?;
        let params: Vec<f64> = if n == 1 { vec![0.5] } else { (0..n).map(|i| i as f64 / (n - 1) as f64).collect() };
        let centres = spline.eval_many(&params);
        let mut subjects = Vec::new();
        let mut names = Vec::new();
        let mut dims = None;
        for (s, (frames, coords)) in &unified {
            let (mf, data, d) =
                motion.get(s).ok_or_else(|| OpError::new(format!("input `features` has no subject {s}")))?;
            if mf != frames {
                return Err(OpError::new(format!("subject {s}: `features` and `unified` have different frames")));
            }
            if dims.is_some_and(|x| x != *d) {
                return Err(OpError::new(format!(
                    "subject {s}: {d} values per frame, other subjects have {}",
                    dims.unwrap_or(0)
                )));
            }
            dims = Some(*d);
            subjects.push(SubjectData { coords: coords.as_ref(), motion: data.as_slice() });
            names.push(s.clone());
        }
        let d = dims.ok_or_else(|| OpError::new("no subjects"))?;
        let gp = GrbfParams { centres: n, lambda: ctx.params.f64("lambda")?, ..GrbfParams::default() };
        let bs = fit_grbf(&centres, e, &subjects, d, &gp).map_err(err)?;
        let mut subj = Vec::new();
        let mut row = Vec::new();
        let mut vals = Vec::new();
        for (s, b) in names.iter().zip(&bs) {
            for r in 0..b.nrows() {
                subj.push(s.as_str());
                row.push(r as u32);
                vals.push((0..b.ncols()).map(|c| b[(r, c)]).collect::<Vec<f64>>());
            }
        }
        let mut out = Outputs::new();
        out.insert(
            "coefficients".into(),
            io::table(vec![("subject", io::strings(subj)), ("row", io::u32s(row)), ("values", io::list_f64(&vals))]),
        );
        let cm = MatRef::from_row_major_slice(&centres, n, e);
        out.insert("centres".into(), embedding_table(&[("centres".to_string(), (0..n as u32).collect(), cm)]));
        Ok(out)
    }
}

/// Reads `grbf` coefficients: subject -> B^s (d x n).
pub fn read_coefficients(batch: &RecordBatch, port: &str) -> Result<BTreeMap<String, Mat<f64>>, OpError> {
    let subj = io::str_column(batch, port, "subject")?;
    let row = io::u32_column(batch, port, "row")?;
    let vals = io::read_list_f64(batch, port, "values")?;
    let mut rows: BTreeMap<String, Vec<(u32, usize)>> = BTreeMap::new();
    for (i, s) in subj.iter().enumerate() {
        rows.entry(s.clone()).or_default().push((row[i], i));
    }
    let mut out = BTreeMap::new();
    for (s, mut r) in rows {
        r.sort();
        let n = vals[r[0].1].len();
        if r.iter().any(|(_, i)| vals[*i].len() != n) {
            return Err(OpError::new(format!("input `{port}`: subject {s} has rows of different lengths")));
        }
        out.insert(s, Mat::from_fn(r.len(), n, |a, b| vals[r[a].1][b]));
    }
    Ok(out)
}

/// See [`Op::doc`].
pub struct StyleSvd;

impl Op for StyleSvd {
    fn name(&self) -> &'static str {
        "style.svd"
    }
    fn doc(&self) -> &'static str {
        "Separates style (paper §4.2, eq. 3-4): stacks vec(B^1) .. vec(B^K) into a matrix, takes its thin SVD B = U S \
         V^T; the style vectors b^s are the rows of V (first J columns), the tensor A = U S (d x N x J). With J = K every \
         B^s is reproduced to rounding; with J < K the per-subject relative error is reported."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![ParamDecl::new(
            "components",
            ParamTy::Int { min: Some(0), max: None },
            0,
            "J, the style dimension (0: all K subjects)",
        )]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("coefficients", "grbf", "every subject's B^s")]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("styles", "style_vectors", "b^s per subject, with the relative reconstruction error of B^s"),
            PortDecl::new("tensor", "style_tensor", "A: one row per component j, vec(A_j) column-major (d x n)"),
            PortDecl::new("spectrum", "table", "singular values of the stacked mappings"),
        ]
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let bs = read_coefficients(inputs.get("coefficients")?, "coefficients")?;
        let k = bs.len();
        let j = match ctx.params.usize("components")? {
            0 => k,
            j if j > k => {
                return Err(OpError::new(format!("parameter `components` = {j} is more than the {k} subjects")));
            }
            j => j,
        };
        let refs: Vec<MatRef<'_, f64>> = bs.values().map(|m| m.as_ref()).collect();
        let sm = style_svd(&refs, j).map_err(err)?;
        let names: Vec<&String> = bs.keys().collect();
        let styles: Vec<Vec<f64>> = (0..k).map(|s| sm.style(s)).collect();
        let mut out = Outputs::new();
        out.insert(
            "styles".into(),
            io::table(vec![
                ("subject", io::strings(names.iter().map(|s| s.as_str()))),
                ("values", io::list_f64(&styles)),
                ("relative_error", io::f64s(sm.relative_errors.clone())),
            ]),
        );
        let comps: Vec<Vec<f64>> =
            (0..j).map(|c| (0..sm.tensor.nrows()).map(|r| sm.tensor[(r, c)]).collect()).collect();
        out.insert(
            "tensor".into(),
            io::table(vec![
                ("component", io::u32s(0..j as u32)),
                ("rows", io::u32s(std::iter::repeat_n(sm.rows as u32, j))),
                ("cols", io::u32s(std::iter::repeat_n(sm.cols as u32, j))),
                ("values", io::list_f64(&comps)),
            ]),
        );
        out.insert(
            "spectrum".into(),
            io::table(vec![
                ("component", io::u32s(0..sm.singular_values.len() as u32)),
                ("singular_value", io::f64s(sm.singular_values.clone())),
            ]),
        );
        Ok(out)
    }
}
