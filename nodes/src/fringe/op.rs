//! `fringe.decode`: the Arrow adapter over [`super::kernel::Decoder`].

use faceflow_engine::{Inputs, Op, OpError, Outputs, ParamDecl, ParamTy, Partition, PortDecl, RunCtx};
use rayon::prelude::*;

use super::kernel::{window_starts, DecodeConfig, Decoder, MarkerHit, Unresolved, UnwrapMethod, WindowMode};
use crate::capture::op::{images_of, rig_of, textures_of};
use crate::io;

/// See [`Op::doc`].
pub struct FringeDecode;

impl Op for FringeDecode {
    fn name(&self) -> &'static str {
        "fringe.decode"
    }
    fn doc(&self) -> &'static str {
        "Decodes a capture into 3-D points (paper §2): N-step wrapped phase (any N >= 3) with offset, modulation and a \
         validity mask, the triangulated set's phase compensated for the surface's motion between the steps (each step's \
         own shift from the phase velocity between the neighbouring windows: `max_phase_rate`); unwrapping either temporal (hierarchical over all frequency sets) or spatial (quality-guided, \
         Herráez et al. 2002, union-find merging; pixels where the phase kinks never join two groups: \
         `max_phase_curvature`, with a hysteresis that closes an occluding edge's weaker stretches: `weak_phase_curvature`) with the absolute fringe order from the cross marker (for every group beside its vertical arm), found along its \
         epipolar line (in a frame where it is not, near a neighbouring frame's cross, on its vertical arms alone: \
         `marker_hint_frames`), or from the working-distance prior; groups neither reaches are dropped, never guessed; \
         triangulation of the undistorted camera ray with the projector's plane of constant column. Block windows (P \
         consecutive images per 3-D frame, the paper's 40 Hz) or sliding windows (every image with the P - 1 before it, \
         120 Hz). Colour from the texture image when `textures` is connected. No NaN or infinite coordinate leaves."
    }
    fn version(&self) -> u32 {
        18
    }
    fn params(&self) -> Vec<ParamDecl> {
        let d = DecodeConfig::default();
        vec![
            ParamDecl::new("unwrap", ParamTy::Choice(vec!["spatial", "temporal"]), "spatial", "spatial: one set plus marker or prior (the paper's); temporal: multi-frequency"),
            ParamDecl::new("window", ParamTy::Choice(vec!["block", "sliding"]), "block", "block: P images per 3-D frame; sliding: every image with the P - 1 before it"),
            ParamDecl::new("min_modulation", ParamTy::Float { min: Some(0.0), max: Some(1.0) }, shortest(d.mask.min_modulation), "minimum fringe modulation B (fraction of full scale)"),
            ParamDecl::new("min_gamma", ParamTy::Float { min: Some(0.0), max: None }, shortest(d.mask.min_gamma), "minimum data modulation B / A"),
            ParamDecl::new("max_gamma", ParamTy::Float { min: Some(0.0), max: None }, shortest(d.mask.max_gamma), "maximum data modulation B / A: a pattern that is never negative has B <= A, so a pixel above (plus a noise margin) changed under its steps (the head moved across it); raise it for a projector whose response is not linearised"),
            ParamDecl::new("max_offset_change", ParamTy::Float { min: Some(0.0), max: None }, shortest(d.mask.max_offset_change), "temporal: mask pixels whose offset A in a set differs from the coarsest set's by more than this fraction of their mean (every set shows the same A, so the scene changed under the pixel between sets); >= 2 disables"),
            ParamDecl::new("min_offset", ParamTy::Float { min: Some(0.0), max: Some(1.0) }, shortest(d.mask.min_offset), "minimum offset A (fraction of full scale): background"),
            ParamDecl::new("saturation", ParamTy::Float { min: Some(0.0), max: Some(1.0) }, shortest(d.mask.saturation), "a pixel with any step at or above this fraction of full scale is saturated"),
            ParamDecl::new("max_phase_step", ParamTy::Float { min: Some(0.0), max: None }, shortest(d.spatial.max_phase_step), "spatial: mask pixels whose wrapped phase jumps more than this (rad) to a neighbour (grazing silhouettes); >= pi gives plain Herráez"),
            ParamDecl::new("max_phase_curvature", ParamTy::Float { min: Some(0.0), max: None }, shortest(d.spatial.max_curvature), "spatial: take out of the unwrapping pixels whose wrapped second difference (any of Herráez's four directions) exceeds this (rad): kinks of the phase at occluding edges, where fringes that happen to line up would join a surface behind (neck, ear) one period off; >= 2 pi disables"),
            ParamDecl::new("weak_phase_curvature", ParamTy::Float { min: Some(0.0), max: None }, shortest(d.spatial.weak_curvature), "spatial: hysteresis of the cut (as Canny's edge detector): pixels whose wrapped second difference exceeds this (rad) are cut too when 8-connected through such pixels to one over max_phase_curvature, closing the stretches of an occluding edge where the fringe frequency nearly matches across it (s1's neck below the jaw joined one period off on 18 of 20 frames before v15); weak kinks that touch no strong one stay in, and the pixels it adds do not grow back into the groups (growing through them carried one side's order onto the other surface: 3-5 points over 1 mm at a nostril); 0.15 lets 1-2 points over 1 mm through. Off in v16 (at 0.2 the cross was lost on 4 of acquire.toml's 60 spatial frames: the hysteresis drew a cut line along its vertical arm, and only one side's group got the order), on again since v17, which gives every group beside the arm its order; >= max_phase_curvature disables"),
            ParamDecl::new("min_group_size", ParamTy::Int { min: Some(1), max: None }, d.spatial.min_group_size as i64, "spatial: smaller unwrapped groups are dropped"),
            ParamDecl::new("sort_key_bits", ParamTy::Int { min: Some(1), max: Some(32) }, d.spatial.key_bits as i64, "spatial: edges are merged in order of the top this many bits of their f32 reliability, ties in raster order. 12 (one radix pass, bins 6-12% wide) sorts faster and merges in a better memory order than 24 (two passes, relative resolution 2^-15, indistinguishable from an exact sort): 512 x 512 spatial decode as a stream of frames 122 against 103 frames/s; it may pick other edges among nearly equally reliable ones (acquire.toml, 60 face frames: fewer than one point per frame of 76K-81K differs, errors the same)"),
            ParamDecl::new("unresolved", ParamTy::Choice(vec!["drop", "prior"]), "drop", "spatial: groups the marker does not reach are dropped, or placed by the working-distance prior"),
            ParamDecl::new(
                "marker_hint_frames",
                ParamTy::Int { min: Some(0), max: None },
                3,
                "a 3-D frame whose cross is not found is searched again near the cross of the nearest frame at most this many frames away whose search found it, on the cross's vertical arms alone (the horizontal ones can lie in a shadow below the nose), under the same phase check; column marker_hint in stats; 0 turns this off",
            ),
            ParamDecl::new(
                "max_phase_rate",
                ParamTy::Float { min: Some(0.0), max: None },
                shortest(d.max_phase_rate),
                "motion compensation: the triangulated set's phase is taken at the frame's instant with each step's own shift (phase velocity x the step's time from the instant), the velocity at each pixel being the wrapped phase change between the windows P images before and after (one side at the ends of a sequence). Pixels faster than this (rad per camera image; an edge crossed them) are left uncompensated. 0 turns it off (the plain N-step formula, whose error on a moving surface is a ripple at twice the fringe frequency, RMS about 0.42 rad per rad per image for N = 3)",
            ),
            ParamDecl::new(
                "despeckle_mm",
                ParamTy::Float { min: Some(0.0), max: None },
                2.0,
                "drop a point whose depth differs by more than this from the median depth of the decoded points in its 5 x 5 pixel neighbourhood (isolated wrong-order or wrong-column pixels); 0 keeps every point",
            ),
            ParamDecl::new(
                "plane_mm",
                ParamTy::Float { min: Some(0.0), max: None },
                1.5,
                "also drop a point farther than this from the least-squares plane through its 5 x 5 neighbours that lie within despeckle_mm of their median (at least 6 of them; with fewer, no test): over 5 x 5 pixels (2.5 mm) a face is flat to 0.01 mm, and the median test keeps a point up to despeckle_mm off a tilted patch (low-modulation pixels next to a hole, 1.1-1.2 mm off the truth on the spatial capture). At 1.5 (the default since v13) it takes the last outliers (paper.toml: temporal, 3 x 150 frames, 3 -> 0 points over 1 mm, max 0.87 mm; spatial s2 and s3, 20 frames each, 1 -> 0) for 4-23 points per frame of ~100K at steep edges. It was off in v12 because fit.initial v6 (3 lattice levels) was sensitive to those few points (tests/graphs/fit.toml p99 0.970 -> 1.027 mm); fit.initial v7 (4 levels) gives 0.769 mm without the test and 0.766 with it. 0 turns it off",
            ),
            ParamDecl::new(
                "edge_jump_mm",
                ParamTy::Float { min: Some(0.0), max: None },
                10.0,
                "then drop every point that has a 4-neighbour more than this nearer the camera: the occluded side of an occluding edge (the neck under the chin), where a pixel mixes the two surfaces and the near one's projector shadow and decodes a depth that is neither's (1-4 mm off the truth on the synthetic temporal capture, next to steps of 30-50 mm; the median test keeps them when the median of their 5 x 5 neighbourhood is their own depth). All such points measured were on the occluded side; the near side's edge is good and is kept (fit.initial leans on it). A surface seen by the camera steps this much between pixels only beyond 87 degrees from the view direction (10 mm at 0.5 mm per pixel). 0 keeps them",
            ),
            ParamDecl::new(
                "speckle_px",
                ParamTy::Int { min: Some(0), max: None },
                200,
                "then drop connected patches (4-neighbours whose depths differ by less than despeckle_mm) of fewer than this many points, as OpenCV's filterSpeckles: small islands decoded with a wrong fringe order; 0 keeps them",
            ),
        ]
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new("capture", "capture", "camera images and calibration"),
            PortDecl::optional("textures", "textures", "colour images, sampled for r, g, b"),
        ]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![
            PortDecl::new(
                "points",
                "points",
                "3-D points; extra columns `image` (the points' instant: the middle camera image of the fringe set they are triangulated from, the finest set when temporal) and, with textures, r, g, b",
            ),
            PortDecl::new("stats", "table", "per 3-D frame: valid pixels, groups (marker, prior, dropped), points; the accepted cross marker's camera position, contrast, phase residual (rad) and whether it was found from a neighbouring frame's cross (marker_hint), null when none"),
        ]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let p = ctx.params;
        let cap = inputs.get("capture")?;
        let rig = rig_of(cap, "capture")?;
        let d = DecodeConfig::default();
        let cfg = DecodeConfig {
            unwrap: if p.str("unwrap")? == "temporal" { UnwrapMethod::Temporal } else { UnwrapMethod::Spatial },
            mask: super::kernel::MaskParams {
                min_modulation: p.f64("min_modulation")? as f32,
                min_gamma: p.f64("min_gamma")? as f32,
                max_gamma: p.f64("max_gamma")? as f32,
                max_offset_change: p.f64("max_offset_change")? as f32,
                min_offset: p.f64("min_offset")? as f32,
                saturation: p.f64("saturation")? as f32,
            },
            spatial: super::kernel::SpatialParams {
                max_phase_step: p.f64("max_phase_step")? as f32,
                max_curvature: p.f64("max_phase_curvature")? as f32,
                weak_curvature: p.f64("weak_phase_curvature")? as f32,
                min_group_size: p.usize("min_group_size")?,
                key_bits: p.usize("sort_key_bits")? as u32,
            },
            unresolved: if p.str("unresolved")? == "prior" { Unresolved::Prior } else { Unresolved::Drop },
            max_phase_rate: p.f64("max_phase_rate")? as f32,
            ..d
        };
        let mode = if p.str("window")? == "sliding" { WindowMode::Sliding } else { WindowMode::Block };
        let dec = Decoder::new(&rig, &cfg).map_err(|e| OpError::new(format!("calibration: {e}")))?;
        let per_block = rig.patterns_per_block();
        let textures = match inputs.opt("textures") {
            Some(t) if t.num_rows() > 0 => Some(textures_of(t, "textures")?),
            _ => None,
        };
        let mut cols = Cols::default();
        for (subject, images) in images_of(cap, "capture")? {
            for (i, im) in images.iter().enumerate() {
                if im.width != rig.camera.width || im.height != rig.camera.height {
                    return Err(OpError::new(format!(
                        "subject {subject} image {i} is {}x{} but the calibration's camera is {}x{}",
                        im.width, im.height, rig.camera.width, rig.camera.height
                    )));
                }
            }
            if images.len() % per_block != 0 {
                return Err(OpError::new(format!(
                    "subject {subject}: {} images is not a whole number of pattern blocks of {per_block}",
                    images.len()
                )));
            }
            let starts = window_starts(images.len(), per_block, mode);
            let window =
                |s: usize| -> Vec<&[u16]> { images[s..s + per_block].iter().map(|im| im.data.as_slice()).collect() };
            let failed = |s: usize, e: super::kernel::DecodeError| {
                OpError::new(format!("subject {subject} frame at image {s}: {e}"))
            };
            // Motion compensation: each window's phase once, then each window's phase
            // velocity from the windows P images before and after it (the same pattern
            // rotation), or from itself at either end of the sequence.
            let phases: Vec<super::kernel::WindowPhase> = if cfg.max_phase_rate > 0.0 && starts.len() > 1 {
                starts
                    .par_iter()
                    .map(|&s| dec.window_phase(&window(s), s).map_err(|e| failed(s, e)))
                    .collect::<Result<_, _>>()?
            } else {
                Vec::new()
            };
            let at = |s: usize| starts.binary_search(&s).ok();
            let rate = |f: usize| -> Result<Option<Vec<f32>>, OpError> {
                if phases.is_empty() {
                    return Ok(None);
                }
                let s = starts[f];
                let before = s.checked_sub(per_block).and_then(at).unwrap_or(f);
                let after = at(s + per_block).unwrap_or(f);
                if before == after {
                    return Ok(None);
                }
                dec.phase_rate_between(&phases[before], &phases[after]).map(Some).map_err(|e| failed(s, e))
            };
            let decode = |f: usize, hint: Option<usize>| -> Result<super::kernel::Decoded, OpError> {
                let s = starts[f];
                let r = rate(f)?;
                dec.decode_with(&window(s), s, hint, r.as_deref()).map_err(|e| failed(s, e))
            };
            let mut decoded: Vec<_> =
                (0..starts.len()).into_par_iter().map(|f| decode(f, None)).collect::<Result<_, _>>()?;
            // A frame whose cross was not found is searched again near the cross of the
            // nearest frame (within marker_hint_frames) whose search found it.
            let found: Vec<Option<usize>> =
                decoded.iter().map(|d| d.stats.marker.as_ref().map(|m| m.candidate_index())).collect();
            let hints = marker_hints(&found, p.usize("marker_hint_frames")?);
            let again: Vec<(usize, super::kernel::Decoded)> =
                hints.par_iter().map(|&(f, hint)| decode(f, Some(hint)).map(|d| (f, d))).collect::<Result<_, _>>()?;
            for (f, d) in again {
                if d.stats.marker.is_some() {
                    decoded[f] = d;
                }
            }
            let filters = PointFilters {
                despeckle_mm: p.f64("despeckle_mm")?,
                plane_mm: p.f64("plane_mm")?,
                edge_jump_mm: p.f64("edge_jump_mm")?,
                speckle_px: p.usize("speckle_px")?,
            };
            let (w, h) = (rig.camera.width as usize, rig.camera.height as usize);
            for (f, (d, &s)) in decoded.iter().zip(&starts).enumerate() {
                let pts = &d.points;
                let keep = filter_points(pts, w, h, &filters);
                let instant = dec.instant_image(s);
                let tex = textures.as_ref().and_then(|t| t.get(&subject)).and_then(|t| t.get(s / per_block));
                for (k, _) in keep.iter().enumerate().filter(|(_, kept)| **kept) {
                    cols.subject.push(subject.clone());
                    cols.frame.push(f as u32);
                    cols.u.push(pts.u[k]);
                    cols.v.push(pts.v[k]);
                    cols.x.push(pts.x[k]);
                    cols.y.push(pts.y[k]);
                    cols.z.push(pts.z[k]);
                    cols.q.push(pts.quality[k]);
                    cols.image.push(instant as u32);
                    if let Some(t) = tex {
                        let idx = 3 * (pts.v[k] as usize * t.width as usize + pts.u[k] as usize);
                        cols.rgb.push([t.data[idx], t.data[idx + 1], t.data[idx + 2]]);
                    }
                }
                cols.stats.push((
                    subject.clone(),
                    f as u32,
                    s as u32,
                    d.stats.valid_pixels,
                    d.stats.groups,
                    d.stats.groups_marker,
                    d.stats.groups_prior,
                    d.stats.groups_dropped,
                    pts.u.len(),
                    d.stats.marker.clone(),
                ));
            }
        }
        Ok(cols.into_outputs(textures.is_some()))
    }
}

