"""Pseudo-GT quality of variants of the box fit, per class: U+ rate, precision (BEV IoU >= 0.5) and median IoU.

Two settings separate the two sources of error:

- ``oracle``: one crop per GT object, centred on its box (what the crops become once the predicted centres have
  converged onto objects): measures the box fit alone, on the GT objects moving faster than 0.5 m/s;
- ``start``: dense mode with the untrained model (every pillar centre, every anchor): the pseudo-GT at step 0,
  precision over all U+ boxes and recall of moving GT objects.

    .venv/bin/python benchmarks/pseudo_gt_quality.py [--seqs 0010,0011,0001] [--step 2] [--no-start]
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
from sct_core.evaluate import CLASS_GROUPS
from sct_core.geometry import bev_iou_cam
from sct_core.prepare import PreparedSequence
from sct_core.pseudo_gt import FitConfig, PseudoGTConfig, RefitConfig, pseudo_gt_frame
from sct_core.pseudo_gt_job import MOVING_MPS, gt_speeds

CLASSES = CLASS_GROUPS
BASE = PseudoGTConfig()
PAPER_FIT = FitConfig(box_centre="mean", max_track_residual_m=None)
VARIANTS = {
    "paper: PCA yaw, mean centre": dataclasses.replace(
        BASE, refit=RefitConfig(target_yaw="pca", amodal=False), fit=PAPER_FIT
    ),
    "PCA yaw, extents centre": dataclasses.replace(
        BASE,
        refit=RefitConfig(target_yaw="pca", amodal=False),
        fit=FitConfig(box_centre="extent", max_track_residual_m=None),
    ),
    "motion yaw, extents centre": dataclasses.replace(BASE, refit=RefitConfig(amodal=False), fit=PAPER_FIT),
    "motion yaw, amodal, every tracked point": dataclasses.replace(BASE, fit=PAPER_FIT),
    "motion yaw, amodal, consistent points (default)": BASE,
}


def _class_of(types: np.ndarray) -> np.ndarray:
    out = np.full(types.shape, "", dtype=object)
    for name, members in CLASSES.items():
        out[np.isin(types, members)] = name
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seqs", default="0010,0011,0001")
    parser.add_argument("--step", type=int, default=2, help="every n-th frame")
    parser.add_argument("--no-start", action="store_true", help="skip the (slow) dense untrained setting")
    args = parser.parse_args()
    emit_machine()
    names = args.seqs.split(",")
    root = ensure_sequences(resolve_root(None), names).path
    data = []
    for name in names:
        seq = kitti.KittiTracking(root).sequence(name)
        prep = PreparedSequence(seq, cache_dir(root) / "training" / name)
        frames = range(0, seq.num_frames - BASE.K, args.step)
        points = {t: torch.from_numpy(prep.frame_points(t)[1]) for t in frames}  # every candidate point of t
        data.append((seq, gt_speeds(seq, seq.labels), {t: prep.tracks(t, BASE.K) for t in frames}, points))
    pillars = torch.from_numpy(pillar_centres(BevConfig()).reshape(-1, 3).astype(np.float32))

    for variant, cfg in VARIANTS.items():
        rows = []  # (class, moving, positive, iou)
        start = {c: [0, 0, 0, 0] for c in CLASSES}  # U+ boxes, true ones, moving GT, found
        for seq, speeds, tracks, points_t in data:
            T = torch.from_numpy(seq.calib.T_cam_velo).float()
            T_velo_cam = torch.linalg.inv(T)
            for t, trk in tracks.items():
                keep = (seq.labels.frame == t) & (_class_of(seq.labels.type) != "")
                gt, sp = seq.labels.select(keep), speeds[keep]
                cls = _class_of(gt.type)
                moving = np.isfinite(sp) & (sp > MOVING_MPS)
                positions = torch.from_numpy(trk.positions)
                if len(gt):
                    centre_cam = torch.from_numpy(gt.loc_cam - np.c_[0 * sp, gt.dims_hwl[:, 0] / 2, 0 * sp]).float()
                    centre_velo = centre_cam @ T_velo_cam[:3, :3].T + T_velo_cam[:3, 3]
                    _, tr = pseudo_gt_frame(
                        centre_velo, torch.full((len(gt),), 0.5), positions, T, cfg, dense=True, points_t=points_t[t]
                    )
                    u = tr.arrays["pgt_pixel"]
                    iou = np.zeros(len(gt))
                    if len(u):
                        iou[u] = np.diag(bev_iou_cam(tr.arrays["pgt_boxes_cam"], gt.boxes_cam[u]))
                    rows += list(zip(cls, moving, tr.arrays["positive"], iou, strict=True))
                if args.no_start:
                    continue
                kappa = torch.full((pillars.shape[0],), 0.01)
                _, tr = pseudo_gt_frame(pillars, kappa, positions, T, cfg, dense=True, points_t=points_t[t])
                boxes = tr.arrays["pgt_boxes_cam"]
                iou = bev_iou_cam(boxes, gt.boxes_cam) if len(boxes) and len(gt) else np.zeros((len(boxes), len(gt)))
                for c in CLASSES:
                    in_c = cls == c
                    # A U+ box counts for the class of the GT box it overlaps most (unmatched: no class).
                    if iou.size:
                        best = iou.argmax(1)
                        mine = in_c[best] & (iou.max(1) > 0)
                        start[c][0] += int(mine.sum())
                        start[c][1] += int((mine & (iou.max(1) >= 0.5)).sum())
                        start[c][3] += int((iou.max(0)[in_c & moving] >= 0.5).sum())
                    start[c][2] += int((in_c & moving).sum())
        for c in CLASSES:
            r = [x for x in rows if x[0] == c and x[1]]
            if not r:
                continue
            pos = np.array([x[2] for x in r])
            iou = np.array([x[3] for x in r])[pos]
            rec = {
                "bench": "pseudo_gt_quality",
                "variant": variant,
                "class": c,
                "oracle_moving_gt": len(r),
                "oracle_positive_rate": round(float(pos.mean()), 3),
                "oracle_precision_0.5": round(float((iou >= 0.5).mean()), 3) if iou.size else None,
                "oracle_median_iou": round(float(np.median(iou)), 3) if iou.size else None,
            }
            if not args.no_start:
                n, tp, mov, found = start[c]
                rec.update(
                    start_positive_boxes=n,
                    start_precision_0_5=round(tp / n, 3) if n else None,
                    start_recall_moving_0_5=round(found / mov, 3) if mov else None,
                )
            emit(rec)


if __name__ == "__main__":
    main()
