//! Row-by-row decoding: the triangulation limits shared by both paths, and the temporal
//! path when the coarsest set covers the projector.
//!
//! In that case every pixel's fringe order follows from its own phases (the coarsest
//! set's cut, then one [`temporal::refine_pixel`] per finer set), so a frame need not go
//! through whole-frame maps: [`decode_temporal`] takes a block of rows at a time, blocks
//! in parallel, and for each row computes the phase of every set
//! ([`PhaseKernel::span`]), the orders and the points, on buffers of one row per set
//! that stay in the L1 cache. Each pass over a row is written without branches, as a
//! pass over arrays, so that it vectorises (AVX-512 or AVX2 when the CPU has it,
//! chosen at run time); the compaction of the accepted points copies runs of accepted pixels whole
//! and writes the pixels of mixed runs at a cursor that advances only for the accepted
//! ones ([`BlockPoints`]). The arithmetic per
//! pixel is that of the map-based path (the same functions), so the points are the same
//! bit for bit whichever path, CPU or thread count.

use rayon::prelude::*;
use std::f64::consts::TAU;

use super::phase::{and_valid, Sample};
use super::temporal;
use super::triangulate::Triangulator;
use super::{DecodeStats, Decoder, Points};

/// The acceptance limits of triangulation for one set: projector columns, depth range,
/// and the scale from absolute phase to column.
#[derive(Clone, Copy, Debug)]
pub(super) struct Limits {
    pub columns: f64,
    pub z0: f64,
    pub z1: f64,
    pub scale: f64,
}

impl Limits {
    /// The point of a pixel with wrapped phase `phase`, order `order` and modulation
    /// `modulation`, from its entry of [`Triangulator::rows`], and whether it is
    /// accepted: not when its column falls outside the projector, the ray misses the
    /// column plane, the depth is out of range or anything is not finite. Branch-free.
    #[inline(always)]
    fn point_flag_with(
        &self,
        tri: &Triangulator,
        ray: [f64; 2],
        phase: f32,
        order: i32,
        modulation: f32,
    ) -> ([f32; 3], bool) {
        let col = (phase as f64 + TAU * order as f64) * self.scale;
        let inside = (col >= -0.5) & (col <= self.columns - 0.5);
        let (x, ok) = tri.point_flag_with(ray, col);
        let depth = (x[2] >= self.z0) & (x[2] <= self.z1);
        let xf = [x[0] as f32, x[1] as f32, x[2] as f32];
        let finite = xf[0].is_finite() & xf[1].is_finite() & xf[2].is_finite() & modulation.is_finite();
        (xf, inside & ok & depth & finite)
    }
}

/// Rows per parallel task.
const ROWS: usize = 16;

/// What one row pass needs besides its buffers.
struct RowCtx<'a> {
    w: usize,
    /// Sets, coarsest first.
    ns: usize,
    /// Wrapped phase of the coarsest set below which its order is 1.
    cut: f64,
    /// Period ratio of each step of the hierarchy (coarser over finer).
    ratios: &'a [f64],
    tolerance: f64,
    /// [`MaskParams::max_offset_change`](super::phase::MaskParams::max_offset_change).
    max_offset_change: f32,
    lim: Limits,
    tri: &'a Triangulator,
}

/// Buffers of one row: phase, offset, modulation and mask of every set (set-major),
/// then the order, the acceptance flags and the points of the row.
struct RowBuf {
    ph: Vec<f32>,
    of: Vec<f32>,
    md: Vec<f32>,
    mk: Vec<bool>,
    order: Vec<i32>,
    ok: Vec<bool>,
    keep: Vec<bool>,
    /// x, y and z of the row's points, one after the other.
    xyz: Vec<f32>,
}

impl RowBuf {
    fn new(ns: usize, w: usize) -> RowBuf {
        RowBuf {
            ph: vec![0.0; ns * w],
            of: vec![0.0; ns * w],
            md: vec![0.0; ns * w],
            mk: vec![false; ns * w],
            order: vec![0; w],
            ok: vec![false; w],
            keep: vec![false; w],
            xyz: vec![0.0; 3 * w],
        }
    }
}

