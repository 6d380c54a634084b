//! `face.model`: the generic tracking model built from the MediaPipe canonical face mesh
//! (paper §3). The mouth and eyes are opened, the mesh is put in millimetres in the ICT
//! object frame, regions and feature points are attached, and the coarse and fine levels
//! are produced by interpolating (modified butterfly) subdivision.

pub mod obj;
pub mod regions;
pub mod subdiv;
#[cfg(test)]
mod tests;
pub mod topology;

pub use obj::{parse_obj, ObjMesh};
pub use regions::{region_id, REGION_NAMES};
pub use subdiv::{NewVertex, Rule, Subdivision};
pub use topology::Topology;

use serde::Deserialize;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt;

/// Errors of the face-model kernels.
#[derive(Clone, Debug, PartialEq)]
pub enum FaceError {
    /// A malformed OBJ record (1-based line number; 0 when the whole file is at fault).
    Obj { line: usize, msg: String },
    /// A JSON document that does not parse or lacks a field.
    Json { file: &'static str, msg: String },
    /// The mesh connectivity is not what the model needs.
    Topology(String),
    /// The inputs are consistent as files but not as a face model.
    Model(String),
    /// An array of the wrong length.
    Size { what: &'static str, expected: usize, got: usize },
    /// A parameter out of range.
    Param(String),
}

impl fmt::Display for FaceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FaceError::Obj { line, msg } => write!(f, "OBJ line {line}: {msg}"),
            FaceError::Json { file, msg } => write!(f, "{file}: {msg}"),
            FaceError::Topology(m) => write!(f, "mesh topology: {m}"),
            FaceError::Model(m) => write!(f, "face model: {m}"),
            FaceError::Size { what, expected, got } => {
                write!(f, "{what}: expected {expected} entries, got {got}")
            }
            FaceError::Param(m) => write!(f, "parameter: {m}"),
        }
    }
}

impl std::error::Error for FaceError {}

/// Parameters of `face.model`. Defaults are documented in API.md.
#[derive(Clone, Debug, PartialEq, Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct FaceModelParams {
    /// Millimetres per canonical-mesh unit (the canonical mesh is in cm): 10.
    pub scale: f64,
    /// Rotation about +X (degrees, right-handed) applied after scaling, so that the model
    /// sits in the ICT object frame: -3.63 (rigid fit to ICT's Multi-PIE landmarks).
    pub pitch_deg: f64,
    /// Translation (mm) applied after the rotation: [0, 5.80, 56.20] (same fit).
    pub translation_mm: [f64; 3],
    /// Subdivision steps from the opened canonical mesh (468 nodes) to the coarse level: 1.
    pub coarse_subdivisions: u32,
    /// Further subdivision steps from the coarse to the fine level: 1.
    pub fine_subdivisions: u32,
    /// Boundary refinement steps after the fine level's subdivision: each splits every
    /// boundary edge (mouth, eyes, face oval) once more with the 4-point rule and bisects
    /// the triangles along it, leaving the interior as it is: 1 (6,990 -> 7,342 nodes,
    /// so that the fine level reaches the paper's scale, ~8K, where the lips and eyelids
    /// need it most; a full third subdivision would give 27,614).
    pub fine_boundary_refinements: u32,
    /// Falloff (Gaussian sigma, mm of graph distance) of the soft region weights: 8.
    pub region_falloff_mm: f64,
    /// Damping of the butterfly stencils next to sliver triangles: a new vertex may sit at
    /// most this fraction of its edge length from the edge midpoint on the rest mesh
    /// (0 disables damping): 0.25.
    pub max_offset_ratio: f64,
}

impl Default for FaceModelParams {
    fn default() -> Self {
        FaceModelParams {
            scale: 10.0,
            pitch_deg: -3.63,
            translation_mm: [0.0, 5.80, 56.20],
            coarse_subdivisions: 1,
            fine_subdivisions: 1,
            fine_boundary_refinements: 1,
            region_falloff_mm: 8.0,
            max_offset_ratio: 0.25,
        }
    }
}

/// A named boundary loop of a level (ordered cycle of vertex indices).
#[derive(Clone, Debug, PartialEq)]
pub struct BoundaryLoop {
    pub name: String,
    pub vertices: Vec<u32>,
}

