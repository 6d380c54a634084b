//! face.model and synth.truth through graphs: tables as documented, truth of "subject C
//! performing subject A's style".

mod common;

use common::*;

const GRAPH: &str = r#"
[nodes.model]
op = "face.model"
path = "DATA/mediapipe-face"

[nodes.truth]
op = "synth.truth"
ict = "DATA/ict-face-light"
mediapipe = "DATA/mediapipe-face"
frames = 30
fps = 60.0
subjects = [
  { name = "a", identity_seed = 1, styles = ["s1"] },
  { name = "c", identity_seed = 3, styles = ["s3"], pose = { seed = 9 } },
  { name = "c_as_a", identity_seed = 3, styles = ["s1"], pose = { seed = 9 } },
]
"#;

fn graph(dir: &std::path::Path) -> std::path::PathBuf {
    let data = std::fs::canonicalize("datasets").unwrap();
    write(&dir.join("g.toml"), &GRAPH.replace("DATA", data.to_str().unwrap()))
}

#[test]
fn face_model_tables_have_the_documented_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let r = run(&graph(dir.path()), &[], 2);
    assert!(r.ok(), "{:?}", r.failures);
    let o = &r.outputs;
    assert_eq!(o.get("model", "coarse").unwrap().num_rows(), 1790);
    assert_eq!(o.get("model", "fine").unwrap().num_rows(), 7342);
    assert_eq!(o.get("model", "features").unwrap().num_rows(), 38);
    assert_eq!(o.get("model", "regions").unwrap().num_rows(), 1790 + 7342);
    assert_eq!(o.get("model", "stencils").unwrap().num_rows(), 7342);
    // The stencils map the coarse nodes onto the fine ones exactly.
    let coarse = faceflow_nodes::io::read_mesh(&o.get("model", "coarse").unwrap(), "coarse").unwrap();
    let fine = faceflow_nodes::io::read_mesh(&o.get("model", "fine").unwrap(), "fine").unwrap();
    let st = o.get("model", "stencils").unwrap();
    let parents = faceflow_nodes::io::read_list_u32(&st, "stencils", "parents").unwrap();
    let weights = faceflow_nodes::io::read_list_f64(&st, "stencils", "weights").unwrap();
    let c = &coarse.values().next().unwrap();
    let f = &fine.values().next().unwrap();
    for v in 0..f.len() {
        let mut p = [0.0; 3];
        for (j, w) in parents[v].iter().zip(&weights[v]) {
            for k in 0..3 {
                p[k] += w * c[*j as usize][k];
            }
        }
        for k in 0..3 {
            // Positions are stored as Float32: compare at its resolution for ~100 mm.
            assert!((p[k] - f[v][k]).abs() < 1e-4, "fine node {v}");
        }
    }
}

#[test]
fn truth_of_one_identity_with_another_style() {
    let dir = tempfile::tempdir().unwrap();
    let r = run(&graph(dir.path()), &[], 2);
    assert!(r.ok(), "{:?}", r.failures);
    let mesh = faceflow_nodes::io::read_mesh(&r.outputs.get("truth", "mesh").unwrap(), "mesh").unwrap();
    assert_eq!(mesh.len(), 3 * 30);
    assert!(mesh.values().all(|v| v.len() == 9409));
    let w = r.outputs.get("truth", "weights").unwrap();
    let rows = faceflow_nodes::io::str_column(&w, "weights", "subject").unwrap();
    let vals = faceflow_nodes::io::f64_column(&w, "weights", "weight").unwrap();
    let of = |s: &str| -> Vec<f64> { rows.iter().zip(&vals).filter(|(r, _)| *r == s).map(|(_, v)| *v).collect() };
    // c_as_a performs a's style: the same weight curves; its identity is c's.
    assert_eq!(of("a"), of("c_as_a"));
    assert_ne!(of("c"), of("c_as_a"));
    let id = r.outputs.get("truth", "identity").unwrap();
    let isub = faceflow_nodes::io::str_column(&id, "identity", "subject").unwrap();
    let iw = faceflow_nodes::io::f64_column(&id, "identity", "weight").unwrap();
    let idof = |s: &str| -> Vec<f64> { isub.iter().zip(&iw).filter(|(r, _)| *r == s).map(|(_, v)| *v).collect() };
    assert_eq!(idof("c"), idof("c_as_a"));
    assert_ne!(idof("a"), idof("c"));
    // Frame 0 is neutral for every built-in style (styles start after t = 0.1 s).
    let f0 = &mesh[&("c".to_string(), 0)];
    let f0b = &mesh[&("c_as_a".to_string(), 0)];
    assert_eq!(f0, f0b, "same identity, same pose seed, both neutral at t = 0");
    // The face is in front of the camera at about the working distance.
    let mean_z: f64 = f0.iter().map(|p| p[2]).sum::<f64>() / f0.len() as f64;
    assert!((650.0..800.0).contains(&mean_z), "{mean_z}");
    let corr = r.outputs.get("truth", "correspondence").unwrap();
    assert_eq!(corr.num_rows(), 38);
}

