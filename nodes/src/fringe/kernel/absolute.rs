//! Absolute fringe order for spatially unwrapped groups: the cross marker of SPEC §4,
//! or the working-distance prior.
//!
//! Marker. Inside the cross the pattern has no fringe (B = 0, A kept), so the data
//! modulation gamma = B / A drops to the noise level there while it stays high around
//! it. The cross centre projects onto the epipolar line of the projector pixel
//! (mu, mv): for each candidate distance q along the projector ray through (mu, mv)
//! (sampled uniformly in 1/q so that successive candidates move about half a camera
//! pixel), the cross is laid on the surface patch at that distance, assumed
//! perpendicular to the projector axis, and projected into the camera: 20 samples on
//! the arms and 8 in the quadrants between them. The score is
//! `1 - max over the four arms of mean(arm gamma) / mean(quadrant gamma)`: all four
//! arms must be dark, where a dark line or edge darkens at most two. An arm sample takes
//! the lowest gamma of the four pixels around it (the arms are only ~2 camera pixels
//! wide) and counts only where the pixel is lit (offset above the mask's threshold):
//! shadow and background carry no fringe either and must not pass for an arm (before
//! this rule the search locked onto the background at the image edge on every synthetic
//! face). Quadrant samples count only on the phase mask's valid pixels. The
//! best-scoring candidate is the marker if its score reaches `min_contrast` and its
//! quadrants carry fringe. Its absolute phase is `2 pi mu / period`. The unwrapped
//! relative phase of the group that surrounds the centre is fitted by a plane
//! (least squares over the group's pixels within the cross's radius) and evaluated at
//! the centre; the group's order is the integer that maps that value onto
//! `2 pi mu / period`.
//!
//! Prior. For a group without marker, every order that keeps its phase inside the
//! projector is tried; the one whose triangulated median depth (over up to 256 pixels of
//! the group, in raster order) is closest to the working distance wins. Adjacent orders
//! differ by about one fringe period of depth (about 16 mm with the default rig), so
//! the prior is only right for surfaces whose median depth is within half of that of the
//! working distance: a planar target, not a face at an unknown distance. It is off by
//! default for the groups the marker does not reach.

use std::f64::consts::TAU;

use super::spatial::{Groups, NO_GROUP};
use super::triangulate::Triangulator;
use crate::rig::{Camera, Marker, Projector};

/// Parameters of the marker search.
#[derive(Clone, Debug, PartialEq)]
pub struct MarkerParams {
    /// Range of distances (mm, along the projector's optical axis) searched for the
    /// cross. Default [250, 3000]: any sensible face distance.
    pub depth_range: [f64; 2],
    /// Spacing of candidates along the epipolar line, camera pixels. Default 0.5.
    pub step_px: f64,
    /// Smallest accepted contrast `1 - arm/quadrant` of data modulation. Default 0.4:
    /// the true cross scores about 0.8-0.95 without noise, fringe areas about 0.
    pub min_contrast: f32,
    /// Smallest mean data modulation in the quadrants (there must be fringe around the
    /// cross). Default 0.15, as the mask's `min_gamma`.
    pub min_quadrant_gamma: f32,
    /// Fewest group pixels needed around the centre to fit the phase plane. Default 12.
    pub min_support: usize,
}

impl Default for MarkerParams {
    fn default() -> Self {
        MarkerParams {
            depth_range: [250.0, 3000.0],
            step_px: 0.5,
            min_contrast: 0.4,
            min_quadrant_gamma: 0.15,
            min_support: 12,
        }
    }
}

/// The cross found in one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct MarkerHit {
    /// Camera image position of the cross centre (pixels).
    pub camera_uv: [f64; 2],
    /// Distance of the candidate along the projector axis, mm.
    pub depth: f64,
    /// Contrast score in [0, 1].
    pub contrast: f32,
    /// Camera-image length of half an arm at this candidate, pixels (the radius used
    /// for the phase-plane fit).
    pub radius: f64,
}

#[derive(Clone, Debug)]
struct Candidate {
    centre: [f32; 2],
    depth: f64,
    /// Camera length of half an arm, pixels.
    radius: f64,
    /// 20 arm samples then 8 quadrant samples, camera pixel coordinates.
    samples: Vec<[f32; 2]>,
}

/// Precomputed candidates of the cross along its epipolar line.
#[derive(Clone, Debug)]
pub struct MarkerSearch {
    marker: Marker,
    period: f64,
    candidates: Vec<Candidate>,
    width: usize,
    height: usize,
}

const ARM_SAMPLES: usize = 20;

