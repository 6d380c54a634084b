//! `eval.sequence`: synthesised sequences (morph, transfer) against the truth.

use std::collections::BTreeMap;

use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Params, Partition, PortDecl, RunCtx};

use super::kernel::{evaluate, Correspondence, SeqErrors, SeqParams};
use crate::io::{self, MeshSeq};

/// See [`Op::doc`].
pub struct EvalSequence;

fn frames_of<'a>(seq: &'a MeshSeq, s: &str) -> Vec<(u32, &'a [[f64; 3]])> {
    seq.iter().filter(|((x, _), _)| x == s).map(|((_, f), v)| (*f, v.as_slice())).collect()
}

fn truth_names(p: &Params) -> Result<BTreeMap<String, String>, OpError> {
    match p.get("truth_subjects") {
        None => Ok(BTreeMap::new()),
        Some(toml::Value::Table(t)) => t
            .iter()
            .map(|(k, v)| match v {
                toml::Value::String(s) => Ok((k.clone(), s.clone())),
                _ => {
                    Err(OpError::new(format!("parameter `truth_subjects`: `{k}` must name a truth subject (a string)")))
                }
            })
            .collect(),
        Some(_) => Err(OpError::new("parameter `truth_subjects` must be a table")),
    }
}

impl EvalSequence {
    fn one(
        seq: &MeshSeq,
        s: &str,
        truth: &MeshSeq,
        ts: &str,
        faces: &[[u32; 3]],
        p: &SeqParams,
        what: &str,
    ) -> Result<(Vec<u32>, SeqErrors), OpError> {
        let frames = frames_of(seq, s);
        let mut truths = Vec::with_capacity(frames.len());
        for (f, _) in &frames {
            let t = truth.get(&(ts.to_string(), *f)).ok_or_else(|| {
                OpError::new(format!("input `truth` has no frame {f} of subject `{ts}` (for {what} `{s}`)"))
            })?;
            truths.push(t.as_slice());
        }
        let v: Vec<&[[f64; 3]]> = frames.iter().map(|x| x.1).collect();
        let e = evaluate(&v, &truths, faces, p).map_err(|e| OpError::new(format!("{what} `{s}`: {e}")))?;
        Ok((frames.iter().map(|x| x.0).collect(), e))
    }
}

