//! Timing of the ground-truth kernels (no criterion; the integrator turns this into a
//! bench). Run: cargo run --release -p faceflow-nodes --example bench_truth [ICT_DIR]
use faceflow_nodes::synth::kernel::*;
use std::time::Instant;

fn main() {
    let dir = std::env::args().nth(1).unwrap_or_else(|| "datasets/ict-face-light".into());
    let t = |f: &str| std::fs::read_to_string(format!("{dir}/{f}")).expect("read");
    let b = |f: &str| std::fs::read(format!("{dir}/{f}")).expect("read");
    let t0 = Instant::now();
    let model = IctModel::from_parts(
        &t("face_neutral.obj"),
        &t("shapes.json"),
        &b("identity_deltas.f32"),
        &b("expression_deltas.f32"),
    )
    .expect("model");
    println!("IctModel::from_parts: {:.1} ms", t0.elapsed().as_secs_f64() * 1e3);
    let idw = identity_weights(1, model.identity_names.len(), &IdentityParams::default()).expect("weights");
    let style = Style::named("s2").expect("style").resolve(&model.expression_names).expect("resolve");
    // Dense expression weights: every one of the 53 shapes non-zero (worst case).
    let dense: Vec<f64> = (0..model.expression_names.len()).map(|i| 0.01 * (i as f64 + 1.0)).collect();
    let pose = PoseParams::default();
    let motion = HeadMotion::new(&pose).expect("pose");
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
        pool.install(|| {
            let reps = 50;
            let t0 = Instant::now();
            for i in 0..reps {
                let f = truth_mesh(&model, &idw, &style, &pose, 0.02 * i as f64).expect("truth");
                std::hint::black_box(f);
            }
            let one_shot = t0.elapsed().as_secs_f64() * 1e3 / reps as f64;
            let subject = Subject::new(&model, &idw).expect("subject");
            let t0 = Instant::now();
            for i in 0..reps {
                let f = subject.frame(&style, &motion, 0.02 * i as f64).expect("frame");
                std::hint::black_box(f);
            }
            let per_frame = t0.elapsed().as_secs_f64() * 1e3 / reps as f64;
            let t0 = Instant::now();
            for i in 0..reps {
                let f = subject.frame_with_weights(dense.clone(), &motion, 0.02 * i as f64).expect("frame");
                std::hint::black_box(f);
            }
            let dense_ms = t0.elapsed().as_secs_f64() * 1e3 / reps as f64;
            println!(
                "threads {threads}: truth_mesh (identity 50 modes + style s2, {} vertices) {one_shot:.2} ms; Subject::frame (style s2, {} shapes) {per_frame:.2} ms; all 53 shapes {dense_ms:.2} ms",
                model.n_vertices(),
                style.terms.len()
            );
        });
    }
}
