//! A static k-d tree over 3-D points, for the scan distance function's
//! nearest-neighbour and k-nearest-neighbour queries.
//!
//! The points are reordered into tree order once (median splits along the
//! widest axis of each node's bounding box, leaves of at most [`LEAF`]
//! points) and the split planes are stored in heap order, so a query touches
//! two flat arrays and no pointers. Answers are exact and fully determined by
//! the input: distances are squared Euclidean distances summed x, y, z in that
//! order, and ties are broken by the caller's point id (the smaller id wins),
//! so the result never depends on the tree's internal order or on threads.

/// Points per leaf (at most).
pub const LEAF: usize = 8;

/// A static k-d tree; see the module documentation.
#[derive(Clone)]
pub struct KdTree {
    /// Points in tree order.
    pts: Vec<[f64; 3]>,
    /// The caller's id of each point, in tree order.
    ids: Vec<u32>,
    /// Split value of each internal node (heap numbering: the children of
    /// node `i` are `2 i + 1` and `2 i + 2`).
    split: Vec<f64>,
    /// Split axis of each internal node.
    axis: Vec<u8>,
}

/// Squared Euclidean distance, summed x, y, z in that order (the metric of
/// every query; [`super::grid`] uses it too, so that both give the same bits).
#[inline(always)]
pub(crate) fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

impl KdTree {
    /// A tree over `points`, with ids `0..points.len()`. Panics beyond
    /// `u32::MAX` points.
    pub fn new(points: &[[f64; 3]]) -> Self {
        assert!(points.len() <= u32::MAX as usize, "too many points for a k-d tree");
        Self::with_ids(points, (0..points.len() as u32).collect())
    }

    /// A tree over `points`, the point `points[i]` carrying the id `ids[i]`
    /// (ids must be distinct for the tie rule to be a total order).
    pub fn with_ids(points: &[[f64; 3]], ids: Vec<u32>) -> Self {
        assert_eq!(points.len(), ids.len(), "one id per point");
        assert!(points.len() <= u32::MAX as usize, "too many points for a k-d tree");
        let n = points.len();
        let mut items: Vec<([f64; 3], u32)> = points.iter().copied().zip(ids).collect();
        let mut internal = 0usize;
        let mut size = n;
        let mut width = 1usize;
        while size > LEAF {
            internal += width;
            width *= 2;
            size = size.div_ceil(2);
        }
        let mut split = vec![0.0; internal];
        let mut axis = vec![0u8; internal];
        build(&mut items, 0, &mut split, &mut axis);
        let pts = items.iter().map(|it| it.0).collect();
        let ids = items.iter().map(|it| it.1).collect();
        KdTree { pts, ids, split, axis }
    }

