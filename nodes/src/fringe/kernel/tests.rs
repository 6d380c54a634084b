//! End-to-end tests of the decoder on synthetic captures rendered here, through the rig,
//! from analytic surfaces (so the tests do not depend on the renderer crate's images).

use super::synthetic::{render, splitmix, truth, Scene, Surface};
use super::*;
use crate::rig::{FringeSet, Rig};

fn refs(v: &[Vec<u16>]) -> Vec<&[u16]> {
    v.iter().map(|x| x.as_slice()).collect()
}

/// The first `count` camera images of the noisy sphere through `rig`.
fn noisy_sphere_images(rig: &Rig, count: usize) -> Vec<Vec<u16>> {
    let scene = Scene::new(sphere()).noisy();
    render(rig, &scene, &truth(rig, &scene), 0, count)
}

fn sphere() -> Surface {
    Surface::Sphere { c: [0.0, 0.0, 820.0], r: 140.0 }
}

/// Errors of decoded points against the analytic surface: (rms, max, count).
fn errors(points: &Points, s: &Surface) -> (f64, f64, usize) {
    let mut s2 = 0.0;
    let mut mx: f64 = 0.0;
    for i in 0..points.len() {
        let e = s.distance([points.x[i] as f64, points.y[i] as f64, points.z[i] as f64]);
        s2 += e * e;
        mx = mx.max(e);
    }
    ((s2 / points.len().max(1) as f64).sqrt(), mx, points.len())
}

fn all_finite(p: &Points) -> bool {
    p.x.iter().chain(&p.y).chain(&p.z).chain(&p.quality).all(|x| x.is_finite())
}

fn two_set_rig() -> Rig {
    let mut rig = Rig::default_synthetic();
    rig.fringes =
        vec![FringeSet { period: 24.0, steps: 3, marker: None }, FringeSet { period: 1024.0, steps: 3, marker: None }];
    rig
}

#[test]
fn spatial_with_marker_noise_free_sphere_is_exact() {
    let rig = Rig::default_synthetic();
    let scene = Scene::new(sphere());
    let t = truth(&rig, &scene);
    let ims = render(&rig, &scene, &t, 0, 3);
    let dec = Decoder::new(&rig, &DecodeConfig::default()).unwrap();
    let out = dec.decode(&refs(&ims), 0).unwrap();
    assert_eq!(out.stats.groups_marker, 1, "{:?}", out.stats);
    let (rms, mx, n) = errors(&out.points, &sphere());
    let lit = t.lit.iter().filter(|l| l.is_some()).count();
    assert!(n as f64 > 0.9 * lit as f64, "{n} of {lit} lit pixels decoded");
    // Only 12-bit quantisation remains: depth noise of a few micrometres.
    assert!(rms < 0.01 && mx < 0.06, "rms {rms} max {mx}");
    assert!(all_finite(&out.points));
    // The marker lies where the projector's centre ray meets the sphere.
    let m = out.stats.marker.clone().unwrap();
    let x = rig.camera.project(super::absolute::tests_support::marker_point(&rig, &sphere())).unwrap();
    assert!((x[0] - m.camera_uv[0]).abs() < 1.0 && (x[1] - m.camera_uv[1]).abs() < 1.0, "{x:?} vs {m:?}");
}

#[test]
fn spatial_with_marker_noisy_sphere_meets_paper_accuracy() {
    let rig = Rig::default_synthetic();
    let ims = noisy_sphere_images(&rig, 3);
    let dec = Decoder::new(&rig, &DecodeConfig::default()).unwrap();
    let out = dec.decode(&refs(&ims), 0).unwrap();
    let (rms, mx, n) = errors(&out.points, &sphere());
    assert!(n > 100_000, "{n} points, {:?}", out.stats);
    assert!(rms <= 0.05, "rms {rms} mm");
    assert!(mx < 1.0, "max error {mx} mm");
}

#[test]
fn temporal_two_sets_noisy_sphere() {
    let rig = two_set_rig();
    let scene = Scene::new(sphere()).noisy();
    let t = truth(&rig, &scene);
    let ims = render(&rig, &scene, &t, 0, 6);
    let cfg = DecodeConfig { unwrap: UnwrapMethod::Temporal, ..DecodeConfig::default() };
    let dec = Decoder::new(&rig, &cfg).unwrap();
    let out = dec.decode(&refs(&ims), 0).unwrap();
    let (rms, mx, n) = errors(&out.points, &sphere());
    let lit = t.lit.iter().filter(|l| l.is_some()).count();
    assert!(n as f64 > 0.95 * lit as f64, "{n} of {lit}");
    assert!(rms <= 0.05, "rms {rms}");
    assert!(mx < 1.0, "max {mx}");
}

#[test]
fn temporal_noise_free_orders_are_exact() {
    let rig = two_set_rig();
    let scene = Scene::new(sphere());
    let t = truth(&rig, &scene);
    let ims = render(&rig, &scene, &t, 0, 6);
    let cfg = DecodeConfig { unwrap: UnwrapMethod::Temporal, ..DecodeConfig::default() };
    let dec = Decoder::new(&rig, &cfg).unwrap();
    let out = dec.decode(&refs(&ims), 0).unwrap();
    // Every decoded point's column matches the truth column to far below a period.
    for i in 0..out.points.len() {
        let p = out.points.v[i] as usize * 512 + out.points.u[i] as usize;
        let x = [out.points.x[i] as f64, out.points.y[i] as f64, out.points.z[i] as f64];
        let col = rig.projector.project(x).unwrap()[0];
        assert!((col - t.lit[p].unwrap()[0]).abs() < 0.05);
    }
    assert_eq!(out.stats.pixels_dropped, 0);
}

