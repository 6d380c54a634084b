#!/usr/bin/env python3
"""Time scikit-learn's LLE and scipy's RBFInterpolator (and a numpy least-squares GRBF
fit) on exactly the inputs of the criterion benches `lle` and `grbf` in
benches/kernels.rs (also those of nodes/examples/bench_learn.rs), and print the ratios
faceflow / reference from the criterion results of the same session.

Data (row-major frames x dims), closed form on both sides:

    x[t, a] = sin(f_a s_t + p_a) + 0.01 sin(12.9898 t + 78.233 a),
    s_t = 3 t / (T - 1), f_a = 1 + 0.25 (a mod 7), p_a = 0.37 a.

LLE: method="standard", n_neighbors=8, n_components=3, reg=1e-3, on 150 x 24,000 and
10,000 x 300. sklearn's eigen_solver="auto" picks "dense" for 150 frames and "arpack"
for 10,000 (n_samples > 200); both are timed at 150 frames, arpack at 10,000 (dense at
10,000 would be an O(T^3) eigendecomposition of a 10,000 x 10,000 matrix). The 10,000-
frame run is done in a subprocess with a timeout (default 600 s, --timeout).

GRBF (eq. 2): 3 subjects x 150 frames, d = 24,000 outputs (the motion above), unified
coordinates of subject s on [u, sin(2u + 0.1 s), cos(3u)], thin-plate r^2 log r with a
linear tail, lambda = 1e-6.
- faceflow's fit_grbf uses N = 30 centres shared by all subjects (on [u, sin 2u, cos 3u])
  and solves a regularised least-squares problem (more frames than centres). scipy's
  RBFInterpolator cannot do that: it places a centre at every data point. So:
  * `numpy grbf N=30` is the same algorithm as fit_grbf (null space of the side
    conditions, bending regulariser, SVD pseudo-inverse, then one product with the
    d outputs), compared with the bench `grbf_fit_3x24000`;
  * `numpy lstsq N=30` solves the same stacked least-squares system with
    numpy.linalg.lstsq on all d right-hand sides at once (a check that both give the
    same coefficients is printed);
  * `scipy RBFInterpolator` (kernel="thin_plate_spline", degree=1, smoothing=lambda,
    150 centres = the subject's frames) is compared with the bench
    `grbf_fit_3x24000_centres_at_data`, where fit_grbf gets each subject's own 150
    frames as centres: then both solve the smoothing-TPS system of the same size.

Run from the repository root, after `cargo bench --bench kernels -- 'lle|grbf'`:

    /work/scratch/venv/bin/python tools/bench_sklearn.py

One line per measurement (median of the repetitions), then the ratios.
"""
import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

K, E, REG, LAMBDA = 8, 3, 1e-3, 1e-6
GRBF_T, GRBF_D, GRBF_N = 150, 24000, 30


def data(frames, dims):
    t = np.arange(frames, dtype=float)[:, None]
    a = np.arange(dims)[None, :]
    s = 3.0 * t / (frames - 1)
    f = 1.0 + 0.25 * (a % 7)
    p = 0.37 * a
    return np.sin(f * s + p) + 0.01 * np.sin(12.9898 * t + 78.233 * a)


def timeit(fn, reps, warm=True):
    if warm:
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), ts


def sk_lle(x, solver):
    from sklearn.manifold import LocallyLinearEmbedding

    return LocallyLinearEmbedding(method="standard", n_neighbors=K, n_components=E, reg=REG,
                                  eigen_solver=solver).fit_transform(x)


# ---- GRBF problem -------------------------------------------------------------------

def subject_coords(s):
    u = np.linspace(0.0, 1.0, GRBF_T)
    return np.stack([u, np.sin(2 * u + 0.1 * s), np.cos(3 * u)], 1)


def mean_centres(n):
    u = np.linspace(0.0, 1.0, n)
    return np.stack([u, np.sin(2 * u), np.cos(3 * u)], 1)


def phi_sq(r2):
    out = np.zeros_like(r2)
    m = r2 > 0
    out[m] = 0.5 * r2[m] * np.log(r2[m])
    return out


def sq_dists(a, b):
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


