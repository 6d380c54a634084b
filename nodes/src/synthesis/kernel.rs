//! Synthesis with the learned generative model (paper §5): style morphing (eq. 5) and
//! geometry-independent expression transfer.
//!
//! The model is `y = A x_3 b x_2 psi(x)`: a tensor `A` (`d x n x J`, stored as in
//! [`crate::learn::kernel::style::StyleModel::tensor`]), GRBF centres on the mean
//! manifold, a style vector `b` and a point `x` of the unified manifold. Since `y` is
//! linear in `b`, every frame is `y_t = sum_j b_j(t) Y_j(x_t)` with the component
//! responses `Y_j(x) = A_j psi(x)`, computed once per sequence, so a style that changes
//! over time (dynamic morphing) costs no more than a fixed one.
//!
//! A subject's *track* is what `normalize` and `manifold.unify` kept of its sequence:
//! unified coordinates per frame, the base face size and the centroids. Tracks are read
//! at normalised time `tau` in [0, 1] (linear interpolation between frames), so two
//! subjects with different frame counts can be combined.

// Negated comparisons such as `!(x > 0.0)` are deliberate: they also reject NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use faer::{Mat, MatRef};

use crate::learn::kernel::error::{input, param, LearnError, Result};
use crate::learn::kernel::grbf::reconstruct;
use crate::learn::kernel::style::style_mapping;

/// The learned model as synthesis needs it.
#[derive(Debug, Clone, Copy)]
pub struct Generator<'a> {
    /// `A` flattened, `(d n) x J`, column `j` = vec(A_j) column-major.
    pub tensor: MatRef<'a, f64>,
    /// `d`, values per frame.
    pub rows: usize,
    /// `n = N + e + 1`.
    pub cols: usize,
    /// GRBF centres, row-major `N x e`.
    pub centres: &'a [f64],
    /// `e`, the dimension of the unified manifold.
    pub dim: usize,
}

impl Generator<'_> {
    /// Number of style components `J`.
    pub fn components(&self) -> usize {
        self.tensor.ncols()
    }

    /// The responses `Y_j = A_j psi(X)` (`T x d` each) at unified coordinates `coords`
    /// (`T x e`).
    pub fn responses(&self, coords: MatRef<'_, f64>) -> Result<Vec<Mat<f64>>> {
        let j = self.components();
        (0..j)
            .map(|c| {
                let mut e = vec![0.0; j];
                e[c] = 1.0;
                let a = style_mapping(self.tensor, self.rows, self.cols, &e)?;
                reconstruct(a.as_ref(), self.centres, self.dim, coords)
            })
            .collect()
    }

    /// Frames `y_t = sum_j b_t[j] Y_j(x_t)`, row-major `T x d`, for one style vector per
    /// frame (`styles.len() == coords.nrows()`).
    pub fn synthesize(&self, styles: &[Vec<f64>], coords: MatRef<'_, f64>) -> Result<Vec<f64>> {
        let t = coords.nrows();
        if styles.len() != t {
            return Err(LearnError::Shape {
                what: "style vectors (one per frame)".into(),
                expected: t,
                got: styles.len(),
            });
        }
        for b in styles {
            if b.len() != self.components() {
                return Err(LearnError::Shape {
                    what: "style vector".into(),
                    expected: self.components(),
                    got: b.len(),
                });
            }
            if !b.iter().all(|v| v.is_finite()) {
                return Err(LearnError::NonFinite { what: "style vector".into() });
            }
        }
        let ys = self.responses(coords)?;
        let d = self.rows;
        let mut out = vec![0.0; t * d];
        for (f, b) in styles.iter().enumerate() {
            let row = &mut out[f * d..(f + 1) * d];
            for (y, bj) in ys.iter().zip(b) {
                for (k, v) in row.iter_mut().enumerate() {
                    *v += bj * y[(f, k)];
                }
            }
        }
        Ok(out)
    }
}

/// What `normalize` and `manifold.unify` kept of one subject's sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// Unified coordinates, `T x e`.
    pub coords: Mat<f64>,
    /// Base face size (mm).
    pub scale: f64,
    /// Centroid of every frame (mm), `T` entries.
    pub centroids: Vec<[f64; 3]>,
    /// Head rotation of every frame relative to frame 0 (`normalize` with rigid =
    /// true; identities otherwise), `T` entries or empty (= identities).
    pub rotations: Vec<Rotation>,
}

use crate::learn::kernel::normalize::{centroid, rms_size};
pub use crate::learn::kernel::normalize::{Rotation, IDENTITY};

