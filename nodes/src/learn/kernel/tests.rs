//! End-to-end property test: synthetic subjects through normalize -> LLE -> unify ->
//! GRBF -> style SVD, reconstructed from their style vectors.

use super::lle::{lle, LleParams};
use super::model::{choose_k_by_model, learn_model, ModelParams};
use super::normalize::normalize;

/// A synthetic "smile" of subject `s`: `nodes` nodes on an ellipsoid-like face of RMS
/// radius about 70 mm, moving as `c(t) shape1 + c(t)^2 shape2_s` with a
/// subject-specific intensity curve `c_s(t)` (timing exponent and amplitude), plus a
/// head translation. Units: millimetres.
pub(crate) fn subject(s: usize, frames: usize, nodes: usize) -> Vec<f64> {
    let amp = [8.0, 10.0, 6.5][s % 3];
    let expo = [1.0, 1.6, 0.7][s % 3];
    let size = [70.0, 64.0, 76.0][s % 3];
    let mut out = Vec::with_capacity(frames * nodes * 3);
    for t in 0..frames {
        let ph = t as f64 / (frames - 1) as f64;
        let c = amp * (0.5 - 0.5 * (std::f64::consts::PI * ph.powf(expo)).cos());
        let c2 = c * c / amp;
        for v in 0..nodes {
            let a = v as f64 * 2.399_963; // golden angle spiral over the face
            let r = ((v as f64 + 0.5) / nodes as f64).sqrt();
            let base = [
                size * r * a.cos(),
                size * r * a.sin() * 1.2,
                size * 0.4 * (1.0 - r * r) + (s as f64) * (a * 3.0).sin(),
            ];
            // shape1: mouth corners up and out; shape2: subject-specific cheek raise.
            let w = (-((r - 0.5) * 4.0).powi(2)).exp();
            let shape1 = [0.3 * a.cos() * w, 0.5 * w, 0.1 * w];
            let sk = 0.5 + 0.25 * s as f64;
            let shape2 = [0.05 * sk * a.sin(), 0.08 * sk * r, 0.12 * (a * 2.0 + s as f64).cos() * w];
            for k in 0..3 {
                let drift = [0.3, -0.2, 0.1][k] * t as f64 * 0.01;
                out.push(base[k] + c * shape1[k] + c2 * shape2[k] + drift);
            }
        }
    }
    out
}

/// Deterministic zero-mean "tracking noise" of standard deviation `sigma` (uniform).
fn add_noise(data: &mut [f64], sigma: f64) {
    let mut state = 0x1234_5678_9abc_def0u64;
    for v in data.iter_mut() {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let u = (state >> 11) as f64 / (1u64 << 53) as f64;
        *v += (u * 2.0 - 1.0) * sigma * 3f64.sqrt();
    }
}

/// Runs the pipeline and returns each subject's mean per-node error in millimetres,
/// and the largest relative style reconstruction error.
fn pipeline_errors(noise_mm: f64) -> (Vec<f64>, f64) {
    let nodes = 60;
    let dims = 3 * nodes;
    let frames = [60usize, 75, 90];
    let mut norm = Vec::new();
    for (s, &t) in frames.iter().enumerate() {
        let mut raw = subject(s, t, nodes);
        add_noise(&mut raw, noise_mm);
        norm.push(normalize(&raw, t, dims).unwrap());
    }
    let lp = LleParams { n_neighbors: 8, n_components: 3, ..LleParams::default() };
    let embs: Vec<_> = norm.iter().map(|n| lle(&n.displacements, n.frames, dims, &lp).unwrap()).collect();
    let refs: Vec<_> = embs.iter().map(|e| e.coords.as_ref()).collect();
    let motions: Vec<&[f64]> = norm.iter().map(|n| n.displacements.as_slice()).collect();
    let model = learn_model(&refs, &motions, dims, &ModelParams::default()).unwrap();
    let style_err = model.style.relative_errors.iter().fold(0.0f64, |a, b| a.max(*b));
    let mut out = Vec::new();
    for (s, n) in norm.iter().enumerate() {
        let y = model.reconstruct_subject(s).unwrap();
        // Mean per-node Euclidean error, converted back to millimetres with the face size.
        let mut sum = 0.0;
        for t in 0..n.frames {
            for v in 0..nodes {
                let e2: f64 = (0..3).map(|k| (y[(t, 3 * v + k)] - n.displacements[t * dims + 3 * v + k]).powi(2)).sum();
                sum += e2.sqrt();
            }
        }
        let _ = s;
        out.push(sum / (n.frames * nodes) as f64 * n.scale);
    }
    (out, style_err)
}

#[test]
fn end_to_end_reconstruction_from_style_vectors() {
    let (errs, style_err) = pipeline_errors(0.0);
    assert!(style_err < 1e-9, "style reconstruction {style_err}");
    for (s, e) in errs.iter().enumerate() {
        assert!(*e < 1e-3, "noise-free subject {s}: mean error {e} mm");
    }
}

#[test]
fn end_to_end_with_tracking_noise() {
    // 0.02 mm RMS noise per coordinate: the model must stay within the 0.1 mm.
    let (errs, style_err) = pipeline_errors(0.02);
    assert!(style_err < 1e-9);
    for (s, e) in errs.iter().enumerate() {
        assert!(*e < 0.1, "noisy subject {s}: mean error {e} mm");
    }
}

#[test]
fn auto_k_returns_a_candidate_with_small_error() {
    let nodes = 30;
    let dims = 3 * nodes;
    let t = 60;
    let n = normalize(&subject(1, t, nodes), t, dims).unwrap();
    let (k, table) =
        choose_k_by_model(&n.displacements, t, dims, &[5, 8, 12], &LleParams::default(), &ModelParams::default())
            .unwrap();
    assert!([5, 8, 12].contains(&k));
    let best = table.iter().map(|e| e.1).fold(f64::INFINITY, f64::min);
    assert_eq!(table.iter().find(|e| e.0 == k).unwrap().1, best);
    assert!(best * n.scale < 0.1);
}
