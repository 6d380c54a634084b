use crate::register::kernel::distance::{ScanDistance, ScanDistanceParams};
use crate::register::kernel::rigid::Similarity;
use crate::track::kernel::fit::{fit_frame, FitConfig, Unknowns};
use crate::track::kernel::rig::{
    apply_pose_increment, frontal_pose, param_index, CoarseRig, NUM_PARAMS, NUM_VARS, PARAMS,
};
use crate::track::kernel::sequence::{track_sequence, FrameStatus, TrackConfig, Tracker};
use crate::track::kernel::synthetic::{fine_scan, CoarseModel, Rng, ScanOptions};
use crate::track::kernel::TrackError;
use nalgebra::{Rotation3, Vector3};
use rayon::prelude::*;
use std::sync::OnceLock;

fn model() -> &'static CoarseModel {
    static M: OnceLock<CoarseModel> = OnceLock::new();
    M.get_or_init(|| {
        let d = concat!(env!("CARGO_MANIFEST_DIR"), "/../datasets/mediapipe-face");
        let r = |f: &str| std::fs::read_to_string(format!("{d}/{f}")).expect("face model file");
        let m = crate::face::kernel::build_face_model(
            &r("canonical_face_model.obj"),
            &r("face_regions.json"),
            &r("feature_points.json"),
            &crate::face::kernel::FaceModelParams::default(),
        )
        .expect("face model");
        CoarseModel::from_face_model(&m)
    })
}

fn rig() -> &'static CoarseRig {
    static R: OnceLock<CoarseRig> = OnceLock::new();
    R.get_or_init(|| model().rig().expect("rig"))
}

fn pose(rx: f64, ry: f64, rz: f64, t: [f64; 3]) -> Similarity {
    let base = frontal_pose([0.0, 0.0, 600.0]);
    let r = Rotation3::from_euler_angles(rx.to_radians(), ry.to_radians(), rz.to_radians());
    Similarity {
        rotation: r.matrix() * base.rotation,
        scale: 1.0,
        translation: base.translation + Vector3::new(t[0], t[1], t[2]),
    }
}

fn set(pairs: &[(&str, f64)]) -> Vec<f64> {
    let mut p = vec![0.0; NUM_PARAMS];
    for (n, v) in pairs {
        p[param_index(n).expect("param name")] = *v;
    }
    p
}

fn smile(a: f64) -> Vec<f64> {
    set(&[
        ("jaw_open", 4.0 * a),
        ("lip_corner_pull_L", 6.0 * a),
        ("lip_corner_pull_R", 5.0 * a),
        ("cheek_raise_L", 3.0 * a),
        ("cheek_raise_R", 2.5 * a),
        ("eye_squint_L", 1.0 * a),
        ("eye_squint_R", 1.2 * a),
        ("upper_lip_raise", 1.0 * a),
        ("brow_inner_raise_L", 2.0 * a),
        ("brow_outer_raise_R", 3.0 * a),
    ])
}

fn scan_of(params: &[f64], p: &Similarity, opt: &ScanOptions) -> ScanDistance {
    let pts = fine_scan(model(), rig(), params, p, opt).expect("scan");
    ScanDistance::build(&pts, &ScanDistanceParams::default()).expect("distance")
}

fn vertex_error(a: &[[f64; 3]], b: &[[f64; 3]], idx: &[u32]) -> (f64, f64) {
    let mut s = 0.0;
    let mut m: f64 = 0.0;
    for &i in idx {
        let i = i as usize;
        let d = ((a[i][0] - b[i][0]).powi(2) + (a[i][1] - b[i][1]).powi(2) + (a[i][2] - b[i][2]).powi(2)).sqrt();
        s += d;
        m = m.max(d);
    }
    (s / idx.len() as f64, m)
}

/// Vertices the camera sees (front-facing normal) away from boundaries.
fn visible(p: &Similarity) -> Vec<u32> {
    let r = rig();
    r.interior_vertices(1).into_iter().filter(|&i| (p.rotation * r.base_normals()[i as usize]).z < -0.3).collect()
}

