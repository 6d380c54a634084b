#![allow(clippy::needless_range_loop)] // index loops over xyz read clearer in the checks

use super::*;
use crate::face::kernel::{build_face_model, parse_obj, FaceModel, FaceModelParams};
use std::sync::OnceLock;

const ICT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../datasets/ict-face-light");
const MP: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../datasets/mediapipe-face");

fn ict() -> &'static IctModel {
    static M: OnceLock<IctModel> = OnceLock::new();
    M.get_or_init(|| {
        let t = |f: &str| std::fs::read_to_string(format!("{ICT}/{f}")).unwrap();
        let b = |f: &str| std::fs::read(format!("{ICT}/{f}")).unwrap();
        IctModel::from_parts(
            &t("face_neutral.obj"),
            &t("shapes.json"),
            &b("identity_deltas.f32"),
            &b("expression_deltas.f32"),
        )
        .unwrap()
    })
}

fn face() -> FaceModel {
    let r = |f: &str| std::fs::read_to_string(format!("{MP}/{f}")).unwrap();
    build_face_model(
        &r("canonical_face_model.obj"),
        &r("face_regions.json"),
        &r("feature_points.json"),
        &FaceModelParams::default(),
    )
    .unwrap()
}

fn zero_pose() -> PoseParams {
    PoseParams { rotation_amplitude_deg: 0.0, translation_amplitude_mm: 0.0, ..Default::default() }
}

#[test]
fn model_sizes() {
    let m = ict();
    assert_eq!(m.n_vertices(), 9409);
    assert_eq!(m.triangles.len(), 18460);
    assert_eq!(m.identity_names.len(), 50);
    assert_eq!(m.expression_names.len(), 53);
    assert_eq!(m.landmarks68.len(), 68);
    assert_eq!(m.narrow_face_vertices, 6706);
}

#[test]
fn neutral_with_zero_weights_is_the_neutral_obj_in_mm() {
    let m = ict();
    let raw = parse_obj(&std::fs::read_to_string(format!("{ICT}/face_neutral.obj")).unwrap()).unwrap();
    let s = Subject::new(m, &vec![0.0; 50]).unwrap();
    let mesh = s.object_mesh(&vec![0.0; 53]).unwrap();
    for (p, q) in mesh.iter().zip(&raw.positions) {
        for k in 0..3 {
            assert_eq!(p[k], q[k] * 10.0);
        }
    }
    // With zero pose the camera frame is C (p - anchor) + (0, 0, D).
    let st =
        Style { expression: "neutral".into(), aux: vec![], ..Default::default() }.resolve(&m.expression_names).unwrap();
    let f = truth_mesh(m, &vec![0.0; 50], &st, &zero_pose(), 0.5).unwrap();
    let pp = zero_pose();
    for (c, q) in f.vertices.iter().zip(&raw.positions) {
        let o = q.map(|x| x * 10.0);
        let want =
            [o[0] - pp.anchor_mm[0], -(o[1] - pp.anchor_mm[1]), -(o[2] - pp.anchor_mm[2]) + pp.working_distance_mm];
        for k in 0..3 {
            assert!((c[k] - want[k]).abs() < 1e-9);
        }
    }
}

