use super::*;

/// A UV sphere of radius r centred at c.
fn sphere(c: [f64; 3], r: f64, nu: usize, nv: usize) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
    let mut v = Vec::new();
    for j in 0..=nv {
        let th = std::f64::consts::PI * j as f64 / nv as f64;
        for i in 0..nu {
            let ph = std::f64::consts::TAU * i as f64 / nu as f64;
            v.push([c[0] + r * th.sin() * ph.cos(), c[1] + r * th.sin() * ph.sin(), c[2] + r * th.cos()]);
        }
    }
    let mut f = Vec::new();
    for j in 0..nv {
        for i in 0..nu {
            let a = (j * nu + i) as u32;
            let b = (j * nu + (i + 1) % nu) as u32;
            let c2 = a + nu as u32;
            let d = b + nu as u32;
            f.push([a, b, d]);
            f.push([a, d, c2]);
        }
    }
    (v, f)
}

fn brute(p: [f64; 3], v: &[[f64; 3]], f: &[[u32; 3]]) -> f64 {
    f.iter()
        .map(|t| {
            let q = closest_point_on_triangle(p, v[t[0] as usize], v[t[1] as usize], v[t[2] as usize]);
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        })
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn closest_point_cases() {
    let (a, b, c) = ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
    // Interior: projection onto the plane.
    let q = closest_point_on_triangle([0.2, 0.3, 5.0], a, b, c);
    assert!((q[0] - 0.2).abs() < 1e-15 && (q[1] - 0.3).abs() < 1e-15 && q[2] == 0.0);
    // Vertex and edge regions.
    assert_eq!(closest_point_on_triangle([-1.0, -1.0, 0.0], a, b, c), a);
    let q = closest_point_on_triangle([0.5, -2.0, 1.0], a, b, c);
    assert!((q[0] - 0.5).abs() < 1e-15 && q[1].abs() < 1e-15);
    let q = closest_point_on_triangle([1.0, 1.0, 0.0], a, b, c);
    assert!((q[0] - 0.5).abs() < 1e-15 && (q[1] - 0.5).abs() < 1e-15);
    // Degenerate triangle stays finite.
    let q = closest_point_on_triangle([0.3, 0.1, 0.0], a, a, b);
    assert!(q.iter().all(|x| x.is_finite()));
}

/// `n` pseudo-random points in a cube of side `span` around (0, 0, 700).
fn random_points(seed: u64, n: usize, span: f64) -> Vec<[f64; 3]> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            let mut p = [0.0; 3];
            for c in p.iter_mut() {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                *c = ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * span;
            }
            p[2] += 700.0;
            p
        })
        .collect()
}

#[test]
fn bvh_matches_brute_force() {
    let (v, f) = sphere([1.0, -2.0, 700.0], 80.0, 24, 12);
    let bvh = MeshBvh::new(&v, &f).unwrap();
    for p in random_points(12345, 300, 240.0) {
        let d = bvh.distance(p);
        assert!((d - brute(p, &v, &f)).abs() < 1e-9);
    }
}

#[test]
fn refitted_hierarchy_and_bounded_queries_match_a_fresh_build() {
    let (v, f) = sphere([1.0, -2.0, 700.0], 80.0, 24, 12);
    let bvh = MeshBvh::new(&v, &f).unwrap();
    // A later frame: the sphere squashed, bulged and moved by 30 mm.
    let w: Vec<[f64; 3]> = v
        .iter()
        .map(|p| [p[0] * 1.2 + 30.0, p[1] * 0.8 + 0.02 * p[0] * p[0] / 80.0, p[2] - 10.0 + 0.1 * p[1]])
        .collect();
    let fresh = MeshBvh::new(&w, &f).unwrap();
    let refit = bvh.refit(&w, &f).unwrap();
    for p in random_points(777, 300, 260.0) {
        let d = fresh.distance(p);
        assert!((d - brute(p, &w, &f)).abs() < 1e-9);
        assert_eq!(refit.distance(p).to_bits(), d.to_bits());
        // A bound from any mesh point (here vertex 5) gives the same distance; so does
        // a bound that is exactly the distance, and one below it (falls back).
        let b = (0..3).map(|k| (p[k] - w[5][k]).powi(2)).sum::<f64>().sqrt();
        assert_eq!(refit.distance_within(p, b).to_bits(), d.to_bits());
        assert_eq!(fresh.distance_within(p, d).to_bits(), d.to_bits());
        assert_eq!(fresh.distance_within(p, 0.5 * d).to_bits(), d.to_bits());
    }
    assert!(bvh.refit(&w[..10], &f).is_err());
    let mut bad = w.clone();
    bad[3][1] = f64::NAN;
    assert!(bvh.refit(&bad, &f).is_err());
}

#[test]
fn summary_figures_and_completeness() {
    // Plane z = 100, points at known heights.
    let v = vec![[-10.0, -10.0, 100.0], [10.0, -10.0, 100.0], [10.0, 10.0, 100.0], [-10.0, 10.0, 100.0]];
    let f = vec![[0, 1, 2], [0, 2, 3]];
    let pts: Vec<[f64; 3]> = (0..5).map(|i| [0.0, 0.0, 100.0 + [0.1, -0.2, 0.3, 2.0, 0.0][i]]).collect();
    let px = vec![[0u16, 0], [1, 0], [2, 0], [3, 0], [0, 1]];
    let mask = vec![true, true, true, true, true, false];
    let r = evaluate_depth(
        &pts,
        &px,
        &v,
        &f,
        Some(Visibility { width: 3, height: 2, mask: &mask }),
        &EvalParams::default(),
    )
    .unwrap();
    assert_eq!(r.count, 5);
    assert_eq!(r.over_threshold, 1);
    let rms = ((0.01 + 0.04 + 0.09 + 4.0) / 5.0f64).sqrt();
    assert!((r.rms - rms).abs() < 1e-12);
    assert!((r.median - 0.2).abs() < 1e-12);
    // numpy: percentile([0,0.1,0.2,0.3,2.0], 99) = 0.3 + 0.96 * 1.7
    assert!((r.p99 - (0.3 + 0.96 * 1.7)).abs() < 1e-12);
    // Pixel (3,0) is outside the 3-wide image; 4 of 5 visible pixels were decoded.
    assert_eq!(r.outside_mask, Some(1));
    assert!((r.completeness.unwrap() - 0.8).abs() < 1e-12);
}

#[test]
fn bad_inputs() {
    assert!(MeshBvh::new(&[[0.0; 3]], &[]).is_err());
    assert!(MeshBvh::new(&[[0.0; 3]], &[[0, 1, 2]]).is_err());
    assert!(MeshBvh::new(&[[f64::NAN, 0.0, 0.0]; 3], &[[0, 1, 2]]).is_err());
    let v = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
    let r = evaluate_depth(&[[f64::NAN, 0.0, 0.0]], &[], &v, &[[0, 1, 2]], None, &EvalParams::default()).unwrap();
    assert_eq!((r.count, r.invalid), (0, 1));
    assert!(r.rms.is_finite() && r.p99.is_finite());
}
