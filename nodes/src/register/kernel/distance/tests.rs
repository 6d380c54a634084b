use super::*;

/// A tilted planar grid facing the camera: z = 500 + 0.1 x, spacing 1 mm,
/// with a square hole of half-width `hole` around (0, 0).
fn plane_scan(half: i32, hole: f64) -> Vec<[f64; 3]> {
    let mut pts = Vec::new();
    for j in -half..=half {
        for i in -half..=half {
            let (x, y) = (i as f64, j as f64);
            if x.abs() < hole && y.abs() < hole {
                continue;
            }
            pts.push([x, y, 500.0 + 0.1 * x]);
        }
    }
    pts
}

#[test]
fn signed_distance_of_a_plane_is_exact_and_positive_toward_camera() {
    let scan = plane_scan(20, 0.0);
    let sd = ScanDistance::build(&scan, &ScanDistanceParams::default()).unwrap();
    assert_eq!(sd.num_kept(), scan.len());
    let n_true = Vector3::new(0.1, 0.0, -1.0).normalize();
    for (q, off) in
        [(Vector3::new(2.3, -4.1, 0.0), 3.0), (Vector3::new(-5.0, 1.5, 0.0), -2.0), (Vector3::new(0.4, 0.2, 0.0), 0.0)]
    {
        let base = Vector3::new(q[0], q[1], 500.0 + 0.1 * q[0]);
        let p = base + off * n_true;
        let m = sd.query(&p);
        assert!((m.signed - off).abs() < 1e-9, "{} vs {off}", m.signed);
        assert!((sd.distance(&p, Sign::Unsigned) - off.abs()).abs() < 1e-9);
        assert!((m.normal - n_true).norm() < 1e-9);
        assert!(m.usable());
    }
}

#[test]
fn rims_and_holes_are_flagged() {
    let scan = plane_scan(20, 4.0);
    let sd = ScanDistance::build(&scan, &ScanDistanceParams::default()).unwrap();
    // Outer rim and hole rim are flagged, the interior is not.
    for (_, p, _, b) in sd.kept() {
        let (ax, ay) = (p[0].abs(), p[1].abs());
        let outer = ax >= 20.0 || ay >= 20.0;
        let hole_rim = ax.max(ay) <= 4.0 && ax.min(ay) <= 2.0;
        let interior = ax <= 17.0 && ay <= 17.0 && ax.max(ay) >= 7.0;
        if outer || hole_rim {
            assert!(b, "rim point {p:?} not flagged");
        }
        if interior {
            assert!(!b, "interior point {p:?} flagged");
        }
    }
    // A query over the centre of the hole is not usable; one over the data is.
    assert!(!sd.query(&Vector3::new(0.0, 0.0, 499.0)).usable());
    assert!(sd.query(&Vector3::new(10.0, 10.0, 499.0)).usable());
    // So is a query beyond the outer rim.
    assert!(!sd.query(&Vector3::new(26.0, 0.0, 500.0)).usable());
}

#[test]
fn outliers_are_removed() {
    let mut scan = plane_scan(15, 0.0);
    let n_surface = scan.len();
    // Stray points far from the surface and from each other.
    for i in 0..20 {
        let f = i as f64;
        scan.push([-40.0 + 4.0 * f, 30.0 - 3.0 * f, 420.0 + 3.0 * f]);
    }
    let sd = ScanDistance::build(&scan, &ScanDistanceParams::default()).unwrap();
    assert_eq!(sd.num_kept(), n_surface);
    assert!(sd.kept().all(|(orig, _, _, _)| (orig as usize) < n_surface));
}

#[test]
fn bad_scans_are_reported() {
    let p = ScanDistanceParams::default();
    assert!(matches!(ScanDistance::build(&[[0.0; 3]; 4], &p), Err(DistanceError::TooFewPoints { .. })));
    let mut scan = plane_scan(5, 0.0);
    scan[3][1] = f64::NAN;
    assert!(matches!(ScanDistance::build(&scan, &p), Err(DistanceError::NonFinite { index: 3 })));
    let bad = ScanDistanceParams { normal_neighbours: 2, ..p };
    assert!(ScanDistance::build(&plane_scan(5, 0.0), &bad).is_err());
}

