//! The shipped sample capture through load.capture and save.capture, and a decode of it.

mod common;

use common::*;

fn data() -> String {
    std::fs::canonicalize("datasets").unwrap().display().to_string()
}

fn files(dir: &std::path::Path) -> Vec<(String, String)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        if e.path().is_dir() {
            for f in std::fs::read_dir(e.path()).unwrap().flatten() {
                let name = format!("{}/{}", e.file_name().to_string_lossy(), f.file_name().to_string_lossy());
                out.push((name, file_hash(&f.path())));
            }
        } else {
            out.push((e.file_name().to_string_lossy().into_owned(), file_hash(&e.path())));
        }
    }
    out.sort();
    out
}

#[test]
fn the_sample_capture_loads_and_saves_back_bit_identically() {
    let dir = tempfile::tempdir().unwrap();
    let d = data();
    let g = write(
        &dir.path().join("g.toml"),
        &format!(
            "[nodes.model]\nop = \"face.model\"\npath = \"{d}/mediapipe-face\"\n\
             [nodes.scan]\nop = \"load.capture\"\npath = \"{d}/sample-capture\"\nin = {{ features = \"model.features\" }}\n\
             [nodes.save]\nop = \"save.capture\"\npath = \"copy\"\nin = {{ capture = \"scan.capture\", textures = \"scan.textures\", landmarks = \"scan.landmarks\" }}\n\
             [nodes.points]\nop = \"fringe.decode\"\nin = {{ capture = \"scan.capture\", textures = \"scan.textures\" }}\nunresolved = \"prior\"\n"
        ),
    );
    let r = run(&g, &[], 2);
    assert!(r.ok(), "{:?}", r.failures);
    let cap = r.outputs.get("scan", "capture").unwrap();
    assert_eq!(cap.num_rows(), 2 * 9, "2 subjects x 3 frames x 3 patterns");
    assert_eq!(r.outputs.get("scan", "textures").unwrap().num_rows(), 2 * 3);
    assert!(r.outputs.get("scan", "landmarks").unwrap().num_rows() >= 2 * 30);
    assert_eq!(files(&dir.path().join("copy")), files(&std::path::Path::new(&d).join("sample-capture")));
    // The sink writes again on the next run (a deleted copy comes back).
    std::fs::remove_dir_all(dir.path().join("copy")).unwrap();
    let r2 = run(&g, &[], 2);
    assert_eq!(r2.computed(), ["save"]);
    assert!(dir.path().join("copy/calibration.toml").exists());
    // Decoded points carry colour and are never NaN.
    let pts = r.outputs.get("points", "points").unwrap();
    assert!(pts.num_rows() > 100_000, "{} points", pts.num_rows());
    for c in ["x", "y", "z"] {
        let v = faceflow_nodes::io::f64_column(&pts, "points", c).unwrap();
        assert!(v.iter().all(|x| x.is_finite()));
    }
    assert!(pts.column_by_name("r").is_some());
}

#[test]
fn a_broken_capture_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let src = std::path::Path::new("datasets/sample-capture");
    let dst = dir.path().join("cap");
    for sub in ["", "s1", "s2"] {
        std::fs::create_dir_all(dst.join(sub)).unwrap();
        for e in std::fs::read_dir(src.join(sub)).unwrap().flatten() {
            if e.path().is_file() {
                std::fs::copy(e.path(), dst.join(sub).join(e.file_name())).unwrap();
            }
        }
    }
    std::fs::remove_file(dst.join("s2/img_00004.png")).unwrap();
    let g = write(&dir.path().join("g.toml"), "[nodes.scan]\nop = \"load.capture\"\npath = \"cap\"\n");
    let r = run(&g, &[], 1);
    assert_eq!(r.failures.len(), 1);
    let msg = &r.failures[0].1;
    assert!(msg.contains("img_0000") && msg.contains("s2"), "{msg}");
}

#[test]
fn a_subject_folder_without_images_is_refused_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let src = std::path::Path::new("datasets/sample-capture");
    let dst = dir.path().join("cap");
    for sub in ["", "s1", "s2"] {
        std::fs::create_dir_all(dst.join(sub)).unwrap();
        for e in std::fs::read_dir(src.join(sub)).unwrap().flatten() {
            // s2 keeps its landmarks and textures, loses every camera image.
            let name = e.file_name().to_string_lossy().to_string();
            if e.path().is_file() && !(sub == "s2" && name.starts_with("img_")) {
                std::fs::copy(e.path(), dst.join(sub).join(e.file_name())).unwrap();
            }
        }
    }
    let g = write(&dir.path().join("g.toml"), "[nodes.scan]\nop = \"load.capture\"\npath = \"cap\"\n");
    let r = run(&g, &[], 1);
    assert_eq!(r.failures.len(), 1);
    let msg = &r.failures[0].1;
    assert!(msg.contains("s2: no camera images (img_00000.png ...)"), "{msg}");
}
