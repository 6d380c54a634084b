//! Debug dump of one spatially decoded 3-D frame of a capture folder (SPEC §4), against
//! the truth mesh of its middle image (an OBJ as `export.mesh` writes it): raw maps
//! for a plotting script and a summary on stdout.
//!
//! Run: `cargo run --release -p faceflow-nodes --example decode_debug -- CAPTURE SUBJECT FRAME TRUTH.obj OUT [temporal]`
//! (`FACEFLOW_WEAK=0.2` in the environment turns the cut's hysteresis on at that bound;
//! `FACEFLOW_SLIDING=1` makes FRAME the sliding window that starts at image FRAME, whose
//! truth is `frame_{FRAME+1}.obj`; `FACEFLOW_RATE=1` compensates the motion as the op
//! does). No hint from other frames.
//!
//! The maps below are of fringe set 0; the points and errors are those of the whole
//! decode (spatial by default, temporal with the last argument).
//!
//! Files (little-endian, row-major, camera size): `gamma.f32` (B / A), `offset.f32`,
//! `phase.f32` (wrapped), `mask.u8`, `label.u32` (spatial group, u32::MAX for none),
//! `relorder.i32` (order within the group), `err.f32` (distance of the decoded point
//! to the truth, NaN where no point; before the op's despeckle filters) and `xyz.f32`
//! (three per pixel). Stdout: the marker candidates (position, depth, contrast, and
//! the group, order and phase residual they give), the scores near the true marker
//! (where the first truth triangle along the projector's centre ray projects) and a
//! summary.
//!
//! A capture folder and truth OBJs come from a graph with `save.capture` and
//! `export.mesh` (formats = ["obj"]) on `synth.capture`'s outputs; the truth of 3-D
//! frame f of a 3-image block is `frame_{3f+1}.obj`.

use std::io::Write;

use faceflow_nodes::capture::kernel::load_capture;
use faceflow_nodes::evaldepth::kernel::{point_distances, MeshBvh};
use faceflow_nodes::fringe::kernel::spatial::unwrap_spatial;
use faceflow_nodes::fringe::kernel::{DecodeConfig, Decoder, MarkerSearch};

/// Values written as raw little-endian bytes.
trait Raw: Copy {
    fn bytes(self) -> Vec<u8>;
}
impl Raw for f32 {
    fn bytes(self) -> Vec<u8> {
        self.to_le_bytes().to_vec()
    }
}
impl Raw for u32 {
    fn bytes(self) -> Vec<u8> {
        self.to_le_bytes().to_vec()
    }
}
impl Raw for i32 {
    fn bytes(self) -> Vec<u8> {
        self.to_le_bytes().to_vec()
    }
}
impl Raw for u8 {
    fn bytes(self) -> Vec<u8> {
        vec![self]
    }
}

