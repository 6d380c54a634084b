use super::font::{draw_text, glyph, text_width};
use super::*;
use nalgebra::Vector3;

/// A UV sphere of radius `r` centred at `c`.
pub(crate) fn sphere(c: [f32; 3], r: f32, nu: usize, nv: usize) -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
    let mut p = vec![[c[0], c[1], c[2] - r]];
    for j in 1..nv {
        let th = std::f32::consts::PI * j as f32 / nv as f32;
        for i in 0..nu {
            let ph = 2.0 * std::f32::consts::PI * i as f32 / nu as f32;
            p.push([c[0] + r * th.sin() * ph.cos(), c[1] + r * th.sin() * ph.sin(), c[2] - r * th.cos()]);
        }
    }
    p.push([c[0], c[1], c[2] + r]);
    let last = (p.len() - 1) as u32;
    let ring = |j: usize, i: usize| (1 + (j - 1) * nu + i % nu) as u32;
    let mut t = Vec::new();
    for i in 0..nu {
        t.push([0, ring(1, i + 1), ring(1, i)]);
        t.push([last, ring(nv - 1, i), ring(nv - 1, i + 1)]);
    }
    for j in 1..nv - 1 {
        for i in 0..nu {
            t.push([ring(j, i), ring(j, i + 1), ring(j + 1, i)]);
            t.push([ring(j, i + 1), ring(j + 1, i + 1), ring(j + 1, i)]);
        }
    }
    (p, t)
}

fn quad(z: f32, half: f32) -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
    (vec![[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]], vec![[0, 1, 2], [0, 2, 3]])
}

fn cam(f: f64, w: u32, h: u32) -> Camera {
    Camera::Perspective { fx: f, fy: f, cx: (w as f64 - 1.0) / 2.0, cy: (h as f64 - 1.0) / 2.0, pose: Pose::default() }
}

#[test]
fn sphere_silhouette_area_and_centre_depth() {
    let (w, h) = (128, 128);
    let (p, t) = sphere([0.0, 0.0, 500.0], 60.0, 96, 48);
    let f = 400.0;
    let params = RenderParams { width: w, height: h, supersample: 4, ..Default::default() };
    let out = render(&p, &t, None, None, &cam(f, w, h), &params).unwrap();
    // The exact silhouette of a sphere under perspective is an ellipse; centred on the
    // axis it is a circle of radius f r / sqrt(d^2 - r^2).
    let (d, r) = (500.0f64, 60.0f64);
    let rad = f * r / (d * d - r * r).sqrt();
    let area: f64 = out.coverage.iter().map(|&c| c as f64).sum();
    let want = std::f64::consts::PI * rad * rad;
    // Tolerance: tessellation (inscribed polygon, 96 segments) plus about a pixel of
    // perimeter.
    let tess = want * (1.0 - (std::f64::consts::PI / 96.0).cos()) * 2.0;
    assert!((area - want).abs() < tess + 2.0 * std::f64::consts::PI * rad * 0.1, "area {area} vs {want}");
    assert!(area < want + 1.0);
    // Depth at the centre pixel is the near pole, 500 - 60, within the facet sag.
    let c = out.depth[64 * w as usize + 64].unwrap();
    assert!((c as f64 - 440.0).abs() < 0.5, "centre depth {c}");
    assert!(out.depth[0].is_none() && out.coverage[0] == 0.0);
    assert_eq!(out.image.get(0, 0), Some([255, 255, 255]));
}

#[test]
fn orthographic_plane_depth_and_fit() {
    let (p, t) = quad(300.0, 50.0);
    let camera = Camera::orthographic_fit(&p, Pose::default(), 100, 100, 0.1).unwrap();
    let params = RenderParams { width: 100, height: 100, supersample: 2, ..Default::default() };
    let out = render(&p, &t, None, None, &camera, &params).unwrap();
    // The quad fills 80% of each side: 80 x 80 pixels.
    let area: f32 = out.coverage.iter().sum();
    assert!((area - 6400.0).abs() < 1.0, "area {area}");
    assert!(out.depth.iter().flatten().all(|&z| (z - 300.0).abs() < 1e-4));
    assert!(out.coverage[5 * 100 + 5] == 0.0 && out.coverage[50 * 100 + 50] == 1.0);
}