#[test]
fn jacobian_matches_finite_differences() {
    let r = rig();
    let mut params = smile(1.0);
    params[param_index("jaw_open").unwrap()] = 9.0;
    params[param_index("lip_pucker").unwrap()] = 2.0;
    params[param_index("brow_lower").unwrap()] = 1.5;
    params[param_index("nose_wrinkle").unwrap()] = 1.0;
    let p = pose(7.0, -9.0, 4.0, [5.0, -3.0, 20.0]);
    let e = r.evaluate(&params, &p, None, true).unwrap();
    let n = r.num_vertices();
    let h = 1e-5;
    let mut worst: f64 = 0.0;
    for j in 0..NUM_VARS {
        let (plus, minus) = if j < NUM_PARAMS {
            let mut a = params.clone();
            let mut b = params.clone();
            a[j] += h;
            b[j] -= h;
            (r.deform(&a, &p).unwrap(), r.deform(&b, &p).unwrap())
        } else {
            let mut inc = [0.0; 6];
            inc[j - NUM_PARAMS] = h;
            let pa = apply_pose_increment(&p, &inc);
            inc[j - NUM_PARAMS] = -h;
            let pb = apply_pose_increment(&p, &inc);
            (r.deform(&params, &pa).unwrap(), r.deform(&params, &pb).unwrap())
        };
        let mut col_norm: f64 = 0.0;
        let mut err: f64 = 0.0;
        for v in 0..n {
            for c in 0..3 {
                let fd = (plus[v][c] - minus[v][c]) / (2.0 * h);
                let an = e.jacobian[(3 * v + c) * NUM_VARS + j];
                col_norm = col_norm.max(an.abs());
                err = err.max((fd - an).abs());
            }
        }
        assert!(col_norm > 0.0, "column {j} is zero");
        worst = worst.max(err / col_norm);
    }
    assert!(worst < 1e-6, "relative Jacobian error {worst}");
}

#[test]
fn main_feature_moves_one_unit() {
    let r = rig();
    let m = model();
    let base = r.deform_model(&[0.0; NUM_PARAMS]).unwrap();
    let mains = [
        (1, "mouth_corner_left"),
        (2, "mouth_corner_right"),
        (5, "upper_lip_top_mid"),
        (6, "lower_lip_bottom_mid"),
        (8, "cheek_left"),
        (11, "right_brow_inner"),
        (13, "right_brow_outer"),
        (14, "left_brow_inner"),
        (16, "right_eye_lower_lid_mid"),
        (17, "nose_alar_left"),
        (18, "mouth_corner_left"),
        (19, "mouth_corner_right"),
    ];
    for (k, f) in mains {
        let v = m.feature_points.iter().find(|(n, _)| n == f).unwrap().1 as usize;
        let mut p = vec![0.0; NUM_PARAMS];
        p[k] = 1.0;
        let d = r.deform_model(&p).unwrap();
        let mv =
            ((d[v][0] - base[v][0]).powi(2) + (d[v][1] - base[v][1]).powi(2) + (d[v][2] - base[v][2]).powi(2)).sqrt();
        assert!((mv - 1.0).abs() < 1e-12, "{}: {mv}", PARAMS[k].name);
    }
    // Mirror symmetry of the generic model: pull_L and pull_R are mirror images.
    let mut pl = vec![0.0; NUM_PARAMS];
    pl[1] = 3.0;
    let mut pr = vec![0.0; NUM_PARAMS];
    pr[2] = 3.0;
    let a = r.deform_model(&pl).unwrap();
    let b = r.deform_model(&pr).unwrap();
    let l = m.feature_points.iter().find(|(n, _)| n == "mouth_corner_left").unwrap().1 as usize;
    let rr = m.feature_points.iter().find(|(n, _)| n == "mouth_corner_right").unwrap().1 as usize;
    assert!((a[l][0] + b[rr][0]).abs() < 1e-9 && (a[l][1] - b[rr][1]).abs() < 1e-9);
    // The dimpler (lip_corner_back) moves its corner back (-Z, model frame) and a
    // little outward, and its two sides are mirror images too.
    let mut bl = vec![0.0; NUM_PARAMS];
    bl[param_index("lip_corner_back_L").unwrap()] = 2.0;
    let mut br = vec![0.0; NUM_PARAMS];
    br[param_index("lip_corner_back_R").unwrap()] = 2.0;
    let a = r.deform_model(&bl).unwrap();
    let b = r.deform_model(&br).unwrap();
    let dl = [a[l][0] - base[l][0], a[l][1] - base[l][1], a[l][2] - base[l][2]];
    assert!(dl[2] < -0.95 * 2.0 && dl[0] > 0.3 && dl[1].abs() < 1e-9, "dimpler moves the corner by {dl:?}");
    let dr = [b[rr][0] - base[rr][0], b[rr][1] - base[rr][1], b[rr][2] - base[rr][2]];
    assert!((dl[0] + dr[0]).abs() < 1e-9 && (dl[1] - dr[1]).abs() < 1e-9 && (dl[2] - dr[2]).abs() < 1e-9);
}

