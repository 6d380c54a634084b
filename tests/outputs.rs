//! Output sinks end to end: a synthetic mesh sequence exported as PLY, OBJ and glTF
//! binary (checked by the Khronos glTF validator and read back), rendered into a contact
//! sheet, and an embedding and style vectors plotted.
//!
//! The validator is the npm package gltf-validator in tools/gltf (`.ci/run` installs it
//! with `npm ci --omit=dev --prefix tools/gltf`); the test fails, with that instruction,
//! when it is missing: it is never skipped.

mod common;

use std::path::Path;
use std::process::Command;

use faceflow_nodes::output::kernel::export::read_ply;

fn graph(dir: &Path) -> std::path::PathBuf {
    let root = env!("CARGO_MANIFEST_DIR");
    common::write(
        &dir.join("g.toml"),
        &format!(
            r#"[nodes.truth]
op = "synth.truth"
ict = "{root}/datasets/ict-face-light"
mediapipe = "{root}/datasets/mediapipe-face"
frames = 4
subjects = [{{ name = "s1", identity_seed = 1, styles = ["s1"] }}, {{ name = "s2", identity_seed = 2, styles = ["brows2"] }}]

[nodes.export]
op = "export.mesh"
in = {{ mesh = "truth.mesh", faces = "truth.faces" }}
path = "meshes"
formats = ["ply", "obj", "glb"]

[nodes.sheet]
op = "render.sheet"
in = {{ mesh = "truth.mesh", faces = "truth.faces" }}
path = "sheet.png"
columns = 3
tile_px = 96
supersample = 1
title = "truth"

[nodes.gen]
op = "table.synthetic"
frames = 30

[nodes.lle]
op = "embed.lle"
in = {{ features = "gen.features" }}
k = 6

[nodes.plot]
op = "plot.embedding"
in = {{ embedding = "lle.embedding" }}
path = "embedding.png"
"#
        ),
    )
}

#[test]
fn meshes_sheets_and_plots_are_written_and_the_glb_passes_the_khronos_validator() {
    let dir = tempfile::tempdir().unwrap();
    let g = graph(dir.path());
    let r = common::run(&g, &[], 2);
    assert!(r.ok(), "{:?}", r.failures);
    let d = dir.path();
    // PLY and OBJ per frame, read back with the right sizes.
    let ply = std::fs::read(d.join("meshes/s1/frame_00003.ply")).unwrap();
    let mesh = read_ply(&ply[..]).unwrap();
    assert_eq!(mesh.positions.len(), 9409, "ICT light has 9,409 face-area vertices");
    assert!(!mesh.triangles.is_empty());
    let obj = std::fs::read_to_string(d.join("meshes/s2/frame_00000.obj")).unwrap();
    assert_eq!(obj.lines().filter(|l| l.starts_with("v ")).count(), 9409);
    // PNGs start with the PNG signature.
    for f in ["sheet.png", "embedding.png"] {
        let b = std::fs::read(d.join(f)).unwrap();
        assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "{f}");
    }
    // The glb: the Khronos validator must report no error.
    let tools = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/gltf");
    assert!(
        tools.join("node_modules/gltf-validator").exists(),
        "the glTF validator is not installed: run `npm ci --omit=dev --prefix tools/gltf` (as .ci/run does)"
    );
    for s in ["s1", "s2"] {
        let glb = d.join(format!("meshes/{s}.glb"));
        let out = Command::new("node").arg(tools.join("validate_gltf.mjs")).arg(&glb).output().expect("node runs");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "validator failed on {}: {stderr}", glb.display());
        assert!(stderr.contains(": 0 errors"), "{stderr}");
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(report["issues"]["numErrors"], 0);
        // One morph target per frame and one animation.
        assert_eq!(report["info"]["animationCount"], 1, "{}", report["info"]);
    }
}

/// Mean colour of the non-background pixels of a PNG, and how many there are.
fn face_colour(png: &Path) -> ([f64; 3], usize) {
    let img = image::open(png).unwrap().to_rgb8();
    let (mut sum, mut n) = ([0.0f64; 3], 0usize);
    for p in img.pixels() {
        if p.0 != [255, 255, 255] && p.0.iter().any(|&c| c > 40) {
            for (s, c) in sum.iter_mut().zip(p.0) {
                *s += c as f64;
            }
            n += 1;
        }
    }
    (sum.map(|s| s / n.max(1) as f64), n)
}

