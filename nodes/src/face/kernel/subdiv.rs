//! Interpolating 1-to-4 subdivision: the modified butterfly scheme of Zorin, Schröder and
//! Sweldens (SIGGRAPH 1996) inside the mesh, the 4-point rule of Dyn, Levin and Gregory
//! on boundary edges. Parent vertices keep their index and their position; every edge
//! gets one new vertex, numbered after the parents in edge order.
//!
//! A second kind of step, [`Subdivision::plan_boundary`], splits only the boundary edges
//! (same 4-point rule) and bisects the triangles along them: adaptive refinement of the
//! contours (mouth, eyes, face oval) without touching the interior.

use super::topology::Topology;
use super::FaceError;
use std::f64::consts::PI;

/// Which stencil produced a new vertex.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rule {
    /// Boundary edge: 9/16 (a + b) - 1/16 (a' + b'), with a', b' the next vertices along
    /// the boundary loop beyond a and b.
    Boundary4Point,
    /// Interior edge between two interior vertices of valence 6: the 8-point butterfly,
    /// 1/2 (a + b) + 1/8 (c + d) - 1/16 (four wing vertices).
    Regular,
    /// Interior edge with exactly one interior endpoint of valence other than 6 (the other
    /// regular), or exactly one interior endpoint at all (the other on the boundary): the
    /// Zorin k-vertex stencil of that interior endpoint.
    OneSided,
    /// Interior edge between two interior vertices that are both extraordinary: the
    /// average of the two k-vertex stencils.
    Averaged,
    /// Interior edge whose endpoints both lie on the boundary (a chord): Loop's edge
    /// mask 3/8 (a + b) + 1/8 (c + d). Documented fallback; no stencil of the butterfly
    /// family is defined there.
    Chord,
}

/// One new vertex: its parent edge, the rule used and the resulting affine stencil over
/// parent vertices (indices into the parent level, sorted, weights summing to 1).
#[derive(Clone, Debug, PartialEq)]
pub struct NewVertex {
    pub edge: [u32; 2],
    pub rule: Rule,
    /// Damping factor alpha in (0, 1]: the stencil is alpha * (rule stencil) +
    /// (1 - alpha) * (edge midpoint). It is 1 unless the rule moved the new vertex, on
    /// the rest geometry, further than `max_offset_ratio` times the edge length from the
    /// edge midpoint (this happens next to sliver triangles and would fold the mesh).
    pub alpha: f64,
    /// The final affine stencil (parent index, weight), sorted by index, summing to 1.
    pub stencil: Vec<(u32, f64)>,
}

/// One subdivision step: the parent vertex count, the new vertices (new vertex `i` has
/// index `n_parent + i` in the child level) and the child triangles.
#[derive(Clone, Debug, PartialEq)]
pub struct Subdivision {
    pub n_parent: usize,
    pub new_vertices: Vec<NewVertex>,
    pub triangles: Vec<[u32; 3]>,
}

/// Zorin's k-vertex weights s_j (j = 0..k-1) for an interior vertex of valence k; j = 0 is
/// the other endpoint of the edge. The centre vertex itself gets 3/4.
fn k_weights(k: usize) -> Vec<f64> {
    match k {
        3 => vec![5.0 / 12.0, -1.0 / 12.0, -1.0 / 12.0],
        4 => vec![3.0 / 8.0, 0.0, -1.0 / 8.0, 0.0],
        _ => (0..k)
            .map(|j| {
                let a = 2.0 * PI * j as f64 / k as f64;
                (0.25 + a.cos() + 0.5 * (2.0 * a).cos()) / k as f64
            })
            .collect(),
    }
}

/// The k-vertex stencil of interior vertex `v` for its edge towards `other`.
fn k_stencil(top: &Topology, v: u32, other: u32) -> Vec<(u32, f64)> {
    let ring = &top.rings[v as usize];
    let k = ring.len();
    let start = ring.iter().position(|&x| x == other).unwrap_or(0);
    let w = k_weights(k);
    let mut s = vec![(v, 0.75)];
    for (j, wj) in w.iter().enumerate() {
        s.push((ring[(start + j) % k], *wj));
    }
    s
}