/// See the module documentation. Fills `valid_pixels`, `pixels_dropped` (temporal
/// inconsistency) and `pixels_rejected` of `stats`.
pub(super) fn decode_temporal<T: Sample>(
    d: &Decoder,
    images: &[&[T]],
    first_image: usize,
    motion: Option<(&[f32], &super::phase::MotionTable)>,
    stats: &mut DecodeStats,
) -> Points {
    let (w, h) = (d.tri.width, d.tri.height);
    let sets = &d.by_period;
    let ns = sets.len();
    // The step images of each set, coarsest set first.
    let steps: Vec<Vec<&[T]>> = sets.iter().map(|&s| d.steps_of(images, first_image, s)).collect();
    let period = |i: usize| d.rig.fringes[sets[i]].period;
    let cut = temporal::coarsest_cut(period(0), d.rig.projector.width as f64)
        .expect("the caller checked that the coarsest set covers the projector");
    let ratios: Vec<f64> = (1..ns).map(|i| period(i - 1) / period(i)).collect();
    let ctx = RowCtx {
        w,
        ns,
        cut,
        ratios: &ratios,
        tolerance: d.cfg.temporal.tolerance,
        max_offset_change: d.cfg.mask.max_offset_change,
        lim: d.limits(period(ns - 1)),
        tri: &d.tri,
    };
    let blocks: Vec<(Points, [usize; 3])> = (0..h.div_ceil(ROWS))
        .into_par_iter()
        .map(|b| {
            let mut buf = RowBuf::new(ns, w);
            let rows = ((b + 1) * ROWS).min(h) - b * ROWS;
            let mut out = BlockPoints::new(rows * w);
            // (valid, resolved, kept)
            let mut count = [0usize; 3];
            for j in b * ROWS..b * ROWS + rows {
                for (si, st) in steps.iter().enumerate() {
                    let r = si * w..(si + 1) * w;
                    d.kernels[sets[si]].span(
                        st,
                        j * w,
                        &mut buf.ph[r.clone()],
                        &mut buf.of[r.clone()],
                        &mut buf.md[r.clone()],
                        &mut buf.mk[r.clone()],
                    );
                    // The finest set's phase at the window's instant.
                    if let (Some((rate, table)), true) = (motion, si == ns - 1) {
                        table.apply(st, j * w, &rate[j * w..(j + 1) * w], &buf.mk[r.clone()], &mut buf.ph[r]);
                    }
                }
                let c = row_points(&ctx, j, &mut buf);
                for k in 0..3 {
                    count[k] += c[k];
                }
                out.push_row(j, &buf.xyz, &buf.md[(ns - 1) * w..ns * w], &buf.keep);
            }
            let pts = out.finish();
            (pts, count)
        })
        .collect();
    let mut parts = Vec::with_capacity(blocks.len());
    let mut count = [0usize; 3];
    for (pts, c) in blocks {
        parts.push(pts);
        for k in 0..3 {
            count[k] += c[k];
        }
    }
    stats.valid_pixels = count[0];
    stats.pixels_dropped = count[0] - count[1];
    stats.pixels_rejected = count[1] - count[2];
    Points::join(parts)
}

simd_dispatch! {
    /// Orders and points of row `j` from its phase buffers: `buf.keep` marks the accepted
    /// points, `buf.xyz` holds them. Returns the counts (valid in every set, resolved,
    /// kept).
    fn row_points(ctx: &RowCtx, j: usize, buf: &mut RowBuf) -> [usize; 3] => row_points_any
}

#[inline(always)]
fn row_points_any(ctx: &RowCtx, j: usize, buf: &mut RowBuf) -> [usize; 3] {
    let w = ctx.w;
    let RowBuf { ph, of, md, mk, order, ok, keep, xyz, .. } = buf;
    // Valid in every set, with offsets that agree with the coarsest set's; the coarsest
    // set's order.
    ok.copy_from_slice(&mk[..w]);
    for si in 1..ctx.ns {
        let r = si * w..(si + 1) * w;
        and_valid(ok, &mk[r.clone()], &of[r], &of[..w], ctx.max_offset_change);
    }
    let valid = ok.iter().filter(|&&o| o).count();
    for (o, &x) in order.iter_mut().zip(&ph[..w]) {
        *o = i32::from((x as f64) < ctx.cut);
    }
    // Down the hierarchy.
    for si in 1..ctx.ns {
        let (coarse, fine) = (&ph[(si - 1) * w..si * w], &ph[si * w..(si + 1) * w]);
        let ratio = ctx.ratios[si - 1];
        for i in 0..w {
            let (k, good) = temporal::refine_flag(coarse[i], order[i], ratio, fine[i], ctx.tolerance);
            order[i] = if good { k } else { order[i] };
            ok[i] &= good;
        }
    }
    let resolved = ok.iter().filter(|&&o| o).count();
    let (phf, mdf) = (&ph[(ctx.ns - 1) * w..ctx.ns * w], &md[(ctx.ns - 1) * w..ctx.ns * w]);
    let kept = triangulate_row_any(&ctx.lim, ctx.tri, j * w, phf, order, mdf, ok, xyz, keep);
    [valid, resolved, kept]
}

