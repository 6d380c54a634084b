use super::*;
use crate::rig::Rig;

/// Closed latitude-longitude sphere mesh.
pub(crate) fn uv_sphere(center: [f64; 3], r: f64, nlat: usize, nlon: usize) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
    let mut v = vec![[center[0], center[1] - r, center[2]]];
    for i in 1..nlat {
        let th = std::f64::consts::PI * i as f64 / nlat as f64;
        for j in 0..nlon {
            let ph = std::f64::consts::TAU * j as f64 / nlon as f64;
            v.push([
                center[0] + r * th.sin() * ph.cos(),
                center[1] - r * th.cos(),
                center[2] + r * th.sin() * ph.sin(),
            ]);
        }
    }
    v.push([center[0], center[1] + r, center[2]]);
    let last = (v.len() - 1) as u32;
    let idx = |i: usize, j: usize| (1 + (i - 1) * nlon + (j % nlon)) as u32;
    let mut f = Vec::new();
    for j in 0..nlon {
        f.push([0, idx(1, j), idx(1, j + 1)]);
        f.push([last, idx(nlat - 1, j + 1), idx(nlat - 1, j)]);
    }
    for i in 1..nlat - 1 {
        for j in 0..nlon {
            f.push([idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)]);
            f.push([idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]);
        }
    }
    (v, f)
}

/// Axis-aligned square (two triangles) at depth z.
fn square(cx: f64, cy: f64, half: f64, z: f64, v: &mut Vec<[f64; 3]>, f: &mut Vec<[u32; 3]>) {
    let b = v.len() as u32;
    v.extend([
        [cx - half, cy - half, z],
        [cx + half, cy - half, z],
        [cx + half, cy + half, z],
        [cx - half, cy + half, z],
    ]);
    f.push([b, b + 1, b + 2]);
    f.push([b, b + 2, b + 3]);
}

fn count(gb: &GeometryBuffer, s: PixelState) -> usize {
    gb.state.iter().filter(|&&x| x == s).count()
}

#[test]
fn plane_trace_hits_the_plane_everywhere() {
    let rig = Rig::default_synthetic();
    let r = Renderer::new(&rig).unwrap();
    let plane = Plane { point: [0.0, 0.0, 700.0], normal: [0.0, 0.0, -1.0], albedo: 0.8 };
    let gb = r.trace_surface(&plane);
    assert_eq!(count(&gb, PixelState::Background), 0);
    for (i, p) in gb.point.iter().enumerate() {
        assert!((p[2] - 700.0).abs() < 1e-9);
        let uv = rig.camera.project(*p).unwrap();
        let (x, y) = ((i % 512) as f64, (i / 512) as f64);
        assert!((uv[0] - x).abs() < 1e-8 && (uv[1] - y).abs() < 1e-8);
        if gb.state[i] == PixelState::Lit {
            let q = rig.projector.project(*p).unwrap();
            assert!((q[0] - gb.proj_uv[i][0]).abs() < 1e-9);
        }
    }
    // The projector covers the camera's width but not the top and bottom rows fully
    // (244 of 260 mm): most pixels are lit, some rows at the top and bottom are not.
    let lit = count(&gb, PixelState::Lit);
    assert!(lit > 512 * 400 && lit < 512 * 512, "lit {lit}");
}

