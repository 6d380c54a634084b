use super::*;
use crate::register::kernel::distance::ScanDistanceParams;
use synthetic::{Rng, ScanSpec};

/// Small, fast problem: 1080-vertex model, ~10K-point scan of the warped
/// shape with noise 0.05 mm, a 12 mm hole and 2 % stray points.
type Problem = (synthetic::Surface, Vec<[f64; 3]>, Vec<(usize, [f64; 3])>);

fn problem() -> Problem {
    let model = synthetic::model(30, 36);
    let scan = synthetic::scan(&ScanSpec { n: 100, ..Default::default() });
    let cons = synthetic::constraints(&model, 30, 36, 25);
    (model, scan, cons)
}

fn fast_params() -> FitParams {
    FitParams { lattice: LatticeStart::CellSize(50.0), levels: 2, max_iterations: 8, ..Default::default() }
}

/// Mean and 99th percentile of the distance from `verts` to the true warped
/// surface, over vertices whose foot point is on the truth sampling.
fn truth_error(verts: &[[f64; 3]]) -> (f64, f64) {
    let truth = ScanDistance::build(
        &synthetic::truth(250),
        &ScanDistanceParams { outlier_factor: f64::INFINITY, ..Default::default() },
    )
    .unwrap();
    let mut e: Vec<f64> = truth.query_many(verts).iter().filter(|m| m.usable()).map(|m| m.signed.abs()).collect();
    e.sort_by(|a, b| a.total_cmp(b));
    (e.iter().sum::<f64>() / e.len() as f64, e[e.len() * 99 / 100])
}

#[test]
fn recovers_a_known_smooth_warp_and_meets_constraints() {
    let (model, scan, cons) = problem();
    let (before, _) = truth_error(&model.vertices);
    assert!(before > 1.0, "test is too easy: {before}");
    let r = fit(&model.vertices, &model.faces, &scan, &cons, &fast_params()).unwrap();
    let (mean, p99) = truth_error(&r.vertices);
    assert!(mean < 0.05, "mean surface error {mean} mm (before {before})");
    assert!(p99 < 0.3, "p99 surface error {p99} mm");
    assert!(r.constraint_residual_max < 0.01, "{}", r.constraint_residual_max);
    for (v, t) in &cons {
        let p = r.vertices[*v];
        let d = ((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2) + (p[2] - t[2]).powi(2)).sqrt();
        assert!(d < 0.01);
    }
    assert!(r.iterations >= 2);
    assert!(r.energy.iter().all(|e| e.is_finite()));
    assert!(r.inlier_fraction > 0.8);
    assert_eq!(r.levels.len(), 2);
    assert_eq!(r.levels[1].cells[0], 2 * r.levels[0].cells[0]);
}

#[test]
fn the_grid_index_gives_the_same_fit_bit_for_bit() {
    use crate::register::kernel::distance::{DistanceMethod, GridParams};
    let (model, scan, cons) = problem();
    let tree = fit(&model.vertices, &model.faces, &scan, &cons, &fast_params()).unwrap();
    let mut p = fast_params();
    p.distance.method = DistanceMethod::Grid(GridParams::default());
    let grid = fit(&model.vertices, &model.faces, &scan, &cons, &p).unwrap();
    assert_eq!(tree.vertices, grid.vertices);
    assert_eq!(tree.energy, grid.energy);
    assert_eq!(tree.displacements, grid.displacements);
}

#[test]
fn constraints_hold_even_against_the_data() {
    // Targets pulled 3 mm off the scan along the camera axis: the data term
    // disagrees, the constraints must still hold exactly.
    let (model, scan, mut cons) = problem();
    cons.truncate(9);
    for (_, t) in cons.iter_mut() {
        t[2] -= 3.0;
    }
    let params = FitParams { levels: 1, ..fast_params() };
    let r = fit(&model.vertices, &model.faces, &scan, &cons, &params).unwrap();
    assert!(r.constraint_residual_max < 0.01, "{}", r.constraint_residual_max);
}

#[test]
fn bit_identical_across_thread_counts() {
    let (model, scan, cons) = problem();
    let params = FitParams { levels: 1, max_iterations: 4, ..fast_params() };
    let run = |t: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .unwrap()
            .install(|| fit(&model.vertices, &model.faces, &scan, &cons, &params).unwrap())
    };
    let a = run(1);
    let b = run(2);
    let bits = |r: &FitResult| -> Vec<u64> {
        r.vertices.iter().flatten().chain(r.energy.iter()).chain(r.displacements.iter()).map(|x| x.to_bits()).collect()
    };
    assert_eq!(bits(&a), bits(&b));
}

