//! Fuzz tests (proptest-driven; cargo-fuzz needs a nightly toolchain): the graph-file
//! loader and validator, the capture loader (calibration.toml, PNG headers and data,
//! landmarks.csv) and the table loader (Arrow IPC, Parquet, CSV bytes).
//!
//! Inputs are seeds from `tests/fuzz-corpus/<target>/` mutated (bit flips, byte sets,
//! insertions of format tokens, deletions, duplications, truncations), structured PNG
//! headers with a correct CRC, and plain random bytes. The property of every target:
//! no panic, no abort, and any error names the file it is about.
//!
//! In `cargo test` each target runs a fixed-seed batch (a few seconds). Long mode:
//! `FACEFLOW_FUZZ_SECS=600 cargo test --release --test fuzz -- --nocapture` runs every
//! target for that many seconds with fresh seeds (`FACEFLOW_FUZZ_TARGET=graph` picks
//! one). See docs/reliability.md.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestError, TestRng, TestRunner};

// ---------------------------------------------------------------------------------
// The harness.

/// One edit of a seed.
#[derive(Debug, Clone)]
enum Mutation {
    Flip(usize, u8),
    Set(usize, u8),
    Token(usize, usize),
    Delete(usize, usize),
    Duplicate(usize, usize, usize),
    Truncate(usize),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 0u8..8).prop_map(|(p, b)| Mutation::Flip(p, b)),
        (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Mutation::Set(p, b)),
        (any::<usize>(), any::<usize>()).prop_map(|(p, t)| Mutation::Token(p, t)),
        (any::<usize>(), 1usize..64).prop_map(|(p, n)| Mutation::Delete(p, n)),
        (any::<usize>(), 1usize..64, any::<usize>()).prop_map(|(p, n, q)| Mutation::Duplicate(p, n, q)),
        any::<usize>().prop_map(Mutation::Truncate),
    ]
}

fn apply(seed: &[u8], muts: &[Mutation], tokens: &[&[u8]]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for m in muts {
        let len = b.len();
        match *m {
            Mutation::Flip(p, bit) if len > 0 => b[p % len] ^= 1 << bit,
            Mutation::Set(p, v) if len > 0 => b[p % len] = v,
            Mutation::Token(p, t) => {
                let tok = tokens[t % tokens.len()];
                let at = p % (len + 1);
                b.splice(at..at, tok.iter().copied());
            }
            Mutation::Delete(p, n) if len > 0 => {
                let at = p % len;
                b.drain(at..(at + n).min(len));
            }
            Mutation::Duplicate(p, n, q) if len > 0 => {
                let at = p % len;
                let piece = b[at..(at + n).min(len)].to_vec();
                let to = q % (len + 1);
                b.splice(to..to, piece);
            }
            Mutation::Truncate(p) => b.truncate(p % (len + 1)),
            _ => {}
        }
    }
    b
}

/// A seed of the corpus mutated, or random bytes.
fn input(corpus: Vec<Vec<u8>>, tokens: &'static [&'static [u8]]) -> impl Strategy<Value = Vec<u8>> {
    let n = corpus.len();
    prop_oneof![
        8 => (0..n, prop::collection::vec(mutation(), 1..10))
            .prop_map(move |(i, m)| apply(&corpus[i], &m, tokens)),
        1 => prop::collection::vec(any::<u8>(), 0..600),
    ]
}

fn corpus(target: &str) -> Vec<Vec<u8>> {
    let dir = Path::new("tests/fuzz-corpus").join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files.iter().map(|p| std::fs::read(p).unwrap()).collect()
}

fn corpus_named(target: &str, ext: &str) -> Vec<(String, Vec<u8>)> {
    let dir = Path::new("tests/fuzz-corpus").join(target);
    let mut out: Vec<(String, Vec<u8>)> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == ext))
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap()))
        .collect();
    out.sort();
    out
}

