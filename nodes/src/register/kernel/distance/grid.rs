//! A narrow-band voxel grid that answers the scan distance function's
//! nearest-point queries without a tree search, with exactly the k-d tree's
//! answers.
//!
//! # Design
//!
//! The distance function of [`super::ScanDistance`] at `q` is the
//! point-to-plane distance to the plane of the nearest kept point `p(q)`;
//! everything after the choice of `p(q)` (distance, normal, flags) is a few
//! arithmetic operations on the stored plane. So the grid stores, per voxel
//! cell, the short list of kept points that can be the nearest point of some
//! query inside the cell, and a query scans that list with the tree's metric
//! and tie rule (squared distance summed x, y, z, then the smaller scan
//! index). The answer is the tree's answer bit for bit, so the distance, the
//! normal and both flags are too, and switching between the two is a pure
//! speed choice.
//!
//! This is the "candidate list" variant of the classic narrow-band distance
//! grids (narrow-band level sets store values only near the interface, Adalsteinsson
//! and Sethian 1995; closest-point grids store a surface point per cell, as in
//! Mauch's closest point transform, 2003). Storing the
//! distance and gradient per corner with trilinear interpolation would be
//! cheaper to query but not exact (the point-to-plane function jumps where the
//! nearest point changes, and the rim / off-surface flags are discrete);
//! storing one nearest point per cell would be exact only at the cell
//! centre. The candidate list keeps exactness at the price of a few dozen
//! distance evaluations per query.
//!
//! Layout: cells of side `cell` over the bounding box of the kept points
//! padded by the band, indexed by a dense directory of blocks of 4 x 4 x 4
//! cells; only blocks that hold band cells are allocated (a sparse, blocked
//! array: a face scan of ~37,000 mm^2 touches a few percent of its bounding
//! box). The band is every cell within `ceil(band / cell)` cells (in each
//! axis) of a cell that holds a kept point, so it covers at least every query
//! within `band` mm of the data.
//!
//! Candidate lists (exact, band-limited): for a cell box `B`, let `R` be the
//! smallest distance from a kept point to the farthest corner of `B`; every
//! query in `B` has a kept point within `R`, so its nearest point lies within
//! `R` of `B`. The list is every kept point whose distance to `B` is at most
//! `R`, found in one k-d tree traversal ([`KdTree::box_candidates`]). The box
//! is inflated by a margin far above rounding (1e-9 times the largest
//! coordinate) and `R^2` by a relative 1e-9, so the list also covers the
//! rounding of the cell lookup and of the query's own comparisons.
//!
//! Fallback: a query outside the band (or in a cell whose list would exceed
//! `max_candidates` points, far from the surface) is answered by the k-d
//! tree, so every query gets the same answer as without the grid; a query with
//! a NaN or infinite coordinate too.

use super::kdtree::{dist2, KdTree};
use super::DistanceError;
use rayon::prelude::*;

/// Parameters of the narrow-band grid.
#[derive(Debug, Clone, PartialEq)]
pub struct GridParams {
    /// Cell side (mm). Default 1 mm (about 1.5 point spacings of a
    /// ~75K-point face scan): smaller cells mean shorter lists but more
    /// cells to build.
    pub cell: f64,
    /// Half-width of the band (mm): cells within `ceil(band / cell)` cells of
    /// the data are stored. Default 2 mm, covering the fit's band samples
    /// (clones at +-1.5 mm) at a model-to-scan distance up to 0.5 mm and
    /// most of them up to 1.5 mm (`ceil` and the cell's own width widen it).
    pub band: f64,
    /// Cells whose candidate list would be longer are left to the tree.
    /// Default 96.
    pub max_candidates: usize,
}

impl GridParams {
    /// Checks the parameters.
    pub fn validate(&self) -> Result<(), DistanceError> {
        let bad = |s: String| Err(DistanceError::BadParameter(s));
        if !(self.cell.is_finite() && self.cell > 0.0) {
            return bad(format!("grid cell must be positive and finite, got {}", self.cell));
        }
        if !(self.band.is_finite() && self.band >= 0.0) {
            return bad(format!("grid band must be finite and >= 0, got {}", self.band));
        }
        if self.max_candidates == 0 {
            return bad("grid max_candidates must be at least 1".into());
        }
        Ok(())
    }
}

impl Default for GridParams {
    fn default() -> Self {
        Self { cell: 1.0, band: 2.0, max_candidates: 96 }
    }
}

/// Cells per block side.
const B: usize = 4;
/// Cells per block.
const B3: usize = B * B * B;
/// An empty directory or cell slot.
const NONE: u32 = u32::MAX;
/// A band cell whose list is not built yet.
const MARK: u32 = u32::MAX - 1;
/// Largest directory (blocks over the bounding box).
const MAX_BLOCKS: usize = 1 << 26;
/// Largest number of band cells (list numbers are u32).
const MAX_CELLS: usize = 1 << 30;
/// Relative slack on the squared list radius.
const SLACK: f64 = 1e-9;

