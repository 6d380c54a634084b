//! Hot kernels of the stages, on the sizes the issues name:
//! - rendering one 512 x 512 image of the ICT face through the default rig (issue 3);
//! - decoding one 512 x 512 3-D frame, spatial (the paper's single 3-step set with the
//!   marker) and temporal (two sets) (issue 4), one frame at a time (latency) and as a
//!   stream of 8 frames decoded in parallel the way `fringe.decode` decodes a sequence
//!   (throughput, in frames/s), the spatial one also with 24-bit sort keys, and both
//!   with motion compensation (the phase velocity from the neighbouring windows);
//! - LLE of 150 frames x 24,000 and of 10,000 frames x 300 dimensions, and the GRBF fit
//!   of 3 subjects at d = 24,000 (issue 7; tools/bench_sklearn.py times scikit-learn and
//!   scipy on the same inputs, results in tools/bench_learn_result.txt);
//! - one constrained FFD fit of an ~8K-vertex model to a ~75K-point scan, 2-level
//!   tracking preset (issue 5);
//! - the fine tracker's texture term on one 512 x 512 frame of the ICT face: building
//!   the smoothed texture frame, and one pass of the correction for the face's own
//!   vertices slid 1 mm along the skin (issue 6);
//! - the fine tracker's temporal smoothing of one subject's 150 frames of the ICT
//!   face (9,409 vertices), at track.fine's defaults (issue 6).
//!
//! `cargo bench --bench kernels`. Figures depend on the machine's load: this is a
//! 2-core machine.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use faceflow_nodes::fringe::kernel::synthetic::{render, truth, Scene, Surface};
use faceflow_nodes::fringe::kernel::{DecodeConfig, Decoder, UnwrapMethod};
use faceflow_nodes::render::kernel::{ImageModel, MeshScene, Renderer};
use faceflow_nodes::rig::{FringeSet, Rig};
use rayon::prelude::*;

/// The ICT neutral face toward the camera at 700 mm (ICT +y up, +z toward the viewer):
/// vertices, triangles, grey and colour albedo.
type IctFace = (Vec<[f64; 3]>, Vec<[u32; 3]>, Vec<f32>, Vec<[f32; 3]>);

fn ict_face() -> IctFace {
    let ict = faceflow_nodes::synth::op::load_ict(std::path::Path::new("datasets/ict-face-light")).unwrap();
    let mut v = ict.neutral_mm();
    for p in &mut v {
        *p = [p[0], -p[1], 790.0 - p[2]];
    }
    let (albedo, rgb) = faceflow_nodes::synth::capture_op::skin_albedo(&ict.neutral_mm());
    (v, ict.triangles, albedo, rgb)
}

fn bench_render(c: &mut Criterion) {
    let (v, triangles, albedo, rgb) = ict_face();
    let rig = Rig::default_synthetic();
    let r = Renderer::new(&rig).unwrap();
    let model = ImageModel::default();
    let scene = MeshScene { vertices: &v, faces: &triangles, albedo: &albedo, rgb: Some(&rgb) };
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

    // A stream: `fringe.decode` decodes a sequence's windows in parallel (each window
    // also runs its own parallel passes). The same frame 8 times stands for 8 windows.
    const STREAM: usize = 8;
    let mut g = c.benchmark_group("decode_stream_8_frames");
    g.throughput(Throughput::Elements(STREAM as u64));
    g.bench_function("spatial_marker", |b| {
        b.iter(|| {
            let out: Vec<_> = (0..STREAM).into_par_iter().map(|_| dec.decode(&refs, 0).unwrap()).collect();
            std::hint::black_box(out)
        })
    });
    g.bench_function("temporal_two_sets", |b| {
        b.iter(|| {
            let out: Vec<_> = (0..STREAM).into_par_iter().map(|_| dec2.decode(&refs2, 0).unwrap()).collect();
            std::hint::black_box(out)
        })
    });
    // With motion compensation, as `fringe.decode` runs it by default (max_phase_rate
    // 0.2): the op takes each window's phase once (one more phase map per frame), each
    // frame's phase velocity from its two neighbours' phases, then the decode with every
    // valid pixel's phase solved with its steps' own shifts. Here the 8 windows of the
    // stream are the same still frame at instants one block apart, so every pixel's rate
    // is its noise (never exactly 0): the full cost of a moving face.
    let compensated = |d: &Decoder, r: &[&[u16]]| {
        let p = d.patterns();
        let phases: Vec<_> = (0..STREAM).into_par_iter().map(|i| d.window_phase(r, i * p).unwrap()).collect();
        (0..STREAM)
            .into_par_iter()
            .map(|i| {
                let (a, b) = (i.saturating_sub(1), (i + 1).min(STREAM - 1));
                let rate = d.phase_rate_between(&phases[a], &phases[b]).unwrap();
                d.decode_with(r, i * p, None, Some(&rate)).unwrap()
            })
            .collect::<Vec<_>>()
    };
    g.bench_function("spatial_marker_motion_compensated", |b| {
        b.iter(|| std::hint::black_box(compensated(&dec, &refs)))
    });
    g.bench_function("temporal_two_sets_motion_compensated", |b| {
        b.iter(|| std::hint::black_box(compensated(&dec2, &refs2)))
    });
    // fringe.decode's `sort_key_bits = 24` (the default is 12): two radix passes, an
    // order indistinguishable from an exact sort.
    let mut cfg24 = DecodeConfig::default();
    cfg24.spatial.key_bits = 24;
    let dec24 = Decoder::new(&rig, &cfg24).unwrap();
    g.bench_function("spatial_marker_24_bit_keys", |b| {
        b.iter(|| {
            let out: Vec<_> = (0..STREAM).into_par_iter().map(|_| dec24.decode(&refs, 0).unwrap()).collect();
            std::hint::black_box(out)
        })
    });
    g.finish();
}

