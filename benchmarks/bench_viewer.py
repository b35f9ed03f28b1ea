"""Server-side frame switch of the browser app: one tab connected (headless Chromium), every layer on (about 140k
LiDAR points, GT, predictions, pseudo-GT, 60 sampled-pixel markers, camera image), frames visited in turn.

Predictions and pseudo-GT traces are written first (untrained tiny model), as an audit session would load them.
With ``--online``, as ``sct-viz serve --seq 0010`` runs by default: the shipped checkpoint predicts each frame
(test-time flip, refit) and its pseudo-GT is computed when the frame is first needed, both in the prefetcher while
the previous frame is looked at.

    .venv/bin/python benchmarks/bench_viewer.py [--frames 20] [--online] [--dwell 0.5]
"""

from __future__ import annotations

import argparse
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch
from _common import emit, emit_machine

from sct_core import kitti
from sct_core.checkpoint import save_model
from sct_core.data import cache_dir, ensure_sequences, resolve_root
from sct_core.model import ModelConfig, SCTNet
from sct_core.predict import DecodeConfig, run_predict
from sct_core.prepare import PreparedSequence
from sct_core.pseudo_gt_job import run_pseudo_gt
from sct_viz import DEFAULT_CHECKPOINT
from sct_viz.app import App
from sct_viz.browser import launch
from sct_viz.sources import Sources


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--online", action="store_true", help="the default serve: shipped model, nothing precomputed")
    parser.add_argument("--dwell", type=float, default=0.5, help="seconds a frame is looked at before the next")
    args = parser.parse_args()
    emit_machine()
    root = ensure_sequences(resolve_root(None), ["0010"]).path
    seq = kitti.KittiTracking(root).sequence("0010")
    tmp = Path(tempfile.mkdtemp())
    n = min(args.frames, seq.num_frames - 4)
    prepared = PreparedSequence(seq, cache_dir(root) / "training" / "0010")
    if args.online:
        sources = Sources(seq, prepared, None, DEFAULT_CHECKPOINT, None)
    else:
        torch.manual_seed(0)
        model = SCTNet(ModelConfig.tiny())
        save_model(tmp / "model.pt", model, model.cfg)
        run_predict(tmp / "model.pt", root, "0010", tmp, DecodeConfig(score_threshold=0.0), progress=False)
        run_pseudo_gt(root, "0010", tmp / "pgt", cache_dir(root) / "training" / "0010", (0, n + 1), progress=False)
        sources = Sources(seq, prepared, tmp, None, tmp / "pgt" / "traces")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = App(seq, port=port, sources=sources)
    stop = threading.Event()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p, launch(p) as ctx:
        page = ctx.new_page()
        page.goto(app.url)
        while not app.sessions:
            time.sleep(0.1)
        session = next(iter(app.sessions.values()))
        while session.shown is None:
            app.update()
            time.sleep(0.05)
        times = []
        for f in range(1, n + 1):
            time.sleep(args.dwell)  # a person looks at a frame before stepping: the next one is prefetched meanwhile
            session.request(f)
            t0 = time.perf_counter()
            session.update()
            times.append(time.perf_counter() - t0)
        cold = []
        for f in range(n, 0, -3):  # stepping backwards: nothing prefetched
            session.request(f - 1)
            t0 = time.perf_counter()
            session.update()
            cold.append(time.perf_counter() - t0)
        pts = len(session.shown.points_velo)
    stop.set()
    app.stop()
    rec = {
        "bench": "viewer",
        "case": "frame_switch_all_layers" + ("_online" if args.online else ""),
        "dwell_s": args.dwell,
        "frames": n,
        "points": pts,
        "median_ms": round(1e3 * float(np.median(times)), 1),
        "p90_ms": round(1e3 * float(np.percentile(times, 90)), 1),
    }
    emit(rec)
    cold_ms = round(1e3 * float(np.median(cold)), 1)
    emit(
        {
            "bench": "viewer",
            "case": "frame_switch_not_prefetched" + ("_online" if args.online else ""),
            "median_ms": cold_ms,
        }
    )
    print(
        f"viewer frame switch (server side, {pts:,} points, all layers): {rec['median_ms']} ms median, "
        f"p90 {rec['p90_ms']} ms (target 50 ms); {cold_ms} ms when not prefetched"
    )


if __name__ == "__main__":
    main()
