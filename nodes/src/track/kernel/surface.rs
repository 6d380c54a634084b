//! The fine stage's last step on a frame: every vertex onto the scan along the
//! scan's local normal.
//!
//! The FFD fit bends the mesh smoothly, with cells of 20 mm in the tracker, so
//! it follows the scan's shape only to within a tenth of a millimetre or so
//! where the subject's face differs from the generic model in small detail. The
//! scan itself is much closer to the face than that: each point's local plane
//! (the principal plane of its 12 nearest decoded points, see
//! [`ScanDistance`]) averages the decoding noise of a dozen pixels. So, once the
//! FFD fit and the texture term have placed the mesh, each vertex is moved
//! along the normal of its nearest point's plane onto that plane. The motion is
//! along the normal only: where on the skin a vertex lies (its correspondence)
//! is what the FFD fit and the texture term decided.
//!
//! A vertex moves only where the scan measured it: its nearest point is not on
//! the rim of the scan or of a hole, its foot point is on the data
//! ([`ScanMatch::usable`]), and both the plane distance and the distance to
//! that nearest point are at most `max_mm`. A vertex over a hole, or farther
//! from the scan than the tracker's own error, keeps its place.
//!
//! The limit can be widened per vertex by how far the base mesh was off the
//! first frame's scan ([`first_frame_widening`]): detail of the subject's face
//! the FFD cannot bend to (a crease a few millimetres wide) is there in every
//! frame, a wrong match at an expression's apex is not. A vertex widened beyond
//! `max_mm` also takes a rim point's plane, with the foot point on the data,
//! since the rim flags at a hole's edge change from frame to frame. Or, since
//! the crease does not change with the expression, such a vertex's first-frame
//! correction is carried into every frame ([`first_frame_corrections`],
//! [`carry_corrections`]) and the frame's own step moves it within `max_mm`
//! alone ([`remaining_widening`]): a frame whose data under the vertex is
//! flagged or missing then does not send it back.

use crate::register::kernel::distance::{ScanDistance, ScanMatch};

/// What [`project_onto_scan`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceReport {
    /// Vertices moved onto the scan.
    pub moved: usize,
    /// Mean distance they moved (mm); 0 when none moved.
    pub mean_move: f64,
}

/// The foot of `x` on the plane of its match `m` (the query of `x`), when the scan
/// measured it there: the match is usable (no rim, not across a hole), its distance
/// is finite and at most `max_signed`, and the nearest point is within `max_euclidean`.
pub fn foot_on_scan(x: [f64; 3], m: &ScanMatch, max_signed: f64, max_euclidean: f64) -> Option<[f64; 3]> {
    foot(x, m, max_signed, max_euclidean, false)
}

/// [`foot_on_scan`]; with `rim`, a rim point's plane counts too when the foot
/// point is on the data.
fn foot(x: [f64; 3], m: &ScanMatch, max_signed: f64, max_euclidean: f64, rim: bool) -> Option<[f64; 3]> {
    let d = m.signed;
    let measured = m.usable() || (rim && !m.off_surface);
    (measured && d.is_finite() && d.abs() <= max_signed && m.euclidean <= max_euclidean)
        .then(|| [x[0] - d * m.normal.x, x[1] - d * m.normal.y, x[2] - d * m.normal.z])
}

/// The per-vertex widening of [`project_onto_scan`]'s limit from the first
/// frame's matches of the base mesh: each vertex's distance to its nearest
/// point's plane, up to `cap`, where the foot point is on the data (a rim
/// point's plane counts, as the step takes it for a widened vertex) and both
/// distances are at most `max_distance`; 0 elsewhere.
pub fn first_frame_widening(matches: &[ScanMatch], max_distance: f64, cap: f64) -> Vec<f64> {
    matches
        .iter()
        .map(|m| {
            let d = m.signed.abs();
            if !m.off_surface && d <= max_distance && m.euclidean <= max_distance {
                d.min(cap)
            } else {
                0.0
            }
        })
        .collect()
}