#[test]
fn temporal_with_a_coarse_set_fixed_by_its_marker() {
    // Coarse set of period 96 (11 periods across the projector) carries the marker; it
    // is unwrapped spatially, made absolute by the cross, then refines the period-24 set.
    let mut rig = Rig::default_synthetic();
    let marker = rig.fringes[0].marker.clone();
    rig.fringes =
        vec![FringeSet { period: 24.0, steps: 3, marker: None }, FringeSet { period: 96.0, steps: 4, marker }];
    let scene = Scene::new(sphere()).noisy();
    let t = truth(&rig, &scene);
    let ims = render(&rig, &scene, &t, 0, 7);
    let cfg = DecodeConfig { unwrap: UnwrapMethod::Temporal, ..DecodeConfig::default() };
    let out = Decoder::new(&rig, &cfg).unwrap().decode(&refs(&ims), 0).unwrap();
    assert_eq!(out.stats.groups_marker, 1, "{:?}", out.stats);
    let (rms, mx, n) = errors(&out.points, &sphere());
    assert!(n > 100_000 && rms <= 0.05 && mx < 1.0, "n {n} rms {rms} max {mx}");
}

#[test]
fn sliding_windows_match_block_on_a_static_scene() {
    let rig = two_set_rig();
    let scene = Scene::new(sphere());
    let t = truth(&rig, &scene);
    let ims = render(&rig, &scene, &t, 0, 9);
    let cfg = DecodeConfig { unwrap: UnwrapMethod::Temporal, ..DecodeConfig::default() };
    let dec = Decoder::new(&rig, &cfg).unwrap();
    let block = dec.decode(&refs(&ims[0..6]), 0).unwrap();
    assert_eq!(window_starts(9, 6, WindowMode::Sliding), vec![0, 1, 2, 3]);
    assert_eq!(window_starts(13, 6, WindowMode::Block), vec![0, 6]);
    for s in 1..4 {
        let slide = dec.decode(&refs(&ims[s..s + 6]), s).unwrap();
        assert_eq!(slide.points, block.points, "window starting at {s}");
    }
    // Without undoing the rotation the result would be wrong: check that it matters.
    let wrong = dec.decode(&refs(&ims[1..7]), 0).unwrap();
    assert_ne!(wrong.points, block.points);
}

#[test]
fn working_distance_prior_on_plane_with_two_components() {
    let mut rig = Rig::default_synthetic();
    rig.fringes[0].marker = None;
    let plane = Surface::Plane { n: [0.0, 0.1_f64.sin(), -0.1_f64.cos()], d: 703.0 * 0.1_f64.cos() };
    let mut scene = Scene::new(plane).noisy();
    scene.holes = |u, _| (250.0..262.0).contains(&u);
    let t = truth(&rig, &scene);
    let ims = render(&rig, &scene, &t, 0, 3);
    let dec = Decoder::new(&rig, &DecodeConfig::default()).unwrap();
    let out = dec.decode(&refs(&ims), 0).unwrap();
    assert!(out.stats.groups >= 2, "{:?}", out.stats);
    assert_eq!(out.stats.groups_prior, out.stats.groups);
    let (rms, mx, n) = errors(&out.points, &plane);
    assert!(n > 50_000 && rms < 0.05 && mx < 1.0, "n {n} rms {rms} max {mx}");
}

#[test]
fn groups_out_of_marker_reach_are_dropped_or_prior_resolved() {
    let rig = Rig::default_synthetic();
    let plane = Surface::Plane { n: [0.0, 0.0, -1.0], d: 700.0 };
    let mut scene = Scene::new(plane);
    // A wall of holes at camera column 120 separates a left strip from the rest.
    scene.holes = |u, _| (115.0..125.0).contains(&u);
    let t = truth(&rig, &scene);
    let ims = render(&rig, &scene, &t, 0, 3);
    let dec = Decoder::new(&rig, &DecodeConfig::default()).unwrap();
    let out = dec.decode(&refs(&ims), 0).unwrap();
    assert_eq!(out.stats.groups, 2, "{:?}", out.stats);
    assert_eq!((out.stats.groups_marker, out.stats.groups_dropped), (1, 1));
    assert!(out.points.u.iter().all(|&u| u >= 125));
    let cfg = DecodeConfig { unresolved: Unresolved::Prior, ..DecodeConfig::default() };
    let out2 = Decoder::new(&rig, &cfg).unwrap().decode(&refs(&ims), 0).unwrap();
    assert_eq!((out2.stats.groups_marker, out2.stats.groups_prior), (1, 1));
    let (rms, mx, _) = errors(&out2.points, &plane);
    assert!(rms < 0.01 && mx < 0.1);
    assert!(out2.points.len() > out.points.len());
}

#[test]
fn bad_and_empty_inputs() {
    let rig = Rig::default_synthetic();
    let dec = Decoder::new(&rig, &DecodeConfig::default()).unwrap();
    let dark = vec![0u16; 512 * 512];
    let out = dec.decode(&[&dark[..], &dark[..], &dark[..]], 0).unwrap();
    assert!(out.points.is_empty());
    assert!(matches!(dec.decode(&[&dark[..], &dark[..]], 0), Err(DecodeError::ImageCount { expected: 3, got: 2 })));
    let small = [0u16; 100];
    assert!(matches!(dec.decode(&[&dark[..], &small[..], &dark[..]], 0), Err(DecodeError::ImageSize { index: 1, .. })));
    // Images that disagree with the calibration: random noise, and a sphere rendered
    // with a different fringe period. Output must stay finite, in range and in front.
    let noise: Vec<Vec<u16>> =
        (0..3).map(|k| (0..512 * 512).map(|p| (splitmix(p as u64 * 3 + k) % 4096) as u16).collect()).collect();
    let out = dec.decode(&refs(&noise), 0).unwrap();
    assert!(all_finite(&out.points));
    assert!(out.points.z.iter().all(|&z| z > 0.0));
    let mut other = rig.clone();
    other.fringes[0].period = 17.0;
    let scene = Scene::new(sphere()).noisy();
    let t = truth(&other, &scene);
    let ims = render(&other, &scene, &t, 0, 3);
    let out = dec.decode(&refs(&ims), 0).unwrap();
    assert!(all_finite(&out.points));
    // Saturated images: nothing valid.
    let sat = vec![4095u16; 512 * 512];
    assert!(dec.decode(&[&sat[..], &sat[..], &sat[..]], 0).unwrap().points.is_empty());
    // No absolute reference at all is a configuration error.
    let mut bare = rig.clone();
    bare.fringes[0].marker = None;
    bare.working_distance = None;
    assert!(matches!(Decoder::new(&bare, &DecodeConfig::default()), Err(DecodeError::BadConfig(_))));
}

