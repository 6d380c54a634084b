use super::*;

/// Small deterministic generator for test data (xorshift).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.next()
    }
}

fn test_lattice() -> Lattice {
    Lattice::new(Vector3::new(-10.0, -5.0, 2.0), Vector3::new(4.0, 3.0, 5.0), [5, 4, 3]).unwrap()
}

fn random_d(lat: &Lattice, rng: &mut Rng, amp: f64) -> Vec<f64> {
    (0..lat.num_params()).map(|_| rng.range(-amp, amp)).collect()
}

fn random_point(lat: &Lattice, rng: &mut Rng) -> Vector3<f64> {
    let mut p = Vector3::zeros();
    for a in 0..3 {
        p[a] = lat.origin[a] + rng.next() * lat.cells[a] as f64 * lat.spacing[a];
    }
    p
}

#[test]
fn weights_partition_of_unity_and_nonnegative() {
    let lat = test_lattice();
    let mut rng = Rng(7);
    for _ in 0..200 {
        let p = random_point(&lat, &mut rng);
        let w = lat.weights(&p);
        let s: f64 = w.w.iter().sum();
        assert!((s - 1.0).abs() < 1e-14, "sum {s}");
        assert!(w.w.iter().all(|&x| x >= 0.0));
        assert!(w.nodes.windows(2).all(|n| n[0] < n[1]));
        let g = lat.weight_gradients(&p);
        for a in 0..3 {
            let gs: f64 = g.iter().map(|v| v[a]).sum();
            assert!(gs.abs() < 1e-13);
        }
    }
}

#[test]
fn zero_displacement_is_identity() {
    let lat = test_lattice();
    let d = vec![0.0; lat.num_params()];
    let mut rng = Rng(3);
    let pts: Vec<[f64; 3]> = (0..50)
        .map(|_| {
            let p = random_point(&lat, &mut rng);
            [p[0], p[1], p[2]]
        })
        .collect();
    let out = lat.deform(&d, &pts).unwrap();
    assert_eq!(out, pts);
    let j = lat.spatial_jacobian(&d, &Vector3::new(0.0, 0.0, 5.0)).unwrap();
    assert_eq!(j, Matrix3::identity());
}

#[test]
fn constant_and_affine_displacements_are_reproduced() {
    // Cubic B-splines reproduce affine functions when the control values are
    // the affine function sampled at the node positions.
    let lat = test_lattice();
    let dims = lat.dims();
    let a = Matrix3::new(0.1, -0.2, 0.05, 0.3, 0.0, -0.1, 0.02, 0.04, 0.2);
    let t = Vector3::new(1.0, -2.0, 0.5);
    let mut d = vec![0.0; lat.num_params()];
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let p = lat.node_position(i, j, k);
                let v = a * p + t;
                let n = lat.node_index(i, j, k) * 3;
                d[n..n + 3].copy_from_slice(v.as_slice());
            }
        }
    }
    let mut rng = Rng(11);
    for _ in 0..50 {
        let p = random_point(&lat, &mut rng);
        let disp = lat.displacement(&d, &p).unwrap();
        assert!((disp - (a * p + t)).norm() < 1e-12);
        let jac = lat.spatial_jacobian(&d, &p).unwrap();
        assert!((jac - (Matrix3::identity() + a)).norm() < 1e-12);
    }
    assert!(lat.bending_energy(&d).unwrap().abs() < 1e-9);
}

#[test]
fn jacobian_wrt_controls_matches_finite_differences() {
    let lat = test_lattice();
    let mut rng = Rng(5);
    let d = random_d(&lat, &mut rng, 2.0);
    let p = random_point(&lat, &mut rng);
    let pw = lat.jacobian(&[[p[0], p[1], p[2]]]).rows[0];
    let h = 1e-3;
    for l in [0usize, 13, 37, 63] {
        for comp in 0..3 {
            let idx = pw.nodes[l] as usize * 3 + comp;
            let mut dp = d.clone();
            let mut dm = d.clone();
            dp[idx] += h;
            dm[idx] -= h;
            let fd = (lat.deform_point(&dp, &p).unwrap() - lat.deform_point(&dm, &p).unwrap()) / (2.0 * h);
            for r in 0..3 {
                let expect = if r == comp { pw.w[l] } else { 0.0 };
                assert!((fd[r] - expect).abs() < 1e-9, "{} vs {}", fd[r], expect);
            }
        }
    }
    // A node outside the support has no influence.
    let outside = (0..lat.num_nodes()).find(|n| !pw.nodes.contains(&(*n as u32))).unwrap();
    let mut dp = d.clone();
    dp[outside * 3] += 1.0;
    assert_eq!(lat.deform_point(&dp, &p).unwrap(), lat.deform_point(&d, &p).unwrap());
    // The sparse Jacobian applied to d equals the displacement.
    let disp = SparseWeights { num_nodes: lat.num_nodes(), rows: vec![pw] }.apply(&d)[0];
    assert!((disp - lat.displacement(&d, &p).unwrap()).norm() < 1e-12);
}

