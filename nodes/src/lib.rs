//! faceflow's ops. Each stage is one module: `kernel` files hold pure numerical code
//! (slices, nalgebra, faer; no Arrow, no engine types), `op` files adapt Arrow tables to
//! kernels and back.
//!
//! **Architecture invariant:** nodes know nothing about TOML files, the cache or the
//! scheduler; they see validated parameters and input tables only.

use std::sync::Arc;

use faceflow_engine::{Op, Registry};

pub mod capture;
pub mod evaldepth;
pub mod evalseq;
pub mod evaltrack;
pub mod exec;
pub mod face;
pub mod fringe;
pub mod io;
pub mod kinds;
pub mod learn;
pub mod output;
pub mod register;
pub mod render;
pub mod rig;
pub mod synth;
pub mod synthesis;
pub mod table;
pub mod track;

/// Every op, in alphabetical order of name. Adding an op is one file plus one line here.
pub fn all() -> Vec<Arc<dyn Op>> {
    vec![
        Arc::new(learn::op::EmbedLle),
        Arc::new(evaldepth::op::EvalDepth),
        Arc::new(evalseq::op::EvalSequence),
        Arc::new(evaltrack::op::EvalTracking),
        Arc::new(exec::Exec),
        Arc::new(exec::ExecPerSubject),
        Arc::new(output::op::ExportMesh),
        Arc::new(face::op::FaceModelOp),
        Arc::new(learn::op::FitGrbf),
        Arc::new(register::op::FitInitial),
        Arc::new(fringe::op::FringeDecode),
        Arc::new(capture::op::LoadCapture),
        Arc::new(table::load::LoadTable),
        Arc::new(learn::op::ManifoldUnify),
        Arc::new(learn::op::Normalize),
        Arc::new(output::op::PlotEmbedding),
        Arc::new(output::op::PlotStyles),
        Arc::new(output::op::RenderSheet),
        Arc::new(output::report::Report),
        Arc::new(capture::op::SaveCapture),
        Arc::new(learn::op::StyleSvd),
        Arc::new(synth::capture_op::SynthCapture),
        Arc::new(synthesis::op::SynthMorph),
        Arc::new(synthesis::op::SynthTransfer),
        Arc::new(synth::op::SynthTruth),
        Arc::new(table::util::Concat),
        Arc::new(table::util::Scale),
        Arc::new(table::util::Synthetic),
        Arc::new(track::coarse::TrackCoarse),
        Arc::new(track::fine::TrackFine),
    ]
}

/// The registry of every op and port kind.
pub fn registry() -> Registry {
    let mut r = Registry::new();
    for k in kinds::all() {
        r.add_kind(k);
    }
    for op in all() {
        r.add(op);
    }
    r
}

#[cfg(test)]
mod tests {
    #[test]
    fn ops_are_listed_alphabetically_and_once() {
        let names: Vec<&str> = super::all().iter().map(|o| o.name()).collect();
        let mut sorted = names.clone();
        sorted.sort();
        sorted.dedup();
        assert_eq!(names, sorted);
    }

    #[test]
    fn defaults_type_check() {
        for op in super::all() {
            for p in op.params() {
                if let Some(d) = &p.default {
                    assert!(
                        faceflow_engine::graph::check_value(&p.ty, d).is_ok(),
                        "default of {}.{} does not match its type",
                        op.name(),
                        p.name
                    );
                }
            }
        }
    }
}