/// The ring neighbour of `c` in the ring of `v` that is not `b` (the wing across edge v-c).
fn wing(top: &Topology, v: u32, c: u32, b: u32) -> Option<u32> {
    let ring = &top.rings[v as usize];
    let k = ring.len();
    let i = ring.iter().position(|&x| x == c)?;
    let (p, n) = (ring[(i + k - 1) % k], ring[(i + 1) % k]);
    if p == b {
        Some(n)
    } else if n == b {
        Some(p)
    } else {
        None
    }
}

fn normalise(mut s: Vec<(u32, f64)>) -> Vec<(u32, f64)> {
    s.sort_by_key(|x| x.0);
    let mut out: Vec<(u32, f64)> = Vec::with_capacity(s.len());
    for (i, w) in s {
        match out.last_mut() {
            Some(last) if last.0 == i => last.1 += w,
            _ => out.push((i, w)),
        }
    }
    out.retain(|x| x.1 != 0.0);
    out
}

fn stencil_for_edge(top: &Topology, e: usize) -> Result<(Rule, Vec<(u32, f64)>), FaceError> {
    let [a, b] = top.edges[e];
    let opp = &top.opposite[e];
    if top.is_boundary_edge(e) {
        let na = top
            .boundary_neighbours(a)
            .ok_or_else(|| FaceError::Topology(format!("vertex {a} is on a boundary edge but not on the boundary")))?;
        let nb = top
            .boundary_neighbours(b)
            .ok_or_else(|| FaceError::Topology(format!("vertex {b} is on a boundary edge but not on the boundary")))?;
        let a2 = if na[0] == b { na[1] } else { na[0] };
        let b2 = if nb[0] == a { nb[1] } else { nb[0] };
        return Ok((
            Rule::Boundary4Point,
            vec![(a, 9.0 / 16.0), (b, 9.0 / 16.0), (a2, -1.0 / 16.0), (b2, -1.0 / 16.0)],
        ));
    }
    let (c, d) = (opp[0], opp[1]);
    let ia = !top.on_boundary[a as usize];
    let ib = !top.on_boundary[b as usize];
    let ka = top.rings[a as usize].len();
    let kb = top.rings[b as usize].len();
    Ok(match (ia, ib) {
        (true, true) if ka == 6 && kb == 6 => {
            let wings = [wing(top, a, c, b), wing(top, a, d, b), wing(top, b, c, a), wing(top, b, d, a)];
            let mut s = vec![(a, 0.5), (b, 0.5), (c, 0.125), (d, 0.125)];
            for w in wings {
                let w = w.ok_or_else(|| FaceError::Topology(format!("edge {a}-{b}: butterfly wing not found")))?;
                s.push((w, -1.0 / 16.0));
            }
            (Rule::Regular, s)
        }
        (true, true) if ka != 6 && kb != 6 => {
            let mut s: Vec<(u32, f64)> = k_stencil(top, a, b).into_iter().map(|(i, w)| (i, 0.5 * w)).collect();
            s.extend(k_stencil(top, b, a).into_iter().map(|(i, w)| (i, 0.5 * w)));
            (Rule::Averaged, s)
        }
        (true, true) if ka != 6 => (Rule::OneSided, k_stencil(top, a, b)),
        (true, true) => (Rule::OneSided, k_stencil(top, b, a)),
        (true, false) => (Rule::OneSided, k_stencil(top, a, b)),
        (false, true) => (Rule::OneSided, k_stencil(top, b, a)),
        (false, false) => (Rule::Chord, vec![(a, 0.375), (b, 0.375), (c, 0.125), (d, 0.125)]),
    })
}

