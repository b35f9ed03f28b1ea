"""Benchmark of sct_core.bev.encode_bev on a 120k-point scan (target: <= 5 ms median on the 2-core CPU).

Also times two plain-numpy alternatives that were considered (exact two-pass ``np.maximum.at``, and an
argsort by height with last-write-wins assignment), so the choice can be re-checked on a new machine.

    .venv/bin/python benchmarks/bench_bev.py
"""

from __future__ import annotations

import math

import numpy as np
from _common import emit, emit_machine, kitti_scan, timeit

from sct_core.bev import BevConfig, encode_bev, pillar_centres, points_to_pixels

CFG = BevConfig()


def _inside_pixels(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows, cols, inside = points_to_pixels(points, CFG)
    return points[inside], rows[inside] * CFG.size[1] + cols[inside]


def encode_maximum_at(points: np.ndarray) -> np.ndarray:
    """Alternative: exact two-pass ufunc.at (z max, then the brightest point at that z)."""
    h, w = CFG.size
    q, pix = _inside_pixels(points)
    z, inten = q[:, 2], np.clip(q[:, 3], 0, 1)
    z_top = np.full(h * w, -np.inf, np.float32)
    np.maximum.at(z_top, pix, z)
    top = z == z_top[pix]
    i_top = np.zeros(h * w, np.float32)
    np.maximum.at(i_top, pix[top], inten[top])
    n = np.bincount(pix, minlength=h * w)
    out = np.zeros((3, h * w), np.float32)
    occ = n > 0
    out[0, occ] = (z_top[occ] + 2.73) / 4
    out[1, occ] = i_top[occ]
    out[2, occ] = np.minimum(1, np.log1p(n[occ]) / math.log(CFG.density_norm))
    return out.reshape(3, h, w)


def encode_argsort(points: np.ndarray) -> np.ndarray:
    """Alternative: sort by (height, intensity); with repeated indices the last assignment wins."""
    h, w = CFG.size
    q, pix = _inside_pixels(points)
    order = np.lexsort((q[:, 3], q[:, 2]))
    out = np.zeros((3, h * w), np.float32)
    out[0, pix[order]] = (q[order, 2] + 2.73) / 4
    out[1, pix[order]] = np.clip(q[order, 3], 0, 1)
    n = np.bincount(pix, minlength=h * w)
    occ = n > 0
    out[2, occ] = np.minimum(1, np.log1p(n[occ]) / math.log(CFG.density_norm))
    return out.reshape(3, h, w)


def main() -> None:
    emit_machine()
    points, source = kitti_scan(120_000)
    bev = encode_bev(points)
    occupancy = float((bev[2] > 0).mean())
    base = {"bench": "bev", "n_points": len(points), "source": source, "occupancy": round(occupancy, 4)}
    results = {}
    for case, fn, repeat in [
        ("encode_bev", lambda: encode_bev(points), 50),
        ("alt_numpy_maximum_at", lambda: encode_maximum_at(points), 20),
        ("alt_numpy_lexsort", lambda: encode_argsort(points), 20),
        ("points_to_pixels", lambda: points_to_pixels(points), 50),
        ("pillar_centres", lambda: pillar_centres(CFG), 50),
    ]:
        stats = timeit(fn, repeat)
        results[case] = stats
        emit({**base, "case": case, **stats})
    for name, fn in [("alt_numpy_maximum_at", encode_maximum_at), ("alt_numpy_lexsort", encode_argsort)]:
        emit({**base, "case": f"{name}_max_abs_diff", "value": float(np.abs(fn(points) - bev).max())})
    med = results["encode_bev"]["median_ms"]
    print(
        f"encode_bev: {med:.2f} ms median (p90 {results['encode_bev']['p90_ms']:.2f}) for {len(points)} points "
        f"[{source}], occupancy {occupancy:.1%}; target 5 ms {'met' if med <= 5 else 'MISSED'}; alternatives: "
        f"maximum.at {results['alt_numpy_maximum_at']['median_ms']:.2f} ms, "
        f"lexsort {results['alt_numpy_lexsort']['median_ms']:.2f} ms"
    )


if __name__ == "__main__":
    main()
