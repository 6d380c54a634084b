use super::*;
use serde_json::Value;

/// A wavy height-field grid, a stand-in for a face patch; frame `f` moves the wave.
fn grid(nx: usize, ny: usize, f: usize) -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
    let mut p = Vec::new();
    for j in 0..ny {
        for i in 0..nx {
            let (x, y) = (i as f32 * 2.0 - nx as f32, j as f32 * 2.0 - ny as f32);
            let z = 500.0 + 3.0 * ((x * 0.3 + f as f32 * 0.4).sin() + (y * 0.2).cos());
            p.push([x, y, z]);
        }
    }
    let mut t = Vec::new();
    for j in 0..ny - 1 {
        for i in 0..nx - 1 {
            let a = (j * nx + i) as u32;
            let b = a + 1;
            let c = a + nx as u32;
            let d = c + 1;
            t.push([a, c, b]);
            t.push([b, c, d]);
        }
    }
    (p, t)
}

fn colors(n: usize) -> Vec<[u8; 3]> {
    (0..n).map(|i| [(i * 7 % 256) as u8, (i * 13 % 256) as u8, (i * 29 % 256) as u8]).collect()
}

#[test]
fn ply_binary_and_ascii_round_trip_exactly() {
    let (p, t) = grid(9, 7, 0);
    let c = colors(p.len());
    for format in [PlyFormat::BinaryLittleEndian, PlyFormat::Ascii] {
        let params = PlyParams { format, normals: true, comment: Some("test".into()) };
        let bytes = ply_bytes(&p, &t, Some(&c), &params).unwrap();
        let m = read_ply(&bytes[..]).unwrap();
        assert_eq!(m.positions, p);
        assert_eq!(m.triangles, t);
        assert_eq!(m.colors.as_deref(), Some(&c[..]));
        assert_eq!(m.normals.unwrap(), vertex_normals(&p, &t));
    }
    let bytes = ply_bytes(&p, &t, None, &PlyParams { normals: false, ..Default::default() }).unwrap();
    let m = read_ply(&bytes[..]).unwrap();
    assert!(m.normals.is_none() && m.colors.is_none());
    assert_eq!(m.positions, p);
}

#[test]
fn obj_round_trip_with_normals_and_colours() {
    let (p, t) = grid(6, 5, 2);
    let c = colors(p.len());
    let bytes = obj_bytes(&p, &t, Some(&c), &ObjParams::default()).unwrap();
    let m = read_obj(&bytes[..]).unwrap();
    assert_eq!(m.positions, p);
    assert_eq!(m.triangles, t);
    assert_eq!(m.colors.unwrap(), c);
    assert_eq!(m.normals.unwrap(), vertex_normals(&p, &t));
    let bytes = obj_bytes(&p, &t, None, &ObjParams { normals: false, ..Default::default() }).unwrap();
    let m = read_obj(&bytes[..]).unwrap();
    assert!(m.normals.is_none());
    assert_eq!(m.triangles, t);
}

#[test]
fn obj_reader_handles_quads_and_negative_indices() {
    let src = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf -4 -3 -2 -1\n";
    let m = read_obj(src.as_bytes()).unwrap();
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
    assert!(read_obj("v 0 0 0\nf 1 2 3\n".as_bytes()).is_err());
}

#[test]
fn normals_face_the_camera_for_counter_clockwise_view() {
    // In the camera frame (y down), a triangle that is counter-clockwise as the camera
    // sees it has its normal pointing back at the camera (negative z).
    let p = [[0.0, 0.0, 10.0], [0.0, 1.0, 10.0], [1.0, 0.0, 10.0]];
    let n = vertex_normals(&p, &[[0, 1, 2]]);
    assert!(n[0][2] < -0.999);
}

