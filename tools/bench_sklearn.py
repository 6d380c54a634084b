#!/usr/bin/env python3
"""Time scikit-learn's LLE and scipy's RBFInterpolator on the inputs of
examples/bench_learn.rs (same closed-form data), so the ratios can be recorded.

    x[t, a] = sin(f_a s_t + p_a) + 0.01 sin(12.9898 t + 78.233 a),
    s_t = 3 t / (T - 1), f_a = 1 + 0.25 (a mod 7), p_a = 0.37 a.

Run from the repository root: python3 tools/bench_sklearn.py
"""
import time

import numpy as np
from scipy.interpolate import RBFInterpolator
from sklearn.manifold import LocallyLinearEmbedding


def data(frames, dims):
    t = np.arange(frames, dtype=float)[:, None]
    a = np.arange(dims)[None, :]
    s = 3.0 * t / (frames - 1)
    f = 1.0 + 0.25 * (a % 7)
    p = 0.37 * a
    return np.sin(f * s + p) + 0.01 * np.sin(12.9898 * t + 78.233 * a)


def timeit(fn, reps):
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main():
    x1 = data(150, 24000)
    t = timeit(lambda: LocallyLinearEmbedding(n_neighbors=8, n_components=3, reg=1e-3,
                                              eigen_solver="dense").fit_transform(x1), 5)
    print(f"sklearn lle 150x24000 dense: {t * 1e3:.1f} ms")
    x2 = data(10000, 300)
    for solver in ("arpack",):
        try:
            t = timeit(lambda: LocallyLinearEmbedding(n_neighbors=8, n_components=3, reg=1e-3,
                                                      eigen_solver=solver).fit_transform(x2), 1)
            print(f"sklearn lle 10000x300 {solver}: {t:.2f} s")
        except Exception as e:  # ARPACK may fail to converge on the singular M
            print(f"sklearn lle 10000x300 {solver}: failed ({e})")
    dims = 24000
    subjects = []
    for s in range(3):
        u = np.linspace(0, 1, 150)
        coords = np.stack([u, np.sin(2 * u + 0.1 * s), np.cos(3 * u)], 1)
        subjects.append((coords, data(150, dims)))
    t = timeit(lambda: [RBFInterpolator(c, y, kernel="thin_plate_spline", smoothing=1e-6, degree=1)
                        for c, y in subjects], 3)
    print(f"scipy RBFInterpolator 3 subjects x 150 frames, d=24000 (150 centres): {t * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
