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
