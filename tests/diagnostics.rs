//! The corpus of bad graphs under tests/bad-graphs/: each file has the exact
//! diagnostics `faceflow check` must print in `<name>.expected`, and exit code 2.

use std::process::Command;

fn faceflow() -> Command {
    Command::new(env!("CARGO_BIN_EXE_faceflow"))
}

/// Runs `faceflow check` on one corpus file and compares with its expectation.
fn check(name: &str, kind: &str) {
    let path = format!("tests/bad-graphs/{name}.toml");
    let out = faceflow().args(["check", &path]).output().expect("faceflow runs");
    let text = String::from_utf8_lossy(&out.stderr).to_string() + &String::from_utf8_lossy(&out.stdout);
    let expected = std::fs::read_to_string(format!("tests/bad-graphs/{name}.expected")).expect("expectation exists");
    assert_eq!(text.trim_end(), expected.trim_end(), "diagnostics of {path}");
    assert_eq!(out.status.code(), Some(2), "exit code of `faceflow check {path}`");
    assert!(text.contains(&format!("error[{kind}]")), "{path} reports a {kind} diagnostic");
    for line in text.lines().filter(|l| l.contains("error[")) {
        // file:line:col: error[...]
        let loc = line.split(": error[").next().unwrap();
        let parts: Vec<&str> = loc.rsplitn(3, ':').collect();
        assert!(
            parts.len() == 3 && parts[0].parse::<usize>().is_ok() && parts[1].parse::<usize>().is_ok(),
            "location in `{line}`"
        );
    }
}

#[test]
fn toml_syntax() {
    check("syntax", "syntax");
}

#[test]
fn unknown_keys() {
    check("unknown_key", "unknown-key");
}

#[test]
fn missing_op() {
    check("missing_op", "missing-op");
}

#[test]
fn unknown_op_with_nearest_names() {
    check("unknown_op", "unknown-op");
    check("many", "unknown-op");
}

#[test]
fn unknown_parameter() {
    check("unknown_param", "unknown-param");
}

#[test]
fn ill_typed_parameter() {
    check("bad_param_type", "bad-param");
}

#[test]
fn parameter_out_of_range() {
    check("bad_param_range", "bad-param");
}

#[test]
fn missing_port() {
    check("missing_port", "missing-port");
}

#[test]
fn unknown_ports_and_nodes() {
    check("unknown_port", "unknown-port");
}

#[test]
fn port_kind_mismatch() {
    check("kind_mismatch", "kind-mismatch");
}

#[test]
fn cycle_is_printed() {
    check("cycle", "cycle");
}

#[test]
fn duplicate_ids_across_includes() {
    check("duplicate_id", "duplicate-id");
}

#[test]
fn missing_input_files() {
    check("missing_file", "missing-file");
}

#[test]
fn malformed_exports() {
    check("bad_export", "bad-export");
}

#[test]
fn a_finisher_wired_like_an_ordinary_node() {
    check("finisher", "finisher");
}

#[test]
fn bad_resource_requests_and_executor() {
    check("bad_resources", "bad-param");
}

#[test]
fn every_problem_is_reported_at_once() {
    let out = faceflow().args(["check", "tests/bad-graphs/many.toml"]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert_eq!(text.matches("error[").count(), 3);
    assert!(text.contains("3 problems found"));
}

#[test]
fn bad_overrides() {
    let cases = [
        ("gen.frames", "expected NODE.PARAM=VALUE"),
        ("gen.frames=ten", "VALUE must be TOML"),
        ("gne.frames=3", "there is no node `gne`; did you mean `gen`?"),
        ("gen.frames=-1", "out of range"),
        ("gen.colour=1", "has no parameter `colour`"),
        ("gen.resources=4", "`resources` must be a table"),
        ("gen.resources.cpus=0", "expected an integer in [1, 4096]"),
        ("gen.resources.gpus=1", "unknown key `resources.gpus`"),
    ];
    for (set, want) in cases {
        let out = faceflow().args(["check", "tests/bad-graphs/ok.toml", "--set", set]).output().unwrap();
        let text = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "--set {set}");
        assert!(text.contains(want), "--set {set}: `{text}` lacks `{want}`");
    }
}

#[test]
fn a_good_graph_checks_with_exit_zero_and_overrides_apply() {
    let out = faceflow().args(["check", "tests/bad-graphs/ok.toml"]).output().unwrap();
    assert_eq!(out.status.code(), Some(0));
    let out = faceflow().args(["check", "tests/bad-graphs/ok.toml", "--set", "scaled.factor=0.5"]).output().unwrap();
    assert_eq!(out.status.code(), Some(0));
    for set in ["scaled.resources.memory=\"8G\"", "scaled.resources={ cpus = 2, time = \"1:00:00\" }"] {
        let out = faceflow().args(["check", "tests/bad-graphs/ok.toml", "--set", set]).output().unwrap();
        assert_eq!(out.status.code(), Some(0), "--set {set}: {}", String::from_utf8_lossy(&out.stderr));
    }
}

#[test]
fn include_cycles_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("a.toml"), "[graph]\ninclude = [\"b.toml\"]\n").unwrap();
    std::fs::write(dir.path().join("b.toml"), "[graph]\ninclude = [\"a.toml\"]\n").unwrap();
    let out = faceflow().arg("check").arg(dir.path().join("a.toml")).output().unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2));
    assert!(text.contains("error[cycle]: include cycle"), "{text}");
}

#[test]
fn usage_errors_exit_two() {
    let out = faceflow().args(["frobnicate"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let out = faceflow().args(["ops", "fringe.decod"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
}
