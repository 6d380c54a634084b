//! `synth.morph` and `synth.transfer`: Arrow adapters over the synthesis kernels.

use std::collections::BTreeMap;

use arrow_array::RecordBatch;
use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Params, Partition, PortDecl, RunCtx};
use faer::Mat;

use super::kernel::{
    heaviest, morph, tau, transfer, transfer_copy, Generator, MorphTiming, Rotation, Source, Track, TransferParams,
    IDENTITY,
};
use crate::io::{self, MeshFrame};
use crate::learn::op::{by_subject, read_embedding};

fn err(e: impl std::fmt::Display) -> OpError {
    OpError::new(e.to_string())
}

/// The learned model read from `style.svd`'s tensor and `fit.grbf`'s centres.
struct ModelTables {
    tensor: Mat<f64>,
    rows: usize,
    cols: usize,
    centres: Vec<f64>,
    dim: usize,
}

impl ModelTables {
    fn generator(&self) -> Generator<'_> {
        Generator {
            tensor: self.tensor.as_ref(),
            rows: self.rows,
            cols: self.cols,
            centres: &self.centres,
            dim: self.dim,
        }
    }
}

fn read_tensor(batch: &RecordBatch, port: &str) -> Result<(Mat<f64>, usize, usize), OpError> {
    let comp = io::u32_column(batch, port, "component")?;
    let rows = io::u32_column(batch, port, "rows")?;
    let cols = io::u32_column(batch, port, "cols")?;
    let vals = io::read_list_f64(batch, port, "values")?;
    if comp.is_empty() {
        return Err(OpError::new(format!("input `{port}` has no components")));
    }
    let (d, n) = (rows[0] as usize, cols[0] as usize);
    let mut order: Vec<usize> = (0..comp.len()).collect();
    order.sort_by_key(|&i| comp[i]);
    for (j, &i) in order.iter().enumerate() {
        if comp[i] as usize != j {
            return Err(OpError::new(format!("input `{port}`: components must be 0..J once each, found {}", comp[i])));
        }
        if rows[i] as usize != d || cols[i] as usize != n || vals[i].len() != d * n {
            return Err(OpError::new(format!(
                "input `{port}`: component {j} has {} values for {} x {}, component 0 is {d} x {n}",
                vals[i].len(),
                rows[i],
                cols[i]
            )));
        }
    }
    Ok((Mat::from_fn(d * n, order.len(), |r, j| vals[order[j]][r]), d, n))
}

fn read_styles(batch: &RecordBatch, port: &str) -> Result<BTreeMap<String, Vec<f64>>, OpError> {
    let s = io::str_column(batch, port, "subject")?;
    let v = io::read_list_f64(batch, port, "values")?;
    let mut out = BTreeMap::new();
    for (s, v) in s.into_iter().zip(v) {
        if out.insert(s.clone(), v).is_some() {
            return Err(OpError::new(format!("input `{port}`: subject {s} has two style vectors")));
        }
    }
    Ok(out)
}

fn read_model(inputs: &Inputs) -> Result<ModelTables, OpError> {
    let (tensor, rows, cols) = read_tensor(inputs.get("tensor")?, "tensor")?;
    let centres = read_embedding(inputs.get("centres")?, "centres")?;
    let (_, c) = centres.into_values().next().ok_or_else(|| OpError::new("input `centres` is empty"))?;
    let (nc, dim) = c.shape();
    if cols != nc + dim + 1 {
        return Err(OpError::new(format!(
            "inputs `tensor` and `centres` disagree: the tensor has {cols} columns per row, {nc} centres in {dim} \
             dimensions need {}",
            nc + dim + 1
        )));
    }
    let centres: Vec<f64> = (0..nc).flat_map(|i| (0..dim).map(move |j| (i, j))).map(|(i, j)| c[(i, j)]).collect();
    Ok(ModelTables { tensor, rows, cols, centres, dim })
}

/// One subject's normalisation: face size, and the centroid and head rotation of
/// every frame.
type Scale = (f64, Vec<(u32, [f64; 3], Rotation)>);

