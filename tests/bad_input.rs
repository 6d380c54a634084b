//! The catalogue of bad input (docs/reliability.md): tables, meshes and parameters
//! that reach an op. Each case runs `faceflow run` on a small graph, as a user would,
//! and checks the exit code and the message on stderr. Graph-file diagnostics are in
//! tests/diagnostics.rs (the tests/bad-graphs corpus); capture folders in
//! nodes/src/capture/kernel/tests.rs, tests/capture.rs and the capture cases here.

mod common;

use std::process::Command;
use std::sync::Arc;

use arrow_array::{ArrayRef, Float32Array, RecordBatch, StringArray, UInt32Array};
use common::*;

/// Writes `files` and the graph next to each other, runs it; returns (exit code, stderr).
fn run_graph(files: &[(&str, &[u8])], graph: &str) -> (i32, String) {
    let dir = tempfile::tempdir().unwrap();
    for (name, bytes) in files {
        let p = dir.path().join(name);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    }
    let g = write(&dir.path().join("g.toml"), graph);
    let out = Command::new(env!("CARGO_BIN_EXE_faceflow")).arg("run").arg(&g).output().unwrap();
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn expect_failure(files: &[(&str, &[u8])], graph: &str, message: &str) {
    let (code, text) = run_graph(files, graph);
    assert_eq!(code, 1, "exit code; stderr:\n{text}");
    assert!(text.contains(message), "expected `{message}` in:\n{text}");
    assert!(!text.contains("internal error"), "an op panicked:\n{text}");
}

fn load(path: &str, kind: &str) -> String {
    format!("[nodes.load]\nop = \"load.table\"\npath = \"{path}\"\nkind = \"{kind}\"\n")
}

fn parquet(batch: &RecordBatch) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.parquet");
    faceflow_engine::table::write_table(&p, batch).unwrap();
    std::fs::read(p).unwrap()
}

/// A mesh row: subject, frame, vertex, x (y and z follow from x).
type MeshRow<'a> = (&'a str, u32, u32, f32);

fn mesh_batch(rows: &[MeshRow<'_>]) -> RecordBatch {
    let col =
        |f: &dyn Fn(&MeshRow<'_>) -> u32| -> ArrayRef { Arc::new(UInt32Array::from_iter_values(rows.iter().map(f))) };
    RecordBatch::try_from_iter(vec![
        ("subject", Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.0))) as ArrayRef),
        ("frame", col(&|r| r.1)),
        ("vertex", col(&|r| r.2)),
        ("x", Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.3))) as ArrayRef),
        ("y", Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.3 * 2.0))) as ArrayRef),
        ("z", Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.3 + 1.0))) as ArrayRef),
    ])
    .unwrap()
}

// ---------------------------------------------------------------------------------
// Tables (load.table).

#[test]
fn table_of_the_wrong_kind() {
    let feat = std::fs::read("tests/fuzz-corpus/table/features.parquet").unwrap();
    expect_failure(
        &[("t.parquet", &feat)],
        &load("t.parquet", "mesh"),
        "t.parquet: not a `mesh` table: missing column `vertex` required by kind `mesh`",
    );
}

#[test]
fn table_with_a_missing_column() {
    expect_failure(
        &[("t.csv", b"subject,frame,vertex,x,y\ns1,0,0,1,2\n")],
        &load("t.csv", "mesh"),
        "t.csv: not a `mesh` table: missing column `z` required by kind `mesh`",
    );
}

#[test]
fn table_with_a_column_of_the_wrong_type() {
    let b = mesh_batch(&[("s1", 0, 0, 1.0)]);
    let b = RecordBatch::try_from_iter(b.schema().fields().iter().zip(b.columns()).map(|(f, c)| {
        let c: ArrayRef = if f.name() == "frame" { Arc::new(StringArray::from(vec!["zero"])) } else { c.clone() };
        (f.name().clone(), c)
    }))
    .unwrap();
    expect_failure(
        &[("t.parquet", &parquet(&b))],
        &load("t.parquet", "mesh"),
        "t.parquet: not a `mesh` table: column `frame` has type Utf8 but kind `mesh` requires UInt32",
    );
    // In a CSV file the kind's types are used to read: the bad value is named.
    expect_failure(
        &[("t.csv", b"subject,frame,vertex,x,y,z\ns1,0,0,1,2,3\ns1,one,1,1,2,3\n")],
        &load("t.csv", "mesh"),
        "t.csv: Parser error: Error while parsing value 'one' as type 'UInt32' for column 1 at line 2",
    );
}

