//! The cache: each test asserts exactly which nodes executed, from the engine's event log.

mod common;

use std::process::Command;

use common::*;

fn computed(r: &faceflow_engine::RunReport) -> Vec<String> {
    assert!(r.ok(), "run failed: {:?}", r.failures);
    let mut c = r.computed();
    c.sort();
    c
}

#[test]
fn a_second_run_computes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(&dir.path().join("g.toml"), DIAMOND);
    let first = run(&g, &[], 2);
    assert_eq!(computed(&first), ["a[s1]", "a[s2]", "b[s1]", "b[s2]", "both", "c[s1]", "c[s2]", "gen"]);
    let second = run(&g, &[], 2);
    assert_eq!(computed(&second), Vec::<String>::new());
    assert_eq!(second.events.len(), first.events.len(), "every node reported as cached");
}

#[test]
fn changing_one_parameter_reruns_that_node_and_its_descendants_only() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(&dir.path().join("g.toml"), DIAMOND);
    run(&g, &[], 2);
    let r = run(&g, &["a.factor=3.0"], 2);
    assert_eq!(computed(&r), ["a[s1]", "a[s2]", "b[s1]", "b[s2]", "both"]);
    // The reason is given.
    let a = r.events.iter().find(|e| e.node == "a").unwrap();
    assert_eq!(a.reason.as_deref(), Some("parameter changed"));
    let b = r.events.iter().find(|e| e.node == "b" && e.reason.is_some()).unwrap();
    assert_eq!(b.reason.as_deref(), Some("input changed"));
    // Setting a parameter to its default value is no change at all.
    let r = run(&g, &["a.factor=3.0", "c.offset=0.0"], 2);
    assert_eq!(computed(&r), Vec::<String>::new());
    // An integer written for a float parameter is the same value.
    let r = run(&g, &["a.factor=3"], 2);
    assert_eq!(computed(&r), Vec::<String>::new());
}

#[test]
fn editing_a_file_that_no_node_reads_reruns_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Make a parquet input with one graph, read it with another.
    let maker = write(
        &d.join("make.toml"),
        "[nodes.gen]\nop = \"table.synthetic\"\nsubjects = [\"s1\", \"s2\"]\n[[export]]\nfrom = \"gen.features\"\npath = \"data/in.parquet\"\n",
    );
    assert!(run(&maker, &[], 1).ok());
    write(&d.join("data/unrelated.txt"), "hello");
    let g = write(
        &d.join("g.toml"),
        "[nodes.load]\nop = \"load.table\"\npath = \"data/in.parquet\"\nkind = \"features\"\n[nodes.s]\nop = \"table.scale\"\nin = { features = \"load.table\" }\nfactor = 2.0\n",
    );
    assert_eq!(computed(&run(&g, &[], 2)), ["load", "s[s1]", "s[s2]"]);
    write(&d.join("data/unrelated.txt"), "changed");
    write(&d.join("g-notes.md"), "notes");
    assert_eq!(computed(&run(&g, &[], 2)), Vec::<String>::new());
    // Rewriting the input with the same content (new mtime) is no change either.
    assert!(run(&maker, &[], 1).ok());
    assert_eq!(computed(&run(&g, &[], 2)), Vec::<String>::new());
}

#[test]
fn adding_a_subject_recomputes_that_subject_and_the_cross_subject_stages() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let make = |subjects: &str| {
        let m = write(
            &d.join("make.toml"),
            &format!(
                "[nodes.gen]\nop = \"table.synthetic\"\nsubjects = {subjects}\n[[export]]\nfrom = \"gen.features\"\npath = \"data/in.parquet\"\n"
            ),
        );
        assert!(run(&m, &[], 1).ok());
    };
    make("[\"s1\", \"s2\"]");
    let g = write(
        &d.join("g.toml"),
        "[nodes.load]\nop = \"load.table\"\npath = \"data/in.parquet\"\nkind = \"features\"\n\
         [nodes.per]\nop = \"table.scale\"\nin = { features = \"load.table\" }\nfactor = 2.0\n\
         [nodes.per2]\nop = \"table.scale\"\nin = { features = \"per.features\" }\noffset = 1.0\n\
         [nodes.all]\nop = \"table.concat\"\nin = { a = \"per2.features\", b = \"load.table\" }\n",
    );
    assert_eq!(computed(&run(&g, &[], 2)), ["all", "load", "per2[s1]", "per2[s2]", "per[s1]", "per[s2]"]);
    make("[\"s1\", \"s2\", \"s3\"]");
    assert_eq!(computed(&run(&g, &[], 2)), ["all", "load", "per2[s3]", "per[s3]"]);
}