/// The rotation nearest to a 3 x 3 matrix (polar factor, by SVD; proper).
fn nearest_rotation(m: Rotation) -> Rotation {
    let a = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
    let svd = a.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return IDENTITY;
    };
    let mut d = nalgebra::Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        // Flip the axis of the smallest singular value.
        let k = (0..3).min_by(|&i, &j| svd.singular_values[i].total_cmp(&svd.singular_values[j])).unwrap_or(2);
        d[(k, k)] = -1.0;
    }
    let r = u * d * vt;
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| r[(i, j)]))
}

/// `a r1 + (1 - a) r2`, brought back to a rotation.
pub fn blend_rotation(r1: &Rotation, r2: &Rotation, a: f64) -> Rotation {
    if a == 1.0 {
        return *r1;
    }
    if a == 0.0 {
        return *r2;
    }
    nearest_rotation([0, 1, 2].map(|i| [0, 1, 2].map(|j| a * r1[i][j] + (1.0 - a) * r2[i][j])))
}

fn rotate(r: &Rotation, v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
}

impl Track {
    /// Checks the shapes and values.
    pub fn check(&self, what: &str) -> Result<()> {
        let t = self.coords.nrows();
        if t == 0 {
            return Err(param(format!("{what}: the track has no frames")));
        }
        if self.centroids.len() != t {
            return Err(LearnError::Shape {
                what: format!("{what}: centroids (one per frame)"),
                expected: t,
                got: self.centroids.len(),
            });
        }
        if !self.rotations.is_empty() && self.rotations.len() != t {
            return Err(LearnError::Shape {
                what: format!("{what}: rotations (one per frame)"),
                expected: t,
                got: self.rotations.len(),
            });
        }
        if !(self.scale > 0.0 && self.scale.is_finite()) {
            return Err(param(format!("{what}: the face size must be positive, got {}", self.scale)));
        }
        let finite = (0..t).all(|i| (0..self.coords.ncols()).all(|j| self.coords[(i, j)].is_finite()))
            && self.centroids.iter().all(|c| c.iter().all(|v| v.is_finite()));
        if !finite {
            return Err(LearnError::NonFinite { what: format!("{what}: track") });
        }
        Ok(())
    }

    /// Frames.
    pub fn frames(&self) -> usize {
        self.coords.nrows()
    }

    /// Frame position and blend weight of normalised time `tau` (clamped to [0, 1]).
    fn locate(&self, tau: f64) -> (usize, usize, f64) {
        let t = self.frames();
        if t == 1 {
            return (0, 0, 0.0);
        }
        let x = tau.clamp(0.0, 1.0) * (t - 1) as f64;
        let i = (x.floor() as usize).min(t - 2);
        (i, i + 1, x - i as f64)
    }

    /// Unified coordinates at normalised time `tau`.
    pub fn coords_at(&self, tau: f64) -> Vec<f64> {
        let (i, j, w) = self.locate(tau);
        (0..self.coords.ncols()).map(|c| (1.0 - w) * self.coords[(i, c)] + w * self.coords[(j, c)]).collect()
    }

    /// Centroid at normalised time `tau`.
    pub fn centroid_at(&self, tau: f64) -> [f64; 3] {
        let (i, j, w) = self.locate(tau);
        [0, 1, 2].map(|a| (1.0 - w) * self.centroids[i][a] + w * self.centroids[j][a])
    }

    /// Head rotation relative to frame 0 at normalised time `tau`.
    pub fn rotation_at(&self, tau: f64) -> Rotation {
        if self.rotations.is_empty() {
            return IDENTITY;
        }
        let (i, j, w) = self.locate(tau);
        if w == 0.0 {
            return self.rotations[i];
        }
        blend_rotation(&self.rotations[j], &self.rotations[i], w)
    }

    /// Centroid motion since frame 0 in units of the face size, at normalised time `tau`.
    pub fn motion_at(&self, tau: f64) -> [f64; 3] {
        let c = self.centroid_at(tau);
        [0, 1, 2].map(|a| (c[a] - self.centroids[0][a]) / self.scale)
    }
}

/// Normalised time of frame `f` of `t`.
pub fn tau(f: usize, t: usize) -> f64 {
    if t <= 1 {
        0.0
    } else {
        f as f64 / (t - 1) as f64
    }
}

/// Which unified coordinates drive a morph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MorphTiming {
    /// `x_t = a_t x1(tau) + (1 - a_t) x2(tau)`: the timing morphs with the style.
    Blend,
    /// The first subject's coordinates.
    First,
    /// The second subject's coordinates.
    Second,
}

