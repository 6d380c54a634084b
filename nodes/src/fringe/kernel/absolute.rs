//! Absolute fringe order for spatially unwrapped groups: the cross marker of SPEC §4,
//! or the working-distance prior.
//!
//! Marker. Inside the cross the pattern has no fringe (B = 0, A kept), so the data
//! modulation gamma = B / A drops to the noise level there while the offset stays that
//! of the lit surface around it. The cross centre projects onto the epipolar line of
//! the projector pixel (mu, mv): for each candidate distance q along the projector ray
//! through (mu, mv) (sampled uniformly in 1/q so that successive candidates move about
//! half a camera pixel), the cross is laid on a patch at that distance facing the
//! projector and projected into the camera, giving sample positions on its four arms
//! and in the quadrants between them. Real faces bend that template, so it is used
//! loosely (see [`MarkerSearch::scores`]):
//! - the horizontal arms lie on the epipolar line whatever the surface, but a slanted
//!   surface shortens them: only their inner half is sampled;
//! - the vertical arm is the projector column mu, whose image leans sideways where the
//!   surface slopes up or down (nose bridge, upper lip): each of its samples searches a
//!   row window that widens with the distance from the centre;
//! - "lit" is judged against the quadrants' offset: shadow (ambient light only) and
//!   background carry no fringe either and must not pass for an arm (an absolute
//!   threshold let a nose's shadow pass, and the search took a shadow edge for the
//!   cross on a third of the frames of one synthetic subject); an arm sample whose lit
//!   pixels are bright but that touches shadow is unobserved, and one arm may be
//!   unobserved (a nostril's shadow swallows the lower arm);
//! - an arm's darkness is the mean of its darker half of samples: an arm narrower than
//!   a pixel falls between pixel centres in some rows.
//!
//! The score is `1 - darkest-half mean of the brightest arm / quadrant gamma`. Every
//! local maximum reaching `min_contrast` is a candidate, moved along the line to where
//! the vertical arm's dark pixels cross it. Candidates are then checked, best first,
//! against the marker's known phase: the vertical arm runs along projector column mu,
//! so in each of its rows the unwrapped phase of the surrounding group, interpolated
//! across the dark run, must equal `2 pi mu / period` up to a whole number of periods.
//! The median over the rows fixes the group's order; a candidate whose remainder
//! exceeds `max_phase_residual` is not the cross (the true one agreed within 0.27 rad on
//! every frame of the synthetic faces). No candidate passing leaves the groups
//! unresolved (dropped, or placed by the prior when asked).
//!
//! Prior. For a group without marker, every order that keeps its phase inside the
//! projector is tried; the one whose triangulated median depth (over up to 256 pixels of
//! the group, in raster order) is closest to the working distance wins. Adjacent orders
//! differ by about one fringe period of depth (about 16 mm with the default rig), so
//! the prior is only right for surfaces whose median depth is within half of that of the
//! working distance: a planar target, not a face at an unknown distance. It is off by
//! default for the groups the marker does not reach.

use std::f64::consts::TAU;

use super::phase::PhaseMap;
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
    /// Fewest rows of the vertical arm with the group on both sides, from which the
    /// marker's group phase is read. Default 3.
    pub min_support: usize,
    /// An arm pixel counts as lit when its offset A is at least this fraction of the
    /// mean offset in the quadrants around it. Default 0.5: the cross keeps the offset,
    /// shadow keeps about a fifteenth of it (ambient light only).
    pub lit_ratio: f32,
    /// Candidates tried, best score first. Default 8.
    pub max_candidates: usize,
    /// Largest accepted difference (radians) between the marker's known phase and the
    /// fringe phase its group has along the vertical arm, modulo 2 pi. Default 0.6
    /// (about 1.4 camera pixels across the fringes with the default rig): the true
    /// cross agreed within 0.27 on every frame of the synthetic faces, a false one
    /// lands anywhere in (-pi, pi].
    pub max_phase_residual: f64,
    /// How far (camera pixels along the epipolar line) [`MarkerSearch::find_near`] looks
    /// from another frame's cross. Default 6: the cross of the synthetic sequences moves
    /// under a pixel per frame, and a hint may come from a few frames away.
    pub hint_radius_px: f64,
}