/// One resolution level of the model.
#[derive(Clone, Debug, PartialEq)]
pub struct Level {
    /// Vertex positions, mm, ICT object frame (+X subject left, +Y up, +Z toward camera).
    pub positions: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
    /// Hard region id per vertex (index into [`REGION_NAMES`]).
    pub region: Vec<u8>,
    /// Soft region weights, row-major, `REGION_NAMES.len()` per vertex, each row sums to 1.
    pub region_weights: Vec<f64>,
    /// The four boundary loops: face_oval, lips_inner (the mouth opening), left_eye, right_eye.
    pub boundary_loops: Vec<BoundaryLoop>,
}

impl Level {
    pub fn n_vertices(&self) -> usize {
        self.positions.len()
    }
    /// Soft weight row of vertex `v`.
    pub fn weights_of(&self, v: usize) -> &[f64] {
        let nr = REGION_NAMES.len();
        &self.region_weights[v * nr..(v + 1) * nr]
    }
}

/// A named feature point: the same vertex index at every level (parents keep their
/// indices through subdivision, and the scheme is interpolating, so also the same
/// position).
#[derive(Clone, Debug, PartialEq)]
pub struct FeaturePoint {
    /// Short name: the label up to its first " (", e.g. "nose_tip".
    pub name: String,
    /// The full label of feature_points.json.
    pub label: String,
    pub vertex: u32,
    /// Short name of the left/right mirror feature (itself on the midline).
    pub mirror: String,
}

/// The generic face model: base (opened canonical mesh), coarse and fine levels.
#[derive(Clone, Debug, PartialEq)]
pub struct FaceModel {
    pub params: FaceModelParams,
    pub base: Level,
    pub coarse: Level,
    pub fine: Level,
    /// Steps base -> coarse.
    pub coarse_steps: Vec<Subdivision>,
    /// Steps coarse -> fine.
    pub fine_steps: Vec<Subdivision>,
    /// Feature points sorted by name.
    pub feature_points: Vec<FeaturePoint>,
}

impl FaceModel {
    /// Maps (deformed) coarse-level positions onto the fine level with the same
    /// subdivision rule that built the fine level.
    pub fn fine_from_coarse(&self, coarse: &[[f64; 3]]) -> Result<Vec<[f64; 3]>, FaceError> {
        if coarse.len() != self.coarse.n_vertices() {
            return Err(FaceError::Size {
                what: "coarse positions",
                expected: self.coarse.n_vertices(),
                got: coarse.len(),
            });
        }
        let mut cur = coarse.to_vec();
        for s in &self.fine_steps {
            cur = s.apply(&cur)?;
        }
        Ok(cur)
    }

    /// The coarse -> fine map as one sparse affine stencil per fine vertex (coarse index,
    /// weight; sorted by index; weights sum to 1). Row i of the first `coarse.n_vertices()`
    /// rows is the identity. Since the map is linear, it is also the Jacobian of
    /// [`FaceModel::fine_from_coarse`].
    pub fn fine_stencils(&self) -> Vec<Vec<(u32, f64)>> {
        let mut rows: Vec<Vec<(u32, f64)>> = (0..self.coarse.n_vertices() as u32).map(|i| vec![(i, 1.0)]).collect();
        for s in &self.fine_steps {
            let mut next = rows.clone();
            for nv in &s.new_vertices {
                let mut acc: std::collections::BTreeMap<u32, f64> = std::collections::BTreeMap::new();
                for &(p, w) in &nv.stencil {
                    for &(c, wc) in &rows[p as usize] {
                        *acc.entry(c).or_insert(0.0) += w * wc;
                    }
                }
                next.push(acc.into_iter().filter(|x| x.1 != 0.0).collect());
            }
            rows = next;
        }
        rows
    }

    /// Feature point by short name.
    pub fn feature(&self, name: &str) -> Option<&FeaturePoint> {
        self.feature_points.iter().find(|f| f.name == name)
    }
}

#[derive(Deserialize)]
struct FeatureEntry {
    index: u32,
    xyz_cm: [f64; 3],
    mirror_index: u32,
}

#[derive(Deserialize)]
struct FeatureFile {
    ordered_loops: BTreeMap<String, Vec<u32>>,
    feature_points: BTreeMap<String, FeatureEntry>,
}

#[derive(Deserialize)]
struct RegionEntry {
    verts_sorted: Vec<u32>,
}