#[test]
fn bad_input_is_reported_not_panicked() {
    let (p, t) = grid(3, 3, 0);
    let mut bad = p.clone();
    bad[4][1] = f32::NAN;
    assert!(matches!(ply_bytes(&bad, &t, None, &PlyParams::default()), Err(ExportError::NonFinite { vertex: 4, .. })));
    assert!(matches!(
        obj_bytes(&p, &[[0, 1, 99]], None, &ObjParams::default()),
        Err(ExportError::IndexOutOfRange { index: 99, .. })
    ));
    let short = &p[..5];
    let e = glb_bytes(&[&p[..], short], &t, None, &GlbParams::default());
    assert!(matches!(e, Err(ExportError::VertexCountMismatch { frame: 1, .. })));
    let e = glb_bytes(&[&p[..]], &t, None, &GlbParams { fps: 0.0, ..Default::default() });
    assert!(matches!(e, Err(ExportError::BadParameter(_))));
    assert!(matches!(glb_bytes(&[], &t, None, &GlbParams::default()), Err(ExportError::NoFrames)));
    assert!(read_ply(&b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n"[..]).is_err());
}

/// Minimal .glb parser for the tests: checks the header and chunk layout and returns
/// the JSON document and the BIN chunk.
fn parse_glb(b: &[u8]) -> (Value, Vec<u8>) {
    let u = |o: usize| u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]) as usize;
    assert_eq!(&b[0..4], b"glTF");
    assert_eq!(u(4), 2);
    assert_eq!(u(8), b.len());
    let jl = u(12);
    assert_eq!(&b[16..20], b"JSON");
    assert_eq!(jl % 4, 0);
    let json: Value = serde_json::from_slice(&b[20..20 + jl]).unwrap();
    let bo = 20 + jl;
    let bl = u(bo);
    assert_eq!(&b[bo + 4..bo + 8], b"BIN\0");
    assert_eq!(bl % 4, 0);
    assert_eq!(bo + 8 + bl, b.len());
    (json, b[bo + 8..bo + 8 + bl].to_vec())
}

fn accessor_f32(doc: &Value, bin: &[u8], a: usize) -> Vec<f32> {
    let acc = &doc["accessors"][a];
    let view = &doc["bufferViews"][acc["bufferView"].as_u64().unwrap() as usize];
    let off = view["byteOffset"].as_u64().unwrap() as usize + acc["byteOffset"].as_u64().unwrap_or(0) as usize;
    assert_eq!(off % 4, 0, "accessor data must be 4-byte aligned");
    assert!(view.get("byteStride").is_none());
    let comps = match acc["type"].as_str().unwrap() {
        "SCALAR" => 1,
        "VEC3" => 3,
        t => panic!("unexpected type {t}"),
    };
    let count = acc["count"].as_u64().unwrap() as usize;
    assert_eq!(view["byteLength"].as_u64().unwrap() as usize, count * comps * 4);
    (0..count * comps)
        .map(|i| {
            let o = off + 4 * i;
            f32::from_le_bytes([bin[o], bin[o + 1], bin[o + 2], bin[o + 3]])
        })
        .collect()
}

#[test]
fn glb_structure_counts_bounds_and_animation() {
    let nf = 5;
    let frames: Vec<_> = (0..nf).map(|f| grid(8, 6, f)).collect();
    let t = frames[0].1.clone();
    let refs: Vec<&[[f32; 3]]> = frames.iter().map(|f| &f.0[..]).collect();
    let c = colors(refs[0].len());
    let params = GlbParams { fps: 25.0, ..Default::default() };
    let bytes = glb_bytes(&refs, &t, Some(&c), &params).unwrap();
    let (doc, bin) = parse_glb(&bytes);
    assert_eq!(doc["asset"]["version"], "2.0");
    assert_eq!(doc["buffers"][0]["byteLength"].as_u64().unwrap() as usize, bin.len());
    let prim = &doc["meshes"][0]["primitives"][0];
    let nv = refs[0].len();
    let pos_acc = prim["attributes"]["POSITION"].as_u64().unwrap() as usize;
    assert_eq!(doc["accessors"][pos_acc]["count"].as_u64().unwrap() as usize, nv);
    let idx_acc = prim["indices"].as_u64().unwrap() as usize;
    assert_eq!(doc["accessors"][idx_acc]["count"].as_u64().unwrap() as usize, t.len() * 3);
    let targets = prim["targets"].as_array().unwrap();
    assert_eq!(targets.len(), nf);
    let names = doc["meshes"][0]["extras"]["targetNames"].as_array().unwrap();
    assert_eq!(names.len(), nf);
    assert_eq!(names[3], "frame_00003");
    let base = accessor_f32(&doc, &bin, pos_acc);
    // min/max of every POSITION accessor equal the data bounds exactly.
    let mut pos_accessors = vec![pos_acc];
    pos_accessors.extend(targets.iter().map(|t| t["POSITION"].as_u64().unwrap() as usize));
    for &a in &pos_accessors {
        let d = accessor_f32(&doc, &bin, a);
        for k in 0..3 {
            let lo = d.iter().skip(k).step_by(3).copied().fold(f32::INFINITY, f32::min);
            let hi = d.iter().skip(k).step_by(3).copied().fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(doc["accessors"][a]["min"][k].as_f64().unwrap() as f32, lo);
            assert_eq!(doc["accessors"][a]["max"][k].as_f64().unwrap() as f32, hi);
        }
    }
    // base + delta_k reproduces frame k in glTF axes (x, -y, -z) and metres.
    for (f, tg) in targets.iter().enumerate() {
        let d = accessor_f32(&doc, &bin, tg["POSITION"].as_u64().unwrap() as usize);
        for v in 0..nv {
            let want = [refs[f][v][0] * 0.001, -refs[f][v][1] * 0.001, -refs[f][v][2] * 0.001];
            for k in 0..3 {
                let got = base[3 * v + k] + d[3 * v + k];
                assert!((got - want[k]).abs() <= 1e-6 * (1.0 + want[k].abs()));
            }
        }
    }
    // Base normals are unit length.
    let n = accessor_f32(&doc, &bin, prim["attributes"]["NORMAL"].as_u64().unwrap() as usize);
    for v in n.chunks(3) {
        let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        assert!((l - 1.0).abs() < 1e-5);
    }
    // Animation: times k / fps, one-hot weights so that frame k shows at t_k.
    let anim = &doc["animations"][0];
    assert_eq!(anim["channels"][0]["target"]["path"], "weights");
    let s = &anim["samplers"][0];
    assert_eq!(s["interpolation"], "LINEAR");
    let times = accessor_f32(&doc, &bin, s["input"].as_u64().unwrap() as usize);
    assert_eq!(times.len(), nf);
    for (k, tk) in times.iter().enumerate() {
        let exact = k as f64 / 25.0;
        // Rounded down to f32: at or before t_k, within one f32 step.
        assert!(*tk as f64 <= exact);
        assert!(exact - (*tk as f64) <= 2.0 * f32::EPSILON as f64 * exact);
    }
    assert_eq!(
        doc["accessors"][s["input"].as_u64().unwrap() as usize]["max"][0].as_f64().unwrap() as f32,
        times[nf - 1]
    );
    let w = accessor_f32(&doc, &bin, s["output"].as_u64().unwrap() as usize);
    assert_eq!(w.len(), nf * nf);
    for k in 0..nf {
        for j in 0..nf {
            assert_eq!(w[k * nf + j], if j == k { 1.0 } else { 0.0 });
        }
    }
    // All buffer views are 4-byte aligned and inside the buffer.
    for v in doc["bufferViews"].as_array().unwrap() {
        let o = v["byteOffset"].as_u64().unwrap() as usize;
        assert_eq!(o % 4, 0);
        assert!(o + v["byteLength"].as_u64().unwrap() as usize <= bin.len());
    }
}

