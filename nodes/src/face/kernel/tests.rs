#![allow(clippy::needless_range_loop)] // index loops over xyz read clearer in the checks

use super::*;
use std::collections::HashSet;

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../datasets/mediapipe-face");

fn texts() -> (String, String, String) {
    let r = |f: &str| std::fs::read_to_string(format!("{DIR}/{f}")).expect("dataset file");
    (r("canonical_face_model.obj"), r("face_regions.json"), r("feature_points.json"))
}

fn model() -> FaceModel {
    let (o, r, f) = texts();
    build_face_model(&o, &r, &f, &FaceModelParams::default()).expect("model builds")
}

fn levels(m: &FaceModel) -> [(&'static str, &Level); 3] {
    [("base", &m.base), ("coarse", &m.coarse), ("fine", &m.fine)]
}

#[test]
fn sizes_match_the_paper_scale() {
    let m = model();
    assert_eq!(m.base.n_vertices(), 468);
    assert_eq!(m.base.triangles.len(), 898 - 46);
    // One butterfly step: V + E; two steps from the base.
    assert_eq!(m.coarse.n_vertices(), 468 + 1322);
    assert!(m.coarse.n_vertices() >= 1000 && m.coarse.n_vertices() <= 2000);
    let butterfly2 = 1790 + 2 * 1322 + 3 * 852;
    assert_eq!(butterfly2, 6990);
    // Then the boundary refinement: one node and one triangle per boundary edge, and the
    // base's 88 boundary edges (36 + 20 + 16 + 16) are 4 x 88 after two steps.
    let boundary_edges = 4 * (36 + 20 + 16 + 16);
    assert_eq!(m.fine.n_vertices(), butterfly2 + boundary_edges);
    assert!(m.fine.n_vertices() >= 7000);
    assert_eq!(m.fine.triangles.len(), 852 * 16 + boundary_edges);
    // Without it, the fine level is the plain second butterfly step.
    let (o, r, f) = texts();
    let plain = FaceModelParams { fine_boundary_refinements: 0, ..FaceModelParams::default() };
    let p = build_face_model(&o, &r, &f, &plain).unwrap();
    assert_eq!(p.fine.n_vertices(), butterfly2);
    assert_eq!(&p.fine.positions[..], &m.fine.positions[..butterfly2]);
}

#[test]
fn removed_triangles_are_the_listed_closing_triangles() {
    let (o, _, f) = texts();
    let mesh = parse_obj(&o).unwrap();
    let v: serde_json::Value = serde_json::from_str(&f).unwrap();
    let mut listed = HashSet::new();
    for k in ["mouth_inner_lips", "right_eye", "left_eye"] {
        for i in v["triangles_closing_holes"][k].as_array().unwrap() {
            listed.insert(mesh.triangles[i.as_u64().unwrap() as usize]);
        }
    }
    let m = model();
    let kept: HashSet<[u32; 3]> = m.base.triangles.iter().copied().collect();
    let removed: HashSet<[u32; 3]> = mesh.triangles.iter().copied().filter(|t| !kept.contains(t)).collect();
    assert_eq!(removed, listed);
}

#[test]
fn every_level_is_a_manifold_disc_with_four_holes() {
    let m = model();
    let (_, _, f) = texts();
    let ff: serde_json::Value = serde_json::from_str(&f).unwrap();
    for (name, l) in levels(&m) {
        let top = Topology::new(l.n_vertices(), &l.triangles).expect(name);
        // Edge-manifold: each edge has one or two triangles, all vertices have one fan
        // (checked by Topology::new); boundary edges are exactly the loop edges.
        let n_boundary_edges = (0..top.edges.len()).filter(|&e| top.is_boundary_edge(e)).count();
        let loop_len: usize = top.boundary_loops.iter().map(|l| l.len()).sum();
        assert_eq!(n_boundary_edges, loop_len, "{name}");
        assert_eq!(top.boundary_loops.len(), 4, "{name}");
        // A connected orientable surface of genus 0 with 4 boundary loops: chi = 2 - 4.
        assert_eq!(top.euler_characteristic(l.triangles.len()), -2, "{name}");
        // Loops are named and contain the named base loop vertices in the same cyclic order.
        for bl in &l.boundary_loops {
            let want: Vec<u32> = ff["ordered_loops"][bl.name.as_str()]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_u64().unwrap() as u32)
                .collect();
            let base_only: Vec<u32> = bl.vertices.iter().copied().filter(|&v| (v as usize) < 468).collect();
            assert!(same_cycle(&base_only, &want), "{name} {}", bl.name);
            // New boundary vertices alternate with parents: loop length doubles per step
            // (two butterfly steps and one boundary refinement to the fine level).
            let steps = match name {
                "base" => 0,
                "coarse" => 1,
                _ => 3,
            };
            assert_eq!(bl.vertices.len(), want.len() << steps, "{name} {}", bl.name);
        }
    }
}