fn projector_point(pr: &Projector, uv: [f64; 2], q: f64) -> [f64; 3] {
    // Projector-frame point at depth q, mapped back with X_c = R^T (X_p - t).
    let xp = [(uv[0] - pr.cx) / pr.fx * q, (uv[1] - pr.cy) / pr.fy * q, q];
    let d = [xp[0] - pr.translation[0], xp[1] - pr.translation[1], xp[2] - pr.translation[2]];
    let r = &pr.rotation;
    [
        r[0][0] * d[0] + r[1][0] * d[1] + r[2][0] * d[2],
        r[0][1] * d[0] + r[1][1] * d[1] + r[2][1] * d[2],
        r[0][2] * d[0] + r[1][2] * d[1] + r[2][2] * d[2],
    ]
}

impl MarkerSearch {
    /// Lays out the candidates for `marker` of a set with `period`.
    pub fn new(
        camera: &Camera,
        projector: &Projector,
        marker: &Marker,
        period: f64,
        params: &MarkerParams,
    ) -> Option<MarkerSearch> {
        let [q0, q1] = params.depth_range;
        if !(q0 > 0.0 && q1 > q0 && q1.is_finite() && params.step_px > 0.0) {
            return None;
        }
        let c = marker.center;
        let cam_at = |q: f64| camera.project(projector_point(projector, c, q));
        let (a, b) = (cam_at(q0)?, cam_at(q1)?);
        let len = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        let n = ((len / params.step_px).ceil() as usize).clamp(2, 40_000);
        let h = marker.arm / 2.0;
        let mut offsets: Vec<[f64; 2]> = Vec::with_capacity(28);
        for &f in &[0.2, 0.35, 0.5, 0.65, 0.8] {
            for &s in &[-1.0, 1.0] {
                offsets.push([s * f * h, 0.0]);
                offsets.push([0.0, s * f * h]);
            }
        }
        for &f in &[0.3, 0.6] {
            for &(su, sv) in &[(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
                offsets.push([su * f * h, sv * f * h]);
            }
        }
        let (w, hgt) = (camera.width as f64, camera.height as f64);
        let mut candidates = Vec::new();
        for i in 0..n {
            let inv = 1.0 / q0 + (1.0 / q1 - 1.0 / q0) * i as f64 / (n - 1) as f64;
            let q = 1.0 / inv;
            let Some(cc) = cam_at(q) else { continue };
            let mut samples = Vec::with_capacity(offsets.len());
            let mut inside = cc[0] >= 1.0 && cc[1] >= 1.0 && cc[0] <= w - 2.0 && cc[1] <= hgt - 2.0;
            for o in &offsets {
                match camera.project(projector_point(projector, [c[0] + o[0], c[1] + o[1]], q)) {
                    Some(s) if s[0] >= 0.0 && s[1] >= 0.0 && s[0] <= w - 2.0 && s[1] <= hgt - 2.0 => {
                        samples.push([s[0] as f32, s[1] as f32]);
                    }
                    _ => inside = false,
                }
            }
            if !inside {
                continue;
            }
            // Camera extent of a half arm at this candidate.
            let tip = samples[18]; // offset (+0.8 h, 0)
            let r = (((tip[0] - cc[0] as f32).powi(2) + (tip[1] - cc[1] as f32).powi(2)).sqrt() as f64) / 0.8;
            candidates.push(Candidate { centre: [cc[0] as f32, cc[1] as f32], depth: q, radius: r.max(4.0), samples });
        }
        if candidates.is_empty() {
            return None;
        }
        Some(MarkerSearch {
            marker: marker.clone(),
            period,
            candidates,
            width: camera.width as usize,
            height: camera.height as usize,
        })
    }

    /// Number of candidate positions along the epipolar line.
    pub fn len(&self) -> usize {
        self.candidates.len()
    }

    /// True when no candidate lies inside the image.
    pub fn is_empty(&self) -> bool {
        self.candidates.is_empty()
    }

    /// Absolute phase of the cross centre, `2 pi mu / period`.
    pub fn centre_phase(&self) -> f64 {
        TAU * self.marker.center[0] / self.period
    }

    /// Finds the cross in two data-modulation maps (row-major): `arm_gamma` is B / A
    /// where the pixel is lit (offset A above the mask's threshold) and large where it
    /// is not, so shadow and background, which carry no fringe either, can never look
    /// like an arm; `quad_gamma` is B / A on the phase mask's valid pixels and 0
    /// elsewhere, so the quadrants must carry real fringe.
    pub fn find(&self, arm_gamma: &[f32], quad_gamma: &[f32], params: &MarkerParams) -> Option<MarkerHit> {
        let w = self.width;
        if arm_gamma.len() != w * self.height || quad_gamma.len() != arm_gamma.len() {
            return None;
        }
        let at = |gamma: &[f32], x: f32, y: f32| -> (f32, f32) {
            // Bilinear value and the minimum of the four pixels.
            let (i, j) = (x.floor() as usize, y.floor() as usize);
            let (fx, fy) = (x - i as f32, y - j as f32);
            let p = j * w + i;
            let (g00, g10, g01, g11) = (gamma[p], gamma[p + 1], gamma[p + w], gamma[p + w + 1]);
            let bil = g00 * (1.0 - fx) * (1.0 - fy) + g10 * fx * (1.0 - fy) + g01 * (1.0 - fx) * fy + g11 * fx * fy;
            (bil, g00.min(g10).min(g01).min(g11))
        };
        let scores: Vec<f32> = self
            .candidates
            .iter()
            .map(|c| {
                // Per arm (samples alternate: left, down, right, up, ...): the cross
                // needs all four arms dark, a dark line or edge darkens at most two.
                let mut arms = [0f32; 4];
                for (k, s) in c.samples[..ARM_SAMPLES].iter().enumerate() {
                    arms[k % 4] += at(arm_gamma, s[0], s[1]).1;
                }
                let arm = arms.iter().cloned().fold(0f32, f32::max) * 4.0;
                let mut quad = 0f32;
                for s in &c.samples[ARM_SAMPLES..] {
                    quad += at(quad_gamma, s[0], s[1]).0;
                }
                let arm = arm / ARM_SAMPLES as f32;
                let quad = quad / (c.samples.len() - ARM_SAMPLES) as f32;
                let score = 1.0 - arm / quad;
                if quad >= params.min_quadrant_gamma && score.is_finite() {
                    score
                } else {
                    f32::NEG_INFINITY
                }
            })
            .collect();
        let mut best: Option<(f32, usize)> = None;
        for (ci, &score) in scores.iter().enumerate() {
            if score > f32::NEG_INFINITY && best.is_none_or(|(b, _)| score > b) {
                best = Some((score, ci));
            }
        }
        let (score, ci) = best?;
        if score < params.min_contrast {
            return None;
        }
        // The score has a plateau about the width of the arms (the horizontal arm runs
        // along the epipolar line): take the middle of the run of near-best scores.
        let near = score - 0.02;
        let mut lo = ci;
        while lo > 0 && scores[lo - 1] >= near {
            lo -= 1;
        }
        let mut hi = ci;
        while hi + 1 < scores.len() && scores[hi + 1] >= near {
            hi += 1;
        }
        let ci = (lo + hi) / 2;
        let c = &self.candidates[ci];
        Some(MarkerHit {
            camera_uv: [c.centre[0] as f64, c.centre[1] as f64],
            depth: c.depth,
            contrast: score,
            radius: c.radius,
        })
    }

    /// Order offset (multiple of 2 pi to add to the group's relative order) for the
    /// group around the cross centre: `(group label, offset)`, or `None` when too few
    /// group pixels surround the centre.
    pub fn group_order(
        &self,
        hit: &MarkerHit,
        phase: &[f32],
        groups: &Groups,
        params: &MarkerParams,
    ) -> Option<(u32, i32)> {
        let w = groups.width;
        let h = groups.height;
        let [cu, cv] = hit.camera_uv;
        let r = hit.radius;
        let (i0, i1) = ((cu - r).floor().max(0.0) as usize, ((cu + r).ceil() as usize).min(w - 1));
        let (j0, j1) = ((cv - r).floor().max(0.0) as usize, ((cv + r).ceil() as usize).min(h - 1));
        // Majority group (ties: lower label).
        let mut counts: Vec<(u32, usize)> = Vec::new();
        for j in j0..=j1 {
            for i in i0..=i1 {
                let (du, dv) = (i as f64 - cu, j as f64 - cv);
                if du * du + dv * dv > r * r {
                    continue;
                }
                let l = groups.label[j * w + i];
                if l == NO_GROUP {
                    continue;
                }
                match counts.iter_mut().find(|(g, _)| *g == l) {
                    Some(e) => e.1 += 1,
                    None => counts.push((l, 1)),
                }
            }
        }
        counts.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        let &(label, n) = counts.first()?;
        if n < params.min_support.max(3) {
            return None;
        }
        // Least-squares plane a + b du + c dv of the relative unwrapped phase.
        let mut m = [[0f64; 3]; 3];
        let mut rhs = [0f64; 3];
        for j in j0..=j1 {
            for i in i0..=i1 {
                let (du, dv) = (i as f64 - cu, j as f64 - cv);
                let p = j * w + i;
                if du * du + dv * dv > r * r || groups.label[p] != label {
                    continue;
                }
                let y = phase[p] as f64 + TAU * groups.order[p] as f64;
                let x = [1.0, du, dv];
                for a in 0..3 {
                    rhs[a] += x[a] * y;
                    for b in 0..3 {
                        m[a][b] += x[a] * x[b];
                    }
                }
            }
        }
        let a0 = solve3(m, rhs)?[0];
        let k = ((self.centre_phase() - a0) / TAU).round();
        if !k.is_finite() || k.abs() > 1e7 {
            return None;
        }
        Some((label, k as i32))
    }
}

/// Solves a 3x3 system by Cramer's rule; `None` when singular.
fn solve3(m: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&m);
    if d.is_nan() || d.abs() <= 1e-9 {
        return None;
    }
    let mut out = [0.0; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let mut mk = m;
        for r in 0..3 {
            mk[r][k] = b[r];
        }
        *o = det(&mk) / d;
    }
    Some(out)
}