#[test]
fn output_is_identical_for_one_and_two_threads() {
    let rig = Rig::default_synthetic();
    let ims = noisy_sphere_images(&rig, 3);
    let dec = Decoder::new(&rig, &DecodeConfig::default()).unwrap();
    let run = |n: usize| {
        rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap().install(|| dec.decode(&refs(&ims), 0).unwrap())
    };
    assert_eq!(run(1), run(2));
    assert_eq!(run(1), run(3));
    // Temporal path (row-parallel order refinement).
    let rig2 = two_set_rig();
    let ims2 = noisy_sphere_images(&rig2, 6);
    let cfg = DecodeConfig { unwrap: UnwrapMethod::Temporal, ..DecodeConfig::default() };
    let dec2 = Decoder::new(&rig2, &cfg).unwrap();
    let run2 = |n: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
            .install(|| dec2.decode(&refs(&ims2), 0).unwrap())
    };
    assert_eq!(run2(1), run2(3));
}

#[test]
fn eval_depth_on_a_decoded_sphere() {
    use crate::evaldepth::kernel::{evaluate_depth, EvalParams, Visibility};
    let rig = Rig::default_synthetic();
    let scene = Scene::new(sphere()).noisy();
    let t = truth(&rig, &scene);
    let ims = render(&rig, &scene, &t, 0, 3);
    let out = Decoder::new(&rig, &DecodeConfig::default()).unwrap().decode(&refs(&ims), 0).unwrap();
    // Front cap of the sphere as a fine UV mesh (0.25 degree steps, sagitta ~3e-4 mm).
    let (c, r) = ([0.0, 0.0, 820.0], 140.0);
    let (nu, nv) = (1440usize, 360usize);
    let mut v = Vec::new();
    for j in 0..=nv {
        let th = std::f64::consts::PI * j as f64 / nv as f64;
        for i in 0..nu {
            let ph = std::f64::consts::TAU * i as f64 / nu as f64;
            v.push([c[0] + r * th.sin() * ph.cos(), c[1] + r * th.sin() * ph.sin(), c[2] - r * th.cos()]);
        }
    }
    let mut f = Vec::new();
    for j in 0..nv / 2 {
        for i in 0..nu {
            let a = (j * nu + i) as u32;
            let b = (j * nu + (i + 1) % nu) as u32;
            f.push([a, b, b + nu as u32]);
            f.push([a, b + nu as u32, a + nu as u32]);
        }
    }
    let pts: Vec<[f64; 3]> = (0..out.points.len())
        .map(|i| [out.points.x[i] as f64, out.points.y[i] as f64, out.points.z[i] as f64])
        .collect();
    let px: Vec<[u16; 2]> = out.points.u.iter().zip(&out.points.v).map(|(&u, &v)| [u, v]).collect();
    let vis: Vec<bool> = t.lit.iter().map(|l| l.is_some()).collect();
    let rep = evaluate_depth(
        &pts,
        &px,
        &v,
        &f,
        Some(Visibility { width: 512, height: 512, mask: &vis }),
        &EvalParams::default(),
    )
    .unwrap();
    assert_eq!(rep.invalid, 0);
    assert!(rep.rms <= 0.05 && rep.over_threshold == 0, "{rep:?}");
    assert!(rep.completeness.unwrap() > 0.97, "{rep:?}");
    assert_eq!(rep.outside_mask, Some(0));
}

/// Paints a plus sign of arm `half` and thickness `thick` camera pixels centred at
/// `(cu, cv)` into the P images of a window with `f(pixel, values)`.
fn paint_plus(
    ims: &mut [Vec<u16>],
    w: usize,
    (cu, cv): (usize, usize),
    half: usize,
    thick: usize,
    f: impl Fn(&mut [u16]),
) {
    let t = thick as isize / 2;
    for j in cv - half..=cv + half {
        for i in cu - half..=cu + half {
            let (di, dj) = (i as isize - cu as isize, j as isize - cv as isize);
            if di.abs() <= t || dj.abs() <= t {
                let p = j * w + i;
                let mut v: Vec<u16> = ims.iter().map(|im| im[p]).collect();
                f(&mut v);
                for (im, x) in ims.iter_mut().zip(v) {
                    im[p] = x;
                }
            }
        }
    }
}