#[test]
fn boundary_loops_agree_with_face_regions_json() {
    let (_, r, f) = texts();
    let rv: serde_json::Value = serde_json::from_str(&r).unwrap();
    let fv: serde_json::Value = serde_json::from_str(&f).unwrap();
    let set =
        |v: &serde_json::Value| -> HashSet<u64> { v.as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect() };
    assert_eq!(set(&rv["FACE_OVAL"]["verts_sorted"]), set(&fv["ordered_loops"]["face_oval"]));
    assert_eq!(set(&rv["LEFT_EYE"]["verts_sorted"]), set(&fv["ordered_loops"]["left_eye"]));
    assert_eq!(set(&rv["RIGHT_EYE"]["verts_sorted"]), set(&fv["ordered_loops"]["right_eye"]));
    let lips = set(&rv["LIPS"]["verts_sorted"]);
    assert!(set(&fv["ordered_loops"]["lips_inner"]).is_subset(&lips));
}

#[test]
fn subdivision_keeps_parents_and_new_vertices_follow_their_stencil() {
    let m = model();
    let check = |parent: &Level, child: &Level, steps: &[Subdivision]| {
        let mut cur = parent.positions.clone();
        for s in steps {
            let next = s.apply(&cur).unwrap();
            assert_eq!(&next[..cur.len()], &cur[..]);
            for (i, nv) in s.new_vertices.iter().enumerate() {
                let wsum: f64 = nv.stencil.iter().map(|x| x.1).sum();
                assert!((wsum - 1.0).abs() < 1e-12);
                assert!(nv.stencil.iter().any(|x| x.0 == nv.edge[0]) && nv.stencil.iter().any(|x| x.0 == nv.edge[1]));
                let mut p = [0.0; 3];
                for &(j, w) in &nv.stencil {
                    for k in 0..3 {
                        p[k] += w * cur[j as usize][k];
                    }
                }
                assert_eq!(p, next[s.n_parent + i]);
                // The new vertex lies near its parent edge midpoint (edges are ~2-10 mm).
                let a = cur[nv.edge[0] as usize];
                let b = cur[nv.edge[1] as usize];
                let mid = [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), 0.5 * (a[2] + b[2])];
                let len = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
                let off = ((p[0] - mid[0]).powi(2) + (p[1] - mid[1]).powi(2) + (p[2] - mid[2]).powi(2)).sqrt();
                // The damping bound holds on the rest mesh.
                assert!(
                    off <= m.params.max_offset_ratio * len * (1.0 + 1e-9),
                    "new vertex {} is {off} mm from its edge midpoint (edge {len} mm)",
                    s.n_parent + i
                );
                assert!(nv.alpha > 0.0 && nv.alpha <= 1.0);
            }
            // Child triangles use each parent edge's new vertex.
            cur = next;
        }
        assert_eq!(cur, child.positions);
    };
    check(&m.base, &m.coarse, &m.coarse_steps);
    check(&m.coarse, &m.fine, &m.fine_steps);
    assert_eq!(m.fine_from_coarse(&m.coarse.positions).unwrap(), m.fine.positions);
    let rows = m.fine_stencils();
    assert_eq!(rows.len(), m.fine.n_vertices());
    for (row, q) in rows.iter().zip(&m.fine.positions) {
        let mut p = [0.0; 3];
        for &(j, w) in row {
            for k in 0..3 {
                p[k] += w * m.coarse.positions[j as usize][k];
            }
        }
        for k in 0..3 {
            assert!((p[k] - q[k]).abs() < 1e-9);
        }
    }
    // No child triangle folds over its parent: butterfly steps give 4 children per
    // triangle, the boundary step 1 + (number of split edges).
    let normal = |p: &[[f64; 3]], t: [u32; 3]| {
        let (a, b, c) = (p[t[0] as usize], p[t[1] as usize], p[t[2] as usize]);
        let (u, v) = ([b[0] - a[0], b[1] - a[1], b[2] - a[2]], [c[0] - a[0], c[1] - a[1], c[2] - a[2]]);
        [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]
    };
    let mut cur = (m.base.positions.clone(), m.base.triangles.clone());
    let mut boundary_steps = 0;
    for s in m.coarse_steps.iter().chain(&m.fine_steps) {
        let pos = s.apply(&cur.0).unwrap();
        let top = Topology::new(cur.0.len(), &cur.1).unwrap();
        let split_edges: HashSet<Option<usize>> =
            s.new_vertices.iter().map(|nv| top.edge(nv.edge[0], nv.edge[1])).collect();
        let mut child = 0;
        for (ti, t) in cur.1.iter().enumerate() {
            let split = (0..3).filter(|&k| split_edges.contains(&top.edge(t[k], t[(k + 1) % 3]))).count();
            let n_children = if s.triangles.len() == 4 * cur.1.len() { 4 } else { 1 + split };
            let np = normal(&cur.0, *t);
            for k in 0..n_children {
                let ct = s.triangles[child + k];
                let nc = normal(&pos, ct);
                assert!(np[0] * nc[0] + np[1] * nc[1] + np[2] * nc[2] > 0.0, "child {k} of triangle {ti} folds over");
                // Every child corner is a corner of the parent or a new vertex of one of its edges.
                for &v in &ct {
                    let ok = t.contains(&v)
                        || ((v as usize) >= s.n_parent && {
                            let e = s.new_vertices[v as usize - s.n_parent].edge;
                            t.contains(&e[0]) && t.contains(&e[1])
                        });
                    assert!(ok, "child {k} of triangle {ti} uses vertex {v} from elsewhere");
                }
            }
            child += n_children;
        }
        assert_eq!(child, s.triangles.len());
        if s.triangles.len() != 4 * cur.1.len() {
            boundary_steps += 1;
            // Only boundary edges were split, by the 4-point rule.
            assert!(s.new_vertices.iter().all(|nv| nv.rule == Rule::Boundary4Point));
            for nv in &s.new_vertices {
                let e = top.edge(nv.edge[0], nv.edge[1]).unwrap();
                assert!(top.is_boundary_edge(e));
            }
            assert_eq!(s.new_vertices.len(), top.boundary_loops.iter().map(|l| l.len()).sum::<usize>());
        }
        cur = (pos, s.triangles.clone());
    }
    assert_eq!(boundary_steps, m.params.fine_boundary_refinements as usize);
    assert_eq!(cur.0, m.fine.positions);
    assert_eq!(cur.1, m.fine.triangles);
    // Every rule of the scheme is exercised on this mesh.
    let rules: HashSet<String> = m.coarse_steps[0].new_vertices.iter().map(|v| format!("{:?}", v.rule)).collect();
    for r in ["Boundary4Point", "Regular", "OneSided", "Averaged"] {
        assert!(rules.contains(r), "rule {r} unused");
    }
}

