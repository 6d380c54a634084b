//! `eval.depth`: error of a decoded point cloud against the ground-truth surface.
//!
//! Each point's error is its Euclidean distance to the closest point of a triangle mesh
//! (exact point-triangle distance, found with a bounding-volume hierarchy over the
//! triangles and branch-and-bound search, so no neighbourhood radius has to be guessed).
//! The summary gives RMS, median, 99th percentile and the count of points farther than a
//! threshold (1 mm by default: a 2 pi error moves a point by about a fringe period's
//! depth, far more than that); completeness compares decoded pixels with the truth
//! visibility mask of pixels whose surface point both camera and projector see.

use rayon::prelude::*;

mod bvh;
pub use bvh::{barycentric, closest_point_on_triangle, MeshBvh};

/// Typed error of the depth evaluation.
#[derive(Clone, Debug, PartialEq)]
pub enum EvalError {
    /// The truth mesh has no triangle, or a face refers to a missing vertex, or a vertex
    /// is not finite.
    BadMesh(String),
    /// Inputs of inconsistent length.
    Length(String),
    /// A parameter out of range.
    BadParams(String),
}

impl std::fmt::Display for EvalError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EvalError::BadMesh(m) => write!(f, "truth mesh unusable: {m}"),
            EvalError::Length(m) => write!(f, "inconsistent inputs: {m}"),
            EvalError::BadParams(m) => write!(f, "bad evaluation parameters: {m}"),
        }
    }
}

impl std::error::Error for EvalError {}

/// Parameters of the depth evaluation.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalParams {
    /// Distance above which a point counts as an outlier, mm. Default 1.0 (issue 4).
    pub outlier_mm: f64,
}

impl Default for EvalParams {
    fn default() -> Self {
        EvalParams { outlier_mm: 1.0 }
    }
}

/// Summary of the depth errors of one point cloud.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthReport {
    /// Number of evaluated points (non-finite points are counted in `invalid` instead).
    pub count: usize,
    /// Points with a non-finite coordinate (should always be 0 for the decoder).
    pub invalid: usize,
    /// Root mean square distance to the truth surface, mm (0 when `count` is 0).
    pub rms: f64,
    /// Mean distance, mm.
    pub mean: f64,
    /// Median distance, mm (linear interpolation between order statistics, as numpy).
    pub median: f64,
    /// 99th percentile of the distance, mm (same interpolation).
    pub p99: f64,
    /// Largest distance, mm.
    pub max: f64,
    /// Points farther than `outlier_mm` from the surface.
    pub over_threshold: usize,
    /// Decoded pixels inside the visibility mask divided by the mask's pixel count
    /// (None when no mask was given or it is empty).
    pub completeness: Option<f64>,
    /// Decoded pixels outside the visibility mask (None without a mask).
    pub outside_mask: Option<usize>,
}

/// Truth visibility of one frame: pixels of the face that both camera and projector see.
#[derive(Clone, Copy, Debug)]
pub struct Visibility<'a> {
    pub width: usize,
    pub height: usize,
    /// Row-major, `width * height` flags.
    pub mask: &'a [bool],
}

/// Distances of `points` to the mesh, in input order, computed on the caller's rayon
/// pool (each distance is independent, so the result does not depend on thread count).
/// Non-finite points get `f64::INFINITY`, which [`summarize`] counts as invalid.
pub fn point_distances(bvh: &MeshBvh, points: &[[f64; 3]]) -> Vec<f64> {
    points
        .par_iter()
        .with_min_len(256)
        .map(|p| if p.iter().all(|c| c.is_finite()) { bvh.distance(*p) } else { f64::INFINITY })
        .collect()
}