/// The first frame's correction of each vertex that [`first_frame_widening`]
/// widened beyond `max_mm`: the move from the base mesh onto its nearest point's
/// plane on the first frame's scan (`-signed * normal`), when the widened limit
/// reaches that plane; `None` for every other vertex. `max_mm` <= 0 (the step
/// turned off) gives none.
pub fn first_frame_corrections(matches: &[ScanMatch], widening: &[f64], max_mm: f64) -> Vec<Option<[f64; 3]>> {
    if max_mm.is_nan() || max_mm <= 0.0 {
        return vec![None; matches.len()];
    }
    matches
        .iter()
        .zip(widening)
        .map(|(m, &w)| {
            let d = m.signed;
            (w > max_mm && d.is_finite() && d.abs() <= max_mm + w)
                .then(|| [-d * m.normal.x, -d * m.normal.y, -d * m.normal.z])
        })
        .collect()
}

/// Adds each vertex's first-frame correction, turned by `rotation` (the head's
/// rotation from the base mesh to this frame), to `vertices`; vertices without a
/// correction stay.
pub fn carry_corrections(
    vertices: &[[f64; 3]],
    corrections: &[Option<[f64; 3]>],
    rotation: &nalgebra::Matrix3<f64>,
) -> Vec<[f64; 3]> {
    vertices
        .iter()
        .zip(corrections)
        .map(|(x, c)| match c {
            Some(c) => {
                let r = rotation * nalgebra::Vector3::from(*c);
                [x[0] + r.x, x[1] + r.y, x[2] + r.z]
            }
            None => *x,
        })
        .collect()
}

/// The widening left for each frame's step once the corrections of
/// [`first_frame_corrections`] are carried: none for a vertex that carries one
/// (its own limit is then `max_mm` alone), `widening` for the others.
pub fn remaining_widening(widening: &[f64], corrections: &[Option<[f64; 3]>]) -> Vec<f64> {
    widening.iter().zip(corrections).map(|(w, c)| if c.is_some() { 0.0 } else { *w }).collect()
}

/// Moves every vertex of `vertices` that the scan measured (see the module
/// documentation) along its nearest point's plane normal onto that plane.
/// `max_mm` <= 0 moves none. `extra`, when given (one entry per vertex), widens
/// each vertex's limit to `max_mm + extra[v]`.
pub fn project_onto_scan(
    vertices: &[[f64; 3]],
    scan: &ScanDistance,
    max_mm: f64,
    extra: Option<&[f64]>,
) -> (Vec<[f64; 3]>, SurfaceReport) {
    project_onto_scan_gated(vertices, scan, max_mm, extra, None)
}

/// The mesh's own normals and the largest angle between a vertex's normal and its
/// nearest point's plane normal at which [`project_onto_scan_gated`] still moves
/// the vertex.
#[derive(Debug, Clone, Copy)]
pub struct NormalGate<'a> {
    /// One unit normal per vertex of the mesh being projected.
    pub normals: &'a [[f64; 3]],
    /// The largest angle, degrees (90 or more: no gate).
    pub max_angle_deg: f64,
    /// Move along the vertex's own normal to the plane (where that line meets it,
    /// within the limit) instead of along the plane's normal.
    pub along_mesh: bool,
    /// Each vertex's angle in the first frame ([`normal_angles`]), degrees: when
    /// given, the gate's limit for a vertex is `max_angle_deg` plus that angle, so
    /// a disagreement the base mesh already had (a crease it bridges, the face's
    /// rim) does not stop the step, while one that grew with the expression does.
    pub first_angles: Option<&'a [f64]>,
}

/// The angle (degrees, 0 to 90: either orientation of the plane) between each
/// vertex's normal and its match's plane normal; 0 where the match is off the
/// surface or has no finite distance.
pub fn normal_angles(normals: &[[f64; 3]], matches: &[ScanMatch]) -> Vec<f64> {
    normals
        .iter()
        .zip(matches)
        .map(|(n, m)| if !m.off_surface && m.signed.is_finite() { plane_angle_deg(n, m) } else { 0.0 })
        .collect()
}

/// The cosine of the angle between `n` and the plane normal of `m`.
fn cos_to_plane(n: &[f64; 3], m: &ScanMatch) -> f64 {
    n[0] * m.normal.x + n[1] * m.normal.y + n[2] * m.normal.z
}

/// The angle (degrees, 0 to 90: either orientation of the plane) between `n` and
/// the plane normal of `m`.
fn plane_angle_deg(n: &[f64; 3], m: &ScanMatch) -> f64 {
    cos_to_plane(n, m).abs().min(1.0).acos().to_degrees()
}

