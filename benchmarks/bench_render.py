"""Headless rendering (sct_viz.render) and the HTML report (sct_viz.report).

1. One PNG per view (chase "3d", "bev", close-up "trace") at 1280 x 720 of a synthetic 120k-point frame with
   every layer (GT, predictions, pseudo-GT, missed GT, sampled-pixel markers, the selected pixel's crops, tracked
   sets and fitted boxes, BEV grid): render + PNG encode, median over 5 after a warm-up (target <= 0.5 s on the
   2-core CPU). The renderer is created once (its creation and first render are reported apart).
2. The report of 20 frames of the embedded synthetic sequence 0010 (generated on first use under $SCT_DATA):
   pseudo-GT traces generated for the frames (untrained model), no predictions; seconds in total.

    .venv/bin/python benchmarks/bench_render.py [--frames 20] [--width 1280] [--height 720] [--skip-report]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import emit, emit_machine, kitti_scan, timeit

from sct_core.geometry import box_corners_velo
from sct_viz.scene import (
    ANCHOR_COLOURS,
    FN_COLOUR,
    FP_COLOUR,
    TP_COLOUR,
    Boxes,
    Cylinder,
    FrameScene,
    PixelDetail,
    bev_outline,
    height_colours,
    k_colours,
)


def _boxes(rng: np.random.Generator, n: int, colours: np.ndarray | tuple[int, int, int]) -> Boxes:
    boxes_velo = np.column_stack(
        [
            rng.uniform(4, 38, n),
            rng.uniform(-15, 15, n),
            np.full(n, -0.95),
            rng.uniform(3.5, 4.8, n),
            rng.uniform(1.6, 2.0, n),
            rng.uniform(1.4, 1.7, n),
            rng.uniform(-np.pi, np.pi, n),
        ]
    )
    col = np.broadcast_to(np.asarray(colours, np.uint8).reshape(-1, 3), (n, 3)).copy()
    return Boxes(box_corners_velo(boxes_velo), col)


def synthetic_scene(n_points: int = 120_000, seed: int = 0) -> FrameScene:
    """A frame with every layer drawn: 15 GT, 18 predictions, 10 pseudo-GT, 3 missed, 60 markers, one detail."""
    rng = np.random.default_rng(seed)
    points = kitti_scan(n_points, seed=seed)[0][:, :3]
    gt = _boxes(rng, 15, (255, 140, 0))
    pred = _boxes(rng, 18, np.where(rng.random((18, 1)) < 0.6, TP_COLOUR, FP_COLOUR))
    pgt = _boxes(rng, 10, np.where(rng.random((10, 1)) < 0.5, TP_COLOUR, FP_COLOUR))
    missed = _boxes(rng, 3, FN_COLOUR)
    markers = np.column_stack([rng.uniform(3, 40, 60), rng.uniform(-18, 18, 60), np.full(60, -0.73)])
    centre = np.array([15.0, 3.0, -0.73])
    K = 3
    cylinders = [
        Cylinder(centre, r, centre[2] - h / 2, centre[2] + h / 2, ANCHOR_COLOURS[a], name)
        for a, (r, h, name) in enumerate([(0.5, 1.8, "Pedestrian"), (1.0, 1.7, "Cyclist"), (2.3, 1.6, "Car")])
    ]
    tracked = [[centre + rng.normal(0, 0.6, (200, 3)) + [0.4 * k, 0, 0] for k in range(K + 1)] for _ in range(3)]
    fitted = []
    for _ in range(3):
        b = np.array([[centre[0] + 0.4 * k, centre[1], centre[2], 4.0, 1.8, 1.5, 0.1] for k in range(K + 1)])
        fitted.append(Boxes(box_corners_velo(b), np.array(k_colours(K), np.uint8)))
    detail = PixelDetail(
        row=0,
        pixel=(80, 60),
        high=True,
        kappa_raw=0.8,
        kappa_robust=0.7,
        cylinders=cylinders,
        tracked=tracked,
        boxes=fitted,
        table=[{"anchor": c.label} for c in cylinders],
        positive=True,
        chosen_anchor=2,
    )
    return FrameScene(
        frame=0,
        points_velo=points.astype(np.float32),
        point_colours=height_colours(points),
        gt=gt,
        image=None,
        pred=pred,
        pgt=pgt,
        missed=missed,
        markers=markers.astype(np.float32),
        marker_colours=np.tile(np.array([[200, 60, 60]], np.uint8), (60, 1)),
        marker_rows=np.arange(60),
        detail=detail,
        grid=bev_outline(),
    )


def bench_views(width: int, height: int, repeat: int) -> dict[str, float]:
    import open3d

    from sct_viz.render import SceneRenderer, write_png

    fs = synthetic_scene()
    start = time.perf_counter()
    renderer = SceneRenderer(width, height)
    create_s = time.perf_counter() - start
    start = time.perf_counter()
    renderer.render_3d(fs, "chase")
    first_s = time.perf_counter() - start
    emit(
        {
            "bench": "render",
            "case": "setup",
            "create_s": round(create_s, 3),
            "first_render_s": round(first_s, 3),
            "open3d": open3d.__version__,
            "points": len(fs.points_velo),
            "size": [width, height],
        }
    )
    medians = {}
    with tempfile.TemporaryDirectory() as tmp:
        for view, fn in (
            ("3d", lambda: renderer.render_3d(fs, "chase")),
            ("bev", lambda: renderer.render_3d(fs, "bev")),
            ("trace", lambda: renderer.render_close_up(fs)),
        ):
            path = str(Path(tmp) / f"{view}.png")
            stats = timeit(lambda fn=fn, path=path: write_png(path, fn()), repeat=repeat, warmup=1)
            emit({"bench": "render", "case": f"{view}_png", "width": width, "height": height, **stats})
            medians[view] = stats["median_ms"] / 1e3
    renderer.close()
    return medians


def bench_report(frames: int, width: int, height: int) -> dict:
    from sct_core.data import ensure_sequences, resolve_root
    from sct_viz.report import run_render

    root = ensure_sequences(resolve_root(None), ["0010"]).path
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        out = Path(tmp) / "report"
        summary = run_render(root, "0010", (0, frames, 1), out, width=width, height=height, progress=False)
        total = time.perf_counter() - start
    rec = {
        "bench": "render",
        "case": "report",
        "frames": len(summary["frames"]),
        "seconds_total": round(total, 2),
        "seconds_pseudo_gt": summary["seconds_pseudo_gt"],
        "seconds_per_view": round(summary["seconds_per_view"], 3),
        "seconds_per_view_by_view": {k: round(v, 3) for k, v in summary["seconds_per_view_by_view"].items() if v},
        "traced_frames": len(summary["traces"]),
        "width": width,
        "height": height,
    }
    emit(rec)
    return rec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=720)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--skip-report", action="store_true")
    args = parser.parse_args()
    emit_machine()
    views = bench_views(args.width, args.height, args.repeat)
    line = (
        f"render {args.width}x{args.height}, 120k points, all layers: 3d {views['3d']:.3f} s, "
        f"bev {views['bev']:.3f} s, close-up {views['trace']:.3f} s per PNG (target 0.5 s)"
    )
    if not args.skip_report:
        rep = bench_report(args.frames, args.width, args.height)
        line += (
            f"; report of {rep['frames']} frames: {rep['seconds_total']:.1f} s total "
            f"(pseudo-GT {rep['seconds_pseudo_gt']:.1f} s, {rep['seconds_per_view']:.2f} s per view)"
        )
    print(line)


if __name__ == "__main__":
    main()