#[test]
fn recovers_parameters_and_pose() {
    let r = rig();
    let truth = smile(1.0);
    let tp = pose(4.0, -6.0, 2.0, [8.0, -5.0, 10.0]);
    let opt = ScanOptions { density: 2.0, holes: vec![([30.0, -20.0, 500.0], 10.0)], ..Default::default() };
    let scan = scan_of(&truth, &tp, &opt);
    let init = pose(2.0, -3.0, 0.0, [4.0, -2.0, 6.0]);
    let zero = vec![0.0; NUM_PARAMS];
    let cfg = FitConfig::default();
    let a = fit_frame(r, &scan, &zero, &init, &zero, Unknowns::PoseOnly, &cfg).unwrap();
    assert!(a.params.iter().all(|&p| p == 0.0), "pose-only fit moved parameters");
    let f = fit_frame(r, &scan, &zero, &a.pose, &zero, Unknowns::All, &cfg).unwrap();
    let tv = r.deform(&truth, &tp).unwrap();
    let (mean, max) = vertex_error(&f.vertices, &tv, &visible(&tp));
    assert!(f.converged);
    assert!(f.rms < 0.08, "inlier rms {}", f.rms);
    // Measured mean 0.056, max 0.28 mm: parameters within 0.2 mm of the
    // truth, spread by the broad fields; the largest errors are in the
    // brows, whose raise is mostly tangential to the forehead (weakly
    // visible to a point-to-plane fit).
    assert!(mean < 0.08 && max < 0.35, "vertex error mean {mean} max {max}");
    for k in [0, 1, 2, 8, 9] {
        assert!(
            (f.params[k] - truth[k]).abs() < 0.15 * truth[k].abs().max(1.0),
            "{}: {} vs {}",
            PARAMS[k].name,
            f.params[k],
            truth[k]
        );
    }
}

/// A sequence: expression ramps up to a smile and a brow raise while the
/// head turns up to 10 degrees and moves up to 20 mm.
fn sequence_truth(frames: usize) -> Vec<(Vec<f64>, Similarity)> {
    (0..frames)
        .map(|f| {
            let s = f as f64 / (frames - 1) as f64;
            let a = (std::f64::consts::PI * s).sin();
            let mut p = smile(a);
            p[param_index("brow_inner_raise_R").unwrap()] = 3.0 * s;
            p[param_index("brow_outer_raise_L").unwrap()] = 2.0 * s;
            let ps = pose(
                6.0 * (3.0 * s).sin(),
                10.0 * (2.0 * std::f64::consts::PI * s).sin(),
                3.0 * s,
                [20.0 * s, -8.0 * a, 10.0 * (4.0 * s).sin()],
            );
            (p, ps)
        })
        .collect()
}

fn seq_opt(seed: u64) -> ScanOptions {
    ScanOptions { density: 1.2, seed, ..Default::default() }
}