/// Runs one target: a fixed-seed batch of `cases`, or for `FACEFLOW_FUZZ_SECS` seconds
/// with fresh seeds.
fn fuzz<S: Strategy>(name: &str, cases: u32, strategy: S, test: impl Fn(S::Value) -> Result<(), TestCaseError>)
where
    S::Value: std::fmt::Debug,
{
    let long: Option<u64> = std::env::var("FACEFLOW_FUZZ_SECS").ok().and_then(|s| s.parse().ok());
    let only = std::env::var("FACEFLOW_FUZZ_TARGET").ok();
    if long.is_some() && only.as_deref().is_some_and(|t| t != name) {
        return;
    }
    let t0 = Instant::now();
    let deadline = long.map(Duration::from_secs);
    let mut total = 0u64;
    let mut round = 0u64;
    loop {
        let mut seed = [0u8; 32];
        let salt = match deadline {
            None => 0x5eed,
            Some(_) => {
                std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64
                    ^ (std::process::id() as u64) << 32
            }
        };
        seed[..8].copy_from_slice(&salt.to_le_bytes());
        seed[8..16].copy_from_slice(&round.to_le_bytes());
        seed[16..16 + name.len().min(16)].copy_from_slice(&name.as_bytes()[..name.len().min(16)]);
        let config = Config { cases, failure_persistence: None, ..Config::default() };
        let mut runner = TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &seed));
        match runner.run(&strategy, &test) {
            Ok(()) => {}
            Err(TestError::Fail(why, value)) => panic!("fuzz target `{name}` found: {why}\ninput: {value:?}"),
            Err(TestError::Abort(why)) => panic!("fuzz target `{name}` aborted: {why}"),
        }
        total += u64::from(cases);
        round += 1;
        match deadline {
            Some(d) if t0.elapsed() < d => continue,
            _ => break,
        }
    }
    eprintln!("fuzz target `{name}`: {total} cases in {:.1} s, no failure", t0.elapsed().as_secs_f64());
}

fn batch() -> u32 {
    std::env::var("FACEFLOW_FUZZ_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(300)
}

// ---------------------------------------------------------------------------------
// Graph files: load (includes, overrides, validation, lowering) on mutated TOML.

const TOML_TOKENS: &[&[u8]] = &[
    b"[",
    b"]",
    b"[[",
    b"]]",
    b"{",
    b"}",
    b"=",
    b"\"",
    b"'",
    b"'''",
    b"\"\"\"",
    b",",
    b".",
    b"\n",
    b"#",
    b"\\u0000",
    b"nodes.",
    b"[nodes.x]\nop = \"table.scale\"\n",
    b"op = ",
    b"in = { features = \"gen.features\" }",
    b"in = { a = \"a.a\" }",
    b"include = [\"g.toml\"]",
    b"include = [\"..\"]",
    b"[[export]]\nfrom = \"gen.features\"\npath = \"out/x.parquet\"\n",
    b"[[expect]]\nfrom = \"gen.features\"\nagg = \"mean\"\ncolumn = \"values\"\n",
    b"-1",
    b"0",
    b"1e400",
    b"nan",
    b"-inf",
    b"9223372036854775807",
    b"-9223372036854775808",
    b"true",
    b"1979-05-27T07:32:00Z",
    b"\xff\xfe",
    b"\xc3\xa9",
    b"table.synthetic",
    b"load.table",
    b"subjects = []",
    b"subjects = [\"\"]",
    b"frames = 0",
    b"path = \"/\"",
    b"path = \"\"",
];

fn graph_case(dir: &Path, bytes: &[u8]) -> Result<(), TestCaseError> {
    let reg = faceflow_nodes::registry();
    let path = dir.join("g.toml");
    std::fs::write(&path, bytes).unwrap();
    match faceflow_engine::load(&path, &reg, &faceflow_engine::LoadOptions::default()) {
        Ok(g) => {
            // A graph that loads can also be drawn.
            let _ = faceflow_engine::dot::to_dot(&g);
            let _ = faceflow_engine::dot::to_mermaid(&g);
        }
        Err(d) => {
            let text = d.to_string();
            prop_assert!(!d.0.is_empty() || !text.is_empty(), "an empty list of diagnostics");
            prop_assert!(text.contains(".toml"), "diagnostics name no file: {text}");
        }
    }
    Ok(())
}

#[test]
fn fuzz_graph_loader() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("data")).unwrap();
    std::fs::copy("tests/fuzz-corpus/table/mesh.parquet", dir.path().join("data/in.parquet")).unwrap();
    let mut seeds = corpus("graph");
    for e in std::fs::read_dir("tests/bad-graphs").unwrap().flatten() {
        if e.path().extension().is_some_and(|x| x == "toml") {
            seeds.push(std::fs::read(e.path()).unwrap());
        }
    }
    fuzz("graph", batch(), input(seeds, TOML_TOKENS), |b| graph_case(dir.path(), &b));
}

