//! `exec` process plugins: success, each kind of failure, caching, and the Python
//! example under graphs/examples/ (needs python3 with pyarrow; .ci/run installs it).

mod common;

use common::*;

fn plugin_graph(node: &str) -> String {
    format!(
        "[graph]\nname = \"plug\"\n[nodes.gen]\nop = \"table.synthetic\"\nsubjects = [\"s1\", \"s2\"]\nframes = 6\n{node}\n"
    )
}

fn failure(r: &faceflow_engine::RunReport) -> String {
    assert_eq!(r.failures.len(), 1, "{:?}", r.failures);
    r.failures[0].1.clone()
}

#[test]
fn an_identity_plugin_round_trips_the_table_and_is_cached() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(
        &dir.path().join("g.toml"),
        &plugin_graph(
            "[nodes.p]\nop = \"exec\"\ncommand = [\"cat\"]\ninputs = { features = \"features\" }\noutputs = { features = \"features\" }\nin = { features = \"gen.features\" }\n",
        ),
    );
    let r = run(&g, &[], 2);
    assert!(r.ok(), "{:?}", r.failures);
    assert_eq!(r.outputs.get("p", "features").unwrap(), r.outputs.get("gen", "features").unwrap());
    assert_eq!(run(&g, &[], 2).computed(), Vec::<String>::new());
}

#[test]
fn several_inputs_and_outputs_go_through_files() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(
        &dir.path().join("g.toml"),
        &plugin_graph(
            "[nodes.p]\nop = \"exec\"\ncommand = [\"sh\", \"-c\", \"cp $FACEFLOW_IN_A $FACEFLOW_OUT_X && cp $FACEFLOW_IN_B $FACEFLOW_OUT_Y\"]\n\
             inputs = { a = \"features\", b = \"features\" }\noutputs = { x = \"features\", y = \"table\" }\nin = { a = \"gen.features\", b = \"gen.features\" }\n",
        ),
    );
    let r = run(&g, &[], 2);
    assert!(r.ok(), "{:?}", r.failures);
    assert_eq!(r.outputs.get("p", "y").unwrap(), r.outputs.get("gen", "features").unwrap());
}

#[test]
fn a_non_zero_exit_fails_the_node_with_its_stderr_and_caches_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(
        &dir.path().join("g.toml"),
        &plugin_graph(
            "[nodes.p]\nop = \"exec\"\ncommand = [\"sh\", \"-c\", \"echo 'smooth.py: radius must be >= 0' >&2; exit 3\"]\ninputs = { features = \"features\" }\noutputs = { features = \"features\" }\nin = { features = \"gen.features\" }\n",
        ),
    );
    let r = run(&g, &[], 2);
    let msg = failure(&r);
    assert!(msg.contains("node `p` (op `exec`) failed"), "{msg}");
    assert!(msg.contains("exited with exit status: 3"), "{msg}");
    assert!(msg.contains("smooth.py: radius must be >= 0"), "{msg}");
    let cache = faceflow_engine::Cache::open(&dir.path().join(".faceflow/cache")).unwrap();
    assert!(cache.list().iter().all(|(_, m)| m.as_ref().unwrap().op != "exec"));
}

#[test]
fn output_not_matching_its_kind_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    // The plugin returns its features input but declares it as `points`.
    let g = write(
        &dir.path().join("g.toml"),
        &plugin_graph(
            "[nodes.p]\nop = \"exec\"\ncommand = [\"cat\"]\ninputs = { features = \"features\" }\noutputs = { pts = \"points\" }\nin = { features = \"gen.features\" }\n",
        ),
    );
    let msg = failure(&run(&g, &[], 2));
    assert!(msg.contains("output `pts` does not match kind `points`: missing column `u`"), "{msg}");
}