#[test]
fn robust_weights_are_the_loss_derivative() {
    for loss in [RobustLoss::Squared, RobustLoss::Huber { k: 1.3 }, RobustLoss::GemanMcClure { s: 0.7 }] {
        assert!(loss.validate().is_ok());
        for r in [-3.0, -0.5, 0.2, 1.0, 2.5] {
            let h = 1e-6;
            let d = (loss.rho(r + h) - loss.rho(r - h)) / (2.0 * h);
            assert!((loss.irls_weight(r) - d / (2.0 * r)).abs() < 1e-6);
        }
        assert!((loss.rho(1e-4) - 1e-8).abs() < 1e-12);
    }
    assert!(RobustLoss::Huber { k: -1.0 }.validate().is_err());
}

// ---- narrow-band grid (`grid`) ----

fn grid_params(cell: f64, band: f64) -> ScanDistanceParams {
    ScanDistanceParams {
        method: DistanceMethod::Grid(GridParams { cell, band, max_candidates: 96 }),
        ..ScanDistanceParams::default()
    }
}

/// Asserts that the grid answers exactly as the tree at every query, and
/// returns how many queries the grid answered itself.
fn assert_same(tree: &ScanDistance, grid: &ScanDistance, qs: &[Vector3<f64>]) -> usize {
    let mut covered = 0;
    for q in qs {
        let (a, b) = (tree.query(q), grid.query(q));
        assert_eq!(a, b, "query {q:?}");
        covered += grid.grid_covers(q) as usize;
    }
    covered
}

/// A deterministic uniform sequence in [0, 1).
fn uniforms(seed: u64) -> impl FnMut() -> f64 {
    let mut s = seed;
    move || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((s >> 11) as f64) / ((1u64 << 53) as f64)
    }
}

#[test]
fn grid_answers_equal_the_tree_on_a_face_scan() {
    use crate::register::kernel::fit::synthetic;
    // Noise, a 12 mm hole and 2 % stray points.
    let scan = synthetic::scan(&synthetic::ScanSpec { n: 90, ..Default::default() });
    let tree = ScanDistance::build(&scan, &ScanDistanceParams::default()).unwrap();
    for (cell, band) in [(1.0, 2.0), (2.0, 0.0), (0.7, 3.0)] {
        let grid = ScanDistance::build(&scan, &grid_params(cell, band)).unwrap();
        assert_eq!(grid.num_kept(), tree.num_kept());
        assert!(grid.kept().eq(tree.kept()));
        let mut u = uniforms(7);
        let mut qs = Vec::new();
        for _ in 0..4000 {
            let (x, y) = (170.0 * u() - 85.0, 210.0 * u() - 105.0);
            let s = synthetic::warp(&synthetic::shape(x, y));
            // Mostly near the surface, some far off it.
            let dz = if u() < 0.8 { 8.0 * u() - 4.0 } else { 60.0 * u() - 30.0 };
            qs.push(Vector3::new(s[0], s[1], s[2] + dz));
        }
        let covered = assert_same(&tree, &grid, &qs);
        // Band 0 keeps only the cells holding points (a layer 1-2 cells thick).
        let want = if band > 0.0 { qs.len() / 2 } else { qs.len() / 10 };
        assert!(covered > want, "cell {cell}: grid answered only {covered} queries");
        assert!(covered < qs.len(), "cell {cell}: no query fell back to the tree");
        let st = grid.grid_stats().unwrap();
        assert!(st.cells > 0 && st.candidates >= st.cells);
    }
}

#[test]
fn grid_band_edges_and_fallback() {
    // Plane z = 500 + 0.1 x, spacing 1 mm, over [-20, 20]^2.
    let scan = plane_scan(20, 0.0);
    let tree = ScanDistance::build(&scan, &ScanDistanceParams::default()).unwrap();
    let (cell, band) = (1.0, 2.0);
    let grid = ScanDistance::build(&scan, &grid_params(cell, band)).unwrap();
    let n = Vector3::new(0.1, 0.0, -1.0).normalize();
    let mut qs = Vec::new();
    for &(x, y) in &[(3.3, -2.7), (-11.1, 7.9), (0.05, 0.45)] {
        let base = Vector3::new(x, y, 500.0 + 0.1 * x);
        for k in -40..=40 {
            let o = 0.25 * k as f64;
            let q = base + o * n;
            qs.push(q);
            // Within `band` of the data: always in the band.
            if o.abs() <= band {
                assert!(grid.grid_covers(&q), "offset {o} not in the band");
            }
            // Beyond the dilated cells (band + one cell diagonal): never.
            if o.abs() > band + 2.0 * cell * 3f64.sqrt() {
                assert!(!grid.grid_covers(&q), "offset {o} in the band");
            }
        }
    }
    // Beyond the scan's rim and far away: the tree answers, flags agree.
    for q in [Vector3::new(30.0, 0.0, 503.0), Vector3::new(0.0, 0.0, 300.0), Vector3::new(1e9, -1e9, 0.0)] {
        assert!(!grid.grid_covers(&q));
        qs.push(q);
    }
    assert!(!grid.query(&Vector3::new(30.0, 0.0, 503.0)).usable());
    // The rim of the band itself, on a cell boundary and just inside / outside it.
    let edge = 20.0 + band;
    for dx in [-1e-9, 0.0, 1e-9, 0.5] {
        qs.push(Vector3::new(edge + dx, 0.0, 500.0 + 0.1 * (edge + dx)));
    }
    assert_same(&tree, &grid, &qs);
    // A NaN query goes to the tree too.
    let nan = Vector3::new(f64::NAN, 0.0, 500.0);
    assert!(!grid.grid_covers(&nan));
    assert_eq!(grid.query(&nan).point, tree.query(&nan).point);
}