#[test]
fn nearer_surface_occludes_regardless_of_order() {
    let (mut p, mut t) = quad(400.0, 30.0);
    let (p2, t2) = quad(200.0, 10.0);
    let off = p.len() as u32;
    p.extend(p2);
    t.extend(t2.iter().map(|tr| tr.map(|i| i + off)));
    let colors: Vec<[u8; 3]> = (0..p.len()).map(|i| if i < 4 { [255, 0, 0] } else { [0, 0, 255] }).collect();
    let params = RenderParams {
        width: 64,
        height: 64,
        supersample: 1,
        ambient: 1.0,
        diffuse: 0.0,
        specular: 0.0,
        ..Default::default()
    };
    let camera = cam(300.0, 64, 64);
    let a = render(&p, &t, None, Some(&colors), &camera, &params).unwrap();
    let mut tr = t.clone();
    tr.reverse();
    let b = render(&p, &tr, None, Some(&colors), &camera, &params).unwrap();
    for out in [&a, &b] {
        let c = out.image.get(32, 32).unwrap();
        assert!(c[2] > 200 && c[0] < 30, "centre shows the near blue quad: {c:?}");
        assert!((out.depth[32 * 64 + 32].unwrap() - 200.0).abs() < 1e-3);
        let e = out.image.get(32, 12).unwrap();
        assert!(e[0] > 200 && e[2] < 30, "border shows the far red quad: {e:?}");
    }
}

#[test]
fn shading_decreases_with_light_angle() {
    let (p, t) = quad(300.0, 100.0);
    let camera = cam(200.0, 16, 16);
    let mut last = 256.0;
    for deg in [0.0f64, 15.0, 30.0, 45.0, 60.0, 75.0] {
        let a = deg.to_radians();
        let params = RenderParams {
            width: 16,
            height: 16,
            supersample: 1,
            light_dir: [a.sin(), 0.0, -a.cos()],
            ..Default::default()
        };
        let out = render(&p, &t, None, None, &camera, &params).unwrap();
        let v = out.image.get(8, 8).unwrap()[0] as f64;
        assert!(v < last, "brightness {v} at {deg} deg not below {last}");
        last = v;
    }
}

/// Mean absolute difference of a rendered edge from the analytic coverage.
fn edge_error(ss: u32) -> f64 {
    // A half-plane quad with a slanted edge through the image.
    let p = vec![[-1000.0, -1000.0, 100.0], [13.7, -1000.0, 100.0], [-13.7, 1000.0, 100.0], [-1000.0, 1000.0, 100.0]];
    let t = vec![[0, 1, 2], [0, 2, 3]];
    let camera = Camera::Orthographic { scale: 1.0, cx: 31.5, cy: 31.5, pose: Pose::default() };
    let params = RenderParams { width: 64, height: 64, supersample: ss, ..Default::default() };
    let out = render(&p, &t, None, None, &camera, &params).unwrap();
    // Edge: x = -13.7 * y / 1000 + 0 (through the centre); pixel (i, j) covers
    // [i - 31.5 - 0.5, ...] in mesh units. Exact coverage by 1-D integration.
    let mut err = 0.0;
    for j in 0..64 {
        for i in 0..64 {
            let mut cov = 0.0;
            let k = 64;
            for a in 0..k {
                let y = j as f64 - 31.5 - 0.5 + (a as f64 + 0.5) / k as f64;
                let xe = -0.0137 * y + 31.5;
                cov += (xe - (i as f64 - 0.5)).clamp(0.0, 1.0) / k as f64;
            }
            err += (out.coverage[j * 64 + i] as f64 - cov).abs();
        }
    }
    err / 64.0
}

#[test]
fn supersampling_smooths_edges() {
    let (e1, e2, e4) = (edge_error(1), edge_error(2), edge_error(4));
    assert!(e2 < e1 && e4 < e2, "errors {e1} {e2} {e4}");
    assert!(e4 < 0.5 * e1, "4x4 supersampling should at least halve the edge error");
}