/// Per subject: face size and centroids from a `normalization` table.
fn read_scale(batch: &RecordBatch, port: &str) -> Result<BTreeMap<String, Scale>, OpError> {
    let s = io::str_column(batch, port, "subject")?;
    let f = io::u32_column(batch, port, "frame")?;
    let sc = io::f64_column(batch, port, "scale")?;
    let c: Vec<Vec<f64>> =
        ["cx", "cy", "cz"].iter().map(|n| io::f64_column(batch, port, n)).collect::<Result<_, _>>()?;
    // Rotation columns r00 .. r22 (normalize with rigid = true); identities without them.
    let names = ["r00", "r01", "r02", "r10", "r11", "r12", "r20", "r21", "r22"];
    let rot: Option<Vec<Vec<f64>>> = if batch.column_by_name("r00").is_some() {
        Some(names.iter().map(|n| io::f64_column(batch, port, n)).collect::<Result<_, _>>()?)
    } else {
        None
    };
    let mut out: BTreeMap<String, Scale> = BTreeMap::new();
    for i in 0..s.len() {
        let e = out.entry(s[i].clone()).or_insert((sc[i], Vec::new()));
        let r = match &rot {
            Some(r) => [[r[0][i], r[1][i], r[2][i]], [r[3][i], r[4][i], r[5][i]], [r[6][i], r[7][i], r[8][i]]],
            None => IDENTITY,
        };
        e.1.push((f[i], [c[0][i], c[1][i], c[2][i]], r));
    }
    for v in out.values_mut() {
        v.1.sort_by_key(|x| x.0);
    }
    Ok(out)
}

/// Every subject's track: unified coordinates (when `unified` is given) joined with its
/// normalisation by frame number.
fn read_tracks(unified: Option<&RecordBatch>, scale: &RecordBatch) -> Result<BTreeMap<String, Track>, OpError> {
    let sc = read_scale(scale, "scale")?;
    let emb = match unified {
        Some(u) => Some(read_embedding(u, "unified")?),
        None => None,
    };
    let mut out = BTreeMap::new();
    for (s, (size, cs)) in sc {
        let frames: Vec<u32> = cs.iter().map(|x| x.0).collect();
        let coords = match &emb {
            Some(e) => {
                let Some((uf, m)) = e.get(&s) else { continue };
                if uf != &frames {
                    return Err(OpError::new(format!(
                        "subject {s}: inputs `unified` and `scale` have different frames ({} and {})",
                        uf.len(),
                        frames.len()
                    )));
                }
                m.clone()
            }
            None => Mat::zeros(frames.len(), 0),
        };
        let track = Track {
            coords,
            scale: size,
            centroids: cs.iter().map(|x| x.1).collect(),
            rotations: cs.iter().map(|x| x.2).collect(),
        };
        track.check(&format!("subject {s}")).map_err(err)?;
        out.insert(s, track);
    }
    Ok(out)
}

fn lookup<'a, T>(map: &'a BTreeMap<String, T>, s: &str, port: &str) -> Result<&'a T, OpError> {
    map.get(s).ok_or_else(|| {
        OpError::new(format!(
            "input `{port}` has no subject `{s}` (it has: {})",
            map.keys().cloned().collect::<Vec<_>>().join(", ")
        ))
    })
}

fn mesh_output(seqs: &[(String, Vec<Vec<[f64; 3]>>)]) -> RecordBatch {
    let frames: Vec<MeshFrame<'_>> = seqs
        .iter()
        .flat_map(|(s, fs)| {
            fs.iter().enumerate().map(move |(i, v)| MeshFrame { subject: s, frame: i as u32, vertices: v })
        })
        .collect();
    io::mesh_table(&frames)
}

fn model_ports() -> Vec<PortDecl> {
    vec![
        PortDecl::new("tensor", "style_tensor", "style.svd's tensor A").whole(),
        PortDecl::new("styles", "style_vectors", "style.svd's style vectors b^s").whole(),
        PortDecl::new("centres", "embedding", "fit.grbf's centres").whole(),
        PortDecl::new("unified", "embedding", "manifold.unify's coordinates of every frame (they drive time)").whole(),
        PortDecl::new("scale", "normalization", "normalize's face size and centroids of every subject").whole(),
    ]
}

/// See [`Op::doc`].
pub struct SynthMorph;

impl SynthMorph {
    fn alphas(p: &Params) -> Result<Vec<f64>, OpError> {
        let a: Vec<f64> = p.parse_one("alphas")?;
        if a.is_empty() {
            return Err(OpError::new("parameter `alphas`: give at least one value"));
        }
        Ok(a)
    }
}

