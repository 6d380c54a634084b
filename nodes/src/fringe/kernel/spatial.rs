//! Quality-guided spatial phase unwrapping after Herráez, Burton, Lalor and Gdeisat,
//! "Fast two-dimensional phase-unwrapping algorithm based on sorting by reliability
//! following a noncontinuous path", Applied Optics 41(35), 2002.
//!
//! Reliability of a pixel is the sum of the squared wrapped second differences in the
//! horizontal, vertical and both diagonal directions (the paper's D^2; smaller is more
//! reliable). Pixels on the image border, or with any masked pixel among their eight
//! neighbours, get the fixed value [`UNRELIABLE`] (scikit-image's implementation gives
//! them 9999999 plus a random number; a constant keeps us deterministic). Every edge
//! between two valid 4-neighbours gets the sum of its pixels' values; edges are visited
//! in increasing order (a stable radix sort, so ties are broken by edge index) and each
//! edge merges the groups of its pixels with the relative multiple of 2 pi that makes
//! the phase difference across the edge lie in [-pi, pi]. Groups are kept in a
//! union-find forest whose links carry the relative fringe order (Kruskal's algorithm:
//! the merging edges form a minimum spanning tree of the reliability-weighted pixel
//! graph), with linking by index and path halving, instead of the paper's linked lists
//! of groups: the merges, and hence the result up to one constant per connected group,
//! are the same.
//!
//! The result is an integer fringe order per pixel relative to its group, so that the
//! unwrapped phase is `phase + 2 pi order` exactly.

use rayon::prelude::*;

use super::error::DecodeError;
use super::phase::check_raster;

/// Reliability value of border pixels and pixels next to the mask.
pub const UNRELIABLE: f32 = 1.0e7;

/// Label of a pixel that belongs to no group (masked, or its group was dropped).
pub const NO_GROUP: u32 = u32::MAX;

/// Parameters of the spatial unwrapper.
#[derive(Clone, Debug, PartialEq)]
pub struct SpatialParams {
    /// Groups with fewer pixels than this are dropped (their pixels get [`NO_GROUP`]).
    /// Default 50: islands that small are usually specks between holes and carry too
    /// little phase to be given an absolute order reliably.
    pub min_group_size: usize,
    /// Pixels with a wrapped phase step larger than this (radians, absolute) to any
    /// valid 4-neighbour are masked before unwrapping. Default 2.0: a fringe
    /// compressed to about three pixels per period (grazing incidence at silhouettes)
    /// is where single-set unwrapping aliases; ordinary surfaces step 0.4-1.3 rad per
    /// pixel with the default rig. Any value >= pi disables the test (plain Herráez).
    pub max_phase_step: f32,
    /// Precision of the reliability sort: edges are ordered by the top `key_bits` bits
    /// of their `f32` reliability (1..=32), ties in raster order. Default 24 (relative
    /// resolution 2^-15, two radix passes): indistinguishable from a full sort. Lower
    /// values (e.g. 12: one pass, about 9 % bins) are faster and differ from the exact
    /// order only among edges of nearly equal reliability.
    pub key_bits: u32,
}

impl Default for SpatialParams {
    fn default() -> Self {
        SpatialParams { min_group_size: 50, max_phase_step: 2.0, key_bits: 24 }
    }
}

/// The pixels that take part: valid in `mask`, finite, and without a wrapped phase
/// step above `limit` to a valid 4-neighbour (see [`SpatialParams::max_phase_step`]).
/// Rows in parallel.
fn usable(phase: &[f32], mask: &[bool], w: usize, h: usize, limit: f32) -> Vec<bool> {
    let ok = |q: usize| mask[q] && phase[q].is_finite();
    let check = limit < std::f32::consts::PI;
    let mut out = vec![false; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(j, row)| {
        for (i, o) in row.iter_mut().enumerate() {
            let p = j * w + i;
            if !ok(p) {
                continue;
            }
            if check {
                let c = phase[p];
                let big = |q: usize| ok(q) && wrap(phase[q] - c).abs() > limit;
                if (i > 0 && big(p - 1))
                    || (i + 1 < w && big(p + 1))
                    || (j > 0 && big(p - w))
                    || (j + 1 < h && big(p + w))
                {
                    continue;
                }
            }
            *o = true;
        }
    });
    out
}