#[test]
fn empty_table() {
    expect_failure(
        &[("t.csv", b"subject,frame,vertex,x,y,z\n")],
        &load("t.csv", "mesh"),
        "t.csv: the table has no rows (set allow_empty = true to accept it)",
    );
    let (code, text) =
        run_graph(&[("t.csv", b"subject,frame,vertex,x,y,z\n")], &(load("t.csv", "mesh") + "allow_empty = true\n"));
    assert_eq!(code, 0, "{text}");
}

#[test]
fn nan_and_infinite_values() {
    for v in ["NaN", "inf", "-inf"] {
        let csv = format!("subject,frame,vertex,x,y,z\ns1,0,0,1,2,3\ns1,0,1,1,{v},3\n");
        expect_failure(
            &[("t.csv", csv.as_bytes())],
            &load("t.csv", "mesh"),
            "t.csv: column `y` holds a NaN or infinite value at row 1",
        );
    }
    // In a list column: the row of the list.
    let b = RecordBatch::try_from_iter(vec![
        ("subject", Arc::new(StringArray::from(vec!["s1", "s1"])) as ArrayRef),
        ("frame", Arc::new(UInt32Array::from(vec![0, 1])) as ArrayRef),
        ("values", faceflow_nodes::io::list_f64(&[vec![1.0, 2.0], vec![3.0, f64::NAN]])),
    ])
    .unwrap();
    expect_failure(
        &[("t.parquet", &parquet(&b))],
        &load("t.parquet", "features"),
        "t.parquet: column `values` holds a NaN or infinite value at row 1",
    );
}

#[test]
fn null_key() {
    expect_failure(
        &[("t.csv", b"subject,frame,vertex,x,y,z\ns1,0,0,1,2,3\n,0,1,1,2,3\n")],
        &load("t.csv", "mesh"),
        "t.csv: column `subject` is empty at row 1 (key columns may not be null)",
    );
}

#[test]
fn malformed_files() {
    expect_failure(
        &[("t.csv", b"subject,frame,vertex,x,y,z\ns1,0,0,1,2\n")],
        &load("t.csv", "mesh"),
        "t.csv: Csv error: incorrect number of fields for line 2, expected 6 got 5",
    );
    expect_failure(&[("t.parquet", b"not a parquet file at all")], &load("t.parquet", "mesh"), "t.parquet: ");
    expect_failure(&[("t.arrow", b"ARROW1\0\0garbage")], &load("t.arrow", "mesh"), "t.arrow: ");
    let (code, text) = run_graph(&[("t.txt", b"x")], &load("t.txt", "table"));
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("t.txt: unknown table format (use .parquet, .arrow or .csv)"), "{text}");
}

// ---------------------------------------------------------------------------------
// Meshes (normalize, via load.table).

fn normalize_graph() -> String {
    load("m.parquet", "mesh") + "[nodes.norm]\nop = \"normalize\"\nin = { mesh = \"load.table\" }\n"
}

#[test]
fn mesh_with_a_vertex_twice_or_missing() {
    let b = mesh_batch(&[("s1", 0, 0, 1.0), ("s1", 0, 0, 2.0), ("s1", 1, 0, 1.0), ("s1", 1, 1, 2.0)]);
    expect_failure(
        &[("m.parquet", &parquet(&b))],
        &normalize_graph(),
        "input `mesh`: subject s1 frame 0 has vertex 0 out of order or twice (vertices must be 0..n, once each)",
    );
    let b = mesh_batch(&[("s1", 0, 0, 1.0), ("s1", 0, 2, 2.0)]);
    expect_failure(&[("m.parquet", &parquet(&b))], &normalize_graph(), "frame 0 has vertex 2 out of order or twice");
}

#[test]
fn mesh_frames_with_different_vertex_counts() {
    let b =
        mesh_batch(&[("s1", 0, 0, 1.0), ("s1", 0, 1, 2.0), ("s1", 0, 2, 0.5), ("s1", 1, 0, 1.0), ("s1", 1, 1, 2.0)]);
    expect_failure(
        &[("m.parquet", &parquet(&b))],
        &normalize_graph(),
        "subject s1: frame 1 has 2 vertices, frame 0 has 3",
    );
}