/// A planar scan (so the distance function is exactly linear) and a flat
/// model just above it: used to check the solver pieces against definitions.
fn plane_setup() -> (Lattice, Vec<Sample>, ScanDistance, FitParams) {
    let mut scan = Vec::new();
    for j in 0..60 {
        for i in 0..60 {
            let (x, y) = (i as f64 - 30.0, j as f64 - 30.0);
            scan.push([x, y, 500.0 + 0.2 * x - 0.1 * y]);
        }
    }
    let sd = ScanDistance::build(&scan, &ScanDistanceParams::default()).unwrap();
    let mut samples = Vec::new();
    let mut rng = Rng(5);
    for _ in 0..300 {
        let x = -20.0 + 40.0 * rng.uniform();
        let y = -20.0 + 40.0 * rng.uniform();
        let o = [-1.0, 0.0, 1.0][(rng.uniform() * 3.0) as usize];
        samples.push(Sample {
            pos: Vector3::new(x, y, 497.0 + 0.2 * x - 0.1 * y + 2.0 * rng.uniform()),
            normal: Vector3::new(-0.2, 0.1, -1.0).normalize(),
            value: o,
            surface: o == 0.0,
            // Per-vertex factors on the tangential weight, so that the check
            // covers them too.
            tangential: 0.5 + rng.uniform(),
        });
    }
    let pts: Vec<[f64; 3]> = samples.iter().map(|s| [s.pos[0], s.pos[1], s.pos[2]]).collect();
    let lat = Lattice::around_points(&pts, [3, 3, 2], 4.0).unwrap();
    let params = FitParams {
        loss: RobustLoss::Huber { k: 10.0 },
        max_distance: 50.0,
        reject_rim: false,
        smoothness: 50.0,
        ..Default::default()
    };
    (lat, samples, sd, params)
}

#[test]
fn gradient_matches_finite_differences_of_the_energy() {
    let (lat, samples, sd, params) = plane_setup();
    gradient_check(&lat, &samples, &sd, &params);
    // With the tangential term (exact here: the scan is a plane, so its normal does
    // not depend on the displacement).
    gradient_check(&lat, &samples, &sd, &FitParams { tangential_weight: 0.7, ..params.clone() });
}

fn gradient_check(lat: &Lattice, samples: &[Sample], sd: &ScanDistance, params: &FitParams) {
    let sys = build_level(lat, samples, &[], params.smoothness, usize::MAX).unwrap();
    let mut rng = Rng(9);
    let mut d = vec![0.0; lat.num_params()];
    for &n in &sys.active_nodes {
        for c in 0..3 {
            d[n as usize * 3 + c] = 0.3 * (rng.uniform() - 0.5);
        }
    }
    let ev = evaluate(&sys, samples, &d, sd, params);
    let (_, g) = assemble(&sys, lat, &ev, &d, params);
    let e_at = |dd: &[f64]| {
        let ev = evaluate(&sys, samples, dd, sd, params);
        energy(&sys, lat, &ev, &ev, dd, params).0
    };
    let h = 1e-5;
    for a in [0usize, 7, sys.active_nodes.len() / 2, sys.active_nodes.len() - 1] {
        for c in 0..3 {
            let idx = sys.active_nodes[a] as usize * 3 + c;
            let mut dp = d.clone();
            let mut dm = d.clone();
            dp[idx] += h;
            dm[idx] -= h;
            let fd = (e_at(&dp) - e_at(&dm)) / (2.0 * h);
            // g is half the gradient (the factor 2 is dropped in H and g).
            let an = 2.0 * g[3 * a + c];
            assert!((fd - an).abs() < 1e-6 * (1.0 + an.abs()), "node {a} comp {c}: fd {fd} vs {an}");
        }
    }
}

