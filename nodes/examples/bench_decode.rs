//! Timing harness for `fringe.decode` on 512 x 512 synthetic captures (criterion-free;
//! the integrator turns it into criterion benches). Also prints the accuracy of each
//! path against the analytic surface, and the sliding-window motion artefact.
//!
//! Run: `cargo run --release -p faceflow-nodes --example bench_decode [threads]`

use std::time::Instant;

use faceflow_nodes::fringe::kernel as fringe;
use faceflow_nodes::fringe::kernel::synthetic::{render, truth, Scene, Surface};
use faceflow_nodes::fringe::kernel::{DecodeConfig, Decoder, Points, UnwrapMethod};
use faceflow_nodes::rig::{FringeSet, Rig};

fn refs(v: &[Vec<u16>]) -> Vec<&[u16]> {
    v.iter().map(|x| x.as_slice()).collect()
}

fn sphere(dx: f64) -> Surface {
    Surface::Sphere { c: [dx, 0.0, 820.0], r: 140.0 }
}

fn errors(p: &Points, s: &Surface) -> (f64, f64, usize, usize) {
    let mut e2 = 0.0;
    let mut mx: f64 = 0.0;
    let mut over = 0;
    for i in 0..p.len() {
        let e = s.distance([p.x[i] as f64, p.y[i] as f64, p.z[i] as f64]);
        e2 += e * e;
        mx = mx.max(e);
        if e > 1.0 {
            over += 1;
        }
    }
    ((e2 / p.len().max(1) as f64).sqrt(), mx, p.len(), over)
}

/// Median wall time per call (seconds) over `reps` calls after 3 warm-ups.
fn time<F: FnMut()>(reps: usize, mut f: F) -> f64 {
    for _ in 0..3 {
        f();
    }
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    t[reps / 2]
}

/// CPU time of the calling thread, ns (Linux; 0 elsewhere).
fn thread_cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|x| x.parse().ok()))
        .unwrap_or(0)
}

/// Mean CPU time per call (ms) on a one-thread pool: less sensitive to other load on a
/// shared machine than wall time.
fn cpu_ms<F: FnMut() + Send>(reps: usize, mut f: F) -> f64 {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    pool.install(|| {
        f();
        let t0 = thread_cpu_ns();
        for _ in 0..reps {
            f();
        }
        (thread_cpu_ns() - t0) as f64 / reps as f64 / 1e6
    })
}

