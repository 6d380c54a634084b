//! Writes the real-face registration problem `fit.initial` solves for one subject
//! (frame 0 of `tools/nricp-face.toml`, which is `tests/graphs/fit.toml` with its tables
//! exported) to plain text files, with faceflow's own fit and its wall times, for
//! `tools/nricp_face.py`. It goes through the op's own code: `fit.initial`'s parameter
//! defaults, its landmark lift (`subject_constraints`) and the kernels `fit_initial`
//! calls; the whole op is also run on the same tables and must give the same mesh.
//!
//! Usage (from the repository root, after `faceflow run -j 2 tools/nricp-face.toml`):
//!   `cargo run --release -p faceflow-nodes --example dump_face_problem -- [TABLES [OUT]]`
//!   (defaults `tools/out/nricp-face` and `tools/out/nricp-face/problem`), and
//!   `... --example dump_face_problem -- --eval TABLES MESH.obj`: eval.tracking's figures
//!   (run as the op, default parameters) for a mesh in the model's topology.
//!
//! Files in OUT: `model_rigid.obj` (the fine generic model after the landmark similarity
//! and rigid ICP: the FFD fit's start), `scan.xyz` (the decoded points of frame 0),
//! `landmarks.txt` (`vertex x y z name`: the hard constraints the FFD fit uses),
//! `truth.obj` (the ground-truth ICT mesh of the instant, camera frame, mm),
//! `truth.json` (the face-region vertex count, observed radius and truth image),
//! `faceflow_fit.obj` and `faceflow_fit.json` (faceflow's result: the op's mesh, f32 as
//! mesh tables store it, which is what eval.tracking measures; wall and CPU times with
//! 2 threads of the whole op and of each stage; eval.tracking's figures for it),
//! `faceflow_eval_mask.txt` (1 for each model vertex eval.tracking counts for that mesh).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow_array::RecordBatch;
use faceflow_engine::{Inputs, Op, Params, RunCtx};
use faceflow_nodes::evaltrack::kernel::{anchor, restrict_to_observed, AnchorParams};
use faceflow_nodes::evaltrack::op::EvalTracking;
use faceflow_nodes::io;
use faceflow_nodes::register::kernel::distance::ScanDistance;
use faceflow_nodes::register::kernel::fit::{fit_initial, fit_with_scan};
use faceflow_nodes::register::kernel::rigid::icp;
use faceflow_nodes::register::op::{
    initial_params, read_clicks, read_features, read_scans, subject_constraints, tracked_mesh_table, FitInitial,
};

type Res<T> = Result<T, String>;

/// CPU seconds of this process so far, all threads (Linux `/proc/self/stat`, 100 ticks a
/// second; 0 elsewhere): on a shared machine the wall time depends on the load, this less.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the command name (which is in parentheses): utime is the 14th field.
    let rest = stat.rsplit_once(')').map(|x| x.1).unwrap_or("");
    let f: Vec<f64> = rest.split_whitespace().map(|x| x.parse().unwrap_or(0.0)).collect();
    if f.len() > 13 {
        (f[11] + f[12]) / 100.0
    } else {
        0.0
    }
}

fn table(dir: &Path, name: &str) -> Res<Arc<RecordBatch>> {
    faceflow_engine::table::read_table(&dir.join(format!("{name}.arrow")), None).map(Arc::new)
}

/// An op's parameters at their declared defaults.
fn default_params(op: &dyn Op) -> Params {
    let mut t = toml::Table::new();
    for d in op.params() {
        if let Some(v) = d.default {
            t.insert(d.name.to_string(), v);
        }
    }
    Params::new(t, PathBuf::from("."))
}

fn run_op(
    op: &dyn Op,
    inputs: BTreeMap<String, Arc<RecordBatch>>,
    threads: usize,
) -> Res<BTreeMap<String, RecordBatch>> {
    let params = default_params(op);
    let progress = |_: f64| {};
    let ctx = RunCtx { node: op.name(), params: &params, threads, partition: None, progress: &progress, run: None };
    op.run(&ctx, &Inputs::new(inputs)).map_err(|e| format!("{}: {e}", op.name()))
}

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