#[test]
fn mesh_raster_agrees_with_ray_cast_reference() {
    // The default rig with a 256 x 256 camera of the same field, to keep the brute-force
    // reference fast.
    let mut rig = Rig::default_synthetic();
    rig.camera.width = 256;
    rig.camera.height = 256;
    rig.camera.fx /= 2.0;
    rig.camera.fy /= 2.0;
    rig.camera.cx = 127.5;
    rig.camera.cy = 127.5;
    let r = Renderer::new(&rig).unwrap();
    // A sphere in front of a backdrop square: self-occlusion, cast shadows, silhouettes.
    let (mut v, mut f) = uv_sphere([-10.0, 5.0, 650.0], 60.0, 12, 24);
    square(0.0, 0.0, 120.0, 780.0, &mut v, &mut f);
    let albedo: Vec<f32> = (0..v.len()).map(|i| 0.3 + 0.6 * ((i * 7) % 10) as f32 / 10.0).collect();
    let scene = MeshScene { vertices: &v, faces: &f, albedo: &albedo, rgb: None };
    let fast = r.trace_mesh(&scene).unwrap();
    let slow = r.trace_surface(&MeshSurface::new(scene).unwrap());
    let n = fast.state.len();
    let mut differ = 0;
    for i in 0..n {
        if fast.state[i] != slow.state[i] {
            differ += 1;
            continue;
        }
        if fast.state[i] != PixelState::Background {
            let (a, b) = (fast.point[i], slow.point[i]);
            let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
            // Either the same surface point, or (rarely, at silhouettes) another one.
            if d > 1e-6 {
                differ += 1;
            } else {
                assert!((fast.albedo[i] - slow.albedo[i]).abs() < 1e-5);
            }
        }
    }
    // Both see a cast shadow of the sphere on the backdrop.
    assert!(count(&slow, PixelState::Unlit) > 1000, "{}", count(&slow, PixelState::Unlit));
    assert!(differ * 2000 < n, "{differ} of {n} pixels differ");
}

#[test]
fn cast_shadow_matches_projector_ray_geometry() {
    let rig = Rig::default_synthetic();
    let r = Renderer::new(&rig).unwrap();
    let (mut v, mut f) = (Vec::new(), Vec::new());
    square(0.0, 0.0, 150.0, 800.0, &mut v, &mut f);
    square(20.0, 0.0, 20.0, 650.0, &mut v, &mut f);
    let albedo = vec![0.7f32; v.len()];
    let gb = r.trace_mesh(&MeshScene { vertices: &v, faces: &f, albedo: &albedo, rgb: None }).unwrap();
    let cp = rig.projector.center_in_camera();
    let mut shadowed = 0;
    for i in 0..gb.state.len() {
        let p = gb.point[i];
        if gb.state[i] == PixelState::Background || (p[2] - 800.0).abs() > 1e-6 {
            continue;
        }
        // Where does the segment from the projector to p cross z = 650?
        let s = (650.0 - cp[2]) / (p[2] - cp[2]);
        let x = cp[0] + s * (p[0] - cp[0]);
        let y = cp[1] + s * (p[1] - cp[1]);
        let inside = (x - 20.0).abs() < 20.0 && y.abs() < 20.0;
        let margin = (20.0 - (x - 20.0).abs()).abs().min((20.0 - y.abs()).abs());
        if margin < 0.05 || !rig.projector.contains(rig.projector.project(p).unwrap()) {
            continue;
        }
        assert_eq!(gb.state[i] == PixelState::Unlit, inside, "pixel {i}");
        shadowed += inside as usize;
    }
    assert!(shadowed > 500);
}

#[test]
fn noise_matches_the_model_and_is_thread_independent() {
    let rig = Rig::default_synthetic();
    let r = Renderer::new(&rig).unwrap();
    let plane = Plane { point: [0.0, 0.0, 700.0], normal: [0.0, 0.0, -1.0], albedo: 0.7 };
    let gb = r.trace_surface(&plane);
    let model = ImageModel { seed: 7, ..Default::default() };
    let ideal = r.shade_float(&gb, 0, 1, &model).unwrap();
    let img = r.shade(&gb, 0, 1, &model, 3).unwrap();
    let fs = rig.full_scale();
    // Residual variance against the predicted variance: shot + read + rounding.
    let (mut res2, mut pred) = (0.0, 0.0);
    for (i, &x) in img.iter().enumerate() {
        let s = ideal[i] / fs;
        res2 += (x as f64 - ideal[i]).powi(2);
        pred += s * fs * fs / model.full_well + (model.read_noise * fs).powi(2) + 1.0 / 12.0;
    }
    let ratio = res2 / pred;
    assert!((ratio - 1.0).abs() < 0.03, "variance ratio {ratio}");
    // Different keys give different noise; the same key the same image.
    assert_ne!(img, r.shade(&gb, 0, 1, &model, 4).unwrap());
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let img1 = one.install(|| r.shade(&gb, 0, 1, &model, 3).unwrap());
    assert_eq!(img, img1);
    let gb1 = one.install(|| r.trace_surface(&plane));
    assert_eq!(gb, gb1);
}