/// The op's point filters (parameters of the same names).
pub struct PointFilters {
    pub despeckle_mm: f64,
    pub plane_mm: f64,
    pub edge_jump_mm: f64,
    pub speckle_px: usize,
}

/// Points to keep after the op's filters, in order: the 5 x 5 median (and plane) test
/// ([`despeckle_mask`]), the occluded side of occluding edges
/// ([`drop_occluding_edges`]) and small islands ([`speckle_filter`]); the first two
/// read one depth raster built here.
pub fn filter_points(pts: &super::kernel::Points, w: usize, h: usize, f: &PointFilters) -> Vec<bool> {
    let depth = depth_raster(pts, w, h);
    let mut keep = despeckle_mask(pts, &depth, w, f.despeckle_mm, f.plane_mm);
    drop_occluding_edges(pts, &depth, w, f.edge_jump_mm, &mut keep);
    speckle_filter(pts, w, h, f.despeckle_mm, f.speckle_px, &mut keep);
    keep
}

/// The points' depths on the camera raster (NaN where no point).
fn depth_raster(pts: &super::kernel::Points, w: usize, h: usize) -> Vec<f32> {
    let mut depth = vec![f32::NAN; w * h];
    for k in 0..pts.u.len() {
        depth[pts.v[k] as usize * w + pts.u[k] as usize] = pts.z[k];
    }
    depth
}