fn write<T: Raw>(path: &std::path::Path, v: &[T]) {
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.bytes()).collect();
    std::fs::File::create(path).unwrap().write_all(&bytes).unwrap();
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (dir, subject, frame, obj, out) =
        (&a[1], &a[2], a[3].parse::<usize>().unwrap(), &a[4], std::path::PathBuf::from(&a[5]));
    std::fs::create_dir_all(&out).unwrap();
    let cap = load_capture(std::path::Path::new(dir), None).unwrap();
    let sub = cap.subjects.iter().find(|s| &s.name == subject).unwrap();
    let rig = &cap.rig;
    let p = rig.patterns_per_block();
    // FACEFLOW_SLIDING=1: FRAME is a sliding window, starting at image FRAME.
    let first = if std::env::var("FACEFLOW_SLIDING").is_ok() { frame } else { frame * p };
    let imgs: Vec<&[u16]> = (0..p).map(|k| sub.images[first + k].data.as_slice()).collect();
    let mut cfg = DecodeConfig::default();
    if a.get(6).map(|s| s.as_str()) == Some("temporal") {
        cfg.unwrap = faceflow_nodes::fringe::kernel::UnwrapMethod::Temporal;
    }
    // FACEFLOW_WEAK: the cut's hysteresis bound (SpatialParams::weak_curvature).
    if let Ok(v) = std::env::var("FACEFLOW_WEAK") {
        cfg.spatial.weak_curvature = v.parse().unwrap();
    }
    let dec = Decoder::new(rig, &cfg).unwrap();
    let (w, h) = (rig.camera.width as usize, rig.camera.height as usize);
    // FACEFLOW_RATE=1: motion compensation as the op does it, the phase rate between
    // the windows P images before and after (one-sided at the ends).
    let rate = std::env::var("FACEFLOW_RATE").is_ok().then(|| {
        let win = |f: usize| -> Vec<&[u16]> { (0..p).map(|k| sub.images[f + k].data.as_slice()).collect() };
        let before = first.checked_sub(p).unwrap_or(first);
        let after = if first + 2 * p <= sub.images.len() { first + p } else { first };
        dec.phase_rate((&win(before), before), (&win(after), after)).unwrap()
    });
    let m = match &rate {
        Some(r) => dec.compensated_phase(&imgs, first, r).unwrap(),
        None => dec.set_phase(&imgs, first, 0).unwrap(),
    };
    let gamma: Vec<f32> = (0..w * h).map(|i| m.gamma(i)).collect();
    write(&out.join("gamma.f32"), &gamma);
    write(&out.join("offset.f32"), &m.offset);
    write(&out.join("phase.f32"), &m.phase);
    let mask: Vec<u8> = m.mask.iter().map(|&b| b as u8).collect();
    write(&out.join("mask.u8"), &mask);
    let g = unwrap_spatial(&m.phase, &m.mask, w, h, &cfg.spatial).unwrap();
    write(&out.join("label.u32"), &g.label);
    write(&out.join("relorder.i32"), &g.order);
    let d = dec.decode_with(&imgs, first, None, rate.as_deref()).unwrap();
    let search = rig.fringes[0]
        .marker
        .as_ref()
        .and_then(|mk0| MarkerSearch::new(&rig.camera, &rig.projector, mk0, rig.fringes[0].period, &cfg.marker));
    for hit in search.iter().flat_map(|s| s.find(&m, &cfg.marker)) {
        let search = search.as_ref().unwrap();
        let go = search.group_orders(&hit, &m, &g, &cfg.marker);
        println!(
            "  candidate uv ({:.1}, {:.1}) depth {:.1} contrast {:.3} order {:?}",
            hit.camera_uv[0], hit.camera_uv[1], hit.depth, hit.contrast, go
        );
    }
    // Truth mesh.
    let text = std::fs::read_to_string(obj).unwrap();
    let (mut verts, mut faces) = (Vec::new(), Vec::new());
    for l in text.lines() {
        let t: Vec<&str> = l.split_whitespace().collect();
        match t.first() {
            Some(&"v") => verts.push([t[1].parse().unwrap(), t[2].parse().unwrap(), t[3].parse().unwrap()]),
            Some(&"f") => {
                let ix = |s: &str| s.split('/').next().unwrap().parse::<u32>().unwrap() - 1;
                faces.push([ix(t[1]), ix(t[2]), ix(t[3])]);
            }
            _ => {}
        }
    }
    let bvh = MeshBvh::new(&verts, &faces).unwrap();
    let pts: Vec<[f64; 3]> =
        (0..d.points.len()).map(|i| [d.points.x[i] as f64, d.points.y[i] as f64, d.points.z[i] as f64]).collect();
    let dist = point_distances(&bvh, &pts);
    let mut err = vec![f32::NAN; w * h];
    for i in 0..pts.len() {
        err[d.points.v[i] as usize * w + d.points.u[i] as usize] = dist[i] as f32;
    }
    write(&out.join("err.f32"), &err);
    let mut xyz = vec![f32::NAN; 3 * w * h];
    for i in 0..pts.len() {
        let q = d.points.v[i] as usize * w + d.points.u[i] as usize;
        xyz[3 * q] = d.points.x[i];
        xyz[3 * q + 1] = d.points.y[i];
        xyz[3 * q + 2] = d.points.z[i];
    }
    write(&out.join("xyz.f32"), &xyz);
    // Where the marker centre truly is: the projector ray through it meets the mesh.
    let mk = rig.fringes[0].marker.clone().unwrap_or(faceflow_nodes::rig::Marker {
        center: [rig.projector.cx, rig.projector.cy],
        arm: 40.0,
        width: 3.0,
    });
    let mut best: Option<(f64, [f64; 3])> = None;
    for f in &faces {
        let v: Vec<[f64; 3]> = f.iter().map(|&i| verts[i as usize]).collect();
        let q: Vec<Option<[f64; 2]>> = v.iter().map(|&x| rig.projector.project(x)).collect();
        if q.iter().any(|x| x.is_none()) {
            continue;
        }
        let q: Vec<[f64; 2]> = q.into_iter().map(|x| x.unwrap()).collect();
        let det = (q[1][0] - q[0][0]) * (q[2][1] - q[0][1]) - (q[2][0] - q[0][0]) * (q[1][1] - q[0][1]);
        if det.abs() < 1e-12 {
            continue;
        }
        let (px, py) = (mk.center[0] - q[0][0], mk.center[1] - q[0][1]);
        let b1 = (px * (q[2][1] - q[0][1]) - (q[2][0] - q[0][0]) * py) / det;
        let b2 = ((q[1][0] - q[0][0]) * py - px * (q[1][1] - q[0][1])) / det;
        if b1 < 0.0 || b2 < 0.0 || b1 + b2 > 1.0 {
            continue;
        }
        let x: [f64; 3] = std::array::from_fn(|k| v[0][k] * (1.0 - b1 - b2) + v[1][k] * b1 + v[2][k] * b2);
        let dz = rig.projector.to_projector_frame(x)[2];
        if best.is_none_or(|(b, _)| dz < b) {
            best = Some((dz, x));
        }
    }
    let truth_uv = best.and_then(|(_, x)| rig.camera.project(x));
    if let (Some(t), Some(search)) = (truth_uv, &search) {
        let sc = search.scores(&m, &cfg.marker);
        let mut near: Vec<(f64, f32)> = (0..search.len())
            .map(|i| (search.candidate(i).0[0] - t[0], sc[i]))
            .filter(|(du, _)| du.abs() < 4.0)
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        let txt: Vec<String> = near.iter().step_by(2).map(|(du, s)| format!("{du:.1}:{s:.2}")).collect();
        println!("  scores near truth: {}", txt.join(" "));
    }
    let n = dist.len().max(1);
    let over = dist.iter().filter(|&&e| e > 1.0).count();
    let mut sorted = dist.clone();
    sorted.sort_by(|a, b| a.total_cmp(b));
    println!(
        "{subject} frame {frame}: points {} over1mm {over} median {:.4} marker {:?} truth_marker {:?} (proj depth {:?}) stats groups {} marker {} dropped {}",
        dist.len(),
        sorted.get(n / 2).copied().unwrap_or(f64::NAN),
        d.stats.marker.as_ref().map(|m| (m.camera_uv, m.depth, m.contrast)),
        truth_uv,
        best.map(|b| b.0),
        d.stats.groups,
        d.stats.groups_marker,
        d.stats.groups_dropped
    );
}