/// The closed-form data of `nodes/examples/bench_learn.rs` and `tools/bench_sklearn.py`
/// (both sides time identical inputs), row-major `frames x dims`:
/// `x[t, a] = sin(f_a s_t + p_a) + 0.01 sin(12.9898 t + 78.233 a)`,
/// `s_t = 3 t / (T - 1)`, `f_a = 1 + 0.25 (a mod 7)`, `p_a = 0.37 a`.
fn learn_data(frames: usize, dims: usize) -> Vec<f64> {
    let mut d = Vec::with_capacity(frames * dims);
    for t in 0..frames {
        let s = 3.0 * t as f64 / (frames - 1) as f64;
        for a in 0..dims {
            let f = 1.0 + 0.25 * (a % 7) as f64;
            let p = 0.37 * a as f64;
            d.push((f * s + p).sin() + 0.01 * (12.9898 * t as f64 + 78.233 * a as f64).sin());
        }
    }
    d
}

fn bench_lle(c: &mut Criterion) {
    use faceflow_nodes::learn::kernel::lle::{lle, LleParams};
    // k = 8, e = 3, reg = 1e-3 (sklearn's n_neighbors=8, n_components=3, reg=1e-3).
    let p = LleParams { n_neighbors: 8, n_components: 3, reg: 1e-3, ..LleParams::default() };
    let mut g = c.benchmark_group("lle");
    g.sample_size(10);
    let (t, d) = (150usize, 24_000usize);
    let data = learn_data(t, d);
    g.bench_function("lle_150x24000", |b| b.iter(|| std::hint::black_box(lle(&data, t, d, &p).unwrap())));
    // 10,000 frames: the sparse solver (Auto, above dense_max_frames). Seconds per
    // iteration at most, so a short warm-up and 10 samples.
    let (t, d) = (10_000usize, 300usize);
    let data = learn_data(t, d);
    g.warm_up_time(std::time::Duration::from_secs(1));
    g.measurement_time(std::time::Duration::from_secs(15));
    g.bench_function("lle_10000x300", |b| b.iter(|| std::hint::black_box(lle(&data, t, d, &p).unwrap())));
    g.finish();
}

fn bench_grbf(c: &mut Criterion) {
    use faceflow_nodes::learn::kernel::grbf::{fit_grbf, GrbfParams, SubjectData};
    use faceflow_nodes::learn::kernel::tps::design;
    // 3 subjects x 150 frames, d = 24,000, unified coordinates on smooth curves in R^3
    // (subject s: [u, sin(2u + 0.1 s), cos(3u)], u in [0, 1]); the same problem as
    // tools/bench_sklearn.py.
    let (t, dims) = (150usize, 24_000usize);
    let motion = learn_data(t, dims);
    let own: Vec<Vec<f64>> = (0..3)
        .map(|s| {
            (0..t)
                .flat_map(|i| {
                    let u = i as f64 / (t - 1) as f64;
                    [u, (2.0 * u + s as f64 * 0.1).sin(), (3.0 * u).cos()]
                })
                .collect()
        })
        .collect();
    // The root crate does not depend on faer: the T x 3 coordinate matrices are columns
    // 1..=3 of the TPS design matrix without centres, [1, x].
    let designs: Vec<_> = own.iter().map(|pts| design(&[], 3, pts)).collect();
    let subs: Vec<SubjectData<'_>> =
        designs.iter().map(|m| SubjectData { coords: m.as_ref().subcols(1, 3), motion: &motion }).collect();
    let mut g = c.benchmark_group("grbf");
    g.sample_size(10);
    // N = 30 centres shared by all subjects, along [u, sin 2u, cos 3u].
    let n = 30;
    let centres: Vec<f64> = (0..n)
        .flat_map(|i| {
            let u = i as f64 / (n - 1) as f64;
            [u, (2.0 * u).sin(), (3.0 * u).cos()]
        })
        .collect();
    let gp = GrbfParams { centres: n, ..GrbfParams::default() };
    g.bench_function("grbf_fit_3x24000", |b| {
        b.iter(|| std::hint::black_box(fit_grbf(&centres, 3, &subs, dims, &gp).unwrap()))
    });
    // scipy's RBFInterpolator places a centre at every data point: the same problem here
    // is one fit per subject with its own 150 frames as centres (smoothing TPS).
    let gp150 = GrbfParams { centres: t, ..GrbfParams::default() };
    g.bench_function("grbf_fit_3x24000_centres_at_data", |b| {
        b.iter(|| {
            for (sub, cen) in subs.iter().zip(&own) {
                std::hint::black_box(fit_grbf(cen, 3, std::slice::from_ref(sub), dims, &gp150).unwrap());
            }
        })
    });
    g.finish();
}

