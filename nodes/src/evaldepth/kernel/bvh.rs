//! Bounding-volume hierarchy over triangles for exact closest-point queries.

use super::EvalError;

type V3 = [f64; 3];

#[inline]
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
fn add_scaled(a: V3, b: V3, s: f64) -> V3 {
    [a[0] + b[0] * s, a[1] + b[1] * s, a[2] + b[2] * s]
}

/// Closest point to `p` on triangle (a, b, c), by the Voronoi-region case analysis
/// (Ericson, Real-Time Collision Detection, 5.1.5). Degenerate triangles fall into an
/// edge or vertex region, so the answer is always finite for finite input.
pub fn closest_point_on_triangle(p: V3, a: V3, b: V3, c: V3) -> V3 {
    let ab = sub(b, a);
    let ac = sub(c, a);
    let ap = sub(p, a);
    let d1 = dot(ab, ap);
    let d2 = dot(ac, ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = sub(p, b);
    let d3 = dot(ab, bp);
    let d4 = dot(ac, bp);
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let den = d1 - d3;
        let v = if den > 0.0 { d1 / den } else { 0.0 };
        return add_scaled(a, ab, v);
    }
    let cp = sub(p, c);
    let d5 = dot(ab, cp);
    let d6 = dot(ac, cp);
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let den = d2 - d6;
        let w = if den > 0.0 { d2 / den } else { 0.0 };
        return add_scaled(a, ac, w);
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let den = (d4 - d3) + (d5 - d6);
        let w = if den > 0.0 { (d4 - d3) / den } else { 0.0 };
        return add_scaled(b, sub(c, b), w);
    }
    let den = va + vb + vc;
    if den.abs() < 1e-300 {
        return a;
    }
    let v = vb / den;
    let w = vc / den;
    add_scaled(add_scaled(a, ab, v), ac, w)
}

#[derive(Clone, Copy, Debug)]
struct Node {
    lo: V3,
    hi: V3,
    /// Leaf: first triangle and count (count > 0). Inner: left child index in `start`,
    /// right child is `start + 1`, count = 0.
    start: u32,
    count: u32,
}

/// BVH over a triangle mesh, built by median splits along the longest axis of the
/// triangle centroids, leaves of at most 4 triangles.
#[derive(Clone, Debug)]
pub struct MeshBvh {
    tris: Vec<[V3; 3]>,
    /// Index of each (reordered) triangle in the caller's face list.
    ids: Vec<u32>,
    nodes: Vec<Node>,
}

const LEAF: usize = 4;

fn bounds<'a>(tris: impl Iterator<Item = &'a [V3; 3]>) -> (V3, V3) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for t in tris {
        for v in t {
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
    }
    (lo, hi)
}

fn centroid(t: &[V3; 3], k: usize) -> f64 {
    t[0][k] + t[1][k] + t[2][k]
}

