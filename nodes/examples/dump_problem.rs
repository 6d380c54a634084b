//! Writes one synthetic registration problem and this crate's fit of it to
//! plain text files, for `tools/nricp_baseline.py`.
//!
//! Usage: `cargo run --release -p faceflow-nodes --example dump_problem -- OUT_DIR [model_side] [scan_side]`
//! Files: `model.obj`, `truth.obj` (the warped surface, dense), `scan.xyz`
//! (one point a line), `landmarks.txt` (vertex x y z), `ffd_fit.obj` and
//! `ffd_fit.json` (time, iterations, constraint residual) for the default
//! parameters, `ffd_tracking.obj` / `.json` for `FitParams::tracking()`.

use faceflow_nodes::register::kernel::fit::{fit, synthetic, FitParams};
use std::fmt::Write as _;
use std::time::Instant;

fn obj(verts: &[[f64; 3]], faces: &[[u32; 3]]) -> String {
    let mut s = String::new();
    for v in verts {
        writeln!(s, "v {:.9} {:.9} {:.9}", v[0], v[1], v[2]).unwrap();
    }
    for f in faces {
        writeln!(s, "f {} {} {}", f[0] + 1, f[1] + 1, f[2] + 1).unwrap();
    }
    s
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = std::path::PathBuf::from(args.first().map(String::as_str).unwrap_or("/tmp/faceflow_register_problem"));
    let side: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(90);
    let scan_side: usize = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(275);
    std::fs::create_dir_all(&out).unwrap();
    let model = synthetic::model(side, side);
    let scan = synthetic::scan(&synthetic::ScanSpec { n: scan_side, ..Default::default() });
    let cons = synthetic::constraints(&model, side, side, 30);
    // Truth: the warped shape as a dense mesh.
    let tn = 400;
    let truth = synthetic::truth(tn);
    let tmesh = synthetic::model(tn, tn);
    std::fs::write(out.join("model.obj"), obj(&model.vertices, &model.faces)).unwrap();
    std::fs::write(out.join("truth.obj"), obj(&truth, &tmesh.faces)).unwrap();
    let mut s = String::new();
    for p in &scan {
        writeln!(s, "{:.9} {:.9} {:.9}", p[0], p[1], p[2]).unwrap();
    }
    std::fs::write(out.join("scan.xyz"), s).unwrap();
    let mut s = String::new();
    for (v, t) in &cons {
        writeln!(s, "{} {:.9} {:.9} {:.9}", v, t[0], t[1], t[2]).unwrap();
    }
    std::fs::write(out.join("landmarks.txt"), s).unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let params = FitParams::default();
    let (r, dt) = pool.install(|| {
        let t = Instant::now();
        let r = fit(&model.vertices, &model.faces, &scan, &cons, &params).unwrap();
        (r, t.elapsed().as_secs_f64())
    });
    std::fs::write(out.join("ffd_fit.obj"), obj(&r.vertices, &model.faces)).unwrap();
    std::fs::write(
        out.join("ffd_fit.json"),
        format!(
            "{{\"seconds\": {dt}, \"iterations\": {}, \"constraint_residual_max\": {}, \"threads\": 2}}\n",
            r.iterations, r.constraint_residual_max
        ),
    )
    .unwrap();
    let (rt, dtt) = pool.install(|| {
        let t = Instant::now();
        let r = fit(&model.vertices, &model.faces, &scan, &cons, &FitParams::tracking()).unwrap();
        (r, t.elapsed().as_secs_f64())
    });
    std::fs::write(out.join("ffd_tracking.obj"), obj(&rt.vertices, &model.faces)).unwrap();
    std::fs::write(
        out.join("ffd_tracking.json"),
        format!(
            "{{\"seconds\": {dtt}, \"iterations\": {}, \"constraint_residual_max\": {}, \"threads\": 2}}\n",
            rt.iterations, rt.constraint_residual_max
        ),
    )
    .unwrap();
    println!("wrote {} ({dt} s default fit, {dtt} s tracking preset)", out.display());
}