fn bench_texture(c: &mut Criterion) {
    use faceflow_nodes::render::kernel::PixelState;
    use faceflow_nodes::track::kernel::photometric::{
        mesh_edges, reference, refine, PhotometricParams, TextureFrame, TexturedPixel,
    };
    let (v, triangles, albedo, rgb) = ict_face();
    let rig = Rig::default_synthetic();
    let r = Renderer::new(&rig).unwrap();
    let scene = MeshScene { vertices: &v, faces: &triangles, albedo: &albedo, rgb: Some(&rgb) };
    let gb = r.trace_mesh(&scene).unwrap();
    let w = gb.width as usize;
    let pixels: Vec<TexturedPixel> = (0..gb.state.len())
        .filter(|&i| gb.state[i] == PixelState::Lit)
        .map(|i| TexturedPixel {
            u: (i % w) as u32,
            v: (i / w) as u32,
            z: gb.point[i][2],
            intensity: (gb.rgb[i].iter().map(|&c| (c * 255.0).round() as f64).sum::<f64>()) / (3.0 * 255.0),
        })
        .collect();
    let frame = TextureFrame::from_pixels(w, gb.height as usize, &pixels, 1.5, 0.05).unwrap();
    let normals: Vec<[f64; 3]> = faceflow_nodes::register::kernel::fit::vertex_normals(&v, &triangles)
        .unwrap()
        .iter()
        .map(|n| [n[0], n[1], n[2]])
        .collect();
    let p = PhotometricParams::default();
    let refs = reference(&rig.camera, &frame, &v, &normals, &p);
    let edges = mesh_edges(&triangles);
    // The start: every vertex 1 mm off along the skin (x, tangential where the face is frontal).
    let start: Vec<[f64; 3]> = v.iter().map(|x| [x[0] + 1.0, x[1], x[2]]).collect();
    let mut g = c.benchmark_group("texture_term");
    g.sample_size(10);
    g.bench_function("frame_512x512_blur_1.5px", |b| {
        b.iter(|| std::hint::black_box(TextureFrame::from_pixels(w, gb.height as usize, &pixels, 1.5, 0.05).unwrap()))
    });
    let name = format!("refine_ict_{}_vertices_6_iterations", v.len());
    g.bench_function(&name, |b| {
        b.iter(|| std::hint::black_box(refine(&rig.camera, &frame, &start, &normals, &refs, &edges, &p).unwrap()))
    });
    g.finish();
}

fn bench_smooth(c: &mut Criterion) {
    use faceflow_nodes::track::kernel::smooth::smooth_corrections;
    let (v, ..) = ict_face();
    // 150 frames: the head turning by 0.1 degree per frame, and a correction
    // of up to 0.1 mm that changes with the frame.
    let frames: Vec<u32> = (0..150).collect();
    let starts: Vec<Vec<[f64; 3]>> = frames
        .iter()
        .map(|&t| {
            let (s, c) = (t as f64 * 0.1f64).to_radians().sin_cos();
            v.iter().map(|p| [c * p[0] + s * (p[2] - 790.0), p[1], -s * p[0] + c * (p[2] - 790.0) + 790.0]).collect()
        })
        .collect();
    let fitted_meshes: Vec<Vec<[f64; 3]>> = starts
        .iter()
        .enumerate()
        .map(|(t, m)| {
            m.iter()
                .enumerate()
                .map(|(i, p)| [p[0], p[1], p[2] + 0.1 * (((i * 7 + t * 13) % 17) as f64 / 17.0)])
                .collect()
        })
        .collect();
    let fitted: Vec<Option<&[[f64; 3]]>> = fitted_meshes.iter().map(|m| Some(m.as_slice())).collect();
    let mut g = c.benchmark_group("track_fine");
    g.sample_size(10);
    let name = format!("smooth_150_frames_{}_vertices", v.len());
    g.bench_function(&name, |b| {
        b.iter(|| std::hint::black_box(smooth_corrections(&starts, &fitted, &frames, 3.0, 0.05, 0.4).unwrap()))
    });
    g.finish();
}

criterion_group!(benches, bench_render, bench_decode, bench_lle, bench_grbf, bench_texture, bench_smooth);
criterion_main!(benches);