#[test]
fn tracks_a_sequence_with_head_motion() {
    let r = rig();
    let truth = sequence_truth(20);
    let scans: Vec<ScanDistance> =
        truth.par_iter().enumerate().map(|(k, (p, ps))| scan_of(p, ps, &seq_opt(100 + k as u64))).collect();
    let init = pose(2.0, 2.0, 0.0, [3.0, 3.0, -4.0]);
    let res = track_sequence(r, &scans, &[0.0; NUM_PARAMS], &init, &TrackConfig::default()).unwrap();
    let mut worst: f64 = 0.0;
    for (k, (f, (p, ps))) in res.iter().zip(truth.iter()).enumerate() {
        assert!(f.quality.ok(), "frame {k} lost: {:?}", f.quality);
        let tv = r.deform(p, ps).unwrap();
        let (mean, _) = vertex_error(&f.vertices, &tv, &visible(ps));
        worst = worst.max(mean);
    }
    assert!(worst < 0.12, "worst per-frame mean vertex error {worst}");
}

#[test]
fn starts_mid_expression() {
    let r = rig();
    let truth = smile(1.3);
    let tp = pose(3.0, 5.0, 0.0, [0.0, 0.0, 0.0]);
    let scan = scan_of(&truth, &tp, &seq_opt(7));
    let init = pose(0.0, 2.0, 0.0, [2.0, -2.0, 3.0]);
    let res =
        track_sequence(r, std::slice::from_ref(&scan), &[0.0; NUM_PARAMS], &init, &TrackConfig::default()).unwrap();
    let f = &res[0];
    assert!(f.quality.ok(), "{:?}", f.quality);
    let tv = r.deform(&truth, &tp).unwrap();
    let (mean, max) = vertex_error(&f.vertices, &tv, &visible(&tp));
    assert!(mean < 0.1 && max < 0.5, "mean {mean} max {max}");
}

fn noise_scan(seed: u64) -> ScanDistance {
    let mut rng = Rng(seed);
    let pts: Vec<[f64; 3]> = (0..20000)
        .map(|_| [-120.0 + 240.0 * rng.uniform(), -120.0 + 240.0 * rng.uniform(), 420.0 + 160.0 * rng.uniform()])
        .collect();
    ScanDistance::build(&pts, &ScanDistanceParams::default()).unwrap()
}

#[test]
fn noise_frame_is_flagged_and_tracking_recovers() {
    let r = rig();
    let truth = sequence_truth(20)[..6].to_vec();
    let mut scans: Vec<ScanDistance> = Vec::new();
    for (k, (p, ps)) in truth.iter().enumerate() {
        if k == 3 {
            scans.push(noise_scan(5));
        } else {
            scans.push(scan_of(p, ps, &seq_opt(200 + k as u64)));
        }
    }
    let init = truth[0].1;
    let res = track_sequence(r, &scans, &[0.0; NUM_PARAMS], &init, &TrackConfig::default()).unwrap();
    assert!(!res[3].quality.ok(), "noise frame not flagged");
    assert_eq!(res[3].params, res[2].params, "a lost frame keeps the last good solution");
    assert_eq!(res[3].vertices, res[2].vertices);
    for k in [0, 1, 2, 4, 5] {
        assert!(res[k].quality.ok(), "frame {k}: {:?}", res[k].quality);
        let tv = r.deform(&truth[k].0, &truth[k].1).unwrap();
        let (mean, _) = vertex_error(&res[k].vertices, &tv, &visible(&truth[k].1));
        assert!(mean < 0.1, "frame {k}: mean vertex error {mean}");
    }
    assert!(res[4].quality.reacquired);
    let (names, rows) = crate::track::kernel::sequence::parameter_table(&res);
    assert_eq!(names.len(), NUM_PARAMS);
    assert_eq!(rows.len(), res.len());
    assert!(!rows[3].1 && rows[4].1);
}

