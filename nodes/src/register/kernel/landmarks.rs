//! Clicked 2-D landmarks lifted to 3-D targets on a decoded frame.
//!
//! A landmark is clicked in the camera image at a sub-pixel position (u, v). The decoded
//! points of that frame carry their pixel (u, v) and their 3-D position, so the 3-D
//! target is the value at (u, v) of a local affine fit `X(u, v) = a + b (u - u0) +
//! c (v - v0)` to the points within a small pixel radius. The fit is robust to a depth
//! step inside the window (a nose side, a lip edge): points whose depth is far from the
//! window's median depth are dropped before fitting.

use nalgebra::{Matrix3, Vector3};

/// Parameters of [`lift_landmarks`].
#[derive(Clone, Debug, PartialEq)]
pub struct LiftParams {
    /// Window radius in pixels around the click: 3.
    pub radius_px: f64,
    /// Fewest points in the window for a fit: 8.
    pub min_points: usize,
    /// Points whose depth differs from the window's median by more than this are
    /// dropped before the fit (mm): 3.
    pub max_depth_step_mm: f64,
    /// A click outside the decoded area (at a lid margin or a hole's edge) is still
    /// lifted when a decoded point lies within this many pixels of it; the affine fit
    /// then extrapolates that far (pixels): 1.5.
    pub max_extrapolation_px: f64,
}

impl Default for LiftParams {
    fn default() -> Self {
        LiftParams { radius_px: 3.0, min_points: 8, max_depth_step_mm: 3.0, max_extrapolation_px: 1.5 }
    }
}

/// One decoded point: pixel and position.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PixelPoint {
    pub u: f64,
    pub v: f64,
    pub xyz: [f64; 3],
}

/// Why a landmark could not be lifted.
#[derive(Clone, Debug, PartialEq)]
pub enum LiftFailure {
    /// Fewer decoded points than needed near the click (a hole in the scan there).
    TooFewPoints(usize),
    /// The points around the click do not surround it and none is close (it lies
    /// outside the decoded area), so the fit would extrapolate too far.
    NotSurrounded,
    /// The local fit's value leaves the window's own depth range: its points lie
    /// (almost) on a line in the image, so the plane through them is undetermined.
    IllConditioned,
}

impl std::fmt::Display for LiftFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LiftFailure::TooFewPoints(n) => write!(f, "only {n} decoded points near the click"),
            LiftFailure::NotSurrounded => write!(f, "the click lies at the edge of the decoded area"),
            LiftFailure::IllConditioned => {
                write!(f, "the decoded points near the click lie almost on a line, so the local fit is undetermined")
            }
        }
    }
}

/// A uniform grid over pixel positions for window queries.
pub struct PixelIndex<'a> {
    points: &'a [PixelPoint],
    cell: f64,
    cols: usize,
    rows: usize,
    u0: f64,
    v0: f64,
    start: Vec<u32>,
    items: Vec<u32>,
}

