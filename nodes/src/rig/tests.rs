use super::*;

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// A deliberately strong distortion, to test the inversion beyond the default rig's.
fn strong_camera() -> Camera {
    Camera {
        width: 512,
        height: 512,
        fx: 1380.0,
        fy: 1370.0,
        cx: 250.3,
        cy: 260.1,
        distortion: [-0.25, 0.12, 1e-3, -8e-4, -0.02],
    }
}

#[test]
fn distortion_round_trip_project_undistort() {
    for cam in [Rig::default_synthetic().camera, strong_camera()] {
        for j in 0..=16 {
            for i in 0..=16 {
                let uv = [i as f64 * 511.0 / 16.0, j as f64 * 511.0 / 16.0];
                let n = cam.undistort(uv);
                let back = cam.project([n[0] * 700.0, n[1] * 700.0, 700.0]).unwrap();
                assert!((back[0] - uv[0]).abs() < 1e-9, "{uv:?} -> {back:?}");
                assert!((back[1] - uv[1]).abs() < 1e-9, "{uv:?} -> {back:?}");
                // Normalised residual below the contract's 1e-12.
                let d = cam.distort_normalized(n);
                assert!((d[0] - (uv[0] - cam.cx) / cam.fx).abs() < 1e-12);
                assert!((d[1] - (uv[1] - cam.cy) / cam.fy).abs() < 1e-12);
            }
        }
    }
}

#[test]
fn ray_is_unit_and_projects_back_to_pixel() {
    let cam = strong_camera();
    for &uv in &[[0.0, 0.0], [511.0, 3.0], [100.5, 400.25], [255.0, 255.0]] {
        let r = cam.ray(uv);
        assert!((norm(r) - 1.0).abs() < 1e-14);
        for t in [300.0, 900.0] {
            let p = [r[0] * t, r[1] * t, r[2] * t];
            let back = cam.project(p).unwrap();
            assert!((back[0] - uv[0]).abs() < 1e-9 && (back[1] - uv[1]).abs() < 1e-9);
        }
    }
    assert!(cam.project([1.0, 1.0, 0.0]).is_none());
    assert!(cam.project([1.0, 1.0, -5.0]).is_none());
}

#[test]
fn distortion_jacobian_matches_finite_differences() {
    let cam = strong_camera();
    let h = 1e-7;
    for &p in &[[0.1, -0.2], [-0.15, 0.05], [0.0, 0.0], [0.2, 0.2]] {
        let j = cam.distort_jacobian(p);
        for c in 0..2 {
            let mut a = p;
            let mut b = p;
            a[c] += h;
            b[c] -= h;
            let da = cam.distort_normalized(a);
            let db = cam.distort_normalized(b);
            for r in 0..2 {
                let fd = (da[r] - db[r]) / (2.0 * h);
                assert!((fd - j[r][c]).abs() < 1e-7, "J[{r}][{c}] {} vs {fd}", j[r][c]);
            }
        }
    }
}

#[test]
fn column_plane_contains_points_of_that_column() {
    let rig = Rig::default_synthetic();
    let pr = &rig.projector;
    let c = pr.center_in_camera();
    for &u in &[0.0, 100.25, 511.5, 800.0, 1023.0] {
        let (n, d) = pr.column_plane(u);
        assert!((norm(n) - 1.0).abs() < 1e-12);
        // The projector centre lies on every column plane.
        assert!((dot(n, c) + d).abs() < 1e-9);
        for &v in &[0.0, 383.5, 767.0] {
            for &z in &[500.0, 700.0, 950.0] {
                // Build the camera-frame point at projector pixel (u, v), depth z_p.
                let q = [(u - pr.cx) / pr.fx * z, (v - pr.cy) / pr.fy * z, z];
                let qt = [q[0] - pr.translation[0], q[1] - pr.translation[1], q[2] - pr.translation[2]];
                let x = mat_t_vec(&pr.rotation, qt);
                let back = pr.project(x).unwrap();
                assert!((back[0] - u).abs() < 1e-9 && (back[1] - v).abs() < 1e-9);
                assert!((dot(n, x) + d).abs() < 1e-9, "u {u} v {v} z {z}");
            }
        }
        // A point of a neighbouring column is off the plane by about the column spacing.
        let (n2, d2) = pr.column_plane(u + 1.0);
        assert!(n2 != n || d2 != d);
    }
}

