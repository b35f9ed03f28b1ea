"""Pseudo-GT quality of variants of the box fit, in dense mode with the untrained model (the start of training):
U+ count, precision at BEV IoU 0.5 / 0.3 and recall of GT objects moving faster than 0.5 m/s.

    .venv/bin/python benchmarks/pseudo_gt_quality.py [--seq 0010] [--frames 0:20:2]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch
from _common import emit, emit_machine

from sct_core import kitti
from sct_core.bev import BevConfig, pillar_centres
from sct_core.data import cache_dir, ensure_sequences, resolve_root
from sct_core.geometry import bev_iou_cam
from sct_core.prepare import PreparedSequence
from sct_core.pseudo_gt import PseudoGTConfig, pseudo_gt_frame
from sct_core.pseudo_gt_job import MOVING_MPS, gt_speeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seq", default="0010")
    parser.add_argument("--frames", default="0:20:2")
    args = parser.parse_args()
    emit_machine()
    root = ensure_sequences(resolve_root(None), [args.seq]).path
    seq = kitti.KittiTracking(root).sequence(args.seq)
    prep = PreparedSequence(seq, cache_dir(root) / "training" / args.seq)
    a, b, step = (int(x) for x in args.frames.split(":"))
    frames = [t for t in range(a, b, step) if t + 3 < seq.num_frames]
    centres = torch.from_numpy(pillar_centres(BevConfig()).reshape(-1, 3).astype(np.float32))
    kappa = torch.full((centres.shape[0],), 0.01)
    T = torch.from_numpy(seq.calib.T_cam_velo).float()
    speeds = gt_speeds(seq, seq.labels)
    tracks = {t: prep.tracks(t, 3) for t in frames}
    base = PseudoGTConfig()
    variants = {
        "paper (mean centre)": (base, 0.0),
        "extent centre": (dataclasses.replace(base, box_centre="extent"), 0.0),
        "extent, height >= 0.3 m, 20+ points": (dataclasses.replace(base, box_centre="extent", min_points=20), 0.3),
    }
    for name, (cfg, min_h) in variants.items():
        n = tp5 = tp3 = moving = found5 = found3 = 0
        for t in frames:
            _, trace = pseudo_gt_frame(centres, kappa, torch.from_numpy(tracks[t].positions), T, cfg, dense=True)
            boxes = trace.arrays["pgt_boxes_cam"]
            boxes = boxes[boxes[:, 3] >= min_h]
            keep = (seq.labels.frame == t) & ~seq.labels.dontcare
            gt, sp = seq.labels.select(keep), speeds[keep]
            iou = bev_iou_cam(boxes, gt.boxes_cam) if len(boxes) and len(gt) else np.zeros((len(boxes), len(gt)))
            mov = np.isfinite(sp) & (sp > MOVING_MPS)
            n += len(boxes)
            moving += int(mov.sum())
            if iou.size:
                tp5 += int((iou.max(1) >= 0.5).sum())
                tp3 += int((iou.max(1) >= 0.3).sum())
                found5 += int((iou.max(0)[mov] >= 0.5).sum())
                found3 += int((iou.max(0)[mov] >= 0.3).sum())
        emit(
            {
                "bench": "pseudo_gt_quality",
                "case": name,
                "frames": len(frames),
                "n_positive": n,
                "precision_0.5": round(tp5 / max(n, 1), 3),
                "precision_0.3": round(tp3 / max(n, 1), 3),
                "recall_moving_0.5": round(found5 / max(moving, 1), 3),
                "recall_moving_0.3": round(found3 / max(moving, 1), 3),
                "n_moving_gt": moving,
            }
        )


if __name__ == "__main__":
    main()