/// Short feature name: the label up to its first " (".
pub fn short_name(label: &str) -> String {
    label.split(" (").next().unwrap_or(label).trim().to_string()
}

fn loop_of<'a>(f: &'a FeatureFile, name: &str) -> Result<&'a Vec<u32>, FaceError> {
    f.ordered_loops.get(name).ok_or_else(|| FaceError::Json {
        file: "feature_points.json",
        msg: format!("ordered_loops has no '{name}' loop"),
    })
}

/// Whether two vertex cycles are the same cycle (up to rotation and direction).
pub fn same_cycle(a: &[u32], b: &[u32]) -> bool {
    if a.len() != b.len() || a.is_empty() {
        return false;
    }
    let n = a.len();
    let Some(s) = b.iter().position(|&x| x == a[0]) else {
        return false;
    };
    let fwd = (0..n).all(|i| a[i] == b[(s + i) % n]);
    let bwd = (0..n).all(|i| a[i] == b[(s + n - i) % n]);
    fwd || bwd
}

fn adjacency(n: usize, tris: &[[u32; 3]]) -> Vec<Vec<u32>> {
    let mut adj: Vec<Vec<u32>> = vec![Vec::new(); n];
    for t in tris {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            adj[a as usize].push(b);
            adj[b as usize].push(a);
        }
    }
    for a in &mut adj {
        a.sort_unstable();
        a.dedup();
    }
    adj
}

/// Names the boundary loops of a level: each must contain exactly the vertices of one of
/// the named parent loops plus new vertices.
fn name_loops(top: &Topology, named: &[(String, HashSet<u32>)]) -> Result<Vec<BoundaryLoop>, FaceError> {
    let mut out = Vec::new();
    for (name, set) in named {
        let Some(lp) = top.boundary_loops.iter().find(|l| l.iter().any(|v| set.contains(v))) else {
            return Err(FaceError::Topology(format!("boundary loop '{name}' is missing")));
        };
        out.push(BoundaryLoop { name: name.clone(), vertices: lp.clone() });
    }
    if top.boundary_loops.len() != named.len() {
        return Err(FaceError::Topology(format!(
            "expected {} boundary loops (face oval, mouth, two eyes), found {}",
            named.len(),
            top.boundary_loops.len()
        )));
    }
    Ok(out)
}

fn hard_from_weights(w: &[f64], n: usize) -> Vec<u8> {
    let nr = REGION_NAMES.len();
    (0..n).map(|v| regions::argmax_row(&w[v * nr..(v + 1) * nr]) as u8).collect()
}

fn subdivide_level(
    level: &Level,
    steps: u32,
    boundary_steps: u32,
    max_offset_ratio: f64,
    loop_sets: &[(String, HashSet<u32>)],
) -> Result<(Level, Vec<Subdivision>), FaceError> {
    let nr = REGION_NAMES.len();
    let mut pos = level.positions.clone();
    let mut tris = level.triangles.clone();
    let mut w = level.region_weights.clone();
    let mut plan = Vec::new();
    for i in 0..steps + boundary_steps {
        let s = if i < steps {
            Subdivision::plan(&pos, &tris, max_offset_ratio)?
        } else {
            Subdivision::plan_boundary(&pos, &tris, max_offset_ratio)?
        };
        pos = s.apply(&pos)?;
        w = s.apply_linear(&w, nr);
        tris = s.triangles.clone();
        plan.push(s);
    }
    let top = Topology::new(pos.len(), &tris)?;
    let loops = name_loops(&top, loop_sets)?;
    let region = hard_from_weights(&w, pos.len());
    Ok((Level { positions: pos, triangles: tris, region, region_weights: w, boundary_loops: loops }, plan))
}

