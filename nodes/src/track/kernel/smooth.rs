//! Temporal smoothing of the fine tracker's per-frame correction.
//!
//! Each frame's FFD fit (and its texture passes) moves the coarse start by a
//! correction field. Where the coarse tracker is right, that correction is small
//! and made mostly of the frame's own noise: scan noise seen through the fit, and
//! the texture term's noise along the skin. The correction of an expression the
//! rig cannot follow changes at the pace of the expression. A Gaussian over
//! neighbouring frames of the correction, not of the positions, keeps the coarse
//! motion as it is (fast motion is not smoothed) and averages out the per-frame
//! noise of the correction. Two things in a correction change from frame to
//! frame for a reason, and are kept: its rigid part (the coarse head pose is
//! fitted per frame, and so is its error), and wherever the coarse tracker
//! itself moved the skin between two frames (an expression starting or
//! ending), where the neighbour's weight falls with that motion, and, more
//! gently, wherever the fitted meshes moved apart (an expression the coarse
//! tracker missed): a bilateral filter in time.

use nalgebra::Vector3;
use rayon::prelude::*;

use crate::register::kernel::rigid::{procrustes, ScaleMode, Similarity};

/// Smooths the fine tracker's corrections `fitted[t] - starts[t]` over time.
///
/// Each frame's correction splits into the rigid motion best mapping
/// `starts[t]` onto `fitted[t]` (least squares), kept per frame, and the
/// non-rigid rest, which is averaged over the neighbouring frames `k`. A
/// neighbour's rest is first rotated by the rigid motion taking its aligned
/// start onto frame `t`'s, and weighted per vertex by
/// `exp(-(frame_k - frame_t)^2 / (2 sigma^2)) * exp(-D^2 / (2 shape_mm^2))`,
/// `D` the distance between the vertex's two aligned starts once that motion is
/// applied (how far the coarse tracker moved it between the two frames, the
/// head's motion taken out), and by `exp(-E^2 / (2 fit_mm^2))`, `E` the same
/// for the two fitted meshes (how far the fit moved it: an expression the
/// coarse tracker missed). A scale of 0 drops its factor. Frame numbers count,
/// so gaps do; the support is 3 `sigma`.
///
/// Returns each frame's rigidly moved start plus its smoothed rest. Frames whose
/// `fitted` is `None` (not fitted, or lost) are neither smoothed nor used
/// (`None` in the result). `sigma <= 0` returns `fitted` unchanged. Every mesh
/// must have as many vertices as the first start, and frames must be in
/// increasing order; otherwise an error says which.
pub fn smooth_corrections(
    starts: &[Vec<[f64; 3]>],
    fitted: &[Option<&[[f64; 3]]>],
    frames: &[u32],
    sigma: f64,
    shape_mm: f64,
    fit_mm: f64,
) -> Result<Vec<Option<Vec<[f64; 3]>>>, String> {
    let n = starts.len();
    if fitted.len() != n || frames.len() != n {
        return Err(format!("{n} starts, {} fitted meshes and {} frame numbers", fitted.len(), frames.len()));
    }
    if frames.windows(2).any(|w| w[1] <= w[0]) {
        return Err("frame numbers are not increasing".into());
    }
    for (t, (s, f)) in starts.iter().zip(fitted).enumerate() {
        if s.len() != starts[0].len() {
            return Err(format!(
                "frame {}: {} start vertices, {} in the first frame's",
                frames[t],
                s.len(),
                starts[0].len()
            ));
        }
        if let Some(f) = f {
            if f.len() != s.len() {
                return Err(format!("frame {}: {} fitted vertices, {} in the start", frames[t], f.len(), s.len()));
            }
        }
    }
    if sigma <= 0.0 || !sigma.is_finite() {
        return Ok(fitted.iter().map(|f| f.map(<[[f64; 3]]>::to_vec)).collect());
    }
    // Each frame's correction splits into a rigid part (the start's pose
    // error: the coarse tracker's head pose is fitted per frame, and its error
    // changes from frame to frame with the head's motion), kept as it is, and
    // the non-rigid rest, which is smoothed.
    let aligned: Vec<Option<Vec<[f64; 3]>>> = starts
        .iter()
        .zip(fitted)
        .map(|(s, f)| {
            f.map(|f| match procrustes(s, f, ScaleMode::Fixed) {
                Ok(t) => t.apply_all(s),
                Err(_) => s.clone(),
            })
        })
        .collect();
    let reach = (3.0 * sigma).ceil() as i64;
    let smoothed = |t: usize| -> Option<Vec<[f64; 3]>> {
        let at = aligned[t].as_ref()?;
        let ft = fitted[t]?;
        let mut acc = vec![[0.0f64; 3]; at.len()];
        let mut total = vec![0.0f64; at.len()];
        for k in 0..n {
            let dt = frames[k] as i64 - frames[t] as i64;
            if dt.abs() > reach {
                continue;
            }
            let (Some(fk), Some(ak)) = (fitted[k], &aligned[k]) else { continue };
            // The rigid motion taking frame k's aligned start onto frame t's
            // (identity for k = t, or when it cannot be fitted: a degenerate
            // mesh).
            let m = if k == t {
                Similarity::identity()
            } else {
                procrustes(ak, at, ScaleMode::Fixed).unwrap_or_else(|_| Similarity::identity())
            };
            let w_time = (-((dt * dt) as f64) / (2.0 * sigma * sigma)).exp();
            for (v, ((a, p), q)) in acc.iter_mut().zip(fk).zip(ak).enumerate() {
                // How far the vertex's start moved between the two frames,
                // once the head's motion is taken out.
                let mut w = w_time;
                if shape_mm > 0.0 && k != t {
                    let moved = m.apply(&Vector3::from(*q)) - Vector3::from(at[v]);
                    w *= (-moved.norm_squared() / (2.0 * shape_mm * shape_mm)).exp();
                }
                if fit_mm > 0.0 && k != t {
                    let moved = m.apply(&Vector3::from(*p)) - Vector3::from(ft[v]);
                    w *= (-moved.norm_squared() / (2.0 * fit_mm * fit_mm)).exp();
                }
                let d = m.rotation * (Vector3::from(*p) - Vector3::from(*q));
                for c in 0..3 {
                    a[c] += w * d[c];
                }
                total[v] += w;
            }
        }
        Some(
            at.iter()
                .zip(&acc)
                .zip(&total)
                .map(|((s, a), w)| [s[0] + a[0] / w, s[1] + a[1] / w, s[2] + a[2] / w])
                .collect(),
        )
    };
    Ok((0..n).into_par_iter().map(smoothed).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    /// The fitted meshes as the kernel takes them.
    fn refs(fitted: &[Option<Vec<[f64; 3]>>]) -> Vec<Option<&[[f64; 3]]>> {
        fitted.iter().map(|f| f.as_deref()).collect()
    }

    fn mesh(seed: u64) -> Vec<[f64; 3]> {
        let mut x = seed;
        (0..50)
            .map(|_| {
                let mut c = [0.0; 3];
                for v in &mut c {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    *v = ((x >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 100.0;
                }
                c
            })
            .collect()
    }

    fn rotate(m: &[[f64; 3]], angle: f64) -> Vec<[f64; 3]> {
        let r = Rotation3::from_axis_angle(&Vector3::y_axis(), angle);
        m.iter()
            .map(|p| {
                let q = r * Vector3::new(p[0], p[1], p[2]);
                [q[0], q[1], q[2]]
            })
            .collect()
    }

    fn add(m: &[[f64; 3]], d: &[[f64; 3]]) -> Vec<[f64; 3]> {
        m.iter().zip(d).map(|(p, q)| [p[0] + q[0], p[1] + q[1], p[2] + q[2]]).collect()
    }

    #[test]
    fn a_constant_correction_is_kept_under_head_rotation() {
        // The correction is the same field on the face at every frame; the
        // head turns by 2 degrees per frame, so in the camera frame each
        // frame's correction is rotated too. Smoothing must give it back.
        let face = mesh(1);
        let corr: Vec<[f64; 3]> = mesh(2).iter().map(|p| [p[0] * 0.01, p[1] * 0.01, p[2] * 0.01]).collect();
        let n = 9;
        let starts: Vec<Vec<[f64; 3]>> = (0..n).map(|t| rotate(&face, (2.0 * t as f64).to_radians())).collect();
        let fitted: Vec<Option<Vec<[f64; 3]>>> =
            (0..n).map(|t| Some(add(&starts[t], &rotate(&corr, (2.0 * t as f64).to_radians())))).collect();
        let frames: Vec<u32> = (0..n as u32).collect();
        let out = smooth_corrections(&starts, &refs(&fitted), &frames, 2.0, 0.0, 0.0).unwrap();
        for t in 0..n {
            let (a, b) = (out[t].as_ref().unwrap(), fitted[t].as_ref().unwrap());
            let e = a
                .iter()
                .zip(b)
                .map(|(p, q)| (0..3).map(|c| (p[c] - q[c]).abs()).fold(0.0, f64::max))
                .fold(0.0, f64::max);
            assert!(e < 1e-9, "frame {t}: {e}");
        }
    }

    #[test]
    fn noise_averages_down_and_a_linear_ramp_is_kept() {
        // Per-vertex correction = a ramp in time (an expression's correction
        // growing) plus independent noise per frame: the ramp is kept (a
        // symmetric kernel passes a linear function away from the ends) and
        // the noise shrinks by about the kernel's 1 / sqrt(sum of w^2) factor.
        let face = mesh(3);
        let n = 41;
        let sigma = 2.0;
        let starts: Vec<Vec<[f64; 3]>> = vec![face.clone(); n];
        let ramp = |t: usize| 0.01 * t as f64;
        let noise: Vec<Vec<[f64; 3]>> = (0..n)
            .map(|t| mesh(100 + t as u64).iter().map(|p| [p[0] * 1e-3, p[1] * 1e-3, p[2] * 1e-3]).collect())
            .collect();
        let fitted: Vec<Option<Vec<[f64; 3]>>> = (0..n)
            .map(|t| {
                Some(
                    face.iter()
                        .zip(&noise[t])
                        .map(|(p, e)| [p[0] + ramp(t) + e[0], p[1] + e[1], p[2] + e[2]])
                        .collect(),
                )
            })
            .collect();
        let frames: Vec<u32> = (0..n as u32).collect();
        let out = smooth_corrections(&starts, &refs(&fitted), &frames, sigma, 0.0, 0.0).unwrap();
        let (mut before, mut after, mut count) = (0.0, 0.0, 0);
        for t in 10..n - 10 {
            let o = out[t].as_ref().unwrap();
            for (i, p) in o.iter().enumerate() {
                // The ramp component, averaged over the vertices' noise.
                let clean = [face[i][0] + ramp(t), face[i][1], face[i][2]];
                for c in 0..3 {
                    after += (p[c] - clean[c]).powi(2);
                    before += noise[t][i][c].powi(2);
                }
                count += 3;
            }
        }
        let (before, after) = ((before / count as f64).sqrt(), (after / count as f64).sqrt());
        let w: Vec<f64> = (-6i32..=6).map(|d| (-(d * d) as f64 / (2.0 * sigma * sigma)).exp()).collect();
        let gain = w.iter().map(|x| x * x).sum::<f64>().sqrt() / w.iter().sum::<f64>();
        assert!((after / before - gain).abs() < 0.25 * gain, "noise {before} -> {after}, expected factor {gain}");
    }

    #[test]
    fn lost_frames_are_neither_smoothed_nor_used_and_sigma_zero_is_identity() {
        // The corners of a cube about the origin, scaled by 1 + a: a correction
        // with no rigid part (the best rigid fit is the identity).
        let face: Vec<[f64; 3]> =
            (0..8).map(|i| [[-1.0, 1.0][i & 1], [-1.0, 1.0][(i >> 1) & 1], [-1.0, 1.0][i >> 2]]).collect();
        let starts = vec![face.clone(); 3];
        let scaled = |a: f64| {
            Some(face.iter().map(|p| [p[0] * (1.0 + a), p[1] * (1.0 + a), p[2] * (1.0 + a)]).collect::<Vec<_>>())
        };
        let fitted = vec![scaled(0.01), None, scaled(0.03)];
        let out = smooth_corrections(&starts, &refs(&fitted), &[0, 1, 2], 1.0, 0.0, 0.0).unwrap();
        assert!(out[1].is_none());
        // Frame 0: weights 1 (itself) and exp(-2) (frame 2); frame 1 is skipped.
        let w = (-2.0f64).exp();
        let want = (0.01 + 0.03 * w) / (1.0 + w);
        for (p, q) in out[0].as_ref().unwrap().iter().zip(&face) {
            for c in 0..3 {
                assert!((p[c] - q[c] * (1.0 + want)).abs() < 1e-12);
            }
        }
        assert_eq!(smooth_corrections(&starts, &refs(&fitted), &[0, 1, 2], 0.0, 0.0, 0.0).unwrap(), fitted);
    }

    #[test]
    fn a_rigid_correction_is_kept_per_frame() {
        // The coarse start's pose error changes from frame to frame: a rigid
        // correction (here a shift alternating in sign) is not averaged away.
        let face = mesh(6);
        let starts = vec![face.clone(); 5];
        let fitted: Vec<Option<Vec<[f64; 3]>>> = (0..5)
            .map(|t| {
                let d = if t % 2 == 0 { 0.5 } else { -0.5 };
                Some(face.iter().map(|p| [p[0] + d, p[1], p[2] - d]).collect())
            })
            .collect();
        let out = smooth_corrections(&starts, &refs(&fitted), &[0, 1, 2, 3, 4], 2.0, 0.0, 0.0).unwrap();
        for (o, f) in out.iter().zip(&fitted) {
            for (p, q) in o.as_ref().unwrap().iter().zip(f.as_ref().unwrap()) {
                assert!((0..3).all(|c| (p[c] - q[c]).abs() < 1e-9));
            }
        }
    }

    #[test]
    fn a_vertex_the_coarse_tracker_moved_keeps_its_own_correction() {
        // Vertex 0's start jumps by 1 mm at frame 3 (an expression starting);
        // the other vertices do not move. With the shape factor, vertex 0 at
        // frame 2 or 3 averages only over frames on its own side of the jump,
        // while the resting vertices average over all frames.
        let face = mesh(7);
        let n = 6;
        let starts: Vec<Vec<[f64; 3]>> = (0..n)
            .map(|t| {
                let mut m = face.clone();
                if t >= 3 {
                    m[0][2] += 1.0;
                }
                m
            })
            .collect();
        // The fit's correction at vertex 0: 0.5 mm along x after the jump, 0
        // before; the other vertices' corrections alternate +-0.01 mm in z, in time and from
        // vertex to vertex.
        let fitted: Vec<Option<Vec<[f64; 3]>>> = (0..n)
            .map(|t| {
                let mut m = starts[t].clone();
                if t >= 3 {
                    m[0][0] += 0.5;
                }
                for (v, p) in m.iter_mut().enumerate().skip(1) {
                    p[2] += if (t + v) % 2 == 0 { 0.01 } else { -0.01 };
                }
                Some(m)
            })
            .collect();
        let frames: Vec<u32> = (0..n as u32).collect();
        let bilateral = smooth_corrections(&starts, &refs(&fitted), &frames, 2.0, 0.05, 0.0).unwrap();
        let plain = smooth_corrections(&starts, &refs(&fitted), &frames, 2.0, 0.0, 0.0).unwrap();
        // The fit's own motion tells the same at vertex 0 (its fitted mesh
        // moved by about 1.1 mm across the jump).
        let by_fit = smooth_corrections(&starts, &refs(&fitted), &frames, 2.0, 0.0, 0.1).unwrap();
        for t in 0..n {
            let (b, p, f) = (bilateral[t].as_ref().unwrap(), plain[t].as_ref().unwrap(), fitted[t].as_ref().unwrap());
            // Vertex 0: the jump's neighbours count for exp(-1 / 0.005) = 0.
            assert!((b[0][0] - f[0][0]).abs() < 0.02, "frame {t}: {} against {}", b[0][0], f[0][0]);
            let g = by_fit[t].as_ref().unwrap();
            assert!((g[0][0] - f[0][0]).abs() < 0.02, "frame {t}: {} against {}", g[0][0], f[0][0]);
            // Without the factor it is mixed across the jump.
            if t == 2 || t == 3 {
                assert!((p[0][0] - f[0][0]).abs() > 0.1, "frame {t}");
            }
            // The resting vertices' alternating noise is averaged down.
            let noise = b[10][2] - face[10][2];
            assert!(noise.abs() < 0.006, "frame {t}: {noise}");
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        let face = mesh(5);
        let starts = vec![face.clone(); 2];
        let fitted = vec![Some(face.clone()), Some(face[..10].to_vec())];
        assert!(smooth_corrections(&starts, &refs(&fitted), &[0, 1], 1.0, 0.0, 0.0)
            .unwrap_err()
            .contains("10 fitted vertices"));
        assert!(smooth_corrections(&starts, &refs(&fitted[..1]), &[0, 1], 1.0, 0.0, 0.0).is_err());
        let ok = vec![Some(face.clone()), Some(face.clone())];
        assert!(smooth_corrections(&starts, &refs(&ok), &[1, 1], 1.0, 0.0, 0.0).unwrap_err().contains("increasing"));
    }
}