#[test]
fn constrained_step_matches_a_dense_kkt_solve() {
    let (lat, samples, sd, params) = plane_setup();
    let cons: Vec<(Vector3<f64>, Vector3<f64>)> = [3usize, 50, 120, 222]
        .iter()
        .map(|&i| {
            let p = samples[i].pos;
            (p, p + Vector3::new(0.5, -0.3, 1.0))
        })
        .collect();
    let sys = build_level(&lat, &samples, &cons, params.smoothness, usize::MAX).unwrap();
    let d = vec![0.0; lat.num_params()];
    let ev = evaluate(&sys, &samples, &d, &sd, &params);
    let (blocks, g) = assemble(&sys, &lat, &ev, &d, &params);
    let cres = constraint_residual(&sys, &cons, &d);
    let mu = 1e-4;
    let mut lv = Vec::new();
    let step = constrained_step(&sys, &blocks, &g, mu, &cres, &mut lv).unwrap();
    // Dense H from the stored lower triangle.
    let n = 3 * sys.active_nodes.len();
    let m = 3 * cons.len();
    let mut kkt = DMatrix::<f64>::zeros(n + m, n + m);
    for j in 0..n {
        for k in sys.col_ptr[j]..sys.col_ptr[j + 1] {
            let i = sys.row_idx[k];
            let v = blocks[sys.scalar_src[k] as usize];
            kkt[(i, j)] = v;
            kkt[(j, i)] = v;
        }
        kkt[(j, j)] += mu;
    }
    for (ci, pw) in sys.cons_weights.iter().enumerate() {
        for c in 0..3 {
            for l in 0..64 {
                let a = sys.active_of[pw.nodes[l] as usize] as usize;
                kkt[(n + 3 * ci + c, 3 * a + c)] = pw.w[l];
                kkt[(3 * a + c, n + 3 * ci + c)] = pw.w[l];
            }
        }
    }
    let mut rhs = DVector::<f64>::zeros(n + m);
    for i in 0..n {
        rhs[i] = -g[i];
    }
    for i in 0..m {
        rhs[n + i] = cres[i];
    }
    let sol = kkt.lu().solve(&rhs).unwrap();
    let scale = sol.rows(0, n).amax();
    for i in 0..n {
        assert!((sol[i] - step[i]).abs() < 1e-8 * scale.max(1.0), "{i}: {} vs {}", sol[i], step[i]);
    }
    // The step meets the linearised constraints.
    let mut d_new = d.clone();
    for (a, &node) in sys.active_nodes.iter().enumerate() {
        for c in 0..3 {
            d_new[node as usize * 3 + c] += step[3 * a + c];
        }
    }
    let after = constraint_residual(&sys, &cons, &d_new);
    assert!(after.iter().all(|r| r.abs() < 1e-10), "{after:?}");
}

#[test]
fn bad_input_is_reported() {
    let (model, scan, cons) = problem();
    let p = fast_params();
    let err = fit(&model.vertices, &model.faces, &scan, &[(999_999, [0.0; 3])], &p);
    assert!(matches!(err, Err(RegisterError::BadConstraint { index: 0, .. })));
    let err = fit(&model.vertices, &model.faces, &scan, &[(0, [f64::NAN, 0.0, 0.0])], &p);
    assert!(matches!(err, Err(RegisterError::BadConstraint { .. })));
    let err = fit(&model.vertices, &[], &scan, &cons, &p);
    assert!(matches!(err, Err(RegisterError::BadModel(_))));
    let err = fit(&model.vertices, &[[0, 1, 99_999]], &scan, &cons, &p);
    assert!(matches!(err, Err(RegisterError::BadModel(_))));
    let bad = FitParams { levels: 0, ..fast_params() };
    assert!(matches!(fit(&model.vertices, &model.faces, &scan, &cons, &bad), Err(RegisterError::BadParameter(_))));
    // Per-vertex tangential factors: one per model vertex, finite and >= 0.
    let short = FitParams { tangential_weight: 1.0, tangential_vertex_weights: vec![1.0; 3], ..fast_params() };
    assert!(matches!(fit(&model.vertices, &model.faces, &scan, &cons, &short), Err(RegisterError::BadParameter(_))));
    let mut w = vec![1.0; model.vertices.len()];
    w[7] = -1.0;
    let negative = FitParams { tangential_weight: 1.0, tangential_vertex_weights: w, ..fast_params() };
    assert!(matches!(fit(&model.vertices, &model.faces, &scan, &cons, &negative), Err(RegisterError::BadParameter(_))));
    // One vertex with two different targets cannot be satisfied.
    let v = cons[0].0;
    let conflicting = [(v, [0.0, 0.0, 600.0]), (v, [1.0, 0.0, 600.0])];
    let one = FitParams { levels: 1, ..fast_params() };
    assert!(matches!(
        fit(&model.vertices, &model.faces, &scan, &conflicting, &one),
        Err(RegisterError::DegenerateConstraints(_))
    ));
    assert!(matches!(fit(&model.vertices, &model.faces, &scan[..5], &cons, &one), Err(RegisterError::Distance(_))));
}