    /// Removes the points at these tree positions from every later query
    /// (their coordinates become infinite, so no distance to them is ever
    /// within a bound). The tree keeps its shape: a split plane bounds any
    /// subset of its points.
    pub fn remove(&mut self, positions: impl IntoIterator<Item = usize>) {
        for p in positions {
            self.pts[p] = [f64::INFINITY; 3];
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.pts.len()
    }

    /// Whether the tree holds no point.
    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    /// Points in tree order.
    pub fn points(&self) -> &[[f64; 3]] {
        &self.pts
    }

    /// Ids in tree order.
    pub fn ids(&self) -> &[u32] {
        &self.ids
    }

    /// The nearest point to `q`: its position in tree order and its squared
    /// distance (`None` for an empty tree; position 0 for a query with a NaN
    /// coordinate).
    pub fn nearest(&self, q: &[f64; 3]) -> Option<(usize, f64)> {
        if self.pts.is_empty() {
            return None;
        }
        let mut best = EMPTY;
        self.search(q, |i, d2| {
            if d2 <= best.0 {
                let c = (d2, self.ids[i], i as u32);
                if above(&best, &c) {
                    best = c;
                }
            }
            best.0
        });
        if best == EMPTY {
            return Some((0, dist2(&self.pts[0], q)));
        }
        Some((best.2 as usize, best.0))
    }

    /// The `out.len()` nearest points to `q`, nearest first (ties by id),
    /// as (squared distance, position in tree order). When the tree holds
    /// fewer points, the tail of `out` is `(INFINITY, usize::MAX)`.
    pub fn nearest_k(&self, q: &[f64; 3], out: &mut [(f64, usize)]) {
        self.nearest_k_hinted(q, &[], out);
    }

    /// [`nearest_k`](Self::nearest_k) with a hint: tree positions of `k =
    /// out.len()` distinct points likely to be near `q` (e.g. the previous
    /// query's answers when queries are close to each other). The answer is
    /// the same whatever the hint: the hint's largest distance only bounds
    /// the search from the start (`k` distinct points lie within it, so the
    /// `k` nearest do too), so fewer cells are visited. A hint of another
    /// length is ignored.
    pub fn nearest_k_hinted(&self, q: &[f64; 3], hint: &[usize], out: &mut [(f64, usize)]) {
        let k = out.len();
        if k == 0 {
            return;
        }
        let mut buf = [EMPTY; 32];
        let mut vec = Vec::new();
        let heap: &mut [Cand] = if k <= buf.len() {
            &mut buf[..k]
        } else {
            vec.resize(k, EMPTY);
            &mut vec
        };
        if !self.pts.is_empty() {
            let mut bound = f64::INFINITY;
            if hint.len() == k && hint.iter().all(|&h| h < self.pts.len()) {
                bound = hint.iter().fold(0.0f64, |m, &h| m.max(dist2(&self.pts[h], q)));
                if bound.is_nan() {
                    bound = f64::INFINITY;
                }
            }
            // The first k candidates within the bound fill the list; from
            // then on it is a max-heap of the k best so far, its top the
            // bound.
            let mut filled = 0usize;
            self.search_within(q, bound, |i, d2| {
                if d2 <= bound {
                    if filled < k {
                        heap[filled] = (d2, self.ids[i], i as u32);
                        filled += 1;
                        if filled == k {
                            heapify(heap);
                            bound = heap[0].0;
                        }
                    } else {
                        let c = (d2, self.ids[i], i as u32);
                        if above(&heap[0], &c) {
                            sift_down(heap, c);
                            bound = heap[0].0;
                        }
                    }
                }
                bound
            });
        }
        // Ascending order (insertion sort: k is small).
        for j in 1..k {
            let c = heap[j];
            let mut m = j;
            while m > 0 && above(&heap[m - 1], &c) {
                heap[m] = heap[m - 1];
                m -= 1;
            }
            heap[m] = c;
        }
        for (o, c) in out.iter_mut().zip(heap.iter()) {
            *o =
                if c.1 == u32::MAX && c.0 == f64::INFINITY { (f64::INFINITY, usize::MAX) } else { (c.0, c.2 as usize) };
        }
    }

    /// Depth-first search, near child first, of every leaf whose cell lies
    /// within the current bound of `q`. `visit(position, squared distance)`
    /// is called for every point of such a leaf and returns the bound (the
    /// squared distance beyond which no point is wanted). A cell's squared
    /// distance, the sum of squares of the per-axis distances from `q` to the
    /// cell, is a lower bound of every point's squared distance in it, also
    /// after rounding (each term rounds below the point's term), so the
    /// pruning is exact.
    #[inline(always)]
    fn search(&self, q: &[f64; 3], visit: impl FnMut(usize, f64) -> f64) {
        self.search_within(q, f64::INFINITY, visit)
    }

    /// [`search`](Self::search) starting from the bound `bound`.
    #[inline(always)]
    fn search_within(&self, q: &[f64; 3], mut bound: f64, mut visit: impl FnMut(usize, f64) -> f64) {
        // (node, lo, hi, cell offsets, cell squared distance)
        // At most one entry per level of the tree (<= 32 levels for u32
        // positions); left uninitialised, only pushed entries are read.
        let mut stack: [std::mem::MaybeUninit<Frame>; 64] = [const { std::mem::MaybeUninit::uninit() }; 64];
        let mut top = 0usize;
        let (mut node, mut lo, mut hi, mut off) = (0usize, 0usize, self.pts.len(), [0.0f64; 3]);
        loop {
            while hi - lo > LEAF {
                let mid = lo + (hi - lo) / 2;
                let ax = self.axis[node] as usize;
                let diff = q[ax] - self.split[node];
                let (near, far) = if diff < 0.0 {
                    ((2 * node + 1, lo, mid), (2 * node + 2, mid, hi))
                } else {
                    ((2 * node + 2, mid, hi), (2 * node + 1, lo, mid))
                };
                let mut far_off = off;
                far_off[ax] = diff.abs();
                let b = cell_dist2(&far_off);
                if b <= bound {
                    stack[top].write((far.0 as u32, far.1 as u32, far.2 as u32, far_off, b));
                    top += 1;
                }
                (node, lo, hi) = near;
            }
            for i in lo..hi {
                bound = visit(i, dist2(&self.pts[i], q));
            }
            loop {
                if top == 0 {
                    return;
                }
                top -= 1;
                // SAFETY: entries below `top` were written by the push above.
                let e = unsafe { stack[top].assume_init() };
                if e.4 <= bound {
                    (node, lo, hi, off) = (e.0 as usize, e.1 as usize, e.2 as usize, e.3);
                    break;
                }
            }
        }
    }
}

impl KdTree {
    /// Every point that can be the nearest point of some query in the box
    /// `[c - h, c + h]`: with `R^2` the smallest, over the points, squared
    /// distance from a point to the farthest corner of the box (every query
    /// in the box has a point within `R`), the points whose squared distance
    /// to the box is at most `R^2 (1 + slack)`, appended to `out` as tree
    /// positions in tree order. The answer is exact for any `slack >= 0`
    /// (a superset of the needed points); a small positive `slack` covers
    /// the rounding of the caller's later distance comparisons. Removed
    /// points are never returned. Returns `R^2` (infinite for an empty tree).
    /// `found` is scratch space (cleared).
    pub fn box_candidates(
        &self,
        c: &[f64; 3],
        h: &[f64; 3],
        slack: f64,
        found: &mut Vec<(u32, f64)>,
        out: &mut Vec<u32>,
    ) -> f64 {
        let first = out.len();
        let mut r2 = f64::INFINITY;
        let mut bound = f64::INFINITY;
        found.clear();
        self.search_box(c, h, |i| {
            let p = &self.pts[i];
            let mut lo2 = 0.0;
            let mut hi2 = 0.0;
            for a in 0..3 {
                let e = (p[a] - c[a]).abs();
                let l = (e - h[a]).max(0.0);
                let u = e + h[a];
                lo2 += l * l;
                hi2 += u * u;
            }
            if hi2 < r2 {
                r2 = hi2;
                bound = r2 * (1.0 + slack);
            }
            if lo2 <= bound && lo2 < f64::INFINITY {
                found.push((i as u32, lo2));
            }
            bound
        });
        out.extend(found.iter().filter(|f| f.1 <= bound).map(|f| f.0));
        out[first..].sort_unstable();
        r2
    }