#[test]
fn bad_subject_specifications_name_the_subject() {
    let dir = tempfile::tempdir().unwrap();
    let g = graph(dir.path());
    let r = run(&g, &["truth.subjects=[{ name = \"x\", identity_seed = 1, styles = [\"s9\"] }]"], 1);
    assert!(r.failures.iter().any(|f| f.1.contains("subject `x`: unknown style `s9`")), "{:?}", r.failures);
    let r = run(
        &g,
        &["truth.subjects=[{ name = \"x\", identity_seed = 1, styles = [{ base = \"s1\", intensity = 7.0 }] }]"],
        1,
    );
    assert!(r.failures.iter().any(|f| f.1.contains("subject `x`") && f.1.contains("intensity")), "{:?}", r.failures);
    let r = run(&g, &["truth.subjects=[{ name = \"x\", identity_seed = 1 }, { name = \"x\", identity_seed = 2 }]"], 1);
    assert!(r.failures.iter().any(|f| f.1.contains("subject `x` is listed twice")), "{:?}", r.failures);
}

const CAPTURE: &str = r#"
[nodes.scan]
op = "synth.capture"
ict = "DATA/ict-face-light"
mediapipe = "DATA/mediapipe-face"
frames = 2
calibration = { fringes = [{ period = 24.0, steps = 3 }, { period = 1200.0, steps = 3 }] }
subjects = [
  { name = "s1", identity_seed = 1, styles = ["s1"] },
  { name = "s2", identity_seed = 2, styles = ["s2"], pose = { seed = 2 } },
]
"#;

#[test]
fn synth_capture_is_bit_identical_with_1_and_2_threads() {
    let data = std::fs::canonicalize("datasets").unwrap();
    let text = CAPTURE.replace("DATA", data.to_str().unwrap());
    let files = |threads: usize| {
        let dir = tempfile::tempdir().unwrap();
        let g = write(&dir.path().join("g.toml"), &text);
        let r = run(&g, &[], threads);
        assert!(r.ok(), "{:?}", r.failures);
        let cache = dir.path().join(".faceflow").join("cache");
        // Every table file of the entry, and the manifest's ports (checksums, rows,
        // per-subject digests); the manifest's timestamp and timing may differ.
        let mut out: Vec<(String, String)> = Vec::new();
        for f in entry_files(&cache) {
            let name = f.strip_prefix(&cache).unwrap().to_string_lossy().into_owned();
            if name.ends_with("manifest.json") {
                let m: serde_json::Value = serde_json::from_slice(&std::fs::read(&f).unwrap()).unwrap();
                out.push((name, m["ports"].to_string()));
            } else {
                out.push((name, file_hash(&f)));
            }
        }
        out
    };
    let (one, two) = (files(1), files(2));
    assert_eq!(one.len(), 10, "{one:?}");
    assert_eq!(one, two);
}
