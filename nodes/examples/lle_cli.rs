//! Command-line front end used by tools/compare_lle.py: reads a raw little-endian f64
//! row-major matrix, runs LLE and writes the embedding the same way.
//!
//! Usage: lle_cli IN OUT FRAMES DIMS K REG E SOLVER(dense|sparse|auto)

use faceflow_nodes::learn::kernel::lle::{lle, EigenSolver, LleParams};
use std::io::{Read, Write};

fn main() {
    let a: Vec<String> = std::env::args().collect();
    if a.len() != 9 {
        eprintln!("usage: lle_cli IN OUT FRAMES DIMS K REG E SOLVER");
        std::process::exit(2);
    }
    let frames: usize = a[3].parse().expect("frames");
    let dims: usize = a[4].parse().expect("dims");
    let mut bytes = Vec::new();
    std::fs::File::open(&a[1]).expect("open input").read_to_end(&mut bytes).expect("read input");
    let data: Vec<f64> = bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect();
    let p = LleParams {
        n_neighbors: a[5].parse().expect("k"),
        reg: a[6].parse().expect("reg"),
        n_components: a[7].parse().expect("e"),
        solver: match a[8].as_str() {
            "dense" => EigenSolver::Dense,
            "sparse" => EigenSolver::Sparse,
            _ => EigenSolver::Auto,
        },
        ..LleParams::default()
    };
    let t0 = std::time::Instant::now();
    let emb = match lle(&data, frames, dims, &p) {
        Ok(e) => e,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    let secs = t0.elapsed().as_secs_f64();
    let mut out = std::fs::File::create(&a[2]).expect("create output");
    for i in 0..frames {
        for j in 0..p.n_components {
            out.write_all(&emb.coords[(i, j)].to_le_bytes()).expect("write");
        }
    }
    println!("{secs} {:?}", emb.solver);
}