    /// Depth-first search, near child first (by the box centre), of every
    /// leaf whose cell lies within the current bound of the box `[c - h, c +
    /// h]` (squared distance from box to cell, a lower bound of the squared
    /// distance from the box to every point of the cell). `visit(position)`
    /// is called for every point of such a leaf and returns the bound.
    fn search_box(&self, c: &[f64; 3], h: &[f64; 3], mut visit: impl FnMut(usize) -> f64) {
        let mut stack: Vec<Frame> = Vec::with_capacity(64);
        let mut bound = f64::INFINITY;
        let (mut node, mut lo, mut hi, mut off) = (0usize, 0usize, self.pts.len(), [0.0f64; 3]);
        loop {
            while hi - lo > LEAF {
                let mid = lo + (hi - lo) / 2;
                let ax = self.axis[node] as usize;
                let diff = c[ax] - self.split[node];
                let (near, far) = if diff < 0.0 {
                    ((2 * node + 1, lo, mid), (2 * node + 2, mid, hi))
                } else {
                    ((2 * node + 2, mid, hi), (2 * node + 1, lo, mid))
                };
                let mut far_off = off;
                far_off[ax] = (diff.abs() - h[ax]).max(0.0);
                let b = cell_dist2(&far_off);
                if b <= bound {
                    stack.push((far.0 as u32, far.1 as u32, far.2 as u32, far_off, b));
                }
                (node, lo, hi) = near;
            }
            for i in lo..hi {
                bound = visit(i);
            }
            loop {
                let Some(e) = stack.pop() else { return };
                if e.4 <= bound {
                    (node, lo, hi, off) = (e.0 as usize, e.1 as usize, e.2 as usize, e.3);
                    break;
                }
            }
        }
    }
}

/// A pending cell of the search: node, point range, per-axis offsets from
/// the query, squared distance.
type Frame = (u32, u32, u32, [f64; 3], f64);

/// A candidate answer: squared distance, id, position in tree order.
type Cand = (f64, u32, u32);

/// The empty candidate, above every real one.
const EMPTY: Cand = (f64::INFINITY, u32::MAX, u32::MAX);

/// `a` comes after `b` in the total order of answers (squared distance,
/// then id).
#[inline(always)]
fn above(a: &Cand, b: &Cand) -> bool {
    a.0 > b.0 || (a.0 == b.0 && a.1 > b.1)
}

/// Orders a full list of candidates into a max-heap.
fn heapify(heap: &mut [Cand]) {
    for i in (0..heap.len() / 2).rev() {
        let c = heap[i];
        sift_down_from(heap, i, c);
    }
}

/// Replaces the top of a max-heap by `c` and restores the heap.
#[inline(always)]
fn sift_down(heap: &mut [Cand], c: Cand) {
    sift_down_from(heap, 0, c);
}

/// Puts `c` at slot `i` of a heap whose subtrees below `i` are heaps, and
/// sifts it down.
#[inline(always)]
fn sift_down_from(heap: &mut [Cand], mut i: usize, c: Cand) {
    let k = heap.len();
    loop {
        let l = 2 * i + 1;
        if l >= k {
            break;
        }
        let r = l + 1;
        let big = if r < k && above(&heap[r], &heap[l]) { r } else { l };
        if above(&heap[big], &c) {
            heap[i] = heap[big];
            i = big;
        } else {
            break;
        }
    }
    heap[i] = c;
}

#[inline(always)]
fn cell_dist2(off: &[f64; 3]) -> f64 {
    off[0] * off[0] + off[1] * off[1] + off[2] * off[2]
}

/// Orders `items` into tree order below `node` and records the node's
/// split. Every item left of the median is <= the split value along the axis
/// and every item right of it >= (by (coordinate, id)).
fn build(items: &mut [([f64; 3], u32)], node: usize, split: &mut [f64], axis: &mut [u8]) {
    let n = items.len();
    if n <= LEAF {
        return;
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for it in items.iter() {
        for a in 0..3 {
            lo[a] = lo[a].min(it.0[a]);
            hi[a] = hi[a].max(it.0[a]);
        }
    }
    let mut ax = 0;
    for a in 1..3 {
        if hi[a] - lo[a] > hi[ax] - lo[ax] {
            ax = a;
        }
    }
    let mid = n / 2;
    items.select_nth_unstable_by(mid, |a, b| a.0[ax].total_cmp(&b.0[ax]).then(a.1.cmp(&b.1)));
    split[node] = items[mid].0[ax];
    axis[node] = ax as u8;
    let (left, right) = items.split_at_mut(mid);
    build(left, 2 * node + 1, split, axis);
    build(right, 2 * node + 2, split, axis);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(n: usize, seed: u64) -> Vec<[f64; 3]> {
        let mut s = seed;
        let mut r = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 11) as f64) / ((1u64 << 53) as f64)
        };
        (0..n).map(|_| [100.0 * r() - 50.0, 80.0 * r(), 700.0 + 10.0 * r()]).collect()
    }

    fn brute(pts: &[[f64; 3]], q: &[f64; 3], k: usize) -> Vec<(f64, u32)> {
        let mut all: Vec<(f64, u32)> = pts.iter().enumerate().map(|(i, p)| (dist2(p, q), i as u32)).collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        all.truncate(k);
        all
    }

    #[test]
    fn nearest_and_k_nearest_match_brute_force() {
        for n in [1usize, 5, 8, 9, 17, 100, 1000] {
            let pts = cloud(n, n as u64);
            let t = KdTree::new(&pts);
            for q in cloud(50, 99) {
                let (pos, d2) = t.nearest(&q).unwrap();
                let b = brute(&pts, &q, 1);
                assert_eq!((d2, t.ids()[pos]), b[0]);
                for k in [1usize, 3, 13] {
                    let mut out = vec![(0.0, 0); k];
                    t.nearest_k(&q, &mut out);
                    let want = brute(&pts, &q, k);
                    for (j, o) in out.iter().enumerate() {
                        if j < want.len() {
                            assert_eq!((o.0, t.ids()[o.1]), want[j]);
                        } else {
                            assert_eq!(*o, (f64::INFINITY, usize::MAX));
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn ties_go_to_the_smallest_id() {
        // A grid with many equal distances, ids in a scrambled order.
        let mut pts = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                pts.push([i as f64, j as f64, 0.0]);
            }
        }
        let ids: Vec<u32> = (0..100u32).map(|i| (i * 37) % 100).collect();
        let t = KdTree::with_ids(&pts, ids.clone());
        let q = [4.5, 4.5, 0.0];
        let mut out = vec![(0.0, 0); 6];
        t.nearest_k(&q, &mut out);
        let mut want: Vec<(f64, u32)> = pts.iter().zip(&ids).map(|(p, &id)| (dist2(p, &q), id)).collect();
        want.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let got: Vec<(f64, u32)> = out.iter().map(|o| (o.0, t.ids()[o.1])).collect();
        assert_eq!(got, want[..6].to_vec());
        let (pos, _) = t.nearest(&q).unwrap();
        assert_eq!(t.ids()[pos], want[0].1);
    }

    #[test]
    fn box_candidates_hold_every_nearest_point_of_the_box() {
        let pts = cloud(2000, 5);
        let mut t = KdTree::new(&pts);
        // Remove a few points: they must never come back.
        t.remove([3usize, 10, 400]);
        let removed: Vec<u32> = [3usize, 10, 400].iter().map(|&p| t.ids()[p]).collect();
        let live: Vec<(usize, [f64; 3])> =
            t.points().iter().copied().enumerate().filter(|(_, p)| p[0].is_finite()).collect();
        let mut s = 17u64;
        let mut r = move || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 11) as f64) / ((1u64 << 53) as f64)
        };
        let (mut scratch, mut out) = (Vec::new(), Vec::new());
        for _ in 0..40 {
            let c = [100.0 * r() - 50.0, 80.0 * r(), 700.0 + 10.0 * r() + 6.0 * r() - 3.0];
            let h = [0.5 + 3.0 * r(), 0.5 + 3.0 * r(), 0.5 + 3.0 * r()];
            out.clear();
            let r2 = t.box_candidates(&c, &h, 0.0, &mut scratch, &mut out);
            assert!(out.windows(2).all(|w| w[0] < w[1]), "tree order");
            assert!(out.iter().all(|&p| !removed.contains(&t.ids()[p as usize])));
            // R^2 and the list by brute force.
            let bounds = |p: &[f64; 3]| {
                let (mut l, mut u) = (0.0f64, 0.0f64);
                for a in 0..3 {
                    let e = (p[a] - c[a]).abs();
                    l += (e - h[a]).max(0.0).powi(2);
                    u += (e + h[a]).powi(2);
                }
                (l, u)
            };
            let want_r2 = live.iter().map(|(_, p)| bounds(p).1).fold(f64::INFINITY, f64::min);
            assert!((r2 - want_r2).abs() <= 1e-9 * want_r2);
            let want: Vec<u32> = live.iter().filter(|(_, p)| bounds(p).0 <= r2).map(|(i, _)| *i as u32).collect();
            assert_eq!(out, want);
            // Every query in the box has its nearest point in the list.
            for _ in 0..20 {
                let q = [0, 1, 2].map(|a| c[a] + h[a] * (2.0 * r() - 1.0));
                let (pos, _) = t.nearest(&q).unwrap();
                assert!(out.contains(&(pos as u32)));
            }
        }
    }

    #[test]
    fn empty_tree() {
        let t = KdTree::new(&[]);
        assert!(t.is_empty());
        assert!(t.nearest(&[0.0; 3]).is_none());
        let mut out = vec![(0.0, 0); 2];
        t.nearest_k(&[0.0; 3], &mut out);
        assert_eq!(out[0], (f64::INFINITY, usize::MAX));
    }
}