/// Order offset of `label` from the working-distance prior (see the module docs), or
/// `None` when no order triangulates at least half of the sampled pixels.
#[allow(clippy::too_many_arguments)]
pub fn prior_order(
    label: u32,
    phase: &[f32],
    groups: &Groups,
    tri: &Triangulator,
    period: f64,
    projector_width: f64,
    working_distance: f64,
) -> Option<i32> {
    let size = *groups.sizes.get(label as usize)? as usize;
    let stride = size.div_ceil(256).max(1);
    let mut samples: Vec<(usize, f64)> = Vec::with_capacity(256);
    let mut seen = 0usize;
    for (p, &l) in groups.label.iter().enumerate() {
        if l != label {
            continue;
        }
        if seen.is_multiple_of(stride) {
            samples.push((p, phase[p] as f64 + TAU * groups.order[p] as f64));
        }
        seen += 1;
    }
    if samples.is_empty() {
        return None;
    }
    let lo = samples.iter().map(|s| s.1).fold(f64::INFINITY, f64::min);
    let hi = samples.iter().map(|s| s.1).fold(f64::NEG_INFINITY, f64::max);
    let top = TAU * projector_width / period;
    let k0 = ((0.0 - hi) / TAU).floor() as i64;
    let k1 = ((top - lo) / TAU).ceil() as i64;
    if k1 - k0 > 100_000 {
        return None;
    }
    let mut best: Option<(f64, i64)> = None;
    let mut depths = Vec::with_capacity(samples.len());
    for k in k0..=k1 {
        depths.clear();
        for &(p, ph) in &samples {
            let col = (ph + TAU * k as f64) * period / TAU;
            if !(-0.5..=projector_width - 0.5).contains(&col) {
                continue;
            }
            if let Some(x) = tri.point(p, col) {
                depths.push(x[2]);
            }
        }
        if depths.len() * 2 < samples.len() {
            continue;
        }
        depths.sort_by(|a, b| a.total_cmp(b));
        let med = depths[depths.len() / 2];
        let e = (med - working_distance).abs();
        if best.is_none_or(|(b, _)| e < b) {
            best = Some((e, k));
        }
    }
    best.map(|(_, k)| k as i32)
}