#[test]
fn half_face_missing_does_not_diverge() {
    let r = rig();
    let truth = sequence_truth(20)[..5].to_vec();
    let mut scans: Vec<ScanDistance> = Vec::new();
    for (k, (p, ps)) in truth.iter().enumerate() {
        let mut o = seq_opt(300 + k as u64);
        if k == 2 {
            // Keep only the camera's right half (the subject's left).
            o.min_x = ps.translation.x;
        }
        scans.push(scan_of(p, ps, &o));
    }
    let init = truth[0].1;
    let res = track_sequence(r, &scans, &[0.0; NUM_PARAMS], &init, &TrackConfig::default()).unwrap();
    for (k, f) in res.iter().enumerate() {
        let tv = r.deform(&truth[k].0, &truth[k].1).unwrap();
        let (mean, max) = vertex_error(&f.vertices, &tv, &visible(&truth[k].1));
        if k == 2 {
            // Either fitted (the missing half held by the temporal prior) or
            // flagged with the last good solution; never diverged.
            assert!(f.quality.coverage < 0.6, "coverage {}", f.quality.coverage);
            if f.quality.ok() {
                assert!(mean < 0.3 && max < 1.5, "half-face frame: mean {mean} max {max}");
            } else {
                assert_eq!(f.params, res[1].params);
            }
        } else {
            assert!(f.quality.ok(), "frame {k}: {:?}", f.quality);
            assert!(mean < 0.1, "frame {k}: mean vertex error {mean}");
        }
    }
}

#[test]
fn bit_identical_with_one_and_two_threads() {
    let r = rig();
    let truth = sequence_truth(20)[..3].to_vec();
    let scans: Vec<ScanDistance> =
        truth.iter().enumerate().map(|(k, (p, ps))| scan_of(p, ps, &seq_opt(400 + k as u64))).collect();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| track_sequence(r, &scans, &[0.0; NUM_PARAMS], &truth[0].1, &TrackConfig::default()).unwrap())
    };
    let a = run(1);
    let b = run(2);
    for (x, y) in a.iter().zip(b.iter()) {
        let bits = |f: &crate::track::kernel::sequence::FrameResult| -> Vec<u64> {
            f.vertices.iter().flatten().chain(f.params.iter()).map(|v| v.to_bits()).collect()
        };
        assert_eq!(bits(x), bits(y));
        assert_eq!(x.quality, y.quality);
    }
}

#[test]
fn bad_input_gives_typed_errors() {
    let m = model();
    let mut bad = m.clone();
    bad.region_weights.pop();
    assert!(matches!(bad.rig(), Err(TrackError::SizeMismatch { .. })));
    let mut bad = m.clone();
    bad.positions[5][1] = f64::NAN;
    assert!(matches!(bad.rig(), Err(TrackError::NonFinite { index: 5, .. })));
    let mut bad = m.clone();
    bad.triangles[3][2] = 99_999;
    assert!(matches!(bad.rig(), Err(TrackError::BadTriangle { triangle: 3, .. })));
    let mut bad = m.clone();
    bad.feature_points.retain(|(n, _)| n != "nose_alar_left");
    assert_eq!(bad.rig().unwrap_err(), TrackError::MissingFeature("nose_alar_left".into()));
    let mut bad = m.clone();
    bad.region_names[8] = "snout".into();
    assert_eq!(bad.rig().unwrap_err(), TrackError::MissingRegion("nose".into()));
    let r = rig();
    let p = pose(0.0, 0.0, 0.0, [0.0; 3]);
    assert!(matches!(r.deform(&[0.0; 5], &p), Err(TrackError::SizeMismatch { .. })));
    let mut nan = vec![0.0; NUM_PARAMS];
    nan[4] = f64::NAN;
    assert!(matches!(r.deform(&nan, &p), Err(TrackError::NonFinite { index: 4, .. })));
    let mut skew = p;
    skew.rotation[(0, 1)] += 0.3;
    assert!(matches!(r.deform(&[0.0; NUM_PARAMS], &skew), Err(TrackError::BadPose(_))));
    let mut neg = p;
    neg.scale = -1.0;
    assert!(matches!(r.deform(&[0.0; NUM_PARAMS], &neg), Err(TrackError::BadPose(_))));
    let scan = scan_of(&[0.0; NUM_PARAMS], &p, &seq_opt(9));
    let cfg = FitConfig { max_distance: f64::NAN, ..Default::default() };
    let zero = [0.0; NUM_PARAMS];
    assert!(matches!(fit_frame(r, &scan, &zero, &p, &zero, Unknowns::All, &cfg), Err(TrackError::BadParameter(_))));
    let mut cfg = FitConfig::default();
    cfg.bounds[0] = (3.0, 1.0);
    assert!(matches!(fit_frame(r, &scan, &zero, &p, &zero, Unknowns::All, &cfg), Err(TrackError::BadParameter(_))));
    assert!(matches!(
        fit_frame(r, &scan, &nan, &p, &zero, Unknowns::All, &FitConfig::default()),
        Err(TrackError::NonFinite { .. })
    ));
    let tc = TrackConfig { min_inlier_fraction: 1.5, ..Default::default() };
    assert!(matches!(Tracker::new(r, &zero, &p, &tc), Err(TrackError::BadParameter(_))));
    assert!(matches!(
        track_sequence(r, &[], &[0.0; 3], &p, &TrackConfig::default()),
        Err(TrackError::SizeMismatch { .. })
    ));
    let _ = FrameStatus::Ok;
}

