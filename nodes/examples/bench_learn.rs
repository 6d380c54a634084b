//! Timing harness for the learning kernels (prints figures; not a test).
//!
//! Data are generated from closed formulas that tools/bench_sklearn.py reproduces
//! exactly, so both sides time the same inputs:
//!   x[t, a] = sin(f_a s_t + p_a) + 0.01 sin(12.9898 t + 78.233 a),
//!   s_t = 3 t / (T - 1), f_a = 1 + 0.25 (a mod 7), p_a = 0.37 a.
//!
//! Run: cargo run --release -p faceflow-nodes --example bench_learn

use faceflow_nodes::learn::kernel::grbf::{fit_grbf, GrbfParams, SubjectData};
use faceflow_nodes::learn::kernel::lle::{lle, EigenSolver, LleParams};
use faer::Mat;
use std::time::Instant;

fn data(frames: usize, dims: usize) -> Vec<f64> {
    let mut d = Vec::with_capacity(frames * dims);
    for t in 0..frames {
        let s = 3.0 * t as f64 / (frames - 1) as f64;
        for a in 0..dims {
            let f = 1.0 + 0.25 * (a % 7) as f64;
            let p = 0.37 * a as f64;
            d.push((f * s + p).sin() + 0.01 * (12.9898 * t as f64 + 78.233 * a as f64).sin());
        }
    }
    d
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn time<F: FnMut()>(reps: usize, mut f: F) -> f64 {
    f(); // warm-up
    median(
        (0..reps)
            .map(|_| {
                let t0 = Instant::now();
                f();
                t0.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

fn main() {
    println!("threads: {}", rayon::current_num_threads());
    let p = LleParams { n_neighbors: 8, n_components: 3, ..LleParams::default() };
    let d1 = data(150, 24_000);
    let t1 = time(7, || {
        lle(&d1, 150, 24_000, &p).expect("lle");
    });
    println!("lle 150x24000 k=8 e=3 (dense): {:.1} ms", t1 * 1e3);
    let d2 = data(10_000, 300);
    let mut info = String::new();
    let t2 = time(3, || {
        let e = lle(&d2, 10_000, 300, &p).expect("lle");
        info = format!("{:?}", e.solver);
    });
    println!("lle 10000x300 k=8 e=3 ({info}): {:.2} s", t2);
    // Dense / sparse crossover.
    for &t in &[200usize, 400, 600, 800, 1200] {
        let d = data(t, 50);
        let mut row = format!("crossover T={t} d=50:");
        for solver in [EigenSolver::Dense, EigenSolver::Sparse] {
            let q = LleParams { solver, ..p };
            let s = time(3, || {
                lle(&d, t, 50, &q).expect("lle");
            });
            row += &format!(" {solver:?} {:.1} ms", s * 1e3);
        }
        println!("{row}");
    }
    // GRBF: 3 subjects, 150 frames each, d = 24,000, on a 1-D curve in R^3.
    let dims = 24_000;
    let subjects: Vec<(Mat<f64>, Vec<f64>)> = (0..3)
        .map(|s| {
            let t = 150;
            let coords = Mat::from_fn(t, 3, |i, a| {
                let u = i as f64 / (t - 1) as f64;
                match a {
                    0 => u,
                    1 => (2.0 * u + s as f64 * 0.1).sin(),
                    _ => (3.0 * u).cos(),
                }
            });
            (coords, data(t, dims))
        })
        .collect();
    for n in [30usize, 150] {
        let centres: Vec<f64> = (0..n)
            .flat_map(|i| {
                let u = i as f64 / (n - 1) as f64;
                [u, (2.0 * u).sin(), (3.0 * u).cos()]
            })
            .collect();
        let gp = GrbfParams { centres: n, ..GrbfParams::default() };
        let tg = time(5, || {
            let subs: Vec<SubjectData<'_>> =
                subjects.iter().map(|(c, m)| SubjectData { coords: c.as_ref(), motion: m }).collect();
            fit_grbf(&centres, 3, &subs, dims, &gp).expect("grbf");
        });
        println!("grbf fit 3 subjects x 150 frames, d=24000, N={n}: {:.1} ms", tg * 1e3);
    }
}