#[test]
fn initial_fit_from_a_displaced_similar_model() {
    // The model is the generic shape scaled by 0.95, rotated and shifted; the
    // landmark pairs bring it back, ICP refines, the FFD recovers the warp.
    let (model, scan, cons) = problem();
    let off = Similarity {
        rotation: nalgebra::Rotation3::from_euler_angles(0.05, -0.04, 0.08).into_inner(),
        scale: 0.95,
        translation: Vector3::new(8.0, -5.0, 20.0),
    };
    let moved = off.apply_all(&model.vertices);
    let params = InitialFitParams { fit: fast_params(), ..Default::default() };
    let r = fit_initial(&moved, &model.faces, &scan, &cons, &params).unwrap();
    let (mean, _) = truth_error(&r.fit.vertices);
    assert!(mean < 0.05, "mean surface error {mean} mm");
    assert!(r.fit.constraint_residual_max < 0.01);
    assert!((r.landmark_transform.scale * 0.95 - 1.0).abs() < 0.03);
}

#[test]
fn a_wild_landmark_is_dropped_from_the_alignment_and_the_constraints() {
    // One landmark lifted 250 mm off (a wrong depth at a silhouette): the
    // alignment drops it, the others still bring the model back, and the fit
    // does not pin a vertex to the wild target.
    let (model, scan, mut cons) = problem();
    let off = Similarity {
        rotation: nalgebra::Rotation3::from_euler_angles(0.05, -0.04, 0.08).into_inner(),
        scale: 0.95,
        translation: Vector3::new(8.0, -5.0, 20.0),
    };
    let moved = off.apply_all(&model.vertices);
    let bad = 2;
    cons[bad].1[2] += 250.0;
    let params = InitialFitParams { fit: fast_params(), ..Default::default() };
    let r = fit_initial(&moved, &model.faces, &scan, &cons, &params).unwrap();
    assert_eq!(r.rejected.len(), 1, "{:?}", r.rejected);
    assert_eq!(r.rejected[0].0, bad);
    assert!(r.rejected[0].1 > 200.0);
    assert!(r.landmark_residual_max < params.landmark_outlier_mm);
    let (mean, _) = truth_error(&r.fit.vertices);
    assert!(mean < 0.05, "mean surface error {mean} mm");
    assert!((r.landmark_transform.scale * 0.95 - 1.0).abs() < 0.03);
    let v = cons[bad].0;
    assert!((v3(&r.fit.vertices[v]) - v3(&cons[bad].1)).norm() > 100.0);
    // Without the outlier test the same landmark is a hard constraint: the fit
    // pulls that vertex 250 mm out of the surface.
    let lax = InitialFitParams { landmark_outlier_mm: 1e9, ..params };
    let l = fit_initial(&moved, &model.faces, &scan, &cons, &lax).unwrap();
    assert!(l.rejected.is_empty());
    assert!((v3(&l.fit.vertices[v]) - v3(&cons[bad].1)).norm() < 0.01);
}

#[test]
fn fits_without_constraints() {
    let (model, scan, _) = problem();
    let params = FitParams { levels: 1, ..fast_params() };
    let r = fit(&model.vertices, &model.faces, &scan, &[], &params).unwrap();
    let (mean, _) = truth_error(&r.vertices);
    assert!(mean < 0.1, "mean surface error {mean} mm");
    assert_eq!(r.constraint_residual_max, 0.0);
    // The logged energies stay finite.
    assert!(r.energy.iter().all(|e| e.is_finite()));
}

