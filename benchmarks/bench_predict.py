"""Benchmark of ``sct-core predict`` per frame: the network, decoding, and the refit of the boxes to the scan.

For the shipped checkpoint (or ``--checkpoint``) on frames of a synthetic test sequence: the time of
:func:`sct_core.predict.predict_frame` per frame with ``DecodeConfig.refine`` off and on (the refit finds the
scan's candidate points, a RANSAC ground fit among them, clusters them and fits each kept box), each with one
pass of the network and with the test-time flip (``DecodeConfig.flip``, the default: the image and its mirror in
one batch), refined with the turned looks too (``DecodeConfig.turns_deg = (5, -5)``), refined without the long
boxes (``DecodeConfig.long_boxes`` off: no box grows past its anchor), and the number of boxes per frame.

    .venv/bin/python benchmarks/bench_predict.py [--seq 0010] [--frames 10]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from _common import REPO, emit, emit_machine, timeit

from sct_core import kitti
from sct_core.bev import BevConfig
from sct_core.checkpoint import load_model
from sct_core.data import ensure_sequences, resolve_root
from sct_core.predict import DecodeConfig, predict_frame


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=REPO / "assets" / "sct_tiny.pt")
    parser.add_argument("--seq", default="0010")
    parser.add_argument("--frames", type=int, default=10, help="frames timed (spread over the sequence)")
    parser.add_argument("--repeat", type=int, default=3, help="timed calls per frame (median)")
    args = parser.parse_args()

    emit_machine()
    torch.set_num_threads(1)
    root = ensure_sequences(resolve_root(None), [args.seq]).path
    seq = kitti.KittiTracking(root, "training").sequence(args.seq)
    model, _ = load_model(args.checkpoint, torch.device("cpu"))
    bev, size = BevConfig(), seq.image_size
    frames = seq.frames("velodyne")
    chosen = [frames[i] for i in np.linspace(0, len(frames) - 1, args.frames).astype(int)]
    scans = {t: seq.velodyne(t).points for t in chosen}
    summary = {}
    for flip, refine, turns, long in (
        (False, False, (), True),
        (False, True, (), True),
        (True, False, (), True),
        (True, True, (), True),
        (True, True, (), False),
        (True, True, (5.0, -5.0), True),
    ):
        cfg = DecodeConfig(refine=refine, flip=flip, turns_deg=turns, long_boxes=long)
        medians, boxes = [], []
        for t in chosen:
            stats = timeit(
                lambda t=t, cfg=cfg: predict_frame(model, scans[t], seq.calib, t, bev, cfg, torch.device("cpu"), size),
                args.repeat,
                warmup=1,
            )
            medians.append(stats["median_ms"])
            boxes.append(len(predict_frame(model, scans[t], seq.calib, t, bev, cfg, torch.device("cpu"), size)))
        case = ("refine" if refine else "network_only") + ("_flip" if flip else "") + ("_turns" if turns else "")
        case += "" if long or not refine else "_no_long_boxes"
        summary[case] = round(float(np.median(medians)), 1)
        emit(
            {
                "bench": "predict",
                "case": case,
                "seq": args.seq,
                "frames": len(chosen),
                "per_frame_median_ms": summary[case],
                "per_frame_max_ms": round(float(np.max(medians)), 1),
                "boxes_per_frame": round(float(np.mean(boxes)), 1),
            }
        )
    print(
        f"predict per frame, 1 thread: {summary['network_only_flip']} ms network and decoding, "
        f"{summary['refine_flip']} ms refined ({summary['refine_flip_no_long_boxes']} ms with --no-long-boxes; one "
        f"pass of the network: {summary['network_only']} / {summary['refine']} ms; with --turns-deg 5 -5: "
        f"{summary['refine_flip_turns']} ms refined)"
    )


if __name__ == "__main__":
    main()