/// Size statistics of a built grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GridStats {
    /// Band cells with a candidate list.
    pub cells: usize,
    /// Band cells left to the tree (list longer than `max_candidates`).
    pub fallback_cells: usize,
    /// Allocated blocks of 4 x 4 x 4 cells.
    pub blocks: usize,
    /// Total candidate entries over all lists.
    pub candidates: usize,
}

/// The narrow-band grid over the kept points of a k-d tree.
#[derive(Clone)]
pub(crate) struct Grid {
    origin: [f64; 3],
    inv_cell: f64,
    /// Cells per axis.
    cells: [usize; 3],
    /// Directory blocks per axis.
    blocks: [usize; 3],
    /// Per directory block: its block number, or NONE.
    dir: Vec<u32>,
    /// Per allocated block, B3 cell slots: list number, or NONE.
    slots: Vec<u32>,
    /// List `l` is `cand[starts[l]..starts[l + 1]]`.
    starts: Vec<u32>,
    /// Tree positions, each list in tree order.
    cand: Vec<u32>,
    fallback_cells: usize,
}

impl Grid {
    /// Builds the grid over the points of `tree` that are not removed.
    pub(crate) fn build(tree: &KdTree, params: &GridParams) -> Result<Self, DistanceError> {
        let bad = |s: String| Err(DistanceError::BadParameter(s));
        params.validate()?;
        let cell = params.cell;
        let pts = tree.points();
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in pts.iter().filter(|p| p[0].is_finite()) {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        if lo[0].is_nan() || hi[0].is_nan() || lo[0] > hi[0] {
            return Err(DistanceError::TooFewPoints { got: 0, need: 1 });
        }
        let kf = (params.band / cell).ceil();
        let mut cells = [0usize; 3];
        let mut origin = [0.0; 3];
        let mut scale: f64 = 1.0;
        for a in 0..3 {
            let n = ((hi[a] - lo[a]) / cell).floor() + 1.0 + 2.0 * kf;
            if n.is_nan() || n > 1e9 {
                return bad(format!("grid cell {cell} mm is too small for the scan's extent"));
            }
            cells[a] = n as usize;
            origin[a] = lo[a] - kf * cell;
            scale = scale.max(lo[a].abs()).max(hi[a].abs()).max(origin[a].abs());
        }
        let k = kf as usize;
        let blocks = cells.map(|c| c.div_ceil(B));
        let nblocks = blocks[0].checked_mul(blocks[1]).and_then(|v| v.checked_mul(blocks[2]));
        let nblocks = match nblocks {
            Some(v) if v <= MAX_BLOCKS => v,
            _ => {
                return bad(format!(
                    "grid of {} x {} x {} cells of {cell} mm exceeds {MAX_BLOCKS} blocks: use larger cells",
                    cells[0], cells[1], cells[2]
                ))
            }
        };
        let inv_cell = 1.0 / cell;
        let mut g = Grid {
            origin,
            inv_cell,
            cells,
            blocks,
            dir: vec![NONE; nblocks],
            slots: Vec::new(),
            starts: Vec::new(),
            cand: Vec::new(),
            fallback_cells: 0,
        };

        // Occupied cells, sorted and distinct.
        let mut occ: Vec<[usize; 3]> = pts
            .iter()
            .filter(|p| p[0].is_finite())
            .map(|p| {
                let mut c = [0usize; 3];
                for a in 0..3 {
                    let t = ((p[a] - origin[a]) * inv_cell).floor();
                    c[a] = (t.max(0.0) as usize).min(cells[a] - 1);
                }
                c
            })
            .collect();
        occ.sort_unstable_by_key(|c| (c[2], c[1], c[0]));
        occ.dedup();
        // Mark the band: every cell within k cells per axis of an occupied one.
        let mut block_pos: Vec<[usize; 3]> = Vec::new();
        let mut marked = 0usize;
        for c in &occ {
            let r = |a: usize| c[a].saturating_sub(k)..=(c[a] + k).min(cells[a] - 1);
            for z in r(2) {
                for y in r(1) {
                    for x in r(0) {
                        let bi = g.block_index([x, y, z]);
                        if g.dir[bi] == NONE {
                            g.dir[bi] = block_pos.len() as u32;
                            block_pos.push([x / B, y / B, z / B]);
                            g.slots.resize(g.slots.len() + B3, NONE);
                        }
                        let s = g.dir[bi] as usize * B3 + local_index([x, y, z]);
                        if g.slots[s] == NONE {
                            g.slots[s] = MARK;
                            marked += 1;
                        }
                    }
                }
            }
        }
        if marked > MAX_CELLS {
            return bad(format!("grid band of {marked} cells is too large: use larger cells or a narrower band"));
        }
        // The band cells in slot order, with their cell coordinates.
        let band: Vec<(u32, [usize; 3])> = g
            .slots
            .iter()
            .enumerate()
            .filter(|(_, &s)| s == MARK)
            .map(|(s, _)| {
                let bp = block_pos[s / B3];
                let l = s % B3;
                (s as u32, [bp[0] * B + l % B, bp[1] * B + (l / B) % B, bp[2] * B + l / (B * B)])
            })
            .collect();
        // Candidate lists, in parallel over fixed chunks, joined in order.
        let margin = 1e-9 * scale;
        let h = [0.5 * cell + margin; 3];
        let maxc = params.max_candidates;
        let chunks: Vec<(Vec<u32>, Vec<u32>)> = band
            .par_chunks(256)
            .map(|chunk| {
                let mut lens = Vec::with_capacity(chunk.len());
                let mut flat = Vec::new();
                let mut scratch = Vec::new();
                for (_, c) in chunk {
                    let centre = [0, 1, 2].map(|a| origin[a] + (c[a] as f64 + 0.5) * cell);
                    let before = flat.len();
                    tree.box_candidates(&centre, &h, SLACK, &mut scratch, &mut flat);
                    let n = flat.len() - before;
                    if n == 0 || n > maxc {
                        flat.truncate(before);
                        lens.push(NONE);
                    } else {
                        lens.push(n as u32);
                    }
                }
                (lens, flat)
            })
            .collect();
        let total: usize = chunks.iter().map(|c| c.1.len()).sum();
        if total >= u32::MAX as usize {
            return bad(format!("grid candidate lists hold {total} entries: use smaller cells or a narrower band"));
        }
        g.cand.reserve_exact(total);
        g.starts.push(0);
        let mut bi = 0usize;
        for (lens, flat) in chunks {
            g.cand.extend_from_slice(&flat);
            for len in lens {
                let slot = band[bi].0 as usize;
                bi += 1;
                if len == NONE {
                    g.slots[slot] = NONE;
                    g.fallback_cells += 1;
                } else {
                    g.slots[slot] = (g.starts.len() - 1) as u32;
                    let last = *g.starts.last().unwrap_or(&0);
                    g.starts.push(last + len);
                }
            }
        }
        Ok(g)
    }

    #[inline(always)]
    fn block_index(&self, c: [usize; 3]) -> usize {
        ((c[2] / B) * self.blocks[1] + c[1] / B) * self.blocks[0] + c[0] / B
    }

    /// The candidate list of the cell of `q`, if `q` is in the band.
    #[inline(always)]
    fn list(&self, q: &[f64; 3]) -> Option<&[u32]> {
        let mut c = [0usize; 3];
        for a in 0..3 {
            let t = (q[a] - self.origin[a]) * self.inv_cell;
            // False for NaN.
            if !(t >= 0.0 && t < self.cells[a] as f64) {
                return None;
            }
            c[a] = t as usize;
        }
        let b = self.dir[self.block_index(c)];
        if b == NONE {
            return None;
        }
        let l = self.slots[b as usize * B3 + local_index(c)];
        if l == NONE {
            return None;
        }
        Some(&self.cand[self.starts[l as usize] as usize..self.starts[l as usize + 1] as usize])
    }

    /// The nearest kept point of `q` (tree position, squared distance) with
    /// the tree's metric and tie rule, or `None` outside the band.
    #[inline]
    pub(crate) fn nearest(&self, tree: &KdTree, q: &[f64; 3]) -> Option<(usize, f64)> {
        let list = self.list(q)?;
        let pts = tree.points();
        let ids = tree.ids();
        let mut best = (f64::INFINITY, u32::MAX, usize::MAX);
        for &pos in list {
            let pos = pos as usize;
            let d2 = dist2(&pts[pos], q);
            if d2 < best.0 || (d2 == best.0 && ids[pos] < best.1) {
                best = (d2, ids[pos], pos);
            }
        }
        Some((best.2, best.0))
    }

    /// Whether a query at `q` is answered by the grid.
    pub(crate) fn covers(&self, q: &[f64; 3]) -> bool {
        self.list(q).is_some()
    }

    pub(crate) fn stats(&self) -> GridStats {
        GridStats {
            cells: self.starts.len().saturating_sub(1),
            fallback_cells: self.fallback_cells,
            blocks: self.slots.len() / B3,
            candidates: self.cand.len(),
        }
    }

    /// The candidate list of every band cell, in slot order (tests).
    #[cfg(test)]
    pub(crate) fn lists(&self) -> Vec<&[u32]> {
        self.slots
            .iter()
            .filter(|&&l| l != NONE)
            .map(|&l| &self.cand[self.starts[l as usize] as usize..self.starts[l as usize + 1] as usize])
            .collect()
    }
}

#[inline(always)]
fn local_index(c: [usize; 3]) -> usize {
    ((c[2] % B) * B + c[1] % B) * B + c[0] % B
}
