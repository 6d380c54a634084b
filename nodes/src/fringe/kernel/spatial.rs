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
//! in increasing order of the top [`SpatialParams::key_bits`] bits of that sum (a stable
//! radix sort, so ties are broken by edge index) and each
//! edge merges the groups of its pixels with the relative multiple of 2 pi that makes
//! the phase difference across the edge lie in [-pi, pi]. Groups are kept in a
//! union-find forest whose links carry the relative fringe order (Kruskal's algorithm:
//! the merging edges form a minimum spanning tree of the reliability-weighted pixel
//! graph), with linking by index and path halving, instead of the paper's linked lists
//! of groups: the merges, and hence the result up to one constant per connected group,
//! are the same.
//!
//! Two masks come before the graph is built: pixels with a first difference above
//! [`SpatialParams::max_phase_step`] to a neighbour (fringes compressed at grazing
//! silhouettes), and pixels with a wrapped second difference above
//! [`SpatialParams::max_curvature`] in one of D's four directions (kinks of the phase
//! at occluding edges, across which the fringes can line up one period off), extended
//! by hysteresis to the weaker kinks connected to them ([`SpatialParams::weak_curvature`],
//! in the manner of Canny's edge detector, IEEE PAMI 8(6), 1986). Both are
//! quality thresholds in the manner of quality-guided unwrappers with a quality mask
//! (Ghiglia and Pritt, "Two-Dimensional Phase Unwrapping", 1998, ch. 4; Zhang, Li and
//! Yau, "Multilevel quality-guided phase unwrapping algorithm for real-time
//! three-dimensional shape reconstruction", Applied Optics 46(1), 2007); with both
//! disabled the unwrapper is plain Herráez.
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
    /// Pixels whose wrapped second difference in any of the four directions of
    /// Herráez's D (horizontal, vertical, both diagonals; each direction counted where
    /// its three pixels are valid, so also next to the mask) exceeds this (radians,
    /// absolute) are taken out of the unwrapping graph; their neighbours keep the
    /// reliabilities computed with them. Default 0.4 (since fringe.decode v9). A kink
    /// in the phase is where a surface ends behind another: along an occluding edge
    /// parallel to the epipolar lines there is neither shadow nor overlap, the phase
    /// jump is whatever the depth jump makes it, and where it comes close to a whole
    /// period the fringes line up across the edge and plain Herráez joins the surface
    /// behind (a neck below the jaw, an ear) to the face one period off. Where the
    /// fringe frequency changes there, the cut separates them: on acquire.toml's 60
    /// spatial frames, s3's ear and neck (2.4K points per frame over 1 mm before) and
    /// s1's neck on frames 0 and 19; 0.5 let s3's through on some frames. Where the frequency
    /// nearly matches as well (stretches of s1's jaw on frames 1-18) the kink is weaker,
    /// and without [`weak_curvature`](Self::weak_curvature) the neck joined there. On the
    /// face, second differences are about 0.04 (median).
    ///
    /// After the merge the groups grow back into the cut pixels: a cut pixel whose
    /// grouped 4-neighbours all belong to one group and agree on its order joins it,
    /// in passes until nothing changes, so cut pixels extend a group but never join
    /// two (a pixel touching two groups stays out); on a face this gives back nearly
    /// all of them (completeness of s2, which has no occluding edge of this kind,
    /// 0.982 without the cut, 0.980 with it). Any value >= 2 pi disables the test.
    pub max_curvature: f32,
    /// Hysteresis of the cut (as in Canny's edge detector): a pixel whose second
    /// difference exceeds this weaker bound (radians, absolute; same four directions)
    /// is cut too when it is 8-connected, through such pixels, to a pixel over
    /// [`max_curvature`](Self::max_curvature). Along an occluding edge the kink is strong
    /// where the fringe frequency changes across it and weak where it nearly matches;
    /// the weak stretches close the strong line's gaps, through which the surface behind
    /// would otherwise join. Weak kinks that touch no strong one (creases of the skin)
    /// stay in the graph. The pixels the hysteresis adds do not grow back into the
    /// groups after the merge (the strong ones do): at an occluding edge a band of them
    /// can be reached from one side only, and growing through it carried that side's
    /// order onto the other surface (acquire.toml, spatial: 3-5 points over 1 mm, up to
    /// 1.4 mm, at s1's nostril, when they grew back, even only one pixel deep or only
    /// from two agreeing neighbours). Default 0.2 (v15; off in v16, on again since
    /// fringe.decode v17). On acquire.toml's 60 spatial frames it leaves no point over
    /// 1 mm: the neck is cut off on every frame of s1 (on 2 of 20 without it) and of s2
    /// (whose neck joined at the right order by chance). In v15-v16 the cross was then
    /// not found on 3 of s2's 20 frames and 1 of s3's: the cross's own shading kinks
    /// the phase beside its arms, the hysteresis drew a cut line along the vertical arm,
    /// and the marker's order went to the small group on one side only (or to none, the
    /// two sides disagreeing on every row). Since v17 every group the arm touches gets
    /// its order from it ([`MarkerSearch::group_orders`](super::absolute::MarkerSearch::group_orders)).
    /// 0.15 cuts more and lets 1-2 points over 1 mm through. A value >=
    /// `max_curvature` turns the hysteresis off.
    pub weak_curvature: f32,
    /// Precision of the reliability sort: edges are ordered by the top `key_bits` bits
    /// of their `f32` reliability (1..=32), ties in raster order. Default 12 (since
    /// fringe.decode v8): one radix pass, bins 6-12 % wide, and a merge whose accesses
    /// follow raster order within a bin, which is faster (512 x 512 spatial decode as a
    /// stream, 103 -> 122 frames/s) and differs from the exact order only among edges of
    /// nearly equal reliability: on acquire.toml's 60 face frames the decoded points
    /// differ by less than one per frame of 76K-81K, with the same errors. 24 (relative
    /// resolution 2^-15, two passes) is indistinguishable from a full sort.
    pub key_bits: u32,
}