#[test]
fn unmodelled_detail_does_not_break_the_fit() {
    // The scan carries deformation the coarse rig cannot represent (a 1.5 mm
    // bulge on the cheek, 0.3 mm forehead wrinkles): the fit must stay close
    // to the rig part and report the frame as good.
    let r = rig();
    let m = model();
    let truth = smile(0.8);
    let tp = pose(2.0, 4.0, 0.0, [0.0; 3]);
    let coarse = r.deform(&truth, &tp).unwrap();
    let mut fine = m.fine_vertices(&coarse);
    let cheek = Vector3::new(38.0, 6.9, 600.0 - 98.5);
    for v in fine.iter_mut() {
        let p = Vector3::new(v[0], v[1], v[2]);
        let d2 = (p - cheek).norm_squared();
        v[2] -= 1.5 * (-d2 / (2.0 * 15.0 * 15.0)).exp();
        if v[1] < -45.0 {
            v[2] += 0.3 * (v[1] / 4.0).sin();
        }
    }
    let pts = crate::track::kernel::synthetic::sample_mesh(&fine, &m.fine_triangles, &seq_opt(11));
    let scan = ScanDistance::build(&pts, &ScanDistanceParams::default()).unwrap();
    let res = track_sequence(r, std::slice::from_ref(&scan), &[0.0; NUM_PARAMS], &tp, &TrackConfig::default()).unwrap();
    let f = &res[0];
    assert!(f.quality.ok(), "{:?}", f.quality);
    assert!(f.quality.rms < 0.3, "{:?}", f.quality);
    let (mean, _) = vertex_error(&f.vertices, &coarse, &visible(&tp));
    assert!(mean < 0.3, "mean vertex error to the rig part {mean}");
}

#[test]
fn scan_out_of_reach_is_flagged_without_nan() {
    let r = rig();
    let p = pose(0.0, 0.0, 0.0, [0.0; 3]);
    let far = pose(0.0, 0.0, 0.0, [300.0, 0.0, 0.0]);
    let scans = vec![scan_of(&[0.0; NUM_PARAMS], &p, &seq_opt(21)), scan_of(&[0.0; NUM_PARAMS], &far, &seq_opt(22))];
    let res = track_sequence(r, &scans, &[0.0; NUM_PARAMS], &p, &TrackConfig::default()).unwrap();
    assert!(res[0].quality.ok());
    assert!(!res[1].quality.ok(), "{:?}", res[1].quality);
    assert!(res[1].vertices.iter().flatten().all(|v| v.is_finite()));
    assert_eq!(res[1].vertices, res[0].vertices);
}