#[test]
fn marker_search_rejects_shadow_and_out_of_phase_decoys() {
    // Two decoys on the marker's epipolar line: a plus-shaped shadow (ambient light only: the old test took any pixel above the
    // background level as lit) and a lit plus without fringe (B = 0, offset kept, as
    // the marker itself) where the fringe phase is half a period away from the
    // marker's. The search must keep the true cross and the order it gives.
    let rig = Rig::default_synthetic();
    let scene = Scene::new(sphere()).noisy();
    let t = truth(&rig, &scene);
    let mut ims = render(&rig, &scene, &t, 0, 3);
    let w = rig.camera.width as usize;
    let m = rig.fringes[0].marker.clone().unwrap();
    let period = rig.fringes[0].period;
    let x = rig.camera.project(super::absolute::tests_support::marker_point(&rig, &sphere())).unwrap();
    let (cu, cv) = (x[0].round() as usize, x[1].round() as usize);
    // Out of phase: the pixel of the row, 40-80 px to the left, whose projector column
    // is farthest from mu modulo the period.
    let off = |i: usize| {
        let q = t.lit[cv * w + i].unwrap()[0];
        let d = (q - m.center[0]).rem_euclid(period);
        (d - period / 2.0).abs()
    };
    let fake = (cu - 80..=cu - 40).min_by(|&a, &b| off(a).total_cmp(&off(b))).unwrap();
    assert!(off(fake) < 1.5, "no out-of-phase pixel found");
    let ambient = (0.02 * rig.full_scale()).round() as u16;
    paint_plus(&mut ims, w, (cu + 60, cv), 12, 3, |v| v.iter_mut().for_each(|x| *x = ambient));
    paint_plus(&mut ims, w, (fake, cv), 12, 3, |v| {
        let mean = (v.iter().map(|&x| x as u32).sum::<u32>() as f64 / v.len() as f64).round() as u16;
        v.iter_mut().for_each(|x| *x = mean);
    });
    // The lit decoy is a candidate (its contrast passes) and only its phase gives it
    // away; the shadow is no candidate at all.
    let dec = Decoder::new(&rig, &DecodeConfig::default()).unwrap();
    let map = dec.set_phase(&refs(&ims), 0, 0).unwrap();
    let groups = spatial::unwrap_spatial(&map.phase, &map.mask, w, t.point.len() / w, &dec.cfg.spatial).unwrap();
    let search = dec.search[0].as_ref().unwrap();
    let hits = search.find(&map, &dec.cfg.marker);
    let decoy = hits.iter().find(|h| (h.camera_uv[0] - fake as f64).abs() < 2.0).expect("the lit decoy is a candidate");
    let (_, _, residual) = search.group_order(decoy, &map, &groups, &dec.cfg.marker).unwrap();
    assert!(residual.abs() > 2.0, "decoy residual {residual}");
    assert!(hits.iter().all(|h| (h.camera_uv[0] - (cu + 60) as f64).abs() > 4.0), "{hits:?}");
    // With it, the true cross and its order.
    let out = dec.decode(&refs(&ims), 0).unwrap();
    assert_eq!(out.stats.groups_marker, 1, "{:?}", out.stats);
    let hit = out.stats.marker.clone().unwrap();
    assert!((hit.camera_uv[0] - x[0]).abs() < 1.5 && (hit.camera_uv[1] - x[1]).abs() < 1.0, "{x:?} vs {hit:?}");
    assert!(hit.phase_residual.abs() < 0.3, "{hit:?}");
    let (rms, mx, n) = errors(&out.points, &sphere());
    assert!(n > 100_000 && rms <= 0.05 && mx < 1.0, "{n} points, rms {rms}, max {mx}");
}

#[test]
fn a_cross_whose_horizontal_arms_lie_in_shadow_is_found_from_a_hint_and_only_there() {
    // A shadow band over the horizontal arms (a nostril's, below the nose), clear of the
    // vertical arms' samples (from 0.35 half arms out): the search along
    // the epipolar line finds no cross, the search near the cross of another frame
    // finds it on its vertical arms and gives the same order; a hint far from it
    // invents none.
    let rig = Rig::default_synthetic();
    let scene = Scene::new(sphere()).noisy();
    let t = truth(&rig, &scene);
    let mut ims = render(&rig, &scene, &t, 0, 3);
    let w = rig.camera.width as usize;
    let dec = Decoder::new(&rig, &DecodeConfig::default()).unwrap();
    let clean = dec.decode(&refs(&ims), 0).unwrap();
    let hit = clean.stats.marker.clone().expect("the cross is found in the clean frame");
    assert!(!hit.from_hint);
    let (cu, cv) = (hit.camera_uv[0].round() as usize, hit.camera_uv[1].round() as usize);
    let reach = hit.radius.ceil() as usize + 4;
    let ambient = (0.02 * rig.full_scale()).round() as u16;
    for j in cv - 2..=cv + 2 {
        for i in cu - reach..=cu + reach {
            for im in ims.iter_mut() {
                im[j * w + i] = ambient;
            }
        }
    }
    let plain = dec.decode(&refs(&ims), 0).unwrap();
    assert!(plain.stats.marker.is_none(), "{:?}", plain.stats.marker);
    assert_eq!(plain.stats.groups_marker, 0);

    let hinted = dec.decode_hinted(&refs(&ims), 0, Some(hit.candidate_index())).unwrap();
    let h = hinted.stats.marker.clone().expect("found from the hint");
    assert!(h.from_hint);
    assert!(
        (h.camera_uv[0] - hit.camera_uv[0]).abs() < 1.5 && (h.camera_uv[1] - hit.camera_uv[1]).abs() < 1.0,
        "{h:?}"
    );
    assert!(h.phase_residual.abs() < 0.3, "{h:?}");
    let (rms, mx, n) = errors(&hinted.points, &sphere());
    assert!(n > 100_000 && rms <= 0.05 && mx < 1.0, "{n} points, rms {rms}, max {mx}");
    // With or without the shadow, the same order: the points outside the shadow agree.
    assert!((n as f64) > 0.99 * clean.points.len() as f64, "{n} of {}", clean.points.len());

    // A hint 60 pixels along the epipolar line from the cross: no vertical arm there.
    let search = dec.search[0].as_ref().unwrap();
    let far = (0..search.len())
        .find(|&c| {
            let (uv, _) = search.candidate(c);
            (uv[0] - hit.camera_uv[0]).abs() > 60.0 && (uv[0] - hit.camera_uv[0]).abs() < 62.0
        })
        .expect("a candidate 60 px away");
    let wrong = dec.decode_hinted(&refs(&ims), 0, Some(far)).unwrap();
    assert!(wrong.stats.marker.is_none(), "{:?}", wrong.stats.marker);
    assert!(wrong.points.is_empty(), "{} points without an order", wrong.points.len());
}

