#!/usr/bin/env python3
"""Compare faceflow (learn)'s LLE with scikit-learn's LocallyLinearEmbedding(method="standard",
eigen_solver="dense") on several data sets, by the orthogonal Procrustes residual
(sign and rotation allowed, no scale): |A Q - B|_F / |B|_F.

Run from the repository root after `cargo build --release --example lle_cli -p faceflow-nodes`:
    python3 tools/compare_lle.py [path/to/lle_cli]
"""
import os
import subprocess
import sys
import tempfile

import numpy as np
from scipy.linalg import orthogonal_procrustes
from sklearn.datasets import make_s_curve, make_swiss_roll
from sklearn.manifold import LocallyLinearEmbedding

CLI = sys.argv[1] if len(sys.argv) > 1 else "target/release/examples/lle_cli"


def datasets():
    rng = np.random.RandomState(0)
    x, _ = make_swiss_roll(800, noise=0.05, random_state=1)
    yield "swiss roll 800x3", x, 12, 2
    x, _ = make_s_curve(600, noise=0.02, random_state=2)
    yield "S-curve 600x3", x, 10, 2
    t = np.linspace(0, 4 * np.pi, 400)
    basis = rng.randn(3, 50)
    helix = np.stack([np.cos(t), np.sin(t), 0.2 * t], 1) @ basis + 0.01 * rng.randn(400, 50)
    yield "noisy helix 400x50", helix, 10, 3
    # A smile-like 1-D trajectory: 150 frames of 1000 nodes (3000 dims), neutral -> smile
    # with a nonlinear intensity curve and a second shape entering quadratically.
    T, d = 150, 3000
    s = np.linspace(0, 1, T)
    c = 0.5 - 0.5 * np.cos(np.pi * s)
    shape1 = rng.randn(d)
    shape2 = rng.randn(d)
    base = rng.randn(d) * 10
    smile = base + np.outer(c, shape1) + np.outer(c ** 2, shape2) + 1e-3 * rng.randn(T, d)
    yield "smile-like 150x3000", smile, 8, 3


def run_ours(x, k, e, solver):
    with tempfile.TemporaryDirectory() as tmp:
        fin, fout = os.path.join(tmp, "in.bin"), os.path.join(tmp, "out.bin")
        np.ascontiguousarray(x, dtype="<f8").tofile(fin)
        out = subprocess.run(
            [CLI, fin, fout, str(x.shape[0]), str(x.shape[1]), str(k), "0.001", str(e), solver],
            check=True, capture_output=True, text=True)
        y = np.fromfile(fout, dtype="<f8").reshape(x.shape[0], e)
        return y, out.stdout.strip()


def main():
    print("| data | k | e | solver | Procrustes residual vs sklearn dense | sklearn on row-permuted data vs sklearn (rounding floor) |")
    print("|---|---|---|---|---|---|")
    worst = 0.0
    for name, x, k, e in datasets():
        ref = LocallyLinearEmbedding(n_neighbors=k, n_components=e, reg=1e-3,
                                     method="standard", eigen_solver="dense").fit_transform(x)
        perm = np.random.RandomState(5).permutation(x.shape[0])
        refp = np.empty_like(ref)
        refp[perm] = LocallyLinearEmbedding(n_neighbors=k, n_components=e, reg=1e-3,
                                            method="standard", eigen_solver="dense").fit_transform(x[perm])
        q, _ = orthogonal_procrustes(refp, ref)
        floor = np.linalg.norm(refp @ q - ref) / np.linalg.norm(ref)
        for solver in ("dense", "sparse"):
            y, info = run_ours(x, k, e, solver)
            q, _ = orthogonal_procrustes(y, ref)
            res = np.linalg.norm(y @ q - ref) / np.linalg.norm(ref)
            worst = max(worst, res) if solver == "dense" else worst
            print(f"| {name} | {k} | {e} | {solver} | {res:.2e} | {floor:.2e} |")
    print(f"worst dense residual: {worst:.2e}")


if __name__ == "__main__":
    main()