/// A camera-frame texture image of the fine level of the rig at `params` and `pose`:
/// the surface is sampled densely, every sample painted with `skin` at its material
/// point (the same barycentric point on the neutral model), projected, and kept
/// where it is nearest the camera (a z-buffer of splats).
fn render_texture(
    cam: &crate::rig::Camera,
    params: &[f64],
    p: &Similarity,
    skin: &dyn Fn([f64; 3]) -> f64,
) -> Vec<crate::track::kernel::photometric::TexturedPixel> {
    let m = model();
    let posed = m.fine_vertices(&rig().deform(params, p).unwrap());
    let rest = m.fine_vertices(&rig().deform_model(&[0.0; NUM_PARAMS]).unwrap());
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut best: Vec<Option<(f64, f64)>> = vec![None; w * h];
    let mut rng = Rng(7);
    let v = |x: &[[f64; 3]], i: u32| Vector3::new(x[i as usize][0], x[i as usize][1], x[i as usize][2]);
    for t in &m.fine_triangles {
        let (a, b, c) = (v(&posed, t[0]), v(&posed, t[1]), v(&posed, t[2]));
        let (ra, rb, rc) = (v(&rest, t[0]), v(&rest, t[1]), v(&rest, t[2]));
        let n = (b - a).cross(&(c - a));
        if n.dot(&((a + b + c) / 3.0)) >= 0.0 {
            continue;
        }
        // About 12 samples per pixel's footprint (0.43 mm at 600 mm).
        let k = (0.5 * n.norm() * 60.0).ceil() as usize;
        for _ in 0..k {
            let (mut s, mut r) = (rng.uniform(), rng.uniform());
            if s + r > 1.0 {
                s = 1.0 - s;
                r = 1.0 - r;
            }
            let x = a + (b - a) * s + (c - a) * r;
            let mx = ra + (rb - ra) * s + (rc - ra) * r;
            let Some(uv) = cam.project([x.x, x.y, x.z]) else { continue };
            let (pu, pv) = (uv[0].round(), uv[1].round());
            if pu < 0.0 || pv < 0.0 || pu as usize >= w || pv as usize >= h {
                continue;
            }
            let i = pv as usize * w + pu as usize;
            if best[i].is_none_or(|(z, _)| x.z < z) {
                best[i] = Some((x.z, skin([mx.x, mx.y, mx.z])));
            }
        }
    }
    best.iter()
        .enumerate()
        .filter_map(|(i, b)| {
            b.map(|(z, val)| crate::track::kernel::photometric::TexturedPixel {
                u: (i % w) as u32,
                v: (i / w) as u32,
                z,
                intensity: val,
            })
        })
        .collect()
}