/// A morph weight as a subject-name suffix (`0.25`, `1`).
fn alpha_label(a: f64) -> String {
    let s = format!("{:.4}", a);
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s.is_empty() || s == "-" {
        "0".into()
    } else {
        s.into()
    }
}

impl Op for SynthMorph {
    fn name(&self) -> &'static str {
        "synth.morph"
    }
    fn doc(&self) -> &'static str {
        "Style morphing (paper §5.1, eq. 5) with a model learned from normalize's positions: frame t has the style \
         b = a b1 + (1 - a) b2 of subjects `from` (a = 1) and `to` (a = 0), the unified coordinates of the chosen \
         timing, and is denormalised with the blended face size and centroid, so a morph moves geometry and \
         expression together; with timing = \"blend\" a = 1 gives back `from`'s sequence and a = 0 `to`'s (each \
         with its own timing). One output sequence per value of `alphas` (subject `FROM-TO@A`), or with schedule = \"ramp\" one sequence (`FROM-TO@ramp`) whose a goes \
         linearly from the first to the last value over time (dynamic morphing). Sequences have `from`'s frame count \
         unless `frames` says otherwise; the other subject is read at the same normalised time."
    }
    fn version(&self) -> u32 {
        3
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::required("from", ParamTy::Str, "subject whose style has weight a"),
            ParamDecl::required("to", ParamTy::Str, "subject whose style has weight 1 - a"),
            ParamDecl::new(
                "alphas",
                ParamTy::List(Box::new(ParamTy::Float { min: None, max: None })),
                toml::Value::Array(vec![0.0.into(), 0.25.into(), 0.5.into(), 0.75.into(), 1.0.into()]),
                "the weights a (values outside [0, 1] extrapolate)",
            ),
            ParamDecl::new(
                "schedule",
                ParamTy::Choice(vec!["fixed", "ramp"]),
                "fixed",
                "fixed: one sequence per value of `alphas`; ramp: one sequence, a from the first to the last value",
            ),
            ParamDecl::new(
                "timing",
                ParamTy::Choice(vec!["from", "to", "blend"]),
                "from",
                "unified coordinates that drive time: `from`'s or `to`'s (every sequence at the same points of the \
                 manifold), or blended with a (a = 1 and a = 0 then reproduce each subject with its own timing; \
                 in between the blend can leave the manifold, where the mapping extrapolates)",
            ),
            ParamDecl::new(
                "frames",
                ParamTy::Int { min: Some(0), max: Some(100_000) },
                0,
                "output frames (0: as many as `from` has)",
            ),
        ]
    }
    fn check(&self, p: &Params) -> Vec<(String, String)> {
        let mut out = Vec::new();
        if let Err(e) = Self::alphas(p) {
            out.push(("alphas".into(), e.message));
        }
        if let (Ok(a), Ok(b)) = (p.str("from"), p.str("to")) {
            if a == b {
                out.push(("to".into(), format!("`from` and `to` are both `{a}`: a morph needs two subjects")));
            }
        }
        out
    }
    fn inputs(&self) -> Vec<PortDecl> {
        model_ports()
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("mesh", "mesh", "the morphed sequences (subject FROM-TO@A or FROM-TO@ramp)"),
            PortDecl::new("alpha", "table", "subject, frame, alpha: the weight a of every output frame"),
        ]
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let p = ctx.params;
        let model = read_model(inputs)?;
        let styles = read_styles(inputs.get("styles")?, "styles")?;
        let tracks = read_tracks(Some(inputs.get("unified")?), inputs.get("scale")?)?;
        let (from, to) = (p.str("from")?, p.str("to")?);
        let b = [lookup(&styles, from, "styles")?.as_slice(), lookup(&styles, to, "styles")?.as_slice()];
        let tr = [lookup(&tracks, from, "unified")?, lookup(&tracks, to, "unified")?];
        let timing = match p.str("timing")? {
            "to" => MorphTiming::Second,
            "blend" => MorphTiming::Blend,
            _ => MorphTiming::First,
        };
        let n = match p.usize("frames")? {
            0 => tr[0].frames(),
            n => n,
        };
        let alphas = Self::alphas(p)?;
        let runs: Vec<(String, Vec<f64>)> = if p.str("schedule")? == "ramp" {
            let (a0, a1) = (alphas[0], alphas[alphas.len() - 1]);
            vec![(format!("{from}-{to}@ramp"), (0..n).map(|f| a0 + (a1 - a0) * tau(f, n)).collect())]
        } else {
            alphas.iter().map(|&a| (format!("{from}-{to}@{}", alpha_label(a)), vec![a; n])).collect()
        };
        let mut names = std::collections::BTreeSet::new();
        for (name, _) in &runs {
            if !names.insert(name.clone()) {
                return Err(OpError::new(format!("parameter `alphas`: two values give the same sequence `{name}`")));
            }
        }
        let g = model.generator();
        let mut seqs = Vec::new();
        let (mut subj, mut frame, mut alpha) = (Vec::new(), Vec::new(), Vec::new());
        for (k, (name, a)) in runs.iter().enumerate() {
            let frames = morph(&g, b, tr, a, timing).map_err(|e| OpError::new(format!("sequence {name}: {e}")))?;
            for (f, x) in a.iter().enumerate() {
                subj.push(name.clone());
                frame.push(f as u32);
                alpha.push(*x);
            }
            seqs.push((name.clone(), frames));
            ctx.progress((k + 1) as f64 / runs.len() as f64);
        }
        Ok(Outputs::from([
            ("mesh".into(), mesh_output(&seqs)),
            (
                "alpha".into(),
                io::table(vec![
                    ("subject", io::strings(&subj)),
                    ("frame", io::u32s(frame)),
                    ("alpha", io::f64s(alpha)),
                ]),
            ),
        ]))
    }
}

