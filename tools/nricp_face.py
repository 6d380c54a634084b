#!/usr/bin/env python3
"""Reference comparison on a real face frame (issue 5, point 7).

Runs trimesh's optimal-step non-rigid ICP (Amberg et al. 2007,
``trimesh.registration.nricp_amberg``) on the problem ``fit.initial`` solves for
subject s1, frame 0 of ``tests/graphs/fit.toml``, from the same rigidly aligned start
(landmark similarity + rigid ICP) with the same landmarks, and measures it and
faceflow's FFD fit with one metric.

Prepare (from the repository root):
    ./target/release/faceflow run -j 2 tools/nricp-face.toml
    cargo run --release -p faceflow-nodes --example dump_face_problem
Then:
    OPENBLAS_NUM_THREADS=2 OMP_NUM_THREADS=2 python3 tools/nricp_face.py [DIR]
DIR defaults to tools/out/nricp-face/problem. With --check, each nricp result is also
measured by eval.tracking itself (the example's --eval mode), as a cross-check;
--variants adds the intermediate schedules between the defaults and the tuned one;
--grid adds the defaults against the decoded points triangulated along the pixel grid.
Each result is written to DIR as an OBJ named after its row.

Besides the distance, two columns say how much a fit distorts the model (which the
distance cannot see): "folds", triangles whose normal turned by more than 90 degrees
from the rigid start, and "strain", the 99th percentile of |log(edge length / start
edge length)|.

The metric (eval.tracking's rule, re-implemented here): every model vertex is anchored
to its closest point on the truth mesh (point to triangle); it counts when that
triangle lies in the face region (all three vertices below ``face_vertices``), faces
the camera (its normal points toward the origin of the camera frame), and the anchor
lies within ``observed_mm`` of a decoded point (the surface the capture saw). The
error is the distance vertex -> anchor; reported: mean and the 99th percentile by the
nearest-rank rule, over each mesh's own counted vertices ("own"), and over the
vertices every method counts ("common"). Landmark residual: distance of each
constrained vertex from its 3-D target (max and mean).
"""
import json
import os
import subprocess
import sys
import time

import numpy as np
import pyarrow.ipc as ipc
import trimesh
from scipy.spatial import cKDTree

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

# trimesh's default schedule (nricp_amberg with steps=None): rows are
# (ws smoothness, wl landmark weight, wn normal weighting exponent, max iterations).
# Coordinates are normalised by the source's bounding-box diagonal (about 250 mm here),
# and the smoothness term weights edges by 1 / edge length in those units.
DEFAULT_STEPS = [
    [0.01, 10, 0.5, 10],
    [0.02, 5, 0.5, 10],
    [0.03, 2.5, 0.5, 10],
    [0.01, 0, 0.0, 10],
]
# Tuned (by hand, on this frame: see nricp_face_result.txt for the variants tried):
# Amberg's coarse-to-fine stiffness, stiff first and then relaxed well below the
# default's floor of 0.01, the landmarks kept in every step (the default drops them in
# its last step, so they drift), and matches trimmed at 0.04 (about 10 mm, fit.initial's
# max_distance_mm) instead of 0.1 (about 27 mm).
TUNED_STEPS = [
    [1.0, 10, 0.5, 10],
    [0.3, 10, 0.5, 10],
    [0.1, 10, 0.5, 10],
    [0.03, 10, 0.5, 10],
    [0.01, 10, 0.5, 10],
    [0.003, 10, 0.5, 10],
    [0.001, 10, 0.5, 10],
]


def load_obj(path):
    return trimesh.load(path, process=False, maintain_order=True)


def grid_mesh(points_arrow, scan, max_edge_mm=3.0):
    """The decoded points triangulated along the camera's pixel grid (each 2 x 2 block
    of decoded pixels gives two triangles; no edge longer than max_edge_mm), so nricp
    can match points to a surface rather than to the nearest decoded point."""
    t = ipc.open_file(points_arrow).read_all()
    u = np.asarray(t["u"]).astype(np.int64)
    v = np.asarray(t["v"]).astype(np.int64)
    xyz = np.stack([np.asarray(t[c]).astype(np.float64) for c in "xyz"], axis=1)
    assert len(xyz) == len(scan) and np.abs(xyz - scan).max() < 1e-3, "points.arrow is not scan.xyz"
    w = int(u.max()) + 2
    index = {k: i for i, k in enumerate(v * w + u)}
    tris = []
    for i, k in enumerate(v * w + u):
        a, b, c, d = i, index.get(k + 1), index.get(k + w), index.get(k + w + 1)
        for tri in ((a, c, b), (b, c, d)):
            if None not in tri:
                tris.append(tri)
    tris = np.array(tris, dtype=np.int64)
    p = xyz[tris]
    edge = np.max(np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2), axis=1)
    tris = tris[edge <= max_edge_mm]
    # Wind every triangle toward the camera (the origin), as the model's outside faces.
    p = xyz[tris]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    away = np.einsum("ij,ij->i", n, -p.mean(axis=1)) < 0
    tris[away] = tris[away][:, [0, 2, 1]]
    return trimesh.Trimesh(xyz, tris, process=False)