#[test]
fn grid_keeps_hole_and_rim_flags() {
    let scan = plane_scan(20, 4.0);
    let tree = ScanDistance::build(&scan, &ScanDistanceParams::default()).unwrap();
    let grid = ScanDistance::build(&scan, &grid_params(1.0, 2.0)).unwrap();
    let mut qs = Vec::new();
    let mut u = uniforms(3);
    for _ in 0..3000 {
        let (x, y) = (50.0 * u() - 25.0, 50.0 * u() - 25.0);
        qs.push(Vector3::new(x, y, 500.0 + 0.1 * x + 6.0 * u() - 3.0));
    }
    let covered = assert_same(&tree, &grid, &qs);
    assert!(covered > 1000);
    // Over the hole's centre: 4 mm from the data, outside the band, flagged
    // off the surface by the tree; near the hole's rim: in the band and
    // flagged the same way.
    let centre = Vector3::new(0.0, 0.0, 499.5);
    assert!(!grid.grid_covers(&centre) && !grid.query(&centre).usable());
    let rim = Vector3::new(3.2, 0.3, 500.0);
    assert!(grid.grid_covers(&rim));
    let (a, b) = (tree.query(&rim), grid.query(&rim));
    assert_eq!(a, b);
    assert!(b.at_boundary || b.off_surface);
}

#[test]
fn grid_breaks_ties_like_the_tree() {
    // An exact integer lattice in the plane z = 0: queries at half-integer
    // positions are equidistant from 2 or 4 points.
    let mut scan = Vec::new();
    for j in 0..15 {
        for i in 0..15 {
            scan.push([i as f64, j as f64, 0.0]);
        }
    }
    // Scramble the scan order so ids do not follow positions.
    let mut u = uniforms(11);
    for i in (1..scan.len()).rev() {
        let j = (u() * (i + 1) as f64) as usize;
        scan.swap(i, j);
    }
    let p = ScanDistanceParams { outlier_factor: f64::INFINITY, ..ScanDistanceParams::default() };
    let tree = ScanDistance::build(&scan, &p).unwrap();
    for cell in [0.5, 1.0, 3.0] {
        let grid = ScanDistance::build(
            &scan,
            &ScanDistanceParams {
                method: DistanceMethod::Grid(GridParams { cell, ..Default::default() }),
                ..p.clone()
            },
        )
        .unwrap();
        let mut qs = Vec::new();
        for j in 0..28 {
            for i in 0..28 {
                qs.push(Vector3::new(0.5 * i as f64, 0.5 * j as f64, 0.5));
            }
        }
        let covered = assert_same(&tree, &grid, &qs);
        assert!(covered > qs.len() / 2, "cell {cell}: grid answered only {covered} queries");
    }
}

#[test]
fn grid_is_the_same_with_one_and_two_threads() {
    use crate::register::kernel::fit::synthetic;
    let scan = synthetic::scan(&synthetic::ScanSpec { n: 80, ..Default::default() });
    let build = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| ScanDistance::build(&scan, &grid_params(1.0, 2.0)).unwrap())
    };
    let (a, b) = (build(1), build(2));
    assert_eq!(a.grid_stats(), b.grid_stats());
    let (ga, gb) = (a.grid.as_ref().unwrap(), b.grid.as_ref().unwrap());
    assert!(ga.lists() == gb.lists());
    let qs: Vec<[f64; 3]> = scan.iter().map(|p| [p[0] + 0.3, p[1] - 0.2, p[2] - 0.7]).collect();
    assert_eq!(a.query_many(&qs), b.query_many(&qs));
}