#[test]
fn mesh_trace_is_thread_independent() {
    let rig = Rig::default_synthetic();
    let r = Renderer::new(&rig).unwrap();
    let (v, f) = uv_sphere([0.0, 0.0, 700.0], 90.0, 20, 40);
    let albedo = vec![0.6f32; v.len()];
    let scene = MeshScene { vertices: &v, faces: &f, albedo: &albedo, rgb: None };
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let m = ImageModel::default();
    let a = two.install(|| r.render_mesh_image(&scene, 5, &m).unwrap());
    let b = one.install(|| r.render_mesh_image(&scene, 5, &m).unwrap());
    assert_eq!(a, b);
}

#[test]
fn image_levels_saturation_and_quantisation() {
    let rig = Rig::default_synthetic();
    let r = Renderer::new(&rig).unwrap();
    let (mut v, mut f) = (Vec::new(), Vec::new());
    square(0.0, 0.0, 60.0, 700.0, &mut v, &mut f);
    let albedo = vec![1.0f32; v.len()];
    let gb = r.trace_mesh(&MeshScene { vertices: &v, faces: &f, albedo: &albedo, rgb: None }).unwrap();
    let m = ImageModel::noiseless();
    let fs = rig.full_scale();
    let img = r.shade(&gb, 0, 0, &m, 0).unwrap();
    let fl = r.shade_float(&gb, 0, 0, &m).unwrap();
    for i in 0..img.len() {
        // Noise off: the image is the rounded float image.
        assert_eq!(img[i] as f64, fl[i].round());
        match gb.state[i] {
            PixelState::Background => assert_eq!(img[i] as f64, (m.background * fs).round()),
            PixelState::Lit => {
                let lo = (m.offset - m.amplitude + m.ambient) * fs - 0.5;
                let hi = (m.offset + m.amplitude + m.ambient) * fs + 0.5;
                assert!((lo..=hi).contains(&(img[i] as f64)));
            }
            PixelState::Unlit => {}
        }
    }
    // An over-bright pattern saturates at full scale, never wraps.
    let bright = ImageModel { offset: 1.0, amplitude: 0.5, ambient: 0.3, ..ImageModel::default() };
    let img = r.shade(&gb, 0, 0, &bright, 0).unwrap();
    assert!(img.iter().all(|&x| x as f64 <= fs));
    assert!(img.iter().filter(|&&x| x as f64 == fs).count() > 1000);
}

#[test]
fn texture_is_flat_lit_colour() {
    let rig = Rig::default_synthetic();
    let r = Renderer::new(&rig).unwrap();
    let (mut v, mut f) = (Vec::new(), Vec::new());
    square(0.0, 0.0, 60.0, 700.0, &mut v, &mut f);
    let albedo = vec![0.5f32; v.len()];
    let rgb = vec![[1.0f32, 0.5, 0.25]; v.len()];
    let gb = r.trace_mesh(&MeshScene { vertices: &v, faces: &f, albedo: &albedo, rgb: Some(&rgb) }).unwrap();
    let tex = r.texture(&gb, &ImageModel::default()).unwrap();
    assert_eq!(tex.len(), 3 * 512 * 512);
    let c = 256 * 512 + 256;
    assert_eq!(gb.state[c], PixelState::Lit);
    assert_eq!(&tex[3 * c..3 * c + 3], &[255, 128, 64]);
}

