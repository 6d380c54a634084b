//! Edge and vertex-ring connectivity of a triangle mesh, with the checks the face model
//! needs: edge-manifoldness, consistent orientation, closed vertex fans and boundary loops.

use super::FaceError;
use std::collections::HashMap;

/// Connectivity of a triangle mesh. Edges are numbered in order of first appearance when
/// the triangles are scanned in order (corner pairs (0,1), (1,2), (2,0)), so the
/// numbering is deterministic.
#[derive(Clone, Debug)]
pub struct Topology {
    pub n_vertices: usize,
    /// Edge endpoints, smaller index first.
    pub edges: Vec<[u32; 2]>,
    /// For each edge, the vertex opposite to it in each adjacent triangle (one for a
    /// boundary edge, two for an interior edge).
    pub opposite: Vec<Vec<u32>>,
    /// Ordered 1-ring of each vertex. For an interior vertex the ring is a cycle; for a
    /// boundary vertex it runs from one boundary neighbour to the other.
    pub rings: Vec<Vec<u32>>,
    /// Whether the vertex lies on the boundary.
    pub on_boundary: Vec<bool>,
    /// Boundary loops, each as an ordered cycle of vertices (orientation follows the
    /// triangles: the mesh lies to the left when walking a loop).
    pub boundary_loops: Vec<Vec<u32>>,
    edge_index: HashMap<(u32, u32), usize>,
}

impl Topology {
    /// Builds the connectivity and checks that the mesh is an oriented, edge-manifold,
    /// vertex-manifold triangle mesh in which every vertex is used.
    pub fn new(n_vertices: usize, triangles: &[[u32; 3]]) -> Result<Topology, FaceError> {
        let mut edges = Vec::new();
        let mut opposite: Vec<Vec<u32>> = Vec::new();
        let mut edge_index: HashMap<(u32, u32), usize> = HashMap::new();
        // Directed half-edges must be unique for a consistently oriented manifold.
        let mut directed: HashMap<(u32, u32), usize> = HashMap::new();
        for (ti, t) in triangles.iter().enumerate() {
            for k in 0..3 {
                let (a, b, c) = (t[k], t[(k + 1) % 3], t[(k + 2) % 3]);
                if a as usize >= n_vertices || b as usize >= n_vertices {
                    return Err(FaceError::Topology(format!(
                        "triangle {ti} refers to vertex {} but the mesh has {n_vertices} vertices",
                        a.max(b)
                    )));
                }
                if directed.insert((a, b), ti).is_some() {
                    return Err(FaceError::Topology(format!(
                        "half-edge {a}->{b} is used twice (triangle {ti}): inconsistent orientation or non-manifold edge"
                    )));
                }
                let key = (a.min(b), a.max(b));
                let e = *edge_index.entry(key).or_insert_with(|| {
                    edges.push([key.0, key.1]);
                    opposite.push(Vec::new());
                    edges.len() - 1
                });
                opposite[e].push(c);
                if opposite[e].len() > 2 {
                    return Err(FaceError::Topology(format!(
                        "edge {}-{} is shared by more than two triangles",
                        key.0, key.1
                    )));
                }
            }
        }
        // Vertex rings from the directed corners: in triangle (v, a, b) the ring of v
        // steps from a to b.
        let mut next: Vec<Vec<(u32, u32)>> = vec![Vec::new(); n_vertices];
        for t in triangles {
            for k in 0..3 {
                next[t[k] as usize].push((t[(k + 1) % 3], t[(k + 2) % 3]));
            }
        }
        let mut rings = Vec::with_capacity(n_vertices);
        let mut on_boundary = vec![false; n_vertices];
        for v in 0..n_vertices {
            let steps = &next[v];
            if steps.is_empty() {
                return Err(FaceError::Topology(format!("vertex {v} is not used by any triangle")));
            }
            let succ: HashMap<u32, u32> = steps.iter().copied().collect();
            let targets: std::collections::HashSet<u32> = steps.iter().map(|s| s.1).collect();
            // A boundary vertex has exactly one ring vertex that is nobody's successor.
            let starts: Vec<u32> = {
                let mut s: Vec<u32> = steps.iter().map(|s| s.0).filter(|a| !targets.contains(a)).collect();
                s.sort_unstable();
                s
            };
            let start = match starts.len() {
                0 => steps.iter().map(|s| s.0).min().unwrap_or(0),
                1 => {
                    on_boundary[v] = true;
                    starts[0]
                }
                _ => {
                    return Err(FaceError::Topology(format!(
                        "vertex {v} has {} separate triangle fans (non-manifold vertex)",
                        starts.len()
                    )))
                }
            };
            let mut ring = vec![start];
            let mut cur = start;
            while let Some(&n) = succ.get(&cur) {
                if n == start {
                    break;
                }
                ring.push(n);
                cur = n;
                if ring.len() > steps.len() + 1 {
                    break;
                }
            }
            let expected = if on_boundary[v] { steps.len() + 1 } else { steps.len() };
            if ring.len() != expected {
                return Err(FaceError::Topology(format!(
                    "vertex {v}: its triangles do not form a single fan (non-manifold vertex)"
                )));
            }
            rings.push(ring);
        }
        // Boundary loops: a boundary edge a->b (directed as in its triangle).
        let mut bnext: HashMap<u32, u32> = HashMap::new();
        for t in triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                if !directed.contains_key(&(b, a)) {
                    bnext.insert(a, b);
                }
            }
        }
        let mut starts: Vec<u32> = bnext.keys().copied().collect();
        starts.sort_unstable();
        let mut seen = std::collections::HashSet::new();
        let mut boundary_loops = Vec::new();
        for s in starts {
            if seen.contains(&s) {
                continue;
            }
            let mut lp = vec![s];
            seen.insert(s);
            let mut cur = s;
            loop {
                let n = bnext[&cur];
                if n == s {
                    break;
                }
                if !seen.insert(n) {
                    return Err(FaceError::Topology(format!("boundary through vertex {n} is not a simple loop")));
                }
                lp.push(n);
                cur = n;
            }
            boundary_loops.push(lp);
        }
        Ok(Topology { n_vertices, edges, opposite, rings, on_boundary, boundary_loops, edge_index })
    }

    /// Index of the edge between `a` and `b`, if there is one.
    pub fn edge(&self, a: u32, b: u32) -> Option<usize> {
        self.edge_index.get(&(a.min(b), a.max(b))).copied()
    }

    /// Whether the edge is a boundary edge (one adjacent triangle).
    pub fn is_boundary_edge(&self, e: usize) -> bool {
        self.opposite[e].len() == 1
    }

    /// Euler characteristic V - E + F.
    pub fn euler_characteristic(&self, n_triangles: usize) -> i64 {
        self.n_vertices as i64 - self.edges.len() as i64 + n_triangles as i64
    }

    /// The two boundary neighbours of a boundary vertex (first and last of its ring).
    pub fn boundary_neighbours(&self, v: u32) -> Option<[u32; 2]> {
        let r = &self.rings[v as usize];
        if self.on_boundary[v as usize] && r.len() >= 2 {
            Some([r[0], r[r.len() - 1]])
        } else {
            None
        }
    }
}