/// The image term sees what the distance data cannot: a brow raise runs mostly along
/// the forehead, so the point-to-plane fit alone leaves much of it (the measured
/// vertex errors are in the assertions' comments), while the same fit with the
/// first frame's texture kept at every vertex recovers it.
#[test]
fn image_term_recovers_motion_along_the_skin() {
    use crate::track::kernel::fit::{fit_frame_with_image, ImageParams, ImageTerm};
    use crate::track::kernel::photometric::{reference, PhotometricParams, TextureFrame};
    let r = rig();
    let cam = crate::rig::Camera {
        width: 512,
        height: 512,
        fx: 1400.0,
        fy: 1400.0,
        cx: 255.5,
        cy: 255.5,
        distortion: [0.0; 5],
    };
    // A skin with structure in every direction, 6-10 mm wavelengths.
    let skin = |m: [f64; 3]| {
        let t = std::f64::consts::TAU;
        0.5 + 0.15 * (t * m[0] / 9.0).sin() * (t * m[1] / 7.0).cos() + 0.1 * (t * (m[0] + m[1]) / 10.0).sin()
    };
    let p = pose(0.0, 0.0, 0.0, [0.0, 0.0, 0.0]);
    let zero = vec![0.0; NUM_PARAMS];
    let truth = set(&[
        ("brow_inner_raise_L", 4.0),
        ("brow_inner_raise_R", 4.0),
        ("brow_outer_raise_L", 4.0),
        ("brow_outer_raise_R", 4.0),
    ]);
    let frame0 = TextureFrame::from_pixels(512, 512, &render_texture(&cam, &zero, &p, &skin), 1.5, 0.0).unwrap();
    let frame1 = TextureFrame::from_pixels(512, 512, &render_texture(&cam, &truth, &p, &skin), 1.5, 0.0).unwrap();
    let base = r.deform(&zero, &p).unwrap();
    let normals: Vec<[f64; 3]> = r
        .base_normals()
        .iter()
        .map(|n| {
            let m = p.rotation * n;
            [m.x, m.y, m.z]
        })
        .collect();
    let refs = reference(&cam, &frame0, &base, &normals, &PhotometricParams::default());
    let seen = refs.iter().filter(|x| x.is_some()).count();
    assert!(seen > r.num_vertices() / 2, "{seen} of {} vertices have a reference", r.num_vertices());
    let scan = scan_of(&truth, &p, &ScanOptions { density: 2.0, ..Default::default() });
    let cfg = FitConfig::default();
    let ip = ImageParams::default();
    let term = ImageTerm { camera: &cam, frame: &frame1, refs: &refs, params: &ip };
    let geo = fit_frame_with_image(r, &scan, None, &zero, &p, &zero, Unknowns::All, &cfg).unwrap();
    let img = fit_frame_with_image(r, &scan, Some(&term), &zero, &p, &zero, Unknowns::All, &cfg).unwrap();
    let tv = r.deform(&truth, &p).unwrap();
    // The brows: vertices the truth moved more than 1 mm.
    let moved: Vec<u32> = (0..r.num_vertices() as u32)
        .filter(|&i| {
            let (a, b) = (tv[i as usize], base[i as usize]);
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt() > 1.0
        })
        .collect();
    assert!(moved.len() > 20, "{} vertices moved", moved.len());
    let (g_mean, g_max) = vertex_error(&geo.vertices, &tv, &moved);
    let (i_mean, i_max) = vertex_error(&img.vertices, &tv, &moved);
    eprintln!("brows: geometry alone mean {g_mean:.3} max {g_max:.3} mm, with the image term {i_mean:.3} / {i_max:.3}");
    assert!(img.converged && img.rms < 0.08, "converged {} rms {}", img.converged, img.rms);
    // Measured: geometry alone 0.068 mean / 0.151 max mm, with the image term 0.026 / 0.064.
    assert!(i_mean < 0.5 * g_mean && i_max < g_max, "image term {i_mean} / {i_max} against {g_mean} / {g_max}");
    // Without texture, the weight 0 gives the plain fit exactly.
    let off = ImageParams { weight: 0.0, ..ImageParams::default() };
    let none = ImageTerm { params: &off, ..term };
    let z = fit_frame_with_image(r, &scan, Some(&none), &zero, &p, &zero, Unknowns::All, &cfg).unwrap();
    assert_eq!(z.params, geo.params);
    // Bad input: references for another mesh, and parameters out of range.
    let short = &refs[..10];
    let bad = ImageTerm { refs: short, ..term };
    let e = fit_frame_with_image(r, &scan, Some(&bad), &zero, &p, &zero, Unknowns::All, &cfg).unwrap_err();
    assert!(matches!(e, TrackError::SizeMismatch { .. }), "{e}");
    for bp in [
        ImageParams { sigma: 0.0, ..ImageParams::default() },
        ImageParams { weight: f64::NAN, ..ImageParams::default() },
        ImageParams { min_cos: 1.0, ..ImageParams::default() },
    ] {
        let t = ImageTerm { params: &bp, ..term };
        let e = fit_frame_with_image(r, &scan, Some(&t), &zero, &p, &zero, Unknowns::All, &cfg).unwrap_err();
        assert!(matches!(e, TrackError::BadParameter(_)), "{e}");
    }
}
