//! `synth.truth`: ground-truth mesh sequences of synthetic subjects, and the subject
//! specification shared with `synth.capture`.

use std::path::Path;

use serde::Deserialize;

use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Params, PathRole, PortDecl, RunCtx};

use super::kernel::{
    feature_vertices_on_ict, identity_weights, Correspondence, HeadMotion, IctModel, IdentityParams, PoseParams,
    ResolvedStyle, Style, Subject, TruthFrame, NAMED_STYLES,
};
use crate::io::{self, MeshFrame};

/// One synthetic subject as written in a graph file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubjectSpec {
    /// Subject name (the `subject` column).
    pub name: String,
    /// Seed of the identity weights: the same seed is the same person.
    pub identity_seed: u64,
    /// Styles performed in this take, their weights added (a built-in name, or a table
    /// of `Style` fields, optionally starting from `base = "s1"`).
    #[serde(default = "default_styles")]
    pub styles: Vec<toml::Value>,
    /// Head-motion overrides for this subject (fields of the node's `pose`).
    #[serde(default)]
    pub pose: toml::Table,
}

fn default_styles() -> Vec<toml::Value> {
    vec![toml::Value::String("s1".into())]
}

/// Everything needed to synthesise subjects.
pub struct Synth {
    /// The ICT model.
    pub ict: IctModel,
    /// Subjects with identity weights, resolved styles and head motion.
    pub subjects: Vec<SynthSubject>,
}

/// One subject ready to synthesise.
pub struct SynthSubject {
    /// As written in the graph.
    pub spec: SubjectSpec,
    /// Identity weights.
    pub identity: Vec<f64>,
    /// Resolved styles (their weights add).
    pub styles: Vec<ResolvedStyle>,
    /// Head motion.
    pub motion: HeadMotion,
    /// Its parameters.
    pub pose: PoseParams,
}

/// The parameters `synth.truth` and `synth.capture` share.
pub fn subject_params() -> Vec<ParamDecl> {
    let mut subj = toml::Table::new();
    subj.insert("name".into(), "s1".into());
    subj.insert("identity_seed".into(), 1.into());
    subj.insert("styles".into(), toml::Value::Array(vec!["s1".into()]));
    vec![
        ParamDecl::required(
            "ict",
            ParamTy::Path(PathRole::InputDir),
            "folder of the ICT-FaceKit light model (face_neutral.obj, shapes.json, identity_deltas.f32, expression_deltas.f32)",
        ),
        ParamDecl::new(
            "subjects",
            ParamTy::List(Box::new(ParamTy::Table)),
            toml::Value::Array(vec![toml::Value::Table(subj)]),
            "subjects: { name, identity_seed, styles = [built-in name or style table, ...], pose = { overrides } }. \
             Built-in styles: s1, s2, s3 (smiles), brows1, brows2, brows3 (raised eyebrows). A style table has fields \
             name, expression (smile | raise_eyebrows | neutral), intensity, asymmetry (-1..1, >0 weakens the right \
             side), start_s, onset_s, apex_s, release_s, aux = [{ shape, gain, delay_s }], and may start from base = \"s1\".",
        ),
        ParamDecl::new(
            "pose",
            ParamTy::Table,
            toml::Value::try_from(PoseParams::default()).expect("pose params serialise"),
            "head motion for every subject: seed, rotation_amplitude_deg, translation_amplitude_mm (bounds per \
             component), min_frequency_hz, max_frequency_hz, pivot_mm, anchor_mm (ICT frame), working_distance_mm",
        ),
        ParamDecl::required(
            "mediapipe",
            ParamTy::Path(PathRole::InputDir),
            "folder of the generic model (datasets/mediapipe-face), for the feature-point correspondence (and synth.capture's landmarks)",
        ),
        ParamDecl::new(
            "identity",
            ParamTy::Table,
            toml::Value::try_from(IdentityParams::default()).expect("identity params serialise"),
            "identity weights: sigma (standard deviation per PCA mode), clip (in sigmas), n_modes (of 50)",
        ),
    ]
}

