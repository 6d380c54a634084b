//! docs/ops.md and the generated part of docs/data-model.md are produced from the
//! op and kind declarations; these tests fail when they are stale. Regenerate with
//! `cargo run -- ops --markdown > docs/ops.md` and `cargo run -- ops --kinds`.

use faceflow_engine::catalogue;

#[test]
fn op_catalogue_is_current() {
    let reg = faceflow_nodes::registry();
    let want = catalogue::ops_markdown(&reg);
    let have = std::fs::read_to_string("docs/ops.md").unwrap_or_default();
    assert!(have == want, "docs/ops.md is stale: run `cargo run --release -- ops --markdown > docs/ops.md`");
}

#[test]
fn data_model_lists_every_kind() {
    let reg = faceflow_nodes::registry();
    let want = catalogue::kinds_markdown(&reg);
    let have = std::fs::read_to_string("docs/data-model.md").unwrap_or_default();
    let start = "<!-- kinds:begin -->\n";
    let end = "<!-- kinds:end -->";
    let a = have.find(start).expect("docs/data-model.md has a kinds:begin marker") + start.len();
    let b = have.find(end).expect("docs/data-model.md has a kinds:end marker");
    assert!(
        have[a..b] == want,
        "the generated part of docs/data-model.md is stale: replace it with `cargo run --release -- ops --kinds`"
    );
}
