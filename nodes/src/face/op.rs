//! `face.model`: the Arrow adapter over [`super::kernel::build_face_model`].

use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, PathRole, PortDecl, RunCtx};

use super::kernel::{build_face_model, FaceModel, FaceModelParams, Level, REGION_NAMES};
use crate::io::{self, MeshFrame};

/// See [`Op::doc`].
pub struct FaceModelOp;

/// Subject name used for the generic model's meshes.
pub const GENERIC: &str = "generic";

impl Op for FaceModelOp {
    fn name(&self) -> &'static str {
        "face.model"
    }
    fn doc(&self) -> &'static str {
        "The generic face model of the tracker (paper §3): MediaPipe's canonical mesh (468 nodes) with the triangles \
         that close the mouth and the eyes removed, subdivided by the modified butterfly scheme into a coarse level \
         (1,790 nodes) and a fine level (6,990 nodes), whose mouth, eye and face-oval contours are then refined once \
         more by the same scheme's boundary rule (7,342 nodes); coarse nodes keep their index and position at the fine \
         level. \
         14 regions (lips upper and lower, mouth corners, cheeks, jaw, chin, nose, eyes, brows, forehead) with hard ids \
         and smooth soft weights, and 38 named feature points, carried through subdivision. Millimetres, ICT object \
         frame (+x subject's left, +y up, +z toward the viewer). Meshes carry subject `generic`, frame 0."
    }
    fn version(&self) -> u32 {
        2
    }
    fn params(&self) -> Vec<ParamDecl> {
        let d = FaceModelParams::default();
        vec![
            ParamDecl::required(
                "path",
                ParamTy::Path(PathRole::InputDir),
                "folder with canonical_face_model.obj, face_regions.json and feature_points.json (datasets/mediapipe-face)",
            ),
            ParamDecl::new(
                "coarse_subdivisions",
                ParamTy::Int { min: Some(0), max: Some(3) },
                d.coarse_subdivisions as i64,
                "butterfly steps from the opened 468-node mesh to the coarse level (1: 1,790 nodes; the paper's coarse level has ~1K)",
            ),
            ParamDecl::new(
                "fine_subdivisions",
                ParamTy::Int { min: Some(0), max: Some(2) },
                d.fine_subdivisions as i64,
                "further steps to the fine level (1: 6,990 nodes before the boundary refinement; 2 gives 27,614)",
            ),
            ParamDecl::new(
                "fine_boundary_refinements",
                ParamTy::Int { min: Some(0), max: Some(2) },
                d.fine_boundary_refinements as i64,
                "after the fine level's subdivision, split every boundary edge (mouth, eyes, face oval) once more per step with the 4-point rule, interior untouched (1: 7,342 nodes; the paper's fine level has ~8K)",
            ),
            ParamDecl::new(
                "region_falloff_mm",
                ParamTy::Float { min: Some(0.1), max: Some(100.0) },
                d.region_falloff_mm,
                "Gaussian sigma (mm of distance along mesh edges) of the soft region weights",
            ),
            ParamDecl::new(
                "max_offset_ratio",
                ParamTy::Float { min: Some(0.0), max: Some(1.0) },
                d.max_offset_ratio,
                "butterfly damping next to sliver triangles: a new node stays within this fraction of its edge length of the edge midpoint (0: no damping)",
            ),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("coarse", "mesh", "coarse level nodes"),
            PortDecl::new("coarse_faces", "faces", "coarse level triangles"),
            PortDecl::new("fine", "mesh", "fine level nodes"),
            PortDecl::new("fine_faces", "faces", "fine level triangles"),
            PortDecl::new("regions", "regions", "hard region id and soft weights of every node of both levels"),
            PortDecl::new("features", "feature_points", "named feature points (node index, same at both levels)"),
            PortDecl::new("stencils", "stencils", "the linear map from coarse to fine nodes (one row per fine node)"),
        ]
    }
    fn run(&self, ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        let dir = ctx.params.path("path")?;
        let params = FaceModelParams {
            coarse_subdivisions: ctx.params.usize("coarse_subdivisions")? as u32,
            fine_subdivisions: ctx.params.usize("fine_subdivisions")? as u32,
            fine_boundary_refinements: ctx.params.usize("fine_boundary_refinements")? as u32,
            region_falloff_mm: ctx.params.f64("region_falloff_mm")?,
            max_offset_ratio: ctx.params.f64("max_offset_ratio")?,
            ..FaceModelParams::default()
        };
        let model = load_model(&dir, &params)?;
        Ok(model_tables(&model))
    }
}

/// Reads the three MediaPipe files and builds the model; errors name the folder.
pub fn load_model(dir: &std::path::Path, params: &FaceModelParams) -> Result<FaceModel, OpError> {
    let obj = io::read_text(&dir.join("canonical_face_model.obj"))?;
    let regions = io::read_text(&dir.join("face_regions.json"))?;
    let features = io::read_text(&dir.join("feature_points.json"))?;
    build_face_model(&obj, &regions, &features, params).map_err(|e| OpError::new(format!("{}: {e}", dir.display())))
}

/// The model as tables.
pub fn model_tables(m: &FaceModel) -> Outputs {
    let mut out = Outputs::new();
    let mesh = |l: &Level| io::mesh_table(&[MeshFrame { subject: GENERIC, frame: 0, vertices: &l.positions }]);
    out.insert("coarse".into(), mesh(&m.coarse));
    out.insert("coarse_faces".into(), io::faces_table(&m.coarse.triangles));
    out.insert("fine".into(), mesh(&m.fine));
    out.insert("fine_faces".into(), io::faces_table(&m.fine.triangles));
    let mut level = Vec::new();
    let mut vertex = Vec::new();
    let mut region = Vec::new();
    let mut weights = Vec::new();
    for (name, l) in [("coarse", &m.coarse), ("fine", &m.fine)] {
        for v in 0..l.n_vertices() {
            level.push(name);
            vertex.push(v as u32);
            region.push(REGION_NAMES[l.region[v] as usize]);
            weights.push(l.weights_of(v).to_vec());
        }
    }
    out.insert(
        "regions".into(),
        io::table(vec![
            ("level", io::strings(level)),
            ("vertex", io::u32s(vertex)),
            ("region", io::strings(region)),
            ("weights", io::list_f64(&weights)),
        ]),
    );
    let fp = &m.feature_points;
    let pos = |f: &super::kernel::FeaturePoint| m.fine.positions[f.vertex as usize];
    out.insert(
        "features".into(),
        io::table(vec![
            ("name", io::strings(fp.iter().map(|f| f.name.as_str()))),
            ("vertex", io::u32s(fp.iter().map(|f| f.vertex))),
            ("label", io::strings(fp.iter().map(|f| f.label.as_str()))),
            ("x", io::f32s(fp.iter().map(|f| pos(f)[0] as f32))),
            ("y", io::f32s(fp.iter().map(|f| pos(f)[1] as f32))),
            ("z", io::f32s(fp.iter().map(|f| pos(f)[2] as f32))),
        ]),
    );
    let st = m.fine_stencils();
    out.insert(
        "stencils".into(),
        io::table(vec![
            ("vertex", io::u32s(0..st.len() as u32)),
            ("parents", io::list_u32(&st.iter().map(|r| r.iter().map(|p| p.0).collect()).collect::<Vec<_>>())),
            ("weights", io::list_f64(&st.iter().map(|r| r.iter().map(|p| p.1).collect()).collect::<Vec<_>>())),
        ]),
    );
    out
}
