//! Resource limits: inputs too large for memory are refused before they are read (with
//! a message naming the file and the limit), and a full disk during a cache write fails
//! the run with a clear error and leaves the cache consistent (injected write errors,
//! and a real small tmpfs where this process may mount one).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use common::*;
use faceflow_engine::record::RunRecord;
use faceflow_engine::{Cache, LoadOptions, Quiet, RunOptions};

fn faceflow() -> Command {
    Command::new(env!("CARGO_BIN_EXE_faceflow"))
}

fn assert_consistent(cache: &Path, when: &str) {
    let c = Cache::open(cache).unwrap();
    for (key, m) in c.list() {
        assert!(m.is_some(), "{when}: entry {key} without a manifest");
        assert!(matches!(c.lookup(&key), faceflow_engine::cache::Lookup::Hit(_)), "{when}: entry {key} corrupt");
    }
    let left: Vec<_> = std::fs::read_dir(cache.join("tmp")).unwrap().flatten().map(|e| e.path()).collect();
    assert!(left.is_empty(), "{when}: a failed write left {left:?}");
    let out = faceflow().args(["cache", "verify"]).arg(cache).output().unwrap();
    assert!(out.status.success(), "{when}: {}", String::from_utf8_lossy(&out.stdout));
}

// ---------------------------------------------------------------------------------
// Memory.