simd_dispatch! {
    /// The points of one row of `w = phase.len()` pixels starting at pixel index `start`:
    /// `xyz` (x, y and z, one row after the other) and `keep` (valid in `valid` and
    /// accepted by `lim`). Returns the number kept. Branch-free, so that it vectorises.
    pub(super) fn triangulate_row(
        lim: &Limits,
        tri: &Triangulator,
        start: usize,
        phase: &[f32],
        order: &[i32],
        modulation: &[f32],
        valid: &[bool],
        xyz: &mut [f32],
        keep: &mut [bool],
    ) -> usize => triangulate_row_any
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn triangulate_row_any(
    lim: &Limits,
    tri: &Triangulator,
    start: usize,
    phase: &[f32],
    order: &[i32],
    modulation: &[f32],
    valid: &[bool],
    xyz: &mut [f32],
    keep: &mut [bool],
) -> usize {
    let w = phase.len();
    let rays = tri.rows(start, w);
    let (order, modulation, valid, keep) = (&order[..w], &modulation[..w], &valid[..w], &mut keep[..w]);
    let (xs, rest) = xyz.split_at_mut(w);
    let (ys, zs) = rest.split_at_mut(w);
    let (ys, zs) = (&mut ys[..w], &mut zs[..w]);
    for i in 0..w {
        let (x, good) = lim.point_flag_with(tri, rays[i], phase[i], order[i], modulation[i]);
        xs[i] = x[0];
        ys[i] = x[1];
        zs[i] = x[2];
        keep[i] = valid[i] & good;
    }
    keep.iter().filter(|&&k| k).count()
}

/// Pixels per run of [`BlockPoints::push_row`]: a run whose pixels are all accepted is
/// copied as it is, one whose pixels are all rejected is skipped.
const RUN: usize = 64;

/// The points of a block of rows. Each row is compacted straight into the block's
/// columns, a run of [`RUN`] pixels at a time: a run of accepted pixels only (inside the
/// face) is appended whole, a run of rejected pixels only (the background) is skipped,
/// and a mixed run writes every pixel at a cursor in the columns' spare capacity that
/// advances by one per accepted point (no branch per pixel). The columns are reserved
/// up front but never filled beforehand.
pub(super) struct BlockPoints {
    pts: Points,
}

impl BlockPoints {
    /// For about `points` points (more are accepted: each row reserves its own room).
    pub fn new(points: usize) -> BlockPoints {
        BlockPoints { pts: Points::with_capacity(points) }
    }

    /// Appends the kept pixels of row `j` (`xyz` as [`triangulate_row`] writes it,
    /// quality `modulation`).
    pub fn push_row(&mut self, j: usize, xyz: &[f32], modulation: &[f32], keep: &[bool]) {
        let w = keep.len();
        let (xs, ys, zs, md) = (&xyz[..w], &xyz[w..2 * w], &xyz[2 * w..3 * w], &modulation[..w]);
        let p = &mut self.pts;
        p.reserve(w);
        let mut i0 = 0;
        while i0 < w {
            let r = i0..(i0 + RUN).min(w);
            i0 = r.end;
            let kept = keep[r.clone()].iter().filter(|&&k| k).count();
            if kept == 0 {
                continue;
            }
            if kept == r.len() {
                p.u.extend(r.clone().map(|i| i as u16));
                p.v.extend(std::iter::repeat_n(j as u16, r.len()));
                p.x.extend_from_slice(&xs[r.clone()]);
                p.y.extend_from_slice(&ys[r.clone()]);
                p.z.extend_from_slice(&zs[r.clone()]);
                p.quality.extend_from_slice(&md[r]);
                continue;
            }
            let n = r.len();
            let m = {
                let (u, v) = (&mut p.u.spare_capacity_mut()[..n], &mut p.v.spare_capacity_mut()[..n]);
                let (x, y) = (&mut p.x.spare_capacity_mut()[..n], &mut p.y.spare_capacity_mut()[..n]);
                let (z, q) = (&mut p.z.spare_capacity_mut()[..n], &mut p.quality.spare_capacity_mut()[..n]);
                let mut m = 0;
                for i in r {
                    // `m <= i - r.start < n`: the slot exists; it is overwritten unless
                    // the pixel is kept.
                    u[m].write(i as u16);
                    v[m].write(j as u16);
                    x[m].write(xs[i]);
                    y[m].write(ys[i]);
                    z[m].write(zs[i]);
                    q[m].write(md[i]);
                    m += usize::from(keep[i]);
                }
                m
            };
            debug_assert!([p.v.len(), p.x.len(), p.y.len(), p.z.len(), p.quality.len()]
                .iter()
                .all(|&l| l == p.u.len()));
            // SAFETY: the six columns always have the same length (every path appends to
            // all six, and `pts` is private), so slots `len .. len + m` of every column
            // are those written above (each slot below the final cursor holds a kept
            // pixel); `m <= n` fits in the row's reserve, of which the earlier runs of the
            // row used at most the run's start `i0 - n` slots.
            unsafe { p.set_len(p.len() + m) }
        }
    }

    pub fn finish(self) -> Points {
        self.pts
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fringe::kernel::simd::{vector_levels, with_cap, Level};
    use crate::rig::Rig;

    /// A row of `w` pixels with phases, orders and modulations spread over the
    /// projector and beyond it, NaN and infinite entries, and a validity pattern with
    /// runs (of 64) of valid pixels only, of invalid pixels only, a mixed run and a run
    /// with a single valid pixel.
    fn row(w: usize, seed: u64) -> (Vec<f32>, Vec<i32>, Vec<f32>, Vec<bool>) {
        let mut state = seed;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut phase: Vec<f32> = (0..w).map(|_| ((next() - 0.5) * TAU) as f32).collect();
        let order: Vec<i32> = (0..w).map(|_| (next() * 44.0) as i32 - 1).collect();
        let mut modulation: Vec<f32> = (0..w).map(|_| next() as f32).collect();
        phase[3] = f32::NAN;
        modulation[4] = f32::INFINITY;
        let valid =
            (0..w).map(|i| matches!(i / 64, 0 | 3 | 5) || (i / 64 == 1 && i % 3 != 0) || i == 4 * 64 + 17).collect();
        (phase, order, modulation, valid)
    }

    /// Every build of the row triangulation gives the same bits and flags as the
    /// portable code.
    #[test]
    fn the_simd_and_portable_row_triangulations_agree_bit_for_bit() {
        let rig = Rig::default_synthetic();
        let tri = Triangulator::new(&rig).unwrap();
        let w = tri.width;
        let lim = Limits { columns: rig.projector.width as f64, z0: 400.0, z1: 1500.0, scale: 24.0 / TAU };
        for (j, seed) in [(0usize, 1u64), (200, 2), (tri.height - 1, 3)] {
            let (phase, order, modulation, valid) = row(w, seed);
            let (mut xyz, mut keep) = (vec![0f32; 3 * w], vec![false; w]);
            let n = triangulate_row_any(&lim, &tri, j * w, &phase, &order, &modulation, &valid, &mut xyz, &mut keep);
            assert!(n > 20 && n < w, "row {j}: some points kept, some not ({n})");
            assert!(!keep[3] && !keep[4]);
            for level in std::iter::once(Level::Portable).chain(vector_levels()) {
                let (mut xyz2, mut keep2) = (vec![0f32; 3 * w], vec![false; w]);
                let n2 = with_cap(level, || {
                    triangulate_row(&lim, &tri, j * w, &phase, &order, &modulation, &valid, &mut xyz2, &mut keep2)
                });
                assert_eq!((n, &keep), (n2, &keep2), "{level:?}, row {j}");
                let bits = |x: &[f32], k: &[bool]| -> Vec<u32> {
                    (0..w).filter(|&i| k[i]).flat_map(|i| [x[i], x[w + i], x[2 * w + i]].map(f32::to_bits)).collect()
                };
                assert_eq!(bits(&xyz, &keep), bits(&xyz2, &keep2), "{level:?}, row {j}");
            }
        }
    }

    /// The compaction keeps exactly the accepted pixels, in order, across whole runs of
    /// accepted and of rejected pixels, mixed runs and a short last run, over several
    /// rows of one block.
    #[test]
    fn push_row_keeps_exactly_the_accepted_pixels_in_order() {
        let w = 330;
        let mut out = BlockPoints::new(16);
        let mut want = Points::default();
        for j in [5usize, 6, 9] {
            let (_, _, modulation, mut keep) = row(w, j as u64);
            keep[w - 1] = j != 6;
            let xyz: Vec<f32> = (0..3 * w).map(|k| (k * 7 + j) as f32).collect();
            out.push_row(j, &xyz, &modulation, &keep);
            for i in (0..w).filter(|&i| keep[i]) {
                want.u.push(i as u16);
                want.v.push(j as u16);
                want.x.push(xyz[i]);
                want.y.push(xyz[w + i]);
                want.z.push(xyz[2 * w + i]);
                want.quality.push(modulation[i]);
            }
        }
        let got = out.finish();
        assert!(want.len() > 3 * 150 && want.len() < 3 * w);
        assert_eq!(got.u, want.u);
        assert_eq!(got.v, want.v);
        assert!(got.x.iter().zip(&want.x).all(|(a, b)| a.to_bits() == b.to_bits()));
        assert_eq!((got.x.len(), got.y, got.z), (want.x.len(), want.y, want.z));
        assert!(got.quality.iter().zip(&want.quality).all(|(a, b)| a.to_bits() == b.to_bits()));
    }
}