def tps_system(centres, pts, lam):
    """The stacked least-squares matrix of nodes/src/learn/kernel/tps.rs and the map
    from its solution back to [w; a]."""
    n, e = centres.shape
    t = pts.shape[0]
    pc = np.hstack([np.ones((n, 1)), centres])
    u, s, _ = np.linalg.svd(pc, full_matrices=True)
    rank = int((s > 1e-10 * s[0]).sum())
    q2 = u[:, rank:]
    nz = n - rank
    a = phi_sq(sq_dists(pts, centres))
    px = np.hstack([np.ones((t, 1)), pts])
    rows = [np.hstack([a @ q2, px])]
    if lam > 0:
        r = q2.T @ phi_sq(sq_dists(centres, centres)) @ q2
        ev, evec = np.linalg.eigh(0.5 * (r + r.T))
        g = np.sqrt(lam) * np.sqrt(np.maximum(ev, 0.0))
        rows.append(np.hstack([(evec * g).T, np.zeros((nz, e + 1))]))
    return np.vstack(rows), q2, nz


def tps_operator(centres, pts, lam, rcond=1e-12):
    st, q2, nz = tps_system(centres, pts, lam)
    t = pts.shape[0]
    us, sig, vt = np.linalg.svd(st, full_matrices=False)
    inv = np.where(sig > rcond * sig[0], 1.0 / sig, 0.0)
    small = (vt.T * inv) @ us[:t].T
    return np.vstack([q2 @ small[:nz], small[nz:]])


def grbf_numpy(centres, subjects, lam):
    # B^s = (S Y)^T, d x (N + e + 1), as fit_grbf returns it.
    return [np.ascontiguousarray((tps_operator(centres, c, lam) @ y).T) for c, y in subjects]


def grbf_lstsq(centres, subjects, lam):
    out = []
    for c, y in subjects:
        st, q2, nz = tps_system(centres, c, lam)
        rhs = np.vstack([y, np.zeros((st.shape[0] - y.shape[0], y.shape[1]))])
        z = np.linalg.lstsq(st, rhs, rcond=1e-12)[0]
        out.append(np.ascontiguousarray(np.vstack([q2 @ z[:nz], z[nz:]]).T))
    return out


# ---- criterion results ----------------------------------------------------------------

def criterion_median(group, bench):
    path = os.path.join("target", "criterion", group, bench, "new", "estimates.json")
    try:
        with open(path) as f:
            est = json.load(f)
    except OSError:
        return None, None
    return est["median"]["point_estimate"] * 1e-9, os.path.getmtime(path)


