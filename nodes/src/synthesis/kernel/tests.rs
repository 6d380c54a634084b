//! Properties of morphing and transfer on a model learned from the synthetic subjects of
//! the learning stage's end-to-end test.

use super::*;
use crate::learn::kernel::lle::{lle, LleParams};
use crate::learn::kernel::model::{learn_model, Model, ModelParams};
use crate::learn::kernel::normalize::{normalize, Normalized};
use crate::learn::kernel::tests::subject;

const NODES: usize = 40;
const FRAMES: [usize; 3] = [40, 50, 60];

struct Fixture {
    raw: Vec<Vec<f64>>,
    norm: Vec<Normalized>,
    model: Model,
    tracks: Vec<Track>,
}

/// Learns a model from normalised positions (`positions = true`) or displacements.
fn fixture(positions: bool) -> Fixture {
    let dims = 3 * NODES;
    let raw: Vec<Vec<f64>> = FRAMES.iter().enumerate().map(|(s, &t)| subject(s, t, NODES)).collect();
    let norm: Vec<Normalized> = raw.iter().zip(FRAMES).map(|(r, t)| normalize(r, t, dims).unwrap()).collect();
    let lp = LleParams { n_neighbors: 8, n_components: 3, ..LleParams::default() };
    let embs: Vec<_> = norm.iter().map(|n| lle(&n.displacements, n.frames, dims, &lp).unwrap()).collect();
    let refs: Vec<_> = embs.iter().map(|e| e.coords.as_ref()).collect();
    let motions: Vec<&[f64]> =
        norm.iter().map(|n| if positions { n.positions.as_slice() } else { n.displacements.as_slice() }).collect();
    let model = learn_model(&refs, &motions, dims, &ModelParams::default()).unwrap();
    let tracks = norm
        .iter()
        .zip(&model.unified.subjects)
        .map(|(n, u)| Track {
            coords: u.unified.clone(),
            scale: n.scale,
            centroids: n.centroids.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            rotations: Vec::new(),
        })
        .collect();
    Fixture { raw, norm, model, tracks }
}

fn generator(m: &Model) -> Generator<'_> {
    Generator {
        tensor: m.style.tensor.as_ref(),
        rows: m.style.rows,
        cols: m.style.cols,
        centres: &m.centres,
        dim: m.unified.dim,
    }
}

/// Mean per-node distance (mm) between frames and a row-major sequence.
fn mean_error(frames: &[Vec<[f64; 3]>], data: &[f64]) -> f64 {
    let d = 3 * NODES;
    let mut s = 0.0;
    for (t, f) in frames.iter().enumerate() {
        for (v, p) in f.iter().enumerate() {
            s += (0..3).map(|k| (p[k] - data[t * d + 3 * v + k]).powi(2)).sum::<f64>().sqrt();
        }
    }
    s / (frames.len() * NODES) as f64
}

