//! Where the time of one 512 x 512 `fringe.decode` goes, stage by stage, plus a hash of
//! the decoded points and of the spatial unwrapping (to check that an optimisation left
//! the output bit-identical: compare the hashes before and after).
//!
//! Run: `cargo run --release -p faceflow-nodes --example decode_stages [threads] [reps]`
//!
//! Times are the minimum over `reps` calls (default 30): this is meant for a shared
//! machine, where the median mostly measures the other load.

use std::time::Instant;

use faceflow_nodes::fringe::kernel::spatial::unwrap_spatial;
use faceflow_nodes::fringe::kernel::synthetic::{render, truth, Scene, Surface};
use faceflow_nodes::fringe::kernel::{DecodeConfig, Decoded, Decoder, UnwrapMethod};
use faceflow_nodes::rig::{FringeSet, Rig};

fn min_ms<F: FnMut()>(reps: usize, mut f: F) -> f64 {
    f();
    (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .fold(f64::INFINITY, f64::min)
}

/// CPU time of the calling thread, ns (Linux; 0 elsewhere).
fn thread_cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|x| x.parse().ok()))
        .unwrap_or(0)
}

/// Minimum CPU time of one call (ms) on a one-thread pool: less sensitive to the other
/// load of a shared machine than wall time (but not to its cache and memory traffic).
fn cpu_ms<F: FnMut() + Send>(reps: usize, mut f: F) -> f64 {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    pool.install(|| {
        f();
        (0..reps)
            .map(|_| {
                let t0 = thread_cpu_ns();
                f();
                (thread_cpu_ns() - t0) as f64 / 1e6
            })
            .fold(f64::INFINITY, f64::min)
    })
}

/// FNV-1a over a stream of 32-bit words.
fn fnv(words: impl Iterator<Item = u32>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for w in words {
        for b in w.to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

fn hash_points(d: &Decoded) -> u64 {
    let p = &d.points;
    fnv(p
        .u
        .iter()
        .zip(&p.v)
        .map(|(&u, &v)| ((u as u32) << 16) | v as u32)
        .chain(p.x.iter().chain(&p.y).chain(&p.z).chain(&p.quality).map(|x| x.to_bits())))
}

fn main() {
    let threads: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(2);
    let reps: usize = std::env::args().nth(2).and_then(|a| a.parse().ok()).unwrap_or(30);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    println!("decode_stages: 512x512, {threads} rayon threads, min of {reps} (shared machine)");
    pool.install(|| {
        // The inputs of benches/kernels.rs (bench_decode).
        let sphere = Surface::Sphere { c: [0.0, 0.0, 820.0], r: 140.0 };
        let rig = Rig::default_synthetic();
        let scene = Scene::new(sphere).noisy();
        let t = truth(&rig, &scene);
        let ims = render(&rig, &scene, &t, 0, 3);
        let r: Vec<&[u16]> = ims.iter().map(|x| x.as_slice()).collect();
        let cfg = DecodeConfig::default();
        let dec = Decoder::new(&rig, &cfg).unwrap();

        let out = dec.decode(&r, 0).unwrap();
        println!("spatial : {} points, hash {:016x}", out.points.len(), hash_points(&out));
        let total = min_ms(reps, || {
            std::hint::black_box(dec.decode(&r, 0).unwrap());
        });
        let m = dec.set_phase(&r, 0, 0).unwrap();
        let phase = min_ms(reps, || {
            std::hint::black_box(dec.set_phase(&r, 0, 0).unwrap());
        });
        let g = unwrap_spatial(&m.phase, &m.mask, 512, 512, &cfg.spatial).unwrap();
        println!(
            "spatial unwrap: {} groups, hash {:016x}",
            g.sizes.len(),
            fnv(g.order.iter().map(|&k| k as u32).chain(g.label.iter().copied()))
        );
        let unwrap = min_ms(reps, || {
            std::hint::black_box(unwrap_spatial(&m.phase, &m.mask, 512, 512, &cfg.spatial).unwrap());
        });
        println!(
            "spatial : total {total:.2} ms = phase {phase:.2} + unwrap {unwrap:.2} + rest (marker, orders, triangulation) {:.2}",
            total - phase - unwrap
        );

        let c_total = cpu_ms(reps, || {
            std::hint::black_box(dec.decode(&r, 0).unwrap());
        });
        let c_unwrap = cpu_ms(reps, || {
            std::hint::black_box(unwrap_spatial(&m.phase, &m.mask, 512, 512, &cfg.spatial).unwrap());
        });
        println!("spatial : CPU on one thread: total {c_total:.2} ms, unwrap {c_unwrap:.2} ms");

        let mut rig2 = Rig::default_synthetic();
        rig2.fringes.push(FringeSet { period: 1200.0, steps: 3, marker: None });
        let t2 = truth(&rig2, &scene);
        let ims2 = render(&rig2, &scene, &t2, 0, 6);
        let r2: Vec<&[u16]> = ims2.iter().map(|x| x.as_slice()).collect();
        let cfg2 = DecodeConfig { unwrap: UnwrapMethod::Temporal, ..DecodeConfig::default() };
        let dec2 = Decoder::new(&rig2, &cfg2).unwrap();
        let out2 = dec2.decode(&r2, 0).unwrap();
        println!("temporal: {} points, hash {:016x}", out2.points.len(), hash_points(&out2));
        let total2 = min_ms(reps, || {
            std::hint::black_box(dec2.decode(&r2, 0).unwrap());
        });
        let phase2 = min_ms(reps, || {
            std::hint::black_box(dec2.set_phase(&r2, 0, 0).unwrap());
            std::hint::black_box(dec2.set_phase(&r2, 0, 1).unwrap());
        });
        println!(
            "temporal: total {total2:.2} ms = phase x2 {phase2:.2} + rest (orders, triangulation) {:.2}",
            total2 - phase2
        );
        let c_total2 = cpu_ms(reps, || {
            std::hint::black_box(dec2.decode(&r2, 0).unwrap());
        });
        println!("temporal: CPU on one thread: total {c_total2:.2} ms");
    });
}
