//! The scan distance function's two indexes (issue 5, point 2): the k-d tree
//! alone and the narrow-band grid of candidate lists in front of it, on a
//! ~75K-point synthetic face-like scan (`register::kernel::fit::synthetic`):
//! - build time of each;
//! - query time for the query pattern of one fit: the 8,100 model vertices and
//!   their clones at +-1.5 mm along the normals, at 12 states moving from the
//!   undeformed model onto the warped (scanned) surface, i.e. 291,600 queries;
//! - one fine fit end to end (tracking preset, 2 levels, scan build included).
//!
//! Both answer identically (tests), so only time differs. One thread
//! (`RAYON_NUM_THREADS` is ignored: a 1-thread pool), since the figure is a
//! comparison on a shared 2-core machine; the last case is the k-d tree fit on
//! a 2-thread pool, the "one fine fit on this 2-core machine".
//!
//! `cargo bench --bench distance`.

use criterion::{criterion_group, criterion_main, Criterion};
use faceflow_nodes::register::kernel::distance::{DistanceMethod, GridParams, ScanDistance, ScanDistanceParams};
use faceflow_nodes::register::kernel::fit::{fit, synthetic, FitParams};
use nalgebra::Vector3;

fn params(grid: bool) -> ScanDistanceParams {
    let method = if grid { DistanceMethod::Grid(GridParams::default()) } else { DistanceMethod::KdTree };
    ScanDistanceParams { method, ..Default::default() }
}

/// The fit's query pattern (see the module documentation).
fn queries() -> Vec<[f64; 3]> {
    let (nx, ny) = (90, 90);
    let model = synthetic::model(nx, ny);
    let mut qs = Vec::new();
    for step in 0..12 {
        let t = step as f64 / 11.0;
        for v in &model.vertices {
            let p = Vector3::new(v[0], v[1], v[2]);
            // Normal of the height field by central differences, toward the camera.
            let h = 0.01;
            let dx = synthetic::shape(p[0] + h, p[1]) - synthetic::shape(p[0] - h, p[1]);
            let dy = synthetic::shape(p[0], p[1] + h) - synthetic::shape(p[0], p[1] - h);
            let mut n = dx.cross(&dy).normalize();
            if n[2] > 0.0 {
                n = -n;
            }
            let y = p + t * (synthetic::warp(&p) - p);
            for o in [-1.5, 0.0, 1.5] {
                let q = y + o * n;
                qs.push([q[0], q[1], q[2]]);
            }
        }
    }
    qs
}

fn bench_distance(c: &mut Criterion) {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let scan = synthetic::scan(&synthetic::ScanSpec { n: 275, ..Default::default() });
    let qs = queries();
    let mut g = c.benchmark_group("scan_distance");
    g.sample_size(10);
    for (name, grid) in [("kdtree", false), ("grid", true)] {
        g.bench_function(format!("build_{name}_76k"), |b| {
            b.iter(|| pool.install(|| ScanDistance::build(&scan, &params(grid)).unwrap()))
        });
        let sd = pool.install(|| ScanDistance::build(&scan, &params(grid)).unwrap());
        if grid {
            let covered = qs.iter().filter(|q| sd.grid_covers(&Vector3::new(q[0], q[1], q[2]))).count();
            eprintln!("grid {:?}; {covered} of {} queries in the band", sd.grid_stats(), qs.len());
        }
        g.bench_function(format!("query_{name}_fit_pattern_{}", qs.len()), |b| {
            b.iter(|| pool.install(|| sd.query_many(&qs)))
        });
    }
    let model = synthetic::model(90, 90);
    let cons = synthetic::constraints(&model, 90, 90, 30);
    for (name, grid) in [("kdtree", false), ("grid", true)] {
        let p = FitParams { distance: params(grid), ..FitParams::tracking() };
        g.bench_function(format!("fine_fit_{name}"), |b| {
            b.iter(|| pool.install(|| fit(&model.vertices, &model.faces, &scan, &cons, &p).unwrap()))
        });
    }
    // The figure: the same fine fit on both cores of the machine.
    let pool2 = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let p = FitParams::tracking();
    g.bench_function("fine_fit_kdtree_2_threads", |b| {
        b.iter(|| pool2.install(|| fit(&model.vertices, &model.faces, &scan, &cons, &p).unwrap()))
    });
    g.finish();
}

criterion_group!(benches, bench_distance);
criterion_main!(benches);
