#!/usr/bin/env python3
"""Reference comparison for the FFD registration (issue 5, point 7).

Runs trimesh's optimal-step non-rigid ICP (Amberg et al. 2007,
``trimesh.registration.nricp_amberg``) on the problem written by
``cargo run --release -p faceflow-nodes --example dump_problem -- DIR``, and
reports its surface error and time next to the FFD fit stored in the same
folder. Both meshes are measured the same way: the distance from each
vertex to the ground-truth warped surface (``truth.obj``), over vertices whose
closest truth point is not on the truth mesh's border.

Usage: python tools/nricp_baseline.py DIR
"""
import json
import sys
import time

import numpy as np
import trimesh
from scipy.spatial import cKDTree


def surface_error(verts, truth, tree, normals):
    """Point-to-plane distance to the nearest vertex of the dense truth mesh
    (0.4 mm spacing, so this equals the distance to the surface to second
    order), over vertices whose nearest truth vertex is not on its border."""
    _, idx = tree.query(verts)
    d = np.abs(np.einsum("ij,ij->i", verts - truth.vertices[idx], normals[idx]))
    lo = truth.vertices.min(axis=0)
    hi = truth.vertices.max(axis=0)
    foot = truth.vertices[idx]
    inner = (
        (foot[:, 0] > lo[0] + 1.0)
        & (foot[:, 0] < hi[0] - 1.0)
        & (foot[:, 1] > lo[1] + 1.0)
        & (foot[:, 1] < hi[1] - 1.0)
    )
    d = d[inner]
    return float(d.mean()), float(np.percentile(d, 99)), int(inner.sum())


def main():
    folder = sys.argv[1] if len(sys.argv) > 1 else "/tmp/faceflow_register_problem"
    model = trimesh.load(f"{folder}/model.obj", process=False)
    truth = trimesh.load(f"{folder}/truth.obj", process=False)
    scan = np.loadtxt(f"{folder}/scan.xyz")
    lm = np.loadtxt(f"{folder}/landmarks.txt")
    lm_idx = lm[:, 0].astype(int)
    lm_pos = lm[:, 1:4]
    ffd = trimesh.load(f"{folder}/ffd_fit.obj", process=False)
    ffd_info = json.load(open(f"{folder}/ffd_fit.json"))

    tree = cKDTree(truth.vertices)
    normals = truth.vertex_normals
    err = lambda v: surface_error(np.asarray(v), truth, tree, normals)
    rows = []
    m0 = err(model.vertices)
    rows.append(("undeformed model", m0, None))
    rows.append(("FFD default (faceflow)", err(ffd.vertices), ffd_info["seconds"]))
    try:
        trk = trimesh.load(f"{folder}/ffd_tracking.obj", process=False)
        trk_info = json.load(open(f"{folder}/ffd_tracking.json"))
        rows.append(("FFD tracking preset", err(trk.vertices), trk_info["seconds"]))
    except FileNotFoundError:
        pass

    # trimesh's default schedule, with the landmarks weighted as in its docs;
    # the scan is a point cloud (no faces), so closest points come from a
    # k-d tree and normals are estimated from 8 neighbours.
    steps = [
        # ws (smoothness), wl (landmarks), wn (normals), max_iter
        [0.01, 10, 0.5, 10],
        [0.02, 5, 0.5, 10],
        [0.03, 2.5, 0.5, 10],
        [0.01, 0, 0.0, 10],
    ]
    t = time.perf_counter()
    out = trimesh.registration.nricp_amberg(
        model,
        scan,
        source_landmarks=lm_idx,
        target_positions=lm_pos,
        steps=steps,
        # trimesh measures the threshold after scaling the model to its bounding-box
        # diagonal (Trimesh.scale), so 5 mm is 5 / scale in its units.
        distance_threshold=5.0 / model.scale,
        use_faces=False,
    )
    dt = time.perf_counter() - t
    rows.append(("nricp_amberg (trimesh)", err(out), dt))
    lm_res = np.linalg.norm(out[lm_idx] - lm_pos, axis=1).max()
    ffd_lm = np.linalg.norm(ffd.vertices[lm_idx] - lm_pos, axis=1).max()

    print(f"model {len(model.vertices)} vertices, scan {len(scan)} points, {len(lm_idx)} landmarks")
    print(f"{'method':26s} {'mean (mm)':>10s} {'p99 (mm)':>10s} {'time (s)':>9s}")
    for name, (mean, p99, n), sec in rows:
        ts = f"{sec:9.2f}" if sec is not None else " " * 9
        print(f"{name:26s} {mean:10.4f} {p99:10.4f} {ts}")
    print(f"max landmark residual: FFD {ffd_lm:.2e} mm, nricp_amberg {lm_res:.2e} mm")


if __name__ == "__main__":
    main()
