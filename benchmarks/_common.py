"""Shared helpers of the benchmark scripts: timing, the machine description, JSON output, sample data.

Each ``bench_*.py`` prints one JSON object per line per measurement (``{"bench": ..., "case": ...,
"median_ms": ..., "p90_ms": ...}``), a ``{"machine": ...}`` line first, and a one-line human summary last.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a plain script from anywhere, without installing the package
    sys.path.insert(0, str(REPO))

from sct_core.workers import keep_freed_memory  # noqa: E402 - after the path above

FREED_MEMORY_KEPT = keep_freed_memory()
"""Benchmarks run under the allocator setting of the ``sct-core`` and ``sct-viz`` commands."""

KITTI_SAMPLES = REPO.parent / "shared" / "data" / "kitti_samples"
"""Real KITTI files, kept outside the repository; benchmarks fall back to synthetic data without them."""


def timeit(fn: Callable[[], object], repeat: int, warmup: int = 3) -> dict[str, float]:
    """Wall-clock statistics of ``fn()`` over ``repeat`` calls after ``warmup`` untimed ones, in ms."""
    for _ in range(warmup):
        fn()
    times = np.empty(repeat)
    for k in range(repeat):
        start = time.perf_counter()
        fn()
        times[k] = time.perf_counter() - start
    times *= 1e3
    return {
        "median_ms": round(float(np.median(times)), 4),
        "p90_ms": round(float(np.percentile(times, 90)), 4),
        "min_ms": round(float(times.min()), 4),
        "repeat": repeat,
    }


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict[str, object]:
    """CPU model, core counts, load average and library versions (timings mean little without them)."""
    import cv2
    import scipy
    import torch

    info: dict[str, object] = {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "freed_memory_kept": FREED_MEMORY_KEPT,
        "opencv": cv2.__version__,
        "opencv_threads": cv2.getNumThreads(),
    }
    if hasattr(os, "getloadavg"):
        info["loadavg_1min"] = round(os.getloadavg()[0], 2)
    return info


def emit(record: dict[str, object]) -> None:
    """Print one measurement as a JSON line."""
    print(json.dumps(record), flush=True)


def emit_machine() -> dict[str, object]:
    info = machine()
    emit({"machine": info})
    return info


def kitti_scan(n_points: int = 120_000, frame: str = "000001", seed: int = 0) -> tuple[np.ndarray, str]:
    """(n_points, 4) float32 scan: a real KITTI scan subsampled / padded to ``n_points`` if available, else
    random points in a KITTI-like shell; and a description of the source."""
    rng = np.random.default_rng(seed)
    path = KITTI_SAMPLES / "object" / "training" / "velodyne" / f"{frame}.bin"
    if path.is_file():
        points = np.fromfile(path, np.float32).reshape(-1, 4)
        pick = rng.choice(len(points), n_points, replace=n_points > len(points))
        return np.ascontiguousarray(points[np.sort(pick)]), f"KITTI object {frame} ({len(points)} points)"
    # 64 rings around the sensor, 0-80 m, like an HDL-64E sweep
    azimuth = rng.uniform(-np.pi, np.pi, n_points)
    elevation = np.deg2rad(rng.uniform(-24.9, 2.0, n_points))
    rng_m = rng.uniform(2.0, 80.0, n_points)
    points = np.column_stack(
        [
            rng_m * np.cos(elevation) * np.cos(azimuth),
            rng_m * np.cos(elevation) * np.sin(azimuth),
            np.maximum(rng_m * np.sin(elevation), -1.73),
            rng.uniform(0, 1, n_points),
        ]
    ).astype(np.float32)
    return points, "synthetic random scan (KITTI samples absent)"


def kitti_calib(frame: str = "000001") -> tuple[np.ndarray, np.ndarray, str]:
    """``(P2 (3, 4), T_cam_velo (4, 4), source)`` of a real KITTI frame, else a typical KITTI calibration."""
    path = KITTI_SAMPLES / "object" / "training" / "calib" / f"{frame}.txt"
    if path.is_file():
        from sct_core.kitti import read_calib

        calib = read_calib(path)
        return calib.P2, calib.T_cam_velo, f"KITTI object calib {frame}"
    P2 = np.array([[707.05, 0, 604.08, 45.76], [0, 707.05, 180.51, -0.35], [0, 0, 1, 0.005]])
    T = np.array([[0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27], [0, 0, 0, 1]], float)
    return P2, T, "typical KITTI calibration (samples absent)"