/// Points to keep: depth within `tol` of the median depth of the decoded points in the
/// 5 x 5 neighbourhood (at least 5 of them) and, when `plane_tol` > 0, within
/// `plane_tol` of the plane through the neighbours in that band ([`plane_residual`]). A pure function of the points, so the
/// result does not depend on the thread count.
/// `depth` is the points' [`depth_raster`], `w` pixels wide.
pub fn despeckle_mask(pts: &super::kernel::Points, depth: &[f32], w: usize, tol: f64, plane_tol: f64) -> Vec<bool> {
    let n = pts.u.len();
    if tol <= 0.0 {
        return vec![true; n];
    }
    let h = depth.len() / w;
    (0..n)
        .into_par_iter()
        .map(|k| {
            let (u, v) = (pts.u[k] as i64, pts.v[k] as i64);
            // Depths relative to the point's own, with their pixel offsets.
            let z0 = pts.z[k] as f64;
            let mut nb = [(0f64, 0f64, 0f64); 25];
            let mut m = 0;
            for dv in -2..=2i64 {
                for du in -2..=2i64 {
                    let (x, y) = (u + du, v + dv);
                    if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                        continue;
                    }
                    let z = depth[y as usize * w + x as usize];
                    if z.is_finite() {
                        nb[m] = (z as f64 - z0, du as f64, dv as f64);
                        m += 1;
                    }
                }
            }
            if m < 5 {
                return false;
            }
            let mut sorted: [f64; 25] = [0.0; 25];
            for (s, n) in sorted.iter_mut().zip(&nb[..m]) {
                *s = n.0;
            }
            let s = &mut sorted[..m];
            s.sort_by(f64::total_cmp);
            let med = s[m / 2];
            if med.abs() > tol {
                return false;
            }
            plane_tol <= 0.0 || plane_residual(&nb[..m], med, tol).is_none_or(|r| r <= plane_tol)
        })
        .collect()
}

