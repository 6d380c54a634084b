//! A synthesised mesh sequence against the truth of the same performance.
//!
//! Two correspondences: `Anchor` (the truth has another topology, e.g. ICT-FaceKit
//! against the generic model): every synthesised vertex of frame 0 is anchored on the
//! truth surface of frame 0 exactly as [`crate::evaltrack::kernel`] does for tracking,
//! and at frame `t` its error is the distance to that anchor moved with the truth;
//! `Vertex` (same topology, e.g. a morph against the tracked sequence it came from):
//! vertex `i` against truth vertex `i`. The surface distance (to the closest truth point
//! of the same instant) is reported beside it.
//!
//! A synthesised sequence carries its base's placement, which says nothing about the
//! synthesis (a transfer onto a new actor keeps where that actor's scan put the head).
//! With `align` the whole sequence is moved by the one rigid transform that best fits
//! frame 0 onto the truth's frame 0 (iterated closest points on the truth surface for
//! `Anchor`, Kabsch on the vertex pairs for `Vertex`), chosen before any expression is
//! looked at, and the same for every frame.

use nalgebra::Vector3;

use crate::evaldepth::kernel::{EvalError, MeshBvh};
use crate::evaltrack::kernel::{anchor, anchor_on, facing_triangles, quantile, Anchor, AnchorParams};
use crate::register::kernel::rigid::{procrustes, ScaleMode, Similarity};

/// How synthesised vertices correspond to the truth.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Correspondence {
    /// Surface anchors at frame 0 (any topology).
    Anchor,
    /// Vertex `i` is truth vertex `i` (same topology).
    Vertex,
}

/// Parameters of [`evaluate`].
#[derive(Clone, Debug, PartialEq)]
pub struct SeqParams {
    /// Correspondence.
    pub correspondence: Correspondence,
    /// Anchors: truth vertices `0..face_vertices` are the face region.
    pub face_vertices: usize,
    /// Fit frame 0 rigidly onto the truth first.
    pub align: bool,
    /// Closest-point iterations of the alignment (anchors). Default 30.
    pub align_iterations: usize,
}

impl Default for SeqParams {
    fn default() -> Self {
        SeqParams {
            correspondence: Correspondence::Anchor,
            face_vertices: usize::MAX,
            align: false,
            align_iterations: 30,
        }
    }
}

/// Errors of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameError {
    /// Vertices evaluated.
    pub vertices: usize,
    /// Mean, 95th percentile and largest error (mm).
    pub mean: f64,
    pub p95: f64,
    pub max: f64,
    /// Mean distance to the truth surface (mm).
    pub surface_mean: f64,
}

/// Result of [`evaluate`].
#[derive(Clone, Debug)]
pub struct SeqErrors {
    /// One per frame.
    pub frames: Vec<FrameError>,
    /// The alignment applied (identity without `align`).
    pub alignment: Similarity,
}

impl SeqErrors {
    /// Rotation angle of the alignment, degrees.
    pub fn rotation_deg(&self) -> f64 {
        let r = &self.alignment.rotation;
        (((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0)).acos().to_degrees()
    }
    /// Length of the alignment's translation, mm.
    pub fn translation_mm(&self) -> f64 {
        self.alignment.translation.norm()
    }
}

fn check_frames(what: &str, frames: &[&[[f64; 3]]]) -> Result<(), EvalError> {
    for (f, v) in frames.iter().enumerate() {
        if let Some(i) = v.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
            return Err(EvalError::BadMesh(format!("{what} frame {f}: vertex {i} is not finite")));
        }
    }
    Ok(())
}

fn fit(src: &[[f64; 3]], dst: &[[f64; 3]]) -> Result<Similarity, EvalError> {
    procrustes(src, dst, ScaleMode::Fixed).map_err(|e| EvalError::BadMesh(format!("alignment: {e}")))
}