/// Style morphing (eq. 5) on a model learned from normalised *positions*: frame `t` has
/// style `a_t b1 + (1 - a_t) b2`, unified coordinates per `timing`, and is
/// denormalised with the blended face size and centroid, so `a = 1` gives back subject
/// 1's sequence (geometry and expression) and `a = 0` subject 2's (with their own
/// timing). `alpha` holds `a_t` for every output frame. Returns the frames, each a list
/// of nodes (mm).
pub fn morph(
    generator: &Generator<'_>,
    styles: [&[f64]; 2],
    tracks: [&Track; 2],
    alpha: &[f64],
    timing: MorphTiming,
) -> Result<Vec<Vec<[f64; 3]>>> {
    if alpha.is_empty() {
        return Err(param("a morph needs at least one frame"));
    }
    if let Some(a) = alpha.iter().find(|a| !a.is_finite()) {
        return Err(param(format!("the morph weight must be finite, got {a}")));
    }
    for (k, t) in tracks.iter().enumerate() {
        t.check(&format!("subject {}", k + 1))?;
        if t.coords.ncols() != generator.dim {
            return Err(LearnError::Shape {
                what: format!("subject {}'s unified coordinates", k + 1),
                expected: generator.dim,
                got: t.coords.ncols(),
            });
        }
    }
    if !generator.rows.is_multiple_of(3) {
        return Err(param(format!("the model gives {} values per frame, not 3 per node", generator.rows)));
    }
    let n = alpha.len();
    let e = generator.dim;
    let coords = Mat::from_fn(n, e, |f, c| {
        let tt = tau(f, n);
        let a = alpha[f];
        match timing {
            MorphTiming::Blend => a * tracks[0].coords_at(tt)[c] + (1.0 - a) * tracks[1].coords_at(tt)[c],
            MorphTiming::First => tracks[0].coords_at(tt)[c],
            MorphTiming::Second => tracks[1].coords_at(tt)[c],
        }
    });
    let bs: Vec<Vec<f64>> =
        alpha.iter().map(|&a| styles[0].iter().zip(styles[1]).map(|(x, y)| a * x + (1.0 - a) * y).collect()).collect();
    let q = generator.synthesize(&bs, coords.as_ref())?;
    let d = generator.rows;
    Ok((0..n)
        .map(|f| {
            let a = alpha[f];
            let tt = tau(f, n);
            let s = a * tracks[0].scale + (1.0 - a) * tracks[1].scale;
            let (c1, c2) = (tracks[0].centroid_at(tt), tracks[1].centroid_at(tt));
            let c = [0, 1, 2].map(|k| a * c1[k] + (1.0 - a) * c2[k]);
            let r = blend_rotation(&tracks[0].rotation_at(tt), &tracks[1].rotation_at(tt), a);
            q[f * d..(f + 1) * d]
                .chunks_exact(3)
                .map(|p| {
                    let x = rotate(&r, [s * p[0], s * p[1], s * p[2]]);
                    [0, 1, 2].map(|k| x[k] + c[k])
                })
                .collect()
        })
        .collect())
}

/// Face size and centroid of a base geometry, as `normalize` defines them: the RMS
/// distance of the nodes from their centroid.
pub fn face_size(base: &[[f64; 3]]) -> Result<(f64, [f64; 3])> {
    if base.is_empty() {
        return Err(param("the base geometry has no nodes"));
    }
    if !base.iter().all(|p| p.iter().all(|v| v.is_finite())) {
        return Err(LearnError::NonFinite { what: "base geometry".into() });
    }
    let flat: Vec<f64> = base.iter().flatten().copied().collect();
    let c = centroid(&flat);
    let s = rms_size(&flat, c);
    if !(s > 0.0) {
        return Err(input("the base geometry has zero size: all its nodes coincide"));
    }
    Ok((s, c))
}

/// One source of a transferred style: its weight, and its track (for the centroid
/// motion, and for [`transfer_copy`] its displacements).
#[derive(Debug, Clone, Copy)]
pub struct Source<'a> {
    /// Weight in the mix.
    pub weight: f64,
    /// The subject's track.
    pub track: &'a Track,
}

/// How a transfer places the result.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TransferParams {
    /// Add the sources' head motion: the centroid travel (in face sizes, scaled to the
    /// base's face size), which `normalize` took out of the displacements, and, when
    /// `normalize` removed it too (rigid = true), the head rotation of the timing
    /// subject (of the heaviest source for the copy baseline), about the base's centroid.
    pub translation: bool,
}

/// `c + R (base - c + S u) + S m`: the displaced base, turned by the head rotation
/// about the base's centroid `c`, moved by the head travel.
fn place(
    base: &[[f64; 3]],
    (scale, c): (f64, [f64; 3]),
    disp: &[f64],
    motion: [f64; 3],
    rotation: &Rotation,
) -> Vec<[f64; 3]> {
    base.iter()
        .zip(disp.chunks_exact(3))
        .map(|(p, u)| {
            let x = rotate(rotation, [0, 1, 2].map(|k| p[k] - c[k] + scale * u[k]));
            [0, 1, 2].map(|k| c[k] + x[k] + scale * motion[k])
        })
        .collect()
}