#[test]
fn blend_is_linear_in_the_weights() {
    let m = ict();
    let idw = identity_weights(7, 50, &IdentityParams::default()).unwrap();
    let s0 = Subject::new(m, &vec![0.0; 50]).unwrap();
    let s1 = Subject::new(m, &idw).unwrap();
    let mut e1 = vec![0.0; 53];
    let mut e2 = vec![0.0; 53];
    e1[45] = 0.7;
    e1[8] = 0.2;
    e2[2] = 0.5;
    e2[45] = -0.3;
    let e12: Vec<f64> = e1.iter().zip(&e2).map(|(a, b)| a + b).collect();
    let n = s0.object_mesh(&vec![0.0; 53]).unwrap();
    let i = s1.object_mesh(&vec![0.0; 53]).unwrap();
    let a = s1.object_mesh(&e1).unwrap();
    let b = s1.object_mesh(&e2).unwrap();
    let ab = s1.object_mesh(&e12).unwrap();
    let a0 = s0.object_mesh(&e1).unwrap();
    for v in 0..n.len() {
        for k in 0..3 {
            // Expression deltas add; identity and expression deltas add independently.
            assert!((ab[v][k] - i[v][k] - (a[v][k] - i[v][k]) - (b[v][k] - i[v][k])).abs() < 1e-9);
            assert!(((a[v][k] - i[v][k]) - (a0[v][k] - n[v][k])).abs() < 1e-9);
        }
    }
    // Against the reference definition for one vertex: 10 * (n + sum w d).
    let v = 1234;
    let mut want = m.neutral_cm[v];
    for (mode, w) in idw.iter().enumerate() {
        for k in 0..3 {
            want[k] += w * m.identity_deltas[(mode * 9409 + v) * 3 + k] as f64;
        }
    }
    for (sh, w) in e1.iter().enumerate() {
        for k in 0..3 {
            want[k] += w * m.expression_deltas[(sh * 9409 + v) * 3 + k] as f64;
        }
    }
    for k in 0..3 {
        assert!((a[v][k] - 10.0 * want[k]).abs() < 1e-9);
    }
}

#[test]
fn style_curves_go_neutral_peak_neutral() {
    let names = &ict().expression_names;
    for name in NAMED_STYLES {
        let st = Style::named(name).unwrap();
        let r = st.resolve(names).unwrap();
        let zero = |t: f64| r.weights_at(t).iter().all(|&w| w == 0.0);
        assert!(zero(0.0) && zero(st.start_s) && zero(st.end_s() + 1e-9) && zero(st.end_s() + 1.0), "{name}");
        // At the apex the primary shape on the stronger side has exactly the intensity.
        let apex = st.start_s + st.onset_s + 0.5 * st.apex_s;
        let w = r.weights_at(apex);
        let (l, rr) = match st.expression.as_str() {
            "smile" => ("mouthSmile_L", "mouthSmile_R"),
            _ => ("browInnerUp_L", "browInnerUp_R"),
        };
        let il = names.iter().position(|n| n == l).unwrap();
        let ir = names.iter().position(|n| n == rr).unwrap();
        let peak = w[il].max(w[ir]);
        assert!((peak - st.intensity).abs() < 1e-12, "{name}: {peak}");
        // The weights never exceed their apex value and are smooth (C1): compare the
        // one-sided difference quotients at the phase boundaries.
        let h = 1e-6;
        for tb in [
            st.start_s,
            st.start_s + st.onset_s,
            st.start_s + st.onset_s + st.apex_s,
            st.start_s + st.onset_s + st.apex_s + st.release_s,
        ] {
            let (a, b, c) = (r.weights_at(tb - h), r.weights_at(tb), r.weights_at(tb + h));
            for k in 0..names.len() {
                let dl = (b[k] - a[k]) / h;
                let dr = (c[k] - b[k]) / h;
                assert!((dl - dr).abs() < 1e-3, "{name}: derivative jump at {tb} on {}", names[k]);
            }
        }
        let mut t = 0.0;
        while t < st.end_s() {
            let w = r.weights_at(t);
            assert!(w.iter().all(|&x| x >= 0.0 && x <= 2.0 * st.intensity + 1e-12));
            t += 0.01;
        }
    }
}