#[test]
fn glb_single_frame_has_no_animation_and_is_deterministic() {
    let (p, t) = grid(4, 4, 0);
    let a = glb_bytes(&[&p[..]], &t, None, &GlbParams::default()).unwrap();
    let b = glb_bytes(&[&p[..]], &t, None, &GlbParams::default()).unwrap();
    assert_eq!(a, b);
    let (doc, _) = parse_glb(&a);
    assert!(doc.get("animations").is_none());
    assert!(doc["meshes"][0]["primitives"][0].get("targets").is_none());
}

mod props {
    use super::super::*;
    use proptest::prelude::*;

    fn mesh() -> impl Strategy<Value = (Vec<[f32; 3]>, Vec<[u32; 3]>)> {
        (3usize..40).prop_flat_map(|n| {
            let pts = proptest::collection::vec(proptest::array::uniform3(-1e4f32..1e4f32), n);
            let tris = proptest::collection::vec(proptest::array::uniform3(0u32..n as u32), 1..60);
            (pts, tris)
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
        #[test]
        fn ply_and_obj_round_trip_any_mesh((p, t) in mesh()) {
            for format in [PlyFormat::BinaryLittleEndian, PlyFormat::Ascii] {
                let b = ply_bytes(&p, &t, None, &PlyParams { format, ..Default::default() }).unwrap();
                let m = read_ply(&b[..]).unwrap();
                prop_assert_eq!(&m.positions, &p);
                prop_assert_eq!(&m.triangles, &t);
            }
            let b = obj_bytes(&p, &t, None, &ObjParams::default()).unwrap();
            let m = read_obj(&b[..]).unwrap();
            prop_assert_eq!(&m.positions, &p);
            prop_assert_eq!(&m.triangles, &t);
        }

        #[test]
        fn glb_never_fails_on_valid_meshes((p, t) in mesh(), fps in 1.0f32..240.0) {
            let q: Vec<[f32; 3]> = p.iter().map(|v| [v[0] + 1.0, v[1], v[2]]).collect();
            let b = glb_bytes(&[&p[..], &q[..]], &t, None, &GlbParams { fps, ..Default::default() }).unwrap();
            prop_assert_eq!(b.len() % 4, 0);
            prop_assert_eq!(u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, b.len());
        }
    }
}
