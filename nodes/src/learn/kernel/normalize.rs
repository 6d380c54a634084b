//! Per-frame normalisation of a tracked mesh sequence (paper §5.2).
//!
//! Layout: a sequence is `frames x dims`, row-major, `dims = 3 x nodes`, each row
//! `x0 y0 z0 x1 y1 z1 ...`. The base geometry is frame 0. For every frame `t` the
//! centroid `c_t` (mean of all its nodes) is subtracted and the result divided by the
//! base face size `s`, defined as the RMS distance of the base frame's nodes from the
//! base centroid, `s = sqrt(mean_v |p_0v - c_0|^2)`. (The RMS radius is used rather than
//! the bounding-box diagonal because it depends smoothly on every node and is not
//! dominated by a few outliers at the mesh border.)
//!
//! Outputs: the normalised global positions `q_t = (p_t - c_t) / s` (for §5.1 morphing),
//! the displacements `q_t - q_0` from the normalised base (for §5.2 transfer), the scale
//! `s` and the centroids, so that `p_t = s q_t + c_t` undoes the operation.

use super::error::{check_finite, degenerate, param, LearnError, Result};

/// Result of [`normalize`]. All matrices are row-major `frames x dims`.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalized {
    /// Number of frames.
    pub frames: usize,
    /// Number of values per frame (`3 x nodes`).
    pub dims: usize,
    /// Normalised global positions `(p_t - c_t) / s`.
    pub positions: Vec<f64>,
    /// Displacements from the normalised base, `q_t - q_0` (row 0 is zero).
    pub displacements: Vec<f64>,
    /// Base face size `s` (RMS distance of the base nodes from their centroid), in the
    /// input's length unit.
    pub scale: f64,
    /// Per-frame centroids, row-major `frames x 3`.
    pub centroids: Vec<f64>,
}

/// Mean of the nodes of one frame (`x0 y0 z0 x1 ...`).
pub fn centroid(row: &[f64]) -> [f64; 3] {
    let n = (row.len() / 3).max(1) as f64;
    let mut c = [0.0f64; 3];
    for p in row.chunks_exact(3) {
        for a in 0..3 {
            c[a] += p[a];
        }
    }
    c.map(|x| x / n)
}

/// The face size of one frame: RMS distance of its nodes from `centroid`.
pub fn rms_size(row: &[f64], centroid: [f64; 3]) -> f64 {
    let n = (row.len() / 3).max(1) as f64;
    let mut ss = 0.0;
    for p in row.chunks_exact(3) {
        for a in 0..3 {
            let d = p[a] - centroid[a];
            ss += d * d;
        }
    }
    (ss / n).sqrt()
}

/// Normalises a sequence (see the module documentation for the definitions).
///
/// Errors: wrong buffer length, `dims` not a positive multiple of 3, no frames,
/// non-finite values, or a base frame whose nodes all coincide (zero face size).
pub fn normalize(data: &[f64], frames: usize, dims: usize) -> Result<Normalized> {
    if dims == 0 || !dims.is_multiple_of(3) {
        return Err(param(format!("a frame must hold 3 x nodes values, got {dims} values per frame")));
    }
    if frames == 0 {
        return Err(param("the sequence has no frames"));
    }
    if data.len() != frames * dims {
        return Err(LearnError::Shape {
            what: "sequence buffer (frames x dims)".into(),
            expected: frames * dims,
            got: data.len(),
        });
    }
    check_finite("the sequence", data)?;
    let nodes = dims / 3;
    let mut centroids = vec![0.0; frames * 3];
    for t in 0..frames {
        centroids[3 * t..3 * t + 3].copy_from_slice(&centroid(&data[t * dims..(t + 1) * dims]));
    }
    let scale = rms_size(&data[0..dims], [centroids[0], centroids[1], centroids[2]]);
    if !(scale > 0.0) || !scale.is_finite() {
        return Err(degenerate("the base frame (frame 0) has zero size: all its nodes coincide"));
    }
    let inv = 1.0 / scale;
    let mut positions = vec![0.0; frames * dims];
    for t in 0..frames {
        for v in 0..nodes {
            for a in 0..3 {
                let k = t * dims + 3 * v + a;
                positions[k] = (data[k] - centroids[3 * t + a]) * inv;
            }
        }
    }
    let mut displacements = vec![0.0; frames * dims];
    for t in 0..frames {
        for j in 0..dims {
            displacements[t * dims + j] = positions[t * dims + j] - positions[j];
        }
    }
    Ok(Normalized { frames, dims, positions, displacements, scale, centroids })
}