#[test]
fn asymmetry_scales_the_weaker_side() {
    let names = &ict().expression_names;
    let il = names.iter().position(|n| n == "mouthSmile_L").unwrap();
    let ir = names.iter().position(|n| n == "mouthSmile_R").unwrap();
    let ic = names.iter().position(|n| n == "cheekSquint_R").unwrap();
    let icl = names.iter().position(|n| n == "cheekSquint_L").unwrap();
    for a in [-0.6, 0.0, 0.3, 1.0] {
        let st = Style { asymmetry: a, ..Style::named("s1").unwrap() };
        let r = st.resolve(names).unwrap();
        for t in [0.3, 0.6, 1.0, 1.5, 2.0] {
            let w = r.weights_at(t);
            if a >= 0.0 {
                assert!((w[ir] - (1.0 - a) * w[il]).abs() < 1e-12);
                assert!((w[ic] - (1.0 - a) * w[icl]).abs() < 1e-12);
            } else {
                assert!((w[il] - (1.0 + a) * w[ir]).abs() < 1e-12);
            }
        }
    }
}

#[test]
fn auxiliary_shapes_join_late_with_their_gain() {
    let names = &ict().expression_names;
    let st = Style {
        aux: vec![AuxShape { shape: "eyeWide".into(), gain: 0.5, delay_s: 0.3 }],
        ..Style::named("brows1").unwrap()
    };
    let r = st.resolve(names).unwrap();
    let iw = names.iter().position(|n| n == "eyeWide_L").unwrap();
    let ib = names.iter().position(|n| n == "browOuterUp_L").unwrap();
    let w = r.weights_at(st.start_s + 0.3);
    assert!(w[ib] > 0.0 && w[iw] == 0.0);
    let w = r.weights_at(st.start_s + st.onset_s + 0.3 + 0.01);
    assert!((w[iw] - 0.5 * st.intensity).abs() < 1e-12);
    let bad = Style { aux: vec![AuxShape { shape: "eyeWidee".into(), ..Default::default() }], ..Style::default() };
    assert!(matches!(bad.resolve(names), Err(SynthError::Style(_))));
    let bad = Style { onset_s: 0.0, ..Style::default() };
    assert!(bad.resolve(names).is_err());
    let bad = Style { expression: "frown".into(), ..Style::default() };
    assert!(bad.resolve(names).is_err());
}