impl Default for SpatialParams {
    fn default() -> Self {
        SpatialParams { min_group_size: 50, max_phase_step: 2.0, max_curvature: 0.4, weak_curvature: 0.2, key_bits: 12 }
    }
}

/// The pixels that take part: valid in `mask`, finite, and without a wrapped phase
/// step above `limit` to a valid 4-neighbour (see [`SpatialParams::max_phase_step`]).
/// Rows in parallel; each row is a few branch-free passes over slices, which vectorise.
fn usable(phase: &[f32], mask: &[bool], w: usize, h: usize, limit: f32) -> Vec<bool> {
    let check = limit < std::f32::consts::PI;
    let mut out = vec![false; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(j, row)| {
        let at = |j| row_of(phase, mask, w, j);
        let up = (j > 0).then(|| at(j - 1));
        let down = (j + 1 < h).then(|| at(j + 1));
        usable_row_simd(at(j), up, down, limit, check, row)
    });
    out
}

/// Phase and mask of row `j` of rasters `w` wide.
fn row_of<'a>(phase: &'a [f32], mask: &'a [bool], w: usize, j: usize) -> (&'a [f32], &'a [bool]) {
    (&phase[j * w..(j + 1) * w], &mask[j * w..(j + 1) * w])
}

/// `|wrap(d)|` for `d` in [-2 pi, 2 pi], without branches; the same bits as
/// `wrap(d).abs()`.
#[inline(always)]
fn wrapped_abs(d: f32) -> f32 {
    let a = d.abs();
    if a > std::f32::consts::PI {
        std::f32::consts::TAU - a
    } else {
        a
    }
}

/// One row of [`usable`]: `(phase, mask)` of the row and of the rows above and below.
/// A step is symmetric (`|wrap(a - b)| = |wrap(b - a)|` bit for bit), so each
/// horizontal pair is tested once.
#[inline(always)]
fn usable_row(
    (ph, mk): (&[f32], &[bool]),
    up: Option<(&[f32], &[bool])>,
    down: Option<(&[f32], &[bool])>,
    limit: f32,
    check: bool,
    out: &mut [bool],
) {
    let w = out.len();
    let (ph, mk) = (&ph[..w], &mk[..w]);
    for i in 0..w {
        out[i] = mk[i] & ph[i].is_finite();
    }
    if !check || w == 0 {
        return;
    }
    // Steps to the row above and below.
    let mut bad = vec![false; w];
    for (qp, qm) in [up, down].into_iter().flatten() {
        let (qp, qm) = (&qp[..w], &qm[..w]);
        for i in 0..w {
            bad[i] |= qm[i] & qp[i].is_finite() & (wrapped_abs(qp[i] - ph[i]) > limit);
        }
    }
    // Steps between horizontal neighbours, marking both pixels.
    for i in 0..w - 1 {
        let big = out[i] & out[i + 1] & (wrapped_abs(ph[i + 1] - ph[i]) > limit);
        bad[i] |= big;
        bad[i + 1] |= big;
    }
    for i in 0..w {
        out[i] &= !bad[i];
    }
}