/// Resolves one style entry.
pub fn resolve_style(v: &toml::Value, names: &[String], who: &str) -> Result<ResolvedStyle, OpError> {
    let style = match v {
        toml::Value::String(s) => Style::named(s).ok_or_else(|| {
            OpError::new(format!("subject `{who}`: unknown style `{s}` (built-in: {})", NAMED_STYLES.join(", ")))
        })?,
        toml::Value::Table(t) => {
            let mut t = t.clone();
            let mut base = match t.remove("base") {
                Some(toml::Value::String(b)) => {
                    let s = Style::named(&b).ok_or_else(|| {
                        OpError::new(format!(
                            "subject `{who}`: unknown base style `{b}` (built-in: {})",
                            NAMED_STYLES.join(", ")
                        ))
                    })?;
                    match toml::Value::try_from(s) {
                        Ok(toml::Value::Table(bt)) => bt,
                        _ => toml::Table::new(),
                    }
                }
                Some(_) => return Err(OpError::new(format!("subject `{who}`: `base` must name a built-in style"))),
                None => toml::Table::new(),
            };
            base.extend(t);
            toml::Value::Table(base)
                .try_into()
                .map_err(|e: toml::de::Error| OpError::new(format!("subject `{who}`: style: {}", e.message())))?
        }
        _ => return Err(OpError::new(format!("subject `{who}`: a style is a name or a table"))),
    };
    style.resolve(names).map_err(|e| OpError::new(format!("subject `{who}`: style `{}`: {e}", style.name)))
}

/// Loads the ICT model from its folder (errors name the file).
pub fn load_ict(dir: &Path) -> Result<IctModel, OpError> {
    let obj = io::read_text(&dir.join("face_neutral.obj"))?;
    let shapes = io::read_text(&dir.join("shapes.json"))?;
    let id = io::read_bytes(&dir.join("identity_deltas.f32"))?;
    let ex = io::read_bytes(&dir.join("expression_deltas.f32"))?;
    IctModel::from_parts(&obj, &shapes, &id, &ex).map_err(|e| OpError::new(format!("{}: {e}", dir.display())))
}

/// Reads the shared parameters into a ready-to-use synthesiser.
pub fn synth_from_params(p: &Params) -> Result<Synth, OpError> {
    let ict = load_ict(&p.path("ict")?)?;
    let specs: Vec<SubjectSpec> = p.parse_one("subjects")?;
    if specs.is_empty() {
        return Err(OpError::new("parameter `subjects`: give at least one subject"));
    }
    let mut seen = std::collections::BTreeSet::new();
    for s in &specs {
        if !seen.insert(s.name.clone()) {
            return Err(OpError::new(format!("parameter `subjects`: subject `{}` is listed twice", s.name)));
        }
    }
    let pose_base = match p.get("pose") {
        Some(toml::Value::Table(t)) => t.clone(),
        _ => toml::Table::new(),
    };
    let idp: IdentityParams = p.parse_one("identity")?;
    let mut subjects = Vec::new();
    for s in specs {
        let w = identity_weights(s.identity_seed, ict.identity_names.len(), &idp)
            .map_err(|e| OpError::new(format!("subject `{}`: {e}", s.name)))?;
        let styles =
            s.styles.iter().map(|v| resolve_style(v, &ict.expression_names, &s.name)).collect::<Result<Vec<_>, _>>()?;
        let mut pt = pose_base.clone();
        pt.extend(s.pose.clone());
        let pose: PoseParams = toml::Value::Table(pt)
            .try_into()
            .map_err(|e: toml::de::Error| OpError::new(format!("subject `{}`: pose: {}", s.name, e.message())))?;
        let motion = HeadMotion::new(&pose).map_err(|e| OpError::new(format!("subject `{}`: pose: {e}", s.name)))?;
        subjects.push(SynthSubject { spec: s, identity: w, styles, motion, pose });
    }
    Ok(Synth { ict, subjects })
}