/// The coarse multigrid operator is (for the data term exactly) the
/// Galerkin product P^T H P of the fine one.
#[test]
fn coarse_operator_matches_the_galerkin_product() {
    let (lat0, samples, sd, params) = plane_setup();
    let (lat, _) = lat0.refine_axes(&vec![0.0; lat0.num_params()], [Subdivide::Halve; 3]).unwrap();
    let params = FitParams {
        max_samples_per_cell: usize::MAX,
        solver: SolverParams { coarse_max_unknowns: 1, coarse_max_samples_per_cell: usize::MAX, ..Default::default() },
        ..params
    };
    let sys = build_level(&lat, &samples, &[], params.smoothness, usize::MAX).unwrap();
    let h = pcg::build_hierarchy(&lat, &sys, &samples, &[], &params).unwrap();
    assert!(!h.is_empty());
    let d = vec![0.0; lat.num_params()];
    let ev = evaluate(&sys, &samples, &d, &sd, &params);
    let (fb, _) = assemble(&sys, &lat, &ev, &d, &params);
    let cl = &h[0];
    let cev: Vec<Eval> = cl.sys.kept.iter().map(|&k| ev[k as usize]).collect();
    let (cb, _) = assemble(&cl.sys, &cl.lattice, &cev, &vec![0.0; cl.lattice.num_params()], &params);
    let fop = pcg::Op::new(&sys, std::borrow::Cow::Borrowed(&fb), 0.0);
    let cop = pcg::Op::new(&cl.sys, std::borrow::Cow::Borrowed(&cb), 0.0);
    let nc = cl.unknowns();
    let nf = 3 * sys.active_nodes.len();
    let mut rng = Rng(3);
    for _ in 0..3 {
        let vc: Vec<f64> = (0..nc).map(|_| rng.uniform() - 0.5).collect();
        let vf = cl.prolong(&vc, nf);
        let mut a = vec![0.0; nf];
        fop.apply(&vf, &mut a);
        let qf: f64 = vf.iter().zip(&a).map(|(x, y)| x * y).sum();
        let mut b = vec![0.0; nc];
        cop.apply(&vc, &mut b);
        let qc: f64 = vc.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!((qf - qc).abs() < 1e-9 * qc.abs(), "fine {qf} vs coarse {qc}");
    }
}

fn iterative(p: FitParams, tol: f64) -> FitParams {
    FitParams {
        solver: SolverParams { pcg_min_unknowns: 0, cg_rel_tol: tol, cg_max_iterations: 200, ..Default::default() },
        ..p
    }
}

/// With a tight tolerance the iterative solver finds the same constrained
/// minimiser as the direct one, and meets the constraints exactly.
#[test]
fn iterative_solver_matches_the_direct_solver() {
    let (model, scan, cons) = problem();
    let base = FitParams { levels: 1, max_iterations: 4, ..fast_params() };
    let direct = fit(&model.vertices, &model.faces, &scan, &cons, &base).unwrap();
    let pcg = fit(&model.vertices, &model.faces, &scan, &cons, &iterative(base.clone(), 1e-5)).unwrap();
    assert!(pcg.levels.iter().all(|l| l.iterative), "{:?}", pcg.levels);
    assert!(pcg.levels.iter().all(|l| l.cg_iterations > 0));
    assert!(pcg.constraint_residual_max < 1e-6, "{}", pcg.constraint_residual_max);
    let max_diff = direct.vertices.iter().zip(&pcg.vertices).map(|(a, b)| (v3(a) - v3(b)).norm()).fold(0.0, f64::max);
    // The deformation is 1-3 mm; the two fits (which stop at a relative
    // energy decrease of 1e-3, so at slightly different points) agree to a
    // fifth of the scan noise (0.05 mm).
    assert!(max_diff < 1e-2, "largest vertex difference {max_diff} mm");
    // The default (loose) tolerance still reaches the same accuracy.
    let loose = fit(&model.vertices, &model.faces, &scan, &cons, &iterative(fast_params(), 5e-2)).unwrap();
    let (mean, p99) = truth_error(&loose.vertices);
    assert!(mean < 0.05 && p99 < 0.3, "mean {mean}, p99 {p99}");
    assert!(loose.constraint_residual_max < 0.01);
}

#[test]
fn iterative_solver_is_bit_identical_across_thread_counts() {
    let (model, scan, cons) = problem();
    let params = iterative(FitParams { levels: 2, max_iterations: 2, ..fast_params() }, 1e-2);
    let run = |t: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .unwrap()
            .install(|| fit(&model.vertices, &model.faces, &scan, &cons, &params).unwrap())
    };
    let a = run(1);
    let b = run(2);
    let bits = |r: &FitResult| -> Vec<u64> {
        r.vertices.iter().flatten().chain(r.displacements.iter()).map(|x| x.to_bits()).collect()
    };
    assert_eq!(bits(&a), bits(&b));
}