#[test]
fn a_contact_sheet_can_be_textured_from_the_capture() {
    let dir = tempfile::tempdir().unwrap();
    let root = env!("CARGO_MANIFEST_DIR");
    let g = common::write(
        &dir.path().join("g.toml"),
        &format!(
            r#"[nodes.scan]
op = "synth.capture"
ict = "{root}/datasets/ict-face-light"
mediapipe = "{root}/datasets/mediapipe-face"
frames = 1
subjects = [{{ name = "s1", identity_seed = 1, styles = ["s1"] }}]

[nodes.plain]
op = "render.sheet"
in = {{ mesh = "scan.mesh", faces = "scan.faces" }}
path = "plain.png"
frames = [0]
tile_px = 128
supersample = 1

[nodes.textured]
op = "render.sheet"
in = {{ mesh = "scan.mesh", faces = "scan.faces", textures = "scan.textures", capture = "scan.capture" }}
path = "textured.png"
frames = [0]
tile_px = 128
supersample = 1

[nodes.no_calibration]
op = "render.sheet"
in = {{ mesh = "scan.mesh", faces = "scan.faces", textures = "scan.textures" }}
path = "bad.png"
frames = [0]
"#
        ),
    );
    let r = common::run(&g, &[], 2);
    let (plain, np) = face_colour(&dir.path().join("plain.png"));
    let (tex, nt) = face_colour(&dir.path().join("textured.png"));
    // The plain sheet is grey (R = G = B up to shading); the textured one has the
    // synthetic skin's colour, red above green above blue, over most of the silhouette
    // (what the camera did not see, such as the neck under the chin and the projector's
    // shadow, takes the texture's dark pixels).
    assert!(np > 1000 && nt as f64 > 0.6 * np as f64, "{np} plain vs {nt} textured face pixels");
    assert!((plain[0] - plain[2]).abs() < 2.0, "plain sheet not grey: {plain:?}");
    assert!(tex[0] > tex[1] + 5.0 && tex[1] > tex[2], "textured sheet not skin-coloured: {tex:?}");
    // Textures without the capture's calibration: a clear error naming the missing input.
    let msg = r.failures.iter().find(|(n, _)| n == "no_calibration").map(|(_, m)| m.clone()).unwrap_or_default();
    assert!(msg.contains("input `textures` needs input `capture` too"), "{:?}", r.failures);
}

#[test]
fn sinks_and_exports_whose_files_are_in_place_are_not_redone_but_deleted_or_edited_ones_are() {
    use faceflow_engine::Outcome;
    let dir = tempfile::tempdir().unwrap();
    let g = common::write(
        &dir.path().join("g.toml"),
        r#"[nodes.gen]
op = "table.synthetic"
frames = 30

[nodes.lle]
op = "embed.lle"
in = { features = "gen.features" }
k = 6

[nodes.plot]
op = "plot.embedding"
in = { embedding = "lle.embedding" }
path = "out/embedding.png"

[[export]]
from = "lle.embedding"
path = "out/embedding.csv"
"#,
    );
    let outcome = |r: &faceflow_engine::RunReport, node: &str| {
        r.events.iter().rev().find(|e| e.node == node).map(|e| e.outcome).unwrap()
    };
    let (png, csv) = (dir.path().join("out/embedding.png"), dir.path().join("out/embedding.csv"));
    let r = common::run(&g, &[], 2);
    assert!(r.ok(), "{:?}", r.failures);
    assert_eq!(outcome(&r, "plot"), Outcome::Computed);
    let (h_png, h_csv) = (common::file_hash(&png), common::file_hash(&csv));
    let csv_time = std::fs::metadata(&csv).unwrap().modified().unwrap();
    // Nothing changed: the sink is taken as done, the export is not rewritten.
    let r = common::run(&g, &[], 2);
    assert_eq!(outcome(&r, "plot"), Outcome::Cached);
    assert_eq!(r.outputs.get("plot", "files").unwrap().num_rows(), 1, "the listing is still there for readers");
    assert_eq!(std::fs::metadata(&csv).unwrap().modified().unwrap(), csv_time);
    assert!(r.record.exports.iter().any(|e| e.ends_with("embedding.csv")));
    // Deleted files come back; edited ones are restored.
    std::fs::remove_file(&png).unwrap();
    std::fs::write(&csv, "edited by hand\n").unwrap();
    let r = common::run(&g, &[], 2);
    assert_eq!(outcome(&r, "plot"), Outcome::Computed);
    assert_eq!((common::file_hash(&png), common::file_hash(&csv)), (h_png.clone(), h_csv.clone()));
    std::fs::write(&png, b"not a png").unwrap();
    let r = common::run(&g, &[], 2);
    assert_eq!(outcome(&r, "plot"), Outcome::Computed);
    assert_eq!(common::file_hash(&png), h_png);
    // An edit that keeps the size (the stamp's size and time no longer both match, so
    // the hash decides) is restored too, also right after a run.
    let mut same_size = std::fs::read(&csv).unwrap();
    same_size[0] ^= 1;
    std::fs::write(&csv, &same_size).unwrap();
    let _ = common::run(&g, &[], 2);
    assert_eq!(common::file_hash(&csv), h_csv);
    std::fs::write(&csv, &same_size).unwrap();
    let _ = common::run(&g, &[], 2);
    assert_eq!(common::file_hash(&csv), h_csv);
    // A changed input runs the sink again.
    let r = common::run(&g, &["lle.k=7"], 2);
    assert_eq!(outcome(&r, "plot"), Outcome::Computed);
}
