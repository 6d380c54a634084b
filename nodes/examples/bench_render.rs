//! Rendering speed of 512 x 512 fringe images of the ICT neutral face (9409 vertices).
//!
//! Usage: cargo run --release -p faceflow-nodes --example bench_render [path/to/face_neutral.obj]
//! Prints images per second for the full path (trace + shade, the face moving a little
//! every image as in a real capture) and for shading alone, plus the face's pixel count.

use faceflow_nodes::render::kernel::{ImageModel, MeshScene, PixelState, Renderer};
use faceflow_nodes::rig::Rig;
use std::time::Instant;

fn load_obj(path: &str) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
    let text = std::fs::read_to_string(path).expect("read OBJ");
    let (mut v, mut f) = (Vec::new(), Vec::new());
    for line in text.lines() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("v") => {
                let c: Vec<f64> = it.take(3).map(|x| x.parse().unwrap()).collect();
                v.push([c[0], c[1], c[2]]);
            }
            Some("f") => {
                let c: Vec<u32> = it.map(|x| x.split('/').next().unwrap().parse::<u32>().unwrap() - 1).collect();
                for k in 1..c.len() - 1 {
                    f.push([c[0], c[k], c[k + 1]]);
                }
            }
            _ => {}
        }
    }
    (v, f)
}

/// CPU time (user + system) of this process in seconds, from /proc/self/stat (Linux);
/// robust against other jobs sharing the machine, unlike wall time.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 =
        f.get(11).and_then(|x| x.parse().ok()).unwrap_or(0.0) + f.get(12).and_then(|x| x.parse().ok()).unwrap_or(0.0);
    ticks / 100.0
}

fn main() {
    let path = std::env::args().nth(1).unwrap_or_else(|| "datasets/ict-face-light/face_neutral.obj".into());
    let (raw, faces) = load_obj(&path);
    // ICT: cm, y up, z toward the viewer. Camera frame: mm, y down, z away; the face
    // centred on the optical axis with its bounding-box centre at 700 mm.
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &raw {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let c = [0, 1, 2].map(|k| 0.5 * (lo[k] + hi[k]));
    let base: Vec<[f64; 3]> =
        raw.iter().map(|p| [10.0 * (p[0] - c[0]), -10.0 * (p[1] - c[1]), 700.0 - 10.0 * (p[2] - c[2])]).collect();
    println!(
        "mesh: {} vertices, {} triangles, size {:.0} x {:.0} x {:.0} mm",
        base.len(),
        faces.len(),
        10.0 * (hi[0] - lo[0]),
        10.0 * (hi[1] - lo[1]),
        10.0 * (hi[2] - lo[2])
    );
    let albedo = vec![0.6f32; base.len()];
    let rig = Rig::default_synthetic();
    let t0 = Instant::now();
    let r = Renderer::new(&rig).unwrap();
    println!("renderer setup (ray table): {:.1} ms", t0.elapsed().as_secs_f64() * 1e3);
    let model = ImageModel::default();
    let threads = rayon::current_num_threads();

    let gb = r.trace_mesh(&MeshScene { vertices: &base, faces: &faces, albedo: &albedo, rgb: None }).unwrap();
    let seen = gb.state.iter().filter(|&&s| s != PixelState::Background).count();
    let lit = gb.state.iter().filter(|&&s| s == PixelState::Lit).count();
    println!("face pixels: {seen} seen by the camera, {lit} lit by the projector");

    // Full path: a new pose every image (a 0.05 mm shift), trace + shade.
    let n = 200;
    let mut moved = base.clone();
    let t = Instant::now();
    let c0 = cpu_seconds();
    let mut checksum = 0u64;
    let mut gbuf = gb.clone();
    let mut img = Vec::new();
    for i in 0..n {
        let dx = 0.05 * i as f64;
        for (m, b) in moved.iter_mut().zip(&base) {
            *m = [b[0] + dx, b[1], b[2]];
        }
        let scene = MeshScene { vertices: &moved, faces: &faces, albedo: &albedo, rgb: None };
        // Buffers reused from image to image, as a capture renderer would.
        r.trace_mesh_into(&scene, &mut gbuf).unwrap();
        let (set, step) = rig.pattern_of_image(i);
        r.shade_into(&gbuf, set, step, &model, i as u64, &mut img).unwrap();
        checksum = checksum.wrapping_add(img[256 * 512 + 256] as u64);
    }
    let full = n as f64 / t.elapsed().as_secs_f64();
    let full_cpu_ms = (cpu_seconds() - c0) / n as f64 * 1e3;
    // Shading alone (static geometry reused).
    let t = Instant::now();
    let c0 = cpu_seconds();
    for i in 0..n {
        let img = r.shade(&gb, 0, (i % 3) as u32, &model, i as u64).unwrap();
        checksum = checksum.wrapping_add(img[0] as u64);
    }
    let shade = n as f64 / t.elapsed().as_secs_f64();
    let shade_cpu_ms = (cpu_seconds() - c0) / n as f64 * 1e3;
    let t = Instant::now();
    for _ in 0..n / 4 {
        let _ = r.texture(&gb, &model).unwrap();
    }
    let tex = (n / 4) as f64 / t.elapsed().as_secs_f64();
    let t = Instant::now();
    let c0 = cpu_seconds();
    for _ in 0..n / 4 {
        let scene = MeshScene { vertices: &base, faces: &faces, albedo: &albedo, rgb: None };
        let g = r.trace_mesh(&scene).unwrap();
        checksum = checksum.wrapping_add(g.state.len() as u64);
    }
    let trace = (n / 4) as f64 / t.elapsed().as_secs_f64();
    let trace_cpu_ms = (cpu_seconds() - c0) / (n / 4) as f64 * 1e3;
    println!("threads: {threads} (machine shared with other builds)");
    println!(
        "full render (trace + shade, 512x512): {full:.1} images/s wall, {full_cpu_ms:.1} CPU-ms per image \
         (= {:.1} images/s if {threads} cores were free)",
        threads as f64 * 1e3 / full_cpu_ms
    );
    println!("trace only: {trace:.1} /s wall, {trace_cpu_ms:.1} CPU-ms");
    println!("shade only: {shade:.1} images/s wall, {shade_cpu_ms:.1} CPU-ms; texture: {tex:.1} images/s");
    println!("(checksum {checksum})");
}