#[test]
fn grid_bad_parameters_are_errors() {
    let scan = plane_scan(5, 0.0);
    let with = |g: GridParams| {
        ScanDistance::build(&scan, &ScanDistanceParams { method: DistanceMethod::Grid(g), ..Default::default() })
    };
    let d = GridParams::default();
    for g in [
        GridParams { cell: 0.0, ..d.clone() },
        GridParams { cell: -1.0, ..d.clone() },
        GridParams { cell: f64::NAN, ..d.clone() },
        GridParams { cell: f64::INFINITY, ..d.clone() },
        GridParams { band: -0.5, ..d.clone() },
        GridParams { band: f64::NAN, ..d.clone() },
        GridParams { max_candidates: 0, ..d.clone() },
        // Far too many cells for the scan's extent.
        GridParams { cell: 1e-6, ..d.clone() },
    ] {
        assert!(matches!(with(g.clone()), Err(DistanceError::BadParameter(_))), "{g:?} accepted");
    }
    assert!(with(d).is_ok());
    assert_eq!(DistanceMethod::from_name("grid"), Some(DistanceMethod::Grid(GridParams::default())));
    assert_eq!(DistanceMethod::from_name("kdtree"), Some(DistanceMethod::KdTree));
    assert_eq!(DistanceMethod::from_name("octree"), None);
}

/// A camera-frame depth map (focal length 1000 px, so 0.5 mm pixels at 500
/// mm) of a plane at z = 500 with a square pit: its floor (half-width 2.5 mm
/// on the plane) is `depth` mm deeper, and the pixels of its walls (between
/// 2.5 and 4 mm) are missing, as the decoder drops a crease's steep walls.
fn pit_scan(depth: f64) -> Vec<[f64; 3]> {
    let f = 1000.0;
    let mut pts = Vec::new();
    for j in -40..=40 {
        for i in -40..=40 {
            let ray = Vector3::new(i as f64 / f, j as f64 / f, 1.0);
            let on_plane = ray * 500.0;
            let r = on_plane[0].abs().max(on_plane[1].abs());
            if r > 2.5 && r < 4.0 {
                continue;
            }
            let z = if r <= 2.5 { 500.0 + depth } else { 500.0 };
            let p = ray * z;
            pts.push([p[0], p[1], p[2]]);
        }
    }
    pts
}

fn sight_params() -> ScanDistanceParams {
    ScanDistanceParams { line_of_sight: Some(LineOfSight::default()), ..ScanDistanceParams::default() }
}

#[test]
fn line_of_sight_matches_a_bridged_crease_to_its_floor() {
    let scan = pit_scan(6.0);
    let plain = ScanDistance::build(&scan, &ScanDistanceParams::default()).unwrap();
    let sight = ScanDistance::build(&scan, &sight_params()).unwrap();
    // A point on the plane over the pit: its nearest scan point is on the
    // pit's rim (3.5 mm away in 3-D against 6 mm to the floor), so the
    // distance function rejects it; along its ray the camera sees the floor.
    for q in [Vector3::new(0.3, 0.2, 500.0), Vector3::new(-1.1, 0.8, 500.0), Vector3::new(0.0, -1.9, 501.0)] {
        let m = plain.query(&q);
        assert!(!m.usable() && !m.line_of_sight, "{m:?}");
        assert_eq!(plain.query_along_ray(&q, m.euclidean, None), None, "the fallback is off");
        let s = sight.query_along_ray(&q, m.euclidean, None).unwrap();
        assert!(s.usable() && s.line_of_sight, "{s:?}");
        assert_eq!(s.euclidean, m.euclidean);
        let dir = q.normalize();
        // The floor is the plane z = 506: along the ray it lies at |q| 506 / z_q.
        let gap = q.norm() * (506.0 / q[2] - 1.0);
        assert!((s.signed - gap).abs() < 1e-3, "gap {} vs {gap}", s.signed);
        assert!((s.normal + dir).norm() < 1e-12);
        let p = scan[s.point as usize];
        assert!((p[2] - 506.0).abs() < 1e-9, "matched {p:?}, not the floor");
    }
    // The normal test: a query surface facing the camera agrees with the
    // floor; one turned 60 degrees from it (a silhouette) does not.
    let q = Vector3::new(0.3, 0.2, 500.0);
    let facing = Vector3::new(0.1, 0.0, -1.0).normalize();
    let turned = Vector3::new(60f64.to_radians().sin(), 0.0, -60f64.to_radians().cos());
    assert!(sight.query_along_ray(&q, 0.0, Some(&facing)).is_some());
    assert!(sight.query_along_ray(&q, 0.0, Some(&-facing)).is_some(), "normals are oriented toward the camera");
    assert!(sight.query_along_ray(&q, 0.0, Some(&turned)).is_none());
    // The nearest-point queries are the same with the fallback on, bit for bit.
    for q in [
        Vector3::new(10.0, 3.0, 499.0),
        Vector3::new(-12.0, -7.5, 500.4),
        Vector3::new(0.5, 0.5, 505.0),
        Vector3::new(0.3, 0.2, 500.0),
    ] {
        assert_eq!(sight.query(&q), plain.query(&q));
    }
    // Over the missing walls and beyond the outer rim no decoded point is in the query's pixel.
    for q in [Vector3::new(3.2, 0.0, 500.0), Vector3::new(30.0, 0.0, 500.0)] {
        assert_eq!(sight.query_along_ray(&q, 0.0, None), None, "{q:?}");
    }
}