/// Output of the spatial unwrapper.
#[derive(Clone, Debug, PartialEq)]
pub struct Groups {
    pub width: usize,
    pub height: usize,
    /// Fringe order of each pixel relative to its group (0 for pixels without group).
    pub order: Vec<i32>,
    /// Group of each pixel, `0..sizes.len()`, or [`NO_GROUP`]. Groups are numbered in
    /// the raster order of their first pixel.
    pub label: Vec<u32>,
    /// Pixel count of each group.
    pub sizes: Vec<u32>,
}

impl Groups {
    /// Unwrapped phase `phase + 2 pi order` (0 outside groups), for comparisons.
    pub fn unwrapped(&self, phase: &[f32]) -> Vec<f32> {
        phase
            .iter()
            .zip(&self.order)
            .zip(&self.label)
            .map(
                |((&p, &k), &l)| {
                    if l == NO_GROUP {
                        0.0
                    } else {
                        (p as f64 + std::f64::consts::TAU * k as f64) as f32
                    }
                },
            )
            .collect()
    }
}

#[inline]
fn wrap(d: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    if d > PI {
        d - TAU
    } else if d < -PI {
        d + TAU
    } else {
        d
    }
}

/// Number of 2 pi to add to `b` so that it is within pi of `a` (both wrapped).
#[inline]
fn jump(a: f32, b: f32) -> i32 {
    let d = a - b;
    if d > std::f32::consts::PI {
        1
    } else if d < -std::f32::consts::PI {
        -1
    } else {
        0
    }
}

/// Pixel reliabilities (Herráez's D^2), rows in parallel.
fn reliability(phase: &[f32], mask: &[bool], w: usize, h: usize) -> Vec<f32> {
    let mut rel = vec![UNRELIABLE; w * h];
    if w < 3 || h < 3 {
        return rel;
    }
    rel.par_chunks_mut(w).enumerate().skip(1).take(h - 2).for_each(|(j, row)| {
        for (i, out) in row.iter_mut().enumerate().take(w - 1).skip(1) {
            let p = j * w + i;
            let all = mask[p - w - 1]
                & mask[p - w]
                & mask[p - w + 1]
                & mask[p - 1]
                & mask[p]
                & mask[p + 1]
                & mask[p + w - 1]
                & mask[p + w]
                & mask[p + w + 1];
            if !all {
                continue;
            }
            let c = phase[p];
            let hd = wrap(phase[p - 1] - c) - wrap(c - phase[p + 1]);
            let vd = wrap(phase[p - w] - c) - wrap(c - phase[p + w]);
            let d1 = wrap(phase[p - w - 1] - c) - wrap(c - phase[p + w + 1]);
            let d2 = wrap(phase[p - w + 1] - c) - wrap(c - phase[p + w - 1]);
            *out = hd * hd + vd * vd + d1 * d1 + d2 * d2;
        }
    });
    rel
}

/// Stable LSD radix sort of `(key << 32) | id` words by the top `key_bits` bits of the
/// 32-bit key, in passes of at most 12 bits. The keys are non-negative `f32` bit
/// patterns, so sorting by their top bits orders by value to a relative resolution of
/// `2^-(key_bits - 9)`; closer keys keep edge-index (raster) order.
fn radix_sort_by_key(items: &mut Vec<u64>, key_bits: u32) {
    let key_bits = key_bits.clamp(1, 32);
    // Digits from the lowest sorted bit up, at most 12 bits each (8- and 11-bit digits
    // measured no faster here).
    const DIGIT: u32 = 12;
    let mut digits: Vec<(u32, u32)> = Vec::new();
    let mut lo = 32 - key_bits;
    while lo < 32 {
        let bits = (32 - lo).min(DIGIT);
        digits.push((32 + lo, bits));
        lo += bits;
    }
    // All histograms in one read of the items.
    let mut counts: Vec<Vec<usize>> = digits.iter().map(|&(_, bits)| vec![0usize; 1 << bits]).collect();
    for &x in items.iter() {
        for (c, &(shift, bits)) in counts.iter_mut().zip(&digits) {
            c[((x >> shift) as usize) & ((1 << bits) - 1)] += 1;
        }
    }
    let mut tmp = vec![0u64; items.len()];
    for (count, &(shift, bits)) in counts.iter_mut().zip(&digits) {
        // Skip passes where every key has the same digit.
        if count.contains(&items.len()) {
            continue;
        }
        let mask = (1usize << bits) - 1;
        let mut sum = 0;
        for c in count.iter_mut() {
            let t = *c;
            *c = sum;
            sum += t;
        }
        for &x in items.iter() {
            let d = ((x >> shift) as usize) & mask;
            tmp[count[d]] = x;
            count[d] += 1;
        }
        std::mem::swap(items, &mut tmp);
    }
}