/// The table files of every cache entry.
fn arrow_files(cache: &std::path::Path) -> Vec<std::path::PathBuf> {
    entry_files(cache).into_iter().filter(|p| p.extension().is_some_and(|e| e == "arrow")).collect()
}

/// Damages a file without changing its size.
fn flip_middle_byte(path: &std::path::Path) {
    let mut bytes = std::fs::read(path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(path, &bytes).unwrap();
}

#[test]
fn a_corrupt_or_truncated_entry_is_reported_and_recomputed() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(&dir.path().join("g.toml"), DIAMOND);
    let first = run(&g, &[], 2);
    let reference = file_hash(&dir.path().join("out/both.arrow"));
    let cache = dir.path().join(".faceflow/cache");
    let arrows = arrow_files(&cache);
    assert_eq!(arrows.len(), first.events.len());
    // Flip one byte in one entry, truncate another.
    flip_middle_byte(&arrows[0]);
    let cut = &arrows[1];
    let bytes = std::fs::read(cut).unwrap();
    std::fs::write(cut, &bytes[..bytes.len() / 3]).unwrap();
    let r = run(&g, &[], 2);
    assert!(r.ok());
    assert_eq!(r.corrupt.len(), 2, "both bad entries reported: {:?}", r.corrupt);
    assert!(r.corrupt.iter().all(|(_, why)| why.contains("checksum")));
    // Exactly the two damaged entries were recomputed (the rest is reused), and their
    // dependents' keys did not change, so nothing else ran.
    assert_eq!(r.computed().len(), 2, "{:?}", r.computed());
    assert_eq!(file_hash(&dir.path().join("out/both.arrow")), reference);
    assert_eq!(computed(&run(&g, &[], 2)), Vec::<String>::new());
}

#[test]
fn damage_that_keeps_size_and_time_is_caught_when_the_table_is_loaded() {
    // The verified note lets a lookup skip re-hashing files whose size and mtime are
    // unchanged; a byte flipped under the file system (size and mtime kept) is then
    // found by the checksum of the load, which drops the entry, so a later run
    // recomputes it.
    let dir = tempfile::tempdir().unwrap();
    let g = write(&dir.path().join("g.toml"), DIAMOND);
    run(&g, &[], 2);
    let out = dir.path().join("out/both.arrow");
    let reference = file_hash(&out);
    let cache = dir.path().join(".faceflow/cache");
    std::thread::sleep(std::time::Duration::from_millis(20));
    // A rerun notes every entry as verified (written files are older than the note).
    assert!(run(&g, &[], 2).ok());
    let arrows = arrow_files(&cache);
    for f in &arrows {
        let t = std::fs::metadata(f).unwrap().modified().unwrap();
        flip_middle_byte(f);
        std::fs::File::options().write(true).open(f).unwrap().set_modified(t).unwrap();
    }
    // Nothing reads a table: the damage is not seen, nothing is recomputed.
    let r = run(&g, &[], 2);
    assert!(r.ok() && r.corrupt.is_empty() && r.computed().is_empty(), "{:?} {:?}", r.corrupt, r.computed());
    // The export needs its table again: the load finds the damage, the run fails
    // naming the corrupt entry and drops it. Each rerun gets one entry further (here
    // every entry is damaged, and a failure stops the node's dependents), until
    // everything is recomputed and the export is as before; no damaged byte is ever
    // exported.
    std::fs::remove_file(&out).unwrap();
    let mut runs = 0;
    loop {
        let r = run(&g, &[], 2);
        runs += 1;
        if r.ok() {
            break;
        }
        assert!(!out.exists(), "a corrupt table must not be exported");
        assert!(r.failures.iter().all(|(_, m)| m.contains("corrupt")), "{:?}", r.failures);
        assert!(runs <= arrows.len() + 1, "no recovery after {runs} runs: {:?}", r.failures);
    }
    assert!(runs >= 2);
    assert_eq!(file_hash(&out), reference);
}

#[test]
fn a_half_written_entry_is_never_used() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(&dir.path().join("g.toml"), DIAMOND);
    run(&g, &[], 2);
    let cache = dir.path().join(".faceflow/cache");
    // An entry folder without its manifest (as if the writer died before the rename
    // would have been possible) and a stray temporary folder.
    let manifests: Vec<_> =
        entry_files(&cache).into_iter().filter(|p| p.file_name().is_some_and(|n| n == "manifest.json")).collect();
    std::fs::remove_file(&manifests[0]).unwrap();
    std::fs::create_dir_all(cache.join("tmp/entry-999-1-1")).unwrap();
    std::fs::write(cache.join("tmp/entry-999-1-1/00-features.arrow"), b"partial").unwrap();
    let r = run(&g, &[], 2);
    assert!(r.ok());
    assert_eq!(r.computed().len(), 1);
}