/// `fit_with_scan` is `fit` with the distance function built outside; a
/// fit started from a result (`initial`) stays at it, and the temporal
/// prior holds the deformation at the initial one.
#[test]
fn fit_with_scan_initial_and_temporal_prior() {
    let (model, scan, cons) = problem();
    let params = fast_params();
    let a = fit(&model.vertices, &model.faces, &scan, &cons, &params).unwrap();
    let sd = ScanDistance::build(&scan, &params.distance).unwrap();
    let b = fit_with_scan(&model.vertices, &model.faces, &sd, &cons, &params).unwrap();
    assert_eq!(a.vertices, b.vertices);
    // Restart from the answer on its own lattice.
    let again = FitParams { levels: 1, initial: Some((a.lattice.clone(), a.displacements.clone())), ..params.clone() };
    let c = fit_with_scan(&model.vertices, &model.faces, &sd, &cons, &again).unwrap();
    assert_eq!(c.lattice, a.lattice);
    let (mean, _) = truth_error(&c.vertices);
    assert!(mean < 0.05, "{mean}");
    assert!(c.constraint_residual_max < 0.01);
    // A strong temporal prior toward a zero deformation keeps the model
    // close to the start (constraints are still met exactly).
    let zero = vec![0.0; a.lattice.num_params()];
    let held = FitParams {
        levels: 1,
        initial: Some((a.lattice.clone(), zero.clone())),
        temporal_weight: 1e6,
        ..params.clone()
    };
    let free = FitParams { temporal_weight: 0.0, ..held.clone() };
    let h = fit_with_scan(&model.vertices, &model.faces, &sd, &[], &held).unwrap();
    let f = fit_with_scan(&model.vertices, &model.faces, &sd, &[], &free).unwrap();
    let norm = |d: &[f64]| d.iter().map(|x| x * x).sum::<f64>().sqrt();
    assert!(
        norm(&h.displacements) < 0.05 * norm(&f.displacements),
        "{} vs {}",
        norm(&h.displacements),
        norm(&f.displacements)
    );
    // Bad initial data is reported.
    let bad = FitParams { initial: Some((a.lattice.clone(), vec![0.0; 5])), ..params };
    assert!(matches!(
        fit_with_scan(&model.vertices, &model.faces, &sd, &cons, &bad),
        Err(RegisterError::BadParameter(_))
    ));
}

/// One constrained step: projected PCG with a tight tolerance gives the
/// direct (KKT Schur complement) step.
#[test]
fn pcg_step_matches_the_direct_step() {
    let (lat0, samples, sd, params) = plane_setup();
    let (lat, _) = lat0.refine_axes(&vec![0.0; lat0.num_params()], [Subdivide::Halve; 3]).unwrap();
    let cons: Vec<(Vector3<f64>, Vector3<f64>)> = [3usize, 50, 120, 222]
        .iter()
        .map(|&i| {
            let p = samples[i].pos;
            (p, p + Vector3::new(0.5, -0.3, 1.0))
        })
        .collect();
    let params = iterative(params, 1e-12);
    let sys = build_level(&lat, &samples, &cons, params.smoothness, usize::MAX).unwrap();
    let h = pcg::build_hierarchy(&lat, &sys, &samples, &cons, &params).unwrap();
    assert!(!h.is_empty());
    let d = vec![0.0; lat.num_params()];
    let ev = evaluate(&sys, &samples, &d, &sd, &params);
    let (blocks, g) = assemble(&sys, &lat, &ev, &d, &params);
    let cres = constraint_residual(&sys, &cons, &d);
    let mu = 1e-4;
    let mut lv = Vec::new();
    let direct = constrained_step(&sys, &blocks, &g, mu, &cres, &mut lv).unwrap();
    let mut cache = Vec::new();
    let it = pcg::pcg_step(&sys, &h, &blocks, &g, mu, &cres, &ev, 0.0, None, &mut cache, &params).unwrap();
    assert!(it.iterations > 0);
    let scale = direct.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    for (i, (a, b)) in direct.iter().zip(&it.step).enumerate() {
        assert!((a - b).abs() < 1e-6 * scale, "{i}: {a} vs {b}");
    }
    let mut d_new = d.clone();
    for (a, &node) in sys.active_nodes.iter().enumerate() {
        for c in 0..3 {
            d_new[node as usize * 3 + c] += it.step[3 * a + c];
        }
    }
    let after = constraint_residual(&sys, &cons, &d_new);
    assert!(after.iter().all(|r| r.abs() < 1e-9), "{after:?}");
}