impl<'a> PixelIndex<'a> {
    /// Buckets the points into square cells of `cell` pixels.
    pub fn new(points: &'a [PixelPoint], cell: f64) -> Self {
        let cell = cell.max(1.0);
        let (mut u0, mut v0, mut u1, mut v1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
        for p in points {
            u0 = u0.min(p.u);
            v0 = v0.min(p.v);
            u1 = u1.max(p.u);
            v1 = v1.max(p.v);
        }
        if points.is_empty() {
            (u0, v0, u1, v1) = (0.0, 0.0, 0.0, 0.0);
        }
        let cols = ((u1 - u0) / cell) as usize + 1;
        let rows = ((v1 - v0) / cell) as usize + 1;
        let cell_of = |p: &PixelPoint| {
            let c = (((p.u - u0) / cell) as usize).min(cols - 1);
            let r = (((p.v - v0) / cell) as usize).min(rows - 1);
            r * cols + c
        };
        let mut count = vec![0u32; cols * rows + 1];
        for p in points {
            count[cell_of(p) + 1] += 1;
        }
        for i in 1..count.len() {
            count[i] += count[i - 1];
        }
        let mut fill = count.clone();
        let mut items = vec![0u32; points.len()];
        for (i, p) in points.iter().enumerate() {
            let c = cell_of(p);
            items[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        PixelIndex { points, cell, cols, rows, u0, v0, start: count, items }
    }

    /// Indices of the points within `radius` pixels of (u, v), in increasing order.
    pub fn within(&self, u: f64, v: f64, radius: f64) -> Vec<usize> {
        let mut out = Vec::new();
        if self.points.is_empty() {
            return out;
        }
        let c0 = ((u - radius - self.u0) / self.cell).floor().max(0.0) as usize;
        let r0 = ((v - radius - self.v0) / self.cell).floor().max(0.0) as usize;
        let c1 = ((u + radius - self.u0) / self.cell).floor();
        let r1 = ((v + radius - self.v0) / self.cell).floor();
        if c1 < 0.0 || r1 < 0.0 {
            return out;
        }
        let c1 = (c1 as usize).min(self.cols - 1);
        let r1 = (r1 as usize).min(self.rows - 1);
        for r in r0..=r1 {
            for c in c0..=c1 {
                let k = r * self.cols + c;
                for &i in &self.items[self.start[k] as usize..self.start[k + 1] as usize] {
                    let p = &self.points[i as usize];
                    if (p.u - u).powi(2) + (p.v - v).powi(2) <= radius * radius {
                        out.push(i as usize);
                    }
                }
            }
        }
        out.sort_unstable();
        out
    }
}

/// The 3-D position at pixel (u, v) of the surface the points sample, or why not.
pub fn lift_one(index: &PixelIndex<'_>, u: f64, v: f64, params: &LiftParams) -> Result<[f64; 3], LiftFailure> {
    let near = index.within(u, v, params.radius_px);
    if near.len() < params.min_points.max(3) {
        return Err(LiftFailure::TooFewPoints(near.len()));
    }
    let pts = index.points;
    let mut depths: Vec<f64> = near.iter().map(|&i| pts[i].xyz[2]).collect();
    depths.sort_by(f64::total_cmp);
    let med = depths[depths.len() / 2];
    let kept: Vec<usize> =
        near.into_iter().filter(|&i| (pts[i].xyz[2] - med).abs() <= params.max_depth_step_mm).collect();
    if kept.len() < params.min_points.max(3) {
        return Err(LiftFailure::TooFewPoints(kept.len()));
    }
    // The click must lie inside the window's point set: points on both sides in u and v.
    let sides = [
        kept.iter().any(|&i| pts[i].u <= u),
        kept.iter().any(|&i| pts[i].u >= u),
        kept.iter().any(|&i| pts[i].v <= v),
        kept.iter().any(|&i| pts[i].v >= v),
    ];
    let nearest = kept.iter().map(|&i| (pts[i].u - u).hypot(pts[i].v - v)).fold(f64::INFINITY, f64::min);
    if sides.iter().any(|s| !s) && nearest > params.max_extrapolation_px {
        return Err(LiftFailure::NotSurrounded);
    }
    // Least squares of X = a + b du + c dv, per coordinate, from one 3x3 normal matrix.
    let mut m = Matrix3::zeros();
    let mut rhs = [Vector3::zeros(); 3];
    for &i in &kept {
        let p = &pts[i];
        let basis = Vector3::new(1.0, p.u - u, p.v - v);
        m += basis * basis.transpose();
        for (k, r) in rhs.iter_mut().enumerate() {
            *r += basis * p.xyz[k];
        }
    }
    let Some(inv) = m.try_inverse() else {
        return Err(LiftFailure::NotSurrounded);
    };
    let mut out = [0.0; 3];
    for k in 0..3 {
        out[k] = (inv * rhs[k])[0];
    }
    if !out.iter().all(|x| x.is_finite()) {
        return Err(LiftFailure::NotSurrounded);
    }
    // An affine fit over a window of a smooth surface stays near the window's own
    // depth range (within the allowed depth step plus the range itself, which covers
    // the short extrapolation to a click at the edge); a value beyond that is the fit
    // extrapolating along a direction the points do not span.
    let (lo, hi) =
        kept.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &i| (a.min(pts[i].xyz[2]), b.max(pts[i].xyz[2])));
    let margin = params.max_depth_step_mm + (hi - lo);
    if out[2] < lo - margin || out[2] > hi + margin {
        return Err(LiftFailure::IllConditioned);
    }
    Ok(out)
}

/// Lifts every click; the result is in the order of `clicks`.
pub fn lift_landmarks(
    points: &[PixelPoint],
    clicks: &[[f64; 2]],
    params: &LiftParams,
) -> Vec<Result<[f64; 3], LiftFailure>> {
    let index = PixelIndex::new(points, params.radius_px.max(1.0));
    clicks.iter().map(|c| lift_one(&index, c[0], c[1], params)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points of a tilted plane seen by a pinhole: X = ((u - c) z / f, (v - c) z / f, z).
    fn plane_points(hole: Option<(f64, f64, f64)>) -> Vec<PixelPoint> {
        let (f, c) = (1000.0, 256.0);
        let mut out = Vec::new();
        for j in 100..400 {
            for i in 100..400 {
                let (u, v) = (i as f64, j as f64);
                if let Some((hu, hv, r)) = hole {
                    if (u - hu).powi(2) + (v - hv).powi(2) < r * r {
                        continue;
                    }
                }
                // Plane z = 700 + 0.2 x  => z (1 - 0.2 (u - c) / f) = 700.
                let z = 700.0 / (1.0 - 0.2 * (u - c) / f);
                out.push(PixelPoint { u, v, xyz: [(u - c) * z / f, (v - c) * z / f, z] });
            }
        }
        out
    }

    #[test]
    fn lifts_subpixel_clicks_onto_the_plane() {
        let pts = plane_points(None);
        let clicks = [[200.3, 250.7], [301.9, 120.2], [150.5, 350.5]];
        let res = lift_landmarks(&pts, &clicks, &LiftParams::default());
        for (c, r) in clicks.iter().zip(&res) {
            let x = r.as_ref().expect("lifted");
            let z = 700.0 / (1.0 - 0.2 * (c[0] - 256.0) / 1000.0);
            let want = [(c[0] - 256.0) * z / 1000.0, (c[1] - 256.0) * z / 1000.0, z];
            // The map from pixels to the plane is projective, so an affine fit over a
            // 3-pixel window errs by its second-order term, r^2 |x''| / 2 with r = 3 px
            // and |x''| ~ 1e-4 mm/px^2 on this plane: below a micrometre.
            for k in 0..3 {
                assert!((x[k] - want[k]).abs() < 1e-3, "{x:?} vs {want:?}");
            }
        }
    }

    #[test]
    fn holes_and_edges_are_reported() {
        let pts = plane_points(Some((250.0, 250.0, 10.0)));
        let res = lift_landmarks(
            &pts,
            &[[250.0, 250.0], [98.4, 250.0], [600.0, 600.0], [99.0, 250.0]],
            &LiftParams::default(),
        );
        assert_eq!(res[0], Err(LiftFailure::TooFewPoints(0)));
        assert_eq!(res[1], Err(LiftFailure::NotSurrounded));
        assert_eq!(res[2], Err(LiftFailure::TooFewPoints(0)));
        // One pixel outside the decoded area: extrapolated, still on the plane.
        let x = res[3].as_ref().expect("lifted");
        let z = 700.0 / (1.0 - 0.2 * (99.0 - 256.0) / 1000.0);
        assert!((x[2] - z).abs() < 1e-3, "{} vs {z}", x[2]);
    }

    #[test]
    fn points_on_a_line_do_not_give_a_wild_lift() {
        // A sliver of decoded points along an almost straight image line (as at a lid
        // margin or a silhouette) with 0.3 mm of depth noise: the affine fit across
        // the line is undetermined and would put the click hundreds of mm away.
        let (f, c) = (1000.0, 256.0);
        let mut pts = Vec::new();
        for k in 0..25 {
            let u = 197.0 + 0.25 * k as f64;
            let v = 200.0 + 0.002 * (k % 3) as f64;
            let z = 700.0 + if k % 2 == 0 { 0.3 } else { -0.3 };
            pts.push(PixelPoint { u, v, xyz: [(u - c) * z / f, (v - c) * z / f, z] });
        }
        let params = LiftParams { min_points: 6, ..LiftParams::default() };
        let r = lift_landmarks(&pts, &[[200.0, 201.4]], &params)[0].clone();
        assert_eq!(r, Err(LiftFailure::IllConditioned));
        // The same click on a full patch of that surface lifts normally.
        let mut full = Vec::new();
        for j in 195..206 {
            for i in 195..206 {
                let (u, v) = (i as f64, j as f64);
                full.push(PixelPoint { u, v, xyz: [(u - c) * 0.7, (v - c) * 0.7, 700.0] });
            }
        }
        let r = lift_landmarks(&full, &[[200.0, 201.4]], &params)[0].clone().expect("lifted");
        assert!((r[2] - 700.0).abs() < 1e-9 && (r[1] - (201.4 - c) * 0.7).abs() < 1e-9, "{r:?}");
    }

    #[test]
    fn depth_steps_are_rejected_before_the_fit() {
        let mut pts = plane_points(None);
        // A strip of points 20 mm in front (an occluding edge) right of the click.
        for p in pts.iter_mut() {
            if p.u > 201.0 && p.u < 204.0 && (p.v - 200.0).abs() < 4.0 {
                p.xyz[2] -= 20.0;
            }
        }
        let r = lift_landmarks(&pts, &[[200.0, 200.0]], &LiftParams::default())[0].clone().expect("lifted");
        let z = 700.0 / (1.0 - 0.2 * (200.0 - 256.0) / 1000.0);
        assert!((r[2] - z).abs() < 1e-3, "{} vs {z}", r[2]);
    }

    #[test]
    fn empty_input_gives_failures_not_panics() {
        let res = lift_landmarks(&[], &[[1.0, 2.0]], &LiftParams::default());
        assert_eq!(res[0], Err(LiftFailure::TooFewPoints(0)));
    }
}