/// Distance (mm) of the point from the least-squares plane `z = c0 + c1 du + c2 dv`
/// through the neighbours `(z - z_point, du, dv)` within `band` of the median `med`,
/// the point itself left out; `None` with fewer than 6 of them or when they do not
/// span a plane.
fn plane_residual(nb: &[(f64, f64, f64)], med: f64, band: f64) -> Option<f64> {
    let mut a = nalgebra::Matrix3::<f64>::zeros();
    let mut b = nalgebra::Vector3::<f64>::zeros();
    let mut n = 0;
    for &(z, du, dv) in nb {
        if (du, dv) == (0.0, 0.0) || (z - med).abs() > band {
            continue;
        }
        let r = nalgebra::Vector3::new(1.0, du, dv);
        a += r * r.transpose();
        b += r * z;
        n += 1;
    }
    if n < 6 {
        return None;
    }
    // A well-posed plane has a Gram matrix far from singular (offsets are whole pixels).
    if a.determinant().abs() < 1e-6 {
        return None;
    }
    a.lu().solve(&b).map(|c| c[0].abs())
}

/// Drops every point with a 4-neighbour more than `jump` mm nearer the camera: the
/// occluded side of an occluding edge, where the pixel mixes the two surfaces (and the
/// projector's shadow of the near one). Judged on all decoded points, whatever `keep`
/// says (`depth`: their [`depth_raster`]); 0 drops nothing.
pub fn drop_occluding_edges(pts: &super::kernel::Points, depth: &[f32], w: usize, jump: f64, keep: &mut [bool]) {
    if jump <= 0.0 {
        return;
    }
    let h = depth.len() / w;
    let jump = jump as f32;
    keep.par_iter_mut().enumerate().for_each(|(k, kept)| {
        let (u, v) = (pts.u[k] as usize, pts.v[k] as usize);
        let z = pts.z[k];
        // A neighbour nearer the camera by more than `jump` (NaN compares false).
        let step = |x: usize, y: usize| z - depth[y * w + x] > jump;
        let edge = (u > 0 && step(u - 1, v))
            || (u + 1 < w && step(u + 1, v))
            || (v > 0 && step(u, v - 1))
            || (v + 1 < h && step(u, v + 1));
        if edge {
            *kept = false;
        }
    });
}