simd_dispatch! {
    /// [`usable_row`] in the AVX-512 or AVX2 build when the CPU has it.
    fn usable_row_simd(
        row: (&[f32], &[bool]),
        up: Option<(&[f32], &[bool])>,
        down: Option<(&[f32], &[bool])>,
        limit: f32,
        check: bool,
        out: &mut [bool],
    ) => usable_row
}

simd_dispatch! {
    /// [`reliability_row`] in the AVX-512 or AVX2 build when the CPU has it.
    fn reliability_row_simd(above: (&[f32], &[bool]), at: (&[f32], &[bool]), below: (&[f32], &[bool]), limit: f32, out: &mut [f32]) => reliability_row
}

simd_dispatch! {
    /// [`edge_count`] in the AVX-512 or AVX2 build when the CPU has it.
    fn edge_count_simd(m: &[bool], below: Option<&[bool]>) -> usize => edge_count
}

simd_dispatch! {
    /// [`EdgeRow::fill`] in the AVX-512 or AVX2 build when the CPU has it.
    fn fill_simd(buf: &mut EdgeRow, base: usize, row: RowData, below: Option<(&[bool], &[f32], &[f32])>, packed: bool) -> usize => EdgeRow::fill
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

/// `d` in [-2 pi, 2 pi] wrapped to [-pi, pi]; written as selects, so that loops over
/// pixels vectorise.
#[inline(always)]
pub(super) fn wrap(d: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    let lo = if d < -PI { d + TAU } else { d };
    if d > PI {
        d - TAU
    } else {
        lo
    }
}

/// Number of 2 pi to add to `b` so that it is within pi of `a` (both wrapped). Written
/// as selects, so that loops over pixels vectorise.
#[inline(always)]
fn jump(a: f32, b: f32) -> i32 {
    let d = a - b;
    i32::from(d > std::f32::consts::PI) - i32::from(d < -std::f32::consts::PI)
}

/// Reliability value of a pixel whose second difference exceeds `max_curvature`.
const CUT: f32 = f32::INFINITY;

/// Pixel reliabilities (Herráez's D^2), or [`CUT`] where a wrapped second difference
/// exceeds `limit` in absolute value; rows in parallel, each row one branch-free pass
/// over slices of the three rows, which vectorises.
fn reliability(phase: &[f32], mask: &[bool], w: usize, h: usize, limit: f32) -> Vec<f32> {
    let mut rel = vec![UNRELIABLE; w * h];
    if w < 3 || h < 3 {
        return rel;
    }
    rel.par_chunks_mut(w).enumerate().skip(1).take(h - 2).for_each(|(j, row)| {
        let at = |j| row_of(phase, mask, w, j);
        reliability_row_simd(at(j - 1), at(j), at(j + 1), limit, &mut row[1..w - 1])
    });
    rel
}

/// Interior pixels `1 .. w-1` of a row of [`reliability`] (`out`), from `(phase, mask)`
/// of the rows above, at and below.
#[inline(always)]
fn reliability_row(
    (pa, ma): (&[f32], &[bool]),
    (pb, mb): (&[f32], &[bool]),
    (pc, mc): (&[f32], &[bool]),
    limit: f32,
    out: &mut [f32],
) {
    let n = out.len();
    // Column offsets -1, 0, +1 of each row, as slices of the interior's length.
    let (a0, a1, a2) = (&pa[..n], &pa[1..n + 1], &pa[2..n + 2]);
    let (b0, b1, b2) = (&pb[..n], &pb[1..n + 1], &pb[2..n + 2]);
    let (c0, c1, c2) = (&pc[..n], &pc[1..n + 1], &pc[2..n + 2]);
    let (ma0, ma1, ma2) = (&ma[..n], &ma[1..n + 1], &ma[2..n + 2]);
    let (mb0, mb1, mb2) = (&mb[..n], &mb[1..n + 1], &mb[2..n + 2]);
    let (mc0, mc1, mc2) = (&mc[..n], &mc[1..n + 1], &mc[2..n + 2]);
    for i in 0..n {
        let all = ma0[i] & ma1[i] & ma2[i] & mb0[i] & mb1[i] & mb2[i] & mc0[i] & mc1[i] & mc2[i];
        let c = b1[i];
        let hd = wrap(b0[i] - c) - wrap(c - b2[i]);
        let vd = wrap(a1[i] - c) - wrap(c - c1[i]);
        let d1 = wrap(a0[i] - c) - wrap(c - c2[i]);
        let d2 = wrap(a2[i] - c) - wrap(c - c0[i]);
        let d = hd * hd + vd * vd + d1 * d1 + d2 * d2;
        // A kink in any direction whose three pixels are valid, also next to the mask
        // (where an occluding edge meets the silhouette).
        let kink = (mb0[i] & mb2[i] & (hd.abs() > limit))
            | (ma1[i] & mc1[i] & (vd.abs() > limit))
            | (ma0[i] & mc2[i] & (d1.abs() > limit))
            | (ma2[i] & mc0[i] & (d2.abs() > limit));
        let kink = mb1[i] & kink;
        let d = if all { d } else { UNRELIABLE };
        out[i] = if kink { CUT } else { d };
    }
}

/// The cut's hysteresis ([`SpatialParams::weak_curvature`]): every pixel that is [`CUT`]
/// in `weak` (reliabilities computed with the weak bound) and 8-connected through such
/// pixels to a pixel [`CUT`] in `rel` becomes [`CUT`] in `rel`. A flood fill from the
/// strong pixels, sequential (the cut pixels are a few thousand of a frame's pixels).
fn extend_cut(rel: &mut [f32], weak: &[f32], w: usize, h: usize) {
    let mut stack: Vec<usize> = rel.iter().enumerate().filter(|(_, &r)| r == CUT).map(|(p, _)| p).collect();
    while let Some(p) = stack.pop() {
        let (x, y) = (p % w, p / w);
        for dy in -1i64..=1 {
            for dx in -1i64..=1 {
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                if (dx, dy) == (0, 0) || nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                    continue;
                }
                let q = ny as usize * w + nx as usize;
                if weak[q] == CUT && rel[q] != CUT {
                    rel[q] = CUT;
                    stack.push(q);
                }
            }
        }
    }
}