// ---------------------------------------------------------------------------------
// Parameters out of range for the data.

fn features_graph(frames: usize, rest: &str) -> String {
    format!("[nodes.gen]\nop = \"table.synthetic\"\nsubjects = [\"s1\", \"s2\"]\nframes = {frames}\ndims = 4\n{rest}")
}

#[test]
fn k_larger_than_the_sequence() {
    expect_failure(
        &[],
        &features_graph(6, "[nodes.embed]\nop = \"embed.lle\"\nin = { features = \"gen.features\" }\nk = 8\n"),
        "subject s1: k = 8 neighbours needs more than 8 frames; the sequence has 6",
    );
}

#[test]
fn negative_and_zero_sizes_are_refused_before_running() {
    let (code, text) = run_graph(&[], &features_graph(0, ""));
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("parameter `frames` of node `gen` (op `table.synthetic`): 0 is out of range"), "{text}");
    let (code, text) = run_graph(
        &[],
        &features_graph(10, "[nodes.embed]\nop = \"embed.lle\"\nin = { features = \"gen.features\" }\nk = -3\n"),
    );
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("parameter `k` of node `embed` (op `embed.lle`)"), "{text}");
}

#[test]
fn a_k_range_whose_min_exceeds_its_max_is_refused_before_running() {
    let (code, text) = run_graph(
        &[],
        &features_graph(
            20,
            "[nodes.embed]\nop = \"embed.lle\"\nin = { features = \"gen.features\" }\nk = \"auto\"\nk_range = [9, 5]\n",
        ),
    );
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("k_range") && text.contains("min is larger than max"), "{text}");
}

#[test]
fn more_style_components_than_subjects() {
    let rest = "[nodes.embed]\nop = \"embed.lle\"\nin = { features = \"gen.features\" }\nk = 4\n\
                [nodes.unified]\nop = \"manifold.unify\"\nin = { embedding = \"embed.embedding\" }\n\
                [nodes.grbf]\nop = \"fit.grbf\"\nin = { unified = \"unified.unified\", mean = \"unified.mean\", features = \"gen.features\" }\ncentres = 6\n\
                [nodes.style]\nop = \"style.svd\"\nin = { coefficients = \"grbf.coefficients\" }\ncomponents = 5\n";
    expect_failure(&[], &features_graph(20, rest), "parameter `components` = 5 is more than the 2 subjects");
}

#[test]
fn faces_beyond_the_mesh_or_degenerate() {
    use faceflow_nodes::io::{faces_table, read_faces};
    let ok = faces_table(&[[0, 1, 2], [1, 2, 3]]);
    assert_eq!(read_faces(&ok, "faces", Some(4)).unwrap().len(), 2);
    let beyond = faces_table(&[[0, 1, 2], [1, 2, 4]]);
    let e = read_faces(&beyond, "faces", Some(4)).unwrap_err().message;
    assert!(e.contains("input `faces`: triangle 1 = [1, 2, 4] refers to a vertex beyond the mesh's 4 vertices"), "{e}");
    let degenerate = faces_table(&[[0, 1, 2], [3, 3, 1]]);
    let e = read_faces(&degenerate, "faces", Some(4)).unwrap_err().message;
    assert!(e.contains("input `faces`: triangle 1 is degenerate (repeats a vertex)"), "{e}");
}

#[test]
fn non_manifold_or_inconsistently_oriented_triangles() {
    use faceflow_nodes::io::check_manifold;
    // Two triangles sharing edge 1-2 in opposite directions: a manifold patch.
    assert!(check_manifold(&[[0, 1, 2], [2, 1, 3]], "faces").is_ok());
    let e = check_manifold(&[[0, 1, 2], [2, 1, 3], [1, 2, 4]], "faces").unwrap_err().message;
    assert!(e.contains("input `faces`: triangles 0 and 2 run through edge 1-2 in the same direction"), "{e}");
    // A third triangle on edge 1-2, whichever way round, repeats a direction.
    let e = check_manifold(&[[0, 1, 2], [2, 1, 3], [4, 2, 1]], "faces").unwrap_err().message;
    assert!(e.contains("triangles 1 and 2 run through edge 2-1 in the same direction: a non-manifold edge"), "{e}");
    let e = check_manifold(&[[0, 1, 2], [2, 1, 3], [2, 1, 4]], "faces").unwrap_err().message;
    assert!(e.contains("triangles 1 and 2 run through edge 2-1 in the same direction"), "{e}");
}

