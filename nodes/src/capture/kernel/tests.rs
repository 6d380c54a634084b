use super::*;
use crate::rig::Rig;

/// A small capture: the default rig shrunk to a 32 x 24 camera so tests stay fast.
fn small_capture() -> Capture {
    let mut rig = Rig::default_synthetic();
    rig.camera.width = 32;
    rig.camera.height = 24;
    let mk = |seed: u16| -> Vec<Image16> {
        (0..6)
            .map(|k| Image16 {
                width: 32,
                height: 24,
                bit_depth: 12,
                data: (0..32 * 24)
                    .map(|i| ((i as u16).wrapping_mul(37).wrapping_add(seed * 11 + k * 101)) % 4096)
                    .collect(),
            })
            .collect()
    };
    let tex = RgbImage { width: 32, height: 24, data: (0..32 * 24 * 3).map(|i| (i * 7 % 256) as u8).collect() };
    Capture {
        rig,
        subjects: vec![
            SubjectCapture {
                name: "alice".into(),
                images: mk(1),
                textures: vec![tex.clone(), tex],
                landmarks: vec![("nose_tip".into(), 12.25, 7.5), ("chin".into(), 0.1 + 0.2, 1e-7)],
            },
            SubjectCapture { name: "bob".into(), images: mk(2), textures: vec![], landmarks: vec![] },
        ],
    }
}

const KNOWN: &[&str] = &["nose_tip", "chin", "mouth_left"];

fn saved() -> (tempfile::TempDir, std::path::PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("cap");
    save_capture(&dir, &small_capture()).unwrap();
    (tmp, dir)
}

fn write_gray16(p: &Path, w: u32, h: u32, v: u16) {
    let b: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_pixel(w, h, Luma([v]));
    DynamicImage::ImageLuma16(b).save(p).unwrap();
}

#[test]
fn round_trip_is_bit_identical() {
    let (_t, dir) = saved();
    let back = load_capture(&dir, Some(KNOWN)).unwrap();
    assert_eq!(back, small_capture());
    // The default rig, with its irrational rotation entries, also survives.
    let text = write_calibration(&Rig::default_synthetic());
    assert_eq!(parse_calibration(&text, Path::new("x")).unwrap(), Rig::default_synthetic());
    // And an 8-bit capture is stored in 8-bit PNGs and read back identically.
    let mut c = small_capture();
    c.rig.bit_depth = 8;
    for s in &mut c.subjects {
        for im in &mut s.images {
            im.bit_depth = 8;
            im.data.iter_mut().for_each(|v| *v %= 256);
        }
    }
    let tmp = tempfile::tempdir().unwrap();
    save_capture(&tmp.path().join("c8"), &c).unwrap();
    let img = image::open(tmp.path().join("c8/alice/img_00000.png")).unwrap();
    assert!(matches!(img, DynamicImage::ImageLuma8(_)));
    assert_eq!(load_capture(&tmp.path().join("c8"), None).unwrap(), c);
}

#[test]
fn spec_example_calibration_parses() {
    let text = r#"
[camera]      # pinhole + OpenCV distortion (k1, k2, p1, p2, k3)
width = 512
height = 512
fx = 1400.0
fy = 1400.0
cx = 255.5
cy = 255.5
distortion = [0.0, 0.0, 0.0, 0.0, 0.0]

[projector]
width = 1024
height = 768
fx = 1800.0
fy = 1800.0
cx = 511.5
cy = 383.5
rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
translation = [-250.0, 0.0, 0.0]

[capture]
camera_fps = 120.0
bit_depth = 12
working_distance = 700.0

[[fringes]]
period = 24.0
steps = 3
marker = [511.5, 383.5]
marker_arm = 40.0
marker_width = 3.0
"#;
    let rig = parse_calibration(text, Path::new("calibration.toml")).unwrap();
    assert_eq!(rig.camera.fx, 1400.0);
    assert_eq!(rig.projector.translation, [-250.0, 0.0, 0.0]);
    assert_eq!(rig.fringes[0].marker.as_ref().unwrap().arm, 40.0);
    assert_eq!(rig.working_distance, Some(700.0));
}

#[test]
fn missing_calibration_is_reported() {
    let (_t, dir) = saved();
    std::fs::remove_file(dir.join("calibration.toml")).unwrap();
    let e = load_capture(&dir, None).unwrap_err();
    assert!(matches!(&e, CaptureError::MissingCalibration(p) if p.ends_with("calibration.toml")), "{e}");
    assert!(e.to_string().contains("calibration.toml"));
}