/// One Gauss-Newton step of point-to-plane ICP: the small rigid motion (rotation vector
/// `w`, translation `t`) minimising `sum ((p + w x p + t - q) . n)^2`, lightly damped so
/// that directions the surface does not constrain stay put.
fn point_to_plane_step(pairs: &[([f64; 3], [f64; 3], [f64; 3])]) -> Result<Similarity, EvalError> {
    use nalgebra::{Matrix6, Rotation3, Vector6};
    if pairs.len() < 6 {
        return Err(EvalError::BadMesh(format!("alignment: only {} vertices anchored on the truth", pairs.len())));
    }
    let mut a = Matrix6::<f64>::zeros();
    let mut b = Vector6::<f64>::zeros();
    for (p, q, n) in pairs {
        let (p, q, n) = (Vector3::from(*p), Vector3::from(*q), Vector3::from(*n));
        let j = Vector6::new(0.0, 0.0, 0.0, n[0], n[1], n[2]);
        let pxn = p.cross(&n);
        let j = Vector6::new(pxn[0], pxn[1], pxn[2], j[3], j[4], j[5]);
        let r = (p - q).dot(&n);
        a += j * j.transpose();
        b -= j * r;
    }
    let damp = 1e-9 * a.trace().max(1e-300);
    for i in 0..6 {
        a[(i, i)] += damp;
    }
    let x = a.cholesky().ok_or_else(|| EvalError::BadMesh("alignment: singular normal equations".into()))?.solve(&b);
    let w = Vector3::new(x[0], x[1], x[2]);
    Ok(Similarity { rotation: *Rotation3::new(w).matrix(), scale: 1.0, translation: Vector3::new(x[3], x[4], x[5]) })
}

/// The rigid transform fitting synthesised frame 0 onto truth frame 0.
fn align_first(
    synth: &[[f64; 3]],
    truth: &[[f64; 3]],
    faces: &[[u32; 3]],
    p: &SeqParams,
    anchor_params: &AnchorParams,
) -> Result<Similarity, EvalError> {
    if p.correspondence == Correspondence::Vertex {
        return fit(synth, truth);
    }
    let bvh = MeshBvh::new(truth, faces)?;
    let facing = facing_triangles(truth, faces, anchor_params);
    let mut total = Similarity::identity();
    for _ in 0..p.align_iterations.max(1) {
        let moved = total.apply_all(synth);
        let anchors = anchor_on(&bvh, &facing, &moved, truth, faces)?;
        let mut pairs = Vec::new();
        for (v, an) in moved.iter().zip(&anchors) {
            if an.evaluated {
                let [a, b, c] = faces[an.triangle as usize].map(|k| Vector3::from(truth[k as usize]));
                let n = (b - a).cross(&(c - a));
                let len = n.norm();
                if len > 0.0 {
                    let n = n / len;
                    pairs.push((*v, an.point(truth, faces), [n[0], n[1], n[2]]));
                }
            }
        }
        let step = point_to_plane_step(&pairs)?;
        total = step.compose(&total);
        let moved_by = pairs
            .iter()
            .map(|(v, _, _)| {
                let x = Vector3::from(*v);
                (step.rotation * x + step.translation - x).norm()
            })
            .fold(0.0f64, f64::max);
        if moved_by < 1e-7 {
            break;
        }
    }
    Ok(total)
}