#[test]
fn a_generic_model_mesh_of_the_wrong_vertex_count() {
    use faceflow_nodes::track::fine::carry;
    // track.fine checks the base mesh against the stencils before carrying anything;
    // the kernel it feeds assumes matching sizes, so the check is at the op.
    let stencils = vec![vec![(0u32, 1.0)], vec![(1, 1.0)], vec![(0, 0.5), (1, 0.5)]];
    let moved = carry(&[[0.0; 3]; 3], &stencils, &[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], &[[0.0; 3]; 2]);
    assert_eq!(moved[2], [0.5, 0.0, 0.0]);
    let root = env!("CARGO_MANIFEST_DIR");
    let graph = format!(
        "[nodes.model]\nop = \"face.model\"\npath = \"{root}/datasets/mediapipe-face\"\n\
         [nodes.base]\nop = \"load.table\"\npath = \"base.parquet\"\nkind = \"mesh\"\n\
         [nodes.fine]\nop = \"track.fine\"\nin = {{ base = \"base.table\", coarse = \"model.coarse\", points = \"pts.table\", faces = \"model.fine_faces\", stencils = \"model.stencils\" }}\n\
         [nodes.pts]\nop = \"load.table\"\npath = \"pts.csv\"\nkind = \"points\"\n"
    );
    let base = parquet(&mesh_batch(&[("generic", 0, 0, 1.0), ("generic", 0, 1, 2.0), ("generic", 0, 2, 3.0)]));
    let pts = b"subject,frame,u,v,x,y,z,quality\ngeneric,0,1,1,0.0,0.0,700.0,0.5\n";
    expect_failure(
        &[("base.parquet", &base), ("pts.csv", pts)],
        &graph,
        "input `base`: subject generic has 3 vertices, the stencils map onto 7342",
    );
}

#[test]
fn a_mesh_whose_base_frame_has_zero_size() {
    let b = mesh_batch(&[("s1", 0, 0, 1.0), ("s1", 0, 1, 1.0), ("s1", 1, 0, 1.0), ("s1", 1, 1, 2.0)]);
    expect_failure(
        &[("m.parquet", &parquet(&b))],
        &normalize_graph(),
        "subject s1: degenerate input: the base frame (frame 0) has zero size: all its nodes coincide",
    );
}