/// Truth frames of every subject at the given times.
pub fn truth_frames(synth: &Synth, times: &[f64]) -> Result<Vec<(String, Vec<TruthFrame>)>, OpError> {
    synth
        .subjects
        .iter()
        .map(|SynthSubject { spec, identity, styles, motion, .. }| {
            let subject = Subject::new(&synth.ict, identity)
                .map_err(|e| OpError::new(format!("subject `{}`: {e}", spec.name)))?;
            let frames = subject
                .sequence(styles, motion, times)
                .map_err(|e| OpError::new(format!("subject `{}`: {e}", spec.name)))?;
            Ok((spec.name.clone(), frames))
        })
        .collect()
}

/// Ground-truth tables (mesh, weights, pose, identity) of truth frames, numbered from 0.
pub fn truth_tables(synth: &Synth, frames: &[(String, Vec<TruthFrame>)], out: &mut Outputs) {
    let meshes: Vec<MeshFrame<'_>> = frames
        .iter()
        .flat_map(|(s, fs)| {
            fs.iter().enumerate().map(move |(i, f)| MeshFrame { subject: s, frame: i as u32, vertices: &f.vertices })
        })
        .collect();
    out.insert("mesh".into(), io::mesh_table(&meshes));
    out.insert("faces".into(), io::faces_table(&synth.ict.triangles));
    let names = &synth.ict.expression_names;
    let (mut ws, mut wf, mut wn, mut wv) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut ps, mut pf, mut pt) = (Vec::new(), Vec::new(), Vec::new());
    let mut pr: [Vec<f64>; 6] = Default::default();
    let (mut rot, mut tr) = (Vec::new(), Vec::new());
    for (s, fs) in frames {
        for (i, f) in fs.iter().enumerate() {
            for (k, &w) in f.expression_weights.iter().enumerate() {
                ws.push(s.as_str());
                wf.push(i as u32);
                wn.push(names[k].as_str());
                wv.push(w);
            }
            ps.push(s.as_str());
            pf.push(i as u32);
            pt.push(f.t);
            for k in 0..3 {
                pr[k].push(f.pose.rotation_vector_rad[k]);
                pr[3 + k].push(f.pose.translation_mm[k]);
            }
            rot.push(f.pose.rotation.iter().flatten().copied().collect::<Vec<f64>>());
            tr.push(f.pose.translation.to_vec());
        }
    }
    out.insert(
        "weights".into(),
        io::table(vec![
            ("subject", io::strings(ws)),
            ("frame", io::u32s(wf)),
            ("shape", io::strings(wn)),
            ("weight", io::f64s(wv)),
        ]),
    );
    let [rx, ry, rz, tx, ty, tz] = pr;
    out.insert(
        "pose".into(),
        io::table(vec![
            ("subject", io::strings(ps)),
            ("frame", io::u32s(pf)),
            ("t", io::f64s(pt)),
            ("rx", io::f64s(rx)),
            ("ry", io::f64s(ry)),
            ("rz", io::f64s(rz)),
            ("tx", io::f64s(tx)),
            ("ty", io::f64s(ty)),
            ("tz", io::f64s(tz)),
            ("rotation", io::list_f64(&rot)),
            ("translation", io::list_f64(&tr)),
        ]),
    );
    let (mut is, mut im, mut iw) = (Vec::new(), Vec::new(), Vec::new());
    for SynthSubject { spec, identity, .. } in &synth.subjects {
        for (k, &x) in identity.iter().enumerate() {
            is.push(spec.name.as_str());
            im.push(k as u32);
            iw.push(x);
        }
    }
    out.insert(
        "identity".into(),
        io::table(vec![("subject", io::strings(is)), ("mode", io::u32s(im)), ("weight", io::f64s(iw))]),
    );
}