/// Drops connected patches of kept points smaller than `min_size` (4-connectivity,
/// neighbours joined when their depths differ by less than `tol`).
pub fn speckle_filter(pts: &super::kernel::Points, w: usize, h: usize, tol: f64, min_size: usize, keep: &mut [bool]) {
    if min_size == 0 || tol <= 0.0 {
        return;
    }
    let n = pts.u.len();
    let mut at = vec![usize::MAX; w * h];
    for k in 0..n {
        if keep[k] {
            at[pts.v[k] as usize * w + pts.u[k] as usize] = k;
        }
    }
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(p: &mut [usize], mut x: usize) -> usize {
        while p[x] != x {
            p[x] = p[p[x]];
            x = p[x];
        }
        x
    }
    for (k, _) in keep.iter().enumerate().filter(|(_, kept)| **kept) {
        let (u, v) = (pts.u[k] as usize, pts.v[k] as usize);
        for (x, y) in [(u + 1, v), (u, v + 1)] {
            if x >= w || y >= h {
                continue;
            }
            let j = at[y * w + x];
            if j != usize::MAX && (pts.z[k] as f64 - pts.z[j] as f64).abs() < tol {
                let (a, b) = (find(&mut parent, k), find(&mut parent, j));
                if a != b {
                    parent[a.max(b)] = a.min(b);
                }
            }
        }
    }
    let mut size = vec![0usize; n];
    for (k, kept) in keep.iter().enumerate() {
        if *kept {
            let r = find(&mut parent, k);
            size[r] += 1;
        }
    }
    for (k, kept) in keep.iter_mut().enumerate() {
        if *kept && size[find(&mut parent, k)] < min_size {
            *kept = false;
        }
    }
}