impl Default for MarkerParams {
    fn default() -> Self {
        MarkerParams {
            depth_range: [250.0, 3000.0],
            step_px: 0.5,
            min_contrast: 0.4,
            min_quadrant_gamma: 0.15,
            min_support: 3,
            lit_ratio: 0.5,
            max_candidates: 8,
            max_phase_residual: 0.6,
            hint_radius_px: 6.0,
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
    /// Contrast score, at most 1 (1 - arm / quadrant data modulation).
    pub contrast: f32,
    /// Camera-image length of half an arm at this candidate, pixels (for a surface
    /// facing the projector).
    pub radius: f64,
    /// Marker phase minus its group's phase along the vertical arm, after removing the
    /// order, radians (NaN until [`MarkerSearch::group_order`] ran).
    pub phase_residual: f64,
    /// Found by [`MarkerSearch::find_near`] from another frame's cross, on its vertical
    /// arms alone, rather than by the search along the whole epipolar line.
    pub from_hint: bool,
    /// The candidate, and the darkness and lit thresholds its quadrants gave.
    candidate: usize,
    dark: f32,
    lit: f32,
}

#[derive(Clone, Debug)]
struct Candidate {
    centre: [f32; 2],
    depth: f64,
    /// Camera length of half an arm, pixels.
    radius: f64,
    /// Arm samples (camera pixel position, half width of the search window across
    /// the arm, pixels), per arm: left, right (along the epipolar line), up, down.
    arms: [Vec<([f32; 2], f32)>; 4],
    /// Quadrant samples between the arms, camera pixel coordinates.
    quads: Vec<[f32; 2]>,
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

/// Sample positions along the horizontal arms (fractions of the half arm): the inner
/// part only, as a surface slanted about the vertical shortens the arm's image.
const ALONG: [f64; 4] = [0.15, 0.25, 0.35, 0.45];
/// Along the vertical arms: clear of the horizontal arm (about 2 camera pixels thick).
const ACROSS: [f64; 4] = [0.35, 0.45, 0.55, 0.7];
/// How far (camera pixels per pixel of height) the vertical arm's image may lean from
/// the upright of a surface facing the projector: a surface slanted about the
/// horizontal (nose bridge, upper lip) bends it sideways.
const LEAN: f64 = 0.6;

/// What [`MarkerSearch::judge`] finds for one candidate.
struct Judged {
    score: f32,
    /// Camera column where the vertical arm crosses the epipolar line.
    crossing: Option<f64>,
    /// Darkness threshold (half the quadrants' data modulation) and lit threshold.
    dark: f32,
    lit: f32,
}

/// Pixel columns `[x0, x1]` of a vertical-arm sample's row window.
fn row_window(s: &[f32; 2], win: f32) -> (usize, usize) {
    ((s[0] - win).round() as usize, (s[0] + win).round() as usize)
}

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

impl MarkerHit {
    /// Index of the candidate position along the epipolar line (a hint for
    /// [`MarkerSearch::find_near`] in a neighbouring frame).
    pub fn candidate_index(&self) -> usize {
        self.candidate
    }
}

/// Which arms [`MarkerSearch::judge`] scores.
#[derive(Clone, Copy, PartialEq)]
enum Arms {
    /// All four; one may be unobserved.
    All,
    /// The vertical two; one may be unobserved (the horizontal ones may lie in shadow).
    Vertical,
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
        let (w, hgt) = (camera.width as f64, camera.height as f64);
        let inside = |s: [f64; 2], m: f64| s[0] >= m && s[1] >= m && s[0] <= w - 2.0 - m && s[1] <= hgt - 2.0 - m;
        let mut candidates = Vec::new();
        'cand: for i in 0..n {
            let inv = 1.0 / q0 + (1.0 / q1 - 1.0 / q0) * i as f64 / (n - 1) as f64;
            let q = 1.0 / inv;
            let Some(cc) = cam_at(q) else { continue };
            if !inside(cc, 1.0) {
                continue;
            }
            let at = |o: [f64; 2]| camera.project(projector_point(projector, [c[0] + o[0], c[1] + o[1]], q));
            // Camera extent of a half arm at this candidate.
            let Some(tip) = at([h, 0.0]) else { continue };
            let r = ((tip[0] - cc[0]).powi(2) + (tip[1] - cc[1]).powi(2)).sqrt();
            let mut arms: [Vec<([f32; 2], f32)>; 4] = Default::default();
            for (a, (du, dv)) in [(-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0)].into_iter().enumerate() {
                let fr: &[f64] = if dv == 0.0 { &ALONG } else { &ACROSS };
                for &f in fr {
                    let Some(s) = at([du * f * h, dv * f * h]) else { continue 'cand };
                    let win = if dv == 0.0 { 0.0 } else { 1.0 + LEAN * f * r };
                    if !inside(s, win + 1.0) {
                        continue 'cand;
                    }
                    arms[a].push(([s[0] as f32, s[1] as f32], win as f32));
                }
            }
            let mut quads = Vec::with_capacity(8);
            for &f in &[0.45, 0.7] {
                for &(su, sv) in &[(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
                    let Some(s) = at([su * f * h, sv * f * h]) else { continue 'cand };
                    if !inside(s, 0.0) {
                        continue 'cand;
                    }
                    quads.push([s[0] as f32, s[1] as f32]);
                }
            }
            candidates.push(Candidate {
                centre: [cc[0] as f32, cc[1] as f32],
                depth: q,
                radius: r.max(4.0),
                arms,
                quads,
            });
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

    /// Camera position and projector depth of candidate `i`.
    pub fn candidate(&self, i: usize) -> ([f64; 2], f64) {
        let c = &self.candidates[i];
        ([c.centre[0] as f64, c.centre[1] as f64], c.depth)
    }

    /// Absolute phase of the cross centre, `2 pi mu / period`.
    pub fn centre_phase(&self) -> f64 {
        TAU * self.marker.center[0] / self.period
    }

    /// Contrast score of every candidate (`NEG_INFINITY` where it cannot be judged),
    /// from the phase map's modulation B, offset A and mask.
    ///
    /// Quadrant samples count where the four pixels around them are valid; at least 3
    /// of the 8 must. Their mean offset `A_q` sets what "lit" means for the arms: inside
    /// the cross the pattern keeps its offset, so an arm pixel is lit like its
    /// surroundings, while shadow (ambient light only, about a fifteenth of it) and
    /// background are not; such pixels carry no fringe either and must not pass for an
    /// arm. A sample takes the lowest data modulation B / A of its lit pixels (offset at
    /// least `lit_ratio x A_q`): the four around it on a horizontal arm, a row window
    /// on a vertical one. It is unobserved when it has no lit pixel, or when its lit
    /// pixels are not dark but some pixel is unlit. An arm needs two observed samples
    /// of four and scores the mean of its darker half; one arm may be unobserved. The
    /// score is `1 - (darkest arm-half mean of the brightest arm) / (quadrant B / A)`.
    pub fn scores(&self, map: &PhaseMap, params: &MarkerParams) -> Vec<f32> {
        if !self.fits(map) {
            return vec![f32::NEG_INFINITY; self.candidates.len()];
        }
        self.candidates.iter().map(|c| self.judge(c, map, params, Arms::All, false).score).collect()
    }

    /// True when `map` has this search's camera size.
    fn fits(&self, map: &PhaseMap) -> bool {
        let n = self.width * self.height;
        map.width == self.width
            && map.height == self.height
            && [map.phase.len(), map.offset.len(), map.modulation.len(), map.mask.len()].iter().all(|&l| l == n)
    }

    /// The dark lit pixels (offset at least `lit`, data modulation below `dark`) of
    /// row-window `[x0, x1]` at row start `row`: their darkness-weighted mean column
    /// and the first and last of them, `None` when there is none.
    fn dark_run(
        map: &PhaseMap,
        row: usize,
        (x0, x1): (usize, usize),
        dark: f32,
        lit: f32,
    ) -> Option<(f64, usize, usize)> {
        let (mut wsum, mut xsum, mut xl, mut xr) = (0f64, 0f64, usize::MAX, 0usize);
        for x in x0..=x1 {
            let p = row + x;
            let g = map.gamma(p);
            if map.offset[p] >= lit && g < dark {
                let d = (dark - g) as f64;
                wsum += d;
                xsum += d * x as f64;
                xl = xl.min(x);
                xr = xr.max(x);
            }
        }
        (wsum > 0.0).then(|| (xsum / wsum, xl, xr))
    }

    /// Score of one candidate (see [`MarkerSearch::scores`]), its darkness and lit
    /// thresholds and, with `locate`, the camera column where its vertical arm crosses
    /// the epipolar line.
    fn judge(&self, c: &Candidate, map: &PhaseMap, params: &MarkerParams, arms: Arms, locate: bool) -> Judged {
        let w = self.width;
        let (offset, valid) = (&map.offset, &map.mask);
        let gamma = |p: usize| map.gamma(p);
        let none = Judged { score: f32::NEG_INFINITY, crossing: None, dark: 0.0, lit: 0.0 };
        let corners = |s: &[f32; 2]| {
            let p = s[1].floor() as usize * w + s[0].floor() as usize;
            [p, p + 1, p + w, p + w + 1]
        };
        let (mut quad_g, mut quad_a, mut nq) = (0f32, 0f32, 0usize);
        for s in &c.quads {
            let q = corners(s);
            if q.iter().all(|&p| valid[p]) {
                let (fx, fy) = (s[0] - s[0].floor(), s[1] - s[1].floor());
                let wts = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy];
                for (&p, &wt) in q.iter().zip(&wts) {
                    quad_g += wt * gamma(p);
                    quad_a += wt * offset[p];
                }
                nq += 1;
            }
        }
        if nq * 8 < c.quads.len() * 3 {
            return none;
        }
        let (quad_g, quad_a) = (quad_g / nq as f32, quad_a / nq as f32);
        if quad_g.is_nan() || quad_g < params.min_quadrant_gamma {
            return none;
        }
        let (dark, lit) = (0.5 * quad_g, params.lit_ratio * quad_a);
        // Darkest lit pixel of a sample: among the four around it on the
        // horizontal arms, along a row window across the vertical ones. A sample
        // is unobserved (infinite) when it has no lit pixel, or when its lit
        // pixels are not dark but some pixel is unlit: the arm may lie in that
        // shadow.
        let judge = |pix: &mut dyn Iterator<Item = usize>| -> f32 {
            let (mut low, mut unlit) = (f32::INFINITY, false);
            for p in pix {
                if offset[p] >= lit {
                    low = low.min(gamma(p));
                } else {
                    unlit = true;
                }
            }
            if unlit && low > dark {
                f32::INFINITY
            } else {
                low
            }
        };
        let sample = |s: &[f32; 2], win: f32| -> f32 {
            if win == 0.0 {
                return judge(&mut corners(s).into_iter());
            }
            let row = s[1].round() as usize * w;
            let (x0, x1) = row_window(s, win);
            judge(&mut (x0..=x1).map(|x| row + x))
        };
        // Every judged arm (all four, or the vertical two for a search from a
        // hint) must be dark where it is lit; one of them may be unobserved (in
        // shadow), none may be bright. A dark line or edge darkens at most two
        // of the four arms, which is why the vertical two alone are judged only
        // near another frame's cross.
        let mut worst = 0f32;
        let mut unobserved = 0;
        let judged = match arms {
            Arms::All => &c.arms[..],
            Arms::Vertical => &c.arms[2..],
        };
        for arm in judged {
            let mut vals = [f32::INFINITY; 4];
            let mut seen = 0;
            for (s, win) in arm {
                let g = sample(s, *win);
                if g.is_finite() && seen < vals.len() {
                    vals[seen] = g;
                    seen += 1;
                }
            }
            if seen < 2 {
                unobserved += 1;
                continue;
            }
            // The darker half (at least two): an arm narrower than a pixel on a surface
            // slanted away from the projector falls between pixel centres in some rows.
            let vals = &mut vals[..seen];
            vals.sort_by(|a, b| a.total_cmp(b));
            let keep = seen.div_ceil(2).max(2);
            worst = worst.max(vals[..keep].iter().sum::<f32>() / keep as f32);
        }
        let score = 1.0 - worst / quad_g;
        if unobserved > 1 || !score.is_finite() {
            return none;
        }
        let mut out = Judged { score, crossing: None, dark, lit };
        if !locate {
            return out;
        }
        // Where the vertical arm crosses the epipolar line: the centroid of the dark
        // lit pixels in each vertical sample's window, then a least-squares line
        // x = a + b (y - y_centre).
        let (mut sw, mut sy, mut sx, mut syy, mut sxy) = (0f64, 0f64, 0f64, 0f64, 0f64);
        for (smp, win) in c.arms[2..].iter().flatten() {
            let row = smp[1].round() as usize;
            if let Some((x, _, _)) = Self::dark_run(map, row * w, row_window(smp, *win), dark, lit) {
                let y = row as f64 - c.centre[1] as f64;
                sw += 1.0;
                sy += y;
                sx += x;
                syy += y * y;
                sxy += x * y;
            }
        }
        if sw >= 2.0 {
            let det = sw * syy - sy * sy;
            out.crossing = Some(if det.abs() > 1e-9 { (syy * sx - sy * sxy) / det } else { sx / sw });
        }
        out
    }

    /// Candidate crosses, best first: the middle of every run of scores within 0.02 of
    /// a local maximum that reaches `min_contrast` (the score has a plateau about the
    /// width of the arms, as the horizontal arm runs along the epipolar line), at most
    /// `max_candidates` of them. The caller keeps the first whose phase agrees with the
    /// marker's (see [`MarkerSearch::group_order`]).
    pub fn find(&self, map: &PhaseMap, params: &MarkerParams) -> Vec<MarkerHit> {
        let scores = self.scores(map, params);
        let mut peaks: Vec<(f32, usize)> = Vec::new();
        let mut i = 0;
        while i < scores.len() {
            let s = scores[i];
            let is_peak = s >= params.min_contrast
                && (i == 0 || scores[i - 1] <= s)
                && (i + 1 == scores.len() || scores[i + 1] <= s);
            if !is_peak {
                i += 1;
                continue;
            }
            let near = s - 0.02;
            let mut lo = i;
            while lo > 0 && scores[lo - 1] >= near {
                lo -= 1;
            }
            let mut hi = i;
            while hi + 1 < scores.len() && scores[hi + 1] >= near {
                hi += 1;
            }
            peaks.push((s, (lo + hi) / 2));
            i = hi + 1;
        }
        peaks.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        peaks.dedup_by_key(|p| p.1);
        peaks
            .into_iter()
            .take(params.max_candidates)
            .map(|(score, ci)| {
                // Move to where the vertical arm crosses the line: the score's plateau
                // is as wide as the arms' search windows, the crossing is sharp.
                let Judged { crossing, dark, lit, .. } = self.judge(&self.candidates[ci], map, params, Arms::All, true);
                self.hit(self.to_crossing(ci, crossing), score, dark, lit, false)
            })
            .collect()
    }

    /// The candidate within 64 of `ci` nearest to where the vertical arm crosses the
    /// epipolar line (`ci` itself when that is unknown).
    fn to_crossing(&self, ci: usize, crossing: Option<f64>) -> usize {
        let Some(u) = crossing else { return ci };
        let (lo, hi) = (ci.saturating_sub(64), (ci + 64).min(self.candidates.len() - 1));
        (lo..=hi)
            .min_by(|&a, &b| {
                let da = (self.candidates[a].centre[0] as f64 - u).abs();
                let db = (self.candidates[b].centre[0] as f64 - u).abs();
                da.total_cmp(&db).then(a.cmp(&b))
            })
            .unwrap_or(ci)
    }

    fn hit(&self, ci: usize, contrast: f32, dark: f32, lit: f32, from_hint: bool) -> MarkerHit {
        let c = &self.candidates[ci];
        MarkerHit {
            camera_uv: [c.centre[0] as f64, c.centre[1] as f64],
            depth: c.depth,
            contrast,
            radius: c.radius,
            phase_residual: f64::NAN,
            from_hint,
            candidate: ci,
            dark,
            lit,
        }
    }

    /// Candidate crosses near candidate `hint` (another frame's accepted cross, see
    /// [`MarkerHit::candidate_index`]), within `hint_radius_px` along the epipolar line,
    /// nearest first, judged on the vertical arms alone: for a frame where [`find`]
    /// gets nothing because the horizontal arms lie in shadow (a nostril's, below the
    /// nose). Each reaches `min_contrast` on those arms, and is moved to where its
    /// vertical arm crosses the line. The vertical arm alone fixes the order (see
    /// [`group_order`]); with the whole line to choose from it would be too easily
    /// matched by any dark lit streak, so the hint is what makes it safe, together with
    /// the phase check the caller still applies.
    ///
    /// [`find`]: MarkerSearch::find
    /// [`group_order`]: MarkerSearch::group_order
    pub fn find_near(&self, map: &PhaseMap, params: &MarkerParams, hint: usize) -> Vec<MarkerHit> {
        if !self.fits(map) || hint >= self.candidates.len() {
            return Vec::new();
        }
        let at = self.candidates[hint].centre;
        let near = |ci: usize| {
            let c = self.candidates[ci].centre;
            (((c[0] - at[0]).powi(2) + (c[1] - at[1]).powi(2)) as f64).sqrt()
        };
        let mut order: Vec<usize> =
            (0..self.candidates.len()).filter(|&ci| near(ci) <= params.hint_radius_px).collect();
        order.sort_by(|&a, &b| near(a).total_cmp(&near(b)).then(a.cmp(&b)));
        let mut hits: Vec<MarkerHit> = Vec::new();
        for ci in order {
            let j = self.judge(&self.candidates[ci], map, params, Arms::Vertical, true);
            if j.score < params.min_contrast {
                continue;
            }
            let at = self.to_crossing(ci, j.crossing);
            if hits.iter().any(|h| h.candidate == at) {
                continue;
            }
            hits.push(self.hit(at, j.score, j.dark, j.lit, true));
            if hits.len() >= params.max_candidates {
                break;
            }
        }
        hits
    }

    /// Order offset (multiple of 2 pi to add to the group's relative order) for the
    /// group around the cross: `(group label, offset, residual)`.
    ///
    /// The vertical arm is the projector column `mu` itself, so the fringe phase along
    /// its middle is the marker's phase. In every row of the arm's samples (clear of the
    /// horizontal arm) the arm's camera position is the darkness-weighted centroid of its
    /// dark lit pixels, and the group's unwrapped phase there is interpolated linearly
    /// between the nearest group pixels left and right of the dark run (at most 3 pixels
    /// beyond it), or extrapolated from the two nearest pixels of one side when the
    /// other has no group pixel within reach (a cut line of the unwrapper, or a
    /// dropped island, right beside the arm); when the two sides lie in different
    /// groups (a cut line along the arm), each side is extrapolated for its own group. The median over the rows of the group most of them touch gives the
    /// order; the residual is the marker phase minus that median after removing the
    /// order (radians, in [-pi, pi]). `None` when fewer than `min_support` rows give a
    /// value. [`group_orders`](Self::group_orders) gives every group the arm touches.
    pub fn group_order(
        &self,
        hit: &MarkerHit,
        map: &PhaseMap,
        groups: &Groups,
        params: &MarkerParams,
    ) -> Option<(u32, i32, f64)> {
        self.group_orders(hit, map, groups, params).into_iter().next()
    }

    /// Like [`group_order`](Self::group_order), for every group that at least
    /// `min_support` rows of the arm touch: the arm is one projector column, so its
    /// phase is known beside it on whichever surface it falls (a cut line along the arm
    /// can leave a surface in two groups, one on each side). The group most rows touch
    /// comes first (ties: lower label), then the others by row count; a decode places
    /// them as [`placed_groups`] says.
    pub fn group_orders(
        &self,
        hit: &MarkerHit,
        map: &PhaseMap,
        groups: &Groups,
        params: &MarkerParams,
    ) -> Vec<(u32, i32, f64)> {
        let w = groups.width;
        let Some(c) = self.candidates.get(hit.candidate) else {
            return Vec::new();
        };
        if !self.fits(map) || groups.label.len() != map.phase.len() {
            return Vec::new();
        }
        let unwrapped = |p: usize| map.phase[p] as f64 + TAU * groups.order[p] as f64;
        let mut rows: Vec<(u32, f64)> = Vec::new();
        for (smp, win) in c.arms[2..].iter().flatten() {
            let row = smp[1].round() as usize * w;
            let Some((xa, xl, xr)) = Self::dark_run(map, row, row_window(smp, *win), hit.dark, hit.lit) else {
                continue;
            };
            let left = (1..=3).map(|d| xl.checked_sub(d)).find_map(|x| {
                let x = x?;
                (groups.label[row + x] != NO_GROUP).then_some(x)
            });
            let right = (1..=3).map(|d| xr + d).filter(|&x| x < w).find(|&x| groups.label[row + x] != NO_GROUP);
            // One side only (the other lies in a cut line or a dropped island within
            // reach), or the two sides in different groups (a cut line along the arm):
            // extrapolate each side from its two nearest pixels, if both are grouped.
            let pairs: [Option<(usize, usize)>; 2] = match (left, right) {
                (Some(il), Some(ir)) if groups.label[row + il] == groups.label[row + ir] => [Some((il, ir)), None],
                (l, r) => [l.filter(|&x| x > 0).map(|x| (x - 1, x)), r.filter(|&x| x + 1 < w).map(|x| (x, x + 1))],
            };
            for (il, ir) in pairs.into_iter().flatten() {
                let (pl, pr) = (row + il, row + ir);
                if groups.label[pl] != groups.label[pr] || groups.label[pl] == NO_GROUP {
                    continue;
                }
                let (fl, fr) = (unwrapped(pl), unwrapped(pr));
                rows.push((groups.label[pl], fl + (fr - fl) * (xa - il as f64) / (ir - il) as f64));
            }
        }
        // Per group, the median of its rows' values.
        rows.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
        let mut out: Vec<(usize, u32, i32, f64)> = Vec::new();
        for chunk in rows.chunk_by(|a, b| a.0 == b.0) {
            let n = chunk.len();
            if n < params.min_support.max(1) {
                continue;
            }
            let med = if n % 2 == 1 { chunk[n / 2].1 } else { 0.5 * (chunk[n / 2 - 1].1 + chunk[n / 2].1) };
            let k = ((self.centre_phase() - med) / TAU).round();
            if !k.is_finite() || k.abs() > 1e7 {
                continue;
            }
            out.push((n, chunk[0].0, k as i32, self.centre_phase() - med - TAU * k));
        }
        // Most rows first; the sort is stable, so ties keep the lower label first.
        out.sort_by_key(|&(n, ..)| std::cmp::Reverse(n));
        out.into_iter().map(|(_, label, k, residual)| (label, k, residual)).collect()
    }
}

/// The groups a cross places, from [`MarkerSearch::group_orders`]'s list: `(label,
/// order)`. The first (the group most of the arm's rows touch) when its residual is
/// within `max_residual`, and each other whose residual is too and differs from the
/// first's by at most half of it: every group beside the arm sees the same arm, so
/// their residuals agree (within 0.09 rad on acquire.toml's frames where two groups
/// are placed), while a group whose phase beside the arm belongs to another surface
/// (an occluding edge along the arm) has an unrelated one. Empty when the first fails.
pub fn placed_groups(orders: &[(u32, i32, f64)], max_residual: f64) -> Vec<(u32, i32)> {
    let Some(&(_, _, first)) = orders.first() else {
        return Vec::new();
    };
    // NaN residuals fail too.
    if first.is_nan() || first.abs() > max_residual {
        return Vec::new();
    }
    orders
        .iter()
        .filter(|o| o.2.abs() <= max_residual && (o.2 - first).abs() <= 0.5 * max_residual)
        .map(|o| (o.0, o.1))
        .collect()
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