/// The temporal path decodes row by row when the coarsest set covers the projector
/// (`rows::decode_temporal`). Its points and counts must be those of the definition
/// through whole-frame maps: the N-step phase of every set, their masks combined, the
/// coarsest order, the hierarchy set by set, then triangulation in raster order. Three
/// sets (two refinement steps), noise, and a sliding window that starts mid-block (the
/// pattern rotation).
#[test]
fn the_row_by_row_temporal_decode_equals_the_whole_frame_definition() {
    use std::f64::consts::TAU;
    let mut rig = Rig::default_synthetic();
    rig.fringes = vec![
        FringeSet { period: 24.0, steps: 3, marker: None },
        FringeSet { period: 1100.0, steps: 4, marker: None },
        FringeSet { period: 120.0, steps: 3, marker: None },
    ];
    let scene = Scene::new(sphere()).noisy();
    let t = truth(&rig, &scene);
    let p = rig.patterns_per_block();
    // Images 2 .. 2 + P of a capture: a sliding window whose first image shows pattern 2.
    let mut capture = render(&rig, &scene, &t, 0, 2 * p);
    let first = 2;
    // Swap two steps of the 120-px set (patterns 7 and 8, at window positions 5 and 6)
    // over a rectangle: its phase there disagrees with the coarse prediction, so the
    // hierarchy has pixels to reject.
    for j in 200..260 {
        for i in 200..300 {
            let q = j * 512 + i;
            let (a, b) = (capture[first + 5][q], capture[first + 6][q]);
            capture[first + 5][q] = b;
            capture[first + 6][q] = a;
        }
    }
    let window = refs(&capture[first..first + p]);
    let cfg = DecodeConfig { unwrap: UnwrapMethod::Temporal, depth_range: [700.0, 1100.0], ..DecodeConfig::default() };
    let dec = Decoder::new(&rig, &cfg).unwrap();
    let out = dec.decode(&window, first).unwrap();

    // The definition. Sets by decreasing period: 1 (1100), 2 (120), 0 (24).
    let order_of_sets = [1usize, 2, 0];
    let maps: Vec<PhaseMap> = order_of_sets.iter().map(|&s| dec.set_phase(&window, first, s).unwrap()).collect();
    let n = 512 * 512;
    let mut mask: Vec<bool> = (0..n).map(|i| maps.iter().all(|m| m.mask[i])).collect();
    let valid = mask.iter().filter(|&&m| m).count();
    let period = |k: usize| rig.fringes[order_of_sets[k]].period;
    let mut order = temporal::coarsest_order(&maps[0].phase, &mask, period(0), rig.projector.width as f64).unwrap();
    for k in 1..3 {
        order = temporal::refine_order(
            &maps[k - 1].phase,
            &order,
            period(k - 1),
            &maps[k].phase,
            period(k),
            &mut mask,
            512,
            512,
            &cfg.temporal,
        )
        .unwrap();
    }
    let resolved = mask.iter().filter(|&&m| m).count();
    let fine = &maps[2];
    let mut expected = Points::default();
    for q in (0..n).filter(|&q| mask[q]) {
        let col = (fine.phase[q] as f64 + TAU * order[q] as f64) * period(2) / TAU;
        if !(-0.5..=rig.projector.width as f64 - 0.5).contains(&col) {
            continue;
        }
        let Some(x) = dec.triangulator().point(q, col) else { continue };
        if !(700.0..=1100.0).contains(&x[2]) {
            continue;
        }
        expected.u.push((q % 512) as u16);
        expected.v.push((q / 512) as u16);
        expected.x.push(x[0] as f32);
        expected.y.push(x[1] as f32);
        expected.z.push(x[2] as f32);
        expected.quality.push(fine.modulation[q]);
    }
    assert!(expected.len() > 100_000, "{} points: the scene should fill most of the image", expected.len());
    assert!(resolved < valid, "the noisy sphere's rim should fail the tolerance somewhere");
    assert!(expected.len() < resolved, "the depth range should reject some points");
    assert_eq!(out.stats.valid_pixels, valid);
    assert_eq!(out.stats.pixels_dropped, valid - resolved);
    assert_eq!(out.stats.pixels_rejected, resolved - expected.len());
    assert!(out.points == expected, "points differ from the definition");
}

/// The noisy sphere's first frame with the default decoder: its phase map, spatial
/// groups, marker search, the cross found and the config.
fn sphere_cross() -> (PhaseMap, Groups, MarkerSearch, MarkerHit, DecodeConfig) {
    let rig = Rig::default_synthetic();
    let ims = noisy_sphere_images(&rig, 3);
    let cfg = DecodeConfig::default();
    let dec = Decoder::new(&rig, &cfg).unwrap();
    let m = dec.set_phase(&refs(&ims), 0, 0).unwrap();
    let (w, h) = (rig.camera.width as usize, rig.camera.height as usize);
    let g = spatial::unwrap_spatial(&m.phase, &m.mask, w, h, &cfg.spatial).unwrap();
    let search = MarkerSearch::new(
        &rig.camera,
        &rig.projector,
        rig.fringes[0].marker.as_ref().unwrap(),
        rig.fringes[0].period,
        &cfg.marker,
    )
    .unwrap();
    let hit = search.find(&m, &cfg.marker).into_iter().next().expect("the cross is found");
    (m, g, search, hit, cfg)
}

