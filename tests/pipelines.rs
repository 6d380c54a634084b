//! The project's pipeline tests: every graph under tests/graphs/ is run with
//! `faceflow test`, which evaluates its [[expect]] tables. Adding an accuracy test is
//! adding one TOML file. Intermediates are cached under target/, so a second
//! `cargo test` reuses them.

mod common;

use std::path::PathBuf;
use std::process::Command;

fn graphs() -> Vec<PathBuf> {
    let mut g: Vec<PathBuf> = std::fs::read_dir("tests/graphs")
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    g.sort();
    g
}

fn cache_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("pipeline-cache")
}

#[test]
fn every_pipeline_graph_meets_its_expectations() {
    let graphs = graphs();
    assert!(!graphs.is_empty());
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_faceflow"));
    cmd.arg("test").args(&graphs).arg("--cache").arg(cache_dir());
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    println!("{stdout}");
    assert!(out.status.success(), "expectations failed:\n{stdout}\n{stderr}");
    let summary = stdout.lines().last().unwrap();
    assert!(summary.contains(" 0 failed"), "{summary}");
    assert!(!summary.contains("expectations: 0 passed"), "{summary}");
}

#[test]
fn every_shipped_graph_is_valid() {
    // The full-size graphs are too slow for the test suite; their small variants run
    // above (tests/graphs/ includes them). Every shipped graph must at least validate.
    let mut shipped: Vec<PathBuf> = ["graphs", "graphs/examples"]
        .iter()
        .flat_map(|d| std::fs::read_dir(d).unwrap().flatten().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    shipped.sort();
    assert!(shipped.len() >= 12, "{shipped:?}");
    for name in ["acquire", "track", "learn", "morph", "transfer", "paper"] {
        for variant in [format!("graphs/{name}.toml"), format!("graphs/{name}-small.toml")] {
            assert!(shipped.contains(&PathBuf::from(&variant)), "{variant} is shipped");
        }
    }
    for g in &shipped {
        let out = Command::new(env!("CARGO_BIN_EXE_faceflow")).arg("check").arg(g).output().unwrap();
        assert!(out.status.success(), "{}: {}", g.display(), String::from_utf8_lossy(&out.stderr));
    }
}

#[test]
fn expectations_that_do_not_hold_fail_with_exit_one_and_say_why() {
    let dir = tempfile::tempdir().unwrap();
    let g = common::write(
        &dir.path().join("g.toml"),
        "[nodes.gen]\nop = \"table.synthetic\"\nframes = 10\n[[expect]]\nfrom = \"gen.features\"\nagg = \"count\"\nmax = 5\n\
         [[expect]]\nfrom = \"gen.features\"\ncolumn = \"frame\"\nagg = \"mean\"\napprox = 4.5\ntol = 1e-12\n\
         [[expect]]\nfrom = \"gen.features\"\ncolumn = \"nope\"\nagg = \"mean\"\nmax = 1\n",
    );
    let out = Command::new(env!("CARGO_BIN_EXE_faceflow")).arg("test").arg(&g).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}");
    assert!(stdout.contains("FAIL count(gen.features): 10 (want <= 5; 10 rows)"), "{stdout}");
    assert!(stdout.contains("ok   mean(gen.features.frame): 4.5"), "{stdout}");
    assert!(stdout.contains("g.toml:16:10: no column `nope` (columns: subject, frame, values)"), "{stdout}");
    assert!(stdout.contains("expectations: 1 passed, 2 failed"), "{stdout}");
}

#[test]
fn malformed_expectations_are_graph_errors_with_locations() {
    let dir = tempfile::tempdir().unwrap();
    let g = common::write(
        &dir.path().join("g.toml"),
        "[nodes.gen]\nop = \"table.synthetic\"\n[[expect]]\nfrom = \"gen.features\"\ncolumn = \"subject\"\nagg = \"mean\"\nmax = 1\n\
         [[expect]]\nfrom = \"gen.features\"\nagg = \"avg\"\nmax = 1\n[[expect]]\nfrom = \"gen.featurs\"\nagg = \"count\"\nmax = 1\n",
    );
    let out = Command::new(env!("CARGO_BIN_EXE_faceflow")).arg("test").arg(&g).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains(
            "g.toml:5:10: error[bad-expect]: `gen.features`: column `subject` of kind `features` is Utf8, not numeric"
        ),
        "{stderr}"
    );
    assert!(stderr.contains("g.toml:10:7: error[bad-expect]: unknown aggregate \"avg\""), "{stderr}");
    assert!(
        stderr.contains(
            "g.toml:13:8: error[unknown-port]: node `gen` (op `table.synthetic`) has no output port `featurs`"
        ),
        "{stderr}"
    );
}

#[test]
fn a_second_test_run_recomputes_nothing_and_an_edit_only_what_it_touches() {
    let dir = tempfile::tempdir().unwrap();
    let g = dir.path().join("engine.toml");
    std::fs::copy("tests/graphs/engine.toml", &g).unwrap();
    let r = common::run(&g, &[], 2);
    assert!(r.ok());
    assert_eq!(common::run(&g, &[], 2).computed(), Vec::<String>::new());
    let mut c = common::run(&g, &["scaled.offset=2.0"], 2).computed();
    c.sort();
    assert_eq!(c, ["all", "scaled[s1]", "scaled[s2]", "scaled[s3]"]);
}