class Metric:
    """eval.tracking's surface distance, re-implemented (see the module docstring)."""

    def __init__(self, truth, scan, face_vertices, observed_mm):
        self.truth = truth
        tri = truth.triangles
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        centre = tri.mean(axis=1)
        in_face = np.all(truth.faces < face_vertices, axis=1)
        self.facing = in_face & (np.einsum("ij,ij->i", n, -centre) > 0)
        self.scan_tree = cKDTree(scan)
        self.observed_mm = observed_mm

    def distances(self, verts):
        verts = np.asarray(verts, dtype=np.float64)
        q, d, tid = trimesh.proximity.closest_point(self.truth, verts)
        # A closest point on an edge or a vertex is as close on every triangle there;
        # eval.tracking's hierarchy takes the lowest triangle index among those (and
        # whether the vertex counts depends on that triangle): the same rule here, with
        # equal meaning within 1e-9 mm.
        tri = self.truth.triangles
        bary = trimesh.triangles.points_to_barycentric(tri[tid], q)
        vf = self.truth.vertex_faces
        for i in np.where((bary < 1e-6).any(axis=1))[0]:
            cands = np.unique(vf[self.truth.faces[tid[i]]].ravel())
            cands = cands[cands >= 0]
            cp = trimesh.triangles.closest_point(tri[cands], np.repeat(verts[i][None], len(cands), axis=0))
            dd = np.linalg.norm(cp - verts[i], axis=1)
            k = np.flatnonzero(dd <= dd.min() + 1e-9)[np.argmin(cands[dd <= dd.min() + 1e-9])]
            tid[i], q[i], d[i] = cands[k], cp[k], dd[k]
        counted = self.facing[tid]
        dscan, _ = self.scan_tree.query(q)
        counted &= dscan <= self.observed_mm
        return d, counted


def mesh_quality(verts, start):
    """How much a fit distorts the model: triangles whose normal turned by more than
    90 degrees from the rigid start (folds), and the 99th percentile of |log(edge length
    / start edge length)| (strain)."""
    tri0 = start.triangles
    tri = np.asarray(verts)[start.faces]
    n0 = np.cross(tri0[:, 1] - tri0[:, 0], tri0[:, 2] - tri0[:, 0])
    n1 = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flipped = int((np.einsum("ij,ij->i", n0, n1) < 0).sum())
    e = start.edges_unique
    l0 = np.linalg.norm(start.vertices[e[:, 0]] - start.vertices[e[:, 1]], axis=1)
    l1 = np.linalg.norm(np.asarray(verts)[e[:, 0]] - np.asarray(verts)[e[:, 1]], axis=1)
    strain = np.abs(np.log(np.maximum(l1, 1e-12) / l0))
    return flipped, nearest_rank(np.sort(strain), 0.99)


def nearest_rank(sorted_d, q):
    if len(sorted_d) == 0:
        return 0.0
    k = min(max(int(np.ceil(q * len(sorted_d))), 1), len(sorted_d))
    return float(sorted_d[k - 1])


def summary(d):
    s = np.sort(d)
    return float(s.mean()), nearest_rank(s, 0.99), len(s)