fn read_obj(path: &Path) -> Res<Vec<[f64; 3]>> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let mut w = line.split_whitespace();
        if w.next() != Some("v") {
            continue;
        }
        let c: Vec<f64> = w
            .take(3)
            .map(|x| x.parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|e| format!("{}:{}: {e}", path.display(), i + 1))?;
        if c.len() != 3 || !c.iter().all(|x| x.is_finite()) {
            return Err(format!("{}:{}: a vertex needs 3 finite numbers", path.display(), i + 1));
        }
        out.push([c[0], c[1], c[2]]);
    }
    Ok(out)
}

fn write(out: &Path, name: &str, text: String) -> Res<()> {
    std::fs::write(out.join(name), text).map_err(|e| format!("{}: {e}", out.join(name).display()))
}

/// The inputs of eval.tracking for a mesh of subject `s`, frame 0, camera image `image`.
fn eval_inputs(dir: &Path, s: &str, image: u32, verts: &[[f64; 3]]) -> Res<BTreeMap<String, Arc<RecordBatch>>> {
    let mesh = tracked_mesh_table(&[io::MeshFrame { subject: s, frame: 0, vertices: verts }], &[Some(image)]);
    Ok(BTreeMap::from([
        ("mesh".to_string(), Arc::new(mesh)),
        ("truth".to_string(), table(dir, "truth")?),
        ("faces".to_string(), table(dir, "truth_faces")?),
        ("points".to_string(), table(dir, "points")?),
    ]))
}

fn eval_row(t: &RecordBatch) -> Res<BTreeMap<String, f64>> {
    let mut m = BTreeMap::new();
    for name in ["surface_mean_mm", "surface_p95_mm", "surface_p99_mm"] {
        m.insert(name.to_string(), io::f64_column(t, "errors", name).map_err(|e| e.to_string())?[0]);
    }
    m.insert("vertices".into(), io::u32_column(t, "errors", "vertices").map_err(|e| e.to_string())?[0] as f64);
    Ok(m)
}

fn main() {
    if let Err(e) = run() {
        eprintln!("dump_face_problem: {e}");
        std::process::exit(1);
    }
}