/// Builds the generic face model from the texts of `canonical_face_model.obj`,
/// `face_regions.json` and `feature_points.json`.
pub fn build_face_model(
    obj_text: &str,
    regions_json: &str,
    features_json: &str,
    params: &FaceModelParams,
) -> Result<FaceModel, FaceError> {
    if !(params.scale.is_finite() && params.scale > 0.0) {
        return Err(FaceError::Param(format!("scale must be positive, got {}", params.scale)));
    }
    if !(params.region_falloff_mm.is_finite() && params.region_falloff_mm > 0.0) {
        return Err(FaceError::Param(format!("region_falloff_mm must be positive, got {}", params.region_falloff_mm)));
    }
    if !params.pitch_deg.is_finite() || params.translation_mm.iter().any(|x| !x.is_finite()) {
        return Err(FaceError::Param("pitch_deg and translation_mm must be finite".into()));
    }
    if params.fine_boundary_refinements > 2 {
        return Err(FaceError::Param(format!(
            "fine_boundary_refinements must be at most 2, got {}",
            params.fine_boundary_refinements
        )));
    }
    if params.coarse_subdivisions + params.fine_subdivisions > 3 {
        return Err(FaceError::Param(
            "coarse_subdivisions + fine_subdivisions must be at most 3 (each step quadruples the triangles)".into(),
        ));
    }
    let mesh = parse_obj(obj_text)?;
    let ff: FeatureFile = serde_json::from_str(features_json)
        .map_err(|e| FaceError::Json { file: "feature_points.json", msg: e.to_string() })?;
    let rf: HashMap<String, RegionEntry> = serde_json::from_str(regions_json)
        .map_err(|e| FaceError::Json { file: "face_regions.json", msg: e.to_string() })?;
    let n = mesh.positions.len();
    let check_idx = |what: &str, v: u32| -> Result<(), FaceError> {
        if (v as usize) < n {
            Ok(())
        } else {
            Err(FaceError::Model(format!("{what} refers to vertex {v} but the mesh has {n} vertices")))
        }
    };
    for (k, l) in &ff.ordered_loops {
        if k.contains("iris") {
            continue;
        }
        for &v in l {
            check_idx(&format!("loop '{k}'"), v)?;
        }
    }
    let nose =
        rf.get("NOSE").ok_or_else(|| FaceError::Json { file: "face_regions.json", msg: "no 'NOSE' entry".into() })?;
    for &v in &nose.verts_sorted {
        check_idx("face_regions.json NOSE", v)?;
    }

    // Feature points: short names must be unique; positions must match the mesh.
    let mut features = Vec::new();
    let mut by_index: HashMap<u32, String> = HashMap::new();
    for (label, e) in &ff.feature_points {
        check_idx(&format!("feature point '{label}'"), e.index)?;
        check_idx(&format!("mirror of feature point '{label}'"), e.mirror_index)?;
        let p = mesh.positions[e.index as usize];
        let d = ((p[0] - e.xyz_cm[0]).powi(2) + (p[1] - e.xyz_cm[1]).powi(2) + (p[2] - e.xyz_cm[2]).powi(2)).sqrt();
        if d > 1e-3 {
            return Err(FaceError::Model(format!(
                "feature point '{label}' (vertex {}) is {d:.4} units from its stated position: wrong mesh for this file?",
                e.index
            )));
        }
        let name = short_name(label);
        if features.iter().any(|f: &FeaturePoint| f.name == name) {
            return Err(FaceError::Model(format!("two feature points share the short name '{name}'")));
        }
        by_index.insert(e.index, name.clone());
        features.push(FeaturePoint { name, label: label.clone(), vertex: e.index, mirror: String::new() });
    }
    for (f, (_, e)) in features.iter_mut().zip(ff.feature_points.iter()) {
        f.mirror = by_index.get(&e.mirror_index).cloned().ok_or_else(|| {
            FaceError::Model(format!(
                "feature point '{}': its mirror vertex {} is not a feature point",
                f.label, e.mirror_index
            ))
        })?;
    }
    features.sort_by(|a, b| a.name.cmp(&b.name));
    let fv = |name: &str| -> Result<u32, FaceError> {
        features.iter().find(|f| f.name == name).map(|f| f.vertex).ok_or_else(|| FaceError::Json {
            file: "feature_points.json",
            msg: format!("feature point '{name}' is required by the region rules"),
        })
    };

    // Open the mouth and the eyes: drop every triangle whose three corners lie on one hole loop.
    let holes = ["lips_inner", "left_eye", "right_eye"];
    let mut hole_sets = Vec::new();
    for h in holes {
        hole_sets.push(loop_of(&ff, h)?.iter().copied().collect::<HashSet<u32>>());
    }
    let mut removed = [0usize; 3];
    let mut tris = Vec::with_capacity(mesh.triangles.len());
    for t in &mesh.triangles {
        if let Some(h) = hole_sets.iter().position(|s| t.iter().all(|v| s.contains(v))) {
            removed[h] += 1;
        } else {
            tris.push(*t);
        }
    }
    for (h, name) in holes.iter().enumerate() {
        let expected = hole_sets[h].len().saturating_sub(2);
        if removed[h] != expected {
            return Err(FaceError::Topology(format!(
                "loop '{name}' has {} vertices and should be closed by {expected} triangles, found {}",
                hole_sets[h].len(),
                removed[h]
            )));
        }
    }
    let top = Topology::new(n, &tris)?;
    let loop_names = ["face_oval", "lips_inner", "left_eye", "right_eye"];
    if top.boundary_loops.len() != 4 {
        return Err(FaceError::Topology(format!(
            "after opening the mouth and eyes the mesh has {} boundary loops, expected 4",
            top.boundary_loops.len()
        )));
    }
    let mut loop_sets = Vec::new();
    let mut base_loops = Vec::new();
    for name in loop_names {
        let want = loop_of(&ff, name)?;
        let Some(found) = top.boundary_loops.iter().find(|l| same_cycle(l, want)) else {
            return Err(FaceError::Topology(format!("no boundary loop equals the '{name}' loop")));
        };
        loop_sets.push((name.to_string(), found.iter().copied().collect::<HashSet<u32>>()));
        base_loops.push(BoundaryLoop { name: name.to_string(), vertices: found.clone() });
    }

    // Positions: scale (cm -> mm), then rotate about X, then translate.
    let scaled: Vec<[f64; 3]> = mesh.positions.iter().map(|p| p.map(|c| c * params.scale)).collect();
    let (s, c) = params.pitch_deg.to_radians().sin_cos();
    let t = params.translation_mm;
    let positions: Vec<[f64; 3]> =
        scaled.iter().map(|p| [p[0] + t[0], c * p[1] - s * p[2] + t[1], s * p[1] + c * p[2] + t[2]]).collect();

    // Regions on the base level.
    let brow = |a: &str, b: &str| -> Result<Vec<u32>, FaceError> {
        let mut v = loop_of(&ff, a)?.clone();
        v.extend(loop_of(&ff, b)?.iter().copied());
        Ok(v)
    };
    let inputs = regions::RuleInputs {
        pos: &scaled,
        lips_outer: loop_of(&ff, "lips_outer")?,
        lips_inner: loop_of(&ff, "lips_inner")?,
        left_eye: loop_of(&ff, "left_eye")?,
        right_eye: loop_of(&ff, "right_eye")?,
        left_brow: brow("left_eyebrow_upper", "left_eyebrow_lower")?,
        right_brow: brow("right_eyebrow_upper", "right_eyebrow_lower")?,
        nose_set: &nose.verts_sorted,
        corner_r: fv("mouth_corner_right")?,
        corner_l: fv("mouth_corner_left")?,
        inner_corner_r: fv("mouth_inner_corner_right")?,
        inner_corner_l: fv("mouth_inner_corner_left")?,
        labrale_sup: fv("upper_lip_top_mid")?,
        labrale_inf: fv("lower_lip_bottom_mid")?,
        subnasale: fv("subnasale")?,
        nasion: fv("nasion")?,
        alar_r: fv("nose_alar_right")?,
    };
    let hard = regions::base_regions(&inputs)?;
    for (r, name) in REGION_NAMES.iter().enumerate() {
        if !hard.contains(&r) {
            return Err(FaceError::Model(format!("region '{name}' received no vertex")));
        }
    }
    let adj = adjacency(n, &tris);
    let weights = regions::soft_weights(&positions, &adj, &hard, params.region_falloff_mm);
    let base = Level {
        positions,
        triangles: tris,
        region: hard.iter().map(|&r| r as u8).collect(),
        region_weights: weights,
        boundary_loops: base_loops,
    };
    let (coarse, coarse_steps) =
        subdivide_level(&base, params.coarse_subdivisions, 0, params.max_offset_ratio, &loop_sets)?;
    let (fine, fine_steps) = subdivide_level(
        &coarse,
        params.fine_subdivisions,
        params.fine_boundary_refinements,
        params.max_offset_ratio,
        &loop_sets,
    )?;
    Ok(FaceModel { params: params.clone(), base, coarse, fine, coarse_steps, fine_steps, feature_points: features })
}