/// The marker's group phase is read across the vertical arm's dark run; where the
/// pixels on one side within reach have no group (a cut line of the unwrapper, or a
/// dropped island, right beside the arm), it is extrapolated from the other side. With
/// every pixel right of the arm taken out of the groups, the order is the same and the
/// residual stays small.
#[test]
fn the_marker_phase_is_read_from_one_side_of_the_arm_when_the_other_has_no_group() {
    let (m, g, search, hit, cfg) = sphere_cross();
    let (w, h) = (g.width, g.height);
    let (label, order, residual) = search.group_order(&hit, &m, &g, &cfg.marker).expect("both sides");
    assert!(residual.abs() < 0.3, "residual {residual}");
    for side in [1.0, -1.0] {
        let mut one = g.clone();
        for p in 0..w * h {
            if side * ((p % w) as f64 - hit.camera_uv[0]) > 0.0 {
                one.label[p] = spatial::NO_GROUP;
            }
        }
        let (l, k, r) = search.group_order(&hit, &m, &one, &cfg.marker).expect("one side");
        assert_eq!((l, k), (label, order), "side {side}");
        assert!(r.abs() < 0.3, "side {side}: residual {r} (both sides {residual})");
    }
}

/// A cut line along the vertical arm (the spatial unwrapper's cut hysteresis can draw
/// one where the cross's own shading kinks the phase) leaves the surface in two
/// groups, one on each side, whose relative orders need not agree. The arm is one
/// projector column, so each side's group gets its own order from it: with the right
/// side relabelled as a new group whose relative order is 3 periods higher, both
/// groups come back, the right one 3 lower, each with a small residual.
#[test]
fn a_cut_along_the_arm_gives_each_side_s_group_its_own_order() {
    let (m, g, search, hit, cfg) = sphere_cross();
    let (w, h) = (g.width, g.height);
    let (label, order, _) = search.group_order(&hit, &m, &g, &cfg.marker).expect("uncut");
    let mut cut = g.clone();
    let new = cut.sizes.len() as u32;
    cut.sizes.push(0);
    for p in 0..w * h {
        if cut.label[p] == label && (p % w) as f64 > hit.camera_uv[0] {
            cut.label[p] = new;
            cut.order[p] += 3;
            cut.sizes[label as usize] -= 1;
            cut.sizes[new as usize] += 1;
        }
    }
    let mut orders = search.group_orders(&hit, &m, &cut, &cfg.marker);
    orders.sort_by_key(|o| o.0);
    assert_eq!(orders.len(), 2, "{orders:?}");
    assert_eq!((orders[0].0, orders[0].1), (label, order), "{orders:?}");
    assert_eq!((orders[1].0, orders[1].1), (new, order - 3), "{orders:?}");
    for (l, _, r) in &orders {
        assert!(r.abs() < 0.3, "group {l}: residual {r}");
    }
}

/// The noisy sphere moving by `step` mm per camera image, centred at (0, 0, 820) at
/// image `mid`.
fn moving_sphere(step: [f64; 3], mid: usize) -> impl Fn(usize) -> Surface {
    move |i: usize| {
        let t = i as f64 - mid as f64;
        Surface::Sphere { c: [step[0] * t, step[1] * t, 820.0 + step[2] * t], r: 140.0 }
    }
}

/// The first `count` images of a scene whose surface at image `i` is `at(i)`, each
/// image rendered at its own instant.
fn moving_images(rig: &Rig, count: usize, at: &dyn Fn(usize) -> Surface) -> Vec<Vec<u16>> {
    (0..count)
        .map(|i| {
            let scene = Scene::new(at(i)).noisy();
            render(rig, &scene, &truth(rig, &scene), i, 1).pop().unwrap()
        })
        .collect()
}

/// The first `count` images of the noisy sphere moving sideways (+x) by `step` mm per
/// camera image, and the sphere at image `mid`.
fn moving_sphere_images(rig: &Rig, count: usize, step: f64, mid: usize) -> (Vec<Vec<u16>>, Surface) {
    let at = moving_sphere([step, 0.0, 0.0], mid);
    (moving_images(rig, count, &at), at(mid))
}

#[test]
fn the_points_instant_is_the_middle_of_the_set_they_are_triangulated_from() {
    // Which image the points stand for, for block and sliding windows.
    let two = two_set_rig();
    let mut coarse_first = two_set_rig();
    coarse_first.fringes.reverse();
    let temporal = DecodeConfig { unwrap: UnwrapMethod::Temporal, ..DecodeConfig::default() };
    let instant = |rig: &Rig, cfg: &DecodeConfig, s: usize| Decoder::new(rig, cfg).unwrap().instant_image(s);
    assert_eq!(instant(&Rig::default_synthetic(), &DecodeConfig::default(), 30), 31);
    assert_eq!(instant(&two, &temporal, 0), 1, "fine set first: its images 0-2");
    assert_eq!(instant(&two, &temporal, 12), 13);
    assert_eq!(instant(&coarse_first, &temporal, 6), 10, "fine set last: its images 9-11");
    // A sliding window from image 1 holds the fine set's steps 1, 2 at images 1, 2 and
    // step 0 at image 6.
    assert_eq!(instant(&two, &temporal, 1), 2);

    // A sphere receding at 1 mm per image (120 mm/s): the decoded depth is the fine
    // set's, so the points lie on the sphere of image 1, not of the window's middle
    // (image 2), and not of the coarse set's (image 4).
    let at = moving_sphere([0.0, 0.0, 1.0], 0);
    let ims = moving_images(&two, 6, &at);
    let out = Decoder::new(&two, &temporal).unwrap().decode(&refs(&ims), 0).unwrap();
    let rms_at = |i: usize| errors(&out.points, &at(i)).0;
    let (r1, r2) = (rms_at(1), rms_at(2));
    eprintln!("rms against the sphere at image 0..5: {:?}", (0..6).map(rms_at).collect::<Vec<_>>());
    assert!(r1 < 0.6 * r2 && r1 < rms_at(0) && r1 < rms_at(4), "image 1 {r1}, image 2 {r2}");
}

