//! Hot kernels of the stages, on the sizes the issues name:
//! - rendering one 512 x 512 image of the ICT face through the default rig (issue 3);
//! - decoding one 512 x 512 3-D frame, spatial (the paper's single 3-step set with the
//!   marker) and temporal (two sets) (issue 4);
//! - LLE of 150 frames x 24,000 dimensions (issue 7);
//! - one constrained FFD fit of an ~8K-vertex model to a ~75K-point scan, 2-level
//!   tracking preset (issue 5).
//!
//! `cargo bench --bench kernels`. Figures depend on the machine's load: this is a
//! 2-core machine.

use criterion::{criterion_group, criterion_main, Criterion};
use faceflow_nodes::fringe::kernel::synthetic::{render, truth, Scene, Surface};
use faceflow_nodes::fringe::kernel::{DecodeConfig, Decoder, UnwrapMethod};
use faceflow_nodes::render::kernel::{ImageModel, MeshScene, Renderer};
use faceflow_nodes::rig::{FringeSet, Rig};

fn bench_render(c: &mut Criterion) {
    let ict = faceflow_nodes::synth::op::load_ict(std::path::Path::new("datasets/ict-face-light")).unwrap();
    let mut v = ict.neutral_mm();
    // Face toward the camera at 700 mm (ICT +y up, +z toward the viewer).
    for p in &mut v {
        *p = [p[0], -p[1], 790.0 - p[2]];
    }
    let (albedo, rgb) = faceflow_nodes::synth::capture_op::skin_albedo(&ict.neutral_mm());
    let rig = Rig::default_synthetic();
    let r = Renderer::new(&rig).unwrap();
    let model = ImageModel::default();
    let scene = MeshScene { vertices: &v, faces: &ict.triangles, albedo: &albedo, rgb: Some(&rgb) };
    c.bench_function("render_512x512_ict_face", |b| {
        b.iter(|| {
            let gb = r.trace_mesh(&scene).unwrap();
            std::hint::black_box(r.shade(&gb, 0, 0, &model, 1).unwrap())
        })
    });
}

fn bench_decode(c: &mut Criterion) {
    let sphere = Surface::Sphere { c: [0.0, 0.0, 820.0], r: 140.0 };
    let rig = Rig::default_synthetic();
    let scene = Scene::new(sphere).noisy();
    let t = truth(&rig, &scene);
    let ims = render(&rig, &scene, &t, 0, 3);
    let refs: Vec<&[u16]> = ims.iter().map(|x| x.as_slice()).collect();
    let dec = Decoder::new(&rig, &DecodeConfig::default()).unwrap();
    c.bench_function("decode_512x512_spatial_marker", |b| {
        b.iter(|| std::hint::black_box(dec.decode(&refs, 0).unwrap()))
    });

    let mut rig2 = Rig::default_synthetic();
    rig2.fringes.push(FringeSet { period: 1200.0, steps: 3, marker: None });
    let scene2 = Scene::new(sphere).noisy();
    let t2 = truth(&rig2, &scene2);
    let ims2 = render(&rig2, &scene2, &t2, 0, 6);
    let refs2: Vec<&[u16]> = ims2.iter().map(|x| x.as_slice()).collect();
    let cfg = DecodeConfig { unwrap: UnwrapMethod::Temporal, ..DecodeConfig::default() };
    let dec2 = Decoder::new(&rig2, &cfg).unwrap();
    c.bench_function("decode_512x512_temporal_two_sets", |b| {
        b.iter(|| std::hint::black_box(dec2.decode(&refs2, 0).unwrap()))
    });
}

fn bench_lle(c: &mut Criterion) {
    let (t, d) = (150usize, 24_000usize);
    let data: Vec<f64> = (0..t * d)
        .map(|i| {
            let (r, a) = ((i / d) as f64, (i % d) as f64);
            (0.013 * (a + 1.0) * r / t as f64 * 6.0 + 0.1 * a).sin() + 0.01 * (12.9898 * r + 78.233 * a).sin()
        })
        .collect();
    let p = faceflow_nodes::learn::kernel::lle::LleParams::default();
    let mut g = c.benchmark_group("lle");
    g.sample_size(10);
    g.bench_function("lle_150x24000", |b| {
        b.iter(|| std::hint::black_box(faceflow_nodes::learn::kernel::lle::lle(&data, t, d, &p).unwrap()))
    });
    g.finish();
}

criterion_group!(benches, bench_render, bench_decode, bench_lle);
criterion_main!(benches);