def lle_10000_child():
    x = data(10000, 300)
    t0 = time.perf_counter()
    sk_lle(x, "arpack")
    first = time.perf_counter() - t0
    ts = [first]
    if first < 20.0:  # cheap enough: two more runs
        ts += timeit(lambda: sk_lle(x, "arpack"), 2, warm=False)[1]
    print(json.dumps(ts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds for sklearn LLE 10000x300")
    ap.add_argument("--child-lle10000", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child_lle10000:
        lle_10000_child()
        return

    import scipy
    import sklearn
    from scipy.interpolate import RBFInterpolator
    try:
        from threadpoolctl import threadpool_info
        blas = ", ".join(f"{i['internal_api']} {i.get('num_threads')} threads" for i in threadpool_info())
    except ImportError:
        blas = "?"
    print(f"date {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}; load average "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}; numpy {np.__version__}, scipy "
          f"{scipy.__version__}, scikit-learn {sklearn.__version__}; {blas}", flush=True)

    ref = {}
    x1 = data(150, 24000)
    for solver in ("dense", "arpack"):
        t, _ = timeit(lambda: sk_lle(x1, solver), 5)
        ref[("lle_150x24000", solver)] = t
        note = " (sklearn's auto choice)" if solver == "dense" else ""
        print(f"sklearn lle 150x24000 k={K} e={E} {solver}{note}: {t * 1e3:.1f} ms", flush=True)

    try:
        out = subprocess.run([sys.executable, __file__, "--child-lle10000"], capture_output=True,
                             text=True, timeout=args.timeout, check=True)
        ts = json.loads(out.stdout.strip().splitlines()[-1])
        t = float(np.median(ts))
        ref[("lle_10000x300", "arpack")] = t
        print(f"sklearn lle 10000x300 k={K} e={E} arpack (sklearn's auto choice): {t:.2f} s "
              f"(runs {', '.join(f'{v:.2f}' for v in ts)} s)", flush=True)
    except subprocess.TimeoutExpired:
        print(f"sklearn lle 10000x300 k={K} e={E} arpack: did not finish within {args.timeout:.0f} s "
              "(killed)", flush=True)
    except subprocess.CalledProcessError as e:  # ARPACK may fail to converge on the singular M
        msg = (e.stderr or "").strip().splitlines()
        print(f"sklearn lle 10000x300 k={K} e={E} arpack: failed ({msg[-1] if msg else e})", flush=True)

    y = data(GRBF_T, GRBF_D)
    subjects = [(subject_coords(s), y) for s in range(3)]
    centres = mean_centres(GRBF_N)
    t, _ = timeit(lambda: grbf_numpy(centres, subjects, LAMBDA), 5)
    ref[("grbf_fit_3x24000", "numpy")] = t
    print(f"numpy grbf N={GRBF_N} (fit_grbf's algorithm) 3 subjects x {GRBF_T} frames, d={GRBF_D}: "
          f"{t * 1e3:.1f} ms", flush=True)
    t, _ = timeit(lambda: grbf_lstsq(centres, subjects, LAMBDA), 3)
    ref[("grbf_fit_3x24000", "lstsq")] = t
    print(f"numpy lstsq N={GRBF_N} 3 subjects x {GRBF_T} frames, d={GRBF_D}: {t * 1e3:.1f} ms", flush=True)
    b1, b2 = grbf_numpy(centres, subjects, LAMBDA), grbf_lstsq(centres, subjects, LAMBDA)
    rel = max(np.linalg.norm(p - q) / np.linalg.norm(q) for p, q in zip(b1, b2))
    fit = max(np.abs(np.hstack([phi_sq(sq_dists(c, centres)), np.ones((GRBF_T, 1)), c]) @ b.T - yy).max()
              for (c, yy), b in zip(subjects, b1))
    print(f"  check: numpy operator vs lstsq coefficients, relative difference {rel:.1e}; "
          f"max training residual {fit:.1e}", flush=True)
    t, _ = timeit(lambda: [RBFInterpolator(c, yy, kernel="thin_plate_spline", degree=1, smoothing=LAMBDA)
                           for c, yy in subjects], 3)
    ref[("grbf_fit_3x24000_centres_at_data", "scipy")] = t
    print(f"scipy RBFInterpolator 3 subjects x {GRBF_T} frames, d={GRBF_D} ({GRBF_T} centres each = "
          f"the frames): {t * 1e3:.1f} ms", flush=True)

    print("ratios faceflow / reference (criterion medians from target/criterion; < 1 means "
          "faceflow is faster; speed-up = 1 / ratio):")
    pairs = [
        ("lle", "lle_150x24000", "dense", "sklearn dense"),
        ("lle", "lle_150x24000", "arpack", "sklearn arpack"),
        ("lle", "lle_10000x300", "arpack", "sklearn arpack"),
        ("grbf", "grbf_fit_3x24000", "numpy", "numpy N=30 (same algorithm)"),
        ("grbf", "grbf_fit_3x24000", "lstsq", "numpy lstsq N=30"),
        ("grbf", "grbf_fit_3x24000_centres_at_data", "scipy", "scipy RBFInterpolator, 150 centres"),
        ("grbf", "grbf_fit_3x24000", "scipy", "scipy RBFInterpolator, 150 centres (not like for like)"),
    ]
    for group, bench, key, label in pairs:
        ours, mtime = criterion_median(group, bench)
        theirs = ref.get((bench if key != "scipy" else "grbf_fit_3x24000_centres_at_data", key))
        if ours is None:
            print(f"  {bench} vs {label}: no criterion result (run cargo bench first)")
        elif theirs is None:
            print(f"  {bench} ({ours * 1e3:.1f} ms) vs {label}: no reference time")
        else:
            age = time.time() - mtime
            print(f"  {bench} {ours * 1e3:.2f} ms vs {label} {theirs * 1e3:.2f} ms: ratio {ours / theirs:.3f}, "
                  f"speed-up {theirs / ours:.1f}x (criterion result {age / 60:.0f} min old)")


if __name__ == "__main__":
    main()