#[derive(Default)]
struct Cols {
    subject: Vec<String>,
    frame: Vec<u32>,
    u: Vec<u16>,
    v: Vec<u16>,
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    q: Vec<f32>,
    image: Vec<u32>,
    rgb: Vec<[u8; 3]>,
    #[allow(clippy::type_complexity)]
    stats: Vec<StatsRow>,
}

impl Cols {
    fn into_outputs(self, colour: bool) -> Outputs {
        use std::sync::Arc;
        let u16s = |v: Vec<u16>| -> arrow_array::ArrayRef { Arc::new(arrow_array::UInt16Array::from(v)) };
        let u8s = |k: usize| -> arrow_array::ArrayRef {
            Arc::new(arrow_array::UInt8Array::from_iter_values(self.rgb.iter().map(|c| c[k])))
        };
        let mut c = vec![
            ("subject", io::strings(&self.subject)),
            ("frame", io::u32s(self.frame.iter().copied())),
            ("u", u16s(self.u.clone())),
            ("v", u16s(self.v.clone())),
            ("x", io::f32s(self.x.iter().copied())),
            ("y", io::f32s(self.y.iter().copied())),
            ("z", io::f32s(self.z.iter().copied())),
            ("quality", io::f32s(self.q.iter().copied())),
            ("image", io::u32s(self.image.iter().copied())),
        ];
        if colour {
            c.push(("r", u8s(0)));
            c.push(("g", u8s(1)));
            c.push(("b", u8s(2)));
        }
        let s = &self.stats;
        let stats = io::table_nullable(
            vec![
                ("subject", io::strings(s.iter().map(|x| x.0.as_str()))),
                ("frame", io::u32s(s.iter().map(|x| x.1))),
                ("first_image", io::u32s(s.iter().map(|x| x.2))),
                ("valid_pixels", io::u32s(s.iter().map(|x| x.3 as u32))),
                ("groups", io::u32s(s.iter().map(|x| x.4 as u32))),
                ("groups_marker", io::u32s(s.iter().map(|x| x.5 as u32))),
                ("groups_prior", io::u32s(s.iter().map(|x| x.6 as u32))),
                ("groups_dropped", io::u32s(s.iter().map(|x| x.7 as u32))),
                ("points", io::u32s(s.iter().map(|x| x.8 as u32))),
                ("marker_u", marker_col(s, |m| m.camera_uv[0])),
                ("marker_v", marker_col(s, |m| m.camera_uv[1])),
                ("marker_contrast", marker_col(s, |m| m.contrast as f64)),
                ("marker_residual", marker_col(s, |m| m.phase_residual)),
                (
                    "marker_hint",
                    std::sync::Arc::new(arrow_array::BooleanArray::from(
                        s.iter().map(|x| x.9.as_ref().map(|m| m.from_hint)).collect::<Vec<_>>(),
                    )),
                ),
            ],
            &["marker_u", "marker_v", "marker_contrast", "marker_residual", "marker_hint"],
        );
        Outputs::from([("points".into(), io::table(c)), ("stats".into(), stats)])
    }
}

