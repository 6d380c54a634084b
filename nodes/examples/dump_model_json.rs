//! Writes the generic face model's coarse and fine levels as JSON (positions, triangles,
//! regions, soft region weights, boundary loops, feature points), for scripts and for
//! kernels developed outside the crate. Usage: `dump_model_json OUT_DIR`.
use faceflow_nodes::face::kernel::{FaceModelParams, Level, REGION_NAMES};
use faceflow_nodes::face::op::load_model;
use serde_json::json;

fn level(l: &Level) -> serde_json::Value {
    json!({
        "positions": l.positions,
        "triangles": l.triangles,
        "region": l.region,
        "region_weights": l.region_weights,
        "boundary_loops": l.boundary_loops.iter().map(|b| json!({"name": b.name, "vertices": b.vertices})).collect::<Vec<_>>(),
    })
}

fn main() {
    let out = std::path::PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "/tmp".into()));
    let m = load_model(std::path::Path::new("datasets/mediapipe-face"), &FaceModelParams::default()).expect("model");
    let doc = json!({
        "frame": "ICT object frame, mm: +X subject left, +Y up, +Z toward the camera",
        "region_names": REGION_NAMES,
        "feature_points": m.feature_points.iter().map(|f| json!({"name": f.name, "vertex": f.vertex, "mirror": f.mirror})).collect::<Vec<_>>(),
        "coarse": level(&m.coarse),
        "fine": level(&m.fine),
        "fine_stencils": m.fine_stencils(),
    });
    std::fs::create_dir_all(&out).expect("mkdir");
    std::fs::write(out.join("face_model.json"), serde_json::to_string(&doc).expect("json")).expect("write");
}