/// Index of the largest weight by magnitude (the first of equals; 0 when empty).
pub fn heaviest(weights: impl IntoIterator<Item = f64>) -> usize {
    let mut best = (0, f64::NEG_INFINITY);
    for (i, w) in weights.into_iter().enumerate() {
        if w.abs() > best.1 {
            best = (i, w.abs());
        }
    }
    best.0
}

fn mix_motion(sources: &[Source<'_>], tt: f64) -> [f64; 3] {
    let mut m = [0.0; 3];
    for s in sources {
        let x = s.track.motion_at(tt);
        for k in 0..3 {
            m[k] += s.weight * x[k];
        }
    }
    m
}

fn check_sources(sources: &[Source<'_>], dim: Option<usize>) -> Result<()> {
    if sources.is_empty() {
        return Err(param("a transfer needs at least one source style"));
    }
    for (k, s) in sources.iter().enumerate() {
        if !s.weight.is_finite() {
            return Err(param(format!("source {k}: the weight must be finite, got {}", s.weight)));
        }
        s.track.check(&format!("source {k}"))?;
        if let Some(e) = dim {
            if s.track.coords.ncols() != e {
                return Err(LearnError::Shape {
                    what: format!("source {k}'s unified coordinates"),
                    expected: e,
                    got: s.track.coords.ncols(),
                });
            }
        }
    }
    Ok(())
}

/// Geometry-independent transfer (§5.2) with a model learned from normalised
/// *displacements*: style `b` (e.g. `sum_s w_s b^s`), driven through the unified
/// coordinates of `timing`'s frames, added to the base geometry scaled by the base's
/// face size: `y_t = base + S (D(b, x_t) + m_t)`, `m_t` the sources' weighted centroid
/// motion when `params.translation`. Returns one frame per frame of `timing`.
pub fn transfer(
    generator: &Generator<'_>,
    style: &[f64],
    timing: &Track,
    sources: &[Source<'_>],
    base: &[[f64; 3]],
    params: &TransferParams,
) -> Result<Vec<Vec<[f64; 3]>>> {
    check_sources(sources, Some(generator.dim))?;
    timing.check("timing")?;
    if generator.rows != 3 * base.len() {
        return Err(input(format!(
            "the base geometry has {} nodes, the model was learned on meshes of {}: the base must be in \
             correspondence with them (the same topology)",
            base.len(),
            generator.rows / 3
        )));
    }
    let size = face_size(base)?;
    let t = timing.frames();
    let styles = vec![style.to_vec(); t];
    let disp = generator.synthesize(&styles, timing.coords.as_ref())?;
    let d = generator.rows;
    Ok((0..t)
        .map(|f| {
            let m = if params.translation { mix_motion(sources, tau(f, t)) } else { [0.0; 3] };
            let r = if params.translation { timing.rotation_at(tau(f, t)) } else { IDENTITY };
            place(base, size, &disp[f * d..(f + 1) * d], m, &r)
        })
        .collect())
}

/// The naive baseline of a transfer: the sources' own normalised displacements
/// (row-major `T_s x 3 nodes`, one per source, weighted and read at normalised time),
/// copied onto the base and scaled by its face size; `frames` output frames.
pub fn transfer_copy(
    displacements: &[&[f64]],
    sources: &[Source<'_>],
    base: &[[f64; 3]],
    frames: usize,
    params: &TransferParams,
) -> Result<Vec<Vec<[f64; 3]>>> {
    check_sources(sources, None)?;
    if displacements.len() != sources.len() {
        return Err(param("one displacement sequence per source is needed"));
    }
    if frames == 0 {
        return Err(param("a transfer needs at least one frame"));
    }
    let d = 3 * base.len();
    for (k, (disp, s)) in displacements.iter().zip(sources).enumerate() {
        if disp.len() != s.track.frames() * d {
            return Err(LearnError::Shape {
                what: format!("source {k}'s displacements (frames x 3 nodes of the base)"),
                expected: s.track.frames() * d,
                got: disp.len(),
            });
        }
        crate::learn::kernel::error::check_finite(&format!("source {k}'s displacements"), disp)?;
    }
    let size = face_size(base)?;
    Ok((0..frames)
        .map(|f| {
            let tt = tau(f, frames);
            let mut u = vec![0.0; d];
            for (disp, s) in displacements.iter().zip(sources) {
                let (i, j, w) = s.track.locate(tt);
                for (k, v) in u.iter_mut().enumerate() {
                    *v += s.weight * ((1.0 - w) * disp[i * d + k] + w * disp[j * d + k]);
                }
            }
            let m = if params.translation { mix_motion(sources, tt) } else { [0.0; 3] };
            let r = if params.translation {
                sources[heaviest(sources.iter().map(|s| s.weight))].track.rotation_at(tt)
            } else {
                IDENTITY
            };
            place(base, size, &u, m, &r)
        })
        .collect())
}

#[cfg(test)]
mod tests;