#[test]
fn projector_center_and_rotation_are_consistent() {
    let rig = Rig::default_synthetic();
    let pr = &rig.projector;
    let r = pr.rotation;
    // R is a rotation: R R^T = I, det = +1.
    for a in 0..3 {
        for b in 0..3 {
            let s: f64 = (0..3).map(|k| r[a][k] * r[b][k]).sum();
            assert!((s - if a == b { 1.0 } else { 0.0 }).abs() < 1e-14);
        }
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    assert!((det - 1.0).abs() < 1e-14);
    let c = pr.center_in_camera();
    let cp = pr.to_projector_frame(c);
    assert!(norm(cp) < 1e-9);
}

#[test]
fn default_rig_geometry_matches_issue_3() {
    let rig = Rig::default_synthetic();
    let wd = rig.working_distance.unwrap();
    let w = [0.0, 0.0, wd];
    // The working point is at the centre of both images.
    let pc = rig.camera.project(w).unwrap();
    assert!((pc[0] - 255.5).abs() < 1e-9 && (pc[1] - 255.5).abs() < 1e-9);
    let pp = rig.projector.project(w).unwrap();
    assert!((pp[0] - 511.5).abs() < 1e-9 && (pp[1] - 383.5).abs() < 1e-9);
    // Triangulation angle at the working point about 25 degrees.
    let c = rig.projector.center_in_camera();
    let to_p = [c[0] - w[0], c[1] - w[1], c[2] - w[2]];
    let to_c = [-w[0], -w[1], -w[2]];
    let ang = (dot(to_p, to_c) / norm(to_p) / norm(to_c)).acos().to_degrees();
    assert!((ang - 25.0).abs() < 0.5, "angle {ang}");
    // Camera field at the working distance about 260 mm wide and high.
    let left = rig.camera.undistort([-0.5, 255.5])[0] * wd;
    let right = rig.camera.undistort([511.5, 255.5])[0] * wd;
    assert!(((right - left) - 260.0).abs() < 10.0, "camera width {}", right - left);
    // Projector field at the working point about 244 mm high (measured on the plane
    // through the working point perpendicular to the projector axis).
    let dist = norm(to_p);
    let proj_h = rig.projector.height as f64 * dist / rig.projector.fy;
    assert!((proj_h - 244.0).abs() < 2.0, "projector height {proj_h}");
    // A face-sized box of 150 x 200 mm, +-60 mm deep around the working distance, is
    // seen by the camera and lit by the projector.
    for &x in &[-75.0, 0.0, 75.0] {
        for &y in &[-100.0, 0.0, 100.0] {
            for &z in &[wd - 60.0, wd, wd + 60.0] {
                let p = [x, y, z];
                assert!(rig.camera.contains(rig.camera.project(p).unwrap()), "{p:?}");
                assert!(rig.projector.contains(rig.projector.project(p).unwrap()), "{p:?}");
            }
        }
    }
    // Face area: 75K camera pixels correspond to roughly 19,000 mm^2 at 700 mm.
    let mm_per_px = wd / rig.camera.fx;
    let area = 75_000.0 * mm_per_px * mm_per_px;
    assert!(area > 15_000.0 && area < 25_000.0, "{area}");
}

#[test]
fn marker_geometry() {
    let m = Marker { center: [511.5, 383.5], arm: 40.0, width: 3.0 };
    assert!(m.contains(511.5, 383.5));
    // Along the horizontal bar: up to arm/2 along u, within width/2 in v.
    assert!(m.contains(511.5 + 20.0, 383.5 + 1.5));
    assert!(!m.contains(511.5 + 20.01, 383.5));
    assert!(!m.contains(511.5 + 10.0, 383.5 + 1.51));
    // Along the vertical bar.
    assert!(m.contains(511.5 - 1.5, 383.5 - 20.0));
    assert!(!m.contains(511.5 - 1.51, 383.5 - 10.0));
    assert!(!m.contains(511.5, 383.5 - 20.01));
    // The corners between the arms are outside.
    assert!(!m.contains(511.5 + 5.0, 383.5 + 5.0));
    // Count integer projector pixels inside: two bars of 41 x 3 (pixel centres at
    // half-integers along the width give 4 columns: 510..=513 are within 1.5 of 511.5).
    let mut count = 0;
    for v in 300..470 {
        for u in 450..580 {
            if m.contains(u as f64, v as f64) {
                count += 1;
            }
        }
    }
    // Horizontal bar: u in 492..=531 (40 values), v in 382..=385 (4) -> 160; the
    // vertical bar likewise 160, overlap 4 x 4 = 16.
    assert_eq!(count, 160 + 160 - 16);
}

#[test]
fn pattern_model_and_marker() {
    let rig = Rig::default_synthetic();
    let set = &rig.fringes[0];
    let (a, b) = (0.5, 0.4);
    // Outside the marker: the cosine model; the N steps sum to N a.
    for &u in &[0.0, 3.7, 100.0, 700.2] {
        let v = 50.0;
        let sum: f64 = (0..3).map(|k| set.pattern(k, u, v, a, b)).sum();
        assert!((sum - 3.0 * a).abs() < 1e-12);
        let p0 = set.pattern(0, u, v, a, b);
        assert!((p0 - (a + b * (2.0 * PI * u / 24.0).cos())).abs() < 1e-12);
    }
    // Periodic in u with the period.
    assert!((set.pattern(1, 10.0, 9.0, a, b) - set.pattern(1, 34.0, 9.0, a, b)).abs() < 1e-12);
    // Inside the marker: the offset only.
    for k in 0..3 {
        assert_eq!(set.pattern(k, 511.5, 383.5, a, b), a);
        assert_eq!(set.pattern(k, 530.0, 384.0, a, b), a);
    }
}

#[test]
fn pattern_of_image_walks_sets_in_order() {
    let mut rig = Rig::default_synthetic();
    rig.fringes.push(FringeSet { period: 200.0, steps: 4, marker: None });
    assert_eq!(rig.patterns_per_block(), 7);
    let expect = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (1, 3)];
    for i in 0..21 {
        assert_eq!(rig.pattern_of_image(i), expect[i % 7]);
    }
}