#[cfg(test)]
pub(crate) mod tests_support {
    use crate::rig::Rig;

    /// Where the projector's marker-centre ray meets the test surface (by bisection on
    /// the projector depth).
    pub(crate) fn marker_point(rig: &Rig, s: &crate::fringe::kernel::synthetic::Surface) -> [f64; 3] {
        let m = rig.fringes[0].marker.clone().unwrap();
        let f = |q: f64| super::projector_point(&rig.projector, m.center, q);
        // Signed: outside (positive) before the hit, inside after, for the sphere.
        let g = |q: f64| {
            let x = f(q);
            match *s {
                crate::fringe::kernel::synthetic::Surface::Sphere { c, r } => {
                    ((x[0] - c[0]).powi(2) + (x[1] - c[1]).powi(2) + (x[2] - c[2]).powi(2)).sqrt() - r
                }
                crate::fringe::kernel::synthetic::Surface::Plane { n, d } => {
                    n[0] * x[0] + n[1] * x[1] + n[2] * x[2] + d
                }
            }
        };
        let (mut a, mut b) = (300.0, 800.0);
        for _ in 0..100 {
            let m = 0.5 * (a + b);
            if (g(a) > 0.0) == (g(m) > 0.0) {
                a = m;
            } else {
                b = m;
            }
        }
        f(0.5 * (a + b))
    }
}