#[test]
fn bad_and_missing_fields_are_named() {
    let (_t, dir) = saved();
    let path = dir.join("calibration.toml");
    let good = std::fs::read_to_string(&path).unwrap();
    let cases: Vec<(String, &str)> = vec![
        (good.replacen("fx = 1380.0\n", "", 1), "camera.fx"),
        (good.replacen("fx = 1380.0", "fx = -3.0", 1), "camera.fx"),
        (good.replacen("fx = 1380.0", "fx = \"big\"", 1), "camera.fx"),
        (good.replace("bit_depth = 12", "bit_depth = 17"), "capture.bit_depth"),
        (good.replace("steps = 3", "steps = 2"), "fringes[0].steps"),
        (good.replace("period = 24.0", "period = 0.0"), "fringes[0].period"),
        (good.replace("[0.0, 1.0, 0.0]", "[0.0, 2.0, 0.0]"), "projector.rotation"),
        (good.replace("distortion = [", "distortion = [1.0, "), "camera.distortion"),
        (good.replace("camera_fps = 120.0", "camera_fps = 120.0\nexposure = 3.0"), "capture.exposure"),
        (good.replace("marker_arm = 40.0\n", ""), "fringes[0].marker_arm"),
    ];
    for (text, field) in cases {
        std::fs::write(&path, &text).unwrap();
        match load_capture(&dir, None) {
            Err(CaptureError::BadField { path: p, field: f, .. }) => {
                assert_eq!(f, field);
                assert!(p.ends_with("calibration.toml"));
            }
            other => panic!("expected a bad field {field}, got {other:?}"),
        }
    }
    std::fs::write(&path, "[camera\nwidth = ").unwrap();
    assert!(matches!(load_capture(&dir, None), Err(CaptureError::CalibrationSyntax { .. })));
}

#[test]
fn wrong_image_size_is_reported() {
    let (_t, dir) = saved();
    let p = dir.join("bob/img_00003.png");
    write_gray16(&p, 31, 24, 5);
    let e = load_capture(&dir, None).unwrap_err();
    assert!(matches!(&e, CaptureError::WrongSize { path, found_w: 31, .. } if *path == p), "{e}");
    assert!(e.to_string().contains("img_00003.png"));
}

#[test]
fn wrong_bit_depth_is_reported() {
    let (_t, dir) = saved();
    // A value above 2^12 - 1.
    let p = dir.join("alice/img_00002.png");
    write_gray16(&p, 32, 24, 4096);
    let e = load_capture(&dir, None).unwrap_err();
    assert!(matches!(&e, CaptureError::WrongBitDepth { path, .. } if *path == p), "{e}");
    // An 8-bit PNG for a 12-bit calibration.
    write_gray16(&p, 32, 24, 7);
    let q = dir.join("bob/img_00001.png");
    let b: ImageBuffer<Luma<u8>, Vec<u8>> = ImageBuffer::from_pixel(32, 24, Luma([9]));
    DynamicImage::ImageLuma8(b).save(&q).unwrap();
    let e = load_capture(&dir, None).unwrap_err();
    assert!(matches!(&e, CaptureError::WrongBitDepth { path, .. } if *path == q), "{e}");
}

#[test]
fn missing_image_is_reported() {
    let (_t, dir) = saved();
    std::fs::remove_file(dir.join("alice/img_00004.png")).unwrap();
    let e = load_capture(&dir, None).unwrap_err();
    assert!(matches!(&e, CaptureError::MissingImage(p) if p.ends_with("alice/img_00004.png")), "{e}");
}

#[test]
fn incomplete_block_is_reported() {
    let (_t, dir) = saved();
    write_gray16(&dir.join("bob/img_00006.png"), 32, 24, 1);
    let e = load_capture(&dir, None).unwrap_err();
    assert!(
        matches!(&e, CaptureError::IncompleteBlock { count: 7, per_block: 3, path } if path.ends_with("bob")),
        "{e}"
    );
}

#[test]
fn unknown_landmark_is_reported() {
    let (_t, dir) = saved();
    let p = dir.join("alice/landmarks.csv");
    std::fs::write(&p, "name,u,v\nnose_tip,1,2\nthird_eye,3,4\n").unwrap();
    let e = load_capture(&dir, Some(KNOWN)).unwrap_err();
    assert!(matches!(&e, CaptureError::UnknownLandmark { name, path } if name == "third_eye" && *path == p), "{e}");
    // Without a list of known names any name is accepted; malformed rows are not.
    assert_eq!(load_capture(&dir, None).unwrap().subjects[0].landmarks.len(), 2);
    std::fs::write(&p, "name,u,v\nnose_tip,1\n").unwrap();
    assert!(matches!(load_capture(&dir, None), Err(CaptureError::BadLandmarks { line: 2, .. })));
}

#[test]
fn no_subjects_is_reported() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("calibration.toml"), write_calibration(&Rig::default_synthetic())).unwrap();
    let e = load_capture(tmp.path(), None).unwrap_err();
    assert!(matches!(e, CaptureError::NoSubjects(_)), "{e}");
    let mut c = small_capture();
    c.subjects.clear();
    assert!(matches!(save_capture(&tmp.path().join("x"), &c), Err(CaptureError::NoSubjects(_))));
}

#[test]
fn save_refuses_bad_captures_and_non_empty_folders() {
    let (_t, dir) = saved();
    assert!(matches!(save_capture(&dir, &small_capture()), Err(CaptureError::Invalid { .. })));
    let tmp = tempfile::tempdir().unwrap();
    let mut c = small_capture();
    c.subjects[0].images[0].data[5] = 5000;
    assert!(matches!(save_capture(&tmp.path().join("a"), &c), Err(CaptureError::WrongBitDepth { .. })));
    let mut c = small_capture();
    c.subjects[1].images.pop();
    assert!(matches!(save_capture(&tmp.path().join("b"), &c), Err(CaptureError::IncompleteBlock { .. })));
    let mut c = small_capture();
    c.subjects[1].name = "../evil".into();
    assert!(matches!(save_capture(&tmp.path().join("c"), &c), Err(CaptureError::Invalid { .. })));
}