// ---------------------------------------------------------------------------------
// Capture folders: load_capture on a folder with a mutated calibration.toml, camera
// image, texture or landmarks.csv.

const CALIB_TOKENS: &[&[u8]] = &[
    b"[camera]\n",
    b"[projector]\n",
    b"[capture]\n",
    b"[[fringes]]\nperiod = 8.0\nsteps = 3\n",
    b"width = 65535\n",
    b"height = 0\n",
    b"bit_depth = 8\n",
    b"bit_depth = 17\n",
    b"steps = 64\n",
    b"marker = [1.0, 2.0]\n",
    b"= -1",
    b"= 0",
    b"= 1e308",
    b"= nan",
    b"= inf",
    b"= \"x\"",
    b"= []",
    b"= [[1,0,0],[0,1,0],[0,0,1]]",
    b"\n",
    b"[",
    b"]",
    b"=",
    b",",
    b"\"",
    b"#",
];

const PNG_TOKENS: &[&[u8]] = &[
    b"\x00\x00\x00\x00",
    b"\xff\xff\xff\xff",
    b"\x7f\xff\xff\xff",
    b"\x00\x01\x00\x00",
    b"IHDR",
    b"IDAT",
    b"IEND",
    b"PLTE",
    b"tRNS",
    b"acTL",
    b"\x89PNG\r\n\x1a\n",
];

const CSV_TOKENS: &[&[u8]] =
    &[b",", b"\n", b"\r\n", b"\"", b"NaN", b"inf", b"-1e999", b"name,u,v\n", b"nose_tip", b" ", b"\xff", b"0"];

fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in data {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

/// A seed PNG with its IHDR fields replaced (and the CRC fixed, so the decoder reads them).
fn png_with_header(seed: &[u8], w: u32, h: u32, depth: u8, color: u8, interlace: u8) -> Vec<u8> {
    let mut b = seed.to_vec();
    // signature (8) + length (4) + "IHDR" (4) + 13 data bytes + CRC (4)
    b[16..20].copy_from_slice(&w.to_be_bytes());
    b[20..24].copy_from_slice(&h.to_be_bytes());
    b[24] = depth;
    b[25] = color;
    b[28] = interlace;
    let crc = crc32(&b[12..29]);
    b[29..33].copy_from_slice(&crc.to_be_bytes());
    b
}

#[derive(Debug, Clone)]
enum CaptureCase {
    Calibration(Vec<u8>),
    Image(Vec<u8>),
    Texture(Vec<u8>),
    Landmarks(Vec<u8>),
}

fn capture_case(dir: &Path, calib_ok: &[u8], png_ok: &[u8], case: &CaptureCase) -> Result<(), TestCaseError> {
    let cap = dir.join("cap");
    let _ = std::fs::remove_dir_all(&cap);
    std::fs::create_dir_all(cap.join("s1")).unwrap();
    let (mut calib, mut img, mut tex, mut lm) = (calib_ok, png_ok, None, None);
    match case {
        CaptureCase::Calibration(b) => calib = b,
        CaptureCase::Image(b) => img = b,
        CaptureCase::Texture(b) => tex = Some(b),
        CaptureCase::Landmarks(b) => lm = Some(b),
    }
    std::fs::write(cap.join("calibration.toml"), calib).unwrap();
    for i in 0..3 {
        let bytes = if i == 1 { img } else { png_ok };
        std::fs::write(cap.join(format!("s1/img_{i:05}.png")), bytes).unwrap();
    }
    if let Some(t) = tex {
        std::fs::write(cap.join("s1/texture_00000.png"), t).unwrap();
    }
    if let Some(l) = lm {
        std::fs::write(cap.join("s1/landmarks.csv"), l).unwrap();
    }
    let known = ["nose_tip", "chin"];
    match faceflow_nodes::capture::kernel::load_capture(&cap, Some(&known)) {
        Ok(c) => {
            // A capture that loads converts to tables (what load.capture emits).
            let _ = faceflow_nodes::capture::op::capture_tables(&c);
        }
        Err(e) => {
            let text = e.to_string();
            prop_assert!(text.contains(&cap.display().to_string()), "error names no file: {text}");
        }
    }
    Ok(())
}

#[test]
fn fuzz_capture_loader() {
    let dir = tempfile::tempdir().unwrap();
    let calibs = corpus("calibration");
    let pngs = corpus("png");
    let calib_ok = std::fs::read("tests/fuzz-corpus/calibration/small.toml").unwrap();
    let png_ok = std::fs::read("tests/fuzz-corpus/png/grey16.png").unwrap();
    let landmarks: Vec<Vec<u8>> = vec![b"name,u,v\nnose_tip,3.0,2.0\nchin,1.5,4.25\n".to_vec()];
    let p2 = pngs.clone();
    let header = (0..p2.len(), any::<u32>(), any::<u32>(), any::<u8>(), any::<u8>(), 0u8..3).prop_map(
        move |(i, w, h, d, c, il)| {
            // Mostly plausible values, sometimes anything.
            let w = if w % 4 == 0 { w } else { w % 70_000 };
            let h = if h % 4 == 0 { h } else { h % 70_000 };
            let d = [1u8, 2, 4, 8, 16, d][usize::from(d) % 6];
            let c = [0u8, 2, 3, 4, 6, c][usize::from(c) % 6];
            png_with_header(&p2[i], w, h, d, c, il)
        },
    );
    let strategy = prop_oneof![
        3 => input(calibs, CALIB_TOKENS).prop_map(CaptureCase::Calibration),
        3 => input(pngs.clone(), PNG_TOKENS).prop_map(CaptureCase::Image),
        2 => header.prop_map(CaptureCase::Image),
        1 => input(pngs, PNG_TOKENS).prop_map(CaptureCase::Texture),
        1 => input(landmarks, CSV_TOKENS).prop_map(CaptureCase::Landmarks),
    ];
    fuzz("capture", batch(), strategy, |c| capture_case(dir.path(), &calib_ok, &png_ok, &c));
}

// ---------------------------------------------------------------------------------
// Tables: read_table and load.table's checks on mutated Arrow IPC, Parquet and CSV.

const BIN_TOKENS: &[&[u8]] = &[
    b"\x00\x00\x00\x00",
    b"\xff\xff\xff\xff",
    b"\x7f\xff\xff\xff",
    b"\xff\xff\xff\x7f",
    b"\x00\x00\x00\x80",
    b"\x01\x00\x00\x00\x00\x00\x00\x00",
    b"ARROW1",
    b"PAR1",
    b"\xff\xff\xff\xff\x00\x00\x00\x00",
];

fn table_case(dir: &Path, ext: &str, bytes: &[u8]) -> Result<(), TestCaseError> {
    let path = dir.join(format!("t.{ext}"));
    std::fs::write(&path, bytes).unwrap();
    let shown = path.display().to_string();
    for kind in ["table", "mesh", "features"] {
        match faceflow_nodes::table::load::load_checked(&path, kind, false) {
            Ok(b) => {
                // What a loaded table goes through next: kind checks, partition digests,
                // the cache's IPC encoding and back.
                let _ = faceflow_engine::table::partition_digests(&b);
                let ipc = faceflow_engine::table::ipc_bytes(&b).unwrap();
                let back = faceflow_engine::table::read_ipc_bytes(&ipc).unwrap();
                prop_assert_eq!(back.num_rows(), b.num_rows());
            }
            Err(e) => prop_assert!(e.contains(&shown), "error names no file: {e}"),
        }
    }
    Ok(())
}

#[test]
fn fuzz_table_loader() {
    let dir = tempfile::tempdir().unwrap();
    let mut per_ext = Vec::new();
    for ext in ["arrow", "parquet", "csv"] {
        let seeds: Vec<Vec<u8>> = corpus_named("table", ext).into_iter().map(|(_, b)| b).collect();
        let tokens = if ext == "csv" { CSV_TOKENS } else { BIN_TOKENS };
        per_ext.push((ext, input(seeds, tokens)));
    }
    let mut it = per_ext.into_iter();
    let (a, sa) = it.next().unwrap();
    let (p, sp) = it.next().unwrap();
    let (c, sc) = it.next().unwrap();
    let strategy =
        prop_oneof![sa.prop_map(move |b| (a, b)), sp.prop_map(move |b| (p, b)), sc.prop_map(move |b| (c, b)),];
    fuzz("table", batch(), strategy, |(ext, b)| table_case(dir.path(), ext, &b));
}
