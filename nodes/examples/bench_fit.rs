//! Timing harness: one fine FFD fit of an ~8K-vertex model to a ~75K-point
//! scan (synthetic surfaces from `faceflow_nodes::register::kernel::fit::synthetic`).
//!
//! Usage: `cargo run --release -p faceflow-nodes --example bench_fit [model_side] [scan_side] [threads] [preset]`
//! (defaults 90 275 2, i.e. 8100 vertices and about 75K scan points); a 4th argument
//! runs only that preset (0 default, 1 tracking); a word `kdtree` or `grid` anywhere
//! picks the scan distance index (default: the k-d tree).

use faceflow_nodes::register::kernel::distance::{DistanceMethod, ScanDistance, ScanDistanceParams};
use faceflow_nodes::register::kernel::fit::{fit, synthetic, FitParams};
use std::time::Instant;

fn surface_error(truth: &ScanDistance, verts: &[[f64; 3]]) -> (f64, f64, usize) {
    let mut errs: Vec<f64> = truth.query_many(verts).iter().filter(|m| m.usable()).map(|m| m.signed.abs()).collect();
    errs.sort_by(|a, b| a.total_cmp(b));
    let mean = errs.iter().sum::<f64>() / errs.len().max(1) as f64;
    let p99 = errs[(errs.len() * 99 / 100).min(errs.len().saturating_sub(1))];
    (mean, p99, errs.len())
}

fn main() {
    let args: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let side = *args.first().unwrap_or(&90);
    let scan_side = *args.get(1).unwrap_or(&275);
    let threads = *args.get(2).unwrap_or(&2);
    let method = std::env::args().skip(1).find_map(|a| DistanceMethod::from_name(&a)).unwrap_or(DistanceMethod::KdTree);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let model = synthetic::model(side, side);
    let spec = synthetic::ScanSpec { n: scan_side, ..Default::default() };
    let scan = synthetic::scan(&spec);
    let cons = synthetic::constraints(&model, side, side, 30);
    let truth_pts = synthetic::truth(400);
    let truth =
        ScanDistance::build(&truth_pts, &ScanDistanceParams { outlier_factor: f64::INFINITY, ..Default::default() })
            .unwrap();
    println!(
        "model {} vertices, {} faces; scan {} points; {} constraints; {} threads (2-core machine, shared with other builds)",
        model.vertices.len(),
        model.faces.len(),
        scan.len(),
        cons.len(),
        threads
    );
    let (m0, p0, _) = surface_error(&truth, &model.vertices);
    println!("before: mean surface error {m0:.3} mm, p99 {p0:.3} mm");
    let with =
        |p: FitParams| FitParams { distance: ScanDistanceParams { method: method.clone(), ..p.distance.clone() }, ..p };
    let presets =
        [("default (3 levels)", with(FitParams::default())), ("tracking (2 levels)", with(FitParams::tracking()))];
    println!("distance index {method:?}");
    pool.install(|| {
        let t = Instant::now();
        let sd = ScanDistance::build(&scan, &presets[0].1.distance).unwrap();
        println!(
            "scan distance build alone: {:.3} s ({} kept, grid {:?})",
            t.elapsed().as_secs_f64(),
            sd.num_kept(),
            sd.grid_stats()
        );
        let only: Option<usize> = args.get(3).copied();
        for (pi, (name, params)) in presets.iter().enumerate() {
            if only.is_some_and(|o| o != pi) {
                continue;
            }
            println!("preset {name}");
            let t = Instant::now();
            let r = fit(&model.vertices, &model.faces, &scan, &cons, params).unwrap();
            let dt = t.elapsed().as_secs_f64();
            let (m, p, n) = surface_error(&truth, &r.vertices);
            println!(
                "fit: {dt:.3} s, {} iterations, levels {:?}, constraint max {:.2e} mm, inliers {:.3}, mean |D| {:.3} mm",
                r.iterations,
                r.levels.iter().map(|l| (l.cells, l.unknowns, l.factor_nonzeros, l.iterations, l.factorizations)).collect::<Vec<_>>(),
                r.constraint_residual_max,
                r.inlier_fraction,
                r.mean_abs_distance
            );
            println!("after: mean surface error {m:.3} mm, p99 {p:.3} mm over {n} vertices");
            let mut hash: u64 = 0xcbf29ce484222325;
            for v in r.vertices.iter().flatten() {
                for b in v.to_bits().to_le_bytes() {
                    hash = (hash ^ b as u64).wrapping_mul(0x100000001b3);
                }
            }
            println!("vertex bits hash {hash:016x}");
            println!("energy {:?}", r.energy.iter().map(|e| format!("{e:.4}")).collect::<Vec<_>>());
        }
    });
}