#[test]
fn garbage_on_stdout_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(
        &dir.path().join("g.toml"),
        &plugin_graph("[nodes.p]\nop = \"exec\"\ncommand = [\"echo\", \"hello\"]\noutputs = { t = \"table\" }\n"),
    );
    let msg = failure(&run(&g, &[], 2));
    assert!(msg.contains("is not an Arrow IPC stream"), "{msg}");
}

#[test]
fn a_timeout_kills_the_command() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(
        &dir.path().join("g.toml"),
        &plugin_graph(
            "[nodes.p]\nop = \"exec\"\ncommand = [\"sleep\", \"30\"]\noutputs = { t = \"table\" }\ntimeout_s = 0.3\n",
        ),
    );
    let t0 = std::time::Instant::now();
    let msg = failure(&run(&g, &[], 2));
    assert!(msg.contains("timed out after 0.3 s"), "{msg}");
    assert!(t0.elapsed().as_secs() < 20);
}

#[test]
fn a_missing_command_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(
        &dir.path().join("g.toml"),
        &plugin_graph("[nodes.p]\nop = \"exec\"\ncommand = [\"no-such-program-xyz\"]\noutputs = { t = \"table\" }\n"),
    );
    let msg = failure(&run(&g, &[], 2));
    assert!(msg.contains("command not found: `no-such-program-xyz`"), "{msg}");
}

#[test]
fn undeclared_kinds_and_missing_scripts_are_graph_errors() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(
        &dir.path().join("g.toml"),
        &plugin_graph(
            "[nodes.p]\nop = \"exec\"\ncommand = [\"cat\"]\nscript = \"nope.py\"\noutputs = { t = \"pointz\" }\n",
        ),
    );
    let reg = faceflow_nodes::registry();
    let d = faceflow_engine::load(&g, &reg, &Default::default()).err().expect("invalid");
    let text = d.to_string();
    assert!(text.contains("error[missing-file]") && text.contains("nope.py"), "{text}");
    assert!(text.contains("unknown kind `pointz`; did you mean `points`?"), "{text}");
}

#[test]
fn the_script_content_is_part_of_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let script = write(&dir.path().join("id.sh"), "cat\n");
    let g = write(
        &dir.path().join("g.toml"),
        &plugin_graph(
            "[nodes.p]\nop = \"exec\"\ncommand = [\"sh\", \"id.sh\"]\nscript = \"id.sh\"\ninputs = { features = \"features\" }\noutputs = { features = \"features\" }\nin = { features = \"gen.features\" }\n",
        ),
    );
    assert!(run(&g, &[], 2).ok());
    std::fs::write(&script, "# edited\ncat\n").unwrap();
    assert_eq!(run(&g, &[], 2).computed(), ["p"]);
}

#[test]
fn the_python_example_smooths_over_time() {
    let g = std::path::Path::new("graphs/examples/plugin.toml");
    let state = tempfile::tempdir().unwrap();
    let r = run_in(g, &[], 2, state.path());
    assert!(r.ok(), "the plugin example needs python3 with pyarrow (pip install pyarrow): {:?}", r.failures);
    let raw = faceflow_nodes::table::util::features_rows(&r.outputs.get("gen", "features").unwrap()).unwrap();
    let smooth = faceflow_nodes::table::util::features_rows(&r.outputs.get("smooth", "features").unwrap()).unwrap();
    // Frame 10 of s1 is the mean of frames 8..=12 (radius 2).
    let idx = |s: &str, f: u32| raw.iter().position(|r| r.0 == s && r.1 == f).unwrap();
    for k in 0..4 {
        let mean: f64 = (8..=12).map(|f| raw[idx("s1", f)].2[k]).sum::<f64>() / 5.0;
        assert!((smooth[idx("s1", 10)].2[k] - mean).abs() < 1e-12);
    }
    // The first frame averages frames 0..=2 only.
    let mean0: f64 = (0..=2).map(|f| raw[idx("s2", f)].2[0]).sum::<f64>() / 3.0;
    assert!((smooth[idx("s2", 0)].2[0] - mean0).abs() < 1e-12);
}
