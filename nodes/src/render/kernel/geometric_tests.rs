//! Issue 3 point 7: renderer and calibration tied together. A plane and a sphere are
//! rendered through the default rig (noise off), decoded with the textbook N-step
//! formula and triangulated with the projector column plane, all written here from the
//! definitions; every point must land within 0.01 mm of the analytic surface.

use super::*;
use crate::rig::{FringeSet, Rig};
use std::f64::consts::TAU;

/// The default rig with a second, single-period set (period 1200 > 1024 projector
/// columns, 4 steps) for unambiguous temporal unwrapping, and the marker removed so
/// every lit pixel carries fringe.
fn two_frequency_rig() -> Rig {
    let mut rig = Rig::default_synthetic();
    rig.fringes[0].marker = None;
    rig.fringes.push(FringeSet { period: 1200.0, steps: 4, marker: None });
    rig
}

/// Textbook N-step wrapped phase in [0, 2 pi): phi = atan2(-sum I_k sin(2 pi k / N),
/// sum I_k cos(2 pi k / N)).
fn wrapped_phase(images: &[Vec<f64>], i: usize) -> f64 {
    let n = images.len();
    let (mut s, mut c) = (0.0, 0.0);
    for (k, im) in images.iter().enumerate() {
        let a = TAU * k as f64 / n as f64;
        s += im[i] * a.sin();
        c += im[i] * a.cos();
    }
    (-s).atan2(c).rem_euclid(TAU)
}

/// Decodes and triangulates every lit pixel; returns (pixel, point) pairs.
fn decode(r: &Renderer, gb: &GeometryBuffer, quantise: bool) -> Vec<(usize, [f64; 3])> {
    let rig = r.rig();
    let m = ImageModel::noiseless();
    let sets: Vec<Vec<Vec<f64>>> = (0..rig.fringes.len())
        .map(|s| {
            (0..rig.fringes[s].steps)
                .map(|k| {
                    if quantise {
                        r.shade(gb, s, k, &m, 0).unwrap().into_iter().map(f64::from).collect()
                    } else {
                        r.shade_float(gb, s, k, &m).unwrap()
                    }
                })
                .collect()
        })
        .collect();
    let (fine_p, coarse_p) = (rig.fringes[0].period, rig.fringes[1].period);
    let mut out = Vec::new();
    for i in 0..gb.state.len() {
        if gb.state[i] != PixelState::Lit {
            continue;
        }
        let u_coarse = wrapped_phase(&sets[1], i) / TAU * coarse_p;
        let u_frac = wrapped_phase(&sets[0], i) / TAU * fine_p;
        let order = ((u_coarse - u_frac) / fine_p).round();
        let u = u_frac + order * fine_p;
        // Camera ray through the pixel centre, cut with the projector column plane.
        let w = gb.width as usize;
        let d = rig.camera.ray([(i % w) as f64, (i / w) as f64]);
        let (n, d0) = rig.projector.column_plane(u);
        let t = -d0 / (n[0] * d[0] + n[1] * d[1] + n[2] * d[2]);
        out.push((i, [t * d[0], t * d[1], t * d[2]]));
    }
    out
}

#[test]
fn plane_decodes_to_within_10_microns() {
    let rig = two_frequency_rig();
    let r = Renderer::new(&rig).unwrap();
    // A tilted plane through the working point.
    let plane = Plane { point: [0.0, 0.0, 700.0], normal: [0.2, -0.1, -1.0], albedo: 0.6 };
    let gb = r.trace_surface(&plane);
    let n = normalize(plane.normal);
    let pts = decode(&r, &gb, false);
    assert!(pts.len() > 200_000, "{} lit pixels", pts.len());
    let worst = pts.iter().map(|(_, p)| dot(n, sub(*p, plane.point)).abs()).fold(0.0, f64::max);
    assert!(worst < 0.01, "worst distance {worst} mm");
    // With 12-bit rounding (noise still off) the error stays well inside 0.01 mm RMS.
    let q = decode(&r, &gb, true);
    let rms = (q.iter().map(|(_, p)| dot(n, sub(*p, plane.point)).powi(2)).sum::<f64>() / q.len() as f64).sqrt();
    assert!(rms < 0.01, "quantised rms {rms} mm");
}

#[test]
fn sphere_decodes_to_within_10_microns() {
    let rig = two_frequency_rig();
    let r = Renderer::new(&rig).unwrap();
    let sphere = Sphere { center: [10.0, -5.0, 720.0], radius: 90.0, albedo: 0.8 };
    let gb = r.trace_surface(&sphere);
    let pts = decode(&r, &gb, false);
    assert!(pts.len() > 50_000, "{} lit pixels", pts.len());
    let dist = |p: [f64; 3]| {
        let v = sub(p, sphere.center);
        dot(v, v).sqrt() - sphere.radius
    };
    let worst = pts.iter().map(|(_, p)| dist(*p).abs()).fold(0.0, f64::max);
    assert!(worst < 0.01, "worst distance {worst} mm");
    // The part of the sphere facing away from the projector is unlit: the lit set is
    // a proper subset of the pixels that see the sphere.
    let seen = gb.state.iter().filter(|&&s| s != PixelState::Background).count();
    assert!(pts.len() < seen);
}