/// Edges of a row: to the right (both pixels valid) and downwards (both valid, not on
/// the last row). Branch-free, so that it vectorises.
#[inline(always)]
fn edge_count(m: &[bool], below: Option<&[bool]>) -> usize {
    let w = m.len();
    let right = m[..w.saturating_sub(1)].iter().zip(&m[1.min(w)..]).filter(|(&a, &b)| a & b).count();
    let down = below.map_or(0, |mb| m.iter().zip(&mb[..w]).filter(|(&a, &b)| a & b).count());
    right + down
}

/// Mask, wrapped phase and reliability of one row.
#[derive(Clone, Copy)]
struct RowData<'a> {
    mask: &'a [bool],
    phase: &'a [f32],
    rel: &'a [f32],
}

/// Scratch of one row of the edge list.
struct EdgeRow {
    /// Sort key of each pixel's edge to the right and downwards.
    right: Vec<u32>,
    down: Vec<u32>,
    /// The row's edges in raster order, `(key << 32) | id`.
    out: Vec<u64>,
}

impl EdgeRow {
    fn new(w: usize) -> EdgeRow {
        EdgeRow { right: vec![0; w], down: vec![0; w], out: vec![0; 2 * w + 2] }
    }

    /// The edges of the row starting at pixel `base` into `self.out`, returning their
    /// number: keys in one branch-free pass per direction, then a compaction whose
    /// cursor advances by one per present edge (the same list, in the same order, as
    /// testing each pixel's two edges in turn). `below`: mask, phase and reliability of
    /// the next row. `packed`: the key's two lowest bits carry the relative order + 1.
    #[inline(always)]
    fn fill(&mut self, base: usize, row: RowData, below: Option<(&[bool], &[f32], &[f32])>, packed: bool) -> usize {
        let w = row.mask.len();
        let key = |rp: f32, rq: f32, pp: f32, pq: f32| -> u32 {
            let k = (rp + rq).to_bits();
            if packed {
                (k & !3) | (jump(pp, pq) + 1) as u32
            } else {
                k
            }
        };
        let (m, ph, rel) = (row.mask, &row.phase[..w], &row.rel[..w]);
        let right = &mut self.right[..w];
        for i in 0..w - 1 {
            right[i] = key(rel[i], rel[i + 1], ph[i], ph[i + 1]);
        }
        let down = &mut self.down[..w];
        if let Some((_, pb, rb)) = below {
            let (pb, rb) = (&pb[..w], &rb[..w]);
            for i in 0..w {
                down[i] = key(rel[i], rb[i], ph[i], pb[i]);
            }
        }
        let out = &mut self.out[..2 * w + 2];
        let mut k = 0;
        for i in 0..w {
            let p = (base + i) as u64;
            let r = m[i] & (i + 1 < w) & m[(i + 1).min(w - 1)];
            let d = match below {
                Some((mb, _, _)) => m[i] & mb[i],
                None => false,
            };
            out[k] = ((right[i] as u64) << 32) | (2 * p);
            k += usize::from(r);
            out[k] = ((down[i] as u64) << 32) | (2 * p + 1);
            k += usize::from(d);
        }
        k
    }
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
    let cut = params.max_curvature < std::f32::consts::TAU;
    let limit = if cut { params.max_curvature } else { f32::INFINITY };
    let mut rel = reliability(phase, &clean, width, height, limit);
    // Only the pixels over `max_curvature` grow back into the groups after the merge;
    // those the hysteresis adds stay out (see `SpatialParams::weak_curvature`).
    let mut regrow: Vec<bool> = Vec::new();
    if cut && params.weak_curvature < limit {
        regrow = rel.par_iter().map(|&r| r == CUT).collect();
        let weak = reliability(phase, &clean, width, height, params.weak_curvature.max(0.0));
        extend_cut(&mut rel, &weak, width, height);
    }
    // The cut pixels (only pixels of `clean` are ever cut) leave the graph; see
    // [`SpatialParams::max_curvature`].
    let cut_pixels: Vec<usize> =
        if cut { rel.par_iter().enumerate().filter(|(_, &r)| r == CUT).map(|(p, _)| p).collect() } else { Vec::new() };
    let mut kept = clean;
    for &p in &cut_pixels {
        kept[p] = false;
    }
    let mask = &kept[..];