impl Op for EvalSequence {
    fn name(&self) -> &'static str {
        "eval.sequence"
    }
    fn doc(&self) -> &'static str {
        "Synthesised sequences (synth.morph, synth.transfer) against the truth of the same performance, frame f \
         against truth frame f: for a transfer the truth is synth.truth's target identity performing the source's \
         style; for a morph at a = 0 or 1 it is the sequence the model learned. With correspondence = \"anchor\" \
         (any topology) every vertex of frame 0 is anchored on the truth surface as eval.tracking does (camera-facing \
         triangles of the face region), and its error at frame t is the distance to its anchor on the truth of frame \
         t; with \"vertex\" (same topology) vertex i is compared with truth vertex i. With align = true the whole \
         sequence is first moved by the one rigid transform fitting frame 0 onto the truth's frame 0 (the base's \
         placement is not part of the synthesis). Per frame: mean, 95th percentile and largest error, mean distance \
         to the truth surface; with `baseline` connected the same for the baseline sequence (e.g. synth.transfer \
         method = \"copy\") in columns baseline_*."
    }
    fn version(&self) -> u32 {
        1
    }
    fn params(&self) -> Vec<ParamDecl> {
        vec![
            ParamDecl::new(
                "correspondence",
                ParamTy::Choice(vec!["anchor", "vertex"]),
                "anchor",
                "anchor: surface anchors at frame 0 (any topology); vertex: vertex i against truth vertex i",
            ),
            ParamDecl::new(
                "face_vertices",
                ParamTy::Int { min: Some(1), max: None },
                6706,
                "anchors: truth vertices 0..n are the face region (ICT light: 6,706)",
            ),
            ParamDecl::new("align", ParamTy::Bool, false, "fit frame 0 rigidly onto the truth's frame 0 first"),
            ParamDecl::new(
                "subjects",
                ParamTy::List(Box::new(ParamTy::Str)),
                toml::Value::Array(Vec::new()),
                "the subjects to evaluate (default: all); others give no rows",
            ),
            ParamDecl::new(
                "truth_subjects",
                ParamTy::Table,
                toml::Value::Table(toml::Table::new()),
                "truth subject of each evaluated subject, e.g. { \"s1-s2@1\" = \"s1\" } (default: the same name)",
            ),
        ]
    }
    fn check(&self, p: &Params) -> Vec<(String, String)> {
        match truth_names(p) {
            Ok(_) => Vec::new(),
            Err(e) => vec![("truth_subjects".into(), e.message)],
        }
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("mesh", "mesh", "synthesised sequences"),
            PortDecl::new("truth", "mesh", "the truth sequences (synth.truth, or the learned sequences)").whole(),
            PortDecl::new("faces", "faces", "the truth's triangles").whole(),
            PortDecl::optional("baseline", "mesh", "a baseline sequence per subject, evaluated the same way"),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("errors", "sequence_errors", "one row per synthesised frame")]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let p = ctx.params;
        let seq = io::read_mesh(inputs.get("mesh")?, "mesh")?;
        let truth = io::read_mesh(inputs.get("truth")?, "truth")?;
        let nv = truth.values().next().map(|v| v.len());
        let faces = io::read_faces(inputs.get("faces")?, "faces", nv)?;
        let baseline = match inputs.opt("baseline") {
            Some(b) => Some(io::read_mesh(b, "baseline")?),
            None => None,
        };
        let names = truth_names(p)?;
        let sp = SeqParams {
            correspondence: if p.str("correspondence")? == "vertex" {
                Correspondence::Vertex
            } else {
                Correspondence::Anchor
            },
            face_vertices: p.usize("face_vertices")?,
            align: p.bool("align")?,
            ..SeqParams::default()
        };
        let only: Vec<String> = p.parse_one("subjects")?;
        let subjects: std::collections::BTreeSet<&str> =
            seq.keys().map(|k| k.0.as_str()).filter(|s| only.is_empty() || only.iter().any(|o| o == s)).collect();
        let mut rows = Vec::new();
        for s in subjects {
            let ts = names.get(s).map(|x| x.as_str()).unwrap_or(s);
            let (frames, e) = Self::one(&seq, s, &truth, ts, &faces, &sp, "sequence")?;
            let b = match &baseline {
                Some(bl) => {
                    let (bf, be) = Self::one(bl, s, &truth, ts, &faces, &sp, "baseline")?;
                    if bf != frames {
                        return Err(OpError::new(format!(
                            "input `baseline`: subject `{s}` has {} frames, the sequence {}",
                            bf.len(),
                            frames.len()
                        )));
                    }
                    Some(be)
                }
                None => None,
            };
            rows.push((s.to_string(), frames, e, b));
        }
        let mut cols: Vec<(&str, arrow_array::ArrayRef)> = Vec::new();
        let flat = |g: &dyn Fn(&SeqErrors, usize) -> f64| -> Vec<f64> {
            rows.iter().flat_map(|r| (0..r.1.len()).map(|i| g(&r.2, i)).collect::<Vec<_>>()).collect()
        };
        cols.push(("subject", io::strings(rows.iter().flat_map(|r| r.1.iter().map(|_| r.0.as_str())))));
        cols.push(("frame", io::u32s(rows.iter().flat_map(|r| r.1.iter().copied()))));
        cols.push(("vertices", io::u32s(rows.iter().flat_map(|r| r.2.frames.iter().map(|f| f.vertices as u32)))));
        cols.push(("mean_mm", io::f64s(flat(&|e, i| e.frames[i].mean))));
        cols.push(("p95_mm", io::f64s(flat(&|e, i| e.frames[i].p95))));
        cols.push(("max_mm", io::f64s(flat(&|e, i| e.frames[i].max))));
        cols.push(("surface_mean_mm", io::f64s(flat(&|e, i| e.frames[i].surface_mean))));
        cols.push(("align_rotation_deg", io::f64s(flat(&|e, _| e.rotation_deg()))));
        cols.push(("align_translation_mm", io::f64s(flat(&|e, _| e.translation_mm()))));
        if baseline.is_some() {
            let bflat = |g: &dyn Fn(&SeqErrors, usize) -> f64| -> Vec<f64> {
                rows.iter()
                    .flat_map(|r| {
                        let b = r.3.as_ref().expect("baseline evaluated");
                        (0..r.1.len()).map(|i| g(b, i)).collect::<Vec<_>>()
                    })
                    .collect()
            };
            cols.push(("baseline_mean_mm", io::f64s(bflat(&|e, i| e.frames[i].mean))));
            cols.push(("baseline_p95_mm", io::f64s(bflat(&|e, i| e.frames[i].p95))));
            cols.push(("baseline_max_mm", io::f64s(bflat(&|e, i| e.frames[i].max))));
        }
        Ok(Outputs::from([("errors".into(), io::table(cols))]))
    }
}