/// One row of the stats table: subject, frame, first image, valid pixels, groups,
/// marker / prior / dropped groups, points, the accepted marker.
type StatsRow = (String, u32, u32, usize, usize, usize, usize, usize, usize, Option<MarkerHit>);

/// The frames of one subject's decoded sequence to search again for the cross, each with
/// its hint, from `found` (per frame, the candidate of the cross its own search found):
/// the candidate of the nearest frame at most `max_gap` frames away that found one (the
/// earlier one on a tie). Only direct finds are hints, so a hint never rests on another.
fn marker_hints(found: &[Option<usize>], max_gap: usize) -> Vec<(usize, usize)> {
    let direct: Vec<(usize, usize)> = found.iter().enumerate().filter_map(|(f, c)| c.map(|c| (f, c))).collect();
    if max_gap == 0 {
        return Vec::new();
    }
    (0..found.len())
        .filter(|&f| found[f].is_none())
        .filter_map(|f| {
            direct
                .iter()
                .map(|&(g, c)| (f.abs_diff(g), c))
                .filter(|&(gap, _)| gap <= max_gap)
                .min_by_key(|&(gap, _)| gap)
                .map(|(_, c)| (f, c))
        })
        .collect()
}

/// One value of the accepted marker per 3-D frame, null where no cross was accepted.
fn marker_col(s: &[StatsRow], value: impl Fn(&MarkerHit) -> f64) -> arrow_array::ArrayRef {
    std::sync::Arc::new(arrow_array::Float64Array::from(
        s.iter().map(|x| x.9.as_ref().map(&value)).collect::<Vec<Option<f64>>>(),
    ))
}

/// An `f32` default as the `f64` with the same shortest decimal form (0.15, not
/// 0.15000000596046448), so that `faceflow ops` shows what was written.
fn shortest(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(x as f64)
}

#[cfg(test)]
mod tests {
    use super::super::kernel::Points;
    use super::*;

    #[test]
    fn a_frame_without_its_cross_takes_the_nearest_direct_find_within_the_gap() {
        let found = [Some(10), None, None, None, Some(20), None, None, None, None, None];
        // Frame 1 is nearer to frame 0, 3 nearer to 4, 2 ties (the earlier frame's); 5-7
        // take frame 4's; 8 and 9 are more than 3 frames from any find.
        assert_eq!(marker_hints(&found, 3), vec![(1, 10), (2, 10), (3, 20), (5, 20), (6, 20), (7, 20)]);
        assert_eq!(marker_hints(&found, 0), vec![]);
        assert_eq!(marker_hints(&[None, None], 5), vec![]);
    }

    /// Appends the point of pixel (u, v) at depth z (x, y: the pixel's coordinates).
    fn push_point(p: &mut Points, u: u16, v: u16, z: f32) {
        p.u.push(u);
        p.v.push(v);
        p.x.push(u as f32);
        p.y.push(v as f32);
        p.z.push(z);
        p.quality.push(0.3);
    }

    /// A tilted plane of points on a 40 x 40 grid with an island of 30 wrong-depth
    /// points and 3 single wrong pixels.
    fn scene() -> (Points, Vec<bool>) {
        let mut p = Points::default();
        let mut wrong = Vec::new();
        for v in 0..40u16 {
            for u in 0..40u16 {
                let mut z = 700.0 + 0.4 * u as f32 + 0.2 * v as f32;
                let island = (5..11).contains(&u) && (20..25).contains(&v);
                let single = (u, v) == (30, 5) || (u, v) == (33, 33) || (u, v) == (2, 38);
                if island {
                    z += 16.0;
                }
                if single {
                    z -= 9.0;
                }
                push_point(&mut p, u, v, z);
                wrong.push(island || single);
            }
        }
        (p, wrong)
    }

