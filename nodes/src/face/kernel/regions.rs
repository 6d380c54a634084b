//! Region rules of the generic face model (hard ids on the base level) and the smooth
//! per-region weights derived from them by graph distance.

use super::FaceError;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// Region names, in id order. `_L` / `_R` are the subject's left (+X) and right (-X).
pub const REGION_NAMES: [&str; 14] = [
    "lips_upper",
    "lips_lower",
    "mouth_corner_L",
    "mouth_corner_R",
    "cheek_L",
    "cheek_R",
    "jaw",
    "chin",
    "nose",
    "eye_L",
    "eye_R",
    "brow_L",
    "brow_R",
    "forehead",
];

/// Region id by name.
pub fn region_id(name: &str) -> Option<usize> {
    REGION_NAMES.iter().position(|n| *n == name)
}

/// Landmark vertices and loops the rules need (indices into the base mesh).
pub(crate) struct RuleInputs<'a> {
    /// Positions in mm with MediaPipe's axes (scaled canonical, before pitch/translation).
    pub pos: &'a [[f64; 3]],
    pub lips_outer: &'a [u32],
    pub lips_inner: &'a [u32],
    pub left_eye: &'a [u32],
    pub right_eye: &'a [u32],
    pub left_brow: Vec<u32>,
    pub right_brow: Vec<u32>,
    pub nose_set: &'a [u32],
    pub corner_r: u32,
    pub corner_l: u32,
    pub inner_corner_r: u32,
    pub inner_corner_l: u32,
    pub labrale_sup: u32,
    pub labrale_inf: u32,
    pub subnasale: u32,
    pub nasion: u32,
    pub alar_r: u32,
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn dist_to_set(pos: &[[f64; 3]], p: [f64; 3], set: &[u32]) -> f64 {
    set.iter().map(|&i| dist(p, pos[i as usize])).fold(f64::INFINITY, f64::min)
}

/// Even-odd point-in-polygon test in the (x, y) projection.
fn in_polygon_xy(pos: &[[f64; 3]], poly: &[u32], p: [f64; 3]) -> bool {
    let mut inside = false;
    let n = poly.len();
    for j in 0..n {
        let a = pos[poly[j] as usize];
        let b = pos[poly[(j + n - 1) % n] as usize];
        if (a[1] > p[1]) != (b[1] > p[1]) && p[0] < (b[0] - a[0]) * (p[1] - a[1]) / (b[1] - a[1]) + a[0] {
            inside = !inside;
        }
    }
    inside
}

/// Piecewise-linear y(x) through a chain of vertices (sorted by x, clamped at the ends).
fn chain_y(pos: &[[f64; 3]], chain: &[u32], x: f64) -> f64 {
    let mut pts: Vec<[f64; 2]> = chain.iter().map(|&i| [pos[i as usize][0], pos[i as usize][1]]).collect();
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]));
    if x <= pts[0][0] {
        return pts[0][1];
    }
    for w in pts.windows(2) {
        if x <= w[1][0] {
            let d = w[1][0] - w[0][0];
            let t = if d > 0.0 { (x - w[0][0]) / d } else { 0.0 };
            return w[0][1] + t * (w[1][1] - w[0][1]);
        }
    }
    pts[pts.len() - 1][1]
}

/// Splits the closed inner-lip loop at the two inner mouth corners into the chain that
/// contains the higher midpoint (upper lip) and the other (lower lip).
fn split_inner(pos: &[[f64; 3]], lp: &[u32], c1: u32, c2: u32) -> Result<(Vec<u32>, Vec<u32>), FaceError> {
    let n = lp.len();
    let i1 = lp.iter().position(|&v| v == c1);
    let i2 = lp.iter().position(|&v| v == c2);
    let (i1, i2) = match (i1, i2) {
        (Some(a), Some(b)) => (a, b),
        _ => return Err(FaceError::Model("the inner mouth corners are not on the lips_inner loop".into())),
    };
    let mut a = Vec::new();
    let mut k = i1;
    loop {
        a.push(lp[k]);
        if k == i2 {
            break;
        }
        k = (k + 1) % n;
    }
    let mut b = Vec::new();
    let mut k = i2;
    loop {
        b.push(lp[k]);
        if k == i1 {
            break;
        }
        k = (k + 1) % n;
    }
    let mean_y = |c: &Vec<u32>| c.iter().map(|&v| pos[v as usize][1]).sum::<f64>() / c.len() as f64;
    Ok(if mean_y(&a) >= mean_y(&b) { (a, b) } else { (b, a) })
}