/// The truth ports every synthesiser declares.
pub fn truth_ports() -> Vec<PortDecl> {
    vec![
        PortDecl::new("mesh", "mesh", "ground-truth mesh per frame (ICT topology, camera frame, mm)"),
        PortDecl::new("faces", "faces", "ICT triangles"),
        PortDecl::new("weights", "shape_weights", "expression weight of every ARKit shape per frame"),
        PortDecl::new("pose", "pose", "head pose per frame"),
        PortDecl::new("identity", "identity", "identity weights per subject"),
    ]
}

/// See [`Op::doc`].
pub struct SynthTruth;

impl Op for SynthTruth {
    fn name(&self) -> &'static str {
        "synth.truth"
    }
    fn doc(&self) -> &'static str {
        "Ground-truth mesh sequences of synthetic subjects without rendering: identity = ICT neutral + sum of seeded \
         identity modes, expression = sum of ARKit shapes weighted by the subject's style curves (intensity, asymmetry, \
         onset, apex, release, auxiliary shapes), small smooth head motion, placed in the camera frame at the working \
         distance (cm converted to mm). Any identity with any style: `{ name = \"c_as_a\", identity_seed = 3, styles = \
         [\"s1\"] }` is subject 3 performing style s1. Frame f is at time start_s + f / fps. Also gives the ICT vertex of each \
         named feature point of the generic model."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        let mut p = subject_params();
        p.push(ParamDecl::new("frames", ParamTy::Int { min: Some(1), max: Some(100_000) }, 150, "frames per subject"));
        p.push(ParamDecl::new(
            "fps",
            ParamTy::Float { min: Some(0.001), max: Some(10_000.0) },
            120.0,
            "frame rate of the timeline (the paper's 120 Hz sliding window)",
        ));
        p.push(ParamDecl::new(
            "start_s",
            ParamTy::Float { min: Some(0.0), max: None },
            0.0,
            "time of frame 0, s (frame f is at start_s + f / fps): e.g. the middle image of a capture's first \
             pattern block, to give the truth of another identity at a tracked sequence's instants",
        ));
        p
    }
    fn outputs(&self) -> Vec<PortDecl> {
        let mut o = truth_ports();
        o.push(PortDecl::new("correspondence", "correspondence", "ICT vertex of each named feature point"));
        o
    }
    fn run(&self, ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        let synth = synth_from_params(ctx.params)?;
        let n = ctx.params.usize("frames")?;
        let fps = ctx.params.f64("fps")?;
        let start = ctx.params.f64("start_s")?;
        let times: Vec<f64> = (0..n).map(|f| start + f as f64 / fps).collect();
        let frames = truth_frames(&synth, &times)?;
        let mut out = Outputs::new();
        truth_tables(&synth, &frames, &mut out);
        let face = crate::face::op::load_model(&ctx.params.path("mediapipe")?, &Default::default())?;
        let corr = feature_vertices_on_ict(&face, &synth.ict).map_err(|e| OpError::new(e.to_string()))?;
        out.insert("correspondence".into(), correspondence_table(&corr));
        Ok(out)
    }
}

/// Feature point -> ICT vertex table.
pub fn correspondence_table(c: &[super::kernel::FeatureOnIct]) -> arrow_array::RecordBatch {
    io::table(vec![
        ("name", io::strings(c.iter().map(|x| x.name.as_str()))),
        ("vertex", io::u32s(c.iter().map(|x| x.vertex))),
        (
            "source",
            io::strings(c.iter().map(|x| match x.source {
                Correspondence::MultiPie(i) => format!("multipie{i}"),
                Correspondence::Nearest(_) => "nearest".to_string(),
            })),
        ),
        (
            "distance_mm",
            io::f64s(c.iter().map(|x| match x.source {
                Correspondence::MultiPie(_) => 0.0,
                Correspondence::Nearest(d) => d,
            })),
        ),
    ])
}