#[test]
fn line_of_sight_limits_and_pitch() {
    let scan = pit_scan(6.0);
    let s = sight::Sight::build(&scan, LineOfSight::default()).unwrap();
    let at = |i: u32| scan[i as usize];
    assert!((s.pitch() - 1e-3).abs() < 1e-9, "pitch {}", s.pitch());
    let dir = Vector3::new(0.2, -0.3, 500.0).normalize();
    let floor = 506.0 / dir[2];
    // In front by up to max_gap and behind by up to `behind`: matched with the signed gap.
    for (t, gap) in [(floor - 6.0, 6.0), (floor - 0.2, 0.2), (floor + 2.9, -2.9), (floor - 9.9, 9.9)] {
        let h = s.hit(&(dir * t), at).unwrap_or_else(|| panic!("no hit at gap {gap}"));
        // The matched floor point is up to 0.75 pixel (0.38 mm) off the ray,
        // which changes its depth along this near-axial ray by under 1e-3 mm.
        assert!((h.gap - gap).abs() < 1e-3, "{} vs {gap}", h.gap);
    }
    // Occluded (more than 3 mm behind) or too far in front: no match.
    assert!(s.hit(&(dir * (floor + 3.1)), at).is_none());
    assert!(s.hit(&(dir * (floor - 10.5)), at).is_none());
    // Behind the camera plane: no match.
    assert!(s.hit(&Vector3::new(0.0, 0.0, -5.0), at).is_none());
    // Of two points on one ray, the one nearer the camera is what it sees.
    let two = vec![[0.0, 0.0, 500.0], [0.0, 0.0, 505.0], [1.0, 0.0, 500.0], [0.0, 1.0, 500.0], [1.0, 1.0, 500.0]];
    let s2 = sight::Sight::build(&two, LineOfSight { max_gap: 20.0, ..LineOfSight::default() }).unwrap();
    let h = s2.hit(&Vector3::new(0.0, 0.0, 490.0), |i| two[i as usize]).unwrap();
    assert_eq!(h.id, 0);
    assert!((h.gap - 10.0).abs() < 1e-9);
    // Non-finite points (left out by the caller) and points behind the camera are not indexed.
    assert!(sight::Sight::build(&[[f64::INFINITY; 3], [0.0, 0.0, -1.0], [0.0, 0.0, 500.0]], LineOfSight::default())
        .is_none());
}

#[test]
fn line_of_sight_bad_parameters_are_errors() {
    let scan = pit_scan(6.0);
    for los in [
        LineOfSight { behind: 0.0, ..LineOfSight::default() },
        LineOfSight { max_gap: f64::NAN, ..LineOfSight::default() },
        LineOfSight { radius_px: 5.0, ..LineOfSight::default() },
        LineOfSight { max_normal_angle_deg: -1.0, ..LineOfSight::default() },
    ] {
        let p = ScanDistanceParams { line_of_sight: Some(los), ..ScanDistanceParams::default() };
        match ScanDistance::build(&scan, &p) {
            Err(DistanceError::BadParameter(msg)) => assert!(msg.contains("line of sight"), "{msg}"),
            other => panic!("{los:?}: {other:?}"),
        }
    }
}