#[test]
fn deterministic_across_thread_counts() {
    let (p, t) = sphere([5.0, -3.0, 400.0], 50.0, 40, 20);
    let params = RenderParams { width: 96, height: 80, band_rows: 3, ..Default::default() };
    let camera = cam(300.0, 96, 80);
    let run = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
            .install(|| render(&p, &t, None, None, &camera, &params).unwrap())
    };
    assert_eq!(run(1), run(3));
}

#[test]
fn texture_sampling_matches_projection() {
    // A texture whose colour encodes the pixel coordinate; vertices on integer pixels
    // must get exactly that pixel's colour, and half-way points the average.
    let mut tex = Rgb8Image::new(32, 16, [0, 0, 0]);
    for y in 0..16 {
        for x in 0..32 {
            tex.put(x, y, [(x * 8) as u8, (y * 16) as u8, 7]);
        }
    }
    let camera = Camera::Perspective { fx: 100.0, fy: 100.0, cx: 10.0, cy: 5.0, pose: Pose::default() };
    // u = 100 x / z + 10: x = 0.05 z gives u = 15; x = 0.055 z gives u = 15.5.
    let pts = [[0.05 * 200.0, 0.02 * 200.0, 200.0], [0.055 * 200.0, 0.0, 200.0], [10.0, 0.0, -5.0], [1e4, 0.0, 1.0]];
    let c = sample_texture_at_projection(&tex, &camera, &pts, [1, 2, 3]).unwrap();
    assert_eq!(c[0], [120, 112, 7]);
    assert_eq!(c[1], [124, 80, 7]);
    assert_eq!(c[2], [1, 2, 3]);
    assert_eq!(c[3], [1, 2, 3]);
}

#[test]
fn orbit_pose_keeps_centre() {
    let pose = Pose::orbit([1.0, 2.0, 300.0], 30.0, -10.0);
    let q = pose.apply([1.0, 2.0, 300.0]);
    assert!((q - Vector3::new(1.0, 2.0, 300.0)).norm() < 1e-9);
}

#[test]
fn bad_render_input_is_an_error() {
    let (p, t) = quad(100.0, 1.0);
    let camera = cam(100.0, 8, 8);
    let ok = RenderParams { width: 8, height: 8, ..Default::default() };
    assert!(render(&p, &[[0, 1, 9]], None, None, &camera, &ok).is_err());
    assert!(render(&p, &t, None, Some(&[[0, 0, 0]]), &camera, &ok).is_err());
    assert!(render(&p, &t, None, None, &camera, &RenderParams { supersample: 0, ..ok.clone() }).is_err());
    assert!(render(&p, &t, None, None, &camera, &RenderParams { light_dir: [0.0; 3], ..ok.clone() }).is_err());
    let bad_cam = Camera::Perspective { fx: f64::NAN, fy: 1.0, cx: 0.0, cy: 0.0, pose: Pose::default() };
    assert!(render(&p, &t, None, None, &bad_cam, &ok).is_err());
    // A mesh behind the camera renders as background, not an error.
    let behind = render(&quad(-100.0, 1.0).0, &t, None, None, &camera, &ok).unwrap();
    assert!(behind.coverage.iter().all(|&c| c == 0.0));
}

#[test]
fn font_has_every_printable_glyph_and_they_differ() {
    let mut seen = std::collections::HashSet::new();
    for code in 32u8..=126 {
        let g = glyph(code as char);
        let ink: u32 = g.iter().map(|r| r.count_ones()).sum();
        if code == b' ' {
            assert_eq!(ink, 0);
        } else {
            assert!(ink > 0, "glyph {:?} is empty", code as char);
            assert!(g.iter().all(|r| *r < 32));
        }
        assert!(seen.insert(g), "glyph {:?} duplicates another", code as char);
        // Rendering puts exactly `ink` pixels (scale 1) or 4 * ink (scale 2).
        for s in [1u32, 2] {
            let mut img = Rgb8Image::new(12, 16, [255, 255, 255]);
            draw_text(&mut img, 1, 1, &(code as char).to_string(), s, [0, 0, 0]);
            let dark = img.data.chunks(3).filter(|c| c[0] == 0).count() as u32;
            assert_eq!(dark, ink * s * s);
        }
    }
    assert_eq!(glyph('\u{e9}'), glyph('?'));
    assert_eq!(text_width("abc", 2), (3 * 6 - 1) * 2);
}