/// Errors of a synthesised sequence against the truth frames of the same instants
/// (`truth[t]` for `synth[t]`), with the truth's triangles.
pub fn evaluate(
    synth: &[&[[f64; 3]]],
    truth: &[&[[f64; 3]]],
    faces: &[[u32; 3]],
    p: &SeqParams,
) -> Result<SeqErrors, EvalError> {
    use rayon::prelude::*;
    if synth.is_empty() {
        return Err(EvalError::Length("the sequence has no frames".into()));
    }
    if synth.len() != truth.len() {
        return Err(EvalError::Length(format!("{} synthesised frames, {} truth frames", synth.len(), truth.len())));
    }
    check_frames("synthesised", synth)?;
    check_frames("truth", truth)?;
    let n = synth[0].len();
    if let Some(f) = synth.iter().position(|v| v.len() != n) {
        return Err(EvalError::Length(format!(
            "synthesised frame {f} has {} vertices, frame 0 has {n}",
            synth[f].len()
        )));
    }
    if p.correspondence == Correspondence::Vertex {
        if let Some(f) = truth.iter().position(|v| v.len() != n) {
            return Err(EvalError::Length(format!(
                "vertex correspondence needs the same vertices: truth frame {f} has {}, the sequence {n}",
                truth[f].len()
            )));
        }
    }
    let ap = AnchorParams { face_vertices: p.face_vertices, camera: [0.0; 3] };
    let alignment = if p.align { align_first(synth[0], truth[0], faces, p, &ap)? } else { Similarity::identity() };
    let moved: Vec<Vec<[f64; 3]>> = synth.iter().map(|v| alignment.apply_all(v)).collect();
    let anchors: Option<Vec<Anchor>> = match p.correspondence {
        Correspondence::Anchor => Some(anchor(&moved[0], truth[0], faces, &ap)?),
        Correspondence::Vertex => None,
    };
    // One hierarchy over the first truth frame, refitted per frame (same results).
    let template = MeshBvh::new(truth[0], faces)?;
    let frames = moved
        .par_iter()
        .zip(truth.par_iter())
        .map(|(v, t)| -> Result<FrameError, EvalError> {
            let bvh = template.refit(t, faces)?;
            let idx: Vec<usize> = match &anchors {
                Some(a) => (0..n).filter(|&i| a[i].evaluated).collect(),
                None => (0..n).collect(),
            };
            let mut err: Vec<f64> = Vec::with_capacity(idx.len());
            let mut surf = 0.0;
            for &i in &idx {
                let q = match &anchors {
                    Some(a) => a[i].point(t, faces),
                    None => t[i],
                };
                let e = (0..3).map(|k| (v[i][k] - q[k]).powi(2)).sum::<f64>().sqrt();
                err.push(e);
                // q lies on the truth surface, so e bounds the surface distance.
                surf += bvh.distance_within(v[i], e);
            }
            err.sort_by(f64::total_cmp);
            let m = idx.len().max(1) as f64;
            Ok(FrameError {
                vertices: idx.len(),
                mean: err.iter().sum::<f64>() / m,
                p95: quantile(&err, 0.95),
                max: err.last().copied().unwrap_or(0.0),
                surface_mean: surf / m,
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(SeqErrors { frames, alignment })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Rotation3};

    /// A bumpy grid facing the camera (outward normal toward the origin), as two topologies.
    fn surface(n: usize, depth: f64) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        patch(n, depth, 50.0)
    }

    /// The same surface over [-half, half]^2.
    fn patch(n: usize, depth: f64, half: f64) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let mut v = Vec::new();
        for j in 0..n {
            for i in 0..n {
                let step = 2.0 * half / (n - 1) as f64;
                let (x, y) = (i as f64 * step - half, j as f64 * step - half);
                v.push([x, y, depth - 10.0 * (-(x * x + y * y) / 800.0).exp() + 0.002 * x * y]);
            }
        }
        let mut f = Vec::new();
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                let a = (j * n + i) as u32;
                let (b, c, d) = (a + 1, a + n as u32, a + n as u32 + 1);
                f.push([a, c, b]);
                f.push([b, c, d]);
            }
        }
        (v, f)
    }

    fn deform(v: &[[f64; 3]], s: f64) -> Vec<[f64; 3]> {
        v.iter().map(|p| [p[0], p[1], p[2] - s * (-(p[0] * p[0] + (p[1] - 10.0).powi(2)) / 300.0).exp()]).collect()
    }

    fn transform(v: &[[f64; 3]], r: &Matrix3<f64>, t: [f64; 3]) -> Vec<[f64; 3]> {
        v.iter()
            .map(|p| {
                let y = r * Vector3::new(p[0], p[1], p[2]);
                [y[0] + t[0], y[1] + t[1], y[2] + t[2]]
            })
            .collect()
    }

    #[test]
    fn the_truth_itself_has_zero_error_in_both_correspondences() {
        let (v, f) = surface(30, 600.0);
        let seq: Vec<Vec<[f64; 3]>> = (0..4).map(|t| deform(&v, t as f64)).collect();
        let refs: Vec<&[[f64; 3]]> = seq.iter().map(|x| x.as_slice()).collect();
        for c in [Correspondence::Anchor, Correspondence::Vertex] {
            let p = SeqParams { correspondence: c, ..SeqParams::default() };
            let e = evaluate(&refs, &refs, &f, &p).unwrap();
            for fe in &e.frames {
                assert!(fe.max < 1e-9 && fe.surface_mean < 1e-9, "{c:?}: {fe:?}");
                assert!(fe.vertices > 800);
            }
        }
    }

    #[test]
    fn alignment_removes_a_rigid_offset_of_the_whole_sequence_but_not_a_wrong_motion() {
        let (v, f) = surface(30, 600.0);
        let (vf, _) = patch(23, 600.0, 35.0); // another sampling of the inner part of the surface
        let truth: Vec<Vec<[f64; 3]>> = (0..4).map(|t| deform(&v, t as f64)).collect();
        let synth: Vec<Vec<[f64; 3]>> = (0..4).map(|t| deform(&vf, t as f64)).collect();
        let r = *Rotation3::from_euler_angles(0.03, -0.02, 0.04).matrix();
        // A head-sized misplacement: about 3 degrees about the patch centre, and a few mm.
        let c = Vector3::new(0.0, 0.0, 600.0);
        let t = c - r * c + Vector3::new(2.0, -1.5, 3.0);
        let off: Vec<Vec<[f64; 3]>> = synth.iter().map(|s| transform(s, &r, [t[0], t[1], t[2]])).collect();
        let tr: Vec<&[[f64; 3]]> = truth.iter().map(|x| x.as_slice()).collect();
        let sr: Vec<&[[f64; 3]]> = off.iter().map(|x| x.as_slice()).collect();
        let p = SeqParams { correspondence: Correspondence::Anchor, align: true, ..SeqParams::default() };
        let e = evaluate(&sr, &tr, &f, &p).unwrap();
        for fe in &e.frames {
            assert!(fe.mean < 0.02, "{fe:?}");
        }
        assert!((e.rotation_deg() - 3.05).abs() < 0.2, "{}", e.rotation_deg());
        let no = evaluate(&sr, &tr, &f, &SeqParams { align: false, ..p.clone() }).unwrap();
        assert!(no.frames[3].mean > 1.0);
        // A sequence that moves half as much is wrong by about half the motion at the bump.
        let half: Vec<Vec<[f64; 3]>> = (0..4).map(|t| deform(&vf, t as f64 * 0.5)).collect();
        let hr: Vec<&[[f64; 3]]> = half.iter().map(|x| x.as_slice()).collect();
        let e = evaluate(&hr, &tr, &f, &p).unwrap();
        // Frame 0 is right up to the truth's piecewise-linear interpolation of the smooth
        // surface: h^2 / 8 (|f_xx| + 2 |f_xy| + |f_yy|) with the bump's curvature 0.025 / mm.
        let h = 100.0 / 29.0;
        let bound = h * h / 8.0 * (2.0 * 0.025 + 2.0 * 0.002);
        assert!(e.frames[0].max < bound, "{:?} (bound {bound})", e.frames[0]);
        assert!(e.frames[3].max > 1.3 && e.frames[3].max < 1.6, "{:?}", e.frames[3]);
    }

    #[test]
    fn vertex_correspondence_measures_vertex_distances_exactly() {
        let (v, f) = surface(20, 600.0);
        let moved: Vec<[f64; 3]> = v.iter().map(|p| [p[0], p[1], p[2] + 0.5]).collect();
        let p = SeqParams { correspondence: Correspondence::Vertex, ..SeqParams::default() };
        let e = evaluate(&[&moved], &[&v], &f, &p).unwrap();
        assert!((e.frames[0].mean - 0.5).abs() < 1e-9 && (e.frames[0].max - 0.5).abs() < 1e-9);
        let aligned = evaluate(&[&moved], &[&v], &f, &SeqParams { align: true, ..p }).unwrap();
        assert!(aligned.frames[0].max < 1e-9);
        assert!((aligned.translation_mm() - 0.5).abs() < 1e-9);
    }

    #[test]
    fn mismatched_input_is_an_error() {
        let (v, f) = surface(10, 600.0);
        let p = SeqParams { correspondence: Correspondence::Vertex, ..SeqParams::default() };
        assert!(evaluate(&[&v[..50]], &[&v], &f, &p).unwrap_err().to_string().contains("same vertices"));
        assert!(evaluate(&[&v, &v], &[&v], &f, &p).unwrap_err().to_string().contains("truth frames"));
        let mut bad = v.clone();
        bad[3][1] = f64::NAN;
        assert!(evaluate(&[&bad], &[&v], &f, &p).unwrap_err().to_string().contains("vertex 3"));
        assert!(evaluate(&[], &[], &f, &p).is_err());
    }
}
