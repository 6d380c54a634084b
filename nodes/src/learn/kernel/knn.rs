//! Exact k-nearest-neighbour search among the frames of one sequence.
//!
//! Brute force, parallel over query rows on the caller's rayon pool. For high
//! dimension the squared distances are first screened with the Gram identity
//! `|a-b|^2 = |a|^2 + |b|^2 - 2 a.b` on mean-centred data (one faer matrix product per
//! block of rows); the best `k + margin` candidates are then re-ranked with exactly
//! computed distances. For low dimension (`dims <= DIRECT_MAX_DIMS`) distances are
//! computed exactly for every pair. Ties are broken by the smaller frame index, and a
//! frame is never its own neighbour (duplicated frames are neighbours of each other).
//! When the Gram-screened k-th and (k+1)-th distances are closer than the identity's
//! rounding can resolve, the candidates are re-ranked with exact distances.

use super::error::{param, Result};
use super::linalg::sq_dist;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::{Accum, Mat, MatRef, Par};
use rayon::prelude::*;

/// Up to this dimension all pairwise distances are computed directly.
pub const DIRECT_MAX_DIMS: usize = 16;

/// Extra candidates kept by the Gram screening for a possible exact re-ranking.
const MARGIN: usize = 6;

/// A list of (squared distance, frame) pairs.
type Candidates = Vec<(f64, usize)>;

/// Principal components used for the lower bounds of the large-sequence search.
const PROJ_DIMS: usize = 16;

fn ordered(a: &(f64, usize), b: &(f64, usize)) -> std::cmp::Ordering {
    a.0.total_cmp(&b.0).then(a.1.cmp(&b.1))
}

/// Selects the `m` smallest entries by (distance, index), sorted.
fn select(cands: &mut Vec<(f64, usize)>, m: usize) {
    if cands.len() > m {
        cands.select_nth_unstable_by(m - 1, ordered);
        cands.truncate(m);
    }
    cands.sort_by(ordered);
}

/// Up to this many frames the high-dimensional path computes the whole Gram matrix
/// (split over column chunks, see [`gram`]) and hands it to the LLE weights as well.
pub const FULL_GRAM_MAX_FRAMES: usize = 2048;

/// Number of column chunks of the full Gram matrix: fixed (not the thread count), so the
/// fixed-order reduction makes the result independent of the number of threads.
const GRAM_CHUNKS: usize = 8;

/// The Gram matrix `X X^T` of mean-centred data, with the squared row norms.
pub struct Gram {
    /// `frames x frames`, both triangles filled.
    pub g: Mat<f64>,
    /// Squared norms `g_ii` of the centred rows.
    pub norms: Vec<f64>,
}

/// Mean-centred copy of the data (row-major), computed in parallel over rows.
fn centred(data: &[f64], frames: usize, dims: usize) -> Vec<f64> {
    let mut mean = vec![0.0; dims];
    for t in 0..frames {
        for (m, v) in mean.iter_mut().zip(&data[t * dims..(t + 1) * dims]) {
            *m += v;
        }
    }
    for m in mean.iter_mut() {
        *m /= frames as f64;
    }
    let mut xc = vec![0.0; frames * dims];
    xc.par_chunks_mut(dims).enumerate().for_each(|(t, row)| {
        for ((r, v), m) in row.iter_mut().zip(&data[t * dims..(t + 1) * dims]).zip(&mean) {
            *r = v - m;
        }
    });
    xc
}

/// Full Gram matrix of mean-centred data: the data are centred once (a row-major copy),
/// then the columns are split into a fixed number of chunks whose lower-triangular
/// partial Gram matrices are computed in parallel (each by a sequential faer product on
/// a strided view of the copy) and summed in chunk order.
pub fn gram(data: &[f64], frames: usize, dims: usize) -> Gram {
    let xc = centred(data, frames, dims);
    let all = MatRef::from_row_major_slice(&xc, frames, dims);
    let chunk = dims.div_ceil(GRAM_CHUNKS).max(1);
    let parts: Vec<Mat<f64>> = (0..dims.div_ceil(chunk))
        .into_par_iter()
        .map(|c| {
            let c0 = c * chunk;
            let x = all.subcols(c0, chunk.min(dims - c0));
            let mut g = Mat::<f64>::zeros(frames, frames);
            triangular::matmul(
                g.as_mut(),
                BlockStructure::TriangularLower,
                Accum::Replace,
                x,
                BlockStructure::Rectangular,
                x.transpose(),
                BlockStructure::Rectangular,
                1.0,
                Par::Seq,
            );
            g
        })
        .collect();
    let mut g = Mat::<f64>::zeros(frames, frames);
    for p in &parts {
        for j in 0..frames {
            for i in j..frames {
                g[(i, j)] += p[(i, j)];
            }
        }
    }
    for j in 0..frames {
        for i in (j + 1)..frames {
            g[(j, i)] = g[(i, j)];
        }
    }
    let norms = (0..frames).map(|i| g[(i, i)]).collect();
    Gram { g, norms }
}