#[test]
fn spatial_jacobian_matches_finite_differences() {
    let lat = test_lattice();
    let mut rng = Rng(9);
    let d = random_d(&lat, &mut rng, 1.5);
    for _ in 0..20 {
        let p = random_point(&lat, &mut rng);
        let j = lat.spatial_jacobian(&d, &p).unwrap();
        let h = 1e-5;
        for c in 0..3 {
            let mut e = Vector3::zeros();
            e[c] = h;
            let fd = (lat.deform_point(&d, &(p + e)).unwrap() - lat.deform_point(&d, &(p - e)).unwrap()) / (2.0 * h);
            for r in 0..3 {
                assert!((fd[r] - j[(r, c)]).abs() < 1e-6, "({r},{c}) {} vs {}", fd[r], j[(r, c)]);
            }
        }
    }
}

#[test]
fn transformed_normal_is_orthogonal_to_deformed_tangents() {
    let lat = test_lattice();
    let mut rng = Rng(21);
    let d = random_d(&lat, &mut rng, 0.5);
    let p = random_point(&lat, &mut rng);
    let n = Vector3::new(0.3, -0.5, 0.8).normalize();
    let t1 = n.cross(&Vector3::x()).normalize();
    let t2 = n.cross(&t1);
    let j = lat.spatial_jacobian(&d, &p).unwrap();
    let nn = lat.transform_normal(&d, &p, &n).unwrap().unwrap();
    assert!((nn.norm() - 1.0).abs() < 1e-12);
    assert!((nn.dot(&(j * t1))).abs() < 1e-12);
    assert!((nn.dot(&(j * t2))).abs() < 1e-12);
}

#[test]
fn refinement_is_exact() {
    let lat = test_lattice();
    let mut rng = Rng(13);
    let d = random_d(&lat, &mut rng, 3.0);
    let (fine, df) = lat.refine(&d).unwrap();
    assert_eq!(fine.cells, [10, 8, 6]);
    assert_eq!(df.len(), fine.num_params());
    for _ in 0..300 {
        let p = random_point(&lat, &mut rng);
        let a = lat.deform_point(&d, &p).unwrap();
        let b = fine.deform_point(&df, &p).unwrap();
        assert!((a - b).norm() < 1e-11, "{a} vs {b}");
        let ja = lat.spatial_jacobian(&d, &p).unwrap();
        let jb = fine.spatial_jacobian(&df, &p).unwrap();
        assert!((ja - jb).norm() < 1e-10);
    }
    // Bending energy is a property of the deformation, not of the lattice.
    let ea = lat.bending_energy(&d).unwrap();
    let eb = fine.bending_energy(&df).unwrap();
    assert!((ea - eb).abs() < 1e-9 * ea.abs().max(1.0), "{ea} vs {eb}");
}

#[test]
fn bending_energy_of_quadratics_is_analytic() {
    let lat = test_lattice();
    let dims = lat.dims();
    let vol: f64 = (0..3).map(|a| lat.cells[a] as f64 * lat.spacing[a]).product();
    // Component 0 carries x^2 (f_xx = 2, energy 4 V); component 1 carries x*y
    // (f_xy = 1, energy 2 * 1 * V).
    let mut d = vec![0.0; lat.num_params()];
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let p = lat.node_position(i, j, k);
                let n = lat.node_index(i, j, k) * 3;
                d[n] = p[0] * p[0];
                d[n + 1] = p[0] * p[1];
            }
        }
    }
    let e = lat.bending_energy(&d).unwrap();
    assert!((e - 6.0 * vol).abs() < 1e-9 * vol, "{e} vs {}", 6.0 * vol);
}

#[test]
fn bad_input_is_reported() {
    assert!(matches!(
        Lattice::new(Vector3::zeros(), Vector3::repeat(1.0), [0, 1, 1]),
        Err(FfdError::ZeroCells { axis: 0 })
    ));
    assert!(Lattice::new(Vector3::zeros(), Vector3::new(1.0, -1.0, 1.0), [1, 1, 1]).is_err());
    assert!(matches!(Lattice::around_points(&[], [2, 2, 2], 1.0), Err(FfdError::NoPoints)));
    assert!(matches!(
        Lattice::around_points(&[[0.0, f64::NAN, 0.0]], [2, 2, 2], 1.0),
        Err(FfdError::NonFinite { index: 0 })
    ));
    let lat = test_lattice();
    assert!(matches!(lat.deform(&[0.0; 5], &[[0.0; 3]]), Err(FfdError::DisplacementLength { .. })));
}

#[test]
fn refinement_along_some_axes_is_exact() {
    let lat = test_lattice();
    let mut rng = Rng(17);
    let d = random_d(&lat, &mut rng, 2.0);
    let (fine, df) = lat.refine_axes(&d, [Subdivide::Halve, Subdivide::Keep, Subdivide::Halve]).unwrap();
    assert_eq!(fine.cells, [10, 4, 6]);
    for _ in 0..100 {
        let p = random_point(&lat, &mut rng);
        let a = lat.deform_point(&d, &p).unwrap();
        let b = fine.deform_point(&df, &p).unwrap();
        assert!((a - b).norm() < 1e-11);
    }
}