#[test]
fn bad_inputs_are_reported() {
    let rig = Rig::default_synthetic();
    let r = Renderer::new(&rig).unwrap();
    let v = vec![[0.0, 0.0, 700.0], [1.0, 0.0, 700.0], [0.0, 1.0, 700.0]];
    let albedo = vec![0.5f32; 3];
    let bad_face = [[0u32, 1, 3]];
    let e = r.trace_mesh(&MeshScene { vertices: &v, faces: &bad_face, albedo: &albedo, rgb: None });
    assert!(matches!(e, Err(RenderError::BadMesh(_))));
    let e = r.trace_mesh(&MeshScene { vertices: &v, faces: &[[0, 1, 2]], albedo: &albedo[..2], rgb: None });
    assert!(matches!(e, Err(RenderError::BadMesh(_))));
    let nan = vec![[0.0, f64::NAN, 700.0], [1.0, 0.0, 700.0], [0.0, 1.0, 700.0]];
    let e = r.trace_mesh(&MeshScene { vertices: &nan, faces: &[[0, 1, 2]], albedo: &albedo, rgb: None });
    assert!(matches!(e, Err(RenderError::BadMesh(_))));
    let gb = r.trace_mesh(&MeshScene { vertices: &v, faces: &[[0, 1, 2]], albedo: &albedo, rgb: None }).unwrap();
    let m = ImageModel::default();
    assert!(matches!(r.shade(&gb, 1, 0, &m, 0), Err(RenderError::BadPattern(_))));
    assert!(matches!(r.shade(&gb, 0, 3, &m, 0), Err(RenderError::BadPattern(_))));
    let neg = ImageModel { read_noise: -1.0, ..ImageModel::default() };
    assert!(matches!(r.shade(&gb, 0, 0, &neg, 0), Err(RenderError::BadModel(_))));
    let mut short = gb.clone();
    short.albedo.pop();
    assert!(matches!(r.shade(&short, 0, 0, &m, 0), Err(RenderError::BadModel(_))));
    assert!(matches!(r.texture(&short, &m), Err(RenderError::BadModel(_))));
    let mut bad = rig.clone();
    bad.camera.fx = 0.0;
    assert!(matches!(Renderer::new(&bad), Err(RenderError::BadRig(_))));
}

#[test]
fn reused_buffers_give_the_fresh_results() {
    // Rendering a sequence into one reused geometry buffer and into slices of a larger
    // image buffer gives, bit for bit, what fresh allocations give.
    let rig = Rig::default_synthetic();
    let r = Renderer::new(&rig).unwrap();
    let m = ImageModel::default();
    let mut gb = GeometryBuffer::default();
    let n = (rig.camera.width * rig.camera.height) as usize;
    let mut images = vec![0u16; 3 * n];
    let mut tex = vec![0u8; 3 * n];
    for (k, z) in [650.0, 700.0, 760.0].into_iter().enumerate() {
        let (v, f) = uv_sphere([10.0 * k as f64, -5.0, z], 70.0, 24, 48);
        let albedo: Vec<f32> = (0..v.len()).map(|i| 0.4 + 0.3 * (i % 7) as f32 / 7.0).collect();
        let rgb: Vec<[f32; 3]> = albedo.iter().map(|&a| [a, 0.8 * a, 0.6 * a]).collect();
        let scene = MeshScene { vertices: &v, faces: &f, albedo: &albedo, rgb: Some(&rgb) };
        let fresh = r.trace_mesh(&scene).unwrap();
        r.trace_mesh_into(&scene, &mut gb).unwrap();
        assert!(gb == fresh, "sphere {k}: reused geometry buffer differs");
        r.shade_to(&gb, 0, k as u32, &m, 7 + k as u64, &mut images[k * n..(k + 1) * n]).unwrap();
        assert!(images[k * n..(k + 1) * n] == r.shade(&fresh, 0, k as u32, &m, 7 + k as u64).unwrap()[..]);
        if k == 1 {
            r.texture_to(&gb, &m, &mut tex).unwrap();
            assert!(tex == r.texture(&fresh, &m).unwrap());
        }
    }
    assert!(matches!(r.shade_to(&gb, 0, 0, &m, 0, &mut images[..n - 1]), Err(RenderError::BadModel(_))));
    assert!(matches!(r.texture_to(&gb, &m, &mut tex[..5]), Err(RenderError::BadModel(_))));
}
