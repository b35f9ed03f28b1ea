"""How far the dense box field's centres reach (docs/method.md, "Where the detector falls short", cause 4).

Every pixel of B~ predicts a box; on an object, every pixel should predict that object's box, its centre offset
running the whole way from the pixel's pillar to the object's centre. For each GT vehicle (Car, Van) of every
``--every``-th frame, this takes the output pixels whose pillar centre lies in the vehicle's BEV footprint and,
by the pillar's distance from the GT centre (bins in metres), reports:

- ``n``: pixels;
- ``iou_median``, ``iou_at_least_0.5``: BEV IoU of the pixel's predicted box with the GT box;
- ``reach_median``: the predicted offset projected on the one needed, as a fraction of it (1: the offset lands on
  the GT centre; 0: the pixel predicts its own pillar);
- ``kappa_median``: the pixel's predicted confidence.

Vehicles moving faster than 0.5 m/s and the others (parked) are reported apart, within ``--max-range`` metres.
Prints one JSON object.

    .venv/bin/python benchmarks/box_field.py --checkpoint assets/sct_tiny.pt --seqs 0001,0004 [--root DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sct_core import kitti  # noqa: E402
from sct_core.bev import BevConfig, encode_bev  # noqa: E402
from sct_core.checkpoint import load_model  # noqa: E402
from sct_core.data import resolve_root  # noqa: E402
from sct_core.geometry import bev_iou_velo, boxes_cam_to_velo, points_in_boxes_velo, se3_inverse  # noqa: E402
from sct_core.model import boxes_velo_from, decode  # noqa: E402
from sct_core.pseudo_gt_job import gt_speeds  # noqa: E402

BINS_M = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)
MOVING_MPS = 0.5


def field_rows(
    model: torch.nn.Module, bev_cfg: BevConfig, seq: kitti.TrackingSequence, every: int, max_range_m: float
) -> np.ndarray:
    """(R, 5) rows ``iou, distance_m, reach, kappa, moving`` over the footprint pixels of a sequence's vehicles."""
    labels = seq.labels
    if labels is None:
        raise ValueError(f"sequence {seq.name} has no label file: box_field needs GT")
    speed = gt_speeds(seq, labels)
    T_velo_cam = se3_inverse(seq.calib.T_cam_velo)
    rows = []
    for t in range(0, seq.num_frames, every):
        sel = np.nonzero((labels.frame == t) & np.isin(labels.type, ["Car", "Van"]))[0]
        if not len(sel):
            continue
        gt = boxes_cam_to_velo(labels.select(sel).boxes_cam, T_velo_cam)  # (G, 7)
        with torch.no_grad():
            bev = torch.from_numpy(encode_bev(seq.velodyne(t).points, bev_cfg))[None]
            dec = decode(model(bev), model.cfg, bev_cfg)
        boxes = boxes_velo_from(dec)[0].reshape(-1, 7).numpy().astype(np.float64)
        kappa = dec["kappa"][0].reshape(-1).numpy()
        pillar = (dec["centre_velo"][0] - dec["offset"][0]).reshape(-1, 3).numpy().astype(np.float64)
        for g in range(len(gt)):
            if np.hypot(gt[g, 0], gt[g, 1]) > max_range_m:
                continue
            flat = pillar.copy()
            flat[:, 2] = gt[g, 2]  # the footprint test is in BEV
            k = np.nonzero(points_in_boxes_velo(flat, gt[g : g + 1])[0])[0]
            if not len(k):
                continue
            need = gt[g, :2] - pillar[k, :2]
            got = boxes[k, :2] - pillar[k, :2]
            dist = np.linalg.norm(need, axis=1)
            reach = (got * need).sum(axis=1) / np.maximum(dist**2, 1e-6)
            iou = bev_iou_velo(boxes[k], gt[g : g + 1])[:, 0]
            moving = float(np.isfinite(speed[sel[g]]) and speed[sel[g]] > MOVING_MPS)
            rows.append(np.c_[iou, dist, reach, kappa[k], np.full(len(k), moving)])
    return np.concatenate(rows) if rows else np.zeros((0, 5))


def summarise(rows: np.ndarray) -> dict:
    """Per motion state and distance bin: n, IoU median and share >= 0.5, reach median, kappa median."""
    out: dict[str, dict] = {}
    for name, moving in (("moving", 1.0), ("parked", 0.0)):
        part = rows[rows[:, 4] == moving]
        bins = {}
        for lo, hi in zip(BINS_M[:-1], BINS_M[1:], strict=True):
            x = part[(part[:, 1] >= lo) & (part[:, 1] < hi)]
            if not len(x):
                continue
            bins[f"{lo}-{hi}"] = {
                "n": int(len(x)),
                "iou_median": round(float(np.median(x[:, 0])), 3),
                "iou_at_least_0.5": round(float((x[:, 0] >= 0.5).mean()), 3),
                "reach_median": round(float(np.median(x[:, 2])), 3),
                "kappa_median": round(float(np.median(x[:, 3])), 3),
            }
        out[name] = {"n": int(len(part)), "by_distance_m": bins}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--seqs", default="0001,0004", help="comma-separated sequences with GT")
    ap.add_argument("--root", type=Path, default=None, help="KITTI tracking root (default: the embedded data set)")
    ap.add_argument("--every", type=int, default=6, help="every n-th frame")
    ap.add_argument("--max-range", type=float, default=40.0, help="metres; farther vehicles are left out")
    args = ap.parse_args(argv)
    if args.every < 1:
        ap.error(f"--every must be at least 1, got {args.every}")
    model, _ = load_model(args.checkpoint)
    bev_cfg = BevConfig()  # the grid `sct-core predict` and the viewer encode scans on
    ds = kitti.KittiTracking(resolve_root(args.root).path, "training")
    rows = np.concatenate(
        [field_rows(model, bev_cfg, ds.sequence(s), args.every, args.max_range) for s in args.seqs.split(",")]
    )
    print(json.dumps({"checkpoint": str(args.checkpoint), "seqs": args.seqs, **summarise(rows)}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