#[test]
fn a_node_fed_by_a_cycle_is_a_cycle_diagnostic_not_a_crash() {
    // Found by tests/fuzz.rs: `a` reads from the cycle b -> c -> b, and the cycle search
    // used to panic on it.
    let text = std::fs::read_to_string("tests/fuzz-corpus/graph/found-cycle-with-a-tail.toml").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let g = write(&dir.path().join("g.toml"), &text);
    let out = Command::new(env!("CARGO_BIN_EXE_faceflow")).arg("check").arg(&g).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("error[cycle]: the nodes form a cycle: b -> c -> b") || err.contains("c -> b -> c"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn the_generic_model_passes_the_manifold_check_at_both_levels() {
    use faceflow_nodes::face::kernel::FaceModelParams;
    let d = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/mediapipe-face");
    let m = faceflow_nodes::face::op::load_model(&d, &FaceModelParams::default()).unwrap();
    faceflow_nodes::io::check_manifold(&m.coarse.triangles, "coarse_faces").unwrap();
    faceflow_nodes::io::check_manifold(&m.fine.triangles, "fine_faces").unwrap();
}

// ---------------------------------------------------------------------------------
// Synthesis (synth.morph, synth.transfer, eval.sequence) on a small learned model.

/// Two subjects of 5 nodes moving smoothly over 20 frames, as a mesh table.
fn moving_meshes(nodes: u32) -> Vec<u8> {
    let mut s = Vec::new();
    let mut f = Vec::new();
    let mut v = Vec::new();
    let (mut x, mut y, mut z) = (Vec::new(), Vec::new(), Vec::new());
    for (k, subj) in ["s1", "s2"].iter().enumerate() {
        for t in 0..20u32 {
            let a = (t as f32 / 19.0 * std::f32::consts::PI).sin() * (1.0 + k as f32 * 0.3);
            for n in 0..nodes {
                s.push(*subj);
                f.push(t);
                v.push(n);
                let ang = n as f32 * 1.3;
                x.push(30.0 * ang.cos() + a * (n as f32 * 0.7).sin());
                y.push(30.0 * ang.sin() + a * 0.5 * n as f32);
                z.push(500.0 + 5.0 * n as f32 + a * a);
            }
        }
    }
    let b = RecordBatch::try_from_iter(vec![
        ("subject", Arc::new(StringArray::from_iter_values(s)) as ArrayRef),
        ("frame", Arc::new(UInt32Array::from_iter_values(f)) as ArrayRef),
        ("vertex", Arc::new(UInt32Array::from_iter_values(v)) as ArrayRef),
        ("x", Arc::new(Float32Array::from_iter_values(x)) as ArrayRef),
        ("y", Arc::new(Float32Array::from_iter_values(y)) as ArrayRef),
        ("z", Arc::new(Float32Array::from_iter_values(z)) as ArrayRef),
    ])
    .unwrap();
    parquet(&b)
}

fn model_graph(rest: &str) -> String {
    load("m.parquet", "mesh")
        + "[nodes.norm]\nop = \"normalize\"\nin = { mesh = \"load.table\" }\n\
           [nodes.embed]\nop = \"embed.lle\"\nin = { features = \"norm.displacements\" }\nk = 4\n\
           [nodes.unified]\nop = \"manifold.unify\"\nin = { embedding = \"embed.embedding\" }\n\
           [nodes.grbf]\nop = \"fit.grbf\"\nin = { unified = \"unified.unified\", mean = \"unified.mean\", features = \"norm.positions\" }\ncentres = 8\n\
           [nodes.style]\nop = \"style.svd\"\nin = { coefficients = \"grbf.coefficients\" }\n"
        + rest
}

const MODEL_IN: &str =
    "tensor = \"style.tensor\", styles = \"style.styles\", centres = \"grbf.centres\", unified = \"unified.unified\", scale = \"norm.scale\"";

#[test]
fn a_morph_between_a_subject_and_itself_is_refused_before_running() {
    let g =
        model_graph(&format!("[nodes.m]\nop = \"synth.morph\"\nin = {{ {MODEL_IN} }}\nfrom = \"s1\"\nto = \"s1\"\n"));
    let (code, text) = run_graph(&[("m.parquet", &moving_meshes(5))], &g);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("a morph needs two subjects"), "{text}");
}

#[test]
fn a_morph_to_an_unknown_subject_names_it_and_the_ones_there_are() {
    let g =
        model_graph(&format!("[nodes.m]\nop = \"synth.morph\"\nin = {{ {MODEL_IN} }}\nfrom = \"s1\"\nto = \"s9\"\n"));
    expect_failure(&[("m.parquet", &moving_meshes(5))], &g, "input `styles` has no subject `s9` (it has: s1, s2)");
}

#[test]
fn a_transfer_style_weight_that_is_not_a_number_is_refused_before_running() {
    let g = model_graph(&format!(
        "[nodes.t]\nop = \"synth.transfer\"\nin = {{ base = \"load.table\", {MODEL_IN} }}\nstyle = {{ s1 = \"half\" }}\n"
    ));
    let (code, text) = run_graph(&[("m.parquet", &moving_meshes(5))], &g);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("the weight of `s1` must be a number"), "{text}");
}

#[test]
fn a_transfer_base_with_other_nodes_than_the_model() {
    let other = {
        let dir = tempfile::tempdir().unwrap();
        let b = mesh_batch(&[("new", 0, 0, 1.0), ("new", 0, 1, 2.0), ("new", 0, 2, 4.0)]);
        let p = dir.path().join("b.parquet");
        faceflow_engine::table::write_table(&p, &b).unwrap();
        std::fs::read(p).unwrap()
    };
    let g = model_graph(&format!(
        "[nodes.base]\nop = \"load.table\"\npath = \"b.parquet\"\nkind = \"mesh\"\n\
         [nodes.t]\nop = \"synth.transfer\"\nin = {{ base = \"base.table\", {MODEL_IN} }}\nstyle = \"s1\"\n"
    ));
    expect_failure(
        &[("m.parquet", &moving_meshes(5)), ("b.parquet", &other)],
        &g,
        "base new: the base geometry has 3 nodes, the model was learned on meshes of 5",
    );
}