#[test]
fn subdivision_is_affine_invariant() {
    // Flatten the coarse mesh onto a plane and move it rigidly: the subdivided mesh must
    // stay on the plane (weights sum to 1 and the stencils are linear).
    let m = model();
    let flat: Vec<[f64; 3]> = m.coarse.positions.iter().map(|p| [p[0], p[1], 0.3 * p[0] - 0.2 * p[1] + 7.0]).collect();
    let fine = m.fine_from_coarse(&flat).unwrap();
    for p in &fine {
        assert!((p[2] - (0.3 * p[0] - 0.2 * p[1] + 7.0)).abs() < 1e-9);
    }
    // Affine maps commute with subdivision.
    let aff = |p: &[f64; 3]| [2.0 * p[0] + 0.5 * p[1] + 1.0, -p[1] + 0.1 * p[2] - 3.0, 0.7 * p[2] + 0.2 * p[0]];
    let moved: Vec<[f64; 3]> = m.coarse.positions.iter().map(aff).collect();
    let a = m.fine_from_coarse(&moved).unwrap();
    for (p, q) in a.iter().zip(m.fine.positions.iter().map(aff)) {
        for k in 0..3 {
            assert!((p[k] - q[k]).abs() < 1e-9);
        }
    }
    assert!(m.fine_from_coarse(&flat[..10]).is_err());
    let mut nan = flat.clone();
    nan[3][1] = f64::NAN;
    assert!(m.fine_from_coarse(&nan).is_err());
}