/// Root of `x` and the fringe order of `x` relative to it, in a forest of packed
/// `(parent << 32) | order-relative-to-parent` nodes, with path halving (each visited
/// node is relinked to its grandparent, its order updated accordingly).
#[inline]
fn find_weighted(node: &mut [u64], mut x: u32) -> (u32, i32) {
    let mut acc = 0i32;
    loop {
        let nx = node[x as usize];
        let p = (nx >> 32) as u32;
        if p == x {
            return (x, acc);
        }
        let np = node[p as usize];
        let g = (np >> 32) as u32;
        let ox = nx as u32 as i32;
        if g == p {
            return (p, acc + ox);
        }
        let op = np as u32 as i32;
        let o = ox + op;
        node[x as usize] = ((g as u64) << 32) | (o as u32 as u64);
        acc += o;
        x = g;
    }
}

/// Root of `x` and the fringe order of `x` relative to it, without modifying the
/// forest (same result as [`find_weighted`]).
#[inline]
fn find_root(node: &[u64], mut x: u32) -> (u32, i32) {
    let mut acc = 0i32;
    loop {
        let nx = node[x as usize];
        let p = (nx >> 32) as u32;
        if p == x {
            return (x, acc);
        }
        acc += nx as u32 as i32;
        x = p;
    }
}

