#!/usr/bin/env python3
"""Compare faceflow (fringe)'s quality-guided spatial unwrapping with scikit-image.

Usage:
    cargo run --release -p faceflow-nodes --example dump_unwrap -- DIR
    python tools/compare_unwrap.py DIR

For every case dumped by the example (raw little-endian float32 wrapped phase, uint8
mask, the Rust unwrapping and a JSON side file with sizes and Rust timings), this runs
`skimage.restoration.unwrap_phase` on the same wrapped phase and mask, checks that the
two results differ by a constant multiple of 2 pi on each 4-connected component of the
mask, and times scikit-image on the same machine. Prints one line per case and
the speed ratio.
"""
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage
from skimage.restoration import unwrap_phase


def load(d: Path, name: str):
    meta = json.loads((d / f"{name}.json").read_text())
    w, h = meta["width"], meta["height"]
    wrapped = np.fromfile(d / f"{name}.wrapped.f32", dtype="<f4").reshape(h, w)
    mask = np.fromfile(d / f"{name}.mask.u8", dtype=np.uint8).reshape(h, w).astype(bool)
    rust = {k: np.fromfile(d / f"{name}.{k}.f32", dtype="<f4").reshape(h, w) for k in ("rust", "rust12")}
    return meta, wrapped, mask, rust


def agreement(a, b, mask):
    """Fraction of valid pixels whose (a - b) / 2pi equals the modal integer of their
    4-connected component; also the largest distance from an integer."""
    labels, n = ndimage.label(mask)
    k = (a.astype(np.float64) - b.astype(np.float64)) / (2 * np.pi)
    kr = np.rint(k)
    frac_err = float(np.abs(k - kr)[mask].max()) if mask.any() else 0.0
    agree = 0
    for lab in range(1, n + 1):
        sel = labels == lab
        vals, counts = np.unique(kr[sel], return_counts=True)
        agree += counts.max()
    return agree / max(mask.sum(), 1), frac_err, n


def main():
    d = Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/unwrap_cmp")
    names = sorted(p.name[: -len(".json")] for p in d.glob("*.json"))
    for name in names:
        meta, wrapped, mask, rust = load(d, name)
        ma = np.ma.array(wrapped.astype(np.float64), mask=~mask)
        sk = unwrap_phase(ma)
        times = []
        for _ in range(5):
            t = time.perf_counter()
            unwrap_phase(ma)
            times.append(time.perf_counter() - t)
        sk_ms = 1e3 * float(np.median(times))
        skd = np.ma.getdata(sk)
        line = [f"{name}: {int(mask.sum())} valid px, {meta['groups']} groups;"]
        for key in ("rust", "rust12"):
            frac, err, ncomp = agreement(skd, rust[key], mask)
            line.append(f"{key} agrees on {100 * frac:.4f}% (max non-integer {err:.2e})")
        r2 = meta["rust_ms_2threads"]
        line.append(
            f"skimage {sk_ms:.1f} ms, rust {meta['rust_ms_1thread']:.1f} ms (1 thread) / "
            f"{r2:.1f} ms (2 threads) / {meta['rust12_ms_2threads']:.1f} ms (key_bits 12): "
            f"ratio {sk_ms / r2:.1f}x"
        )
        print(" ".join(line))


if __name__ == "__main__":
    main()