#[test]
fn boundary_refinement_splits_only_the_rim_and_keeps_straight_sides_straight() {
    // A 6 x 6 grid of unit squares, each cut in two: straight sides, four corners, and a
    // corner triangle with two boundary edges at (0, 0) and (6, 6).
    let n = 7;
    let pos: Vec<[f64; 3]> = (0..n * n).map(|k| [(k % n) as f64, (k / n) as f64, 0.0]).collect();
    let mut tris = Vec::new();
    for j in 0..n - 1 {
        for i in 0..n - 1 {
            let v = |a: usize, b: usize| ((j + b) * n + i + a) as u32;
            tris.push([v(0, 0), v(1, 0), v(1, 1)]);
            tris.push([v(0, 0), v(1, 1), v(0, 1)]);
        }
    }
    let s = Subdivision::plan_boundary(&pos, &tris, 0.25).unwrap();
    let top = Topology::new(pos.len(), &tris).unwrap();
    let n_rim = 4 * (n - 1);
    assert_eq!(s.new_vertices.len(), n_rim);
    assert_eq!(s.triangles.len(), tris.len() + n_rim);
    let child = s.apply(&pos).unwrap();
    assert_eq!(&child[..pos.len()], &pos[..]);
    for nv in &s.new_vertices {
        assert_eq!(nv.rule, Rule::Boundary4Point);
        let e = top.edge(nv.edge[0], nv.edge[1]).unwrap();
        assert!(top.is_boundary_edge(e));
    }
    for (i, nv) in s.new_vertices.iter().enumerate() {
        let (a, b) = (pos[nv.edge[0] as usize], pos[nv.edge[1] as usize]);
        let p = child[pos.len() + i];
        assert_eq!(p[2], 0.0);
        // Away from the corners the four stencil points are collinear and evenly spaced,
        // so the 4-point rule gives the exact midpoint.
        let straight = nv.stencil.iter().all(|&(j, _)| {
            let q = pos[j as usize];
            (q[0] == a[0] && a[0] == b[0]) || (q[1] == a[1] && a[1] == b[1])
        });
        if straight {
            assert!((p[0] - 0.5 * (a[0] + b[0])).abs() < 1e-12 && (p[1] - 0.5 * (a[1] + b[1])).abs() < 1e-12);
        }
    }
    // Still a conforming disc with one boundary loop of twice the length, every triangle
    // the right way up (counter-clockwise in the plane, as the input).
    let t2 = Topology::new(child.len(), &s.triangles).unwrap();
    assert_eq!(t2.boundary_loops.len(), 1);
    assert_eq!(t2.boundary_loops[0].len(), 2 * n_rim);
    assert_eq!(t2.euler_characteristic(s.triangles.len()), 1);
    for t in &s.triangles {
        let (a, b, c) = (child[t[0] as usize], child[t[1] as usize], child[t[2] as usize]);
        assert!((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]) > 1e-6, "{t:?}");
    }
    // Only the triangles along the rim are cut: a vertex none of whose neighbours is on
    // the rim keeps its neighbourhood, and each vertex of the row next to the rim gains
    // one edge per rim triangle it is the apex of.
    let mut checked = 0;
    for (v, ring) in top.rings.iter().enumerate() {
        if !top.on_boundary[v] && ring.iter().all(|&w| !top.on_boundary[w as usize]) {
            assert_eq!(t2.rings[v], *ring);
            checked += 1;
        }
    }
    assert_eq!(checked, (n - 4) * (n - 4));
}