/// [`point_distances`] given, per point, its distance to a point known to lie on the
/// mesh (such as the surface point the camera ray of its pixel hits; see
/// [`MeshBvh::distance_within`]): the same distances, found with far less search.
pub fn point_distances_within(bvh: &MeshBvh, points: &[[f64; 3]], bounds: &[f64]) -> Vec<f64> {
    points
        .par_iter()
        .zip(bounds.par_iter())
        .with_min_len(256)
        .map(|(p, &b)| {
            if !p.iter().all(|c| c.is_finite()) {
                f64::INFINITY
            } else if b.is_finite() {
                bvh.distance_within(*p, b)
            } else {
                bvh.distance(*p)
            }
        })
        .collect()
}

/// Percentile with linear interpolation on sorted data (numpy's default method).
fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let pos = q / 100.0 * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let t = pos - lo as f64;
    sorted[lo] + (sorted[hi] - sorted[lo]) * t
}

/// Summarises distances (from [`point_distances`]) and pixel coverage.
///
/// `pixels` are the decoded pixels (u, v) of the same points, used only for
/// completeness; give an empty slice together with `visibility = None` to skip it.
pub fn summarize(
    distances: &[f64],
    pixels: &[[u16; 2]],
    visibility: Option<Visibility<'_>>,
    params: &EvalParams,
) -> Result<DepthReport, EvalError> {
    if !(params.outlier_mm.is_finite() && params.outlier_mm >= 0.0) {
        return Err(EvalError::BadParams("outlier_mm must be finite and non-negative".into()));
    }
    let mut d: Vec<f64> = distances.iter().copied().filter(|x| x.is_finite()).collect();
    let invalid = distances.len() - d.len();
    d.sort_by(|a, b| a.total_cmp(b));
    let count = d.len();
    // Sums in sorted order: a fixed order, so bit-identical across runs.
    let (mut s1, mut s2) = (0.0, 0.0);
    for &x in &d {
        s1 += x;
        s2 += x * x;
    }
    let n = count.max(1) as f64;
    let over = d.iter().filter(|&&x| x > params.outlier_mm).count();
    let (completeness, outside_mask) = match visibility {
        None => (None, None),
        Some(vis) => {
            if vis.mask.len() != vis.width * vis.height {
                return Err(EvalError::Length(format!(
                    "visibility mask has {} entries for a {} x {} image",
                    vis.mask.len(),
                    vis.width,
                    vis.height
                )));
            }
            if pixels.len() != distances.len() {
                return Err(EvalError::Length(format!("{} pixels for {} points", pixels.len(), distances.len())));
            }
            let mut seen = vec![false; vis.mask.len()];
            let mut outside = 0usize;
            for px in pixels {
                let (u, v) = (px[0] as usize, px[1] as usize);
                if u >= vis.width || v >= vis.height {
                    outside += 1;
                    continue;
                }
                let i = v * vis.width + u;
                if vis.mask[i] {
                    seen[i] = true;
                } else {
                    outside += 1;
                }
            }
            let total = vis.mask.iter().filter(|&&m| m).count();
            let hit = seen.iter().filter(|&&m| m).count();
            let c = if total > 0 { Some(hit as f64 / total as f64) } else { None };
            (c, Some(outside))
        }
    };
    Ok(DepthReport {
        count,
        invalid,
        rms: if count > 0 { (s2 / n).sqrt() } else { 0.0 },
        mean: if count > 0 { s1 / n } else { 0.0 },
        median: percentile(&d, 50.0),
        p99: percentile(&d, 99.0),
        max: d.last().copied().unwrap_or(0.0),
        over_threshold: over,
        completeness,
        outside_mask,
    })
}

/// Convenience: builds the BVH, measures and summarises in one call.
pub fn evaluate_depth(
    points: &[[f64; 3]],
    pixels: &[[u16; 2]],
    vertices: &[[f64; 3]],
    faces: &[[u32; 3]],
    visibility: Option<Visibility<'_>>,
    params: &EvalParams,
) -> Result<DepthReport, EvalError> {
    let bvh = MeshBvh::new(vertices, faces)?;
    let d = point_distances(&bvh, points);
    summarize(&d, pixels, visibility, params)
}

#[cfg(test)]
mod tests;