    // Edges: id = 2 p (to the right) or 2 p + 1 (downwards), in raster order; rows in
    // parallel, each writing its own slice of the list. When the sort looks at no more
    // than 30 key bits, the two lowest bits of the key (ignored by the sort) carry the
    // edge's relative order plus one, so the merge loop need not read the phase.
    let key_bits = params.key_bits.clamp(1, 32);
    let packed = key_bits <= 30;
    // The masks of row j and of the row below (None on the last row).
    let rows = |j: usize| {
        (&mask[j * width..(j + 1) * width], (j + 1 < height).then(|| &mask[(j + 1) * width..(j + 2) * width]))
    };
    let counts: Vec<usize> = (0..height)
        .into_par_iter()
        .map(|j| {
            let (m, below) = rows(j);
            edge_count_simd(m, below)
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
        slices.into_par_iter().for_each_init(
            || EdgeRow::new(width),
            |buf, (j, out)| {
                let (m, below) = rows(j);
                let r = j * width..(j + 1) * width;
                let (ph_below, rel_below) = match below {
                    Some(_) => (&phase[r.end..r.end + width], &rel[r.end..r.end + width]),
                    None => (&phase[r.clone()], &rel[r.clone()]),
                };
                let row = RowData { mask: m, phase: &phase[r.clone()], rel: &rel[r.clone()] };
                let k = fill_simd(buf, j * width, row, below.map(|mb| (mb, ph_below, rel_below)), packed);
                out.copy_from_slice(&buf.out[..k]);
            },
        );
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
    let cut_pixels: Vec<usize> =
        if regrow.is_empty() { cut_pixels } else { cut_pixels.into_iter().filter(|&p| regrow[p]).collect() };
    grow_into_cut(phase, cut_pixels, width, &mut label, &mut order, &mut sizes);
    Ok(Groups { width, height, order, label, sizes })
}

/// Grows the groups into the cut pixels `pending`: in passes until nothing changes, a cut pixel whose grouped 4-neighbours all belong to one group
/// and all put it at the same order (the one that brings its phase within pi of theirs)
/// joins that group. A pixel touching two groups, or whose neighbours disagree, stays
/// out, so cut pixels extend a group but never join two. Each pass decides from the
/// state before it, so the result does not depend on the thread count.
fn grow_into_cut(
    phase: &[f32],
    mut pending: Vec<usize>,
    w: usize,
    label: &mut [u32],
    order: &mut [i32],
    sizes: &mut [u32],
) {
    let n = phase.len();
    while !pending.is_empty() {
        let (lab, ord) = (&*label, &*order);
        let decide = |p: usize| -> Option<(usize, u32, i32)> {
            let i = p % w;
            let neighbours =
                [(i > 0).then(|| p - 1), (i + 1 < w).then_some(p + 1), p.checked_sub(w), (p + w < n).then_some(p + w)];
            let mut pick: Option<(u32, i32)> = None;
            for q in neighbours.into_iter().flatten() {
                if lab[q] == NO_GROUP {
                    continue;
                }
                let k = (lab[q], ord[q] + jump(phase[q], phase[p]));
                match pick {
                    None => pick = Some(k),
                    Some(k0) if k0 == k => {}
                    Some(_) => return None,
                }
            }
            pick.map(|(g, k)| (p, g, k))
        };
        let found: Vec<(usize, u32, i32)> = pending.par_iter().filter_map(|&p| decide(p)).collect();
        if found.is_empty() {
            return;
        }
        for &(p, g, k) in &found {
            label[p] = g;
            order[p] = k;
            sizes[g as usize] += 1;
        }
        pending.retain(|&p| label[p] == NO_GROUP);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fringe::kernel::simd::{vector_levels, with_cap};
    use std::f64::consts::{PI, TAU};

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

    /// The per-row passes run in an AVX-512 or AVX2 build when the CPU has it (the
    /// `*_simd` dispatchers); called directly they run in the baseline build. Every build
    /// the CPU has gives the same bits, on a noisy phase with holes, NaN and steps over
    /// the limit, on every row (first and last included) and with both key layouts. (The
    /// whole-frame `reliability` used as a reference runs on the pool, in the widest
    /// build, uncapped.)
    #[test]
    fn the_simd_and_portable_row_passes_agree_bit_for_bit() {
        for level in vector_levels() {
            with_cap(level, row_passes_agree);
        }
    }

    fn row_passes_agree() {
        let (w, h) = (77, 9);
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let (t, mut mask) = surface(w, h);
        let mut phase: Vec<f32> = t.iter().map(|&x| wrap64(x + 0.6 * (next() - 0.5)) as f32).collect();
        phase[3 * w + 5] = f32::NAN;
        for i in (0..w * h).step_by(11) {
            mask[i] = false;
        }
        let (phase, mask) = (&phase[..], &mask[..]);
        let at = |ph, mk, j| row_of(ph, mk, w, j);
        for j in 0..h {
            let up = (j > 0).then(|| at(phase, mask, j - 1));
            let down = (j + 1 < h).then(|| at(phase, mask, j + 1));
            let (mut a, mut b) = (vec![false; w], vec![false; w]);
            usable_row(at(phase, mask, j), up, down, 1.0, true, &mut a);
            usable_row_simd(at(phase, mask, j), up, down, 1.0, true, &mut b);
            assert_eq!(a, b, "usable, row {j}");
            assert!(a.iter().any(|&x| x) && a.iter().any(|&x| !x));
        }
        // With a curvature limit that cuts some pixels, and without one.
        let cut = reliability(phase, mask, w, h, 0.5);
        assert!(cut.contains(&CUT) && cut.iter().any(|&r| r < UNRELIABLE));
        for limit in [0.5, f32::INFINITY] {
            let rel = reliability(phase, mask, w, h, limit);
            for j in 1..h - 1 {
                let (mut a, mut b) = (vec![0f32; w - 2], vec![0f32; w - 2]);
                let rows = (at(phase, mask, j - 1), at(phase, mask, j), at(phase, mask, j + 1));
                reliability_row(rows.0, rows.1, rows.2, limit, &mut a);
                reliability_row_simd(rows.0, rows.1, rows.2, limit, &mut b);
                assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "reliability, row {j}");
                assert!(a.iter().zip(&rel[j * w + 1..(j + 1) * w - 1]).all(|(x, y)| x.to_bits() == y.to_bits()));
            }
        }
        let rel = reliability(phase, mask, w, h, f32::INFINITY);
        for packed in [true, false] {
            for j in 0..h {
                let r = j * w..(j + 1) * w;
                let row = RowData { mask: &mask[r.clone()], phase: &phase[r.clone()], rel: &rel[r.clone()] };
                let below =
                    (j + 1 < h).then(|| (&mask[r.end..r.end + w], &phase[r.end..r.end + w], &rel[r.end..r.end + w]));
                let (mut a, mut b) = (EdgeRow::new(w), EdgeRow::new(w));
                let ka = a.fill(j * w, row, below, packed);
                let kb = fill_simd(&mut b, j * w, row, below, packed);
                assert_eq!(ka, kb);
                assert_eq!(ka, edge_count(row.mask, below.map(|x| x.0)), "row {j}");
                assert_eq!(a.out[..ka], b.out[..kb], "edges, row {j}");
            }
        }
    }

    /// A surface that ends behind another along a row, one period off: the phase is
    /// continuous modulo 2 pi across the edge (the fringes line up) but its vertical
    /// slope changes from 0 to 0.9 rad per row. Plain Herráez joins the two and gets
    /// their relative order wrong by one; the curvature cut keeps them apart, and each
    /// is unwrapped right up to its own constant.
    #[test]
    fn a_kink_where_the_fringes_line_up_across_an_occluding_edge_is_cut() {
        let (w, h) = (60, 40);
        let truth: Vec<f64> = (0..w * h)
            .map(|p| {
                let (i, j) = ((p % w) as f64, (p / w) as f64);
                if j < 20.0 {
                    0.5 * i
                } else {
                    0.5 * i + TAU + 0.9 * (j - 20.0)
                }
            })
            .collect();
        let phase: Vec<f32> = truth.iter().map(|&x| wrap64(x) as f32).collect();
        // Background on either side, as around a face: the cut must reach the mask.
        let mask: Vec<bool> = (0..w * h).map(|p| p % w != 0 && p % w != w - 1).collect();
        let top = 5 * w + 7;
        let bottom = 30 * w + 7;
        let offset = |g: &Groups, p: usize| g.unwrapped(&phase)[p] as f64 - truth[p];
        let plain = unwrap_spatial(
            &phase,
            &mask,
            w,
            h,
            &SpatialParams { max_curvature: TAU as f32, ..SpatialParams::default() },
        )
        .unwrap();
        assert_eq!(plain.sizes.len(), 1);
        assert!(((offset(&plain, bottom) - offset(&plain, top)).abs() - TAU).abs() < 1e-3, "one period off");
        let g = unwrap_spatial(&phase, &mask, w, h, &SpatialParams::default()).unwrap();
        assert_eq!(g.sizes.len(), 2, "{:?}", g.sizes);
        assert_ne!(g.label[top], g.label[bottom]);
        for p in 0..w * h {
            if g.label[p] != NO_GROUP {
                let q = if g.label[p] == g.label[top] { top } else { bottom };
                assert!((offset(&g, p) - offset(&g, q)).abs() < 1e-3, "pixel {p}");
            }
        }
        // Only the row where the slope changes is cut (besides the masked columns), and
        // its pixels touch both groups, so none is given back to either.
        let cut = g.label.iter().filter(|&&l| l == NO_GROUP).count();
        assert_eq!(cut, 2 * h + (w - 2), "cut pixels");
    }

    /// Two surfaces meet along a row with their fringes lined up; the kink there is
    /// strong on one half of the edge and weak on the other. The cut alone leaves the
    /// weak half open and the two join; with the hysteresis the weak half is cut too, its
    /// pixels stay out of the groups, and the top surface is whole and exactly unwrapped.
    #[test]
    fn the_cut_s_hysteresis_closes_the_gap_of_an_occluding_edge() {
        // Rows 0-19 a surface, rows 20-39 another that meets it along row 19 with its
        // fringes lined up (same wrapped phase across, whatever the true period offset).
        // The vertical second difference on row 19 is the lower surface's slope b: 0.5
        // (strong, over max_curvature 0.4) for x < 20, 0.3 (weak) for x >= 20, where
        // plain Herráez (and the cut alone) joins the two.
        let (w, h) = (40, 40);
        let truth: Vec<f64> = (0..w * h)
            .map(|p| {
                let (x, y) = ((p % w) as f64, (p / w) as f64);
                let b = if x < 20.0 { 0.5 } else { 0.3 };
                0.3 * x + if y >= 20.0 { b * (y - 19.0) } else { 0.0 }
            })
            .collect();
        let phase: Vec<f32> = truth.iter().map(|&x| wrap64(x) as f32).collect();
        // Background around (the border pixels, whose second differences cannot be
        // taken, would join the two otherwise).
        let mask: Vec<bool> =
            (0..w * h).map(|p| (1..w - 1).contains(&(p % w)) && (1..h - 1).contains(&(p / w))).collect();
        let (top, bottom) = (5 * w + 30, 35 * w + 30);
        let off = SpatialParams { weak_curvature: 0.4, ..SpatialParams::default() };
        let joined = unwrap_spatial(&phase, &mask, w, h, &off).unwrap();
        assert_eq!(joined.label[top], joined.label[bottom], "without the hysteresis the gap joins them");
        let on = SpatialParams::default();
        assert_eq!(on.weak_curvature, 0.2);
        let g = unwrap_spatial(&phase, &mask, w, h, &on).unwrap();
        assert_ne!(g.label[top], NO_GROUP);
        assert_ne!(g.label[top], g.label[bottom], "the weak stretch of the edge is cut too");
        // The weak pixels the hysteresis added stay out; the top surface is whole and
        // unwrapped exactly.
        for x in 21..w - 2 {
            assert_eq!(g.label[19 * w + x], NO_GROUP, "row 19, x = {x}");
        }
        let u = g.unwrapped(&phase);
        let c = u[top] as f64 - truth[top];
        for p in (0..19 * w).filter(|&p| g.label[p] == g.label[top]) {
            assert!((u[p] as f64 - truth[p] - c).abs() < 1e-4, "pixel {p}");
        }
        let whole = (0..19 * w).filter(|&p| g.label[p] == g.label[top]).count();
        assert!(whole >= 17 * (w - 2), "{whole} of the top surface's {} pixels", 18 * (w - 2));
    }

    /// A one-pixel spike kinks the phase at the pixel and its eight neighbours; the
    /// group grows back into all nine, at the right order: the neighbours in a first
    /// pass, the spike (all of whose neighbours were cut) in a second.
    #[test]
    fn groups_grow_back_into_cut_pixels_next_to_one_group_only() {
        let (w, h) = (40, 30);
        let truth: Vec<f64> = (0..w * h).map(|p| 0.5 * (p % w) as f64 + 0.3 * (p / w) as f64).collect();
        let spike = 15 * w + 20;
        let phase: Vec<f32> =
            truth.iter().enumerate().map(|(p, &x)| wrap64(x + if p == spike { 1.2 } else { 0.0 }) as f32).collect();
        let mask = vec![true; w * h];
        let g = unwrap_spatial(&phase, &mask, w, h, &SpatialParams::default()).unwrap();
        let lost: Vec<usize> = (0..w * h).filter(|&p| g.label[p] == NO_GROUP).collect();
        assert_eq!(g.sizes, vec![(w * h) as u32], "{lost:?}");
        let u = g.unwrapped(&phase);
        let c = u[0] as f64 - truth[0];
        for p in (0..w * h).filter(|&p| p != spike) {
            assert!((u[p] as f64 - truth[p] - c).abs() < 1e-3, "pixel {p}");
        }
        assert!((u[spike] as f64 - truth[spike] - c - 1.2).abs() < 1e-3, "the spike's own order");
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