/// The new vertex of edge `edge` from the rule stencil `s`, damped towards the edge
/// midpoint when the stencil moves it, on the rest geometry `positions`, further than
/// `max_offset_ratio` times the edge length from that midpoint.
fn damped(positions: &[[f64; 3]], edge: [u32; 2], rule: Rule, s: Vec<(u32, f64)>, max_offset_ratio: f64) -> NewVertex {
    let s = normalise(s);
    let [a, b] = edge;
    let (pa, pb) = (positions[a as usize], positions[b as usize]);
    let mut p = [0.0; 3];
    for &(i, w) in &s {
        for k in 0..3 {
            p[k] += w * positions[i as usize][k];
        }
    }
    let len = (0..3).map(|k| (pa[k] - pb[k]).powi(2)).sum::<f64>().sqrt();
    let off = (0..3).map(|k| (p[k] - 0.5 * (pa[k] + pb[k])).powi(2)).sum::<f64>().sqrt();
    let alpha = if max_offset_ratio > 0.0 && off > max_offset_ratio * len { max_offset_ratio * len / off } else { 1.0 };
    let stencil = if alpha < 1.0 {
        let mut d: Vec<(u32, f64)> = s.iter().map(|&(i, w)| (i, alpha * w)).collect();
        d.push((a, 0.5 * (1.0 - alpha)));
        d.push((b, 0.5 * (1.0 - alpha)));
        normalise(d)
    } else {
        s
    };
    NewVertex { edge, rule, alpha, stencil }
}

/// The four children of triangle `t` given the new vertices `[ab, bc, ca]` of its edges
/// `t[0]-t[1]`, `t[1]-t[2]`, `t[2]-t[0]`: three corners and the middle, all oriented as `t`.
fn split_1_to_4(t: &[u32; 3], [ab, bc, ca]: [u32; 3], tris: &mut Vec<[u32; 3]>) {
    let (a, b, c) = (t[0], t[1], t[2]);
    tris.push([a, ab, ca]);
    tris.push([b, bc, ab]);
    tris.push([c, ca, bc]);
    tris.push([ab, bc, ca]);
}

impl Subdivision {
    /// Plans one subdivision step of a mesh with rest positions `positions`. The stencils
    /// depend on the connectivity and, through the damping factor, on the rest geometry;
    /// once planned they are applied unchanged to any positions with [`Subdivision::apply`].
    /// `max_offset_ratio` <= 0 disables damping.
    pub fn plan(
        positions: &[[f64; 3]],
        triangles: &[[u32; 3]],
        max_offset_ratio: f64,
    ) -> Result<Subdivision, FaceError> {
        let n_vertices = positions.len();
        let top = Topology::new(n_vertices, triangles)?;
        let mut new_vertices = Vec::with_capacity(top.edges.len());
        for e in 0..top.edges.len() {
            let (rule, s) = stencil_for_edge(&top, e)?;
            new_vertices.push(damped(positions, top.edges[e], rule, s, max_offset_ratio));
        }
        let mid = |a: u32, b: u32| -> u32 { (n_vertices + top.edge(a, b).unwrap_or(0)) as u32 };
        let mut tris = Vec::with_capacity(triangles.len() * 4);
        for t in triangles {
            split_1_to_4(t, [mid(t[0], t[1]), mid(t[1], t[2]), mid(t[2], t[0])], &mut tris);
        }
        Ok(Subdivision { n_parent: n_vertices, new_vertices, triangles: tris })
    }