#[test]
fn a_run_killed_in_the_middle_leaves_nothing_a_later_run_would_use() {
    let dir = tempfile::tempdir().unwrap();
    // A node big enough to be caught in the middle of its computation and its write.
    let g = write(
        &dir.path().join("g.toml"),
        "[nodes.big]\nop = \"table.synthetic\"\nsubjects = [\"s1\", \"s2\"]\nframes = 200000\ndims = 8\n\
         [nodes.s]\nop = \"table.scale\"\nin = { features = \"big.features\" }\n[[export]]\nfrom = \"s.features\"\npath = \"out/s.arrow\"\n",
    );
    let clean = tempfile::tempdir().unwrap();
    let reference = run_in(&g, &[], 2, clean.path());
    assert!(reference.ok());
    let reference_hash = file_hash(&dir.path().join("out/s.arrow"));
    std::fs::remove_file(dir.path().join("out/s.arrow")).unwrap();
    let mut kills = 0;
    for delay_ms in [5u64, 20, 40, 80, 120, 200, 300, 450] {
        let mut child = Command::new(env!("CARGO_BIN_EXE_faceflow"))
            .args(["run", g.to_str().unwrap()])
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        if child.try_wait().unwrap().is_none() {
            kills += 1;
        }
        let _ = child.kill();
        let _ = child.wait();
        // Every entry in place verifies: nothing partial is ever used.
        let cache = faceflow_engine::Cache::open(&dir.path().join(".faceflow/cache")).unwrap();
        for (key, _) in cache.list() {
            assert!(
                matches!(cache.lookup(&key), faceflow_engine::cache::Lookup::Hit(_)),
                "entry {key} after a kill at {delay_ms} ms"
            );
        }
        std::fs::remove_dir_all(dir.path().join(".faceflow/cache/entries")).ok();
    }
    assert!(kills >= 3, "only {kills} runs were still going when killed");
    // And a run after a kill finishes with the same bytes.
    let mut child = Command::new(env!("CARGO_BIN_EXE_faceflow"))
        .args(["run", g.to_str().unwrap()])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(100));
    let _ = child.kill();
    let _ = child.wait();
    let r = run(&g, &[], 2);
    assert!(r.ok());
    assert_eq!(file_hash(&dir.path().join("out/s.arrow")), reference_hash);
}

#[test]
fn two_processes_on_one_cache_both_finish_with_the_same_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let g1 = write(&dir.path().join("one/g.toml"), &DIAMOND.replace("frames = 8", "frames = 20000"));
    let g2 = write(&dir.path().join("two/g.toml"), &DIAMOND.replace("frames = 8", "frames = 20000"));
    let cache = dir.path().join("shared-cache");
    let spawn = |g: &std::path::Path| {
        Command::new(env!("CARGO_BIN_EXE_faceflow"))
            .args(["run", g.to_str().unwrap(), "--cache", cache.to_str().unwrap(), "-j", "1"])
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let a = spawn(&g1);
    let b = spawn(&g2);
    let a = a.wait_with_output().unwrap();
    let b = b.wait_with_output().unwrap();
    assert!(a.status.success(), "{}", String::from_utf8_lossy(&a.stderr));
    assert!(b.status.success(), "{}", String::from_utf8_lossy(&b.stderr));
    assert_eq!(file_hash(&dir.path().join("one/out/both.arrow")), file_hash(&dir.path().join("two/out/both.arrow")));
    // Each key was computed once in all: the lock makes the second process wait and reuse.
    let text = String::from_utf8_lossy(&a.stderr).to_string() + &String::from_utf8_lossy(&b.stderr);
    let computed = text.lines().filter(|l| l.contains(": computed in")).count();
    assert_eq!(computed, 8, "{text}");
}