/// Picks the neighbours of row `i` from Gram-screened squared distances `dist`
/// (indexed by frame), re-ranking with exact distances when the k-th and (k+1)-th
/// candidates are closer than the Gram identity's rounding can resolve.
#[allow(clippy::too_many_arguments)]
fn pick(
    i: usize,
    dist: impl Fn(usize) -> f64,
    norms: &[f64],
    data: &[f64],
    frames: usize,
    dims: usize,
    k: usize,
    buf: &mut Vec<(f64, usize)>,
    out: &mut [usize],
) {
    buf.clear();
    buf.extend((0..frames).filter(|&j| j != i).map(|j| (dist(j), j)));
    let m = (k + MARGIN).min(frames - 1);
    select(buf, m);
    if buf.len() > k {
        let scale = norms[i] + buf[..=k].iter().map(|e| norms[e.1]).fold(0.0f64, f64::max);
        if buf[k].0 - buf[k - 1].0 <= 1e-11 * scale {
            let xi = &data[i * dims..(i + 1) * dims];
            for e in buf.iter_mut() {
                e.0 = sq_dist(xi, &data[e.1 * dims..(e.1 + 1) * dims]);
            }
            buf.sort_by(ordered);
        }
    }
    for (slot, e) in out.iter_mut().zip(buf.iter()) {
        *slot = e.1;
    }
}

/// Returns the `k` nearest neighbours of every frame (row-major `frames x k`, nearest
/// first) of the row-major `frames x dims` data.
pub fn knn(data: &[f64], frames: usize, dims: usize, k: usize) -> Result<Vec<usize>> {
    knn_with_gram(data, frames, dims, k).map(|r| r.0)
}

/// Like [`knn`], also returning the centred Gram matrix when it was computed in full
/// (high dimension and at most [`FULL_GRAM_MAX_FRAMES`] frames).
pub fn knn_with_gram(data: &[f64], frames: usize, dims: usize, k: usize) -> Result<(Vec<usize>, Option<Gram>)> {
    if k == 0 || k >= frames {
        return Err(param(format!("the number of neighbours must be in 1..{frames} (frames - 1), got {k}")));
    }
    if data.len() != frames * dims {
        return Err(param("data length is not frames x dims"));
    }
    let mut out = vec![0usize; frames * k];
    if dims <= DIRECT_MAX_DIMS {
        out.par_chunks_mut(k).enumerate().for_each(|(i, o)| {
            let xi = &data[i * dims..(i + 1) * dims];
            let mut c: Vec<(f64, usize)> =
                (0..frames).filter(|&j| j != i).map(|j| (sq_dist(xi, &data[j * dims..(j + 1) * dims]), j)).collect();
            select(&mut c, k);
            for (slot, (_, j)) in o.iter_mut().zip(c) {
                *slot = j;
            }
        });
        return Ok((out, None));
    }
    if frames <= FULL_GRAM_MAX_FRAMES {
        let gm = gram(data, frames, dims);
        {
            let (g, norms) = (&gm.g, &gm.norms);
            out.par_chunks_mut(k).enumerate().for_each_init(Vec::new, |buf, (i, o)| {
                pick(i, |j| norms[i] + norms[j] - 2.0 * g[(i, j)], norms, data, frames, dims, k, buf, o);
            });
        }
        return Ok((out, Some(gm)));
    }
    // Large sequences: exact search with lower bounds from a PCA projection.
    knn_projected(data, frames, dims, k, &mut out)?;
    Ok((out, None))
}