/// [`project_onto_scan`], and with `gate` a vertex moves only where its own normal
/// and the plane's normal are within `gate.max_angle_deg` of each other (either
/// orientation of the plane). A move along the plane's normal is along the skin in
/// the mesh's own frame by the sine of that angle: at the edge of a hole or across
/// a crease the nearest point's plane turns away from the surface the vertex is on
/// (the lip rolling into the mouth's opening), and the step there would move the
/// vertex along the skin, which is what the FFD fit and the texture term decide.
pub fn project_onto_scan_gated(
    vertices: &[[f64; 3]],
    scan: &ScanDistance,
    max_mm: f64,
    extra: Option<&[f64]>,
    gate: Option<&NormalGate<'_>>,
) -> (Vec<[f64; 3]>, SurfaceReport) {
    if max_mm.is_nan() || max_mm <= 0.0 {
        return (vertices.to_vec(), SurfaceReport { moved: 0, mean_move: 0.0 });
    }
    debug_assert!(extra.is_none_or(|e| e.len() == vertices.len()), "one widening per vertex");
    debug_assert!(gate.is_none_or(|g| g.normals.len() == vertices.len()), "one normal per vertex");
    let gated = gate.filter(|g| g.max_angle_deg < 90.0);
    let matches = scan.query_many(vertices);
    let mut out = Vec::with_capacity(vertices.len());
    let (mut moved, mut sum) = (0usize, 0.0f64);
    for (i, (x, m)) in vertices.iter().zip(&matches).enumerate() {
        let widen = extra.and_then(|e| e.get(i)).copied().unwrap_or(0.0);
        let limit = max_mm + widen;
        // A vertex widened beyond max_mm also takes a rim point's plane, with the foot
        // on the data: the rim flags at a hole's edge change from frame to frame.
        let agrees = gated.is_none_or(|g| {
            plane_angle_deg(&g.normals[i], m) <= g.max_angle_deg.max(0.0) + g.first_angles.map_or(0.0, |a| a[i])
        });
        let target = foot(*x, m, limit, limit, widen > max_mm).filter(|_| agrees).and_then(|q| match gate {
            Some(g) if g.along_mesh => {
                // Where the line along the vertex's own normal meets the plane.
                let n = g.normals[i];
                let cos = cos_to_plane(&n, m);
                let t = -m.signed / cos;
                (cos.abs() > 1e-6 && t.abs() <= limit).then(|| [x[0] + t * n[0], x[1] + t * n[1], x[2] + t * n[2]])
            }
            _ => Some(q),
        });
        match target {
            Some(q) => {
                sum += ((q[0] - x[0]).powi(2) + (q[1] - x[1]).powi(2) + (q[2] - x[2]).powi(2)).sqrt();
                out.push(q);
                moved += 1;
            }
            None => out.push(*x),
        }
    }
    let mean_move = if moved > 0 { sum / moved as f64 } else { 0.0 };
    (out, SurfaceReport { moved, mean_move })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::register::kernel::distance::ScanDistanceParams;

    /// Deterministic noise in [-1, 1].
    fn noise(i: usize) -> f64 {
        let x = ((i as f64 + 0.5) * 12.9898).sin() * 43_758.545_3;
        2.0 * (x - x.floor()) - 1.0
    }

    /// A sphere cap of radius `r` centred at (0, 0, 600 + r), sampled on a 0.3 mm
    /// grid in x, y, with noise of up to `amp` mm along z; points within 4 mm of
    /// (8, 0) are left out (a hole).
    fn cap(r: f64, amp: f64) -> Vec<[f64; 3]> {
        cap_with_hole(r, amp, [8.0, 0.0])
    }

    /// [`cap`] with the hole around `hole` (x, y) instead.
    fn cap_with_hole(r: f64, amp: f64, hole: [f64; 2]) -> Vec<[f64; 3]> {
        let mut pts = Vec::new();
        let mut k = 0;
        for j in -100..=100 {
            for i in -100..=100 {
                let (x, y) = (0.3 * i as f64, 0.3 * j as f64);
                if (x - hole[0]).hypot(y - hole[1]) < 4.0 {
                    continue;
                }
                let z = 600.0 + r - (r * r - x * x - y * y).sqrt();
                pts.push([x, y, z + amp * noise(k)]);
                k += 1;
            }
        }
        pts
    }

    /// The sphere's outward unit normal at the direction of `p` from its centre.
    fn sphere_normal(r: f64, p: [f64; 3]) -> [f64; 3] {
        let d = [p[0], p[1], p[2] - (600.0 + r)];
        let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        [d[0] / l, d[1] / l, d[2] / l]
    }

    /// The point of the sphere at (x, y) moved `off` mm along the outward normal.
    fn on_sphere(r: f64, x: f64, y: f64, off: f64) -> [f64; 3] {
        let z = 600.0 + r - (r * r - x * x - y * y).sqrt();
        let n = sphere_normal(r, [x, y, z]);
        [x + off * n[0], y + off * n[1], z + off * n[2]]
    }

    fn sphere_error(r: f64, p: [f64; 3]) -> f64 {
        let c = [0.0, 0.0, 600.0 + r];
        ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt() - r
    }

    #[test]
    fn measured_vertices_land_on_the_surface_along_its_normal_and_others_stay() {
        let r = 80.0;
        // Noise of up to 0.05 mm per point (RMS 0.029, as the capture's depth).
        let scan = ScanDistance::build(&cap(r, 0.05), &ScanDistanceParams::default()).unwrap();
        let mut v = Vec::new();
        let mut offs = Vec::new();
        for j in -4..=4 {
            for i in -4..=4 {
                let (x, y) = (-12.0 + 2.0 * i as f64, 2.5 * j as f64);
                let off = 0.4 * noise(1000 + v.len());
                v.push(on_sphere(r, x, y, off));
                offs.push(off);
            }
        }
        let n_measured = v.len();
        v.push(on_sphere(r, -5.0, 5.0, 1.6)); // farther than max_mm
        v.push(on_sphere(r, 8.0, 0.0, 0.2)); // over the hole
        let (out, rep) = project_onto_scan(&v, &scan, 1.0, None);
        assert_eq!(rep.moved, n_measured, "{rep:?}");
        let before: f64 = offs.iter().map(|o| o.abs()).sum::<f64>() / n_measured as f64;
        assert!((rep.mean_move - before).abs() < 0.02, "{rep:?} against {before}");
        // On the surface to a fraction of the points' noise: the plane through 12
        // points' centroid has about 0.029 / sqrt(12) = 0.008 mm of it (the sphere's
        // sag over the neighbourhood is 1e-4 mm). So the RMS over the 81 vertices is
        // below half the points' RMS, and no vertex is 4 of those sigmas off.
        let errs: Vec<f64> = out[..n_measured].iter().map(|b| sphere_error(r, *b)).collect();
        let rms = (errs.iter().map(|e| e * e).sum::<f64>() / n_measured as f64).sqrt();
        assert!(rms < 0.015, "RMS {rms} mm off the sphere after the step");
        for (k, (a, b)) in v.iter().zip(&out).enumerate().take(n_measured) {
            let e = errs[k];
            assert!(e.abs() < 0.035, "vertex {k}: {e} mm off the sphere after, {} before", offs[k]);
            // Along the normal: the vertex keeps its place on the sphere (the move's
            // part across the radius is what the plane's normal is off by, times
            // the move: a few hundredths of a millimetre at most).
            let c = [0.0, 0.0, 600.0 + r];
            let rad = [a[0] - c[0], a[1] - c[1], a[2] - c[2]];
            let l = (rad[0] * rad[0] + rad[1] * rad[1] + rad[2] * rad[2]).sqrt();
            let m = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let along = (m[0] * rad[0] + m[1] * rad[1] + m[2] * rad[2]) / l;
            let across = ((m[0] * m[0] + m[1] * m[1] + m[2] * m[2]) - along * along).max(0.0).sqrt();
            assert!(across < 0.03, "vertex {k} slid {across} mm along the surface (moved {along} along it)");
        }
        assert_eq!(out[n_measured], v[n_measured], "a vertex farther than max_mm stays");
        assert_eq!(out[n_measured + 1], v[n_measured + 1], "a vertex over the hole stays");
        let (same, none) = project_onto_scan(&v, &scan, 0.0, None);
        assert_eq!(same, v);
        assert_eq!(none, SurfaceReport { moved: 0, mean_move: 0.0 });
    }

    #[test]
    fn the_normal_gate_keeps_a_vertex_whose_own_normal_turns_away_from_the_plane() {
        let r = 80.0;
        let scan = ScanDistance::build(&cap(r, 0.0), &ScanDistanceParams::default()).unwrap();
        // Five vertices 0.6 mm off the sphere along its normal there; their mesh
        // normals turn away from the sphere's by 0, 20, 40 and 60 degrees (about
        // the y axis), and the last one's is the sphere's, pointing inward.
        let pts = [(-6.0, 3.0), (-3.0, -4.0), (2.0, 5.0), (-10.0, -2.0), (4.0, -6.0)];
        let v: Vec<[f64; 3]> = pts.iter().map(|&(x, y)| on_sphere(r, x, y, 0.6)).collect();
        let turned = |p: [f64; 3], deg: f64| {
            let n = nalgebra::Vector3::from(sphere_normal(r, p));
            let n = nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::y_axis(), deg.to_radians()) * n;
            [n.x, n.y, n.z]
        };
        let normals: Vec<[f64; 3]> = v
            .iter()
            .zip([0.0, 20.0, 40.0, 60.0])
            .map(|(p, a)| turned(*p, a))
            .chain(std::iter::once(sphere_normal(r, v[4]).map(|c| -c)))
            .collect();
        let on = |out: &[[f64; 3]], k: usize| sphere_error(r, out[k]).abs() < 0.01;
        let gate = NormalGate { normals: &normals, max_angle_deg: 30.0, along_mesh: false, first_angles: None };
        let (out, rep) = project_onto_scan_gated(&v, &scan, 1.0, None, Some(&gate));
        assert_eq!(rep.moved, 3, "{rep:?}");
        assert!(on(&out, 0) && on(&out, 1) && on(&out, 4), "within 30 degrees, either orientation: onto the sphere");
        assert_eq!(out[2], v[2], "40 degrees: the vertex stays");
        assert_eq!(out[3], v[3], "60 degrees: the vertex stays");
        // 90 degrees is no gate: the same as the ungated step, which moves all five.
        let open = NormalGate { normals: &normals, max_angle_deg: 90.0, along_mesh: false, first_angles: None };
        let (all, rep) = project_onto_scan_gated(&v, &scan, 1.0, None, Some(&open));
        assert_eq!(rep.moved, 5, "{rep:?}");
        assert_eq!(all, project_onto_scan(&v, &scan, 1.0, None).0);
        let (wide, rep) =
            project_onto_scan_gated(&v, &scan, 1.0, None, Some(&NormalGate { max_angle_deg: 50.0, ..gate }));
        assert_eq!(rep.moved, 4, "{rep:?}");
        assert!(on(&wide, 2) && !on(&wide, 3));
        // Relative to the first frame's angles: 30 degrees more than the vertex had
        // then. The 40-degree vertex had 15 (limit 45): it moves; the 60-degree one
        // had 25 (limit 55): it stays; the 20-degree one had 0 (limit 30): it moves.
        let first = [0.0, 0.0, 15.0, 25.0, 0.0];
        let rel = NormalGate { first_angles: Some(&first), ..gate };
        let (out, rep) = project_onto_scan_gated(&v, &scan, 1.0, None, Some(&rel));
        assert_eq!(rep.moved, 4, "{rep:?}");
        assert!(on(&out, 1) && on(&out, 2) && !on(&out, 3));
        // Along the vertex's own normal to the plane: the 20-degree vertex moves
        // 0.6 / cos(20) along its turned normal, and lands on the sphere there.
        let along = NormalGate { along_mesh: true, ..gate };
        let (out, rep) = project_onto_scan_gated(&v, &scan, 1.0, None, Some(&along));
        assert_eq!(rep.moved, 3, "{rep:?}");
        let m = [out[1][0] - v[1][0], out[1][1] - v[1][1], out[1][2] - v[1][2]];
        let n = normals[1];
        let len = (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt();
        let along_n = (m[0] * n[0] + m[1] * n[1] + m[2] * n[2]).abs();
        assert!((len - 0.6 / 20f64.to_radians().cos()).abs() < 0.01, "moved {len} mm");
        assert!((along_n - len).abs() < 1e-9, "along its own normal");
        assert!(on(&out, 1), "{} mm off the sphere", sphere_error(r, out[1]));
        // 0.9 mm off at 40 degrees: 1.17 mm along the normal, beyond the 1 mm limit.
        let far: Vec<[f64; 3]> = vec![on_sphere(r, 2.0, 5.0, 0.9)];
        let n40 = [turned(far[0], 40.0)];
        let g = NormalGate { normals: &n40, max_angle_deg: 90.0, along_mesh: true, first_angles: None };
        assert_eq!(project_onto_scan_gated(&far, &scan, 1.0, None, Some(&g)).0, far);
    }

    #[test]
    fn a_vertex_may_move_as_far_as_its_first_frame_offset_widens_the_limit() {
        let r = 80.0;
        let scan = ScanDistance::build(&cap(r, 0.0), &ScanDistanceParams::default()).unwrap();
        // Three vertices 3 mm outside the sphere, one 0.5 mm outside, one over the hole.
        let v = vec![
            on_sphere(r, -6.0, 0.0, 3.0),
            on_sphere(r, -6.0, 4.0, 3.0),
            on_sphere(r, 0.0, -6.0, 3.0),
            on_sphere(r, 3.0, 3.0, 0.5),
            on_sphere(r, 8.0, 0.0, 3.0),
        ];
        // Without a widening, only the vertex within 1 mm moves.
        let (plain, rep) = project_onto_scan(&v, &scan, 1.0, None);
        assert_eq!(rep.moved, 1, "{rep:?}");
        assert_eq!(plain[..3], v[..3]);
        assert!(sphere_error(r, plain[3]).abs() < 0.01);
        // Widened by 2.5 mm (3.5 in all), the first and the fourth move; by 1.5 mm
        // (2.5 in all) the second stays; the third has no widening; over the hole
        // nothing moves whatever the limit.
        let extra = [2.5, 1.5, 0.0, 0.0, 9.0];
        let (out, rep) = project_onto_scan(&v, &scan, 1.0, Some(&extra));
        assert_eq!(rep.moved, 2, "{rep:?}");
        assert!(sphere_error(r, out[0]).abs() < 0.01, "{} mm off after", sphere_error(r, out[0]));
        assert!((rep.mean_move - (3.0 + 0.5) / 2.0).abs() < 0.01, "{rep:?}");
        assert_eq!(out[1], v[1]);
        assert_eq!(out[2], v[2]);
        assert_eq!(out[4], v[4]);
        // Along the normal: the widened vertex keeps its place on the sphere.
        let c = [0.0, 0.0, 600.0 + r];
        let dir = |p: [f64; 3]| {
            let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
            let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            [d[0] / l, d[1] / l, d[2] / l]
        };
        let (a, b) = (dir(v[0]), dir(out[0]));
        let cos = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        assert!(cos > 1.0 - 1e-8, "slid {} rad along the sphere", cos.min(1.0).acos());
        // A first-frame offset does not turn the step on when max_mm is 0.
        assert_eq!(project_onto_scan(&v, &scan, 0.0, Some(&extra)).0, v);
    }

    #[test]
    fn a_widened_vertex_also_takes_a_rim_points_plane_with_the_foot_on_the_data() {
        let r = 80.0;
        let scan = ScanDistance::build(&cap(r, 0.0), &ScanDistanceParams::default()).unwrap();
        // Vertices 2.5 mm outside the sphere around the hole at (8, 0), radius 4.
        let mut v = Vec::new();
        for k in 0..72 {
            let a = k as f64 * std::f64::consts::PI / 36.0;
            for rho in [4.1, 4.3, 4.6] {
                v.push(on_sphere(r, 8.0 + rho * a.cos(), rho * a.sin(), 2.5));
            }
        }
        let matches = scan.query_many(&v);
        let rim: Vec<usize> = (0..v.len()).filter(|&i| matches[i].at_boundary && !matches[i].off_surface).collect();
        assert!(rim.len() >= 10, "{} vertices match a rim point with the foot on the data", rim.len());
        // Widened by 2 mm (3 in all) they move onto the rim point's plane; the sphere's
        // rim planes are the sphere's tangent planes to within the curvature.
        let wide = vec![2.0; v.len()];
        let (out, _) = project_onto_scan(&v, &scan, 1.0, Some(&wide));
        for &i in &rim {
            let e = sphere_error(r, out[i]);
            assert!(e.abs() < 0.05, "vertex {i}: {e} mm off the sphere after");
        }
        // Widened by no more than max_mm, a rim match is refused as before.
        let narrow = vec![1.0; v.len()];
        let (kept, _) = project_onto_scan(&v, &scan, 3.0, Some(&narrow));
        let (plain, _) = project_onto_scan(&v, &scan, 4.0, None);
        for &i in &rim {
            assert_eq!(kept[i], v[i], "vertex {i}");
            assert_eq!(plain[i], v[i], "vertex {i}");
        }
        // A match whose foot is beyond the data stays refused whatever the widening.
        let over: Vec<usize> = (0..v.len()).filter(|&i| matches[i].off_surface).collect();
        for &i in &over {
            assert_eq!(out[i], v[i], "vertex {i} over the hole");
        }
    }

    #[test]
    fn a_carried_first_frame_correction_reaches_the_surface_where_a_later_scan_has_a_hole() {
        use nalgebra::{Rotation3, Vector3};
        let r = 80.0;
        let first = ScanDistance::build(&cap(r, 0.0), &ScanDistanceParams::default()).unwrap();
        // Two vertices the generic shape leaves 3 and 2.5 mm outside the first frame's
        // sphere (a crease it cannot bend into), one 0.5 mm outside, one over the hole.
        let base = vec![
            on_sphere(r, -6.0, 0.0, 3.0),
            on_sphere(r, -6.0, 5.0, 2.5),
            on_sphere(r, 3.0, 3.0, 0.5),
            on_sphere(r, 8.0, 0.0, 3.0),
        ];
        let m0 = first.query_many(&base);
        let widening = first_frame_widening(&m0, 10.0, 5.0);
        let corr = first_frame_corrections(&m0, &widening, 1.0);
        // Only the vertices widened beyond max_mm carry a correction, and it is the
        // move onto the first frame's plane.
        assert!(corr[0].is_some() && corr[1].is_some(), "{corr:?}");
        assert_eq!(corr[2], None, "within max_mm: the frame's own step reaches it");
        assert_eq!(corr[3], None, "over the hole: no correction");
        assert!(first_frame_corrections(&m0, &widening, 0.0).iter().all(Option::is_none), "the step turned off");
        for i in 0..2 {
            let c = corr[i].unwrap();
            let on = [base[i][0] + c[0], base[i][1] + c[1], base[i][2] + c[2]];
            assert!(sphere_error(r, on).abs() < 0.01, "vertex {i}: {} mm off at the first frame", sphere_error(r, on));
        }
        // A later frame: the head turned by 12 degrees and moved; that frame's scan has a
        // hole under vertex 0 instead. The fit brings the vertices with the head (still
        // off the surface by the same crease).
        let rot = Rotation3::from_axis_angle(&Vector3::y_axis(), 12f64.to_radians())
            * Rotation3::from_axis_angle(&Vector3::x_axis(), -5f64.to_radians());
        let t = Vector3::new(6.0, -4.0, 3.0);
        let mv = |p: [f64; 3]| {
            let q = rot * Vector3::from(p) + t;
            [q.x, q.y, q.z]
        };
        let later: Vec<[f64; 3]> = cap_with_hole(r, 0.0, [-6.0, 0.0]).into_iter().map(mv).collect();
        let scan = ScanDistance::build(&later, &ScanDistanceParams::default()).unwrap();
        let v: Vec<[f64; 3]> = base.iter().copied().map(mv).collect();
        let centre = rot * Vector3::new(0.0, 0.0, 600.0 + r) + t;
        let err = |p: [f64; 3]| (Vector3::from(p) - centre).norm() - r;
        // The frame's own planes cannot reach vertex 0 (its foot is in the hole).
        let (own, _) = project_onto_scan(&v, &scan, 1.0, Some(&widening));
        assert!((err(own[0]) - 3.0).abs() < 0.01, "{} mm off", err(own[0]));
        // Carried by the head's rotation, both corrections land on the moved sphere,
        // along its normal; the step after it (surface_max_mm alone for them) keeps
        // vertex 0 there and brings vertex 2 on.
        let carried = carry_corrections(&v, &corr, rot.matrix());
        let step = remaining_widening(&widening, &corr);
        let (out, _) = project_onto_scan(&carried, &scan, 1.0, Some(&step));
        for i in 0..3 {
            assert!(err(out[i]).abs() < 0.02, "vertex {i}: {} mm off the moved sphere", err(out[i]));
            let (a, b) = ((Vector3::from(v[i]) - centre).normalize(), (Vector3::from(out[i]) - centre).normalize());
            assert!(a.dot(&b) > 1.0 - 1e-6, "vertex {i} slid {} rad along the sphere", a.dot(&b).min(1.0).acos());
        }
        assert_eq!(carried[2], v[2], "no correction, no carry");
        assert_eq!(out[3], v[3], "over the first frame's hole it stays");
    }
}