impl MeshBvh {
    /// Builds the hierarchy. Errors on an empty mesh, out-of-range indices or
    /// non-finite vertices.
    pub fn new(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> Result<Self, EvalError> {
        if faces.is_empty() {
            return Err(EvalError::BadMesh("no triangles".into()));
        }
        if let Some(i) = vertices.iter().position(|v| !v.iter().all(|c| c.is_finite())) {
            return Err(EvalError::BadMesh(format!("vertex {i} is not finite")));
        }
        let mut tris: Vec<([V3; 3], u32)> = Vec::with_capacity(faces.len());
        for (fi, f) in faces.iter().enumerate() {
            let mut t = [[0.0; 3]; 3];
            for (k, &vi) in f.iter().enumerate() {
                t[k] = *vertices.get(vi as usize).ok_or_else(|| {
                    EvalError::BadMesh(format!("face {fi} refers to vertex {vi}, mesh has {}", vertices.len()))
                })?;
            }
            tris.push((t, fi as u32));
        }
        let mut nodes = Vec::with_capacity(2 * tris.len() / LEAF + 1);
        nodes.push(Node { lo: [0.0; 3], hi: [0.0; 3], start: 0, count: 0 });
        // Explicit stack of (node index, start, end).
        let mut stack = vec![(0usize, 0usize, tris.len())];
        while let Some((ni, s, e)) = stack.pop() {
            let (lo, hi) = bounds(tris[s..e].iter().map(|t| &t.0));
            nodes[ni].lo = lo;
            nodes[ni].hi = hi;
            if e - s <= LEAF {
                nodes[ni].start = s as u32;
                nodes[ni].count = (e - s) as u32;
                continue;
            }
            let mut clo = [f64::INFINITY; 3];
            let mut chi = [f64::NEG_INFINITY; 3];
            for (t, _) in &tris[s..e] {
                for k in 0..3 {
                    let c = centroid(t, k);
                    clo[k] = clo[k].min(c);
                    chi[k] = chi[k].max(c);
                }
            }
            let axis = (0..3).max_by(|&a, &b| (chi[a] - clo[a]).total_cmp(&(chi[b] - clo[b]))).unwrap_or(0);
            let mid = s + (e - s) / 2;
            tris[s..e].select_nth_unstable_by(mid - s, |a, b| {
                centroid(&a.0, axis).total_cmp(&centroid(&b.0, axis)).then(a.1.cmp(&b.1))
            });
            let left = nodes.len();
            for _ in 0..2 {
                nodes.push(Node { lo: [0.0; 3], hi: [0.0; 3], start: 0, count: 0 });
            }
            nodes[ni].start = left as u32;
            nodes[ni].count = 0;
            stack.push((left, s, mid));
            stack.push((left + 1, mid, e));
        }
        let (tris, ids) = tris.into_iter().unzip();
        Ok(MeshBvh { tris, ids, nodes })
    }

    fn box_dist2(n: &Node, p: V3) -> f64 {
        let mut d = 0.0;
        for ((&x, &lo), &hi) in p.iter().zip(&n.lo).zip(&n.hi) {
            let e = if x < lo {
                lo - x
            } else if x > hi {
                x - hi
            } else {
                0.0
            };
            d += e * e;
        }
        d
    }

    /// The same hierarchy over the same triangles moved to `vertices` (a later frame
    /// of a mesh with fixed topology): triangles and boxes are recomputed bottom-up,
    /// the tree is kept. Queries stay exact (every box bounds its triangles); only
    /// their speed depends on how far the mesh moved since the tree was built. `faces`
    /// must be the list the hierarchy was built from.
    pub fn refit(&self, vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> Result<Self, EvalError> {
        if let Some(i) = vertices.iter().position(|v| !v.iter().all(|c| c.is_finite())) {
            return Err(EvalError::BadMesh(format!("vertex {i} is not finite")));
        }
        let mut tris = Vec::with_capacity(self.tris.len());
        for &id in &self.ids {
            let f = faces.get(id as usize).ok_or_else(|| {
                EvalError::BadMesh(format!("face {id} of the hierarchy is beyond the {} faces given", faces.len()))
            })?;
            let mut t = [[0.0; 3]; 3];
            for (k, &vi) in f.iter().enumerate() {
                t[k] = *vertices.get(vi as usize).ok_or_else(|| {
                    EvalError::BadMesh(format!("face {id} refers to vertex {vi}, mesh has {}", vertices.len()))
                })?;
            }
            tris.push(t);
        }
        let mut nodes = self.nodes.clone();
        // Children are stored after their parent: refit from the back.
        for ni in (0..nodes.len()).rev() {
            let n = nodes[ni];
            let (lo, hi) = if n.count > 0 {
                bounds(tris[n.start as usize..(n.start + n.count) as usize].iter())
            } else {
                let (l, r) = (&nodes[n.start as usize], &nodes[n.start as usize + 1]);
                (std::array::from_fn(|k| l.lo[k].min(r.lo[k])), std::array::from_fn(|k| l.hi[k].max(r.hi[k])))
            };
            nodes[ni].lo = lo;
            nodes[ni].hi = hi;
        }
        Ok(MeshBvh { tris, ids: self.ids.clone(), nodes })
    }

    /// Distance from `p` to the mesh, given `bound`, the distance from `p` to a point
    /// known to lie on the mesh (a little slack here covers that point's rounding): the
    /// search starts from it and so prunes most of the tree at once. Exactly
    /// [`MeshBvh::distance`]; falls back to the full search when nothing is closer.
    pub fn distance_within(&self, p: V3, bound: f64) -> f64 {
        let bound = bound * (1.0 + 1e-9) + 1e-9;
        let b2 = bound * bound;
        match self.search(p, b2) {
            Some((_, _, d2)) => d2.sqrt(),
            None => self.distance(p),
        }
    }

    /// Closest point on the mesh to `p` and its squared distance.
    pub fn closest(&self, p: V3) -> (V3, f64) {
        let (_, q, d2) = self.closest_on_face(p);
        (q, d2)
    }

    /// Closest point on the mesh to `p`: the index of its triangle in the face list the
    /// hierarchy was built from (the lowest index on a tie), the point and its squared
    /// distance.
    pub fn closest_on_face(&self, p: V3) -> (usize, V3, f64) {
        self.search(p, f64::INFINITY).expect("a mesh has a closest point")
    }

    /// The closest triangle strictly closer than `sqrt(best)` (squared distance), or
    /// `None` when there is none.
    fn search(&self, p: V3, mut best: f64) -> Option<(usize, V3, f64)> {
        let mut found = false;
        let mut best_q = self.tris[0][0];
        let mut best_id = self.ids[0];
        let mut stack: Vec<u32> = Vec::with_capacity(64);
        stack.push(0);
        while let Some(ni) = stack.pop() {
            let n = &self.nodes[ni as usize];
            if Self::box_dist2(n, p) >= best {
                continue;
            }
            if n.count > 0 {
                let range = n.start as usize..(n.start + n.count) as usize;
                for (t, &id) in self.tris[range.clone()].iter().zip(&self.ids[range]) {
                    let q = closest_point_on_triangle(p, t[0], t[1], t[2]);
                    let d = sub(p, q);
                    let d2 = dot(d, d);
                    if d2 < best || (found && d2 == best && id < best_id) {
                        best = d2;
                        best_q = q;
                        best_id = id;
                        found = true;
                    }
                }
            } else {
                let (l, r) = (n.start, n.start + 1);
                let dl = Self::box_dist2(&self.nodes[l as usize], p);
                let dr = Self::box_dist2(&self.nodes[r as usize], p);
                // Push the farther child first so the nearer is searched first.
                if dl < dr {
                    stack.push(r);
                    stack.push(l);
                } else {
                    stack.push(l);
                    stack.push(r);
                }
            }
        }
        found.then_some((best_id as usize, best_q, best))
    }

    /// Distance from `p` to the mesh.
    pub fn distance(&self, p: V3) -> f64 {
        self.closest(p).1.sqrt()
    }
}

/// Barycentric coordinates of `q` with respect to triangle (a, b, c), for a point in
/// (or projected onto) the triangle's plane; a degenerate triangle gives the vertex
/// nearest to `q` weight 1.
pub fn barycentric(q: V3, a: V3, b: V3, c: V3) -> [f64; 3] {
    let v0 = sub(b, a);
    let v1 = sub(c, a);
    let v2 = sub(q, a);
    let (d00, d01, d11) = (dot(v0, v0), dot(v0, v1), dot(v1, v1));
    let (d20, d21) = (dot(v2, v0), dot(v2, v1));
    let den = d00 * d11 - d01 * d01;
    if den.abs() <= 1e-18 * (d00 * d11).max(f64::MIN_POSITIVE) || !den.is_finite() {
        let d = [a, b, c].map(|x| {
            let e = sub(q, x);
            dot(e, e)
        });
        let k = (0..3).min_by(|&i, &j| d[i].total_cmp(&d[j])).unwrap_or(0);
        let mut w = [0.0; 3];
        w[k] = 1.0;
        return w;
    }
    let v = (d11 * d20 - d01 * d21) / den;
    let w = (d00 * d21 - d01 * d20) / den;
    [1.0 - v - w, v, w]
}