#[test]
fn subdivision_of_a_regular_planar_patch_is_exact_for_quadratics_free_interior() {
    // A regular triangulated grid lying in a plane: the 8-point butterfly reproduces
    // linear functions, so new interior vertices land exactly on edge midpoints.
    let nx = 6;
    let mut pos = Vec::new();
    for j in 0..nx {
        for i in 0..nx {
            pos.push([i as f64 + 0.5 * j as f64, j as f64 * 0.75f64.sqrt(), 0.0]);
        }
    }
    let id = |i: usize, j: usize| (j * nx + i) as u32;
    let mut tris = Vec::new();
    for j in 0..nx - 1 {
        for i in 0..nx - 1 {
            tris.push([id(i, j), id(i + 1, j), id(i, j + 1)]);
            tris.push([id(i + 1, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    let s = Subdivision::plan(&pos, &tris, 0.0).unwrap();
    let out = s.apply(&pos).unwrap();
    for (k, nv) in s.new_vertices.iter().enumerate() {
        let (a, b) = (pos[nv.edge[0] as usize], pos[nv.edge[1] as usize]);
        let p = out[s.n_parent + k];
        if matches!(nv.rule, Rule::Regular | Rule::OneSided | Rule::Averaged) {
            assert!(
                (p[0] - 0.5 * (a[0] + b[0])).abs() < 1e-12 && (p[1] - 0.5 * (a[1] + b[1])).abs() < 1e-12,
                "{:?}",
                nv.rule
            );
        }
        assert!(p[2].abs() < 1e-12);
    }
    assert!(s.new_vertices.iter().any(|v| v.rule == Rule::Regular));
}

#[test]
fn regions_cover_all_vertices_and_weights_are_a_partition_of_unity() {
    let m = model();
    let nr = REGION_NAMES.len();
    assert!(nr >= 10);
    for (name, l) in levels(&m) {
        assert_eq!(l.region.len(), l.n_vertices());
        assert_eq!(l.region_weights.len(), l.n_vertices() * nr);
        let mut count = vec![0usize; nr];
        for v in 0..l.n_vertices() {
            let w = l.weights_of(v);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-9, "{name} {v}");
            assert!(w.iter().all(|&x| (0.0..=1.0).contains(&x) && x.is_finite()));
            let r = l.region[v] as usize;
            assert!(r < nr);
            assert!(w.iter().all(|&x| x <= w[r]), "{name}: hard region is not the heaviest weight at {v}");
            count[r] += 1;
        }
        assert!(count.iter().all(|&c| c > 0), "{name}: empty region in {count:?}");
    }
    // Parents keep their region at every level.
    assert_eq!(&m.coarse.region[..468], &m.base.region[..]);
    assert_eq!(&m.fine.region[..m.coarse.n_vertices()], &m.coarse.region[..]);
}

#[test]
fn regions_are_mirror_symmetric_and_contain_their_landmarks() {
    let m = model();
    let reg = |name: &str| REGION_NAMES[m.base.region[m.feature(name).unwrap().vertex as usize] as usize];
    for (f, r) in [
        ("nose_tip", "nose"),
        ("chin_bottom", "chin"),
        ("forehead_top", "forehead"),
        ("left_eye_outer_corner", "eye_L"),
        ("right_eye_inner_corner", "eye_R"),
        ("left_brow_mid", "brow_L"),
        ("right_brow_outer", "brow_R"),
        ("mouth_corner_left", "mouth_corner_L"),
        ("mouth_corner_right", "mouth_corner_R"),
        ("upper_lip_inner_mid", "lips_upper"),
        ("lower_lip_inner_mid", "lips_lower"),
        ("cheek_left", "cheek_L"),
        ("cheekbone_right", "cheek_R"),
        ("jaw_angle_left", "jaw"),
    ] {
        assert_eq!(reg(f), r, "feature {f}");
    }
    // Mirror every base vertex through x = 0 (canonical mesh is symmetric) and compare.
    let (o, _, _) = texts();
    let raw = parse_obj(&o).unwrap().positions;
    let mirror_name = |s: &str| -> String {
        if let Some(b) = s.strip_suffix("_L") {
            format!("{b}_R")
        } else if let Some(b) = s.strip_suffix("_R") {
            format!("{b}_L")
        } else {
            s.to_string()
        }
    };
    for (v, p) in raw.iter().enumerate() {
        let q = [-p[0], p[1], p[2]];
        let (w, d) = raw
            .iter()
            .enumerate()
            .map(|(i, r)| (i, (r[0] - q[0]).powi(2) + (r[1] - q[1]).powi(2) + (r[2] - q[2]).powi(2)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        if d < 1e-6 && p[0].abs() > 1e-6 {
            let a = REGION_NAMES[m.base.region[v] as usize];
            let b = REGION_NAMES[m.base.region[w] as usize];
            assert_eq!(mirror_name(a), b, "vertex {v} vs mirror {w}");
        }
    }
}

#[test]
fn feature_points_are_named_vertices_at_every_level() {
    let m = model();
    let (_, _, f) = texts();
    let fv: serde_json::Value = serde_json::from_str(&f).unwrap();
    assert!(m.feature_points.len() >= 30);
    let p = &m.params;
    let (s, c) = p.pitch_deg.to_radians().sin_cos();
    for (label, e) in fv["feature_points"].as_object().unwrap() {
        let fp = m.feature(&short_name(label)).unwrap();
        assert_eq!(fp.label, *label);
        assert_eq!(fp.vertex as u64, e["index"].as_u64().unwrap());
        let xyz: Vec<f64> = e["xyz_cm"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() * p.scale).collect();
        let want = [
            xyz[0] + p.translation_mm[0],
            c * xyz[1] - s * xyz[2] + p.translation_mm[1],
            s * xyz[1] + c * xyz[2] + p.translation_mm[2],
        ];
        for l in [&m.base, &m.coarse, &m.fine] {
            let q = l.positions[fp.vertex as usize];
            for k in 0..3 {
                assert!((q[k] - want[k]).abs() < 0.01, "{label}: {q:?} vs {want:?}");
            }
        }
        let mirror = m.feature(&fp.mirror).unwrap();
        let (a, b) = (m.fine.positions[fp.vertex as usize], m.fine.positions[mirror.vertex as usize]);
        assert!((a[0] + b[0]).abs() < 0.01 && (a[1] - b[1]).abs() < 0.01 && (a[2] - b[2]).abs() < 0.01);
    }
}

#[test]
fn frame_is_ict_like() {
    // +X subject left, +Y up, +Z toward the camera; mm.
    let m = model();
    let p = |n: &str| m.base.positions[m.feature(n).unwrap().vertex as usize];
    assert!(p("left_eye_outer_corner")[0] > 30.0 && p("right_eye_outer_corner")[0] < -30.0);
    assert!(p("forehead_top")[1] > p("nose_tip")[1] && p("nose_tip")[1] > p("chin_bottom")[1]);
    assert!(p("nose_tip")[2] > p("face_left_side")[2] + 50.0);
    let w = p("face_left_side")[0] - p("face_right_side")[0];
    assert!((w - 154.86).abs() < 0.1);
}

#[test]
fn obj_errors_carry_line_numbers() {
    let e = parse_obj("v 0 0 0\nv 1 0 0\nv 0 1 x\nf 1 2 3\n").unwrap_err();
    assert_eq!(e, FaceError::Obj { line: 3, msg: "vertex coordinate 'x' is not a number".into() });
    let e = parse_obj("v 0 0 0\nv 1 0 0\nv 0 1 0\n# c\nf 1 2 4\n").unwrap_err();
    assert!(matches!(e, FaceError::Obj { line: 5, .. }));
    let e = parse_obj("v 0 0 0\nf 1 2\n").unwrap_err();
    assert!(matches!(e, FaceError::Obj { line: 2, .. }));
    let m = parse_obj("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1/1/1 2/2/2 3/3/3 -1\n").unwrap();
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
}

#[test]
fn bad_inputs_are_rejected_with_reasons() {
    let (o, r, f) = texts();
    let e = build_face_model(&o, &r, "{}", &FaceModelParams::default()).unwrap_err();
    assert!(matches!(e, FaceError::Json { file: "feature_points.json", .. }));
    let e = build_face_model(&o, "[1", &f, &FaceModelParams::default()).unwrap_err();
    assert!(matches!(e, FaceError::Json { file: "face_regions.json", .. }));
    // A mesh with the mouth already open has no closing triangles.
    let (mesh_o, ff) = (parse_obj(&o).unwrap(), serde_json::from_str::<serde_json::Value>(&f).unwrap());
    let skip: HashSet<u64> = ff["triangles_closing_holes"]["mouth_inner_lips"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    let mut text = String::new();
    for p in &mesh_o.positions {
        text.push_str(&format!("v {} {} {}\n", p[0], p[1], p[2]));
    }
    for (i, t) in mesh_o.triangles.iter().enumerate() {
        if !skip.contains(&(i as u64)) {
            text.push_str(&format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1));
        }
    }
    let e = build_face_model(&text, &r, &f, &FaceModelParams::default()).unwrap_err();
    assert!(matches!(e, FaceError::Topology(_)), "{e}");
    let bad = FaceModelParams { region_falloff_mm: 0.0, ..Default::default() };
    assert!(matches!(build_face_model(&o, &r, &f, &bad), Err(FaceError::Param(_))));
}

#[test]
fn params_deserialize_with_defaults() {
    let p: FaceModelParams = serde_json::from_str(r#"{"fine_subdivisions": 2}"#).unwrap();
    assert_eq!(p.fine_subdivisions, 2);
    assert_eq!(p.scale, 10.0);
    assert!(serde_json::from_str::<FaceModelParams>(r#"{"bogus": 1}"#).is_err());
}
