use super::*;
use crate::register::kernel::distance::ScanDistanceParams;
use crate::register::kernel::fit::synthetic;

fn known() -> Similarity {
    Similarity {
        rotation: Rotation3::from_euler_angles(0.1, -0.2, 0.3).into_inner(),
        scale: 1.07,
        translation: Vector3::new(3.0, -2.0, 15.0),
    }
}

#[test]
fn procrustes_recovers_a_similarity() {
    let src: Vec<[f64; 3]> = (0..12)
        .map(|i| {
            let f = i as f64;
            [10.0 * (f * 0.7).sin(), 8.0 * (f * 1.3).cos(), 600.0 + 5.0 * (f * 0.4).sin()]
        })
        .collect();
    let tf = known();
    let dst = tf.apply_all(&src);
    let est = procrustes(&src, &dst, ScaleMode::Estimate).unwrap();
    assert!((est.rotation - tf.rotation).norm() < 1e-10);
    assert!((est.scale - tf.scale).abs() < 1e-10);
    assert!((est.translation - tf.translation).norm() < 1e-8);
    assert!((est.rotation.determinant() - 1.0).abs() < 1e-12);
    // Rigid mode on rigidly related points.
    let rigid = Similarity { scale: 1.0, ..tf };
    let dst2 = rigid.apply_all(&src);
    let est2 = procrustes(&src, &dst2, ScaleMode::Fixed).unwrap();
    assert!((est2.rotation - tf.rotation).norm() < 1e-10);
    assert_eq!(est2.scale, 1.0);
}

#[test]
fn procrustes_never_returns_a_reflection() {
    // Mirror-image targets: the best proper rotation is still a rotation.
    let src = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]];
    let dst: Vec<[f64; 3]> = src.iter().map(|p| [-p[0], p[1], p[2]]).collect();
    let est = procrustes(&src, &dst, ScaleMode::Estimate).unwrap();
    assert!((est.rotation.determinant() - 1.0).abs() < 1e-12);
}

#[test]
fn procrustes_reports_bad_input() {
    let p = [[0.0; 3]; 3];
    assert!(matches!(procrustes(&p, &p[..2], ScaleMode::Estimate), Err(RigidError::BadLandmarks(_))));
    assert!(matches!(procrustes(&p, &p, ScaleMode::Estimate), Err(RigidError::Degenerate(_))));
    let line = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
    assert!(matches!(procrustes(&line, &line, ScaleMode::Estimate), Err(RigidError::Degenerate(_))));
}

#[test]
fn icp_refines_a_perturbed_rigid_pose() {
    // Scan: the undeformed synthetic shape (no warp) with a hole and strays.
    let mut scan_pts = Vec::new();
    let n = 90;
    for j in 0..n {
        for i in 0..n {
            let x = -70.0 + 140.0 * i as f64 / (n - 1) as f64;
            let y = -90.0 + 180.0 * j as f64 / (n - 1) as f64;
            if (x - 20.0).powi(2) + y * y < 100.0 {
                continue;
            }
            let p = synthetic::shape(x, y);
            scan_pts.push([p[0], p[1], p[2]]);
        }
    }
    for i in 0..100 {
        let f = i as f64;
        scan_pts.push([-60.0 + 1.2 * f, 50.0 - f, 540.0 + 0.5 * f]);
    }
    let scan = ScanDistance::build(&scan_pts, &ScanDistanceParams::default()).unwrap();
    let model = synthetic::model(30, 36);
    // The model is offset by a small rigid motion; ICP must undo it.
    let pert = Similarity {
        rotation: Rotation3::from_euler_angles(0.02, -0.03, 0.015).into_inner(),
        scale: 1.0,
        translation: Vector3::new(1.5, -1.0, 2.0),
    };
    let src = pert.apply_all(&model.vertices);
    let res = icp(&src, &scan, &Similarity::identity(), &IcpParams::default()).unwrap();
    let total = res.transform.compose(&pert);
    // The composite should be close to the identity on the face.
    let mut worst: f64 = 0.0;
    for p in &model.vertices {
        let v = Vector3::new(p[0], p[1], p[2]);
        worst = worst.max((total.apply(&v) - v).norm());
    }
    assert!(worst < 0.05, "worst residual motion {worst} mm");
    assert!(res.rms.last().unwrap() < &0.05);
}