/// Undoes [`normalize`] on normalised positions: `p_t = scale * q_t + c_t`.
/// `centroids` is row-major `frames x 3` (one per row of `positions`).
pub fn denormalize(positions: &[f64], frames: usize, dims: usize, scale: f64, centroids: &[f64]) -> Result<Vec<f64>> {
    if dims == 0 || !dims.is_multiple_of(3) {
        return Err(param(format!("a frame must hold 3 x nodes values, got {dims}")));
    }
    if positions.len() != frames * dims {
        return Err(LearnError::Shape {
            what: "normalised positions".into(),
            expected: frames * dims,
            got: positions.len(),
        });
    }
    if centroids.len() != frames * 3 {
        return Err(LearnError::Shape {
            what: "centroids (frames x 3)".into(),
            expected: frames * 3,
            got: centroids.len(),
        });
    }
    if !(scale > 0.0) || !scale.is_finite() {
        return Err(param(format!("scale must be positive and finite, got {scale}")));
    }
    check_finite("the normalised positions", positions)?;
    check_finite("the centroids", centroids)?;
    let nodes = dims / 3;
    let mut out = vec![0.0; frames * dims];
    for t in 0..frames {
        for v in 0..nodes {
            for a in 0..3 {
                let k = t * dims + 3 * v + a;
                out[k] = positions[k] * scale + centroids[3 * t + a];
            }
        }
    }
    Ok(out)
}

/// A rotation matrix, row-major.
pub type Rotation = [[f64; 3]; 3];