def faceflow_eval(folder, obj_path):
    exe = os.path.join(ROOT, "target/release/examples/dump_face_problem")
    out = subprocess.run([exe, "--eval", os.path.dirname(folder), obj_path], check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    check = "--check" in sys.argv
    folder = os.path.abspath(args[0] if args else os.path.join(HERE, "out/nricp-face/problem"))
    start = load_obj(f"{folder}/model_rigid.obj")
    ffd = load_obj(f"{folder}/faceflow_fit.obj")
    truth = load_obj(f"{folder}/truth.obj")
    scan = np.loadtxt(f"{folder}/scan.xyz")
    lm_idx = np.loadtxt(f"{folder}/landmarks.txt", usecols=0, dtype=np.int64)
    lm_pos = np.loadtxt(f"{folder}/landmarks.txt", usecols=(1, 2, 3))
    tinfo = json.load(open(f"{folder}/truth.json"))
    finfo = json.load(open(f"{folder}/faceflow_fit.json"))
    ff_mask = np.loadtxt(f"{folder}/faceflow_eval_mask.txt", dtype=np.int64).astype(bool)
    metric = Metric(truth, scan, tinfo["face_vertices"], tinfo["observed_mm"])
    print(
        f"model {len(start.vertices)} vertices, {len(start.faces)} triangles; scan {len(scan)} points; "
        f"{len(lm_idx)} landmarks; truth {len(truth.vertices)} vertices; "
        f"BLAS threads {os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}"
    )

    runs = [("rigid start (landmarks + ICP)", start.vertices, None, None)]
    runs.append(
        (
            "faceflow fit.initial FFD",
            ffd.vertices,
            finfo["seconds_ffd"],
            f"CPU {finfo['cpu_seconds_ffd']:.1f} s; whole op {finfo['seconds_op']:.2f} s, CPU {finfo['cpu_seconds_op']:.1f} s",
        )
    )
    # The scan is a point cloud: nricp matches each vertex to its nearest decoded point
    # (use_faces=False; normals from 8 neighbours). --grid adds the default schedule
    # against the decoded points triangulated along the pixel grid (point to triangle).
    configs = [
        ("nricp library defaults", None, dict(use_faces=False), scan),
        ("nricp tuned schedule", TUNED_STEPS, dict(distance_threshold=0.04, use_faces=False), scan),
    ]
    if "--variants" in sys.argv:
        # The steps towards the tuned schedule, to show what each change does.
        configs += [
            ("variant: defaults, trim 0.04", DEFAULT_STEPS, dict(distance_threshold=0.04, use_faces=False), scan),
            ("variant: tuned to 0.01", TUNED_STEPS[:5], dict(distance_threshold=0.04, use_faces=False), scan),
            ("variant: tuned to 0.003", TUNED_STEPS[:6], dict(distance_threshold=0.04, use_faces=False), scan),
            (
                "variant: tuned to 0.01, wn 0",
                [[a, b, 0.0, d] for a, b, _, d in TUNED_STEPS[:5]],
                dict(distance_threshold=0.04, use_faces=False),
                scan,
            ),
        ]
    if "--grid" in sys.argv:
        target_mesh = grid_mesh(os.path.join(os.path.dirname(folder), "points.arrow"), scan)
        print(f"grid mesh of the decoded points: {len(target_mesh.faces)} triangles")
        configs.append(("nricp defaults, grid mesh", None, {}, target_mesh))
    for name, steps, kw, target in configs:
        src = load_obj(f"{folder}/model_rigid.obj")
        tgt = target.copy() if hasattr(target, "copy") else np.array(target)
        t0, c0 = time.perf_counter(), time.process_time()
        out = trimesh.registration.nricp_amberg(
            src, tgt, source_landmarks=lm_idx, target_positions=lm_pos, steps=steps, **kw
        )
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        out = np.asarray(out, dtype=np.float64)
        slug = "".join(ch if ch.isalnum() or ch == "." else "_" for ch in name)
        path = f"{folder}/{slug}.obj"
        trimesh.Trimesh(out, src.faces, process=False).export(path)
        runs.append((name, out, dt, f"CPU {dc:.1f} s", path))

    measured = []
    for r in runs:
        d, counted = metric.distances(np.asarray(r[1]))
        measured.append((d, counted))
    common = np.logical_and.reduce([m[1] for m in measured])

    # The metric against eval.tracking's own figure and vertex set for faceflow's mesh.
    d_ff, c_ff = measured[1]
    ev = finfo["eval_tracking"]
    mean, p99, n = summary(d_ff[c_ff])
    print(
        f"metric check on faceflow's mesh: python mean {mean:.4f} p99 {p99:.4f} over {n}; "
        f"eval.tracking mean {ev['surface_mean_mm']:.4f} p99 {ev['surface_p99_mm']:.4f} over {int(ev['vertices'])}; "
        f"counted sets differ in {int((c_ff != ff_mask).sum())} vertices"
    )
    mean, p99, n = summary(d_ff[ff_mask])
    print(f"python distances over eval.tracking's own counted set: mean {mean:.4f} p99 {p99:.4f} over {n}")

    # The floor: how far the decoded points themselves lie from the truth (every 10th
    # point whose closest truth point counts by the same rule).
    sd, sc = metric.distances(scan[::10])
    fm, fp, fn = summary(sd[sc])
    print(f"decoded points to truth (noise floor): mean {fm:.4f} p99 {fp:.4f} over {fn} points")

    print(f"\ncommon set: {int(common.sum())} vertices counted for every mesh")
    hdr = f"{'method':32s} {'own mean':>8s} {'own p99':>8s} {'own n':>6s} {'com mean':>8s} {'com p99':>8s} {'lm max':>8s} {'lm mean':>8s} {'folds':>5s} {'strain':>6s} {'time s':>7s}"
    print(hdr)
    results = []
    for r, (d, counted) in zip(runs, measured):
        om, op, on = summary(d[counted])
        cm, cp, _ = summary(d[common])
        lres = np.linalg.norm(np.asarray(r[1])[lm_idx] - lm_pos, axis=1)
        ts = f"{r[2]:7.2f}" if r[2] is not None else " " * 7
        extra = r[3] or ""
        folds, strain = mesh_quality(r[1], start)
        print(
            f"{r[0]:32s} {om:8.4f} {op:8.4f} {on:6d} {cm:8.4f} {cp:8.4f} {lres.max():8.2e} {lres.mean():8.2e} "
            f"{folds:5d} {strain:6.3f} {ts}  {extra}"
        )
        results.append(r)
    if check:
        for r in results[2:]:
            e = faceflow_eval(folder, r[4])
            print(f"eval.tracking on {r[0]}: mean {e['surface_mean_mm']:.4f} p99 {e['surface_p99_mm']:.4f} over {int(e['vertices'])}")


if __name__ == "__main__":
    main()