    /// Plans one boundary refinement step: every boundary edge gets one new vertex by the
    /// 4-point rule (the butterfly scheme's own boundary rule, damped as in
    /// [`Subdivision::plan`]); interior edges are not split. A triangle with k boundary
    /// edges becomes k + 1 triangles: with one, it is bisected from the opposite corner;
    /// with two, the corner between them is cut off and the rest split along the
    /// shorter diagonal; with three (an isolated triangle), it is split 1-to-4. The mesh
    /// stays conforming, parents keep their index and position, and the boundary loops
    /// double in length; only the triangles along the rim change (their apex gains an
    /// edge to the new rim vertex). Used to give the mouth, eye and face-oval contours
    /// of a level twice its interior resolution.
    pub fn plan_boundary(
        positions: &[[f64; 3]],
        triangles: &[[u32; 3]],
        max_offset_ratio: f64,
    ) -> Result<Subdivision, FaceError> {
        let n_vertices = positions.len();
        let top = Topology::new(n_vertices, triangles)?;
        let mut new_index = vec![u32::MAX; top.edges.len()];
        let mut new_vertices = Vec::new();
        for (e, slot) in new_index.iter_mut().enumerate() {
            if !top.is_boundary_edge(e) {
                continue;
            }
            let (rule, s) = stencil_for_edge(&top, e)?;
            *slot = (n_vertices + new_vertices.len()) as u32;
            new_vertices.push(damped(positions, top.edges[e], rule, s, max_offset_ratio));
        }
        let mid = |a: u32, b: u32| -> Option<u32> { top.edge(a, b).map(|e| new_index[e]).filter(|&m| m != u32::MAX) };
        // Rest positions of parents and new vertices, to choose the shorter diagonal.
        let mut step = Subdivision { n_parent: n_vertices, new_vertices, triangles: Vec::new() };
        let rest = step.apply(positions)?;
        let dist2 = |a: u32, b: u32| -> f64 {
            let (p, q) = (rest[a as usize], rest[b as usize]);
            (0..3).map(|k| (p[k] - q[k]).powi(2)).sum()
        };
        let mut tris = Vec::with_capacity(triangles.len() + step.new_vertices.len());
        for t in triangles {
            let m = [mid(t[0], t[1]), mid(t[1], t[2]), mid(t[2], t[0])];
            match m.iter().filter(|x| x.is_some()).count() {
                0 => tris.push(*t),
                1 => {
                    // Rotate so that the split edge is t[k] - t[k+1].
                    let k = m.iter().position(|x| x.is_some()).unwrap_or(0);
                    let (a, b, c) = (t[k], t[(k + 1) % 3], t[(k + 2) % 3]);
                    let ab = m[k].unwrap_or(a);
                    tris.push([a, ab, c]);
                    tris.push([ab, b, c]);
                }
                2 => {
                    // Rotate so that the unsplit edge is t[k+2] - t[k] and b = t[k+1] is the
                    // corner between the two split edges.
                    let k = (m.iter().position(|x| x.is_none()).unwrap_or(0) + 1) % 3;
                    let (a, b, c) = (t[k], t[(k + 1) % 3], t[(k + 2) % 3]);
                    let ab = m[k].unwrap_or(a);
                    let bc = m[(k + 1) % 3].unwrap_or(c);
                    tris.push([ab, b, bc]);
                    if dist2(a, bc) <= dist2(c, ab) {
                        tris.push([a, ab, bc]);
                        tris.push([a, bc, c]);
                    } else {
                        tris.push([a, ab, c]);
                        tris.push([ab, bc, c]);
                    }
                }
                _ => split_1_to_4(t, [m[0].unwrap_or(t[0]), m[1].unwrap_or(t[1]), m[2].unwrap_or(t[2])], &mut tris),
            }
        }
        step.triangles = tris;
        Ok(step)
    }

    /// Number of vertices of the child level.
    pub fn n_child(&self) -> usize {
        self.n_parent + self.new_vertices.len()
    }

    /// Applies the step to parent-level values of any per-vertex quantity that is mapped
    /// affinely (positions, displacements): parents are copied, new vertices take their
    /// stencil. Fails if the number of values is not the parent vertex count.
    pub fn apply(&self, parent: &[[f64; 3]]) -> Result<Vec<[f64; 3]>, FaceError> {
        if parent.len() != self.n_parent {
            return Err(FaceError::Size {
                what: "subdivision input positions",
                expected: self.n_parent,
                got: parent.len(),
            });
        }
        if let Some(i) = parent.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
            return Err(FaceError::Param(format!("position of vertex {i} is not finite")));
        }
        let mut out = Vec::with_capacity(self.n_child());
        out.extend_from_slice(parent);
        for nv in &self.new_vertices {
            let mut p = [0.0; 3];
            for &(i, w) in &nv.stencil {
                let q = parent[i as usize];
                p[0] += w * q[0];
                p[1] += w * q[1];
                p[2] += w * q[2];
            }
            out.push(p);
        }
        Ok(out)
    }

    /// Applies the step to per-vertex weight rows (`dim` values per vertex) by linear
    /// interpolation along the parent edge (1/2, 1/2), which keeps non-negative rows
    /// non-negative and rows summing to 1 summing to 1.
    pub fn apply_linear(&self, parent: &[f64], dim: usize) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.n_child() * dim);
        out.extend_from_slice(parent);
        for nv in &self.new_vertices {
            let (a, b) = (nv.edge[0] as usize, nv.edge[1] as usize);
            for k in 0..dim {
                out.push(0.5 * (parent[a * dim + k] + parent[b * dim + k]));
            }
        }
        out
    }
}