fn main() {
    let threads: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(2);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    println!("bench_decode: 512x512, {threads} rayon threads (shared 2-core machine)");
    pool.install(|| {
        // --- Single set, spatial with marker (the paper's setup).
        let rig = Rig::default_synthetic();
        let scene = Scene::new(sphere(0.0)).noisy();
        let t = truth(&rig, &scene);
        let ims = render(&rig, &scene, &t, 0, 3);
        let cfg = DecodeConfig::default();
        let dec = Decoder::new(&rig, &cfg).unwrap();
        let out = dec.decode(&refs(&ims), 0).unwrap();
        let (rms, mx, n, over) = errors(&out.points, &sphere(0.0));
        println!(
            "spatial+marker  : {n} points, RMS {rms:.4} mm, max {mx:.3} mm, >1 mm: {over}, marker {:?}",
            out.stats.marker.as_ref().map(|m| m.camera_uv)
        );
        let r = refs(&ims);
        let s = time(200, || {
            std::hint::black_box(dec.decode(&r, 0).unwrap());
        });
        println!("spatial+marker  : {:.2} ms/frame, {:.0} frames/s end to end", s * 1e3, 1.0 / s);
        let c = cpu_ms(50, || {
            std::hint::black_box(dec.decode(&r, 0).unwrap());
        });
        println!("spatial+marker  : {c:.2} ms CPU per frame on one thread");
        let m = dec.set_phase(&r, 0, 0).unwrap();
        let s = time(200, || {
            std::hint::black_box(dec.set_phase(&r, 0, 0).unwrap());
        });
        println!("  wrapped phase : {:.2} ms", s * 1e3);
        let sp = cfg.spatial.clone();
        let s = time(200, || {
            std::hint::black_box(fringe::spatial::unwrap_spatial(&m.phase, &m.mask, 512, 512, &sp).unwrap());
        });
        println!(
            "  spatial unwrap: {:.2} ms ({} valid pixels)",
            s * 1e3,
            m.mask.iter().filter(|&&b| b).count()
        );
        let full = vec![true; 512 * 512];
        let s = time(100, || {
            std::hint::black_box(fringe::spatial::unwrap_spatial(&m.phase, &full, 512, 512, &sp).unwrap());
        });
        println!("  spatial unwrap, no mask (262144 px): {:.2} ms", s * 1e3);
        let c = cpu_ms(50, || {
            std::hint::black_box(fringe::spatial::unwrap_spatial(&m.phase, &m.mask, 512, 512, &sp).unwrap());
        });
        println!("  spatial unwrap: {c:.2} ms CPU on one thread");
        let sp12 = fringe::SpatialParams { key_bits: 12, ..sp.clone() };
        let c = cpu_ms(50, || {
            std::hint::black_box(fringe::spatial::unwrap_spatial(&m.phase, &m.mask, 512, 512, &sp12).unwrap());
        });
        println!("  spatial unwrap, key_bits 12: {c:.2} ms CPU on one thread");

        // --- Two sets, temporal.
        let mut rig2 = Rig::default_synthetic();
        rig2.fringes = vec![
            FringeSet {
                period: 24.0,
                steps: 3,
                marker: None,
            },
            FringeSet {
                period: 1024.0,
                steps: 3,
                marker: None,
            },
        ];
        let t2 = truth(&rig2, &scene);
        let ims2 = render(&rig2, &scene, &t2, 0, 6);
        let cfg2 = DecodeConfig {
            unwrap: UnwrapMethod::Temporal,
            ..DecodeConfig::default()
        };
        let dec2 = Decoder::new(&rig2, &cfg2).unwrap();
        let out2 = dec2.decode(&refs(&ims2), 0).unwrap();
        let (rms, mx, n, over) = errors(&out2.points, &sphere(0.0));
        println!("temporal 2 sets : {n} points, RMS {rms:.4} mm, max {mx:.3} mm, >1 mm: {over}");
        let r2 = refs(&ims2);
        let s = time(200, || {
            std::hint::black_box(dec2.decode(&r2, 0).unwrap());
        });
        println!("temporal 2 sets : {:.2} ms/frame, {:.0} frames/s end to end", s * 1e3, 1.0 / s);
        let c = cpu_ms(50, || {
            std::hint::black_box(dec2.decode(&r2, 0).unwrap());
        });
        println!("temporal 2 sets : {c:.2} ms CPU per frame on one thread");

        // --- Throughput: frames decoded concurrently (one per thread).
        let s = time(20, || {
            use rayon::prelude::*;
            (0..16).into_par_iter().for_each(|_| {
                std::hint::black_box(dec.decode(&r, 0).unwrap());
            });
        });
        println!("spatial+marker, 16 frames in parallel: {:.0} frames/s", 16.0 / s);
        let s = time(20, || {
            use rayon::prelude::*;
            (0..16).into_par_iter().for_each(|_| {
                std::hint::black_box(dec2.decode(&r2, 0).unwrap());
            });
        });
        println!("temporal 2 sets, 16 frames in parallel: {:.0} frames/s", 16.0 / s);

        // --- Sliding window with lateral motion: each image at its own instant.
        for speed in [0.0, 20.0, 100.0] {
            let dt = 1.0 / rig.camera_fps;
            let mut seq = Vec::new();
            for i in 0..6 {
                let sc = Scene {
                    surface: sphere(speed * dt * i as f64),
                    ..Scene::new(sphere(0.0)).noisy()
                };
                let tt = truth(&rig, &sc);
                seq.push(render(&rig, &sc, &tt, i, 1).remove(0));
            }
            // Window starting at image 3 (rotated step order); truth at its last image.
            let win = dec.decode(&refs(&seq[3..6]), 3).unwrap();
            let (rms, mx, n, over) = errors(&win.points, &sphere(speed * dt * 5.0));
            let (rms_mid, _, _, _) = errors(&win.points, &sphere(speed * dt * 4.0));
            println!(
                "sliding, sphere moving {speed} mm/s: {n} points, RMS {rms:.4} mm vs last image ({rms_mid:.4} vs middle), max {mx:.3}, >1 mm: {over}"
            );
        }
    });
}