    #[test]
    fn the_median_filter_drops_single_wrong_pixels_and_keeps_a_slope() {
        let (p, wrong) = scene();
        let keep = despeckle_mask(&p, &depth_raster(&p, 40, 40), 40, 1.0, 0.0);
        for k in 0..keep.len() {
            let island = wrong[k] && p.z[k] > 710.0 + 0.4 * p.u[k] as f32;
            if wrong[k] && !island {
                assert!(!keep[k], "single wrong pixel {k} kept");
            }
            if !wrong[k] {
                assert!(keep[k], "good pixel {k} dropped");
            }
        }
    }

    #[test]
    fn the_occluded_side_of_an_edge_is_dropped_and_steep_slopes_stay() {
        // A 40 x 40 grid: columns 0..20 a foreground slope that steps 10 mm per pixel
        // (87 degrees from the view direction), columns 20..40 a background 60 mm
        // behind its last column; the first background column holds mixed pixels 3 mm
        // in front of it, which the 2 mm median test keeps (the median of their 5 x 5
        // neighbourhood is their own depth).
        let mut p = Points::default();
        for v in 0..40u16 {
            for u in 0..40u16 {
                let z = match u {
                    0..20 => 600.0 + 10.0 * u as f32,
                    20 => 847.0,
                    _ => 850.0,
                } + 0.1 * v as f32;
                push_point(&mut p, u, v, z);
            }
        }
        let median = despeckle_mask(&p, &depth_raster(&p, 40, 40), 40, 2.0, 0.0);
        assert!((0..p.u.len()).filter(|&k| p.u[k] == 20).all(|k| median[k]), "the median test keeps the mixed pixels");
        let mut keep = median.clone();
        drop_occluding_edges(&p, &depth_raster(&p, 40, 40), 40, 20.0, &mut keep);
        for k in 0..p.u.len() {
            // Column 20 lies 57 mm behind column 19; column 19, the near side, stays.
            assert_eq!(keep[k], median[k] && p.u[k] != 20, "pixel ({}, {})", p.u[k], p.v[k]);
        }
        // 0 turns it off; a jump larger than the step keeps everything.
        for jump in [0.0, 60.0] {
            let mut all = vec![true; p.u.len()];
            drop_occluding_edges(&p, &depth_raster(&p, 40, 40), 40, jump, &mut all);
            assert!(all.iter().all(|k| *k), "jump {jump}");
        }
    }

    #[test]
    fn the_plane_test_drops_a_point_off_a_tilted_patch_that_the_median_keeps() {
        // A sphere of radius 80 mm seen at 0.5 mm per pixel, tilted 1 mm per pixel
        // along u, with one point 1.6 mm in front of it: within the 2 mm median band.
        let mut p = Points::default();
        let bad = (20u16, 20u16);
        for v in 0..40u16 {
            for u in 0..40u16 {
                let (x, y) = (0.5 * (u as f32 - 20.0), 0.5 * (v as f32 - 20.0));
                let mut z = 700.0 - (80.0f32 * 80.0 - x * x - y * y).sqrt() + 1.0 * u as f32;
                if (u, v) == bad {
                    z -= 1.6;
                }
                push_point(&mut p, u, v, z);
            }
        }
        let at = |(u, v): (u16, u16)| (0..p.u.len()).find(|&k| (p.u[k], p.v[k]) == (u, v)).unwrap();
        let median = despeckle_mask(&p, &depth_raster(&p, 40, 40), 40, 2.0, 0.0);
        assert!(median.iter().all(|k| *k), "the median test keeps every point");
        let keep = despeckle_mask(&p, &depth_raster(&p, 40, 40), 40, 2.0, 1.5);
        let bad_k = at(bad);
        for (k, kept) in keep.iter().enumerate() {
            assert_eq!(*kept, k != bad_k, "pixel ({}, {})", p.u[k], p.v[k]);
        }
        // Fewer than 6 neighbours in the band: no plane test.
        assert_eq!(plane_residual(&[(0.0, 0.0, 0.0), (1.0, 1.0, 0.0), (2.0, 0.0, 1.0)], 0.0, 2.0), None);
    }

    #[test]
    fn the_speckle_filter_drops_small_islands_only() {
        let (p, wrong) = scene();
        let mut keep = vec![true; p.u.len()];
        speckle_filter(&p, 40, 40, 1.0, 50, &mut keep);
        for k in 0..keep.len() {
            assert_eq!(keep[k], !wrong[k], "pixel ({}, {})", p.u[k], p.v[k]);
        }
        // Disabled, everything stays.
        let mut all = vec![true; p.u.len()];
        speckle_filter(&p, 40, 40, 1.0, 0, &mut all);
        assert!(all.iter().all(|k| *k));
    }
}