fn frame(data: &[f64], t: usize) -> Vec<[f64; 3]> {
    data[t * 3 * NODES..(t + 1) * 3 * NODES].chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

#[test]
fn the_generator_equals_the_model_and_is_linear_in_the_style() {
    let fx = fixture(true);
    let g = generator(&fx.model);
    let coords = fx.tracks[1].coords.as_ref();
    let t = coords.nrows();
    let b1 = fx.model.style.style(1);
    let y = g.synthesize(&vec![b1.clone(); t], coords).unwrap();
    let reference = fx.model.reconstruct_subject(1).unwrap();
    let scale = reference.norm_max();
    for f in 0..t {
        for k in 0..g.rows {
            assert!((y[f * g.rows + k] - reference[(f, k)]).abs() <= 1e-12 * scale);
        }
    }
    // y(a b0 + (1 - a) b2) = a y(b0) + (1 - a) y(b2).
    let (b0, b2) = (fx.model.style.style(0), fx.model.style.style(2));
    let mix: Vec<f64> = b0.iter().zip(&b2).map(|(x, z)| 0.3 * x + 0.7 * z).collect();
    let y0 = g.synthesize(&vec![b0; t], coords).unwrap();
    let y2 = g.synthesize(&vec![b2; t], coords).unwrap();
    let ym = g.synthesize(&vec![mix; t], coords).unwrap();
    for i in 0..ym.len() {
        assert!((ym[i] - (0.3 * y0[i] + 0.7 * y2[i])).abs() <= 1e-12 * scale);
    }
}

#[test]
fn morph_at_the_ends_reproduces_each_subject() {
    let fx = fixture(true);
    let g = generator(&fx.model);
    let (b0, b1) = (fx.model.style.style(0), fx.model.style.style(1));
    let ends = [(1.0, MorphTiming::First, 0usize), (0.0, MorphTiming::Second, 1), (1.0, MorphTiming::Blend, 0)];
    for (a, timing, s) in ends {
        let t = FRAMES[s];
        let out = morph(&g, [&b0, &b1], [&fx.tracks[0], &fx.tracks[1]], &vec![a; t], timing).unwrap();
        assert_eq!(out.len(), t);
        let e = mean_error(&out, &fx.raw[s]);
        assert!(e < 1e-3, "a = {a}, {timing:?}: subject {s} reproduced with mean error {e} mm");
    }
    // With a = 0 and blended timing the second subject is read at the first's frame count:
    // exact at the frames both share in normalised time (here the first and the last).
    let out = morph(&g, [&b0, &b1], [&fx.tracks[0], &fx.tracks[1]], &vec![0.0; FRAMES[0]], MorphTiming::Blend).unwrap();
    for (f, tf) in [(0, 0), (FRAMES[0] - 1, FRAMES[1] - 1)] {
        let e = mean_error(&out[f..f + 1], &fx.raw[1][tf * 3 * NODES..(tf + 1) * 3 * NODES]);
        assert!(e < 1e-3, "frame {f}: {e} mm");
    }
}

#[test]
fn a_morph_in_between_lies_between_and_a_ramp_ends_at_both_subjects() {
    let fx = fixture(true);
    let g = generator(&fx.model);
    let (b0, b1) = (fx.model.style.style(0), fx.model.style.style(1));
    let tr = [&fx.tracks[0], &fx.tracks[1]];
    let t = FRAMES[0];
    let half = morph(&g, [&b0, &b1], tr, &vec![0.5; t], MorphTiming::First).unwrap();
    let one = morph(&g, [&b0, &b1], tr, &vec![1.0; t], MorphTiming::First).unwrap();
    let zero = morph(&g, [&b0, &b1], tr, &vec![0.0; t], MorphTiming::First).unwrap();
    // Same coordinates, so the normalised shapes blend linearly; scale and centroid blend
    // linearly too, so the midpoint of the two ends differs from the half morph by
    // exactly (s1 - s2)(q1 - q2) / 4, q the ends' normalised shapes.
    let (s1, s2) = (fx.tracks[0].scale, fx.tracks[1].scale);
    for f in 0..t {
        let tt = tau(f, t);
        let (c1, c2) = (fx.tracks[0].centroid_at(tt), fx.tracks[1].centroid_at(tt));
        for v in 0..NODES {
            for k in 0..3 {
                let q1 = (one[f][v][k] - c1[k]) / s1;
                let q2 = (zero[f][v][k] - c2[k]) / s2;
                let mid = 0.5 * (one[f][v][k] + zero[f][v][k]);
                let want = (s1 - s2) * (q1 - q2) / 4.0;
                assert!((mid - half[f][v][k] - want).abs() < 1e-9, "frame {f} node {v}");
            }
        }
    }
    let ramp: Vec<f64> = (0..t).map(|f| 1.0 - tau(f, t)).collect();
    let out = morph(&g, [&b0, &b1], tr, &ramp, MorphTiming::Blend).unwrap();
    let first = mean_error(&out[..1], &fx.raw[0][..3 * NODES]);
    let tl = FRAMES[1] - 1;
    let last = mean_error(&out[t - 1..], &fx.raw[1][tl * 3 * NODES..(tl + 1) * 3 * NODES]);
    assert!(first < 1e-3 && last < 1e-3, "ramp ends: {first} {last} mm");
}

#[test]
fn transfer_onto_the_source_itself_reproduces_it() {
    let fx = fixture(false);
    let g = generator(&fx.model);
    for (s, &frames) in FRAMES.iter().enumerate() {
        let b = fx.model.style.style(s);
        let base = frame(&fx.raw[s], 0);
        let src = [Source { weight: 1.0, track: &fx.tracks[s] }];
        let p = TransferParams { translation: true };
        let out = transfer(&g, &b, &fx.tracks[s], &src, &base, &p).unwrap();
        let e = mean_error(&out, &fx.raw[s]);
        assert!(e < 1e-3, "subject {s}: {e} mm");
        // The naive copy is exact by construction.
        let copy = transfer_copy(&[&fx.norm[s].displacements], &src, &base, frames, &p).unwrap();
        assert!(mean_error(&copy, &fx.raw[s]) < 1e-9);
    }
}

#[test]
fn transfer_scales_with_the_base_face_size_and_ignores_its_placement() {
    let fx = fixture(false);
    let g = generator(&fx.model);
    let b = fx.model.style.style(0);
    let base = frame(&fx.raw[1], 0);
    let (_, c) = face_size(&base).unwrap();
    let k = 1.3;
    let moved: Vec<[f64; 3]> =
        base.iter().map(|p| [0, 1, 2].map(|a| c[a] + k * (p[a] - c[a]) + [5.0, -3.0, 40.0][a])).collect();
    let src = [Source { weight: 1.0, track: &fx.tracks[0] }];
    for translation in [false, true] {
        let p = TransferParams { translation };
        let y = transfer(&g, &b, &fx.tracks[0], &src, &base, &p).unwrap();
        let z = transfer(&g, &b, &fx.tracks[0], &src, &moved, &p).unwrap();
        for f in 0..y.len() {
            for v in 0..NODES {
                for a in 0..3 {
                    let dy = y[f][v][a] - base[v][a];
                    let dz = z[f][v][a] - moved[v][a];
                    assert!((dz - k * dy).abs() < 1e-9 * (1.0 + dy.abs()), "frame {f} node {v}");
                }
            }
        }
    }
}

#[test]
fn a_mix_of_styles_transfers_the_mix() {
    let fx = fixture(false);
    let g = generator(&fx.model);
    let (b0, b2) = (fx.model.style.style(0), fx.model.style.style(2));
    let mix: Vec<f64> = b0.iter().zip(&b2).map(|(x, z)| 0.25 * x + 0.75 * z).collect();
    let base = frame(&fx.raw[1], 0);
    let p = TransferParams { translation: false };
    let src =
        |w0: f64, w2: f64| [Source { weight: w0, track: &fx.tracks[0] }, Source { weight: w2, track: &fx.tracks[2] }];
    let y = transfer(&g, &mix, &fx.tracks[0], &src(0.25, 0.75), &base, &p).unwrap();
    let y0 = transfer(&g, &b0, &fx.tracks[0], &src(0.25, 0.75), &base, &p).unwrap();
    let y2 = transfer(&g, &b2, &fx.tracks[0], &src(0.25, 0.75), &base, &p).unwrap();
    for f in 0..y.len() {
        for v in 0..NODES {
            for a in 0..3 {
                let want = 0.25 * y0[f][v][a] + 0.75 * y2[f][v][a];
                assert!((y[f][v][a] - want).abs() < 1e-9);
            }
        }
    }
}

#[test]
fn tracks_interpolate_linearly_between_frames() {
    let tr = Track {
        coords: Mat::from_fn(3, 2, |i, j| (i * 10 + j) as f64),
        scale: 2.0,
        centroids: vec![[0.0; 3], [2.0, 4.0, 6.0], [4.0, 8.0, 12.0]],
        rotations: Vec::new(),
    };
    assert_eq!(tr.coords_at(0.0), vec![0.0, 1.0]);
    assert_eq!(tr.coords_at(1.0), vec![20.0, 21.0]);
    assert_eq!(tr.coords_at(0.25), vec![5.0, 6.0]);
    assert_eq!(tr.motion_at(0.75), [1.5, 3.0, 4.5]);
    assert_eq!(tr.coords_at(2.0), tr.coords_at(1.0));
}

#[test]
fn bad_input_is_refused_with_a_message() {
    let fx = fixture(false);
    let g = generator(&fx.model);
    let b = fx.model.style.style(0);
    let base = frame(&fx.raw[0], 0);
    let p = TransferParams { translation: true };
    let ok = [Source { weight: 1.0, track: &fx.tracks[0] }];
    let nan = [Source { weight: f64::NAN, track: &fx.tracks[0] }];
    let e = transfer(&g, &b, &fx.tracks[0], &nan, &base, &p).unwrap_err().to_string();
    assert!(e.contains("weight"), "{e}");
    let e = transfer(&g, &b, &fx.tracks[0], &ok, &base[..10], &p).unwrap_err().to_string();
    assert!(e.contains("the base geometry has 10 nodes"), "{e}");
    let flat = vec![[1.0, 2.0, 3.0]; NODES];
    let e = transfer(&g, &b, &fx.tracks[0], &ok, &flat, &p).unwrap_err().to_string();
    assert!(e.contains("zero size"), "{e}");
    let e = transfer(&g, &b[..1], &fx.tracks[0], &ok, &base, &p).unwrap_err().to_string();
    assert!(e.contains("style vector"), "{e}");
    let e = morph(&g, [&b, &b], [&fx.tracks[0], &fx.tracks[1]], &[], MorphTiming::Blend).unwrap_err().to_string();
    assert!(e.contains("at least one frame"), "{e}");
    let e = morph(&g, [&b, &b], [&fx.tracks[0], &fx.tracks[1]], &[f64::INFINITY], MorphTiming::Blend)
        .unwrap_err()
        .to_string();
    assert!(e.contains("finite"), "{e}");
}

/// The synthetic subjects with a head that turns by up to 3 degrees about the vertical
/// axis through (0, 0, 0), learned after `normalize`'s rigid step.
fn rotating_fixture(positions: bool) -> Fixture {
    use crate::learn::kernel::normalize::remove_rotation;
    let dims = 3 * NODES;
    let raw: Vec<Vec<f64>> = FRAMES
        .iter()
        .enumerate()
        .map(|(s, &t)| {
            let mut d = subject(s, t, NODES);
            for f in 0..t {
                let th = (3.0f64).to_radians() * (f as f64 / t as f64 * 5.0 + s as f64).sin();
                let (c, sn) = (th.cos(), th.sin());
                for v in 0..NODES {
                    let k = f * dims + 3 * v;
                    let (x, z) = (d[k], d[k + 2]);
                    d[k] = c * x + sn * z;
                    d[k + 2] = -sn * x + c * z;
                }
            }
            d
        })
        .collect();
    let flat: Vec<(Vec<f64>, Vec<Rotation>)> =
        raw.iter().zip(FRAMES).map(|(r, t)| remove_rotation(r, t, dims).unwrap()).collect();
    let norm: Vec<Normalized> = flat.iter().zip(FRAMES).map(|(r, t)| normalize(&r.0, t, dims).unwrap()).collect();
    let lp = LleParams { n_neighbors: 8, n_components: 3, ..LleParams::default() };
    let embs: Vec<_> = norm.iter().map(|n| lle(&n.displacements, n.frames, dims, &lp).unwrap()).collect();
    let refs: Vec<_> = embs.iter().map(|e| e.coords.as_ref()).collect();
    let motions: Vec<&[f64]> =
        norm.iter().map(|n| if positions { n.positions.as_slice() } else { n.displacements.as_slice() }).collect();
    let model = learn_model(&refs, &motions, dims, &ModelParams::default()).unwrap();
    let tracks = norm
        .iter()
        .zip(&model.unified.subjects)
        .zip(&flat)
        .map(|((n, u), f)| Track {
            coords: u.unified.clone(),
            scale: n.scale,
            centroids: n.centroids.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            rotations: f.1.clone(),
        })
        .collect();
    Fixture { raw, norm, model, tracks }
}

#[test]
fn with_the_head_rotation_taken_out_and_put_back_subjects_are_reproduced() {
    let fx = rotating_fixture(false);
    let g = generator(&fx.model);
    let p = TransferParams { translation: true };
    for (s, &frames) in FRAMES.iter().enumerate() {
        let base = frame(&fx.raw[s], 0);
        let src = [Source { weight: 1.0, track: &fx.tracks[s] }];
        let out = transfer(&g, &fx.model.style.style(s), &fx.tracks[s], &src, &base, &p).unwrap();
        let e = mean_error(&out, &fx.raw[s]);
        assert!(e < 1e-3, "transfer onto itself, subject {s}: {e} mm");
        let copy = transfer_copy(&[&fx.norm[s].displacements], &src, &base, frames, &p).unwrap();
        assert!(mean_error(&copy, &fx.raw[s]) < 1e-9, "copy onto itself, subject {s}");
    }
    let fx = rotating_fixture(true);
    let g = generator(&fx.model);
    let (b0, b1) = (fx.model.style.style(0), fx.model.style.style(1));
    for (a, timing, s) in [(1.0, MorphTiming::First, 0usize), (0.0, MorphTiming::Second, 1)] {
        let out = morph(&g, [&b0, &b1], [&fx.tracks[0], &fx.tracks[1]], &vec![a; FRAMES[s]], timing).unwrap();
        let e = mean_error(&out, &fx.raw[s]);
        assert!(e < 1e-3, "morph a = {a}: subject {s}, {e} mm");
    }
    // Blended rotations stay rotations.
    let r = blend_rotation(&fx.tracks[0].rotations[5], &fx.tracks[1].rotations[9], 0.3);
    for i in 0..3 {
        for j in 0..3 {
            let d: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
            assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
        }
    }
}