/// See [`Op::doc`].
pub struct SynthTransfer;

/// A transferred style as written in the graph: a subject, or weights per subject.
fn style_weights(p: &Params) -> Result<Vec<(String, f64)>, OpError> {
    match p.get("style") {
        Some(toml::Value::String(s)) => Ok(vec![(s.clone(), 1.0)]),
        Some(toml::Value::Table(t)) => {
            if t.is_empty() {
                return Err(OpError::new("parameter `style`: give at least one subject and its weight"));
            }
            t.iter()
                .map(|(s, v)| {
                    let w = v.as_float().or_else(|| v.as_integer().map(|i| i as f64)).ok_or_else(|| {
                        OpError::new(format!("parameter `style`: the weight of `{s}` must be a number"))
                    })?;
                    if !w.is_finite() {
                        return Err(OpError::new(format!("parameter `style`: the weight of `{s}` must be finite")));
                    }
                    Ok((s.clone(), w))
                })
                .collect()
        }
        _ => {
            Err(OpError::new("parameter `style`: a subject name, or a table of weights such as { s1 = 0.5, s2 = 0.5 }"))
        }
    }
}

impl Op for SynthTransfer {
    fn name(&self) -> &'static str {
        "synth.transfer"
    }
    fn doc(&self) -> &'static str {
        "Geometry-independent expression transfer (paper §5.2) with a model learned from normalize's displacements: \
         the style b (one subject's b^s, or a weighted mix sum_s w_s b^s) is driven through the unified coordinates \
         of the `timing` subject's frames, and the synthesised normalised displacements are added to each base \
         geometry (frame 0 of every subject of `base`, in correspondence with the model: e.g. fit.initial's fit of \
         a new actor, or a tracked subject) scaled by that base's face size (RMS distance of its nodes from their \
         centroid, as normalize). With translation = true the sources' head travel (centroid motion, which \
         normalize removed, in face sizes) is added the same way, and the timing subject's head rotation when normalize \
         removed it (rigid = true), about the base's centroid. method = \"copy\" is the naive baseline: the \
         sources' own normalised displacements copied onto the base, no model. Output subjects keep the base's name."
    }
    fn version(&self) -> u32 {
        2
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::required(
                "style",
                ParamTy::OneOf(vec![ParamTy::Str, ParamTy::Table]),
                "the style to transfer: a subject name, or weights per subject such as { s1 = 0.5, s2 = 0.5 }",
            ),
            ParamDecl::new(
                "timing",
                ParamTy::Str,
                "",
                "subject whose frames (unified coordinates) drive time; empty: the style's subject (for a mix, the \
                 heaviest)",
            ),
            ParamDecl::new(
                "method",
                ParamTy::Choice(vec!["model", "copy"]),
                "model",
                "model: the generative model; copy: the naive baseline (the sources' displacements, input `displacements`)",
            ),
            ParamDecl::new(
                "translation",
                ParamTy::Bool,
                true,
                "add the sources' centroid motion (head travel), scaled to the base's face size",
            ),
        ]
    }
    fn check(&self, p: &Params) -> Vec<(String, String)> {
        match style_weights(p) {
            Ok(_) => Vec::new(),
            Err(e) => vec![("style".into(), e.message)],
        }
    }
    fn inputs(&self) -> Vec<PortDecl> {
        let mut v = vec![PortDecl::new("base", "mesh", "base geometries: frame 0 of each subject (one per partition)")];
        v.extend(model_ports());
        v
    }
    fn ports(&self, params: &Params) -> Result<(Vec<PortDecl>, Vec<PortDecl>), String> {
        if params.str("method").map_err(|e| e.message)? == "copy" {
            Ok((
                vec![
                    PortDecl::new("base", "mesh", "base geometries: frame 0 of each subject (one per partition)"),
                    PortDecl::new("displacements", "features", "normalize's displacements of the sources").whole(),
                    PortDecl::new("scale", "normalization", "normalize's face size and centroids").whole(),
                ],
                self.outputs(),
            ))
        } else {
            Ok((self.inputs(), self.outputs()))
        }
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("mesh", "mesh", "the transferred sequences, one per base subject")]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let p = ctx.params;
        let weights = style_weights(p)?;
        let copy = p.str("method")? == "copy";
        let tracks = read_tracks(if copy { None } else { Some(inputs.get("unified")?) }, inputs.get("scale")?)?;
        let timing = match p.str("timing")? {
            "" => weights[heaviest(weights.iter().map(|w| w.1))].0.clone(),
            t => t.to_string(),
        };
        let timing_track = lookup(&tracks, &timing, if copy { "scale" } else { "unified" })?;
        let sources: Vec<Source<'_>> = weights
            .iter()
            .map(|(s, w)| Ok(Source { weight: *w, track: lookup(&tracks, s, if copy { "scale" } else { "unified" })? }))
            .collect::<Result<_, OpError>>()?;
        let bases = io::read_mesh(inputs.get("base")?, "base")?;
        let mut first: BTreeMap<&str, (u32, &Vec<[f64; 3]>)> = BTreeMap::new();
        for ((s, f), v) in &bases {
            first.entry(s.as_str()).or_insert((*f, v));
        }
        let tp = TransferParams { translation: p.bool("translation")? };
        let mut seqs = Vec::new();
        if copy {
            let disp = by_subject(inputs.get("displacements")?, "displacements")?;
            let ds: Vec<&[f64]> = weights
                .iter()
                .map(|(s, _)| lookup(&disp, s, "displacements").map(|d| d.1.as_slice()))
                .collect::<Result<_, _>>()?;
            for (s, (_, base)) in &first {
                let out = transfer_copy(&ds, &sources, base, timing_track.frames(), &tp)
                    .map_err(|e| OpError::new(format!("base {s}: {e}")))?;
                seqs.push((s.to_string(), out));
            }
        } else {
            let model = read_model(inputs)?;
            let styles = read_styles(inputs.get("styles")?, "styles")?;
            let j = model.tensor.ncols();
            let mut b = vec![0.0; j];
            for (s, w) in &weights {
                let bs = lookup(&styles, s, "styles")?;
                if bs.len() != j {
                    return Err(OpError::new(format!(
                        "input `styles`: subject {s} has {} components, the tensor {j}",
                        bs.len()
                    )));
                }
                for (x, y) in b.iter_mut().zip(bs) {
                    *x += w * y;
                }
            }
            let g = model.generator();
            for (s, (_, base)) in &first {
                let out = transfer(&g, &b, timing_track, &sources, base, &tp)
                    .map_err(|e| OpError::new(format!("base {s}: {e}")))?;
                seqs.push((s.to_string(), out));
            }
        }
        Ok(Outputs::from([("mesh".into(), mesh_output(&seqs))]))
    }
}

#[cfg(test)]
mod tests {
    use super::alpha_label;

    #[test]
    fn alpha_labels_are_short_and_distinct() {
        assert_eq!(alpha_label(0.0), "0");
        assert_eq!(alpha_label(1.0), "1");
        assert_eq!(alpha_label(0.25), "0.25");
        assert_eq!(alpha_label(-0.5), "-0.5");
        assert_eq!(alpha_label(0.33333), "0.3333");
    }
}