#[test]
fn styles_deserialize_from_plain_values() {
    let st: Style = serde_json::from_str(
        r#"{"expression": "raise_eyebrows", "intensity": 0.5, "aux": [{"shape": "eyeWide", "delay_s": 0.1}]}"#,
    )
    .unwrap();
    assert_eq!(st.intensity, 0.5);
    assert_eq!(st.aux[0].gain, 0.5);
    assert_eq!(st.onset_s, Style::default().onset_s);
    assert!(serde_json::from_str::<Style>(r#"{"intensty": 0.5}"#).is_err());
    let distinct: std::collections::HashSet<String> = NAMED_STYLES
        .iter()
        .map(|n| format!("{:?}", Style { name: String::new(), ..Style::named(n).unwrap() }))
        .collect();
    assert_eq!(distinct.len(), NAMED_STYLES.len());
}

fn det(r: &[[f64; 3]; 3]) -> f64 {
    r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
}

#[test]
fn head_pose_is_a_small_proper_rigid_motion() {
    let p = PoseParams::default();
    let m = HeadMotion::new(&p).unwrap();
    let zero = HeadMotion::new(&zero_pose()).unwrap().at(0.7);
    assert_eq!(zero.rotation, [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]);
    let mut t = 0.0;
    let mut max_dev: f64 = 0.0;
    while t < 5.0 {
        let h = m.at(t);
        let r = &h.rotation;
        for i in 0..3 {
            for j in 0..3 {
                let d: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
                assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
        assert!((det(r) - 1.0).abs() < 1e-12);
        for k in 0..3 {
            assert!(h.rotation_vector_rad[k].abs() <= p.rotation_amplitude_deg.to_radians() + 1e-12);
            assert!(h.translation_mm[k].abs() <= p.translation_amplitude_mm + 1e-12);
        }
        // The pivot moves only by the small translation.
        let q = h.apply(p.pivot_mm);
        let q0 = zero.apply(p.pivot_mm);
        let d = (0..3).map(|k| (q[k] - q0[k]).powi(2)).sum::<f64>().sqrt();
        assert!(d <= 3f64.sqrt() * p.translation_amplitude_mm + 1e-9);
        max_dev = max_dev.max(h.rotation_vector_rad.iter().map(|x| x.abs()).fold(0.0, f64::max));
        // Smooth: small change over a camera interval.
        let h2 = m.at(t + 1.0 / 120.0);
        let dr = (0..3).map(|k| (h2.rotation_vector_rad[k] - h.rotation_vector_rad[k]).abs()).fold(0.0, f64::max);
        assert!(
            dr < 2.0 * std::f64::consts::PI * p.max_frequency_hz * p.rotation_amplitude_deg.to_radians() / 120.0
                + 1e-12
        );
        t += 0.05;
    }
    assert!(max_dev > 0.3 * p.rotation_amplitude_deg.to_radians());
    // Rigid: distances between mesh vertices are preserved between posed and unposed.
    let s = Subject::new(ict(), &vec![0.0; 50]).unwrap();
    let w = vec![0.0; 53];
    let a = s.frame_with_weights(w.clone(), &m, 1.3).unwrap().vertices;
    let b = s.frame_with_weights(w, &HeadMotion::new(&zero_pose()).unwrap(), 1.3).unwrap().vertices;
    for (i, j) in [(0, 5000), (17, 9000), (2222, 4444)] {
        let da = (0..3).map(|k| (a[i][k] - a[j][k]).powi(2)).sum::<f64>().sqrt();
        let db = (0..3).map(|k| (b[i][k] - b[j][k]).powi(2)).sum::<f64>().sqrt();
        assert!((da - db).abs() < 1e-9);
    }
}

#[test]
fn camera_frame_looks_at_the_face() {
    let m = ict();
    let lm = &m.landmarks68;
    let st = Style::named("s2").unwrap().resolve(&m.expression_names).unwrap();
    let f = truth_mesh(m, &vec![0.0; 50], &st, &PoseParams::default(), 0.5).unwrap();
    let p = |k: usize| f.vertices[lm[k] as usize];
    assert!(p(45)[0] > p(36)[0]); // subject's left eye on the image right
    assert!(p(8)[1] > p(27)[1]); // chin below the nasion: larger y
    assert!(p(30)[2] < p(0)[2] - 30.0); // the nose tip is nearer than the jaw contour
    assert!(p(30)[2] > 600.0 && p(30)[2] < 700.0);
    assert!(f.vertices.iter().all(|v| v.iter().all(|x| x.is_finite())));
}

#[test]
fn seeding_is_deterministic() {
    let p = IdentityParams::default();
    let a = identity_weights(3, 50, &p).unwrap();
    assert_eq!(a, identity_weights(3, 50, &p).unwrap());
    assert_ne!(a, identity_weights(4, 50, &p).unwrap());
    assert!(a.iter().all(|w| w.abs() <= p.clip * p.sigma));
    // Sample moments of many draws match N(0, 1) (clip at 2.5 sigma: variance 0.9548...).
    let many: Vec<f64> = (0..400).flat_map(|s| identity_weights(s, 50, &p).unwrap()).collect();
    let n = many.len() as f64;
    let mean = many.iter().sum::<f64>() / n;
    let var = many.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    assert!(mean.abs() < 0.03 && (var - 0.9).abs() < 0.1, "{mean} {var}");
    let q = PoseParams { seed: 9, ..Default::default() };
    assert_eq!(HeadMotion::new(&q).unwrap().at(0.4), HeadMotion::new(&q).unwrap().at(0.4));
    assert_ne!(HeadMotion::new(&q).unwrap().at(0.4), HeadMotion::new(&PoseParams::default()).unwrap().at(0.4));
}

#[test]
fn output_does_not_depend_on_thread_count() {
    let m = ict();
    let idw = identity_weights(11, 50, &IdentityParams::default()).unwrap();
    let st = Style::named("s3").unwrap().resolve(&m.expression_names).unwrap();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| truth_mesh(m, &idw, &st, &PoseParams::default(), 1.1).unwrap())
    };
    assert_eq!(run(1), run(3));
}

#[test]
fn feature_points_map_to_ict_vertices() {
    let m = ict();
    let f = face();
    let map = feature_vertices_on_ict(&f, m).unwrap();
    assert_eq!(map.len(), f.feature_points.len());
    let neutral = m.neutral_mm();
    let mut n_multipie = 0;
    for e in &map {
        assert!((e.vertex as usize) < m.n_vertices());
        match e.source {
            Correspondence::MultiPie(k) => {
                assert_eq!(e.vertex, m.landmarks68[k]);
                n_multipie += 1;
            }
            Correspondence::Nearest(d) => assert!(d < 15.0, "{}: {d} mm", e.name),
        }
        // Left/right features land on the matching ICT side (+X subject left).
        let x = neutral[e.vertex as usize][0];
        if e.name.contains("left") {
            assert!(x > 5.0, "{} at x = {x}", e.name);
        } else if e.name.contains("right") {
            assert!(x < -5.0, "{} at x = {x}", e.name);
        }
    }
    assert_eq!(n_multipie, MULTIPIE_OF_FEATURE.len());
}

#[test]
fn default_face_frame_is_the_rigid_fit_to_ict() {
    // The FaceModelParams defaults (pitch, translation) are the rigid fit, scale fixed at
    // 10, of the canonical mesh to ICT's Multi-PIE landmarks; recompute it here.
    let m = ict();
    let unposed = FaceModelParams { pitch_deg: 0.0, translation_mm: [0.0; 3], ..Default::default() };
    let r = |f: &str| std::fs::read_to_string(format!("{MP}/{f}")).unwrap();
    let f0 =
        build_face_model(&r("canonical_face_model.obj"), &r("face_regions.json"), &r("feature_points.json"), &unposed)
            .unwrap();
    let (a, b) = landmarks::multipie_pairs(&f0, m).unwrap();
    let fit = fit_similarity(&a, &b, false).unwrap();
    let d = FaceModelParams::default();
    let pitch = fit.rotation[2][1].atan2(fit.rotation[1][1]).to_degrees();
    assert!((pitch - d.pitch_deg).abs() < 0.01, "{pitch}");
    assert!(fit.rotation[0][0] > 1.0 - 1e-9);
    for k in 0..3 {
        assert!((fit.translation[k] - d.translation_mm[k]).abs() < 0.01, "{:?}", fit.translation);
    }
    assert!(fit.rms < 5.0);
    // After the default transform the model sits on ICT within a few mm at the landmarks.
    let (a, b) = landmarks::multipie_pairs(&face(), m).unwrap();
    let rms = (a.iter().zip(&b).map(|(p, q)| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>()).sum::<f64>()
        / a.len() as f64)
        .sqrt();
    assert!((rms - fit.rms).abs() < 0.01);
}

#[test]
fn ict_inputs_are_checked() {
    let t = |f: &str| std::fs::read_to_string(format!("{ICT}/{f}")).unwrap();
    let b = |f: &str| std::fs::read(format!("{ICT}/{f}")).unwrap();
    let id = b("identity_deltas.f32");
    let ex = b("expression_deltas.f32");
    let e = IctModel::from_parts(&t("face_neutral.obj"), &t("shapes.json"), &id[..id.len() - 4], &ex).unwrap_err();
    assert!(matches!(e, SynthError::Size { .. }));
    let e = IctModel::from_parts("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", &t("shapes.json"), &id, &ex).unwrap_err();
    assert!(matches!(e, SynthError::Data(_)));
    let e = IctModel::from_parts(&t("face_neutral.obj"), "{", &id, &ex).unwrap_err();
    assert!(matches!(e, SynthError::Json(_)));
    let s = Subject::new(ict(), &[0.0; 3]);
    assert!(s.is_err());
    let s = Subject::new(ict(), &[0.0; 50]).unwrap();
    let motion = HeadMotion::new(&PoseParams::default()).unwrap();
    assert!(s.frame_with_weights(vec![0.0; 53], &motion, f64::NAN).is_err());
    assert!(s.frame_with_weights(vec![0.0; 52], &motion, 0.0).is_err());
    assert!(s.frame_with_weights(vec![f64::INFINITY; 53], &motion, 0.0).is_err());
    assert!(HeadMotion::new(&PoseParams { working_distance_mm: -1.0, ..Default::default() }).is_err());
}

#[test]
fn delta_layout_matches_the_stated_maxima_and_sides() {
    // shapes.json states the largest |component| of every shape: reading the bytes as
    // [shape][vertex][xyz] must reproduce them (a wrong layout would mix shapes).
    let m = ict();
    let sj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(format!("{ICT}/shapes.json")).unwrap()).unwrap();
    for (key, deltas, n) in [
        ("expression_max_abs_delta_cm", &m.expression_deltas, m.expression_names.len()),
        ("identity_max_abs_delta_cm", &m.identity_deltas, m.identity_names.len()),
    ] {
        let want = sj[key].as_array().unwrap();
        assert_eq!(want.len(), n);
        for s in 0..n {
            let got = deltas[s * 9409 * 3..(s + 1) * 9409 * 3].iter().fold(0.0f64, |a, &x| a.max((x as f64).abs()));
            assert!((got - want[s].as_f64().unwrap()).abs() < 1e-4, "{key}[{s}]: {got}");
        }
    }
    // ARKit "_L" is the subject's left, +X in the ICT frame.
    let side = |name: &str| -> (f64, f64) {
        let s = m.expression_index(name).unwrap();
        let (mut l, mut r) = (0.0, 0.0);
        for v in 0..m.n_vertices() {
            let d = &m.expression_deltas[(s * 9409 + v) * 3..(s * 9409 + v) * 3 + 3];
            let mag = (d[0] as f64).hypot(d[1] as f64).hypot(d[2] as f64);
            if m.neutral_cm[v][0] > 0.0 {
                l += mag;
            } else {
                r += mag;
            }
        }
        (l, r)
    };
    for name in ["mouthSmile_L", "browOuterUp_L", "eyeBlink_L"] {
        let (l, r) = side(name);
        assert!(l > 3.0 * r, "{name}: left {l} right {r}");
    }
}

#[test]
fn sequences_combine_styles_and_match_single_frames() {
    let m = ict();
    let s = Subject::new(m, &identity_weights(5, 50, &IdentityParams::default()).unwrap()).unwrap();
    let smile = Style::named("s1").unwrap();
    let brows = Style { start_s: smile.end_s() + 0.2, ..Style::named("brows2").unwrap() };
    let r = [smile.resolve(&m.expression_names).unwrap(), brows.resolve(&m.expression_names).unwrap()];
    let motion = HeadMotion::new(&PoseParams::default()).unwrap();
    let times: Vec<f64> = (0..12).map(|i| i as f64 * 0.4).collect();
    let seq = s.sequence(&r, &motion, &times).unwrap();
    for (f, &t) in seq.iter().zip(&times) {
        let single = if t < smile.end_s() { s.frame(&r[0], &motion, t) } else { s.frame(&r[1], &motion, t) }.unwrap();
        assert_eq!(f.expression_weights, single.expression_weights);
        assert_eq!(f.vertices, single.vertices);
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    assert_eq!(pool.install(|| s.sequence(&r, &motion, &times).unwrap()), seq);
}
