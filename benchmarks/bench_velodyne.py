"""Benchmark of reading a 120k-point velodyne ``.bin`` (float32 x, y, z, intensity).

Measures what ``kitti.read_velodyne`` does at its core without importing it: ``np.fromfile`` + reshape,
then dropping rows with a non-finite value. The file is written to a temporary directory and read warm
(from the page cache), so this is the decode cost, not the disk's. Three ways of finding the finite rows
are timed, because the obvious one (``np.isfinite(points).all(axis=1)``, a reduction over a length-4 axis)
costs more than the read itself.

    .venv/bin/python benchmarks/bench_velodyne.py
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from _common import emit, emit_machine, kitti_scan, timeit


def finite_rows_all_axis1(points: np.ndarray) -> np.ndarray:
    return np.isfinite(points).all(axis=1)


def finite_rows_uint32_view(points: np.ndarray) -> np.ndarray:
    """(N, 4) bool -> one uint32 per row; all four bytes 1 <=> 0x01010101 (independent of byte order)."""
    return np.isfinite(points).view(np.uint32)[:, 0] == 0x01010101


def read_bin(path: Path) -> np.ndarray:
    return np.fromfile(path, np.float32).reshape(-1, 4)


def read_bin_finite(path: Path) -> np.ndarray:
    """fromfile, then a whole-array finiteness test; the per-row filter only when something is not finite."""
    points = np.fromfile(path, np.float32).reshape(-1, 4)
    if np.isfinite(points).all():
        return points
    return np.compress(finite_rows_uint32_view(points), points, axis=0)


def main() -> None:
    emit_machine()
    points, source = kitti_scan(120_000)
    with_nan = points.copy()
    with_nan[::1000, 0] = np.nan
    assert np.array_equal(finite_rows_all_axis1(with_nan), finite_rows_uint32_view(with_nan))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "000000.bin"
        points.tofile(path)
        nan_path = Path(tmp) / "000001.bin"
        with_nan.tofile(nan_path)
        base = {"bench": "velodyne", "n_points": len(points), "bytes": path.stat().st_size, "source": source}
        results = {}
        for case, fn in [
            ("fromfile", lambda: read_bin(path)),
            ("fromfile+finite_check", lambda: read_bin_finite(path)),
            ("fromfile+finite_filter_with_nans", lambda: read_bin_finite(nan_path)),
            ("finite_rows:isfinite.all(axis=1)", lambda: finite_rows_all_axis1(points)),
            ("finite_rows:uint32_view", lambda: finite_rows_uint32_view(points)),
            ("finite_check:isfinite.all()", lambda: np.isfinite(points).all()),
        ]:
            results[case] = timeit(fn, 100)
            emit({**base, "case": case, **results[case]})
        assert np.array_equal(read_bin_finite(path), points)
        assert len(read_bin_finite(nan_path)) == len(points) - 120
    r = {k: v["median_ms"] for k, v in results.items()}
    print(
        f"velodyne read ({len(points)} points, {base['bytes'] / 1e6:.2f} MB, warm cache, median): fromfile "
        f"{r['fromfile']:.3f} ms; + finite check {r['fromfile+finite_check']:.3f} ms; with NaN rows to drop "
        f"{r['fromfile+finite_filter_with_nans']:.3f} ms; per-row finite mask: all(axis=1) "
        f"{r['finite_rows:isfinite.all(axis=1)']:.3f} ms vs uint32 view {r['finite_rows:uint32_view']:.3f} ms "
        "(np.fromfile equivalent of kitti.read_velodyne; kitti.py itself not imported)"
    )


if __name__ == "__main__":
    main()