/// The identity rotation.
pub const IDENTITY: Rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// Removes each frame's rigid head rotation before [`normalize`]: frame `t`'s rotation
/// `R_t` is the least-squares one (Kabsch) carrying the base frame's nodes, about their
/// centroid, onto frame `t`'s, about its own; the frame is replaced by
/// `c_t + R_t^T (p_t - c_t)`. Returns the de-rotated sequence and every `R_t`, so that
/// `p_t = c_t + R_t (p'_t - c_t)` puts the rotation back. The rotation is estimated
/// over all nodes, so an expression that moves many nodes one way biases it a little.
pub fn remove_rotation(data: &[f64], frames: usize, dims: usize) -> Result<(Vec<f64>, Vec<Rotation>)> {
    use crate::register::kernel::rigid::{procrustes, ScaleMode};
    if dims == 0 || !dims.is_multiple_of(3) || data.len() != frames * dims {
        return Err(param(format!("a sequence of {frames} frames of {dims} values cannot hold {} values", data.len())));
    }
    check_finite("the sequence", data)?;
    let pts = |t: usize| -> Vec<[f64; 3]> {
        data[t * dims..(t + 1) * dims].chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    };
    let base = pts(0);
    let mut out = Vec::with_capacity(data.len());
    let mut rots = Vec::with_capacity(frames);
    for t in 0..frames {
        let cur = pts(t);
        let r = if t == 0 {
            IDENTITY
        } else {
            let sim = procrustes(&base, &cur, ScaleMode::Fixed)
                .map_err(|e| degenerate(format!("frame {t}: the rigid rotation cannot be estimated: {e}")))?;
            let m = sim.rotation;
            [[m[(0, 0)], m[(0, 1)], m[(0, 2)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)]]]
        };
        let c = centroid(&data[t * dims..(t + 1) * dims]);
        for p in &cur {
            let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
            for a in 0..3 {
                out.push(c[a] + r[0][a] * d[0] + r[1][a] * d[1] + r[2][a] * d[2]);
            }
        }
        rots.push(r);
    }
    Ok((out, rots))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(frames: usize, nodes: usize) -> Vec<f64> {
        let mut d = Vec::new();
        for t in 0..frames {
            for v in 0..nodes {
                let a = v as f64 * 0.7;
                d.push(10.0 + 30.0 * a.cos() + 0.5 * t as f64);
                d.push(-5.0 + 40.0 * a.sin() + 0.1 * (t * v) as f64 / nodes as f64);
                d.push(200.0 + 3.0 * (a * 3.0).sin() - 0.2 * t as f64);
            }
        }
        d
    }

    #[test]
    fn round_trip_and_unit_base_size() {
        let (frames, nodes) = (7, 40);
        let d = sample(frames, nodes);
        let n = normalize(&d, frames, 3 * nodes).unwrap();
        let back = denormalize(&n.positions, frames, 3 * nodes, n.scale, &n.centroids).unwrap();
        let max_abs = d.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (a, b) in d.iter().zip(&back) {
            assert!((a - b).abs() <= 1e-13 * max_abs);
        }
        // Normalised base: centroid zero, RMS radius one.
        let base = &n.positions[..3 * nodes];
        let mut c = [0.0; 3];
        let mut ss = 0.0;
        for v in 0..nodes {
            for a in 0..3 {
                c[a] += base[3 * v + a];
                ss += base[3 * v + a] * base[3 * v + a];
            }
        }
        for ca in c {
            assert!(ca.abs() < 1e-12);
        }
        assert!(((ss / nodes as f64).sqrt() - 1.0).abs() < 1e-12);
        // Every frame is centred, and displacement row 0 vanishes.
        for t in 0..frames {
            for a in 0..3 {
                let s: f64 = (0..nodes).map(|v| n.positions[t * 3 * nodes + 3 * v + a]).sum();
                assert!(s.abs() < 1e-11);
            }
        }
        assert!(n.displacements[..3 * nodes].iter().all(|v| *v == 0.0));
    }

    #[test]
    fn invariant_to_translation_and_scale() {
        let (frames, nodes) = (4, 25);
        let d = sample(frames, nodes);
        let d2: Vec<f64> = d.iter().enumerate().map(|(i, v)| 3.0 * v + [1.0, -7.0, 2.5][i % 3]).collect();
        let a = normalize(&d, frames, 3 * nodes).unwrap();
        let b = normalize(&d2, frames, 3 * nodes).unwrap();
        assert!((b.scale / a.scale - 3.0).abs() < 1e-12);
        for (x, y) in a.positions.iter().zip(&b.positions) {
            assert!((x - y).abs() < 1e-12);
        }
    }

    #[test]
    fn rejects_bad_input() {
        assert!(normalize(&[1.0; 6], 2, 4).is_err());
        assert!(normalize(&[1.0; 5], 2, 3).is_err());
        assert!(normalize(&[1.0; 6], 2, 3).is_err()); // single node: zero size
        assert!(normalize(&[f64::NAN, 0.0, 0.0, 1.0, 1.0, 1.0], 1, 6).is_err());
    }

    #[test]
    fn rigid_rotation_is_removed_and_can_be_put_back() {
        let (frames, nodes) = (5, 30);
        let base = sample(1, nodes);
        let mut d = Vec::new();
        let mut want = Vec::new();
        for t in 0..frames {
            let th = 0.02 * t as f64;
            let r = [[th.cos(), -th.sin(), 0.0], [th.sin(), th.cos(), 0.0], [0.0, 0.0, 1.0]];
            want.push(r);
            for v in 0..nodes {
                let p = [base[3 * v], base[3 * v + 1], base[3 * v + 2]];
                for row in &r {
                    d.push(row[0] * p[0] + row[1] * p[1] + row[2] * p[2] + 3.0 * t as f64);
                }
            }
        }
        let (flat, rots) = remove_rotation(&d, frames, 3 * nodes).unwrap();
        let n = normalize(&flat, frames, 3 * nodes).unwrap();
        // A rigidly moving face has no expression left.
        assert!(n.displacements.iter().all(|x| x.abs() < 1e-12), "displacements remain");
        for (r, w) in rots.iter().zip(&want) {
            for a in 0..3 {
                for b in 0..3 {
                    assert!((r[a][b] - w[a][b]).abs() < 1e-12);
                }
            }
        }
    }
}