/// Points over 1 mm from `s`.
fn over_1mm(points: &Points, s: &Surface) -> usize {
    (0..points.len())
        .filter(|&i| s.distance([points.x[i] as f64, points.y[i] as f64, points.z[i] as f64]) > 1.0)
        .count()
}

#[test]
fn pixels_the_moving_rim_crosses_between_steps_are_masked() {
    // A head turning fast: 0.5 mm per image (60 mm/s at 120 images/s). Rim pixels see
    // the sphere in some steps and the background in others; their fitted phase is no
    // surface's. The mask's max_gamma (one set) and max_offset_change (between sets)
    // take them out, at a small cost in points.
    let off = MaskParams { max_gamma: 1e9, max_offset_change: 1e9, ..MaskParams::default() };
    for (rig, unwrap, count) in
        [(Rig::default_synthetic(), UnwrapMethod::Spatial, 3), (two_set_rig(), UnwrapMethod::Temporal, 6)]
    {
        let (ims, s) = moving_sphere_images(&rig, count, 0.5, (count - 1) / 2);
        let run = |mask: &MaskParams| {
            let cfg = DecodeConfig { unwrap, mask: mask.clone(), ..DecodeConfig::default() };
            Decoder::new(&rig, &cfg).unwrap().decode(&refs(&ims), 0).unwrap().points
        };
        let (with, without) = (run(&MaskParams::default()), run(&off));
        let (bad_with, bad_without) = (over_1mm(&with, &s), over_1mm(&without, &s));
        eprintln!(
            "{unwrap:?}: over 1 mm {bad_with} of {} with the tests, {bad_without} of {} without",
            with.len(),
            without.len()
        );
        assert!(bad_without >= 20, "{unwrap:?}: the scene should have mixed rim pixels ({bad_without})");
        assert!(bad_with * 10 <= bad_without, "{unwrap:?}: {bad_with} vs {bad_without}");
        assert!(with.len() as f64 >= 0.99 * without.len() as f64, "{} vs {}", with.len(), without.len());
        if unwrap == UnwrapMethod::Temporal {
            // Between sets the offset test does the work here; max_gamma alone leaves more.
            let gamma_only = over_1mm(&run(&MaskParams { max_offset_change: 1e9, ..MaskParams::default() }), &s);
            let offset_only = over_1mm(&run(&MaskParams { max_gamma: 1e9, ..MaskParams::default() }), &s);
            eprintln!(
                "temporal: over 1 mm with max_gamma alone {gamma_only}, with max_offset_change alone {offset_only}"
            );
            assert!(bad_with <= offset_only && bad_with * 4 < gamma_only, "{bad_with} {gamma_only} {offset_only}");
        }
    }
}

/// RMS over the points of the sphere's interior (rim pixels, which the moving edge
/// crosses, are the mask's business: previous test).
fn interior_rms(points: &Points, s: &Surface) -> f64 {
    let Surface::Sphere { c, r } = *s else { unreachable!() };
    let mut sum = 0.0;
    let mut n = 0usize;
    for i in 0..points.len() {
        let x = [points.x[i] as f64, points.y[i] as f64, points.z[i] as f64];
        // Within 0.8 r of the centre as seen along the optical axis.
        if (x[0] - c[0]).hypot(x[1] - c[1]) < 0.8 * r {
            let e = s.distance(x);
            sum += e * e;
            n += 1;
        }
    }
    (sum / n.max(1) as f64).sqrt()
}

#[test]
fn motion_compensation_takes_out_the_ripple_of_a_moving_surface() {
    // The sphere moving at 0.1 mm per image sideways and 0.15 mm per image away (14 and
    // 18 mm/s at 120 images/s), default noise. The middle window is decoded with the
    // phase velocity from the windows P images before and after it; its points are
    // compared with the sphere at the window's instant.
    for (rig, unwrap) in [(Rig::default_synthetic(), UnwrapMethod::Spatial), (two_set_rig(), UnwrapMethod::Temporal)] {
        let cfg = DecodeConfig { unwrap, ..DecodeConfig::default() };
        let dec = Decoder::new(&rig, &cfg).unwrap();
        let p = dec.patterns();
        let at = moving_sphere([0.1, 0.0, 0.15], 0);
        let ims = moving_images(&rig, 3 * p + 1, &at);
        let window = |s: usize| refs(&ims[s..s + p]);
        // A block window, then a sliding one whose steps are rotated.
        for s in [p, p + 1] {
            let truth_now = at(dec.instant_image(s));
            let rate = dec.phase_rate((&window(s - p), s - p), (&window(s + p), s + p)).unwrap();
            let moving = rate.iter().filter(|&&r| r != 0.0).count();
            let plain = dec.decode(&window(s), s).unwrap();
            let fixed = dec.decode_with(&window(s), s, None, Some(&rate)).unwrap();
            let (rp, rf) = (interior_rms(&plain.points, &truth_now), interior_rms(&fixed.points, &truth_now));
            // The same sphere, still, for the noise floor.
            let still = {
                let scene = Scene::new(truth_now).noisy();
                let t = truth(&rig, &scene);
                let ims: Vec<Vec<u16>> = (s..s + p).map(|i| render(&rig, &scene, &t, i, 1).pop().unwrap()).collect();
                interior_rms(&dec.decode(&refs(&ims), s).unwrap().points, &truth_now)
            };
            eprintln!("{unwrap:?} window at {s}: rms plain {rp:.4}, compensated {rf:.4}, still {still:.4} mm; {moving} pixels with a rate");
            assert!(moving > plain.points.len() / 2, "{moving} of {} pixels got a rate", plain.points.len());
            assert!(rp > 2.0 * still, "{unwrap:?} at {s}: the motion should show ({rp} vs still {still})");
            // At least 90% of what the motion adds over the still floor is taken out.
            // The velocity is taken as constant over the window: where a set's steps are
            // spread over the window (two sets, sliding, window at 7: steps at images 12,
            // 7, 8) the phase's acceleration over those 5 images is what remains (0.034
            // against 0.025 mm when measured; plain 0.198). Contiguous steps reach the
            // floor (0.0256 against 0.0253).
            assert!(rf - still <= 0.1 * (rp - still), "{unwrap:?} at {s}: compensated {rf}, plain {rp}, still {still}");
            assert!(fixed.points.len() >= plain.points.len() * 99 / 100);
            assert!(all_finite(&fixed.points));
        }
    }
}