fn run() -> Res<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().map_err(|e| e.to_string())?;
    if args.first().map(String::as_str) == Some("--eval") {
        let dir = PathBuf::from(args.get(1).ok_or("--eval needs TABLES and MESH.obj")?);
        let mesh = read_obj(Path::new(args.get(2).ok_or("--eval needs TABLES and MESH.obj")?))?;
        let fit = table(&dir, "fit_mesh")?;
        let s = io::str_column(&fit, "mesh", "subject").map_err(|e| e.to_string())?[0].clone();
        let image = io::u32_column(&fit, "mesh", "image").map_err(|e| e.to_string())?[0];
        let out = pool.install(|| run_op(&EvalTracking, eval_inputs(&dir, &s, image, &mesh)?, 2))?;
        let m = eval_row(&out["errors"])?;
        println!("{}", serde_json::to_string(&m).map_err(|e| e.to_string())?);
        return Ok(());
    }
    let dir = PathBuf::from(args.first().map(String::as_str).unwrap_or("tools/out/nricp-face"));
    let out = args.get(1).map(PathBuf::from).unwrap_or_else(|| dir.join("problem"));
    std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    let s_err = |e: faceflow_engine::OpError| e.to_string();

    // The op's inputs, as the graph gave them.
    let inputs: BTreeMap<String, Arc<RecordBatch>> = BTreeMap::from([
        ("model".to_string(), table(&dir, "model")?),
        ("faces".to_string(), table(&dir, "model_faces")?),
        ("features".to_string(), table(&dir, "features")?),
        ("points".to_string(), table(&dir, "points")?),
        ("landmarks".to_string(), table(&dir, "landmarks")?),
    ]);
    let model = io::read_mesh(&inputs["model"], "model").map_err(s_err)?;
    let verts = model.values().next().ok_or("the model table is empty")?.clone();
    let faces = io::read_faces(&inputs["faces"], "faces", Some(verts.len())).map_err(s_err)?;
    let feature = read_features(&inputs["features"], verts.len()).map_err(s_err)?;
    let scans = read_scans(&inputs["points"], "points").map_err(s_err)?;
    let clicks = read_clicks(&inputs["landmarks"]).map_err(s_err)?;
    let op_params = default_params(&FitInitial);
    let (lift, ip, exclude) = initial_params(&op_params).map_err(s_err)?;
    let (s, frames) = scans.iter().next().ok_or("the points table is empty")?;
    let first = &frames[0];
    let image = first.image.ok_or("the points carry no camera image column")?;
    let sc = subject_constraints(s, first, &clicks, &feature, &exclude, &lift).map_err(s_err)?;
    let scan: Vec<[f64; 3]> = first.points.iter().map(|p| p.xyz).collect();

    // The whole op, then the kernels it calls, each timed on 2 threads.
    let (op_out, t_op, c_op) = pool.install(|| {
        let (t, c) = (Instant::now(), cpu_seconds());
        let r = run_op(&FitInitial, inputs.clone(), 2);
        (r, t.elapsed().as_secs_f64(), cpu_seconds() - c)
    });
    let op_out = op_out?;
    let (r, t_kernel) = pool.install(|| {
        let t = Instant::now();
        let r = fit_initial(&verts, &faces, &scan, &sc.constraints, &ip);
        (r, t.elapsed().as_secs_f64())
    });
    let r = r.map_err(|e| e.to_string())?;
    let rejected: Vec<usize> = r.rejected.iter().map(|x| x.0).collect();
    let kept: Vec<usize> = (0..sc.constraints.len()).filter(|i| !rejected.contains(i)).collect();
    let cons: Vec<(usize, [f64; 3])> = kept.iter().map(|&i| sc.constraints[i]).collect();
    let aligned = r.rigid_transform.apply_all(&verts);
    let (stages, t_build, t_icp, t_ffd) = pool.install(|| -> Res<_> {
        let t = Instant::now();
        let dist = ScanDistance::build(&scan, &ip.fit.distance).map_err(|e| e.to_string())?;
        let t_build = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let ic = icp(&verts, &dist, &r.landmark_transform, &ip.icp).map_err(|e| e.to_string())?;
        let t_icp = t.elapsed().as_secs_f64();
        let (t, c) = (Instant::now(), cpu_seconds());
        let f = fit_with_scan(&aligned, &faces, &dist, &cons, &ip.fit).map_err(|e| e.to_string())?;
        let t_ffd = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
        Ok(((ic, f), t_build, t_icp, t_ffd))
    })?;
    let (t_ffd, c_ffd) = t_ffd;
    let (ic, ffd) = stages;
    // Same problem, same answer: the stage-by-stage run and the op reproduce fit_initial.
    if ic.transform != r.rigid_transform || ffd.vertices != r.fit.vertices {
        return Err("the stage-by-stage run differs from fit_initial".into());
    }
    let op_mesh = io::read_mesh(&op_out["mesh"], "mesh").map_err(s_err)?;
    let op_verts = op_mesh.values().next().ok_or("fit.initial gave no mesh")?;
    let op_dev = op_verts
        .iter()
        .zip(&r.fit.vertices)
        .map(|(a, b)| (0..3).map(|c| (a[c] - b[c]).abs()).fold(0.0, f64::max))
        .fold(0.0, f64::max);
    if op_dev > 1e-3 {
        return Err(format!("fit.initial's mesh differs from the kernel's by {op_dev} mm"));
    }

    // eval.tracking's figures for faceflow's mesh, and the vertices it counts.
    // (faceflow's mesh is the op's output, rounded to f32 as every mesh table stores it.)
    let ev = pool.install(|| run_op(&EvalTracking, eval_inputs(&dir, s, image, op_verts)?, 2))?;
    let ev = eval_row(&ev["errors"])?;
    let truth_seq = io::read_mesh(&*table(&dir, "truth")?, "truth").map_err(s_err)?;
    let truth = truth_seq.get(&(s.clone(), image)).ok_or(format!("no truth mesh for {s} at image {image}"))?;
    let truth_faces = io::read_faces(&*table(&dir, "truth_faces")?, "faces", Some(truth.len())).map_err(s_err)?;
    let eval_defaults = default_params(&EvalTracking);
    let face_vertices = eval_defaults.usize("face_vertices").map_err(s_err)?;
    let observed_mm = eval_defaults.f64("observed_mm").map_err(s_err)?;
    let mut anchors = anchor(op_verts, truth, &truth_faces, &AnchorParams { face_vertices, camera: [0.0; 3] })
        .map_err(|e| e.to_string())?;
    restrict_to_observed(&mut anchors, truth, &truth_faces, &scan, observed_mm).map_err(|e| e.to_string())?;

    write(&out, "model_rigid.obj", obj(&aligned, &faces))?;
    write(&out, "faceflow_fit.obj", obj(op_verts, &faces))?;
    write(&out, "truth.obj", obj(truth, &truth_faces))?;
    let mut t = String::new();
    for p in &scan {
        writeln!(t, "{:.9} {:.9} {:.9}", p[0], p[1], p[2]).unwrap();
    }
    write(&out, "scan.xyz", t)?;
    let mut t = String::new();
    for (&i, (v, p)) in kept.iter().zip(&cons) {
        writeln!(t, "{v} {:.9} {:.9} {:.9} {}", p[0], p[1], p[2], sc.names[i]).unwrap();
    }
    write(&out, "landmarks.txt", t)?;
    let mask: String = anchors.iter().map(|a| if a.evaluated { "1\n" } else { "0\n" }).collect();
    write(&out, "faceflow_eval_mask.txt", mask)?;
    let truth_json = serde_json::json!({
        "subject": s, "image": image, "face_vertices": face_vertices, "observed_mm": observed_mm,
    });
    write(&out, "truth.json", format!("{truth_json}\n"))?;
    let info = serde_json::json!({
        "threads": 2,
        "seconds_op": t_op,
        "cpu_seconds_op": c_op,
        "seconds_kernel_fit_initial": t_kernel,
        "seconds_scan_distance_build": t_build,
        "seconds_icp": t_icp,
        "seconds_ffd": t_ffd,
        "cpu_seconds_ffd": c_ffd,
        "icp_iterations": ic.iterations,
        "ffd_iterations": ffd.iterations,
        "constraint_residual_max_mm": ffd.constraint_residual_max,
        "landmarks_used": cons.len(),
        "landmarks_skipped": sc.skipped,
        "landmarks_rejected": rejected.iter().map(|&i| sc.names[i].clone()).collect::<Vec<_>>(),
        "scan_points": scan.len(),
        "eval_tracking": ev,
        "op_vs_kernel_max_abs_mm": op_dev,
    });
    write(&out, "faceflow_fit.json", format!("{info:#}\n"))?;
    println!(
        "wrote {}: op {t_op:.2} s ({c_op:.2} s CPU), fit_initial {t_kernel:.2} s (scan distance {t_build:.2} s, ICP {t_icp:.2} s, FFD {t_ffd:.2} s, {c_ffd:.2} s CPU); \
         eval.tracking mean {:.4} mm, p99 {:.4} mm over {} vertices",
        out.display(),
        ev["surface_mean_mm"],
        ev["surface_p99_mm"],
        ev["vertices"]
    );
    Ok(())
}