#[test]
fn outputs_are_bit_identical_with_one_thread_and_with_two() {
    let one = tempfile::tempdir().unwrap();
    let two = tempfile::tempdir().unwrap();
    let g1 = write(&one.path().join("g.toml"), DIAMOND);
    let g2 = write(&two.path().join("g.toml"), DIAMOND);
    assert!(run(&g1, &[], 1).ok());
    assert!(run(&g2, &[], 2).ok());
    for f in ["out/both.arrow", "out/both.parquet"] {
        assert_eq!(file_hash(&one.path().join(f)), file_hash(&two.path().join(f)), "{f}");
    }
    // And cache entries have the same keys.
    let keys = |d: &std::path::Path| -> Vec<String> {
        faceflow_engine::Cache::open(&d.join(".faceflow/cache")).unwrap().list().into_iter().map(|e| e.0).collect()
    };
    assert_eq!(keys(one.path()), keys(two.path()));
}

#[test]
fn parquet_exports_read_back_as_plain_columns() {
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let dir = tempfile::tempdir().unwrap();
    let g = write(&dir.path().join("g.toml"), DIAMOND);
    let r = run(&g, &[], 2);
    let table = r.outputs.get("both", "table").unwrap();
    let f = std::fs::File::open(dir.path().join("out/both.parquet")).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(f).unwrap().build().unwrap();
    let batches: Vec<_> = reader.collect::<Result<_, _>>().unwrap();
    let back = arrow_select_concat(&batches);
    assert_eq!(back.schema().fields(), table.schema().fields());
    assert_eq!(&back, table.as_ref());
}

#[test]
fn an_including_file_redirects_an_included_export_of_the_same_port() {
    // DIAMOND exports both.table twice (one file may export a port to several formats);
    // a variant that includes it and exports both.table itself replaces both, and keeps
    // the included files' other exports.
    let dir = tempfile::tempdir().unwrap();
    let base = DIAMOND.to_string() + "\n[[export]]\nfrom = \"c.features\"\npath = \"out/c.arrow\"\n";
    write(&dir.path().join("base.toml"), &base);
    std::fs::create_dir_all(dir.path().join("small")).unwrap();
    let v = write(
        &dir.path().join("small/variant.toml"),
        "[graph]\nname = \"variant\"\ninclude = [\"../base.toml\"]\n\n[[export]]\nfrom = \"both.table\"\npath = \"../out/both-small.arrow\"\n",
    );
    let r = run(&v, &[], 2);
    assert!(r.ok(), "{:?}", r.failures);
    let out = dir.path().join("out");
    let mut files: Vec<String> =
        std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    files.sort();
    assert_eq!(files, ["both-small.arrow", "c.arrow"]);
}

fn arrow_select_concat(b: &[arrow_array::RecordBatch]) -> arrow_array::RecordBatch {
    faceflow_engine::table::concat(&b[0].schema(), b).unwrap()
}

#[test]
fn every_run_writes_a_record() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(&dir.path().join("g.toml"), DIAMOND);
    let r = run(&g, &[], 2);
    let path = r.record_path.clone().expect("record written");
    assert!(path.starts_with(dir.path().join(".faceflow/runs")));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(v["graph"], "diamond");
    assert_eq!(v["faceflow_version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(v["graph_hash"].as_str().unwrap().len(), 64);
    let nodes = v["nodes"].as_array().unwrap();
    assert_eq!(nodes.len(), 5);
    for n in nodes {
        assert_eq!(n["outcome"], "computed");
        assert!(n["key"].as_str().unwrap().len() == 64);
        assert!(n["rows"].as_u64().unwrap() > 0);
        assert!(n["bytes"].as_u64().unwrap() > 0);
        assert!(n["wall_ms"].is_u64());
    }
    let r2 = run(&g, &[], 2);
    let v2: serde_json::Value = serde_json::from_slice(&std::fs::read(r2.record_path.unwrap()).unwrap()).unwrap();
    assert!(v2["nodes"].as_array().unwrap().iter().all(|n| n["outcome"] == "cached"));
}

#[test]
fn a_failing_node_exits_one_and_caches_nothing_of_it() {
    let dir = tempfile::tempdir().unwrap();
    write(&dir.path().join("data/bad.csv"), "subject,frame,x\ns1,0,1.0\ns1,1,NaN\n");
    let g = write(
        &dir.path().join("g.toml"),
        "[nodes.load]\nop = \"load.table\"\npath = \"data/bad.csv\"\n[nodes.gen]\nop = \"table.synthetic\"\n",
    );
    let out = Command::new(env!("CARGO_BIN_EXE_faceflow")).args(["run", g.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(text.contains("bad.csv: column `x` holds a NaN or infinite value at row 1"), "{text}");
    // The independent node still finished and was cached.
    let r = run(&g, &[], 1);
    assert_eq!(r.computed(), Vec::<String>::new());
    assert_eq!(r.failures.len(), 1);
}