#[test]
fn contact_sheet_layout_and_png_round_trip() {
    let tiles: Vec<Rgb8Image> = (0..5).map(|i| Rgb8Image::new(20, 10, [i * 40, 100, 200])).collect();
    let params = SheetParams {
        title: Some("Fig. 7".into()),
        row_labels: vec!["a=0".into(), "a=1".into()],
        col_labels: vec!["t0".into(), "t1".into(), "t2".into()],
        ..Default::default()
    };
    let sheet = contact_sheet(&tiles, 2, 3, &params).unwrap();
    // Every tile's colour appears, blank cell is background, and text is drawn.
    for i in 0..5u8 {
        let c = [i * 40, 100, 200];
        assert!(sheet.data.chunks(3).filter(|p| *p == c).count() >= 200);
    }
    assert!(sheet.data.chunks(3).any(|p| p == [0, 0, 0]));
    assert!(contact_sheet(&tiles, 1, 3, &params).is_err());
    let png = encode_png(&sheet).unwrap();
    let back = image::load_from_memory_with_format(&png, image::ImageFormat::Png).unwrap().to_rgb8();
    assert_eq!((back.width(), back.height()), (sheet.width, sheet.height));
    assert_eq!(back.into_raw(), sheet.data);
}

#[test]
fn light_direction_convention() {
    // light_dir points from the surface towards the light, in the camera frame (x right,
    // y down): (-1, -1, -1) lights the upper left of a sphere.
    let (p, t) = sphere([0.0, 0.0, 500.0], 60.0, 64, 32);
    let params =
        RenderParams { width: 64, height: 64, light_dir: [-1.0, -1.0, -1.0], specular: 0.0, ..Default::default() };
    let out = render(&p, &t, None, None, &cam(400.0, 64, 64), &params).unwrap();
    let ul = out.image.get(20, 20).unwrap()[0];
    let lr = out.image.get(43, 43).unwrap()[0];
    assert!(ul > lr + 30, "upper left {ul} should be brighter than lower right {lr}");
}

#[test]
fn fit_all_frames_uses_the_union() {
    let (a, _) = quad(100.0, 10.0);
    let (b, _) = quad(100.0, 30.0);
    let one = Camera::orthographic_fit(&b, Pose::default(), 64, 64, 0.0).unwrap();
    let all = Camera::orthographic_fit_all(&[&a, &b], Pose::default(), 64, 64, 0.0).unwrap();
    assert_eq!(one, all);
    let p = all.project([30.0, 30.0, 100.0]).unwrap();
    assert!((p[0] - 63.5).abs() < 1e-9 && (p[1] - 63.5).abs() < 1e-9);
    assert!(Camera::orthographic_fit_all(&[&[]], Pose::default(), 64, 64, 0.0).is_err());
}

#[test]
fn render_tiles_matches_single_renders() {
    let (p0, t) = sphere([0.0, 0.0, 400.0], 40.0, 24, 12);
    let p1: Vec<[f32; 3]> = p0.iter().map(|v| [v[0] + 10.0, v[1], v[2]]).collect();
    let camera = Camera::orthographic_fit_all(&[&p0, &p1], Pose::default(), 40, 30, 0.05).unwrap();
    let params = RenderParams { width: 40, height: 30, ..Default::default() };
    let tiles = render_tiles(&[&p0, &p1], &t, None, &camera, &params).unwrap();
    assert_eq!(tiles[1], render(&p1, &t, None, None, &camera, &params).unwrap().image);
    assert_ne!(tiles[0], tiles[1]);
    let bad: Vec<[u8; 3]> = vec![[0, 0, 0]; 3];
    assert!(render_tiles(&[&p0], &t, Some(&[&bad[..]]), &camera, &params).is_err());
}