/// Model vertices, model triangles, scan points.
type Problem2 = (Vec<[f64; 3]>, Vec<[u32; 3]>, Vec<[f64; 3]>);

/// A flat sheet (1 mm grid, 40 x 40 mm at z = 500) over a camera-frame depth
/// map (0.5 mm pixels) of the plane z = 500 with a groove along y: floor 6 mm
/// deep for |x| < 2 mm, its walls (2 < |x| < 4 mm on the plane) not decoded.
/// Over the groove the plane's rim (at most 4 mm away) is nearer than the floor.
fn groove_problem() -> Problem2 {
    let n = 41;
    let mut verts = Vec::new();
    for j in 0..n {
        for i in 0..n {
            verts.push([i as f64 - 20.0, j as f64 - 20.0, 500.0]);
        }
    }
    let mut faces = Vec::new();
    for j in 0..n - 1 {
        for i in 0..n - 1 {
            let a = (j * n + i) as u32;
            // Counter-clockwise seen from the camera: normals toward it (-z).
            faces.push([a, a + n as u32 + 1, a + 1]);
            faces.push([a, a + n as u32, a + n as u32 + 1]);
        }
    }
    let mut scan = Vec::new();
    for j in -60..=60 {
        for i in -60..=60 {
            let ray = [i as f64 / 1000.0, j as f64 / 1000.0, 1.0];
            let x = ray[0] * 500.0;
            if x.abs() > 2.0 && x.abs() < 4.0 {
                continue;
            }
            let z = if x.abs() <= 2.0 { 506.0 } else { 500.0 };
            scan.push([ray[0] * z, ray[1] * z, z]);
        }
    }
    (verts, faces, scan)
}

#[test]
fn line_of_sight_pulls_a_bridging_sheet_into_a_decoded_groove() {
    use crate::register::kernel::distance::LineOfSight;
    let (verts, faces, scan) = groove_problem();
    let base = FitParams {
        lattice: LatticeStart::CellSize(16.0),
        levels: 3,
        min_cell_size: [2.0, 2.0, 25.0],
        smoothness: 2.0,
        // fit.initial's hold on sliding: the distance data leave a flat sheet free to slide.
        tangential_weight: 0.003,
        max_iterations: 10,
        ..Default::default()
    };
    let with = FitParams {
        distance: ScanDistanceParams { line_of_sight: Some(LineOfSight::default()), ..Default::default() },
        ..base.clone()
    };
    let centre = |v: &[[f64; 3]]| {
        let z: Vec<f64> = v.iter().filter(|p| p[0].abs() < 1.0 && p[1].abs() < 12.0).map(|p| p[2]).collect();
        z.iter().sum::<f64>() / z.len() as f64
    };
    let flat = |v: &[[f64; 3]], from: f64| {
        v.iter().filter(|p| p[0].abs() > from && p[1].abs() < 12.0).map(|p| (p[2] - 500.0).abs()).fold(0.0, f64::max)
    };
    let plain = fit(&verts, &faces, &scan, &[], &base).unwrap();
    assert!(!ScanDistance::build(&scan, &base.distance).unwrap().has_line_of_sight());
    let sight = fit(&verts, &faces, &scan, &[], &with).unwrap();
    // Without the fallback every sample over the groove matches the rim of
    // the plane's data and is rejected: the sheet bridges the groove.
    assert!(centre(&plain.vertices) < 500.5, "plain fit's centre at z = {}", centre(&plain.vertices));
    // With it, the camera sees the floor through the sheet, which goes down
    // to it (the groove floor is at z = 506).
    let c = centre(&sight.vertices);
    assert!((c - 506.0).abs() < 0.5, "centre line at z = {c}, floor at 506");
    // The plane's data are matched as before; the bending energy spreads the
    // groove's pull over about one finest cell (2.5 mm) beyond its rim.
    assert!(flat(&plain.vertices, 9.0) < 0.05, "{}", flat(&plain.vertices, 9.0));
    assert!(flat(&sight.vertices, 12.0) < 0.05, "{}", flat(&sight.vertices, 12.0));
    assert!(flat(&sight.vertices, 9.0) < 0.15, "{}", flat(&sight.vertices, 9.0));
}