/// Exact kNN for many frames in high dimension. With `y_i` the coordinates of the
/// centred frame in the top principal directions and `r_i` the norm of the remainder,
/// `|x_i - x_j|^2 = |y_i - y_j|^2 + |q_i - q_j|^2 >= |y_i - y_j|^2 + (r_i - r_j)^2`:
/// the squared distance between the `(p + 1)`-vectors `z = (y, r)` is a lower bound of
/// the true one, and so is the squared difference of the first principal coordinate
/// alone. The frames are sorted by that coordinate; each query sweeps outwards from its
/// own position (nearest first coordinate first), computes the `z` bound of every frame
/// it passes and the exact distance only where the bound does not already exceed the
/// current k-th exact distance, and stops on each side once the first-coordinate gap
/// alone exceeds it. The result is exact (every bound is loosened by a rounding
/// margin); how much of the sequence a query visits depends on how well the leading
/// component spreads the data, which for an expression sequence (a curve) is well.
fn knn_projected(data: &[f64], frames: usize, dims: usize, k: usize, out: &mut [usize]) -> Result<()> {
    let xc = centred(data, frames, dims);
    let all = MatRef::from_row_major_slice(&xc, frames, dims);
    // Covariance (unnormalised) from fixed row chunks summed in order.
    let chunk = frames.div_ceil(GRAM_CHUNKS).max(1);
    let parts: Vec<Mat<f64>> = (0..frames.div_ceil(chunk))
        .into_par_iter()
        .map(|c| {
            let r0 = c * chunk;
            let x = all.subrows(r0, chunk.min(frames - r0));
            let mut g = Mat::<f64>::zeros(dims, dims);
            faer::linalg::matmul::matmul(g.as_mut(), Accum::Replace, x.transpose(), x, 1.0, Par::Seq);
            g
        })
        .collect();
    let mut cov = Mat::<f64>::zeros(dims, dims);
    for p in &parts {
        for j in 0..dims {
            for i in 0..dims {
                cov[(i, j)] += p[(i, j)];
            }
        }
    }
    let (_, vecs) = super::linalg::sym_eig(cov.as_ref(), Par::Seq)?;
    let p = PROJ_DIMS.min(dims);
    // Row-major dims x p basis, the leading direction first.
    let basis: Vec<f64> =
        (0..dims).flat_map(|a| (0..p).map(move |c| (a, c))).map(|(a, c)| vecs[(a, dims - 1 - c)]).collect();
    let zd = p + 1;
    let mut z = vec![0.0; frames * zd];
    z.par_chunks_mut(zd).enumerate().for_each(|(i, zi)| {
        let xi = &xc[i * dims..(i + 1) * dims];
        let (yi, ri) = zi.split_at_mut(p);
        for (a, &x) in xi.iter().enumerate() {
            for (v, b) in yi.iter_mut().zip(&basis[a * p..(a + 1) * p]) {
                *v += x * b;
            }
        }
        let n: f64 = super::linalg::dot(xi, xi);
        let py: f64 = yi.iter().map(|v| v * v).sum();
        ri[0] = (n - py).max(0.0).sqrt();
    });
    let norms: Vec<f64> = xc.par_chunks(dims).map(|r| super::linalg::dot(r, r)).collect();
    let max_norm = norms.iter().cloned().fold(0.0f64, f64::max);
    // Sort by the leading coordinate (ties by index); keep the bound vectors in that order.
    let mut order: Vec<usize> = (0..frames).collect();
    order.sort_by(|&a, &b| z[a * zd].total_cmp(&z[b * zd]).then(a.cmp(&b)));
    let mut pos = vec![0usize; frames];
    for (q, &i) in order.iter().enumerate() {
        pos[i] = q;
    }
    let zs: Vec<f64> = order.iter().flat_map(|&i| z[i * zd..(i + 1) * zd].iter().copied()).collect();
    out.par_chunks_mut(k).enumerate().for_each_init(Vec::new, |best: &mut Candidates, (i, o)| {
        let q = pos[i];
        let zi = &zs[q * zd..(q + 1) * zd];
        let margin = 1e-10 * (norms[i] + max_norm);
        let xi = &data[i * dims..(i + 1) * dims];
        best.clear();
        let kth = |best: &Candidates| if best.len() >= k { best[k - 1].0 } else { f64::INFINITY };
        // Next unvisited positions below and above the query.
        let (mut lo, mut hi) = (q, q + 1);
        let (mut lo_open, mut hi_open) = (q > 0, q + 1 < frames);
        while lo_open || hi_open {
            let gap = |c: usize| {
                let d = zs[c * zd] - zi[0];
                d * d
            };
            // Take the side whose next frame is nearer in the leading coordinate.
            let take_lo = match (lo_open, hi_open) {
                (true, true) => gap(lo - 1) <= gap(hi),
                (l, _) => l,
            };
            let c = if take_lo { lo - 1 } else { hi };
            let limit = kth(best);
            if gap(c) - margin > limit {
                // Every further frame on this side is farther in that coordinate alone.
                if take_lo {
                    lo_open = false;
                } else {
                    hi_open = false;
                }
                continue;
            }
            if take_lo {
                lo -= 1;
                lo_open = lo > 0;
            } else {
                hi += 1;
                hi_open = hi < frames;
            }
            if sq_dist(zi, &zs[c * zd..(c + 1) * zd]) - margin > limit {
                continue;
            }
            let j = order[c];
            let d = sq_dist(xi, &data[j * dims..(j + 1) * dims]);
            let at = best.partition_point(|b| ordered(b, &(d, j)) == std::cmp::Ordering::Less);
            if at < k {
                best.insert(at, (d, j));
                best.truncate(k);
            }
        }
        for (slot, e) in o.iter_mut().zip(best.iter()) {
            *slot = e.1;
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(data: &[f64], frames: usize, dims: usize, k: usize) -> Vec<usize> {
        let mut out = Vec::new();
        for i in 0..frames {
            let mut c: Vec<(f64, usize)> = (0..frames)
                .filter(|&j| j != i)
                .map(|j| {
                    let d: f64 = (0..dims).map(|a| (data[i * dims + a] - data[j * dims + a]).powi(2)).sum();
                    (d, j)
                })
                .collect();
            c.sort_by(ordered);
            out.extend(c[..k].iter().map(|e| e.1));
        }
        out
    }

    fn data(frames: usize, dims: usize) -> Vec<f64> {
        (0..frames * dims)
            .map(|i| {
                let (t, a) = (i / dims, i % dims);
                (0.37 * t as f64 + 1.3 * a as f64).sin() * 5.0 + 100.0 + (t * a % 7) as f64 * 0.01
            })
            .collect()
    }

    #[test]
    fn matches_reference_low_and_high_dim() {
        for &(frames, dims) in &[(60, 3), (70, 40), (50, 600), (2100, 20), (2100, 45)] {
            let d = data(frames, dims);
            assert_eq!(knn(&d, frames, dims, 7).unwrap(), reference(&d, frames, dims, 7));
        }
    }

    #[test]
    fn projected_search_is_exact_on_unstructured_and_duplicated_data() {
        // Pseudo-random points (no low-dimensional structure, so the sweep visits much
        // of the sequence), with every 50th frame duplicated to exercise exact ties.
        let (frames, dims) = (2200, 24);
        let mut x = Lcg(7);
        let mut d: Vec<f64> = (0..frames * dims).map(|_| x.next()).collect();
        for t in (50..frames).step_by(50) {
            let (a, b) = d.split_at_mut(t * dims);
            b[..dims].copy_from_slice(&a[(t - 50) * dims..(t - 49) * dims]);
        }
        assert_eq!(knn(&d, frames, dims, 9).unwrap(), reference(&d, frames, dims, 9));
    }

    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    #[test]
    fn ties_break_by_index_and_self_excluded() {
        // Four identical points and one far away: neighbours of point 0 are 1, 2, 3.
        let d = vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0, 5.0];
        let n = knn(&d, 5, 2, 3).unwrap();
        assert_eq!(&n[0..3], &[1, 2, 3]);
        assert_eq!(&n[3..6], &[0, 2, 3]);
        assert!(knn(&d, 5, 2, 5).is_err());
    }
}
#[cfg(test)]
mod gram_tests {
    use super::*;

    #[test]
    fn gram_matches_direct_products() {
        let (frames, dims) = (37, 45);
        let d: Vec<f64> = (0..frames * dims).map(|i| ((i * 7 % 19) as f64 * 0.3).sin()).collect();
        let gm = gram(&d, frames, dims);
        let xc = centred(&d, frames, dims);
        let mut worst = 0.0f64;
        for i in 0..frames {
            for j in 0..frames {
                let v: f64 = (0..dims).map(|a| xc[i * dims + a] * xc[j * dims + a]).sum();
                worst = worst.max((gm.g[(i, j)] - v).abs());
            }
        }
        assert!(worst < 1e-12, "gram error {worst}");
    }
}
