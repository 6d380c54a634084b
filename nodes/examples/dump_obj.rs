//! Writes the coarse and fine levels of the face model as OBJ files for a visual check.
//! Run: cargo run --release -p faceflow-nodes --example dump_obj OUT_DIR
use faceflow_nodes::face::kernel::*;
use std::fmt::Write;
fn main() {
    let out = std::env::args().nth(1).unwrap_or_else(|| "/tmp".into());
    let d = "datasets/mediapipe-face";
    let r = |f: &str| std::fs::read_to_string(format!("{d}/{f}")).expect("read");
    let m = build_face_model(
        &r("canonical_face_model.obj"),
        &r("face_regions.json"),
        &r("feature_points.json"),
        &FaceModelParams::default(),
    )
    .expect("model");
    for (name, l) in [("coarse", &m.coarse), ("fine", &m.fine)] {
        let mut s = String::new();
        for p in &l.positions {
            let _ = writeln!(s, "v {} {} {}", p[0], p[1], p[2]);
        }
        for t in &l.triangles {
            let _ = writeln!(s, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
        }
        std::fs::write(format!("{out}/face_{name}.obj"), s).expect("write");
        let reg: Vec<String> = l.region.iter().map(|r| r.to_string()).collect();
        std::fs::write(format!("{out}/face_{name}_regions.txt"), reg.join("\n")).expect("write");
    }
}
