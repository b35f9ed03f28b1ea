"""Benchmark of sct_core.depth: sparse_depth of a 120k-point scan, DepthLookup.build, 1000 look-ups.

For comparison, also times a plain ``np.minimum.at`` depth image and a KD-tree (scipy cKDTree on the valid
pixels) as an alternative nearest-valid-pixel index.

    .venv/bin/python benchmarks/bench_depth.py
"""

from __future__ import annotations

import numpy as np
from _common import emit, emit_machine, kitti_calib, kitti_scan, timeit
from scipy.spatial import cKDTree

from sct_core.depth import DepthLookup, sparse_depth

W, H = 1242, 375


def depth_minimum_at(points: np.ndarray, T: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """Alternative: float64 (N, 3) @ (3, 3) projection and np.minimum.at."""
    M = P2 @ T
    hom = points[:, :3].astype(np.float64) @ M[:, :3].T + M[:, 3]
    hom = hom[hom[:, 2] > 0.1]
    u, v, d = hom[:, 0] / hom[:, 2], hom[:, 1] / hom[:, 2], hom[:, 2]
    cols, rows = np.floor(u + 0.5).astype(np.int64), np.floor(v + 0.5).astype(np.int64)
    ok = (cols >= 0) & (cols < W) & (rows >= 0) & (rows < H)
    out = np.full(H * W, np.inf, np.float32)
    np.minimum.at(out, rows[ok] * W + cols[ok], d[ok].astype(np.float32))
    out[np.isinf(out)] = 0
    return out.reshape(H, W)


def main() -> None:
    emit_machine()
    points, source = kitti_scan(120_000)
    P2, T, calib_source = kitti_calib()
    depth = sparse_depth(points, T, P2, (W, H))
    density = float((depth > 0).mean())
    rng = np.random.default_rng(0)
    queries = np.column_stack([rng.uniform(0, W - 1, 1000), rng.uniform(H / 3, H - 1, 1000)])
    lut = DepthLookup.build(depth)
    base = {"bench": "depth", "n_points": len(points), "source": source, "calib": calib_source}
    base["valid_fraction"] = round(density, 4)
    results = {}

    def kdtree_build_and_query():
        rows, cols = np.nonzero(depth)
        return cKDTree(np.column_stack([cols, rows])).query(np.floor(queries + 0.5))

    for case, fn, repeat in [
        ("sparse_depth", lambda: sparse_depth(points, T, P2, (W, H)), 50),
        ("alt_minimum_at", lambda: depth_minimum_at(points, T, P2), 20),
        ("DepthLookup.build", lambda: DepthLookup.build(depth), 20),
        ("lookup_1000", lambda: lut.lookup(queries), 100),
        ("alt_cKDTree_build+query_1000", kdtree_build_and_query, 20),
    ]:
        results[case] = timeit(fn, repeat)
        emit({**base, "case": case, **results[case]})
    emit(
        {
            **base,
            "case": "alt_minimum_at_max_abs_diff",
            "value": float(np.abs(depth_minimum_at(points, T, P2) - depth).max()),
        }
    )
    r = {k: v["median_ms"] for k, v in results.items()}
    print(
        f"depth ({len(points)} points [{source}], {density:.1%} of pixels valid): "
        f"sparse_depth {r['sparse_depth']:.2f} ms, "
        f"DepthLookup.build {r['DepthLookup.build']:.1f} ms, 1000 lookups {r['lookup_1000']:.3f} ms "
        f"(median; alternatives: minimum.at {r['alt_minimum_at']:.2f} ms, "
        f"cKDTree build+1000 queries {r['alt_cKDTree_build+query_1000']:.1f} ms)"
    )


if __name__ == "__main__":
    main()