#[test]
fn a_phase_rate_of_the_wrong_size_or_order_is_an_error() {
    let rig = Rig::default_synthetic();
    let dec = Decoder::new(&rig, &DecodeConfig::default()).unwrap();
    let ims = noisy_sphere_images(&rig, 6);
    let (a, b) = (refs(&ims[0..3]), refs(&ims[3..6]));
    let short = vec![0.0f32; 10];
    assert!(matches!(dec.decode_with(&a, 0, None, Some(&short)), Err(DecodeError::RasterSize { .. })));
    assert!(matches!(dec.phase_rate((&b, 3), (&a, 0)), Err(DecodeError::BadConfig(_))));
    // With compensation off there is no rate to ask for, and a rate changes nothing.
    let off = Decoder::new(&rig, &DecodeConfig { max_phase_rate: 0.0, ..DecodeConfig::default() }).unwrap();
    assert!(matches!(off.phase_rate((&a, 0), (&b, 3)), Err(DecodeError::BadConfig(_))));
    let some = vec![0.05f32; 512 * 512];
    assert_eq!(off.decode_with(&a, 0, None, Some(&some)).unwrap(), off.decode(&a, 0).unwrap());
    assert!(Decoder::new(&rig, &DecodeConfig { max_phase_rate: f32::NAN, ..DecodeConfig::default() }).is_err());
    // Still images give a rate of (nearly) zero everywhere.
    let r = dec.phase_rate((&a, 0), (&b, 3)).unwrap();
    assert!(r.iter().all(|x| x.abs() < 0.05), "max {}", r.iter().fold(0f32, |m, x| m.max(x.abs())));
}

/// The compensated phase (for diagnostics) at zero phase rate is the plain N-step
/// phase, up to the table's rounding; a rate raster of the wrong size is an error.
#[test]
fn the_compensated_phase_at_zero_rate_is_the_plain_phase() {
    let rig = Rig::default_synthetic();
    let ims = noisy_sphere_images(&rig, 3);
    let dec = Decoder::new(&rig, &DecodeConfig::default()).unwrap();
    let n = (rig.camera.width * rig.camera.height) as usize;
    let plain = dec.set_phase(&refs(&ims), 0, 0).unwrap();
    let comp = dec.compensated_phase(&refs(&ims), 0, &vec![0.0; n]).unwrap();
    assert_eq!(plain.mask, comp.mask);
    let valid = plain.mask.iter().filter(|&&b| b).count();
    assert!(valid > 100_000, "{valid} valid pixels");
    let worst = (0..n)
        .filter(|&i| plain.mask[i])
        .map(|i| {
            let d = (comp.phase[i] - plain.phase[i]) as f64;
            (d - std::f64::consts::TAU * (d / std::f64::consts::TAU).round()).abs()
        })
        .fold(0.0, f64::max);
    assert!(worst < 1e-4, "largest difference {worst} rad");
    assert!(dec.compensated_phase(&refs(&ims), 0, &vec![0.0; n - 1]).is_err());
}

/// Which groups a cross places: the first (most rows) when its residual is within the
/// bound, and the others whose residual is within it too and within half of it from
/// the first's; nothing when the first fails, whatever the others.
#[test]
fn the_cross_places_the_groups_whose_residual_agrees_with_the_first_s() {
    let max = 0.6;
    assert_eq!(absolute::placed_groups(&[], max), vec![]);
    // acquire.toml, s2 frame 15 (both placed).
    assert_eq!(absolute::placed_groups(&[(4, 22, -0.069), (0, 20, -0.157)], max), vec![(4, 22), (0, 20)]);
    // Within the bound, but 0.5 rad from the first's: another surface's phase.
    assert_eq!(absolute::placed_groups(&[(0, 20, -0.1), (3, 18, 0.4), (5, 7, -0.35)], max), vec![(0, 20), (5, 7)]);
    // Over the bound, though close to the first's.
    assert_eq!(absolute::placed_groups(&[(0, 20, 0.55), (3, 18, 0.65)], max), vec![(0, 20)]);
    // The first fails: nothing, even where another would pass.
    assert_eq!(absolute::placed_groups(&[(0, 20, 0.7), (3, 18, 0.1)], max), vec![]);
    assert_eq!(absolute::placed_groups(&[(0, 20, f64::NAN), (3, 18, 0.1)], max), vec![]);
}

/// The SIMD cap is per thread, defaults to the widest build, and is restored when the
/// capped closure returns or panics; the builds a test compares are those the CPU has.
#[test]
fn the_simd_cap_is_restored_after_the_capped_call_even_on_panic() {
    use super::simd::{cap, detected, vector_levels, with_cap, Level};
    assert_eq!(cap(), Level::Avx512);
    assert_eq!(with_cap(Level::Portable, cap), Level::Portable);
    assert_eq!(cap(), Level::Avx512);
    let r = std::panic::catch_unwind(|| with_cap(Level::Avx2, || panic!("inside the capped call")));
    assert!(r.is_err());
    assert_eq!(cap(), Level::Avx512);
    // Another thread is not capped.
    with_cap(Level::Portable, || assert_eq!(std::thread::spawn(cap).join().unwrap(), Level::Avx512));
    let levels = vector_levels();
    assert!(levels.iter().all(|&l| l > Level::Portable && l <= detected()));
    assert_eq!(levels.last().copied().unwrap_or(Level::Portable), detected());
}