#[test]
fn a_vertex_comparison_against_a_truth_of_another_topology() {
    let faces = b"a,b,c\n0,1,2\n";
    let g = model_graph(&format!(
        "[nodes.m]\nop = \"synth.morph\"\nin = {{ {MODEL_IN} }}\nfrom = \"s1\"\nto = \"s2\"\nalphas = [1.0]\n\
         [nodes.truth]\nop = \"load.table\"\npath = \"t.parquet\"\nkind = \"mesh\"\n\
         [nodes.faces]\nop = \"load.table\"\npath = \"f.csv\"\nkind = \"faces\"\n\
         [nodes.e]\nop = \"eval.sequence\"\nin = {{ mesh = \"m.mesh\", truth = \"truth.table\", faces = \"faces.table\" }}\n\
         correspondence = \"vertex\"\ntruth_subjects = {{ \"s1-s2@1\" = \"s1\" }}\n"
    ));
    let truth = moving_meshes(4);
    expect_failure(
        &[("m.parquet", &moving_meshes(5)), ("t.parquet", &truth), ("f.csv", faces)],
        &g,
        "vertex correspondence needs the same vertices: truth frame 0 has 4, the sequence 5",
    );
}

// Outputs.

#[test]
fn a_report_path_inside_an_existing_file_fails_naming_the_node() {
    // `blocker` is a file, so the folder `blocker/` for the report cannot be created.
    // The other nodes still run and are cached.
    let (code, text) = run_graph(
        &[("blocker", b"not a folder")],
        "[nodes.gen]\nop = \"table.synthetic\"\n[nodes.page]\nop = \"report\"\npath = \"blocker/run.html\"\n",
    );
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("node `page` (op `report`) failed: cannot create folder"), "{text}");
    assert!(text.contains("blocker"), "{text}");
    assert!(text.contains("gen: computed"), "{text}");
}

#[test]
fn a_texture_term_on_points_without_colour() {
    use faceflow_nodes::io;
    use faceflow_nodes::track::fine::read_texture_pixels;
    let cols = |rgb: bool| {
        let mut c = vec![
            ("subject", io::strings(["s1", "s1", "s1"])),
            ("frame", io::u32s([0, 0, 1])),
            ("u", io::u32s([10, 11, 10])),
            ("v", io::u32s([20, 20, 20])),
            ("x", io::f64s([0.0, 0.5, 0.0])),
            ("y", io::f64s([0.0; 3])),
            ("z", io::f64s([700.0, 700.5, 701.0])),
        ];
        if rgb {
            c.push(("r", std::sync::Arc::new(arrow_array::UInt8Array::from(vec![255u8, 0, 30])) as _));
            c.push(("g", std::sync::Arc::new(arrow_array::UInt8Array::from(vec![255u8, 0, 60])) as _));
            c.push(("b", std::sync::Arc::new(arrow_array::UInt8Array::from(vec![255u8, 0, 90])) as _));
        }
        io::table(c)
    };
    let scans = |b: &arrow_array::RecordBatch| faceflow_nodes::register::op::read_scans(b, "points").unwrap();
    let e = read_texture_pixels(&cols(false), "points", &scans(&cols(false)), "the texture term", "texture = false")
        .unwrap_err()
        .message;
    assert!(
        e.contains("input `capture` is connected for the texture term, but input `points` has no r, g, b columns"),
        "{e}"
    );
    // track.coarse's image term reads the same columns and names its own switch.
    let e = faceflow_nodes::track::coarse::read_image_pixels(&cols(false), "points", &scans(&cols(false)))
        .unwrap_err()
        .message;
    assert!(
        e.contains("input `capture` is connected for track.coarse's image term, but input `points` has no r, g, b")
            && e.contains("image_weight = 0"),
        "{e}"
    );
    let px =
        read_texture_pixels(&cols(true), "points", &scans(&cols(true)), "the texture term", "texture = false").unwrap();
    let f0 = &px[&("s1".to_string(), 0)];
    assert_eq!(f0.len(), 2);
    assert_eq!((f0[0].u, f0[0].v, f0[0].intensity), (10, 20, 1.0));
    assert_eq!(f0[1].intensity, 0.0);
    assert!((px[&("s1".to_string(), 1)][0].intensity - 60.0 / 255.0).abs() < 1e-12);
}