#[test]
fn a_table_larger_than_the_memory_limit_is_refused_before_it_is_read() {
    let dir = tempfile::tempdir().unwrap();
    for f in ["mesh.parquet", "mesh.arrow", "mesh.csv"] {
        std::fs::copy(Path::new("tests/fuzz-corpus/table").join(f), dir.path().join(f)).unwrap();
        let g = write(
            &dir.path().join("g.toml"),
            &format!("[nodes.load]\nop = \"load.table\"\npath = \"{f}\"\nkind = \"mesh\"\n"),
        );
        let out = faceflow().arg("run").arg(&g).env("FACEFLOW_MAX_INPUT_BYTES", "100").output().unwrap();
        let text = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{text}");
        assert!(
            text.contains(&format!("{f}: the table needs about"))
                && text.contains("more than the limit of 100 B (set FACEFLOW_MAX_INPUT_BYTES to raise it"),
            "{text}"
        );
        // Within the limit it loads.
        let out = faceflow().arg("run").arg(&g).env("FACEFLOW_MAX_INPUT_BYTES", "1M").output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
}

#[test]
fn a_capture_larger_than_the_memory_limit_is_refused_from_its_png_headers() {
    let dir = tempfile::tempdir().unwrap();
    let data = std::fs::canonicalize("datasets/sample-capture").unwrap();
    let g = write(
        &dir.path().join("g.toml"),
        &format!("[nodes.scan]\nop = \"load.capture\"\npath = \"{}\"\n", data.display()),
    );
    // 2 subjects x 9 images of 512 x 512 at 4 bytes a pixel, and 6 textures at 6: 27 MiB.
    let out = faceflow().arg("run").arg(&g).env("FACEFLOW_MAX_INPUT_BYTES", "8M").output().unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(
        text.contains(&format!(
            "{}: the capture needs about 27.0 MiB of memory to load, more than the limit of 8.0 MiB",
            data.display()
        )),
        "{text}"
    );
}

/// A PNG header with its size replaced (and the CRC fixed).
fn png_resized(seed: &[u8], w: u32, h: u32) -> Vec<u8> {
    let mut b = seed.to_vec();
    b[16..20].copy_from_slice(&w.to_be_bytes());
    b[20..24].copy_from_slice(&h.to_be_bytes());
    let mut c = 0xffff_ffffu32;
    for &x in &b[12..29] {
        c ^= u32::from(x);
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    b[29..33].copy_from_slice(&(!c).to_be_bytes());
    b
}

#[test]
fn pngs_whose_headers_claim_huge_images_are_refused_without_decoding() {
    let dir = tempfile::tempdir().unwrap();
    let cap = dir.path().join("cap");
    std::fs::create_dir_all(cap.join("s1")).unwrap();
    let calib = std::fs::read_to_string("tests/fuzz-corpus/calibration/small.toml").unwrap();
    let seed = std::fs::read("tests/fuzz-corpus/png/grey16.png").unwrap();
    // (a) the camera is 8 x 6 and one image claims 9000 x 9000: a size mismatch from
    // the header alone (nothing is decoded).
    std::fs::write(cap.join("calibration.toml"), &calib).unwrap();
    for i in 0..3 {
        let b = if i == 2 { png_resized(&seed, 9000, 9000) } else { seed.clone() };
        std::fs::write(cap.join(format!("s1/img_{i:05}.png")), b).unwrap();
    }
    let e = faceflow_nodes::capture::kernel::load_capture(&cap, None).unwrap_err().to_string();
    assert!(e.contains("img_00002.png: image is 9000x9000, the camera is 8x6"), "{e}");
    // (b) a calibration that claims a 65535 x 65535 camera and images that match it:
    // 3 x 16 GiB, refused by the memory limit (or, on a machine with more than 100 GiB,
    // by the decoder's own allocation limit): an error either way, never an abort.
    std::fs::write(
        cap.join("calibration.toml"),
        calib.replace("width = 8\n", "width = 65535\n").replacen("height = 6\n", "height = 65535\n", 1),
    )
    .unwrap();
    for i in 0..3 {
        std::fs::write(cap.join(format!("s1/img_{i:05}.png")), png_resized(&seed, 65535, 65535)).unwrap();
    }
    let e = faceflow_nodes::capture::kernel::load_capture(&cap, None).unwrap_err().to_string();
    assert!(e.contains(&cap.display().to_string()), "{e}");
    assert!(e.contains("needs about 48.0 GiB") || e.contains("cannot read image"), "{e}");
}

// ---------------------------------------------------------------------------------
// Full disks.

#[test]
fn a_write_error_fails_the_node_clearly_and_leaves_the_cache_consistent() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(&dir.path().join("g.toml"), DIAMOND);
    let reference = run_in(&g, &[], 2, &dir.path().join("reference"));
    assert!(reference.ok());
    let want = file_hash(&dir.path().join("out/both.arrow"));
    std::fs::remove_dir_all(dir.path().join("out")).unwrap();
    let reg = faceflow_nodes::registry();
    let graph = faceflow_engine::load(&g, &reg, &LoadOptions::default()).unwrap();
    let state = dir.path().join(".faceflow");
    // The disk fills up at the 7th cache file write: later nodes fail to store.
    let count = Arc::new(AtomicUsize::new(0));
    let failing: faceflow_engine::cache::WriteHook = Arc::new(move |_p: &Path| {
        if count.fetch_add(1, Ordering::SeqCst) >= 6 {
            Err(std::io::Error::from_raw_os_error(28))
        } else {
            Ok(())
        }
    });
    let opts = RunOptions {
        threads: 1,
        cache: Cache::open(&state.join("cache")).unwrap().with_write_hook(failing),
        runs_dir: Some(state.join("runs")),
        previous: None,
        progress: &Quiet,
        exports: true,
        executor: Default::default(),
    };
    let r = faceflow_engine::run(&graph, &reg, &opts);
    assert!(!r.ok());
    for (node, msg) in &r.failures {
        assert!(
            msg.contains(&format!("node `{node}"))
                && msg.contains("cannot store result: cache: ")
                && msg.contains("No space left on device"),
            "{node}: {msg}"
        );
    }
    assert!(!r.computed().is_empty(), "the first entries were stored");
    assert_consistent(&state.join("cache"), "after a full disk");
    assert!(!dir.path().join("out/both.arrow").exists(), "no export of a failed node");
    // With space again, the rerun computes what is missing, and the outputs are those
    // of an uninterrupted run.
    let again = run(&g, &[], 2);
    assert!(again.ok(), "{:?}", again.failures);
    assert_eq!(file_hash(&dir.path().join("out/both.arrow")), want);
    assert_consistent(&state.join("cache"), "after the rerun");
    let record = RunRecord::latest(&state.join("runs"), "diamond").unwrap();
    assert!(record.nodes.iter().all(|n| n.error.is_none()));
}

#[test]
fn faceflow_run_on_a_full_disk_exits_one_naming_the_cache_file() {
    let dir = tempfile::tempdir().unwrap();
    let g = write(&dir.path().join("g.toml"), DIAMOND);
    let cache = dir.path().join(".faceflow/cache");
    for at in [1, 3, 5, 8] {
        let out = faceflow().arg("run").arg(&g).env("FACEFLOW_FAULT_WRITE", format!("enospc@{at}")).output().unwrap();
        let text = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{text}");
        assert!(text.contains("cannot store result: cache: "), "{text}");
        assert!(text.contains(&cache.join("tmp").display().to_string()), "{text}");
        assert!(text.contains("No space left on device (os error 28)"), "{text}");
        assert_consistent(&cache, &format!("full disk from write {at}"));
    }
    let out = faceflow().arg("run").arg(&g).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let bad = faceflow().arg("run").arg(&g).env("FACEFLOW_FAULT_WRITE", "sometimes").output().unwrap();
    assert!(String::from_utf8_lossy(&bad.stderr).contains("expected kill@N or enospc@N"));
}

/// A small tmpfs, unmounted on drop.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(at: &Path, size: &str) -> Option<Tmpfs> {
        std::fs::create_dir_all(at).ok()?;
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(at)
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| Tmpfs(at.to_path_buf()))
    }
    fn resize(&self, size: &str) {
        let st =
            Command::new("mount").args(["-o", &format!("remount,size={size}"), "tmpfs"]).arg(&self.0).status().unwrap();
        assert!(st.success());
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_real_full_disk_fails_the_run_and_the_cache_stays_consistent() {
    let dir = tempfile::tempdir().unwrap();
    let Some(fs) = Tmpfs::mount(&dir.path().join("small"), "1500k") else {
        eprintln!("skipped: cannot mount a tmpfs here (needs root)");
        return;
    };
    // Each entry holds about 0.5 MiB; the disk takes two or three.
    let g = write(&dir.path().join("g.toml"), &DIAMOND.replace("frames = 8", "frames = 8000"));
    let cache = fs.0.join("cache");
    let out = faceflow().arg("run").arg(&g).arg("--cache").arg(&cache).output().unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(text.contains("No space left on device"), "{text}");
    assert!(text.contains("cannot store result: cache: "), "{text}");
    assert_consistent(&cache, "on a full tmpfs");
    // More space: the rerun finishes and its outputs match a run on a roomy disk.
    fs.resize("64m");
    let out = faceflow().arg("run").arg(&g).arg("--cache").arg(&cache).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got = file_hash(&dir.path().join("out/both.arrow"));
    let other = tempfile::tempdir().unwrap();
    let g2 = write(&other.path().join("g.toml"), &DIAMOND.replace("frames = 8", "frames = 8000"));
    assert!(faceflow().arg("run").arg(&g2).status().unwrap().success());
    assert_eq!(got, file_hash(&other.path().join("out/both.arrow")));
    assert_consistent(&cache, "after the rerun");
}