/// Hard region id of every base vertex, by the rules of API.md (first matching rule wins).
pub(crate) fn base_regions(r: &RuleInputs) -> Result<Vec<usize>, FaceError> {
    let pos = r.pos;
    let n = pos.len();
    let id = |s: &str| region_id(s).unwrap_or(0);
    let p = |i: u32| pos[i as usize];
    let (upper, lower) = split_inner(pos, r.lips_inner, r.inner_corner_r, r.inner_corner_l)?;
    let on_outer: std::collections::HashSet<u32> = r.lips_outer.iter().copied().collect();
    let nose_set: std::collections::HashSet<u32> = r.nose_set.iter().copied().collect();
    let (yn, ya, ys) = (p(r.nasion)[1], p(r.alar_r)[1], p(r.subnasale)[1]);
    let (y_lsup, y_linf) = (p(r.labrale_sup)[1], p(r.labrale_inf)[1]);
    let corner_x = 0.5 * (p(r.corner_l)[0] - p(r.corner_r)[0]).abs();
    let corner_y = 0.5 * (p(r.corner_l)[1] + p(r.corner_r)[1]);
    let mut out = vec![usize::MAX; n];
    for v in 0..n {
        let q = pos[v];
        let (x, y) = (q[0], q[1]);
        let lips = on_outer.contains(&(v as u32)) || in_polygon_xy(pos, r.lips_outer, q);
        let nose_half_width = if y > ya { 9.0 + 7.0 * (yn - y) / (yn - ya) } else { 16.0 };
        let region = if dist_to_set(pos, q, r.left_eye) <= 10.0 {
            id("eye_L")
        } else if dist_to_set(pos, q, r.right_eye) <= 10.0 {
            id("eye_R")
        } else if dist_to_set(pos, q, &r.left_brow) <= 10.0 {
            id("brow_L")
        } else if dist_to_set(pos, q, &r.right_brow) <= 10.0 {
            id("brow_R")
        } else if dist(q, p(r.corner_l)) <= 9.0 {
            id("mouth_corner_L")
        } else if dist(q, p(r.corner_r)) <= 9.0 {
            id("mouth_corner_R")
        } else if lips {
            let mid = 0.5 * (chain_y(pos, &upper, x) + chain_y(pos, &lower, x));
            if y > mid {
                id("lips_upper")
            } else {
                id("lips_lower")
            }
        } else if x.abs() <= 10.0 && y <= ys && y >= y_lsup {
            id("lips_upper")
        } else if nose_set.contains(&(v as u32)) || (x.abs() <= nose_half_width && y <= yn && y >= ys - 2.0) {
            id("nose")
        } else if y >= yn {
            id("forehead")
        } else if y < y_linf && x.abs() <= corner_x {
            id("chin")
        } else if y < corner_y {
            id("jaw")
        } else if x >= 0.0 {
            id("cheek_L")
        } else {
            id("cheek_R")
        };
        out[v] = region;
    }
    Ok(out)
}

#[derive(PartialEq)]
struct Item(f64, u32);
impl Eq for Item {}
impl PartialOrd for Item {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Item {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.total_cmp(&self.0).then_with(|| o.1.cmp(&self.1))
    }
}

/// Multi-source Dijkstra distance (along mesh edges, mm) from a vertex set.
pub(crate) fn graph_distance(pos: &[[f64; 3]], adj: &[Vec<u32>], sources: &[u32]) -> Vec<f64> {
    let mut d = vec![f64::INFINITY; pos.len()];
    let mut heap = BinaryHeap::new();
    for &s in sources {
        d[s as usize] = 0.0;
        heap.push(Item(0.0, s));
    }
    while let Some(Item(dv, v)) = heap.pop() {
        if dv > d[v as usize] {
            continue;
        }
        for &u in &adj[v as usize] {
            let nd = dv + dist(pos[v as usize], pos[u as usize]);
            if nd < d[u as usize] {
                d[u as usize] = nd;
                heap.push(Item(nd, u));
            }
        }
    }
    d
}

/// Soft region weights (row-major, `REGION_NAMES.len()` per vertex): w_r(v) proportional to
/// exp(-d_r(v)^2 / (2 sigma^2)), d_r the graph distance to region r, normalised to sum 1.
pub(crate) fn soft_weights(pos: &[[f64; 3]], adj: &[Vec<u32>], hard: &[usize], sigma: f64) -> Vec<f64> {
    let nr = REGION_NAMES.len();
    let n = pos.len();
    let mut w = vec![0.0; n * nr];
    for r in 0..nr {
        let src: Vec<u32> = (0..n as u32).filter(|&v| hard[v as usize] == r).collect();
        if src.is_empty() {
            continue;
        }
        let d = graph_distance(pos, adj, &src);
        for v in 0..n {
            w[v * nr + r] = if d[v].is_finite() { (-(d[v] * d[v]) / (2.0 * sigma * sigma)).exp() } else { 0.0 };
        }
    }
    for v in 0..n {
        let row = &mut w[v * nr..(v + 1) * nr];
        let s: f64 = row.iter().sum();
        if s > 0.0 {
            row.iter_mut().for_each(|x| *x /= s);
        } else {
            row.iter_mut().for_each(|x| *x = 0.0);
            row[hard[v]] = 1.0;
        }
    }
    w
}

/// Hard id as the arg-max of a weight row (ties go to the lower id).
pub(crate) fn argmax_row(row: &[f64]) -> usize {
    let mut best = 0;
    for (i, &x) in row.iter().enumerate() {
        if x > row[best] {
            best = i;
        }
    }
    best
}