/// Asks the cache for `node[i]` ahead of its use; no effect on any result.
#[inline(always)]
fn prefetch(node: &[u64], i: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        // SAFETY: a prefetch is a hint only: it never faults, for any address, and
        // reads nothing into the program. SSE is part of the x86_64 baseline.
        unsafe { _mm_prefetch::<_MM_HINT_T0>(node.as_ptr().wrapping_add(i) as *const i8) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (node, i);
}

/// Unwraps a wrapped phase map (values in [-pi, pi]) over the valid pixels of `mask`.
///
/// Runs the per-pixel passes (mask, reliability, edge list, final labels) on the caller's
/// rayon pool; sorting and merging are sequential. The output is identical for any thread count.
pub fn unwrap_spatial(
    phase: &[f32],
    mask: &[bool],
    width: usize,
    height: usize,
    params: &SpatialParams,
) -> Result<Groups, DecodeError> {
    check_raster("wrapped phase", phase.len(), width, height)?;
    check_raster("mask", mask.len(), width, height)?;
    let n = width * height;
    if n > u32::MAX as usize / 2 {
        return Err(DecodeError::BadConfig("image too large to unwrap".into()));
    }
    if n == 0 {
        return Ok(Groups { width, height, order: Vec::new(), label: Vec::new(), sizes: Vec::new() });
    }
    // A NaN phase would poison the ordering: treat it as masked.
    let clean = usable(phase, mask, width, height, params.max_phase_step);
    let mask = &clean[..];
    let rel = reliability(phase, mask, width, height);

    // Edges: id = 2 p (to the right) or 2 p + 1 (downwards), in raster order; rows in
    // parallel, each writing its own slice of the list. When the sort looks at no more
    // than 30 key bits, the two lowest bits of the key (ignored by the sort) carry the
    // edge's relative order plus one, so the merge loop need not read the phase.
    let key_bits = params.key_bits.clamp(1, 32);
    let packed = key_bits <= 30;
    let edge_ok = |p: usize, i: usize, j: usize| -> (bool, bool) {
        if !mask[p] {
            return (false, false);
        }
        (i + 1 < width && mask[p + 1], j + 1 < height && mask[p + width])
    };
    let counts: Vec<usize> = (0..height)
        .into_par_iter()
        .map(|j| {
            (0..width)
                .map(|i| {
                    let (r, d) = edge_ok(j * width + i, i, j);
                    r as usize + d as usize
                })
                .sum()
        })
        .collect();
    let mut edges = vec![0u64; counts.iter().sum()];
    {
        let mut slices: Vec<(usize, &mut [u64])> = Vec::with_capacity(height);
        let mut rest = &mut edges[..];
        for (j, &c) in counts.iter().enumerate() {
            let (head, tail) = rest.split_at_mut(c);
            slices.push((j, head));
            rest = tail;
        }
        let edge = |p: usize, q: usize, id: usize| -> u64 {
            let mut key = (rel[p] + rel[q]).to_bits();
            if packed {
                key = (key & !3) | (jump(phase[p], phase[q]) + 1) as u32;
            }
            ((key as u64) << 32) | id as u64
        };
        slices.into_par_iter().for_each(|(j, out)| {
            let mut k = 0;
            for i in 0..width {
                let p = j * width + i;
                let (r, d) = edge_ok(p, i, j);
                if r {
                    out[k] = edge(p, p + 1, 2 * p);
                    k += 1;
                }
                if d {
                    out[k] = edge(p, p + width, 2 * p + 1);
                    k += 1;
                }
            }
        });
    }
    radix_sort_by_key(&mut edges, key_bits);

    // Kruskal over the sorted edges (Herráez's group merges are exactly its merges):
    // a union-find forest whose links carry the fringe order of a node relative to its
    // parent, packed as (parent << 32 | order as u32) so one access reads both. The
    // loop is bound by the latency of random accesses to the forest: the nodes of the
    // edge a few places ahead are prefetched.
    const AHEAD: usize = 12;
    let mut node: Vec<u64> = (0..n as u64).map(|p| p << 32).collect();
    let mut size: Vec<u32> = vec![1; n];
    let ends = |e: u64| -> (u32, u32) {
        let id = (e & 0xffff_ffff) as u32;
        let a = id >> 1;
        (a, if id & 1 == 0 { a + 1 } else { a + width as u32 })
    };
    for (i, &e) in edges.iter().enumerate() {
        if let Some(&f) = edges.get(i + AHEAD) {
            let (fa, fb) = ends(f);
            prefetch(&node, fa as usize);
            prefetch(&node, fb as usize);
        }
        let (a, b) = ends(e);
        let (ra, ka) = find_weighted(&mut node, a);
        let (rb, kb) = find_weighted(&mut node, b);
        if ra == rb {
            continue;
        }
        let j = if packed { ((e >> 32) & 3) as i32 - 1 } else { jump(phase[a as usize], phase[b as usize]) };
        // Order that puts b's root next to a: U(b) - U(a) in [-pi, pi].
        let m = ka - kb + j;
        // Link the smaller tree under the larger (ties by index): deterministic and
        // shallow, with path halving.
        let (sa, sb) = (size[ra as usize], size[rb as usize]);
        if sb < sa || (sb == sa && rb < ra) {
            size[ra as usize] = sa + sb;
            node[rb as usize] = ((ra as u64) << 32) | (m as u32 as u64);
        } else {
            size[rb as usize] = sa + sb;
            node[ra as usize] = ((rb as u64) << 32) | ((-m) as u32 as u64);
        }
    }
    drop(edges);

    // Root and order relative to it of every pixel (rows in parallel, read-only walks:
    // the result is that of the sequential finds), then labels in raster order of each
    // group's first pixel.
    let mut order = vec![0i32; n];
    let mut label = vec![NO_GROUP; n];
    order.par_chunks_mut(width).zip(label.par_chunks_mut(width)).enumerate().for_each(|(j, (o, l))| {
        for i in 0..width {
            let p = j * width + i;
            if mask[p] {
                let (r, k) = find_root(&node, p as u32);
                l[i] = r;
                o[i] = k;
            }
        }
    });
    drop(node);
    let mut root_label = vec![NO_GROUP; n];
    let mut all_sizes: Vec<u32> = Vec::new();
    for l in label.iter_mut() {
        if *l == NO_GROUP {
            continue;
        }
        let g = &mut root_label[*l as usize];
        if *g == NO_GROUP {
            *g = all_sizes.len() as u32;
            all_sizes.push(0);
        }
        all_sizes[*g as usize] += 1;
        *l = *g;
    }
    // Drop small groups and renumber the rest (raster order of their seeds is kept).
    let mut remap = vec![NO_GROUP; all_sizes.len()];
    let mut sizes: Vec<u32> = Vec::new();
    for (g, &c) in all_sizes.iter().enumerate() {
        if c as usize >= params.min_group_size {
            remap[g] = sizes.len() as u32;
            sizes.push(c);
        }
    }
    for (l, o) in label.iter_mut().zip(order.iter_mut()) {
        if *l != NO_GROUP {
            *l = remap[*l as usize];
            if *l == NO_GROUP {
                *o = 0;
            }
        }
    }
    Ok(Groups { width, height, order, label, sizes })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn wrap64(x: f64) -> f64 {
        (x + PI).rem_euclid(2.0 * PI) - PI
    }

    /// Smooth phase surface (a tilted bump) of several tens of radians, with holes.
    fn surface(w: usize, h: usize) -> (Vec<f64>, Vec<bool>) {
        let mut t = vec![0.0; w * h];
        let mut m = vec![true; w * h];
        for j in 0..h {
            for i in 0..w {
                let (x, y) = (i as f64, j as f64);
                t[j * w + i] = 0.45 * x + 0.1 * y + 8.0 * (-((x - 40.0).powi(2) + (y - 30.0).powi(2)) / 300.0).exp();
                let hole1 = (x - 20.0).powi(2) + (y - 20.0).powi(2) < 36.0;
                let hole2 = (50.0..56.0).contains(&x) && (10.0..50.0).contains(&y);
                if hole1 || hole2 {
                    m[j * w + i] = false;
                }
            }
        }
        (t, m)
    }

    #[test]
    fn recovers_smooth_phase_up_to_constant_with_holes() {
        let (w, h) = (80, 60);
        let (t, m) = surface(w, h);
        let wrapped: Vec<f32> = t.iter().map(|&x| wrap64(x) as f32).collect();
        let g = unwrap_spatial(&wrapped, &m, w, h, &SpatialParams::default()).unwrap();
        assert_eq!(g.sizes.len(), 1);
        let un = g.unwrapped(&wrapped);
        let p0 = m.iter().position(|&v| v).unwrap();
        let c = t[p0] - un[p0] as f64;
        let k = (c / (2.0 * PI)).round();
        assert!((c - 2.0 * PI * k).abs() < 1e-4);
        for p in 0..w * h {
            if m[p] {
                assert!((un[p] as f64 + c - t[p]).abs() < 1e-4, "pixel {p}");
            } else {
                assert_eq!(g.label[p], NO_GROUP);
            }
        }
    }

    #[test]
    fn full_precision_keys_and_thread_counts_give_the_same_groups() {
        // key_bits above 30 leaves no spare key bits for the edge's relative order, so
        // the merge loop reads the phase instead; on a noise-free surface every
        // spanning tree gives the same unwrapping.
        let (w, h) = (80, 60);
        let (t, m) = surface(w, h);
        let wrapped: Vec<f32> = t.iter().map(|&x| wrap64(x) as f32).collect();
        let run = |threads: usize, key_bits: u32| {
            let p = SpatialParams { key_bits, ..SpatialParams::default() };
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| unwrap_spatial(&wrapped, &m, w, h, &p).unwrap())
        };
        let a = run(1, 24);
        assert_eq!(a, run(3, 24));
        assert_eq!(a, run(2, 32));
        assert_eq!(run(1, 32), run(3, 32));
    }

    #[test]
    fn separate_components_get_separate_groups_and_small_ones_drop() {
        let (w, h) = (30, 10);
        let mut m = vec![true; w * h];
        for j in 0..h {
            m[j * w + 10] = false; // wall between columns 0..10 and 11..30
            m[j * w + 25] = false;
        }
        let t: Vec<f32> = (0..w * h).map(|p| wrap64(0.9 * (p % w) as f64) as f32).collect();
        let g =
            unwrap_spatial(&t, &m, w, h, &SpatialParams { min_group_size: 45, ..SpatialParams::default() }).unwrap();
        // Groups: cols 0..10 (100 px), 11..25 (140 px), 26..30 (40 px, dropped).
        assert_eq!(g.sizes, vec![100, 140]);
        assert_eq!(g.label[0], 0);
        assert_eq!(g.label[11], 1);
        assert_eq!(g.label[27], NO_GROUP);
    }

    #[test]
    fn radix_sort_is_stable_and_sorted() {
        let mut v: Vec<u64> = (0..5000u64)
            .map(|i| {
                let key = ((i * 2654435761) % 977) as f32 * 0.37;
                ((key.to_bits() as u64) << 32) | i
            })
            .collect();
        radix_sort_by_key(&mut v, 24);
        for w in v.windows(2) {
            let (ka, kb) = (w[0] >> 40, w[1] >> 40);
            assert!(ka < kb || (ka == kb && (w[0] as u32) < (w[1] as u32)));
        }
    }

    #[test]
    fn all_masked_and_nan_inputs() {
        let (w, h) = (5, 4);
        let g = unwrap_spatial(&vec![f32::NAN; w * h], &vec![true; w * h], w, h, &SpatialParams::default()).unwrap();
        assert!(g.sizes.is_empty());
        assert!(unwrap_spatial(&[0.0; 3], &[true; 3], 2, 2, &SpatialParams::default()).is_err());
    }
}
